/* The conditional VAE (vae.h) on daemon/nn: a fixed list of blocks (conv or convT, then BN +
 * leaky ReLU, tanh or nothing), one arena for parameters mirrored by gradients and Adam m/v,
 * one for BN running statistics, one for activations and scratch.
 *
 * Activation memory: each block keeps its conv output x and its activation y (x == y where
 * there is no BN); gradients flow through three shared buffers the size of the largest
 * activation, in place where a layer allows it (BN + leaky ReLU, tanh). */
#include <cJSON.h>
#include <errno.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "common/util.h"
#include "daemon/nn/conv.h"
#include "daemon/nn/layers.h"
#include "daemon/nn/nn.h"
#include "daemon/vae/vae.h"

/* Shared with vae_io.c (no header of their own: nothing else should call them). */
int rsd__vae_n_bn(const rsd_vae *v);
const char *rsd__vae_bn_name(const rsd_vae *v, int i);
int64_t *rsd__vae_bn_tracked(rsd_vae *v, int i);
void rsd__vae_set_step(rsd_vae *v, int64_t step);
uint64_t *rsd__vae_rng_state(rsd_vae *v); /* 4 words */
unsigned rsd__vae_flags(const rsd_vae *v);

enum { ACT_NONE, ACT_BN_LRELU, ACT_TANH };

/* Limits on what a config (and so a file) may ask for. */
#define SIZE_MAX_PX 4096
#define WIDTH_MAX 8192
#define KERNEL_MAX 64

typedef enum block_id {
        B_ENC0, B_ENC4 = B_ENC0 + 4, B_MU, B_LOGVAR, B_ZUP, B_COND0, B_COND4 = B_COND0 + 4, B_UP0, B_UP2 = B_UP0 + 2,
        B_RES0, B_RES1, B_DROP0, B_DROP1, N_BLOCKS
} block_id;

typedef struct block {
        char name[16];          /* state_dict prefix: "enc.0", "enc_mu" */
        bool transposed, bias, bare;    /* bare: "<name>.weight", else "<name>.conv.weight" */
        bool decoder;           /* part of the inference path */
        int act;
        rsd_conv_shape s;       /* for the model's batch */
        int w, b, gamma, beta, rm, rv;  /* tensor indices, -1 where absent */
        int64_t tracked;        /* BN num_batches_tracked */
        float *x, *y, *mean, *invstd;
        float *scale, *shift;   /* inference: BN on running statistics as y = scale·x + shift */
} block;

typedef struct tensor {
        rsd_vae_tensor pub;
        char name[64];
        size_t off, count;      /* into the parameter or statistics arena */
} tensor;

#define MAX_TENSORS (N_BLOCKS * 6)

struct rsd_vae {
        rsd_vae_config cfg;
        int batch;
        unsigned flags;
        int64_t step;
        rsd_rng rng;            /* ε draws */
        block blk[N_BLOCKS];
        tensor t[MAX_TENSORS];
        int nt;
        size_t nparam;          /* floats of the parameter arena (with padding) */
        float *params;          /* nparam × (1, or 4 with TRAINING: p, g, m, v) */
        rsd_nn_arena stats, act;
        rsd_conv_scratch ws;
        float *g[3];            /* gradient buffers */
        size_t gmax;
        float *mu, *logvar, *z, *eps, *dmu, *dlogvar, *dz, *cat, *out;
        size_t bytes;
};

/* ---- config ---- */

const char *rsd_vae_variant_to_string(rsd_vae_variant v) {
        return v == RSD_VAE_THESIS ? "thesis" : v == RSD_VAE_CALIBRATED ? "calibrated" : NULL;
}

int rsd_vae_variant_from_string(const char *s, rsd_vae_variant *ret) {
        if (s && strcmp(s, "thesis") == 0)
                *ret = RSD_VAE_THESIS;
        else if (s && strcmp(s, "calibrated") == 0)
                *ret = RSD_VAE_CALIBRATED;
        else
                return -EINVAL;
        return 0;
}

int rsd_vae_out_channels(const rsd_vae_config *c) {
        return c->variant == RSD_VAE_CALIBRATED ? 3 : 2;
}

void rsd_vae_config_default(rsd_vae_config *c, int size) {
        *c = (rsd_vae_config){ .variant = RSD_VAE_THESIS, .free_bits = 0.05f, .sigma0 = 1e-3f, .size = size, .kernel = 8, .z_dim = 100, .enc = { 32, 64, 128, 256, 256 },
                               .up = { 256, 128, 64 }, .head = 32, .lambda = 100, .beta = 1, .lr = 2e-4f,
                               .beta1 = 0.5f, .beta2 = 0.999f, .adam_eps = 1e-8f, .bn_momentum = 0.1f,
                               .bn_eps = 1e-5f, .leak = 0.2f };
}

static int bad(char *err, size_t errlen, const char *fmt, ...) {
        if (err && errlen) {
                va_list ap;
                va_start(ap, fmt);
                vsnprintf(err, errlen, fmt, ap);
                va_end(ap);
        }
        return -EINVAL;
}

int rsd_vae_config_check(const rsd_vae_config *c, char *err, size_t errlen) {
        if (c->size < 32 || c->size % 32 || c->size > SIZE_MAX_PX)
                return bad(err, errlen, "size %d is not a multiple of 32 in 32..%d", c->size, SIZE_MAX_PX);
        if (c->kernel < 2 || c->kernel % 2 || c->kernel > KERNEL_MAX)
                return bad(err, errlen, "kernel %d is not even in 2..%d", c->kernel, KERNEL_MAX);
        if (c->z_dim < 1 || c->z_dim > WIDTH_MAX)
                return bad(err, errlen, "z_dim %d is not in 1..%d", c->z_dim, WIDTH_MAX);
        for (int i = 0; i < RSD_VAE_LEVELS; i++)
                if (c->enc[i] < 1 || c->enc[i] > WIDTH_MAX)
                        return bad(err, errlen, "enc[%d] = %d is not in 1..%d", i, c->enc[i], WIDTH_MAX);
        for (int i = 0; i < 3; i++)
                if (c->up[i] < 1 || c->up[i] > WIDTH_MAX)
                        return bad(err, errlen, "up[%d] = %d is not in 1..%d", i, c->up[i], WIDTH_MAX);
        if (c->head < 1 || c->head > WIDTH_MAX)
                return bad(err, errlen, "head %d is not in 1..%d", c->head, WIDTH_MAX);
        if (!(c->lambda >= 0 && isfinite(c->lambda)) || !(c->beta >= 0 && isfinite(c->beta)))
                return bad(err, errlen, "lambda and beta must be finite and >= 0");
        if (!(c->lr > 0 && isfinite(c->lr)))
                return bad(err, errlen, "lr must be finite and > 0");
        if (!rsd_vae_variant_to_string(c->variant))
                return bad(err, errlen, "unknown variant %d", (int)c->variant);
        if (!(c->free_bits >= 0 && isfinite(c->free_bits)))
                return bad(err, errlen, "free_bits must be finite and >= 0");
        if (!(c->sigma0 > 0 && isfinite(c->sigma0)))
                return bad(err, errlen, "sigma0 must be finite and > 0");
        if (!(c->beta1 >= 0 && c->beta1 < 1) || !(c->beta2 >= 0 && c->beta2 < 1))
                return bad(err, errlen, "beta1 and beta2 must be in [0, 1)");
        if (!(c->adam_eps > 0 && isfinite(c->adam_eps)) || !(c->bn_eps > 0 && isfinite(c->bn_eps)))
                return bad(err, errlen, "adam_eps and bn_eps must be finite and > 0");
        if (!(c->bn_momentum >= 0 && c->bn_momentum <= 1))
                return bad(err, errlen, "bn_momentum must be in [0, 1]");
        if (!(c->leak >= 0 && c->leak <= 1))
                return bad(err, errlen, "leak must be in [0, 1]");
        return 0;
}

/* The blocks for a config; shapes for `batch` samples. */
static void build_blocks(const rsd_vae_config *c, int batch, block *blk) {
        int S = c->size, k = c->kernel, p = k / 2 - 1, b = S / 32;
        memset(blk, 0, sizeof(block) * N_BLOCKS);
        for (int i = 0; i < RSD_VAE_LEVELS; i++) {
                block *e = &blk[B_ENC0 + i], *d = &blk[B_COND0 + i];
                int hin = S >> i;
                snprintf(e->name, sizeof(e->name), "enc.%d", i);
                rsd_conv_shape_conv(&e->s, batch, i ? c->enc[i - 1] : 2, c->enc[i], hin, hin, k, 2, p);
                snprintf(d->name, sizeof(d->name), "cond.%d", i);
                rsd_conv_shape_conv(&d->s, batch, i ? c->enc[i - 1] : 4, c->enc[i], hin, hin, k, 2, p);
                e->act = d->act = ACT_BN_LRELU;
                d->decoder = true;
        }
        for (int h = 0; h < 2; h++) {
                block *m = &blk[h ? B_LOGVAR : B_MU];
                snprintf(m->name, sizeof(m->name), h ? "enc_logvar" : "enc_mu");
                rsd_conv_shape_conv(&m->s, batch, c->enc[4], c->z_dim, b, b, b, 1, 0);
                m->bias = m->bare = true;
                m->act = ACT_NONE;
        }
        block *z = &blk[B_ZUP];
        snprintf(z->name, sizeof(z->name), "zup");
        rsd_conv_shape_convT(&z->s, batch, c->z_dim, c->enc[4], 1, 1, b, 1, 0);
        z->transposed = z->decoder = true;
        z->act = ACT_BN_LRELU;
        for (int i = 0; i < 3; i++) {
                block *u = &blk[B_UP0 + i];
                snprintf(u->name, sizeof(u->name), "up.%d", i);
                rsd_conv_shape_convT(&u->s, batch, i ? c->up[i - 1] : 2 * c->enc[4], c->up[i], b << i, b << i, k, 2, p);
                u->transposed = u->decoder = true;
                u->act = ACT_BN_LRELU;
        }
        for (int h = 0; h < 2; h++) {
                block *h0 = &blk[h ? B_DROP0 : B_RES0], *h1 = &blk[h ? B_DROP1 : B_RES1];
                snprintf(h0->name, sizeof(h0->name), "%s.0", h ? "drop" : "res");
                snprintf(h1->name, sizeof(h1->name), "%s.1", h ? "drop" : "res");
                rsd_conv_shape_convT(&h0->s, batch, c->up[2], c->head, 8 * b, 8 * b, k, 2, p);
                /* calibrated: the residual head gives μ and t, neither squashed */
                bool cal = c->variant == RSD_VAE_CALIBRATED;
                rsd_conv_shape_convT(&h1->s, batch, c->head, cal && !h ? 2 : 1, 16 * b, 16 * b, k, 2, p);
                h0->transposed = h1->transposed = h0->decoder = h1->decoder = true;
                h0->act = ACT_BN_LRELU;
                h1->act = cal ? ACT_NONE : ACT_TANH;
                h1->bias = true;
        }
}

static size_t weight_count(const block *b) {
        return (size_t)b->s.cin * b->s.cout * b->s.k * b->s.k;
}

/* Output activation per sample. */
static size_t out_count(const block *b) {
        return b->transposed ? (size_t)b->s.cout * b->s.h * b->s.w : (size_t)b->s.cout * b->s.ho * b->s.wo;
}

static size_t in_count(const block *b) {
        return b->transposed ? (size_t)b->s.cin * b->s.ho * b->s.wo : (size_t)b->s.cin * b->s.h * b->s.w;
}

int64_t rsd_vae_config_params(const rsd_vae_config *c) {
        block blk[N_BLOCKS];
        build_blocks(c, 1, blk);
        int64_t n = 0;
        for (int i = 0; i < N_BLOCKS; i++) {
                n += (int64_t)weight_count(&blk[i]);
                if (blk[i].bias)
                        n += blk[i].s.cout;
                if (blk[i].act == ACT_BN_LRELU)
                        n += 2 * blk[i].s.cout;
        }
        return n;
}

/* ---- construction ---- */

static int add_tensor(rsd_vae *v, const block *b, const char *suffix, bool is_param, size_t *off, int ndim,
                      const int64_t *shape) {
        tensor *t = &v->t[v->nt];
        snprintf(t->name, sizeof(t->name), "%s%s%s", b->name, suffix[0] == '.' || b->bare ? "" : ".", suffix);
        t->pub.name = t->name;
        t->pub.ndim = ndim;
        t->count = 1;
        for (int d = 0; d < ndim; d++) {
                t->pub.shape[d] = shape[d];
                t->count *= (size_t)shape[d];
        }
        t->pub.is_param = is_param;
        t->off = *off;
        *off += (t->count + 15) & ~(size_t)15;
        return v->nt++;
}

static bool block_used(const rsd_vae *v, const block *b) {
        return b->decoder || (v->flags & RSD_VAE_TRAINING);
}

static void register_tensors(rsd_vae *v) {
        size_t poff = 0, soff = 0;
        v->nt = 0;
        for (int i = 0; i < N_BLOCKS; i++) {
                block *b = &v->blk[i];
                b->w = b->b = b->gamma = b->beta = b->rm = b->rv = -1;
                if (!block_used(v, b))
                        continue;
                int64_t ws[4] = { b->transposed ? b->s.cin : b->s.cout, b->transposed ? b->s.cout : b->s.cin, b->s.k,
                                  b->s.k };
                int64_t cs[1] = { b->s.cout };
                b->w = add_tensor(v, b, b->bare ? ".weight" : "conv.weight", true, &poff, 4, ws);
                if (b->bias)
                        b->b = add_tensor(v, b, b->bare ? ".bias" : "conv.bias", true, &poff, 1, cs);
                if (b->act == ACT_BN_LRELU) {
                        b->gamma = add_tensor(v, b, "bn.weight", true, &poff, 1, cs);
                        b->beta = add_tensor(v, b, "bn.bias", true, &poff, 1, cs);
                }
        }
        for (int i = 0; i < N_BLOCKS; i++) {
                block *b = &v->blk[i];
                if (!block_used(v, b) || b->act != ACT_BN_LRELU)
                        continue;
                int64_t cs[1] = { b->s.cout };
                b->rm = add_tensor(v, b, "bn.running_mean", false, &soff, 1, cs);
                b->rv = add_tensor(v, b, "bn.running_var", false, &soff, 1, cs);
        }
        v->nparam = poff;
        v->stats.used = soff;
}

/* Both passes of the activation arena: counting (base NULL), then handing out views. */
static void plan_activations(rsd_vae *v) {
        rsd_nn_arena *a = &v->act;
        int n = v->batch;
        bool train = v->flags & RSD_VAE_TRAINING;
        size_t colmax = 0, tmpmax = 0;
        int oc = rsd_vae_out_channels(&v->cfg);
        v->gmax = (size_t)n * oc * v->cfg.size * v->cfg.size;
        for (int i = 0; i < N_BLOCKS; i++) {
                block *b = &v->blk[i];
                if (!block_used(v, b))
                        continue;
                size_t cnt = (size_t)n * out_count(b);
                b->x = rsd_nn_arena_take(a, cnt);
                /* Backward needs both BN's input and output; inference runs it in place. */
                b->y = b->act == ACT_BN_LRELU && train ? rsd_nn_arena_take(a, cnt) : b->x;
                if (b->act == ACT_BN_LRELU) {
                        b->mean = rsd_nn_arena_take(a, b->s.cout);
                        b->invstd = rsd_nn_arena_take(a, b->s.cout);
                        b->scale = rsd_nn_arena_take(a, b->s.cout);
                        b->shift = rsd_nn_arena_take(a, b->s.cout);
                }
                if (cnt > v->gmax)
                        v->gmax = cnt;
                size_t col, tmp;
                rsd_conv_scratch_need(&b->s, &col, &tmp);
                colmax = col > colmax ? col : colmax;
                tmpmax = tmp > tmpmax ? tmp : tmpmax;
        }
        size_t nz = (size_t)n * v->cfg.z_dim;
        v->z = rsd_nn_arena_take(a, nz);
        v->cat = rsd_nn_arena_take(a, (size_t)n * in_count(&v->blk[B_UP0]));
        v->out = rsd_nn_arena_take(a, (size_t)n * oc * v->cfg.size * v->cfg.size);
        if (train) {
                v->eps = rsd_nn_arena_take(a, nz);
                v->dz = rsd_nn_arena_take(a, nz);
                v->dmu = rsd_nn_arena_take(a, nz);
                v->dlogvar = rsd_nn_arena_take(a, nz);
                for (int i = 0; i < 3; i++)
                        v->g[i] = rsd_nn_arena_take(a, v->gmax);
        }
        v->ws.col = rsd_nn_arena_take(a, colmax);
        v->ws.col_cap = colmax;
        v->ws.tmp = rsd_nn_arena_take(a, tmpmax);
        v->ws.tmp_cap = tmpmax;
        v->mu = v->blk[B_MU].x;
        v->logvar = v->blk[B_LOGVAR].x;
}

/* N(mean, std²) by Box–Muller, both values of each pair. */
static void fill_gauss(rsd_rng *r, float *p, size_t n, float mean, float std) {
        for (size_t i = 0; i < n; i += 2) {
                double u1 = rsd_rng_uniform(r), u2 = rsd_rng_uniform(r);
                if (u1 < 1e-300)
                        u1 = 1e-300;
                double rad = sqrt(-2.0 * log(u1));
                p[i] = (float)(mean + std * rad * cos(2 * M_PI * u2));
                if (i + 1 < n)
                        p[i + 1] = (float)(mean + std * rad * sin(2 * M_PI * u2));
        }
}

static void init_weights(rsd_vae *v, uint64_t seed) {
        for (int i = 0; i < N_BLOCKS; i++) {
                block *b = &v->blk[i];
                if (b->w < 0)
                        continue;
                /* A stream per block: the decoder's weights do not depend on whether the
                 * encoder exists (an inference-only model from the same seed). */
                rsd_rng r;
                rsd_rng_seed(&r, rsd_hash64(seed ^ rsd_hash64((uint64_t)i + 1)));
                /* enc_logvar starts at 0 (log σ² = 0 for every input): with its fan-in of
                 * enc[4]·b² (16384 at 256) N(0, 0.02) gives |log σ²| up to ~7 before any step,
                 * and Adam's first step (every weight by ~lr) takes it to ~25 and KL to 1e9. */
                if (i != B_LOGVAR)
                        fill_gauss(&r, v->t[b->w].pub.data, v->t[b->w].count, 0.0f, 0.02f);
                if (b->gamma >= 0)
                        fill_gauss(&r, v->t[b->gamma].pub.data, v->t[b->gamma].count, 1.0f, 0.02f);
                /* BN bias and conv biases stay 0; running_var starts at 1 as in PyTorch. */
                if (b->rv >= 0)
                        for (size_t j = 0; j < v->t[b->rv].count; j++)
                                v->t[b->rv].pub.data[j] = 1.0f;
        }
        /* calibrated: res.1 starts at 0 (μ = 0, σ = sigma0 everywhere), as enc_logvar does.
         * From N(0, 0.02) on batch-normalised inputs μ and t have a spread of ~1: residual
         * means of metres and σ e^-3 too small, a training NLL of 5e3 nats per pixel, and the
         * first steps chase those pixels while BN's running averages drift (seen: validation
         * NLL 8 → 52 in 16 steps). Its weight gradient is not 0, so it learns at once. */
        if (v->cfg.variant == RSD_VAE_CALIBRATED) {
                block *b = &v->blk[B_RES1];
                memset(v->t[b->w].pub.data, 0, sizeof(float) * v->t[b->w].count);
        }
}

int rsd_vae_new(const rsd_vae_config *c, int batch, unsigned flags, uint64_t seed, rsd_vae **ret) {
        if (rsd_vae_config_check(c, NULL, 0) < 0 || batch < 1 || batch > 65536 || (flags & ~RSD_VAE_TRAINING))
                return -EINVAL;
        rsd_vae *v = calloc(1, sizeof(*v));
        if (!v)
                return -ENOMEM;
        v->cfg = *c;
        v->batch = batch;
        v->flags = flags;
        build_blocks(c, batch, v->blk);
        register_tensors(v);
        plan_activations(v);
        int mult = flags & RSD_VAE_TRAINING ? 4 : 1;
        if (posix_memalign((void **)&v->params, 64, sizeof(float) * v->nparam * mult) != 0) {
                v->params = NULL;
                rsd_vae_free(v);
                return -ENOMEM;
        }
        memset(v->params, 0, sizeof(float) * v->nparam * mult);
        int r = rsd_nn_arena_alloc(&v->stats);
        if (r == 0)
                r = rsd_nn_arena_alloc(&v->act);
        if (r < 0) {
                rsd_vae_free(v);
                return r;
        }
        plan_activations(v);
        for (int i = 0; i < v->nt; i++) {
                tensor *t = &v->t[i];
                if (t->pub.is_param) {
                        t->pub.data = v->params + t->off;
                        if (mult == 4) {
                                t->pub.grad = v->params + v->nparam + t->off;
                                t->pub.adam_m = v->params + 2 * v->nparam + t->off;
                                t->pub.adam_v = v->params + 3 * v->nparam + t->off;
                        }
                } else {
                        t->pub.data = v->stats.base + t->off;
                }
        }
        init_weights(v, seed);
        rsd_rng_seed(&v->rng, rsd_hash64(seed ^ UINT64_C(0x5eed0f0e9511011e)));
        v->bytes = sizeof(float) * (v->nparam * mult + v->stats.cap + v->act.cap);
        *ret = v;
        return 0;
}

void rsd_vae_free(rsd_vae *v) {
        if (!v)
                return;
        free(v->params);
        rsd_nn_arena_free(&v->stats);
        rsd_nn_arena_free(&v->act);
        free(v);
}

const rsd_vae_config *rsd_vae_get_config(const rsd_vae *v) {
        return &v->cfg;
}

int rsd_vae_batch(const rsd_vae *v) {
        return v->batch;
}

size_t rsd_vae_memory(const rsd_vae *v) {
        return v->bytes;
}

int64_t rsd_vae_step(const rsd_vae *v) {
        return v->step;
}

int rsd_vae_n_tensors(const rsd_vae *v) {
        return v->nt;
}

const rsd_vae_tensor *rsd_vae_tensor_at(const rsd_vae *v, int i) {
        return i >= 0 && i < v->nt ? &v->t[i].pub : NULL;
}

const rsd_vae_tensor *rsd_vae_tensor_find(const rsd_vae *v, const char *name) {
        for (int i = 0; i < v->nt; i++)
                if (strcmp(v->t[i].name, name) == 0)
                        return &v->t[i].pub;
        return NULL;
}

const float *rsd_vae_last_mu(const rsd_vae *v) {
        return v->mu;
}

const float *rsd_vae_last_logvar(const rsd_vae *v) {
        return v->logvar;
}

const float *rsd_vae_last_output(const rsd_vae *v) {
        return v->out;
}

int rsd__vae_n_bn(const rsd_vae *v) {
        int n = 0;
        for (int i = 0; i < N_BLOCKS; i++)
                n += v->blk[i].rm >= 0;
        return n;
}

static block *bn_block(rsd_vae *v, int k) {
        for (int i = 0; i < N_BLOCKS; i++)
                if (v->blk[i].rm >= 0 && k-- == 0)
                        return &v->blk[i];
        return NULL;
}

const char *rsd__vae_bn_name(const rsd_vae *v, int i) {
        return bn_block((rsd_vae *)v, i)->name;
}

int64_t *rsd__vae_bn_tracked(rsd_vae *v, int i) {
        return &bn_block(v, i)->tracked;
}

void rsd__vae_set_step(rsd_vae *v, int64_t step) {
        v->step = step;
}

uint64_t *rsd__vae_rng_state(rsd_vae *v) {
        return v->rng.s;
}

unsigned rsd__vae_flags(const rsd_vae *v) {
        return v->flags;
}

/* ---- forward and backward ---- */

static float *P(rsd_vae *v, int idx) {
        return idx >= 0 ? v->t[idx].pub.data : NULL;
}

static float *G(rsd_vae *v, int idx) {
        return idx >= 0 ? v->t[idx].pub.grad : NULL;
}

static void block_forward(rsd_vae *v, block *b, const float *in, int n, bool train) {
        rsd_conv_shape s = b->s;
        s.n = n;
        /* Applied by the convolution as it writes each value, into y: tanh always (its backward
         * needs only its output), BN + leaky ReLU in inference only (training's backward needs
         * the conv's output x, and batch statistics need all of it first). On running
         * statistics BN is per-channel affine, computed as rsd_bn_lrelu_forward_infer does. */
        rsd_conv_epilogue ep = { .act = RSD_CONV_ACT_TANH };
        bool fused = b->act == ACT_TANH || (b->act == ACT_BN_LRELU && !train);
        if (b->act == ACT_BN_LRELU && !train) {
                const float *g = P(v, b->gamma), *be = P(v, b->beta), *rm = P(v, b->rm), *rv = P(v, b->rv);
                for (int c = 0; c < s.cout; c++) {
                        float inv = (float)(1.0 / sqrt((double)rv[c] + v->cfg.bn_eps));
                        b->scale[c] = g[c] * inv;
                        b->shift[c] = be[c] - rm[c] * b->scale[c];
                }
                ep = (rsd_conv_epilogue){ .scale = b->scale, .shift = b->shift, .act = RSD_CONV_ACT_LRELU,
                                          .leak = v->cfg.leak };
        }
        float *out = fused ? b->y : b->x;
        if (b->transposed)
                rsd_convT_forward_ep(&s, in, P(v, b->w), P(v, b->b), out, &v->ws, fused ? &ep : NULL);
        else
                rsd_conv2d_forward_ep(&s, in, P(v, b->w), P(v, b->b), out, &v->ws, fused ? &ep : NULL);
        if (b->act == ACT_BN_LRELU && train) {
                size_t hw = b->transposed ? (size_t)s.h * s.w : (size_t)s.ho * s.wo;
                rsd_bn_lrelu_forward_train(n, s.cout, hw, b->x, P(v, b->gamma), P(v, b->beta), v->cfg.bn_eps,
                                           v->cfg.bn_momentum, v->cfg.leak, P(v, b->rm), P(v, b->rv), b->mean,
                                           b->invstd, b->y);
                b->tracked++;
        }
}

/* dy holds the gradient of b->y; it is turned into that of x in place, then the conv's
 * gradients go to the parameters and (dx non-NULL) are added to dx. */
static void block_backward(rsd_vae *v, block *b, const float *in, int n, float *dy, float *dx) {
        rsd_conv_shape s = b->s;
        s.n = n;
        size_t hw = b->transposed ? (size_t)s.h * s.w : (size_t)s.ho * s.wo;
        if (b->act == ACT_BN_LRELU)
                rsd_bn_lrelu_backward(n, s.cout, hw, b->x, b->mean, b->invstd, P(v, b->gamma), P(v, b->beta),
                                      v->cfg.leak, dy, G(v, b->gamma), G(v, b->beta));
        else if (b->act == ACT_TANH)
                rsd_tanh_backward((size_t)n * s.cout * hw, b->y, dy, dy);
        if (b->transposed)
                rsd_convT_backward(&s, in, P(v, b->w), dy, dx, G(v, b->w), G(v, b->b), &v->ws);
        else
                rsd_conv2d_backward(&s, in, P(v, b->w), dy, dx, G(v, b->w), G(v, b->b), &v->ws);
}

static void zero(float *p, size_t n) {
        memset(p, 0, sizeof(float) * n);
}

/* Condition stream, z → zup, concat, up-sampling, both heads, into v->out. */
static void decoder_forward(rsd_vae *v, const float *cond, const float *z, int n, bool train) {
        block *B = v->blk;
        const float *in = cond;
        for (int i = 0; i < RSD_VAE_LEVELS; i++) {
                block_forward(v, &B[B_COND0 + i], in, n, train);
                in = B[B_COND0 + i].y;
        }
        block_forward(v, &B[B_ZUP], z, n, train);
        int e4 = v->cfg.enc[4];
        size_t bb = (size_t)B[B_ZUP].s.h * B[B_ZUP].s.w;
        rsd_concat_forward(n, e4, e4, bb, B[B_ZUP].y, B[B_COND4].y, v->cat);
        in = v->cat;
        for (int i = 0; i < 3; i++) {
                block_forward(v, &B[B_UP0 + i], in, n, train);
                in = B[B_UP0 + i].y;
        }
        block_forward(v, &B[B_RES0], in, n, train);
        block_forward(v, &B[B_RES1], B[B_RES0].y, n, train);
        block_forward(v, &B[B_DROP0], in, n, train);
        block_forward(v, &B[B_DROP1], B[B_DROP0].y, n, train);
        size_t ss = (size_t)v->cfg.size * v->cfg.size;
        rsd_concat_forward(n, B[B_RES1].s.cout, 1, ss, B[B_RES1].y, B[B_DROP1].y, v->out);
}

static int check_call(const rsd_vae *v, const float *cond, const float *target, int n) {
        if (!(v->flags & RSD_VAE_TRAINING) || n < 1 || n > v->batch || !cond || !target)
                return -EINVAL;
        return 0;
}

/* Latent dimensions whose batch KL is at least 0.01 nats ("active units", Burda et al.). */
static int kl_active_of(const double *kl_dim, int zdim) {
        int active = 0;
        for (int j = 0; j < zdim; j++)
                active += kl_dim[j] >= 0.01;
        return active;
}

static int kl_active(const rsd_vae *v, int n) {
        int zd = v->cfg.z_dim;
        double kl_dim[zd > 0 ? zd : 1];
        rsd_kl_per_dim(n, zd, v->mu, v->logvar, kl_dim);
        return kl_active_of(kl_dim, zd);
}

/* The calibrated loss (vae.h): Bernoulli × Gaussian NLL per value, free-bits KL. The output
 * of sample i is [μ, t, ℓ] (3·ss values); its target [r, label]. */
static void calibrated_losses(rsd_vae *v, const float *target, int n, rsd_vae_losses *out) {
        size_t ss = (size_t)v->cfg.size * v->cfg.size, nvalid = 0;
        float ls0 = logf(v->cfg.sigma0);
        double g = 0, c = 0;
        for (int i = 0; i < n; i++) {
                const float *o = v->out + (size_t)i * 3 * ss, *t = target + (size_t)i * 2 * ss;
                size_t nv;
                g += rsd_gauss_nll_forward(ss, o, o + ss, t, t + ss, ls0, &nv);
                c += rsd_bce_logits_forward(ss, o + 2 * ss, t + ss);
                nvalid += nv;
        }
        int zd = v->cfg.z_dim;
        double kl_dim[zd > 0 ? zd : 1], kl = rsd_kl_per_dim(n, zd, v->mu, v->logvar, kl_dim), kl_fb = 0;
        for (int j = 0; j < zd; j++)
                kl_fb += kl_dim[j] > v->cfg.free_bits ? kl_dim[j] : v->cfg.free_bits;
        double nss = (double)n * (double)ss;
        if (out)
                *out = (rsd_vae_losses){ .total = (c + g) / nss + v->cfg.beta * kl_fb / (double)ss,
                                         .residual_mse = nvalid ? g / (double)nvalid : 0, .dropout_mse = c / nss,
                                         .kl = kl, .kl_active = kl_active_of(kl_dim, zd) };
}

/* Forward through encoder and decoder, and the losses. */
static void forward(rsd_vae *v, const float *cond, const float *target, const float *eps, int n, bool train,
                    rsd_vae_losses *out) {
        block *B = v->blk;
        const float *in = target;
        for (int i = 0; i < RSD_VAE_LEVELS; i++) {
                block_forward(v, &B[B_ENC0 + i], in, n, train);
                in = B[B_ENC0 + i].y;
        }
        block_forward(v, &B[B_MU], in, n, train);
        block_forward(v, &B[B_LOGVAR], in, n, train);
        size_t nz = (size_t)n * v->cfg.z_dim;
        if (eps)
                memcpy(v->eps, eps, sizeof(float) * nz);
        else
                fill_gauss(&v->rng, v->eps, nz, 0.0f, 1.0f);
        rsd_reparam_forward(nz, v->mu, v->logvar, v->eps, v->z);
        decoder_forward(v, cond, v->z, n, train);

        if (v->cfg.variant == RSD_VAE_CALIBRATED) {
                calibrated_losses(v, target, n, out);
                return;
        }
        size_t ss = (size_t)v->cfg.size * v->cfg.size;
        double res = 0, drop = 0;
        for (int i = 0; i < n; i++) {
                res += rsd_mse_forward(ss, v->out + (2 * i) * ss, target + (2 * i) * ss);
                drop += rsd_mse_forward(ss, v->out + (2 * i + 1) * ss, target + (2 * i + 1) * ss);
        }
        res /= n;
        drop /= n;
        double kl = rsd_kl_forward(n, v->cfg.z_dim, v->mu, v->logvar);
        if (out)
                *out = (rsd_vae_losses){ .total = v->cfg.lambda * res + drop + v->cfg.beta * kl / (2.0 * ss),
                                         .residual_mse = res, .dropout_mse = drop, .kl = kl,
                                         .kl_active = kl_active(v, n) };
}

static void backward(rsd_vae *v, const float *cond, const float *target, int n) {
        block *B = v->blk;
        float *g0 = v->g[0], *g1 = v->g[1], *g2 = v->g[2];
        size_t ss = (size_t)v->cfg.size * v->cfg.size;
        zero(v->params + v->nparam, v->nparam);

        /* Heads: the loss gradient of each output channel, then down to up.2's output (g1). */
        zero(g1, (size_t)n * out_count(&B[B_UP2]));
        bool cal = v->cfg.variant == RSD_VAE_CALIBRATED;
        for (int h = 0; h < 2; h++) {
                block *b0 = &B[h ? B_DROP0 : B_RES0], *b1 = &B[h ? B_DROP1 : B_RES1];
                float scale = h ? 1.0f : v->cfg.lambda;
                size_t oc = (size_t)b1->s.cout;
                zero(g0, (size_t)n * oc * ss);
                for (int i = 0; i < n; i++) {
                        const float *t = target + (size_t)(2 * i) * ss, *y = b1->y + i * oc * ss;
                        float *d = g0 + i * oc * ss;
                        if (!cal)
                                rsd_mse_backward(ss, y, t + h * ss, scale / n, d);
                        else if (h)
                                rsd_bce_logits_backward(ss, y, t + ss, (float)(1.0 / ((double)n * ss)), d);
                        else
                                rsd_gauss_nll_backward(ss, y, y + ss, t, t + ss, logf(v->cfg.sigma0),
                                                       (float)(1.0 / ((double)n * ss)), d, d + ss);
                }
                zero(g2, (size_t)n * out_count(b0));
                block_backward(v, b1, b0->y, n, g0, g2);
                block_backward(v, b0, B[B_UP2].y, n, g2, g1);
        }
        /* Up-sampling chain, ping-pong g1 → g0 → g1 → g0 (the concat's gradient). */
        float *cur = g1, *nxt = g0;
        for (int i = 2; i >= 0; i--) {
                const float *in = i ? B[B_UP0 + i - 1].y : v->cat;
                zero(nxt, (size_t)n * in_count(&B[B_UP0 + i]));
                block_backward(v, &B[B_UP0 + i], in, n, cur, nxt);
                float *t = cur;
                cur = nxt;
                nxt = t;
        }
        /* cur = d cat (g0). Split into zup (g1) and cond.4 (g2). */
        int e4 = v->cfg.enc[4];
        size_t bb = (size_t)B[B_ZUP].s.h * B[B_ZUP].s.w;
        zero(g1, (size_t)n * e4 * bb);
        zero(g2, (size_t)n * e4 * bb);
        rsd_concat_backward(n, e4, e4, bb, cur, g1, g2);
        size_t nz = (size_t)n * v->cfg.z_dim;
        zero(v->dz, nz);
        block_backward(v, &B[B_ZUP], v->z, n, g1, v->dz);
        /* Condition stream: g2 → g1 → g2 …; its input is data. */
        cur = g2;
        nxt = g1;
        for (int i = RSD_VAE_LEVELS - 1; i >= 0; i--) {
                block *b = &B[B_COND0 + i];
                if (i) {
                        zero(nxt, (size_t)n * in_count(b));
                        block_backward(v, b, B[B_COND0 + i - 1].y, n, cur, nxt);
                } else {
                        block_backward(v, b, cond, n, cur, NULL);
                }
                float *t = cur;
                cur = nxt;
                nxt = t;
        }
        /* z → μ, log σ², with the KL term. */
        zero(v->dmu, nz);
        zero(v->dlogvar, nz);
        rsd_reparam_backward(nz, v->logvar, v->eps, v->dz, v->dmu, v->dlogvar);
        if (cal) {
                int zd = v->cfg.z_dim;
                double kl_dim[zd > 0 ? zd : 1];
                rsd_kl_per_dim(n, zd, v->mu, v->logvar, kl_dim);
                rsd_kl_free_bits_backward(n, zd, v->mu, v->logvar, kl_dim, v->cfg.free_bits,
                                          (float)(v->cfg.beta / (double)ss), v->dmu, v->dlogvar);
        } else {
                rsd_kl_backward(n, v->cfg.z_dim, v->mu, v->logvar, (float)(v->cfg.beta / (2.0 * ss)), v->dmu,
                                v->dlogvar);
        }
        zero(g0, (size_t)n * out_count(&B[B_ENC4]));
        block_backward(v, &B[B_MU], B[B_ENC4].y, n, v->dmu, g0);
        block_backward(v, &B[B_LOGVAR], B[B_ENC4].y, n, v->dlogvar, g0);
        cur = g0;
        nxt = g1;
        for (int i = RSD_VAE_LEVELS - 1; i >= 0; i--) {
                block *b = &B[B_ENC0 + i];
                if (i) {
                        zero(nxt, (size_t)n * in_count(b));
                        block_backward(v, b, B[B_ENC0 + i - 1].y, n, cur, nxt);
                } else {
                        block_backward(v, b, target, n, cur, NULL);
                }
                float *t = cur;
                cur = nxt;
                nxt = t;
        }
}

int rsd_vae_forward_backward(rsd_vae *v, const float *cond, const float *target, const float *eps, int n,
                             rsd_vae_losses *out) {
        int r = check_call(v, cond, target, n);
        if (r < 0)
                return r;
        forward(v, cond, target, eps, n, true, out);
        backward(v, cond, target, n);
        return 0;
}

int rsd_vae_train_step(rsd_vae *v, const float *cond, const float *target, const float *eps, int n,
                       rsd_vae_losses *out) {
        int r = rsd_vae_forward_backward(v, cond, target, eps, n, out);
        if (r < 0)
                return r;
        v->step++;
        /* One flat update: the padding between tensors has zero gradient and stays zero. */
        rsd_adam_step(v->nparam, v->params, v->params + v->nparam, v->params + 2 * v->nparam,
                      v->params + 3 * v->nparam, v->cfg.lr, v->cfg.beta1, v->cfg.beta2, v->cfg.adam_eps, v->step);
        return 0;
}

int rsd_vae_eval(rsd_vae *v, const float *cond, const float *target, const float *eps, int n, rsd_vae_losses *out) {
        int r = check_call(v, cond, target, n);
        if (r < 0)
                return r;
        forward(v, cond, target, eps, n, false, out);
        return 0;
}

int rsd_vae_generate(rsd_vae *v, const float *cond, const float *z, int n, uint64_t seed, float *out) {
        if (n < 1 || n > v->batch || !cond || !out)
                return -EINVAL;
        size_t nz = (size_t)n * v->cfg.z_dim;
        if (z) {
                memcpy(v->z, z, sizeof(float) * nz);
        } else {
                rsd_rng r;
                rsd_rng_seed(&r, seed);
                fill_gauss(&r, v->z, nz, 0.0f, 1.0f);
        }
        decoder_forward(v, cond, v->z, n, false);
        memcpy(out, v->out, sizeof(float) * n * rsd_vae_out_channels(&v->cfg) * v->cfg.size * v->cfg.size);
        return 0;
}

/* ---- config JSON ---- */

char *rsd_vae_config_to_json(const rsd_vae_config *c) {
        cJSON *o = cJSON_CreateObject();
        if (!o)
                return NULL;
        cJSON_AddStringToObject(o, "variant", rsd_vae_variant_to_string(c->variant));
        cJSON_AddNumberToObject(o, "free_bits", c->free_bits);   /* read by the calibrated variant only */
        cJSON_AddNumberToObject(o, "sigma0", c->sigma0);
        cJSON_AddNumberToObject(o, "size", c->size);
        cJSON_AddNumberToObject(o, "kernel", c->kernel);
        cJSON_AddNumberToObject(o, "z_dim", c->z_dim);
        cJSON_AddItemToObject(o, "enc", cJSON_CreateIntArray(c->enc, RSD_VAE_LEVELS));
        cJSON_AddItemToObject(o, "up", cJSON_CreateIntArray(c->up, 3));
        cJSON_AddNumberToObject(o, "head", c->head);
        cJSON_AddNumberToObject(o, "lambda", c->lambda);
        cJSON_AddNumberToObject(o, "beta", c->beta);
        cJSON_AddNumberToObject(o, "lr", c->lr);
        cJSON_AddNumberToObject(o, "beta1", c->beta1);
        cJSON_AddNumberToObject(o, "beta2", c->beta2);
        cJSON_AddNumberToObject(o, "adam_eps", c->adam_eps);
        cJSON_AddNumberToObject(o, "bn_momentum", c->bn_momentum);
        cJSON_AddNumberToObject(o, "bn_eps", c->bn_eps);
        cJSON_AddNumberToObject(o, "leak", c->leak);
        char *s = cJSON_PrintUnformatted(o);
        cJSON_Delete(o);
        return s;
}

static int get_int(const cJSON *o, const char *key, int *out) {
        const cJSON *j = cJSON_GetObjectItemCaseSensitive(o, key);
        if (!j)
                return 0;
        if (!cJSON_IsNumber(j) || j->valuedouble != floor(j->valuedouble) || fabs(j->valuedouble) > 1e9)
                return -EINVAL;
        *out = (int)j->valuedouble;
        return 0;
}

static int get_float(const cJSON *o, const char *key, float *out) {
        const cJSON *j = cJSON_GetObjectItemCaseSensitive(o, key);
        if (!j)
                return 0;
        if (!cJSON_IsNumber(j))
                return -EINVAL;
        *out = (float)j->valuedouble;
        return 0;
}

static int get_ints(const cJSON *o, const char *key, int *out, int n) {
        const cJSON *j = cJSON_GetObjectItemCaseSensitive(o, key);
        if (!j)
                return 0;
        if (!cJSON_IsArray(j) || cJSON_GetArraySize(j) != n)
                return -EINVAL;
        for (int i = 0; i < n; i++) {
                const cJSON *e = cJSON_GetArrayItem(j, i);
                if (!cJSON_IsNumber(e) || e->valuedouble != floor(e->valuedouble) || fabs(e->valuedouble) > 1e9)
                        return -EINVAL;
                out[i] = (int)e->valuedouble;
        }
        return 0;
}

int rsd_vae_config_from_json(const char *json, rsd_vae_config *c) {
        cJSON *o = json ? cJSON_Parse(json) : NULL;
        if (!cJSON_IsObject(o)) {
                cJSON_Delete(o);
                return -EINVAL;
        }
        rsd_vae_config t;
        int size = 256;
        int r = get_int(o, "size", &size);
        rsd_vae_config_default(&t, size);
        if (r == 0)
                r = get_int(o, "kernel", &t.kernel);
        if (r == 0)
                r = get_int(o, "z_dim", &t.z_dim);
        if (r == 0)
                r = get_ints(o, "enc", t.enc, RSD_VAE_LEVELS);
        if (r == 0)
                r = get_ints(o, "up", t.up, 3);
        if (r == 0)
                r = get_int(o, "head", &t.head);
        const cJSON *var = cJSON_GetObjectItemCaseSensitive(o, "variant");
        if (r == 0 && var)
                r = cJSON_IsString(var) ? rsd_vae_variant_from_string(var->valuestring, &t.variant) : -EINVAL;
        static const struct {
                const char *key;
                size_t off;
        } floats[] = {
                { "lambda", offsetof(rsd_vae_config, lambda) },     { "beta", offsetof(rsd_vae_config, beta) },
                { "lr", offsetof(rsd_vae_config, lr) },             { "beta1", offsetof(rsd_vae_config, beta1) },
                { "beta2", offsetof(rsd_vae_config, beta2) },       { "adam_eps", offsetof(rsd_vae_config, adam_eps) },
                { "bn_momentum", offsetof(rsd_vae_config, bn_momentum) },
                { "bn_eps", offsetof(rsd_vae_config, bn_eps) },     { "leak", offsetof(rsd_vae_config, leak) },
                { "free_bits", offsetof(rsd_vae_config, free_bits) }, { "sigma0", offsetof(rsd_vae_config, sigma0) },
        };
        for (size_t i = 0; r == 0 && i < RSD_ARRAY_SIZE(floats); i++)
                r = get_float(o, floats[i].key, (float *)((char *)&t + floats[i].off));
        cJSON_Delete(o);
        if (r == 0)
                *c = t;
        return r;
}
