//! `nursebot simulate`, the public contract engineers script against: run as the real binary.

use nursebot_tests::run;
use serde_json::Value;

fn simulate(args: &[&str]) -> (std::process::Output, Value) {
    let mut all = vec!["simulate"];
    all.extend_from_slice(args);
    all.push("--json");
    let out = run(&all, "");
    let report = serde_json::from_slice(&out.stdout).unwrap_or(Value::Null);
    (out, report)
}

#[test]
fn a_transfer_completes_and_reports_every_field_engineers_read() {
    let (out, r) = simulate(&[
        "--height-mm",
        "1700",
        "--weight-kg",
        "72",
        "--from",
        "wheelchair:480",
        "--to",
        "bed",
        "--distance-m",
        "1.5",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(r["outcome"], "completed");
    assert_eq!(r["fault"], Value::Null);
    assert_eq!(r["from"]["kind"], "wheelchair");
    assert_eq!(r["from"]["seat_mm"], 480.0);
    assert_eq!(r["rate_hz"], 1000.0);
    assert!(r["ticks"].as_u64().unwrap() > 10_000);
    assert!(r["sim_time_s"].as_f64().unwrap() > 10.0);
    assert!(r["wall_time_s"].as_f64().unwrap() > 0.0);
    let names: Vec<&str> = r["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["approach", "lift", "steady_transport", "lower"]);
    for key in ["max_force_n", "min_force_n", "min_length_m", "max_length_m"] {
        assert_eq!(r["rods"][key].as_array().unwrap().len(), 4, "{key}");
    }
    assert!(r["rods"]["max_speed_m_s"].as_f64().unwrap() <= 0.007);
    assert!(r["rods"]["max_force_step_n"].as_f64().is_some());
    assert!(r["max_joint_deg"].as_f64().unwrap() <= 25.0);
    let lo = r["body_angle_deg"]["steady_min"].as_f64().unwrap();
    let hi = r["body_angle_deg"]["steady_max"].as_f64().unwrap();
    assert!(lo >= 10.0 && hi <= 25.0, "{lo}..{hi}");
    for stage in ["starting", "lifting", "steady", "lowering"] {
        for key in [
            "peak_kpa",
            "min_kpa",
            "max_variation_kpa",
            "mean_rate_kpa_s",
        ] {
            assert!(
                r["pressure"][stage][key].as_f64().is_some(),
                "{stage}.{key}"
            );
        }
    }
    assert_eq!(r["motion_after_rest_mm"], 0.0);
}

#[test]
fn a_fault_is_reported_with_its_detection_and_stop() {
    let (out, r) = simulate(&[
        "--height-mm",
        "1750",
        "--weight-kg",
        "78",
        "--fault",
        "rod-stall:2@45",
        "--seed",
        "3",
    ]);
    assert!(out.status.success());
    assert_eq!(r["outcome"], "held");
    let f = &r["fault"];
    assert_eq!(f["code"], "rod_stall");
    assert_eq!(f["injected_at_s"], 45.0);
    let matters = f["matters_at_s"].as_f64().unwrap();
    let detected = f["detected_at_s"].as_f64().unwrap();
    assert!(detected - matters <= 0.25, "{f}");
    assert!(f["stop_commanded_within_ticks"].as_u64().unwrap() <= 2);
    assert!(f["at_rest_at_s"].as_f64().unwrap() - detected <= 1.0);
    assert!(r["motion_after_rest_mm"].as_f64().unwrap() < 0.01);
}

#[test]
fn the_same_seed_gives_the_same_report_wall_time_aside() {
    let args = [
        "--height-mm",
        "1650",
        "--weight-kg",
        "55",
        "--seed",
        "9",
        "--fault",
        "estop@40",
    ];
    let (_, mut a) = simulate(&args);
    let (_, mut b) = simulate(&args);
    a["wall_time_s"] = Value::Null;
    b["wall_time_s"] = Value::Null;
    assert_eq!(a, b);
}

#[test]
fn refused_input_exits_non_zero_naming_the_flag_and_its_limit() {
    let cases: [(&[&str], &str); 6] = [
        (&["--height-mm", "1400", "--weight-kg", "70"], "--height-mm"),
        (&["--height-mm", "1700", "--weight-kg", "95"], "50–90 kg"),
        (
            &[
                "--height-mm",
                "1700",
                "--weight-kg",
                "70",
                "--to",
                "bed:900",
            ],
            "--to",
        ),
        (
            &[
                "--height-mm",
                "1700",
                "--weight-kg",
                "70",
                "--from",
                "hammock",
            ],
            "unknown surface",
        ),
        (
            &[
                "--height-mm",
                "1700",
                "--weight-kg",
                "70",
                "--fault",
                "rod-stall:7@3",
            ],
            "1 to 4",
        ),
        (
            &["--height-mm", "1700", "--weight-kg", "70", "--rate-hz", "5"],
            "--rate-hz",
        ),
    ];
    for (args, needle) in cases {
        let (out, _) = simulate(args);
        assert!(!out.status.success(), "{args:?}");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(stderr.contains(needle), "{args:?}: {stderr}");
    }
}

#[test]
fn telemetry_is_written_as_csv_with_a_row_per_tick() {
    let dir = nursebot_tests::TempDir::new("telemetry");
    let path = dir.path().join("telemetry.csv");
    let (out, r) = simulate(&[
        "--height-mm",
        "1550",
        "--weight-kg",
        "60",
        "--distance-m",
        "0.5",
        "--telemetry",
        path.to_str().unwrap(),
    ]);
    assert!(out.status.success());
    let text = std::fs::read_to_string(&path).unwrap();
    let mut lines = text.lines();
    let header = lines.next().unwrap();
    // The time column has the server's telemetry CSV's name.
    assert!(
        header.starts_with("tick,robot_time_s,phase,stage"),
        "{header}"
    );
    let columns = header.split(',').count();
    let rows: Vec<&str> = lines.collect();
    assert_eq!(
        rows.len() as u64 + r["telemetry_dropped"].as_u64().unwrap(),
        r["ticks"].as_u64().unwrap()
    );
    assert!(rows.iter().all(|l| l.split(',').count() == columns));
    assert!(rows.iter().any(|l| l.contains(",steady_transport,steady,")));
}

#[test]
fn a_refused_transfer_reports_null_where_nothing_was_computed_and_says_by_how_much() {
    let (out, r) = simulate(&[
        "--height-mm",
        "1700",
        "--weight-kg",
        "70",
        "--from",
        "bed:700",
    ]);
    assert_eq!(out.status.code(), Some(1));
    assert_eq!(r["outcome"], "refused");
    for key in [
        "max_force_n",
        "min_force_n",
        "max_speed_m_s",
        "max_force_step_n",
        "min_length_m",
        "max_length_m",
    ] {
        assert_eq!(r["rods"][key], Value::Null, "rods.{key}: {r}");
    }
    assert_eq!(r["max_joint_deg"], Value::Null);
    let why = r["refused"].as_str().unwrap();
    assert!(
        why.contains(" above ") || why.contains(" below "),
        "says by how much: {why}"
    );
}

#[test]
fn the_readable_report_names_the_outcome_and_the_stages() {
    let out = run(
        &[
            "simulate",
            "--height-mm",
            "1800",
            "--weight-kg",
            "85",
            "--from",
            "sofa",
            "--to",
            "commode",
        ],
        "",
    );
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("Outcome: completed"), "{text}");
    assert!(text.contains("steady_transport"));
    assert!(text.contains("Back pressure"));
}

#[test]
fn the_patient_varies_by_default_the_report_gives_the_draws_and_off_is_the_one_entered() {
    let base = ["--height-mm", "1700", "--weight-kg", "72", "--seed", "4"];
    let (out, on) = simulate(&base);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(on["outcome"], "completed");
    let v = &on["patient_variation"];
    assert_eq!(v["on"], true, "{v}");
    let factor = v["weight_factor"].as_f64().unwrap();
    assert!((factor - 1.0).abs() <= 0.10 && factor != 1.0, "{v}");
    assert!(
        v["contact_offset_mm"].as_f64().unwrap().abs() <= 30.0,
        "{v}"
    );
    assert_eq!(v["com_offset_mm"].as_array().unwrap().len(), 3, "{v}");
    // The robot weighed the real person, not the entry.
    let true_kg = v["true_weight_kg"].as_f64().unwrap();
    let measured = on["measured_load_kg"].as_f64().unwrap();
    assert!(
        (measured - true_kg).abs() < 0.03 * true_kg,
        "{measured} vs {true_kg}"
    );

    let mut off_args = base.to_vec();
    off_args.extend(["--patient-variation", "off"]);
    let (out, off) = simulate(&off_args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v = &off["patient_variation"];
    assert_eq!(v["on"], false, "{v}");
    assert_eq!(v["weight_factor"], 1.0, "{v}");
    assert_eq!(v["true_weight_kg"], 72.0, "{v}");

    let mut bad = base.to_vec();
    bad.extend(["--patient-variation", "maybe"]);
    let (out, _) = simulate(&bad);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("--patient-variation"), "{stderr}");
}
