/* The explicit physical depth-noise model for RealSense D415/D435: a library of named effects
 * and a model (a set of effects plus a parameter vector) that predicts per-pixel dropout
 * probability, depth std and bias, and samples noisy Z16 frames from a clean depth image.
 * Formulas, anchors and confidence tags: /work/shared/design/effects.md (cited as "§n" and by
 * effect heading). Confidence: [est] documented by Intel or several agreeing sources, [rep] one
 * source, [der] derived from geometry/physics, [start] a starting value to fit.
 *
 * COMPOSITION RULE (effects.md §0; prediction and sampling both follow it):
 *   - dropout: each effect k gives an independent hazard p_k; p = 1 − Π_k (1 − p_k).
 *     Sampling draws one Bernoulli with p (the same law as one Bernoulli per effect).
 *   - noise: each effect gives a disparity variance σ_d,k² (px²); they add:
 *     σ_d² = Σ_k σ_d,k².  Depth std σ_z = z_b²·σ_d/(f_x·B), z_b = f_x·B/(d + b_d).
 *   - bias: each effect gives a static disparity bias b_d,k (px); they add: b_d = Σ_k b_d,k;
 *     bias_z = f_x·B/(d + b_d) − z. Positive disparity bias reads nearer.
 *   - mixture (edge_flying_pixels only): with weight w_alt the return reads the other surface's
 *     disparity d_alt, with weight w_fly a value uniform in disparity between d and d_alt, else
 *     d; bias and Gaussian noise then apply to whichever component was drawn. At most one
 *     effect writes the mixture; a later one replaces an earlier one.
 *   - disparity grid (quantization only): the sampled disparity is rounded to the grid before
 *     conversion; the prediction adds the grid's variance g²/12 (Sheppard) to σ_d² — it is
 *     kept apart (var_grid) because the sampler realises it by rounding, not as Gaussian noise.
 *     It is temporal noise when σ_d ≳ g, otherwise a static phase-dependent offset.
 *   - a sampled disparity <= 0 or a depth outside Z16 is a dropout (0).
 *   Z16 rounding (depth_scale u) happens in sampling only; it adds u²/12 to the variance of
 *   the sampled depth, which the prediction (a continuous law) does not include.
 *
 * Pure C, no global state besides the constant effect table. Functions return 0 or a negative
 * errno. Parameters are addressed as "<effect_id>.<param>". */
#pragma once
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

typedef enum rsd_noise_camera_kind {
        RSD_NOISE_D415 = 0,
        RSD_NOISE_D435 = 1,
        RSD_NOISE_CAMERA_COUNT
} rsd_noise_camera_kind;

/* Parses "D415"/"D435" (case-insensitive); -EINVAL otherwise. */
int rsd_noise_camera_kind_parse(const char *s, rsd_noise_camera_kind *ret);
const char *rsd_noise_camera_kind_name(rsd_noise_camera_kind k);

/* Per-camera context: the depth intrinsics of the stream the features were computed on. */
typedef struct rsd_noise_camera {
        rsd_noise_camera_kind kind;
        double fx, fy, cx, cy;          /* px */
        double baseline_m;              /* B, metres */
        int width, height;              /* px */
        double depth_scale;             /* metres per Z16 unit (1e-3 by default) */
        double disparity_shift;         /* DS, px (0 by default) */
} rsd_noise_camera;

/* Nominal camera for a mode: measured f_x where effects.md §1.1 lists it (D435 848×480 424.2,
 * 640×480 384.2, 640×360 320.2, 1280×720 637.6; D415 1280×720 1004.6), otherwise
 * f = ½W/tan(HFOV/2) with the datasheet HFOV; B 55 mm (D415) / 50 mm (D435) [est];
 * principal point at the centre; 1 mm depth unit. Use per-unit calibration when available. */
int rsd_noise_camera_nominal(rsd_noise_camera_kind kind, int width, int height, rsd_noise_camera *ret);

/* Per-pixel features (effects.md §3), computed from the proxy ground truth. */
typedef struct rsd_pixel_features {
        double z;                 /* depth along the optical axis, m (> 0) */
        double theta;             /* incidence angle, rad [0, π/2) */
        double theta_x;           /* its component along the baseline (slant about vertical), rad */
        double theta_y;           /* its component across the baseline, rad */
        bool has_normal;          /* the proxy GT gives a normal here; when false the angles
                                   * are 0, which is not "facing the camera" */
        double edge_dist;         /* 2-D distance to the nearest depth edge, px (INFINITY: none) */
        double near_edge_offset;  /* signed horizontal offset to the nearest edge of a nearer
                                   * surface, px; negative on the shadow side (nearer surface to
                                   * the right); INFINITY when there is none in the row */
        double near_edge_z;       /* depth of that nearer surface, m (NAN when none or when the
                                   * pixel is on the nearer surface itself) */
        double far_edge_z;        /* on the nearer surface's side of that jump: the depth of the
                                   * farther surface across it, m (NAN otherwise) */
        bool visible_right;       /* seen by the second imager (geometric occlusion scan) */
        bool projector_lit;       /* reached by the projector (scan with the projector offset) */
        double luma;              /* registered colour luma, 0..1 */
        double ir;                /* left-IR intensity 0..1, NAN when not recorded */
        double texture;           /* local texture energy (std of intensity over the matching
                                   * window, intensity units 0..1), > 0 */
        double highlight;         /* saturated fraction of the window, 0..1: of the IR when
                                   * recorded, else of the colour channels */
        int u, v;                 /* column, row */
        double border_dist;       /* distance to the nearest image border, px */
        bool gt_measured;         /* the ground-truth pixel was measured, not filled */
} rsd_pixel_features;

/* A feature with neutral values (no edge, visible, lit, mid intensity, fronto-parallel). */
void rsd_pixel_features_init(rsd_pixel_features *f, double z, int u, int v);

/* Feature bits (rsd_effect_desc.features). */
enum {
        RSD_EFFECT_READS_Z = 1u << 0,
        RSD_EFFECT_READS_THETA = 1u << 1,
        RSD_EFFECT_READS_THETA_XY = 1u << 2,
        RSD_EFFECT_READS_EDGE_DIST = 1u << 3,
        RSD_EFFECT_READS_NEAR_EDGE = 1u << 4,   /* near_edge_offset, near_edge_z, far_edge_z */
        RSD_EFFECT_READS_VISIBLE_RIGHT = 1u << 5,
        RSD_EFFECT_READS_PROJECTOR_LIT = 1u << 6,
        RSD_EFFECT_READS_LUMA = 1u << 7,
        RSD_EFFECT_READS_IR = 1u << 8,
        RSD_EFFECT_READS_TEXTURE = 1u << 9,
        RSD_EFFECT_READS_HIGHLIGHT = 1u << 10,
        RSD_EFFECT_READS_UV = 1u << 11,
        RSD_EFFECT_READS_BORDER = 1u << 12,
        RSD_EFFECT_READS_GT_MEASURED = 1u << 13,
};

/* What an effect sees for one pixel. */
typedef struct rsd_effect_ctx {
        const rsd_noise_camera *cam;
        const rsd_pixel_features *f;
        double z;       /* m, > 0 */
        double fB;      /* f_x·B, px·m */
        double d;       /* disparity f_x·B/z, px */
} rsd_effect_ctx;

/* Per-pixel prediction. Effects accumulate into the first block (use the rsd_pred_add_*
 * helpers); rsd_pixel_pred_finish() fills the second. */
typedef struct rsd_pixel_pred {
        /* accumulators */
        double keep;        /* Π(1 − p_k) */
        double var_d;       /* Σ σ_d,k², px² */
        double bias_d;      /* Σ b_d,k, px */
        double disp_grid;   /* disparity grid, px; 0 = continuous */
        double var_grid;    /* the grid's variance g²/12, px² (not drawn as Gaussian noise) */
        double w_alt;       /* mixture weight of the other surface */
        double w_fly;       /* mixture weight of uniform-in-disparity in-between values */
        double d_alt;       /* the other surface's disparity, px */
        /* results */
        double p;           /* dropout probability */
        double sigma_d;     /* total disparity std √(var_d + var_grid), px */
        double sigma_z;     /* Gaussian depth std at the main component, m */
        double bias_z;      /* static depth bias of the main component, m */
        double mean_z;      /* expected valid depth, mixture and 2nd-order 1/d terms included, m */
        double std_z;       /* std of valid depth including the mixture, m */
} rsd_pixel_pred;

void rsd_pixel_pred_init(rsd_pixel_pred *p);
void rsd_pred_add_dropout(rsd_pixel_pred *p, double p_k);
void rsd_pred_add_var_d(rsd_pixel_pred *p, double var_d);
void rsd_pred_add_sigma_z(rsd_pixel_pred *p, const rsd_effect_ctx *c, double sigma_z);
void rsd_pred_add_bias_d(rsd_pixel_pred *p, double b_d);
void rsd_pixel_pred_finish(rsd_pixel_pred *p, const rsd_effect_ctx *c);
/* The prediction split by a band of ±band_px around the clean disparity c->d (the same split
 * the measured statistics get, stats.h rsd_stats_acc_set_reference): *q the probability that a
 * valid return falls outside the band (a flip to the other surface, an in-between value far
 * from both, a Gaussian tail), *v_in the depth variance of the returns inside it (m², the
 * main component's Gaussian truncated to the band, plus whatever of the mixture falls inside).
 * After rsd_pixel_pred_finish(). -EINVAL when band_px <= 0 or the prediction has no valid
 * component. */
int rsd_pixel_pred_band(const rsd_pixel_pred *p, const rsd_effect_ctx *c, double band_px, double *q,
                        double *v_in);

/* One parameter; def/lo/hi are indexed by rsd_noise_camera_kind. */
typedef struct rsd_effect_param {
        const char *name;       /* short name; full name "<effect_id>.<name>" */
        const char *unit;
        const char *doc;        /* meaning and the source of the default, with its tag */
        double def[RSD_NOISE_CAMERA_COUNT];
        double lo[RSD_NOISE_CAMERA_COUNT];
        double hi[RSD_NOISE_CAMERA_COUNT];
} rsd_effect_param;

enum {
        RSD_CHANNEL_DROPOUT = 1u << 0,
        RSD_CHANNEL_NOISE = 1u << 1,
        RSD_CHANNEL_BIAS = 1u << 2,
        RSD_CHANNEL_MIXTURE = 1u << 3,
};

typedef struct rsd_effect_desc {
        const char *id;         /* stable */
        const char *cause;      /* one sentence, shown to users */
        const char *status;     /* confidence of form and values */
        const rsd_effect_param *params;
        int n_params;
        unsigned features;      /* RSD_EFFECT_READS_* read */
        unsigned channels;      /* RSD_CHANNEL_* written */
        bool baseline;          /* a naive baseline, not a physical effect */
        void (*predict)(const rsd_effect_ctx *c, const double *params, rsd_pixel_pred *inout);
} rsd_effect_desc;

/* The library. */
int rsd_effect_count(void);
const rsd_effect_desc *rsd_effect_at(int i);
/* 0 and *ret, or -ENOENT. */
int rsd_effect_lookup(const char *id, const rsd_effect_desc **ret);

/* ---- model ---- */
typedef struct rsd_noise_model rsd_noise_model;

/* Effects by id with the camera's defaults. -ENOENT on an unknown id, -EEXIST on a duplicate,
 * -EINVAL on n_ids < 0, -ENOMEM. */
int rsd_noise_model_new(rsd_noise_camera_kind cam, const char *const *ids, int n_ids,
                        rsd_noise_model **ret);
/* The model a user starts from (rsdctl model create without --effects). */
#define RSD_NOISE_DEFAULT_EFFECTS "axial_noise,invalid_band,occlusion_shadow,random_dropout"

/* Same from "id,id,..." (spaces ignored; empty list is a model with no effects; the token
 * "default" stands for RSD_NOISE_DEFAULT_EFFECTS). */
int rsd_noise_model_new_from_list(rsd_noise_camera_kind cam, const char *list, rsd_noise_model **ret);
void rsd_noise_model_free(rsd_noise_model *m);

rsd_noise_camera_kind rsd_noise_model_camera(const rsd_noise_model *m);
int rsd_noise_model_n_effects(const rsd_noise_model *m);
const rsd_effect_desc *rsd_noise_model_effect(const rsd_noise_model *m, int i);
bool rsd_noise_model_has_effect(const rsd_noise_model *m, const char *id);

/* Parameters, flattened in effect order then parameter order. */
int rsd_noise_model_n_params(const rsd_noise_model *m);
/* Full name of parameter i into buf ("axial_noise.s"); -EINVAL on bad i, -ENOBUFS if short. */
int rsd_noise_model_param_name(const rsd_noise_model *m, int i, char *buf, size_t n);
/* Descriptor and bounds for this model's camera; any out pointer may be NULL. */
int rsd_noise_model_param_info(const rsd_noise_model *m, int i, const rsd_effect_param **desc,
                               double *def, double *lo, double *hi);
/* Index of "<effect_id>.<param>", or -ENOENT. */
int rsd_noise_model_param_index(const rsd_noise_model *m, const char *name);
int rsd_noise_model_get_param(const rsd_noise_model *m, const char *name, double *ret);
/* -ENOENT unknown name; -ERANGE outside [lo, hi] or not finite (value unchanged). */
int rsd_noise_model_set_param(rsd_noise_model *m, const char *name, double value);
/* "name=value,name=value"; applies all or nothing. -EINVAL on syntax. */
int rsd_noise_model_set_overrides(rsd_noise_model *m, const char *list);
/* Reset every parameter to the camera default. */
void rsd_noise_model_reset_defaults(rsd_noise_model *m);

/* For an optimizer: n must equal rsd_noise_model_n_params() (else -EINVAL). set_vector checks
 * every bound first and changes nothing on -ERANGE. bounds_vector: lo/hi may be NULL. */
int rsd_noise_model_params_vector(const rsd_noise_model *m, double *out, int n);
int rsd_noise_model_set_vector(rsd_noise_model *m, const double *v, int n);
int rsd_noise_model_bounds_vector(const rsd_noise_model *m, double *lo, double *hi, int n);

/* Predict one pixel. The depth is f->z. -EINVAL on z <= 0/NaN or bad camera
 * (fx <= 0, B <= 0). only_effect >= 0 restricts the prediction to that effect of the model
 * (for ablations and per-effect plots); -1 uses all. */
int rsd_noise_model_predict(const rsd_noise_model *m, const rsd_noise_camera *cam,
                            const rsd_pixel_features *f, int only_effect, rsd_pixel_pred *ret);

/* Sample one noisy Z16 frame (0 = dropout). clean: width×height depth in metres, row-major
 * (<= 0 or NaN: no ground truth, output 0); feat: one per pixel (its z is replaced by the clean
 * depth). Deterministic for (model, inputs, seed); use a different seed per frame. The
 * per-pixel random stream is keyed by (seed, pixel index), so a pixel's value does not depend
 * on the others. -EINVAL on bad arguments. The same as rsd_noise_plan_new + _sample + _free. */
int rsd_noise_model_sample(const rsd_noise_model *m, const rsd_noise_camera *cam,
                           const float *clean, const rsd_pixel_features *feat, uint64_t seed,
                           uint16_t *out);

/* A model's draw parameters on one scene, per pixel (dropout probability, disparity, its
 * spread and grid, the mixture): all that sampling computes before it draws, and none of it
 * depends on the seed. A stream of frames of one scene builds the plan once (the effects run
 * per pixel) and then only draws: 16 bytes per pixel, plus 16 per mixture pixel. */
typedef struct rsd_noise_plan rsd_noise_plan;
int rsd_noise_plan_new(const rsd_noise_model *m, const rsd_noise_camera *cam, const float *clean,
                       const rsd_pixel_features *feat, rsd_noise_plan **ret);
/* Draws rows [row0, row1) of the frame for seed into out, a whole frame's buffer; several
 * threads may draw disjoint rows of one plan. The frame is rsd_noise_model_sample's. */
int rsd_noise_plan_sample(const rsd_noise_plan *p, uint64_t seed, int row0, int row1, uint16_t *out);
/* The same frame in metres (Z16 value × depth scale, 0 = dropout) and its validity (1 where
 * depth > 0), written straight into a consumer's buffers. */
int rsd_noise_plan_sample_metres(const rsd_noise_plan *p, uint64_t seed, int row0, int row1, float *depth,
                                 uint8_t *valid);
size_t rsd_noise_plan_bytes(const rsd_noise_plan *p);
void rsd_noise_plan_free(rsd_noise_plan *p);
