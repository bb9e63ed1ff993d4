//! Retention with the real binary: `nursebot prune` deletes the raw telemetry and pressure maps of
//! finished transfers older than the cutoff, keeps the transfer, its summaries, its survey and
//! the event log, leaves a transfer under way alone, gives the space back, and is refused while
//! a server runs on the database; a server started with `--retain-raw-days 0` prunes by itself.

use nursebot_server::db::{Db, PressureMapRow, StoredAxes, TelemetryRow};
use nursebot_server::records::{ComfortLevel, EventKind, NewPatient, NewSurvey, Records, WardCode};
use nursebot_server::retention;
use nursebot_tests::{TestServer, run};
use robot_core::control::StageSummary;
use robot_core::plan::Stage;
use std::time::{Duration, Instant};

/// Stores a transfer with a stage summary, an event, 2000 telemetry rows and 200 maps; finished
/// (with a survey) or still in progress.
async fn stored_transfer(db: &Db, finished: bool) -> i64 {
    let patient = db
        .insert_patient(&NewPatient {
            ward_code: WardCode::parse("W3-01").unwrap(),
            height_mm: 1700.0,
            weight_kg: 70.0,
        })
        .await
        .unwrap();
    let id = db
        .create_transfer(
            patient.id,
            ("chair", 450.0),
            ("bed", 550.0),
            2.0,
            40.0,
            None,
        )
        .await
        .unwrap();
    let rows: Vec<TelemetryRow> = (0..2000)
        .map(|k| TelemetryRow {
            tick: k * 20,
            robot_time_s: k as f64 * 0.02,
            phase: "lift".into(),
            stage: Some("lift".into()),
            rod_lengths_m: [0.5; 4],
            rod_forces_n: [300.0; 4],
            axes: StoredAxes::default(),
            body_angle_deg: 20.0,
            pressure_peak_kpa: 5.0,
            pressure_mean_kpa: 2.0,
        })
        .collect();
    db.insert_telemetry(id, &rows).await.unwrap();
    let maps: Vec<PressureMapRow> = (0..200)
        .map(|k| PressureMapRow {
            tick: k * 100,
            robot_time_s: k as f64 * 0.1,
            survey_stage: Some("lifting".into()),
            rows: 16,
            cols: 16,
            centi_kpa: vec![7; 512],
        })
        .collect();
    db.insert_pressure_maps(id, &maps).await.unwrap();
    db.store_stage_summary(
        id,
        &StageSummary {
            stage: Stage::Lift,
            start_s: 0.0,
            end_s: 40.0,
            max_force_n: [400.0; 4],
            min_force_n: [200.0; 4],
            body_angle_rad: (10.0_f64.to_radians(), 25.0_f64.to_radians()),
        },
    )
    .await
    .unwrap();
    db.log_event(
        Some(id),
        EventKind::Phase,
        "lift",
        &serde_json::json!({}),
        None,
        Some(1.0),
    )
    .await
    .unwrap();
    if finished {
        db.set_outcome(id, "completed").await.unwrap();
        db.store_survey(&NewSurvey {
            transfer_id: id,
            nurse_id: None,
            answers: [ComfortLevel::Comfortable; 5],
            comment: String::new(),
        })
        .await
        .unwrap();
    }
    id
}

fn prune(db: &std::path::Path) -> std::process::Output {
    run(
        &[
            "prune",
            "--older-than-days",
            "0",
            "--db",
            db.to_str().unwrap(),
        ],
        "",
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn prune_deletes_old_raw_data_keeps_the_record_and_gives_the_space_back() {
    let mut server = TestServer::start();
    server.kill9();
    let db = Db::open(&server.db).await.unwrap();
    let done = stored_transfer(&db, true).await;
    let under_way = stored_transfer(&db, false).await;
    db.close().await;
    let before = std::fs::metadata(&server.db).unwrap().len();

    let out = prune(&server.db);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("pruned the raw data of 1 transfers")
            && stdout.contains("2000 telemetry rows, 200 pressure maps"),
        "{stdout}"
    );

    let db = Db::open(&server.db).await.unwrap();
    assert!(db.telemetry(done).await.unwrap().is_empty());
    assert_eq!(db.pressure_map_count(done).await.unwrap(), 0);
    // What a review needs stays.
    assert_eq!(db.transfer(done).await.unwrap().outcome, "completed");
    assert_eq!(db.stage_summaries(done).await.unwrap().len(), 1);
    assert!(db.survey(done).await.unwrap().is_some());
    assert_eq!(db.events(done).await.unwrap().len(), 1);
    let (_, telemetry, maps) = retention::pruned(&db, done).await.unwrap().unwrap();
    assert_eq!((telemetry, maps), (2000, 200));
    // A transfer under way is never touched.
    assert_eq!(db.telemetry(under_way).await.unwrap().len(), 2000);
    assert_eq!(db.pressure_map_count(under_way).await.unwrap(), 200);
    assert_eq!(retention::pruned(&db, under_way).await.unwrap(), None);
    db.close().await;
    let after = std::fs::metadata(&server.db).unwrap().len();
    assert!(after < before, "the file shrank: {before} -> {after} bytes");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn prune_is_refused_while_a_server_runs_and_the_server_prunes_by_itself() {
    let mut server = TestServer::start();
    server.kill9();
    let db = Db::open(&server.db).await.unwrap();
    let done = stored_transfer(&db, true).await;
    db.close().await;

    // A server keeping everything for ever touches nothing; prune is refused while it runs.
    let mut keeping = server.restart_with(&["--retain-raw-days", "forever"]);
    let out = prune(&server.db);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("prunes its own database"), "{stderr}");
    assert!(
        stderr.contains(&format!("PID {}", keeping.pid().unwrap())),
        "{stderr}"
    );
    let db = Db::open(&server.db).await.unwrap();
    assert_eq!(db.telemetry(done).await.unwrap().len(), 2000);
    db.close().await;
    keeping.kill9();

    // A server with a retention of 0 days prunes every finished transfer's raw data at start.
    let _pruning = server.restart_with(&["--retain-raw-days", "0"]);
    let db = Db::open(&server.db).await.unwrap();
    let until = Instant::now() + Duration::from_secs(30);
    while retention::pruned(&db, done).await.unwrap().is_none() {
        assert!(Instant::now() < until, "the server did not prune");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(db.telemetry(done).await.unwrap().is_empty());
    assert_eq!(db.stage_summaries(done).await.unwrap().len(), 1);
    db.close().await;
}

#[test]
fn a_bad_retention_is_refused_naming_the_flag_and_the_limit() {
    let out = run(&["serve", "--retain-raw-days", "soon"], "");
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("--retain-raw-days") && stderr.contains("0–36500"),
        "{stderr}"
    );
}
