#include "daemon/model/model_jobs.h"

#include <errno.h>
#include <inttypes.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "common/log.h"
#include "common/util.h"
#include "daemon/image/image.h"
#include "daemon/model/dataset.h"
#include "daemon/model/model_store.h"
#include "daemon/model/scores.h"
#include "daemon/noise/compare.h"
#include "daemon/noise/diagnose.h"
#include "daemon/noise/fit.h"
#include "daemon/noise/stats.h"
#include "daemon/vae/vae_gen.h"

#define DEFAULT_MAX_PIXELS 40000        /* per scene for fitting; enough for 1e-3 relative CIs */
#define DEFAULT_SAMPLES 16              /* generator frames per pixel for the CRPS */
#define MAP_SCALE_DROPOUT 0.5           /* ±0.5 in dropout rate is full red/blue */
#define MAP_SCALE_NOISE 1.0             /* ±1 in ln σ ratio (e ≈ 2.7×) is full red/blue */

/* ---- parameters ---- */

static double param_num(const cJSON *p, const char *name, double def) {
        const cJSON *v = cJSON_GetObjectItemCaseSensitive(p, name);
        return cJSON_IsNumber(v) ? v->valuedouble : def;
}

static const char *param_string(const cJSON *p, const char *name) {
        const cJSON *v = cJSON_GetObjectItemCaseSensitive(p, name);
        return cJSON_IsString(v) ? v->valuestring : NULL;
}

/* An array of scene ids from params (NULL when absent); n = -1 on a malformed array. */
static int64_t *param_ids(const cJSON *p, const char *name, int *n) {
        const cJSON *a = cJSON_GetObjectItemCaseSensitive(p, name), *e;
        *n = 0;
        if (!cJSON_IsArray(a) || cJSON_GetArraySize(a) == 0)
                return NULL;
        int64_t *ids = calloc((size_t)cJSON_GetArraySize(a), sizeof(*ids));
        if (!ids) {
                *n = -1;
                return NULL;
        }
        cJSON_ArrayForEach(e, a) {
                if (!cJSON_IsNumber(e)) {
                        free(ids);
                        *n = -1;
                        return NULL;
                }
                ids[(*n)++] = (int64_t)e->valuedouble;
        }
        return ids;
}

static int cmp_id(const void *a, const void *b) {
        int64_t x = *(const int64_t *)a, y = *(const int64_t *)b;
        return (x > y) - (x < y);
}

/* The ids picked, ascending (a split is a set: the same whatever order the scenes came in). */
static cJSON *ids_json(const int64_t *ids, int n, const bool *pick, bool want) {
        cJSON *a = cJSON_CreateArray();
        int64_t *v = malloc((size_t)(n > 0 ? n : 1) * sizeof(*v));
        int m = 0;
        for (int i = 0; v && i < n; i++)
                if (!pick || pick[i] == want)
                        v[m++] = ids[i];
        if (v)
                qsort(v, (size_t)m, sizeof(*v), cmp_id);
        for (int i = 0; v && i < m; i++)
                cJSON_AddItemToArray(a, cJSON_CreateNumber((double)v[i]));
        free(v);
        return a;
}

/* ---- per-scene work ---- */

typedef struct progress_span {
        rsd_job_ctx *c;
        double base, span;
        int64_t scene_id;
        const char *what;
        int n_kept, done;
} progress_span;

static void span_tick(progress_span *p) {
        char stage[96];
        snprintf(stage, sizeof(stage), "scene %" PRId64 ": %s", p->scene_id, p->what);
        rsd_job_progress(p->c, p->base + p->span * (p->n_kept ? (double)p->done / p->n_kept : 1), stage, p->scene_id);
}

typedef struct frame_sink {
        progress_span *prog;
        rsd_stats_acc *stats;           /* may be NULL */
        rsd_cmp_acc *cmp;               /* may be NULL */
        double depth_scale;
} frame_sink;

static int on_frame(const uint16_t *z16, int index, void *user) {
        frame_sink *s = user;
        int k;
        (void)index;
        if (s->stats && (k = rsd_stats_acc_add(s->stats, z16)) < 0)
                return k;
        if (s->cmp && (k = rsd_cmp_acc_add_z16(s->cmp, z16, s->depth_scale)) < 0)
                return k;
        s->prog->done++;
        if ((s->prog->done & 7) == 0)
                span_tick(s->prog);
        return rsd_job_cancelled(s->prog->c) ? -ECANCELED : 0;
}

/* "gt": "proxy" (default) or "truth", from the job's params, else from the fit it builds on */
static rsd_noise_gt job_gt(rsd_job_ctx *c) {
        const char *g = param_string(rsd_job_params(c), "gt");
        return g && strcmp(g, "truth") == 0 ? RSD_NOISE_GT_TRUTH : RSD_NOISE_GT_PROXY;
}

static const char *gt_name(rsd_job_ctx *c) {
        return job_gt(c) == RSD_NOISE_GT_TRUTH ? "truth" : "proxy";
}

static int scene_load(rsd_job_ctx *c, int64_t id, rsd_noise_camera_kind kind, rsd_noise_scene *sc) {
        char err[256];
        int k = rsd_noise_scene_load(rsd_job_store(c), id, job_gt(c), sc, err, sizeof(err));
        if (k < 0)
                return rsd_job_fail(c, k, "%s", err);
        if (sc->camera_known && sc->cam.kind != kind) {
                rsd_noise_camera_kind got = sc->cam.kind;
                rsd_noise_scene_free(sc);
                return rsd_job_fail(c, -EINVAL, "scene %" PRId64 " was recorded with a %s, the model is for a %s",
                                    id, rsd_noise_camera_kind_name(got), rsd_noise_camera_kind_name(kind));
        }
        sc->cam.kind = kind;    /* an unknown camera is treated as the model's */
        return 0;
}

static int frames_failed(rsd_job_ctx *c, int64_t id, int k) {
        if (k == -ECANCELED)
                return rsd_job_fail(c, k, "cancelled");
        return rsd_job_fail(c, k, "scene %" PRId64 ": cannot read its frames: %s", id,
                            k == -EBADMSG ? "a frame does not decode" : strerror(-k));
}

/* Adds a scene's measured statistics to fit data. */
static int scene_fit_data(rsd_job_ctx *c, const rsd_noise_scene *sc, const rsd_fit_subsample *sub, rsd_fit_data *d,
                          progress_span *prog) {
        rsd_stats_acc acc;
        rsd_stats st;
        char sid[32];
        int k = rsd_stats_acc_init(&acc, sc->width, sc->height, sc->cam.depth_scale);
        if (k == 0 && (k = rsd_stats_acc_set_reference(&acc, sc->gt_m, sc->cam.fx * sc->cam.baseline_m,
                                                       RSD_FIT_BAND_PX)) < 0)
                rsd_stats_acc_done(&acc);
        if (k < 0)
                return rsd_job_fail(c, k, "out of memory");
        frame_sink sink = {.prog = prog, .stats = &acc};
        k = rsd_noise_scene_frames(rsd_job_store(c), sc, on_frame, &sink);
        if (k < 0) {
                rsd_stats_acc_done(&acc);
                return frames_failed(c, sc->id, k);
        }
        k = rsd_stats_finish(&acc, sc->gt_m, NULL, &st);
        rsd_stats_acc_done(&acc);
        if (k < 0)
                return rsd_job_fail(c, k, "scene %" PRId64 ": statistics: %s", sc->id, strerror(-k));
        snprintf(sid, sizeof(sid), "%" PRId64, sc->id);
        k = rsd_fit_data_add_stats(d, sid, &sc->cam, &sc->feat, &st, sub);
        rsd_stats_free(&st);
        if (k < 0)
                return rsd_job_fail(c, k, "scene %" PRId64 ": cannot use it for fitting: %s", sc->id, strerror(-k));
        return 0;
}

static int map_png(const float *plane, size_t n, int w, int h, double scale, rsd_model_map *out) {
        uint8_t *rgb = malloc(n * 3);
        if (!rgb)
                return -ENOMEM;
        int k = rsd_cmp_colorize(plane, n, scale, rgb);
        uint8_t *png = NULL;
        size_t len = 0;
        if (k == 0)
                k = rsd_png_encode_rgb8(rgb, w, h, 6, &png, &len);
        free(rgb);
        if (k < 0)
                return k;
        out->png = png;
        out->len = len;
        return 0;
}

typedef struct compare_out {
        rsd_scores_pool *pool;
        cJSON *per_scene, *maps_json;
        rsd_model_map *maps;
        int n_maps;
} compare_out;

static void compare_out_done(compare_out *o) {
        rsd_scores_pool_free(o->pool);
        cJSON_Delete(o->per_scene);
        cJSON_Delete(o->maps_json);
        for (int i = 0; i < o->n_maps; i++)
                free(o->maps[i].png);
        free(o->maps);
        memset(o, 0, sizeof(*o));
}

/* Scores the model on one scene: explicit prediction per pixel, M sampled frames for the
 * CRPS, then the measured frames streamed once (into the comparison and, when d is given,
 * into statistics for held-out likelihoods). Pixels with a proxy-GT depth are scored. */
static int scene_compare(rsd_job_ctx *c, const rsd_generator *gen, const rsd_noise_scene *sc, int n_samples,
                         compare_out *out, const rsd_fit_subsample *sub, rsd_fit_data *d, progress_span *prog) {
        const rsd_noise_model *m = gen->phys;
        size_t n = (size_t)sc->width * (size_t)sc->height;
        rsd_pixel_features *pf = malloc(n * sizeof(*pf));
        uint8_t *mask = malloc(n);
        uint16_t *z16 = malloc(n * sizeof(uint16_t));
        float *gen_m = gen->vae ? malloc(n * sizeof(float) * (size_t)n_samples) : NULL;
        rsd_cmp_pred pred = {0};
        rsd_cmp_samples smp = {0};
        rsd_cmp_acc acc = {0};
        rsd_cmp_result res = {0};
        rsd_stats_acc sacc = {0};
        rsd_cmp_params cp;
        bool have_acc = false, have_sacc = false, have_res = false;
        double fB = sc->cam.fx * sc->cam.baseline_m;
        int k;

        rsd_cmp_params_init(&cp);
        if (!pf || !mask || !z16 || (gen->vae && !gen_m) || rsd_cmp_pred_init(&pred, sc->width, sc->height) < 0 ||
            rsd_cmp_samples_init(&smp, sc->width, sc->height, n_samples) < 0) {
                k = rsd_job_fail(c, -ENOMEM, "out of memory");
                goto out;
        }
        for (size_t i = 0; i < n; i++) {
                rsd_fit_features_from_planes(&sc->feat, i, &pf[i]);
                mask[i] = sc->gt_m[i] > 0;
                if (!mask[i]) {
                        pf[i].z = 1;    /* not read: a pixel without GT samples to 0 */
                        continue;
                }
                rsd_pixel_pred pp;
                if (m && rsd_noise_model_predict(m, &sc->cam, &pf[i], -1, &pp) == 0) {
                        rsd_cmp_pred_set_pixel(&pred, i, &pp);
                        /* the likelihood's band split, so the score is the fit's (fit.h) */
                        rsd_effect_ctx ec = {.cam = &sc->cam, .f = &pf[i], .z = pf[i].z, .fB = fB, .d = fB / pf[i].z};
                        double q, v_in;
                        if (rsd_pixel_pred_band(&pp, &ec, RSD_FIT_BAND_PX, &q, &v_in) == 0)
                                rsd_cmp_pred_set_band(&pred, i, q, v_in);
                }
        }
        if (gen->vae) {
                /* no likelihood: the prediction is estimated from the generator's samples */
                k = rsd_vae_gen_frames(gen->vae, sc->gt_m, sc->color, sc->width, sc->height, n_samples,
                                       rsd_hash64((uint64_t)sc->id * 1000003u), gen_m);
                for (int j = 0; k == 0 && j < n_samples; j++)
                        k = rsd_cmp_samples_add_m(&smp, gen_m + (size_t)j * n);
                if (k < 0) {
                        k = rsd_job_fail(c, k, "scene %" PRId64 ": generating frames failed: %s", sc->id, strerror(-k));
                        goto out;
                }
                rsd_cmp_pred_done(&pred);
                if ((k = rsd_cmp_pred_from_samples(&smp, 0, &pred)) < 0 ||
                    (k = rsd_cmp_pred_band_from_samples(&smp, sc->gt_m, fB, RSD_FIT_BAND_PX, 0, &pred)) < 0) {
                        k = rsd_job_fail(c, k, "out of memory");
                        goto out;
                }
        }
        for (int j = 0; m && j < n_samples; j++) {
                /* seeded by scene and sample, so a comparison is reproducible */
                k = rsd_noise_model_sample(m, &sc->cam, sc->gt_m, pf, rsd_hash64((uint64_t)sc->id * 1000003u + (uint64_t)j),
                                           z16);
                if (k == 0)
                        k = rsd_cmp_samples_add_z16(&smp, z16, sc->cam.depth_scale);
                if (k < 0) {
                        k = rsd_job_fail(c, k, "scene %" PRId64 ": sampling the model failed: %s", sc->id, strerror(-k));
                        goto out;
                }
        }
        if ((k = rsd_cmp_samples_finish(&smp, &cp)) < 0 || (k = rsd_cmp_acc_init(&acc, &pred, &smp, mask, &cp)) < 0 ||
            (k = rsd_cmp_acc_set_reference(&acc, sc->gt_m, fB, RSD_FIT_BAND_PX)) < 0) {
                k = rsd_job_fail(c, k, "scene %" PRId64 ": cannot set up the comparison: %s", sc->id, strerror(-k));
                goto out;
        }
        have_acc = true;
        if (d) {
                if ((k = rsd_stats_acc_init(&sacc, sc->width, sc->height, sc->cam.depth_scale)) < 0) {
                        k = rsd_job_fail(c, k, "out of memory");
                        goto out;
                }
                have_sacc = true;
                if ((k = rsd_stats_acc_set_reference(&sacc, sc->gt_m, fB, RSD_FIT_BAND_PX)) < 0) {
                        k = rsd_job_fail(c, k, "out of memory");
                        goto out;
                }
        }
        frame_sink sink = {.prog = prog, .stats = d ? &sacc : NULL, .cmp = &acc, .depth_scale = sc->cam.depth_scale};
        k = rsd_noise_scene_frames(rsd_job_store(c), sc, on_frame, &sink);
        if (k < 0) {
                k = frames_failed(c, sc->id, k);
                goto out;
        }
        if ((k = rsd_cmp_finish(&acc, &sc->feat, &res)) < 0) {
                k = rsd_job_fail(c, k, "scene %" PRId64 ": scoring failed: %s", sc->id, strerror(-k));
                goto out;
        }
        have_res = true;
        if ((k = rsd_scores_pool_add(out->pool, &res)) < 0) {
                k = rsd_job_fail(c, k, "scene %" PRId64 ": cannot pool its scores", sc->id);
                goto out;
        }
        cJSON *e = cJSON_CreateObject();
        cJSON_AddNumberToObject(e, "scene", (double)sc->id);
        cJSON_AddItemToObject(e, "scores", rsd_cmp_scores_json(&res.all));
        cJSON_AddItemToArray(out->per_scene, e);

        /* error maps: where dropout and noise are over- (blue) or under-predicted (red) */
        rsd_model_map *t = realloc(out->maps, (size_t)(out->n_maps + 2) * sizeof(*t));
        if (!t) {
                k = rsd_job_fail(c, -ENOMEM, "out of memory");
                goto out;
        }
        out->maps = t;
        for (int which = 0; which < 2; which++) {
                rsd_model_map *mp = &out->maps[out->n_maps];
                double scale = which ? MAP_SCALE_NOISE : MAP_SCALE_DROPOUT;
                *mp = (rsd_model_map) {.scene_id = sc->id, .kind = which ? "noise" : "dropout"};
                k = map_png(which ? res.log_sigma_ratio : res.dropout_err, n, sc->width, sc->height, scale, mp);
                if (k < 0) {
                        k = rsd_job_fail(c, k, "scene %" PRId64 ": cannot draw its error map", sc->id);
                        goto out;
                }
                cJSON *mj = cJSON_CreateObject();
                cJSON_AddNumberToObject(mj, "scene", (double)sc->id);
                cJSON_AddStringToObject(mj, "kind", mp->kind);
                cJSON_AddNumberToObject(mj, "scale", scale);
                cJSON_AddStringToObject(mj, "quantity", which ? "ln(measured sigma / predicted sigma)"
                                                              : "measured - predicted dropout rate");
                cJSON_AddNumberToObject(mj, "image", out->n_maps);
                cJSON_AddNumberToObject(mj, "width", sc->width);
                cJSON_AddNumberToObject(mj, "height", sc->height);
                cJSON_AddItemToArray(out->maps_json, mj);
                out->n_maps++;
        }
        if (d) {
                rsd_stats st;
                char sid[32];
                snprintf(sid, sizeof(sid), "%" PRId64, sc->id);
                k = rsd_stats_finish(&sacc, sc->gt_m, NULL, &st);
                if (k == 0) {
                        k = rsd_fit_data_add_stats(d, sid, &sc->cam, &sc->feat, &st, sub);
                        rsd_stats_free(&st);
                }
                if (k < 0) {
                        k = rsd_job_fail(c, k, "scene %" PRId64 ": statistics: %s", sc->id, strerror(-k));
                        goto out;
                }
        }
        k = 0;
out:
        if (have_res)
                rsd_cmp_result_free(&res);
        if (have_acc)
                rsd_cmp_acc_done(&acc);
        if (have_sacc)
                rsd_stats_acc_done(&sacc);
        rsd_cmp_samples_done(&smp);
        rsd_cmp_pred_done(&pred);
        free(pf);
        free(mask);
        free(z16);
        free(gen_m);
        return k;
}

/* Compares the model on scenes ids[0..n); fills out. prog covers [base, base + span). */
static int compare_scenes(rsd_job_ctx *c, const rsd_generator *gen, const int64_t *ids, int n, int n_samples,
                          double base, double span, compare_out *out) {
        memset(out, 0, sizeof(*out));
        if (rsd_scores_pool_new(&out->pool) < 0)
                return rsd_job_fail(c, -ENOMEM, "out of memory");
        out->per_scene = cJSON_CreateArray();
        out->maps_json = cJSON_CreateArray();
        for (int i = 0; i < n; i++) {
                rsd_noise_scene sc;
                int k = scene_load(c, ids[i], gen->camera, &sc);
                if (k < 0)
                        return k;
                progress_span prog = {.c = c, .base = base + span * i / n, .span = span / n, .scene_id = sc.id,
                                      .what = "scoring", .n_kept = sc.n_kept};
                k = scene_compare(c, gen, &sc, n_samples, out, NULL, NULL, &prog);
                rsd_noise_scene_free(&sc);
                if (k < 0)
                        return k;
        }
        return 0;
}

static const char *gt_name(rsd_job_ctx *c);

static cJSON *comparison_json(rsd_job_ctx *c, const rsd_model_version *v, const int64_t *ids, int n,
                              int n_samples, const compare_out *o) {
        cJSON *r = cJSON_CreateObject();
        cJSON_AddStringToObject(r, "model", v->name);
        cJSON_AddNumberToObject(r, "version", v->version);
        cJSON_AddItemToObject(r, "scenes", ids_json(ids, n, NULL, false));
        cJSON_AddStringToObject(r, "space", "depth");
        cJSON_AddStringToObject(r, "gt", gt_name(c));
        cJSON_AddNumberToObject(r, "samples", n_samples);
        cJSON_AddItemToObject(r, "scores", rsd_scores_pool_scores_json(o->pool));
        cJSON_AddItemToObject(r, "per_scene", cJSON_Duplicate(o->per_scene, 1));
        cJSON_AddItemToObject(r, "calibration", rsd_scores_pool_calibration_json(o->pool));
        cJSON_AddItemToObject(r, "tables", rsd_scores_pool_tables_json(o->pool));
        cJSON_AddItemToObject(r, "maps", cJSON_Duplicate(o->maps_json, 1));
        return r;
}

/* ---- scene selection ---- */

/* Scenes of the job: "scenes" (explicit) or "label" or every processed scene. */
static int job_scenes(rsd_job_ctx *c, int64_t **ret, int *ret_n) {
        const cJSON *p = rsd_job_params(c);
        int n;
        int64_t *ids = param_ids(p, "scenes", &n);
        if (n < 0)
                return rsd_job_fail(c, -EINVAL, "\"scenes\" must be an array of scene ids");
        if (!ids) {
                const char *label = param_string(p, "label");
                int k = rsd_noise_scene_ids(rsd_job_store(c), label, &ids, &n);
                if (k < 0)
                        return rsd_job_fail(c, k, "cannot list scenes: %s", rsd_store_errmsg(rsd_job_store(c)));
                if (n == 0) {
                        free(ids);
                        return rsd_job_fail(c, -ENOENT, label ? "no processed scene has the label \"%s\""
                                                              : "no processed scene%s (rsdctl scene process)",
                                            label ? label : "");
                }
        }
        *ret = ids;
        *ret_n = n;
        return 0;
}

/* Deterministic split by scene (fit.h rsd_fit_split), "val_scenes" overriding it. */
static int job_split(rsd_job_ctx *c, const int64_t *ids, int n, double def_frac, bool *is_val) {
        const cJSON *p = rsd_job_params(c);
        char (*sid)[24] = calloc((size_t)n, sizeof(*sid));
        const char **names = calloc((size_t)n, sizeof(*names));
        int n_val = 0, k;
        int64_t *val = param_ids(p, "val_scenes", &n_val);
        const char **val_names = n_val > 0 ? calloc((size_t)n_val, sizeof(*val_names)) : NULL;
        char (*vid)[24] = n_val > 0 ? calloc((size_t)n_val, sizeof(*vid)) : NULL;
        if (!sid || !names || (n_val > 0 && (!val_names || !vid))) {
                k = rsd_job_fail(c, -ENOMEM, "out of memory");
                goto out;
        }
        if (n_val < 0) {
                k = rsd_job_fail(c, -EINVAL, "\"val_scenes\" must be an array of scene ids");
                goto out;
        }
        for (int i = 0; i < n; i++) {
                snprintf(sid[i], sizeof(sid[i]), "%" PRId64, ids[i]);
                names[i] = sid[i];
        }
        for (int i = 0; i < n_val; i++) {
                snprintf(vid[i], sizeof(vid[i]), "%" PRId64, val[i]);
                val_names[i] = vid[i];
        }
        k = rsd_fit_split(names, n, param_num(p, "val_fraction", def_frac), val_names, n_val, is_val);
        if (k == -ENOENT)
                k = rsd_job_fail(c, k, "a validation scene is not among the scenes of the fit");
        else if (k < 0)
                k = rsd_job_fail(c, k, "cannot split the scenes: validation scenes must leave at least one "
                                 "training scene and be listed once");
out:
        free(sid);
        free(names);
        free(val);
        free(val_names);
        free(vid);
        return k;
}

static int load_version(rsd_job_ctx *c, rsd_model_version *v, bool fitted) {
        const cJSON *p = rsd_job_params(c);
        const char *name = param_string(p, "model");
        int version = (int)param_num(p, "version", 0);
        int k = fitted && version == 0 ? rsd_model_fitted_load(rsd_job_store(c), name ? name : "", v)
                                       : rsd_model_version_load(rsd_job_store(c), name ? name : "", version, v);
        if (k == -ENOENT)
                return rsd_job_fail(c, k, fitted && !version ? "model \"%s\" has no fitted version (rsdctl model fit)"
                                                             : "model \"%s\" has no such version",
                                    name ? name : "");
        if (k < 0)
                return rsd_job_fail(c, k, "cannot read model \"%s\": %s", name ? name : "",
                                    rsd_store_errmsg(rsd_job_store(c)));
        return 0;
}

/* ---- model_fit ---- */

int rsd_model_fit_run(rsd_job_ctx *c) {
        const cJSON *p = rsd_job_params(c);
        rsd_model_version v;
        rsd_noise_model *m = NULL;
        rsd_fit_data d = {0};
        rsd_fit_result fr = {0};
        compare_out co = {0};
        int64_t *ids = NULL, *val_ids = NULL;
        bool *is_val = NULL, have_fr = false;
        int n = 0, n_val = 0, k;
        double t0 = (rsd_now_usec() / 1000.0);

        if ((k = load_version(c, &v, false)) < 0)
                return k;
        if (strcmp(v.kind, "vae") == 0) {
                k = rsd_job_fail(c, -EINVAL, "model \"%s\" is a VAE: it is trained (rsdctl train start), not fitted",
                                 v.name);
                goto out;
        }
        if ((k = rsd_model_build(&v, &m)) < 0) {
                k = rsd_job_fail(c, k, "model \"%s\" version %d cannot be built: %s", v.name, v.version, strerror(-k));
                goto out;
        }
        if ((k = job_scenes(c, &ids, &n)) < 0)
                goto out;
        is_val = calloc((size_t)n, sizeof(*is_val));
        val_ids = calloc((size_t)n, sizeof(*val_ids));
        if (!is_val || !val_ids) {
                k = rsd_job_fail(c, -ENOMEM, "out of memory");
                goto out;
        }
        if ((k = job_split(c, ids, n, RSD_MODEL_FIT_VAL_FRACTION, is_val)) < 0)
                goto out;
        for (int i = 0; i < n; i++)
                if (is_val[i])
                        val_ids[n_val++] = ids[i];

        rsd_fit_subsample sub;
        rsd_fit_subsample_init(&sub);
        sub.max_pixels = (size_t)param_num(p, "max_pixels", DEFAULT_MAX_PIXELS);
        int n_train = n - n_val, done = 0;
        /* reading the training scenes ~50%, fitting ~20%, held-out scoring ~30% */
        for (int i = 0; i < n; i++) {
                if (is_val[i])
                        continue;
                rsd_noise_scene sc;
                if ((k = scene_load(c, ids[i], v.camera, &sc)) < 0)
                        goto out;
                progress_span prog = {.c = c, .base = 0.5 * done / n_train, .span = 0.5 / n_train, .scene_id = sc.id,
                                      .what = "reading frames", .n_kept = sc.n_kept};
                k = scene_fit_data(c, &sc, &sub, &d, &prog);
                rsd_noise_scene_free(&sc);
                if (k < 0)
                        goto out;
                done++;
        }
        rsd_job_progress(c, 0.5, "fitting", 0);
        rsd_fit_options fo;
        rsd_fit_options_init(&fo);
        if ((k = rsd_fit_model(m, &d, &fo, &fr)) < 0) {
                k = rsd_job_fail(c, k, "the fit failed: %s", strerror(-k));
                goto out;
        }
        have_fr = true;
        if (rsd_job_cancelled(c)) {
                k = rsd_job_fail(c, -ECANCELED, "cancelled");
                goto out;
        }
        int n_samples = (int)param_num(p, "samples", DEFAULT_SAMPLES);
        rsd_generator gen = {.phys = m, .camera = v.camera};
        if (n_val > 0 && (k = compare_scenes(c, &gen, val_ids, n_val, n_samples, 0.7, 0.3, &co)) < 0)
                goto out;

        cJSON *fit = cJSON_CreateObject();
        cJSON_AddItemToObject(fit, "train_scenes", ids_json(ids, n, is_val, false));
        cJSON_AddItemToObject(fit, "val_scenes", ids_json(ids, n, is_val, true));
        cJSON_AddNumberToObject(fit, "from_version", v.version);
        cJSON_AddNumberToObject(fit, "nll_start", fr.start.per_frame);
        cJSON_AddNumberToObject(fit, "nll_best", fr.best.per_frame);
        cJSON_AddNumberToObject(fit, "pixels", (double)fr.best.n_pixels);
        cJSON_AddNumberToObject(fit, "pixel_frames", fr.best.n_pixel_frames);
        cJSON_AddNumberToObject(fit, "max_pixels_per_scene", (double)sub.max_pixels);
        cJSON_AddStringToObject(fit, "gt", gt_name(c));
        cJSON_AddBoolToObject(fit, "converged", fr.converged);
        cJSON_AddBoolToObject(fit, "marginal_ci", fr.marginal);
        cJSON_AddNumberToObject(fit, "sweeps", fr.iterations);
        cJSON_AddNumberToObject(fit, "evaluations", fr.evaluations);
        cJSON_AddNumberToObject(fit, "seconds", ((rsd_now_usec() / 1000.0) - t0) / 1000.0);
        cJSON *params = rsd_model_params_json(m, &fr);
        cJSON *scores = n_val > 0 ? rsd_scores_pool_scores_json(co.pool) : NULL;
        int new_version = 0;
        k = rsd_model_version_add(rsd_job_store(c), v.model_id, v.version, "fit", v.effects, params, true, fit, scores,
                                  &new_version);
        if (k == 0 && n_val > 0) {
                rsd_model_version nv = v;
                nv.version = new_version;
                cJSON *cmp = comparison_json(c, &nv, val_ids, n_val, n_samples, &co);
                k = rsd_model_result_save(rsd_job_store(c), v.model_id, new_version, "comparison", rsd_job_id(c), cmp,
                                          co.maps, co.n_maps, NULL);
                cJSON_Delete(cmp);
        }
        if (k < 0) {
                cJSON_Delete(fit);
                cJSON_Delete(params);
                cJSON_Delete(scores);
                k = rsd_job_fail(c, k, "cannot store the fitted model: %s", rsd_store_errmsg(rsd_job_store(c)));
                goto out;
        }
        cJSON *res = cJSON_CreateObject();
        cJSON_AddStringToObject(res, "model", v.name);
        cJSON_AddNumberToObject(res, "version", new_version);
        cJSON_AddNumberToObject(res, "from_version", v.version);
        cJSON_AddItemToObject(res, "params", params);
        cJSON_AddItemToObject(res, "fit", fit);
        cJSON_AddItemToObject(res, "scores", scores ? scores : cJSON_CreateNull());
        rsd_job_set_result(c, res);
        k = 0;
out:
        compare_out_done(&co);
        if (have_fr)
                rsd_fit_result_done(&fr);
        rsd_fit_data_done(&d);
        rsd_noise_model_free(m);
        rsd_model_version_done(&v);
        free(ids);
        free(val_ids);
        free(is_val);
        return k;
}

/* ---- model_compare ---- */

/* The scenes a comparison defaults to: the version's held-out scenes, else all processed. */
static int compare_scenes_default(rsd_job_ctx *c, const rsd_model_version *v, int64_t **ids, int *n) {
        const cJSON *p = rsd_job_params(c);
        if (cJSON_GetObjectItemCaseSensitive(p, "scenes") || cJSON_GetObjectItemCaseSensitive(p, "label") || !v->fit)
                return job_scenes(c, ids, n);
        *ids = param_ids(v->fit, "val_scenes", n);
        if (*n <= 0 || !*ids) {
                free(*ids);
                return job_scenes(c, ids, n);
        }
        return 0;
}

/* The generator of a version: its physical model, or its VAE's decoder. */
static int generator_open(rsd_job_ctx *c, const rsd_model_version *v, int n_samples, rsd_generator *g) {
        memset(g, 0, sizeof(*g));
        g->camera = v->camera;
        int k;
        if (strcmp(v->kind, "vae") != 0) {
                rsd_noise_model *m = NULL;
                if ((k = rsd_model_build(v, &m)) < 0)
                        return rsd_job_fail(c, k, "model \"%s\" version %d cannot be built", v->name, v->version);
                g->phys = m;
                return 0;
        }
        uint8_t *w = NULL;
        size_t len = 0;
        char err[256] = "";
        if ((k = rsd_model_vae_weights(rsd_job_store(c), v->model_id, v->version, &w, &len)) < 0)
                return rsd_job_fail(c, k, "model \"%s\" version %d: cannot read its weights: %s", v->name, v->version,
                                    k == -ENOENT ? "none stored" : rsd_store_errmsg(rsd_job_store(c)));
        k = rsd_vae_gen_new(w, len, n_samples < 8 ? n_samples : 8, &g->vae, err, sizeof(err));
        free(w);
        if (k < 0)
                return rsd_job_fail(c, k, "model \"%s\" version %d: its weights do not load: %s", v->name, v->version,
                                    err);
        return 0;
}

void rsd_generator_close(rsd_generator *g) {
        rsd_noise_model_free((rsd_noise_model *)g->phys);
        rsd_vae_gen_free(g->vae);
        memset(g, 0, sizeof(*g));
}

/* Scores a version on scenes, stores the comparison; *ret_cmp (may be NULL) gets its JSON. */
static int score_version(rsd_job_ctx *c, const rsd_generator *gen, const rsd_model_version *v, const int64_t *ids,
                         int n, int n_samples, double base, double span, int64_t *ret_rid, cJSON **ret_cmp) {
        compare_out co = {0};
        int k = compare_scenes(c, gen, ids, n, n_samples, base, span, &co);
        if (k < 0) {
                compare_out_done(&co);
                return k;
        }
        cJSON *cmp = comparison_json(c, v, ids, n, n_samples, &co);
        k = rsd_model_result_save(rsd_job_store(c), v->model_id, v->version, "comparison", rsd_job_id(c), cmp, co.maps,
                                  co.n_maps, ret_rid);
        compare_out_done(&co);
        if (k < 0) {
                cJSON_Delete(cmp);
                return rsd_job_fail(c, k, "cannot store the comparison: %s", rsd_store_errmsg(rsd_job_store(c)));
        }
        if (ret_cmp)
                *ret_cmp = cmp;
        else
                cJSON_Delete(cmp);
        return 0;
}

int rsd_model_score_version(rsd_job_ctx *c, const rsd_model_version *v, const int64_t *ids, int n, int n_samples,
                            double base, double span, cJSON **ret_scores) {
        rsd_generator gen;
        cJSON *cmp = NULL;
        int k = generator_open(c, v, n_samples, &gen);
        if (k < 0)
                return k;
        k = score_version(c, &gen, v, ids, n, n_samples, base, span, NULL, &cmp);
        rsd_generator_close(&gen);
        if (k < 0)
                return k;
        *ret_scores = cJSON_DetachItemFromObjectCaseSensitive(cmp, "scores");
        cJSON_Delete(cmp);
        return 0;
}

int rsd_model_compare_run(rsd_job_ctx *c) {
        const cJSON *p = rsd_job_params(c);
        rsd_model_version v;
        rsd_generator gen = {0};
        int64_t *ids = NULL;
        int n = 0, k;

        if ((k = load_version(c, &v, false)) < 0)
                return k;
        int n_samples = (int)param_num(p, "samples", DEFAULT_SAMPLES);
        if ((k = generator_open(c, &v, n_samples, &gen)) < 0)
                goto out;
        /* an unfitted version made by add-effect is scored on its parent's held-out scenes */
        if (!v.fit && v.parent > 0) {
                rsd_model_version pv;
                if (rsd_model_fitted_load(rsd_job_store(c), v.name, &pv) == 0) {
                        v.fit = pv.fit;
                        pv.fit = NULL;
                        rsd_model_version_done(&pv);
                }
        }
        if ((k = compare_scenes_default(c, &v, &ids, &n)) < 0)
                goto out;
        cJSON *cmp = NULL;
        int64_t rid = 0;
        if ((k = score_version(c, &gen, &v, ids, n, n_samples, 0, 1, &rid, &cmp)) < 0)
                goto out;
        /* the job's result is the summary; tables and maps come with model.result */
        cJSON_DeleteItemFromObject(cmp, "tables");
        cJSON_AddNumberToObject(cmp, "result_id", (double)rid);
        rsd_job_set_result(c, cmp);
        k = 0;
out:
        rsd_generator_close(&gen);
        rsd_model_version_done(&v);
        free(ids);
        return k;
}

/* ---- for other jobs (vae_train) ---- */

int rsd_model_job_scenes(rsd_job_ctx *c, int64_t **ret, int *ret_n) {
        return job_scenes(c, ret, ret_n);
}

int rsd_model_job_split(rsd_job_ctx *c, const int64_t *ids, int n, double def_frac, bool *is_val) {
        return job_split(c, ids, n, def_frac, is_val);
}

int rsd_model_job_scene_load(rsd_job_ctx *c, int64_t id, rsd_noise_camera_kind kind, rsd_noise_scene *sc) {
        return scene_load(c, id, kind, sc);
}

/* ---- model_diagnose ---- */

static void num_or_null(cJSON *o, const char *k, double v) {
        if (isfinite(v))
                cJSON_AddNumberToObject(o, k, v);
        else
                cJSON_AddNullToObject(o, k);
}

static cJSON *fit_params_json(const rsd_fit_param *p, int n) {
        cJSON *a = cJSON_CreateArray();
        for (int i = 0; i < n; i++) {
                cJSON *o = cJSON_CreateObject();
                cJSON_AddStringToObject(o, "name", p[i].name);
                num_or_null(o, "value", p[i].value);
                num_or_null(o, "ci_lo", p[i].ci_lo);
                num_or_null(o, "ci_hi", p[i].ci_hi);
                num_or_null(o, "se", p[i].se);
                cJSON_AddBoolToObject(o, "at_bound", p[i].at_bound);
                cJSON_AddItemToArray(a, o);
        }
        return a;
}

static cJSON *curve_json(const rsd_diag_curve *cv) {
        cJSON *o = cJSON_CreateObject();
        cJSON_AddStringToObject(o, "feature", cv->name ? cv->name : "");
        cJSON_AddStringToObject(o, "unit", cv->unit ? cv->unit : "");
        cJSON_AddBoolToObject(o, "categorical", cv->categorical);
        cJSON *bins = cJSON_AddArrayToObject(o, "bins");
        for (int b = 0; b < cv->n_bins; b++) {
                const rsd_diag_bin *x = &cv->bins[b];
                cJSON *e = cJSON_CreateObject();
                num_or_null(e, "lo", x->lo);
                num_or_null(e, "hi", x->hi);
                cJSON_AddNumberToObject(e, "pixels", (double)x->pixels);
                cJSON_AddNumberToObject(e, "frames", x->frames);
                num_or_null(e, "obs_dropout", x->dropout_obs);
                num_or_null(e, "pred_base", x->p_base);
                num_or_null(e, "pred_candidate", x->p_cand);
                num_or_null(e, "obs_sigma_m", x->sigma_obs);
                num_or_null(e, "sigma_base", x->sigma_base);
                num_or_null(e, "sigma_candidate", x->sigma_cand);
                num_or_null(e, "excess_share", x->excess_share);
                num_or_null(e, "gain", x->gain);
                num_or_null(e, "gain_share", x->gain_share);
                cJSON_AddItemToArray(bins, e);
        }
        return o;
}

static cJSON *diagnosis_json(rsd_job_ctx *c, const rsd_model_version *v, const rsd_diag_result *dr, const int64_t *ids, int n,
                             const bool *is_val) {
        cJSON *r = cJSON_CreateObject();
        char sig[1024];
        cJSON_AddStringToObject(r, "model", v->name);
        cJSON_AddNumberToObject(r, "version", v->version);
        cJSON_AddStringToObject(r, "metric", "held-out excess NLL (the score of model.fit and model.compare), nats per pixel-frame");
        cJSON_AddStringToObject(r, "gt", gt_name(c));
        cJSON_AddItemToObject(r, "train_scenes", ids_json(ids, n, is_val, false));
        cJSON_AddItemToObject(r, "val_scenes", ids_json(ids, n, is_val, true));
        num_or_null(r, "base_nll", dr->base_val.per_frame);
        num_or_null(r, "base_excess", dr->base_excess);
        cJSON_AddNumberToObject(r, "val_pixels", (double)dr->val_pixels);
        cJSON_AddNumberToObject(r, "val_frames", dr->val_frames);
        if (dr->verdict_effect)
                cJSON_AddStringToObject(r, "verdict", dr->verdict_effect);
        else
                cJSON_AddNullToObject(r, "verdict");
        snprintf(sig, sizeof(sig),
                 "a candidate is significant when (1) the 2.5%% quantile of its gain over %d two-stage bootstrap "
                 "resamples (the %d held-out scenes, then %dx%d px tiles within them) is above 0, (2) its gain is at "
                 "least max(%.3g, %.3g x the model's excess %.4g) nats per pixel-frame, (3) it still gains without "
                 "the held-out scene where it gains most, and (4) none of its parameters sits at a bound; the verdict "
                 "is the best-ranked significant candidate",
                 dr->n_boot, dr->n_val_scenes, dr->tile, dr->tile, dr->min_gain, dr->min_rel_gain, dr->base_excess);
        cJSON_AddStringToObject(r, "significance", sig);
        cJSON_AddNumberToObject(r, "min_rel_gain", dr->min_rel_gain);
        cJSON_AddNumberToObject(r, "val_scene_count", dr->n_val_scenes);
        cJSON_AddNumberToObject(r, "min_gain", dr->min_gain);
        cJSON *cands = cJSON_AddArrayToObject(r, "candidates");
        for (int i = 0; i < dr->n_candidates; i++) {
                const rsd_diag_candidate *x = &dr->candidates[i];
                const rsd_effect_desc *desc = NULL;
                cJSON *e = cJSON_CreateObject();
                cJSON_AddStringToObject(e, "effect", x->effect);
                if (rsd_effect_lookup(x->effect, &desc) == 0)
                        cJSON_AddStringToObject(e, "cause", desc->cause);
                cJSON_AddNumberToObject(e, "rank", x->rank);
                if (x->rc < 0) {
                        cJSON_AddStringToObject(e, "error", strerror(-x->rc));
                        cJSON_AddBoolToObject(e, "significant", false);
                        cJSON_AddStringToObject(e, "reason", "its fit failed");
                        cJSON_AddItemToArray(cands, e);
                        continue;
                }
                num_or_null(e, "gain", x->gain);
                num_or_null(e, "gain_se", x->gain_se);
                num_or_null(e, "gain_lo", x->gain_lo95);
                cJSON_AddBoolToObject(e, "significant", x->significant);
                if (x->reason)
                        cJSON_AddStringToObject(e, "reason", x->reason);
                else
                        cJSON_AddNullToObject(e, "reason");
                num_or_null(e, "min_gain", x->min_gain);
                num_or_null(e, "gain_without_best_scene", x->gain_without_best);
                num_or_null(e, "gain_best_scene", x->gain_best_scene);
                cJSON_AddNumberToObject(e, "scenes_gaining", x->scenes_gaining);
                cJSON_AddBoolToObject(e, "at_bound", x->at_bound);
                num_or_null(e, "nll", x->val.per_frame);
                num_or_null(e, "fit_seconds", x->fit_seconds);
                cJSON_AddBoolToObject(e, "fit_converged", x->fit_converged);
                cJSON_AddItemToObject(e, "params", fit_params_json(x->params, x->n_params));
                cJSON_AddItemToObject(e, "evidence", curve_json(&x->curve));
                cJSON_AddItemToArray(cands, e);
        }
        cJSON_AddStringToObject(r, "structure_model", dr->structure_model ? dr->structure_model : "base");
        num_or_null(r, "structure_excess", dr->structure_excess);
        cJSON *un = cJSON_AddArrayToObject(r, "unexplained");
        for (int i = 0; i < dr->n_structure; i++) {
                const rsd_diag_structure *st = &dr->structure[i];
                cJSON *e = cJSON_CreateObject();
                cJSON_AddStringToObject(e, "feature", st->name ? st->name : "");
                cJSON_AddStringToObject(e, "unit", st->unit ? st->unit : "");
                num_or_null(e, "concentration", st->concentration);
                num_or_null(e, "share_gap", st->share_gap);
                cJSON_AddNumberToObject(e, "worst_bin", st->worst_bin);
                cJSON *bins = cJSON_AddArrayToObject(e, "bins");
                for (int b = 0; b < st->n_bins; b++) {
                        const rsd_diag_sbin *x = &st->bins[b];
                        cJSON *o = cJSON_CreateObject();
                        num_or_null(o, "lo", x->lo);
                        num_or_null(o, "hi", x->hi);
                        cJSON_AddNumberToObject(o, "pixels", (double)x->pixels);
                        cJSON_AddNumberToObject(o, "frames", x->frames);
                        num_or_null(o, "frame_share", x->frame_share);
                        num_or_null(o, "excess_per_frame", x->excess_per_frame);
                        num_or_null(o, "excess_share", x->excess_share);
                        num_or_null(o, "obs_dropout", x->dropout_obs);
                        num_or_null(o, "pred_dropout", x->dropout_pred);
                        num_or_null(o, "obs_sigma_m", x->sigma_obs);
                        num_or_null(o, "pred_sigma_m", x->sigma_pred);
                        cJSON_AddItemToArray(bins, o);
                }
                cJSON_AddItemToArray(un, e);
        }
        return r;
}

int rsd_model_diagnose_run(rsd_job_ctx *c) {
        const cJSON *p = rsd_job_params(c);
        rsd_model_version v;
        rsd_noise_model *base = NULL;
        rsd_fit_data d = {0};
        rsd_diag_result dr;
        bool have_dr = false;
        int64_t *train = NULL, *val = NULL, *ids = NULL;
        bool *is_val = NULL;
        const char **cand = NULL;
        int n_train = 0, n_val = 0, k;

        if ((k = load_version(c, &v, true)) < 0)
                return k;
        if (strcmp(v.kind, "vae") == 0) {
                k = rsd_job_fail(c, -EINVAL, "model \"%s\" is a VAE: diagnosis adds physical effects to a physical "
                                 "model (compare the VAE with rsdctl model compare)", v.name);
                goto out;
        }
        if (!v.fitted || !v.fit) {
                k = rsd_job_fail(c, -EINVAL, "model \"%s\" version %d is not fitted (rsdctl model fit)", v.name,
                                 v.version);
                goto out;
        }
        if ((k = rsd_model_build(&v, &base)) < 0) {
                k = rsd_job_fail(c, k, "model \"%s\" version %d cannot be built", v.name, v.version);
                goto out;
        }
        train = param_ids(v.fit, "train_scenes", &n_train);
        val = param_ids(v.fit, "val_scenes", &n_val);
        if (n_train <= 0 || n_val <= 0) {
                k = rsd_job_fail(c, -EINVAL, "model \"%s\" version %d was fitted without held-out scenes; fit it on "
                                 "two or more scenes", v.name, v.version);
                goto out;
        }
        int n = n_train + n_val;
        ids = calloc((size_t)n, sizeof(*ids));
        is_val = calloc((size_t)n, sizeof(*is_val));
        if (!ids || !is_val) {
                k = rsd_job_fail(c, -ENOMEM, "out of memory");
                goto out;
        }
        for (int i = 0; i < n; i++) {
                ids[i] = i < n_train ? train[i] : val[i - n_train];
                is_val[i] = i >= n_train;
        }
        rsd_fit_subsample sub;
        rsd_fit_subsample_init(&sub);
        sub.max_pixels = (size_t)param_num(p, "max_pixels", param_num(v.fit, "max_pixels_per_scene",
                                                                       DEFAULT_MAX_PIXELS));
        /* reading the scenes ~40%, the candidate fits the rest */
        for (int i = 0; i < n; i++) {
                rsd_noise_scene sc;
                if ((k = scene_load(c, ids[i], v.camera, &sc)) < 0)
                        goto out;
                progress_span prog = {.c = c, .base = 0.4 * i / n, .span = 0.4 / n, .scene_id = sc.id,
                                      .what = "reading frames", .n_kept = sc.n_kept};
                k = scene_fit_data(c, &sc, &sub, &d, &prog);
                rsd_noise_scene_free(&sc);
                if (k < 0)
                        goto out;
        }
        rsd_diag_options o;
        rsd_diag_options_init(&o);
        o.is_val = is_val;
        const cJSON *ca = cJSON_GetObjectItemCaseSensitive(p, "candidates"), *e;
        if (cJSON_IsArray(ca) && cJSON_GetArraySize(ca) > 0) {
                cand = calloc((size_t)cJSON_GetArraySize(ca), sizeof(*cand));
                if (!cand) {
                        k = rsd_job_fail(c, -ENOMEM, "out of memory");
                        goto out;
                }
                cJSON_ArrayForEach(e, ca)
                        if (cJSON_IsString(e))
                                cand[o.n_candidates++] = e->valuestring;
                o.candidates = cand;
        }
        rsd_job_progress(c, 0.4, "fitting the candidate effects", 0);
        k = rsd_diagnose(base, &d, &o, &dr);
        if (k < 0) {
                k = rsd_job_fail(c, k, "the diagnosis failed: %s", k == -ENOENT ? "an unknown candidate effect"
                                                                                 : strerror(-k));
                goto out;
        }
        have_dr = true;
        if (rsd_job_cancelled(c)) {
                k = rsd_job_fail(c, -ECANCELED, "cancelled");
                goto out;
        }
        cJSON *res = diagnosis_json(c, &v, &dr, ids, n, is_val);
        k = rsd_model_result_save(rsd_job_store(c), v.model_id, v.version, "diagnosis", rsd_job_id(c), res, NULL, 0,
                                  NULL);
        if (k < 0) {
                cJSON_Delete(res);
                k = rsd_job_fail(c, k, "cannot store the diagnosis: %s", rsd_store_errmsg(rsd_job_store(c)));
                goto out;
        }
        rsd_job_set_result(c, res);
        k = 0;
out:
        if (have_dr)
                rsd_diag_result_free(&dr);
        rsd_fit_data_done(&d);
        rsd_noise_model_free(base);
        rsd_model_version_done(&v);
        free(train);
        free(val);
        free(ids);
        free(is_val);
        free(cand);
        return k;
}
