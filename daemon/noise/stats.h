/* Per-pixel measured statistics of a scene's kept frames against its proxy GT: the targets
 * the noise model is fitted to and scored against (see /work/shared/design/effects.md §3).
 *
 * Streaming: frames are added one at a time (nothing holds the stack); per pixel the
 * accumulator keeps counts and the first four central moments of the valid depth (Welford,
 * extended to M3/M4 after Pébay 2008), so two accumulators over disjoint frame sets merge
 * exactly, e.g. one per thread. Functions return 0 or a negative errno.
 *
 * Valid sample: Z16 != 0. Dropout: Z16 == 0. Depth in metres is Z16 · depth_scale.
 *
 * Bimodality (edge flicker between a near and a far surface) is judged from the moments:
 *   - bimodality = Sarle's coefficient BC = (G1² + 1) / (G2 + 3(n−1)²/((n−2)(n−3))), with
 *     G1, G2 the bias-corrected sample skewness and excess kurtosis. A Gaussian gives 1/3,
 *     a uniform 5/9, two separated spikes → 1; BC > 5/9 suggests two modes.
 *   - minor_share: the weight of the smaller spike of the two-point mixture with the same
 *     skewness, (1 − |g1|/√(g1² + 4))/2 (0.5 for a 50/50 flicker).
 *   - mode_gap_m: that mixture's spike separation, σ/√(p(1−p)).
 *   - bimodal = BC > bc_threshold and mode_gap >= max(min_gap_units·depth_scale,
 *     min_gap_rel·mean): the gap test keeps Z16 rounding (two adjacent codes) and
 *     noise-sized spreads from being called bimodal. */
#pragma once
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define RSD_STATS_MAX_PIXELS (8192 * 8192)

/* The band split of valid samples (fit.h LIKELIHOOD): a valid sample x at pixel i is an
 * outlier when its disparity fB/x lies more than band_px from the reference's, else an inlier
 * with moments of its own. Shared by these statistics and compare.h's accumulator. */
typedef struct rsd_band_acc {
        float *ref_disp;                /* per pixel, px; NaN: no reference there (inlier) */
        double fB, band_px;
        double *n_out, *n_in;           /* per pixel: counts */
        double *mean_in, *m2_in;        /* per pixel, metres: the inliers' Welford sums */
} rsd_band_acc;

/* ref_m: metres, 0 or non-finite = no reference. -EINVAL, -ENOMEM (b untouched on failure). */
int rsd_band_acc_init(rsd_band_acc *b, size_t n, const float *ref_m, double fB, double band_px);
void rsd_band_acc_done(rsd_band_acc *b);
/* Whether a valid sample x (metres) lies outside the band around reference disparity rd (NaN:
 * no reference, never outside). */
static inline bool rsd_band_outside(double rd, double fB, double band_px, double x) {
        double e = fB / x - rd;
        return rd == rd && (e > band_px || -e > band_px);
}

static inline void rsd_band_acc_add(rsd_band_acc *b, size_t i, double x) {
        if (rsd_band_outside(b->ref_disp[i], b->fB, b->band_px, x)) {
                b->n_out[i] += 1;
                return;
        }
        double ni = b->n_in[i] + 1, delta = x - b->mean_in[i];
        b->mean_in[i] += delta / ni;
        b->m2_in[i] += delta * (x - b->mean_in[i]);
        b->n_in[i] = ni;
}

typedef struct rsd_stats_acc {
        int width, height;
        double depth_scale;             /* metres per Z16 unit */
        int32_t n_frames;
        int32_t *n_valid;               /* per pixel */
        double *mean, *m2, *m3, *m4;    /* per pixel, metres: central moment sums */
        uint16_t *zmin, *zmax;          /* per pixel, Z16 of the valid samples */
        /* With a reference (rsd_stats_acc_set_reference): each valid sample whose disparity
         * fB/x lies more than band_px from the reference's is an outlier (a flip to another
         * surface, a wild match), the others inliers with moments of their own. */
        rsd_band_acc band;              /* band.ref_disp NULL: none */
} rsd_stats_acc;

/* -EINVAL (sizes, depth_scale), -ENOMEM. */
int rsd_stats_acc_init(rsd_stats_acc *a, int width, int height, double depth_scale);
void rsd_stats_acc_done(rsd_stats_acc *a);
/* Splits the samples added from now on into inliers and outliers against ref_m (metres, 0 or
 * non-finite: no reference at that pixel, every sample an inlier): a sample x is an outlier
 * when |fB/x − fB/ref| > band_px. Call before the first frame. -EINVAL (bad fB, band_px <= 0,
 * frames already added), -ENOMEM. */
int rsd_stats_acc_set_reference(rsd_stats_acc *a, const float *ref_m, double fB, double band_px);
/* Adds one width·height Z16 frame. */
int rsd_stats_acc_add(rsd_stats_acc *a, const uint16_t *z16);
/* dst += src (disjoint frame sets of the same scene); -EINVAL when sizes or scales differ. */
int rsd_stats_acc_merge(rsd_stats_acc *dst, const rsd_stats_acc *src);

typedef struct rsd_stats_params {
        double bc_threshold;            /* 5/9 */
        double min_gap_units;           /* 3 Z16 units */
        double min_gap_rel;             /* 0.01 of the mean depth */
} rsd_stats_params;

void rsd_stats_params_init(rsd_stats_params *p);

/* Planes of width·height, row-major. NaN where undefined (noted per field). */
typedef struct rsd_stats {
        int width, height;
        int32_t n_frames;
        int32_t *n_valid;
        int32_t *n_dropout;             /* n_frames − n_valid */
        float *dropout_rate;            /* n_dropout / n_frames */
        float *mean_m;                  /* mean valid depth; NaN when n_valid = 0 */
        float *mean_offset_m;           /* mean valid depth − GT; NaN also on GT holes */
        float *std_m;                   /* sample std (n − 1) of valid depth; NaN if n_valid < 2 */
        float *bimodality;              /* Sarle's BC; NaN if n_valid < 4 or std = 0 */
        float *minor_share;             /* 0..0.5, NaN as bimodality */
        float *mode_gap_m;              /* NaN as bimodality */
        uint8_t *bimodal;               /* 0/1 */
        float *range_m;                 /* max − min of the valid samples; NaN if none */
        /* With a reference (else NULL): outliers, and the inliers' mean offset from the GT and
         * their sum of squared deviations from their own mean (metres², 0 if fewer than 2). */
        int32_t *n_outlier;
        float *mean_in_offset_m;        /* NaN without inliers or GT */
        double *m2_in;
        double band_px;
} rsd_stats;

/* gt_m: the proxy GT (metres, 0 = hole) or NULL (mean_offset_m all NaN); p may be NULL.
 * Does not change a. -EINVAL, -ENOMEM. Free with rsd_stats_free(). */
int rsd_stats_finish(const rsd_stats_acc *a, const float *gt_m, const rsd_stats_params *p,
                     rsd_stats *ret);
void rsd_stats_free(rsd_stats *s);

#ifdef __cplusplus
}
#endif
