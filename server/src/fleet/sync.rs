//! The robot's sync task (`nursebot serve --fleet-url … --fleet-token-file … --fleet-robot-id …`):
//! sends the robot's records to the fleet when it can, at least once and in order, and resumes
//! from the positions the fleet acknowledged after any outage (its own, the network's, the
//! fleet's or PostgreSQL's).
//!
//! It never blocks the robot: it runs on its own task, only reads the robot's tables (plus its
//! own two, migration 0012), and the control loop and the safety log never wait on it or on the
//! network. What is not yet sent stays in SQLite, the robot's source of truth; the backlog and the
//! last success are in [`SyncStatus`] (the REST robot state's `fleet_sync`, `/metrics`).

use super::wire::{self, Ack, Batch, MapRow, Positions, Record, TelemetryColumns};
use crate::db::Db;
use serde::Serialize;
use serde_json::{Map, Value, json};
use sqlx::sqlite::SqliteRow;
use sqlx::{Column, Row, SqlitePool, TypeInfo, ValueRef};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// How often the task looks for new records when it is up to date.
pub const SYNC_INTERVAL_MS: u64 = 1_000;
/// The first wait after a failed push; doubled on each failure up to [`MAX_BACKOFF_MS`].
pub const FIRST_BACKOFF_MS: u64 = 500;
/// The longest wait between attempts while the fleet cannot be reached.
pub const MAX_BACKOFF_MS: u64 = 10_000;
/// How long one push may take before it counts as failed (and is sent again).
pub const PUSH_TIMEOUT_MS: u64 = 30_000;
/// How often a robot with nothing to send still tells the fleet its status (an empty push), so
/// the fleet page's last contact and phase stay current; a change of status is sent at once.
pub const STATUS_INTERVAL_MS: u64 = 10_000;

/// What the fleet was last told of the robot's status, and when.
#[derive(Default)]
struct LastContact {
    at: Option<std::time::Instant>,
    status: Value,
}

impl LastContact {
    /// Whether an up-to-date robot owes the fleet its status: never told, changed, or not told
    /// for [`STATUS_INTERVAL_MS`].
    fn due(&self, status: &Value) -> bool {
        match self.at {
            None => true,
            Some(at) => {
                *status != self.status || at.elapsed() >= Duration::from_millis(STATUS_INTERVAL_MS)
            }
        }
    }
}

/// Where and as whom to sync.
#[derive(Clone, PartialEq, Eq)]
pub struct SyncConfig {
    /// The fleet server, e.g. `https://fleet.ward:8090`.
    pub url: String,
    /// The robot token (read from the token file).
    pub token: String,
    /// This robot's id on the fleet (the token's robot).
    pub robot_id: String,
    /// The certificates (DER) trusted for an `https://` fleet, from `fleet_ca`: the fleet's
    /// certificate must be one of them or be signed by one. Needed for `https://`; unused for
    /// `http://`.
    pub trusted_der: Vec<Vec<u8>>,
}

impl std::fmt::Debug for SyncConfig {
    // The token is a secret: never in a log line.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SyncConfig")
            .field("url", &self.url)
            .field("robot_id", &self.robot_id)
            .field("trusted_certificates", &self.trusted_der.len())
            .finish_non_exhaustive()
    }
}

/// The sync task's HTTP client: `http_status_as_error` off (the fleet's answers are read),
/// [`PUSH_TIMEOUT_MS`] per exchange, and for an `https://` fleet rustls (the `ring` provider)
/// trusting exactly the configured certificates, never the system's or anyone else's.
fn agent(config: &SyncConfig) -> Result<ureq::Agent, SyncError> {
    use ureq::tls::{Certificate, RootCerts, TlsConfig, TlsProvider};
    let builder = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_millis(PUSH_TIMEOUT_MS)));
    if !config.url.starts_with("https://") {
        return Ok(builder.build().into());
    }
    if config.trusted_der.is_empty() {
        return Err(SyncError::Config(
            "an https:// fleet needs fleet_ca (--fleet-ca): the certificate(s) trusted for it"
                .into(),
        ));
    }
    let roots: Vec<Certificate<'static>> = config
        .trusted_der
        .iter()
        .map(|der| Certificate::from_der(der).to_owned())
        .collect();
    let tls = TlsConfig::builder()
        .provider(TlsProvider::Rustls)
        .unversioned_rustls_crypto_provider(crate::tls::ring_provider())
        .root_certs(RootCerts::new_with_certs(&roots))
        .build();
    Ok(builder.tls_config(tls).build().into())
}

/// A failed exchange as the status shows it; a fleet whose certificate is not trusted says so
/// (and nothing was sent: the handshake fails before the request).
fn exchange_error(e: ureq::Error) -> SyncError {
    let rustls_error = match &e {
        ureq::Error::Rustls(r) => Some(r),
        ureq::Error::Io(io) => io
            .get_ref()
            .and_then(|inner| inner.downcast_ref::<rustls::Error>()),
        _ => None,
    };
    match rustls_error {
        Some(r @ rustls::Error::InvalidCertificate(_)) => SyncError::UntrustedFleet(r.to_string()),
        Some(r) => SyncError::Fleet(format!("TLS with the fleet failed: {r}")),
        None => SyncError::Fleet(e.to_string()),
    }
}

/// What the sync task has done, for the robot's state, `/metrics` and the web app.
#[derive(Debug, Clone, Default, PartialEq, Serialize, utoipa::ToSchema)]
pub struct SyncSnapshot {
    /// Whether a fleet is configured.
    pub enabled: bool,
    /// The fleet's URL.
    pub fleet_url: Option<String>,
    /// This robot's id on the fleet.
    pub robot_id: Option<String>,
    /// Records (outbox entries) not yet acknowledged.
    pub backlog_records: i64,
    /// Telemetry rows not yet acknowledged.
    pub backlog_telemetry: i64,
    /// Pressure maps not yet acknowledged.
    pub backlog_maps: i64,
    /// When a push was last acknowledged (RFC 3339).
    pub last_success_at: Option<String>,
    /// The last failure, if the last attempt failed.
    pub last_error: Option<String>,
    /// Batches of records acknowledged since the server started (status-only pushes not counted).
    pub batches_sent: u64,
    /// When a push was last acknowledged since the server started, Unix seconds.
    #[serde(skip)]
    pub last_success_unix_s: Option<f64>,
}

/// The shared status.
#[derive(Debug, Default)]
pub struct SyncStatus {
    inner: Mutex<SyncSnapshot>,
}

impl SyncStatus {
    /// A copy of the status now.
    pub fn snapshot(&self) -> SyncSnapshot {
        self.inner.lock().map(|s| s.clone()).unwrap_or_default()
    }

    fn update(&self, f: impl FnOnce(&mut SyncSnapshot)) {
        if let Ok(mut s) = self.inner.lock() {
            f(&mut s);
        }
    }

    /// The status for the robot's state: `None` when no fleet is configured.
    pub fn for_state(&self) -> Option<SyncSnapshot> {
        let s = self.snapshot();
        s.enabled.then_some(s)
    }

    /// The status as Prometheus text lines.
    pub fn metrics(&self) -> String {
        let s = self.snapshot();
        if !s.enabled {
            return String::new();
        }
        let last = s.last_success_unix_s.unwrap_or(0.0);
        format!(
            "# HELP nursebot_fleet_backlog Records not yet acknowledged by the fleet, by stream.\n\
             # TYPE nursebot_fleet_backlog gauge\n\
             nursebot_fleet_backlog{{stream=\"records\"}} {}\n\
             nursebot_fleet_backlog{{stream=\"telemetry\"}} {}\n\
             nursebot_fleet_backlog{{stream=\"maps\"}} {}\n\
             # HELP nursebot_fleet_last_success_seconds When the fleet last acknowledged a push (Unix time; 0: not since start).\n\
             # TYPE nursebot_fleet_last_success_seconds gauge\n\
             nursebot_fleet_last_success_seconds {last}\n\
             # HELP nursebot_fleet_batches_total Batches the fleet acknowledged since start.\n\
             # TYPE nursebot_fleet_batches_total counter\n\
             nursebot_fleet_batches_total {}\n",
            s.backlog_records, s.backlog_telemetry, s.backlog_maps, s.batches_sent
        )
    }
}

/// A sync failure (the task retries; nothing is lost).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SyncError {
    /// The robot's database failed.
    #[error("robot database: {0}")]
    Db(#[from] sqlx::Error),
    /// The fleet could not be reached or answered with an error.
    #[error("fleet: {0}")]
    Fleet(String),
    /// The fleet presented a certificate the robot does not trust; the handshake was refused
    /// before anything (the token included) was sent.
    #[error(
        "fleet: its TLS certificate is not trusted ({0}); nothing was sent. fleet_ca \
         (--fleet-ca) must hold the fleet's certificate or the authority that signed it"
    )]
    UntrustedFleet(String),
    /// The sync cannot run as configured.
    #[error("fleet sync configuration: {0}")]
    Config(String),
}

/// Turns the outbox on (filling it with the records already stored, on a first enable), so
/// every synced row from now on is noted in the row's own transaction.
pub async fn enable(db: &Db) -> Result<(), SyncError> {
    let mut tx = db.pool().begin().await?;
    // Take the write lock first: a read first would fail to upgrade if the robot wrote between.
    sqlx::query("UPDATE fleet_sync SET enabled = enabled WHERE id = 1")
        .execute(&mut *tx)
        .await?;
    let enabled: i64 = sqlx::query_scalar("SELECT enabled FROM fleet_sync WHERE id = 1")
        .fetch_one(&mut *tx)
        .await?;
    if enabled == 0 {
        // In dependency order, so the fleet receives a transfer's patient before the transfer.
        for sql in [
            "INSERT INTO fleet_outbox (record_table, key_id) SELECT 'patients', id FROM patients ORDER BY id",
            "INSERT INTO fleet_outbox (record_table, key_id) SELECT 'transfers', id FROM transfers ORDER BY id",
            "INSERT INTO fleet_outbox (record_table, key_id) SELECT 'events', id FROM events ORDER BY id",
            "INSERT INTO fleet_outbox (record_table, key_id, key_text) SELECT 'stage_summaries', transfer_id, stage FROM stage_summaries ORDER BY rowid",
            "INSERT INTO fleet_outbox (record_table, key_id, key_text) SELECT 'pressure_summaries', transfer_id, survey_stage FROM pressure_summaries ORDER BY rowid",
            "INSERT INTO fleet_outbox (record_table, key_id) SELECT 'surveys', transfer_id FROM surveys ORDER BY transfer_id",
            "INSERT INTO fleet_outbox (record_table, key_id) SELECT 'audit_chain', seq FROM audit_chain ORDER BY seq",
            "UPDATE fleet_sync SET enabled = 1 WHERE id = 1",
        ] {
            sqlx::query(sql).execute(&mut *tx).await?;
        }
    }
    tx.commit().await?;
    Ok(())
}

/// A SQLite row as a JSON object of its columns (integers, reals, text; blobs as hex), exact.
fn row_json(r: &SqliteRow) -> Result<Map<String, Value>, sqlx::Error> {
    let mut m = Map::new();
    for (i, c) in r.columns().iter().enumerate() {
        let raw = r.try_get_raw(i)?;
        let v = if raw.is_null() {
            Value::Null
        } else {
            match raw.type_info().name() {
                "INTEGER" => json!(r.try_get::<i64, _>(i)?),
                "REAL" => json!(r.try_get::<f64, _>(i)?),
                "BLOB" => json!(wire::to_hex(&r.try_get::<Vec<u8>, _>(i)?)),
                _ => json!(r.try_get::<String, _>(i)?),
            }
        };
        m.insert(c.name().to_string(), v);
    }
    Ok(m)
}

/// The row an outbox entry names, as the fleet takes it; `None` when it is gone.
async fn record_row(
    pool: &SqlitePool,
    table: &str,
    key_id: i64,
    key_text: Option<&str>,
) -> Result<Option<Value>, sqlx::Error> {
    let sql = match table {
        "patients" => "SELECT * FROM patients WHERE id = ?",
        "transfers" => "SELECT * FROM transfers WHERE id = ?",
        "events" => "SELECT * FROM events WHERE id = ?",
        "stage_summaries" => {
            "SELECT * FROM stage_summaries WHERE transfer_id = ? AND stage = ? ORDER BY rowid DESC LIMIT 1"
        }
        "pressure_summaries" => {
            "SELECT * FROM pressure_summaries WHERE transfer_id = ? AND survey_stage = ?"
        }
        "surveys" => "SELECT * FROM surveys WHERE transfer_id = ?",
        "audit_chain" => "SELECT * FROM audit_chain WHERE seq = ?",
        _ => return Ok(None),
    };
    let mut q = sqlx::query(sql).bind(key_id);
    if let Some(k) = key_text {
        q = q.bind(k);
    }
    let Some(r) = q.fetch_optional(pool).await? else {
        return Ok(None);
    };
    let mut m = row_json(&r)?;
    if let Some(id) = m.remove("id") {
        m.insert("local_id".into(), id);
    }
    if table == "events"
        && let Some(Value::String(d)) = m.get("detail")
    {
        let parsed = serde_json::from_str(d).unwrap_or_else(|_| Value::String(d.clone()));
        m.insert("detail".into(), parsed);
    }
    Ok(Some(Value::Object(m)))
}

/// The next batch after `from`.
async fn next_batch(
    pool: &SqlitePool,
    robot_id: &str,
    from: Positions,
) -> Result<Batch, sqlx::Error> {
    let entries = sqlx::query(
        "SELECT seq, record_table, key_id, key_text FROM fleet_outbox WHERE seq > ? ORDER BY seq LIMIT ?",
    )
    .bind(from.records)
    .bind(wire::MAX_BATCH_RECORDS as i64)
    .fetch_all(pool)
    .await?;
    let mut records = Vec::with_capacity(entries.len());
    for e in &entries {
        let seq: i64 = e.try_get("seq")?;
        let table: String = e.try_get("record_table")?;
        let key_text: Option<String> = e.try_get("key_text")?;
        // A row deleted since (none of the synced tables deletes today) is sent as nothing;
        // the position still moves past it.
        let row = record_row(pool, &table, e.try_get("key_id")?, key_text.as_deref())
            .await?
            .unwrap_or(Value::Null);
        records.push(Record { seq, table, row });
    }
    // None of the synced tables deletes rows today; an entry whose row is gone is skipped.
    records.retain(|r| !r.row.is_null());
    let telemetry_rows = sqlx::query(
        "SELECT * FROM telemetry WHERE (transfer_id, tick) > (?, ?) ORDER BY transfer_id, tick LIMIT ?",
    )
    .bind(from.telemetry.0)
    .bind(from.telemetry.1)
    .bind(wire::MAX_BATCH_TELEMETRY as i64)
    .fetch_all(pool)
    .await?;
    let mut telemetry = TelemetryColumns {
        values: vec![Vec::with_capacity(telemetry_rows.len()); wire::TELEMETRY_VALUE_COLUMNS.len()],
        ..TelemetryColumns::default()
    };
    for r in &telemetry_rows {
        telemetry.transfer_id.push(r.try_get("transfer_id")?);
        telemetry.tick.push(r.try_get("tick")?);
        telemetry.robot_time_s.push(r.try_get("robot_time_s")?);
        telemetry.phase.push(r.try_get("phase")?);
        telemetry.stage.push(r.try_get("stage")?);
        for (i, c) in wire::TELEMETRY_VALUE_COLUMNS.iter().enumerate() {
            telemetry.values[i].push(r.try_get(*c)?);
        }
    }
    let map_rows = sqlx::query(
        "SELECT * FROM pressure_maps WHERE (transfer_id, tick) > (?, ?) ORDER BY transfer_id, tick LIMIT ?",
    )
    .bind(from.maps.0)
    .bind(from.maps.1)
    .bind(wire::MAX_BATCH_MAPS as i64)
    .fetch_all(pool)
    .await?;
    let maps = map_rows
        .iter()
        .map(|r| {
            Ok(MapRow {
                transfer_id: r.try_get("transfer_id")?,
                tick: r.try_get("tick")?,
                robot_time_s: r.try_get("robot_time_s")?,
                survey_stage: r.try_get("survey_stage")?,
                rows: r.try_get("rows")?,
                cols: r.try_get("cols")?,
                centi_kpa_hex: wire::to_hex(&r.try_get::<Vec<u8>, _>("centi_kpa")?),
            })
        })
        .collect::<Result<_, sqlx::Error>>()?;
    Ok(Batch {
        robot_id: robot_id.to_string(),
        after: from,
        records,
        telemetry,
        maps,
        status: Value::Null,
    })
}

/// How much is not yet acknowledged after `at`: (records, telemetry rows, maps).
async fn backlog(pool: &SqlitePool, at: Positions) -> Result<(i64, i64, i64), sqlx::Error> {
    let records = sqlx::query_scalar("SELECT COUNT(*) FROM fleet_outbox WHERE seq > ?")
        .bind(at.records)
        .fetch_one(pool)
        .await?;
    let telemetry =
        sqlx::query_scalar("SELECT COUNT(*) FROM telemetry WHERE (transfer_id, tick) > (?, ?)")
            .bind(at.telemetry.0)
            .bind(at.telemetry.1)
            .fetch_one(pool)
            .await?;
    let maps =
        sqlx::query_scalar("SELECT COUNT(*) FROM pressure_maps WHERE (transfer_id, tick) > (?, ?)")
            .bind(at.maps.0)
            .bind(at.maps.1)
            .fetch_one(pool)
            .await?;
    Ok((records, telemetry, maps))
}

/// Stores the acknowledged positions and forgets the acknowledged outbox entries.
async fn acknowledged(pool: &SqlitePool, at: Positions, success: bool) -> Result<(), sqlx::Error> {
    let mut tx = pool.begin().await?;
    sqlx::query(
        "UPDATE fleet_sync SET records_position = ?, telemetry_transfer = ?, telemetry_tick = ?, \
         maps_transfer = ?, maps_tick = ?, last_success_at = CASE WHEN ? THEN ? ELSE last_success_at END \
         WHERE id = 1",
    )
    .bind(at.records)
    .bind(at.telemetry.0)
    .bind(at.telemetry.1)
    .bind(at.maps.0)
    .bind(at.maps.1)
    .bind(success)
    .bind(crate::db::now_rfc3339())
    .execute(&mut *tx)
    .await?;
    sqlx::query("DELETE FROM fleet_outbox WHERE seq <= ?")
        .bind(at.records)
        .execute(&mut *tx)
        .await?;
    tx.commit().await?;
    Ok(())
}

async fn local_positions(pool: &SqlitePool) -> Result<(Positions, Option<String>), sqlx::Error> {
    let r = sqlx::query("SELECT * FROM fleet_sync WHERE id = 1")
        .fetch_one(pool)
        .await?;
    Ok((Positions::from_row(&r)?, r.try_get("last_success_at")?))
}

/// Whether an `http://` URL names this machine (127.0.0.0/8, ::1 or localhost).
fn url_is_loopback(url: &str) -> bool {
    let rest = url.split_once("://").map_or(url, |(_, r)| r);
    let authority = rest.split('/').next().unwrap_or("");
    let host = match authority.strip_prefix('[') {
        Some(v6) => v6.split(']').next().unwrap_or(""),
        None => authority.rsplit_once(':').map_or(authority, |(h, _)| h),
    };
    host.eq_ignore_ascii_case("localhost")
        || host
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback())
}

/// One HTTP exchange with the fleet, on a blocking thread (the robot's runtime never waits on
/// the network). Returns the status and the fleet's answer.
async fn exchange(
    agent: ureq::Agent,
    config: Arc<SyncConfig>,
    body: Option<Vec<u8>>,
) -> Result<(u16, Ack), SyncError> {
    tokio::task::spawn_blocking(move || {
        let auth = format!("Bearer {}", config.token);
        let response = match body {
            Some(body) => agent
                .post(&format!("{}{}", config.url, wire::PUSH_PATH))
                .header("Authorization", &auth)
                .header("Content-Type", "application/json")
                .send(&body[..]),
            None => agent
                .get(&format!("{}{}", config.url, wire::POSITION_PATH))
                .header("Authorization", &auth)
                .call(),
        };
        let mut response = response.map_err(exchange_error)?;
        let status = response.status().as_u16();
        let text = response
            .body_mut()
            .read_to_string()
            .map_err(|e| SyncError::Fleet(e.to_string()))?;
        match serde_json::from_str::<Ack>(&text) {
            Ok(ack) => Ok((status, ack)),
            Err(_) => Err(SyncError::Fleet(format!(
                "HTTP {status}: {}",
                crate::logsafe::escaped(&text.chars().take(300).collect::<String>())
            ))),
        }
    })
    .await
    .map_err(|e| SyncError::Fleet(format!("the sync thread failed: {e}")))?
}

/// Runs until `stopped` resolves: pushes whatever is new, as fast as the fleet takes it while
/// there is a backlog, every [`SYNC_INTERVAL_MS`] when up to date, and backs off while the fleet
/// cannot be reached. Never returns an error: every failure is logged, shown in the status and
/// retried.
pub async fn run(
    db: Db,
    config: SyncConfig,
    status: Arc<SyncStatus>,
    robot_status: impl Fn() -> Value + Send + 'static,
    stopped: impl std::future::Future<Output = ()> + Send + 'static,
) {
    let config = Arc::new(config);
    status.update(|s| {
        s.enabled = true;
        s.fleet_url = Some(config.url.clone());
        s.robot_id = Some(config.robot_id.clone());
    });
    let agent = match agent(&config) {
        Ok(a) => a,
        Err(e) => {
            // Configuration is checked at start (`serve`); a library caller that skipped it
            // sees why here, and the robot goes on without a sync.
            tracing::error!(error = %e, "fleet sync: not started");
            status.update(|s| s.last_error = Some(e.to_string()));
            stopped.await;
            return;
        }
    };
    if config.url.starts_with("http://") && !url_is_loopback(&config.url) {
        tracing::warn!(
            url = %config.url,
            "fleet sync over plain HTTP to a network address: the robot token and records cross \
             the network in clear unless something else encrypts them; prefer https:// with fleet_ca"
        );
    }
    let pool = db.pool().clone();
    tokio::pin!(stopped);
    // None: ask the fleet where it stands first (at start, and after any refusal or failure).
    let mut at: Option<Positions> = None;
    let mut backoff_ms = FIRST_BACKOFF_MS;
    let mut contact = LastContact::default();
    loop {
        let step = sync_step(
            &pool,
            &agent,
            &config,
            &status,
            &mut at,
            &mut contact,
            &robot_status,
        )
        .await;
        let wait_ms = match step {
            Ok(true) => 0,
            Ok(false) => {
                backoff_ms = FIRST_BACKOFF_MS;
                SYNC_INTERVAL_MS
            }
            Err(e) => {
                tracing::warn!(error = %e, "fleet sync: will retry");
                status.update(|s| s.last_error = Some(e.to_string()));
                at = None;
                let wait = backoff_ms;
                backoff_ms = (backoff_ms * 2).min(MAX_BACKOFF_MS);
                wait
            }
        };
        tokio::select! {
            _ = &mut stopped => return,
            _ = tokio::time::sleep(Duration::from_millis(wait_ms)) => {}
        }
    }
}

/// One push (or position request); `Ok(true)` when more is waiting. Up to date, it pushes an
/// empty batch with the robot's status when [`LastContact::due`].
async fn sync_step(
    pool: &SqlitePool,
    agent: &ureq::Agent,
    config: &Arc<SyncConfig>,
    status: &SyncStatus,
    at: &mut Option<Positions>,
    contact: &mut LastContact,
    robot_status: &impl Fn() -> Value,
) -> Result<bool, SyncError> {
    let from = match *at {
        Some(p) => p,
        None => {
            // Until the fleet answers, the backlog is counted from the positions the robot
            // last stored, so a fleet that cannot be reached (or is not trusted) shows what waits.
            let (local, last_success) = local_positions(pool).await?;
            let (records, telemetry, maps) = backlog(pool, local).await?;
            status.update(|s| {
                s.backlog_records = records;
                s.backlog_telemetry = telemetry;
                s.backlog_maps = maps;
                s.last_success_at = last_success;
            });
            let (status_code, ack) = exchange(agent.clone(), config.clone(), None).await?;
            if status_code != 200 {
                return Err(SyncError::Fleet(format!(
                    "HTTP {status_code} asking for the position: {}",
                    ack.error.unwrap_or_default()
                )));
            }
            acknowledged(pool, ack.positions, false).await?;
            ack.positions
        }
    };
    *at = Some(from);
    let (records, telemetry, maps) = backlog(pool, from).await?;
    let (_, last_success) = local_positions(pool).await?;
    status.update(|s| {
        s.backlog_records = records;
        s.backlog_telemetry = telemetry;
        s.backlog_maps = maps;
        s.last_success_at = last_success;
    });
    let now_status = json!({
        "robot": robot_status(),
        "backlog": {"records": records, "telemetry": telemetry, "maps": maps},
    });
    let mut batch = if records + telemetry + maps == 0 {
        if !contact.due(&now_status) {
            return Ok(false);
        }
        Batch {
            robot_id: config.robot_id.clone(),
            after: from,
            records: Vec::new(),
            telemetry: TelemetryColumns::default(),
            maps: Vec::new(),
            status: Value::Null,
        }
    } else {
        next_batch(pool, &config.robot_id, from).await?
    };
    batch.status = now_status.clone();
    let body = serde_json::to_vec(&batch).map_err(|e| SyncError::Fleet(e.to_string()))?;
    let (code, ack) = exchange(agent.clone(), config.clone(), Some(body)).await?;
    match code {
        200 => {
            acknowledged(pool, ack.positions, true).await?;
            *at = Some(ack.positions);
            contact.at = Some(std::time::Instant::now());
            contact.status = now_status;
            let sent = batch.records.len() as i64;
            let rows = batch.telemetry.len() as i64;
            let nmaps = batch.maps.len() as i64;
            status.update(|s| {
                if sent + rows + nmaps > 0 {
                    s.batches_sent += 1;
                }
                s.last_error = None;
                s.last_success_at = Some(crate::db::now_rfc3339());
                s.last_success_unix_s = std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .ok()
                    .map(|d| d.as_secs_f64());
                s.backlog_records = (records - sent).max(0);
                s.backlog_telemetry = (telemetry - rows).max(0);
                s.backlog_maps = (maps - nmaps).max(0);
            });
            Ok(records > sent || telemetry > rows || maps > nmaps)
        }
        409 => {
            // Already stored (a push whose answer was lost) or a gap: resume from the fleet's
            // positions.
            tracing::info!(reason = ?ack.error, "fleet sync: resuming from the fleet's position");
            acknowledged(pool, ack.positions, false).await?;
            *at = Some(ack.positions);
            Ok(true)
        }
        code => Err(SyncError::Fleet(format!(
            "HTTP {code}: {}",
            ack.error.unwrap_or_default()
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loopback_urls_are_told_from_network_ones() {
        for url in [
            "http://127.0.0.1:8090",
            "http://localhost:8090/",
            "http://[::1]:8090",
            "http://127.0.0.5",
        ] {
            assert!(url_is_loopback(url), "{url}");
        }
        for url in [
            "http://10.0.0.7:8090",
            "http://fleet.ward:8090",
            "http://[2001:db8::1]:8090",
        ] {
            assert!(!url_is_loopback(url), "{url}");
        }
    }

    #[test]
    fn an_https_fleet_without_trusted_certificates_is_refused() {
        let config = SyncConfig {
            url: "https://fleet.ward:8090".into(),
            token: "secret".into(),
            robot_id: "ward3-a".into(),
            trusted_der: Vec::new(),
        };
        let Err(e) = agent(&config) else {
            panic!("an https:// fleet without trusted certificates is refused");
        };
        assert!(e.to_string().contains("fleet_ca"), "{e}");
        assert!(
            !format!("{config:?}").contains("secret"),
            "the token stays out of logs"
        );
        let plain = SyncConfig {
            url: "http://127.0.0.1:8090".into(),
            ..config
        };
        assert!(agent(&plain).is_ok());
    }
}
