/* Hole filling with a multi-scale cross-bilateral filter, after the NYU Depth V2 toolbox's
 * fill_depth_cross_bf (fill_depth_cross_bf.m and cbf.cpp, Silberman et al.). Written from
 * the toolbox's described behaviour; no code is taken from it.
 *
 * What the toolbox does:
 *  - holes ("noise") are depth == 0 or == 10 (m); max_obs is the largest measured depth;
 *    depth is normalised d/max_obs, clipped to 1 and quantised to uint8; the guide is
 *    rgb2gray of the colour image, /255;
 *  - one pyramid scale per (σs, σr) pair: scale s is floor(H/2^s) × floor(W/2^s), made by
 *    nearest-neighbour decimation of the full-resolution depth, guide and hole mask (pixel
 *    (y, x) of scale s takes (floor(y·H/h_s), floor(x·W/w_s)));
 *  - from the coarsest scale to the finest, every hole pixel p gets the weighted mean of
 *    the depths of the pixels q of a fixed 11×11 window (radius 5 whatever σs) inside the
 *    image that are measured, or were made valid by the coarser scale, weighted
 *    exp(−|q − p|²/2σs²) · exp(−(I_q − I_p)²/2σr²). The sigmas are indexed by scale, so
 *    with the defaults [12 5 8] and [0.2 0.08 0.02] full resolution uses σs 12, σr 0.2 and
 *    the coarsest pass σs 8, σr 0.02. A pass reads only values from before it (nothing
 *    propagates within a scale); a pixel with no usable neighbour (or only zero weights)
 *    stays unfilled and invalid;
 *  - between scales, each hole pixel of the finer scale takes, from its nearest coarse
 *    pixel (floor(y·h_c/h_f), floor(x·w_c/w_f)), that pixel's depth if it was measured or
 *    else its filtered value, and that pixel's validity;
 *  - at full resolution holes get the filtered value (0 when unfilled), measured pixels
 *    keep theirs; both as uint8 of the normalised depth, times max_obs back to metres.
 *
 * Where we differ, on purpose:
 *  - float throughout: no 8-bit quantisation of the depth (max_obs/255, about 39 mm at
 *    10 m) nor of the output, and measured pixels come back exactly as given. The
 *    normalisation by max_obs is then a no-op (the weighted mean is linear in depth), so
 *    we filter metres directly;
 *  - holes are <= 0, >= max_depth_m or NaN rather than exactly 0 or 10;
 *  - the window radius is a parameter (default 5, the toolbox's);
 *  - without a guide the range weight is 1 (spatial-only fill);
 *  - range weights below 1e-30 are 0 (avoids denormals; they are 0 in float anyway soon
 *    after) and the nearest-neighbour indices are computed in integers (the toolbox's float
 *    arithmetic can land one pixel lower).
 * Single-threaded. Measured at 848×480 on a shared 2-CPU VM (scripts/bench/consolidate):
 * 13 ms for the benchmark scene's closed median (2% holes), 34–94 ms with 20% random holes;
 * 32 ms and 100 ms at 1280×720. The cost is 121 weights per hole pixel at full resolution. */
#include "daemon/consolidate/consolidate.h"

#include <errno.h>
#include <math.h>
#include <stdbool.h>
#include <stdlib.h>
#include <string.h>

#include "daemon/consolidate/consolidate-internal.h"

typedef struct level {
        int w, h;
        float *depth;           /* measured depth; at holes, what the coarser level brought */
        uint8_t *gray;
        uint8_t *hole;
        uint8_t *valid;         /* measured, or filled */
        float *result;          /* filtered value at holes */
} level;

static void level_free(level *l) {
        free(l->depth);
        free(l->gray);
        free(l->hole);
        free(l->valid);
        free(l->result);
        memset(l, 0, sizeof(*l));
}

static int level_alloc(level *l, int w, int h) {
        size_t n = (size_t)w * h;
        l->w = w;
        l->h = h;
        l->depth = malloc(n * sizeof(*l->depth));
        l->gray = malloc(n);
        l->hole = malloc(n);
        l->valid = malloc(n);
        l->result = calloc(n, sizeof(*l->result));
        if (!l->depth || !l->gray || !l->hole || !l->valid || !l->result)
                return -ENOMEM;
        return 0;
}

/* One pass at one scale over the hole pixels; valid_in is scratch of w·h. */
static int filter_level(level *l, int radius, double sigma_s, double sigma_r, bool guided,
                        uint8_t *valid_in) {
        const int w = l->w, h = l->h, len = 2 * radius + 1;
        float wr[256];
        float *ws = malloc((size_t)len * len * sizeof(*ws));

        if (!ws)
                return -ENOMEM;
        for (int dy = -radius; dy <= radius; dy++)
                for (int dx = -radius; dx <= radius; dx++)
                        ws[(dy + radius) * len + dx + radius] =
                                (float)exp(-(double)(dx * dx + dy * dy) / (2 * sigma_s * sigma_s));
        for (int d = 0; d < 256; d++) {
                double v = guided ? exp(-(d / 255.0) * (d / 255.0) / (2 * sigma_r * sigma_r)) : 1.0;
                wr[d] = v < 1e-30 ? 0.0f : (float)v;
        }
        memcpy(valid_in, l->valid, (size_t)w * h);

        for (int y = 0; y < h; y++) {
                int y0 = y - radius < 0 ? 0 : y - radius;
                int y1 = y + radius >= h ? h - 1 : y + radius;
                for (int x = 0; x < w; x++) {
                        size_t p = (size_t)y * w + x;
                        if (!l->hole[p])
                                continue;
                        int x0 = x - radius < 0 ? 0 : x - radius;
                        int x1 = x + radius >= w ? w - 1 : x + radius;
                        int ip = l->gray[p];
                        float sw = 0, sv = 0;
                        for (int qy = y0; qy <= y1; qy++) {
                                const float *wsr = ws + (qy - y + radius) * len + radius;
                                size_t row = (size_t)qy * w;
                                for (int qx = x0; qx <= x1; qx++) {
                                        size_t q = row + qx;
                                        if (!valid_in[q])
                                                continue;
                                        float wt = wsr[qx - x] * wr[abs(l->gray[q] - ip)];
                                        sw += wt;
                                        sv += wt * l->depth[q];
                                }
                        }
                        if (sw > 0) {
                                l->result[p] = sv / sw;
                                l->valid[p] = 1;
                        }
                }
        }
        free(ws);
        return 0;
}

static bool is_hole(float d, double max_depth_m) {
        return !(d > 0) || d >= max_depth_m;    /* also NaN */
}

int rsd_cbf_fill(const float *depth_m, const uint8_t *gray, int width, int height,
                 const rsd_consolidate_params *p, float *ret_depth_m, uint8_t *ret_filled) {
        level lv[RSD_CBF_MAX_SCALES] = {};
        uint8_t *scratch = NULL;
        size_t npx;
        bool any_measured = false, any_hole = false;
        int r, ns;

        if (!depth_m || !p || !ret_depth_m)
                return -EINVAL;
        r = rsd__check_shape(width, height);
        if (r < 0)
                return r;
        ns = p->cbf_n_scales;
        if (ns < 1 || ns > RSD_CBF_MAX_SCALES || p->cbf_radius < 0 || p->cbf_radius > 64 ||
            !(p->max_depth_m > 0))
                return -EINVAL;
        for (int s = 0; s < ns; s++)
                if (!(p->cbf_sigma_s[s] > 0) || !(p->cbf_sigma_r[s] > 0))
                        return -EINVAL;
        npx = (size_t)width * height;

        r = level_alloc(&lv[0], width, height);
        if (r < 0)
                goto finish;
        for (size_t i = 0; i < npx; i++) {
                bool hole = is_hole(depth_m[i], p->max_depth_m);
                lv[0].hole[i] = hole;
                lv[0].valid[i] = !hole;
                lv[0].depth[i] = hole ? 0.0f : depth_m[i];
                lv[0].gray[i] = gray ? gray[i] : 0;
                any_measured |= !hole;
                any_hole |= hole;
        }
        if (!any_measured || !any_hole) {
                /* Nothing to fill from, or nothing to fill. */
                for (size_t i = 0; i < npx; i++)
                        ret_depth_m[i] = lv[0].depth[i];
                if (ret_filled)
                        memset(ret_filled, 0, npx);
                goto finish;
        }

        /* The pyramid: nearest-neighbour decimation of the full-resolution level. */
        for (int s = 1; s < ns; s++) {
                int w = width >> s, h = height >> s;
                w = w < 1 ? 1 : w;
                h = h < 1 ? 1 : h;
                r = level_alloc(&lv[s], w, h);
                if (r < 0)
                        goto finish;
                for (int y = 0; y < h; y++) {
                        size_t sy = (size_t)y * height / h;
                        for (int x = 0; x < w; x++) {
                                size_t src = sy * width + (size_t)x * width / w, dst = (size_t)y * w + x;
                                lv[s].depth[dst] = lv[0].depth[src];
                                lv[s].gray[dst] = lv[0].gray[src];
                                lv[s].hole[dst] = lv[0].hole[src];
                                lv[s].valid[dst] = !lv[0].hole[src];
                        }
                }
        }

        scratch = malloc(npx);
        if (!scratch) {
                r = -ENOMEM;
                goto finish;
        }
        for (int s = ns - 1; s >= 0; s--) {
                r = filter_level(&lv[s], p->cbf_radius, p->cbf_sigma_s[s], p->cbf_sigma_r[s],
                                 gray != NULL, scratch);
                if (r < 0)
                        goto finish;
                if (s == 0)
                        break;
                /* Bring the coarse result up to the holes of the next finer level. */
                level *c = &lv[s], *f = &lv[s - 1];
                for (int y = 0; y < f->h; y++) {
                        size_t cy = (size_t)y * c->h / f->h;
                        for (int x = 0; x < f->w; x++) {
                                size_t fi = (size_t)y * f->w + x;
                                if (!f->hole[fi])
                                        continue;
                                size_t ci = cy * c->w + (size_t)x * c->w / f->w;
                                f->depth[fi] = c->hole[ci] ? c->result[ci] : c->depth[ci];
                                f->valid[fi] = c->valid[ci];
                        }
                }
        }

        for (size_t i = 0; i < npx; i++) {
                bool filled = lv[0].hole[i] && lv[0].valid[i];
                ret_depth_m[i] = !lv[0].hole[i] ? lv[0].depth[i] : filled ? lv[0].result[i] : 0.0f;
                if (ret_filled)
                        ret_filled[i] = filled;
        }
        r = 0;

finish:
        for (int s = 0; s < RSD_CBF_MAX_SCALES; s++)
                level_free(&lv[s]);
        free(scratch);
        return r;
}
