/* Held-out scores of a depth-noise generator against measured frames. See compare.h. */
#include "daemon/noise/compare.h"

#include "daemon/noise/excess.h"

#include <errno.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#define PIX_MAX ((int64_t)8192 * 8192)

void rsd_cmp_params_init(rsd_cmp_params *p) {
        *p = (rsd_cmp_params){ .space = RSD_CMP_SPACE_DEPTH, .fB = 0, .calib_bins = 10,
                               .min_valid = 20, .p_clip = 1e-4, .sigma_floor_m = 1e-6 };
}

int rsd_cmp_params_check(const rsd_cmp_params *p) {
        if (!p || (p->space != RSD_CMP_SPACE_DEPTH && p->space != RSD_CMP_SPACE_DISPARITY))
                return -EINVAL;
        if (p->space == RSD_CMP_SPACE_DISPARITY && !(p->fB > 0 && isfinite(p->fB)))
                return -EINVAL;
        if (p->calib_bins < 2 || p->calib_bins > 100 || p->min_valid < 2)
                return -EINVAL;
        if (!(p->p_clip > 0 && p->p_clip < 0.5) || !(p->sigma_floor_m > 0) || !isfinite(p->sigma_floor_m))
                return -EINVAL;
        return 0;
}

static bool size_ok(int w, int h) {
        return w > 0 && h > 0 && (int64_t)w * h <= PIX_MAX;
}

/* ---- closed forms ---- */

static double norm_cdf(double z) {
        return 0.5 * erfc(-z / M_SQRT2);
}

double rsd_crps_gaussian(double mu, double sigma, double y) {
        if (!(sigma > 0))
                return fabs(y - mu);
        double z = (y - mu) / sigma;
        double pdf = exp(-0.5 * z * z) / sqrt(2 * M_PI);
        return sigma * (z * (2 * norm_cdf(z) - 1) + 2 * pdf - 1 / sqrt(M_PI));
}

static int cmp_float(const void *a, const void *b) {
        float x = *(const float *)a, y = *(const float *)b;
        return (x > y) - (x < y);
}

/* Σ_j (2j − m + 1) x_(j) / (m(m−1)) over sorted x: ½ of the fair E|X − X'|. */
static double half_spread_sorted(const float *x, int m) {
        if (m < 2)
                return 0;
        double s = 0;
        for (int j = 0; j < m; j++)
                s += (2.0 * j - m + 1) * x[j];
        return s / ((double)m * (m - 1));
}

double rsd_crps_ensemble(const float *x, int m, double y) {
        if (!x || m < 1)
                return NAN;
        float *t = malloc((size_t)m * sizeof(float));
        if (!t)
                return NAN;
        memcpy(t, x, (size_t)m * sizeof(float));
        qsort(t, (size_t)m, sizeof(float), cmp_float);
        double e = 0;
        for (int j = 0; j < m; j++)
                e += fabs(t[j] - y);
        double r = e / m - half_spread_sorted(t, m);
        free(t);
        return r;
}

double rsd_gauss_nll(double x, double mu, double sigma, double u) {
        if (u <= 0) {
                double z = (x - mu) / sigma;
                return 0.5 * z * z + log(sigma) + 0.5 * log(2 * M_PI);
        }
        double a = (x - 0.5 * u - mu) / sigma, b = (x + 0.5 * u - mu) / sigma;
        /* Mass of [a, b] from the tail that keeps precision. */
        double mass = a > 0 ? 0.5 * (erfc(a / M_SQRT2) - erfc(b / M_SQRT2))
                            : 0.5 * (erfc(-b / M_SQRT2) - erfc(-a / M_SQRT2));
        if (!(mass > 1e-300))
                mass = 1e-300;
        return -log(mass / u);
}

/* ---- prediction ---- */

int rsd_cmp_pred_init(rsd_cmp_pred *pr, int width, int height) {
        if (!pr || !size_ok(width, height))
                return -EINVAL;
        size_t n = (size_t)width * height;
        rsd_cmp_pred t = { .width = width, .height = height };
        t.p = malloc(n * sizeof(float));
        t.mean_m = malloc(n * sizeof(float));
        t.sigma_m = malloc(n * sizeof(float));
        t.q = malloc(n * sizeof(float));
        t.v_in = malloc(n * sizeof(float));
        if (!t.p || !t.mean_m || !t.sigma_m || !t.q || !t.v_in) {
                rsd_cmp_pred_done(&t);
                return -ENOMEM;
        }
        for (size_t i = 0; i < n; i++)
                t.p[i] = t.mean_m[i] = t.sigma_m[i] = t.q[i] = t.v_in[i] = NAN;
        *pr = t;
        return 0;
}

void rsd_cmp_pred_done(rsd_cmp_pred *pr) {
        if (!pr)
                return;
        free(pr->p);
        free(pr->mean_m);
        free(pr->sigma_m);
        free(pr->q);
        free(pr->v_in);
        *pr = (rsd_cmp_pred){ 0 };
}

int rsd_cmp_pred_set_band(rsd_cmp_pred *pr, size_t i, double q, double v_in) {
        if (!pr || !pr->q || i >= (size_t)pr->width * pr->height || !(q >= 0 && q <= 1) || !(v_in >= 0))
                return -EINVAL;
        pr->q[i] = (float)q;
        pr->v_in[i] = (float)v_in;
        return 0;
}

int rsd_cmp_pred_band_from_samples(const rsd_cmp_samples *s, const float *ref_m, double fB, double band_px,
                                   double quant_m, rsd_cmp_pred *pr) {
        if (!s || !s->v || s->m < 1 || !ref_m || !pr || !pr->q || pr->width != s->width ||
            pr->height != s->height || !(fB > 0) || !(band_px > 0) || !(quant_m >= 0))
                return -EINVAL;
        bool disp = s->finished && s->space == RSD_CMP_SPACE_DISPARITY;
        size_t n = (size_t)s->width * s->height;
        for (size_t i = 0; i < n; i++) {
                if (!(ref_m[i] > 0) || !isfinite(ref_m[i]))
                        continue;
                const float *x = s->v + i * s->cap;
                double rd = fB / ref_m[i], nv = 0, no = 0, ni = 0, mean = 0, m2 = 0;
                for (int j = 0; j < s->m; j++) {
                        if (!(x[j] > 0))
                                continue;
                        double z = disp ? fB / x[j] : x[j];
                        nv++;
                        if (rsd_band_outside(rd, fB, band_px, z)) {
                                no++;
                                continue;
                        }
                        ni++;
                        double d = z - mean;
                        mean += d / ni;
                        m2 += d * (z - mean);
                }
                if (nv < 1)
                        continue;
                /* Krichevsky–Trofimov: a handful of samples never says "impossible" */
                pr->q[i] = (float)((no + 0.5) / (nv + 1));
                double var = ni >= 2 ? m2 / (ni - 1) - quant_m * quant_m / 12 : NAN;
                if (isfinite(var))
                        pr->v_in[i] = (float)(var > 0 ? var : 0);
                else if (isfinite(pr->sigma_m[i]))
                        pr->v_in[i] = pr->sigma_m[i] * pr->sigma_m[i];
        }
        return 0;
}

int rsd_cmp_pred_set_pixel(rsd_cmp_pred *pr, size_t i, const rsd_pixel_pred *pp) {
        if (!pr || !pr->p || !pp || i >= (size_t)pr->width * pr->height)
                return -EINVAL;
        pr->p[i] = (float)pp->p;
        pr->mean_m[i] = (float)pp->mean_z;
        pr->sigma_m[i] = (float)pp->std_z;
        return 0;
}

/* ---- samples ---- */

int rsd_cmp_samples_init(rsd_cmp_samples *s, int width, int height, int max_frames) {
        if (!s || !size_ok(width, height) || max_frames < 1 || max_frames > 1 << 16)
                return -EINVAL;
        size_t n = (size_t)width * height;
        rsd_cmp_samples t = { .width = width, .height = height, .cap = max_frames };
        t.v = malloc(n * (size_t)max_frames * sizeof(float));
        if (!t.v)
                return -ENOMEM;
        *s = t;
        return 0;
}

void rsd_cmp_samples_done(rsd_cmp_samples *s) {
        if (!s)
                return;
        free(s->v);
        free(s->cum);
        free(s->half_spread);
        *s = (rsd_cmp_samples){ 0 };
}

static int samples_check_add(const rsd_cmp_samples *s, const void *frame) {
        if (!s || !s->v || !frame)
                return -EINVAL;
        if (s->finished)
                return -EBUSY;
        if (s->m >= s->cap)
                return -ENOSPC;
        return 0;
}

int rsd_cmp_samples_add_z16(rsd_cmp_samples *s, const uint16_t *z16, double depth_scale) {
        int r = samples_check_add(s, z16);
        if (r < 0)
                return r;
        if (!(depth_scale > 0) || !isfinite(depth_scale))
                return -EINVAL;
        size_t n = (size_t)s->width * s->height;
        for (size_t i = 0; i < n; i++)
                s->v[i * s->cap + s->m] = (float)(z16[i] * depth_scale);
        s->m++;
        return 0;
}

int rsd_cmp_samples_add_m(rsd_cmp_samples *s, const float *depth_m) {
        int r = samples_check_add(s, depth_m);
        if (r < 0)
                return r;
        size_t n = (size_t)s->width * s->height;
        for (size_t i = 0; i < n; i++) {
                float x = depth_m[i];
                s->v[i * s->cap + s->m] = (x > 0 && isfinite(x)) ? x : 0.0f;
        }
        s->m++;
        return 0;
}

int rsd_cmp_samples_finish(rsd_cmp_samples *s, const rsd_cmp_params *p) {
        rsd_cmp_params def;
        if (!p) {
                rsd_cmp_params_init(&def);
                p = &def;
        }
        if (!s || !s->v || s->finished || s->m < 1 || rsd_cmp_params_check(p) < 0)
                return -EINVAL;
        size_t n = (size_t)s->width * s->height, m = (size_t)s->m;
        double *cum = malloc(n * (m + 1) * sizeof(double));
        double *hs = malloc(n * sizeof(double));
        if (!cum || !hs) {
                free(cum);
                free(hs);
                return -ENOMEM;
        }
        for (size_t i = 0; i < n; i++) {
                float *x = s->v + i * s->cap;
                if (p->space == RSD_CMP_SPACE_DISPARITY)
                        for (size_t j = 0; j < m; j++)
                                x[j] = x[j] > 0 ? (float)(p->fB / x[j]) : 0.0f;
                qsort(x, m, sizeof(float), cmp_float);
                double *c = cum + i * (m + 1);
                c[0] = 0;
                for (size_t j = 0; j < m; j++)
                        c[j + 1] = c[j] + x[j];
                hs[i] = half_spread_sorted(x, (int)m);
        }
        s->cum = cum;
        s->half_spread = hs;
        s->space = p->space;
        s->fB = p->fB;
        s->finished = true;
        return 0;
}

int rsd_cmp_pred_from_samples(const rsd_cmp_samples *s, double quant_m, rsd_cmp_pred *ret) {
        if (!s || !s->v || s->m < 1 || !ret || !(quant_m >= 0))
                return -EINVAL;
        rsd_cmp_pred t;
        int r = rsd_cmp_pred_init(&t, s->width, s->height);
        if (r < 0)
                return r;
        bool disp = s->finished && s->space == RSD_CMP_SPACE_DISPARITY;
        size_t n = (size_t)s->width * s->height;
        for (size_t i = 0; i < n; i++) {
                const float *x = s->v + i * s->cap;
                double nv = 0, mean = 0, m2 = 0;
                for (int j = 0; j < s->m; j++) {
                        if (!(x[j] > 0))
                                continue;
                        double z = disp ? s->fB / x[j] : x[j];
                        nv++;
                        double d = z - mean;
                        mean += d / nv;
                        m2 += d * (z - mean);
                }
                t.p[i] = (float)(1.0 - nv / s->m);
                if (nv >= 1)
                        t.mean_m[i] = (float)mean;
                if (nv >= 2) {
                        double var = m2 / (nv - 1) - quant_m * quant_m / 12;
                        t.sigma_m[i] = (float)sqrt(var > 0 ? var : 0);
                }
        }
        *ret = t;
        return 0;
}

/* ---- accumulator ---- */

void rsd_cmp_acc_done(rsd_cmp_acc *a) {
        if (!a)
                return;
        rsd_cmp_pred_done(&a->pred);
        free(a->scored);
        free(a->n);
        free(a->k);
        free(a->nv);
        free(a->mean);
        free(a->m2);
        free(a->nll);
        free(a->crps);
        free(a->crps_n);
        free(a->crps_drop);
        free(a->crps_dn);
        rsd_band_acc_done(&a->band);
        *a = (rsd_cmp_acc){ 0 };
}

int rsd_cmp_acc_set_reference(rsd_cmp_acc *a, const float *ref_m, double fB, double band_px) {
        if (!a || !a->n || a->band.ref_disp)
                return -EINVAL;
        size_t n = (size_t)a->width * a->height;
        for (size_t i = 0; i < n; i++)
                if (a->n[i] > 0)
                        return -EINVAL; /* before the first frame */
        return rsd_band_acc_init(&a->band, n, ref_m, fB, band_px);
}

int rsd_cmp_acc_init(rsd_cmp_acc *a, const rsd_cmp_pred *pred, const rsd_cmp_samples *samples,
                     const uint8_t *mask, const rsd_cmp_params *p) {
        rsd_cmp_params def;
        if (!p) {
                rsd_cmp_params_init(&def);
                p = &def;
        }
        if (!a || (!pred && !samples) || rsd_cmp_params_check(p) < 0)
                return -EINVAL;
        if (pred && (!pred->p || !pred->mean_m || !pred->sigma_m || !size_ok(pred->width, pred->height)))
                return -EINVAL;
        if (samples) {
                if (!samples->finished || samples->space != p->space ||
                    (p->space == RSD_CMP_SPACE_DISPARITY && samples->fB != p->fB))
                        return -EINVAL;
                if (pred && (pred->width != samples->width || pred->height != samples->height))
                        return -EINVAL;
        }
        int w = pred ? pred->width : samples->width, h = pred ? pred->height : samples->height;
        size_t n = (size_t)w * h;
        rsd_cmp_acc t = { .width = w, .height = h, .params = *p, .samples = samples };
        int r;
        if (pred) {
                r = rsd_cmp_pred_init(&t.pred, w, h);
                if (r < 0)
                        return r;
                memcpy(t.pred.p, pred->p, n * sizeof(float));
                memcpy(t.pred.mean_m, pred->mean_m, n * sizeof(float));
                memcpy(t.pred.sigma_m, pred->sigma_m, n * sizeof(float));
                if (pred->q && pred->v_in) {
                        memcpy(t.pred.q, pred->q, n * sizeof(float));
                        memcpy(t.pred.v_in, pred->v_in, n * sizeof(float));
                }
        } else {
                r = rsd_cmp_pred_from_samples(samples, 0, &t.pred);
                if (r < 0)
                        return r;
        }
        t.scored = malloc(n);
        t.n = calloc(n, sizeof(double));
        t.k = calloc(n, sizeof(double));
        t.nv = calloc(n, sizeof(double));
        t.mean = calloc(n, sizeof(double));
        t.m2 = calloc(n, sizeof(double));
        t.nll = calloc(n, sizeof(double));
        t.crps = calloc(n, sizeof(double));
        t.crps_n = calloc(n, sizeof(double));
        t.crps_drop = calloc(n, sizeof(double));
        t.crps_dn = calloc(n, sizeof(double));
        if (!t.scored || !t.n || !t.k || !t.nv || !t.mean || !t.m2 || !t.nll || !t.crps ||
            !t.crps_n || !t.crps_drop || !t.crps_dn) {
                rsd_cmp_acc_done(&t);
                return -ENOMEM;
        }
        for (size_t i = 0; i < n; i++) {
                float pi = t.pred.p[i];
                t.scored[i] = (!mask || mask[i]) && isfinite(pi) && pi >= 0 && pi <= 1;
                /* A depth prediction needs a usable σ; otherwise the pixel has dropout only. */
                if (!(isfinite(t.pred.mean_m[i]) && isfinite(t.pred.sigma_m[i]) && t.pred.sigma_m[i] >= 0))
                        t.pred.mean_m[i] = t.pred.sigma_m[i] = NAN;
                else if (t.pred.sigma_m[i] < p->sigma_floor_m)
                        t.pred.sigma_m[i] = (float)p->sigma_floor_m;
        }
        *a = t;
        return 0;
}

/* One measured value x (metres; <= 0 = dropout) at pixel i; u its rounding step. */
static void acc_value(rsd_cmp_acc *a, size_t i, double x, double u) {
        a->n[i] += 1;
        bool drop = !(x > 0);
        if (drop) {
                a->k[i] += 1;
        } else {
                double nv = a->nv[i] + 1, d = x - a->mean[i];
                a->nv[i] = nv;
                a->mean[i] += d / nv;
                a->m2[i] += d * (x - a->mean[i]);
                float mu = a->pred.mean_m[i];
                if (isfinite(mu))
                        a->nll[i] += rsd_gauss_nll(x, mu, a->pred.sigma_m[i], u);
                if (a->band.ref_disp)
                        rsd_band_acc_add(&a->band, i, x);
        }
        const rsd_cmp_samples *s = a->samples;
        if (s) {
                double y = drop ? 0 : a->params.space == RSD_CMP_SPACE_DISPARITY ? a->params.fB / x : x;
                const float *v = s->v + i * s->cap;
                int m = s->m, lo = 0, hi = m;
                while (lo < hi) {       /* c = #{v <= y} */
                        int mid = (lo + hi) / 2;
                        if (v[mid] <= y)
                                lo = mid + 1;
                        else
                                hi = mid;
                }
                const double *c = s->cum + i * (size_t)(m + 1);
                double below = y * lo - c[lo], above = (c[m] - c[lo]) - y * (m - lo);
                double crps = (below + above) / m - s->half_spread[i];
                a->crps[i] += crps;
                a->crps_n[i] += 1;
                if (drop) {
                        a->crps_drop[i] += crps;
                        a->crps_dn[i] += 1;
                }
        }
}

int rsd_cmp_acc_add_z16(rsd_cmp_acc *a, const uint16_t *z16, double depth_scale) {
        if (!a || !a->n || !z16 || !(depth_scale > 0) || !isfinite(depth_scale))
                return -EINVAL;
        if (depth_scale > a->quant_m)
                a->quant_m = depth_scale;
        size_t n = (size_t)a->width * a->height;
        for (size_t i = 0; i < n; i++)
                if (a->scored[i])
                        acc_value(a, i, z16[i] * depth_scale, depth_scale);
        return 0;
}

int rsd_cmp_acc_add_m(rsd_cmp_acc *a, const float *depth_m, double quant_m) {
        if (!a || !a->n || !depth_m || !(quant_m >= 0) || !isfinite(quant_m))
                return -EINVAL;
        if (quant_m > a->quant_m)
                a->quant_m = quant_m;
        size_t n = (size_t)a->width * a->height;
        for (size_t i = 0; i < n; i++)
                if (a->scored[i]) {
                        float x = depth_m[i];
                        acc_value(a, i, isfinite(x) ? x : 0, quant_m);
                }
        return 0;
}

int rsd_cmp_acc_add_stats(rsd_cmp_acc *a, const rsd_stats_acc *st) {
        if (!a || !a->n || !st || !st->n_valid || st->width != a->width || st->height != a->height)
                return -EINVAL;
        size_t n = (size_t)a->width * a->height;
        double nf = st->n_frames;
        if (st->depth_scale > a->quant_m)       /* the moments are of Z16 values */
                a->quant_m = st->depth_scale;
        for (size_t i = 0; i < n; i++) {
                if (!a->scored[i])
                        continue;
                double nb = st->n_valid[i], na = a->nv[i], nn = na + nb;
                a->n[i] += nf;
                a->k[i] += nf - nb;
                if (nb <= 0)
                        continue;
                double mb = st->mean[i], m2b = st->m2[i];
                float mu = a->pred.mean_m[i];
                if (isfinite(mu)) {
                        double sg = a->pred.sigma_m[i], dm = mb - mu;
                        a->nll[i] += (m2b + nb * dm * dm) / (2 * sg * sg) +
                                     nb * (log(sg) + 0.5 * log(2 * M_PI));
                }
                double d = mb - a->mean[i];
                a->mean[i] += d * nb / nn;
                a->m2[i] += m2b + d * d * na * nb / nn;
                a->nv[i] = nn;
        }
        return 0;
}

/* ---- finish ---- */

typedef struct pix {
        double n, k, p, ll, br, nv, m2, nvp, sig_e2, zs, zs2, nll, nllx, lsr, crps, crps_n, crps_drop, crps_dn;
        double ex_drop, ex_noise, ex_static;    /* excess.h parts, nats */
} pix;

typedef struct bin_acc {
        int64_t pixels;
        double n, k, np, nv, m2, nv1, nvsig2, nvp, zs, zs2, lsr, lsr_n, ll, nll, nllx, crps, crps_n;
        double ex_drop, ex_noise, ex_static;
} bin_acc;

static void bin_add(bin_acc *b, const pix *q) {
        b->pixels++;
        b->n += q->n;
        b->k += q->k;
        b->np += q->n * q->p;
        b->nv += q->nv;
        if (q->nv >= 2) {
                b->m2 += q->m2;
                b->nv1 += q->nv - 1;
        }
        if (q->nvp > 0) {
                b->nvp += q->nvp;
                b->nvsig2 += q->nvp * q->sig_e2;
                b->zs += q->zs;
                b->zs2 += q->zs2;
                b->nll += q->nll;
                b->nllx += q->nllx;
        }
        if (isfinite(q->lsr)) {
                b->lsr += q->lsr;
                b->lsr_n += 1;
        }
        b->ll += q->ll;
        b->ex_drop += q->ex_drop;
        b->ex_noise += q->ex_noise;
        b->ex_static += q->ex_static;
        b->crps += q->crps;
        b->crps_n += q->crps_n;
}

static double ratio(double a, double b) {
        return b > 0 ? a / b : NAN;
}

static int cmp_double(const void *a, const void *b) {
        double x = *(const double *)a, y = *(const double *)b;
        return (x > y) - (x < y);
}

static void bin_out(const bin_acc *b, const bin_acc *tot, bool have_crps, rsd_cmp_bin *o) {
        o->pixels = b->pixels;
        o->frames = b->n;
        o->valid = b->nv;
        o->obs_dropout = ratio(b->k, b->n);
        o->pred_dropout = ratio(b->np, b->n);
        o->obs_sigma_m = b->nv1 > 0 ? sqrt(b->m2 / b->nv1) : NAN;
        o->pred_sigma_m = b->nvp > 0 ? sqrt(b->nvsig2 / b->nvp) : NAN;
        o->z_mean = ratio(b->zs, b->nvp);
        double z2 = ratio(b->zs2, b->nvp) - o->z_mean * o->z_mean;
        o->z_std = b->nvp > 0 ? sqrt(z2 > 0 ? z2 : 0) : NAN;
        o->log_sigma_ratio = ratio(b->lsr, b->lsr_n);
        o->logloss = ratio(b->ll, b->n);
        o->nll = ratio(b->nll, b->nvp);
        o->crps = have_crps ? ratio(b->crps, b->crps_n) : NAN;
        o->excess = ratio(b->ex_drop + b->ex_noise, b->n);
        o->share_dropout = tot->ll != 0 ? b->ll / tot->ll : 0;
        o->share_noise = tot->nllx != 0 ? b->nllx / tot->nllx : 0;
        if (have_crps)
                o->share = tot->crps != 0 ? b->crps / tot->crps : 0;
        else
                o->share = (tot->ll + tot->nllx) != 0 ? (b->ll + b->nllx) / (tot->ll + tot->nllx) : 0;
}

static int feature_bin(const rsd_feature_info_t *fi, float v) {
        int nb = fi->n_bins;
        int b;
        if (fi->categorical) {
                double x = rint(v) - fi->lo;
                b = x < 0 ? 0 : x > nb - 1 ? nb - 1 : (int)x;
        } else {
                double x = (v - fi->lo) / (fi->hi - fi->lo) * nb;
                b = x < 0 ? 0 : x >= nb ? nb - 1 : (int)x;
        }
        return b;
}

void rsd_cmp_result_free(rsd_cmp_result *r) {
        if (!r)
                return;
        free(r->calib);
        if (r->tables)
                for (int t = 0; t < r->n_tables; t++)
                        free(r->tables[t].bins);
        free(r->tables);
        free(r->obs_dropout);
        free(r->pred_dropout);
        free(r->dropout_err);
        free(r->log_sigma_ratio);
        free(r->crps);
        *r = (rsd_cmp_result){ 0 };
}

int rsd_cmp_finish(const rsd_cmp_acc *a, const rsd_features *feat, rsd_cmp_result *ret) {
        if (!a || !a->n || !ret)
                return -EINVAL;
        if (feat && (!feat->data || feat->width != a->width || feat->height != a->height))
                return -EINVAL;
        const rsd_cmp_params *P = &a->params;
        size_t n = (size_t)a->width * a->height;
        bool have_crps = a->samples != NULL;
        int nc = P->calib_bins;
        rsd_cmp_result r = { .width = a->width, .height = a->height, .n_calib = nc };
        pix *px = malloc(n * sizeof(pix));
        double *lsr_list = malloc(n * sizeof(double));
        bin_acc *cal = calloc((size_t)nc, sizeof(bin_acc));
        r.calib = calloc((size_t)nc, sizeof(rsd_cmp_calib_bin));
        r.obs_dropout = malloc(n * sizeof(float));
        r.pred_dropout = malloc(n * sizeof(float));
        r.dropout_err = malloc(n * sizeof(float));
        r.log_sigma_ratio = malloc(n * sizeof(float));
        r.crps = malloc(n * sizeof(float));
        if (feat) {
                r.n_tables = _RSD_FEAT_MAX;
                r.tables = calloc(_RSD_FEAT_MAX, sizeof(rsd_cmp_table));
        }
        int ret_err = -ENOMEM;
        if (!px || !lsr_list || !cal || !r.calib || !r.obs_dropout || !r.pred_dropout ||
            !r.dropout_err || !r.log_sigma_ratio || !r.crps || (feat && !r.tables))
                goto fail;

        double u = a->quant_m, lp = log(P->p_clip), lq = log1p(-P->p_clip);
        bin_acc tot = { 0 };
        double brier = 0, brier_rel = 0, nll_joint = 0, crps_drop = 0, crps_dn = 0;
        size_t n_lsr = 0;
        for (size_t i = 0; i < n; i++) {
                pix *q = &px[i];
                *q = (pix){ .n = a->n[i], .lsr = NAN };
                r.obs_dropout[i] = r.pred_dropout[i] = r.dropout_err[i] = NAN;
                r.log_sigma_ratio[i] = r.crps[i] = NAN;
                if (!a->scored[i] || !(a->n[i] > 0))
                        continue;
                double p = a->pred.p[i], k = a->k[i], nf = a->n[i];
                double pc = p < P->p_clip ? P->p_clip : p > 1 - P->p_clip ? 1 - P->p_clip : p;
                q->k = k;
                q->p = p;
                q->ll = -(k * (pc == P->p_clip ? lp : log(pc)) +
                          (nf - k) * (pc == 1 - P->p_clip ? lq : log1p(-pc)));
                q->br = k * (1 - p) * (1 - p) + (nf - k) * p * p;
                q->ex_drop = rsd_excess_dropout((int)nf, (int)k, p);
                q->nv = a->nv[i];
                q->m2 = a->m2[i];
                double obs = k / nf;
                brier += q->br;
                brier_rel += nf * (p - obs) * (p - obs);
                r.obs_dropout[i] = (float)obs;
                r.pred_dropout[i] = (float)p;
                r.dropout_err[i] = (float)(obs - p);
                int cb = (int)(p * nc);
                cb = cb < 0 ? 0 : cb >= nc ? nc - 1 : cb;
                bin_add(&cal[cb], q);
                float mu = a->pred.mean_m[i];
                if (isfinite(mu) && q->nv > 0) {
                        double sg = a->pred.sigma_m[i];
                        double se2 = sg * sg + u * u / 12, dm = a->mean[i] - mu;
                        q->nvp = q->nv;
                        q->sig_e2 = se2;
                        q->zs = q->nv * dm / sqrt(se2);
                        q->zs2 = (q->m2 + q->nv * dm * dm) / se2;
                        q->nll = a->nll[i];
                        /* the fit's variance: no σ floor besides the rounding (excess.h) */
                        double v = sg * sg + u * u / 12 + 1e-18;
                        float qo = a->pred.q[i], vi = a->pred.v_in[i];
                        const rsd_band_acc *b = &a->band;
                        if (b->ref_disp && isfinite(qo) && isfinite(vi)) {
                                /* the band split of the fit's likelihood (fit.h, excess.h) */
                                q->ex_noise = rsd_excess_dropout((int)q->nv, (int)b->n_out[i], qo) +
                                              rsd_excess_noise((int)b->n_in[i], b->m2_in[i],
                                                               vi + u * u / 12 + 1e-18, u);
                        } else {
                                q->ex_noise = rsd_excess_noise((int)q->nv, q->m2, v, u);
                        }
                        q->ex_static = rsd_excess_static((int)q->nv, a->mean[i], mu, v);
                        if (q->nv >= 2) {
                                /* Excess over the pixel's own Gaussian fit (MLE variance,
                                 * floored at the rounding variance). */
                                double s2 = q->m2 / q->nv, f2 = u * u / 12, f0 = P->sigma_floor_m;
                                if (s2 < f2)
                                        s2 = f2;
                                if (s2 < f0 * f0)
                                        s2 = f0 * f0;
                                q->nllx = q->nll - q->nv * (0.5 * log(2 * M_PI * s2) + 0.5);
                        }
                        if (q->nv >= P->min_valid) {
                                double sh2 = q->m2 / (q->nv - 1);
                                q->lsr = sh2 > 0 ? 0.5 * log(sh2 / se2) : NAN;
                                if (isfinite(q->lsr)) {
                                        r.log_sigma_ratio[i] = (float)q->lsr;
                                        lsr_list[n_lsr++] = fabs(q->lsr);
                                }
                        }
                }
                nll_joint += q->ll + q->nll;
                if (have_crps && a->crps_n[i] > 0) {
                        q->crps = a->crps[i];
                        q->crps_n = a->crps_n[i];
                        q->crps_drop = a->crps_drop[i];
                        q->crps_dn = a->crps_dn[i];
                        crps_drop += q->crps_drop;
                        crps_dn += a->crps_dn[i];
                        r.crps[i] = (float)(q->crps / q->crps_n);
                }
                bin_add(&tot, q);
        }

        rsd_cmp_scores *s = &r.all;
        rsd_cmp_bin all;
        bin_out(&tot, &tot, have_crps, &all);
        s->pixels = tot.pixels;
        s->frames = tot.n;
        s->valid = tot.nvp;
        s->obs_dropout = all.obs_dropout;
        s->pred_dropout = all.pred_dropout;
        s->logloss = all.logloss;
        double rc = s->obs_dropout;
        if (isfinite(rc)) {
                double c = rc < P->p_clip ? P->p_clip : rc > 1 - P->p_clip ? 1 - P->p_clip : rc;
                s->logloss_const = -(rc * log(c) + (1 - rc) * log1p(-c));
        } else {
                s->logloss_const = NAN;
        }
        s->brier = ratio(brier, tot.n);
        s->brier_reliability = ratio(brier_rel, tot.n);
        s->brier_skill = isfinite(rc) && rc > 0 && rc < 1 ? 1 - s->brier / (rc * (1 - rc)) : NAN;
        s->ece = 0;
        for (int b = 0; b < nc; b++) {
                rsd_cmp_calib_bin *o = &r.calib[b];
                o->lo = (double)b / nc;
                o->hi = (double)(b + 1) / nc;
                o->pixels = cal[b].pixels;
                o->frames = cal[b].n;
                o->pred_mean = ratio(cal[b].np, cal[b].n);
                o->obs_rate = ratio(cal[b].k, cal[b].n);
                if (cal[b].n > 0)
                        s->ece += cal[b].n / tot.n * fabs(o->obs_rate - o->pred_mean);
        }
        if (!(tot.n > 0))
                s->ece = NAN;
        s->nll = all.nll;
        s->nll_joint = ratio(nll_joint, tot.n);
        s->z_mean = all.z_mean;
        s->z_std = all.z_std;
        s->sigma_pixels = (int64_t)n_lsr;
        if (n_lsr) {
                qsort(lsr_list, n_lsr, sizeof(double), cmp_double);
                s->median_abs_log_sigma_ratio = n_lsr % 2 ? lsr_list[n_lsr / 2]
                                                          : 0.5 * (lsr_list[n_lsr / 2 - 1] + lsr_list[n_lsr / 2]);
        } else {
                s->median_abs_log_sigma_ratio = NAN;
        }
        s->excess_dropout = ratio(tot.ex_drop, tot.n);
        s->excess_noise = ratio(tot.ex_noise, tot.n);
        s->excess_static = ratio(tot.ex_static, tot.n);
        s->excess = ratio(tot.ex_drop + tot.ex_noise, tot.n);
        s->crps_frames = tot.crps_n;
        double nd = crps_dn;
        s->crps = have_crps ? ratio(tot.crps, tot.crps_n) : NAN;
        s->crps_dropout_frames = have_crps ? ratio(crps_drop, nd) : NAN;
        s->crps_valid_frames = have_crps ? ratio(tot.crps - crps_drop, tot.crps_n - nd) : NAN;

        if (feat) {
                bin_acc *ba = NULL;
                for (int f = 0; f < _RSD_FEAT_MAX; f++) {
                        const rsd_feature_info_t *fi = rsd_feature_info((rsd_feature_id)f);
                        rsd_cmp_table *t = &r.tables[f];
                        int nb = fi->n_bins > 0 ? fi->n_bins : 1;
                        t->feature = (rsd_feature_id)f;
                        t->name = fi->name;
                        t->unit = fi->unit;
                        t->categorical = fi->categorical;
                        t->n_bins = nb;
                        t->bins = calloc((size_t)nb, sizeof(rsd_cmp_bin));
                        free(ba);
                        ba = calloc((size_t)nb + 1, sizeof(bin_acc));   /* [nb]: undefined */
                        if (!t->bins || !ba) {
                                free(ba);
                                goto fail;
                        }
                        const float *plane = rsd_features_plane(feat, (rsd_feature_id)f);
                        for (size_t i = 0; i < n; i++) {
                                if (!a->scored[i] || !(a->n[i] > 0))
                                        continue;
                                float v = plane[i];
                                bin_add(&ba[isfinite(v) ? feature_bin(fi, v) : nb], &px[i]);
                        }
                        for (int b = 0; b < nb; b++) {
                                rsd_cmp_bin *o = &t->bins[b];
                                bin_out(&ba[b], &tot, have_crps, o);
                                if (fi->categorical) {
                                        o->lo = o->hi = fi->lo + b;
                                } else {
                                        double wdt = ((double)fi->hi - fi->lo) / nb;
                                        o->lo = b == 0 ? -INFINITY : fi->lo + b * wdt;
                                        o->hi = b == nb - 1 ? INFINITY : fi->lo + (b + 1) * wdt;
                                }
                        }
                        rsd_cmp_bin und;
                        bin_out(&ba[nb], &tot, have_crps, &und);
                        t->undefined_pixels = und.pixels;
                        t->undefined_frames = und.frames;
                        t->undefined_share = und.share;
                }
                free(ba);
        }
        free(px);
        free(lsr_list);
        free(cal);
        *ret = r;
        return 0;
fail:
        free(px);
        free(lsr_list);
        free(cal);
        rsd_cmp_result_free(&r);
        return ret_err;
}

/* ---- colour ---- */

int rsd_cmp_colorize(const float *v, size_t n, double scale, uint8_t *rgb) {
        if (!v || !rgb || !(scale > 0) || !isfinite(scale))
                return -EINVAL;
        /* ColorBrewer RdBu anchors at t = −1, −0.5, 0, 0.5, 1. */
        static const double A[5][3] = { { 33, 102, 172 }, { 146, 197, 222 }, { 247, 247, 247 },
                                        { 244, 165, 130 }, { 178, 24, 43 } };
        for (size_t i = 0; i < n; i++) {
                uint8_t *o = rgb + 3 * i;
                if (!isfinite(v[i])) {
                        o[0] = o[1] = o[2] = 128;
                        continue;
                }
                double t = v[i] / scale;
                t = t < -1 ? -1 : t > 1 ? 1 : t;
                double x = (t + 1) * 2; /* 0..4 */
                int j = x >= 4 ? 3 : (int)x;
                double f = x - j;
                for (int c = 0; c < 3; c++)
                        o[c] = (uint8_t)lrint(A[j][c] + f * (A[j + 1][c] - A[j][c]));
        }
        return 0;
}
