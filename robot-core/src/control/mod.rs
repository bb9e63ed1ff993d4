//! The transfer controller: the state machine and the control loop that moves a person.
//!
//! - [`Engine`] is the pure core of one tick: it takes the sensor frame and the commands that
//!   arrived, advances the state machine and the planned motion, checks for faults, and fills the
//!   actuator frame and a telemetry sample. It reads no clock: time is the frame's.
//! - [`Runner`] drives an engine and a [`crate::hardware::Hardware`] backend tick by tick, either as
//!   fast as possible ([`Runner::step`]) or against a [`Clock`] with absolute deadlines
//!   ([`Runner::run`]), and talks to the rest of the server through bounded channels and a
//!   lock-free [`SnapshotCell`].

mod engine;
mod executor;
mod monitor;
mod runner;
mod snapshot;
mod state;

pub use engine::{Engine, EngineConfig, StageSummary};
pub use monitor::FaultCode;
pub use runner::{
    Clock, LATENESS_BUCKET_NS, LoopCounters, LoopEnds, LoopHandle, LoopStats, PRESSURE_STORE_HZ,
    Runner, STORED_QUEUE_S, SimulatedClock, TELEMETRY_STORE_HZ, loop_channels,
    loop_channels_holding,
};
pub use snapshot::{Snapshot, SnapshotCell};

use crate::mechanism::LEGS;
use crate::plan::{Motion, Plan, RobotAxes, Stage};
use crate::tactile::{PressureMap, StageStats, SurveyStage};
use std::sync::mpsc::SyncSender;

/// Where the transfer is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Phase {
    /// No transfer; the robot is parked or wherever the last one left it.
    Idle,
    /// Driving to the person and reaching under them.
    Approach,
    /// In place; waiting for the nurse to confirm the sling is fitted.
    AwaitingSling,
    /// Lifting the person off the seat and leaning them back.
    Lift,
    /// Carrying.
    SteadyTransport,
    /// Lowering onto the destination.
    Lower,
    /// Stopped by a pause or a lapsed heartbeat; resumes where it stopped.
    Paused,
    /// Carrying out an abort: stopping, or returning the person to the source.
    Aborting,
    /// Aborted in transport: holding until a surface to lower onto is given.
    AbortHold,
    /// Stopped by a fault, or after an emergency stop was released; brakes on.
    Held,
    /// Emergency stop: every axis stopped and braked.
    EmergencyStopped,
    /// Lowering the person slowly onto a surface after a hold.
    Recovering,
    /// Started after an unclean shutdown with a person possibly in the sling.
    RecoveryRequired,
    /// The person is on the destination.
    Completed,
    /// The transfer was aborted; the person is on a surface (or was never lifted).
    Aborted,
    /// A recovery lowering finished; the person is on a surface.
    Recovered,
}

impl Phase {
    /// Every phase.
    pub const ALL: [Phase; 16] = [
        Self::Idle,
        Self::Approach,
        Self::AwaitingSling,
        Self::Lift,
        Self::SteadyTransport,
        Self::Lower,
        Self::Paused,
        Self::Aborting,
        Self::AbortHold,
        Self::Held,
        Self::EmergencyStopped,
        Self::Recovering,
        Self::RecoveryRequired,
        Self::Completed,
        Self::Aborted,
        Self::Recovered,
    ];

    /// The name used in reports and APIs.
    pub fn name(self) -> &'static str {
        match self {
            Self::Idle => "idle",
            Self::Approach => "approach",
            Self::AwaitingSling => "awaiting_sling",
            Self::Lift => "lift",
            Self::SteadyTransport => "steady_transport",
            Self::Lower => "lower",
            Self::Paused => "paused",
            Self::Aborting => "aborting",
            Self::AbortHold => "abort_hold",
            Self::Held => "held",
            Self::EmergencyStopped => "emergency_stopped",
            Self::Recovering => "recovering",
            Self::RecoveryRequired => "recovery_required",
            Self::Completed => "completed",
            Self::Aborted => "aborted",
            Self::Recovered => "recovered",
        }
    }

    /// Whether a motion is under way or paused in it (the phases that carry a motion).
    pub fn is_motion(self) -> bool {
        matches!(
            self,
            Self::Approach
                | Self::Lift
                | Self::SteadyTransport
                | Self::Lower
                | Self::Aborting
                | Self::Recovering
                | Self::Paused
        )
    }

    /// Whether a new transfer may start from here.
    pub fn can_start(self) -> bool {
        matches!(
            self,
            Self::Idle | Self::Completed | Self::Aborted | Self::Recovered
        )
    }

    /// A stable number for the snapshot.
    pub fn code(self) -> u8 {
        Self::ALL.iter().position(|p| *p == self).unwrap_or(0) as u8
    }

    /// The phase for a snapshot number.
    pub fn from_code(code: u8) -> Self {
        Self::ALL.get(code as usize).copied().unwrap_or(Self::Idle)
    }
}

/// Why the robot is held.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HoldCause {
    /// A detected fault.
    Fault(FaultCode),
    /// An emergency stop was released; the robot waits for a person's decision.
    EmergencyStopReleased,
}

/// Why it is paused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PauseCause {
    /// Someone asked.
    Requested,
    /// The lease holder's heartbeat lapsed.
    HeartbeatLapse,
}

/// A command to the controller.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// Start a planned transfer (planned from the robot's current position).
    Start(Box<Plan>),
    /// The sling is fitted: lift.
    ConfirmSling,
    /// Stop smoothly and hold.
    Pause,
    /// Go on after a pause, or after a released emergency stop if the robot is still on its path.
    Resume,
    /// Abort: before the lift stop, during it return to the source, in transport hold.
    Abort,
    /// After an abort in transport: lower onto a surface brought within reach (a planned lowering).
    LowerOnto(Box<Motion>),
    /// After a hold: lower the person slowly onto a surface (a planned recovery lowering).
    Recover(Box<Motion>),
    /// Stop everything now and brake. Any user, no lease.
    EmergencyStop,
    /// Release the emergency stop (the robot stays held).
    ReleaseEmergencyStop,
    /// The lease holder is there.
    Heartbeat,
    /// Whether motion needs a live heartbeat (the server turns it on; scripts may not need it).
    RequireHeartbeat(bool),
    /// After an unclean shutdown: a person may be in the sling.
    MarkRecoveryRequired,
    /// Files the next transfer (the next accepted `Start`, or `MarkRecoveryRequired`) under this
    /// record: every sample of it carries the tag from its first tick to its last, so whoever
    /// stores samples never has to guess which transfer they belong to.
    FileUnder(u64),
}

impl Command {
    /// The command's name, for messages and the audit log.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Start(_) => "start",
            Self::ConfirmSling => "confirm_sling",
            Self::Pause => "pause",
            Self::Resume => "resume",
            Self::Abort => "abort",
            Self::LowerOnto(_) => "lower_onto",
            Self::Recover(_) => "recover",
            Self::EmergencyStop => "emergency_stop",
            Self::ReleaseEmergencyStop => "release_emergency_stop",
            Self::Heartbeat => "heartbeat",
            Self::RequireHeartbeat(_) => "require_heartbeat",
            Self::MarkRecoveryRequired => "mark_recovery_required",
            Self::FileUnder(_) => "file_under",
        }
    }
}

/// Why a command was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{command} refused while {phase}: {reason}")]
pub struct CommandError {
    /// The command.
    pub command: &'static str,
    /// The phase it arrived in.
    pub phase: &'static str,
    /// Why, and what to do instead.
    pub reason: String,
}

/// Where a command's result goes: called once on the loop's thread, after the tick's state is
/// published, so it must not block (a channel's `try_send`, or an async runtime's one-shot
/// `send`: the caller then waits without a thread of its own).
pub type Reply = Box<dyn FnOnce(Result<Phase, CommandError>) + Send>;

/// A command with an optional place to send its result.
pub struct CommandEnvelope {
    /// The command.
    pub command: Command,
    /// Where to send whether it was accepted.
    pub reply: Option<Reply>,
}

impl std::fmt::Debug for CommandEnvelope {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CommandEnvelope")
            .field("command", &self.command)
            .field("reply", &self.reply.is_some())
            .finish()
    }
}

impl CommandEnvelope {
    /// A command nobody waits on.
    pub fn fire(command: Command) -> Self {
        Self {
            command,
            reply: None,
        }
    }

    /// A command whose result goes to `reply` (see [`Reply`]).
    pub fn replying(
        command: Command,
        reply: impl FnOnce(Result<Phase, CommandError>) + Send + 'static,
    ) -> Self {
        Self {
            command,
            reply: Some(Box::new(reply)),
        }
    }

    /// A command whose result goes to a channel (the caller gave up if it is full or gone).
    pub fn to_channel(command: Command, tx: SyncSender<Result<Phase, CommandError>>) -> Self {
        Self::replying(command, move |result| {
            let _ = tx.try_send(result);
        })
    }
}

/// A detected fault.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FaultRecord {
    /// What.
    pub code: FaultCode,
    /// Which rod (1–4), for rod faults.
    pub rod: Option<usize>,
    /// Tick of detection.
    pub tick: u64,
    /// Time of detection, s.
    pub t_s: f64,
}

/// Safety records: what the loop tells the rest of the system, never dropped.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// The phase changed.
    PhaseChanged {
        /// From.
        from: Phase,
        /// To.
        to: Phase,
        /// When, s.
        t_s: f64,
    },
    /// A fault was detected.
    Fault(FaultRecord),
    /// A command was accepted or refused.
    Command {
        /// The command.
        name: &'static str,
        /// Accepted (the phase after it) or refused.
        result: Result<Phase, CommandError>,
        /// When, s.
        t_s: f64,
    },
    /// A transfer stage ended.
    StageEnded(StageSummary),
    /// The robot paused, and why (with the phase change to `paused`): a pause nobody asked for,
    /// a lapsed heartbeat, is a safety record of its own.
    Paused {
        /// Why.
        cause: PauseCause,
        /// When, s.
        t_s: f64,
    },
    /// A survey stage's comfort statistics, from every tactile frame of it (sent when the stage
    /// ends; a stage entered again, as after a hold, is sent again with all its frames).
    ComfortStage {
        /// The record the transfer is filed under.
        record: Option<u64>,
        /// The stage.
        stage: SurveyStage,
        /// Its statistics.
        stats: StageStats,
    },
    /// Samples of a transfer that the stored queue could not take: a visible gap in its record.
    RecordGap(RecordGap),
}

/// Which stored stream a gap is in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StoredStream {
    /// Rods, forces, axes at the stored telemetry rate.
    Telemetry,
    /// Tactile maps at the stored pressure rate.
    Pressure,
}

impl StoredStream {
    /// The name, for records.
    pub fn name(self) -> &'static str {
        match self {
            Self::Telemetry => "telemetry",
            Self::Pressure => "pressure",
        }
    }
}

/// A run of stored samples dropped because the stored queue was full.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecordGap {
    /// The record the transfer is filed under.
    pub record: u64,
    /// The stream.
    pub stream: StoredStream,
    /// Samples dropped.
    pub dropped: u64,
    /// Tick and robot time of the first dropped sample, s.
    pub from_tick: u64,
    /// Robot time of the first dropped sample, s.
    pub from_s: f64,
    /// Tick of the last dropped sample.
    pub to_tick: u64,
    /// Robot time of the last dropped sample, s.
    pub to_s: f64,
}

/// One tick's telemetry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TelemetrySample {
    /// Tick number.
    pub tick: u64,
    /// Time, s.
    pub t_s: f64,
    /// Phase.
    pub phase: Phase,
    /// Transfer stage, while one is under way.
    pub stage: Option<Stage>,
    /// Survey stage, while the person is carried.
    pub survey: Option<SurveyStage>,
    /// Measured rod lengths, m (NaN without a reading).
    pub rod_lengths_m: [f64; LEGS],
    /// Measured rod forces, N.
    pub rod_forces_n: [f64; LEGS],
    /// Commanded rod lengths, m.
    pub rod_commands_m: [f64; LEGS],
    /// Measured chassis, slewing, slide and lift positions.
    pub axes: RobotAxes,
    /// Body angle from the measured pose, rad.
    pub body_angle_rad: f64,
    /// Highest taxel of the latest tactile frame, kPa.
    pub pressure_peak_kpa: f64,
    /// Mean of the latest tactile frame, kPa.
    pub pressure_mean_kpa: f64,
    /// The record of the transfer this tick belongs to (see [`Command::FileUnder`]); `None`
    /// outside a transfer.
    pub record: Option<u64>,
}

/// A tactile frame with its time, for whoever stores maps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PressureFrame {
    /// Tick number.
    pub tick: u64,
    /// Time, s.
    pub t_s: f64,
    /// Survey stage, if the person is carried.
    pub survey: Option<SurveyStage>,
    /// The record of the transfer this frame belongs to; `None` outside a transfer.
    pub record: Option<u64>,
    /// The map.
    pub map: PressureMap,
}

#[cfg(test)]
mod tests;
