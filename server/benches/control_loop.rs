//! Control-loop benchmarks (a bench binary; `cargo bench -p nursebot-server --bench control_loop`):
//!
//! 1. simulated time: one whole transfer at 1 kHz as fast as possible, with every tick's
//!    telemetry written as CSV by a second thread; the figure is simulated time ÷ wall time;
//! 2. real time, idle: the loop at 1 kHz on its own thread against the monotonic clock for a
//!    while; tick lateness p50/p99/max and deadline misses;
//! 3. real time, moving: the same during the approach of a transfer.
//!
//! Set `NURSEBOT_BENCH_SECONDS` to change how long each real-time run lasts (default 10).

use nursebot_server::cli::{CSV_HEADER, csv_row};
use nursebot_server::realtime::MonotonicClock;
use robot_core::config::{MechanismParams, RobotParams};
use robot_core::control::{
    Command, CommandEnvelope, Engine, EngineConfig, LoopStats, Runner, loop_channels,
};
use robot_core::hardware::sim::{Scenario, simulated_backend};
use robot_core::plan::{Patient, Planner, Surface, SurfaceKind, TransferRequest};
use robot_core::simulation::{Simulation, SimulationSpec};
use std::io::Write;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

fn request(robot: &RobotParams) -> TransferRequest {
    TransferRequest::new(
        Patient::new(1750.0, 78.0, robot).unwrap(),
        Surface::new(SurfaceKind::Chair, None, robot, "from").unwrap(),
        Surface::new(SurfaceKind::Bed, None, robot, "to").unwrap(),
        None,
        robot,
    )
    .unwrap()
}

fn simulated(robot: &RobotParams) {
    let mech = MechanismParams::shipped();
    let mut speedups = Vec::new();
    let dir = std::env::temp_dir().join(format!("nursebot-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for seed in 0..5 {
        let spec = SimulationSpec {
            request: request(robot),
            seed,
            faults: vec![],
            rate_hz: robot.control.rate_hz,
            person: robot_core::hardware::world::PersonDraw::for_seed(seed),
        };
        let started = Instant::now();
        let mut sim = Simulation::new(&mech, robot, spec)
            .map_err(|r| format!("{r:?}"))
            .unwrap();
        let rx = sim.take_telemetry().unwrap();
        let path = dir.join("telemetry.csv");
        let writer = std::thread::spawn(move || {
            let mut w =
                std::io::BufWriter::with_capacity(1 << 20, std::fs::File::create(path).unwrap());
            writeln!(w, "{CSV_HEADER}").unwrap();
            let mut rows = 0u64;
            for s in rx {
                csv_row(&s, &mut w).unwrap();
                rows += 1;
            }
            w.flush().unwrap();
            rows
        });
        let report = sim.run();
        let rows = writer.join().unwrap();
        let wall = started.elapsed().as_secs_f64();
        assert_eq!(rows + report.telemetry_dropped, report.ticks);
        speedups.push(report.sim_time_s / wall);
        println!(
            "simulated transfer, seed {seed}: {:.1} s simulated in {:.3} s wall = {:.0}x real time; {rows} telemetry rows written, {} dropped",
            report.sim_time_s,
            wall,
            report.sim_time_s / wall,
            report.telemetry_dropped
        );
    }
    std::fs::remove_dir_all(&dir).ok();
    speedups.sort_by(f64::total_cmp);
    println!(
        "simulated transfer: median {:.0}x, worst {:.0}x real time",
        speedups[2], speedups[0]
    );
}

fn real_time(robot: &RobotParams, moving: bool, seconds: f64) -> LoopStats {
    let mech = MechanismParams::shipped();
    let planner = Planner::new(mech.clone(), robot.clone());
    let start = planner.parked();
    let plan = planner.plan(&request(robot), &start).unwrap();
    let (hardware, sim) = simulated_backend(mech.clone(), robot.clone(), 1);
    sim.set_scenario(Scenario::from_plan(&planner, &plan));
    let rate = robot.control.rate_hz;
    let engine = Engine::new(
        mech,
        robot.clone(),
        EngineConfig {
            rate_hz: rate,
            heartbeat_required: false,
        },
        start,
    );
    let (ends, handle) = loop_channels(&robot.control);
    let mut runner = Runner::new(
        engine,
        hardware,
        ends,
        &handle,
        rate,
        (robot.tactile.rows, robot.tactile.cols),
    )
    .unwrap();
    if moving {
        handle
            .commands
            .try_send(CommandEnvelope::fire(Command::Start(Box::new(plan))))
            .unwrap();
    }
    let stop = Arc::new(AtomicBool::new(false));
    let spin_us = robot.control.spin_us;
    let priority = robot.control.realtime_priority;
    let thread = {
        let stop = stop.clone();
        std::thread::Builder::new()
            .name("control-loop".into())
            .spawn(move || {
                if let Err(e) = nursebot_server::realtime::make_current_thread_realtime(priority) {
                    eprintln!("running without real-time priority {priority}: {e}");
                }
                let mut clock = MonotonicClock::new(spin_us);
                runner.run(&mut clock, &stop);
            })
            .unwrap()
    };
    // Drain the queues as a server would, so nothing is dropped for want of a reader.
    let until = Instant::now() + Duration::from_secs_f64(seconds);
    while Instant::now() < until {
        while handle.telemetry.try_recv().is_ok() {}
        while handle.pressure.try_recv().is_ok() {}
        while handle.events.try_recv().is_ok() {}
        std::thread::sleep(Duration::from_millis(5));
    }
    stop.store(true, Ordering::Relaxed);
    thread.join().unwrap();
    handle.counters.stats()
}

fn main() {
    let robot = RobotParams::shipped();
    let seconds: f64 = std::env::var("NURSEBOT_BENCH_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(10.0);
    simulated(&robot);
    for moving in [false, true] {
        let s = real_time(&robot, moving, seconds);
        println!(
            "real time at {} Hz, {} for {seconds} s: {} ticks, lateness p50 {} us, p99 {} us, max {:.0} us, {} deadline misses, {} telemetry dropped",
            robot.control.rate_hz,
            if moving { "moving (approach)" } else { "idle" },
            s.ticks,
            s.lateness_p50_ns / 1000,
            s.lateness_p99_ns / 1000,
            s.lateness_max_ns as f64 / 1000.0,
            s.deadline_misses,
            s.telemetry_dropped
        );
    }
}
