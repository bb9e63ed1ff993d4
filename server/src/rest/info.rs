//! What a client needs to know before it asks anything else: who the token belongs to and what
//! its role may call (`GET /api/v1/me`, read from the role matrix, so the web app shows a role
//! what it may do and nothing else), and the limits the server enforces (`GET
//! /api/v1/robot/limits`: patient range, seat heights, distance, body-angle band, rod rating,
//! heartbeat), so a form can show them before the server refuses a value.

use super::ROLE_MATRIX;
use super::input::Caller;
use crate::app::AppState;
use crate::records::WARD_CODE_MAX;
use axum::Json;
use axum::extract::State;
use robot_core::config::SeatRange;
use robot_core::plan::SurfaceKind;
use serde::Serialize;
use utoipa::ToSchema;

/// The caller.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Me {
    /// User id.
    pub id: i64,
    /// The token's name.
    #[schema(example = "Ward 3 tablet")]
    pub name: String,
    /// nurse, reviewer, engineer or admin.
    #[schema(example = "nurse")]
    pub role: String,
    /// Every route this role may call, as `METHOD /route/template`.
    #[schema(example = json!(["GET /api/v1/patients", "POST /api/v1/robot/lease"]))]
    pub allowed: Vec<String>,
}

/// Who the token belongs to, its role, and the routes that role may call. Any role.
#[utoipa::path(
    get,
    path = "/api/v1/me",
    tag = "operations",
    responses((status = 200, description = "The caller", body = Me))
)]
pub async fn me(Caller(user): Caller) -> Json<Me> {
    let allowed = ROLE_MATRIX
        .iter()
        .filter(|(_, _, op)| op.roles().contains(&user.role))
        .map(|(method, path, _)| format!("{method} {path}"))
        .collect();
    Json(Me {
        id: user.id,
        name: user.name,
        role: user.role.name().to_string(),
        allowed,
    })
}

/// The supported patients.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct PatientLimits {
    /// Shortest, mm.
    pub height_min_mm: f64,
    /// Tallest, mm.
    pub height_max_mm: f64,
    /// Lightest, kg.
    pub weight_min_kg: f64,
    /// Heaviest, kg.
    pub weight_max_kg: f64,
    /// Longest ward code, characters (letters, digits, `-`, `_`).
    pub ward_code_max: usize,
}

/// A kind of surface and its seat heights.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct SurfaceLimits {
    /// chair, wheelchair, bed, sofa or commode.
    pub kind: String,
    /// Seat height when none is given, mm.
    pub default_mm: f64,
    /// Lowest accepted, mm.
    pub min_mm: f64,
    /// Highest accepted, mm.
    pub max_mm: f64,
}

/// The limits the server enforces and the bands it shows.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Limits {
    /// Supported patients.
    pub patient: PatientLimits,
    /// Seat heights by kind.
    pub surfaces: Vec<SurfaceLimits>,
    /// Where the robot starts from the seated person, m (the approach).
    pub approach_distance_m: f64,
    /// Distance between the surfaces when none is given, m.
    pub distance_default_m: f64,
    /// Longest distance accepted, m.
    pub distance_max_m: f64,
    /// Lower edge of the comfortable body-angle band, degrees.
    pub body_angle_min_deg: f64,
    /// Upper edge of the band, degrees.
    pub body_angle_max_deg: f64,
    /// Each rod's rated force, N.
    pub rod_force_max_n: f64,
    /// While anything moves, the lease holder heartbeats at least this often, ms.
    pub heartbeat_timeout_ms: f64,
    /// Rows of the back-pressure map (along the spine).
    pub pressure_rows: usize,
    /// Columns of the back-pressure map (across the back).
    pub pressure_cols: usize,
}

fn seat_range(kind: SurfaceKind, s: &robot_core::config::Surfaces) -> &SeatRange {
    match kind {
        SurfaceKind::Chair => &s.chair,
        SurfaceKind::Wheelchair => &s.wheelchair,
        SurfaceKind::Bed => &s.bed,
        SurfaceKind::Sofa => &s.sofa,
        SurfaceKind::Commode => &s.commode,
    }
}

/// The limits of the robot file and the mechanism file this server runs with.
pub fn limits(robot: &crate::robot::Robot) -> Limits {
    let p = robot.params();
    // The robot file's values in its own units, as the file wrote them.
    use robot_core::units::{file_deg, file_mm, file_ms};
    Limits {
        patient: PatientLimits {
            height_min_mm: file_mm(p.patient.height_min_m),
            height_max_mm: file_mm(p.patient.height_max_m),
            weight_min_kg: p.patient.weight_min_kg,
            weight_max_kg: p.patient.weight_max_kg,
            ward_code_max: WARD_CODE_MAX,
        },
        surfaces: SurfaceKind::ALL
            .iter()
            .map(|&k| {
                let r = seat_range(k, &p.surfaces);
                SurfaceLimits {
                    kind: k.name().to_string(),
                    default_mm: file_mm(r.default_m),
                    min_mm: file_mm(r.min_m),
                    max_mm: file_mm(r.max_m),
                }
            })
            .collect(),
        approach_distance_m: p.planner.approach_distance_m,
        distance_default_m: p.planner.default_distance_m,
        distance_max_m: p.planner.distance_max_m,
        body_angle_min_deg: file_deg(p.comfort.body_angle_min_rad),
        body_angle_max_deg: file_deg(p.comfort.body_angle_max_rad),
        rod_force_max_n: robot.planner().mechanism().params().limits.rod_force_max_n,
        heartbeat_timeout_ms: file_ms(p.control.heartbeat_timeout_s),
        pressure_rows: p.tactile.rows,
        pressure_cols: p.tactile.cols,
    }
}

/// The limits the server enforces (patient range, seat heights, distance) and the bands a
/// display shows (body angle, rod rating, heartbeat). Any role.
#[utoipa::path(
    get,
    path = "/api/v1/robot/limits",
    tag = "robot",
    responses((status = 200, description = "The limits", body = Limits))
)]
pub async fn robot_limits(State(s): State<AppState>, Caller(_caller): Caller) -> Json<Limits> {
    Json(limits(&s.robot))
}
