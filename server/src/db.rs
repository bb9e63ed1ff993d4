//! The SQLite records: users and their hashed tokens, patients, transfers, the safety event log,
//! stage and pressure summaries, batched telemetry, compact pressure maps and surveys. WAL mode;
//! migrations embedded from `migrations/`. Queries are plain SQL with bound parameters, portable
//! to PostgreSQL but for the placeholders.

use serde_json::Value;
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteRow, SqliteSynchronous,
};
use sqlx::{Row, SqlitePool};
use std::path::Path;
use std::str::FromStr;

pub mod duty;
mod records;

pub use crate::records::{EventKind, PatientRow, SurveyRow, TransferFilter, TransferRow};

/// Why a database operation failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DbError {
    /// The database itself failed (I/O, corruption, a bug in a query).
    #[error("database: {0}")]
    Sqlx(#[from] sqlx::Error),
    /// A migration failed.
    #[error("database migration: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// A row the caller named does not exist.
    #[error("{what} {id} does not exist")]
    NotFound {
        /// What kind of record.
        what: &'static str,
        /// Its id.
        id: i64,
    },
    /// A record that may exist only once already does.
    #[error("{0}")]
    Conflict(String),
    /// The store cannot answer this kind of question (a robot filter on one robot's store).
    #[error("this store does not support {0}")]
    Unsupported(&'static str),
}

/// Now, as RFC 3339 UTC with milliseconds.
pub fn now_rfc3339() -> String {
    let d = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    rfc3339(d.as_secs() as i64, d.subsec_millis())
}

/// Formats seconds since the epoch (civil-from-days, proleptic Gregorian).
pub fn rfc3339(secs: i64, millis: u32) -> String {
    let days = secs.div_euclid(86_400);
    let rem = secs.rem_euclid(86_400);
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}.{millis:03}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

/// A user (a token holder).
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct UserRow {
    /// Id.
    pub id: i64,
    /// Name.
    pub name: String,
    /// Role name.
    pub role: String,
    /// When created.
    pub created_at: String,
    /// When revoked, if it was.
    pub revoked_at: Option<String>,
}

/// One logged event.
#[derive(Debug, Clone, PartialEq)]
pub struct EventRow {
    /// Id.
    pub id: i64,
    /// The transfer, if one was under way.
    pub transfer_id: Option<i64>,
    /// What it records (a phase change, a fault, a command, …); a stored kind outside
    /// [`EventKind`] is refused when read, as a decoding error.
    pub kind: EventKind,
    /// The event's name (a phase, a fault code, a command).
    pub name: String,
    /// Details, JSON.
    pub detail: Value,
    /// Who, for commands and lease changes.
    pub user_id: Option<i64>,
    /// Robot time, s.
    pub robot_time_s: Option<f64>,
    /// Wall time.
    pub created_at: String,
}

/// One telemetry row as stored (50 Hz by default).
#[derive(Debug, Clone, PartialEq)]
pub struct TelemetryRow {
    /// Tick.
    pub tick: i64,
    /// Robot time, s.
    pub robot_time_s: f64,
    /// Phase.
    pub phase: String,
    /// Stage.
    pub stage: Option<String>,
    /// Rod lengths, m.
    pub rod_lengths_m: [f64; 4],
    /// Rod forces, N.
    pub rod_forces_n: [f64; 4],
    /// Chassis, slewing, slide and lift, in the table's units.
    pub axes: StoredAxes,
    /// Body angle, degrees.
    pub body_angle_deg: f64,
    /// Pressure peak, kPa.
    pub pressure_peak_kpa: f64,
    /// Pressure mean, kPa.
    pub pressure_mean_kpa: f64,
}

impl TelemetryRow {
    /// The measured values in the table's (and the CSV's) column order: rods 1–4, forces 1–4,
    /// chassis, slewing, slide, lift, body angle, pressure peak and mean.
    pub fn values(&self) -> impl Iterator<Item = f64> + '_ {
        self.rod_lengths_m
            .into_iter()
            .chain(self.rod_forces_n)
            .chain(self.axes.columns())
            .chain([
                self.body_angle_deg,
                self.pressure_peak_kpa,
                self.pressure_mean_kpa,
            ])
    }
}

/// The four positioned axes as the telemetry table stores them, named after its columns: the
/// slewing in degrees (the records on disk keep their schema), the rest in metres. Read and
/// written by hand, not by `sqlx::FromRow`, because a missing reading is stored as NULL and read
/// back as NaN.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StoredAxes {
    /// Chassis position along the transfer line, m.
    pub chassis_m: f64,
    /// Slewing angle, degrees.
    pub slewing_deg: f64,
    /// Linear slide extension, m.
    pub slide_m: f64,
    /// Lifting device height, m.
    pub lift_m: f64,
}

impl StoredAxes {
    /// In the table's (and the CSV's) column order: chassis, slewing, slide, lift.
    pub fn columns(&self) -> [f64; 4] {
        [self.chassis_m, self.slewing_deg, self.slide_m, self.lift_m]
    }
}

impl From<robot_core::plan::RobotAxes> for StoredAxes {
    fn from(a: robot_core::plan::RobotAxes) -> Self {
        Self {
            chassis_m: a.chassis_m,
            slewing_deg: a.slew_rad.to_degrees(),
            slide_m: a.slide_m,
            lift_m: a.lift_m,
        }
    }
}

/// One stored pressure map: rows × cols little-endian u16 in units of 0.01 kPa.
#[derive(Debug, Clone, PartialEq)]
pub struct PressureMapRow {
    /// Tick.
    pub tick: i64,
    /// Robot time, s.
    pub robot_time_s: f64,
    /// Survey stage.
    pub survey_stage: Option<String>,
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// The taxels.
    pub centi_kpa: Vec<u8>,
}

impl PressureMapRow {
    /// A map in its stored form.
    pub fn from_map(
        tick: i64,
        robot_time_s: f64,
        survey_stage: Option<String>,
        map: &robot_core::tactile::PressureMap,
    ) -> Self {
        let centi_kpa = map
            .taxels()
            .iter()
            .flat_map(|p| ((p.max(0.0) * 100.0).round().min(u16::MAX as f32) as u16).to_le_bytes())
            .collect();
        Self {
            tick,
            robot_time_s,
            survey_stage,
            rows: map.rows,
            cols: map.cols,
            centi_kpa,
        }
    }
}

/// The database.
#[derive(Debug, Clone)]
pub struct Db {
    pool: SqlitePool,
    /// The storage layer's fault hook for tests: while this file exists, every write fails as a
    /// full disk would (`NURSEBOT_FAIL_WRITES_WHILE`; unset in production).
    fail_writes_while: Option<std::sync::Arc<std::path::PathBuf>>,
}

/// The environment variable naming the fault hook's file (tests only).
pub const FAIL_WRITES_ENV: &str = "NURSEBOT_FAIL_WRITES_WHILE";

/// Creates the database's directory 0700 when it does not exist yet (the directories above it
/// too, as `create_dir_all` does, with the same mode), and the database file 0600, so SQLite
/// creates its WAL and SHM files 0600 as well (it gives them the database file's mode); an
/// existing database and its WAL and SHM are narrowed to 0600. They hold patient records and
/// token hashes.
fn create_private(path: &Path) -> std::io::Result<()> {
    use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
    if let Some(dir) = path.parent() {
        create_private_dir(dir)?;
    }
    match std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(path)
    {
        Ok(_) => {}
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(e),
    }
    for suffix in ["", "-wal", "-shm"] {
        let mut name = path.as_os_str().to_owned();
        name.push(suffix);
        let file = Path::new(&name);
        if let Ok(meta) = std::fs::metadata(file)
            && meta.permissions().mode() & 0o077 != 0
        {
            std::fs::set_permissions(file, std::fs::Permissions::from_mode(0o600))?;
        }
    }
    Ok(())
}

/// Creates a database directory 0700 when it does not exist yet (the directories above it too,
/// as `create_dir_all` does, with the same mode); an existing one is left as it is.
pub fn create_private_dir(dir: &Path) -> std::io::Result<()> {
    use std::os::unix::fs::DirBuilderExt;
    if dir.as_os_str().is_empty() || dir.exists() {
        return Ok(());
    }
    std::fs::DirBuilder::new()
        .recursive(true)
        .mode(0o700)
        .create(dir)
}

fn telemetry_row(r: &SqliteRow) -> Result<TelemetryRow, sqlx::Error> {
    let f = |c: &str| {
        r.try_get::<Option<f64>, _>(c)
            .map(|v| v.unwrap_or(f64::NAN))
    };
    Ok(TelemetryRow {
        tick: r.try_get("tick")?,
        robot_time_s: r.try_get("robot_time_s")?,
        phase: r.try_get("phase")?,
        stage: r.try_get("stage")?,
        rod_lengths_m: [f("rod1_m")?, f("rod2_m")?, f("rod3_m")?, f("rod4_m")?],
        rod_forces_n: [
            f("force1_n")?,
            f("force2_n")?,
            f("force3_n")?,
            f("force4_n")?,
        ],
        axes: StoredAxes {
            chassis_m: f("chassis_m")?,
            slewing_deg: f("slewing_deg")?,
            slide_m: f("slide_m")?,
            lift_m: f("lift_m")?,
        },
        body_angle_deg: f("body_angle_deg")?,
        pressure_peak_kpa: f("pressure_peak_kpa")?,
        pressure_mean_kpa: f("pressure_mean_kpa")?,
    })
}

impl Db {
    /// Opens (creating if needed) and migrates the database at `path`, in WAL mode.
    pub async fn open(path: &Path) -> Result<Self, DbError> {
        create_private(path).map_err(|e| DbError::Sqlx(sqlx::Error::Io(e)))?;
        let options =
            SqliteConnectOptions::from_str(&format!("sqlite://{}?mode=rwc", path.display()))?
                // Free pages go back to the file system on `PRAGMA incremental_vacuum`
                // (retention); takes effect on a new database, or on an old one at its next
                // VACUUM (`nursebot prune` runs one).
                .auto_vacuum(sqlx::sqlite::SqliteAutoVacuum::Incremental)
                .journal_mode(SqliteJournalMode::Wal)
                .synchronous(SqliteSynchronous::Normal)
                .foreign_keys(true)
                .busy_timeout(std::time::Duration::from_secs(5));
        let pool = SqlitePoolOptions::new()
            .max_connections(4)
            .connect_with(options)
            .await?;
        sqlx::migrate!("../migrations").run(&pool).await?;
        // A database from before the audit chain gets its existing records chained once.
        let mut tx = pool.begin_with("BEGIN IMMEDIATE").await?;
        let sealed = crate::audit::seal_existing(&mut tx).await?;
        tx.commit().await?;
        if sealed > 0 {
            tracing::info!(
                records = sealed,
                "audit chain: sealed the records written before it existed"
            );
        }
        let fail_writes_while = std::env::var_os(FAIL_WRITES_ENV)
            .filter(|v| !v.is_empty())
            .map(|v| std::sync::Arc::new(std::path::PathBuf::from(v)));
        Ok(Self {
            pool,
            fail_writes_while,
        })
    }

    /// Fails as a full disk would while the fault hook's file exists.
    fn writable(&self) -> Result<(), DbError> {
        match &self.fail_writes_while {
            Some(file) if file.exists() => Err(DbError::Sqlx(sqlx::Error::Io(
                std::io::Error::other(format!(
                    "disk I/O error (the test fault hook: {} exists)",
                    file.display()
                )),
            ))),
            _ => Ok(()),
        }
    }

    /// Opens and migrates an existing database, never creating one: only `nursebot serve`
    /// creates a database, so a command run in the wrong directory does not leave an empty one.
    /// A missing file is an I/O error of kind `NotFound`.
    pub async fn open_existing(path: &Path) -> Result<Self, DbError> {
        if !path.is_file() {
            return Err(DbError::Sqlx(sqlx::Error::Io(std::io::Error::new(
                std::io::ErrorKind::NotFound,
                format!("no database file at {}", path.display()),
            ))));
        }
        Self::open(path).await
    }

    /// The connection pool, for modules with their own queries (retention).
    pub(crate) fn pool(&self) -> &SqlitePool {
        &self.pool
    }

    /// Opens an existing database as it is: not created, not migrated, nothing sealed (for
    /// `audit verify` and `backup`, which must not change what they look at). It may be in use by
    /// a running server.
    pub async fn open_as_is(path: &Path) -> Result<Self, DbError> {
        if !path.is_file() {
            return Err(DbError::Sqlx(sqlx::Error::Io(std::io::Error::new(
                std::io::ErrorKind::NotFound,
                format!("{} is not a file", path.display()),
            ))));
        }
        let options = SqliteConnectOptions::new()
            .filename(path)
            .create_if_missing(false)
            .busy_timeout(std::time::Duration::from_secs(5));
        let pool = SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(options)
            .await?;
        Ok(Self {
            pool,
            fail_writes_while: None,
        })
    }

    /// Checks the audit chain in one read transaction (a consistent snapshot even while the
    /// server writes); `None` if this database has no chain (made before it, never migrated).
    pub async fn audit_verify(&self) -> Result<Option<crate::audit::Report>, DbError> {
        let mut tx = self.pool.begin().await?;
        let has_chain: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM sqlite_master WHERE type = 'table' AND name = 'audit_chain'",
        )
        .fetch_one(&mut *tx)
        .await?;
        if has_chain == 0 {
            return Ok(None);
        }
        let report = crate::audit::verify(&mut tx).await?;
        tx.rollback().await?;
        Ok(Some(report))
    }

    /// The audit chain's last entry: its number and hash (`0` and [`crate::audit::GENESIS`] when
    /// the chain is empty).
    pub async fn audit_head(&self) -> Result<(i64, String), DbError> {
        let head: Option<(i64, String)> =
            sqlx::query_as("SELECT seq, hash FROM audit_chain ORDER BY seq DESC LIMIT 1")
                .fetch_optional(&self.pool)
                .await?;
        Ok(head.unwrap_or_else(|| (0, crate::audit::GENESIS.to_string())))
    }

    /// Writes a consistent copy of the whole database to `to` (which must not exist) with
    /// `VACUUM INTO`: one read transaction, so the server keeps writing meanwhile and the copy
    /// is the database as of one instant, compacted, in rollback-journal mode.
    pub async fn backup_to(&self, to: &Path) -> Result<(), DbError> {
        sqlx::query("VACUUM INTO ?")
            .bind(to.to_string_lossy().into_owned())
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// Closes the pool, waiting for queries under way.
    pub async fn close(&self) {
        self.pool.close().await;
    }

    /// `PRAGMA integrity_check`'s answer ("ok" when sound).
    pub async fn integrity_check(&self) -> Result<String, DbError> {
        Ok(sqlx::query_scalar("PRAGMA integrity_check")
            .fetch_one(&self.pool)
            .await?)
    }

    // --- users -------------------------------------------------------------------------------

    /// Number of users that have not been revoked.
    pub async fn active_user_count(&self) -> Result<i64, DbError> {
        Ok(
            sqlx::query_scalar("SELECT COUNT(*) FROM users WHERE revoked_at IS NULL")
                .fetch_one(&self.pool)
                .await?,
        )
    }

    /// Stores a user with a token's hash.
    pub async fn create_user(
        &self,
        name: &str,
        role: &str,
        token_hash: &str,
    ) -> Result<i64, DbError> {
        let r = sqlx::query(
            "INSERT INTO users (name, role, token_hash, created_at) VALUES (?, ?, ?, ?)",
        )
        .bind(name)
        .bind(role)
        .bind(token_hash)
        .bind(now_rfc3339())
        .execute(&self.pool)
        .await?;
        Ok(r.last_insert_rowid())
    }

    /// The active user holding a token hash.
    pub async fn user_by_token_hash(&self, token_hash: &str) -> Result<Option<UserRow>, DbError> {
        Ok(sqlx::query_as("SELECT id, name, role, created_at, revoked_at FROM users WHERE token_hash = ? AND revoked_at IS NULL")
            .bind(token_hash)
            .fetch_optional(&self.pool)
            .await?)
    }

    /// Every user, oldest first.
    pub async fn list_users(&self) -> Result<Vec<UserRow>, DbError> {
        Ok(
            sqlx::query_as("SELECT id, name, role, created_at, revoked_at FROM users ORDER BY id")
                .fetch_all(&self.pool)
                .await?,
        )
    }

    /// Revokes a user's token by id; false if there was no such active user.
    pub async fn revoke_user(&self, id: i64) -> Result<bool, DbError> {
        let r = sqlx::query("UPDATE users SET revoked_at = ? WHERE id = ? AND revoked_at IS NULL")
            .bind(now_rfc3339())
            .bind(id)
            .execute(&self.pool)
            .await?;
        Ok(r.rows_affected() == 1)
    }

    // --- transfers ---------------------------------------------------------------------------

    /// Records a transfer that is starting.
    #[allow(clippy::too_many_arguments)]
    pub async fn create_transfer(
        &self,
        patient_id: i64,
        from: (&str, f64),
        to: (&str, f64),
        distance_m: f64,
        planned_duration_s: f64,
        started_by: Option<i64>,
    ) -> Result<i64, DbError> {
        self.writable()?;
        let r = sqlx::query(
            "INSERT INTO transfers (patient_id, from_kind, from_seat_mm, to_kind, to_seat_mm, distance_m, planned_duration_s, outcome, started_by, started_at) VALUES (?, ?, ?, ?, ?, ?, ?, 'in_progress', ?, ?)",
        )
        .bind(patient_id)
        .bind(from.0)
        .bind(from.1)
        .bind(to.0)
        .bind(to.1)
        .bind(distance_m)
        .bind(planned_duration_s)
        .bind(started_by)
        .bind(now_rfc3339())
        .execute(&self.pool)
        .await?;
        Ok(r.last_insert_rowid())
    }

    /// Sets a transfer's outcome (and its end time unless it is still in progress).
    pub async fn set_outcome(&self, id: i64, outcome: &str) -> Result<(), DbError> {
        self.writable()?;
        let ended = (outcome != "in_progress" && outcome != "held").then(now_rfc3339);
        sqlx::query(
            "UPDATE transfers SET outcome = ?, ended_at = COALESCE(?, ended_at) WHERE id = ?",
        )
        .bind(outcome)
        .bind(ended)
        .bind(id)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    // --- events ------------------------------------------------------------------------------

    /// Logs an event, committed at once, with its audit chain entry in the same transaction.
    pub async fn log_event(
        &self,
        transfer_id: Option<i64>,
        kind: EventKind,
        name: &str,
        detail: &Value,
        user_id: Option<i64>,
        robot_time_s: Option<f64>,
    ) -> Result<(), DbError> {
        self.log_event_at(
            transfer_id,
            kind,
            name,
            detail,
            user_id,
            robot_time_s,
            &now_rfc3339(),
        )
        .await
    }

    /// Logs an event that happened at `created_at` (a held safety record written late keeps the
    /// time it happened), committed at once.
    #[allow(clippy::too_many_arguments)]
    pub async fn log_event_at(
        &self,
        transfer_id: Option<i64>,
        kind: EventKind,
        name: &str,
        detail: &Value,
        user_id: Option<i64>,
        robot_time_s: Option<f64>,
        created_at: &str,
    ) -> Result<(), DbError> {
        self.writable()?;
        // IMMEDIATE takes the write lock first, so no other writer extends the chain meanwhile.
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let r = sqlx::query("INSERT INTO events (transfer_id, kind, name, detail, user_id, robot_time_s, created_at) VALUES (?, ?, ?, ?, ?, ?, ?)")
            .bind(transfer_id)
            .bind(kind)
            .bind(name)
            .bind(detail.to_string())
            .bind(user_id)
            .bind(robot_time_s)
            .bind(created_at)
            .execute(&mut *tx)
            .await?;
        crate::audit::append(&mut tx, crate::audit::Table::Events, r.last_insert_rowid()).await?;
        tx.commit().await?;
        Ok(())
    }

    /// Logs a phase change and sets the outcome it implies in one transaction, so a reader sees
    /// both or neither.
    pub async fn log_phase(
        &self,
        transfer_id: Option<i64>,
        to: &str,
        from: &str,
        robot_time_s: f64,
        outcome: Option<&str>,
        created_at: &str,
    ) -> Result<(), DbError> {
        self.writable()?;
        // IMMEDIATE takes the write lock first, so no other writer extends the chain meanwhile.
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let r = sqlx::query("INSERT INTO events (transfer_id, kind, name, detail, user_id, robot_time_s, created_at) VALUES (?, ?, ?, ?, NULL, ?, ?)")
            .bind(transfer_id)
            .bind(EventKind::Phase)
            .bind(to)
            .bind(serde_json::json!({"from": from}).to_string())
            .bind(robot_time_s)
            .bind(created_at)
            .execute(&mut *tx)
            .await?;
        crate::audit::append(&mut tx, crate::audit::Table::Events, r.last_insert_rowid()).await?;
        if let (Some(id), Some(outcome)) = (transfer_id, outcome) {
            let ended = (outcome != "in_progress" && outcome != "held").then_some(created_at);
            sqlx::query(
                "UPDATE transfers SET outcome = ?, ended_at = COALESCE(?, ended_at) WHERE id = ?",
            )
            .bind(outcome)
            .bind(ended)
            .bind(id)
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        Ok(())
    }

    /// A transfer's events, in order (or those of no transfer with `None`).
    pub async fn events(&self, transfer_id: i64) -> Result<Vec<EventRow>, DbError> {
        let rows = sqlx::query("SELECT * FROM events WHERE transfer_id = ? ORDER BY id")
            .bind(transfer_id)
            .fetch_all(&self.pool)
            .await?;
        rows.iter()
            .map(|r| {
                let detail: String = r.try_get("detail")?;
                Ok(EventRow {
                    id: r.try_get("id")?,
                    transfer_id: r.try_get("transfer_id")?,
                    kind: r.try_get("kind")?,
                    name: r.try_get("name")?,
                    detail: serde_json::from_str(&detail).unwrap_or(Value::Null),
                    user_id: r.try_get("user_id")?,
                    robot_time_s: r.try_get("robot_time_s")?,
                    created_at: r.try_get("created_at")?,
                })
            })
            .collect::<Result<_, sqlx::Error>>()
            .map_err(DbError::from)
    }

    // --- summaries ---------------------------------------------------------------------------

    /// Stores a stage's summary.
    pub async fn store_stage_summary(
        &self,
        transfer_id: i64,
        s: &robot_core::control::StageSummary,
    ) -> Result<(), DbError> {
        self.writable()?;
        sqlx::query("INSERT INTO stage_summaries (transfer_id, stage, start_s, end_s, max_force_n, min_force_n, body_angle_min_deg, body_angle_max_deg) VALUES (?, ?, ?, ?, ?, ?, ?, ?)")
            .bind(transfer_id)
            .bind(s.stage.name())
            .bind(s.start_s)
            .bind(s.end_s)
            .bind(serde_json::json!(s.max_force_n).to_string())
            .bind(serde_json::json!(s.min_force_n).to_string())
            .bind(s.body_angle_rad.0.to_degrees())
            .bind(s.body_angle_rad.1.to_degrees())
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// Stores (or replaces) a survey stage's pressure statistics.
    pub async fn store_pressure_summary(
        &self,
        transfer_id: i64,
        stage: &str,
        s: &robot_core::tactile::StageStats,
    ) -> Result<(), DbError> {
        self.writable()?;
        sqlx::query("INSERT OR REPLACE INTO pressure_summaries (transfer_id, survey_stage, peak_kpa, min_kpa, max_variation_kpa, mean_rate_kpa_s, maps) VALUES (?, ?, ?, ?, ?, ?, ?)")
            .bind(transfer_id)
            .bind(stage)
            .bind(s.peak_kpa)
            .bind(s.min_kpa)
            .bind(s.max_variation_kpa)
            .bind(s.mean_rate_kpa_s)
            .bind(s.maps as i64)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    // --- telemetry ---------------------------------------------------------------------------

    /// Stores a batch of telemetry rows in one transaction.
    pub async fn insert_telemetry(
        &self,
        transfer_id: i64,
        rows: &[TelemetryRow],
    ) -> Result<(), DbError> {
        self.writable()?;
        let mut tx = self.pool.begin().await?;
        for r in rows {
            let mut q = sqlx::query("INSERT INTO telemetry (transfer_id, tick, robot_time_s, phase, stage, rod1_m, rod2_m, rod3_m, rod4_m, force1_n, force2_n, force3_n, force4_n, chassis_m, slewing_deg, slide_m, lift_m, body_angle_deg, pressure_peak_kpa, pressure_mean_kpa) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)")
                .bind(transfer_id)
                .bind(r.tick)
                .bind(r.robot_time_s)
                .bind(&r.phase)
                .bind(&r.stage);
            // The readings in the columns' order (a NaN is stored as NULL).
            for x in r.values() {
                q = q.bind(x);
            }
            q.execute(&mut *tx).await?;
        }
        tx.commit().await?;
        Ok(())
    }

    /// A transfer's telemetry, in tick order.
    pub async fn telemetry(&self, transfer_id: i64) -> Result<Vec<TelemetryRow>, DbError> {
        self.telemetry_page(transfer_id, None, i64::MAX).await
    }

    /// Up to `limit` of a transfer's telemetry rows after tick `after_tick` (from the first
    /// without), in tick order: a page read through the `(transfer_id, tick)` index, so a long
    /// transfer is read in bounded memory.
    pub async fn telemetry_page(
        &self,
        transfer_id: i64,
        after_tick: Option<i64>,
        limit: i64,
    ) -> Result<Vec<TelemetryRow>, DbError> {
        let rows = sqlx::query(
            "SELECT * FROM telemetry WHERE transfer_id = ? AND tick > ? ORDER BY tick LIMIT ?",
        )
        .bind(transfer_id)
        .bind(after_tick.unwrap_or(i64::MIN))
        .bind(limit)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(telemetry_row)
            .collect::<Result<_, sqlx::Error>>()
            .map_err(DbError::from)
    }

    /// Stores a batch of pressure maps in one transaction.
    pub async fn insert_pressure_maps(
        &self,
        transfer_id: i64,
        maps: &[PressureMapRow],
    ) -> Result<(), DbError> {
        self.writable()?;
        let mut tx = self.pool.begin().await?;
        for m in maps {
            sqlx::query("INSERT INTO pressure_maps (transfer_id, tick, robot_time_s, survey_stage, rows, cols, centi_kpa) VALUES (?, ?, ?, ?, ?, ?, ?)")
                .bind(transfer_id)
                .bind(m.tick)
                .bind(m.robot_time_s)
                .bind(&m.survey_stage)
                .bind(m.rows as i64)
                .bind(m.cols as i64)
                .bind(&m.centi_kpa)
                .execute(&mut *tx)
                .await?;
        }
        tx.commit().await?;
        Ok(())
    }

    /// A transfer's stored pressure maps as (tick, robot time, survey stage), in order.
    pub async fn pressure_map_times(
        &self,
        transfer_id: i64,
    ) -> Result<Vec<(i64, f64, Option<String>)>, DbError> {
        let rows = sqlx::query("SELECT tick, robot_time_s, survey_stage FROM pressure_maps WHERE transfer_id = ? ORDER BY tick")
            .bind(transfer_id)
            .fetch_all(&self.pool)
            .await?;
        rows.iter()
            .map(|r| Ok((r.try_get(0)?, r.try_get(1)?, r.try_get(2)?)))
            .collect::<Result<_, sqlx::Error>>()
            .map_err(DbError::from)
    }

    /// How many pressure maps a transfer has.
    pub async fn pressure_map_count(&self, transfer_id: i64) -> Result<i64, DbError> {
        Ok(
            sqlx::query_scalar("SELECT COUNT(*) FROM pressure_maps WHERE transfer_id = ?")
                .bind(transfer_id)
                .fetch_one(&self.pool)
                .await?,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rfc3339_formats_known_instants() {
        assert_eq!(rfc3339(0, 0), "1970-01-01T00:00:00.000Z");
        assert_eq!(rfc3339(951_782_400, 5), "2000-02-29T00:00:00.005Z");
        assert_eq!(rfc3339(1_797_076_800, 250), "2026-12-12T12:00:00.250Z");
    }

    #[tokio::test]
    async fn event_kinds_read_back_typed_and_an_unknown_stored_kind_is_an_error() {
        let dir = std::env::temp_dir().join(format!("nursebot-db-kinds-{}", std::process::id()));
        let db = Db::open(&dir.join("records.db")).await.unwrap();
        let patient = db
            .insert_patient(&crate::records::NewPatient {
                ward_code: crate::records::WardCode::parse("K1").unwrap(),
                height_mm: 1700.0,
                weight_kg: 70.0,
            })
            .await
            .unwrap();
        let t = db
            .create_transfer(
                patient.id,
                ("chair", 450.0),
                ("bed", 550.0),
                2.0,
                60.0,
                None,
            )
            .await
            .unwrap();
        db.log_event(
            Some(t),
            EventKind::Heartbeat,
            "lapse",
            &Value::Null,
            None,
            Some(1.0),
        )
        .await
        .unwrap();
        db.log_phase(Some(t), "lift", "approach", 2.0, None, &now_rfc3339())
            .await
            .unwrap();
        // The stored text is the kind's name, as before the kinds were typed.
        let stored: Vec<String> =
            sqlx::query_scalar("SELECT kind FROM events WHERE transfer_id = ? ORDER BY id")
                .bind(t)
                .fetch_all(&db.pool)
                .await
                .unwrap();
        assert_eq!(stored, ["heartbeat", "phase"]);
        let kinds: Vec<EventKind> = db.events(t).await.unwrap().iter().map(|e| e.kind).collect();
        assert_eq!(kinds, [EventKind::Heartbeat, EventKind::Phase]);
        sqlx::query("INSERT INTO events (transfer_id, kind, name, detail, created_at) VALUES (?, 'melt', 'x', '{}', ?)")
            .bind(t)
            .bind(now_rfc3339())
            .execute(&db.pool)
            .await
            .unwrap();
        let e = db.events(t).await.unwrap_err().to_string();
        assert!(e.contains("`melt` is not an event kind"), "{e}");
        db.close().await;
        let _ = std::fs::remove_dir_all(&dir);
    }
}
