//! One control tick, pure: sensor frame and commands in; actuator frame, telemetry and safety
//! events out. The transfer state machine lives here (phases and guards in docs/CONTROL.md).

use super::executor::{Executor, MotionKind};
use super::monitor::{Detection, Monitor, MonitorContext};
use super::state::{AbortStop, Active, Moving, Released, Rest, State};
use super::{
    Command, CommandEnvelope, CommandError, Event, FaultCode, FaultRecord, HoldCause, PauseCause,
    Phase, Reply, Snapshot, TelemetrySample,
};
use crate::config::{MechanismParams, RobotParams};
use crate::duty::DutyBudget;
use crate::hardware::{
    ActuatorFrame, AxisCommand, ChassisCommand, RodCommand, SensorFrame, VisionTarget,
};
use crate::mechanism::{LEGS, Mechanism, Pose};
use crate::plan::{
    AXES, Axes, CHASSIS, LIFT, Motion, PITCH, Plan, RobotAxes, SLEW, SLIDE, Setpoint, Stage, X,
    YAW, Z,
};
use crate::tactile::{ComfortAccumulator, StageStats, SurveyStage};
use crate::units;

/// How far the robot may be from where a new motion starts, m (ours): a plan made from a stale
/// position is refused rather than jumped to.
const START_TOLERANCE_M: f64 = 0.01;
/// The same for angles, rad (ours).
const START_TOLERANCE_RAD: f64 = 0.02;
/// How far the robot may be from its frozen path to resume after an emergency stop, m (ours).
const RESUME_TOLERANCE_M: f64 = 0.02;

/// Where an abort of a transfer leads from the stage it stopped in: nobody lifted yet in the
/// approach (aborted), played back to the source in the lift, held for a surface to lower onto
/// in transport and lowering. With no stage (the motion at its end) it holds: the safe side.
fn abort_stop_of(stage: Option<Stage>) -> AbortStop {
    match stage {
        Some(Stage::Approach) => AbortStop::Aborted,
        Some(Stage::Lift) => AbortStop::ReturnToSource,
        Some(Stage::SteadyTransport | Stage::Lower) | None => AbortStop::AbortHold,
    }
}

/// Settings of one engine.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EngineConfig {
    /// Loop rate, Hz.
    pub rate_hz: f64,
    /// Whether motion needs a live heartbeat from the start.
    pub heartbeat_required: bool,
}

/// One transfer stage's summary, emitted when it ends.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StageSummary {
    /// The stage.
    pub stage: Stage,
    /// When it started, s.
    pub start_s: f64,
    /// When it ended, s.
    pub end_s: f64,
    /// Largest measured force of each rod, N.
    pub max_force_n: [f64; LEGS],
    /// Smallest measured force of each rod, N.
    pub min_force_n: [f64; LEGS],
    /// Smallest and largest measured body angle, rad.
    pub body_angle_rad: (f64, f64),
}

/// The controller's state between ticks.
#[derive(Debug, Clone)]
pub struct Engine {
    mechanism: Mechanism,
    robot: RobotParams,
    dt_s: f64,
    tick: u64,
    t_s: f64,
    /// The state machine's state: the phase, the motion under way and what a stop interrupted.
    state: State,
    plan: Option<Plan>,
    fault: Option<FaultRecord>,
    fault_present: Option<Detection>,
    monitor: Monitor,
    comfort: ComfortAccumulator,
    person_in_sling: bool,
    heartbeat_required: bool,
    heartbeat_timeout_s: f64,
    last_heartbeat_s: f64,
    measured: Axes,
    pose: Pose,
    hold: ActuatorFrame,
    last_out: ActuatorFrame,
    stage: Option<StageSummary>,
    survey: Option<SurveyStage>,
    last_map_peak: f64,
    last_map_mean: f64,
    /// The record the next transfer is filed under ([`Command::FileUnder`]).
    pending_record: Option<u64>,
    /// The record of the transfer under way, from its first tick to its last.
    record: Option<u64>,
    /// The lift's first segment just ended: weigh the person at this tick.
    load_check_due: bool,
    /// This transfer's person has been weighed.
    load_checked: bool,
    /// The carried mass measured at the load check, kg.
    measured_load_kg: Option<f64>,
    /// Each rod's duty-cycle budget, advanced by the commanded rod speeds every tick.
    duty: DutyBudget,
    /// Results of this tick's commands, sent by [`Engine::send_replies`] once the tick's state is
    /// published, so a caller who hears "accepted" then reads the state it caused.
    replies: Replies,
}

/// Results waiting to be sent. A copy of the engine owes nobody an answer: a clone starts empty
/// (a reply is called once, by the engine that took the command).
struct Replies(Vec<(Reply, Result<Phase, CommandError>)>);

impl Clone for Replies {
    fn clone(&self) -> Self {
        Self(Vec::new())
    }
}

impl std::fmt::Debug for Replies {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} replies waiting", self.0.len())
    }
}

impl Engine {
    /// An engine at rest in `Idle`, believing the robot parked at `start`.
    pub fn new(
        mechanism: MechanismParams,
        robot: RobotParams,
        config: EngineConfig,
        start: Axes,
    ) -> Self {
        let monitor = Monitor::new(&mechanism, &robot, config.rate_hz);
        let comfort = ComfortAccumulator::new(&robot.comfort);
        let mechanism = Mechanism::new(mechanism);
        let pose = Pose::new(start[X], start[Z], start[PITCH], start[YAW])
            .unwrap_or_else(|_| mechanism.home());
        let mut engine = Self {
            dt_s: 1.0 / config.rate_hz,
            tick: 0,
            t_s: 0.0,
            state: State::Rest(Rest::Idle),
            plan: None,
            fault: None,
            fault_present: None,
            monitor,
            comfort,
            person_in_sling: false,
            heartbeat_required: config.heartbeat_required,
            heartbeat_timeout_s: robot.control.heartbeat_timeout_s,
            last_heartbeat_s: 0.0,
            measured: start,
            pose,
            hold: ActuatorFrame::default(),
            last_out: ActuatorFrame::default(),
            stage: None,
            survey: None,
            last_map_peak: 0.0,
            last_map_mean: 0.0,
            pending_record: None,
            record: None,
            load_check_due: false,
            load_checked: false,
            measured_load_kg: None,
            duty: DutyBudget::new(&robot.duty),
            replies: Replies(Vec::with_capacity(robot.control.command_queue)),
            mechanism,
            robot,
        };
        engine.hold = engine.hold_frame();
        engine.last_out = engine.hold;
        engine
    }

    /// Tells the fault monitor how late the rods' commands and readings are (devices on a bus,
    /// `HardwareFile::latency`; none for the simulated robot): its stall check then holds each
    /// rod's motion against what it was told that much earlier. Call before the loop starts
    /// (the monitor's buffers are made here, never in a tick).
    pub fn set_bus_latency(&mut self, latency: crate::hardware::file::Latency) {
        self.monitor = Monitor::with_latency(
            self.mechanism.params(),
            &self.robot,
            1.0 / self.dt_s,
            latency,
        );
    }

    /// Sends the results of the last tick's commands. Call after publishing the tick's snapshot.
    pub fn send_replies(&mut self) {
        for (reply, result) in self.replies.0.drain(..) {
            // The caller may have given up waiting; the result is in the event either way.
            reply(result);
        }
    }

    /// The phase.
    pub fn phase(&self) -> Phase {
        self.state.phase()
    }
    /// The latest fault.
    pub fn fault(&self) -> Option<FaultRecord> {
        self.fault
    }
    /// Why the robot is held, if it is.
    pub fn hold_cause(&self) -> Option<HoldCause> {
        match self.state {
            State::Held { cause, .. } => Some(cause),
            _ => None,
        }
    }
    /// Why it is paused, if it is.
    pub fn pause_cause(&self) -> Option<PauseCause> {
        match self.state {
            State::Paused { cause, .. } => Some(cause),
            _ => None,
        }
    }
    /// Whether a person is (or may be) in the sling.
    pub fn person_in_sling(&self) -> bool {
        self.person_in_sling
    }
    /// The measured axes (chassis, slewing, slide, lift from encoders; the spreader by forward
    /// kinematics of the rods).
    pub fn measured_axes(&self) -> Axes {
        self.measured
    }
    /// The transfer being carried out.
    pub fn plan(&self) -> Option<&Plan> {
        self.plan.as_ref()
    }
    /// The transfer stage under way.
    pub fn stage(&self) -> Option<Stage> {
        self.stage.map(|s| s.stage)
    }
    /// The survey stage under way.
    pub fn survey_stage(&self) -> Option<SurveyStage> {
        self.survey
    }
    /// Comfort statistics of a survey stage so far.
    pub fn comfort_stats(&self, stage: SurveyStage) -> Option<StageStats> {
        self.comfort.stats(stage)
    }
    /// The last actuator frame.
    pub fn last_command(&self) -> &ActuatorFrame {
        &self.last_out
    }
    /// The mass the rods measured in the sling at this transfer's load check, kg.
    pub fn measured_load_kg(&self) -> Option<f64> {
        self.measured_load_kg
    }
    /// The rods' duty-cycle budget.
    pub fn duty(&self) -> &DutyBudget {
        &self.duty
    }
    /// Restores each rod's used on-time, s (after a restart, before the loop starts).
    pub fn set_duty_used(&mut self, used_s: [f64; LEGS]) {
        self.duty = self.duty.with_used(used_s);
    }
    /// Share of the current motion done.
    pub fn progress(&self) -> f64 {
        self.state.executor().map_or(0.0, Executor::progress)
    }

    /// Measured chassis, slewing, slide and lift positions.
    fn measured_robot_axes(&self) -> RobotAxes {
        RobotAxes::of(&self.measured)
    }

    /// The body angle of the measured pose, rad.
    fn body_angle_rad(&self) -> f64 {
        self.mechanism.body_angle_rad(self.pose.pitch_rad())
    }

    /// The state for the snapshot.
    pub fn snapshot(&self, frame: &SensorFrame) -> Snapshot {
        let fault = self.fault;
        Snapshot {
            tick: self.tick,
            t_s: self.t_s,
            phase: self.phase().code(),
            stage: self.stage.map_or(0, |s| {
                Stage::ALL
                    .iter()
                    .position(|x| *x == s.stage)
                    .map_or(0, |i| i as u8 + 1)
            }),
            progress: self.progress(),
            rod_lengths_m: frame.rods.map(|r| r.length_m.unwrap_or(f64::NAN)),
            rod_forces_n: frame.rods.map(|r| r.force_n),
            axes: self.measured_robot_axes(),
            body_angle_rad: self.body_angle_rad(),
            fault: fault.map_or(0, |f| f.code.number()),
            fault_rod: fault.and_then(|f| f.rod).map_or(0, |r| r as u8),
            fault_t_s: fault.map_or(0.0, |f| f.t_s),
            pressure_peak_kpa: self.last_map_peak,
            pressure_mean_kpa: self.last_map_mean,
            person_in_sling: self.person_in_sling,
            heartbeat_required: self.heartbeat_required,
            estop_input: frame.safety.estop_pressed,
            duty_used_s: self.duty.used_s(),
            measured_load_kg: self.measured_load_kg.unwrap_or(f64::NAN),
        }
    }

    /// One tick.
    pub fn tick(
        &mut self,
        frame: &SensorFrame,
        commands: &mut dyn FnMut() -> Option<CommandEnvelope>,
        out: &mut ActuatorFrame,
        events: &mut dyn FnMut(Event),
    ) -> TelemetrySample {
        self.tick += 1;
        self.t_s = frame.t_s;
        self.estimate(frame);

        // Faults first: a command in the same tick sees the robot as it is.
        let ctx = MonitorContext {
            moving: self.moving(),
            vision_needed: self.vision_needed(),
        };
        self.fault_present = self.monitor.check(frame, &self.last_out, ctx);
        if let Some(d) = self.fault_present {
            self.on_fault(d, events);
        }

        while let Some(envelope) = commands() {
            let name = envelope.command.name();
            let result = self.apply(envelope.command, frame, events);
            if let Some(reply) = envelope.reply {
                self.replies.0.push((reply, result.clone()));
            }
            if name != "heartbeat" {
                events(Event::Command {
                    name,
                    result,
                    t_s: self.t_s,
                });
            }
        }

        if self.heartbeat_required
            && self.state.executor().is_some_and(Executor::running)
            && self.is_motion_phase()
            && self.t_s - self.last_heartbeat_s > self.heartbeat_timeout_s
        {
            self.pause(PauseCause::HeartbeatLapse, events);
        }

        let setpoint = self.advance(events);
        if self.load_check_due {
            self.load_check_due = false;
            self.check_load(frame, events);
        }
        match (self.phase(), setpoint) {
            (Phase::Held | Phase::EmergencyStopped, _) | (_, None) => *out = self.hold,
            (_, Some((sp, braked))) => self.command_setpoint(&sp, braked, out),
        }
        self.last_out = *out;
        self.duty.advance(self.dt_s, &out.rods.map(|r| r.speed_m_s));

        if frame.tactile_frame.is_some() {
            self.last_map_peak = frame.pressure.peak_kpa();
            self.last_map_mean = frame.pressure.mean_kpa();
            if let Some(stage) = self.survey {
                self.comfort.offer(stage, self.t_s, &frame.pressure);
            }
        }
        let survey_before = self.survey;
        self.track_stage(frame, events);
        if let Some(stage) = survey_before
            && self.survey != survey_before
            && let Some(stats) = self.comfort.stats(stage)
        {
            events(Event::ComfortStage {
                record: self.record,
                stage,
                stats,
            });
        }
        let sample = self.sample(frame, out);
        // The tick that ends a transfer is its last: the next ones are of nobody's transfer.
        if matches!(
            self.phase(),
            Phase::Completed | Phase::Aborted | Phase::Recovered
        ) {
            self.record = None;
        }
        sample
    }

    /// The record of the transfer under way.
    pub fn record(&self) -> Option<u64> {
        self.record
    }

    fn sample(&self, frame: &SensorFrame, out: &ActuatorFrame) -> TelemetrySample {
        TelemetrySample {
            tick: self.tick,
            t_s: self.t_s,
            phase: self.phase(),
            stage: self.stage.map(|s| s.stage),
            survey: self.survey,
            rod_lengths_m: frame.rods.map(|r| r.length_m.unwrap_or(f64::NAN)),
            rod_forces_n: frame.rods.map(|r| r.force_n),
            rod_commands_m: out.rods.map(|r| r.length_m),
            axes: self.measured_robot_axes(),
            body_angle_rad: self.body_angle_rad(),
            pressure_peak_kpa: self.last_map_peak,
            pressure_mean_kpa: self.last_map_mean,
            record: self.record,
        }
    }

    /// Updates the measured axes: encoders, and the spreader's pose by forward kinematics from
    /// the last pose (skipped while a rod's encoder is silent).
    fn estimate(&mut self, frame: &SensorFrame) {
        let axes = [
            (CHASSIS, frame.chassis.position_m),
            (SLEW, frame.slewing.position_si),
            (SLIDE, frame.slide.position_si),
            (LIFT, frame.lift.position_si),
        ];
        for (axis, reading) in axes {
            if let Some(v) = reading {
                self.measured[axis] = v;
            }
        }
        let rods = frame.rods.map(|r| r.length_m);
        if rods.iter().all(Option::is_some) {
            let rods = rods.map(|r| r.unwrap_or(0.0));
            if let Ok(fk) = self.mechanism.solve_pose(&rods, &self.pose) {
                self.pose = fk.pose;
                self.measured[X] = fk.pose.x_m();
                self.measured[Z] = fk.pose.z_m();
                self.measured[PITCH] = fk.pose.pitch_rad();
                self.measured[YAW] = fk.pose.yaw_rad();
            }
        }
    }

    fn is_motion_phase(&self) -> bool {
        self.phase().is_motion()
    }

    fn moving(&self) -> bool {
        self.is_motion_phase()
            && self
                .state
                .executor()
                .is_some_and(|e| !e.stopped() && !e.done())
    }

    fn vision_needed(&self) -> bool {
        self.moving()
            && self
                .state
                .executor()
                .and_then(Executor::segment)
                .is_some_and(|s| s.stage != Stage::Lift)
    }

    /// Where to hold: every axis where it is now, brakes on, the chassis braking to a stop.
    fn hold_frame(&self) -> ActuatorFrame {
        let rods = self.mechanism.rod_lengths_m(&self.pose);
        let last = self.last_out.rods;
        ActuatorFrame {
            rods: std::array::from_fn(|i| RodCommand {
                length_m: if rods[i].is_finite() {
                    rods[i]
                } else {
                    last[i].length_m
                },
                speed_m_s: 0.0,
            }),
            slide: AxisCommand {
                position_si: self.measured[SLIDE],
                velocity_si: 0.0,
            },
            lift: AxisCommand {
                position_si: self.measured[LIFT],
                velocity_si: 0.0,
            },
            slewing: AxisCommand {
                position_si: self.measured[SLEW],
                velocity_si: 0.0,
            },
            chassis: ChassisCommand::Stop {
                decel_m_s2: self.robot.axes.chassis_stop_decel_m_s2,
            },
            brakes: true,
            vision: self.last_out.vision,
        }
    }

    fn command_setpoint(&self, sp: &Setpoint, braked: bool, out: &mut ActuatorFrame) {
        let pose = Pose::new(sp.pos[X], sp.pos[Z], sp.pos[PITCH], sp.pos[YAW]).unwrap_or(self.pose);
        let lengths = self.mechanism.rod_lengths_m(&pose);
        let speeds = self
            .mechanism
            .rod_speeds_m_s(&pose, &crate::plan::pose_velocity(&sp.vel));
        for i in 0..LEGS {
            out.rods[i] = RodCommand {
                length_m: lengths[i],
                speed_m_s: speeds[i],
            };
        }
        out.slide = AxisCommand {
            position_si: sp.pos[SLIDE],
            velocity_si: sp.vel[SLIDE],
        };
        out.lift = AxisCommand {
            position_si: sp.pos[LIFT],
            velocity_si: sp.vel[LIFT],
        };
        out.slewing = AxisCommand {
            position_si: sp.pos[SLEW],
            velocity_si: sp.vel[SLEW],
        };
        out.chassis = ChassisCommand::Track {
            position_m: sp.pos[CHASSIS],
            speed_m_s: sp.vel[CHASSIS],
        };
        out.brakes = braked;
        let stage = self
            .state
            .executor()
            .and_then(Executor::segment)
            .map(|s| s.stage);
        out.vision = if matches!(stage, Some(Stage::SteadyTransport | Stage::Lower)) {
            VisionTarget::Surface
        } else {
            VisionTarget::Person
        };
    }

    /// Moves to `next`, recording a phase change.
    fn set_state(&mut self, next: State, events: &mut dyn FnMut(Event)) {
        let from = self.phase();
        self.set_state_from(from, next, events);
    }

    /// Moves to `next` from a state already taken apart, whose phase was `from`.
    fn set_state_from(&mut self, from: Phase, next: State, events: &mut dyn FnMut(Event)) {
        self.state = next;
        let to = self.phase();
        if to != from {
            events(Event::PhaseChanged {
                from,
                to,
                t_s: self.t_s,
            });
        }
    }

    fn on_fault(&mut self, d: Detection, events: &mut dyn FnMut(Event)) {
        let latched = self
            .fault
            .is_some_and(|f| f.code == d.code && f.rod == d.rod);
        let holding = matches!(self.phase(), Phase::Held | Phase::EmergencyStopped);
        if !latched || !holding {
            let record = FaultRecord {
                code: d.code,
                rod: d.rod,
                tick: self.tick,
                t_s: self.t_s,
            };
            if !latched {
                events(Event::Fault(record));
            }
            self.fault = Some(record);
        }
        if d.code == FaultCode::EmergencyStop {
            self.emergency_stop(events);
        } else if self.is_motion_phase()
            || matches!(self.phase(), Phase::AwaitingSling | Phase::AbortHold)
        {
            self.enter_hold(HoldCause::Fault(d.code), events);
        }
    }

    /// Holds over what is under way (its motion frozen). Nothing to hold at rest.
    fn enter_hold(&mut self, cause: HoldCause, events: &mut dyn FnMut(Event)) {
        let from = self.phase();
        match std::mem::take(&mut self.state).interrupt() {
            Ok(interrupted) => {
                self.hold = self.hold_frame();
                self.set_state_from(from, State::Held { cause, interrupted }, events);
            }
            Err(unchanged) => self.state = unchanged,
        }
    }

    fn emergency_stop(&mut self, events: &mut dyn FnMut(Event)) {
        if matches!(self.state, State::EmergencyStopped { .. }) {
            return;
        }
        let from = self.phase();
        let released = match std::mem::take(&mut self.state).interrupt() {
            Ok(interrupted) => Released::Hold(interrupted),
            Err(State::Rest(rest)) => Released::Rest(rest),
            // Only an emergency stop is not interrupted, and it was returned from above.
            Err(unchanged) => {
                self.state = unchanged;
                return;
            }
        };
        self.hold = self.hold_frame();
        self.set_state_from(from, State::EmergencyStopped { released }, events);
    }

    /// Ramps the motion under way down to a pause. Only a running motion pauses.
    fn pause(&mut self, cause: PauseCause, events: &mut dyn FnMut(Event)) {
        let from = self.phase();
        match std::mem::take(&mut self.state) {
            State::Active(Active::Motion {
                phase,
                mut executor,
            }) => {
                executor.pause();
                let paused = State::Paused {
                    cause,
                    resume_to: phase,
                    executor,
                };
                self.set_state_from(from, paused, events);
                events(Event::Paused {
                    cause,
                    t_s: self.t_s,
                });
            }
            other => self.state = other,
        }
    }

    fn refuse(
        &self,
        command: &'static str,
        reason: impl Into<String>,
    ) -> Result<Phase, CommandError> {
        Err(CommandError {
            command,
            phase: self.phase().name(),
            reason: reason.into(),
        })
    }

    /// Whether the robot is where a motion starts.
    fn at_start_of(&self, motion: &Motion) -> Result<(), String> {
        let Some(first) = motion.segments().first() else {
            return Err("the motion is empty".into());
        };
        for i in 0..AXES {
            let angular = matches!(i, SLEW | PITCH | YAW);
            let tol = if angular {
                START_TOLERANCE_RAD
            } else {
                START_TOLERANCE_M
            };
            let off = (first.from[i] - self.measured[i]).abs();
            if off > tol {
                return Err(format!(
                    "it was planned from a position {} off on the {} axis; plan again from where the robot is now",
                    if angular {
                        format!("{:.3} rad", off)
                    } else {
                        format!("{:.0} mm", units::mm_from_m(off))
                    },
                    crate::plan::AXIS_NAMES[i]
                ));
            }
        }
        Ok(())
    }

    /// A new motion from here, with the monitor's motion checks and the heartbeat restarted.
    fn start_motion(&mut self, motion: Motion, kind: MotionKind) -> Executor {
        self.monitor.reset_motion();
        self.last_heartbeat_s = self.t_s;
        Executor::new(motion, kind, self.robot.planner.pause_ramp_s)
    }

    fn apply(
        &mut self,
        command: Command,
        frame: &SensorFrame,
        events: &mut dyn FnMut(Event),
    ) -> Result<Phase, CommandError> {
        let name = command.name();
        match command {
            Command::Heartbeat => {
                self.last_heartbeat_s = self.t_s;
                Ok(self.phase())
            }
            Command::RequireHeartbeat(on) => {
                self.heartbeat_required = on;
                self.last_heartbeat_s = self.t_s;
                Ok(self.phase())
            }
            Command::EmergencyStop => {
                let record = FaultRecord {
                    code: FaultCode::EmergencyStop,
                    rod: None,
                    tick: self.tick,
                    t_s: self.t_s,
                };
                if self.phase() != Phase::EmergencyStopped {
                    events(Event::Fault(record));
                    self.fault = Some(record);
                }
                self.emergency_stop(events);
                Ok(self.phase())
            }
            Command::ReleaseEmergencyStop => {
                if !matches!(self.state, State::EmergencyStopped { .. }) {
                    return self.refuse(name, "the emergency stop is not on");
                }
                if frame.safety.estop_pressed {
                    return self.refuse(
                        name,
                        "the emergency-stop button is still pressed: twist it to release it first",
                    );
                }
                let from = self.phase();
                let next = match std::mem::take(&mut self.state) {
                    State::EmergencyStopped {
                        released: Released::Rest(rest),
                    } => State::Rest(rest),
                    State::EmergencyStopped {
                        released: Released::Hold(interrupted),
                    } => State::Held {
                        cause: HoldCause::EmergencyStopReleased,
                        interrupted,
                    },
                    other => other,
                };
                self.set_state_from(from, next, events);
                Ok(self.phase())
            }
            Command::Start(plan) => {
                if !self.phase().can_start() {
                    return self
                        .refuse(name, "a transfer is already under way or the robot is held");
                }
                if let Some(d) = self.fault_present {
                    return self.refuse(
                        name,
                        format!("fault {} is present: {}", d.code.code(), d.code.advice()),
                    );
                }
                let first = if plan.approach.segments().is_empty() {
                    &plan.transfer
                } else {
                    &plan.approach
                };
                if let Err(why) = self.at_start_of(first) {
                    return self.refuse(name, why);
                }
                // Only a new transfer waits for the rods to cool: a lowering or a recovery with
                // a person in the sling always runs.
                if let Err(over) = self.duty.check(&plan.rod_on_time_s) {
                    return self.refuse(name, over.to_string());
                }
                self.fault = None;
                self.comfort = ComfortAccumulator::new(&self.robot.comfort);
                self.person_in_sling = false;
                self.record = self.pending_record.take();
                let approach = plan.approach.clone();
                self.plan = Some(*plan);
                let next = if approach.segments().is_empty() {
                    Active::AwaitingSling
                } else {
                    Active::Motion {
                        phase: Moving::Approach,
                        executor: self.start_motion(approach, MotionKind::Approach),
                    }
                };
                self.set_state(State::Active(next), events);
                Ok(self.phase())
            }
            Command::ConfirmSling => {
                if !matches!(self.state, State::Active(Active::AwaitingSling)) {
                    return self.refuse(name, "the robot is not waiting for the sling");
                }
                if let Some(d) = self.fault_present {
                    return self.refuse(
                        name,
                        format!("fault {} is present: {}", d.code.code(), d.code.advice()),
                    );
                }
                let Some(transfer) = self.plan.as_ref().map(|p| p.transfer.clone()) else {
                    return self.refuse(name, "no transfer is planned");
                };
                self.person_in_sling = true;
                self.load_checked = false;
                self.measured_load_kg = None;
                let executor = self.start_motion(transfer, MotionKind::Transfer);
                self.set_state(
                    State::Active(Active::Motion {
                        phase: Moving::Lift,
                        executor,
                    }),
                    events,
                );
                Ok(self.phase())
            }
            Command::Pause => {
                if matches!(self.state, State::StoppingForAbort { .. }) {
                    return self.refuse(name, "the robot is already stopping for an abort");
                }
                if !matches!(self.state, State::Active(Active::Motion { .. })) {
                    return self.refuse(name, "nothing is moving");
                }
                self.pause(PauseCause::Requested, events);
                Ok(self.phase())
            }
            Command::Resume => self.resume(events),
            Command::Abort => self.abort(events),
            Command::LowerOnto(motion) => {
                if self.phase() != Phase::AbortHold {
                    return self.refuse(
                        name,
                        "lowering onto a surface follows an abort in transport",
                    );
                }
                self.start_checked(
                    name,
                    *motion,
                    MotionKind::Lowering,
                    Moving::Aborting,
                    events,
                )
            }
            Command::Recover(motion) => {
                if !matches!(self.phase(), Phase::Held | Phase::RecoveryRequired) {
                    return self.refuse(name, "recovery follows a hold");
                }
                if !self.person_in_sling {
                    return self.refuse(name, "nobody is in the sling: abort instead");
                }
                if let Some(d) = self.fault_present {
                    return self.refuse(
                        name,
                        format!(
                            "fault {} is still present: {}",
                            d.code.code(),
                            d.code.advice()
                        ),
                    );
                }
                self.start_checked(
                    name,
                    *motion,
                    MotionKind::Recovery,
                    Moving::Recovering,
                    events,
                )
            }
            Command::MarkRecoveryRequired => {
                if !matches!(self.phase(), Phase::Idle | Phase::RecoveryRequired) {
                    return self.refuse(name, "only at start-up");
                }
                self.person_in_sling = true;
                if let Some(record) = self.pending_record.take() {
                    self.record = Some(record);
                }
                self.set_state(State::Rest(Rest::RecoveryRequired), events);
                Ok(self.phase())
            }
            Command::FileUnder(record) => {
                self.pending_record = Some(record);
                Ok(self.phase())
            }
        }
    }

    fn start_checked(
        &mut self,
        name: &'static str,
        motion: Motion,
        kind: MotionKind,
        phase: Moving,
        events: &mut dyn FnMut(Event),
    ) -> Result<Phase, CommandError> {
        if let Err(why) = self.at_start_of(&motion) {
            return self.refuse(name, why);
        }
        let executor = self.start_motion(motion, kind);
        self.fault = None;
        self.set_state(State::Active(Active::Motion { phase, executor }), events);
        Ok(self.phase())
    }

    fn resume(&mut self, events: &mut dyn FnMut(Event)) -> Result<Phase, CommandError> {
        let name = "resume";
        if let Some(d) = self.fault_present {
            return self.refuse(
                name,
                format!("fault {} is present: {}", d.code.code(), d.code.advice()),
            );
        }
        match &self.state {
            State::Paused { .. } => {}
            State::Held {
                cause: HoldCause::EmergencyStopReleased,
                interrupted,
            } => {
                if let Some(e) = interrupted.executor() {
                    let at = e.hold_point().pos;
                    let off = (0..AXES)
                        .filter(|i| !matches!(*i, SLEW | PITCH | YAW))
                        .map(|i| (at[i] - self.measured[i]).abs())
                        .fold(0.0, f64::max);
                    if off > RESUME_TOLERANCE_M {
                        return self.refuse(name, format!("the robot stopped {:.0} mm from its path; abort or use a recovery lowering", units::mm_from_m(off)));
                    }
                    self.monitor.reset_motion();
                }
            }
            State::Held { .. } => {
                return self.refuse(name, "after a fault the way on is a recovery lowering");
            }
            _ => return self.refuse(name, "nothing is paused"),
        }
        let from = self.phase();
        let next = match std::mem::take(&mut self.state) {
            State::Paused {
                resume_to,
                mut executor,
                ..
            } => {
                executor.resume();
                self.last_heartbeat_s = self.t_s;
                State::Active(Active::Motion {
                    phase: resume_to,
                    executor,
                })
            }
            State::Held {
                mut interrupted, ..
            } => match interrupted {
                // Holding after an abort: nothing was moving, so nothing moves again; back to
                // that hold, its transfer still stopped (the abort stands).
                Active::AbortHold { .. } => State::Active(interrupted),
                // An abort was ramping the transfer down when the stop came: the stop finished
                // the ramp, and the abort goes on to where it leads. Resuming the transfer
                // itself would carry on the motion the nurse aborted.
                Active::Motion {
                    phase: Moving::Aborting,
                    executor,
                } if executor.kind() == MotionKind::Transfer => State::StoppingForAbort {
                    to: abort_stop_of(executor.segment().map(|s| s.stage)),
                    executor,
                },
                _ => {
                    if let Some(e) = interrupted.executor_mut() {
                        e.resume();
                        self.last_heartbeat_s = self.t_s;
                    }
                    State::Active(interrupted)
                }
            },
            other => other,
        };
        self.set_state_from(from, next, events);
        Ok(self.phase())
    }

    fn abort(&mut self, events: &mut dyn FnMut(Event)) -> Result<Phase, CommandError> {
        let name = "abort";
        if matches!(self.state, State::StoppingForAbort { .. }) {
            return self.refuse(name, "already aborting");
        }
        if let State::Held {
            cause: HoldCause::Fault(code),
            ..
        } = self.state
        {
            if self.person_in_sling {
                return self.refuse(
                    name,
                    format!(
                        "a person is in the sling after fault {}: use a recovery lowering",
                        code.code()
                    ),
                );
            }
            self.set_state(State::Rest(Rest::Aborted), events);
            return Ok(self.phase());
        }
        // The transfer phase the abort interrupts, directly or under a pause or a hold.
        let under = match &self.state {
            State::Active(a) | State::Held { interrupted: a, .. } => a.phase(),
            State::Paused { resume_to, .. } => resume_to.phase(),
            _ => return self.refuse(name, "there is no transfer to abort"),
        };
        let to = match under {
            Phase::AwaitingSling => None,
            Phase::Approach => Some(AbortStop::Aborted),
            Phase::Lift => Some(AbortStop::ReturnToSource),
            Phase::SteadyTransport | Phase::Lower => Some(AbortStop::AbortHold),
            _ => return self.refuse(name, "there is no transfer to abort"),
        };
        let from = self.phase();
        let executor = match std::mem::take(&mut self.state) {
            State::Active(Active::Motion { executor, .. })
            | State::Held {
                interrupted: Active::Motion { executor, .. },
                ..
            }
            | State::Paused { executor, .. } => Some(executor),
            _ => None,
        };
        let next = match (to, executor) {
            (Some(to), Some(mut executor)) => {
                executor.pause();
                State::StoppingForAbort { to, executor }
            }
            // Nothing moves: waiting for the sling, nobody lifted.
            _ => State::Rest(Rest::Aborted),
        };
        self.set_state_from(from, next, events);
        Ok(self.phase())
    }

    /// Moves the executor on and handles what its progress means for the phase. Returns the
    /// setpoint to command, with whether to brake (the motion's clock is stopped).
    fn advance(&mut self, events: &mut dyn FnMut(Event)) -> Option<(Setpoint, bool)> {
        if matches!(
            self.state,
            State::Held { .. } | State::EmergencyStopped { .. }
        ) {
            return None;
        }
        let executor = self.state.executor_mut()?;
        let sp = executor.step(self.dt_s);
        let moved_on = executor.advance_cursor();
        let kind = executor.kind();
        let stage = executor.segment().map(|s| s.stage);
        let stopped = executor.stopped();
        let done = executor.done();
        if moved_on && kind == MotionKind::Transfer && !self.load_checked {
            // The first segment ("leave the seat") ends at rest with the person planned fully on
            // the sling: the moment to weigh them.
            self.load_checked = true;
            self.load_check_due = true;
        }
        // A transfer's phase follows its stages, except while paused or aborting.
        if moved_on
            && kind == MotionKind::Transfer
            && let Some(stage) = stage
        {
            let from = self.phase();
            let next = match std::mem::take(&mut self.state) {
                State::Active(Active::Motion { phase, executor }) if phase != Moving::Aborting => {
                    State::Active(Active::Motion {
                        phase: Moving::of_stage(stage),
                        executor,
                    })
                }
                State::Active(Active::AbortHold { executor }) => State::Active(Active::Motion {
                    phase: Moving::of_stage(stage),
                    executor,
                }),
                other => other,
            };
            self.set_state_from(from, next, events);
        }
        if stopped && matches!(self.state, State::StoppingForAbort { .. }) {
            let from = self.phase();
            let next = match std::mem::take(&mut self.state) {
                State::StoppingForAbort { to, executor } => match to {
                    AbortStop::ReturnToSource => match executor.reversed() {
                        Some(back) => State::Active(Active::Motion {
                            phase: Moving::Aborting,
                            executor: self.start_motion(back, MotionKind::ReturnToSource),
                        }),
                        None => {
                            self.person_in_sling = false;
                            State::Rest(Rest::Aborted)
                        }
                    },
                    AbortStop::AbortHold => State::Active(Active::AbortHold { executor }),
                    AbortStop::Aborted => State::Rest(Rest::Aborted),
                },
                other => other,
            };
            self.set_state_from(from, next, events);
            return Some((sp, true));
        }
        if done {
            let next = match kind {
                MotionKind::Approach => State::Active(Active::AwaitingSling),
                MotionKind::Transfer => State::Rest(Rest::Completed),
                MotionKind::ReturnToSource | MotionKind::Lowering => State::Rest(Rest::Aborted),
                MotionKind::Recovery => State::Rest(Rest::Recovered),
            };
            if kind != MotionKind::Approach {
                self.person_in_sling = false;
            }
            self.set_state(next, events);
            return Some((Setpoint::at_rest(sp.pos), true));
        }
        Some((sp, stopped))
    }

    /// Weighs the person from the measured holding forces at the measured pose and holds when
    /// the result is further from the entered weight than `load_check.margin_fraction`: a wrong
    /// entry, a sling that did not take the weight, or something else on it. Allocation-free.
    fn check_load(&mut self, frame: &SensorFrame, events: &mut dyn FnMut(Event)) {
        let Some(patient) = self.plan.as_ref().map(|p| p.request.patient) else {
            return;
        };
        let forces = frame.rods.map(|r| r.force_n);
        let measured = self
            .mechanism
            .payload_mass_from_forces_kg(&self.pose, &forces);
        // A pose the model cannot solve counts as a load nobody can vouch for.
        let kg = measured.unwrap_or(f64::NAN);
        self.measured_load_kg = Some(kg);
        let entered = patient.mass_kg();
        let off = ((kg - entered) / entered).abs();
        if !(off <= self.robot.load_check.margin_fraction) {
            self.on_fault(
                Detection {
                    code: FaultCode::LoadMismatch,
                    rod: None,
                },
                events,
            );
        }
    }

    /// Keeps the current stage's summary and emits it when the stage changes or motion ends.
    fn track_stage(&mut self, frame: &SensorFrame, events: &mut dyn FnMut(Event)) {
        let segment = self.state.executor().and_then(Executor::segment);
        let phase = self.phase();
        let now_stage = match phase {
            Phase::Held | Phase::EmergencyStopped | Phase::Paused | Phase::AbortHold => {
                self.stage.map(|s| s.stage)
            }
            _ => segment.map(|s| s.stage),
        };
        self.survey = match phase {
            Phase::Held | Phase::EmergencyStopped => None,
            _ => segment
                .and_then(|s| s.survey)
                .or(if phase == Phase::Paused {
                    self.survey
                } else {
                    None
                }),
        };
        let forces = frame.rods.map(|r| r.force_n);
        let body = self.body_angle_rad();
        match (&mut self.stage, now_stage) {
            (Some(s), Some(stage)) if s.stage == stage => {
                for (i, f) in forces.iter().enumerate() {
                    s.max_force_n[i] = s.max_force_n[i].max(*f);
                    s.min_force_n[i] = s.min_force_n[i].min(*f);
                }
                s.body_angle_rad = (s.body_angle_rad.0.min(body), s.body_angle_rad.1.max(body));
                s.end_s = self.t_s;
            }
            (current, next) => {
                if let Some(mut done) = current.take() {
                    done.end_s = self.t_s;
                    events(Event::StageEnded(done));
                }
                *current = next.map(|stage| StageSummary {
                    stage,
                    start_s: self.t_s,
                    end_s: self.t_s,
                    max_force_n: forces,
                    min_force_n: forces,
                    body_angle_rad: (body, body),
                });
            }
        }
    }
}
