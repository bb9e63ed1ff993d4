//! The control loop around an [`Engine`]: a tick reads the devices, runs the engine, writes the
//! devices, publishes the snapshot and sends telemetry. Commands come in through a bounded
//! channel; telemetry and pressure maps leave through bounded channels that drop (and count)
//! rather than block; safety events leave through a channel that never drops.
//!
//! [`Runner::step`] runs one tick at the tick's nominal time, as fast as the caller likes (a
//! simulated clock). [`Runner::run`] keeps absolute deadlines against a [`Clock`] and measures how
//! late each tick woke. The loop allocates nothing per tick.

use super::{
    CommandEnvelope, Engine, Event, PressureFrame, Snapshot, SnapshotCell, TelemetrySample,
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
    /// Safety events out.
    pub events: Receiver<Event>,
    /// The latest state.
    pub snapshot: Arc<SnapshotCell>,
    /// The loop's counters.
    pub counters: Arc<LoopCounters>,
}

/// Creates the channels with the capacities of the robot file's `[control]`.
pub fn loop_channels(control: &Control) -> (LoopEnds, LoopHandle) {
    let (command_tx, command_rx) = sync_channel(control.command_queue);
    let (telemetry_tx, telemetry_rx) = sync_channel(control.telemetry_queue);
    let (pressure_tx, pressure_rx) = sync_channel(control.telemetry_queue);
    let (event_tx, event_rx) = channel();
    let ends = LoopEnds {
        commands: command_rx,
        telemetry: telemetry_tx,
        pressure: pressure_tx,
        events: event_tx,
    };
    let handle = LoopHandle {
        commands: command_tx,
        telemetry: telemetry_rx,
        pressure: pressure_rx,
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
        if self.frame.tactile_frame.is_some() {
            let frame = PressureFrame {
                tick: self.tick,
                t_s,
                survey: sample.survey,
                map: self.frame.pressure,
            };
            if let Err(TrySendError::Full(_)) = self.ends.pressure.try_send(frame) {
                self.counters
                    .pressure_dropped
                    .fetch_add(1, Ordering::Relaxed);
            }
        }
        self.last = Some(sample);
        self.counters.ticks.fetch_add(1, Ordering::Relaxed);
    }

    /// Runs ticks at absolute deadlines until `stop` is set, measuring lateness and misses.
    pub fn run(&mut self, clock: &mut dyn Clock, stop: &AtomicBool) {
        let start = clock.now_ns();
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
