/* Simulated D415/D435: procedural indoor scenes, a ray caster, and the depth-noise effects.
 *
 * Pure code (no libuv, no globals that change after start-up), so everything here can be
 * unit tested and reused offline.  The pipeline is:
 *
 *   scene (seed, index) or hand-built ──ray cast──▶ rsd_sim_render geometry pass
 *        (z, incidence, disparity gradient, NIR albedo, gloss, occlusion mask, clean RGB)
 *   ──rsd_sim_render_effects()──▶ static per-pixel disparity, σ_d and dropout probability
 *   ──rsd_sim_synthesize(frame seed)──▶ one noisy Z16 + RGB8 frame (cheap, per frame)
 *
 * Coordinates: camera frame x right, y down, z forward (the rectified left imager); the world
 * frame has the same handedness with y down, i.e. gravity along +y and the floor at y = 0
 * in procedural scenes.  The right imager sits at (+B, 0, 0) in camera coordinates. */
#pragma once
#include <errno.h>
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "common/util.h"

typedef enum rsd_sim_model {
        RSD_SIM_D435,
        RSD_SIM_D415,
        _RSD_SIM_MODEL_MAX,
        _RSD_SIM_MODEL_INVALID = -EINVAL,
} rsd_sim_model;

const char *rsd_sim_model_to_string(rsd_sim_model m);
rsd_sim_model rsd_sim_model_from_string(const char *s);   /* "D435"/"D415", case-insensitive */
double rsd_sim_model_baseline_m(rsd_sim_model m);          /* 0.050 / 0.055 */
/* Datasheet depth HFOV: D435 87° (16:9) / 75° (4:3), D415 65° / 50°. Modes narrower
 * than 3:2 count as 4:3, since the 4:3 modes crop the imager horizontally. */
double rsd_sim_model_hfov_deg(rsd_sim_model m, int width, int height);

/* Pinhole geometry of one depth mode. */
typedef struct rsd_sim_view {
        int width, height;
        double fx, fy, cx, cy;
        double baseline_m;
        double depth_scale;        /* metres per Z16 unit */
} rsd_sim_view;

/* f_x = W/2 / tan(HFOV/2), square pixels, principal point at the image centre,
 * depth_scale 0.001. */
void rsd_sim_view_init(rsd_sim_view *v, rsd_sim_model m, int width, int height);
/* Moves the principal point by a small per-unit offset derived from unit_seed (at most
 * ±0.4% of the size), as real units differ; the same seed gives the same offset in every mode. */
void rsd_sim_view_apply_unit_offset(rsd_sim_view *v, uint64_t unit_seed);
static inline double rsd_sim_view_fb(const rsd_sim_view *v) {
        return v->fx * v->baseline_m;   /* px·m: disparity d = fB/z */
}

/* ---- Scenes ------------------------------------------------------------------------ */

typedef struct rsd_sim_material {
        float albedo[3];      /* linear RGB reflectance of a plain patch */
        float ir_albedo;      /* reflectance at 850 nm; drives low_albedo_dropout */
        float gloss;          /* specular strength, 0 = matte */
        float shininess;      /* Blinn-Phong exponent of the highlight */
        /* Patchwork: the surface is tiled in squares of patch_m metres, each with its own
         * brightness and tint; dark_frac of them are very dark (albedo ×0.06, NIR ×0.08) and
         * glossy_frac of them glossy. patch_m = 0: uniform surface. */
        float patch_m;
        float dark_frac, glossy_frac;
        uint32_t seed;
} rsd_sim_material;

/* A matte, uniform material with NIR albedo = luminance. */
void rsd_sim_material_init(rsd_sim_material *m, float r, float g, float b);

typedef struct rsd_sim_scene rsd_sim_scene;

/* An empty scene: camera at the origin looking along +z (world = camera frame), light at
 * the camera, ambient 0.2. Add primitives to build a test scene. */
int rsd_sim_scene_new(rsd_sim_scene **ret);
/* A room (floor, ceiling, four walls, far wall 4.5–7.5 m away) with 3–6 boxes, 1–3
 * cylinders and usually a slanted board, placed 0.55–4 m from the camera; patchwork albedo
 * with dark and glossy patches; one dark and one glossy object; camera 0.9–1.5 m high,
 * pitched down 6–20°, yawed ±22°. No room corner is deeper than 9.3 m (the far wall moves
 * in if needed), so every visible depth lies in 0.3–9.3 m. Deterministic in (seed, index),
 * independent of compiler and optimisation level. */
int rsd_sim_scene_new_procedural(uint64_t seed, uint32_t index, rsd_sim_scene **ret);
rsd_sim_scene *rsd_sim_scene_free(rsd_sim_scene *s);   /* NULL-safe, returns NULL */

/* Camera pose in the world: position, yaw about +y (positive turns right), pitch about x
 * (positive looks down). */
void rsd_sim_scene_set_camera(rsd_sim_scene *s, const double pos[3], double yaw, double pitch);
/* Point light: irradiance power/d² on a surface facing it; ambient is added to every surface. */
void rsd_sim_scene_set_light(rsd_sim_scene *s, const double pos[3], double power, double ambient);

/* Primitives, world coordinates. Return 0 or -ENOMEM / -E2BIG (over 256 primitives) / -EINVAL. */
int rsd_sim_scene_add_plane(rsd_sim_scene *s, const double point[3], const double normal[3],
                            const rsd_sim_material *m);
/* An oriented box: centre, half extents along its own axes, yaw about y, then pitch about x. */
int rsd_sim_scene_add_box(rsd_sim_scene *s, const double center[3], const double half[3],
                          double yaw, double pitch, const rsd_sim_material *m);
/* A vertical (y axis) cylinder with caps. */
int rsd_sim_scene_add_cylinder(rsd_sim_scene *s, const double center[3], double radius,
                               double half_height, const rsd_sim_material *m);
int rsd_sim_scene_add_sphere(rsd_sim_scene *s, const double center[3], double radius,
                             const rsd_sim_material *m);
size_t rsd_sim_scene_count(const rsd_sim_scene *s);

/* An extra sphere given in camera coordinates, for disturbances (a moving object). It
 * occludes and is occluded like everything else but casts no light shadow. */
typedef struct rsd_sim_sphere {
        double center[3];
        double radius;
        rsd_sim_material material;
} rsd_sim_sphere;

/* The motion disturbance: a sphere 1.1 m in front of the camera crossing the view from left
 * to right at image-centre height; progress in [0, 1] (centre at the left image edge at 0
 * and the right edge at 1). */
void rsd_sim_motion_sphere(const rsd_sim_view *v, double progress, rsd_sim_sphere *ret);

/* ---- Effects ----------------------------------------------------------------------- */

/* The left IR image (rsd_sim_synthesize_ir): one observation of the same render the depth
 * comes from, 8-bit, with the emitter on. For a pixel of NIR albedo a, |cos θ| c, depth z:
 *   DN = clamp(ambient·a·gain + projector·a·c/(z/1 m)² + gloss·specular·c^n + noise, 0, 255),
 * noise N(0, read² + shot·DN_clean) per pixel and frame. gain is the room-light gain of the
 * frame (lighting disturbances dim the room, not the projector). */
typedef struct rsd_sim_ir_params {
        double ambient_dn;         /* 120: room NIR alone puts a white wall near half scale */
        double projector_dn;       /* 220: a white surface facing the projector at 1 m; 1/z² from it.
                                    * With ambient, albedo 0.5 at 1–2 m gives ~85–160 DN. The
                                    * exposure is fixed (no auto-exposure): matte NIR albedo
                                    * >= 0.7 closer than ~1 m reaches full scale too */
        double specular_dn;        /* 3000: the mirror return of the projector (next to the imager)
                                    * off a gloss-1 surface facing the camera: far above full scale,
                                    * so glossy surfaces within ~25–35° of facing saturate */
        double specular_n;         /* 20: lobe width, the same as the specular dropout's k */
        double read_dn;            /* 1.5: read noise of the global-shutter imager, DN */
        double shot;               /* 0.1 DN per DN: shot noise variance at ~10 e⁻ per DN */
        double exposure;           /* 1: scales the signal (not the noise model's DN); set per
                                    * scene by rsd_sim_ir_auto_exposure */
} rsd_sim_ir_params;

void rsd_sim_ir_params_init(rsd_sim_ir_params *p);      /* the defaults above */
/* The noise-free, unclamped DN of one pixel (z <= 0: nothing there, 0). */
double rsd_sim_ir_clean_dn(const rsd_sim_ir_params *p, double ir_albedo, double cos_inc, double z,
                           double gloss, double gain);

/* Named parameters of the noise effects (design note effects.md §2: <effect>_<param>).
 * Dropout hazards combine as p = 1 − Π(1 − p_k); disparity noise adds in quadrature. */
typedef struct rsd_sim_effects {
        double axial_noise_s;              /* px, σ_d; σ_z = z²·s/(fB). 0.08 */
        double incidence_angle_c_w;        /* px; σ_d² += (c_w·|∂d/∂u|)². 0.25; 0 = off */
        double quantization_step_px;       /* disparity grid, 1/32 px; 0 = off (Z16 still rounds) */
        bool invalid_band;                 /* u < fB/z + margin is invalid. true */
        double invalid_band_margin_px;     /* 0 */
        double occlusion_shadow_p;         /* pixels hidden from the right imager. 1.0 */
        double random_dropout_p;           /* i.i.d. per pixel and frame. 0.003 */
        /* low_albedo_dropout on I = ir_albedo·cosθ·(1 m/z)²: p = 1/(1 + (I/i50)^slope),
         * and σ_d × min(noise_max, max(1, √(noise_iref/I))). i50 = 0 turns both off. */
        double low_albedo_i50;             /* 0.004 */
        double low_albedo_slope;           /* 2.5 */
        double low_albedo_noise_iref;      /* 0.03 */
        double low_albedo_noise_max;       /* cap of that factor: 8 */
        /* grazing_dropout p = logistic((θ − θ0)/w). w = 0: off */
        double grazing_theta0_deg;         /* 75 */
        double grazing_width_deg;          /* 3 */
        /* specular_dropout p = p_max·gloss·cos(θ)^k (projector next to the imager, so the
         * lobe peaks on surfaces facing the camera). p_max = 0: off */
        double specular_p_max;             /* 0.5 */
        double specular_k;                 /* 20 */
        /* range_limit: invalid beyond max_m or above the disparity search range (MinZ). */
        double range_max_m;                /* 10 */
        double range_disparity_max_px;     /* 126 (disparity shift 0) */
        /* colour sensor noise, DN on RGB8: σ = √(read² + shot·value) */
        double color_noise_read_dn;        /* 1.0 */
        double color_noise_shot;           /* 0.06 */
        rsd_sim_ir_params ir;              /* the IR image, rsd_sim_ir_params_init */
} rsd_sim_effects;

void rsd_sim_effects_init(rsd_sim_effects *e);            /* the defaults above */
/* Only axial noise (s = 0.08, no quantisation) and the deterministic geometry effects
 * (band, occlusion, range): for tests against the closed-form numbers. */
void rsd_sim_effects_init_minimal(rsd_sim_effects *e);

/* The effects, one small function each; p_* return a probability, sigma_* a σ_d in px. */
double rsd_sim_effect_low_albedo_p(const rsd_sim_effects *e, double ir, double cos_inc, double z);
double rsd_sim_effect_low_albedo_noise_factor(const rsd_sim_effects *e, double ir, double cos_inc, double z);
double rsd_sim_effect_grazing_p(const rsd_sim_effects *e, double cos_inc);
double rsd_sim_effect_specular_p(const rsd_sim_effects *e, double gloss, double cos_inc);
double rsd_sim_effect_incidence_sigma_d(const rsd_sim_effects *e, double dgrad);
bool rsd_sim_effect_in_band(const rsd_sim_effects *e, double u, double disparity);
bool rsd_sim_effect_out_of_range(const rsd_sim_effects *e, double z, double disparity);

/* ---- Renders ----------------------------------------------------------------------- */

enum {  /* rsd_sim_render.mask bits */
        RSD_SIM_PIX_HIT      = 1u << 0, /* a surface is there (else z = 0) */
        RSD_SIM_PIX_OCCLUDED = 1u << 1, /* hidden from the right imager: occlusion shadow */
        RSD_SIM_PIX_BAND     = 1u << 2, /* in the left invalid band (effects pass) */
        RSD_SIM_PIX_RANGE    = 1u << 3, /* outside the measurable range (effects pass) */
        RSD_SIM_PIX_DARK     = 1u << 4, /* dark patch or dark material (albedo < 0.08) */
        RSD_SIM_PIX_GLOSSY   = 1u << 5, /* glossy surface */
        RSD_SIM_PIX_EXTRA    = 1u << 6, /* the extra (disturbance) sphere */
};

typedef struct rsd_sim_rect {
        int x, y, w, h;
} rsd_sim_rect;

/* Per-pixel buffers over rect (row-major, rect.w per row); normally rect is the whole view,
 * a smaller one re-renders the part a moving object touches. */
typedef struct rsd_sim_render {
        rsd_sim_view view;
        rsd_sim_rect rect;
        size_t n;                  /* rect.w·rect.h */
        size_t cap;                /* pixels allocated */
        /* geometry pass */
        float *z;                  /* metres along the optical axis; 0 where nothing was hit */
        float *cos_inc;            /* |cos θ| between normal and viewing ray */
        float *dgrad;              /* |∂d/∂u| on the surface, px per column (slant along the baseline) */
        float *ir;                 /* NIR albedo */
        float *gloss;
        uint8_t *mask;             /* RSD_SIM_PIX_* */
        uint8_t *color;            /* clean RGB8, 3 per pixel */
        /* effects pass (static for a scene) */
        float *disp;               /* clean disparity fB/z in px; 0 = never valid */
        float *sigma_d;            /* disparity noise σ, px */
        float *p_drop;             /* static dropout probability of the valid-able pixels */
        uint32_t *p_thresh;        /* p_drop·2³², what the per-frame pass compares against */
} rsd_sim_render;

/* rect NULL = the whole view. -EINVAL for an empty or out-of-view rect. */
int rsd_sim_render_new(const rsd_sim_view *v, const rsd_sim_rect *rect, rsd_sim_render **ret);
rsd_sim_render *rsd_sim_render_free(rsd_sim_render *r);  /* NULL-safe, returns NULL */
/* Re-targets r to another rect of its view (contents undefined until rendered), so a
 * scratch render can be reused per frame. -EINVAL outside the view, -ENOBUFS beyond cap. */
int rsd_sim_render_set_rect(rsd_sim_render *r, const rsd_sim_rect *rect);

/* Geometry pass: ray casts the scene (plus extra, if not NULL) into r. */
void rsd_sim_render_scene(rsd_sim_render *r, const rsd_sim_scene *s, const rsd_sim_sphere *extra);
/* Effects pass: the static part of every effect; sets BAND/RANGE bits, disp, sigma_d, p_*. */
void rsd_sim_render_effects(rsd_sim_render *r, const rsd_sim_effects *e);
/* Cheap re-render of r's rect with an extra sphere added to the scene base was rendered
 * from (base: the whole view, geometry and effects passes done): pixels the sphere covers
 * are cast in full, the others copy base and only test whether the sphere hides them from
 * the right imager; runs the effects pass where something changed. Gives the same result as
 * rsd_sim_render_scene(r, s, sp) + rsd_sim_render_effects(r, e). Returns the number of
 * pixels where the sphere itself is seen (0 when it is behind something), -EINVAL, -ENOMEM. */
int rsd_sim_render_overlay(rsd_sim_render *r, const rsd_sim_render *base, const rsd_sim_scene *s,
                           const rsd_sim_sphere *sp, const rsd_sim_effects *e);
/* The image rect an extra sphere can change (its projection, plus its occlusion shadow on
 * the left), clipped to the view; w = 0 if it is not in view. */
void rsd_sim_sphere_rect(const rsd_sim_view *v, const rsd_sim_sphere *sp, rsd_sim_rect *ret);

/* Per-frame pass: one noisy frame from r (geometry and effects passes done) into full-view
 * buffers depth (width·height Z16) and color (RGB8, may be NULL), writing only r->rect.
 * color_gain scales the colour values (lighting changes; 1 = as rendered). Byte-identical
 * for the same render, effects and frame_seed. */
void rsd_sim_synthesize(const rsd_sim_render *r, const rsd_sim_effects *e, uint64_t frame_seed,
                        double color_gain, uint16_t *depth, uint8_t *color);

/* Auto-exposure for a static scene: the exposure that keeps the brightest 0.5% of the
 * diffuse returns (room light and projector pattern, no specular lobe) at 230 DN, capped at
 * 1. A D4xx adjusts its exposure so near bright matte surfaces do not clip; the projector's
 * mirror return is ~10× full scale and still does (which is what specular dropout is). */
double rsd_sim_ir_auto_exposure(const rsd_sim_render *r, const rsd_sim_ir_params *p);
/* Per-frame pass of the left IR: Y8 into the full-view buffer ir (width·height), writing
 * only r->rect (geometry pass done; the effects pass is not needed). gain as color_gain.
 * Byte-identical for the same render, parameters and frame_seed; its stream is independent
 * of the depth and colour streams of the same frame_seed. */
void rsd_sim_synthesize_ir(const rsd_sim_render *r, const rsd_sim_ir_params *p, uint64_t frame_seed,
                           double gain, uint8_t *ir);

/* Fast N(0,1) (256-layer ziggurat) on the rsd_rng stream, exposed for tests. */
double rsd_sim_gauss(rsd_rng *rng);
