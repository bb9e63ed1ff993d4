//! The control loop around an [`Engine`]: a tick reads the devices, runs the engine, writes the
//! devices, publishes the snapshot and sends telemetry. Commands come in through a bounded
//! channel; telemetry and pressure maps leave through bounded channels that drop (and count)
//! rather than block; safety events leave through a channel that never drops.
//!
//! Two paths leave for telemetry and for maps: the live one (every tick, every frame, for
//! streams that may skip) and the stored one, decimated here in robot time to the stored rates
//! and only for ticks of a transfer (each sample carries its transfer's record), so the recorder
//! never guesses where a sample belongs and its queue holds minutes of robot time. A stored
//! sample the queue cannot take is counted and reported as a [`RecordGap`] event.
//!
//! [`Runner::step`] runs one tick at the tick's nominal time, as fast as the caller likes (a
//! simulated clock). [`Runner::run`] keeps absolute deadlines against a [`Clock`] and measures how
//! late each tick woke. The loop allocates nothing per tick.

use super::{
    CommandEnvelope, Engine, Event, Phase, PressureFrame, RecordGap, Snapshot, SnapshotCell,
    StoredStream, TelemetrySample,
};
use crate::config::Control;
use crate::hardware::{ActuatorFrame, Hardware, HardwareError, SensorFrame};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, Sender, SyncSender, TrySendError, channel, sync_channel};

/// A source of time and a way to wait for it. The real one lives with the binary; robot-core
/// itself reads no clock.
pub trait Clock {
    /// Nanoseconds since some fixed start.
    fn now_ns(&mut self) -> u64;
    /// Returns at or after `deadline_ns`.
    fn sleep_until_ns(&mut self, deadline_ns: u64);
}

/// A clock that jumps to every deadline: runs the loop as fast as it can go.
#[derive(Debug, Default, Clone)]
pub struct SimulatedClock {
    now_ns: u64,
}

impl Clock for SimulatedClock {
    fn now_ns(&mut self) -> u64 {
        self.now_ns
    }
    fn sleep_until_ns(&mut self, deadline_ns: u64) {
        self.now_ns = self.now_ns.max(deadline_ns);
    }
}

/// Stored telemetry rate, Hz (issue: 50 Hz for rods and forces).
pub const TELEMETRY_STORE_HZ: f64 = 50.0;
/// Stored pressure-map rate, Hz (issue: 10 Hz).
pub const PRESSURE_STORE_HZ: f64 = 10.0;
/// Robot time the stored queues hold, s (ours): about ten transfers of the planned length, so
/// a recorder that stalls for a whole transfer at any speed factor loses nothing.
pub const STORED_QUEUE_S: f64 = 600.0;

/// Width of a lateness histogram bucket, µs.
pub const LATENESS_BUCKET_US: u64 = 5;
/// Lateness buckets (the last one holds everything beyond).
pub const LATENESS_BUCKETS: usize = 401;

/// Counters the loop keeps and anyone can read.
#[derive(Debug)]
pub struct LoopCounters {
    /// Ticks run.
    pub ticks: AtomicU64,
    /// Ticks that finished after the next tick's deadline.
    pub deadline_misses: AtomicU64,
    /// Telemetry samples dropped because the queue was full.
    pub telemetry_dropped: AtomicU64,
    /// Pressure frames dropped because the queue was full.
    pub pressure_dropped: AtomicU64,
    /// Stored telemetry samples the stored queue could not take (each run is a [`RecordGap`]).
    pub stored_telemetry_dropped: AtomicU64,
    /// Stored pressure maps the stored queue could not take.
    pub stored_pressure_dropped: AtomicU64,
    /// Largest lateness seen, ns.
    pub lateness_max_ns: AtomicU64,
    /// All lateness added up, ns.
    pub lateness_sum_ns: AtomicU64,
    /// Lateness histogram, [`LATENESS_BUCKET_US`]-wide buckets.
    pub lateness_us: [AtomicU64; LATENESS_BUCKETS],
}

impl Default for LoopCounters {
    fn default() -> Self {
        Self {
            ticks: AtomicU64::new(0),
            deadline_misses: AtomicU64::new(0),
            telemetry_dropped: AtomicU64::new(0),
            pressure_dropped: AtomicU64::new(0),
            stored_telemetry_dropped: AtomicU64::new(0),
            stored_pressure_dropped: AtomicU64::new(0),
            lateness_max_ns: AtomicU64::new(0),
            lateness_sum_ns: AtomicU64::new(0),
            lateness_us: std::array::from_fn(|_| AtomicU64::new(0)),
        }
    }
}

/// A reading of the counters.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopStats {
    /// Ticks run.
    pub ticks: u64,
    /// Deadline misses.
    pub deadline_misses: u64,
    /// Telemetry dropped.
    pub telemetry_dropped: u64,
    /// Pressure frames dropped.
    pub pressure_dropped: u64,
    /// Stored telemetry samples dropped.
    pub stored_telemetry_dropped: u64,
    /// Stored pressure maps dropped.
    pub stored_pressure_dropped: u64,
    /// Lateness percentiles (50, 99) and maximum, µs (percentiles to the bucket's upper edge).
    pub lateness_p50_us: f64,
    /// 99th percentile.
    pub lateness_p99_us: f64,
    /// Maximum.
    pub lateness_max_us: f64,
    /// All lateness added up, s.
    pub lateness_sum_s: f64,
    /// The histogram's counts.
    pub lateness_histogram: Vec<u64>,
}

impl LoopCounters {
    /// Reads the counters.
    pub fn stats(&self) -> LoopStats {
        let histogram: Vec<u64> = self
            .lateness_us
            .iter()
            .map(|c| c.load(Ordering::Relaxed))
            .collect();
        let total: u64 = histogram.iter().sum();
        let percentile = |p: f64| {
            if total == 0 {
                return 0.0;
            }
            let want = (p * total as f64).ceil() as u64;
            let mut seen = 0;
            for (i, c) in histogram.iter().enumerate() {
                seen += c;
                if seen >= want {
                    return ((i as u64 + 1) * LATENESS_BUCKET_US) as f64;
                }
            }
            (LATENESS_BUCKETS as u64 * LATENESS_BUCKET_US) as f64
        };
        LoopStats {
            ticks: self.ticks.load(Ordering::Relaxed),
            deadline_misses: self.deadline_misses.load(Ordering::Relaxed),
            telemetry_dropped: self.telemetry_dropped.load(Ordering::Relaxed),
            pressure_dropped: self.pressure_dropped.load(Ordering::Relaxed),
            stored_telemetry_dropped: self.stored_telemetry_dropped.load(Ordering::Relaxed),
            stored_pressure_dropped: self.stored_pressure_dropped.load(Ordering::Relaxed),
            lateness_p50_us: percentile(0.50),
            lateness_p99_us: percentile(0.99),
            lateness_max_us: self.lateness_max_ns.load(Ordering::Relaxed) as f64 / 1000.0,
            lateness_sum_s: self.lateness_sum_ns.load(Ordering::Relaxed) as f64 * 1e-9,
            lateness_histogram: histogram,
        }
    }

    fn record_lateness(&self, ns: u64) {
        let bucket = ((ns / 1000) / LATENESS_BUCKET_US).min(LATENESS_BUCKETS as u64 - 1) as usize;
        self.lateness_us[bucket].fetch_add(1, Ordering::Relaxed);
        self.lateness_max_ns.fetch_max(ns, Ordering::Relaxed);
        self.lateness_sum_ns.fetch_add(ns, Ordering::Relaxed);
    }
}

/// The loop's ends of its channels.
#[derive(Debug)]
pub struct LoopEnds {
    commands: Receiver<CommandEnvelope>,
    telemetry: SyncSender<TelemetrySample>,
    pressure: SyncSender<PressureFrame>,
    stored_telemetry: SyncSender<TelemetrySample>,
    stored_pressure: SyncSender<PressureFrame>,
    events: Sender<Event>,
}

/// Everyone else's ends: send commands, take telemetry, pressure maps and events, read the
/// snapshot and the counters.
#[derive(Debug)]
pub struct LoopHandle {
    /// Commands in (bounded; a full queue refuses rather than waits).
    pub commands: SyncSender<CommandEnvelope>,
    /// Telemetry out.
    pub telemetry: Receiver<TelemetrySample>,
    /// Pressure maps out.
    pub pressure: Receiver<PressureFrame>,
    /// Telemetry to store: a transfer's ticks at [`TELEMETRY_STORE_HZ`], tagged with its record.
    pub stored_telemetry: Receiver<TelemetrySample>,
    /// Pressure maps to store: a transfer's frames at [`PRESSURE_STORE_HZ`], tagged.
    pub stored_pressure: Receiver<PressureFrame>,
    /// Safety events out.
    pub events: Receiver<Event>,
    /// The latest state.
    pub snapshot: Arc<SnapshotCell>,
    /// The loop's counters.
    pub counters: Arc<LoopCounters>,
}

/// Creates the channels with the capacities of the robot file's `[control]`, the stored queues
/// holding [`STORED_QUEUE_S`] of robot time.
pub fn loop_channels(control: &Control) -> (LoopEnds, LoopHandle) {
    loop_channels_holding(control, STORED_QUEUE_S)
}

/// [`loop_channels`] with stored queues holding `stored_queue_s` of robot time (tests of what
/// happens when they fill).
pub fn loop_channels_holding(control: &Control, stored_queue_s: f64) -> (LoopEnds, LoopHandle) {
    let (command_tx, command_rx) = sync_channel(control.command_queue);
    let (telemetry_tx, telemetry_rx) = sync_channel(control.telemetry_queue);
    let (pressure_tx, pressure_rx) = sync_channel(control.telemetry_queue);
    let (stored_telemetry_tx, stored_telemetry_rx) =
        sync_channel(((stored_queue_s * TELEMETRY_STORE_HZ) as usize).max(1));
    let (stored_pressure_tx, stored_pressure_rx) =
        sync_channel(((stored_queue_s * PRESSURE_STORE_HZ) as usize).max(1));
    let (event_tx, event_rx) = channel();
    let ends = LoopEnds {
        commands: command_rx,
        telemetry: telemetry_tx,
        pressure: pressure_tx,
        stored_telemetry: stored_telemetry_tx,
        stored_pressure: stored_pressure_tx,
        events: event_tx,
    };
    let handle = LoopHandle {
        commands: command_tx,
        telemetry: telemetry_rx,
        pressure: pressure_rx,
        stored_telemetry: stored_telemetry_rx,
        stored_pressure: stored_pressure_rx,
        events: event_rx,
        snapshot: Arc::new(SnapshotCell::default()),
        counters: Arc::new(LoopCounters::default()),
    };
    (ends, handle)
}

/// Drives an engine and its hardware.
pub struct Runner {
    engine: Engine,
    hardware: Hardware,
    ends: LoopEnds,
    snapshot: Arc<SnapshotCell>,
    counters: Arc<LoopCounters>,
    period_ns: u64,
    tick: u64,
    frame: SensorFrame,
    out: ActuatorFrame,
    last: Option<TelemetrySample>,
    stored: StoredPath,
}

/// The decimation and gap bookkeeping of the stored path (fixed size: the loop allocates nothing).
#[derive(Debug, Default)]
struct StoredPath {
    /// Ticks between stored telemetry samples.
    every_ticks: u64,
    /// The record of the previous tick.
    record: Option<u64>,
    /// Tick of the record's first tick (the decimation grid starts there).
    first_tick: u64,
    /// Robot time the next stored map is due, s.
    next_map_s: f64,
    /// Telemetry dropped since the last sample the queue took.
    telemetry_gap: Option<RecordGap>,
    /// Maps dropped since the last map the queue took.
    pressure_gap: Option<RecordGap>,
}

/// Adds a dropped sample to a gap under way, or starts one.
fn widen(gap: &mut Option<RecordGap>, record: u64, stream: StoredStream, tick: u64, t_s: f64) {
    match gap {
        Some(g) => {
            g.dropped += 1;
            g.to_tick = tick;
            g.to_s = t_s;
        }
        None => {
            *gap = Some(RecordGap {
                record,
                stream,
                dropped: 1,
                from_tick: tick,
                from_s: t_s,
                to_tick: tick,
                to_s: t_s,
            })
        }
    }
}

impl Runner {
    /// Brings the hardware up and wires the runner to the handle's channels.
    pub fn new(
        engine: Engine,
        mut hardware: Hardware,
        ends: LoopEnds,
        handle: &LoopHandle,
        rate_hz: f64,
        pressure_size: (usize, usize),
    ) -> Result<Self, HardwareError> {
        hardware.bring_up()?;
        Ok(Self {
            out: *engine.last_command(),
            engine,
            hardware,
            ends,
            snapshot: handle.snapshot.clone(),
            counters: handle.counters.clone(),
            period_ns: (1.0e9 / rate_hz).round() as u64,
            tick: 0,
            frame: SensorFrame::new(pressure_size.0, pressure_size.1),
            last: None,
            stored: StoredPath {
                every_ticks: ((rate_hz / TELEMETRY_STORE_HZ).round() as u64).max(1),
                ..StoredPath::default()
            },
        })
    }

    /// The engine.
    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    /// The last actuator frame written.
    pub fn last_command(&self) -> &ActuatorFrame {
        &self.out
    }

    /// The last telemetry sample.
    pub fn last_sample(&self) -> Option<&TelemetrySample> {
        self.last.as_ref()
    }

    /// Nominal time of the next tick, s.
    pub fn next_time_s(&self) -> f64 {
        (self.tick + 1) as f64 * self.period_ns as f64 * 1e-9
    }

    /// Runs one tick at its nominal time.
    pub fn step(&mut self) {
        self.tick += 1;
        let t_s = self.tick as f64 * self.period_ns as f64 * 1e-9;
        self.hardware.read(t_s, &mut self.frame);
        let commands = &self.ends.commands;
        let mut next_command = || commands.try_recv().ok();
        let events = &self.ends.events;
        // The receiver may be gone at shutdown; events then have nowhere to go.
        let mut emit = |e: Event| {
            let _ = events.send(e);
        };
        let sample = self
            .engine
            .tick(&self.frame, &mut next_command, &mut self.out, &mut emit);
        self.hardware.write(t_s, &self.out);
        self.snapshot.publish(&self.engine.snapshot(&self.frame));
        self.engine.send_replies();
        if let Err(TrySendError::Full(_)) = self.ends.telemetry.try_send(sample) {
            self.counters
                .telemetry_dropped
                .fetch_add(1, Ordering::Relaxed);
        }
        let frame = self.frame.tactile_frame.map(|_| PressureFrame {
            tick: self.tick,
            t_s,
            survey: sample.survey,
            record: sample.record,
            map: self.frame.pressure,
        });
        if let Some(frame) = frame
            && let Err(TrySendError::Full(_)) = self.ends.pressure.try_send(frame)
        {
            self.counters
                .pressure_dropped
                .fetch_add(1, Ordering::Relaxed);
        }
        self.store(&sample, frame.as_ref());
        self.last = Some(sample);
        self.counters.ticks.fetch_add(1, Ordering::Relaxed);
    }

    /// The stored path: a transfer's first tick, every `every_ticks`-th after it and its last
    /// tick; its maps on a 10 Hz grid of robot time from its first. A gap is reported once the
    /// queue takes a sample again, or when the transfer ends.
    fn store(&mut self, sample: &TelemetrySample, frame: Option<&PressureFrame>) {
        let st = &mut self.stored;
        if sample.record != st.record {
            // The previous transfer's last gap, if the queue never took a sample after it.
            for gap in [st.telemetry_gap.take(), st.pressure_gap.take()]
                .into_iter()
                .flatten()
            {
                let _ = self.ends.events.send(Event::RecordGap(gap));
            }
            st.record = sample.record;
            st.first_tick = sample.tick;
            st.next_map_s = f64::NEG_INFINITY;
        }
        let Some(record) = sample.record else {
            return;
        };
        let last = matches!(
            sample.phase,
            Phase::Completed | Phase::Aborted | Phase::Recovered
        );
        if (sample.tick - st.first_tick).is_multiple_of(st.every_ticks) || last {
            match self.ends.stored_telemetry.try_send(*sample) {
                Err(TrySendError::Full(_)) => {
                    self.counters
                        .stored_telemetry_dropped
                        .fetch_add(1, Ordering::Relaxed);
                    widen(
                        &mut st.telemetry_gap,
                        record,
                        StoredStream::Telemetry,
                        sample.tick,
                        sample.t_s,
                    );
                }
                Ok(()) => {
                    if let Some(gap) = st.telemetry_gap.take() {
                        let _ = self.ends.events.send(Event::RecordGap(gap));
                    }
                }
                Err(TrySendError::Disconnected(_)) => {}
            }
        }
        if let Some(f) = frame
            && f.t_s + 1e-9 >= st.next_map_s
        {
            let every_s = 1.0 / PRESSURE_STORE_HZ;
            st.next_map_s = if st.next_map_s.is_finite() {
                // On the grid, skipping any step a slow sensor missed.
                st.next_map_s
                    + every_s * (((f.t_s - st.next_map_s).max(0.0) / every_s).floor() + 1.0)
            } else {
                f.t_s + every_s
            };
            match self.ends.stored_pressure.try_send(*f) {
                Err(TrySendError::Full(_)) => {
                    self.counters
                        .stored_pressure_dropped
                        .fetch_add(1, Ordering::Relaxed);
                    widen(
                        &mut st.pressure_gap,
                        record,
                        StoredStream::Pressure,
                        f.tick,
                        f.t_s,
                    );
                }
                Ok(()) => {
                    if let Some(gap) = st.pressure_gap.take() {
                        let _ = self.ends.events.send(Event::RecordGap(gap));
                    }
                }
                Err(TrySendError::Disconnected(_)) => {}
            }
        }
        if last {
            for gap in [st.telemetry_gap.take(), st.pressure_gap.take()]
                .into_iter()
                .flatten()
            {
                let _ = self.ends.events.send(Event::RecordGap(gap));
            }
        }
    }

    /// Runs ticks at absolute deadlines until `stop` is set, measuring lateness and misses.
    pub fn run(&mut self, clock: &mut dyn Clock, stop: &AtomicBool) {
        let start = clock.now_ns();
        self.run_from(clock, start, stop);
    }

    /// As [`run`](Self::run), with robot time 0 at `start_ns` on `clock` (a reading of it the
    /// caller took, e.g. to say where robot time 0 is on another clock): tick k's time is
    /// k periods after it, and runs at that deadline or later.
    pub fn run_from(&mut self, clock: &mut dyn Clock, start_ns: u64, stop: &AtomicBool) {
        let start = start_ns;
        let mut k: u64 = 0;
        while !stop.load(Ordering::Relaxed) {
            k += 1;
            let deadline = start + k * self.period_ns;
            clock.sleep_until_ns(deadline);
            let woke = clock.now_ns();
            self.counters.record_lateness(woke.saturating_sub(deadline));
            self.step();
            if clock.now_ns() > deadline + self.period_ns {
                self.counters
                    .deadline_misses
                    .fetch_add(1, Ordering::Relaxed);
                // Far behind (a stalled machine): start the schedule again rather than run a burst.
                let behind = clock.now_ns().saturating_sub(deadline) / self.period_ns;
                if behind > 10 {
                    k += behind;
                }
            }
        }
    }

    /// Deactivates the hardware (the engine should be holding first).
    pub fn shut_down(&mut self) -> Result<(), HardwareError> {
        self.hardware.shut_down()
    }

    /// The snapshot last published.
    pub fn snapshot(&self) -> Snapshot {
        self.snapshot.read()
    }
}
