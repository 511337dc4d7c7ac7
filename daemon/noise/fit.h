/* Maximum-likelihood fitting of a noise model (effects.h) to measured per-pixel statistics
 * (stats.h), with confidence intervals and a held-out split by scene. See
 * /work/shared/design/effects.md §4 (metrics) and §6 (acceptance).
 *
 * DATA. Per pixel: its features (f.z is the proxy-GT depth) and the sufficient statistics of
 * its frames: n frames, k dropouts, and over the n − k valid samples the mean residual
 * (raw − GT, metres) and the sum of squared deviations from that mean. A scene also carries
 * its camera. rsd_fit_data_add_stats() builds a scene from rsd_features + rsd_stats.
 *
 * LIKELIHOOD (negative log, summed over pixels; reported per pixel-frame, i.e. / Σ n):
 *   - dropout: Bernoulli, −[k ln p + (n − k) ln(1 − p)], p clamped to [1e-6, 1 − 1e-6];
 *   - valid depth, TEMPORAL CHANNEL ONLY, split by a band. A scene measured with a band
 *     (rsd_fit_scene.band_px > 0, RSD_FIT_BAND_PX: the daemon's statistics count, per pixel,
 *     the valid samples whose disparity is more than band_px from the ground truth's as
 *     outliers, and keep the moments of the others) is scored as a two-part law:
 *       outliers: Bernoulli over the n_v valid samples, −[n_out ln q + (n_v − n_out) ln(1 − q)],
 *         q = P(a valid return falls outside the band) (rsd_pixel_pred_band(): the mixture's
 *         flips to the other surface and in-between values beyond the band, the Gaussian's
 *         tails), clamped as p;
 *       inliers: the n_in − 1 deviations of the inliers from their own mean are Gaussian with
 *         variance v = v_in + u²/12 (v_in: the main component truncated to the band, plus the
 *         mixture's part inside it; u = depth_scale, Sheppard's correction for the Z16
 *         rounding of the measurements):  ½ (n_in − 1) ln(2π v) + M2_in / (2v).
 *     This is the mixture's own shape, not its moments: a pixel that flips to a surface 1 m
 *     away in 5% of its frames has a tight inlier spread and a few outliers, where a Gaussian
 *     with the mixture's variance would predict a wide spread in every frame. Without a band
 *     (band_px 0: hand-made data) the n_v − 1 deviations of all valid samples are Gaussian
 *     with the moment-matched variance std_z² + u²/12:  ½ (n_v − 1) ln(2π v) + M2 / (2v).
 *     The static channel, the pixel mean against the GT (r̄ − μ), is not scored: a median
 *     proxy GT absorbs static errors, and where it is filled or smoothed (holes, edge ramps)
 *     the offset is the GT's error, not the camera's noise; scoring it let a few such pixels
 *     inflate σ everywhere and made effects that add variance at steep GT normals explain
 *     dropout regions (effects.md §5.1: report temporal and static channels apart). So the
 *     bias effects (subpixel_ripple, calibration_warp) are not identified by a fit; compare.h
 *     still scores the full distribution, static offsets included.
 *   - a pixel whose prediction has no valid component (p = 1, bias pushing the match out)
 *     contributes only the clamped Bernoulli term.
 *
 * OPTIMIZER. Sweeps of two phases, in transformed coordinates t (log space when the
 * parameter's lower bound is > 0 (scales), linear otherwise):
 *   1. Fisher scoring with Levenberg–Marquardt damping: per pixel, forward differences
 *      (1e-6 of each transformed range) of the predicted (p, q, v) give the gradient g of the
 *      NLL and its expected information F = Σ Jᵀ diag(n/(p(1−p)), n_v/(q(1−q)), (n_in − 1)/(2v²)) J
 *      (of (p, q, v); without a band, (p, v)). The
 *      damped step (F + λ·diag F) δ = −g is projected onto the bounds; the minimum of the
 *      parabola through f(0), g·δ and f(δ) corrects its length where F misjudges the
 *      curvature (a misspecified model). Iterates until a step moves no parameter by more
 *      than xtol of its range or gains less than 1e-9 nats per pixel-frame. Left out of it:
 *      parameters whose step crosses a per-pixel threshold (invalid_band's margin: p jumps by
 *      > 0.02; not differentiated again in that fit), that carry no information at the
 *      current point (a std entering squared at 0), and those at a bound pushing outwards.
 *   2. A coordinate pass over every free parameter, each on a local bracket: those with a
 *      usable derivative are probed at ±10·xtol and searched (golden section, widened while the
 *      minimum sits on the bracket's edge) only if a probe is lower; the others are probed at
 *      ±½ and ±1 bracket half-widths (0.1 of the range at first) and searched likewise.
 *   Sweeps repeat until the coordinate pass moves no parameter by more than 10·xtol of its
 *   range, or a sweep gains less than 1e-10 nats per pixel-frame (a direction the data do not
 *   determine), or max_sweeps. No step is accepted that does not lower the NLL by more than
 *   its rounding noise (1e-11 of |NLL| + Σn). Deterministic (no randomness, fixed order); see
 *   EVALUATION for threads.
 *
 * EVALUATION. The pixels of the selected scenes are cut into fixed blocks of 4096; each pass
 * computes one partial sum per block on a small thread pool (rsd_fit_options.threads, by
 * default the online CPUs, at most 8) and adds the partials in block order, so results are
 * bit-identical for any thread count. A coordinate search caches per pixel the composed
 * output of the effects it does not vary and re-runs only the varied effect (for a
 * dropout-only effect, only the Bernoulli term). The derivatives re-run only the perturbed
 * effect on the others' composed output. Both rely on the composition rule of effects.h
 * (effects only add to or, for the grid and the mixture, as the single writer set the
 * accumulators; they never read them). The cached and the full evaluation differ only by
 * floating-point summation order.
 *
 * CONFIDENCE INTERVALS. From the expected information F above (t units, converted to natural
 * units with dx/dt), over the free parameters that are not at a bound and have a usable
 * derivative; the covariance is its inverse (marginal intervals, correlations accounted for).
 * If it is not positive definite, each such parameter falls back to its own information
 * (conditional intervals, marginal = false). The other free parameters (at a bound, or
 * threshold-like) use the NLL's own curvature along them by differences of 1e-3 of the value
 * (one-sided at a bound). 95% CI = value ± 1.96·se, clipped to the bounds. A non-positive
 * curvature gives the whole bound range (not identified by the data). Assumes independent
 * pixels and frames, so with spatially/temporally correlated real noise the intervals are too
 * narrow.
 *
 * Functions return 0 or a negative errno. */
#pragma once
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "daemon/noise/effects.h"
#include "daemon/noise/features.h"
#include "daemon/noise/stats.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef struct rsd_fit_pixel {
        rsd_pixel_features f;   /* f.z = proxy-GT depth, m (> 0) */
        int32_t n;              /* frames */
        int32_t k;              /* dropouts, 0..n */
        double mean_r;          /* mean residual (raw − GT) of the n − k valid samples, m */
        double m2;              /* Σ (raw − mean)² over the valid samples, m² */
        /* With the scene's band (band_px > 0, LIKELIHOOD): */
        int32_t n_out;          /* valid samples outside the band, 0..n − k */
        double m2_in;           /* Σ (raw − mean of the inliers)² over the inliers, m² */
} rsd_fit_pixel;

typedef struct rsd_fit_scene {
        char *id;
        rsd_noise_camera cam;
        double band_px;         /* the statistics' band (stats.h), px; 0: not split */
        rsd_fit_pixel *px;
        size_t n_px;
} rsd_fit_scene;

/* Zero-initialise ({0}) for an empty set; free with rsd_fit_data_done(). */
typedef struct rsd_fit_data {
        rsd_fit_scene *scenes;
        int n_scenes;
} rsd_fit_data;

void rsd_fit_data_done(rsd_fit_data *d);

/* Copies px[0..n) as a new scene. -EINVAL (NULL id, bad camera, a pixel with z <= 0,
 * k > n, n < 0), -EEXIST (id already there), -ENOMEM. */
int rsd_fit_data_add_scene(rsd_fit_data *d, const char *scene_id, const rsd_noise_camera *cam,
                           const rsd_fit_pixel *px, size_t n);

typedef struct rsd_fit_subsample {
        size_t max_pixels;      /* 200000 by default; 0 = all */
        uint64_t seed;          /* 0 by default */
} rsd_fit_subsample;

void rsd_fit_subsample_init(rsd_fit_subsample *s);

/* The feature planes of pixel i as the effects' per-pixel struct: angles deg → rad (NaN → 0,
 * fronto-parallel), RSD_FEATURE_FAR/NaN edge distances → INFINITY, near_edge_z read from the
 * z plane at the nearer surface's first column u_e = u − edge_offset (NAN on the nearer side or
 * when there is none), far_edge_z on the nearer side from the column across the jump next to
 * u_e (the farther of u_e ± 1 away from the pixel), texture from colour else IR texture, highlight from colour else IR
 * saturation, missing photometry → the neutral values of rsd_pixel_features_init(), ir NaN
 * when not recorded, gt_measured = (gt_class == 1). */
void rsd_fit_features_from_planes(const rsd_features *feat, size_t i, rsd_pixel_features *out);

/* A scene from its features and measured statistics: every pixel with a GT depth (> 0,
 * finite), frames, and a defined mean offset where it has valid samples; then a seeded
 * uniformly random subset of exactly min(count, max_pixels) of them, kept in raster order
 * (selection sampling, deterministic for the seed). sub may be NULL (defaults).
 * -EINVAL (sizes differ, bad camera, no frames), -EEXIST, -ENOMEM. */
int rsd_fit_data_add_stats(rsd_fit_data *d, const char *scene_id, const rsd_noise_camera *cam,
                           const rsd_features *feat, const rsd_stats *st,
                           const rsd_fit_subsample *sub);

typedef struct rsd_fit_nll {
        double total;           /* NLL, nats, summed over pixels */
        double dropout;         /* its Bernoulli part */
        double depth;           /* its Gaussian part */
        double n_pixel_frames;  /* Σ n */
        double n_valid;         /* Σ (n − k) */
        size_t n_pixels;
        double per_frame;       /* total / n_pixel_frames */
} rsd_fit_nll;

/* NLL of the model's current parameters on the scenes with use[s] true (use NULL: all).
 * -EINVAL (no pixel-frames selected). Threaded as rsd_fit_model() (online CPUs, at most 8). */
int rsd_fit_nll_eval(const rsd_noise_model *m, const rsd_fit_data *d, const bool *use,
                     rsd_fit_nll *ret);

/* One pixel's two NLL terms (nats, summed over its frames) under a prediction, exactly as
 * rsd_fit_nll_eval() adds them up, for a pixel of scene sc. For per-pixel comparisons of
 * models (diagnose.h). */
void rsd_fit_pixel_nll(const rsd_pixel_pred *pr, const rsd_fit_pixel *x, const rsd_fit_scene *sc,
                       double *dropout, double *depth);

/* What the likelihood sees of one pixel under a prediction: its terms and the quantities of
 * the valid-depth term: outlier probability q (NAN without a band or a valid component), the
 * variance v it scores (inliers' with a band; NAN without a valid component), and the data it
 * scores them on (n_in samples with sum of squared deviations m2, n_out outliers). */
typedef struct rsd_fit_terms {
        double dropout, depth;  /* nats, as rsd_fit_pixel_nll() */
        double p, q, v, mu;
        int n_in, n_out;
        double m2;
} rsd_fit_terms;
int rsd_fit_pixel_terms(const rsd_pixel_pred *pr, const rsd_fit_pixel *x, const rsd_fit_scene *sc,
                        rsd_fit_terms *t);

/* The band of the statistics the daemon measures (rsd_stats_acc_set_reference): ±1 px of
 * disparity around the ground truth's. A stereo match more than a pixel off is a different
 * match (the benchmarks' "bad-1"), 5–12 σ of the D4xx's subpixel noise. */
#define RSD_FIT_BAND_PX 1.0

typedef struct rsd_fit_options {
        const bool *use_scene;  /* per scene of the data; NULL: all (pass !is_val for training) */
        const bool *fixed;      /* per model parameter; true: not fitted. NULL: all free */
        int max_sweeps;         /* 100 */
        double xtol;            /* 1e-5 of each parameter's transformed range */
        int threads;            /* 0: online CPUs, at most 8; 1: none besides the caller */
} rsd_fit_options;

void rsd_fit_options_init(rsd_fit_options *o);

typedef struct rsd_fit_param {
        char name[80];          /* "<effect_id>.<param>" */
        double start;           /* value before the fit */
        double value;
        double ci_lo, ci_hi;    /* 95%, clipped to [lo, hi] */
        double se;              /* standard error (NAN when not identified or fixed) */
        double lo, hi;          /* bounds */
        bool at_bound;
        bool fixed;
} rsd_fit_param;

typedef struct rsd_fit_result {
        int n_params;
        rsd_fit_param *params;  /* in model order */
        rsd_fit_nll start;      /* at the starting parameters */
        rsd_fit_nll best;       /* at the optimum */
        int iterations;         /* sweeps */
        int evaluations;        /* passes over the pixels (NLL, cached NLL, derivatives), CI
                                 * included */
        bool converged;         /* the OPTIMIZER's criteria met before max_sweeps */
        bool marginal;          /* CIs from the inverse information (else per-parameter) */
} rsd_fit_result;

void rsd_fit_result_done(rsd_fit_result *r);

/* Fits the model's parameters (starting from its current values) and leaves the optimum in
 * it. o may be NULL. -EINVAL (no data selected, bad options), -ENOMEM. */
int rsd_fit_model(rsd_noise_model *m, const rsd_fit_data *d, const rsd_fit_options *o,
                  rsd_fit_result *ret);

/* Held-out split by scene. is_val[i] for ids[0..n). Without an explicit list: scenes ranked
 * by a 64-bit hash of their id (FNV-1a + splitmix64 finaliser; ties by strcmp), the first
 * round(val_frac·n) are validation, at least 2 when n >= 3 (1 when n == 2) and at most n − 1
 * (none when n == 1); independent of the order of ids. val_frac <= 0 means 0.5: the diagnosis
 * resamples whole held-out scenes (diagnose.h), so the default split holds several. With val_ids
 * (n_val > 0): exactly those are validation. -EINVAL (NULL, duplicate id, explicit list
 * covering every scene), -ENOENT (an explicit id not among ids). */
int rsd_fit_split(const char *const *ids, int n, double val_frac, const char *const *val_ids,
                  int n_val, bool *is_val);

#ifdef __cplusplus
}
#endif
