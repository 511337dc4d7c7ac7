/* The "vae_train" job: trains a conditional VAE on processed scenes (thesis §4.3) and stores
 * it as a model of kind "vae". Parameters and result: proto/PROTOCOL.md, train.start.
 *
 * An epoch is one pass over every kept frame of the training scenes, in an order shuffled
 * per epoch; batches pair each frame with its scene's condition. After each epoch the
 * validation loss (held-out scenes, BN in inference mode, fixed ε) decides the best weights,
 * and a checkpoint (weights, Adam state, the job's own state) is written atomically next to
 * the database (vae-checkpoints/job-N.ckpt, and job-N.best for the best weights). Everything
 * random is drawn from hash(seed, epoch, batch), so a job resumed from its checkpoint after a
 * crash or a stop trains exactly as it would have. Training stops after `patience` epochs
 * without a better validation loss, or after `epochs`; the best weights are stored, scored on
 * the held-out scenes like any generator, and the checkpoint files removed. While a
 * recording runs, training waits between batches: the recorder needs the cores. */
#pragma once
#include <cJSON.h>

#include "daemon/jobs/jobs.h"
#include "daemon/vae/vae.h"

int rsd_vae_train_run(rsd_job_ctx *c);

/* The configuration of a train.start request: the defaults at "size", then the keys of
 * "config" (an object of rsd_vae_config fields). -EINVAL with a sentence. */
int rsd_vae_train_config(const cJSON *params, rsd_vae_config *cfg, char *err, size_t errlen);
