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
 *   - valid depth: Gaussian with mean μ = mean_z − z (the predicted bias, 2nd-order 1/d term
 *     included) and variance v = std_z² + u²/12 (u = depth_scale: Sheppard's correction for
 *     the Z16 rounding of the measurements), from the sufficient statistics:
 *       ½ n_v ln(2π v) + (M2 + n_v (r̄ − μ)²) / (2v).
 *     APPROXIMATION: edge_flying_pixels' mixture enters only through its mean and variance
 *     (mean_z, std_z of rsd_pixel_pred), not as a mixture density.
 *   - a pixel whose prediction has no valid component (p = 1, bias pushing the match out)
 *     contributes only the clamped Bernoulli term.
 *
 * OPTIMIZER. Bounded coordinate descent: each free parameter in turn is minimised by a
 * golden-section search over a local bracket (widened while the minimum sits on its edge), in
 * log space when the parameter's lower bound is > 0 (scales), linearly otherwise. Sweeps
 * repeat until no parameter moves by more than xtol of its (transformed) range, or max_sweeps.
 * No step is ever accepted that raises the NLL. Deterministic (no randomness, fixed order).
 *
 * CONFIDENCE INTERVALS. The Hessian of the total NLL (not per pixel-frame) at the optimum by
 * central differences in natural units, over the free parameters that are not at a bound;
 * the covariance is its inverse (marginal intervals, correlations accounted for). If it is
 * not positive definite, each parameter falls back to its own curvature (conditional
 * intervals, marginal = false). 95% CI = value ± 1.96·se, clipped to the bounds. A
 * parameter at a bound uses its own one-sided curvature. A non-positive curvature gives the
 * whole bound range (not identified by the data). Assumes independent pixels and frames, so
 * with spatially/temporally correlated real noise the intervals are too narrow.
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
} rsd_fit_pixel;

typedef struct rsd_fit_scene {
        char *id;
        rsd_noise_camera cam;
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
 * z plane at the nearer surface's first column u − edge_offset (NAN on the nearer side or
 * when there is none), texture from colour else IR texture, highlight from colour else IR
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
 * -EINVAL (no pixel-frames selected). */
int rsd_fit_nll_eval(const rsd_noise_model *m, const rsd_fit_data *d, const bool *use,
                     rsd_fit_nll *ret);

typedef struct rsd_fit_options {
        const bool *use_scene;  /* per scene of the data; NULL: all (pass !is_val for training) */
        const bool *fixed;      /* per model parameter; true: not fitted. NULL: all free */
        int max_sweeps;         /* 100 */
        double xtol;            /* 1e-5 of each parameter's transformed range */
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
        int evaluations;        /* NLL evaluations, CI included */
        bool converged;         /* xtol reached before max_sweeps */
        bool marginal;          /* CIs from the inverse Hessian (else per-parameter curvature) */
} rsd_fit_result;

void rsd_fit_result_done(rsd_fit_result *r);

/* Fits the model's parameters (starting from its current values) and leaves the optimum in
 * it. o may be NULL. -EINVAL (no data selected, bad options), -ENOMEM. */
int rsd_fit_model(rsd_noise_model *m, const rsd_fit_data *d, const rsd_fit_options *o,
                  rsd_fit_result *ret);

/* Held-out split by scene. is_val[i] for ids[0..n). Without an explicit list: scenes ranked
 * by a 64-bit hash of their id (FNV-1a + splitmix64 finaliser; ties by strcmp), the first
 * round(val_frac·n) are validation, at least 1 and at most n − 1 when n >= 2 (none when
 * n == 1); independent of the order of ids. val_frac <= 0 means 0.2. With val_ids
 * (n_val > 0): exactly those are validation. -EINVAL (NULL, duplicate id, explicit list
 * covering every scene), -ENOENT (an explicit id not among ids). */
int rsd_fit_split(const char *const *ids, int n, double val_frac, const char *const *val_ids,
                  int n_val, bool *is_val);

#ifdef __cplusplus
}
#endif
