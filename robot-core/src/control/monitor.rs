//! Fault detection from the signals, as on hardware: a stalled rod is one that does not follow its
//! command, a dropped encoder is one that stops giving valid readings, and so on. Nothing here is
//! told that a fault was injected. Fixed-size buffers, allocated once: the loop never allocates.

use crate::config::{MechanismParams, RobotParams};
use crate::hardware::file::Latency;
use crate::hardware::{ActuatorFrame, ChassisCommand, DeviceError, DeviceId, SensorFrame};
use crate::mechanism::LEGS;

/// What a fault is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FaultCode {
    /// A rod commanded to move did not follow.
    RodStall,
    /// A rod force beyond its rating.
    Overload,
    /// An encoder stopped giving valid readings.
    EncoderDropout,
    /// The tactile array stopped sending frames.
    PressureDropout,
    /// Vision lost track while it was needed.
    VisionLost,
    /// Something in the way of the moving chassis.
    Obstacle,
    /// The emergency stop (button or command).
    EmergencyStop,
    /// A measured value outside a hard limit (rod beyond its stroke).
    LimitViolation,
    /// A device did not answer within its timeout.
    DeviceTimeout,
    /// A device reported a fault of its own (a drive fault).
    DeviceFault,
    /// The link to a device is down.
    DeviceDisconnected,
    /// A device's newest sample is older than its budget.
    DeviceStale,
    /// The load the rods measured once the person left the seat disagrees with the entered
    /// weight by more than `load_check.margin_fraction`.
    LoadMismatch,
}

impl FaultCode {
    /// Every code.
    pub const ALL: [FaultCode; 13] = [
        Self::RodStall,
        Self::Overload,
        Self::EncoderDropout,
        Self::PressureDropout,
        Self::VisionLost,
        Self::Obstacle,
        Self::EmergencyStop,
        Self::LimitViolation,
        Self::DeviceTimeout,
        Self::DeviceFault,
        Self::DeviceDisconnected,
        Self::DeviceStale,
        Self::LoadMismatch,
    ];

    /// The code recorded and reported.
    pub fn code(self) -> &'static str {
        match self {
            Self::RodStall => "rod_stall",
            Self::Overload => "overload",
            Self::EncoderDropout => "encoder_dropout",
            Self::PressureDropout => "pressure_dropout",
            Self::VisionLost => "vision_lost",
            Self::Obstacle => "obstacle",
            Self::EmergencyStop => "emergency_stop",
            Self::LimitViolation => "limit_violation",
            Self::DeviceTimeout => "device_timeout",
            Self::DeviceFault => "device_fault",
            Self::DeviceDisconnected => "device_disconnected",
            Self::DeviceStale => "device_stale",
            Self::LoadMismatch => "load_mismatch",
        }
    }

    /// What a nurse should know and do.
    pub fn advice(self) -> &'static str {
        match self {
            Self::RodStall => {
                "a spreader rod stopped moving; the robot is holding the person with its brakes on. Call an engineer before a recovery lowering."
            }
            Self::Overload => {
                "a rod carried more than its rating; check nothing presses on the sling, then lower the person with a recovery lowering."
            }
            Self::EncoderDropout => {
                "a position sensor stopped answering; the robot is holding. Call an engineer."
            }
            Self::PressureDropout => {
                "the back-pressure sensor stopped; the robot is holding. Check its cable, then lower the person with a recovery lowering."
            }
            Self::VisionLost => {
                "the cameras lost sight of the person or the surface; clear their view, then continue with a recovery lowering."
            }
            Self::Obstacle => {
                "something is in the robot's way; clear the path, then lower the person with a recovery lowering."
            }
            Self::EmergencyStop => {
                "the emergency stop is on; release it when it is safe, then decide how to continue."
            }
            Self::LimitViolation => {
                "a rod went beyond its safe length; the robot is holding. Call an engineer."
            }
            Self::DeviceTimeout => {
                "a drive stopped answering; the robot is holding with its drives stopped. Check the drive's power and bus cable; once it answers, lower the person with a recovery lowering."
            }
            Self::DeviceFault => {
                "a drive reported a fault; the robot is holding with its drives stopped. The fault is reset while the robot holds; if it returns, call an engineer before a recovery lowering."
            }
            Self::DeviceDisconnected => {
                "the link to a drive is down; the robot is holding with its drives stopped. Check the bus cable or gateway; once it is back, lower the person with a recovery lowering."
            }
            Self::DeviceStale => {
                "a drive's readings are out of date; the robot is holding. Check the bus; once readings are fresh, lower the person with a recovery lowering."
            }
            Self::LoadMismatch => {
                "the weight the robot measured in the sling differs from the weight entered; the robot is holding just off the seat. Lower the person back with a recovery lowering, check the sling and the entered weight, and plan again."
            }
        }
    }

    /// A stable number for the snapshot (0 = none).
    pub fn number(self) -> u8 {
        Self::ALL
            .iter()
            .position(|c| *c == self)
            .map_or(0, |i| i as u8 + 1)
    }

    /// The code for a failure of `device`. A following error is the drive's own word that its
    /// axis does not follow: on a rod that is `rod_stall`, as the signals would show it later; on
    /// the slide, lift or slewing drive (which have no stall code of their own) it is the drive
    /// reporting a fault, `device_fault`.
    pub fn for_device_error(device: DeviceId, error: &DeviceError) -> Self {
        match error {
            DeviceError::Timeout { .. } => Self::DeviceTimeout,
            DeviceError::Fault { .. } => Self::DeviceFault,
            DeviceError::Disconnected { .. } => Self::DeviceDisconnected,
            DeviceError::Stale { .. } => Self::DeviceStale,
            DeviceError::FollowingError { .. } if device == DeviceId::Rods => Self::RodStall,
            DeviceError::FollowingError { .. } => Self::DeviceFault,
        }
    }

    /// The code for a snapshot number.
    pub fn from_number(n: u8) -> Option<Self> {
        n.checked_sub(1)
            .and_then(|i| Self::ALL.get(i as usize).copied())
    }
}

/// Slack on the stroke before a measured rod length is a limit violation, m (ours): encoder noise
/// and servo overshoot stay well inside it.
const STROKE_SLACK_M: f64 = 0.002;
/// Chassis speed command above which it counts as moving, m/s (ours).
const CHASSIS_MOVING_M_S: f64 = 0.001;

/// Detection state carried from tick to tick.
#[derive(Debug, Clone)]
pub struct Monitor {
    stall_min_move_m: f64,
    follow_ratio: f64,
    overload_ticks: u32,
    encoder_ticks: u32,
    pressure_ticks: u64,
    vision_ticks: u32,
    obstacle_m: f64,
    force_max_n: f64,
    rod_min_m: f64,
    rod_max_m: f64,
    /// Ticks in the stall window (`faults.stall_window_ms`, and on a bus the stale budget).
    stall_window: usize,
    /// Ticks from a command to the rods' readings showing it (the bus's round trip; 0 when
    /// simulated): the window's measured motion is held against the command this much earlier.
    stall_lag: usize,
    /// Ring of (commanded, measured) rod lengths over the stall window and its lag.
    ring: Vec<[[f64; 2]; LEGS]>,
    ring_len: usize,
    ring_head: usize,
    last_measured: [f64; LEGS],
    over_force: [u32; LEGS],
    encoder_missing: [u32; LEGS + 4],
    ticks_since_frame: u64,
    seen_frame: bool,
    vision_missing: u32,
}

/// What the monitor saw this tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Detection {
    /// The fault.
    pub code: FaultCode,
    /// Its rod (1–4), if it is a rod's.
    pub rod: Option<usize>,
}

/// What the engine tells the monitor about the tick.
#[derive(Debug, Clone, Copy)]
pub struct MonitorContext {
    /// A planned motion is being executed (rods may be commanded to move).
    pub moving: bool,
    /// Vision is needed now (approach, transport, lower).
    pub vision_needed: bool,
}

impl Monitor {
    /// A monitor for these parameters at a loop rate.
    pub fn new(mechanism: &MechanismParams, robot: &RobotParams, rate_hz: f64) -> Self {
        Self::with_latency(mechanism, robot, rate_hz, Latency::NONE)
    }

    /// A monitor for rods whose commands and readings are `latency` late (on a bus): a rod is
    /// judged on whether it follows what it was told a round trip (`latency.round_trip_s()`)
    /// earlier, so a rod that follows late is not a stall, and a stall is seen that much later.
    /// The stall window is lengthened by how long a reading may stay frozen
    /// (`latency.frozen_s`, the bus's stale budget), so that a window never falls wholly inside
    /// a run of late answers: a rod that moves then still shows `faults.stall_window_ms` of its move.
    pub fn with_latency(
        mechanism: &MechanismParams,
        robot: &RobotParams,
        rate_hz: f64,
        latency: Latency,
    ) -> Self {
        let f = &robot.faults;
        let ticks = |s: f64| (s * rate_hz).round().max(1.0);
        let frozen_ticks = (latency.frozen_s * rate_hz).round().max(0.0) as usize;
        let stall_window = ticks(f.stall_window_s) as usize + frozen_ticks;
        // Whole ticks, rounded up (less a hair, so that 135 ms at 1 kHz is 135 ticks, not 136).
        let stall_lag = (latency.round_trip_s() * rate_hz - 1e-6).ceil().max(0.0) as usize;
        Self {
            stall_window,
            stall_lag,
            stall_min_move_m: f.stall_min_speed_m_s * stall_window as f64 / rate_hz,
            follow_ratio: f.stall_follow_ratio,
            overload_ticks: ticks(f.overload_debounce_s) as u32,
            encoder_ticks: ticks(f.encoder_timeout_s) as u32,
            pressure_ticks: ticks(f.pressure_timeout_s) as u64,
            vision_ticks: ticks(f.vision_timeout_s) as u32,
            obstacle_m: f.obstacle_stop_distance_m,
            force_max_n: mechanism.limits.rod_force_max_n,
            rod_min_m: mechanism.limits.rod_min_m,
            rod_max_m: mechanism.limits.rod_max_m,
            ring: vec![[[0.0; 2]; LEGS]; stall_window + stall_lag + 1],
            ring_len: 0,
            ring_head: 0,
            last_measured: [f64::NAN; LEGS],
            over_force: [0; LEGS],
            encoder_missing: [0; LEGS + 4],
            ticks_since_frame: 0,
            seen_frame: false,
            vision_missing: 0,
        }
    }

    /// Forgets the stall history (after a hold: the next motion starts a new window).
    pub fn reset_motion(&mut self) {
        self.ring_len = 0;
    }

    /// Checks one tick: `commanded` is what the rods were told last tick. Returns the first fault
    /// seen, emergency stop first.
    pub fn check(
        &mut self,
        frame: &SensorFrame,
        commanded: &ActuatorFrame,
        ctx: MonitorContext,
    ) -> Option<Detection> {
        let mut found: Option<Detection> = None;
        let mut note = |d: Detection| {
            if found.is_none() {
                found = Some(d);
            }
        };
        if frame.safety.estop_pressed {
            note(Detection {
                code: FaultCode::EmergencyStop,
                rod: None,
            });
        }
        // A failed device at once, before what its empty reading would show ticks later.
        for id in DeviceId::ALL {
            if let Some(e) = frame.devices[id.index()] {
                note(Detection {
                    code: FaultCode::for_device_error(id, &e),
                    rod: (id == DeviceId::Rods).then_some(e.drive() as usize),
                });
            }
        }
        for i in 0..LEGS {
            let rod = Some(i + 1);
            match frame.rods[i].length_m {
                Some(l) => {
                    self.encoder_missing[i] = 0;
                    self.last_measured[i] = l;
                    if l < self.rod_min_m - STROKE_SLACK_M || l > self.rod_max_m + STROKE_SLACK_M {
                        note(Detection {
                            code: FaultCode::LimitViolation,
                            rod,
                        });
                    }
                }
                None => {
                    self.encoder_missing[i] += 1;
                    if self.encoder_missing[i] > self.encoder_ticks {
                        note(Detection {
                            code: FaultCode::EncoderDropout,
                            rod,
                        });
                    }
                }
            }
            if frame.rods[i].force_n.abs() > self.force_max_n {
                self.over_force[i] += 1;
                if self.over_force[i] >= self.overload_ticks {
                    note(Detection {
                        code: FaultCode::Overload,
                        rod,
                    });
                }
            } else {
                self.over_force[i] = 0;
            }
        }
        let axes = [
            frame.slide.position_si,
            frame.lift.position_si,
            frame.slewing.position_si,
            frame.chassis.position_m,
        ];
        for (k, p) in axes.iter().enumerate() {
            if p.is_some() {
                self.encoder_missing[LEGS + k] = 0;
            } else {
                self.encoder_missing[LEGS + k] += 1;
                if self.encoder_missing[LEGS + k] > self.encoder_ticks {
                    note(Detection {
                        code: FaultCode::EncoderDropout,
                        rod: None,
                    });
                }
            }
        }
        if frame.tactile_frame.is_some() {
            self.seen_frame = true;
            self.ticks_since_frame = 0;
        } else {
            self.ticks_since_frame += 1;
            if self.seen_frame && self.ticks_since_frame > self.pressure_ticks {
                note(Detection {
                    code: FaultCode::PressureDropout,
                    rod: None,
                });
            }
        }
        if ctx.vision_needed && !frame.vision.tracking {
            self.vision_missing += 1;
            if self.vision_missing > self.vision_ticks {
                note(Detection {
                    code: FaultCode::VisionLost,
                    rod: None,
                });
            }
        } else {
            self.vision_missing = 0;
        }
        let chassis_commanded = matches!(commanded.chassis, ChassisCommand::Track { speed_m_s, .. } if speed_m_s.abs() > CHASSIS_MOVING_M_S);
        if (chassis_commanded || frame.chassis.speed_m_s.abs() > CHASSIS_MOVING_M_S)
            && frame.chassis.obstacle_distance_m < self.obstacle_m
        {
            note(Detection {
                code: FaultCode::Obstacle,
                rod: None,
            });
        }
        if ctx.moving {
            if let Some(rod) = self.stall(commanded) {
                note(Detection {
                    code: FaultCode::RodStall,
                    rod: Some(rod),
                });
            }
        } else {
            self.ring_len = 0;
        }
        found
    }

    /// Pushes this tick's commanded and measured lengths; a rod whose command moved more than the
    /// minimum over the window (the window ending the lag ago) while it moved less than the
    /// follow ratio of that over the window ending now has stalled.
    fn stall(&mut self, commanded: &ActuatorFrame) -> Option<usize> {
        let entry: [[f64; 2]; LEGS] =
            std::array::from_fn(|i| [commanded.rods[i].length_m, self.last_measured[i]]);
        let cap = self.ring.len();
        let newest = self.ring_head;
        self.ring[newest] = entry;
        self.ring_head = (self.ring_head + 1) % cap;
        self.ring_len = (self.ring_len + 1).min(cap);
        if self.ring_len < cap {
            return None;
        }
        // The entry `ago` ticks before the newest (cap - 1 ago is the oldest).
        let at = |ago: usize| self.ring[(newest + cap - ago) % cap];
        let (lag, window) = (self.stall_lag, self.stall_window);
        let (told_then, told_before) = (at(lag), at(lag + window));
        let measured_before = at(window);
        for i in 0..LEGS {
            let commanded_move = (told_then[i][0] - told_before[i][0]).abs();
            let measured_move = (entry[i][1] - measured_before[i][1]).abs();
            if commanded_move >= self.stall_min_move_m
                && measured_move < self.follow_ratio * commanded_move
            {
                return Some(i + 1);
            }
        }
        None
    }
}

#[cfg(test)]
mod device_tests {
    use super::*;
    use crate::hardware::DEVICES;

    #[test]
    fn a_failed_device_is_a_fault_at_once_with_its_code_and_rod() {
        let robot = RobotParams::shipped();
        let mut m = Monitor::new(&MechanismParams::shipped(), &robot, 1000.0);
        let mut frame = SensorFrame::new(16, 10);
        let ctx = MonitorContext {
            moving: false,
            vision_needed: false,
        };
        let out = ActuatorFrame::default();
        for (i, e) in [
            DeviceError::Timeout {
                drive: 2,
                timeout_ms: 8,
            },
            DeviceError::Fault {
                drive: 4,
                code: 0x2310,
            },
            DeviceError::Disconnected { drive: 1 },
            DeviceError::Stale {
                drive: 3,
                age_ms: 40,
            },
        ]
        .into_iter()
        .enumerate()
        {
            frame.devices = [None; DEVICES];
            frame.devices[DeviceId::Rods.index()] = Some(e);
            let d = m
                .check(&frame, &out, ctx)
                .expect("detected on the first tick");
            assert_eq!(d.code, FaultCode::for_device_error(DeviceId::Rods, &e));
            assert_eq!(d.rod, Some(e.drive() as usize), "{i}");
            // Not a rod's: no rod named.
            frame.devices = [None; DEVICES];
            frame.devices[DeviceId::Lift.index()] = Some(e);
            assert_eq!(m.check(&frame, &out, ctx).map(|d| d.rod), Some(None));
        }
        // A rod drive's following error is that rod's stall, from the drive's own bit, on the
        // tick it arrives, whatever the robot is doing (not moving here: no signal could show it).
        let following = DeviceError::FollowingError { drive: 3 };
        frame.devices = [None; DEVICES];
        frame.devices[DeviceId::Rods.index()] = Some(following);
        assert_eq!(
            m.check(&frame, &out, ctx),
            Some(Detection {
                code: FaultCode::RodStall,
                rod: Some(3)
            })
        );
        // On another axis's drive it is that drive's fault.
        for id in [DeviceId::Slide, DeviceId::Lift, DeviceId::Slewing] {
            frame.devices = [None; DEVICES];
            frame.devices[id.index()] = Some(following);
            assert_eq!(
                m.check(&frame, &out, ctx),
                Some(Detection {
                    code: FaultCode::DeviceFault,
                    rod: None
                }),
                "{id:?}"
            );
        }
        // The emergency stop still comes first.
        frame.safety.estop_pressed = true;
        assert_eq!(
            m.check(&frame, &out, ctx).map(|d| d.code),
            Some(FaultCode::EmergencyStop)
        );
    }
}

#[cfg(test)]
mod latency_tests {
    //! The stall check with the rods on a bus: their readings show a command a round trip late.

    use super::*;

    /// The loop's rate in the shipped robot file, Hz.
    const RATE_HZ: f64 = 1000.0;
    /// The end-to-end tests' bus cycle, ms: a round trip of 3 cycles, 135 ms.
    const CYCLE_MS: f64 = 45.0;
    /// How fast the rod is told to move, m/s (below its rated 7 mm/s).
    const SPEED_M_S: f64 = 0.005;

    /// Runs `ticks` ticks of rod 1 commanded from mid-stroke at [`SPEED_M_S`], its reading
    /// `measured(commanded at that tick, tick)`; the tick of the first fault, and the fault.
    fn run(
        monitor: &mut Monitor,
        ticks: usize,
        measured: impl Fn(&dyn Fn(usize) -> f64, usize) -> f64,
    ) -> Option<(usize, Detection)> {
        let limits = MechanismParams::shipped().limits;
        let mid = (limits.rod_min_m + limits.rod_max_m) / 2.0;
        let told = |k: usize| mid + SPEED_M_S * k as f64 / RATE_HZ;
        let mut frame = SensorFrame::new(16, 10);
        frame.slide.position_si = Some(0.0);
        frame.lift.position_si = Some(0.0);
        frame.slewing.position_si = Some(0.0);
        frame.chassis.position_m = Some(0.0);
        frame.chassis.obstacle_distance_m = 10.0;
        let mut out = ActuatorFrame::default();
        let ctx = MonitorContext {
            moving: true,
            vision_needed: false,
        };
        for k in 0..ticks {
            for i in 0..LEGS {
                frame.rods[i].length_m = Some(if i == 0 { measured(&told, k) } else { mid });
                out.rods[i].length_m = if i == 0 { told(k) } else { mid };
            }
            if let Some(d) = monitor.check(&frame, &out, ctx) {
                return Some((k, d));
            }
        }
        None
    }

    fn monitor(latency: Latency) -> Monitor {
        Monitor::with_latency(
            &MechanismParams::shipped(),
            &RobotParams::shipped(),
            RATE_HZ,
            latency,
        )
    }

    #[test]
    fn a_rod_that_follows_a_round_trip_late_is_no_stall_once_the_latency_is_known() {
        let latency = tests_bus();
        let lag = (latency.round_trip_s() * RATE_HZ).round() as usize;
        assert_eq!(lag, 135);
        // The drive follows its command exactly, 135 ms late (as it reads over the bus).
        let follows_late = |told: &dyn Fn(usize) -> f64, k: usize| told(k.saturating_sub(lag));
        // Judged as if it acted on the tick it was told, it would hold the robot...
        let held = run(&mut monitor(Latency::NONE), 2000, follows_late);
        assert_eq!(
            held.map(|(_, d)| d),
            Some(Detection {
                code: FaultCode::RodStall,
                rod: Some(1)
            })
        );
        // ...with the bus's latency it is following.
        assert_eq!(run(&mut monitor(latency), 2000, follows_late), None);
    }

    /// The bus of the end-to-end tests as the hardware file gives it: a 45 ms cycle and a
    /// 3-cycle (135 ms) stale budget.
    fn tests_bus() -> Latency {
        Latency::of_bus(CYCLE_MS, 3)
    }

    /// Ticks of `ms` at [`RATE_HZ`].
    fn ticks(ms: f64) -> usize {
        (ms / 1000.0 * RATE_HZ).round() as usize
    }

    #[test]
    fn the_stall_window_on_a_bus_is_lengthened_by_the_stale_budget_and_unchanged_when_simulated() {
        let window_ms = crate::units::file_ms(RobotParams::shipped().faults.stall_window_s);
        assert_eq!(monitor(Latency::NONE).stall_window, ticks(window_ms));
        assert_eq!(monitor(Latency::NONE).stall_lag, 0);
        let bus = monitor(tests_bus());
        assert_eq!(bus.stall_window, ticks(window_ms + 135.0));
        assert_eq!(bus.stall_lag, 135);
        // Nothing grows in a tick: the ring is sized for the window and its lag up front.
        assert_eq!(bus.ring.len(), bus.stall_window + bus.stall_lag + 1);
    }

    #[test]
    fn a_reading_frozen_for_the_stale_budget_then_moving_on_is_no_stall() {
        let lag = ticks(135.0);
        let frozen = ticks(135.0);
        // Well into the motion (the ring full), the drive's answers are late for the whole
        // budget: the loop keeps its last valid reading, then a fresh one shows where the rod
        // got to meanwhile (it followed its command all along, a round trip late).
        let from = 1000;
        let late_answers = move |told: &dyn Fn(usize) -> f64, k: usize| {
            if (from..from + frozen).contains(&k) {
                told(from - lag)
            } else {
                told(k - lag.min(k))
            }
        };
        // A window of only `faults.stall_window_ms` falls wholly inside the frozen run and sees no
        // motion...
        let short = run(
            &mut monitor(Latency::of_cycle_ms(CYCLE_MS)),
            2000,
            late_answers,
        );
        let (at, d) = short.expect("a window inside the frozen run reads as a stall");
        assert_eq!(d.code, FaultCode::RodStall);
        assert!((from..from + frozen).contains(&at), "{at}");
        // ...the bus's window always keeps `faults.stall_window_ms` of the move in view.
        assert_eq!(run(&mut monitor(tests_bus()), 2000, late_answers), None);
    }

    #[test]
    fn a_stalled_rod_on_a_bus_is_still_seen_a_round_trip_later() {
        let faults = RobotParams::shipped().faults;
        let window = ticks(crate::units::file_ms(faults.stall_window_s));
        let bus_window = ticks(crate::units::file_ms(faults.stall_window_s) + 135.0);
        let lag = ticks(135.0);
        // Stuck from the start of the motion: seen once the ring is full, the window and the
        // round trip after the motion began.
        let stuck = |told: &dyn Fn(usize) -> f64, _k: usize| told(0);
        let (at_once, _) = run(&mut monitor(Latency::NONE), 2000, stuck).expect("a stall");
        let (late, d) = run(&mut monitor(tests_bus()), 2000, stuck).expect("a stall on the bus");
        assert_eq!(d.code, FaultCode::RodStall);
        assert_eq!(d.rod, Some(1));
        assert_eq!(at_once, window);
        assert_eq!(late, bus_window + lag);
        // Stuck in mid-motion (its reading stays where the rod stopped): seen once the part of
        // the window before the stall is less than the follow ratio of it, within the window
        // (100 ms simulated, 235 ms on the bus) of the stall.
        let stop = 1000;
        let stops = move |told: &dyn Fn(usize) -> f64, k: usize| told(k.min(stop) - lag.min(k));
        let (at, d) = run(&mut monitor(tests_bus()), 3000, stops).expect("a stall mid-motion");
        assert_eq!(d.rod, Some(1));
        let after = at - stop;
        let expected = ((1.0 - faults.stall_follow_ratio) * bus_window as f64).round() as usize;
        assert!(
            after.abs_diff(expected) <= 1,
            "{after} ticks, {expected} expected"
        );
        assert!(after <= bus_window, "{after} ticks");
        let simulated = |told: &dyn Fn(usize) -> f64, k: usize| told(k.min(stop));
        let (at, _) = run(&mut monitor(Latency::NONE), 3000, simulated).expect("a stall");
        let expected = ((1.0 - faults.stall_follow_ratio) * window as f64).round() as usize;
        assert!((at - stop).abs_diff(expected) <= 1, "{} ticks", at - stop);
    }
}
