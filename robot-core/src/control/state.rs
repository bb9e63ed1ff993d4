//! The engine's state between ticks: one enum whose variants carry exactly what each state needs
//! (the motion under way, what a pause, a hold or an emergency stop interrupted, and why), so a
//! combination that cannot happen — a pause cause while held, an abort pending while paused, a
//! motion phase with no motion — cannot be built. The transitions are the engine's
//! (`engine.rs`); the [`Phase`] users see is read from the state.

use super::executor::Executor;
use super::{HoldCause, PauseCause, Phase};
use crate::plan::Stage;

/// A phase with no motion and nothing to go back to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Rest {
    /// No transfer yet.
    Idle,
    /// Started after an unclean shutdown with a person possibly in the sling.
    RecoveryRequired,
    /// The person is on the destination.
    Completed,
    /// The transfer was aborted.
    Aborted,
    /// A recovery lowering finished.
    Recovered,
}

impl Rest {
    fn phase(self) -> Phase {
        match self {
            Self::Idle => Phase::Idle,
            Self::RecoveryRequired => Phase::RecoveryRequired,
            Self::Completed => Phase::Completed,
            Self::Aborted => Phase::Aborted,
            Self::Recovered => Phase::Recovered,
        }
    }
}

/// A phase in which a motion runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Moving {
    /// Driving to the person.
    Approach,
    /// Lifting.
    Lift,
    /// Carrying.
    SteadyTransport,
    /// Lowering onto the destination.
    Lower,
    /// Returning the person to the source, or lowering onto a surface, after an abort.
    Aborting,
    /// A recovery lowering.
    Recovering,
}

impl Moving {
    /// The phase of a transfer's stage.
    pub(super) fn of_stage(stage: Stage) -> Self {
        match stage {
            Stage::Approach => Self::Approach,
            Stage::Lift => Self::Lift,
            Stage::SteadyTransport => Self::SteadyTransport,
            Stage::Lower => Self::Lower,
        }
    }

    pub(super) fn phase(self) -> Phase {
        match self {
            Self::Approach => Phase::Approach,
            Self::Lift => Phase::Lift,
            Self::SteadyTransport => Phase::SteadyTransport,
            Self::Lower => Phase::Lower,
            Self::Aborting => Phase::Aborting,
            Self::Recovering => Phase::Recovering,
        }
    }
}

/// Where stopping for an abort leads once the motion's clock has stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum AbortStop {
    /// Stopped in the approach: aborted, nobody was lifted.
    Aborted,
    /// Stopped in the lift: the path travelled is played back to the source.
    ReturnToSource,
    /// Stopped in transport or lowering: held until a surface to lower onto is given.
    AbortHold,
}

/// A state a pause, a hold or an emergency stop can interrupt, and a resume goes back to.
#[derive(Debug, Clone)]
pub(super) enum Active {
    /// A motion under way (or ramped down by an abort: see [`State::StoppingForAbort`]).
    Motion {
        /// Its phase.
        phase: Moving,
        /// The motion.
        executor: Executor,
    },
    /// In place, waiting for the sling to be confirmed; no motion.
    AwaitingSling,
    /// Aborted in transport: holding on the stopped transfer's path.
    AbortHold {
        /// The stopped transfer, whose frozen setpoint is held.
        executor: Executor,
    },
}

impl Active {
    pub(super) fn phase(&self) -> Phase {
        match self {
            Self::Motion { phase, .. } => phase.phase(),
            Self::AwaitingSling => Phase::AwaitingSling,
            Self::AbortHold { .. } => Phase::AbortHold,
        }
    }

    pub(super) fn executor(&self) -> Option<&Executor> {
        match self {
            Self::Motion { executor, .. } | Self::AbortHold { executor } => Some(executor),
            Self::AwaitingSling => None,
        }
    }

    pub(super) fn executor_mut(&mut self) -> Option<&mut Executor> {
        match self {
            Self::Motion { executor, .. } | Self::AbortHold { executor } => Some(executor),
            Self::AwaitingSling => None,
        }
    }
}

/// What releasing an emergency stop leads to.
#[derive(Debug, Clone)]
pub(super) enum Released {
    /// Back to the phase at rest it interrupted.
    Rest(Rest),
    /// A hold (the robot waits for a person's decision) over what it interrupted.
    Hold(Active),
}

/// The transfer state machine's state.
#[derive(Debug, Clone)]
pub(super) enum State {
    /// No motion, nothing to resume.
    Rest(Rest),
    /// Moving, waiting for the sling, or holding after an abort in transport.
    Active(Active),
    /// An abort is ramping the motion's clock down (phase `aborting`).
    StoppingForAbort {
        /// Where the abort leads once stopped.
        to: AbortStop,
        /// The motion being stopped.
        executor: Executor,
    },
    /// Paused by a request or a lapsed heartbeat.
    Paused {
        /// Why.
        cause: PauseCause,
        /// The phase a resume goes back to.
        resume_to: Moving,
        /// The motion, ramping down or stopped.
        executor: Executor,
    },
    /// Held by a fault, or after an emergency stop was released.
    Held {
        /// Why.
        cause: HoldCause,
        /// What the hold interrupted, its motion frozen.
        interrupted: Active,
    },
    /// Emergency stop.
    EmergencyStopped {
        /// What a release leads to.
        released: Released,
    },
}

impl Default for State {
    fn default() -> Self {
        Self::Rest(Rest::Idle)
    }
}

impl State {
    /// The phase users see.
    pub(super) fn phase(&self) -> Phase {
        match self {
            Self::Rest(r) => r.phase(),
            Self::Active(a) => a.phase(),
            Self::StoppingForAbort { .. } => Phase::Aborting,
            Self::Paused { .. } => Phase::Paused,
            Self::Held { .. } => Phase::Held,
            Self::EmergencyStopped { .. } => Phase::EmergencyStopped,
        }
    }

    /// The motion this state carries (frozen while held or emergency-stopped).
    pub(super) fn executor(&self) -> Option<&Executor> {
        match self {
            Self::Rest(_) => None,
            Self::Active(a)
            | Self::Held { interrupted: a, .. }
            | Self::EmergencyStopped {
                released: Released::Hold(a),
            } => a.executor(),
            Self::EmergencyStopped {
                released: Released::Rest(_),
            } => None,
            Self::StoppingForAbort { executor, .. } | Self::Paused { executor, .. } => {
                Some(executor)
            }
        }
    }

    /// The same, to change.
    pub(super) fn executor_mut(&mut self) -> Option<&mut Executor> {
        match self {
            Self::Rest(_) => None,
            Self::Active(a)
            | Self::Held { interrupted: a, .. }
            | Self::EmergencyStopped {
                released: Released::Hold(a),
            } => a.executor_mut(),
            Self::EmergencyStopped {
                released: Released::Rest(_),
            } => None,
            Self::StoppingForAbort { executor, .. } | Self::Paused { executor, .. } => {
                Some(executor)
            }
        }
    }

    /// What a stop (a hold or an emergency stop) interrupts from here, its motion frozen:
    /// `Err` with the phase at rest when there is nothing to interrupt. A stop while held keeps
    /// what the hold interrupted.
    pub(super) fn interrupt(self) -> Result<Active, Self> {
        let mut active = match self {
            Self::Active(a) | Self::Held { interrupted: a, .. } => a,
            Self::StoppingForAbort { executor, .. } => Active::Motion {
                phase: Moving::Aborting,
                executor,
            },
            Self::Paused {
                resume_to,
                executor,
                ..
            } => Active::Motion {
                phase: resume_to,
                executor,
            },
            Self::EmergencyStopped {
                released: Released::Hold(a),
            } => a,
            other @ (Self::Rest(_)
            | Self::EmergencyStopped {
                released: Released::Rest(_),
            }) => return Err(other),
        };
        if let Some(e) = active.executor_mut() {
            e.freeze();
        }
        Ok(active)
    }
}
