/* The simulator's alternative ("misspecified") depth truth.
 *
 * The project fits a library of named noise effects (daemon/noise/) and diagnoses which one
 * is missing. Testing that diagnosis on frames sampled from the same library proves little,
 * so this module is a second, independent truth: its functional forms were designed from the
 * physics of an active-stereo camera WITHOUT looking at the library, and are deliberately
 * NOT the library's forms (nor those of sim_scene's built-in effects pass). The effect names
 * below only say which phenomenon is switched on, so a test can name what is hidden.
 *
 * Contract
 *   - Pure code: no libuv, no globals, no logging. Everything is computed from the clean
 *     render's own physical quantities (rsd_sim_render: z, cos_inc, ir, gloss, mask incl.
 *     RSD_SIM_PIX_OCCLUDED, clean colour) — never from feature code in daemon/noise.
 *   - rsd_sim_alt_plan_new() builds the static per-pixel parameters of a render (the scene is
 *     static) and is the expensive part (~4 ms at 424x240, ~15 ms at 848x480); run it off
 *     the loop thread. A frame then costs ~0.6 ms / ~2.2 ms. The plan copies what it needs: the render may be freed afterwards.
 *   - rsd_sim_alt_plan_draw() draws one frame from (plan, frame seed): each pixel's draws come
 *     from a counter-based hash of (seed, pixel index) only, so frames are byte-identical for
 *     the same plan and seed, independent of threads, and rows may be drawn in any split. A
 *     plan is read-only while drawing: several threads may draw from one plan at once.
 *   - The caller owns everything it passes; the plan is owned by the caller of _new and
 *     released with rsd_sim_alt_plan_free() (NULL-safe).
 *   - Functions return 0 or a negative errno; on failure outputs are untouched.
 *
 * Geometry: fB = fx·baseline (px·m), clean disparity d0 = fB/z, pixel column u, θ the angle
 * of incidence (cos θ = cos_inc), I = ir·cos θ/(z/1 m)² the received projector signal.
 * Output: Z16 in the render's depth_scale (rounded, 0 = no depth).
 *
 * The forms (strengths: the rsd_sim_alt_params defaults, in brackets)
 *
 *   base — always on ("default"): the camera is slightly different from the library's
 *   everywhere:
 *     disparity noise   σ_b = s0·(1 + a·z)                       [s0 0.06 px, a 0.1 /m]
 *                       (not constant in disparity: the pattern's contrast falls with range)
 *     left band         with m = u − d0, the margin from the geometric edge fB/z:
 *                       p = 1 for m < M − w, 0 for m > M + w, a raised-cosine ramp between
 *                       (the correlation window needs support)       [M 3 px, w 1.5 px]
 *     search range      d0 > d_max is invalid                          [d_max 126 px]
 *     occlusion shadow  RSD_SIM_PIX_OCCLUDED pixels are invalid; pixels at Chebyshev
 *                       distance k = 1..K from a shadow pixel drop with p = p1·q^(k−1)
 *                       (the window straddles the shadow)      [p1 0.5, q 0.35, K 2]
 *     random dropout    i.i.d. per pixel and frame                           [0.004]
 *     no disparity quantisation; Z16 rounds to the nearest unit (mm).
 *
 *   low_albedo_dropout — the return signal is too weak:
 *                       p = 1 − exp(−(I0/I)^k) (a Weibull knee, not a logistic)
 *                       σ × min(f_max, √(1 + I_n/I)) on the pixels that stay valid
 *                                                [I0 0.005, k 2, I_n 0.01, f_max 4]
 *   grazing_dropout — a bundle, from t = tan θ (the pattern's stretch on the surface):
 *                       p = 1 − exp(−(t/t0)^k)                  [t0 tan 74° = 3.49, k 3]
 *                       σ_g = min(σ_gmax, c·t^e), added in quadrature to σ on the pixels
 *                       that stay valid                     [c 0.02 px, e 1.5, σ_gmax 1 px]
 *   edge_flying_pixels — depth discontinuities found in the render's z: 4-neighbours a, b
 *                       with |z_a − z_b| > max(r·min(z_a, z_b), j_min) [r 0.08, j_min 0.04 m].
 *                       A pixel at distance δ (px, to the nearest such edge's midpoint,
 *                       δ ≤ R) reads, each frame anew with probability
 *                       p = clamp(p0 − g·(δ − ½), 0, 1), a depth drawn uniformly between
 *                       that edge's near and far surface depths (no other noise), else its
 *                       own noisy depth                      [p0 0.75, g 0.25 /px, R 2.5 px]
 *   range_limit — a constant hazard per metre beyond z0:
 *                       p = 1 − exp(−(z − z0)/L) for z > z0      [z0 3.5 m, L 4 m]
 *   specular_dropout — glossy surfaces facing the camera (the projector sits next to the
 *                       imager) are washed out; a flat-topped lobe with compact support:
 *                       lobe = cos²(π/2·θ/θc) for θ < θc, else 0;
 *                       p = 1 − exp(−κ·gloss·lobe)                  [κ 3, θc 35°]
 *   textureless_dropout — little passive texture in the clean colour image: σ_Y, the local
 *                       standard deviation of luma (0.299R + 0.587G + 0.114B, DN) in a
 *                       (2h+1)² box; p = p_max·(1 − (σ_Y/σ0)²)² for σ_Y < σ0, else 0
 *                       (a biweight knee). The draw is shared by blocks of b×b pixels
 *                       (grid shifted per frame): the matcher loses blobs, not pixels
 *                                                     [h 3, σ0 2.5 DN, p_max 0.2, b 4]
 *
 * Composition (as a camera would, not 1 − Π over everything):
 *   signal   p_sig   = 1 − (1 − p_low_albedo)(1 − p_range)   (independent signal losses)
 *   matcher  p_match = max(p_grazing, p_specular)  (one confidence test; the worst cause)
 *   static   p = 1 − (1 − p_rand)(1 − p_band)(1 − p_shadow)(1 − p_sig)(1 − p_match),
 *            one uniform per pixel and frame;
 *   textureless: a second, block-shared uniform; edge flying: a third, on the pixels that
 *            survived both;
 *   σ_d = √((σ_b·f_albedo)² + σ_g²); d = d0 + σ_d·N(0,1); d ≤ 0 or d > d_max → 0;
 *   Z16 = round(fB/d / depth_scale), 0 if ≥ 65536. */
#pragma once
#include <stddef.h>
#include <stdint.h>

#include "daemon/device/sim_scene.h"

/* The hidden effects, by the library's effect ids (the base is always on). */
enum {
        RSD_SIM_ALT_LOW_ALBEDO  = 1u << 0,   /* "low_albedo_dropout" */
        RSD_SIM_ALT_GRAZING     = 1u << 1,   /* "grazing_dropout" */
        RSD_SIM_ALT_EDGE_FLYING = 1u << 2,   /* "edge_flying_pixels" */
        RSD_SIM_ALT_RANGE       = 1u << 3,   /* "range_limit" */
        RSD_SIM_ALT_SPECULAR    = 1u << 4,   /* "specular_dropout" */
        RSD_SIM_ALT_TEXTURELESS = 1u << 5,   /* "textureless_dropout" */
        RSD_SIM_ALT_ALL         = (1u << 6) - 1,
};

/* The strengths of every form, in one place (see the header comment for the formulas). */
typedef struct rsd_sim_alt_params {
        /* base */
        double noise_s0_px;            /* 0.06 */
        double noise_a_per_m;          /* 0.1 */
        double band_margin_px;         /* 3 */
        double band_soft_px;           /* 1.5 (half-width of the ramp; 0 = hard edge) */
        double disparity_max_px;       /* 126 */
        double shadow_spread_p1;       /* 0.5 */
        double shadow_spread_q;        /* 0.35 */
        int shadow_spread_px;          /* 2 (0..8) */
        double random_p;               /* 0.004 */
        /* low_albedo_dropout */
        double albedo_i0;              /* 0.005 */
        double albedo_k;               /* 2 */
        double albedo_noise_i;         /* 0.01 */
        double albedo_noise_max;       /* 4 */
        /* grazing_dropout */
        double grazing_tan0;           /* tan 74° */
        double grazing_k;              /* 3 */
        double grazing_noise_c_px;     /* 0.02 */
        double grazing_noise_e;        /* 1.5 */
        double grazing_noise_max_px;   /* 1 */
        /* edge_flying_pixels */
        double edge_rel_jump;          /* 0.08 */
        double edge_min_jump_m;        /* 0.04 */
        double edge_p0;                /* 0.75 */
        double edge_p_slope;           /* 0.25 per px */
        double edge_radius_px;         /* 2.5 (0.5..8) */
        /* range_limit */
        double range_z0_m;             /* 3.5 */
        double range_len_m;            /* 4 */
        /* specular_dropout */
        double specular_kappa;         /* 3 */
        double specular_theta_c_deg;   /* 35 */
        /* textureless_dropout */
        int texture_half_px;           /* 3: a 7x7 box (1..16) */
        double texture_sigma0_dn;      /* 2.5 */
        double texture_p_max;          /* 0.2 */
        int texture_block_px;          /* 4 (1..64) */
} rsd_sim_alt_params;

void rsd_sim_alt_params_init(rsd_sim_alt_params *p);   /* the defaults above */
/* 0, or -EINVAL if a strength is outside its meaningful range (probabilities in [0, 1],
 * scales > 0, the pixel radii as noted). */
int rsd_sim_alt_params_check(const rsd_sim_alt_params *p);

/* A comma-separated list of effect ids ("default" = the base alone, allowed anywhere; blanks
 * around items are ignored; NULL or "" = the base) into RSD_SIM_ALT_* bits. -ENOENT for an
 * unknown id, -EEXIST for a duplicate, -EINVAL for an empty item; errbuf (may be NULL) gets a
 * sentence naming the item. *ret is untouched on failure. */
int rsd_sim_alt_parse_effects(const char *list, unsigned *ret, char *errbuf, size_t errlen);
/* The id of one RSD_SIM_ALT_* bit, NULL for anything else. */
const char *rsd_sim_alt_effect_id(unsigned bit);
/* "default[,id...]" in canonical order into buf. -ENOBUFS if it does not fit. */
int rsd_sim_alt_format_effects(unsigned effects, char *buf, size_t n);

typedef struct rsd_sim_alt_plan rsd_sim_alt_plan;

/* The static per-pixel parameters of r (geometry pass done; r must cover its whole view)
 * under effects (RSD_SIM_ALT_* bits) with params p (NULL = defaults). -EINVAL for a partial
 * render, unknown bits or out-of-range params, -ENOMEM. */
int rsd_sim_alt_plan_new(const rsd_sim_render *r, unsigned effects, const rsd_sim_alt_params *p,
                         rsd_sim_alt_plan **ret);
rsd_sim_alt_plan *rsd_sim_alt_plan_free(rsd_sim_alt_plan *plan);   /* NULL-safe, returns NULL */

/* Rows [row0, row1) of one frame into depth (a full view: width·height Z16, row-major).
 * -EINVAL for a bad row range. */
int rsd_sim_alt_plan_draw(const rsd_sim_alt_plan *plan, uint64_t frame_seed, int row0, int row1,
                          uint16_t *depth);

/* What the plan holds for one pixel, for tests and diagnostics. */
typedef struct rsd_sim_alt_pixel {
        double p_static;     /* dropout probability of the per-pixel draw (1 = never valid) */
        double p_texture;    /* of the block-shared textureless draw */
        double sigma_d;      /* disparity noise σ_d, px */
        double disparity;    /* d0 = fB/z, px (0 where never valid) */
        double p_fly;        /* flying-pixel probability (0 = not near an edge) */
        double z_near, z_far;/* the edge's surfaces, m (0 if p_fly = 0) */
} rsd_sim_alt_pixel;

/* -EINVAL outside the view. */
int rsd_sim_alt_plan_get_pixel(const rsd_sim_alt_plan *plan, int u, int v, rsd_sim_alt_pixel *ret);
