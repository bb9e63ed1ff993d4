//! The records endpoints: patients, transfers with their telemetry, surveys and the comfort
//! report. Validation lives in `crate::records`, shared with gRPC; this module reads the
//! requests and shapes the answers.

use super::error::{ApiError, ErrorBody};
use super::input::{Body, Caller, IdPath, Query, integer, text};
use super::robot::Readings;
use super::{BAD_INPUT, detached};
use crate::app::AppState;
use crate::db::TelemetryRow;
use crate::records::{
    self, ComfortLevel, ComfortReport, Outcome, PatientRow, SurveyRow, TransferDetail,
    TransferFilter, TransferSummary, WardCode,
};
use axum::Json;
use axum::extract::State;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use utoipa::{IntoParams, ToSchema};

// --- patients ----------------------------------------------------------------------------------

/// A patient to store or change: every field is required.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PatientInput {
    /// Ward code: 1–32 letters, digits, `-` or `_` (no names).
    pub ward_code: WardCode,
    /// Height, mm, within the robot file's patient range (the error names the limit).
    #[schema(example = 1650.0)]
    pub height_mm: f64,
    /// Weight, kg, within the robot file's patient range.
    #[schema(example = 62.0)]
    pub weight_kg: f64,
}

impl PatientInput {
    /// The patient, checked against the robot file's range.
    pub(super) fn check(
        self,
        robot: &robot_core::RobotParams,
    ) -> Result<records::NewPatient, ApiError> {
        Ok(records::new_patient(
            robot,
            self.ward_code,
            self.height_mm,
            self.weight_kg,
        )?)
    }
}

/// Patients.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct PatientList {
    /// By id.
    pub patients: Vec<PatientRow>,
}

/// Patient filters.
#[derive(Debug, Clone, Default, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct PatientQuery {
    /// Only this ward code's patients.
    #[serde(default, deserialize_with = "text")]
    #[param(value_type = Option<String>)]
    pub ward_code: Option<WardCode>,
}

/// Stores a patient.
#[utoipa::path(
    post,
    path = "/api/v1/patients",
    tag = "patients",
    request_body = PatientInput,
    responses(
        (status = 201, description = "Stored; `Location` names it", body = PatientRow),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
    )
)]
pub async fn create_patient(
    State(s): State<AppState>,
    Caller(_caller): Caller,
    Body(p): Body<PatientInput>,
) -> Result<Response, ApiError> {
    let p = p.check(s.robot.params())?;
    let store = s.records.clone();
    let row = detached(async move { Ok(store.create_patient(&p).await?) }).await?;
    let location = format!("/api/v1/patients/{}", row.id);
    let mut response = (StatusCode::CREATED, Json(row)).into_response();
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
    Query(query): Query<PatientQuery>,
) -> Result<Json<PatientList>, ApiError> {
    let patients = s.records.patients(query.ward_code.as_ref()).await?;
    Ok(Json(PatientList { patients }))
}

/// One patient.
#[utoipa::path(
    get,
    path = "/api/v1/patients/{id}",
    tag = "patients",
    params(("id" = i64, Path, description = "Patient id")),
    responses(
        (status = 200, description = "The patient", body = PatientRow),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
        (status = 404, description = "No such patient", body = ErrorBody),
    )
)]
pub async fn get_patient(
    State(s): State<AppState>,
    Caller(_caller): Caller,
    IdPath(id): IdPath,
) -> Result<Json<PatientRow>, ApiError> {
    Ok(Json(s.records.patient(id).await?))
}

/// Changes a patient (all fields; nothing changes when one is refused).
#[utoipa::path(
    put,
    path = "/api/v1/patients/{id}",
    tag = "patients",
    params(("id" = i64, Path, description = "Patient id")),
    request_body = PatientInput,
    responses(
        (status = 200, description = "Changed", body = PatientRow),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
        (status = 404, description = "No such patient", body = ErrorBody),
    )
)]
pub async fn update_patient(
    State(s): State<AppState>,
    Caller(_caller): Caller,
    IdPath(id): IdPath,
    Body(p): Body<PatientInput>,
) -> Result<Json<PatientRow>, ApiError> {
    let p = p.check(s.robot.params())?;
    let store = s.records.clone();
    Ok(Json(
        detached(async move { Ok(store.update_patient(id, &p).await?) }).await?,
    ))
}

// --- transfers ---------------------------------------------------------------------------------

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
#[derive(Debug, Clone, Default, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct TransferQuery {
    /// Only this patient's.
    #[serde(default, deserialize_with = "integer")]
    pub patient_id: Option<i64>,
    /// Started at or after (RFC 3339 date or time, e.g. 2026-12-01).
    #[serde(default, deserialize_with = "text")]
    pub since: Option<String>,
    /// Started before (RFC 3339).
    #[serde(default, deserialize_with = "text")]
    pub until: Option<String>,
    /// Only this outcome.
    #[serde(default, deserialize_with = "text")]
    pub outcome: Option<Outcome>,
    /// Page size, 1–500 (50).
    #[serde(default, deserialize_with = "integer")]
    pub limit: Option<i64>,
    /// Transfers to skip (0).
    #[serde(default, deserialize_with = "integer")]
    pub offset: Option<i64>,
}

/// Filters of the survey history and the comfort report.
#[derive(Debug, Clone, Default, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct FilterQuery {
    /// Only this patient's transfers.
    #[serde(default, deserialize_with = "integer")]
    pub patient_id: Option<i64>,
    /// Transfers started at or after (RFC 3339 date or time).
    #[serde(default, deserialize_with = "text")]
    pub since: Option<String>,
    /// Transfers started before (RFC 3339).
    #[serde(default, deserialize_with = "text")]
    pub until: Option<String>,
    /// Only transfers with this outcome.
    #[serde(default, deserialize_with = "text")]
    pub outcome: Option<Outcome>,
}

impl FilterQuery {
    /// The filter, its time bounds read as instants.
    pub(super) fn filter(self) -> Result<TransferFilter, ApiError> {
        let (since, until) = (self.since.as_deref(), self.until.as_deref());
        Ok(TransferFilter::new(
            self.patient_id,
            since,
            until,
            self.outcome,
        )?)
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
    Query(query): Query<TransferQuery>,
) -> Result<Json<TransferList>, ApiError> {
    let (since, until) = (query.since.as_deref(), query.until.as_deref());
    let filter = TransferFilter::new(query.patient_id, since, until, query.outcome)?;
    let page = records::page(query.limit, query.offset)?;
    let (rows, total) = s.records.transfers(&filter, page).await?;
    Ok(Json(TransferList {
        transfers: rows.iter().map(TransferSummary::from).collect(),
        total,
        limit: page.limit,
        offset: page.offset,
    }))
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
    Ok(([(header::CONTENT_TYPE, "application/json")], body))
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
    /// The measured readings.
    #[serde(flatten)]
    pub readings: Readings,
}

impl From<&TelemetryRow> for TelemetryPoint {
    fn from(r: &TelemetryRow) -> Self {
        Self {
            tick: r.tick,
            robot_time_s: r.robot_time_s,
            phase: r.phase.clone(),
            stage: r.stage.clone(),
            readings: Readings::new(
                &r.rod_lengths_m,
                &r.rod_forces_n,
                r.axes,
                [r.body_angle_deg, r.pressure_peak_kpa, r.pressure_mean_kpa],
            ),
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
#[derive(Debug, Clone, Default, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct TelemetryQuery {
    /// Only rows after this tick (the previous page's `next_after_tick`); from the first without.
    #[serde(default, deserialize_with = "integer")]
    pub after_tick: Option<i64>,
    /// Rows, 1–10000 (3000).
    #[serde(default, deserialize_with = "integer")]
    pub limit: Option<i64>,
}

pub(super) async fn telemetry_rows(s: &AppState, id: i64) -> Result<Vec<TelemetryRow>, ApiError> {
    s.records.transfer(id).await?;
    Ok(s.records.telemetry_page(id, None, i64::MAX).await?)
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
    Query(TelemetryQuery { after_tick, limit }): Query<TelemetryQuery>,
) -> Result<Json<TelemetryRows>, ApiError> {
    let limit = limit.unwrap_or(TELEMETRY_PAGE_DEFAULT);
    if !(1..=TELEMETRY_PAGE_MAX).contains(&limit) {
        return Err(ApiError::invalid(
            "limit",
            format!("must be 1–{TELEMETRY_PAGE_MAX}"),
        ));
    }
    s.records.transfer(id).await?;
    // One row more than asked says whether another page follows.
    let mut rows = s.records.telemetry_page(id, after_tick, limit + 1).await?;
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
    let db = s.records.clone();
    db.transfer(id).await?;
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
    for x in r.values() {
        csv_number(out, x);
    }
    out.push('\n');
}

// --- surveys -----------------------------------------------------------------------------------

/// A nurse's survey of a finished transfer: a level for each stage and overall, each one of
/// uncomfortable, acceptable, good or comfortable.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SurveyInput {
    /// Level while starting.
    pub starting: ComfortLevel,
    /// Level while lifting.
    pub lifting: ComfortLevel,
    /// Level in steady transport.
    pub steady: ComfortLevel,
    /// Level while lowering.
    pub lowering: ComfortLevel,
    /// The overall level.
    pub overall: ComfortLevel,
    /// Free text, at most 2000 characters.
    pub comment: Option<String>,
}

impl From<SurveyInput> for records::SurveyInput {
    fn from(s: SurveyInput) -> Self {
        // In `records::SURVEY_FIELDS` order.
        Self {
            answers: [s.starting, s.lifting, s.steady, s.lowering, s.overall],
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
        (status = 201, description = "Stored", body = SurveyRow),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
        (status = 404, description = "No such transfer", body = ErrorBody),
        (status = 409, description = "The transfer already has a survey, or is not finished", body = ErrorBody),
    )
)]
pub async fn submit_survey(
    State(s): State<AppState>,
    Caller(user): Caller,
    IdPath(id): IdPath,
    Body(input): Body<SurveyInput>,
) -> Result<(StatusCode, Json<SurveyRow>), ApiError> {
    let input = records::SurveyInput::from(input);
    let robot = s.robot.clone();
    let row =
        detached(async move { Ok(records::submit_survey(&robot, user.id, id, &input).await?) })
            .await?;
    Ok((StatusCode::CREATED, Json(row)))
}

/// A transfer's survey.
#[utoipa::path(
    get,
    path = "/api/v1/transfers/{id}/survey",
    tag = "surveys",
    params(("id" = i64, Path, description = "Transfer id")),
    responses(
        (status = 200, description = "The survey", body = SurveyRow),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
        (status = 404, description = "No such transfer, or no survey yet", body = ErrorBody),
    )
)]
pub async fn get_survey(
    State(s): State<AppState>,
    Caller(_caller): Caller,
    IdPath(id): IdPath,
) -> Result<Json<SurveyRow>, ApiError> {
    s.records.transfer(id).await?;
    match s.records.survey(id).await? {
        Some(row) => Ok(Json(row)),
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
    Query(filter): Query<FilterQuery>,
) -> Result<Response, ApiError> {
    let filter = filter.filter()?;
    let rows = s.records.surveys(&filter).await?;
    let mut out = String::from(SURVEY_CSV_HEADER);
    out.push('\n');
    for r in &rows {
        survey_csv_row(&mut out, r);
    }
    Ok(csv_response(out, "surveys.csv"))
}

/// One survey as a line of the surveys CSV (the columns of [`SURVEY_CSV_HEADER`], text escaped
/// by [`csv_text`]), appended to `out`; the fleet writes its `robot,` cell first.
pub fn survey_csv_row(out: &mut String, r: &crate::db::SurveyRow) {
    let _ = writeln!(
        out,
        "{},{},{},{},{},{},{},{},{}",
        r.transfer_id,
        r.nurse_id.map(|n| n.to_string()).unwrap_or_default(),
        r.starting,
        r.lifting,
        r.steady,
        r.lowering,
        r.overall,
        csv_text(&r.comment),
        csv_text(&r.submitted_at),
    );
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
    Query(filter): Query<FilterQuery>,
) -> Result<Json<ComfortReport>, ApiError> {
    let filter = filter.filter()?;
    Ok(Json(s.records.comfort_report(&filter).await?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_cells_are_quoted_and_defused() {
        assert_eq!(csv_text("plain"), "plain");
        assert_eq!(csv_text("a,b"), "\"a,b\"");
        assert_eq!(csv_text("say \"hi\""), "\"say \"\"hi\"\"\"");
        assert_eq!(csv_text("=SUM(A1)"), "'=SUM(A1)");
        assert_eq!(csv_text("line\nbreak"), "\"line\nbreak\"");
    }
}
