/* Finding a missing effect (daemon/noise/diagnose.h): synthetic scenes sampled from the
 * default model plus one hidden effect; the default model is fitted on the training scenes
 * and rsd_diagnose() must name the hidden effect, rank it first and call it significant, with
 * partial-dependence evidence that the candidate tracks the observed rates better than the
 * base model. Controls: the default model alone gives no verdict; without candidates, the
 * unexplained-structure table of the base model points at the hidden effect's feature. */
#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "common/util.h"
#include "daemon/noise/diagnose.h"
#include "tests/unit/check.h"

#define W 80
#define H 60
#define TILE 10
#define N_SCENES 6
#define N_VAL 2         /* the last two scenes */
#define FRAMES 40
/* The model a user starts from (the daemon's default effect set). */
#define DEFAULT_EFFECTS "axial_noise,invalid_band,occlusion_shadow,random_dropout"

typedef struct scene {
        rsd_noise_camera cam;
        float depth[W * H];
        rsd_pixel_features pf[W * H];
} scene;

static double urand(rsd_rng *r, double a, double b) {
        return a + (b - a) * rsd_rng_uniform(r);
}

static double lrand(rsd_rng *r, double a, double b) {
        return exp(urand(r, log(a), log(b)));
}

/* The nearest horizontal depth jump (> 5%) in the row, as features.h defines the edge offset:
 * u − u_e with u_e the nearer surface's first column; the nearer depth when u is on the far
 * side. */
static void edge_scan(const float *z, int u, int v, double *offset, double *near_z) {
        *offset = INFINITY;
        *near_z = NAN;
        for (int a = 0; a + 1 < W; a++) {
                double zl = z[v * W + a], zr = z[v * W + a + 1];
                if (fabs(zl - zr) <= 0.05 * fmin(zl, zr))
                        continue;
                int ue = zl < zr ? a : a + 1;
                double off = u - ue;
                if (fabs(off) < fabs(*offset)) {
                        *offset = off;
                        double zn = fmin(zl, zr);
                        *near_z = z[v * W + u] > 1.05 * zn ? zn : NAN;
                }
        }
}

/* 8×6 tiles of 10×10 px, each with its own depth (1-5 m), slant, luma, texture and (a third
 * of them) highlights; per-pixel jitter on the photometric features. */
static int scene_make(scene *s, uint64_t seed) {
        int r = rsd_noise_camera_nominal(RSD_NOISE_D435, 848, 480, &s->cam);
        if (r < 0)
                return r;
        /* an 80 px wide image of a 44° lens: band ≈ 5 px at 1 m, σ_z ≈ 16 mm·z² */
        s->cam.fx = s->cam.fy = 100;
        s->cam.width = W;
        s->cam.height = H;
        s->cam.cx = W / 2.0;
        s->cam.cy = H / 2.0;
        rsd_rng rng;
        rsd_rng_seed(&rng, rsd_hash64(seed));
        struct { double z, tx, ty, luma, tex, hl; } t[(W / TILE) * (H / TILE)];
        for (int i = 0; i < (W / TILE) * (H / TILE); i++) {
                t[i].z = urand(&rng, 1.0, 5.0);
                t[i].tx = urand(&rng, -80, 80) * M_PI / 180;
                t[i].ty = urand(&rng, -50, 50) * M_PI / 180;
                t[i].luma = lrand(&rng, 0.004, 0.8);
                t[i].tex = lrand(&rng, 0.001, 0.2);
                t[i].hl = rsd_rng_uniform(&rng) < 0.33 ? urand(&rng, 0.0, 0.9) : 0.0;
        }
        for (int v = 0; v < H; v++)
                for (int u = 0; u < W; u++)
                        s->depth[v * W + u] = (float)t[(v / TILE) * (W / TILE) + u / TILE].z;
        static float vis[W * H];
        if ((r = rsd_features_visibility(W, H, s->depth, s->cam.fx, s->cam.baseline_m, vis)) < 0)
                return r;
        for (int v = 0; v < H; v++)
                for (int u = 0; u < W; u++) {
                        int i = v * W + u;
                        const int ti = (v / TILE) * (W / TILE) + u / TILE;
                        rsd_pixel_features *f = &s->pf[i];
                        rsd_pixel_features_init(f, s->depth[i], u, v);
                        f->theta_x = t[ti].tx;
                        f->theta_y = t[ti].ty;
                        f->theta = fmin(hypot(t[ti].tx, t[ti].ty), 89 * M_PI / 180);
                        f->luma = fmin(1, t[ti].luma * urand(&rng, 0.9, 1.1));
                        f->texture = t[ti].tex * urand(&rng, 0.9, 1.1);
                        f->highlight = t[ti].hl > 0 ? fmin(1, t[ti].hl * urand(&rng, 0.9, 1.1)) : 0;
                        edge_scan(s->depth, u, v, &f->near_edge_offset, &f->near_edge_z);
                        f->edge_dist = fabs(f->near_edge_offset);
                        f->visible_right = !(vis[i] == 0);
                        int bd = u < v ? u : v;
                        bd = W - 1 - u < bd ? W - 1 - u : bd;
                        bd = H - 1 - v < bd ? H - 1 - v : bd;
                        f->border_dist = bd;
                }
        return 0;
}

/* FRAMES frames of the truth model reduced to the fit's sufficient statistics. */
static int scene_record(const scene *s, const rsd_noise_model *truth, uint64_t seed,
                        rsd_fit_data *d, const char *id) {
        rsd_stats_acc acc;
        int r = rsd_stats_acc_init(&acc, W, H, s->cam.depth_scale);
        if (r < 0)
                return r;
        static uint16_t frame[W * H];
        static rsd_fit_pixel px[W * H];
        for (int t = 0; t < FRAMES && r >= 0; t++) {
                r = rsd_noise_model_sample(truth, &s->cam, s->depth, s->pf, seed * 1000 + (uint64_t)t, frame);
                if (r >= 0)
                        r = rsd_stats_acc_add(&acc, frame);
        }
        for (int i = 0; r >= 0 && i < W * H; i++) {
                int nv = acc.n_valid[i];
                px[i] = (rsd_fit_pixel){ .f = s->pf[i], .n = acc.n_frames, .k = acc.n_frames - nv,
                                         .mean_r = nv > 0 ? acc.mean[i] - s->depth[i] : 0,
                                         .m2 = nv >= 2 ? acc.m2[i] : 0 };
        }
        if (r >= 0)
                r = rsd_fit_data_add_scene(d, id, &s->cam, px, W * H);
        rsd_stats_acc_done(&acc);
        return r;
}

typedef struct hidden {
        const char *effect;     /* NULL: the control (default model only) */
        const char *overrides;  /* its parameters, clearly away from the defaults */
        const char *feature;    /* where the base model's unexplained structure should point */
        const char *check;      /* parameters the fit must recover within 25%: the identifiable
                                 * ones (edge_flying_pixels' w and sigma_l only act together) */
} hidden;

static const hidden cases[] = {
        { "low_albedo_dropout", "low_albedo_dropout.i50=0.06,low_albedo_dropout.b=-3", "luma",
          "i50,b" },
        { "grazing_dropout", "grazing_dropout.theta0=0.96,grazing_dropout.width=0.09", "theta",
          "theta0,width" },
        { "textureless_dropout", "textureless_dropout.t0=0.02,textureless_dropout.w=0.4", "texture",
          "t0,w" },
        { "specular_dropout", "specular_dropout.h50=0.3,specular_dropout.width=0.08", "highlight",
          "h50,width" },
        { "range_limit", "range_limit.z50=3.5,range_limit.wz=0.4", "z", "z50,wz" },
        { "incidence_angle", "incidence_angle.kx=0.003", "theta_x", "kx" },
        { "edge_flying_pixels", "edge_flying_pixels.s0=3,edge_flying_pixels.w=1,"
                                "edge_flying_pixels.eps_fly=0.15",
          /* eps_fly moves the pixel mean more than its spread, and the fit scores only the
           * temporal channel (fit.h), so it is loosely identified: s0 is checked */
          "edge_offset", "s0" },
        { NULL, NULL, NULL, NULL },
};

static const char *BASE_TRUTH = "axial_noise.s=0.1,random_dropout.p0=0.03";

/* Σ frames·|predicted − observed| over a curve's bins, for dropout (sigma false) or σ. */
static double curve_misfit(const rsd_diag_curve *c, bool cand, bool sigma) {
        double s = 0;
        for (int b = 0; b < c->n_bins; b++) {
                const rsd_diag_bin *x = &c->bins[b];
                if (!(x->frames > 0))
                        continue;
                double obs = sigma ? x->sigma_obs : x->dropout_obs;
                double pred = sigma ? (cand ? x->sigma_cand : x->sigma_base) : (cand ? x->p_cand : x->p_base);
                if (isfinite(obs) && isfinite(pred))
                        s += x->frames * fabs(pred - obs);
        }
        return s;
}

static int structure_rank(const rsd_diag_result *r, const char *name) {
        for (int i = 0; i < r->n_structure; i++)
                if (strcmp(r->structure[i].name, name) == 0)
                        return i + 1;
        return -1;
}

static void print_structure(const rsd_diag_result *r, int top) {
        for (int i = 0; i < top && i < r->n_structure; i++) {
                const rsd_diag_structure *s = &r->structure[i];
                const rsd_diag_sbin *b = s->worst_bin >= 0 ? &s->bins[s->worst_bin] : NULL;
                printf("      %-12s explained %.5f (concentration %.5f)  worst bin [%g, %g): "
                       "recoverable %.1f nats, dropout %.3f vs %.3f, sigma %.4f vs %.4f m\n",
                       s->name, s->explained, s->concentration, b ? b->lo : NAN, b ? b->hi : NAN,
                       b ? b->recoverable : NAN, b ? b->dropout_obs : NAN, b ? b->dropout_pred : NAN,
                       b ? b->sigma_obs : NAN, b ? b->sigma_pred : NAN);
        }
}

typedef struct summary {
        const char *truth;
        const char *verdict;
        int rank;               /* of the hidden effect (control: 0) */
        double gain, se, lo95;  /* of the hidden effect (control: of the top candidate) */
        const char *top_feature;
        int feature_rank;
} summary;

static void run_case(scene *sc, const hidden *h, double *seconds, summary *sum) {
        char list[256];
        snprintf(list, sizeof(list), "%s%s%s", DEFAULT_EFFECTS, h->effect ? "," : "",
                 h->effect ? h->effect : "");
        rsd_noise_model *truth = NULL, *base = NULL;
        CHECK_INT(rsd_noise_model_new_from_list(RSD_NOISE_D435, list, &truth), 0);
        CHECK_INT(rsd_noise_model_set_overrides(truth, BASE_TRUTH), 0);
        if (h->overrides)
                CHECK_INT(rsd_noise_model_set_overrides(truth, h->overrides), 0);
        rsd_fit_data d = { 0 };
        bool is_val[N_SCENES];
        for (int s = 0; s < N_SCENES; s++) {
                char id[16];
                snprintf(id, sizeof(id), "scene-%d", s);
                CHECK_INT(scene_record(&sc[s], truth, (uint64_t)(s + 1) * 7919, &d, id), 0);
                is_val[s] = s >= N_SCENES - N_VAL;
        }
        CHECK_INT(rsd_noise_model_new_from_list(RSD_NOISE_D435, DEFAULT_EFFECTS, &base), 0);
        bool train[N_SCENES];
        for (int s = 0; s < N_SCENES; s++)
                train[s] = !is_val[s];
        rsd_fit_options fo;
        rsd_fit_options_init(&fo);
        fo.use_scene = train;
        rsd_fit_result fr = { 0 };
        uint64_t t0 = rsd_now_usec();
        CHECK_INT(rsd_fit_model(base, &d, &fo, &fr), 0);

        rsd_diag_options o;
        rsd_diag_options_init(&o);
        o.is_val = is_val;
        o.tile = 16;
        o.seed = 5;
        rsd_diag_result res;
        int rc = rsd_diagnose(base, &d, &o, &res);
        *seconds = (rsd_now_usec() - t0) * 1e-6;
        CHECK_INT(rc, 0);
        if (rc < 0)
                goto out;
        printf("truth: default + %s (%s)\n", h->effect ? h->effect : "nothing",
               h->overrides ? h->overrides : "-");
        printf("  base: held-out NLL %.5f nats/pixel-frame, excess %.5f; %zu px, %d blocks; %.2f s\n",
               res.base_val.per_frame, res.base_excess, res.val_pixels, res.n_blocks, *seconds);
        printf("    %-4s %-22s %10s %10s %10s %4s %6s\n", "rank", "candidate", "gain", "se", "lo95",
               "sig", "fit s");
        for (int i = 0; i < res.n_candidates; i++) {
                const rsd_diag_candidate *c = &res.candidates[i];
                printf("    %-4d %-22s %10.5f %10.5f %10.5f %4s %6.2f%s%s%s\n", c->rank, c->effect, c->gain,
                       c->gain_se, c->gain_lo95, c->significant ? "yes" : "no", c->fit_seconds,
                       c->rc ? " FAILED" : "", c->reason ? " - " : "", c->reason ? c->reason : "");
        }
        CHECK_INT(res.n_candidates, 9); /* non-baseline, not bias-only effects not in the default model */
        *sum = (summary){ .truth = h->effect ? h->effect : "(default only)", .verdict = res.verdict_effect,
                          .gain = res.candidates[0].gain, .se = res.candidates[0].gain_se,
                          .lo95 = res.candidates[0].gain_lo95 };
        for (int i = 0; h->effect && i < res.n_candidates; i++)
                if (strcmp(res.candidates[i].effect, h->effect) == 0)
                        *sum = (summary){ .truth = h->effect, .verdict = res.verdict_effect,
                                          .rank = res.candidates[i].rank, .gain = res.candidates[i].gain,
                                          .se = res.candidates[i].gain_se, .lo95 = res.candidates[i].gain_lo95 };
        if (h->effect) {
                CHECK_STR(res.verdict_effect, h->effect);
                CHECK_INT(res.verdict, 0);
                CHECK_STR(res.candidates[0].effect, h->effect);
                CHECK(res.candidates[0].significant);
                CHECK(res.candidates[0].gain_lo95 > 0 && res.candidates[0].gain > o.min_gain);
                CHECK(res.verdict_model && rsd_noise_model_has_effect(res.verdict_model, h->effect));
                CHECK_STR(res.structure_model, h->effect);
                /* evidence: along its feature the candidate tracks what was observed better */
                const rsd_diag_candidate *c = &res.candidates[0];
                /* its fitted parameters recover the hidden ones */
                int n_near = 0, n_set = 0;
                for (int j = 0; j < c->n_params; j++) {
                        const rsd_fit_param *p = &c->params[j];
                        double want;
                        if (strncmp(p->name, h->effect, strlen(h->effect)) != 0 ||
                            rsd_noise_model_get_param(truth, p->name, &want) < 0)
                                continue;
                        /* is the short name in h->check? */
                        const char *shortn = p->name + strlen(h->effect) + 1;
                        bool set = false;
                        for (const char *q = h->check; q && *q; q += strcspn(q, ",") + (q[strcspn(q, ",")] == ',')) {
                                size_t len = strcspn(q, ",");
                                set = set || (strlen(shortn) == len && strncmp(q, shortn, len) == 0);
                        }
                        bool near = fabs(p->value - want) <= 0.25 * fabs(want) + 1e-12;
                        printf("    %-34s true %-8.4g fitted %-9.4g CI [%.4g, %.4g]%s\n", p->name, want,
                               p->value, p->ci_lo, p->ci_hi, set ? " (checked)" : "");
                        if (set) {
                                n_set++;
                                n_near += near;
                        }
                }
                CHECK(n_set > 0 && n_near == n_set);
                bool noise = strcmp(h->effect, "incidence_angle") == 0 ||
                             strcmp(h->effect, "edge_flying_pixels") == 0;
                double mb = curve_misfit(&c->curve, false, noise), mc = curve_misfit(&c->curve, true, noise);
                printf("  evidence along %s: frame-weighted |pred - obs| of %s: base %.4g, candidate %.4g\n",
                       c->curve.name, noise ? "sigma" : "dropout", mb, mc);
                CHECK(mc < 0.5 * mb);
                printf("  unexplained structure after the verdict (excess %.5f):\n", res.structure_excess);
                print_structure(&res, 3);
                /* the verdict explains most of what the base model left */
                CHECK(res.structure_excess < 0.5 * res.base_excess);
        } else {
                CHECK(res.verdict_effect == NULL);
                CHECK_INT(res.verdict, -1);
                CHECK(res.verdict_model == NULL);
                CHECK_STR(res.structure_model, "base");
                printf("  unexplained structure of the base model (excess %.5f):\n", res.structure_excess);
                print_structure(&res, 3);
                for (int i = 0; i < res.n_candidates; i++)
                        CHECK(!res.candidates[i].significant);
        }
        rsd_diag_result_free(&res);

        /* without candidates: the base model's unexplained structure points at the feature */
        rsd_diag_options o2 = o;
        const char *none[1] = { NULL };
        o2.candidates = none;
        o2.n_candidates = 0;
        rc = rsd_diagnose(base, &d, &o2, &res);
        CHECK_INT(rc, 0);
        if (rc == 0) {
                CHECK_INT(res.n_candidates, 0);
                CHECK(res.verdict_effect == NULL);
                if (h->effect) {
                        int rk = structure_rank(&res, h->feature);
                        sum->top_feature = res.structure[0].name;
                        sum->feature_rank = rk;
                        printf("  base model's unexplained structure: %s ranked %d (excess %.5f)\n",
                               h->feature, rk, res.structure_excess);
                        print_structure(&res, 3);
                        CHECK(rk >= 1 && rk <= 2);
                        CHECK(res.structure[0].explained > o.min_gain);
                } else {
                        /* a model that describes the data leaves no concentrated excess */
                        printf("  control: top explained %.5f (%s)\n", res.structure[0].explained,
                               res.structure[0].name);
                        sum->top_feature = res.structure[0].name;
                        CHECK(res.structure[0].explained < o.min_gain);
                }
                rsd_diag_result_free(&res);
        }
out:
        rsd_fit_result_done(&fr);
        rsd_noise_model_free(base);
        rsd_noise_model_free(truth);
        rsd_fit_data_done(&d);
}

static void test_api(scene *sc) {
        rsd_noise_model *base = NULL;
        CHECK_INT(rsd_noise_model_new_from_list(RSD_NOISE_D435, DEFAULT_EFFECTS, &base), 0);
        rsd_fit_data d = { 0 };
        CHECK_INT(scene_record(&sc[0], base, 1, &d, "a"), 0);
        CHECK_INT(scene_record(&sc[1], base, 2, &d, "b"), 0);
        bool is_val[2] = { false, true }, all_train[2] = { false, false };
        rsd_diag_options o;
        rsd_diag_options_init(&o);
        CHECK(o.min_gain == 2e-4 && o.min_rel_gain == 0.1 && o.tile == 32 && o.n_boot == 200 && o.fit.max_sweeps == 100);
        rsd_diag_result res;
        CHECK_INT(rsd_diagnose(base, &d, &o, &res), -EINVAL); /* no split */
        o.is_val = all_train;
        CHECK_INT(rsd_diagnose(base, &d, &o, &res), -EINVAL); /* nothing held out */
        o.is_val = is_val;
        const char *bad[1] = { "no_such_effect" };
        o.candidates = bad;
        o.n_candidates = 1;
        CHECK_INT(rsd_diagnose(base, &d, &o, &res), -ENOENT);
        /* an effect already in the base model is skipped; a given one is fitted */
        const char *two[2] = { "axial_noise", "range_limit" };
        o.candidates = two;
        o.n_candidates = 2;
        CHECK_INT(rsd_diagnose(base, &d, &o, &res), 0);
        CHECK_INT(res.n_candidates, 1);
        CHECK_STR(res.candidates[0].effect, "range_limit");
        CHECK_INT(res.candidates[0].rc, 0);
        CHECK_INT(res.candidates[0].n_params, rsd_noise_model_n_params(base) + 2);
        CHECK_STR(res.candidates[0].curve.name, "z");
        double g1 = res.candidates[0].gain, se1 = res.candidates[0].gain_se;
        rsd_diag_result_free(&res);
        /* deterministic */
        CHECK_INT(rsd_diagnose(base, &d, &o, &res), 0);
        CHECK(res.candidates[0].gain == g1 && res.candidates[0].gain_se == se1);
        rsd_diag_result_free(&res);
        rsd_diag_result_free(&res); /* idempotent */

        const rsd_effect_desc *e;
        CHECK_INT(rsd_effect_lookup("low_albedo_dropout", &e), 0);
        CHECK_INT(rsd_diag_primary_feature(e, true), RSD_FEAT_IR);
        CHECK_INT(rsd_diag_primary_feature(e, false), RSD_FEAT_LUMA);
        CHECK_INT(rsd_effect_lookup("edge_flying_pixels", &e), 0);
        CHECK_INT(rsd_diag_primary_feature(e, false), RSD_FEAT_EDGE_OFFSET);
        rsd_pixel_features f;
        rsd_pixel_features_init(&f, 2.0, 10, 3);
        f.theta_x = M_PI / 4;
        CHECK(fabs(rsd_diag_feature_value(RSD_FEAT_THETA_X, &f, &sc[0].cam) - 45) < 1e-9);
        CHECK(rsd_diag_feature_value(RSD_FEAT_EDGE_OFFSET, &f, &sc[0].cam) == RSD_FEATURE_FAR);
        CHECK(fabs(rsd_diag_feature_value(RSD_FEAT_BAND, &f, &sc[0].cam) -
                   (10 - sc[0].cam.fx * sc[0].cam.baseline_m / 2.0)) < 1e-9);
        CHECK(isnan(rsd_diag_feature_value(RSD_FEAT_IR, &f, &sc[0].cam)));

        /* the threaded fit gives the same bits for any thread count (block partials are summed
         * in a fixed order) */
        rsd_noise_model *m1 = NULL, *m3 = NULL;
        CHECK_INT(rsd_noise_model_new_from_list(RSD_NOISE_D435, DEFAULT_EFFECTS ",low_albedo_dropout", &m1), 0);
        CHECK_INT(rsd_noise_model_new_from_list(RSD_NOISE_D435, DEFAULT_EFFECTS ",low_albedo_dropout", &m3), 0);
        rsd_fit_options fo;
        rsd_fit_options_init(&fo);
        CHECK_INT(fo.threads, 0);
        rsd_fit_result r1 = { 0 }, r3 = { 0 };
        fo.threads = 1;
        CHECK_INT(rsd_fit_model(m1, &d, &fo, &r1), 0);
        fo.threads = 3;
        CHECK_INT(rsd_fit_model(m3, &d, &fo, &r3), 0);
        CHECK(r1.best.total == r3.best.total && r1.evaluations == r3.evaluations);
        for (int j = 0; j < r1.n_params && j < r3.n_params; j++)
                CHECK(r1.params[j].value == r3.params[j].value && r1.params[j].ci_lo == r3.params[j].ci_lo);
        rsd_fit_nll e1;
        CHECK_INT(rsd_fit_nll_eval(m1, &d, NULL, &e1), 0);
        CHECK(e1.total == r1.best.total);
        fo.threads = -1;
        CHECK_INT(rsd_fit_model(m1, &d, &fo, &r3), -EINVAL);
        rsd_fit_result_done(&r1);
        rsd_fit_result_done(&r3);
        rsd_noise_model_free(m1);
        rsd_noise_model_free(m3);
        rsd_noise_model_free(base);
        rsd_fit_data_done(&d);
}

int main(void) {
        static scene sc[N_SCENES];
        for (int s = 0; s < N_SCENES; s++) {
                int r = scene_make(&sc[s], 100 + (uint64_t)s);
                CHECK_INT(r, 0);
                if (r < 0)
                        return check_report("test_noise_diagnose");
        }
        test_api(sc);
        double total = 0;
        enum { N_CASES = sizeof(cases) / sizeof(cases[0]) };
        summary sum[N_CASES] = { 0 };
        for (size_t i = 0; i < N_CASES; i++) {
                double t;
                run_case(sc, &cases[i], &t, &sum[i]);
                total += t;
        }
        printf("\n%-22s %-22s %4s %9s %8s %9s  %s\n", "hidden effect", "verdict", "rank", "gain", "se",
               "lo95", "base model's top structure (rank of the effect's feature)");
        for (size_t i = 0; i < N_CASES; i++)
                printf("%-22s %-22s %4d %9.5f %8.5f %9.5f  %s (%d)\n", sum[i].truth,
                       sum[i].verdict ? sum[i].verdict : "none", sum[i].rank, sum[i].gain, sum[i].se,
                       sum[i].lo95, sum[i].top_feature ? sum[i].top_feature : "-", sum[i].feature_rank);
        printf("(gain in nats per held-out pixel-frame; for the control, the top candidate's)\n");
        printf("fits and diagnoses: %.1f s\n", total);
        return check_report("test_noise_diagnose");
}
