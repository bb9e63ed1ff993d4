//! The records endpoints: patients, transfers with their telemetry, surveys and the comfort
//! report. Validation lives in `crate::records`, shared with gRPC; this module reads the
//! requests and shapes the answers.

use super::error::{ApiError, ErrorBody};
use super::input::{Caller, Fields, IdPath, JsonBody, QueryParams};
use super::{BAD_INPUT, detached};
use crate::app::AppState;
use crate::db::{PatientRow, SurveyRow, TelemetryRow, TransferFilter, TransferRow};
use crate::records::{self, SURVEY_FIELDS};
use axum::Json;
use axum::extract::State;
use axum::http::{HeaderMap, HeaderValue, StatusCode, Uri, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use serde_json::Value;
use std::fmt::Write as _;
use utoipa::{IntoParams, ToSchema};

// --- patients ----------------------------------------------------------------------------------

/// A stored patient (no names: a ward code, height and weight).
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Patient {
    /// Id.
    pub id: i64,
    /// Ward code: 1–32 letters, digits, `-` or `_`.
    pub ward_code: String,
    /// Height, mm.
    pub height_mm: f64,
    /// Weight, kg.
    pub weight_kg: f64,
    /// When stored (RFC 3339).
    pub created_at: String,
    /// When last changed (RFC 3339).
    pub updated_at: String,
}

impl From<PatientRow> for Patient {
    fn from(p: PatientRow) -> Self {
        Self {
            id: p.id,
            ward_code: p.ward_code,
            height_mm: p.height_mm,
            weight_kg: p.weight_kg,
            created_at: p.created_at,
            updated_at: p.updated_at,
        }
    }
}

/// A patient to store or change: every field is required.
#[derive(Debug, Clone, ToSchema)]
pub struct PatientInput {
    /// Ward code: 1–32 letters, digits, `-` or `_` (no names).
    #[schema(example = "W3-12")]
    pub ward_code: String,
    /// Height, mm, within the robot file's patient range (the error names the limit).
    #[schema(example = 1650.0)]
    pub height_mm: f64,
    /// Weight, kg, within the robot file's patient range.
    #[schema(example = 62.0)]
    pub weight_kg: f64,
}

impl PatientInput {
    pub(super) fn read(body: &JsonBody) -> Result<Self, ApiError> {
        let f = body.fields(&["ward_code", "height_mm", "weight_kg"])?;
        Ok(Self {
            ward_code: f.string("ward_code")?.to_string(),
            height_mm: f.number("height_mm")?,
            weight_kg: f.number("weight_kg")?,
        })
    }
}

/// Patients.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct PatientList {
    /// By id.
    pub patients: Vec<Patient>,
}

/// Patient filters.
#[derive(Debug, Clone, Default, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct PatientQuery {
    /// Only this ward code's patients.
    pub ward_code: Option<String>,
}

/// Stores a patient.
#[utoipa::path(
    post,
    path = "/api/v1/patients",
    tag = "patients",
    request_body = PatientInput,
    responses(
        (status = 201, description = "Stored; `Location` names it", body = Patient),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
    )
)]
pub async fn create_patient(
    State(s): State<AppState>,
    Caller(_caller): Caller,
    body: JsonBody,
) -> Result<Response, ApiError> {
    let p = PatientInput::read(&body)?;
    let robot = s.robot.clone();
    let row = detached(async move {
        Ok(records::create_patient(&robot, &p.ward_code, p.height_mm, p.weight_kg).await?)
    })
    .await?;
    let location = format!("/api/v1/patients/{}", row.id);
    let mut response = (StatusCode::CREATED, Json(Patient::from(row))).into_response();
    if let Ok(v) = HeaderValue::from_str(&location) {
        response.headers_mut().insert(header::LOCATION, v);
    }
    Ok(response)
}

/// Lists patients by id, optionally of one ward code.
#[utoipa::path(
    get,
    path = "/api/v1/patients",
    tag = "patients",
    params(PatientQuery),
    responses(
        (status = 200, description = "Patients", body = PatientList),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
    )
)]
pub async fn list_patients(
    State(s): State<AppState>,
    Caller(_caller): Caller,
    uri: Uri,
) -> Result<Json<PatientList>, ApiError> {
    let q = QueryParams::parse(&uri, &["ward_code"])?;
    let query = PatientQuery {
        ward_code: q.string("ward_code").map(str::to_string),
    };
    let ward = query
        .ward_code
        .as_deref()
        .map(records::ward_code)
        .transpose()?;
    let rows = s
        .robot
        .db()
        .list_patients(ward.as_deref())
        .await
        .map_err(crate::robot::RobotError::from)?;
    Ok(Json(PatientList {
        patients: rows.into_iter().map(Patient::from).collect(),
    }))
}

/// One patient.
#[utoipa::path(
    get,
    path = "/api/v1/patients/{id}",
    tag = "patients",
    params(("id" = i64, Path, description = "Patient id")),
    responses(
        (status = 200, description = "The patient", body = Patient),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
        (status = 404, description = "No such patient", body = ErrorBody),
    )
)]
pub async fn get_patient(
    State(s): State<AppState>,
    Caller(_caller): Caller,
    IdPath(id): IdPath,
) -> Result<Json<Patient>, ApiError> {
    let row = s
        .robot
        .db()
        .patient(id)
        .await
        .map_err(crate::robot::RobotError::from)?;
    Ok(Json(row.into()))
}

/// Changes a patient (all fields; nothing changes when one is refused).
#[utoipa::path(
    put,
    path = "/api/v1/patients/{id}",
    tag = "patients",
    params(("id" = i64, Path, description = "Patient id")),
    request_body = PatientInput,
    responses(
        (status = 200, description = "Changed", body = Patient),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
        (status = 404, description = "No such patient", body = ErrorBody),
    )
)]
pub async fn update_patient(
    State(s): State<AppState>,
    Caller(_caller): Caller,
    IdPath(id): IdPath,
    body: JsonBody,
) -> Result<Json<Patient>, ApiError> {
    let p = PatientInput::read(&body)?;
    let robot = s.robot.clone();
    let row = detached(async move {
        Ok(records::update_patient(&robot, id, &p.ward_code, p.height_mm, p.weight_kg).await?)
    })
    .await?;
    Ok(Json(row.into()))
}

// --- transfers ---------------------------------------------------------------------------------

/// A surface of a stored transfer.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct StoredSurface {
    /// chair, wheelchair, bed, sofa or commode.
    pub kind: String,
    /// Seat height, mm.
    pub seat_mm: f64,
}

/// A transfer as listed (the same shape as `crate::records::transfer_json`).
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct TransferSummary {
    /// Id.
    pub id: i64,
    /// Patient.
    pub patient_id: i64,
    /// Source.
    pub from: StoredSurface,
    /// Destination.
    pub to: StoredSurface,
    /// Distance between the surfaces, m.
    pub distance_m: f64,
    /// Planned motion time, s.
    pub planned_duration_s: f64,
    /// in_progress, completed, aborted, held, recovered, interrupted or refused.
    pub outcome: String,
    /// When it started (RFC 3339).
    pub started_at: String,
    /// When it ended.
    pub ended_at: Option<String>,
}

impl From<&TransferRow> for TransferSummary {
    fn from(t: &TransferRow) -> Self {
        Self {
            id: t.id,
            patient_id: t.patient_id,
            from: StoredSurface {
                kind: t.from_kind.clone(),
                seat_mm: t.from_seat_mm,
            },
            to: StoredSurface {
                kind: t.to_kind.clone(),
                seat_mm: t.to_seat_mm,
            },
            distance_m: t.distance_m,
            planned_duration_s: t.planned_duration_s,
            outcome: t.outcome.clone(),
            started_at: t.started_at.clone(),
            ended_at: t.ended_at.clone(),
        }
    }
}

/// A page of transfers, newest first.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct TransferList {
    /// This page.
    pub transfers: Vec<TransferSummary>,
    /// How many match the filter in all.
    pub total: i64,
    /// Page size.
    pub limit: i64,
    /// Skipped.
    pub offset: i64,
}

/// Transfer filters and paging.
#[derive(Debug, Clone, Default, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct TransferQuery {
    /// Only this patient's.
    pub patient_id: Option<i64>,
    /// Started at or after (RFC 3339 date or time, e.g. 2026-12-01).
    pub since: Option<String>,
    /// Started before (RFC 3339).
    pub until: Option<String>,
    /// in_progress, completed, aborted, held, recovered, interrupted or refused.
    pub outcome: Option<String>,
    /// Page size, 1–500 (50).
    pub limit: Option<i64>,
    /// Transfers to skip (0).
    pub offset: Option<i64>,
}

/// Filters of the survey history and the comfort report.
#[derive(Debug, Clone, Default, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct FilterQuery {
    /// Only this patient's transfers.
    pub patient_id: Option<i64>,
    /// Transfers started at or after (RFC 3339 date or time).
    pub since: Option<String>,
    /// Transfers started before (RFC 3339).
    pub until: Option<String>,
    /// Only transfers with this outcome.
    pub outcome: Option<String>,
}

pub(super) const FILTERS: [&str; 4] = ["patient_id", "since", "until", "outcome"];

impl FilterQuery {
    /// The transfer filter of a request that takes only the filters: unknown parameters refused.
    pub(super) fn from_uri(uri: &Uri) -> Result<TransferFilter, ApiError> {
        Self::read(&QueryParams::parse(uri, &FILTERS)?)?.filter()
    }

    pub(super) fn read(q: &QueryParams) -> Result<Self, ApiError> {
        Ok(Self {
            patient_id: q.integer("patient_id")?,
            since: q.string("since").map(str::to_string),
            until: q.string("until").map(str::to_string),
            outcome: q.string("outcome").map(str::to_string),
        })
    }

    pub(super) fn filter(&self) -> Result<TransferFilter, ApiError> {
        Ok(TransferFilter {
            patient_id: self.patient_id,
            since: records::time_bound("since", self.since.as_deref())?,
            until: records::time_bound("until", self.until.as_deref())?,
            outcome: records::outcome(self.outcome.as_deref())?,
        })
    }
}

/// Lists transfers, newest first, filtered and paged.
#[utoipa::path(
    get,
    path = "/api/v1/transfers",
    tag = "transfers",
    params(TransferQuery),
    responses(
        (status = 200, description = "A page of transfers", body = TransferList),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
    )
)]
pub async fn list_transfers(
    State(s): State<AppState>,
    Caller(_caller): Caller,
    uri: Uri,
) -> Result<Json<TransferList>, ApiError> {
    let mut known = FILTERS.to_vec();
    known.extend(["limit", "offset"]);
    let q = QueryParams::parse(&uri, &known)?;
    let query = TransferQuery {
        patient_id: q.integer("patient_id")?,
        since: q.string("since").map(str::to_string),
        until: q.string("until").map(str::to_string),
        outcome: q.string("outcome").map(str::to_string),
        limit: q.integer("limit")?,
        offset: q.integer("offset")?,
    };
    let filter = FilterQuery {
        patient_id: query.patient_id,
        since: query.since.clone(),
        until: query.until.clone(),
        outcome: query.outcome.clone(),
    }
    .filter()?;
    let (limit, offset) = records::page(query.limit, query.offset)?;
    let (rows, total) = s.robot.transfers(&filter, limit, offset).await?;
    Ok(Json(TransferList {
        transfers: rows.iter().map(TransferSummary::from).collect(),
        total,
        limit,
        offset,
    }))
}

/// A stage's rod-force summary.
#[derive(Debug, Clone, Serialize, ToSchema)]
#[allow(dead_code)] // Documents what `crate::records::transfer_detail` returns.
pub struct StageSummary {
    /// approach, lift, steady_transport or lower.
    pub stage: String,
    /// Robot time the stage started, s.
    pub start_s: f64,
    /// Robot time it ended, s.
    pub end_s: f64,
    /// Largest force per rod, N.
    pub max_force_n: Vec<f64>,
    /// Smallest force per rod, N.
    pub min_force_n: Vec<f64>,
    /// Body angle range, degrees.
    pub body_angle_min_deg: f64,
    /// Body angle range, degrees.
    pub body_angle_max_deg: f64,
}

/// A survey stage's back-pressure summary.
#[derive(Debug, Clone, Serialize, ToSchema)]
#[allow(dead_code)] // Documents what `crate::records::transfer_detail` returns.
pub struct PressureSummary {
    /// starting, lifting, steady or lowering.
    pub survey_stage: String,
    /// Highest taxel, kPa.
    pub peak_kpa: f64,
    /// Lowest, kPa.
    pub min_kpa: f64,
    /// Largest variation, kPa.
    pub max_variation_kpa: f64,
    /// Mean rate of change, kPa/s.
    pub mean_rate_kpa_s: f64,
    /// Maps counted.
    pub maps: i64,
}

/// A fault of a transfer.
#[derive(Debug, Clone, Serialize, ToSchema)]
#[allow(dead_code)] // Documents what `crate::records::transfer_detail` returns.
pub struct StoredFault {
    /// rod_stall, overload, encoder_dropout, pressure_dropout, vision_lost, obstacle,
    /// emergency_stop or limit_violation.
    pub code: String,
    /// Its rod (1–4), for rod faults.
    pub rod: Option<i64>,
    /// Robot time of detection, s.
    pub robot_time_s: Option<f64>,
    /// What a nurse should know and do.
    pub advice: Option<String>,
    /// When (RFC 3339).
    pub at: String,
}

/// A phase change of a transfer.
#[derive(Debug, Clone, Serialize, ToSchema)]
#[allow(dead_code)] // Documents what `crate::records::transfer_detail` returns.
pub struct PhaseChange {
    /// The phase entered.
    pub phase: String,
    /// Robot time, s.
    pub robot_time_s: Option<f64>,
    /// When (RFC 3339).
    pub at: String,
}

/// One transfer with its stages, faults, summaries and survey.
#[derive(Debug, Clone, Serialize, ToSchema)]
#[allow(dead_code)] // Documents what `crate::records::transfer_detail` returns.
pub struct TransferDetail {
    /// The transfer.
    #[serde(flatten)]
    pub transfer: TransferSummary,
    /// Rod-force summary per stage, in order.
    pub stages: Vec<StageSummary>,
    /// Back-pressure summary per survey stage.
    pub pressure: Vec<PressureSummary>,
    /// Faults.
    pub faults: Vec<StoredFault>,
    /// Phase changes, in order.
    pub phases: Vec<PhaseChange>,
    /// Its survey, once submitted.
    pub survey: Option<Survey>,
}

/// One transfer with its stages, faults, per-stage rod-force and pressure summaries and survey.
#[utoipa::path(
    get,
    path = "/api/v1/transfers/{id}",
    tag = "transfers",
    params(("id" = i64, Path, description = "Transfer id")),
    responses(
        (status = 200, description = "The transfer", body = TransferDetail),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
        (status = 404, description = "No such transfer", body = ErrorBody),
    )
)]
pub async fn get_transfer(
    State(s): State<AppState>,
    Caller(_caller): Caller,
    IdPath(id): IdPath,
) -> Result<impl IntoResponse, ApiError> {
    let body = records::transfer_detail_json(&s.robot, id).await?;
    Ok((
        [(header::CONTENT_TYPE, "application/json")],
        body.as_bytes().to_vec(),
    ))
}

/// One stored telemetry sample (50 Hz while a transfer is active). Missing readings are null.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct TelemetryPoint {
    /// Control-loop tick.
    pub tick: i64,
    /// Robot time, s.
    pub robot_time_s: f64,
    /// Phase.
    pub phase: String,
    /// Transfer stage.
    pub stage: Option<String>,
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

fn finite(x: f64) -> Option<f64> {
    x.is_finite().then_some(x)
}

impl From<&TelemetryRow> for TelemetryPoint {
    fn from(r: &TelemetryRow) -> Self {
        Self {
            tick: r.tick,
            robot_time_s: r.robot_time_s,
            phase: r.phase.clone(),
            stage: r.stage.clone(),
            rod_lengths_m: r.rod_lengths_m.iter().copied().map(finite).collect(),
            rod_forces_n: r.rod_forces_n.iter().copied().map(finite).collect(),
            chassis_m: finite(r.axes[0]),
            slewing_deg: finite(r.axes[1]),
            slide_m: finite(r.axes[2]),
            lift_m: finite(r.axes[3]),
            body_angle_deg: finite(r.body_angle_deg),
            pressure_peak_kpa: finite(r.pressure_peak_kpa),
            pressure_mean_kpa: finite(r.pressure_mean_kpa),
        }
    }
}

/// A page of a transfer's stored telemetry.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct TelemetryRows {
    /// The transfer.
    pub transfer_id: i64,
    /// In tick order, after `after_tick` of the request.
    pub rows: Vec<TelemetryPoint>,
    /// The cursor of the next page (its `after_tick`), or null on the last page.
    pub next_after_tick: Option<i64>,
}

/// Rows of a telemetry page by default (ours: a minute of a transfer at 50 Hz).
pub const TELEMETRY_PAGE_DEFAULT: i64 = 3000;
/// Rows of a telemetry page at most (ours: about 2 MB of JSON).
pub const TELEMETRY_PAGE_MAX: i64 = 10_000;
/// Rows the CSV reads from the database at a time, so its memory stays bounded (ours).
const CSV_PAGE: i64 = 1000;

/// A telemetry page's cursor and size.
#[derive(Debug, Clone, Default, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct TelemetryQuery {
    /// Only rows after this tick (the previous page's `next_after_tick`); from the first without.
    pub after_tick: Option<i64>,
    /// Rows, 1–10000 (3000).
    pub limit: Option<i64>,
}

impl TelemetryQuery {
    fn from_uri(uri: &Uri) -> Result<Self, ApiError> {
        let q = QueryParams::parse(uri, &["after_tick", "limit"])?;
        let limit = q.integer("limit")?.unwrap_or(TELEMETRY_PAGE_DEFAULT);
        if !(1..=TELEMETRY_PAGE_MAX).contains(&limit) {
            return Err(ApiError::invalid(
                "limit",
                format!("must be 1–{TELEMETRY_PAGE_MAX}"),
            ));
        }
        Ok(Self {
            after_tick: q.integer("after_tick")?,
            limit: Some(limit),
        })
    }
}

pub(super) async fn telemetry_rows(s: &AppState, id: i64) -> Result<Vec<TelemetryRow>, ApiError> {
    let db = s.robot.db();
    db.transfer(id)
        .await
        .map_err(crate::robot::RobotError::from)?;
    Ok(db
        .telemetry(id)
        .await
        .map_err(crate::robot::RobotError::from)?)
}

/// A transfer's stored telemetry as JSON, a page at a time: `limit` rows (3000 by default) after
/// the tick `after_tick`; follow `next_after_tick` until it is null.
#[utoipa::path(
    get,
    path = "/api/v1/transfers/{id}/telemetry",
    tag = "transfers",
    params(("id" = i64, Path, description = "Transfer id"), TelemetryQuery),
    responses(
        (status = 200, description = "A page of telemetry rows", body = TelemetryRows),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
        (status = 404, description = "No such transfer", body = ErrorBody),
    )
)]
pub async fn transfer_telemetry(
    State(s): State<AppState>,
    Caller(_caller): Caller,
    IdPath(id): IdPath,
    uri: Uri,
) -> Result<Json<TelemetryRows>, ApiError> {
    let TelemetryQuery { after_tick, limit } = TelemetryQuery::from_uri(&uri)?;
    let limit = limit.unwrap_or(TELEMETRY_PAGE_DEFAULT);
    let db = s.robot.db();
    db.transfer(id)
        .await
        .map_err(crate::robot::RobotError::from)?;
    // One row more than asked says whether another page follows.
    let mut rows = db
        .telemetry_page(id, after_tick, limit + 1)
        .await
        .map_err(crate::robot::RobotError::from)?;
    let more = rows.len() as i64 > limit;
    rows.truncate(limit as usize);
    Ok(Json(TelemetryRows {
        transfer_id: id,
        next_after_tick: more.then(|| rows.last().map(|r| r.tick)).flatten(),
        rows: rows.iter().map(TelemetryPoint::from).collect(),
    }))
}

/// The telemetry CSV header.
pub const TELEMETRY_CSV_HEADER: &str = "tick,robot_time_s,phase,stage,rod1_m,rod2_m,rod3_m,rod4_m,force1_n,force2_n,force3_n,force4_n,chassis_m,slewing_deg,slide_m,lift_m,body_angle_deg,pressure_peak_kpa,pressure_mean_kpa";

fn csv_number(out: &mut String, x: f64) {
    out.push(',');
    if x.is_finite() {
        let _ = write!(out, "{x}");
    }
}

/// A CSV cell: quoted when it holds a separator, a quote or a line break, and with a leading `'`
/// when a spreadsheet would read it as a formula.
pub fn csv_text(s: &str) -> String {
    let s = if s.starts_with(['=', '+', '-', '@', '\t', '\r']) {
        format!("'{s}")
    } else {
        s.to_string()
    };
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s
    }
}

fn csv_response(body: String, name: &str) -> Response {
    let mut headers = HeaderMap::new();
    headers.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("text/csv; charset=utf-8"),
    );
    if let Ok(v) = HeaderValue::from_str(&format!("attachment; filename=\"{name}\"")) {
        headers.insert(header::CONTENT_DISPOSITION, v);
    }
    (StatusCode::OK, headers, body).into_response()
}

/// A transfer's stored telemetry as CSV, with a header line; missing readings are empty cells.
#[utoipa::path(
    get,
    path = "/api/v1/transfers/{id}/telemetry.csv",
    tag = "transfers",
    params(("id" = i64, Path, description = "Transfer id")),
    responses(
        (status = 200, description = "CSV: tick, robot_time_s, phase, stage, rod1_m…rod4_m, force1_n…force4_n, chassis_m, slewing_deg, slide_m, lift_m, body_angle_deg, pressure_peak_kpa, pressure_mean_kpa", body = String, content_type = "text/csv"),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
        (status = 404, description = "No such transfer", body = ErrorBody),
    )
)]
pub async fn transfer_telemetry_csv(
    State(s): State<AppState>,
    Caller(_caller): Caller,
    IdPath(id): IdPath,
) -> Result<Response, ApiError> {
    let db = s.robot.db().clone();
    db.transfer(id)
        .await
        .map_err(crate::robot::RobotError::from)?;
    // Streamed a page at a time: the server holds one page, however long the transfer.
    let (tx, rx) = tokio::sync::mpsc::channel::<Result<String, std::io::Error>>(2);
    tokio::spawn(async move {
        let mut out = String::with_capacity(160 * (CSV_PAGE as usize + 1));
        out.push_str(TELEMETRY_CSV_HEADER);
        out.push('\n');
        let mut after = None;
        loop {
            let rows = match db.telemetry_page(id, after, CSV_PAGE).await {
                Ok(rows) => rows,
                Err(e) => {
                    tracing::error!(error = %e, transfer = id, "streaming telemetry CSV");
                    let _ = tx
                        .send(Err(std::io::Error::other("reading telemetry failed")))
                        .await;
                    return;
                }
            };
            for r in &rows {
                csv_row(&mut out, r);
            }
            let last = rows.len() < CSV_PAGE as usize;
            after = rows.last().map(|r| r.tick).or(after);
            if tx.send(Ok(std::mem::take(&mut out))).await.is_err() || last {
                return;
            }
        }
    });
    let body = axum::body::Body::from_stream(tokio_stream::wrappers::ReceiverStream::new(rx));
    let mut response = csv_response(String::new(), &format!("transfer-{id}-telemetry.csv"));
    *response.body_mut() = body;
    Ok(response)
}

fn csv_row(out: &mut String, r: &TelemetryRow) {
    let _ = write!(
        out,
        "{},{},{},{}",
        r.tick,
        r.robot_time_s,
        csv_text(&r.phase),
        csv_text(r.stage.as_deref().unwrap_or(""))
    );
    for x in r
        .rod_lengths_m
        .iter()
        .chain(&r.rod_forces_n)
        .chain(&r.axes)
        .chain([
            &r.body_angle_deg,
            &r.pressure_peak_kpa,
            &r.pressure_mean_kpa,
        ])
    {
        csv_number(out, *x);
    }
    out.push('\n');
}

// --- surveys -----------------------------------------------------------------------------------

/// A transfer's comfort survey (the same shape as `crate::records::survey_json`).
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Survey {
    /// The transfer.
    pub transfer_id: i64,
    /// uncomfortable, acceptable, good or comfortable.
    pub starting: String,
    /// Level while lifting.
    pub lifting: String,
    /// Level in steady transport.
    pub steady: String,
    /// Level while lowering.
    pub lowering: String,
    /// The overall level.
    pub overall: String,
    /// Free text.
    pub comment: String,
    /// When (RFC 3339).
    pub submitted_at: String,
}

impl From<SurveyRow> for Survey {
    fn from(s: SurveyRow) -> Self {
        Self {
            transfer_id: s.transfer_id,
            starting: s.starting,
            lifting: s.lifting,
            steady: s.steady,
            lowering: s.lowering,
            overall: s.overall,
            comment: s.comment,
            submitted_at: s.submitted_at,
        }
    }
}

/// A nurse's survey of a finished transfer: a level for each stage and overall, each one of
/// uncomfortable, acceptable, good or comfortable.
#[derive(Debug, Clone, ToSchema)]
pub struct SurveyInput {
    /// Level while starting.
    #[schema(example = "good")]
    pub starting: String,
    /// Level while lifting.
    #[schema(example = "acceptable")]
    pub lifting: String,
    /// Level in steady transport.
    #[schema(example = "comfortable")]
    pub steady: String,
    /// Level while lowering.
    #[schema(example = "good")]
    pub lowering: String,
    /// The overall level.
    #[schema(example = "good")]
    pub overall: String,
    /// Free text, at most 2000 characters.
    pub comment: Option<String>,
}

impl SurveyInput {
    pub(super) fn read(body: &JsonBody) -> Result<Self, ApiError> {
        let mut known = SURVEY_FIELDS.to_vec();
        known.push("comment");
        let f: Fields<'_> = body.fields(&known)?;
        let level = |field: &str| f.string(field).map(str::to_string);
        Ok(Self {
            starting: level("starting")?,
            lifting: level("lifting")?,
            steady: level("steady")?,
            lowering: level("lowering")?,
            overall: level("overall")?,
            comment: f.opt_string("comment")?.map(str::to_string),
        })
    }
}

impl From<SurveyInput> for records::SurveyInput {
    fn from(s: SurveyInput) -> Self {
        // In `records::SURVEY_FIELDS` order.
        Self {
            levels: [s.starting, s.lifting, s.steady, s.lowering, s.overall],
            comment: s.comment.unwrap_or_default(),
        }
    }
}

/// Submits the survey of a finished transfer (one per transfer).
#[utoipa::path(
    post,
    path = "/api/v1/transfers/{id}/survey",
    tag = "surveys",
    params(("id" = i64, Path, description = "Transfer id")),
    request_body = SurveyInput,
    responses(
        (status = 201, description = "Stored", body = Survey),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
        (status = 404, description = "No such transfer", body = ErrorBody),
        (status = 409, description = "The transfer already has a survey, or is not finished", body = ErrorBody),
    )
)]
pub async fn submit_survey(
    State(s): State<AppState>,
    Caller(user): Caller,
    IdPath(id): IdPath,
    body: JsonBody,
) -> Result<(StatusCode, Json<Survey>), ApiError> {
    let input = records::SurveyInput::from(SurveyInput::read(&body)?);
    let robot = s.robot.clone();
    let row =
        detached(async move { Ok(records::submit_survey(&robot, user.id, id, &input).await?) })
            .await?;
    Ok((StatusCode::CREATED, Json(row.into())))
}

/// A transfer's survey.
#[utoipa::path(
    get,
    path = "/api/v1/transfers/{id}/survey",
    tag = "surveys",
    params(("id" = i64, Path, description = "Transfer id")),
    responses(
        (status = 200, description = "The survey", body = Survey),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
        (status = 404, description = "No such transfer, or no survey yet", body = ErrorBody),
    )
)]
pub async fn get_survey(
    State(s): State<AppState>,
    Caller(_caller): Caller,
    IdPath(id): IdPath,
) -> Result<Json<Survey>, ApiError> {
    let db = s.robot.db();
    db.transfer(id)
        .await
        .map_err(crate::robot::RobotError::from)?;
    match db
        .survey(id)
        .await
        .map_err(crate::robot::RobotError::from)?
    {
        Some(row) => Ok(Json(row.into())),
        None => Err(ApiError::not_found(format!(
            "transfer {id} has no survey yet"
        ))),
    }
}

/// The survey CSV header.
pub const SURVEY_CSV_HEADER: &str =
    "transfer_id,nurse_id,starting,lifting,steady,lowering,overall,comment,submitted_at";

/// The survey history over a filter, as CSV with a header line.
#[utoipa::path(
    get,
    path = "/api/v1/surveys.csv",
    tag = "surveys",
    params(FilterQuery),
    responses(
        (status = 200, description = "CSV: transfer_id, nurse_id, starting, lifting, steady, lowering, overall, comment, submitted_at", body = String, content_type = "text/csv"),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
    )
)]
pub async fn surveys_csv(
    State(s): State<AppState>,
    Caller(_caller): Caller,
    uri: Uri,
) -> Result<Response, ApiError> {
    let filter = FilterQuery::from_uri(&uri)?;
    let rows = s
        .robot
        .db()
        .surveys(&filter)
        .await
        .map_err(crate::robot::RobotError::from)?;
    let mut out = String::from(SURVEY_CSV_HEADER);
    out.push('\n');
    for r in &rows {
        let _ = writeln!(
            out,
            "{},{},{},{},{},{},{},{},{}",
            r.transfer_id,
            r.nurse_id.map(|n| n.to_string()).unwrap_or_default(),
            csv_text(&r.starting),
            csv_text(&r.lifting),
            csv_text(&r.steady),
            csv_text(&r.lowering),
            csv_text(&r.overall),
            csv_text(&r.comment),
            csv_text(&r.submitted_at),
        );
    }
    Ok(csv_response(out, "surveys.csv"))
}

/// Counts of one survey stage (or overall) per level.
#[derive(Debug, Clone, Serialize, ToSchema)]
#[allow(dead_code)] // Documents what `crate::records::comfort_report` returns.
pub struct ComfortStage {
    /// starting, lifting, steady, lowering or overall.
    pub stage: String,
    /// Answers.
    pub uncomfortable: u64,
    /// Answers.
    pub acceptable: u64,
    /// Answers.
    pub good: u64,
    /// Answers.
    pub comfortable: u64,
    /// Share of good and comfortable answers, 0–1.
    pub good_or_comfortable_share: f64,
}

/// The comfort report (the paper's Figure 16).
#[derive(Debug, Clone, Serialize, ToSchema)]
#[allow(dead_code)] // Documents what `crate::records::comfort_report` returns.
pub struct ComfortReport {
    /// Surveys counted.
    pub surveys: u64,
    /// Per stage, then overall.
    pub stages: Vec<ComfortStage>,
}

/// Counts per stage and level over a filter, with the share of good + comfortable.
#[utoipa::path(
    get,
    path = "/api/v1/reports/comfort",
    tag = "surveys",
    params(FilterQuery),
    responses(
        (status = 200, description = "The report", body = ComfortReport),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
    )
)]
pub async fn comfort_report(
    State(s): State<AppState>,
    Caller(_caller): Caller,
    uri: Uri,
) -> Result<Json<Value>, ApiError> {
    let filter = FilterQuery::from_uri(&uri)?;
    Ok(Json(records::comfort_report(&s.robot, &filter).await?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn typed_records_match_the_shared_json() {
        let t = TransferRow {
            id: 7,
            patient_id: 3,
            from_kind: "bed".into(),
            from_seat_mm: 500.0,
            to_kind: "wheelchair".into(),
            to_seat_mm: 480.0,
            distance_m: 1.2,
            planned_duration_s: 40.5,
            outcome: "aborted".into(),
            started_by: Some(1),
            started_at: "2026-12-01T08:00:00.000Z".into(),
            ended_at: None,
        };
        assert_eq!(
            serde_json::to_value(TransferSummary::from(&t)).unwrap(),
            records::transfer_json(&t)
        );
        let s = SurveyRow {
            transfer_id: 7,
            nurse_id: Some(2),
            starting: "good".into(),
            lifting: "acceptable".into(),
            steady: "comfortable".into(),
            lowering: "good".into(),
            overall: "good".into(),
            comment: "fine".into(),
            submitted_at: "2026-12-01T08:05:00.000Z".into(),
        };
        assert_eq!(
            serde_json::to_value(Survey::from(s.clone())).unwrap(),
            records::survey_json(&s)
        );
    }

    #[test]
    fn csv_cells_are_quoted_and_defused() {
        assert_eq!(csv_text("plain"), "plain");
        assert_eq!(csv_text("a,b"), "\"a,b\"");
        assert_eq!(csv_text("say \"hi\""), "\"say \"\"hi\"\"\"");
        assert_eq!(csv_text("=SUM(A1)"), "'=SUM(A1)");
        assert_eq!(csv_text("line\nbreak"), "\"line\nbreak\"");
    }
}
