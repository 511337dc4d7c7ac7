/* rsdctl augment run: offline augmentation. The daemon generates a finite stream (augment.open
 * with per_scene and files) whose batches are files of the export layout; rsdctl writes them
 * under DIR with DIR/manifest.json, which makes the run resumable: the same command again
 * continues after the last batch the manifest records, and since every frame is a function of
 * (generator version, seed, scene, frame number) alone, a resumed run writes what an
 * uninterrupted one would have. The files are the caller's (the service is sandboxed). */
#include <inttypes.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>

#include "client/progress.h"
#include "client/rsdctl.h"
#include "client/table.h"
#include "common/util.h"
#include "proto/errors.h"

#define MANIFEST "manifest.json"
#define MANIFEST_FORMAT "rsd-augment/1"

typedef struct run_settings {
        cJSON *generator;       /* {name, version, kind} */
        cJSON *scenes;          /* [ids] */
        int64_t per_scene, seed, width, height;
        const char *files, *gt;
} run_settings;

/* The manifest as the run stands; frames only once it is complete (they are a function of
 * the settings, and a run of 100 000 frames should not rewrite them every batch). */
static cJSON *manifest_new(const run_settings *s, int64_t total, int64_t written, bool complete) {
        cJSON *o = cJSON_CreateObject();
        cJSON_AddStringToObject(o, "format", MANIFEST_FORMAT);
        cJSON_AddItemToObject(o, "generator", cJSON_Duplicate(s->generator, true));
        cJSON_AddNumberToObject(o, "seed", (double)s->seed);
        cJSON_AddNumberToObject(o, "per_scene", (double)s->per_scene);
        cJSON_AddStringToObject(o, "files", s->files);
        cJSON_AddNumberToObject(o, "width", (double)s->width);
        cJSON_AddNumberToObject(o, "height", (double)s->height);
        cJSON_AddStringToObject(o, "gt", s->gt);
        cJSON_AddItemToObject(o, "scenes", cJSON_Duplicate(s->scenes, true));
        cJSON_AddNumberToObject(o, "total", (double)total);
        cJSON_AddNumberToObject(o, "written", (double)written);
        cJSON_AddBoolToObject(o, "complete", complete);
        if (!complete)
                return o;
        cJSON *frames = cJSON_AddArrayToObject(o, "frames");
        const char *ext = strcmp(s->files, "npy") == 0 ? "npy" : "png";
        int64_t g = 0;
        const cJSON *id;
        cJSON_ArrayForEach(id, s->scenes) {
                for (int64_t k = 0; k < s->per_scene; k++, g++) {
                        char depth[64], color[64];
                        snprintf(depth, sizeof(depth), "scene_%06.0f/depth/%06" PRId64 ".%s", id->valuedouble, k, ext);
                        snprintf(color, sizeof(color), "scene_%06.0f/color/%06" PRId64 ".png", id->valuedouble, k);
                        cJSON *f = cJSON_CreateObject();
                        cJSON_AddNumberToObject(f, "sample", (double)g);
                        cJSON_AddNumberToObject(f, "scene", id->valuedouble);
                        cJSON_AddNumberToObject(f, "frame", (double)k);
                        cJSON_AddStringToObject(f, "depth", depth);
                        cJSON_AddStringToObject(f, "color", color);
                        cJSON_AddItemToArray(frames, f);
                }
        }
        return o;
}

static int manifest_write(const char *dir, const run_settings *s, int64_t total, int64_t written, bool complete) {
        cJSON *o = manifest_new(s, total, written, complete);
        char *txt = o ? json_format_pretty(o) : NULL;
        cJSON_Delete(o);
        if (!txt)
                return -ENOMEM;
        int k = export_write_file(dir, MANIFEST, txt, strlen(txt));
        free(txt);
        return k;
}

/* DIR/manifest.json, or NULL when there is none (*ret 0) or it cannot be read (*ret an exit
 * status, after a message). */
static cJSON *manifest_read(const char *dir, int *ret) {
        char *path = NULL;
        *ret = 0;
        if (asprintf(&path, "%s/%s", dir, MANIFEST) < 0) {
                *ret = oom();
                return NULL;
        }
        FILE *f = fopen(path, "re");
        if (!f) {
                if (errno != ENOENT) {
                        fprintf(stderr, "rsdctl: cannot read %s: %s\n", path, strerror(errno));
                        *ret = EXIT_DAEMON;
                }
                free(path);
                return NULL;
        }
        char *buf = NULL;
        size_t len = 0, cap = 0;
        for (;;) {
                if (len + 4096 > cap) {
                        char *b = realloc(buf, cap = cap ? 2 * cap : 65536);
                        if (!b)
                                break;
                        buf = b;
                }
                size_t n = fread(buf + len, 1, cap - len - 1, f);
                len += n;
                if (n == 0)
                        break;
        }
        fclose(f);
        cJSON *o = NULL;
        if (buf) {
                buf[len] = 0;
                o = cJSON_Parse(buf);
        }
        free(buf);
        const char *fmt = o ? json_str(o, "format") : NULL;
        if (!fmt || strcmp(fmt, MANIFEST_FORMAT) != 0) {
                fprintf(stderr, "rsdctl: %s is not a manifest of rsdctl augment run (%s); give another --out\n", path,
                        o ? "another format" : "not JSON");
                cJSON_Delete(o);
                o = NULL;
                *ret = EXIT_DAEMON;
        }
        free(path);
        return o;
}

/* A resumed run must be the run the manifest describes: the command may repeat its
 * settings or leave them out, not change them. */
static int manifest_check(const cJSON *man, const char *dir) {
        const cJSON *gen = cJSON_GetObjectItemCaseSensitive(man, "generator");
        const char *gname = json_str(gen, "name");
        char given[160];
        snprintf(given, sizeof(given), "%s", arg_generator);
        char *at = strchr(given, '@');
        if (at)
                *at = 0;
        struct { const char *what; bool differs; } checks[] = {
                {"--generator", !gname || strcmp(gname, given) != 0 ||
                                (at && json_int(gen, "version", -1) != strtoll(at + 1, NULL, 10))},
                {"--per-scene", json_int(man, "per_scene", -1) != arg_per_scene},
                {"--seed", arg_seed >= 0 && json_int(man, "seed", -1) != arg_seed},
                {"--format", arg_files_format && (!json_str(man, "files") || strcmp(json_str(man, "files"), arg_files_format))},
                {"--width", arg_width >= 0 && json_int(man, "width", -1) != arg_width},
                {"--height", arg_height >= 0 && json_int(man, "height", -1) != arg_height},
                {"--gt", arg_gt && (!json_str(man, "gt") || strcmp(json_str(man, "gt"), arg_gt))},
        };
        for (size_t i = 0; i < RSD_ARRAY_SIZE(checks); i++)
                if (checks[i].differs) {
                        fprintf(stderr, "rsdctl: %s holds a run with another %s (see %s/%s): run the same command "
                                        "to continue it, or give another --out\n", dir, checks[i].what, dir, MANIFEST);
                        return EXIT_USAGE;
                }
        if (arg_scenes) {
                int r = 0;
                cJSON *ids = parse_id_list("augment run", "--scenes", arg_scenes, &r);
                if (!ids)
                        return r;
                bool same = cJSON_Compare(ids, cJSON_GetObjectItemCaseSensitive(man, "scenes"), true);
                cJSON_Delete(ids);
                if (!same) {
                        fprintf(stderr, "rsdctl: %s holds a run of other scenes (see %s/%s): run the same command "
                                        "to continue it, or give another --out\n", dir, dir, MANIFEST);
                        return EXIT_USAGE;
                }
        }
        return 0;
}

int verb_augment_run(_unused_ int argc, _unused_ char **argv) {
        const char *verb = "augment run";
        if (!arg_generator)
                return usage_error(verb, "--generator is required (a model name, NAME@VERSION, or naive)");
        if (arg_per_scene < 0)
                return usage_error(verb, "--per-scene is required (synthetic frames per scene)");
        if (!arg_out || !*arg_out)
                return usage_error(verb, "--out is required (the directory to write)");
        if (arg_scenes && arg_label)
                return usage_error(verb, "give --scenes or --label, not both");
        if ((arg_width >= 0) != (arg_height >= 0))
                return usage_error(verb, "give --width and --height together");
        const char *dir = arg_out;

        int r = 0;
        cJSON *man = manifest_read(dir, &r);
        if (r)
                return r;
        int64_t written = 0;
        if (man) {
                if ((r = manifest_check(man, dir)) != 0) {
                        cJSON_Delete(man);
                        return r;
                }
                written = json_int(man, "written", 0);
                if (cJSON_IsTrue(cJSON_GetObjectItemCaseSensitive(man, "complete"))) {
                        if (arg_json)
                                print_json(man);
                        else
                                printf("%s holds a complete run: %" PRId64 " frames (%s/%s)\n", dir,
                                       json_int(man, "total", 0), dir, MANIFEST);
                        cJSON_Delete(man);
                        return EXIT_OK;
                }
        }

        /* the stream: from the manifest's settings when resuming */
        cJSON *p = cJSON_CreateObject();
        if (!p) {
                cJSON_Delete(man);
                return oom();
        }
        if (man) {
                const cJSON *gen = cJSON_GetObjectItemCaseSensitive(man, "generator");
                char g[160];
                if (json_int(gen, "version", -1) > 0)
                        snprintf(g, sizeof(g), "%s@%" PRId64, json_str(gen, "name"), json_int(gen, "version", 0));
                else
                        snprintf(g, sizeof(g), "%s", json_str(gen, "name"));
                cJSON_AddStringToObject(p, "generator", g);
                cJSON_AddItemToObject(p, "scenes", cJSON_Duplicate(cJSON_GetObjectItemCaseSensitive(man, "scenes"), true));
                cJSON_AddNumberToObject(p, "seed", (double)json_int(man, "seed", 1));
                cJSON_AddStringToObject(p, "files", json_str(man, "files") ? json_str(man, "files") : "png");
                cJSON_AddNumberToObject(p, "width", (double)json_int(man, "width", 0));
                cJSON_AddNumberToObject(p, "height", (double)json_int(man, "height", 0));
                cJSON_AddStringToObject(p, "gt", json_str(man, "gt") ? json_str(man, "gt") : "proxy");
        } else {
                cJSON_AddStringToObject(p, "generator", arg_generator);
                if (arg_scenes) {
                        cJSON *ids = parse_id_list(verb, "--scenes", arg_scenes, &r);
                        if (!ids) {
                                cJSON_Delete(p);
                                return r;
                        }
                        cJSON_AddItemToObject(p, "scenes", ids);
                }
                if (arg_label)
                        cJSON_AddStringToObject(p, "label", arg_label);
                cJSON_AddNumberToObject(p, "seed", (double)(arg_seed >= 0 ? arg_seed : 1));
                cJSON_AddStringToObject(p, "files", arg_files_format ? arg_files_format : "png");
                if (arg_width >= 0) {
                        cJSON_AddNumberToObject(p, "width", (double)arg_width);
                        cJSON_AddNumberToObject(p, "height", (double)arg_height);
                }
                if (arg_gt)
                        cJSON_AddStringToObject(p, "gt", arg_gt);
        }
        cJSON_Delete(man);
        cJSON_AddNumberToObject(p, "per_scene", (double)arg_per_scene);
        cJSON_AddNumberToObject(p, "start", (double)written);
        cJSON_AddNumberToObject(p, "batch", (double)(arg_batch >= 0 ? arg_batch : 8));

        char gt_buf[8];
        snprintf(gt_buf, sizeof(gt_buf), "%s", json_str(p, "gt") ? json_str(p, "gt") : "proxy");
        rpc_client *c = NULL;
        if ((r = connect_daemon(&c, false)) != 0) {
                cJSON_Delete(p);
                return r;
        }
        rpc_msg *m = NULL;
        r = rpc_call(c, "augment.open", p, &m);
        if (r != 0) {
                r = call_failed(c, r);
                rpc_client_free(c);
                return r;
        }
        run_settings s = {
                .generator = cJSON_Duplicate(cJSON_GetObjectItemCaseSensitive(m->result, "generator"), true),
                .scenes = cJSON_Duplicate(cJSON_GetObjectItemCaseSensitive(m->result, "scenes"), true),
                .per_scene = arg_per_scene,
                .seed = json_int(m->result, "seed", 1),
                .width = json_int(m->result, "width", 0),
                .height = json_int(m->result, "height", 0),
                .files = arg_files_format ? arg_files_format : "png",
        };
        char files_buf[8];
        snprintf(files_buf, sizeof(files_buf), "%s", json_str(m->result, "files") ? json_str(m->result, "files") : "png");
        s.files = files_buf;
        s.gt = gt_buf;
        int64_t stream = json_int(m->result, "stream", -1), total = json_int(m->result, "total", -1);
        m = rpc_msg_free(m);
        if (stream < 0 || total < 0 || !s.generator || !s.scenes) {
                fprintf(stderr, "rsdctl: protocol error: unexpected augment.open result\n");
                r = EXIT_CONNECT;
                goto finish;
        }
        if (rsd_mkdir_p(dir, 0755) < 0 || manifest_write(dir, &s, total, written, false) < 0) {
                fprintf(stderr, "rsdctl: cannot write to %s\n", dir);
                r = EXIT_DAEMON;
                goto finish;
        }

        /* Ctrl-C stops between two batches: the manifest always describes whole batches. */
        static const int sigs[] = { SIGINT, SIGTERM };
        trap_signals(c, sigs, RSD_ARRAY_SIZE(sigs));
        progress pr;
        progress_init(&pr, progress_mode_pick(arg_progress, false), "augment", "frames");
        uint64_t t0 = rsd_now_usec(), bytes = 0;
        int64_t resumed_from = written;
        for (;;) {
                cJSON *np = cJSON_CreateObject();
                cJSON_AddNumberToObject(np, "stream", (double)stream);
                r = rpc_call(c, "augment.next", np, &m);
                if (r != 0) {
                        progress_clear(&pr);
                        r = call_failed(c, r);
                        fprintf(stderr, "rsdctl: %" PRId64 " of %" PRId64 " frames are in %s; run the same command "
                                        "again to continue\n", written, total, dir);
                        goto finish;
                }
                if (cJSON_IsTrue(cJSON_GetObjectItemCaseSensitive(m->result, "end")))
                        break;
                const cJSON *atts = cJSON_GetObjectItemCaseSensitive(m->result, "attachments"), *a;
                int nsamples = cJSON_GetArraySize(cJSON_GetObjectItemCaseSensitive(m->result, "samples"));
                if ((size_t)cJSON_GetArraySize(atts) != m->n_atts || nsamples <= 0) {
                        progress_clear(&pr);
                        fprintf(stderr, "rsdctl: protocol error: unexpected augment.next result\n");
                        r = EXIT_CONNECT;
                        goto finish;
                }
                size_t i = 0;
                cJSON_ArrayForEach(a, atts) {
                        if ((r = export_write_attachment(&pr, dir, a, &m->atts[i++], &bytes)) != EXIT_OK)
                                goto finish;
                }
                written += nsamples;
                m = rpc_msg_free(m);
                if (manifest_write(dir, &s, total, written, false) < 0) {
                        progress_clear(&pr);
                        r = EXIT_DAEMON;
                        goto finish;
                }
                char detail[64], b[32];
                snprintf(detail, sizeof(detail), "%s written", fmt_size(bytes, b, sizeof(b)));
                progress_update(&pr, (uint64_t)written, (uint64_t)total, detail, -1);
                if (got_signal) {
                        progress_clear(&pr);
                        fprintf(stderr, "rsdctl: interrupted; %" PRId64 " of %" PRId64 " frames are in %s; run the "
                                        "same command again to continue\n", written, total, dir);
                        rpc_client_free(c);
                        die_by_signal(last_signal);
                }
        }
        progress_clear(&pr);
        m = rpc_msg_free(m);
        if (written != total || manifest_write(dir, &s, total, written, true) < 0) {
                if (written != total)
                        fprintf(stderr, "rsdctl: protocol error: the stream ended after %" PRId64 " of %" PRId64
                                        " frames\n", written, total);
                r = EXIT_DAEMON;
                goto finish;
        }
        double secs = (double)(rsd_now_usec() - t0) / 1e6;
        const char *gname = json_str(s.generator, "name");
        int64_t gver = json_int(s.generator, "version", -1);
        if (arg_json) {
                cJSON *o = cJSON_CreateObject();
                cJSON_AddStringToObject(o, "out", dir);
                cJSON_AddItemToObject(o, "generator", cJSON_Duplicate(s.generator, true));
                cJSON_AddItemToObject(o, "scenes", cJSON_Duplicate(s.scenes, true));
                cJSON_AddNumberToObject(o, "per_scene", (double)s.per_scene);
                cJSON_AddNumberToObject(o, "seed", (double)s.seed);
                cJSON_AddStringToObject(o, "files", s.files);
                cJSON_AddNumberToObject(o, "total", (double)total);
                cJSON_AddNumberToObject(o, "resumed_from", (double)resumed_from);
                cJSON_AddNumberToObject(o, "bytes", (double)bytes);
                cJSON_AddNumberToObject(o, "seconds", secs);
                print_json(o);
                cJSON_Delete(o);
        } else {
                char b[32], v[32] = "";
                if (gver > 0)
                        snprintf(v, sizeof(v), " v%" PRId64, gver);
                printf("%" PRId64 " synthetic frames of %d scene%s (%s%s, seed %" PRId64 ", %s) in %s: %s in %.1f s%s\n",
                       total, cJSON_GetArraySize(s.scenes), cJSON_GetArraySize(s.scenes) == 1 ? "" : "s",
                       gname ? gname : "?", v, s.seed, s.files, dir, fmt_size(bytes, b, sizeof(b)), secs,
                       resumed_from ? " (resumed)" : "");
        }
        r = EXIT_OK;
finish:
        rpc_msg_free(m);
        cJSON_Delete(s.generator);
        cJSON_Delete(s.scenes);
        rpc_client_free(c);
        return r;
}
