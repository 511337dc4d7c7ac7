/* Streaming per-pixel moments of valid depth and their summaries. */
#include "daemon/noise/stats.h"

#include <errno.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

int rsd_stats_acc_init(rsd_stats_acc *a, int width, int height, double depth_scale) {
        if (!a || width <= 0 || height <= 0 || (int64_t)width * height > RSD_STATS_MAX_PIXELS ||
            !(depth_scale > 0) || !isfinite(depth_scale))
                return -EINVAL;
        size_t n = (size_t)width * height;
        rsd_stats_acc t = { .width = width, .height = height, .depth_scale = depth_scale };
        t.n_valid = calloc(n, sizeof(int32_t));
        t.mean = calloc(n, sizeof(double));
        t.m2 = calloc(n, sizeof(double));
        t.m3 = calloc(n, sizeof(double));
        t.m4 = calloc(n, sizeof(double));
        t.zmin = malloc(n * sizeof(uint16_t));
        t.zmax = calloc(n, sizeof(uint16_t));
        if (!t.n_valid || !t.mean || !t.m2 || !t.m3 || !t.m4 || !t.zmin || !t.zmax) {
                rsd_stats_acc_done(&t);
                return -ENOMEM;
        }
        for (size_t i = 0; i < n; i++)
                t.zmin[i] = UINT16_MAX;
        *a = t;
        return 0;
}

void rsd_stats_acc_done(rsd_stats_acc *a) {
        if (!a)
                return;
        free(a->n_valid);
        free(a->mean);
        free(a->m2);
        free(a->m3);
        free(a->m4);
        free(a->zmin);
        free(a->zmax);
        rsd_band_acc_done(&a->band);
        *a = (rsd_stats_acc){ 0 };
}

int rsd_band_acc_init(rsd_band_acc *b, size_t n, const float *ref_m, double fB, double band_px) {
        if (!b || !ref_m || !(fB > 0) || !isfinite(fB) || !(band_px > 0) || !isfinite(band_px))
                return -EINVAL;
        rsd_band_acc t = { .fB = fB, .band_px = band_px };
        t.ref_disp = malloc((n ? n : 1) * sizeof(float));
        t.n_out = calloc(n ? n : 1, sizeof(double));
        t.n_in = calloc(n ? n : 1, sizeof(double));
        t.mean_in = calloc(n ? n : 1, sizeof(double));
        t.m2_in = calloc(n ? n : 1, sizeof(double));
        if (!t.ref_disp || !t.n_out || !t.n_in || !t.mean_in || !t.m2_in) {
                rsd_band_acc_done(&t);
                return -ENOMEM;
        }
        for (size_t i = 0; i < n; i++)
                t.ref_disp[i] = isfinite(ref_m[i]) && ref_m[i] > 0 ? (float)(fB / ref_m[i]) : NAN;
        *b = t;
        return 0;
}

void rsd_band_acc_done(rsd_band_acc *b) {
        if (!b)
                return;
        free(b->ref_disp);
        free(b->n_out);
        free(b->n_in);
        free(b->mean_in);
        free(b->m2_in);
        *b = (rsd_band_acc){ 0 };
}

int rsd_stats_acc_set_reference(rsd_stats_acc *a, const float *ref_m, double fB, double band_px) {
        if (!a || !a->n_valid || a->n_frames > 0 || a->band.ref_disp)
                return -EINVAL;
        return rsd_band_acc_init(&a->band, (size_t)a->width * a->height, ref_m, fB, band_px);
}

int rsd_stats_acc_add(rsd_stats_acc *a, const uint16_t *z16) {
        if (!a || !a->n_valid || !z16)
                return -EINVAL;
        if (a->n_frames == INT32_MAX)
                return -EOVERFLOW;
        size_t n = (size_t)a->width * a->height;
        double sc = a->depth_scale;
        for (size_t i = 0; i < n; i++) {
                uint16_t raw = z16[i];
                if (raw == 0)
                        continue;
                /* One-sample update of the central moment sums (Pébay 2008, eq. 2.1–2.3 with
                 * n_B = 1), in this order so each uses the previous lower moments. */
                double x = raw * sc;
                double n1 = a->n_valid[i], nn = n1 + 1;
                double delta = x - a->mean[i], dn = delta / nn, dn2 = dn * dn, term1 = delta * dn * n1;
                a->mean[i] += dn;
                a->m4[i] += term1 * dn2 * (nn * nn - 3 * nn + 3) + 6 * dn2 * a->m2[i] - 4 * dn * a->m3[i];
                a->m3[i] += term1 * dn * (nn - 2) - 3 * dn * a->m2[i];
                a->m2[i] += term1;
                a->n_valid[i]++;
                if (raw < a->zmin[i])
                        a->zmin[i] = raw;
                if (raw > a->zmax[i])
                        a->zmax[i] = raw;
                if (a->band.ref_disp)
                        rsd_band_acc_add(&a->band, i, x);
        }
        a->n_frames++;
        return 0;
}

int rsd_stats_acc_merge(rsd_stats_acc *dst, const rsd_stats_acc *src) {
        if (!dst || !src || !dst->n_valid || !src->n_valid || dst->width != src->width ||
            dst->height != src->height || dst->depth_scale != src->depth_scale ||
            !dst->band.ref_disp != !src->band.ref_disp ||
            (dst->band.ref_disp && (dst->band.fB != src->band.fB || dst->band.band_px != src->band.band_px)))
                return -EINVAL;
        if ((int64_t)dst->n_frames + src->n_frames > INT32_MAX)
                return -EOVERFLOW;
        size_t n = (size_t)dst->width * dst->height;
        for (size_t i = 0; i < n; i++) {
                double na = dst->n_valid[i], nb = src->n_valid[i];
                if (nb == 0)
                        continue;
                if (na == 0) {
                        dst->mean[i] = src->mean[i];
                        dst->m2[i] = src->m2[i];
                        dst->m3[i] = src->m3[i];
                        dst->m4[i] = src->m4[i];
                } else {
                        /* Pairwise combination (Pébay 2008, eq. 3.1) */
                        double nx = na + nb, d = src->mean[i] - dst->mean[i];
                        double d2 = d * d, d3 = d2 * d, d4 = d2 * d2;
                        double a2 = dst->m2[i], b2 = src->m2[i], a3 = dst->m3[i], b3 = src->m3[i];
                        dst->m4[i] = dst->m4[i] + src->m4[i] +
                                     d4 * na * nb * (na * na - na * nb + nb * nb) / (nx * nx * nx) +
                                     6 * d2 * (na * na * b2 + nb * nb * a2) / (nx * nx) +
                                     4 * d * (na * b3 - nb * a3) / nx;
                        dst->m3[i] = a3 + b3 + d3 * na * nb * (na - nb) / (nx * nx) +
                                     3 * d * (na * b2 - nb * a2) / nx;
                        dst->m2[i] = a2 + b2 + d2 * na * nb / nx;
                        dst->mean[i] += d * nb / nx;
                }
                dst->n_valid[i] += src->n_valid[i];
                if (dst->band.ref_disp) {
                        rsd_band_acc *x = &dst->band;
                        const rsd_band_acc *y = &src->band;
                        double ia = x->n_in[i], ib = y->n_in[i], ix = ia + ib;
                        if (ib > 0) {
                                double d = y->mean_in[i] - x->mean_in[i];
                                x->m2_in[i] += y->m2_in[i] + d * d * ia * ib / ix;
                                x->mean_in[i] += d * ib / ix;
                        }
                        x->n_in[i] = ix;
                        x->n_out[i] += y->n_out[i];
                }
                if (src->zmin[i] < dst->zmin[i])
                        dst->zmin[i] = src->zmin[i];
                if (src->zmax[i] > dst->zmax[i])
                        dst->zmax[i] = src->zmax[i];
        }
        dst->n_frames += src->n_frames;
        return 0;
}

void rsd_stats_params_init(rsd_stats_params *p) {
        *p = (rsd_stats_params){
                .bc_threshold = 5.0 / 9.0,
                .min_gap_units = 3.0,
                .min_gap_rel = 0.01,
        };
}

void rsd_stats_free(rsd_stats *s) {
        if (!s)
                return;
        free(s->n_valid);
        free(s->n_dropout);
        free(s->dropout_rate);
        free(s->mean_m);
        free(s->mean_offset_m);
        free(s->std_m);
        free(s->bimodality);
        free(s->minor_share);
        free(s->mode_gap_m);
        free(s->bimodal);
        free(s->range_m);
        free(s->n_outlier);
        free(s->mean_in_offset_m);
        free(s->m2_in);
        *s = (rsd_stats){ 0 };
}

int rsd_stats_finish(const rsd_stats_acc *a, const float *gt_m, const rsd_stats_params *p,
                     rsd_stats *ret) {
        rsd_stats_params defaults;
        if (!a || !a->n_valid || !ret)
                return -EINVAL;
        if (!p) {
                rsd_stats_params_init(&defaults);
                p = &defaults;
        }
        size_t n = (size_t)a->width * a->height;
        rsd_stats s = { .width = a->width, .height = a->height, .n_frames = a->n_frames };
        s.n_valid = malloc(n * sizeof(int32_t));
        s.n_dropout = malloc(n * sizeof(int32_t));
        s.dropout_rate = malloc(n * sizeof(float));
        s.mean_m = malloc(n * sizeof(float));
        s.mean_offset_m = malloc(n * sizeof(float));
        s.std_m = malloc(n * sizeof(float));
        s.bimodality = malloc(n * sizeof(float));
        s.minor_share = malloc(n * sizeof(float));
        s.mode_gap_m = malloc(n * sizeof(float));
        s.bimodal = malloc(n);
        s.range_m = malloc(n * sizeof(float));
        if (!s.n_valid || !s.n_dropout || !s.dropout_rate || !s.mean_m || !s.mean_offset_m || !s.std_m ||
            !s.bimodality || !s.minor_share || !s.mode_gap_m || !s.bimodal || !s.range_m) {
                rsd_stats_free(&s);
                return -ENOMEM;
        }
        if (a->band.ref_disp) {
                const rsd_band_acc *b = &a->band;
                s.band_px = b->band_px;
                s.n_outlier = malloc(n * sizeof(int32_t));
                s.mean_in_offset_m = malloc(n * sizeof(float));
                s.m2_in = malloc(n * sizeof(double));
                if (!s.n_outlier || !s.mean_in_offset_m || !s.m2_in) {
                        rsd_stats_free(&s);
                        return -ENOMEM;
                }
                for (size_t i = 0; i < n; i++) {
                        s.n_outlier[i] = (int32_t)b->n_out[i];
                        s.m2_in[i] = b->n_in[i] >= 2 ? b->m2_in[i] : 0;
                        s.mean_in_offset_m[i] = b->n_in[i] > 0 && gt_m && isfinite(gt_m[i]) && gt_m[i] > 0
                                                        ? (float)(b->mean_in[i] - gt_m[i])
                                                        : NAN;
                }
        }
        for (size_t i = 0; i < n; i++) {
                int32_t k = a->n_valid[i];
                double nv = k;
                s.n_valid[i] = k;
                s.n_dropout[i] = a->n_frames - k;
                s.dropout_rate[i] = a->n_frames > 0 ? (float)(a->n_frames - k) / a->n_frames : NAN;
                s.mean_m[i] = s.mean_offset_m[i] = s.std_m[i] = s.range_m[i] = NAN;
                s.bimodality[i] = s.minor_share[i] = s.mode_gap_m[i] = NAN;
                s.bimodal[i] = 0;
                if (k == 0)
                        continue;
                double mean = a->mean[i];
                s.mean_m[i] = (float)mean;
                s.range_m[i] = (float)((a->zmax[i] - a->zmin[i]) * a->depth_scale);
                if (gt_m && isfinite(gt_m[i]) && gt_m[i] > 0)
                        s.mean_offset_m[i] = (float)(mean - gt_m[i]);
                if (k < 2)
                        continue;
                double m2 = a->m2[i];
                s.std_m[i] = (float)sqrt(m2 / (nv - 1));
                if (k < 4 || !(m2 > 0))
                        continue;
                double g1 = sqrt(nv) * a->m3[i] / pow(m2, 1.5);
                double g2 = nv * a->m4[i] / (m2 * m2) - 3.0;
                double G1 = g1 * sqrt(nv * (nv - 1)) / (nv - 2);
                double G2 = ((nv + 1) * g2 + 6) * (nv - 1) / ((nv - 2) * (nv - 3));
                double bc = (G1 * G1 + 1) / (G2 + 3 * (nv - 1) * (nv - 1) / ((nv - 2) * (nv - 3)));
                double minor = 0.5 * (1 - fabs(g1) / sqrt(g1 * g1 + 4));
                double sd_pop = sqrt(m2 / nv);
                double gap = sd_pop / sqrt(minor * (1 - minor));
                s.bimodality[i] = (float)bc;
                s.minor_share[i] = (float)minor;
                s.mode_gap_m[i] = (float)gap;
                double need = fmax(p->min_gap_units * a->depth_scale, p->min_gap_rel * mean);
                s.bimodal[i] = bc > p->bc_threshold && gap >= need;
        }
        *ret = s;
        return 0;
}
