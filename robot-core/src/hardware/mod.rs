//! The robot's devices behind traits, in the manner of ros2_control: each device kind has a
//! lifecycle (configure → inactive, activate → active, deactivate → inactive) and, while active,
//! `read` (sensors into a [`SensorFrame`]) and `write` (an [`ActuatorFrame`] out). A backend
//! provides one implementation of each; configuration picks the backend. The simulated backend
//! ([`sim`]) implements the same traits as real drivers will.
//!
//! Readings carry what real drivers give: an encoder that stops answering reads `None`, a tactile
//! array that stops sending frames gives no new frame. Nothing tells the controller that a fault
//! happened; it has to see it in the signals.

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

/// A positioned axis's reading (slide, lift, slewing).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AxisReading {
    /// Position (m, or rad for slewing); `None` without a valid encoder reading.
    pub position: Option<f64>,
}

/// A positioned axis's command.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AxisCommand {
    /// Target position (m, or rad).
    pub position: f64,
    /// Target velocity (m/s, or rad/s).
    pub velocity: f64,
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
    fn read(&mut self, t_s: f64) -> [RodReading; LEGS];
    /// Commands the rods.
    fn write(&mut self, t_s: f64, command: &[RodCommand; LEGS]);
}

/// A linear axis (the slide, the lifting device) or the slewing device.
pub trait PositionedAxis: Lifecycle {
    /// Reads the encoder.
    fn read(&mut self, t_s: f64) -> AxisReading;
    /// Commands the axis.
    fn write(&mut self, t_s: f64, command: &AxisCommand);
}

/// The mobile chassis.
pub trait Chassis: Lifecycle {
    /// Reads odometry and the obstacle range.
    fn read(&mut self, t_s: f64) -> ChassisReading;
    /// Commands the chassis.
    fn write(&mut self, t_s: f64, command: &ChassisCommand);
}

/// Binocular vision.
pub trait Vision: Lifecycle {
    /// Reads the latest detection.
    fn read(&mut self, t_s: f64) -> VisionReading;
    /// Chooses what to track.
    fn write(&mut self, t_s: f64, target: VisionTarget);
}

/// The back tactile-pressure array.
pub trait TactileArray: Lifecycle {
    /// Copies a new frame into `map` and returns its sequence number, or `None` if no new frame
    /// arrived since the last read.
    fn read(&mut self, t_s: f64, map: &mut PressureMap) -> Option<u64>;
    /// Zeroes the taxels' offsets (only with nobody in the sling).
    fn write(&mut self, t_s: f64, tare: bool);
}

/// The emergency-stop input and the brakes.
pub trait SafetyIo: Lifecycle {
    /// Reads the emergency-stop input and the brakes' state.
    fn read(&mut self, t_s: f64) -> SafetyReading;
    /// Engages (true) or releases (false) every axis's brake.
    fn write(&mut self, t_s: f64, brakes: bool);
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

    /// Reads every device into `frame`.
    pub fn read(&mut self, t_s: f64, frame: &mut SensorFrame) {
        frame.t_s = t_s;
        frame.safety = self.safety.read(t_s);
        frame.rods = self.rods.read(t_s);
        frame.slide = self.slide.read(t_s);
        frame.lift = self.lift.read(t_s);
        frame.slewing = self.slewing.read(t_s);
        frame.chassis = self.chassis.read(t_s);
        frame.vision = self.vision.read(t_s);
        frame.tactile_frame = self.tactile.read(t_s, &mut frame.pressure);
    }

    /// Writes a command frame to every device.
    pub fn write(&mut self, t_s: f64, out: &ActuatorFrame) {
        self.safety.write(t_s, out.brakes);
        self.rods.write(t_s, &out.rods);
        self.slide.write(t_s, &out.slide);
        self.lift.write(t_s, &out.lift);
        self.slewing.write(t_s, &out.slewing);
        self.chassis.write(t_s, &out.chassis);
        self.vision.write(t_s, out.vision);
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
