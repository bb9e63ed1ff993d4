-- nursebot's records. Portable SQL where it can be: INTEGER ids, TEXT timestamps in RFC 3339 UTC,
-- REAL measurements, BLOB pressure maps. Safety records (transfers, events, surveys) are written as
-- they happen; telemetry in batches.

CREATE TABLE users (
    id INTEGER PRIMARY KEY,
    name TEXT NOT NULL,
    role TEXT NOT NULL CHECK (role IN ('nurse', 'reviewer', 'engineer', 'admin')),
    token_hash TEXT NOT NULL UNIQUE,
    created_at TEXT NOT NULL,
    revoked_at TEXT
);

CREATE TABLE patients (
    id INTEGER PRIMARY KEY,
    ward_code TEXT NOT NULL,
    height_mm REAL NOT NULL,
    weight_kg REAL NOT NULL,
    created_at TEXT NOT NULL,
    updated_at TEXT NOT NULL
);
CREATE INDEX patients_ward ON patients (ward_code);

CREATE TABLE transfers (
    id INTEGER PRIMARY KEY,
    patient_id INTEGER NOT NULL REFERENCES patients (id),
    from_kind TEXT NOT NULL,
    from_seat_mm REAL NOT NULL,
    to_kind TEXT NOT NULL,
    to_seat_mm REAL NOT NULL,
    distance_m REAL NOT NULL,
    planned_duration_s REAL NOT NULL,
    -- in_progress, completed, aborted, held, recovered, interrupted
    outcome TEXT NOT NULL,
    started_by INTEGER REFERENCES users (id),
    started_at TEXT NOT NULL,
    ended_at TEXT
);
CREATE INDEX transfers_patient ON transfers (patient_id, started_at);
CREATE INDEX transfers_outcome ON transfers (outcome);

-- Every state change, fault, command (with who gave it), lease change and emergency stop.
CREATE TABLE events (
    id INTEGER PRIMARY KEY,
    transfer_id INTEGER REFERENCES transfers (id),
    kind TEXT NOT NULL,
    name TEXT NOT NULL,
    detail TEXT NOT NULL,
    user_id INTEGER REFERENCES users (id),
    robot_time_s REAL,
    created_at TEXT NOT NULL
);
CREATE INDEX events_transfer ON events (transfer_id, id);

CREATE TABLE stage_summaries (
    transfer_id INTEGER NOT NULL REFERENCES transfers (id),
    stage TEXT NOT NULL,
    start_s REAL NOT NULL,
    end_s REAL NOT NULL,
    max_force_n TEXT NOT NULL,
    min_force_n TEXT NOT NULL,
    body_angle_min_deg REAL NOT NULL,
    body_angle_max_deg REAL NOT NULL
);
CREATE INDEX stage_summaries_transfer ON stage_summaries (transfer_id);

CREATE TABLE pressure_summaries (
    transfer_id INTEGER NOT NULL REFERENCES transfers (id),
    survey_stage TEXT NOT NULL,
    peak_kpa REAL NOT NULL,
    min_kpa REAL NOT NULL,
    max_variation_kpa REAL NOT NULL,
    mean_rate_kpa_s REAL NOT NULL,
    maps INTEGER NOT NULL,
    PRIMARY KEY (transfer_id, survey_stage)
);

CREATE TABLE telemetry (
    transfer_id INTEGER NOT NULL REFERENCES transfers (id),
    tick INTEGER NOT NULL,
    robot_time_s REAL NOT NULL,
    phase TEXT NOT NULL,
    stage TEXT,
    rod1_m REAL, rod2_m REAL, rod3_m REAL, rod4_m REAL,
    force1_n REAL, force2_n REAL, force3_n REAL, force4_n REAL,
    chassis_m REAL, slewing_deg REAL, slide_m REAL, lift_m REAL,
    body_angle_deg REAL,
    pressure_peak_kpa REAL,
    pressure_mean_kpa REAL
);
CREATE INDEX telemetry_transfer ON telemetry (transfer_id, tick);

-- Maps stored compactly: rows × cols little-endian u16, in units of 0.01 kPa.
CREATE TABLE pressure_maps (
    transfer_id INTEGER NOT NULL REFERENCES transfers (id),
    tick INTEGER NOT NULL,
    robot_time_s REAL NOT NULL,
    survey_stage TEXT,
    rows INTEGER NOT NULL,
    cols INTEGER NOT NULL,
    centi_kpa BLOB NOT NULL
);
CREATE INDEX pressure_maps_transfer ON pressure_maps (transfer_id, tick);

CREATE TABLE surveys (
    transfer_id INTEGER PRIMARY KEY REFERENCES transfers (id),
    nurse_id INTEGER REFERENCES users (id),
    starting TEXT NOT NULL,
    lifting TEXT NOT NULL,
    steady TEXT NOT NULL,
    lowering TEXT NOT NULL,
    overall TEXT NOT NULL,
    comment TEXT NOT NULL,
    submitted_at TEXT NOT NULL
);
