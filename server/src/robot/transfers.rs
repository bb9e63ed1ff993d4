//! Planning, starting and lowering transfers: plans take turns and are capped per user, a start
//! goes ahead of queued plans and runs to its end, a lowering plans from where the robot is.

use super::commands::to_the_end;
use super::{Robot, RobotError, lock};
use crate::auth::User;
use crate::records::EventKind;
use robot_core::control::{Command, CommandError, Phase};
use robot_core::hardware::sim::Scenario;
use robot_core::plan::{
    AXES, Axes, PITCH, Patient, Planner, Stage, Surface, TransferRequest, X, YAW, Z,
};
use serde_json::json;
use std::sync::Mutex;

/// Plans one user may have waiting or running at once (ours): a flood of plans from one client
/// waits behind its own cap, and the others' plans (and every start) still get their turn.
pub const PLANS_PER_USER: usize = 4;
/// Plans computed at once (ours): one core plans, the other serves the API.
pub(super) const CONCURRENT_PLANS: usize = 1;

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
    /// Where the robot is: the measured axes with the spreader's pose from its rods.
    fn measured_axes(&self) -> Axes {
        let s = self.snapshot();
        let mut a: Axes = [0.0; AXES];
        s.axes.set_in(&mut a);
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
        let _turn = self.planning_turn().await?;
        self.plan_now(request).await
    }

    /// Waits for this caller's turn at the planner (one plan at a time, [`CONCURRENT_PLANS`]).
    async fn planning_turn(&self) -> Result<tokio::sync::SemaphorePermit<'_>, RobotError> {
        self.inner
            .planning
            .acquire()
            .await
            .map_err(|e| RobotError::Internal(e.to_string()))
    }

    /// Runs `job` on the blocking pool with the planner and the robot's measured axes: plans
    /// take tens of milliseconds, too long for an async worker.
    async fn on_planner<T: Send + 'static>(
        &self,
        job: impl FnOnce(&Planner, &Axes) -> T + Send + 'static,
    ) -> Result<T, RobotError> {
        let planner = self.inner.planner.clone();
        let start = self.measured_axes();
        tokio::task::spawn_blocking(move || job(&planner, &start))
            .await
            .map_err(|e| RobotError::Internal(e.to_string()))
    }

    /// Plans from where the robot is now, without waiting for a turn.
    async fn plan_now(
        &self,
        request: TransferRequest,
    ) -> Result<robot_core::plan::Plan, RobotError> {
        self.on_planner(move |planner, start| planner.plan(&request, start))
            .await?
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
        let _turn = self.planning_turn().await?;
        self.on_planner(move |planner, start| planner.seat_advice(&request, start))
            .await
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
                this.audit_under(None, Some(&user), EventKind::Command, "start", detail).await;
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
        self.audit_under(
            Some(id),
            Some(user),
            EventKind::Transfer,
            "created",
            json!({"patient_id": patient_id, "planned_duration_s": duration}),
        )
        .await;
        // The caller is still there (checked above, after planning): that is a heartbeat. The
        // one taken before planning may be older than the watchdog's timeout by now (a long
        // plan on a busy computer), which would pause the robot as it starts to move.
        self.note_heartbeat();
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
}
