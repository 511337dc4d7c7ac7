/* Held-out scores over several scenes as JSON: rsd_cmp_result (daemon/noise/compare.h) is per
 * scene; this pools scenes into one set of scores, one calibration table and one stratified
 * table per feature, weighting every mean by its pixel-frames, as if the scenes were one. */
#pragma once
#include <cJSON.h>

#include "daemon/noise/compare.h"

typedef struct rsd_scores_pool rsd_scores_pool;

int rsd_scores_pool_new(rsd_scores_pool **ret);
void rsd_scores_pool_free(rsd_scores_pool *p);
/* Adds one scene's result (with tables). -ENOMEM. */
int rsd_scores_pool_add(rsd_scores_pool *p, const rsd_cmp_result *r);
/* Pooled scores: score (the excess of daemon/noise/excess.h, nats per pixel-frame: the
 * headline), its parts score_dropout + score_noise, score_static (not in the score), crps_m
 * (the CRPS, metres), logloss, brier, brier_reliability, ece, nll, nll_joint, z_mean, z_std,
 * median_abs_log_sigma_ratio (frame-weighted mean of the scenes' medians), obs_dropout,
 * pred_dropout, frames, pixels. */
cJSON *rsd_scores_pool_scores_json(const rsd_scores_pool *p);
cJSON *rsd_scores_pool_calibration_json(const rsd_scores_pool *p);
cJSON *rsd_scores_pool_tables_json(const rsd_scores_pool *p);
/* One scene's scores in the same shape. */
cJSON *rsd_cmp_scores_json(const rsd_cmp_scores *s);
