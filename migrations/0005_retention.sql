-- Retention (issue 12): which transfers' raw telemetry and pressure maps were pruned, when, and
-- how much, so a reader of an old transfer knows why its curves are gone. Summaries, surveys and
-- the event log are never pruned.
CREATE TABLE raw_data_pruned (
    transfer_id INTEGER PRIMARY KEY REFERENCES transfers (id),
    pruned_at TEXT NOT NULL,
    -- The retention in force: raw data of transfers that ended before this was pruned.
    cutoff TEXT NOT NULL,
    telemetry_rows INTEGER NOT NULL,
    pressure_maps INTEGER NOT NULL
);
