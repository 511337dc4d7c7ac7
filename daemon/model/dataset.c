#include "daemon/model/dataset.h"

#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <strings.h>
#include <uv.h>

#include "common/util.h"
#include "daemon/image/image.h"
#include "daemon/scene/process.h"

static int meta_load(rsd_store *s, rsd_noise_scene *sc) {
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(rsd_store_db(s),
                                    "SELECT s.width, s.height, s.fx, s.fy, s.cx, s.cy, s.baseline_m, s.depth_scale, "
                                    "s.label, c.model, (SELECT count(*) FROM frames f WHERE f.scene_id = s.id AND "
                                    "f.rejected = 0) FROM scenes s JOIN cameras c ON c.id = s.camera_id "
                                    "WHERE s.id = ?1", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        sqlite3_bind_int64(st, 1, sc->id);
        rc = sqlite3_step(st);
        int r = rc == SQLITE_ROW ? 0 : rc == SQLITE_DONE ? -ENOENT : rsd_store_fail(s, rc);
        if (r == 0) {
                sc->width = sqlite3_column_int(st, 0);
                sc->height = sqlite3_column_int(st, 1);
                const char *model = (const char *)sqlite3_column_text(st, 9);
                snprintf(sc->label, sizeof(sc->label), "%s", (const char *)sqlite3_column_text(st, 8));
                snprintf(sc->camera_model, sizeof(sc->camera_model), "%s", model ? model : "");
                rsd_noise_camera_kind kind = RSD_NOISE_D435;
                sc->camera_known = rsd_noise_camera_kind_parse(sc->camera_model, &kind) == 0;
                sc->cam = (rsd_noise_camera) {
                        .kind = kind,
                        .fx = sqlite3_column_double(st, 2), .fy = sqlite3_column_double(st, 3),
                        .cx = sqlite3_column_double(st, 4), .cy = sqlite3_column_double(st, 5),
                        .baseline_m = sqlite3_column_double(st, 6),
                        .width = sc->width, .height = sc->height,
                        .depth_scale = sqlite3_column_double(st, 7),
                };
                sc->n_kept = sqlite3_column_int(st, 10);
        }
        sqlite3_finalize(st);
        return r;
}

int rsd_noise_scene_load(rsd_store *s, int64_t scene_id, rsd_noise_gt gt, rsd_noise_scene *sc, char *errbuf,
                         size_t errlen) {
        rsd_scene_gt g;
        int k;

        memset(sc, 0, sizeof(*sc));
        sc->id = scene_id;
        k = meta_load(s, sc);
        if (k < 0) {
                snprintf(errbuf, errlen, k == -ENOENT ? "scene %lld does not exist" : "scene %lld: %s",
                         (long long)scene_id, k == -ENOENT ? "" : rsd_store_errmsg(s));
                return k;
        }
        k = rsd_scene_gt_load(s, scene_id, &g);
        if (k == -ENOENT) {
                snprintf(errbuf, errlen, "scene %lld is not processed (rsdctl scene process %lld)", (long long)scene_id,
                         (long long)scene_id);
                return -ENODATA;
        }
        if (k < 0) {
                snprintf(errbuf, errlen, "scene %lld: cannot read its ground truth: %s", (long long)scene_id,
                         rsd_store_errmsg(s));
                return k;
        }
        if (g.width != sc->width || g.height != sc->height || sc->n_kept < 1 || !(sc->cam.fx > 0) ||
            !(sc->cam.baseline_m > 0) || !(sc->cam.depth_scale > 0)) {
                snprintf(errbuf, errlen, "scene %lld has no kept frame or no usable calibration", (long long)scene_id);
                rsd_scene_gt_free(&g);
                return -EINVAL;
        }
        size_t n = (size_t)sc->width * (size_t)sc->height;
        sc->gt_m = g.proxy_gt;
        sc->pixel_class = g.pixel_class;
        g.proxy_gt = NULL;
        g.pixel_class = NULL;
        if (g.color_median_png) {
                int w, h, ch, bits;
                void *rgb = NULL;
                if (rsd_png_decode(g.color_median_png, g.color_median_len, &w, &h, &ch, &bits, &rgb) == 0 &&
                    w == sc->width && h == sc->height && ch == 3 && bits == 8)
                        sc->color = rgb;
                else
                        free(rgb);      /* a scene without usable colour: photometric features are NaN */
        }
        if (g.ir_median_png) {
                int w, h;
                uint8_t *ir = NULL;
                if (rsd_png_decode_gray8(g.ir_median_png, g.ir_median_len, &w, &h, &ir) == 0 && w == sc->width &&
                    h == sc->height)
                        sc->ir = ir;
                else
                        free(ir);       /* unusable IR: the IR features are NaN, luma stands in */
        }
        rsd_scene_gt_free(&g);
        if (gt == RSD_NOISE_GT_TRUTH) {
                int tw, th;
                float *truth;
                k = rsd_scene_truth_load(s, scene_id, &tw, &th, &truth);
                if (k < 0 || tw != sc->width || th != sc->height) {
                        if (k == 0)
                                free(truth);
                        snprintf(errbuf, errlen, "scene %lld has no simulator truth to use as ground truth (only "
                                 "simulated recordings have one)", (long long)scene_id);
                        rsd_noise_scene_free(sc);
                        return k < 0 && k != -ENOENT ? k : -ENODATA;
                }
                free(sc->gt_m);
                sc->gt_m = truth;
                for (size_t i = 0; i < n; i++)
                        sc->pixel_class[i] = truth[i] > 0 ? 1 : 0;   /* all of it is "measured" */
        }
        for (size_t i = 0; i < n; i++)
                sc->gt_pixels += sc->gt_m[i] > 0;

        rsd_features_input in = {
                .width = sc->width, .height = sc->height,
                .depth_m = sc->gt_m, .pixel_class = sc->pixel_class, .color = sc->color, .ir = sc->ir,
                .fx = sc->cam.fx, .fy = sc->cam.fy, .cx = sc->cam.cx, .cy = sc->cam.cy,
                .baseline_m = sc->cam.baseline_m,
        };
        k = rsd_features_compute(&in, NULL, &sc->feat);
        if (k < 0) {
                snprintf(errbuf, errlen, "scene %lld: cannot compute its features: %s", (long long)scene_id,
                         strerror(-k));
                rsd_noise_scene_free(sc);
                return k;
        }
        return 0;
}

int rsd_noise_scene_from_image(const rsd_noise_camera *cam, float *depth_m, uint8_t *color, rsd_noise_scene *sc) {
        memset(sc, 0, sizeof(*sc));
        size_t n = (size_t)cam->width * (size_t)cam->height;
        sc->width = cam->width;
        sc->height = cam->height;
        sc->cam = *cam;
        snprintf(sc->camera_model, sizeof(sc->camera_model), "%s", cam->kind == RSD_NOISE_D415 ? "D415" : "D435");
        sc->camera_known = true;
        sc->gt_m = depth_m;
        sc->color = color;
        if (!(sc->pixel_class = malloc(n))) {
                rsd_noise_scene_free(sc);
                return -ENOMEM;
        }
        for (size_t i = 0; i < n; i++) {
                if (!(depth_m[i] > 0) || !isfinite(depth_m[i]))
                        depth_m[i] = 0;
                sc->pixel_class[i] = depth_m[i] > 0 ? 1 : 0;
                sc->gt_pixels += depth_m[i] > 0;
        }
        rsd_features_input in = {
                .width = sc->width, .height = sc->height,
                .depth_m = sc->gt_m, .pixel_class = sc->pixel_class, .color = sc->color,
                .fx = cam->fx, .fy = cam->fy, .cx = cam->cx, .cy = cam->cy, .baseline_m = cam->baseline_m,
        };
        int k = rsd_features_compute(&in, NULL, &sc->feat);
        if (k < 0)
                rsd_noise_scene_free(sc);
        return k;
}

void rsd_noise_scene_free(rsd_noise_scene *sc) {
        free(sc->gt_m);
        free(sc->pixel_class);
        free(sc->color);
        free(sc->ir);
        rsd_features_free(&sc->feat);
        memset(sc, 0, sizeof(*sc));
}

/* ---- kept frames, decoded on two threads ---- */

#define BATCH 16

typedef struct frame_batch {
        int n, width, height;
        int index[BATCH];
        void *png[BATCH];
        size_t len[BATCH];
        uint16_t *depth[BATCH];
        int err[BATCH];
} frame_batch;

typedef struct batch_half {
        frame_batch *b;
        int start;
} batch_half;

static void decode_half(void *arg) {
        batch_half *h = arg;
        frame_batch *b = h->b;
        for (int i = h->start; i < b->n; i += 2) {
                int w, hh, ch, bits;
                void *px = NULL;
                int k = rsd_png_decode(b->png[i], b->len[i], &w, &hh, &ch, &bits, &px);
                if (k == 0 && (w != b->width || hh != b->height || ch != 1 || bits != 16))
                        k = -EBADMSG;
                if (k < 0) {
                        free(px);
                        px = NULL;
                }
                b->err[i] = k;
                b->depth[i] = px;
        }
}

static int batch_run(frame_batch *b, rsd_noise_frame_fn fn, void *user) {
        batch_half halves[2] = {{b, 0}, {b, 1}};
        uv_thread_t t;
        bool threaded = b->n > 1 && uv_thread_create(&t, decode_half, &halves[1]) == 0;
        int k = 0;

        decode_half(&halves[0]);
        if (threaded)
                uv_thread_join(&t);
        else if (b->n > 1)
                decode_half(&halves[1]);
        for (int i = 0; i < b->n; i++) {
                if (k == 0)
                        k = b->err[i] < 0 ? b->err[i] : fn(b->depth[i], b->index[i], user);
                free(b->depth[i]);
                free(b->png[i]);
                b->depth[i] = NULL;
                b->png[i] = NULL;
        }
        b->n = 0;
        return k;
}

int rsd_noise_scene_frames(rsd_store *s, const rsd_noise_scene *sc, rsd_noise_frame_fn fn, void *user) {
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(rsd_store_db(s), "SELECT idx, depth_png FROM frames WHERE scene_id = ?1 AND "
                                    "rejected = 0 ORDER BY idx", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        sqlite3_bind_int64(st, 1, sc->id);
        frame_batch *b = calloc(1, sizeof(*b));
        int k = 0;
        if (!b) {
                sqlite3_finalize(st);
                return -ENOMEM;
        }
        b->width = sc->width;
        b->height = sc->height;
        while (k == 0 && (rc = sqlite3_step(st)) == SQLITE_ROW) {
                size_t len = (size_t)sqlite3_column_bytes(st, 1);
                void *png = malloc(len ? len : 1);
                if (!png) {
                        k = -ENOMEM;
                        break;
                }
                memcpy(png, sqlite3_column_blob(st, 1), len);
                b->index[b->n] = sqlite3_column_int(st, 0);
                b->png[b->n] = png;
                b->len[b->n] = len;
                if (++b->n == BATCH)
                        k = batch_run(b, fn, user);
        }
        if (k == 0 && rc != SQLITE_DONE && rc != SQLITE_ROW)
                k = rsd_store_fail(s, rc);
        if (k == 0 && b->n > 0)
                k = batch_run(b, fn, user);
        for (int i = 0; i < b->n; i++)
                free(b->png[i]);
        free(b);
        sqlite3_finalize(st);
        return k;
}

int rsd_noise_scene_ids(rsd_store *s, const char *label, int64_t **ret, int *ret_n) {
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(rsd_store_db(s), "SELECT s.id FROM scenes s JOIN scene_gt g ON g.scene_id = s.id "
                                    "WHERE ?1 IS NULL OR s.label = ?1 ORDER BY s.id", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        if (label)
                sqlite3_bind_text(st, 1, label, -1, SQLITE_TRANSIENT);
        int64_t *ids = NULL;
        int n = 0, cap = 0, k = 0;
        while ((rc = sqlite3_step(st)) == SQLITE_ROW) {
                if (n == cap) {
                        cap = cap ? 2 * cap : 16;
                        int64_t *t = realloc(ids, (size_t)cap * sizeof(*t));
                        if (!t) {
                                k = -ENOMEM;
                                break;
                        }
                        ids = t;
                }
                ids[n++] = sqlite3_column_int64(st, 0);
        }
        if (k == 0 && rc != SQLITE_DONE)
                k = rsd_store_fail(s, rc);
        sqlite3_finalize(st);
        if (k < 0) {
                free(ids);
                return k;
        }
        *ret = ids;
        *ret_n = n;
        return 0;
}
