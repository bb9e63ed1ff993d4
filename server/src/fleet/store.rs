//! The fleet store on PostgreSQL: migrations (migrations-fleet/), fleet tokens, the idempotent,
//! in-order ingest of a robot's batch in one transaction, and the review queries across robots.
//!
//! The review queries take the robot's own filter type ([`TransferFilter`]) plus a robot, so the
//! same validated filters serve both stores; they are written as the method set a store-neutral
//! records trait needs (list transfers with a total, surveys over a filter), with the robot id as
//! part of each row's key.

use super::wire::{self, Ack, Batch, Positions, RECORD_TABLES, TELEMETRY_VALUE_COLUMNS};
use crate::db::{SurveyRow, TransferFilter, TransferRow};
use crate::records::{ComfortLevel, ComfortReport, EventKind, SURVEY_FIELDS, TransferDetail};
use sqlx::FromRow;
use sqlx::postgres::{PgPool, PgPoolOptions};
use sqlx::{Postgres, Row, Transaction};

/// Connections each fleet server keeps to PostgreSQL (several servers share one database).
pub const POOL_CONNECTIONS: u32 = 16;
/// How long a request waits for a free connection before it fails (and the robot retries).
pub const ACQUIRE_TIMEOUT_MS: u64 = 5_000;
/// How long `fleet serve` keeps trying, at start, to reach a PostgreSQL that refuses or times
/// out (still starting, restarting, or slow under load) before it gives up. A server started
/// with its database (a service manager, a container) should wait for it, not exit.
pub const CONNECT_WAIT_S: u64 = 60;
/// The pause between two of those tries.
pub const CONNECT_RETRY_MS: u64 = 500;

/// A fleet store failure.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum StoreError {
    /// PostgreSQL failed or could not be reached.
    #[error("fleet database: {0}")]
    Db(#[from] sqlx::Error),
    /// The fleet schema could not be brought up to date.
    #[error("fleet migrations: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// A batch was refused; nothing was stored. The text names the field and the rule.
    #[error("{0}")]
    Refused(String),
    /// A batch did not continue from the stored positions (a replay, or a gap); nothing was
    /// stored, and the robot resumes from the positions given.
    #[error("{reason}")]
    OutOfOrder {
        /// Why.
        reason: String,
        /// What the fleet has accepted.
        positions: Positions,
    },
    /// No such token.
    #[error("no active fleet token with id {0}")]
    NoToken(i64),
}

impl StoreError {
    /// Whether PostgreSQL could not be reached or cut the session (a restart or failover closes
    /// every session; a backend killed mid-query; no free connection in time): nothing was
    /// decided, and the same request on a fresh connection may well succeed. Such a failure is
    /// a 503 to the caller, not a 500.
    pub fn is_unavailable(&self) -> bool {
        match self {
            Self::Db(e) | Self::Migrate(sqlx::migrate::MigrateError::Execute(e)) => unavailable(e),
            _ => false,
        }
    }
}

/// See [`StoreError::is_unavailable`]. SQLSTATE classes 08 (connection exception) and 57P
/// (operator intervention: admin or crash shutdown, cannot connect now), and 53300 (too many
/// connections: a killed client's sessions not yet gone).
fn unavailable(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::Io(_)
        | sqlx::Error::Tls(_)
        | sqlx::Error::Protocol(_)
        | sqlx::Error::PoolTimedOut
        | sqlx::Error::PoolClosed => true,
        sqlx::Error::Database(d) => d
            .code()
            .is_some_and(|c| c.starts_with("08") || c.starts_with("57P") || c == "53300"),
        _ => false,
    }
}

/// A fleet token's role.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum FleetRole {
    /// Pushes one robot's records.
    Robot,
    /// Reads the review API.
    Reviewer,
    /// Reads the review API (and, later, manages tokens over the API).
    Admin,
}

impl FleetRole {
    /// Its name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Robot => "robot",
            Self::Reviewer => "reviewer",
            Self::Admin => "admin",
        }
    }

    /// Parses a name.
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "robot" => Some(Self::Robot),
            "reviewer" => Some(Self::Reviewer),
            "admin" => Some(Self::Admin),
            _ => None,
        }
    }
}

/// Who a token belongs to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FleetCaller {
    /// Token id.
    pub id: i64,
    /// Holder.
    pub name: String,
    /// Role.
    pub role: FleetRole,
    /// The robot, for a robot token.
    pub robot_id: Option<String>,
}

/// A listed token (never the token itself).
#[derive(Debug, Clone, PartialEq, Eq, FromRow)]
pub struct TokenInfo {
    /// Id.
    pub id: i64,
    /// Holder.
    pub name: String,
    /// Role name.
    pub role: String,
    /// The robot of a robot token.
    pub robot_id: Option<String>,
    /// Whether revoked.
    pub revoked: bool,
}

/// A robot as the fleet knows it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct RobotInfo {
    /// Robot id.
    pub robot_id: String,
    /// Last push, RFC 3339 (None: never).
    pub last_contact_at: Option<String>,
    /// What has been accepted.
    pub positions: Positions,
    /// The robot's status at its last push.
    pub status: serde_json::Value,
    /// Transfers stored.
    pub transfers: i64,
}

/// A transfer of some robot (read from `SELECT *, local_id AS id`: the robot's own id).
#[derive(Debug, Clone, PartialEq, FromRow)]
pub struct FleetTransfer {
    /// The robot.
    pub robot_id: String,
    /// The transfer, with the robot's own ids.
    #[sqlx(flatten)]
    pub row: TransferRow,
}

/// A survey of some robot.
#[derive(Debug, Clone, PartialEq, FromRow)]
pub struct FleetSurvey {
    /// The robot.
    pub robot_id: String,
    /// The survey, with the robot's own ids.
    #[sqlx(flatten)]
    pub row: SurveyRow,
}

/// The fleet store.
#[derive(Debug, Clone)]
pub struct FleetStore {
    pool: PgPool,
}

/// Columns of each record table as the robot sends them (besides robot_id); the mutable tables
/// (patients, transfers: a transfer's outcome and end change) take the newest version.
fn record_columns(table: &str) -> Option<(&'static str, &'static str, bool)> {
    // (columns, conflict key, mutable)
    Some(match table {
        "patients" => (
            "local_id, ward_code, height_mm, weight_kg, created_at, updated_at",
            "robot_id, local_id",
            true,
        ),
        "transfers" => (
            "local_id, patient_id, from_kind, from_seat_mm, to_kind, to_seat_mm, distance_m, \
             planned_duration_s, outcome, started_by, started_at, ended_at",
            "robot_id, local_id",
            true,
        ),
        "events" => (
            "local_id, transfer_id, kind, name, detail, user_id, robot_time_s, created_at",
            "robot_id, local_id",
            false,
        ),
        "stage_summaries" => (
            "transfer_id, stage, start_s, end_s, max_force_n, min_force_n, body_angle_min_deg, \
             body_angle_max_deg",
            "robot_id, transfer_id, stage",
            false,
        ),
        "pressure_summaries" => (
            "transfer_id, survey_stage, peak_kpa, min_kpa, max_variation_kpa, mean_rate_kpa_s, maps",
            "robot_id, transfer_id, survey_stage",
            true,
        ),
        "surveys" => (
            "transfer_id, nurse_id, starting, lifting, steady, lowering, overall, comment, \
             submitted_at",
            "robot_id, transfer_id",
            false,
        ),
        "audit_chain" => (
            "seq, record_table, record_id, record_hash, prev_hash, hash",
            "robot_id, seq",
            false,
        ),
        _ => return None,
    })
}

/// The key columns of a record row (besides robot_id), to keep one version per key in a batch.
fn record_key(table: &str, row: &serde_json::Value) -> String {
    let (_, key, _) = record_columns(table).unwrap_or(("", "", false));
    key.split(", ")
        .skip(1)
        .map(|k| row.get(k).map(ToString::to_string).unwrap_or_default())
        .collect::<Vec<_>>()
        .join("\u{1f}")
}

/// `WHERE` text over a transfer filter and a robot, with `$n` placeholders from `first`; the
/// values, in order, as text (PostgreSQL casts each where the column needs it).
fn filter_sql(
    f: &TransferFilter,
    robot: Option<&str>,
    prefix: &str,
    first: usize,
) -> (String, Vec<String>) {
    let mut clauses = Vec::new();
    let mut binds = Vec::new();
    let mut n = first;
    let mut push = |clause: String, value: String| {
        clauses.push(clause);
        binds.push(value);
    };
    if let Some(r) = robot {
        push(format!("{prefix}robot_id = ${n}"), r.to_string());
        n += 1;
    }
    if let Some(p) = f.patient_id {
        push(format!("{prefix}patient_id = ${n}::bigint"), p.to_string());
        n += 1;
    }
    if let Some(s) = &f.since {
        push(format!("{prefix}started_at >= ${n}"), s.clone());
        n += 1;
    }
    if let Some(u) = &f.until {
        push(format!("{prefix}started_at < ${n}"), u.clone());
        n += 1;
    }
    if let Some(o) = &f.outcome {
        push(format!("{prefix}outcome = ${n}"), o.name().to_string());
    }
    let sql = if clauses.is_empty() {
        String::new()
    } else {
        format!(" WHERE {}", clauses.join(" AND "))
    };
    (sql, binds)
}

impl FleetStore {
    /// Connects and brings the schema up to date (migrations take PostgreSQL's advisory lock, so
    /// several fleet servers starting at once migrate once), waiting up to [`CONNECT_WAIT_S`]
    /// for a PostgreSQL that is unreachable; see [`Self::connect_within`].
    pub async fn connect(url: &str) -> Result<Self, StoreError> {
        Self::connect_within(url, std::time::Duration::from_secs(CONNECT_WAIT_S)).await
    }

    /// [`Self::connect`], waiting at most `wait`: while PostgreSQL is unreachable
    /// ([`StoreError::is_unavailable`]) it tries again every [`CONNECT_RETRY_MS`], logging each
    /// failed try; any other failure (a bad URL, a refused password, a migration that fails)
    /// ends it at once. A zero `wait` tries once.
    pub async fn connect_within(url: &str, wait: std::time::Duration) -> Result<Self, StoreError> {
        let give_up = tokio::time::Instant::now() + wait;
        let mut attempt = 1u32;
        loop {
            match Self::connect_once(url).await {
                Err(e) if e.is_unavailable() && tokio::time::Instant::now() < give_up => {
                    tracing::warn!(attempt, error = %e, "the fleet database is not reachable yet; trying again");
                    tokio::time::sleep(std::time::Duration::from_millis(CONNECT_RETRY_MS)).await;
                    attempt += 1;
                }
                done => return done,
            }
        }
    }

    async fn connect_once(url: &str) -> Result<Self, StoreError> {
        let pool = PgPoolOptions::new()
            .max_connections(POOL_CONNECTIONS)
            .acquire_timeout(std::time::Duration::from_millis(ACQUIRE_TIMEOUT_MS))
            .connect(url)
            .await?;
        if let Err(e) = sqlx::migrate!("../migrations-fleet").run(&pool).await {
            pool.close().await;
            return Err(e.into());
        }
        Ok(Self { pool })
    }

    /// The pool (benchmarks load data through it).
    pub fn pool(&self) -> &PgPool {
        &self.pool
    }

    /// Closes the pool.
    pub async fn close(&self) {
        self.pool.close().await;
    }

    // --- tokens --------------------------------------------------------------------------------

    /// Creates a token and returns it (shown once; only its hash is stored). A robot token
    /// registers its robot.
    pub async fn create_token(
        &self,
        name: &str,
        role: FleetRole,
        robot_id: Option<&str>,
    ) -> Result<String, StoreError> {
        match (role, robot_id) {
            (FleetRole::Robot, None) => {
                return Err(StoreError::Refused(
                    "a robot token needs the robot's id (--robot)".into(),
                ));
            }
            (FleetRole::Robot, Some(id)) if !wire::valid_robot_id(id) => {
                return Err(StoreError::Refused(format!(
                    "robot id `{id}` must be 1–{} characters of A–Z a–z 0–9 . _ -",
                    wire::MAX_ROBOT_ID_LEN
                )));
            }
            (FleetRole::Reviewer | FleetRole::Admin, Some(_)) => {
                return Err(StoreError::Refused(
                    "only a robot token names a robot (--robot)".into(),
                ));
            }
            _ => {}
        }
        let token = crate::auth::new_token()
            .map_err(|e| StoreError::Refused(format!("no random token: {e}")))?;
        let mut tx = self.pool.begin().await?;
        if let Some(id) = robot_id {
            sqlx::query("INSERT INTO robots (robot_id) VALUES ($1) ON CONFLICT DO NOTHING")
                .bind(id)
                .execute(&mut *tx)
                .await?;
        }
        sqlx::query(
            "INSERT INTO tokens (name, role, robot_id, token_hash) VALUES ($1, $2, $3, $4)",
        )
        .bind(name)
        .bind(role.name())
        .bind(robot_id)
        .bind(crate::auth::hash_token(&token))
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(token)
    }

    /// Revokes a token by id.
    pub async fn revoke_token(&self, id: i64) -> Result<(), StoreError> {
        let done = sqlx::query(
            "UPDATE tokens SET revoked_at = now() WHERE id = $1 AND revoked_at IS NULL",
        )
        .bind(id)
        .execute(&self.pool)
        .await?;
        if done.rows_affected() == 0 {
            return Err(StoreError::NoToken(id));
        }
        Ok(())
    }

    /// Every token (never the tokens themselves).
    pub async fn list_tokens(&self) -> Result<Vec<TokenInfo>, StoreError> {
        Ok(sqlx::query_as(
            "SELECT id, name, role, robot_id, revoked_at IS NOT NULL AS revoked FROM tokens ORDER BY id",
        )
        .fetch_all(&self.pool)
        .await?)
    }

    /// The active token with this text, if any.
    pub async fn caller(&self, token: &str) -> Result<Option<FleetCaller>, StoreError> {
        let row = sqlx::query(
            "SELECT id, name, role, robot_id FROM tokens WHERE token_hash = $1 AND revoked_at IS NULL",
        )
        .bind(crate::auth::hash_token(token))
        .fetch_optional(&self.pool)
        .await?;
        let Some(r) = row else { return Ok(None) };
        let role: String = r.try_get("role")?;
        Ok(FleetRole::parse(&role).map(|role| FleetCaller {
            id: r.try_get("id").unwrap_or_default(),
            name: r.try_get("name").unwrap_or_default(),
            role,
            robot_id: r.try_get("robot_id").unwrap_or_default(),
        }))
    }

    // --- ingest --------------------------------------------------------------------------------

    /// The positions accepted for a robot.
    pub async fn positions(&self, robot_id: &str) -> Result<Positions, StoreError> {
        let row = sqlx::query(
            "SELECT records_position, telemetry_transfer, telemetry_tick, maps_transfer, maps_tick \
             FROM robots WHERE robot_id = $1",
        )
        .bind(robot_id)
        .fetch_optional(&self.pool)
        .await?;
        match row {
            Some(r) => Ok(Positions::from_row(&r)?),
            None => Err(StoreError::Refused(format!(
                "robot `{robot_id}` is not registered"
            ))),
        }
    }

    /// Stores a batch in one transaction, or nothing: the robot's row is locked (several fleet
    /// servers may take pushes of one robot), the batch must continue from the stored positions,
    /// rows already stored are kept as they are (immutable tables) or replaced by the newer
    /// version (patients, transfers, pressure summaries), and the new positions are stored with
    /// them. Returns the new positions.
    pub async fn ingest(&self, batch: &Batch) -> Result<Ack, StoreError> {
        check_shape(batch)?;
        let mut tx = self.pool.begin().await?;
        let row = sqlx::query(
            "SELECT records_position, telemetry_transfer, telemetry_tick, maps_transfer, maps_tick \
             FROM robots WHERE robot_id = $1 FOR UPDATE",
        )
        .bind(&batch.robot_id)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(row) = row else {
            return Err(StoreError::Refused(format!(
                "robot `{}` is not registered",
                batch.robot_id
            )));
        };
        let stored = Positions::from_row(&row)?;
        if batch.after != stored {
            let reason = if batch.after.records < stored.records
                || batch.after.telemetry < stored.telemetry
                || batch.after.maps < stored.maps
            {
                "replayed: the batch starts before what is already stored"
            } else {
                "gap: the batch starts after what is stored"
            };
            return Err(StoreError::OutOfOrder {
                reason: format!("{reason} (after {:?}, stored {stored:?})", batch.after),
                positions: stored,
            });
        }
        let mut next = stored;
        if let Some(last) = batch.records.last() {
            insert_records(&mut tx, batch).await?;
            next.records = last.seq;
        }
        if !batch.telemetry.is_empty() {
            insert_telemetry(&mut tx, &batch.robot_id, &batch.telemetry).await?;
            let n = batch.telemetry.len() - 1;
            next.telemetry = (batch.telemetry.transfer_id[n], batch.telemetry.tick[n]);
        }
        if let Some(last) = batch.maps.last() {
            insert_maps(&mut tx, &batch.robot_id, &batch.maps).await?;
            next.maps = (last.transfer_id, last.tick);
        }
        sqlx::query(
            "UPDATE robots SET records_position = $2, telemetry_transfer = $3, telemetry_tick = $4, \
             maps_transfer = $5, maps_tick = $6, last_contact_at = now(), status = $7 \
             WHERE robot_id = $1",
        )
        .bind(&batch.robot_id)
        .bind(next.records)
        .bind(next.telemetry.0)
        .bind(next.telemetry.1)
        .bind(next.maps.0)
        .bind(next.maps.1)
        .bind(&batch.status)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(Ack {
            positions: next,
            error: None,
        })
    }

    // --- review --------------------------------------------------------------------------------

    /// Transfers matching a filter (and a robot), newest first (by start, then robot and id),
    /// with the total count.
    pub async fn list_transfers(
        &self,
        f: &TransferFilter,
        robot: Option<&str>,
        limit: i64,
        offset: i64,
    ) -> Result<(Vec<FleetTransfer>, i64), StoreError> {
        let (clause, binds) = filter_sql(f, robot, "", 1);
        let n = binds.len();
        let sql = format!(
            "SELECT *, local_id AS id FROM transfers{clause} ORDER BY started_at DESC, robot_id, \
             local_id DESC LIMIT ${} OFFSET ${}",
            n + 1,
            n + 2
        );
        // Only fixed clause text is formatted in; every value is bound.
        let mut q = sqlx::query_as(sqlx::AssertSqlSafe(sql));
        for b in &binds {
            q = q.bind(b);
        }
        let rows = q.bind(limit).bind(offset).fetch_all(&self.pool).await?;
        let mut c = sqlx::query_scalar::<_, i64>(sqlx::AssertSqlSafe(format!(
            "SELECT COUNT(*) FROM transfers{clause}"
        )));
        for b in &binds {
            c = c.bind(b);
        }
        let total = c.fetch_one(&self.pool).await?;
        Ok((rows, total))
    }

    /// Surveys of the transfers matching a filter (and a robot), by robot and transfer.
    pub async fn surveys(
        &self,
        f: &TransferFilter,
        robot: Option<&str>,
    ) -> Result<Vec<FleetSurvey>, StoreError> {
        let (clause, binds) = filter_sql(f, robot, "t.", 1);
        let sql = format!(
            "SELECT s.* FROM surveys s JOIN transfers t ON t.robot_id = s.robot_id AND \
             t.local_id = s.transfer_id{clause} ORDER BY s.robot_id, s.transfer_id"
        );
        // Only fixed clause text is formatted in; every value is bound.
        let mut q = sqlx::query_as(sqlx::AssertSqlSafe(sql));
        for b in &binds {
            q = q.bind(b);
        }
        Ok(q.fetch_all(&self.pool).await?)
    }

    /// The comfort report over a filter (and a robot), counted in PostgreSQL: one pass over the
    /// surveys with a count per question and level, so the fleet never ships every survey to
    /// the server to count them.
    pub async fn comfort_report(
        &self,
        f: &TransferFilter,
        robot: Option<&str>,
    ) -> Result<ComfortReport, StoreError> {
        // With no condition on the transfer (only a robot, or nothing), the surveys are counted
        // alone: every survey's transfer is in the store, since a robot's outbox sends a
        // transfer before its survey and a batch is stored whole. This spares the whole-fleet
        // report a join with every transfer.
        let transfer_free =
            f.patient_id.is_none() && f.since.is_none() && f.until.is_none() && f.outcome.is_none();
        let (from, (clause, binds)) = if transfer_free {
            ("surveys s", filter_sql(f, robot, "s.", 1))
        } else {
            (
                "surveys s JOIN transfers t ON t.robot_id = s.robot_id AND t.local_id = s.transfer_id",
                filter_sql(f, robot, "t.", 1),
            )
        };
        let counts: Vec<String> = SURVEY_FIELDS
            .iter()
            .flat_map(|q| {
                ComfortLevel::ALL
                    .iter()
                    .map(move |l| format!("COUNT(*) FILTER (WHERE s.{q} = '{}')", l.name()))
            })
            .collect();
        // Only fixed question and level names and the clause text are formatted in; every
        // value is bound.
        let sql = format!("SELECT COUNT(*), {} FROM {from}{clause}", counts.join(", "));
        let mut q = sqlx::query(sqlx::AssertSqlSafe(sql));
        for b in &binds {
            q = q.bind(b);
        }
        let row = q.fetch_one(&self.pool).await?;
        let count = |i: usize| -> Result<u64, sqlx::Error> {
            Ok(u64::try_from(row.try_get::<i64, _>(i)?).unwrap_or(0))
        };
        let mut per = [[0u64; 4]; 5];
        for (qi, levels) in per.iter_mut().enumerate() {
            for (li, n) in levels.iter_mut().enumerate() {
                *n = count(1 + qi * ComfortLevel::ALL.len() + li)?;
            }
        }
        Ok(ComfortReport::from_counts(count(0)?, &per))
    }

    /// One robot's transfer with its summaries, faults, phases, recorder gaps and survey: the
    /// robot's own detail ([`TransferDetail`]) read from the fleet's copy of its records, with
    /// the robot's queries translated (`json_extract` → `->>`, the event order by local id);
    /// `None` when the fleet has no such transfer of that robot.
    pub async fn transfer_detail(
        &self,
        robot: &str,
        id: i64,
    ) -> Result<Option<TransferDetail>, StoreError> {
        let Some(t) = sqlx::query_as::<_, FleetTransfer>(
            "SELECT *, local_id AS id FROM transfers WHERE robot_id = $1 AND local_id = $2",
        )
        .bind(robot)
        .bind(id)
        .fetch_optional(&self.pool)
        .await?
        else {
            return Ok(None);
        };
        // The rows of this transfer a query reads: `$1` the robot, `$2` the transfer and, when
        // given, `$3` an event kind.
        macro_rules! rows {
            ($sql:expr $(, $kind:expr)?) => {
                sqlx::query_as($sql)
                    .bind(robot)
                    .bind(id)
                    $(.bind($kind.name()))?
                    .fetch_all(&self.pool)
                    .await?
            };
        }
        let phases = rows!(
            "SELECT name AS phase, robot_time_s, created_at AS at FROM events \
             WHERE robot_id = $1 AND transfer_id = $2 AND kind = $3 ORDER BY local_id",
            EventKind::Phase
        );
        let faults = rows!(
            "SELECT name AS code, (detail->>'rod')::bigint AS rod, robot_time_s, \
             detail->>'advice' AS advice, created_at AS at FROM events \
             WHERE robot_id = $1 AND transfer_id = $2 AND kind = $3 ORDER BY local_id",
            EventKind::Fault
        );
        let gaps = rows!(
            "SELECT name AS stream, (detail->>'dropped')::bigint AS dropped, \
             (detail->>'from_s')::float8 AS from_s, (detail->>'to_s')::float8 AS to_s FROM events \
             WHERE robot_id = $1 AND transfer_id = $2 AND kind = $3 ORDER BY local_id",
            EventKind::RecordGap
        );
        let stages = rows!(
            "SELECT * FROM stage_summaries WHERE robot_id = $1 AND transfer_id = $2 ORDER BY start_s"
        );
        // The robot reads these through its (transfer_id, survey_stage) key, so in stage-name
        // order; the same order here.
        let pressure = rows!(
            "SELECT * FROM pressure_summaries WHERE robot_id = $1 AND transfer_id = $2 \
             ORDER BY survey_stage"
        );
        let survey =
            sqlx::query_as("SELECT * FROM surveys WHERE robot_id = $1 AND transfer_id = $2")
                .bind(robot)
                .bind(id)
                .fetch_optional(&self.pool)
                .await?;
        Ok(Some(TransferDetail {
            transfer: (&t.row).into(),
            gaps,
            stages,
            pressure,
            faults,
            phases,
            survey,
        }))
    }

    /// Every robot with its last contact, positions and status.
    pub async fn robots(&self) -> Result<Vec<RobotInfo>, StoreError> {
        let rows = sqlx::query(
            "SELECT r.*, to_char(r.last_contact_at AT TIME ZONE 'UTC', \
             'YYYY-MM-DD\"T\"HH24:MI:SS.MS\"Z\"') AS contact, \
             (SELECT COUNT(*) FROM transfers t WHERE t.robot_id = r.robot_id) AS transfers \
             FROM robots r ORDER BY r.robot_id",
        )
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| {
                Ok(RobotInfo {
                    robot_id: r.try_get("robot_id")?,
                    last_contact_at: r.try_get("contact")?,
                    positions: Positions::from_row(r)?,
                    status: r.try_get("status")?,
                    transfers: r.try_get("transfers")?,
                })
            })
            .collect::<Result<_, sqlx::Error>>()
            .map_err(StoreError::from)
    }
}

/// Refuses a batch that is malformed in itself, naming the field and the limit.
fn check_shape(b: &Batch) -> Result<(), StoreError> {
    let refuse = |m: String| Err(StoreError::Refused(m));
    if !wire::valid_robot_id(&b.robot_id) {
        return refuse(format!(
            "robot_id must be 1–{} characters of A–Z a–z 0–9 . _ -",
            wire::MAX_ROBOT_ID_LEN
        ));
    }
    for (what, len, max) in [
        ("records", b.records.len(), wire::MAX_BATCH_RECORDS),
        ("telemetry", b.telemetry.len(), wire::MAX_BATCH_TELEMETRY),
        ("maps", b.maps.len(), wire::MAX_BATCH_MAPS),
    ] {
        if len > max {
            let rows = if what == "telemetry" { " rows" } else { "" };
            return refuse(format!("{what}: at most {max}{rows} per batch"));
        }
    }
    let mut prev = b.after.records;
    for r in &b.records {
        if r.seq <= prev {
            return refuse(format!("records: seq {} does not follow {prev}", r.seq));
        }
        prev = r.seq;
        if !RECORD_TABLES.contains(&r.table.as_str()) {
            return refuse(format!(
                "records: table `{}` is not one of {RECORD_TABLES:?}",
                r.table
            ));
        }
        if !r.row.is_object() {
            return refuse(format!("records: seq {}: row must be a JSON object", r.seq));
        }
    }
    let t = &b.telemetry;
    let n = t.len();
    if t.transfer_id.len() != n
        || t.robot_time_s.len() != n
        || t.phase.len() != n
        || t.stage.len() != n
        || t.values.len() != TELEMETRY_VALUE_COLUMNS.len() && n > 0
        || t.values.iter().any(|v| v.len() != n)
    {
        return refuse(format!(
            "telemetry: every column needs one value per row, and values {} columns",
            TELEMETRY_VALUE_COLUMNS.len()
        ));
    }
    let mut prev = b.after.telemetry;
    for i in 0..n {
        let key = (t.transfer_id[i], t.tick[i]);
        if key <= prev {
            return refuse(format!("telemetry: key {key:?} does not follow {prev:?}"));
        }
        prev = key;
    }
    let mut prev = b.after.maps;
    for m in &b.maps {
        let key = (m.transfer_id, m.tick);
        if key <= prev {
            return refuse(format!("maps: key {key:?} does not follow {prev:?}"));
        }
        prev = key;
        let bytes = i64::from(m.rows) * i64::from(m.cols) * 2;
        if m.rows < 0 || m.cols < 0 || m.centi_kpa_hex.len() as i64 != bytes * 2 {
            return refuse(format!(
                "maps: key {key:?}: centi_kpa_hex must hold rows × cols × 2 bytes"
            ));
        }
    }
    Ok(())
}

async fn insert_records(
    tx: &mut Transaction<'_, Postgres>,
    batch: &Batch,
) -> Result<(), StoreError> {
    for table in RECORD_TABLES {
        let Some((columns, key, mutable)) = record_columns(table) else {
            continue;
        };
        // One version per key: the newest (a transfer updated twice in one batch).
        let mut rows: Vec<&serde_json::Value> = Vec::new();
        let mut seen = std::collections::HashMap::new();
        for r in batch.records.iter().filter(|r| r.table == table) {
            match seen.entry(record_key(table, &r.row)) {
                std::collections::hash_map::Entry::Occupied(e) => rows[*e.get()] = &r.row,
                std::collections::hash_map::Entry::Vacant(e) => {
                    e.insert(rows.len());
                    rows.push(&r.row);
                }
            }
        }
        if rows.is_empty() {
            continue;
        }
        let on_conflict = if mutable {
            let set: Vec<String> = columns
                .split(", ")
                .map(|c| format!("{c} = EXCLUDED.{c}"))
                .collect();
            format!("DO UPDATE SET {}, received_at = now()", set.join(", "))
        } else {
            "DO NOTHING".to_string()
        };
        // Only fixed table and column names are formatted in; the rows are one bound JSON array.
        let sql = format!(
            "INSERT INTO {table} (robot_id, {columns}) SELECT $1, {columns} FROM \
             jsonb_populate_recordset(NULL::{table}, $2) ON CONFLICT ({key}) {on_conflict}"
        );
        sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(&batch.robot_id)
            .bind(serde_json::Value::Array(
                rows.into_iter().cloned().collect(),
            ))
            .execute(&mut **tx)
            .await
            .map_err(|e| match e {
                // A row whose fields do not fit the table is the robot's input, not our fault.
                sqlx::Error::Database(d) => StoreError::Refused(format!(
                    "records: a `{table}` row does not fit the table: {}",
                    d.message()
                )),
                e => StoreError::Db(e),
            })?;
    }
    Ok(())
}

/// Loads a batch's telemetry inside the ingest transaction with `COPY … FROM STDIN`.
///
/// No row of it can be stored already: its keys all follow the robot's stored telemetry
/// position (checked under the robot's row lock), and a telemetry row is only ever stored in the
/// transaction that moves that position to or past its key. So COPY, which has no conflict
/// clause, keeps the dedup. Should a row be there anyway (a store edited by hand), the unique
/// key refuses the COPY, which is rolled back to a savepoint, and the rows go in through
/// [`insert_telemetry_unnest`]'s `ON CONFLICT DO NOTHING` instead.
async fn insert_telemetry(
    tx: &mut Transaction<'_, Postgres>,
    robot_id: &str,
    t: &wire::TelemetryColumns,
) -> Result<(), StoreError> {
    sqlx::query("SAVEPOINT telemetry_copy")
        .execute(&mut **tx)
        .await?;
    match copy_telemetry(tx, robot_id, t).await {
        Ok(()) => {
            sqlx::query("RELEASE SAVEPOINT telemetry_copy")
                .execute(&mut **tx)
                .await?;
            Ok(())
        }
        Err(sqlx::Error::Database(d)) if d.code().as_deref() == Some(UNIQUE_VIOLATION) => {
            tracing::warn!(
                robot = %robot_id,
                "fleet: telemetry already stored past the robot's position; inserting around it"
            );
            sqlx::query("ROLLBACK TO SAVEPOINT telemetry_copy")
                .execute(&mut **tx)
                .await?;
            insert_telemetry_unnest(tx, robot_id, t).await
        }
        Err(e) => Err(e.into()),
    }
}

/// PostgreSQL's SQLSTATE for a duplicate key.
const UNIQUE_VIOLATION: &str = "23505";

/// Appends `s` as a field of COPY's text format (backslash, tab, newline and carriage return
/// escaped).
fn copy_field(out: &mut String, s: &str) {
    for c in s.chars() {
        match c {
            '\\' => out.push_str("\\\\"),
            '\t' => out.push_str("\\t"),
            '\n' => out.push_str("\\n"),
            '\r' => out.push_str("\\r"),
            c => out.push(c),
        }
    }
}

/// COPY's text for a batch's telemetry, one line per row in the table's column order. Numbers
/// are Rust's shortest round-trip form, so PostgreSQL reads back the very same doubles.
fn telemetry_copy_text(robot_id: &str, t: &wire::TelemetryColumns) -> String {
    use std::fmt::Write as _;
    const NULL: &str = "\\N";
    let mut out = String::with_capacity(t.len() * (64 + 20 * TELEMETRY_VALUE_COLUMNS.len()));
    for i in 0..t.len() {
        copy_field(&mut out, robot_id);
        let _ = write!(
            out,
            "\t{}\t{}\t{}\t",
            t.transfer_id[i], t.tick[i], t.robot_time_s[i]
        );
        copy_field(&mut out, &t.phase[i]);
        out.push('\t');
        match &t.stage[i] {
            Some(stage) => copy_field(&mut out, stage),
            None => out.push_str(NULL),
        }
        for column in &t.values {
            out.push('\t');
            match column[i] {
                Some(v) => {
                    let _ = write!(out, "{v}");
                }
                None => out.push_str(NULL),
            }
        }
        out.push('\n');
    }
    out
}

async fn copy_telemetry(
    tx: &mut Transaction<'_, Postgres>,
    robot_id: &str,
    t: &wire::TelemetryColumns,
) -> Result<(), sqlx::Error> {
    let text = telemetry_copy_text(robot_id, t);
    let mut copy = (**tx)
        .copy_in_raw(&format!(
            "COPY telemetry (robot_id, transfer_id, tick, robot_time_s, phase, stage, {}) FROM STDIN",
            TELEMETRY_VALUE_COLUMNS.join(", ")
        ))
        .await?;
    copy.send(text.as_bytes()).await?;
    copy.finish().await?;
    Ok(())
}

/// Loads telemetry with one multi-row `INSERT … SELECT FROM UNNEST` of column arrays, skipping
/// rows already stored.
async fn insert_telemetry_unnest(
    tx: &mut Transaction<'_, Postgres>,
    robot_id: &str,
    t: &wire::TelemetryColumns,
) -> Result<(), StoreError> {
    let values: Vec<String> = (0..TELEMETRY_VALUE_COLUMNS.len())
        .map(|i| format!("${}::float8[]", i + 7))
        .collect();
    // Only fixed column names and placeholders are formatted in.
    let sql = format!(
        "INSERT INTO telemetry (robot_id, transfer_id, tick, robot_time_s, phase, stage, {}) \
         SELECT $1, * FROM UNNEST($2::int8[], $3::int8[], $4::float8[], $5::text[], $6::text[], {}) \
         ON CONFLICT (robot_id, transfer_id, tick) DO NOTHING",
        TELEMETRY_VALUE_COLUMNS.join(", "),
        values.join(", ")
    );
    let mut q = sqlx::query(sqlx::AssertSqlSafe(sql))
        .bind(robot_id)
        .bind(&t.transfer_id)
        .bind(&t.tick)
        .bind(&t.robot_time_s)
        .bind(&t.phase)
        .bind(&t.stage);
    for column in &t.values {
        q = q.bind(column);
    }
    q.execute(&mut **tx).await?;
    Ok(())
}

async fn insert_maps(
    tx: &mut Transaction<'_, Postgres>,
    robot_id: &str,
    maps: &[wire::MapRow],
) -> Result<(), StoreError> {
    let mut bytes = Vec::with_capacity(maps.len());
    for m in maps {
        bytes.push(wire::from_hex(&m.centi_kpa_hex).ok_or_else(|| {
            StoreError::Refused(format!(
                "maps: key ({}, {}): centi_kpa_hex is not hex",
                m.transfer_id, m.tick
            ))
        })?);
    }
    sqlx::query(
        "INSERT INTO pressure_maps (robot_id, transfer_id, tick, robot_time_s, survey_stage, rows, \
         cols, centi_kpa) SELECT $1, * FROM UNNEST($2::int8[], $3::int8[], $4::float8[], \
         $5::text[], $6::int4[], $7::int4[], $8::bytea[]) \
         ON CONFLICT (robot_id, transfer_id, tick) DO NOTHING",
    )
    .bind(robot_id)
    .bind(maps.iter().map(|m| m.transfer_id).collect::<Vec<_>>())
    .bind(maps.iter().map(|m| m.tick).collect::<Vec<_>>())
    .bind(maps.iter().map(|m| m.robot_time_s).collect::<Vec<_>>())
    .bind(
        maps.iter()
            .map(|m| m.survey_stage.clone())
            .collect::<Vec<_>>(),
    )
    .bind(maps.iter().map(|m| m.rows).collect::<Vec<_>>())
    .bind(maps.iter().map(|m| m.cols).collect::<Vec<_>>())
    .bind(bytes)
    .execute(&mut **tx)
    .await?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn copy_text_escapes_fields_and_keeps_nulls_and_exact_numbers() {
        let t = wire::TelemetryColumns {
            transfer_id: vec![7, 7],
            tick: vec![20, 40],
            robot_time_s: vec![0.02, 0.1 + 0.2],
            phase: vec!["lift".into(), "odd\tname\\with\nbreaks".into()],
            stage: vec![Some("lift".into()), None],
            values: (0..TELEMETRY_VALUE_COLUMNS.len())
                .map(|c| vec![Some(c as f64 * 1e-7), None])
                .collect(),
        };
        let text = telemetry_copy_text("ward3-a", &t);
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 2, "{text}");
        let first: Vec<&str> = lines[0].split('\t').collect();
        assert_eq!(first.len(), 6 + TELEMETRY_VALUE_COLUMNS.len());
        assert_eq!(&first[..6], ["ward3-a", "7", "20", "0.02", "lift", "lift"]);
        assert_eq!(first[7].parse::<f64>().ok(), Some(1e-7));
        let second: Vec<&str> = lines[1].split('\t').collect();
        assert_eq!(second.len(), 6 + TELEMETRY_VALUE_COLUMNS.len(), "{text}");
        assert_eq!(second[3].parse::<f64>().ok(), Some(0.1 + 0.2));
        assert_eq!(second[4], "odd\\tname\\\\with\\nbreaks");
        assert!(second[5..].iter().all(|v| *v == "\\N"), "{text}");
    }

    #[test]
    fn a_cut_or_unreachable_database_is_unavailable_and_a_refusal_is_not() {
        let cut = std::io::Error::new(std::io::ErrorKind::ConnectionReset, "reset by peer");
        for e in [
            StoreError::Db(sqlx::Error::Io(cut)),
            StoreError::Db(sqlx::Error::PoolTimedOut),
            StoreError::Db(sqlx::Error::Protocol("unexpected end of message".into())),
            StoreError::Migrate(sqlx::migrate::MigrateError::Execute(
                sqlx::Error::PoolTimedOut,
            )),
        ] {
            assert!(e.is_unavailable(), "{e}");
        }
        for e in [
            StoreError::Db(sqlx::Error::RowNotFound),
            StoreError::Db(sqlx::Error::ColumnNotFound("outcome".into())),
            StoreError::Refused("robot_id: not yours".into()),
            StoreError::NoToken(7),
        ] {
            assert!(!e.is_unavailable(), "{e}");
        }
    }
}
