//! `nursebot fleet serve`: the fleet's HTTP API over PostgreSQL. Robots push batches
//! ([`super::wire`]) with a robot token; staff read the review API (the robot's routes and filters
//! plus `robot`) with a reviewer or admin token. The server keeps nothing of its own between
//! requests (tokens, positions and records are all in PostgreSQL), so several can run behind a
//! load balancer on one database.

use super::store::{FleetCaller, FleetRole, FleetStore, StoreError};
use super::wire::{self, Ack, Batch};
use crate::records;
use crate::records::Outcome;
use crate::rest::{ApiError, Query, query_integer, query_text};
use axum::Json;
use axum::extract::{DefaultBodyLimit, Path, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use serde::Deserialize;
use serde_json::{Value, json};

/// What the handlers share: the store only.
#[derive(Clone)]
pub struct FleetState {
    /// The store.
    pub store: FleetStore,
}

/// The fleet's routes.
pub fn router(state: FleetState) -> axum::Router {
    axum::Router::new()
        .route(wire::PUSH_PATH, post(push))
        .route(wire::POSITION_PATH, get(position))
        .route("/api/v1/transfers", get(list_transfers))
        .route("/api/v1/transfers/{id}", get(transfer_detail))
        .route("/api/v1/surveys.csv", get(surveys_csv))
        .route("/api/v1/reports/comfort", get(comfort_report))
        .route("/api/v1/fleet/robots", get(robots))
        .route("/healthz", get(|| async { "ok" }))
        .merge(super::web::routes())
        .layer(DefaultBodyLimit::max(wire::MAX_BATCH_BYTES))
        .with_state(state)
}

pub(super) fn store_error(e: StoreError) -> ApiError {
    match e {
        StoreError::Refused(m) => ApiError::invalid("body", m),
        StoreError::OutOfOrder { reason, .. } => {
            ApiError::new(StatusCode::CONFLICT, "conflict", reason)
        }
        StoreError::NoToken(id) => ApiError::not_found(format!("no active fleet token {id}")),
        e if e.is_unavailable() => {
            tracing::warn!(error = %e, "fleet: the database is unreachable");
            ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "unavailable",
                "the fleet database cannot be reached just now; try again",
            )
        }
        e => ApiError::internal(e.to_string()),
    }
}

/// Runs a read, and once more if PostgreSQL cut its session ([`StoreError::is_unavailable`]):
/// a restart or failover closes every pooled connection at once, and the pool opens new ones,
/// so a reviewer's page (or a token check) should not fail for it. Only reads are run twice; a
/// push that fails is the robot's to send again.
pub(super) async fn read<T, Fut>(what: &str, run: impl Fn() -> Fut) -> Result<T, ApiError>
where
    Fut: std::future::Future<Output = Result<T, StoreError>>,
{
    match run().await {
        Err(e) if e.is_unavailable() => {
            tracing::info!(error = %e, "fleet: {what} lost its database session; trying once more");
            run().await.map_err(store_error)
        }
        done => done.map_err(store_error),
    }
}

/// The caller of a request, or 401; and 403 unless its role is one of `roles`.
pub(super) async fn caller(
    state: &FleetState,
    headers: &HeaderMap,
    roles: &[FleetRole],
) -> Result<FleetCaller, ApiError> {
    let unauthenticated = || {
        ApiError::new(
            StatusCode::UNAUTHORIZED,
            "unauthenticated",
            "a valid fleet token is needed: Authorization: Bearer <token>",
        )
    };
    let token = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .ok_or_else(unauthenticated)?;
    let Some(c) = read("a token check", || state.store.caller(token.trim())).await? else {
        tracing::warn!("fleet: refused a request with an unknown or revoked token");
        return Err(unauthenticated());
    };
    if !roles.contains(&c.role) {
        tracing::warn!(token = c.id, role = c.role.name(), "fleet: role refused");
        return Err(ApiError::new(
            StatusCode::FORBIDDEN,
            "forbidden",
            format!("a {} token may not do this", c.role.name()),
        ));
    }
    Ok(c)
}

async fn push(
    State(s): State<FleetState>,
    headers: HeaderMap,
    body: axum::body::Bytes,
) -> Response {
    match push_inner(&s, &headers, &body).await {
        Ok(ack) => Json(ack).into_response(),
        Err(r) => r,
    }
}

async fn push_inner(s: &FleetState, headers: &HeaderMap, body: &[u8]) -> Result<Ack, Response> {
    let c = caller(s, headers, &[FleetRole::Robot])
        .await
        .map_err(IntoResponse::into_response)?;
    let own = c.robot_id.clone().unwrap_or_default();
    let batch: Batch = serde_json::from_slice(body).map_err(|e| {
        tracing::warn!(robot = %own, error = %e, "fleet: refused a malformed batch");
        ApiError::malformed(format!("the batch is not valid: {e}")).into_response()
    })?;
    if batch.robot_id != own {
        tracing::warn!(robot = %own, claimed = %crate::logsafe::escaped(&batch.robot_id), "fleet: refused a batch for another robot");
        return Err(ApiError::new(
            StatusCode::FORBIDDEN,
            "forbidden",
            format!("robot_id: this token pushes only for robot `{own}`"),
        )
        .into_response());
    }
    match s.store.ingest(&batch).await {
        Ok(ack) => Ok(ack),
        Err(StoreError::OutOfOrder { reason, positions }) => {
            tracing::warn!(robot = %own, %reason, "fleet: refused an out-of-order batch");
            Err((
                StatusCode::CONFLICT,
                Json(Ack {
                    positions,
                    error: Some(reason),
                }),
            )
                .into_response())
        }
        Err(e) => {
            tracing::warn!(robot = %own, error = %e, "fleet: refused a batch");
            Err(store_error(e).into_response())
        }
    }
}

async fn position(State(s): State<FleetState>, headers: HeaderMap) -> Result<Json<Ack>, ApiError> {
    let c = caller(&s, &headers, &[FleetRole::Robot]).await?;
    let positions = s
        .store
        .positions(&c.robot_id.unwrap_or_default())
        .await
        .map_err(store_error)?;
    Ok(Json(Ack {
        positions,
        error: None,
    }))
}

pub(super) const REVIEW_ROLES: [FleetRole; 2] = [FleetRole::Reviewer, FleetRole::Admin];

/// Refuses a `robot` parameter that is no robot id, naming the rule.
fn check_robot(r: &str) -> Result<(), ApiError> {
    if wire::valid_robot_id(r) {
        return Ok(());
    }
    Err(ApiError::invalid(
        "robot",
        format!(
            "robot must be 1–{} characters of A–Z a–z 0–9 . _ -",
            wire::MAX_ROBOT_ID_LEN
        ),
    ))
}

/// The fleet's review query: the robot's filters and paging plus `robot`, read as the robot
/// reads its own (`rest::Query`: an unknown or repeated parameter, or a bad value, is refused
/// naming it).
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct FleetQuery {
    #[serde(default, deserialize_with = "query_text")]
    robot: Option<String>,
    #[serde(default, deserialize_with = "query_integer")]
    patient_id: Option<i64>,
    #[serde(default, deserialize_with = "query_text")]
    since: Option<String>,
    #[serde(default, deserialize_with = "query_text")]
    until: Option<String>,
    #[serde(default, deserialize_with = "query_text")]
    outcome: Option<Outcome>,
    #[serde(default, deserialize_with = "query_integer")]
    limit: Option<i64>,
    #[serde(default, deserialize_with = "query_integer")]
    offset: Option<i64>,
}

impl FleetQuery {
    /// The robot's filter (its time bounds read by the robot's own rules) and the robot.
    fn filter(&self) -> Result<(crate::db::TransferFilter, Option<String>), ApiError> {
        if let Some(r) = &self.robot {
            check_robot(r)?;
        }
        let (since, until) = (self.since.as_deref(), self.until.as_deref());
        // The store takes the robot apart (checked above).
        let filter = crate::db::TransferFilter::new(self.patient_id, since, until, self.outcome)?;
        Ok((filter, self.robot.clone()))
    }

    /// The filter of a route that does not page: `limit` and `offset` are refused there, as on
    /// the robot.
    fn unpaged_filter(&self) -> Result<(crate::db::TransferFilter, Option<String>), ApiError> {
        for (name, given) in [("limit", self.limit), ("offset", self.offset)] {
            if given.is_some() {
                return Err(ApiError::invalid(
                    name,
                    "this route does not page; expected robot, patient_id, since, until or outcome",
                ));
            }
        }
        self.filter()
    }
}

/// A transfer's robot: transfer ids are each robot's own.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RobotQuery {
    #[serde(default, deserialize_with = "query_text")]
    robot: Option<String>,
}

async fn list_transfers(
    State(s): State<FleetState>,
    headers: HeaderMap,
    Query(q): Query<FleetQuery>,
) -> Result<Json<Value>, ApiError> {
    caller(&s, &headers, &REVIEW_ROLES).await?;
    let (f, robot) = q.filter()?;
    let page = records::page(q.limit, q.offset)?;
    let (limit, offset) = (page.limit, page.offset);
    let (rows, total) = read("the history", || {
        s.store.list_transfers(&f, robot.as_deref(), limit, offset)
    })
    .await?;
    let transfers: Vec<Value> = rows
        .iter()
        .map(|t| {
            let mut v = json!(crate::records::TransferSummary::from(&t.row));
            v["robot"] = json!(t.robot_id);
            v
        })
        .collect();
    Ok(Json(json!({
        "transfers": transfers, "total": total, "limit": limit, "offset": offset
    })))
}

/// One robot's transfer as the robot details it, plus `robot`. Transfer ids are the robot's
/// own, so the robot is required (`?robot=ID`).
async fn transfer_detail(
    State(s): State<FleetState>,
    headers: HeaderMap,
    Path(raw_id): Path<String>,
    Query(q): Query<RobotQuery>,
) -> Result<Json<Value>, ApiError> {
    caller(&s, &headers, &REVIEW_ROLES).await?;
    let id: i64 = raw_id
        .parse()
        .map_err(|_| ApiError::invalid("id", "must be an integer id"))?;
    let robot = q.robot.as_deref().ok_or_else(|| {
        ApiError::invalid(
            "robot",
            "robot is required: transfer ids are each robot's own (?robot=ID)",
        )
    })?;
    check_robot(robot)?;
    let detail = read("a transfer", || s.store.transfer_detail(robot, id))
        .await?
        .ok_or_else(|| ApiError::not_found(format!("robot `{robot}` has no transfer {id}")))?;
    let mut v = json!(detail);
    v["robot"] = json!(robot);
    Ok(Json(v))
}

async fn surveys_csv(
    State(s): State<FleetState>,
    headers: HeaderMap,
    Query(q): Query<FleetQuery>,
) -> Result<Response, ApiError> {
    caller(&s, &headers, &REVIEW_ROLES).await?;
    let (f, robot) = q.unpaged_filter()?;
    let rows = read("the surveys", || s.store.surveys(&f, robot.as_deref())).await?;
    // The robot's columns, after the robot's id.
    let mut out = format!("robot,{}\n", crate::rest::SURVEY_CSV_HEADER);
    for s in &rows {
        out.push_str(&crate::rest::csv_text(&s.robot_id));
        out.push(',');
        crate::rest::survey_csv_row(&mut out, &s.row);
    }
    Ok(([(header::CONTENT_TYPE, "text/csv; charset=utf-8")], out).into_response())
}

async fn comfort_report(
    State(s): State<FleetState>,
    headers: HeaderMap,
    Query(q): Query<FleetQuery>,
) -> Result<Json<Value>, ApiError> {
    caller(&s, &headers, &REVIEW_ROLES).await?;
    let (f, robot) = q.unpaged_filter()?;
    let report = read("the comfort report", || {
        s.store.comfort_report(&f, robot.as_deref())
    })
    .await?;
    Ok(Json(json!(report)))
}

async fn robots(State(s): State<FleetState>, headers: HeaderMap) -> Result<Json<Value>, ApiError> {
    caller(&s, &headers, &REVIEW_ROLES).await?;
    let robots = read("the fleet page", || s.store.robots()).await?;
    Ok(Json(json!({ "robots": robots })))
}
