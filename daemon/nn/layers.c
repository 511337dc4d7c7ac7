/* Batch norm, activations, concat, reparameterisation, losses, Adam. */
/* As conv.c: vectorised loops (sums in 8 lanes, so that they may be), AVX2 clones of the hot
 * ones. */
#pragma GCC optimize("O3")
#include <math.h>
#include <string.h>

#include "daemon/nn/layers.h"
#include "daemon/nn/nn.h"

/* Elementwise work is split in chunks this large for the pool; smaller arrays run inline. */
#define CHUNK ((size_t)1 << 16)

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define CLONES __attribute__((target_clones("avx2", "default")))
#else
#define CLONES
#endif

#define LANES 8

static inline double lanes_sum(const float *l) {
        return (double)((l[0] + l[4]) + (l[1] + l[5])) + (double)((l[2] + l[6]) + (l[3] + l[7]));
}

/* ---- batch normalisation, one pool item per channel ---- */

typedef struct bn_job {
        int n, c;
        size_t hw;
        const float *x, *gamma, *beta, *rm_in, *rv_in;
        float eps, momentum, leak;
        bool fuse_lrelu;
        float *rm, *rv, *mean, *invstd, *y, *dy, *dgamma, *dbeta;
        const float *dy_in;
        float *dx;
} bn_job;

static inline const float *plane(const float *p, int c, size_t hw, int i, int ch) {
        return p + ((size_t)i * c + ch) * hw;
}

CLONES static void bn_train_item(void *ctx, int ch) {
        const bn_job *j = ctx;
        size_t hw = j->hw, n8 = hw & ~(size_t)(LANES - 1);
        double s = 0;
        for (int i = 0; i < j->n; i++) {
                const float *x = plane(j->x, j->c, hw, i, ch);
                float l[LANES] = { 0 };
                for (size_t p = 0; p < n8; p += LANES)
                        for (int q = 0; q < LANES; q++)
                                l[q] += x[p + q];
                for (size_t p = n8; p < hw; p++)
                        l[0] += x[p];
                s += lanes_sum(l);
        }
        double cnt = (double)j->n * hw, mean = s / cnt, ss = 0;
        float m = (float)mean;
        for (int i = 0; i < j->n; i++) {
                const float *x = plane(j->x, j->c, hw, i, ch);
                float l[LANES] = { 0 };
                for (size_t p = 0; p < n8; p += LANES)
                        for (int q = 0; q < LANES; q++) {
                                float d = x[p + q] - m;
                                l[q] += d * d;
                        }
                for (size_t p = n8; p < hw; p++) {
                        float d = x[p] - m;
                        l[0] += d * d;
                }
                ss += lanes_sum(l);
        }
        double var = ss / cnt;
        float inv = (float)(1.0 / sqrt(var + j->eps));
        j->mean[ch] = (float)mean;
        j->invstd[ch] = inv;
        if (j->rm) {
                double unbiased = cnt > 1 ? ss / (cnt - 1) : var;
                j->rm[ch] = (float)((1 - j->momentum) * j->rm[ch] + j->momentum * mean);
                j->rv[ch] = (float)((1 - j->momentum) * j->rv[ch] + j->momentum * unbiased);
        }
        /* y = a·x + b with a = γ·invstd, b = β − mean·a. */
        float a = j->gamma[ch] * inv, b = j->beta[ch] - (float)mean * a, leak = j->leak;
        for (int i = 0; i < j->n; i++) {
                const float *x = plane(j->x, j->c, hw, i, ch);
                float *y = j->y + ((size_t)i * j->c + ch) * hw;
                if (j->fuse_lrelu)
                        for (size_t p = 0; p < hw; p++) {
                                float v = a * x[p] + b;
                                y[p] = v > 0 ? v : leak * v;
                        }
                else
                        for (size_t p = 0; p < hw; p++)
                                y[p] = a * x[p] + b;
        }
}

CLONES static void bn_infer_item(void *ctx, int ch) {
        const bn_job *j = ctx;
        float inv = (float)(1.0 / sqrt((double)j->rv_in[ch] + j->eps));
        float a = j->gamma[ch] * inv, b = j->beta[ch] - j->rm_in[ch] * a, leak = j->leak;
        for (int i = 0; i < j->n; i++) {
                const float *x = plane(j->x, j->c, j->hw, i, ch);
                float *y = j->y + ((size_t)i * j->c + ch) * j->hw;
                if (j->fuse_lrelu)
                        for (size_t p = 0; p < j->hw; p++) {
                                float v = a * x[p] + b;
                                y[p] = v > 0 ? v : leak * v;
                        }
                else
                        for (size_t p = 0; p < j->hw; p++)
                                y[p] = a * x[p] + b;
        }
}

/* dx = invstd·(dy' − mean(dy') − x̂·mean(dy'·x̂))·γ, with dy' the gradient at the BN output
 * (through the leaky ReLU when fused). */
CLONES static void bn_backward_item(void *ctx, int ch) {
        const bn_job *j = ctx;
        size_t hw = j->hw, n8 = hw & ~(size_t)(LANES - 1);
        float mean = j->mean[ch], inv = j->invstd[ch], g = j->gamma[ch];
        float a = g * inv, b = j->fuse_lrelu ? j->beta[ch] - mean * a : 0;
        /* Without the fusion the slope is 1 on both sides. */
        float leak = j->fuse_lrelu ? j->leak : 1.0f;
        double sdy = 0, sdyx = 0;
        for (int i = 0; i < j->n; i++) {
                const float *x = plane(j->x, j->c, hw, i, ch);
                const float *dy = plane(j->dy_in, j->c, hw, i, ch);
                float l1[LANES] = { 0 }, l2[LANES] = { 0 };
                for (size_t p = 0; p < n8; p += LANES)
                        for (int q = 0; q < LANES; q++) {
                                float xv = x[p + q], d = a * xv + b > 0 ? dy[p + q] : leak * dy[p + q];
                                l1[q] += d;
                                l2[q] += d * (xv - mean);
                        }
                for (size_t p = n8; p < hw; p++) {
                        float d = a * x[p] + b > 0 ? dy[p] : leak * dy[p];
                        l1[0] += d;
                        l2[0] += d * (x[p] - mean);
                }
                sdy += lanes_sum(l1);
                sdyx += lanes_sum(l2);
        }
        double cnt = (double)j->n * hw;
        j->dbeta[ch] += (float)sdy;
        j->dgamma[ch] += (float)(sdyx * inv);
        /* dx = a·(d − mdy − (x − mean)·inv²·mdyx) */
        float mdy = (float)(sdy / cnt), k2 = (float)(sdyx / cnt) * inv * inv;
        for (int i = 0; i < j->n; i++) {
                const float *x = plane(j->x, j->c, hw, i, ch);
                const float *dy = plane(j->dy_in, j->c, hw, i, ch);
                float *dx = j->dx + ((size_t)i * j->c + ch) * hw;
                for (size_t p = 0; p < hw; p++) {
                        float xv = x[p], d = a * xv + b > 0 ? dy[p] : leak * dy[p];
                        dx[p] = a * (d - mdy - (xv - mean) * k2);
                }
        }
}

void rsd_bn_forward_train(int n, int c, size_t hw, const float *x, const float *gamma, const float *beta,
                          float eps, float momentum, float *running_mean, float *running_var, float *mean,
                          float *invstd, float *y) {
        bn_job j = { .n = n, .c = c, .hw = hw, .x = x, .gamma = gamma, .beta = beta, .eps = eps,
                     .momentum = momentum, .rm = running_mean, .rv = running_var, .mean = mean,
                     .invstd = invstd, .y = y };
        rsd_nn_parallel_for(c, bn_train_item, &j);
}

void rsd_bn_forward_infer(int n, int c, size_t hw, const float *x, const float *gamma, const float *beta,
                          const float *running_mean, const float *running_var, float eps, float *y) {
        bn_job j = { .n = n, .c = c, .hw = hw, .x = x, .gamma = gamma, .beta = beta, .eps = eps,
                     .rm_in = running_mean, .rv_in = running_var, .y = y };
        rsd_nn_parallel_for(c, bn_infer_item, &j);
}

void rsd_bn_backward(int n, int c, size_t hw, const float *x, const float *mean, const float *invstd,
                     const float *gamma, const float *dy, float *dx, float *dgamma, float *dbeta) {
        bn_job j = { .n = n, .c = c, .hw = hw, .x = x, .gamma = gamma, .mean = (float *)mean,
                     .invstd = (float *)invstd, .dy_in = dy, .dx = dx, .dgamma = dgamma, .dbeta = dbeta };
        rsd_nn_parallel_for(c, bn_backward_item, &j);
}

void rsd_bn_lrelu_forward_train(int n, int c, size_t hw, const float *x, const float *gamma, const float *beta,
                                float eps, float momentum, float leak, float *running_mean, float *running_var,
                                float *mean, float *invstd, float *y) {
        bn_job j = { .n = n, .c = c, .hw = hw, .x = x, .gamma = gamma, .beta = beta, .eps = eps,
                     .momentum = momentum, .leak = leak, .fuse_lrelu = true, .rm = running_mean,
                     .rv = running_var, .mean = mean, .invstd = invstd, .y = y };
        rsd_nn_parallel_for(c, bn_train_item, &j);
}

void rsd_bn_lrelu_forward_infer(int n, int c, size_t hw, const float *x, const float *gamma, const float *beta,
                                const float *running_mean, const float *running_var, float eps, float leak, float *y) {
        bn_job j = { .n = n, .c = c, .hw = hw, .x = x, .gamma = gamma, .beta = beta, .eps = eps, .leak = leak,
                     .fuse_lrelu = true, .rm_in = running_mean, .rv_in = running_var, .y = y };
        rsd_nn_parallel_for(c, bn_infer_item, &j);
}

void rsd_bn_lrelu_backward(int n, int c, size_t hw, const float *x, const float *mean, const float *invstd,
                           const float *gamma, const float *beta, float leak, float *dy, float *dgamma,
                           float *dbeta) {
        bn_job j = { .n = n, .c = c, .hw = hw, .x = x, .gamma = gamma, .beta = beta, .leak = leak,
                     .fuse_lrelu = true, .mean = (float *)mean, .invstd = (float *)invstd, .dy_in = dy, .dx = dy,
                     .dgamma = dgamma, .dbeta = dbeta };
        rsd_nn_parallel_for(c, bn_backward_item, &j);
}

/* ---- elementwise ---- */

typedef struct ew_job {
        size_t count;
        const float *a, *b;
        float *out;
        float leak;
} ew_job;

static int chunks(size_t count) {
        return (int)((count + CHUNK - 1) / CHUNK);
}

static void chunk_range(const ew_job *j, int i, size_t *lo, size_t *hi) {
        *lo = (size_t)i * CHUNK;
        *hi = *lo + CHUNK < j->count ? *lo + CHUNK : j->count;
}

static void lrelu_fwd_item(void *ctx, int i) {
        const ew_job *j = ctx;
        size_t lo, hi;
        chunk_range(j, i, &lo, &hi);
        for (size_t p = lo; p < hi; p++)
                j->out[p] = j->a[p] > 0 ? j->a[p] : j->leak * j->a[p];
}

static void lrelu_bwd_item(void *ctx, int i) {
        const ew_job *j = ctx;
        size_t lo, hi;
        chunk_range(j, i, &lo, &hi);
        for (size_t p = lo; p < hi; p++)
                j->out[p] = j->a[p] > 0 ? j->b[p] : j->leak * j->b[p];
}

static void tanh_fwd_item(void *ctx, int i) {
        const ew_job *j = ctx;
        size_t lo, hi;
        chunk_range(j, i, &lo, &hi);
        for (size_t p = lo; p < hi; p++)
                j->out[p] = tanhf(j->a[p]);
}

static void tanh_bwd_item(void *ctx, int i) {
        const ew_job *j = ctx;
        size_t lo, hi;
        chunk_range(j, i, &lo, &hi);
        for (size_t p = lo; p < hi; p++)
                j->out[p] = (1 - j->a[p] * j->a[p]) * j->b[p];
}

void rsd_lrelu_forward(size_t count, const float *x, float *y, float leak) {
        ew_job j = { count, x, NULL, y, leak };
        rsd_nn_parallel_for(chunks(count), lrelu_fwd_item, &j);
}

void rsd_lrelu_backward(size_t count, const float *x, const float *dy, float *dx, float leak) {
        ew_job j = { count, x, dy, dx, leak };
        rsd_nn_parallel_for(chunks(count), lrelu_bwd_item, &j);
}

void rsd_tanh_forward(size_t count, const float *x, float *y) {
        ew_job j = { count, x, NULL, y, 0 };
        rsd_nn_parallel_for(chunks(count), tanh_fwd_item, &j);
}

void rsd_tanh_backward(size_t count, const float *y, const float *dy, float *dx) {
        ew_job j = { count, y, dy, dx, 0 };
        rsd_nn_parallel_for(chunks(count), tanh_bwd_item, &j);
}

void rsd_concat_forward(int n, int ca, int cb, size_t hw, const float *a, const float *b, float *y) {
        size_t sa = (size_t)ca * hw, sb = (size_t)cb * hw;
        for (int i = 0; i < n; i++) {
                memcpy(y + i * (sa + sb), a + i * sa, sizeof(float) * sa);
                memcpy(y + i * (sa + sb) + sa, b + i * sb, sizeof(float) * sb);
        }
}

void rsd_concat_backward(int n, int ca, int cb, size_t hw, const float *dy, float *da, float *db) {
        size_t sa = (size_t)ca * hw, sb = (size_t)cb * hw;
        for (int i = 0; i < n; i++) {
                const float *g = dy + i * (sa + sb);
                for (size_t p = 0; p < sa; p++)
                        da[i * sa + p] += g[p];
                for (size_t p = 0; p < sb; p++)
                        db[i * sb + p] += g[sa + p];
        }
}

void rsd_reparam_forward(size_t count, const float *mu, const float *logvar, const float *eps, float *z) {
        for (size_t i = 0; i < count; i++)
                z[i] = mu[i] + expf(0.5f * logvar[i]) * eps[i];
}

void rsd_reparam_backward(size_t count, const float *logvar, const float *eps, const float *dz, float *dmu,
                          float *dlogvar) {
        for (size_t i = 0; i < count; i++) {
                dmu[i] += dz[i];
                dlogvar[i] += dz[i] * eps[i] * 0.5f * expf(0.5f * logvar[i]);
        }
}

double rsd_mse_forward(size_t count, const float *y, const float *t) {
        double s = 0;
        for (size_t i = 0; i < count; i++) {
                double d = (double)y[i] - t[i];
                s += d * d;
        }
        return count ? s / count : 0;
}

void rsd_mse_backward(size_t count, const float *y, const float *t, float scale, float *dy) {
        float k = (float)(2.0 * scale / (double)count);
        for (size_t i = 0; i < count; i++)
                dy[i] += k * (y[i] - t[i]);
}

double rsd_kl_forward(int n, int zdim, const float *mu, const float *logvar) {
        double s = 0;
        for (size_t i = 0; i < (size_t)n * zdim; i++)
                s += -0.5 * (1.0 + logvar[i] - (double)mu[i] * mu[i] - exp(logvar[i]));
        return s / n;
}

void rsd_kl_backward(int n, int zdim, const float *mu, const float *logvar, float scale, float *dmu, float *dlogvar) {
        float k = scale / n;
        for (size_t i = 0; i < (size_t)n * zdim; i++) {
                dmu[i] += k * mu[i];
                dlogvar[i] += k * 0.5f * (expf(logvar[i]) - 1.0f);
        }
}

double rsd_kl_per_dim(int n, int zdim, const float *mu, const float *logvar, double *kl_dim) {
        double total = 0;
        for (int j = 0; j < zdim; j++) {
                double s = 0;
                for (int i = 0; i < n; i++) {
                        size_t k = (size_t)i * zdim + j;
                        s += -0.5 * (1.0 + logvar[k] - (double)mu[k] * mu[k] - exp(logvar[k]));
                }
                kl_dim[j] = s / n;
                total += kl_dim[j];
        }
        return total;
}

void rsd_kl_free_bits_backward(int n, int zdim, const float *mu, const float *logvar, const double *kl_dim,
                               float free_bits, float scale, float *dmu, float *dlogvar) {
        float k = scale / n;
        for (int i = 0; i < n; i++)
                for (int j = 0; j < zdim; j++) {
                        if (kl_dim[j] < free_bits)
                                continue;       /* max() takes the constant: no gradient */
                        size_t q = (size_t)i * zdim + j;
                        dmu[q] += k * mu[q];
                        dlogvar[q] += k * 0.5f * (expf(logvar[q]) - 1.0f);
                }
}

static double softplus(double x) {
        return x > 0 ? x + log1p(exp(-x)) : log1p(exp(x));
}

double rsd_bce_logits_forward(size_t count, const float *logit, const float *label) {
        double s = 0;
        for (size_t i = 0; i < count; i++)
                s += softplus(logit[i]) - (label[i] > 0 ? (double)logit[i] : 0.0);
        return s;
}

void rsd_bce_logits_backward(size_t count, const float *logit, const float *label, float scale, float *dlogit) {
        for (size_t i = 0; i < count; i++) {
                double l = logit[i];
                double p = l >= 0 ? 1.0 / (1.0 + exp(-l)) : exp(l) / (1.0 + exp(l));
                dlogit[i] += scale * (float)(p - (label[i] > 0 ? 1.0 : 0.0));
        }
}

double rsd_gauss_nll_forward(size_t count, const float *mu, const float *t, const float *r, const float *label,
                             float ln_sigma0, size_t *n_valid) {
        const double half_ln_2pi = 0.5 * log(2 * M_PI);
        double s = 0;
        size_t nv = 0;
        for (size_t i = 0; i < count; i++) {
                if (label[i] > 0)
                        continue;
                double ls = rsd_gauss_log_sigma(ln_sigma0, t[i]), z = ((double)r[i] - mu[i]) * exp(-ls);
                s += 0.5 * z * z + ls + half_ln_2pi;
                nv++;
        }
        if (n_valid)
                *n_valid = nv;
        return s;
}

void rsd_gauss_nll_backward(size_t count, const float *mu, const float *t, const float *r, const float *label,
                            float ln_sigma0, float scale, float *dmu, float *dt) {
        for (size_t i = 0; i < count; i++) {
                if (label[i] > 0)
                        continue;
                double ls = rsd_gauss_log_sigma(ln_sigma0, t[i]), inv = exp(-ls), z = ((double)r[i] - mu[i]) * inv;
                dmu[i] += scale * (float)(-z * inv);
                if (t[i] >= -RSD_GAUSS_T_CLAMP && t[i] <= RSD_GAUSS_T_CLAMP)
                        dt[i] += scale * (float)(1.0 - z * z);
        }
}

typedef struct adam_job {
        size_t count;
        float *p, *m, *v;
        const float *g;
        float lr, b1, b2, eps, c1, c2;
} adam_job;

CLONES static void adam_item(void *ctx, int i) {
        const adam_job *j = ctx;
        size_t lo = (size_t)i * CHUNK, hi = lo + CHUNK < j->count ? lo + CHUNK : j->count;
        float b1 = j->b1, b2 = j->b2, c1 = j->c1, c2 = j->c2, lr = j->lr, eps = j->eps;
        for (size_t k = lo; k < hi; k++) {
                float g = j->g[k];
                float m = b1 * j->m[k] + (1 - b1) * g;
                float v = b2 * j->v[k] + (1 - b2) * g * g;
                j->m[k] = m;
                j->v[k] = v;
                j->p[k] -= lr * (m / c1) / (sqrtf(v / c2) + eps);
        }
}

void rsd_adam_step(size_t count, float *p, const float *g, float *m, float *v, float lr, float beta1, float beta2,
                   float eps, int64_t t) {
        adam_job j = { count, p, m, v, g, lr, beta1, beta2, eps, (float)(1.0 - pow(beta1, (double)t)),
                       (float)(1.0 - pow(beta2, (double)t)) };
        rsd_nn_parallel_for(chunks(count), adam_item, &j);
}
