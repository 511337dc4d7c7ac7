-- rsd schema, migration 1: cameras, scenes, frames.
-- Migrations are applied in order inside one transaction each; PRAGMA user_version records
-- the last one applied. Never edit a migration that has shipped: add the next number.

CREATE TABLE cameras (
        id                  INTEGER PRIMARY KEY,
        serial              TEXT NOT NULL UNIQUE,
        model               TEXT NOT NULL,
        firmware            TEXT NOT NULL DEFAULT '',
        driver              TEXT NOT NULL,
        baseline_m          REAL NOT NULL,
        depth_scale         REAL NOT NULL,
        calibration_default INTEGER NOT NULL DEFAULT 0,
        first_seen          TEXT NOT NULL,
        last_seen           TEXT NOT NULL
);

-- Intrinsics per resolution, as the camera reported them (calibration or per-model default).
CREATE TABLE camera_intrinsics (
        camera_id INTEGER NOT NULL REFERENCES cameras(id) ON DELETE CASCADE,
        width     INTEGER NOT NULL,
        height    INTEGER NOT NULL,
        fx REAL NOT NULL, fy REAL NOT NULL, cx REAL NOT NULL, cy REAL NOT NULL,
        PRIMARY KEY (camera_id, width, height)
);

CREATE TABLE scenes (
        id               INTEGER PRIMARY KEY AUTOINCREMENT,   -- never reused: jobs refer to scenes by id
        label            TEXT NOT NULL DEFAULT '',
        camera_id        INTEGER NOT NULL REFERENCES cameras(id),
        width            INTEGER NOT NULL,
        height           INTEGER NOT NULL,
        fps              INTEGER NOT NULL,
        -- the calibration and controls in effect for this recording (noise depends on them)
        fx REAL NOT NULL, fy REAL NOT NULL, cx REAL NOT NULL, cy REAL NOT NULL,
        baseline_m       REAL NOT NULL,
        depth_scale      REAL NOT NULL,
        emitter_on       INTEGER NOT NULL DEFAULT 1,
        laser_power_mw   INTEGER NOT NULL DEFAULT 0,
        exposure_us      INTEGER NOT NULL DEFAULT 0,
        gain             INTEGER NOT NULL DEFAULT 0,
        state            TEXT NOT NULL DEFAULT 'recording'
                         CHECK (state IN ('recording', 'complete', 'rejected', 'failed')),
        reason           TEXT,
        frames_requested INTEGER NOT NULL,
        frames_stored    INTEGER NOT NULL DEFAULT 0,
        frames_dropped   INTEGER NOT NULL DEFAULT 0,
        frames_flagged   INTEGER NOT NULL DEFAULT 0,
        bytes            INTEGER NOT NULL DEFAULT 0,
        created_at       TEXT NOT NULL,
        finished_at      TEXT
);
CREATE INDEX scenes_state ON scenes(state);
CREATE INDEX scenes_label ON scenes(label);

-- flags: bit 0 a scripted simulator disturbance touched the frame (ground truth for tests),
--        bit 1 the live motion preview flagged it.
CREATE TABLE frames (
        id             INTEGER PRIMARY KEY,
        scene_id       INTEGER NOT NULL REFERENCES scenes(id) ON DELETE CASCADE,
        idx            INTEGER NOT NULL,
        sequence       INTEGER NOT NULL,
        timestamp_ms   REAL NOT NULL,
        depth_png      BLOB NOT NULL,
        color_png      BLOB,
        flags          INTEGER NOT NULL DEFAULT 0,
        motion_preview REAL,
        UNIQUE (scene_id, idx)
);
