/* A noise model: a set of library effects with one parameter vector, per-pixel prediction and
 * frame sampling by the composition rule in effects.h. */
#include "daemon/noise/effects.h"

#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "common/util.h"

struct rsd_noise_model {
        rsd_noise_camera_kind cam;
        int n_effects;
        const rsd_effect_desc **effects;
        int *offset;            /* first parameter of effect i */
        int n_params;
        double *values;
};

void rsd_noise_model_free(rsd_noise_model *m) {
        if (!m)
                return;
        free(m->effects);
        free(m->offset);
        free(m->values);
        free(m);
}

int rsd_noise_model_new(rsd_noise_camera_kind cam, const char *const *ids, int n_ids,
                        rsd_noise_model **ret) {
        if (!ret || n_ids < 0 || (n_ids > 0 && !ids) || (cam != RSD_NOISE_D415 && cam != RSD_NOISE_D435))
                return -EINVAL;
        const rsd_effect_desc **eff = calloc(n_ids ? (size_t)n_ids : 1, sizeof(*eff));
        if (!eff)
                return -ENOMEM;
        int np = 0;
        for (int i = 0; i < n_ids; i++) {
                int r = rsd_effect_lookup(ids[i], &eff[i]);
                if (r < 0) {
                        free(eff);
                        return r;
                }
                for (int j = 0; j < i; j++)
                        if (eff[j] == eff[i]) {
                                free(eff);
                                return -EEXIST;
                        }
                np += eff[i]->n_params;
        }
        rsd_noise_model *m = calloc(1, sizeof(*m));
        int *off = calloc(n_ids ? (size_t)n_ids : 1, sizeof(*off));
        double *val = calloc(np ? (size_t)np : 1, sizeof(*val));
        if (!m || !off || !val) {
                free(m);
                free(off);
                free(val);
                free(eff);
                return -ENOMEM;
        }
        int k = 0;
        for (int i = 0; i < n_ids; i++) {
                off[i] = k;
                k += eff[i]->n_params;
        }
        *m = (rsd_noise_model){ .cam = cam, .n_effects = n_ids, .effects = eff, .offset = off,
                                .n_params = np, .values = val };
        rsd_noise_model_reset_defaults(m);
        *ret = m;
        return 0;
}

int rsd_noise_model_new_from_list(rsd_noise_camera_kind cam, const char *list, rsd_noise_model **ret) {
        if (!list || !ret)
                return -EINVAL;
        char *buf;
        /* expand "default" once; a second one is a duplicate either way */
        const char *def = strstr(list, "default");
        if (def && (def == list || def[-1] == ',' || def[-1] == ' ') &&
            (def[7] == 0 || def[7] == ',' || def[7] == ' ')) {
                size_t a = (size_t)(def - list), b = strlen(RSD_NOISE_DEFAULT_EFFECTS);
                buf = malloc(strlen(list) + b + 1);
                if (buf)
                        sprintf(buf, "%.*s%s%s", (int)a, list, RSD_NOISE_DEFAULT_EFFECTS, def + 7);
        } else
                buf = strdup(list);
        if (!buf)
                return -ENOMEM;
        list = buf;
        int cap = 1;
        for (const char *p = list; *p; p++)
                cap += *p == ',';
        const char **ids = calloc((size_t)cap, sizeof(*ids));
        if (!ids) {
                free(buf);
                return -ENOMEM;
        }
        int n = 0;
        char *save = NULL;
        for (char *t = strtok_r(buf, ",", &save); t; t = strtok_r(NULL, ",", &save)) {
                while (*t == ' ' || *t == '\t')
                        t++;
                char *e = t + strlen(t);
                while (e > t && (e[-1] == ' ' || e[-1] == '\t'))
                        *--e = 0;
                if (*t)
                        ids[n++] = t;
        }
        int r = rsd_noise_model_new(cam, ids, n, ret);
        free(ids);
        free(buf);
        return r;
}

void rsd_noise_model_reset_defaults(rsd_noise_model *m) {
        for (int i = 0; i < m->n_effects; i++)
                for (int j = 0; j < m->effects[i]->n_params; j++)
                        m->values[m->offset[i] + j] = m->effects[i]->params[j].def[m->cam];
}

rsd_noise_camera_kind rsd_noise_model_camera(const rsd_noise_model *m) {
        return m->cam;
}

int rsd_noise_model_n_effects(const rsd_noise_model *m) {
        return m->n_effects;
}

const rsd_effect_desc *rsd_noise_model_effect(const rsd_noise_model *m, int i) {
        return i >= 0 && i < m->n_effects ? m->effects[i] : NULL;
}

bool rsd_noise_model_has_effect(const rsd_noise_model *m, const char *id) {
        for (int i = 0; i < m->n_effects; i++)
                if (strcmp(m->effects[i]->id, id) == 0)
                        return true;
        return false;
}

int rsd_noise_model_n_params(const rsd_noise_model *m) {
        return m->n_params;
}

/* Parameter i → (effect, local index). */
static int locate(const rsd_noise_model *m, int i, int *eff, int *loc) {
        if (i < 0 || i >= m->n_params)
                return -EINVAL;
        int e = m->n_effects - 1;
        while (m->offset[e] > i || m->effects[e]->n_params == 0)
                e--;
        *eff = e;
        *loc = i - m->offset[e];
        return 0;
}

int rsd_noise_model_param_name(const rsd_noise_model *m, int i, char *buf, size_t n) {
        int e, j;
        int r = locate(m, i, &e, &j);
        if (r < 0)
                return r;
        int w = snprintf(buf, n, "%s.%s", m->effects[e]->id, m->effects[e]->params[j].name);
        return w < 0 || (size_t)w >= n ? -ENOBUFS : 0;
}

int rsd_noise_model_param_info(const rsd_noise_model *m, int i, const rsd_effect_param **desc,
                               double *def, double *lo, double *hi) {
        int e, j;
        int r = locate(m, i, &e, &j);
        if (r < 0)
                return r;
        const rsd_effect_param *p = &m->effects[e]->params[j];
        if (desc)
                *desc = p;
        if (def)
                *def = p->def[m->cam];
        if (lo)
                *lo = p->lo[m->cam];
        if (hi)
                *hi = p->hi[m->cam];
        return 0;
}

int rsd_noise_model_param_index(const rsd_noise_model *m, const char *name) {
        if (!name)
                return -EINVAL;
        const char *dot = strchr(name, '.');
        if (!dot)
                return -ENOENT;
        size_t idlen = (size_t)(dot - name);
        for (int i = 0; i < m->n_effects; i++) {
                const rsd_effect_desc *d = m->effects[i];
                if (strlen(d->id) != idlen || strncmp(d->id, name, idlen) != 0)
                        continue;
                for (int j = 0; j < d->n_params; j++)
                        if (strcmp(d->params[j].name, dot + 1) == 0)
                                return m->offset[i] + j;
        }
        return -ENOENT;
}

int rsd_noise_model_get_param(const rsd_noise_model *m, const char *name, double *ret) {
        int i = rsd_noise_model_param_index(m, name);
        if (i < 0)
                return i;
        *ret = m->values[i];
        return 0;
}

static int check_bound(const rsd_noise_model *m, int i, double v) {
        double lo = NAN, hi = NAN;
        if (rsd_noise_model_param_info(m, i, NULL, NULL, &lo, &hi) < 0)
                return -EINVAL;
        return isfinite(v) && v >= lo && v <= hi ? 0 : -ERANGE;
}

int rsd_noise_model_set_param(rsd_noise_model *m, const char *name, double value) {
        int i = rsd_noise_model_param_index(m, name);
        if (i < 0)
                return i;
        int r = check_bound(m, i, value);
        if (r < 0)
                return r;
        m->values[i] = value;
        return 0;
}

int rsd_noise_model_set_overrides(rsd_noise_model *m, const char *list) {
        if (!list)
                return -EINVAL;
        double *v = malloc(m->n_params ? (size_t)m->n_params * sizeof(double) : 1);
        char *buf = strdup(list);
        int r = 0;
        if (!v || !buf) {
                r = -ENOMEM;
                goto out;
        }
        memcpy(v, m->values, (size_t)m->n_params * sizeof(double));
        char *save = NULL;
        for (char *t = strtok_r(buf, ",", &save); t; t = strtok_r(NULL, ",", &save)) {
                while (*t == ' ')
                        t++;
                if (!*t)
                        continue;
                char *eq = strchr(t, '=');
                if (!eq) {
                        r = -EINVAL;
                        goto out;
                }
                *eq = 0;
                char *e = eq;
                while (e > t && e[-1] == ' ')
                        *--e = 0;
                char *end;
                double x = strtod(eq + 1, &end);
                while (*end == ' ')
                        end++;
                if (end == eq + 1 || *end) {
                        r = -EINVAL;
                        goto out;
                }
                int i = rsd_noise_model_param_index(m, t);
                if (i < 0) {
                        r = i;
                        goto out;
                }
                if ((r = check_bound(m, i, x)) < 0)
                        goto out;
                v[i] = x;
        }
        memcpy(m->values, v, (size_t)m->n_params * sizeof(double));
out:
        free(v);
        free(buf);
        return r;
}

int rsd_noise_model_params_vector(const rsd_noise_model *m, double *out, int n) {
        if (n != m->n_params || (n && !out))
                return -EINVAL;
        memcpy(out, m->values, (size_t)n * sizeof(double));
        return 0;
}

int rsd_noise_model_set_vector(rsd_noise_model *m, const double *v, int n) {
        if (n != m->n_params || (n && !v))
                return -EINVAL;
        for (int i = 0; i < n; i++)
                if (check_bound(m, i, v[i]) < 0)
                        return -ERANGE;
        memcpy(m->values, v, (size_t)n * sizeof(double));
        return 0;
}

int rsd_noise_model_bounds_vector(const rsd_noise_model *m, double *lo, double *hi, int n) {
        if (n != m->n_params)
                return -EINVAL;
        for (int i = 0; i < n; i++)
                rsd_noise_model_param_info(m, i, NULL, NULL, lo ? &lo[i] : NULL, hi ? &hi[i] : NULL);
        return 0;
}

static bool camera_ok(const rsd_noise_camera *cam) {
        return cam && cam->fx > 0 && cam->baseline_m > 0 && cam->depth_scale > 0 &&
               isfinite(cam->fx) && isfinite(cam->baseline_m);
}

/* Runs the effects on one pixel of depth z; false when z has no prediction. */
static bool predict_z(const rsd_noise_model *m, const rsd_noise_camera *cam,
                      const rsd_pixel_features *f, double z, int only, rsd_pixel_pred *out) {
        rsd_pixel_pred_init(out);
        if (!(z > 0) || !isfinite(z))
                return false;
        rsd_effect_ctx c = { .cam = cam, .f = f, .z = z, .fB = cam->fx * cam->baseline_m };
        c.d = c.fB / z;
        for (int i = 0; i < m->n_effects; i++)
                if (only < 0 || only == i)
                        m->effects[i]->predict(&c, m->values + m->offset[i], out);
        rsd_pixel_pred_finish(out, &c);
        return true;
}

int rsd_noise_model_predict(const rsd_noise_model *m, const rsd_noise_camera *cam,
                            const rsd_pixel_features *f, int only_effect, rsd_pixel_pred *ret) {
        if (!m || !f || !ret || !camera_ok(cam) || only_effect >= m->n_effects || only_effect < -1)
                return -EINVAL;
        rsd_pixel_pred p;
        if (!predict_z(m, cam, f, f->z, only_effect, &p))
                return -EINVAL;
        *ret = p;
        return 0;
}

/* One pixel's draw parameters, in float: the draw itself runs in double. */
typedef struct plan_px {
        float p;        /* dropout probability; >= 1: always 0, nothing drawn */
        float d;        /* disparity of the main surface with the bias, px */
        float sd;       /* Gaussian disparity std, px */
        float grid;     /* disparity grid, px; 0 = continuous */
} plan_px;

typedef struct plan_mix {
        uint32_t index; /* pixel */
        float w_alt, w_fly;
        float d_alt;    /* the other surface's disparity with the bias, px */
} plan_mix;

struct rsd_noise_plan {
        int width, height;
        double fB, scale;
        double fB_units;        /* fB / scale: depth units times disparity */
        plan_px *px;
        plan_mix *mix;  /* sorted by pixel */
        size_t n_mix;
        uint32_t *row_mix; /* first mixture entry of each row, height + 1 of them */
};

void rsd_noise_plan_free(rsd_noise_plan *p) {
        if (!p)
                return;
        free(p->px);
        free(p->mix);
        free(p->row_mix);
        free(p);
}

size_t rsd_noise_plan_bytes(const rsd_noise_plan *p) {
        size_t n = (size_t)p->width * (size_t)p->height;
        return sizeof(*p) + n * sizeof(plan_px) + p->n_mix * sizeof(plan_mix) +
               ((size_t)p->height + 1) * sizeof(uint32_t);
}

int rsd_noise_plan_new(const rsd_noise_model *m, const rsd_noise_camera *cam, const float *clean,
                       const rsd_pixel_features *feat, rsd_noise_plan **ret) {
        if (!m || !camera_ok(cam) || !clean || !feat || !ret || cam->width <= 0 || cam->height <= 0)
                return -EINVAL;
        size_t n = (size_t)cam->width * (size_t)cam->height;
        if (n > UINT32_MAX)
                return -EINVAL;
        rsd_noise_plan *p = calloc(1, sizeof(*p));
        if (!p)
                return -ENOMEM;
        p->width = cam->width;
        p->height = cam->height;
        p->fB = cam->fx * cam->baseline_m;
        p->scale = cam->depth_scale;
        p->fB_units = p->fB / p->scale;
        size_t cap = 0;
        p->px = malloc(n * sizeof(*p->px));
        p->row_mix = malloc(((size_t)cam->height + 1) * sizeof(*p->row_mix));
        if (!p->px || !p->row_mix)
                goto oom;
        for (size_t i = 0; i < n; i++) {
                if (i % (size_t)cam->width == 0)
                        p->row_mix[i / (size_t)cam->width] = (uint32_t)p->n_mix;
                plan_px *q = &p->px[i];
                rsd_pixel_pred pr;
                double z = clean[i];
                if (!predict_z(m, cam, &feat[i], z, -1, &pr) || !(pr.p < 1)) {
                        *q = (plan_px){.p = 1};
                        continue;
                }
                double d = p->fB / z;
                *q = (plan_px){.p = (float)pr.p, .d = (float)(d + pr.bias_d),
                               .sd = pr.var_d > 0 ? (float)sqrt(pr.var_d) : 0, .grid = (float)pr.disp_grid};
                if (pr.w_alt > 0 || pr.w_fly > 0) {
                        if (p->n_mix == cap) {
                                size_t c2 = cap ? 2 * cap : 1024;
                                plan_mix *mx = realloc(p->mix, c2 * sizeof(*mx));
                                if (!mx)
                                        goto oom;
                                p->mix = mx;
                                cap = c2;
                        }
                        p->mix[p->n_mix++] = (plan_mix){.index = (uint32_t)i, .w_alt = (float)pr.w_alt,
                                                        .w_fly = (float)pr.w_fly,
                                                        .d_alt = (float)(pr.d_alt + pr.bias_d)};
                }
        }
        p->row_mix[cam->height] = (uint32_t)p->n_mix;
        *ret = p;
        return 0;
oom:
        rsd_noise_plan_free(p);
        return -ENOMEM;
}

/* One return of one pixel in depth units; 0 is a dropout. The pixel's stream is keyed by
 * (seed, pixel). Its first draw is the seed's hash itself and serves twice: 24 bits for the
 * dropout, 40 for the ziggurat's normal; the mixture and the ziggurat's rare rejections
 * take further draws. */
static inline uint16_t plan_draw(const rsd_noise_plan *p, const plan_px *q, const plan_mix *mx,
                                 uint64_t key, size_t i) {
        uint64_t u0 = rsd_hash64(key + i);
        if ((double)(u0 >> 40) * 0x1.0p-24 < q->p)
                return 0;
        rsd_splitmix rng = {u0};
        double D = q->d;
        if (mx) {
                double x = rsd_splitmix_uniform(&rng);
                if (x < mx->w_alt)
                        D = mx->d_alt;
                else if (x < (double)mx->w_alt + mx->w_fly)
                        D = q->d + ((double)mx->d_alt - q->d) * rsd_splitmix_uniform(&rng);
        }
        if (q->sd > 0)
                D += q->sd * rsd_gauss_from(u0 & ((UINT64_C(1) << 40) - 1), &rng);
        if (q->grid > 0)
                D = rint(D / q->grid) * q->grid;
        if (!(D > 0))
                return 0;
        double v = rint(p->fB_units / D);
        return v >= 1 && v <= 65535 ? (uint16_t)v : 0;
}

/* Rows [row0, row1) of the frame; per pixel, emit(index, depth units). */
#define PLAN_SAMPLE_ROWS(p, seed, row0, row1, EMIT)                                                   \
        do {                                                                                         \
                uint64_t key_ = rsd_hash64((seed) ^ 0x6e6f697365ULL); /* "noise" */                  \
                const plan_mix *mx_ = (p)->mix + (p)->row_mix[row0], *end_ = (p)->mix + (p)->row_mix[row1]; \
                size_t last_ = (size_t)(row1) * (size_t)(p)->width;                                  \
                for (size_t i_ = (size_t)(row0) * (size_t)(p)->width; i_ < last_; i_++) {            \
                        const plan_px *q_ = &(p)->px[i_];                                            \
                        uint16_t v_ = 0;                                                             \
                        if (q_->p < 1) {                                                             \
                                const plan_mix *m_ = mx_ < end_ && mx_->index == i_ ? mx_++ : NULL;  \
                                v_ = plan_draw(p, q_, m_, key_, i_);                                 \
                        }                                                                            \
                        EMIT(i_, v_);                                                                \
                }                                                                                    \
        } while (0)

int rsd_noise_plan_sample(const rsd_noise_plan *p, uint64_t seed, int row0, int row1, uint16_t *out) {
        if (!p || !out || row0 < 0 || row1 > p->height || row0 > row1)
                return -EINVAL;
#define EMIT_Z16(i, v) (out[i] = (v))
        PLAN_SAMPLE_ROWS(p, seed, row0, row1, EMIT_Z16);
#undef EMIT_Z16
        return 0;
}

int rsd_noise_plan_sample_metres(const rsd_noise_plan *p, uint64_t seed, int row0, int row1, float *depth,
                                 uint8_t *valid) {
        if (!p || !depth || !valid || row0 < 0 || row1 > p->height || row0 > row1)
                return -EINVAL;
        float scale = (float)p->scale;
#define EMIT_M(i, v) (depth[i] = (float)(v) * scale, valid[i] = (v) != 0)
        PLAN_SAMPLE_ROWS(p, seed, row0, row1, EMIT_M);
#undef EMIT_M
        return 0;
}

int rsd_noise_model_sample(const rsd_noise_model *m, const rsd_noise_camera *cam,
                           const float *clean, const rsd_pixel_features *feat, uint64_t seed,
                           uint16_t *out) {
        if (!out)
                return -EINVAL;
        rsd_noise_plan *p = NULL;
        int r = rsd_noise_plan_new(m, cam, clean, feat, &p);
        if (r == 0)
                r = rsd_noise_plan_sample(p, seed, 0, p->height, out);
        rsd_noise_plan_free(p);
        return r;
}
