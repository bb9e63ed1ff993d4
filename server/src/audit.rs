//! The tamper-evident audit log: a hash chain over the safety records (every row of `events`:
//! commands with who gave them, lease changes, phase changes, faults; and every row of `surveys`).
//!
//! Each record gets one entry in `audit_chain` (migration 0004), appended in the same transaction
//! that inserts the record ([`append`], called from the one place each kind of record is
//! inserted, `Db::log_event` and `Db::insert_survey`). An entry holds the SHA-256 of the record's
//! columns, the previous entry's hash, and its own hash over both. [`verify`] walks the chain and
//! reports the first record that was changed, removed, inserted out of order, or inserted without
//! an entry. What this does and does not protect against is in docs/SECURITY.md: someone who can
//! write the file can also rewrite the whole chain; the chain head printed by `nursebot audit
//! verify` (and logged at every start) is the witness to keep elsewhere.

use serde_json::{Value, json};
use sha2::{Digest, Sha256};
use sqlx::sqlite::SqliteRow;
use sqlx::{Row, SqliteConnection};

/// The `prev_hash` of the first entry.
pub const GENESIS: &str = "0000000000000000000000000000000000000000000000000000000000000000";

/// The tables whose rows are chained.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum Table {
    /// `events`, keyed by `id`.
    Events,
    /// `surveys`, keyed by `transfer_id`.
    Surveys,
}

impl Table {
    /// Every chained table.
    pub const ALL: [Table; 2] = [Table::Events, Table::Surveys];

    /// The table's name, as stored in `audit_chain.record_table`.
    pub fn name(self) -> &'static str {
        match self {
            Table::Events => "events",
            Table::Surveys => "surveys",
        }
    }

    fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.name() == name)
    }

    /// The record, its columns in a fixed order (a column a later migration adds is not hashed,
    /// so old rows keep verifying after an upgrade).
    fn select(self) -> &'static str {
        match self {
            Table::Events => {
                "SELECT id, transfer_id, kind, name, detail, user_id, robot_time_s, created_at FROM events WHERE id = ?"
            }
            Table::Surveys => {
                "SELECT transfer_id, nurse_id, starting, lifting, steady, lowering, overall, comment, submitted_at FROM surveys WHERE transfer_id = ?"
            }
        }
    }

    fn unchained(self) -> &'static str {
        match self {
            Table::Events => {
                "SELECT id FROM events WHERE id NOT IN (SELECT record_id FROM audit_chain WHERE record_table = 'events') ORDER BY id LIMIT 1"
            }
            Table::Surveys => {
                "SELECT transfer_id FROM surveys WHERE transfer_id NOT IN (SELECT record_id FROM audit_chain WHERE record_table = 'surveys') ORDER BY transfer_id LIMIT 1"
            }
        }
    }
}

fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// The columns of a record as one canonical JSON array (reals by their exact bits).
fn canonical(table: Table, r: &SqliteRow) -> Result<Value, sqlx::Error> {
    let real = |c: &str| -> Result<Value, sqlx::Error> {
        Ok(r.try_get::<Option<f64>, _>(c)?
            .map_or(Value::Null, |v| json!(format!("{:016x}", v.to_bits()))))
    };
    Ok(match table {
        Table::Events => json!([
            r.try_get::<i64, _>("id")?,
            r.try_get::<Option<i64>, _>("transfer_id")?,
            r.try_get::<String, _>("kind")?,
            r.try_get::<String, _>("name")?,
            r.try_get::<String, _>("detail")?,
            r.try_get::<Option<i64>, _>("user_id")?,
            real("robot_time_s")?,
            r.try_get::<String, _>("created_at")?,
        ]),
        Table::Surveys => json!([
            r.try_get::<i64, _>("transfer_id")?,
            r.try_get::<Option<i64>, _>("nurse_id")?,
            r.try_get::<String, _>("starting")?,
            r.try_get::<String, _>("lifting")?,
            r.try_get::<String, _>("steady")?,
            r.try_get::<String, _>("lowering")?,
            r.try_get::<String, _>("overall")?,
            r.try_get::<String, _>("comment")?,
            r.try_get::<String, _>("submitted_at")?,
        ]),
    })
}

/// The hash of a record as stored, or `None` if it is gone. A value of the wrong type (an edit
/// that changed a column's type) counts as a change: it hashes as the error text.
async fn record_hash(
    conn: &mut SqliteConnection,
    table: Table,
    id: i64,
) -> Result<Option<String>, sqlx::Error> {
    let row = sqlx::query(table.select())
        .bind(id)
        .fetch_optional(&mut *conn)
        .await?;
    Ok(row.map(|r| match canonical(table, &r) {
        Ok(v) => sha256_hex(v.to_string().as_bytes()),
        Err(e) => sha256_hex(format!("undecodable: {e}").as_bytes()),
    }))
}

/// An entry's own hash: over its position, the record it covers, and the entry before.
fn entry_hash(seq: i64, table: &str, id: i64, record_hash: &str, prev_hash: &str) -> String {
    sha256_hex(format!("{prev_hash}\n{seq}\n{table}\n{id}\n{record_hash}").as_bytes())
}

/// Appends the entry for a record just inserted on `conn`. Call it inside the inserting
/// transaction, begun with `BEGIN IMMEDIATE` so two writers cannot both extend the same head.
pub async fn append(conn: &mut SqliteConnection, table: Table, id: i64) -> Result<(), sqlx::Error> {
    let record = record_hash(conn, table, id)
        .await?
        .ok_or(sqlx::Error::RowNotFound)?;
    let head: Option<(i64, String)> =
        sqlx::query_as("SELECT seq, hash FROM audit_chain ORDER BY seq DESC LIMIT 1")
            .fetch_optional(&mut *conn)
            .await?;
    let (seq, prev) = match head {
        Some((seq, hash)) => (seq + 1, hash),
        None => (1, GENESIS.to_string()),
    };
    let hash = entry_hash(seq, table.name(), id, &record, &prev);
    sqlx::query("INSERT INTO audit_chain (seq, record_table, record_id, record_hash, prev_hash, hash) VALUES (?, ?, ?, ?, ?, ?)")
        .bind(seq)
        .bind(table.name())
        .bind(id)
        .bind(&record)
        .bind(&prev)
        .bind(&hash)
        .execute(&mut *conn)
        .await?;
    Ok(())
}

/// Chains the records of a database written before the chain existed, oldest first, once: only
/// while the chain is still empty (afterwards an unchained record is a finding, not a backlog).
pub async fn seal_existing(conn: &mut SqliteConnection) -> Result<u64, sqlx::Error> {
    let entries: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM audit_chain")
        .fetch_one(&mut *conn)
        .await?;
    if entries > 0 {
        return Ok(0);
    }
    let mut sealed = 0;
    for table in Table::ALL {
        let key = match table {
            Table::Events => "SELECT id FROM events ORDER BY id",
            Table::Surveys => "SELECT transfer_id FROM surveys ORDER BY transfer_id",
        };
        let ids: Vec<i64> = sqlx::query_scalar(key).fetch_all(&mut *conn).await?;
        for id in ids {
            append(conn, table, id).await?;
            sealed += 1;
        }
    }
    Ok(sealed)
}

/// The first thing wrong with the chain or the records it covers.
#[derive(Debug, Clone, PartialEq, Eq)]
#[non_exhaustive]
pub enum Finding {
    /// A record's columns no longer hash to what its entry says.
    Changed {
        /// The record's table.
        table: &'static str,
        /// Its id.
        id: i64,
        /// Its entry.
        seq: i64,
    },
    /// A record the chain covers is gone.
    Removed {
        /// The record's table.
        table: &'static str,
        /// Its id.
        id: i64,
        /// Its entry.
        seq: i64,
    },
    /// An entry does not follow the one before it: entries were removed before it, or it was
    /// inserted out of order.
    Broken {
        /// The entry.
        seq: i64,
        /// The entry before it (0 for the start of the chain).
        after_seq: i64,
    },
    /// An entry's own fields were edited (its hash does not match them).
    EntryAltered {
        /// The entry.
        seq: i64,
    },
    /// An event sits after one with a higher id: inserted out of order.
    OutOfOrder {
        /// The record's table.
        table: &'static str,
        /// Its id.
        id: i64,
        /// Its entry.
        seq: i64,
        /// The id of the record the entry before covered, which is not lower.
        after_id: i64,
    },
    /// A record that has no entry: inserted behind the server's back.
    Unchained {
        /// The record's table.
        table: &'static str,
        /// Its id.
        id: i64,
    },
    /// An entry names a table that is not chained.
    UnknownTable {
        /// The entry.
        seq: i64,
        /// What it names.
        table: String,
    },
}

impl std::fmt::Display for Finding {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Finding::Changed { table, id, seq } => write!(
                f,
                "record changed: {table} row {id} (chain entry {seq}) is not what was written"
            ),
            Finding::Removed { table, id, seq } => write!(
                f,
                "record removed: {table} row {id} (chain entry {seq}) is missing"
            ),
            Finding::Broken { seq, after_seq } => write!(
                f,
                "chain broken at entry {seq}: it does not follow entry {after_seq} (entries were removed, or it was inserted out of order)"
            ),
            Finding::EntryAltered { seq } => {
                write!(
                    f,
                    "chain entry {seq} was edited: its hash does not match it"
                )
            }
            Finding::OutOfOrder {
                table,
                id,
                seq,
                after_id,
            } => write!(
                f,
                "record inserted out of order: {table} row {id} (chain entry {seq}) comes after row {after_id}"
            ),
            Finding::Unchained { table, id } => write!(
                f,
                "record inserted outside the chain: {table} row {id} has no chain entry"
            ),
            Finding::UnknownTable { seq, table } => {
                write!(f, "chain entry {seq} names an unknown table `{table}`")
            }
        }
    }
}

/// What [`verify`] found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Report {
    /// Entries in the chain.
    pub entries: i64,
    /// The last entry's hash ([`GENESIS`] when empty): the witness to keep elsewhere.
    pub head: String,
    /// The first problem, in chain order; `None` when everything verifies.
    pub first_problem: Option<Finding>,
}

/// Walks the whole chain and checks every record it covers, then looks for records it does not.
pub async fn verify(conn: &mut SqliteConnection) -> Result<Report, sqlx::Error> {
    let entries: Vec<(i64, String, i64, String, String, String)> = sqlx::query_as(
        "SELECT seq, record_table, record_id, record_hash, prev_hash, hash FROM audit_chain ORDER BY seq",
    )
    .fetch_all(&mut *conn)
    .await?;
    let mut prev = (0_i64, GENESIS.to_string());
    let mut last_event_id = None::<i64>;
    let mut first_problem = None;
    for (seq, table_name, id, stored_record, prev_hash, hash) in &entries {
        let found = 'check: {
            if *prev_hash != prev.1 || *seq != prev.0 + 1 {
                break 'check Some(Finding::Broken {
                    seq: *seq,
                    after_seq: prev.0,
                });
            }
            if entry_hash(*seq, table_name, *id, stored_record, prev_hash) != *hash {
                break 'check Some(Finding::EntryAltered { seq: *seq });
            }
            let Some(table) = Table::parse(table_name) else {
                break 'check Some(Finding::UnknownTable {
                    seq: *seq,
                    table: table_name.clone(),
                });
            };
            // Event ids only grow (SQLite gives each new row the largest id + 1); a survey's
            // key is its transfer's id, and transfers' surveys may come in any order.
            if table == Table::Events
                && let Some(after_id) = last_event_id
                && *id <= after_id
            {
                break 'check Some(Finding::OutOfOrder {
                    table: table.name(),
                    id: *id,
                    seq: *seq,
                    after_id,
                });
            }
            if table == Table::Events {
                last_event_id = Some(*id);
            }
            match record_hash(conn, table, *id).await? {
                None => Some(Finding::Removed {
                    table: table.name(),
                    id: *id,
                    seq: *seq,
                }),
                Some(h) if h != *stored_record => Some(Finding::Changed {
                    table: table.name(),
                    id: *id,
                    seq: *seq,
                }),
                Some(_) => None,
            }
        };
        if found.is_some() {
            first_problem = found;
            break;
        }
        prev = (*seq, hash.clone());
    }
    if first_problem.is_none() {
        for table in Table::ALL {
            let id: Option<i64> = sqlx::query_scalar(table.unchained())
                .fetch_optional(&mut *conn)
                .await?;
            if let Some(id) = id {
                first_problem = Some(Finding::Unchained {
                    table: table.name(),
                    id,
                });
                break;
            }
        }
    }
    Ok(Report {
        entries: entries.len() as i64,
        head: entries
            .last()
            .map_or_else(|| GENESIS.to_string(), |e| e.5.clone()),
        first_problem,
    })
}
