//! Commands to the control loop: the storage gate (no new motion while the records cannot be
//! written), the send and its answer, and the audited command on a user's behalf.

use super::{Robot, RobotError};
use crate::auth::User;
use crate::records::EventKind;
use robot_core::control::{Command, CommandEnvelope, CommandError, Phase};
use serde_json::json;
use std::time::Duration;
use tokio::sync::oneshot;

/// How long an API call waits for the loop to answer a command (ours: a tick is at most 10 ms at
/// the slowest speed factor).
const COMMAND_TIMEOUT: Duration = Duration::from_secs(2);

/// Runs `work` on a task of its own, so it is carried to its end even if the caller goes away
/// (a dropped request) and nothing is left half-done or unaudited.
pub(super) async fn to_the_end<T: Send + 'static>(
    work: impl Future<Output = Result<T, RobotError>> + Send + 'static,
) -> Result<T, RobotError> {
    tokio::spawn(work)
        .await
        .map_err(|e| RobotError::Internal(e.to_string()))?
}

impl Robot {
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

    pub(super) fn storage_refusal(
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
    pub(super) async fn send(&self, command: Command) -> Result<Phase, RobotError> {
        self.storage_allows(&command)?;
        // The loop answers at the end of the tick that took the command, through a one-shot the
        // caller awaits: no thread waits for it.
        let (tx, rx) = oneshot::channel();
        self.inner
            .commands
            .try_send(CommandEnvelope::replying(command, move |result| {
                let _ = tx.send(result);
            }))
            .map_err(|_| RobotError::Busy)?;
        let reply = tokio::time::timeout(COMMAND_TIMEOUT, rx)
            .await
            .map_err(|_| RobotError::Busy)?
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

    pub(super) async fn command_audited(
        &self,
        user: &User,
        command: Command,
    ) -> Result<Phase, RobotError> {
        let name = command.name();
        let result = self.send(command).await;
        let detail = match &result {
            Ok(p) => json!({"accepted": true, "phase": p.name()}),
            Err(e) => json!({"accepted": false, "reason": e.to_string()}),
        };
        self.audit(Some(user), EventKind::Command, name, detail)
            .await;
        result
    }

    /// The emergency stop, from any role and without the lease: stops first, then records who
    /// stopped the robot and why (`reason` trimmed and cut at [`STOP_REASON_MAX`] characters,
    /// never refused) through the audit, accepted or not. Runs to the end even if the caller goes
    /// away. The reason may name a patient: it goes to the audit log, never to the server's log.
    pub async fn emergency_stop(
        &self,
        user: &User,
        reason: &str,
        door: Door,
    ) -> Result<Phase, RobotError> {
        let this = self.clone();
        let user = user.clone();
        let reason: String = reason.trim().chars().take(STOP_REASON_MAX).collect();
        to_the_end(async move {
            // Nothing may delay the stop: it goes first, its reason after.
            let stopped = this.command_audited(&user, Command::EmergencyStop).await;
            tracing::warn!(user = %crate::logsafe::escaped(&user.name), role = user.role.name(), reason_chars = reason.chars().count(), accepted = stopped.is_ok(), "emergency stop over {}", door.label());
            let detail = json!({"reason": reason, "accepted": stopped.is_ok(), "via": door.name()});
            this.audit(Some(&user), EventKind::Command, "emergency_stop_reason", detail)
                .await;
            stopped
        })
        .await
    }
}

/// Longest emergency-stop reason kept, characters (ours; a longer one is cut, never refused).
pub const STOP_REASON_MAX: usize = 500;

/// The door a command came through, as the audit log and the server's log name it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Door {
    /// The REST API (and the web app).
    Rest,
    /// The gRPC API.
    Grpc,
}

impl Door {
    /// As the audit log's `via` says it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Rest => "rest",
            Self::Grpc => "grpc",
        }
    }

    /// As the server's log says it.
    fn label(self) -> &'static str {
        match self {
            Self::Rest => "REST",
            Self::Grpc => "gRPC",
        }
    }
}
