//! The load generator against a real server: a short paced run of mixed REST and gRPC reads and
//! commands while a transfer runs, with no request failing and the robot never stopping.

use nursebot_tests::TestServer;
use std::process::Command;

/// The `nursebot-load` binary Cargo built for this package's tests.
const LOAD_BIN: &str = env!("CARGO_BIN_EXE_nursebot-load");

#[test]
fn a_paced_mixed_load_while_a_transfer_runs_has_no_errors() {
    let server = TestServer::start();
    let out = Command::new(LOAD_BIN)
        .args(["--http", &server.http.to_string()])
        .args(["--grpc", &server.grpc.to_string()])
        .args(["--token", &server.admin_token])
        .args([
            "--rate",
            "300",
            "--seconds",
            "4",
            "--clients",
            "8",
            "--json",
        ])
        .output()
        .expect("nursebot-load runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_str(stdout.trim()).expect("one JSON report");
    assert_eq!(report["errors"], 0, "{report}");
    assert_eq!(report["transfers_started"], 1, "{report}");
    // Paced, not flooded: close to the rate asked for.
    let rate = report["requests_per_s"].as_f64().unwrap_or(0.0);
    assert!((200.0..=330.0).contains(&rate), "{report}");
    for name in [
        "REST GET /api/v1/transfers/{id}",
        "REST POST /api/v1/robot/heartbeat",
        "gRPC RobotControl/GetState",
        "gRPC Kinematics/Pose",
    ] {
        assert!(
            report["by_request"][name].as_u64().unwrap_or(0) > 0,
            "{name}: {report}"
        );
    }
    assert!(
        report["control_loop"]["ticks"].as_f64().unwrap_or(0.0) > 0.0,
        "{report}"
    );
    // No token in the server's log.
    assert!(!server.stderr().contains(&server.admin_token));
}
