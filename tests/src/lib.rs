//! Helpers for the end-to-end tests: find (and build, if needed) the real `nursebot` binary and
//! run it the way a user's script would.

use std::io::Write;
use std::path::PathBuf;
use std::process::{Command, Output, Stdio};
use std::sync::OnceLock;

/// The `nursebot` binary of this workspace, built once per test process so the tests never run a
/// stale one. `NURSEBOT_BIN` overrides it (e.g. to test a release build).
pub fn nursebot_bin() -> PathBuf {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| {
        if let Some(path) = std::env::var_os("NURSEBOT_BIN") {
            return PathBuf::from(path);
        }
        // The test executable lives in <target>/<profile>/deps/.
        let exe = std::env::current_exe().expect("the test executable has a path");
        let profile_dir = exe
            .parent()
            .and_then(|deps| deps.parent())
            .expect("the test executable is in <target>/<profile>/deps");
        let target_dir = profile_dir.parent().expect("a target directory");
        let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
        let status = Command::new(cargo)
            .args([
                "build",
                "--quiet",
                "--package",
                "nursebot-server",
                "--bin",
                "nursebot",
            ])
            .arg("--target-dir")
            .arg(target_dir)
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .status()
            .expect("cargo runs");
        assert!(status.success(), "building the nursebot binary failed");
        target_dir
            .join("debug")
            .join(format!("nursebot{}", std::env::consts::EXE_SUFFIX))
    })
    .clone()
}

/// Runs `nursebot ARGS` with `stdin` as its input and waits for it.
pub fn run(args: &[&str], stdin: &str) -> Output {
    let mut child = Command::new(nursebot_bin())
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("nursebot starts");
    child
        .stdin
        .take()
        .expect("stdin is piped")
        .write_all(stdin.as_bytes())
        .expect("nursebot reads its input");
    child.wait_with_output().expect("nursebot finishes")
}

/// The JSON lines a run printed on stdout.
pub fn json_lines(out: &Output) -> Vec<serde_json::Value> {
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON: {l:?}: {e}")))
        .collect()
}

/// The repository's root directory.
pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}
