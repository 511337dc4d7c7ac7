#include "daemon/model/scores.h"

#include <errno.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

/* Sums of frame-weighted quantities; the means are taken at the end. */
typedef struct pool_bin {
        double lo, hi;
        double pixels, frames, valid;
        double obs_drop, pred_drop, obs_var, pred_var, z_mean, z_sq, lsr, lsr_px;
        double logloss, nll, crps, excess;
        double share, share_dropout, share_noise;
} pool_bin;

typedef struct pool_table {
        const char *name, *unit;
        bool categorical;
        int n_bins;
        pool_bin *bins;
        double undefined_share;
} pool_table;

struct rsd_scores_pool {
        int n_scenes;
        double pixels, frames, valid, crps_frames, total_loss;
        double logloss, brier, brier_rel, crps, excess, ex_drop, ex_noise, ex_static, nll, nll_joint, z_mean, z_sq, mlsr, obs_drop, pred_drop;
        int n_calib;
        pool_bin *calib;
        int n_tables;
        pool_table *tables;
};

int rsd_scores_pool_new(rsd_scores_pool **ret) {
        *ret = calloc(1, sizeof(**ret));
        return *ret ? 0 : -ENOMEM;
}

void rsd_scores_pool_free(rsd_scores_pool *p) {
        if (!p)
                return;
        for (int t = 0; t < p->n_tables; t++)
                free(p->tables[t].bins);
        free(p->tables);
        free(p->calib);
        free(p);
}

static double fin(double x) {
        return isfinite(x) ? x : 0;
}

int rsd_scores_pool_add(rsd_scores_pool *p, const rsd_cmp_result *r) {
        const rsd_cmp_scores *s = &r->all;
        if (p->n_scenes == 0) {
                p->n_calib = r->n_calib;
                p->calib = calloc((size_t)(r->n_calib ? r->n_calib : 1), sizeof(*p->calib));
                p->n_tables = r->n_tables;
                p->tables = calloc((size_t)(r->n_tables ? r->n_tables : 1), sizeof(*p->tables));
                if (!p->calib || !p->tables)
                        return -ENOMEM;
                for (int t = 0; t < r->n_tables; t++) {
                        pool_table *pt = &p->tables[t];
                        pt->name = r->tables[t].name;
                        pt->unit = r->tables[t].unit;
                        pt->categorical = r->tables[t].categorical;
                        pt->n_bins = r->tables[t].n_bins;
                        pt->bins = calloc((size_t)(pt->n_bins ? pt->n_bins : 1), sizeof(pool_bin));
                        if (!pt->bins)
                                return -ENOMEM;
                }
        } else if (r->n_calib != p->n_calib || r->n_tables != p->n_tables)
                return -EINVAL;
        p->n_scenes++;
        double F = s->frames, V = s->valid;
        /* the scene's total loss weights its bins' shares */
        double T = isfinite(s->crps) ? s->crps * s->crps_frames : fin(s->logloss) * F;
        p->pixels += (double)s->pixels;
        p->frames += F;
        p->valid += V;
        p->crps_frames += s->crps_frames;
        p->total_loss += T;
        p->logloss += fin(s->logloss) * F;
        p->brier += fin(s->brier) * F;
        p->brier_rel += fin(s->brier_reliability) * F;
        p->crps += fin(s->crps) * s->crps_frames;
        p->excess += fin(s->excess) * F;
        p->ex_drop += fin(s->excess_dropout) * F;
        p->ex_noise += fin(s->excess_noise) * F;
        p->ex_static += fin(s->excess_static) * F;
        p->nll += fin(s->nll) * V;
        p->nll_joint += fin(s->nll_joint) * F;
        p->z_mean += fin(s->z_mean) * V;
        p->z_sq += (fin(s->z_std) * fin(s->z_std) + fin(s->z_mean) * fin(s->z_mean)) * V;
        p->mlsr += fin(s->median_abs_log_sigma_ratio) * F;
        p->obs_drop += fin(s->obs_dropout) * F;
        p->pred_drop += fin(s->pred_dropout) * F;
        for (int b = 0; b < r->n_calib; b++) {
                const rsd_cmp_calib_bin *c = &r->calib[b];
                pool_bin *pb = &p->calib[b];
                pb->lo = c->lo;
                pb->hi = c->hi;
                pb->frames += c->frames;
                pb->pixels += (double)c->pixels;
                pb->pred_drop += fin(c->pred_mean) * c->frames;
                pb->obs_drop += fin(c->obs_rate) * c->frames;
        }
        for (int t = 0; t < r->n_tables; t++) {
                const rsd_cmp_table *tb = &r->tables[t];
                pool_table *pt = &p->tables[t];
                if (tb->n_bins != pt->n_bins)
                        return -EINVAL;
                pt->undefined_share += fin(tb->undefined_share) * T;
                for (int b = 0; b < tb->n_bins; b++) {
                        const rsd_cmp_bin *x = &tb->bins[b];
                        pool_bin *y = &pt->bins[b];
                        y->lo = x->lo;
                        y->hi = x->hi;
                        y->pixels += (double)x->pixels;
                        y->frames += x->frames;
                        y->valid += x->valid;
                        y->obs_drop += fin(x->obs_dropout) * x->frames;
                        y->pred_drop += fin(x->pred_dropout) * x->frames;
                        y->obs_var += fin(x->obs_sigma_m) * fin(x->obs_sigma_m) * x->valid;
                        y->pred_var += fin(x->pred_sigma_m) * fin(x->pred_sigma_m) * x->valid;
                        y->z_mean += fin(x->z_mean) * x->valid;
                        y->z_sq += (fin(x->z_std) * fin(x->z_std) + fin(x->z_mean) * fin(x->z_mean)) * x->valid;
                        if (isfinite(x->log_sigma_ratio)) {
                                y->lsr += x->log_sigma_ratio * (double)x->pixels;
                                y->lsr_px += (double)x->pixels;
                        }
                        y->logloss += fin(x->logloss) * x->frames;
                        y->nll += fin(x->nll) * x->valid;
                        y->crps += fin(x->crps) * x->frames;
                        y->excess += fin(x->excess) * x->frames;
                        y->share += fin(x->share) * T;
                        y->share_dropout += fin(x->share_dropout) * T;
                        y->share_noise += fin(x->share_noise) * T;
                }
        }
        return 0;
}

static void num(cJSON *o, const char *k, double v) {
        if (isfinite(v))
                cJSON_AddNumberToObject(o, k, v);
        else
                cJSON_AddNullToObject(o, k);
}

static double ratio(double a, double b) {
        return b > 0 ? a / b : NAN;
}

cJSON *rsd_scores_pool_scores_json(const rsd_scores_pool *p) {
        cJSON *o = cJSON_CreateObject();
        double zm = ratio(p->z_mean, p->valid), zq = ratio(p->z_sq, p->valid);
        double ece = 0;
        for (int b = 0; b < p->n_calib; b++)
                if (p->calib[b].frames > 0)
                        ece += p->calib[b].frames / p->frames *
                               fabs(p->calib[b].obs_drop / p->calib[b].frames - p->calib[b].pred_drop / p->calib[b].frames);
        num(o, "score", ratio(p->excess, p->frames));
        num(o, "score_dropout", ratio(p->ex_drop, p->frames));
        num(o, "score_noise", ratio(p->ex_noise, p->frames));
        num(o, "score_static", ratio(p->ex_static, p->frames));
        num(o, "crps_m", ratio(p->crps, p->crps_frames));
        num(o, "logloss", ratio(p->logloss, p->frames));
        num(o, "brier", ratio(p->brier, p->frames));
        num(o, "brier_reliability", ratio(p->brier_rel, p->frames));
        num(o, "ece", p->frames > 0 ? ece : NAN);
        num(o, "nll", ratio(p->nll, p->valid));
        num(o, "nll_joint", ratio(p->nll_joint, p->frames));
        num(o, "z_mean", zm);
        num(o, "z_std", zq - zm * zm > 0 ? sqrt(zq - zm * zm) : NAN);
        num(o, "median_abs_log_sigma_ratio", ratio(p->mlsr, p->frames));
        num(o, "obs_dropout", ratio(p->obs_drop, p->frames));
        num(o, "pred_dropout", ratio(p->pred_drop, p->frames));
        num(o, "frames", p->frames);
        num(o, "pixels", p->pixels);
        cJSON_AddNumberToObject(o, "scenes", p->n_scenes);
        return o;
}

cJSON *rsd_cmp_scores_json(const rsd_cmp_scores *s) {
        cJSON *o = cJSON_CreateObject();
        num(o, "score", s->excess);
        num(o, "score_dropout", s->excess_dropout);
        num(o, "score_noise", s->excess_noise);
        num(o, "score_static", s->excess_static);
        num(o, "crps_m", s->crps);
        num(o, "logloss", s->logloss);
        num(o, "logloss_const", s->logloss_const);
        num(o, "brier", s->brier);
        num(o, "brier_reliability", s->brier_reliability);
        num(o, "brier_skill", s->brier_skill);
        num(o, "ece", s->ece);
        num(o, "nll", s->nll);
        num(o, "nll_joint", s->nll_joint);
        num(o, "z_mean", s->z_mean);
        num(o, "z_std", s->z_std);
        num(o, "median_abs_log_sigma_ratio", s->median_abs_log_sigma_ratio);
        num(o, "obs_dropout", s->obs_dropout);
        num(o, "pred_dropout", s->pred_dropout);
        num(o, "crps_dropout_frames_m", s->crps_dropout_frames);
        num(o, "crps_valid_frames_m", s->crps_valid_frames);
        num(o, "frames", s->frames);
        num(o, "pixels", (double)s->pixels);
        return o;
}

cJSON *rsd_scores_pool_calibration_json(const rsd_scores_pool *p) {
        cJSON *a = cJSON_CreateArray();
        for (int b = 0; b < p->n_calib; b++) {
                const pool_bin *c = &p->calib[b];
                cJSON *o = cJSON_CreateObject();
                num(o, "lo", c->lo);
                num(o, "hi", c->hi);
                num(o, "pred_mean", ratio(c->pred_drop, c->frames));
                num(o, "obs_rate", ratio(c->obs_drop, c->frames));
                num(o, "frames", c->frames);
                num(o, "pixels", c->pixels);
                cJSON_AddItemToArray(a, o);
        }
        return a;
}

cJSON *rsd_scores_pool_tables_json(const rsd_scores_pool *p) {
        cJSON *a = cJSON_CreateArray();
        for (int t = 0; t < p->n_tables; t++) {
                const pool_table *pt = &p->tables[t];
                cJSON *o = cJSON_CreateObject();
                cJSON_AddStringToObject(o, "feature", pt->name);
                cJSON_AddStringToObject(o, "unit", pt->unit);
                cJSON_AddBoolToObject(o, "categorical", pt->categorical);
                num(o, "undefined_share", ratio(pt->undefined_share, p->total_loss));
                cJSON *bins = cJSON_AddArrayToObject(o, "bins");
                for (int b = 0; b < pt->n_bins; b++) {
                        const pool_bin *y = &pt->bins[b];
                        cJSON *e = cJSON_CreateObject();
                        double zm = ratio(y->z_mean, y->valid), zq = ratio(y->z_sq, y->valid);
                        num(e, "lo", y->lo);
                        num(e, "hi", y->hi);
                        num(e, "pixels", y->pixels);
                        num(e, "frames", y->frames);
                        num(e, "obs_dropout", ratio(y->obs_drop, y->frames));
                        num(e, "pred_dropout", ratio(y->pred_drop, y->frames));
                        num(e, "obs_sigma_m", sqrt(ratio(y->obs_var, y->valid)));
                        num(e, "pred_sigma_m", sqrt(ratio(y->pred_var, y->valid)));
                        num(e, "z_mean", zm);
                        num(e, "z_std", zq - zm * zm > 0 ? sqrt(zq - zm * zm) : NAN);
                        num(e, "log_sigma_ratio", ratio(y->lsr, y->lsr_px));
                        num(e, "logloss", ratio(y->logloss, y->frames));
                        num(e, "nll", ratio(y->nll, y->valid));
                        num(e, "score", ratio(y->excess, y->frames));
                        num(e, "crps_m", ratio(y->crps, y->frames));
                        num(e, "share", ratio(y->share, p->total_loss));
                        num(e, "share_dropout", ratio(y->share_dropout, p->total_loss));
                        num(e, "share_noise", ratio(y->share_noise, p->total_loss));
                        cJSON_AddItemToArray(bins, e);
                }
                cJSON_AddItemToArray(a, o);
        }
        return a;
}
