/* The daemon's shared helpers (daemon.h): events, systemd status, camera registration. */
#include "daemon/daemon.h"

#include <stdio.h>

#include "daemon/jobs/jobs.h"
#include "daemon/notify.h"
#include "daemon/scene/recorder.h"

void rsd_daemon_emit(rsd_daemon *d, unsigned topic, const char *method, cJSON *params) {
        cJSON *m = rsd_msg_notification(method, params);
        if (m && d->server)
                rsd_server_broadcast(d->server, topic, m);
        cJSON_Delete(m);
}

cJSON *rsd_scene_state_params(int64_t scene_id, const char *state, const char *reason) {
        cJSON *p = cJSON_CreateObject();
        if (!p)
                return NULL;
        cJSON_AddNumberToObject(p, "scene_id", (double)scene_id);
        cJSON_AddStringToObject(p, "state", state);
        if (reason)
                cJSON_AddStringToObject(p, "reason", reason);
        else
                cJSON_AddNullToObject(p, "reason");
        return p;
}

void rsd_daemon_status_changed(rsd_daemon *d) {
        char buf[320], cam[96] = "no camera", rec[96] = "idle";
        rsd_camera_info info;
        if (d->camera && d->camera->ops->get_info(d->camera, &info) == 0)
                snprintf(cam, sizeof(cam), "%s %s %s", info.model, info.serial,
                         d->camera->ops->is_attached(d->camera) ? "attached" : "detached");
        if (d->recorder)
                snprintf(rec, sizeof(rec), "recording scene %lld (%d/%d frames)",
                         (long long)rsd_recorder_scene_id(d->recorder), rsd_recorder_frames_done(d->recorder),
                         rsd_recorder_frames_total(d->recorder));
        snprintf(buf, sizeof(buf), "STATUS=camera: %s; %s; jobs: %d running, %d queued", cam, rec,
                 d->jobs ? rsd_jobs_running(d->jobs) : 0, d->jobs ? rsd_jobs_queued(d->jobs) : 0);
        rsd_notify(buf);
}

int rsd_daemon_register_camera(rsd_daemon *d) {
        rsd_camera *cam = d->camera;
        rsd_camera_info info;
        int k = cam->ops->get_info(cam, &info);
        if (k < 0)
                return k;
        rsd_camera_mode modes[64];
        rsd_intrinsics intr[64];
        int n = cam->ops->list_modes(cam, modes, 64), ni = 0;
        for (int i = 0; i < n && i < 64; i++) {
                bool seen = false;
                for (int j = 0; j < ni; j++)
                        seen |= intr[j].width == modes[i].width && intr[j].height == modes[i].height;
                if (!seen && cam->ops->get_intrinsics(cam, &modes[i], &intr[ni]) == 0)
                        ni++;
        }
        return rsd_store_camera_upsert(d->store, &info, intr, ni, &d->camera_db_id);
}

