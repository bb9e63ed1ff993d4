//! Retention of the raw records. A transfer stores its telemetry at 50 Hz and its pressure maps at
//! 10 Hz (about 1.3 MB a transfer; docs/SERVER.md has the measured figure and the growth rate),
//! so a robot doing 100 transfers a day grows by tens of gigabytes a year. What a review needs
//! for ever is small: the transfer, its stage and pressure summaries, its survey and the event
//! log, which are never pruned. The raw telemetry and pressure maps of transfers that ended more
//! than N days ago are deleted, transfer by transfer (each in its own transaction, so the
//! control loop's telemetry writer never waits long), with a row in `raw_data_pruned` saying
//! when and how much; the freed pages are then given back to the file system
//! (`PRAGMA incremental_vacuum`, or a full `VACUUM` from the `nursebot prune` command on a
//! database made before incremental vacuum was on). A transfer still under way, or held, is
//! never touched: only transfers with an end time are.
//!
//! The server prunes at start and every [`PRUNE_EVERY`] with its `--retain-raw-days`; the command
//! `nursebot prune` does it on demand on a stopped server's database.

use crate::db::{Db, DbError};
use std::time::Duration;

/// Default raw-data retention, days (ours): three months of curves for incident review; a robot
/// doing 100 transfers a day then holds about 12 GB of raw data at most.
pub const DEFAULT_RETAIN_RAW_DAYS: u32 = 90;
/// Longest accepted retention, days (ours: a hundred years is "for ever" in days).
pub const MAX_RETAIN_RAW_DAYS: u32 = 36_500;
/// How often the server prunes (ours: raw data is at most this much older than the retention).
pub const PRUNE_EVERY: Duration = Duration::from_secs(6 * 3600);
/// Seconds in a day.
const DAY_S: i64 = 86_400;

/// How long raw telemetry and pressure maps are kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Retention {
    /// Never pruned.
    Forever,
    /// Pruned once their transfer ended this many days ago.
    Days(u32),
}

impl Default for Retention {
    fn default() -> Self {
        Self::Days(DEFAULT_RETAIN_RAW_DAYS)
    }
}

impl std::str::FromStr for Retention {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s.eq_ignore_ascii_case("forever") {
            return Ok(Self::Forever);
        }
        match s.parse::<u32>() {
            Ok(days) if days <= MAX_RETAIN_RAW_DAYS => Ok(Self::Days(days)),
            _ => Err(format!(
                "`{s}` is not a retention: a whole number of days, 0–{MAX_RETAIN_RAW_DAYS}, or \
                 `forever`"
            )),
        }
    }
}

/// As the flag takes it (`90`, `forever`), so a default shown in `--help` parses back.
impl std::fmt::Display for Retention {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Forever => write!(f, "forever"),
            Self::Days(d) => write!(f, "{d}"),
        }
    }
}

/// In a serve configuration file: a whole number of days, or `"forever"`.
impl<'de> serde::Deserialize<'de> for Retention {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        #[derive(serde::Deserialize)]
        #[serde(untagged)]
        enum Given {
            Days(u64),
            Word(String),
        }
        let text = match Given::deserialize(deserializer)? {
            Given::Days(d) => d.to_string(),
            Given::Word(w) => w,
        };
        text.parse().map_err(serde::de::Error::custom)
    }
}

impl serde::Serialize for Retention {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        match self {
            Self::Forever => serializer.serialize_str("forever"),
            Self::Days(d) => serializer.serialize_u32(*d),
        }
    }
}

impl Retention {
    /// The cutoff at `now` (since the epoch) as RFC 3339 to the millisecond, as end times are
    /// stored: raw data of transfers that ended before it goes. `None` when kept for ever.
    pub fn cutoff(self, now: Duration) -> Option<String> {
        match self {
            Self::Forever => None,
            Self::Days(d) => Some(crate::db::rfc3339(
                now.as_secs() as i64 - i64::from(d) * DAY_S,
                now.subsec_millis(),
            )),
        }
    }
}

/// How to give freed pages back to the file system.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reclaim {
    /// `PRAGMA incremental_vacuum` where the database allows it; otherwise the freed pages stay
    /// in the file and are reused by new records (the file stops growing). Never blocks for long:
    /// the server's periodic task.
    Incremental,
    /// As `Incremental`, but a database without incremental vacuum gets a full `VACUUM`, which
    /// switches it on (rewrites the file: for a stopped server, the `prune` command).
    Full,
}

/// What a prune did.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct PruneReport {
    /// Transfers whose raw data was deleted.
    pub transfers: u64,
    /// Telemetry rows deleted.
    pub telemetry_rows: u64,
    /// Pressure maps deleted.
    pub pressure_maps: u64,
    /// Database size before, bytes (pages × page size).
    pub bytes_before: i64,
    /// Database size after reclaiming, bytes.
    pub bytes_after: i64,
    /// Whether a full VACUUM ran.
    pub vacuumed: bool,
}

async fn db_bytes(db: &Db) -> Result<i64, DbError> {
    let pages: i64 = sqlx::query_scalar("PRAGMA page_count")
        .fetch_one(db.pool())
        .await?;
    let size: i64 = sqlx::query_scalar("PRAGMA page_size")
        .fetch_one(db.pool())
        .await?;
    Ok(pages * size)
}

/// Deletes the raw telemetry and pressure maps of every transfer that ended before `cutoff`
/// (RFC 3339 UTC), records each in `raw_data_pruned`, and reclaims the space.
pub async fn prune(db: &Db, cutoff: &str, reclaim: Reclaim) -> Result<PruneReport, DbError> {
    let mut report = PruneReport {
        bytes_before: db_bytes(db).await?,
        ..PruneReport::default()
    };
    let ids: Vec<i64> = sqlx::query_scalar(
        "SELECT id FROM transfers WHERE ended_at IS NOT NULL AND ended_at < ? \
         AND (EXISTS (SELECT 1 FROM telemetry t WHERE t.transfer_id = transfers.id) \
              OR EXISTS (SELECT 1 FROM pressure_maps m WHERE m.transfer_id = transfers.id)) \
         ORDER BY id",
    )
    .bind(cutoff)
    .fetch_all(db.pool())
    .await?;
    for id in ids {
        let mut tx = db.pool().begin().await?;
        let telemetry = sqlx::query("DELETE FROM telemetry WHERE transfer_id = ?")
            .bind(id)
            .execute(&mut *tx)
            .await?
            .rows_affected();
        let maps = sqlx::query("DELETE FROM pressure_maps WHERE transfer_id = ?")
            .bind(id)
            .execute(&mut *tx)
            .await?
            .rows_affected();
        // A second prune of the same transfer (raw rows written late) adds to its count.
        sqlx::query(
            "INSERT INTO raw_data_pruned (transfer_id, pruned_at, cutoff, telemetry_rows, pressure_maps) \
             VALUES (?, ?, ?, ?, ?) ON CONFLICT (transfer_id) DO UPDATE SET \
             pruned_at = excluded.pruned_at, cutoff = excluded.cutoff, \
             telemetry_rows = telemetry_rows + excluded.telemetry_rows, \
             pressure_maps = pressure_maps + excluded.pressure_maps",
        )
        .bind(id)
        .bind(crate::db::now_rfc3339())
        .bind(cutoff)
        .bind(telemetry as i64)
        .bind(maps as i64)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        report.transfers += 1;
        report.telemetry_rows += telemetry;
        report.pressure_maps += maps;
    }
    let auto_vacuum: i64 = sqlx::query_scalar("PRAGMA auto_vacuum")
        .fetch_one(db.pool())
        .await?;
    // 2 = incremental.
    if auto_vacuum == 2 {
        sqlx::query("PRAGMA incremental_vacuum")
            .execute(db.pool())
            .await?;
    } else if reclaim == Reclaim::Full {
        sqlx::query("VACUUM").execute(db.pool()).await?;
        report.vacuumed = true;
    }
    report.bytes_after = db_bytes(db).await?;
    Ok(report)
}

/// When a transfer's raw data was pruned: (when, telemetry rows, pressure maps).
pub async fn pruned(db: &Db, transfer_id: i64) -> Result<Option<(String, i64, i64)>, DbError> {
    Ok(sqlx::query_as(
        "SELECT pruned_at, telemetry_rows, pressure_maps FROM raw_data_pruned WHERE transfer_id = ?",
    )
    .bind(transfer_id)
    .fetch_optional(db.pool())
    .await?)
}

/// The server's periodic prune: at start, then every [`PRUNE_EVERY`], until `stopped` resolves.
/// A failed prune is logged and tried again next time: retention never stops the robot.
pub async fn run_periodically(
    db: Db,
    retention: Retention,
    stopped: impl std::future::Future<Output = ()>,
) {
    if retention == Retention::Forever {
        tracing::info!("retention: raw telemetry and pressure maps are kept for ever");
        return;
    }
    let task = async {
        let mut every = tokio::time::interval(PRUNE_EVERY);
        every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            every.tick().await;
            let now = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .unwrap_or_default();
            let Some(cutoff) = retention.cutoff(now) else {
                return;
            };
            match prune(&db, &cutoff, Reclaim::Incremental).await {
                Ok(r) if r.transfers > 0 => tracing::info!(
                    transfers = r.transfers,
                    telemetry_rows = r.telemetry_rows,
                    pressure_maps = r.pressure_maps,
                    bytes_before = r.bytes_before,
                    bytes_after = r.bytes_after,
                    "retention: pruned raw data of transfers that ended before {cutoff}"
                ),
                Ok(_) => tracing::debug!("retention: nothing older than {cutoff}"),
                Err(e) => tracing::warn!("retention: pruning failed, will retry: {e}"),
            }
        }
    };
    tokio::select! {
        _ = task => {},
        _ = stopped => {},
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_retention_is_days_or_forever_and_names_its_limit_otherwise() {
        assert_eq!("30".parse(), Ok(Retention::Days(30)));
        assert_eq!("forever".parse(), Ok(Retention::Forever));
        let err = "-1".parse::<Retention>().unwrap_err();
        assert!(err.contains("0–36500"), "{err}");
        assert!("36501".parse::<Retention>().is_err());
        // What `--help` shows as the default parses back.
        let default = Retention::default();
        assert_eq!(default.to_string().parse(), Ok(default));
    }

    #[test]
    fn the_cutoff_is_n_days_before_now() {
        assert_eq!(
            Retention::Days(1)
                .cutoff(Duration::from_millis(2 * DAY_S as u64 * 1000 + 5))
                .as_deref(),
            Some("1970-01-02T00:00:00.005Z")
        );
        assert_eq!(Retention::Forever.cutoff(Duration::ZERO), None);
    }
}
