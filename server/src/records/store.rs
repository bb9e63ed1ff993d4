//! The records interface every store implements: the on-board SQLite (`crate::db::Db`) and a
//! fleet store over PostgreSQL. Typed rows in and out ([`super::types`]), store-neutral filters
//! and pages; the handlers of both doors see only this, never a database row or a JSON value.
//!
//! Object-safe (through `async_trait`), so that a server holds an `Arc<dyn Records>` and its
//! handlers are not generic over the store: one boxed future per call costs nothing beside a
//! query, and the router, the OpenAPI document and the handlers stay one set of types.

use super::types::{
    ComfortLevel, FaultRow, GapRow, NewPatient, NewSurvey, Outcome, PatientRow, PhaseRow,
    PressureSummaryRow, SURVEY_FIELDS, StageSummaryRow, SurveyRow, TransferRow, WardCode,
};
use crate::db::{DbError, TelemetryRow};
use serde::Serialize;
use utoipa::ToSchema;

/// Filters of the transfer list, the survey history and the comfort report, checked: times are
/// RFC 3339 instants in the stored form (`YYYY-MM-DDTHH:MM:SS.mmmZ`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TransferFilter {
    /// Only this patient's.
    pub patient_id: Option<i64>,
    /// Started at or after.
    pub since: Option<String>,
    /// Started before.
    pub until: Option<String>,
    /// Only this outcome.
    pub outcome: Option<Outcome>,
    /// Only this robot's (a fleet store; a robot's own store holds one robot's records and
    /// refuses the filter, which its doors never set).
    pub robot: Option<String>,
}

/// A page of a list, checked: 1–`records::PAGE_MAX` rows after `offset`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Page {
    /// Rows at most.
    pub limit: i64,
    /// Rows skipped.
    pub offset: i64,
}

/// One transfer with everything its record holds but the telemetry: the REST detail's shape.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct TransferDetail {
    /// The transfer.
    #[serde(flatten)]
    pub transfer: super::types::TransferSummary,
    /// Stored samples the recorder could not take.
    pub gaps: Vec<GapRow>,
    /// Rod-force summary per stage, in order.
    pub stages: Vec<StageSummaryRow>,
    /// Back-pressure summary per survey stage.
    pub pressure: Vec<PressureSummaryRow>,
    /// Faults.
    pub faults: Vec<FaultRow>,
    /// Phase changes, in order.
    pub phases: Vec<PhaseRow>,
    /// Its survey, once submitted.
    pub survey: Option<SurveyRow>,
}

/// Counts of one survey question per level.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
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

impl ComfortStage {
    /// The answers per level, worst first ([`ComfortLevel::ALL`] order).
    pub fn counts(&self) -> [u64; 4] {
        [
            self.uncomfortable,
            self.acceptable,
            self.good,
            self.comfortable,
        ]
    }
}

/// The comfort report (the paper's Figure 16).
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct ComfortReport {
    /// Surveys counted.
    pub surveys: u64,
    /// Per stage, then overall.
    pub stages: Vec<ComfortStage>,
}

impl ComfortReport {
    /// The report of a set of surveys.
    pub fn of(surveys: &[SurveyRow]) -> Self {
        let mut counts = [[0u64; 4]; 5];
        for s in surveys {
            for (question, level) in s.answers().into_iter().enumerate() {
                counts[question][level as usize] += 1;
            }
        }
        Self::from_counts(surveys.len() as u64, &counts)
    }

    /// The report of counts per question ([`SURVEY_FIELDS`] order) and level
    /// ([`ComfortLevel::ALL`] order), e.g. from a store's `GROUP BY`.
    pub fn from_counts(surveys: u64, counts: &[[u64; 4]; 5]) -> Self {
        let good = ComfortLevel::Good as usize;
        let comfortable = ComfortLevel::Comfortable as usize;
        let stages = SURVEY_FIELDS
            .iter()
            .zip(counts)
            .map(|(question, c)| ComfortStage {
                stage: (*question).to_string(),
                uncomfortable: c[ComfortLevel::Uncomfortable as usize],
                acceptable: c[ComfortLevel::Acceptable as usize],
                good: c[good],
                comfortable: c[comfortable],
                good_or_comfortable_share: if surveys == 0 {
                    0.0
                } else {
                    (c[good] + c[comfortable]) as f64 / surveys as f64
                },
            })
            .collect();
        Self { surveys, stages }
    }
}

/// The records a review API serves, and the writes it makes (patients and surveys). The robot's
/// recorder writes (transfers, events, summaries, telemetry) are the on-board store's own
/// (`Db`), since only the robot makes them; a fleet store receives them by sync.
///
/// Errors: [`DbError::NotFound`] for an id that is not stored, [`DbError::Conflict`] for a
/// second survey, [`DbError::Sqlx`] for the database itself.
#[async_trait::async_trait]
pub trait Records: Send + Sync + std::fmt::Debug {
    /// Stores a patient.
    async fn create_patient(&self, p: &NewPatient) -> Result<PatientRow, DbError>;

    /// Changes a patient's ward code, height and weight.
    async fn update_patient(&self, id: i64, p: &NewPatient) -> Result<PatientRow, DbError>;

    /// One patient.
    async fn patient(&self, id: i64) -> Result<PatientRow, DbError>;

    /// Patients, optionally of one ward code, by id.
    async fn patients(&self, ward: Option<&WardCode>) -> Result<Vec<PatientRow>, DbError>;

    /// One transfer.
    async fn transfer(&self, id: i64) -> Result<TransferRow, DbError>;

    /// Transfers matching a filter, newest first, one page, with how many match in all.
    async fn transfers(
        &self,
        f: &TransferFilter,
        page: Page,
    ) -> Result<(Vec<TransferRow>, i64), DbError>;

    /// A transfer's phase changes, in order.
    async fn phases(&self, transfer_id: i64) -> Result<Vec<PhaseRow>, DbError>;

    /// A transfer's faults, in order.
    async fn faults(&self, transfer_id: i64) -> Result<Vec<FaultRow>, DbError>;

    /// A transfer's recorder gaps, in order.
    async fn gaps(&self, transfer_id: i64) -> Result<Vec<GapRow>, DbError>;

    /// A transfer's stage summaries, in stage order.
    async fn stage_summaries(&self, transfer_id: i64) -> Result<Vec<StageSummaryRow>, DbError>;

    /// A transfer's pressure summaries.
    async fn pressure_summaries(
        &self,
        transfer_id: i64,
    ) -> Result<Vec<PressureSummaryRow>, DbError>;

    /// Up to `limit` of a transfer's telemetry rows after tick `after_tick` (from the first
    /// without), in tick order.
    async fn telemetry_page(
        &self,
        transfer_id: i64,
        after_tick: Option<i64>,
        limit: i64,
    ) -> Result<Vec<TelemetryRow>, DbError>;

    /// A transfer's survey.
    async fn survey(&self, transfer_id: i64) -> Result<Option<SurveyRow>, DbError>;

    /// Surveys of the transfers matching a filter, by transfer.
    async fn surveys(&self, f: &TransferFilter) -> Result<Vec<SurveyRow>, DbError>;

    /// Stores a finished transfer's survey; a second one is [`DbError::Conflict`].
    async fn insert_survey(&self, s: &NewSurvey) -> Result<SurveyRow, DbError>;

    /// One transfer with its summaries, faults, phases, gaps and survey.
    async fn transfer_detail(&self, id: i64) -> Result<TransferDetail, DbError> {
        let t = self.transfer(id).await?;
        Ok(TransferDetail {
            transfer: (&t).into(),
            gaps: self.gaps(id).await?,
            stages: self.stage_summaries(id).await?,
            pressure: self.pressure_summaries(id).await?,
            faults: self.faults(id).await?,
            phases: self.phases(id).await?,
            survey: self.survey(id).await?,
        })
    }

    /// Counts per question and level over a filter; a store with many surveys counts them in
    /// SQL instead.
    async fn comfort_report(&self, f: &TransferFilter) -> Result<ComfortReport, DbError> {
        Ok(ComfortReport::of(&self.surveys(f).await?))
    }
}
