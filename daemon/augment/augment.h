/* Online augmentation: streams of noisy depth made by a generator (a physical model, a VAE,
 * or the naive baselines) from the clean depth of processed scenes, for training loops.
 * Methods augment.open / augment.next / augment.close (proto/PROTOCOL.md).
 *
 * Each stream has a producer thread (nice 10: the recorder and the loop come first) with its
 * own database connection, which generates batches into a ring of `lookahead` slots and
 * waits when it is full: a slow or vanished consumer costs at most lookahead batches. The
 * loop answers augment.next from the ring, or defers the answer (server.h rsd_reply_defer)
 * until the producer signals the next batch through uv_async. A stream belongs to its
 * connection and closes with it. */
#pragma once
#include <cJSON.h>

#include "daemon/daemon.h"
#include "daemon/server.h"

typedef struct rsd_augment rsd_augment;

int rsd_augment_new(rsd_daemon *d, rsd_augment **ret);
/* Stops every producer, drops pending answers. NULL-safe. */
void rsd_augment_free(rsd_augment *a);
/* The connection c closed: its streams close. */
void rsd_augment_client_closed(rsd_augment *a, rsd_client *c);
int rsd_augment_streams(rsd_augment *a);

int rsd_rpc_augment_open(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r);
int rsd_rpc_augment_next(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r);
int rsd_rpc_augment_close(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r);
int rsd_rpc_augment_release(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r);
