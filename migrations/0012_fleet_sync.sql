-- The fleet sync (issue 16): the robot's side of sending its records to `nursebot fleet serve`.
-- SQLite stays the source of truth; these tables only say what has been sent.
--
-- fleet_outbox: one entry per insert or update of a synced row, in commit order, appended by the
-- triggers below in the same transaction as the row (so nothing committed is ever missed, and a
-- crash loses nothing). It holds the row's key only; the sync task reads the row as it is when it
-- sends it. Entries the fleet has acknowledged are deleted. Telemetry and pressure maps are not in
-- it: their (transfer_id, tick) keys only grow, so the task reads them after its position.
--
-- The triggers write only once sync is enabled (a first `serve --fleet-url` fills the outbox with
-- the records already there, then enables it), so a robot without a fleet stores nothing extra.
CREATE TABLE fleet_sync (
    id INTEGER PRIMARY KEY CHECK (id = 1),
    enabled INTEGER NOT NULL DEFAULT 0,
    -- The positions the fleet last acknowledged (the fleet's own copy is authoritative).
    records_position INTEGER NOT NULL DEFAULT 0,
    telemetry_transfer INTEGER NOT NULL DEFAULT 0,
    telemetry_tick INTEGER NOT NULL DEFAULT -1,
    maps_transfer INTEGER NOT NULL DEFAULT 0,
    maps_tick INTEGER NOT NULL DEFAULT -1,
    last_success_at TEXT
);
INSERT INTO fleet_sync (id) VALUES (1);

CREATE TABLE fleet_outbox (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    record_table TEXT NOT NULL,
    key_id INTEGER NOT NULL,
    key_text TEXT
);

CREATE TRIGGER fleet_outbox_patients_insert AFTER INSERT ON patients
WHEN (SELECT enabled FROM fleet_sync WHERE id = 1) = 1
BEGIN INSERT INTO fleet_outbox (record_table, key_id) VALUES ('patients', NEW.id); END;
CREATE TRIGGER fleet_outbox_patients_update AFTER UPDATE ON patients
WHEN (SELECT enabled FROM fleet_sync WHERE id = 1) = 1
BEGIN INSERT INTO fleet_outbox (record_table, key_id) VALUES ('patients', NEW.id); END;
CREATE TRIGGER fleet_outbox_transfers_insert AFTER INSERT ON transfers
WHEN (SELECT enabled FROM fleet_sync WHERE id = 1) = 1
BEGIN INSERT INTO fleet_outbox (record_table, key_id) VALUES ('transfers', NEW.id); END;
CREATE TRIGGER fleet_outbox_transfers_update AFTER UPDATE ON transfers
WHEN (SELECT enabled FROM fleet_sync WHERE id = 1) = 1
BEGIN INSERT INTO fleet_outbox (record_table, key_id) VALUES ('transfers', NEW.id); END;
CREATE TRIGGER fleet_outbox_events_insert AFTER INSERT ON events
WHEN (SELECT enabled FROM fleet_sync WHERE id = 1) = 1
BEGIN INSERT INTO fleet_outbox (record_table, key_id) VALUES ('events', NEW.id); END;
CREATE TRIGGER fleet_outbox_stage_summaries_insert AFTER INSERT ON stage_summaries
WHEN (SELECT enabled FROM fleet_sync WHERE id = 1) = 1
BEGIN INSERT INTO fleet_outbox (record_table, key_id, key_text)
    VALUES ('stage_summaries', NEW.transfer_id, NEW.stage); END;
CREATE TRIGGER fleet_outbox_pressure_summaries_insert AFTER INSERT ON pressure_summaries
WHEN (SELECT enabled FROM fleet_sync WHERE id = 1) = 1
BEGIN INSERT INTO fleet_outbox (record_table, key_id, key_text)
    VALUES ('pressure_summaries', NEW.transfer_id, NEW.survey_stage); END;
CREATE TRIGGER fleet_outbox_surveys_insert AFTER INSERT ON surveys
WHEN (SELECT enabled FROM fleet_sync WHERE id = 1) = 1
BEGIN INSERT INTO fleet_outbox (record_table, key_id) VALUES ('surveys', NEW.transfer_id); END;
CREATE TRIGGER fleet_outbox_audit_chain_insert AFTER INSERT ON audit_chain
WHEN (SELECT enabled FROM fleet_sync WHERE id = 1) = 1
BEGIN INSERT INTO fleet_outbox (record_table, key_id) VALUES ('audit_chain', NEW.seq); END;
