/* Noise-model jobs on the job worker: "model_fit" (maximum likelihood on training scenes, a
 * new version with confidence intervals, held-out scores), "model_compare" (held-out scores,
 * stratified tables, error maps) and "model_diagnose" (ablation over the library's missing
 * effects). Parameters and results: proto/PROTOCOL.md, model.fit / model.compare /
 * model.diagnose. */
#pragma once
#include "daemon/jobs/jobs.h"

int rsd_model_fit_run(rsd_job_ctx *c);
int rsd_model_compare_run(rsd_job_ctx *c);
int rsd_model_diagnose_run(rsd_job_ctx *c);
