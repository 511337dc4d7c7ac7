/* The simulated D415/D435 behind the rsd_camera interface.
 *
 * Renders a procedural indoor scene once per start() (sim_scene.h), then per frame adds
 * depth noise and dropout and colour sensor noise, paced by a libuv timer at the mode's fps.
 * Frames are reproducible: the same seed, scene index and frame index give byte-identical
 * frames. Scripted disturbances (frame indices count from each start()) let tests exercise
 * motion and lighting rejection and unplug handling. */
#pragma once
#include <stdbool.h>
#include <stdint.h>
#include <uv.h>

#include "daemon/device/camera.h"
#include "daemon/device/sim_scene.h"
#include "daemon/device/sim_truth_alt.h"

#define RSD_SIM_MAX_DISTURBANCES 32

typedef enum rsd_sim_disturbance_type {
        RSD_SIM_DISTURB_MOTION,    /* motion@START+COUNT: a sphere crosses the view left to right;
                                    * frames where it is hidden behind something are not flagged */
        RSD_SIM_DISTURB_LIGHTING,  /* lighting@START+COUNT[:GAIN]: colour values × GAIN (default
                                    * lighting_gain; 0 ≈ light off); depth unchanged */
        RSD_SIM_DISTURB_DROP,      /* drop@START+COUNT: frames lost on the way (sequence skips) */
        RSD_SIM_DISTURB_UNPLUG,    /* unplug@N[:MS]: at frame N the stream ends, DETACHED fires,
                                    * ATTACHED after MS ms (default replug_after_ms; <0 never) */
        RSD_SIM_DISTURB_ERROR,     /* error@N: at frame N STREAM_ERROR (-EIO) ends the stream */
        _RSD_SIM_DISTURB_MAX,
        _RSD_SIM_DISTURB_INVALID = -EINVAL,
} rsd_sim_disturbance_type;

/* MOTION, LIGHTING and DROP apply in every recording. UNPLUG and ERROR are faults that fire
 * once per camera object: in the first recording that reaches frame N, and are then spent
 * ("unplug@50,unplug@50" unplugs in two recordings). */
typedef struct rsd_sim_disturbance {
        rsd_sim_disturbance_type type;
        uint64_t start;      /* frame index relative to start() */
        uint64_t count;      /* frames affected; 1 for UNPLUG/ERROR */
        bool has_arg;
        double arg;          /* LIGHTING: gain; UNPLUG: replug delay in ms */
} rsd_sim_disturbance;

typedef struct rsd_sim_options {
        char model[8];             /* "D435" (default) or "D415" */
        uint64_t seed;             /* unit (serial, principal point) and scenes; default 1 */
        rsd_camera_mode mode;      /* default mode; zero fields = model default (D435 848x480@30,
                                    * D415 1280x720@30); must be in the mode table */
        uint32_t scene_index;      /* scene of the first recording; default 0 */
        bool scene_per_recording;  /* each start() shows scene_index + n; else always the same */
        int replug_after_ms;       /* 1000; < 0 = stays unplugged */
        int max_lag_ms;            /* a loop stalled longer than max(this, 4 frames) loses the
                                    * frames in between, like a real camera; 250. < 0 = never:
                                    * always catch up (deterministic frame sets for tests) */
        double lighting_gain;      /* 0.3: the lights dim, enough for the motion rule to see it */
        rsd_sim_effects effects;   /* noise model parameters (rsd_sim_effects_init defaults) */
        /* Truth from the noise-effect library (daemon/noise/effects.h) instead of the built-in
         * effects: depth frames are sampled by a model of these effects, whose parameters are
         * the camera defaults changed by noise_overrides, from features of the clean render
         * (computed exactly as the fitter computes them from a proxy GT). Colour and the
         * moving sphere of motion disturbances still come from the built-in pass. */
        bool noise_library;
        char noise_effects[512];   /* "id,id,..." */
        char noise_overrides[1024];/* "effect.param=value,..." */
        /* The alternative truth (sim_truth_alt.h) instead: depth frames from forms designed
         * independently of the library and deliberately unlike it, so a diagnosis can be
         * tested on data its own model did not make. alt_effects names the hidden effects by
         * the library's ids (RSD_SIM_ALT_* bits; 0 = the alt base only), alt their strengths.
         * Excludes noise_library. Colour and motion frames still come from the built-in pass. */
        bool truth_alt;
        unsigned alt_effects;
        rsd_sim_alt_params alt;    /* rsd_sim_alt_params_init defaults */
        size_t n_disturb;
        rsd_sim_disturbance disturb[RSD_SIM_MAX_DISTURBANCES];
} rsd_sim_options;

void rsd_sim_options_init(rsd_sim_options *o);
/* Appends the disturbances of a comma-separated spec, e.g. "motion@50+5,lighting@100+10:0.3,
 * unplug@120:2000" (name@start[+count][:arg]; count defaults to 1; spaces around items are
 * allowed; "" adds nothing). -EINVAL on a malformed item (unknown name, missing @, bad or
 * overflowing number, count 0, count/arg where not allowed), -E2BIG beyond
 * RSD_SIM_MAX_DISTURBANCES. On failure o is unchanged. */
int rsd_sim_options_parse_disturb(rsd_sim_options *o, const char *spec);
/* Switches o to library truth with these effects and overrides. -ENOENT (unknown effect),
 * -EEXIST (duplicate), -EINVAL (syntax, unknown parameter), -ERANGE (outside bounds),
 * -ENAMETOOLONG; errbuf (may be NULL) gets a sentence. o is unchanged on failure. Clears
 * truth_alt. */
int rsd_sim_options_set_noise(rsd_sim_options *o, const char *effects, const char *overrides,
                              char *errbuf, size_t errlen);
/* Switches o to the alternative truth with these hidden effects: "default" (the alt base,
 * always included), plus any of low_albedo_dropout, grazing_dropout, edge_flying_pixels,
 * range_limit, specular_dropout, textureless_dropout; NULL or "" = the base only. Clears
 * noise_library; o->alt keeps its strengths. -ENOENT (unknown id), -EEXIST (duplicate),
 * -EINVAL (empty item); errbuf (may be NULL) gets a sentence. o is unchanged on failure. */
int rsd_sim_options_set_truth_alt(rsd_sim_options *o, const char *effects, char *errbuf, size_t errlen);
const char *rsd_sim_disturbance_type_to_string(rsd_sim_disturbance_type t);
rsd_sim_disturbance_type rsd_sim_disturbance_type_from_string(const char *s);

/* The camera starts attached (no ATTACHED event at creation). -EINVAL for a bad model or
 * mode, both truths at once or out-of-range alt strengths, -ENOMEM. The caller sets callbacks with rsd_camera_set_callbacks() before start().
 *
 * start(cam, NULL) starts the default mode. When the scene or mode differs from the last
 * recording, start() returns at once and the clean render runs on the libuv threadpool
 * (~0.1 s at 848x480, ~0.25 s at 1280x720); frame 0 comes one frame period after it is
 * done, and a render failure (-ENOMEM) arrives as RSD_CAMERA_STREAM_ERROR. Frame k has
 * timestamp_ms = (k+1)·1000/fps; a loop stalled by more than max(max_lag_ms, 4 frames)
 * loses the frames in between (sequence numbers skip) instead of receiving a burst.
 * destroy() is safe from within callbacks; memory is released from uv_close callbacks (or
 * when a render in flight returns), so run the loop until it has no more handles. */
int rsd_sim_camera_new(uv_loop_t *loop, const rsd_sim_options *o, rsd_camera **ret);
bool rsd_camera_is_sim(const rsd_camera *cam);

/* Ground truth for tests and GT validation: the clean render (z, masks, static effect
 * maps) of the current or last recording, NULL before the first render has finished.
 * Valid until the next start() or destroy(). */
const rsd_sim_render *rsd_sim_camera_get_render(rsd_camera *cam);
/* Scene index of the current (or last) recording; -ENODATA before the first start(). */
int rsd_sim_camera_get_scene_index(rsd_camera *cam, uint32_t *ret);
/* Unplug / replug by hand (e.g. from a debug RPC): detaching ends a stream and fires
 * DETACHED (no automatic replug), attaching fires ATTACHED; no-op if unchanged. */
int rsd_sim_camera_set_attached(rsd_camera *cam, bool attached);
