#include "daemon/model/model_store.h"

#include <ctype.h>
#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "common/util.h"

void rsd_model_version_done(rsd_model_version *v) {
        free(v->effects);
        cJSON_Delete(v->params);
        cJSON_Delete(v->fit);
        cJSON_Delete(v->scores);
        memset(v, 0, sizeof(*v));
}

bool rsd_model_name_valid(const char *name) {
        size_t n = name ? strlen(name) : 0;
        if (n == 0 || n > RSD_MODEL_NAME_MAX || name[0] == '-' || name[0] == '.')
                return false;
        for (size_t i = 0; i < n; i++)
                if (!isalnum((unsigned char)name[i]) && !strchr("_.-", name[i]))
                        return false;
        return true;
}

static void now_iso(char *buf, size_t n) {
        rsd_format_iso8601(rsd_wall_time(), buf, n);
}

static char *print_json(const cJSON *j) {
        return j ? cJSON_PrintUnformatted(j) : NULL;
}

static void bind_json(sqlite3_stmt *st, int col, const cJSON *j) {
        char *t = print_json(j);
        if (t)
                sqlite3_bind_text(st, col, t, -1, free);
        else
                sqlite3_bind_null(st, col);
}

int rsd_model_version_add(rsd_store *s, int64_t model_id, int parent, const char *change, const char *effects,
                          const cJSON *params, bool fitted, const cJSON *fit, const cJSON *scores, int *ret_version) {
        char now[40];
        sqlite3_stmt *st;
        now_iso(now, sizeof(now));
        /* the next number under the write lock the INSERT takes, so two writers cannot collide */
        int rc = sqlite3_prepare_v2(rsd_store_db(s),
                                    "INSERT INTO noise_model_versions (model_id, version, parent, change, effects, "
                                    "params, fitted, fit, scores, created_at) VALUES (?1, (SELECT coalesce(max(version), "
                                    "0) + 1 FROM noise_model_versions WHERE model_id = ?1), ?2, ?3, ?4, ?5, ?6, ?7, ?8, "
                                    "?9) RETURNING version", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        sqlite3_bind_int64(st, 1, model_id);
        if (parent > 0)
                sqlite3_bind_int(st, 2, parent);
        else
                sqlite3_bind_null(st, 2);
        sqlite3_bind_text(st, 3, change, -1, SQLITE_TRANSIENT);
        sqlite3_bind_text(st, 4, effects, -1, SQLITE_TRANSIENT);
        bind_json(st, 5, params);
        sqlite3_bind_int(st, 6, fitted);
        bind_json(st, 7, fit);
        bind_json(st, 8, scores);
        sqlite3_bind_text(st, 9, now, -1, SQLITE_TRANSIENT);
        rc = sqlite3_step(st);
        int r = 0;
        if (rc == SQLITE_ROW) {
                if (ret_version)
                        *ret_version = sqlite3_column_int(st, 0);
                rc = sqlite3_step(st);
        }
        if (rc != SQLITE_DONE)
                r = rsd_store_fail(s, rc);
        sqlite3_finalize(st);
        return r;
}

/* The model row, in the caller's transaction. -EEXIST: the name is taken. */
static int model_insert(rsd_store *s, const char *name, rsd_noise_camera_kind cam, const char *kind, int64_t *ret_id) {
        char now[40];
        sqlite3_stmt *st;
        now_iso(now, sizeof(now));
        int rc = sqlite3_prepare_v2(rsd_store_db(s), "INSERT INTO noise_models (name, camera, created_at, kind) "
                                    "VALUES (?1, ?2, ?3, ?4)", -1, &st, NULL);
        if (rc == SQLITE_OK) {
                sqlite3_bind_text(st, 1, name, -1, SQLITE_TRANSIENT);
                sqlite3_bind_text(st, 2, rsd_noise_camera_kind_name(cam), -1, SQLITE_STATIC);
                sqlite3_bind_text(st, 3, now, -1, SQLITE_TRANSIENT);
                sqlite3_bind_text(st, 4, kind, -1, SQLITE_STATIC);
                rc = sqlite3_step(st);
                sqlite3_finalize(st);
        }
        if (rc == SQLITE_CONSTRAINT)
                return -EEXIST;
        if (rc != SQLITE_DONE)
                return rsd_store_fail(s, rc);
        *ret_id = sqlite3_last_insert_rowid(rsd_store_db(s));
        return 0;
}

int rsd_model_create(rsd_store *s, const char *name, rsd_noise_camera_kind cam, const char *effects,
                     const cJSON *overrides) {
        rsd_noise_model *m;
        const cJSON *o;
        int k = rsd_noise_model_new_from_list(cam, effects, &m);
        if (k < 0)
                return k;
        cJSON_ArrayForEach(o, overrides) {
                k = cJSON_IsNumber(o) ? rsd_noise_model_set_param(m, o->string, o->valuedouble) : -ERANGE;
                if (k < 0) {
                        rsd_noise_model_free(m);
                        return k;
                }
        }
        /* store the expanded list, so "default" means what it meant when the model was made */
        size_t cap = 64;
        for (int i = 0; i < rsd_noise_model_n_effects(m); i++)
                cap += strlen(rsd_noise_model_effect(m, i)->id) + 1;
        char *list = calloc(1, cap);
        cJSON *params = rsd_model_params_json(m, NULL);
        if (!list || !params) {
                free(list);
                cJSON_Delete(params);
                rsd_noise_model_free(m);
                return -ENOMEM;
        }
        for (int i = 0; i < rsd_noise_model_n_effects(m); i++) {
                if (i)
                        strcat(list, ",");
                strcat(list, rsd_noise_model_effect(m, i)->id);
        }
        rsd_noise_model_free(m);
        k = rsd_store_begin(s);
        if (k < 0)
                goto out;
        int64_t model_id = 0;
        k = model_insert(s, name, cam, "physical", &model_id);
        if (k == 0)
                k = rsd_model_version_add(s, model_id, 0, "create", list, params, false, NULL, NULL, NULL);
        if (k == 0)
                k = rsd_store_commit(s);
        if (k < 0)
                sqlite3_exec(rsd_store_db(s), "ROLLBACK", NULL, NULL, NULL);
out:
        free(list);
        cJSON_Delete(params);
        return k;
}

static cJSON *column_json(sqlite3_stmt *st, int col) {
        if (sqlite3_column_type(st, col) == SQLITE_NULL)
                return NULL;
        return cJSON_Parse((const char *)sqlite3_column_text(st, col));
}

static int version_query(rsd_store *s, const char *name, int version, bool fitted_only, rsd_model_version *v) {
        sqlite3_stmt *st;
        memset(v, 0, sizeof(*v));
        int rc = sqlite3_prepare_v2(rsd_store_db(s),
                                    "SELECT m.id, m.name, m.camera, v.version, v.parent, v.change, v.effects, v.params, "
                                    "v.fitted, v.fit, v.scores, v.created_at, m.kind FROM noise_models m JOIN "
                                    "noise_model_versions v ON v.model_id = m.id WHERE m.name = ?1 AND "
                                    "(?2 = 0 OR v.version = ?2) AND (?3 = 0 OR v.fitted = 1) "
                                    "ORDER BY v.version DESC LIMIT 1", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        sqlite3_bind_text(st, 1, name, -1, SQLITE_TRANSIENT);
        sqlite3_bind_int(st, 2, version);
        sqlite3_bind_int(st, 3, fitted_only);
        rc = sqlite3_step(st);
        int r = 0;
        if (rc == SQLITE_ROW) {
                v->model_id = sqlite3_column_int64(st, 0);
                snprintf(v->name, sizeof(v->name), "%s", (const char *)sqlite3_column_text(st, 1));
                if (rsd_noise_camera_kind_parse((const char *)sqlite3_column_text(st, 2), &v->camera) < 0)
                        v->camera = RSD_NOISE_D435;
                v->version = sqlite3_column_int(st, 3);
                v->parent = sqlite3_column_int(st, 4);
                snprintf(v->change, sizeof(v->change), "%s", (const char *)sqlite3_column_text(st, 5));
                v->effects = strdup((const char *)sqlite3_column_text(st, 6));
                v->params = column_json(st, 7);
                v->fitted = sqlite3_column_int(st, 8) != 0;
                v->fit = column_json(st, 9);
                v->scores = column_json(st, 10);
                snprintf(v->created_at, sizeof(v->created_at), "%s", (const char *)sqlite3_column_text(st, 11));
                snprintf(v->kind, sizeof(v->kind), "%s", (const char *)sqlite3_column_text(st, 12));
                if (!v->effects || !cJSON_IsArray(v->params))
                        r = -ENOMEM;
        } else
                r = rc == SQLITE_DONE ? -ENOENT : rsd_store_fail(s, rc);
        sqlite3_finalize(st);
        if (r < 0)
                rsd_model_version_done(v);
        return r;
}

int rsd_model_version_load(rsd_store *s, const char *name, int version, rsd_model_version *ret) {
        return version_query(s, name, version, false, ret);
}

int rsd_model_fitted_load(rsd_store *s, const char *name, rsd_model_version *ret) {
        return version_query(s, name, 0, true, ret);
}

int rsd_model_delete(rsd_store *s, const char *name) {
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(rsd_store_db(s), "DELETE FROM noise_models WHERE name = ?1", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        sqlite3_bind_text(st, 1, name, -1, SQLITE_TRANSIENT);
        rc = sqlite3_step(st);
        sqlite3_finalize(st);
        if (rc != SQLITE_DONE)
                return rsd_store_fail(s, rc);
        return sqlite3_changes(rsd_store_db(s)) > 0 ? 0 : -ENOENT;
}

int rsd_model_vae_create(rsd_store *s, const char *name, rsd_noise_camera_kind cam, const cJSON *fit,
                         const cJSON *scores, const char *config_json, const uint8_t *weights, size_t len) {
        sqlite3_stmt *st;
        int rc, k = rsd_store_begin(s);
        if (k < 0)
                return k;
        int64_t model_id = 0;
        k = model_insert(s, name, cam, "vae", &model_id);
        cJSON *no_params = cJSON_CreateArray();
        if (k == 0)
                k = rsd_model_version_add(s, model_id, 0, "train", "", no_params, true, fit, scores, NULL);
        cJSON_Delete(no_params);
        if (k == 0) {
                rc = sqlite3_prepare_v2(rsd_store_db(s), "INSERT INTO vae_weights (model_id, version, config, weights) "
                                        "VALUES (?1, 1, ?2, ?3)", -1, &st, NULL);
                if (rc == SQLITE_OK) {
                        sqlite3_bind_int64(st, 1, model_id);
                        sqlite3_bind_text(st, 2, config_json, -1, SQLITE_TRANSIENT);
                        sqlite3_bind_blob64(st, 3, weights, len, SQLITE_STATIC);
                        rc = sqlite3_step(st);
                        sqlite3_finalize(st);
                }
                if (rc != SQLITE_DONE)
                        k = rsd_store_fail(s, rc);
        }
        if (k == 0)
                k = rsd_store_commit(s);
        if (k < 0)
                sqlite3_exec(rsd_store_db(s), "ROLLBACK", NULL, NULL, NULL);
        return k;
}

int rsd_model_vae_weights(rsd_store *s, int64_t model_id, int version, uint8_t **ret, size_t *ret_len) {
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(rsd_store_db(s), "SELECT weights FROM vae_weights WHERE model_id = ?1 AND "
                                    "version = ?2", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        sqlite3_bind_int64(st, 1, model_id);
        sqlite3_bind_int(st, 2, version);
        rc = sqlite3_step(st);
        int k = 0;
        if (rc == SQLITE_ROW) {
                size_t n = (size_t)sqlite3_column_bytes(st, 0);
                uint8_t *b = malloc(n ? n : 1);
                if (!b)
                        k = -ENOMEM;
                else {
                        memcpy(b, sqlite3_column_blob(st, 0), n);
                        *ret = b;
                        *ret_len = n;
                }
        } else
                k = rc == SQLITE_DONE ? -ENOENT : rsd_store_fail(s, rc);
        sqlite3_finalize(st);
        return k;
}

int rsd_model_vae_weights_read(rsd_store *s, int64_t model_id, int version, uint64_t offset, size_t len, void *buf,
                               size_t *ret_n, uint64_t *ret_total, char **ret_config) {
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(rsd_store_db(s), "SELECT rowid, length(weights), config FROM vae_weights WHERE "
                                    "model_id = ?1 AND version = ?2", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        sqlite3_bind_int64(st, 1, model_id);
        sqlite3_bind_int(st, 2, version);
        rc = sqlite3_step(st);
        if (rc != SQLITE_ROW) {
                sqlite3_finalize(st);
                return rc == SQLITE_DONE ? -ENOENT : rsd_store_fail(s, rc);
        }
        int64_t rowid = sqlite3_column_int64(st, 0);
        uint64_t total = (uint64_t)sqlite3_column_int64(st, 1);
        char *config = ret_config ? strdup((const char *)sqlite3_column_text(st, 2)) : NULL;
        sqlite3_finalize(st);
        if (ret_config && !config)
                return -ENOMEM;
        size_t n = offset >= total ? 0 : (size_t)(total - offset < len ? total - offset : len);
        if (n > 0) {
                /* incremental I/O: a chunk of a large blob without reading all of it */
                sqlite3_blob *b;
                rc = sqlite3_blob_open(rsd_store_db(s), "main", "vae_weights", "weights", rowid, 0, &b);
                if (rc == SQLITE_OK) {
                        rc = sqlite3_blob_read(b, buf, (int)n, (int)offset);
                        sqlite3_blob_close(b);
                }
                if (rc != SQLITE_OK) {
                        free(config);
                        return rsd_store_fail(s, rc);
                }
        }
        *ret_n = n;
        *ret_total = total;
        if (ret_config)
                *ret_config = config;
        return 0;
}

int rsd_model_version_set_scores(rsd_store *s, int64_t model_id, int version, const cJSON *scores) {
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(rsd_store_db(s), "UPDATE noise_model_versions SET scores = ?3 WHERE model_id = ?1 "
                                    "AND version = ?2", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        char *txt = cJSON_PrintUnformatted(scores);
        sqlite3_bind_int64(st, 1, model_id);
        sqlite3_bind_int(st, 2, version);
        sqlite3_bind_text(st, 3, txt, -1, SQLITE_TRANSIENT);
        rc = sqlite3_step(st);
        sqlite3_finalize(st);
        free(txt);
        return rc == SQLITE_DONE ? 0 : rsd_store_fail(s, rc);
}

int rsd_model_build(const rsd_model_version *v, rsd_noise_model **ret) {
        rsd_noise_model *m;
        int k = rsd_noise_model_new_from_list(v->camera, v->effects, &m);
        if (k < 0)
                return k;
        const cJSON *p;
        cJSON_ArrayForEach(p, v->params) {
                const cJSON *name = cJSON_GetObjectItemCaseSensitive(p, "name");
                const cJSON *value = cJSON_GetObjectItemCaseSensitive(p, "value");
                if (cJSON_IsString(name) && cJSON_IsNumber(value))
                        (void)rsd_noise_model_set_param(m, name->valuestring, value->valuedouble);
        }
        *ret = m;
        return 0;
}

static void add_num(cJSON *o, const char *k, double v) {
        if (isfinite(v))
                cJSON_AddNumberToObject(o, k, v);
        else
                cJSON_AddNullToObject(o, k);
}

cJSON *rsd_model_params_json(const rsd_noise_model *m, const rsd_fit_result *fit) {
        cJSON *a = cJSON_CreateArray();
        int n = rsd_noise_model_n_params(m);
        for (int i = 0; a && i < n; i++) {
                char name[96];
                const rsd_effect_param *desc;
                double def, lo, hi, value = NAN;
                rsd_noise_model_param_name(m, i, name, sizeof(name));
                rsd_noise_model_param_info(m, i, &desc, &def, &lo, &hi);
                rsd_noise_model_get_param(m, name, &value);
                cJSON *o = cJSON_CreateObject();
                cJSON_AddStringToObject(o, "name", name);
                char *dot = strchr(name, '.');
                if (dot)
                        *dot = 0;
                cJSON_AddStringToObject(o, "effect", name);
                add_num(o, "value", value);
                cJSON_AddStringToObject(o, "unit", desc->unit);
                add_num(o, "lo", lo);
                add_num(o, "hi", hi);
                add_num(o, "default", def);
                cJSON_AddStringToObject(o, "doc", desc->doc);
                if (fit && i < fit->n_params) {
                        const rsd_fit_param *fp = &fit->params[i];
                        add_num(o, "start", fp->start);
                        add_num(o, "ci_lo", fp->ci_lo);
                        add_num(o, "ci_hi", fp->ci_hi);
                        add_num(o, "se", fp->se);
                        cJSON_AddBoolToObject(o, "at_bound", fp->at_bound);
                        cJSON_AddBoolToObject(o, "fixed", fp->fixed);
                }
                cJSON_AddItemToArray(a, o);
        }
        return a;
}

static cJSON *effects_array(const char *list) {
        cJSON *a = cJSON_CreateArray();
        char *buf = strdup(list ? list : ""), *save = NULL;
        for (char *t = buf ? strtok_r(buf, ",", &save) : NULL; t; t = strtok_r(NULL, ",", &save))
                cJSON_AddItemToArray(a, cJSON_CreateString(t));
        free(buf);
        return a;
}

cJSON *rsd_model_version_json(const rsd_model_version *v) {
        cJSON *o = cJSON_CreateObject();
        cJSON_AddStringToObject(o, "name", v->name);
        cJSON_AddNumberToObject(o, "version", v->version);
        if (v->parent > 0)
                cJSON_AddNumberToObject(o, "parent", v->parent);
        else
                cJSON_AddNullToObject(o, "parent");
        cJSON_AddStringToObject(o, "camera", rsd_noise_camera_kind_name(v->camera));
        cJSON_AddStringToObject(o, "kind", v->kind[0] ? v->kind : "physical");
        cJSON_AddStringToObject(o, "change", v->change);
        cJSON_AddItemToObject(o, "effects", effects_array(v->effects));
        cJSON_AddBoolToObject(o, "fitted", v->fitted);
        cJSON_AddItemToObject(o, "params", cJSON_Duplicate(v->params, 1));
        cJSON_AddItemToObject(o, "fit", v->fit ? cJSON_Duplicate(v->fit, 1) : cJSON_CreateNull());
        cJSON_AddItemToObject(o, "scores", v->scores ? cJSON_Duplicate(v->scores, 1) : cJSON_CreateNull());
        cJSON_AddStringToObject(o, "created_at", v->created_at);
        return o;
}

int rsd_model_history_json(rsd_store *s, const char *name, cJSON **ret) {
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(rsd_store_db(s),
                                    "SELECT m.camera, v.version, v.parent, v.change, v.effects, v.fitted, v.scores, "
                                    "v.created_at, v.fit, m.kind FROM noise_models m JOIN noise_model_versions v ON v.model_id = "
                                    "m.id WHERE m.name = ?1 ORDER BY v.version", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        sqlite3_bind_text(st, 1, name, -1, SQLITE_TRANSIENT);
        cJSON *o = cJSON_CreateObject(), *a = cJSON_AddArrayToObject(o, "versions");
        cJSON_AddStringToObject(o, "name", name);
        int n = 0;
        while ((rc = sqlite3_step(st)) == SQLITE_ROW) {
                if (n++ == 0) {
                        cJSON_AddStringToObject(o, "camera", (const char *)sqlite3_column_text(st, 0));
                        cJSON_AddStringToObject(o, "kind", (const char *)sqlite3_column_text(st, 9));
                }
                cJSON *e = cJSON_CreateObject();
                cJSON_AddNumberToObject(e, "version", sqlite3_column_int(st, 1));
                if (sqlite3_column_type(st, 2) == SQLITE_NULL)
                        cJSON_AddNullToObject(e, "parent");
                else
                        cJSON_AddNumberToObject(e, "parent", sqlite3_column_int(st, 2));
                cJSON_AddStringToObject(e, "change", (const char *)sqlite3_column_text(st, 3));
                cJSON_AddItemToObject(e, "effects", effects_array((const char *)sqlite3_column_text(st, 4)));
                cJSON_AddBoolToObject(e, "fitted", sqlite3_column_int(st, 5) != 0);
                cJSON *sc = column_json(st, 6);
                cJSON_AddItemToObject(e, "scores", sc ? sc : cJSON_CreateNull());
                cJSON_AddStringToObject(e, "created_at", (const char *)sqlite3_column_text(st, 7));
                cJSON *fit = column_json(st, 8);
                const cJSON *val = cJSON_GetObjectItemCaseSensitive(fit, "val_scenes");
                cJSON_AddItemToObject(e, "val_scenes", val ? cJSON_Duplicate(val, 1) : cJSON_CreateNull());
                cJSON_Delete(fit);
                cJSON_AddItemToArray(a, e);
        }
        int r = rc == SQLITE_DONE ? 0 : rsd_store_fail(s, rc);
        sqlite3_finalize(st);
        if (r == 0 && n == 0)
                r = -ENOENT;
        if (r < 0) {
                cJSON_Delete(o);
                return r;
        }
        *ret = o;
        return 0;
}

int rsd_model_list_json(rsd_store *s, cJSON **ret) {
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(rsd_store_db(s),
                                    "SELECT m.name, m.camera, m.created_at, v.version, v.effects, v.fitted, v.scores, "
                                    "(SELECT max(version) FROM noise_model_versions f WHERE f.model_id = m.id AND "
                                    "f.fitted = 1), m.kind FROM noise_models m JOIN noise_model_versions v ON v.model_id = m.id "
                                    "AND v.version = (SELECT max(version) FROM noise_model_versions x WHERE x.model_id = "
                                    "m.id) ORDER BY m.name", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        cJSON *o = cJSON_CreateObject(), *a = cJSON_AddArrayToObject(o, "models");
        while ((rc = sqlite3_step(st)) == SQLITE_ROW) {
                cJSON *e = cJSON_CreateObject();
                cJSON_AddStringToObject(e, "name", (const char *)sqlite3_column_text(st, 0));
                cJSON_AddStringToObject(e, "camera", (const char *)sqlite3_column_text(st, 1));
                cJSON_AddStringToObject(e, "kind", (const char *)sqlite3_column_text(st, 8));
                cJSON_AddStringToObject(e, "created_at", (const char *)sqlite3_column_text(st, 2));
                cJSON_AddNumberToObject(e, "version", sqlite3_column_int(st, 3));
                cJSON_AddItemToObject(e, "effects", effects_array((const char *)sqlite3_column_text(st, 4)));
                cJSON_AddBoolToObject(e, "fitted", sqlite3_column_int(st, 5) != 0);
                cJSON *sc = column_json(st, 6);
                const cJSON *score = cJSON_GetObjectItemCaseSensitive(sc, "score");
                if (cJSON_IsNumber(score))
                        cJSON_AddNumberToObject(e, "score", score->valuedouble);
                else
                        cJSON_AddNullToObject(e, "score");
                cJSON_Delete(sc);
                if (sqlite3_column_type(st, 7) == SQLITE_NULL)
                        cJSON_AddNullToObject(e, "fitted_version");
                else
                        cJSON_AddNumberToObject(e, "fitted_version", sqlite3_column_int(st, 7));
                cJSON_AddItemToArray(a, e);
        }
        int r = rc == SQLITE_DONE ? 0 : rsd_store_fail(s, rc);
        sqlite3_finalize(st);
        if (r < 0) {
                cJSON_Delete(o);
                return r;
        }
        *ret = o;
        return 0;
}

int rsd_model_result_save(rsd_store *s, int64_t model_id, int version, const char *kind, int64_t job_id,
                          const cJSON *result, const rsd_model_map *maps, int n_maps, int64_t *ret_id) {
        char now[40];
        sqlite3_stmt *st;
        now_iso(now, sizeof(now));
        int k = rsd_store_begin(s);
        if (k < 0)
                return k;
        int rc = sqlite3_prepare_v2(rsd_store_db(s), "INSERT INTO noise_model_results (model_id, version, kind, job_id, "
                                    "result, created_at) VALUES (?1, ?2, ?3, ?4, ?5, ?6)", -1, &st, NULL);
        if (rc == SQLITE_OK) {
                sqlite3_bind_int64(st, 1, model_id);
                sqlite3_bind_int(st, 2, version);
                sqlite3_bind_text(st, 3, kind, -1, SQLITE_STATIC);
                if (job_id > 0)
                        sqlite3_bind_int64(st, 4, job_id);
                else
                        sqlite3_bind_null(st, 4);
                bind_json(st, 5, result);
                sqlite3_bind_text(st, 6, now, -1, SQLITE_TRANSIENT);
                rc = sqlite3_step(st);
                sqlite3_finalize(st);
        }
        k = rc == SQLITE_DONE ? 0 : rsd_store_fail(s, rc);
        int64_t id = sqlite3_last_insert_rowid(rsd_store_db(s));
        for (int i = 0; k == 0 && i < n_maps; i++) {
                rc = sqlite3_prepare_v2(rsd_store_db(s), "INSERT INTO noise_model_maps (result_id, idx, scene_id, kind, "
                                        "png) VALUES (?1, ?2, ?3, ?4, ?5)", -1, &st, NULL);
                if (rc == SQLITE_OK) {
                        sqlite3_bind_int64(st, 1, id);
                        sqlite3_bind_int(st, 2, i);
                        sqlite3_bind_int64(st, 3, maps[i].scene_id);
                        sqlite3_bind_text(st, 4, maps[i].kind, -1, SQLITE_STATIC);
                        sqlite3_bind_blob(st, 5, maps[i].png, (int)maps[i].len, SQLITE_STATIC);
                        rc = sqlite3_step(st);
                        sqlite3_finalize(st);
                }
                k = rc == SQLITE_DONE ? 0 : rsd_store_fail(s, rc);
        }
        if (k == 0)
                k = rsd_store_commit(s);
        if (k < 0) {
                sqlite3_exec(rsd_store_db(s), "ROLLBACK", NULL, NULL, NULL);
                return k;
        }
        if (ret_id)
                *ret_id = id;
        return 0;
}

int rsd_model_result_load(rsd_store *s, const char *name, int version, const char *kind, cJSON **ret,
                          int64_t *ret_id, int *ret_version) {
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(rsd_store_db(s),
                                    "SELECT r.id, r.version, r.result FROM noise_model_results r JOIN noise_models m ON "
                                    "m.id = r.model_id WHERE m.name = ?1 AND r.kind = ?2 AND (?3 = 0 OR r.version = ?3) "
                                    "ORDER BY r.id DESC LIMIT 1", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        sqlite3_bind_text(st, 1, name, -1, SQLITE_TRANSIENT);
        sqlite3_bind_text(st, 2, kind, -1, SQLITE_TRANSIENT);
        sqlite3_bind_int(st, 3, version);
        rc = sqlite3_step(st);
        int r = 0;
        if (rc == SQLITE_ROW) {
                if (ret_id)
                        *ret_id = sqlite3_column_int64(st, 0);
                if (ret_version)
                        *ret_version = sqlite3_column_int(st, 1);
                *ret = column_json(st, 2);
                if (!*ret)
                        r = -EBADMSG;
        } else
                r = rc == SQLITE_DONE ? -ENOENT : rsd_store_fail(s, rc);
        sqlite3_finalize(st);
        return r;
}

int rsd_model_maps_load(rsd_store *s, int64_t result_id, rsd_model_map **ret, int *ret_n) {
        sqlite3_stmt *st;
        int rc = sqlite3_prepare_v2(rsd_store_db(s), "SELECT scene_id, kind, png FROM noise_model_maps WHERE "
                                    "result_id = ?1 ORDER BY idx", -1, &st, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(s, rc);
        sqlite3_bind_int64(st, 1, result_id);
        rsd_model_map *maps = NULL;
        int n = 0, k = 0;
        while ((rc = sqlite3_step(st)) == SQLITE_ROW) {
                rsd_model_map *t = realloc(maps, (size_t)(n + 1) * sizeof(*t));
                if (!t) {
                        k = -ENOMEM;
                        break;
                }
                maps = t;
                size_t len = (size_t)sqlite3_column_bytes(st, 2);
                const char *kind = (const char *)sqlite3_column_text(st, 1);
                maps[n] = (rsd_model_map) {
                        .scene_id = sqlite3_column_int64(st, 0),
                        .kind = kind && strcmp(kind, "noise") == 0 ? "noise" : "dropout",
                        .png = malloc(len ? len : 1),
                        .len = len,
                };
                if (!maps[n].png) {
                        k = -ENOMEM;
                        break;
                }
                memcpy(maps[n].png, sqlite3_column_blob(st, 2), len);
                n++;
        }
        if (k == 0 && rc != SQLITE_DONE)
                k = rsd_store_fail(s, rc);
        sqlite3_finalize(st);
        if (k < 0) {
                for (int i = 0; i < n; i++)
                        free(maps[i].png);
                free(maps);
                return k;
        }
        *ret = maps;
        *ret_n = n;
        return 0;
}
