/* rsdctl's scene verbs: record (and wait), import, list, show, process, render, delete,
 * cancel, export. */
#include <inttypes.h>
#include <limits.h>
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

static void print_field(const cJSON *it, const char *prefix) {
        char key[256], num[64], size[32];
        snprintf(key, sizeof(key), "%s%s", prefix, it->string ? it->string : "?");
        if (cJSON_IsObject(it)) {
                char sub[260];
                snprintf(sub, sizeof(sub), "%s.", key);
                print_fields(it, sub);
                return;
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

void print_fields(const cJSON *o, const char *prefix) {
        const cJSON *it;
        cJSON_ArrayForEach(it, o)
                print_field(it, prefix);
}

/* Sorted frame indices as ranges, "20-24,60-63", at most max_len bytes of them, then
 * " and N more". Returns a malloc'd string or NULL on OOM. */
static char *format_ranges(int64_t *v, size_t n, size_t max_len) {
        char *buf = NULL;
        size_t len = 0;
        FILE *f = open_memstream(&buf, &len);
        if (!f)
                return NULL;
        for (size_t i = 1; i < n; i++)     /* insertion sort: already sorted in practice */
                for (size_t j = i; j > 0 && v[j - 1] > v[j]; j--) {
                        int64_t t = v[j];
                        v[j] = v[j - 1];
                        v[j - 1] = t;
                }
        size_t i = 0;
        while (i < n) {
                size_t j = i;
                while (j + 1 < n && v[j + 1] <= v[j] + 1)
                        j++;
                fflush(f);
                if (len > max_len) {
                        fprintf(f, " and %zu more", n - i);
                        break;
                }
                fprintf(f, "%s%" PRId64, i ? "," : "", v[i]);
                if (v[j] != v[i])
                        fprintf(f, "-%" PRId64, v[j]);
                i = j + 1;
        }
        if (fclose(f) != 0) {
                free(buf);
                return NULL;
        }
        return buf;
}

typedef struct reason_group {
        const char *reason;       /* borrowed from the scene */
        int64_t *idx;
        size_t n, cap;
} reason_group;

#define MAX_REASONS 16

/* The rejected frames per reason, from the scene's per-frame records. */
static int print_rejected(const cJSON *frames, int w) {
        reason_group g[MAX_REASONS] = { 0 };
        size_t n_groups = 0;
        int r = 0;
        const cJSON *fr;
        cJSON_ArrayForEach(fr, frames) {
                if (!cJSON_IsTrue(cJSON_GetObjectItemCaseSensitive(fr, "rejected")))
                        continue;
                const char *reason = json_str(fr, "reason");
                if (!reason)
                        reason = "unspecified";
                size_t k = 0;
                while (k < n_groups && strcmp(g[k].reason, reason) != 0)
                        k++;
                if (k == n_groups) {
                        if (n_groups == MAX_REASONS)
                                k = MAX_REASONS - 1;   /* the last one collects the rest */
                        else
                                g[n_groups++].reason = reason;
                        if (k == MAX_REASONS - 1)
                                g[k].reason = "other";
                }
                if (g[k].n == g[k].cap) {
                        size_t cap = g[k].cap ? g[k].cap * 2 : 64;
                        int64_t *t = realloc(g[k].idx, cap * sizeof(int64_t));
                        if (!t) {
                                r = -ENOMEM;
                                goto finish;
                        }
                        g[k].idx = t;
                        g[k].cap = cap;
                }
                g[k].idx[g[k].n++] = json_int(fr, "index", -1);
        }
        for (size_t k = 0; k < n_groups; k++) {
                char *ranges = format_ranges(g[k].idx, g[k].n, 160);
                char *line = NULL;
                if (!ranges || asprintf(&line, "%s: %zu frame%s (%s)", g[k].reason, g[k].n, g[k].n == 1 ? "" : "s",
                                        ranges) < 0) {
                        free(ranges);
                        r = -ENOMEM;
                        goto finish;
                }
                if (k == 0)
                        kv_print(stdout, w, "Rejected", "%s", line);
                else {
                        char *e = str_escape(line);
                        printf("%*s  %s\n", w, "", e ? e : "");
                        free(e);
                }
                free(line);
                free(ranges);
        }
finish:
        for (size_t k = 0; k < MAX_REASONS; k++)
                free(g[k].idx);
        return r;
}

/* "close_diameter 15, motion_threshold 102" from an object of numbers (and others). */
static char *format_members(const cJSON *o, const char *unit) {
        char *buf = NULL;
        size_t len = 0;
        FILE *f = open_memstream(&buf, &len);
        if (!f)
                return NULL;
        const cJSON *it;
        bool first = true;
        cJSON_ArrayForEach(it, o) {
                char num[64];
                fprintf(f, "%s%s ", first ? "" : ", ", it->string ? it->string : "?");
                first = false;
                if (cJSON_IsNumber(it) && *unit)
                        fprintf(f, "%.*f%s", fabs(it->valuedouble) < 100 ? 1 : 0, it->valuedouble, unit);
                else if (cJSON_IsNumber(it)) {
                        fmt_number(it->valuedouble, num, sizeof(num));
                        fputs(num, f);
                } else if (cJSON_IsString(it))
                        fputs(it->valuestring, f);
                else if (cJSON_IsBool(it))
                        fputs(cJSON_IsTrue(it) ? "yes" : "no", f);
                else if (cJSON_IsNull(it))
                        fputs("-", f);
                else {
                        char *s = cJSON_PrintUnformatted(it);
                        fputs(s ? s : "?", f);
                        free(s);
                }
        }
        if (fclose(f) != 0) {
                free(buf);
                return NULL;
        }
        return buf;
}

/* kv_print() of a ", "-separated list, wrapped at 79 columns after a comma; continuation
 * lines are indented under the value. */
static void kv_print_wrapped(int w, const char *key, const char *list) {
        char *e = str_escape(list);
        if (!e)
                return;
        size_t col = (size_t)printf("%*s: ", w, key);
        const size_t indent = (size_t)w + 2;
        bool first = true;
        for (char *p = e; *p;) {
                char *sep = strstr(p, ", ");
                size_t n = sep ? (size_t)(sep - p) + 1 : strlen(p);   /* with the comma */
                if (!first && col + 1 + n > 79) {
                        printf("\n%*s", (int)indent, "");
                        col = indent;
                } else if (!first) {
                        putchar(' ');
                        col++;
                }
                fwrite(p, 1, n, stdout);
                col += n;
                first = false;
                p += n;
                if (*p == ' ')
                        p++;
        }
        putchar('\n');
        free(e);
}

/* Frames with a verdict (rejected true or false) and of those rejected. */
static void count_verdicts(const cJSON *frames, int64_t *ret_decided, int64_t *ret_rejected) {
        const cJSON *fr;
        *ret_decided = *ret_rejected = 0;
        cJSON_ArrayForEach(fr, frames) {
                const cJSON *rj = cJSON_GetObjectItemCaseSensitive(fr, "rejected");
                if (cJSON_IsBool(rj)) {
                        (*ret_decided)++;
                        *ret_rejected += cJSON_IsTrue(rj);
                }
        }
}

/* A scene the consolidation rejected carries no "processing" (no ground truth was made),
 * only the verdict of each frame: those are shown. */
static int print_verdicts_only(const cJSON *frames) {
        const int w = 11;
        int64_t decided, rejected;
        count_verdicts(frames, &decided, &rejected);
        printf("\nConsolidation:\n");
        kv_print(stdout, w, "Verdict", "no ground truth (see reason)");
        kv_print(stdout, w, "Frames", "%" PRId64 " kept, %" PRId64 " rejected of %" PRId64 " processed",
                 decided - rejected, rejected, decided);
        if (rejected > 0 && print_rejected(frames, w) < 0)
                return -ENOMEM;
        return 0;
}

/* The consolidation of a processed scene (scene.get's "processing"), for people. */
static int print_consolidation(const cJSON *scene, const cJSON *pr) {
        const int w = 11;
        char b1[64], b2[32], b3[32];
        double v, raw, med, gt;
        printf("\nConsolidation:\n");
        const char *at = json_str(pr, "processed_at"), *verdict = json_str(pr, "verdict");
        if (at || verdict)
                kv_print(stdout, w, "Processed", "%s%s%s%s", at ? fmt_timestamp(at, false, true, b1, sizeof(b1)) : "",
                         at && verdict ? ", " : "", verdict ? "verdict " : "", verdict ? verdict : "");
        int64_t kept = json_int(pr, "kept", -1), rejected = json_int(pr, "rejected", -1);
        const cJSON *frames = cJSON_GetObjectItemCaseSensitive(scene, "frames");
        int64_t used = json_int(pr, "frames", -1);   /* frames considered (--max-frames) */
        char of[48] = "";
        if (used >= 0)
                snprintf(of, sizeof(of), " of %" PRId64 " processed", used);
        if (kept >= 0 || rejected >= 0)
                kv_print(stdout, w, "Frames", "%" PRId64 " kept, %" PRId64 " rejected%s", kept < 0 ? 0 : kept,
                         rejected < 0 ? 0 : rejected, of);
        if (rejected > 0) {
                if (cJSON_IsArray(frames)) {
                        if (print_rejected(frames, w) < 0)
                                return -ENOMEM;
                } else
                        kv_print(stdout, w, "Rejected", "%" PRId64 " frames (no per-frame records)", rejected);
        }
        bool has_raw = json_num(pr, "raw_fill", &raw), has_med = json_num(pr, "median_fill", &med),
             has_gt = json_num(pr, "gt_fill", &gt);
        if (has_raw || has_med || has_gt) {
                char line[256] = "";
                size_t len = 0;
                if (has_raw)
                        len += (size_t)snprintf(line + len, sizeof(line) - len, "raw frames %s",
                                                fmt_percent(raw, 1, b2, sizeof(b2)));
                if (has_med && len < sizeof(line))
                        len += (size_t)snprintf(line + len, sizeof(line) - len, "%smedian %s", len ? ", " : "",
                                                fmt_percent(med, 1, b2, sizeof(b2)));
                if (has_gt && len < sizeof(line))
                        snprintf(line + len, sizeof(line) - len, "%sground truth %s", len ? ", " : "",
                                 fmt_percent(gt, 1, b2, sizeof(b2)));
                kv_print(stdout, w, "Fill rate", "%s", line);
        }
        int64_t measured = json_int(pr, "measured", -1), filled = json_int(pr, "filled", -1),
                holes = json_int(pr, "holes", -1);
        int64_t pixels = 0;
        if (measured >= 0 && filled >= 0 && holes >= 0)
                pixels = measured + filled + holes;
        if (pixels <= 0)
                pixels = json_int(scene, "width", 0) * json_int(scene, "height", 0);
        if (holes >= 0)
                kv_print(stdout, w, "Holes", "%" PRId64 " pixel%s%s%s%s left in the ground truth", holes,
                         holes == 1 ? "" : "s", pixels > 0 ? " (" : "",
                         pixels > 0 ? fmt_percent((double)holes / (double)pixels, 2, b2, sizeof(b2)) : "",
                         pixels > 0 ? ")" : "");
        if (measured >= 0 && filled >= 0) {
                if (pixels > 0)
                        kv_print(stdout, w, "Pixels", "%" PRId64 " measured (%s), %" PRId64 " filled (%s)", measured,
                                 fmt_percent((double)measured / (double)pixels, 1, b2, sizeof(b2)), filled,
                                 fmt_percent((double)filled / (double)pixels, 1, b3, sizeof(b3)));
                else
                        kv_print(stdout, w, "Pixels", "%" PRId64 " measured, %" PRId64 " filled", measured, filled);
        }
        if (json_num(pr, "noise_rms_m", &v))
                kv_print(stdout, w, "Noise RMS", "%.2f mm", v * 1000.0);
        else if (cJSON_HasObjectItem(pr, "noise_rms_m"))
                kv_print(stdout, w, "Noise RMS", "-");
        const cJSON *params = cJSON_GetObjectItemCaseSensitive(pr, "params");
        if (cJSON_IsObject(params) && params->child) {
                char *t = format_members(params, "");
                if (!t)
                        return -ENOMEM;
                kv_print_wrapped(w, "Parameters", t);
                free(t);
        }
        const cJSON *st = cJSON_GetObjectItemCaseSensitive(pr, "stage_ms");
        if (cJSON_IsObject(st) && st->child) {
                char *t = format_members(st, " ms");
                if (!t)
                        return -ENOMEM;
                double total = 0;
                const cJSON *it;
                cJSON_ArrayForEach(it, st)
                        if (cJSON_IsNumber(it))
                                total += it->valuedouble;
                char *line = NULL;
                if (asprintf(&line, "%s, total %.0f ms", t, total) < 0) {
                        free(t);
                        return -ENOMEM;
                }
                kv_print_wrapped(w, "Stage times", line);
                free(line);
                free(t);
        }
        return 0;
}

/* The per-frame records as a table (scene show --frames). */
static int print_frame_table(const cJSON *frames) {
        table *t = table_new("FRAME", "TIME_MS", "MOTION", "REJECTED", "REASON", NULL);
        if (!t)
                return -ENOMEM;
        table_set_precision(t, 1, 1);
        table_set_precision(t, 2, 6);
        int r = 0;
        const cJSON *fr;
        cJSON_ArrayForEach(fr, frames) {
                if (table_add_json(t, TABLE_INT, cJSON_GetObjectItemCaseSensitive(fr, "index")) < 0 ||
                    table_add_json(t, TABLE_DOUBLE, cJSON_GetObjectItemCaseSensitive(fr, "timestamp_ms")) < 0 ||
                    table_add_json(t, TABLE_DOUBLE, cJSON_GetObjectItemCaseSensitive(fr, "motion_score")) < 0 ||
                    table_add_json(t, TABLE_BOOL, cJSON_GetObjectItemCaseSensitive(fr, "rejected")) < 0 ||
                    table_add_json(t, TABLE_STRING, cJSON_GetObjectItemCaseSensitive(fr, "reason")) < 0) {
                        r = -ENOMEM;
                        goto finish;
                }
        }
        putchar('\n');
        r = table_print(t, stdout, arg_legend);
finish:
        table_free(t);
        return r;
}

static int print_scene_full(const cJSON *scene, bool with_frames) {
        const cJSON *it, *frames = NULL, *processing = NULL;
        bool unprocessed = false;
        cJSON_ArrayForEach(it, scene) {
                const char *k = it->string ? it->string : "";
                if (strcmp(k, "frames") == 0 && cJSON_IsArray(it)) {
                        /* Long: a count here, the records with --frames. */
                        int n = cJSON_GetArraySize(it);
                        frames = it;
                        printf("frames: %d per-frame record%s (%s)\n", n, n == 1 ? "" : "s",
                               with_frames ? "listed below" : "listed with --frames");
                } else if (strcmp(k, "processing") == 0 && cJSON_IsObject(it))
                        processing = it;   /* a section of its own */
                else if (strcmp(k, "processing") == 0 && cJSON_IsNull(it))
                        unprocessed = true;   /* below, once the frames are known */
                else
                        print_field(it, "");
        }
        int64_t decided = 0, rejected = 0;
        if (frames)
                count_verdicts(frames, &decided, &rejected);
        if (unprocessed && decided == 0)
                printf("processing: - (not processed)\n");
        if (processing && print_consolidation(scene, processing) < 0)
                return -ENOMEM;
        if (unprocessed && decided > 0 && print_verdicts_only(frames) < 0)
                return -ENOMEM;
        if (with_frames) {
                if (frames)
                        return print_frame_table(frames);
                fprintf(stderr, "rsdctl: rsdd sent no per-frame records for this scene\n");
        }
        return 0;
}

void print_scene(const cJSON *scene) {
        if (print_scene_full(scene, false) < 0)
                oom();
}

int print_process_table(const cJSON *result) {
        table *t = table_new("ID", "STATE", "KEPT", "REJECTED", "GT_FILL", NULL);
        if (!t)
                return -ENOMEM;
        table_set_precision(t, 4, 1);
        int r = 0;
        const cJSON *sc;
        cJSON_ArrayForEach(sc, cJSON_GetObjectItemCaseSensitive(result, "scenes")) {
                if (table_add_json(t, TABLE_INT, cJSON_GetObjectItemCaseSensitive(sc, "scene_id")) < 0 ||
                    table_add_json(t, TABLE_STRING, cJSON_GetObjectItemCaseSensitive(sc, "state")) < 0 ||
                    table_add_json(t, TABLE_INT, cJSON_GetObjectItemCaseSensitive(sc, "kept")) < 0 ||
                    table_add_json(t, TABLE_INT, cJSON_GetObjectItemCaseSensitive(sc, "rejected")) < 0 ||
                    table_add_json(t, TABLE_PERCENT, cJSON_GetObjectItemCaseSensitive(sc, "gt_fill")) < 0) {
                        r = -ENOMEM;
                        goto finish;
                }
        }
        if (table_rows(t) > 0 || arg_legend)
                r = table_print(t, stdout, arg_legend);
finish:
        table_free(t);
        return r;
}

/* Fetches scene id and prints it (JSON or fields). Returns the exit status. */
static int show_scene(rpc_client *c, int64_t id, bool with_frames) {
        rpc_msg *m = NULL;
        int r = rpc_call(c, "scene.get", id_params(id), &m);
        if (r != 0)
                return call_failed(c, r);
        r = EXIT_OK;
        if (arg_json)
                print_json(m->result);
        else if (print_scene_full(m->result, with_frames) < 0)
                r = oom();
        rpc_msg_free(m);
        return r;
}

int verb_scene_show(_unused_ int argc, char **argv) {
        int64_t id;
        int r = get_id_arg("scene show", argv[0], &id);
        if (r)
                return r;
        rpc_client *c = NULL;
        r = connect_daemon(&c, false);
        if (r == EXIT_OK)
                r = show_scene(c, id, arg_show_frames);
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
                        r = send_cancel_request(c, &p, "scene.cancel", "scene", id);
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
        r = show_scene(c, id, false);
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

/* ---- import, process: background jobs ---- */

/* Connects and, unless --no-wait, subscribes to job events (before the job exists, so
 * that none of its events can be missed) with Ctrl-C trapped to cancel it. */
int connect_for_job(rpc_client **ret) {
        rpc_client *c = NULL;
        int r = connect_daemon(&c, false);
        if (r != EXIT_OK)
                return r;
        if (!arg_no_wait) {
                static const int sigs[] = { SIGINT };
                trap_signals(c, sigs, RSD_ARRAY_SIZE(sigs));
                r = subscribe_topic(c, "job");
                if (r != EXIT_OK) {
                        rpc_client_free(c);
                        return r;
                }
        }
        *ret = c;
        return EXIT_OK;
}

bool notes_enabled(void) {
        return progress_mode_pick(arg_progress, true) != PROGRESS_OFF;
}

int verb_scene_import(_unused_ int argc, char **argv) {
        /* rsdd resolves nothing relative to its own working directory. */
        char *path = realpath(argv[0], NULL);
        if (!path) {
                char *e = str_escape(argv[0]);
                fprintf(stderr, "rsdctl: cannot import '%s': %s\n", e ? e : "", strerror(errno));
                free(e);
                return EXIT_DAEMON;
        }
        rpc_client *c = NULL;
        rpc_msg *m = NULL;
        cJSON *final = NULL;
        int r = connect_for_job(&c);
        if (r != EXIT_OK) {
                free(path);
                return r;
        }
        cJSON *params = cJSON_CreateObject();
        if (!params || !cJSON_AddStringToObject(params, "path", path) ||
            (arg_label && !cJSON_AddStringToObject(params, "label", arg_label)) ||
            (arg_format && !cJSON_AddStringToObject(params, "format", arg_format))) {
                cJSON_Delete(params);
                r = oom();
                goto finish;
        }
        int64_t job;
        r = start_job(c, "scene.import", params, &m, &job);
        if (r != EXIT_OK || job == 0)   /* failed, or --no-wait and printed */
                goto finish;
        m = rpc_msg_free(m);
        if (notes_enabled()) {
                char *e = str_escape(path);
                fprintf(stderr, "Importing %s as job %" PRId64 "%s\n", e ? e : "", job,
                        progress_mode_pick(arg_progress, true) == PROGRESS_BAR ? ". Ctrl-C cancels." : "");
                free(e);
        }
        char title[64];
        snprintf(title, sizeof(title), "import job %" PRId64, job);
        r = wait_job(c, job, title, JOB_SIGINT_CANCEL, &final);
        if (r != EXIT_OK)
                goto finish;
        if (strcmp(json_str(final, "state"), "done") != 0) {
                if (arg_json)
                        print_json(final);
                r = job_not_done(final, "import");
                goto finish;
        }
        int64_t sid = json_int(cJSON_GetObjectItemCaseSensitive(final, "result"), "scene_id", -1);
        if (sid < 0) {
                fprintf(stderr, "rsdctl: protocol error: the import job's result has no scene_id\n");
                r = EXIT_CONNECT;
                goto finish;
        }
        r = show_scene(c, sid, false);
finish:
        cJSON_Delete(final);
        rpc_msg_free(m);
        rpc_client_free(c);
        free(path);
        return r;
}

int verb_scene_process(int argc, char **argv) {
        int64_t id = -1;
        if (argc == 1 && arg_all)
                return usage_error("scene process", "give a scene ID or --all, not both");
        if (argc == 0 && !arg_all)
                return usage_error("scene process", "'scene process' needs a scene ID or --all");
        if (argc == 1) {
                int k = get_id_arg("scene process", argv[0], &id);
                if (k)
                        return k;
        }
        rpc_client *c = NULL;
        rpc_msg *m = NULL;
        cJSON *final = NULL;
        int r = connect_for_job(&c);
        if (r != EXIT_OK)
                return r;
        cJSON *params = cJSON_CreateObject();
        bool ok = params != NULL;
        if (ok && id > 0)
                ok = cJSON_AddNumberToObject(params, "id", (double)id);
        if (ok && arg_all)
                ok = cJSON_AddTrueToObject(params, "all");
        if (ok && !isnan(arg_motion_threshold))
                ok = cJSON_AddNumberToObject(params, "motion_threshold", arg_motion_threshold);
        if (ok && !isnan(arg_motion_max_fraction))
                ok = cJSON_AddNumberToObject(params, "motion_max_fraction", arg_motion_max_fraction);
        if (ok && arg_min_kept >= 0)
                ok = cJSON_AddNumberToObject(params, "min_kept", (double)arg_min_kept);
        if (ok && arg_close_diameter >= 0)
                ok = cJSON_AddNumberToObject(params, "close_diameter", (double)arg_close_diameter);
        if (ok && arg_max_frames > 0)
                ok = cJSON_AddNumberToObject(params, "max_frames", (double)arg_max_frames);
        if (!ok) {
                cJSON_Delete(params);
                r = oom();
                goto finish;
        }
        int64_t job;
        r = start_job(c, "scene.process", params, &m, &job);
        if (r != EXIT_OK || job == 0)   /* failed, or --no-wait and printed */
                goto finish;
        if (notes_enabled()) {
                const cJSON *ids = cJSON_GetObjectItemCaseSensitive(m->result, "scenes"), *x;
                char list[160] = "";
                size_t len = 0;
                int n = cJSON_GetArraySize(ids), k = 0;
                cJSON_ArrayForEach(x, ids) {
                        if (len + 24 >= sizeof(list)) {
                                snprintf(list + len, sizeof(list) - len, ", ...");
                                break;
                        }
                        len += (size_t)snprintf(list + len, sizeof(list) - len, "%s%" PRId64, k++ ? ", " : "",
                                                cJSON_IsNumber(x) ? (int64_t)x->valuedouble : -1);
                }
                const char *hint = progress_mode_pick(arg_progress, true) == PROGRESS_BAR ? ". Ctrl-C cancels." : "";
                if (n == 1)
                        fprintf(stderr, "Processing scene %s as job %" PRId64 "%s\n", list, job, hint);
                else
                        fprintf(stderr, "Processing %d scenes%s%s%s as job %" PRId64 "%s\n", n, n ? " (" : "", list,
                                n ? ")" : "", job, hint);
        }
        m = rpc_msg_free(m);
        char title[64];
        snprintf(title, sizeof(title), "process job %" PRId64, job);
        r = wait_job(c, job, title, JOB_SIGINT_CANCEL, &final);
        if (r != EXIT_OK)
                goto finish;
        if (strcmp(json_str(final, "state"), "done") != 0) {
                if (arg_json)
                        print_json(final);
                r = job_not_done(final, "processing");
                goto finish;
        }
        const cJSON *res = cJSON_GetObjectItemCaseSensitive(final, "result");
        if (!cJSON_IsArray(cJSON_GetObjectItemCaseSensitive(res, "scenes"))) {
                fprintf(stderr, "rsdctl: protocol error: the process job's result has no \"scenes\" array\n");
                r = EXIT_CONNECT;
                goto finish;
        }
        r = EXIT_OK;
        if (arg_json) {
                print_json(res);
                goto finish;
        }
        if (print_process_table(res) < 0) {
                r = oom();
                goto finish;
        }
        if (arg_legend) {
                int n = 0, rejected = 0;
                const cJSON *sc;
                cJSON_ArrayForEach(sc, cJSON_GetObjectItemCaseSensitive(res, "scenes")) {
                        const char *st = json_str(sc, "state");
                        n++;
                        rejected += st && strcmp(st, "rejected") == 0;
                }
                printf("\n%d scene%s processed", n, n == 1 ? "" : "s");
                if (rejected)
                        printf(", %d rejected (too few frames kept)", rejected);
                printf(".\n");
        }
finish:
        cJSON_Delete(final);
        rpc_msg_free(m);
        rpc_client_free(c);
        return r;
}

/* ---- render ---- */

static const char png_signature[8] = "\x89PNG\r\n\x1a\n";

int verb_scene_render(_unused_ int argc, char **argv) {
        int64_t id;
        int r = get_id_arg("scene render", argv[0], &id);
        if (r)
                return r;
        const char *out = argv[1];
        if (!*out)
                return usage_error("scene render", "OUT.png must not be empty");
        rpc_client *c = NULL;
        rpc_msg *m = NULL;
        r = connect_daemon(&c, false);
        if (r != EXIT_OK)
                return r;
        /* A Ctrl-C during the call stops before anything is written. */
        static const int sigs[] = { SIGINT, SIGTERM };
        trap_signals(c, sigs, RSD_ARRAY_SIZE(sigs));
        cJSON *params = id_params(id);
        if (!params || (arg_frame >= 0 && !cJSON_AddNumberToObject(params, "index", (double)arg_frame))) {
                cJSON_Delete(params);
                r = oom();
                goto finish;
        }
        r = rpc_call(c, "scene.render", params, &m);
        if (r != 0) {
                r = call_failed(c, r);
                goto finish;
        }
        if (got_signal)
                die_by_signal(last_signal);
        /* The PNG: the attachment named render.png, else the only PNG attachment. */
        const cJSON *atts = cJSON_GetObjectItemCaseSensitive(m->result, "attachments"), *a;
        const rsd_attachment *png = NULL;
        size_t i = 0, n_png = 0;
        cJSON_ArrayForEach(a, atts) {
                if (i >= m->n_atts)
                        break;
                const char *name = json_str(a, "name"), *enc = json_str(a, "encoding");
                if (name && strcmp(name, "render.png") == 0) {
                        png = &m->atts[i];
                        n_png = 1;
                        break;
                }
                if (enc && strcmp(enc, "png") == 0 && n_png++ == 0)
                        png = &m->atts[i];
                i++;
        }
        if (!png || n_png != 1 || png->nbytes < sizeof(png_signature) ||
            memcmp(png->data, png_signature, sizeof(png_signature)) != 0) {
                fprintf(stderr, "rsdctl: protocol error: scene.render returned no PNG attachment\n");
                r = EXIT_CONNECT;
                goto finish;
        }
        int k = rsd_write_file_atomic(out, png->data, png->nbytes);
        if (k < 0) {
                char *e = str_escape(out);
                fprintf(stderr, "rsdctl: cannot write %s: %s\n", e ? e : "", strerror(-k));
                free(e);
                r = EXIT_DAEMON;
                goto finish;
        }
        if (arg_json) {
                cJSON *o = cJSON_CreateObject();
                if (!o || !cJSON_AddStringToObject(o, "path", out) ||
                    !cJSON_AddNumberToObject(o, "bytes", (double)png->nbytes)) {
                        cJSON_Delete(o);
                        r = oom();
                        goto finish;
                }
                print_json(o);
                cJSON_Delete(o);
        } else {
                char *e = str_escape(out);
                printf("%s\n", e ? e : out);
                free(e);
        }
        r = EXIT_OK;
finish:
        rpc_msg_free(m);
        rpc_client_free(c);
        return r;
}

/* ---- export ---- */

#define EXPORT_PAGE 16

/* An attachment name is a relative path of [a-z0-9_.] components: no "..", no ".", no
 * empty component, nothing absolute. */
bool export_name_valid(const char *s) {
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

int export_write_file(const char *dir, const char *name, const void *data, size_t len) {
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

static bool has_suffix(const char *s, const char *suffix) {
        size_t n = strlen(s), k = strlen(suffix);
        return n >= k && strcmp(s + n - k, suffix) == 0;
}

static bool has_prefix(const char *s, const char *prefix) {
        return strncmp(s, prefix, strlen(prefix)) == 0;
}

/* The .npy file for an attachment named *.npy: a whole .npy file is written as it is; a
 * raw array (its dtype and shape in the attachment) gets a .npy 1.0 header in front. Sets
 * *ret (malloc'd, or NULL when the attachment is written as it is). Returns 0, -EBADMSG
 * when it is neither, or -ENOMEM. */
int export_npy_file(const cJSON *meta, const rsd_attachment *a, char **ret, size_t *ret_len) {
        static const char magic[6] = "\x93NUMPY";
        *ret = NULL;
        if (a->nbytes >= sizeof(magic) && memcmp(a->data, magic, sizeof(magic)) == 0)
                return 0;
        const char *dtype = json_str(meta, "dtype");
        const cJSON *shape = cJSON_GetObjectItemCaseSensitive(meta, "shape"), *d;
        size_t esize = rsd_dtype_size(dtype);
        if (!esize || !cJSON_IsArray(shape) || cJSON_GetArraySize(shape) < 1 || cJSON_GetArraySize(shape) > 4)
                return -EBADMSG;
        char dims[128] = "";
        size_t len = 0;
        uint64_t count = 1;
        cJSON_ArrayForEach(d, shape) {
                if (!cJSON_IsNumber(d) || d->valuedouble < 0 || d->valuedouble > 1e9 ||
                    d->valuedouble != floor(d->valuedouble))
                        return -EBADMSG;
                count *= (uint64_t)d->valuedouble;
                len += (size_t)snprintf(dims + len, sizeof(dims) - len, "%s%.0f", len ? ", " : "", d->valuedouble);
        }
        if (count * esize != a->nbytes)
                return -EBADMSG;
        char dict[256];
        int k = snprintf(dict, sizeof(dict), "{'descr': '%s', 'fortran_order': False, 'shape': (%s%s), }", dtype, dims,
                         cJSON_GetArraySize(shape) == 1 ? "," : "");
        if (k < 0 || (size_t)k >= sizeof(dict))
                return -EBADMSG;
        /* magic, version 1.0, uint16 header length, the dict padded with spaces and '\n' so
         * that the data starts at a multiple of 64. */
        size_t hlen = (size_t)k + 1, total = 10 + hlen;
        hlen += (64 - total % 64) % 64;
        char *buf = malloc(10 + hlen + a->nbytes);
        if (!buf)
                return -ENOMEM;
        memcpy(buf, magic, sizeof(magic));
        buf[6] = 1;
        buf[7] = 0;
        buf[8] = (char)(hlen & 0xff);
        buf[9] = (char)(hlen >> 8);
        memset(buf + 10, ' ', hlen);
        memcpy(buf + 10, dict, (size_t)k);
        buf[10 + hlen - 1] = '\n';
        memcpy(buf + 10 + hlen, a->data, a->nbytes);
        *ret = buf;
        *ret_len = 10 + hlen + a->nbytes;
        return 0;
}

int export_write_attachment(progress *p, const char *dir, const cJSON *meta, const rsd_attachment *a,
                            uint64_t *bytes) {
        const char *name = json_str(meta, "name");
        if (!name || !export_name_valid(name)) {
                progress_clear(p);
                char *e = str_escape(name ? name : "(none)");
                fprintf(stderr, "rsdctl: protocol error: refusing attachment name \"%s\"\n", e ? e : "");
                free(e);
                return EXIT_CONNECT;
        }
        const void *data = a->data;
        size_t len = a->nbytes;
        char *npy = NULL;
        if (has_suffix(name, ".npy")) {
                int k = export_npy_file(meta, a, &npy, &len);
                if (k == -ENOMEM)
                        return oom();
                if (k < 0) {
                        progress_clear(p);
                        char *e = str_escape(name);
                        fprintf(stderr, "rsdctl: protocol error: attachment \"%s\" is neither a .npy file nor an array "
                                        "with dtype and shape\n", e ? e : "");
                        free(e);
                        return EXIT_CONNECT;
                }
                if (npy)
                        data = npy;
        }
        int k = export_write_file(dir, name, data, len);
        free(npy);
        if (k < 0) {
                progress_clear(p);
                return EXIT_DAEMON;
        }
        *bytes += len;
        return EXIT_OK;
}

int verb_scene_export(_unused_ int argc, char **argv) {
        int64_t id;
        int r = get_id_arg("scene export", argv[0], &id);
        if (r)
                return r;
        const char *dir = argv[1];
        if (!*dir)
                return usage_error("scene export", "DIR must not be empty");
        if (arg_no_noise && arg_noise_png)
                return usage_error("scene export", "--noise-png writes noise files, which --no-noise leaves out");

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

        int64_t start = 0, total = -1, frames = 0, files = 0, gt_files = 0, noise_files = 0;
        uint64_t bytes = 0;
        bool dirs_made = false;
        for (;;) {
                cJSON *params = id_params(id);
                if (!params)
                        goto oom;
                cJSON_AddNumberToObject(params, "start", (double)start);
                cJSON_AddNumberToObject(params, "count", EXPORT_PAGE);
                /* Only when not the default, which an older rsdd understands too. */
                if (arg_no_noise)
                        cJSON_AddFalseToObject(params, "noise");
                if (arg_noise_png)
                        cJSON_AddTrueToObject(params, "noise_png");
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
                        int k = export_write_file(dir, "camera.json", s, len);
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
                        int k = export_write_attachment(&p, dir, a, &m->atts[i], &bytes);
                        if (k != EXIT_OK) {
                                r = k;
                                goto finish;
                        }
                        files++;
                        if (has_prefix(name, "dropout/") || has_prefix(name, "residual/") || has_prefix(name, "noise/"))
                                noise_files++;
                        else if (!strchr(name, '/'))
                                gt_files++;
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
                cJSON_AddNumberToObject(o, "files", (double)files);
                cJSON_AddNumberToObject(o, "bytes", (double)bytes);
                print_json(o);
                cJSON_Delete(o);
        } else {
                char b[32];
                char *e = str_escape(dir);
                char extra[160] = "";
                if (gt_files > 0 && noise_files > 0)
                        snprintf(extra, sizeof(extra), " (%" PRId64 " of the consolidation, %" PRId64 " of noise)",
                                 gt_files, noise_files);
                else if (gt_files > 0)
                        snprintf(extra, sizeof(extra), " (%" PRId64 " of the consolidation)", gt_files);
                printf("Exported %" PRId64 " frame%s of scene %" PRId64 " to %s: %" PRId64 " files%s, %" PRIu64
                       " bytes (%s).\n",
                       frames, frames == 1 ? "" : "s", id, e ? e : dir, files, extra, bytes,
                       fmt_size(bytes, b, sizeof(b)));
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
