//! The robot's devices behind traits, in the manner of ros2_control: each device kind has a
//! lifecycle (configure → inactive, activate → active, deactivate → inactive) and, while active,
//! `read` (sensors into a [`SensorFrame`]) and `write` (an [`ActuatorFrame`] out). A backend
//! provides one implementation of each; configuration picks the backend. The simulated backend
//! ([`sim`]) implements the same traits as real drivers will.
//!
//! Readings carry what real drivers give: an encoder that stops answering reads `None`, a tactile
//! array that stops sending frames gives no new frame. Nothing tells the controller that a fault
//! happened; it has to see it in the signals.
//!
//! Device I/O can fail: every `read` and `write` returns a [`DeviceError`] when the device timed
//! out, reported a fault of its own, is disconnected, or has only a stale sample to give. A device
//! whose I/O fails is *failed* (ros2_control's `on_error`): [`Hardware`] calls
//! [`Lifecycle::on_error`] once, puts the error in the frame's [`SensorFrame::devices`] for the
//! fault monitor, and from then on hands the loop no reading of that device (never the last good
//! value). The way back is [`Lifecycle::reset`] (reconnect, CiA 402 fault reset), which
//! [`Hardware::write`] tries only while the controller holds the robot with its brakes on; a
//! device is healthy again once a read and a write succeed after that.

pub mod cia402;
pub mod file;
pub mod sim;
pub mod world;

use crate::config::{Backend, MechanismParams, RobotParams};
use crate::mechanism::LEGS;
use crate::tactile::PressureMap;

/// Where a device is in its lifecycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LifecycleState {
    /// Created, not yet configured.
    Unconfigured,
    /// Configured, not driving anything.
    Inactive,
    /// Reading and writing.
    Active,
}

/// Why a device refused a lifecycle step.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum HardwareError {
    /// The step is not allowed from the device's current state.
    #[error("{device}: cannot {action} while {state:?}")]
    InvalidTransition {
        /// The device.
        device: &'static str,
        /// The step asked for.
        action: &'static str,
        /// Its state.
        state: LifecycleState,
    },
    /// The device did not come up.
    #[error("{device}: {reason}")]
    Unavailable {
        /// The device.
        device: &'static str,
        /// Why.
        reason: String,
    },
}

/// Why a device's read or write failed. Small and `Copy`: the loop carries it without allocating.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum DeviceError {
    /// The device (drive `drive` of it, 1-based) did not answer within its timeout.
    #[error("drive {drive}: no answer within {timeout_ms} ms")]
    Timeout {
        /// The drive within the device (rod 1–4; 1 for a single-drive device).
        drive: u8,
        /// The timeout it missed, ms.
        timeout_ms: u32,
    },
    /// The device answered, reporting a fault of its own (a CiA 402 drive's error code, 0x603F).
    #[error("drive {drive}: reports fault 0x{code:04x}")]
    Fault {
        /// The drive within the device.
        drive: u8,
        /// The device's own fault code.
        code: u16,
    },
    /// The link to the device is down (connection refused or dropped, serial port gone).
    #[error("drive {drive}: disconnected")]
    Disconnected {
        /// The drive within the device.
        drive: u8,
    },
    /// The drive reports a following error (CiA 402 statusword bit 13): powered and enabled, but
    /// its position has not followed its own demand (a stall, a jam, a broken coupling).
    #[error("drive {drive}: following error (its position does not follow its demand)")]
    FollowingError {
        /// The drive within the device.
        drive: u8,
    },
    /// The newest sample is older than its budget.
    #[error("drive {drive}: newest sample is {age_ms} ms old")]
    Stale {
        /// The drive within the device.
        drive: u8,
        /// The sample's age, ms.
        age_ms: u32,
    },
}

impl DeviceError {
    /// The drive within the device the error belongs to (1-based).
    pub fn drive(self) -> u8 {
        match self {
            Self::Timeout { drive, .. }
            | Self::Fault { drive, .. }
            | Self::Disconnected { drive }
            | Self::FollowingError { drive }
            | Self::Stale { drive, .. } => drive,
        }
    }
}

/// The devices of a [`Hardware`], in [`SensorFrame::devices`] order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DeviceId {
    /// Emergency stop and brakes.
    Safety,
    /// The four spreader rods.
    Rods,
    /// The linear slide.
    Slide,
    /// The lifting device.
    Lift,
    /// The slewing device.
    Slewing,
    /// The chassis.
    Chassis,
    /// Vision.
    Vision,
    /// The tactile array.
    Tactile,
}

/// How many devices a [`Hardware`] has.
pub const DEVICES: usize = 8;

impl DeviceId {
    /// Every device, in [`SensorFrame::devices`] order.
    pub const ALL: [DeviceId; DEVICES] = [
        Self::Safety,
        Self::Rods,
        Self::Slide,
        Self::Lift,
        Self::Slewing,
        Self::Chassis,
        Self::Vision,
        Self::Tactile,
    ];

    /// Its name, as in the hardware file and messages.
    pub fn name(self) -> &'static str {
        match self {
            Self::Safety => "safety",
            Self::Rods => "rods",
            Self::Slide => "slide",
            Self::Lift => "lift",
            Self::Slewing => "slewing",
            Self::Chassis => "chassis",
            Self::Vision => "vision",
            Self::Tactile => "tactile",
        }
    }

    /// Its index in [`SensorFrame::devices`].
    pub fn index(self) -> usize {
        self as usize
    }
}

/// The lifecycle every device has.
pub trait Lifecycle {
    /// The device's name, for messages.
    fn name(&self) -> &'static str;
    /// Its lifecycle state.
    fn state(&self) -> LifecycleState;
    /// Unconfigured → inactive: open the device, load its settings.
    fn configure(&mut self) -> Result<(), HardwareError>;
    /// Inactive → active: start reading and accepting commands.
    fn activate(&mut self) -> Result<(), HardwareError>;
    /// Active → inactive: stop accepting commands (the device holds where it is).
    fn deactivate(&mut self) -> Result<(), HardwareError>;
    /// Told once when a read or write of the device failed (ros2_control's `on_error`): a driver
    /// commands its axes to stop as far as it still can. The default does nothing.
    fn on_error(&mut self, _error: &DeviceError) {}
    /// The way back from a failure: reconnect, clear a latched drive fault (CiA 402 fault reset).
    /// Called only while the robot holds with its brakes on. The default does nothing (a device
    /// that cannot latch a fault is back as soon as its I/O succeeds).
    fn reset(&mut self) -> Result<(), HardwareError> {
        Ok(())
    }
}

/// One rod's reading.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RodReading {
    /// Encoder length, m; `None` when the encoder gave no valid reading.
    pub length_m: Option<f64>,
    /// Axial force, N, positive when pushing.
    pub force_n: f64,
}

/// One rod's command: where to be and how fast it is going there (feed-forward).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RodCommand {
    /// Target length, m.
    pub length_m: f64,
    /// Target speed, m/s.
    pub speed_m_s: f64,
}

/// A positioned axis's reading (slide, lift, slewing). As in ros2_control, one type serves the
/// linear and the rotary axes and its values are in the SI unit of the axis's kind: metres for the
/// slide and the lift, radians for slewing (the frame's field says which axis it is).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AxisReading {
    /// Position in the axis's SI unit (m for the slide and the lift, rad for slewing); `None`
    /// without a valid encoder reading.
    pub position_si: Option<f64>,
}

/// A positioned axis's command, in the SI unit of the axis's kind (see [`AxisReading`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AxisCommand {
    /// Target position: m for the slide and the lift, rad for slewing.
    pub position_si: f64,
    /// Target velocity: m/s for the slide and the lift, rad/s for slewing.
    pub velocity_si: f64,
}

/// The chassis's reading.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ChassisReading {
    /// Odometry along the transfer line, m; `None` without a valid reading.
    pub position_m: Option<f64>,
    /// Speed, m/s.
    pub speed_m_s: f64,
    /// Range to the nearest obstacle ahead, m.
    pub obstacle_distance_m: f64,
}

/// The chassis's command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ChassisCommand {
    /// Follow a position and speed.
    Track {
        /// Target position, m.
        position_m: f64,
        /// Target speed, m/s.
        speed_m_s: f64,
    },
    /// Come to a stop at this deceleration and hold.
    Stop {
        /// Deceleration, m/s².
        decel_m_s2: f64,
    },
}

impl Default for ChassisCommand {
    fn default() -> Self {
        Self::Stop { decel_m_s2: 0.0 }
    }
}

/// What binocular vision reports.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct VisionReading {
    /// Whether it is tracking (has a fresh view of the person and the surfaces).
    pub tracking: bool,
    /// Distance from the sling to the person or the target surface along the line, m.
    pub target_distance_m: Option<f64>,
    /// Seat height of the surface in view, m.
    pub surface_height_m: Option<f64>,
}

/// What vision should look for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum VisionTarget {
    /// The seated person (approach, lift).
    #[default]
    Person,
    /// The destination surface (transport, lower).
    Surface,
}

/// What the safety I/O reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SafetyReading {
    /// The emergency-stop input is pressed (latched until released by hand).
    pub estop_pressed: bool,
    /// The brakes are engaged.
    pub brakes_engaged: bool,
}

/// The four spreader rods.
pub trait SpreaderRods: Lifecycle {
    /// Reads the encoders and force sensors at time `t_s`.
    fn read(&mut self, t_s: f64) -> Result<[RodReading; LEGS], DeviceError>;
    /// Commands the rods.
    fn write(&mut self, t_s: f64, command: &[RodCommand; LEGS]) -> Result<(), DeviceError>;
}

/// A linear axis (the slide, the lifting device) or the slewing device.
pub trait PositionedAxis: Lifecycle {
    /// Reads the encoder.
    fn read(&mut self, t_s: f64) -> Result<AxisReading, DeviceError>;
    /// Commands the axis.
    fn write(&mut self, t_s: f64, command: &AxisCommand) -> Result<(), DeviceError>;
}

/// The mobile chassis.
pub trait Chassis: Lifecycle {
    /// Reads odometry and the obstacle range.
    fn read(&mut self, t_s: f64) -> Result<ChassisReading, DeviceError>;
    /// Commands the chassis.
    fn write(&mut self, t_s: f64, command: &ChassisCommand) -> Result<(), DeviceError>;
}

/// Binocular vision.
pub trait Vision: Lifecycle {
    /// Reads the latest detection.
    fn read(&mut self, t_s: f64) -> Result<VisionReading, DeviceError>;
    /// Chooses what to track.
    fn write(&mut self, t_s: f64, target: VisionTarget) -> Result<(), DeviceError>;
}

/// The back tactile-pressure array.
pub trait TactileArray: Lifecycle {
    /// Copies a new frame into `map` and returns its sequence number, or `None` if no new frame
    /// arrived since the last read.
    fn read(&mut self, t_s: f64, map: &mut PressureMap) -> Result<Option<u64>, DeviceError>;
    /// Zeroes the taxels' offsets (only with nobody in the sling).
    fn write(&mut self, t_s: f64, tare: bool) -> Result<(), DeviceError>;
}

/// The emergency-stop input and the brakes.
pub trait SafetyIo: Lifecycle {
    /// Reads the emergency-stop input and the brakes' state.
    fn read(&mut self, t_s: f64) -> Result<SafetyReading, DeviceError>;
    /// Engages (true) or releases (false) every axis's brake.
    fn write(&mut self, t_s: f64, brakes: bool) -> Result<(), DeviceError>;
}

/// Everything the controller reads in one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorFrame {
    /// The tick's time, s.
    pub t_s: f64,
    /// Rods 1–4.
    pub rods: [RodReading; LEGS],
    /// Linear slide.
    pub slide: AxisReading,
    /// Lifting device.
    pub lift: AxisReading,
    /// Slewing device.
    pub slewing: AxisReading,
    /// Chassis.
    pub chassis: ChassisReading,
    /// Vision.
    pub vision: VisionReading,
    /// Sequence number of a tactile frame that arrived this tick, if one did.
    pub tactile_frame: Option<u64>,
    /// The latest tactile frame.
    pub pressure: PressureMap,
    /// Safety I/O.
    pub safety: SafetyReading,
    /// Each device's failure, by [`DeviceId::index`]: `Some` while it is failed (its reading in
    /// this frame is then empty, never the last good value).
    pub devices: [Option<DeviceError>; DEVICES],
}

impl SensorFrame {
    /// An empty frame for a tactile array of this size.
    pub fn new(rows: usize, cols: usize) -> Self {
        Self {
            t_s: 0.0,
            rods: [RodReading::default(); LEGS],
            slide: AxisReading::default(),
            lift: AxisReading::default(),
            slewing: AxisReading::default(),
            chassis: ChassisReading::default(),
            vision: VisionReading::default(),
            tactile_frame: None,
            pressure: PressureMap::zeros(rows, cols),
            safety: SafetyReading::default(),
            devices: [None; DEVICES],
        }
    }
}

/// Everything the controller commands in one tick.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ActuatorFrame {
    /// Rods 1–4.
    pub rods: [RodCommand; LEGS],
    /// Linear slide.
    pub slide: AxisCommand,
    /// Lifting device.
    pub lift: AxisCommand,
    /// Slewing device.
    pub slewing: AxisCommand,
    /// Chassis.
    pub chassis: ChassisCommand,
    /// Brakes engaged.
    pub brakes: bool,
    /// What vision tracks.
    pub vision: VisionTarget,
}

/// One backend's devices, driven together.
pub struct Hardware {
    /// The spreader rods.
    pub rods: Box<dyn SpreaderRods + Send>,
    /// The linear slide.
    pub slide: Box<dyn PositionedAxis + Send>,
    /// The lifting device.
    pub lift: Box<dyn PositionedAxis + Send>,
    /// The slewing device.
    pub slewing: Box<dyn PositionedAxis + Send>,
    /// The chassis.
    pub chassis: Box<dyn Chassis + Send>,
    /// Vision.
    pub vision: Box<dyn Vision + Send>,
    /// The tactile array.
    pub tactile: Box<dyn TactileArray + Send>,
    /// Emergency stop and brakes.
    pub safety: Box<dyn SafetyIo + Send>,
    /// Each device's failure, by [`DeviceId::index`] (see the module's notes).
    pub health: DeviceHealth,
}

/// Which devices are failed, and which of those have answered since (they are healthy again once
/// a reset has been tried and their I/O succeeds).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DeviceHealth {
    failed: [Option<DeviceError>; DEVICES],
    /// A reset was tried since the failure.
    reset_tried: [bool; DEVICES],
    /// The device's I/O failed this tick.
    failed_now: [bool; DEVICES],
}

impl DeviceHealth {
    /// The device's failure, if it is failed.
    pub fn failure(&self, device: DeviceId) -> Option<DeviceError> {
        self.failed[device.index()]
    }

    /// Records the outcome of one read or write; returns the error if it newly failed the device
    /// (so that `on_error` is called once per failure).
    fn note<T>(
        &mut self,
        device: DeviceId,
        result: &Result<T, DeviceError>,
    ) -> Option<DeviceError> {
        let i = device.index();
        match result {
            Ok(_) => None,
            Err(e) => {
                let newly = self.failed[i].is_none();
                self.failed[i] = Some(*e);
                self.failed_now[i] = true;
                self.reset_tried[i] = false;
                newly.then_some(*e)
            }
        }
    }
}

impl Hardware {
    fn devices(&mut self) -> [&mut dyn Lifecycle; 8] {
        [
            self.safety.as_mut(),
            self.rods.as_mut(),
            self.slide.as_mut(),
            self.lift.as_mut(),
            self.slewing.as_mut(),
            self.chassis.as_mut(),
            self.vision.as_mut(),
            self.tactile.as_mut(),
        ]
    }

    /// Configures then activates every device, safety I/O first.
    pub fn bring_up(&mut self) -> Result<(), HardwareError> {
        for d in self.devices() {
            d.configure()?;
        }
        for d in self.devices() {
            d.activate()?;
        }
        Ok(())
    }

    /// Deactivates every device, safety I/O last.
    pub fn shut_down(&mut self) -> Result<(), HardwareError> {
        let mut devices = self.devices();
        devices.reverse();
        for d in devices {
            if d.state() == LifecycleState::Active {
                d.deactivate()?;
            }
        }
        Ok(())
    }

    /// Reads every device into `frame`. A device whose read fails gives an empty reading (an
    /// unanswered emergency-stop input reads as pressed) and its error in `frame.devices`.
    pub fn read(&mut self, t_s: f64, frame: &mut SensorFrame) {
        frame.t_s = t_s;
        let h = &mut self.health;
        h.failed_now = [false; DEVICES];
        let r = self.safety.read(t_s);
        if let Some(e) = h.note(DeviceId::Safety, &r) {
            self.safety.on_error(&e);
        }
        frame.safety = r.unwrap_or(SafetyReading {
            estop_pressed: true,
            brakes_engaged: true,
        });
        let r = self.rods.read(t_s);
        if let Some(e) = h.note(DeviceId::Rods, &r) {
            self.rods.on_error(&e);
        }
        frame.rods = r.unwrap_or_default();
        for (id, axis, reading) in [
            (DeviceId::Slide, &mut self.slide, &mut frame.slide),
            (DeviceId::Lift, &mut self.lift, &mut frame.lift),
            (DeviceId::Slewing, &mut self.slewing, &mut frame.slewing),
        ] {
            let r = axis.read(t_s);
            if let Some(e) = h.note(id, &r) {
                axis.on_error(&e);
            }
            *reading = r.unwrap_or_default();
        }
        let r = self.chassis.read(t_s);
        if let Some(e) = h.note(DeviceId::Chassis, &r) {
            self.chassis.on_error(&e);
        }
        frame.chassis = r.unwrap_or_default();
        let r = self.vision.read(t_s);
        if let Some(e) = h.note(DeviceId::Vision, &r) {
            self.vision.on_error(&e);
        }
        frame.vision = r.unwrap_or_default();
        let r = self.tactile.read(t_s, &mut frame.pressure);
        if let Some(e) = h.note(DeviceId::Tactile, &r) {
            self.tactile.on_error(&e);
        }
        frame.tactile_frame = r.unwrap_or(None);
        self.settle();
        frame.devices = self.health.failed;
    }

    /// A failed device whose reset was tried and whose I/O succeeded this tick is healthy again.
    fn settle(&mut self) {
        let h = &mut self.health;
        for i in 0..DEVICES {
            if h.failed[i].is_some() && h.reset_tried[i] && !h.failed_now[i] {
                h.failed[i] = None;
                h.reset_tried[i] = false;
            }
        }
    }

    /// Writes a command frame to every device. While `out.brakes` is on (the controller holds), a
    /// failed device's [`Lifecycle::reset`] is tried: the way back from a failure is taken only
    /// with the robot held, and motion resumes only on a person's command to the controller.
    pub fn write(&mut self, t_s: f64, out: &ActuatorFrame) {
        let h = &mut self.health;
        macro_rules! put {
            ($id:expr, $dev:expr, $call:expr) => {{
                let r = $call;
                if let Some(e) = h.note($id, &r) {
                    $dev.on_error(&e);
                }
            }};
        }
        put!(
            DeviceId::Safety,
            self.safety,
            self.safety.write(t_s, out.brakes)
        );
        put!(DeviceId::Rods, self.rods, self.rods.write(t_s, &out.rods));
        put!(
            DeviceId::Slide,
            self.slide,
            self.slide.write(t_s, &out.slide)
        );
        put!(DeviceId::Lift, self.lift, self.lift.write(t_s, &out.lift));
        put!(
            DeviceId::Slewing,
            self.slewing,
            self.slewing.write(t_s, &out.slewing)
        );
        put!(
            DeviceId::Chassis,
            self.chassis,
            self.chassis.write(t_s, &out.chassis)
        );
        put!(
            DeviceId::Vision,
            self.vision,
            self.vision.write(t_s, out.vision)
        );
        if out.brakes {
            for id in DeviceId::ALL {
                let i = id.index();
                if h.failed[i].is_some() && !h.reset_tried[i] {
                    let device: &mut dyn Lifecycle = match id {
                        DeviceId::Safety => self.safety.as_mut(),
                        DeviceId::Rods => self.rods.as_mut(),
                        DeviceId::Slide => self.slide.as_mut(),
                        DeviceId::Lift => self.lift.as_mut(),
                        DeviceId::Slewing => self.slewing.as_mut(),
                        DeviceId::Chassis => self.chassis.as_mut(),
                        DeviceId::Vision => self.vision.as_mut(),
                        DeviceId::Tactile => self.tactile.as_mut(),
                    };
                    // A refused reset leaves it failed; it is tried again on the next held tick.
                    h.reset_tried[i] = device.reset().is_ok();
                }
            }
        }
    }
}

/// Builds the backend the robot file's `[hardware] backend` names, with a handle on the simulated
/// world when the backend is the simulated one.
pub fn build(
    mechanism: &MechanismParams,
    robot: &RobotParams,
    seed: u64,
) -> (Hardware, Option<sim::SimHandle>) {
    match robot.hardware.backend {
        Backend::Simulated => {
            let (hardware, handle) = sim::simulated_backend(mechanism.clone(), robot.clone(), seed);
            (hardware, Some(handle))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::sim::{FaultKind, InjectedFault, SIM_DRIVE_FAULT_CODE, simulated_backend};
    use super::*;

    fn step(hw: &mut Hardware, frame: &mut SensorFrame, out: &ActuatorFrame, k: &mut u32) {
        *k += 1;
        let t = f64::from(*k) * 0.001;
        hw.read(t, frame);
        hw.write(t, out);
    }

    #[test]
    fn a_failed_device_reads_empty_is_named_in_the_frame_and_comes_back_only_through_a_held_reset()
    {
        let (mut hw, sim) =
            simulated_backend(MechanismParams::shipped(), RobotParams::shipped(), 1);
        hw.bring_up().unwrap();
        let mut frame = SensorFrame::new(16, 10);
        let mut k = 0;
        let moving = ActuatorFrame {
            brakes: false,
            ..ActuatorFrame::default()
        };
        step(&mut hw, &mut frame, &moving, &mut k);
        assert!(frame.rods.iter().all(|r| r.length_m.is_some()));
        assert_eq!(frame.devices, [None; DEVICES]);

        sim.inject(InjectedFault {
            kind: FaultKind::DeviceFault,
            rod: Some(3),
            at_s: 0.0,
        });
        step(&mut hw, &mut frame, &moving, &mut k);
        let expected = DeviceError::Fault {
            drive: 3,
            code: SIM_DRIVE_FAULT_CODE,
        };
        assert_eq!(frame.devices[DeviceId::Rods.index()], Some(expected));
        // Never the last good value: the rods read nothing.
        assert!(frame.rods.iter().all(|r| r.length_m.is_none()));
        assert_eq!(hw.health.failure(DeviceId::Rods), Some(expected));
        // Only the rods failed.
        assert_eq!(frame.devices.iter().flatten().count(), 1);

        // The device answers again, but with the robot moving nobody reset it: still failed.
        sim.clear_faults();
        for _ in 0..5 {
            step(&mut hw, &mut frame, &moving, &mut k);
        }
        assert_eq!(frame.devices[DeviceId::Rods.index()], Some(expected));
        // Held, the reset is tried, and the next good read makes it healthy.
        let held = ActuatorFrame {
            brakes: true,
            ..ActuatorFrame::default()
        };
        step(&mut hw, &mut frame, &held, &mut k);
        step(&mut hw, &mut frame, &held, &mut k);
        assert_eq!(frame.devices, [None; DEVICES]);
        assert!(frame.rods.iter().all(|r| r.length_m.is_some()));
    }

    #[test]
    fn a_device_that_keeps_failing_stays_failed_while_held() {
        let (mut hw, sim) =
            simulated_backend(MechanismParams::shipped(), RobotParams::shipped(), 1);
        hw.bring_up().unwrap();
        let mut frame = SensorFrame::new(16, 10);
        let held = ActuatorFrame {
            brakes: true,
            ..ActuatorFrame::default()
        };
        let mut k = 0;
        sim.inject(InjectedFault {
            kind: FaultKind::DeviceTimeout,
            rod: Some(1),
            at_s: 0.0,
        });
        for _ in 0..10 {
            step(&mut hw, &mut frame, &held, &mut k);
            assert!(matches!(
                frame.devices[DeviceId::Rods.index()],
                Some(DeviceError::Timeout { drive: 1, .. })
            ));
        }
    }
}
