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
//! late each tick woke; more than [`SKIP_AFTER_PERIODS`] behind (a stalled machine) it skips the
//! ticks it missed instead of running them in a burst, and with devices on a bus
//! ([`Runner::keep_robot_time_on_the_clock`]) robot time jumps over them, so that tick k's time
//! stays k periods after robot time 0 on the clock. The loop allocates nothing per tick.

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

/// How far behind its schedule the loop may fall, in periods, before it skips the ticks it
/// missed rather than running them back to back (ours): a few milliseconds of catch-up at the
/// shipped 1 kHz keep every tick; beyond that the burst would only run stale ticks.
pub const SKIP_AFTER_PERIODS: u64 = 10;

/// Width of a lateness histogram bucket, ns (5 µs; the loop counts in its clock's unit and the
/// server's reports convert).
pub const LATENESS_BUCKET_NS: u64 = 5_000;
/// Lateness buckets (the last one holds everything beyond).
pub const LATENESS_BUCKETS: usize = 401;

/// Counters the loop keeps and anyone can read.
#[derive(Debug)]
pub struct LoopCounters {
    /// Ticks run.
    pub ticks: AtomicU64,
    /// Ticks that finished after the next tick's deadline.
    pub deadline_misses: AtomicU64,
    /// Ticks skipped because the loop was more than [`SKIP_AFTER_PERIODS`] behind.
    pub ticks_skipped: AtomicU64,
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
    /// Lateness histogram, [`LATENESS_BUCKET_NS`]-wide buckets.
    pub lateness_buckets: [AtomicU64; LATENESS_BUCKETS],
}

impl Default for LoopCounters {
    fn default() -> Self {
        Self {
            ticks: AtomicU64::new(0),
            deadline_misses: AtomicU64::new(0),
            ticks_skipped: AtomicU64::new(0),
            telemetry_dropped: AtomicU64::new(0),
            pressure_dropped: AtomicU64::new(0),
            stored_telemetry_dropped: AtomicU64::new(0),
            stored_pressure_dropped: AtomicU64::new(0),
            lateness_max_ns: AtomicU64::new(0),
            lateness_sum_ns: AtomicU64::new(0),
            lateness_buckets: std::array::from_fn(|_| AtomicU64::new(0)),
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
    /// Ticks skipped after a stall.
    pub ticks_skipped: u64,
    /// Telemetry dropped.
    pub telemetry_dropped: u64,
    /// Pressure frames dropped.
    pub pressure_dropped: u64,
    /// Stored telemetry samples dropped.
    pub stored_telemetry_dropped: u64,
    /// Stored pressure maps dropped.
    pub stored_pressure_dropped: u64,
    /// Lateness percentiles (50, 99) and maximum, ns (percentiles to the bucket's upper edge).
    pub lateness_p50_ns: u64,
    /// 99th percentile.
    pub lateness_p99_ns: u64,
    /// Maximum.
    pub lateness_max_ns: u64,
    /// All lateness added up, ns.
    pub lateness_sum_ns: u64,
    /// The histogram's counts, [`LATENESS_BUCKET_NS`]-wide buckets.
    pub lateness_histogram: Vec<u64>,
}

impl LoopCounters {
    /// Reads the counters.
    pub fn stats(&self) -> LoopStats {
        let histogram: Vec<u64> = self
            .lateness_buckets
            .iter()
            .map(|c| c.load(Ordering::Relaxed))
            .collect();
        let total: u64 = histogram.iter().sum();
        let percentile = |p: f64| {
            if total == 0 {
                return 0;
            }
            let want = (p * total as f64).ceil() as u64;
            let mut seen = 0;
            for (i, c) in histogram.iter().enumerate() {
                seen += c;
                if seen >= want {
                    return (i as u64 + 1) * LATENESS_BUCKET_NS;
                }
            }
            LATENESS_BUCKETS as u64 * LATENESS_BUCKET_NS
        };
        LoopStats {
            ticks: self.ticks.load(Ordering::Relaxed),
            deadline_misses: self.deadline_misses.load(Ordering::Relaxed),
            ticks_skipped: self.ticks_skipped.load(Ordering::Relaxed),
            telemetry_dropped: self.telemetry_dropped.load(Ordering::Relaxed),
            pressure_dropped: self.pressure_dropped.load(Ordering::Relaxed),
            stored_telemetry_dropped: self.stored_telemetry_dropped.load(Ordering::Relaxed),
            stored_pressure_dropped: self.stored_pressure_dropped.load(Ordering::Relaxed),
            lateness_p50_ns: percentile(0.50),
            lateness_p99_ns: percentile(0.99),
            lateness_max_ns: self.lateness_max_ns.load(Ordering::Relaxed),
            lateness_sum_ns: self.lateness_sum_ns.load(Ordering::Relaxed),
            lateness_histogram: histogram,
        }
    }

    fn record_lateness(&self, ns: u64) {
        let bucket = (ns / LATENESS_BUCKET_NS).min(LATENESS_BUCKETS as u64 - 1) as usize;
        self.lateness_buckets[bucket].fetch_add(1, Ordering::Relaxed);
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
    /// Whether a skip advances the tick count (robot time stays on the clock).
    time_on_clock: bool,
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
            time_on_clock: false,
            frame: SensorFrame::new(pressure_size.0, pressure_size.1),
            last: None,
            stored: StoredPath {
                every_ticks: ((rate_hz / TELEMETRY_STORE_HZ).round() as u64).max(1),
                ..StoredPath::default()
            },
        })
    }

    /// Whether robot time stays on the clock through a skip ([`run_from`](Self::run_from)):
    /// on, the ticks skipped after a stall advance the tick count too, so tick k's time is
    /// always k periods after robot time 0 (devices on a bus, which move in real time, and
    /// whose fault times are compared with other clocks); off (the default), robot time is the
    /// ticks run and falls behind the clock by each skip (the simulated robot, whose world runs
    /// in robot time, at any speed factor). A motion does not jump either way: the executor
    /// advances it one period per tick run.
    pub fn keep_robot_time_on_the_clock(&mut self, on: bool) {
        self.time_on_clock = on;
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
    ///
    /// A tick that wakes more than [`SKIP_AFTER_PERIODS`] after its deadline skips the schedule
    /// ahead to the last deadline at or before the moment it woke, and runs there (counted in
    /// `ticks_skipped`; the late tick is one deadline miss). With
    /// [`keep_robot_time_on_the_clock`](Self::keep_robot_time_on_the_clock) the tick count
    /// skips too, so the tick's time is that deadline; without, robot time lags the clock by
    /// the ticks skipped.
    pub fn run_from(&mut self, clock: &mut dyn Clock, start_ns: u64, stop: &AtomicBool) {
        let start = start_ns;
        let mut k: u64 = 0;
        // Whether the tick before ended after the next deadline (so a lateness it caused is
        // already counted as its miss).
        let mut missed = false;
        while !stop.load(Ordering::Relaxed) {
            k += 1;
            let mut deadline = start + k * self.period_ns;
            clock.sleep_until_ns(deadline);
            let woke = clock.now_ns();
            let late_ns = woke.saturating_sub(deadline);
            self.counters.record_lateness(late_ns);
            let behind = late_ns / self.period_ns;
            if behind > SKIP_AFTER_PERIODS {
                // Far behind (a stalled machine): start the schedule again rather than run a
                // burst of stale ticks.
                k += behind;
                deadline += behind * self.period_ns;
                if self.time_on_clock {
                    self.tick += behind;
                }
                self.counters
                    .ticks_skipped
                    .fetch_add(behind, Ordering::Relaxed);
                if !missed {
                    self.counters
                        .deadline_misses
                        .fetch_add(1, Ordering::Relaxed);
                }
            }
            self.step();
            missed = clock.now_ns() > deadline + self.period_ns;
            if missed {
                self.counters
                    .deadline_misses
                    .fetch_add(1, Ordering::Relaxed);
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

#[cfg(test)]
mod skip_tests {
    //! A stall of the machine under the loop: the ticks it missed are skipped, robot time stays
    //! on the clock when asked, and the motion under way does not jump either way.

    use super::*;
    use crate::config::{MechanismParams, RobotParams};
    use crate::control::Command;
    use crate::control::tests::{SimulatedTransfer, simulated_transfer};

    /// When the machine stops running the loop, s of robot time (the approach: rods moving).
    const STALL_AT_S: f64 = 0.5;
    /// For how long, s: fifty periods at the shipped 1 kHz, well beyond [`SKIP_AFTER_PERIODS`].
    const STALL_S: f64 = 0.05;
    /// How long the loop runs in all, s.
    const RUN_S: f64 = 1.0;

    /// A clock that jumps to every deadline (as [`SimulatedClock`]), except once: the first
    /// deadline at or after `stall_at_ns` is reached `stall_ns` late, as on a machine that did
    /// not run the loop meanwhile. It sets `stop` once it passes `stop_at_ns`.
    struct StallingClock {
        now_ns: u64,
        stall_at_ns: u64,
        stall_ns: u64,
        stalled: bool,
        stop_at_ns: u64,
        stop: Arc<AtomicBool>,
    }

    impl Clock for StallingClock {
        fn now_ns(&mut self) -> u64 {
            self.now_ns
        }
        fn sleep_until_ns(&mut self, deadline_ns: u64) {
            self.now_ns = self.now_ns.max(deadline_ns);
            if !self.stalled && self.now_ns >= self.stall_at_ns {
                self.stalled = true;
                self.now_ns += self.stall_ns;
            }
            if self.now_ns >= self.stop_at_ns {
                self.stop.store(true, Ordering::Relaxed);
            }
        }
    }

    /// Runs the loop on the simulated robot through the start of a transfer's approach, the
    /// machine stalling once; every tick's telemetry sample and the loop's counters.
    fn stalled_run(time_on_clock: bool) -> (Vec<TelemetrySample>, LoopStats, u64) {
        let robot = RobotParams::shipped();
        // The simulated world's handle lives as long as the run, as the rig's does.
        let SimulatedTransfer {
            plan,
            hardware,
            engine,
            sim: _sim,
            ..
        } = simulated_transfer(&robot, false);
        let rate_hz = robot.control.rate_hz;
        let (ends, handle) = loop_channels(&robot.control);
        let mut runner = Runner::new(
            engine,
            hardware,
            ends,
            &handle,
            rate_hz,
            (robot.tactile.rows, robot.tactile.cols),
        )
        .unwrap();
        runner.keep_robot_time_on_the_clock(time_on_clock);
        let (tx, _rx) = std::sync::mpsc::sync_channel(1);
        handle
            .commands
            .try_send(CommandEnvelope::to_channel(
                Command::Start(Box::new(plan)),
                tx,
            ))
            .unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        // Robot time 0 anywhere on the clock.
        let epoch_ns = 7_000_000_000;
        let mut clock = StallingClock {
            now_ns: epoch_ns,
            stall_at_ns: epoch_ns + (STALL_AT_S * 1e9) as u64,
            stall_ns: (STALL_S * 1e9) as u64,
            stalled: false,
            stop_at_ns: epoch_ns + (RUN_S * 1e9) as u64,
            stop: stop.clone(),
        };
        runner.run_from(&mut clock, epoch_ns, &stop);
        let samples: Vec<TelemetrySample> = handle.telemetry.try_iter().collect();
        assert_eq!(runner.engine().phase(), Phase::Approach);
        (samples, handle.counters.stats(), runner.period_ns)
    }

    /// The tick after the stall: the first whose robot time is more than a period after the
    /// one before, or, robot time lagging, the one at the stall's place in the tick count.
    fn jumps(samples: &[TelemetrySample], period_s: f64) -> Vec<(usize, f64)> {
        samples
            .windows(2)
            .enumerate()
            .filter(|(_, w)| w[1].t_s - w[0].t_s > 1.5 * period_s)
            .map(|(i, w)| (i + 1, w[1].t_s - w[0].t_s))
            .collect()
    }

    #[test]
    fn after_a_stall_robot_time_stays_on_the_clock_and_the_motion_does_not_jump() {
        let (on, stats, period_ns) = stalled_run(true);
        let period_s = period_ns as f64 * 1e-9;
        let stall_ticks = (STALL_S / period_s).round() as u64;
        // The ticks the machine did not run are skipped, counted, one deadline missed.
        assert_eq!(stats.ticks_skipped, stall_ticks);
        assert_eq!(stats.deadline_misses, 1);
        // Robot time jumps over them once: the tick after the stall is at the deadline where
        // the clock was when it ran, and every tick's time is its deadline on the clock (the
        // run ends on it).
        let jumped = jumps(&on, period_s);
        assert_eq!(jumped.len(), 1, "{jumped:?}");
        let (after, by_s) = jumped[0];
        assert!(
            (by_s - (stall_ticks + 1) as f64 * period_s).abs() < 1e-9,
            "{by_s}"
        );
        assert!(
            (on[after].t_s - (STALL_AT_S + STALL_S)).abs() < 1e-9,
            "{}",
            on[after].t_s
        );
        let last = on.last().unwrap();
        assert!((last.t_s - RUN_S).abs() < 1e-9, "{}", last.t_s);
        assert_eq!(last.tick, on.len() as u64);
        assert_eq!(
            on.len() as u64 + stall_ticks,
            (RUN_S / period_s).round() as u64
        );
        // The motion does not jump: the executor moves it one period per tick run, so no
        // rod's command changes across the skip by more than its rated speed allows in one
        // period (it picks up where it was).
        let speed = MechanismParams::shipped().limits.rod_speed_max_m_s;
        let moved = |a: &TelemetrySample, b: &TelemetrySample| {
            (0..4)
                .map(|i| (b.rod_commands_m[i] - a.rod_commands_m[i]).abs())
                .fold(0.0, f64::max)
        };
        assert!(
            on.windows(2)
                .all(|w| moved(&w[0], &w[1]) <= speed * period_s + 1e-12)
        );
        assert!(
            moved(&on[after - 100], &on[after - 1]) > 0.0,
            "the rods move"
        );

        // Without it, robot time is the ticks run (it lags the clock by the skip), and the
        // motion is the same tick for tick.
        let (off, stats, _) = stalled_run(false);
        assert_eq!(stats.ticks_skipped, stall_ticks);
        assert_eq!(stats.deadline_misses, 1);
        assert!(jumps(&off, period_s).is_empty());
        assert_eq!(off.len(), on.len());
        let lag_s = off.last().unwrap().t_s - RUN_S;
        assert!((lag_s + STALL_S).abs() < 1e-9, "{lag_s}");
        for (a, b) in on.iter().zip(&off) {
            assert_eq!(a.tick, b.tick);
            for i in 0..4 {
                assert!(
                    (a.rod_commands_m[i] - b.rod_commands_m[i]).abs() < 1e-9,
                    "tick {}: rod {} told {} with robot time on the clock, {} without",
                    a.tick,
                    i + 1,
                    a.rod_commands_m[i],
                    b.rod_commands_m[i]
                );
            }
        }
    }
}
