//! The fault matrix: every fault kind injected in every state a transfer passes through (and
//! while paused, aborting, holding after an abort and recovering). Each case checks that the robot
//! ends held (or emergency-stopped), that the fault is recorded with its code and time, and that
//! the way on works: a recovery lowering onto a surface when someone is in the sling, an abort when
//! nobody is, a release of the emergency stop. The table of results is docs/SAFETY.md's; this test
//! fails when the two differ (`NURSEBOT_WRITE_DOCS=1 cargo test -p robot-core fault_matrix`
//! rewrites the doc's table).

use super::*;
use crate::simulation::code_for;

/// Where in a transfer a fault is injected.
#[derive(Debug, Clone, Copy)]
enum At {
    Idle,
    Approach,
    AwaitingSling,
    Lift,
    SteadyTransport,
    Lower,
    PausedInLift,
    AbortingInLift,
    AbortHold,
    Recovering,
}

impl At {
    const ALL: [At; 10] = [
        At::Idle,
        At::Approach,
        At::AwaitingSling,
        At::Lift,
        At::SteadyTransport,
        At::Lower,
        At::PausedInLift,
        At::AbortingInLift,
        At::AbortHold,
        At::Recovering,
    ];

    fn name(self) -> &'static str {
        match self {
            At::Idle => "idle",
            At::Approach => "approach",
            At::AwaitingSling => "awaiting_sling",
            At::Lift => "lift",
            At::SteadyTransport => "steady_transport",
            At::Lower => "lower",
            At::PausedInLift => "paused (in the lift)",
            At::AbortingInLift => "aborting (in the lift)",
            At::AbortHold => "abort_hold",
            At::Recovering => "recovering",
        }
    }

    /// Drives a fresh rig into this state.
    fn enter(self, rig: &mut Rig) {
        match self {
            At::Idle => {}
            At::Approach => {
                rig.start();
                rig.run_for(5.0);
            }
            At::AwaitingSling => {
                rig.start();
                rig.run_until(Phase::AwaitingSling, 60.0);
            }
            At::Lift => {
                rig.start_and_lift();
                rig.run_for(5.0);
            }
            At::SteadyTransport => {
                rig.start_and_lift();
                rig.run_until(Phase::SteadyTransport, 120.0);
                rig.run_for(3.0);
            }
            At::Lower => {
                rig.start_and_lift();
                rig.run_until(Phase::Lower, 160.0);
                rig.run_for(5.0);
            }
            At::PausedInLift => {
                rig.start_and_lift();
                rig.run_for(5.0);
                assert_eq!(rig.send(Command::Pause), Ok(Phase::Paused));
                rig.run_for(1.0);
            }
            At::AbortingInLift => {
                rig.start_and_lift();
                rig.run_for(8.0);
                assert_eq!(rig.send(Command::Abort), Ok(Phase::Aborting));
                rig.run_for(1.0);
            }
            At::AbortHold => {
                rig.start_and_lift();
                rig.run_until(Phase::SteadyTransport, 120.0);
                rig.run_for(2.0);
                assert_eq!(rig.send(Command::Abort), Ok(Phase::Aborting));
                rig.run_until(Phase::AbortHold, 10.0);
            }
            At::Recovering => {
                assert_eq!(
                    rig.send(Command::MarkRecoveryRequired),
                    Ok(Phase::RecoveryRequired)
                );
                let fraction = rig.planner.robot().planner.recovery_speed_fraction;
                let lowering = rig.lowering_from_here(SurfaceKind::Bed, fraction);
                assert_eq!(rig.send(Command::Recover(lowering)), Ok(Phase::Recovering));
                rig.run_for(2.0);
            }
        }
    }
}

/// How long a fault has to show itself and the robot to stop, s.
const SETTLE_S: f64 = 1.0;
/// A fault that matters is detected within this, s (system.md: detection within 250 ms).
const DETECT_WITHIN_S: f64 = 0.25;
/// How long a recovery lowering may take at the recovery speed, s of robot time.
const RECOVERY_MAX_S: f64 = 400.0;
/// How long a transfer is followed on after a fault that did not matter at once, s.
const FOLLOW_MAX_S: f64 = 300.0;

/// One case's result: a row of the table.
struct Case {
    at: At,
    kind: FaultKind,
    ended: Phase,
    recorded: String,
    way_on: String,
}

fn run_case(at: At, kind: FaultKind) -> Case {
    let what = format!("{} in {}", kind.spec_name(), at.name());
    let mut rig = Rig::new();
    at.enter(&mut rig);
    let before = rig.phase();
    let events_before = rig.events.len();
    let injected_s = rig.runner.next_time_s();
    rig.sim.inject(InjectedFault {
        kind,
        rod: kind.needs_rod().then_some(1),
        at_s: injected_s,
    });
    rig.run_for(SETTLE_S);
    let mut fault = first_fault(&rig, events_before);
    let mut refusal = None;
    let recorded = match fault {
        Some(f) => {
            let after_s = f.t_s - injected_s;
            assert!(
                after_s <= DETECT_WITHIN_S + 1e-9,
                "{what}: detected {after_s:.3} s after injection"
            );
            format!("`{}` at +{:.0} ms", f.code.code(), after_s * 1000.0)
        }
        None => {
            // It does not matter yet: nothing changes, and the transfer is carried on until it
            // does matter (caught then) or the transfer ends without it mattering.
            assert_eq!(rig.phase(), before, "{what}: no fault recorded but changed");
            match follow_on(&mut rig, events_before) {
                FollowOn::Caught(f) => {
                    fault = Some(f);
                    format!(
                        "`{}` at +{:.1} s, once it mattered",
                        f.code.code(),
                        f.t_s - injected_s
                    )
                }
                FollowOn::Refused(command) => {
                    refusal = Some(command);
                    format!("none; `{command}` refused while it is present")
                }
                FollowOn::Ended(phase) => format!("none: never mattered, {}", phase.name()),
            }
        }
    };
    let ended = rig.phase();
    if let Some(f) = fault {
        assert_eq!(f.code, code_for(kind), "{what}");
        assert!(f.t_s >= injected_s, "{what}");
        if ended == Phase::Idle {
            // Nothing was under way: it stays at rest, and nothing starts while it is present.
            assert_eq!(before, Phase::Idle, "{what}");
            let err = refused(rig.send(Command::Start(Box::new(rig.plan.clone()))));
            assert!(err.reason.contains("present"), "{what}: {err}");
            refusal = Some("start");
        } else {
            assert!(
                matches!(ended, Phase::Held | Phase::EmergencyStopped),
                "{what}: recorded but ended {ended:?}"
            );
        }
        assert!(rig.rods_still(), "{what}: rods still moving");
    }
    let way_on = way_on(&mut rig, &what, fault.is_some(), refusal);
    Case {
        at,
        kind,
        ended,
        recorded,
        way_on,
    }
}

fn first_fault(rig: &Rig, from: usize) -> Option<FaultRecord> {
    rig.events[from..].iter().find_map(|e| match e {
        Event::Fault(f) => Some(*f),
        _ => None,
    })
}

/// How a fault that did not matter at once turned out.
enum FollowOn {
    /// Detected once it mattered.
    Caught(FaultRecord),
    /// The next step of the transfer was refused while the fault is present.
    Refused(&'static str),
    /// The transfer ended without it ever mattering.
    Ended(Phase),
}

/// Carries the transfer on, giving each command a nurse would (start, confirm the sling, resume,
/// a lowering onto a surface after an abort in transport), until the fault is caught, a command is
/// refused because of it, or the transfer ends.
fn follow_on(rig: &mut Rig, events_from: usize) -> FollowOn {
    let ticks = (FOLLOW_MAX_S * 1000.0) as usize;
    for _ in 0..ticks {
        if let Some(f) = first_fault(rig, events_from) {
            rig.run_for(SETTLE_S);
            return FollowOn::Caught(f);
        }
        let next = match rig.phase() {
            Phase::Idle => Some(("start", Command::Start(Box::new(rig.plan.clone())))),
            Phase::AwaitingSling => Some(("confirm_sling", Command::ConfirmSling)),
            Phase::Paused => Some(("resume", Command::Resume)),
            Phase::AbortHold => {
                let speed = rig.planner.robot().planner.speed_fraction;
                let lowering = rig.lowering_from_here(SurfaceKind::Bed, speed);
                Some(("lower_onto", Command::LowerOnto(lowering)))
            }
            p @ (Phase::Completed | Phase::Aborted | Phase::Recovered) => {
                return FollowOn::Ended(p);
            }
            _ => None,
        };
        match next {
            Some((name, command)) => {
                if let Err(e) = rig.send(command) {
                    assert!(e.reason.contains("present"), "{name} refused: {e}");
                    return FollowOn::Refused(name);
                }
            }
            None => rig.step(),
        }
    }
    panic!("still {:?} after {FOLLOW_MAX_S} s", rig.phase());
}

/// Takes the way on from where the fault left the robot, and says which it was.
fn way_on(rig: &mut Rig, what: &str, faulted: bool, refusal: Option<&str>) -> String {
    rig.sim.clear_faults();
    rig.run_for(0.1);
    let mut steps = Vec::new();
    if rig.phase() == Phase::EmergencyStopped {
        let released = rig.send(Command::ReleaseEmergencyStop);
        let after = released.unwrap_or_else(|e| panic!("{what}: release refused: {e}"));
        steps.push(format!("release → {}", after.name()));
    }
    match rig.phase() {
        Phase::Held if rig.runner.engine().person_in_sling() => {
            let fraction = rig.planner.robot().planner.recovery_speed_fraction;
            let lowering = rig.lowering_from_here(SurfaceKind::Chair, fraction);
            assert_eq!(
                rig.send(Command::Recover(lowering)),
                Ok(Phase::Recovering),
                "{what}"
            );
            rig.run_until(Phase::Recovered, RECOVERY_MAX_S);
            assert!(
                matches!(rig.sim.truth().person, Some(PersonPlace::Seated(_))),
                "{what}: not seated after the recovery"
            );
            steps.push("recovery lowering → recovered, seated".into());
        }
        Phase::Held => {
            let aborted = rig.send(Command::Abort);
            assert!(
                matches!(aborted, Ok(Phase::Aborted | Phase::Aborting)),
                "{what}: abort {aborted:?}"
            );
            rig.run_until(Phase::Aborted, 60.0);
            steps.push("abort → aborted".into());
        }
        _ if !faulted && refusal.is_none() => steps.push("goes on".into()),
        _ => {}
    }
    if let Some(command) = refusal {
        // Cleared, the refused step is taken.
        let phase = rig.phase();
        let command = match command {
            "start" => Command::Start(Box::new(rig.plan.clone())),
            "confirm_sling" => Command::ConfirmSling,
            "resume" => Command::Resume,
            other => panic!("{what}: no retry for {other}"),
        };
        let r = rig.send(command);
        assert!(r.is_ok(), "{what}: after clearing, from {phase:?}: {r:?}");
        steps.push("cleared, the refused command is accepted".into());
    }
    steps.join(", then ")
}

/// docs/SAFETY.md's table of the cases.
const SAFETY_TABLE: doc_tables::DocTable<'static> = doc_tables::DocTable {
    doc: "docs/SAFETY.md",
    marker: "fault-matrix",
    origin: "generated by robot-core's fault_matrix test",
    what: "fault matrix",
    refresh: "NURSEBOT_WRITE_DOCS=1 cargo test -p robot-core fault_matrix",
};

fn table(cases: &[Case]) -> String {
    let mut out = String::from(
        "| State | Fault | Ends | Recorded (code, after injection) | Way on |\n|---|---|---|---|---|\n",
    );
    for c in cases {
        out += &format!(
            "| {} | {} | {} | {} | {} |\n",
            c.at.name(),
            c.kind.spec_name(),
            c.ended.name(),
            c.recorded,
            c.way_on
        );
    }
    out
}

#[test]
fn every_fault_in_every_state_holds_is_recorded_and_has_a_way_on() {
    let all: Vec<(At, FaultKind)> = At::ALL
        .into_iter()
        .flat_map(|at| FaultKind::ALL.into_iter().map(move |k| (at, k)))
        .collect();
    // Every case is run, and every failure reported, not just the first.
    let run = |part: &[(At, FaultKind)]| -> Vec<Result<Case, String>> {
        part.iter()
            .map(|&(at, k)| {
                std::panic::catch_unwind(|| run_case(at, k)).map_err(|e| {
                    let why = e
                        .downcast_ref::<String>()
                        .cloned()
                        .or_else(|| e.downcast_ref::<&str>().map(|s| s.to_string()))
                        .unwrap_or_default();
                    format!("{} in {}: {why}", k.spec_name(), at.name())
                })
            })
            .collect()
    };
    // Two threads: the cases are independent and each simulates up to two minutes.
    let (a, b) = all.split_at(all.len() / 2);
    let results: Vec<Result<Case, String>> = std::thread::scope(|s| {
        let first = s.spawn(|| run(a));
        let mut results = run(b);
        results.extend(first.join().expect("the first half of the matrix"));
        results
    });
    let failures: Vec<&String> = results.iter().filter_map(|r| r.as_ref().err()).collect();
    assert!(
        failures.is_empty(),
        "{} cases failed:\n{}",
        failures.len(),
        failures
            .iter()
            .map(|f| f.as_str())
            .collect::<Vec<_>>()
            .join("\n")
    );
    let mut cases: Vec<Case> = results.into_iter().filter_map(Result::ok).collect();
    cases.sort_by_key(|c| {
        (
            At::ALL.iter().position(|a| a.name() == c.at.name()),
            FaultKind::ALL.iter().position(|k| *k == c.kind),
        )
    });
    // Most of the matrix must be real detections.
    let held = cases
        .iter()
        .filter(|c| matches!(c.ended, Phase::Held | Phase::EmergencyStopped))
        .count();
    assert!(held >= 40, "{held} of {}", cases.len());

    SAFETY_TABLE
        .check(&table(&cases))
        .unwrap_or_else(|e| panic!("{e}"));
}
