#include "daemon/store/store.h"

#include <errno.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "common/util.h"

struct rsd_store {
        sqlite3 *db;
        char *path;
        /* The message of the last failure, saved before a ROLLBACK can replace SQLite's. */
        char errbuf[256];
};

int rsd_store_errno(int rc) {
        switch (rc & 0xff) {
        case SQLITE_OK: case SQLITE_DONE: case SQLITE_ROW: return 0;
        case SQLITE_FULL: return -ENOSPC;
        case SQLITE_BUSY: case SQLITE_LOCKED: return -EBUSY;
        case SQLITE_NOMEM: return -ENOMEM;
        case SQLITE_READONLY: return -EROFS;
        case SQLITE_CANTOPEN: return -ENOENT;
        case SQLITE_CONSTRAINT: return -EEXIST;
        case SQLITE_CORRUPT: case SQLITE_NOTADB: return -EUCLEAN;
        case SQLITE_TOOBIG: return -E2BIG;
        default: return -EIO;
        }
}

const char *rsd_store_path(rsd_store *s) { return s->path; }
const char *rsd_store_errmsg(rsd_store *s) {
        return s->errbuf[0] ? s->errbuf : sqlite3_errmsg(s->db);
}

sqlite3 *rsd_store_db(rsd_store *s) { return s->db; }

/* Saves the error, ends a transaction SQLite left open (SQLITE_FULL may already have rolled
 * it back), and maps rc to a negative errno. */
int rsd_store_fail(rsd_store *s, int rc) {
        snprintf(s->errbuf, sizeof(s->errbuf), "%s", sqlite3_errmsg(s->db));
        if (!sqlite3_get_autocommit(s->db))
                sqlite3_exec(s->db, "ROLLBACK", NULL, NULL, NULL);
        int r = rsd_store_errno(rc);
        return r < 0 ? r : -EIO;
}

int rsd_store_begin(rsd_store *s) {
        int rc = sqlite3_exec(s->db, "BEGIN IMMEDIATE", NULL, NULL, NULL);
        return rc == SQLITE_OK ? 0 : rsd_store_fail(s, rc);
}

int rsd_store_commit(rsd_store *s) {
        int rc = sqlite3_exec(s->db, "COMMIT", NULL, NULL, NULL);
        return rc == SQLITE_OK ? 0 : rsd_store_fail(s, rc);
}

static void now_iso(char *buf, size_t n) {
        rsd_format_iso8601(rsd_wall_time(), buf, n);
}

static int exec(rsd_store *s, const char *sql) {
        return rsd_store_errno(sqlite3_exec(s->db, sql, NULL, NULL, NULL));
}

int rsd_store_schema_version(rsd_store *s) {
        sqlite3_stmt *st;
        int v = -EIO;
        if (sqlite3_prepare_v2(s->db, "PRAGMA user_version", -1, &st, NULL) != SQLITE_OK)
                return -EIO;
        if (sqlite3_step(st) == SQLITE_ROW)
                v = sqlite3_column_int(st, 0);
        sqlite3_finalize(st);
        return v;
}

int rsd_store_set_max_bytes(rsd_store *s, uint64_t max_bytes) {
        s->errbuf[0] = 0;
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(s->db, "PRAGMA page_size", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_errno(rc);
        int64_t page = sqlite3_step(st) == SQLITE_ROW ? sqlite3_column_int64(st, 0) : 4096;
        sqlite3_finalize(st);
        char sql[80];
        snprintf(sql, sizeof(sql), "PRAGMA max_page_count = %llu",
                 (unsigned long long)(max_bytes / (uint64_t)(page > 0 ? page : 4096)));
        return exec(s, sql);
}

__attribute__((format(printf, 3, 4)))
static int fail_msg(char **ret_error, int r, const char *fmt, ...) {
        if (ret_error) {
                va_list ap;
                va_start(ap, fmt);
                if (vasprintf(ret_error, fmt, ap) < 0)
                        *ret_error = NULL;
                va_end(ap);
        }
        return r;
}

static int migrate(rsd_store *s, const rsd_migration *migs, int n, char **ret_error) {
        int have = rsd_store_schema_version(s);
        if (have < 0)
                return fail_msg(ret_error, have, "cannot read the schema version of %s: %s", s->path,
                                sqlite3_errmsg(s->db));
        if (have > n) {
                char a[64];
                snprintf(a, sizeof(a), "%d, this rsdd knows up to %d", have, n);
                return fail_msg(ret_error, -EPROTONOSUPPORT,
                                "database %s has schema version %s: it was written by a newer rsd; "
                                "upgrade rsd or point --db at another file", s->path, a);
        }
        for (int i = have; i < n; i++) {
                char *err = NULL;
                char sql[64];
                int rc = sqlite3_exec(s->db, "BEGIN IMMEDIATE", NULL, NULL, &err);
                if (rc == SQLITE_OK)
                        rc = sqlite3_exec(s->db, migs[i].sql, NULL, NULL, &err);
                if (rc == SQLITE_OK) {
                        snprintf(sql, sizeof(sql), "PRAGMA user_version = %d", migs[i].version);
                        rc = sqlite3_exec(s->db, sql, NULL, NULL, &err);
                }
                if (rc == SQLITE_OK)
                        rc = sqlite3_exec(s->db, "COMMIT", NULL, NULL, &err);
                if (rc != SQLITE_OK) {
                        int r = rsd_store_errno(rc);
                        char name[128];
                        snprintf(name, sizeof(name), "%s", migs[i].name);
                        fail_msg(ret_error, r, "migration %s failed: %s", name,
                                 err ? err : sqlite3_errmsg(s->db));
                        sqlite3_free(err);
                        sqlite3_exec(s->db, "ROLLBACK", NULL, NULL, NULL);
                        return r;
                }
        }
        return 0;
}

int rsd_store_open(const char *path, const rsd_migration *migs, int n, rsd_store **ret,
                   char **ret_error) {
        if (ret_error)
                *ret_error = NULL;
        rsd_store *s = calloc(1, sizeof(*s));
        if (!s || !(s->path = strdup(path))) {
                free(s);
                return -ENOMEM;
        }
        int rc = sqlite3_open_v2(path, &s->db, SQLITE_OPEN_READWRITE | SQLITE_OPEN_CREATE |
                                 SQLITE_OPEN_NOMUTEX, NULL);
        int r;
        if (rc != SQLITE_OK) {
                r = fail_msg(ret_error, rsd_store_errno(rc), "cannot open database %s: %s", path,
                             s->db ? sqlite3_errmsg(s->db) : sqlite3_errstr(rc));
                goto fail;
        }
        sqlite3_extended_result_codes(s->db, 1);
        sqlite3_busy_timeout(s->db, 5000);
        /* WAL: readers never block the recorder's writes; NORMAL sync is durable across
         * application crashes (kill -9), which is what a scene's atomicity relies on. */
        char *err = NULL;
        rc = sqlite3_exec(s->db, "PRAGMA journal_mode=WAL; PRAGMA synchronous=NORMAL; "
                                 "PRAGMA foreign_keys=ON;", NULL, NULL, &err);
        if (rc != SQLITE_OK) {
                r = fail_msg(ret_error, rsd_store_errno(rc), "cannot use database %s: %s", path,
                             err ? err : sqlite3_errmsg(s->db));
                sqlite3_free(err);
                goto fail;
        }
        r = migrate(s, migs, n, ret_error);
        if (r < 0)
                goto fail;
        *ret = s;
        return 0;
fail:
        rsd_store_close(s);
        return r;
}

void rsd_store_close(rsd_store *s) {
        if (!s)
                return;
        sqlite3_close_v2(s->db);
        free(s->path);
        free(s);
}

int rsd_store_recover(rsd_store *s) {
        s->errbuf[0] = 0;
        /* An import interrupted by a crash is removed: an import is all or nothing. */
        int k = exec(s, "DELETE FROM scenes WHERE state = 'recording' AND source LIKE 'import:%'");
        if (k < 0)
                return k;
        char now[32];
        now_iso(now, sizeof(now));
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(s->db,
                "UPDATE scenes SET state = 'failed', finished_at = ?1, "
                "reason = 'interrupted: rsdd stopped during the recording' WHERE state = 'recording'",
                -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_errno(rc);
        sqlite3_bind_text(st, 1, now, -1, SQLITE_TRANSIENT);
        rc = sqlite3_step(st);
        sqlite3_finalize(st);
        if (rc != SQLITE_DONE)
                return rsd_store_errno(rc);
        return sqlite3_changes(s->db);
}

static int step_done(sqlite3_stmt *st) {
        int rc = sqlite3_step(st);
        sqlite3_finalize(st);
        return rc == SQLITE_DONE ? 0 : rsd_store_errno(rc);
}

int rsd_store_camera_upsert(rsd_store *s, const rsd_camera_info *info, const rsd_intrinsics *intr,
                            int n_intr, int64_t *ret_id) {
        s->errbuf[0] = 0;
        char now[32];
        now_iso(now, sizeof(now));
        int r = exec(s, "BEGIN IMMEDIATE");
        if (r < 0)
                return r;
        sqlite3_stmt *st = NULL;
        int rc = sqlite3_prepare_v2(s->db,
                "INSERT INTO cameras (serial, model, firmware, driver, baseline_m, depth_scale, "
                "calibration_default, first_seen, last_seen) VALUES (?1,?2,?3,?4,?5,?6,?7,?8,?8) "
                "ON CONFLICT(serial) DO UPDATE SET model=excluded.model, firmware=excluded.firmware, "
                "driver=excluded.driver, baseline_m=excluded.baseline_m, depth_scale=excluded.depth_scale, "
                "calibration_default=excluded.calibration_default, last_seen=excluded.last_seen "
                "RETURNING id", -1, &st, NULL);
        if (rc != SQLITE_OK)
                goto fail;
        sqlite3_bind_text(st, 1, info->serial, -1, SQLITE_TRANSIENT);
        sqlite3_bind_text(st, 2, info->model, -1, SQLITE_TRANSIENT);
        sqlite3_bind_text(st, 3, info->firmware, -1, SQLITE_TRANSIENT);
        sqlite3_bind_text(st, 4, info->driver, -1, SQLITE_TRANSIENT);
        sqlite3_bind_double(st, 5, info->baseline_m);
        sqlite3_bind_double(st, 6, info->depth_scale);
        sqlite3_bind_int(st, 7, info->calibration_default);
        sqlite3_bind_text(st, 8, now, -1, SQLITE_TRANSIENT);
        rc = sqlite3_step(st);
        if (rc != SQLITE_ROW)
                goto fail;
        int64_t id = sqlite3_column_int64(st, 0);
        sqlite3_finalize(st);
        st = NULL;
        for (int i = 0; i < n_intr; i++) {
                rc = sqlite3_prepare_v2(s->db,
                        "INSERT OR REPLACE INTO camera_intrinsics (camera_id, width, height, fx, fy, cx, cy) "
                        "VALUES (?1,?2,?3,?4,?5,?6,?7)", -1, &st, NULL);
                if (rc != SQLITE_OK)
                        goto fail;
                sqlite3_bind_int64(st, 1, id);
                sqlite3_bind_int(st, 2, intr[i].width);
                sqlite3_bind_int(st, 3, intr[i].height);
                sqlite3_bind_double(st, 4, intr[i].fx);
                sqlite3_bind_double(st, 5, intr[i].fy);
                sqlite3_bind_double(st, 6, intr[i].cx);
                sqlite3_bind_double(st, 7, intr[i].cy);
                rc = sqlite3_step(st);
                sqlite3_finalize(st);
                st = NULL;
                if (rc != SQLITE_DONE)
                        goto fail;
        }
        rc = sqlite3_exec(s->db, "COMMIT", NULL, NULL, NULL);
        if (rc != SQLITE_OK)
                goto fail;
        *ret_id = id;
        return 0;
fail:
        sqlite3_finalize(st);
        return rsd_store_fail(s, rc);
}

int rsd_store_scene_create(rsd_store *s, const rsd_scene_new *n, int64_t *ret_id) {
        s->errbuf[0] = 0;
        char now[32];
        now_iso(now, sizeof(now));
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(s->db,
                "INSERT INTO scenes (label, camera_id, width, height, fps, fx, fy, cx, cy, baseline_m, "
                "depth_scale, emitter_on, laser_power_mw, exposure_us, gain, state, frames_requested, "
                "created_at) VALUES (?1,?2,?3,?4,?5,?6,?7,?8,?9,?10,?11,?12,?13,?14,?15,'recording',?16,?17)",
                -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_errno(rc);
        sqlite3_bind_text(st, 1, n->label ? n->label : "", -1, SQLITE_TRANSIENT);
        sqlite3_bind_int64(st, 2, n->camera_id);
        sqlite3_bind_int(st, 3, n->mode.width);
        sqlite3_bind_int(st, 4, n->mode.height);
        sqlite3_bind_int(st, 5, n->mode.fps);
        sqlite3_bind_double(st, 6, n->intrinsics.fx);
        sqlite3_bind_double(st, 7, n->intrinsics.fy);
        sqlite3_bind_double(st, 8, n->intrinsics.cx);
        sqlite3_bind_double(st, 9, n->intrinsics.cy);
        sqlite3_bind_double(st, 10, n->baseline_m);
        sqlite3_bind_double(st, 11, n->depth_scale);
        sqlite3_bind_int(st, 12, n->controls.emitter_on);
        sqlite3_bind_int(st, 13, n->controls.laser_power_mw);
        sqlite3_bind_int(st, 14, n->controls.exposure_us);
        sqlite3_bind_int(st, 15, n->controls.gain);
        sqlite3_bind_int(st, 16, n->frames_requested);
        sqlite3_bind_text(st, 17, now, -1, SQLITE_TRANSIENT);
        int r = step_done(st);
        if (r < 0)
                return r;
        *ret_id = sqlite3_last_insert_rowid(s->db);
        return 0;
}

int rsd_store_frame_add(rsd_store *s, int64_t scene_id, const rsd_stored_frame *f, bool flagged) {
        s->errbuf[0] = 0;
        int r = exec(s, "BEGIN IMMEDIATE");
        if (r < 0)
                return r;
        sqlite3_stmt *st = NULL;
        int rc = sqlite3_prepare_v2(s->db,
                "INSERT INTO frames (scene_id, idx, sequence, timestamp_ms, depth_png, color_png, flags, "
                "motion_preview, ir_png) VALUES (?1,?2,?3,?4,?5,?6,?7,?8,?9)", -1, &st, NULL);
        if (rc != SQLITE_OK)
                goto fail;
        sqlite3_bind_int64(st, 1, scene_id);
        sqlite3_bind_int(st, 2, f->index);
        sqlite3_bind_int64(st, 3, (int64_t)f->sequence);
        sqlite3_bind_double(st, 4, f->timestamp_ms);
        sqlite3_bind_blob64(st, 5, f->depth_png, f->depth_len, SQLITE_STATIC);
        if (f->color_png)
                sqlite3_bind_blob64(st, 6, f->color_png, f->color_len, SQLITE_STATIC);
        else
                sqlite3_bind_null(st, 6);
        sqlite3_bind_int(st, 7, (int)f->flags);
        if (f->motion_preview >= 0)
                sqlite3_bind_double(st, 8, f->motion_preview);
        else
                sqlite3_bind_null(st, 8);
        if (f->ir_png)
                sqlite3_bind_blob64(st, 9, f->ir_png, f->ir_len, SQLITE_STATIC);
        else
                sqlite3_bind_null(st, 9);
        rc = sqlite3_step(st);
        sqlite3_finalize(st);
        st = NULL;
        if (rc != SQLITE_DONE)
                goto fail;
        rc = sqlite3_prepare_v2(s->db,
                "UPDATE scenes SET frames_stored = frames_stored + 1, frames_flagged = frames_flagged + ?2, "
                "bytes = bytes + ?3 WHERE id = ?1", -1, &st, NULL);
        if (rc != SQLITE_OK)
                goto fail;
        sqlite3_bind_int64(st, 1, scene_id);
        sqlite3_bind_int(st, 2, flagged ? 1 : 0);
        sqlite3_bind_int64(st, 3, (int64_t)(f->depth_len + f->color_len + (f->ir_png ? f->ir_len : 0)));
        rc = sqlite3_step(st);
        sqlite3_finalize(st);
        st = NULL;
        if (rc != SQLITE_DONE)
                goto fail;
        rc = sqlite3_exec(s->db, "COMMIT", NULL, NULL, NULL);
        if (rc != SQLITE_OK)
                goto fail;
        return 0;
fail:
        sqlite3_finalize(st);
        return rsd_store_fail(s, rc);
}

int rsd_store_scene_finish(rsd_store *s, int64_t scene_id, const char *state, const char *reason,
                           int frames_dropped) {
        s->errbuf[0] = 0;
        char now[32];
        now_iso(now, sizeof(now));
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(s->db,
                "UPDATE scenes SET state = ?2, reason = ?3, frames_dropped = ?4, finished_at = ?5 "
                "WHERE id = ?1", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_errno(rc);
        sqlite3_bind_int64(st, 1, scene_id);
        sqlite3_bind_text(st, 2, state, -1, SQLITE_TRANSIENT);
        if (reason)
                sqlite3_bind_text(st, 3, reason, -1, SQLITE_TRANSIENT);
        else
                sqlite3_bind_null(st, 3);
        sqlite3_bind_int(st, 4, frames_dropped);
        sqlite3_bind_text(st, 5, now, -1, SQLITE_TRANSIENT);
        return step_done(st);
}

int rsd_store_scene_delete(rsd_store *s, int64_t scene_id) {
        s->errbuf[0] = 0;
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(s->db, "DELETE FROM scenes WHERE id = ?1", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_errno(rc);
        sqlite3_bind_int64(st, 1, scene_id);
        int r = step_done(st);
        if (r < 0)
                return r;
        return sqlite3_changes(s->db) > 0 ? 0 : -ENOENT;
}

int rsd_store_scene_state(rsd_store *s, int64_t scene_id, char *buf, size_t n) {
        s->errbuf[0] = 0;
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(s->db, "SELECT state FROM scenes WHERE id = ?1", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_errno(rc);
        sqlite3_bind_int64(st, 1, scene_id);
        rc = sqlite3_step(st);
        int r = rc == SQLITE_ROW ? 0 : rc == SQLITE_DONE ? -ENOENT : rsd_store_errno(rc);
        if (r == 0)
                snprintf(buf, n, "%s", (const char *)sqlite3_column_text(st, 0));
        sqlite3_finalize(st);
        return r;
}

/* Columns shared by the summary and the detail view, in this order. */
#define SCENE_COLUMNS \
        "s.id, s.label, s.state, s.created_at, s.frames_stored, s.width, s.height, s.fps, c.model, " \
        "c.serial, s.reason, s.finished_at, s.frames_requested, s.frames_dropped, s.frames_flagged, " \
        "s.bytes, c.firmware, c.driver, s.baseline_m, s.depth_scale, s.fx, s.fy, s.cx, s.cy, " \
        "s.emitter_on, s.laser_power_mw, s.exposure_us, s.gain, s.source"

static void add_text_or_null(cJSON *o, const char *k, sqlite3_stmt *st, int col) {
        if (sqlite3_column_type(st, col) == SQLITE_NULL)
                cJSON_AddNullToObject(o, k);
        else
                cJSON_AddStringToObject(o, k, (const char *)sqlite3_column_text(st, col));
}

static cJSON *scene_row_json(rsd_store *s, sqlite3_stmt *st, bool detail) {
        cJSON *o = cJSON_CreateObject();
        if (!o)
                return NULL;
        cJSON_AddNumberToObject(o, "id", (double)sqlite3_column_int64(st, 0));
        add_text_or_null(o, "label", st, 1);
        add_text_or_null(o, "state", st, 2);
        add_text_or_null(o, "created_at", st, 3);
        cJSON_AddNumberToObject(o, "frames", sqlite3_column_int(st, 4));
        cJSON_AddNumberToObject(o, "width", sqlite3_column_int(st, 5));
        cJSON_AddNumberToObject(o, "height", sqlite3_column_int(st, 6));
        cJSON_AddNumberToObject(o, "fps", sqlite3_column_int(st, 7));
        add_text_or_null(o, "model", st, 8);
        add_text_or_null(o, "serial", st, 9);
        if (!detail)
                return o;
        add_text_or_null(o, "reason", st, 10);
        add_text_or_null(o, "finished_at", st, 11);
        cJSON_AddNumberToObject(o, "frames_requested", sqlite3_column_int(st, 12));
        cJSON_AddNumberToObject(o, "frames_stored", sqlite3_column_int(st, 4));
        add_text_or_null(o, "source", st, 28);
        cJSON_AddNumberToObject(o, "frames_dropped", sqlite3_column_int(st, 13));
        cJSON_AddNumberToObject(o, "frames_flagged", sqlite3_column_int(st, 14));
        cJSON_AddNumberToObject(o, "bytes", (double)sqlite3_column_int64(st, 15));
        cJSON *cam = cJSON_AddObjectToObject(o, "camera");
        add_text_or_null(cam, "model", st, 8);
        add_text_or_null(cam, "serial", st, 9);
        add_text_or_null(cam, "firmware", st, 16);
        add_text_or_null(cam, "driver", st, 17);
        cJSON_AddNumberToObject(cam, "baseline_m", sqlite3_column_double(st, 18));
        cJSON_AddNumberToObject(cam, "depth_scale", sqlite3_column_double(st, 19));
        cJSON *in = cJSON_AddObjectToObject(o, "intrinsics");
        cJSON_AddNumberToObject(in, "width", sqlite3_column_int(st, 5));
        cJSON_AddNumberToObject(in, "height", sqlite3_column_int(st, 6));
        cJSON_AddNumberToObject(in, "fx", sqlite3_column_double(st, 20));
        cJSON_AddNumberToObject(in, "fy", sqlite3_column_double(st, 21));
        cJSON_AddNumberToObject(in, "cx", sqlite3_column_double(st, 22));
        cJSON_AddNumberToObject(in, "cy", sqlite3_column_double(st, 23));
        cJSON *ctl = cJSON_AddObjectToObject(o, "controls");
        cJSON_AddBoolToObject(ctl, "emitter_on", sqlite3_column_int(st, 24));
        cJSON_AddNumberToObject(ctl, "laser_power_mw", sqlite3_column_int(st, 25));
        cJSON_AddNumberToObject(ctl, "exposure_us", sqlite3_column_int(st, 26));
        cJSON_AddNumberToObject(ctl, "gain", sqlite3_column_int(st, 27));
        cJSON_AddStringToObject(o, "database", s->path);
        return o;
}

int rsd_store_scene_json(rsd_store *s, int64_t scene_id, bool detail, cJSON **ret) {
        s->errbuf[0] = 0;
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(s->db, "SELECT " SCENE_COLUMNS " FROM scenes s JOIN cameras c "
                                    "ON c.id = s.camera_id WHERE s.id = ?1", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_errno(rc);
        sqlite3_bind_int64(st, 1, scene_id);
        rc = sqlite3_step(st);
        int r = 0;
        if (rc == SQLITE_ROW) {
                *ret = scene_row_json(s, st, detail);
                if (!*ret)
                        r = -ENOMEM;
        } else
                r = rc == SQLITE_DONE ? -ENOENT : rsd_store_errno(rc);
        sqlite3_finalize(st);
        return r;
}

int rsd_store_scene_list_json(rsd_store *s, const char *label, const char *state, int limit,
                              int offset, cJSON **ret) {
        s->errbuf[0] = 0;
        static const char where[] = " FROM scenes s JOIN cameras c ON c.id = s.camera_id "
                                    "WHERE (?1 IS NULL OR s.label = ?1) AND (?2 IS NULL OR s.state = ?2)";
        sqlite3_stmt *st = NULL;
        cJSON *res = cJSON_CreateObject();
        cJSON *arr = res ? cJSON_AddArrayToObject(res, "scenes") : NULL;
        int r = -ENOMEM;
        if (!arr)
                goto out;
        char sql[1024];
        snprintf(sql, sizeof(sql), "SELECT count(*)%s", where);
        int rc = sqlite3_prepare_v2(s->db, sql, -1, &st, NULL);
        if (rc != SQLITE_OK)
                goto sqlfail;
        if (label) sqlite3_bind_text(st, 1, label, -1, SQLITE_TRANSIENT);
        if (state) sqlite3_bind_text(st, 2, state, -1, SQLITE_TRANSIENT);
        rc = sqlite3_step(st);
        if (rc != SQLITE_ROW)
                goto sqlfail;
        cJSON_AddNumberToObject(res, "total", (double)sqlite3_column_int64(st, 0));
        sqlite3_finalize(st);
        snprintf(sql, sizeof(sql), "SELECT " SCENE_COLUMNS "%s ORDER BY s.id DESC LIMIT ?3 OFFSET ?4", where);
        rc = sqlite3_prepare_v2(s->db, sql, -1, &st, NULL);
        if (rc != SQLITE_OK)
                goto sqlfail;
        if (label) sqlite3_bind_text(st, 1, label, -1, SQLITE_TRANSIENT);
        if (state) sqlite3_bind_text(st, 2, state, -1, SQLITE_TRANSIENT);
        sqlite3_bind_int(st, 3, limit);
        sqlite3_bind_int(st, 4, offset);
        while ((rc = sqlite3_step(st)) == SQLITE_ROW) {
                cJSON *o = scene_row_json(s, st, false);
                if (!o)
                        goto out;
                cJSON_AddItemToArray(arr, o);
        }
        if (rc != SQLITE_DONE)
                goto sqlfail;
        sqlite3_finalize(st);
        *ret = res;
        return 0;
sqlfail:
        r = rsd_store_errno(rc);
        if (r == 0)
                r = -EIO;
out:
        sqlite3_finalize(st);
        cJSON_Delete(res);
        return r;
}

int rsd_store_scene_counts_json(rsd_store *s, cJSON **ret) {
        s->errbuf[0] = 0;
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(s->db, "SELECT count(*), "
                "coalesce(sum(state = 'recording'), 0), coalesce(sum(state = 'complete'), 0), "
                "coalesce(sum(state = 'failed'), 0), coalesce(sum(state = 'rejected'), 0) FROM scenes",
                -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_errno(rc);
        rc = sqlite3_step(st);
        if (rc != SQLITE_ROW) {
                sqlite3_finalize(st);
                return rsd_store_errno(rc);
        }
        cJSON *o = cJSON_CreateObject();
        static const char *const keys[] = {"total", "recording", "complete", "failed", "rejected"};
        for (int i = 0; o && i < 5; i++)
                cJSON_AddNumberToObject(o, keys[i], (double)sqlite3_column_int64(st, i));
        sqlite3_finalize(st);
        if (!o)
                return -ENOMEM;
        *ret = o;
        return 0;
}

static int dup_blob(sqlite3_stmt *st, int col, void **ret, size_t *ret_len) {
        *ret = NULL;
        *ret_len = 0;
        if (sqlite3_column_type(st, col) == SQLITE_NULL)
                return 0;
        int n = sqlite3_column_bytes(st, col);
        const void *p = sqlite3_column_blob(st, col);
        void *b = malloc(n > 0 ? (size_t)n : 1);
        if (!b)
                return -ENOMEM;
        if (n > 0)
                memcpy(b, p, (size_t)n);
        *ret = b;
        *ret_len = (size_t)n;
        return 0;
}

int rsd_store_frame_get(rsd_store *s, int64_t scene_id, int index, rsd_frame_blobs *ret) {
        s->errbuf[0] = 0;
        memset(ret, 0, sizeof(*ret));
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(s->db, "SELECT idx, timestamp_ms, flags, depth_png, color_png, ir_png "
                                    "FROM frames WHERE scene_id = ?1 AND idx = ?2", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_errno(rc);
        sqlite3_bind_int64(st, 1, scene_id);
        sqlite3_bind_int(st, 2, index);
        rc = sqlite3_step(st);
        int r;
        if (rc == SQLITE_ROW) {
                ret->index = sqlite3_column_int(st, 0);
                ret->timestamp_ms = sqlite3_column_double(st, 1);
                ret->flags = (uint32_t)sqlite3_column_int(st, 2);
                r = dup_blob(st, 3, &ret->depth_png, &ret->depth_len);
                if (r == 0)
                        r = dup_blob(st, 4, &ret->color_png, &ret->color_len);
                if (r == 0)
                        r = dup_blob(st, 5, &ret->ir_png, &ret->ir_len);
        } else
                r = rc == SQLITE_DONE ? -ENOENT : rsd_store_errno(rc);
        sqlite3_finalize(st);
        if (r < 0)
                rsd_frame_blobs_free(ret);
        return r;
}

void rsd_frame_blobs_free(rsd_frame_blobs *b) {
        free(b->depth_png);
        free(b->color_png);
        free(b->ir_png);
        b->depth_png = b->color_png = b->ir_png = NULL;
}

int rsd_store_scene_frames_json(rsd_store *s, int64_t scene_id, cJSON **ret) {
        s->errbuf[0] = 0;
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(s->db, "SELECT idx, timestamp_ms, flags, motion_score, rejected, reject_reason "
                                    "FROM frames WHERE scene_id = ?1 ORDER BY idx", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        sqlite3_bind_int64(st, 1, scene_id);
        cJSON *arr = cJSON_CreateArray();
        while ((rc = sqlite3_step(st)) == SQLITE_ROW) {
                cJSON *f = cJSON_CreateObject();
                cJSON_AddNumberToObject(f, "index", sqlite3_column_int(st, 0));
                cJSON_AddNumberToObject(f, "timestamp_ms", sqlite3_column_double(st, 1));
                cJSON_AddNumberToObject(f, "flags", sqlite3_column_int(st, 2));
                if (sqlite3_column_type(st, 3) == SQLITE_NULL)
                        cJSON_AddNullToObject(f, "motion_score");
                else
                        cJSON_AddNumberToObject(f, "motion_score", sqlite3_column_double(st, 3));
                if (sqlite3_column_type(st, 4) == SQLITE_NULL)
                        cJSON_AddNullToObject(f, "rejected");
                else
                        cJSON_AddBoolToObject(f, "rejected", sqlite3_column_int(st, 4));
                add_text_or_null(f, "reason", st, 5);
                cJSON_AddItemToArray(arr, f);
        }
        sqlite3_finalize(st);
        if (rc != SQLITE_DONE) {
                cJSON_Delete(arr);
                return rsd_store_fail(s, rc);
        }
        *ret = arr;
        return 0;
}

int rsd_store_scene_processing_json(rsd_store *s, int64_t scene_id, cJSON **ret) {
        s->errbuf[0] = 0;
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(s->db, "SELECT processing FROM scenes WHERE id = ?1", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        sqlite3_bind_int64(st, 1, scene_id);
        rc = sqlite3_step(st);
        if (rc != SQLITE_ROW) {
                sqlite3_finalize(st);
                return rc == SQLITE_DONE ? -ENOENT : rsd_store_fail(s, rc);
        }
        const char *text = (const char *)sqlite3_column_text(st, 0);
        cJSON *o = text ? cJSON_Parse(text) : NULL;
        sqlite3_finalize(st);
        *ret = o ? o : cJSON_CreateNull();
        return 0;
}
