//! The server's life: SIGKILLs at five moments of transfers on one database, each followed by a
//! restart and the checks of `nursebot_tests::crash` (records intact, the transfer in motion
//! marked interrupted, recovery required exactly when a person may be in the sling, and the
//! recovery lowering working; `scripts/crash-trials.sh` runs twenty at random), and a clean SIGTERM
//! shutdown.

use nursebot_server::db::Db;
use nursebot_server::proto::{Phase, RobotState, SetSpeedRequest};
use nursebot_tests::TestServer;
use nursebot_tests::crash::{CrashRun, TrialPlan};
use nursebot_tests::rpc::{
    Clients, Drive, clients, create_patient, drive, start_chair_to_bed, state,
};
use std::time::{Duration, Instant};

/// How far into the lift, in robot time, a kill lands: the person is off the seat.
const INTO_THE_LIFT_S: f64 = 3.0;

/// Starts a transfer at a speed factor and drives it into the lift; returns the lease, the
/// transfer id and the last state seen.
async fn into_the_lift(server: &TestServer, factor: f64) -> (Clients, String, i64, RobotState) {
    let nurse = server.token("nurse", "Nurse A");
    let engineer = server.token("engineer", "Engineer B");
    let mut eng = clients(server, &engineer).await;
    eng.sim
        .set_speed(SetSpeedRequest {
            factor,
            as_fast_as_possible: false,
        })
        .await
        .unwrap();
    let mut c = clients(server, &nurse).await;
    let patient = create_patient(&mut c.records).await;
    let (lease, transfer_id) = start_chair_to_bed(&mut c.control, patient, Some(1.5)).await;
    let lifting = drive(
        &mut c.control,
        &lease,
        Drive::CONFIRMING,
        Duration::from_secs(60),
        |s| s.phase == Phase::Lift as i32,
    )
    .await;
    // Well into the lift: the person is off the seat.
    let last = drive(
        &mut c.control,
        &lease,
        Drive::CONFIRMING,
        Duration::from_secs(60),
        |s| {
            s.phase != Phase::Lift as i32
                || s.robot_time_s >= lifting.robot_time_s + INTO_THE_LIFT_S
        },
    )
    .await;
    assert_eq!(last.phase, Phase::Lift as i32, "{}", last.phase_name);
    (c, lease, transfer_id, last)
}

/// Simulated time at ten times real time: a transfer takes about ten seconds.
const SPEED_FACTOR: f64 = 10.0;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kills_at_five_moments_lose_nothing_acknowledged_and_the_robot_recovers() {
    let mut run = CrashRun::start().await.unwrap();
    let plans = [
        // In the approach: nobody in the sling, so no recovery.
        TrialPlan {
            kill_at_fraction: 0.2,
            speed_factor: SPEED_FACTOR,
            fault: None,
        },
        // Mid-lift: the person is off the seat.
        TrialPlan {
            kill_at_fraction: 0.5,
            speed_factor: SPEED_FACTOR,
            fault: None,
        },
        // An overload in transport holds the robot with the person in the sling.
        TrialPlan {
            kill_at_fraction: 0.8,
            speed_factor: SPEED_FACTOR,
            fault: Some(("overload:1".into(), 0.7)),
        },
        // An emergency stop in the approach: the person is still seated, so no recovery, and
        // the next trial's transfer shows the restarted robot is ready.
        TrialPlan {
            kill_at_fraction: 0.25,
            speed_factor: SPEED_FACTOR,
            fault: Some(("estop".into(), 0.1)),
        },
        // Just after completion and the survey.
        TrialPlan {
            kill_at_fraction: 1.1,
            speed_factor: SPEED_FACTOR,
            fault: None,
        },
    ];
    let mut reports = Vec::new();
    for plan in &plans {
        let report = run
            .trial(plan)
            .await
            .unwrap_or_else(|e| panic!("{plan:?}: {e}"));
        reports.push(report);
    }
    let required: Vec<bool> = reports.iter().map(|r| r.recovery_required).collect();
    assert_eq!(required, [false, true, true, false, false], "{reports:#?}");
    assert_eq!(reports[2].fault_seen.as_deref(), Some("overload"));
    assert_eq!(
        reports[3].phase_at_kill, "emergency_stopped",
        "{reports:#?}"
    );
    assert!(reports[..4].iter().all(|r| r.telemetry_lost_s.is_some()));
    assert_eq!(reports[4].phase_at_kill, "completed");
    assert_eq!(reports[4].surveys_intact, 1);
    assert_eq!(reports[4].transfers_intact, 5);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_brings_the_robot_to_a_braked_hold_and_closes_cleanly() {
    let mut server = TestServer::start();
    let (_c, _lease, transfer_id, _) = into_the_lift(&server, 5.0).await;
    assert!(
        server.terminate(),
        "the server exits cleanly on SIGTERM: {}",
        server.stderr()
    );
    let db = Db::open(&server.db).await.unwrap();
    assert_eq!(db.integrity_check().await.unwrap(), "ok");
    let events = db.events(transfer_id).await.unwrap();
    // It paused (ramped down and braked) before stopping.
    assert!(
        events
            .iter()
            .any(|e| e.kind == "phase" && e.name == "paused"),
        "{events:?}"
    );
    assert!(server.stderr().contains("braked hold"));
}

/// A SIGTERM the moment the server says it is listening (a service manager stopping it during
/// its start) is a clean stop, not the signal's default kill: the handlers are installed before
/// the line is written.
#[test]
fn a_sigterm_right_after_the_server_says_it_listens_is_a_clean_stop() {
    for attempt in 1..=5 {
        let mut server = TestServer::start();
        assert!(
            server.terminate(),
            "attempt {attempt}: the server exits cleanly on an early SIGTERM: {}",
            server.stderr()
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_rods_duty_budget_survives_a_restart() {
    let mut server = TestServer::start();
    let (mut c, _lease, _transfer_id, _) = into_the_lift(&server, 5.0).await;
    let before = state(&mut c.control).await;
    assert_eq!(before.rod_duty_used_s.len(), 4, "{before:?}");
    assert_eq!(before.rod_duty_left_s.len(), 4, "{before:?}");
    assert!(
        before.rod_duty_used_s.iter().sum::<f64>() > 0.5,
        "the rods ran: {:?}",
        before.rod_duty_used_s
    );
    for i in 0..4 {
        let sum = before.rod_duty_used_s[i] + before.rod_duty_left_s[i];
        assert!((sum - before.rod_duty_budget_s).abs() < 1e-9, "{before:?}");
    }
    let before_at = Instant::now();
    assert!(server.terminate(), "{}", server.stderr());
    let stopped = Instant::now();
    let duty = robot_core::RobotParams::shipped().duty;
    let drain_per_s = duty.on_time_max_s / duty.off_time_s;
    // Saved on the way down: what the state showed before, less at most the rest since (the
    // shutdown pauses the rods; robot time runs at 5x, plus a second of slack), more for any
    // motion after it.
    let rested_robot_s = (stopped - before_at).as_secs_f64() * 5.0 + 1.0;
    let saved = {
        let db = Db::open(&server.db).await.unwrap();
        let saved = db.rod_duty().await.unwrap().expect("the budget was saved");
        db.close().await;
        saved
    };
    for i in 0..4 {
        assert!(
            saved.used_s[i] + drain_per_s * rested_robot_s >= before.rod_duty_used_s[i],
            "rod {}: saved {:?}, before {:?}",
            i + 1,
            saved.used_s,
            before.rod_duty_used_s
        );
    }
    let again = TestServer::start_on(&server.dir, &server.db);
    let nurse = again.token("nurse", "Nurse C");
    let mut c = clients(&again, &nurse).await;
    let after = state(&mut c.control).await;
    // The rods rested while the server was down, at the rated rate and no faster.
    let rested_s = stopped.elapsed().as_secs_f64();
    for i in 0..4 {
        let (s, a) = (saved.used_s[i], after.rod_duty_used_s[i]);
        assert!(a <= s + 1e-9, "rod {}: {a} after, {s} saved", i + 1);
        assert!(
            a + 1e-6 >= (s - drain_per_s * (rested_s + 1.0)).max(0.0),
            "rod {}: {a} after, {s} saved, {rested_s} s down",
            i + 1
        );
    }
    assert!(after.rod_duty_used_s.iter().sum::<f64>() > 0.0, "{after:?}");
}
