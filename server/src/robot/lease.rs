//! The control lease and the dead-man heartbeat: who may move the robot, and the wall-time
//! watchdog that pauses it when the holder stops showing up.

use super::{Robot, RobotError, lock};
use crate::auth::{Operation, User};
use crate::records::EventKind;
use robot_core::control::{Command, CommandEnvelope, Phase};
use serde_json::json;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

/// Longest note kept with a lease in the audit log, characters (ours).
const LEASE_NOTE_MAX: usize = 200;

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
pub(super) struct LeaseState {
    id: String,
    holder: String,
    user_id: i64,
    since: Instant,
}

impl Robot {
    pub(super) fn note_heartbeat(&self) {
        *lock(&self.inner.last_heartbeat) = Instant::now();
    }

    /// The dead-man watchdog in wall time: while anything moves, the lease holder must show up
    /// every `control.heartbeat_timeout_ms` or the robot pauses. (The loop checks the same in
    /// robot time, which is wall time only at speed 1; this one holds at any simulation speed.)
    pub(super) async fn watch_heartbeat(self) {
        let timeout = Duration::from_secs_f64(self.inner.robot.control.heartbeat_timeout_s);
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
                    self.audit(None, EventKind::Heartbeat, "lapse", detail)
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
        user.may(Operation::Control)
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
        self.audit(Some(user), EventKind::Lease, "acquire", detail)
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
        self.audit(Some(user), EventKind::Lease, "release", json!({}))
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
}
