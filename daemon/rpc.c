#include "daemon/rpc.h"
#include "daemon/device/usb/usb_camera.h"

#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "common/log.h"
#include "common/util.h"
#include "daemon/consolidate/consolidate.h"
#include "daemon/image/image.h"
#include "daemon/import/npy.h"
#include "daemon/jobs/jobs.h"
#include "daemon/model/model_rpc.h"
#include "daemon/vae/vae_rpc.h"
#include "daemon/augment/augment.h"
#include "daemon/scene/process.h"
#include "daemon/scene/recorder.h"
#include "daemon/scene/render.h"
#include "proto/errors.h"

#define MAX_PARAMS 16
#define EXPORT_MAX_COUNT 64
#define EXPORT_PAGE_BYTES (32u << 20)   /* a page stops growing past this many bytes */
#define MAX_MODES 64

typedef int (*method_fn)(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r);

typedef struct rsd_method {
        const char *name;
        method_fn fn;
        const char *params[MAX_PARAMS];   /* accepted parameter names; others are refused */
} rsd_method;

/* ---- parameters ---- */

int rsd_rpc_param_int(rsd_reply *r, const cJSON *params, const char *name, bool required, int64_t def,
                     int64_t min, int64_t max, int64_t *out) {
        const cJSON *v = params ? cJSON_GetObjectItemCaseSensitive(params, name) : NULL;
        if (!v || cJSON_IsNull(v)) {
                if (required)
                        return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "missing parameter \"%s\"", name);
                *out = def;
                return 0;
        }
        if (!cJSON_IsNumber(v) || v->valuedouble != floor(v->valuedouble) || v->valuedouble < (double)min ||
            v->valuedouble > (double)max)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS,
                                       "parameter \"%s\" must be an integer from %lld to %lld", name,
                                       (long long)min, (long long)max);
        *out = (int64_t)v->valuedouble;
        return 0;
}

int rsd_rpc_param_str(rsd_reply *r, const cJSON *params, const char *name, size_t max_len, const char **out) {
        const cJSON *v = params ? cJSON_GetObjectItemCaseSensitive(params, name) : NULL;
        *out = NULL;
        if (!v || cJSON_IsNull(v))
                return 0;
        if (!cJSON_IsString(v))
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"%s\" must be a string", name);
        if (strlen(v->valuestring) > max_len)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"%s\" is longer than %zu bytes",
                                       name, max_len);
        *out = v->valuestring;
        return 0;
}

int rsd_rpc_param_bool(rsd_reply *r, const cJSON *params, const char *name, bool def, bool *out) {
        const cJSON *v = params ? cJSON_GetObjectItemCaseSensitive(params, name) : NULL;
        if (!v || cJSON_IsNull(v)) {
                *out = def;
                return 0;
        }
        if (!cJSON_IsBool(v))
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"%s\" must be true or false", name);
        *out = cJSON_IsTrue(v);
        return 0;
}

static int check_param_names(rsd_reply *r, const rsd_method *m, const cJSON *params) {
        const cJSON *p;
        cJSON_ArrayForEach(p, params) {
                bool ok = false;
                for (int i = 0; i < MAX_PARAMS && m->params[i]; i++)
                        ok |= strcmp(m->params[i], p->string) == 0;
                if (!ok)
                        return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "unknown parameter \"%s\" for %s",
                                               p->string, m->name);
        }
        return 0;
}

int rsd_rpc_storage_error(rsd_daemon *d, rsd_reply *r, int k, const char *what) {
        log_error_errno(k, "%s: %m (%s)", what, rsd_store_errmsg(d->store));
        return rsd_reply_error(r, RSD_RPC_STORAGE, "%s: %s", what, rsd_store_errmsg(d->store));
}

/* ---- JSON shapes ---- */

static cJSON *mode_json(const rsd_camera_mode *m) {
        cJSON *o = cJSON_CreateObject();
        cJSON_AddNumberToObject(o, "width", m->width);
        cJSON_AddNumberToObject(o, "height", m->height);
        cJSON_AddNumberToObject(o, "fps", m->fps);
        return o;
}

static cJSON *intrinsics_json(const rsd_intrinsics *in) {
        cJSON *o = cJSON_CreateObject();
        cJSON_AddNumberToObject(o, "width", in->width);
        cJSON_AddNumberToObject(o, "height", in->height);
        cJSON_AddNumberToObject(o, "fx", in->fx);
        cJSON_AddNumberToObject(o, "fy", in->fy);
        cJSON_AddNumberToObject(o, "cx", in->cx);
        cJSON_AddNumberToObject(o, "cy", in->cy);
        return o;
}

static bool camera_streaming(rsd_daemon *d) {
        return d->recorder != NULL;
}

/* ---- methods ---- */

static int m_daemon_status(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        cJSON *o = cJSON_CreateObject();
        r->result = o;
        char started[32];
        rsd_format_iso8601(d->started_wall, started, sizeof(started));
        cJSON_AddStringToObject(o, "version", RSD_VERSION);
        cJSON_AddNumberToObject(o, "protocol", RSD_PROTOCOL_VERSION);
        cJSON_AddNumberToObject(o, "pid", (double)getpid());
        cJSON_AddNumberToObject(o, "uptime_s", (double)(rsd_now_usec() - d->started_usec) / 1e6);
        cJSON_AddStringToObject(o, "started_at", started);
        cJSON_AddStringToObject(o, "database", rsd_store_path(d->store));
        cJSON_AddStringToObject(o, "socket", d->server ? rsd_server_socket_desc(d->server) : "");
        cJSON *cam = cJSON_AddObjectToObject(o, "camera");
        if (!d->camera) {
                cJSON_AddStringToObject(cam, "state", "none");
        } else {
                rsd_camera_info info;
                bool attached = d->camera->ops->is_attached(d->camera);
                cJSON_AddStringToObject(cam, "state", attached ? "attached" : "detached");
                if (d->camera->ops->get_info(d->camera, &info) == 0) {
                        cJSON_AddStringToObject(cam, "model", info.model);
                        cJSON_AddStringToObject(cam, "serial", info.serial);
                        cJSON_AddStringToObject(cam, "driver", info.driver);
                }
                cJSON_AddBoolToObject(cam, "streaming", camera_streaming(d));
        }
        cJSON *counts;
        int k = rsd_store_scene_counts_json(d->store, &counts);
        if (k < 0)
                return rsd_rpc_storage_error(d, r, k, "cannot count scenes");
        cJSON_AddItemToObject(o, "scenes", counts);
        cJSON *jobs = cJSON_AddObjectToObject(o, "jobs");
        cJSON_AddNumberToObject(jobs, "running", d->jobs ? rsd_jobs_running(d->jobs) : 0);
        cJSON_AddNumberToObject(jobs, "queued", d->jobs ? rsd_jobs_queued(d->jobs) : 0);
        if (d->recorder) {
                cJSON *rec = cJSON_AddObjectToObject(o, "recording");
                cJSON_AddNumberToObject(rec, "scene_id", (double)rsd_recorder_scene_id(d->recorder));
                cJSON_AddNumberToObject(rec, "frames", rsd_recorder_frames_done(d->recorder));
                cJSON_AddNumberToObject(rec, "total", rsd_recorder_frames_total(d->recorder));
        } else
                cJSON_AddNullToObject(o, "recording");
        cJSON_AddNumberToObject(o, "clients", d->server ? rsd_server_client_count(d->server) : 0);
        return 0;
}

static int m_device_list(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        cJSON *o = cJSON_CreateObject();
        r->result = o;
        cJSON *arr = cJSON_AddArrayToObject(o, "devices");
        rsd_camera_info info;
        if (d->camera && d->camera->ops->get_info(d->camera, &info) == 0) {
                cJSON *e = cJSON_CreateObject();
                cJSON_AddStringToObject(e, "serial", info.serial);
                cJSON_AddStringToObject(e, "model", info.model);
                cJSON_AddStringToObject(e, "driver", info.driver);
                cJSON_AddStringToObject(e, "port", info.port);
                cJSON_AddBoolToObject(e, "attached", d->camera->ops->is_attached(d->camera));
                cJSON_AddBoolToObject(e, "streaming", camera_streaming(d));
                cJSON_AddItemToArray(arr, e);
        }
        return 0;
}

static cJSON *uvc_stats_json(const rsd_uvc_stats *u) {
        cJSON *o = cJSON_CreateObject(), *dr = NULL;
        cJSON_AddNumberToObject(o, "transfers", (double)u->transfers);
        cJSON_AddNumberToObject(o, "payloads", (double)u->payloads);
        cJSON_AddNumberToObject(o, "frames", (double)u->frames);
        cJSON_AddNumberToObject(o, "bytes", (double)u->bytes);
        cJSON_AddNumberToObject(o, "lost", (double)u->lost);
        cJSON_AddNumberToObject(o, "dropped", (double)rsd_uvc_stats_dropped(u));
        dr = cJSON_AddObjectToObject(o, "dropped_by_reason");
        for (int i = 0; i < _RSD_UVC_DROP_MAX; i++)
                cJSON_AddNumberToObject(dr, rsd_uvc_drop_to_string((rsd_uvc_drop)i), (double)u->drops[i]);
        return o;
}

/* The USB driver's counters of the current or last stream (device.info "stream"). */
static cJSON *usb_stats_json(const rsd_usb_camera_stats *st) {
        cJSON *o = cJSON_CreateObject();
        cJSON_AddItemToObject(o, "depth", uvc_stats_json(&st->depth));
        cJSON_AddItemToObject(o, "color", uvc_stats_json(&st->color));
        const struct { const char *k; uint64_t v; } n[] = {
                {"delivered", st->delivered}, {"color_unpaired", st->color_unpaired}, {"stalls", st->stalls},
                {"recoveries", st->recoveries}, {"timeouts", st->timeouts}, {"overflows", st->overflows},
                {"transfer_errors", st->xfer_errors}, {"attaches", st->attaches}, {"detaches", st->detaches},
        };
        for (size_t i = 0; i < RSD_ARRAY_SIZE(n); i++)
                cJSON_AddNumberToObject(o, n[i].k, (double)n[i].v);
        return o;
}

static int m_device_info(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        const char *serial;
        if (rsd_rpc_param_str(r, params, "serial", 64, &serial) < 0)
                return r->error_code;
        if (!d->camera)
                return rsd_reply_error(r, RSD_RPC_NO_CAMERA, "no camera source is configured");
        rsd_camera *cam = d->camera;
        rsd_camera_info info;
        int k = cam->ops->get_info(cam, &info);
        if (k < 0)
                return rsd_reply_error(r, RSD_RPC_NO_CAMERA, "cannot read the camera's info: %s", strerror(-k));
        if (serial && strcmp(serial, info.serial) != 0)
                return rsd_reply_error(r, RSD_RPC_NOT_FOUND, "no device with serial \"%s\"", serial);
        cJSON *o = cJSON_CreateObject();
        r->result = o;
        cJSON_AddStringToObject(o, "serial", info.serial);
        cJSON_AddStringToObject(o, "model", info.model);
        cJSON_AddStringToObject(o, "firmware", info.firmware);
        cJSON_AddStringToObject(o, "driver", info.driver);
        cJSON_AddStringToObject(o, "port", info.port);
        cJSON_AddNumberToObject(o, "usb_bcd", info.usb_bcd);
        cJSON_AddBoolToObject(o, "attached", cam->ops->is_attached(cam));
        cJSON_AddBoolToObject(o, "streaming", camera_streaming(d));
        cJSON_AddNumberToObject(o, "baseline_m", info.baseline_m);
        cJSON_AddNumberToObject(o, "depth_scale", info.depth_scale);
        cJSON_AddBoolToObject(o, "calibration_default", info.calibration_default);
        rsd_camera_mode def;
        if (cam->ops->get_default_mode(cam, &def) == 0)
                cJSON_AddItemToObject(o, "default_mode", mode_json(&def));
        rsd_camera_mode modes[MAX_MODES];
        int n = cam->ops->list_modes(cam, modes, MAX_MODES);
        if (n > MAX_MODES)
                n = MAX_MODES;
        cJSON *ma = cJSON_AddArrayToObject(o, "modes");
        cJSON *ia = cJSON_AddArrayToObject(o, "intrinsics");
        for (int i = 0; i < n; i++) {
                cJSON_AddItemToArray(ma, mode_json(&modes[i]));
                bool seen = false;
                for (int j = 0; j < i; j++)
                        seen |= modes[j].width == modes[i].width && modes[j].height == modes[i].height;
                rsd_intrinsics in;
                if (!seen && cam->ops->get_intrinsics(cam, &modes[i], &in) == 0)
                        cJSON_AddItemToArray(ia, intrinsics_json(&in));
        }
        rsd_camera_controls ctl;
        if (cam->ops->get_controls && cam->ops->get_controls(cam, &ctl) == 0) {
                cJSON *co = cJSON_AddObjectToObject(o, "controls");
                cJSON_AddBoolToObject(co, "emitter_on", ctl.emitter_on);
                cJSON_AddNumberToObject(co, "laser_power_mw", ctl.laser_power_mw);
                cJSON_AddNumberToObject(co, "exposure_us", ctl.exposure_us);
                cJSON_AddNumberToObject(co, "gain", ctl.gain);
        }
        rsd_usb_camera_stats st;
        if (rsd_camera_is_usb(cam) && rsd_usb_camera_get_stats(cam, &st) == 0)
                cJSON_AddItemToObject(o, "stream", usb_stats_json(&st));
        return 0;
}

static int m_device_set_controls(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        rsd_camera_controls w = {0};
        int64_t laser, exposure, gain;
        bool emitter;
        unsigned mask = 0;
        if (rsd_rpc_param_bool(r, params, "emitter_on", false, &emitter) < 0 ||
            rsd_rpc_param_int(r, params, "laser_power_mw", false, -1, 0, 65535, &laser) < 0 ||
            rsd_rpc_param_int(r, params, "exposure_us", false, -1, 1, 10000000, &exposure) < 0 ||
            rsd_rpc_param_int(r, params, "gain", false, -1, 0, 65535, &gain) < 0)
                return r->error_code;
        if (cJSON_GetObjectItemCaseSensitive(params, "emitter_on"))
                mask |= RSD_CAMERA_CTL_EMITTER, w.emitter_on = emitter;
        if (laser >= 0)
                mask |= RSD_CAMERA_CTL_LASER_POWER, w.laser_power_mw = (int)laser;
        if (exposure >= 0)
                mask |= RSD_CAMERA_CTL_EXPOSURE, w.exposure_us = (int)exposure;
        if (gain >= 0)
                mask |= RSD_CAMERA_CTL_GAIN, w.gain = (int)gain;
        if (!mask)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "give at least one of emitter_on, laser_power_mw, "
                                       "exposure_us, gain");
        rsd_camera *cam = d->camera;
        if (!cam || !cam->ops->is_attached(cam))
                return rsd_reply_error(r, RSD_RPC_NO_CAMERA, "no camera is attached");
        if (!cam->ops->set_controls)
                return rsd_reply_error(r, RSD_RPC_INVALID_STATE, "this camera source has no controls to set");
        if (d->recorder)
                return rsd_reply_error(r, RSD_RPC_BUSY, "a recording is running: a scene records one setting, so "
                                       "set the controls between recordings");
        int k = cam->ops->set_controls(cam, &w, mask);
        if (k == -ERANGE)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "the camera refuses a value (ranges on a D435: "
                                       "laser_power_mw 0..360 in steps of 30, exposure_us 1..200000, gain 16..248)");
        if (k == -EBUSY)
                return rsd_reply_error(r, RSD_RPC_BUSY, "the camera is streaming");
        if (k == -ENODEV)
                return rsd_reply_error(r, RSD_RPC_NO_CAMERA, "the camera went away");
        if (k < 0)
                return rsd_reply_error(r, RSD_RPC_INVALID_STATE, "cannot set the controls: %s", strerror(-k));
        rsd_camera_controls ctl;
        if (cam->ops->get_controls(cam, &ctl) < 0)
                return rsd_reply_error(r, RSD_RPC_NO_CAMERA, "cannot read the controls back");
        r->result = cJSON_CreateObject();
        cJSON *co = cJSON_AddObjectToObject(r->result, "controls");
        cJSON_AddBoolToObject(co, "emitter_on", ctl.emitter_on);
        cJSON_AddNumberToObject(co, "laser_power_mw", ctl.laser_power_mw);
        cJSON_AddNumberToObject(co, "exposure_us", ctl.exposure_us);
        cJSON_AddNumberToObject(co, "gain", ctl.gain);
        return 0;
}

static int m_scene_record(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        int64_t frames, w, h, fps;
        const char *label;
        if (rsd_rpc_param_int(r, params, "frames", false, 200, 1, 10000, &frames) < 0 ||
            rsd_rpc_param_str(r, params, "label", 200, &label) < 0 ||
            rsd_rpc_param_int(r, params, "width", false, 0, 1, 8192, &w) < 0 ||
            rsd_rpc_param_int(r, params, "height", false, 0, 1, 8192, &h) < 0 ||
            rsd_rpc_param_int(r, params, "fps", false, 0, 1, 1000, &fps) < 0)
                return r->error_code;
        if (d->stopping)
                return rsd_reply_error(r, RSD_RPC_SHUTTING_DOWN, "rsdd is stopping");
        if (!d->camera)
                return rsd_reply_error(r, RSD_RPC_NO_CAMERA, "no camera source is configured");
        if (!d->camera->ops->is_attached(d->camera))
                return rsd_reply_error(r, RSD_RPC_NO_CAMERA, "the camera is not attached");
        if (d->recorder)
                return rsd_reply_error(r, RSD_RPC_BUSY, "the camera is recording scene %lld already",
                                       (long long)rsd_recorder_scene_id(d->recorder));
        rsd_camera_mode want = {0}, mode;
        d->camera->ops->get_default_mode(d->camera, &want);
        if (w || h) {   /* a resolution given alone keeps the default rate if offered */
                want.width = (int)w;
                want.height = (int)h;
        }
        if (fps)
                want.fps = (int)fps;
        if (rsd_camera_find_mode(d->camera, &want, &mode) < 0)
                return rsd_reply_error(r, RSD_RPC_UNSUPPORTED_MODE, "the camera offers no mode %dx%d@%d",
                                       want.width, want.height, want.fps);
        rsd_record_params p = {.frames = (int)frames, .label = label ? label : "", .mode = mode};
        int64_t id;
        bool storage;
        int k = rsd_recorder_start(d, &p, &id, &storage);
        if (k < 0 && storage)
                return rsd_rpc_storage_error(d, r, k, "cannot start the recording");
        if (k == -ENODEV)
                return rsd_reply_error(r, RSD_RPC_NO_CAMERA, "the camera is not attached");
        if (k == -EBUSY)
                return rsd_reply_error(r, RSD_RPC_BUSY, "the camera is busy");
        if (k < 0)
                return rsd_reply_error(r, RSD_RPC_NO_CAMERA, "the camera could not start streaming: %s", strerror(-k));
        cJSON *o = cJSON_CreateObject();
        r->result = o;
        cJSON_AddNumberToObject(o, "scene_id", (double)id);
        cJSON_AddStringToObject(o, "state", "recording");
        cJSON_AddNumberToObject(o, "frames", (double)frames);
        cJSON_AddStringToObject(o, "label", p.label);
        cJSON_AddItemToObject(o, "mode", mode_json(&mode));
        return 0;
}

static int get_scene_id(rsd_reply *r, const cJSON *params, int64_t *id) {
        return rsd_rpc_param_int(r, params, "id", true, 0, 1, INT64_C(1) << 53, id);
}

static int m_scene_cancel(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        int64_t id;
        char state[32];
        if (get_scene_id(r, params, &id) < 0)
                return r->error_code;
        int k = rsd_store_scene_state(d->store, id, state, sizeof(state));
        if (k == -ENOENT)
                return rsd_reply_error(r, RSD_RPC_NOT_FOUND, "no scene %lld", (long long)id);
        if (k < 0)
                return rsd_rpc_storage_error(d, r, k, "cannot read the scene");
        if (!d->recorder || rsd_recorder_scene_id(d->recorder) != id)
                return rsd_reply_error(r, RSD_RPC_INVALID_STATE, "scene %lld is not recording (it is %s)",
                                       (long long)id, state);
        rsd_recorder_abort(d, "cancelled");
        r->result = cJSON_CreateObject();
        cJSON_AddNumberToObject(r->result, "scene_id", (double)id);
        cJSON_AddStringToObject(r->result, "state", "failed");
        return 0;
}

static const char *const scene_states[] = {"recording", "complete", "rejected", "failed"};

static int m_scene_list(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        const char *label, *state;
        int64_t limit, offset;
        if (rsd_rpc_param_str(r, params, "label", 200, &label) < 0 || rsd_rpc_param_str(r, params, "state", 32, &state) < 0 ||
            rsd_rpc_param_int(r, params, "limit", false, 1000, 1, 10000, &limit) < 0 ||
            rsd_rpc_param_int(r, params, "offset", false, 0, 0, INT32_MAX, &offset) < 0)
                return r->error_code;
        if (state) {
                bool ok = false;
                for (size_t i = 0; i < RSD_ARRAY_SIZE(scene_states); i++)
                        ok |= strcmp(state, scene_states[i]) == 0;
                if (!ok)
                        return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS,
                                               "parameter \"state\" must be recording, complete, rejected or failed");
        }
        int k = rsd_store_scene_list_json(d->store, label, state, (int)limit, (int)offset, &r->result);
        return k < 0 ? rsd_rpc_storage_error(d, r, k, "cannot list scenes") : 0;
}

static int m_scene_get(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        int64_t id;
        if (get_scene_id(r, params, &id) < 0)
                return r->error_code;
        int k = rsd_store_scene_json(d->store, id, true, &r->result);
        if (k == -ENOENT)
                return rsd_reply_error(r, RSD_RPC_NOT_FOUND, "no scene %lld", (long long)id);
        cJSON *frames = NULL, *processing = NULL;
        if (k == 0)
                k = rsd_store_scene_processing_json(d->store, id, &processing);
        if (k == 0)
                k = rsd_store_scene_frames_json(d->store, id, &frames);
        if (k < 0) {
                cJSON_Delete(processing);
                return rsd_rpc_storage_error(d, r, k, "cannot read the scene");
        }
        cJSON_AddItemToObject(r->result, "processing", processing);
        cJSON_ReplaceItemInObjectCaseSensitive(r->result, "frames", frames);
        return 0;
}

static int m_scene_delete(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        int64_t id;
        if (get_scene_id(r, params, &id) < 0)
                return r->error_code;
        if (d->recorder && rsd_recorder_scene_id(d->recorder) == id)
                return rsd_reply_error(r, RSD_RPC_INVALID_STATE,
                                       "scene %lld is recording; cancel it first", (long long)id);
        int k = rsd_store_scene_delete(d->store, id);
        if (k == -ENOENT)
                return rsd_reply_error(r, RSD_RPC_NOT_FOUND, "no scene %lld", (long long)id);
        if (k < 0)
                return rsd_rpc_storage_error(d, r, k, "cannot delete the scene");
        log_info("scene %lld: deleted", (long long)id);
        rsd_daemon_emit(d, RSD_TOPIC_SCENE, "scene.state", rsd_scene_state_params(id, "deleted", NULL));
        r->result = cJSON_CreateObject();
        cJSON_AddNumberToObject(r->result, "deleted", (double)id);
        return 0;
}

static int load_scene(rsd_daemon *d, rsd_reply *r, int64_t id, cJSON **ret) {
        int k = rsd_store_scene_json(d->store, id, true, ret);
        if (k == -ENOENT)
                return rsd_reply_error(r, RSD_RPC_NOT_FOUND, "no scene %lld", (long long)id);
        return k < 0 ? rsd_rpc_storage_error(d, r, k, "cannot read the scene") : 0;
}

static double num(const cJSON *o, const char *path1, const char *path2) {
        const cJSON *v = cJSON_GetObjectItemCaseSensitive(o, path1);
        if (path2)
                v = cJSON_GetObjectItemCaseSensitive(v, path2);
        return cJSON_IsNumber(v) ? v->valuedouble : 0;
}

static const char *str(const cJSON *o, const char *path1, const char *path2) {
        const cJSON *v = cJSON_GetObjectItemCaseSensitive(o, path1);
        if (path2)
                v = cJSON_GetObjectItemCaseSensitive(v, path2);
        return cJSON_IsString(v) ? v->valuestring : "";
}

/* Attaches a PNG or NPY file built from data: the encoders allocate, the reply owns.
 * Call the encoder first, then this: argument evaluation order is unspecified. */
static void attach_file(rsd_reply *r, const char *name, int k, uint8_t *data, size_t len) {
        if (k < 0 || !data)   /* a failed encoder allocated nothing; data may be an earlier, attached one */
                return;
        int64_t shape = (int64_t)len;
        rsd_reply_attach(r, name, "|u1", strstr(name, ".png") ? "png" : NULL, 1, &shape, data, len);
}

static void attach_npy_f32(rsd_reply *r, const char *name, const float *v, int w, int h) {
        void *npy = NULL;
        size_t len = 0;
        char err[RSD_NPY_ERR_MAX];
        int k = rsd_npy_encode(RSD_NPY_F4, v, (size_t)h, (size_t)w, &npy, &len, err, sizeof(err));
        attach_file(r, name, k, npy, len);
}

/* The consolidation's files for the first export page. */
static size_t export_gt_files(rsd_reply *r, const rsd_scene_gt *g, double scale) {
        size_t n = (size_t)g->width * g->height, before = r->n_atts, bytes = 0;
        uint16_t *u16 = malloc(n * 2);
        uint8_t *m8 = malloc(n), *png = NULL;
        size_t len = 0;
        if (u16 && m8) {
                for (size_t i = 0; i < n; i++)
                        u16[i] = (uint16_t)RSD_CLAMP(lround(g->proxy_gt[i] / scale), 0, 65535);
                {
                        int ke = rsd_png_encode_gray16(u16, g->width, g->height, 1, &png, &len);
                        attach_file(r, "proxy_gt.png", ke, png, len);
                }
                attach_npy_f32(r, "proxy_gt.npy", g->proxy_gt, g->width, g->height);
                for (size_t i = 0; i < n; i++)
                        m8[i] = g->pixel_class[i] == 1 ? 255 : g->pixel_class[i] == 2 ? 128 : 0;
                {
                        int ke = rsd_png_encode_gray8(m8, g->width, g->height, 1, &png, &len);
                        attach_file(r, "proxy_gt_mask.png", ke, png, len);
                }
                for (size_t i = 0; i < n; i++)
                        u16[i] = (uint16_t)RSD_CLAMP(lround(g->median[i]), 0, 65535);
                {
                        int ke = rsd_png_encode_gray16(u16, g->width, g->height, 1, &png, &len);
                        attach_file(r, "median.png", ke, png, len);
                }
                if (g->color_median_png) {
                        uint8_t *copy = malloc(g->color_median_len);
                        if (copy)
                                memcpy(copy, g->color_median_png, g->color_median_len);
                        attach_file(r, "color_median.png", copy ? 0 : -ENOMEM, copy, g->color_median_len);
                }
                if (g->ir_median_png) {
                        uint8_t *copy = malloc(g->ir_median_len);
                        if (copy)
                                memcpy(copy, g->ir_median_png, g->ir_median_len);
                        attach_file(r, "ir_median.png", copy ? 0 : -ENOMEM, copy, g->ir_median_len);
                }
        }
        free(u16);
        free(m8);
        for (size_t i = before; i < r->n_atts; i++)
                bytes += r->atts[i].nbytes;
        return bytes;
}

/* A frame's noise files: dropout/NNNNNN.png, residual/NNNNNN.npy, noise/NNNNNN.png. */
static size_t export_noise_files(rsd_reply *r, const rsd_scene_gt *g, const void *depth_png, size_t depth_len,
                                 int index, double scale, bool noise_png) {
        int w, h, ch, bits;
        void *raw = NULL;
        size_t n = (size_t)g->width * g->height, before = r->n_atts, bytes = 0;
        if (rsd_png_decode(depth_png, depth_len, &w, &h, &ch, &bits, &raw) < 0 || w != g->width || h != g->height ||
            ch != 1 || bits != 16) {
                free(raw);
                return 0;
        }
        float *res = malloc(n * 4), *scaled = malloc(n * 4);
        uint8_t *drop = malloc(n), *png = NULL;
        size_t len = 0;
        rsd_consolidate_params p;
        rsd_consolidate_params_init(&p);
        char name[64];
        if (res && scaled && drop &&
            rsd_noise_compute(raw, g->proxy_gt, w, h, scale, &p, res, drop, scaled, NULL) == 0) {
                for (size_t i = 0; i < n; i++)
                        drop[i] = drop[i] ? 255 : 0;
                snprintf(name, sizeof(name), "dropout/%06d.png", index);
                {
                        int ke = rsd_png_encode_gray8(drop, w, h, 1, &png, &len);
                        attach_file(r, name, ke, png, len);
                }
                snprintf(name, sizeof(name), "residual/%06d.npy", index);
                attach_npy_f32(r, name, res, w, h);
                if (noise_png) {   /* the thesis's 8-bit form: lossy, about 78 mm a level */
                        for (size_t i = 0; i < n; i++)
                                drop[i] = (uint8_t)lround(RSD_CLAMP(scaled[i], 0.0f, 1.0f) * 255);
                        snprintf(name, sizeof(name), "noise/%06d.png", index);
                        {
                        int ke = rsd_png_encode_gray8(drop, w, h, 1, &png, &len);
                        attach_file(r, name, ke, png, len);
                }
                }
        }
        free(raw);
        free(res);
        free(scaled);
        free(drop);
        for (size_t i = before; i < r->n_atts; i++)
                bytes += r->atts[i].nbytes;
        return bytes;
}

static int m_scene_export(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        int64_t id, start, count;
        bool want_noise, noise_png;
        if (get_scene_id(r, params, &id) < 0 ||
            rsd_rpc_param_int(r, params, "start", false, 0, 0, INT32_MAX, &start) < 0 ||
            rsd_rpc_param_int(r, params, "count", false, 16, 1, EXPORT_MAX_COUNT, &count) < 0 ||
            rsd_rpc_param_bool(r, params, "noise", true, &want_noise) < 0 ||
            rsd_rpc_param_bool(r, params, "noise_png", false, &noise_png) < 0)
                return r->error_code;
        cJSON *scene;
        if (load_scene(d, r, id, &scene) < 0)
                return r->error_code;
        int total = (int)num(scene, "frames", NULL);
        if (start > 0 && start >= total) {
                cJSON_Delete(scene);
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"start\" is %lld but scene %lld "
                                       "has %d frames", (long long)start, (long long)id, total);
        }
        cJSON *o = cJSON_CreateObject();
        r->result = o;
        cJSON_AddNumberToObject(o, "scene_id", (double)id);
        cJSON_AddNumberToObject(o, "total", total);
        cJSON_AddNumberToObject(o, "start", (double)start);
        cJSON *cj = cJSON_AddObjectToObject(o, "camera_json");
        cJSON_AddStringToObject(cj, "model", str(scene, "camera", "model"));
        cJSON_AddStringToObject(cj, "serial", str(scene, "camera", "serial"));
        cJSON_AddNumberToObject(cj, "width", num(scene, "width", NULL));
        cJSON_AddNumberToObject(cj, "height", num(scene, "height", NULL));
        cJSON_AddNumberToObject(cj, "fx", num(scene, "intrinsics", "fx"));
        cJSON_AddNumberToObject(cj, "fy", num(scene, "intrinsics", "fy"));
        cJSON_AddNumberToObject(cj, "cx", num(scene, "intrinsics", "cx"));
        cJSON_AddNumberToObject(cj, "cy", num(scene, "intrinsics", "cy"));
        cJSON_AddNumberToObject(cj, "depth_scale", num(scene, "camera", "depth_scale"));
        cJSON_AddNumberToObject(cj, "baseline_m", num(scene, "camera", "baseline_m"));
        cJSON_AddNumberToObject(cj, "fps", num(scene, "fps", NULL));
        cJSON_AddStringToObject(cj, "label", str(scene, "label", NULL));
        cJSON_AddNumberToObject(cj, "scene_id", (double)id);
        cJSON_AddNumberToObject(cj, "frames", total);
        double scale = num(scene, "camera", "depth_scale");
        cJSON_Delete(scene);
        cJSON *frames = cJSON_AddArrayToObject(o, "frames");
        size_t bytes = 0;
        rsd_scene_gt g;
        bool processed = rsd_scene_gt_load(d->store, id, &g) == 0;
        if (processed && start == 0)
                bytes += export_gt_files(r, &g, scale);
        for (int64_t i = start; i < start + count && i < total && bytes < EXPORT_PAGE_BYTES; i++) {
                rsd_frame_blobs b;
                int k = rsd_store_frame_get(d->store, id, (int)i, &b);
                if (k == -ENOENT)
                        continue;   /* a failed recording can have gaps */
                if (k < 0) {
                        if (processed)
                                rsd_scene_gt_free(&g);
                        return rsd_rpc_storage_error(d, r, k, "cannot read a frame");
                }
                cJSON *f = cJSON_CreateObject();
                cJSON_AddNumberToObject(f, "index", b.index);
                cJSON_AddNumberToObject(f, "timestamp_ms", b.timestamp_ms);
                cJSON_AddItemToArray(frames, f);
                char name[64];
                snprintf(name, sizeof(name), "depth/%06d.png", b.index);
                int64_t shape = (int64_t)b.depth_len;
                size_t depth_att = r->n_atts;
                bytes += b.depth_len + b.color_len + b.ir_len;
                if (rsd_reply_attach(r, name, "|u1", "png", 1, &shape, b.depth_png, b.depth_len) < 0) {
                        b.color_png = (free(b.color_png), NULL);
                        b.ir_png = (free(b.ir_png), NULL);
                } else {
                        /* the reply takes each blob, attached or not */
                        if (b.color_png) {
                                snprintf(name, sizeof(name), "color/%06d.png", b.index);
                                shape = (int64_t)b.color_len;
                                rsd_reply_attach(r, name, "|u1", "png", 1, &shape, b.color_png, b.color_len);
                        }
                        if (b.ir_png) {
                                snprintf(name, sizeof(name), "ir/%06d.png", b.index);
                                shape = (int64_t)b.ir_len;
                                rsd_reply_attach(r, name, "|u1", "png", 1, &shape, b.ir_png, b.ir_len);
                        }
                }
                /* depth_png now belongs to the reply, which lives until the reply is sent */
                if (processed && want_noise && r->n_atts > depth_att)
                        bytes += export_noise_files(r, &g, r->atts[depth_att].data, b.depth_len, b.index, scale,
                                                    noise_png);
        }
        if (processed)
                rsd_scene_gt_free(&g);
        return 0;
}

static int m_scene_frame(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        int64_t id, index;
        if (get_scene_id(r, params, &id) < 0 || rsd_rpc_param_int(r, params, "index", true, 0, 0, INT32_MAX, &index) < 0)
                return r->error_code;
        rsd_frame_blobs b;
        int k = rsd_store_frame_get(d->store, id, (int)index, &b);
        if (k == -ENOENT)
                return rsd_reply_error(r, RSD_RPC_NOT_FOUND, "no frame %lld in scene %lld", (long long)index,
                                       (long long)id);
        if (k < 0)
                return rsd_rpc_storage_error(d, r, k, "cannot read the frame");
        cJSON *o = cJSON_CreateObject();
        r->result = o;
        cJSON_AddNumberToObject(o, "scene_id", (double)id);
        cJSON_AddNumberToObject(o, "index", b.index);
        cJSON_AddNumberToObject(o, "timestamp_ms", b.timestamp_ms);
        cJSON_AddNumberToObject(o, "flags", b.flags);
        const struct { const char *name; void *png; size_t len; } parts[] = {
                {"depth", b.depth_png, b.depth_len}, {"color", b.color_png, b.color_len},
        };
        for (size_t i = 0; i < RSD_ARRAY_SIZE(parts) && !r->error_code; i++) {
                if (!parts[i].png)
                        continue;
                int w, h, ch, bits;
                void *px;
                k = rsd_png_decode(parts[i].png, parts[i].len, &w, &h, &ch, &bits, &px);
                if (k < 0) {
                        rsd_reply_error(r, RSD_RPC_INTERNAL_ERROR, "stored %s image of frame %lld is not a "
                                        "readable PNG", parts[i].name, (long long)index);
                        break;
                }
                int64_t shape[3] = {h, w, ch};
                size_t n = (size_t)w * h * ch * (bits / 8);
                rsd_reply_attach(r, parts[i].name, bits == 16 ? "<u2" : "|u1", NULL, ch == 1 ? 2 : 3, shape, px, n);
        }
        if (b.ir_png && !r->error_code) {
                /* Y8: the generic decode above would widen it to 16 bits */
                int w, h;
                uint8_t *px;
                if (rsd_png_decode_gray8(b.ir_png, b.ir_len, &w, &h, &px) < 0)
                        rsd_reply_error(r, RSD_RPC_INTERNAL_ERROR, "stored ir image of frame %lld is not a "
                                        "readable 8-bit PNG", (long long)index);
                else {
                        int64_t shape[2] = {h, w};
                        rsd_reply_attach(r, "ir", "|u1", NULL, 2, shape, px, (size_t)w * h);
                }
        }
        rsd_frame_blobs_free(&b);
        return r->error_code;
}

static int m_events_subscribe(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        static const struct { const char *name; unsigned bit; } topics[] = {
                {"scene", RSD_TOPIC_SCENE}, {"camera", RSD_TOPIC_CAMERA}, {"job", RSD_TOPIC_JOB},
        };
        const cJSON *t = params ? cJSON_GetObjectItemCaseSensitive(params, "topics") : NULL;
        unsigned mask = 0;
        if (!t || cJSON_IsNull(t)) {
                for (size_t i = 0; i < RSD_ARRAY_SIZE(topics); i++)
                        mask |= topics[i].bit;
        } else if (!cJSON_IsArray(t)) {
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"topics\" must be an array of strings");
        } else {
                const cJSON *e;
                cJSON_ArrayForEach(e, t) {
                        unsigned bit = 0;
                        for (size_t i = 0; cJSON_IsString(e) && i < RSD_ARRAY_SIZE(topics); i++)
                                if (strcmp(e->valuestring, topics[i].name) == 0)
                                        bit = topics[i].bit;
                        if (!bit)
                                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS,
                                                       "unknown topic in \"topics\" (known: scene, camera, job)");
                        mask |= bit;
                }
        }
        if (c)
                rsd_client_set_topics(c, mask);
        cJSON *o = cJSON_CreateObject();
        r->result = o;
        cJSON *arr = cJSON_AddArrayToObject(o, "topics");
        for (size_t i = 0; i < RSD_ARRAY_SIZE(topics); i++)
                if (mask & topics[i].bit)
                        cJSON_AddItemToArray(arr, cJSON_CreateString(topics[i].name));
        cJSON_AddNumberToObject(o, "queue_limit", (double)d->opt.client_queue_limit);
        return 0;
}

/* ---- consolidation, import, jobs ---- */

static int param_real(rsd_reply *r, const cJSON *params, const char *name, double min, double max, cJSON *copy_to) {
        const cJSON *v = params ? cJSON_GetObjectItemCaseSensitive(params, name) : NULL;
        if (!v || cJSON_IsNull(v))
                return 0;
        if (!cJSON_IsNumber(v) || !(v->valuedouble >= min && v->valuedouble <= max))
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"%s\" must be a number from %g to %g",
                                       name, min, max);
        cJSON_AddNumberToObject(copy_to, name, v->valuedouble);
        return 0;
}

int rsd_rpc_no_jobs(rsd_daemon *d, rsd_reply *r) {
        if (d->stopping)
                return rsd_reply_error(r, RSD_RPC_SHUTTING_DOWN, "rsdd is stopping");
        if (!d->jobs)
                return rsd_reply_error(r, RSD_RPC_INTERNAL_ERROR, "background jobs are not available");
        return 0;
}

int rsd_rpc_submitted(rsd_daemon *d, rsd_reply *r, int k, int64_t job_id) {
        if (k == -ENOBUFS)
                return rsd_reply_error(r, RSD_RPC_BUSY, "too many jobs are queued");
        if (k < 0)
                return rsd_rpc_storage_error(d, r, k, "cannot queue the job");
        r->result = cJSON_CreateObject();
        cJSON_AddNumberToObject(r->result, "job_id", (double)job_id);
        cJSON_AddStringToObject(r->result, "state", "queued");
        return 0;
}

static int m_scene_import(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        const char *path, *label, *format;
        if (rsd_rpc_param_str(r, params, "path", 4000, &path) < 0 || rsd_rpc_param_str(r, params, "label", 200, &label) < 0 ||
            rsd_rpc_param_str(r, params, "format", 16, &format) < 0 || rsd_rpc_no_jobs(d, r) < 0)
                return r->error_code;
        if (!path)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "missing parameter \"path\"");
        if (path[0] != '/')
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"path\" must be absolute (rsdd has "
                                       "its own working directory)");
        if (format && strcmp(format, "auto") && strcmp(format, "export") && strcmp(format, "thesis") &&
            strcmp(format, "bag"))
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"format\" must be auto, export, "
                                       "thesis or bag");
        if (access(path, F_OK) < 0)
                return rsd_reply_error(r, RSD_RPC_NOT_FOUND, "%s: %s (as seen by rsdd)", path, strerror(errno));
        cJSON *p = cJSON_CreateObject();
        cJSON_AddStringToObject(p, "path", path);
        cJSON_AddStringToObject(p, "label", label ? label : "");
        cJSON_AddStringToObject(p, "format", format ? format : "auto");
        int64_t id = 0;
        int k = rsd_jobs_submit(d->jobs, "import", p, 0, &id);
        return rsd_rpc_submitted(d, r, k, id);
}

static int m_scene_process(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        int64_t id = 0, max_frames = 0, min_kept = -1, close_d = -1;
        bool all = false;
        cJSON *p = cJSON_CreateObject();
        if (rsd_rpc_param_int(r, params, "id", false, 0, 1, INT64_C(1) << 53, &id) < 0 ||
            rsd_rpc_param_bool(r, params, "all", false, &all) < 0 ||
            rsd_rpc_param_int(r, params, "max_frames", false, 0, 1, 100000, &max_frames) < 0 ||
            rsd_rpc_param_int(r, params, "min_kept", false, -1, 0, 100000, &min_kept) < 0 ||
            rsd_rpc_param_int(r, params, "close_diameter", false, -1, 0, 101, &close_d) < 0 ||
            param_real(r, params, "motion_threshold", 0, 255, p) < 0 ||
            param_real(r, params, "motion_max_fraction", 0, 1, p) < 0 || rsd_rpc_no_jobs(d, r) < 0) {
                cJSON_Delete(p);
                return r->error_code;
        }
        if (!id == !all) {
                cJSON_Delete(p);
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "give either \"id\" or \"all\": true");
        }
        if (max_frames)
                cJSON_AddNumberToObject(p, "max_frames", (double)max_frames);
        if (min_kept >= 0)
                cJSON_AddNumberToObject(p, "min_kept", (double)min_kept);
        if (close_d >= 0)
                cJSON_AddNumberToObject(p, "close_diameter", (double)close_d);
        cJSON *ids = cJSON_AddArrayToObject(p, "scenes");
        if (id) {
                char state[32];
                int k = rsd_store_scene_state(d->store, id, state, sizeof(state));
                if (k == -ENOENT) {
                        cJSON_Delete(p);
                        return rsd_reply_error(r, RSD_RPC_NOT_FOUND, "no scene %lld", (long long)id);
                }
                if (k < 0) {
                        cJSON_Delete(p);
                        return rsd_rpc_storage_error(d, r, k, "cannot read the scene");
                }
                if (strcmp(state, "complete") != 0 && strcmp(state, "rejected") != 0) {
                        cJSON_Delete(p);
                        return rsd_reply_error(r, RSD_RPC_INVALID_STATE, "scene %lld is %s; only complete or "
                                               "rejected scenes can be processed", (long long)id, state);
                }
                cJSON_AddItemToArray(ids, cJSON_CreateNumber((double)id));
        } else {
                cJSON *list;
                for (int pass = 0; pass < 2; pass++) {
                        int k = rsd_store_scene_list_json(d->store, NULL, pass ? "rejected" : "complete", 10000, 0, &list);
                        if (k < 0) {
                                cJSON_Delete(p);
                                return rsd_rpc_storage_error(d, r, k, "cannot list scenes");
                        }
                        const cJSON *e;
                        cJSON_ArrayForEach(e, cJSON_GetObjectItem(list, "scenes"))
                                cJSON_AddItemToArray(ids, cJSON_CreateNumber(cJSON_GetObjectItem(e, "id")->valuedouble));
                        cJSON_Delete(list);
                }
                if (cJSON_GetArraySize(ids) == 0) {
                        cJSON_Delete(p);
                        return rsd_reply_error(r, RSD_RPC_NOT_FOUND, "no complete or rejected scene to process");
                }
        }
        cJSON *ids_copy = cJSON_Duplicate(ids, 1);
        int64_t job = 0;
        int k = rsd_jobs_submit(d->jobs, "process", p, id, &job);
        if (rsd_rpc_submitted(d, r, k, job) < 0) {
                cJSON_Delete(ids_copy);
                return r->error_code;
        }
        cJSON_AddItemToObject(r->result, "scenes", ids_copy);
        return 0;
}

static int load_gt(rsd_daemon *d, rsd_reply *r, int64_t id, rsd_scene_gt *g) {
        char state[32];
        int k = rsd_store_scene_state(d->store, id, state, sizeof(state));
        if (k == -ENOENT)
                return rsd_reply_error(r, RSD_RPC_NOT_FOUND, "no scene %lld", (long long)id);
        if (k == 0)
                k = rsd_scene_gt_load(d->store, id, g);
        if (k == -ENOENT)
                return rsd_reply_error(r, RSD_RPC_INVALID_STATE, "scene %lld is not processed (scene.process)",
                                       (long long)id);
        return k < 0 ? rsd_rpc_storage_error(d, r, k, "cannot read the scene's ground truth") : 0;
}

/* Attaches a copy of an array. */
static int attach_copy(rsd_reply *r, const char *name, const char *dtype, int ndim, const int64_t *shape,
                       const void *data, size_t nbytes) {
        void *p = malloc(nbytes ? nbytes : 1);
        if (!p)
                return rsd_reply_error(r, RSD_RPC_INTERNAL_ERROR, "out of memory");
        memcpy(p, data, nbytes);
        return rsd_reply_attach(r, name, dtype, NULL, ndim, shape, p, nbytes);
}

static int m_scene_gt(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        int64_t id;
        rsd_scene_gt g;
        if (get_scene_id(r, params, &id) < 0 || load_gt(d, r, id, &g) < 0)
                return r->error_code;
        size_t n = (size_t)g.width * g.height;
        int64_t s2[2] = {g.height, g.width}, s3[3] = {g.height, g.width, 3};
        cJSON *scene = NULL;
        rsd_store_scene_json(d->store, id, true, &scene);
        r->result = cJSON_CreateObject();
        cJSON_AddNumberToObject(r->result, "scene_id", (double)id);
        cJSON_AddNumberToObject(r->result, "width", g.width);
        cJSON_AddNumberToObject(r->result, "height", g.height);
        cJSON_AddNumberToObject(r->result, "depth_scale", num(scene, "camera", "depth_scale"));
        cJSON_Delete(scene);
        attach_copy(r, "proxy_gt", "<f4", 2, s2, g.proxy_gt, n * 4);
        attach_copy(r, "median", "<f4", 2, s2, g.median, n * 4);
        attach_copy(r, "valid_count", "<u2", 2, s2, g.valid_count, n * 2);
        attach_copy(r, "pixel_class", "|u1", 2, s2, g.pixel_class, n);
        int w, h, ch, bits;
        void *px = NULL;
        if (g.color_median_png && rsd_png_decode(g.color_median_png, g.color_median_len, &w, &h, &ch, &bits, &px) == 0 &&
            w == g.width && h == g.height && ch == 3)
                rsd_reply_attach(r, "color_median", "|u1", NULL, 3, s3, px, n * 3);
        else
                free(px);
        uint8_t *ir = NULL;
        if (g.ir_median_png && rsd_png_decode_gray8(g.ir_median_png, g.ir_median_len, &w, &h, &ir) == 0 &&
            w == g.width && h == g.height)
                rsd_reply_attach(r, "ir_median", "|u1", NULL, 2, s2, ir, n);
        else
                free(ir);
        float *truth;
        if (rsd_scene_truth_load(d->store, id, &w, &h, &truth) == 0) {
                if (w == g.width && h == g.height)
                        rsd_reply_attach(r, "truth", "<f4", NULL, 2, s2, truth, n * 4);
                else
                        free(truth);
        }
        rsd_scene_gt_free(&g);
        return r->error_code;
}

static int m_scene_noise(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        int64_t id, index;
        rsd_scene_gt g;
        if (get_scene_id(r, params, &id) < 0 || rsd_rpc_param_int(r, params, "index", true, 0, 0, INT32_MAX, &index) < 0 ||
            load_gt(d, r, id, &g) < 0)
                return r->error_code;
        size_t n = (size_t)g.width * g.height;
        uint16_t *raw = NULL;
        uint8_t *color = NULL;
        cJSON *scene = NULL;
        int k = rsd_scene_frame_decode(d->store, id, (int)index, g.width, g.height, &raw, &color);
        free(color);
        if (k == -ENOENT) {
                rsd_scene_gt_free(&g);
                return rsd_reply_error(r, RSD_RPC_NOT_FOUND, "no frame %lld in scene %lld", (long long)index, (long long)id);
        }
        if (k < 0) {
                rsd_scene_gt_free(&g);
                return rsd_reply_error(r, RSD_RPC_INTERNAL_ERROR, "frame %lld cannot be read", (long long)index);
        }
        rsd_store_scene_json(d->store, id, true, &scene);
        double scale = num(scene, "camera", "depth_scale");
        cJSON_Delete(scene);
        rsd_consolidate_params p;
        rsd_consolidate_params_init(&p);
        float *res = malloc(n * 4), *scaled = malloc(n * 4);
        uint8_t *drop = malloc(n);
        rsd_noise_stats st;
        if (!res || !scaled || !drop || rsd_noise_compute(raw, g.proxy_gt, g.width, g.height, scale, &p, res, drop,
                                                          scaled, &st) < 0) {
                free(res), free(scaled), free(drop), free(raw);
                rsd_scene_gt_free(&g);
                return rsd_reply_error(r, RSD_RPC_INTERNAL_ERROR, "cannot compute the noise of frame %lld", (long long)index);
        }
        free(raw);
        cJSON *frames = NULL;
        bool rejected = false;
        if (rsd_store_scene_frames_json(d->store, id, &frames) == 0) {
                const cJSON *f = cJSON_GetArrayItem(frames, (int)index);
                rejected = cJSON_IsTrue(cJSON_GetObjectItem(f, "rejected"));
        }
        cJSON_Delete(frames);
        int64_t s2[2] = {g.height, g.width};
        r->result = cJSON_CreateObject();
        cJSON_AddNumberToObject(r->result, "scene_id", (double)id);
        cJSON_AddNumberToObject(r->result, "index", (double)index);
        cJSON_AddBoolToObject(r->result, "rejected", rejected);
        cJSON_AddNumberToObject(r->result, "mean_m", st.mean_m);
        cJSON_AddNumberToObject(r->result, "rms_m", st.rms_m);
        rsd_reply_attach(r, "residual", "<f4", NULL, 2, s2, res, n * 4);
        rsd_reply_attach(r, "dropout", "|u1", NULL, 2, s2, drop, n);
        rsd_reply_attach(r, "scaled", "<f4", NULL, 2, s2, scaled, n * 4);
        rsd_scene_gt_free(&g);
        return 0;
}

static int m_scene_render(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        int64_t id, index;
        rsd_scene_gt g;
        if (get_scene_id(r, params, &id) < 0 || rsd_rpc_param_int(r, params, "index", false, -1, 0, INT32_MAX, &index) < 0 ||
            load_gt(d, r, id, &g) < 0)
                return r->error_code;
        rsd_scene_gt_free(&g);
        rsd_scene_render_out out = {0};
        int k = rsd_scene_render(d->store, id, (int)index, &out);
        if (k == -ENOENT)
                return rsd_reply_error(r, RSD_RPC_NOT_FOUND, "no frame %lld in scene %lld", (long long)index, (long long)id);
        if (k < 0)
                return rsd_reply_error(r, RSD_RPC_INTERNAL_ERROR, "cannot render scene %lld: %s", (long long)id, strerror(-k));
        r->result = cJSON_CreateObject();
        cJSON_AddNumberToObject(r->result, "scene_id", (double)id);
        cJSON_AddNumberToObject(r->result, "index", out.index);
        cJSON_AddNumberToObject(r->result, "width", out.width);
        cJSON_AddNumberToObject(r->result, "height", out.height);
        int64_t shape = (int64_t)out.len;
        rsd_reply_attach(r, "render.png", "|u1", "png", 1, &shape, out.png, out.len);
        return 0;
}

static const char *const job_states[] = {"queued", "running", "done", "failed", "cancelled"};

static int m_job_list(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        const char *state;
        int64_t limit;
        if (rsd_rpc_param_str(r, params, "state", 16, &state) < 0 || rsd_rpc_param_int(r, params, "limit", false, 100, 1, 10000, &limit) < 0 ||
            rsd_rpc_no_jobs(d, r) < 0)
                return r->error_code;
        bool ok = !state;
        for (size_t i = 0; state && i < RSD_ARRAY_SIZE(job_states); i++)
                ok |= strcmp(state, job_states[i]) == 0;
        if (!ok)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"state\" must be queued, running, done, "
                                       "failed or cancelled");
        int k = rsd_jobs_list_json(d->jobs, state, (int)limit, &r->result);
        return k < 0 ? rsd_rpc_storage_error(d, r, k, "cannot list jobs") : 0;
}

static int m_job_get(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        int64_t id;
        if (rsd_rpc_param_int(r, params, "id", true, 0, 1, INT64_C(1) << 53, &id) < 0 || rsd_rpc_no_jobs(d, r) < 0)
                return r->error_code;
        int k = rsd_jobs_get_json(d->jobs, id, &r->result);
        if (k == -ENOENT)
                return rsd_reply_error(r, RSD_RPC_NOT_FOUND, "no job %lld", (long long)id);
        return k < 0 ? rsd_rpc_storage_error(d, r, k, "cannot read the job") : 0;
}

static int m_job_log(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        int64_t id, after, limit;
        if (rsd_rpc_param_int(r, params, "id", true, 0, 1, INT64_C(1) << 53, &id) < 0 ||
            rsd_rpc_param_int(r, params, "after", false, 0, 0, INT64_C(1) << 53, &after) < 0 ||
            rsd_rpc_param_int(r, params, "limit", false, 1000, 1, 10000, &limit) < 0 || rsd_rpc_no_jobs(d, r) < 0)
                return r->error_code;
        int k = rsd_jobs_log_json(d->jobs, id, after, (int)limit, &r->result);
        if (k == -ENOENT)
                return rsd_reply_error(r, RSD_RPC_NOT_FOUND, "no job %lld", (long long)id);
        return k < 0 ? rsd_rpc_storage_error(d, r, k, "cannot read the job's log") : 0;
}

static int m_job_cancel(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        int64_t id;
        if (rsd_rpc_param_int(r, params, "id", true, 0, 1, INT64_C(1) << 53, &id) < 0 || rsd_rpc_no_jobs(d, r) < 0)
                return r->error_code;
        int k = rsd_jobs_cancel(d->jobs, id);
        if (k == -ENOENT)
                return rsd_reply_error(r, RSD_RPC_NOT_FOUND, "no job %lld", (long long)id);
        if (k == -EALREADY)
                return rsd_reply_error(r, RSD_RPC_INVALID_STATE, "job %lld has ended already", (long long)id);
        if (k < 0)
                return rsd_rpc_storage_error(d, r, k, "cannot cancel the job");
        k = rsd_jobs_get_json(d->jobs, id, &r->result);
        return k < 0 ? rsd_rpc_storage_error(d, r, k, "cannot read the job") : 0;
}

static const rsd_method methods[] = {
        {"daemon.status",    m_daemon_status,    {NULL}},
        {"device.list",      m_device_list,      {NULL}},
        {"device.info",      m_device_info,      {"serial"}},
        {"device.set_controls", m_device_set_controls, {"emitter_on", "laser_power_mw", "exposure_us", "gain"}},
        {"scene.record",     m_scene_record,     {"frames", "label", "width", "height", "fps"}},
        {"scene.cancel",     m_scene_cancel,     {"id"}},
        {"scene.list",       m_scene_list,       {"label", "state", "limit", "offset"}},
        {"scene.get",        m_scene_get,        {"id"}},
        {"scene.delete",     m_scene_delete,     {"id"}},
        {"scene.export",     m_scene_export,     {"id", "start", "count", "noise", "noise_png"}},
        {"scene.frame",      m_scene_frame,      {"id", "index"}},
        {"scene.import",     m_scene_import,     {"path", "label", "format"}},
        {"scene.process",    m_scene_process,    {"id", "all", "motion_threshold", "motion_max_fraction", "min_kept",
                                                  "close_diameter", "max_frames"}},
        {"scene.gt",         m_scene_gt,         {"id"}},
        {"scene.noise",      m_scene_noise,      {"id", "index"}},
        {"scene.render",     m_scene_render,     {"id", "index"}},
        {"job.list",         m_job_list,         {"state", "limit"}},
        {"job.get",          m_job_get,          {"id"}},
        {"job.log",          m_job_log,          {"id", "after", "limit"}},
        {"job.cancel",       m_job_cancel,       {"id"}},
        {"events.subscribe", m_events_subscribe, {"topics"}},
        {"model.effects",    rsd_rpc_model_effects, {"camera"}},
        {"model.create",     rsd_rpc_model_create,  {"name", "camera", "effects", "params"}},
        {"model.list",       rsd_rpc_model_list,    {NULL}},
        {"model.get",        rsd_rpc_model_get,     {"name", "version"}},
        {"model.delete",     rsd_rpc_model_delete,  {"name"}},
        {"model.add_effect", rsd_rpc_model_add_effect, {"name", "effect"}},
        {"model.remove_effect", rsd_rpc_model_remove_effect, {"name", "effect"}},
        {"model.history",    rsd_rpc_model_history, {"name"}},
        {"model.fit",        rsd_rpc_model_fit,     {"name", "version", "scenes", "label", "val_scenes", "max_pixels",
                                                     "samples", "gt"}},
        {"model.compare",    rsd_rpc_model_compare, {"name", "version", "scenes", "label", "samples", "gt"}},
        {"model.diagnose",   rsd_rpc_model_diagnose, {"name", "version", "candidates", "max_pixels", "gt"}},
        {"model.result",     rsd_rpc_model_result,  {"name", "kind", "version", "maps"}},
        {"model.weights",    rsd_rpc_model_weights, {"name", "version", "offset", "max_bytes"}},
        {"augment.open",     rsd_rpc_augment_open,  {"generator", "scenes", "label", "gt", "batch", "width", "height",
                                                     "seed", "rank", "world", "lookahead", "per_scene", "start", "files",
                                                     "transport", "image"}},
        {"augment.next",     rsd_rpc_augment_next,  {"stream", "release"}},
        {"augment.close",    rsd_rpc_augment_close, {"stream"}},
        {"augment.release",  rsd_rpc_augment_release, {"stream", "release"}},
        {"train.start",      rsd_rpc_train_start,   {"kind", "name", "scenes", "label", "val_scenes", "size", "epochs",
                                                     "patience", "batch", "seed", "samples", "val_frames", "gt", "variant",
                                                     "config"}},
};

const char *rsd_rpc_method_name(int i) {
        return i >= 0 && (size_t)i < RSD_ARRAY_SIZE(methods) ? methods[i].name : NULL;
}

void rsd_rpc_dispatch(rsd_client *c, const char *method, const cJSON *params, rsd_reply *reply, void *user) {
        rsd_daemon *d = user;
        for (size_t i = 0; i < RSD_ARRAY_SIZE(methods); i++) {
                const rsd_method *m = &methods[i];
                if (strcmp(m->name, method) != 0)
                        continue;
                if (params && check_param_names(reply, m, params) < 0)
                        return;
                if (reply->n_in_atts && m->fn != rsd_rpc_augment_open) {
                        rsd_reply_error(reply, RSD_RPC_INVALID_PARAMS, "%s takes no attachments (augment.open is the "
                                        "one method that does)", method);
                        return;
                }
                log_debug("rpc: %s", method);
                if (m->fn(d, c, params, reply) < 0 || reply->error_code) {
                        cJSON_Delete(reply->result);
                        reply->result = NULL;
                        if (!reply->error_code)
                                rsd_reply_error(reply, RSD_RPC_INTERNAL_ERROR, "%s failed", method);
                }
                return;
        }
        rsd_reply_error(reply, RSD_RPC_METHOD_NOT_FOUND, "no method \"%.100s\"", method);
}
