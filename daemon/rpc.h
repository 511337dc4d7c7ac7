/* The JSON-RPC methods of rsdd: one declarative table, documented in proto/PROTOCOL.md. */
#pragma once
#include <cJSON.h>
#include <stdbool.h>
#include <stdint.h>

#include "daemon/daemon.h"
#include "daemon/server.h"

/* The server's dispatch callback; user is the rsd_daemon. c may be NULL (unit tests). */
void rsd_rpc_dispatch(rsd_client *c, const char *method, const cJSON *params, rsd_reply *reply,
                      void *user);
/* Method names in table order, NULL after the last. */
const char *rsd_rpc_method_name(int i);

/* Parameter and reply helpers shared by the method files (they set r's error and return
 * its code, or 0). */
int rsd_rpc_param_int(rsd_reply *r, const cJSON *params, const char *name, bool required, int64_t def,
                      int64_t min, int64_t max, int64_t *out);
int rsd_rpc_param_str(rsd_reply *r, const cJSON *params, const char *name, size_t max_len, const char **out);
int rsd_rpc_param_bool(rsd_reply *r, const cJSON *params, const char *name, bool def, bool *out);
int rsd_rpc_storage_error(rsd_daemon *d, rsd_reply *r, int k, const char *what);
/* -32009 while stopping, internal error without a job queue. */
int rsd_rpc_no_jobs(rsd_daemon *d, rsd_reply *r);
/* The reply of a method that queued a job: {job_id, state}. */
int rsd_rpc_submitted(rsd_daemon *d, rsd_reply *r, int k, int64_t job_id);
