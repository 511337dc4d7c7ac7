/* The model.* JSON-RPC methods (proto/PROTOCOL.md, "Noise models"). Handlers for the table
 * in daemon/rpc.c; fit, compare and diagnose queue jobs (daemon/model/model_jobs.h). */
#pragma once
#include <cJSON.h>

#include "daemon/daemon.h"
#include "daemon/server.h"

int rsd_rpc_model_effects(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r);
int rsd_rpc_model_create(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r);
int rsd_rpc_model_list(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r);
int rsd_rpc_model_get(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r);
int rsd_rpc_model_delete(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r);
int rsd_rpc_model_add_effect(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r);
int rsd_rpc_model_remove_effect(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r);
int rsd_rpc_model_history(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r);
int rsd_rpc_model_fit(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r);
int rsd_rpc_model_compare(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r);
int rsd_rpc_model_diagnose(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r);
int rsd_rpc_model_result(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r);
int rsd_rpc_model_weights(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r);
/* Copies params[key], an optional non-empty array of scene ids, into to (an error reply otherwise). */
int rsd_rpc_copy_scene_ids(rsd_reply *r, const cJSON *params, const char *key, cJSON *to);
