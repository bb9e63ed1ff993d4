//! The application core both interfaces hold an `Arc` to: it runs the control loop on its own OS
//! thread, keeps the lease, turns API calls into loop commands (and audits them with who gave
//! them), records safety events as they happen and telemetry in batches, and restores a safe
//! state after an unclean shutdown.

mod audit;
mod commands;
mod details;
mod lease;
mod recorder;
mod restore;
mod simulation;
mod transfers;

pub use commands::{Door, STOP_REASON_MAX};
pub use lease::LeaseInfo;
pub use recorder::{
    BATCH_WALL_MS, PRESSURE_BATCH_S, STORE_RETRY_MS, TELEMETRY_BATCH_S, store_pressure_once,
    store_telemetry_once,
};
pub use transfers::PLANS_PER_USER;

use crate::db::{Db, DbError};
use crate::realtime::{ScaledClock, SpeedSetting};
use crate::safety_log::SafetyLog;
use lease::LeaseState;
use robot_core::control::{
    Command, CommandEnvelope, CommandError, Engine, EngineConfig, LoopCounters, PressureFrame,
    Runner, Snapshot, SnapshotCell, TelemetrySample, loop_channels,
};
use robot_core::hardware::sim::SimHandle;
use robot_core::mechanism::{LEGS, Mechanism};
use robot_core::plan::{PlanError, Planner};
use robot_core::{MechanismParams, RobotParams};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use tokio::sync::broadcast;
use transfers::CONCURRENT_PLANS;

/// The stored rates: the loop decimates to them before anything is queued for storage.
pub use robot_core::control::{PRESSURE_STORE_HZ, TELEMETRY_STORE_HZ};
/// Capacity of the live broadcast to streams (a slow stream skips, it never slows the loop).
const BROADCAST_CAPACITY: usize = 4096;

/// Why the robot did not do what was asked.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RobotError {
    /// The state machine refused the command.
    #[error("{0}")]
    Refused(CommandError),
    /// A motion command came without the current lease.
    #[error("{0}")]
    NoLease(String),
    /// Bad input: the field and its limit.
    #[error("{field}: {message}")]
    Invalid {
        /// The field.
        field: String,
        /// What is wrong, with the limit.
        message: String,
    },
    /// The planner refused the transfer.
    #[error("{0}")]
    Infeasible(String),
    /// A record that does not exist.
    #[error("{what} {id} does not exist")]
    NotFound {
        /// What.
        what: &'static str,
        /// Its id.
        id: i64,
    },
    /// A record that exists already.
    #[error("{0}")]
    Conflict(String),
    /// A record not yet in the state this needs (a survey of a transfer still under way).
    #[error("{0}")]
    NotReady(String),
    /// The caller's role may not do this.
    #[error("{0}")]
    Forbidden(String),
    /// A start whose caller went away or waited past its deadline: nothing moved.
    #[error("{0}")]
    Abandoned(String),
    /// The user has as many plans waiting as one user may.
    #[error(
        "at most {cap} plans per user may wait at once; wait for an answer before asking again"
    )]
    TooManyPlans {
        /// The cap ([`PLANS_PER_USER`]).
        cap: usize,
    },
    /// Simulation commands on real hardware.
    #[error("the robot is not simulated: simulation commands are refused")]
    NotSimulated,
    /// The loop did not take or answer the command.
    #[error("the control loop is busy; try again")]
    Busy,
    /// Something inside failed; details are logged, not returned.
    #[error("internal error")]
    Internal(String),
}

impl From<DbError> for RobotError {
    fn from(e: DbError) -> Self {
        match e {
            DbError::NotFound { what, id } => Self::NotFound { what, id },
            DbError::Conflict(m) => Self::Conflict(m),
            other => Self::Internal(other.to_string()),
        }
    }
}

impl From<PlanError> for RobotError {
    fn from(e: PlanError) -> Self {
        match e {
            PlanError::InvalidInput {
                field,
                value,
                limit,
            } => Self::Invalid {
                field,
                message: format!("{value} is out of range: {limit}"),
            },
            other => Self::Infeasible(other.to_string()),
        }
    }
}

/// What the server was built with.
#[derive(Debug, Clone)]
pub struct RobotConfig {
    /// The mechanism file.
    pub mechanism: MechanismParams,
    /// The robot file.
    pub robot: RobotParams,
    /// Noise seed of the simulated backend.
    pub seed: u64,
    /// Which devices are on a fieldbus (all simulated without a hardware file).
    pub hardware: robot_core::hardware::file::HardwareFile,
}

/// Shared by the loop's helper threads.
struct Inner {
    db: Db,
    /// Every safety record goes through it: held in memory while the database refuses them.
    safety: Arc<SafetyLog>,
    planner: Planner,
    mechanism: Mechanism,
    robot: RobotParams,
    snapshot: Arc<SnapshotCell>,
    counters: Arc<LoopCounters>,
    commands: std::sync::mpsc::SyncSender<CommandEnvelope>,
    /// Some devices are on a fieldbus (robot time must stay wall time).
    on_bus: bool,
    sim: Option<SimHandle>,
    speed: Arc<SpeedSetting>,
    lease: Mutex<Option<LeaseState>>,
    transfer: Mutex<Option<i64>>,
    telemetry: broadcast::Sender<TelemetrySample>,
    pressure: broadcast::Sender<PressureFrame>,
    stop: Arc<AtomicBool>,
    rt: tokio::runtime::Handle,
    /// When the lease holder last showed up, in wall time.
    last_heartbeat: Mutex<Instant>,
    /// The transfer that just ended: the loop reports a stage's end in the tick after the phase
    /// that ended the transfer, and its summary still belongs to it.
    ended_transfer: Mutex<Option<i64>>,
    /// Details of finished transfers, as the records APIs serve them; dropped when one changes.
    details: Mutex<std::collections::HashMap<i64, axum::body::Bytes>>,
    /// Bumped whenever a record changes, so a copy read before the change is not cached after it.
    detail_generation: std::sync::atomic::AtomicU64,
    /// Held while a transfer is being started, so two starts cannot both pass the checks.
    starting: tokio::sync::Mutex<()>,
    /// Plans run on the blocking pool one at a time: a plan checks a whole transfer and takes a
    /// core for a while, and a flood of them must queue rather than take every core.
    planning: tokio::sync::Semaphore,
    /// Plans each user has waiting or running (user id → count), for [`PLANS_PER_USER`].
    plans_waiting: Mutex<std::collections::HashMap<i64, usize>>,
}

/// The application core.
#[derive(Clone)]
pub struct Robot {
    inner: Arc<Inner>,
    threads: Arc<Mutex<Vec<JoinHandle<()>>>>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Robot {
    /// Starts the robot: hardware up, the control loop on its own thread, the recorders; marks
    /// transfers an unclean shutdown left in motion as interrupted, and starts recovery-required
    /// when a person may still be in the sling.
    pub async fn start(config: RobotConfig, db: Db) -> anyhow::Result<Self> {
        let robot = config.robot.clone();
        // Devices on a bus act on a command a few bus cycles late: the planner leaves room to stop
        // for it and the monitor's stall check waits for it (none when simulated).
        let latency = config.hardware.latency();
        let planner = Planner::new(config.mechanism.clone(), robot.clone()).with_latency(latency);
        let mechanism = Mechanism::new(config.mechanism.clone());
        let rate = robot.control.rate_hz;
        let start = planner.parked();
        let (mut hardware, sim) =
            robot_core::hardware::build(&config.mechanism, &robot, config.seed);
        let mut fieldbus =
            crate::fieldbus::attach(&mut hardware, &config.hardware, &config.mechanism, &robot)?;
        let on_bus = fieldbus.is_some();
        let mut engine = Engine::new(
            config.mechanism.clone(),
            robot.clone(),
            EngineConfig {
                rate_hz: rate,
                heartbeat_required: true,
            },
            start,
        );
        engine.set_bus_latency(latency);
        // The rods' duty budget carries over a restart (issue 15; docs/SAFETY.md).
        engine.set_duty_used(db.restored_rod_duty(&robot.duty).await?);
        let (ends, handle) = loop_channels(&robot.control);
        let mut runner = Runner::new(
            engine,
            hardware,
            ends,
            &handle,
            rate,
            (robot.tactile.rows, robot.tactile.cols),
        )
        .map_err(|e| anyhow::anyhow!("hardware did not come up: {e}"))?;
        // Drives on a bus move in real time: after a stall robot time jumps over the ticks
        // skipped, so a fault's time in the records stays comparable with the drives' clocks.
        runner.keep_robot_time_on_the_clock(on_bus);
        let (telemetry, _) = broadcast::channel(BROADCAST_CAPACITY);
        let (pressure, _) = broadcast::channel(BROADCAST_CAPACITY);
        let speed = Arc::new(SpeedSetting::new(1.0));
        let safety = Arc::new(SafetyLog::new(db.clone()));
        tokio::spawn(safety.clone().retry_forever());
        let inner = Arc::new(Inner {
            db,
            safety,
            planner,
            mechanism,
            snapshot: handle.snapshot.clone(),
            counters: handle.counters.clone(),
            commands: handle.commands.clone(),
            sim,
            on_bus,
            speed: speed.clone(),
            lease: Mutex::new(None),
            transfer: Mutex::new(None),
            telemetry,
            pressure,
            stop: Arc::new(AtomicBool::new(false)),
            rt: tokio::runtime::Handle::current(),
            last_heartbeat: Mutex::new(Instant::now()),
            ended_transfer: Mutex::new(None),
            details: Mutex::new(std::collections::HashMap::new()),
            detail_generation: std::sync::atomic::AtomicU64::new(0),
            starting: tokio::sync::Mutex::new(()),
            planning: tokio::sync::Semaphore::new(CONCURRENT_PLANS),
            plans_waiting: Mutex::new(std::collections::HashMap::new()),
            robot,
        });
        let recovery = inner.restore_after_crash().await?;

        let mut threads = Vec::new();
        let stop = inner.stop.clone();
        let spin_us = inner.robot.control.spin_us;
        let priority = inner.robot.control.realtime_priority;
        threads.push(
            std::thread::Builder::new()
                .name("control-loop".into())
                .spawn(move || {
                    if let Err(e) = crate::realtime::make_current_thread_realtime(priority) {
                        tracing::warn!(priority, error = %e, "the control loop runs without real-time priority: ticks may be late on a busy machine");
                    }
                    let mut clock = ScaledClock::new(spin_us, speed);
                    // Robot time 0 is this reading: tick k runs k periods after it.
                    let start = robot_core::control::Clock::now_ns(&mut clock);
                    if on_bus {
                        crate::fieldbus::log_robot_epoch(clock.monotonic_ns_at(start));
                    }
                    runner.run_from(&mut clock, start, &stop);
                    // Brakes on, devices down: the loop is the last to touch the hardware.
                    if let Err(e) = runner.shut_down() {
                        tracing::error!(error = %e, "hardware shutdown");
                    }
                    // Then the buses, whose last cycle quick-stops every drive.
                    if let Some(f) = fieldbus.as_mut() {
                        f.stop();
                    }
                })?,
        );
        let robot_core::control::LoopHandle {
            telemetry: telemetry_rx,
            pressure: pressure_rx,
            stored_telemetry,
            stored_pressure,
            events: events_rx,
            ..
        } = handle;
        // The recorders, a thread each, named in this order (as many names as recorders).
        let names: [&str; 5] = [
            "events",
            "telemetry",
            "pressure",
            "stored-telemetry",
            "stored-pressure",
        ];
        let recorders: [Box<dyn FnOnce(Arc<Inner>) + Send>; 5] = [
            Box::new(move |i| i.record_events(events_rx)),
            Box::new(move |i| i.record_telemetry(telemetry_rx)),
            Box::new(move |i| i.record_pressure(pressure_rx)),
            Box::new(move |i| i.store(stored_telemetry)),
            Box::new(move |i| i.store(stored_pressure)),
        ];
        for (name, record) in names.into_iter().zip(recorders) {
            let i = inner.clone();
            threads.push(
                std::thread::Builder::new()
                    .name(name.into())
                    .spawn(move || record(i))?,
            );
        }
        let me = Self {
            inner,
            threads: Arc::new(Mutex::new(threads)),
        };
        tokio::spawn(me.clone().watch_heartbeat());
        tokio::spawn(crate::db::duty::keep_saved(
            me.inner.db.clone(),
            me.inner.snapshot.clone(),
            me.inner.stop.clone(),
        ));
        if let Some(transfer_id) = recovery {
            *lock(&me.inner.transfer) = Some(transfer_id);
            me.send(Command::FileUnder(transfer_id as u64)).await?;
            me.send(Command::MarkRecoveryRequired).await?;
        }
        Ok(me)
    }

    /// The database.
    pub fn db(&self) -> &Db {
        &self.inner.db
    }
    /// The robot file.
    pub fn params(&self) -> &RobotParams {
        &self.inner.robot
    }
    /// The planner.
    pub fn planner(&self) -> &Planner {
        &self.inner.planner
    }
    /// The loop's counters.
    pub fn counters(&self) -> &LoopCounters {
        &self.inner.counters
    }
    /// The latest state.
    pub fn snapshot(&self) -> Snapshot {
        self.inner.snapshot.read()
    }
    /// The transfer in progress.
    pub fn current_transfer(&self) -> Option<i64> {
        *lock(&self.inner.transfer)
    }
    /// Live telemetry.
    pub fn subscribe_telemetry(&self) -> broadcast::Receiver<TelemetrySample> {
        self.inner.telemetry.subscribe()
    }
    /// Live pressure frames.
    pub fn subscribe_pressure(&self) -> broadcast::Receiver<PressureFrame> {
        self.inner.pressure.subscribe()
    }
    /// Whether the backend is simulated.
    pub fn simulated(&self) -> bool {
        self.inner.sim.is_some()
    }
    /// The simulated time factor (0 = as fast as possible).
    pub fn speed_factor(&self) -> f64 {
        self.inner.speed.get()
    }

    /// Stops taking commands, brings the robot to a braked hold, stops the loop and flushes the
    /// recorders. A transfer under way is left `held` (and shows as interrupted on the next start
    /// if it is never finished).
    pub async fn shut_down(&self) {
        if self.snapshot().phase().is_motion() {
            // A pause ramps the motion down along its path and brakes when stopped.
            let _ = self.send(Command::Pause).await;
            let until = Instant::now() + Duration::from_secs(3);
            while Instant::now() < until && !self.at_rest().await {}
        }
        self.inner.stop.store(true, Ordering::Relaxed);
        let threads: Vec<JoinHandle<()>> = lock(&self.threads).drain(..).collect();
        let _ = tokio::task::spawn_blocking(move || {
            for t in threads {
                let _ = t.join();
            }
        })
        .await;
        // The last try for safety records still held: after it they exist only in the log.
        if !self.inner.safety.flush().await {
            tracing::error!(
                held = self.inner.safety.held(),
                "stopping with safety records the database would not take"
            );
        }
        if let Err(e) = self.inner.db.save_rod_duty_of(&self.snapshot()).await {
            tracing::warn!(error = %e, "cannot save the rods' duty budget");
        }
    }

    /// Whether nothing moved over a short wait.
    async fn at_rest(&self) -> bool {
        let a = self.snapshot();
        tokio::time::sleep(Duration::from_millis(20)).await;
        let b = self.snapshot();
        (0..LEGS).all(|i| (a.rod_lengths_m[i] - b.rod_lengths_m[i]).abs() < 1e-5)
            && (a.axes.to_array().iter())
                .zip(b.axes.to_array().iter())
                .all(|(a, b)| (a - b).abs() < 1e-4)
    }
}
