#include "daemon/jobs/jobs.h"

#include <errno.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "common/log.h"
#include "common/util.h"

#define PROGRESS_INTERVAL_USEC 100000
#define PROGRESS_DB_INTERVAL_USEC 1000000
#define MAX_QUEUED 10000   /* a limit on what clients can pile up */
#define MAX_WORKERS 16

typedef struct job_event {
        struct job_event *next;
        unsigned topic;
        char *method;
        cJSON *params;
} job_event;

typedef struct queued_job {
        int64_t id;
        const rsd_job_kind *kind;
} queued_job;

/* One worker thread with its own database connection. */
typedef struct worker_slot {
        rsd_jobs *j;
        uv_thread_t thread;
        bool started;
        rsd_store *store;
        /* under the jobs' lock */
        int64_t running_id;             /* 0: idle */
        const rsd_job_kind *kind;
        bool cancel;
} worker_slot;

#define MAX_EXTERNAL 4

typedef struct external_job {
        int64_t id;
        char kind[32];
        void (*cancel)(void *user);
        void *user;
        int64_t log_seq;
        char log_stage[160];
        uint64_t last_db;
} external_job;

struct rsd_jobs {
        rsd_daemon *d;
        const rsd_job_kind *kinds;
        int n_kinds;
        rsd_jobs_config cfg;
        uv_mutex_t lock;
        uv_cond_t cond;
        uv_async_t async;
        bool stop;
        int n_workers;
        worker_slot workers[MAX_WORKERS];
        /* under lock */
        queued_job *queue;
        int qlen, qcap;
        job_event *ev_head, *ev_tail;
        /* loop thread: jobs the loop runs itself (recordings) */
        external_job ext[MAX_EXTERNAL];
        int n_ext;
};

struct rsd_job_ctx {
        rsd_jobs *j;
        worker_slot *w;
        int64_t id;
        cJSON *params;
        cJSON *result;
        char error[1024];
        uint64_t last_progress, last_progress_db;
        char kind[32];
        int64_t log_seq;                /* the last line's */
        char log_stage[160];            /* the stage last logged, digits dropped */
};

static void now_iso(char *buf, size_t n) {
        rsd_format_iso8601(rsd_wall_time(), buf, n);
}

/* ---- events from the worker to the loop ---- */

static void push_event(rsd_jobs *j, unsigned topic, const char *method, cJSON *params) {
        job_event *e = calloc(1, sizeof(*e));
        if (!e || !(e->method = strdup(method))) {
                free(e);
                cJSON_Delete(params);
                return;
        }
        e->topic = topic;
        e->params = params;
        uv_mutex_lock(&j->lock);
        if (j->ev_tail)
                j->ev_tail->next = e;
        else
                j->ev_head = e;
        j->ev_tail = e;
        uv_mutex_unlock(&j->lock);
        uv_async_send(&j->async);
}

static void on_async(uv_async_t *a) {
        rsd_jobs *j = a->data;
        uv_mutex_lock(&j->lock);
        job_event *e = j->ev_head;
        j->ev_head = j->ev_tail = NULL;
        uv_mutex_unlock(&j->lock);
        bool changed = false;
        while (e) {
                job_event *next = e->next;
                changed |= strcmp(e->method, "job.state") == 0;
                rsd_daemon_emit(j->d, e->topic, e->method, e->params);
                free(e->method);
                free(e);
                e = next;
        }
        if (changed)
                rsd_daemon_status_changed(j->d);
}

static cJSON *state_event(int64_t id, const char *kind, const char *state, const char *error, cJSON *result) {
        cJSON *p = cJSON_CreateObject();
        cJSON_AddNumberToObject(p, "job_id", (double)id);
        cJSON_AddStringToObject(p, "kind", kind);
        cJSON_AddStringToObject(p, "state", state);
        if (error)
                cJSON_AddStringToObject(p, "error", error);
        else
                cJSON_AddNullToObject(p, "error");
        cJSON_AddItemToObject(p, "result", result ? result : cJSON_CreateNull());
        return p;
}

/* ---- the jobs table ---- */

static int set_state(rsd_store *s, int64_t id, const char *state, const char *error, const cJSON *result,
                     bool started, bool finished) {
        char now[32];
        now_iso(now, sizeof(now));
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(rsd_store_db(s),
                "UPDATE jobs SET state = ?2, error = coalesce(?3, error), result = coalesce(?4, result), "
                "started_at = CASE WHEN ?5 THEN ?7 ELSE started_at END, "
                "finished_at = CASE WHEN ?6 THEN ?7 ELSE finished_at END, "
                "stage = CASE WHEN ?6 THEN ?2 ELSE stage END, scene_id = coalesce(?8, scene_id), "
                "progress = CASE WHEN ?2 = 'done' THEN 1 ELSE progress END WHERE id = ?1", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        char *res = result ? cJSON_PrintUnformatted(result) : NULL;
        sqlite3_bind_int64(st, 1, id);
        sqlite3_bind_text(st, 2, state, -1, SQLITE_STATIC);
        if (error) sqlite3_bind_text(st, 3, error, -1, SQLITE_TRANSIENT); else sqlite3_bind_null(st, 3);
        if (res) sqlite3_bind_text(st, 4, res, -1, SQLITE_TRANSIENT); else sqlite3_bind_null(st, 4);
        sqlite3_bind_int(st, 5, started);
        sqlite3_bind_int(st, 6, finished);
        sqlite3_bind_text(st, 7, now, -1, SQLITE_TRANSIENT);
        /* a job that made a scene (import) points at it */
        const cJSON *sid = result ? cJSON_GetObjectItemCaseSensitive(result, "scene_id") : NULL;
        if (cJSON_IsNumber(sid))
                sqlite3_bind_int64(st, 8, (int64_t)sid->valuedouble);
        else
                sqlite3_bind_null(st, 8);
        rc = sqlite3_step(st);
        sqlite3_finalize(st);
        free(res);
        return rc == SQLITE_DONE ? 0 : rsd_store_fail(s, rc);
}

static void save_progress(rsd_store *s, int64_t id, double progress, const char *stage) {
        sqlite3_stmt *st;
        if (sqlite3_prepare_v2(rsd_store_db(s), "UPDATE jobs SET progress = ?2, stage = ?3 WHERE id = ?1",
                               -1, &st, NULL) != SQLITE_OK)
                return;
        sqlite3_bind_int64(st, 1, id);
        sqlite3_bind_double(st, 2, progress);
        sqlite3_bind_text(st, 3, stage ? stage : "", -1, SQLITE_TRANSIENT);
        sqlite3_step(st);   /* progress is advisory: a busy database may skip an update */
        sqlite3_finalize(st);
}

static cJSON *parse_or_null(const char *text) {
        cJSON *v = text ? cJSON_Parse(text) : NULL;
        return v ? v : cJSON_CreateNull();
}

#define JOB_COLUMNS "id, kind, state, progress, stage, scene_id, error, result, created_at, started_at, " \
                    "finished_at, params"

static cJSON *job_row_json(sqlite3_stmt *st) {
        cJSON *o = cJSON_CreateObject();
        cJSON_AddNumberToObject(o, "id", (double)sqlite3_column_int64(st, 0));
        cJSON_AddStringToObject(o, "kind", (const char *)sqlite3_column_text(st, 1));
        cJSON_AddStringToObject(o, "state", (const char *)sqlite3_column_text(st, 2));
        cJSON_AddNumberToObject(o, "progress", sqlite3_column_double(st, 3));
        static const char *const text_cols[] = {[4] = "stage", [6] = "error", [8] = "created_at",
                                                [9] = "started_at", [10] = "finished_at"};
        for (int c = 4; c <= 10; c++) {
                if (!text_cols[c])
                        continue;
                if (sqlite3_column_type(st, c) == SQLITE_NULL)
                        cJSON_AddNullToObject(o, text_cols[c]);
                else
                        cJSON_AddStringToObject(o, text_cols[c], (const char *)sqlite3_column_text(st, c));
        }
        if (sqlite3_column_type(st, 5) == SQLITE_NULL)
                cJSON_AddNullToObject(o, "scene_id");
        else
                cJSON_AddNumberToObject(o, "scene_id", (double)sqlite3_column_int64(st, 5));
        cJSON_AddItemToObject(o, "result", parse_or_null((const char *)sqlite3_column_text(st, 7)));
        cJSON_AddItemToObject(o, "params", parse_or_null((const char *)sqlite3_column_text(st, 11)));
        return o;
}

int rsd_jobs_get_json(rsd_jobs *j, int64_t id, cJSON **ret) {
        rsd_store *s = j->d->store;
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(rsd_store_db(s), "SELECT " JOB_COLUMNS " FROM jobs WHERE id = ?1", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        sqlite3_bind_int64(st, 1, id);
        rc = sqlite3_step(st);
        int r = rc == SQLITE_ROW ? 0 : rc == SQLITE_DONE ? -ENOENT : rsd_store_fail(s, rc);
        if (r == 0)
                *ret = job_row_json(st);
        sqlite3_finalize(st);
        return r;
}

int rsd_jobs_list_json(rsd_jobs *j, const char *state, int limit, cJSON **ret) {
        rsd_store *s = j->d->store;
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(rsd_store_db(s), "SELECT " JOB_COLUMNS " FROM jobs WHERE ?1 IS NULL OR "
                                    "state = ?1 ORDER BY id DESC LIMIT ?2", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        if (state)
                sqlite3_bind_text(st, 1, state, -1, SQLITE_TRANSIENT);
        sqlite3_bind_int(st, 2, limit);
        cJSON *o = cJSON_CreateObject(), *arr = cJSON_AddArrayToObject(o, "jobs");
        while ((rc = sqlite3_step(st)) == SQLITE_ROW)
                cJSON_AddItemToArray(arr, job_row_json(st));
        sqlite3_finalize(st);
        if (rc != SQLITE_DONE) {
                cJSON_Delete(o);
                return rsd_store_fail(s, rc);
        }
        *ret = o;
        return 0;
}

/* ---- the log ---- */

static const char *const log_levels[] = {"info", "warning", "error"};

/* A line of job id's log in store s; *seq is the job's last line number. */
static void log_line_to(rsd_jobs *j, rsd_store *s, int64_t id, const char *kind, int64_t *seq, int level,
                        const char *msg) {
        if (level < 0 || level > RSD_JOB_LOG_ERROR)
                level = RSD_JOB_LOG_INFO;
        char at[40];
        now_iso(at, sizeof(at));
        int64_t n = ++*seq;
        sqlite3_stmt *st;
        if (sqlite3_prepare_v2(rsd_store_db(s), "INSERT INTO job_log (job_id, seq, at, level, message) "
                               "VALUES (?1, ?2, ?3, ?4, ?5)", -1, &st, NULL) == SQLITE_OK) {
                sqlite3_bind_int64(st, 1, id);
                sqlite3_bind_int64(st, 2, n);
                sqlite3_bind_text(st, 3, at, -1, SQLITE_TRANSIENT);
                sqlite3_bind_text(st, 4, log_levels[level], -1, SQLITE_STATIC);
                sqlite3_bind_text(st, 5, msg, -1, SQLITE_TRANSIENT);
                if (sqlite3_step(st) != SQLITE_DONE)    /* a full disk loses the line, not the job */
                        log_debug("job %lld: cannot store a log line: %s", (long long)id, sqlite3_errmsg(rsd_store_db(s)));
                sqlite3_finalize(st);
        }
        cJSON *p = cJSON_CreateObject();
        cJSON_AddNumberToObject(p, "job_id", (double)id);
        cJSON_AddStringToObject(p, "kind", kind);
        cJSON_AddNumberToObject(p, "seq", (double)n);
        cJSON_AddStringToObject(p, "time", at);
        cJSON_AddStringToObject(p, "level", log_levels[level]);
        cJSON_AddStringToObject(p, "message", msg);
        push_event(j, RSD_TOPIC_JOB, "job.log", p);
}

static void log_line(rsd_job_ctx *c, int level, const char *msg) {
        log_line_to(c->j, c->w->store, c->id, c->kind, &c->log_seq, level, msg);
}

void rsd_job_log(rsd_job_ctx *c, int level, const char *fmt, ...) {
        char msg[1024];
        va_list ap;
        va_start(ap, fmt);
        vsnprintf(msg, sizeof(msg), fmt, ap);
        va_end(ap);
        log_line(c, level, msg);
}

/* A progress stage goes to the log when it is a new kind of stage (its words change, not
 * only its numbers: "reading" is logged once, not at every frame), or when forced. last
 * holds the previous one's key. */
static bool stage_is_new(const char *stage, bool force, char *last, size_t n_last) {
        if (!stage || !*stage || strcmp(stage, "done") == 0)    /* the end is the scheduler's line */
                return false;
        char key[160];
        size_t n = 0;
        for (const char *p = stage; *p && n + 1 < sizeof(key); p++)
                if (!(*p >= '0' && *p <= '9') && *p != '.')
                        key[n++] = *p;
        key[n] = 0;
        if (!force && strcmp(key, last) == 0)
                return false;
        snprintf(last, n_last, "%s", key);
        return true;
}

static void log_stage(rsd_job_ctx *c, const char *stage, bool force) {
        if (stage_is_new(stage, force, c->log_stage, sizeof(c->log_stage)))
                log_line(c, RSD_JOB_LOG_INFO, stage);
}

static int64_t log_last_seq(rsd_store *s, int64_t id) {
        sqlite3_stmt *st;
        int64_t seq = 0;
        if (sqlite3_prepare_v2(rsd_store_db(s), "SELECT COALESCE(MAX(seq), 0) FROM job_log WHERE job_id = ?1", -1, &st,
                               NULL) == SQLITE_OK) {
                sqlite3_bind_int64(st, 1, id);
                if (sqlite3_step(st) == SQLITE_ROW)
                        seq = sqlite3_column_int64(st, 0);
                sqlite3_finalize(st);
        }
        return seq;
}

int rsd_jobs_log_json(rsd_jobs *j, int64_t id, int64_t after, int limit, cJSON **ret) {
        rsd_store *s = j->d->store;
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(rsd_store_db(s), "SELECT kind, state FROM jobs WHERE id = ?1", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        sqlite3_bind_int64(st, 1, id);
        rc = sqlite3_step(st);
        if (rc != SQLITE_ROW) {
                sqlite3_finalize(st);
                return rc == SQLITE_DONE ? -ENOENT : rsd_store_fail(s, rc);
        }
        cJSON *o = cJSON_CreateObject();
        cJSON_AddNumberToObject(o, "job_id", (double)id);
        cJSON_AddStringToObject(o, "kind", (const char *)sqlite3_column_text(st, 0));
        cJSON_AddStringToObject(o, "state", (const char *)sqlite3_column_text(st, 1));
        sqlite3_finalize(st);
        rc = sqlite3_prepare_v2(rsd_store_db(s), "SELECT seq, at, level, message FROM job_log WHERE job_id = ?1 AND "
                                "seq > ?2 ORDER BY seq LIMIT ?3", -1, &st, NULL);
        if (rc != SQLITE_OK) {
                cJSON_Delete(o);
                return rsd_store_fail(s, rc);
        }
        sqlite3_bind_int64(st, 1, id);
        sqlite3_bind_int64(st, 2, after);
        sqlite3_bind_int(st, 3, limit);
        cJSON *lines = cJSON_AddArrayToObject(o, "lines");
        while ((rc = sqlite3_step(st)) == SQLITE_ROW) {
                cJSON *l = cJSON_CreateObject();
                cJSON_AddNumberToObject(l, "seq", (double)sqlite3_column_int64(st, 0));
                cJSON_AddStringToObject(l, "time", (const char *)sqlite3_column_text(st, 1));
                cJSON_AddStringToObject(l, "level", (const char *)sqlite3_column_text(st, 2));
                cJSON_AddStringToObject(l, "message", (const char *)sqlite3_column_text(st, 3));
                cJSON_AddItemToArray(lines, l);
        }
        sqlite3_finalize(st);
        if (rc != SQLITE_DONE) {
                cJSON_Delete(o);
                return rsd_store_fail(s, rc);
        }
        *ret = o;
        return 0;
}

/* ---- for run functions ---- */

rsd_store *rsd_job_store(rsd_job_ctx *c) { return c->w->store; }
const cJSON *rsd_job_params(rsd_job_ctx *c) { return c->params; }
int64_t rsd_job_id(rsd_job_ctx *c) { return c->id; }

bool rsd_job_cancelled(rsd_job_ctx *c) {
        uv_mutex_lock(&c->j->lock);
        bool r = c->w->cancel;
        uv_mutex_unlock(&c->j->lock);
        return r;
}

bool rsd_job_stopping(rsd_job_ctx *c) {
        uv_mutex_lock(&c->j->lock);
        bool r = c->j->stop;
        uv_mutex_unlock(&c->j->lock);
        return r;
}

void rsd_job_progress_detail(rsd_job_ctx *c, double fraction, const char *stage, cJSON *detail, bool force) {
        uint64_t now = rsd_now_usec();
        if (!force && fraction < 1 && now - c->last_progress < PROGRESS_INTERVAL_USEC) {
                cJSON_Delete(detail);
                return;
        }
        c->last_progress = now;
        log_stage(c, stage, force);
        if (force || now - c->last_progress_db >= PROGRESS_DB_INTERVAL_USEC) {
                c->last_progress_db = now;
                save_progress(c->w->store, c->id, fraction, stage);
        }
        cJSON *p = cJSON_CreateObject();
        cJSON_AddNumberToObject(p, "job_id", (double)c->id);
        cJSON_AddStringToObject(p, "kind", c->kind);
        cJSON_AddNumberToObject(p, "progress", RSD_CLAMP(fraction, 0.0, 1.0));
        cJSON_AddStringToObject(p, "stage", stage ? stage : "");
        cJSON_AddNullToObject(p, "scene_id");
        if (detail) {
                cJSON *it;
                while ((it = detail->child)) {
                        cJSON_DetachItemViaPointer(detail, it);
                        cJSON_DeleteItemFromObjectCaseSensitive(p, it->string);
                        cJSON_AddItemToObject(p, it->string, it);
                }
                cJSON_Delete(detail);
        }
        push_event(c->j, RSD_TOPIC_JOB, "job.progress", p);
}

void rsd_job_progress(rsd_job_ctx *c, double fraction, const char *stage, int64_t scene_id) {
        uint64_t now = rsd_now_usec();
        if (fraction < 1 && now - c->last_progress < PROGRESS_INTERVAL_USEC)
                return;
        cJSON *d = NULL;
        if (scene_id > 0) {
                d = cJSON_CreateObject();
                cJSON_AddNumberToObject(d, "scene_id", (double)scene_id);
        }
        rsd_job_progress_detail(c, fraction, stage, d, false);
}

bool rsd_job_recording(rsd_job_ctx *c) {
        return __atomic_load_n(&c->j->d->recording_active, __ATOMIC_RELAXED) != 0;
}

int rsd_job_fail(rsd_job_ctx *c, int err, const char *fmt, ...) {
        va_list ap;
        va_start(ap, fmt);
        vsnprintf(c->error, sizeof(c->error), fmt, ap);
        va_end(ap);
        return err < 0 ? err : -EIO;
}

void rsd_job_set_result(rsd_job_ctx *c, cJSON *result) {
        cJSON_Delete(c->result);
        c->result = result;
}

void rsd_job_emit(rsd_job_ctx *c, unsigned topic, const char *method, cJSON *params) {
        push_event(c->j, topic, method, params);
}

/* ---- the worker ---- */

static const rsd_job_kind *find_kind(rsd_jobs *j, const char *name) {
        for (int i = 0; i < j->n_kinds; i++)
                if (strcmp(j->kinds[i].name, name) == 0)
                        return &j->kinds[i];
        return NULL;
}

static void run_one(worker_slot *w, int64_t id) {
        rsd_jobs *j = w->j;
        rsd_job_ctx c = {.j = j, .w = w, .id = id};
        rsd_store *s = w->store;
        sqlite3_stmt *st;
        const rsd_job_kind *kind = NULL;
        if (sqlite3_prepare_v2(rsd_store_db(s), "SELECT kind, params FROM jobs WHERE id = ?1 AND state = 'queued'",
                               -1, &st, NULL) == SQLITE_OK) {
                sqlite3_bind_int64(st, 1, id);
                if (sqlite3_step(st) == SQLITE_ROW) {
                        snprintf(c.kind, sizeof(c.kind), "%s", (const char *)sqlite3_column_text(st, 0));
                        c.params = cJSON_Parse((const char *)sqlite3_column_text(st, 1));
                        kind = find_kind(j, c.kind);
                }
                sqlite3_finalize(st);
        }
        if (!kind) {
                log_warning("job %lld: unknown kind or no longer queued, skipping", (long long)id);
                if (c.kind[0]) {   /* a row of a kind this rsdd does not know */
                        set_state(s, id, "failed", "unknown job kind", NULL, false, true);
                        push_event(j, RSD_TOPIC_JOB, "job.state",
                                   state_event(id, c.kind, "failed", "unknown job kind", NULL));
                }
                cJSON_Delete(c.params);
                return;
        }
        set_state(s, id, "running", NULL, NULL, true, false);
        push_event(j, RSD_TOPIC_JOB, "job.state", state_event(id, c.kind, "running", NULL, NULL));
        log_info("job %lld (%s): running", (long long)id, c.kind);
        c.log_seq = log_last_seq(s, id);
        if (c.log_seq == 0) {
                char *ps = c.params ? cJSON_PrintUnformatted(c.params) : NULL;
                rsd_job_log(&c, RSD_JOB_LOG_INFO, "started: %s %s", c.kind, ps ? ps : "{}");
                free(ps);
        } else {
                rsd_job_log(&c, RSD_JOB_LOG_INFO, "running again after rsdd restarted%s",
                            kind->resumable ? " (resumes from its checkpoint)" : "");
        }

        int r = kind->run(&c);

        uv_mutex_lock(&j->lock);
        bool cancelled = w->cancel;
        bool stopping = j->stop;
        uv_mutex_unlock(&j->lock);
        const char *state;
        if (r == 0) {
                state = "done";
        } else if (stopping && kind->resumable) {
                /* it checkpointed: the next rsdd runs it on from there */
                set_state(s, id, "queued", NULL, NULL, false, false);
                save_progress(s, id, 0, "interrupted by a stop; resumes from its checkpoint");
                rsd_job_log(&c, RSD_JOB_LOG_WARNING, "interrupted: rsdd is stopping; the job resumes from its "
                            "checkpoint at the next start");
                log_info("job %lld (%s): interrupted by the stop, resumes at the next start", (long long)id, c.kind);
                push_event(j, RSD_TOPIC_JOB, "job.state", state_event(id, c.kind, "queued", NULL, NULL));
                cJSON_Delete(c.result);
                cJSON_Delete(c.params);
                return;
        } else if (cancelled && !stopping) {
                state = "cancelled";
                snprintf(c.error, sizeof(c.error), "cancelled");
        } else {
                state = "failed";
                if (stopping)
                        snprintf(c.error, sizeof(c.error), "interrupted: rsdd is stopping");
                else if (!c.error[0])
                        snprintf(c.error, sizeof(c.error), "%s", strerror(-r));
        }
        if (r == 0)
                rsd_job_log(&c, RSD_JOB_LOG_INFO, "done");
        else
                rsd_job_log(&c, cancelled && !stopping ? RSD_JOB_LOG_WARNING : RSD_JOB_LOG_ERROR, "%s: %s", state,
                            c.error);
        int k = set_state(s, id, state, r == 0 ? NULL : c.error, c.result, false, true);
        if (k < 0)
                log_error("job %lld: cannot record its end (%s): %s", (long long)id, state, rsd_store_errmsg(s));
        if (r == 0)
                log_info("job %lld (%s): done", (long long)id, c.kind);
        else
                log_warning("job %lld (%s): %s: %s", (long long)id, c.kind, state, c.error);
        push_event(j, RSD_TOPIC_JOB, "job.state",
                   state_event(id, c.kind, state, r == 0 ? NULL : c.error,
                               c.result ? cJSON_Duplicate(c.result, 1) : NULL));
        cJSON_Delete(c.result);
        cJSON_Delete(c.params);
}

/* The running jobs of a group, under the lock. */
static int group_running(rsd_jobs *j, int group) {
        int n = 0;
        for (int i = 0; i < j->n_workers; i++)
                n += j->workers[i].running_id && j->workers[i].kind && j->workers[i].kind->group == group;
        return n;
}

/* The next job to run: the highest priority first, then the oldest, among those whose group
 * has room. -1 when none can start now. Under the lock. */
static int pick(rsd_jobs *j) {
        int best = -1;
        for (int i = 0; i < j->qlen; i++) {
                const rsd_job_kind *k = j->queue[i].kind;
                int g = k ? k->group : 0;
                if (g > 0 && g < RSD_JOB_GROUPS && j->cfg.group_limit[g] > 0 && group_running(j, g) >= j->cfg.group_limit[g])
                        continue;
                if (best < 0 || (k ? k->priority : 0) > (j->queue[best].kind ? j->queue[best].kind->priority : 0))
                        best = i;
        }
        return best;
}

static void worker(void *arg) {
        worker_slot *w = arg;
        rsd_jobs *j = w->j;
        uv_mutex_lock(&j->lock);
        for (;;) {
                int i;
                while (!j->stop && (i = pick(j)) < 0)
                        uv_cond_wait(&j->cond, &j->lock);
                if (j->stop)
                        break;
                int64_t id = j->queue[i].id;
                w->kind = j->queue[i].kind;
                memmove(j->queue + i, j->queue + i + 1, (size_t)(j->qlen - i - 1) * sizeof(*j->queue));
                j->qlen--;
                w->running_id = id;
                w->cancel = false;
                uv_mutex_unlock(&j->lock);
                run_one(w, id);
                uv_mutex_lock(&j->lock);
                w->running_id = 0;
                w->kind = NULL;
                w->cancel = false;
                uv_cond_broadcast(&j->cond);    /* a group may have room again */
        }
        uv_mutex_unlock(&j->lock);
}

/* ---- the loop side ---- */

static int enqueue(rsd_jobs *j, int64_t id, const rsd_job_kind *kind) {
        uv_mutex_lock(&j->lock);
        int r = 0;
        if (j->qlen >= MAX_QUEUED) {
                r = -ENOBUFS;
        } else if (j->qlen == j->qcap) {
                int cap = j->qcap ? j->qcap * 2 : 16;
                queued_job *q = realloc(j->queue, (size_t)cap * sizeof(*q));
                if (!q)
                        r = -ENOMEM;
                else {
                        j->queue = q;
                        j->qcap = cap;
                }
        }
        if (r == 0) {
                j->queue[j->qlen++] = (queued_job) {id, kind};
                uv_cond_broadcast(&j->cond);    /* the idle worker that can take it may be any */
        }
        uv_mutex_unlock(&j->lock);
        return r;
}

/* Interrupted jobs fail, except resumable ones, which are queued again; queued ones run again. */
static int recover(rsd_jobs *j) {
        rsd_store *s = j->d->store;
        char now[32];
        now_iso(now, sizeof(now));
        sqlite3_stmt *st;
        int rc;
        for (int i = 0; i < j->n_kinds; i++) {
                if (!j->kinds[i].resumable)
                        continue;
                rc = sqlite3_prepare_v2(rsd_store_db(s), "UPDATE jobs SET state = 'queued', stage = 'interrupted; "
                                        "resumes from its checkpoint' WHERE state = 'running' AND kind = ?1",
                                        -1, &st, NULL);
                if (rc != SQLITE_OK)
                        return rsd_store_fail(s, rc);
                sqlite3_bind_text(st, 1, j->kinds[i].name, -1, SQLITE_STATIC);
                rc = sqlite3_step(st);
                sqlite3_finalize(st);
                if (rc != SQLITE_DONE)
                        return rsd_store_fail(s, rc);
                if (sqlite3_changes(rsd_store_db(s)) > 0)
                        log_warning("%d %s job(s) were interrupted by an earlier stop and resume from their checkpoint",
                                    sqlite3_changes(rsd_store_db(s)), j->kinds[i].name);
        }
        rc = sqlite3_prepare_v2(rsd_store_db(s), "UPDATE jobs SET state = 'failed', finished_at = ?1, "
                                "error = 'interrupted: rsdd stopped while it ran' WHERE state = 'running'",
                                -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        sqlite3_bind_text(st, 1, now, -1, SQLITE_TRANSIENT);
        rc = sqlite3_step(st);
        sqlite3_finalize(st);
        if (rc != SQLITE_DONE)
                return rsd_store_fail(s, rc);
        int n = sqlite3_changes(rsd_store_db(s));
        if (n > 0)
                log_warning("%d job(s) were interrupted by an earlier stop and are now marked failed", n);
        rc = sqlite3_prepare_v2(rsd_store_db(s), "SELECT id, kind FROM jobs WHERE state = 'queued' ORDER BY id", -1, &st,
                                NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        int64_t dropped[64];
        int n_dropped = 0;
        while (sqlite3_step(st) == SQLITE_ROW) {
                int64_t id = sqlite3_column_int64(st, 0);
                if (enqueue(j, id, find_kind(j, (const char *)sqlite3_column_text(st, 1))) < 0 &&
                    n_dropped < (int)RSD_ARRAY_SIZE(dropped))
                        dropped[n_dropped++] = id;
        }
        sqlite3_finalize(st);
        /* beyond the queue limit: say so instead of leaving them queued forever */
        for (int i = 0; i < n_dropped; i++)
                set_state(s, dropped[i], "failed", "too many queued jobs", NULL, false, true);
        return 0;
}

void rsd_jobs_config_init(rsd_jobs_config *c) {
        memset(c, 0, sizeof(*c));
        c->workers = 2;
        c->group_limit[RSD_JOB_GROUP_TRAINING] = 1;
}

int rsd_jobs_new(rsd_daemon *d, const rsd_job_kind *kinds, int n_kinds, const rsd_jobs_config *cfg, rsd_jobs **ret) {
        rsd_jobs *j = calloc(1, sizeof(*j));
        if (!j)
                return -ENOMEM;
        j->d = d;
        j->kinds = kinds;
        j->n_kinds = n_kinds;
        if (cfg)
                j->cfg = *cfg;
        else
                rsd_jobs_config_init(&j->cfg);
        j->n_workers = RSD_CLAMP(j->cfg.workers, 1, MAX_WORKERS);
        int k = 0;
        for (int i = 0; i < j->n_workers && k == 0; i++) {
                char *err = NULL;
                j->workers[i].j = j;
                k = rsd_store_open(rsd_store_path(d->store), rsd_migrations, rsd_migrations_count, &j->workers[i].store,
                                   &err);
                if (k < 0)
                        log_error("jobs: cannot open the database for a worker: %s", err ? err : strerror(-k));
                free(err);
        }
        if (k < 0) {
                for (int i = 0; i < j->n_workers; i++)
                        rsd_store_close(j->workers[i].store);
                free(j);
                return k;
        }
        uv_mutex_init(&j->lock);
        uv_cond_init(&j->cond);
        uv_async_init(d->loop, &j->async, on_async);
        j->async.data = j;
        if ((k = recover(j)) < 0)
                log_warning_errno(k, "jobs: cannot recover earlier jobs: %m, ignoring");
        for (int i = 0; i < j->n_workers; i++) {
                k = uv_thread_create(&j->workers[i].thread, worker, &j->workers[i]);
                if (k < 0) {
                        rsd_jobs_free(j);
                        return k;
                }
                j->workers[i].started = true;
        }
        *ret = j;
        return 0;
}

static void on_async_closed(uv_handle_t *h) {
        rsd_jobs *j = h->data;
        for (int i = 0; i < j->n_workers; i++)
                rsd_store_close(j->workers[i].store);
        uv_mutex_destroy(&j->lock);
        uv_cond_destroy(&j->cond);
        free(j->queue);
        free(j);
}

void rsd_jobs_free(rsd_jobs *j) {
        if (!j)
                return;
        uv_mutex_lock(&j->lock);
        j->stop = true;
        for (int i = 0; i < j->n_workers; i++)
                if (j->workers[i].running_id)
                        j->workers[i].cancel = true;
        uv_cond_broadcast(&j->cond);
        uv_mutex_unlock(&j->lock);
        for (int i = 0; i < j->n_workers; i++)
                if (j->workers[i].started)
                        uv_thread_join(&j->workers[i].thread);
        on_async(&j->async);   /* deliver what the workers said last */
        uv_close((uv_handle_t *)&j->async, on_async_closed);
}

/* A new row: queued, or running from now (a job the loop runs). params_text JSON. */
static int insert_job(rsd_store *s, const char *kind, const char *params_text, bool running, int64_t scene_id,
                      int64_t *ret_id) {
        char now[32];
        now_iso(now, sizeof(now));
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(rsd_store_db(s), "INSERT INTO jobs (kind, params, state, scene_id, created_at, "
                                    "started_at) VALUES (?1, ?2, ?5, ?3, ?4, CASE WHEN ?5 = 'running' THEN ?4 END)",
                                    -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        sqlite3_bind_text(st, 1, kind, -1, SQLITE_STATIC);
        sqlite3_bind_text(st, 2, params_text, -1, SQLITE_TRANSIENT);
        if (scene_id > 0)
                sqlite3_bind_int64(st, 3, scene_id);
        else
                sqlite3_bind_null(st, 3);
        sqlite3_bind_text(st, 4, now, -1, SQLITE_TRANSIENT);
        sqlite3_bind_text(st, 5, running ? "running" : "queued", -1, SQLITE_STATIC);
        rc = sqlite3_step(st);
        sqlite3_finalize(st);
        if (rc != SQLITE_DONE)
                return rsd_store_fail(s, rc);
        *ret_id = sqlite3_last_insert_rowid(rsd_store_db(s));
        return 0;
}

int rsd_jobs_submit(rsd_jobs *j, const char *kind, cJSON *params, int64_t scene_id, int64_t *ret_id) {
        rsd_store *s = j->d->store;
        if (!find_kind(j, kind)) {
                cJSON_Delete(params);
                return -EINVAL;
        }
        char *text = params ? cJSON_PrintUnformatted(params) : strdup("{}");
        cJSON_Delete(params);
        if (!text)
                return -ENOMEM;
        int64_t id;
        int r = insert_job(s, kind, text, false, scene_id, &id);
        free(text);
        if (r < 0)
                return r;
        int k = enqueue(j, id, find_kind(j, kind));
        if (k < 0) {
                set_state(s, id, "failed", "too many queued jobs", NULL, false, true);
                return k;
        }
        rsd_daemon_emit(j->d, RSD_TOPIC_JOB, "job.state", state_event(id, kind, "queued", NULL, NULL));
        rsd_daemon_status_changed(j->d);
        *ret_id = id;
        return 0;
}

static external_job *find_external(rsd_jobs *j, int64_t id);

int rsd_jobs_cancel(rsd_jobs *j, int64_t id) {
        external_job *e = find_external(j, id);
        if (e) {
                e->cancel(e->user);     /* it ends the job (rsd_jobs_external_end) itself */
                return 0;
        }
        uv_mutex_lock(&j->lock);
        int found = 0;
        for (int i = 0; i < j->qlen; i++)
                if (j->queue[i].id == id) {
                        memmove(j->queue + i, j->queue + i + 1, (size_t)(j->qlen - i - 1) * sizeof(*j->queue));
                        j->qlen--;
                        found = 1;
                        break;
                }
        for (int i = 0; !found && i < j->n_workers; i++)
                if (j->workers[i].running_id == id) {
                        j->workers[i].cancel = true;
                        found = 2;
                }
        uv_mutex_unlock(&j->lock);
        if (found == 2)
                return 0;   /* the worker records the end when the job notices */
        cJSON *job;
        int k = rsd_jobs_get_json(j, id, &job);
        if (k < 0)
                return k;
        const char *state = cJSON_GetObjectItem(job, "state")->valuestring;
        char kind[32];
        snprintf(kind, sizeof(kind), "%s", cJSON_GetObjectItem(job, "kind")->valuestring);
        bool queued = strcmp(state, "queued") == 0;
        cJSON_Delete(job);
        if (!found || !queued)
                return -EALREADY;
        k = set_state(j->d->store, id, "cancelled", "cancelled", NULL, false, true);
        if (k < 0)
                return k;
        rsd_daemon_emit(j->d, RSD_TOPIC_JOB, "job.state", state_event(id, kind, "cancelled", "cancelled", NULL));
        rsd_daemon_status_changed(j->d);
        return 0;
}

int rsd_jobs_running(rsd_jobs *j) {
        uv_mutex_lock(&j->lock);
        int n = 0;
        for (int i = 0; i < j->n_workers; i++)
                n += j->workers[i].running_id != 0;
        uv_mutex_unlock(&j->lock);
        return n + j->n_ext;
}

int rsd_jobs_queued(rsd_jobs *j) {
        uv_mutex_lock(&j->lock);
        int n = j->qlen;
        uv_mutex_unlock(&j->lock);
        return n;
}

/* ---- jobs the loop runs ---- */

static external_job *find_external(rsd_jobs *j, int64_t id) {
        for (int i = 0; i < j->n_ext; i++)
                if (j->ext[i].id == id)
                        return &j->ext[i];
        return NULL;
}

int rsd_jobs_external_begin(rsd_jobs *j, const char *kind, const cJSON *params, int64_t scene_id,
                            void (*cancel)(void *user), void *user, int64_t *ret_id) {
        if (j->n_ext >= MAX_EXTERNAL)
                return -EBUSY;
        rsd_store *s = j->d->store;
        char *text = params ? cJSON_PrintUnformatted(params) : strdup("{}");
        if (!text)
                return -ENOMEM;
        int64_t id;
        int r = insert_job(s, kind, text, true, scene_id, &id);
        if (r < 0) {
                free(text);
                return r;
        }
        external_job *e = &j->ext[j->n_ext++];
        memset(e, 0, sizeof(*e));
        e->id = id;
        snprintf(e->kind, sizeof(e->kind), "%s", kind);
        e->cancel = cancel;
        e->user = user;
        push_event(j, RSD_TOPIC_JOB, "job.state", state_event(e->id, kind, "running", NULL, NULL));
        char line[1200];
        snprintf(line, sizeof(line), "started: %s %s", kind, text);
        free(text);
        log_line_to(j, s, e->id, e->kind, &e->log_seq, RSD_JOB_LOG_INFO, line);
        *ret_id = e->id;
        return 0;
}

void rsd_jobs_external_progress(rsd_jobs *j, int64_t id, double fraction, const char *stage) {
        external_job *e = find_external(j, id);
        if (!e)
                return;
        if (stage_is_new(stage, false, e->log_stage, sizeof(e->log_stage)))
                log_line_to(j, j->d->store, id, e->kind, &e->log_seq, RSD_JOB_LOG_INFO, stage);
        uint64_t now = rsd_now_usec();
        if (now - e->last_db >= PROGRESS_DB_INTERVAL_USEC) {
                e->last_db = now;
                save_progress(j->d->store, id, fraction, stage);
        }
        cJSON *p = cJSON_CreateObject();
        cJSON_AddNumberToObject(p, "job_id", (double)id);
        cJSON_AddStringToObject(p, "kind", e->kind);
        cJSON_AddNumberToObject(p, "progress", RSD_CLAMP(fraction, 0.0, 1.0));
        cJSON_AddStringToObject(p, "stage", stage ? stage : "");
        cJSON_AddNullToObject(p, "scene_id");
        push_event(j, RSD_TOPIC_JOB, "job.progress", p);
}

void rsd_jobs_external_end(rsd_jobs *j, int64_t id, const char *state, const char *error, cJSON *result) {
        external_job *e = find_external(j, id);
        if (!e) {
                cJSON_Delete(result);
                return;
        }
        rsd_store *s = j->d->store;
        if (strcmp(state, "done") == 0)
                log_line_to(j, s, id, e->kind, &e->log_seq, RSD_JOB_LOG_INFO, "done");
        else {
                char line[1200];
                snprintf(line, sizeof(line), "%s: %s", state, error ? error : "");
                log_line_to(j, s, id, e->kind, &e->log_seq,
                            strcmp(state, "cancelled") == 0 ? RSD_JOB_LOG_WARNING : RSD_JOB_LOG_ERROR, line);
        }
        if (set_state(s, id, state, error, result, false, true) < 0)
                log_error("job %lld: cannot record its end (%s): %s", (long long)id, state, rsd_store_errmsg(s));
        push_event(j, RSD_TOPIC_JOB, "job.state", state_event(id, e->kind, state, error, result));
        *e = j->ext[--j->n_ext];
}
