/* Noise-model jobs on the job worker: "model_fit" (maximum likelihood on training scenes, a
 * new version with confidence intervals, held-out scores), "model_compare" (held-out scores,
 * stratified tables, error maps) and "model_diagnose" (ablation over the library's missing
 * effects). Parameters and results: proto/PROTOCOL.md, model.fit / model.compare /
 * model.diagnose. */
#pragma once
#include <stdbool.h>

#include "daemon/jobs/jobs.h"
#include "daemon/model/dataset.h"
#include "daemon/model/model_store.h"
#include "daemon/noise/effects.h"

int rsd_model_fit_run(rsd_job_ctx *c);
int rsd_model_compare_run(rsd_job_ctx *c);
int rsd_model_diagnose_run(rsd_job_ctx *c);

/* What a comparison scores: a physical model (explicit prediction and samples) or a VAE
 * (samples only, the prediction estimated from them). */
typedef struct rsd_vae_gen rsd_vae_gen;
typedef struct rsd_generator {
        const rsd_noise_model *phys;
        rsd_vae_gen *vae;
        rsd_noise_camera_kind camera;
} rsd_generator;
void rsd_generator_close(rsd_generator *g);

/* For other jobs on the worker (vae_train). Each fails the job with a sentence on error. */
int rsd_model_job_scenes(rsd_job_ctx *c, int64_t **ret, int *ret_n);
/* def_frac: the held-out share without "val_fraction"/"val_scenes" params (rsd_fit_split). */
int rsd_model_job_split(rsd_job_ctx *c, const int64_t *ids, int n, double def_frac, bool *is_val);
/* model.fit's default held-out share: half, so that the diagnosis has several scenes to
 * resample (daemon/noise/diagnose.h). */
#define RSD_MODEL_FIT_VAL_FRACTION 0.5
int rsd_model_job_scene_load(rsd_job_ctx *c, int64_t id, rsd_noise_camera_kind kind, rsd_noise_scene *sc);
/* Scores version v on scenes (progress in [base, base + span)), stores the comparison, and
 * returns its pooled scores (*ret_scores, caller frees). */
int rsd_model_score_version(rsd_job_ctx *c, const rsd_model_version *v, const int64_t *ids, int n, int n_samples,
                            double base, double span, cJSON **ret_scores);
