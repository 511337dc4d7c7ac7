/* train.start: submits a vae_train job (daemon/vae/vae_train.h). */
#pragma once
#include "daemon/daemon.h"
#include "daemon/rpc.h"

int rsd_rpc_train_start(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r);
