-- rsd schema, migration 2: background jobs, imported scenes, consolidation results.

-- Background work (import, processing; later fitting, training, augmentation). A job found
-- 'running' at start-up was interrupted and is marked failed.
CREATE TABLE jobs (
        id          INTEGER PRIMARY KEY AUTOINCREMENT,
        kind        TEXT NOT NULL,
        params      TEXT NOT NULL DEFAULT '{}',     -- JSON
        state       TEXT NOT NULL DEFAULT 'queued'
                    CHECK (state IN ('queued', 'running', 'done', 'failed', 'cancelled')),
        progress    REAL NOT NULL DEFAULT 0,
        stage       TEXT,
        scene_id    INTEGER REFERENCES scenes(id) ON DELETE SET NULL,
        result      TEXT,                           -- JSON
        error       TEXT,
        created_at  TEXT NOT NULL,
        started_at  TEXT,
        finished_at TEXT
);
CREATE INDEX jobs_state ON jobs(state);

-- Where a scene came from: 'recorded', or 'import:export' / 'import:thesis' / 'import:bag'.
ALTER TABLE scenes ADD COLUMN source TEXT NOT NULL DEFAULT 'recorded';
ALTER TABLE scenes ADD COLUMN source_path TEXT;
-- The last consolidation's summary (JSON: counts, fill rates, timings, parameters), also for a
-- scene it rejected; NULL until processed.
ALTER TABLE scenes ADD COLUMN processing TEXT;

-- The consolidation's decision per frame (NULL until processed).
ALTER TABLE frames ADD COLUMN motion_score REAL;
ALTER TABLE frames ADD COLUMN rejected INTEGER;
ALTER TABLE frames ADD COLUMN reject_reason TEXT;

-- One row per processed scene. Depth maps are stored losslessly as raw little-endian
-- arrays (float32 metres / depth units), masks and colour as PNG. Residuals are not
-- stored: raw − proxy_gt recomputes them exactly from the stored frames.
CREATE TABLE scene_gt (
        scene_id     INTEGER PRIMARY KEY REFERENCES scenes(id) ON DELETE CASCADE,
        width        INTEGER NOT NULL,
        height       INTEGER NOT NULL,
        proxy_gt     BLOB NOT NULL,    -- <f4 [H,W], metres, 0 = hole
        median       BLOB NOT NULL,    -- <f4 [H,W], unfilled median in depth units, 0 = none
        valid_count  BLOB NOT NULL,    -- <u2 [H,W]
        pixel_class  BLOB NOT NULL,    -- |u1 [H,W]: 0 hole, 1 measured, 2 filled
        closed_mask  BLOB NOT NULL,    -- |u1 [H,W]: 1 where the closed zero mask removed depth
        color_median BLOB,             -- PNG, RGB8
        params       TEXT NOT NULL,    -- JSON: the parameters used
        summary      TEXT NOT NULL,    -- JSON: counts, fill rates, timings
        processed_at TEXT NOT NULL
);

-- The simulator's clean depth for a simulated recording: what evaluation compares with.
CREATE TABLE scene_truth (
        scene_id INTEGER PRIMARY KEY REFERENCES scenes(id) ON DELETE CASCADE,
        width    INTEGER NOT NULL,
        height   INTEGER NOT NULL,
        depth    BLOB NOT NULL         -- <f4 [H,W], metres, 0 = nothing there
);
