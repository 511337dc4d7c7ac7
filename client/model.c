/* rsdctl model ...: physical noise models — create, fit, compare, diagnose, add or remove
 * effects, history and the HTML report. Fit, compare and diagnose are daemon jobs; rsdctl
 * waits for them with a progress bar (Ctrl-C cancels), as for scene process. */
#include <inttypes.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <errno.h>
#include <unistd.h>

#include "client/report.h"
#include "client/rsdctl.h"
#include "client/table.h"
#include "common/util.h"
#include "proto/errors.h"

/* ---- helpers ---- */

/* {"name"} from NAME, plus {"version"} from NAME@VERSION (a version of the model). */
static cJSON *name_params(const char *arg) {
        cJSON *p = cJSON_CreateObject();
        char name[128];
        const char *at = strrchr(arg, '@');
        snprintf(name, sizeof(name), "%.*s", at ? (int)(at - arg) : (int)strlen(arg), arg);
        if (p && !cJSON_AddStringToObject(p, "name", name)) {
                cJSON_Delete(p);
                return NULL;
        }
        if (p && at) {
                char *end;
                long v = strtol(at + 1, &end, 10);
                /* the daemon refuses a version out of range with a clear message */
                cJSON_AddNumberToObject(p, "version", *end || end == at + 1 ? -1 : (double)v);
        }
        return p;
}

/* "1,2,3" into a JSON array of ids; NULL (and a usage error printed) when malformed. */
cJSON *parse_id_list(const char *verb, const char *opt, const char *s, int *ret) {
        cJSON *a = cJSON_CreateArray();
        char *buf = strdup(s), *save = NULL;
        if (!a || !buf) {
                cJSON_Delete(a);
                free(buf);
                *ret = oom();
                return NULL;
        }
        for (char *t = strtok_r(buf, ",", &save); t; t = strtok_r(NULL, ",", &save)) {
                int64_t id;
                if (parse_id(t, &id) < 0) {
                        *ret = usage_error(verb, "invalid %s '%s' (expected scene ids like 1,2,5)", opt, s);
                        cJSON_Delete(a);
                        free(buf);
                        return NULL;
                }
                cJSON_AddItemToArray(a, cJSON_CreateNumber((double)id));
        }
        free(buf);
        if (cJSON_GetArraySize(a) == 0) {
                *ret = usage_error(verb, "%s needs at least one scene id", opt);
                cJSON_Delete(a);
                return NULL;
        }
        return a;
}

static cJSON *string_list(const char *s) {
        cJSON *a = cJSON_CreateArray();
        char *buf = strdup(s), *save = NULL;
        for (char *t = buf ? strtok_r(buf, ",", &save) : NULL; t; t = strtok_r(NULL, ",", &save)) {
                while (*t == ' ')
                        t++;
                if (*t)
                        cJSON_AddItemToArray(a, cJSON_CreateString(t));
        }
        free(buf);
        return a;
}

/* One call; prints --json or hands the result to show. */
static int simple_call(const char *method, cJSON *params, void (*show)(const cJSON *result)) {
        rpc_client *c = NULL;
        rpc_msg *m = NULL;
        int r = connect_daemon(&c, false);
        if (r != EXIT_OK) {
                cJSON_Delete(params);
                return r;
        }
        r = rpc_call(c, method, params, &m);
        if (r != 0)
                r = call_failed(c, r);
        else {
                if (arg_json)
                        print_json(m->result);
                else if (show)
                        show(m->result);
                r = EXIT_OK;
        }
        rpc_msg_free(m);
        rpc_client_free(c);
        return r;
}

static const char *effects_line(const cJSON *a, char *buf, size_t n) {
        const cJSON *e;
        size_t len = 0;
        buf[0] = 0;
        cJSON_ArrayForEach(e, a)
                if (cJSON_IsString(e) && len + strlen(e->valuestring) + 3 < n)
                        len += (size_t)snprintf(buf + len, n - len, "%s%s", len ? ", " : "", e->valuestring);
        return buf;
}

static void print_params(const cJSON *params) {
        table *t = table_new("PARAMETER", "VALUE", "95% CI", "UNIT", "DEFAULT", NULL);
        const cJSON *p;
        cJSON_ArrayForEach(p, params) {
                double v, lo, hi, def;
                char ci[64] = "-";
                table_add_string(t, json_str(p, "name"));
                if (json_num(p, "value", &v))
                        table_add_double(t, v);
                else
                        table_add_empty(t);
                if (json_num(p, "ci_lo", &lo) && json_num(p, "ci_hi", &hi))
                        snprintf(ci, sizeof(ci), "%.4g .. %.4g%s", lo, hi,
                                 cJSON_IsTrue(cJSON_GetObjectItemCaseSensitive(p, "at_bound")) ? " (at bound)" : "");
                table_add_string(t, ci);
                table_add_string(t, json_str(p, "unit"));
                if (json_num(p, "default", &def))
                        table_add_double(t, def);
                else
                        table_add_empty(t);
        }
        table_set_precision(t, 1, 5);
        table_set_precision(t, 4, 4);
        table_print(t, stdout, arg_legend);
        table_free(t);
}

static void print_scores(const cJSON *s) {
        static const struct {
                const char *key, *label, *unit;
                double scale;
        } rows[] = {
                {"score", "score (CRPS, lower is better)", "mm", 1000},
                {"logloss", "dropout log-loss", "nats/frame", 1},
                {"brier", "dropout Brier", "", 1},
                {"ece", "calibration error (ECE)", "", 1},
                {"obs_dropout", "dropout observed", "", 1},
                {"pred_dropout", "dropout predicted", "", 1},
                {"nll", "depth-noise NLL", "nats/sample", 1},
                {"z_mean", "z-score mean (target 0)", "", 1},
                {"z_std", "z-score std (target 1)", "", 1},
                {"median_abs_log_sigma_ratio", "median |ln(sigma_model/sigma_measured)|", "", 1},
        };
        if (!cJSON_IsObject(s)) {
                printf("  (no held-out scores: the fit had no validation scene)\n");
                return;
        }
        for (size_t i = 0; i < RSD_ARRAY_SIZE(rows); i++) {
                double v;
                if (json_num(s, rows[i].key, &v))
                        kv_print(stdout, 42, rows[i].label, "%.5g%s%s", v * rows[i].scale, *rows[i].unit ? " " : "",
                                 rows[i].unit);
        }
}

static void show_version(const cJSON *v) {
        char eff[512];
        kv_print(stdout, 12, "model", "%s", json_str(v, "name"));
        kv_print(stdout, 12, "version", "%" PRId64 " (%s)", json_int(v, "version", 0), json_str(v, "change"));
        kv_print(stdout, 12, "camera", "%s", json_str(v, "camera"));
        bool vae = strcmp(json_str(v, "kind") ? json_str(v, "kind") : "", "vae") == 0;
        kv_print(stdout, 12, "kind", "%s", vae ? "vae (a learned generator)" : "physical (named effects)");
        if (!vae)
                kv_print(stdout, 12, "effects", "%s", effects_line(cJSON_GetObjectItemCaseSensitive(v, "effects"),
                                                                   eff, sizeof(eff)));
        kv_print(stdout, 12, "fitted", "%s", cJSON_IsTrue(cJSON_GetObjectItemCaseSensitive(v, "fitted")) ? "yes" : "no");
        const cJSON *fit = cJSON_GetObjectItemCaseSensitive(v, "fit");
        if (cJSON_IsObject(fit)) {
                char tr[256], va[256];
                double nll;
                kv_print(stdout, 12, "trained on", "scenes %s", effects_line(cJSON_GetObjectItemCaseSensitive(fit,
                                                                                 "train_scenes"), tr, sizeof(tr)));
                kv_print(stdout, 12, "held out", "scenes %s", effects_line(cJSON_GetObjectItemCaseSensitive(fit,
                                                                               "val_scenes"), va, sizeof(va)));
                if (json_num(fit, "nll_best", &nll))
                        kv_print(stdout, 12, "train NLL", "%.5g nats per pixel-frame", nll);
                if (vae && json_num(fit, "best_val_loss", &nll))
                        kv_print(stdout, 12, "val loss", "%.6g at epoch %" PRId64 " of %" PRId64, nll,
                                 json_int(fit, "best_epoch", 0), json_int(fit, "epochs", 0));
                if (vae)
                        kv_print(stdout, 12, "parameters", "%" PRId64 " (network size %" PRId64 ")",
                                 json_int(fit, "parameters", 0),
                                 json_int(cJSON_GetObjectItemCaseSensitive(fit, "config"), "size", 0));
        }
        printf("\n");
        if (!vae)
                print_params(cJSON_GetObjectItemCaseSensitive(v, "params"));
        const cJSON *scores = cJSON_GetObjectItemCaseSensitive(v, "scores");
        if (cJSON_IsObject(scores)) {
                printf("\nHeld-out scores:\n");
                print_scores(scores);
        }
}

/* The id lists of arrays of numbers ("1, 2") are printed by effects_line only for strings. */
static const char *ids_line(const cJSON *a, char *buf, size_t n) {
        const cJSON *e;
        size_t len = 0;
        buf[0] = 0;
        cJSON_ArrayForEach(e, a)
                if (cJSON_IsNumber(e) && len + 24 < n)
                        len += (size_t)snprintf(buf + len, n - len, "%s%.0f", len ? "," : "", e->valuedouble);
        return buf;
}

/* ---- effects, create, list, show, delete ---- */

static void show_effects(const cJSON *res) {
        table *t = table_new("EFFECT", "CHANNELS", "READS", "PARAMETERS", "CAUSE", NULL);
        const cJSON *e;
        cJSON_ArrayForEach(e, cJSON_GetObjectItemCaseSensitive(res, "effects")) {
                char ch[128], rd[256], ps[256] = "";
                const cJSON *p;
                size_t len = 0;
                cJSON_ArrayForEach(p, cJSON_GetObjectItemCaseSensitive(e, "params"))
                        if (len + 40 < sizeof(ps))
                                len += (size_t)snprintf(ps + len, sizeof(ps) - len, "%s%s", len ? " " : "",
                                                        json_str(p, "name"));
                char id[96];
                snprintf(id, sizeof(id), "%s%s", json_str(e, "id"),
                         cJSON_IsTrue(cJSON_GetObjectItemCaseSensitive(e, "baseline")) ? " (baseline)" : "");
                table_add_string(t, id);
                table_add_string(t, effects_line(cJSON_GetObjectItemCaseSensitive(e, "channels"), ch, sizeof(ch)));
                table_add_string(t, effects_line(cJSON_GetObjectItemCaseSensitive(e, "features"), rd, sizeof(rd)));
                table_add_string(t, ps);
                table_add_string(t, json_str(e, "cause"));
        }
        table_print(t, stdout, arg_legend);
        table_free(t);
        char def[256];
        printf("\nDefault model: %s\n", effects_line(cJSON_GetObjectItemCaseSensitive(res, "default_effects"), def,
                                                    sizeof(def)));
}

int verb_model_effects(_unused_ int argc, _unused_ char **argv) {
        cJSON *p = cJSON_CreateObject();
        if (arg_camera)
                cJSON_AddStringToObject(p, "camera", arg_camera);
        return simple_call("model.effects", p, show_effects);
}

int verb_model_create(_unused_ int argc, char **argv) {
        cJSON *p = name_params(argv[0]);
        if (!p)
                return oom();
        if (arg_camera)
                cJSON_AddStringToObject(p, "camera", arg_camera);
        if (arg_effects)
                cJSON_AddItemToObject(p, "effects", string_list(arg_effects));
        if (arg_params) {
                cJSON *o = cJSON_AddObjectToObject(p, "params");
                char *buf = strdup(arg_params), *save = NULL;
                for (char *t = buf ? strtok_r(buf, ",", &save) : NULL; t; t = strtok_r(NULL, ",", &save)) {
                        char *eq = strchr(t, '='), *end;
                        double v = eq ? strtod(eq + 1, &end) : 0;
                        if (!eq || end == eq + 1 || *end) {
                                free(buf);
                                cJSON_Delete(p);
                                return usage_error("model create", "invalid --params '%s' (expected "
                                                   "effect.param=value,...)", arg_params);
                        }
                        *eq = 0;
                        cJSON_AddNumberToObject(o, t, v);
                }
                free(buf);
        }
        return simple_call("model.create", p, show_version);
}

static void show_list(const cJSON *res) {
        table *t = table_new("NAME", "KIND", "CAMERA", "VERSION", "FITTED", "SCORE_MM", "EFFECTS", NULL);
        const cJSON *e;
        cJSON_ArrayForEach(e, cJSON_GetObjectItemCaseSensitive(res, "models")) {
                char eff[512];
                double s;
                table_add_string(t, json_str(e, "name"));
                table_add_string(t, json_str(e, "kind"));
                table_add_string(t, json_str(e, "camera"));
                table_add_int(t, json_int(e, "version", 0));
                table_add_json(t, TABLE_INT, cJSON_GetObjectItemCaseSensitive(e, "fitted_version"));
                if (json_num(e, "score", &s))
                        table_add_double(t, s * 1000);
                else
                        table_add_empty(t);
                table_add_string(t, effects_line(cJSON_GetObjectItemCaseSensitive(e, "effects"), eff, sizeof(eff)));
        }
        table_set_precision(t, 5, 3);
        table_print(t, stdout, arg_legend);
        if (arg_legend)
                printf("\n%zu model%s. FITTED: the newest fitted version; SCORE_MM: its held-out CRPS.\n",
                       table_rows(t), table_rows(t) == 1 ? "" : "s");
        table_free(t);
}

int verb_model_list(_unused_ int argc, _unused_ char **argv) {
        return simple_call("model.list", NULL, show_list);
}

int verb_model_show(_unused_ int argc, char **argv) {
        cJSON *p = name_params(argv[0]);
        if (!p)
                return oom();
        return simple_call("model.get", p, show_version);
}

static void show_deleted(const cJSON *res) {
        printf("Deleted model %s.\n", json_str(res, "name"));
}

int verb_model_delete(_unused_ int argc, char **argv) {
        cJSON *p = name_params(argv[0]);
        return p ? simple_call("model.delete", p, show_deleted) : oom();
}

static void show_new_version(const cJSON *v) {
        char eff[512];
        printf("Model %s version %" PRId64 " (%s): %s\n", json_str(v, "name"), json_int(v, "version", 0),
               json_str(v, "change"), effects_line(cJSON_GetObjectItemCaseSensitive(v, "effects"), eff, sizeof(eff)));
        printf("Not fitted yet: rsdctl model fit %s\n", json_str(v, "name"));
}

static int change_effect(char **argv, const char *method) {
        cJSON *p = name_params(argv[0]);
        if (!p)
                return oom();
        cJSON_AddStringToObject(p, "effect", argv[1]);
        return simple_call(method, p, show_new_version);
}

int verb_model_add_effect(_unused_ int argc, char **argv) {
        return change_effect(argv, "model.add_effect");
}

int verb_model_remove_effect(_unused_ int argc, char **argv) {
        return change_effect(argv, "model.remove_effect");
}

/* ---- history ---- */

static void show_history(const cJSON *res) {
        table *t = table_new("VERSION", "CHANGE", "SCORE_MM", "LOGLOSS", "NLL", "ECE", "Z_STD", "EFFECTS", NULL);
        const cJSON *e;
        double best = INFINITY, worst = 0;
        cJSON_ArrayForEach(e, cJSON_GetObjectItemCaseSensitive(res, "versions")) {
                const cJSON *s = cJSON_GetObjectItemCaseSensitive(e, "scores");
                char eff[512];
                double x;
                table_add_int(t, json_int(e, "version", 0));
                table_add_string(t, json_str(e, "change"));
                static const char *const keys[] = {"score", "logloss", "nll", "ece", "z_std"};
                for (size_t i = 0; i < RSD_ARRAY_SIZE(keys); i++)
                        if (json_num(s, keys[i], &x))
                                table_add_double(t, i == 0 ? x * 1000 : x);
                        else
                                table_add_empty(t);
                if (json_num(s, "score", &x)) {
                        best = fmin(best, x);
                        worst = fmax(worst, x);
                }
                table_add_string(t, effects_line(cJSON_GetObjectItemCaseSensitive(e, "effects"), eff, sizeof(eff)));
        }
        for (int i = 2; i <= 6; i++)
                table_set_precision(t, (size_t)i, 4);
        table_print(t, stdout, arg_legend);
        table_free(t);
        if (!(worst > 0))
                return;
        /* the chart: one bar per fitted version, the error falling */
        printf("\nHeld-out score (CRPS, mm; shorter is better):\n");
        cJSON_ArrayForEach(e, cJSON_GetObjectItemCaseSensitive(res, "versions")) {
                double x;
                if (!json_num(cJSON_GetObjectItemCaseSensitive(e, "scores"), "score", &x))
                        continue;
                int w = (int)lround(50.0 * x / worst);
                char bar[64];
                memset(bar, '#', (size_t)w);
                bar[w] = 0;
                printf("  v%-3" PRId64 " %-50s %8.3f%s\n", json_int(e, "version", 0), bar, x * 1000,
                       x == best ? "  <- best" : "");
        }
}

int verb_model_history(_unused_ int argc, char **argv) {
        cJSON *p = name_params(argv[0]);
        return p ? simple_call("model.history", p, show_history) : oom();
}

/* ---- jobs: fit, compare, diagnose ---- */

static int run_model_job(const char *verb, const char *method, const char *what, const char *name, cJSON *p,
                         void (*show)(const cJSON *result)) {
        rpc_client *c = NULL;
        rpc_msg *m = NULL;
        cJSON *final = NULL;
        int r = connect_for_job(&c);
        if (r != EXIT_OK) {
                cJSON_Delete(p);
                return r;
        }
        int64_t job;
        r = start_job(c, method, p, &m, &job);
        if (r != EXIT_OK || job == 0)
                goto finish;
        if (notes_enabled())
                fprintf(stderr, "%s model %s as job %" PRId64 "%s\n", what, name, job,
                        progress_mode_pick(arg_progress, true) == PROGRESS_BAR ? ". Ctrl-C cancels." : "");
        m = rpc_msg_free(m);
        char title[64];
        snprintf(title, sizeof(title), "%s job %" PRId64, verb, job);
        r = wait_job(c, job, title, JOB_SIGINT_CANCEL, &final);
        if (r != EXIT_OK)
                goto finish;
        if (strcmp(json_str(final, "state"), "done") != 0) {
                if (arg_json)
                        print_json(final);
                r = job_not_done(final, verb);
                goto finish;
        }
        const cJSON *res = cJSON_GetObjectItemCaseSensitive(final, "result");
        if (arg_json)
                print_json(res);
        else
                show(res);
        r = EXIT_OK;
finish:
        cJSON_Delete(final);
        rpc_msg_free(m);
        rpc_client_free(c);
        return r;
}

/* Options common to the jobs: --version, --scenes/--label, --samples, --max-pixels. */
static cJSON *job_params(const char *verb, const char *name, bool scenes, int *ret) {
        cJSON *p = name_params(name);
        if (!p) {
                *ret = oom();
                return NULL;
        }
        if (arg_samples > 0)
                cJSON_AddNumberToObject(p, "samples", (double)arg_samples);
        if (arg_max_pixels > 0)
                cJSON_AddNumberToObject(p, "max_pixels", (double)arg_max_pixels);
        if (scenes && arg_scenes && arg_label) {
                cJSON_Delete(p);
                *ret = usage_error(verb, "give --scenes or --label, not both");
                return NULL;
        }
        if (scenes && arg_label)
                cJSON_AddStringToObject(p, "label", arg_label);
        if (scenes && arg_scenes) {
                cJSON *a = parse_id_list(verb, "--scenes", arg_scenes, ret);
                if (!a) {
                        cJSON_Delete(p);
                        return NULL;
                }
                cJSON_AddItemToObject(p, "scenes", a);
        }
        return p;
}

static void show_fit(const cJSON *res) {
        const cJSON *fit = cJSON_GetObjectItemCaseSensitive(res, "fit");
        char tr[256], va[256];
        double nll0, nll1, secs, pf = 0;
        printf("Model %s version %" PRId64 " (fitted from version %" PRId64 ")\n", json_str(res, "model"),
               json_int(res, "version", 0), json_int(res, "from_version", 0));
        kv_print(stdout, 12, "trained on", "scenes %s (%" PRId64 " pixels, %.3g pixel-frames)",
                 ids_line(cJSON_GetObjectItemCaseSensitive(fit, "train_scenes"), tr, sizeof(tr)),
                 json_int(fit, "pixels", 0), json_num(fit, "pixel_frames", &pf) ? pf : 0.0);
        kv_print(stdout, 12, "held out", "scenes %s", ids_line(cJSON_GetObjectItemCaseSensitive(fit, "val_scenes"), va,
                                                                sizeof(va)));
        if (json_num(fit, "nll_start", &nll0) && json_num(fit, "nll_best", &nll1))
                kv_print(stdout, 12, "train NLL", "%.5g -> %.5g nats per pixel-frame%s", nll0, nll1,
                         cJSON_IsTrue(cJSON_GetObjectItemCaseSensitive(fit, "converged")) ? "" : " (not converged)");
        if (json_num(fit, "seconds", &secs))
                kv_print(stdout, 12, "took", "%.1f s", secs);
        printf("\n");
        print_params(cJSON_GetObjectItemCaseSensitive(res, "params"));
        printf("\nHeld-out scores:\n");
        print_scores(cJSON_GetObjectItemCaseSensitive(res, "scores"));
}

int verb_model_fit(_unused_ int argc, char **argv) {
        int r = EXIT_OK;
        cJSON *p = job_params("model fit", argv[0], true, &r);
        if (!p)
                return r;
        if (arg_gt)
                cJSON_AddStringToObject(p, "gt", arg_gt);
        if (arg_val_scenes) {
                cJSON *a = parse_id_list("model fit", "--val-scenes", arg_val_scenes, &r);
                if (!a) {
                        cJSON_Delete(p);
                        return r;
                }
                cJSON_AddItemToObject(p, "val_scenes", a);
        }
        return run_model_job("model fit", "model.fit", "Fitting", argv[0], p, show_fit);
}

/* ---- export ---- */

/* The weights of a VAE into a safetensors file (loads in PyTorch: load_state_dict of
 * scripts/torch/rsd_vae.py's module), fetched in chunks, written to OUT.tmp and renamed. */
int verb_model_export(_unused_ int argc, char **argv) {
        const char *out = argv[1];
        rpc_client *c = NULL;
        int r = connect_daemon(&c, false);
        if (r != EXIT_OK)
                return r;
        char *tmp = NULL;
        FILE *f = NULL;
        uint64_t offset = 0, total = 0;
        cJSON *info = NULL;
        if (asprintf(&tmp, "%s.tmp", out) < 0 || !(f = fopen(tmp, "wb"))) {
                char *e = str_escape(out);
                fprintf(stderr, "rsdctl: cannot write %s: %s\n", e ? e : "", strerror(errno));
                free(e);
                free(tmp);
                rpc_client_free(c);
                return EXIT_DAEMON;
        }
        for (;;) {
                cJSON *p = name_params(argv[0]);
                rpc_msg *m = NULL;
                if (!p) {
                        r = oom();
                        break;
                }
                cJSON_AddNumberToObject(p, "offset", (double)offset);
                r = rpc_call(c, "model.weights", p, &m);
                if (r != 0) {
                        r = call_failed(c, r);
                        break;
                }
                total = (uint64_t)json_int(m->result, "total_bytes", 0);
                uint64_t n = (uint64_t)json_int(m->result, "bytes", 0);
                if (!info)
                        info = cJSON_Duplicate(m->result, 1);
                if (n > 0 && (m->n_atts != 1 || m->atts[0].nbytes != n)) {
                        fprintf(stderr, "rsdctl: protocol error: model.weights sent no chunk of %" PRIu64 " bytes\n", n);
                        rpc_msg_free(m);
                        r = EXIT_CONNECT;
                        break;
                }
                if (n > 0 && fwrite(m->atts[0].data, 1, n, f) != n) {
                        fprintf(stderr, "rsdctl: cannot write %s: %s\n", tmp, strerror(errno));
                        rpc_msg_free(m);
                        r = EXIT_DAEMON;
                        break;
                }
                rpc_msg_free(m);
                offset += n;
                if (n == 0 || offset >= total) {
                        r = EXIT_OK;
                        break;
                }
        }
        if (fflush(f) != 0 || fsync(fileno(f)) != 0) {
                if (r == EXIT_OK) {
                        fprintf(stderr, "rsdctl: cannot write %s: %s\n", tmp, strerror(errno));
                        r = EXIT_DAEMON;
                }
        }
        fclose(f);
        if (r == EXIT_OK && offset != total) {
                fprintf(stderr, "rsdctl: the weights ended after %" PRIu64 " of %" PRIu64 " bytes\n", offset, total);
                r = EXIT_CONNECT;
        }
        if (r == EXIT_OK && rename(tmp, out) < 0) {
                fprintf(stderr, "rsdctl: cannot rename %s: %s\n", tmp, strerror(errno));
                r = EXIT_DAEMON;
        }
        if (r != EXIT_OK)
                unlink(tmp);
        else if (arg_json) {
                cJSON_DeleteItemFromObject(info, "offset");
                cJSON_DeleteItemFromObject(info, "bytes");
                cJSON_AddStringToObject(info, "path", out);
                print_json(info);
        } else {
                printf("Wrote %s: %s version %" PRId64 ", %" PRIu64 " bytes of safetensors (load_state_dict of "
                       "scripts/torch/rsd_vae.py's RsdVAE).\n", out, json_str(info, "name"), json_int(info, "version", 0),
                       total);
        }
        cJSON_Delete(info);
        free(tmp);
        rpc_client_free(c);
        return r;
}

/* ---- train start ---- */

static void show_train(const cJSON *res) {
        const cJSON *fit = cJSON_GetObjectItemCaseSensitive(res, "fit");
        char tr[256], va[256];
        double v = 0, secs = 0;
        printf("Model %s (kind vae, %s) version %" PRId64 "\n", json_str(res, "model"), json_str(res, "camera"),
               json_int(res, "version", 0));
        kv_print(stdout, 12, "trained on", "scenes %s (%" PRId64 " frames)",
                 ids_line(cJSON_GetObjectItemCaseSensitive(fit, "train_scenes"), tr, sizeof(tr)),
                 json_int(fit, "train_frames", 0));
        kv_print(stdout, 12, "held out", "scenes %s (%" PRId64 " frames)",
                 ids_line(cJSON_GetObjectItemCaseSensitive(fit, "val_scenes"), va, sizeof(va)),
                 json_int(fit, "val_frames", 0));
        const char *stopped = json_str(fit, "stopped");
        kv_print(stdout, 12, "epochs", "%" PRId64 " (%s), best %" PRId64, json_int(fit, "epochs", 0),
                 stopped && strcmp(stopped, "early_stop") == 0 ? "stopped early" : "the maximum",
                 json_int(fit, "best_epoch", 0));
        if (json_num(fit, "best_val_loss", &v))
                kv_print(stdout, 12, "val loss", "%.6g (lambda*MSE(residual) + MSE(dropout) + beta*KL/2S^2)", v);
        if (json_int(fit, "resumed_from_epoch", -1) >= 0)
                kv_print(stdout, 12, "resumed", "from the checkpoint of epoch %" PRId64,
                         json_int(fit, "resumed_from_epoch", 0));
        kv_print(stdout, 12, "parameters", "%" PRId64, json_int(fit, "parameters", 0));
        if (json_num(fit, "seconds", &secs))
                kv_print(stdout, 12, "took", "%.1f s", secs);
        printf("\nHeld-out scores:\n");
        print_scores(cJSON_GetObjectItemCaseSensitive(res, "scores"));
}

int verb_train_start(_unused_ int argc, _unused_ char **argv) {
        int r = EXIT_OK;
        if (!arg_kind)
                return usage_error("train start", "--kind is required (vae)");
        if (strcmp(arg_kind, "vae") != 0)
                return usage_error("train start", "invalid --kind '%s' (expected vae; physical models are fitted: "
                                   "model fit)", arg_kind);
        if (arg_scenes && arg_label)
                return usage_error("train start", "give --scenes or --label, not both");
        cJSON *p = cJSON_CreateObject();
        if (!p)
                return oom();
        cJSON_AddStringToObject(p, "kind", arg_kind);
        if (arg_name)
                cJSON_AddStringToObject(p, "name", arg_name);
        if (arg_label)
                cJSON_AddStringToObject(p, "label", arg_label);
        if (arg_gt)
                cJSON_AddStringToObject(p, "gt", arg_gt);
        const struct { const char *key; int64_t v; } nums[] = {
                {"size", arg_size}, {"epochs", arg_epochs}, {"patience", arg_patience}, {"batch", arg_batch},
                {"seed", arg_seed}, {"samples", arg_samples},
        };
        for (size_t i = 0; i < RSD_ARRAY_SIZE(nums); i++)
                if (nums[i].v >= 0)
                        cJSON_AddNumberToObject(p, nums[i].key, (double)nums[i].v);
        const char *lists[][2] = {{"scenes", arg_scenes}, {"val_scenes", arg_val_scenes}};
        for (size_t i = 0; i < RSD_ARRAY_SIZE(lists); i++) {
                if (!lists[i][1])
                        continue;
                cJSON *a = parse_id_list("train start", i ? "--val-scenes" : "--scenes", lists[i][1], &r);
                if (!a) {
                        cJSON_Delete(p);
                        return r;
                }
                cJSON_AddItemToObject(p, lists[i][0], a);
        }
        if (arg_config) {
                cJSON *cfg = cJSON_Parse(arg_config);
                if (!cJSON_IsObject(cfg)) {
                        cJSON_Delete(cfg);
                        cJSON_Delete(p);
                        return usage_error("train start", "invalid --config (expected a JSON object, e.g. "
                                           "'{\"z_dim\":32}')");
                }
                cJSON_AddItemToObject(p, "config", cfg);
        }
        return run_model_job("train", "train.start", "Training", arg_name ? arg_name : "(vae-JOB)", p, show_train);
}

/* A bin's range for people; open end bins have no lower or upper edge. */
static void fmt_bin(double lo, double hi, const char *unit, char *buf, size_t n) {
        if (!isfinite(lo) && isfinite(hi))
                snprintf(buf, n, "< %.3g %s", hi, unit);
        else if (isfinite(lo) && !isfinite(hi))
                snprintf(buf, n, ">= %.3g %s", lo, unit);
        else if (lo == hi)
                snprintf(buf, n, "%.3g %s", lo, unit);
        else
                snprintf(buf, n, "%.3g..%.3g %s", lo, hi, unit);
}

/* The bins with the largest share of the loss, over every feature's table. */
static void print_worst_bins(const cJSON *tables, int max) {
        typedef struct { const cJSON *table, *bin; double share; } worst;
        worst w[16] = {{0}};
        int n = 0;
        const cJSON *t, *b;
        if (max > 16)
                max = 16;
        cJSON_ArrayForEach(t, tables) {
                const char *f = json_str(t, "feature");
                /* position-only features repeat what the physical ones say */
                if (f && (!strcmp(f, "column") || !strcmp(f, "row") || !strcmp(f, "gt_class")))
                        continue;
                const cJSON *bins = cJSON_GetObjectItemCaseSensitive(t, "bins");
                double tot = 0, y;
                cJSON_ArrayForEach(b, bins)
                        if (json_num(b, "frames", &y))
                                tot += y;
                if (!(tot > 0))
                        continue;
                cJSON_ArrayForEach(b, bins) {
                        double s, fr;
                        if (!json_num(b, "share", &s) || !json_num(b, "frames", &fr))
                                continue;
                        double excess = s - fr / tot;      /* loss share beyond the bin's share of frames */
                        if (n == max && excess <= w[max - 1].share)
                                continue;                  /* not among the max worst so far */
                        int i = n < max ? n++ : max - 1;
                        w[i] = (worst){t, b, excess};
                        for (; i > 0 && w[i].share > w[i - 1].share; i--) {
                                worst tmp = w[i];
                                w[i] = w[i - 1];
                                w[i - 1] = tmp;
                        }
                }
        }
        table *tb = table_new("FEATURE", "BIN", "FRAMES", "DROP_OBS", "DROP_PRED", "SIGMA_OBS_MM", "SIGMA_PRED_MM",
                              "LOSS_SHARE", "EXCESS", NULL);
        for (int i = 0; i < n; i++) {
                char bin[64], unit[16];
                double lo = NAN, hi = NAN, x;
                json_num(w[i].bin, "lo", &lo);
                json_num(w[i].bin, "hi", &hi);
                snprintf(unit, sizeof(unit), "%s", json_str(w[i].table, "unit") ? json_str(w[i].table, "unit") : "");
                fmt_bin(lo, hi, strcmp(unit, "1") ? unit : "", bin, sizeof(bin));
                table_add_string(tb, json_str(w[i].table, "feature"));
                table_add_string(tb, bin);
                table_add_json(tb, TABLE_INT, cJSON_GetObjectItemCaseSensitive(w[i].bin, "frames"));
                table_add_json(tb, TABLE_PERCENT, cJSON_GetObjectItemCaseSensitive(w[i].bin, "obs_dropout"));
                table_add_json(tb, TABLE_PERCENT, cJSON_GetObjectItemCaseSensitive(w[i].bin, "pred_dropout"));
                if (json_num(w[i].bin, "obs_sigma_m", &x))
                        table_add_double(tb, x * 1000);
                else
                        table_add_empty(tb);
                if (json_num(w[i].bin, "pred_sigma_m", &x))
                        table_add_double(tb, x * 1000);
                else
                        table_add_empty(tb);
                table_add_json(tb, TABLE_PERCENT, cJSON_GetObjectItemCaseSensitive(w[i].bin, "share"));
                table_add_percent(tb, w[i].share);
        }
        table_print(tb, stdout, arg_legend);
        table_free(tb);
}

static void show_compare(const cJSON *res) {
        char sc[256];
        printf("Model %s version %" PRId64 " on scenes %s:\n", json_str(res, "model"), json_int(res, "version", 0),
               ids_line(cJSON_GetObjectItemCaseSensitive(res, "scenes"), sc, sizeof(sc)));
        print_scores(cJSON_GetObjectItemCaseSensitive(res, "scores"));
        const cJSON *tables = cJSON_GetObjectItemCaseSensitive(res, "tables");
        if (cJSON_GetArraySize(tables) > 0) {
                printf("\nWhere the loss concentrates (bins whose share of the loss most exceeds their share of "
                       "frames):\n");
                print_worst_bins(tables, 10);
        }
        printf("\nStratified tables, calibration and error maps: rsdctl --json model compare, or rsdctl model "
               "report %s OUT.html\n", json_str(res, "model"));
}

/* The job result has no tables (they are large): fetch the stored comparison for them. */
static const char *compare_model_name;

static void show_compare_full(const cJSON *res) {
        rpc_client *c = NULL;
        rpc_msg *m = NULL;
        cJSON *p = name_params(compare_model_name);
        if (p)
                cJSON_AddNumberToObject(p, "version", (double)json_int(res, "version", 0));
        if (p)
                cJSON_AddStringToObject(p, "kind", "comparison");
        if (p && connect_daemon(&c, false) == EXIT_OK && rpc_call(c, "model.result", p, &m) == 0) {
                show_compare(cJSON_GetObjectItemCaseSensitive(m->result, "result"));
        } else {
                if (c == NULL)
                        cJSON_Delete(p);
                show_compare(res);
        }
        rpc_msg_free(m);
        rpc_client_free(c);
}

int verb_model_compare(_unused_ int argc, char **argv) {
        int r = EXIT_OK;
        cJSON *p = job_params("model compare", argv[0], true, &r);
        if (!p)
                return r;
        compare_model_name = argv[0];
        return run_model_job("model compare", "model.compare", "Comparing", argv[0], p,
                             arg_json ? show_compare : show_compare_full);
}

static void show_diagnose(const cJSON *res) {
        const char *verdict = json_str(res, "verdict");
        double base;
        printf("Diagnosis of model %s version %" PRId64, json_str(res, "model"), json_int(res, "version", 0));
        if (json_num(res, "base_nll", &base))
                printf(" (%s: %.5g)", json_str(res, "metric") ? json_str(res, "metric") : "held-out NLL", base);
        printf("\nGAIN: how much lower the held-out NLL is with the effect added and fitted.\n\n");
        table *t = table_new("RANK", "EFFECT", "GAIN", "+-SE", "LOWER_95", "SIGNIFICANT", "EVIDENCE", NULL);
        const cJSON *e;
        cJSON_ArrayForEach(e, cJSON_GetObjectItemCaseSensitive(res, "candidates")) {
                table_add_int(t, json_int(e, "rank", 0));
                table_add_string(t, json_str(e, "effect"));
                table_add_json(t, TABLE_DOUBLE, cJSON_GetObjectItemCaseSensitive(e, "gain"));
                table_add_json(t, TABLE_DOUBLE, cJSON_GetObjectItemCaseSensitive(e, "gain_se"));
                table_add_json(t, TABLE_DOUBLE, cJSON_GetObjectItemCaseSensitive(e, "gain_lo"));
                table_add_bool(t, cJSON_IsTrue(cJSON_GetObjectItemCaseSensitive(e, "significant")));
                const cJSON *ev = cJSON_GetObjectItemCaseSensitive(e, "evidence");
                table_add_string(t, json_str(ev, "feature"));
        }
        for (int i = 2; i <= 4; i++)
                table_set_precision(t, (size_t)i, 5);
        table_print(t, stdout, arg_legend);
        table_free(t);
        printf("\n");
        if (verdict) {
                const cJSON *first = cJSON_GetArrayItem(cJSON_GetObjectItemCaseSensitive(res, "candidates"), 0);
                printf("Verdict: %s is missing. %s\n", verdict, json_str(first, "cause") ? json_str(first, "cause") : "");
                printf("Add it and refit: rsdctl model add-effect %s %s && rsdctl model fit %s\n",
                       json_str(res, "model"), verdict, json_str(res, "model"));
        } else
                printf("Verdict: none. No candidate effect improves the held-out score beyond its uncertainty.\n");
        if (json_str(res, "significance"))
                printf("(%s)\n", json_str(res, "significance"));
        const cJSON *un = cJSON_GetObjectItemCaseSensitive(res, "unexplained");
        if (cJSON_GetArraySize(un) > 0) {
                printf("\nResidual structure no candidate explains (by feature, most concentrated first):\n");
                table *u = table_new("FEATURE", "CONCENTRATION", "WORST_BIN", "ITS_SHARE", NULL);
                int shown = 0;
                cJSON_ArrayForEach(e, un) {
                        if (shown++ == 6)
                                break;
                        const cJSON *bins = cJSON_GetObjectItemCaseSensitive(e, "bins"), *b, *wb = NULL;
                        double best = -1, x;
                        cJSON_ArrayForEach(b, bins)
                                if (json_num(b, "excess_share", &x) && x > best) {
                                        best = x;
                                        wb = b;
                                }
                        char bin[64] = "-";
                        double lo, hi;
                        if (wb) {
                                lo = hi = NAN;
                                json_num(wb, "lo", &lo);
                                json_num(wb, "hi", &hi);
                                const char *unit = json_str(e, "unit");
                                fmt_bin(lo, hi, unit && strcmp(unit, "1") ? unit : "", bin, sizeof(bin));
                        }
                        table_add_string(u, json_str(e, "feature"));
                        table_add_json(u, TABLE_DOUBLE, cJSON_GetObjectItemCaseSensitive(e, "concentration"));
                        table_add_string(u, bin);
                        if (wb)
                                table_add_percent(u, best);
                        else
                                table_add_empty(u);
                }
                table_set_precision(u, 1, 3);
                table_print(u, stdout, arg_legend);
                table_free(u);
        }
}

int verb_model_diagnose(_unused_ int argc, char **argv) {
        int r = EXIT_OK;
        cJSON *p = job_params("model diagnose", argv[0], false, &r);
        if (!p)
                return r;
        if (arg_candidates)
                cJSON_AddItemToObject(p, "candidates", string_list(arg_candidates));
        return run_model_job("model diagnose", "model.diagnose", "Diagnosing", argv[0], p, show_diagnose);
}

/* ---- report ---- */

/* model.result for kind; NULL when there is none (not an error: the page says so). */
static cJSON *fetch_result(rpc_client *c, const char *name, const char *kind, bool maps, rpc_msg **keep, int *ret) {
        cJSON *p = name_params(name);
        rpc_msg *m = NULL;
        if (!p) {
                *ret = oom();
                return NULL;
        }
        cJSON_AddStringToObject(p, "kind", kind);
        if (maps)
                cJSON_AddTrueToObject(p, "maps");
        int r = rpc_call(c, "model.result", p, &m);
        if (r == RPC_ERR_DAEMON && c->err_code == RSD_RPC_NOT_FOUND)
                return NULL;
        if (r != 0) {
                *ret = call_failed(c, r);
                return NULL;
        }
        cJSON *res = cJSON_Duplicate(cJSON_GetObjectItemCaseSensitive(m->result, "result"), 1);
        if (keep)
                *keep = m;
        else
                rpc_msg_free(m);
        return res;
}

int verb_model_report(_unused_ int argc, char **argv) {
        const char *name = argv[0], *out = argv[1];
        rpc_client *c = NULL;
        rpc_msg *mv = NULL, *mh = NULL, *mmaps = NULL;
        cJSON *doc = NULL;
        rsd_report_image *imgs = NULL;
        int r = connect_daemon(&c, false);
        if (r != EXIT_OK)
                return r;
        r = rpc_call(c, "model.get", name_params(name), &mv);
        if (r == 0)
                r = rpc_call(c, "model.history", name_params(name), &mh);
        if (r != 0) {
                r = call_failed(c, r);
                goto finish;
        }
        r = EXIT_OK;
        doc = cJSON_CreateObject();
        cJSON_AddItemToObject(doc, "model", cJSON_Duplicate(mv->result, 1));
        cJSON_AddItemToObject(doc, "history", cJSON_Duplicate(mh->result, 1));
        cJSON *cmp = fetch_result(c, name, "comparison", true, &mmaps, &r);
        if (r != EXIT_OK)
                goto finish;
        cJSON *dia = fetch_result(c, name, "diagnosis", false, NULL, &r);
        if (r != EXIT_OK) {
                cJSON_Delete(cmp);
                goto finish;
        }
        cJSON_AddItemToObject(doc, "comparison", cmp ? cmp : cJSON_CreateNull());
        cJSON_AddItemToObject(doc, "diagnosis", dia ? dia : cJSON_CreateNull());
        char now[40];
        rsd_format_iso8601(rsd_wall_time(), now, sizeof(now));
        cJSON_AddStringToObject(doc, "generated", now);
        size_t n_imgs = mmaps ? mmaps->n_atts : 0;
        imgs = calloc(n_imgs ? n_imgs : 1, sizeof(*imgs));
        if (!imgs) {
                r = oom();
                goto finish;
        }
        for (size_t i = 0; i < n_imgs; i++)
                imgs[i] = (rsd_report_image){(const uint8_t *)mmaps->atts[i].data, mmaps->atts[i].nbytes};
        /* written next to the target and renamed, so a reader never sees half a page */
        char tmp[4096];
        snprintf(tmp, sizeof(tmp), "%s.tmp%d", out, (int)getpid());
        FILE *f = fopen(tmp, "w");
        if (!f) {
                char *e = str_escape(out);
                fprintf(stderr, "rsdctl: cannot write '%s': %s\n", e ? e : "", strerror(errno));
                free(e);
                r = EXIT_DAEMON;
                goto finish;
        }
        int k = rsd_report_write_html(f, doc, imgs, n_imgs);
        if (fclose(f) != 0 && k == 0)
                k = -errno;
        if (k == 0 && rename(tmp, out) < 0)
                k = -errno;
        if (k < 0) {
                unlink(tmp);
                fprintf(stderr, "rsdctl: cannot write the report: %s\n", strerror(-k));
                r = EXIT_DAEMON;
                goto finish;
        }
        if (arg_json) {
                cJSON *o = cJSON_CreateObject();
                cJSON_AddStringToObject(o, "report", out);
                cJSON_AddBoolToObject(o, "comparison", cmp != NULL);
                cJSON_AddBoolToObject(o, "diagnosis", dia != NULL);
                cJSON_AddNumberToObject(o, "maps", (double)n_imgs);
                print_json(o);
                cJSON_Delete(o);
        } else
                printf("%s\n", out);
        if (!cmp && notes_enabled())
                fprintf(stderr, "rsdctl: note: no comparison yet (rsdctl model fit or compare %s)\n", name);
        if (!dia && notes_enabled())
                fprintf(stderr, "rsdctl: note: no diagnosis yet (rsdctl model diagnose %s)\n", name);
finish:
        free(imgs);
        cJSON_Delete(doc);
        rpc_msg_free(mv);
        rpc_msg_free(mh);
        rpc_msg_free(mmaps);
        rpc_client_free(c);
        return r;
}
