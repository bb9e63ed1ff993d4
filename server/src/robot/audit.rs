//! Auditing: every record of who did what, and every safety event, goes through the safety
//! log (held in memory, in order, while the database refuses it).

use super::{Inner, Robot};
use crate::safety_log::{Recorded, SafetyRecord, StorageFault};

impl Robot {
    /// Records a safety event (held in memory, in order, if the database refuses it).
    pub async fn log_safety(
        &self,
        transfer_id: Option<i64>,
        kind: &str,
        name: &str,
        detail: &serde_json::Value,
        user_id: Option<i64>,
        robot_time_s: Option<f64>,
    ) -> Recorded {
        self.inner
            .log(transfer_id, kind, name, detail, user_id, robot_time_s)
            .await
    }

    /// The storage fault, while the records cannot be written.
    pub fn storage_fault(&self) -> Option<StorageFault> {
        self.inner.safety.fault()
    }
}

impl Inner {
    /// Records a safety event through the safety log (held in memory if the database refuses).
    pub(super) async fn log(
        &self,
        transfer_id: Option<i64>,
        kind: &str,
        name: &str,
        detail: &serde_json::Value,
        user_id: Option<i64>,
        robot_time_s: Option<f64>,
    ) -> Recorded {
        self.safety
            .record(SafetyRecord::Event {
                transfer_id,
                kind: kind.to_string(),
                name: name.to_string(),
                detail: detail.clone(),
                user_id,
                robot_time_s,
            })
            .await
    }
}
