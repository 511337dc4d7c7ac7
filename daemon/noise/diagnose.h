/* Finding a missing effect (/work/shared/design/effects.md §6): which library effect, added to
 * a fitted base model, lowers the held-out NLL the most, whether that gain is real, what the
 * data show along the feature it reads, and where the chosen model still fails.
 *
 * PROCEDURE (rsd_diagnose). Data: an rsd_fit_data (fit.h) and a split of its scenes into
 * training and validation (is_val). The base model is taken as already fitted on the training
 * scenes. For every candidate effect not in the base model:
 *   1. model = the base effects (in order) + the candidate appended; base parameters copied by
 *      name, the candidate's at its camera defaults;
 *   2. fitted on the training scenes from there (rsd_fit_model, all parameters free unless
 *      options.fit.fixed says otherwise);
 *   3. scored on the validation pixels: per pixel the joint NLL of rsd_fit_nll_eval()
 *      (Bernoulli dropout + Gaussian depth, rsd_fit_pixel_nll()).
 * gain = [NLL(base) − NLL(candidate)] / Σn over the validation pixels: nats per pixel-frame,
 * > 0 when the candidate predicts held-out data better.
 *
 * SIGNIFICANCE. The per-pixel NLL differences are summed in blocks of one scene × a tile×tile
 * px square (from the pixels' u, v); the blocks are resampled with replacement n_boot times
 * (seeded xoshiro, the same draws for every candidate) and the gain recomputed as
 * Σ block differences / Σ block frames. gain_se is the standard deviation of those gains,
 * gain_lo95 their 2.5% quantile (linear interpolation): the lower end of a two-sided 95%
 * percentile interval, which accounts for spatial and scene-to-scene variability as far as the
 * validation scenes show it (with one or two validation scenes it is optimistic about
 * scene-to-scene variability). A candidate is significant when gain_lo95 > 0 AND
 * gain > min_gain: the floor keeps a free parameter that shaves 1e-5 nats from being a
 * verdict. Candidates are ranked by gain, descending (failed fits last); the verdict is the
 * first one if it is significant, else none.
 *
 * EXCESS. The per-pixel yardstick for "what is left to explain" is the excess of a model's NLL
 * over the pixel's saturated model, minus what that excess would be on average if the model
 * were true (the saturated model always wins by about ½ nat per parameter it fits, so the raw
 * excess of a perfect model is about 1.5 nats per pixel and depends on its dropout rate):
 *   saturated dropout: p̂ = k/n;
 *   saturated depth (n_v >= 2): the variance max(M2/(n_v − 1), u²/12) for the temporal term
 *     of fit.h (the floor is the Z16 rounding variance the likelihood adds to every
 *     prediction, so the saturated model never loses to a prediction);
 *   expected dropout excess: exact under Binomial(n, p) (p clamped as in the likelihood);
 *   expected depth excess: with k = n_v − 1 and M2/v ~ χ²_k under the model,
 *     ½k(ln(k/2) − ψ(k/2)) (≈ ½; exact for continuous Gaussian data, approximate where
 *     σ ≲ u because of Z16 rounding); pixels with n_v < 2 have no depth term.
 * excess = NLL(model) − NLL(saturated) − expected. Summed over a set of pixels it is ≈ 0 for a
 * model that describes them, and positive where the model is wrong; single pixels are noisy.
 *
 * EVIDENCE per candidate: a partial-dependence curve over its primary feature (see
 * rsd_diag_primary_feature()) on the validation pixels, binned by rsd_feature_info() (equal
 * width over [lo, hi], open end bins; categorical features one bin per level).
 *
 * UNEXPLAINED STRUCTURE: for the verdict's model (the base model when there is no verdict),
 * the validation pixels binned along each of a fixed set of features (z, theta, theta_x,
 * theta_y, edge_dist, edge_offset, luma, ir, texture, highlight, column, row, border_dist,
 * visible). Per bin b, the model is recalibrated by three constants fitted by maximum
 * likelihood on the bin's pixels: a dropout logit shift δ_b (p → σ(logit p + δ_b)), a mean
 * shift β_b in units of each pixel's σ_e and a variance ratio γ_b (closed form). The NLL this
 * recovers, minus ½ nat per constant fitted (its expectation by chance: χ²₁/2), is the bin's
 * recoverable NLL R_b. The feature's measure is
 *   explained = Σ_b R_b / N   [nats per pixel-frame of the whole validation set]
 * the part of the model's excess that depends on this feature alone: what a new effect acting
 * along it could recover, in the units of gain and min_gain (≈ 0 for a model that describes
 * the data, whatever its dropout rate). Features are ranked by it, descending; worst_bin is
 * the bin with the largest R_b.
 *   Also reported, as a cruder view: with X_b, N_b the excess (nats) and frames of bin b and
 * X, N the totals, concentration = max_b (X_b − X·N_b/N) / N (the excess the worst bin holds
 * beyond its share of frames) and share_gap = X_b/X − N_b/N of that bin. It misses a misfit
 * that is everywhere at once (a constant dropout rate that is too high on bright pixels and
 * too low on dark ones leaves excess in every luma bin), which the recalibration catches.
 *
 * Pure C on plain structs (no JSON: the daemon converts the result). Functions return 0 or a
 * negative errno. Deterministic for (inputs, options) except the fit_seconds fields. */
#pragma once
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "daemon/noise/effects.h"
#include "daemon/noise/features.h"
#include "daemon/noise/fit.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef struct rsd_diag_options {
        const bool *is_val;             /* per scene of the data: true = validation; required,
                                         * with at least one scene on each side */
        const char *const *candidates;  /* effect ids to try; NULL: every library effect not
                                         * in the base model, baselines (rsd_effect_desc.baseline)
                                         * excluded. Ids already in the base model are skipped;
                                         * an empty list (n_candidates 0) fits nothing and only
                                         * reports the base model's structure. */
        int n_candidates;
        double min_gain;                /* nats per pixel-frame; 1e-3 */
        int tile;                       /* px, block side for the bootstrap; 32 */
        int n_boot;                     /* bootstrap resamples; 200 (>= 2) */
        uint64_t seed;                  /* bootstrap seed; 0 */
        rsd_fit_options fit;            /* for the candidate fits (rsd_fit_options_init()
                                         * defaults). use_scene is ignored (the training scenes
                                         * are used); fixed, when not NULL, is per parameter of
                                         * the BASE model and carries over by name (the
                                         * candidate's own parameters are free). */
} rsd_diag_options;

void rsd_diag_options_init(rsd_diag_options *o);

/* One bin of a candidate's partial-dependence curve (validation pixels). Means over pixels
 * are frame-weighted; σ are pooled: observed √(Σ M2 / Σ(n_v − 1)), predicted
 * √(Σ(n_v − 1)·σ_e² / Σ(n_v − 1)) with σ_e² = std_z² + u²/12 (what the likelihood uses), both
 * over the pixels with n_v >= 2 (NAN when there are none). */
typedef struct rsd_diag_bin {
        double lo, hi;                  /* feature range; the end bins are open (−/+INFINITY);
                                         * categorical: lo = hi = the level */
        size_t pixels;
        double frames;                  /* Σ n */
        double dropout_obs;             /* Σ k / Σ n */
        double p_base, p_cand;          /* mean predicted dropout */
        double sigma_obs;               /* m */
        double sigma_base, sigma_cand;  /* m */
        double excess_share;            /* the bin's share of the base model's excess
                                         * (X_b/X; NAN when X <= 0) */
        double gain;                    /* [NLL(base) − NLL(cand)] / frames in this bin */
        double gain_share;              /* the bin's share of the total NLL difference (NAN
                                         * when that is 0) */
} rsd_diag_bin;

typedef struct rsd_diag_curve {
        rsd_feature_id feature;
        const char *name, *unit;        /* rsd_feature_info() strings (static) */
        bool categorical;
        int n_bins;
        rsd_diag_bin *bins;
        size_t undefined_pixels;        /* feature NaN there (e.g. ir not recorded) */
        double undefined_frames;
} rsd_diag_curve;

typedef struct rsd_diag_candidate {
        const char *effect;             /* library id (static string) */
        int rc;                         /* 0, or the negative errno its model or fit failed
                                         * with (then only effect, rank and rc are set) */
        int rank;                       /* 1 = largest gain */
        double gain;                    /* nats per pixel-frame, held out */
        double gain_se;                 /* block bootstrap */
        double gain_lo95;               /* block bootstrap, 2.5% quantile */
        bool significant;               /* gain_lo95 > 0 && gain > min_gain */
        rsd_fit_nll val;                /* held-out NLL of the fitted candidate model */
        rsd_fit_nll fit_start, fit_best;/* training NLL at the start and after the fit */
        int fit_sweeps, fit_evaluations;
        bool fit_converged;
        double fit_seconds;             /* wall time of the fit (not deterministic) */
        int n_params;
        rsd_fit_param *params;          /* every parameter of the candidate model, model order
                                         * (base effects first): name, value, CI, se, ... */
        rsd_diag_curve curve;           /* over rsd_diag_primary_feature() */
} rsd_diag_candidate;

typedef struct rsd_diag_sbin {
        double lo, hi;                  /* as rsd_diag_bin */
        size_t pixels;
        double frames;
        double frame_share;             /* N_b / N */
        double recoverable;             /* R_b, nats (may be < 0: less than chance) */
        double logit_shift;             /* δ_b: > 0 where the model under-predicts dropout */
        double mean_shift;              /* β_b, in σ_e: > 0 where valid depth reads farther */
        double var_ratio;               /* γ_b: > 1 where the model under-predicts noise
                                         * (NAN without valid samples) */
        double excess;                  /* X_b, nats */
        double excess_per_frame;        /* X_b / N_b */
        double excess_share;            /* X_b / X, NAN when X <= 0 */
        double dropout_obs, dropout_pred;
        double sigma_obs, sigma_pred;   /* pooled, as rsd_diag_bin */
} rsd_diag_sbin;

typedef struct rsd_diag_structure {
        rsd_feature_id feature;
        const char *name, *unit;
        bool categorical;
        int n_bins;
        rsd_diag_sbin *bins;
        size_t undefined_pixels;        /* feature NaN: in no bin */
        double undefined_frames;
        double explained;               /* Σ_b R_b / N, nats per pixel-frame: the ranking */
        int worst_bin;                  /* argmax_b R_b; -1 when no bin has frames */
        double concentration;           /* max_b (X_b − X·N_b/N) / N, nats per pixel-frame */
        int excess_bin;                 /* that argmax; -1 when no bin has frames */
        double share_gap;               /* X_b/X − N_b/N of excess_bin; NAN when X <= 0 */
} rsd_diag_structure;

typedef struct rsd_diag_result {
        int n_candidates;
        rsd_diag_candidate *candidates; /* ranked: [0] has the largest gain */
        int verdict;                    /* index into candidates (always 0) or -1: none */
        const char *verdict_effect;     /* its id, or NULL */
        rsd_noise_model *verdict_model; /* the verdict's fitted model, owned by the result
                                         * (NULL without a verdict) */
        rsd_fit_nll base_val;           /* the base model's held-out NLL */
        double base_excess;             /* its excess per validation pixel-frame (X/N) */
        size_t val_pixels;
        double val_frames;
        int n_blocks;                   /* non-empty bootstrap blocks */
        double min_gain;                /* the options used */
        int tile, n_boot;
        const char *structure_model;    /* "base" or the verdict's effect id */
        double structure_excess;        /* that model's excess per validation pixel-frame */
        int n_structure;
        rsd_diag_structure *structure;  /* ranked by explained, descending */
} rsd_diag_result;

/* Runs the procedure above. base: fitted on the training scenes (not changed); o may not be
 * NULL (is_val is required). On success *ret owns its arrays: free with
 * rsd_diag_result_free(). -EINVAL (NULL, bad options, no training or no validation
 * pixel-frames), -ENOENT (an unknown candidate id), -ENOMEM. A candidate whose fit fails does
 * not fail the call: its rc says why. */
int rsd_diagnose(const rsd_noise_model *base, const rsd_fit_data *d, const rsd_diag_options *o,
                 rsd_diag_result *ret);
void rsd_diag_result_free(rsd_diag_result *r);

/* The feature an effect is judged along: low_albedo_dropout IR (LUMA when IR is not recorded,
 * have_ir false), grazing_dropout THETA, textureless_dropout TEXTURE, specular_dropout
 * HIGHLIGHT, range_limit Z, edge_flying_pixels EDGE_OFFSET, incidence_angle THETA_X,
 * occlusion_shadow VISIBLE, invalid_band BAND, projector_shadow PROJECTOR_LIT,
 * subpixel_ripple SUBPIXEL_PHASE, quantization and calibration_warp DISPARITY, axial_noise and
 * the baselines Z; an effect not in this list by the first of its RSD_EFFECT_READS_* bits. */
rsd_feature_id rsd_diag_primary_feature(const rsd_effect_desc *e, bool have_ir);

/* A feature plane's value for one pixel, from its rsd_pixel_features and camera: angles in
 * degrees, no edge → RSD_FEATURE_FAR, disparity fx·B/z, band u − fx·B/z, fov_angle from the
 * intrinsics, gt_class 1/2 from gt_measured; NAN for ir when not recorded and for the planes
 * the struct does not carry (normals, edge_side, ir_texture, ir_saturation). */
double rsd_diag_feature_value(rsd_feature_id id, const rsd_pixel_features *f,
                              const rsd_noise_camera *cam);

#ifdef __cplusplus
}
#endif
