//! The application core both interfaces hold an `Arc` to: it runs the control loop on its own OS
//! thread, keeps the lease, turns API calls into loop commands (and audits them with who gave
//! them), records safety events as they happen and telemetry in batches, and restores a safe
//! state after an unclean shutdown.

use crate::auth::{Role, User};
use crate::db::{Db, DbError, PressureMapRow, TelemetryRow, TransferFilter};
use crate::realtime::{ScaledClock, SpeedSetting};
use crate::safety_log::{Recorded, SafetyLog, SafetyRecord, StorageFault};
use robot_core::control::{
    Command, CommandEnvelope, CommandError, Engine, EngineConfig, Event, LoopCounters, PauseCause,
    Phase, PressureFrame, Runner, Snapshot, SnapshotCell, TelemetrySample, loop_channels,
};
use robot_core::hardware::sim::{InjectedFault, Scenario, SimHandle};
use robot_core::mechanism::{LEGS, Mechanism};
use robot_core::plan::{
    AXES, Axes, CHASSIS, LIFT, PITCH, Patient, PlanError, Planner, SLEW, SLIDE, Stage, Surface,
    TransferRequest, X, YAW, Z,
};
use robot_core::{MechanismParams, RobotParams};
use serde_json::json;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, sync_channel};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use tokio::sync::broadcast;

/// How long an API call waits for the loop to answer a command (ours: a tick is at most 10 ms at
/// the slowest speed factor).
const COMMAND_TIMEOUT: Duration = Duration::from_secs(2);
/// Longest note kept with a lease in the audit log, characters (ours).
const LEASE_NOTE_MAX: usize = 200;
/// Plans one user may have waiting or running at once (ours): a flood of plans from one client
/// waits behind its own cap, and the others' plans (and every start) still get their turn.
pub const PLANS_PER_USER: usize = 4;
/// Plans computed at once (ours): one core plans, the other serves the API.
const CONCURRENT_PLANS: usize = 1;
/// The stored rates: the loop decimates to them before anything is queued for storage.
pub use robot_core::control::{PRESSURE_STORE_HZ, TELEMETRY_STORE_HZ};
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
/// Capacity of the live broadcast to streams (a slow stream skips, it never slows the loop).
const BROADCAST_CAPACITY: usize = 4096;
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

/// The control lease.
#[derive(Debug, Clone, PartialEq)]
pub struct LeaseInfo {
    /// The lease id the holder sends with every motion command.
    pub lease_id: String,
    /// Who holds it.
    pub holder: String,
    /// Their user id.
    pub user_id: i64,
    /// For how long, s.
    pub held_for_s: f64,
}

#[derive(Debug, Clone)]
struct LeaseState {
    id: String,
    holder: String,
    user_id: i64,
    since: Instant,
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
    details: Mutex<std::collections::HashMap<i64, Arc<str>>>,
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

/// Runs `work` on a task of its own, so it is carried to its end even if the caller goes away
/// (a dropped request) and nothing is left half-done or unaudited.
async fn to_the_end<T: Send + 'static>(
    work: impl Future<Output = Result<T, RobotError>> + Send + 'static,
) -> Result<T, RobotError> {
    tokio::spawn(work)
        .await
        .map_err(|e| RobotError::Internal(e.to_string()))?
}

/// One plan a user has waiting or running; counted in `Inner::plans_waiting` while it lives.
struct PlanTicket<'a> {
    waiting: &'a Mutex<std::collections::HashMap<i64, usize>>,
    user_id: i64,
}

impl<'a> PlanTicket<'a> {
    /// Counts a plan for `user_id`, refused once the user has [`PLANS_PER_USER`].
    fn take(
        waiting: &'a Mutex<std::collections::HashMap<i64, usize>>,
        user_id: i64,
    ) -> Result<Self, RobotError> {
        let mut counts = lock(waiting);
        let n = counts.entry(user_id).or_insert(0);
        if *n >= PLANS_PER_USER {
            return Err(RobotError::TooManyPlans {
                cap: PLANS_PER_USER,
            });
        }
        *n += 1;
        Ok(Self { waiting, user_id })
    }
}

impl Drop for PlanTicket<'_> {
    fn drop(&mut self) {
        let mut counts = lock(self.waiting);
        if let Some(n) = counts.get_mut(&self.user_id) {
            *n = n.saturating_sub(1);
            if *n == 0 {
                counts.remove(&self.user_id);
            }
        }
    }
}

impl Robot {
    /// Starts the robot: hardware up, the control loop on its own thread, the recorders; marks
    /// transfers an unclean shutdown left in motion as interrupted, and starts recovery-required
    /// when a person may still be in the sling.
    pub async fn start(config: RobotConfig, db: Db) -> anyhow::Result<Self> {
        let robot = config.robot.clone();
        let planner = Planner::new(config.mechanism.clone(), robot.clone());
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
                    if on_bus {
                        crate::fieldbus::log_robot_epoch();
                    }
                    runner.run(&mut clock, &stop);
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
        let i = inner.clone();
        threads.push(
            std::thread::Builder::new()
                .name("events".into())
                .spawn(move || i.record_events(events_rx))?,
        );
        let i = inner.clone();
        threads.push(
            std::thread::Builder::new()
                .name("telemetry".into())
                .spawn(move || i.record_telemetry(telemetry_rx))?,
        );
        let i = inner.clone();
        threads.push(
            std::thread::Builder::new()
                .name("pressure".into())
                .spawn(move || i.record_pressure(pressure_rx))?,
        );
        let i = inner.clone();
        threads.push(
            std::thread::Builder::new()
                .name("stored-telemetry".into())
                .spawn(move || i.store_telemetry(stored_telemetry))?,
        );
        let i = inner.clone();
        threads.push(
            std::thread::Builder::new()
                .name("stored-pressure".into())
                .spawn(move || i.store_pressure(stored_pressure))?,
        );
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

    /// Refuses a command that would start motion while the records cannot be written (the
    /// emergency stop, pause and holds always go through), and any command but those while the
    /// safety hold is full.
    fn storage_allows(&self, command: &Command) -> Result<(), RobotError> {
        let starts_motion = matches!(
            command,
            Command::Start(_)
                | Command::ConfirmSling
                | Command::Resume
                | Command::Abort
                | Command::LowerOnto(_)
                | Command::Recover(_)
        );
        let stops = matches!(
            command,
            Command::EmergencyStop
                | Command::Pause
                | Command::Heartbeat
                | Command::RequireHeartbeat(_)
        );
        self.storage_refusal(command.name(), starts_motion, stops)
    }

    fn storage_refusal(
        &self,
        name: &'static str,
        starts_motion: bool,
        stops: bool,
    ) -> Result<(), RobotError> {
        let refuse = |reason: String| {
            Err(RobotError::Refused(CommandError {
                command: name,
                phase: self.snapshot().phase().name(),
                reason,
            }))
        };
        if let Some(fault) = self.storage_fault()
            && starts_motion
        {
            return refuse(format!(
                "the records cannot be written ({}; {} safety records held since {}): no new motion until they can; the emergency stop and pause still work",
                fault.error, fault.held, fault.since
            ));
        }
        if !stops && !self.inner.safety.has_room() {
            return refuse("the records cannot be written and the safety hold is full: only the emergency stop and pause are taken".into());
        }
        Ok(())
    }

    /// Sends a command and waits for the loop's answer.
    async fn send(&self, command: Command) -> Result<Phase, RobotError> {
        self.storage_allows(&command)?;
        let (tx, rx) = sync_channel(1);
        self.inner
            .commands
            .try_send(CommandEnvelope {
                command,
                reply: Some(tx),
            })
            .map_err(|_| RobotError::Busy)?;
        let reply = tokio::task::spawn_blocking(move || rx.recv_timeout(COMMAND_TIMEOUT))
            .await
            .map_err(|e| RobotError::Internal(e.to_string()))?
            .map_err(|_| RobotError::Busy)?;
        reply.map_err(RobotError::Refused)
    }

    /// Sends a command on a user's behalf and audits it, accepted or refused. Runs to the end
    /// even if the caller goes away (a dropped request), so no command goes unaudited.
    pub async fn command(&self, user: &User, command: Command) -> Result<Phase, RobotError> {
        let this = self.clone();
        let user = user.clone();
        to_the_end(async move { this.command_audited(&user, command).await }).await
    }

    async fn command_audited(&self, user: &User, command: Command) -> Result<Phase, RobotError> {
        let name = command.name();
        let result = self.send(command).await;
        let detail = match &result {
            Ok(p) => json!({"accepted": true, "phase": p.name()}),
            Err(e) => json!({"accepted": false, "reason": e.to_string()}),
        };
        let t = self.snapshot().t_s;
        self.inner
            .log(
                self.current_transfer(),
                "command",
                name,
                &detail,
                Some(user.id),
                Some(t),
            )
            .await;
        result
    }

    // --- the lease -----------------------------------------------------------------------------

    fn note_heartbeat(&self) {
        *lock(&self.inner.last_heartbeat) = Instant::now();
    }

    /// The dead-man watchdog in wall time: while anything moves, the lease holder must show up
    /// every `control.heartbeat_timeout_ms` or the robot pauses. (The loop checks the same in
    /// robot time, which is wall time only at speed 1; this one holds at any simulation speed.)
    async fn watch_heartbeat(self) {
        let timeout =
            Duration::from_secs_f64(self.inner.robot.control.heartbeat_timeout_ms / 1000.0);
        let mut tick = tokio::time::interval(Duration::from_millis(20));
        loop {
            tick.tick().await;
            if self.inner.stop.load(Ordering::Relaxed) {
                return;
            }
            let phase = self.snapshot().phase();
            let moving = phase.is_motion() && phase != Phase::Paused;
            let lapsed =
                lock(&self.inner.last_heartbeat).elapsed() > timeout || self.lease().is_none();
            if moving
                && lapsed
                && let Ok(p) = self.send(Command::Pause).await
            {
                {
                    let detail =
                        json!({"phase": p.name(), "lease_holder": self.lease().map(|l| l.holder)});
                    self.inner
                        .log(
                            self.current_transfer(),
                            "heartbeat",
                            "lapse",
                            &detail,
                            None,
                            Some(self.snapshot().t_s),
                        )
                        .await;
                }
            }
        }
    }

    /// The current lease.
    pub fn lease(&self) -> Option<LeaseInfo> {
        lock(&self.inner.lease).as_ref().map(|l| LeaseInfo {
            lease_id: l.id.clone(),
            holder: l.holder.clone(),
            user_id: l.user_id,
            held_for_s: l.since.elapsed().as_secs_f64(),
        })
    }

    /// Takes the lease; take-over needs a reason and is audited. The lease belongs to the user
    /// (the token) that takes it, and its holder is shown by that user's name: `note` is only
    /// recorded in the audit log (which tablet, say), never shown as the holder. Taking it again
    /// while a transfer is under way, even as the same user, is a take-over: the old lease id
    /// (perhaps on another tablet) stops working, so it needs `take_over` and a reason too.
    pub async fn acquire_lease(
        &self,
        user: &User,
        note: &str,
        take_over: bool,
        reason: &str,
    ) -> Result<LeaseInfo, RobotError> {
        user.require(&[Role::Nurse, Role::Engineer, Role::Admin])
            .map_err(|e| RobotError::Forbidden(e.to_string()))?;
        let holder = user.name.clone();
        let note: String = note.trim().chars().take(LEASE_NOTE_MAX).collect();
        let under_way = self.current_transfer().is_some();
        let previous = {
            let mut lease = lock(&self.inner.lease);
            if let Some(current) = lease.as_ref() {
                let other = current.user_id != user.id;
                if (other || under_way) && !take_over {
                    return Err(RobotError::NoLease(if other {
                        format!(
                            "the lease is held by {} for {:.0} s; take it over with a reason",
                            current.holder,
                            current.since.elapsed().as_secs_f64()
                        )
                    } else {
                        "you hold the lease already and a transfer is under way; taking it \
                         again ends your current lease id, so it is a take-over and needs a reason"
                            .to_string()
                    }));
                }
                if (other || under_way) && reason.trim().is_empty() {
                    return Err(RobotError::Invalid {
                        field: "reason".into(),
                        message: "a take-over needs a reason".into(),
                    });
                }
            }
            let id = crate::auth::new_token().map_err(|e| RobotError::Internal(e.to_string()))?;
            lease.replace(LeaseState {
                id: id.replacen(crate::auth::TOKEN_PREFIX, "lease_", 1),
                holder: holder.clone(),
                user_id: user.id,
                since: Instant::now(),
            })
        };
        let took_over = previous
            .as_ref()
            .is_some_and(|p| p.user_id != user.id || under_way);
        let detail = json!({"holder": holder, "note": note, "take_over": took_over, "from": previous.map(|p| p.holder), "reason": reason});
        self.inner
            .log(
                self.current_transfer(),
                "lease",
                "acquire",
                &detail,
                Some(user.id),
                Some(self.snapshot().t_s),
            )
            .await;
        // The new holder's heartbeat starts now.
        self.note_heartbeat();
        let _ = self.send(Command::Heartbeat).await;
        self.lease()
            .ok_or_else(|| RobotError::Internal("the lease vanished".into()))
    }

    /// Checks that a lease id is the current lease and that `user` (the token) took it: a lease
    /// id seen over someone's shoulder, or in a log, is no use to anyone else.
    pub fn check_lease(&self, user: &User, lease_id: &str) -> Result<(), RobotError> {
        match lock(&self.inner.lease).as_ref() {
            Some(l) if l.id == lease_id && !lease_id.is_empty() && l.user_id == user.id => Ok(()),
            Some(l) if l.id == lease_id && !lease_id.is_empty() => {
                Err(RobotError::NoLease(format!(
                    "this lease belongs to {}, who took it; take the lease yourself (a take-over \
                 needs a reason)",
                    l.holder
                )))
            }
            Some(l) => Err(RobotError::NoLease(format!(
                "this command needs the control lease, held by {}",
                l.holder
            ))),
            None => Err(RobotError::NoLease(
                "this command needs the control lease; acquire it first".into(),
            )),
        }
    }

    /// Gives the lease back.
    pub async fn release_lease(&self, user: &User, lease_id: &str) -> Result<(), RobotError> {
        self.check_lease(user, lease_id)?;
        lock(&self.inner.lease).take();
        self.inner
            .log(
                self.current_transfer(),
                "lease",
                "release",
                &json!({}),
                Some(user.id),
                Some(self.snapshot().t_s),
            )
            .await;
        Ok(())
    }

    /// The lease holder is there.
    pub async fn heartbeat(&self, user: &User, lease_id: &str) -> Result<(), RobotError> {
        self.check_lease(user, lease_id)?;
        self.note_heartbeat();
        self.inner
            .commands
            .try_send(CommandEnvelope::fire(Command::Heartbeat))
            .map_err(|_| RobotError::Busy)
    }

    /// A motion command with the lease.
    pub async fn leased(
        &self,
        user: &User,
        lease_id: &str,
        command: Command,
    ) -> Result<Phase, RobotError> {
        self.check_lease(user, lease_id)?;
        self.note_heartbeat();
        self.command(user, command).await
    }

    // --- transfers ---------------------------------------------------------------------------

    /// Where the robot is: the measured axes with the spreader's pose from its rods.
    fn measured_axes(&self) -> Axes {
        let s = self.snapshot();
        let mut a: Axes = [0.0; AXES];
        a[CHASSIS] = s.axes[0];
        a[SLEW] = s.axes[1];
        a[SLIDE] = s.axes[2];
        a[LIFT] = s.axes[3];
        let home = self.inner.mechanism.home();
        let pose = self
            .inner
            .mechanism
            .forward_kinematics(&s.rod_lengths_m, &home)
            .map(|f| f.pose)
            .unwrap_or(home);
        a[X] = pose.x_m();
        a[Z] = pose.z_m();
        a[PITCH] = pose.pitch_rad();
        a[YAW] = pose.yaw_rad();
        a
    }

    /// Plans a transfer for a stored patient without moving, on `user`'s behalf: plans take
    /// turns (one at a time, see [`CONCURRENT_PLANS`]) and each user may have at most
    /// [`PLANS_PER_USER`] waiting. Starts do not wait in this queue.
    pub async fn plan(
        &self,
        user: &User,
        patient: Patient,
        from: Surface,
        to: Surface,
        distance_m: Option<f64>,
    ) -> Result<robot_core::plan::Plan, RobotError> {
        let request = TransferRequest::new(patient, from, to, distance_m, &self.inner.robot)?;
        let _queued = PlanTicket::take(&self.inner.plans_waiting, user.id)?;
        let _turn = self
            .inner
            .planning
            .acquire()
            .await
            .map_err(|e| RobotError::Internal(e.to_string()))?;
        self.plan_now(request).await
    }

    /// Plans from where the robot is now, without waiting for a turn.
    async fn plan_now(
        &self,
        request: TransferRequest,
    ) -> Result<robot_core::plan::Plan, RobotError> {
        let planner = self.inner.planner.clone();
        let start = self.measured_axes();
        tokio::task::spawn_blocking(move || planner.plan(&request, &start))
            .await
            .map_err(|e| RobotError::Internal(e.to_string()))?
            .map_err(RobotError::from)
    }

    /// For a refused transfer, the nearest seat height of one of its surfaces at which it would
    /// plan from where the robot is now (`Planner::seat_advice`); `None` when it plans as it is
    /// or no seat height cures it. Takes its turn with the other plans: it re-plans a dozen times.
    pub async fn seat_advice(
        &self,
        patient: Patient,
        from: Surface,
        to: Surface,
        distance_m: Option<f64>,
    ) -> Result<Option<robot_core::plan::SeatAdvice>, RobotError> {
        let request = TransferRequest::new(patient, from, to, distance_m, &self.inner.robot)?;
        let planner = self.inner.planner.clone();
        let _turn = self
            .inner
            .planning
            .acquire()
            .await
            .map_err(|e| RobotError::Internal(e.to_string()))?;
        let start = self.measured_axes();
        tokio::task::spawn_blocking(move || planner.seat_advice(&request, &start))
            .await
            .map_err(|e| RobotError::Internal(e.to_string()))
    }

    /// A stored patient as the planner's patient (refused if outside the robot's range).
    pub async fn patient(&self, patient_id: i64) -> Result<Patient, RobotError> {
        let p = self.inner.db.patient(patient_id).await?;
        Ok(Patient::new(p.height_mm, p.weight_kg, &self.inner.robot)?)
    }

    /// Plans and starts a transfer. Runs on a task of its own, so a created transfer is always
    /// either started or marked refused; but it moves the robot only while `waiting` says the
    /// caller is still there and within its deadline (an abandoned start moves nothing and is
    /// audited as refused). It plans at once, ahead of any queued [`Robot::plan`].
    #[allow(clippy::too_many_arguments)]
    pub async fn start_transfer(
        &self,
        user: &User,
        lease_id: &str,
        patient_id: i64,
        from: Surface,
        to: Surface,
        distance_m: Option<f64>,
        waiting: crate::waiting::Waiting,
    ) -> Result<(i64, Phase, f64), RobotError> {
        let this = self.clone();
        let user = user.clone();
        let lease_id = lease_id.to_owned();
        to_the_end(async move {
            let mut waiting = waiting;
            let _one_at_a_time = this.inner.starting.lock().await;
            let started = this
                .start_transfer_now(
                    &user,
                    &lease_id,
                    patient_id,
                    (from, to, distance_m),
                    &mut waiting,
                )
                .await;
            if let Err(RobotError::Abandoned(why)) = &started {
                tracing::warn!(user = %crate::logsafe::escaped(&user.name), "a start was abandoned before the robot moved");
                let detail = json!({"accepted": false, "abandoned": true, "reason": why});
                this.inner
                    .log(
                        None,
                        "command",
                        "start",
                        &detail,
                        Some(user.id),
                        Some(this.snapshot().t_s),
                    )
                    .await;
            }
            started
        })
        .await
    }

    async fn start_transfer_now(
        &self,
        user: &User,
        lease_id: &str,
        patient_id: i64,
        (from, to, distance_m): (Surface, Surface, Option<f64>),
        waiting: &mut crate::waiting::Waiting,
    ) -> Result<(i64, Phase, f64), RobotError> {
        waiting.still_wanted().map_err(RobotError::Abandoned)?;
        self.check_lease(user, lease_id)?;
        // Before anything is created: a refused start leaves no record behind.
        self.storage_refusal("start", true, false)?;
        if !self.snapshot().phase().can_start() {
            return Err(RobotError::Refused(CommandError {
                command: "start",
                phase: self.snapshot().phase().name(),
                reason: "a transfer is already under way or the robot is held".into(),
            }));
        }
        self.note_heartbeat();
        let patient = self.patient(patient_id).await?;
        let request = TransferRequest::new(patient, from, to, distance_m, &self.inner.robot)?;
        let plan = match self.plan_now(request).await {
            // The refusal says what would work, when a seat height would.
            Err(RobotError::Infeasible(reason)) => {
                return Err(RobotError::Infeasible(
                    match self.seat_advice(patient, from, to, distance_m).await {
                        Ok(Some(advice)) => format!("{reason}; {advice}"),
                        _ => reason,
                    },
                ));
            }
            other => other?,
        };
        // Nothing is created, and nothing moves, for a caller who is no longer there.
        waiting.still_wanted().map_err(RobotError::Abandoned)?;
        self.check_lease(user, lease_id)?;
        if let Some(sim) = &self.inner.sim {
            // The simulated person behind a record is not quite the one entered, and is the
            // same person every time (drawn from the patient's id): docs/CONTROL.md.
            let person = robot_core::hardware::world::PersonDraw::for_seed(patient_id as u64);
            sim.set_scenario(Scenario::from_plan(&self.inner.planner, &plan).with_person(person));
        }
        let duration = plan.duration_s();
        let r = &plan.request;
        let id = self
            .inner
            .db
            .create_transfer(
                patient_id,
                (r.source.kind().name(), r.source.seat_height_m() * 1000.0),
                (
                    r.destination.kind().name(),
                    r.destination.seat_height_m() * 1000.0,
                ),
                r.distance_m,
                duration,
                Some(user.id),
            )
            .await?;
        *lock(&self.inner.transfer) = Some(id);
        // Every sample of the transfer is tagged with its id in the loop, from the start's tick.
        self.send(Command::FileUnder(id as u64)).await?;
        self.inner
            .log(
                Some(id),
                "transfer",
                "created",
                &json!({"patient_id": patient_id, "planned_duration_s": duration}),
                Some(user.id),
                Some(self.snapshot().t_s),
            )
            .await;
        match self
            .command_audited(user, Command::Start(Box::new(plan)))
            .await
        {
            Ok(phase) => Ok((id, phase, duration)),
            Err(e) => {
                self.inner.db.set_outcome(id, "refused").await?;
                *lock(&self.inner.transfer) = None;
                Err(e)
            }
        }
    }

    /// A planned lowering from where the robot is onto a surface within reach: after an abort in
    /// transport (`recovery` false) or as a recovery (true, at the recovery speed). Runs to the end
    /// even if the caller goes away, so the simulated surface and the command stay together.
    pub async fn lower_onto(
        &self,
        user: &User,
        lease_id: &str,
        surface: Surface,
        recovery: bool,
    ) -> Result<Phase, RobotError> {
        let this = self.clone();
        let user = user.clone();
        let lease_id = lease_id.to_owned();
        to_the_end(async move {
            this.lower_onto_now(&user, &lease_id, surface, recovery)
                .await
        })
        .await
    }

    async fn lower_onto_now(
        &self,
        user: &User,
        lease_id: &str,
        surface: Surface,
        recovery: bool,
    ) -> Result<Phase, RobotError> {
        self.check_lease(user, lease_id)?;
        let transfer = self.current_transfer().ok_or(RobotError::Invalid {
            field: "transfer".into(),
            message: "no transfer is in progress".into(),
        })?;
        let patient_id = self.inner.db.transfer(transfer).await?.patient_id;
        let patient = self.patient(patient_id).await?;
        let from = self.measured_axes();
        let p = &self.inner.robot.planner;
        let fraction = if recovery {
            p.recovery_speed_fraction
        } else {
            p.speed_fraction
        };
        let planner = self.inner.planner.clone();
        let motion = tokio::task::spawn_blocking(move || {
            planner.lowering(&from, &surface, &patient, Stage::Lower, fraction)
        })
        .await
        .map_err(|e| RobotError::Internal(e.to_string()))??;
        if let (Some(sim), Some(end)) = (&self.inner.sim, motion.end()) {
            sim.add_surface(&surface, self.inner.planner.sling_position_m(&end));
        }
        let command = if recovery {
            Command::Recover(Box::new(motion))
        } else {
            Command::LowerOnto(Box::new(motion))
        };
        self.note_heartbeat();
        self.command(user, command).await
    }

    // --- simulation --------------------------------------------------------------------------

    fn sim(&self) -> Result<&SimHandle, RobotError> {
        self.inner.sim.as_ref().ok_or(RobotError::NotSimulated)
    }

    /// Sets the simulated time factor (0 = as fast as possible).
    pub async fn set_speed(&self, user: &User, factor: f64) -> Result<f64, RobotError> {
        self.sim()?;
        if self.inner.on_bus && factor != 1.0 {
            // Drives on a bus move in wall time: robot time must be wall time too.
            return Err(RobotError::Invalid {
                field: "factor".into(),
                message: format!(
                    "{factor}: devices are on a fieldbus, which runs in real time; only 1 is accepted"
                ),
            });
        }
        if !(factor == 0.0 || (0.1..=1000.0).contains(&factor)) {
            return Err(RobotError::Invalid {
                field: "factor".into(),
                message: format!("{factor} is out of range: 0.1–1000, or as fast as possible"),
            });
        }
        self.inner.speed.set(factor);
        // Robot time is wall time only at speed 1; elsewhere the wall-time watchdog alone keeps
        // the dead-man.
        let _ = self.send(Command::RequireHeartbeat(factor == 1.0)).await;
        self.note_heartbeat();
        self.inner
            .log(
                self.current_transfer(),
                "simulation",
                "set_speed",
                &json!({"factor": factor}),
                Some(user.id),
                Some(self.snapshot().t_s),
            )
            .await;
        Ok(factor)
    }

    /// Injects a fault `T` seconds of robot time from now.
    pub async fn inject_fault(&self, user: &User, spec: &str) -> Result<f64, RobotError> {
        let sim = self.sim()?;
        let mut fault = InjectedFault::parse(spec).map_err(|m| RobotError::Invalid {
            field: "spec".into(),
            message: m,
        })?;
        fault.at_s += self.snapshot().t_s;
        sim.inject(fault);
        self.inner
            .log(
                self.current_transfer(),
                "simulation",
                "inject_fault",
                &json!({"spec": spec, "at_s": fault.at_s}),
                Some(user.id),
                Some(self.snapshot().t_s),
            )
            .await;
        Ok(fault.at_s)
    }

    /// Clears every injected fault.
    pub async fn clear_faults(&self, user: &User) -> Result<(), RobotError> {
        self.sim()?.clear_faults();
        self.inner
            .log(
                self.current_transfer(),
                "simulation",
                "clear_faults",
                &json!({}),
                Some(user.id),
                Some(self.snapshot().t_s),
            )
            .await;
        Ok(())
    }

    // --- shutdown ------------------------------------------------------------------------------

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
            && (0..4).all(|i| (a.axes[i] - b.axes[i]).abs() < 1e-4)
    }

    /// A finished transfer's cached detail (JSON).
    pub fn cached_detail(&self, id: i64) -> Option<Arc<str>> {
        lock(&self.inner.details).get(&id).cloned()
    }

    /// The records' generation: read it before reading a record to cache.
    pub fn detail_generation(&self) -> u64 {
        self.inner.detail_generation.load(Ordering::SeqCst)
    }

    /// Caches a finished transfer's detail, read at `generation`, unless a record changed since.
    pub fn cache_detail(&self, id: i64, detail: Arc<str>, generation: u64) {
        let mut details = lock(&self.inner.details);
        if self.detail_generation() == generation {
            details.insert(id, detail);
        }
    }

    /// Drops a transfer's cached detail (its record changed).
    pub fn invalidate_detail(&self, id: i64) {
        self.inner.invalidate_detail(id);
    }

    /// Transfers matching a filter (for the records APIs).
    pub async fn transfers(
        &self,
        f: &TransferFilter,
        limit: i64,
        offset: i64,
    ) -> Result<(Vec<crate::db::TransferRow>, i64), RobotError> {
        Ok(self.inner.db.list_transfers(f, limit, offset).await?)
    }
}

impl Inner {
    fn invalidate_detail(&self, id: i64) {
        let mut details = lock(&self.details);
        self.detail_generation.fetch_add(1, Ordering::SeqCst);
        details.remove(&id);
    }

    fn transfer(&self) -> Option<i64> {
        *lock(&self.transfer)
    }

    /// Marks transfers left in motion as interrupted; returns the one whose person may still be
    /// in the sling.
    async fn restore_after_crash(&self) -> Result<Option<i64>, DbError> {
        let mut recovery = None;
        for t in self.db.unfinished_transfers().await? {
            let events = self.db.events(t.id).await?;
            let phases: Vec<Phase> = events
                .iter()
                .filter(|e| e.kind == "phase")
                .filter_map(|e| Phase::ALL.into_iter().find(|p| p.name() == e.name))
                .collect();
            let last_phase = phases.last().copied();
            let carrying = person_may_be_in_sling(&phases);
            self.db.set_outcome(t.id, "interrupted").await?;
            self.invalidate_detail(t.id);
            self.db
                .log_event(Some(t.id), "transfer", "interrupted", &json!({"last_phase": last_phase.map(|p| p.name()), "person_may_be_in_sling": carrying}), None, None)
                .await?;
            if carrying {
                recovery = Some(t.id);
            }
        }
        Ok(recovery)
    }

    /// Records a safety event through the safety log (held in memory if the database refuses).
    async fn log(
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

    fn record_events(self: Arc<Self>, rx: Receiver<Event>) {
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
    fn record_telemetry(self: Arc<Self>, rx: Receiver<TelemetrySample>) {
        for s in rx {
            let _ = self.telemetry.send(s);
        }
    }

    /// The live pressure maps: every frame to the streams.
    fn record_pressure(self: Arc<Self>, rx: Receiver<PressureFrame>) {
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
    fn store_telemetry(self: Arc<Self>, rx: Receiver<TelemetrySample>) {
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
    fn store_pressure(self: Arc<Self>, rx: Receiver<PressureFrame>) {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_user_may_have_only_so_many_plans_waiting() {
        let waiting = Mutex::new(std::collections::HashMap::new());
        let held: Vec<PlanTicket<'_>> = (0..PLANS_PER_USER)
            .map(|_| PlanTicket::take(&waiting, 1).unwrap())
            .collect();
        let e = PlanTicket::take(&waiting, 1).err().unwrap();
        assert!(matches!(e, RobotError::TooManyPlans { cap } if cap == PLANS_PER_USER));
        assert!(
            e.to_string()
                .contains(&format!("at most {PLANS_PER_USER} plans"))
        );
        // Another user's plans are not held up by the first user's.
        let other = PlanTicket::take(&waiting, 2).unwrap();
        drop(held);
        let again = PlanTicket::take(&waiting, 1).unwrap();
        drop((other, again));
        assert!(lock(&waiting).is_empty());
    }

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
