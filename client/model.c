/* rsdctl model ...: physical noise models — create, fit, compare, diagnose, add or remove
 * effects, history and the HTML report. Fit, compare and diagnose are daemon jobs; rsdctl
 * waits for them with a progress bar (Ctrl-C cancels), as for scene process. */
#include <inttypes.h>
#include <math.h>
#include <stdarg.h>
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

static const char *ids_line(const cJSON *a, char *buf, size_t n);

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

/* The held-out score: the model's excess negative log-likelihood over what the measurements
 * allow, nats per pixel-frame (PROTOCOL.md, model.compare), printed with 4 significant digits. */
#define SCORE_UNIT "nats per pixel-frame"

static const char *fmt_score(const cJSON *s, const char *key, char *buf, size_t n) {
        double v;
        return fmt_sig(json_num(s, key, &v) ? v : NAN, 4, buf, n);
}

static void print_scores(const cJSON *s) {
        static const struct {
                const char *key, *label, *unit;
                double scale;
        } rows[] = {
                {"crps_m", "CRPS (sampled frames)", "mm", 1000},
                {"crps_dropout_frames_m", "  over dropout frames", "mm", 1000},
                {"crps_valid_frames_m", "  over valid frames", "mm", 1000},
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
        static const struct {
                const char *key, *label;
        } parts[] = {
                {"score_dropout", "  dropout part"},
                {"score_noise", "  depth-noise part"},
                {"score_static", "static offset (not in the score)"},
        };
        if (!cJSON_IsObject(s)) {
                printf("  (no held-out scores: the fit had no validation scene)\n");
                return;
        }
        char b[64];
        double v;
        if (json_num(s, "score", &v))
                kv_print(stdout, 42, "score (excess NLL, lower is better)", "%s " SCORE_UNIT,
                         fmt_sig(v, 4, b, sizeof(b)));
        for (size_t i = 0; i < RSD_ARRAY_SIZE(parts); i++)
                if (json_num(s, parts[i].key, &v))
                        kv_print(stdout, 42, parts[i].label, "%s " SCORE_UNIT, fmt_sig(v, 4, b, sizeof(b)));
        for (size_t i = 0; i < RSD_ARRAY_SIZE(rows); i++) {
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
                kv_print(stdout, 12, "trained on", "scenes %s", ids_line(cJSON_GetObjectItemCaseSensitive(fit,
                                                                             "train_scenes"), tr, sizeof(tr)));
                kv_print(stdout, 12, "held out", "scenes %s", ids_line(cJSON_GetObjectItemCaseSensitive(fit,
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
        table *t = table_new("NAME", "KIND", "CAMERA", "VERSION", "FITTED", "SCORE", "EFFECTS", NULL);
        const cJSON *e;
        cJSON_ArrayForEach(e, cJSON_GetObjectItemCaseSensitive(res, "models")) {
                char eff[512];
                table_add_string(t, json_str(e, "name"));
                table_add_string(t, json_str(e, "kind"));
                table_add_string(t, json_str(e, "camera"));
                table_add_int(t, json_int(e, "version", 0));
                table_add_json(t, TABLE_INT, cJSON_GetObjectItemCaseSensitive(e, "fitted_version"));
                table_add_json(t, TABLE_DOUBLE, cJSON_GetObjectItemCaseSensitive(e, "score"));
                table_add_string(t, effects_line(cJSON_GetObjectItemCaseSensitive(e, "effects"), eff, sizeof(eff)));
        }
        table_set_significant(t, 5, 4);
        table_print(t, stdout, arg_legend);
        if (arg_legend)
                printf("\n%zu model%s. FITTED: the newest fitted version; SCORE: its held-out score (excess NLL, "
                       SCORE_UNIT ", lower is better).\n", table_rows(t), table_rows(t) == 1 ? "" : "s");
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
        table *t = table_new("VERSION", "CHANGE", "SCORE", "DROPOUT", "NOISE", "STATIC", "CRPS_MM", "ECE", "Z_STD",
                             "EFFECTS", NULL);
        const cJSON *e;
        double best = INFINITY, worst = -INFINITY;
        cJSON_ArrayForEach(e, cJSON_GetObjectItemCaseSensitive(res, "versions")) {
                const cJSON *s = cJSON_GetObjectItemCaseSensitive(e, "scores");
                char eff[512];
                double x;
                table_add_int(t, json_int(e, "version", 0));
                table_add_string(t, json_str(e, "change"));
                static const char *const keys[] = {"score", "score_dropout", "score_noise", "score_static", "crps_m",
                                                   "ece", "z_std"};
                for (size_t i = 0; i < RSD_ARRAY_SIZE(keys); i++)
                        if (json_num(s, keys[i], &x))
                                table_add_double(t, i == 4 ? x * 1000 : x);
                        else
                                table_add_empty(t);
                if (json_num(s, "score", &x)) {
                        best = fmin(best, x);
                        worst = fmax(worst, x);
                }
                table_add_string(t, effects_line(cJSON_GetObjectItemCaseSensitive(e, "effects"), eff, sizeof(eff)));
        }
        for (int i = 2; i <= 5; i++)
                table_set_significant(t, (size_t)i, 4);
        table_set_precision(t, 6, 2);
        table_set_precision(t, 7, 4);
        table_set_precision(t, 8, 3);
        table_print(t, stdout, arg_legend);
        table_free(t);
        if (!isfinite(best))
                return;
        if (arg_legend)
                printf("\nSCORE: the held-out excess NLL in " SCORE_UNIT " (lower is better; about 0 when\n"
                       "the model describes the held-out frames as well as they can be described) = DROPOUT + NOISE.\n"
                       "STATIC, the offset of a pixel's mean from the ground truth, is not part of it. CRPS_MM: the\n"
                       "CRPS of sampled frames.\n");
        /* the chart: one bar per fitted version, the score falling */
        printf("\nHeld-out score (" SCORE_UNIT "; shorter is better):\n");
        double base = fmin(0, best), span = worst - base;
        cJSON_ArrayForEach(e, cJSON_GetObjectItemCaseSensitive(res, "versions")) {
                const cJSON *s = cJSON_GetObjectItemCaseSensitive(e, "scores");
                double x;
                if (!json_num(s, "score", &x))
                        continue;
                int w = span > 0 ? (int)lround(50.0 * (x - base) / span) : 0;
                char bar[64], b[3][32];
                w = w < 0 ? 0 : w > 50 ? 50 : w;
                memset(bar, '#', (size_t)w);
                bar[w] = 0;
                printf("  v%-3" PRId64 " %-50s %10s  (dropout %s, noise %s)%s\n", json_int(e, "version", 0), bar,
                       fmt_sig(x, 4, b[0], sizeof(b[0])), fmt_score(s, "score_dropout", b[1], sizeof(b[1])),
                       fmt_score(s, "score_noise", b[2], sizeof(b[2])), x == best ? "  <- best" : "");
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
                kv_print(stdout, 12, "val loss", "%.6g (%s)", v,
                         strcmp(json_str(fit, "variant") ?: "", "thesis") == 0
                                 ? "lambda*MSE(residual) + MSE(dropout) + beta*KL/2S^2"
                                 : "per-pixel NLL of dropout and residual + beta*free-bits KL/S^2");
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
        if (arg_variant)
                cJSON_AddStringToObject(p, "variant", arg_variant);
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
        const cJSON *per_scene = cJSON_GetObjectItemCaseSensitive(res, "per_scene"), *e;
        if (cJSON_GetArraySize(per_scene) > 1) {
                printf("\nPer scene (scores in " SCORE_UNIT "):\n");
                table *t = table_new("SCENE", "SCORE", "DROPOUT", "NOISE", "STATIC", "CRPS_MM", "PIXEL_FRAMES", NULL);
                cJSON_ArrayForEach(e, per_scene) {
                        const cJSON *s = cJSON_GetObjectItemCaseSensitive(e, "scores");
                        double x;
                        table_add_json(t, TABLE_INT, cJSON_GetObjectItemCaseSensitive(e, "scene"));
                        static const char *const keys[] = {"score", "score_dropout", "score_noise", "score_static"};
                        for (size_t i = 0; i < RSD_ARRAY_SIZE(keys); i++)
                                table_add_json(t, TABLE_DOUBLE, cJSON_GetObjectItemCaseSensitive(s, keys[i]));
                        if (json_num(s, "crps_m", &x))
                                table_add_double(t, x * 1000);
                        else
                                table_add_empty(t);
                        table_add_json(t, TABLE_INT, cJSON_GetObjectItemCaseSensitive(s, "frames"));
                }
                for (int i = 1; i <= 4; i++)
                        table_set_significant(t, (size_t)i, 4);
                table_set_precision(t, 5, 2);
                table_print(t, stdout, arg_legend);
                table_free(t);
        }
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
        char bs[32];
        printf("Diagnosis of model %s version %" PRId64, json_str(res, "model"), json_int(res, "version", 0));
        if (json_num(res, "base_excess", &base))
                printf(" (held-out score: %s " SCORE_UNIT ")", fmt_sig(base, 4, bs, sizeof(bs)));
        else if (json_num(res, "base_nll", &base))
                printf(" (%s: %.5g)", json_str(res, "metric") ? json_str(res, "metric") : "held-out NLL", base);
        printf("\nGAIN: how much lower the held-out score is with the effect added and fitted (" SCORE_UNIT
               ");\nLOWER_95: the lower end of its 95%% bootstrap interval.\n\n");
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
                table_set_significant(t, (size_t)i, 4);
        table_print(t, stdout, arg_legend);
        table_free(t);
        printf("\n");
        if (verdict) {
                const cJSON *first = cJSON_GetArrayItem(cJSON_GetObjectItemCaseSensitive(res, "candidates"), 0);
                printf("Verdict: %s is missing. %s\n", verdict, json_str(first, "cause") ? json_str(first, "cause") : "");
                printf("Add it and refit: rsdctl model add-effect %s %s && rsdctl model fit %s\n"
                       "(or let 'rsdctl model improve %s' run the loop)\n",
                       json_str(res, "model"), verdict, json_str(res, "model"), json_str(res, "model"));
        } else {
                const cJSON *first = cJSON_GetArrayItem(cJSON_GetObjectItemCaseSensitive(res, "candidates"), 0);
                char *why = str_escape(json_str(first, "reason") ? json_str(first, "reason") : "");
                printf("Verdict: none. No candidate effect lowers the held-out score significantly.\n");
                if (why && *why)
                        printf("The best, %s: %s.\n", json_str(first, "effect") ? json_str(first, "effect") : "?", why);
                free(why);
        }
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

/* ---- improve: diagnose, add the verdict, refit, as one command ---- */

/* The loop's state: the best fitted version so far and the split every fit of the loop uses. */
typedef struct improve {
        rpc_client *c;
        const char *name;
        int64_t version;            /* the best fitted version so far */
        cJSON *scores;              /* its held-out scores */
        cJSON *scenes, *val;        /* every scene of the split, and the held-out ones */
        char gt[16];
        int64_t max_pixels;
        bool cancelled;             /* a job of the loop ended cancelled (Ctrl-C) */
        char error[768];            /* why the loop stopped on an error (--json) */
} improve;

static double num_or_nan(const cJSON *o, const char *key) {
        double v;
        return json_num(o, key, &v) ? v : NAN;
}

static void add_num_or_null(cJSON *o, const char *key, double v) {
        if (isfinite(v))
                cJSON_AddNumberToObject(o, key, v);
        else
                cJSON_AddNullToObject(o, key);
}

static void improve_error(improve *im, const char *fmt, ...) __attribute__((format(printf, 2, 3)));
static void improve_error(improve *im, const char *fmt, ...) {
        va_list ap;
        va_start(ap, fmt);
        vsnprintf(im->error, sizeof(im->error), fmt, ap);
        va_end(ap);
        char *e = str_escape(im->error);
        fprintf(stderr, "rsdctl: %s\n", e ? e : im->error);
        free(e);
}

/* One call; an error goes to stderr and into im->error (with --json, stdout gets the loop's
 * object, not the error object of call_failed()). */
static int improve_call(improve *im, const char *method, cJSON *params, rpc_msg **ret) {
        int r = rpc_call(im->c, method, params, ret);
        if (r == 0)
                return EXIT_OK;
        if (r == RPC_ERR_DAEMON) {
                improve_error(im, "%s: %s", method, im->c->err_message ? im->c->err_message : "error");
                return EXIT_DAEMON;
        }
        improve_error(im, "%s: %s", method, im->c->errmsg[0] ? im->c->errmsg : strerror(-r));
        return EXIT_CONNECT;
}

/* Starts a job and waits for it with a progress bar (Ctrl-C cancels it); *ret its result. */
static int improve_job(improve *im, const char *method, cJSON *params, const char *what, const char *note,
                       cJSON **ret) {
        rpc_msg *m = NULL;
        cJSON *final = NULL;
        int r = improve_call(im, method, params, &m);
        if (r != EXIT_OK)
                return r;
        int64_t job = json_int(m->result, "job_id", -1);
        rpc_msg_free(m);
        if (job <= 0) {
                improve_error(im, "protocol error: %s returned no job_id", method);
                return EXIT_CONNECT;
        }
        if (notes_enabled())
                fprintf(stderr, "%s as job %" PRId64 "%s\n", note, job,
                        progress_mode_pick(arg_progress, true) == PROGRESS_BAR ? ". Ctrl-C cancels." : "");
        char title[96];
        snprintf(title, sizeof(title), "model improve: %s job %" PRId64, what, job);
        r = wait_job(im->c, job, title, JOB_SIGINT_CANCEL, &final);
        if (r != EXIT_OK) {
                snprintf(im->error, sizeof(im->error), "lost the connection while waiting for %s job %" PRId64,
                         what, job);
                return r;
        }
        const char *st = json_str(final, "state"), *err = json_str(final, "error");
        if (!st || strcmp(st, "done") != 0) {
                im->cancelled = st && strcmp(st, "cancelled") == 0;
                improve_error(im, "%s job %" PRId64 " %s%s%s", what, job, st ? st : "ended", err ? ": " : "",
                              err ? err : "");
                cJSON_Delete(final);
                return EXIT_DAEMON;
        }
        *ret = cJSON_DetachItemFromObjectCaseSensitive(final, "result");
        cJSON_Delete(final);
        if (!cJSON_IsObject(*ret)) {
                cJSON_Delete(*ret);
                *ret = NULL;
                improve_error(im, "protocol error: %s job %" PRId64 " has no result", what, job);
                return EXIT_CONNECT;
        }
        return EXIT_OK;
}

/* model.add_effect or model.remove_effect: the new (unfitted) version and its parent. */
static int improve_change(improve *im, const char *method, const char *effect, int64_t *ret_version,
                          int64_t *ret_parent) {
        rpc_msg *m = NULL;
        cJSON *p = name_params(im->name);
        if (!p)
                return oom();
        cJSON_AddStringToObject(p, "effect", effect);
        int r = improve_call(im, method, p, &m);
        if (r != EXIT_OK)
                return r;
        *ret_version = json_int(m->result, "version", 0);
        *ret_parent = json_int(m->result, "parent", 0);
        rpc_msg_free(m);
        if (*ret_version <= 0) {
                improve_error(im, "protocol error: %s returned no version", method);
                return EXIT_CONNECT;
        }
        return EXIT_OK;
}

/* Fits version of the model on the loop's split; *ret the job's result, with a score. */
static int improve_fit(improve *im, int64_t version, const char *note, cJSON **ret) {
        cJSON *p = name_params(im->name);
        if (!p)
                return oom();
        cJSON_AddNumberToObject(p, "version", (double)version);
        cJSON_AddItemToObject(p, "scenes", cJSON_Duplicate(im->scenes, 1));
        cJSON_AddItemToObject(p, "val_scenes", cJSON_Duplicate(im->val, 1));
        cJSON_AddStringToObject(p, "gt", im->gt);
        if (im->max_pixels > 0)
                cJSON_AddNumberToObject(p, "max_pixels", (double)im->max_pixels);
        if (arg_samples > 0)
                cJSON_AddNumberToObject(p, "samples", (double)arg_samples);
        int r = improve_job(im, "model.fit", p, "fit", note, ret);
        if (r != EXIT_OK)
                return r;
        if (!isfinite(num_or_nan(cJSON_GetObjectItemCaseSensitive(*ret, "scores"), "score"))) {
                improve_error(im, "the fit of version %" PRId64 " (now version %" PRId64 ") has no held-out score",
                              version, json_int(*ret, "version", 0));
                cJSON_Delete(*ret);
                *ret = NULL;
                return EXIT_DAEMON;
        }
        return EXIT_OK;
}

/* The loop continues from a fitted version (a fit job's result or a model.get version). */
static void improve_set_best(improve *im, int64_t version, const cJSON *scores) {
        im->version = version;
        cJSON_Delete(im->scores);
        im->scores = cJSON_Duplicate(scores, 1);
}

static const char *sig4(double v, char *buf, size_t n) {
        return fmt_sig(v, 4, buf, n);
}

static void improve_header(void) {
        if (arg_legend)
                printf("%-5s  %-20s  %10s  %10s  %10s    %-10s  %10s  %10s  %10s  %7s\n", "ROUND", "VERDICT", "GAIN",
                       "LOWER_95", "BEFORE", "AFTER", "DROPOUT", "NOISE", "STATIC", "CHANGE");
}

/* A round as a row, as soon as it is known (a round takes a diagnosis and a fit). */
static void improve_row(const cJSON *round) {
        const cJSON *parts = cJSON_GetObjectItemCaseSensitive(round, "parts");
        const char *verdict = json_str(round, "verdict");
        double before = num_or_nan(round, "score_before"), after = num_or_nan(round, "score_after");
        char b[8][32], change[32] = "-";
        char *v = str_escape(verdict ? verdict : "none");
        if (isfinite(before) && isfinite(after) && before > 0)
                snprintf(change, sizeof(change), "%+.1f%%", 100 * (after - before) / before);
        printf("%-5" PRId64 "  %-20s  %10s  %10s  %10s -> %-10s  %10s  %10s  %10s  %7s\n", json_int(round, "round", 0),
               v ? v : "", sig4(num_or_nan(round, "gain"), b[0], 32), sig4(num_or_nan(round, "gain_lo"), b[1], 32),
               sig4(before, b[2], 32), sig4(after, b[3], 32), sig4(num_or_nan(parts, "dropout"), b[4], 32),
               sig4(num_or_nan(parts, "noise"), b[5], 32), sig4(num_or_nan(parts, "static"), b[6], 32), change);
        fflush(stdout);
        free(v);
}

/* "low_albedo_dropout, range_limit" of a JSON array of strings. */
static const char *names_line(const cJSON *a, char *buf, size_t n) {
        effects_line(a, buf, n);
        if (!buf[0])
                snprintf(buf, n, "none");
        return buf;
}

static void improve_summary(const improve *im, const cJSON *out) {
        const char *stopped = json_str(out, "stopped");
        const cJSON *added = cJSON_GetObjectItemCaseSensitive(out, "effects_added");
        double first = num_or_nan(out, "score_first"), last = num_or_nan(out, "score_last");
        int rounds = cJSON_GetArraySize(cJSON_GetObjectItemCaseSensitive(out, "rounds"));
        int n_added = cJSON_GetArraySize(added);
        char eff[512], b[2][32], rel[48] = "";
        if (!isfinite(first))
                return;         /* it failed before there was a score: stderr said why */
        if (isfinite(last) && first > 0)
                snprintf(rel, sizeof(rel), " (%+.1f%%)", 100 * (last - first) / first);
        const char *why = !stopped ? "?" :
                          strcmp(stopped, "none") == 0 ? "none" :
                          strcmp(stopped, "max_rounds") == 0 ? "max rounds" :
                          strcmp(stopped, "no_improvement") == 0 ? "no improvement" : stopped;
        const char *reason = strcmp(why, "none") == 0 ? NULL : json_str(out, "reason");
        char *er = reason ? str_escape(reason) : NULL;
        printf("\nSummary: %d round%s, %d effect%s added (%s); held-out score %s -> %s " SCORE_UNIT "%s; "
               "stopped: %s%s%s%s\n", rounds, rounds == 1 ? "" : "s", n_added, n_added == 1 ? "" : "s",
               names_line(added, eff, sizeof(eff)), sig4(first, b[0], 32), sig4(last, b[1], 32), rel, why,
               er ? " (" : "", er ? er : "", er ? ")" : "");
        free(er);
        const cJSON *last_round = cJSON_GetArrayItem(cJSON_GetObjectItemCaseSensitive(out, "rounds"), rounds - 1);
        if (!stopped || strcmp(stopped, "failed") == 0 || strcmp(stopped, "cancelled") == 0 || im->version <= 0)
                return;
        if (json_str(out, "removed_again"))
                printf("The newest version, %s@%" PRId64 ", has the effects of the best one, %s@%" PRId64 ": rsdctl "
                       "model history %s, rsdctl model report %s OUT.html\n", im->name, im->version, im->name,
                       json_int(last_round, "version_before", 0), im->name, im->name);
        else
                printf("The newest version, %s@%" PRId64 ", is the best so far: rsdctl model history %s, "
                       "rsdctl model report %s OUT.html\n", im->name, im->version, im->name, im->name);
}

/* The reason of a diagnosis without verdict, from its top-ranked candidate (and why that one
 * is not significant, when the daemon says). */
static void none_reason(const cJSON *diag, char *buf, size_t n) {
        const cJSON *top = cJSON_GetArrayItem(cJSON_GetObjectItemCaseSensitive(diag, "candidates"), 0);
        const char *why = json_str(top, "reason");
        char b[2][32];
        if (!top)
                snprintf(buf, n, "no candidate effect is left to try (the model has them all, or --candidates "
                         "named none it lacks)");
        else
                snprintf(buf, n, "no candidate effect lowers the held-out score significantly (the best, %s, gains "
                         "%s " SCORE_UNIT ", lower end of its 95%% interval %s%s%s)",
                         json_str(top, "effect") ? json_str(top, "effect") : "?",
                         sig4(num_or_nan(top, "gain"), b[0], 32), sig4(num_or_nan(top, "gain_lo"), b[1], 32),
                         why ? ": " : "", why ? why : "");
}

typedef enum improve_end {
        ROUND_ADDED,            /* the verdict lowered the score and stays */
        ROUND_NONE,             /* no verdict */
        ROUND_NOT_LOWER,        /* the verdict did not lower the score: removed again */
} improve_end;

/* Round i of the loop: diagnose the best version, add the verdict, refit on the same split,
 * keep it if the held-out score fell, else remove it again and refit. Appends the round to
 * rounds (and the kept effect to added, a removed one to out), prints its row, and writes why
 * the loop would stop here into reason. EXIT_OK with *end, or the exit status of a failure
 * (im->error says why). */
static int improve_round(improve *im, int64_t i, cJSON *rounds, cJSON *added, cJSON *out, char *reason,
                         size_t reason_n, improve_end *end) {
        char buf[1024], b[4][32];
        int r;
        cJSON *diag = NULL, *p;
        double before = num_or_nan(im->scores, "score");
        if (got_signal) {
                im->cancelled = true;
                improve_error(im, "interrupted before round %" PRId64, i);
                return EXIT_DAEMON;
        }
        /* diagnose the best version so far */
        p = name_params(im->name);
        if (!p) {
                return oom();
        }
        cJSON_AddNumberToObject(p, "version", (double)im->version);
        if (arg_max_pixels > 0)
                cJSON_AddNumberToObject(p, "max_pixels", (double)arg_max_pixels);
        if (arg_candidates)
                cJSON_AddItemToObject(p, "candidates", string_list(arg_candidates));
        snprintf(buf, sizeof(buf), "Round %" PRId64 ": diagnosing model %s version %" PRId64, i, im->name,
                 im->version);
        r = improve_job(im, "model.diagnose", p, "diagnose", buf, &diag);
        if (r != EXIT_OK)
                return r;
        const char *verdict = json_str(diag, "verdict");
        const cJSON *cands = cJSON_GetObjectItemCaseSensitive(diag, "candidates"), *cand = NULL, *c;
        cJSON_ArrayForEach(c, cands)
                if (verdict && json_str(c, "effect") && strcmp(json_str(c, "effect"), verdict) == 0) {
                        cand = c;
                        break;
                }
        if (!cand)
                cand = cJSON_GetArrayItem(cands, 0);
        cJSON *round = cJSON_CreateObject();
        cJSON_AddItemToArray(rounds, round);
        cJSON_AddNumberToObject(round, "round", (double)i);
        if (verdict)
                cJSON_AddStringToObject(round, "verdict", verdict);
        else
                cJSON_AddNullToObject(round, "verdict");
        if (json_str(cand, "effect"))
                cJSON_AddStringToObject(round, "candidate", json_str(cand, "effect"));
        else
                cJSON_AddNullToObject(round, "candidate");
        add_num_or_null(round, "gain", num_or_nan(cand, "gain"));
        add_num_or_null(round, "gain_lo", num_or_nan(cand, "gain_lo"));
        cJSON_AddNumberToObject(round, "version_before", (double)im->version);
        add_num_or_null(round, "score_before", before);
        if (!verdict) {
                cJSON_AddNullToObject(round, "score_after");
                cJSON_AddNullToObject(round, "parts");
                none_reason(diag, reason, reason_n);
                if (!arg_json) {
                        improve_row(round);
                        char *es = str_escape(reason), *sg = str_escape(json_str(diag, "significance"));
                        printf("\nverdict: none: %s\n", es ? es : "");
                        if (sg && *sg)
                                printf("(%s)\n", sg);
                        free(es);
                        free(sg);
                }
                cJSON_Delete(diag);
                *end = ROUND_NONE;
                return EXIT_OK;
        }
        char effect[128];
        snprintf(effect, sizeof(effect), "%s", verdict);
        cJSON_Delete(diag);

        /* add it: a new version of the newest one, which must be the one diagnosed */
        int64_t added_version, parent;
        r = improve_change(im, "model.add_effect", effect, &added_version, &parent);
        if (r != EXIT_OK)
                return r;
        if (parent != im->version) {
                improve_error(im, "model %s changed meanwhile: add-effect %s made version %" PRId64 " from "
                              "version %" PRId64 ", not from version %" PRId64 "; the loop stops", im->name,
                              effect, added_version, parent, im->version);
                return EXIT_DAEMON;
        }
        cJSON_AddNumberToObject(round, "version_added", (double)added_version);

        /* refit on the same split; keep it only if the held-out score fell */
        cJSON *fitted = NULL;
        snprintf(buf, sizeof(buf), "Round %" PRId64 ": fitting model %s version %" PRId64 " (add-effect %s)",
                 i, im->name, added_version, effect);
        r = improve_fit(im, added_version, buf, &fitted);
        if (r != EXIT_OK)
                return r;
        const cJSON *sc = cJSON_GetObjectItemCaseSensitive(fitted, "scores");
        double after = num_or_nan(sc, "score");
        int64_t fitted_version = json_int(fitted, "version", 0);
        cJSON_AddNumberToObject(round, "version_fitted", (double)fitted_version);
        add_num_or_null(round, "score_after", after);
        cJSON *parts = cJSON_AddObjectToObject(round, "parts");
        add_num_or_null(parts, "dropout", num_or_nan(sc, "score_dropout"));
        add_num_or_null(parts, "noise", num_or_nan(sc, "score_noise"));
        add_num_or_null(parts, "static", num_or_nan(sc, "score_static"));
        add_num_or_null(round, "crps_m_after", num_or_nan(sc, "crps_m"));
        bool lower = after < before;
        cJSON_AddBoolToObject(round, "kept", lower);
        if (!arg_json)
                improve_row(round);
        if (lower) {
                improve_set_best(im, fitted_version, sc);
                cJSON_AddItemToArray(added, cJSON_CreateString(effect));
                cJSON_Delete(fitted);
                *end = ROUND_ADDED;
                return EXIT_OK;
        }
        cJSON_Delete(fitted);

        /* it did not help: remove it again and refit, so that the newest version is the best one */
        snprintf(reason, reason_n, "adding %s did not lower the held-out score: %s -> %s "
                 SCORE_UNIT, effect, sig4(before, b[0], 32), sig4(after, b[1], 32));
        if (!arg_json)
                printf("\n%s; removing it again and refitting on the same split.\n", reason);
        int64_t removed_version;
        r = improve_change(im, "model.remove_effect", effect, &removed_version, &parent);
        if (r != EXIT_OK)
                return r;
        cJSON_AddNumberToObject(round, "version_removed", (double)removed_version);
        snprintf(buf, sizeof(buf), "Fitting model %s version %" PRId64 " (remove-effect %s)", im->name,
                 removed_version, effect);
        r = improve_fit(im, removed_version, buf, &fitted);
        if (r != EXIT_OK)
                return r;
        sc = cJSON_GetObjectItemCaseSensitive(fitted, "scores");
        cJSON_AddNumberToObject(round, "version_refitted", (double)json_int(fitted, "version", 0));
        add_num_or_null(round, "score_refitted", num_or_nan(sc, "score"));
        cJSON_AddStringToObject(out, "removed_again", effect);
        improve_set_best(im, json_int(fitted, "version", 0), sc);
        size_t len = strlen(reason);
        snprintf(reason + len, reason_n - len, "; removed it again (version %" PRId64 ") and refitted "
                 "(version %" PRId64 ", score %s)", removed_version, im->version,
                 sig4(num_or_nan(sc, "score"), b[0], 32));
        if (!arg_json)
                printf("Back at the effects of version %" PRId64 ": version %" PRId64 ", held-out score %s "
                       SCORE_UNIT ".\n", json_int(round, "version_before", 0), im->version,
                       sig4(num_or_nan(sc, "score"), b[0], 32));
        cJSON_Delete(fitted);
        *end = ROUND_NOT_LOWER;
        return EXIT_OK;
}

/* The newest version (newest) is not fitted: fit it first, on the scenes asked for, else on
 * the split of the fitted version it descends from. Takes *opt_scenes and *opt_val (either may
 * be NULL). EXIT_OK and *fit, or an exit status (im->error or stderr says why). */
static int improve_fit_first(improve *im, const cJSON *v, int64_t newest, cJSON **opt_scenes, cJSON **opt_val,
                             cJSON **fit) {
        rpc_msg *ma = NULL;
        char buf[1024];
        int r;
        cJSON *p = name_params(im->name);
        if (!p) {
                return oom();
        }
        cJSON_AddNumberToObject(p, "version", (double)newest);
        /* without a choice of scenes: the split of the fitted version it was made from (a
         * user's add-effect, say), so that its score compares with that version's */
        int64_t from = json_int(v, "parent", 0);
        for (int steps = 0; !*opt_scenes && !*opt_val && !arg_label && from > 0 && steps < 100000; steps++) {
                cJSON *q = name_params(im->name);
                if (!q) {
                        cJSON_Delete(p);
                        return oom();
                }
                cJSON_AddNumberToObject(q, "version", (double)from);
                r = improve_call(im, "model.get", q, &ma);
                if (r != EXIT_OK) {
                        cJSON_Delete(p);
                        rpc_msg_free(ma);
                        return r;
                }
                const cJSON *af = cJSON_GetObjectItemCaseSensitive(ma->result, "fit");
                if (cJSON_IsTrue(cJSON_GetObjectItemCaseSensitive(ma->result, "fitted")) && cJSON_IsObject(af)) {
                        *opt_scenes = cJSON_Duplicate(cJSON_GetObjectItemCaseSensitive(af, "train_scenes"), 1);
                        *opt_val = cJSON_Duplicate(cJSON_GetObjectItemCaseSensitive(af, "val_scenes"), 1);
                        const cJSON *e;
                        cJSON_ArrayForEach(e, *opt_val)
                                cJSON_AddItemToArray(*opt_scenes, cJSON_Duplicate(e, 1));
                        if (!arg_gt && json_str(af, "gt"))
                                cJSON_AddStringToObject(p, "gt", json_str(af, "gt"));
                        if (arg_max_pixels <= 0 && json_int(af, "max_pixels_per_scene", 0) > 0)
                                cJSON_AddNumberToObject(p, "max_pixels",
                                                        (double)json_int(af, "max_pixels_per_scene", 0));
                        if (notes_enabled())
                                fprintf(stderr, "Fitting version %" PRId64 " on the scenes of version %"
                                        PRId64 ", holding out the same ones\n", newest, from);
                        ma = rpc_msg_free(ma);
                        break;
                }
                from = json_int(ma->result, "parent", 0);
                ma = rpc_msg_free(ma);
        }
        if (*opt_scenes && cJSON_GetArraySize(*opt_scenes) > 0) {
                cJSON_AddItemToObject(p, "scenes", *opt_scenes);
                *opt_scenes = NULL;
        }
        if (*opt_val && cJSON_GetArraySize(*opt_val) == 0) {
                cJSON_Delete(*opt_val);
                *opt_val = NULL;
        }
        if (arg_label)
                cJSON_AddStringToObject(p, "label", arg_label);
        if (*opt_val) {
                cJSON_AddItemToObject(p, "val_scenes", *opt_val);
                *opt_val = NULL;
        }
        if (arg_gt)
                cJSON_AddStringToObject(p, "gt", arg_gt);
        if (arg_max_pixels > 0)
                cJSON_AddNumberToObject(p, "max_pixels", (double)arg_max_pixels);
        if (arg_samples > 0)
                cJSON_AddNumberToObject(p, "samples", (double)arg_samples);
        snprintf(buf, sizeof(buf), "Version %" PRId64 " of model %s is not fitted: fitting it first", newest,
                 im->name);
        return improve_job(im, "model.fit", p, "fit", buf, fit);
}

int verb_model_improve(_unused_ int argc, char **argv) {
        const char *verb = "model improve";
        improve im = {.name = argv[0], .max_pixels = arg_max_pixels};
        int64_t max_rounds = arg_max_rounds > 0 ? arg_max_rounds : 3;
        cJSON *opt_scenes = NULL, *opt_val = NULL, *out = NULL, *rounds, *added, *fit = NULL;
        rpc_msg *mv = NULL;
        char b[4][32];
        int r;

        if (strchr(im.name, '@'))
                return usage_error(verb, "'%s': give the model's NAME, not a version (the loop starts from the "
                                   "newest version)", im.name);
        if (arg_scenes && arg_label)
                return usage_error(verb, "give --scenes or --label, not both");
        if (arg_scenes && !(opt_scenes = parse_id_list(verb, "--scenes", arg_scenes, &r)))
                return r;
        if (arg_val_scenes && !(opt_val = parse_id_list(verb, "--val-scenes", arg_val_scenes, &r))) {
                cJSON_Delete(opt_scenes);
                return r;
        }
        r = connect_for_job(&im.c);
        if (r != EXIT_OK)
                goto finish;

        /* the model as it is; an unknown model is an error like for every model verb */
        r = rpc_call(im.c, "model.get", name_params(im.name), &mv);
        if (r != 0) {
                r = call_failed(im.c, r);
                goto finish;
        }
        const cJSON *v = mv->result;
        if (strcmp(json_str(v, "kind") ? json_str(v, "kind") : "physical", "physical") != 0) {
                fprintf(stderr, "rsdctl: model %s is a VAE: it is trained, not made of effects; the loop adds "
                        "physical effects (rsdctl model compare %s scores it)\n", im.name, im.name);
                r = EXIT_DAEMON;
                goto finish;
        }
        out = cJSON_CreateObject();
        if (!out) {
                r = oom();
                goto finish;
        }
        cJSON_AddStringToObject(out, "model", im.name);
        rounds = cJSON_AddArrayToObject(out, "rounds");
        added = cJSON_AddArrayToObject(out, "effects_added");
        int64_t newest = json_int(v, "version", 0);
        const cJSON *vfit;
        if (!cJSON_IsTrue(cJSON_GetObjectItemCaseSensitive(v, "fitted"))) {
                r = improve_fit_first(&im, v, newest, &opt_scenes, &opt_val, &fit);
                if (r != EXIT_OK)
                        goto failed;
                cJSON_AddNumberToObject(out, "fitted_first", (double)json_int(fit, "version", 0));
                vfit = cJSON_GetObjectItemCaseSensitive(fit, "fit");
                improve_set_best(&im, json_int(fit, "version", 0), cJSON_GetObjectItemCaseSensitive(fit, "scores"));
        } else {
                if ((arg_scenes || arg_label || arg_val_scenes || arg_gt) && notes_enabled())
                        fprintf(stderr, "rsdctl: note: version %" PRId64 " of model %s is fitted already; the loop "
                                "keeps its scenes, held-out scenes and ground truth (--scenes, --label, "
                                "--val-scenes and --gt choose them for a model whose newest version is not "
                                "fitted)\n", newest, im.name);
                cJSON_AddNullToObject(out, "fitted_first");
                vfit = cJSON_GetObjectItemCaseSensitive(v, "fit");
                improve_set_best(&im, newest, cJSON_GetObjectItemCaseSensitive(v, "scores"));
        }
        /* the split of the version the loop starts from, for every later fit */
        const cJSON *train = cJSON_GetObjectItemCaseSensitive(vfit, "train_scenes"),
                    *val = cJSON_GetObjectItemCaseSensitive(vfit, "val_scenes");
        im.scenes = cJSON_Duplicate(train, 1);
        im.val = cJSON_Duplicate(val, 1);
        if (!cJSON_IsArray(im.scenes) || !cJSON_IsArray(im.val)) {
                improve_error(&im, "version %" PRId64 " has no record of the scenes it was fitted on", im.version);
                r = EXIT_DAEMON;
                goto failed;
        }
        const cJSON *e;
        cJSON_ArrayForEach(e, val)
                cJSON_AddItemToArray(im.scenes, cJSON_Duplicate(e, 1));
        snprintf(im.gt, sizeof(im.gt), "%s", json_str(vfit, "gt") ? json_str(vfit, "gt") : "proxy");
        if (im.max_pixels <= 0)
                im.max_pixels = json_int(vfit, "max_pixels_per_scene", 0);
        double first = num_or_nan(im.scores, "score");
        cJSON_AddNumberToObject(out, "start_version", (double)im.version);
        cJSON_AddItemToObject(out, "train_scenes", cJSON_Duplicate(train, 1));
        cJSON_AddItemToObject(out, "val_scenes", cJSON_Duplicate(val, 1));
        add_num_or_null(out, "score_first", first);
        if (cJSON_GetArraySize(val) == 0 || !isfinite(first)) {
                improve_error(&im, "version %" PRId64 " of model %s has no held-out score (it was fitted without a "
                              "held-out scene): the loop compares held-out scores; fit it on two or more scenes",
                              im.version, im.name);
                r = EXIT_DAEMON;
                goto failed;
        }
        if (!arg_json) {
                char tr[256], va[256];
                printf("Model %s version %" PRId64 ": held-out score %s " SCORE_UNIT " (dropout %s, noise %s; "
                       "static %s, not in the score)\n", im.name, im.version, sig4(first, b[0], 32),
                       fmt_score(im.scores, "score_dropout", b[1], 32), fmt_score(im.scores, "score_noise", b[2], 32),
                       fmt_score(im.scores, "score_static", b[3], 32));
                printf("Every fit trains on scenes %s and holds out scenes %s (gt %s). Scores in " SCORE_UNIT
                       "; GAIN and\nLOWER_95 (the lower end of its 95%% interval) from the diagnosis; DROPOUT, NOISE, "
                       "STATIC: the parts of AFTER.\n\n", ids_line(train, tr, sizeof(tr)), ids_line(val, va, sizeof(va)),
                       im.gt);
                improve_header();
        }

        const char *stopped = "max_rounds";
        char reason[768];
        snprintf(reason, sizeof(reason), "%" PRId64 " round%s run (--max-rounds); run it again to go on", max_rounds,
                 max_rounds == 1 ? "" : "s");
        for (int64_t i = 1; i <= max_rounds; i++) {
                improve_end end;
                r = improve_round(&im, i, rounds, added, out, reason, sizeof(reason), &end);
                if (r != EXIT_OK)
                        goto failed;
                if (end == ROUND_NONE)
                        stopped = "none";
                if (end == ROUND_NOT_LOWER)
                        stopped = "no_improvement";
                if (end != ROUND_ADDED)
                        break;
        }
        r = strcmp(stopped, "no_improvement") == 0 ? EXIT_DAEMON : EXIT_OK;
        cJSON_AddStringToObject(out, "stopped", stopped);
        cJSON_AddStringToObject(out, "reason", reason);
        goto report;

failed:
        if (!out)
                goto finish;
        cJSON_AddStringToObject(out, "stopped", im.cancelled ? "cancelled" : "failed");
        cJSON_AddStringToObject(out, "reason", im.error);
        cJSON_AddStringToObject(out, "error", im.error);
report:
        cJSON_AddNumberToObject(out, "version", (double)im.version);
        add_num_or_null(out, "score_last", num_or_nan(im.scores, "score"));
        if (!cJSON_GetObjectItemCaseSensitive(out, "removed_again"))
                cJSON_AddNullToObject(out, "removed_again");
        if (arg_json)
                print_json(out);
        else
                improve_summary(&im, out);
finish:
        cJSON_Delete(out);
        cJSON_Delete(fit);
        cJSON_Delete(opt_scenes);
        cJSON_Delete(opt_val);
        cJSON_Delete(im.scores);
        cJSON_Delete(im.scenes);
        cJSON_Delete(im.val);
        rpc_msg_free(mv);
        rpc_client_free(im.c);
        return r;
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
