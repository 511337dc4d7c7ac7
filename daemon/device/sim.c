/* The simulated D415/D435 camera: rsd_camera on top of sim_scene. See sim.h. */
#include "daemon/device/sim.h"

#include <errno.h>
#include <limits.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <strings.h>

#include "common/util.h"
#include "daemon/noise/effects.h"
#include "daemon/noise/features.h"
#include "daemon/noise/fit.h"

/* The real D4xx depth mode table (USB 3). */
static const rsd_camera_mode sim_modes[] = {
        { 1280, 720, 30 }, { 1280, 720, 15 }, { 1280, 720, 6 },
        { 848, 480, 90 }, { 848, 480, 60 }, { 848, 480, 30 }, { 848, 480, 15 }, { 848, 480, 6 },
        { 640, 480, 90 }, { 640, 480, 60 }, { 640, 480, 30 }, { 640, 480, 15 }, { 640, 480, 6 },
        { 640, 360, 90 }, { 640, 360, 60 }, { 640, 360, 30 }, { 640, 360, 15 }, { 640, 360, 6 },
        { 480, 270, 90 }, { 480, 270, 60 }, { 480, 270, 30 }, { 480, 270, 15 }, { 480, 270, 6 },
        { 424, 240, 90 }, { 424, 240, 60 }, { 424, 240, 30 }, { 424, 240, 15 }, { 424, 240, 6 },
};

typedef enum sim_state {
        SIM_IDLE,
        SIM_STARTING,               /* waiting for the render on the threadpool */
        SIM_STREAMING,
} sim_state;

typedef struct sim_job sim_job;
typedef struct sim_frame_job sim_frame_job;

typedef struct rsd_sim_camera {
        rsd_camera cam;             /* first: rsd_camera * ↔ rsd_sim_camera * */
        rsd_sim_options opt;
        rsd_sim_model model;
        char serial[32];
        rsd_camera_mode default_mode;

        uv_timer_t frame_timer, replug_timer;
        int open_handles;
        bool closing;

        bool attached;
        sim_state state;
        uint64_t gen;               /* bumped per start(), so callbacks can tell a restart */
        rsd_camera_mode want_mode;  /* of the latest start() */
        uint32_t want_index;
        rsd_camera_mode mode;       /* of the stream */
        double t0_ms, period_ms;    /* loop time of the stream start; frame k is due at t0 + (k+1)·period */
        uint64_t next_frame;
        uint64_t n_recordings;
        bool spent[RSD_SIM_MAX_DISTURBANCES];   /* one-shot faults that have fired */

        sim_job *job;               /* render in flight; streaming never overlaps it */
        sim_frame_job *frame;       /* a frame being made on the threadpool (at most one): a
                                     * render is installed only when none is */
        bool frame_due;             /* the timer fired meanwhile: the next frame follows it */
        rsd_sim_scene *scene;       /* read by a job, so replaced only when none runs */
        uint32_t scene_index;       /* of scene */
        bool have_recording;
        uint32_t rec_scene_index;   /* of the current / last recording */
        rsd_sim_render *render;     /* clean render of scene at render->view's size */
        rsd_sim_render *part;       /* scratch for motion frames, same view */
        /* library truth (opt.noise_library): the model, and per render its plan (the draw
         * parameters on the clean render's depth and features), built with the render on the
         * threadpool */
        rsd_noise_model *noise;
        rsd_noise_plan *noise_plan; /* the model on the render: frames only draw from it */
        /* alternative truth (opt.truth_alt): its static per-pixel plan of the render, built
         * with the render on the threadpool */
        rsd_sim_alt_plan *alt_plan;
        rsd_camera_controls controls;
        uint16_t *depth;            /* frame buffers, buf_n pixels */
        uint8_t *color;
        uint8_t *ir;                /* Y8 left IR */
        size_t buf_n;
} rsd_sim_camera;

static const rsd_camera_ops sim_ops;

static rsd_sim_camera *sim_from(rsd_camera *cam) {
        return (rsd_sim_camera *) cam;
}

/* ---- options ------------------------------------------------------------------------- */

static const char *const disturb_names[_RSD_SIM_DISTURB_MAX] = {
        [RSD_SIM_DISTURB_MOTION] = "motion",
        [RSD_SIM_DISTURB_LIGHTING] = "lighting",
        [RSD_SIM_DISTURB_DROP] = "drop",
        [RSD_SIM_DISTURB_UNPLUG] = "unplug",
        [RSD_SIM_DISTURB_ERROR] = "error",
};

const char *rsd_sim_disturbance_type_to_string(rsd_sim_disturbance_type t) {
        if (t < 0 || t >= _RSD_SIM_DISTURB_MAX)
                return NULL;
        return disturb_names[t];
}

rsd_sim_disturbance_type rsd_sim_disturbance_type_from_string(const char *s) {
        if (!s)
                return _RSD_SIM_DISTURB_INVALID;
        for (int t = 0; t < _RSD_SIM_DISTURB_MAX; t++)
                if (strcmp(s, disturb_names[t]) == 0)
                        return t;
        return _RSD_SIM_DISTURB_INVALID;
}

void rsd_sim_options_init(rsd_sim_options *o) {
        *o = (rsd_sim_options) {
                .model = "D435",
                .seed = 1,
                .replug_after_ms = 1000,
                .max_lag_ms = 250,
                .lighting_gain = 0.3,   /* lights dimmed: strong enough for the motion rule */
        };
        rsd_sim_effects_init(&o->effects);
        rsd_sim_alt_params_init(&o->alt);
}

int rsd_sim_options_set_truth_alt(rsd_sim_options *o, const char *effects, char *errbuf, size_t errlen) {
        unsigned mask;
        int r = rsd_sim_alt_parse_effects(effects, &mask, errbuf, errlen);

        if (r < 0)
                return r;
        o->truth_alt = true;
        o->alt_effects = mask;
        o->noise_library = false;
        return 0;
}

static int sim_noise_model(const rsd_sim_options *o, rsd_sim_model model, rsd_noise_model **ret) {
        rsd_noise_model *m;
        int r;

        r = rsd_noise_model_new_from_list(model == RSD_SIM_D415 ? RSD_NOISE_D415 : RSD_NOISE_D435,
                                          o->noise_effects, &m);
        if (r < 0)
                return r;
        r = rsd_noise_model_set_overrides(m, o->noise_overrides);
        if (r < 0) {
                rsd_noise_model_free(m);
                return r;
        }
        *ret = m;
        return 0;
}

int rsd_sim_options_set_noise(rsd_sim_options *o, const char *effects, const char *overrides,
                              char *errbuf, size_t errlen) {
        rsd_sim_options t = *o;
        rsd_sim_model model = rsd_sim_model_from_string(o->model);
        rsd_noise_model *m;
        int r;

        if (!effects)
                effects = "default";
        if (!overrides)
                overrides = "";
        if (strlen(effects) >= sizeof(t.noise_effects) || strlen(overrides) >= sizeof(t.noise_overrides))
                return -ENAMETOOLONG;
        if (model < 0)
                return -EINVAL;
        snprintf(t.noise_effects, sizeof(t.noise_effects), "%s", effects);
        snprintf(t.noise_overrides, sizeof(t.noise_overrides), "%s", overrides);
        t.noise_library = true;
        t.truth_alt = false;
        /* validate now, so a typo is a start-up error and not a failed recording */
        r = rsd_noise_model_new_from_list(RSD_NOISE_D435, effects, &m);
        if (r < 0) {
                if (errbuf)
                        snprintf(errbuf, errlen, "%s", r == -ENOENT ? "unknown effect id (rsdd --list-effects lists them)"
                                                       : r == -EEXIST ? "an effect is listed twice"
                                                                      : "malformed effect list (expected id,id,...)");
                return r;
        }
        rsd_noise_model_free(m);
        r = sim_noise_model(&t, model, &m);
        if (r < 0) {
                if (errbuf)
                        snprintf(errbuf, errlen, "%s",
                                 r == -ENOENT   ? "an override names a parameter the effects do not have"
                                 : r == -ERANGE ? "an override is outside the parameter's bounds"
                                                : "malformed overrides (expected effect.param=value,...)");
                return r;
        }
        rsd_noise_model_free(m);
        *o = t;
        return 0;
}

static bool is_blank(char c) {
        return c == ' ' || c == '\t';
}

/* Decimal digits only (no sign, no spaces), no overflow. */
static int parse_u64(const char *p, const char *end, uint64_t *ret) {
        uint64_t v = 0;

        if (p >= end)
                return -EINVAL;
        for (; p < end; p++) {
                if (*p < '0' || *p > '9')
                        return -EINVAL;
                if (v > (UINT64_MAX - (uint64_t) (*p - '0')) / 10)
                        return -EINVAL;
                v = v * 10 + (uint64_t) (*p - '0');
        }
        *ret = v;
        return 0;
}

static int parse_double(const char *p, const char *end, double *ret) {
        char buf[32], *e;
        size_t n = (size_t) (end - p);
        double v;

        if (n == 0 || n >= sizeof(buf))
                return -EINVAL;
        memcpy(buf, p, n);
        buf[n] = 0;
        errno = 0;
        v = strtod(buf, &e);
        if (errno != 0 || *e || !isfinite(v))
                return -EINVAL;
        *ret = v;
        return 0;
}

/* One item, [p, end) with blanks trimmed: name@start[+count][:arg]. */
static int parse_item(const char *p, const char *end, rsd_sim_disturbance *ret) {
        const char *at, *plus, *colon;
        char name[16];
        rsd_sim_disturbance d = { .count = 1 };
        uint64_t count;
        int r;

        at = memchr(p, '@', (size_t) (end - p));
        if (!at || at == p || (size_t) (at - p) >= sizeof(name))
                return -EINVAL;
        memcpy(name, p, (size_t) (at - p));
        name[at - p] = 0;
        d.type = rsd_sim_disturbance_type_from_string(name);
        if (d.type < 0)
                return -EINVAL;

        p = at + 1;
        colon = memchr(p, ':', (size_t) (end - p));
        plus = memchr(p, '+', (size_t) ((colon ? colon : end) - p));
        r = parse_u64(p, plus ? plus : colon ? colon : end, &d.start);
        if (r < 0)
                return r;
        if (plus) {
                if (d.type == RSD_SIM_DISTURB_UNPLUG || d.type == RSD_SIM_DISTURB_ERROR)
                        return -EINVAL;
                r = parse_u64(plus + 1, colon ? colon : end, &count);
                if (r < 0)
                        return r;
                if (count == 0 || count > UINT64_MAX - d.start)
                        return -EINVAL;
                d.count = count;
        }
        if (colon) {
                double a;
                r = parse_double(colon + 1, end, &a);
                if (r < 0)
                        return r;
                switch (d.type) {
                case RSD_SIM_DISTURB_LIGHTING:
                        if (a < 0 || a > 100)
                                return -EINVAL;
                        break;
                case RSD_SIM_DISTURB_UNPLUG:
                        if (a != floor(a) || a < INT_MIN || a > INT_MAX)
                                return -EINVAL;
                        break;
                default:
                        return -EINVAL;
                }
                d.has_arg = true;
                d.arg = a;
        }
        *ret = d;
        return 0;
}

int rsd_sim_options_parse_disturb(rsd_sim_options *o, const char *spec) {
        rsd_sim_disturbance items[RSD_SIM_MAX_DISTURBANCES];
        size_t n = 0;
        const char *p;
        int r;

        if (!o || !spec)
                return -EINVAL;
        for (p = spec; is_blank(*p); p++)
                ;
        if (!*p)
                return 0;

        for (p = spec;;) {
                const char *end = strchr(p, ','), *b, *e;
                if (!end)
                        end = p + strlen(p);
                for (b = p; b < end && is_blank(*b); b++)
                        ;
                for (e = end; e > b && is_blank(e[-1]); e--)
                        ;
                if (b == e)
                        return -EINVAL;          /* empty item: ",," or a trailing comma */
                if (o->n_disturb + n >= RSD_SIM_MAX_DISTURBANCES)
                        return -E2BIG;
                r = parse_item(b, e, &items[n]);
                if (r < 0)
                        return r;
                n++;
                if (!*end)
                        break;
                p = end + 1;
        }
        memcpy(&o->disturb[o->n_disturb], items, n * sizeof(items[0]));
        o->n_disturb += n;
        return 0;
}

/* ---- modes --------------------------------------------------------------------------- */

static bool sim_mode_offered(const rsd_camera_mode *m) {
        for (size_t i = 0; i < RSD_ARRAY_SIZE(sim_modes); i++)
                if (rsd_camera_mode_equal(m, &sim_modes[i]))
                        return true;
        return false;
}

static void sim_view(const rsd_sim_camera *s, int width, int height, rsd_sim_view *v) {
        rsd_sim_view_init(v, s->model, width, height);
        rsd_sim_view_apply_unit_offset(v, s->opt.seed);
}

/* ---- rsd_camera ops ------------------------------------------------------------------ */

static int sim_get_info(rsd_camera *cam, rsd_camera_info *ret) {
        rsd_sim_camera *s = sim_from(cam);

        *ret = (rsd_camera_info) {
                .baseline_m = rsd_sim_model_baseline_m(s->model),
                .depth_scale = 0.001,
                .usb_bcd = 0,
                .calibration_default = false,   /* the simulator knows its calibration exactly */
        };
        snprintf(ret->model, sizeof(ret->model), "%s", rsd_sim_model_to_string(s->model));
        snprintf(ret->serial, sizeof(ret->serial), "%s", s->serial);
        snprintf(ret->firmware, sizeof(ret->firmware), "5.16.0.1-sim");
        snprintf(ret->driver, sizeof(ret->driver), "sim");
        snprintf(ret->port, sizeof(ret->port), "sim");
        return 0;
}

static int sim_list_modes(rsd_camera *cam, rsd_camera_mode *modes, size_t max) {
        size_t n = RSD_ARRAY_SIZE(sim_modes);

        (void) cam;
        if (modes)
                memcpy(modes, sim_modes, RSD_MIN(n, max) * sizeof(*modes));
        return (int) n;
}

static int sim_get_default_mode(rsd_camera *cam, rsd_camera_mode *ret) {
        *ret = sim_from(cam)->default_mode;
        return 0;
}

static int sim_get_intrinsics(rsd_camera *cam, const rsd_camera_mode *mode, rsd_intrinsics *ret) {
        rsd_sim_view v;

        if (!mode || !sim_mode_offered(mode))
                return -EINVAL;
        sim_view(sim_from(cam), mode->width, mode->height, &v);
        *ret = (rsd_intrinsics) {
                .width = v.width, .height = v.height,
                .fx = v.fx, .fy = v.fy, .cx = v.cx, .cy = v.cy,
        };
        return 0;
}

static int sim_get_controls(rsd_camera *cam, rsd_camera_controls *ret) {
        *ret = sim_from(cam)->controls;
        return 0;
}

/* Kept and recorded with scenes, in the D435's ranges (laser 0..360 mW in steps of 30,
 * exposure 1..200000 us, gain 16..248); the simulated noise does not follow them. */
static int sim_set_controls(rsd_camera *cam, const rsd_camera_controls *w, unsigned mask) {
        rsd_sim_camera *s = sim_from(cam);
        if (!s->attached)
                return -ENODEV;
        if (s->state != SIM_IDLE)
                return -EBUSY;
        if (((mask & RSD_CAMERA_CTL_LASER_POWER) &&
             (w->laser_power_mw < 0 || w->laser_power_mw > 360 || w->laser_power_mw % 30)) ||
            ((mask & RSD_CAMERA_CTL_EXPOSURE) && (w->exposure_us < 1 || w->exposure_us > 200000)) ||
            ((mask & RSD_CAMERA_CTL_GAIN) && (w->gain < 16 || w->gain > 248)))
                return -ERANGE;
        if (mask & RSD_CAMERA_CTL_EMITTER)
                s->controls.emitter_on = w->emitter_on;
        if (mask & RSD_CAMERA_CTL_LASER_POWER)
                s->controls.laser_power_mw = w->laser_power_mw;
        if (mask & RSD_CAMERA_CTL_EXPOSURE)
                s->controls.exposure_us = w->exposure_us;
        if (mask & RSD_CAMERA_CTL_GAIN)
                s->controls.gain = w->gain;
        return 0;
}

static bool sim_is_attached(rsd_camera *cam) {
        return sim_from(cam)->attached;
}

static uint64_t sim_frame_seed(const rsd_sim_camera *s, uint64_t k) {
        return rsd_hash64(rsd_hash64(rsd_hash64(s->opt.seed ^ 0xf4a3e5ull) + s->rec_scene_index) ^ k);
}

/* The clean render runs on the threadpool (about 0.1 s at 848x480, 0.25 s at 1280x720),
 * like a real camera that takes a while to start streaming. The job owns its inputs and
 * outputs; the only shared thing is a reused scene, which is read-only while a job runs. */
struct sim_job {
        uv_work_t req;
        rsd_sim_camera *s;
        uint64_t seed;
        uint32_t index;
        const rsd_sim_scene *scene;    /* reuse, or NULL: generate */
        rsd_sim_view view;
        rsd_sim_effects effects;
        const rsd_noise_model *noise;  /* with noise_library (the camera's, read-only) */
        rsd_sim_scene *new_scene;      /* outputs */
        rsd_sim_render *render;
        rsd_noise_plan *noise_plan;    /* with noise_library */
        bool alt;                      /* truth_alt: its effects and strengths */
        unsigned alt_effects;
        rsd_sim_alt_params alt_params;
        rsd_sim_alt_plan *alt_plan;    /* output, with truth_alt */
        int r;
};

static void sim_free(rsd_sim_camera *s);
static void on_frame_timer(uv_timer_t *t);

static void sim_emit(rsd_sim_camera *s, rsd_camera_event ev, int err) {
        if (s->cam.cb.on_event)
                s->cam.cb.on_event(&s->cam, ev, err, s->cam.cb.user);
}

static bool sim_render_ready(const rsd_sim_camera *s, uint32_t idx, const rsd_camera_mode *m) {
        return s->scene && s->scene_index == idx && s->render && s->render->view.width == m->width &&
               s->render->view.height == m->height;
}

/* The features the library effects read, from the clean render: the same code and
 * conversion the fitter applies to a proxy GT (and its colour and IR medians), so truth and
 * model see the same inputs. The IR plane is the noise-free IR at the scene's exposure. */
static int sim_noise_features(sim_job *j) {
        const rsd_sim_render *r = j->render;
        size_t n = (size_t) r->view.width * (size_t) r->view.height;
        rsd_features feat;
        int k;

        uint8_t *ir = malloc(n);
        if (!ir)
                return -ENOMEM;
        for (size_t i = 0; i < n; i++) {
                double dn = rsd_sim_ir_clean_dn(&j->effects.ir, r->ir[i], r->cos_inc[i], r->z[i], r->gloss[i], 1.0);
                ir[i] = (uint8_t) lrint(RSD_CLAMP(dn, 0.0, 255.0));
        }
        rsd_features_input in = {
                .width = r->view.width, .height = r->view.height,
                .depth_m = r->z, .color = r->color, .ir = ir,
                .fx = r->view.fx, .fy = r->view.fy, .cx = r->view.cx, .cy = r->view.cy,
                .baseline_m = r->view.baseline_m,
        };
        k = rsd_features_compute(&in, NULL, &feat);
        free(ir);
        if (k < 0)
                return k;
        rsd_pixel_features *pf = malloc(n * sizeof(*pf));
        if (!pf) {
                rsd_features_free(&feat);
                return -ENOMEM;
        }
        for (size_t i = 0; i < n; i++) {
                rsd_fit_features_from_planes(&feat, i, &pf[i]);
                if (!(r->z[i] > 0))
                        pf[i].z = 1;     /* never read: no ground truth gives 0 */
        }
        rsd_features_free(&feat);
        /* the scene is static: the model's per-pixel draw parameters, once per render */
        const rsd_sim_view *v = &r->view;
        rsd_noise_camera cam = {
                .kind = rsd_noise_model_camera(j->noise),
                .fx = v->fx, .fy = v->fy, .cx = v->cx, .cy = v->cy,
                .baseline_m = v->baseline_m,
                .width = v->width, .height = v->height,
                .depth_scale = v->depth_scale,
        };
        k = rsd_noise_plan_new(j->noise, &cam, r->z, pf, &j->noise_plan);
        free(pf);
        return k;
}

static void sim_job_work(uv_work_t *req) {
        sim_job *j = req->data;
        const rsd_sim_scene *scene = j->scene;

        if (!scene) {
                j->r = rsd_sim_scene_new_procedural(j->seed, j->index, &j->new_scene);
                if (j->r < 0)
                        return;
                scene = j->new_scene;
        }
        j->r = rsd_sim_render_new(&j->view, NULL, &j->render);
        if (j->r < 0)
                return;
        /* the scene is static: ray cast it once, frames only add noise */
        rsd_sim_render_scene(j->render, scene, NULL);
        rsd_sim_render_effects(j->render, &j->effects);
        j->effects.ir.exposure = 1;
        j->effects.ir.exposure = rsd_sim_ir_auto_exposure(j->render, &j->effects.ir);
        if (j->noise)
                j->r = sim_noise_features(j);
        else if (j->alt)
                /* from the render's own physical quantities, not from the library's features */
                j->r = rsd_sim_alt_plan_new(j->render, j->alt_effects, &j->alt_params, &j->alt_plan);
}

static int sim_queue_job(rsd_sim_camera *s);

static void sim_arm(rsd_sim_camera *s) {
        double due = s->t0_ms + (double) (s->next_frame + 1) * s->period_ms;
        double delay = ceil(due - (double) uv_now(s->cam.loop));

        /* from the start time, not the previous frame, so the mean rate is exact */
        uv_timer_start(&s->frame_timer, on_frame_timer, delay > 0 ? (uint64_t) delay : 0, 0);
}

static void sim_begin_stream(rsd_sim_camera *s) {
        s->mode = s->want_mode;
        s->rec_scene_index = s->want_index;
        s->have_recording = true;
        s->period_ms = 1000.0 / s->mode.fps;
        s->next_frame = 0;
        s->state = SIM_STREAMING;
        /* pace from now, not from the loop's cached time */
        uv_update_time(s->cam.loop);
        s->t0_ms = (double) uv_now(s->cam.loop);
        sim_arm(s);
}

/* Installs a finished job's render in s (on the loop thread). */
static int sim_job_install(rsd_sim_camera *s, sim_job *j) {
        if (j->r < 0)
                return j->r;
        if (j->render->n > s->buf_n) {
                /* grow only, so a failure leaves buffers that still fit the old render */
                uint16_t *depth = realloc(s->depth, j->render->n * sizeof(uint16_t));
                if (!depth)
                        return -ENOMEM;
                s->depth = depth;
                uint8_t *color = realloc(s->color, j->render->n * 3);
                if (!color)
                        return -ENOMEM;
                s->color = color;
                uint8_t *ir = realloc(s->ir, j->render->n);
                if (!ir)
                        return -ENOMEM;
                s->ir = ir;
                s->buf_n = j->render->n;
        }
        rsd_sim_render_free(s->render);
        s->render = j->render;
        j->render = NULL;
        s->opt.effects.ir.exposure = j->effects.ir.exposure;     /* the scene's, set by the job */
        rsd_noise_plan_free(s->noise_plan);
        s->noise_plan = j->noise_plan;
        j->noise_plan = NULL;
        rsd_sim_alt_plan_free(s->alt_plan);
        s->alt_plan = j->alt_plan;
        j->alt_plan = NULL;
        if (j->new_scene) {
                rsd_sim_scene_free(s->scene);
                s->scene = j->new_scene;
                j->new_scene = NULL;
        }
        s->scene_index = j->index;
        return 0;
}

static void sim_job_done(uv_work_t *req, int status) {
        sim_job *j = req->data;
        rsd_sim_camera *s = j->s;
        int r;

        s->job = NULL;
        if (status < 0 && j->r == 0)
                j->r = status;
        r = sim_job_install(s, j);
        rsd_sim_render_free(j->render);
        rsd_sim_scene_free(j->new_scene);
        rsd_noise_plan_free(j->noise_plan);
        rsd_sim_alt_plan_free(j->alt_plan);
        free(j);

        if (s->closing) {
                if (s->open_handles == 0 && !s->frame)
                        sim_free(s);
                return;
        }
        if (s->state != SIM_STARTING)
                return;                  /* stopped meanwhile; the render stays cached */
        if (r >= 0 && !sim_render_ready(s, s->want_index, &s->want_mode))
                r = sim_queue_job(s);    /* restarted with another scene or mode meanwhile */
        else if (r >= 0)
                sim_begin_stream(s);
        if (r < 0) {
                s->state = SIM_IDLE;
                sim_emit(s, RSD_CAMERA_STREAM_ERROR, r);
        }
}

static int sim_queue_job(rsd_sim_camera *s) {
        sim_job *j = calloc(1, sizeof(*j));
        int r;

        if (!j)
                return -ENOMEM;
        j->s = s;
        j->seed = s->opt.seed;
        j->index = s->want_index;
        j->scene = s->scene && s->scene_index == s->want_index ? s->scene : NULL;
        j->effects = s->opt.effects;
        j->noise = s->noise;
        j->alt = s->opt.truth_alt;
        j->alt_effects = s->opt.alt_effects;
        j->alt_params = s->opt.alt;
        sim_view(s, s->want_mode.width, s->want_mode.height, &j->view);
        j->req.data = j;
        r = uv_queue_work(s->cam.loop, &j->req, sim_job_work, sim_job_done);
        if (r < 0) {
                free(j);
                return r;
        }
        s->job = j;
        return 0;
}

/* A start() that waited for a frame in flight goes on: stream, or render first. */
static void sim_after_stop(rsd_sim_camera *s) {
        int r = 0;
        if (sim_render_ready(s, s->want_index, &s->want_mode))
                sim_begin_stream(s);
        else
                r = sim_queue_job(s);
        if (r < 0) {
                s->state = SIM_IDLE;
                sim_emit(s, RSD_CAMERA_STREAM_ERROR, r);
        }
}

static int sim_start(rsd_camera *cam, const rsd_camera_mode *mode) {
        rsd_sim_camera *s = sim_from(cam);
        rsd_camera_mode m = mode ? *mode : s->default_mode;
        int r;

        if (s->closing)
                return -ESHUTDOWN;
        if (!s->attached)
                return -ENODEV;
        if (s->state != SIM_IDLE)
                return -EBUSY;
        if (!sim_mode_offered(&m))
                return -EINVAL;

        s->want_mode = m;
        s->want_index = s->opt.scene_per_recording ? s->opt.scene_index + (uint32_t) s->n_recordings
                                                   : s->opt.scene_index;
        if (s->frame) {
                s->state = SIM_STARTING;     /* a frame of the last stream is being made: after it */
        } else if (sim_render_ready(s, s->want_index, &m) && !s->job) {
                sim_begin_stream(s);
        } else if (!s->job) {
                r = sim_queue_job(s);
                if (r < 0)
                        return r;
                s->state = SIM_STARTING;
        } else
                s->state = SIM_STARTING;     /* the job in flight finishes first, then we look again */
        s->n_recordings++;
        s->gen++;
        return 0;
}

static int sim_stop(rsd_camera *cam) {
        rsd_sim_camera *s = sim_from(cam);

        if (s->state == SIM_STREAMING)
                uv_timer_stop(&s->frame_timer);
        s->state = SIM_IDLE;
        return 0;
}

static void on_replug_timer(uv_timer_t *t) {
        rsd_sim_camera *s = t->data;

        if (s->closing || s->attached)
                return;
        s->attached = true;
        sim_emit(s, RSD_CAMERA_ATTACHED, 0);
}

static void sim_detach(rsd_sim_camera *s, int replug_ms) {
        sim_stop(&s->cam);
        s->attached = false;
        uv_timer_stop(&s->replug_timer);
        if (replug_ms >= 0)
                uv_timer_start(&s->replug_timer, on_replug_timer, (uint64_t) replug_ms, 0);
        sim_emit(s, RSD_CAMERA_DETACHED, 0);
}

/* The first unspent fault due at or before frame k, or -1. */
static int sim_due_fault(const rsd_sim_camera *s, uint64_t k) {
        int best = -1;

        for (size_t i = 0; i < s->opt.n_disturb; i++) {
                const rsd_sim_disturbance *d = &s->opt.disturb[i];
                if ((d->type != RSD_SIM_DISTURB_UNPLUG && d->type != RSD_SIM_DISTURB_ERROR) || s->spent[i] ||
                    d->start > k)
                        continue;
                if (best < 0 || d->start < s->opt.disturb[best].start)
                        best = (int) i;
        }
        return best;
}

static const rsd_sim_disturbance *sim_active(const rsd_sim_camera *s, rsd_sim_disturbance_type type, uint64_t k) {
        for (size_t i = 0; i < s->opt.n_disturb; i++) {
                const rsd_sim_disturbance *d = &s->opt.disturb[i];
                if (d->type == type && k >= d->start && k - d->start < d->count)
                        return d;
        }
        return NULL;
}

/* Frame k into s->depth / s->color / s->ir. */
static int sim_produce(rsd_sim_camera *s, uint64_t k, uint32_t *ret_flags) {
        const rsd_sim_disturbance *light = sim_active(s, RSD_SIM_DISTURB_LIGHTING, k);
        const rsd_sim_disturbance *motion = sim_active(s, RSD_SIM_DISTURB_MOTION, k);
        uint64_t seed = sim_frame_seed(s, k);
        double gain = 1;
        uint32_t flags = 0;

        if (light) {
                gain = light->has_arg ? light->arg : s->opt.lighting_gain;
                flags |= RSD_FRAME_FLAG_DISTURBED;
        }
        /* with the alt truth the built-in pass makes only the colour */
        rsd_sim_synthesize(s->render, &s->opt.effects, seed, gain, s->alt_plan ? NULL : s->depth, s->color);
        /* the IR is an observation of the render whichever truth makes the depth: with the
         * alt or library truth too it comes from the render, not from their dropout maps */
        rsd_sim_synthesize_ir(s->render, &s->opt.effects.ir, seed, gain, s->ir);
        if (s->alt_plan) {
                int r = rsd_sim_alt_plan_draw(s->alt_plan, seed, 0, s->render->view.height, s->depth);
                if (r < 0)
                        return r;
        } else if (s->noise) {
                int r = rsd_noise_plan_sample(s->noise_plan, rsd_hash64(seed ^ 0x70a5eull), 0,
                                              s->render->view.height, s->depth);
                if (r < 0)
                        return r;
        }

        if (motion) {
                rsd_sim_sphere sp;
                rsd_sim_rect rc;
                rsd_sim_render *part;
                int r;

                /* re-render only the part of the view the sphere and its shadow touch */
                rsd_sim_motion_sphere(&s->render->view, ((double) (k - motion->start) + 0.5) / (double) motion->count, &sp);
                rsd_sim_sphere_rect(&s->render->view, &sp, &rc);
                if (rc.w > 0) {
                        /* one scratch render of the whole view, re-targeted per frame */
                        if (s->part && (s->part->view.width != s->render->view.width ||
                                        s->part->view.height != s->render->view.height))
                                s->part = rsd_sim_render_free(s->part);
                        if (!s->part) {
                                r = rsd_sim_render_new(&s->render->view, NULL, &s->part);
                                if (r < 0)
                                        return r;
                        }
                        part = s->part;
                        r = rsd_sim_render_set_rect(part, &rc);
                        if (r < 0)
                                return r;
                        r = rsd_sim_render_overlay(part, s->render, s->scene, &sp, &s->opt.effects);
                        if (r < 0)
                                return r;
                        rsd_sim_synthesize(part, &s->opt.effects, rsd_hash64(seed ^ 0x3071ull), gain, s->depth, s->color);
                        rsd_sim_synthesize_ir(part, &s->opt.effects.ir, rsd_hash64(seed ^ 0x3071ull), gain, s->ir);
                        /* behind a foreground object the sphere changes nothing: not disturbed */
                        if (r > 0)
                                flags |= RSD_FRAME_FLAG_DISTURBED;
                }
        }
        *ret_flags = flags;
        return 0;
}

/* A frame is synthesised on the threadpool, not the loop: at 848x480 the noise and colour
 * of one frame take ~15 ms (the IR ~2 ms more), half the loop's time at 30 fps (a real camera costs the loop
 * almost nothing). It writes s->depth/s->color, which nothing else touches meanwhile. */
struct sim_frame_job {
        uv_work_t req;
        rsd_sim_camera *s;
        uint64_t k, gen;
        uint32_t flags;
        int r;
};

static void sim_frame_work(uv_work_t *req) {
        sim_frame_job *j = req->data;
        j->r = sim_produce(j->s, j->k, &j->flags);
}

static void sim_after_stop(rsd_sim_camera *s);

static void sim_frame_done(uv_work_t *req, int status) {
        sim_frame_job *j = req->data;
        rsd_sim_camera *s = j->s;
        uint64_t k = j->k, gen = j->gen;
        uint32_t flags = j->flags;
        int r = status < 0 ? status : j->r;

        free(j);
        s->frame = NULL;
        bool due = s->frame_due;
        s->frame_due = false;
        if (s->closing) {
                if (s->open_handles == 0 && !s->job)
                        sim_free(s);
                return;
        }
        if (s->state == SIM_STARTING && !s->job) {
                sim_after_stop(s);      /* a start() waited for this frame */
                return;
        }
        if (s->state == SIM_STREAMING && s->gen == gen) {   /* else stopped or restarted: not delivered */
                if (r < 0) {
                        sim_stop(&s->cam);
                        sim_emit(s, RSD_CAMERA_STREAM_ERROR, r);
                        return;
                }
                rsd_frame frame = {
                        .sequence = k,
                        .timestamp_ms = (double) (k + 1) * s->period_ms,   /* device time since start() */
                        .width = s->mode.width,
                        .height = s->mode.height,
                        .depth = s->depth,
                        .color = s->color,
                        .ir = s->ir,
                        .flags = flags,
                };
                if (s->cam.cb.on_frame)
                        s->cam.cb.on_frame(&s->cam, &frame, s->cam.cb.user);
        }
        /* the callback may have stopped, restarted or destroyed us; a frame due meanwhile
         * (of this stream or a new one) is made now */
        if (due && !s->closing && s->state == SIM_STREAMING && !s->frame) {
                uv_timer_stop(&s->frame_timer);
                on_frame_timer(&s->frame_timer);
        }
}

static void on_frame_timer(uv_timer_t *t) {
        rsd_sim_camera *s = t->data;
        uint64_t k = s->next_frame, gen = s->gen;
        double now;
        int f;

        if (s->closing || s->state != SIM_STREAMING)
                return;
        if (s->frame) {
                /* the previous frame is still being made: this one follows it (frames are
                 * late, as from the loop before, not lost; max_lag_ms still applies) */
                s->frame_due = true;
                return;
        }
        /* a timer re-armed with delay 0 runs in the same pass, on the loop's cached time;
         * lag and the next delay need the real one */
        uv_update_time(s->cam.loop);
        now = (double) uv_now(s->cam.loop);

        /* a long stall loses the frames in between instead of delivering a burst */
        if (s->opt.max_lag_ms >= 0 &&
            now - (s->t0_ms + (double) (k + 1) * s->period_ms) > RSD_MAX((double) s->opt.max_lag_ms, 4 * s->period_ms)) {
                uint64_t cur = (uint64_t) ((now - s->t0_ms) / s->period_ms);
                if (cur > k + 1)
                        k = cur - 1;
        }

        f = sim_due_fault(s, k);
        if (f >= 0) {
                const rsd_sim_disturbance *d = &s->opt.disturb[f];
                s->spent[f] = true;
                if (d->type == RSD_SIM_DISTURB_UNPLUG)
                        sim_detach(s, d->has_arg ? (int) d->arg : s->opt.replug_after_ms);
                else {
                        sim_stop(&s->cam);
                        sim_emit(s, RSD_CAMERA_STREAM_ERROR, -EIO);
                }
                return;
        }

        s->next_frame = k + 1;
        if (sim_active(s, RSD_SIM_DISTURB_DROP, k)) {
                sim_arm(s);
                return;
        }

        sim_frame_job *j = calloc(1, sizeof(*j));
        if (!j || (j->s = s, j->k = k, j->gen = gen, j->req.data = j,
                   uv_queue_work(s->cam.loop, &j->req, sim_frame_work, sim_frame_done)) < 0) {
                free(j);
                sim_stop(&s->cam);
                sim_emit(s, RSD_CAMERA_STREAM_ERROR, -ENOMEM);
                return;
        }
        s->frame = j;
        sim_arm(s);     /* paced from the stream's start, not from when frames are done */
}

static void sim_free(rsd_sim_camera *s) {
        rsd_noise_model_free(s->noise);
        rsd_noise_plan_free(s->noise_plan);
        rsd_sim_alt_plan_free(s->alt_plan);
        rsd_sim_render_free(s->render);
        rsd_sim_render_free(s->part);
        rsd_sim_scene_free(s->scene);
        free(s->depth);
        free(s->color);
        free(s->ir);
        free(s);
}

static void on_handle_closed(uv_handle_t *h) {
        rsd_sim_camera *s = h->data;

        /* a render or a frame in flight frees us when it returns */
        if (--s->open_handles == 0 && !s->job && !s->frame)
                sim_free(s);
}

/* Safe from within callbacks: memory goes in the close callbacks, on a later loop turn. */
static void sim_destroy(rsd_camera *cam) {
        rsd_sim_camera *s = sim_from(cam);

        if (s->closing)
                return;
        sim_stop(cam);
        s->closing = true;
        uv_close((uv_handle_t *) &s->frame_timer, on_handle_closed);
        uv_close((uv_handle_t *) &s->replug_timer, on_handle_closed);
}

static const rsd_camera_ops sim_ops = {
        .name = "sim",
        .destroy = sim_destroy,
        .get_info = sim_get_info,
        .list_modes = sim_list_modes,
        .get_default_mode = sim_get_default_mode,
        .get_intrinsics = sim_get_intrinsics,
        .get_controls = sim_get_controls,
        .set_controls = sim_set_controls,
        .start = sim_start,
        .stop = sim_stop,
        .is_attached = sim_is_attached,
};

int rsd_sim_camera_new(uv_loop_t *loop, const rsd_sim_options *o, rsd_camera **ret) {
        rsd_sim_options def;
        rsd_sim_camera *s;
        rsd_sim_model model;
        int r;

        if (!loop || !ret)
                return -EINVAL;
        if (!o) {
                rsd_sim_options_init(&def);
                o = &def;
        }
        model = rsd_sim_model_from_string(o->model);
        if (model < 0 || o->n_disturb > RSD_SIM_MAX_DISTURBANCES || o->mode.width < 0 || o->mode.height < 0 ||
            o->mode.fps < 0)
                return -EINVAL;
        if (o->truth_alt && (o->noise_library || (o->alt_effects & ~(unsigned) RSD_SIM_ALT_ALL) ||
                             rsd_sim_alt_params_check(&o->alt) < 0))
                return -EINVAL;

        s = calloc(1, sizeof(*s));
        if (!s)
                return -ENOMEM;
        s->cam.ops = &sim_ops;
        s->cam.loop = loop;
        s->opt = *o;
        s->model = model;
        s->attached = true;
        s->controls = (rsd_camera_controls) {.emitter_on = true, .laser_power_mw = 150, .exposure_us = 8500, .gain = 16};
        snprintf(s->serial, sizeof(s->serial), "SIM%09llu",
                 (unsigned long long) (rsd_hash64(o->seed ^ 0x5e71a1ull) % 1000000000ull));

        if (o->noise_library) {
                r = sim_noise_model(o, model, &s->noise);
                if (r < 0) {
                        free(s);
                        return r;
                }
        }

        s->default_mode = model == RSD_SIM_D415 ? (rsd_camera_mode) { 1280, 720, 30 }
                                                : (rsd_camera_mode) { 848, 480, 30 };
        if (o->mode.width || o->mode.height || o->mode.fps) {
                r = rsd_camera_find_mode(&s->cam, &o->mode, &s->default_mode);
                if (r < 0) {
                        rsd_noise_model_free(s->noise);
                        free(s);
                        return r;
                }
        }

        /* uv_timer_init cannot fail on a valid loop */
        uv_timer_init(loop, &s->frame_timer);
        uv_timer_init(loop, &s->replug_timer);
        s->frame_timer.data = s->replug_timer.data = s;
        s->open_handles = 2;
        *ret = &s->cam;
        return 0;
}

bool rsd_camera_is_sim(const rsd_camera *cam) {
        return cam && cam->ops == &sim_ops;
}

const rsd_sim_render *rsd_sim_camera_get_render(rsd_camera *cam) {
        if (!rsd_camera_is_sim(cam))
                return NULL;
        return sim_from(cam)->render;
}

int rsd_sim_camera_get_scene_index(rsd_camera *cam, uint32_t *ret) {
        rsd_sim_camera *s;

        if (!rsd_camera_is_sim(cam))
                return -EINVAL;
        s = sim_from(cam);
        if (!s->have_recording)
                return -ENODATA;
        *ret = s->rec_scene_index;
        return 0;
}

int rsd_sim_camera_set_attached(rsd_camera *cam, bool attached) {
        rsd_sim_camera *s;

        if (!rsd_camera_is_sim(cam))
                return -EINVAL;
        s = sim_from(cam);
        if (s->closing)
                return -ESHUTDOWN;
        if (attached == s->attached)
                return 0;
        if (!attached)
                sim_detach(s, -1);
        else {
                uv_timer_stop(&s->replug_timer);
                s->attached = true;
                sim_emit(s, RSD_CAMERA_ATTACHED, 0);
        }
        return 0;
}
