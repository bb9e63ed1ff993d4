//! `nursebot serve` with the rods on a Modbus bus (`--hardware`), against the drive simulator on
//! the wire (tests/drive_sim/, pymodbus; over Modbus TCP on loopback, and Modbus RTU on a socat
//! pseudo-terminal pair): the CiA 402 drives are brought up and configured, follow the loop's
//! set-points, and a drive that fails holds the robot with every drive stopped, recorded with its
//! code; the drive comes back, is reset while the robot holds, and the transfer goes on to its end.

use nursebot_server::grpc::AuthedChannel;
use nursebot_server::proto::records_client::RecordsClient;
use nursebot_server::proto::{LeaseCommand, Phase, RobotState};
use nursebot_tests::drive_sim::{COUNTS_PER_M, DriveSim, rods_on_a_bus};
use nursebot_tests::rpc::{self, Control, Drive, clients, drive, state};
use nursebot_tests::{SERVE_ON_FREE_PORTS, TestServer};
use robot_core::config::MechanismParams;
use robot_core::mechanism::Mechanism;
use std::time::{Duration, Instant};

/// The bus cycle the tests run at, ms: generous, because the drive simulator is Python on a
/// machine shared with other builds (a request that misses its timeout is a fault, rightly).
const CYCLE_MS: f64 = 50.0;
/// The request timeout, ms.
const TIMEOUT_MS: f64 = 45.0;
/// The drives' communication watchdog, ms.
const WATCHDOG_MS: u32 = 500;
/// The RTU line's baud rate in the tests.
const RTU_BAUD: u32 = 115_200;
/// How long a test waits for something that takes a few bus cycles (a loaded CI machine).
const A_WHILE: Duration = Duration::from_secs(20);

/// The drives at the rods' home lengths, in counts.
fn home_drives() -> Vec<(u8, i32)> {
    let m = Mechanism::new(MechanismParams::shipped());
    let rods = m.inverse_kinematics(&m.home()).rod_lengths_m;
    (0..4)
        .map(|i| (i as u8 + 1, (rods[i] * COUNTS_PER_M).round() as i32))
        .collect()
}

async fn control(server: &TestServer, token: &str) -> (Control, RecordsClient<AuthedChannel>) {
    let c = clients(server, token).await;
    (c.control, c.records)
}

/// Heartbeats while polling until `done` holds; confirms the sling on the way.
async fn drive_until(
    c: &mut Control,
    lease: &str,
    timeout: Duration,
    done: impl Fn(&RobotState) -> bool,
) -> RobotState {
    drive(c, lease, Drive::CONFIRMING, timeout, done).await
}

/// Starts a transfer (chair to bed) and returns the lease.
async fn start_transfer(c: &mut Control, records: &mut RecordsClient<AuthedChannel>) -> String {
    let patient = rpc::create_patient(records).await;
    rpc::start_chair_to_bed(c, patient, Some(1.5)).await.0
}

/// The rods' lengths the robot reports are the drives' positions on the wire.
fn assert_rods_are_the_drives(s: &RobotState, sim: &mut DriveSim) {
    for unit in 1..=4u8 {
        let d = sim.drive(unit);
        let drive_m = d["position"].as_f64().unwrap() / COUNTS_PER_M;
        let robot_m = s.rod_lengths_m[usize::from(unit - 1)];
        // The two reads are a few cycles apart while the rods move (at most 7 mm/s).
        assert!(
            (drive_m - robot_m).abs() < 0.002,
            "rod {unit}: robot {robot_m} m, drive {drive_m} m"
        );
    }
}

/// Each drive fault mode, injected into one rod's drive while the rods move, holds the robot
/// with `code` recorded; then the drive comes back, is reset, and the transfer goes on.
async fn fault_holds_and_recovers(
    c: &mut Control,
    lease: &str,
    sim: &mut DriveSim,
    unit: u8,
    mode: &str,
    ms: u32,
    code: &str,
) {
    // Moving: the drives are enabled.
    drive_until(c, lease, A_WHILE, |s| {
        s.phase == Phase::Approach as i32 || s.phase == Phase::Lift as i32
    })
    .await;
    sim.wait_for(unit, A_WHILE, |d| d["state"] == "OperationEnabled");
    let before = state(c).await;
    sim.fault(unit, mode, ms);
    let held = drive_until(c, lease, A_WHILE, |s| s.phase == Phase::Held as i32).await;
    assert_eq!(held.fault_code, code, "{mode}");
    assert_eq!(held.fault_rod, i32::from(unit), "{mode}");
    eprintln!(
        "{mode}: {code} recorded {:.0} ms of robot time after the last state read before it was switched on",
        (held.fault_at_s - before.robot_time_s) * 1000.0
    );
    // Every other drive was told to stop: quick stop (or the drive's own watchdog).
    for other in (1..=4u8).filter(|u| *u != unit) {
        sim.wait_for(other, A_WHILE, |d| {
            d["state"] == "QuickStopActive" || d["state"] == "Fault"
        });
        sim.wait_for(other, A_WHILE, |d| d["velocity"].as_f64() == Some(0.0));
    }
    sim.clear(unit);
    // Reset while held: the fault clears from the robot's state once every drive answers well.
    let mut seen_clear = false;
    let until = Instant::now() + A_WHILE;
    while Instant::now() < until {
        c.heartbeat(LeaseCommand {
            lease_id: lease.into(),
        })
        .await
        .unwrap();
        let d = sim.drive(unit);
        if d["state"] != "Fault" && d["state"] != "FaultReactionActive" {
            seen_clear = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(
        seen_clear,
        "drive {unit} was not reset: {}",
        sim.drive(unit)
    );
}

async fn whole_transfer_with_a_fault(server: &TestServer, sim: &mut DriveSim) {
    let nurse = server.token("nurse", "Nurse A");
    let (mut c, mut records) = control(server, &nurse).await;
    // Brought up: configured (the watchdog written), every drive answering, nothing failed.
    for unit in 1..=4u8 {
        let d = sim.wait_for(unit, A_WHILE, |d| d["requests"].as_u64() > Some(10));
        assert_eq!(d["watchdog_ms"].as_u64(), Some(u64::from(WATCHDOG_MS)));
    }
    let idle = state(&mut c).await;
    assert_eq!(idle.phase, Phase::Idle as i32);
    assert_eq!(idle.fault_code, "", "a fault at bring-up");
    assert_rods_are_the_drives(&idle, sim);

    let lease = start_transfer(&mut c, &mut records).await;
    fault_holds_and_recovers(&mut c, &lease, sim, 2, "silent", 0, "device_timeout").await;
    // The robot holds until a person decides; in the approach nobody is in the sling: abort.
    let r = c
        .abort(LeaseCommand {
            lease_id: lease.clone(),
        })
        .await;
    assert!(r.is_ok(), "{r:?}");
    drive_until(&mut c, &lease, A_WHILE, |s| {
        s.phase == Phase::Aborted as i32
    })
    .await;
    // The silent drive's own watchdog may have faulted it meanwhile: reset while the robot is at
    // rest, the rods read again, where the drives are.
    let back = drive_until(&mut c, &lease, A_WHILE, |s| {
        s.rod_lengths_m.iter().all(|l| l.is_finite())
    })
    .await;
    assert_eq!(back.phase, Phase::Aborted as i32);
    assert_rods_are_the_drives(&back, sim);
    for unit in 1..=4u8 {
        let d = sim.drive(unit);
        assert!(d["state"] != "Fault", "drive {unit} left in fault: {d}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rods_on_modbus_tcp_follow_the_loop_and_a_silent_drive_holds_the_robot() {
    let mut sim = DriveSim::tcp(&home_drives());
    let dir_guard = nursebot_tests::TempDir::new("fieldbus-tcp");
    let dir = dir_guard.path().to_path_buf();
    let port = sim.tcp_port.expect("a TCP port");
    let file = dir.join("hardware.toml");
    std::fs::write(
        &file,
        rods_on_a_bus(
            &format!("transport = \"tcp\"\naddress = \"127.0.0.1:{port}\""),
            CYCLE_MS,
            TIMEOUT_MS,
            WATCHDOG_MS,
        ),
    )
    .unwrap();
    let server = TestServer::start_with_hardware(&dir, &dir.join("nursebot.db"), &file);
    whole_transfer_with_a_fault(&server, &mut sim).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rods_on_modbus_rtu_are_brought_up_without_a_fault_where_the_drives_are() {
    let dir_guard = nursebot_tests::TempDir::new("fieldbus-rtu");
    let dir = dir_guard.path().to_path_buf();
    let mut sim = DriveSim::rtu(&home_drives(), RTU_BAUD, &dir);
    let port = sim.rtu_robot_end.clone().expect("a pty");
    let file = dir.join("hardware.toml");
    std::fs::write(
        &file,
        rods_on_a_bus(
            &format!(
                "transport = \"rtu\"\nport = \"{}\"\nbaud = {RTU_BAUD}",
                port.display()
            ),
            CYCLE_MS,
            TIMEOUT_MS,
            WATCHDOG_MS,
        ),
    )
    .unwrap();
    let server = TestServer::start_with_hardware(&dir, &dir.join("nursebot.db"), &file);
    let nurse = server.token("nurse", "Nurse A");
    let (mut c, _) = control(&server, &nurse).await;
    // Configured over the line (the watchdog written), every drive answering.
    for unit in 1..=4u8 {
        let d = sim.wait_for(unit, A_WHILE, |d| d["requests"].as_u64() > Some(10));
        assert_eq!(d["watchdog_ms"].as_u64(), Some(u64::from(WATCHDOG_MS)));
    }
    let until = Instant::now() + A_WHILE;
    let idle = loop {
        let s = state(&mut c).await;
        if s.rod_lengths_m.iter().all(|l| l.is_finite()) {
            break s;
        }
        assert!(Instant::now() < until, "the rods never read: {s:?}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    // No fault latched at bring-up (bring-up waits for a cycle in which every drive answered).
    assert_eq!(idle.phase, Phase::Idle as i32);
    assert_eq!(idle.fault_code, "", "a fault at bring-up");
    assert_rods_are_the_drives(&idle, &mut sim);
}

#[test]
fn a_bad_hardware_file_is_refused_naming_the_key() {
    let dir_guard = nursebot_tests::TempDir::new("fieldbus-bad");
    let dir = dir_guard.path().to_path_buf();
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
