//! The command-line contract engineers script against: `nursebot pose`, `fk` and `workspace`,
//! run as the real binary with JSON lines on stdin.

use nursebot_tests::{json_lines, repo_root, run};
use serde_json::Value;

fn shipped_mechanism() -> String {
    std::fs::read_to_string(repo_root().join("config/mechanism.toml")).unwrap()
}

/// A file in a temporary directory of its own, removed with it when dropped.
struct TempFile {
    _dir: nursebot_tests::TempDir,
    path: std::path::PathBuf,
}

fn temp_file(name: &str, text: &str) -> TempFile {
    let dir = nursebot_tests::TempDir::new("cli");
    let path = dir.path().join(name);
    std::fs::write(&path, text).unwrap();
    TempFile { _dir: dir, path }
}

fn four(v: &Value) -> [f64; 4] {
    let a = v.as_array().unwrap_or_else(|| panic!("not an array: {v}"));
    assert_eq!(a.len(), 4);
    std::array::from_fn(|i| a[i].as_f64().unwrap())
}

#[test]
fn pose_answers_each_line_with_legs_in_order() {
    let out = run(
        &["pose"],
        "{\"x_m\":0,\"z_m\":0.46,\"pitch_deg\":0}\n{\"x_m\":0.1,\"z_m\":0.5,\"pitch_deg\":5,\"yaw_deg\":0,\"payload_kg\":80}\n",
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines = json_lines(&out);
    assert_eq!(lines.len(), 2);
    let home = &lines[0];
    let rods = four(&home["rod_lengths_m"]);
    // Legs 1 and 3 are the sagittal pair, 2 and 4 the mirrored skewed pair.
    assert!((rods[1] - rods[3]).abs() < 1e-12);
    assert!((rods[0] - rods[1]).abs() > 1e-3);
    assert_eq!(four(&home["u_joint_deg"]), [0.0; 4]);
    assert_eq!(home["within_limits"], true);
    assert_eq!(home["violations"], Value::Array(vec![]));
    assert!(home["condition_number"].as_f64().unwrap() >= 1.0);
    let loaded = four(&lines[1]["rod_forces_n"]);
    assert!(loaded.iter().sum::<f64>() > four(&home["rod_forces_n"]).iter().sum::<f64>());
}

#[test]
fn pose_lists_every_violated_limit() {
    let out = run(&["pose"], "{\"x_m\":0,\"z_m\":0.75,\"pitch_deg\":30}\n");
    let line = &json_lines(&out)[0];
    assert_eq!(line["within_limits"], false);
    let constraints: Vec<&str> = line["violations"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v["constraint"].as_str().unwrap())
        .collect();
    assert!(constraints.contains(&"rod_max_m"), "{constraints:?}");
    assert!(constraints.contains(&"joint_max_deg"), "{constraints:?}");
    let first = &line["violations"][0];
    assert!(first["leg"].as_u64().is_some() && first["limit"].as_f64().is_some());
    // A limit violation is an answer, not a failed line.
    assert!(out.status.success());
}

#[test]
fn a_malformed_line_is_answered_in_place_and_the_rest_still_are() {
    let input = "{\"x_m\":0,\"z_m\":0.46,\"pitch_deg\":0}\n{oops\n{\"x_m\":0,\"z_m\":0.46,\"pich_deg\":0}\n{\"x_m\":\"left\",\"z_m\":0.46,\"pitch_deg\":0}\n{\"x_m\":0,\"z_m\":0.46,\"pitch_deg\":0}\n";
    let out = run(&["pose"], input);
    assert!(!out.status.success());
    let lines = json_lines(&out);
    assert_eq!(lines.len(), 5);
    assert!(lines[0]["rod_lengths_m"].is_array());
    assert_eq!(lines[1]["line"], 2);
    assert!(
        lines[1]["error"]
            .as_str()
            .unwrap()
            .contains("malformed JSON")
    );
    assert_eq!(lines[2]["line"], 3);
    assert!(lines[2]["error"].as_str().unwrap().contains("pich_deg"));
    assert!(lines[3]["error"].as_str().unwrap().contains("`x_m`"));
    assert!(lines[4]["rod_lengths_m"].is_array());
}

#[test]
fn the_papers_radial_layout_is_reported_singular_not_answered_with_huge_forces() {
    let file = temp_file(
        "radial.toml",
        &shipped_mechanism().replace("skew_deg = 45.0", "skew_deg = 0.0"),
    );
    let out = run(
        &["pose", "--mechanism", file.path.to_str().unwrap()],
        "{\"x_m\":0,\"z_m\":0.46,\"pitch_deg\":0,\"payload_kg\":90}\n",
    );
    let line = &json_lines(&out)[0];
    assert_eq!(line["rod_forces_n"], Value::Null);
    assert!(
        line["rod_forces_error"]
            .as_str()
            .unwrap()
            .contains("singular")
    );
    assert_eq!(line["within_limits"], false);
    assert!(
        line["violations"]
            .as_array()
            .unwrap()
            .iter()
            .any(|v| v["constraint"] == "condition_max")
    );
}

#[test]
fn fk_inverts_pose() {
    let pose = run(
        &["pose"],
        "{\"x_m\":0.08,\"z_m\":0.49,\"pitch_deg\":4,\"yaw_deg\":3}\n",
    );
    let rods = json_lines(&pose)[0]["rod_lengths_m"].clone();
    let input = format!(
        "{{\"rod_lengths_m\":{rods}}}\n{{\"rod_lengths_m\":{rods},\"guess\":{{\"x_m\":0.07,\"z_m\":0.48,\"pitch_deg\":3}}}}\n"
    );
    let out = run(&["fk"], &input);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for line in json_lines(&out) {
        assert!(
            (line["x_m"].as_f64().unwrap() - 0.08).abs() < 1e-7,
            "{line}"
        );
        assert!((line["z_m"].as_f64().unwrap() - 0.49).abs() < 1e-7);
        assert!((line["pitch_deg"].as_f64().unwrap() - 4.0).abs() < 1e-5);
        assert!((line["yaw_deg"].as_f64().unwrap() - 3.0).abs() < 1e-5);
        assert!(line["iterations"].as_u64().unwrap() > 0);
        assert!(line["y_m"].is_number());
    }
}

#[test]
fn fk_failures_are_errors_in_place_with_a_failing_exit_status() {
    let input = "{\"rod_lengths_m\":[0.45,0.45,0.9,0.45]}\n{\"rod_lengths_m\":[0.45,0.45]}\n{\"rod_lengths_m\":[0.48,0.52,0.48,0.52]}\n";
    let out = run(&["fk"], input);
    assert_eq!(out.status.code(), Some(1));
    let lines = json_lines(&out);
    assert_eq!(lines.len(), 3);
    assert!(
        lines[0]["error"]
            .as_str()
            .unwrap()
            .contains("rod_lengths_m[2]"),
        "{}",
        lines[0]
    );
    assert_eq!(lines[1]["line"], 2);
    assert!(lines[2]["z_m"].as_f64().unwrap() > 0.0);
}

#[test]
fn a_bad_mechanism_file_exits_naming_the_key() {
    let cases = [
        (
            shipped_mechanism().replace("rod_min_m = 0.320", ""),
            "rod_min_m",
        ),
        (
            shipped_mechanism().replace("[mass]", "[mass]\nsling_colour = 1.0"),
            "sling_colour",
        ),
        (
            shipped_mechanism().replace("joint_max_deg = 25.0", "joint_max_deg = 250.0"),
            "limits.joint_max_deg",
        ),
        (
            format!("{}\n[slide]\ntravel_mm = 450.0\n", shipped_mechanism()),
            "slide",
        ),
    ];
    for (i, (text, key)) in cases.iter().enumerate() {
        let file = temp_file(&format!("bad{i}.toml"), text);
        let out = run(
            &["pose", "--mechanism", file.path.to_str().unwrap()],
            "{\"x_m\":0,\"z_m\":0.46,\"pitch_deg\":0}\n",
        );
        assert!(!out.status.success());
        assert!(out.stdout.is_empty());
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(stderr.contains(key), "case {i}: {stderr}");
    }
    let out = run(&["fk", "--mechanism", "/nonexistent/mechanism.toml"], "");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/mechanism.toml"));
}

#[test]
fn workspace_json_reports_the_band_the_volume_the_cylinder_and_the_system_verdict() {
    let out = run(&["workspace", "--step-mm", "20", "--json"], "");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // No progress bar when stderr is not a terminal.
    assert!(out.stderr.is_empty());
    let report: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["step_mm"], 20.0);
    let sagittal = report["sagittal"].as_array().unwrap();
    assert_eq!(sagittal.len(), 16);
    assert_eq!(sagittal[0]["body_angle_deg"], 10.0);
    assert!(sagittal.iter().all(|s| s["points"].as_u64().unwrap() > 0));
    let position = &report["position"];
    assert!(position["volume_m3"].as_f64().unwrap() > 0.0);
    assert!(
        position["inscribed_cylinder"]["diameter_m"]
            .as_f64()
            .unwrap()
            > 0.0
    );
    let system = &report["system"];
    assert_eq!(system["required_horizontal_m"], 0.64);
    assert_eq!(system["covers_all"], true);
    assert_eq!(system["spreader_alone_covers_all"], false);
    assert_eq!(system["angles"].as_array().unwrap().len(), 16);
}

#[test]
fn workspace_prints_a_readable_table_by_default() {
    let out = run(&["workspace", "--step-mm", "25"], "");
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("Sagittal region"));
    assert!(text.contains("largest inscribed upright cylinder"));
    assert!(text.contains("Minimum trajectory range: covered at every body angle"));
}

#[test]
fn workspace_refuses_a_step_outside_its_range() {
    let out = run(&["workspace", "--step-mm", "0.1"], "");
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("step_mm") && stderr.contains("1 to 100 mm"),
        "{stderr}"
    );
}
