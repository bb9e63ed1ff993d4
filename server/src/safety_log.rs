//! Safety records that are never lost: every safety event (phase changes with the outcome they
//! set, faults, commands with who gave them, lease changes, stage and comfort summaries, record
//! gaps) goes through [`SafetyLog::record`], the one place they are inserted. A write that fails
//! is held in memory, in order, with the time it happened, and written again every
//! [`RETRY_MS`] until the database takes it; while anything is held the log reports a
//! [`StorageFault`], and the robot refuses to start new motion until it clears. The recorders
//! of telemetry and pressure maps report their failed batches here too
//! ([`SafetyLog::recorder_failed`]), so a disk that refuses the records shows as the same fault
//! even before a safety record is refused.

use crate::db::{Db, DbError, now_rfc3339};
use crate::records::EventKind;
use robot_core::control::StageSummary;
use robot_core::tactile::StageStats;
use serde_json::Value;
use std::collections::VecDeque;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

/// Records held at most (ours): hours of a robot standing still with a failed disk, minutes of
/// a flood of refused commands. Past it, a command that starts no motion is still carried out
/// but its audit record is only logged (see [`SafetyLog::record`]).
pub const HELD_MAX: usize = 10_000;
/// How often held records are written again, ms (ours).
pub const RETRY_MS: u64 = 250;

/// One safety record.
#[derive(Debug, Clone)]
#[non_exhaustive]
pub enum SafetyRecord {
    /// An event of the log.
    Event {
        /// The transfer it belongs to.
        transfer_id: Option<i64>,
        /// Its kind (phase, fault, command, lease, …).
        kind: EventKind,
        /// Its name.
        name: String,
        /// Details.
        detail: Value,
        /// Who caused it.
        user_id: Option<i64>,
        /// Robot time, s.
        robot_time_s: Option<f64>,
    },
    /// A phase change and the outcome it sets, in one transaction.
    Phase {
        /// The transfer.
        transfer_id: Option<i64>,
        /// To.
        to: &'static str,
        /// From.
        from: &'static str,
        /// Robot time, s.
        robot_time_s: f64,
        /// The transfer's outcome from now on, if this phase changes it.
        outcome: Option<&'static str>,
    },
    /// A transfer stage's force summary.
    Stage {
        /// The transfer.
        transfer_id: i64,
        /// The summary.
        summary: StageSummary,
    },
    /// A survey stage's comfort statistics.
    Comfort {
        /// The transfer.
        transfer_id: i64,
        /// The survey stage's name.
        stage: &'static str,
        /// Its statistics.
        stats: StageStats,
    },
}

impl SafetyRecord {
    /// The transfer whose record this changes.
    pub fn transfer_id(&self) -> Option<i64> {
        match self {
            Self::Event { transfer_id, .. } | Self::Phase { transfer_id, .. } => *transfer_id,
            Self::Stage { transfer_id, .. } | Self::Comfort { transfer_id, .. } => {
                Some(*transfer_id)
            }
        }
    }
}

/// The records cannot be written.
#[derive(Debug, Clone, PartialEq)]
pub struct StorageFault {
    /// The last error, as the database gave it.
    pub error: String,
    /// Since when (RFC 3339).
    pub since: String,
    /// Records held in memory, waiting.
    pub held: usize,
}

/// What [`SafetyLog::record`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Recorded {
    /// Written.
    Stored,
    /// Held in memory until the database takes it again.
    Held,
    /// The hold is full: only the server's log has it.
    Logged,
}

struct Held {
    record: SafetyRecord,
    at: String,
}

struct State {
    held: VecDeque<Held>,
    fault: Option<StorageFault>,
}

/// The ordered, bounded hold in front of the database.
pub struct SafetyLog {
    db: Db,
    /// Held records and the fault; writes happen under it, so order is kept.
    state: tokio::sync::Mutex<State>,
    /// The fault as the state readers (REST, gRPC, `/readyz`) see it without waiting.
    fault: Mutex<Option<StorageFault>>,
    /// The recorders whose last batch failed (what they store, and the fault), until their next
    /// batch is written.
    recorders: Mutex<Vec<(&'static str, StorageFault)>>,
    held: AtomicUsize,
}

impl SafetyLog {
    /// A log writing to `db`. Call [`SafetyLog::retry_forever`] on a task of its own.
    pub fn new(db: Db) -> Self {
        Self {
            db,
            state: tokio::sync::Mutex::new(State {
                held: VecDeque::new(),
                fault: None,
            }),
            fault: Mutex::new(None),
            recorders: Mutex::new(Vec::new()),
            held: AtomicUsize::new(0),
        }
    }

    /// The storage fault, while there is one: safety records held, or a recorder's batch not
    /// written.
    pub fn fault(&self) -> Option<StorageFault> {
        let held = self.fault.lock().unwrap_or_else(|e| e.into_inner()).clone();
        held.or_else(|| {
            self.recorders
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .first()
                .map(|(_, f)| f.clone())
        })
    }

    /// A recorder could not write a batch of `what` (telemetry, pressure maps) and will try
    /// again: the records cannot be written, so the fault shows and motion is refused until
    /// [`SafetyLog::recorder_stored`].
    pub fn recorder_failed(&self, what: &'static str, e: &DbError) {
        let error = format!("storing {what}: {e}");
        let mut recorders = self.recorders.lock().unwrap_or_else(|e| e.into_inner());
        match recorders.iter_mut().find(|(w, _)| *w == what) {
            Some((_, f)) => f.error = error,
            None => recorders.push((
                what,
                StorageFault {
                    error,
                    since: now_rfc3339(),
                    held: 0,
                },
            )),
        }
    }

    /// A recorder wrote a batch of `what`: its part of the fault, if any, clears.
    pub fn recorder_stored(&self, what: &'static str) {
        self.recorders
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .retain(|(w, _)| *w != what);
    }

    /// Records held now.
    pub fn held(&self) -> usize {
        self.held.load(Ordering::Relaxed)
    }

    /// Whether the hold has room (a command whose audit record would find none is refused).
    pub fn has_room(&self) -> bool {
        self.held() < HELD_MAX
    }

    /// Writes a record, or holds it (behind anything already held, so order is kept) when the
    /// database refuses it. The one entry point for safety records.
    pub async fn record(&self, record: SafetyRecord) -> Recorded {
        let at = now_rfc3339();
        let mut state = self.state.lock().await;
        if state.held.is_empty() {
            match write(&self.db, &record, &at).await {
                Ok(()) => return Recorded::Stored,
                Err(e) => self.note_fault(&mut state, &e),
            }
        }
        if state.held.len() >= HELD_MAX {
            tracing::error!(record = ?record, at, "the safety hold is full: this record is only in the log");
            return Recorded::Logged;
        }
        state.held.push_back(Held { record, at });
        self.publish(&state);
        Recorded::Held
    }

    /// Writes held records in order until one fails; returns whether none is left.
    pub async fn flush(&self) -> bool {
        let mut state = self.state.lock().await;
        while let Some(front) = state.held.front() {
            match write(&self.db, &front.record, &front.at).await {
                Ok(()) => {
                    state.held.pop_front();
                }
                Err(e) => {
                    self.note_fault(&mut state, &e);
                    self.publish(&state);
                    return false;
                }
            }
        }
        if state.fault.take().is_some() {
            tracing::info!("the records can be written again: every held safety record is stored");
        }
        self.publish(&state);
        true
    }

    /// Writes held records again every [`RETRY_MS`], for as long as the server runs.
    pub async fn retry_forever(self: std::sync::Arc<Self>) {
        let mut tick = tokio::time::interval(Duration::from_millis(RETRY_MS));
        loop {
            tick.tick().await;
            if self.held() > 0 {
                self.flush().await;
            }
        }
    }

    fn note_fault(&self, state: &mut State, e: &DbError) {
        let error = e.to_string();
        match &mut state.fault {
            Some(f) => f.error = error,
            None => {
                tracing::error!(
                    error,
                    "a safety record could not be written: holding it, and refusing motion until the records can be written"
                );
                state.fault = Some(StorageFault {
                    error,
                    since: now_rfc3339(),
                    held: 0,
                });
            }
        }
    }

    fn publish(&self, state: &State) {
        self.held.store(state.held.len(), Ordering::Relaxed);
        let fault = state.fault.clone().map(|mut f| {
            f.held = state.held.len();
            f
        });
        *self.fault.lock().unwrap_or_else(|e| e.into_inner()) = fault;
    }
}

async fn write(db: &Db, record: &SafetyRecord, at: &str) -> Result<(), DbError> {
    match record {
        SafetyRecord::Event {
            transfer_id,
            kind,
            name,
            detail,
            user_id,
            robot_time_s,
        } => {
            db.log_event_at(
                *transfer_id,
                *kind,
                name,
                detail,
                *user_id,
                *robot_time_s,
                at,
            )
            .await
        }
        SafetyRecord::Phase {
            transfer_id,
            to,
            from,
            robot_time_s,
            outcome,
        } => {
            db.log_phase(*transfer_id, to, from, *robot_time_s, *outcome, at)
                .await
        }
        SafetyRecord::Stage {
            transfer_id,
            summary,
        } => db.store_stage_summary(*transfer_id, summary).await,
        SafetyRecord::Comfort {
            transfer_id,
            stage,
            stats,
        } => db.store_pressure_summary(*transfer_id, stage, stats).await,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_failed_recorder_batch_is_a_storage_fault_until_that_recorder_writes_again() {
        let dir = std::env::temp_dir().join(format!("nursebot-safety-log-{}", std::process::id()));
        let db = Db::open(&dir.join("records.db")).await.unwrap();
        let log = SafetyLog::new(db.clone());
        assert_eq!(log.fault(), None);
        let full = DbError::Sqlx(sqlx::Error::Io(std::io::Error::other("disk full")));
        log.recorder_failed("telemetry", &full);
        log.recorder_failed("pressure maps", &full);
        let fault = log.fault().expect("a fault while a batch is not written");
        assert!(fault.error.contains("storing telemetry"), "{fault:?}");
        assert_eq!(fault.held, 0);
        // One recorder writing again does not clear the other's failure.
        log.recorder_stored("telemetry");
        let fault = log.fault().expect("the pressure maps still fail");
        assert!(fault.error.contains("storing pressure maps"), "{fault:?}");
        log.recorder_stored("pressure maps");
        assert_eq!(log.fault(), None);
        db.close().await;
        let _ = std::fs::remove_dir_all(&dir);
    }
}
