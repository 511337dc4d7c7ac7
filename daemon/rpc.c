#include "daemon/rpc.h"

#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "common/log.h"
#include "common/util.h"
#include "daemon/image/image.h"
#include "daemon/scene/recorder.h"
#include "proto/errors.h"

#define MAX_PARAMS 8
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

static int param_int(rsd_reply *r, const cJSON *params, const char *name, bool required, int64_t def,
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

static int param_str(rsd_reply *r, const cJSON *params, const char *name, size_t max_len, const char **out) {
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

static int storage_error(rsd_daemon *d, rsd_reply *r, int k, const char *what) {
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
                return storage_error(d, r, k, "cannot count scenes");
        cJSON_AddItemToObject(o, "scenes", counts);
        cJSON *jobs = cJSON_AddObjectToObject(o, "jobs");
        cJSON_AddNumberToObject(jobs, "running", d->recorder ? 1 : 0);
        cJSON_AddNumberToObject(jobs, "queued", 0);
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

static int m_device_info(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        const char *serial;
        if (param_str(r, params, "serial", 64, &serial) < 0)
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
        return 0;
}

static int m_scene_record(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        int64_t frames, w, h, fps;
        const char *label;
        if (param_int(r, params, "frames", false, 200, 1, 10000, &frames) < 0 ||
            param_str(r, params, "label", 200, &label) < 0 ||
            param_int(r, params, "width", false, 0, 1, 8192, &w) < 0 ||
            param_int(r, params, "height", false, 0, 1, 8192, &h) < 0 ||
            param_int(r, params, "fps", false, 0, 1, 1000, &fps) < 0)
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
        int k = rsd_recorder_start(d, &p, &id);
        if (k == -ENODEV)
                return rsd_reply_error(r, RSD_RPC_NO_CAMERA, "the camera is not attached");
        if (k == -EBUSY)
                return rsd_reply_error(r, RSD_RPC_BUSY, "the camera is busy");
        if (k < 0 && d->recorder == NULL && k != -EINVAL)
                return storage_error(d, r, k, "cannot start the recording");
        if (k < 0)
                return rsd_reply_error(r, RSD_RPC_INTERNAL_ERROR, "cannot start the recording: %s", strerror(-k));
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
        return param_int(r, params, "id", true, 0, 1, INT64_C(1) << 53, id);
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
                return storage_error(d, r, k, "cannot read the scene");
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
        if (param_str(r, params, "label", 200, &label) < 0 || param_str(r, params, "state", 32, &state) < 0 ||
            param_int(r, params, "limit", false, 1000, 1, 10000, &limit) < 0 ||
            param_int(r, params, "offset", false, 0, 0, INT32_MAX, &offset) < 0)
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
        return k < 0 ? storage_error(d, r, k, "cannot list scenes") : 0;
}

static int m_scene_get(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        int64_t id;
        if (get_scene_id(r, params, &id) < 0)
                return r->error_code;
        int k = rsd_store_scene_json(d->store, id, true, &r->result);
        if (k == -ENOENT)
                return rsd_reply_error(r, RSD_RPC_NOT_FOUND, "no scene %lld", (long long)id);
        return k < 0 ? storage_error(d, r, k, "cannot read the scene") : 0;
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
                return storage_error(d, r, k, "cannot delete the scene");
        log_info("scene %lld: deleted", (long long)id);
        cJSON *p = cJSON_CreateObject();
        cJSON_AddNumberToObject(p, "scene_id", (double)id);
        cJSON_AddStringToObject(p, "state", "deleted");
        cJSON_AddNullToObject(p, "reason");
        rsd_daemon_emit(d, RSD_TOPIC_SCENE, "scene.state", p);
        r->result = cJSON_CreateObject();
        cJSON_AddNumberToObject(r->result, "deleted", (double)id);
        return 0;
}

static int load_scene(rsd_daemon *d, rsd_reply *r, int64_t id, cJSON **ret) {
        int k = rsd_store_scene_json(d->store, id, true, ret);
        if (k == -ENOENT)
                return rsd_reply_error(r, RSD_RPC_NOT_FOUND, "no scene %lld", (long long)id);
        return k < 0 ? storage_error(d, r, k, "cannot read the scene") : 0;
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

static int m_scene_export(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        int64_t id, start, count;
        if (get_scene_id(r, params, &id) < 0 ||
            param_int(r, params, "start", false, 0, 0, INT32_MAX, &start) < 0 ||
            param_int(r, params, "count", false, 16, 1, EXPORT_MAX_COUNT, &count) < 0)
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
        cJSON_Delete(scene);
        cJSON *frames = cJSON_AddArrayToObject(o, "frames");
        size_t bytes = 0;
        for (int64_t i = start; i < start + count && i < total && bytes < EXPORT_PAGE_BYTES; i++) {
                rsd_frame_blobs b;
                int k = rsd_store_frame_get(d->store, id, (int)i, &b);
                if (k == -ENOENT)
                        continue;   /* a failed recording can have gaps */
                if (k < 0)
                        return storage_error(d, r, k, "cannot read a frame");
                cJSON *f = cJSON_CreateObject();
                cJSON_AddNumberToObject(f, "index", b.index);
                cJSON_AddNumberToObject(f, "timestamp_ms", b.timestamp_ms);
                cJSON_AddItemToArray(frames, f);
                char name[64];
                snprintf(name, sizeof(name), "depth/%06d.png", b.index);
                int64_t shape = (int64_t)b.depth_len;
                bytes += b.depth_len + b.color_len;
                if (rsd_reply_attach(r, name, "|u1", "png", 1, &shape, b.depth_png, b.depth_len) < 0)
                        b.color_png = (free(b.color_png), NULL);
                else if (b.color_png) {
                        snprintf(name, sizeof(name), "color/%06d.png", b.index);
                        shape = (int64_t)b.color_len;
                        rsd_reply_attach(r, name, "|u1", "png", 1, &shape, b.color_png, b.color_len);
                }
        }
        return 0;
}

static int m_scene_frame(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        int64_t id, index;
        if (get_scene_id(r, params, &id) < 0 || param_int(r, params, "index", true, 0, 0, INT32_MAX, &index) < 0)
                return r->error_code;
        rsd_frame_blobs b;
        int k = rsd_store_frame_get(d->store, id, (int)index, &b);
        if (k == -ENOENT)
                return rsd_reply_error(r, RSD_RPC_NOT_FOUND, "no frame %lld in scene %lld", (long long)index,
                                       (long long)id);
        if (k < 0)
                return storage_error(d, r, k, "cannot read the frame");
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
        rsd_frame_blobs_free(&b);
        return r->error_code;
}

static int m_events_subscribe(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        static const struct { const char *name; unsigned bit; } topics[] = {
                {"scene", RSD_TOPIC_SCENE}, {"camera", RSD_TOPIC_CAMERA},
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
                                                       "unknown topic in \"topics\" (known: scene, camera)");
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

static const rsd_method methods[] = {
        {"daemon.status",    m_daemon_status,    {NULL}},
        {"device.list",      m_device_list,      {NULL}},
        {"device.info",      m_device_info,      {"serial"}},
        {"scene.record",     m_scene_record,     {"frames", "label", "width", "height", "fps"}},
        {"scene.cancel",     m_scene_cancel,     {"id"}},
        {"scene.list",       m_scene_list,       {"label", "state", "limit", "offset"}},
        {"scene.get",        m_scene_get,        {"id"}},
        {"scene.delete",     m_scene_delete,     {"id"}},
        {"scene.export",     m_scene_export,     {"id", "start", "count"}},
        {"scene.frame",      m_scene_frame,      {"id", "index"}},
        {"events.subscribe", m_events_subscribe, {"topics"}},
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
