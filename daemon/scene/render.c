/* scene.render: one picture of a processed scene that a person reads at a glance. */
#include "daemon/scene/render.h"

#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "common/util.h"
#include "daemon/consolidate/consolidate.h"
#include "daemon/image/image.h"
#include "daemon/scene/process.h"

#define COLS 4
#define TILE_MAX_W 424
#define LABEL_H 26
#define PLOT_H 140

typedef struct canvas {
        uint8_t *rgb;
        int w, h;
} canvas;

static void blit(canvas *cv, int x0, int y0, const uint8_t *tile, int tw, int th) {
        for (int y = 0; y < th && y0 + y < cv->h; y++)
                memcpy(cv->rgb + 3 * ((size_t)(y0 + y) * cv->w + x0), tile + 3 * (size_t)y * tw, 3 * (size_t)tw);
}

static void fill_rect(canvas *cv, int x0, int y0, int w, int h, uint8_t r, uint8_t g, uint8_t b) {
        for (int y = RSD_MAX(y0, 0); y < y0 + h && y < cv->h; y++)
                for (int x = RSD_MAX(x0, 0); x < x0 + w && x < cv->w; x++) {
                        uint8_t *p = cv->rgb + 3 * ((size_t)y * cv->w + x);
                        p[0] = r, p[1] = g, p[2] = b;
                }
}

static int cmp_float(const void *a, const void *b) {
        float x = *(const float *)a, y = *(const float *)b;
        return (x > y) - (x < y);
}

/* Robust range of the positive values: 2nd to 98th percentile. */
static void range_of(const float *v, size_t n, double *lo, double *hi) {
        float *tmp = malloc(n * sizeof(float));
        size_t m = 0;
        for (size_t i = 0; tmp && i < n; i++)
                if (v[i] > 0 && isfinite(v[i]))
                        tmp[m++] = v[i];
        if (!m) {
                *lo = 0, *hi = 1;
                free(tmp);
                return;
        }
        qsort(tmp, m, sizeof(float), cmp_float);
        *lo = tmp[m * 2 / 100];
        *hi = tmp[m * 98 / 100];
        if (*hi <= *lo)
                *hi = *lo + 1e-3;
        free(tmp);
}

/* Draws one w×h RGB tile scaled into its slot with a label above. */
static int put_tile(canvas *cv, int slot, int tw, int th, const uint8_t *rgb, int w, int h, const char *label) {
        int x0 = (slot % COLS) * tw, y0 = (slot / COLS) * (th + LABEL_H);
        uint8_t *scaled = malloc((size_t)tw * th * 3);
        if (!scaled)
                return -ENOMEM;
        int k = rsd_image_resize_rgb(rgb, w, h, scaled, tw, th);
        if (k == 0)
                blit(cv, x0, y0 + LABEL_H, scaled, tw, th);
        free(scaled);
        rsd_image_text(cv->rgb, cv->w, cv->h, x0 + 6, y0 + LABEL_H - 8, 0.8, label);
        return k;
}

int rsd_scene_render(rsd_store *s, int64_t scene_id, int index, rsd_scene_render_out *out) {
        rsd_scene_gt g;
        int k = rsd_scene_gt_load(s, scene_id, &g);
        if (k < 0)
                return k;
        int w = g.width, h = g.height;
        size_t n = (size_t)w * h;
        double scale = 0.001;
        int threshold_frames = 0;
        sqlite3_stmt *st;
        /* frame scores and the depth scale */
        int n_frames = 0;
        double *scores = NULL;
        int *rejected = NULL;
        if (sqlite3_prepare_v2(rsd_store_db(s), "SELECT depth_scale, (SELECT count(*) FROM frames WHERE scene_id = "
                               "?1) FROM scenes WHERE id = ?1", -1, &st, NULL) == SQLITE_OK) {
                sqlite3_bind_int64(st, 1, scene_id);
                if (sqlite3_step(st) == SQLITE_ROW) {
                        scale = sqlite3_column_double(st, 0);
                        n_frames = sqlite3_column_int(st, 1);
                }
                sqlite3_finalize(st);
        }
        scores = calloc((size_t)RSD_MAX(n_frames, 1), sizeof(double));
        rejected = calloc((size_t)RSD_MAX(n_frames, 1), sizeof(int));
        int first_kept = -1;
        if (scores && rejected &&
            sqlite3_prepare_v2(rsd_store_db(s), "SELECT idx, coalesce(motion_score, 0), coalesce(rejected, 0) "
                               "FROM frames WHERE scene_id = ?1 ORDER BY idx", -1, &st, NULL) == SQLITE_OK) {
                sqlite3_bind_int64(st, 1, scene_id);
                while (sqlite3_step(st) == SQLITE_ROW) {
                        int i = sqlite3_column_int(st, 0);
                        if (i < 0 || i >= n_frames)
                                continue;
                        scores[i] = sqlite3_column_double(st, 1);
                        rejected[i] = sqlite3_column_int(st, 2);
                        if (!rejected[i] && first_kept < 0)
                                first_kept = i;
                }
                sqlite3_finalize(st);
        }
        if (index < 0)
                index = first_kept >= 0 ? first_kept : 0;
        uint16_t *raw = NULL;
        uint8_t *raw_color = NULL, *tile = malloc(n * 3);
        float *tmp = malloc(n * sizeof(float)), *res = malloc(n * sizeof(float));
        uint8_t *mask = malloc(n);
        canvas cv = {0};
        k = rsd_scene_frame_decode(s, scene_id, index, w, h, &raw, &raw_color);
        if (k < 0)
                goto out;
        if (!tile || !tmp || !res || !mask || !scores || !rejected) {
                k = -ENOMEM;
                goto out;
        }
        int tw = RSD_MIN(w, TILE_MAX_W), th = (int)lround((double)h * tw / w);
        cv.w = COLS * tw;
        cv.h = 2 * (th + LABEL_H) + LABEL_H + PLOT_H;
        cv.rgb = calloc((size_t)cv.w * cv.h, 3);
        if (!cv.rgb) {
                k = -ENOMEM;
                goto out;
        }
        fill_rect(&cv, 0, 0, cv.w, cv.h, 24, 24, 28);
        double lo, hi;
        range_of(g.proxy_gt, n, &lo, &hi);
        char label[128];

        /* row 1: colour median, unfilled median, after closing, proxy GT */
        if (g.color_median_png) {
                int cw, ch, cc, cb;
                void *px;
                if (rsd_png_decode(g.color_median_png, g.color_median_len, &cw, &ch, &cc, &cb, &px) == 0 &&
                    cw == w && ch == h && cc == 3) {
                        put_tile(&cv, 0, tw, th, px, w, h, "colour median");
                }
                free(px);
        }
        for (size_t i = 0; i < n; i++)
                tmp[i] = g.median[i] * (float)scale;
        rsd_image_colormap(tmp, NULL, w, h, lo, hi, tile);
        for (size_t i = 0; i < n; i++)
                if (g.median[i] <= 0)
                        tile[3 * i] = tile[3 * i + 1] = tile[3 * i + 2] = 0;
        snprintf(label, sizeof(label), "median %.2f-%.2f m", lo, hi);
        put_tile(&cv, 1, tw, th, tile, w, h, label);
        for (size_t i = 0; i < n; i++)
                if (g.closed_mask[i])
                        tmp[i] = 0;
        for (size_t i = 0; i < n; i++)
                mask[i] = tmp[i] > 0;
        rsd_image_colormap(tmp, mask, w, h, lo, hi, tile);
        put_tile(&cv, 2, tw, th, tile, w, h, "after closing");
        for (size_t i = 0; i < n; i++)
                mask[i] = g.proxy_gt[i] > 0;
        rsd_image_colormap(g.proxy_gt, mask, w, h, lo, hi, tile);
        put_tile(&cv, 3, tw, th, tile, w, h, "proxy ground truth");

        /* row 2: raw frame, its residual, its dropout, measured/filled */
        for (size_t i = 0; i < n; i++) {
                tmp[i] = raw[i] * (float)scale;
                mask[i] = raw[i] != 0;
        }
        rsd_image_colormap(tmp, mask, w, h, lo, hi, tile);
        snprintf(label, sizeof(label), "raw frame %d", index);
        put_tile(&cv, 4, tw, th, tile, w, h, label);
        rsd_consolidate_params p;
        rsd_consolidate_params_init(&p);
        rsd_noise_stats ns;
        k = rsd_noise_compute(raw, g.proxy_gt, w, h, scale, &p, res, mask, NULL, &ns);
        if (k < 0)
                goto out;
        double lim = RSD_MAX(3 * ns.rms_m, 1e-3);
        for (size_t i = 0; i < n; i++)
                mask[i] = raw[i] != 0 && g.proxy_gt[i] > 0;
        rsd_image_colormap(res, mask, w, h, -lim, lim, tile);
        snprintf(label, sizeof(label), "residual +-%.0f mm (rms %.1f)", lim * 1000, ns.rms_m * 1000);
        put_tile(&cv, 5, tw, th, tile, w, h, label);
        for (size_t i = 0; i < n; i++) {
                uint8_t v = raw[i] == 0 ? 255 : 0;
                tile[3 * i] = tile[3 * i + 1] = tile[3 * i + 2] = v;
        }
        snprintf(label, sizeof(label), "dropout %.1f%%", 100.0 * ns.n_dropout / n);
        put_tile(&cv, 6, tw, th, tile, w, h, label);
        for (size_t i = 0; i < n; i++) {
                static const uint8_t col[3][3] = {{0, 0, 0}, {150, 150, 150}, {255, 140, 0}};
                memcpy(tile + 3 * i, col[g.pixel_class[i] < 3 ? g.pixel_class[i] : 0], 3);
        }
        put_tile(&cv, 7, tw, th, tile, w, h, "measured (grey) / filled (orange)");

        /* row 3: motion scores, log scale, against the threshold */
        int py = 2 * (th + LABEL_H) + LABEL_H, pw = cv.w - 20;
        double thr = p.motion_max_fraction;
        const cJSON *pp = cJSON_GetObjectItem(g.params, "motion_max_fraction");
        if (cJSON_IsNumber(pp))
                thr = pp->valuedouble;
        double lmin = log10(thr) - 2, lmax = 0;
        fill_rect(&cv, 10, py, pw, PLOT_H - 10, 40, 40, 46);
        for (int i = 0; i < n_frames; i++) {
                double sc = scores[i] > 0 ? log10(scores[i]) : lmin;
                int bh = (int)((RSD_CLAMP(sc, lmin, lmax) - lmin) / (lmax - lmin) * (PLOT_H - 10));
                int x0 = 10 + (int)((double)i * pw / n_frames), x1 = 10 + (int)((double)(i + 1) * pw / n_frames);
                if (rejected[i])
                        fill_rect(&cv, x0, py + PLOT_H - 10 - bh, RSD_MAX(x1 - x0 - 1, 1), bh, 230, 60, 60);
                else
                        fill_rect(&cv, x0, py + PLOT_H - 10 - bh, RSD_MAX(x1 - x0 - 1, 1), bh, 90, 170, 250);
                threshold_frames += rejected[i];
        }
        int ty = py + PLOT_H - 10 - (int)((log10(thr) - lmin) / (lmax - lmin) * (PLOT_H - 10));
        fill_rect(&cv, 10, ty, pw, 1, 255, 255, 255);
        snprintf(label, sizeof(label), "motion score per frame (log; line = %.2g): %d of %d rejected", thr,
                 threshold_frames, n_frames);
        rsd_image_text(cv.rgb, cv.w, cv.h, 16, py - 6, 0.8, label);

        k = rsd_png_encode_rgb8(cv.rgb, cv.w, cv.h, 3, &out->png, &out->len);
        out->width = cv.w;
        out->height = cv.h;
        out->index = index;
out:
        free(cv.rgb);
        free(raw);
        free(raw_color);
        free(tile);
        free(tmp);
        free(res);
        free(mask);
        free(scores);
        free(rejected);
        rsd_scene_gt_free(&g);
        return k;
}
