//! The simulated backend: a small physical world (servo axes, the spreader's true pose and rod
//! forces from the dynamics model, the person and the surfaces, the back-pressure array) behind
//! the same device traits a real robot's drivers implement. Deterministic for a seed.
//!
//! The world has its own truth ([`super::world`]): the person may differ from the record the
//! plan was made for (weight, sling contact height, centre of mass), their weight passes to the
//! sling by the world's own sling model, and the rod forces include the base's motion (the lift,
//! slide, chassis and slewing accelerations and the transport vibration).
//!
//! Physics advances when the first device is read at a new time, with the commands written at the
//! previous tick (a zero-order hold). Faults are injected at a time and change what the devices
//! do or report, never what the controller is told: a stalled rod stops following its command,
//! a dropped encoder reads `None`, an overload raises the measured force, and so on.

use super::world::{self, PersonDraw, Sling};
use super::{
    AxisCommand, AxisReading, Chassis, ChassisCommand, ChassisReading, DeviceError, Hardware,
    HardwareError, Lifecycle, LifecycleState, PositionedAxis, RodCommand, RodReading, SafetyIo,
    SafetyReading, SpreaderRods, TactileArray, Vision, VisionReading, VisionTarget,
};
use crate::config::{MechanismParams, RobotParams};
use crate::mechanism::{BaseMotion, GRAVITY_M_S2, LEGS, Mechanism, MotionState, Payload, Pose};
use crate::plan::{Patient, Plan, Planner, RobotAxes, RobotAxisSpeeds, Surface};
use crate::rng::Rng;
use crate::tactile::{Contact, PressureMap, TactileModel};
use nalgebra::Vector4;
use std::sync::{Arc, Mutex, MutexGuard};

/// Position feedback gain of the simulated servos, 1/s (ours).
const SERVO_GAIN_PER_S: f64 = 30.0;
/// How far along the line the sling may be from a seat and still be over it, m (ours).
const OVER_SEAT_TOLERANCE_M: f64 = 0.15;

/// The fault kinds the simulated backend can inject.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FaultKind {
    /// A rod stops moving (motor or gearbox seized).
    RodStall,
    /// A rod is loaded beyond its rating (something presses on the sling).
    Overload,
    /// A rod's encoder stops giving valid readings.
    EncoderDropout,
    /// The tactile array stops sending frames.
    PressureDropout,
    /// Vision loses track of the person and the surfaces.
    VisionLost,
    /// Something is in the chassis's way.
    Obstacle,
    /// Someone presses the emergency-stop button.
    EmergencyStop,
    /// A rod's drive stops answering (its I/O times out).
    DeviceTimeout,
    /// A rod's drive reports a drive fault.
    DeviceFault,
    /// A rod's drive is disconnected.
    DeviceDisconnected,
    /// A rod's drive gives only stale samples.
    DeviceStale,
}

/// The drive fault code a simulated drive fault reports (CiA 402 error code 0x2310, continuous
/// over-current).
pub const SIM_DRIVE_FAULT_CODE: u16 = 0x2310;
/// The timeout a simulated drive timeout reports, ms (ours: the bus's default, docs/HARDWARE.md).
const SIM_DEVICE_TIMEOUT_MS: u32 = 20;
/// The age a simulated stale sample reports, ms (ours).
const SIM_STALE_AGE_MS: u32 = 100;

impl FaultKind {
    /// All kinds.
    pub const ALL: [FaultKind; 11] = [
        Self::RodStall,
        Self::Overload,
        Self::EncoderDropout,
        Self::PressureDropout,
        Self::VisionLost,
        Self::Obstacle,
        Self::EmergencyStop,
        Self::DeviceTimeout,
        Self::DeviceFault,
        Self::DeviceDisconnected,
        Self::DeviceStale,
    ];

    /// The name used in fault specs (`rod-stall:2@10`).
    pub fn spec_name(self) -> &'static str {
        match self {
            Self::RodStall => "rod-stall",
            Self::Overload => "overload",
            Self::EncoderDropout => "encoder-dropout",
            Self::PressureDropout => "pressure-dropout",
            Self::VisionLost => "vision-lost",
            Self::Obstacle => "obstacle",
            Self::EmergencyStop => "estop",
            Self::DeviceTimeout => "device-timeout",
            Self::DeviceFault => "device-fault",
            Self::DeviceDisconnected => "device-disconnected",
            Self::DeviceStale => "device-stale",
        }
    }

    /// Whether the fault belongs to one rod.
    pub fn needs_rod(self) -> bool {
        matches!(
            self,
            Self::RodStall
                | Self::Overload
                | Self::EncoderDropout
                | Self::DeviceTimeout
                | Self::DeviceFault
                | Self::DeviceDisconnected
                | Self::DeviceStale
        )
    }
}

/// A fault to inject: its kind, its rod (1–4) where it has one, and when.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InjectedFault {
    /// What happens.
    pub kind: FaultKind,
    /// Rod 1–4, for rod faults.
    pub rod: Option<usize>,
    /// When, in simulated seconds.
    pub at_s: f64,
}

impl InjectedFault {
    /// Parses `rod-stall:I@T`, `overload:I@T`, `encoder-dropout:I@T`, `pressure-dropout@T`,
    /// `vision-lost@T`, `obstacle@T`, `estop@T`, or a rod drive's I/O failing: `device-timeout:I@T`,
    /// `device-fault:I@T`, `device-disconnected:I@T`, `device-stale:I@T` (rod I of 1–4, T seconds).
    pub fn parse(spec: &str) -> Result<Self, String> {
        let kinds: Vec<&str> = FaultKind::ALL.iter().map(|k| k.spec_name()).collect();
        let (head, time) = spec.rsplit_once('@').ok_or_else(|| {
            format!("fault `{spec}`: expected KIND[:ROD]@SECONDS, e.g. rod-stall:2@12.5")
        })?;
        let at_s: f64 = time
            .parse()
            .ok()
            .filter(|t: &f64| t.is_finite() && *t >= 0.0)
            .ok_or_else(|| {
                format!("fault `{spec}`: the time `{time}` must be a number of seconds, 0 or more")
            })?;
        let (name, rod) = match head.split_once(':') {
            Some((n, r)) => (n, Some(r)),
            None => (head, None),
        };
        let kind = FaultKind::ALL
            .into_iter()
            .find(|k| k.spec_name() == name)
            .ok_or_else(|| {
                format!(
                    "fault `{spec}`: unknown kind `{name}`; expected one of {}",
                    kinds.join(", ")
                )
            })?;
        let rod = match (kind.needs_rod(), rod) {
            (true, Some(r)) => Some(
                r.parse::<usize>()
                    .ok()
                    .filter(|r| (1..=LEGS).contains(r))
                    .ok_or_else(|| format!("fault `{spec}`: rod `{r}` must be 1 to {LEGS}"))?,
            ),
            (true, None) => {
                return Err(format!(
                    "fault `{spec}`: {name} needs a rod, e.g. {name}:2@{time}"
                ));
            }
            (false, Some(_)) => {
                return Err(format!(
                    "fault `{spec}`: {name} takes no rod; write {name}@{time}"
                ));
            }
            (false, None) => None,
        };
        Ok(Self { kind, rod, at_s })
    }
}

/// A rate- and acceleration-limited position servo.
#[derive(Debug, Clone, Copy)]
struct Servo {
    pos: f64,
    vel: f64,
    acc: f64,
    speed_max: f64,
    accel_max: f64,
    target: f64,
    target_vel: f64,
    /// Decelerate to rest at this rate and stay (chassis stop), instead of tracking.
    stopping: Option<f64>,
    stalled: bool,
    braked: bool,
}

impl Servo {
    fn new(pos: f64, speed_max: f64, accel_max: f64) -> Self {
        Self {
            pos,
            vel: 0.0,
            acc: 0.0,
            speed_max,
            accel_max,
            target: pos,
            target_vel: 0.0,
            stopping: None,
            stalled: false,
            braked: false,
        }
    }

    fn step(&mut self, dt: f64) {
        let before = self.vel;
        if self.stalled {
            self.vel = 0.0;
        } else {
            let (wanted, accel) = match (self.braked, self.stopping) {
                (true, _) => (0.0, self.accel_max),
                (false, Some(decel)) => (0.0, decel),
                (false, None) => (
                    (self.target_vel + SERVO_GAIN_PER_S * (self.target - self.pos))
                        .clamp(-self.speed_max, self.speed_max),
                    self.accel_max,
                ),
            };
            self.vel += (wanted - self.vel).clamp(-accel * dt, accel * dt);
            self.pos += self.vel * dt;
        }
        self.acc = (self.vel - before) / dt;
    }

    fn command(&mut self, position: f64, velocity: f64) {
        self.target = position;
        self.target_vel = velocity;
        self.stopping = None;
    }
}

/// A surface in the simulated room.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimSurface {
    /// Position of its seat along the transfer line, m.
    pub position_m: f64,
    /// Platform height at which the sling would meet the person seated there by the
    /// anthropometric estimate, m (the person's own deviation is [`PersonDraw::contact_offset_m`]).
    pub contact_height_m: f64,
    /// Seat height, m.
    pub seat_height_m: f64,
}

/// Who is in the room and where they sit.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    /// The person as entered (seated on the first surface at the start).
    pub patient: Patient,
    /// How the real person differs from the entry.
    pub person: PersonDraw,
    /// The surfaces: the source first.
    pub surfaces: Vec<SimSurface>,
}

/// The anthropometric contact height of a person on a surface, m: the world's own estimate.
fn nominal_contact_m(planner: &Planner, surface: &Surface, patient: &Patient) -> f64 {
    world::contact_height_m(
        surface.seat_height_m(),
        patient.height_m(),
        planner.robot().planner.sling_height_per_patient_height,
        0.0,
    )
}

impl Scenario {
    /// The scenario a plan expects: the patient exactly as entered on the source, the destination
    /// where planned.
    pub fn from_plan(planner: &Planner, plan: &Plan) -> Self {
        let r = &plan.request;
        let surface = |s: &Surface, position_m: f64| SimSurface {
            position_m,
            contact_height_m: nominal_contact_m(planner, s, &r.patient),
            seat_height_m: s.seat_height_m(),
        };
        Self {
            patient: r.patient,
            person: PersonDraw::as_entered(),
            surfaces: vec![
                surface(&r.source, plan.source_position_m),
                surface(&r.destination, plan.destination_position_m),
            ],
        }
    }

    /// The same room with a person who differs from the entry by `person`.
    pub fn with_person(self, person: PersonDraw) -> Self {
        Self { person, ..self }
    }

    /// The real person's mass, kg.
    pub fn true_mass_kg(&self) -> f64 {
        self.patient.mass_kg() * self.person.weight_factor
    }

    /// Adds a surface (e.g. one brought for a lowering after an abort).
    pub fn add_surface(&mut self, planner: &Planner, surface: &Surface, position_m: f64) {
        self.surfaces.push(SimSurface {
            position_m,
            contact_height_m: nominal_contact_m(planner, surface, &self.patient),
            seat_height_m: surface.seat_height_m(),
        });
    }
}

/// Where the person is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PersonPlace {
    /// Seated on surface i of the scenario.
    Seated(usize),
    /// Carried by the sling.
    InSling,
}

/// The simulated world's true state, for reports and tests (the controller never sees it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Truth {
    /// Simulated time, s.
    pub t_s: f64,
    /// Rod lengths, m.
    pub rod_lengths_m: [f64; LEGS],
    /// Rod speeds, m/s.
    pub rod_speeds_m_s: [f64; LEGS],
    /// Rod forces from the dynamics model, before sensor noise and injected overloads, N.
    pub rod_forces_n: [f64; LEGS],
    /// The spreader's pose.
    pub pose: Pose,
    /// Chassis, slewing, slide and lift positions.
    pub axes: RobotAxes,
    /// Their speeds.
    pub axis_speeds: RobotAxisSpeeds,
    /// Share of the person's weight on the sling.
    pub load_fraction: f64,
    /// Mass the sling carries (the real person's, times the load share), kg.
    pub carried_kg: f64,
    /// The base's motion the rods felt (lift, slide, chassis, vibration, slewing).
    pub base: BaseMotion,
    /// Where the person is (None without a scenario).
    pub person: Option<PersonPlace>,
    /// Whether the sling is fitted.
    pub fitted: bool,
}

/// The simulated world.
#[derive(Debug)]
pub struct SimWorld {
    mechanism: Mechanism,
    planner: Planner,
    robot: RobotParams,
    rng: Rng,
    t_s: f64,
    rods: [Servo; LEGS],
    /// Chassis, slewing, slide, lift.
    axes: [Servo; 4],
    pose: Pose,
    q_prev: Vector4<f64>,
    qd: Vector4<f64>,
    qdd: Vector4<f64>,
    forces_n: [f64; LEGS],
    scheduled: Vec<InjectedFault>,
    stalled: [bool; LEGS],
    overloaded: [bool; LEGS],
    encoder_lost: [bool; LEGS],
    device_error: [Option<DeviceError>; LEGS],
    pressure_lost: bool,
    vision_lost: bool,
    obstacle: bool,
    estop_pressed: bool,
    brakes: bool,
    scenario: Option<Scenario>,
    person: Option<PersonPlace>,
    sling: Option<Sling>,
    load_fraction: f64,
    base: BaseMotion,
    tactile: TactileModel,
    next_frame_s: f64,
    frame_seq: u64,
    frame: PressureMap,
    frame_fresh: bool,
    vibration_phase: f64,
}

const CHASSIS: usize = 0;
const SLEW: usize = 1;
const SLIDE: usize = 2;
const LIFT: usize = 3;

impl SimWorld {
    fn new(mechanism: MechanismParams, robot: RobotParams, seed: u64) -> Self {
        let planner = Planner::new(mechanism.clone(), robot.clone());
        let mechanism = Mechanism::new(mechanism);
        let parked = planner.parked();
        let home = mechanism.home();
        let rods0 = mechanism.rod_lengths_m(&home);
        let l = &mechanism.params().limits;
        let rods = rods0.map(|r| Servo::new(r, l.rod_speed_max_m_s, robot.rods.accel_max_m_s2));
        let a = &robot.axes;
        let axes = [
            Servo::new(
                parked[crate::plan::CHASSIS],
                robot.chassis.transport_speed_max_m_s,
                a.chassis_accel_max_m_s2,
            ),
            Servo::new(
                parked[crate::plan::SLEW],
                robot.slewing.speed_max_rad_s,
                a.slewing_accel_max_rad_s2,
            ),
            Servo::new(
                parked[crate::plan::SLIDE],
                robot.slide.speed_max_m_s,
                a.slide_accel_max_m_s2,
            ),
            Servo::new(
                parked[crate::plan::LIFT],
                robot.lift.speed_max_m_s,
                a.lift_accel_max_m_s2,
            ),
        ];
        let tactile = TactileModel::new(&robot.tactile, robot.planner.transport_body_angle_rad);
        let (rows, cols) = tactile.size();
        let mut world = Self {
            planner,
            rng: Rng::new(seed),
            t_s: 0.0,
            rods,
            axes,
            pose: home,
            q_prev: home.q(),
            qd: Vector4::zeros(),
            qdd: Vector4::zeros(),
            forces_n: [0.0; LEGS],
            scheduled: Vec::new(),
            stalled: [false; LEGS],
            overloaded: [false; LEGS],
            encoder_lost: [false; LEGS],
            device_error: [None; LEGS],
            pressure_lost: false,
            vision_lost: false,
            obstacle: false,
            estop_pressed: false,
            brakes: false,
            scenario: None,
            person: None,
            sling: None,
            load_fraction: 0.0,
            base: BaseMotion::still(),
            tactile,
            next_frame_s: 0.0,
            frame_seq: 0,
            frame: PressureMap::zeros(rows, cols),
            frame_fresh: false,
            vibration_phase: 0.0,
            mechanism,
            robot,
        };
        world.update_forces();
        world
    }

    fn platform_height_m(&self) -> f64 {
        self.robot.mount.base_height_m + self.axes[LIFT].pos + self.pose.z_m()
    }

    fn sling_position_m(&self) -> f64 {
        self.axes[CHASSIS].pos + self.axes[SLIDE].pos + self.pose.x_m()
    }

    /// Moves the world on to `t_s` (no-op if it is already there).
    fn advance_to(&mut self, t_s: f64) {
        let dt = t_s - self.t_s;
        if dt <= 0.0 {
            return;
        }
        self.t_s = t_s;
        self.apply_scheduled_faults();
        for (i, rod) in self.rods.iter_mut().enumerate() {
            rod.stalled = self.stalled[i];
            rod.braked = self.brakes;
            rod.step(dt);
        }
        for axis in self.axes.iter_mut() {
            axis.braked = self.brakes && axis.stopping.is_none();
            axis.step(dt);
        }
        let rods = self.rods.map(|r| r.pos);
        if let Ok(fk) = self.mechanism.solve_pose(&rods, &self.pose) {
            self.pose = fk.pose;
        }
        let q = self.pose.q();
        let qd = (q - self.q_prev) / dt;
        self.qdd = (qd - self.qd) / dt;
        self.qd = qd;
        self.q_prev = q;
        self.update_person();
        self.update_forces();
        self.vibration_phase += std::f64::consts::TAU * self.robot.simulation.vibration_hz * dt;
        if self.t_s + 1e-12 >= self.next_frame_s {
            self.next_frame_s += 1.0 / self.robot.tactile.frame_rate_hz;
            if !self.pressure_lost {
                self.make_frame();
                self.frame_seq += 1;
                self.frame_fresh = true;
            }
        }
    }

    fn apply_scheduled_faults(&mut self) {
        let now = self.t_s;
        let due: Vec<InjectedFault> = self
            .scheduled
            .iter()
            .copied()
            .filter(|f| f.at_s <= now + 1e-12)
            .collect();
        if due.is_empty() {
            return;
        }
        self.scheduled.retain(|f| f.at_s > now + 1e-12);
        for f in due {
            let rod = f.rod.map(|r| r - 1);
            match (f.kind, rod) {
                (FaultKind::RodStall, Some(i)) => self.stalled[i] = true,
                (FaultKind::Overload, Some(i)) => self.overloaded[i] = true,
                (FaultKind::EncoderDropout, Some(i)) => self.encoder_lost[i] = true,
                (FaultKind::PressureDropout, _) => self.pressure_lost = true,
                (FaultKind::VisionLost, _) => self.vision_lost = true,
                (FaultKind::Obstacle, _) => self.obstacle = true,
                (FaultKind::EmergencyStop, _) => self.estop_pressed = true,
                (FaultKind::DeviceTimeout, Some(i)) => {
                    self.device_error[i] = Some(DeviceError::Timeout {
                        drive: i as u8 + 1,
                        timeout_ms: SIM_DEVICE_TIMEOUT_MS,
                    })
                }
                (FaultKind::DeviceFault, Some(i)) => {
                    self.device_error[i] = Some(DeviceError::Fault {
                        drive: i as u8 + 1,
                        code: SIM_DRIVE_FAULT_CODE,
                    })
                }
                (FaultKind::DeviceDisconnected, Some(i)) => {
                    self.device_error[i] = Some(DeviceError::Disconnected { drive: i as u8 + 1 })
                }
                (FaultKind::DeviceStale, Some(i)) => {
                    self.device_error[i] = Some(DeviceError::Stale {
                        drive: i as u8 + 1,
                        age_ms: SIM_STALE_AGE_MS,
                    })
                }
                _ => {}
            }
        }
    }

    fn update_person(&mut self) {
        let Some(scenario) = &self.scenario else {
            self.load_fraction = 0.0;
            return;
        };
        let height = self.platform_height_m();
        let here = self.sling_position_m();
        let weight_n = scenario.true_mass_kg() * GRAVITY_M_S2;
        let offset = scenario.person.contact_offset_m;
        let over = scenario
            .surfaces
            .iter()
            .enumerate()
            .filter(|(_, s)| (s.position_m - here).abs() <= OVER_SEAT_TOLERANCE_M)
            .min_by(|(_, a), (_, b)| {
                (a.position_m - here)
                    .abs()
                    .total_cmp(&(b.position_m - here).abs())
            });
        match (self.person, over) {
            (Some(PersonPlace::Seated(i)), Some((j, s))) if i == j => {
                if self.sling.is_none() {
                    self.sling = Sling::fit(height, s.contact_height_m + offset, s.seat_height_m);
                }
                self.load_fraction = self.sling.map_or(0.0, |sl| {
                    sl.load_fraction(height, s.seat_height_m, weight_n)
                });
                if self.load_fraction >= 1.0 {
                    self.person = Some(PersonPlace::InSling);
                }
            }
            (Some(PersonPlace::InSling), Some((j, s))) => {
                self.load_fraction = self.sling.map_or(1.0, |sl| {
                    sl.load_fraction(height, s.seat_height_m, weight_n)
                });
                if self.load_fraction <= 0.0 {
                    self.person = Some(PersonPlace::Seated(j));
                }
            }
            (Some(PersonPlace::InSling), None) => self.load_fraction = 1.0,
            _ => self.load_fraction = 0.0,
        }
    }

    fn payload(&self) -> Payload {
        match &self.scenario {
            Some(s) => Payload::new(s.true_mass_kg() * self.load_fraction, s.patient.height_m())
                .map(|p| p.with_com_offset(s.person.com_offset_m))
                .unwrap_or_else(|_| Payload::none()),
            None => Payload::none(),
        }
    }

    /// The base's motion from the axes' servos and the transport vibration.
    fn base_motion(&self) -> BaseMotion {
        let slew = &self.axes[SLEW];
        BaseMotion::of_axes(
            self.axes[CHASSIS].acc + self.axes[SLIDE].acc,
            self.axes[LIFT].acc + self.vibration_m_s2(),
            slew.pos,
            slew.vel,
            slew.acc,
        )
    }

    fn update_forces(&mut self) {
        let state = MotionState {
            pose: self.pose,
            velocity: self.qd,
            acceleration: self.qdd,
        };
        self.base = self.base_motion();
        if let Ok(f) =
            self.mechanism
                .inverse_dynamics_unchecked(&state, &self.payload(), &self.base)
        {
            self.forces_n = f;
        }
    }

    fn vibration_m_s2(&self) -> f64 {
        let sm = &self.robot.simulation;
        let moving =
            (self.axes[CHASSIS].vel.abs() / self.robot.chassis.transport_speed_max_m_s).min(1.0);
        sm.transport_vibration_m_s2 * moving * self.vibration_phase.sin()
    }

    fn make_frame(&mut self) {
        let Some(scenario) = &self.scenario else {
            let (r, c) = self.tactile.size();
            self.frame = PressureMap::zeros(r, c);
            return;
        };
        let contact = Contact {
            fitted: self.sling.is_some(),
            load_fraction: self.load_fraction,
            mass_kg: scenario.true_mass_kg(),
            body_angle_rad: self.mechanism.body_angle_rad(self.pose.pitch_rad()),
            normal_accel_m_s2: self.axes[LIFT].acc + self.qdd[1] + self.vibration_m_s2(),
        };
        self.tactile.predict(&contact, &mut self.frame);
        let noise = self.robot.tactile.noise_kpa;
        let n = self.frame.rows * self.frame.cols;
        for p in self.frame.kpa[..n].iter_mut() {
            if *p > 0.0 {
                *p = (*p as f64 + noise * self.rng.normal()).max(0.0) as f32;
            }
        }
    }

    fn truth(&self) -> Truth {
        Truth {
            t_s: self.t_s,
            rod_lengths_m: self.rods.map(|r| r.pos),
            rod_speeds_m_s: self.rods.map(|r| r.vel),
            rod_forces_n: self.forces_n,
            pose: self.pose,
            axes: RobotAxes::from_array(self.axes.map(|a| a.pos)),
            axis_speeds: RobotAxisSpeeds::from_array(self.axes.map(|a| a.vel)),
            load_fraction: self.load_fraction,
            carried_kg: self.payload().mass_kg(),
            base: self.base,
            person: self.person,
            fitted: self.sling.is_some(),
        }
    }
}

/// A handle on the simulated world shared by its devices and by whoever scripts the simulation.
#[derive(Debug, Clone)]
pub struct SimHandle(Arc<Mutex<SimWorld>>);

impl SimHandle {
    fn world(&self) -> MutexGuard<'_, SimWorld> {
        // A poisoned lock means a device panicked mid-step; the world is still the best we have.
        self.0.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Puts a person and surfaces in the room.
    pub fn set_scenario(&self, scenario: Scenario) {
        let mut w = self.world();
        w.person = Some(PersonPlace::Seated(0));
        w.sling = None;
        w.scenario = Some(scenario);
    }

    /// Adds a surface to the room at a position along the line.
    pub fn add_surface(&self, surface: &Surface, position_m: f64) {
        let mut w = self.world();
        let planner = w.planner.clone();
        if let Some(s) = w.scenario.as_mut() {
            s.add_surface(&planner, surface, position_m);
        }
    }

    /// Schedules a fault.
    pub fn inject(&self, fault: InjectedFault) {
        self.world().scheduled.push(fault);
    }

    /// Removes every injected fault, scheduled or active, and releases the emergency-stop button.
    pub fn clear_faults(&self) {
        let mut w = self.world();
        w.scheduled.clear();
        w.stalled = [false; LEGS];
        w.overloaded = [false; LEGS];
        w.encoder_lost = [false; LEGS];
        w.device_error = [None; LEGS];
        w.pressure_lost = false;
        w.vision_lost = false;
        w.obstacle = false;
        w.estop_pressed = false;
    }

    /// The world's true state.
    pub fn truth(&self) -> Truth {
        self.world().truth()
    }

    /// The sling's horizontal position along the transfer line, m.
    pub fn sling_position_m(&self) -> f64 {
        self.world().sling_position_m()
    }
}

macro_rules! sim_device {
    ($ty:ident, $name:literal) => {
        /// A simulated device sharing the world.
        pub struct $ty {
            world: SimHandle,
            state: LifecycleState,
        }

        impl Lifecycle for $ty {
            fn name(&self) -> &'static str {
                $name
            }
            fn state(&self) -> LifecycleState {
                self.state
            }
            fn configure(&mut self) -> Result<(), HardwareError> {
                self.transition(
                    "configure",
                    LifecycleState::Unconfigured,
                    LifecycleState::Inactive,
                )
            }
            fn activate(&mut self) -> Result<(), HardwareError> {
                self.transition("activate", LifecycleState::Inactive, LifecycleState::Active)
            }
            fn deactivate(&mut self) -> Result<(), HardwareError> {
                self.transition(
                    "deactivate",
                    LifecycleState::Active,
                    LifecycleState::Inactive,
                )
            }
        }

        impl $ty {
            fn transition(
                &mut self,
                action: &'static str,
                from: LifecycleState,
                to: LifecycleState,
            ) -> Result<(), HardwareError> {
                if self.state != from {
                    return Err(HardwareError::InvalidTransition {
                        device: $name,
                        action,
                        state: self.state,
                    });
                }
                self.state = to;
                Ok(())
            }
            fn active_world(&self, t_s: f64) -> Option<MutexGuard<'_, SimWorld>> {
                if self.state != LifecycleState::Active {
                    return None;
                }
                let mut w = self.world.world();
                w.advance_to(t_s);
                Some(w)
            }
        }
    };
}

sim_device!(SimRods, "rods");
sim_device!(SimSlide, "slide");
sim_device!(SimLift, "lift");
sim_device!(SimSlewing, "slewing");
sim_device!(SimChassis, "chassis");
sim_device!(SimVision, "vision");
sim_device!(SimTactile, "tactile");
sim_device!(SimSafety, "safety");

impl SpreaderRods for SimRods {
    fn read(&mut self, t_s: f64) -> Result<[RodReading; LEGS], DeviceError> {
        let Some(mut w) = self.active_world(t_s) else {
            return Ok([RodReading::default(); LEGS]);
        };
        if let Some(e) = w.device_error.iter().flatten().next() {
            return Err(*e);
        }
        let sm = w.robot.simulation.clone();
        Ok(std::array::from_fn(|i| {
            let length = w.rods[i].pos + sm.rod_position_noise_m * w.rng.normal();
            let extra = if w.overloaded[i] {
                sm.overload_extra_n
            } else {
                0.0
            };
            let force = w.forces_n[i] + extra + sm.rod_force_noise_n * w.rng.normal();
            RodReading {
                length_m: (!w.encoder_lost[i]).then_some(length),
                force_n: force,
            }
        }))
    }
    fn write(&mut self, t_s: f64, command: &[RodCommand; LEGS]) -> Result<(), DeviceError> {
        if let Some(mut w) = self.active_world(t_s) {
            if let Some(e) = w.device_error.iter().flatten().next() {
                // A drive that cannot be reached takes no command: it goes on with its last one.
                return Err(*e);
            }
            for (rod, c) in w.rods.iter_mut().zip(command) {
                rod.command(c.length_m, c.speed_m_s);
            }
        }
        Ok(())
    }
}

fn read_axis(w: &mut SimWorld, axis: usize) -> AxisReading {
    let noise = w.robot.simulation.axis_position_noise * w.rng.normal();
    AxisReading {
        position_si: Some(w.axes[axis].pos + noise),
    }
}

macro_rules! sim_axis {
    ($ty:ident, $axis:expr) => {
        impl PositionedAxis for $ty {
            fn read(&mut self, t_s: f64) -> Result<AxisReading, DeviceError> {
                Ok(match self.active_world(t_s) {
                    Some(mut w) => read_axis(&mut w, $axis),
                    None => AxisReading::default(),
                })
            }
            fn write(&mut self, t_s: f64, command: &AxisCommand) -> Result<(), DeviceError> {
                if let Some(mut w) = self.active_world(t_s) {
                    w.axes[$axis].command(command.position_si, command.velocity_si);
                }
                Ok(())
            }
        }
    };
}

sim_axis!(SimSlide, SLIDE);
sim_axis!(SimLift, LIFT);
sim_axis!(SimSlewing, SLEW);

impl Chassis for SimChassis {
    fn read(&mut self, t_s: f64) -> Result<ChassisReading, DeviceError> {
        let Some(mut w) = self.active_world(t_s) else {
            return Ok(ChassisReading::default());
        };
        let position = read_axis(&mut w, CHASSIS).position_si;
        let sm = &w.robot.simulation;
        Ok(ChassisReading {
            position_m: position,
            speed_m_s: w.axes[CHASSIS].vel,
            obstacle_distance_m: if w.obstacle {
                sm.obstacle_distance_m
            } else {
                sm.clear_distance_m
            },
        })
    }
    fn write(&mut self, t_s: f64, command: &ChassisCommand) -> Result<(), DeviceError> {
        if let Some(mut w) = self.active_world(t_s) {
            let c = &mut w.axes[CHASSIS];
            match *command {
                ChassisCommand::Track {
                    position_m,
                    speed_m_s,
                } => c.command(position_m, speed_m_s),
                ChassisCommand::Stop { decel_m_s2 } => {
                    if c.stopping.is_none() {
                        c.stopping = Some(decel_m_s2);
                    }
                }
            }
        }
        Ok(())
    }
}

impl Vision for SimVision {
    fn read(&mut self, t_s: f64) -> Result<VisionReading, DeviceError> {
        let Some(w) = self.active_world(t_s) else {
            return Ok(VisionReading::default());
        };
        if w.vision_lost {
            return Ok(VisionReading::default());
        }
        let here = w.sling_position_m();
        let nearest = w.scenario.as_ref().and_then(|s| {
            s.surfaces.iter().min_by(|a, b| {
                (a.position_m - here)
                    .abs()
                    .total_cmp(&(b.position_m - here).abs())
            })
        });
        Ok(VisionReading {
            tracking: true,
            target_distance_m: nearest.map(|s| s.position_m - here),
            surface_height_m: nearest.map(|s| s.seat_height_m),
        })
    }
    fn write(&mut self, _t_s: f64, _target: VisionTarget) -> Result<(), DeviceError> {
        Ok(())
    }
}

impl TactileArray for SimTactile {
    fn read(&mut self, t_s: f64, map: &mut PressureMap) -> Result<Option<u64>, DeviceError> {
        let Some(mut w) = self.active_world(t_s) else {
            return Ok(None);
        };
        if !w.frame_fresh {
            return Ok(None);
        }
        w.frame_fresh = false;
        *map = w.frame;
        Ok(Some(w.frame_seq))
    }
    fn write(&mut self, _t_s: f64, _tare: bool) -> Result<(), DeviceError> {
        Ok(())
    }
}

impl SafetyIo for SimSafety {
    fn read(&mut self, t_s: f64) -> Result<SafetyReading, DeviceError> {
        Ok(match self.active_world(t_s) {
            Some(w) => SafetyReading {
                estop_pressed: w.estop_pressed,
                brakes_engaged: w.brakes,
            },
            None => SafetyReading {
                estop_pressed: true,
                brakes_engaged: true,
            },
        })
    }
    fn write(&mut self, t_s: f64, brakes: bool) -> Result<(), DeviceError> {
        if let Some(mut w) = self.active_world(t_s) {
            w.brakes = brakes;
        }
        Ok(())
    }
}

/// Builds the simulated backend: its devices (unconfigured) and a handle on its world.
pub fn simulated_backend(
    mechanism: MechanismParams,
    robot: RobotParams,
    seed: u64,
) -> (Hardware, SimHandle) {
    let handle = SimHandle(Arc::new(Mutex::new(SimWorld::new(mechanism, robot, seed))));
    let unconfigured = LifecycleState::Unconfigured;
    let h = || handle.clone();
    let hardware = Hardware {
        rods: Box::new(SimRods {
            world: h(),
            state: unconfigured,
        }),
        slide: Box::new(SimSlide {
            world: h(),
            state: unconfigured,
        }),
        lift: Box::new(SimLift {
            world: h(),
            state: unconfigured,
        }),
        slewing: Box::new(SimSlewing {
            world: h(),
            state: unconfigured,
        }),
        chassis: Box::new(SimChassis {
            world: h(),
            state: unconfigured,
        }),
        vision: Box::new(SimVision {
            world: h(),
            state: unconfigured,
        }),
        tactile: Box::new(SimTactile {
            world: h(),
            state: unconfigured,
        }),
        safety: Box::new(SimSafety {
            world: h(),
            state: unconfigured,
        }),
        health: Default::default(),
    };
    (hardware, handle)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hardware::{ActuatorFrame, SensorFrame};

    fn backend() -> (Hardware, SimHandle) {
        simulated_backend(MechanismParams::shipped(), RobotParams::shipped(), 1)
    }

    #[test]
    fn fault_specs_parse_and_bad_ones_say_why() {
        assert_eq!(
            InjectedFault::parse("rod-stall:2@12.5").unwrap(),
            InjectedFault {
                kind: FaultKind::RodStall,
                rod: Some(2),
                at_s: 12.5
            }
        );
        assert_eq!(
            InjectedFault::parse("estop@3").unwrap().kind,
            FaultKind::EmergencyStop
        );
        assert!(
            InjectedFault::parse("rod-stall@3")
                .unwrap_err()
                .contains("needs a rod")
        );
        assert!(
            InjectedFault::parse("rod-stall:5@3")
                .unwrap_err()
                .contains("1 to 4")
        );
        assert!(
            InjectedFault::parse("obstacle:1@3")
                .unwrap_err()
                .contains("takes no rod")
        );
        assert!(
            InjectedFault::parse("melt@3")
                .unwrap_err()
                .contains("unknown kind")
        );
        assert!(
            InjectedFault::parse("estop@-1")
                .unwrap_err()
                .contains("seconds")
        );
        assert!(InjectedFault::parse("estop").unwrap_err().contains("KIND"));
    }

    #[test]
    fn devices_follow_the_lifecycle_and_read_nothing_until_active() {
        let (mut hw, _) = backend();
        assert!(hw.rods.activate().is_err());
        let before = hw.rods.read(0.001).unwrap();
        assert!(before.iter().all(|r| r.length_m.is_none()));
        hw.bring_up().unwrap();
        assert!(hw.rods.configure().is_err());
        assert!(
            hw.rods
                .read(0.002)
                .unwrap()
                .iter()
                .all(|r| r.length_m.is_some())
        );
        hw.shut_down().unwrap();
        assert_eq!(hw.rods.state(), LifecycleState::Inactive);
    }

    #[test]
    fn a_rod_follows_its_command_within_its_speed_rating() {
        let (mut hw, sim) = backend();
        hw.bring_up().unwrap();
        let mut out = ActuatorFrame::default();
        let start = sim.truth();
        for (i, r) in out.rods.iter_mut().enumerate() {
            r.length_m = start.rod_lengths_m[i];
        }
        out.rods[0].length_m += 0.01;
        let mut frame = SensorFrame::new(16, 10);
        let mut max_speed: f64 = 0.0;
        for k in 1..=3000 {
            let t = k as f64 * 0.001;
            hw.read(t, &mut frame);
            max_speed = max_speed.max(sim.truth().rod_speeds_m_s[0].abs());
            hw.write(t, &out);
        }
        let end = sim.truth();
        assert!((end.rod_lengths_m[0] - start.rod_lengths_m[0] - 0.01).abs() < 1e-4);
        assert!(max_speed <= 0.007 + 1e-12, "{max_speed}");
    }

    #[test]
    fn a_stalled_rod_stops_following_and_nothing_says_so() {
        let (mut hw, sim) = backend();
        hw.bring_up().unwrap();
        sim.inject(InjectedFault {
            kind: FaultKind::RodStall,
            rod: Some(2),
            at_s: 0.0,
        });
        let start = sim.truth();
        let mut out = ActuatorFrame::default();
        for (i, r) in out.rods.iter_mut().enumerate() {
            r.length_m = start.rod_lengths_m[i] + 0.005;
        }
        let mut frame = SensorFrame::new(16, 10);
        for k in 1..=2000 {
            let t = k as f64 * 0.001;
            hw.read(t, &mut frame);
            hw.write(t, &out);
        }
        let end = sim.truth();
        assert!((end.rod_lengths_m[1] - start.rod_lengths_m[1]).abs() < 1e-12);
        assert!((end.rod_lengths_m[0] - start.rod_lengths_m[0] - 0.005).abs() < 1e-4);
        // The encoder still reads: the stall shows only as a rod that does not follow.
        assert!(frame.rods[1].length_m.is_some());
    }

    #[test]
    fn the_same_seed_gives_the_same_readings() {
        let run = |seed| {
            let (mut hw, _) =
                simulated_backend(MechanismParams::shipped(), RobotParams::shipped(), seed);
            hw.bring_up().unwrap();
            let mut frame = SensorFrame::new(16, 10);
            hw.read(0.001, &mut frame);
            frame.rods.map(|r| r.force_n)
        };
        assert_eq!(run(5), run(5));
        assert_ne!(run(5), run(6));
    }
}
