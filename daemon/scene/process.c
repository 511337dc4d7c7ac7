#include "daemon/scene/process.h"

#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <uv.h>

#include "common/log.h"
#include "common/util.h"
#include "daemon/consolidate/consolidate.h"
#include "daemon/image/image.h"

/* ---- stored consolidation results ---- */

static int blob_copy(sqlite3_stmt *st, int col, size_t want, void **ret) {
        size_t n = (size_t)sqlite3_column_bytes(st, col);
        if (want && n != want)
                return -EBADMSG;
        void *p = malloc(n ? n : 1);
        if (!p)
                return -ENOMEM;
        if (n)
                memcpy(p, sqlite3_column_blob(st, col), n);
        *ret = p;
        return (int)0;
}

void rsd_scene_gt_free(rsd_scene_gt *g) {
        free(g->proxy_gt);
        free(g->median);
        free(g->valid_count);
        free(g->pixel_class);
        free(g->closed_mask);
        free(g->color_median_png);
        free(g->ir_median_png);
        cJSON_Delete(g->summary);
        cJSON_Delete(g->params);
        memset(g, 0, sizeof(*g));
}

int rsd_scene_gt_load(rsd_store *s, int64_t scene_id, rsd_scene_gt *g) {
        memset(g, 0, sizeof(*g));
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(rsd_store_db(s), "SELECT width, height, proxy_gt, median, valid_count, "
                                    "pixel_class, closed_mask, color_median, summary, params, ir_median FROM scene_gt "
                                    "WHERE scene_id = ?1", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        sqlite3_bind_int64(st, 1, scene_id);
        rc = sqlite3_step(st);
        int r = 0;
        if (rc != SQLITE_ROW) {
                r = rc == SQLITE_DONE ? -ENOENT : rsd_store_fail(s, rc);
                sqlite3_finalize(st);
                return r;
        }
        g->width = sqlite3_column_int(st, 0);
        g->height = sqlite3_column_int(st, 1);
        size_t n = (size_t)g->width * g->height;
        if ((r = blob_copy(st, 2, n * 4, (void **)&g->proxy_gt)) < 0 ||
            (r = blob_copy(st, 3, n * 4, (void **)&g->median)) < 0 ||
            (r = blob_copy(st, 4, n * 2, (void **)&g->valid_count)) < 0 ||
            (r = blob_copy(st, 5, n, (void **)&g->pixel_class)) < 0 ||
            (r = blob_copy(st, 6, n, (void **)&g->closed_mask)) < 0)
                goto out;
        if (sqlite3_column_type(st, 7) != SQLITE_NULL) {
                g->color_median_len = (size_t)sqlite3_column_bytes(st, 7);
                if ((r = blob_copy(st, 7, 0, &g->color_median_png)) < 0)
                        goto out;
        }
        if (sqlite3_column_type(st, 10) != SQLITE_NULL) {
                g->ir_median_len = (size_t)sqlite3_column_bytes(st, 10);
                if ((r = blob_copy(st, 10, 0, &g->ir_median_png)) < 0)
                        goto out;
        }
        g->summary = cJSON_Parse((const char *)sqlite3_column_text(st, 8));
        g->params = cJSON_Parse((const char *)sqlite3_column_text(st, 9));
out:
        sqlite3_finalize(st);
        if (r < 0)
                rsd_scene_gt_free(g);
        return r;
}

int rsd_scene_truth_save(rsd_store *s, int64_t scene_id, int w, int h, const float *depth_m) {
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(rsd_store_db(s), "INSERT OR REPLACE INTO scene_truth (scene_id, width, "
                                    "height, depth) VALUES (?1, ?2, ?3, ?4)", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        sqlite3_bind_int64(st, 1, scene_id);
        sqlite3_bind_int(st, 2, w);
        sqlite3_bind_int(st, 3, h);
        sqlite3_bind_blob64(st, 4, depth_m, (sqlite3_uint64)w * h * 4, SQLITE_STATIC);
        rc = sqlite3_step(st);
        sqlite3_finalize(st);
        return rc == SQLITE_DONE ? 0 : rsd_store_fail(s, rc);
}

int rsd_scene_truth_load(rsd_store *s, int64_t scene_id, int *ret_w, int *ret_h, float **ret) {
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(rsd_store_db(s), "SELECT width, height, depth FROM scene_truth WHERE "
                                    "scene_id = ?1", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        sqlite3_bind_int64(st, 1, scene_id);
        rc = sqlite3_step(st);
        int r;
        if (rc == SQLITE_ROW) {
                *ret_w = sqlite3_column_int(st, 0);
                *ret_h = sqlite3_column_int(st, 1);
                r = blob_copy(st, 2, (size_t)*ret_w * *ret_h * 4, (void **)ret);
        } else
                r = rc == SQLITE_DONE ? -ENOENT : rsd_store_fail(s, rc);
        sqlite3_finalize(st);
        return r;
}

static int ir_decode(const rsd_frame_blobs *b, int width, int height, uint8_t **ret_ir) {
        int w, h;
        uint8_t *ir = NULL;
        int k = rsd_png_decode_gray8(b->ir_png, b->ir_len, &w, &h, &ir);
        if (k == 0 && (w != width || h != height)) {
                free(ir);
                k = -EBADMSG;
        }
        if (k == 0)
                *ret_ir = ir;
        return k;
}

/* Decodes blobs already read: depth must be 16-bit grey, colour RGB8, IR Y8, all width×height.
 * ret_ir may be NULL (IR not wanted); *ret_ir is NULL when the frame has none. */
static int blobs_decode(const rsd_frame_blobs *b, int width, int height, uint16_t **ret_depth, uint8_t **ret_color,
                        uint8_t **ret_ir) {
        int w, h, ch, bits;
        void *depth = NULL, *color = NULL;
        uint8_t *ir = NULL;
        int k = rsd_png_decode(b->depth_png, b->depth_len, &w, &h, &ch, &bits, &depth);
        if (k == 0 && (w != width || h != height || ch != 1 || bits != 16))
                k = -EBADMSG;
        if (k == 0 && b->color_png) {
                k = rsd_png_decode(b->color_png, b->color_len, &w, &h, &ch, &bits, &color);
                if (k == 0 && (w != width || h != height || ch != 3 || bits != 8))
                        k = -EBADMSG;
        }
        if (k == 0 && ret_ir && b->ir_png)
                k = ir_decode(b, width, height, &ir);
        if (k < 0) {
                free(depth);
                free(color);
                return k;
        }
        *ret_depth = depth;
        *ret_color = color;
        if (ret_ir)
                *ret_ir = ir;
        return 0;
}

int rsd_scene_frame_decode(rsd_store *s, int64_t scene_id, int index, int width, int height,
                           uint16_t **ret_depth, uint8_t **ret_color) {
        rsd_frame_blobs b;
        int k = rsd_store_frame_get(s, scene_id, index, &b);
        if (k < 0)
                return k;
        k = blobs_decode(&b, width, height, ret_depth, ret_color, NULL);
        rsd_frame_blobs_free(&b);
        return k;
}

int rsd_scene_frame_decode_ir(rsd_store *s, int64_t scene_id, int index, int width, int height,
                              uint8_t **ret_ir) {
        rsd_frame_blobs b;
        int k = rsd_store_frame_get(s, scene_id, index, &b);
        if (k < 0)
                return k;
        k = b.ir_png ? ir_decode(&b, width, height, ret_ir) : -ENODATA;
        rsd_frame_blobs_free(&b);
        return k;
}

/* Decoding the stored PNGs is most of a process job's time: a batch is read on the job's
 * thread (its database connection is its own) and decoded on two threads. */
#define DECODE_BATCH 16

typedef struct decode_batch {
        rsd_frame_blobs b[DECODE_BATCH];
        int n, width, height, first;
        uint16_t **depth;
        uint8_t **color;
        uint8_t **ir;
        int err[DECODE_BATCH];
} decode_batch;

typedef struct decode_half {
        decode_batch *batch;
        int start;
} decode_half;

static void decode_half_run(void *arg) {
        decode_half *h = arg;
        decode_batch *d = h->batch;
        for (int i = h->start; i < d->n; i += 2)
                d->err[i] = blobs_decode(&d->b[i], d->width, d->height, &d->depth[d->first + i],
                                         &d->color[d->first + i], &d->ir[d->first + i]);
}

/* Reads and decodes frames [first, first + n) into depth[]/color[]/ir[]; the index of a
 * frame that failed in *ret_bad. */
static int decode_frames(rsd_store *s, int64_t id, int first, int n, int width, int height, uint16_t **depth,
                         uint8_t **color, uint8_t **ir, int *ret_bad) {
        decode_batch *d = calloc(1, sizeof(*d));
        if (!d)
                return -ENOMEM;
        d->n = n;
        d->width = width;
        d->height = height;
        d->first = first;
        d->depth = depth;
        d->color = color;
        d->ir = ir;
        int k = 0;
        for (int i = 0; i < n && k == 0; i++)
                if ((k = rsd_store_frame_get(s, id, first + i, &d->b[i])) < 0) {
                        *ret_bad = first + i;
                        d->n = i;
                }
        if (k == 0) {
                decode_half halves[2] = {{d, 0}, {d, 1}};
                uv_thread_t t;
                bool threaded = n > 1 && uv_thread_create(&t, decode_half_run, &halves[1]) == 0;
                decode_half_run(&halves[0]);
                if (threaded)
                        uv_thread_join(&t);
                else if (n > 1)
                        decode_half_run(&halves[1]);
                for (int i = 0; i < n && k == 0; i++)
                        if (d->err[i] < 0) {
                                k = d->err[i];
                                *ret_bad = first + i;
                        }
        }
        for (int i = 0; i < DECODE_BATCH; i++)
                rsd_frame_blobs_free(&d->b[i]);
        free(d);
        return k;
}

/* ---- the process job ---- */

typedef struct scene_meta {
        int width, height, n_frames, n_ir;     /* n_ir: frames with an IR image */
        double depth_scale;
        char state[16];
} scene_meta;

static int load_meta(rsd_store *s, int64_t id, scene_meta *m) {
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(rsd_store_db(s), "SELECT width, height, depth_scale, state, "
                                    "(SELECT count(*) FROM frames WHERE scene_id = ?1), "
                                    "(SELECT count(*) FROM frames WHERE scene_id = ?1 AND ir_png IS NOT NULL) "
                                    "FROM scenes WHERE id = ?1",
                                    -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        sqlite3_bind_int64(st, 1, id);
        rc = sqlite3_step(st);
        int r = rc == SQLITE_ROW ? 0 : rc == SQLITE_DONE ? -ENOENT : rsd_store_fail(s, rc);
        if (r == 0) {
                m->width = sqlite3_column_int(st, 0);
                m->height = sqlite3_column_int(st, 1);
                m->depth_scale = sqlite3_column_double(st, 2);
                snprintf(m->state, sizeof(m->state), "%s", (const char *)sqlite3_column_text(st, 3));
                m->n_frames = sqlite3_column_int(st, 4);
                m->n_ir = sqlite3_column_int(st, 5);
        }
        sqlite3_finalize(st);
        return r;
}

typedef struct progress_map {
        rsd_job_ctx *c;
        int64_t scene_id;
        double base, span;   /* this scene's share of the job */
        char stage[96];
} progress_map;

static int on_progress(double fraction, const char *stage, void *user) {
        progress_map *p = user;
        char buf[128];
        snprintf(buf, sizeof(buf), "scene %lld: %s", (long long)p->scene_id, stage);
        /* decoding took the first 30% of the scene's share */
        rsd_job_progress(p->c, p->base + p->span * (0.3 + 0.65 * fraction), buf, p->scene_id);
        return rsd_job_cancelled(p->c) ? 1 : 0;
}

static double param_num(const cJSON *params, const char *name, double def) {
        const cJSON *v = cJSON_GetObjectItemCaseSensitive(params, name);
        return cJSON_IsNumber(v) ? v->valuedouble : def;
}

static cJSON *params_json(const rsd_consolidate_params *p, int max_frames) {
        cJSON *o = cJSON_CreateObject();
        cJSON_AddNumberToObject(o, "motion_threshold", p->motion_threshold);
        cJSON_AddNumberToObject(o, "motion_max_fraction", p->motion_max_fraction);
        cJSON_AddNumberToObject(o, "min_kept", p->scene_min_kept);
        cJSON_AddNumberToObject(o, "ref_frames", p->scene_ref_frames);
        cJSON_AddNumberToObject(o, "close_diameter", p->close_diameter);
        cJSON_AddNumberToObject(o, "final_median_ksize", p->final_median_ksize);
        cJSON_AddNumberToObject(o, "max_depth_m", p->max_depth_m);
        cJSON_AddNumberToObject(o, "noise_scale_m", p->noise_scale_m);
        if (max_frames > 0)
                cJSON_AddNumberToObject(o, "max_frames", max_frames);
        else
                cJSON_AddNullToObject(o, "max_frames");
        return o;
}

static int save_result(rsd_store *s, int64_t id, const scene_meta *m, const rsd_consolidate_result *res,
                       const rsd_consolidate_params *p, int max_frames, const char *state, const char *reason,
                       cJSON *summary, const uint8_t *ir_median) {
        size_t n = (size_t)m->width * m->height;
        uint8_t *color_png = NULL, *ir_png = NULL;
        size_t color_len = 0, ir_len = 0;
        if (res->color_median &&
            rsd_png_encode_rgb8(res->color_median, m->width, m->height, 1, &color_png, &color_len) < 0)
                color_png = NULL;
        if (ir_median && rsd_png_encode_gray8(ir_median, m->width, m->height, 1, &ir_png, &ir_len) < 0)
                ir_png = NULL;   /* as for colour: the GT stands without it */
        char now[32];
        rsd_format_iso8601(rsd_wall_time(), now, sizeof(now));
        char *params_text = NULL, *summary_text = cJSON_PrintUnformatted(summary);
        cJSON *pj = params_json(p, max_frames);
        params_text = cJSON_PrintUnformatted(pj);
        /* scene.get's "processing": the summary with when and how */
        cJSON *full = cJSON_Duplicate(summary, 1);
        cJSON_AddStringToObject(full, "processed_at", now);
        cJSON_AddItemToObject(full, "params", pj);
        char *processing_text = cJSON_PrintUnformatted(full);
        cJSON_Delete(full);
        sqlite3 *db = rsd_store_db(s);
        sqlite3_stmt *st = NULL;
        int rc = SQLITE_OK;
        int r = rsd_store_begin(s);
        if (r < 0)
                goto out;
        /* The scene may have been deleted, or be something else by now: check under the lock. */
        rc = sqlite3_prepare_v2(db, "SELECT 1 FROM scenes WHERE id = ?1 AND state IN ('complete', 'rejected')",
                                -1, &st, NULL);
        if (rc != SQLITE_OK)
                goto fail;
        sqlite3_bind_int64(st, 1, id);
        rc = sqlite3_step(st);
        sqlite3_finalize(st);
        st = NULL;
        if (rc != SQLITE_ROW) {
                if (rc != SQLITE_DONE)
                        goto fail;
                rsd_store_fail(s, SQLITE_ABORT);   /* ends the transaction */
                r = -ESTALE;
                goto out;
        }
        rc = sqlite3_prepare_v2(db, "UPDATE frames SET motion_score = ?3, rejected = ?4, reject_reason = ?5 "
                                "WHERE scene_id = ?1 AND idx = ?2", -1, &st, NULL);
        if (rc != SQLITE_OK)
                goto fail;
        for (int i = 0; i < m->n_frames; i++) {
                sqlite3_reset(st);
                sqlite3_bind_int64(st, 1, id);
                sqlite3_bind_int(st, 2, i);
                if (i < res->n_frames) {
                        const rsd_frame_score *f = &res->frames[i];
                        sqlite3_bind_double(st, 3, f->motion_fraction);
                        sqlite3_bind_int(st, 4, f->verdict != RSD_FRAME_KEPT);
                        if (f->verdict != RSD_FRAME_KEPT)
                                sqlite3_bind_text(st, 5, rsd_frame_verdict_to_string(f->verdict), -1, SQLITE_STATIC);
                        else
                                sqlite3_bind_null(st, 5);
                } else {   /* beyond max_frames: not considered */
                        sqlite3_bind_null(st, 3);
                        sqlite3_bind_null(st, 4);
                        sqlite3_bind_null(st, 5);
                }
                rc = sqlite3_step(st);
                if (rc != SQLITE_DONE)
                        goto fail;
        }
        sqlite3_finalize(st);
        st = NULL;
        if (res->complete) {
                rc = sqlite3_prepare_v2(db, "INSERT OR REPLACE INTO scene_gt (scene_id, width, height, proxy_gt, "
                                        "median, valid_count, pixel_class, closed_mask, color_median, params, "
                                        "summary, processed_at, ir_median) "
                                        "VALUES (?1,?2,?3,?4,?5,?6,?7,?8,?9,?10,?11,?12,?13)",
                                        -1, &st, NULL);
                if (rc != SQLITE_OK)
                        goto fail;
                sqlite3_bind_int64(st, 1, id);
                sqlite3_bind_int(st, 2, m->width);
                sqlite3_bind_int(st, 3, m->height);
                sqlite3_bind_blob64(st, 4, res->proxy_gt, n * 4, SQLITE_STATIC);
                sqlite3_bind_blob64(st, 5, res->median, n * 4, SQLITE_STATIC);
                sqlite3_bind_blob64(st, 6, res->valid_count, n * 2, SQLITE_STATIC);
                sqlite3_bind_blob64(st, 7, res->pixel_class, n, SQLITE_STATIC);
                sqlite3_bind_blob64(st, 8, res->closed_mask, n, SQLITE_STATIC);
                if (color_png)
                        sqlite3_bind_blob64(st, 9, color_png, color_len, SQLITE_STATIC);
                else
                        sqlite3_bind_null(st, 9);
                sqlite3_bind_text(st, 10, params_text, -1, SQLITE_STATIC);
                sqlite3_bind_text(st, 11, summary_text, -1, SQLITE_STATIC);
                sqlite3_bind_text(st, 12, now, -1, SQLITE_STATIC);
                if (ir_png)
                        sqlite3_bind_blob64(st, 13, ir_png, ir_len, SQLITE_STATIC);
                else
                        sqlite3_bind_null(st, 13);
        } else {
                rc = sqlite3_prepare_v2(db, "DELETE FROM scene_gt WHERE scene_id = ?1", -1, &st, NULL);
                if (rc != SQLITE_OK)
                        goto fail;
                sqlite3_bind_int64(st, 1, id);
        }
        rc = sqlite3_step(st);
        sqlite3_finalize(st);
        st = NULL;
        if (rc != SQLITE_DONE)
                goto fail;
        rc = sqlite3_prepare_v2(db, "UPDATE scenes SET state = ?2, reason = ?3, processing = ?4 WHERE id = ?1",
                                -1, &st, NULL);
        if (rc != SQLITE_OK)
                goto fail;
        sqlite3_bind_int64(st, 1, id);
        sqlite3_bind_text(st, 2, state, -1, SQLITE_STATIC);
        if (reason)
                sqlite3_bind_text(st, 3, reason, -1, SQLITE_TRANSIENT);
        else
                sqlite3_bind_null(st, 3);
        sqlite3_bind_text(st, 4, processing_text, -1, SQLITE_STATIC);
        rc = sqlite3_step(st);
        sqlite3_finalize(st);
        st = NULL;
        if (rc != SQLITE_DONE)
                goto fail;
        r = rsd_store_commit(s);
        goto out;
fail:
        sqlite3_finalize(st);
        r = rsd_store_fail(s, rc);
out:
        free(color_png);
        free(ir_png);
        free(params_text);
        free(summary_text);
        free(processing_text);
        return r;
}

static cJSON *summary_json(const rsd_consolidate_result *res, const uint16_t *const *depth, int n_frames,
                           size_t n_px) {
        cJSON *o = cJSON_CreateObject();
        int rejected = res->n_frames - res->n_kept;
        cJSON_AddNumberToObject(o, "frames", res->n_frames);
        cJSON_AddNumberToObject(o, "kept", res->n_kept);
        cJSON_AddNumberToObject(o, "rejected", rejected);
        cJSON_AddStringToObject(o, "verdict", rsd_scene_verdict_to_string(res->scene));
        double raw = 0;
        for (int i = 0; i < n_frames; i++) {
                size_t nz = 0;
                for (size_t k = 0; k < n_px; k++)
                        nz += depth[i][k] != 0;
                raw += (double)nz / n_px;
        }
        cJSON_AddNumberToObject(o, "raw_fill", n_frames ? raw / n_frames : 0);
        if (res->complete) {
                size_t med = 0, gt = 0;
                for (size_t k = 0; k < n_px; k++) {
                        med += res->median[k] > 0;
                        gt += res->proxy_gt[k] > 0;
                }
                cJSON_AddNumberToObject(o, "median_fill", (double)med / n_px);
                cJSON_AddNumberToObject(o, "gt_fill", (double)gt / n_px);
                cJSON_AddNumberToObject(o, "measured", (double)res->n_measured);
                cJSON_AddNumberToObject(o, "filled", (double)res->n_filled);
                cJSON_AddNumberToObject(o, "holes", (double)res->n_holes);
                double rms = 0;
                int nk = 0;
                for (int i = 0; i < res->n_frames; i++)
                        if (res->frames[i].verdict == RSD_FRAME_KEPT) {
                                rms += res->frames[i].noise.rms_m;
                                nk++;
                        }
                cJSON_AddNumberToObject(o, "noise_rms_m", nk ? rms / nk : 0);
        }
        cJSON *t = cJSON_AddObjectToObject(o, "stage_ms");
        for (int s = 0; s < _RSD_STAGE_MAX; s++)
                cJSON_AddNumberToObject(t, rsd_consolidate_stage_to_string(s), res->stage_usec[s] / 1000.0);
        return o;
}


static int process_scene(rsd_job_ctx *c, int64_t id, double base, double span, cJSON *results) {
        rsd_store *s = rsd_job_store(c);
        const cJSON *params = rsd_job_params(c);
        scene_meta m;
        int k = load_meta(s, id, &m);
        if (k == -ENOENT)
                return rsd_job_fail(c, k, "scene %lld no longer exists", (long long)id);
        if (k < 0)
                return rsd_job_fail(c, k, "scene %lld: cannot read it: %s", (long long)id, rsd_store_errmsg(s));
        if (strcmp(m.state, "complete") != 0 && strcmp(m.state, "rejected") != 0)
                return rsd_job_fail(c, -EINVAL, "scene %lld is %s; only complete or rejected scenes are processed",
                                    (long long)id, m.state);
        int max_frames = (int)param_num(params, "max_frames", 0);
        int n = max_frames > 0 && max_frames < m.n_frames ? max_frames : m.n_frames;
        if (n < 1)
                return rsd_job_fail(c, -EINVAL, "scene %lld has no frames", (long long)id);

        /* decoded bytes per pixel: depth 2, colour 3, IR 1 */
        uint64_t need = (uint64_t)n * (uint64_t)m.width * (uint64_t)m.height * (m.n_ir > 0 ? 6 : 5), budget = rsd_memory_budget();
        if (need > budget)
                return rsd_job_fail(c, -EFBIG, "scene %lld: %d frames need %.1f GiB decoded, more than the %.1f GiB "
                                    "budget; process fewer with max_frames", (long long)id, n, need / 1073741824.0,
                                    budget / 1073741824.0);
        rsd_consolidate_params p;
        rsd_consolidate_params_init(&p);
        p.motion_threshold = param_num(params, "motion_threshold", p.motion_threshold);
        p.motion_max_fraction = param_num(params, "motion_max_fraction", p.motion_max_fraction);
        p.scene_min_kept = (int)param_num(params, "min_kept", p.scene_min_kept);
        p.close_diameter = (int)param_num(params, "close_diameter", p.close_diameter);
        if (rsd_consolidate_params_check(&p) < 0)
                return rsd_job_fail(c, -EINVAL, "invalid consolidation parameters");

        uint16_t **depth = calloc((size_t)n, sizeof(*depth));
        uint8_t **color = calloc((size_t)n, sizeof(*color));
        uint8_t **ir = calloc((size_t)n, sizeof(*ir));
        uint8_t *ir_median = NULL;
        rsd_consolidate_result res = {0};
        int r = 0;
        bool have_color = true, have_ir = true;
        if (!depth || !color || !ir) {
                r = rsd_job_fail(c, -ENOMEM, "out of memory");
                goto out;
        }
        char stage[64];
        snprintf(stage, sizeof(stage), "scene %lld: decoding", (long long)id);
        for (int i = 0; i < n; i += DECODE_BATCH) {
                int bad = i, cnt = RSD_MIN(DECODE_BATCH, n - i);
                k = decode_frames(s, id, i, cnt, m.width, m.height, depth, color, ir, &bad);
                scene_meta now;
                if (k == -ENOENT && load_meta(s, id, &now) == -ENOENT) {
                        r = rsd_job_fail(c, -ESTALE, "scene %lld was deleted while it was processed", (long long)id);
                        goto out;
                }
                if (k < 0) {
                        r = rsd_job_fail(c, k, "scene %lld: frame %d cannot be read: %s", (long long)id, bad,
                                         k == -ENOENT ? "missing" : strerror(-k));
                        goto out;
                }
                for (int j = i; j < i + cnt; j++) {
                        have_color &= color[j] != NULL;
                        have_ir &= ir[j] != NULL;
                }
                rsd_job_progress(c, base + span * 0.3 * (i + cnt) / n, stage, id);
                if (rsd_job_cancelled(c)) {
                        r = rsd_job_fail(c, -ECANCELED, "cancelled");
                        goto out;
                }
        }
        rsd_consolidate_input in = {
                .width = m.width, .height = m.height, .n_frames = n,
                .depth = (const uint16_t *const *)depth,
                .color = have_color ? (const uint8_t *const *)color : NULL,
                .depth_scale = m.depth_scale,
        };
        progress_map pm = {.c = c, .scene_id = id, .base = base, .span = span};
        k = rsd_consolidate(&in, &p, &res, on_progress, NULL, &pm);
        if (k == -ECANCELED) {
                r = rsd_job_fail(c, k, "cancelled");
                goto out;
        }
        if (k < 0) {
                r = rsd_job_fail(c, k, "scene %lld: consolidation failed: %s", (long long)id, strerror(-k));
                goto out;
        }
        if (rsd_job_cancelled(c)) {   /* the last chance to leave the scene as it was */
                r = rsd_job_fail(c, -ECANCELED, "cancelled");
                goto out;
        }
        /* the IR median over the kept frames, as the colour median: the scene's IR for the
         * features (daemon/noise), only when every frame has one */
        if (have_ir && res.complete && res.n_kept > 0) {
                const uint8_t **kept = calloc((size_t)res.n_kept, sizeof(*kept));
                int nk = 0;
                ir_median = malloc((size_t)m.width * m.height);
                if (!kept || !ir_median) {
                        free(kept);
                        r = rsd_job_fail(c, -ENOMEM, "out of memory");
                        goto out;
                }
                for (int i = 0; i < res.n_frames && nk < res.n_kept; i++)
                        if (res.frames[i].verdict == RSD_FRAME_KEPT)
                                kept[nk++] = ir[i];
                k = rsd_gray_median(kept, nk, m.width, m.height, p.threads, ir_median);
                free(kept);
                if (k < 0) {
                        r = rsd_job_fail(c, k, "scene %lld: IR median failed: %s", (long long)id, strerror(-k));
                        goto out;
                }
        }
        const char *state = res.scene == RSD_SCENE_OK ? "complete" : "rejected";
        char reason[160] = "";
        if (res.scene != RSD_SCENE_OK)
                snprintf(reason, sizeof(reason), "too few frames kept: %d of %d (motion or lighting changes)",
                         res.n_kept, n);
        cJSON *summary = summary_json(&res, in.depth, n, (size_t)m.width * m.height);
        k = save_result(s, id, &m, &res, &p, max_frames, state, reason[0] ? reason : NULL, summary, ir_median);
        if (k == -ESTALE) {
                cJSON_Delete(summary);
                r = rsd_job_fail(c, k, "scene %lld was deleted or changed while it was processed", (long long)id);
                goto out;
        }
        if (k < 0) {
                cJSON_Delete(summary);
                r = rsd_job_fail(c, k, "scene %lld: cannot store the result: %s", (long long)id, rsd_store_errmsg(s));
                goto out;
        }
        rsd_job_emit(c, RSD_TOPIC_SCENE, "scene.state", rsd_scene_state_params(id, state, reason[0] ? reason : NULL));
        cJSON *e = cJSON_CreateObject();
        cJSON_AddNumberToObject(e, "scene_id", (double)id);
        cJSON_AddStringToObject(e, "state", state);
        cJSON_AddNumberToObject(e, "kept", res.n_kept);
        cJSON_AddNumberToObject(e, "rejected", res.n_frames - res.n_kept);
        const cJSON *gt_fill = cJSON_GetObjectItem(summary, "gt_fill");
        cJSON_AddNumberToObject(e, "gt_fill", cJSON_IsNumber(gt_fill) ? gt_fill->valuedouble : 0);
        cJSON_AddItemToArray(results, e);
        cJSON_Delete(summary);
out:
        for (int i = 0; depth && i < n; i++)
                free(depth[i]);
        for (int i = 0; color && i < n; i++)
                free(color[i]);
        for (int i = 0; ir && i < n; i++)
                free(ir[i]);
        free(depth);
        free(color);
        free(ir);
        free(ir_median);
        rsd_consolidate_result_free(&res);
        return r;
}

int rsd_process_run(rsd_job_ctx *c) {
        const cJSON *ids = cJSON_GetObjectItemCaseSensitive(rsd_job_params(c), "scenes");
        int n = cJSON_GetArraySize(ids);
        cJSON *result = cJSON_CreateObject();
        cJSON *arr = cJSON_AddArrayToObject(result, "scenes");
        int i = 0, r = 0;
        const cJSON *v;
        cJSON_ArrayForEach(v, ids) {
                r = process_scene(c, (int64_t)v->valuedouble, (double)i / n, 1.0 / n, arr);
                if (r < 0)
                        break;
                i++;
        }
        if (r < 0) {
                cJSON_Delete(result);
                return r;
        }
        rsd_job_progress(c, 1.0, "done", 0);
        rsd_job_set_result(c, result);
        return 0;
}
