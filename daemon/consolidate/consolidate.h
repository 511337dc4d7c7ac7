/* Consolidation of a static depth scene into a proxy ground truth (Hammond 2019, §4.1.2–4.1.4,
 * with the thesis code's rules; see /work/shared/design/thesis-code.md).
 *
 * A pure library on plain buffers: everything comes in as arguments, nothing is global,
 * functions return 0 or a negative errno and leave ret_ outputs untouched on failure.
 *
 * Pipeline (rsd_consolidate):
 *   1. colour median: per pixel and channel, over all frames;
 *   2. motion/lighting rejection: a pixel moved when the mean over R, G, B of
 *      |frame − colour median| >= motion_threshold; a frame is rejected ("motion") when the
 *      fraction of moved pixels > motion_max_fraction. Every frame is scored against the
 *      median of all frames, once (no iteration); the colour median is then recomputed from
 *      the kept frames (the later thesis version) and that one is the output and the guide;
 *   3. scene rejection: too few kept frames;
 *   4. depth median over the kept frames, zeros ignored (numpy nanmedian semantics, the
 *      earlier thesis version; the later one counts zeros as samples, which zeroes pixels
 *      invalid in half the frames and biases the rest low), with the per-pixel count of
 *      valid samples;
 *   5. speckle removal: binary closing of the median's zero mask with a disk; every pixel
 *      in the closed mask is set to 0 (removes small valid islands and thin strips, fills
 *      nothing);
 *   6. hole filling: multi-scale cross-bilateral filter guided by the grey colour median,
 *      after the NYU Depth V2 toolbox's fill_depth_cross_bf (see cbf.c for what it does and
 *      where we differ);
 *   7. the thesis code's 5×5 median filter over the whole filled image (unfilled zeros
 *      take part, as in medfilt2; the border is replicated where medfilt2 pads zeros, which
 *      would zero the corners), then clip to [0, max_depth_m];
 *   8. per kept frame, the noise representation: residual, dropout mask, scaled residual.
 *
 * Units: the unfilled median is in Z16 depth units (float, so the mean of two middle
 * values keeps its .5); the proxy GT and residuals are float32 metres. */
#pragma once
#include <errno.h>
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define RSD_CBF_MAX_SCALES 8
#define RSD_CONSOLIDATE_MAX_THREADS 64
/* A user-controlled resource needs a limit: frames per scene (the median counts in 16-bit
 * signed lanes), pixels per frame. */
#define RSD_CONSOLIDATE_MAX_FRAMES 16384
#define RSD_CONSOLIDATE_MAX_PIXELS (8192 * 8192)

typedef enum rsd_frame_verdict {
        RSD_FRAME_KEPT,
        RSD_FRAME_MOTION,               /* moved-pixel fraction over motion_max_fraction */
        _RSD_FRAME_VERDICT_MAX,
        _RSD_FRAME_VERDICT_INVALID = -EINVAL,
} rsd_frame_verdict;
const char *rsd_frame_verdict_to_string(rsd_frame_verdict v);   /* "kept", "motion" */

typedef enum rsd_scene_verdict {
        RSD_SCENE_OK,
        RSD_SCENE_TOO_FEW_FRAMES,       /* kept <= scene_min_kept · n_frames / scene_ref_frames */
        _RSD_SCENE_VERDICT_MAX,
        _RSD_SCENE_VERDICT_INVALID = -EINVAL,
} rsd_scene_verdict;
const char *rsd_scene_verdict_to_string(rsd_scene_verdict v);   /* "ok", "too-few-frames" */

/* Per pixel of the proxy GT. */
typedef enum rsd_pixel_class {
        RSD_PIXEL_HOLE,                 /* 0 in the proxy GT: the fill found nothing (or the
                                         * 5×5 median zeroed it) */
        RSD_PIXEL_MEASURED,             /* the median had a value < max_depth_m that survived
                                         * the closing (the 5×5 median still smooths it) */
        RSD_PIXEL_FILLED,               /* a hole (closed mask or >= max_depth_m) now filled */
        _RSD_PIXEL_CLASS_MAX,
} rsd_pixel_class;

typedef enum rsd_consolidate_stage {
        RSD_STAGE_COLOR_MEDIAN,         /* "color-median" */
        RSD_STAGE_MOTION,               /* "motion" */
        RSD_STAGE_COLOR_MEDIAN_KEPT,    /* "color-median-kept" */
        RSD_STAGE_DEPTH_MEDIAN,         /* "depth-median" */
        RSD_STAGE_SPECKLE,              /* "speckle" */
        RSD_STAGE_HOLE_FILL,            /* "hole-fill" */
        RSD_STAGE_MEDIAN_FILTER,        /* "median-filter" */
        RSD_STAGE_NOISE,                /* "noise" */
        _RSD_STAGE_MAX,
        _RSD_STAGE_INVALID = -EINVAL,
} rsd_consolidate_stage;
const char *rsd_consolidate_stage_to_string(rsd_consolidate_stage s);

typedef struct rsd_consolidate_params {
        /* Motion and lighting rejection (step 2). */
        double motion_threshold;        /* 102 (of 255): mean |Δ| over R, G, B, pixel moved if >= */
        double motion_max_fraction;     /* 0.0002: frame rejected if moved fraction > this */
        bool recompute_color_median;    /* true: output/guide median from kept frames only */
        /* Scene rejection (step 3): rejected when
         * n_kept · scene_ref_frames <= scene_min_kept · n_frames, i.e. kept <= 50 of 200,
         * scaled linearly for shorter recordings. No kept frame always rejects. */
        int scene_min_kept;             /* 50 */
        int scene_ref_frames;           /* 200 */
        bool continue_if_rejected;      /* false: a rejected scene stops after the scores */
        /* Speckle removal (step 5). */
        int close_diameter;             /* 15 (disk x²+y² <= r², r = (d−1)/2); 0 = off */
        /* Hole filling (step 6). Index 0 is full resolution, index s is 1/2^s. */
        bool fill_holes;                /* true */
        int cbf_n_scales;               /* 3 */
        double cbf_sigma_s[RSD_CBF_MAX_SCALES]; /* 12, 5, 8 (pixels of that scale) */
        double cbf_sigma_r[RSD_CBF_MAX_SCALES]; /* 0.2, 0.08, 0.02 (grey level / 255) */
        int cbf_radius;                 /* 5: the toolbox's fixed 11×11 window */
        /* Step 7. */
        int final_median_ksize;         /* 5; 0 or 1 = off; else 3 or 5 */
        double max_depth_m;             /* 10: clip; median values >= this are holes */
        /* Step 8: residuals are scaled as s = (clamp(r, ±noise_scale_m)/noise_scale_m + 1)/2. */
        double noise_scale_m;           /* 10 (the thesis code: residual in units of 10 m) */
        int threads;                    /* 2; 0 = one per online CPU */
} rsd_consolidate_params;

void rsd_consolidate_params_init(rsd_consolidate_params *p);
/* -EINVAL when a value is out of range. */
int rsd_consolidate_params_check(const rsd_consolidate_params *p);

typedef struct rsd_consolidate_input {
        int width, height;
        int n_frames;
        const uint16_t *const *depth;   /* [n_frames] → width·height Z16, row-major; 0 = no data */
        const uint8_t *const *color;    /* [n_frames] → width·height packed RGB8 (R first),
                                         * registered to depth; NULL: no motion rejection and
                                         * a flat guide (spatial-only fill) */
        double depth_scale;             /* metres per Z16 unit (0.001 on D4xx) */
} rsd_consolidate_input;

typedef struct rsd_noise_stats {
        int64_t n_valid;                /* raw != 0 and proxy GT > 0: the residual is defined */
        int64_t n_dropout;              /* raw == 0 */
        double mean_m;                  /* mean residual over the valid pixels (0 if none) */
        double rms_m;                   /* RMS of the residual over the valid pixels */
} rsd_noise_stats;

typedef struct rsd_frame_score {
        int64_t moving_pixels;
        double motion_fraction;         /* moving_pixels / (width·height) */
        rsd_frame_verdict verdict;
        rsd_noise_stats noise;          /* kept frames of a complete run; zero otherwise */
} rsd_frame_score;

/* One kept frame's noise representation (step 8); buffers valid during the callback only. */
typedef struct rsd_noise_frame {
        int frame;                      /* input index */
        int width, height;
        const float *residual;          /* metres: min(raw, max_depth) − GT where valid, the
                                         * frame's mean residual elsewhere (dropout, GT hole) */
        const uint8_t *dropout;         /* 1 where raw == 0 */
        const float *scaled;            /* residual scaled to [0, 1], see rsd_noise_scale() */
        rsd_noise_stats stats;
} rsd_noise_frame;

typedef struct rsd_consolidate_result {
        int width, height, n_frames;
        rsd_frame_score *frames;        /* [n_frames] */
        int n_kept;
        int *kept;                      /* [n_kept] input indices of the kept frames, ascending */
        rsd_scene_verdict scene;
        bool complete;                  /* steps 4–8 ran and the depth outputs are set */

        uint8_t *color_median;          /* RGB8 (kept frames); NULL without colour */
        uint8_t *gray;                  /* grey of color_median, the fill's guide; NULL without */
        float *median;                  /* depth median before closing and fill, Z16 units;
                                         * 0 = no sample */
        uint16_t *valid_count;          /* valid samples per pixel among the kept frames */
        uint8_t *median_valid;          /* 1 where median > 0 */
        uint8_t *closed_mask;           /* 1 where the closed zero mask set the median to 0
                                         * (a superset of the median's zeros) */
        float *proxy_gt;                /* final proxy GT, metres in [0, max_depth_m]; 0 = hole */
        uint8_t *pixel_class;           /* rsd_pixel_class of each proxy_gt pixel */
        int64_t n_measured, n_filled, n_holes;

        uint64_t stage_usec[_RSD_STAGE_MAX];  /* wall time per stage */
} rsd_consolidate_result;

/* Progress: fraction in [0, 1] (non-decreasing) and the current stage's name
 * (rsd_consolidate_stage_to_string), "done" with 1.0 last. Return non-zero to cancel; the
 * run then fails with -ECANCELED. */
typedef int (*rsd_consolidate_progress_fn)(double fraction, const char *stage, void *userdata);
/* Called once per kept frame, in order, on the calling thread, when the run completes.
 * Non-zero aborts with it (as a negative errno). Lets the caller write the noise images
 * without the library holding n_kept float frames. Without it the per-frame statistics
 * (frames[].noise) are computed on p->threads threads. */
typedef int (*rsd_consolidate_noise_fn)(const rsd_noise_frame *nf, void *userdata);

/* The whole pipeline. progress and noise may be NULL. On success *ret owns its buffers
 * (free with rsd_consolidate_result_free()); a rejected scene is a success with
 * ret->scene != RSD_SCENE_OK and, unless continue_if_rejected, ret->complete == false.
 * p may be NULL for the defaults. Errors: -EINVAL, -ENOMEM, -ECANCELED, -EIO (OpenCV). */
int rsd_consolidate(const rsd_consolidate_input *in, const rsd_consolidate_params *p,
                    rsd_consolidate_result *ret, rsd_consolidate_progress_fn progress,
                    rsd_consolidate_noise_fn noise, void *userdata);
/* Frees the buffers and zeroes *r. Accepts NULL and a zeroed result. */
void rsd_consolidate_result_free(rsd_consolidate_result *r);

/* ---- The steps, exposed for tests and for callers that need only one ------------------ */

/* Step 1. Per-element median of n >= 1 packed RGB8 frames (numpy median: the mean of the
 * two middle values for even n). ret_median gets it rounded half up; ret_median2 (may be
 * NULL) gets it exactly, doubled: the sum of the two middle values (2·m for odd n), which
 * is what the motion score uses. Both width·height·3. threads: 0 = one per CPU. */
int rsd_color_median(const uint8_t *const *frames, int n, int width, int height, int threads,
                     uint8_t *ret_median, uint16_t *ret_median2);

/* The same median for n >= 1 single-channel 8-bit frames (the left IR), width·height, rounded
 * half up. Not a consolidation step: the IR plays no part in keeping frames. */
int rsd_gray_median(const uint8_t *const *frames, int n, int width, int height, int threads, uint8_t *ret_median);

/* Step 2. Scores n frames against median2 (from rsd_color_median) and decides with
 * p->motion_threshold and p->motion_max_fraction; fills ret_scores[n] (noise zeroed). */
int rsd_motion_scores(const uint8_t *const *frames, int n, int width, int height,
                      const uint16_t *median2, const rsd_consolidate_params *p,
                      rsd_frame_score *ret_scores);

/* Step 3. */
rsd_scene_verdict rsd_scene_check(int n_frames, int n_kept, const rsd_consolidate_params *p);

/* Step 4. Per-pixel median of the non-zero samples of n >= 0 frames, numpy nanmedian
 * semantics: the middle value, or the mean of the two middle values for an even count
 * (so 2 samples give their mean, 1 gives itself), 0 without any sample. ret_median is in
 * depth units; ret_count (may be NULL) gets the number of non-zero samples. */
int rsd_depth_median(const uint16_t *const *frames, int n, int width, int height, int threads,
                     float *ret_median, uint16_t *ret_count);

/* Step 5. ret_closed = closing of (median == 0) with a disk of the given diameter (0: no
 * closing, just the zero mask). 1 = set to 0, else 0. */
int rsd_speckle_mask(const float *median, int width, int height, int diameter,
                     uint8_t *ret_closed);

/* Step 6. Fills the holes of depth_m (metres; holes are <= 0, >= max_depth_m or NaN) with
 * the multi-scale cross-bilateral filter of p (cbf_*), guided by gray (NULL: flat guide).
 * ret_depth_m gets measured pixels unchanged and filled holes, 0 where nothing could be
 * filled; ret_filled (may be NULL) gets 1 at filled holes. ret_depth_m may equal depth_m. */
int rsd_cbf_fill(const float *depth_m, const uint8_t *gray, int width, int height,
                 const rsd_consolidate_params *p, float *ret_depth_m, uint8_t *ret_filled);

/* Step 7, in place: median filter (p->final_median_ksize; OpenCV's replicated border) and
 * clip to [0, p->max_depth_m]. */
int rsd_proxy_finish(float *depth_m, int width, int height, const rsd_consolidate_params *p);

/* Step 8 for one frame. raw is Z16, proxy_gt metres. Outputs are width·height; ret_scaled
 * and ret_stats may be NULL. */
int rsd_noise_compute(const uint16_t *raw, const float *proxy_gt, int width, int height,
                      double depth_scale, const rsd_consolidate_params *p, float *ret_residual,
                      uint8_t *ret_dropout, float *ret_scaled, rsd_noise_stats *ret_stats);

/* The thesis's scaling of a residual r (metres) to [0, 1] for model input (§4.1.4; the
 * thesis code stores (x + 1)/2 with x the residual in units of 10 m):
 *     s = (clamp(r, −S, S)/S + 1)/2,  S = noise_scale_m;     inverse  r = (2s − 1)·S,
 * exact for |r| <= S; 0.5 is a zero residual. */
static inline float rsd_noise_scale(float r, double noise_scale_m) {
        float x = (float)(r * (1.0 / noise_scale_m));
        x = x < -1.0f ? -1.0f : x > 1.0f ? 1.0f : x;
        return (x + 1.0f) * 0.5f;
}
static inline float rsd_noise_unscale(float s, double noise_scale_m) {
        return (float)((2.0 * s - 1.0) * noise_scale_m);
}

#ifdef __cplusplus
}
#endif
