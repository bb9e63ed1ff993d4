//! The REST API for the nurses' tablets and the staff's history reviews: `/api/v1` (JSON, bearer
//! tokens, the role matrix in [`rest_role_matrix`]), an OpenAPI 3.1 document generated from the
//! code at `/api/v1/openapi.json`, the unauthenticated `/healthz`, `/readyz` and `/metrics`, and
//! the operator web app at `/` and `/assets/…` (`crate::web`; no token: its API calls carry one).
//!
//! Status codes: 400 for every bad input (malformed JSON, a wrong type, a missing or unknown
//! field, an out-of-range value; the body names the field), 401 without a valid token (with
//! `WWW-Authenticate: Bearer`), 403 for a role that may not, 404 for unknown ids and routes, 409
//! when the robot or the records refuse (`refused`, `no_lease`, `infeasible`, `conflict`,
//! `not_simulated`), 429 after repeated token failures, 503 when the control loop is busy or a
//! request takes longer than 30 s, and an opaque 500 for anything else (details in the log).

mod edge;
mod error;
mod figures;
mod info;
mod input;
mod records;
mod robot;

pub use error::{ApiError, ErrorBody, ErrorDetail};
pub use figures::SVG_CONTENT_TYPE;
pub use info::{Limits, limits};
pub use input::{Query, integer as query_integer, text as query_text};
pub use records::{SURVEY_CSV_HEADER, csv_text, survey_csv_row};
pub use robot::{LEASE_HEADER, RobotState, ServerEvent, phase_code, robot_state};

/// Reads a JSON object into `T` as a request body is read (`deny_unknown_fields` types): errors
/// name the field at fault and its limit. The CLI's JSON lines use it too.
pub fn read_json<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T, ApiError> {
    input::Body::<T>::parse(bytes).map(|b| b.0)
}

/// Entry points for the fuzz targets and their regression tests (`fuzz/`): a request body or a
/// query string read by the same readers the handlers use, and then checked as the records check
/// it, without the database.
#[doc(hidden)]
pub mod fuzzing {
    use super::error::ApiError;
    use super::input::{Body, Query};
    use super::{records, robot};
    use robot_core::RobotParams;

    /// The inputs a target can read; the first byte of the input picks one.
    pub const INPUTS: usize = 5;

    /// Reads `bytes` as input `which` (mod [`INPUTS`]): a patient, a survey, a lease command or a
    /// start-transfer body with its surfaces, or the transfer filters' query string.
    pub fn request(robot: &RobotParams, which: u8, bytes: &[u8]) -> Result<(), ApiError> {
        let which = usize::from(which) % INPUTS;
        if which == INPUTS - 1 {
            let text =
                std::str::from_utf8(bytes).map_err(|_| ApiError::invalid("query", "not UTF-8"))?;
            Query::<records::FilterQuery>::parse(text)?.0.filter()?;
            return Ok(());
        }
        match which {
            0 => {
                Body::<records::PatientInput>::parse(bytes)?
                    .0
                    .check(robot)?;
            }
            1 => {
                Body::<records::SurveyInput>::parse(bytes)?;
            }
            2 => {
                Body::<robot::LeaseInput>::parse(bytes)?;
            }
            _ => {
                let Body(input) = Body::<robot::StartTransferInput>::parse(bytes)?;
                input.from.surface(robot, "from")?;
                input.to.surface(robot, "to")?;
            }
        }
        Ok(())
    }
}

use crate::app::AppState;
use crate::auth::{Operation, Role};
use axum::Router;
use axum::extract::State;
use axum::http::{Method, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde_json::{Value, json};
use std::any::Any;
use std::sync::OnceLock;
use std::time::Duration;
use utoipa::OpenApi;

/// Longest a request may take (the event stream excepted).
pub const REQUEST_TIMEOUT: Duration = Duration::from_secs(30);

/// The description of every 400 answer in the OpenAPI document.
pub(crate) const BAD_INPUT: &str = "Bad input: malformed JSON (`malformed_json`), or a wrong type, a missing or unknown field or an out-of-range value (`invalid_argument`); `field` names it and the message gives the limit. Nothing stored changes.";

/// Routes anyone may call, without a token.
pub(crate) const PUBLIC: [&str; 4] = ["/healthz", "/readyz", "/metrics", "/api/v1/openapi.json"];

use Operation::{
    Control, EmergencyStop, Kinematics, Observe, ReadRecords, StoredTelemetry, SubmitSurvey,
    WritePatients,
};

/// The authenticated REST routes, each written once: (method, route template, the operation it
/// is, the handler). From these lines come [`ROLE_MATRIX`] (the role check, `/api/v1/me` and the
/// tests read it), the router's routes and the OpenAPI document's paths. Who may do each
/// operation is the one permission table ([`Operation::roles`], shared with gRPC).
macro_rules! routes {
    ($($method:ident $path:literal $op:ident $module:ident::$handler:ident;)*) => {
        /// The REST routes: (method, route template, the operation it is).
        const ROLE_MATRIX: &[(&str, &str, Operation)] = &[$((stringify!($method), $path, $op)),*];

        /// The routes of [`ROLE_MATRIX`] on `router`.
        fn matrix_routes(router: Router<AppState>) -> Router<AppState> {
            use axum::routing::{MethodFilter, on};
            router$(.route($path, on(MethodFilter::$method, $module::$handler)))*
        }

        /// The document of the routes of [`ROLE_MATRIX`].
        #[derive(OpenApi)]
        #[openapi(paths($($module::$handler),*))]
        struct MatrixDoc;
    };
}

routes! {
    POST "/api/v1/patients" WritePatients records::create_patient;
    GET "/api/v1/patients" ReadRecords records::list_patients;
    GET "/api/v1/patients/{id}" ReadRecords records::get_patient;
    PUT "/api/v1/patients/{id}" WritePatients records::update_patient;
    GET "/api/v1/transfers" ReadRecords records::list_transfers;
    GET "/api/v1/transfers/{id}" ReadRecords records::get_transfer;
    GET "/api/v1/transfers/{id}/telemetry" StoredTelemetry records::transfer_telemetry;
    GET "/api/v1/transfers/{id}/forces.svg" StoredTelemetry figures::forces_svg;
    GET "/api/v1/transfers/{id}/pressure.svg" ReadRecords figures::pressure_svg;
    GET "/api/v1/transfers/{id}/telemetry.csv" StoredTelemetry records::transfer_telemetry_csv;
    POST "/api/v1/transfers/{id}/survey" SubmitSurvey records::submit_survey;
    GET "/api/v1/transfers/{id}/survey" ReadRecords records::get_survey;
    GET "/api/v1/surveys.csv" ReadRecords records::surveys_csv;
    GET "/api/v1/reports/comfort" ReadRecords records::comfort_report;
    GET "/api/v1/reports/comfort.svg" ReadRecords figures::comfort_svg;
    GET "/api/v1/me" Observe info::me;
    GET "/api/v1/robot/limits" Observe info::robot_limits;
    GET "/api/v1/robot/state" Observe robot::state;
    GET "/api/v1/robot/events" Observe robot::events;
    POST "/api/v1/robot/plan" Kinematics robot::plan;
    POST "/api/v1/robot/emergency-stop" EmergencyStop robot::emergency_stop;
    POST "/api/v1/robot/lease" Control robot::acquire_lease;
    DELETE "/api/v1/robot/lease" Control robot::release_lease;
    POST "/api/v1/robot/heartbeat" Control robot::heartbeat;
    POST "/api/v1/robot/transfers" Control robot::start_transfer;
    POST "/api/v1/robot/confirm-sling" Control robot::confirm_sling;
    POST "/api/v1/robot/pause" Control robot::pause;
    POST "/api/v1/robot/resume" Control robot::resume;
    POST "/api/v1/robot/abort" Control robot::abort;
    POST "/api/v1/robot/release-emergency-stop" Control robot::release_emergency_stop;
    POST "/api/v1/robot/lower-onto" Control robot::lower_onto;
    POST "/api/v1/robot/recover" Control robot::recover;
}

/// The REST role matrix: every authenticated route as (method, route template, allowed roles).
pub fn rest_role_matrix() -> Vec<(&'static str, &'static str, Vec<Role>)> {
    ROLE_MATRIX
        .iter()
        .map(|(m, p, op)| (*m, *p, op.roles().to_vec()))
        .collect()
}

/// The REST router.
pub fn router(state: AppState) -> Router {
    use axum::routing::get;
    matrix_routes(Router::new())
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .route("/api/v1/openapi.json", get(openapi))
        .route(crate::web::ROUTES[0], get(crate::web::index))
        .route(crate::web::ROUTES[1], get(crate::web::file))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        // The role check, the deadline, the panic catch, the API headers, the counter and the
        // request's debug log line.
        .layer(edge::layer(state.clone()))
        .with_state(state)
}

/// Runs a piece of a request on its own task, so that a client going away (or the deadline)
/// cannot cancel a command or a record half-way.
pub(crate) async fn detached<T: Send + 'static>(
    f: impl Future<Output = Result<T, ApiError>> + Send + 'static,
) -> Result<T, ApiError> {
    tokio::spawn(f)
        .await
        .map_err(|e| ApiError::internal(format!("a request task failed: {e}")))?
}

fn panic_response(err: Box<dyn Any + Send + 'static>) -> Response {
    let what = err
        .downcast_ref::<String>()
        .map(String::as_str)
        .or_else(|| err.downcast_ref::<&str>().copied())
        .unwrap_or("(no message)");
    ApiError::internal(format!("a request handler panicked: {what}")).into_response()
}

async fn not_found(method: Method, uri: axum::http::Uri) -> ApiError {
    let path: String = uri.path().chars().take(200).collect();
    ApiError::not_found(format!(
        "no route {method} {path}; the routes are listed in /api/v1/openapi.json"
    ))
}

async fn method_not_allowed(method: Method, uri: axum::http::Uri) -> ApiError {
    let path: String = uri.path().chars().take(200).collect();
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        format!("{method} is not allowed on {path}; see /api/v1/openapi.json"),
    )
}

// --- health, readiness, metrics, the document --------------------------------------------------

/// The process runs.
#[utoipa::path(
    get,
    path = "/healthz",
    tag = "operations",
    responses((status = 200, description = "`ok`", body = String, content_type = "text/plain"))
)]
async fn healthz() -> &'static str {
    "ok"
}

/// The database answers and the control loop ticks.
#[utoipa::path(
    get,
    path = "/readyz",
    tag = "operations",
    responses(
        (status = 200, description = "`ready`", body = String, content_type = "text/plain"),
        (status = 503, description = "Not ready (`not_ready`), saying what is not", body = ErrorBody),
    )
)]
async fn readyz(State(state): State<AppState>) -> Response {
    let db =
        tokio::time::timeout(Duration::from_secs(2), state.robot.db().active_user_count()).await;
    let ticks = || {
        state
            .robot
            .counters()
            .ticks
            .load(std::sync::atomic::Ordering::Relaxed)
    };
    let before = ticks();
    tokio::time::sleep(Duration::from_millis(25)).await;
    let ticking = ticks() > before;
    let not_ready =
        |m: &str| ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "not_ready", m).into_response();
    if let Some(fault) = state.robot.storage_fault() {
        return not_ready(&format!(
            "storage fault: the records cannot be written ({}); {} safety records held since {}; no new motion until they can",
            fault.error, fault.held, fault.since
        ));
    }
    match db {
        Ok(Ok(_)) if ticking => "ready".into_response(),
        Ok(Ok(_)) => not_ready("the control loop is not ticking"),
        Ok(Err(e)) => {
            tracing::error!(error = %e, "readiness: the database failed");
            not_ready("the database does not answer")
        }
        Err(_) => not_ready("the database does not answer"),
    }
}

/// Prometheus metrics: tick lateness, deadline misses, telemetry drops, requests.
#[utoipa::path(
    get,
    path = "/metrics",
    tag = "operations",
    responses((status = 200, description = "Prometheus text format", body = String, content_type = "text/plain"))
)]
async fn metrics(State(state): State<AppState>) -> Response {
    let mut body = state.metrics.render(
        &state.robot.counters().stats(),
        state.started.elapsed().as_secs_f64(),
    );
    body.push_str(&state.fleet_sync.metrics());
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        body,
    )
        .into_response()
}

/// This document.
#[utoipa::path(
    get,
    path = "/api/v1/openapi.json",
    tag = "operations",
    responses((status = 200, description = "The OpenAPI 3.1 document", body = Object))
)]
async fn openapi() -> Response {
    static DOC: OnceLock<String> = OnceLock::new();
    let doc = DOC.get_or_init(|| openapi_document().to_string());
    ([(header::CONTENT_TYPE, "application/json")], doc.as_str()).into_response()
}

#[derive(OpenApi)]
#[openapi(
    info(
        title = "nursebot REST API",
        description = "The on-board server of the patient-transfer nursing robot: patients, transfers, surveys, the comfort report, and the robot's state and commands for the tablet.\n\nEvery `/api/v1` route but this document needs `Authorization: Bearer <token>`. Status codes: 400 for bad input (the body names the field), 401 without a valid token, 403 for a role that may not, 404 for unknown ids, 409 when the robot or the records refuse, 429 after repeated token failures, 503 when the control loop is busy. Errors are `{\"error\": {\"code\", \"message\", \"field\"?}}`."
    ),
    paths(
        healthz,
        readyz,
        metrics,
        openapi,
    ),
    components(schemas(ErrorBody, ErrorDetail, robot::LiveSample, robot::LiveMap, RobotState)),
    tags(
        (name = "patients", description = "Patients, by ward code (no names)"),
        (name = "transfers", description = "Stored transfers and their telemetry"),
        (name = "surveys", description = "Comfort surveys and the comfort report"),
        (name = "robot", description = "The robot's state and commands, for the tablet"),
        (name = "operations", description = "Health, readiness, metrics and this document"),
    )
)]
struct ApiDoc;

/// The OpenAPI document, with each operation's roles, security and auth errors from the matrix.
pub fn openapi_document() -> Value {
    let mut doc = serde_json::to_value(ApiDoc::openapi().merge_from(MatrixDoc::openapi()))
        .unwrap_or_else(|e| {
        tracing::error!(error = %e, "serialising the OpenAPI document");
        json!({"openapi": "3.1.0", "info": {"title": "nursebot REST API", "version": env!("CARGO_PKG_VERSION")}, "paths": {}})
    });
    let error = |description: &str| {
        json!({
            "description": description,
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}}
        })
    };
    for (method, path, op) in ROLE_MATRIX {
        let roles = op.roles();
        let Some(op) = doc
            .pointer_mut(&format!(
                "/paths/{}/{}",
                path.replace('~', "~0").replace('/', "~1"),
                method.to_ascii_lowercase()
            ))
            .and_then(Value::as_object_mut)
        else {
            continue;
        };
        let names: Vec<&str> = roles.iter().map(|r| r.name()).collect();
        let note = format!("Roles: {}.", names.join(", "));
        let description = match op.get("description").and_then(Value::as_str) {
            Some(d) if !d.is_empty() => format!("{d}\n\n{note}"),
            _ => note,
        };
        op.insert("description".into(), Value::String(description));
        op.insert("security".into(), json!([{"bearer": []}]));
        op.insert("x-roles".into(), json!(names));
        if let Some(responses) = op.get_mut("responses").and_then(Value::as_object_mut) {
            responses.insert(
                "401".into(),
                error("No valid bearer token (`unauthenticated`); `WWW-Authenticate: Bearer`"),
            );
            responses.insert(
                "403".into(),
                error(&format!(
                    "The token's role may not do this (`forbidden`); it needs one of: {}",
                    names.join(", ")
                )),
            );
            responses.insert(
                "429".into(),
                error("Too many failed token checks from this client (`rate_limited`); `Retry-After` says when to try again"),
            );
        }
    }
    for path in PUBLIC {
        if let Some(op) = doc
            .pointer_mut(&format!("/paths/{}/get", path.replace('/', "~1")))
            .and_then(Value::as_object_mut)
        {
            op.insert("security".into(), json!([]));
        }
    }
    if let Some(root) = doc.as_object_mut() {
        let components = root.entry("components").or_insert_with(|| json!({}));
        if let Some(c) = components.as_object_mut() {
            c.insert(
                "securitySchemes".into(),
                json!({"bearer": {"type": "http", "scheme": "bearer", "description": "A token from `nursebot token create` (printed once)"}}),
            );
        }
    }
    doc
}

#[cfg(test)]
mod tests {
    use super::edge::operation;
    use super::*;
    use std::collections::BTreeSet;

    #[test]
    fn the_document_and_the_role_matrix_list_the_same_routes() {
        let doc = openapi_document();
        assert_eq!(doc["openapi"], "3.1.0");
        let mut documented = BTreeSet::new();
        for (path, item) in doc["paths"].as_object().unwrap() {
            for method in item.as_object().unwrap().keys() {
                documented.insert((method.to_ascii_uppercase(), path.clone()));
            }
        }
        let mut listed: BTreeSet<(String, String)> = ROLE_MATRIX
            .iter()
            .map(|(m, p, _)| (m.to_string(), p.to_string()))
            .collect();
        assert_eq!(listed.len(), ROLE_MATRIX.len(), "a route listed twice");
        for p in PUBLIC {
            listed.insert(("GET".into(), p.into()));
        }
        assert_eq!(documented, listed);
        let op = &doc["paths"]["/api/v1/patients"]["post"];
        assert_eq!(op["security"], json!([{"bearer": []}]));
        assert!(op["description"].as_str().unwrap().contains("nurse, admin"));
        assert!(op["responses"]["403"].is_object());
        assert!(doc["components"]["schemas"]["ErrorBody"].is_object());
    }

    #[test]
    fn the_figures_have_the_roles_of_their_records_and_anyone_may_ask_who_they_are() {
        let roles = |m: &str, p: &str| {
            operation(&Method::from_bytes(m.as_bytes()).unwrap(), p).map(Operation::roles)
        };
        assert_eq!(
            roles("GET", "/api/v1/transfers/{id}/forces.svg"),
            roles("GET", "/api/v1/transfers/{id}/telemetry")
        );
        assert_eq!(
            roles("GET", "/api/v1/transfers/{id}/pressure.svg"),
            roles("GET", "/api/v1/transfers/{id}")
        );
        assert_eq!(
            roles("GET", "/api/v1/reports/comfort.svg"),
            roles("GET", "/api/v1/reports/comfort")
        );
        assert_eq!(roles("GET", "/api/v1/me"), Some(&Role::ALL[..]));
        assert_eq!(roles("GET", "/api/v1/robot/limits"), Some(&Role::ALL[..]));
        // The web app's routes are public and outside the matrix.
        for route in crate::web::ROUTES {
            assert!(ROLE_MATRIX.iter().all(|(_, p, _)| *p != route), "{route}");
        }
    }

    #[test]
    fn the_matrix_answers_head_as_get() {
        assert_eq!(
            operation(&Method::HEAD, "/api/v1/robot/state"),
            Some(Observe)
        );
        assert_eq!(operation(&Method::PATCH, "/api/v1/patients"), None);
        assert_eq!(
            operation(&Method::POST, "/api/v1/transfers/{id}/survey").map(Operation::roles),
            Some(&[Role::Nurse][..])
        );
    }
}
