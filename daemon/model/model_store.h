/* Noise models in the database: named models, their versions (every change is a new
 * version), and the comparisons and diagnoses computed for them (schema/003). Called from
 * the loop thread (RPCs) and the job worker (fit, compare, diagnose), each with its own
 * connection. Functions return 0 or a negative errno: -ENOENT no such model/version/result,
 * -EEXIST name taken, storage errors mapped by rsd_store_errno(). */
#pragma once
#include <cJSON.h>
#include <stdbool.h>
#include <stdint.h>

#include "daemon/noise/effects.h"
#include "daemon/noise/fit.h"
#include "daemon/store/store.h"

#define RSD_MODEL_NAME_MAX 64

typedef struct rsd_model_version {
        int64_t model_id;
        char name[RSD_MODEL_NAME_MAX + 1];
        rsd_noise_camera_kind camera;
        char kind[16];                  /* "physical" or "vae" */
        int version, parent;            /* parent 0: none */
        char change[96];
        char *effects;                  /* "id,id,..." */
        cJSON *params;                  /* array */
        bool fitted;
        cJSON *fit, *scores;            /* NULL when absent */
        char created_at[40];
} rsd_model_version;

void rsd_model_version_done(rsd_model_version *v);

/* A valid model name: 1..64 of [A-Za-z0-9_.-], not starting with '-' or '.'. */
bool rsd_model_name_valid(const char *name);

/* Creates the model and its version 1: effects at the camera's defaults, changed by params
 * (an object {"effect.param": value}, may be NULL). -ENOENT unknown effect or parameter,
 * -EEXIST duplicate effect or the name is taken, -ERANGE a value outside its bounds. */
int rsd_model_create(rsd_store *s, const char *name, rsd_noise_camera_kind cam, const char *effects,
                     const cJSON *params);
/* version 0: the newest. */
int rsd_model_version_load(rsd_store *s, const char *name, int version, rsd_model_version *ret);
/* The newest fitted version, -ENOENT when none. */
int rsd_model_fitted_load(rsd_store *s, const char *name, rsd_model_version *ret);
/* Appends a version made from parent; takes nothing (copies JSON). */
int rsd_model_version_add(rsd_store *s, int64_t model_id, int parent, const char *change, const char *effects,
                          const cJSON *params, bool fitted, const cJSON *fit, const cJSON *scores, int *ret_version);
int rsd_model_delete(rsd_store *s, const char *name);

/* A VAE model: the model row (kind 'vae') and version 1 (change 'train', fitted) with its
 * training record (fit), held-out scores (may be NULL) and weights, in one transaction.
 * -EEXIST: the name is taken. */
int rsd_model_vae_create(rsd_store *s, const char *name, rsd_noise_camera_kind cam, const cJSON *fit,
                         const cJSON *scores, const char *config_json, const uint8_t *weights, size_t len);
/* The weights of a VAE version; *ret malloc'd. -ENOENT. */
int rsd_model_vae_weights(rsd_store *s, int64_t model_id, int version, uint8_t **ret, size_t *ret_len);
/* Up to len bytes of a VAE version's weights from offset into buf; *ret_n the bytes read,
 * *ret_total the blob's size. -ENOENT. */
int rsd_model_vae_weights_read(rsd_store *s, int64_t model_id, int version, uint64_t offset, size_t len, void *buf,
                               size_t *ret_n, uint64_t *ret_total, char **ret_config);
/* Sets a version's held-out scores. */
int rsd_model_version_set_scores(rsd_store *s, int64_t model_id, int version, const cJSON *scores);

/* The model of a version: its effects with the stored parameter values (unknown names are
 * ignored, missing ones keep the camera default). */
int rsd_model_build(const rsd_model_version *v, rsd_noise_model **ret);
/* Parameter table of a model: name, effect, value, unit, lo, hi, default, doc; with fit
 * (may be NULL) also start, ci_lo, ci_hi, se, at_bound, fixed. */
cJSON *rsd_model_params_json(const rsd_noise_model *m, const rsd_fit_result *fit);

cJSON *rsd_model_version_json(const rsd_model_version *v);
int rsd_model_history_json(rsd_store *s, const char *name, cJSON **ret);
int rsd_model_list_json(rsd_store *s, cJSON **ret);

typedef struct rsd_model_map {
        int64_t scene_id;
        const char *kind;               /* "dropout", "noise" */
        void *png;
        size_t len;
} rsd_model_map;

/* Stores a result (kind "comparison" or "diagnosis") with its maps in one transaction. */
int rsd_model_result_save(rsd_store *s, int64_t model_id, int version, const char *kind, int64_t job_id,
                          const cJSON *result, const rsd_model_map *maps, int n_maps, int64_t *ret_id);
/* Newest result of that kind for the version (version 0: for any version of the model). */
int rsd_model_result_load(rsd_store *s, const char *name, int version, const char *kind, cJSON **ret,
                          int64_t *ret_id, int *ret_version);
/* The maps of a result, in index order; free each png and the array. */
int rsd_model_maps_load(rsd_store *s, int64_t result_id, rsd_model_map **ret, int *ret_n);
