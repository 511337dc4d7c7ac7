/* Per-pixel features of a consolidated scene, for the noise model and its stratified
 * diagnostics (see /work/shared/design/effects.md §3).
 *
 * A pure library on plain buffers: inputs are arguments, nothing is global, functions
 * return 0 or a negative errno and leave ret_ outputs untouched on failure.
 *
 * Layout: every feature is one float32 plane of width·height, row-major; the planes are
 * contiguous, plane k starting at data + k·width·height (rsd_features_plane()). One type for
 * all planes means the stratifier can bin any feature with the same code, through the table
 * rsd_feature_info(). NaN marks "undefined here": a GT hole for the geometric features, no
 * colour or no IR for the photometric ones, a normal that could not be estimated. Binning
 * code must skip NaN and clamp finite values to the table's [lo, hi] (the end bins are open).
 *
 * Geometry: camera frame x right, y down, z forward; the depth frame is the rectified left
 * imager; the second imager sits at +baseline along x, so disparity d = fx·B/z px and a
 * pixel at column u appears at u − d in the second imager. */
#pragma once
#include <errno.h>
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define RSD_FEATURES_MAX_PIXELS (8192 * 8192)
/* Value of the edge distance and of the edge offset when there is no edge to measure to
 * (no edge in the image, resp. in the row): large and positive, so it falls into the "far
 * from any edge", non-shadow end bin. */
#define RSD_FEATURE_FAR 1e6f

typedef enum rsd_feature_id {
        RSD_FEAT_Z,                     /* m: proxy-GT depth */
        RSD_FEAT_DISPARITY,             /* px: fx·B/z */
        RSD_FEAT_SUBPIXEL_PHASE,        /* 1: frac(d), for subpixel_ripple */
        RSD_FEAT_BAND,                  /* px: u − fx·B/z; < 0 inside the left invalid band */
        RSD_FEAT_NORMAL_X,              /* 1: unit normal in the camera frame, facing the */
        RSD_FEAT_NORMAL_Y,              /*    camera (n·P < 0) */
        RSD_FEAT_NORMAL_Z,
        RSD_FEAT_THETA,                 /* deg, 0..90: angle between normal and viewing ray */
        RSD_FEAT_THETA_X,               /* deg, −90..90: slant along the baseline (about the
                                         * vertical axis of a frame aligned with the ray);
                                         * > 0 when the surface faces +x, i.e. depth grows
                                         * with u */
        RSD_FEAT_THETA_Y,               /* deg, −90..90: slant across it; > 0 when depth grows
                                         * with v (surface faces +y) */
        RSD_FEAT_EDGE_DIST,             /* px: Euclidean distance to the nearest depth-edge
                                         * pixel (0 on both sides of a jump) */
        RSD_FEAT_EDGE_OFFSET,           /* px, signed: column offset u − u_e to the nearest
                                         * horizontal depth jump in the row, where u_e is the
                                         * first column of the nearer surface; < 0: the edge
                                         * is to the right (left of a foreground object: the
                                         * occlusion-shadow side); 0 on the nearer surface's
                                         * border pixel */
        RSD_FEAT_EDGE_SIDE,             /* 1: +1 when the pixel is on the nearer surface of
                                         * that jump, −1 on the farther one, NaN if none */
        RSD_FEAT_VISIBLE,               /* 1: 1 seen by the second imager, 0 occluded */
        RSD_FEAT_PROJECTOR_LIT,         /* 1: the same test for the projector (signed
                                         * projector_baseline_m); NaN when that is 0 */
        RSD_FEAT_LUMA,                  /* 1, 0..1: linear-light Rec. 709 Y of the colour */
        RSD_FEAT_TEXTURE,               /* 1, 0..0.5: std of luma over the texture window */
        RSD_FEAT_HIGHLIGHT,             /* 1, 0..1: fraction of colour channel values in the
                                         * texture window >= saturation_level */
        RSD_FEAT_IR,                    /* 1, 0..1: IR / 255 */
        RSD_FEAT_IR_TEXTURE,            /* 1, 0..0.5: std of IR / 255 over the window */
        RSD_FEAT_IR_SATURATION,         /* 1, 0..1: fraction of IR >= saturation_level */
        RSD_FEAT_COLUMN,                /* px: u */
        RSD_FEAT_ROW,                   /* px: v */
        RSD_FEAT_BORDER_DIST,           /* px: min(u, v, W−1−u, H−1−v) */
        RSD_FEAT_FOV_ANGLE,             /* deg: atan of the normalized radius */
        RSD_FEAT_GT_CLASS,              /* 1: rsd_pixel_class (0 hole, 1 measured, 2 filled) */
        _RSD_FEAT_MAX,
        _RSD_FEAT_INVALID = -EINVAL,
} rsd_feature_id;

typedef struct rsd_feature_info_t {
        const char *name;               /* stable id: "z", "theta_x", "edge_offset", ... */
        const char *unit;               /* "m", "px", "deg", "1" */
        float lo, hi;                   /* binning range; values outside go to end bins */
        int n_bins;                     /* suggested bin count over [lo, hi] */
        bool categorical;               /* integer levels (visible, gt_class): one bin each */
        const char *description;
} rsd_feature_info_t;

/* NULL when id is out of range. */
const rsd_feature_info_t *rsd_feature_info(rsd_feature_id id);
const char *rsd_feature_id_to_string(rsd_feature_id id);
rsd_feature_id rsd_feature_id_from_string(const char *s);     /* -EINVAL when unknown */

typedef struct rsd_features_params {
        /* Depth edge between 4-neighbours a, b: |z_a − z_b| > edge_rel_jump·min(z_a, z_b)
         * and |d_a − d_b| > edge_min_disp_px. Relative depth change equals relative
         * disparity change, so the first is a disparity-space test; the second keeps
         * noise-sized jumps at far range out. */
        double edge_rel_jump;           /* 0.05 */
        double edge_min_disp_px;        /* 0 */
        int normal_radius;              /* 2: tangents span up to ±2 px (a 5×5 support) */
        int texture_radius;             /* 3: 7×7, the matching-window size */
        int saturation_level;           /* 250 (DN of 255) */
        double projector_baseline_m;    /* 0 = no projector test; signed, along x */
} rsd_features_params;

void rsd_features_params_init(rsd_features_params *p);
int rsd_features_params_check(const rsd_features_params *p);  /* -EINVAL */

typedef struct rsd_features_input {
        int width, height;
        const float *depth_m;           /* proxy GT, metres; 0 or non-finite = hole */
        const uint8_t *pixel_class;     /* rsd_pixel_class per pixel; NULL: 1 where depth > 0 */
        const uint8_t *color;           /* packed RGB8 registered to depth, or NULL */
        const uint8_t *ir;              /* 8-bit left IR, pixel-aligned, or NULL */
        double fx, fy, cx, cy;          /* depth intrinsics, px */
        double baseline_m;              /* > 0: second imager at +B along x */
} rsd_features_input;

typedef struct rsd_features {
        int width, height;
        float *data;                    /* _RSD_FEAT_MAX planes of width·height */
} rsd_features;

static inline float *rsd_features_plane(const rsd_features *f, rsd_feature_id id) {
        return f->data + (size_t)id * (size_t)f->width * (size_t)f->height;
}

/* Computes every feature. p may be NULL (defaults). -EINVAL on bad sizes, intrinsics or
 * params, -ENOMEM. Free with rsd_features_free(). */
int rsd_features_compute(const rsd_features_input *in, const rsd_features_params *p,
                         rsd_features *ret);
void rsd_features_free(rsd_features *f);

/* Building blocks, exposed for the effects' samplers and for tests. */

/* Geometric shadow test for a viewpoint at baseline_m along x (either sign): out[i] = 1
 * when pixel i is seen from it, 0 when a nearer pixel of the same row hides it, NaN on
 * holes. For baseline > 0, u with d = fx·B/z is hidden when some u' > u has
 * u' − d' < u − d (scan right to left keeping the running minimum of u − d). */
int rsd_features_visibility(int width, int height, const float *depth_m, double fx,
                            double baseline_m, float *out);

/* Exact Euclidean distance transform (Felzenszwalb–Huttenlocher): out[i] = distance in px
 * from pixel i to the nearest pixel with mask != 0; RSD_FEATURE_FAR when the mask is
 * empty. */
int rsd_features_distance(int width, int height, const uint8_t *mask, float *out);

#ifdef __cplusplus
}
#endif
