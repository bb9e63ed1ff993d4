-- The fleet store (issue 16): every robot's records in one PostgreSQL, pushed by each robot's sync
-- task through `nursebot fleet serve` (never straight into the database). Each synced row carries
-- the robot's id and its local key on the robot (its SQLite id, or the natural key where the
-- robot's table has none), so a batch delivered twice is stored once: the primary keys below are
-- the dedup keys. Robot-given timestamps stay the robot's RFC 3339 UTC text (the robot's wall
-- time, compared as text exactly as the robot does), robot_time_s is the robot's control-loop
-- clock, and received_at is the fleet's wall time. No foreign keys between synced tables: rows
-- arrive in the robot's order, but a telemetry stream and the record stream are separate cursors.

-- One row per robot: its sync positions (the last accepted record of each stream) and what it
-- last reported of its state. The fleet server keeps nothing in memory: this is its only state.
CREATE TABLE robots (
    robot_id TEXT PRIMARY KEY,
    registered_at TIMESTAMPTZ NOT NULL DEFAULT now(),
    last_contact_at TIMESTAMPTZ,
    -- The robot's outbox sequence number of the last record accepted (0: none yet).
    records_position BIGINT NOT NULL DEFAULT 0,
    -- The last telemetry sample and pressure map accepted, as (transfer id, tick); (0, -1): none.
    telemetry_transfer BIGINT NOT NULL DEFAULT 0,
    telemetry_tick BIGINT NOT NULL DEFAULT -1,
    maps_transfer BIGINT NOT NULL DEFAULT 0,
    maps_tick BIGINT NOT NULL DEFAULT -1,
    -- The robot's own status at its last push (phase, backlog), JSON.
    status JSONB NOT NULL DEFAULT '{}'
);

-- Fleet tokens, stored hashed (SHA-256 hex) like the robot's: `robot` tokens push for exactly one
-- robot; `reviewer` and `admin` tokens read the review API.
CREATE TABLE tokens (
    id BIGSERIAL PRIMARY KEY,
    name TEXT NOT NULL,
    role TEXT NOT NULL CHECK (role IN ('robot', 'reviewer', 'admin')),
    robot_id TEXT REFERENCES robots (robot_id),
    token_hash TEXT NOT NULL UNIQUE,
    created_at TIMESTAMPTZ NOT NULL DEFAULT now(),
    revoked_at TIMESTAMPTZ,
    CHECK ((role = 'robot') = (robot_id IS NOT NULL))
);

CREATE TABLE patients (
    robot_id TEXT NOT NULL,
    local_id BIGINT NOT NULL,
    ward_code TEXT NOT NULL,
    height_mm DOUBLE PRECISION NOT NULL,
    weight_kg DOUBLE PRECISION NOT NULL,
    created_at TEXT NOT NULL,
    updated_at TEXT NOT NULL,
    received_at TIMESTAMPTZ NOT NULL DEFAULT now(),
    PRIMARY KEY (robot_id, local_id)
);

CREATE TABLE transfers (
    robot_id TEXT NOT NULL,
    local_id BIGINT NOT NULL,
    patient_id BIGINT NOT NULL,
    from_kind TEXT NOT NULL,
    from_seat_mm DOUBLE PRECISION NOT NULL,
    to_kind TEXT NOT NULL,
    to_seat_mm DOUBLE PRECISION NOT NULL,
    distance_m DOUBLE PRECISION NOT NULL,
    planned_duration_s DOUBLE PRECISION NOT NULL,
    outcome TEXT NOT NULL,
    started_by BIGINT,
    started_at TEXT NOT NULL,
    ended_at TEXT,
    received_at TIMESTAMPTZ NOT NULL DEFAULT now(),
    PRIMARY KEY (robot_id, local_id)
);
-- The history page: newest first across the fleet, filtered by time, outcome or patient.
CREATE INDEX transfers_started ON transfers (started_at DESC, robot_id, local_id DESC);
CREATE INDEX transfers_outcome_started ON transfers (outcome, started_at DESC);
CREATE INDEX transfers_patient ON transfers (robot_id, patient_id, started_at);

-- The robot's event log (its audit log of commands, phases, faults, leases, stops).
CREATE TABLE events (
    robot_id TEXT NOT NULL,
    local_id BIGINT NOT NULL,
    transfer_id BIGINT,
    kind TEXT NOT NULL,
    name TEXT NOT NULL,
    detail JSONB NOT NULL,
    user_id BIGINT,
    robot_time_s DOUBLE PRECISION,
    created_at TEXT NOT NULL,
    received_at TIMESTAMPTZ NOT NULL DEFAULT now(),
    PRIMARY KEY (robot_id, local_id)
);
CREATE INDEX events_transfer ON events (robot_id, transfer_id, local_id);
CREATE INDEX events_faults ON events (kind, created_at) WHERE kind = 'fault';

CREATE TABLE stage_summaries (
    robot_id TEXT NOT NULL,
    transfer_id BIGINT NOT NULL,
    stage TEXT NOT NULL,
    start_s DOUBLE PRECISION NOT NULL,
    end_s DOUBLE PRECISION NOT NULL,
    max_force_n TEXT NOT NULL,
    min_force_n TEXT NOT NULL,
    body_angle_min_deg DOUBLE PRECISION NOT NULL,
    body_angle_max_deg DOUBLE PRECISION NOT NULL,
    received_at TIMESTAMPTZ NOT NULL DEFAULT now(),
    PRIMARY KEY (robot_id, transfer_id, stage)
);

CREATE TABLE pressure_summaries (
    robot_id TEXT NOT NULL,
    transfer_id BIGINT NOT NULL,
    survey_stage TEXT NOT NULL,
    peak_kpa DOUBLE PRECISION NOT NULL,
    min_kpa DOUBLE PRECISION NOT NULL,
    max_variation_kpa DOUBLE PRECISION NOT NULL,
    mean_rate_kpa_s DOUBLE PRECISION NOT NULL,
    maps BIGINT NOT NULL,
    received_at TIMESTAMPTZ NOT NULL DEFAULT now(),
    PRIMARY KEY (robot_id, transfer_id, survey_stage)
);

CREATE TABLE surveys (
    robot_id TEXT NOT NULL,
    transfer_id BIGINT NOT NULL,
    nurse_id BIGINT,
    starting TEXT NOT NULL,
    lifting TEXT NOT NULL,
    steady TEXT NOT NULL,
    lowering TEXT NOT NULL,
    overall TEXT NOT NULL,
    comment TEXT NOT NULL,
    submitted_at TEXT NOT NULL,
    received_at TIMESTAMPTZ NOT NULL DEFAULT now(),
    PRIMARY KEY (robot_id, transfer_id)
);

-- The robot's tamper-evident audit chain, copied entry for entry (the fleet can re-verify it).
CREATE TABLE audit_chain (
    robot_id TEXT NOT NULL,
    seq BIGINT NOT NULL,
    record_table TEXT NOT NULL,
    record_id BIGINT NOT NULL,
    record_hash TEXT NOT NULL,
    prev_hash TEXT NOT NULL,
    hash TEXT NOT NULL,
    received_at TIMESTAMPTZ NOT NULL DEFAULT now(),
    PRIMARY KEY (robot_id, seq)
);

-- Raw telemetry (50 Hz while a transfer is active), keyed by the robot's (transfer, tick).
CREATE TABLE telemetry (
    robot_id TEXT NOT NULL,
    transfer_id BIGINT NOT NULL,
    tick BIGINT NOT NULL,
    robot_time_s DOUBLE PRECISION NOT NULL,
    phase TEXT NOT NULL,
    stage TEXT,
    rod1_m DOUBLE PRECISION, rod2_m DOUBLE PRECISION, rod3_m DOUBLE PRECISION, rod4_m DOUBLE PRECISION,
    force1_n DOUBLE PRECISION, force2_n DOUBLE PRECISION, force3_n DOUBLE PRECISION, force4_n DOUBLE PRECISION,
    chassis_m DOUBLE PRECISION, slewing_deg DOUBLE PRECISION, slide_m DOUBLE PRECISION, lift_m DOUBLE PRECISION,
    body_angle_deg DOUBLE PRECISION,
    pressure_peak_kpa DOUBLE PRECISION,
    pressure_mean_kpa DOUBLE PRECISION,
    PRIMARY KEY (robot_id, transfer_id, tick)
);

CREATE TABLE pressure_maps (
    robot_id TEXT NOT NULL,
    transfer_id BIGINT NOT NULL,
    tick BIGINT NOT NULL,
    robot_time_s DOUBLE PRECISION NOT NULL,
    survey_stage TEXT,
    rows INTEGER NOT NULL,
    cols INTEGER NOT NULL,
    -- rows × cols little-endian u16 in units of 0.01 kPa, as on the robot.
    centi_kpa BYTEA NOT NULL,
    PRIMARY KEY (robot_id, transfer_id, tick)
);
