//! The hardware file (`config/hardware.toml`, beside `robot.toml`): for each device, whether it is
//! simulated or a CiA 402 drive on a Modbus bus, with the bus's transport and timing, each drive's
//! unit id, its scaling, and the register map the drives' objects sit at. Parsed and validated here
//! (text in, types out, no I/O); the server opens the buses. A bad file is refused naming the key.
//!
//! Without a hardware file every device is simulated ([`HardwareFile::all_simulated`]).

use crate::config::ConfigError;
use crate::mechanism::LEGS;
use crate::units::{m_from_mm, rad_from_deg, s_from_ms};
use serde::Deserialize;
use std::collections::BTreeMap;

/// Bounds on the file's values (ours): they catch typos, not design limits.
mod bounds {
    /// Shortest bus cycle, ms (a Modbus TCP round trip on loopback is tens of µs; below 1 ms the
    /// cycle is the I/O thread's scheduling, not the bus).
    pub const CYCLE_MIN_MS: f64 = 1.0;
    /// Longest bus cycle, ms (the loop holds on a sample older than a few cycles: at 1 s a fault
    /// would take seconds to see).
    pub const CYCLE_MAX_MS: f64 = 1000.0;
    /// Shortest request timeout, ms.
    pub const TIMEOUT_MIN_MS: f64 = 1.0;
    /// Largest unit id a Modbus device can have (247; 0 is broadcast).
    pub const UNIT_MAX: u8 = 247;
    /// Most drives on one bus (Modbus RTU's 247 addresses; RS-485 loads limit it sooner).
    pub const DRIVES_MAX: usize = 32;
    /// Largest scaling, counts per m or rad.
    pub const COUNTS_PER_UNIT_MAX: f64 = 1.0e9;
    /// Longest a drive may go without a valid answer before it is a fault, ms: issue 14's bound on
    /// detecting a fault on the bus ("within 3 bus cycles and at most 150 ms"). The budget
    /// (`stale_after_cycles` × `cycle_ms`) must fit in it.
    pub const DETECTION_MAX_MS: f64 = 150.0;
    /// Most cycles in the budget (issue 14: "within 3 bus cycles").
    pub const STALE_AFTER_CYCLES_MAX: u32 = 3;
    /// Highest SCHED_FIFO priority Linux allows (a bus thread's `realtime_priority`).
    pub const REALTIME_PRIORITY_MAX: u8 = 99;
    /// RTU baud rates accepted.
    pub const BAUDS: [u32; 8] = [9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600];
    /// Widest following error window of a linear axis, mm: a rod or axis that may run this far
    /// from its demand unflagged is not watched (a typo for a window in counts or µm).
    pub const FOLLOWING_ERROR_WINDOW_MAX_MM: f64 = 10.0;
    /// Widest following error window of the slewing drive, deg (likewise).
    pub const FOLLOWING_ERROR_WINDOW_MAX_DEG: f64 = 5.0;
}

/// Default following error window of a rod drive (0x6065), mm (ours): 3.5 times what a drive
/// with a 2 ms position lag (the drive simulator's; a stiff servo with velocity feed-forward)
/// trails its demand by at the rods' rated 7 mm/s (0.014 mm), and 5 counts at the example's
/// 10 µm a count. A stalled rod's demand leaves it at the rod's speed, so the window is passed
/// 0.05 mm / v after the stall (7 ms at 7 mm/s, 33 ms at 1.5 mm/s): docs/HARDWARE.md, *A stall*.
pub const ROD_FOLLOWING_ERROR_WINDOW_MM: f64 = 0.05;
/// Default following error window of the slide and lift drives, mm (ours): 3.75 times the 2 ms
/// lag at the slide's rated 40 mm/s (0.08 mm).
pub const AXIS_FOLLOWING_ERROR_WINDOW_MM: f64 = 0.3;
/// Default following error window of the slewing drive, deg (ours): 5 times the 2 ms lag at its
/// rated 10 deg/s (0.02 deg).
pub const SLEWING_FOLLOWING_ERROR_WINDOW_DEG: f64 = 0.1;
/// Default following error time-out (0x6066), ms (ours): a drive outside its window for longer
/// than this sets its following error bit. Long enough to ride out a load step (the person's
/// weight settling in the sling makes a rod lag its demand for a few ms), short against the
/// 150 ms detection bound, of which a bus cycle goes to reading the bit.
pub const FOLLOWING_ERROR_TIMEOUT_MS: u16 = 10;

/// How a bus is carried.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Transport {
    /// Modbus TCP to a host:port (a drive with Ethernet, or an RS-485 gateway).
    Tcp {
        /// `host:port`.
        address: String,
    },
    /// Modbus RTU on a serial port (RS-485), 8 data bits, no parity, 1 stop bit.
    Rtu {
        /// The serial device, e.g. `/dev/ttyUSB0`.
        port: String,
        /// Baud rate.
        baud: u32,
    },
}

/// One bus.
#[derive(Debug, Clone, PartialEq)]
pub struct BusSpec {
    /// Its name (the key under `[bus]`).
    pub name: String,
    /// How it is carried.
    pub transport: Transport,
    /// The I/O thread's cycle: every drive on the bus read and written once, ms.
    pub cycle_ms: f64,
    /// How long one request may take before the drive counts as not answering, ms.
    pub timeout_ms: f64,
    /// A sample older than this many cycles is stale.
    pub stale_after_cycles: u32,
    /// The drives' own communication watchdog, ms: a drive that hears nothing for this long
    /// quick-stops and faults by itself (0 = not set; the drive's own default stands).
    pub watchdog_ms: u32,
    /// The bus thread's SCHED_FIFO priority (1–99), or 0 for normal scheduling: a bus thread
    /// descheduled for longer than the budget by other work on the computer makes its drives
    /// `device_timeout` though they answered. The server keeps it below the control loop's.
    pub realtime_priority: u8,
}

impl BusSpec {
    /// The stale budget, ms.
    pub fn stale_after_ms(&self) -> f64 {
        self.cycle_ms * f64::from(self.stale_after_cycles)
    }
}

/// Bus cycles from the loop's command to the drive acting on it (docs/HARDWARE.md, "The bus
/// cycle"): the bus thread takes a set-point at the start of its next cycle, up to one cycle after
/// the loop left it, and the CiA 402 set-point handshake (new set-point raised, acknowledged,
/// lowered) lets a new target through every second cycle.
pub const COMMAND_LATENCY_CYCLES: f64 = 2.0;

/// Bus cycles a reading is old when the loop takes it: answered during one cycle, handed over at
/// its end, replaced at the end of the next.
pub const READING_AGE_CYCLES: f64 = 1.0;

/// How late the robot's commands reach its drives and how old its readings are, s: what the
/// planner adds to each axis's stop distance and the monitor to its stall window
/// ([`HardwareFile::latency`]). [`Latency::NONE`] for the simulated robot, whose devices act on
/// the tick they are commanded and are read on the tick they are sampled.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Latency {
    /// From the loop's command to the drive acting on it, s.
    pub command_s: f64,
    /// Age of a reading when the loop takes it, s.
    pub reading_s: f64,
    /// How long a reading may stay frozen before it is refused, s: the stale budget
    /// (`stale_after_cycles` × `cycle_ms`). While a drive's answers are late the loop goes on
    /// using its last valid one, unchanged, for up to this long (docs/HARDWARE.md, *One late
    /// answer*); the monitor's stall window is lengthened by it.
    pub frozen_s: f64,
}

impl Latency {
    /// No latency: every device simulated.
    pub const NONE: Latency = Latency {
        command_s: 0.0,
        reading_s: 0.0,
        frozen_s: 0.0,
    };

    /// A bus at `cycle_ms`: [`COMMAND_LATENCY_CYCLES`] and [`READING_AGE_CYCLES`] of it, no
    /// reading held frozen (add the stale budget with [`with_stale_budget_ms`](Self::with_stale_budget_ms)).
    pub fn of_cycle_ms(cycle_ms: f64) -> Self {
        Self {
            command_s: s_from_ms(COMMAND_LATENCY_CYCLES * cycle_ms),
            reading_s: s_from_ms(READING_AGE_CYCLES * cycle_ms),
            frozen_s: 0.0,
        }
    }

    /// A bus at `cycle_ms` whose readings may stay frozen for `stale_after_cycles` cycles: the
    /// latency of [`BusSpec`] as the hardware file gives it.
    pub fn of_bus(cycle_ms: f64, stale_after_cycles: u32) -> Self {
        Self::of_cycle_ms(cycle_ms).with_stale_budget_ms(cycle_ms * f64::from(stale_after_cycles))
    }

    /// This latency with readings that may stay frozen for `budget_ms`.
    pub fn with_stale_budget_ms(self, budget_ms: f64) -> Self {
        Self {
            frozen_s: s_from_ms(budget_ms),
            ..self
        }
    }

    /// From a command to the loop seeing the drive act on it, s.
    pub fn round_trip_s(&self) -> f64 {
        self.command_s + self.reading_s
    }
}

/// The registers one drive's objects sit at (holding registers, 0-based addresses). A 32-bit object
/// takes two registers, high word first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RegisterMap {
    /// Controlword 0x6040 (16 bits).
    pub controlword: u16,
    /// Statusword 0x6041 (16 bits).
    pub statusword: u16,
    /// Modes of operation 0x6060 (16 bits).
    pub modes_of_operation: u16,
    /// Position actual value 0x6064 (32 bits).
    pub position_actual: u16,
    /// Target position 0x607A (32 bits).
    pub target_position: u16,
    /// Profile velocity 0x6081 (32 bits).
    pub profile_velocity: u16,
    /// Profile acceleration 0x6083 (32 bits).
    pub profile_acceleration: u16,
    /// Profile deceleration 0x6084 (32 bits).
    pub profile_deceleration: u16,
    /// Quick stop deceleration 0x6085 (32 bits).
    pub quick_stop_deceleration: u16,
    /// Current actual value 0x6078 (16 bits, per mille of rated current).
    pub current_actual: u16,
    /// Error code 0x603F (16 bits).
    pub error_code: u16,
    /// Communication watchdog, ms (16 bits; manufacturer-specific: drives differ).
    pub watchdog_ms: u16,
    /// Following error window 0x6065 (32 bits, counts).
    pub following_error_window: u16,
    /// Following error time-out 0x6066 (16 bits, ms).
    pub following_error_timeout: u16,
}

impl RegisterMap {
    /// The default layout (docs/HARDWARE.md): the objects the cycle reads first and contiguous
    /// (statusword 0, position 1–2, current 3, error code 4: one read of five registers), then what
    /// it writes each cycle (controlword 10, target position 11–12: one write of three), then the
    /// parameters written once at bring-up (20–29, and the following error window 30–31 and
    /// time-out 32).
    pub const DEFAULT: RegisterMap = RegisterMap {
        statusword: 0,
        position_actual: 1,
        current_actual: 3,
        error_code: 4,
        controlword: 10,
        target_position: 11,
        modes_of_operation: 20,
        profile_velocity: 21,
        profile_acceleration: 23,
        profile_deceleration: 25,
        quick_stop_deceleration: 27,
        watchdog_ms: 29,
        following_error_window: 30,
        following_error_timeout: 32,
    };

    /// Every object with its key, its first register and its width in registers.
    pub fn objects(&self) -> [(&'static str, u16, u16); 14] {
        [
            ("controlword", self.controlword, 1),
            ("statusword", self.statusword, 1),
            ("modes_of_operation", self.modes_of_operation, 1),
            ("position_actual", self.position_actual, 2),
            ("target_position", self.target_position, 2),
            ("profile_velocity", self.profile_velocity, 2),
            ("profile_acceleration", self.profile_acceleration, 2),
            ("profile_deceleration", self.profile_deceleration, 2),
            ("quick_stop_deceleration", self.quick_stop_deceleration, 2),
            ("current_actual", self.current_actual, 1),
            ("error_code", self.error_code, 1),
            ("watchdog_ms", self.watchdog_ms, 1),
            ("following_error_window", self.following_error_window, 2),
            ("following_error_timeout", self.following_error_timeout, 1),
        ]
    }

    /// Refuses two objects sharing a register (a 32-bit object's second register included).
    fn check(&self) -> Result<(), ConfigError> {
        let objects = self.objects();
        for (i, (a, at_a, n_a)) in objects.iter().enumerate() {
            if u32::from(*at_a) + u32::from(*n_a) > 0x1_0000 {
                return Err(ConfigError::Parse(format!(
                    "registers.{a} = {at_a}: a {n_a}-register object does not fit below 65536"
                )));
            }
            for (b, at_b, n_b) in &objects[i + 1..] {
                let overlap = at_a < &(at_b + n_b) && at_b < &(at_a + n_a);
                if overlap {
                    return Err(ConfigError::Parse(format!(
                        "registers.{b} = {at_b} overlaps registers.{a} = {at_a} ({a} takes {n_a} register{}, {b} {n_b})",
                        if *n_a == 1 { "" } else { "s" }
                    )));
                }
            }
        }
        Ok(())
    }
}

/// A device that is on a bus: which bus, the drives' unit ids, the scaling.
#[derive(Debug, Clone, PartialEq)]
pub struct BusDevice {
    /// The bus's name.
    pub bus: String,
    /// The unit id of each drive (four for the rods, in rod order; one for an axis).
    pub units: Vec<u8>,
    /// Position scaling: encoder counts per m (or per rad for the slewing device).
    pub counts_per_unit: f64,
    /// Force scaling for the rods: N per per-mille of rated current (0x6078), or `None` when the
    /// rods' load cells are not on the drives (their force then comes from the simulated sensors).
    pub newtons_per_permille: Option<f64>,
    /// The drives' following error window (0x6065), m (rad for the slewing device), written at
    /// bring-up; `None` when the file sets it to 0: not written, the drive's own setting stands
    /// (a drive without the check, whose stall only the fault monitor's stall window sees).
    pub following_error_window_si: Option<f64>,
    /// The drives' following error time-out (0x6066), ms, written with the window.
    pub following_error_timeout_ms: u16,
}

impl BusDevice {
    /// The following error window in encoder counts, as written to 0x6065 (at least one count),
    /// or `None` when it is not written.
    pub fn following_error_window_counts(&self) -> Option<u32> {
        self.following_error_window_si.map(|w| {
            (w * self.counts_per_unit).round().clamp(
                1.0,
                f64::from(crate::hardware::cia402::FOLLOWING_ERROR_WINDOW_OFF - 1),
            ) as u32
        })
    }
}

/// Where a device is.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum DeviceBackend {
    /// In the simulated world.
    #[default]
    Simulated,
    /// CiA 402 drives on a Modbus bus.
    Bus(BusDevice),
}

/// The parsed, validated hardware file.
#[derive(Debug, Clone, PartialEq)]
pub struct HardwareFile {
    /// The buses, by name.
    pub buses: Vec<BusSpec>,
    /// The register map every drive uses.
    pub registers: RegisterMap,
    /// The rods.
    pub rods: DeviceBackend,
    /// The linear slide.
    pub slide: DeviceBackend,
    /// The lifting device.
    pub lift: DeviceBackend,
    /// The slewing device.
    pub slewing: DeviceBackend,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFile {
    #[serde(default)]
    bus: BTreeMap<String, RawBus>,
    registers: Option<RawRegisters>,
    rods: Option<RawDevice>,
    slide: Option<RawDevice>,
    lift: Option<RawDevice>,
    slewing: Option<RawDevice>,
    chassis: Option<RawSimOnly>,
    vision: Option<RawSimOnly>,
    tactile: Option<RawSimOnly>,
    safety: Option<RawSimOnly>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawBus {
    transport: String,
    address: Option<String>,
    port: Option<String>,
    baud: Option<u32>,
    cycle_ms: f64,
    timeout_ms: f64,
    stale_after_cycles: u32,
    #[serde(default)]
    watchdog_ms: u32,
    #[serde(default)]
    realtime_priority: u32,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDevice {
    backend: String,
    bus: Option<String>,
    units: Option<Vec<i64>>,
    counts_per_unit: Option<f64>,
    newtons_per_permille: Option<f64>,
    following_error_window_mm: Option<f64>,
    following_error_window_deg: Option<f64>,
    following_error_timeout_ms: Option<u32>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSimOnly {
    backend: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRegisters {
    controlword: Option<u16>,
    statusword: Option<u16>,
    modes_of_operation: Option<u16>,
    position_actual: Option<u16>,
    target_position: Option<u16>,
    profile_velocity: Option<u16>,
    profile_acceleration: Option<u16>,
    profile_deceleration: Option<u16>,
    quick_stop_deceleration: Option<u16>,
    current_actual: Option<u16>,
    error_code: Option<u16>,
    watchdog_ms: Option<u16>,
    following_error_window: Option<u16>,
    following_error_timeout: Option<u16>,
}

fn bad(msg: String) -> ConfigError {
    ConfigError::Parse(msg)
}

fn range(key: String, value: f64, ok: bool, limit: &str) -> Result<(), ConfigError> {
    if ok && value.is_finite() {
        Ok(())
    } else {
        Err(ConfigError::OutOfRange {
            key,
            value,
            limit: limit.into(),
        })
    }
}

impl HardwareFile {
    /// Every device simulated: what `nursebot serve` runs without a hardware file.
    pub fn all_simulated() -> Self {
        Self {
            buses: Vec::new(),
            registers: RegisterMap::DEFAULT,
            rods: DeviceBackend::Simulated,
            slide: DeviceBackend::Simulated,
            lift: DeviceBackend::Simulated,
            slewing: DeviceBackend::Simulated,
        }
    }

    /// The bus of this name.
    pub fn bus(&self, name: &str) -> Option<&BusSpec> {
        self.buses.iter().find(|b| b.name == name)
    }

    /// Whether any device is on a bus.
    pub fn any_on_a_bus(&self) -> bool {
        [&self.rods, &self.slide, &self.lift, &self.slewing]
            .iter()
            .any(|d| matches!(d, DeviceBackend::Bus(_)))
    }

    /// The latency the planner and the monitor allow for: that of the slowest bus a device is on
    /// (so, conservatively, for every device), with the longest stale budget of those buses, or
    /// none when every device is simulated.
    pub fn latency(&self) -> Latency {
        let (cycle_ms, budget_ms) = [&self.rods, &self.slide, &self.lift, &self.slewing]
            .iter()
            .filter_map(|d| match d {
                DeviceBackend::Bus(b) => self.bus(&b.bus),
                DeviceBackend::Simulated => None,
            })
            .fold((0.0f64, 0.0f64), |(c, s), b| {
                (c.max(b.cycle_ms), s.max(b.stale_after_ms()))
            });
        if cycle_ms > 0.0 {
            Latency::of_cycle_ms(cycle_ms).with_stale_budget_ms(budget_ms)
        } else {
            Latency::NONE
        }
    }

    /// Parses and validates a hardware file.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let raw: RawFile = toml::from_str(text)
            .map_err(|e| ConfigError::Parse(e.to_string().trim_end().to_string()))?;
        let mut buses = Vec::new();
        for (name, b) in &raw.bus {
            buses.push(parse_bus(name, b)?);
        }
        let registers = match &raw.registers {
            None => RegisterMap::DEFAULT,
            Some(r) => {
                let d = RegisterMap::DEFAULT;
                RegisterMap {
                    controlword: r.controlword.unwrap_or(d.controlword),
                    statusword: r.statusword.unwrap_or(d.statusword),
                    modes_of_operation: r.modes_of_operation.unwrap_or(d.modes_of_operation),
                    position_actual: r.position_actual.unwrap_or(d.position_actual),
                    target_position: r.target_position.unwrap_or(d.target_position),
                    profile_velocity: r.profile_velocity.unwrap_or(d.profile_velocity),
                    profile_acceleration: r.profile_acceleration.unwrap_or(d.profile_acceleration),
                    profile_deceleration: r.profile_deceleration.unwrap_or(d.profile_deceleration),
                    quick_stop_deceleration: r
                        .quick_stop_deceleration
                        .unwrap_or(d.quick_stop_deceleration),
                    current_actual: r.current_actual.unwrap_or(d.current_actual),
                    error_code: r.error_code.unwrap_or(d.error_code),
                    watchdog_ms: r.watchdog_ms.unwrap_or(d.watchdog_ms),
                    following_error_window: r
                        .following_error_window
                        .unwrap_or(d.following_error_window),
                    following_error_timeout: r
                        .following_error_timeout
                        .unwrap_or(d.following_error_timeout),
                }
            }
        };
        registers.check()?;
        for (key, d) in [
            ("chassis", &raw.chassis),
            ("vision", &raw.vision),
            ("tactile", &raw.tactile),
            ("safety", &raw.safety),
        ] {
            if let Some(d) = d
                && d.backend != "simulated"
            {
                return Err(bad(format!(
                    "{key}.backend = \"{}\": the {key} can only be \"simulated\" so far (only the rods, slide, lift and slewing have a bus driver)",
                    d.backend
                )));
            }
        }
        let file = Self {
            rods: parse_device("rods", raw.rods.as_ref(), LEGS, &buses)?,
            slide: parse_device("slide", raw.slide.as_ref(), 1, &buses)?,
            lift: parse_device("lift", raw.lift.as_ref(), 1, &buses)?,
            slewing: parse_device("slewing", raw.slewing.as_ref(), 1, &buses)?,
            buses,
            registers,
        };
        // One unit id answers for one drive on a bus.
        let mut seen: Vec<(&str, u8, &str)> = Vec::new();
        for (key, d) in [
            ("rods", &file.rods),
            ("slide", &file.slide),
            ("lift", &file.lift),
            ("slewing", &file.slewing),
        ] {
            if let DeviceBackend::Bus(b) = d {
                for u in &b.units {
                    if let Some((_, _, other)) = seen
                        .iter()
                        .find(|(bus, unit, _)| *bus == b.bus && unit == u)
                    {
                        return Err(bad(format!(
                            "{key}.units: unit {u} on bus `{}` is already {other}'s",
                            b.bus
                        )));
                    }
                    seen.push((&b.bus, *u, key));
                }
            }
        }
        for bus in &file.buses {
            let n = seen.iter().filter(|(b, _, _)| *b == bus.name).count();
            if n > bounds::DRIVES_MAX {
                return Err(bad(format!(
                    "bus.{}: {n} drives, at most {} on one bus",
                    bus.name,
                    bounds::DRIVES_MAX
                )));
            }
        }
        Ok(file)
    }
}

fn parse_bus(name: &str, b: &RawBus) -> Result<BusSpec, ConfigError> {
    let key = |k: &str| format!("bus.{name}.{k}");
    let transport = match b.transport.as_str() {
        "tcp" => {
            if b.port.is_some() || b.baud.is_some() {
                return Err(bad(format!(
                    "{}: a tcp bus takes `address`, not `port` or `baud`",
                    key("transport")
                )));
            }
            let address = b.address.clone().ok_or_else(|| {
                bad(format!(
                    "{}: missing (host:port) for transport = \"tcp\"",
                    key("address")
                ))
            })?;
            if address
                .rsplit_once(':')
                .is_none_or(|(h, p)| h.is_empty() || p.parse::<u16>().is_err())
            {
                return Err(bad(format!(
                    "{} = \"{address}\": expected host:port, e.g. 127.0.0.1:502",
                    key("address")
                )));
            }
            Transport::Tcp { address }
        }
        "rtu" => {
            if b.address.is_some() {
                return Err(bad(format!(
                    "{}: an rtu bus takes `port` and `baud`, not `address`",
                    key("transport")
                )));
            }
            let port = b.port.clone().filter(|p| !p.is_empty()).ok_or_else(|| {
                bad(format!(
                    "{}: missing (the serial device) for transport = \"rtu\"",
                    key("port")
                ))
            })?;
            let baud = b
                .baud
                .ok_or_else(|| bad(format!("{}: missing for transport = \"rtu\"", key("baud"))))?;
            if !bounds::BAUDS.contains(&baud) {
                return Err(ConfigError::OutOfRange {
                    key: key("baud"),
                    value: f64::from(baud),
                    limit: format!("one of {:?}", bounds::BAUDS),
                });
            }
            Transport::Rtu { port, baud }
        }
        other => {
            return Err(bad(format!(
                "{} = \"{other}\": expected \"tcp\" or \"rtu\"",
                key("transport")
            )));
        }
    };
    range(
        key("cycle_ms"),
        b.cycle_ms,
        (bounds::CYCLE_MIN_MS..=bounds::CYCLE_MAX_MS).contains(&b.cycle_ms),
        &format!("{} to {} ms", bounds::CYCLE_MIN_MS, bounds::CYCLE_MAX_MS),
    )?;
    range(
        key("timeout_ms"),
        b.timeout_ms,
        b.timeout_ms >= bounds::TIMEOUT_MIN_MS && b.timeout_ms <= b.cycle_ms,
        &format!(
            "{} ms to the cycle ({} ms): a drive that has not answered within a cycle is late",
            bounds::TIMEOUT_MIN_MS,
            b.cycle_ms
        ),
    )?;
    range(
        key("stale_after_cycles"),
        f64::from(b.stale_after_cycles),
        (1..=bounds::STALE_AFTER_CYCLES_MAX).contains(&b.stale_after_cycles)
            && f64::from(b.stale_after_cycles) * b.cycle_ms <= bounds::DETECTION_MAX_MS,
        &format!(
            "1 to {} cycles, and at most {} ms in all ({} ms a cycle): a fault on the bus is \
             detected within that",
            bounds::STALE_AFTER_CYCLES_MAX,
            bounds::DETECTION_MAX_MS,
            b.cycle_ms
        ),
    )?;
    range(
        key("watchdog_ms"),
        f64::from(b.watchdog_ms),
        b.watchdog_ms == 0
            || (f64::from(b.watchdog_ms) >= 2.0 * b.cycle_ms
                && b.watchdog_ms <= u32::from(u16::MAX)),
        "0 (not set), or two cycles to 65535 ms",
    )?;
    range(
        key("realtime_priority"),
        f64::from(b.realtime_priority),
        b.realtime_priority <= u32::from(bounds::REALTIME_PRIORITY_MAX),
        &format!(
            "0 (normal scheduling) to {} (SCHED_FIFO)",
            bounds::REALTIME_PRIORITY_MAX
        ),
    )?;
    Ok(BusSpec {
        name: name.to_string(),
        transport,
        cycle_ms: b.cycle_ms,
        timeout_ms: b.timeout_ms,
        stale_after_cycles: b.stale_after_cycles,
        watchdog_ms: b.watchdog_ms,
        realtime_priority: b.realtime_priority as u8,
    })
}

fn parse_device(
    key: &str,
    raw: Option<&RawDevice>,
    drives: usize,
    buses: &[BusSpec],
) -> Result<DeviceBackend, ConfigError> {
    let Some(d) = raw else {
        return Ok(DeviceBackend::Simulated);
    };
    match d.backend.as_str() {
        "simulated" => {
            for (k, present) in [
                ("bus", d.bus.is_some()),
                ("units", d.units.is_some()),
                ("counts_per_unit", d.counts_per_unit.is_some()),
                ("newtons_per_permille", d.newtons_per_permille.is_some()),
                (
                    "following_error_window_mm",
                    d.following_error_window_mm.is_some(),
                ),
                (
                    "following_error_window_deg",
                    d.following_error_window_deg.is_some(),
                ),
                (
                    "following_error_timeout_ms",
                    d.following_error_timeout_ms.is_some(),
                ),
            ] {
                if present {
                    return Err(bad(format!(
                        "{key}.{k}: only for backend = \"bus\" ({key} is simulated)"
                    )));
                }
            }
            Ok(DeviceBackend::Simulated)
        }
        "bus" => {
            let bus = d
                .bus
                .clone()
                .ok_or_else(|| bad(format!("{key}.bus: missing for backend = \"bus\"")))?;
            if !buses.iter().any(|b| b.name == bus) {
                return Err(bad(format!(
                    "{key}.bus = \"{bus}\": no [bus.{bus}] in the file"
                )));
            }
            let units = d
                .units
                .clone()
                .ok_or_else(|| bad(format!("{key}.units: missing for backend = \"bus\"")))?;
            if units.len() != drives {
                return Err(bad(format!(
                    "{key}.units: {} given, the {key} {} {drives} drive{}",
                    units.len(),
                    if drives == 1 { "is" } else { "are" },
                    if drives == 1 { "" } else { "s" }
                )));
            }
            let mut ids = Vec::with_capacity(units.len());
            for (i, u) in units.iter().enumerate() {
                let ok = (1..=i64::from(bounds::UNIT_MAX)).contains(u);
                range(
                    format!("{key}.units[{i}]"),
                    *u as f64,
                    ok,
                    &format!("1 to {}", bounds::UNIT_MAX),
                )?;
                let id = *u as u8;
                if ids.contains(&id) {
                    return Err(bad(format!("{key}.units[{i}] = {u}: given twice")));
                }
                ids.push(id);
            }
            let counts = d.counts_per_unit.ok_or_else(|| {
                bad(format!(
                    "{key}.counts_per_unit: missing for backend = \"bus\""
                ))
            })?;
            range(
                format!("{key}.counts_per_unit"),
                counts,
                counts > 0.0 && counts <= bounds::COUNTS_PER_UNIT_MAX,
                &format!("above 0, at most {:e} counts", bounds::COUNTS_PER_UNIT_MAX),
            )?;
            if let Some(n) = d.newtons_per_permille {
                if drives != LEGS {
                    return Err(bad(format!(
                        "{key}.newtons_per_permille: only the rods measure force"
                    )));
                }
                range(
                    format!("{key}.newtons_per_permille"),
                    n,
                    n > 0.0,
                    "above 0 N per per-mille",
                )?;
            }
            let cycle_ms = buses
                .iter()
                .find(|b| b.name == bus)
                .map_or(0.0, |b| b.cycle_ms);
            let (window_si, timeout_ms) = parse_following_error(key, d, counts, cycle_ms)?;
            Ok(DeviceBackend::Bus(BusDevice {
                bus,
                units: ids,
                counts_per_unit: counts,
                newtons_per_permille: d.newtons_per_permille,
                following_error_window_si: window_si,
                following_error_timeout_ms: timeout_ms,
            }))
        }
        other => Err(bad(format!(
            "{key}.backend = \"{other}\": expected \"simulated\" or \"bus\""
        ))),
    }
}

/// A bus device's following error window (SI, `None` when 0: not written) and time-out (ms),
/// from its keys or the defaults: the window in mm for the rods, slide and lift, in deg for the
/// slewing device; the time-out short enough that the bit, read a bus cycle (`cycle_ms`) later,
/// is still within the detection bound.
fn parse_following_error(
    key: &str,
    d: &RawDevice,
    counts_per_unit: f64,
    cycle_ms: f64,
) -> Result<(Option<f64>, u16), ConfigError> {
    let rotary = key == "slewing";
    let (name, wrong, given, wrong_given, default, max, to_si) = if rotary {
        (
            "following_error_window_deg",
            "following_error_window_mm",
            d.following_error_window_deg,
            d.following_error_window_mm,
            SLEWING_FOLLOWING_ERROR_WINDOW_DEG,
            bounds::FOLLOWING_ERROR_WINDOW_MAX_DEG,
            rad_from_deg as fn(f64) -> f64,
        )
    } else {
        (
            "following_error_window_mm",
            "following_error_window_deg",
            d.following_error_window_mm,
            d.following_error_window_deg,
            if key == "rods" {
                ROD_FOLLOWING_ERROR_WINDOW_MM
            } else {
                AXIS_FOLLOWING_ERROR_WINDOW_MM
            },
            bounds::FOLLOWING_ERROR_WINDOW_MAX_MM,
            m_from_mm as fn(f64) -> f64,
        )
    };
    if wrong_given.is_some() {
        let unit = if rotary { "deg" } else { "mm" };
        return Err(bad(format!(
            "{key}.{wrong}: the {key}'s following error window is `{key}.{name}`, in {unit}"
        )));
    }
    let unit = if rotary { "deg" } else { "mm" };
    let window = given.unwrap_or(default);
    let counts = to_si(window) * counts_per_unit;
    range(
        format!("{key}.{name}"),
        window,
        // The default is at least one count however coarse the encoder (rounded up when written).
        window == 0.0 || (window > 0.0 && (given.is_none() || counts >= 1.0) && window <= max),
        &format!(
            "0 (not written: the drive's own setting stands), or at least one count ({} {unit}) \
             and at most {max} {unit}",
            1.0 / to_si(1.0) / counts_per_unit
        ),
    )?;
    let timeout_max_ms = (bounds::DETECTION_MAX_MS - cycle_ms).max(0.0);
    let timeout = d
        .following_error_timeout_ms
        .unwrap_or(u32::from(FOLLOWING_ERROR_TIMEOUT_MS));
    range(
        format!("{key}.following_error_timeout_ms"),
        f64::from(timeout),
        f64::from(timeout) <= timeout_max_ms,
        &format!(
            "0 to {timeout_max_ms} ms: the bit is read up to a bus cycle ({cycle_ms} ms) after \
             the drive sets it, and a stall is detected within {} ms",
            bounds::DETECTION_MAX_MS
        ),
    )?;
    Ok(((window > 0.0).then(|| to_si(window)), timeout as u16))
}

#[cfg(test)]
mod tests {
    use super::*;

    const TCP: &str = r#"
[bus.main]
transport = "tcp"
address = "127.0.0.1:1502"
cycle_ms = 10
timeout_ms = 8
stale_after_cycles = 3
watchdog_ms = 100

[rods]
backend = "bus"
bus = "main"
units = [1, 2, 3, 4]
counts_per_unit = 100000
"#;

    fn refused(text: &str) -> String {
        HardwareFile::from_toml(text).unwrap_err().to_string()
    }

    #[test]
    fn the_latency_is_the_slowest_bus_a_device_is_on_and_none_when_simulated() {
        assert_eq!(HardwareFile::all_simulated().latency(), Latency::NONE);
        let f = HardwareFile::from_toml(TCP).unwrap();
        let l = f.latency();
        // A 10 ms cycle: two cycles for a command (the next cycle, the handshake), one for a
        // reading.
        assert!((l.command_s - 0.020).abs() < 1e-12, "{l:?}");
        assert!((l.reading_s - 0.010).abs() < 1e-12, "{l:?}");
        assert!((l.round_trip_s() - 0.030).abs() < 1e-12);
        // A reading may stay frozen for the stale budget, 3 cycles.
        assert!((l.frozen_s - 0.030).abs() < 1e-12, "{l:?}");
        // A slower second bus with the lift on it sets the latency.
        let two = format!(
            "{TCP}\n[bus.slow]\ntransport = \"tcp\"\naddress = \"127.0.0.1:1503\"\ncycle_ms = 30\ntimeout_ms = 20\nstale_after_cycles = 3\n\n[lift]\nbackend = \"bus\"\nbus = \"slow\"\nunits = [6]\ncounts_per_unit = 100000\n"
        );
        let f = HardwareFile::from_toml(&two).unwrap();
        assert!((f.latency().command_s - 0.060).abs() < 1e-12);
        assert!((f.latency().frozen_s - 0.090).abs() < 1e-12);
        assert_eq!(f.latency(), Latency::of_bus(30.0, 3));
    }

    #[test]
    fn the_shipped_example_parses_and_the_rest_stays_simulated() {
        let f = HardwareFile::from_toml(TCP).unwrap();
        assert_eq!(f.registers, RegisterMap::DEFAULT);
        let DeviceBackend::Bus(rods) = &f.rods else {
            panic!("rods on the bus")
        };
        assert_eq!(rods.units, [1, 2, 3, 4]);
        assert_eq!(f.slide, DeviceBackend::Simulated);
        assert!(f.any_on_a_bus());
        assert_eq!(f.bus("main").unwrap().stale_after_ms(), 30.0);
        let shipped = include_str!("../../../config/hardware.example.toml");
        let f = HardwareFile::from_toml(shipped).unwrap();
        assert!(f.any_on_a_bus());
        assert!(!HardwareFile::all_simulated().any_on_a_bus());
    }

    #[test]
    fn an_rtu_bus_needs_its_port_and_a_standard_baud() {
        let rtu = TCP.replace(
            "transport = \"tcp\"\naddress = \"127.0.0.1:1502\"",
            "transport = \"rtu\"\nport = \"/dev/ttyUSB0\"\nbaud = 19200",
        );
        let f = HardwareFile::from_toml(&rtu).unwrap();
        assert_eq!(
            f.buses[0].transport,
            Transport::Rtu {
                port: "/dev/ttyUSB0".into(),
                baud: 19200
            }
        );
        assert!(refused(&rtu.replace("19200", "12345")).contains("bus.main.baud"));
        assert!(refused(&rtu.replace("port = \"/dev/ttyUSB0\"\n", "")).contains("bus.main.port"));
    }

    #[test]
    fn bad_files_are_refused_naming_the_key() {
        let cases = [
            (
                TCP.replace("transport = \"tcp\"", "transport = \"can\""),
                "bus.main.transport",
            ),
            (
                TCP.replace("127.0.0.1:1502", "localhost"),
                "bus.main.address",
            ),
            (
                TCP.replace("cycle_ms = 10", "cycle_ms = 0"),
                "bus.main.cycle_ms",
            ),
            (
                TCP.replace("timeout_ms = 8", "timeout_ms = 50"),
                "bus.main.timeout_ms",
            ),
            (
                TCP.replace("stale_after_cycles = 3", "stale_after_cycles = 0"),
                "bus.main.stale_after_cycles",
            ),
            (
                TCP.replace("stale_after_cycles = 3", "stale_after_cycles = 4"),
                "bus.main.stale_after_cycles",
            ),
            (
                // 3 cycles of 60 ms: 180 ms, beyond the 150 ms detection bound.
                TCP.replace("cycle_ms = 10", "cycle_ms = 60")
                    .replace("watchdog_ms = 100", "watchdog_ms = 200"),
                "bus.main.stale_after_cycles",
            ),
            (
                TCP.replace("watchdog_ms = 100", "watchdog_ms = 5"),
                "bus.main.watchdog_ms",
            ),
            (
                TCP.replace(
                    "watchdog_ms = 100",
                    "watchdog_ms = 100\nrealtime_priority = 100",
                ),
                "bus.main.realtime_priority",
            ),
            (TCP.replace("bus = \"main\"", "bus = \"other\""), "rods.bus"),
            (TCP.replace("[1, 2, 3, 4]", "[1, 2, 3]"), "rods.units"),
            (
                TCP.replace("[1, 2, 3, 4]", "[1, 2, 3, 300]"),
                "rods.units[3]",
            ),
            (TCP.replace("[1, 2, 3, 4]", "[1, 2, 2, 4]"), "rods.units[2]"),
            (
                TCP.replace("counts_per_unit = 100000", "counts_per_unit = -1"),
                "rods.counts_per_unit",
            ),
            (
                TCP.replace("backend = \"bus\"", "backend = \"ethercat\""),
                "rods.backend",
            ),
            (
                TCP.replace("counts_per_unit", "count_per_unit"),
                "count_per_unit",
            ),
            (
                format!("{TCP}\n[chassis]\nbackend = \"bus\"\n"),
                "chassis.backend",
            ),
            (
                format!(
                    "{TCP}\n[lift]\nbackend = \"bus\"\nbus = \"main\"\nunits = [4]\ncounts_per_unit = 1000\n"
                ),
                "lift.units",
            ),
            (
                format!("{TCP}\n[slide]\nbackend = \"simulated\"\nunits = [5]\n"),
                "slide.units",
            ),
            (
                format!("{TCP}\n[registers]\nprofile_acceleration = 22\n"),
                "registers.profile_acceleration",
            ),
            (
                format!("{TCP}following_error_window_mm = 20\n"),
                "rods.following_error_window_mm",
            ),
            (
                // A tenth of a count at 10 µm a count.
                format!("{TCP}following_error_window_mm = 0.001\n"),
                "rods.following_error_window_mm",
            ),
            (
                format!("{TCP}following_error_window_mm = -1\n"),
                "rods.following_error_window_mm",
            ),
            (
                format!("{TCP}following_error_window_deg = 0.1\n"),
                "rods.following_error_window_deg",
            ),
            (
                // 150 ms less the 10 ms cycle is the longest time-out.
                format!("{TCP}following_error_timeout_ms = 141\n"),
                "rods.following_error_timeout_ms",
            ),
            (
                format!(
                    "{TCP}\n[slide]\nbackend = \"simulated\"\nfollowing_error_timeout_ms = 5\n"
                ),
                "slide.following_error_timeout_ms",
            ),
            (
                format!(
                    "{TCP}\n[slewing]\nbackend = \"bus\"\nbus = \"main\"\nunits = [7]\ncounts_per_unit = 100000\nfollowing_error_window_mm = 1\n"
                ),
                "slewing.following_error_window_mm",
            ),
            (
                format!("{TCP}\n[registers]\nfollowing_error_timeout = 31\n"),
                "registers.following_error_timeout",
            ),
        ];
        for (text, key) in cases {
            let e = refused(&text);
            assert!(e.contains(key), "expected `{key}` in: {e}");
        }
    }

    #[test]
    fn the_following_error_window_and_time_out_default_and_are_written_in_counts() {
        let f = HardwareFile::from_toml(TCP).unwrap();
        let DeviceBackend::Bus(rods) = &f.rods else {
            panic!("rods on the bus")
        };
        // 0.05 mm at 10 µm a count.
        assert_eq!(rods.following_error_window_counts(), Some(5));
        assert_eq!(rods.following_error_timeout_ms, FOLLOWING_ERROR_TIMEOUT_MS);
        // Set in the file, in its units.
        let set =
            format!("{TCP}following_error_window_mm = 0.2\nfollowing_error_timeout_ms = 30\n");
        let f = HardwareFile::from_toml(&set).unwrap();
        let DeviceBackend::Bus(rods) = &f.rods else {
            panic!("rods on the bus")
        };
        assert_eq!(rods.following_error_window_counts(), Some(20));
        assert_eq!(rods.following_error_timeout_ms, 30);
        // 0: not written (a drive without the check).
        let off = format!("{TCP}following_error_window_mm = 0\n");
        let f = HardwareFile::from_toml(&off).unwrap();
        let DeviceBackend::Bus(rods) = &f.rods else {
            panic!("rods on the bus")
        };
        assert_eq!(rods.following_error_window_counts(), None);
        // The slewing drive's window is in degrees; the slide's and lift's default is wider.
        let axes = format!(
            "{TCP}\n[slewing]\nbackend = \"bus\"\nbus = \"main\"\nunits = [7]\ncounts_per_unit = 100000\nfollowing_error_window_deg = 0.5\n\n[lift]\nbackend = \"bus\"\nbus = \"main\"\nunits = [6]\ncounts_per_unit = 100000\n"
        );
        let f = HardwareFile::from_toml(&axes).unwrap();
        let (DeviceBackend::Bus(slewing), DeviceBackend::Bus(lift)) = (&f.slewing, &f.lift) else {
            panic!("slewing and lift on the bus")
        };
        // 0.5 deg = 8.73 mrad at 10 µrad a count.
        assert_eq!(slewing.following_error_window_counts(), Some(873));
        assert_eq!(
            lift.following_error_window_counts(),
            Some((AXIS_FOLLOWING_ERROR_WINDOW_MM * 100.0).round() as u32)
        );
        // The default is at least one count on a coarse encoder (1 mm a count here).
        let coarse = format!(
            "{TCP}\n[lift]\nbackend = \"bus\"\nbus = \"main\"\nunits = [6]\ncounts_per_unit = 1000\n"
        );
        let f = HardwareFile::from_toml(&coarse).unwrap();
        let DeviceBackend::Bus(lift) = &f.lift else {
            panic!("lift on the bus")
        };
        assert_eq!(lift.following_error_window_counts(), Some(1));
        // The limit is named: one count, and the time-out against the bound less a cycle.
        let e = refused(&format!("{TCP}following_error_window_mm = 0.001\n"));
        assert!(e.contains("0.01 mm"), "{e}");
        let e = refused(&format!("{TCP}following_error_timeout_ms = 141\n"));
        assert!(e.contains("0 to 140 ms"), "{e}");
    }

    #[test]
    fn the_default_layout_has_no_overlaps_and_a_moved_object_is_checked() {
        assert!(RegisterMap::DEFAULT.check().is_ok());
        // 0x6083 and 0x6084 at consecutive registers would share one: refused.
        let mut m = RegisterMap::DEFAULT;
        m.profile_deceleration = m.profile_acceleration + 1;
        let e = m.check().unwrap_err().to_string();
        assert!(
            e.contains("profile_deceleration") && e.contains("overlaps"),
            "{e}"
        );
        // The read block is contiguous: one request reads it.
        let d = RegisterMap::DEFAULT;
        assert_eq!(d.position_actual, d.statusword + 1);
        assert_eq!(d.current_actual, d.position_actual + 2);
        assert_eq!(d.error_code, d.current_actual + 1);
        assert_eq!(d.target_position, d.controlword + 1);
    }
}
