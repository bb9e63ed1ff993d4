//! Recorder throughput (a bench binary; `cargo bench -p nursebot-server --bench recorder`): how
//! many stored rows per second the records path takes, and so the highest speed factor whose
//! records it keeps up with.
//!
//! The server's own stored path, without the robot: one fresh database opened as the server
//! opens it (`Db::open`: WAL, `synchronous = NORMAL`, four connections), and two recorder
//! threads at once, as in the server, each running the recorder's batching and rows
//! (`robot::store_telemetry_once` / `store_pressure_once`: the batches `Inner::store` cuts,
//! written through `Db::insert_telemetry` / `Db::insert_pressure_maps` with `block_on` on a
//! runtime shared with the rest). A producer thread per stream queues samples as the control
//! loop does after decimation (tagged with their transfer, at the stored rates in robot time:
//! [`TELEMETRY_STORE_HZ`] rows and [`PRESSURE_STORE_HZ`] maps per robot second, maps of the
//! shipped robot file's taxel array) as fast as the recorders take them, for a while; then the
//! queues are drained. The robot-time batch limit closes every batch (the producers are far
//! ahead of real time), as it does at high speed factors.
//!
//! The figure is rows per wall second of each stream, both at once, and the speed factor they
//! sustain together: at factor `s` the recorders must take `TELEMETRY_STORE_HZ × s` rows and
//! `PRESSURE_STORE_HZ × s` maps per wall second.
//!
//! Set `NURSEBOT_BENCH_SECONDS` to change how long the producers run (default 10).

use nursebot_server::db::Db;
use nursebot_server::records::{NewPatient, Records, WardCode};
use nursebot_server::robot::{
    PRESSURE_STORE_HZ, TELEMETRY_STORE_HZ, store_pressure_once, store_telemetry_once,
};
use robot_core::config::RobotParams;
use robot_core::control::{Phase, PressureFrame, TelemetrySample};
use robot_core::plan::{RobotAxes, Stage};
use robot_core::tactile::{PressureMap, SurveyStage};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::time::{Duration, Instant};

/// Items each producer may be ahead of its recorder (ours): a bounded queue like the loop's.
const QUEUE_ITEMS: usize = 1024;

/// One telemetry sample as the loop queues it: the `n`th stored one of transfer `record`.
fn sample(n: u64, record: u64, rate_hz: f64) -> TelemetrySample {
    let x = n as f64 * 1e-4;
    TelemetrySample {
        tick: n * (rate_hz / TELEMETRY_STORE_HZ).round() as u64,
        t_s: n as f64 / TELEMETRY_STORE_HZ,
        phase: Phase::SteadyTransport,
        stage: Some(Stage::SteadyTransport),
        survey: Some(SurveyStage::Steady),
        rod_lengths_m: [0.41 + x, 0.42, 0.43, 0.44],
        rod_forces_n: [210.5 + x, 198.25, 205.75, 201.0],
        rod_commands_m: [0.41, 0.42, 0.43, 0.44],
        axes: RobotAxes::from_array([0.5 + x, 0.2, 0.1, 0.3]),
        body_angle_rad: 31.2_f64.to_radians(),
        pressure_peak_kpa: 4.2,
        pressure_mean_kpa: 1.7,
        record: Some(record),
    }
}

/// One tactile frame as the loop queues it, of the shipped array's size.
fn frame(n: u64, record: u64, robot: &RobotParams) -> PressureFrame {
    let (rows, cols) = (robot.tactile.rows, robot.tactile.cols);
    let mut map = PressureMap::zeros(rows, cols);
    for (i, t) in map.kpa[..rows * cols].iter_mut().enumerate() {
        *t = ((i as u64 + n) % 37) as f32 * 0.11;
    }
    PressureFrame {
        tick: n * (robot.control.rate_hz / PRESSURE_STORE_HZ).round() as u64,
        t_s: n as f64 / PRESSURE_STORE_HZ,
        survey: Some(SurveyStage::Steady),
        record: Some(record),
        map,
    }
}

/// Queues `make(n)` for n = 0, 1, … until `until`, blocking while the queue is full; returns
/// how many it queued. Dropping the sender at the end lets the recorder finish.
fn produce<T>(tx: SyncSender<T>, until: Instant, make: impl Fn(u64) -> T) -> u64 {
    let mut n = 0;
    while Instant::now() < until {
        if tx.send(make(n)).is_err() {
            break;
        }
        n += 1;
    }
    n
}

/// Runs a producer and its recorder on two threads; returns (queued, stored, wall seconds until
/// the recorder had written everything).
fn stream<T: Send + 'static>(
    seconds: f64,
    make: impl Fn(u64) -> T + Send + 'static,
    store: impl FnOnce(Receiver<T>) -> u64 + Send + 'static,
) -> std::thread::JoinHandle<(u64, u64, f64)> {
    std::thread::spawn(move || {
        let (tx, rx) = sync_channel(QUEUE_ITEMS);
        let started = Instant::now();
        let until = started + Duration::from_secs_f64(seconds);
        let recorder = std::thread::spawn(move || store(rx));
        let queued = produce(tx, until, make);
        let stored = recorder.join().expect("the recorder thread");
        (queued, stored, started.elapsed().as_secs_f64())
    })
}

fn main() {
    let seconds: f64 = std::env::var("NURSEBOT_BENCH_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(10.0);
    let robot = RobotParams::shipped();
    // The server's runtime: tokio's default worker count (one per core).
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("a runtime");
    let dir = std::env::temp_dir().join(format!("nursebot-recorder-bench-{}", std::process::id()));
    let path = dir.join("records.db");
    let (db, transfer) = rt.block_on(async {
        let db = Db::open(&path).await.expect("a fresh database");
        let patient = db
            .create_patient(&NewPatient {
                ward_code: WardCode::parse("B-01").expect("a ward code"),
                height_mm: 1750.0,
                weight_kg: 78.0,
            })
            .await
            .expect("a patient");
        let transfer = db
            .create_transfer(
                patient.id,
                ("chair", 460.0),
                ("bed", 600.0),
                2.0,
                100.0,
                None,
            )
            .await
            .expect("a transfer");
        (db, transfer)
    });
    let record = transfer as u64;
    let rate_hz = robot.control.rate_hz;
    let (tdb, trt) = (db.clone(), rt.handle().clone());
    let telemetry = stream(
        seconds,
        move |n| sample(n, record, rate_hz),
        move |rx| store_telemetry_once(&tdb, &trt, rx).expect("storing telemetry"),
    );
    let (pdb, prt) = (db.clone(), rt.handle().clone());
    let maps_robot = robot.clone();
    let pressure = stream(
        seconds,
        move |n| frame(n, record, &maps_robot),
        move |rx| store_pressure_once(&pdb, &prt, rx).expect("storing pressure maps"),
    );
    let (t_queued, t_stored, t_wall_s) = telemetry.join().expect("the telemetry stream");
    let (p_queued, p_stored, p_wall_s) = pressure.join().expect("the pressure stream");
    assert_eq!(
        t_queued, t_stored,
        "every telemetry sample queued is stored"
    );
    assert_eq!(p_queued, p_stored, "every map queued is stored");
    let (rows, maps) = rt.block_on(async {
        (
            db.telemetry(transfer).await.expect("reading back").len() as u64,
            db.pressure_map_count(transfer)
                .await
                .expect("counting maps") as u64,
        )
    });
    assert_eq!(
        (rows, maps),
        (t_stored, p_stored),
        "the database holds them"
    );
    let t_rate = t_stored as f64 / t_wall_s;
    let p_rate = p_stored as f64 / p_wall_s;
    let factor = (t_rate / TELEMETRY_STORE_HZ).min(p_rate / PRESSURE_STORE_HZ);
    let bytes = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0)
        + std::fs::metadata(dir.join("records.db-wal"))
            .map(|m| m.len())
            .unwrap_or(0);
    println!(
        "recorder, both streams at once for {seconds:.0} s: telemetry {t_stored} rows in \
         {t_wall_s:.1} s = {t_rate:.0} rows/s ({:.0}× real time at {TELEMETRY_STORE_HZ} Hz); \
         pressure maps {p_stored} ({}×{} taxels) in {p_wall_s:.1} s = {p_rate:.0} maps/s \
         ({:.0}× real time at {PRESSURE_STORE_HZ} Hz); together the records of {factor:.0}× \
         real time; database and WAL {:.1} MB",
        t_rate / TELEMETRY_STORE_HZ,
        robot.tactile.rows,
        robot.tactile.cols,
        p_rate / PRESSURE_STORE_HZ,
        bytes as f64 / 1e6,
    );
    rt.block_on(db.close());
    let _ = std::fs::remove_dir_all(&dir);
}
