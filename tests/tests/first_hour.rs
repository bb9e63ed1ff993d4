//! A new user's first hour with the real binary: one server per database (a second `serve` on it
//! refuses, naming the first one's PID and the path), only `serve` creates a database (other
//! commands refuse a missing one with the absolute path), `serve` prints the absolute database
//! path and, when it prints no admin token, why and the command that makes one; and the words of
//! `--help`.

use nursebot_tests::{SERVE_ON_FREE_PORTS, TempDir, TestServer, run};

#[test]
fn a_second_server_on_the_same_database_refuses_naming_the_first_and_the_path() {
    let first = TestServer::start();
    let pid = first.pid().expect("the first server runs");
    let mut args = SERVE_ON_FREE_PORTS.to_vec();
    args.extend([
        first.db.to_str().unwrap(),
        "--robot",
        first.robot_file.to_str().unwrap(),
    ]);
    let out = run(&args, "");
    assert!(!out.status.success(), "the second server started");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains(&format!("PID {pid}")), "{stderr}");
    assert!(
        stderr.contains(&first.db.display().to_string()),
        "names the database: {stderr}"
    );
    // The first goes on serving: the second touched nothing.
    let health = ureq::get(&first.url("/healthz")).call();
    assert!(health.is_ok(), "the first server still answers");
}

#[test]
fn a_restart_after_the_server_is_killed_takes_the_database_again() {
    let mut first = TestServer::start();
    first.kill9();
    let second = first.restart();
    assert!(second.pid().is_some());
}

#[test]
fn commands_other_than_serve_refuse_a_missing_database_with_its_absolute_path() {
    let dir = TempDir::new("missing-db");
    let db = dir.path().join("elsewhere").join("nursebot.db");
    for args in [
        vec!["token", "list"],
        vec!["token", "create", "--role", "nurse", "--name", "Ward 3"],
        vec!["token", "revoke", "1"],
    ] {
        let mut args: Vec<&str> = args;
        args.extend(["--db", db.to_str().unwrap()]);
        let out = run(&args, "");
        assert!(!out.status.success(), "{args:?} succeeded");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            stderr.contains(&format!("no database at {}", db.display())),
            "{args:?}: {stderr}"
        );
        assert!(stderr.contains("nursebot serve"), "{args:?}: {stderr}");
        assert!(!db.exists(), "{args:?} created a database");
        assert!(
            !db.parent().unwrap().exists(),
            "{args:?} created a directory"
        );
    }
}

#[test]
fn a_relative_missing_database_is_reported_as_an_absolute_path() {
    let out = run(
        &["token", "list", "--db", "no-such-dir-nursebot/nursebot.db"],
        "",
    );
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    let expected = std::env::current_dir()
        .unwrap()
        .join("no-such-dir-nursebot/nursebot.db");
    assert!(stderr.contains(&expected.display().to_string()), "{stderr}");
}

#[test]
fn serve_prints_the_absolute_database_path_and_says_why_no_admin_token_on_a_restart() {
    let mut first = TestServer::start();
    let abs = std::path::absolute(&first.db).unwrap();
    assert!(
        first
            .startup
            .iter()
            .any(|l| l == &format!("database: {}", abs.display())),
        "{:?}",
        first.startup
    );
    assert!(!first.admin_token.is_empty(), "a first start prints one");
    first.kill9();
    let second = first.restart();
    assert!(second.admin_token.is_empty());
    let note = second.startup.join("\n");
    assert!(note.contains("no admin token printed"), "{note}");
    let command = format!(
        "nursebot token create --role admin --name NAME --db {}",
        abs.display()
    );
    assert!(note.contains(&command), "{note}");
    // The command it gives works as given (NAME filled in).
    let out = run(
        &[
            "token",
            "create",
            "--role",
            "admin",
            "--name",
            "Second admin",
            "--db",
            abs.to_str().unwrap(),
        ],
        "",
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn help_names_what_the_binary_is_and_one_robot_file_flag() {
    let out = run(&["--help"], "");
    let help = String::from_utf8_lossy(&out.stdout);
    let top = help.lines().next().unwrap_or_default();
    assert!(!top.contains("later"), "{top}");
    assert!(top.contains("server"), "{top}");
    for command in ["serve", "simulate", "workspace"] {
        let out = run(&[command, "--help"], "");
        let help = String::from_utf8_lossy(&out.stdout);
        assert!(help.contains("--robot <FILE>"), "{command}: {help}");
        assert!(!help.contains("--config "), "{command}: {help}");
    }
    let out = run(&["pose", "--help"], "");
    let help = String::from_utf8_lossy(&out.stdout);
    assert!(!help.contains("[4]"), "{help}");
    assert!(help.contains("[L1,L2,L3,L4]"), "{help}");
}

#[test]
fn serve_still_takes_the_old_config_flag() {
    // `--config` was the robot file's name for `serve`; scripts that use it keep working.
    let out = run(&["serve", "--config", "/nonexistent/robot.toml"], "");
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("cannot read the robot file /nonexistent/robot.toml"),
        "{stderr}"
    );
}
