/* rsdctl's scene verbs: record (and wait), list, show, delete, cancel, export. */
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

static int oom(void) {
        fprintf(stderr, "rsdctl: out of memory\n");
        return EXIT_CONNECT;
}

static cJSON *id_params(int64_t id) {
        cJSON *p = cJSON_CreateObject();
        if (p && !cJSON_AddNumberToObject(p, "id", (double)id)) {
                cJSON_Delete(p);
                return NULL;
        }
        return p;
}

static int get_id_arg(const char *verb, const char *s, int64_t *ret) {
        if (parse_id(s, ret) < 0)
                return usage_error(verb, "invalid scene id '%s' (expected a positive integer)", s);
        return 0;
}

/* ---- show ---- */

static void fmt_number(double d, char *buf, size_t n) {
        if (d == floor(d) && fabs(d) < 9007199254740992.0)
                snprintf(buf, n, "%.0f", d);
        else {
                snprintf(buf, n, "%.15g", d);
                if (strtod(buf, NULL) != d)
                        snprintf(buf, n, "%.17g", d);
        }
}

static void print_fields(const cJSON *o, const char *prefix) {
        const cJSON *it;
        cJSON_ArrayForEach(it, o) {
                char key[256], num[64], size[32];
                snprintf(key, sizeof(key), "%s%s", prefix, it->string ? it->string : "?");
                if (cJSON_IsObject(it)) {
                        char sub[260];
                        snprintf(sub, sizeof(sub), "%s.", key);
                        print_fields(it, sub);
                        continue;
                }
                char *ek = str_escape(key);
                if (cJSON_IsString(it)) {
                        char *e = str_escape(it->valuestring);
                        printf("%s: %s\n", ek, e ? e : "");
                        free(e);
                } else if (cJSON_IsNumber(it)) {
                        fmt_number(it->valuedouble, num, sizeof(num));
                        if (strcmp(key, "bytes") == 0 && it->valuedouble >= 1024)
                                printf("%s: %s (%s)\n", ek, num, fmt_size((uint64_t)it->valuedouble, size, sizeof(size)));
                        else
                                printf("%s: %s\n", ek, num);
                } else if (cJSON_IsBool(it))
                        printf("%s: %s\n", ek, cJSON_IsTrue(it) ? "yes" : "no");
                else if (cJSON_IsNull(it))
                        printf("%s: -\n", ek);
                else {
                        char *s = cJSON_PrintUnformatted(it), *e = str_escape(s);
                        printf("%s: %s\n", ek, e ? e : "");
                        free(e);
                        free(s);
                }
                free(ek);
        }
}

void print_scene(const cJSON *scene) {
        print_fields(scene, "");
}

/* Fetches scene id and prints it (JSON or fields). Returns the exit status. */
static int show_scene(rpc_client *c, int64_t id) {
        rpc_msg *m = NULL;
        int r = rpc_call(c, "scene.get", id_params(id), &m);
        if (r != 0)
                return call_failed(c, r);
        if (arg_json)
                print_json(m->result);
        else
                print_scene(m->result);
        rpc_msg_free(m);
        return EXIT_OK;
}

int verb_scene_show(_unused_ int argc, char **argv) {
        int64_t id;
        int r = get_id_arg("scene show", argv[0], &id);
        if (r)
                return r;
        rpc_client *c = NULL;
        r = connect_daemon(&c, false);
        if (r == EXIT_OK)
                r = show_scene(c, id);
        rpc_client_free(c);
        return r;
}

/* ---- delete, cancel ---- */

static int simple_call(const char *verb, const char *method, const char *arg, const char *done) {
        int64_t id;
        int r = get_id_arg(verb, arg, &id);
        if (r)
                return r;
        rpc_client *c = NULL;
        rpc_msg *m = NULL;
        r = connect_daemon(&c, false);
        if (r != EXIT_OK)
                return r;
        r = rpc_call(c, method, id_params(id), &m);
        if (r != 0)
                r = call_failed(c, r);
        else if (arg_json)
                print_json(m->result);
        else
                printf("%s scene %" PRId64 ".\n", done, id);
        rpc_msg_free(m);
        rpc_client_free(c);
        return r;
}

int verb_scene_delete(_unused_ int argc, char **argv) {
        return simple_call("scene delete", "scene.delete", argv[0], "Deleted");
}

int verb_scene_cancel(_unused_ int argc, char **argv) {
        return simple_call("scene cancel", "scene.cancel", argv[0], "Cancelled");
}

/* ---- list ---- */

#define LIST_PAGE 1000
#define LIST_MAX_PAGES 1000

int verb_scene_list(_unused_ int argc, _unused_ char **argv) {
        rpc_client *c = NULL;
        rpc_msg *first = NULL, *m = NULL;
        table *t = NULL;
        int r = connect_daemon(&c, false);
        if (r != EXIT_OK)
                return r;

        /* Page through all matching scenes, gathering them into the first page's array. */
        cJSON *all = NULL;
        int64_t total = 0;
        for (int page = 0; page < LIST_MAX_PAGES; page++) {
                cJSON *p = cJSON_CreateObject();
                if (!p)
                        goto oom;
                if (arg_label)
                        cJSON_AddStringToObject(p, "label", arg_label);
                if (arg_state)
                        cJSON_AddStringToObject(p, "state", arg_state);
                cJSON_AddNumberToObject(p, "limit", LIST_PAGE);
                cJSON_AddNumberToObject(p, "offset", all ? cJSON_GetArraySize(all) : 0);
                r = rpc_call(c, "scene.list", p, &m);
                if (r != 0) {
                        r = call_failed(c, r);
                        goto finish;
                }
                cJSON *res = (cJSON *)m->result;
                cJSON *scenes = cJSON_GetObjectItemCaseSensitive(res, "scenes");
                if (!cJSON_IsArray(scenes)) {
                        fprintf(stderr, "rsdctl: protocol error: scene.list returned no \"scenes\" array\n");
                        r = EXIT_CONNECT;
                        goto finish;
                }
                total = json_int(res, "total", 0);
                int got = cJSON_GetArraySize(scenes);
                if (!first) {
                        first = m;
                        all = scenes;
                } else {
                        cJSON *s;
                        while ((s = cJSON_DetachItemFromArray(scenes, 0)))
                                cJSON_AddItemToArray(all, s);
                        m = rpc_msg_free(m);
                }
                m = NULL;
                if (got == 0 || cJSON_GetArraySize(all) >= total)
                        break;
        }
        if (arg_json) {
                print_json(first->result);
                r = EXIT_OK;
                goto finish;
        }

        t = table_new("ID", "LABEL", "STATE", "CREATED", "FRAMES", "MODE", "MODEL", "SERIAL", NULL);
        if (!t)
                goto oom;
        const cJSON *s;
        cJSON_ArrayForEach(s, all) {
                char mode[64] = "";
                int64_t w = json_int(s, "width", -1), h = json_int(s, "height", -1), fps = json_int(s, "fps", -1);
                if (w > 0 && h > 0)
                        snprintf(mode, sizeof(mode), "%" PRId64 "x%" PRId64 "@%" PRId64, w, h, fps);
                if (table_add_json(t, TABLE_INT, cJSON_GetObjectItemCaseSensitive(s, "id")) < 0 ||
                    table_add_json(t, TABLE_STRING, cJSON_GetObjectItemCaseSensitive(s, "label")) < 0 ||
                    table_add_json(t, TABLE_STRING, cJSON_GetObjectItemCaseSensitive(s, "state")) < 0 ||
                    table_add_json(t, TABLE_TIMESTAMP, cJSON_GetObjectItemCaseSensitive(s, "created_at")) < 0 ||
                    table_add_json(t, TABLE_INT, cJSON_GetObjectItemCaseSensitive(s, "frames")) < 0 ||
                    table_add_string(t, mode) < 0 ||
                    table_add_json(t, TABLE_STRING, cJSON_GetObjectItemCaseSensitive(s, "model")) < 0 ||
                    table_add_json(t, TABLE_STRING, cJSON_GetObjectItemCaseSensitive(s, "serial")) < 0)
                        goto oom;
        }
        size_t rows = table_rows(t);
        if ((rows > 0 || arg_legend) && table_print(t, stdout, arg_legend) < 0)
                goto oom;
        if (arg_legend) {
                if ((int64_t)rows < total)
                        printf("\n%zu of %" PRId64 " scenes listed.\n", rows, total);
                else
                        printf("\n%zu scene%s listed.\n", rows, rows == 1 ? "" : "s");
        }
        r = EXIT_OK;
        goto finish;
oom:
        r = oom();
finish:
        table_free(t);
        rpc_msg_free(m);
        rpc_msg_free(first);
        rpc_client_free(c);
        return r;
}

/* ---- record ---- */

static int send_cancel(rpc_client *c, progress *p, int64_t id) {
        rpc_msg *m = NULL;
        progress_note(p, "Cancelling scene %" PRId64 " (Ctrl-C again to stop waiting)...", id);
        int r = rpc_call(c, "scene.cancel", id_params(id), &m);
        rpc_msg_free(m);
        if (r == RPC_ERR_DAEMON && c->err_code == RSD_RPC_INVALID_STATE)
                return 0;   /* it ended meanwhile: its final state is on its way */
        if (r == RPC_ERR_DAEMON) {
                progress_clear(p);
                fprintf(stderr, "rsdctl: cannot cancel scene %" PRId64 ": %s\n", id, c->err_message);
                return 0;   /* keep waiting */
        }
        if (r < 0) {
                progress_clear(p);
                return call_failed(c, r);
        }
        return 0;
}

int verb_scene_record(_unused_ int argc, _unused_ char **argv) {
        rpc_client *c = NULL;
        rpc_msg *m = NULL;
        char *final_state = NULL, *reason = NULL;
        int r = connect_daemon(&c, false);
        if (r != EXIT_OK)
                return r;

        if (!arg_no_wait) {
                /* Ctrl-C cancels the recording instead of leaving it running unseen. */
                static const int sigs[] = { SIGINT };
                trap_signals(c, sigs, RSD_ARRAY_SIZE(sigs));
                /* Subscribe first, so that no event of the new scene can be missed. */
                cJSON *sp = cJSON_CreateObject();
                cJSON *topics = cJSON_AddArrayToObject(sp, "topics");
                cJSON_AddItemToArray(topics, cJSON_CreateString("scene"));
                r = rpc_call(c, "events.subscribe", sp, &m);
                if (r != 0) {
                        r = call_failed(c, r);
                        goto finish;
                }
                m = rpc_msg_free(m);
        }

        cJSON *params = cJSON_CreateObject();
        if (!params) {
                r = oom();
                goto finish;
        }
        if (arg_frames > 0)
                cJSON_AddNumberToObject(params, "frames", (double)arg_frames);
        if (arg_label)
                cJSON_AddStringToObject(params, "label", arg_label);
        if (arg_width > 0)
                cJSON_AddNumberToObject(params, "width", (double)arg_width);
        if (arg_height > 0)
                cJSON_AddNumberToObject(params, "height", (double)arg_height);
        if (arg_fps > 0)
                cJSON_AddNumberToObject(params, "fps", (double)arg_fps);
        r = rpc_call(c, "scene.record", params, &m);
        if (r != 0) {
                r = call_failed(c, r);
                goto finish;
        }
        int64_t id = json_int(m->result, "scene_id", -1);
        if (id < 0) {
                fprintf(stderr, "rsdctl: protocol error: scene.record returned no scene_id\n");
                r = EXIT_CONNECT;
                goto finish;
        }
        if (arg_no_wait) {
                if (arg_json)
                        print_json(m->result);
                else
                        printf("%" PRId64 "\n", id);
                r = EXIT_OK;
                goto finish;
        }

        progress p;
        char title[64];
        snprintf(title, sizeof(title), "scene %" PRId64, id);
        progress_init(&p, progress_mode_pick(arg_progress, true), title, "frames");
        if (p.mode != PROGRESS_OFF) {
                const cJSON *mode = cJSON_GetObjectItemCaseSensitive(m->result, "mode");
                const char *label = json_str(m->result, "label");
                char *el = str_escape(label ? label : "");
                progress_note(&p, "Recording scene %" PRId64 ": %" PRId64 " frames, %" PRId64 "x%" PRId64 " @ %" PRId64 " fps%s%s%s%s", id,
                              json_int(m->result, "frames", 0), json_int(mode, "width", 0), json_int(mode, "height", 0),
                              json_int(mode, "fps", 0), el && *el ? ", label \"" : "", el ? el : "",
                              el && *el ? "\"" : "", p.mode == PROGRESS_BAR ? ". Ctrl-C cancels." : "");
                free(el);
        }
        m = rpc_msg_free(m);

        snprintf(second_signal_note, sizeof(second_signal_note),
                 "\nrsdctl: stopped waiting; scene %" PRId64 " may still be recording\n", id);
        bool cancel_sent = false;
        while (!final_state) {
                if (got_signal && !cancel_sent) {
                        cancel_sent = true;
                        r = send_cancel(c, &p, id);
                        if (r != 0)
                                goto finish;
                        continue;
                }
                r = rpc_next_notification(c, true, &m);
                if (r == -EINTR)
                        continue;
                if (r < 0) {
                        progress_clear(&p);
                        fprintf(stderr, "rsdctl: %s while waiting for scene %" PRId64 " to finish recording\n",
                                c->errmsg, id);
                        r = EXIT_CONNECT;
                        goto finish;
                }
                const cJSON *pa = m->params;
                if (json_int(pa, "scene_id", -1) != id) {
                        m = rpc_msg_free(m);
                        continue;
                }
                if (strcmp(m->method, "scene.progress") == 0) {
                        double fps = 0, eta = -1;
                        json_num(pa, "fps", &fps);
                        json_num(pa, "eta_s", &eta);
                        char detail[128];
                        snprintf(detail, sizeof(detail), "%" PRId64 " dropped, %" PRId64 " flagged, %.1f fps",
                                 json_int(pa, "dropped", 0), json_int(pa, "flagged", 0), fps);
                        int64_t done = json_int(pa, "frames", 0), total = json_int(pa, "total", 0);
                        progress_update(&p, done > 0 ? (uint64_t)done : 0, total > 0 ? (uint64_t)total : 0, detail, eta);
                } else if (strcmp(m->method, "scene.state") == 0) {
                        const char *st = json_str(pa, "state");
                        if (st && strcmp(st, "recording") != 0) {
                                final_state = strdup(st);
                                const char *why = json_str(pa, "reason");
                                reason = why ? strdup(why) : NULL;
                                if (!final_state) {
                                        r = oom();
                                        goto finish;
                                }
                        }
                }
                m = rpc_msg_free(m);
        }
        progress_clear(&p);

        /* The scene as 'scene show' has it; when that fails (rsdd stopping ends a recording
         * and then the connection), the outcome is still reported from the notification. */
        r = show_scene(c, id);
        if (strcmp(final_state, "complete") != 0) {
                char *e = str_escape(reason ? reason : "no reason given");
                if (strcmp(final_state, "failed") == 0)
                        fprintf(stderr, "rsdctl: scene %" PRId64 " failed: %s\n", id, e ? e : "");
                else {
                        char *es = str_escape(final_state);
                        fprintf(stderr, "rsdctl: scene %" PRId64 " ended %s: %s\n", id, es ? es : "", e ? e : "");
                        free(es);
                }
                free(e);
                r = EXIT_DAEMON;
        }
finish:
        free(final_state);
        free(reason);
        rpc_msg_free(m);
        rpc_client_free(c);
        return r;
}

/* ---- export ---- */

#define EXPORT_PAGE 16

/* An attachment name is a relative path of [a-z0-9_.] components: no "..", no ".", no
 * empty component, nothing absolute. */
static bool valid_name(const char *s) {
        size_t n = strlen(s);
        if (n == 0 || n > 255 || s[0] == '/' || s[n - 1] == '/')
                return false;
        for (const char *p = s; *p; p++)
                if (!((*p >= 'a' && *p <= 'z') || (*p >= '0' && *p <= '9') || *p == '_' || *p == '.' || *p == '/'))
                        return false;
        for (const char *p = s; *p;) {
                const char *e = strchr(p, '/');
                size_t len = e ? (size_t)(e - p) : strlen(p);
                if (len == 0 || (len == 1 && p[0] == '.') || (len == 2 && p[0] == '.' && p[1] == '.'))
                        return false;
                p += len;
                if (*p == '/')
                        p++;
        }
        return true;
}

static int write_file(const char *dir, const char *name, const void *data, size_t len) {
        char *path = NULL;
        if (asprintf(&path, "%s/%s", dir, name) < 0)
                return -ENOMEM;
        /* The name's directories inside DIR (color/ and depth/ exist already; a valid name
         * cannot leave DIR). */
        char *slash = strrchr(path, '/');
        int r = 0;
        if (slash > path + strlen(dir)) {
                *slash = 0;
                r = rsd_mkdir_p(path, 0755);
                *slash = '/';
        }
        if (r >= 0)
                r = rsd_write_file_atomic(path, data, len);
        if (r < 0)
                fprintf(stderr, "rsdctl: cannot write %s: %s\n", path, strerror(-r));
        free(path);
        return r;
}

int verb_scene_export(_unused_ int argc, char **argv) {
        int64_t id;
        int r = get_id_arg("scene export", argv[0], &id);
        if (r)
                return r;
        const char *dir = argv[1];
        if (!*dir)
                return usage_error("scene export", "DIR must not be empty");

        rpc_client *c = NULL;
        rpc_msg *m = NULL;
        r = connect_daemon(&c, false);
        if (r != EXIT_OK)
                return r;
        /* Ctrl-C stops between two files, so that no temporary file is left behind. */
        static const int sigs[] = { SIGINT, SIGTERM };
        trap_signals(c, sigs, RSD_ARRAY_SIZE(sigs));

        progress p;
        char title[64];
        snprintf(title, sizeof(title), "export %" PRId64, id);
        progress_init(&p, progress_mode_pick(arg_progress, false), title, "frames");

        int64_t start = 0, total = -1, frames = 0, files = 0;
        uint64_t bytes = 0;
        bool dirs_made = false;
        for (;;) {
                cJSON *params = id_params(id);
                if (!params)
                        goto oom;
                cJSON_AddNumberToObject(params, "start", (double)start);
                cJSON_AddNumberToObject(params, "count", EXPORT_PAGE);
                r = rpc_call(c, "scene.export", params, &m);
                if (r != 0) {
                        progress_clear(&p);
                        r = call_failed(c, r);
                        goto finish;
                }
                const cJSON *res = m->result;
                total = json_int(res, "total", -1);
                const cJSON *fr = cJSON_GetObjectItemCaseSensitive(res, "frames");
                const cJSON *atts = cJSON_GetObjectItemCaseSensitive(res, "attachments");
                int nframes = cJSON_GetArraySize(fr);
                if (total < 0 || json_int(res, "start", -1) != start || (nframes == 0 && start < total) ||
                    (size_t)cJSON_GetArraySize(atts) != m->n_atts) {
                        progress_clear(&p);
                        fprintf(stderr, "rsdctl: protocol error: unexpected scene.export result\n");
                        r = EXIT_CONNECT;
                        goto finish;
                }
                if (!dirs_made) {
                        static const char *const subdirs[] = { "", "/color", "/depth" };
                        for (size_t i = 0; i < RSD_ARRAY_SIZE(subdirs); i++) {
                                char *d = NULL;
                                if (asprintf(&d, "%s%s", dir, subdirs[i]) < 0)
                                        goto oom;
                                int k = rsd_mkdir_p(d, 0755);
                                if (k < 0) {
                                        progress_clear(&p);
                                        fprintf(stderr, "rsdctl: cannot create directory %s: %s\n", d, strerror(-k));
                                        free(d);
                                        r = EXIT_DAEMON;
                                        goto finish;
                                }
                                free(d);
                        }
                        const cJSON *cj = cJSON_GetObjectItemCaseSensitive(res, "camera_json");
                        if (!cJSON_IsObject(cj)) {
                                progress_clear(&p);
                                fprintf(stderr, "rsdctl: protocol error: scene.export returned no camera_json\n");
                                r = EXIT_CONNECT;
                                goto finish;
                        }
                        char *s = json_format_pretty(cj);
                        if (!s)
                                goto oom;
                        size_t len = strlen(s);
                        int k = write_file(dir, "camera.json", s, len);
                        free(s);
                        if (k < 0) {
                                r = EXIT_DAEMON;
                                goto finish;
                        }
                        bytes += len;
                        files++;
                        dirs_made = true;
                }
                size_t i = 0;
                const cJSON *a;
                cJSON_ArrayForEach(a, atts) {
                        if (got_signal)
                                break;
                        const char *name = json_str(a, "name");
                        if (!name || !valid_name(name)) {
                                progress_clear(&p);
                                char *e = str_escape(name ? name : "(none)");
                                fprintf(stderr, "rsdctl: protocol error: refusing attachment name \"%s\"\n", e ? e : "");
                                free(e);
                                r = EXIT_CONNECT;
                                goto finish;
                        }
                        if (write_file(dir, name, m->atts[i].data, m->atts[i].nbytes) < 0) {
                                progress_clear(&p);
                                r = EXIT_DAEMON;
                                goto finish;
                        }
                        bytes += m->atts[i].nbytes;
                        files++;
                        i++;
                }
                if (got_signal) {
                        progress_clear(&p);
                        fprintf(stderr, "rsdctl: interrupted; %s holds %" PRId64 " complete frames of scene %" PRId64 "\n",
                                dir, frames, id);
                        die_by_signal(last_signal);
                }
                frames += nframes;
                start += nframes;
                m = rpc_msg_free(m);
                char detail[64], b[32];
                snprintf(detail, sizeof(detail), "%s written", fmt_size(bytes, b, sizeof(b)));
                progress_update(&p, (uint64_t)frames, (uint64_t)total, detail, -1);
                if (start >= total)
                        break;
        }
        progress_clear(&p);

        if (arg_json) {
                cJSON *o = cJSON_CreateObject();
                if (!o)
                        goto oom;
                cJSON_AddStringToObject(o, "dir", dir);
                cJSON_AddNumberToObject(o, "frames", (double)frames);
                cJSON_AddNumberToObject(o, "bytes", (double)bytes);
                print_json(o);
                cJSON_Delete(o);
        } else {
                char b[32];
                char *e = str_escape(dir);
                printf("Exported %" PRId64 " frame%s of scene %" PRId64 " to %s: %" PRId64 " files, %" PRIu64
                       " bytes (%s).\n",
                       frames, frames == 1 ? "" : "s", id, e ? e : dir, files, bytes, fmt_size(bytes, b, sizeof(b)));
                free(e);
        }
        r = EXIT_OK;
        goto finish;
oom:
        progress_clear(&p);
        r = oom();
finish:
        rpc_msg_free(m);
        rpc_client_free(c);
        return r;
}
