/* Maximum-likelihood fitting of a noise model; see fit.h for the likelihood, the optimizer
 * and the confidence intervals. */
#include "daemon/noise/fit.h"

#include <errno.h>
#include <math.h>
#include <pthread.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "common/util.h"

#define P_CLAMP 1e-6

/* ---- data ---- */

void rsd_fit_data_done(rsd_fit_data *d) {
        if (!d)
                return;
        for (int i = 0; i < d->n_scenes; i++) {
                free(d->scenes[i].id);
                free(d->scenes[i].px);
        }
        free(d->scenes);
        d->scenes = NULL;
        d->n_scenes = 0;
}

static bool camera_ok(const rsd_noise_camera *c) {
        return c && c->fx > 0 && isfinite(c->fx) && c->baseline_m > 0 && isfinite(c->baseline_m) &&
               c->depth_scale > 0 && isfinite(c->depth_scale);
}

static bool has_scene(const rsd_fit_data *d, const char *id) {
        for (int i = 0; i < d->n_scenes; i++)
                if (strcmp(d->scenes[i].id, id) == 0)
                        return true;
        return false;
}

/* Takes ownership of px on success. */
static int push_scene(rsd_fit_data *d, const char *id, const rsd_noise_camera *cam,
                      rsd_fit_pixel *px, size_t n) {
        char *idc = strdup(id);
        if (!idc)
                return -ENOMEM;
        rsd_fit_scene *s = realloc(d->scenes, (size_t)(d->n_scenes + 1) * sizeof(*s));
        if (!s) {
                free(idc);
                return -ENOMEM;
        }
        d->scenes = s;
        d->scenes[d->n_scenes++] = (rsd_fit_scene){ .id = idc, .cam = *cam, .px = px, .n_px = n };
        return 0;
}

int rsd_fit_data_add_scene(rsd_fit_data *d, const char *scene_id, const rsd_noise_camera *cam,
                           const rsd_fit_pixel *px, size_t n) {
        if (!d || !scene_id || !camera_ok(cam) || (n > 0 && !px))
                return -EINVAL;
        for (size_t i = 0; i < n; i++)
                if (!(px[i].f.z > 0) || !isfinite(px[i].f.z) || px[i].n < 0 || px[i].k < 0 ||
                    px[i].k > px[i].n)
                        return -EINVAL;
        if (has_scene(d, scene_id))
                return -EEXIST;
        rsd_fit_pixel *c = malloc((n ? n : 1) * sizeof(*c));
        if (!c)
                return -ENOMEM;
        if (n)
                memcpy(c, px, n * sizeof(*c));
        int r = push_scene(d, scene_id, cam, c, n);
        if (r < 0)
                free(c);
        return r;
}

void rsd_fit_subsample_init(rsd_fit_subsample *s) {
        *s = (rsd_fit_subsample){ .max_pixels = 200000, .seed = 0 };
}

static double deg2rad0(float x) {
        return isfinite(x) ? x * (M_PI / 180.0) : 0.0;
}

static double far_inf(float x) {
        return !isfinite(x) || x >= RSD_FEATURE_FAR ? INFINITY : (double)x;
}

void rsd_fit_features_from_planes(const rsd_features *feat, size_t i, rsd_pixel_features *out) {
        const int W = feat->width;
        const int u = (int)(i % (size_t)W), v = (int)(i / (size_t)W);
#define PL(id) (rsd_features_plane(feat, (id))[i])
        rsd_pixel_features_init(out, PL(RSD_FEAT_Z), u, v);
        out->has_normal = isfinite(PL(RSD_FEAT_THETA));
        out->theta = deg2rad0(PL(RSD_FEAT_THETA));
        out->theta_x = deg2rad0(PL(RSD_FEAT_THETA_X));
        out->theta_y = deg2rad0(PL(RSD_FEAT_THETA_Y));
        out->edge_dist = far_inf(PL(RSD_FEAT_EDGE_DIST));
        out->near_edge_offset = far_inf(PL(RSD_FEAT_EDGE_OFFSET));
        out->near_edge_z = NAN;
        float side = PL(RSD_FEAT_EDGE_SIDE);
        if (isfinite(out->near_edge_offset) && !(side > 0)) {
                long ue = lround(u - out->near_edge_offset);
                if (ue >= 0 && ue < W) {
                        float ze = rsd_features_plane(feat, RSD_FEAT_Z)[(size_t)v * (size_t)W + (size_t)ue];
                        if (isfinite(ze) && ze > 0)
                                out->near_edge_z = ze;
                }
        } else if (isfinite(out->near_edge_offset) && side > 0) {
                /* on the nearer surface: the farther one is across the jump next to its border
                 * column ue, on the side away from this pixel (either side at the border) */
                long ue = lround(u - out->near_edge_offset);
                const float *zr = rsd_features_plane(feat, RSD_FEAT_Z) + (size_t)v * (size_t)W;
                float zn = ue >= 0 && ue < W ? zr[ue] : NAN, best = NAN;
                for (int k = -1; k <= 1; k += 2) {
                        long uf = ue + k;
                        if ((out->near_edge_offset > 0 && k > 0) || (out->near_edge_offset < 0 && k < 0) ||
                            uf < 0 || uf >= W)
                                continue;
                        float zf = zr[uf];
                        if (isfinite(zf) && zf > zn && !(zf <= best))
                                best = zf;
                }
                if (isfinite(best) && isfinite(zn) && best > zn)
                        out->far_edge_z = best;
        }
        float vis = PL(RSD_FEAT_VISIBLE), lit = PL(RSD_FEAT_PROJECTOR_LIT);
        out->visible_right = isnan(vis) || vis != 0;
        out->projector_lit = isnan(lit) || lit != 0;
        float luma = PL(RSD_FEAT_LUMA), ir = PL(RSD_FEAT_IR);
        if (isfinite(luma))
                out->luma = luma;
        out->ir = isfinite(ir) ? ir : NAN;
        float tex = PL(RSD_FEAT_TEXTURE), irtex = PL(RSD_FEAT_IR_TEXTURE);
        if (isfinite(tex))
                out->texture = tex;
        else if (isfinite(irtex))
                out->texture = irtex;
        /* the imager that saturates is the IR one (effects.md specular_dropout): its
         * saturation when recorded; colour highlights stand in for it otherwise */
        float hl = PL(RSD_FEAT_HIGHLIGHT), irsat = PL(RSD_FEAT_IR_SATURATION);
        if (isfinite(irsat))
                out->highlight = irsat;
        else if (isfinite(hl))
                out->highlight = hl;
        float bd = PL(RSD_FEAT_BORDER_DIST);
        if (isfinite(bd))
                out->border_dist = bd;
        out->gt_measured = PL(RSD_FEAT_GT_CLASS) == 1.0f;
#undef PL
}

static bool stats_pixel_ok(const rsd_features *feat, const rsd_stats *st, size_t i) {
        float z = rsd_features_plane(feat, RSD_FEAT_Z)[i];
        if (!(z > 0) || !isfinite(z) || st->n_frames <= 0)
                return false;
        if (st->n_valid[i] > 0 && !isfinite(st->mean_offset_m[i]))
                return false;
        return true;
}

int rsd_fit_data_add_stats(rsd_fit_data *d, const char *scene_id, const rsd_noise_camera *cam,
                           const rsd_features *feat, const rsd_stats *st,
                           const rsd_fit_subsample *sub) {
        if (!d || !scene_id || !camera_ok(cam) || !feat || !st || !feat->data ||
            feat->width != st->width || feat->height != st->height || st->n_frames <= 0 ||
            feat->width <= 0 || feat->height <= 0)
                return -EINVAL;
        if (has_scene(d, scene_id))
                return -EEXIST;
        rsd_fit_subsample defs;
        if (!sub) {
                rsd_fit_subsample_init(&defs);
                sub = &defs;
        }
        size_t npix = (size_t)feat->width * (size_t)feat->height, count = 0;
        for (size_t i = 0; i < npix; i++)
                count += stats_pixel_ok(feat, st, i);
        size_t want = sub->max_pixels && sub->max_pixels < count ? sub->max_pixels : count;
        rsd_fit_pixel *px = malloc((want ? want : 1) * sizeof(*px));
        if (!px)
                return -ENOMEM;
        rsd_rng rng;
        rsd_rng_seed(&rng, rsd_hash64(sub->seed ^ 0x66697473756273ULL)); /* "fitsubs" */
        size_t left = count, need = want, got = 0;
        for (size_t i = 0; i < npix && need > 0; i++) {
                if (!stats_pixel_ok(feat, st, i))
                        continue;
                /* selection sampling (Knuth's Algorithm S): exact count, uniform subset */
                bool take = want == count || rsd_rng_uniform(&rng) * (double)left < (double)need;
                left--;
                if (!take)
                        continue;
                need--;
                rsd_fit_pixel *p = &px[got++];
                rsd_fit_features_from_planes(feat, i, &p->f);
                p->n = st->n_frames;
                p->k = st->n_frames - st->n_valid[i];
                int32_t nv = st->n_valid[i];
                p->mean_r = nv > 0 ? st->mean_offset_m[i] : 0.0;
                double sd = st->std_m[i];
                p->m2 = nv >= 2 && isfinite(sd) ? (nv - 1) * sd * sd : 0.0;
                p->n_out = st->n_outlier ? st->n_outlier[i] : 0;
                p->m2_in = st->m2_in ? st->m2_in[i] : p->m2;
        }
        int r = push_scene(d, scene_id, cam, px, got);
        if (r < 0)
                free(px);
        else if (st->n_outlier)
                d->scenes[d->n_scenes - 1].band_px = st->band_px;
        return r;
}

/* ---- likelihood ---- */

static inline double clamp_p(double p) {
        if (!(p >= P_CLAMP))
                return P_CLAMP;
        return p > 1 - P_CLAMP ? 1 - P_CLAMP : p;
}

static inline double bernoulli_nll(double p, const rsd_fit_pixel *x) {
        p = clamp_p(p);
        int nv = x->n - x->k;
        double a = x->k > 0 ? x->k * log(p) : 0.0;
        double b = nv > 0 ? nv * log1p(-p) : 0.0;
        return -(a + b);
}

/* What the likelihood sees of a prediction: dropout p; with a band (fit.h) the outlier
 * probability q and the inliers' variance v with their counts, else the variance v of every
 * valid sample; μ, the mean offset, is not scored. */
typedef struct lik_pt {
        double p, mu, v, q;
        int nv, n_in, n_out;
        double m2;
        bool ok;                /* a Gaussian term (valid samples and a valid component) */
        bool band;
} lik_pt;

static inline lik_pt lik_of(const rsd_pixel_pred *pr, const rsd_fit_pixel *x, const rsd_effect_ctx *c, double qv,
                            double band_px) {
        lik_pt l = { .p = clamp_p(pr->p), .nv = x->n - x->k };
        l.ok = l.nv > 0 && isfinite(pr->mean_z) && isfinite(pr->std_z);
        l.n_in = l.nv;
        l.m2 = x->m2;
        if (l.ok) {
                l.mu = pr->mean_z - x->f.z;
                l.v = pr->std_z * pr->std_z + qv + 1e-18;
                double q, vin;
                if (band_px > 0 && rsd_pixel_pred_band(pr, c, band_px, &q, &vin) == 0) {
                        l.band = true;
                        l.q = clamp_p(q);
                        l.v = vin + qv + 1e-18;
                        l.n_out = x->n_out;
                        l.n_in = l.nv - x->n_out;
                        l.m2 = x->m2_in;
                }
        }
        return l;
}

/* The valid-depth term of fit.h (with a band: the outliers' Bernoulli and the inliers'
 * temporal Gaussian; without: the temporal Gaussian of every valid sample). */
static inline double depth_nll(const lik_pt *l) {
        if (!l->ok)
                return 0;
        double out = 0;
        if (l->band)
                out = -((l->n_out > 0 ? l->n_out * log(l->q) : 0) + (l->n_in > 0 ? l->n_in * log1p(-l->q) : 0));
        if (l->n_in >= 2)
                out += 0.5 * (l->n_in - 1) * log(2 * M_PI * l->v) + l->m2 / (2 * l->v);
        return out;
}

static inline double gauss_nll(const rsd_pixel_pred *pr, const rsd_fit_pixel *x, const rsd_effect_ctx *c,
                               double quant_var, double band_px) {
        lik_pt l = lik_of(pr, x, c, quant_var, band_px);
        return depth_nll(&l);
}

static void scene_ctx(const rsd_fit_scene *sc, const rsd_fit_pixel *x, rsd_effect_ctx *c) {
        c->cam = &sc->cam;
        c->f = &x->f;
        c->z = x->f.z;
        c->fB = sc->cam.fx * sc->cam.baseline_m;
        c->d = c->fB / c->z;
}

void rsd_fit_pixel_nll(const rsd_pixel_pred *pr, const rsd_fit_pixel *x, const rsd_fit_scene *sc,
                       double *dropout, double *depth) {
        rsd_effect_ctx c;
        scene_ctx(sc, x, &c);
        *dropout = bernoulli_nll(pr->p, x);
        double u = sc->cam.depth_scale;
        *depth = gauss_nll(pr, x, &c, u * u / 12.0, sc->band_px);
}

int rsd_fit_pixel_terms(const rsd_pixel_pred *pr, const rsd_fit_pixel *x, const rsd_fit_scene *sc,
                        rsd_fit_terms *t) {
        rsd_effect_ctx c;
        scene_ctx(sc, x, &c);
        double u = sc->cam.depth_scale;
        lik_pt l = lik_of(pr, x, &c, u * u / 12.0, sc->band_px);
        *t = (rsd_fit_terms){ .p = pr->p, .dropout = bernoulli_nll(pr->p, x), .depth = depth_nll(&l),
                              .q = l.ok && l.band ? l.q : NAN, .v = l.ok ? l.v : NAN, .mu = l.ok ? l.mu : NAN,
                              .n_in = l.n_in, .n_out = l.n_out, .m2 = l.m2 };
        return 0;
}

/* ---- evaluation engine ----
 * The pixels of the selected scenes are cut into fixed blocks of BLOCK_PX; every pass computes
 * one partial per block and the partials are summed in block order, so a result does not
 * depend on the number of threads or on which thread ran which block. */

#define BLOCK_PX 4096
#define MAX_THREADS 8
/* A dropout probability moving more than this under a 1e-6-of-range parameter step is a
 * threshold being crossed (invalid_band's margin), not a derivative. */
#define JUMP_P 0.02
#define FD_STEP 1e-6
/* As rsd_pixel_pred_init(), inline. */
#define PRED_INIT { .keep = 1.0 }

typedef struct pool {
        int n_workers;          /* started threads besides the caller */
        pthread_t th[MAX_THREADS - 1];
        pthread_mutex_t mu;
        pthread_cond_t go, done;
        unsigned gen;
        int busy;
        bool quit;
        void (*fn)(void *arg, int block);
        void *arg;
        int n_blocks;
        atomic_int next;
} pool;

static void pool_blocks(pool *P) {
        for (;;) {
                int b = atomic_fetch_add(&P->next, 1);
                if (b >= P->n_blocks)
                        break;
                P->fn(P->arg, b);
        }
}

static void *pool_worker(void *arg) {
        pool *P = arg;
        unsigned seen = 0;
        pthread_mutex_lock(&P->mu);
        for (;;) {
                while (!P->quit && P->gen == seen)
                        pthread_cond_wait(&P->go, &P->mu);
                if (P->quit)
                        break;
                seen = P->gen;
                pthread_mutex_unlock(&P->mu);
                pool_blocks(P);
                pthread_mutex_lock(&P->mu);
                if (--P->busy == 0)
                        pthread_cond_signal(&P->done);
        }
        pthread_mutex_unlock(&P->mu);
        return NULL;
}

/* Starts up to n − 1 workers; fewer (down to none) if the system refuses threads, which only
 * costs speed. */
static void pool_start(pool *P, int n) {
        *P = (pool){ 0 };
        pthread_mutex_init(&P->mu, NULL);
        pthread_cond_init(&P->go, NULL);
        pthread_cond_init(&P->done, NULL);
        atomic_init(&P->next, 0);
        for (int i = 0; i < n - 1 && i < MAX_THREADS - 1; i++) {
                if (pthread_create(&P->th[i], NULL, pool_worker, P) != 0)
                        break;
                P->n_workers++;
        }
}

static void pool_stop(pool *P) {
        pthread_mutex_lock(&P->mu);
        P->quit = true;
        pthread_cond_broadcast(&P->go);
        pthread_mutex_unlock(&P->mu);
        for (int i = 0; i < P->n_workers; i++)
                pthread_join(P->th[i], NULL);
        pthread_cond_destroy(&P->go);
        pthread_cond_destroy(&P->done);
        pthread_mutex_destroy(&P->mu);
}

static void pool_run(pool *P, void (*fn)(void *, int), void *arg, int n_blocks) {
        if (P->n_workers == 0 || n_blocks < 2) {
                for (int b = 0; b < n_blocks; b++)
                        fn(arg, b);
                return;
        }
        pthread_mutex_lock(&P->mu);
        P->fn = fn;
        P->arg = arg;
        P->n_blocks = n_blocks;
        atomic_store(&P->next, 0);
        P->busy = P->n_workers;
        P->gen++;
        pthread_cond_broadcast(&P->go);
        pthread_mutex_unlock(&P->mu);
        pool_blocks(P);
        pthread_mutex_lock(&P->mu);
        while (P->busy > 0)
                pthread_cond_wait(&P->done, &P->mu);
        pthread_mutex_unlock(&P->mu);
}

static int auto_threads(void) {
        long n = sysconf(_SC_NPROCESSORS_ONLN);
        return n < 1 ? 1 : n > MAX_THREADS ? MAX_THREADS : (int)n;
}

typedef struct blk {
        const rsd_fit_scene *sc;
        size_t lo, hi;          /* pixel range of the scene */
        size_t base;            /* first cache slot */
        double qv;              /* u²/12 of the scene's depth unit */
} blk;

/* The accumulators of the effects a cached evaluation keeps fixed. In dropout-only mode keep
 * is the fixed effects' keep (0 where the bias forces p = 1), var_d holds the pixel's whole
 * Gaussian term, which dropout-only effects cannot change, and var_grid the Bernoulli term
 * with the fixed effects alone. keep NaN: pixel not scored. */
typedef struct rest_px {
        double keep, var_d, var_grid, bias_d, disp_grid, w_alt, w_fly, d_alt;
} rest_px;

typedef struct nll_part {
        double drop, depth, frames, valid;
        size_t px;
} nll_part;

typedef struct engine {
        int n_eff, n_par, max_eff_par;
        const rsd_effect_desc **eff;
        int *off;               /* first parameter of effect i */
        int *eff_of;            /* effect of parameter j */
        blk *blocks;
        int n_blocks;
        size_t n_px;
        nll_part *parts;        /* per block */
        pool pool;
        bool pool_on;
        rest_px *rest;          /* n_px slots, allocated on first use */
        bool *excl;             /* per effect: re-run by cached evaluations */
        bool drop_only;
        int cache_eff;          /* the single effect the cache leaves out; -1: none built */
        int evals;
} engine;

static bool model_camera_ok(const rsd_noise_camera *c) {
        /* what rsd_noise_model_predict() accepts */
        return c->fx > 0 && c->baseline_m > 0 && c->depth_scale > 0 && isfinite(c->fx) &&
               isfinite(c->baseline_m);
}

static void engine_done(engine *e) {
        if (e->pool_on)
                pool_stop(&e->pool);
        free(e->eff);
        free(e->off);
        free(e->eff_of);
        free(e->blocks);
        free(e->parts);
        free(e->rest);
        free(e->excl);
        *e = (engine){ 0 };
}

/* threads: 0 = online CPUs (at most MAX_THREADS). */
static int engine_init(engine *e, const rsd_noise_model *m, const rsd_fit_data *d, const bool *use,
                       int threads) {
        *e = (engine){ .cache_eff = -1 };
        e->n_eff = rsd_noise_model_n_effects(m);
        e->n_par = rsd_noise_model_n_params(m);
        size_t ne = (size_t)(e->n_eff > 0 ? e->n_eff : 1), np = (size_t)(e->n_par > 0 ? e->n_par : 1);
        e->eff = calloc(ne, sizeof(*e->eff));
        e->off = calloc(ne, sizeof(int));
        e->excl = calloc(ne, sizeof(bool));
        e->eff_of = calloc(np, sizeof(int));
        size_t nb = 0;
        for (int s = 0; s < d->n_scenes; s++)
                if ((!use || use[s]) && model_camera_ok(&d->scenes[s].cam))
                        nb += (d->scenes[s].n_px + BLOCK_PX - 1) / BLOCK_PX;
        if (nb > INT32_MAX)
                nb = 0; /* cannot happen with RSD_FEATURES_MAX_PIXELS-sized scenes */
        e->blocks = calloc(nb ? nb : 1, sizeof(blk));
        e->parts = calloc(nb ? nb : 1, sizeof(nll_part));
        if (!e->eff || !e->off || !e->excl || !e->eff_of || !e->blocks || !e->parts) {
                engine_done(e);
                return -ENOMEM;
        }
        for (int i = 0, k = 0; i < e->n_eff; i++) {
                e->eff[i] = rsd_noise_model_effect(m, i);
                e->off[i] = k;
                for (int j = 0; j < e->eff[i]->n_params; j++)
                        e->eff_of[k + j] = i;
                k += e->eff[i]->n_params;
                if (e->eff[i]->n_params > e->max_eff_par)
                        e->max_eff_par = e->eff[i]->n_params;
        }
        for (int s = 0; s < d->n_scenes; s++) {
                const rsd_fit_scene *sc = &d->scenes[s];
                if ((use && !use[s]) || !model_camera_ok(&sc->cam))
                        continue;
                for (size_t lo = 0; lo < sc->n_px; lo += BLOCK_PX) {
                        size_t hi = lo + BLOCK_PX < sc->n_px ? lo + BLOCK_PX : sc->n_px;
                        e->blocks[e->n_blocks++] = (blk){
                                .sc = sc, .lo = lo, .hi = hi, .base = e->n_px,
                                .qv = sc->cam.depth_scale * sc->cam.depth_scale / 12.0,
                        };
                        e->n_px += hi - lo;
                }
        }
        int nt = threads > 0 ? (threads < MAX_THREADS ? threads : MAX_THREADS) : auto_threads();
        if (nt > e->n_blocks)
                nt = e->n_blocks;
        pool_start(&e->pool, nt);
        e->pool_on = true;
        return 0;
}

/* The effect context of a scored pixel; false when rsd_fit_nll_eval() skips it. */
static inline bool px_ctx(const blk *B, const rsd_fit_pixel *x, rsd_effect_ctx *c) {
        double z = x->f.z;
        if (x->n <= 0 || !(z > 0) || !isfinite(z))
                return false;
        c->cam = &B->sc->cam;
        c->f = &x->f;
        c->z = z;
        c->fB = B->sc->cam.fx * B->sc->cam.baseline_m;
        c->d = c->fB / z;
        return true;
}

static inline void part_add(nll_part *a, const rsd_fit_pixel *x, double dr, double de) {
        a->drop += dr;
        a->depth += de;
        a->frames += x->n;
        a->valid += x->n - x->k;
        a->px++;
}

typedef struct job {
        engine *e;
        const double *x;        /* parameter vector */
        /* Jacobian pass: nq parameters q_par[], each with its effect's parameter block
         * perturbed (q_pp + q·max_eff_par) and the step in transformed units (q_dt) */
        int nq;
        const int *q_par;
        const double *q_pp;
        const double *q_dt;
        double *jac;            /* per block: g[nq], F[nq·nq] (upper), jumps[nq] */
        char *scratch;          /* per block */
        size_t scratch_sz;
} job;

static void job_full(void *arg, int b) {
        const job *J = arg;
        engine *e = J->e;
        const blk *B = &e->blocks[b];
        nll_part a = { 0 };
        for (size_t i = B->lo; i < B->hi; i++) {
                const rsd_fit_pixel *x = &B->sc->px[i];
                rsd_effect_ctx c;
                if (!px_ctx(B, x, &c))
                        continue;
                rsd_pixel_pred pr = PRED_INIT;
                for (int k = 0; k < e->n_eff; k++)
                        e->eff[k]->predict(&c, J->x + e->off[k], &pr);
                rsd_pixel_pred_finish(&pr, &c);
                part_add(&a, x, bernoulli_nll(pr.p, x), gauss_nll(&pr, x, &c, B->qv, B->sc->band_px));
        }
        e->parts[b] = a;
}

static void job_build(void *arg, int b) {
        const job *J = arg;
        engine *e = J->e;
        const blk *B = &e->blocks[b];
        for (size_t i = B->lo; i < B->hi; i++) {
                const rsd_fit_pixel *x = &B->sc->px[i];
                rest_px *r = &e->rest[B->base + (i - B->lo)];
                rsd_effect_ctx c;
                if (!px_ctx(B, x, &c)) {
                        r->keep = NAN;
                        continue;
                }
                rsd_pixel_pred pr = PRED_INIT;
                for (int k = 0; k < e->n_eff; k++)
                        if (!e->excl[k])
                                e->eff[k]->predict(&c, J->x + e->off[k], &pr);
                if (e->drop_only) {
                        rsd_pixel_pred fin = pr;
                        rsd_pixel_pred_finish(&fin, &c);
                        r->keep = isnan(fin.mean_z) ? 0.0 : pr.keep;
                        r->var_d = gauss_nll(&fin, x, &c, B->qv, B->sc->band_px);
                        /* the Bernoulli term where the varied effect does not act (keep 1):
                         * most pixels for invalid_band and occlusion_shadow */
                        double p = 1.0 - r->keep;
                        r->var_grid = bernoulli_nll(p < 0 ? 0 : p > 1 ? 1 : p, x);
                        continue;
                }
                *r = (rest_px){ .keep = pr.keep, .var_d = pr.var_d, .var_grid = pr.var_grid,
                                .bias_d = pr.bias_d, .disp_grid = pr.disp_grid, .w_alt = pr.w_alt,
                                .w_fly = pr.w_fly, .d_alt = pr.d_alt };
        }
}

static void job_cached(void *arg, int b) {
        const job *J = arg;
        engine *e = J->e;
        const blk *B = &e->blocks[b];
        nll_part a = { 0 };
        for (size_t i = B->lo; i < B->hi; i++) {
                const rsd_fit_pixel *x = &B->sc->px[i];
                const rest_px *r = &e->rest[B->base + (i - B->lo)];
                rsd_effect_ctx c;
                if (isnan(r->keep) || !px_ctx(B, x, &c))
                        continue;
                rsd_pixel_pred pr = PRED_INIT;
                pr.keep = r->keep;
                if (e->drop_only) {
                        for (int k = 0; k < e->n_eff; k++)
                                if (e->excl[k])
                                        e->eff[k]->predict(&c, J->x + e->off[k], &pr);
                        double p = 1.0 - pr.keep;
                        double dr = pr.keep == r->keep ? r->var_grid
                                                       : bernoulli_nll(p < 0 ? 0 : p > 1 ? 1 : p, x);
                        part_add(&a, x, dr, r->var_d);
                        continue;
                }
                pr.var_d = r->var_d;
                pr.var_grid = r->var_grid;
                pr.bias_d = r->bias_d;
                pr.disp_grid = r->disp_grid;
                pr.w_alt = r->w_alt;
                pr.w_fly = r->w_fly;
                pr.d_alt = r->d_alt;
                for (int k = 0; k < e->n_eff; k++)
                        if (e->excl[k])
                                e->eff[k]->predict(&c, J->x + e->off[k], &pr);
                rsd_pixel_pred_finish(&pr, &c);
                part_add(&a, x, bernoulli_nll(pr.p, x), gauss_nll(&pr, x, &c, B->qv, B->sc->band_px));
        }
        e->parts[b] = a;
}

/* Adds effect contribution s (from a fresh rsd_pixel_pred_init()) into acc, as if its effect
 * had run on acc: products and sums commute, and the grid and the mixture each have a single
 * writer in a model, whose values replace the others'. Effects only write their output. */
static inline void pred_merge(rsd_pixel_pred *acc, const rsd_pixel_pred *s) {
        acc->keep *= s->keep;
        acc->var_d += s->var_d;
        acc->bias_d += s->bias_d;
        if (s->disp_grid != 0 || s->var_grid != 0) {
                acc->disp_grid = s->disp_grid;
                acc->var_grid = s->var_grid;
        }
        if (s->w_alt != 0 || s->w_fly != 0 || s->d_alt != 0) {
                acc->w_alt = s->w_alt;
                acc->w_fly = s->w_fly;
                acc->d_alt = s->d_alt;
        }
}

static size_t jac_scratch_size(const engine *e, int nq) {
        size_t sz = (size_t)(2 * (e->n_eff > 0 ? e->n_eff : 1)) * sizeof(rsd_pixel_pred) +
                    (size_t)(4 * (nq > 0 ? nq : 1)) * sizeof(double) + (size_t)(nq > 0 ? nq : 1) * sizeof(int);
        return (sz + 15) & ~(size_t)15; /* blocks' scratch stays aligned */
}

/* Per pixel: forward differences of (p, μ, v) along each listed parameter, from the effects'
 * separate contributions (only the perturbed effect is re-run); accumulates the gradient of
 * the NLL and the expected (Fisher) information of the Bernoulli and Gaussian terms:
 *   g = Σ Jᵀ ∂ℓ/∂(p, μ, v),  F = Σ Jᵀ diag(n/(p(1−p)), 0, (n_v − 1)/(2v²)) J
 * (the temporal depth term does not depend on μ).
 * A pixel where the step crosses a threshold contributes nothing along that parameter and is
 * counted in jumps. */
static void job_jac(void *arg, int b) {
        const job *J = arg;
        engine *e = J->e;
        const blk *B = &e->blocks[b];
        const int nq = J->nq, ne = e->n_eff;
        double *g = J->jac + (size_t)b * (size_t)(nq * nq + 2 * nq);
        double *F = g + nq, *jumps = F + nq * nq;
        rsd_pixel_pred *con = (rsd_pixel_pred *)(J->scratch + (size_t)b * J->scratch_sz);
        rsd_pixel_pred *rest = con + (ne > 0 ? ne : 1);
        double *Jp = (double *)(rest + (ne > 0 ? ne : 1)), *Jm = Jp + nq, *Jv = Jm + nq, *Jq = Jv + nq;
        int *nz = (int *)(Jq + nq);
        nll_part a = { 0 };
        for (size_t i = B->lo; i < B->hi; i++) {
                const rsd_fit_pixel *x = &B->sc->px[i];
                rsd_effect_ctx c;
                if (!px_ctx(B, x, &c))
                        continue;
                rsd_pixel_pred pr = PRED_INIT;
                for (int k = 0; k < ne; k++) {
                        con[k] = (rsd_pixel_pred)PRED_INIT;
                        e->eff[k]->predict(&c, J->x + e->off[k], &con[k]);
                        pred_merge(&pr, &con[k]);
                }
                rsd_pixel_pred_finish(&pr, &c);
                part_add(&a, x, 0, 0); /* counts only: the NLL comes from full passes */
                lik_pt l0 = lik_of(&pr, x, &c, B->qv, B->sc->band_px);
                int nv = x->n - x->k;
                double dlp = -x->k / l0.p + nv / (1 - l0.p), Ip = x->n / (l0.p * (1 - l0.p));
                double dlm = 0, dlv = 0, Im = 0, Iv = 0, dlq = 0, Iq = 0;
                if (l0.ok && l0.n_in >= 2) {
                        /* the temporal term has no μ: only the variance is informed */
                        dlv = (l0.n_in - 1) / (2 * l0.v) - l0.m2 / (2 * l0.v * l0.v);
                        Iv = (l0.n_in - 1) / (2 * l0.v * l0.v);
                }
                if (l0.ok && l0.band) {
                        dlq = -l0.n_out / l0.q + l0.n_in / (1 - l0.q);
                        Iq = nv / (l0.q * (1 - l0.q));
                }
                /* the perturbed effect's own contribution first: unchanged → no derivative;
                 * only its keep changed → only p moves, from the others' keep (no finish) */
                bool forced = isnan(pr.mean_z); /* the bias forces p = 1 */
                int rest_of = -1;
                double rest_keep = 1;
                bool have_rest = false;
                int n_nz = 0;
                for (int q = 0; q < nq; q++) {
                        int k = e->eff_of[J->q_par[q]];
                        if (k != rest_of) {
                                rest_keep = 1;
                                for (int k2 = 0; k2 < ne; k2++)
                                        if (k2 != k)
                                                rest_keep *= con[k2].keep;
                                rest_of = k;
                                have_rest = false;
                        }
                        Jp[q] = Jm[q] = Jv[q] = Jq[q] = 0;
                        rsd_pixel_pred pc = PRED_INIT;
                        e->eff[k]->predict(&c, J->q_pp + (size_t)q * (size_t)e->max_eff_par, &pc);
                        const rsd_pixel_pred *b0 = &con[k];
                        bool same_noise = pc.var_d == b0->var_d && pc.bias_d == b0->bias_d &&
                                          pc.disp_grid == b0->disp_grid && pc.var_grid == b0->var_grid &&
                                          pc.w_alt == b0->w_alt && pc.w_fly == b0->w_fly &&
                                          pc.d_alt == b0->d_alt;
                        double h = J->q_dt[q];
                        if (same_noise) {
                                if (pc.keep == b0->keep || forced)
                                        continue;
                                double pb = 1 - rest_keep * b0->keep, p1 = 1 - rest_keep * pc.keep;
                                pb = clamp_p(pb < 0 ? 0 : pb > 1 ? 1 : pb);
                                p1 = clamp_p(p1 < 0 ? 0 : p1 > 1 ? 1 : p1);
                                if (fabs(p1 - pb) > JUMP_P) {
                                        jumps[q] += 1;
                                        continue;
                                }
                                Jp[q] = (p1 - pb) / h;
                                if (Jp[q] != 0)
                                        nz[n_nz++] = q;
                                continue;
                        }
                        if (!have_rest) {
                                rest[0] = (rsd_pixel_pred)PRED_INIT;
                                for (int k2 = 0; k2 < ne; k2++)
                                        if (k2 != k)
                                                pred_merge(&rest[0], &con[k2]);
                                have_rest = true;
                        }
                        rsd_pixel_pred p1 = rest[0];
                        pred_merge(&p1, &pc);
                        rsd_pixel_pred_finish(&p1, &c);
                        lik_pt l1 = lik_of(&p1, x, &c, B->qv, B->sc->band_px);
                        if (l1.ok != l0.ok || l1.band != l0.band || fabs(l1.p - l0.p) > JUMP_P ||
                            (l0.band && fabs(l1.q - l0.q) > JUMP_P) ||
                            (l0.ok && (fabs(l1.v - l0.v) > 0.25 * l0.v ||
                                       fabs(l1.mu - l0.mu) > 0.25 * sqrt(l0.v)))) {
                                jumps[q] += 1;
                                continue;
                        }
                        Jp[q] = (l1.p - l0.p) / h;
                        if (l0.ok) {
                                Jm[q] = (l1.mu - l0.mu) / h;
                                Jv[q] = (l1.v - l0.v) / h;
                                if (l0.band)
                                        Jq[q] = (l1.q - l0.q) / h;
                        }
                        if (Jp[q] != 0 || Jm[q] != 0 || Jv[q] != 0 || Jq[q] != 0)
                                nz[n_nz++] = q;
                }
                /* only the parameters that move this pixel (nz ascending) */
                for (int a1 = 0; a1 < n_nz; a1++) {
                        int q = nz[a1];
                        g[q] += dlp * Jp[q] + dlm * Jm[q] + dlv * Jv[q] + dlq * Jq[q];
                        double ap = Ip * Jp[q], am = Im * Jm[q], av = Iv * Jv[q], aq = Iq * Jq[q];
                        double *Fq = F + (size_t)q * (size_t)nq;
                        for (int a2 = a1; a2 < n_nz; a2++) {
                                int r = nz[a2];
                                Fq[r] += ap * Jp[r] + am * Jm[r] + av * Jv[r] + aq * Jq[r];
                        }
                }
        }
        e->parts[b] = a;
}

static int sum_parts(const engine *e, rsd_fit_nll *ret) {
        rsd_fit_nll a = { 0 };
        for (int b = 0; b < e->n_blocks; b++) {
                const nll_part *p = &e->parts[b];
                a.dropout += p->drop;
                a.depth += p->depth;
                a.n_pixel_frames += p->frames;
                a.n_valid += p->valid;
                a.n_pixels += p->px;
        }
        if (!(a.n_pixel_frames > 0))
                return -EINVAL;
        a.total = a.dropout + a.depth;
        a.per_frame = a.total / a.n_pixel_frames;
        *ret = a;
        return 0;
}

static int engine_nll(engine *e, const double *x, rsd_fit_nll *ret) {
        job J = { .e = e, .x = x };
        e->evals++;
        pool_run(&e->pool, job_full, &J, e->n_blocks);
        return sum_parts(e, ret);
}

/* Builds the cache that leaves out effect k, with the other effects at x. */
static int engine_cache(engine *e, const double *x, int k) {
        if (!e->rest) {
                e->rest = malloc((e->n_px ? e->n_px : 1) * sizeof(rest_px));
                if (!e->rest)
                        return -ENOMEM;
        }
        for (int i = 0; i < e->n_eff; i++)
                e->excl[i] = i == k;
        e->drop_only = e->eff[k]->channels == RSD_CHANNEL_DROPOUT;
        job J = { .e = e, .x = x };
        pool_run(&e->pool, job_build, &J, e->n_blocks);
        e->cache_eff = k;
        return 0;
}

static double engine_cached_total(engine *e, const double *x) {
        job J = { .e = e, .x = x };
        e->evals++;
        pool_run(&e->pool, job_cached, &J, e->n_blocks);
        rsd_fit_nll r;
        return sum_parts(e, &r) < 0 || !isfinite(r.total) ? INFINITY : r.total;
}

int rsd_fit_nll_eval(const rsd_noise_model *m, const rsd_fit_data *d, const bool *use,
                     rsd_fit_nll *ret) {
        if (!m || !d || !ret)
                return -EINVAL;
        engine e;
        int r = engine_init(&e, m, d, use, 0);
        if (r < 0)
                return r;
        double *x = calloc((size_t)(e.n_par > 0 ? e.n_par : 1), sizeof(double));
        if (!x) {
                engine_done(&e);
                return -ENOMEM;
        }
        rsd_noise_model_params_vector(m, x, e.n_par);
        r = engine_nll(&e, x, ret);
        free(x);
        engine_done(&e);
        return r;
}

/* ---- optimizer ---- */

void rsd_fit_options_init(rsd_fit_options *o) {
        *o = (rsd_fit_options){ .max_sweeps = 100, .xtol = 1e-5, .threads = 0 };
}

void rsd_fit_result_done(rsd_fit_result *r) {
        if (!r)
                return;
        free(r->params);
        r->params = NULL;
        r->n_params = 0;
}

typedef struct fit_ctx {
        engine *e;
        int n;
        double *x;              /* current natural values */
        double *lo, *hi;
        bool *logsp;
        const rsd_fit_param *par;
        bool *smooth;           /* the last scoring pass had a usable derivative along j */
        bool *thresh;           /* a step along j crossed a per-pixel threshold: no more
                                 * derivatives along it in this fit */
        double n_frames;        /* Σ n of the selected pixels */
        double ftol;            /* smallest decrease taken as one: above rounding noise */
} fit_ctx;

static double to_t(const fit_ctx *c, int j, double x) {
        return c->logsp[j] ? log(x) : x;
}
static double from_t(const fit_ctx *c, int j, double t) {
        double x = c->logsp[j] ? exp(t) : t;
        return x < c->lo[j] ? c->lo[j] : x > c->hi[j] ? c->hi[j] : x;
}
static double t_range(const fit_ctx *c, int j) {
        return to_t(c, j, c->hi[j]) - to_t(c, j, c->lo[j]);
}

static double eval_full(fit_ctx *c, const double *x) {
        rsd_fit_nll r;
        if (engine_nll(c->e, x, &r) < 0 || !isfinite(r.total))
                return INFINITY;
        return r.total;
}

/* f along coordinate j at transformed t, the other coordinates at c->x; the cache must leave
 * out j's effect. */
static double eval_coord(fit_ctx *c, double *work, int j, double t) {
        memcpy(work, c->x, (size_t)c->n * sizeof(double));
        work[j] = from_t(c, j, t);
        return engine_cached_total(c->e, work);
}

/* Golden-section minimisation of coordinate j within [a, b] (transformed); updates c->x[j]
 * and *f only on improvement. Returns the transformed move. */
static double line_min(fit_ctx *c, double *work, int j, double *f, double *half_width,
                       double xtol) {
        const double g = 0.3819660112501051; /* 2 − φ */
        double ta = to_t(c, j, c->lo[j]), tb = to_t(c, j, c->hi[j]);
        double range = tb - ta, tol = xtol * range;
        double best_t = to_t(c, j, c->x[j]), best_f = *f;
        double H = *half_width;
        for (int widen = 0; widen < 40; widen++) {
                double a0 = fmax(ta, best_t - H), b0 = fmin(tb, best_t + H);
                double a = a0, b = b0;
                double x1 = a + g * (b - a), x2 = b - g * (b - a);
                double f1 = eval_coord(c, work, j, x1), f2 = eval_coord(c, work, j, x2);
                if (f1 < best_f) { best_f = f1; best_t = x1; }
                if (f2 < best_f) { best_f = f2; best_t = x2; }
                while (b - a > tol) {
                        if (f1 <= f2) {
                                b = x2; x2 = x1; f2 = f1;
                                x1 = a + g * (b - a);
                                f1 = eval_coord(c, work, j, x1);
                                if (f1 < best_f) { best_f = f1; best_t = x1; }
                        } else {
                                a = x1; x1 = x2; f1 = f2;
                                x2 = b - g * (b - a);
                                f2 = eval_coord(c, work, j, x2);
                                if (f2 < best_f) { best_f = f2; best_t = x2; }
                        }
                }
                /* the minimum sits on an edge of the local bracket that is not a bound: recentre
                 * there and widen */
                bool on_lo = a0 > ta && best_t - a0 < 2 * tol;
                bool on_hi = b0 < tb && b0 - best_t < 2 * tol;
                if (!on_lo && !on_hi)
                        break;
                H = fmin(2 * H, range);
        }
        /* a decrease within rounding noise is no decrease: on a flat direction the noise would
         * otherwise move the parameter at random */
        double move = 0;
        if (best_f < *f - c->ftol) {
                move = fabs(best_t - to_t(c, j, c->x[j]));
                c->x[j] = from_t(c, j, best_t);
                *f = best_f;
        }
        /* next bracket: a few times the last move, at least 100 tolerances, at most ¼ range */
        double nh = fmax(4 * move, 100 * tol);
        *half_width = fmin(nh, 0.25 * range);
        return move;
}

/* For a parameter with a usable derivative after the scoring phase: probes t ± 10·xtol (one
 * side at a bound) and runs the line search only when a probe is lower. A parameter that
 * passes is within 5·xtol of its coordinate minimum (for a locally convex NLL). */
static double probe_min(fit_ctx *c, double *work, int j, double *f, double *half_width,
                        double xtol) {
        double t = to_t(c, j, c->x[j]), d = 10 * xtol * t_range(c, j);
        double ta = to_t(c, j, c->lo[j]), tb = to_t(c, j, c->hi[j]);
        bool lower = (t - d >= ta && eval_coord(c, work, j, t - d) < *f - c->ftol) ||
                     (t + d <= tb && eval_coord(c, work, j, t + d) < *f - c->ftol);
        return lower ? line_min(c, work, j, f, half_width, xtol) : 0.0;
}

/* For a parameter without a usable derivative (a threshold, or no information here): probes
 * t ± ½H and t ± H of the current bracket half-width H and runs the line search only when a
 * probe is lower, so a parameter that changes nothing costs four evaluations a sweep. */
static double scan_min(fit_ctx *c, double *work, int j, double *f, double *half_width,
                       double xtol) {
        double t = to_t(c, j, c->x[j]), H = *half_width;
        double ta = to_t(c, j, c->lo[j]), tb = to_t(c, j, c->hi[j]);
        static const double at[4] = { -0.5, 0.5, -1, 1 };
        for (int q = 0; q < 4; q++) {
                double tq = t + at[q] * H;
                if (tq < ta || tq > tb)
                        continue;
                if (eval_coord(c, work, j, tq) < *f - c->ftol)
                        return line_min(c, work, j, f, half_width, xtol);
        }
        return 0.0;
}

/* Cholesky factorisation of the k×k SPD matrix a (row-major) into L; false if not SPD. */
static bool cholesky(const double *a, double *L, int k) {
        memset(L, 0, (size_t)k * (size_t)k * sizeof(double));
        for (int i = 0; i < k; i++)
                for (int j = 0; j <= i; j++) {
                        double s = a[i * k + j];
                        for (int q = 0; q < j; q++)
                                s -= L[i * k + q] * L[j * k + q];
                        if (i == j) {
                                if (!(s > 0))
                                        return false;
                                L[i * k + i] = sqrt(s);
                        } else
                                L[i * k + j] = s / L[j * k + j];
                }
        return true;
}

/* Solves L Lᵀ y = y in place. */
static void chol_solve(const double *L, double *y, int k) {
        for (int i = 0; i < k; i++) {
                double s = y[i];
                for (int q = 0; q < i; q++)
                        s -= L[i * k + q] * y[q];
                y[i] = s / L[i * k + i];
        }
        for (int i = k - 1; i >= 0; i--) {
                double s = y[i];
                for (int q = i + 1; q < k; q++)
                        s -= L[q * k + i] * y[q];
                y[i] = s / L[i * k + i];
        }
}

/* Inverse of the k×k SPD matrix a, in place; false if not SPD. */
static bool spd_inverse(double *a, int k) {
        double *L = calloc((size_t)k * (size_t)k, sizeof(double));
        double *inv = calloc((size_t)k * (size_t)k, sizeof(double));
        bool ok = L && inv && cholesky(a, L, k);
        for (int col = 0; ok && col < k; col++) {
                double *y = inv + (size_t)col * (size_t)k; /* stored as a row, symmetric */
                for (int i = 0; i < k; i++)
                        y[i] = i == col ? 1.0 : 0.0;
                chol_solve(L, y, k);
        }
        if (ok)
                memcpy(a, inv, (size_t)k * (size_t)k * sizeof(double));
        free(L);
        free(inv);
        return ok;
}

/* Gradient and Fisher information in transformed units over the free parameters (listed in
 * q_par[0..nq)), at c->x; F is filled symmetric. */
typedef struct jac_out {
        int nq;
        int *q_par;
        double *g, *F, *jumps;
} jac_out;

static void jac_out_free(jac_out *o) {
        free(o->q_par);
        free(o->g);
        free(o->F);
        free(o->jumps);
        *o = (jac_out){ 0 };
}

static bool jac_skips(const fit_ctx *c, int j) {
        return c->par[j].fixed || c->thresh[j];
}

static int jac_pass(fit_ctx *c, jac_out *o) {
        engine *e = c->e;
        int nq = 0;
        for (int j = 0; j < c->n; j++)
                nq += !jac_skips(c, j);
        *o = (jac_out){ .nq = nq };
        size_t nqs = (size_t)(nq > 0 ? nq : 1), mp = (size_t)(e->max_eff_par > 0 ? e->max_eff_par : 1);
        size_t stride = (size_t)(nq * nq + 2 * nq);
        job J = { .e = e, .x = c->x, .nq = nq, .scratch_sz = jac_scratch_size(e, nq) };
        o->q_par = calloc(nqs, sizeof(int));
        o->g = calloc(nqs, sizeof(double));
        o->F = calloc(nqs * nqs, sizeof(double));
        o->jumps = calloc(nqs, sizeof(double));
        double *q_pp = calloc(nqs * mp, sizeof(double)), *q_dt = calloc(nqs, sizeof(double));
        J.jac = calloc((size_t)(e->n_blocks ? e->n_blocks : 1) * (stride ? stride : 1), sizeof(double));
        J.scratch = malloc((size_t)(e->n_blocks ? e->n_blocks : 1) * J.scratch_sz);
        int rc = 0;
        if (!o->q_par || !o->g || !o->F || !o->jumps || !q_pp || !q_dt || !J.jac || !J.scratch) {
                rc = -ENOMEM;
                goto out;
        }
        for (int j = 0, q = 0; j < c->n; j++) {
                if (jac_skips(c, j))
                        continue;
                int k = e->eff_of[j];
                o->q_par[q] = j;
                double t = to_t(c, j, c->x[j]), h = FD_STEP * t_range(c, j);
                if (t + h > to_t(c, j, c->hi[j]))
                        h = -h;
                double xv = from_t(c, j, t + h);
                q_dt[q] = to_t(c, j, xv) - t;
                if (q_dt[q] == 0) /* cannot step (a zero-width range is fixed already) */
                        q_dt[q] = INFINITY;
                double *pp = q_pp + (size_t)q * mp;
                memcpy(pp, c->x + e->off[k], (size_t)e->eff[k]->n_params * sizeof(double));
                pp[j - e->off[k]] = xv;
                q++;
        }
        J.q_par = o->q_par;
        J.q_pp = q_pp;
        J.q_dt = q_dt;
        e->evals++;
        pool_run(&e->pool, job_jac, &J, e->n_blocks);
        rsd_fit_nll nl;
        if ((rc = sum_parts(e, &nl)) < 0)
                goto out;
        for (int b = 0; b < e->n_blocks; b++) {
                const double *s = J.jac + (size_t)b * stride;
                for (int q = 0; q < nq; q++) {
                        o->g[q] += s[q];
                        o->jumps[q] += s[nq + nq * nq + q];
                        for (int r = q; r < nq; r++)
                                o->F[q * nq + r] += s[nq + q * nq + r];
                }
        }
        for (int q = 0; q < nq; q++)
                for (int r = 0; r < q; r++)
                        o->F[q * nq + r] = o->F[r * nq + q];
out:
        free(q_pp);
        free(q_dt);
        free(J.jac);
        free(J.scratch);
        if (rc < 0)
                jac_out_free(o);
        return rc;
}

/* xt = c->x moved by alpha·δ along the parameters S[0..ns) (transformed units), projected onto
 * the bounds; *gd = g·(the projected step). Returns the largest move as a share of its range. */
static double project_step(const fit_ctx *c, const jac_out *J, const int *S, int ns,
                           const double *dl, double alpha, double *xt, double *gd) {
        memcpy(xt, c->x, (size_t)c->n * sizeof(double));
        double max_move = 0;
        *gd = 0;
        for (int a = 0; a < ns; a++) {
                int j = J->q_par[S[a]];
                double t = to_t(c, j, c->x[j]);
                double tn = fmin(to_t(c, j, c->hi[j]), fmax(to_t(c, j, c->lo[j]), t + alpha * dl[a]));
                xt[j] = from_t(c, j, tn);
                double dt = to_t(c, j, xt[j]) - t;
                *gd += J->g[S[a]] * dt;
                max_move = fmax(max_move, fabs(dt) / t_range(c, j));
        }
        return max_move;
}

/* dl: the damped step over S[0..ns). Components leaving [lo, hi] are set to reach the bound;
 * the rest is re-solved with them fixed: (A_ff) δ_f = −g_f − A_fc δ_c. Returns the number of
 * clipped components, or -1 when the reduced system is not positive definite. A and L are
 * scratch (ns×ns); work holds ns doubles. */
static int clip_resolve(const fit_ctx *c, const jac_out *J, const int *S, int ns, double *A,
                        double *L, double lambda, double *dl, double *work) {
        int nc = 0;
        bool *clip = (bool *)(work + ns);
        for (int a = 0; a < ns; a++) {
                int j = J->q_par[S[a]];
                double t = to_t(c, j, c->x[j]), ta = to_t(c, j, c->lo[j]), tb = to_t(c, j, c->hi[j]);
                clip[a] = t + dl[a] < ta || t + dl[a] > tb;
                if (clip[a]) {
                        dl[a] = (t + dl[a] < ta ? ta : tb) - t;
                        nc++;
                }
        }
        if (nc == 0 || nc == ns)
                return nc;
        int nf = 0;
        for (int a = 0; a < ns; a++) {
                if (clip[a])
                        continue;
                double rhs = -J->g[S[a]];
                for (int b = 0; b < ns; b++)
                        if (clip[b])
                                rhs -= J->F[S[a] * J->nq + S[b]] * dl[b];
                work[nf] = rhs;
                int f2 = 0;
                for (int b = 0; b < ns; b++) {
                        if (clip[b])
                                continue;
                        A[nf * (ns - nc) + f2] = J->F[S[a] * J->nq + S[b]] * (a == b ? 1 + lambda : 1);
                        f2++;
                }
                nf++;
        }
        if (!cholesky(A, L, nf))
                return -1;
        chol_solve(L, work, nf);
        for (int a = 0, q = 0; a < ns; a++)
                if (!clip[a])
                        dl[a] = work[q++];
        return nc;
}

/* Fisher scoring with Levenberg–Marquardt damping over the parameters with a usable
 * derivative, projected onto the bounds; only steps that lower the NLL are taken. */
static int lm_phase(fit_ctx *c, double *f, double xtol, double *hw, bool resync) {
        const int n = c->n;
        double *xt = calloc((size_t)(n > 0 ? n : 1), sizeof(double));
        double *xa = calloc((size_t)(n > 0 ? n : 1), sizeof(double));
        int *S = calloc((size_t)(n > 0 ? n : 1), sizeof(int));
        double *A = calloc((size_t)(n > 0 ? n * n : 1), sizeof(double));
        double *L = calloc((size_t)(n > 0 ? n * n : 1), sizeof(double));
        double *dl = calloc((size_t)(n > 0 ? n : 1), sizeof(double));
        /* clip_resolve's scratch: n doubles, then n bools */
        double *dl2 = calloc((size_t)(n > 0 ? n : 1) * (sizeof(double) + sizeof(bool)), 1);
        int rc = 0;
        if (!xt || !xa || !S || !A || !L || !dl || !dl2) {
                rc = -ENOMEM;
                goto out;
        }
        /* trial steps are scored by full passes: compare them with a full pass */
        if (resync)
                *f = eval_full(c, c->x);
        double lambda = 1e-3;
        for (int it = 0; it < 50; it++) {
                jac_out J;
                if ((rc = jac_pass(c, &J)) < 0)
                        goto out;
                int ns = 0;
                for (int q = 0; q < J.nq; q++) {
                        int j = J.q_par[q];
                        double F = J.F[q * J.nq + q], t = to_t(c, j, c->x[j]);
                        double tol = 1e-12 * t_range(c, j);
                        bool at_lo = t - to_t(c, j, c->lo[j]) <= tol, at_hi = to_t(c, j, c->hi[j]) - t <= tol;
                        c->smooth[j] = J.jumps[q] == 0 && F > 0 && isfinite(F) && isfinite(J.g[q]);
                        c->thresh[j] = c->thresh[j] || J.jumps[q] > 0;
                        /* information too small to matter over the whole range (a derivative
                         * that vanishes here, as a std entering squared at 0): a Newton step
                         * along it would be noise; the coordinate pass handles it */
                        double rg = t_range(c, j);
                        bool weak = 0.5 * F * rg * rg < c->ftol && fabs(J.g[q]) * rg < c->ftol * 1e3;
                        if (!c->smooth[j] || weak || (at_lo && J.g[q] > 0) || (at_hi && J.g[q] < 0))
                                continue;
                        S[ns++] = q;
                }
                bool accepted = false;
                double max_move = 0, f_old = *f;
                for (int tries = 0; ns > 0 && tries < 20; tries++) {
                        for (int a = 0; a < ns; a++) {
                                for (int b = 0; b < ns; b++)
                                        A[a * ns + b] = J.F[S[a] * J.nq + S[b]];
                                A[a * ns + a] *= 1 + lambda;
                                dl[a] = -J.g[S[a]];
                        }
                        if (!cholesky(A, L, ns)) {
                                lambda = fmax(lambda * 10, 1e-6);
                                continue;
                        }
                        chol_solve(L, dl, ns);
                        /* parameters the step pushes through a bound stop there; the others are
                         * solved again with those fixed (an active-set step), else the clipped
                         * components would spoil the direction of the rest */
                        if (clip_resolve(c, &J, S, ns, A, L, lambda, dl, dl2) < 0) {
                                lambda = fmax(lambda * 10, 1e-6);
                                continue;
                        }
                        double gd = 0;
                        max_move = project_step(c, &J, S, ns, dl, 1.0, xt, &gd);
                        if (max_move == 0)
                                break;
                        double ft = eval_full(c, xt);
                        /* the parabola through f(0), f'(0) = g·δ and f(1) along the step: where
                         * the scoring's curvature is off (a misspecified model, nonlinear
                         * effects) its minimum fixes the step length */
                        double den = ft - *f - gd;
                        double alpha = gd < 0 && den > 0 ? -gd / (2 * den) : 1;
                        if (alpha > 0.05 && alpha < 0.8) {
                                double ga, mv = project_step(c, &J, S, ns, dl, alpha, xa, &ga);
                                double fa = eval_full(c, xa);
                                if (fa < ft) {
                                        memcpy(xt, xa, (size_t)n * sizeof(double));
                                        ft = fa;
                                        max_move = mv;
                                }
                        }
                        if (ft < *f - c->ftol) {
                                memcpy(c->x, xt, (size_t)n * sizeof(double));
                                *f = ft;
                                accepted = true;
                                if (alpha >= 0.8)
                                        lambda = fmax(lambda / 4, 1e-7);
                                break;
                        }
                        lambda = fmax(lambda * 4, 1e-4);
                }
                /* a parameter the scoring moves gets a narrow bracket in the coordinate pass */
                for (int a = 0; accepted && a < ns; a++) {
                        int j = J.q_par[S[a]];
                        hw[j] = fmin(hw[j], fmax(100 * xtol, 4 * max_move) * t_range(c, j));
                }
                jac_out_free(&J);
                if (!accepted || max_move <= xtol || f_old - *f <= 1e-9 * c->n_frames)
                        break;
        }
out:
        free(xt);
        free(xa);
        free(S);
        free(A);
        free(L);
        free(dl);
        free(dl2);
        return rc;
}

/* ---- confidence intervals ---- */

static double step_for(const fit_ctx *c, int j) {
        double h = 1e-3 * fmax(fabs(c->x[j]), 1e-3 * (c->hi[j] - c->lo[j]));
        return h > 0 ? h : 1e-9;
}

/* One-sided or central second derivative of the NLL along j at c->x, with the cached
 * evaluator (built here for j's effect). */
static double curvature(fit_ctx *c, double *work, int j) {
        engine *e = c->e;
        if (e->cache_eff != e->eff_of[j] && engine_cache(e, c->x, e->eff_of[j]) < 0)
                return NAN;
        double h = step_for(c, j), x = c->x[j];
        double xs[3];
        if (x - h < c->lo[j]) {
                xs[0] = x; xs[1] = x + h; xs[2] = x + 2 * h;
        } else if (x + h > c->hi[j]) {
                xs[0] = x - 2 * h; xs[1] = x - h; xs[2] = x;
        } else {
                xs[0] = x - h; xs[1] = x; xs[2] = x + h;
        }
        double fv[3];
        for (int q = 0; q < 3; q++) {
                memcpy(work, c->x, (size_t)c->n * sizeof(double));
                work[j] = fmin(c->hi[j], fmax(c->lo[j], xs[q]));
                fv[q] = engine_cached_total(e, work);
        }
        return (fv[0] - 2 * fv[1] + fv[2]) / (h * h);
}

static int compute_cis(fit_ctx *c, double *work, rsd_fit_result *r) {
        int n = c->n;
        jac_out J;
        int rc = jac_pass(c, &J);
        if (rc < 0)
                return rc;
        int *idx = calloc((size_t)(n > 0 ? n : 1), sizeof(int));
        int *qof = calloc((size_t)(n > 0 ? n : 1), sizeof(int));
        double *Hm = calloc((size_t)(n > 0 ? n * n : 1), sizeof(double));
        if (!idx || !qof || !Hm) {
                rc = -ENOMEM;
                goto out;
        }
        for (int j = 0; j < n; j++)
                qof[j] = -1;
        for (int q = 0; q < J.nq; q++)
                qof[J.q_par[q]] = q;
        int k = 0;
        for (int j = 0; j < n; j++) {
                rsd_fit_param *p = &r->params[j];
                p->se = NAN;
                if (p->fixed) {
                        p->ci_lo = p->ci_hi = p->value;
                        continue;
                }
                int q = qof[j];
                if (q >= 0 && !p->at_bound && J.jumps[q] == 0 && J.F[q * J.nq + q] > 0 && isfinite(J.F[q * J.nq + q]))
                        idx[k++] = j;
        }
        r->marginal = false;
        if (k > 0) {
                for (int a = 0; a < k; a++)
                        for (int b = 0; b < k; b++)
                                Hm[a * k + b] = J.F[qof[idx[a]] * J.nq + qof[idx[b]]];
                bool inv = spd_inverse(Hm, k);
                r->marginal = inv;
                for (int a = 0; a < k; a++) {
                        int j = idx[a];
                        double var_t = inv ? Hm[a * k + a] : 1 / J.F[qof[j] * J.nq + qof[j]];
                        /* back to natural units: dx/dt = x in log space */
                        double scale = c->logsp[j] ? c->x[j] : 1.0;
                        r->params[j].se = var_t > 0 ? sqrt(var_t) * scale : NAN;
                }
        }
        for (int j = 0; j < n; j++) {
                rsd_fit_param *p = &r->params[j];
                if (p->fixed)
                        continue;
                if (isnan(p->se)) {
                        double cv = curvature(c, work, j);
                        if (cv > 0)
                                p->se = 1 / sqrt(cv);
                }
                if (isfinite(p->se)) {
                        p->ci_lo = fmax(p->lo, p->value - 1.96 * p->se);
                        p->ci_hi = fmin(p->hi, p->value + 1.96 * p->se);
                } else {
                        p->ci_lo = p->lo;
                        p->ci_hi = p->hi;
                }
        }
out:
        free(idx);
        free(qof);
        free(Hm);
        jac_out_free(&J);
        return rc;
}

int rsd_fit_model(rsd_noise_model *m, const rsd_fit_data *d, const rsd_fit_options *o,
                  rsd_fit_result *ret) {
        if (!m || !d || !ret)
                return -EINVAL;
        rsd_fit_options defs;
        if (!o) {
                rsd_fit_options_init(&defs);
                o = &defs;
        }
        if (o->max_sweeps <= 0 || !(o->xtol > 0) || o->xtol >= 1 || o->threads < 0)
                return -EINVAL;
        int n = rsd_noise_model_n_params(m);
        rsd_fit_result r = { .n_params = n };
        engine e;
        int rc = engine_init(&e, m, d, o->use_scene, o->threads);
        if (rc < 0)
                return rc;
        size_t nn = (size_t)(n > 0 ? n : 1);
        fit_ctx c = { .e = &e, .n = n };
        c.x = calloc(nn, sizeof(double));
        c.lo = calloc(nn, sizeof(double));
        c.hi = calloc(nn, sizeof(double));
        c.logsp = calloc(nn, sizeof(bool));
        c.smooth = calloc(nn, sizeof(bool));
        c.thresh = calloc(nn, sizeof(bool));
        double *work = calloc(nn, sizeof(double)), *hw = calloc(nn, sizeof(double));
        r.params = calloc(nn, sizeof(rsd_fit_param));
        if (!c.x || !c.lo || !c.hi || !c.logsp || !c.smooth || !c.thresh || !work || !hw || !r.params) {
                rc = -ENOMEM;
                goto fail;
        }
        rsd_noise_model_params_vector(m, c.x, n);
        rsd_noise_model_bounds_vector(m, c.lo, c.hi, n);
        if ((rc = engine_nll(&e, c.x, &r.start)) < 0)
                goto fail;
        c.n_frames = r.start.n_pixel_frames;
        c.par = r.params;
        for (int j = 0; j < n; j++) {
                rsd_fit_param *p = &r.params[j];
                rsd_noise_model_param_name(m, j, p->name, sizeof(p->name));
                p->start = c.x[j];
                p->lo = c.lo[j];
                p->hi = c.hi[j];
                p->fixed = (o->fixed && o->fixed[j]) || !(c.hi[j] > c.lo[j]);
                c.logsp[j] = c.lo[j] > 0;
                hw[j] = 0.1 * t_range(&c, j);
        }
        double f = r.start.total;
        /* the NLL is a sum of ~10⁶ terms: differences below ~1e-11 of its scale are rounding */
        c.ftol = 1e-11 * (fabs(f) + c.n_frames);
        int sweep;
        r.converged = false;
        for (sweep = 0; sweep < o->max_sweeps; sweep++) {
                double f_sweep = f;
                if ((rc = lm_phase(&c, &f, o->xtol, hw, sweep > 0)) < 0)
                        goto fail;
                /* coordinate pass over every free parameter: moves what the scoring cannot
                 * (thresholds, parameters without information at the current point) and
                 * checks the optimum */
                e.cache_eff = -1;
                double max_rel = 0;
                for (int j = 0; j < n; j++) {
                        if (r.params[j].fixed)
                                continue;
                        if (e.cache_eff != e.eff_of[j]) {
                                if ((rc = engine_cache(&e, c.x, e.eff_of[j])) < 0)
                                        goto fail;
                                f = engine_cached_total(&e, c.x);
                        }
                        double mv = c.smooth[j] ? probe_min(&c, work, j, &f, &hw[j], o->xtol)
                                                : scan_min(&c, work, j, &f, &hw[j], o->xtol);
                        if (mv / t_range(&c, j) > max_rel)
                                max_rel = mv / t_range(&c, j);
                }
                /* converged: nothing moved, or what moved did not matter (a direction the data
                 * do not determine) */
                if (max_rel <= 10 * o->xtol || (sweep > 0 && f_sweep - f <= 1e-10 * c.n_frames)) {
                        r.converged = true;
                        sweep++;
                        break;
                }
        }
        r.iterations = sweep;
        for (int j = 0; j < n; j++) {
                rsd_fit_param *p = &r.params[j];
                p->value = c.x[j];
                double tol = 1e-4 * t_range(&c, j);
                double t = to_t(&c, j, c.x[j]);
                p->at_bound = !p->fixed && (t - to_t(&c, j, c.lo[j]) <= tol ||
                                            to_t(&c, j, c.hi[j]) - t <= tol);
        }
        e.cache_eff = -1;
        if ((rc = compute_cis(&c, work, &r)) < 0)
                goto fail;
        if ((rc = engine_nll(&e, c.x, &r.best)) < 0)
                goto fail;
        if ((rc = rsd_noise_model_set_vector(m, c.x, n)) < 0)
                goto fail;
        r.evaluations = e.evals;
        engine_done(&e);
        free(c.x);
        free(c.lo);
        free(c.hi);
        free(c.logsp);
        free(c.smooth);
        free(c.thresh);
        free(work);
        free(hw);
        *ret = r;
        return 0;
fail:
        engine_done(&e);
        free(c.x);
        free(c.lo);
        free(c.hi);
        free(c.logsp);
        free(c.smooth);
        free(c.thresh);
        free(work);
        free(hw);
        free(r.params);
        return rc;
}

/* ---- split ---- */

static uint64_t id_hash(const char *s) {
        uint64_t h = 0xcbf29ce484222325ULL;
        for (; *s; s++) {
                h ^= (unsigned char)*s;
                h *= 0x100000001b3ULL;
        }
        return rsd_hash64(h);
}

typedef struct ranked {
        uint64_t h;
        const char *id;
        int i;
} ranked;

static int ranked_cmp(const void *a, const void *b) {
        const ranked *x = a, *y = b;
        if (x->h != y->h)
                return x->h < y->h ? -1 : 1;
        return strcmp(x->id, y->id);
}

int rsd_fit_split(const char *const *ids, int n, double val_frac, const char *const *val_ids,
                  int n_val, bool *is_val) {
        if (!ids || n < 0 || !is_val || n_val < 0 || (n_val > 0 && !val_ids))
                return -EINVAL;
        for (int i = 0; i < n; i++) {
                if (!ids[i])
                        return -EINVAL;
                for (int j = 0; j < i; j++)
                        if (strcmp(ids[i], ids[j]) == 0)
                                return -EINVAL;
        }
        if (n_val > 0) {
                bool *tmp = calloc((size_t)(n ? n : 1), sizeof(bool));
                if (!tmp)
                        return -ENOMEM;
                int cnt = 0;
                for (int q = 0; q < n_val; q++) {
                        int found = -1;
                        for (int i = 0; val_ids[q] && i < n; i++)
                                if (strcmp(val_ids[q], ids[i]) == 0)
                                        found = i;
                        if (found < 0) {
                                free(tmp);
                                return val_ids[q] ? -ENOENT : -EINVAL;
                        }
                        if (!tmp[found])
                                cnt++;
                        tmp[found] = true;
                }
                if (cnt >= n) {
                        free(tmp);
                        return -EINVAL;
                }
                memcpy(is_val, tmp, (size_t)n * sizeof(bool));
                free(tmp);
                return 0;
        }
        if (!(val_frac > 0))
                val_frac = 0.5;
        if (val_frac > 1)
                val_frac = 1;
        int nv = (int)lround(val_frac * n);
        if (n >= 2) {
                if (nv < (n >= 3 ? 2 : 1))
                        nv = n >= 3 ? 2 : 1;
                if (nv > n - 1)
                        nv = n - 1;
        } else
                nv = 0;
        ranked *rk = calloc((size_t)(n ? n : 1), sizeof(*rk));
        if (!rk)
                return -ENOMEM;
        for (int i = 0; i < n; i++)
                rk[i] = (ranked){ .h = id_hash(ids[i]), .id = ids[i], .i = i };
        qsort(rk, (size_t)n, sizeof(*rk), ranked_cmp);
        for (int i = 0; i < n; i++)
                is_val[i] = false;
        for (int q = 0; q < nv; q++)
                is_val[rk[q].i] = true;
        free(rk);
        return 0;
}
