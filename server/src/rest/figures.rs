//! The records as SVG figures, rendered here by `crate::plots` so a report or another tool can
//! embed them: a transfer's rod forces over time (`forces.svg`, the paper's Figure 12), its
//! back-pressure statistics per stage (`pressure.svg`, Figure 15), and the comfort answers over a
//! filter (`/api/v1/reports/comfort.svg`, Figure 16). Same roles and filters as their JSON
//! counterparts.

use super::BAD_INPUT;
use super::error::{ApiError, ErrorBody};
use super::input::{Caller, IdPath};
use super::records::{FilterQuery, telemetry_rows};
use crate::app::AppState;
use crate::plots::{self, ForceSample, StageComfort, StageMark, StagePressure};
use axum::extract::State;
use axum::http::{HeaderValue, StatusCode, Uri, header};
use axum::response::{IntoResponse, Response};

/// The content type of every figure.
pub const SVG_CONTENT_TYPE: &str = "image/svg+xml";

fn svg_response(body: String) -> Response {
    let mut r = (StatusCode::OK, body).into_response();
    let h = r.headers_mut();
    h.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static(SVG_CONTENT_TYPE),
    );
    // The records behind a figure change (a transfer under way, a new survey).
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    // Opened on its own, a figure may run nothing.
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static("default-src 'none'"),
    );
    r
}

/// A transfer's four rod-force curves over time against the rod rating, its stages marked (the
/// paper's Figure 12), from its stored telemetry.
#[utoipa::path(
    get,
    path = "/api/v1/transfers/{id}/forces.svg",
    tag = "transfers",
    params(("id" = i64, Path, description = "Transfer id")),
    responses(
        (status = 200, description = "SVG: rod force (N) of rods 1–4 against time since the transfer started (s), with the rod rating line", body = String, content_type = "image/svg+xml"),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
        (status = 404, description = "No such transfer", body = ErrorBody),
    )
)]
pub async fn forces_svg(
    State(s): State<AppState>,
    Caller(_caller): Caller,
    IdPath(id): IdPath,
) -> Result<Response, ApiError> {
    let rows = telemetry_rows(&s, id).await?;
    let samples: Vec<ForceSample> = rows
        .iter()
        .map(|r| ForceSample {
            t_s: r.robot_time_s,
            forces_n: r.rod_forces_n,
        })
        .collect();
    let stages: Vec<StageMark> = s
        .records
        .stage_summaries(id)
        .await?
        .iter()
        .map(|st| StageMark {
            name: st.stage.name().to_string(),
            start_s: st.start_s,
        })
        .collect();
    let rating_n = s
        .robot
        .planner()
        .mechanism()
        .params()
        .limits
        .rod_force_max_n;
    let title = format!("Rod forces of transfer {id} (cf. the paper's Figure 12)");
    Ok(svg_response(plots::rod_forces_svg(
        &title, &samples, &stages, rating_n,
    )))
}

/// A transfer's back-pressure statistics per survey stage: peak, minimum and largest variation
/// (kPa) and mean rate of change (kPa/s), with the paper's figures for comparison (Figure 15).
#[utoipa::path(
    get,
    path = "/api/v1/transfers/{id}/pressure.svg",
    tag = "transfers",
    params(("id" = i64, Path, description = "Transfer id")),
    responses(
        (status = 200, description = "SVG: per survey stage, peak, minimum and largest variation (kPa) and mean rate (kPa/s)", body = String, content_type = "image/svg+xml"),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
        (status = 404, description = "No such transfer", body = ErrorBody),
    )
)]
pub async fn pressure_svg(
    State(s): State<AppState>,
    Caller(_caller): Caller,
    IdPath(id): IdPath,
) -> Result<Response, ApiError> {
    s.records.transfer(id).await?;
    let stats: Vec<StagePressure> = s
        .records
        .pressure_summaries(id)
        .await?
        .iter()
        .map(|p| StagePressure {
            stage: p.survey_stage.name().to_string(),
            peak_kpa: p.peak_kpa,
            min_kpa: p.min_kpa,
            max_variation_kpa: p.max_variation_kpa,
            mean_rate_kpa_s: p.mean_rate_kpa_s,
        })
        .collect();
    let title = format!("Back pressure of transfer {id} by stage (cf. the paper's Figure 15)");
    Ok(svg_response(plots::pressure_svg(&title, &stats)))
}

/// The comfort answers per survey stage and level over a filter (the paper's Figure 16); the
/// same filter as `/api/v1/reports/comfort`.
#[utoipa::path(
    get,
    path = "/api/v1/reports/comfort.svg",
    tag = "surveys",
    params(FilterQuery),
    responses(
        (status = 200, description = "SVG: answers (count) per stage and level", body = String, content_type = "image/svg+xml"),
        (status = 400, description = BAD_INPUT, body = ErrorBody),
    )
)]
pub async fn comfort_svg(
    State(s): State<AppState>,
    Caller(_caller): Caller,
    uri: Uri,
) -> Result<Response, ApiError> {
    let filter = FilterQuery::from_uri(&uri)?;
    let report = s.records.comfort_report(&filter).await?;
    let surveys = report.surveys;
    let stages: Vec<StageComfort> = report
        .stages
        .iter()
        .map(|st| StageComfort {
            stage: st.stage.clone(),
            counts: st.counts(),
        })
        .collect();
    let title = format!(
        "Comfort by stage, {surveys} survey{} (cf. the paper's Figure 16)",
        if surveys == 1 { "" } else { "s" }
    );
    Ok(svg_response(plots::comfort_svg(&title, surveys, &stages)))
}
