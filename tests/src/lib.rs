//! Helpers for the end-to-end tests: find (and build, if needed) the real `nursebot` binary, run
//! its commands the way a user's script would, and start servers on free loopback ports with a
//! fresh database; `crash` kills them at chosen moments of transfers and checks what survives;
//! `webdriver` drives headless Chromium for the web app's browser tests; `rest` and `rpc` hold
//! the clients and the lease holder's loops the end-to-end tests share; `postgres` starts a
//! throw-away PostgreSQL for the fleet tests.

pub mod crash;
pub mod drive_sim;
pub mod fleet;
pub mod postgres;
pub mod rest;
pub mod rpc;
pub mod webdriver;

use std::io::{BufRead, BufReader, Write};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// `serve` on free loopback ports for both listeners, up to its `--db` flag (the database path
/// comes next): what a test runs to see `serve` refuse something.
pub const SERVE_ON_FREE_PORTS: [&str; 6] = [
    "serve",
    "--http",
    "127.0.0.1:0",
    "--grpc",
    "127.0.0.1:0",
    "--db",
];

/// How often [`wait_for`] polls its condition.
pub const WAIT_POLL: Duration = Duration::from_millis(20);

/// Polls `f` until it returns `Some`, failing the test (naming `what`) once `timeout` has passed:
/// the synchronisation every test uses instead of sleeping for a guessed while.
pub fn wait_for<T>(timeout: Duration, what: &str, mut f: impl FnMut() -> Option<T>) -> T {
    let until = Instant::now() + timeout;
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(
            Instant::now() < until,
            "timed out after {timeout:?} waiting for {what}"
        );
        std::thread::sleep(WAIT_POLL);
    }
}

/// The `nursebot` binary of this workspace, built once per test process so the tests never run a
/// stale one. `NURSEBOT_BIN` overrides it (e.g. to test a release build).
pub fn nursebot_bin() -> PathBuf {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| {
        if let Some(path) = std::env::var_os("NURSEBOT_BIN") {
            return PathBuf::from(path);
        }
        let exe = std::env::current_exe().expect("the test executable has a path");
        let here = exe.parent().expect("the executable is in a directory");
        if here.file_name().is_some_and(|d| d != "deps") {
            // A binary of this package (`nursebot-crash`) sits beside `nursebot` in
            // <target>/<profile>/.
            let sibling = here.join(format!("nursebot{}", std::env::consts::EXE_SUFFIX));
            assert!(
                sibling.exists(),
                "build the server first (cargo build -p nursebot-server), or set NURSEBOT_BIN"
            );
            return sibling;
        }
        // The test executable lives in <target>/<profile>/deps/.
        let profile_dir = exe
            .parent()
            .and_then(|deps| deps.parent())
            .expect("the test executable is in <target>/<profile>/deps");
        let target_dir = profile_dir.parent().expect("a target directory");
        let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
        // Built exactly as `cargo test --workspace` builds it (the whole workspace's features,
        // the dev-dependencies' included), so after the test command's own build this is a
        // no-op: the binary comes with the server's integration test `fuzz_regressions`. A plain
        // `cargo build` (or `--package nursebot-server`) resolves shared crates (rustls, tonic,
        // the server) to other features, and it and the test command rebuild them in turn.
        let status = Command::new(cargo)
            .args(["test", "--quiet", "--no-run", "--workspace"])
            .args(["--test", "fuzz_regressions"])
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
    // A command that refuses its flags or files exits before reading its input; the pipe then
    // breaks, and its exit status and stderr are the answer.
    if let Err(e) = child
        .stdin
        .take()
        .expect("stdin is piped")
        .write_all(stdin.as_bytes())
    {
        assert_eq!(
            e.kind(),
            std::io::ErrorKind::BrokenPipe,
            "writing nursebot's input: {e}"
        );
    }
    child.wait_with_output().expect("nursebot finishes")
}

/// Runs a `… create` command that prints a new token on its last line (`token create`,
/// `fleet token create`), failing the test with its stderr if it fails; the token.
pub fn created_token(args: &[&str]) -> String {
    let out = run(args, "");
    assert!(
        out.status.success(),
        "nursebot {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .last()
        .expect("the token on the last line")
        .trim()
        .to_string()
}

/// Makes a certificate and key with `nursebot cert self-signed` in `dir/name` for `localhost`
/// and `127.0.0.1`; returns (cert.pem, key.pem).
pub fn self_signed(dir: &Path, name: &str) -> (PathBuf, PathBuf) {
    let out = dir.join(name);
    let o = run(
        &[
            "cert",
            "self-signed",
            "--out",
            out.to_str().expect("a UTF-8 path"),
            "--host",
            "localhost",
            "--host",
            "127.0.0.1",
        ],
        "",
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    (out.join("cert.pem"), out.join("key.pem"))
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

/// A fresh, empty directory for one test. Prefer [`TempDir`], which removes it afterwards.
pub fn temp_dir(label: &str) -> PathBuf {
    static N: AtomicU64 = AtomicU64::new(0);
    let dir = std::env::temp_dir().join(format!(
        "nursebot-{label}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("a temporary directory");
    dir
}

/// A fresh temporary directory removed with everything in it when the guard is dropped, so a
/// test leaves nothing behind whether it passes or fails (a failing test unwinds through the
/// drop). `NURSEBOT_KEEP_TEST_DIRS=1` keeps them, to read a failed test's files.
#[derive(Debug)]
pub struct TempDir {
    path: PathBuf,
}

impl TempDir {
    /// A fresh, empty directory named after `label`.
    pub fn new(label: &str) -> Self {
        Self {
            path: temp_dir(label),
        }
    }

    /// The directory.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        if std::env::var_os("NURSEBOT_KEEP_TEST_DIRS").is_none() {
            let _ = std::fs::remove_dir_all(&self.path);
        }
    }
}

/// A running `nursebot serve` on free loopback ports.
pub struct TestServer {
    child: Option<Child>,
    /// REST address.
    pub http: SocketAddr,
    /// gRPC address.
    pub grpc: SocketAddr,
    /// The admin token printed on first start (empty on a restart).
    pub admin_token: String,
    /// The database file.
    pub db: PathBuf,
    /// The robot file the server runs with.
    pub robot_file: PathBuf,
    /// The test's directory.
    pub dir: PathBuf,
    /// What the server printed on stderr is collected here when it exits.
    pub stderr_path: PathBuf,
    /// What the server printed on stdout before its `nursebot listening` line.
    pub startup: Vec<String>,
    /// The temporary directory, removed when the last server started in it is dropped.
    guard: Option<std::sync::Arc<TempDir>>,
}

/// The shipped robot file with the loop's busy-wait off, and its real-time priority off unless
/// `realtime` (so many test servers share two cores).
fn test_robot_file(dir: &Path, realtime: bool) -> PathBuf {
    let text =
        std::fs::read_to_string(repo_root().join("config/robot.toml")).expect("config/robot.toml");
    let text = text
        .lines()
        .map(|l| {
            if l.starts_with("spin_us") {
                "spin_us = 0.0".to_string()
            } else if l.starts_with("realtime_priority") && !realtime {
                "realtime_priority = 0".to_string()
            } else {
                l.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("\n");
    let path = dir.join("robot.toml");
    std::fs::write(&path, text).expect("writing the test robot file");
    path
}

impl TestServer {
    /// Starts a server with a fresh database in a fresh temporary directory (removed when the
    /// server, and every restart of it, is dropped).
    pub fn start() -> Self {
        let dir = std::sync::Arc::new(TempDir::new("server"));
        let db = dir.path().join("nursebot.db");
        let mut server = Self::start_with(dir.path(), &db, None, &[]);
        server.guard = Some(dir);
        server
    }

    /// Starts a server with a fresh database that logs at `filter` (`RUST_LOG` syntax), for
    /// tests that read its log.
    pub fn start_logging(filter: &str) -> Self {
        let dir = std::sync::Arc::new(TempDir::new("server"));
        let db = dir.path().join("nursebot.db");
        let mut server = Self::start_with(dir.path(), &db, Some(filter), &[]);
        server.guard = Some(dir);
        server
    }

    /// Starts a server on an existing directory and database (a restart); the directory is the
    /// caller's to remove.
    pub fn start_on(dir: &Path, db: &Path) -> Self {
        Self::start_with(dir, db, None, &[])
    }

    /// Starts a server with a fresh database and these environment variables (a test hook).
    pub fn start_env(vars: &[(&str, &std::ffi::OsStr)]) -> Self {
        let dir = std::sync::Arc::new(TempDir::new("server"));
        let db = dir.path().join("nursebot.db");
        let mut server = Self::start_full(dir.path(), &db, None, &[], vars);
        server.guard = Some(dir);
        server
    }

    /// Starts a server with a hardware file (`--hardware`), on a directory and database.
    pub fn start_with_hardware(dir: &Path, db: &Path, hardware: &Path) -> Self {
        let hardware = hardware.to_str().expect("a UTF-8 hardware file path");
        Self::start_full(dir, db, None, &["--hardware", hardware], &[])
    }

    /// Starts this server again on its directory and database (stop or kill it first: a
    /// database takes one server at a time). The directory stays until both are dropped.
    pub fn restart(&self) -> Self {
        self.restart_with(&[])
    }

    /// As [`restart`](Self::restart), with more `serve` flags.
    pub fn restart_with(&self, extra: &[&str]) -> Self {
        let mut server = Self::start_with(&self.dir, &self.db, None, extra);
        server.guard = self.guard.clone();
        server
    }

    /// The server process's id, while it runs.
    pub fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(Child::id)
    }

    fn start_with(dir: &Path, db: &Path, log_filter: Option<&str>, extra: &[&str]) -> Self {
        Self::start_full(dir, db, log_filter, extra, &[])
    }

    /// Starts a server on an existing directory and database with more `serve` flags (TLS, a
    /// configuration file).
    pub fn start_with_args(dir: &Path, db: &Path, extra: &[std::ffi::OsString]) -> Self {
        let extra: Vec<&str> = extra
            .iter()
            .map(|a| a.to_str().expect("UTF-8 serve flags"))
            .collect();
        Self::start_full(dir, db, None, &extra, &[])
    }

    fn start_full(
        dir: &Path,
        db: &Path,
        log_filter: Option<&str>,
        extra: &[&str],
        vars: &[(&str, &std::ffi::OsStr)],
    ) -> Self {
        // With devices on a bus the robot runs at wall time against drives that do not wait: its
        // loop keeps its real-time priority, as on a robot (it sleeps between ticks, the
        // busy-wait stays off), so a fault's detection time is the bus's, not the scheduler's.
        let on_a_bus = extra.contains(&"--hardware");
        let robot_file = test_robot_file(dir, on_a_bus);
        let stderr_path = dir.join(format!(
            "stderr-{}.log",
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_nanos())
                .unwrap_or(0)
        ));
        let stderr = std::fs::File::create(&stderr_path).expect("a log file");
        let mut command = Command::new(nursebot_bin());
        if let Some(filter) = log_filter {
            command.env("RUST_LOG", filter);
        }
        for (k, v) in vars {
            command.env(k, v);
        }
        let mut child = command
            .args(SERVE_ON_FREE_PORTS)
            .arg(db)
            .arg("--robot")
            .arg(&robot_file)
            .args(extra)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(stderr)
            .spawn()
            .expect("nursebot serve starts");
        let stdout = child.stdout.take().expect("stdout is piped");
        let mut lines = BufReader::new(stdout).lines();
        let mut admin_token = String::new();
        let mut startup = Vec::new();
        let (http, grpc) = loop {
            let line = match lines.next() {
                Some(Ok(l)) => l,
                _ => panic!(
                    "the server exited before listening: {}",
                    std::fs::read_to_string(&stderr_path).unwrap_or_default()
                ),
            };
            if let Some(t) = line.strip_prefix("admin token: ") {
                admin_token = t.trim().to_string();
            }
            if let Some(rest) = line.strip_prefix("nursebot listening: ") {
                let mut http = None;
                let mut grpc = None;
                for part in rest.split_whitespace() {
                    if let Some(a) = part.strip_prefix("http=") {
                        http = a.parse().ok();
                    }
                    if let Some(a) = part.strip_prefix("grpc=") {
                        grpc = a.parse().ok();
                    }
                }
                break (
                    http.expect("an http address"),
                    grpc.expect("a grpc address"),
                );
            }
            startup.push(line);
        };
        // Keep draining stdout so the server never blocks on a full pipe.
        std::thread::spawn(move || for _ in lines {});
        Self {
            child: Some(child),
            http,
            grpc,
            admin_token,
            db: db.to_path_buf(),
            robot_file,
            dir: dir.to_path_buf(),
            stderr_path,
            startup,
            guard: None,
        }
    }

    /// `http://ADDR/PATH`.
    pub fn url(&self, path: &str) -> String {
        format!("http://{}{}", self.http, path)
    }

    /// `http://ADDR` of the gRPC listener.
    pub fn grpc_url(&self) -> String {
        format!("http://{}", self.grpc)
    }

    /// Creates a token of a role with `nursebot token create`.
    pub fn token(&self, role: &str, name: &str) -> String {
        created_token(&[
            "token",
            "create",
            "--role",
            role,
            "--name",
            name,
            "--db",
            self.db.to_str().expect("a UTF-8 path"),
        ])
    }

    /// A user's id, from `nursebot token list`.
    pub fn user_id(&self, name: &str) -> String {
        let db = self.db.to_str().expect("a UTF-8 path");
        let list = run(&["token", "list", "--db", db], "");
        String::from_utf8_lossy(&list.stdout)
            .lines()
            .find(|l| l.contains(name))
            .and_then(|l| l.split('\t').next())
            .unwrap_or_else(|| panic!("{name} in `token list`"))
            .to_string()
    }

    /// Revokes a user's tokens with `nursebot token revoke`.
    pub fn revoke(&self, name: &str) {
        let db = self.db.to_str().expect("a UTF-8 path");
        let out = run(&["token", "revoke", &self.user_id(name), "--db", db], "");
        assert!(out.status.success(), "{out:?}");
    }

    /// Kills the server with SIGKILL (no cleanup at all).
    pub fn kill9(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// Stops the server with SIGTERM and waits for it; returns whether it exited cleanly.
    pub fn terminate(&mut self) -> bool {
        match self.child.take() {
            Some(mut c) => {
                let _ = Command::new("kill")
                    .arg("-TERM")
                    .arg(c.id().to_string())
                    .status();
                c.wait().map(|s| s.success()).unwrap_or(false)
            }
            None => false,
        }
    }

    /// What the server logged.
    pub fn stderr(&self) -> String {
        std::fs::read_to_string(&self.stderr_path).unwrap_or_default()
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        self.kill9();
    }
}
