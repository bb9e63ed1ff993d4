//! The records' typed vocabulary, shared by every store and both doors: the domain enums
//! (`Outcome`, `ComfortLevel`, `EventKind`, `SurveyStage`, `TransferStage`) and the ward-code
//! newtype, each parsed once where it enters (a request, a query, a database row) so that no bad
//! value exists past that point, and the typed rows the stores give back. Each enum reads and
//! writes as its snake_case name: in JSON (serde), in the OpenAPI document (a string enum) and in
//! SQL (a text column, for any sqlx database).

use serde::{Deserialize, Serialize};
use std::borrow::Cow;
use utoipa::ToSchema;

/// A name that is none of a vocabulary's: its text and the names it could have been.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("`{got}` is not {what}; expected one of {}", .choices.join(", "))]
pub struct UnknownName {
    /// What was expected, with its article ("a level", "an outcome").
    pub what: &'static str,
    /// What came.
    pub got: String,
    /// The names allowed.
    pub choices: Vec<&'static str>,
}

/// Reads and writes a vocabulary type as its name: `parse`, `FromStr`, `Display`, serde, an
/// OpenAPI string enum and sqlx encoding to and decoding from text (a stored name outside the
/// vocabulary reads back as a decoding error). The type has `ALL` and `name(self)`; given as an
/// enum of `Variant = "name"`, or as a struct wrapping a core enum with its variants listed, it is
/// declared with them.
macro_rules! named {
    (@count) => { 0 };
    (@count $x:ident $($rest:ident)*) => { 1 + named!(@count $($rest)*) };
    (
        $(#[$meta:meta])*
        pub enum $ty:ident ($what:literal) {
            $($(#[doc = $doc:literal])* $variant:ident = $name:literal,)*
        }
    ) => {
        $(#[$meta])*
        pub enum $ty {
            $($(#[doc = $doc])* $variant,)*
        }
        impl $ty {
            /// Every one, in order.
            pub const ALL: [Self; named!(@count $($variant)*)] = [$(Self::$variant),*];

            /// The stored and wire name.
            pub fn name(self) -> &'static str {
                match self {
                    $(Self::$variant => $name,)*
                }
            }
        }
        named!($ty, $what);
    };
    (
        $(#[$meta:meta])*
        pub struct $ty:ident($core:path, $what:literal) { $($variant:ident),* }
    ) => {
        $(#[$meta])*
        pub struct $ty(pub $core);
        impl $ty {
            /// Every one, in order.
            pub const ALL: [Self; named!(@count $($variant)*)] = {
                type Core = $core;
                [$(Self(Core::$variant)),*]
            };

            /// The stored and wire name.
            pub fn name(self) -> &'static str {
                self.0.name()
            }
        }
        named!($ty, $what);
    };
    ($ty:ident, $what:literal) => {
        impl $ty {
            /// Parses a name, refusing one that is not in the vocabulary.
            pub fn parse(s: &str) -> Result<Self, UnknownName> {
                Self::ALL
                    .iter()
                    .copied()
                    .find(|v| v.name() == s)
                    .ok_or_else(|| UnknownName {
                        what: $what,
                        got: s.to_string(),
                        choices: Self::ALL.iter().map(|v| v.name()).collect(),
                    })
            }
        }
        impl std::str::FromStr for $ty {
            type Err = UnknownName;
            fn from_str(s: &str) -> Result<Self, UnknownName> {
                Self::parse(s)
            }
        }
        impl std::fmt::Display for $ty {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.name())
            }
        }
        impl PartialEq<&str> for $ty {
            fn eq(&self, other: &&str) -> bool {
                self.name() == *other
            }
        }
        impl Serialize for $ty {
            fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                s.serialize_str(self.name())
            }
        }
        impl<'de> Deserialize<'de> for $ty {
            fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                let s = Cow::<'de, str>::deserialize(d)?;
                Self::parse(&s).map_err(serde::de::Error::custom)
            }
        }
        impl utoipa::PartialSchema for $ty {
            fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
                utoipa::openapi::ObjectBuilder::new()
                    .schema_type(utoipa::openapi::schema::Type::String)
                    .enum_values(Some(Self::ALL.iter().map(|v| v.name())))
                    .into()
            }
        }
        impl utoipa::ToSchema for $ty {}
        impl<DB: sqlx::Database> sqlx::Type<DB> for $ty
        where
            String: sqlx::Type<DB>,
        {
            fn type_info() -> DB::TypeInfo {
                <String as sqlx::Type<DB>>::type_info()
            }
            fn compatible(ty: &DB::TypeInfo) -> bool {
                <String as sqlx::Type<DB>>::compatible(ty)
            }
        }
        impl<'r, DB: sqlx::Database> sqlx::Decode<'r, DB> for $ty
        where
            &'r str: sqlx::Decode<'r, DB>,
        {
            fn decode(
                value: <DB as sqlx::Database>::ValueRef<'r>,
            ) -> Result<Self, sqlx::error::BoxDynError> {
                Ok(Self::parse(<&'r str as sqlx::Decode<'r, DB>>::decode(
                    value,
                )?)?)
            }
        }
        impl<'q, DB: sqlx::Database> sqlx::Encode<'q, DB> for $ty
        where
            &'static str: sqlx::Encode<'q, DB>,
        {
            fn encode_by_ref(
                &self,
                buf: &mut <DB as sqlx::Database>::ArgumentBuffer,
            ) -> Result<sqlx::encode::IsNull, sqlx::error::BoxDynError> {
                <&'static str as sqlx::Encode<'q, DB>>::encode(self.name(), buf)
            }
        }
    };
}

named! {
    /// Where a transfer stands: in progress or held until it ends, then how it ended.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
    pub enum Outcome("an outcome") {
        /// Under way.
        InProgress = "in_progress",
        /// Carried to the destination.
        Completed = "completed",
        /// Aborted by a nurse or a fault.
        Aborted = "aborted",
        /// Stopped with a person possibly in the sling, until a recovery ends it.
        Held = "held",
        /// Ended by a recovery after a hold.
        Recovered = "recovered",
        /// The server stopped under it; found unfinished at the next start.
        Interrupted = "interrupted",
        /// The robot refused to start it.
        Refused = "refused",
    }
}

impl Outcome {
    /// Whether the transfer has ended (its record no longer changes by itself).
    pub fn is_finished(self) -> bool {
        !matches!(self, Self::InProgress | Self::Held)
    }
}

/// A survey answer (paper §6.2, Figure 16), worst first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum ComfortLevel {
    /// Uncomfortable.
    Uncomfortable,
    /// Acceptable.
    Acceptable,
    /// Good.
    Good,
    /// Comfortable.
    Comfortable,
}

impl ComfortLevel {
    /// Every level, worst first.
    pub const ALL: [Self; 4] = [
        Self::Uncomfortable,
        Self::Acceptable,
        Self::Good,
        Self::Comfortable,
    ];

    /// The stored and wire name.
    pub fn name(self) -> &'static str {
        LEVELS[self as usize]
    }
}
named!(ComfortLevel, "a level");

/// The survey levels' names, worst first ([`ComfortLevel::ALL`] order).
pub const LEVELS: [&str; 4] = ["uncomfortable", "acceptable", "good", "comfortable"];

named! {
    /// What an entry of the event log records.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
    pub enum EventKind("an event kind") {
        /// A phase change (its `name` is the phase entered).
        Phase = "phase",
        /// A fault (its `name` is the fault code).
        Fault = "fault",
        /// A command (its `name` is the command).
        Command = "command",
        /// A lease change.
        Lease = "lease",
        /// A transfer's own record (created, interrupted).
        Transfer = "transfer",
        /// A survey submitted.
        Survey = "survey",
        /// Stored samples the recorder could not take (its `name` is the stream).
        RecordGap = "record_gap",
        /// A lapsed heartbeat that paused the robot (its `name` is `lapse`).
        Heartbeat = "heartbeat",
        /// A simulation control: the speed factor, an injected fault, clearing them.
        Simulation = "simulation",
    }
}

named! {
    /// A survey stage (the core's [`robot_core::tactile::SurveyStage`], with its names on the wire).
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
    pub struct SurveyStage(robot_core::tactile::SurveyStage, "a survey stage") {
        Starting, Lifting, Steady, Lowering
    }
}

named! {
    /// A transfer stage (the core's [`robot_core::plan::Stage`], with its names on the wire).
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
    pub struct TransferStage(robot_core::plan::Stage, "a transfer stage") {
        Approach, Lift, SteadyTransport, Lower
    }
}

/// Longest ward code (ours).
pub const WARD_CODE_MAX: usize = 32;

/// A ward code: 1–32 letters, digits, `-` or `_`, trimmed; it identifies nobody outside the ward
/// (no names fit).
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(try_from = "String", into = "String")]
#[schema(value_type = String, example = "W3-12")]
pub struct WardCode(String);

/// Why a ward code was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("must be 1–{WARD_CODE_MAX} letters, digits, '-' or '_' (no names)")]
pub struct BadWardCode;

impl WardCode {
    /// Parses a ward code (surrounding spaces are dropped).
    pub fn parse(raw: &str) -> Result<Self, BadWardCode> {
        let code = raw.trim();
        if code.is_empty()
            || code.len() > WARD_CODE_MAX
            || !code
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
        {
            return Err(BadWardCode);
        }
        Ok(Self(code.to_string()))
    }

    /// The code.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl std::str::FromStr for WardCode {
    type Err = BadWardCode;
    fn from_str(s: &str) -> Result<Self, BadWardCode> {
        Self::parse(s)
    }
}

impl TryFrom<String> for WardCode {
    type Error = BadWardCode;
    fn try_from(s: String) -> Result<Self, BadWardCode> {
        Self::parse(&s)
    }
}

impl From<WardCode> for String {
    fn from(w: WardCode) -> String {
        w.0
    }
}

impl std::fmt::Display for WardCode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl PartialEq<&str> for WardCode {
    fn eq(&self, other: &&str) -> bool {
        self.0 == *other
    }
}

/// A stored patient (no names: a ward code, height and weight); also its wire form.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema, sqlx::FromRow)]
#[schema(as = Patient)]
pub struct PatientRow {
    /// Id.
    pub id: i64,
    /// Ward code: 1–32 letters, digits, `-` or `_`.
    #[sqlx(try_from = "String")]
    pub ward_code: WardCode,
    /// Height, mm.
    pub height_mm: f64,
    /// Weight, kg.
    pub weight_kg: f64,
    /// When stored (RFC 3339).
    pub created_at: String,
    /// When last changed (RFC 3339).
    pub updated_at: String,
}

/// A patient to store or change, checked (the ward code parsed, height and weight within the
/// robot file's range).
#[derive(Debug, Clone, PartialEq)]
pub struct NewPatient {
    /// Ward code.
    pub ward_code: WardCode,
    /// Height, mm.
    pub height_mm: f64,
    /// Weight, kg.
    pub weight_kg: f64,
}

/// A stored transfer.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct TransferRow {
    /// Id.
    pub id: i64,
    /// Patient.
    pub patient_id: i64,
    /// Source kind.
    pub from_kind: String,
    /// Source seat height, mm.
    pub from_seat_mm: f64,
    /// Destination kind.
    pub to_kind: String,
    /// Destination seat height, mm.
    pub to_seat_mm: f64,
    /// Distance, m.
    pub distance_m: f64,
    /// Planned motion time, s.
    pub planned_duration_s: f64,
    /// Where it stands.
    pub outcome: Outcome,
    /// Who started it.
    pub started_by: Option<i64>,
    /// When (RFC 3339).
    pub started_at: String,
    /// When it ended.
    pub ended_at: Option<String>,
}

/// A phase change of a transfer (from the event log); also its wire form.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema, sqlx::FromRow)]
#[schema(as = PhaseChange)]
pub struct PhaseRow {
    /// The phase entered.
    pub phase: String,
    /// Robot time, s.
    pub robot_time_s: Option<f64>,
    /// When (RFC 3339).
    pub at: String,
}

/// A fault of a transfer (from the event log); also its wire form.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema, sqlx::FromRow)]
#[schema(as = StoredFault)]
pub struct FaultRow {
    /// rod_stall, overload, encoder_dropout, pressure_dropout, vision_lost, obstacle,
    /// emergency_stop or limit_violation.
    pub code: String,
    /// Its rod (1–4), for rod faults.
    pub rod: Option<i64>,
    /// Robot time of detection, s.
    pub robot_time_s: Option<f64>,
    /// What a nurse should know and do.
    pub advice: Option<String>,
    /// When (RFC 3339).
    pub at: String,
}

/// Stored samples the recorder's queue could not take: how many, and over which robot times;
/// also its wire form.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema, sqlx::FromRow)]
#[schema(as = RecordGap)]
pub struct GapRow {
    /// telemetry or pressure_maps.
    pub stream: String,
    /// Samples dropped.
    pub dropped: Option<i64>,
    /// Robot time of the first, s.
    pub from_s: Option<f64>,
    /// Robot time of the last, s.
    pub to_s: Option<f64>,
}

/// Per-rod values stored as a JSON array (rods 1–4); a reading that was not a number is null.
#[derive(Debug, Clone, PartialEq, Default, Serialize, ToSchema)]
#[serde(transparent)]
pub struct PerRod(pub Vec<Option<f64>>);

impl TryFrom<String> for PerRod {
    type Error = serde_json::Error;
    fn try_from(s: String) -> Result<Self, serde_json::Error> {
        serde_json::from_str(&s).map(Self)
    }
}

/// A stage's rod-force summary; also its wire form.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema, sqlx::FromRow)]
#[schema(as = StageSummary)]
pub struct StageSummaryRow {
    /// approach, lift, steady_transport or lower.
    pub stage: TransferStage,
    /// Robot time the stage started, s.
    pub start_s: f64,
    /// Robot time it ended, s.
    pub end_s: f64,
    /// Largest force per rod, N.
    #[sqlx(try_from = "String")]
    #[schema(value_type = Vec<Option<f64>>)]
    pub max_force_n: PerRod,
    /// Smallest force per rod, N.
    #[sqlx(try_from = "String")]
    #[schema(value_type = Vec<Option<f64>>)]
    pub min_force_n: PerRod,
    /// Body angle range, degrees.
    pub body_angle_min_deg: f64,
    /// Body angle range, degrees.
    pub body_angle_max_deg: f64,
}

/// A survey stage's back-pressure summary; also its wire form.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema, sqlx::FromRow)]
#[schema(as = PressureSummary)]
pub struct PressureSummaryRow {
    /// starting, lifting, steady or lowering.
    pub survey_stage: SurveyStage,
    /// Highest taxel, kPa.
    pub peak_kpa: f64,
    /// Lowest, kPa.
    pub min_kpa: f64,
    /// Largest variation, kPa.
    pub max_variation_kpa: f64,
    /// Mean rate of change, kPa/s.
    pub mean_rate_kpa_s: f64,
    /// Maps counted.
    pub maps: i64,
}

/// A transfer's comfort survey; also its wire form (without the nurse).
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema, sqlx::FromRow)]
#[schema(as = Survey)]
pub struct SurveyRow {
    /// The transfer.
    pub transfer_id: i64,
    /// The nurse who submitted it (not on the wire).
    #[serde(skip)]
    pub nurse_id: Option<i64>,
    /// Level while starting.
    pub starting: ComfortLevel,
    /// Level while lifting.
    pub lifting: ComfortLevel,
    /// Level in steady transport.
    pub steady: ComfortLevel,
    /// Level while lowering.
    pub lowering: ComfortLevel,
    /// The overall level.
    pub overall: ComfortLevel,
    /// Free text.
    pub comment: String,
    /// When (RFC 3339).
    pub submitted_at: String,
}

impl SurveyRow {
    /// The answers in [`SURVEY_FIELDS`] order.
    pub fn answers(&self) -> [ComfortLevel; 5] {
        [
            self.starting,
            self.lifting,
            self.steady,
            self.lowering,
            self.overall,
        ]
    }
}

/// The survey's questions: its four stages in order, then overall.
pub const SURVEY_FIELDS: [&str; 5] = ["starting", "lifting", "steady", "lowering", "overall"];

/// A survey to store, checked.
#[derive(Debug, Clone, PartialEq)]
pub struct NewSurvey {
    /// The transfer (finished).
    pub transfer_id: i64,
    /// The nurse.
    pub nurse_id: Option<i64>,
    /// The answers in [`SURVEY_FIELDS`] order.
    pub answers: [ComfortLevel; 5],
    /// Free text, at most `records::COMMENT_MAX` characters.
    pub comment: String,
}

/// A surface of a stored transfer.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct StoredSurface {
    /// chair, wheelchair, bed, sofa or commode.
    pub kind: String,
    /// Seat height, mm.
    pub seat_mm: f64,
}

/// A transfer as listed: the wire form of a [`TransferRow`].
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct TransferSummary {
    /// Id.
    pub id: i64,
    /// Patient.
    pub patient_id: i64,
    /// Source.
    pub from: StoredSurface,
    /// Destination.
    pub to: StoredSurface,
    /// Distance between the surfaces, m.
    pub distance_m: f64,
    /// Planned motion time, s.
    pub planned_duration_s: f64,
    /// Where it stands.
    pub outcome: Outcome,
    /// When it started (RFC 3339).
    pub started_at: String,
    /// When it ended.
    pub ended_at: Option<String>,
}

impl From<&TransferRow> for TransferSummary {
    fn from(t: &TransferRow) -> Self {
        Self {
            id: t.id,
            patient_id: t.patient_id,
            from: StoredSurface {
                kind: t.from_kind.clone(),
                seat_mm: t.from_seat_mm,
            },
            to: StoredSurface {
                kind: t.to_kind.clone(),
                seat_mm: t.to_seat_mm,
            },
            distance_m: t.distance_m,
            planned_duration_s: t.planned_duration_s,
            outcome: t.outcome,
            started_at: t.started_at.clone(),
            ended_at: t.ended_at.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_bad_ones_list_the_choices() {
        for o in Outcome::ALL {
            assert_eq!(Outcome::parse(o.name()), Ok(o));
            assert_eq!(serde_json::to_value(o).unwrap(), o.name());
        }
        let e = ComfortLevel::parse("ecstatic").unwrap_err().to_string();
        assert_eq!(
            e,
            "`ecstatic` is not a level; expected one of uncomfortable, acceptable, good, comfortable"
        );
        let e = serde_json::from_str::<SurveyStage>("\"boarding\"").unwrap_err();
        assert!(e.to_string().contains("starting, lifting"), "{e}");
        assert_eq!(
            serde_json::from_str::<TransferStage>("\"steady_transport\"").unwrap(),
            TransferStage(robot_core::plan::Stage::SteadyTransport)
        );
    }

    #[test]
    fn ward_codes_refuse_names_and_odd_characters() {
        assert_eq!(WardCode::parse(" W3-12 ").unwrap().as_str(), "W3-12");
        assert!(WardCode::parse("Jane Doe").is_err());
        assert!(WardCode::parse("").is_err());
        assert!(WardCode::parse(&"x".repeat(33)).is_err());
        assert!(serde_json::from_str::<WardCode>("\"a b\"").is_err());
    }
}
