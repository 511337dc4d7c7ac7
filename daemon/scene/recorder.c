#include "daemon/scene/recorder.h"

#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "common/log.h"
#include "common/util.h"
#include "daemon/device/sim.h"
#include "daemon/image/image.h"
#include "daemon/jobs/jobs.h"
#include "daemon/scene/process.h"

/* Encodes in flight at once. A frame arriving while all are busy is dropped and counted:
 * a camera does not wait either. */
#define MAX_IN_FLIGHT 8
/* The live motion preview compares against the per-pixel median of the first frames. */
#define PREVIEW_REF_FRAMES 3
/* The thesis code's rule (see consolidation): a pixel moved if its mean absolute RGB
 * difference is >= 102/255; a frame moved if more than 0.02% of its pixels did. */
#define MOTION_THRESHOLD 102
#define MOTION_MAX_FRACTION 0.0002
#define PNG_LEVEL 1              /* depth noise barely compresses; favour speed */
#define PROGRESS_INTERVAL_USEC 100000

typedef struct encode_job {
        uv_work_t work;
        rsd_recorder *rec;
        int index;
        uint64_t sequence;
        double timestamp_ms;
        uint32_t flags;
        double motion;
        bool flagged;
        int width, height;
        uint16_t *depth;
        uint8_t *color;
        uint8_t *ir;                    /* Y8, or NULL */
        uint8_t *depth_png, *color_png, *ir_png;
        size_t depth_len, color_len, ir_len;
        int err;
} encode_job;

struct rsd_recorder {
        rsd_daemon *d;
        int64_t scene_id;
        int total, accepted, stored, dropped, flagged, in_flight;
        bool finished;
        /* The camera went away: no more frames, but the ones already captured are still
         * encoding; they are stored before the scene ends failed with end_why. */
        bool draining;
        char end_why[200];
        int width, height;
        uint64_t start_usec, last_progress_usec;
        uint8_t *ref;
        encode_job *held[PREVIEW_REF_FRAMES];
        int n_held;
        /* Encoded frames waiting for their predecessors: frames are stored strictly in
         * index order, so the stored frames of a scene that ends early are a prefix. */
        encode_job *ready[MAX_IN_FLIGHT];
        int next_store;
        int64_t job_id;         /* its row among the jobs (kind "record"); 0: none */
};

double rsd_motion_fraction(const uint8_t *rgb, const uint8_t *ref, int n, int threshold) {
        if (n <= 0)
                return 0;
        int moved = 0, t3 = threshold * 3;
        for (int i = 0; i < n; i++) {
                const uint8_t *a = rgb + 3 * i, *b = ref + 3 * i;
                int s = abs(a[0] - b[0]) + abs(a[1] - b[1]) + abs(a[2] - b[2]);
                moved += s >= t3;   /* mean over channels >= threshold */
        }
        return (double)moved / n;
}

static void job_free(encode_job *j) {
        if (!j)
                return;
        free(j->depth);
        free(j->color);
        free(j->ir);
        free(j->depth_png);
        free(j->color_png);
        free(j->ir_png);
        free(j);
}

static void recorder_free_if_idle(rsd_recorder *r) {
        if (!r->finished || r->in_flight > 0)
                return;
        free(r->ref);
        free(r);
}

static void emit_progress(rsd_recorder *r) {
        double elapsed = (double)(rsd_now_usec() - r->start_usec) / 1e6;
        cJSON *p = cJSON_CreateObject();
        if (!p)
                return;
        cJSON_AddNumberToObject(p, "scene_id", (double)r->scene_id);
        cJSON_AddNumberToObject(p, "frames", r->stored);
        cJSON_AddNumberToObject(p, "total", r->total);
        cJSON_AddNumberToObject(p, "dropped", r->dropped);
        cJSON_AddNumberToObject(p, "flagged", r->flagged);
        cJSON_AddNumberToObject(p, "elapsed_s", elapsed);
        double fps = elapsed > 0 ? r->stored / elapsed : 0;
        cJSON_AddNumberToObject(p, "fps", fps);
        if (fps > 0)
                cJSON_AddNumberToObject(p, "eta_s", (r->total - r->stored) / fps);
        else
                cJSON_AddNullToObject(p, "eta_s");
        rsd_daemon_emit(r->d, RSD_TOPIC_SCENE, "scene.progress", p);
        if (r->job_id && r->d->jobs) {
                char stage[96];
                snprintf(stage, sizeof(stage), "recording: %d of %d frames, %d dropped", r->stored, r->total, r->dropped);
                rsd_jobs_external_progress(r->d->jobs, r->job_id, r->total ? (double)r->stored / r->total : 1, stage);
        }
}

static void emit_state(rsd_daemon *d, int64_t scene_id, const char *state, const char *reason) {
        rsd_daemon_emit(d, RSD_TOPIC_SCENE, "scene.state", rsd_scene_state_params(scene_id, state, reason));
}

/* The simulator knows the clean depth: keep it with the scene, for evaluation. */
static void save_truth(rsd_recorder *r) {
        const rsd_sim_render *sr = rsd_sim_camera_get_render(r->d->camera);
        if (!sr || sr->rect.w != r->width || sr->rect.h != r->height || sr->rect.x != 0 || sr->rect.y != 0)
                return;
        int k = rsd_scene_truth_save(r->d->store, r->scene_id, r->width, r->height, sr->z);
        if (k < 0)
                log_warning_errno(k, "scene %lld: cannot store the simulator's clean depth: %s, ignoring",
                                  (long long)r->scene_id, rsd_store_errmsg(r->d->store));
}

/* Decides the outcome once; frames still encoding are discarded when they return.
 * Never frees r: every entry point (frame, encode done, event, abort) ends with
 * recorder_free_if_idle(), so r is valid for the whole of each. */
static void recorder_finish(rsd_recorder *r, const char *state, const char *reason) {
        if (r->finished)
                return;
        rsd_daemon *d = r->d;
        r->finished = true;
        if (d->camera)
                d->camera->ops->stop(d->camera);
        for (int i = 0; i < r->n_held; i++) {
                job_free(r->held[i]);
                r->in_flight--;
        }
        r->n_held = 0;
        for (int i = 0; i < MAX_IN_FLIGHT; i++) {   /* encoded but not yet stored */
                if (r->ready[i]) {
                        job_free(r->ready[i]);
                        r->ready[i] = NULL;
                        r->in_flight--;
                }
        }
        char why[512];
        int k = rsd_store_scene_finish(d->store, r->scene_id, state, reason, r->dropped);
        if (k < 0) {
                /* The row stays 'recording'; the next start marks it failed. */
                log_error_errno(k, "scene %lld: cannot record its end (%s): %s", (long long)r->scene_id,
                                state, rsd_store_errmsg(d->store));
                snprintf(why, sizeof(why), "storage: cannot record the end of the scene: %s",
                         rsd_store_errmsg(d->store));
                state = "failed";
                reason = why;
        }
        if (strcmp(state, "complete") == 0 && d->camera && rsd_camera_is_sim(d->camera))
                save_truth(r);
        if (strcmp(state, "complete") == 0)
                log_info("scene %lld: complete, %d frames (%d dropped, %d flagged by the motion preview)",
                         (long long)r->scene_id, r->stored, r->dropped, r->flagged);
        else
                log_warning("scene %lld: %s: %s", (long long)r->scene_id, state, reason ? reason : "");
        emit_progress(r);
        emit_state(d, r->scene_id, state, reason);
        if (r->job_id && d->jobs) {
                cJSON *res = cJSON_CreateObject();
                cJSON_AddNumberToObject(res, "scene_id", (double)r->scene_id);
                cJSON_AddNumberToObject(res, "frames", r->stored);
                cJSON_AddNumberToObject(res, "dropped", r->dropped);
                cJSON_AddNumberToObject(res, "flagged", r->flagged);
                bool ok = strcmp(state, "complete") == 0, cancelled = reason && strcmp(reason, "cancelled") == 0;
                rsd_jobs_external_end(d->jobs, r->job_id, ok ? "done" : cancelled ? "cancelled" : "failed",
                                      ok ? NULL : reason, res);
        }
        d->recorder = NULL;
        __atomic_store_n(&d->recording_active, 0, __ATOMIC_RELAXED);
        rsd_daemon_status_changed(d);
        /* r itself goes when its last encode returns: see recorder_free_if_idle(). */
}

static void encode_work(uv_work_t *w) {
        encode_job *j = w->data;
        j->err = rsd_png_encode_gray16(j->depth, j->width, j->height, PNG_LEVEL, &j->depth_png,
                                       &j->depth_len);
        if (j->err == 0 && j->color)
                j->err = rsd_png_encode_rgb8(j->color, j->width, j->height, PNG_LEVEL, &j->color_png,
                                             &j->color_len);
        if (j->err == 0 && j->ir)
                j->err = rsd_png_encode_gray8(j->ir, j->width, j->height, PNG_LEVEL, &j->ir_png, &j->ir_len);
}

static void store_ready(rsd_recorder *r);
static void finish_drained(rsd_recorder *r);

static void encode_done(uv_work_t *w, int status) {
        encode_job *j = w->data;
        rsd_recorder *r = j->rec;
        if (status < 0 && j->err == 0)
                j->err = -EIO;
        if (r->finished) {
                r->in_flight--;
                job_free(j);
        } else {
                r->ready[j->index % MAX_IN_FLIGHT] = j;
                store_ready(r);
                finish_drained(r);
        }
        recorder_free_if_idle(r);
}

/* Stores the encoded frames that are next in index order. */
static void store_ready(rsd_recorder *r) {
        encode_job *j;
        while (!r->finished && (j = r->ready[r->next_store % MAX_IN_FLIGHT]) && j->index == r->next_store) {
                r->ready[r->next_store % MAX_IN_FLIGHT] = NULL;
                r->next_store++;
                if (j->err < 0) {
                        char why[128];
                        snprintf(why, sizeof(why), "encoding frame %d failed: %s", j->index, strerror(-j->err));
                        recorder_finish(r, "failed", why);
                } else {
                        rsd_stored_frame f = {
                                .index = j->index, .sequence = j->sequence, .timestamp_ms = j->timestamp_ms,
                                .depth_png = j->depth_png, .depth_len = j->depth_len,
                                .color_png = j->color_png, .color_len = j->color_len,
                                .ir_png = j->ir_png, .ir_len = j->ir_len,
                                .flags = j->flags, .motion_preview = j->motion,
                        };
                        int k = rsd_store_frame_add(r->d->store, r->scene_id, &f, j->flagged);
                        if (k < 0) {
                                char why[400];
                                snprintf(why, sizeof(why), "storage: frame %d could not be stored: %s",
                                         j->index, rsd_store_errmsg(r->d->store));
                                recorder_finish(r, "failed", why);
                        } else {
                                r->stored++;
                                r->flagged += j->flagged;
                                uint64_t now = rsd_now_usec();
                                if (r->stored == r->total)
                                        recorder_finish(r, "complete", NULL);
                                else if (now - r->last_progress_usec >= PROGRESS_INTERVAL_USEC) {
                                        r->last_progress_usec = now;
                                        emit_progress(r);
                                }
                        }
                }
                r->in_flight--;
                job_free(j);
        }
}

static void queue_job(rsd_recorder *r, encode_job *j) {
        j->work.data = j;
        int k = uv_queue_work(r->d->loop, &j->work, encode_work, encode_done);
        if (k < 0) {
                job_free(j);
                r->in_flight--;
                recorder_finish(r, "failed", "cannot queue frame encoding");
        }
}

static void score(rsd_recorder *r, encode_job *j) {
        if (!j->color) {
                j->motion = -1;
                return;
        }
        j->motion = rsd_motion_fraction(j->color, r->ref, r->width * r->height, MOTION_THRESHOLD);
        j->flagged = j->motion > MOTION_MAX_FRACTION;
        if (j->flagged)
                j->flags |= 2u;
}

static int median3(int a, int b, int c) {
        if (a > b) { int t = a; a = b; b = t; }
        if (b > c) b = c;
        return a > b ? a : b;
}

/* The reference is the per-pixel median of the first PREVIEW_REF_FRAMES frames, so
 * one disturbed frame among them does not poison it. */
static int build_reference(rsd_recorder *r) {
        size_t n = (size_t)r->width * r->height * 3;
        r->ref = malloc(n);
        if (!r->ref)
                return -ENOMEM;
        for (size_t i = 0; i < n; i++)
                r->ref[i] = (uint8_t)median3(r->held[0]->color[i], r->held[1]->color[i], r->held[2]->color[i]);
        return 0;
}

static void recorder_take_frame(rsd_recorder *r, const rsd_frame *f);

/* Queues the held colour frames, scored against the reference if there is one now. */
static void flush_held(rsd_recorder *r, bool scored) {
        int n = r->n_held;
        r->n_held = 0;
        for (int i = 0; i < n; i++) {
                if (r->finished) {   /* a queueing failure ended it */
                        job_free(r->held[i]);
                        r->in_flight--;
                        continue;
                }
                if (scored)
                        score(r, r->held[i]);
                queue_job(r, r->held[i]);
        }
}

void rsd_recorder_on_frame(rsd_daemon *d, const rsd_frame *f) {
        rsd_recorder *r = d->recorder;
        if (!r || r->finished || r->draining || r->accepted >= r->total)
                return;
        recorder_take_frame(r, f);
        recorder_free_if_idle(r);
}

static void recorder_take_frame(rsd_recorder *r, const rsd_frame *f) {
        rsd_daemon *d = r->d;
        if (f->width != r->width || f->height != r->height) {
                recorder_finish(r, "failed", "the camera delivered a frame of the wrong size");
                return;
        }
        if (r->in_flight >= MAX_IN_FLIGHT) {
                r->dropped++;
                return;
        }
        size_t npx = (size_t)f->width * f->height;
        encode_job *j = calloc(1, sizeof(*j));
        if (j) {
                j->depth = malloc(npx * 2);
                j->color = f->color ? malloc(npx * 3) : NULL;
                j->ir = f->ir ? malloc(npx) : NULL;
        }
        if (!j || !j->depth || (f->color && !j->color) || (f->ir && !j->ir)) {
                job_free(j);
                r->dropped++;
                log_warning("scene %lld: out of memory, frame dropped", (long long)r->scene_id);
                return;
        }
        memcpy(j->depth, f->depth, npx * 2);
        if (f->color)
                memcpy(j->color, f->color, npx * 3);
        if (f->ir)
                memcpy(j->ir, f->ir, npx);
        j->rec = r;
        j->index = r->accepted++;
        j->sequence = f->sequence;
        j->timestamp_ms = f->timestamp_ms;
        j->flags = f->flags & RSD_FRAME_FLAG_DISTURBED;
        j->width = f->width;
        j->height = f->height;
        j->motion = -1;
        r->in_flight++;
        if (r->accepted >= r->total && d->camera)
                d->camera->ops->stop(d->camera);   /* enough frames; the rest is encoding */

        if (!f->color) {
                /* Frames are stored in index order: colour frames held for the reference
                 * must not wait behind this one, or storing stops (a colour stream that
                 * drops out before three frames). They go on unscored. */
                flush_held(r, false);
                queue_job(r, j);
        } else if (r->ref) {
                score(r, j);
                queue_job(r, j);
        } else {
                r->held[r->n_held++] = j;
                if (r->n_held == PREVIEW_REF_FRAMES || r->accepted >= r->total)
                        flush_held(r, r->n_held == PREVIEW_REF_FRAMES && build_reference(r) == 0);
        }
}

static void record_cancel(void *user) {
        rsd_recorder_abort(user, "cancelled");
}

int rsd_recorder_start(rsd_daemon *d, const rsd_record_params *p, int64_t *ret_scene_id, bool *ret_storage) {
        *ret_storage = false;
        rsd_camera *cam = d->camera;
        if (!cam || !cam->ops->is_attached(cam))
                return -ENODEV;
        if (d->recorder)
                return -EBUSY;
        int k = 0;
        if (!d->camera_db_id && (k = rsd_daemon_register_camera(d)) < 0) {
                *ret_storage = true;
                return k;
        }
        rsd_camera_info info;
        rsd_intrinsics intr;
        rsd_camera_controls ctl = {0};
        if ((k = cam->ops->get_info(cam, &info)) < 0 ||
            (k = cam->ops->get_intrinsics(cam, &p->mode, &intr)) < 0)
                return k;
        if (cam->ops->get_controls)
                cam->ops->get_controls(cam, &ctl);
        rsd_scene_new n = {
                .camera_id = d->camera_db_id, .label = p->label, .mode = p->mode, .intrinsics = intr,
                .baseline_m = info.baseline_m, .depth_scale = info.depth_scale, .controls = ctl,
                .frames_requested = p->frames,
        };
        int64_t id;
        if ((k = rsd_store_scene_create(d->store, &n, &id)) < 0) {
                *ret_storage = true;
                return k;
        }
        rsd_recorder *r = calloc(1, sizeof(*r));
        if (!r) {
                rsd_store_scene_finish(d->store, id, "failed", "out of memory", 0);
                return -ENOMEM;
        }
        r->d = d;
        r->scene_id = id;
        r->total = p->frames;
        r->width = p->mode.width;
        r->height = p->mode.height;
        r->start_usec = r->last_progress_usec = rsd_now_usec();
        d->recorder = r;
        __atomic_store_n(&d->recording_active, 1, __ATOMIC_RELAXED);
        k = cam->ops->start(cam, &p->mode);
        if (k < 0) {
                char why[200];
                snprintf(why, sizeof(why), "the camera could not start streaming: %s", strerror(-k));
                recorder_finish(r, "failed", why);
                recorder_free_if_idle(r);
                return k;
        }
        log_info("scene %lld: recording %d frames at %dx%d@%d, label \"%s\"", (long long)id, p->frames,
                 p->mode.width, p->mode.height, p->mode.fps, p->label ? p->label : "");
        if (d->jobs) {
                /* a job like the others for job list/log; the recorder runs it on the loop */
                cJSON *jp = cJSON_CreateObject();
                cJSON_AddNumberToObject(jp, "frames", p->frames);
                cJSON_AddStringToObject(jp, "label", p->label ? p->label : "");
                cJSON_AddNumberToObject(jp, "width", p->mode.width);
                cJSON_AddNumberToObject(jp, "height", p->mode.height);
                cJSON_AddNumberToObject(jp, "fps", p->mode.fps);
                int kj = rsd_jobs_external_begin(d->jobs, "record", jp, id, record_cancel, d, &r->job_id);
                cJSON_Delete(jp);
                if (kj < 0)
                        log_warning_errno(kj, "scene %lld: cannot list the recording among the jobs: %m, ignoring",
                                          (long long)id);
        }
        emit_state(d, id, "recording", NULL);
        rsd_daemon_status_changed(d);
        *ret_scene_id = id;
        return 0;
}

void rsd_recorder_abort(rsd_daemon *d, const char *reason) {
        rsd_recorder *r = d->recorder;
        if (!r)
                return;
        recorder_finish(r, "failed", reason);
        recorder_free_if_idle(r);
}

void rsd_recorder_camera_event(rsd_daemon *d, rsd_camera_event ev, int err) {
        rsd_recorder *r = d->recorder;
        if (!r || ev == RSD_CAMERA_ATTACHED)
                return;
        if (r->finished || r->draining)
                return;
        if (ev == RSD_CAMERA_DETACHED)
                snprintf(r->end_why, sizeof(r->end_why), "the camera was unplugged");
        else
                snprintf(r->end_why, sizeof(r->end_why), "the camera stream failed (%s)",
                         strerror(err < 0 ? -err : EIO));
        /* Frames captured before it went away are kept: let the encodes in flight land
         * (the ones held for the motion preview go too, unscored), then end the scene. */
        r->draining = true;
        int n = r->n_held;
        r->n_held = 0;
        for (int i = 0; i < n; i++)
                queue_job(r, r->held[i]);
        finish_drained(r);
        recorder_free_if_idle(r);
}

/* Ends a draining recording once nothing is in flight. */
static void finish_drained(rsd_recorder *r) {
        if (!r->draining || r->finished || r->in_flight > 0)
                return;
        char why[320];
        snprintf(why, sizeof(why), "%s; %d of %d frames were recorded", r->end_why, r->stored, r->total);
        recorder_finish(r, "failed", why);
}

int64_t rsd_recorder_scene_id(const rsd_recorder *r) { return r->scene_id; }
int rsd_recorder_frames_done(const rsd_recorder *r) { return r->stored; }
int rsd_recorder_frames_total(const rsd_recorder *r) { return r->total; }
bool rsd_recorder_busy(const rsd_recorder *r) { return r->in_flight > 0; }
