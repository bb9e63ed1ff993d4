-- Each spreader rod's duty-cycle budget (issue 15): the on-time it has used, and when that was
-- saved (Unix milliseconds, wall time), so a restart knows how long the rods have rested since.
CREATE TABLE rod_duty (
    rod INTEGER PRIMARY KEY CHECK (rod BETWEEN 1 AND 4),
    used_s REAL NOT NULL CHECK (used_s >= 0),
    saved_at_ms INTEGER NOT NULL
);
