#include "daemon/vae/vae_rpc.h"

#include <errno.h>
#include <string.h>

#include "daemon/jobs/jobs.h"
#include "daemon/model/model_rpc.h"
#include "daemon/model/model_store.h"
#include "daemon/vae/vae_train.h"
#include "proto/errors.h"

typedef struct int_param {
        const char *name;
        int64_t min, max;
} int_param;

static const int_param int_params[] = {
        {"size", 32, 1024},     {"epochs", 1, 1000000}, {"patience", 1, 1000000}, {"batch", 1, 256},
        {"seed", 0, INT64_C(9007199254740991)},     {"samples", 2, 256},    {"val_frames", 1, 1000000},
};

int rsd_rpc_train_start(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        const char *kind, *name, *label, *gt, *variant;
        (void)c;
        if (rsd_rpc_param_str(r, params, "kind", 16, &kind) < 0 || rsd_rpc_param_str(r, params, "name", 64, &name) < 0 ||
            rsd_rpc_param_str(r, params, "label", 200, &label) < 0 || rsd_rpc_param_str(r, params, "gt", 8, &gt) < 0 ||
            rsd_rpc_param_str(r, params, "variant", 16, &variant) < 0 ||
            rsd_rpc_no_jobs(d, r) < 0)
                return r->error_code;
        if (!kind)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "missing parameter \"kind\" (vae)");
        if (strcmp(kind, "vae") != 0)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "unknown training kind \"%s\": the one kind is "
                                       "\"vae\" (physical models are fitted: model.fit)", kind);
        if (name && !rsd_model_name_valid(name))
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "model names are 1-64 letters, digits, '_', '.' "
                                       "or '-', not starting with '-' or '.'");
        if (gt && strcmp(gt, "proxy") && strcmp(gt, "truth"))
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"gt\" must be proxy or truth");
        if (name) {
                rsd_model_version v;
                int k = rsd_model_version_load(d->store, name, 0, &v);
                if (k == 0) {
                        rsd_model_version_done(&v);
                        return rsd_reply_error(r, RSD_RPC_INVALID_STATE, "a model named \"%s\" exists (rsdctl model "
                                               "delete %s, or pick another name)", name, name);
                }
                if (k != -ENOENT)
                        return rsd_rpc_storage_error(d, r, k, "cannot read the models");
        }
        cJSON *p = cJSON_CreateObject();
        cJSON_AddStringToObject(p, "kind", "vae");
        if (name)
                cJSON_AddStringToObject(p, "name", name);
        if (label)
                cJSON_AddStringToObject(p, "label", label);
        if (gt)
                cJSON_AddStringToObject(p, "gt", gt);
        /* written always: the job's own record says what it trains */
        cJSON_AddStringToObject(p, "variant", variant ? variant : "calibrated");
        for (size_t i = 0; i < sizeof(int_params) / sizeof(int_params[0]); i++) {
                int64_t v;
                const int_param *ip = &int_params[i];
                if (rsd_rpc_param_int(r, params, ip->name, false, -1, ip->min, ip->max, &v) < 0) {
                        cJSON_Delete(p);
                        return r->error_code;
                }
                if (v >= 0 && cJSON_GetObjectItemCaseSensitive(params, ip->name))
                        cJSON_AddNumberToObject(p, ip->name, (double)v);
        }
        if (rsd_rpc_copy_scene_ids(r, params, "scenes", p) < 0 || rsd_rpc_copy_scene_ids(r, params, "val_scenes", p) < 0) {
                cJSON_Delete(p);
                return r->error_code;
        }
        if (cJSON_GetObjectItemCaseSensitive(p, "scenes") && label) {
                cJSON_Delete(p);
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "give \"scenes\" or \"label\", not both");
        }
        const cJSON *cfg = cJSON_GetObjectItemCaseSensitive(params, "config");
        if (cfg && !cJSON_IsNull(cfg))
                cJSON_AddItemToObject(p, "config", cJSON_Duplicate(cfg, 1));
        rsd_vae_config vc;
        char err[256];
        if (rsd_vae_train_config(p, &vc, err, sizeof(err)) < 0) {
                cJSON_Delete(p);
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "%s", err);
        }
        int64_t job = 0;
        int k = rsd_jobs_submit(d->jobs, "vae_train", p, 0, &job);
        return rsd_rpc_submitted(d, r, k, job);
}
