/* The JSON-RPC methods of rsdd: one declarative table, documented in proto/PROTOCOL.md. */
#pragma once
#include <cJSON.h>

#include "daemon/daemon.h"
#include "daemon/server.h"

/* The server's dispatch callback; user is the rsd_daemon. c may be NULL (unit tests). */
void rsd_rpc_dispatch(rsd_client *c, const char *method, const cJSON *params, rsd_reply *reply,
                      void *user);
/* Method names in table order, NULL after the last. */
const char *rsd_rpc_method_name(int i);
