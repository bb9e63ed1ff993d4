//! One whole transfer on the simulated robot in simulated time: plan it, run the control loop as
//! fast as it goes, play the nurse (confirm the sling when asked), inject faults, and report what
//! the robot did: outcome, stage timings, rod and joint extremes, body angle, back-pressure
//! statistics, and for a fault when it was detected, how soon everything was told to stop and
//! when everything was at rest. The report's rod and joint figures are the simulated world's true
//! values; its pressure figures are what the robot measured.

use crate::config::{MechanismParams, RobotParams};
use crate::control::{Command, FaultCode};
use crate::control::{
    CommandEnvelope, Engine, EngineConfig, Event, FaultRecord, LoopHandle, Phase, Runner,
    TelemetrySample, loop_channels,
};
use crate::hardware::ChassisCommand;
use crate::hardware::sim::{FaultKind, InjectedFault, Scenario, SimHandle};
use crate::hardware::world::PersonDraw;
use crate::mechanism::{LEGS, Mechanism};
use crate::plan::{PlanError, Planner, Stage, TransferRequest};
use crate::tactile::{StageStats, SurveyStage};
use std::sync::mpsc::Receiver;

/// Simulated time the run goes on after the transfer ends, s (ours).
const SETTLE_S: f64 = 0.5;
/// Simulated time the run watches a held robot after it came to rest, s (ours).
const WATCH_AFTER_REST_S: f64 = 1.0;
/// Margin beyond the planned duration before a run is called incomplete, s (ours).
const TIMEOUT_MARGIN_S: f64 = 60.0;
/// Arc length per radian of slewing counted as motion, m (ours: at a 1 m radius).
const SLEW_M_PER_RAD: f64 = 1.0;
/// Chassis speed command that counts as moving, m/s (as the monitor counts it).
const CHASSIS_MOVING_M_S: f64 = 0.001;

/// The code the robot should record for an injected fault kind.
pub fn code_for(kind: FaultKind) -> FaultCode {
    match kind {
        FaultKind::RodStall => FaultCode::RodStall,
        FaultKind::Overload => FaultCode::Overload,
        FaultKind::EncoderDropout => FaultCode::EncoderDropout,
        FaultKind::PressureDropout => FaultCode::PressureDropout,
        FaultKind::VisionLost => FaultCode::VisionLost,
        FaultKind::Obstacle => FaultCode::Obstacle,
        FaultKind::EmergencyStop => FaultCode::EmergencyStop,
        FaultKind::DeviceTimeout => FaultCode::DeviceTimeout,
        FaultKind::DeviceFault => FaultCode::DeviceFault,
        FaultKind::DeviceDisconnected => FaultCode::DeviceDisconnected,
        FaultKind::DeviceStale => FaultCode::DeviceStale,
    }
}

/// What to simulate.
#[derive(Debug, Clone, PartialEq)]
pub struct SimulationSpec {
    /// Who, from where, to where.
    pub request: TransferRequest,
    /// Noise seed.
    pub seed: u64,
    /// Faults to inject.
    pub faults: Vec<InjectedFault>,
    /// Loop rate, Hz.
    pub rate_hz: f64,
    /// How the real person differs from the request's ([`PersonDraw::for_seed`] for a varied
    /// person, [`PersonDraw::as_entered`] for exactly the one entered).
    pub person: PersonDraw,
}

/// How the run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// The person is on the destination.
    Completed,
    /// The robot is held (a fault or an emergency stop).
    Held,
    /// The planner refused the transfer.
    Refused,
    /// The transfer was aborted.
    Aborted,
    /// Time ran out without any of those (a bug if it happens).
    Incomplete,
}

impl Outcome {
    /// The name used in reports.
    pub fn name(self) -> &'static str {
        match self {
            Self::Completed => "completed",
            Self::Held => "held",
            Self::Refused => "refused",
            Self::Aborted => "aborted",
            Self::Incomplete => "incomplete",
        }
    }
}

/// What happened to the first injected fault.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FaultReport {
    /// The code the robot recorded (the injected kind's code if it recorded none).
    pub code: &'static str,
    /// Its rod (1–4), if any.
    pub rod: Option<usize>,
    /// When it was injected, s.
    pub injected_at_s: f64,
    /// When it first mattered: at once for most kinds; a stalled rod once it is commanded to move;
    /// lost vision once vision is needed; an obstacle once the chassis is to move.
    pub matters_at_s: Option<f64>,
    /// When the robot detected it, s.
    pub detected_at_s: Option<f64>,
    /// Ticks from detection until every axis was commanded to stop.
    pub stop_commanded_within_ticks: Option<u64>,
    /// When every axis was at rest, s.
    pub at_rest_at_s: Option<f64>,
}

/// A stage's start and end.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StageTiming {
    /// The stage.
    pub stage: Stage,
    /// Start, s.
    pub start_s: f64,
    /// End, s.
    pub end_s: f64,
}

/// Rod extremes over the run (true values).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RodReport {
    /// Largest force per rod, N.
    pub max_force_n: [f64; LEGS],
    /// Smallest force per rod, N.
    pub min_force_n: [f64; LEGS],
    /// Largest speed of any rod, m/s.
    pub max_speed_m_s: f64,
    /// Largest change of any rod's force between consecutive ticks, N.
    pub max_force_step_n: f64,
    /// Shortest length per rod, m.
    pub min_length_m: [f64; LEGS],
    /// Longest length per rod, m.
    pub max_length_m: [f64; LEGS],
}

/// The report of one run.
#[derive(Debug, Clone, PartialEq)]
pub struct SimulationReport {
    /// How it ended.
    pub outcome: Outcome,
    /// Why the planner refused, when it did.
    pub refused: Option<String>,
    /// The first injected fault's story.
    pub fault: Option<FaultReport>,
    /// Every fault the robot recorded.
    pub faults_detected: Vec<FaultRecord>,
    /// Total rod and axis travel after every axis came to rest, m.
    pub motion_after_rest_m: f64,
    /// Loop rate, Hz.
    pub rate_hz: f64,
    /// Ticks run.
    pub ticks: u64,
    /// Simulated time, s.
    pub sim_time_s: f64,
    /// Stage timings.
    pub stages: Vec<StageTiming>,
    /// Rod extremes.
    pub rods: RodReport,
    /// Largest U or S joint angle, rad.
    pub max_joint_rad: f64,
    /// Smallest and largest body angle in steady transport, rad.
    pub body_angle_steady_rad: Option<(f64, f64)>,
    /// Back-pressure statistics per survey stage.
    pub pressure: Vec<(SurveyStage, StageStats)>,
    /// Telemetry samples dropped.
    pub telemetry_dropped: u64,
    /// The plan's motion time, s (without the wait for the sling).
    pub planned_duration_s: f64,
    /// How the simulated person differed from the entered one.
    pub person: PersonDraw,
    /// The carried mass the robot measured from its rod forces at the load check, kg.
    pub measured_load_kg: Option<f64>,
}

/// A prepared run.
pub struct Simulation {
    runner: Runner,
    handle: LoopHandle,
    sim: SimHandle,
    spec: SimulationSpec,
    mechanism: Mechanism,
    robot: RobotParams,
    planned_duration_s: f64,
    telemetry: Option<Receiver<TelemetrySample>>,
}

/// A refused run's report.
fn refused_report(spec: &SimulationSpec, error: &PlanError) -> SimulationReport {
    SimulationReport {
        outcome: Outcome::Refused,
        refused: Some(error.to_string()),
        fault: None,
        faults_detected: Vec::new(),
        motion_after_rest_m: 0.0,
        rate_hz: spec.rate_hz,
        ticks: 0,
        sim_time_s: 0.0,
        stages: Vec::new(),
        rods: RodReport {
            max_force_n: [0.0; LEGS],
            min_force_n: [0.0; LEGS],
            max_speed_m_s: 0.0,
            max_force_step_n: 0.0,
            min_length_m: [0.0; LEGS],
            max_length_m: [0.0; LEGS],
        },
        max_joint_rad: 0.0,
        body_angle_steady_rad: None,
        pressure: Vec::new(),
        telemetry_dropped: 0,
        planned_duration_s: 0.0,
        person: spec.person,
        measured_load_kg: None,
    }
}

impl Simulation {
    /// Plans the transfer and prepares the simulated robot; a refused plan gives its report.
    pub fn new(
        mechanism: &MechanismParams,
        robot: &RobotParams,
        spec: SimulationSpec,
    ) -> Result<Self, Box<SimulationReport>> {
        let mut robot = robot.clone();
        robot.control.rate_hz = spec.rate_hz;
        let planner = Planner::new(mechanism.clone(), robot.clone());
        let start = planner.parked();
        let plan = planner
            .plan(&spec.request, &start)
            .map_err(|e| Box::new(refused_report(&spec, &e)))?;
        let (hardware, sim) = match crate::hardware::build(mechanism, &robot, spec.seed) {
            (hardware, Some(sim)) => (hardware, sim),
            (_, None) => {
                let why = PlanError::InvalidInput {
                    field: "hardware.backend".into(),
                    value: 0.0,
                    limit: "simulate needs the simulated backend".into(),
                };
                return Err(Box::new(refused_report(&spec, &why)));
            }
        };
        sim.set_scenario(Scenario::from_plan(&planner, &plan).with_person(spec.person));
        for f in &spec.faults {
            sim.inject(*f);
        }
        let engine = Engine::new(
            mechanism.clone(),
            robot.clone(),
            EngineConfig {
                rate_hz: spec.rate_hz,
                heartbeat_required: false,
            },
            start,
        );
        let (ends, handle) = loop_channels(&robot.control);
        let size = (robot.tactile.rows, robot.tactile.cols);
        let runner =
            Runner::new(engine, hardware, ends, &handle, spec.rate_hz, size).map_err(|e| {
                Box::new(refused_report(
                    &spec,
                    &PlanError::InvalidInput {
                        field: "hardware".into(),
                        value: 0.0,
                        limit: e.to_string(),
                    },
                ))
            })?;
        let planned_duration_s = plan.duration_s();
        // The start command is the first thing the loop sees.
        let _ = handle
            .commands
            .try_send(CommandEnvelope::fire(Command::Start(Box::new(plan))));
        let mut handle = handle;
        // Telemetry is the caller's to take; pressure maps are not kept by a simulation run.
        // A dropped receiver makes the loop's sends fail as disconnected, which is not a drop.
        let telemetry =
            std::mem::replace(&mut handle.telemetry, std::sync::mpsc::sync_channel(1).1);
        handle.pressure = std::sync::mpsc::sync_channel(1).1;
        Ok(Self {
            runner,
            handle,
            sim,
            spec,
            mechanism: Mechanism::new(mechanism.clone()),
            robot,
            planned_duration_s,
            telemetry: Some(telemetry),
        })
    }

    /// Takes the telemetry stream (every tick's sample). Without this, telemetry is not kept.
    pub fn take_telemetry(&mut self) -> Option<Receiver<TelemetrySample>> {
        self.telemetry.take()
    }

    /// A handle on the simulated world.
    pub fn world(&self) -> &SimHandle {
        &self.sim
    }

    /// Runs the transfer to its end and reports.
    pub fn run(mut self) -> SimulationReport {
        drop(self.telemetry.take());
        let rate = self.spec.rate_hz;
        let dt = 1.0 / rate;
        let faults_cfg = self.robot.faults.clone();
        let rest_speed = faults_cfg.rest_speed_m_s;
        let stall_speed = faults_cfg.stall_min_speed_m_s;
        let confirm_delay = self.robot.simulation.sling_confirm_delay_s;
        let timeout = self.planned_duration_s + confirm_delay + TIMEOUT_MARGIN_S;
        let first_fault = self
            .spec
            .faults
            .iter()
            .copied()
            .min_by(|a, b| a.at_s.total_cmp(&b.at_s));

        let mut report = refused_report(
            &self.spec,
            &PlanError::InvalidInput {
                field: String::new(),
                value: 0.0,
                limit: String::new(),
            },
        );
        report.outcome = Outcome::Incomplete;
        report.refused = None;
        report.planned_duration_s = self.planned_duration_s;
        let mut rods = RodReport {
            max_force_n: [f64::MIN; LEGS],
            min_force_n: [f64::MAX; LEGS],
            max_speed_m_s: 0.0,
            max_force_step_n: 0.0,
            min_length_m: [f64::MAX; LEGS],
            max_length_m: [f64::MIN; LEGS],
        };
        let mut fault = first_fault.map(|f| FaultReport {
            code: code_for(f.kind).code(),
            rod: f.rod,
            injected_at_s: f.at_s,
            matters_at_s: None,
            detected_at_s: None,
            stop_commanded_within_ticks: None,
            at_rest_at_s: None,
        });
        let mut detected_tick: Option<u64> = None;
        let mut awaiting_since: Option<f64> = None;
        let mut confirmed = false;
        let mut stages: Vec<StageTiming> = Vec::new();
        let mut body_steady: Option<(f64, f64)> = None;
        let mut max_joint: f64 = 0.0;
        let mut last_forces: Option<[f64; LEGS]> = None;
        let mut last_truth = self.sim.truth();
        let mut at_rest_since: Option<f64> = None;
        let mut ended_at: Option<f64> = None;
        let mut motion_after_rest_m = 0.0;
        let mut tick: u64 = 0;

        loop {
            // What the robot was doing as this tick began: whether a fault matters is judged on it.
            let before_out = *self.runner.last_command();
            let before_phase = self.runner.engine().phase();
            let before_stage = self.runner.engine().stage();
            self.runner.step();
            tick += 1;
            let t = tick as f64 * dt;
            while let Ok(event) = self.handle.events.try_recv() {
                match event {
                    Event::Fault(record) => {
                        if detected_tick.is_none()
                            && fault.is_some()
                            && first_fault.is_some_and(|f| record.t_s + 1e-9 >= f.at_s)
                        {
                            detected_tick = Some(record.tick);
                            if let Some(f) = fault.as_mut() {
                                f.detected_at_s = Some(record.t_s);
                                f.code = record.code.code();
                                f.rod = record.rod.or(f.rod);
                            }
                        }
                        report.faults_detected.push(record);
                    }
                    Event::StageEnded(s) => stages.push(StageTiming {
                        stage: s.stage,
                        start_s: s.start_s,
                        end_s: s.end_s,
                    }),
                    _ => {}
                }
            }
            let engine = self.runner.engine();
            let phase = engine.phase();
            let out = *self.runner.last_command();

            // The nurse: confirms the sling a while after the robot asks.
            if phase == Phase::AwaitingSling && !confirmed {
                let since = *awaiting_since.get_or_insert(t);
                if t - since >= confirm_delay {
                    let _ = self
                        .handle
                        .commands
                        .try_send(CommandEnvelope::fire(Command::ConfirmSling));
                    confirmed = true;
                }
            }

            // When the first fault first matters.
            if let (Some(f), Some(report_f)) = (first_fault, fault.as_mut()) {
                if report_f.matters_at_s.is_none() && t + 1e-9 >= f.at_s {
                    let matters = match f.kind {
                        FaultKind::RodStall => f
                            .rod
                            .is_some_and(|r| before_out.rods[r - 1].speed_m_s.abs() > stall_speed),
                        FaultKind::VisionLost => {
                            before_phase.is_motion()
                                && before_phase != Phase::Paused
                                && before_stage.is_some_and(|s| s != Stage::Lift)
                        }
                        FaultKind::Obstacle => {
                            matches!(before_out.chassis, ChassisCommand::Track { speed_m_s, .. } if speed_m_s.abs() > CHASSIS_MOVING_M_S)
                                || self.sim.truth().axis_speeds.chassis_m_s.abs()
                                    > CHASSIS_MOVING_M_S
                        }
                        _ => true,
                    };
                    if matters {
                        report_f.matters_at_s = Some(t);
                    }
                }
                if let (Some(d), None) = (detected_tick, report_f.stop_commanded_within_ticks)
                    && out.brakes
                    && matches!(out.chassis, ChassisCommand::Stop { .. })
                {
                    report_f.stop_commanded_within_ticks = Some(tick.saturating_sub(d));
                }
            }

            // The world's truth.
            let truth = self.sim.truth();
            for i in 0..LEGS {
                rods.max_force_n[i] = rods.max_force_n[i].max(truth.rod_forces_n[i]);
                rods.min_force_n[i] = rods.min_force_n[i].min(truth.rod_forces_n[i]);
                rods.max_speed_m_s = rods.max_speed_m_s.max(truth.rod_speeds_m_s[i].abs());
                rods.min_length_m[i] = rods.min_length_m[i].min(truth.rod_lengths_m[i]);
                rods.max_length_m[i] = rods.max_length_m[i].max(truth.rod_lengths_m[i]);
                if let Some(prev) = last_forces {
                    rods.max_force_step_n = rods
                        .max_force_step_n
                        .max((truth.rod_forces_n[i] - prev[i]).abs());
                }
            }
            last_forces = Some(truth.rod_forces_n);
            let legs = self.mechanism.inverse_kinematics(&truth.pose);
            for i in 0..LEGS {
                max_joint = max_joint.max(legs.u_joint_rad[i]).max(legs.s_joint_rad[i]);
            }
            if phase == Phase::SteadyTransport {
                let body = self.mechanism.body_angle_rad(truth.pose.pitch_rad());
                body_steady =
                    Some(body_steady.map_or((body, body), |(lo, hi)| (lo.min(body), hi.max(body))));
            }

            // Rest and motion after it.
            let held = matches!(phase, Phase::Held | Phase::EmergencyStopped);
            if held {
                let still = truth.rod_speeds_m_s.iter().all(|v| v.abs() < rest_speed)
                    && truth
                        .axis_speeds
                        .to_array()
                        .iter()
                        .all(|v| v.abs() < rest_speed);
                if still && at_rest_since.is_none() {
                    at_rest_since = Some(t);
                    if let Some(f) = fault.as_mut() {
                        f.at_rest_at_s.get_or_insert(t);
                    }
                } else if at_rest_since.is_some() {
                    let mut travel = 0.0;
                    for i in 0..LEGS {
                        travel += (truth.rod_lengths_m[i] - last_truth.rod_lengths_m[i]).abs();
                    }
                    let (now, was) = (truth.axes, last_truth.axes);
                    for (a, b) in [
                        (now.chassis_m, was.chassis_m),
                        (now.slide_m, was.slide_m),
                        (now.lift_m, was.lift_m),
                    ] {
                        travel += (a - b).abs();
                    }
                    travel += (now.slew_rad - was.slew_rad).abs() * SLEW_M_PER_RAD;
                    motion_after_rest_m += travel;
                }
            }
            last_truth = truth;

            let end = match phase {
                Phase::Completed => Some((Outcome::Completed, SETTLE_S)),
                Phase::Aborted | Phase::Recovered => Some((Outcome::Aborted, SETTLE_S)),
                Phase::Held | Phase::EmergencyStopped if at_rest_since.is_some() => {
                    Some((Outcome::Held, WATCH_AFTER_REST_S))
                }
                _ => None,
            };
            if let Some((outcome, wait)) = end {
                let since = *ended_at.get_or_insert(at_rest_since.unwrap_or(t));
                if t - since >= wait {
                    report.outcome = outcome;
                    break;
                }
            } else {
                ended_at = None;
            }
            if t > timeout {
                report.outcome = Outcome::Incomplete;
                break;
            }
        }
        if let Some(current) = self.runner.engine().stage() {
            let start = stages.last().map_or(0.0, |s| s.end_s);
            stages.push(StageTiming {
                stage: current,
                start_s: start,
                end_s: tick as f64 * dt,
            });
        }
        // Approach timings come from the engine's stage summaries; keep the first of each stage
        // in order (a return or recovery may add more).
        report.stages = stages;
        report.fault = fault;
        report.rods = rods;
        report.max_joint_rad = max_joint;
        report.body_angle_steady_rad = body_steady;
        report.motion_after_rest_m = motion_after_rest_m;
        report.ticks = tick;
        report.sim_time_s = tick as f64 * dt;
        report.pressure = SurveyStage::ALL
            .into_iter()
            .filter_map(|s| self.runner.engine().comfort_stats(s).map(|st| (s, st)))
            .collect();
        report.telemetry_dropped = self.handle.counters.stats().telemetry_dropped;
        report.measured_load_kg = self.runner.engine().measured_load_kg();
        report
    }
}
