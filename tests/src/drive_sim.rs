//! Starts the drive simulator (`tests/drive_sim/drive_sim.py`, on pymodbus) for a test: over
//! Modbus TCP on a free loopback port, or over Modbus RTU on one end of a socat pseudo-terminal
//! pair (the robot opens the other), with a control port to switch each drive's fault mode and
//! read its state. The Python environment is `target/drive-sim-venv`, made here (or by
//! `scripts/test`) when it is missing; socat comes from Debian (`scripts/test` installs it).

use crate::repo_root;
use serde_json::{Value, json};
use std::io::{BufRead, BufReader, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The pymodbus release the simulator is written against (stack.md).
const PYMODBUS: &str = "pymodbus[serial]==3.16.1";

/// The simulator's Python, with pymodbus installed (made once per machine).
pub fn python() -> PathBuf {
    static MADE: Mutex<()> = Mutex::new(());
    let _guard = MADE.lock().unwrap_or_else(|e| e.into_inner());
    let venv = repo_root().join("target/drive-sim-venv");
    let python = venv.join("bin/python");
    let ready = |p: &Path| {
        Command::new(p)
            .args(["-c", "import pymodbus, serial"])
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    };
    if !ready(&python) {
        let made = Command::new("python3")
            .arg("-m")
            .arg("venv")
            .arg(&venv)
            .status()
            .expect("python3 runs");
        assert!(made.success(), "python3 -m venv {}", venv.display());
        let pip = Command::new(&python)
            .args(["-m", "pip", "install", "--quiet", PYMODBUS])
            .status()
            .expect("pip runs");
        assert!(pip.success(), "pip install {PYMODBUS}");
    }
    python
}

/// The simulator's SCHED_FIFO priority (ours): it stands in for drives that answer from their own
/// processors, so it must not wait behind the compilers on a shared machine. Without the
/// permission (root or `CAP_SYS_NICE`) it runs normally and says so on stderr.
pub const REALTIME_PRIORITY: u8 = 40;

/// The test servers' bus threads' SCHED_FIFO priority (the hardware file's
/// `bus.NAME.realtime_priority`): as on a robot, the bus cycle is not descheduled by the other
/// work on the computer (here: other builds), so a drive that is late is one that did not answer.
pub const BUS_REALTIME_PRIORITY: u8 = 45;

/// A free loopback port (bound, then released for the simulator to take).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

/// A running drive simulator.
pub struct DriveSim {
    child: Child,
    socat: Option<Child>,
    control: BufReader<TcpStream>,
    /// Modbus TCP port, when served over TCP.
    pub tcp_port: Option<u16>,
    /// The robot's end of the RTU pseudo-terminal pair, when served over RTU.
    pub rtu_robot_end: Option<PathBuf>,
}

impl DriveSim {
    /// Drives `(unit, starting position in counts)` over Modbus TCP.
    pub fn tcp(drives: &[(u8, i32)]) -> Self {
        Self::tcp_at(drives, REALTIME_PRIORITY)
    }

    /// As [`tcp`](Self::tcp), the simulator under SCHED_FIFO at `priority` (0: normal
    /// scheduling; the bench compares the two).
    pub fn tcp_at(drives: &[(u8, i32)], priority: u8) -> Self {
        let port = free_port();
        Self::start(
            drives,
            &[
                "--tcp-port".into(),
                port.to_string(),
                "--realtime-priority".into(),
                priority.to_string(),
            ],
            None,
            Some(port),
            None,
        )
    }

    /// Drives over Modbus RTU at `baud`, on a socat pseudo-terminal pair in `dir`.
    pub fn rtu(drives: &[(u8, i32)], baud: u32, dir: &Path) -> Self {
        Self::rtu_line(drives, baud, dir, "rtu")
    }

    /// As [`rtu`](Self::rtu), the pair's ends named after `line` (several lines in one `dir`,
    /// each with its own simulator process: drives on separate lines answer independently).
    pub fn rtu_line(drives: &[(u8, i32)], baud: u32, dir: &Path, line: &str) -> Self {
        let drive_end = dir.join(format!("{line}-drive-end"));
        let robot_end = dir.join(format!("{line}-robot-end"));
        let socat = Command::new("socat")
            .arg("-d")
            .arg(format!("pty,raw,echo=0,link={}", drive_end.display()))
            .arg(format!("pty,raw,echo=0,link={}", robot_end.display()))
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("socat runs (scripts/test installs it)");
        let until = Instant::now() + Duration::from_secs(10);
        while !(drive_end.exists() && robot_end.exists()) {
            assert!(Instant::now() < until, "socat made no pty pair");
            std::thread::sleep(Duration::from_millis(20));
        }
        let args = [
            "--rtu-port".to_string(),
            drive_end.display().to_string(),
            "--baud".to_string(),
            baud.to_string(),
            "--realtime-priority".to_string(),
            REALTIME_PRIORITY.to_string(),
        ];
        Self::start(drives, &args, Some(socat), None, Some(robot_end))
    }

    fn start(
        drives: &[(u8, i32)],
        transport: &[String],
        socat: Option<Child>,
        tcp_port: Option<u16>,
        rtu_robot_end: Option<PathBuf>,
    ) -> Self {
        let control_port = free_port();
        let mut command = Command::new(python());
        command
            .arg(repo_root().join("tests/drive_sim/drive_sim.py"))
            .args(transport)
            .arg("--control-port")
            .arg(control_port.to_string());
        for (unit, position) in drives {
            command.arg("--drive").arg(format!("{unit}:{position}"));
        }
        let mut child = command
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("the drive simulator starts");
        let stdout = child.stdout.take().expect("piped");
        let mut line = String::new();
        BufReader::new(stdout)
            .read_line(&mut line)
            .expect("the simulator's first line");
        assert_eq!(line.trim(), "READY", "the drive simulator did not start");
        let stream = TcpStream::connect(("127.0.0.1", control_port)).expect("the control port");
        Self {
            child,
            socat,
            control: BufReader::new(stream),
            tcp_port,
            rtu_robot_end,
        }
    }

    fn ask(&mut self, request: Value) -> Value {
        let stream = self.control.get_mut();
        writeln!(stream, "{request}").expect("a control request");
        let mut line = String::new();
        self.control.read_line(&mut line).expect("a control answer");
        let answer: Value = serde_json::from_str(&line).expect("a JSON answer");
        assert!(answer.get("error").is_none(), "{request}: {answer}");
        answer
    }

    /// Switches drive `unit` into a fault mode (`late` takes `ms`).
    pub fn fault(&mut self, unit: u8, mode: &str, ms: u32) {
        self.ask(json!({"op": "fault", "unit": unit, "mode": mode, "ms": ms}));
    }

    /// Ends drive `unit`'s fault mode (a latched drive fault still needs a fault reset).
    pub fn clear(&mut self, unit: u8) {
        self.ask(json!({"op": "clear", "unit": unit}));
    }

    /// Drive `unit`'s state: `state`, `position`, `velocity`, `target`, `error_code`,
    /// `controlword`, `watchdog_ms`, `requests`.
    pub fn drive(&mut self, unit: u8) -> Value {
        let all = self.ask(json!({"op": "state"}));
        all["drives"][unit.to_string()].clone()
    }

    /// Waits (polling) until `check` holds for drive `unit`, or panics after `timeout`.
    pub fn wait_for(
        &mut self,
        unit: u8,
        timeout: Duration,
        check: impl Fn(&Value) -> bool,
    ) -> Value {
        let until = Instant::now() + timeout;
        loop {
            let d = self.drive(unit);
            if check(&d) {
                return d;
            }
            assert!(
                Instant::now() < until,
                "drive {unit} after {timeout:?}: {d}"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

impl Drop for DriveSim {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        if let Some(s) = self.socat.as_mut() {
            let _ = s.kill();
            let _ = s.wait();
        }
    }
}

/// A hardware file with the rods on one bus (TCP on `port`, or RTU on `rtu` at `baud`).
pub fn rods_on_a_bus(transport: &str, cycle_ms: f64, timeout_ms: f64, watchdog_ms: u32) -> String {
    format!(
        r#"[bus.main]
{transport}
cycle_ms = {cycle_ms}
timeout_ms = {timeout_ms}
stale_after_cycles = 3
watchdog_ms = {watchdog_ms}
realtime_priority = {BUS_REALTIME_PRIORITY}

[rods]
backend = "bus"
bus = "main"
units = [1, 2, 3, 4]
counts_per_unit = {COUNTS_PER_M}
"#
    )
}

/// The rods' scaling in the tests' hardware files, counts per m (10 µm a count).
pub const COUNTS_PER_M: f64 = 100_000.0;

/// The slewing drive's scaling in the tests' hardware files, counts per rad (10 µrad a count).
pub const COUNTS_PER_RAD: f64 = 100_000.0;

/// The unit ids of the slide, lift and slewing drives in [`axes_on_a_bus`] (the rods are 1–4).
pub const SLIDE_UNIT: u8 = 5;
/// The lift's unit id.
pub const LIFT_UNIT: u8 = 6;
/// The slewing drive's unit id.
pub const SLEWING_UNIT: u8 = 7;

/// A hardware file with the rods (units 1–4) and the slide, lift and slewing
/// ([`SLIDE_UNIT`], [`LIFT_UNIT`], [`SLEWING_UNIT`]) on one bus.
pub fn axes_on_a_bus(transport: &str, cycle_ms: f64, timeout_ms: f64, watchdog_ms: u32) -> String {
    let mut file = rods_on_a_bus(transport, cycle_ms, timeout_ms, watchdog_ms);
    for (axis, unit, counts) in [
        ("slide", SLIDE_UNIT, COUNTS_PER_M),
        ("lift", LIFT_UNIT, COUNTS_PER_M),
        ("slewing", SLEWING_UNIT, COUNTS_PER_RAD),
    ] {
        file.push_str(&format!(
            "\n[{axis}]\nbackend = \"bus\"\nbus = \"main\"\nunits = [{unit}]\ncounts_per_unit = {counts}\n"
        ));
    }
    file
}
