-- rsd schema, migration 3: physical noise models, their versions and results.

-- A named model. Every change (create, fit, add or remove an effect) makes a new version,
-- so the history of a model is the history of its held-out error.
CREATE TABLE noise_models (
        id         INTEGER PRIMARY KEY AUTOINCREMENT,
        name       TEXT NOT NULL UNIQUE,
        camera     TEXT NOT NULL CHECK (camera IN ('D415', 'D435')),
        created_at TEXT NOT NULL
);

CREATE TABLE noise_model_versions (
        model_id   INTEGER NOT NULL REFERENCES noise_models(id) ON DELETE CASCADE,
        version    INTEGER NOT NULL,              -- 1, 2, ...
        parent     INTEGER,                       -- the version it was made from
        change     TEXT NOT NULL,                 -- 'create', 'fit', 'add-effect ID', 'remove-effect ID'
        effects    TEXT NOT NULL,                 -- 'id,id,...'
        params     TEXT NOT NULL,                 -- JSON array: name, value, ci_lo, ci_hi, se, ...
        fitted     INTEGER NOT NULL DEFAULT 0,
        fit        TEXT,                          -- JSON: scenes, split, likelihood, timing
        scores     TEXT,                          -- JSON: held-out scores of this version
        created_at TEXT NOT NULL,
        PRIMARY KEY (model_id, version)
);

-- Comparisons and diagnoses, newest per (model, version, kind) is what rsdctl shows.
CREATE TABLE noise_model_results (
        id         INTEGER PRIMARY KEY AUTOINCREMENT,
        model_id   INTEGER NOT NULL REFERENCES noise_models(id) ON DELETE CASCADE,
        version    INTEGER NOT NULL,
        kind       TEXT NOT NULL CHECK (kind IN ('comparison', 'diagnosis')),
        job_id     INTEGER,
        result     TEXT NOT NULL,                 -- JSON
        created_at TEXT NOT NULL
);
CREATE INDEX noise_model_results_model ON noise_model_results(model_id, kind, version);

-- Error maps of a comparison (PNG heatmaps), referred to by index from its JSON.
CREATE TABLE noise_model_maps (
        result_id INTEGER NOT NULL REFERENCES noise_model_results(id) ON DELETE CASCADE,
        idx       INTEGER NOT NULL,
        scene_id  INTEGER,
        kind      TEXT NOT NULL,                  -- 'dropout' or 'noise'
        png       BLOB NOT NULL,
        PRIMARY KEY (result_id, idx)
);
