#include "daemon/model/model_rpc.h"

#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "common/util.h"
#include "daemon/jobs/jobs.h"
#include "daemon/model/model_store.h"
#include "daemon/noise/effects.h"
#include "daemon/noise/features.h"
#include "daemon/rpc.h"
#include "proto/errors.h"

static int get_name(rsd_reply *r, const cJSON *params, const char **name) {
        if (rsd_rpc_param_str(r, params, "name", RSD_MODEL_NAME_MAX, name) < 0)
                return r->error_code;
        if (!*name)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "missing parameter \"name\"");
        if (!rsd_model_name_valid(*name))
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "model names are 1-64 letters, digits, '_', '.' "
                                       "or '-', not starting with '-' or '.'");
        return 0;
}

static int model_error(rsd_daemon *d, rsd_reply *r, int k, const char *name, int version) {
        if (k == -ENOENT && version > 0)
                return rsd_reply_error(r, RSD_RPC_NOT_FOUND, "model \"%s\" has no version %d", name, version);
        if (k == -ENOENT)
                return rsd_reply_error(r, RSD_RPC_NOT_FOUND, "no model \"%s\" (rsdctl model list)", name);
        return rsd_rpc_storage_error(d, r, k, "cannot read the model");
}

static cJSON *feature_names(unsigned bits) {
        static const char *const names[] = {"z", "theta", "theta_xy", "edge_dist", "near_edge", "visible_right",
                                            "projector_lit", "luma", "ir", "texture", "highlight", "uv", "border",
                                            "gt_measured"};
        cJSON *a = cJSON_CreateArray();
        for (size_t i = 0; i < RSD_ARRAY_SIZE(names); i++)
                if (bits & (1u << i))
                        cJSON_AddItemToArray(a, cJSON_CreateString(names[i]));
        return a;
}

int rsd_rpc_model_effects(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        const char *cam_s;
        rsd_noise_camera_kind cam = RSD_NOISE_D435;
        (void)d;
        (void)c;
        if (rsd_rpc_param_str(r, params, "camera", 8, &cam_s) < 0)
                return r->error_code;
        if (cam_s && rsd_noise_camera_kind_parse(cam_s, &cam) < 0)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"camera\" must be D415 or D435");
        r->result = cJSON_CreateObject();
        cJSON_AddStringToObject(r->result, "camera", rsd_noise_camera_kind_name(cam));
        cJSON *def = cJSON_AddArrayToObject(r->result, "default_effects");
        rsd_noise_model *m;
        if (rsd_noise_model_new_from_list(cam, "default", &m) == 0) {
                for (int i = 0; i < rsd_noise_model_n_effects(m); i++)
                        cJSON_AddItemToArray(def, cJSON_CreateString(rsd_noise_model_effect(m, i)->id));
                rsd_noise_model_free(m);
        }
        cJSON *a = cJSON_AddArrayToObject(r->result, "effects");
        for (int i = 0; i < rsd_effect_count(); i++) {
                const rsd_effect_desc *e = rsd_effect_at(i);
                cJSON *o = cJSON_CreateObject();
                cJSON_AddStringToObject(o, "id", e->id);
                cJSON_AddStringToObject(o, "cause", e->cause);
                cJSON_AddStringToObject(o, "status", e->status ? e->status : "");
                cJSON_AddBoolToObject(o, "baseline", e->baseline);
                cJSON_AddItemToObject(o, "features", feature_names(e->features));
                cJSON *ch = cJSON_AddArrayToObject(o, "channels");
                if (e->channels & RSD_CHANNEL_DROPOUT)
                        cJSON_AddItemToArray(ch, cJSON_CreateString("dropout"));
                if (e->channels & RSD_CHANNEL_NOISE)
                        cJSON_AddItemToArray(ch, cJSON_CreateString("noise"));
                if (e->channels & RSD_CHANNEL_BIAS)
                        cJSON_AddItemToArray(ch, cJSON_CreateString("bias"));
                if (e->channels & RSD_CHANNEL_MIXTURE)
                        cJSON_AddItemToArray(ch, cJSON_CreateString("mixture"));
                cJSON *ps = cJSON_AddArrayToObject(o, "params");
                for (int j = 0; j < e->n_params; j++) {
                        const rsd_effect_param *p = &e->params[j];
                        cJSON *q = cJSON_CreateObject();
                        cJSON_AddStringToObject(q, "name", p->name);
                        cJSON_AddStringToObject(q, "unit", p->unit);
                        cJSON_AddNumberToObject(q, "default", p->def[cam]);
                        cJSON_AddNumberToObject(q, "lo", p->lo[cam]);
                        cJSON_AddNumberToObject(q, "hi", p->hi[cam]);
                        cJSON_AddStringToObject(q, "doc", p->doc);
                        cJSON_AddItemToArray(ps, q);
                }
                cJSON_AddItemToArray(a, o);
        }
        return 0;
}

static int reply_version(rsd_daemon *d, rsd_reply *r, const char *name, int version) {
        rsd_model_version v;
        int k = rsd_model_version_load(d->store, name, version, &v);
        if (k < 0)
                return model_error(d, r, k, name, version);
        r->result = rsd_model_version_json(&v);
        rsd_model_version_done(&v);
        return 0;
}

/* "effects": an array of ids or one "id,id" string, into a comma list (malloc'd). */
static int effects_param(rsd_reply *r, const cJSON *params, char **ret) {
        const cJSON *v = cJSON_GetObjectItemCaseSensitive(params, "effects"), *e;
        *ret = NULL;
        if (!v || cJSON_IsNull(v))
                return 0;
        if (cJSON_IsString(v)) {
                *ret = strdup(v->valuestring);
                return *ret ? 0 : rsd_reply_error(r, RSD_RPC_INTERNAL_ERROR, "out of memory");
        }
        if (!cJSON_IsArray(v))
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"effects\" must be an array of effect ids");
        size_t cap = 1;
        cJSON_ArrayForEach(e, v) {
                if (!cJSON_IsString(e) || strchr(e->valuestring, ','))
                        return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"effects\" must be an array of "
                                               "effect ids");
                cap += strlen(e->valuestring) + 1;
        }
        char *s = calloc(1, cap);
        if (!s)
                return rsd_reply_error(r, RSD_RPC_INTERNAL_ERROR, "out of memory");
        cJSON_ArrayForEach(e, v) {
                if (*s)
                        strcat(s, ",");
                strcat(s, e->valuestring);
        }
        *ret = s;
        return 0;
}

static int effects_error(rsd_reply *r, int k, const char *list) {
        if (k == -ENOENT)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "unknown effect in \"%s\" (model.effects lists them)",
                                       list);
        if (k == -EEXIST)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "an effect is listed twice in \"%s\"", list);
        return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "malformed effect list \"%s\"", list);
}

int rsd_rpc_model_create(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        const char *name, *cam_s;
        char *effects = NULL;
        rsd_noise_camera_kind cam = RSD_NOISE_D435;
        (void)c;
        if (get_name(r, params, &name) < 0 || rsd_rpc_param_str(r, params, "camera", 8, &cam_s) < 0 ||
            effects_param(r, params, &effects) < 0)
                return r->error_code;
        if (cam_s && rsd_noise_camera_kind_parse(cam_s, &cam) < 0) {
                free(effects);
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"camera\" must be D415 or D435");
        }
        const char *list = effects ? effects : "default";
        const cJSON *pv = cJSON_GetObjectItemCaseSensitive(params, "params");
        if (pv && !cJSON_IsNull(pv) && !cJSON_IsObject(pv)) {
                free(effects);
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"params\" must be an object "
                                       "{\"effect.param\": value}");
        }
        /* tell a bad effect list from a bad parameter before creating anything */
        rsd_noise_model *probe;
        int k = rsd_noise_model_new_from_list(cam, list, &probe);
        if (k < 0) {
                k = effects_error(r, k, list);
                free(effects);
                return k;
        }
        rsd_noise_model_free(probe);
        k = rsd_model_create(d->store, name, cam, list, cJSON_IsObject(pv) ? pv : NULL);
        if (k == -EEXIST)
                k = rsd_reply_error(r, RSD_RPC_INVALID_STATE, "a model named \"%s\" exists already", name);
        else if (k == -ENOENT)
                k = rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "\"params\" names a parameter the effects do not "
                                    "have (model.effects lists them)");
        else if (k == -ERANGE)
                k = rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "a value in \"params\" is not a number within the "
                                    "parameter's bounds");
        else if (k < 0)
                k = rsd_rpc_storage_error(d, r, k, "cannot create the model");
        else
                k = reply_version(d, r, name, 0);
        free(effects);
        return k;
}

int rsd_rpc_model_list(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        (void)c;
        (void)params;
        int k = rsd_model_list_json(d->store, &r->result);
        return k < 0 ? rsd_rpc_storage_error(d, r, k, "cannot list models") : 0;
}

int rsd_rpc_model_get(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        const char *name;
        int64_t version;
        (void)c;
        if (get_name(r, params, &name) < 0 ||
            rsd_rpc_param_int(r, params, "version", false, 0, 1, 1000000, &version) < 0)
                return r->error_code;
        return reply_version(d, r, name, (int)version);
}

int rsd_rpc_model_delete(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        const char *name;
        (void)c;
        if (get_name(r, params, &name) < 0)
                return r->error_code;
        int k = rsd_model_delete(d->store, name);
        if (k < 0)
                return model_error(d, r, k, name, 0);
        r->result = cJSON_CreateObject();
        cJSON_AddStringToObject(r->result, "name", name);
        cJSON_AddBoolToObject(r->result, "deleted", true);
        return 0;
}

/* add-effect / remove-effect: a new, unfitted version from the newest one, parameters
 * carried over by name (the new effect at its camera defaults). */
static int change_effect(rsd_daemon *d, const cJSON *params, rsd_reply *r, bool add) {
        const char *name, *effect;
        const rsd_effect_desc *desc;
        rsd_model_version v;
        if (get_name(r, params, &name) < 0 || rsd_rpc_param_str(r, params, "effect", 64, &effect) < 0)
                return r->error_code;
        if (!effect)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "missing parameter \"effect\"");
        if (rsd_effect_lookup(effect, &desc) < 0)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "no effect \"%s\" (model.effects lists them)", effect);
        int k = rsd_model_version_load(d->store, name, 0, &v);
        if (k < 0)
                return model_error(d, r, k, name, 0);
        if (strcmp(v.kind, "vae") == 0) {
                rsd_model_version_done(&v);
                return rsd_reply_error(r, RSD_RPC_INVALID_STATE, "model \"%s\" is a VAE: it has no physical effects",
                                       name);
        }
        rsd_noise_model *old = NULL, *m = NULL;
        char *list = NULL;
        cJSON *pj = NULL;
        k = rsd_model_build(&v, &old);
        if (k < 0) {
                k = rsd_reply_error(r, RSD_RPC_INTERNAL_ERROR, "the stored model cannot be built");
                goto out;
        }
        bool has = rsd_noise_model_has_effect(old, effect);
        if (has == add) {
                k = rsd_reply_error(r, RSD_RPC_INVALID_STATE, "model \"%s\" %s %s", name,
                                    add ? "has the effect already:" : "does not have the effect", effect);
                goto out;
        }
        list = calloc(1, strlen(v.effects) + strlen(effect) + 2);
        if (!list) {
                k = rsd_reply_error(r, RSD_RPC_INTERNAL_ERROR, "out of memory");
                goto out;
        }
        for (int i = 0; i < rsd_noise_model_n_effects(old); i++) {
                const char *id = rsd_noise_model_effect(old, i)->id;
                if (!add && strcmp(id, effect) == 0)
                        continue;
                if (*list)
                        strcat(list, ",");
                strcat(list, id);
        }
        if (add) {
                if (*list)
                        strcat(list, ",");
                strcat(list, effect);
        }
        k = rsd_noise_model_new_from_list(v.camera, list, &m);
        if (k < 0) {
                k = rsd_reply_error(r, RSD_RPC_INTERNAL_ERROR, "cannot build the new model");
                goto out;
        }
        for (int i = 0; i < rsd_noise_model_n_params(m); i++) {
                char pn[96];
                double x;
                rsd_noise_model_param_name(m, i, pn, sizeof(pn));
                if (rsd_noise_model_get_param(old, pn, &x) == 0)
                        rsd_noise_model_set_param(m, pn, x);
        }
        pj = rsd_model_params_json(m, NULL);
        char change[96];
        snprintf(change, sizeof(change), "%s %s", add ? "add-effect" : "remove-effect", effect);
        int nv = 0;
        k = rsd_model_version_add(d->store, v.model_id, v.version, change, list, pj, false, NULL, NULL, &nv);
        if (k < 0) {
                k = rsd_rpc_storage_error(d, r, k, "cannot store the new version");
                goto out;
        }
        k = reply_version(d, r, name, nv);
out:
        cJSON_Delete(pj);
        free(list);
        rsd_noise_model_free(old);
        rsd_noise_model_free(m);
        rsd_model_version_done(&v);
        return k;
}

int rsd_rpc_model_add_effect(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        (void)c;
        return change_effect(d, params, r, true);
}

int rsd_rpc_model_remove_effect(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        (void)c;
        return change_effect(d, params, r, false);
}

int rsd_rpc_model_history(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        const char *name;
        (void)c;
        if (get_name(r, params, &name) < 0)
                return r->error_code;
        int k = rsd_model_history_json(d->store, name, &r->result);
        return k < 0 ? model_error(d, r, k, name, 0) : 0;
}

int rsd_rpc_copy_scene_ids(rsd_reply *r, const cJSON *params, const char *key, cJSON *to) {
        const cJSON *v = cJSON_GetObjectItemCaseSensitive(params, key), *e;
        if (!v || cJSON_IsNull(v))
                return 0;
        if (!cJSON_IsArray(v) || cJSON_GetArraySize(v) == 0)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"%s\" must be a non-empty array of "
                                       "scene ids", key);
        cJSON_ArrayForEach(e, v)
                if (!cJSON_IsNumber(e) || e->valuedouble < 1 || e->valuedouble != (double)(int64_t)e->valuedouble)
                        return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"%s\" must be an array of "
                                               "scene ids", key);
        cJSON_AddItemToObject(to, key, cJSON_Duplicate(v, 1));
        return 0;
}

/* Common to the three jobs: model (must exist), version, scene selection, options. */
static int submit_model_job(rsd_daemon *d, const cJSON *params, rsd_reply *r, const char *kind, bool fitted) {
        const char *name, *label;
        int64_t version, max_pixels, samples;
        rsd_model_version v;
        if (get_name(r, params, &name) < 0 ||
            rsd_rpc_param_int(r, params, "version", false, 0, 1, 1000000, &version) < 0 ||
            rsd_rpc_param_str(r, params, "label", 200, &label) < 0 ||
            rsd_rpc_param_int(r, params, "max_pixels", false, 0, 100, 10000000, &max_pixels) < 0 ||
            rsd_rpc_param_int(r, params, "samples", false, 0, 2, 256, &samples) < 0 || rsd_rpc_no_jobs(d, r) < 0)
                return r->error_code;
        int k = fitted && !version ? rsd_model_fitted_load(d->store, name, &v)
                                   : rsd_model_version_load(d->store, name, (int)version, &v);
        if (k == -ENOENT && fitted && !version && rsd_model_version_load(d->store, name, 0, &v) == 0) {
                rsd_model_version_done(&v);
                return rsd_reply_error(r, RSD_RPC_INVALID_STATE, "model \"%s\" has no fitted version yet (rsdctl "
                                       "model fit %s)", name, name);
        }
        if (k < 0)
                return model_error(d, r, k, name, (int)version);
        if (strcmp(v.kind, "vae") == 0 && strcmp(kind, "model_compare") != 0) {
                rsd_model_version_done(&v);
                return rsd_reply_error(r, RSD_RPC_INVALID_STATE, "model \"%s\" is a VAE: it is trained (train.start), "
                                       "not fitted or diagnosed; model.compare scores it", name);
        }
        const char *gt;
        if (rsd_rpc_param_str(r, params, "gt", 8, &gt) < 0) {
                rsd_model_version_done(&v);
                return r->error_code;
        }
        if (gt && strcmp(gt, "proxy") && strcmp(gt, "truth")) {
                rsd_model_version_done(&v);
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"gt\" must be proxy or truth");
        }
        cJSON *p = cJSON_CreateObject();
        cJSON_AddStringToObject(p, "model", name);
        cJSON_AddNumberToObject(p, "version", v.version);
        /* compare and diagnose measure against what the version was fitted against; an
         * unfitted version (after add-effect) against what the newest fit used, whose
         * held-out scenes it is compared on too */
        rsd_model_version fv = {0};
        const cJSON *fgt = cJSON_GetObjectItemCaseSensitive(v.fit, "gt");
        if (!gt && !fgt && !v.fit && rsd_model_fitted_load(d->store, name, &fv) == 0)
                fgt = cJSON_GetObjectItemCaseSensitive(fv.fit, "gt");
        if (gt || cJSON_IsString(fgt))
                cJSON_AddStringToObject(p, "gt", gt ? gt : fgt->valuestring);
        rsd_model_version_done(&fv);
        rsd_model_version_done(&v);
        if (label)
                cJSON_AddStringToObject(p, "label", label);
        if (max_pixels)
                cJSON_AddNumberToObject(p, "max_pixels", (double)max_pixels);
        if (samples)
                cJSON_AddNumberToObject(p, "samples", (double)samples);
        if (rsd_rpc_copy_scene_ids(r, params, "scenes", p) < 0 || rsd_rpc_copy_scene_ids(r, params, "val_scenes", p) < 0) {
                cJSON_Delete(p);
                return r->error_code;
        }
        if (cJSON_GetObjectItemCaseSensitive(p, "scenes") && label) {
                cJSON_Delete(p);
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "give \"scenes\" or \"label\", not both");
        }
        const cJSON *cand = cJSON_GetObjectItemCaseSensitive(params, "candidates"), *e;
        if (cand && !cJSON_IsNull(cand)) {
                bool ok = cJSON_IsArray(cand);
                cJSON_ArrayForEach(e, cand) {
                        const rsd_effect_desc *desc;
                        ok &= cJSON_IsString(e) && rsd_effect_lookup(e->valuestring, &desc) == 0;
                }
                if (!ok) {
                        cJSON_Delete(p);
                        return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"candidates\" must be an array "
                                               "of effect ids (model.effects lists them)");
                }
                cJSON_AddItemToObject(p, "candidates", cJSON_Duplicate(cand, 1));
        }
        int64_t job = 0;
        k = rsd_jobs_submit(d->jobs, kind, p, 0, &job);
        return rsd_rpc_submitted(d, r, k, job);
}

int rsd_rpc_model_fit(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        (void)c;
        return submit_model_job(d, params, r, "model_fit", false);
}

int rsd_rpc_model_compare(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        (void)c;
        return submit_model_job(d, params, r, "model_compare", false);
}

int rsd_rpc_model_diagnose(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        (void)c;
        return submit_model_job(d, params, r, "model_diagnose", true);
}

int rsd_rpc_model_result(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        const char *name, *kind;
        int64_t version;
        bool maps;
        (void)c;
        if (get_name(r, params, &name) < 0 || rsd_rpc_param_str(r, params, "kind", 16, &kind) < 0 ||
            rsd_rpc_param_int(r, params, "version", false, 0, 1, 1000000, &version) < 0 ||
            rsd_rpc_param_bool(r, params, "maps", false, &maps) < 0)
                return r->error_code;
        if (!kind || (strcmp(kind, "comparison") && strcmp(kind, "diagnosis")))
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"kind\" must be comparison or diagnosis");
        cJSON *res = NULL;
        int64_t rid = 0;
        int rv = 0;
        int k = rsd_model_result_load(d->store, name, (int)version, kind, &res, &rid, &rv);
        if (k == -ENOENT) {
                rsd_model_version v;
                if (rsd_model_version_load(d->store, name, 0, &v) < 0)
                        return rsd_reply_error(r, RSD_RPC_NOT_FOUND, "no model \"%s\" (rsdctl model list)", name);
                rsd_model_version_done(&v);
                return rsd_reply_error(r, RSD_RPC_NOT_FOUND, "model \"%s\" has no %s%s yet (rsdctl model %s)", name,
                                       kind, version ? " for that version" : "",
                                       strcmp(kind, "comparison") ? "diagnose" : "compare");
        }
        if (k < 0)
                return rsd_rpc_storage_error(d, r, k, "cannot read the result");
        r->result = cJSON_CreateObject();
        cJSON_AddNumberToObject(r->result, "result_id", (double)rid);
        cJSON_AddNumberToObject(r->result, "version", rv);
        cJSON_AddStringToObject(r->result, "kind", kind);
        cJSON_AddItemToObject(r->result, "result", res);
        if (maps) {
                rsd_model_map *mp = NULL;
                int n = 0;
                k = rsd_model_maps_load(d->store, rid, &mp, &n);
                if (k < 0)
                        return rsd_rpc_storage_error(d, r, k, "cannot read the error maps");
                for (int i = 0; i < n; i++) {
                        char an[64];
                        int64_t shape = (int64_t)mp[i].len;
                        snprintf(an, sizeof(an), "map-%d-scene-%lld-%s.png", i, (long long)mp[i].scene_id, mp[i].kind);
                        rsd_reply_attach(r, an, "|u1", "png", 1, &shape, mp[i].png, mp[i].len);
                }
                free(mp);
        }
        return 0;
}

/* A VAE's weights, in chunks (a full-size model is larger than a client's output queue). */
#define WEIGHTS_CHUNK_MAX (16u << 20)

int rsd_rpc_model_weights(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        const char *name;
        int64_t version, offset, max_bytes;
        rsd_model_version v;
        (void)c;
        if (get_name(r, params, &name) < 0 ||
            rsd_rpc_param_int(r, params, "version", false, 0, 1, 1000000, &version) < 0 ||
            rsd_rpc_param_int(r, params, "offset", false, 0, 0, INT64_MAX, &offset) < 0 ||
            rsd_rpc_param_int(r, params, "max_bytes", false, WEIGHTS_CHUNK_MAX, 1, WEIGHTS_CHUNK_MAX, &max_bytes) < 0)
                return r->error_code;
        int k = rsd_model_version_load(d->store, name, (int)version, &v);
        if (k < 0)
                return model_error(d, r, k, name, (int)version);
        if (strcmp(v.kind, "vae") != 0) {
                rsd_model_version_done(&v);
                return rsd_reply_error(r, RSD_RPC_INVALID_STATE, "model \"%s\" is a physical model: it has no "
                                       "weights (model.get lists its parameters)", name);
        }
        void *buf = malloc((size_t)max_bytes);
        size_t n = 0;
        uint64_t total = 0;
        char *config = NULL;
        if (!buf) {
                rsd_model_version_done(&v);
                return rsd_reply_error(r, RSD_RPC_INTERNAL_ERROR, "out of memory");
        }
        k = rsd_model_vae_weights_read(d->store, v.model_id, v.version, (uint64_t)offset, (size_t)max_bytes, buf, &n,
                                       &total, &config);
        if (k < 0) {
                free(buf);
                rsd_model_version_done(&v);
                return k == -ENOENT ? rsd_reply_error(r, RSD_RPC_NOT_FOUND, "model \"%s\" has no stored weights", name)
                                    : rsd_rpc_storage_error(d, r, k, "cannot read the weights");
        }
        r->result = cJSON_CreateObject();
        cJSON_AddStringToObject(r->result, "name", v.name);
        cJSON_AddNumberToObject(r->result, "version", v.version);
        cJSON_AddStringToObject(r->result, "format", "safetensors");
        cJSON_AddItemToObject(r->result, "config", cJSON_Parse(config ? config : "null"));
        cJSON_AddNumberToObject(r->result, "total_bytes", (double)total);
        cJSON_AddNumberToObject(r->result, "offset", (double)offset);
        cJSON_AddNumberToObject(r->result, "bytes", (double)n);
        free(config);
        int64_t shape = (int64_t)n;
        char an[96];
        snprintf(an, sizeof(an), "%s-v%d.safetensors", v.name, v.version);
        rsd_model_version_done(&v);
        if (n == 0) {
                free(buf);
                return 0;
        }
        return rsd_reply_attach(r, an, "|u1", "safetensors", 1, &shape, buf, n) < 0
                       ? rsd_reply_error(r, RSD_RPC_INTERNAL_ERROR, "out of memory") : 0;
}
