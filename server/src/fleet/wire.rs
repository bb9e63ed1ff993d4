//! The push protocol between a robot's sync task and `nursebot fleet serve`: one JSON batch per
//! request, three streams each with the position it continues from, and the fleet's answer of
//! the positions it has accepted. Shared by both sides so they cannot drift apart.
//!
//! Positions: the record stream is the robot's outbox sequence number (migration 0012: every
//! insert or update of a synced row appends one entry); telemetry and pressure maps are keyed by
//! the robot's (transfer id, tick), which only grow on a robot. A batch is accepted only when each
//! stream's `after` is exactly the fleet's stored position and its keys rise strictly from there,
//! so batches are applied once and in order; anything else is refused with the stored positions,
//! from which the robot resumes.

use serde::{Deserialize, Serialize};
use serde_json::Value;

/// The push endpoint.
pub const PUSH_PATH: &str = "/api/v1/fleet/push";
/// Where a robot reads the positions the fleet has accepted for it.
pub const POSITION_PATH: &str = "/api/v1/fleet/position";
/// Most records (outbox entries) in one batch.
pub const MAX_BATCH_RECORDS: usize = 2_000;
/// Most telemetry rows in one batch (one 50 Hz transfer of about 3 minutes).
pub const MAX_BATCH_TELEMETRY: usize = 10_000;
/// Most pressure maps in one batch.
pub const MAX_BATCH_MAPS: usize = 500;
/// Most bytes in one push request body.
pub const MAX_BATCH_BYTES: usize = 32 * 1024 * 1024;
/// Longest robot id (`[A-Za-z0-9._-]`).
pub const MAX_ROBOT_ID_LEN: usize = 64;

/// The tables of the record stream, in the fleet's names (the robot's own table names).
pub const RECORD_TABLES: [&str; 7] = [
    "patients",
    "transfers",
    "events",
    "stage_summaries",
    "pressure_summaries",
    "surveys",
    "audit_chain",
];

/// A (transfer id, tick) key of the telemetry and pressure-map streams.
pub type StreamKey = (i64, i64);
/// The position of a stream with nothing accepted yet.
pub const STREAM_START: StreamKey = (0, -1);

/// The positions the fleet has accepted for a robot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Positions {
    /// Last outbox sequence number accepted (0: none).
    pub records: i64,
    /// Last telemetry (transfer id, tick) accepted.
    pub telemetry: StreamKey,
    /// Last pressure map (transfer id, tick) accepted.
    pub maps: StreamKey,
}

impl Positions {
    /// The positions in a row's `records_position`, `telemetry_transfer`, `telemetry_tick`,
    /// `maps_transfer` and `maps_tick` (the robot's `fleet_sync` and the fleet's `robots` name
    /// them alike).
    pub fn from_row<R: sqlx::Row>(r: &R) -> Result<Self, sqlx::Error>
    where
        for<'a> &'a str: sqlx::ColumnIndex<R>,
        i64: for<'a> sqlx::Decode<'a, R::Database> + sqlx::Type<R::Database>,
    {
        Ok(Self {
            records: r.try_get("records_position")?,
            telemetry: (
                r.try_get("telemetry_transfer")?,
                r.try_get("telemetry_tick")?,
            ),
            maps: (r.try_get("maps_transfer")?, r.try_get("maps_tick")?),
        })
    }
}

impl Default for Positions {
    fn default() -> Self {
        Self {
            records: 0,
            telemetry: STREAM_START,
            maps: STREAM_START,
        }
    }
}

/// One record of the record stream: a row of one of [`RECORD_TABLES`] as it is now on the robot,
/// with the robot's column names (its id as `local_id`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Record {
    /// The robot's outbox sequence number.
    pub seq: i64,
    /// Which table.
    pub table: String,
    /// The row, JSON object.
    pub row: Value,
}

/// Telemetry rows, column by column (as the fleet loads them: one array per column).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TelemetryColumns {
    /// Transfer ids.
    pub transfer_id: Vec<i64>,
    /// Ticks.
    pub tick: Vec<i64>,
    /// Robot time, s.
    pub robot_time_s: Vec<f64>,
    /// Phases.
    pub phase: Vec<String>,
    /// Stages.
    pub stage: Vec<Option<String>>,
    /// The measured values in [`TELEMETRY_VALUE_COLUMNS`] order.
    pub values: Vec<Vec<Option<f64>>>,
}

/// The measured columns of a telemetry row, in wire order (the robot's and the fleet's names).
pub const TELEMETRY_VALUE_COLUMNS: [&str; 15] = [
    "rod1_m",
    "rod2_m",
    "rod3_m",
    "rod4_m",
    "force1_n",
    "force2_n",
    "force3_n",
    "force4_n",
    "chassis_m",
    "slewing_deg",
    "slide_m",
    "lift_m",
    "body_angle_deg",
    "pressure_peak_kpa",
    "pressure_mean_kpa",
];

impl TelemetryColumns {
    /// How many rows.
    pub fn len(&self) -> usize {
        self.tick.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.tick.is_empty()
    }
}

/// One pressure map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapRow {
    /// Transfer id.
    pub transfer_id: i64,
    /// Tick.
    pub tick: i64,
    /// Robot time, s.
    pub robot_time_s: f64,
    /// Survey stage.
    pub survey_stage: Option<String>,
    /// Rows.
    pub rows: i32,
    /// Columns.
    pub cols: i32,
    /// The taxels as stored (rows × cols little-endian u16, 0.01 kPa), hex.
    pub centi_kpa_hex: String,
}

/// One push.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Batch {
    /// The robot whose records these are (must be the token's robot).
    pub robot_id: String,
    /// The positions this batch continues from.
    pub after: Positions,
    /// Records after `after.records`, in sequence order.
    #[serde(default)]
    pub records: Vec<Record>,
    /// Telemetry rows after `after.telemetry`, in key order.
    #[serde(default)]
    pub telemetry: TelemetryColumns,
    /// Pressure maps after `after.maps`, in key order.
    #[serde(default)]
    pub maps: Vec<MapRow>,
    /// The robot's status now (phase, backlog), shown on the fleet page.
    #[serde(default)]
    pub status: Value,
}

/// The fleet's answer to a push or a position request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Ack {
    /// What the fleet has accepted.
    pub positions: Positions,
    /// Why a batch was refused (absent when accepted).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// Lower-case hex of bytes.
pub fn to_hex(bytes: &[u8]) -> String {
    const DIGITS: &[u8; 16] = b"0123456789abcdef";
    let mut s = String::with_capacity(bytes.len() * 2);
    for b in bytes {
        s.push(DIGITS[usize::from(b >> 4)] as char);
        s.push(DIGITS[usize::from(b & 0xf)] as char);
    }
    s
}

/// Bytes of hex text; `None` when it is not hex of whole bytes.
pub fn from_hex(text: &str) -> Option<Vec<u8>> {
    if !text.len().is_multiple_of(2) {
        return None;
    }
    let digit = |c: u8| match c {
        b'0'..=b'9' => Some(c - b'0'),
        b'a'..=b'f' => Some(c - b'a' + 10),
        b'A'..=b'F' => Some(c - b'A' + 10),
        _ => None,
    };
    text.as_bytes()
        .chunks(2)
        .map(|p| Some(digit(p[0])? << 4 | digit(p[1])?))
        .collect()
}

/// Whether a robot id is acceptable: 1–[`MAX_ROBOT_ID_LEN`] of `[A-Za-z0-9._-]`.
pub fn valid_robot_id(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= MAX_ROBOT_ID_LEN
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hex_round_trips_and_refuses_odd_text() {
        let bytes = [0u8, 1, 0x7f, 0x80, 0xff];
        assert_eq!(to_hex(&bytes), "00017f80ff");
        assert_eq!(from_hex(&to_hex(&bytes)).unwrap(), bytes);
        assert!(from_hex("abc").is_none());
        assert!(from_hex("zz").is_none());
    }

    #[test]
    fn robot_ids_are_short_plain_names() {
        assert!(valid_robot_id("ward3-a.1_b"));
        assert!(!valid_robot_id(""));
        assert!(!valid_robot_id("a b"));
        assert!(!valid_robot_id(&"x".repeat(MAX_ROBOT_ID_LEN + 1)));
    }
}
