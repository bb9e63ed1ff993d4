//! Auditing: every record of who did what, and every safety event, goes through the safety
//! log (held in memory, in order, while the database refuses it).

use super::Robot;
use crate::auth::User;
use crate::records::EventKind;
use crate::safety_log::{Recorded, SafetyRecord, StorageFault};

impl Robot {
    /// Audits what just happened, filed under the transfer in progress at the robot's time, with
    /// who did it (`None`: the robot itself). Every audit of the core goes through here.
    pub(super) async fn audit(
        &self,
        user: Option<&User>,
        kind: EventKind,
        name: &str,
        detail: serde_json::Value,
    ) -> Recorded {
        self.audit_under(self.current_transfer(), user, kind, name, detail)
            .await
    }

    /// [`Robot::audit`] filed under `transfer` (`None`: under no transfer).
    pub(super) async fn audit_under(
        &self,
        transfer: Option<i64>,
        user: Option<&User>,
        kind: EventKind,
        name: &str,
        detail: serde_json::Value,
    ) -> Recorded {
        self.inner
            .safety
            .record(SafetyRecord::Event {
                transfer_id: transfer,
                kind,
                name: name.to_string(),
                detail,
                user_id: user.map(|u| u.id),
                robot_time_s: Some(self.snapshot().t_s),
            })
            .await
    }

    /// The storage fault, while the records cannot be written.
    pub fn storage_fault(&self) -> Option<StorageFault> {
        self.inner.safety.fault()
    }
}
