/* Held-out scores of a depth-noise generator against measured frames (effects.md §4, §6.1).
 *
 * Any generator is scored the same way: the physical model (explicit per-pixel prediction),
 * a learned VAE or a naive baseline (sampled frames only). Three inputs, all per pixel on the
 * depth grid (width·height, row-major):
 *   - rsd_cmp_pred: the predicted dropout probability p, mean valid depth μ and depth std σ.
 *     For a generator without a likelihood, rsd_cmp_pred_from_samples() estimates them from
 *     its samples (effects.md §4 "alternative for the CVAE").
 *   - rsd_cmp_samples: M sampled frames from the generator (Z16 or float metres), for the
 *     CRPS. Memory: 12·M bytes per pixel after rsd_cmp_samples_finish().
 *   - the measured frames, streamed one at a time into rsd_cmp_acc (raw Z16 + the frames'
 *     depth unit), or their moments from an rsd_stats_acc (then no CRPS: it needs the values).
 *
 * Scores (rsd_cmp_scores), all means over the scored pixel-frames unless noted:
 *   - dropout: log-loss −[k ln p + (n−k) ln(1−p)]/Σn with p clipped to [p_clip, 1−p_clip];
 *     Brier Σ[k(1−p)² + (n−k)p²]/Σn and its reducible part Σn(p − k/n)²/Σn; Brier skill
 *     against a constant rate; expected calibration error over equal-width bins of p,
 *     ECE = Σ_b (n_b/n)|ō_b − p̄_b|, with its reliability table.
 *   - depth noise over valid measured samples x (per valid sample): the discretized Gaussian
 *     NLL −ln[(Φ((x+u/2−μ)/σ) − Φ((x−u/2−μ)/σ))/u] with u the frames' depth unit (a density
 *     in 1/m, so it equals the continuous NLL when σ ≫ u; continuous when u = 0 or when fed
 *     from moments); z-scores (x − μ)/σ_e with σ_e² = σ² + u²/12 (the measured values are
 *     rounded to u, the prediction is a continuous law); median over pixels with at least
 *     min_valid valid samples of |ln(σ_e/σ̂)|, σ̂ the measured sample std.
 *   - excess (the held-out score, daemon/noise/excess.h): the fit's likelihood over what the
 *     data allow, nats per pixel-frame, with its dropout and noise parts and the static
 *     offset apart; with rsd_cmp_acc_set_reference() and a prediction's q/v_in, the valid
 *     depth is split by the band as in fit.h, so it is the fit's and the diagnosis's quantity.
 *   - crps: the CRPS of the per-pixel forecast with dropout as a point mass. DROPOUT ATOM:
 *     an invalid return is the value 0, as in Z16 (depth space, metres) — the forecast is
 *     pδ₀ + (1−p)G. Alternatively (space = DISPARITY) values are mapped to d = fB/z px and
 *     invalid to d = 0, which weights near pixels instead of far ones. Computed from the
 *     generator's samples X_1..X_M against each measured value y:
 *         CRPS = (1/M)Σ_j|X_j − y| − 1/(2M(M−1)) Σ_j Σ_k |X_j − X_k|,
 *     the "fair" (unbiased) ensemble form; the 1/(2M²) form of effects.md §4 is biased up by
 *     E|X−X'|/(2M). O(log M) per measured value after sorting. Lower is better.
 *
 * Stratified tables (rsd_cmp_finish with features): one per feature of features.h, bins from
 * rsd_feature_info() (n_bins equal-width over [lo, hi] with open end bins; categorical: one
 * bin per integer level); NaN feature values are counted apart (undefined_*). Per bin:
 * observed vs predicted dropout and σ, z-scores, and the bin's share of the total loss.
 *
 * Error maps (observed − predicted, so > 0 = under-predicted = red, < 0 = over-predicted =
 * blue in rsd_cmp_colorize): dropout k/n − p; noise ln(σ̂/σ_e).
 *
 * Pure C, no global state; functions return 0 or a negative errno. */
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

typedef enum rsd_cmp_space {
        RSD_CMP_SPACE_DEPTH = 0,        /* metres, dropout = 0 m */
        RSD_CMP_SPACE_DISPARITY = 1,    /* px d = fB/z, dropout = 0 px */
} rsd_cmp_space;

typedef struct rsd_cmp_params {
        rsd_cmp_space space;            /* of the CRPS; DEPTH */
        double fB;                      /* f_x·B, px·m; required for DISPARITY */
        int calib_bins;                 /* 10 (2..100) */
        int min_valid;                  /* 20: valid samples for a pixel's σ̂ (effects.md §5.6) */
        double p_clip;                  /* 1e-4 */
        double sigma_floor_m;           /* 1e-6: predicted σ below this is raised to it */
} rsd_cmp_params;

void rsd_cmp_params_init(rsd_cmp_params *p);
int rsd_cmp_params_check(const rsd_cmp_params *p);     /* -EINVAL */

/* ---- closed forms and single-pixel helpers ---- */

/* CRPS of N(mu, sigma²) at y: σ[z(2Φ(z)−1) + 2φ(z) − 1/√π], z = (y−mu)/σ. */
double rsd_crps_gaussian(double mu, double sigma, double y);
/* Fair CRPS of an ensemble x[0..m-1] (any order, m >= 1; m = 1 has no spread term) at y. */
double rsd_crps_ensemble(const float *x, int m, double y);
/* Discretized Gaussian NLL of x (bin width u > 0; u <= 0: continuous density). */
double rsd_gauss_nll(double x, double mu, double sigma, double u);

/* ---- explicit prediction ---- */
typedef struct rsd_cmp_pred {
        int width, height;
        float *p;               /* dropout probability; NaN: pixel not predicted (skipped) */
        float *mean_m;          /* mean valid depth μ; NaN: no depth-noise prediction */
        float *sigma_m;         /* depth std σ of valid returns; NaN as mean_m */
        /* The band split of fit.h (with rsd_cmp_acc_set_reference): the probability that a
         * valid return falls outside the band, and the variance (m²) of those inside it. NaN:
         * not predicted, the score uses σ for all valid returns. */
        float *q, *v_in;
} rsd_cmp_pred;

/* All NaN. -EINVAL, -ENOMEM. */
int rsd_cmp_pred_init(rsd_cmp_pred *pr, int width, int height);
void rsd_cmp_pred_done(rsd_cmp_pred *pr);
/* From the physical model's per-pixel prediction: p, mean_z, std_z (mixture included, i.e.
 * a moment-matched Gaussian). -EINVAL on a bad index. */
int rsd_cmp_pred_set_pixel(rsd_cmp_pred *pr, size_t i, const rsd_pixel_pred *pp);
/* The band split of pixel i (rsd_pixel_pred_band()). -EINVAL. */
int rsd_cmp_pred_set_band(rsd_cmp_pred *pr, size_t i, double q, double v_in);

/* ---- generator samples ---- */
typedef struct rsd_cmp_samples {
        int width, height;
        int cap, m;             /* capacity and number of sampled frames added */
        float *v;               /* v[i·cap + j]: sample j of pixel i, metres (0 = dropout);
                                 * after finish: score space, sorted ascending */
        double *cum;            /* after finish: cum[i·(m+1) + c] = Σ_{j<c} v (sorted) */
        double *half_spread;    /* after finish: per pixel ½E|X − X'| (fair) */
        bool finished;
        rsd_cmp_space space;
        double fB;
} rsd_cmp_samples;

/* max_frames >= 1 sampled frames per pixel. -EINVAL, -ENOMEM. */
int rsd_cmp_samples_init(rsd_cmp_samples *s, int width, int height, int max_frames);
void rsd_cmp_samples_done(rsd_cmp_samples *s);
/* One sampled frame: Z16 (0 = dropout) with its depth unit, or metres (<= 0 or NaN =
 * dropout). -ENOSPC when full, -EBUSY after finish, -EINVAL. */
int rsd_cmp_samples_add_z16(rsd_cmp_samples *s, const uint16_t *z16, double depth_scale);
int rsd_cmp_samples_add_m(rsd_cmp_samples *s, const float *depth_m);
/* Converts to the score space of p, sorts, builds prefix sums. Needs m >= 1 (-EINVAL). */
int rsd_cmp_samples_finish(rsd_cmp_samples *s, const rsd_cmp_params *p);
/* Prediction estimated from the samples (before or after finish): p = share of dropouts,
 * μ and σ = mean and std (n−1) of the valid samples, with Sheppard's correction
 * σ² − quant_m²/12 when the samples were rounded to quant_m (0 for float samples); σ NaN with
 * fewer than 2 valid samples. Initialises ret (free with rsd_cmp_pred_done). */
int rsd_cmp_pred_from_samples(const rsd_cmp_samples *s, double quant_m, rsd_cmp_pred *ret);
/* The band split estimated from the samples, against ref_m (the GT, metres) with the band
 * ±band_px in disparity fB/z: q = (outliers + ½)/(valid + 1) (so a few samples never predict
 * "impossible"), v_in the inliers' variance (n − 1, Sheppard-corrected for quant_m; σ² when
 * fewer than 2). Pixels without GT or valid samples are left NaN. -EINVAL. */
int rsd_cmp_pred_band_from_samples(const rsd_cmp_samples *s, const float *ref_m, double fB, double band_px,
                                   double quant_m, rsd_cmp_pred *pr);

/* ---- accumulation over measured frames ---- */
typedef struct rsd_cmp_acc {
        int width, height;
        rsd_cmp_params params;
        rsd_cmp_pred pred;              /* own copy */
        const rsd_cmp_samples *samples; /* borrowed, finished; NULL: no CRPS */
        uint8_t *scored;                /* pixel is scored (mask and p finite) */
        double quant_m;                 /* largest depth unit of the added frames */
        /* per pixel */
        double *n, *k;                  /* frames, dropouts */
        double *nv, *mean, *m2;         /* valid samples: count, Welford mean and M2 (metres) */
        double *nll;                    /* Σ NLL over valid samples */
        double *crps, *crps_n;          /* Σ CRPS over measured frames, frame count */
        double *crps_drop, *crps_dn;    /* part of crps from measured-dropout frames, count */
        rsd_band_acc band;              /* rsd_cmp_acc_set_reference; ref_disp NULL: none */
} rsd_cmp_acc;

/* pred (copied) or samples must be given; pred NULL: estimated from the samples
 * (rsd_cmp_pred_from_samples with quant 0 — pass an explicit pred for Sheppard's
 * correction). samples (borrowed, must outlive acc, finished with the same params) enable the
 * CRPS. mask (nonzero = score the pixel) may be NULL; pixels with p NaN are never scored.
 * p may be NULL (defaults). -EINVAL, -ENOMEM. */
int rsd_cmp_acc_init(rsd_cmp_acc *a, const rsd_cmp_pred *pred, const rsd_cmp_samples *samples,
                     const uint8_t *mask, const rsd_cmp_params *p);
void rsd_cmp_acc_done(rsd_cmp_acc *a);
/* Splits the measured valid samples from now on by the band (as stats.h
 * rsd_stats_acc_set_reference), so that the score's noise part is the fit's (excess.h) for
 * pixels whose prediction has q and v_in. Before the first frame. -EINVAL, -ENOMEM. */
int rsd_cmp_acc_set_reference(rsd_cmp_acc *a, const float *ref_m, double fB, double band_px);
/* One measured frame: raw Z16 (0 = dropout) and its depth unit. */
int rsd_cmp_acc_add_z16(rsd_cmp_acc *a, const uint16_t *z16, double depth_scale);
/* One measured frame in metres (<= 0 or NaN = dropout); quant_m its rounding step or 0. */
int rsd_cmp_acc_add_m(rsd_cmp_acc *a, const float *depth_m, double quant_m);
/* Measured frames as moments (stats.h): dropout and depth-noise scores with the continuous
 * NLL; adds nothing to the CRPS. Sizes must match (-EINVAL). */
int rsd_cmp_acc_add_stats(rsd_cmp_acc *a, const rsd_stats_acc *st);

/* ---- results ---- */
typedef struct rsd_cmp_scores {
        int64_t pixels;                 /* scored pixels with >= 1 frame */
        double frames;                  /* pixel-frames */
        double valid;                   /* valid samples with a depth prediction */
        double obs_dropout, pred_dropout;       /* frame-weighted means */
        double logloss;                 /* nats per pixel-frame */
        double logloss_const;           /* a constant p = obs_dropout (random_dropout) */
        double brier, brier_reliability, brier_skill;   /* skill vs the constant rate */
        double ece;
        double nll;                     /* per valid sample (NaN when none) */
        double nll_joint;               /* (Σ dropout log-loss + Σ NLL) per pixel-frame */
        double z_mean, z_std;
        double median_abs_log_sigma_ratio;
        int64_t sigma_pixels;           /* pixels with >= min_valid valid samples */
        /* The held-out score: the excess of excess.h, nats per pixel-frame, and its parts;
         * excess = excess_dropout + excess_noise. excess_static is reported apart. */
        double excess, excess_dropout, excess_noise, excess_static;
        double crps;                    /* mean CRPS per pixel-frame (NaN: no samples) */
        double crps_dropout_frames;     /* mean CRPS over measured-dropout frames */
        double crps_valid_frames;       /* ... and over valid frames */
        double crps_frames;             /* pixel-frames in the CRPS */
} rsd_cmp_scores;

typedef struct rsd_cmp_calib_bin {
        double lo, hi;                  /* predicted-p range */
        double pred_mean, obs_rate;     /* frame-weighted; NaN when empty */
        double frames;
        int64_t pixels;
} rsd_cmp_calib_bin;

typedef struct rsd_cmp_bin {
        double lo, hi;                  /* feature range (end bins are open) */
        int64_t pixels;
        double frames, valid;
        double obs_dropout, pred_dropout;       /* frame-weighted */
        double obs_sigma_m;             /* pooled within-pixel std √(ΣM2/Σ(n_v−1)) */
        double pred_sigma_m;            /* √(Σ n_v σ_e² / Σ n_v) */
        double z_mean, z_std;
        double log_sigma_ratio;         /* mean ln(σ̂/σ_e) over pixels with >= min_valid */
        double logloss, nll, crps;      /* means: per frame, per valid sample, per CRPS frame */
        double excess;                  /* the score's excess (excess.h) per pixel-frame */
        /* The bin's share of the totals; each sums to 1 over a table's bins (plus the
         * undefined share). share: of Σ CRPS when samples were given, else of
         * (Σ log-loss + Σ NLL excess), both in nats. share_noise uses the NLL excess over each pixel's own Gaussian fit
         * (≥ 0 up to discretization), because the NLL itself has no fixed sign. */
        double share, share_dropout, share_noise;
} rsd_cmp_bin;

typedef struct rsd_cmp_table {
        rsd_feature_id feature;
        const char *name, *unit;
        bool categorical;
        int n_bins;
        rsd_cmp_bin *bins;
        int64_t undefined_pixels;       /* feature NaN */
        double undefined_frames, undefined_share;
} rsd_cmp_table;

typedef struct rsd_cmp_result {
        int width, height;
        rsd_cmp_scores all;
        int n_calib;
        rsd_cmp_calib_bin *calib;
        int n_tables;                   /* _RSD_FEAT_MAX with features, else 0 */
        rsd_cmp_table *tables;          /* indexed by rsd_feature_id */
        /* planes of width·height; NaN where not scored / undefined */
        float *obs_dropout, *pred_dropout;
        float *dropout_err;             /* k/n − p */
        float *log_sigma_ratio;         /* ln(σ̂/σ_e), pixels with >= min_valid */
        float *crps;                    /* mean CRPS of the pixel */
} rsd_cmp_result;

/* feat (may be NULL: no tables) must match the size. Does not change a. -EINVAL, -ENOMEM.
 * Free with rsd_cmp_result_free(). */
int rsd_cmp_finish(const rsd_cmp_acc *a, const rsd_features *feat, rsd_cmp_result *ret);
void rsd_cmp_result_free(rsd_cmp_result *r);

/* Diverging colour map for an error plane: v/scale clamped to [−1, 1], −1 blue
 * (over-predicted), 0 near-white, +1 red (under-predicted); NaN mid grey. rgb: 3·n bytes
 * (packed RGB8, R first), ready for rsd_png_encode_rgb8() (daemon/image/image.h).
 * -EINVAL on scale <= 0. */
int rsd_cmp_colorize(const float *v, size_t n, double scale, uint8_t *rgb);

#ifdef __cplusplus
}
#endif
