-- rsd schema, migration 5: what each background job said while it ran (rsdctl job log):
-- its start and resumptions, the stages it went through, warnings, and how it ended.
CREATE TABLE job_log (
        job_id  INTEGER NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
        seq     INTEGER NOT NULL,               -- 1, 2, ... per job
        at      TEXT NOT NULL,                  -- ISO 8601 UTC
        level   TEXT NOT NULL CHECK (level IN ('info', 'warning', 'error')),
        message TEXT NOT NULL,
        PRIMARY KEY (job_id, seq)
);
