//! The load generator against a real server: a short paced run of mixed REST and gRPC reads and
//! commands while a transfer runs, with no request failing and the robot never stopping; its
//! refusal of a robot that is busy; and the stall probe's report and argument checks.

use nursebot_tests::TestServer;
use nursebot_tests::rest::Client;
use std::process::Command;

/// The `nursebot-load` binary Cargo built for this package's tests.
const LOAD_BIN: &str = env!("CARGO_BIN_EXE_nursebot-load");
/// The `nursebot-stall-probe` binary.
const PROBE_BIN: &str = env!("CARGO_BIN_EXE_nursebot-stall-probe");
/// The paced run's rate, requests per second, and its clients.
const RATE: f64 = 300.0;
const CLIENTS: f64 = 8.0;

#[test]
fn a_paced_mixed_load_while_a_transfer_runs_has_no_errors() {
    let server = TestServer::start();
    let out = Command::new(LOAD_BIN)
        .args(["--http", &server.http.to_string()])
        .args(["--grpc", &server.grpc.to_string()])
        .args(["--token", &server.admin_token])
        .args([
            "--rate",
            &RATE.to_string(),
            "--seconds",
            "4",
            "--clients",
            &CLIENTS.to_string(),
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
    // The transfer in motion is finished before the tool lets go of the lease: it never leaves
    // the robot paused with someone in the sling.
    assert_eq!(report["robot_left"], "completed", "{report}");
    // Paced, not flooded: never more than the schedule allows (each client's next request is
    // due at most once per interval). A busy machine sends fewer; how many is a figure for the
    // benches, not a pass or fail here.
    let sent = report["requests_ok"].as_f64().unwrap_or(f64::INFINITY);
    let window_s = report["seconds"].as_f64().unwrap_or(0.0);
    assert!(sent <= RATE * window_s + CLIENTS, "{report}");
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

/// POSTs JSON as the admin and returns the reply's JSON.
fn post(server: &TestServer, path: &str, body: serde_json::Value) -> serde_json::Value {
    let r = Client::new(server).post(path, &server.admin_token, &body);
    assert!(
        (200..300).contains(&r.status),
        "POST {path}: {} {}",
        r.status,
        r.text
    );
    serde_json::from_str(&r.text).unwrap_or(serde_json::Value::Null)
}

#[test]
fn the_load_refuses_a_robot_with_a_transfer_already_in_progress() {
    let server = TestServer::start();
    let patient = post(
        &server,
        "/api/v1/patients",
        serde_json::json!({"ward_code": "W1-1", "height_mm": 1700, "weight_kg": 70}),
    )["id"]
        .clone();
    let lease = post(&server, "/api/v1/robot/lease", serde_json::json!({}))["lease_id"].clone();
    post(
        &server,
        "/api/v1/robot/transfers",
        serde_json::json!({"lease_id": lease, "patient_id": patient, "from": {"kind": "chair"}, "to": {"kind": "bed"}}),
    );
    let out = Command::new(LOAD_BIN)
        .args(["--http", &server.http.to_string()])
        .args(["--grpc", &server.grpc.to_string()])
        .args(["--token", &server.admin_token])
        .args(["--seconds", "1"])
        .output()
        .expect("nursebot-load runs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("not ready for a new transfer"), "{stderr}");
    // It refused before creating anything: the one patient is still the only one.
    let patients = Client::new(&server)
        .get("/api/v1/patients", &server.admin_token)
        .json();
    assert_eq!(
        patients["patients"].as_array().map(Vec::len),
        Some(1),
        "{patients}"
    );
}

#[test]
fn the_stall_probe_reports_every_threshold_and_refuses_bad_arguments() {
    // Priority 0: ordinary scheduling, so the test needs no privilege.
    let out = Command::new(PROBE_BIN)
        .args(["--seconds", "0.2", "--priority", "0"])
        .output()
        .expect("nursebot-stall-probe runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    assert!(stdout.starts_with("spun "), "{stdout}");
    for threshold in ["100", "500", "1000", "5000", "10000"] {
        assert!(
            stdout
                .lines()
                .any(|l| l.starts_with("gaps >=") && l.contains(&format!(" {threshold} µs:"))),
            "{threshold}: {stdout}"
        );
    }
    for (flag, value, limit) in [
        ("--seconds", "0", "between 0.1 and 3600"),
        ("--seconds", "NaN", "between 0.1 and 3600"),
        ("--priority", "120", "0 (ordinary) to 99"),
    ] {
        let out = Command::new(PROBE_BIN)
            .args([flag, value])
            .output()
            .expect("nursebot-stall-probe runs");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{flag} {value} was accepted");
        assert!(
            stderr.contains(flag) && stderr.contains(limit),
            "{flag} {value}: {stderr}"
        );
    }
}
