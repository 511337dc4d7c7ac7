/* The SQLite store: one database file, schema migrations, cameras, scenes and frames.
 *
 * All calls happen on the loop thread. Every write that must be atomic is one transaction:
 * a frame row and its scene's counters commit together, so a crash leaves counters that
 * match the rows present. */
#pragma once
#include <cJSON.h>
#include <sqlite3.h>
#include <stdbool.h>
#include <stdint.h>

#include "daemon/device/camera.h"
#include "daemon/store/migrations.h"

typedef struct rsd_store rsd_store;

/* Opens (creating if needed) and migrates. On failure *ret_error (malloc'd) says why:
 * a database from a newer rsd is refused with -EPROTONOSUPPORT. */
int rsd_store_open(const char *path, const rsd_migration *migrations, int n_migrations,
                   rsd_store **ret, char **ret_error);
void rsd_store_close(rsd_store *s);   /* NULL-safe */
const char *rsd_store_path(rsd_store *s);
const char *rsd_store_errmsg(rsd_store *s);   /* the last SQLite error, for messages */
/* The connection, for modules with tables of their own (jobs, consolidation). A store is
 * used by one thread only; a worker thread opens its own. */
sqlite3 *rsd_store_db(rsd_store *s);
/* Remembers SQLite's current error for rsd_store_errmsg, rolls back an open transaction,
 * and returns rc as a negative errno. */
int rsd_store_fail(rsd_store *s, int rc);
/* BEGIN IMMEDIATE / COMMIT, errors as negative errno (with the message kept). */
int rsd_store_begin(rsd_store *s);
int rsd_store_commit(rsd_store *s);
int rsd_store_schema_version(rsd_store *s);
/* Caps the database file at about max_bytes (PRAGMA max_page_count): writes beyond fail
 * as a full disk would, with SQLITE_FULL, so a quota behaves like the real thing. */
int rsd_store_set_max_bytes(rsd_store *s, uint64_t max_bytes);

/* Marks scenes left in 'recording' (rsdd died) as failed. Returns how many, or < 0. */
int rsd_store_recover(rsd_store *s);

int rsd_store_camera_upsert(rsd_store *s, const rsd_camera_info *info,
                            const rsd_intrinsics *intr, int n_intr, int64_t *ret_id);

typedef struct rsd_scene_new {
        int64_t camera_id;
        const char *label;
        rsd_camera_mode mode;
        rsd_intrinsics intrinsics;
        double baseline_m, depth_scale;
        rsd_camera_controls controls;
        int frames_requested;
} rsd_scene_new;

int rsd_store_scene_create(rsd_store *s, const rsd_scene_new *n, int64_t *ret_id);

typedef struct rsd_stored_frame {
        int index;
        uint64_t sequence;
        double timestamp_ms;
        const void *depth_png; size_t depth_len;
        const void *color_png; size_t color_len;
        const void *ir_png; size_t ir_len;      /* Y8 left IR, or NULL */
        uint32_t flags;
        double motion_preview;   /* < 0: none */
} rsd_stored_frame;

/* Inserts the frame and bumps the scene's counters in one transaction. */
int rsd_store_frame_add(rsd_store *s, int64_t scene_id, const rsd_stored_frame *f, bool flagged);
int rsd_store_scene_finish(rsd_store *s, int64_t scene_id, const char *state, const char *reason,
                           int frames_dropped);
/* -ENOENT if absent. */
int rsd_store_scene_delete(rsd_store *s, int64_t scene_id);
/* Returns the state into buf, -ENOENT if absent. */
int rsd_store_scene_state(rsd_store *s, int64_t scene_id, char *buf, size_t n);

/* JSON views for the RPC layer (protocol shapes, see proto/PROTOCOL.md). */
int rsd_store_scene_json(rsd_store *s, int64_t scene_id, bool detail, cJSON **ret);
int rsd_store_scene_list_json(rsd_store *s, const char *label, const char *state, int limit,
                              int offset, cJSON **ret);
int rsd_store_scene_counts_json(rsd_store *s, cJSON **ret);

/* scene.get's "frames" array and "processing" object (null when not processed). */
int rsd_store_scene_frames_json(rsd_store *s, int64_t scene_id, cJSON **ret);
int rsd_store_scene_processing_json(rsd_store *s, int64_t scene_id, cJSON **ret);

/* One frame's PNG blobs (malloc'd copies). -ENOENT if absent. */
typedef struct rsd_frame_blobs {
        int index;
        double timestamp_ms;
        uint32_t flags;
        void *depth_png; size_t depth_len;
        void *color_png; size_t color_len;
        void *ir_png; size_t ir_len;            /* NULL: the frame has no IR */
} rsd_frame_blobs;
int rsd_store_frame_get(rsd_store *s, int64_t scene_id, int index, rsd_frame_blobs *ret);
void rsd_frame_blobs_free(rsd_frame_blobs *b);

/* Maps an SQLite result code to a negative errno (SQLITE_FULL → -ENOSPC, ...). */
int rsd_store_errno(int sqlite_rc);
