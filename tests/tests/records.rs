//! The records a transfer leaves, end to end against the real server: scripted over gRPC at 1×,
//! 10×, 20× and the highest speed the server accepts with a CPU hog on the other core, the stored
//! telemetry and pressure maps cover the transfer from its first tick to its last at the stored
//! rates, nothing of another transfer or of idle time, with its per-stage summaries; a clean stop
//! drains everything; a kill at 20× loses at most one batch; the database is private; and when
//! the database cannot be written, safety records are held and stored in order afterwards while
//! the robot refuses new motion (the storage layer's fault hook).

use nursebot_server::db::{Db, EventRow, FAIL_WRITES_ENV};
use nursebot_server::proto::{
    AcquireLeaseRequest, EmergencyStopRequest, LeaseCommand, Phase, RobotState, SetSpeedRequest,
    StartTransferRequest, SurfaceCommand, SurfaceKind,
};
use nursebot_server::records::Records;
use nursebot_server::robot::{PRESSURE_STORE_HZ, TELEMETRY_STORE_HZ};
use nursebot_tests::TestServer;
use nursebot_tests::rpc::{self, Clients, Control, Drive, clients, surface};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// The highest speed factor the server accepts (SERVER.md; `set_speed` refuses more).
const MAX_SPEED: f64 = 1000.0;
/// Robot time the robot idles between two transfers, s (ours: ten periods of the stored
/// telemetry, so an idle tick stored by mistake would show).
const IDLE_S: f64 = 10.0 / TELEMETRY_STORE_HZ;

/// Heartbeats and polls until `done` holds, confirming the sling; a refused heartbeat is no
/// failure here (the storage-fault tests make the server refuse).
async fn drive(
    c: &mut Control,
    lease: &str,
    timeout: Duration,
    done: impl FnMut(&RobotState) -> bool,
) -> RobotState {
    rpc::drive(c, lease, Drive::TOLERANT, timeout, done).await
}

/// [`drive`] until `done` holds, failing after `timeout` with what it waited for (`what`), the
/// robot's state (phase, storage fault, held records) and the end of the server's log.
async fn drive_for(
    c: &mut Control,
    server: &TestServer,
    lease: &str,
    timeout: Duration,
    what: &str,
    done: impl FnMut(&RobotState) -> bool,
) -> RobotState {
    // `drive`'s own limit is later, so this one fires first and says more.
    let inner = drive(c, lease, timeout + Duration::from_secs(60), done);
    match tokio::time::timeout(timeout, inner).await {
        Ok(s) => s,
        Err(_) => {
            let s = rpc::state(c).await;
            let log = server.stderr();
            let tail: Vec<&str> = log.lines().rev().take(20).collect();
            panic!(
                "waited {timeout:?} for {what}; the robot is {} ({}) at robot time {:.1} s, \
                 storage fault {:?}, {} safety records held; the server's last log lines \
                 (newest first):\n{}",
                s.phase_name,
                s.fault_code,
                s.robot_time_s,
                s.storage_fault,
                s.held_safety_records,
                tail.join("\n")
            )
        }
    }
}

/// A server with a nurse, an engineer and a patient.
struct Rig {
    server: TestServer,
    nurse: Clients,
    engineer: Clients,
    patient: i64,
}

impl Rig {
    async fn on(server: TestServer) -> Self {
        let nurse = server.token("nurse", "Records nurse");
        let engineer = server.token("engineer", "Records engineer");
        let mut nurse = clients(&server, &nurse).await;
        let engineer = clients(&server, &engineer).await;
        let patient = rpc::create_patient(&mut nurse.records).await;
        Self {
            server,
            nurse,
            engineer,
            patient,
        }
    }

    async fn speed(&mut self, factor: f64) {
        self.engineer
            .sim
            .set_speed(SetSpeedRequest {
                factor,
                as_fast_as_possible: false,
            })
            .await
            .unwrap();
    }

    async fn lease(&mut self) -> String {
        self.nurse
            .control
            .acquire_lease(AcquireLeaseRequest {
                holder: "Records nurse".into(),
                take_over: false,
                reason: String::new(),
            })
            .await
            .unwrap()
            .into_inner()
            .lease_id
    }

    async fn start(&mut self, lease: &str, distance_m: f64) -> (i64, f64) {
        let r = self
            .nurse
            .control
            .start_transfer(StartTransferRequest {
                lease_id: lease.into(),
                patient_id: self.patient,
                from: surface(SurfaceKind::Chair),
                to: surface(SurfaceKind::Bed),
                distance_m: Some(distance_m),
            })
            .await
            .unwrap()
            .into_inner();
        (r.transfer_id, r.planned_duration_s)
    }
}

/// A CPU hog: one thread spinning for as long as it lives, so the server shares the other core.
struct Hog(Arc<AtomicBool>, Option<std::thread::JoinHandle<()>>);

impl Hog {
    fn start() -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let t = std::thread::spawn(move || {
            let mut x: u64 = 1;
            while !s.load(Ordering::Relaxed) {
                x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
                std::hint::black_box(x);
            }
        });
        Self(stop, Some(t))
    }
}

impl Drop for Hog {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
        if let Some(t) = self.1.take() {
            let _ = t.join();
        }
    }
}

fn phase_time(events: &[EventRow], name: &str) -> f64 {
    events
        .iter()
        .find(|e| e.kind == "phase" && e.name == name)
        .and_then(|e| e.robot_time_s)
        .unwrap_or_else(|| panic!("no `{name}` phase in {events:?}"))
}

/// What the stored record of a transfer that ran from its start to `last_phase` must hold.
/// `last_phase`: the phase that ended the transfer, whose tick is the last stored; `None` for a
/// transfer the server stopped in, whose last stored tick is after its last phase change.
async fn check_whole(db: &Db, id: i64, last_phase: Option<&str>, speed: f64) {
    let events = db.events(id).await.unwrap();
    // The start's phase change (approach, or awaiting the sling without one) is the first tick.
    let start_s = events
        .iter()
        .find(|e| e.kind == "phase")
        .and_then(|e| e.robot_time_s)
        .expect("a phase change");
    let last_change_s = events
        .iter()
        .rev()
        .find(|e| e.kind == "phase" && last_phase.is_none_or(|p| e.name == p))
        .and_then(|e| e.robot_time_s)
        .unwrap_or_else(|| panic!("no `{last_phase:?}` phase"));
    assert!(
        !events.iter().any(|e| e.kind == "record_gap"),
        "{speed}×: a gap was recorded: {events:?}"
    );
    let rows = db.telemetry(id).await.unwrap();
    let period_s = 1.0 / TELEMETRY_STORE_HZ;
    assert!(!rows.is_empty(), "{speed}×: no telemetry");
    assert!(
        (rows[0].robot_time_s - start_s).abs() < 1e-6,
        "{speed}×: telemetry starts at {} s, the transfer at {start_s} s",
        rows[0].robot_time_s
    );
    let last = rows.last().unwrap();
    let end_s = match last_phase {
        Some(_) => last_change_s,
        None => last.robot_time_s,
    };
    assert!(
        (last.robot_time_s - end_s).abs() < 1e-6 && end_s + 1e-9 >= last_change_s,
        "{speed}×: telemetry ends at {} s, the transfer at {end_s} s ({} rows)",
        last.robot_time_s,
        rows.len()
    );
    for w in rows.windows(2) {
        let dt = w[1].robot_time_s - w[0].robot_time_s;
        assert!(
            dt > 0.0 && dt <= 2.0 * period_s + 1e-9,
            "{speed}×: a hole of {dt:.3} s at {:.3} s",
            w[0].robot_time_s
        );
    }
    assert!(
        rows.iter().all(|r| r.phase != "idle"),
        "{speed}×: idle rows were stored"
    );
    let expected = ((end_s - start_s) / period_s).floor() as usize + 1;
    assert!(
        rows.len() == expected || rows.len() == expected + 1,
        "{speed}×: {} rows for {:.2} s at {TELEMETRY_STORE_HZ} Hz",
        rows.len(),
        end_s - start_s
    );
    let maps = db.pressure_map_times(id).await.unwrap();
    let map_period_s = 1.0 / PRESSURE_STORE_HZ;
    assert!(maps.len() > 10, "{speed}×: {} maps", maps.len());
    assert!(maps[0].1 - start_s <= 2.0 * map_period_s);
    assert!(end_s - maps.last().unwrap().1 <= 2.0 * map_period_s);
    for w in maps.windows(2) {
        let dt = w[1].1 - w[0].1;
        assert!(
            dt > 0.0 && dt <= 2.0 * map_period_s + 1e-9,
            "{speed}×: maps {dt:.3} s apart at {:.3} s",
            w[0].1
        );
    }
    // The maps lie within the transfer. Its last tick is `end_s` when a phase ended it (the loop
    // stores that tick whatever the grid). A transfer the server stopped in ends at the loop's
    // last tick, which the 50 Hz telemetry grid (from the first tick) may have missed by up to
    // one telemetry period, while the maps follow their own 10 Hz grid from the first tactile
    // frame (the 100 Hz sensor's, up to 10 ms after the start): a map may be the last thing
    // stored, after the last telemetry row but before the next telemetry tick.
    let maps_end_s = match last_phase {
        Some(_) => end_s,
        None => end_s + period_s - 1e-9,
    };
    assert!(
        maps.iter().all(|m| m.1 >= start_s && m.1 <= maps_end_s),
        "{speed}×: maps from {:.3} s to {:.3} s, the transfer from {start_s:.3} s to {end_s:.3} s",
        maps[0].1,
        maps.last().unwrap().1
    );
}

/// A whole transfer at each speed, with a CPU hog on the other core, then a clean stop.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_transfer_is_stored_whole_at_every_speed_on_a_busy_machine() {
    let _hog = Hog::start();
    let mut rig = Rig::on(TestServer::start()).await;
    let lease = rig.lease().await;
    let mut transfers = Vec::new();
    for speed in [1.0, 10.0, 20.0, MAX_SPEED] {
        rig.speed(speed).await;
        // Idle between transfers, for `IDLE_S` of robot time: none of it may be stored.
        let idle_from = rpc::state(&mut rig.nurse.control).await.robot_time_s;
        drive(
            &mut rig.nurse.control,
            &lease,
            Duration::from_secs(30),
            |s| s.robot_time_s >= idle_from + IDLE_S,
        )
        .await;
        // A short transfer at real speed, the usual one at the others.
        let distance = if speed == 1.0 { 0.3 } else { 1.5 };
        let (id, planned_s) = rig.start(&lease, distance).await;
        let timeout = Duration::from_secs_f64(60.0 + 20.0 * planned_s / speed.min(20.0));
        let end = drive(&mut rig.nurse.control, &lease, timeout, |s| {
            s.phase == Phase::Completed as i32
        })
        .await;
        assert_eq!(end.phase_name, "completed");
        transfers.push((speed, id));
    }
    let (_, last) = transfers[transfers.len() - 1];
    // Stored telemetry is served a page at a time, and as one streamed CSV.
    let token = rig.server.token("reviewer", "Records reviewer");
    let get = |path: &str| {
        let mut r = ureq::get(&rig.server.url(path))
            .header("Authorization", &format!("Bearer {token}"))
            .config()
            .http_status_as_error(false)
            .build()
            .call()
            .unwrap();
        let status = r.status().as_u16();
        (status, r.body_mut().read_to_string().unwrap())
    };
    let pages = || {
        let mut ticks: Vec<i64> = Vec::new();
        let mut cursor = String::new();
        loop {
            let (status, text) = get(&format!(
                "/api/v1/transfers/{last}/telemetry?limit=500{cursor}"
            ));
            assert_eq!(status, 200, "{text}");
            let page: serde_json::Value = serde_json::from_str(&text).unwrap();
            let rows = page["rows"].as_array().unwrap();
            assert!(rows.len() <= 500);
            ticks.extend(rows.iter().map(|r| r["tick"].as_i64().unwrap()));
            match page["next_after_tick"].as_i64() {
                Some(t) => cursor = format!("&after_tick={t}"),
                None => return ticks,
            }
        }
    };
    let csv_lines = || {
        let (status, csv) = get(&format!("/api/v1/transfers/{last}/telemetry.csv"));
        assert_eq!(status, 200);
        csv.lines().count()
    };
    // The recorder stores the last batch up to a batch interval after the transfer ends (longer
    // on this busy machine): read until the pages and the CSV agree on rows that a second paging
    // confirms. A CSV that misses rows never agrees and fails here.
    let until = Instant::now() + Duration::from_secs(30);
    let ticks = loop {
        let ticks = pages();
        let csv = csv_lines();
        if csv == ticks.len() + 1 && pages() == ticks {
            break ticks;
        }
        assert!(
            Instant::now() < until,
            "the CSV has every row: {csv} lines for {} paged rows",
            ticks.len()
        );
        tokio::time::sleep(rpc::POLL).await;
    };
    assert!(ticks.len() > 500, "more than one page: {}", ticks.len());
    assert!(
        ticks.windows(2).all(|w| w[0] < w[1]),
        "pages in tick order, none twice"
    );
    let (status, text) = get(&format!("/api/v1/transfers/{last}/telemetry?limit=0"));
    assert_eq!(status, 400);
    assert!(text.contains("limit"), "{text}");
    assert!(rig.server.terminate(), "a clean stop");
    let db = Db::open(&rig.server.db).await.unwrap();
    assert_eq!(db.telemetry(last).await.unwrap().len(), ticks.len());
    for (speed, id) in &transfers {
        check_whole(&db, *id, Some("completed"), *speed).await;
        let t = db.transfer(*id).await.unwrap();
        assert_eq!(t.outcome, "completed");
        // Per-stage summaries: every stage, the lowering's ending where the transfer did.
        let stages = db.stage_summaries(*id).await.unwrap();
        let names: Vec<&str> = stages.iter().map(|s| s.stage.name()).collect();
        for want in ["approach", "lift", "steady_transport", "lower"] {
            assert!(
                names.contains(&want),
                "{speed}×: {want} missing from {names:?}"
            );
        }
        let pressure = db.pressure_summaries(*id).await.unwrap();
        let lowering = pressure
            .iter()
            .find(|p| p.survey_stage == "lowering")
            .unwrap_or_else(|| panic!("{speed}×: no lowering summary in {pressure:?}"));
        let lowering_maps = db
            .pressure_map_times(*id)
            .await
            .unwrap()
            .iter()
            .filter(|m| m.2.as_deref() == Some("lowering"))
            .count() as i64;
        assert!(
            lowering.maps + 2 >= lowering_maps,
            "{speed}×: the lowering's summary is from {} maps, {lowering_maps} were stored",
            lowering.maps
        );
    }
}

/// A clean stop in the middle of a transfer at 20× stores everything the loop made.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_clean_stop_mid_transfer_stores_everything() {
    let mut rig = Rig::on(TestServer::start()).await;
    let lease = rig.lease().await;
    rig.speed(20.0).await;
    let (id, _) = rig.start(&lease, 1.5).await;
    drive(
        &mut rig.nurse.control,
        &lease,
        Duration::from_secs(120),
        |s| s.phase == Phase::SteadyTransport as i32,
    )
    .await;
    assert!(rig.server.terminate(), "a clean stop");
    let db = Db::open(&rig.server.db).await.unwrap();
    let events = db.events(id).await.unwrap();
    // The stop paused the robot: the record runs on to the loop's last tick.
    check_whole(&db, id, None, 20.0).await;
    let rows = db.telemetry(id).await.unwrap();
    let last = rows.last().unwrap();
    assert!(
        last.robot_time_s >= phase_time(&events, "paused"),
        "the telemetry stops before the pause at shutdown"
    );
}

/// The database, its WAL and SHM are created 0600 and a data directory the server creates 0700.
#[test]
fn the_database_is_private() {
    use std::os::unix::fs::PermissionsExt;
    let base_guard = nursebot_tests::TempDir::new("private");
    let base = base_guard.path().to_path_buf();
    let dir = base.join("data").join("records");
    let db = dir.join("nursebot.db");
    let mut server = TestServer::start_on(&base, &db);
    let mode = |p: &std::path::Path| {
        std::fs::metadata(p)
            .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
            .permissions()
            .mode()
            & 0o777
    };
    assert_eq!(mode(&dir), 0o700, "the data directory");
    assert_eq!(mode(&base.join("data")), 0o700, "the directory above it");
    for suffix in ["", "-wal", "-shm"] {
        let p = std::path::PathBuf::from(format!("{}{suffix}", db.display()));
        assert_eq!(mode(&p), 0o600, "{}", p.display());
    }
    assert!(server.terminate(), "a clean stop: {}", server.stderr());
}

/// Emergency stop, pause and release while writes fail; resume and a new start refused; the held
/// events stored in order once writes work again, and the robot goes on.
async fn storage_fault_trial(rig: &mut Rig, fail: impl AsyncFn(bool)) {
    let lease = rig.lease().await;
    rig.speed(5.0).await;
    let (id, _) = rig.start(&lease, 1.5).await;
    let (c, server) = (&mut rig.nurse.control, &rig.server);
    drive_for(
        c,
        server,
        &lease,
        Duration::from_secs(120),
        "the lift",
        |s| s.phase == Phase::Lift as i32,
    )
    .await;
    fail(true).await;
    let lc = || LeaseCommand {
        lease_id: lease.clone(),
    };
    // Pause works, and the robot stops.
    c.pause(lc()).await.expect("pause while writes fail");
    let s = drive_for(
        c,
        server,
        &lease,
        Duration::from_secs(30),
        "the robot paused and reporting the storage fault",
        |s| s.phase == Phase::Paused as i32 && !s.storage_fault.is_empty(),
    )
    .await;
    assert!(s.held_safety_records > 0, "{s:?}");
    let ready = ureq::get(&rig.server.url("/readyz"))
        .config()
        .http_status_as_error(false)
        .build()
        .call()
        .unwrap();
    assert_eq!(ready.status().as_u16(), 503);
    let body = ready.into_body().read_to_string().unwrap();
    assert!(body.contains("storage fault"), "{body}");
    // No new motion.
    let refused = c.resume(lc()).await.expect_err("resume while writes fail");
    assert!(
        refused.message().contains("records cannot be written"),
        "{}",
        refused.message()
    );
    // The emergency stop and its release still work.
    c.emergency_stop(EmergencyStopRequest::default())
        .await
        .expect("the emergency stop while writes fail");
    c.release_emergency_stop(lc())
        .await
        .expect("releasing it while writes fail");
    drive_for(
        c,
        server,
        &lease,
        Duration::from_secs(10),
        "the robot held after the release",
        |s| s.phase == Phase::Held as i32,
    )
    .await;
    let refused = c
        .recover(SurfaceCommand {
            lease_id: lease.clone(),
            surface: surface(SurfaceKind::Bed),
        })
        .await
        .expect_err("a recovery lowering while writes fail");
    assert!(refused.message().contains("records cannot be written"));
    fail(false).await;
    let s = drive_for(
        c,
        server,
        &lease,
        Duration::from_secs(30),
        "the storage fault to clear once writes work",
        |s| s.storage_fault.is_empty(),
    )
    .await;
    assert_eq!(s.held_safety_records, 0);
    // The robot goes on: a recovery lowering onto the bed.
    c.recover(SurfaceCommand {
        lease_id: lease.clone(),
        surface: surface(SurfaceKind::Bed),
    })
    .await
    .expect("the recovery once writes work");
    drive_for(
        c,
        server,
        &lease,
        Duration::from_secs(120),
        "the recovery lowering to end",
        |s| s.phase == Phase::Recovered as i32,
    )
    .await;
    assert!(rig.server.terminate());
    let db = Db::open(&rig.server.db).await.unwrap();
    let events = db.events(id).await.unwrap();
    let seq: Vec<(String, String)> = events
        .iter()
        .filter(|e| e.kind == "phase" || e.kind == "command")
        .map(|e| (e.kind.to_string(), e.name.clone()))
        .collect();
    // Nothing held is lost, and each stream keeps its order: the commands as they were given
    // (the refused recovery, then the accepted one), the phases as the loop went through them.
    // A command's audit and the phase change it caused come from two threads, so their relative
    // order is not part of the contract.
    let in_order = |kind: &str, want: &[&str]| {
        let got: Vec<&str> = seq
            .iter()
            .filter(|(k, _)| k == kind)
            .map(|(_, n)| n.as_str())
            .collect();
        let mut at = 0;
        for name in want {
            let found = got[at..]
                .iter()
                .position(|n| n == name)
                .unwrap_or_else(|| panic!("{kind} {name} missing or out of order in {seq:?}"));
            at += found + 1;
        }
    };
    in_order(
        "command",
        &[
            "pause",
            "resume",
            "emergency_stop",
            "release_emergency_stop",
            "recover",
            "recover",
        ],
    );
    in_order(
        "phase",
        &[
            "paused",
            "emergency_stopped",
            "held",
            "recovering",
            "recovered",
        ],
    );
    // Held events keep the time they happened: in order of id, the times of each stream never
    // go back (a command's audit and a phase change are stamped by two threads).
    for kind in ["command", "phase"] {
        let times: Vec<f64> = events
            .iter()
            .filter(|e| e.kind == kind)
            .filter_map(|e| e.robot_time_s)
            .collect();
        assert!(
            times.windows(2).all(|w| w[1] + 1e-9 >= w[0]),
            "{kind}: {times:?}"
        );
    }
    let refused_resume = events
        .iter()
        .find(|e| e.kind == "command" && e.name == "resume")
        .unwrap();
    assert_eq!(refused_resume.detail["accepted"], false);
    assert!(refused_resume.user_id.is_some());
    assert_eq!(db.transfer(id).await.unwrap().outcome, "recovered");
}

/// With the storage layer's fault hook.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn safety_events_are_held_while_writes_fail_and_motion_is_refused() {
    let dir_guard = nursebot_tests::TempDir::new("hook");
    let dir = dir_guard.path().to_path_buf();
    let flag = dir.join("fail-writes");
    let server = TestServer::start_env(&[(FAIL_WRITES_ENV, flag.as_os_str())]);
    let mut rig = Rig::on(server).await;
    let f = flag.clone();
    storage_fault_trial(&mut rig, async |on| {
        if on {
            std::fs::write(&f, b"").unwrap();
        } else {
            std::fs::remove_file(&f).unwrap();
        }
    })
    .await;
}

/// The highest speed factor the crash bound is documented for (RELIABILITY.md: the crash trials).
const CRASH_SPEED: f64 = 20.0;

/// A kill -9 at the highest documented speed, mid-lift and in transport, loses at most one
/// batch of telemetry (`crash::loss_bound_s`, checked inside each trial) and nothing acknowledged.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_kill_at_the_highest_documented_speed_loses_at_most_one_batch() {
    use nursebot_tests::crash::{CrashRun, TrialPlan, loss_bound_s};
    let mut run = CrashRun::start().await.unwrap();
    for kill_at_fraction in [0.5, 0.75] {
        let plan = TrialPlan {
            kill_at_fraction,
            speed_factor: CRASH_SPEED,
            fault: None,
        };
        let report = run
            .trial(&plan)
            .await
            .unwrap_or_else(|e| panic!("{plan:?}: {e}"));
        let lost = report.telemetry_lost_s.expect("killed in motion");
        assert!(lost <= loss_bound_s(CRASH_SPEED), "{report:?}");
    }
}

/// Size of the file system the full-disk test fills (ours): room for the database, its WAL and
/// the trial's records, small enough to fill in a moment.
const FULL_DISK_SIZE_MIB: u64 = 32;

/// A tmpfs mounted for one test, unmounted when dropped.
struct Tmpfs(std::path::PathBuf);

impl Tmpfs {
    /// Mounts a tmpfs of `size_mib` on `dir`, or says on the terminal why it cannot (not
    /// allowed to mount: not root, or no CAP_SYS_ADMIN) and returns `None`. Allowed but failing
    /// is a failure: CI runs as root and must run the real-disk trial.
    fn mount(dir: &std::path::Path, size_mib: u64) -> Option<Self> {
        use std::io::Write;
        let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
        let field = |name: &str| {
            status
                .lines()
                .find_map(|l| l.strip_prefix(name))
                .map(|v| v.split_whitespace().next().unwrap_or("").to_string())
                .unwrap_or_default()
        };
        // CAP_SYS_ADMIN is bit 21 of the effective capabilities.
        let may_mount =
            u64::from_str_radix(&field("CapEff:"), 16).is_ok_and(|c| c & (1 << 21) != 0);
        if !may_mount {
            // Straight to the terminal: the test harness hides a passing test's `eprintln!`.
            let _ = writeln!(
                std::io::stderr(),
                "records: the real full-disk trial is SKIPPED: mounting a tmpfs needs root \
                 (CAP_SYS_ADMIN), and this test runs as uid {}; the fault-hook trial \
                 (safety_events_are_held_while_writes_fail_and_motion_is_refused) still runs. \
                 CI runs as root and runs both.",
                field("Uid:")
            );
            return None;
        }
        let out = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o"])
            .arg(format!("size={size_mib}m,mode=0700"))
            .arg("tmpfs")
            .arg(dir)
            .output()
            .expect("running mount");
        assert!(
            out.status.success(),
            "mounting a tmpfs on {} as root: {}",
            dir.display(),
            String::from_utf8_lossy(&out.stderr)
        );
        Some(Self(dir.to_path_buf()))
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let unmounted = std::process::Command::new("umount")
            .arg(&self.0)
            .status()
            .is_ok_and(|s| s.success());
        if !unmounted {
            // Something still holds a file there (a connection closing): detach it now, the
            // kernel frees it when the last one goes.
            let _ = std::process::Command::new("umount")
                .arg("-l")
                .arg(&self.0)
                .status();
        }
    }
}

/// How many times the full-disk test fills the file system before it gives up (ours): one
/// round is enough unless the server's SQLite had WAL space to reuse when the filling ended.
const FILL_ROUNDS: usize = 5;

/// Fills the file system the database is on until the database's own next write fails, and
/// proves it: it moves the WAL's contents into the database and truncates it, fills the file
/// system with a filler file to ENOSPC (to the last byte), then makes a probe write to the
/// database (`PRAGMA user_version` set to its own value: one page, no content changed) that must
/// fail with "database or disk is full". A file system that refuses a new file's bytes is not
/// enough: SQLite writes into space its WAL file already has (it rewrites the WAL from the start
/// after a checkpoint that caught up), so a server can go on committing on a "full" disk until
/// its WAL has to grow. If the probe is taken, the filler goes and the round starts again.
async fn fill_disk(db: &std::path::Path, filler: &std::path::Path) {
    use sqlx::ConnectOptions;
    let options = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(db)
        .busy_timeout(Duration::from_secs(5));
    let mut taken = Vec::new();
    for _ in 0..FILL_ROUNDS {
        let mut conn = options
            .connect()
            .await
            .expect("opening the database to fill its disk");
        checkpoint_truncate(&mut conn).await;
        fill_to_enospc(filler);
        let version: i64 = sqlx::query_scalar("PRAGMA user_version")
            .fetch_one(&mut conn)
            .await
            .expect("reading user_version");
        // A PRAGMA takes no bind; the value is the database's own integer.
        let probe = sqlx::query(sqlx::AssertSqlSafe(format!(
            "PRAGMA user_version = {version}"
        )))
        .execute(&mut conn)
        .await;
        // A connection whose write failed is not used again.
        drop(conn);
        match probe {
            Err(e) if e.to_string().contains("database or disk is full") => return,
            Err(e) => panic!("the probe write on the filled disk failed, but not as full: {e}"),
            Ok(_) => {
                taken.push(disk_report(db, filler));
                std::fs::remove_file(filler).expect("removing the filler for another round");
            }
        }
    }
    panic!(
        "after {FILL_ROUNDS} rounds of filling the file system the database still took a \
         probe write each time: {taken:#?}"
    );
}

/// Moves the WAL into the database and truncates it to zero bytes, waiting out the server's
/// own transactions (`busy` means a reader or writer kept it from finishing).
async fn checkpoint_truncate(conn: &mut sqlx::SqliteConnection) {
    for _ in 0..100 {
        let (busy, _, _): (i64, i64, i64) = sqlx::query_as("PRAGMA wal_checkpoint(TRUNCATE)")
            .fetch_one(&mut *conn)
            .await
            .expect("checkpointing the WAL");
        if busy == 0 {
            return;
        }
        tokio::time::sleep(rpc::POLL).await;
    }
    panic!("the WAL could not be checkpointed: the server kept it busy");
}

/// Writes `filler` until the file system refuses its next byte.
fn fill_to_enospc(filler: &std::path::Path) {
    use std::io::Write;
    let mut f = std::fs::File::create(filler).expect("creating the filler");
    let chunk = vec![0u8; 1 << 20];
    loop {
        match f.write(&chunk) {
            // A short write: the file system had less than a chunk; the next one finds none.
            Ok(n) if n > 0 => {}
            Ok(_) => panic!("the filler took no byte, without ENOSPC"),
            Err(e) if e.raw_os_error() == Some(ENOSPC) => return,
            Err(e) => panic!("filling {}: {e}", filler.display()),
        }
    }
}

/// The sizes of the database's files and the filler, and what `df` says is free, for a failure
/// message.
fn disk_report(db: &std::path::Path, filler: &std::path::Path) -> String {
    let size = |p: &std::path::Path| std::fs::metadata(p).map(|m| m.len()).unwrap_or(0);
    let with = |suffix: &str| {
        let mut p = db.as_os_str().to_owned();
        p.push(suffix);
        size(std::path::Path::new(&p))
    };
    let df = std::process::Command::new("df")
        .args(["-B1", "--output=avail"])
        .arg(filler.parent().unwrap_or(filler))
        .output()
        .map(|o| {
            String::from_utf8_lossy(&o.stdout)
                .split_whitespace()
                .last()
                .unwrap_or("?")
                .to_string()
        })
        .unwrap_or_else(|e| format!("df failed: {e}"));
    format!(
        "database {} B, WAL {} B, SHM {} B, filler {} B, free {df} B",
        size(db),
        with("-wal"),
        with("-shm"),
        size(filler)
    )
}

/// "No space left on device" (Linux).
const ENOSPC: i32 = 28;

/// A real full disk, not the hook: the data directory on a small tmpfs, filled to ENOSPC
/// mid-lift, then space freed again. Needs root to mount (CI runs as root); elsewhere it says
/// on the terminal that it skipped, and the fault-hook trial above covers the same paths.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn safety_events_are_held_on_a_full_disk_and_stored_once_space_is_freed() {
    let base_guard = nursebot_tests::TempDir::new("full-disk");
    let base = base_guard.path().to_path_buf();
    let data = base.join("data");
    std::fs::create_dir_all(&data).unwrap();
    let Some(_tmpfs) = Tmpfs::mount(&data, FULL_DISK_SIZE_MIB) else {
        return;
    };
    // The server's own files (its log, the robot file) stay off the full file system.
    let db = data.join("nursebot.db");
    let mut rig = Rig::on(TestServer::start_on(&base, &db)).await;
    let filler = data.join("filler");
    storage_fault_trial(&mut rig, async |on| {
        if on {
            fill_disk(&db, &filler).await;
        } else {
            std::fs::remove_file(&filler).unwrap();
        }
    })
    .await;
    let log = rig.server.stderr();
    assert!(
        log.contains("database or disk is full"),
        "the writes failed on the full disk, not for another reason: {log}"
    );
}
