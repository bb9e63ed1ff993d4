//! The web app on the fleet (`nursebot fleet serve`): the staff's screens across robots. The page
//! and its files are the robot's, served by the same code ([`crate::web`]; the page is marked as
//! the fleet's); `GET /api/v1/me` tells the page who signed in and what its role may call here
//! (the review routes only, so the nurse's screens never show); and `GET /api/v1/fleet/overview`
//! is the fleet page's one read: each robot's last contact, its status at its last push and its
//! latest transfer. A reviewer or admin fleet token reads both; a robot token is refused.

use super::server::{FleetState, REVIEW_ROLES, caller, read, store_error};
use super::store::StoreError;
use crate::rest::ApiError;
use axum::Json;
use axum::extract::State;
use axum::http::HeaderMap;
use axum::routing::get;
use robot_core::control::Phase;
use serde::Serialize;
use serde_json::{Value, json};
use sqlx::Row;

/// The fleet page's read.
pub const OVERVIEW_PATH: &str = "/api/v1/fleet/overview";

/// What a reviewer's page may call on the fleet, as `GET /api/v1/me` lists it (`METHOD
/// /route/template`, as the robot lists its own): the app shows a screen only when its route is
/// here.
pub const REVIEW_ROUTES: [&str; 7] = [
    "GET /api/v1/me",
    "GET /api/v1/transfers",
    "GET /api/v1/transfers/{id}",
    "GET /api/v1/surveys.csv",
    "GET /api/v1/reports/comfort",
    "GET /api/v1/fleet/robots",
    "GET /api/v1/fleet/overview",
];

/// The web app's routes on the fleet.
pub fn routes() -> axum::Router<FleetState> {
    axum::Router::new()
        .route(crate::web::ROUTES[0], get(crate::web::fleet_index))
        .route(crate::web::ROUTES[1], get(crate::web::file))
        .route("/api/v1/me", get(me))
        .route(OVERVIEW_PATH, get(overview))
}

/// `GET /api/v1/me`: the caller, its role and the routes it may call here.
async fn me(State(s): State<FleetState>, headers: HeaderMap) -> Result<Json<Value>, ApiError> {
    let c = caller(&s, &headers, &REVIEW_ROLES).await?;
    Ok(Json(json!({
        "id": c.id,
        "name": c.name,
        "role": c.role.name(),
        "allowed": REVIEW_ROUTES,
        "site": "fleet",
    })))
}

/// A robot's latest transfer.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LatestTransfer {
    /// Its id on the robot.
    pub id: i64,
    /// When it started, RFC 3339.
    pub started_at: String,
    /// Its outcome.
    pub outcome: String,
}

/// What was waiting to be sent when a robot last pushed (counted before that push).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Backlog {
    /// Records (outbox entries).
    pub records: i64,
    /// Telemetry rows.
    pub telemetry: i64,
    /// Pressure maps.
    pub maps: i64,
}

/// One robot on the fleet page.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RobotOverview {
    /// Robot id.
    pub robot_id: String,
    /// Its last accepted push, RFC 3339 (None: never).
    pub last_contact_at: Option<String>,
    /// Seconds since then by the fleet database's clock (so a tablet's wrong clock cannot make a
    /// silent robot look current).
    pub since_contact_s: Option<f64>,
    /// Its phase at its last push (None: never pushed, or a phase this server does not know).
    pub phase: Option<&'static str>,
    /// The transfer it was running at its last push.
    pub current_transfer: Option<i64>,
    /// What it had waiting at its last push.
    pub backlog_at_last_push: Option<Backlog>,
    /// Transfers stored.
    pub transfers: i64,
    /// Its newest transfer stored.
    pub latest_transfer: Option<LatestTransfer>,
}

/// The phase a robot status names (`phase`), or the name of its `phase_code` (`Phase::code`)
/// from a robot that sends only the number; none if it is neither.
fn phase_of(status: &Value) -> Option<&'static str> {
    if let Some(name) = status.pointer("/robot/phase").and_then(Value::as_str) {
        return Phase::ALL.iter().map(|p| p.name()).find(|n| *n == name);
    }
    let code = status.pointer("/robot/phase_code")?.as_u64()?;
    let code = usize::try_from(code).ok()?;
    Phase::ALL.get(code).map(|p| p.name())
}

/// The backlog a robot status reports, if it has one.
fn backlog_of(status: &Value) -> Option<Backlog> {
    let b = status.get("backlog")?;
    Some(Backlog {
        records: b.get("records")?.as_i64()?,
        telemetry: b.get("telemetry")?.as_i64()?,
        maps: b.get("maps")?.as_i64()?,
    })
}

/// `GET /api/v1/fleet/overview`: every robot, by id, as the fleet page shows it.
async fn overview(
    State(s): State<FleetState>,
    headers: HeaderMap,
) -> Result<Json<Value>, ApiError> {
    caller(&s, &headers, &REVIEW_ROLES).await?;
    // The latest transfer by the robot's own ids (they only grow on a robot), on the primary key.
    let rows = read("the fleet overview", || async {
        sqlx::query(
        "SELECT r.robot_id, r.status, \
         to_char(r.last_contact_at AT TIME ZONE 'UTC', 'YYYY-MM-DD\"T\"HH24:MI:SS.MS\"Z\"') AS contact, \
         EXTRACT(EPOCH FROM (now() - r.last_contact_at))::float8 AS since_contact_s, \
         (SELECT COUNT(*) FROM transfers t WHERE t.robot_id = r.robot_id) AS transfers, \
         l.local_id AS latest_id, l.started_at AS latest_started_at, l.outcome AS latest_outcome \
         FROM robots r LEFT JOIN LATERAL (SELECT local_id, started_at, outcome FROM transfers t \
         WHERE t.robot_id = r.robot_id ORDER BY local_id DESC LIMIT 1) l ON true \
         ORDER BY r.robot_id",
        )
        .fetch_all(s.store.pool())
        .await
        .map_err(StoreError::from)
    })
    .await?;
    let robots = rows
        .iter()
        .map(|r| {
            let status: Value = r.try_get("status")?;
            let latest_id: Option<i64> = r.try_get("latest_id")?;
            let latest = match latest_id {
                Some(id) => Some(LatestTransfer {
                    id,
                    started_at: r.try_get("latest_started_at")?,
                    outcome: r.try_get("latest_outcome")?,
                }),
                None => None,
            };
            Ok(RobotOverview {
                robot_id: r.try_get("robot_id")?,
                last_contact_at: r.try_get("contact")?,
                since_contact_s: r.try_get("since_contact_s")?,
                phase: phase_of(&status),
                current_transfer: status.pointer("/robot/transfer").and_then(Value::as_i64),
                backlog_at_last_push: backlog_of(&status),
                transfers: r.try_get("transfers")?,
                latest_transfer: latest,
            })
        })
        .collect::<Result<Vec<_>, sqlx::Error>>()
        .map_err(|e| store_error(StoreError::from(e)))?;
    Ok(Json(json!({ "robots": robots })))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_status_reads_as_its_phase_and_backlog_or_as_nothing() {
        let status = json!({
            "robot": {"phase_code": Phase::Lift.code(), "transfer": 7},
            "backlog": {"records": 3, "telemetry": 1200, "maps": 0},
        });
        assert_eq!(phase_of(&status), Some("lift"));
        assert_eq!(
            backlog_of(&status),
            Some(Backlog {
                records: 3,
                telemetry: 1200,
                maps: 0
            })
        );
        // A robot that never pushed, or a code this server does not know, is no phase (never
        // "idle" by default).
        assert_eq!(phase_of(&json!({})), None);
        assert_eq!(phase_of(&json!({"robot": {"phase_code": 200}})), None);
        // The name wins over the number, and a name this server does not know is no phase.
        assert_eq!(
            phase_of(&json!({"robot": {"phase": "lower", "phase_code": Phase::Lift.code()}})),
            Some("lower")
        );
        assert_eq!(phase_of(&json!({"robot": {"phase": "dancing"}})), None);
        assert_eq!(backlog_of(&json!({"backlog": {"records": 1}})), None);
    }

    #[test]
    fn the_page_is_told_only_routes_the_fleet_serves_to_a_reviewer() {
        for r in REVIEW_ROUTES {
            let (method, path) = r.split_once(' ').expect("METHOD /path");
            assert_eq!(method, "GET", "{r}");
            assert!(path.starts_with("/api/v1/"), "{r}");
            // Nothing that commands a robot, and nothing the fleet has no data for.
            assert!(!path.starts_with("/api/v1/robot/"), "{r}");
            assert!(
                !path.ends_with(".svg") && !path.contains("telemetry"),
                "{r}"
            );
        }
    }
}
