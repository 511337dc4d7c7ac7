/* Background jobs: a persistent queue in SQLite and a few worker threads that run them.
 *
 * The loop thread submits and cancels; each worker runs one job at a time with its own
 * database connection, reports progress and notifications back to the loop through
 * uv_async (the loop sends them to clients), and records the outcome. A worker takes the
 * queued job of the highest priority (then the oldest) whose group has room: a group (e.g.
 * training) runs at most group_limit[g] jobs at once, so a long training never holds back a
 * consolidation. Jobs that compute hard (training) run their threads at a lower priority,
 * so the loop and the recorder come first and 2 workers on 2 cores do not starve them. A job found
 * 'running' at start-up was interrupted: it is marked failed, unless its kind is resumable
 * (training checkpoints its state), then it is queued again; 'queued' ones run again. A
 * resumable job interrupted by a clean stop is queued again too.
 * (The issue on the job scheduler grows this into priorities, limits and more workers.) */
#pragma once
#include <cJSON.h>
#include <stdbool.h>
#include <stdint.h>

#include "daemon/daemon.h"

typedef struct rsd_jobs rsd_jobs;
typedef struct rsd_job_ctx rsd_job_ctx;

/* Runs on the worker thread. Returns 0 on success (after rsd_job_set_result), or a
 * negative errno after rsd_job_fail (-ECANCELED when it noticed a cancel). */
typedef int (*rsd_job_run_fn)(rsd_job_ctx *ctx);

enum {
        RSD_JOB_GROUP_NONE = 0,
        RSD_JOB_GROUP_TRAINING = 1,     /* vae_train */
        RSD_JOB_GROUPS = 4,
};

typedef struct rsd_job_kind {
        const char *name;
        rsd_job_run_fn run;
        bool resumable;         /* run() picks up its own checkpoint when it runs again */
        int priority;           /* higher runs first; 0 default */
        int group;              /* RSD_JOB_GROUP_*: limited together */
} rsd_job_kind;

typedef struct rsd_jobs_config {
        int workers;                    /* worker threads, 2 */
        int group_limit[RSD_JOB_GROUPS];/* 0: no limit; training 1 */
} rsd_jobs_config;

void rsd_jobs_config_init(rsd_jobs_config *c);
/* cfg NULL: the defaults. */
int rsd_jobs_new(rsd_daemon *d, const rsd_job_kind *kinds, int n_kinds, const rsd_jobs_config *cfg, rsd_jobs **ret);
/* Cancels the running job, waits for the worker, frees. NULL-safe. */
void rsd_jobs_free(rsd_jobs *j);
/* Queues a job; takes params. */
int rsd_jobs_submit(rsd_jobs *j, const char *kind, cJSON *params, int64_t scene_id, int64_t *ret_id);
/* -ENOENT no such job, -EALREADY it has ended. */
int rsd_jobs_cancel(rsd_jobs *j, int64_t id);
int rsd_jobs_running(rsd_jobs *j);
int rsd_jobs_queued(rsd_jobs *j);

/* JSON views (loop thread). */
int rsd_jobs_get_json(rsd_jobs *j, int64_t id, cJSON **ret);
int rsd_jobs_list_json(rsd_jobs *j, const char *state, int limit, cJSON **ret);

/* Jobs the loop runs itself (a recording keeps the camera's pace on the loop, not on a
 * worker): the scheduler keeps their row, progress, log and end like any job's, and
 * job.cancel calls cancel(user), after which the owner ends the job. Loop thread. */
int rsd_jobs_external_begin(rsd_jobs *j, const char *kind, const cJSON *params, int64_t scene_id,
                            void (*cancel)(void *user), void *user, int64_t *ret_id);
void rsd_jobs_external_progress(rsd_jobs *j, int64_t id, double fraction, const char *stage);
/* state: done, failed or cancelled; takes result. */
void rsd_jobs_external_end(rsd_jobs *j, int64_t id, const char *state, const char *error, cJSON *result);

/* For run functions, on the worker thread. */
rsd_store *rsd_job_store(rsd_job_ctx *c);
const cJSON *rsd_job_params(rsd_job_ctx *c);
int64_t rsd_job_id(rsd_job_ctx *c);
bool rsd_job_cancelled(rsd_job_ctx *c);
/* The cancel is rsdd stopping, not a user's job.cancel (a resumable job keeps its checkpoint). */
bool rsd_job_stopping(rsd_job_ctx *c);
/* Throttled to about ten notifications a second; fraction in [0, 1]. */
void rsd_job_progress(rsd_job_ctx *c, double fraction, const char *stage, int64_t scene_id);
/* The same with details for the client (merged into the job.progress params, e.g. epoch and
 * losses); takes detail. force: send even if the last one was less than 0.1 s ago. */
void rsd_job_progress_detail(rsd_job_ctx *c, double fraction, const char *stage, cJSON *detail, bool force);
/* A recording is in progress (thread-safe): long jobs yield the cores to it. */
bool rsd_job_recording(rsd_job_ctx *c);
int rsd_job_fail(rsd_job_ctx *c, int err, const char *fmt, ...) __attribute__((format(printf, 3, 4)));
void rsd_job_set_result(rsd_job_ctx *c, cJSON *result);   /* takes it */
/* One line of the job's log (job_log table, rsdctl job log), sent as a job.log notification
 * too. The scheduler logs the start, resumptions, new stages and the end itself. */
enum { RSD_JOB_LOG_INFO, RSD_JOB_LOG_WARNING, RSD_JOB_LOG_ERROR };
void rsd_job_log(rsd_job_ctx *c, int level, const char *fmt, ...) __attribute__((format(printf, 3, 4)));
/* Lines after seq `after`, at most limit, as {job_id, lines:[{seq,time,level,message}]}
 * (loop thread); -ENOENT no such job. */
int rsd_jobs_log_json(rsd_jobs *j, int64_t id, int64_t after, int limit, cJSON **ret);
/* Queues a notification for the loop to send (e.g. scene.state); takes params. */
void rsd_job_emit(rsd_job_ctx *c, unsigned topic, const char *method, cJSON *params);
