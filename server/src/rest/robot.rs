//! The robot endpoints for the tablet: state, the lease and heartbeat, the transfer commands, the
//! planner's verdict without moving, the emergency stop, and a server-sent event stream of state
//! and telemetry. The same commands as gRPC's `RobotControl`, with the same core behind them.

use super::error::{ApiError, ErrorBody};
use super::input::{Body, Caller, ShortText};
use super::{BAD_INPUT, detached};
use crate::app::AppState;
use crate::db::StoredAxes;
use crate::robot::{Robot, RobotError};
use axum::Json;
use axum::body::Bytes;
use axum::extract::State;
use axum::extract::rejection::BytesRejection;
use axum::http::{HeaderMap, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use robot_core::RobotParams;
use robot_core::control::{Command, Phase, PressureFrame, TelemetrySample};
use robot_core::plan::{Patient, Surface, SurfaceKind};
use serde::{Deserialize, Serialize};
use std::convert::Infallible;
use std::time::{Duration, Instant};
use tokio::sync::broadcast::error::RecvError;
use tokio_stream::StreamExt as _;
use tokio_stream::wrappers::ReceiverStream;
use utoipa::ToSchema;

/// State events per second on the event stream.
pub const STATE_EVENTS_HZ: f64 = 10.0;
/// Most telemetry events per second on the event stream (in robot time and in wall time).
pub const TELEMETRY_EVENTS_HZ: f64 = 20.0;
/// Most back-pressure maps per second on the event stream (in robot time and in wall time): the
/// web app's heat map updates at this rate (ours; the issue asks for 10 updates a second).
pub const PRESSURE_EVENTS_HZ: f64 = 10.0;
/// Keep-alive comment interval on the event stream.
const KEEP_ALIVE: Duration = Duration::from_secs(10);
/// Events queued for one slow client before the stream skips telemetry (ours).
const STREAM_QUEUE: usize = 16;
/// The lease id header `DELETE /api/v1/robot/lease` also accepts.
pub const LEASE_HEADER: &str = "x-lease-id";

/// The gRPC `Phase` enum number of a phase (`PHASE_IDLE` = 1 …).
pub fn phase_code(p: Phase) -> i32 {
    i32::from(p.code()) + 1
}

fn finite(x: f64) -> Option<f64> {
    x.is_finite().then_some(x)
}

/// Shows at most 40 characters of something a client sent, for an error message.
fn shown(s: &str) -> String {
    let mut out: String = s.chars().take(40).collect();
    if s.chars().count() > 40 {
        out.push('…');
    }
    out
}

/// The measured readings a live sample, a stored one and the robot's state carry; a missing
/// reading is null.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Readings {
    /// Measured rod lengths 1–4, m.
    pub rod_lengths_m: Vec<Option<f64>>,
    /// Measured rod forces 1–4, N.
    pub rod_forces_n: Vec<Option<f64>>,
    /// Chassis position, m.
    pub chassis_m: Option<f64>,
    /// Slewing angle, degrees.
    pub slewing_deg: Option<f64>,
    /// Slide position, m.
    pub slide_m: Option<f64>,
    /// Lift position, m.
    pub lift_m: Option<f64>,
    /// Body angle, degrees.
    pub body_angle_deg: Option<f64>,
    /// Highest taxel, kPa.
    pub pressure_peak_kpa: Option<f64>,
    /// Mean taxel, kPa.
    pub pressure_mean_kpa: Option<f64>,
}

impl Readings {
    /// The readings of the rods, the axes (as the telemetry table stores them), then the body
    /// angle and the pressure peak and mean.
    pub fn new(
        rod_lengths_m: &[f64; 4],
        rod_forces_n: &[f64; 4],
        axes: StoredAxes,
        [body_angle_deg, pressure_peak_kpa, pressure_mean_kpa]: [f64; 3],
    ) -> Self {
        Self {
            rod_lengths_m: rod_lengths_m.iter().copied().map(finite).collect(),
            rod_forces_n: rod_forces_n.iter().copied().map(finite).collect(),
            chassis_m: finite(axes.chassis_m),
            slewing_deg: finite(axes.slewing_deg),
            slide_m: finite(axes.slide_m),
            lift_m: finite(axes.lift_m),
            body_angle_deg: finite(body_angle_deg),
            pressure_peak_kpa: finite(pressure_peak_kpa),
            pressure_mean_kpa: finite(pressure_mean_kpa),
        }
    }
}

// --- state -------------------------------------------------------------------------------------

/// The latest fault.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct FaultState {
    /// rod_stall, overload, encoder_dropout, pressure_dropout, vision_lost, obstacle,
    /// emergency_stop or limit_violation.
    pub code: String,
    /// Its rod (1–4), for rod faults.
    pub rod: Option<u8>,
    /// Robot time of detection, s.
    pub at_s: f64,
    /// What a nurse should know and do.
    pub advice: String,
}

/// One spreader rod's duty-cycle budget (the robot file's `[duty]`).
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct RodDuty {
    /// The rod, 1–4.
    pub rod: u8,
    /// On-time used, s.
    pub used_s: f64,
    /// On-time left before the rod must rest, s.
    pub left_s: f64,
    /// The budget, s (`duty.on_time_max_s`).
    pub budget_s: f64,
}

/// Who holds the control lease (never its id: only the holder has that).
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct LeaseHolder {
    /// Who.
    pub holder: String,
    /// For how long, s.
    pub held_for_s: f64,
}

/// The robot now. Measured values without a reading are null.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct RobotState {
    /// idle, approach, awaiting_sling, lift, steady_transport, lower, paused, aborting,
    /// abort_hold, held, emergency_stopped, recovering, recovery_required, completed, aborted or
    /// recovered.
    #[schema(example = "approach")]
    pub phase: String,
    /// The gRPC `Phase` enum number (PHASE_IDLE = 1 … PHASE_RECOVERED = 16).
    pub phase_code: i32,
    /// The transfer stage under way: approach, lift, steady_transport or lower.
    pub stage: Option<String>,
    /// Share of the current motion done, 0–1.
    pub progress: f64,
    /// Robot time, s since the server started.
    pub robot_time_s: f64,
    /// Control-loop tick.
    pub tick: u64,
    /// The measured readings.
    #[serde(flatten)]
    pub readings: Readings,
    /// The latest fault.
    pub fault: Option<FaultState>,
    /// A person is (or may be) in the sling.
    pub person_in_sling: bool,
    /// The emergency-stop input is pressed.
    pub emergency_stop_input: bool,
    /// Motion needs the lease holder's heartbeat.
    pub heartbeat_required: bool,
    /// The transfer in progress.
    pub transfer_id: Option<i64>,
    /// Who holds the control lease.
    pub lease: Option<LeaseHolder>,
    /// Simulated time runs this many times real time (0 = as fast as possible).
    pub speed_factor: f64,
    /// Whether the backend is the simulated one.
    pub simulated: bool,
    /// Each spreader rod's duty-cycle budget: a transfer that would overrun one is refused.
    pub rod_duty: Vec<RodDuty>,
    /// The mass the rods measured in the sling at the transfer's load check, kg.
    pub measured_load_kg: Option<f64>,
    /// While the records cannot be written: safety records are held in memory and the robot
    /// refuses to start new motion (the emergency stop and pause still work).
    pub storage_fault: Option<StorageFaultState>,
    /// The fleet sync (docs/FLEET.md): what is not yet acknowledged by the fleet, the last
    /// success and the last error; null when no fleet is configured.
    pub fleet_sync: Option<crate::fleet::sync::SyncSnapshot>,
}

/// The records cannot be written.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct StorageFaultState {
    /// The database's error.
    pub error: String,
    /// Since when (RFC 3339).
    pub since: String,
    /// Safety records held in memory, waiting for the database.
    pub held_safety_records: usize,
}

/// The robot's state now.
pub fn robot_state(robot: &Robot) -> RobotState {
    let s = robot.snapshot();
    let phase = s.phase();
    RobotState {
        phase: phase.name().to_string(),
        phase_code: phase_code(phase),
        stage: s.stage().map(|x| x.name().to_string()),
        progress: s.progress,
        robot_time_s: s.t_s,
        tick: s.tick,
        readings: Readings::new(
            &s.rod_lengths_m,
            &s.rod_forces_n,
            s.axes.into(),
            [
                s.body_angle_rad.to_degrees(),
                s.pressure_peak_kpa,
                s.pressure_mean_kpa,
            ],
        ),
        fault: s.fault().map(|c| FaultState {
            code: c.code().to_string(),
            rod: (s.fault_rod > 0).then_some(s.fault_rod),
            at_s: s.fault_t_s,
            advice: c.advice().to_string(),
        }),
        person_in_sling: s.person_in_sling,
        emergency_stop_input: s.estop_input,
        heartbeat_required: s.heartbeat_required,
        transfer_id: robot.current_transfer(),
        lease: robot.lease().map(|l| LeaseHolder {
            holder: l.holder,
            held_for_s: l.held_for_s,
        }),
        speed_factor: robot.speed_factor(),
        simulated: robot.simulated(),
        storage_fault: robot.storage_fault().map(|f| StorageFaultState {
            error: f.error,
            since: f.since,
            held_safety_records: f.held,
        }),
        rod_duty: {
            let budget_s = robot.params().duty.on_time_max_s;
            s.duty_used_s
                .iter()
                .enumerate()
                .map(|(i, &used_s)| RodDuty {
                    rod: i as u8 + 1,
                    used_s,
                    left_s: (budget_s - used_s).max(0.0),
                    budget_s,
                })
                .collect()
        },
        measured_load_kg: s.measured_load_kg.is_finite().then_some(s.measured_load_kg),
        // The robot does not hold the sync's status; the handlers that have it fill it in.
        fleet_sync: None,
    }
}

/// The robot's state now.
#[utoipa::path(
    get,
    path = "/api/v1/robot/state",
    tag = "robot",
    responses((status = 200, description = "The state", body = RobotState))
)]
pub async fn state(State(s): State<AppState>, Caller(_caller): Caller) -> Json<RobotState> {
    let mut state = robot_state(&s.robot);
    state.fleet_sync = s.fleet_sync.for_state();
    Json(state)
}

// --- the lease ---------------------------------------------------------------------------------

/// Taking the control lease. Every field is optional; `null` is the same as absent.
#[derive(Debug, Clone, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct AcquireLeaseInput {
    /// A note for the audit log (which tablet, say), at most 500 characters. The holder shown
    /// to everyone is always the token's user name, never this text.
    #[serde(default)]
    pub holder: Option<ShortText>,
    /// Take the lease from its current holder.
    #[serde(default)]
    pub take_over: Option<bool>,
    /// Why, required with `take_over`, at most 500 characters.
    #[serde(default)]
    pub reason: Option<ShortText>,
}

/// The lease, with its id: send the id with every motion command and heartbeat.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct LeaseGranted {
    /// The lease id.
    pub lease_id: String,
    /// Who holds it.
    pub holder: String,
    /// For how long, s.
    pub held_for_s: f64,
}

/// A command only the lease holder may send.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct LeaseInput {
    /// The lease id from `POST /api/v1/robot/lease`.
    pub lease_id: String,
}

/// Giving the lease back: the id here or in the `X-Lease-Id` header.
#[derive(Debug, Clone, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ReleaseLeaseInput {
    /// The lease id (or send it in the header).
    #[serde(default)]
    pub lease_id: Option<String>,
}

/// Takes the control lease for the token's user (shown by that user's name). Refused (409
/// `no_lease`, naming the holder) while someone else holds it, or while a transfer is under way
/// even for the same user, unless `take_over` is set with a `reason`; a take-over is audit-logged.
/// Only the token that took the lease may use its id.
#[utoipa::path(
    post,
    path = "/api/v1/robot/lease",
    tag = "robot",
    request_body(content = Option<AcquireLeaseInput>, description = "Optional: without a body the token's name holds the lease"),
    responses(
        (status = 200, description = "The lease is yours", body = LeaseGranted),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
        (status = 409, description = "Someone else holds the lease", body = ErrorBody),
    )
)]
pub async fn acquire_lease(
    State(s): State<AppState>,
    Caller(user): Caller,
    Body(input): Body<AcquireLeaseInput>,
) -> Result<Json<LeaseGranted>, ApiError> {
    let robot = s.robot.clone();
    let lease = detached(async move {
        Ok(robot
            .acquire_lease(
                &user,
                input.holder.as_ref().map_or("", ShortText::as_str),
                input.take_over.unwrap_or(false),
                input.reason.as_ref().map_or("", ShortText::as_str),
            )
            .await?)
    })
    .await?;
    Ok(Json(LeaseGranted {
        lease_id: lease.lease_id,
        holder: lease.holder,
        held_for_s: lease.held_for_s,
    }))
}

/// A released lease.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Released {
    /// Always true.
    pub released: bool,
}

/// Gives the lease back: the lease id in the `X-Lease-Id` header or a `{"lease_id"}` body.
#[utoipa::path(
    delete,
    path = "/api/v1/robot/lease",
    tag = "robot",
    params(("X-Lease-Id" = Option<String>, Header, description = "The lease id (or send it in the body)")),
    request_body(content = Option<ReleaseLeaseInput>, description = "The lease id (or send it in the header)"),
    responses(
        (status = 200, description = "Released", body = Released),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
        (status = 409, description = "Not the current lease", body = ErrorBody),
    )
)]
pub async fn release_lease(
    State(s): State<AppState>,
    Caller(user): Caller,
    headers: HeaderMap,
    Body(input): Body<ReleaseLeaseInput>,
) -> Result<Json<Released>, ApiError> {
    let from_body = input.lease_id.as_deref();
    let from_header = match headers.get(LEASE_HEADER) {
        None => None,
        Some(v) => Some(
            v.to_str()
                .map_err(|_| ApiError::invalid("X-Lease-Id", "must be text"))?
                .trim(),
        ),
    };
    let lease_id = match (from_body, from_header) {
        (Some(b), Some(h)) if b != h => {
            return Err(ApiError::invalid(
                "lease_id",
                "the body and the X-Lease-Id header name different leases",
            ));
        }
        (Some(id), _) | (None, Some(id)) => id.to_string(),
        (None, None) => {
            return Err(ApiError::invalid(
                "lease_id",
                "is required (in the body or the X-Lease-Id header)",
            ));
        }
    };
    let robot = s.robot.clone();
    detached(async move { Ok(robot.release_lease(&user, &lease_id).await?) }).await?;
    Ok(Json(Released { released: true }))
}

/// The heartbeat's answer.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct HeartbeatReply {
    /// While anything moves, heartbeat at least this often, ms, or the robot pauses.
    pub heartbeat_timeout_ms: f64,
}

/// The lease holder is present. While anything moves it must come at least every
/// `heartbeat_timeout_ms` (500 ms by default) or the robot pauses and holds.
#[utoipa::path(
    post,
    path = "/api/v1/robot/heartbeat",
    tag = "robot",
    request_body = LeaseInput,
    responses(
        (status = 200, description = "Noted", body = HeartbeatReply),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
        (status = 409, description = "Not the current lease", body = ErrorBody),
        (status = 503, description = "The control loop is busy; try again", body = ErrorBody),
    )
)]
pub async fn heartbeat(
    State(s): State<AppState>,
    Caller(user): Caller,
    Body(input): Body<LeaseInput>,
) -> Result<Json<HeartbeatReply>, ApiError> {
    s.robot.heartbeat(&user, &input.lease_id).await?;
    Ok(Json(HeartbeatReply {
        heartbeat_timeout_ms: robot_core::units::file_ms(
            s.robot.params().control.heartbeat_timeout_s,
        ),
    }))
}

// --- transfers ---------------------------------------------------------------------------------

/// A surface: its kind and seat height (the kind's default when absent).
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SurfaceInput {
    /// chair, wheelchair, bed, sofa or commode.
    #[schema(example = "bed")]
    pub kind: String,
    /// Seat height, mm, within the kind's range (the error names it).
    #[serde(default)]
    pub seat_height_mm: Option<f64>,
}

impl SurfaceInput {
    /// The surface, checked against the robot file; `key` names it in errors.
    pub(super) fn surface(&self, robot: &RobotParams, key: &str) -> Result<Surface, ApiError> {
        let kind = SurfaceKind::parse(self.kind.trim()).ok_or_else(|| {
            ApiError::invalid(
                format!("{key}.kind"),
                format!(
                    "`{}` is not a surface kind; expected one of: {}",
                    shown(&self.kind),
                    SurfaceKind::ALL.map(|k| k.name()).join(", ")
                ),
            )
        })?;
        Surface::new(
            kind,
            self.seat_height_mm,
            robot,
            &format!("{key}.seat_height_mm"),
        )
        .map_err(|e| RobotError::from(e).into())
    }
}

/// Starting a transfer.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct StartTransferInput {
    /// The lease id.
    pub lease_id: String,
    /// A stored patient.
    pub patient_id: i64,
    /// Where the person sits now.
    pub from: SurfaceInput,
    /// Where they go.
    pub to: SurfaceInput,
    /// Distance between the surfaces, m (the robot file's default when absent).
    #[serde(default)]
    pub distance_m: Option<f64>,
}

/// A transfer under way.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct StartedTransfer {
    /// Its id.
    pub transfer_id: i64,
    /// The phase now (approach).
    pub phase: String,
    /// The gRPC `Phase` enum number.
    pub phase_code: i32,
    /// Planned motion time, s (not counting the wait for the sling).
    pub planned_duration_s: f64,
}

/// Plans a transfer for a stored patient and starts it (the approach). Refused (409
/// `infeasible`) with the planner's reason when it is infeasible. Needs the lease.
#[utoipa::path(
    post,
    path = "/api/v1/robot/transfers",
    tag = "robot",
    request_body = StartTransferInput,
    responses(
        (status = 201, description = "Started", body = StartedTransfer),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
        (status = 404, description = "No such patient", body = ErrorBody),
        (status = 409, description = "Not the current lease (`no_lease`), the robot cannot start now (`refused`), or the planner refused (`infeasible`)", body = ErrorBody),
        (status = 503, description = "The control loop is busy (`busy`), or the start waited longer than 10 s and did not move the robot (`abandoned`); try again", body = ErrorBody),
    )
)]
pub async fn start_transfer(
    State(s): State<AppState>,
    Caller(user): Caller,
    Body(input): Body<StartTransferInput>,
) -> Result<(StatusCode, Json<StartedTransfer>), ApiError> {
    let from = input.from.surface(s.robot.params(), "from")?;
    let to = input.to.surface(s.robot.params(), "to")?;
    let StartTransferInput {
        lease_id,
        patient_id,
        distance_m,
        ..
    } = input;
    // The core runs the start to the end even if this request is dropped, but moves the robot
    // only while this request still waits (`presence`), for at most START_DEADLINE.
    let (presence, waiting) =
        crate::waiting::waiting(Instant::now() + crate::waiting::START_DEADLINE);
    let (transfer_id, phase, planned_duration_s) = s
        .robot
        .start_transfer(&user, &lease_id, patient_id, from, to, distance_m, waiting)
        .await?;
    drop(presence);
    Ok((
        StatusCode::CREATED,
        Json(StartedTransfer {
            transfer_id,
            phase: phase.name().to_string(),
            phase_code: phase_code(phase),
            planned_duration_s,
        }),
    ))
}

/// What to plan: a stored patient (`patient_id`) or `height_mm` and `weight_kg` directly.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PlanInput {
    /// A stored patient.
    #[serde(default)]
    pub patient_id: Option<i64>,
    /// Height, mm (without `patient_id`).
    #[serde(default)]
    pub height_mm: Option<f64>,
    /// Weight, kg (without `patient_id`).
    #[serde(default)]
    pub weight_kg: Option<f64>,
    /// Where the person sits now.
    pub from: SurfaceInput,
    /// Where they go.
    pub to: SurfaceInput,
    /// Distance between the surfaces, m.
    #[serde(default)]
    pub distance_m: Option<f64>,
}

/// A planned stage.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct PlannedStage {
    /// approach, lift, steady_transport or lower.
    pub name: String,
    /// Its duration, s.
    pub duration_s: f64,
}

/// The planner's verdict.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct PlanVerdict {
    /// Whether the robot can do it.
    pub feasible: bool,
    /// Why not, naming the constraint, the time and the value.
    pub reason: Option<String>,
    /// Planned motion time, s (0 when infeasible).
    pub duration_s: f64,
    /// The stages, in order (empty when infeasible).
    pub stages: Vec<PlannedStage>,
    /// When infeasible: the nearest seat height of one surface at which the planner can serve
    /// this patient, found by the planner (absent when it plans, or no seat height would).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seat_advice: Option<SeatAdviceBody>,
}

/// A seat height at which a refused transfer plans.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct SeatAdviceBody {
    /// Which surface to change: `from` or `to`.
    pub surface: &'static str,
    /// Its kind.
    pub kind: &'static str,
    /// The seat height refused, mm.
    pub refused_mm: f64,
    /// The seat height that plans, mm.
    pub seat_mm: f64,
    /// `highest` (the seat was too high) or `lowest` (too low).
    pub bound: &'static str,
    /// The advice in words.
    pub message: String,
}

impl From<robot_core::plan::SeatAdvice> for SeatAdviceBody {
    fn from(a: robot_core::plan::SeatAdvice) -> Self {
        Self {
            surface: a.side.field(),
            kind: a.kind.name(),
            refused_mm: a.refused_mm,
            seat_mm: a.seat_mm,
            bound: a.bound.name(),
            message: a.to_string(),
        }
    }
}

/// The planner's verdict and stages for a transfer, without moving. Planned from where the
/// robot is now.
#[utoipa::path(
    post,
    path = "/api/v1/robot/plan",
    tag = "robot",
    request_body = PlanInput,
    responses(
        (status = 200, description = "The verdict (feasible or not)", body = PlanVerdict),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
        (status = 404, description = "No such patient", body = ErrorBody),
        (status = 429, description = "This user already has 4 plans waiting (`too_many_plans`, naming the cap)", body = ErrorBody),
    )
)]
pub async fn plan(
    State(s): State<AppState>,
    Caller(user): Caller,
    Body(input): Body<PlanInput>,
) -> Result<Json<PlanVerdict>, ApiError> {
    let from = input.from.surface(s.robot.params(), "from")?;
    let to = input.to.surface(s.robot.params(), "to")?;
    let patient = match (input.patient_id, input.height_mm, input.weight_kg) {
        (Some(_), Some(_), _) | (Some(_), _, Some(_)) => {
            return Err(ApiError::invalid(
                "patient_id",
                "give patient_id, or height_mm and weight_kg, not both",
            ));
        }
        (Some(id), None, None) => s.robot.patient(id).await?,
        (None, Some(h), Some(w)) => {
            Patient::new(h, w, s.robot.params()).map_err(RobotError::from)?
        }
        (None, None, _) => {
            return Err(ApiError::invalid(
                "height_mm",
                "is required (a number) unless patient_id is given",
            ));
        }
        (None, Some(_), None) => {
            return Err(ApiError::invalid(
                "weight_kg",
                "is required (a number) unless patient_id is given",
            ));
        }
    };
    match s
        .robot
        .plan(&user, patient, from, to, input.distance_m)
        .await
    {
        Ok(plan) => {
            let mut stages: Vec<PlannedStage> = Vec::new();
            for seg in plan
                .approach
                .segments()
                .iter()
                .chain(plan.transfer.segments())
            {
                let name = seg.stage.name();
                match stages.last_mut() {
                    Some(last) if last.name == name => last.duration_s += seg.duration_s,
                    _ => stages.push(PlannedStage {
                        name: name.to_string(),
                        duration_s: seg.duration_s,
                    }),
                }
            }
            Ok(Json(PlanVerdict {
                feasible: true,
                reason: None,
                duration_s: plan.duration_s(),
                stages,
                seat_advice: None,
            }))
        }
        Err(RobotError::Infeasible(reason)) => {
            let advice = s
                .robot
                .seat_advice(patient, from, to, input.distance_m)
                .await?;
            Ok(Json(PlanVerdict {
                feasible: false,
                reason: Some(reason),
                duration_s: 0.0,
                stages: Vec::new(),
                seat_advice: advice.map(SeatAdviceBody::from),
            }))
        }
        Err(e) => Err(e.into()),
    }
}

// --- commands ----------------------------------------------------------------------------------

/// The phase after an accepted command.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct CommandReply {
    /// The phase now.
    pub phase: String,
    /// The gRPC `Phase` enum number.
    pub phase_code: i32,
}

impl From<Phase> for CommandReply {
    fn from(p: Phase) -> Self {
        Self {
            phase: p.name().to_string(),
            phase_code: phase_code(p),
        }
    }
}

/// Why a command that needs only the lease is refused.
const LEASED_REFUSED: &str =
    "Not the current lease (`no_lease`) or refused in this phase (`refused`)";
/// Why a lowering onto a surface is refused.
const LOWERING_REFUSED: &str =
    "Not the current lease, refused in this phase, or the surface is out of reach (`infeasible`)";

/// A command handler, `POST $path` with a `$input` body: `|state, user, input| future` gives
/// the phase after the command. Every command answers alike: the phase, 400 for a bad body,
/// 409 saying why it was refused (`$refused`), 503 while the control loop is busy. Given as
/// `leased:` and `$name, $path, $command;` lines, each is a command that needs only the lease.
macro_rules! command {
    (leased: $($(#[doc = $doc:tt])* $name:ident, $path:tt, $command:ident;)*) => {
        $(command! {
            $(#[doc = $doc])*
            $name, $path, LeaseInput, LEASED_REFUSED,
            |s, user, input| s.robot.leased(&user, &input.lease_id, Command::$command)
        })*
    };
    (
        $(#[doc = $doc:tt])*
        $name:ident, $path:tt, $input:ident, $refused:ident,
        |$s:ident, $user:ident, $body:ident| $run:expr
    ) => {
        $(#[doc = $doc])*
        #[utoipa::path(
            post,
            path = $path,
            tag = "robot",
            request_body = $input,
            responses(
                (status = 200, description = "Accepted", body = CommandReply),
                (status = 400, description = BAD_INPUT, body = ErrorBody),
                (status = 409, description = $refused, body = ErrorBody),
                (status = 503, description = "The control loop is busy; try again", body = ErrorBody),
            )
        )]
        pub async fn $name(
            State($s): State<AppState>,
            Caller($user): Caller,
            Body($body): Body<$input>,
        ) -> Result<Json<CommandReply>, ApiError> {
            Ok(Json(CommandReply::from($run.await?)))
        }
    };
}

command! {
    leased:
    /// The sling is fitted: lift. Needs the lease.
    confirm_sling, "/api/v1/robot/confirm-sling", ConfirmSling;
    /// Stops smoothly and holds. Needs the lease.
    pause, "/api/v1/robot/pause", Pause;
    /// Goes on after a pause (or a released emergency stop, if still on the path). Needs the lease.
    resume, "/api/v1/robot/resume", Resume;
    /// Aborts: before the lift it stops, during the lift it lowers back onto the source, in
    /// transport it holds until `lower-onto` gives a surface. Needs the lease.
    abort, "/api/v1/robot/abort", Abort;
    /// Releases the emergency stop; the robot stays held and never moves by itself. Needs the lease.
    release_emergency_stop, "/api/v1/robot/release-emergency-stop", ReleaseEmergencyStop;
}

/// A lowering onto a surface within reach.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SurfaceCommandInput {
    /// The lease id.
    pub lease_id: String,
    /// The surface to lower onto.
    pub surface: SurfaceInput,
}

async fn lowering(
    s: &AppState,
    user: &crate::auth::User,
    input: SurfaceCommandInput,
    recovery: bool,
) -> Result<Phase, ApiError> {
    let surface = input.surface.surface(s.robot.params(), "surface")?;
    Ok(s.robot
        .lower_onto(user, &input.lease_id, surface, recovery)
        .await?)
}

command! {
    /// After an abort in transport: lowers onto a surface brought within reach. Needs the lease.
    lower_onto, "/api/v1/robot/lower-onto", SurfaceCommandInput, LOWERING_REFUSED,
    |s, user, input| lowering(&s, &user, input, false)
}

command! {
    /// After a hold: a slow, planned lowering onto a surface within reach. Needs the lease.
    recover, "/api/v1/robot/recover", SurfaceCommandInput, LOWERING_REFUSED,
    |s, user, input| lowering(&s, &user, input, true)
}

/// An emergency stop.
#[derive(Debug, Clone, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct EmergencyStopInput {
    /// Why, for the record (at most 500 characters; longer is cut).
    #[serde(default)]
    pub reason: Option<String>,
}

/// The phase after an emergency stop.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct EmergencyStopReply {
    /// The phase now (emergency_stopped).
    pub phase: String,
    /// The gRPC `Phase` enum number.
    pub phase_code: i32,
    /// Set when the body could not be read: the robot stopped, the reason was not recorded.
    pub warning: Option<String>,
}

/// Stops every axis on the next tick and brakes. Any role; no lease. The stop never waits on
/// the body: one that cannot be read is ignored (with a `warning`), never a reason to refuse.
#[utoipa::path(
    post,
    path = "/api/v1/robot/emergency-stop",
    tag = "robot",
    request_body(content = Option<EmergencyStopInput>, description = "Optional"),
    responses(
        (status = 200, description = "Stopped", body = EmergencyStopReply),
        (status = 409, description = "Refused in this phase", body = ErrorBody),
        (status = 503, description = "The control loop is busy; try again at once", body = ErrorBody),
    )
)]
pub async fn emergency_stop(
    State(s): State<AppState>,
    Caller(user): Caller,
    body: Result<Bytes, BytesRejection>,
) -> Result<Json<EmergencyStopReply>, ApiError> {
    // The body is already read; a bad one is ignored (with a warning), never a reason to refuse.
    let (input, warning) = match body.map_err(|e| e.body_text()).and_then(|b| {
        Body::<EmergencyStopInput>::parse(&b).map_err(|e| match e.field() {
            Some(field) => format!("{field}: {}", e.message()),
            None => e.message().to_string(),
        })
    }) {
        Ok(Body(input)) => (input, None),
        Err(e) => (
            EmergencyStopInput::default(),
            Some(format!(
                "the body could not be read ({e}); the reason was not recorded"
            )),
        ),
    };
    // The core stops first and then audits the reason, to the end even if the client goes away.
    let phase = s
        .robot
        .emergency_stop(
            &user,
            &input.reason.unwrap_or_default(),
            crate::robot::Door::Rest,
        )
        .await?;
    Ok(Json(EmergencyStopReply {
        phase: phase.name().to_string(),
        phase_code: phase_code(phase),
        warning,
    }))
}

// --- the event stream --------------------------------------------------------------------------

/// One live telemetry sample on the event stream. Missing readings are null.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct LiveSample {
    /// Control-loop tick.
    pub tick: u64,
    /// Robot time, s.
    pub robot_time_s: f64,
    /// Phase.
    pub phase: String,
    /// Transfer stage.
    pub stage: Option<String>,
    /// Survey stage, while the person is carried.
    pub survey_stage: Option<String>,
    /// The measured readings.
    #[serde(flatten)]
    pub readings: Readings,
}

impl From<&TelemetrySample> for LiveSample {
    fn from(s: &TelemetrySample) -> Self {
        Self {
            tick: s.tick,
            robot_time_s: s.t_s,
            phase: s.phase.name().to_string(),
            stage: s.stage.map(|x| x.name().to_string()),
            survey_stage: s.survey.map(|x| x.name().to_string()),
            readings: Readings::new(
                &s.rod_lengths_m,
                &s.rod_forces_n,
                s.axes.into(),
                [
                    s.body_angle_rad.to_degrees(),
                    s.pressure_peak_kpa,
                    s.pressure_mean_kpa,
                ],
            ),
        }
    }
}

/// One back-pressure map on the event stream.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct LiveMap {
    /// Control-loop tick.
    pub tick: u64,
    /// Robot time, s.
    pub robot_time_s: f64,
    /// Survey stage, while the person is carried.
    pub survey_stage: Option<String>,
    /// Rows, along the spine from the shoulders down.
    pub rows: usize,
    /// Columns, across the back.
    pub cols: usize,
    /// Taxel pressures row by row, kPa, to 0.01 kPa (the stored resolution).
    pub kpa: Vec<f64>,
}

impl From<&PressureFrame> for LiveMap {
    fn from(f: &PressureFrame) -> Self {
        Self {
            tick: f.tick,
            robot_time_s: f.t_s,
            survey_stage: f.survey.map(|x| x.name().to_string()),
            rows: f.map.rows,
            cols: f.map.cols,
            kpa: f
                .map
                .taxels()
                .iter()
                .map(|&p| (f64::from(p.max(0.0)) * 100.0).round() / 100.0)
                .collect(),
        }
    }
}

/// Spaces events of one kind to at most `hz` per second in robot time and in wall time.
struct Throttle {
    every: Duration,
    next_robot_s: f64,
    next_wall: Instant,
}

impl Throttle {
    fn new(hz: f64) -> Self {
        Self {
            every: Duration::from_secs_f64(1.0 / hz),
            next_robot_s: f64::NEG_INFINITY,
            next_wall: Instant::now(),
        }
    }

    /// Whether a sample at robot time `t_s` goes out now.
    fn pass(&mut self, t_s: f64) -> bool {
        let now = Instant::now();
        if t_s + 1e-9 >= self.next_robot_s && now >= self.next_wall {
            self.next_robot_s = t_s + self.every.as_secs_f64();
            self.next_wall = now + self.every;
            true
        } else {
            false
        }
    }
}

/// One event of `GET /api/v1/robot/events` as an SSE client reads it: its name and its JSON
/// text. (OpenAPI 3.1 has no words for a stream, so the schema is the one event's.)
#[derive(Debug, Clone, ToSchema)]
pub struct ServerEvent {
    /// `state`, `telemetry` or `pressure`.
    #[schema(example = "state")]
    pub event: String,
    /// The event's JSON: a RobotState, a LiveSample or a LiveMap.
    pub data: String,
}

/// Server-sent events: `event: state` (a `RobotState`) at 10 Hz, `event: telemetry` (a
/// `LiveSample`) at up to 20 Hz and `event: pressure` (a `LiveMap`) at up to 10 Hz, spaced in
/// robot time; keep-alive comments every 10 s. A slow client skips telemetry and maps rather
/// than queueing them. The stream ends within 2 s of its token being revoked. Any role.
#[utoipa::path(
    get,
    path = "/api/v1/robot/events",
    tag = "robot",
    responses(
        (status = 200, description = "An endless `text/event-stream` of `state` (RobotState JSON), `telemetry` (LiveSample JSON) and `pressure` (LiveMap JSON) events", content_type = "text/event-stream", body = ServerEvent),
    )
)]
pub async fn events(
    State(s): State<AppState>,
    Caller(_caller): Caller,
    headers: HeaderMap,
) -> Sse<impl tokio_stream::Stream<Item = Result<Event, Infallible>>> {
    let (tx, rx) = tokio::sync::mpsc::channel::<Event>(STREAM_QUEUE);
    // The stream ends once its token is revoked (the role check let it in; this watches it).
    let revoked = s.auth.until_revoked(crate::auth::bearer_any_case(
        headers
            .get(axum::http::header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok()),
    ));
    tokio::spawn(stream_events(s, tx, revoked));
    Sse::new(ReceiverStream::new(rx).map(Ok)).keep_alive(KeepAlive::new().interval(KEEP_ALIVE))
}

/// Feeds one client's event stream until it goes away, its token is revoked or the server stops.
async fn stream_events(
    state: AppState,
    tx: tokio::sync::mpsc::Sender<Event>,
    revoked: impl Future<Output = ()>,
) {
    let robot = state.robot.clone();
    let fleet_sync = state.fleet_sync.clone();
    let mut telemetry = robot.subscribe_telemetry();
    let mut pressure = robot.subscribe_pressure();
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / STATE_EVENTS_HZ));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut telemetry_gate = Throttle::new(TELEMETRY_EVENTS_HZ);
    let mut pressure_gate = Throttle::new(PRESSURE_EVENTS_HZ);
    let shutdown = state.stopped();
    tokio::pin!(shutdown);
    tokio::pin!(revoked);
    loop {
        let event = tokio::select! {
            _ = tick.tick() => {
                let mut state = robot_state(&robot);
                state.fleet_sync = fleet_sync.for_state();
                Event::default().event("state").json_data(state).ok()
            }
            r = telemetry.recv() => match r {
                Ok(sample) if telemetry_gate.pass(sample.t_s) => Event::default()
                    .event("telemetry")
                    .json_data(LiveSample::from(&sample))
                    .ok(),
                Ok(_) => None,
                // Behind: skip ahead to the newest sample rather than replay old ones.
                Err(RecvError::Lagged(_)) => {
                    telemetry = telemetry.resubscribe();
                    None
                }
                Err(RecvError::Closed) => return,
            },
            r = pressure.recv() => match r {
                Ok(frame) if pressure_gate.pass(frame.t_s) => Event::default()
                    .event("pressure")
                    .json_data(LiveMap::from(&frame))
                    .ok(),
                Ok(_) => None,
                Err(RecvError::Lagged(_)) => {
                    pressure = pressure.resubscribe();
                    None
                }
                Err(RecvError::Closed) => return,
            },
            () = tx.closed() => return,
            () = &mut shutdown => return,
            () = &mut revoked => return,
        };
        if let Some(event) = event {
            // A client that stops reading must not hold up a shutdown.
            tokio::select! {
                sent = tx.send(event) => if sent.is_err() { return },
                () = &mut shutdown => return,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phase_codes_are_the_grpc_enum_numbers() {
        assert_eq!(phase_code(Phase::Idle), 1);
        assert_eq!(phase_code(Phase::Approach), 2);
        assert_eq!(phase_code(Phase::EmergencyStopped), 11);
        assert_eq!(phase_code(Phase::Recovered), 16);
    }

    #[test]
    fn echoed_input_is_cut_short() {
        assert_eq!(shown("bed"), "bed");
        assert_eq!(shown(&"x".repeat(100)).chars().count(), 41);
    }
}
