#include "daemon/vae/vae_data.h"

#include <errno.h>
#include <math.h>
#include <stdbool.h>
#include <stdlib.h>
#include <string.h>

#include "common/util.h"
#include "daemon/image/image.h"

static inline float clampf(float v, float lo, float hi) {
        return v < lo ? lo : v > hi ? hi : v;
}

int rsd_vae_condition(int size, const float *gt_m, const uint8_t *rgb, int w, int h, float *out) {
        size_t ss = (size_t)size * (size_t)size;
        float *depth = malloc((size_t)w * (size_t)h * sizeof(float));
        uint8_t *small = rgb ? malloc(ss * 3) : NULL;
        int k = 0;
        if (!depth || (rgb && !small)) {
                k = -ENOMEM;
                goto out;
        }
        for (size_t i = 0; i < (size_t)w * (size_t)h; i++)
                depth[i] = gt_m[i] > 0 && isfinite(gt_m[i]) ? gt_m[i] : 0.0f;
        if ((k = rsd_image_resize_f32(depth, w, h, out + 3 * ss, size, size, 0)) < 0)
                goto out;
        for (size_t i = 0; i < ss; i++)
                out[3 * ss + i] = 2.0f * clampf(out[3 * ss + i] / (float)RSD_VAE_RESIDUAL_SCALE_M, 0, 1) - 1.0f;
        if (rgb) {
                if ((k = rsd_image_resize_u8(rgb, w, h, 3, small, size, size, 0)) < 0)
                        goto out;
                for (size_t i = 0; i < ss; i++)
                        for (int c = 0; c < 3; c++)
                                out[c * ss + i] = small[3 * i + c] / 127.5f - 1.0f;
        } else {
                memset(out, 0, 3 * ss * sizeof(float));
        }
out:
        free(depth);
        free(small);
        return k;
}

void rsd_vae_normal_fill(float *out, size_t n, uint64_t seed) {
        uint64_t s = seed;
        for (size_t i = 0; i < n; i += 2) {
                s = rsd_hash64(s + 0x9e3779b97f4a7c15ull);
                double u1 = ((s >> 11) + 1.0) * (1.0 / 9007199254740994.0);   /* (0, 1]: log is finite */
                s = rsd_hash64(s + 0x9e3779b97f4a7c15ull);
                double u2 = (s >> 11) * (1.0 / 9007199254740992.0);
                double r = sqrt(-2.0 * log(u1));
                out[i] = (float)(r * cos(2 * M_PI * u2));
                if (i + 1 < n)
                        out[i + 1] = (float)(r * sin(2 * M_PI * u2));
        }
}

void rsd_vae_dataset_init(rsd_vae_dataset *d, int size, size_t budget) {
        memset(d, 0, sizeof(*d));
        d->size = size;
        d->budget = budget;
}

void rsd_vae_dataset_done(rsd_vae_dataset *d) {
        for (int i = 0; i < d->n_scenes; i++) {
                free(d->scenes[i].cond);
                free(d->scenes[i].residual);
                free(d->scenes[i].dropout);
        }
        free(d->scenes);
        memset(d, 0, sizeof(*d));
}

typedef struct prep {
        const rsd_noise_scene *sc;
        rsd_vae_scene_data *out;
        int size;
        float *res_full;
        uint8_t *drop_full;
        int (*cancelled)(void *);
        void *user;
        int err;
} prep;

int rsd_vae_target(int size, const uint16_t *z16, double depth_scale, const float *gt_m, int w, int h,
                   float *residual, uint8_t *dropout, float *scratch_f, uint8_t *scratch_u8) {
        size_t n = (size_t)w * (size_t)h;
        float *res_full = scratch_f ? scratch_f : malloc(n * sizeof(float));
        uint8_t *drop_full = scratch_u8 ? scratch_u8 : malloc(n);
        int k = 0;
        if (!res_full || !drop_full) {
                k = -ENOMEM;
                goto out;
        }
        const double scale = depth_scale / RSD_VAE_RESIDUAL_SCALE_M, gt_scale = 1.0 / RSD_VAE_RESIDUAL_SCALE_M;
        for (size_t i = 0; i < n; i++) {
                bool dropped = z16[i] == 0;
                drop_full[i] = dropped;
                float g = gt_m[i];
                res_full[i] = dropped || !(g > 0) ? 0.0f : clampf((float)(z16[i] * scale - g * gt_scale), -1, 1);
        }
        k = rsd_image_resize_f32(res_full, w, h, residual, size, size, 0);
        if (k == 0)
                k = rsd_image_resize_u8(drop_full, w, h, 1, dropout, size, size, 1);
out:
        if (!scratch_f)
                free(res_full);
        if (!scratch_u8)
                free(drop_full);
        return k;
}

static int on_frame(const uint16_t *z16, int index, void *arg) {
        prep *p = arg;
        const rsd_noise_scene *sc = p->sc;
        size_t ss = (size_t)p->size * (size_t)p->size;
        rsd_vae_scene_data *o = p->out;
        (void)index;
        if (o->n_frames >= sc->n_kept)
                return -EBADMSG;        /* more kept frames than counted: changed under us */
        int k = rsd_vae_target(p->size, z16, sc->cam.depth_scale, sc->gt_m, sc->width, sc->height,
                               o->residual + (size_t)o->n_frames * ss, o->dropout + (size_t)o->n_frames * ss,
                               p->res_full, p->drop_full);
        if (k < 0)
                return k;
        o->n_frames++;
        return p->cancelled && p->cancelled(p->user) ? -ECANCELED : 0;
}

int rsd_vae_dataset_add(rsd_vae_dataset *d, rsd_store *s, const rsd_noise_scene *sc, int (*cancelled)(void *),
                        void *user) {
        size_t ss = (size_t)d->size * (size_t)d->size, n = (size_t)sc->width * (size_t)sc->height;
        size_t bytes = 4 * ss * sizeof(float) + (size_t)sc->n_kept * ss * (sizeof(float) + 1);
        if (d->bytes + bytes > d->budget)
                return -E2BIG;
        rsd_vae_scene_data *t = realloc(d->scenes, (size_t)(d->n_scenes + 1) * sizeof(*t));
        if (!t)
                return -ENOMEM;
        d->scenes = t;
        rsd_vae_scene_data *o = &d->scenes[d->n_scenes];
        memset(o, 0, sizeof(*o));
        o->id = sc->id;
        o->cond = malloc(4 * ss * sizeof(float));
        o->residual = malloc((size_t)sc->n_kept * ss * sizeof(float));
        o->dropout = malloc((size_t)sc->n_kept * ss);
        prep p = {.sc = sc, .out = o, .size = d->size, .res_full = malloc(n * sizeof(float)), .drop_full = malloc(n),
                  .cancelled = cancelled, .user = user};
        int k = 0;
        if (!o->cond || !o->residual || !o->dropout || !p.res_full || !p.drop_full)
                k = -ENOMEM;
        if (k == 0)
                k = rsd_vae_condition(d->size, sc->gt_m, sc->color, sc->width, sc->height, o->cond);
        if (k == 0)
                k = rsd_noise_scene_frames(s, sc, on_frame, &p);
        if (k == 0 && o->n_frames == 0)
                k = -ENODATA;
        free(p.res_full);
        free(p.drop_full);
        if (k < 0) {
                free(o->cond);
                free(o->residual);
                free(o->dropout);
                return k;
        }
        d->n_scenes++;
        d->n_frames += o->n_frames;
        d->bytes += bytes;
        return 0;
}

int rsd_vae_dataset_batch(const rsd_vae_dataset *d, const int32_t (*pairs)[2], int n, uint64_t seed, float *cond,
                          float *target) {
        size_t ss = (size_t)d->size * (size_t)d->size;
        uint64_t st = seed;
        for (int b = 0; b < n; b++) {
                int si = pairs[b][0], fi = pairs[b][1];
                if (si < 0 || si >= d->n_scenes || fi < 0 || fi >= d->scenes[si].n_frames)
                        return -EINVAL;
                const rsd_vae_scene_data *sd = &d->scenes[si];
                memcpy(cond + (size_t)b * 4 * ss, sd->cond, 4 * ss * sizeof(float));
                float *res = target + (size_t)b * 2 * ss, *drop = res + ss;
                memcpy(res, sd->residual + (size_t)fi * ss, ss * sizeof(float));
                const uint8_t *m = sd->dropout + (size_t)fi * ss;
                for (size_t i = 0; i < ss; i++) {
                        /* soft labels (thesis §4.3.1): ±1 moved by U(−0.1, 0.1), clipped to [−1, 1] */
                        st = rsd_hash64(st + 0x9e3779b97f4a7c15ull);
                        float u = (float)((st >> 40) * (1.0 / 16777216.0)) * 2.0f - 1.0f;
                        drop[i] = clampf((m[i] ? 1.0f : -1.0f) + RSD_VAE_SOFT_LABEL * u, -1, 1);
                }
        }
        return 0;
}
