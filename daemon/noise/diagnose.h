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
 * SIGNIFICANCE. Model misspecification is the normal case: no candidate is exactly right and
 * the base model is slightly wrong everywhere, so a candidate with free parameters nearly always
 * gains a little on held-out data by soaking up some unrelated misfit. The rule asks whether
 * the gain is real, large enough to matter, broad, and made by a physically sensible fit:
 *   1. real: the per-pixel NLL differences are summed in blocks of one scene × a tile×tile px
 *      square; a TWO-STAGE bootstrap draws the validation scenes with replacement, then each
 *      drawn scene's tiles with replacement (n_boot times, seeded, the same draws for every
 *      candidate), and recomputes the gain as Σ block differences / Σ block frames. The
 *      variation that matters under misspecification lives between scenes (a misfit that one
 *      room has and another lacks), which a tile bootstrap within scenes does not see. gain_se
 *      is the standard deviation of those gains, gain_lo95 their 2.5% quantile: it must be > 0;
 *   2. large enough: gain >= max(min_gain, min_rel_gain × the base model's excess per
 *      pixel-frame) — a share of what the model still leaves unexplained (EXCESS below), not a
 *      fixed number of nats: a candidate that explains 3% of what is left is tuning, not a
 *      missing effect; the small absolute floor keeps a near-perfect model from chasing noise;
 *   3. broad: with two or more validation scenes, the gain over the validation scenes WITHOUT
 *      the one where it gains most (gain_without_best) must be > 0: an effect whose gain comes
 *      from one scene is a property of that scene;
 *   4. sensible: none of the candidate's own free parameters may sit at a bound of its range
 *      other than the edge of its quantity's domain when the data determine it (its 95%
 *      interval spans less than half the range) (at_bound). The library's ranges are the
 *      physically plausible ones, so a fit pressed against such a bound is stretching the
 *      effect's shape to describe something else; the domain's edges are values like any
 *      other: 0 switches a part of an effect off (no extra width, no in-between values), 1 for
 *      a share or an intensity in [0, 1] makes a part act everywhere; and a parameter the
 *      likelihood hardly sees (one of two widths that only act together) sits wherever the
 *      optimizer left it.
 * The held-out split itself should hold several scenes (model fit's default split holds half,
 * at least 2 when there are 3 or more). Candidates are ranked by gain, descending (failed fits
 * last); the verdict is the best-ranked candidate that passes all four (each failing one says
 * which test it failed in reason), else none. The gain is in the units of the score that
 * `model fit` and `model compare` report (excess.h): adding the verdict and refitting on the
 * same training scenes lowers that score on the same held-out scenes by the verdict's gain, up
 * to the pixel subsample the diagnosis fits on.
 *
 * EXCESS. The per-pixel yardstick for "what is left to explain" is excess.h's: the model's NLL
 * over the pixel's saturated model, minus what the saturated model gains by chance (evaluated
 * at the smoothed observed rate, so it does not depend on the model and differences of excess
 * are differences of NLL). Summed over a set of pixels it is ≈ 0 for a model that describes
 * them, and positive where the model is wrong; single pixels are noisy.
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
                                         * and static-bias-only effects (channels BIAS alone:
                                         * subpixel_ripple, calibration_warp, which the
                                         * temporal likelihood cannot see; what they gain, they
                                         * gain through σ's dependence on depth, standing in for
                                         * a misfit of the noise) excluded. Ids already in the base model are skipped;
                                         * an empty list (n_candidates 0) fits nothing and only
                                         * reports the base model's structure. */
        int n_candidates;
        double min_gain;                /* absolute floor, nats per pixel-frame; 2e-4 */
        double min_rel_gain;            /* share of the base model's excess; 0.1 */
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
        bool significant;               /* passes the four tests of SIGNIFICANCE */
        const char *reason;             /* static sentence: the first test it fails; NULL
                                         * when significant */
        double min_gain;                /* the practical threshold it was held to */
        int n_val_scenes, scenes_gaining;       /* validation scenes; those it gains in */
        double gain_best_scene;         /* its gain in the scene where it gains most */
        double gain_without_best;       /* over the other validation scenes (NAN with one) */
        bool at_bound;                  /* test 4 failed: pressed against a bound */
        int orig;                       /* internal: its index before ranking */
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
        int verdict;                    /* index into candidates (the best-ranked significant
                                         * one) or -1: none */
        const char *verdict_effect;     /* its id, or NULL */
        rsd_noise_model *verdict_model; /* the verdict's fitted model, owned by the result
                                         * (NULL without a verdict) */
        rsd_fit_nll base_val;           /* the base model's held-out NLL */
        double base_excess;             /* its excess per validation pixel-frame (X/N) */
        size_t val_pixels;
        double val_frames;
        int n_blocks;                   /* non-empty bootstrap blocks */
        double min_gain, min_rel_gain;  /* the options used */
        int n_val_scenes;               /* validation scenes with pixels */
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
