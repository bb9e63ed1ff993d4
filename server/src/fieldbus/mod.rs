//! The robot's devices on a fieldbus: CiA 402 drives over Modbus TCP or RTU, chosen per device by
//! the hardware file (`robot_core::hardware::file`). [`attach`] replaces the simulated devices the
//! file puts on a bus with bus devices ([`device`]) and starts one I/O thread per bus ([`bus`]).
//!
//! The bus never runs inside the control tick: each bus's thread reads and writes every drive once
//! a cycle and leaves the newest sample, with its time, in an [`Exchange`]; the loop's devices take
//! the newest sample without waiting (a `try_lock` over a few words: if the bus thread holds it, the
//! loop uses the copy it already has, which only ages) and leave their set-points there. Nothing on
//! the loop's side allocates.
//!
//! A bus device keeps the simulated device it replaces and writes every command to it too, so the
//! simulated rest of the world (the person, the surfaces, the pressure array, the rods' load cells)
//! moves with the drives on the bus; its readings are the drives', except the rods' force, which is
//! the simulated load cells' unless `newtons_per_permille` maps it to the drives' current.

pub mod bus;
pub mod device;

use robot_core::config::{MechanismParams, RobotParams};
use robot_core::hardware::file::{BusDevice, BusSpec, DeviceBackend, HardwareFile, RegisterMap};
use robot_core::hardware::{DeviceError, Hardware, cia402};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// How long bring-up waits for a whole cycle in which every drive of a bus answered before the
/// robot starts anyway (its devices then report what they see, and the fault monitor holds the
/// robot), ms (ours).
const FIRST_CYCLE_WAIT_MS: u64 = 2000;

/// How far below the control loop's SCHED_FIFO priority (`control.realtime_priority`) a bus's
/// thread runs at most (ours): the loop never waits for a bus, so a bus never preempts it.
const BUS_PRIORITY_BELOW_LOOP: u8 = 1;

/// Logs where robot time 0 is on the system's monotonic clock (CLOCK_MONOTONIC), `epoch_ns`, once,
/// just before the control loop's first tick: with devices on a bus robot time is wall time, so a
/// record of the robot's (a fault's `fault_at_s`) can be set against a device's own (a drive
/// simulator's `time.monotonic()`), e.g. to show a fault was detected within its bound of being
/// injected. `epoch_ns` is the very reading the loop's schedule starts from
/// (`Runner::run_from`), so the figure is exact; a tick's time is its deadline, at or just before
/// the tick runs.
pub fn log_robot_epoch(epoch_ns: Option<u64>) {
    match epoch_ns {
        Some(ns) => tracing::info!("robot time 0 is CLOCK_MONOTONIC {ns} ns"),
        None => tracing::warn!("robot time does not follow CLOCK_MONOTONIC"),
    }
}

/// What one drive answered in the last cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Link {
    /// Not yet polled.
    #[default]
    NotYet,
    /// Answered.
    Ok,
    /// No (valid) answer within the timeout; a corrupt frame is no answer.
    Timeout,
    /// Answered with a Modbus exception (its code).
    Exception(u8),
    /// The connection or port is down.
    Disconnected,
}

/// One drive's newest sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DriveSample {
    /// How the last request went.
    pub link: Link,
    /// Statusword (0x6041).
    pub statusword: u16,
    /// Position actual value (0x6064), counts.
    pub position: i32,
    /// Current actual value (0x6078), per mille of rated current.
    pub current: i16,
    /// Error code (0x603F).
    pub error_code: u16,
    /// When the drive last gave a valid answer, ns since the bus's epoch (0 = never). A request
    /// that goes unanswered leaves the fields above as that answer left them.
    pub answered_ns: u64,
}

impl DriveSample {
    /// The sample as a device error, if it is one (`drive` is the drive's number in its device),
    /// at `now_ns` with the bus's budget `budget_ns` (`stale_after_cycles` × `cycle_ms`).
    ///
    /// One late or lost answer is not a fault: a drive is `Timeout` only once it has gone
    /// without a valid answer for longer than the budget (at most 3 cycles and 150 ms, which the
    /// hardware file enforces); until then its last answer stands, aged, as every sample is a
    /// cycle old anyway. What a drive does answer counts at once: its fault (0x603F) or a Modbus
    /// exception is `Fault`, its following error (statusword bit 13 while it controls its
    /// position: a stall) is `FollowingError`, a link that is down is `Disconnected`.
    pub fn error(
        &self,
        drive: u8,
        now_ns: u64,
        budget_ns: u64,
        timeout_ms: u32,
    ) -> Option<DeviceError> {
        let fault = || match cia402::State::from_statusword(self.statusword) {
            cia402::State::Fault | cia402::State::FaultReactionActive => Some(DeviceError::Fault {
                drive,
                code: self.error_code,
            }),
            _ if cia402::following_error(self.statusword) => {
                Some(DeviceError::FollowingError { drive })
            }
            _ => None,
        };
        match self.link {
            Link::Ok => fault(),
            Link::Timeout => {
                if self.answered_ns == 0 || now_ns.saturating_sub(self.answered_ns) > budget_ns {
                    Some(DeviceError::Timeout { drive, timeout_ms })
                } else {
                    fault()
                }
            }
            // A Modbus exception is the drive answering that it could not: a device fault, its
            // code the exception's (codes below 0x100 are Modbus exceptions, docs/HARDWARE.md).
            Link::Exception(code) => Some(DeviceError::Fault {
                drive,
                code: u16::from(code),
            }),
            Link::Disconnected | Link::NotYet => Some(DeviceError::Disconnected { drive }),
        }
    }
}

/// What the loop and a bus's thread share.
#[derive(Debug, Default)]
pub struct Exchange {
    /// Each drive's newest sample, in bus order.
    pub samples: Vec<DriveSample>,
    /// When the cycle that took them ended, ns since the bus's epoch (0 = never).
    pub taken_ns: u64,
    /// Cycles completed.
    pub cycles: u64,
    /// Each drive's target position from the loop, counts (`None` until the loop gives one).
    pub targets: Vec<Option<i32>>,
}

/// One bus as both sides see it.
#[derive(Debug)]
pub struct Shared {
    /// The bus's settings.
    pub spec: BusSpec,
    /// The samples and set-points.
    pub exchange: Mutex<Exchange>,
    /// The robot's brakes are on: every drive is held by a quick stop.
    pub brakes: AtomicBool,
    /// A device on the bus failed and has not been reset: every drive quick-stops at once, before
    /// the controller's hold arrives.
    pub failed: AtomicBool,
    /// Bumped by each reset: the bus thread asks each faulted drive for a fault reset.
    pub resets: AtomicU64,
    /// The time base of `taken_ns`.
    pub epoch: Instant,
    /// Set at shutdown.
    pub stop: AtomicBool,
}

impl Shared {
    fn new(spec: BusSpec, drives: usize) -> Self {
        Self {
            spec,
            exchange: Mutex::new(Exchange {
                samples: vec![DriveSample::default(); drives],
                taken_ns: 0,
                cycles: 0,
                targets: vec![None; drives],
            }),
            // Held until the controller releases the brakes.
            brakes: AtomicBool::new(true),
            failed: AtomicBool::new(false),
            resets: AtomicU64::new(0),
            epoch: Instant::now(),
            stop: AtomicBool::new(false),
        }
    }

    /// Nanoseconds since the epoch.
    pub fn now_ns(&self) -> u64 {
        self.epoch.elapsed().as_nanos() as u64
    }

    /// What every drive on the bus should be doing now.
    pub fn goal(&self) -> cia402::Goal {
        if self.brakes.load(Ordering::Relaxed) || self.failed.load(Ordering::Relaxed) {
            cia402::Goal::QuickStop
        } else {
            cia402::Goal::Operate
        }
    }
}

/// One drive as the bus thread drives it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveSpec {
    /// Its unit id.
    pub unit: u8,
    /// Counts per m (or rad).
    pub counts_per_unit: f64,
    /// Profile velocity: the axis's rated speed, m/s (or rad/s).
    pub speed_max: f64,
    /// Profile acceleration and deceleration, and quick-stop deceleration: the axis's rated
    /// acceleration, m/s² (or rad/s²), the one the planner's stop distances assume.
    pub accel_max: f64,
    /// Following error window (counts) and time-out (ms) written at bring-up, or `None` to leave
    /// the drive's own.
    pub following_error: Option<(u32, u16)>,
}

/// The buses started for a robot: dropped (or [`Fieldbus::stop`]) at shutdown.
pub struct Fieldbus {
    buses: Vec<Arc<Shared>>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl Fieldbus {
    /// Stops every bus thread (each quick-stops its drives on the way out) and waits for them.
    pub fn stop(&mut self) {
        for b in &self.buses {
            b.stop.store(true, Ordering::Relaxed);
        }
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for Fieldbus {
    fn drop(&mut self) {
        self.stop();
    }
}

/// A bus thread's SCHED_FIFO priority: the hardware file's `wanted`, kept below the loop's
/// `loop_priority` when the loop has one (0 is normal scheduling).
fn bus_priority(wanted: u8, loop_priority: u8) -> u8 {
    if loop_priority == 0 {
        wanted
    } else {
        wanted.min(loop_priority.saturating_sub(BUS_PRIORITY_BELOW_LOOP))
    }
}

/// Puts the devices the hardware file names on their buses, starting each bus's thread; `None`
/// when every device is simulated. The robot must run at real time (robot time is the buses').
pub fn attach(
    hardware: &mut Hardware,
    file: &HardwareFile,
    mechanism: &MechanismParams,
    robot: &RobotParams,
) -> anyhow::Result<Option<Fieldbus>> {
    if !file.any_on_a_bus() {
        return Ok(None);
    }
    let rods = (
        mechanism.limits.rod_speed_max_m_s,
        robot.rods.accel_max_m_s2,
    );
    let slide = (robot.slide.speed_max_m_s, robot.axes.slide_accel_max_m_s2);
    let lift = (robot.lift.speed_max_m_s, robot.axes.lift_accel_max_m_s2);
    let slewing = (
        robot.slewing.speed_max_rad_s,
        robot.axes.slewing_accel_max_rad_s2,
    );
    let mut fieldbus = Fieldbus {
        buses: Vec::new(),
        threads: Vec::new(),
    };
    for spec in &file.buses {
        // The drives on this bus, in the order the devices take them.
        let mut drives: Vec<DriveSpec> = Vec::new();
        let mut placed: Vec<(&'static str, usize, &BusDevice)> = Vec::new();
        for (name, backend, (speed_max, accel_max)) in [
            ("rods", &file.rods, rods),
            ("slide", &file.slide, slide),
            ("lift", &file.lift, lift),
            ("slewing", &file.slewing, slewing),
        ] {
            if let DeviceBackend::Bus(b) = backend
                && b.bus == spec.name
            {
                placed.push((name, drives.len(), b));
                let following_error = b
                    .following_error_window_counts()
                    .map(|w| (w, b.following_error_timeout_ms));
                for unit in &b.units {
                    drives.push(DriveSpec {
                        unit: *unit,
                        counts_per_unit: b.counts_per_unit,
                        speed_max,
                        accel_max,
                        following_error,
                    });
                }
            }
        }
        if drives.is_empty() {
            continue;
        }
        let shared = Arc::new(Shared::new(spec.clone(), drives.len()));
        for (name, first, b) in placed {
            let link = device::DriveLink::new(shared.clone(), first, b.units.len());
            let axis = match name {
                "rods" => {
                    let sim = std::mem::replace(&mut hardware.rods, Box::new(device::Placeholder));
                    hardware.rods = Box::new(device::BusRods::new(link, b, sim));
                    continue;
                }
                "slide" => &mut hardware.slide,
                "lift" => &mut hardware.lift,
                _ => &mut hardware.slewing,
            };
            let sim = std::mem::replace(axis, Box::new(device::Placeholder));
            *axis = Box::new(device::BusAxis::new(name, link, b, sim));
        }
        let thread_shared = shared.clone();
        let registers: RegisterMap = file.registers;
        // Above every ordinary thread (the API's workers, the recorders, a compiler on a shared
        // machine), so that a cycle is not descheduled for longer than the drives' budget.
        let priority = bus_priority(spec.realtime_priority, robot.control.realtime_priority);
        let thread = std::thread::Builder::new()
            .name(format!("bus-{}", spec.name))
            .spawn(move || {
                if let Err(e) = crate::realtime::make_current_thread_realtime(priority) {
                    tracing::warn!(bus = %thread_shared.spec.name, priority, error = %e, "the bus thread runs without real-time priority: on a busy machine a cycle may be late enough to be a fault");
                }
                bus::run(thread_shared, drives, registers)
            })?;
        fieldbus.threads.push(thread);
        fieldbus.buses.push(shared);
    }
    // The brakes going on quick-stop every drive on every bus.
    let safety = std::mem::replace(&mut hardware.safety, Box::new(device::Placeholder));
    hardware.safety = Box::new(device::BrakeTap::new(safety, fieldbus.buses.clone()));
    // Bring-up: wait (here, never in the loop) for a whole cycle of each bus in which every drive
    // answered, so that a drive slow to answer its first requests (a serial line's far end still
    // starting) is not a fault before the robot has started; past the wait the robot starts
    // anyway and the fault monitor holds it.
    let deadline = Instant::now() + Duration::from_millis(FIRST_CYCLE_WAIT_MS);
    for b in &fieldbus.buses {
        while Instant::now() < deadline {
            let all_answered = b
                .exchange
                .lock()
                .map(|e| e.cycles > 0 && e.samples.iter().all(|s| s.link == Link::Ok))
                .unwrap_or(false);
            if all_answered {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        let (cycles, answered) = b
            .exchange
            .lock()
            .map(|e| {
                (
                    e.cycles,
                    e.samples.iter().filter(|s| s.link == Link::Ok).count(),
                )
            })
            .unwrap_or((0, 0));
        tracing::info!(bus = %b.spec.name, cycles, answered, "fieldbus up");
    }
    Ok(Some(fieldbus))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 50 ms cycle with a budget of 3 cycles, as the end-to-end tests run.
    const CYCLE_NS: u64 = 50_000_000;
    const BUDGET_NS: u64 = 3 * CYCLE_NS;
    const TIMEOUT_MS: u32 = 45;
    /// Operation enabled.
    const ENABLED: u16 = 0x0027;
    /// Quick stop active.
    const QUICK_STOP: u16 = 0x0007;
    /// Switch on disabled.
    const DISABLED: u16 = 0x0040;
    /// Fault.
    const FAULT: u16 = 0x0008;

    fn answered(at_ns: u64, statusword: u16) -> DriveSample {
        DriveSample {
            link: Link::Ok,
            statusword,
            position: 1234,
            answered_ns: at_ns,
            ..DriveSample::default()
        }
    }

    fn judged(s: &DriveSample, now_ns: u64) -> Option<DeviceError> {
        s.error(2, now_ns, BUDGET_NS, TIMEOUT_MS)
    }

    #[test]
    fn one_late_answer_is_absorbed_and_a_silence_beyond_the_budget_is_a_timeout() {
        let good = answered(CYCLE_NS, ENABLED);
        assert_eq!(judged(&good, 2 * CYCLE_NS), None);
        // The next request went unanswered: the last answer stands, it is one cycle old.
        let late = DriveSample {
            link: Link::Timeout,
            ..good
        };
        assert_eq!(judged(&late, 2 * CYCLE_NS), None);
        // Up to the budget it still stands (two more misses)...
        assert_eq!(judged(&late, CYCLE_NS + BUDGET_NS), None);
        // ...and past it the drive is not answering.
        assert_eq!(
            judged(&late, CYCLE_NS + BUDGET_NS + 1),
            Some(DeviceError::Timeout {
                drive: 2,
                timeout_ms: TIMEOUT_MS
            })
        );
        // An answer again (the drive was only late) clears it.
        assert_eq!(judged(&answered(5 * CYCLE_NS, ENABLED), 5 * CYCLE_NS), None);
    }

    #[test]
    fn a_following_error_is_the_drives_stall_at_once_and_never_a_healthy_drive() {
        let now = CYCLE_NS;
        let bit = cia402::SW_FOLLOWING_ERROR;
        let stalled = Some(DeviceError::FollowingError { drive: 2 });
        // Operating or quick-stopping (the drive controls its position): on the first cycle.
        assert_eq!(judged(&answered(now, ENABLED | bit), now), stalled);
        assert_eq!(judged(&answered(now, QUICK_STOP | bit), now), stalled);
        // With the set-point handshake and the other bits a moving drive shows.
        let busy = ENABLED | bit | cia402::SW_SETPOINT_ACK | cia402::SW_REMOTE;
        assert_eq!(judged(&answered(now, busy), now), stalled);
        // The answer stands while the next ones are late: still a stall, not a healthy drive.
        let late = DriveSample {
            link: Link::Timeout,
            ..answered(now, ENABLED | bit)
        };
        assert_eq!(judged(&late, now + CYCLE_NS), stalled);
        // Without the bit the same drive is healthy.
        assert_eq!(judged(&answered(now, ENABLED), now), None);
        // Not enabled, the bit means nothing (no position loop runs).
        assert_eq!(judged(&answered(now, DISABLED | bit), now), None);
        // A drive in fault is its fault, with its code.
        let faulted = DriveSample {
            error_code: 0x8611,
            ..answered(now, FAULT | bit)
        };
        assert_eq!(
            judged(&faulted, now),
            Some(DeviceError::Fault {
                drive: 2,
                code: 0x8611
            })
        );
    }

    #[test]
    fn a_bus_thread_never_preempts_the_control_loop() {
        assert_eq!(bus_priority(49, 50), 49);
        assert_eq!(bus_priority(60, 50), 49);
        assert_eq!(bus_priority(10, 1), 0);
        assert_eq!(bus_priority(0, 50), 0);
        // A loop at normal scheduling: the bus thread runs as the file says.
        assert_eq!(bus_priority(45, 0), 45);
    }

    #[test]
    fn a_drive_that_never_answered_is_a_timeout_at_once() {
        let never = DriveSample {
            link: Link::Timeout,
            ..DriveSample::default()
        };
        assert!(matches!(
            judged(&never, 1),
            Some(DeviceError::Timeout { drive: 2, .. })
        ));
    }

    #[test]
    fn what_a_drive_answers_counts_at_once() {
        let now = CYCLE_NS;
        // A drive fault: its 0x603F code, on the first cycle that shows it.
        let faulted = DriveSample {
            error_code: 0x2310,
            ..answered(now, FAULT)
        };
        assert_eq!(
            judged(&faulted, now),
            Some(DeviceError::Fault {
                drive: 2,
                code: 0x2310
            })
        );
        // A Modbus exception (server device failure, 4), however recent the last answer.
        let exception = DriveSample {
            link: Link::Exception(4),
            ..answered(now, ENABLED)
        };
        assert_eq!(
            judged(&exception, now),
            Some(DeviceError::Fault { drive: 2, code: 4 })
        );
        // The link down.
        let down = DriveSample {
            link: Link::Disconnected,
            ..answered(now, ENABLED)
        };
        assert_eq!(
            judged(&down, now),
            Some(DeviceError::Disconnected { drive: 2 })
        );
        // A drive that faulted and then went silent is still in fault while its answer stands.
        let silent_in_fault = DriveSample {
            link: Link::Timeout,
            ..faulted
        };
        assert!(matches!(
            judged(&silent_in_fault, now + CYCLE_NS),
            Some(DeviceError::Fault { .. })
        ));
    }
}
