/* WAL checkpoints off the loop. A checkpoint copies the WAL into the database file and
 * syncs it: tens of milliseconds on a slow disk, which the loop's connection would spend in
 * whichever commit crossed the autocheckpoint size (a recorder's frame insert). Instead the
 * loop's connection never checkpoints, and this runs PASSIVE checkpoints on the threadpool
 * every interval with a connection of its own (workers' connections still checkpoint as
 * SQLite does by default). */
#pragma once
#include <uv.h>

#include "daemon/store/store.h"

typedef struct rsd_store_checkpointer rsd_store_checkpointer;

/* Turns autocheckpointing off on loop_store and starts the timer. */
int rsd_store_checkpointer_start(uv_loop_t *loop, rsd_store *loop_store, unsigned interval_ms,
                                 rsd_store_checkpointer **ret);
/* Stops it and, once a checkpoint in flight is back, closes its connection; a last
 * checkpoint is left to SQLite's close. NULL-safe. */
void rsd_store_checkpointer_stop(rsd_store_checkpointer *c);
