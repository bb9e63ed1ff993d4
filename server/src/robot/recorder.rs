//! The recorder threads: the loop's events to the safety log, live samples to the streams, and
//! the stored telemetry and pressure maps to the database in batches.

use super::{Inner, lock};
use crate::db::{DbError, PressureMapRow, TelemetryRow};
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
                    kind: "fault".into(),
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
                        kind: "record_gap".into(),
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
                    kind: "heartbeat".into(),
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
    fn write_batch<F>(&self, what: &str, id: i64, rows: usize, mut write: F)
    where
        F: FnMut() -> Result<(), DbError>,
    {
        loop {
            match write() {
                Ok(()) => return,
                Err(e) if self.stop.load(Ordering::Relaxed) => {
                    tracing::error!(error = %e, transfer = id, rows, "storing {what} at shutdown: lost");
                    return;
                }
                Err(e) => {
                    tracing::error!(error = %e, transfer = id, rows, "storing {what}; trying again");
                    std::thread::sleep(Duration::from_millis(STORE_RETRY_MS));
                }
            }
        }
    }

    /// The stored telemetry: tagged samples at the stored rate, written in batches of one
    /// transfer each, at most [`TELEMETRY_BATCH_S`] of robot time or [`BATCH_WALL_MS`] of wall
    /// time long. Ends when the loop is gone and everything it queued is written.
    pub(super) fn store_telemetry(self: Arc<Self>, rx: Receiver<TelemetrySample>) {
        let mut batch: Vec<TelemetryRow> = Vec::with_capacity(64);
        let mut batch_id: i64 = 0;
        let mut batch_start_s = 0.0;
        let mut deadline = Instant::now();
        let flush = |this: &Self, id: i64, batch: &mut Vec<TelemetryRow>| {
            if !batch.is_empty() {
                this.write_batch("telemetry", id, batch.len(), || {
                    this.rt.block_on(this.db.insert_telemetry(id, batch))
                });
                batch.clear();
            }
        };
        loop {
            let next = if batch.is_empty() {
                rx.recv().map_err(|_| RecvTimeoutError::Disconnected)
            } else {
                rx.recv_timeout(deadline.saturating_duration_since(Instant::now()))
            };
            let s = match next {
                Ok(s) => s,
                Err(RecvTimeoutError::Timeout) => {
                    flush(&self, batch_id, &mut batch);
                    continue;
                }
                Err(RecvTimeoutError::Disconnected) => break,
            };
            let Some(record) = s.record else { continue };
            let id = record as i64;
            if id != batch_id {
                flush(&self, batch_id, &mut batch);
                batch_id = id;
            }
            if batch.is_empty() {
                batch_start_s = s.t_s;
                deadline = Instant::now() + Duration::from_millis(BATCH_WALL_MS);
            }
            batch.push(TelemetryRow {
                tick: s.tick as i64,
                robot_time_s: s.t_s,
                phase: s.phase.name().to_string(),
                stage: s.stage.map(|x| x.name().to_string()),
                rod_lengths_m: s.rod_lengths_m,
                rod_forces_n: s.rod_forces_n,
                axes: [s.axes[0], s.axes[1].to_degrees(), s.axes[2], s.axes[3]],
                body_angle_deg: s.body_angle_deg,
                pressure_peak_kpa: s.pressure_peak_kpa,
                pressure_mean_kpa: s.pressure_mean_kpa,
            });
            if s.t_s - batch_start_s + 1e-9 >= TELEMETRY_BATCH_S {
                flush(&self, batch_id, &mut batch);
            }
        }
        flush(&self, batch_id, &mut batch);
    }

    /// The stored pressure maps, batched like the telemetry (at most [`PRESSURE_BATCH_S`]).
    pub(super) fn store_pressure(self: Arc<Self>, rx: Receiver<PressureFrame>) {
        let mut batch: Vec<PressureMapRow> = Vec::with_capacity(16);
        let mut batch_id: i64 = 0;
        let mut batch_start_s = 0.0;
        let mut deadline = Instant::now();
        let flush = |this: &Self, id: i64, batch: &mut Vec<PressureMapRow>| {
            if !batch.is_empty() {
                this.write_batch("pressure maps", id, batch.len(), || {
                    this.rt.block_on(this.db.insert_pressure_maps(id, batch))
                });
                batch.clear();
            }
        };
        loop {
            let next = if batch.is_empty() {
                rx.recv().map_err(|_| RecvTimeoutError::Disconnected)
            } else {
                rx.recv_timeout(deadline.saturating_duration_since(Instant::now()))
            };
            let f = match next {
                Ok(f) => f,
                Err(RecvTimeoutError::Timeout) => {
                    flush(&self, batch_id, &mut batch);
                    continue;
                }
                Err(RecvTimeoutError::Disconnected) => break,
            };
            let Some(record) = f.record else { continue };
            let id = record as i64;
            if id != batch_id {
                flush(&self, batch_id, &mut batch);
                batch_id = id;
            }
            if batch.is_empty() {
                batch_start_s = f.t_s;
                deadline = Instant::now() + Duration::from_millis(BATCH_WALL_MS);
            }
            batch.push(PressureMapRow::from_map(
                f.tick as i64,
                f.t_s,
                f.survey.map(|s| s.name().to_string()),
                &f.map,
            ));
            if f.t_s - batch_start_s + 1e-9 >= PRESSURE_BATCH_S {
                flush(&self, batch_id, &mut batch);
            }
        }
        flush(&self, batch_id, &mut batch);
    }
}
