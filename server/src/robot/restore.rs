//! Restore after an unclean shutdown: transfers left in motion are marked interrupted, and the
//! one whose person may still be in the sling is handed to recovery.

use super::Inner;
use crate::db::DbError;
use crate::records::EventKind;
use robot_core::control::Phase;
use serde_json::json;

/// Phases in which the person is off the seat.
const LIFTED: [Phase; 6] = [
    Phase::Lift,
    Phase::SteadyTransport,
    Phase::Lower,
    Phase::AbortHold,
    Phase::Recovering,
    Phase::RecoveryRequired,
];
/// Phases that stop the robot where it stands: the person is in the sling only if the transfer
/// had lifted them before (a hold in the approach leaves them seated).
const STOPS: [Phase; 4] = [
    Phase::Paused,
    Phase::Aborting,
    Phase::Held,
    Phase::EmergencyStopped,
];

/// Whether a transfer whose phases were `phases` (oldest first) may have left the person in the
/// sling: it ended in a lifted phase, or in a stop after one.
fn person_may_be_in_sling(phases: &[Phase]) -> bool {
    match phases.last() {
        Some(last) if LIFTED.contains(last) => true,
        Some(last) if STOPS.contains(last) => phases.iter().any(|p| LIFTED.contains(p)),
        _ => false,
    }
}

impl Inner {
    /// Marks transfers left in motion as interrupted; returns the one whose person may still be
    /// in the sling.
    pub(super) async fn restore_after_crash(&self) -> Result<Option<i64>, DbError> {
        let mut recovery = None;
        for t in self.db.unfinished_transfers().await? {
            let events = self.db.events(t.id).await?;
            let phases: Vec<Phase> = events
                .iter()
                .filter(|e| e.kind == EventKind::Phase)
                .filter_map(|e| Phase::ALL.into_iter().find(|p| p.name() == e.name))
                .collect();
            let last_phase = phases.last().copied();
            let carrying = person_may_be_in_sling(&phases);
            self.db.set_outcome(t.id, "interrupted").await?;
            self.invalidate_detail(t.id);
            self.db
                .log_event(Some(t.id), EventKind::Transfer, "interrupted", &json!({"last_phase": last_phase.map(|p| p.name()), "person_may_be_in_sling": carrying}), None, None)
                .await?;
            if carrying {
                recovery = Some(t.id);
            }
        }
        Ok(recovery)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stop_in_the_approach_leaves_the_person_seated() {
        use Phase::*;
        assert!(!person_may_be_in_sling(&[Approach, Held]));
        assert!(!person_may_be_in_sling(&[
            Approach,
            Paused,
            EmergencyStopped
        ]));
        assert!(!person_may_be_in_sling(&[
            Approach,
            AwaitingSling,
            Aborting
        ]));
        assert!(!person_may_be_in_sling(&[Approach]));
        assert!(!person_may_be_in_sling(&[]));
    }

    #[test]
    fn a_stop_after_the_lift_may_hold_the_person_in_the_sling() {
        use Phase::*;
        assert!(person_may_be_in_sling(&[Approach, AwaitingSling, Lift]));
        assert!(person_may_be_in_sling(&[
            Approach,
            AwaitingSling,
            Lift,
            Held
        ]));
        assert!(person_may_be_in_sling(&[
            Approach,
            AwaitingSling,
            Lift,
            SteadyTransport,
            Paused,
            EmergencyStopped
        ]));
        assert!(person_may_be_in_sling(&[
            Approach,
            AwaitingSling,
            Lift,
            Aborting
        ]));
        assert!(person_may_be_in_sling(&[Held, Recovering]));
    }

    #[test]
    fn a_transfer_that_put_the_person_down_carries_nobody() {
        use Phase::*;
        assert!(!person_may_be_in_sling(&[
            Lift,
            SteadyTransport,
            Lower,
            Completed
        ]));
        assert!(!person_may_be_in_sling(&[Lift, Aborting, Aborted]));
        assert!(!person_may_be_in_sling(&[
            Lift, Held, Recovering, Recovered
        ]));
    }
}
