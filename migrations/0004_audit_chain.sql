-- The tamper-evident audit log (server/src/audit.rs): one entry per safety record (every row of
-- events and surveys), appended in the transaction that inserts the record. An entry holds the
-- SHA-256 of the record's columns, the previous entry's hash and its own hash over both, so a
-- record changed, removed or inserted out of order breaks the chain (`nursebot audit verify`).
CREATE TABLE audit_chain (
    seq INTEGER PRIMARY KEY,
    record_table TEXT NOT NULL,
    record_id INTEGER NOT NULL,
    record_hash TEXT NOT NULL,
    prev_hash TEXT NOT NULL,
    hash TEXT NOT NULL,
    UNIQUE (record_table, record_id)
);
