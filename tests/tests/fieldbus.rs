//! `nursebot serve` with drives on a Modbus bus (`--hardware`), against the drive simulator on
//! the wire (tests/drive_sim/, pymodbus), over Modbus TCP on loopback and Modbus RTU on a socat
//! pseudo-terminal pair: the CiA 402 drives are brought up and configured; a whole transfer runs
//! to its end with the rods, slide, lift and slewing on the bus (with pause, resume, the
//! emergency stop and its release, and an abort), stored with its stages, over TCP and over RTU
//! on two lines (a simulator on each); each of the simulator's fault modes injected while the
//! robot moves holds it within the bound with every drive stopped and the fault recorded
//! with its code (a stall from the drive's own following error bit), the drive comes back, is
//! reset and the transfer is recovered; a drive without the following error check still has its
//! stall seen, from the signals; and a server killed mid-lift leaves the drives stopped by their
//! own watchdog, where the restart finds them.
//!
//! Robust on a loaded machine by construction, not by luck: every wait is for a condition, and
//! what the bound on detection depends on runs as it does on a robot, above the other work on the
//! computer (the loop and the bus thread under SCHED_FIFO, the simulator, which stands in for
//! drives with their own processors, too; `drive_sim::REALTIME_PRIORITY`). Detection times are
//! taken from the records, not the test's clock: the simulator stamps when a fault mode was
//! switched on (CLOCK_MONOTONIC), the server logs where robot time 0 is on that clock, and the
//! fault's `fault_at_s` is robot time.

use nursebot_server::grpc::AuthedChannel;
use nursebot_server::proto::records_client::RecordsClient;
use nursebot_server::proto::robot_control_client::RobotControlClient;
use nursebot_server::proto::{
    EmergencyStopRequest, GetTransferRequest, Phase, RobotState, StartTransferRequest,
    SurfaceCommand, SurfaceKind,
};
use nursebot_tests::drive_sim::{
    COUNTS_PER_M, COUNTS_PER_RAD, DriveSim, LIFT_UNIT, SLEWING_UNIT, SLIDE_UNIT, axes_on_a_bus,
    rods_on_a_bus,
};
use nursebot_tests::rpc::{self, Control, Drive, Heartbeat, clients, drive, lease as lease_cmd};
use nursebot_tests::{SERVE_ON_FREE_PORTS, TestServer};
use robot_core::config::{MechanismParams, RobotParams};
use robot_core::hardware::cia402::FOLLOWING_ERROR_WINDOW_OFF;
use robot_core::hardware::file::{FOLLOWING_ERROR_TIMEOUT_MS, ROD_FOLLOWING_ERROR_WINDOW_MM};
use robot_core::mechanism::Mechanism;
use robot_core::plan::{LIFT, Planner, SLEW, SLIDE};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

type Records = RecordsClient<AuthedChannel>;

/// The bus cycle the tests run at, ms: generous for a drive simulator in Python. Three cycles
/// (the budget, 135 ms) leave 15 ms of the 150 ms bound for the answer's way to the bus
/// thread and the loop's tick.
const CYCLE_MS: f64 = 45.0;
/// The request timeout, ms.
const TIMEOUT_MS: f64 = 40.0;
/// The drives' communication watchdog, ms.
const WATCHDOG_MS: u32 = 500;
/// The issue's bound on detecting a fault on the bus, ms ("within 3 bus cycles and at most
/// 150 ms"; the tests' budget is 3 cycles).
const DETECT_MAX_MS: f64 = 150.0;
/// The RTU line's baud rate in the tests (the bench measures 19 200 too).
const RTU_BAUD: u32 = 115_200;
/// How long a test waits for something that takes a few bus cycles (a loaded CI machine).
const A_WHILE: Duration = Duration::from_secs(20);
/// How long a whole transfer may take in real time on a loaded machine (about 90 s at 0.5 m).
const A_TRANSFER: Duration = Duration::from_secs(300);
/// The transfers' travel, m: short, so that real time stays short.
const DISTANCE_M: f64 = 0.5;
/// CiA 301 error code of a drive whose communication watchdog ran out (the simulator's).
const ERROR_COMMUNICATION: u64 = 0x8130;
/// The drive the faults are injected into (rod 2: neither the first nor the last on the bus).
const FAULTY: u8 = 2;
/// A late answer in the fault table: two cycles, well beyond the timeout.
const LATE_MS: u32 = 2 * CYCLE_MS as u32;

/// The drives where the simulated robot starts: the rods at their home lengths, the slide, lift
/// and slewing parked (in counts).
fn start_drives(axes: bool) -> Vec<(u8, i32)> {
    let m = Mechanism::new(MechanismParams::shipped());
    let rods = m.inverse_kinematics(&m.home()).rod_lengths_m;
    let mut drives: Vec<(u8, i32)> = (0..4)
        .map(|i| (i as u8 + 1, (rods[i] * COUNTS_PER_M).round() as i32))
        .collect();
    if axes {
        let parked = Planner::new(MechanismParams::shipped(), RobotParams::shipped()).parked();
        drives.push((SLIDE_UNIT, (parked[SLIDE] * COUNTS_PER_M).round() as i32));
        drives.push((LIFT_UNIT, (parked[LIFT] * COUNTS_PER_M).round() as i32));
        drives.push((SLEWING_UNIT, (parked[SLEW] * COUNTS_PER_RAD).round() as i32));
    }
    drives
}

/// The transports the tests run on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Wire {
    Tcp,
    Rtu,
}

/// Drive simulators, a hardware file for them and a server on it.
struct Rig {
    /// The simulators, each with the units it serves.
    sims: Vec<(Vec<u8>, DriveSim)>,
    server: TestServer,
    file: PathBuf,
    /// Every drive's unit id.
    units: Vec<u8>,
    /// The rods' drives check their following error (the hardware file's default window), or
    /// not (`following_error_window_mm = 0`: the drives' own setting, off in the simulator).
    following_error: bool,
    _dir: nursebot_tests::TempDir,
}

/// The `transport = ...` lines of a hardware file's bus on an RTU pty.
fn rtu_transport(sim: &DriveSim) -> String {
    let port = sim.rtu_robot_end.clone().expect("a pty");
    format!(
        "transport = \"rtu\"\nport = \"{}\"\nbaud = {RTU_BAUD}",
        port.display()
    )
}

/// A hardware file with the rods on one RTU line (`rods`, bus `rods`) and the slide, lift and
/// slewing on another (`axes`, bus `axes`), each with its own bus thread, at the tests' timing.
fn two_rtu_lines(rods: &DriveSim, axes: &DriveSim) -> String {
    let line = |name: &str, sim: &DriveSim| {
        rods_on_a_bus(&rtu_transport(sim), CYCLE_MS, TIMEOUT_MS, WATCHDOG_MS)
            .split_once("\n\n[rods]")
            .expect("a bus, then the rods")
            .0
            .replace("[bus.main]", &format!("[bus.{name}]"))
    };
    let mut file = format!("{}\n\n{}\n", line("rods", rods), line("axes", axes));
    file.push_str(&format!(
        "\n[rods]\nbackend = \"bus\"\nbus = \"rods\"\nunits = [1, 2, 3, 4]\ncounts_per_unit = {COUNTS_PER_M}\n"
    ));
    for (axis, unit, counts) in [
        ("slide", SLIDE_UNIT, COUNTS_PER_M),
        ("lift", LIFT_UNIT, COUNTS_PER_M),
        ("slewing", SLEWING_UNIT, COUNTS_PER_RAD),
    ] {
        file.push_str(&format!(
            "\n[{axis}]\nbackend = \"bus\"\nbus = \"axes\"\nunits = [{unit}]\ncounts_per_unit = {counts}\n"
        ));
    }
    file
}

impl Rig {
    /// The rods (and, with `axes`, the slide, lift and slewing) on one bus over `wire`; over
    /// RTU with the axes, on two lines, the rods on one and the slide, lift and slewing on the
    /// other, a simulator on each (seven drives do not fit one line's cycle: docs/HARDWARE.md,
    /// *Two RTU lines*).
    fn start(wire: Wire, label: &str, axes: bool) -> Self {
        Self::start_with(wire, label, axes, true)
    }

    /// As [`start`](Self::start), the rods' drives with their following error check set up by
    /// the hardware file (`following_error`) or left as the drives have it (off).
    fn start_with(wire: Wire, label: &str, axes: bool, following_error: bool) -> Self {
        let dir = nursebot_tests::TempDir::new(label);
        let path = dir.path().to_path_buf();
        let drives = start_drives(axes);
        let (sims, text) = match (wire, axes) {
            (Wire::Tcp, _) => {
                let sim = DriveSim::tcp(&drives);
                let port = sim.tcp_port.expect("a TCP port");
                let transport = format!("transport = \"tcp\"\naddress = \"127.0.0.1:{port}\"");
                let text = if axes {
                    axes_on_a_bus(&transport, CYCLE_MS, TIMEOUT_MS, WATCHDOG_MS)
                } else {
                    rods_on_a_bus(&transport, CYCLE_MS, TIMEOUT_MS, WATCHDOG_MS)
                };
                (vec![(drives.clone(), sim)], text)
            }
            (Wire::Rtu, false) => {
                let sim = DriveSim::rtu(&drives, RTU_BAUD, &path);
                let text = rods_on_a_bus(&rtu_transport(&sim), CYCLE_MS, TIMEOUT_MS, WATCHDOG_MS);
                (vec![(drives.clone(), sim)], text)
            }
            (Wire::Rtu, true) => {
                let (rods, others): (Vec<_>, Vec<_>) =
                    drives.iter().copied().partition(|(unit, _)| *unit <= 4);
                let rods_sim = DriveSim::rtu_line(&rods, RTU_BAUD, &path, "rods");
                let axes_sim = DriveSim::rtu_line(&others, RTU_BAUD, &path, "axes");
                let text = two_rtu_lines(&rods_sim, &axes_sim);
                (vec![(rods, rods_sim), (others, axes_sim)], text)
            }
        };
        let text = if following_error {
            text
        } else {
            let rods =
                format!("bus = \"main\"\nunits = [1, 2, 3, 4]\ncounts_per_unit = {COUNTS_PER_M}\n");
            assert!(text.contains(&rods), "the rods on bus main: {text}");
            text.replace(&rods, &format!("{rods}following_error_window_mm = 0\n"))
        };
        let file = path.join("hardware.toml");
        std::fs::write(&file, text).unwrap();
        let server = TestServer::start_with_hardware(&path, &path.join("nursebot.db"), &file);
        Self {
            sims: sims
                .into_iter()
                .map(|(d, sim)| (d.iter().map(|(u, _)| *u).collect(), sim))
                .collect(),
            server,
            file,
            units: drives.iter().map(|(u, _)| *u).collect(),
            following_error,
            _dir: dir,
        }
    }

    /// The simulator serving drive `unit`.
    fn sim(&mut self, unit: u8) -> &mut DriveSim {
        let (_, sim) = self
            .sims
            .iter_mut()
            .find(|(units, _)| units.contains(&unit))
            .expect("a simulator serves every unit");
        sim
    }

    /// Where robot time 0 is on CLOCK_MONOTONIC, s (the server logs it when its loop starts).
    fn robot_epoch_s(&self) -> f64 {
        robot_epoch_s(&self.server.stderr()).expect("the server logs robot time 0")
    }

    /// A lease holder's clients, and the lease's heartbeat running beside them: a test that
    /// waits on the simulator (or is descheduled) does not let the lease lapse.
    async fn nurse(&self) -> (Control, Records, String, Heartbeat) {
        let token = self.server.token("nurse", "Nurse A");
        let c = clients(&self.server, &token).await;
        let (mut control, records) = (c.control, c.records);
        let lease = control
            .acquire_lease(nursebot_server::proto::AcquireLeaseRequest::default())
            .await
            .expect("AcquireLease")
            .into_inner()
            .lease_id;
        let plain = RobotControlClient::new(rpc::connect(&self.server).await);
        let beat = Heartbeat::start(&plain, &token, &lease);
        (control, records, lease, beat)
    }

    /// Every drive at rest.
    fn drives_at_rest(&mut self) {
        for unit in self.units.clone() {
            self.sim(unit)
                .wait_for(unit, A_WHILE, |d| d["velocity"].as_f64() == Some(0.0));
        }
    }
}

/// The last `robot time 0 is CLOCK_MONOTONIC N ns` in a server's log, s.
fn robot_epoch_s(log: &str) -> Option<f64> {
    const MARK: &str = "robot time 0 is CLOCK_MONOTONIC ";
    let at = log.rfind(MARK)? + MARK.len();
    let digits: String = log[at..].chars().take_while(char::is_ascii_digit).collect();
    digits.parse::<u64>().ok().map(|ns| ns as f64 / 1e9)
}

/// Heartbeats and polls until `done`, confirming the sling on the way and checking every state
/// seen against the rods' stroke (a rod reads empty, NaN, only while its drive is failed).
async fn drive_until(
    c: &mut Control,
    lease: &str,
    timeout: Duration,
    done: impl Fn(&RobotState) -> bool,
) -> RobotState {
    let limits = MechanismParams::shipped().limits;
    drive(c, lease, Drive::CONFIRMING, timeout, |s| {
        for (i, l) in s.rod_lengths_m.iter().enumerate() {
            assert!(
                !l.is_finite() || (limits.rod_min_m - 1e-4..=limits.rod_max_m + 1e-4).contains(l),
                "rod {} at {l} m in {}",
                i + 1,
                s.phase_name
            );
        }
        done(s)
    })
    .await
}

/// Starts a chair-to-bed transfer of a new patient under `lease`; returns its id.
async fn start_transfer(c: &mut Control, records: &mut Records, lease: &str) -> i64 {
    let patient = rpc::create_patient(records).await;
    c.start_transfer(StartTransferRequest {
        lease_id: lease.into(),
        patient_id: patient,
        from: rpc::surface(SurfaceKind::Chair),
        to: rpc::surface(SurfaceKind::Bed),
        distance_m: Some(DISTANCE_M),
    })
    .await
    .expect("StartTransfer")
    .into_inner()
    .transfer_id
}

/// What the robot reports for each axis on the bus is what the drive on the wire says.
fn assert_axes_are_the_drives(s: &RobotState, rig: &mut Rig) {
    for unit in rig.units.clone() {
        let counts = rig.sim(unit).drive(unit)["position"].as_f64().unwrap();
        let (what, robot, drive, tolerance) = match unit {
            1..=4 => (
                format!("rod {unit}"),
                s.rod_lengths_m[usize::from(unit - 1)],
                counts / COUNTS_PER_M,
                // The two reads are a few cycles apart while the rods move (at most 7 mm/s).
                0.002,
            ),
            SLIDE_UNIT => ("slide".into(), s.slide_m, counts / COUNTS_PER_M, 0.002),
            LIFT_UNIT => ("lift".into(), s.lift_m, counts / COUNTS_PER_M, 0.002),
            _ => (
                "slewing".into(),
                s.slewing_deg,
                (counts / COUNTS_PER_RAD).to_degrees(),
                0.1,
            ),
        };
        assert!(
            (robot - drive).abs() < tolerance,
            "{what}: the robot says {robot}, the drive {drive}"
        );
    }
}

/// Bring-up: configured (the watchdog and the following error window and time-out written),
/// every drive answering, the robot idle with no fault, every axis read where its drive is.
async fn brought_up(rig: &mut Rig, c: &mut Control) {
    let rod_window = (ROD_FOLLOWING_ERROR_WINDOW_MM / 1000.0 * COUNTS_PER_M).round() as u64;
    for unit in rig.units.clone() {
        let d = rig
            .sim(unit)
            .wait_for(unit, A_WHILE, |d| d["requests"].as_u64() > Some(10));
        assert_eq!(d["watchdog_ms"].as_u64(), Some(u64::from(WATCHDOG_MS)));
        let window = d["following_window"].as_u64();
        if unit > 4 {
            assert_ne!(window, Some(u64::from(FOLLOWING_ERROR_WINDOW_OFF)), "{d}");
        } else if rig.following_error {
            assert_eq!(window, Some(rod_window), "{d}");
            assert_eq!(
                d["following_timeout_ms"].as_u64(),
                Some(u64::from(FOLLOWING_ERROR_TIMEOUT_MS)),
                "{d}"
            );
        } else {
            assert_eq!(window, Some(u64::from(FOLLOWING_ERROR_WINDOW_OFF)), "{d}");
        }
    }
    let until = Instant::now() + A_WHILE;
    let idle = loop {
        let s = rpc::state(c).await;
        if s.phase == Phase::Idle as i32 && s.rod_lengths_m.iter().all(|l| l.is_finite()) {
            break s;
        }
        assert!(Instant::now() < until, "not idle: {s:?}");
        tokio::time::sleep(rpc::POLL).await;
    };
    assert_eq!(idle.fault_code, "", "a fault at bring-up");
    assert_axes_are_the_drives(&idle, rig);
}

/// The transfer ended completed, through every stage, with no fault recorded but those in
/// `expected` (an emergency stop is recorded as one) and every rod force within its rating.
/// The records follow the robot: its outcome and its last stage's summary are stored a little
/// after the robot reports the transfer completed (on a loaded machine, seconds), so this waits
/// for them.
async fn assert_completed_within_limits(
    records: &mut Records,
    transfer_id: i64,
    expected: &[&str],
) {
    let until = Instant::now() + A_WHILE;
    let detail = loop {
        let detail = records
            .get_transfer(GetTransferRequest { transfer_id })
            .await
            .unwrap()
            .into_inner();
        let stored = detail
            .transfer
            .as_ref()
            .is_some_and(|t| t.outcome != "in_progress")
            && detail.stages.iter().any(|s| s.stage == "lower");
        if stored || Instant::now() >= until {
            break detail;
        }
        tokio::time::sleep(rpc::POLL).await;
    };
    let t = detail.transfer.expect("the transfer");
    assert_eq!(t.outcome, "completed");
    assert!(
        detail
            .faults
            .iter()
            .all(|f| expected.contains(&f.code.as_str())),
        "{:?}",
        detail.faults
    );
    let rating = MechanismParams::shipped().limits.rod_force_max_n;
    for stage in &detail.stages {
        for f in stage.max_force_n.iter().chain(&stage.min_force_n) {
            assert!(f.abs() <= rating, "{}: {f} N", stage.stage);
        }
    }
    for stage in ["approach", "lift", "steady_transport", "lower"] {
        assert!(
            detail.stages.iter().any(|s| s.stage == stage),
            "no {stage} stage: {:?}",
            detail.stages
        );
    }
}

/// A whole transfer with the rods, slide, lift and slewing on the bus: paused in the lift (every
/// drive at rest and staying there), resumed; the emergency stop in the steady transport (every
/// drive quick-stopped), released, resumed; completed within every limit with its stages
/// stored; then a second transfer aborted in its approach, every axis read where its drive is.
async fn a_whole_transfer(mut rig: Rig) {
    let (mut c, mut records, lease, _beat) = rig.nurse().await;
    brought_up(&mut rig, &mut c).await;
    let id = start_transfer(&mut c, &mut records, &lease).await;

    // Pause in the lift: every drive comes to rest and stays there.
    drive_until(&mut c, &lease, A_TRANSFER, |s| {
        s.phase == Phase::Lift as i32
    })
    .await;
    c.pause(lease_cmd(&lease)).await.unwrap();
    let paused = drive_until(&mut c, &lease, A_WHILE, |s| s.phase == Phase::Paused as i32).await;
    rig.drives_at_rest();
    let at_rest: Vec<Option<f64>> = rig
        .units
        .clone()
        .into_iter()
        .map(|u| rig.sim(u).drive(u)["position"].as_f64())
        .collect();
    // Still there five cycles of robot time on.
    drive_until(&mut c, &lease, A_WHILE, |s| {
        s.robot_time_s > paused.robot_time_s + 5.0 * CYCLE_MS / 1000.0
    })
    .await;
    for (unit, was) in rig.units.clone().into_iter().zip(&at_rest) {
        assert_eq!(
            rig.sim(unit).drive(unit)["position"].as_f64(),
            *was,
            "drive {unit} moved while paused"
        );
    }
    c.resume(lease_cmd(&lease)).await.unwrap();
    drive_until(&mut c, &lease, A_WHILE, |s| s.phase != Phase::Paused as i32).await;
    for unit in rig.units.clone() {
        rig.sim(unit)
            .wait_for(unit, A_WHILE, |d| d["state"] == "OperationEnabled");
    }

    // The emergency stop in the steady transport: every drive quick-stopped; released, the
    // robot holds, and goes on at a person's command.
    drive_until(&mut c, &lease, A_TRANSFER, |s| {
        s.phase == Phase::SteadyTransport as i32
    })
    .await;
    c.emergency_stop(EmergencyStopRequest {
        reason: "test".into(),
    })
    .await
    .unwrap();
    drive_until(&mut c, &lease, A_WHILE, |s| {
        s.phase == Phase::EmergencyStopped as i32
    })
    .await;
    for unit in rig.units.clone() {
        rig.sim(unit).wait_for(unit, A_WHILE, |d| {
            d["state"] == "QuickStopActive" && d["velocity"].as_f64() == Some(0.0)
        });
    }
    c.release_emergency_stop(lease_cmd(&lease)).await.unwrap();
    drive_until(&mut c, &lease, A_WHILE, |s| s.phase == Phase::Held as i32).await;
    c.resume(lease_cmd(&lease)).await.unwrap();
    let end = drive_until(&mut c, &lease, A_TRANSFER, |s| {
        s.phase == Phase::Completed as i32 || s.phase == Phase::Held as i32
    })
    .await;
    assert_eq!(end.phase, Phase::Completed as i32, "{}", end.fault_code);
    assert_completed_within_limits(&mut records, id, &["emergency_stop"]).await;

    // A second transfer aborted in its approach stops where it is, every axis read where its
    // drive is.
    start_transfer(&mut c, &mut records, &lease).await;
    drive_until(&mut c, &lease, A_WHILE, |s| {
        s.phase == Phase::Approach as i32
    })
    .await;
    c.abort(lease_cmd(&lease)).await.unwrap();
    drive_until(&mut c, &lease, A_WHILE, |s| {
        s.phase == Phase::Aborted as i32
    })
    .await;
    rig.drives_at_rest();
    let rest = drive_until(&mut c, &lease, A_WHILE, |s| {
        s.rod_lengths_m.iter().all(|l| l.is_finite())
    })
    .await;
    assert_axes_are_the_drives(&rest, &mut rig);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_whole_transfer_over_modbus_tcp_pauses_resumes_stops_on_the_emergency_stop_and_aborts() {
    a_whole_transfer(Rig::start(Wire::Tcp, "fieldbus-tcp-whole", true)).await;
}

/// Over RTU on two lines (the rods on one, the slide, lift and slewing on the other), as a robot
/// with seven drives is wired.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_whole_transfer_over_two_modbus_rtu_lines_pauses_resumes_stops_on_the_emergency_stop_and_aborts()
 {
    a_whole_transfer(Rig::start(Wire::Rtu, "fieldbus-rtu-whole", true)).await;
}

/// One row of the fault table.
#[derive(Debug, Clone, Copy)]
struct Case {
    /// The simulator's fault mode.
    mode: &'static str,
    /// Its `ms` (late answers).
    ms: u32,
    /// The motion it is injected in: a stage of the transfer, or `Recovering` (the recovery
    /// lowering after the fault before it).
    stage: Phase,
    /// The fault code the robot records.
    code: &'static str,
}

impl Case {
    /// The states the faulted drive may be stopped in. A drive that answers only exceptions, or
    /// whose every request drops the connection, cannot be commanded (it refuses or never gets
    /// the quick stop) and still hears requests, so its watchdog does not run out: it stays
    /// *operation enabled*, at rest at the last target it took. A silent drive stops by its
    /// watchdog, a faulted one by its fault reaction; the others take the quick stop (a late
    /// or corrupt answer is an answer to a request the drive carried out).
    fn faulted_states(&self) -> &'static [&'static str] {
        match self.mode {
            "exception" | "drop" => &["OperationEnabled"],
            "silent" | "drive-fault" => &["Fault"],
            "stall" => &["QuickStopActive"],
            _ => &["QuickStopActive", "Fault"],
        }
    }
}

fn case(mode: &'static str, ms: u32, stage: Phase, code: &'static str) -> Case {
    Case {
        mode,
        ms,
        stage,
        code,
    }
}

/// A drive's speed, counts/s, above which a stall is seen from the signals (the monitor's
/// `stall_min_speed_mm_s`, 1 mm/s, with room; a count is 10 µm) and within the detection bound
/// from the drive's following error bit (docs/HARDWARE.md, *A stall*: above about 0.6 mm/s at
/// the tests' bus).
const MOVING_COUNTS_S: f64 = 150.0;

/// One transfer under `lease` with `cases` injected one after another into its drive
/// [`FAULTY`]: the first in its stage of the transfer, each next one (`Recovering`) in the
/// recovery lowering after the one before. Each is asserted held with its code, rod and
/// detection time (from the records; within the bound, except a stall on drives without the
/// following error check), every drive stopped, the fault recorded on the transfer;
/// then cleared, reset while the robot holds, and recovered: an abort in the approach (nobody
/// in the sling), otherwise a recovery lowering onto `onto`, which the next case interrupts or
/// which runs to its end.
async fn fault_chain(
    rig: &mut Rig,
    c: &mut Control,
    records: &mut Records,
    lease: &str,
    epoch_s: f64,
    onto: SurfaceKind,
    cases: &[Case],
) {
    let id = start_transfer(c, records, lease).await;
    for (k, case) in cases.iter().enumerate() {
        let what = format!("{} in {:?}", case.mode, case.stage);
        drive_until(c, lease, A_TRANSFER, |s| s.phase == case.stage as i32).await;
        // Under way: the drives are enabled, and for a stall the faulty one moves fast enough
        // for one to show.
        rig.sim(FAULTY)
            .wait_for(FAULTY, A_WHILE, |d| d["state"] == "OperationEnabled");
        if case.mode == "stall" {
            rig.sim(FAULTY).wait_for(FAULTY, A_TRANSFER, |d| {
                d["velocity"]
                    .as_f64()
                    .is_some_and(|v| v.abs() > MOVING_COUNTS_S)
            });
        }
        rig.sim(FAULTY).fault(FAULTY, case.mode, case.ms);
        let on_s = rig.sim(FAULTY).drive(FAULTY)["fault_on_monotonic_s"]
            .as_f64()
            .expect("the simulator's stamp");
        let held = drive_until(c, lease, A_WHILE, |s| s.phase == Phase::Held as i32).await;
        assert_eq!(held.fault_code, case.code, "{what}");
        assert_eq!(held.fault_rod, i32::from(FAULTY), "{what}");
        // Robot time 0 is exactly the logged epoch, and a tick's time is its deadline, at or
        // just before it ran.
        let detect_ms = (held.fault_at_s - (on_s - epoch_s)) * 1000.0;
        eprintln!(
            "{what}: {} detected {detect_ms:.1} ms after it was switched on",
            case.code
        );
        // A stall on drives with the check: the drive set its following error bit after the
        // stall began, and the robot held within 3 bus cycles of the bit.
        let bit_on_s = rig.sim(FAULTY).drive(FAULTY)["following_error_on_monotonic_s"].as_f64();
        if case.mode == "stall" && rig.following_error {
            let bit_on_s = bit_on_s.expect("the stalled drive set its following error bit");
            assert!(
                bit_on_s > on_s,
                "{what}: the bit {bit_on_s} s, the stall {on_s} s"
            );
            let after_bit_ms = (held.fault_at_s - (bit_on_s - epoch_s)) * 1000.0;
            eprintln!(
                "{what}: the drive's bit {:.1} ms after the stall, held {after_bit_ms:.1} ms after the bit",
                (bit_on_s - on_s) * 1000.0
            );
            assert!(
                after_bit_ms <= 3.0 * CYCLE_MS,
                "{what}: held {after_bit_ms:.1} ms after the drive's bit (bound 3 cycles, {} ms)",
                3.0 * CYCLE_MS
            );
        } else if case.mode == "stall" {
            assert_eq!(
                bit_on_s, None,
                "{what}: a drive without the check set the bit"
            );
        }
        // Every fault within the bound; a stall on drives without the following error check is
        // seen from the signals only, over the monitor's stall window (the backstop).
        if rig.following_error || case.mode != "stall" {
            assert!(
                detect_ms <= DETECT_MAX_MS,
                "{what}: detected {detect_ms:.1} ms after it began (bound {DETECT_MAX_MS} ms)"
            );
        }
        // Every drive stopped: the others quick-stopped, the faulted one as its mode allows.
        for unit in 1..=4u8 {
            let states: &[&str] = if unit == FAULTY {
                case.faulted_states()
            } else {
                &["QuickStopActive"]
            };
            rig.sim(unit).wait_for(unit, A_WHILE, |d| {
                d["velocity"].as_f64() == Some(0.0) && states.iter().any(|s| d["state"] == *s)
            });
        }
        // Recorded with its code on the transfer.
        let detail = records
            .get_transfer(GetTransferRequest { transfer_id: id })
            .await
            .unwrap()
            .into_inner();
        assert!(
            detail
                .faults
                .iter()
                .any(|f| f.code == case.code && f.rod == i32::from(FAULTY)),
            "{what}: {:?}",
            detail.faults
        );
        // The drive returns; the robot resets it while held; every rod reads again.
        rig.sim(FAULTY).clear(FAULTY);
        rig.sim(FAULTY).wait_for(FAULTY, A_WHILE, |d| {
            d["state"] != "Fault" && d["state"] != "FaultReactionActive"
        });
        drive_until(c, lease, A_WHILE, |s| {
            s.rod_lengths_m.iter().all(|l| l.is_finite())
        })
        .await;
        // Recovered: refused while the fault is still present, so asked again until taken.
        let approach = case.stage == Phase::Approach;
        let until = Instant::now() + A_WHILE;
        loop {
            let r = if approach {
                c.abort(lease_cmd(lease)).await
            } else {
                c.recover(SurfaceCommand {
                    lease_id: lease.into(),
                    surface: rpc::surface(onto),
                })
                .await
            };
            if r.is_ok() {
                break;
            }
            assert!(Instant::now() < until, "{what}: not recovered: {r:?}");
            tokio::time::sleep(rpc::POLL).await;
        }
        if cases
            .get(k + 1)
            .is_some_and(|n| n.stage == Phase::Recovering)
        {
            continue;
        }
        let wanted = if approach {
            Phase::Aborted
        } else {
            Phase::Recovered
        };
        let end = drive_until(c, lease, A_TRANSFER, |s| {
            s.phase == wanted as i32 || s.phase == Phase::Held as i32
        })
        .await;
        assert_eq!(end.phase, wanted as i32, "{what}: {}", end.fault_code);
        for unit in 1..=4u8 {
            let d = rig.sim(unit).drive(unit);
            assert!(
                d["state"] != "Fault",
                "{what}: drive {unit} left in fault: {d}"
            );
        }
    }
}

/// Runs each chain of `chains` (a transfer each, recovered onto its surface) on one server and
/// simulator with the rods on one bus.
async fn fault_table(wire: Wire, label: &str, chains: &[(SurfaceKind, &[Case])]) {
    fault_table_with(wire, label, true, chains).await;
}

/// As [`fault_table`], the rods' drives with their following error check set up or not
/// ([`Rig::start_with`]); the rig, for what is left to check.
async fn fault_table_with(
    wire: Wire,
    label: &str,
    following_error: bool,
    chains: &[(SurfaceKind, &[Case])],
) -> Rig {
    let mut rig = Rig::start_with(wire, label, false, following_error);
    let (mut c, mut records, lease, _beat) = rig.nurse().await;
    brought_up(&mut rig, &mut c).await;
    let epoch_s = rig.robot_epoch_s();
    for (onto, cases) in chains {
        fault_chain(
            &mut rig,
            &mut c,
            &mut records,
            &lease,
            epoch_s,
            *onto,
            cases,
        )
        .await;
    }
    rig
}

/// A stall on rod drives without the following error check (`following_error_window_mm = 0`:
/// the drives' own setting, off): the fault monitor's stall window, the backstop, still sees it
/// from the signals and holds the robot with `rod_stall`, later than the bus's bound (the stall
/// window on a bus is 100 ms and the stale budget, *Latency*); the approach is then aborted.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stall_on_drives_without_a_following_error_check_is_seen_from_the_signals_on_modbus_tcp()
{
    let mut rig = fault_table_with(
        Wire::Tcp,
        "fieldbus-stall-backstop",
        false,
        &[(
            SurfaceKind::Chair,
            &[case("stall", 0, Phase::Approach, "rod_stall")],
        )],
    )
    .await;
    // Never the drive's bit: it has no check.
    let d = rig.sim(FAULTY).drive(FAULTY);
    assert!(d["following_error_on_monotonic_s"].is_null(), "{d}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_fault_in_the_approach_on_modbus_tcp_holds_the_robot_with_its_code_and_recovers() {
    use Phase::Approach;
    use SurfaceKind::Chair;
    fault_table(
        Wire::Tcp,
        "fieldbus-faults-approach",
        &[
            (Chair, &[case("silent", 0, Approach, "device_timeout")]),
            (Chair, &[case("late", LATE_MS, Approach, "device_timeout")]),
            (Chair, &[case("exception", 0, Approach, "device_fault")]),
            (Chair, &[case("drive-fault", 0, Approach, "device_fault")]),
            (Chair, &[case("drop", 0, Approach, "device_disconnected")]),
        ],
    )
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stall_in_the_lift_then_faults_in_its_recovery_lowering_on_modbus_tcp() {
    use Phase::{Lift, Recovering};
    fault_table(
        Wire::Tcp,
        "fieldbus-faults-lift",
        &[(
            SurfaceKind::Chair,
            &[
                case("stall", 0, Lift, "rod_stall"),
                case("exception", 0, Recovering, "device_fault"),
                case("drop", 0, Recovering, "device_disconnected"),
                case("silent", 0, Recovering, "device_timeout"),
            ],
        )],
    )
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_drive_fault_in_the_steady_transport_then_faults_in_its_recovery_on_modbus_tcp() {
    use Phase::{Recovering, SteadyTransport};
    fault_table(
        Wire::Tcp,
        "fieldbus-faults-transport",
        &[(
            SurfaceKind::Bed,
            &[
                case("drive-fault", 0, SteadyTransport, "device_fault"),
                case("drop", 0, Recovering, "device_disconnected"),
                case("exception", 0, Recovering, "device_fault"),
            ],
        )],
    )
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stall_in_the_lower_stage_then_faults_in_its_recovery_on_modbus_tcp() {
    use Phase::{Lower, Recovering};
    fault_table(
        Wire::Tcp,
        "fieldbus-faults-lower",
        &[(
            SurfaceKind::Bed,
            &[
                case("stall", 0, Lower, "rod_stall"),
                case("exception", 0, Recovering, "device_fault"),
                case("drive-fault", 0, Recovering, "device_fault"),
                case("late", LATE_MS, Recovering, "device_timeout"),
            ],
        )],
    )
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_corrupt_frame_on_modbus_rtu_holds_the_robot_and_recovers() {
    use Phase::Approach;
    fault_table(
        Wire::Rtu,
        "fieldbus-faults-rtu",
        &[(
            SurfaceKind::Chair,
            &[case("corrupt", 0, Approach, "device_timeout")],
        )],
    )
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_killed_mid_lift_leaves_the_drives_stopped_by_their_watchdog() {
    let mut rig = Rig::start(Wire::Tcp, "fieldbus-kill9", false);
    let (mut c, mut records, lease, beat) = rig.nurse().await;
    brought_up(&mut rig, &mut c).await;
    start_transfer(&mut c, &mut records, &lease).await;
    drive_until(&mut c, &lease, A_TRANSFER, |s| {
        s.phase == Phase::Lift as i32
    })
    .await;
    for unit in 1..=4u8 {
        rig.sim(unit).wait_for(unit, A_WHILE, |d| {
            d["state"] == "OperationEnabled" && d["velocity"].as_f64().is_some_and(|v| v != 0.0)
        });
    }
    drop(beat);
    rig.server.kill9();
    // Nobody talks to the drives: each stops by its own watchdog, in fault 0x8130.
    let mut stopped = Vec::new();
    for unit in 1..=4u8 {
        let d = rig.sim(unit).wait_for(unit, A_WHILE, |d| {
            d["state"] == "Fault" && d["velocity"].as_f64() == Some(0.0)
        });
        assert_eq!(d["error_code"].as_u64(), Some(ERROR_COMMUNICATION), "{d}");
        stopped.push(d["position"].as_f64().unwrap());
    }
    // The restart finds them where they are: the rods read the drives' positions (the fault
    // reset while the robot holds), the person is in the sling, and the robot waits for a
    // person's recovery command.
    let file = rig.file.to_str().unwrap().to_string();
    let again = rig.server.restart_with(&["--hardware", &file]);
    let token = again.token("nurse", "Nurse A");
    let mut c = clients(&again, &token).await.control;
    let until = Instant::now() + A_WHILE;
    let s = loop {
        let s = rpc::state(&mut c).await;
        if s.phase == Phase::RecoveryRequired as i32
            && s.rod_lengths_m.iter().all(|l| l.is_finite())
        {
            break s;
        }
        assert!(Instant::now() < until, "after the restart: {s:?}");
        tokio::time::sleep(rpc::POLL).await;
    };
    assert!(s.person_in_sling);
    for unit in 1..=4u8 {
        let robot_m = s.rod_lengths_m[usize::from(unit - 1)];
        let drive_m = stopped[usize::from(unit - 1)] / COUNTS_PER_M;
        assert!(
            (robot_m - drive_m).abs() <= 2.0 / COUNTS_PER_M,
            "rod {unit}: robot {robot_m} m, the stopped drive {drive_m} m"
        );
        let d = rig.sim(unit).drive(unit);
        assert_eq!(d["position"].as_f64(), Some(stopped[usize::from(unit - 1)]));
    }
}

#[test]
fn a_bad_hardware_file_is_refused_naming_the_key() {
    let dir_guard = nursebot_tests::TempDir::new("fieldbus-bad");
    let dir: &Path = dir_guard.path();
    let file = dir.join("hardware.toml");
    std::fs::write(
        &file,
        rods_on_a_bus("transport = \"can\"", CYCLE_MS, TIMEOUT_MS, WATCHDOG_MS),
    )
    .unwrap();
    let db = dir.join("db");
    let mut args = SERVE_ON_FREE_PORTS.to_vec();
    args.extend([db.to_str().unwrap(), "--hardware", file.to_str().unwrap()]);
    let out = nursebot_tests::run(&args, "");
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bus.main.transport"), "{err}");
}
