//! The records logic both doors share: patients (validated once, here), paging and filters,
//! transfer details, surveys. The typed vocabulary and rows are in [`types`], the interface every
//! store implements in [`store`] (`Records`; the on-board SQLite is `crate::db::Db`).

mod store;
mod types;

pub use store::{ComfortReport, ComfortStage, Page, Records, TransferDetail, TransferFilter};
pub use types::{
    BadWardCode, ComfortLevel, EventKind, FaultRow, GapRow, LEVELS, NewPatient, NewSurvey, Outcome,
    PatientRow, PerRod, PhaseRow, PressureSummaryRow, SURVEY_FIELDS, StageSummaryRow,
    StoredSurface, SurveyRow, SurveyStage, TransferRow, TransferStage, TransferSummary,
    UnknownName, WARD_CODE_MAX, WardCode,
};

use crate::robot::{Robot, RobotError};

/// Longest survey comment, characters (ours).
pub const COMMENT_MAX: usize = 2000;
/// Default and largest page of a transfer list (ours).
pub const PAGE_DEFAULT: i64 = 50;
/// Largest page.
pub const PAGE_MAX: i64 = 500;
/// How long a survey waits for a just-finished transfer's outcome to be stored (ours).
const SETTLE: std::time::Duration = std::time::Duration::from_secs(1);

fn invalid(field: &str, message: impl Into<String>) -> RobotError {
    RobotError::Invalid {
        field: field.to_string(),
        message: message.into(),
    }
}

/// A ward code, refused naming `ward_code`.
pub fn ward_code(raw: &str) -> Result<WardCode, RobotError> {
    WardCode::parse(raw).map_err(|e| invalid("ward_code", e.to_string()))
}

/// A patient checked against the robot file's range (height and weight; the error names the
/// field and the limit).
pub fn new_patient(
    robot: &robot_core::RobotParams,
    ward_code: WardCode,
    height_mm: f64,
    weight_kg: f64,
) -> Result<NewPatient, RobotError> {
    robot_core::plan::Patient::new(height_mm, weight_kg, robot)?;
    Ok(NewPatient {
        ward_code,
        height_mm,
        weight_kg,
    })
}

/// A page size and offset, checked.
pub fn page(limit: Option<i64>, offset: Option<i64>) -> Result<Page, RobotError> {
    let limit = limit.unwrap_or(PAGE_DEFAULT);
    if !(1..=PAGE_MAX).contains(&limit) {
        return Err(invalid("limit", format!("must be 1–{PAGE_MAX}")));
    }
    let offset = offset.unwrap_or(0);
    if offset < 0 {
        return Err(invalid("offset", "must be 0 or more"));
    }
    Ok(Page { limit, offset })
}

/// An outcome filter, checked (empty is none).
pub fn outcome(raw: Option<&str>) -> Result<Option<Outcome>, RobotError> {
    raw.map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|o| Outcome::parse(o).map_err(|e| invalid("outcome", e.to_string())))
        .transpose()
}

/// An RFC 3339 time bound (`2026-12-01`, `2026-12-01T08:00:00Z`, `…T23:59:59+14:00`, with
/// optional fractions of a second) read as an instant and given back in the form the records
/// store (`YYYY-MM-DDTHH:MM:SS.mmmZ`, UTC), so that comparing it with a stored time compares
/// instants, whatever offset the caller wrote. A date alone is its midnight UTC. Refused, naming
/// `field`, unless it is a real date and time.
pub fn time_bound(field: &str, raw: Option<&str>) -> Result<Option<String>, RobotError> {
    match raw.map(str::trim).filter(|s| !s.is_empty()) {
        None => Ok(None),
        Some(t) => {
            let (secs, millis) = parse_rfc3339(t).map_err(|why| {
                invalid(
                    field,
                    format!(
                        "must be an RFC 3339 date or time, e.g. 2026-12-01 or \
                         2026-12-01T08:00:00Z: {why}"
                    ),
                )
            })?;
            Ok(Some(crate::db::rfc3339(secs, millis)))
        }
    }
}

impl TransferFilter {
    /// A filter of one store's transfers (no robot), its time bounds read by [`time_bound`].
    pub fn new(
        patient_id: Option<i64>,
        since: Option<&str>,
        until: Option<&str>,
        outcome: Option<Outcome>,
    ) -> Result<Self, RobotError> {
        Ok(Self {
            patient_id,
            since: time_bound("since", since)?,
            until: time_bound("until", until)?,
            outcome,
            robot: None,
        })
    }
}

/// Days from 1970-01-01 to a proleptic Gregorian date.
fn days_from_civil(year: i64, month: i64, day: i64) -> i64 {
    let y = if month <= 2 { year - 1 } else { year };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let mp = (month + 9) % 12;
    let doy = (153 * mp + 2) / 5 + day - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

/// An RFC 3339 date or date-time as seconds since the epoch and milliseconds (a fraction finer
/// than a millisecond rounds up, so that `>=` and `<` against stored milliseconds still compare
/// the instants).
fn parse_rfc3339(t: &str) -> Result<(i64, u32), String> {
    let b = t.as_bytes();
    let num = |from: usize, len: usize, what: &str| -> Result<i64, String> {
        b.get(from..from + len)
            .filter(|d| d.iter().all(u8::is_ascii_digit))
            .and_then(|d| std::str::from_utf8(d).ok())
            .and_then(|d| d.parse::<i64>().ok())
            .ok_or_else(|| format!("no {what} where expected"))
    };
    let sep = |at: usize, c: u8, what: &str| -> Result<(), String> {
        (b.get(at) == Some(&c))
            .then_some(())
            .ok_or_else(|| format!("expected `{}` {what}", c as char))
    };
    let year = num(0, 4, "year")?;
    sep(4, b'-', "after the year")?;
    let month = num(5, 2, "month")?;
    sep(7, b'-', "after the month")?;
    let day = num(8, 2, "day")?;
    if !(1..=12).contains(&month) {
        return Err(format!("month {month} is not 01–12"));
    }
    let leap = year % 4 == 0 && (year % 100 != 0 || year % 400 == 0);
    let days_in_month = match month {
        2 if leap => 29,
        2 => 28,
        4 | 6 | 9 | 11 => 30,
        _ => 31,
    };
    if !(1..=days_in_month).contains(&day) {
        return Err(format!("day {day} is not 01–{days_in_month} in that month"));
    }
    let days = days_from_civil(year, month, day);
    if b.len() == 10 {
        return Ok((days * 86_400, 0));
    }
    if !matches!(b.get(10), Some(b'T' | b't' | b' ')) {
        return Err("expected `T` and a time after the date".into());
    }
    let hour = num(11, 2, "hour")?;
    sep(13, b':', "after the hour")?;
    let minute = num(14, 2, "minute")?;
    sep(16, b':', "after the minute")?;
    let second = num(17, 2, "second")?;
    if hour > 23 || minute > 59 || second > 59 {
        return Err(format!(
            "{hour:02}:{minute:02}:{second:02} is not a time of day"
        ));
    }
    let mut at = 19;
    let mut nanos: u64 = 0;
    if b.get(at) == Some(&b'.') {
        at += 1;
        let digits = b[at..].iter().take_while(|c| c.is_ascii_digit()).count();
        if digits == 0 || digits > 9 {
            return Err("a fraction of a second needs 1 to 9 digits".into());
        }
        for (i, d) in b[at..at + digits].iter().enumerate() {
            nanos += u64::from(d - b'0') * 10u64.pow(8 - i as u32);
        }
        at += digits;
    }
    let offset_s = match b.get(at) {
        Some(b'Z' | b'z') if b.len() == at + 1 => 0,
        Some(sign @ (b'+' | b'-')) if b.len() == at + 6 => {
            let oh = num(at + 1, 2, "offset hours")?;
            sep(at + 3, b':', "in the offset")?;
            let om = num(at + 4, 2, "offset minutes")?;
            if oh > 23 || om > 59 {
                return Err(format!("offset {oh:02}:{om:02} is out of range"));
            }
            let o = oh * 3600 + om * 60;
            if *sign == b'-' { -o } else { o }
        }
        _ => return Err("a time needs `Z` or an offset such as +01:00 at its end".into()),
    };
    let mut secs = days * 86_400 + hour * 3600 + minute * 60 + second - offset_s;
    let mut millis = nanos.div_ceil(1_000_000);
    if millis == 1000 {
        secs += 1;
        millis = 0;
    }
    Ok((secs, millis as u32))
}

/// [`Records::transfer_detail`] as JSON text, served from the robot's cache once the transfer
/// has finished: staff read finished transfers far more often than they change. The text is
/// shared `Bytes`, so serving it is a reference count rather than a copy.
pub async fn transfer_detail_json(robot: &Robot, id: i64) -> Result<axum::body::Bytes, RobotError> {
    if let Some(cached) = robot.cached_detail(id) {
        return Ok(cached);
    }
    // Anything that changes a record between here and the insert below bumps the generation,
    // and a copy read before the change is then not kept.
    let generation = robot.detail_generation();
    let detail = transfer_detail(robot, id).await?;
    let text = serde_json::to_vec(&detail)
        .map(axum::body::Bytes::from)
        .map_err(|e| RobotError::Internal(format!("transfer {id} as JSON: {e}")))?;
    if detail.transfer.outcome.is_finished() && robot.current_transfer() != Some(id) {
        robot.cache_detail(id, text.clone(), generation);
    }
    Ok(text)
}

/// One transfer with its stages, faults, rod-force and pressure summaries and its survey.
pub async fn transfer_detail(robot: &Robot, id: i64) -> Result<TransferDetail, RobotError> {
    Ok(robot.db().transfer_detail(id).await?)
}

/// What a nurse submits, parsed.
#[derive(Debug, Clone, PartialEq)]
pub struct SurveyInput {
    /// The answers in [`SURVEY_FIELDS`] order.
    pub answers: [ComfortLevel; 5],
    /// Free text.
    pub comment: String,
}

/// Validates and stores a finished transfer's survey.
pub async fn submit_survey(
    robot: &Robot,
    nurse_id: i64,
    transfer_id: i64,
    input: &SurveyInput,
) -> Result<SurveyRow, RobotError> {
    if input.comment.chars().count() > COMMENT_MAX {
        return Err(invalid(
            "comment",
            format!("must be at most {COMMENT_MAX} characters"),
        ));
    }
    let db = robot.db();
    let mut t = db.transfer(transfer_id).await?;
    // The robot shows a transfer's end a moment before its recorder stores the outcome: while it
    // is no longer the transfer in progress, or the robot is at rest at its end, give it that moment.
    let until = std::time::Instant::now() + SETTLE;
    while !t.outcome.is_finished()
        && std::time::Instant::now() < until
        && (robot.current_transfer() != Some(transfer_id) || robot.snapshot().phase().can_start())
    {
        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
        t = db.transfer(transfer_id).await?;
    }
    if !t.outcome.is_finished() {
        return Err(RobotError::NotReady(format!(
            "transfer {transfer_id} is not finished; survey it when it is"
        )));
    }
    let stored = db
        .store_survey(&NewSurvey {
            transfer_id,
            nurse_id: Some(nurse_id),
            answers: input.answers,
            comment: input.comment.clone(),
        })
        .await?;
    robot.invalidate_detail(transfer_id);
    let detail = serde_json::to_value(&stored)
        .map_err(|e| RobotError::Internal(format!("survey as JSON: {e}")))?;
    db.log_event(
        Some(transfer_id),
        EventKind::Survey,
        "submitted",
        &detail,
        Some(nurse_id),
        None,
    )
    .await?;
    Ok(stored)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paging_and_filters_name_the_field() {
        assert_eq!(
            page(None, None).unwrap(),
            Page {
                limit: PAGE_DEFAULT,
                offset: 0
            }
        );
        for (refused, field) in [
            (ward_code("Jane Doe").err(), "ward_code"),
            (page(Some(0), None).err(), "limit"),
            (page(Some(10), Some(-1)).err(), "offset"),
            (outcome(Some("exploded")).err(), "outcome"),
            (time_bound("since", Some("yesterday")).err(), "since"),
        ] {
            let e = refused.expect(field).to_string();
            assert!(e.starts_with(&format!("{field}: ")), "{e}");
        }
        assert_eq!(
            time_bound("since", Some("2026-12-01")).unwrap().as_deref(),
            Some("2026-12-01T00:00:00.000Z")
        );
    }

    #[test]
    fn time_bounds_are_instants_and_impossible_dates_are_refused() {
        let t = |s: &str| time_bound("until", Some(s)).map(Option::unwrap);
        // An offset is compared as the instant it names.
        assert_eq!(
            t("2026-12-01T23:59:59+14:00").unwrap(),
            "2026-12-01T09:59:59.000Z"
        );
        assert_eq!(
            t("2026-12-01T08:00:00-05:30").unwrap(),
            "2026-12-01T13:30:00.000Z"
        );
        assert_eq!(
            t("2026-12-31T23:59:59.9995Z").unwrap(),
            "2027-01-01T00:00:00.000Z"
        );
        assert_eq!(t("2028-02-29").unwrap(), "2028-02-29T00:00:00.000Z");
        for bad in [
            "2026-13-45",
            "2026-02-29",
            "2026-04-31",
            "2026-12-01T24:00:00Z",
            "2026-12-01T08:00:00",
            "2026-12-01T08:00:00+25:00",
            "2026-12-01T08:00:00Zjunk",
            "2026-12-01junk",
        ] {
            let e = t(bad).unwrap_err().to_string();
            assert!(e.starts_with("until"), "{bad}: {e}");
        }
    }
}
