//! Crash trials: a transfer is driven over gRPC, the server is killed with SIGKILL at a chosen
//! moment, the records are checked on disk, the server is restarted on the same database and its
//! recovery is checked. `tests/crash.rs` runs a few trials in CI; `nursebot-crash` runs many
//! (`scripts/crash-trials.sh`), with a report line per trial.
//!
//! What every trial checks, after the kill and before the restart:
//! - `PRAGMA integrity_check` is `ok`;
//! - every transfer the server acknowledged (all trials so far) is there;
//! - every survey it acknowledged is there, and every command it answered is in the audit log
//!   with who gave it;
//! - a fault the robot reported well before the kill is recorded with its code and time;
//! - telemetry stored for the transfer reaches to within one batch of the kill ([`loss_bound_s`]).
//!
//! And after the restart: a transfer left in motion is marked interrupted; the robot starts
//! recovery-required exactly when the records say a person may be in the sling, and then the
//! recovery lowering brings it to `recovered`; otherwise it is ready for the next transfer.

use crate::TestServer;
use crate::rpc::{Clients, Control, surface};
use nursebot_server::db::Db;
use nursebot_server::grpc::Bearer;
use nursebot_server::proto::records_client::RecordsClient;
use nursebot_server::proto::robot_control_client::RobotControlClient;
use nursebot_server::proto::simulation_client::SimulationClient;
use nursebot_server::proto::{
    AcquireLeaseRequest, CreatePatientRequest, GetStateRequest, InjectFaultRequest, LeaseCommand,
    Phase, RobotState, SetSpeedRequest, StartTransferRequest, SubmitSurveyRequest, SurfaceCommand,
    SurfaceKind,
};
use nursebot_server::robot::{TELEMETRY_BATCH_S, TELEMETRY_STORE_HZ};
use robot_core::rng::Rng;
use std::time::{Duration, Instant};
use tonic::transport::Channel;

/// How often the driving client heartbeats and polls the state (well inside the 500 ms
/// heartbeat timeout).
const POLL: Duration = Duration::from_millis(20);
/// A fault or phase the client saw at least this long before the kill must be on disk: the
/// recorder writes events as they come, so this only covers the write itself.
const DURABLE_AFTER: Duration = Duration::from_millis(300);
/// Real time one batch write may take, s (a loaded two-core machine; measured writes are ~ms).
const WRITE_SLACK_S: f64 = 0.05;
/// Added to a trial's longest wait for its kill moment, real time (connections, a slow start).
const GIVE_UP_SLACK: Duration = Duration::from_secs(30);
/// How long a recovery lowering may take at the fastest speed, real time.
const RECOVERY_TIMEOUT: Duration = Duration::from_secs(120);

/// Faults a trial may inject, as `InjectFault` specs without the time.
const FAULTS: [&str; 5] = [
    "overload:1",
    "rod-stall:3",
    "encoder-dropout:2",
    "vision-lost",
    "estop",
];

/// The telemetry a kill may lose, in robot time: the batch being filled, one storage period, and
/// the write of one batch at the speed factor.
pub fn loss_bound_s(speed_factor: f64) -> f64 {
    TELEMETRY_BATCH_S + 1.0 / TELEMETRY_STORE_HZ + WRITE_SLACK_S * speed_factor
}

/// One trial: when to kill, how fast simulated time runs, and what else happens first.
#[derive(Debug, Clone)]
pub struct TrialPlan {
    /// When to kill, as a share of the planned transfer duration in robot time (above 1: also
    /// not before the transfer completed and its survey was acknowledged). Robot time, not wall
    /// time, so that a loaded machine whose simulation runs slower than the speed factor still
    /// kills in the intended stage.
    pub kill_at_fraction: f64,
    /// Simulated time runs this many times real time.
    pub speed_factor: f64,
    /// A fault to inject (`overload:1`), at this share of the planned duration (robot time).
    pub fault: Option<(String, f64)>,
}

impl TrialPlan {
    /// A random trial: a kill anywhere from the start to just after completion, a fault in one
    /// trial of four.
    pub fn random(rng: &mut Rng, speed_factor: f64) -> Self {
        let kill_at_fraction = rng.uniform() * 1.15;
        let fault = (rng.uniform() < 0.25).then(|| {
            let kind = FAULTS[(rng.next_u64() % FAULTS.len() as u64) as usize];
            (kind.to_string(), rng.uniform() * kill_at_fraction.min(1.0))
        });
        Self {
            kill_at_fraction,
            speed_factor,
            fault,
        }
    }
}

/// What one trial saw.
#[derive(Debug, Clone)]
pub struct TrialReport {
    /// The transfer the trial started.
    pub transfer_id: i64,
    /// The phase last seen before the kill.
    pub phase_at_kill: String,
    /// The fault the robot reported before the kill, if any.
    pub fault_seen: Option<String>,
    /// Telemetry lost by the kill, robot seconds: from the last stored row to the robot time
    /// the server reported just before the kill (None when the transfer had ended).
    pub telemetry_lost_s: Option<f64>,
    /// Whether the restarted robot required recovery (and the recovery lowering then worked).
    pub recovery_required: bool,
    /// Transfers, surveys and audited commands found intact after the kill (all trials so far).
    pub transfers_intact: usize,
    /// Surveys found intact.
    pub surveys_intact: usize,
    /// Audited commands found intact.
    pub commands_intact: usize,
}

/// What the server acknowledged over all trials so far: it must all survive every kill.
#[derive(Debug, Default)]
pub struct Ledger {
    transfers: Vec<i64>,
    surveys: Vec<i64>,
    /// (transfer, event kind, name) of every command that was answered.
    commands: Vec<(i64, &'static str, &'static str)>,
    /// (transfer, fault code) of every fault seen well before a kill.
    faults: Vec<(i64, String)>,
}

/// A run of trials on one database, restarting the server each time.
pub struct CrashRun {
    server: TestServer,
    nurse: String,
    engineer: String,
    patient_id: i64,
    ledger: Ledger,
}

/// [`rpc::clients`](crate::rpc::clients) that reports a failed connection instead of failing: a
/// trial's error is a line of the report, not the end of the run.
async fn clients(server: &TestServer, token: &str) -> Result<Clients, String> {
    let channel = Channel::from_shared(server.grpc_url())
        .map_err(|e| e.to_string())?
        .connect()
        .await
        .map_err(|e| format!("connecting to gRPC: {e}"))?;
    let bearer = Bearer::new(token).map_err(|e| e.to_string())?;
    Ok(Clients {
        control: RobotControlClient::with_interceptor(channel.clone(), bearer.clone()),
        records: RecordsClient::with_interceptor(channel.clone(), bearer.clone()),
        sim: SimulationClient::with_interceptor(channel, bearer),
    })
}

fn status(what: &str) -> impl Fn(tonic::Status) -> String + '_ {
    move |e| format!("{what}: {} {}", e.code(), e.message())
}

fn check(ok: bool, message: impl FnOnce() -> String) -> Result<(), String> {
    if ok { Ok(()) } else { Err(message()) }
}

async fn state(c: &mut Control) -> Result<RobotState, String> {
    Ok(c.get_state(GetStateRequest {})
        .await
        .map_err(status("GetState"))?
        .into_inner())
}

async fn lease(c: &mut Control, holder: &str) -> Result<String, String> {
    Ok(c.acquire_lease(AcquireLeaseRequest {
        holder: holder.into(),
        take_over: false,
        reason: String::new(),
    })
    .await
    .map_err(status("AcquireLease"))?
    .into_inner()
    .lease_id)
}

async fn heartbeat(c: &mut Control, lease_id: &str) -> Result<(), String> {
    c.heartbeat(crate::rpc::lease(lease_id))
        .await
        .map_err(status("Heartbeat"))?;
    Ok(())
}

impl CrashRun {
    /// A first server on a fresh database, with a nurse, an engineer and one patient.
    pub async fn start() -> Result<Self, String> {
        let server = TestServer::start();
        let nurse = server.token("nurse", "Crash-trial nurse");
        let engineer = server.token("engineer", "Crash-trial engineer");
        let mut c = clients(&server, &nurse).await?;
        let patient_id = c
            .records
            .create_patient(CreatePatientRequest {
                ward_code: "W4-11".into(),
                height_mm: 1700.0,
                weight_kg: 72.0,
            })
            .await
            .map_err(status("CreatePatient"))?
            .into_inner()
            .id;
        Ok(Self {
            server,
            nurse,
            engineer,
            patient_id,
            ledger: Ledger::default(),
        })
    }

    /// Runs one trial: drive, kill, check the disk, restart, check the recovery.
    pub async fn trial(&mut self, plan: &TrialPlan) -> Result<TrialReport, String> {
        let mut eng = clients(&self.server, &self.engineer).await?;
        eng.sim
            .set_speed(SetSpeedRequest {
                factor: plan.speed_factor,
                as_fast_as_possible: false,
            })
            .await
            .map_err(status("SetSpeed"))?;
        let mut c = clients(&self.server, &self.nurse).await?;
        let lease_id = lease(&mut c.control, "Crash-trial nurse").await?;
        // Back-to-back transfers use up the rods' duty budget (robot-core's duty.rs), and a
        // start that would overfill it is refused until the rods have rested, in robot time: a
        // nurse waits, and so does the trial, at most one whole rest at this speed.
        let rest = Duration::from_secs_f64(
            robot_core::RobotParams::shipped().duty.off_time_s / plan.speed_factor,
        );
        let rested_by = Instant::now() + rest + GIVE_UP_SLACK;
        let started = loop {
            let start = c
                .control
                .start_transfer(StartTransferRequest {
                    lease_id: lease_id.clone(),
                    patient_id: self.patient_id,
                    from: surface(SurfaceKind::Chair),
                    to: surface(SurfaceKind::Bed),
                    distance_m: Some(1.5),
                })
                .await;
            match start {
                Err(e)
                    if e.code() == tonic::Code::FailedPrecondition
                        && e.message().contains("duty budget")
                        && Instant::now() < rested_by =>
                {
                    heartbeat(&mut c.control, &lease_id).await?;
                    tokio::time::sleep(POLL).await;
                }
                other => break other.map_err(status("StartTransfer"))?.into_inner(),
            }
        };
        let id = started.transfer_id;
        self.ledger.transfers.push(id);
        self.ledger.commands.push((id, "command", "start"));
        let mut last = state(&mut c.control).await?;
        let mut seen_at = Instant::now();
        let robot_s = |fraction: f64| last.robot_time_s + fraction * started.planned_duration_s;
        let kill_at_robot_s = robot_s(plan.kill_at_fraction);
        let mut fault_at = plan
            .fault
            .as_ref()
            .map(|(spec, f)| (spec.clone(), robot_s(*f)));
        // A kill past the planned end waits for the completion and the survey, unless a fault
        // was injected first: a fault that holds the robot (an overload, the emergency stop)
        // means the transfer never completes, so that kill falls in the hold at its robot time.
        let must_complete = plan.kill_at_fraction > 1.0 && plan.fault.is_none();
        // However slow the machine, a trial ends: the whole transfer at a tenth of its speed.
        let give_up_at = seen_at
            + Duration::from_secs_f64(
                10.0 * plan.kill_at_fraction.max(1.0) * started.planned_duration_s
                    / plan.speed_factor,
            )
            + GIVE_UP_SLACK;
        let mut fault_seen: Option<(String, Instant)> = None;
        let mut in_sling_seen: Option<Instant> = None;
        let mut completed_seen: Option<Instant> = None;
        let mut surveyed = false;
        while last.robot_time_s < kill_at_robot_s || (must_complete && !surveyed) {
            check(Instant::now() < give_up_at, || {
                format!(
                    "transfer {id} is {} at robot time {:.1} s: the kill at {kill_at_robot_s:.1} s \
                     {}was never reached",
                    last.phase_name,
                    last.robot_time_s,
                    if must_complete {
                        "after completion "
                    } else {
                        ""
                    }
                )
            })?;
            if let Some((spec, at)) = &fault_at
                && last.robot_time_s >= *at
            {
                eng.sim
                    .inject_fault(InjectFaultRequest {
                        spec: format!("{spec}@0"),
                    })
                    .await
                    .map_err(status("InjectFault"))?;
                self.ledger
                    .commands
                    .push((id, "simulation", "inject_fault"));
                fault_at = None;
            }
            heartbeat(&mut c.control, &lease_id).await?;
            last = state(&mut c.control).await?;
            seen_at = Instant::now();
            if last.phase == Phase::AwaitingSling as i32 {
                c.control
                    .confirm_sling(LeaseCommand {
                        lease_id: lease_id.clone(),
                    })
                    .await
                    .map_err(status("ConfirmSling"))?;
                self.ledger.commands.push((id, "command", "confirm_sling"));
            }
            if !last.fault_code.is_empty() && fault_seen.is_none() {
                fault_seen = Some((last.fault_code.clone(), seen_at));
            }
            if last.person_in_sling && in_sling_seen.is_none() {
                in_sling_seen = Some(seen_at);
            }
            if last.phase == Phase::Completed as i32 && completed_seen.is_none() {
                completed_seen = Some(seen_at);
            }
            if last.phase == Phase::Completed as i32 && !surveyed {
                c.records
                    .submit_survey(SubmitSurveyRequest {
                        transfer_id: id,
                        starting: "good".into(),
                        lifting: "acceptable".into(),
                        steady: "comfortable".into(),
                        lowering: "good".into(),
                        overall: "good".into(),
                        comment: "crash trial".into(),
                    })
                    .await
                    .map_err(status("SubmitSurvey"))?;
                self.ledger.surveys.push(id);
                surveyed = true;
            }
            tokio::time::sleep(POLL).await;
        }
        // The last sample the server reports before the kill, read just before it: the loss is
        // measured from what the robot had reached by then, not estimated from the real time
        // since a poll (at 20x every 50 ms of a loaded machine's scheduling delay would be a
        // second of robot time the loop may never have run).
        last = state(&mut c.control).await?;
        seen_at = Instant::now();
        self.server.kill9();
        let killed_at = Instant::now();
        let long_before = |at: Option<Instant>| {
            at.is_some_and(|at| killed_at.duration_since(at) >= DURABLE_AFTER)
        };
        if let Some((code, at)) = &fault_seen
            && long_before(Some(*at))
        {
            self.ledger.faults.push((id, code.clone()));
        }

        // On disk, before anything else opens it.
        let db = Db::open(&self.server.db)
            .await
            .map_err(|e| format!("opening the database after the kill: {e}"))?;
        let integrity = db.integrity_check().await.map_err(|e| e.to_string())?;
        check(integrity == "ok", || {
            format!("integrity_check after the kill: {integrity}")
        })?;
        for t in &self.ledger.transfers {
            db.transfer(*t)
                .await
                .map_err(|e| format!("transfer {t} acknowledged but lost: {e}"))?;
        }
        for t in &self.ledger.surveys {
            let s = db.survey(*t).await.map_err(|e| e.to_string())?;
            check(s.is_some(), || {
                format!("the survey of transfer {t} was acknowledged but lost")
            })?;
        }
        let mut events = Vec::new();
        for t in &self.ledger.transfers {
            events.extend(db.events(*t).await.map_err(|e| e.to_string())?);
        }
        for (t, kind, name) in &self.ledger.commands {
            check(
                events.iter().any(|e| {
                    e.transfer_id == Some(*t)
                        && e.kind == *kind
                        && e.name == *name
                        && e.user_id.is_some()
                }),
                || format!("the `{name}` command of transfer {t} was answered but not audited"),
            )?;
        }
        for (t, code) in &self.ledger.faults {
            check(
                events.iter().any(|e| {
                    e.transfer_id == Some(*t)
                        && e.kind == "fault"
                        && e.name == *code
                        && e.robot_time_s.is_some()
                }),
                || format!("fault {code} of transfer {t} was reported but not recorded"),
            )?;
        }
        let mine: Vec<_> = events
            .iter()
            .filter(|e| e.transfer_id == Some(id))
            .collect();
        // The last phase on disk decides whether the person may be in the sling.
        let last_phase_on_disk = mine
            .iter()
            .rev()
            .find(|e| e.kind == "phase")
            .map(|e| e.name.clone());
        let ended = matches!(last_phase_on_disk.as_deref(), Some("completed"));
        check(ended || !long_before(completed_seen), || {
            format!("transfer {id} was seen completed well before the kill, but not on disk")
        })?;
        let telemetry_lost_s = if ended {
            None
        } else {
            let created_s = mine
                .iter()
                .find(|e| e.kind == "transfer" && e.name == "created")
                .and_then(|e| e.robot_time_s)
                .unwrap_or(0.0);
            let rows = db.telemetry(id).await.map_err(|e| e.to_string())?;
            let stored_until = rows.last().map_or(created_s, |r| r.robot_time_s);
            // Robot time the server had reported as reached when it was killed: every sample
            // up to it had been queued for storage.
            let reached_s = last.robot_time_s;
            let lost = (reached_s - stored_until).max(0.0);
            let bound = loss_bound_s(plan.speed_factor);
            check(lost <= bound, || {
                format!(
                    "telemetry of transfer {id}: stored until {stored_until:.3} s, the robot \
                     at {reached_s:.3} s when last reported: {lost:.3} s lost, more than \
                     {bound:.3} s (that state was read {:.1} ms of real time before the kill)",
                    killed_at.duration_since(seen_at).as_secs_f64() * 1e3
                )
            })?;
            Some(lost)
        };
        db.close().await;

        // The restart.
        self.server = self.server.restart();
        let mut eng = clients(&self.server, &self.engineer).await?;
        eng.sim
            .set_speed(SetSpeedRequest {
                factor: 0.0,
                as_fast_as_possible: true,
            })
            .await
            .map_err(status("SetSpeed"))?;
        let mut c = clients(&self.server, &self.nurse).await?;
        let s = state(&mut c.control).await?;
        let db = Db::open(&self.server.db).await.map_err(|e| e.to_string())?;
        let row = db.transfer(id).await.map_err(|e| e.to_string())?;
        let interrupted = db
            .events(id)
            .await
            .map_err(|e| e.to_string())?
            .into_iter()
            .find(|e| e.kind == "transfer" && e.name == "interrupted");
        db.close().await;
        if ended {
            check(row.outcome == "completed", || {
                format!(
                    "transfer {id} completed before the kill but is {}",
                    row.outcome
                )
            })?;
        } else {
            check(row.outcome == "interrupted", || {
                format!(
                    "transfer {id} was in motion at the kill but is {}",
                    row.outcome
                )
            })?;
        }
        let may_carry = interrupted.as_ref().is_some_and(|e| {
            e.detail
                .get("person_may_be_in_sling")
                .and_then(serde_json::Value::as_bool)
                == Some(true)
        });
        let recovery_required = s.phase == Phase::RecoveryRequired as i32;
        check(recovery_required == may_carry, || {
            format!(
                "after the restart the robot is {} but the last phase on disk was {:?}",
                s.phase_name, last_phase_on_disk
            )
        })?;
        // A person seen in the sling well before the kill, in a transfer that had not ended, must
        // be known to the restarted robot.
        if long_before(in_sling_seen) && !ended {
            check(recovery_required, || {
                format!(
                    "the person was in the sling at the kill ({}), but the robot restarted {}",
                    last.phase_name, s.phase_name
                )
            })?;
        }
        if recovery_required {
            check(s.person_in_sling, || {
                "recovery-required without a person in the sling".into()
            })?;
            let lease_id = lease(&mut c.control, "Crash-trial nurse").await?;
            c.control
                .recover(SurfaceCommand {
                    lease_id: lease_id.clone(),
                    surface: surface(SurfaceKind::Chair),
                })
                .await
                .map_err(status("Recover"))?;
            let until = Instant::now() + RECOVERY_TIMEOUT;
            loop {
                heartbeat(&mut c.control, &lease_id).await?;
                let s = state(&mut c.control).await?;
                if s.phase == Phase::Recovered as i32 {
                    check(!s.person_in_sling, || {
                        "recovered with the person still in the sling".into()
                    })?;
                    break;
                }
                check(Instant::now() < until, || {
                    format!(
                        "the recovery lowering is {} after {RECOVERY_TIMEOUT:?}",
                        s.phase_name
                    )
                })?;
                tokio::time::sleep(POLL).await;
            }
            c.control
                .release_lease(LeaseCommand { lease_id })
                .await
                .map_err(status("ReleaseLease"))?;
        }
        Ok(TrialReport {
            transfer_id: id,
            phase_at_kill: last.phase_name,
            fault_seen: fault_seen.map(|(code, _)| code),
            telemetry_lost_s,
            recovery_required,
            transfers_intact: self.ledger.transfers.len(),
            surveys_intact: self.ledger.surveys.len(),
            commands_intact: self.ledger.commands.len(),
        })
    }
}
