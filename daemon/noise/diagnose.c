/* Finding a missing effect: candidate fits, held-out gains with a block bootstrap, partial
 * dependence and unexplained structure; see diagnose.h. */
#include "daemon/noise/diagnose.h"

#include <errno.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "common/util.h"
#include "daemon/noise/excess.h"

#define P_CLAMP 1e-6    /* as the likelihood in fit.c */

void rsd_diag_options_init(rsd_diag_options *o) {
        *o = (rsd_diag_options){ .min_gain = 2e-4, .min_rel_gain = 0.1, .tile = 32, .n_boot = 200,
                                 .seed = 0 };
        rsd_fit_options_init(&o->fit);
}

/* ---- features ---- */

static double far_of(double x) {
        return isfinite(x) && x < RSD_FEATURE_FAR ? x : RSD_FEATURE_FAR;
}

double rsd_diag_feature_value(rsd_feature_id id, const rsd_pixel_features *f,
                              const rsd_noise_camera *cam) {
        const double deg = 180.0 / M_PI;
        double fB = cam->fx * cam->baseline_m, d = f->z > 0 ? fB / f->z : NAN;
        switch (id) {
        case RSD_FEAT_Z:
                return f->z;
        case RSD_FEAT_DISPARITY:
                return d;
        case RSD_FEAT_SUBPIXEL_PHASE:
                return d - floor(d);
        case RSD_FEAT_BAND:
                return f->u - d;
        case RSD_FEAT_THETA:
                return f->has_normal ? f->theta * deg : NAN;
        case RSD_FEAT_THETA_X:
                return f->has_normal ? f->theta_x * deg : NAN;
        case RSD_FEAT_THETA_Y:
                return f->has_normal ? f->theta_y * deg : NAN;
        case RSD_FEAT_EDGE_DIST:
                return far_of(f->edge_dist);
        case RSD_FEAT_EDGE_OFFSET:
                return far_of(f->near_edge_offset);
        case RSD_FEAT_VISIBLE:
                return f->visible_right ? 1 : 0;
        case RSD_FEAT_PROJECTOR_LIT:
                return f->projector_lit ? 1 : 0;
        case RSD_FEAT_LUMA:
                return f->luma;
        case RSD_FEAT_TEXTURE:
                return f->texture;
        case RSD_FEAT_HIGHLIGHT:
                return f->highlight;
        case RSD_FEAT_IR:
                return f->ir;
        case RSD_FEAT_COLUMN:
                return f->u;
        case RSD_FEAT_ROW:
                return f->v;
        case RSD_FEAT_BORDER_DIST:
                return f->border_dist;
        case RSD_FEAT_FOV_ANGLE: {
                double fy = cam->fy > 0 ? cam->fy : cam->fx;
                return atan(hypot((f->u - cam->cx) / cam->fx, (f->v - cam->cy) / fy)) * deg;
        }
        case RSD_FEAT_GT_CLASS:
                return f->gt_measured ? 1 : 2;
        default:
                return NAN;
        }
}

rsd_feature_id rsd_diag_primary_feature(const rsd_effect_desc *e, bool have_ir) {
        static const struct { const char *id; rsd_feature_id f; } tab[] = {
                { "grazing_dropout", RSD_FEAT_THETA },
                { "textureless_dropout", RSD_FEAT_TEXTURE },
                { "specular_dropout", RSD_FEAT_HIGHLIGHT },
                { "range_limit", RSD_FEAT_Z },
                { "edge_flying_pixels", RSD_FEAT_EDGE_OFFSET },
                { "incidence_angle", RSD_FEAT_THETA_X },
                { "occlusion_shadow", RSD_FEAT_VISIBLE },
                { "invalid_band", RSD_FEAT_BAND },
                { "projector_shadow", RSD_FEAT_PROJECTOR_LIT },
                { "subpixel_ripple", RSD_FEAT_SUBPIXEL_PHASE },
                { "quantization", RSD_FEAT_DISPARITY },
                { "calibration_warp", RSD_FEAT_DISPARITY },
                { "axial_noise", RSD_FEAT_Z },
                { "random_dropout", RSD_FEAT_Z },
                { "gaussian_noise", RSD_FEAT_Z },
        };
        if (!e)
                return RSD_FEAT_Z;
        if (strcmp(e->id, "low_albedo_dropout") == 0)
                return have_ir ? RSD_FEAT_IR : RSD_FEAT_LUMA;
        for (size_t i = 0; i < RSD_ARRAY_SIZE(tab); i++)
                if (strcmp(e->id, tab[i].id) == 0)
                        return tab[i].f;
        /* an effect added to the library later: the most specific thing it reads */
        static const struct { unsigned bit; rsd_feature_id f; } bits[] = {
                { RSD_EFFECT_READS_THETA, RSD_FEAT_THETA },
                { RSD_EFFECT_READS_THETA_XY, RSD_FEAT_THETA_X },
                { RSD_EFFECT_READS_NEAR_EDGE, RSD_FEAT_EDGE_OFFSET },
                { RSD_EFFECT_READS_EDGE_DIST, RSD_FEAT_EDGE_DIST },
                { RSD_EFFECT_READS_VISIBLE_RIGHT, RSD_FEAT_VISIBLE },
                { RSD_EFFECT_READS_PROJECTOR_LIT, RSD_FEAT_PROJECTOR_LIT },
                { RSD_EFFECT_READS_IR, RSD_FEAT_IR },
                { RSD_EFFECT_READS_LUMA, RSD_FEAT_LUMA },
                { RSD_EFFECT_READS_TEXTURE, RSD_FEAT_TEXTURE },
                { RSD_EFFECT_READS_HIGHLIGHT, RSD_FEAT_HIGHLIGHT },
                { RSD_EFFECT_READS_UV, RSD_FEAT_COLUMN },
                { RSD_EFFECT_READS_BORDER, RSD_FEAT_BORDER_DIST },
                { RSD_EFFECT_READS_GT_MEASURED, RSD_FEAT_GT_CLASS },
        };
        for (size_t i = 0; i < RSD_ARRAY_SIZE(bits); i++)
                if (e->features & bits[i].bit) {
                        if (bits[i].f == RSD_FEAT_IR && !have_ir)
                                return RSD_FEAT_LUMA;
                        return bits[i].f;
                }
        return RSD_FEAT_Z;
}

/* Bin of value v, as compare.c bins feature planes; -1 for NaN. */
static int bin_of(const rsd_feature_info_t *fi, double v) {
        if (isnan(v))
                return -1;
        int nb = fi->n_bins;
        if (fi->categorical) {
                double x = rint(v) - fi->lo;
                return x < 0 ? 0 : x > nb - 1 ? nb - 1 : (int)x;
        }
        double x = (v - fi->lo) / (fi->hi - fi->lo) * nb;
        return x < 0 ? 0 : x >= nb ? nb - 1 : (int)x;
}

static void bin_range(const rsd_feature_info_t *fi, int b, double *lo, double *hi) {
        int nb = fi->n_bins;
        if (fi->categorical) {
                *lo = *hi = fi->lo + b;
                return;
        }
        double w = ((double)fi->hi - fi->lo) / nb;
        *lo = b == 0 ? -INFINITY : fi->lo + b * w;
        *hi = b == nb - 1 ? INFINITY : fi->lo + (b + 1) * w;
}

/* ---- excess over the saturated model ---- */

static double clamp_p(double p) {
        return !(p >= P_CLAMP) ? P_CLAMP : p > 1 - P_CLAMP ? 1 - P_CLAMP : p;
}

/* One pixel under one model: the likelihood's terms and what the bins need. */
typedef struct px_eval {
        double nll;             /* joint, nats */
        double drop, depth;     /* its Bernoulli and Gaussian terms */
        double p;               /* predicted dropout */
        double mu;              /* predicted mean residual mean_z − z */
        double s2;              /* σ_e² = std_z² + u²/12, NAN without a Gaussian term (the
                                 * moment-matched spread the bins show) */
        rsd_fit_terms t;        /* what the likelihood scores (fit.h) */
} px_eval;

static int eval_px(const rsd_noise_model *m, const rsd_fit_scene *sc, const rsd_fit_pixel *x,
                   px_eval *ret) {
        rsd_pixel_pred pr;
        int r = rsd_noise_model_predict(m, &sc->cam, &x->f, -1, &pr);
        if (r < 0)
                return r;
        rsd_fit_terms t;
        rsd_fit_pixel_terms(&pr, x, sc, &t);
        double qv = sc->cam.depth_scale * sc->cam.depth_scale / 12.0;
        bool ok = x->n - x->k > 0 && isfinite(pr.mean_z) && isfinite(pr.std_z);
        *ret = (px_eval){ .nll = t.dropout + t.depth, .drop = t.dropout, .depth = t.depth, .p = pr.p,
                          .mu = ok ? pr.mean_z - x->f.z : NAN,
                          .s2 = ok ? pr.std_z * pr.std_z + qv + 1e-18 : NAN, .t = t };
        return 0;
}

/* The excess of excess.h for a pixel scored as e. */
static double pixel_excess(const rsd_fit_scene *sc, const rsd_fit_pixel *x, const px_eval *e) {
        const rsd_fit_terms *t = &e->t;
        double out = rsd_excess_dropout(x->n, x->k, e->p);
        if (isfinite(t->q))
                out += rsd_excess_dropout(t->n_in + t->n_out, t->n_out, t->q);
        if (t->n_in >= 2 && isfinite(t->v))
                out += rsd_excess_noise(t->n_in, t->m2, t->v, sc->cam.depth_scale);
        return out;
}

/* ---- per-bin sums ---- */

typedef struct bin_acc {
        size_t pixels;
        double frames, k, np_a, np_b;
        double m2, dof, dof_s2a, dof_s2b, dof_a, dof_b;
        double excess, diff;
} bin_acc;

static void acc_add(bin_acc *a, const rsd_fit_pixel *x, const px_eval *ea, const px_eval *eb,
                    double excess, double diff) {
        a->pixels++;
        a->frames += x->n;
        a->k += x->k;
        a->np_a += x->n * ea->p;
        if (eb)
                a->np_b += x->n * eb->p;
        int nv = x->n - x->k;
        if (nv >= 2) {
                a->m2 += x->m2;
                a->dof += nv - 1;
                if (isfinite(ea->s2)) {
                        a->dof_s2a += (nv - 1) * ea->s2;
                        a->dof_a += nv - 1;
                }
                if (eb && isfinite(eb->s2)) {
                        a->dof_s2b += (nv - 1) * eb->s2;
                        a->dof_b += nv - 1;
                }
        }
        a->excess += excess;
        a->diff += diff;
}

static double ratio(double a, double b) {
        return b > 0 ? a / b : NAN;
}

/* ---- the procedure ---- */

typedef struct vpx {
        const rsd_fit_scene *sc;
        const rsd_fit_pixel *x;
        int block;              /* compact index of its non-empty block */
        px_eval base;
        double excess;          /* of the base model */
} vpx;

typedef struct work {
        vpx *px;
        size_t n_px;
        double frames;
        int n_blocks;
        double *blk_frames;     /* per block */
        double *blk_diff;       /* per block, the current candidate */
        int n_vscenes;          /* validation scenes with pixels */
        int *vs_blk0, *vs_nblk; /* per validation scene: its blocks [blk0, blk0 + nblk) */
        double *vs_frames;      /* per validation scene: Σ n */
        double base_excess;     /* the base model's, per pixel-frame */
        double *boot;           /* n_boot */
        bool have_ir;
} work;

static void work_done(work *w) {
        free(w->px);
        free(w->blk_frames);
        free(w->blk_diff);
        free(w->vs_blk0);
        free(w->vs_nblk);
        free(w->vs_frames);
        free(w->boot);
}

/* The validation pixels with the base model's evaluation and excess, and their blocks. */
static int collect_val(const rsd_noise_model *base, const rsd_fit_data *d, const bool *is_val,
                       int tile, work *w) {
        size_t cap = 0;
        size_t n_ids = 0;
        for (int s = 0; s < d->n_scenes; s++)
                if (is_val[s]) {
                        cap += d->scenes[s].n_px;
                        const rsd_fit_scene *sc = &d->scenes[s];
                        int W = sc->cam.width, H = sc->cam.height;
                        for (size_t i = 0; i < sc->n_px; i++) {
                                if (sc->px[i].f.u >= W)
                                        W = sc->px[i].f.u + 1;
                                if (sc->px[i].f.v >= H)
                                        H = sc->px[i].f.v + 1;
                        }
                        n_ids += (size_t)((W + tile - 1) / tile) * (size_t)((H + tile - 1) / tile);
                }
        w->px = calloc(cap ? cap : 1, sizeof(vpx));
        int *id_map = malloc((n_ids ? n_ids : 1) * sizeof(int));
        size_t ns = (size_t)(d->n_scenes > 0 ? d->n_scenes : 1);
        w->vs_blk0 = malloc(ns * sizeof(int));
        w->vs_nblk = malloc(ns * sizeof(int));
        if (!w->px || !id_map || !w->vs_blk0 || !w->vs_nblk) {
                free(id_map);
                return -ENOMEM;
        }
        for (size_t i = 0; i < n_ids; i++)
                id_map[i] = -1;
        size_t id_base = 0, n_ir = 0;
        int rc = 0;
        for (int s = 0; s < d->n_scenes && rc == 0; s++) {
                if (!is_val[s])
                        continue;
                const rsd_fit_scene *sc = &d->scenes[s];
                int W = sc->cam.width, H = sc->cam.height;
                for (size_t i = 0; i < sc->n_px; i++) {
                        if (sc->px[i].f.u >= W)
                                W = sc->px[i].f.u + 1;
                        if (sc->px[i].f.v >= H)
                                H = sc->px[i].f.v + 1;
                }
                int bw = (W + tile - 1) / tile, bh = (H + tile - 1) / tile;
                int blk0 = w->n_blocks;
                for (size_t i = 0; i < sc->n_px; i++) {
                        const rsd_fit_pixel *x = &sc->px[i];
                        if (x->n <= 0)
                                continue;
                        vpx *v = &w->px[w->n_px];
                        if (eval_px(base, sc, x, &v->base) < 0)
                                continue; /* as rsd_fit_nll_eval() */
                        v->excess = pixel_excess(sc, x, &v->base);
                        int bu = x->f.u < 0 ? 0 : x->f.u / tile, bv = x->f.v < 0 ? 0 : x->f.v / tile;
                        size_t id = id_base + (size_t)(bv < bh ? bv : bh - 1) * (size_t)bw +
                                    (size_t)(bu < bw ? bu : bw - 1);
                        if (id_map[id] < 0)
                                id_map[id] = w->n_blocks++;
                        v->sc = sc;
                        v->x = x;
                        v->block = id_map[id];
                        w->frames += x->n;
                        n_ir += !isnan(x->f.ir);
                        w->n_px++;
                }
                id_base += (size_t)bw * (size_t)bh;
                if (w->n_blocks > blk0) {
                        w->vs_blk0[w->n_vscenes] = blk0;
                        w->vs_nblk[w->n_vscenes] = w->n_blocks - blk0;
                        w->n_vscenes++;
                }
        }
        free(id_map);
        if (rc < 0)
                return rc;
        w->have_ir = n_ir * 2 > w->n_px;
        w->blk_frames = calloc((size_t)(w->n_blocks ? w->n_blocks : 1), sizeof(double));
        w->blk_diff = calloc((size_t)(w->n_blocks ? w->n_blocks : 1), sizeof(double));
        w->vs_frames = calloc((size_t)(w->n_vscenes ? w->n_vscenes : 1), sizeof(double));
        if (!w->blk_frames || !w->blk_diff || !w->vs_frames)
                return -ENOMEM;
        for (size_t i = 0; i < w->n_px; i++)
                w->blk_frames[w->px[i].block] += w->px[i].x->n;
        for (int q = 0; q < w->n_vscenes; q++)
                for (int j = 0; j < w->vs_nblk[q]; j++)
                        w->vs_frames[q] += w->blk_frames[w->vs_blk0[q] + j];
        return 0;
}

static int cmp_double(const void *a, const void *b) {
        double x = *(const double *)a, y = *(const double *)b;
        return x < y ? -1 : x > y;
}

static int draw(rsd_rng *rng, int n) {
        int j = (int)(rsd_rng_uniform(rng) * n);
        return j >= n ? n - 1 : j;
}

/* Two-stage bootstrap of the current candidate's blk_diff (diagnose.h): whole validation
 * scenes with replacement, then each drawn scene's tiles with replacement. se and the 2.5%
 * quantile of the resampled gains. */
static void bootstrap(work *w, int n_boot, uint64_t seed, double *se, double *lo95) {
        rsd_rng rng;
        rsd_rng_seed(&rng, rsd_hash64(seed ^ 0x64696167626f6f74ULL)); /* "diagboot" */
        double s1 = 0, s2 = 0;
        for (int b = 0; b < n_boot; b++) {
                double D = 0, N = 0;
                for (int q = 0; q < w->n_vscenes; q++) {
                        int sc = draw(&rng, w->n_vscenes);
                        int b0 = w->vs_blk0[sc], nb = w->vs_nblk[sc];
                        for (int t = 0; t < nb; t++) {
                                int j = b0 + draw(&rng, nb);
                                D += w->blk_diff[j];
                                N += w->blk_frames[j];
                        }
                }
                w->boot[b] = N > 0 ? D / N : 0;
                s1 += w->boot[b];
                s2 += w->boot[b] * w->boot[b];
        }
        double mean = s1 / n_boot, var = (s2 - n_boot * mean * mean) / (n_boot - 1);
        *se = var > 0 ? sqrt(var) : 0;
        qsort(w->boot, (size_t)n_boot, sizeof(double), cmp_double);
        double h = 0.025 * (n_boot - 1);
        int i = (int)floor(h);
        *lo95 = i + 1 < n_boot ? w->boot[i] + (h - i) * (w->boot[i + 1] - w->boot[i]) : w->boot[i];
}

/* Per validation scene: the candidate's gain there; the gain without the scene that gains the
 * most; how many scenes gain. */
static void scene_gains(const work *w, rsd_diag_candidate *c) {
        double D = 0, N = 0, best = -INFINITY, best_d = 0, best_n = 0;
        c->scenes_gaining = 0;
        c->n_val_scenes = w->n_vscenes;
        for (int q = 0; q < w->n_vscenes; q++) {
                double d = 0;
                for (int j = 0; j < w->vs_nblk[q]; j++)
                        d += w->blk_diff[w->vs_blk0[q] + j];
                double g = w->vs_frames[q] > 0 ? d / w->vs_frames[q] : 0;
                c->scenes_gaining += g > 0;
                if (g > best) {
                        best = g;
                        best_d = d;
                        best_n = w->vs_frames[q];
                }
                D += d;
                N += w->vs_frames[q];
        }
        c->gain_best_scene = isfinite(best) ? best : NAN;
        c->gain_without_best = N - best_n > 0 ? (D - best_d) / (N - best_n) : NAN;
}

/* A model = base's effects + cand, base parameters copied by name, cand at its defaults. */
static int candidate_model(const rsd_noise_model *base, const rsd_effect_desc *cand,
                           rsd_noise_model **ret) {
        int ne = rsd_noise_model_n_effects(base);
        const char **ids = calloc((size_t)ne + 1, sizeof(*ids));
        if (!ids)
                return -ENOMEM;
        for (int i = 0; i < ne; i++)
                ids[i] = rsd_noise_model_effect(base, i)->id;
        ids[ne] = cand->id;
        rsd_noise_model *m = NULL;
        int r = rsd_noise_model_new(rsd_noise_model_camera(base), ids, ne + 1, &m);
        free(ids);
        if (r < 0)
                return r;
        for (int j = 0; j < rsd_noise_model_n_params(base); j++) {
                char name[80];
                double v;
                if ((r = rsd_noise_model_param_name(base, j, name, sizeof(name))) < 0 ||
                    (r = rsd_noise_model_get_param(base, name, &v)) < 0 ||
                    (r = rsd_noise_model_set_param(m, name, v)) < 0) {
                        rsd_noise_model_free(m);
                        return r;
                }
        }
        *ret = m;
        return 0;
}

static void curve_free(rsd_diag_curve *c) {
        free(c->bins);
        c->bins = NULL;
}

static void candidate_free(rsd_diag_candidate *c) {
        free(c->params);
        c->params = NULL;
        curve_free(&c->curve);
}

/* The significance rule of diagnose.h; sets c->significant, c->min_gain and c->reason. */
static void judge(const rsd_diag_options *o, const work *w, rsd_diag_candidate *c) {
        double need = fmax(o->min_gain, o->min_rel_gain * fmax(w->base_excess, 0));
        c->min_gain = need;
        c->significant = false;
        if (!(c->gain_lo95 > 0))
                c->reason = "its 95% interval over resampled held-out scenes and tiles includes no gain";
        else if (!(c->gain >= need))
                c->reason = "its gain is below the practical threshold (a share of what the model leaves unexplained)";
        else if (w->n_vscenes >= 2 && !(c->gain_without_best > 0))
                c->reason = "its gain comes from one held-out scene";
        else if (c->at_bound)
                c->reason = "one of its parameters sits at a bound of its range";
        else {
                c->significant = true;
                c->reason = NULL;
        }
}

/* Fits candidate c and scores it on the validation pixels. *model_out keeps the fitted model. */
static int run_candidate(const rsd_noise_model *base, const rsd_fit_data *d, const rsd_diag_options *o,
                         const bool *train, work *w, const rsd_effect_desc *eff,
                         rsd_diag_candidate *c, rsd_noise_model **model_out) {
        rsd_noise_model *m = NULL;
        bool *fixed = NULL;
        bin_acc *acc = NULL;
        rsd_fit_result fr = { 0 };
        int r = candidate_model(base, eff, &m);
        if (r < 0)
                goto out;
        int np = rsd_noise_model_n_params(m);
        rsd_fit_options fo = o->fit;
        fo.use_scene = train;
        fo.fixed = NULL;
        if (o->fit.fixed) {
                fixed = calloc((size_t)(np > 0 ? np : 1), sizeof(bool));
                if (!fixed) {
                        r = -ENOMEM;
                        goto out;
                }
                for (int j = 0; j < rsd_noise_model_n_params(base); j++) {
                        char name[80];
                        if (rsd_noise_model_param_name(base, j, name, sizeof(name)) < 0)
                                continue;
                        int k = rsd_noise_model_param_index(m, name);
                        if (k >= 0)
                                fixed[k] = o->fit.fixed[j];
                }
                fo.fixed = fixed;
        }
        uint64_t t0 = rsd_now_usec();
        r = rsd_fit_model(m, d, &fo, &fr);
        c->fit_seconds = (rsd_now_usec() - t0) * 1e-6;
        if (r < 0)
                goto out;
        c->fit_start = fr.start;
        c->fit_best = fr.best;
        c->fit_sweeps = fr.iterations;
        c->fit_evaluations = fr.evaluations;
        c->fit_converged = fr.converged;
        c->n_params = fr.n_params;
        c->params = fr.params;
        fr.params = NULL;
        fr.n_params = 0;

        /* held-out scoring, block sums and the partial-dependence bins in one pass */
        rsd_feature_id fid = rsd_diag_primary_feature(eff, w->have_ir);
        const rsd_feature_info_t *fi = rsd_feature_info(fid);
        int nb = fi->n_bins > 0 ? fi->n_bins : 1;
        acc = calloc((size_t)nb + 1, sizeof(bin_acc)); /* [nb]: undefined */
        if (!acc) {
                r = -ENOMEM;
                goto out;
        }
        memset(w->blk_diff, 0, (size_t)w->n_blocks * sizeof(double));
        rsd_fit_nll val = { 0 };
        double diff_total = 0, excess_total = 0;
        for (size_t i = 0; i < w->n_px; i++) {
                const vpx *v = &w->px[i];
                px_eval e;
                if ((r = eval_px(m, v->sc, v->x, &e)) < 0)
                        goto out; /* the base scored this pixel, so the candidate can */
                val.dropout += e.drop;
                val.depth += e.depth;
                val.n_pixel_frames += v->x->n;
                val.n_valid += v->x->n - v->x->k;
                val.n_pixels++;
                double diff = v->base.nll - e.nll;
                w->blk_diff[v->block] += diff;
                diff_total += diff;
                excess_total += v->excess;
                int b = bin_of(fi, rsd_diag_feature_value(fid, &v->x->f, &v->sc->cam));
                acc_add(&acc[b < 0 ? nb : b], v->x, &v->base, &e, v->excess, diff);
        }
        val.total = val.dropout + val.depth;
        val.per_frame = val.total / val.n_pixel_frames;
        c->val = val;
        c->gain = diff_total / w->frames;
        bootstrap(w, o->n_boot, o->seed, &c->gain_se, &c->gain_lo95);
        scene_gains(w, c);
        /* pressed against a bound: a free parameter of its own at a bound other than the edge
         * of its quantity's domain (0, or 1 for a share or intensity in [0, 1]: a zero bound
         * switches a part of the effect off, a bound at 1 makes it act everywhere, fitted
         * values like any)
         * that the data determine (its interval spans less than half the range: a direction
         * the likelihood hardly sees, such as one of two widths that only act together, sits
         * wherever the optimizer left it) */
        for (int j = rsd_noise_model_n_params(base); j < c->n_params; j++) {
                const rsd_fit_param *q = &c->params[j];
                bool domain_edge = q->value == 0 || (q->value == 1 && q->hi == 1 && q->lo >= 0);
                if (!q->fixed && q->at_bound && !domain_edge && q->ci_hi - q->ci_lo < 0.5 * (q->hi - q->lo))
                        c->at_bound = true;
        }
        judge(o, w, c);

        rsd_diag_curve *cv = &c->curve;
        *cv = (rsd_diag_curve){ .feature = fid, .name = fi->name, .unit = fi->unit,
                                .categorical = fi->categorical, .n_bins = nb };
        cv->bins = calloc((size_t)nb, sizeof(rsd_diag_bin));
        if (!cv->bins) {
                r = -ENOMEM;
                goto out;
        }
        for (int b = 0; b < nb; b++) {
                const bin_acc *a = &acc[b];
                rsd_diag_bin *o_ = &cv->bins[b];
                bin_range(fi, b, &o_->lo, &o_->hi);
                o_->pixels = a->pixels;
                o_->frames = a->frames;
                o_->dropout_obs = ratio(a->k, a->frames);
                o_->p_base = ratio(a->np_a, a->frames);
                o_->p_cand = ratio(a->np_b, a->frames);
                o_->sigma_obs = sqrt(ratio(a->m2, a->dof));
                o_->sigma_base = sqrt(ratio(a->dof_s2a, a->dof_a));
                o_->sigma_cand = sqrt(ratio(a->dof_s2b, a->dof_b));
                o_->excess_share = excess_total > 0 ? a->excess / excess_total : NAN;
                o_->gain = ratio(a->diff, a->frames);
                o_->gain_share = diff_total != 0 ? a->diff / diff_total : NAN;
        }
        cv->undefined_pixels = acc[nb].pixels;
        cv->undefined_frames = acc[nb].frames;
        *model_out = m;
        m = NULL;
        r = 0;
out:
        rsd_fit_result_done(&fr);
        rsd_noise_model_free(m);
        free(fixed);
        free(acc);
        return r;
}

static int cand_cmp(const void *a, const void *b) {
        const rsd_diag_candidate *x = a, *y = b;
        bool okx = x->rc == 0 && isfinite(x->gain), oky = y->rc == 0 && isfinite(y->gain);
        if (okx != oky)
                return okx ? -1 : 1;
        if (okx && x->gain != y->gain)
                return x->gain > y->gain ? -1 : 1;
        return strcmp(x->effect, y->effect);
}

/* The features of the unexplained-structure tables. */
static const rsd_feature_id structure_features[] = {
        RSD_FEAT_Z, RSD_FEAT_THETA, RSD_FEAT_THETA_X, RSD_FEAT_THETA_Y, RSD_FEAT_EDGE_DIST,
        RSD_FEAT_EDGE_OFFSET, RSD_FEAT_LUMA, RSD_FEAT_IR, RSD_FEAT_TEXTURE, RSD_FEAT_HIGHLIGHT,
        RSD_FEAT_COLUMN, RSD_FEAT_ROW, RSD_FEAT_BORDER_DIST, RSD_FEAT_VISIBLE,
};

static int structure_cmp(const void *a, const void *b) {
        const rsd_diag_structure *x = a, *y = b;
        if (x->explained != y->explained)
                return x->explained > y->explained ? -1 : 1;
        return strcmp(x->name, y->name);
}

/* Per-bin sums for the recalibration: the Gaussian part is closed form from these; the
 * dropout shift takes Newton steps over the bin's pixels. */
typedef struct recal_acc {
        double nv, nvz, nvz2, u;        /* Σ n_v, Σ n_v·z, Σ n_v·z², Σ M2/v; z = (r̄ − μ)/σ_e */
        double g, h;                    /* dropout: gradient and curvature at the current δ */
        double nll0, nll;               /* dropout NLL at δ = 0 and at the current δ */
        double delta;
        bool any;                       /* has frames */
} recal_acc;

static double bern_at(double l, double delta, const rsd_fit_pixel *x, double *g, double *h) {
        double p = 1 / (1 + exp(-(l + delta)));
        double pc = clamp_p(p);
        int nv = x->n - x->k;
        /* derivatives of the unclamped law; the clamp only guards the logarithms */
        *g = x->n * p - x->k;
        *h = x->n * p * (1 - p);
        return -((x->k > 0 ? x->k * log(pc) : 0) + (nv > 0 ? nv * log1p(-pc) : 0));
}

/* The recalibration of diagnose.h over bins bin[i] (−1: none) of the pixels scored ev[]. */
static void recalibrate(const work *w, const px_eval *ev, const int *bin, int nb, recal_acc *ra) {
        for (int b = 0; b < nb; b++)
                ra[b] = (recal_acc){ 0 };
        for (size_t i = 0; i < w->n_px; i++) {
                int b = bin[i];
                if (b < 0)
                        continue;
                const rsd_fit_pixel *x = w->px[i].x;
                const px_eval *e = &ev[i];
                recal_acc *a = &ra[b];
                a->any = true;
                int nv = x->n - x->k;
                if (nv > 0 && isfinite(e->s2)) {
                        double sd = sqrt(e->s2);
                        double z = (x->mean_r - e->mu) / sd;
                        a->nv += nv;
                        a->nvz += nv * z;
                        a->nvz2 += nv * z * z;
                        a->u += x->m2 / e->s2;
                }
        }
        /* Newton on δ_b, all bins per pass; steps capped at 2 in logit; 8 passes */
        for (int it = 0; it <= 8; it++) {
                for (int b = 0; b < nb; b++)
                        ra[b].g = ra[b].h = ra[b].nll = 0;
                for (size_t i = 0; i < w->n_px; i++) {
                        int b = bin[i];
                        if (b < 0)
                                continue;
                        double pc = clamp_p(ev[i].p), l = log(pc / (1 - pc)), g, h;
                        ra[b].nll += bern_at(l, ra[b].delta, w->px[i].x, &g, &h);
                        ra[b].g += g;
                        ra[b].h += h;
                }
                for (int b = 0; b < nb; b++) {
                        recal_acc *a = &ra[b];
                        if (it == 0)
                                a->nll0 = a->nll;
                        if (it == 8 || !(a->h > 0))
                                continue;
                        double step = -a->g / a->h;
                        a->delta += step > 2 ? 2 : step < -2 ? -2 : step;
                }
        }
}

static int build_structure(const rsd_noise_model *m, bool is_base, work *w, rsd_diag_result *res) {
        const int nf = (int)RSD_ARRAY_SIZE(structure_features);
        double *ex = malloc((w->n_px ? w->n_px : 1) * sizeof(double));
        px_eval *ev = malloc((w->n_px ? w->n_px : 1) * sizeof(px_eval));
        int *bin = malloc((w->n_px ? w->n_px : 1) * sizeof(int));
        bin_acc *acc = NULL;
        recal_acc *ra = NULL;
        int r = 0;
        res->structure = calloc((size_t)nf, sizeof(rsd_diag_structure));
        if (!ex || !ev || !bin || !res->structure) {
                r = -ENOMEM;
                goto out;
        }
        res->n_structure = nf;
        double X = 0, N = w->frames;
        for (size_t i = 0; i < w->n_px; i++) {
                const vpx *v = &w->px[i];
                if (is_base) {
                        ev[i] = v->base;
                        ex[i] = v->excess;
                } else {
                        if ((r = eval_px(m, v->sc, v->x, &ev[i])) < 0)
                                goto out;
                        ex[i] = pixel_excess(v->sc, v->x, &ev[i]);
                }
                X += ex[i];
        }
        res->structure_excess = X / N;
        for (int f = 0; f < nf; f++) {
                rsd_feature_id fid = structure_features[f];
                const rsd_feature_info_t *fi = rsd_feature_info(fid);
                int nb = fi->n_bins > 0 ? fi->n_bins : 1;
                free(acc);
                free(ra);
                acc = calloc((size_t)nb + 1, sizeof(bin_acc));
                ra = calloc((size_t)nb, sizeof(recal_acc));
                rsd_diag_structure *s = &res->structure[f];
                *s = (rsd_diag_structure){ .feature = fid, .name = fi->name, .unit = fi->unit,
                                           .categorical = fi->categorical, .n_bins = nb,
                                           .worst_bin = -1, .excess_bin = -1, .share_gap = NAN };
                s->bins = calloc((size_t)nb, sizeof(rsd_diag_sbin));
                if (!acc || !ra || !s->bins) {
                        r = -ENOMEM;
                        goto out;
                }
                for (size_t i = 0; i < w->n_px; i++) {
                        const vpx *v = &w->px[i];
                        bin[i] = bin_of(fi, rsd_diag_feature_value(fid, &v->x->f, &v->sc->cam));
                        acc_add(&acc[bin[i] < 0 ? nb : bin[i]], v->x, &ev[i], NULL, ex[i], 0);
                }
                recalibrate(w, ev, bin, nb, ra);
                double best_c = -INFINITY, best_r = -INFINITY, explained = 0;
                for (int b = 0; b < nb; b++) {
                        const bin_acc *a = &acc[b];
                        const recal_acc *q = &ra[b];
                        rsd_diag_sbin *o = &s->bins[b];
                        bin_range(fi, b, &o->lo, &o->hi);
                        o->pixels = a->pixels;
                        o->frames = a->frames;
                        o->frame_share = a->frames / N;
                        o->excess = a->excess;
                        o->excess_per_frame = ratio(a->excess, a->frames);
                        o->excess_share = X > 0 ? a->excess / X : NAN;
                        o->dropout_obs = ratio(a->k, a->frames);
                        o->dropout_pred = ratio(a->np_a, a->frames);
                        o->sigma_obs = sqrt(ratio(a->m2, a->dof));
                        o->sigma_pred = sqrt(ratio(a->dof_s2a, a->dof_a));
                        o->logit_shift = q->any ? q->delta : NAN;
                        o->mean_shift = o->var_ratio = NAN;
                        double rec = 0;
                        if (q->any) {
                                rec += fmax(0, q->nll0 - q->nll) - 0.5;
                        }
                        if (q->nv > 0) {
                                /* Q(β) = Σu + Σn_v z² − 2βΣn_v z + β²Σn_v; at β = 0, γ = 1 the
                                 * NLL is ½Q(0) + const; at the optimum ½Σn_v(ln γ* + 1) + const */
                                double beta = q->nvz / q->nv;
                                double Q0 = q->u + q->nvz2, Qb = Q0 - beta * q->nvz;
                                double gamma = Qb / q->nv;
                                o->mean_shift = beta;
                                o->var_ratio = gamma;
                                if (gamma > 0)
                                        rec += 0.5 * Q0 - 0.5 * q->nv * (log(gamma) + 1) - 1.0;
                        }
                        o->recoverable = rec;
                        if (!(a->frames > 0))
                                continue;
                        explained += rec;
                        if (rec > best_r) {
                                best_r = rec;
                                s->worst_bin = b;
                        }
                        double c = (a->excess - X * a->frames / N) / N;
                        if (c > best_c) {
                                best_c = c;
                                s->excess_bin = b;
                        }
                }
                s->explained = explained / N;
                s->undefined_pixels = acc[nb].pixels;
                s->undefined_frames = acc[nb].frames;
                if (s->excess_bin >= 0) {
                        s->concentration = best_c;
                        const rsd_diag_sbin *o = &s->bins[s->excess_bin];
                        s->share_gap = X > 0 ? o->excess / X - o->frame_share : NAN;
                }
        }
        qsort(res->structure, (size_t)nf, sizeof(rsd_diag_structure), structure_cmp);
out:
        free(ex);
        free(ev);
        free(bin);
        free(acc);
        free(ra);
        return r;
}

void rsd_diag_result_free(rsd_diag_result *r) {
        if (!r)
                return;
        for (int i = 0; i < r->n_candidates; i++)
                candidate_free(&r->candidates[i]);
        free(r->candidates);
        for (int i = 0; i < r->n_structure; i++)
                free(r->structure[i].bins);
        free(r->structure);
        rsd_noise_model_free(r->verdict_model);
        *r = (rsd_diag_result){ .verdict = -1 };
}

/* The candidate effects: the list given, or the library's non-baseline effects; those already
 * in the base model are left out. */
static int list_candidates(const rsd_noise_model *base, const rsd_diag_options *o,
                           const rsd_effect_desc ***ret, int *n_ret) {
        int cap = o->candidates ? o->n_candidates : rsd_effect_count();
        const rsd_effect_desc **l = calloc((size_t)(cap > 0 ? cap : 1), sizeof(*l));
        if (!l)
                return -ENOMEM;
        int n = 0;
        for (int i = 0; i < cap; i++) {
                const rsd_effect_desc *e = NULL;
                if (o->candidates) {
                        int r = rsd_effect_lookup(o->candidates[i], &e);
                        if (r < 0) {
                                free(l);
                                return r == -EINVAL ? -EINVAL : -ENOENT;
                        }
                } else {
                        e = rsd_effect_at(i);
                        /* a static bias alone is not seen by the temporal likelihood: what
                         * such a candidate gains, it gains through σ's dependence on depth,
                         * standing in for a misfit of the noise (diagnose.h) */
                        if (e->baseline || (e->channels & ~(unsigned)RSD_CHANNEL_BIAS) == 0)
                                continue;
                }
                bool dup = rsd_noise_model_has_effect(base, e->id);
                for (int j = 0; j < n && !dup; j++)
                        dup = l[j] == e;
                if (!dup)
                        l[n++] = e;
        }
        *ret = l;
        *n_ret = n;
        return 0;
}

int rsd_diagnose(const rsd_noise_model *base, const rsd_fit_data *d, const rsd_diag_options *o,
                 rsd_diag_result *ret) {
        if (!base || !d || !o || !ret || !o->is_val || o->tile < 1 || o->n_boot < 2 ||
            !(o->min_gain >= 0) || (o->candidates && o->n_candidates < 0) ||
            o->fit.max_sweeps <= 0 || !(o->fit.xtol > 0) || o->fit.xtol >= 1 || o->fit.threads < 0)
                return -EINVAL;
        bool *train = calloc((size_t)(d->n_scenes > 0 ? d->n_scenes : 1), sizeof(bool));
        if (!train)
                return -ENOMEM;
        double train_frames = 0;
        for (int s = 0; s < d->n_scenes; s++) {
                train[s] = !o->is_val[s];
                if (train[s])
                        for (size_t i = 0; i < d->scenes[s].n_px; i++)
                                train_frames += d->scenes[s].px[i].n > 0 ? d->scenes[s].px[i].n : 0;
        }
        rsd_diag_result res = { .verdict = -1, .min_gain = o->min_gain, .tile = o->tile,
                                .n_boot = o->n_boot };
        work w = { 0 };
        const rsd_effect_desc **cands = NULL;
        rsd_noise_model **models = NULL;
        int n_cand = 0;
        int r = list_candidates(base, o, &cands, &n_cand);
        if (r < 0)
                goto fail;
        if (!(train_frames > 0)) {
                r = -EINVAL;
                goto fail;
        }
        if ((r = collect_val(base, d, o->is_val, o->tile, &w)) < 0)
                goto fail;
        if (!(w.frames > 0)) {
                r = -EINVAL;
                goto fail;
        }
        w.boot = calloc((size_t)o->n_boot, sizeof(double));
        res.candidates = calloc((size_t)(n_cand > 0 ? n_cand : 1), sizeof(rsd_diag_candidate));
        models = calloc((size_t)(n_cand > 0 ? n_cand : 1), sizeof(*models));
        if (!w.boot || !res.candidates || !models) {
                r = -ENOMEM;
                goto fail;
        }
        res.n_candidates = n_cand;
        res.val_pixels = w.n_px;
        res.val_frames = w.frames;
        res.n_blocks = w.n_blocks;
        double X = 0;
        for (size_t i = 0; i < w.n_px; i++) {
                const vpx *v = &w.px[i];
                res.base_val.dropout += v->base.drop;
                res.base_val.depth += v->base.depth;
                res.base_val.n_pixel_frames += v->x->n;
                res.base_val.n_valid += v->x->n - v->x->k;
                res.base_val.n_pixels++;
                X += v->excess;
        }
        res.base_val.total = res.base_val.dropout + res.base_val.depth;
        res.base_val.per_frame = res.base_val.total / res.base_val.n_pixel_frames;
        res.base_excess = X / w.frames;
        w.base_excess = res.base_excess;
        res.n_val_scenes = w.n_vscenes;
        res.min_rel_gain = o->min_rel_gain;

        for (int i = 0; i < n_cand; i++) {
                rsd_diag_candidate *c = &res.candidates[i];
                c->effect = cands[i]->id;
                c->rc = run_candidate(base, d, o, train, &w, cands[i], c, &models[i]);
                if (c->rc == -ENOMEM) {
                        r = -ENOMEM;
                        goto fail;
                }
                if (c->rc < 0) {
                        /* keep only the id and the reason */
                        rsd_diag_candidate keep = { .effect = c->effect, .rc = c->rc,
                                                    .fit_seconds = c->fit_seconds,
                                                    .reason = "its fit failed" };
                        candidate_free(c);
                        *c = keep;
                        c->gain = c->gain_se = c->gain_lo95 = NAN;
                }
        }
        /* rank; models[] follows the candidates through their index in cands */
        for (int i = 0; i < n_cand; i++)
                res.candidates[i].orig = i;
        qsort(res.candidates, (size_t)n_cand, sizeof(rsd_diag_candidate), cand_cmp);
        for (int i = 0; i < n_cand; i++)
                res.candidates[i].rank = i + 1;
        for (int i = 0; i < n_cand; i++) {
                rsd_diag_candidate *c = &res.candidates[i];
                if (c->rc == 0 && c->significant) {
                        res.verdict = i;
                        res.verdict_effect = c->effect;
                        res.verdict_model = models[c->orig];
                        models[c->orig] = NULL;
                        break;
                }
        }
        res.structure_model = res.verdict_model ? res.verdict_effect : "base";
        if ((r = build_structure(res.verdict_model ? res.verdict_model : base, !res.verdict_model,
                                 &w, &res)) < 0)
                goto fail;
        for (int i = 0; i < n_cand; i++)
                rsd_noise_model_free(models[i]);
        free(models);
        free(cands);
        free(train);
        work_done(&w);
        *ret = res;
        return 0;
fail:
        if (models)
                for (int i = 0; i < n_cand; i++)
                        rsd_noise_model_free(models[i]);
        free(models);
        free(cands);
        free(train);
        work_done(&w);
        rsd_diag_result_free(&res);
        return r;
}
