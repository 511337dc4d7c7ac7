/* rsdctl's background jobs: waiting for one (used by scene import and scene process), and
 * the job verbs list, show, wait, cancel. */
#include <inttypes.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "client/progress.h"
#include "client/rsdctl.h"
#include "client/table.h"
#include "common/util.h"
#include "proto/errors.h"

static cJSON *id_params(int64_t id) {
        cJSON *p = cJSON_CreateObject();
        if (p && !cJSON_AddNumberToObject(p, "id", (double)id)) {
                cJSON_Delete(p);
                return NULL;
        }
        return p;
}

static bool ended(const char *state) {
        return state && (strcmp(state, "done") == 0 || strcmp(state, "failed") == 0 ||
                         strcmp(state, "cancelled") == 0);
}

int subscribe_topic(rpc_client *c, const char *topic) {
        rpc_msg *m = NULL;
        cJSON *p = cJSON_CreateObject();
        cJSON *topics = p ? cJSON_AddArrayToObject(p, "topics") : NULL;
        if (!topics || !cJSON_AddItemToArray(topics, cJSON_CreateString(topic))) {
                cJSON_Delete(p);
                return oom();
        }
        int r = rpc_call(c, "events.subscribe", p, &m);
        rpc_msg_free(m);
        return r != 0 ? call_failed(c, r) : EXIT_OK;
}

/* ---- summaries ---- */

char *job_result_summary(const cJSON *result, char *buf, size_t n) {
        const cJSON *scenes = cJSON_GetObjectItemCaseSensitive(result, "scenes");
        buf[0] = 0;
        if (cJSON_IsObject(result) && cJSON_GetObjectItemCaseSensitive(result, "scene_id")) {
                /* import: {scene_id, frames, format, width, height} */
                const char *format = json_str(result, "format");
                int64_t frames = json_int(result, "frames", -1);
                size_t len = (size_t)snprintf(buf, n, "scene %" PRId64, json_int(result, "scene_id", -1));
                if (frames >= 0 && len < n)
                        len += (size_t)snprintf(buf + len, n - len, ", %" PRId64 " frame%s", frames, frames == 1 ? "" : "s");
                if (json_int(result, "width", -1) > 0 && len < n)
                        len += (size_t)snprintf(buf + len, n - len, " %" PRId64 "x%" PRId64, json_int(result, "width", 0),
                                                json_int(result, "height", 0));
                if (format && len < n)
                        snprintf(buf + len, n - len, " (%s)", format);
        } else if (cJSON_IsArray(scenes)) {
                /* process: {scenes: [{scene_id, state, kept, rejected, gt_fill}]} */
                int k = cJSON_GetArraySize(scenes);
                if (k == 1) {
                        const cJSON *sc = cJSON_GetArrayItem(scenes, 0);
                        const char *st = json_str(sc, "state");
                        char pct[32] = "";
                        double fill;
                        if (json_num(sc, "gt_fill", &fill))
                                fmt_percent(fill, 1, pct, sizeof(pct));
                        snprintf(buf, n, "scene %" PRId64 " %s: %" PRId64 " kept, %" PRId64 " rejected%s%s%s",
                                 json_int(sc, "scene_id", -1), st ? st : "?", json_int(sc, "kept", 0),
                                 json_int(sc, "rejected", 0), *pct ? ", ground truth " : "", pct, *pct ? " filled" : "");
                } else {
                        int rejected = 0;
                        const cJSON *sc;
                        cJSON_ArrayForEach(sc, scenes) {
                                const char *st = json_str(sc, "state");
                                if (st && strcmp(st, "rejected") == 0)
                                        rejected++;
                        }
                        snprintf(buf, n, "%d scene%s processed, %d rejected", k, k == 1 ? "" : "s", rejected);
                }
        } else if (result && !cJSON_IsNull(result)) {
                char *s = cJSON_PrintUnformatted(result);
                snprintf(buf, n, "%s", s ? s : "");
                free(s);
        }
        return buf;
}

int job_not_done(const cJSON *final, const char *what) {
        const char *st = json_str(final, "state"), *err = json_str(final, "error");
        char *e = str_escape(err ? err : "no reason given"), *es = str_escape(st ? st : "?");
        if (st && strcmp(st, "failed") == 0)
                fprintf(stderr, "rsdctl: %s failed: %s\n", what, e ? e : "");
        else if (st && strcmp(st, "cancelled") == 0)
                fprintf(stderr, "rsdctl: %s cancelled\n", what);
        else
                fprintf(stderr, "rsdctl: %s ended %s: %s\n", what, es ? es : "", e ? e : "");
        free(e);
        free(es);
        return EXIT_DAEMON;
}

/* The job id of a scene.import / scene.process result, or -1 after a message. */
static int64_t job_id_of(const rpc_msg *m, const char *method) {
        int64_t id = json_int(m->result, "job_id", -1);
        if (id < 0)
                fprintf(stderr, "rsdctl: protocol error: %s returned no job_id\n", method);
        return id;
}

int start_job(rpc_client *c, const char *method, cJSON *params, rpc_msg **ret_m, int64_t *ret_job) {
        *ret_job = 0;
        int r = rpc_call(c, method, params, ret_m);
        if (r != 0)
                return call_failed(c, r);
        int64_t job = job_id_of(*ret_m, method);
        if (job < 0)
                return EXIT_CONNECT;
        if (arg_no_wait) {
                if (arg_json)
                        print_json((*ret_m)->result);
                else
                        printf("%" PRId64 "\n", job);
                return EXIT_OK;
        }
        *ret_job = job;
        return EXIT_OK;
}

/* ---- waiting ---- */

/* Asks the daemon to cancel what we wait for ("scene.cancel" or "job.cancel"); noun names
 * it in messages. Returns 0 to keep waiting, or an exit status. */
int send_cancel_request(rpc_client *c, progress *p, const char *method, const char *noun, int64_t id) {
        rpc_msg *m = NULL;
        progress_note(p, "Cancelling %s %" PRId64 " (Ctrl-C again to stop waiting)...", noun, id);
        int r = rpc_call(c, method, id_params(id), &m);
        rpc_msg_free(m);
        if (r == RPC_ERR_DAEMON && c->err_code == RSD_RPC_INVALID_STATE)
                return 0;   /* it ended meanwhile: its final state is on its way */
        if (r == RPC_ERR_DAEMON) {
                progress_clear(p);
                fprintf(stderr, "rsdctl: cannot cancel %s %" PRId64 ": %s\n", noun, id, c->err_message);
                return 0;   /* keep waiting */
        }
        if (r < 0) {
                progress_clear(p);
                return call_failed(c, r);
        }
        return 0;
}

int wait_job(rpc_client *c, int64_t id, const char *title, job_sigint on_sigint, cJSON **ret) {
        progress p;
        rpc_msg *m = NULL;
        progress_init(&p, progress_mode_pick(arg_progress, true), title, NULL);
        snprintf(second_signal_note, sizeof(second_signal_note),
                 "\nrsdctl: stopped waiting; job %" PRId64 " may still be running\n", id);
        progress_update_fraction(&p, 0, "", -1);

        bool cancel_sent = false;
        uint64_t t_run = 0;       /* when the job was first seen running */
        double fraction = 0;
        char detail[192] = "";
        int r;
        for (;;) {
                if (got_signal && !cancel_sent) {
                        if (on_sigint == JOB_SIGINT_STOP) {
                                progress_clear(&p);
                                fprintf(stderr, "rsdctl: stopped waiting; job %" PRId64 " continues "
                                                "('rsdctl job cancel %" PRId64 "' stops it)\n", id, id);
                                die_by_signal(last_signal);
                        }
                        cancel_sent = true;
                        r = send_cancel_request(c, &p, "job.cancel", "job", id);
                        if (r != 0)
                                return r;
                        continue;
                }
                r = rpc_next_notification(c, true, &m);
                if (r == -EINTR)
                        continue;
                if (r < 0) {
                        progress_clear(&p);
                        fprintf(stderr, "rsdctl: %s while waiting for job %" PRId64 " to end\n", c->errmsg, id);
                        return EXIT_CONNECT;
                }
                const cJSON *pa = m->params;
                if (!m->method || json_int(pa, "job_id", -1) != id) {
                        m = rpc_msg_free(m);
                        continue;
                }
                if (strcmp(m->method, "job.progress") == 0) {
                        if (!t_run)
                                t_run = rsd_now_usec();
                        json_num(pa, "progress", &fraction);
                        const char *stage = json_str(pa, "stage");
                        char *e = str_escape(stage ? stage : "");
                        snprintf(detail, sizeof(detail), "%s", e ? e : "");
                        free(e);
                        double elapsed = (double)(rsd_now_usec() - t_run) / 1e6, eta = -1;
                        if (fraction >= 0.05 && fraction < 1 && elapsed >= 0.5)
                                eta = elapsed * (1 - fraction) / fraction;
                        /* a job that knows better (training: its own rate, also after a resume) */
                        json_num(pa, "eta_s", &eta);
                        progress_update_fraction(&p, fraction, detail, eta);
                } else if (strcmp(m->method, "job.state") == 0) {
                        const char *st = json_str(pa, "state");
                        if (ended(st)) {
                                cJSON *final = cJSON_DetachItemFromObjectCaseSensitive(m->json, "params");
                                rpc_msg_free(m);
                                progress_clear(&p);
                                if (!final)
                                        return oom();
                                *ret = final;
                                return EXIT_OK;
                        }
                        if (st && strcmp(st, "running") == 0) {
                                if (!t_run)
                                        t_run = rsd_now_usec();
                                if (strcmp(detail, "queued") == 0)
                                        detail[0] = 0;
                        }
                        if (st && strcmp(st, "queued") == 0)
                                snprintf(detail, sizeof(detail), "queued");
                        progress_update_fraction(&p, fraction, detail, -1);
                }
                m = rpc_msg_free(m);
        }
}

/* ---- show ---- */

static void print_time_field(int w, const char *key, const cJSON *job, const char *field, const char *since) {
        const char *iso = json_str(job, field);
        if (!iso)
                return;
        char b[64], d[32];
        double t = parse_iso8601(iso), t0 = since ? parse_iso8601(json_str(job, since)) : -1;
        if (t >= 0 && t0 >= 0 && t >= t0)
                kv_print(stdout, w, key, "%s (after %s)", fmt_timestamp(iso, true, true, b, sizeof(b)),
                         fmt_duration(t - t0, d, sizeof(d)));
        else
                kv_print(stdout, w, key, "%s", fmt_timestamp(iso, true, true, b, sizeof(b)));
}

static int print_job(const cJSON *job) {
        const int w = 9;
        const char *kind = json_str(job, "kind"), *st = json_str(job, "state"), *stage = json_str(job, "stage"),
                   *err = json_str(job, "error");
        char b[64];
        kv_print(stdout, w, "Job", "%" PRId64, json_int(job, "id", -1));
        kv_print(stdout, w, "Kind", "%s", kind ? kind : "-");
        kv_print(stdout, w, "State", "%s", st ? st : "-");
        double prog;
        if (json_num(job, "progress", &prog))
                kv_print(stdout, w, "Progress", "%s", fmt_percent(prog, 0, b, sizeof(b)));
        if (stage)
                kv_print(stdout, w, "Stage", "%s", stage);
        int64_t sid = json_int(job, "scene_id", -1);
        if (sid > 0)
                kv_print(stdout, w, "Scene", "%" PRId64, sid);
        else
                kv_print(stdout, w, "Scene", "-");
        print_time_field(w, "Created", job, "created_at", NULL);
        print_time_field(w, "Started", job, "started_at", "created_at");
        print_time_field(w, "Finished", job, "finished_at", "started_at");
        if (err)
                kv_print(stdout, w, "Error", "%s", err);
        const cJSON *res = cJSON_GetObjectItemCaseSensitive(job, "result");
        if (res && !cJSON_IsNull(res)) {
                char summary[512];
                kv_print(stdout, w, "Result", "%s", job_result_summary(res, summary, sizeof(summary)));
                if (json_str(res, "note"))
                        kv_print(stdout, w, "Note", "%s", json_str(res, "note"));
                const cJSON *scenes = cJSON_GetObjectItemCaseSensitive(res, "scenes");
                if (cJSON_GetArraySize(scenes) > 1) {
                        putchar('\n');
                        if (print_process_table(res) < 0)
                                return oom();
                }
        }
        return EXIT_OK;
}

static int get_job_id(const char *verb, const char *s, int64_t *ret) {
        if (parse_id(s, ret) < 0)
                return usage_error(verb, "invalid job id '%s' (expected a positive integer)", s);
        return 0;
}

int verb_job_show(_unused_ int argc, char **argv) {
        int64_t id;
        int r = get_job_id("job show", argv[0], &id);
        if (r)
                return r;
        rpc_client *c = NULL;
        rpc_msg *m = NULL;
        r = connect_daemon(&c, false);
        if (r != EXIT_OK)
                return r;
        r = rpc_call(c, "job.get", id_params(id), &m);
        if (r != 0)
                r = call_failed(c, r);
        else if (arg_json)
                print_json(m->result);
        else
                r = print_job(m->result);
        rpc_msg_free(m);
        rpc_client_free(c);
        return r;
}

/* ---- log ---- */

/* "2026-12-22T03:22:14.123Z  info     message" */
static void print_log_line(const cJSON *l) {
        const char *t = json_str(l, "time"), *lv = json_str(l, "level"), *msg = json_str(l, "message");
        char *e = str_escape(msg ? msg : "");
        printf("%s  %-7s  %s\n", t ? t : "?", lv ? lv : "?", e ? e : "");
        free(e);
}

/* Prints the lines after *seq; moves *seq on. */
static int print_log_page(rpc_client *c, int64_t id, int64_t *seq, cJSON *all, const char **state) {
        for (;;) {
                cJSON *p = id_params(id);
                if (!p)
                        return oom();
                cJSON_AddNumberToObject(p, "after", (double)*seq);
                rpc_msg *m = NULL;
                int r = rpc_call(c, "job.log", p, &m);
                if (r != 0)
                        return call_failed(c, r);
                static char st[16];
                snprintf(st, sizeof(st), "%s", json_str(m->result, "state") ? json_str(m->result, "state") : "");
                *state = st;
                const cJSON *lines = cJSON_GetObjectItemCaseSensitive(m->result, "lines"), *l;
                int n = 0;
                cJSON_ArrayForEach(l, lines) {
                        int64_t q = json_int(l, "seq", 0);
                        if (q <= *seq)
                                continue;
                        *seq = q;
                        n++;
                        if (all)
                                cJSON_AddItemToArray(all, cJSON_Duplicate(l, true));
                        else
                                print_log_line(l);
                }
                rpc_msg_free(m);
                if (n == 0)
                        return EXIT_OK;
        }
}

int verb_job_log(_unused_ int argc, char **argv) {
        int64_t id;
        int r = get_job_id("job log", argv[0], &id);
        if (r)
                return r;
        if (arg_follow && arg_json)
                return usage_error("job log", "--follow prints lines as they come; --json prints the log once");
        rpc_client *c = NULL;
        r = connect_daemon(&c, false);
        if (r != EXIT_OK)
                return r;
        /* subscribed before the first page, so that no line falls between the two */
        if (arg_follow && (r = subscribe_topic(c, "job")) != EXIT_OK) {
                rpc_client_free(c);
                return r;
        }
        int64_t seq = 0;
        const char *state = "";
        cJSON *all = arg_json ? cJSON_CreateArray() : NULL;
        r = print_log_page(c, id, &seq, all, &state);
        if (r == EXIT_OK && all) {
                cJSON *o = cJSON_CreateObject();
                cJSON_AddNumberToObject(o, "job_id", (double)id);
                cJSON_AddStringToObject(o, "state", state);
                cJSON_AddItemToObject(o, "lines", all);
                all = NULL;
                print_json(o);
                cJSON_Delete(o);
        }
        cJSON_Delete(all);
        bool over = ended(state);
        if (r != EXIT_OK || !arg_follow || over) {
                rpc_client_free(c);
                return r != EXIT_OK ? r : arg_follow && strcmp(state, "done") != 0 ? EXIT_DAEMON : EXIT_OK;
        }
        fflush(stdout);
        static const int sigs[] = { SIGINT, SIGTERM };
        trap_signals(c, sigs, RSD_ARRAY_SIZE(sigs));
        while (!over) {
                rpc_msg *m = NULL;
                int k = rpc_next_notification(c, true, &m);
                if (got_signal)
                        break;
                if (k == -EINTR)
                        continue;
                if (k < 0) {
                        fprintf(stderr, "rsdctl: %s while following job %" PRId64 "\n", c->errmsg, id);
                        rpc_client_free(c);
                        return EXIT_CONNECT;
                }
                if (m->method && json_int(m->params, "job_id", -1) == id) {
                        if (strcmp(m->method, "job.log") == 0 && json_int(m->params, "seq", 0) > seq) {
                                seq = json_int(m->params, "seq", 0);
                                print_log_line(m->params);
                                fflush(stdout);
                        } else if (strcmp(m->method, "job.state") == 0 && ended(json_str(m->params, "state"))) {
                                over = true;
                        }
                }
                rpc_msg_free(m);
        }
        if (over)       /* lines stored just before the end that no event brought */
                r = print_log_page(c, id, &seq, NULL, &state);
        rpc_client_free(c);
        if (got_signal)
                die_by_signal(last_signal);
        return r != EXIT_OK ? r : strcmp(state, "done") == 0 ? EXIT_OK : EXIT_DAEMON;
}

/* ---- cancel ---- */

int verb_job_cancel(_unused_ int argc, char **argv) {
        int64_t id;
        int r = get_job_id("job cancel", argv[0], &id);
        if (r)
                return r;
        rpc_client *c = NULL;
        rpc_msg *m = NULL;
        r = connect_daemon(&c, false);
        if (r != EXIT_OK)
                return r;
        r = rpc_call(c, "job.cancel", id_params(id), &m);
        if (r != 0)
                r = call_failed(c, r);
        else if (arg_json)
                print_json(m->result);
        else {
                const char *st = json_str(m->result, "state");
                if (st && strcmp(st, "cancelled") != 0)
                        printf("Cancelling job %" PRId64 "; it stops at its next check.\n", id);
                else
                        printf("Cancelled job %" PRId64 ".\n", id);
        }
        rpc_msg_free(m);
        rpc_client_free(c);
        return r;
}

/* ---- wait ---- */

int verb_job_wait(_unused_ int argc, char **argv) {
        int64_t id;
        int r = get_job_id("job wait", argv[0], &id);
        if (r)
                return r;
        rpc_client *c = NULL;
        rpc_msg *m = NULL;
        cJSON *final = NULL;
        r = connect_daemon(&c, false);
        if (r != EXIT_OK)
                return r;
        static const int sigs[] = { SIGINT };
        trap_signals(c, sigs, RSD_ARRAY_SIZE(sigs));
        /* Subscribe before looking, so that the end cannot pass unseen in between. */
        r = subscribe_topic(c, "job");
        if (r != EXIT_OK)
                goto finish;
        r = rpc_call(c, "job.get", id_params(id), &m);
        if (r != 0) {
                r = call_failed(c, r);
                goto finish;
        }
        const char *kind = json_str(m->result, "kind");
        if (!ended(json_str(m->result, "state"))) {
                char title[96];
                char *ek = str_escape(kind ? kind : "job");
                snprintf(title, sizeof(title), "%s job %" PRId64, ek ? ek : "", id);
                free(ek);
                m = rpc_msg_free(m);
                r = wait_job(c, id, title, JOB_SIGINT_STOP, &final);
                if (r != EXIT_OK)
                        goto finish;
                /* The whole job, with its times, as 'job show' has it. */
                r = rpc_call(c, "job.get", id_params(id), &m);
                if (r != 0) {
                        r = call_failed(c, r);
                        goto finish;
                }
        }
        if (arg_json)
                print_json(m->result);
        else {
                r = print_job(m->result);
                if (r != EXIT_OK)
                        goto finish;
        }
        const char *st = json_str(m->result, "state");
        if (st && strcmp(st, "done") != 0) {
                char what[64];
                snprintf(what, sizeof(what), "job %" PRId64, id);
                cJSON *o = cJSON_CreateObject();
                cJSON_AddNumberToObject(o, "job_id", (double)id);
                cJSON_AddItemToObject(o, "state", cJSON_CreateString(st));
                const char *err = json_str(m->result, "error");
                if (err)
                        cJSON_AddStringToObject(o, "error", err);
                r = job_not_done(o, what);
                cJSON_Delete(o);
        } else
                r = EXIT_OK;
finish:
        cJSON_Delete(final);
        rpc_msg_free(m);
        rpc_client_free(c);
        return r;
}

/* ---- list ---- */

int verb_job_list(_unused_ int argc, _unused_ char **argv) {
        rpc_client *c = NULL;
        rpc_msg *m = NULL;
        table *t = NULL;
        int r = connect_daemon(&c, false);
        if (r != EXIT_OK)
                return r;
        cJSON *p = cJSON_CreateObject();
        if (!p)
                goto oom;
        if (arg_job_state)
                cJSON_AddStringToObject(p, "state", arg_job_state);
        r = rpc_call(c, "job.list", p, &m);
        if (r != 0) {
                r = call_failed(c, r);
                goto finish;
        }
        const cJSON *jobs = cJSON_GetObjectItemCaseSensitive(m->result, "jobs");
        if (!cJSON_IsArray(jobs)) {
                fprintf(stderr, "rsdctl: protocol error: job.list returned no \"jobs\" array\n");
                r = EXIT_CONNECT;
                goto finish;
        }
        if (arg_json) {
                print_json(m->result);
                r = EXIT_OK;
                goto finish;
        }
        t = table_new("ID", "KIND", "STATE", "PROGRESS", "SCENE", "CREATED", "DETAIL", NULL);
        if (!t)
                goto oom;
        table_set_precision(t, 3, 0);
        const cJSON *j;
        cJSON_ArrayForEach(j, jobs) {
                const char *st = json_str(j, "state");
                const cJSON *res = cJSON_GetObjectItemCaseSensitive(j, "result");
                char detail[512] = "";
                if (st && strcmp(st, "failed") == 0 && json_str(j, "error"))
                        snprintf(detail, sizeof(detail), "%s", json_str(j, "error"));
                else if (st && strcmp(st, "done") == 0 && res && !cJSON_IsNull(res))
                        job_result_summary(res, detail, sizeof(detail));
                else if (st && (strcmp(st, "running") == 0 || strcmp(st, "queued") == 0) && json_str(j, "stage"))
                        snprintf(detail, sizeof(detail), "%s", json_str(j, "stage"));
                const cJSON *sid = cJSON_GetObjectItemCaseSensitive(j, "scene_id");
                if (table_add_json(t, TABLE_INT, cJSON_GetObjectItemCaseSensitive(j, "id")) < 0 ||
                    table_add_json(t, TABLE_STRING, cJSON_GetObjectItemCaseSensitive(j, "kind")) < 0 ||
                    table_add_json(t, TABLE_STRING, cJSON_GetObjectItemCaseSensitive(j, "state")) < 0 ||
                    table_add_json(t, TABLE_PERCENT, cJSON_GetObjectItemCaseSensitive(j, "progress")) < 0 ||
                    table_add_json(t, TABLE_INT, sid) < 0 ||
                    table_add_json(t, TABLE_TIMESTAMP, cJSON_GetObjectItemCaseSensitive(j, "created_at")) < 0 ||
                    table_add_string(t, detail) < 0)
                        goto oom;
        }
        size_t rows = table_rows(t);
        if ((rows > 0 || arg_legend) && table_print(t, stdout, arg_legend) < 0)
                goto oom;
        if (arg_legend)
                printf("\n%zu job%s listed.\n", rows, rows == 1 ? "" : "s");
        r = EXIT_OK;
        goto finish;
oom:
        r = oom();
finish:
        table_free(t);
        rpc_msg_free(m);
        rpc_client_free(c);
        return r;
}
