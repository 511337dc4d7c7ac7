/* Maximum-likelihood fitting of a noise model; see fit.h for the likelihood, the optimizer
 * and the confidence intervals. */
#include "daemon/noise/fit.h"

#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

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
        float hl = PL(RSD_FEAT_HIGHLIGHT), irsat = PL(RSD_FEAT_IR_SATURATION);
        if (isfinite(hl))
                out->highlight = hl;
        else if (isfinite(irsat))
                out->highlight = irsat;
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
        }
        int r = push_scene(d, scene_id, cam, px, got);
        if (r < 0)
                free(px);
        return r;
}

/* ---- likelihood ---- */

static void pixel_nll(const rsd_pixel_pred *pr, const rsd_fit_pixel *x, double quant_var,
                      double *drop, double *depth) {
        double p = pr->p;
        if (!(p >= P_CLAMP))
                p = P_CLAMP;
        if (p > 1 - P_CLAMP)
                p = 1 - P_CLAMP;
        int nv = x->n - x->k;
        *drop = -(x->k * log(p) + nv * log1p(-p));
        *depth = 0;
        if (nv <= 0 || !isfinite(pr->mean_z) || !isfinite(pr->std_z))
                return;
        double mu = pr->mean_z - x->f.z;
        double var = pr->std_z * pr->std_z + quant_var + 1e-18;
        double dm = x->mean_r - mu;
        *depth = 0.5 * nv * log(2 * M_PI * var) + (x->m2 + nv * dm * dm) / (2 * var);
}

int rsd_fit_nll_eval(const rsd_noise_model *m, const rsd_fit_data *d, const bool *use,
                     rsd_fit_nll *ret) {
        if (!m || !d || !ret)
                return -EINVAL;
        rsd_fit_nll a = { 0 };
        for (int s = 0; s < d->n_scenes; s++) {
                if (use && !use[s])
                        continue;
                const rsd_fit_scene *sc = &d->scenes[s];
                double qv = sc->cam.depth_scale * sc->cam.depth_scale / 12.0;
                for (size_t i = 0; i < sc->n_px; i++) {
                        const rsd_fit_pixel *x = &sc->px[i];
                        if (x->n <= 0)
                                continue;
                        rsd_pixel_pred pr;
                        if (rsd_noise_model_predict(m, &sc->cam, &x->f, -1, &pr) < 0)
                                continue;
                        double dr, de;
                        pixel_nll(&pr, x, qv, &dr, &de);
                        a.dropout += dr;
                        a.depth += de;
                        a.n_pixel_frames += x->n;
                        a.n_valid += x->n - x->k;
                        a.n_pixels++;
                }
        }
        if (!(a.n_pixel_frames > 0))
                return -EINVAL;
        a.total = a.dropout + a.depth;
        a.per_frame = a.total / a.n_pixel_frames;
        *ret = a;
        return 0;
}

/* ---- optimizer ---- */

void rsd_fit_options_init(rsd_fit_options *o) {
        *o = (rsd_fit_options){ .max_sweeps = 100, .xtol = 1e-5 };
}

void rsd_fit_result_done(rsd_fit_result *r) {
        if (!r)
                return;
        free(r->params);
        r->params = NULL;
        r->n_params = 0;
}

typedef struct fit_ctx {
        rsd_noise_model *m;
        const rsd_fit_data *d;
        const bool *use;
        int n;
        double *x;              /* current natural values */
        double *lo, *hi;
        bool *logsp;
        int evals;
} fit_ctx;

/* Total NLL at the natural parameter vector x (INFINITY outside the bounds). */
static double eval_at(fit_ctx *c, const double *x) {
        if (rsd_noise_model_set_vector(c->m, x, c->n) < 0)
                return INFINITY;
        c->evals++;
        rsd_fit_nll r;
        if (rsd_fit_nll_eval(c->m, c->d, c->use, &r) < 0 || !isfinite(r.total))
                return INFINITY;
        return r.total;
}

static double to_t(const fit_ctx *c, int j, double x) {
        return c->logsp[j] ? log(x) : x;
}
static double from_t(const fit_ctx *c, int j, double t) {
        double x = c->logsp[j] ? exp(t) : t;
        return x < c->lo[j] ? c->lo[j] : x > c->hi[j] ? c->hi[j] : x;
}

/* f along coordinate j at transformed t; the other coordinates at c->x. */
static double eval_coord(fit_ctx *c, double *work, int j, double t) {
        memcpy(work, c->x, (size_t)c->n * sizeof(double));
        work[j] = from_t(c, j, t);
        return eval_at(c, work);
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
        double move = fabs(best_t - to_t(c, j, c->x[j]));
        if (best_f < *f) {
                c->x[j] = from_t(c, j, best_t);
                *f = best_f;
        }
        /* next bracket: a few times the last move, at least 100 tolerances, at most ¼ range */
        double nh = fmax(4 * move, 100 * tol);
        *half_width = fmin(nh, 0.25 * range);
        return move;
}

/* ---- confidence intervals ---- */

/* Cholesky inverse of the k×k SPD matrix a (row-major), in place; false if not SPD. */
static bool spd_inverse(double *a, int k) {
        double *L = calloc((size_t)k * (size_t)k, sizeof(double));
        double *inv = calloc((size_t)k * (size_t)k, sizeof(double));
        bool ok = L && inv;
        for (int i = 0; ok && i < k; i++)
                for (int j = 0; ok && j <= i; j++) {
                        double s = a[i * k + j];
                        for (int q = 0; q < j; q++)
                                s -= L[i * k + q] * L[j * k + q];
                        if (i == j) {
                                if (!(s > 0))
                                        ok = false;
                                else
                                        L[i * k + i] = sqrt(s);
                        } else
                                L[i * k + j] = s / L[j * k + j];
                }
        /* inverse column by column: solve L Lᵀ x = e_col */
        for (int col = 0; ok && col < k; col++) {
                double *y = inv + (size_t)col * (size_t)k; /* stored as a row, symmetric */
                for (int i = 0; i < k; i++) {
                        double s = i == col ? 1.0 : 0.0;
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
        if (ok)
                memcpy(a, inv, (size_t)k * (size_t)k * sizeof(double));
        free(L);
        free(inv);
        return ok;
}

static double step_for(const fit_ctx *c, int j) {
        double h = 1e-3 * fmax(fabs(c->x[j]), 1e-3 * (c->hi[j] - c->lo[j]));
        return h > 0 ? h : 1e-9;
}

/* One-sided or central second derivative along j at c->x (f0 = f(c->x)). */
static double curvature(fit_ctx *c, double *work, int j, double f0) {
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
                if (xs[q] == x) {
                        fv[q] = f0;
                        continue;
                }
                memcpy(work, c->x, (size_t)c->n * sizeof(double));
                work[j] = fmin(c->hi[j], fmax(c->lo[j], xs[q]));
                fv[q] = eval_at(c, work);
        }
        return (fv[0] - 2 * fv[1] + fv[2]) / (h * h);
}

static double eval_pair(fit_ctx *c, double *work, int i, double di, int j, double dj) {
        memcpy(work, c->x, (size_t)c->n * sizeof(double));
        work[i] += di;
        work[j] += dj;
        return eval_at(c, work);
}

static void compute_cis(fit_ctx *c, double *work, rsd_fit_result *r, double f0) {
        int n = c->n;
        double *diag = calloc((size_t)n, sizeof(double));
        int *idx = calloc((size_t)n, sizeof(int));
        double *Hm = calloc((size_t)n * (size_t)n, sizeof(double));
        if (!diag || !idx || !Hm)
                goto out;
        int k = 0;
        for (int j = 0; j < n; j++) {
                rsd_fit_param *p = &r->params[j];
                p->se = NAN;
                if (p->fixed) {
                        p->ci_lo = p->ci_hi = p->value;
                        continue;
                }
                diag[j] = curvature(c, work, j, f0);
                double h = step_for(c, j);
                if (!p->at_bound && c->x[j] - h >= c->lo[j] && c->x[j] + h <= c->hi[j] && diag[j] > 0)
                        idx[k++] = j;
        }
        r->marginal = false;
        if (k > 0) {
                for (int a = 0; a < k; a++) {
                        Hm[a * k + a] = diag[idx[a]];
                        for (int b = 0; b < a; b++) {
                                int i = idx[a], j = idx[b];
                                double hi_ = step_for(c, i), hj = step_for(c, j);
                                double v = (eval_pair(c, work, i, hi_, j, hj) - eval_pair(c, work, i, hi_, j, -hj) -
                                            eval_pair(c, work, i, -hi_, j, hj) + eval_pair(c, work, i, -hi_, j, -hj)) /
                                           (4 * hi_ * hj);
                                Hm[a * k + b] = Hm[b * k + a] = v;
                        }
                }
                if (spd_inverse(Hm, k)) {
                        r->marginal = true;
                        for (int a = 0; a < k; a++)
                                r->params[idx[a]].se = sqrt(Hm[a * k + a]);
                }
        }
        for (int j = 0; j < n; j++) {
                rsd_fit_param *p = &r->params[j];
                if (p->fixed)
                        continue;
                if (isnan(p->se) && diag[j] > 0)
                        p->se = 1 / sqrt(diag[j]);
                if (isfinite(p->se)) {
                        p->ci_lo = fmax(p->lo, p->value - 1.96 * p->se);
                        p->ci_hi = fmin(p->hi, p->value + 1.96 * p->se);
                } else {
                        p->ci_lo = p->lo;
                        p->ci_hi = p->hi;
                }
        }
out:
        free(diag);
        free(idx);
        free(Hm);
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
        if (o->max_sweeps <= 0 || !(o->xtol > 0) || o->xtol >= 1)
                return -EINVAL;
        int n = rsd_noise_model_n_params(m);
        rsd_fit_result r = { .n_params = n };
        int rc = rsd_fit_nll_eval(m, d, o->use_scene, &r.start);
        if (rc < 0)
                return rc;
        size_t nn = (size_t)(n > 0 ? n : 1);
        fit_ctx c = { .m = m, .d = d, .use = o->use_scene, .n = n };
        c.x = calloc(nn, sizeof(double));
        c.lo = calloc(nn, sizeof(double));
        c.hi = calloc(nn, sizeof(double));
        c.logsp = calloc(nn, sizeof(bool));
        double *work = calloc(nn, sizeof(double)), *hw = calloc(nn, sizeof(double));
        r.params = calloc(nn, sizeof(rsd_fit_param));
        if (!c.x || !c.lo || !c.hi || !c.logsp || !work || !hw || !r.params) {
                rc = -ENOMEM;
                goto fail;
        }
        rsd_noise_model_params_vector(m, c.x, n);
        rsd_noise_model_bounds_vector(m, c.lo, c.hi, n);
        for (int j = 0; j < n; j++) {
                rsd_fit_param *p = &r.params[j];
                rsd_noise_model_param_name(m, j, p->name, sizeof(p->name));
                p->start = c.x[j];
                p->lo = c.lo[j];
                p->hi = c.hi[j];
                p->fixed = (o->fixed && o->fixed[j]) || !(c.hi[j] > c.lo[j]);
                c.logsp[j] = c.lo[j] > 0;
                hw[j] = 0.1 * (to_t(&c, j, c.hi[j]) - to_t(&c, j, c.lo[j]));
        }
        double f = r.start.total;
        int sweep;
        r.converged = false;
        for (sweep = 0; sweep < o->max_sweeps; sweep++) {
                double max_rel = 0;
                for (int j = 0; j < n; j++) {
                        if (r.params[j].fixed)
                                continue;
                        double range = to_t(&c, j, c.hi[j]) - to_t(&c, j, c.lo[j]);
                        double mv = line_min(&c, work, j, &f, &hw[j], o->xtol);
                        if (mv / range > max_rel)
                                max_rel = mv / range;
                }
                if (max_rel <= 10 * o->xtol) {
                        r.converged = true;
                        sweep++;
                        break;
                }
        }
        r.iterations = sweep;
        rc = rsd_noise_model_set_vector(m, c.x, n);
        if (rc < 0)
                goto fail;
        for (int j = 0; j < n; j++) {
                rsd_fit_param *p = &r.params[j];
                p->value = c.x[j];
                double tol = 1e-4 * (to_t(&c, j, c.hi[j]) - to_t(&c, j, c.lo[j]));
                double t = to_t(&c, j, c.x[j]);
                p->at_bound = !p->fixed && (t - to_t(&c, j, c.lo[j]) <= tol ||
                                            to_t(&c, j, c.hi[j]) - t <= tol);
        }
        compute_cis(&c, work, &r, f);
        rc = rsd_noise_model_set_vector(m, c.x, n);
        if (rc >= 0)
                rc = rsd_fit_nll_eval(m, d, o->use_scene, &r.best);
        if (rc < 0)
                goto fail;
        r.evaluations = c.evals + 2;
        free(c.x);
        free(c.lo);
        free(c.hi);
        free(c.logsp);
        free(work);
        free(hw);
        *ret = r;
        return 0;
fail:
        free(c.x);
        free(c.lo);
        free(c.hi);
        free(c.logsp);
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
                val_frac = 0.2;
        if (val_frac > 1)
                val_frac = 1;
        int nv = (int)lround(val_frac * n);
        if (n >= 2) {
                if (nv < 1)
                        nv = 1;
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
