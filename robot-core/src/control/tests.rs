//! The transfer state machine, driven through the real loop on the simulated robot: every
//! transition, and the refused ones.

use super::*;
use crate::config::{MechanismParams, RobotParams};
use crate::hardware::sim::{
    FaultKind, InjectedFault, PersonPlace, Scenario, SimHandle, simulated_backend,
};
use crate::plan::{Patient, Planner, Surface, SurfaceKind, TransferRequest};
use std::sync::mpsc::sync_channel;

mod fault_matrix;
mod records;

/// The simulated robot set up for the tests' transfer (a 1.70 m, 72 kg person from a chair to a
/// bed, 1.5 m away), not yet running: the plan from the parked robot, the simulated devices with
/// the plan's scenario, and an engine at rest there. Shared by these tests and the runner's.
pub(crate) struct SimulatedTransfer {
    pub(crate) planner: Planner,
    pub(crate) plan: Plan,
    pub(crate) hardware: crate::hardware::Hardware,
    pub(crate) sim: SimHandle,
    pub(crate) engine: Engine,
}

/// [`SimulatedTransfer`] with `robot`'s parameters and the shipped mechanism.
pub(crate) fn simulated_transfer(
    robot: &RobotParams,
    heartbeat_required: bool,
) -> SimulatedTransfer {
    let mechanism = MechanismParams::shipped();
    let planner = Planner::new(mechanism.clone(), robot.clone());
    let request = TransferRequest::new(
        Patient::new(1700.0, 72.0, robot).unwrap(),
        Surface::new(SurfaceKind::Chair, None, robot, "from").unwrap(),
        Surface::new(SurfaceKind::Bed, None, robot, "to").unwrap(),
        Some(1.5),
        robot,
    )
    .unwrap();
    let start = planner.parked();
    let plan = planner.plan(&request, &start).unwrap();
    let (hardware, sim) = simulated_backend(mechanism.clone(), robot.clone(), 3);
    sim.set_scenario(Scenario::from_plan(&planner, &plan));
    let engine = Engine::new(
        mechanism,
        robot.clone(),
        EngineConfig {
            rate_hz: robot.control.rate_hz,
            heartbeat_required,
        },
        start,
    );
    SimulatedTransfer {
        planner,
        plan,
        hardware,
        sim,
        engine,
    }
}

struct Rig {
    runner: Runner,
    handle: LoopHandle,
    sim: SimHandle,
    planner: Planner,
    plan: Plan,
    /// Every safety event the loop sent, in order.
    events: Vec<Event>,
    /// Every sample the stored path took, in order.
    stored: Vec<TelemetrySample>,
    /// Every map the stored path took, in order.
    stored_maps: Vec<PressureFrame>,
    /// Whether `step` takes what the stored path queued (off: a stalled recorder).
    drain_stored: bool,
}

impl Rig {
    fn new() -> Self {
        Self::with(RobotParams::shipped(), false)
    }

    fn with(robot: RobotParams, heartbeat_required: bool) -> Self {
        Self::build(robot, heartbeat_required, STORED_QUEUE_S, |_| {})
    }

    fn holding(robot: RobotParams, heartbeat_required: bool, stored_queue_s: f64) -> Self {
        Self::build(robot, heartbeat_required, stored_queue_s, |_| {})
    }

    fn with_engine(
        robot: RobotParams,
        heartbeat_required: bool,
        edit: impl FnOnce(&mut Engine),
    ) -> Self {
        Self::build(robot, heartbeat_required, STORED_QUEUE_S, edit)
    }

    fn build(
        robot: RobotParams,
        heartbeat_required: bool,
        stored_queue_s: f64,
        edit: impl FnOnce(&mut Engine),
    ) -> Self {
        let SimulatedTransfer {
            planner,
            plan,
            hardware,
            sim,
            mut engine,
        } = simulated_transfer(&robot, heartbeat_required);
        edit(&mut engine);
        let (ends, handle) = loop_channels_holding(&robot.control, stored_queue_s);
        let runner = Runner::new(
            engine,
            hardware,
            ends,
            &handle,
            robot.control.rate_hz,
            (robot.tactile.rows, robot.tactile.cols),
        )
        .unwrap();
        let mut rig = Self {
            runner,
            handle,
            sim,
            planner,
            plan,
            events: Vec::new(),
            stored: Vec::new(),
            stored_maps: Vec::new(),
            drain_stored: true,
        };
        rig.run_for(0.05);
        rig
    }

    fn send(&mut self, command: Command) -> Result<Phase, CommandError> {
        let (tx, rx) = sync_channel(1);
        self.handle
            .commands
            .try_send(CommandEnvelope::to_channel(command, tx))
            .unwrap();
        self.step();
        rx.try_recv()
            .expect("the loop answers a command in the tick it takes it")
    }

    fn step(&mut self) {
        self.runner.step();
        while self.handle.telemetry.try_recv().is_ok() {}
        while self.handle.pressure.try_recv().is_ok() {}
        while let Ok(e) = self.handle.events.try_recv() {
            self.events.push(e);
        }
        if self.drain_stored {
            self.stored.extend(self.handle.stored_telemetry.try_iter());
            self.stored_maps
                .extend(self.handle.stored_pressure.try_iter());
        }
    }

    fn phase(&self) -> Phase {
        self.runner.engine().phase()
    }

    fn run_for(&mut self, seconds: f64) {
        let ticks = (seconds * 1000.0).round() as usize;
        for _ in 0..ticks {
            self.step();
        }
    }

    /// Runs until the phase is `want`, or fails after `max_s` simulated seconds.
    fn run_until(&mut self, want: Phase, max_s: f64) {
        let ticks = (max_s * 1000.0) as usize;
        for _ in 0..ticks {
            if self.phase() == want {
                return;
            }
            self.step();
        }
        panic!("phase {:?} after {max_s} s, wanted {want:?}", self.phase());
    }

    fn start(&mut self) {
        let plan = Box::new(self.plan.clone());
        assert_eq!(self.send(Command::Start(plan)), Ok(Phase::Approach));
    }

    fn start_and_lift(&mut self) {
        self.start();
        self.run_until(Phase::AwaitingSling, 60.0);
        assert_eq!(self.send(Command::ConfirmSling), Ok(Phase::Lift));
    }

    fn rods_still(&self) -> bool {
        self.sim
            .truth()
            .rod_speeds_m_s
            .iter()
            .all(|v| v.abs() < 1e-6)
    }

    fn lowering_from_here(&self, kind: SurfaceKind, fraction: f64) -> Box<crate::plan::Motion> {
        let robot = self.planner.robot();
        let surface = Surface::new(kind, None, robot, "surface").unwrap();
        let from = self.runner.engine().measured_axes();
        let motion = self
            .planner
            .lowering(
                &from,
                &surface,
                &self.plan.request.patient,
                Stage::Lower,
                fraction,
            )
            .unwrap();
        // Bring the surface where the lowering ends.
        let end = motion.end().unwrap();
        self.sim
            .add_surface(&surface, self.planner.sling_position_m(&end));
        Box::new(motion)
    }
}

fn refused(result: Result<Phase, CommandError>) -> CommandError {
    result.expect_err("the command should be refused")
}

#[test]
fn a_whole_transfer_walks_every_stage_and_ends_completed() {
    let mut rig = Rig::new();
    assert_eq!(rig.phase(), Phase::Idle);
    rig.start();
    rig.run_until(Phase::AwaitingSling, 60.0);
    assert_eq!(rig.send(Command::ConfirmSling), Ok(Phase::Lift));
    assert!(rig.runner.engine().person_in_sling());
    rig.run_until(Phase::SteadyTransport, 60.0);
    rig.run_until(Phase::Lower, 60.0);
    rig.run_until(Phase::Completed, 60.0);
    assert!(!rig.runner.engine().person_in_sling());
    assert_eq!(rig.sim.truth().person, Some(PersonPlace::Seated(1)));
    // A new transfer may start from Completed (a plan from here).
    assert!(rig.phase().can_start());
}

#[test]
fn commands_out_of_turn_are_refused_with_the_reason() {
    let mut rig = Rig::new();
    for c in [
        Command::ConfirmSling,
        Command::Pause,
        Command::Resume,
        Command::Abort,
        Command::ReleaseEmergencyStop,
    ] {
        let err = refused(rig.send(c));
        assert_eq!(err.phase, "idle");
        assert!(!err.reason.is_empty());
    }
    let err = refused(rig.send(Command::Recover(
        rig.lowering_from_here(SurfaceKind::Bed, 0.3),
    )));
    assert!(err.reason.contains("hold"), "{err}");
    rig.start();
    let err = refused(rig.send(Command::Start(Box::new(rig.plan.clone()))));
    assert!(err.reason.contains("under way"), "{err}");
    let err = refused(rig.send(Command::ConfirmSling));
    assert!(err.reason.contains("not waiting"), "{err}");
    let err = refused(rig.send(Command::LowerOnto(
        rig.lowering_from_here(SurfaceKind::Bed, 0.3),
    )));
    assert!(err.reason.contains("abort"), "{err}");
}

#[test]
fn a_plan_made_from_somewhere_else_is_refused() {
    let mut rig = Rig::new();
    rig.start_and_lift();
    rig.run_until(Phase::Completed, 200.0);
    // The old plan starts at the parked position; the robot is now at the destination.
    let err = refused(rig.send(Command::Start(Box::new(rig.plan.clone()))));
    assert!(err.reason.contains("plan again"), "{err}");
}

#[test]
fn pause_stops_smoothly_and_resume_goes_on() {
    let mut rig = Rig::new();
    rig.start_and_lift();
    rig.run_for(3.0);
    assert_eq!(rig.send(Command::Pause), Ok(Phase::Paused));
    assert_eq!(
        rig.runner.engine().pause_cause(),
        Some(PauseCause::Requested)
    );
    rig.run_for(1.0);
    assert!(rig.rods_still());
    let err = refused(rig.send(Command::Pause));
    assert!(err.reason.contains("nothing is moving"), "{err}");
    assert_eq!(rig.send(Command::Resume), Ok(Phase::Lift));
    rig.run_until(Phase::Completed, 200.0);
}

#[test]
fn abort_before_the_lift_stops_where_it_is() {
    let mut rig = Rig::new();
    rig.start();
    rig.run_for(2.0);
    assert_eq!(rig.send(Command::Abort), Ok(Phase::Aborting));
    rig.run_until(Phase::Aborted, 5.0);
    rig.run_for(0.5);
    assert!(
        rig.sim
            .truth()
            .axis_speeds
            .to_array()
            .iter()
            .all(|v| v.abs() < 1e-6)
    );
    assert_eq!(rig.sim.truth().person, Some(PersonPlace::Seated(0)));

    let mut rig = Rig::new();
    rig.start();
    rig.run_until(Phase::AwaitingSling, 60.0);
    assert_eq!(rig.send(Command::Abort), Ok(Phase::Aborted));
}

#[test]
fn abort_during_the_lift_lowers_the_person_back_onto_the_source() {
    let mut rig = Rig::new();
    rig.start_and_lift();
    rig.run_for(12.0);
    assert_eq!(rig.sim.truth().person, Some(PersonPlace::InSling));
    assert_eq!(rig.send(Command::Abort), Ok(Phase::Aborting));
    let err = refused(rig.send(Command::Abort));
    assert!(err.reason.contains("already"), "{err}");
    rig.run_until(Phase::Aborted, 120.0);
    assert_eq!(rig.sim.truth().person, Some(PersonPlace::Seated(0)));
    assert!(!rig.runner.engine().person_in_sling());
}

#[test]
fn abort_in_transport_holds_until_a_surface_is_given_then_lowers_onto_it() {
    let mut rig = Rig::new();
    rig.start_and_lift();
    rig.run_until(Phase::SteadyTransport, 120.0);
    rig.run_for(5.0);
    assert_eq!(rig.send(Command::Abort), Ok(Phase::Aborting));
    rig.run_until(Phase::AbortHold, 5.0);
    rig.run_for(1.0);
    assert!(
        rig.sim
            .truth()
            .axis_speeds
            .to_array()
            .iter()
            .all(|v| v.abs() < 1e-6)
    );
    assert_eq!(rig.sim.truth().person, Some(PersonPlace::InSling));
    let err = refused(rig.send(Command::Resume));
    assert!(!err.reason.is_empty());
    let lowering = rig.lowering_from_here(
        SurfaceKind::Wheelchair,
        rig.planner.robot().planner.speed_fraction,
    );
    assert_eq!(rig.send(Command::LowerOnto(lowering)), Ok(Phase::Aborting));
    rig.run_until(Phase::Aborted, 120.0);
    assert_eq!(rig.sim.truth().person, Some(PersonPlace::Seated(2)));
}

#[test]
fn an_emergency_stop_acts_on_the_next_tick_and_release_never_moves() {
    let mut rig = Rig::new();
    rig.start_and_lift();
    rig.run_for(5.0);
    let before = rig.sim.truth();
    assert_eq!(
        rig.send(Command::EmergencyStop),
        Ok(Phase::EmergencyStopped)
    );
    let out = *rig.runner.last_command();
    assert!(out.brakes);
    assert!(matches!(
        out.chassis,
        crate::hardware::ChassisCommand::Stop { .. }
    ));
    assert_eq!(
        rig.runner.engine().fault().map(|f| f.code),
        Some(FaultCode::EmergencyStop)
    );
    rig.run_for(1.0);
    let stopped = rig.sim.truth();
    for i in 0..4 {
        // Rods at 7 mm/s at most stop within a millimetre.
        assert!((stopped.rod_lengths_m[i] - before.rod_lengths_m[i]).abs() < 0.002);
    }
    // Motion commands are refused while stopped; a second stop is harmless.
    assert!(rig.send(Command::Resume).is_err());
    assert_eq!(
        rig.send(Command::EmergencyStop),
        Ok(Phase::EmergencyStopped)
    );
    assert_eq!(rig.send(Command::ReleaseEmergencyStop), Ok(Phase::Held));
    rig.run_for(2.0);
    let after = rig.sim.truth();
    assert_eq!(
        after.rod_lengths_m, stopped.rod_lengths_m,
        "release must not move anything"
    );
    // Still on its path (the lift does not drive the chassis): it may resume and finish.
    assert_eq!(rig.send(Command::Resume), Ok(Phase::Lift));
    rig.run_until(Phase::Completed, 200.0);
}

/// A transfer aborted two seconds into its lowering, the abort just given. In the lowering the
/// chassis stands, so the robot stays on its path through a stop and a resume is allowed (in
/// transport the braked chassis leaves it and a resume is refused).
fn aborted_in_the_lowering() -> Rig {
    let mut rig = Rig::new();
    rig.start_and_lift();
    rig.run_until(Phase::Lower, 200.0);
    rig.run_for(2.0);
    assert_eq!(rig.send(Command::Abort), Ok(Phase::Aborting));
    rig
}

#[test]
fn an_emergency_stop_in_the_abort_hold_then_a_resume_keeps_the_transfer_aborted() {
    let mut rig = aborted_in_the_lowering();
    rig.run_until(Phase::AbortHold, 5.0);
    let held = rig.sim.truth();
    assert_eq!(
        rig.send(Command::EmergencyStop),
        Ok(Phase::EmergencyStopped)
    );
    rig.run_for(0.5);
    assert_eq!(rig.send(Command::ReleaseEmergencyStop), Ok(Phase::Held));
    // The resume goes back to the abort's hold, and nothing moves: the abort stands.
    assert_eq!(rig.send(Command::Resume), Ok(Phase::AbortHold));
    rig.run_for(10.0);
    assert_eq!(rig.phase(), Phase::AbortHold);
    let after = rig.sim.truth();
    for i in 0..4 {
        assert!(
            (after.rod_lengths_m[i] - held.rod_lengths_m[i]).abs() < 1e-6,
            "rod {i} moved after the resume"
        );
    }
    assert!((after.axes.chassis_m - held.axes.chassis_m).abs() < 1e-6);
    // The way on is still a lowering onto a surface.
    let lowering = rig.lowering_from_here(
        SurfaceKind::Wheelchair,
        rig.planner.robot().planner.speed_fraction,
    );
    assert_eq!(rig.send(Command::LowerOnto(lowering)), Ok(Phase::Aborting));
    rig.run_until(Phase::Aborted, 120.0);
}

#[test]
fn an_emergency_stop_while_an_abort_slows_the_lowering_then_a_resume_finishes_the_abort() {
    let mut rig = aborted_in_the_lowering();
    // The stop lands while the abort still ramps the transfer down.
    rig.step();
    assert_eq!(rig.phase(), Phase::Aborting);
    assert_eq!(
        rig.send(Command::EmergencyStop),
        Ok(Phase::EmergencyStopped)
    );
    rig.run_for(0.5);
    assert_eq!(rig.send(Command::ReleaseEmergencyStop), Ok(Phase::Held));
    let stopped = rig.sim.truth();
    rig.send(Command::Resume)
        .expect("a resume after the release");
    // The abort goes on to its hold; the transfer does not carry on to completion.
    rig.run_until(Phase::AbortHold, 5.0);
    rig.run_for(10.0);
    assert_eq!(rig.phase(), Phase::AbortHold);
    let after = rig.sim.truth();
    for i in 0..4 {
        // The abort's ramp from a stop moves nothing; the lowering carrying on would.
        assert!(
            (after.rod_lengths_m[i] - stopped.rod_lengths_m[i]).abs() < 0.002,
            "rod {i} moved on after the resume: {} m to {} m",
            stopped.rod_lengths_m[i],
            after.rod_lengths_m[i]
        );
    }
    assert!((after.axes.lift_m - stopped.axes.lift_m).abs() < 0.002);
}

#[test]
fn the_emergency_stop_button_must_be_released_by_hand_first() {
    let mut rig = Rig::new();
    rig.start();
    rig.run_for(1.0);
    let t = rig.runner.next_time_s();
    rig.sim.inject(InjectedFault {
        kind: FaultKind::EmergencyStop,
        rod: None,
        at_s: t,
    });
    rig.step();
    assert_eq!(rig.phase(), Phase::EmergencyStopped);
    let err = refused(rig.send(Command::ReleaseEmergencyStop));
    assert!(err.reason.contains("twist"), "{err}");
    rig.sim.clear_faults();
    assert_eq!(rig.send(Command::ReleaseEmergencyStop), Ok(Phase::Held));
}

#[test]
fn an_emergency_stop_with_nothing_moving_returns_to_rest_on_release() {
    let mut rig = Rig::new();
    assert_eq!(
        rig.send(Command::EmergencyStop),
        Ok(Phase::EmergencyStopped)
    );
    let err = refused(rig.send(Command::Start(Box::new(rig.plan.clone()))));
    assert!(!err.reason.is_empty());
    assert_eq!(rig.send(Command::ReleaseEmergencyStop), Ok(Phase::Idle));
}

#[test]
fn a_fault_holds_and_only_a_recovery_lowering_goes_on() {
    let mut rig = Rig::new();
    rig.start_and_lift();
    rig.run_until(Phase::SteadyTransport, 120.0);
    rig.run_for(5.0);
    let t = rig.runner.next_time_s();
    rig.sim.inject(InjectedFault {
        kind: FaultKind::Overload,
        rod: Some(3),
        at_s: t,
    });
    rig.run_for(0.1);
    assert_eq!(rig.phase(), Phase::Held);
    assert_eq!(
        rig.runner.engine().hold_cause(),
        Some(HoldCause::Fault(FaultCode::Overload))
    );
    let fault = rig.runner.engine().fault().unwrap();
    assert_eq!((fault.code, fault.rod), (FaultCode::Overload, Some(3)));
    let err = refused(rig.send(Command::Resume));
    assert!(err.reason.contains("recovery"), "{err}");
    let err = refused(rig.send(Command::Abort));
    assert!(err.reason.contains("recovery"), "{err}");
    rig.run_for(1.0);
    // The overload is still there: recovery is refused until it is cleared.
    let err = refused(rig.send(Command::Recover(
        rig.lowering_from_here(SurfaceKind::Bed, 0.3),
    )));
    assert!(err.reason.contains("still present"), "{err}");
    rig.sim.clear_faults();
    rig.run_for(0.1);
    let fraction = rig.planner.robot().planner.recovery_speed_fraction;
    assert_eq!(
        rig.send(Command::Recover(
            rig.lowering_from_here(SurfaceKind::Bed, fraction)
        )),
        Ok(Phase::Recovering)
    );
    rig.run_until(Phase::Recovered, 300.0);
    assert!(matches!(
        rig.sim.truth().person,
        Some(PersonPlace::Seated(_))
    ));
}

#[test]
fn a_fault_before_anyone_is_in_the_sling_can_be_aborted() {
    let mut rig = Rig::new();
    rig.start();
    rig.run_for(2.0);
    let t = rig.runner.next_time_s();
    rig.sim.inject(InjectedFault {
        kind: FaultKind::VisionLost,
        rod: None,
        at_s: t,
    });
    rig.run_for(0.5);
    assert_eq!(rig.phase(), Phase::Held);
    let err = refused(rig.send(Command::Recover(
        rig.lowering_from_here(SurfaceKind::Chair, 0.3),
    )));
    assert!(err.reason.contains("nobody"), "{err}");
    assert_eq!(rig.send(Command::Abort), Ok(Phase::Aborted));
}

#[test]
fn a_lapsed_heartbeat_pauses_and_a_fresh_one_resumes() {
    let mut rig = Rig::with(RobotParams::shipped(), true);
    rig.start();
    for _ in 0..20 {
        rig.run_for(0.2);
        rig.send(Command::Heartbeat).unwrap();
    }
    assert_eq!(rig.phase(), Phase::Approach);
    rig.run_for(0.6);
    assert_eq!(rig.phase(), Phase::Paused);
    assert_eq!(
        rig.runner.engine().pause_cause(),
        Some(PauseCause::HeartbeatLapse)
    );
    // The lapse is a safety record of its own, not only a phase change.
    assert!(rig.events.iter().any(|e| matches!(
        e,
        Event::Paused {
            cause: PauseCause::HeartbeatLapse,
            ..
        }
    )));
    rig.run_for(1.0);
    assert!(
        rig.sim
            .truth()
            .axis_speeds
            .to_array()
            .iter()
            .all(|v| v.abs() < 1e-6)
    );
    assert_eq!(rig.send(Command::Resume), Ok(Phase::Approach));
    assert_eq!(
        rig.send(Command::RequireHeartbeat(false)),
        Ok(Phase::Approach)
    );
    rig.run_until(Phase::AwaitingSling, 60.0);
}

#[test]
fn recovery_required_at_start_up_leads_to_a_recovery_lowering() {
    let mut rig = Rig::new();
    assert_eq!(
        rig.send(Command::MarkRecoveryRequired),
        Ok(Phase::RecoveryRequired)
    );
    assert!(
        refused(rig.send(Command::Start(Box::new(rig.plan.clone()))))
            .reason
            .contains("held")
    );
    assert!(rig.runner.engine().person_in_sling());
    let lowering = rig.lowering_from_here(SurfaceKind::Bed, 0.3);
    assert_eq!(rig.send(Command::Recover(lowering)), Ok(Phase::Recovering));
    rig.run_until(Phase::Recovered, 300.0);
}

#[test]
fn telemetry_drops_are_counted_when_nobody_reads() {
    let mut rig = Rig::new();
    let capacity = rig.planner.robot().control.telemetry_queue as u64;
    for _ in 0..(capacity + 100) {
        rig.runner.step();
    }
    let stats = rig.handle.counters.stats();
    assert_eq!(stats.telemetry_dropped, 100);
    assert!(stats.ticks > capacity);
}

#[test]
fn abort_while_paused_follows_the_stage_it_paused_in() {
    let mut rig = Rig::new();
    rig.start_and_lift();
    rig.run_until(Phase::SteadyTransport, 120.0);
    rig.run_for(5.0);
    assert_eq!(rig.send(Command::Pause), Ok(Phase::Paused));
    rig.run_for(1.0);
    assert_eq!(rig.send(Command::Abort), Ok(Phase::Aborting));
    rig.run_until(Phase::AbortHold, 2.0);
    let err = refused(rig.send(Command::Pause));
    assert!(!err.reason.is_empty());
}

#[test]
fn the_loop_keeps_running_against_a_clock_until_told_to_stop() {
    use std::sync::atomic::{AtomicBool, Ordering};
    let mut rig = Rig::new();
    let stop = std::sync::Arc::new(AtomicBool::new(false));
    let counters = rig.handle.counters.clone();
    let watcher = {
        let stop = stop.clone();
        let counters = counters.clone();
        std::thread::spawn(move || {
            while counters.ticks.load(Ordering::Relaxed) < 5_000 {
                std::thread::yield_now();
            }
            stop.store(true, Ordering::Relaxed);
        })
    };
    let mut clock = SimulatedClock::default();
    rig.runner.run(&mut clock, &stop);
    watcher.join().unwrap();
    let stats = counters.stats();
    assert!(stats.ticks >= 5_000);
    // A simulated clock is never late.
    assert_eq!(stats.deadline_misses, 0);
    assert_eq!(stats.lateness_max_ns, 0);
    assert_eq!(stats.lateness_p99_ns, LATENESS_BUCKET_NS);
    assert_eq!(rig.runner.snapshot().tick, stats.ticks);
}

#[test]
fn a_command_is_answered_only_after_the_state_it_caused_is_published() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::time::Duration;
    let Rig {
        mut runner, handle, ..
    } = Rig::new();
    let stop = Arc::new(AtomicBool::new(false));
    let running = stop.clone();
    let loop_thread = std::thread::spawn(move || {
        while !running.load(Ordering::Relaxed) {
            runner.step();
        }
    });
    let send = |command: Command| {
        let (tx, rx) = sync_channel(1);
        handle
            .commands
            .send(CommandEnvelope::to_channel(command, tx))
            .unwrap();
        rx.recv_timeout(Duration::from_secs(5)).unwrap()
    };
    // A client that hears "accepted" and reads the state at once must see what it caused.
    for _ in 0..200 {
        assert_eq!(send(Command::EmergencyStop), Ok(Phase::EmergencyStopped));
        assert_eq!(handle.snapshot.read().phase(), Phase::EmergencyStopped);
        assert_eq!(send(Command::ReleaseEmergencyStop), Ok(Phase::Idle));
        assert_eq!(handle.snapshot.read().phase(), Phase::Idle);
        while handle.events.try_recv().is_ok() {}
    }
    stop.store(true, Ordering::Relaxed);
    loop_thread.join().unwrap();
}

#[test]
fn a_transfer_that_would_overrun_a_rods_duty_budget_is_refused_naming_the_rod_and_the_wait() {
    let robot = RobotParams::shipped();
    let probe = Rig::new();
    let needed = probe.plan.rod_on_time_s;
    assert!(needed.iter().all(|s| *s > 0.0), "{needed:?}");
    let max = robot.duty.on_time_max_s;
    // Rod 3 has 5 s less left than the transfer needs.
    let mut used = [0.0; 4];
    used[2] = max - needed[2] + 5.0;
    let mut rig = Rig::with_engine(robot.clone(), false, |e| e.set_duty_used(used));
    let err = refused(rig.send(Command::Start(Box::new(rig.plan.clone()))));
    assert!(err.reason.contains("rod 3"), "{err}");
    assert!(err.reason.contains("wait"), "{err}");
    // Nothing moved.
    assert_eq!(rig.phase(), Phase::Idle);
    // With the budget to spare, the same plan starts.
    let mut rig = Rig::with_engine(robot, false, |e| e.set_duty_used([0.0; 4]));
    rig.start();
}

#[test]
fn a_transfer_uses_each_rods_duty_budget_by_its_on_time() {
    let mut rig = Rig::new();
    assert_eq!(rig.runner.engine().duty().used_s(), [0.0; 4]);
    rig.start_and_lift();
    rig.run_until(Phase::Completed, 120.0);
    let used = rig.runner.engine().duty().used_s();
    let planned = rig.plan.rod_on_time_s;
    for i in 0..4 {
        // On-time used as planned, less what the rods recovered while still (the wait for the
        // sling, the pauses between segments), and a little servo tail.
        assert!(
            used[i] > 0.5 * planned[i],
            "rod {}: {used:?} vs {planned:?}",
            i + 1
        );
        assert!(
            used[i] <= planned[i] + 1.0,
            "rod {}: {used:?} vs {planned:?}",
            i + 1
        );
    }
    // The snapshot carries it for the server.
    let frame = crate::hardware::SensorFrame::new(16, 10);
    assert_eq!(rig.runner.engine().snapshot(&frame).duty_used_s, used);
}
