//! [`Records`] on the on-board SQLite: patients, transfers with their filters and pages, the
//! event log's phases, faults and gaps read into typed rows (`json_extract` picks their details),
//! the stage and pressure summaries, telemetry pages and surveys. Every query is fixed text with
//! bound values; an absent filter is a bound NULL (`?1 IS NULL OR …`).

use super::{Db, DbError, TelemetryRow, now_rfc3339};
use crate::records::{
    EventKind, FaultRow, GapRow, NewPatient, NewSurvey, Page, PatientRow, PhaseRow,
    PressureSummaryRow, Records, StageSummaryRow, SurveyRow, TransferFilter, TransferRow, WardCode,
};

/// The filter's condition on `transfers t`, binds ?1–?4 (patient, since, until, outcome): a
/// literal, so that every query stays fixed text.
macro_rules! filter {
    () => {
        "(?1 IS NULL OR t.patient_id = ?1) AND (?2 IS NULL OR t.started_at >= ?2) \
         AND (?3 IS NULL OR t.started_at < ?3) AND (?4 IS NULL OR t.outcome = ?4)"
    };
}

/// The filter's binds in ?1–?4 order: patient, since, until, outcome.
type FilterBinds<'a> = (
    Option<i64>,
    Option<&'a str>,
    Option<&'a str>,
    Option<&'static str>,
);

/// The filter's binds; a robot filter is refused (one robot's store).
fn filter_binds(f: &TransferFilter) -> Result<FilterBinds<'_>, DbError> {
    if f.robot.is_some() {
        return Err(DbError::Unsupported(
            "a robot filter: this store holds one robot's records",
        ));
    }
    Ok((
        f.patient_id,
        f.since.as_deref(),
        f.until.as_deref(),
        f.outcome.map(|o| o.name()),
    ))
}

impl Db {
    /// Stores a patient.
    pub async fn insert_patient(&self, p: &NewPatient) -> Result<PatientRow, DbError> {
        let now = now_rfc3339();
        let r = sqlx::query("INSERT INTO patients (ward_code, height_mm, weight_kg, created_at, updated_at) VALUES (?, ?, ?, ?, ?)")
            .bind(p.ward_code.as_str())
            .bind(p.height_mm)
            .bind(p.weight_kg)
            .bind(&now)
            .bind(&now)
            .execute(&self.pool)
            .await?;
        self.patient(r.last_insert_rowid()).await
    }

    /// One patient.
    pub async fn patient(&self, id: i64) -> Result<PatientRow, DbError> {
        sqlx::query_as("SELECT * FROM patients WHERE id = ?")
            .bind(id)
            .fetch_optional(&self.pool)
            .await?
            .ok_or(DbError::NotFound {
                what: "patient",
                id,
            })
    }

    /// One transfer.
    pub async fn transfer(&self, id: i64) -> Result<TransferRow, DbError> {
        sqlx::query_as("SELECT * FROM transfers WHERE id = ?")
            .bind(id)
            .fetch_optional(&self.pool)
            .await?
            .ok_or(DbError::NotFound {
                what: "transfer",
                id,
            })
    }

    /// Transfers left unfinished by a server that did not stop cleanly: in progress or held.
    pub async fn unfinished_transfers(&self) -> Result<Vec<TransferRow>, DbError> {
        Ok(sqlx::query_as(
            "SELECT * FROM transfers WHERE outcome IN ('in_progress', 'held') ORDER BY id",
        )
        .fetch_all(&self.pool)
        .await?)
    }

    /// Transfers matching a filter, newest first, with the total count.
    pub async fn list_transfers(
        &self,
        f: &TransferFilter,
        limit: i64,
        offset: i64,
    ) -> Result<(Vec<TransferRow>, i64), DbError> {
        let (patient, since, until, outcome) = filter_binds(f)?;
        let rows = sqlx::query_as(concat!(
            "SELECT * FROM transfers t WHERE ",
            filter!(),
            " ORDER BY t.id DESC LIMIT ?5 OFFSET ?6"
        ))
        .bind(patient)
        .bind(since)
        .bind(until)
        .bind(outcome)
        .bind(limit)
        .bind(offset)
        .fetch_all(&self.pool)
        .await?;
        let total = sqlx::query_scalar(concat!(
            "SELECT COUNT(*) FROM transfers t WHERE ",
            filter!()
        ))
        .bind(patient)
        .bind(since)
        .bind(until)
        .bind(outcome)
        .fetch_one(&self.pool)
        .await?;
        Ok((rows, total))
    }

    /// A transfer's survey.
    pub async fn survey(&self, transfer_id: i64) -> Result<Option<SurveyRow>, DbError> {
        Ok(
            sqlx::query_as("SELECT * FROM surveys WHERE transfer_id = ?")
                .bind(transfer_id)
                .fetch_optional(&self.pool)
                .await?,
        )
    }

    /// Stores a transfer's survey, with its audit chain entry; a second one is a conflict.
    pub async fn store_survey(&self, s: &NewSurvey) -> Result<SurveyRow, DbError> {
        self.writable()?;
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let [starting, lifting, steady, lowering, overall] = s.answers.map(|l| l.name());
        let r = sqlx::query("INSERT INTO surveys (transfer_id, nurse_id, starting, lifting, steady, lowering, overall, comment, submitted_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)")
            .bind(s.transfer_id)
            .bind(s.nurse_id)
            .bind(starting)
            .bind(lifting)
            .bind(steady)
            .bind(lowering)
            .bind(overall)
            .bind(&s.comment)
            .bind(now_rfc3339())
            .execute(&mut *tx)
            .await;
        match r {
            Err(sqlx::Error::Database(e)) if e.is_unique_violation() => Err(DbError::Conflict(
                format!("transfer {} already has a survey", s.transfer_id),
            )),
            Err(e) => Err(e.into()),
            Ok(_) => {
                crate::audit::append(&mut tx, crate::audit::Table::Surveys, s.transfer_id).await?;
                tx.commit().await?;
                self.survey(s.transfer_id).await?.ok_or(DbError::NotFound {
                    what: "survey",
                    id: s.transfer_id,
                })
            }
        }
    }
}

#[async_trait::async_trait]
impl Records for Db {
    async fn create_patient(&self, p: &NewPatient) -> Result<PatientRow, DbError> {
        self.insert_patient(p).await
    }

    async fn update_patient(&self, id: i64, p: &NewPatient) -> Result<PatientRow, DbError> {
        let r = sqlx::query("UPDATE patients SET ward_code = ?, height_mm = ?, weight_kg = ?, updated_at = ? WHERE id = ?")
            .bind(p.ward_code.as_str())
            .bind(p.height_mm)
            .bind(p.weight_kg)
            .bind(now_rfc3339())
            .bind(id)
            .execute(&self.pool)
            .await?;
        if r.rows_affected() == 0 {
            return Err(DbError::NotFound {
                what: "patient",
                id,
            });
        }
        Db::patient(self, id).await
    }

    async fn patient(&self, id: i64) -> Result<PatientRow, DbError> {
        Db::patient(self, id).await
    }

    async fn patients(&self, ward: Option<&WardCode>) -> Result<Vec<PatientRow>, DbError> {
        Ok(
            sqlx::query_as("SELECT * FROM patients WHERE ?1 IS NULL OR ward_code = ?1 ORDER BY id")
                .bind(ward.map(WardCode::as_str))
                .fetch_all(&self.pool)
                .await?,
        )
    }

    async fn transfer(&self, id: i64) -> Result<TransferRow, DbError> {
        Db::transfer(self, id).await
    }

    async fn transfers(
        &self,
        f: &TransferFilter,
        page: Page,
    ) -> Result<(Vec<TransferRow>, i64), DbError> {
        self.list_transfers(f, page.limit, page.offset).await
    }

    async fn phases(&self, transfer_id: i64) -> Result<Vec<PhaseRow>, DbError> {
        Ok(sqlx::query_as("SELECT name AS phase, robot_time_s, created_at AS at FROM events WHERE transfer_id = ? AND kind = ? ORDER BY id")
            .bind(transfer_id)
            .bind(EventKind::Phase)
            .fetch_all(&self.pool)
            .await?)
    }

    async fn faults(&self, transfer_id: i64) -> Result<Vec<FaultRow>, DbError> {
        Ok(sqlx::query_as("SELECT name AS code, json_extract(detail, '$.rod') AS rod, robot_time_s, json_extract(detail, '$.advice') AS advice, created_at AS at FROM events WHERE transfer_id = ? AND kind = ? ORDER BY id")
            .bind(transfer_id)
            .bind(EventKind::Fault)
            .fetch_all(&self.pool)
            .await?)
    }

    async fn gaps(&self, transfer_id: i64) -> Result<Vec<GapRow>, DbError> {
        Ok(sqlx::query_as("SELECT name AS stream, json_extract(detail, '$.dropped') AS dropped, json_extract(detail, '$.from_s') AS from_s, json_extract(detail, '$.to_s') AS to_s FROM events WHERE transfer_id = ? AND kind = ? ORDER BY id")
            .bind(transfer_id)
            .bind(EventKind::RecordGap)
            .fetch_all(&self.pool)
            .await?)
    }

    async fn stage_summaries(&self, transfer_id: i64) -> Result<Vec<StageSummaryRow>, DbError> {
        Ok(
            sqlx::query_as("SELECT * FROM stage_summaries WHERE transfer_id = ? ORDER BY start_s")
                .bind(transfer_id)
                .fetch_all(&self.pool)
                .await?,
        )
    }

    async fn pressure_summaries(
        &self,
        transfer_id: i64,
    ) -> Result<Vec<PressureSummaryRow>, DbError> {
        Ok(
            sqlx::query_as("SELECT * FROM pressure_summaries WHERE transfer_id = ?")
                .bind(transfer_id)
                .fetch_all(&self.pool)
                .await?,
        )
    }

    async fn telemetry_page(
        &self,
        transfer_id: i64,
        after_tick: Option<i64>,
        limit: i64,
    ) -> Result<Vec<TelemetryRow>, DbError> {
        Db::telemetry_page(self, transfer_id, after_tick, limit).await
    }

    async fn survey(&self, transfer_id: i64) -> Result<Option<SurveyRow>, DbError> {
        Db::survey(self, transfer_id).await
    }

    async fn surveys(&self, f: &TransferFilter) -> Result<Vec<SurveyRow>, DbError> {
        let (patient, since, until, outcome) = filter_binds(f)?;
        Ok(sqlx::query_as(concat!(
            "SELECT s.* FROM surveys s JOIN transfers t ON t.id = s.transfer_id WHERE ",
            filter!(),
            " ORDER BY s.transfer_id"
        ))
        .bind(patient)
        .bind(since)
        .bind(until)
        .bind(outcome)
        .fetch_all(&self.pool)
        .await?)
    }

    async fn insert_survey(&self, s: &NewSurvey) -> Result<SurveyRow, DbError> {
        self.store_survey(s).await
    }
}
