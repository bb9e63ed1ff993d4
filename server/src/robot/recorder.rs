//! The recorder threads: the loop's events to the safety log, live samples to the streams, and
//! the stored telemetry and pressure maps to the database in batches.

use super::{Inner, lock};
use crate::db::{Db, DbError, PressureMapRow, StoredAxes, TelemetryRow};
use crate::records::EventKind;
use crate::safety_log::SafetyRecord;
use robot_core::control::{Event, PauseCause, Phase, PressureFrame, TelemetrySample};
use serde_json::json;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

/// Telemetry is written in batches at most this long in robot time (so a crash loses at most
/// this, plus what arrived during the write), s.
pub const TELEMETRY_BATCH_S: f64 = 0.2;
/// Pressure maps are written in batches at most this long in robot time, s (ours).
pub const PRESSURE_BATCH_S: f64 = 1.0;
/// A batch is written at the latest this long in wall time after its first sample arrived, ms
/// (ours): at high speed factors a batch fills in robot time long before, at low ones this
/// keeps the loss in a crash small.
pub const BATCH_WALL_MS: u64 = 50;
/// How long a recorder waits before writing a failed batch again, ms (ours).
pub const STORE_RETRY_MS: u64 = 200;

impl Inner {
    fn transfer(&self) -> Option<i64> {
        *lock(&self.transfer)
    }

    pub(super) fn record_events(self: Arc<Self>, rx: Receiver<Event>) {
        for event in rx {
            let transfer = self.transfer();
            let ended = *lock(&self.ended_transfer);
            let record = match &event {
                Event::PhaseChanged { from, to, t_s } => {
                    let outcome = transfer.and_then(|_| match to {
                        Phase::Completed => Some("completed"),
                        Phase::Aborted => Some("aborted"),
                        Phase::Recovered => Some("recovered"),
                        Phase::Held | Phase::EmergencyStopped => Some("held"),
                        p if p.is_motion()
                            || *p == Phase::AwaitingSling
                            || *p == Phase::AbortHold =>
                        {
                            Some("in_progress")
                        }
                        _ => None,
                    });
                    if let Some(id) = transfer
                        && matches!(to, Phase::Completed | Phase::Aborted | Phase::Recovered)
                    {
                        *lock(&self.ended_transfer) = Some(id);
                        *lock(&self.transfer) = None;
                    }
                    Some(SafetyRecord::Phase {
                        transfer_id: transfer,
                        to: to.name(),
                        from: from.name(),
                        robot_time_s: *t_s,
                        outcome,
                    })
                }
                Event::Fault(f) => Some(SafetyRecord::Event {
                    transfer_id: transfer,
                    kind: EventKind::Fault,
                    name: f.code.code().into(),
                    detail: json!({"rod": f.rod, "tick": f.tick, "advice": f.code.advice()}),
                    user_id: None,
                    robot_time_s: Some(f.t_s),
                }),
                Event::StageEnded(s) => transfer.or(ended).map(|id| SafetyRecord::Stage {
                    transfer_id: id,
                    summary: *s,
                }),
                Event::ComfortStage {
                    record,
                    stage,
                    stats,
                } => record.map(|r| r as i64).or(transfer).or(ended).map(|id| {
                    SafetyRecord::Comfort {
                        transfer_id: id,
                        stage: stage.name(),
                        stats: *stats,
                    }
                }),
                Event::RecordGap(g) => {
                    tracing::warn!(
                        transfer = g.record,
                        stream = g.stream.name(),
                        dropped = g.dropped,
                        from_s = g.from_s,
                        to_s = g.to_s,
                        "the stored queue was full: a gap in the record"
                    );
                    Some(SafetyRecord::Event {
                        transfer_id: Some(g.record as i64),
                        kind: EventKind::RecordGap,
                        name: g.stream.name().into(),
                        detail: json!({"dropped": g.dropped, "from_tick": g.from_tick, "to_tick": g.to_tick, "from_s": g.from_s, "to_s": g.to_s}),
                        user_id: None,
                        robot_time_s: Some(g.from_s),
                    })
                }
                // A pause nobody asked for: the loop caught a lapsed heartbeat in robot time (at
                // speed 1 it does so before the wall-time watchdog, which then finds the robot
                // paused already). A requested pause is audited as its command.
                Event::Paused {
                    cause: PauseCause::HeartbeatLapse,
                    t_s,
                } => Some(SafetyRecord::Event {
                    transfer_id: transfer,
                    kind: EventKind::Heartbeat,
                    name: "lapse".into(),
                    detail: json!({"phase": Phase::Paused.name(), "caught_by": "control_loop"}),
                    user_id: None,
                    robot_time_s: Some(*t_s),
                }),
                Event::Paused { .. } => None,
                // Commands are audited where they are given, with who gave them.
                Event::Command { .. } => None,
            };
            if let Some(record) = record {
                let id = record.transfer_id();
                self.rt.block_on(self.safety.record(record));
                if let Some(id) = id {
                    self.invalidate_detail(id);
                }
            }
        }
    }

    /// The live telemetry: every tick to the streams, which may lag and skip.
    pub(super) fn record_telemetry(self: Arc<Self>, rx: Receiver<TelemetrySample>) {
        for s in rx {
            let _ = self.telemetry.send(s);
        }
    }

    /// The live pressure maps: every frame to the streams.
    pub(super) fn record_pressure(self: Arc<Self>, rx: Receiver<PressureFrame>) {
        for f in rx {
            let _ = self.pressure.send(f);
        }
    }

    /// Writes one batch, trying again while the database refuses it; gives up (and says so) only
    /// once the server is stopping, so a disk that comes back loses nothing. While it waits the
    /// loop's stored queue holds what comes next (and reports a gap if that fills).
    fn write_batch<F>(&self, what: &'static str, id: i64, rows: usize, mut write: F)
    where
        F: FnMut() -> Result<(), DbError>,
    {
        loop {
            match write() {
                Ok(()) => {
                    self.safety.recorder_stored(what);
                    return;
                }
                Err(e) if self.stop.load(Ordering::Relaxed) => {
                    tracing::error!(error = %e, transfer = id, rows, "storing {what} at shutdown: lost");
                    return;
                }
                Err(e) => {
                    // The records cannot be written: the storage fault shows, motion is refused.
                    self.safety.recorder_failed(what, &e);
                    tracing::error!(error = %e, transfer = id, rows, "storing {what}; trying again");
                    std::thread::sleep(Duration::from_millis(STORE_RETRY_MS));
                }
            }
        }
    }

    /// A stored stream ([`Stored`]): tagged items at the stored rate, written in batches of one
    /// transfer each (see [`batch_stream`]), each batch tried again until it is written. Ends
    /// when the loop is gone and everything it queued is written.
    pub(super) fn store<S: Stored>(self: Arc<Self>, rx: Receiver<S>) {
        batch_stream(rx, |id, batch: &[S::Row]| {
            self.write_batch(S::WHAT, id, batch.len(), || {
                self.rt.block_on(S::write(&self.db, id, batch))
            });
        });
    }
}

/// Cuts a stored stream into batches of one transfer each, at most [`Stored::BATCH_S`] of robot
/// time or [`BATCH_WALL_MS`] of wall time long, and hands each to `flush`, which returns once it
/// is written. Items filed under no transfer are not stored. Returns when the sender is gone,
/// after the last batch.
fn batch_stream<S: Stored>(rx: Receiver<S>, mut flush: impl FnMut(i64, &[S::Row])) {
    let mut batch: Vec<S::Row> = Vec::with_capacity(64);
    let mut batch_id: i64 = 0;
    let mut batch_start_s = 0.0;
    let mut deadline = Instant::now();
    let mut flush = |id: i64, batch: &mut Vec<S::Row>| {
        if !batch.is_empty() {
            flush(id, batch);
            batch.clear();
        }
    };
    loop {
        let next = if batch.is_empty() {
            rx.recv().map_err(|_| RecvTimeoutError::Disconnected)
        } else {
            rx.recv_timeout(deadline.saturating_duration_since(Instant::now()))
        };
        let item = match next {
            Ok(item) => item,
            Err(RecvTimeoutError::Timeout) => {
                flush(batch_id, &mut batch);
                continue;
            }
            Err(RecvTimeoutError::Disconnected) => break,
        };
        let Some(record) = item.record() else {
            continue;
        };
        let id = record as i64;
        if id != batch_id {
            flush(batch_id, &mut batch);
            batch_id = id;
        }
        let t_s = item.t_s();
        if batch.is_empty() {
            batch_start_s = t_s;
            deadline = Instant::now() + Duration::from_millis(BATCH_WALL_MS);
        }
        batch.push(item.row());
        if t_s - batch_start_s + 1e-9 >= S::BATCH_S {
            flush(batch_id, &mut batch);
        }
    }
    flush(batch_id, &mut batch);
}

/// The stored path of telemetry without a robot, for the recorder bench
/// (server/benches/recorder.rs): the samples of `rx`, as the loop queues them, cut into the
/// recorder's batches and turned into its rows, each batch written once into `db` on `rt`.
/// Returns the rows written when `rx`'s sender is gone, or the first error (the server's
/// recorder retries instead).
pub fn store_telemetry_once(
    db: &Db,
    rt: &tokio::runtime::Handle,
    rx: Receiver<TelemetrySample>,
) -> Result<u64, DbError> {
    store_once(db, rt, rx)
}

/// [`store_telemetry_once`] for the pressure maps.
pub fn store_pressure_once(
    db: &Db,
    rt: &tokio::runtime::Handle,
    rx: Receiver<PressureFrame>,
) -> Result<u64, DbError> {
    store_once(db, rt, rx)
}

fn store_once<S: Stored>(
    db: &Db,
    rt: &tokio::runtime::Handle,
    rx: Receiver<S>,
) -> Result<u64, DbError> {
    let mut stored = 0u64;
    let mut failed = None;
    batch_stream(rx, |id, batch: &[S::Row]| {
        if failed.is_none() {
            match rt.block_on(S::write(db, id, batch)) {
                Ok(()) => stored += batch.len() as u64,
                Err(e) => failed = Some(e),
            }
        }
    });
    failed.map_or(Ok(stored), Err)
}

/// What the loop queues for storage: which transfer an item belongs to, its robot time, the row it
/// becomes and how a batch of rows is written.
pub(super) trait Stored: Send + 'static {
    /// The stored row.
    type Row;
    /// What the rows are, for the log.
    const WHAT: &'static str;
    /// Longest batch in robot time, s.
    const BATCH_S: f64;
    /// The transfer it is filed under (`None`: not stored).
    fn record(&self) -> Option<u64>;
    /// Its robot time, s.
    fn t_s(&self) -> f64;
    /// Its row.
    fn row(self) -> Self::Row;
    /// Writes a batch of one transfer's rows.
    async fn write(db: &Db, transfer_id: i64, rows: &[Self::Row]) -> Result<(), DbError>;
}

impl Stored for TelemetrySample {
    type Row = TelemetryRow;
    const WHAT: &'static str = "telemetry";
    const BATCH_S: f64 = TELEMETRY_BATCH_S;
    fn record(&self) -> Option<u64> {
        self.record
    }
    fn t_s(&self) -> f64 {
        self.t_s
    }
    fn row(self) -> TelemetryRow {
        TelemetryRow {
            tick: self.tick as i64,
            robot_time_s: self.t_s,
            phase: self.phase.name().to_string(),
            stage: self.stage.map(|x| x.name().to_string()),
            rod_lengths_m: self.rod_lengths_m,
            rod_forces_n: self.rod_forces_n,
            axes: StoredAxes::from(self.axes),
            body_angle_deg: self.body_angle_rad.to_degrees(),
            pressure_peak_kpa: self.pressure_peak_kpa,
            pressure_mean_kpa: self.pressure_mean_kpa,
        }
    }
    async fn write(db: &Db, transfer_id: i64, rows: &[TelemetryRow]) -> Result<(), DbError> {
        db.insert_telemetry(transfer_id, rows).await
    }
}

impl Stored for PressureFrame {
    type Row = PressureMapRow;
    const WHAT: &'static str = "pressure maps";
    const BATCH_S: f64 = PRESSURE_BATCH_S;
    fn record(&self) -> Option<u64> {
        self.record
    }
    fn t_s(&self) -> f64 {
        self.t_s
    }
    fn row(self) -> PressureMapRow {
        PressureMapRow::from_map(
            self.tick as i64,
            self.t_s,
            self.survey.map(|s| s.name().to_string()),
            &self.map,
        )
    }
    async fn write(db: &Db, transfer_id: i64, rows: &[PressureMapRow]) -> Result<(), DbError> {
        db.insert_pressure_maps(transfer_id, rows).await
    }
}
