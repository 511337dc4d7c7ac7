/* Recording a static scene: frames from the camera → PNG encoding on the thread pool →
 * one SQLite transaction per frame on the loop thread.
 *
 * The scene row is committed as 'recording' before the first frame, and set 'complete'
 * only once every frame is stored; any failure (unplug, stream error, storage, cancel,
 * shutdown) ends it 'failed' with a reason. A process killed mid-way leaves 'recording',
 * which the next start turns into 'failed' (rsd_store_recover). */
#pragma once
#include <stdbool.h>
#include <stdint.h>

#include "daemon/daemon.h"

typedef struct rsd_record_params {
        int frames;
        const char *label;
        rsd_camera_mode mode;        /* a declared mode, already resolved */
} rsd_record_params;

/* On success d->recorder is set and *ret_scene_id holds the new scene. Errors: -ENODEV no
 * camera, -EBUSY already recording, else the camera's or the database's error as negative
 * errno, with *ret_storage telling which (the RPC maps them to different codes). */
int rsd_recorder_start(rsd_daemon *d, const rsd_record_params *p, int64_t *ret_scene_id, bool *ret_storage);
/* Ends the recording as failed with reason (cancel, shutdown). No-op if none. */
void rsd_recorder_abort(rsd_daemon *d, const char *reason);
/* Camera events while recording. */
void rsd_recorder_camera_event(rsd_daemon *d, rsd_camera_event ev, int err);
void rsd_recorder_on_frame(rsd_daemon *d, const rsd_frame *f);

int64_t rsd_recorder_scene_id(const rsd_recorder *r);
int rsd_recorder_frames_done(const rsd_recorder *r);
int rsd_recorder_frames_total(const rsd_recorder *r);
/* True while encodes are still in flight (shutdown waits for them via the loop). */
bool rsd_recorder_busy(const rsd_recorder *r);

/* The live motion preview: fraction of pixels whose mean absolute RGB difference from
 * ref reaches threshold (0..255). Pure; exposed for tests. */
double rsd_motion_fraction(const uint8_t *rgb, const uint8_t *ref, int n_pixels, int threshold);
