/* Store: migrations (fresh, re-run, newer-version refusal, a failing migration rolls back),
 * scenes and frames round-trip, recovery of interrupted scenes. */
#include <errno.h>
#include <stdlib.h>
#include <unistd.h>

#include "check.h"
#include "daemon/store/store.h"

static char dir[] = "/tmp/rsd-test-store-XXXXXX";

static char *db_path(const char *name) {
        static char buf[256];
        snprintf(buf, sizeof(buf), "%s/%s", dir, name);
        return buf;
}

static int exec_sql(const char *path, const char *sql) {
        sqlite3 *db;
        if (sqlite3_open(path, &db) != SQLITE_OK)
                return -1;
        int rc = sqlite3_exec(db, sql, NULL, NULL, NULL);
        sqlite3_close(db);
        return rc;
}

static long long query_int(const char *path, const char *sql) {
        sqlite3 *db;
        sqlite3_stmt *st;
        long long v = -999;
        if (sqlite3_open(path, &db) != SQLITE_OK)
                return v;
        if (sqlite3_prepare_v2(db, sql, -1, &st, NULL) == SQLITE_OK && sqlite3_step(st) == SQLITE_ROW)
                v = sqlite3_column_int64(st, 0);
        sqlite3_finalize(st);
        sqlite3_close(db);
        return v;
}

static const char *query_text(const char *path, const char *sql) {
        static char buf[128];
        sqlite3 *db;
        sqlite3_stmt *st;
        snprintf(buf, sizeof(buf), "(error)");
        if (sqlite3_open(path, &db) != SQLITE_OK)
                return buf;
        if (sqlite3_prepare_v2(db, sql, -1, &st, NULL) == SQLITE_OK && sqlite3_step(st) == SQLITE_ROW)
                snprintf(buf, sizeof(buf), "%s", (const char *)sqlite3_column_text(st, 0));
        sqlite3_finalize(st);
        sqlite3_close(db);
        return buf;
}

static void test_migrations(void) {
        char *path = db_path("m.db");
        rsd_store *s = NULL;
        char *err = NULL;
        CHECK_INT(rsd_store_open(path, rsd_migrations, rsd_migrations_count, &s, &err), 0);
        CHECK(err == NULL);
        CHECK_INT(rsd_store_schema_version(s), rsd_migrations_count);
        rsd_store_close(s);
        CHECK_INT(query_int(path, "SELECT count(*) FROM sqlite_master WHERE name IN ('cameras','scenes','frames')"), 3);
        CHECK_STR(query_text(path, "PRAGMA journal_mode"), "wal");

        /* re-run: nothing applied twice, version unchanged */
        CHECK_INT(rsd_store_open(path, rsd_migrations, rsd_migrations_count, &s, &err), 0);
        CHECK_INT(rsd_store_schema_version(s), rsd_migrations_count);
        rsd_store_close(s);

        /* a database from a newer rsd is refused, with a message that says so */
        CHECK_INT(exec_sql(path, "PRAGMA user_version = 99"), SQLITE_OK);
        s = NULL;
        CHECK_INT(rsd_store_open(path, rsd_migrations, rsd_migrations_count, &s, &err), -EPROTONOSUPPORT);
        CHECK(s == NULL);
        CHECK(err && strstr(err, "newer") && strstr(err, "99"));
        free(err);
        err = NULL;
        CHECK_INT(query_int(path, "PRAGMA user_version"), 99);   /* untouched */

        /* a failing migration leaves the database at the last good version */
        char *p2 = db_path("broken.db");
        const rsd_migration broken[] = {
                rsd_migrations[0],
                {2, "002-broken.sql", "CREATE TABLE ok_part (x); CREATE TABLE scenes (dup);"},
        };
        CHECK(rsd_store_open(p2, broken, 2, &s, &err) < 0);
        CHECK(err && strstr(err, "002-broken.sql"));
        free(err);
        err = NULL;
        CHECK_INT(query_int(p2, "PRAGMA user_version"), 1);
        CHECK_INT(query_int(p2, "SELECT count(*) FROM sqlite_master WHERE name = 'ok_part'"), 0);
        /* and a good list still opens it */
        CHECK_INT(rsd_store_open(p2, rsd_migrations, rsd_migrations_count, &s, &err), 0);
        rsd_store_close(s);

        /* a database made before migration 6 (IR) upgrades: its frames keep working, with
         * no IR */
        char *p3 = db_path("pre-ir.db");
        CHECK(rsd_migrations_count >= 6 && rsd_migrations[5].version == 6);
        CHECK_INT(rsd_store_open(p3, rsd_migrations, 5, &s, &err), 0);
        CHECK_INT(rsd_store_schema_version(s), 5);
        rsd_store_close(s);
        CHECK_INT(exec_sql(p3, "INSERT INTO cameras (id, serial, model, driver, baseline_m, depth_scale, first_seen, last_seen) "
                               "VALUES (1, 'S', 'D435', 'sim', 0.05, 0.001, 'x', 'x');"
                               "INSERT INTO scenes (id, camera_id, width, height, fps, fx, fy, cx, cy, baseline_m, depth_scale, "
                               "frames_requested, created_at) VALUES (1, 1, 4, 2, 30, 1, 1, 2, 1, 0.05, 0.001, 1, 'x');"
                               "INSERT INTO frames (scene_id, idx, sequence, timestamp_ms, depth_png, color_png) "
                               "VALUES (1, 0, 0, 33.3, x'0102', x'03');"), SQLITE_OK);
        CHECK_INT(rsd_store_open(p3, rsd_migrations, rsd_migrations_count, &s, &err), 0);
        CHECK_INT(rsd_store_schema_version(s), rsd_migrations_count);
        rsd_frame_blobs fb;
        CHECK_INT(rsd_store_frame_get(s, 1, 0, &fb), 0);
        CHECK_INT(fb.depth_len, 2);
        CHECK_INT(fb.color_len, 1);
        CHECK(fb.ir_png == NULL && fb.ir_len == 0);
        rsd_frame_blobs_free(&fb);
        rsd_store_close(s);
        CHECK_INT(query_int(p3, "SELECT count(*) FROM pragma_table_info('frames') WHERE name = 'ir_png'"), 1);
        CHECK_INT(query_int(p3, "SELECT count(*) FROM pragma_table_info('scene_gt') WHERE name = 'ir_median'"), 1);
        CHECK_INT(query_int(p3, "SELECT count(*) FROM frames WHERE ir_png IS NULL"), 1);
}

static void test_scenes_and_recovery(void) {
        char *path = db_path("s.db");
        rsd_store *s;
        char *err = NULL;
        CHECK_INT(rsd_store_open(path, rsd_migrations, rsd_migrations_count, &s, &err), 0);
        rsd_camera_info info = {.model = "D435", .serial = "SIM1", .firmware = "x", .driver = "sim",
                                .baseline_m = 0.05, .depth_scale = 0.001};
        rsd_intrinsics in = {424, 240, 212.1, 212.1, 212, 120};
        int64_t cam, cam2;
        CHECK_INT(rsd_store_camera_upsert(s, &info, &in, 1, &cam), 0);
        CHECK_INT(rsd_store_camera_upsert(s, &info, &in, 1, &cam2), 0);
        CHECK_INT(cam, cam2);   /* keyed on the serial */
        rsd_scene_new n = {.camera_id = cam, .label = "desk", .mode = {424, 240, 90}, .intrinsics = in,
                           .baseline_m = 0.05, .depth_scale = 0.001, .frames_requested = 3};
        int64_t a, b;
        CHECK_INT(rsd_store_scene_create(s, &n, &a), 0);
        CHECK_INT(rsd_store_scene_create(s, &n, &b), 0);
        uint8_t blob[10] = {1, 2, 3};
        rsd_stored_frame f = {.index = 0, .depth_png = blob, .depth_len = 10, .color_png = blob, .color_len = 5,
                              .motion_preview = -1};
        CHECK_INT(rsd_store_frame_add(s, a, &f, true), 0);
        CHECK_INT(rsd_store_frame_add(s, a, &f, false), -EEXIST);   /* same index twice */
        f.index = 1;
        CHECK_INT(rsd_store_frame_add(s, a, &f, false), 0);
        CHECK_INT(rsd_store_scene_finish(s, a, "complete", NULL, 2), 0);

        cJSON *j;
        CHECK_INT(rsd_store_scene_json(s, a, true, &j), 0);
        CHECK_INT(cJSON_GetObjectItem(j, "frames")->valueint, 2);
        CHECK_INT(cJSON_GetObjectItem(j, "frames_flagged")->valueint, 1);
        CHECK_INT(cJSON_GetObjectItem(j, "frames_dropped")->valueint, 2);
        CHECK_INT(cJSON_GetObjectItem(j, "bytes")->valueint, 30);
        CHECK_STR(cJSON_GetObjectItem(j, "state")->valuestring, "complete");
        cJSON_Delete(j);
        CHECK_INT(rsd_store_scene_json(s, 999, false, &j), -ENOENT);

        rsd_frame_blobs fb;
        CHECK_INT(rsd_store_frame_get(s, a, 1, &fb), 0);
        CHECK_INT(fb.depth_len, 10);
        CHECK(memcmp(fb.depth_png, blob, 10) == 0);
        CHECK(fb.ir_png == NULL);
        rsd_frame_blobs_free(&fb);
        /* a frame with IR: stored, counted in the bytes, read back */
        uint8_t irb[4] = {9, 8, 7, 6};
        f.index = 2;
        f.ir_png = irb;
        f.ir_len = 4;
        CHECK_INT(rsd_store_frame_add(s, a, &f, false), 0);
        CHECK_INT(rsd_store_frame_get(s, a, 2, &fb), 0);
        CHECK(fb.ir_len == 4 && fb.ir_png && memcmp(fb.ir_png, irb, 4) == 0);
        rsd_frame_blobs_free(&fb);
        CHECK_INT(rsd_store_frame_get(s, a, 7, &fb), -ENOENT);

        CHECK_INT(rsd_store_scene_list_json(s, "desk", NULL, 10, 0, &j), 0);
        CHECK_INT(cJSON_GetObjectItem(j, "total")->valueint, 2);
        CHECK_INT(cJSON_GetArraySize(cJSON_GetObjectItem(j, "scenes")), 2);
        cJSON_Delete(j);
        CHECK_INT(rsd_store_scene_list_json(s, NULL, "complete", 10, 0, &j), 0);
        CHECK_INT(cJSON_GetObjectItem(j, "total")->valueint, 1);
        cJSON_Delete(j);

        /* b was left 'recording' as if rsdd died: recovery marks exactly it failed */
        rsd_store_close(s);
        CHECK_INT(rsd_store_open(path, rsd_migrations, rsd_migrations_count, &s, &err), 0);
        CHECK_INT(rsd_store_recover(s), 1);
        char state[32];
        CHECK_INT(rsd_store_scene_state(s, b, state, sizeof(state)), 0);
        CHECK_STR(state, "failed");
        CHECK_INT(rsd_store_scene_state(s, a, state, sizeof(state)), 0);
        CHECK_STR(state, "complete");
        CHECK_INT(rsd_store_recover(s), 0);

        /* deleting a scene takes its frames (foreign keys are on) */
        CHECK_INT(rsd_store_scene_delete(s, a), 0);
        CHECK_INT(rsd_store_scene_delete(s, a), -ENOENT);
        rsd_store_close(s);
        CHECK_INT(query_int(path, "SELECT count(*) FROM frames"), 0);
        CHECK_STR(query_text(path, "PRAGMA integrity_check"), "ok");
}

int main(void) {
        if (!mkdtemp(dir))
                return 99;
        test_migrations();
        test_scenes_and_recovery();
        char cmd[300];
        snprintf(cmd, sizeof(cmd), "rm -rf %s", dir);
        if (system(cmd) != 0)
                fprintf(stderr, "cannot remove %s\n", dir);
        return check_report("test_store");
}
