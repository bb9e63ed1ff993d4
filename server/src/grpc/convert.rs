//! Proto <-> domain: the one place that turns the core's types and errors into the API's messages
//! and status codes, and the API's requests into checked domain values.

use crate::auth::{AuthError, User};
use crate::proto as pb;
use crate::records::{
    ComfortReport, FaultRow, PatientRow, StageSummaryRow, SurveyRow, TransferRow,
};
use crate::robot::{LeaseInfo, Robot, RobotError};
use robot_core::RobotParams;
use robot_core::control::{Phase, PressureFrame, TelemetrySample};
use robot_core::mechanism::{MechanismError, SINGULAR_CONDITION, Violation};
use robot_core::plan::{Plan, Stage, Surface, SurfaceKind};
use tonic::Status;

/// The opaque message of an internal error (the details go to the log only).
pub(super) const INTERNAL: &str = "internal error";

// --- errors ------------------------------------------------------------------------------------

/// Bad input: the field and what is wrong with it, with the limit.
pub(super) fn invalid(field: &str, message: impl std::fmt::Display) -> Status {
    Status::invalid_argument(format!("{field}: {message}"))
}

/// An internal failure: logged with its details, answered opaquely.
pub(super) fn internal(what: &str, detail: impl std::fmt::Display) -> Status {
    tracing::error!(error = %detail, "{what}");
    Status::internal(INTERNAL)
}

/// A core error as a status.
pub(super) fn robot_status(e: RobotError) -> Status {
    match &e {
        RobotError::Refused(_)
        | RobotError::NoLease(_)
        | RobotError::Infeasible(_)
        | RobotError::NotReady(_)
        | RobotError::NotSimulated => Status::failed_precondition(e.to_string()),
        RobotError::Forbidden(_) => Status::permission_denied(e.to_string()),
        RobotError::Invalid { .. } => Status::invalid_argument(e.to_string()),
        RobotError::NotFound { .. } => Status::not_found(e.to_string()),
        RobotError::Conflict(_) => Status::already_exists(e.to_string()),
        RobotError::Busy => Status::unavailable(e.to_string()),
        RobotError::Abandoned(_) => Status::deadline_exceeded(e.to_string()),
        RobotError::TooManyPlans { .. } => Status::resource_exhausted(e.to_string()),
        RobotError::Internal(detail) => internal("gRPC call failed inside the core", detail),
    }
}

/// An authentication or authorisation failure as a status; `method` names the call refused.
pub(super) fn auth_status(e: AuthError, method: &str) -> Status {
    match &e {
        AuthError::Unauthenticated => Status::unauthenticated(e.to_string()),
        AuthError::Forbidden { .. } => {
            Status::permission_denied(format!("{}: {e}", super::roles::short_name(method)))
        }
        AuthError::RateLimited => Status::resource_exhausted(e.to_string()),
        AuthError::Db(detail) => internal("authenticating a gRPC call", detail),
    }
}

/// A mechanism-model error as a status; `prefix` qualifies the field names (`guess.`).
pub(super) fn mechanism_status(e: MechanismError, prefix: &str) -> Status {
    match e {
        MechanismError::InvalidInput {
            field,
            value,
            limit,
        } => invalid(
            &format!("{prefix}{field}"),
            format!("{value} is out of range: {limit}"),
        ),
        other => Status::failed_precondition(other.to_string()),
    }
}

// --- shared types ------------------------------------------------------------------------------

/// A phase as the API's enum: the proto numbers the phases in the core's order from 1, as the
/// REST `phase_code` does (the test below holds every name to its number).
pub(super) fn phase(p: Phase) -> pb::Phase {
    pb::Phase::try_from(crate::rest::phase_code(p)).unwrap_or(pb::Phase::Unspecified)
}

/// The reply to an accepted command.
pub(super) fn command_reply(p: Phase) -> pb::CommandReply {
    pb::CommandReply {
        phase: phase(p).into(),
        phase_name: p.name().to_string(),
    }
}

/// A surface kind as the proto's enum number.
pub(super) fn surface_kind_code(kind: SurfaceKind) -> i32 {
    match kind {
        SurfaceKind::Chair => pb::SurfaceKind::Chair,
        SurfaceKind::Wheelchair => pb::SurfaceKind::Wheelchair,
        SurfaceKind::Bed => pb::SurfaceKind::Bed,
        SurfaceKind::Sofa => pb::SurfaceKind::Sofa,
        SurfaceKind::Commode => pb::SurfaceKind::Commode,
    }
    .into()
}

fn surface_kind(raw: i32, field: &str) -> Result<SurfaceKind, Status> {
    let names = || {
        SurfaceKind::ALL
            .iter()
            .map(|k| format!("SURFACE_KIND_{}", k.name().to_uppercase()))
            .collect::<Vec<_>>()
            .join(", ")
    };
    match pb::SurfaceKind::try_from(raw) {
        Ok(pb::SurfaceKind::Chair) => Ok(SurfaceKind::Chair),
        Ok(pb::SurfaceKind::Wheelchair) => Ok(SurfaceKind::Wheelchair),
        Ok(pb::SurfaceKind::Bed) => Ok(SurfaceKind::Bed),
        Ok(pb::SurfaceKind::Sofa) => Ok(SurfaceKind::Sofa),
        Ok(pb::SurfaceKind::Commode) => Ok(SurfaceKind::Commode),
        Ok(pb::SurfaceKind::Unspecified) => Err(invalid(
            field,
            format!("the kind of surface is required: one of {}", names()),
        )),
        Err(_) => Err(invalid(
            field,
            format!(
                "{raw} is not a kind of surface; expected one of {}",
                names()
            ),
        )),
    }
}

/// A surface from the API, checked against the robot file (`field` is `from`, `to` or
/// `surface`; errors name `field.kind` or `field.seat_height_mm`).
pub(super) fn surface(
    raw: Option<&pb::Surface>,
    field: &str,
    robot: &RobotParams,
) -> Result<Surface, Status> {
    let raw = raw.ok_or_else(|| invalid(field, "a surface (kind and seat height) is required"))?;
    let kind = surface_kind(raw.kind, &format!("{field}.kind"))?;
    Surface::new(
        kind,
        raw.seat_height_mm,
        robot,
        &format!("{field}.seat_height_mm"),
    )
    .map_err(|e| robot_status(e.into()))
}

/// The lease as the API shows it; the id only to its holder (it is the key to the robot).
pub(super) fn lease(info: Option<LeaseInfo>, viewer: Option<&User>) -> pb::Lease {
    match info {
        None => pb::Lease::default(),
        Some(l) => pb::Lease {
            lease_id: if viewer.is_none_or(|u| u.id == l.user_id) {
                l.lease_id
            } else {
                String::new()
            },
            holder: l.holder,
            held_for_s: l.held_for_s,
        },
    }
}

/// The fleet sync's status as the API shows it (`None`: no fleet configured).
pub(super) fn fleet_sync(
    s: Option<crate::fleet::sync::SyncSnapshot>,
) -> Option<pb::FleetSyncStatus> {
    s.map(|s| pb::FleetSyncStatus {
        fleet_url: s.fleet_url.unwrap_or_default(),
        robot_id: s.robot_id.unwrap_or_default(),
        backlog_records: s.backlog_records,
        backlog_telemetry: s.backlog_telemetry,
        backlog_maps: s.backlog_maps,
        last_success_at: s.last_success_at.unwrap_or_default(),
        last_error: s.last_error.unwrap_or_default(),
        batches_sent: s.batches_sent,
    })
}

/// The robot's state now, as `viewer` may see it, with the fleet sync's status.
pub(super) fn robot_state(
    robot: &Robot,
    viewer: &User,
    sync: &crate::fleet::sync::SyncStatus,
) -> pb::RobotState {
    let (s, storage) = (robot.snapshot(), robot.storage_fault());
    let p = s.phase();
    let fault = s.fault();
    pb::RobotState {
        phase: phase(p).into(),
        phase_name: p.name().to_string(),
        stage: s.stage().map_or(String::new(), |st| st.name().to_string()),
        progress: s.progress,
        robot_time_s: s.t_s,
        rod_lengths_m: s.rod_lengths_m.to_vec(),
        rod_forces_n: s.rod_forces_n.to_vec(),
        chassis_m: s.axes.chassis_m,
        slewing_deg: s.axes.slew_rad.to_degrees(),
        slide_m: s.axes.slide_m,
        lift_m: s.axes.lift_m,
        body_angle_deg: s.body_angle_rad.to_degrees(),
        pressure_peak_kpa: s.pressure_peak_kpa,
        pressure_mean_kpa: s.pressure_mean_kpa,
        fault_code: fault.map_or(String::new(), |f| f.code().to_string()),
        fault_rod: if fault.is_some() {
            i32::from(s.fault_rod)
        } else {
            0
        },
        fault_at_s: if fault.is_some() { s.fault_t_s } else { 0.0 },
        fault_advice: fault.map_or(String::new(), |f| f.advice().to_string()),
        person_in_sling: s.person_in_sling,
        emergency_stop_input: s.estop_input,
        transfer_id: robot.current_transfer().unwrap_or(0),
        lease: Some(lease(robot.lease(), Some(viewer))),
        speed_factor: robot.speed_factor(),
        held_safety_records: storage.as_ref().map_or(0, |f| f.held as u32),
        storage_fault: storage.map(|f| f.error).unwrap_or_default(),
        rod_duty_used_s: s.duty_used_s.to_vec(),
        rod_duty_left_s: s
            .duty_used_s
            .iter()
            .map(|u| (robot.params().duty.on_time_max_s - u).max(0.0))
            .collect(),
        rod_duty_budget_s: robot.params().duty.on_time_max_s,
        measured_load_kg: if s.measured_load_kg.is_finite() {
            s.measured_load_kg
        } else {
            0.0
        },
        fleet_sync: fleet_sync(sync.for_state()),
    }
}

// --- telemetry ---------------------------------------------------------------------------------

/// One telemetry sample.
pub(super) fn telemetry_sample(s: &TelemetrySample) -> pb::TelemetrySample {
    pb::TelemetrySample {
        tick: s.tick,
        robot_time_s: s.t_s,
        phase: s.phase.name().to_string(),
        stage: s.stage.map_or(String::new(), |st| st.name().to_string()),
        survey_stage: s.survey.map_or(String::new(), |st| st.name().to_string()),
        rod_lengths_m: s.rod_lengths_m.to_vec(),
        rod_forces_n: s.rod_forces_n.to_vec(),
        chassis_m: s.axes.chassis_m,
        slewing_deg: s.axes.slew_rad.to_degrees(),
        slide_m: s.axes.slide_m,
        lift_m: s.axes.lift_m,
        body_angle_deg: s.body_angle_rad.to_degrees(),
        pressure_peak_kpa: s.pressure_peak_kpa,
        pressure_mean_kpa: s.pressure_mean_kpa,
        pressure_map: None,
    }
}

/// A sample carrying a new tactile frame: the latest telemetry (if any) at the frame's tick, with
/// the map and its statistics.
pub(super) fn pressure_sample(
    f: &PressureFrame,
    latest: Option<&TelemetrySample>,
) -> pb::TelemetrySample {
    let mut out = latest.map(telemetry_sample).unwrap_or_default();
    out.tick = f.tick;
    out.robot_time_s = f.t_s;
    out.survey_stage = f.survey.map_or(String::new(), |st| st.name().to_string());
    out.pressure_peak_kpa = f.map.peak_kpa();
    out.pressure_mean_kpa = f.map.mean_kpa();
    out.pressure_map = Some(pb::PressureMap {
        rows: u32::try_from(f.map.rows).unwrap_or(u32::MAX),
        cols: u32::try_from(f.map.cols).unwrap_or(u32::MAX),
        kpa: f.map.taxels().to_vec(),
    });
    out
}

// --- kinematics --------------------------------------------------------------------------------

/// A violated limit.
pub(super) fn violation(v: &Violation) -> pb::Violation {
    pb::Violation {
        constraint: v.constraint().to_string(),
        leg: v.leg().map_or(0, |l| i32::try_from(l).unwrap_or(0)),
        value: v.value(),
        limit: v.limit(),
        message: v.to_string(),
    }
}

/// A condition number as the API gives it: infinite ones as 0, with whether the pose is singular.
pub(super) fn condition(c: f64) -> (f64, bool) {
    let singular = !(c <= SINGULAR_CONDITION);
    (if c.is_finite() { c } else { 0.0 }, singular)
}

/// The planner's stages of a plan with their durations, in order (stages of no time left out).
pub(super) fn planned_stages(plan: &Plan) -> Vec<pb::PlannedStage> {
    let segments = plan
        .approach
        .segments()
        .iter()
        .chain(plan.transfer.segments());
    let mut totals = [0.0f64; Stage::ALL.len()];
    for s in segments {
        if let Some(i) = Stage::ALL.iter().position(|st| *st == s.stage) {
            totals[i] += s.duration_s;
        }
    }
    Stage::ALL
        .iter()
        .zip(totals)
        .filter(|(_, d)| *d > 0.0)
        .map(|(st, d)| pb::PlannedStage {
            name: st.name().to_string(),
            duration_s: d,
        })
        .collect()
}

// --- records -----------------------------------------------------------------------------------

/// A stored patient.
pub(super) fn patient(p: PatientRow) -> pb::Patient {
    pb::Patient {
        id: p.id,
        ward_code: p.ward_code.into(),
        height_mm: p.height_mm,
        weight_kg: p.weight_kg,
        created_at: p.created_at,
    }
}

/// A transfer record.
pub(super) fn transfer(t: TransferRow) -> pb::Transfer {
    pb::Transfer {
        id: t.id,
        patient_id: t.patient_id,
        from_kind: t.from_kind,
        from_seat_mm: t.from_seat_mm,
        to_kind: t.to_kind,
        to_seat_mm: t.to_seat_mm,
        distance_m: t.distance_m,
        outcome: t.outcome.name().to_string(),
        started_at: t.started_at,
        ended_at: t.ended_at.unwrap_or_default(),
    }
}

/// A survey.
pub(super) fn survey(s: SurveyRow) -> pb::Survey {
    pb::Survey {
        transfer_id: s.transfer_id,
        starting: s.starting.name().to_string(),
        lifting: s.lifting.name().to_string(),
        steady: s.steady.name().to_string(),
        lowering: s.lowering.name().to_string(),
        overall: s.overall.name().to_string(),
        comment: s.comment,
        submitted_at: s.submitted_at,
    }
}

/// Per-rod values; a reading that was not a number is NaN.
fn per_rod(v: &crate::records::PerRod) -> Vec<f64> {
    v.0.iter().map(|x| x.unwrap_or(f64::NAN)).collect()
}

/// A stage summary.
pub(super) fn stage_summary(v: &StageSummaryRow) -> pb::StageSummary {
    pb::StageSummary {
        stage: v.stage.name().to_string(),
        start_s: v.start_s,
        end_s: v.end_s,
        max_force_n: per_rod(&v.max_force_n),
        min_force_n: per_rod(&v.min_force_n),
    }
}

/// A fault of a transfer.
pub(super) fn fault_record(e: &FaultRow) -> pb::FaultRecord {
    pb::FaultRecord {
        code: e.code.clone(),
        rod: e.rod.and_then(|r| i32::try_from(r).ok()).unwrap_or(0),
        robot_time_s: e.robot_time_s.unwrap_or(0.0),
    }
}

/// The comfort report.
pub(super) fn comfort_report(v: &ComfortReport) -> pb::ComfortReportReply {
    pb::ComfortReportReply {
        surveys: v.surveys,
        stages: v
            .stages
            .iter()
            .map(|s| pb::LevelCounts {
                stage: s.stage.clone(),
                uncomfortable: s.uncomfortable,
                acceptable: s.acceptable,
                good: s.good,
                comfortable: s.comfortable,
                good_or_comfortable_share: s.good_or_comfortable_share,
            })
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::auth::Role;

    #[test]
    fn every_phase_maps_to_the_enum_value_of_its_name() {
        for p in Phase::ALL {
            assert_eq!(
                phase(p).as_str_name(),
                format!("PHASE_{}", p.name().to_uppercase())
            );
        }
    }

    #[test]
    fn surfaces_name_the_field_and_the_limit() {
        let robot = RobotParams::shipped();
        let chair = |mm| pb::Surface {
            kind: pb::SurfaceKind::Chair.into(),
            seat_height_mm: mm,
        };
        let s = surface(Some(&chair(None)), "from", &robot).unwrap();
        assert_eq!(s.kind(), SurfaceKind::Chair);
        let e = surface(Some(&chair(Some(900.0))), "from", &robot).unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(
            e.message().contains("from.seat_height_mm") && e.message().contains("600"),
            "{}",
            e.message()
        );
        let e = surface(Some(&pb::Surface::default()), "to", &robot).unwrap_err();
        assert!(e.message().starts_with("to.kind"), "{}", e.message());
        let e = surface(
            Some(&pb::Surface {
                kind: 42,
                seat_height_mm: None,
            }),
            "to",
            &robot,
        )
        .unwrap_err();
        assert!(e.message().contains("42"), "{}", e.message());
        assert!(surface(None, "surface", &robot).is_err());
    }

    #[test]
    fn errors_map_to_their_codes_and_internal_ones_stay_opaque() {
        use tonic::Code;
        let cases = [
            (
                RobotError::NoLease("held by ann".into()),
                Code::FailedPrecondition,
            ),
            (RobotError::Infeasible("x".into()), Code::FailedPrecondition),
            (RobotError::NotSimulated, Code::FailedPrecondition),
            (
                RobotError::Invalid {
                    field: "factor".into(),
                    message: "too big".into(),
                },
                Code::InvalidArgument,
            ),
            (
                RobotError::NotFound {
                    what: "transfer",
                    id: 9,
                },
                Code::NotFound,
            ),
            (RobotError::Conflict("twice".into()), Code::AlreadyExists),
            (RobotError::Busy, Code::Unavailable),
            (
                RobotError::NotReady("later".into()),
                Code::FailedPrecondition,
            ),
            (
                RobotError::Forbidden("reviewer".into()),
                Code::PermissionDenied,
            ),
        ];
        for (e, code) in cases {
            assert_eq!(robot_status(e).code(), code);
        }
        let s = robot_status(RobotError::Internal("disk on fire at /var/x".into()));
        assert_eq!((s.code(), s.message()), (Code::Internal, INTERNAL));
        let f = auth_status(
            AuthError::Forbidden {
                role: Role::Reviewer,
                allowed: "nurse".into(),
            },
            super::super::roles::START_TRANSFER,
        );
        assert_eq!(f.code(), Code::PermissionDenied);
        assert!(f.message().starts_with("StartTransfer: the reviewer role"));
    }

    #[test]
    fn the_lease_id_is_shown_to_its_holder_only() {
        let info = LeaseInfo {
            lease_id: "lease_x".into(),
            holder: "ann".into(),
            user_id: 3,
            held_for_s: 1.0,
        };
        let user = |id| User {
            id,
            name: "u".into(),
            role: Role::Nurse,
        };
        assert_eq!(
            lease(Some(info.clone()), Some(&user(3))).lease_id,
            "lease_x"
        );
        let other = lease(Some(info), Some(&user(4)));
        assert_eq!(
            (other.lease_id.as_str(), other.holder.as_str()),
            ("", "ann")
        );
        assert_eq!(lease(None, None), pb::Lease::default());
    }

    #[test]
    fn infinite_condition_numbers_are_zero_and_singular() {
        assert_eq!(condition(f64::INFINITY), (0.0, true));
        assert_eq!(condition(12.0), (12.0, false));
        assert!(condition(f64::NAN).1);
    }
}
