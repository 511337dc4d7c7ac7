/* Held-out scores (daemon/noise/compare.h) on synthetic measurements with known laws. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "common/util.h"
#include "daemon/noise/compare.h"
#include "daemon/noise/excess.h"
#include "check.h"

#define CHECK_NEAR(a, b, tol)                                                                   \
        do {                                                                                    \
                double na_ = (a), nb_ = (b), nt_ = (tol);                                       \
                if (!(fabs(na_ - nb_) <= nt_)) {                                                \
                        fprintf(stderr, "%s:%d: CHECK failed: %s ≈ %s (%.6g vs %.6g, tol %.3g)\n", \
                                __FILE__, __LINE__, #a, #b, na_, nb_, nt_);                     \
                        check_failed_count++;                                                   \
                }                                                                               \
        } while (0)

#define W 64
#define H 48
#define NPIX (W * H)
#define NMEAS 100       /* measured frames */
#define NSAMP 32        /* generator samples */
static const double UNIT = 1e-3;

/* The true law of a pixel. */
static double true_z(int i) {
        return 0.5 + 3.0 * (i % W) / W;         /* 0.5 .. 3.45 m along the columns */
}
static double true_sigma(int i) {
        double z = true_z(i);
        return 0.001 + 0.003 * z * z;           /* 1.8 .. 37 mm */
}
static double true_p(int i) {
        return 0.05 + 0.3 * (i / W) / H;        /* 0.05 .. 0.34 down the rows */
}

/* A generator: multipliers on σ and p, applied where z is in [zlo, zhi). */
typedef struct gen {
        double sigma_mul, p_mul, zlo, zhi;
} gen;

static double gen_sigma(const gen *g, int i) {
        double z = true_z(i);
        return true_sigma(i) * (z >= g->zlo && z < g->zhi ? g->sigma_mul : 1);
}
static double gen_p(const gen *g, int i) {
        double z = true_z(i), p = true_p(i) * (z >= g->zlo && z < g->zhi ? g->p_mul : 1);
        return p > 1 ? 1 : p;
}

static void draw_frame(const gen *g, rsd_rng *rng, uint16_t *out) {
        for (int i = 0; i < NPIX; i++) {
                if (rsd_rng_uniform(rng) < gen_p(g, i)) {
                        out[i] = 0;
                        continue;
                }
                double x = true_z(i) + gen_sigma(g, i) * rsd_rng_gauss(rng);
                long v = lrint(x / UNIT);
                out[i] = v <= 0 ? 0 : v > 65535 ? 65535 : (uint16_t)v;
        }
}

static const gen PERFECT = { 1, 1, 0, 100 };
static const gen WRONG = { 2, 0.5, 0, 100 };
static const gen LOCAL = { 4, 3, 1.5, 2.5 };   /* wrong only for 1.5 <= z < 2.5 m */

static uint16_t *measured;                     /* NMEAS frames of the true law */
static rsd_features feat;

static void explicit_pred(const gen *g, rsd_cmp_pred *pr) {
        CHECK_INT(rsd_cmp_pred_init(pr, W, H), 0);
        for (int i = 0; i < NPIX; i++) {
                pr->p[i] = (float)gen_p(g, i);
                pr->mean_m[i] = (float)true_z(i);
                pr->sigma_m[i] = (float)gen_sigma(g, i);
        }
}

/* Scores generator g: its explicit prediction (or none: estimated from samples) and M
 * sampled Z16 frames, against the measured frames. */
static void score(const gen *g, bool explicit_p, uint64_t seed, const rsd_cmp_params *par,
                  rsd_cmp_result *res) {
        rsd_cmp_samples s;
        CHECK_INT(rsd_cmp_samples_init(&s, W, H, NSAMP), 0);
        rsd_rng rng;
        rsd_rng_seed(&rng, seed);
        uint16_t *f = malloc(NPIX * sizeof(uint16_t));
        for (int j = 0; j < NSAMP; j++) {
                draw_frame(g, &rng, f);
                CHECK_INT(rsd_cmp_samples_add_z16(&s, f, UNIT), 0);
        }
        free(f);
        rsd_cmp_pred pr = { 0 };
        if (explicit_p)
                explicit_pred(g, &pr);
        else
                CHECK_INT(rsd_cmp_pred_from_samples(&s, UNIT, &pr), 0);
        CHECK_INT(rsd_cmp_samples_finish(&s, par), 0);
        rsd_cmp_acc a;
        CHECK_INT(rsd_cmp_acc_init(&a, &pr, &s, NULL, par), 0);
        for (int t = 0; t < NMEAS; t++)
                CHECK_INT(rsd_cmp_acc_add_z16(&a, measured + (size_t)t * NPIX, UNIT), 0);
        CHECK_INT(rsd_cmp_finish(&a, &feat, res), 0);
        rsd_cmp_acc_done(&a);
        rsd_cmp_pred_done(&pr);
        rsd_cmp_samples_done(&s);
}

static void print_scores(const char *name, const rsd_cmp_scores *s) {
        printf("%-10s crps %.5f (drop %.4f valid %.5f) ll %.4f (const %.4f) brier %.4f rel %.5f "
               "skill %.3f ece %.4f nll %.3f joint %.3f z %.3f±%.3f med|lnσ| %.3f\n",
               name, s->crps, s->crps_dropout_frames, s->crps_valid_frames, s->logloss,
               s->logloss_const, s->brier, s->brier_reliability, s->brier_skill, s->ece, s->nll,
               s->nll_joint, s->z_mean, s->z_std, s->median_abs_log_sigma_ratio);
}

static void test_hand(void) {
        /* 2 pixels × 4 frames: pixel 0 (p 0.2) drops in frame 0, pixel 1 (p 0.7) in 0..2. */
        rsd_cmp_pred pr;
        CHECK_INT(rsd_cmp_pred_init(&pr, 2, 1), 0);
        pr.p[0] = 0.2f;
        pr.p[1] = 0.7f;
        pr.mean_m[0] = pr.mean_m[1] = 1.0f;
        pr.sigma_m[0] = pr.sigma_m[1] = 0.01f;
        rsd_cmp_acc a;
        CHECK_INT(rsd_cmp_acc_init(&a, &pr, NULL, NULL, NULL), 0);
        uint16_t fr[4][2] = { { 0, 0 }, { 1000, 0 }, { 1010, 0 }, { 990, 1000 } };
        for (int t = 0; t < 4; t++)
                CHECK_INT(rsd_cmp_acc_add_z16(&a, fr[t], UNIT), 0);
        rsd_cmp_result r;
        CHECK_INT(rsd_cmp_finish(&a, NULL, &r), 0);
        double p0 = (double)0.2f, p1 = (double)0.7f;
        double ll = -(log(p0) + 3 * log(1 - p0) + 3 * log(p1) + log(1 - p1)) / 8;
        double br = ((1 - p0) * (1 - p0) + 3 * p0 * p0 + 3 * (1 - p1) * (1 - p1) + p1 * p1) / 8;
        double rel = (4 * (p0 - 0.25) * (p0 - 0.25) + 4 * (p1 - 0.75) * (p1 - 0.75)) / 8;
        printf("hand: logloss %.6f (closed %.6f) brier %.6f (closed %.6f) rel %.6f (closed %.6f)\n",
               r.all.logloss, ll, r.all.brier, br, r.all.brier_reliability, rel);
        CHECK_NEAR(r.all.logloss, ll, 1e-9);
        CHECK_NEAR(r.all.brier, br, 1e-9);
        CHECK_NEAR(r.all.brier_reliability, rel, 1e-9);
        CHECK_NEAR(r.all.frames, 8, 0);
        CHECK_NEAR(r.all.obs_dropout, 0.5, 1e-12);
        /* valid samples 1.000, 1.010, 0.990 (pixel 0), 1.000 (pixel 1) around μ 1, σ 0.01 */
        double se = sqrt(1e-4 + 1e-6 / 12);
        double zm = (0 + 1 + -1 + 0) * 0.01 / se / 4;
        CHECK_NEAR(r.all.z_mean, zm, 1e-6);
        double nll = 0;
        double xs[4] = { 1.0, 1.01, 0.99, 1.0 };
        for (int j = 0; j < 4; j++)
                nll += rsd_gauss_nll(xs[j], 1.0, 0.01, UNIT);
        CHECK_NEAR(r.all.nll, nll / 4, 1e-6);
        /* ECE: pixel 0 (obs .25 vs .2) and pixel 1 (obs .75 vs .7) in their p bins */
        CHECK_NEAR(r.all.ece, 0.05, 1e-6);
        int b0 = (int)(p0 * 10), b1 = (int)(p1 * 10);
        CHECK_NEAR(r.calib[b0].obs_rate, 0.25, 1e-12);
        CHECK_NEAR(r.calib[b1].pred_mean, p1, 1e-12);
        CHECK_NEAR(r.calib[b1].frames, 4, 0);
        CHECK(isnan(r.all.crps));
        rsd_cmp_result_free(&r);
        rsd_cmp_acc_done(&a);
        rsd_cmp_pred_done(&pr);
        /* discretized NLL → continuous when σ ≫ u */
        CHECK_NEAR(rsd_gauss_nll(1.003, 1.0, 0.05, 1e-4), rsd_gauss_nll(1.003, 1.0, 0.05, 0), 1e-4);
}

static void test_crps_closed_form(void) {
        rsd_rng rng;
        rsd_rng_seed(&rng, 7);
        enum { M = 4000 };
        static float x[M];
        double mu = 2.0, sg = 0.01;
        for (int j = 0; j < M; j++)
                x[j] = (float)(mu + sg * rsd_rng_gauss(&rng));
        double ys[] = { 2.0, 2.005, 1.98, 2.03, 1.9 };
        for (size_t q = 0; q < RSD_ARRAY_SIZE(ys); q++) {
                double e = rsd_crps_ensemble(x, M, ys[q]), c = rsd_crps_gaussian(mu, sg, ys[q]);
                printf("crps y=%.3f ensemble %.6f closed %.6f\n", ys[q], e, c);
                /* the estimator's SE is < σ/√M ≈ 1.6e-4 m; allow 4 SE */
                CHECK_NEAR(e, c, 4 * sg / sqrt(M));
        }
        /* closed form at the mean: σ(√2 − 1)/√π */
        CHECK_NEAR(rsd_crps_gaussian(0, 1, 0), (sqrt(2) - 1) / sqrt(M_PI), 1e-12);
        /* the acc's prefix-sum CRPS equals the direct one, with a dropout atom */
        rsd_cmp_samples s;
        CHECK_INT(rsd_cmp_samples_init(&s, 1, 1, 8), 0);
        float v[8] = { 2.0f, 0, 2.01f, 1.99f, 2.02f, 0, 1.98f, 2.0f };
        for (int j = 0; j < 8; j++)
                CHECK_INT(rsd_cmp_samples_add_m(&s, &v[j]), 0);
        CHECK_INT(rsd_cmp_samples_finish(&s, NULL), 0);
        rsd_cmp_acc a;
        CHECK_INT(rsd_cmp_acc_init(&a, NULL, &s, NULL, NULL), 0);
        CHECK_NEAR(a.pred.p[0], 0.25, 1e-7);
        float y[3] = { 2.005f, 0.0f, 1.9f };
        for (int t = 0; t < 3; t++)
                CHECK_INT(rsd_cmp_acc_add_m(&a, &y[t], 0), 0);
        rsd_cmp_result r;
        CHECK_INT(rsd_cmp_finish(&a, NULL, &r), 0);
        double direct = (rsd_crps_ensemble(v, 8, y[0]) + rsd_crps_ensemble(v, 8, 0) +
                         rsd_crps_ensemble(v, 8, y[2])) / 3;
        printf("crps acc %.6f direct %.6f (dropout frames %.4f)\n", r.all.crps, direct,
               r.all.crps_dropout_frames);
        CHECK_NEAR(r.all.crps, direct, 1e-6);
        CHECK_NEAR(r.all.crps_dropout_frames, rsd_crps_ensemble(v, 8, 0), 1e-6);
        rsd_cmp_result_free(&r);
        rsd_cmp_acc_done(&a);
        rsd_cmp_samples_done(&s);
}

/* excess.h: model differences are NLL differences; the chance corrections match their
 * expectation by simulation. */
static void test_excess_parts(void) {
        double d1 = rsd_excess_dropout(40, 7, 0.1) - rsd_excess_dropout(40, 7, 0.3);
        double nll1 = -(7 * log(0.1) + 33 * log(0.9)), nll2 = -(7 * log(0.3) + 33 * log(0.7));
        CHECK_NEAR(d1, nll1 - nll2, 1e-9);
        double v1 = 4e-6, v2 = 9e-6, m2 = 29 * 5e-6;
        double e1 = rsd_excess_noise(30, m2, v1, 1e-3), e2 = rsd_excess_noise(30, m2, v2, 1e-3);
        CHECK_NEAR(e1 - e2, 14.5 * log(v1 / v2) + m2 / (2 * v1) - m2 / (2 * v2), 1e-9);
        CHECK_NEAR(rsd_excess_dropout(40, 0, 1e-9), -rsd_excess_dropout_chance(40, 0), 1e-4); /* p clamped to 1e-6 */
        /* mean dropout excess of the true p over Binomial draws ≈ 0 */
        rsd_rng rng;
        rsd_rng_seed(&rng, 77);
        double sum = 0;
        const int reps = 20000, n = 40;
        for (int r = 0; r < reps; r++) {
                int k = 0;
                for (int j = 0; j < n; j++)
                        k += rsd_rng_uniform(&rng) < 0.2;
                sum += rsd_excess_dropout(n, k, 0.2);
        }
        printf("mean dropout excess of the true p = 0.2 over %d pixels of %d frames: %.4f nats\n", reps, n,
               sum / reps);
        CHECK_NEAR(sum / reps, 0, 0.05);
        CHECK_NEAR(rsd_excess_noise_chance(1001), 0.5, 0.01);
}

static void test_perfect_vs_wrong(void) {
        rsd_cmp_params par;
        rsd_cmp_params_init(&par);
        rsd_cmp_result rp, rw, rs;
        score(&PERFECT, true, 11, &par, &rp);
        score(&WRONG, true, 12, &par, &rw);
        score(&PERFECT, false, 13, &par, &rs);          /* no likelihood: from its samples */
        print_scores("perfect", &rp.all);
        print_scores("wrong", &rw.all);
        print_scores("perf/samp", &rs.all);
        CHECK(rp.all.crps < rw.all.crps);
        /* the headline excess (excess.h): ≈ 0 for the true law, clearly > 0 for the wrong one
         * (σ twice too large and dropout wrong), parts adding up */
        printf("excess: perfect %.5f (dropout %.5f noise %.5f static %.5f), wrong %.5f (%.5f %.5f %.5f)\n",
               rp.all.excess, rp.all.excess_dropout, rp.all.excess_noise, rp.all.excess_static, rw.all.excess,
               rw.all.excess_dropout, rw.all.excess_noise, rw.all.excess_static);
        CHECK_NEAR(rp.all.excess, 0, 0.01);
        CHECK_NEAR(rp.all.excess_static, 0, 0.02);
        CHECK(rw.all.excess > 0.05);
        CHECK(rw.all.excess_noise > 0.05 && rw.all.excess_dropout > 0);
        CHECK_NEAR(rw.all.excess, rw.all.excess_dropout + rw.all.excess_noise, 1e-12);
        CHECK(rp.all.logloss < rw.all.logloss);
        CHECK(rp.all.nll < rw.all.nll);
        CHECK(rp.all.brier < rw.all.brier);
        CHECK(rp.all.median_abs_log_sigma_ratio < 0.15);
        CHECK_NEAR(rw.all.median_abs_log_sigma_ratio, log(2), 0.1);
        CHECK_NEAR(rp.all.z_std, 1.0, 0.03);
        CHECK_NEAR(rp.all.z_mean, 0.0, 0.03);
        CHECK_NEAR(rw.all.z_std, 0.5, 0.03);
        CHECK(rp.all.ece < 0.01);
        CHECK(rw.all.ece > 0.07);
        CHECK(rp.all.logloss < rp.all.logloss_const);
        CHECK(rp.all.brier_skill > 0);
        CHECK_INT(rp.all.pixels, NPIX);
        CHECK_NEAR(rp.all.frames, (double)NPIX * NMEAS, 0);
        /* the sample-estimated prediction: same generator, noisier p̂ and σ̂ */
        CHECK(rs.all.crps < rw.all.crps);
        CHECK_NEAR(rs.all.z_std, 1.0, 0.08);
        /* p̂ from 32 samples is noisy, so binning by it regresses to the mean: some ECE */
        CHECK(rs.all.ece < 0.05);
        /* reliability table: frames add up */
        double fr = 0;
        for (int b = 0; b < rp.n_calib; b++) {
                fr += rp.calib[b].frames;
                if (rp.calib[b].frames > 0)
                        printf("  calib [%.2f,%.2f) pred %.4f obs %.4f frames %.0f | wrong pred %.4f obs %.4f\n",
                               rp.calib[b].lo, rp.calib[b].hi, rp.calib[b].pred_mean, rp.calib[b].obs_rate,
                               rp.calib[b].frames, rw.calib[b].pred_mean, rw.calib[b].obs_rate);
        }
        CHECK_NEAR(fr, rp.all.frames, 0);
        /* error maps: wrong under-predicts dropout (obs − pred > 0) and over-predicts σ */
        double de = 0, ls = 0;
        int nls = 0;
        for (int i = 0; i < NPIX; i++) {
                de += rw.dropout_err[i];
                if (isfinite(rw.log_sigma_ratio[i])) {
                        ls += rw.log_sigma_ratio[i];
                        nls++;
                }
        }
        printf("wrong: mean dropout err %.4f, mean ln σ ratio %.4f over %d px\n", de / NPIX, ls / nls, nls);
        CHECK(de / NPIX > 0.05);
        CHECK_NEAR(ls / nls, -log(2), 0.05);
        uint8_t *rgb = malloc(3 * NPIX);
        CHECK_INT(rsd_cmp_colorize(rw.log_sigma_ratio, NPIX, 1.0, rgb), 0);
        CHECK(rgb[2] > rgb[0]);                         /* over-predicted σ: blue */
        CHECK_INT(rsd_cmp_colorize(rw.dropout_err, NPIX, 0.2, rgb), 0);
        CHECK(rgb[3 * (NPIX - 1)] > rgb[3 * (NPIX - 1) + 2]);  /* under-predicted dropout: red */
        free(rgb);

        /* disparity space scores too, and the ordering holds */
        rsd_cmp_params pd = par;
        pd.space = RSD_CMP_SPACE_DISPARITY;
        pd.fB = 380.0 * 0.05;
        rsd_cmp_result dp, dw;
        score(&PERFECT, true, 11, &pd, &dp);
        score(&WRONG, true, 12, &pd, &dw);
        printf("disparity crps: perfect %.5f px, wrong %.5f px\n", dp.all.crps, dw.all.crps);
        CHECK(dp.all.crps < dw.all.crps);
        rsd_cmp_result_free(&dp);
        rsd_cmp_result_free(&dw);

        /* the same frames through rsd_stats_acc moments: dropout and z-scores identical */
        rsd_stats_acc st;
        CHECK_INT(rsd_stats_acc_init(&st, W, H, UNIT), 0);
        for (int t = 0; t < NMEAS; t++)
                CHECK_INT(rsd_stats_acc_add(&st, measured + (size_t)t * NPIX), 0);
        rsd_cmp_pred pr;
        explicit_pred(&PERFECT, &pr);
        rsd_cmp_acc a;
        CHECK_INT(rsd_cmp_acc_init(&a, &pr, NULL, NULL, &par), 0);
        CHECK_INT(rsd_cmp_acc_add_stats(&a, &st), 0);
        rsd_cmp_result rm;
        CHECK_INT(rsd_cmp_finish(&a, NULL, &rm), 0);
        printf("moments: ll %.6f (frames %.6f) z %.4f±%.4f (frames %.4f±%.4f) nll %.4f (frames %.4f)\n",
               rm.all.logloss, rp.all.logloss, rm.all.z_mean, rm.all.z_std, rp.all.z_mean,
               rp.all.z_std, rm.all.nll, rp.all.nll);
        CHECK_NEAR(rm.all.logloss, rp.all.logloss, 1e-9);
        CHECK_NEAR(rm.all.z_std, rp.all.z_std, 1e-5);
        CHECK_NEAR(rm.all.nll, rp.all.nll, 0.01);
        rsd_cmp_result_free(&rm);
        rsd_cmp_acc_done(&a);
        rsd_cmp_pred_done(&pr);
        rsd_stats_acc_done(&st);

        rsd_cmp_result_free(&rp);
        rsd_cmp_result_free(&rw);
        rsd_cmp_result_free(&rs);
}

static double range_sum(const rsd_cmp_table *t, double lo, double hi, int what) {
        double s = 0;
        for (int b = 0; b < t->n_bins; b++) {
                const rsd_cmp_bin *o = &t->bins[b];
                double c = 0.5 * (fmax(o->lo, -1e3) + fmin(o->hi, 1e3));
                if (c >= lo && c < hi)
                        s += what == 0 ? o->share : what == 1 ? o->share_dropout
                           : what == 2 ? o->share_noise : o->frames;
        }
        return s;
}

static void test_strata(void) {
        rsd_cmp_params par;
        rsd_cmp_params_init(&par);
        rsd_cmp_result rp, rl;
        score(&PERFECT, true, 21, &par, &rp);
        score(&LOCAL, true, 22, &par, &rl);
        print_scores("perfect", &rp.all);
        print_scores("local", &rl.all);
        for (int f = 0; f < rl.n_tables; f++) {
                const rsd_cmp_table *t = &rl.tables[f];
                int64_t px = t->undefined_pixels;
                double fr = t->undefined_frames, sh = t->undefined_share, shd = 0, shn = 0;
                for (int b = 0; b < t->n_bins; b++) {
                        px += t->bins[b].pixels;
                        fr += t->bins[b].frames;
                        sh += t->bins[b].share;
                        shd += t->bins[b].share_dropout;
                        shn += t->bins[b].share_noise;
                }
                CHECK_INT(px, NPIX);
                CHECK_NEAR(fr, (double)NPIX * NMEAS, 0);
                CHECK_NEAR(sh, 1.0, 1e-9);
                if (t->undefined_pixels == 0) {
                        CHECK_NEAR(shd, 1.0, 1e-9);
                        CHECK_NEAR(shn, 1.0, 1e-9);
                }
        }
        const rsd_cmp_table *tz = &rl.tables[RSD_FEAT_Z], *pz = &rp.tables[RSD_FEAT_Z];
        CHECK_STR(tz->name, "z");
        printf("z table (local model | perfect):\n");
        for (int b = 0; b < tz->n_bins; b++) {
                const rsd_cmp_bin *o = &tz->bins[b], *q = &pz->bins[b];
                if (!o->pixels)
                        continue;
                printf("  [%5.2f,%5.2f) n %6.0f drop obs %.3f pred %.3f σ obs %.2f pred %.2f mm "
                       "z %.2f±%.2f share %.3f drop %.3f noise %.3f | share %.3f noise %.3f\n",
                       fmax(o->lo, -99), fmin(o->hi, 99), o->frames, o->obs_dropout, o->pred_dropout,
                       o->obs_sigma_m * 1e3, o->pred_sigma_m * 1e3, o->z_mean, o->z_std, o->share,
                       o->share_dropout, o->share_noise, q->share, q->share_noise);
        }
        double frac = range_sum(tz, 1.5, 2.5, 3) / rl.all.frames;
        double sl = range_sum(tz, 1.5, 2.5, 0), sp = range_sum(pz, 1.5, 2.5, 0);
        double sd = range_sum(tz, 1.5, 2.5, 1), sn = range_sum(tz, 1.5, 2.5, 2);
        printf("1.5..2.5 m: %.3f of the frames; score share local %.3f perfect %.3f; "
               "dropout share %.3f; noise share %.3f\n", frac, sl, sp, sd, sn);
        CHECK(sl > sp + 0.15);
        CHECK(sd > frac + 0.12);
        CHECK(sn > 0.9);
        /* the bins outside are scored like the perfect model */
        const rsd_cmp_bin *b0 = &tz->bins[2];  /* 0.5..0.75 m */
        CHECK_NEAR(b0->z_std, 1.0, 0.05);
        CHECK_NEAR(b0->obs_dropout, b0->pred_dropout, 0.02);
        const rsd_cmp_bin *b7 = &tz->bins[7];  /* 1.75..2 m: σ ×4 */
        CHECK_NEAR(b7->z_std, 0.25, 0.03);
        rsd_cmp_result_free(&rp);
        rsd_cmp_result_free(&rl);
}

int main(void) {
        /* the measured frames and the features (z, column, row; the rest undefined) */
        measured = malloc((size_t)NMEAS * NPIX * sizeof(uint16_t));
        rsd_rng rng;
        rsd_rng_seed(&rng, 1);
        for (int t = 0; t < NMEAS; t++)
                draw_frame(&PERFECT, &rng, measured + (size_t)t * NPIX);
        feat.width = W;
        feat.height = H;
        feat.data = malloc((size_t)_RSD_FEAT_MAX * NPIX * sizeof(float));
        for (size_t i = 0; i < (size_t)_RSD_FEAT_MAX * NPIX; i++)
                feat.data[i] = NAN;
        for (int i = 0; i < NPIX; i++) {
                rsd_features_plane(&feat, RSD_FEAT_Z)[i] = (float)true_z(i);
                rsd_features_plane(&feat, RSD_FEAT_COLUMN)[i] = (float)(i % W);
                rsd_features_plane(&feat, RSD_FEAT_ROW)[i] = (float)(i / W);
                rsd_features_plane(&feat, RSD_FEAT_VISIBLE)[i] = 1.0f;
        }
        test_hand();
        test_crps_closed_form();
        test_excess_parts();
        test_perfect_vs_wrong();
        test_strata();
        free(feat.data);
        free(measured);
        return check_report("test_noise_compare") != 0;
}
