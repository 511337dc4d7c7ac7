-- rsd schema, migration 4: learned (VAE) noise models next to the physical ones.

-- 'physical': a list of named effects with parameters (migration 3); 'vae': a conditional VAE
-- trained by a vae_train job, its weights in vae_weights.
ALTER TABLE noise_models ADD COLUMN kind TEXT NOT NULL DEFAULT 'physical' CHECK (kind IN ('physical', 'vae'));

-- The weights of a VAE version: a safetensors file (daemon/vae/FORMAT.md) without optimizer
-- state, and its configuration as JSON (also inside the file, here for queries).
CREATE TABLE vae_weights (
        model_id   INTEGER NOT NULL,
        version    INTEGER NOT NULL,
        config     TEXT NOT NULL,
        weights    BLOB NOT NULL,
        PRIMARY KEY (model_id, version),
        FOREIGN KEY (model_id, version) REFERENCES noise_model_versions(model_id, version) ON DELETE CASCADE
);
