#include "daemon/vae/vae_gen.h"

#include <errno.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "common/util.h"
#include "daemon/image/image.h"
#include "daemon/nn/layers.h"
#include "daemon/vae/vae_data.h"

#define MEDIAN_K 7      /* thesis §4.3.3: removes the transposed convolutions' grid artifacts */

struct rsd_vae_gen {
        rsd_vae *v;
        int batch;
        float *cond, *z, *out;          /* batch-sized */
        float *plane, *filtered, *up_res, *up_drop, *up_sigma;
        int up_w, up_h;
};

int rsd_vae_gen_new(const uint8_t *weights, size_t len, int batch, rsd_vae_gen **ret, char *err, size_t errlen) {
        rsd_vae_gen *g = calloc(1, sizeof(*g));
        if (!g)
                return -ENOMEM;
        g->batch = batch;
        int k = rsd_vae_load_mem(weights, len, NULL, batch, 0, &g->v, NULL, err, errlen);
        if (k < 0) {
                free(g);
                return k;
        }
        const rsd_vae_config *c = rsd_vae_get_config(g->v);
        size_t ss = (size_t)c->size * (size_t)c->size;
        g->cond = malloc((size_t)batch * 4 * ss * sizeof(float));
        g->z = malloc((size_t)batch * (size_t)c->z_dim * sizeof(float));
        g->out = malloc((size_t)batch * rsd_vae_out_channels(c) * ss * sizeof(float));
        g->plane = malloc(ss * sizeof(float));
        g->filtered = malloc(ss * sizeof(float));
        if (!g->cond || !g->z || !g->out || !g->plane || !g->filtered) {
                rsd_vae_gen_free(g);
                snprintf(err, errlen, "out of memory");
                return -ENOMEM;
        }
        *ret = g;
        return 0;
}

void rsd_vae_gen_free(rsd_vae_gen *g) {
        if (!g)
                return;
        rsd_vae_free(g->v);
        free(g->cond);
        free(g->z);
        free(g->out);
        free(g->plane);
        free(g->filtered);
        free(g->up_res);
        free(g->up_drop);
        free(g->up_sigma);
        free(g);
}

const rsd_vae_config *rsd_vae_gen_config(const rsd_vae_gen *g) {
        return rsd_vae_get_config(g->v);
}

static float select_kth(float *a, int n, int k) {
        int lo = 0, hi = n - 1;
        while (lo < hi) {
                float pivot = a[(lo + hi) / 2];
                int i = lo, j = hi;
                while (i <= j) {
                        while (a[i] < pivot)
                                i++;
                        while (a[j] > pivot)
                                j--;
                        if (i <= j) {
                                float t = a[i];
                                a[i++] = a[j];
                                a[j--] = t;
                        }
                }
                if (k <= j)
                        hi = j;
                else if (k >= i)
                        lo = i;
                else
                        break;
        }
        return a[k];
}

int rsd_vae_median_filter(const float *src, float *dst, int w, int h, int k) {
        if (!src || !dst || w <= 0 || h <= 0 || k < 1 || !(k & 1) || k > 15)
                return -EINVAL;
        int r = k / 2;
        float win[225];
        for (int y = 0; y < h; y++)
                for (int x = 0; x < w; x++) {
                        int n = 0;
                        for (int dy = -r; dy <= r; dy++) {
                                int yy = RSD_CLAMP(y + dy, 0, h - 1);
                                for (int dx = -r; dx <= r; dx++)
                                        win[n++] = src[(size_t)yy * w + RSD_CLAMP(x + dx, 0, w - 1)];
                        }
                        dst[(size_t)y * w + x] = select_kth(win, n, n / 2);
                }
        return 0;
}

/* z for frame j: from hash(seed, j), so a frame does not depend on the batching */
static void draw_z(float *z, int dim, uint64_t seed, int j) {
        rsd_vae_normal_fill(z, (size_t)dim, rsd_hash64(seed ^ rsd_hash64((uint64_t)j + 1)));
}

/* One calibrated frame (vae.h): the maps μ, ln σ, ℓ resized to w×h, then per pixel
 * dropout ~ Bernoulli(sigmoid(ℓ)), residual ~ N(μ, σ²), so neighbouring camera pixels get
 * their own draws. */
static int calibrated_frame(rsd_vae_gen *g, const float *o, const float *gt_m, int w, int h, uint64_t seed,
                            float *dst) {
        const rsd_vae_config *c = rsd_vae_get_config(g->v);
        int S = c->size, k;
        size_t ss = (size_t)S * S, np = (size_t)w * (size_t)h;
        float ls0 = logf(c->sigma0);
        for (size_t i = 0; i < ss; i++)
                g->plane[i] = (float)rsd_gauss_log_sigma(ls0, o[ss + i]);
        if ((k = rsd_image_resize_f32(o, S, S, g->up_res, w, h, 0)) < 0 ||
            (k = rsd_image_resize_f32(g->plane, S, S, g->up_sigma, w, h, 0)) < 0 ||
            (k = rsd_image_resize_f32(o + 2 * ss, S, S, g->up_drop, w, h, 0)) < 0)
                return k;
        rsd_rng r;
        rsd_rng_seed(&r, seed);
        for (size_t i = 0; i < np; i++) {
                double p = 1.0 / (1.0 + exp(-(double)g->up_drop[i]));
                double u = rsd_rng_uniform(&r), n = rsd_rng_gauss(&r);
                double d = gt_m[i] + (g->up_res[i] + exp(g->up_sigma[i]) * n) * RSD_VAE_RESIDUAL_SCALE_M;
                dst[i] = u < p || !(gt_m[i] > 0) || !(d > 0) ? 0.0f : (float)d;
        }
        return 0;
}

int rsd_vae_gen_frames(rsd_vae_gen *g, const float *gt_m, const uint8_t *rgb, int w, int h, int n, uint64_t seed,
                       float *out) {
        const rsd_vae_config *c = rsd_vae_get_config(g->v);
        int S = c->size;
        size_t ss = (size_t)S * S, np = (size_t)w * (size_t)h;
        if (!gt_m || !out || w <= 0 || h <= 0 || n < 0)
                return -EINVAL;
        if (g->up_w != w || g->up_h != h) {
                free(g->up_res);
                free(g->up_drop);
                free(g->up_sigma);
                g->up_res = malloc(np * sizeof(float));
                g->up_drop = malloc(np * sizeof(float));
                g->up_sigma = malloc(np * sizeof(float));
                g->up_w = w;
                g->up_h = h;
                if (!g->up_res || !g->up_drop || !g->up_sigma) {
                        g->up_w = g->up_h = 0;
                        return -ENOMEM;
                }
        }
        int k = rsd_vae_condition(S, gt_m, rgb, w, h, g->cond);
        if (k < 0)
                return k;
        for (int b = 1; b < g->batch; b++)
                memcpy(g->cond + (size_t)b * 4 * ss, g->cond, 4 * ss * sizeof(float));
        for (int done = 0; done < n;) {
                int m = n - done < g->batch ? n - done : g->batch;
                for (int b = 0; b < m; b++)
                        draw_z(g->z + (size_t)b * c->z_dim, c->z_dim, seed, done + b);
                if ((k = rsd_vae_generate(g->v, g->cond, g->z, m, seed, g->out)) < 0)
                        return k;
                for (int b = 0; b < m && c->variant == RSD_VAE_CALIBRATED; b++)
                        if ((k = calibrated_frame(g, g->out + (size_t)b * 3 * ss, gt_m, w, h,
                                                  rsd_hash64(seed ^ rsd_hash64((uint64_t)(done + b) + 1) ^ 0xca1ull),
                                                  out + (size_t)(done + b) * np)) < 0)
                                return k;
                for (int b = 0; b < m && c->variant == RSD_VAE_THESIS; b++) {
                        const float *res = g->out + (size_t)b * 2 * ss, *drop = res + ss;
                        if ((k = rsd_vae_median_filter(res, g->filtered, S, S, MEDIAN_K)) < 0 ||
                            (k = rsd_image_resize_f32(g->filtered, S, S, g->up_res, w, h, 0)) < 0 ||
                            (k = rsd_image_resize_f32(drop, S, S, g->up_drop, w, h, 0)) < 0)
                                return k;
                        float *o = out + (size_t)(done + b) * np;
                        for (size_t i = 0; i < np; i++) {
                                float d = gt_m[i] + g->up_res[i] * (float)RSD_VAE_RESIDUAL_SCALE_M;
                                o[i] = g->up_drop[i] > 0 || !(gt_m[i] > 0) || !(d > 0) ? 0.0f : d;
                        }
                }
                done += m;
        }
        return 0;
}
