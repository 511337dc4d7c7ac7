/* Per-pixel features and measured statistics on synthetic scenes with known answers. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "common/util.h"
#include "daemon/noise/features.h"
#include "daemon/noise/stats.h"
#include "check.h"

#define CHECK_NEAR(a, b, tol)                                                                   \
        do {                                                                                    \
                double na_ = (a), nb_ = (b), nt_ = (tol);                                       \
                if (!(fabs(na_ - nb_) <= nt_)) {                                                \
                        fprintf(stderr, "%s:%d: CHECK failed: %s ≈ %s (%.6g vs %.6g, tol %.3g)\n", \
                                __FILE__, __LINE__, #a, #b, na_, nb_, nt_);                     \
                        check_failed_count++;                                                   \
                }                                                                               \
        } while (0)

#define W 200
#define H 120
static const double FX = 200, FY = 200, CX = 99.5, CY = 59.5, B = 0.05;

static float *P(const rsd_features *f, rsd_feature_id id) {
        return rsd_features_plane(f, id);
}

static rsd_features_input input(const float *z) {
        return (rsd_features_input){ .width = W, .height = H, .depth_m = z, .fx = FX, .fy = FY,
                                     .cx = CX, .cy = CY, .baseline_m = B };
}

/* Incidence angle between a plane normal n (facing the camera) and the ray of (u, v). */
static double ray_angle(const double n[3], int u, int v) {
        double r[3] = { (u - CX) / FX, (v - CY) / FY, 1 };
        double rn = sqrt(r[0] * r[0] + r[1] * r[1] + 1);
        return acos(fabs(n[0] * r[0] + n[1] * r[1] + n[2] * r[2]) / rn) * 180 / M_PI;
}

static void test_table(void) {
        for (int i = 0; i < _RSD_FEAT_MAX; i++) {
                const rsd_feature_info_t *fi = rsd_feature_info(i);
                CHECK(fi && fi->name && fi->unit && fi->description);
                CHECK(fi->hi > fi->lo && fi->n_bins > 0);
                CHECK_INT(rsd_feature_id_from_string(fi->name), i);
        }
        CHECK(rsd_feature_info(_RSD_FEAT_MAX) == NULL);
        CHECK_INT(rsd_feature_id_from_string("nope"), -EINVAL);
}

static void test_plane(void) {
        float *z = malloc(sizeof(float) * W * H);
        for (int i = 0; i < W * H; i++)
                z[i] = 1.5f;
        rsd_features_input in = input(z);
        rsd_features f;
        CHECK_INT(rsd_features_compute(&in, NULL, &f), 0);
        double n[3] = { 0, 0, -1 }, max_dn = 0, max_dth = 0;
        int hidden = 0, edged = 0;
        for (int v = 0; v < H; v++)
                for (int u = 0; u < W; u++) {
                        int i = v * W + u;
                        max_dn = fmax(max_dn, fabs(P(&f, RSD_FEAT_NORMAL_Z)[i] + 1));
                        max_dth = fmax(max_dth, fabs(P(&f, RSD_FEAT_THETA)[i] - ray_angle(n, u, v)));
                        hidden += P(&f, RSD_FEAT_VISIBLE)[i] != 1.0f;
                        edged += P(&f, RSD_FEAT_EDGE_DIST)[i] != RSD_FEATURE_FAR ||
                                 P(&f, RSD_FEAT_EDGE_OFFSET)[i] != RSD_FEATURE_FAR;
                }
        printf("plane: max |nz+1| %.2g, max |theta - ray angle| %.2g deg, centre theta %.3g\n", max_dn,
               max_dth, P(&f, RSD_FEAT_THETA)[60 * W + 100]);
        CHECK(max_dn < 1e-5);
        CHECK(max_dth < 0.01);
        CHECK(P(&f, RSD_FEAT_THETA)[60 * W + 100] < 0.3);
        CHECK_INT(hidden, 0);
        CHECK_INT(edged, 0);
        CHECK_NEAR(P(&f, RSD_FEAT_DISPARITY)[0], FX * B / 1.5, 1e-4);
        CHECK_NEAR(P(&f, RSD_FEAT_BAND)[60 * W + 3], 3 - FX * B / 1.5, 1e-4);
        /* position and border */
        CHECK_INT(P(&f, RSD_FEAT_BORDER_DIST)[0], 0);
        CHECK_INT(P(&f, RSD_FEAT_BORDER_DIST)[7 * W + 5], 5);
        CHECK_INT(P(&f, RSD_FEAT_BORDER_DIST)[60 * W + 196], 3);
        CHECK_INT(P(&f, RSD_FEAT_BORDER_DIST)[117 * W + 100], 2);
        CHECK_INT(P(&f, RSD_FEAT_COLUMN)[7 * W + 5], 5);
        CHECK_INT(P(&f, RSD_FEAT_ROW)[7 * W + 5], 7);
        CHECK_INT(P(&f, RSD_FEAT_GT_CLASS)[0], 1);
        CHECK(isnan(P(&f, RSD_FEAT_LUMA)[0]) && isnan(P(&f, RSD_FEAT_IR)[0]));
        CHECK(isnan(P(&f, RSD_FEAT_PROJECTOR_LIT)[0]));
        rsd_features_free(&f);
        free(z);
}

static void test_slant(void) {
        /* Plane through (0, 0, z0) rotated 60° about the vertical axis: depth grows with u. */
        const double z0 = 1.5, t = tan(60 * M_PI / 180);
        double n[3] = { sin(60 * M_PI / 180), 0, -cos(60 * M_PI / 180) };
        float *z = malloc(sizeof(float) * W * H);
        /* Keep the plane in front of the camera: narrow the view to |xn| <= 0.4 with fx. */
        for (int v = 0; v < H; v++)
                for (int u = 0; u < W; u++)
                        z[v * W + u] = (float)(z0 / (1 - (u - CX) / (FX * 1.25) * t));
        rsd_features_input in = input(z);
        in.fx = FX * 1.25;
        rsd_features f;
        CHECK_INT(rsd_features_compute(&in, NULL, &f), 0);
        double max_dth = 0;
        int edged = 0;
        for (int v = 0; v < H; v++)
                for (int u = 0; u < W; u++) {
                        int i = v * W + u;
                        double r[3] = { (u - CX) / in.fx, (v - CY) / FY, 1 }, rn = sqrt(r[0] * r[0] + r[1] * r[1] + 1);
                        double th = acos(fabs(n[0] * r[0] + n[2]) / rn) * 180 / M_PI;
                        max_dth = fmax(max_dth, fabs(P(&f, RSD_FEAT_THETA)[i] - th));
                        edged += P(&f, RSD_FEAT_EDGE_DIST)[i] != RSD_FEATURE_FAR;
                }
        int c = 60 * W + 100;
        printf("slant 60: centre theta %.3f theta_x %.3f theta_y %.3f, max |theta - analytic| %.2g deg, "
               "corner theta_x %.2f theta_y %.2f\n",
               P(&f, RSD_FEAT_THETA)[c], P(&f, RSD_FEAT_THETA_X)[c], P(&f, RSD_FEAT_THETA_Y)[c], max_dth,
               P(&f, RSD_FEAT_THETA_X)[0], P(&f, RSD_FEAT_THETA_Y)[0]);
        CHECK(max_dth < 0.05);
        /* the centre pixel's ray is 0.5 px right of the axis, so theta_x = 60° + atan(0.5/fx) */
        CHECK_NEAR(P(&f, RSD_FEAT_THETA_X)[c], 60 + atan(0.5 / in.fx) * 180 / M_PI, 0.02);
        CHECK_NEAR(P(&f, RSD_FEAT_THETA_Y)[c], 0, 0.2);
        CHECK_NEAR(P(&f, RSD_FEAT_NORMAL_X)[c], n[0], 1e-3);
        CHECK_NEAR(P(&f, RSD_FEAT_NORMAL_Z)[c], n[2], 1e-3);
        CHECK_INT(edged, 0);
        rsd_features_free(&f);

        /* Mirrored: depth grows with v → theta_y ≈ +60 at the centre column. */
        for (int v = 0; v < H; v++)
                for (int u = 0; u < W; u++)
                        z[v * W + u] = (float)(z0 / (1 - (v - CY) / (FY * 2) * t));
        in.fx = FX;
        in.fy = FY * 2;
        CHECK_INT(rsd_features_compute(&in, NULL, &f), 0);
        printf("tilt 60 about x: centre theta_x %.3f theta_y %.3f\n", P(&f, RSD_FEAT_THETA_X)[c],
               P(&f, RSD_FEAT_THETA_Y)[c]);
        CHECK_NEAR(P(&f, RSD_FEAT_THETA_Y)[c], 60, 0.2);
        CHECK_NEAR(P(&f, RSD_FEAT_THETA_X)[c], 0, 0.2);
        rsd_features_free(&f);
        free(z);
}

/* Wall at 2 m, box at 1 m over columns [80, 120) and rows [40, 80). */
static void test_box(void) {
        const int a = 80, b = 120, r0 = 40, r1 = 80;
        const double zb = 2.0, zf = 1.0, dd = FX * B * (1 / zf - 1 / zb);    /* 5 px */
        float *z = malloc(sizeof(float) * W * H);
        for (int v = 0; v < H; v++)
                for (int u = 0; u < W; u++)
                        z[v * W + u] = (u >= a && u < b && v >= r0 && v < r1) ? (float)zf : (float)zb;
        rsd_features_input in = input(z);
        rsd_features f;
        CHECK_INT(rsd_features_compute(&in, NULL, &f), 0);
        const float *vis = P(&f, RSD_FEAT_VISIBLE), *ed = P(&f, RSD_FEAT_EDGE_DIST),
                    *off = P(&f, RSD_FEAT_EDGE_OFFSET), *side = P(&f, RSD_FEAT_EDGE_SIDE);
        int bad_vis = 0, hidden = 0;
        for (int v = 0; v < H; v++)
                for (int u = 0; u < W; u++) {
                        bool in_rows = v >= r0 && v < r1;
                        double gap = a - u;   /* px left of the box */
                        bool expect_hidden = in_rows && gap > 0 && gap < dd;
                        bool expect_visible = !in_rows || u >= a || gap > dd;
                        float s = vis[v * W + u];
                        hidden += s == 0.0f;
                        if ((expect_hidden && s != 0.0f) || (expect_visible && s != 1.0f))
                                bad_vis++;
                }
        printf("box: shadow width %.1f px, hidden pixels %d (%d rows), row 60 vis[70..81] =", dd, hidden, r1 - r0);
        for (int u = 70; u < 82; u++)
                printf(" %.0f", vis[60 * W + u]);
        printf("\n");
        CHECK_INT(bad_vis, 0);
        CHECK_INT(hidden, (r1 - r0) * 4);
        int row = 60 * W;
        printf("box row 60: edge_dist u=60 %.1f u=79 %.1f u=80 %.1f u=100 %.1f u=150 %.1f; offset u=75 %.0f u=80 %.0f "
               "u=100 %.0f u=125 %.0f\n",
               ed[row + 60], ed[row + 79], ed[row + 80], ed[row + 100], ed[row + 150], off[row + 75], off[row + 80],
               off[row + 100], off[row + 125]);
        CHECK_INT(ed[row + 79], 0);
        CHECK_INT(ed[row + 80], 0);
        CHECK_INT(ed[row + 119], 0);
        CHECK_INT(ed[row + 120], 0);
        CHECK_NEAR(ed[row + 60], 19, 1e-4);
        CHECK_NEAR(ed[row + 150], 30, 1e-4);
        CHECK_NEAR(ed[row + 100], 19, 1e-4);
        CHECK_NEAR(ed[10 * W + 100], 29, 1e-4);                  /* above the box: to row 39 */
        CHECK_NEAR(ed[10 * W + 60], hypot(80 - 60, 39 - 10), 1e-3); /* to the corner */
        for (int u = 50; u < 79; u++)
                CHECK(ed[row + u] > ed[row + u + 1]);            /* grows away from the edge */
        CHECK_INT(off[row + 75], -5);
        CHECK_INT(side[row + 75], -1);
        CHECK_INT(off[row + 79], -1);
        CHECK_INT(off[row + 80], 0);
        CHECK_INT(side[row + 80], 1);
        CHECK_INT(off[row + 100], -19);
        CHECK_INT(side[row + 100], 1);
        CHECK_INT(off[row + 119], 0);
        CHECK_INT(off[row + 125], 6);
        CHECK_INT(side[row + 125], -1);
        CHECK(off[10 * W + 100] == RSD_FEATURE_FAR && isnan(side[10 * W + 100]));
        /* Normals do not difference across the jump: the box's border pixel faces the camera. */
        CHECK_NEAR(P(&f, RSD_FEAT_NORMAL_Z)[row + 80], -1, 1e-5);
        CHECK_NEAR(P(&f, RSD_FEAT_NORMAL_Z)[row + 79], -1, 1e-5);
        CHECK_NEAR(P(&f, RSD_FEAT_NORMAL_Z)[40 * W + 100], -1, 1e-5);
        rsd_features_free(&f);

        /* A projector on the left (negative baseline) shadows the right side instead. */
        rsd_features_params p;
        rsd_features_params_init(&p);
        p.projector_baseline_m = -B;
        CHECK_INT(rsd_features_compute(&in, &p, &f), 0);
        const float *lit = P(&f, RSD_FEAT_PROJECTOR_LIT);
        CHECK_INT(lit[row + 120], 0);
        CHECK_INT(lit[row + 123], 0);
        CHECK_INT(lit[row + 124], 1);     /* a tie: grazing, not hidden */
        CHECK_INT(lit[row + 119], 1);
        CHECK_INT(lit[row + 78], 1);
        rsd_features_free(&f);

        /* A hole: undefined geometry there, and not an edge. */
        z[row + 30] = 0;
        CHECK_INT(rsd_features_compute(&in, NULL, &f), 0);
        CHECK(isnan(P(&f, RSD_FEAT_Z)[row + 30]) && isnan(P(&f, RSD_FEAT_THETA)[row + 30]) &&
              isnan(P(&f, RSD_FEAT_VISIBLE)[row + 30]) && isnan(P(&f, RSD_FEAT_EDGE_DIST)[row + 30]));
        CHECK_INT(P(&f, RSD_FEAT_GT_CLASS)[row + 30], 0);
        CHECK_NEAR(P(&f, RSD_FEAT_NORMAL_Z)[row + 31], -1, 1e-5);
        CHECK_NEAR(P(&f, RSD_FEAT_EDGE_DIST)[row + 31], 48, 1e-4);
        rsd_features_free(&f);
        free(z);
}

static void test_distance(void) {
        enum { w = 37, h = 23 };
        uint8_t m[w * h];
        float d[w * h];
        rsd_rng rng;
        rsd_rng_seed(&rng, 7);
        for (int i = 0; i < w * h; i++)
                m[i] = rsd_rng_uniform(&rng) < 0.02;
        CHECK_INT(rsd_features_distance(w, h, m, d), 0);
        double worst = 0;
        for (int y = 0; y < h; y++)
                for (int x = 0; x < w; x++) {
                        double best = RSD_FEATURE_FAR;
                        for (int j = 0; j < w * h; j++)
                                if (m[j])
                                        best = fmin(best, hypot(j % w - x, j / w - y));
                        worst = fmax(worst, fabs(best - d[y * w + x]));
                }
        printf("edt vs brute force: max error %.2g\n", worst);
        CHECK(worst < 1e-4);
        memset(m, 0, sizeof(m));
        CHECK_INT(rsd_features_distance(w, h, m, d), 0);
        CHECK(d[0] == RSD_FEATURE_FAR && d[w * h - 1] == RSD_FEATURE_FAR);
}

static void test_photometric(void) {
        float *z = malloc(sizeof(float) * W * H);
        uint8_t *rgb = malloc(3 * W * H), *ir = malloc(W * H);
        for (int v = 0; v < H; v++)
                for (int u = 0; u < W; u++) {
                        int i = v * W + u;
                        z[i] = 1.0f;
                        /* left half: 4 px checkerboard black/white; right half: flat grey */
                        uint8_t c = u < W / 2 ? (((u / 4) + (v / 4)) % 2 ? 255 : 0) : 128;
                        rgb[3 * i] = rgb[3 * i + 1] = rgb[3 * i + 2] = c;
                        ir[i] = c;
                }
        rsd_features_input in = input(z);
        in.color = rgb;
        in.ir = ir;
        rsd_features f;
        CHECK_INT(rsd_features_compute(&in, NULL, &f), 0);
        int ck = 60 * W + 50, fl = 60 * W + 150;
        const float *L = P(&f, RSD_FEAT_LUMA), *T = P(&f, RSD_FEAT_TEXTURE), *Hl = P(&f, RSD_FEAT_HIGHLIGHT);
        printf("photometric: checker luma %.3f texture %.3f highlight %.3f | flat luma %.3f texture %.3f "
               "highlight %.3f | ir %.3f ir_texture %.3f ir_sat %.3f\n",
               L[ck], T[ck], Hl[ck], L[fl], T[fl], Hl[fl], P(&f, RSD_FEAT_IR)[fl], P(&f, RSD_FEAT_IR_TEXTURE)[ck],
               P(&f, RSD_FEAT_IR_SATURATION)[ck]);
        CHECK(L[ck] == 0.0f || L[ck] == 1.0f);
        CHECK_NEAR(L[fl], 0.2158605, 1e-4);     /* sRGB 128 in linear light */
        CHECK(T[ck] > 0.45 && T[ck] <= 0.5);
        CHECK_NEAR(T[fl], 0, 1e-6);
        CHECK(Hl[ck] > 0.35 && Hl[ck] < 0.65);
        CHECK_NEAR(Hl[fl], 0, 1e-6);
        CHECK_NEAR(P(&f, RSD_FEAT_IR)[fl], 128 / 255.0, 1e-6);
        CHECK(P(&f, RSD_FEAT_IR_TEXTURE)[ck] > 0.45);
        CHECK_NEAR(P(&f, RSD_FEAT_IR_TEXTURE)[fl], 0, 1e-6);
        CHECK(P(&f, RSD_FEAT_IR_SATURATION)[ck] > 0.35);
        rsd_features_free(&f);

        /* argument checks */
        in.baseline_m = 0;
        CHECK_INT(rsd_features_compute(&in, NULL, &f), -EINVAL);
        in.baseline_m = B;
        in.width = 0;
        CHECK_INT(rsd_features_compute(&in, NULL, &f), -EINVAL);
        free(z);
        free(rgb);
        free(ir);
}

/* Frames with known per-pixel bias, std and dropout; two special pixels: a 50/50 flicker
 * between 1.00 and 1.05 m, and Z16 rounding between two adjacent codes. */
static void test_stats(void) {
        enum { w = 16, h = 8, n = w * h, N = 400 };
        const double scale = 1e-4;
        double mu[n], bias[n], sd[n], pd[n];
        float gt[n];
        uint16_t frame[n];
        for (int i = 0; i < n; i++) {
                mu[i] = 0.8 + 0.02 * i;
                gt[i] = (float)mu[i];
                bias[i] = 0.001 * ((i % 7) - 3);
                sd[i] = 0.001 + 0.0001 * (i % 50);
                pd[i] = 0.6 * i / n;
        }
        const int flick = 5, quant = 6, gauss = 7;
        rsd_stats_acc all, half[2];
        CHECK_INT(rsd_stats_acc_init(&all, w, h, scale), 0);
        CHECK_INT(rsd_stats_acc_init(&half[0], w, h, scale), 0);
        CHECK_INT(rsd_stats_acc_init(&half[1], w, h, scale), 0);
        rsd_rng rng;
        rsd_rng_seed(&rng, 42);
        for (int t = 0; t < N; t++) {
                for (int i = 0; i < n; i++) {
                        double x = mu[i] + bias[i] + sd[i] * rsd_rng_gauss(&rng);
                        if (i == flick)
                                x = (rsd_rng_uniform(&rng) < 0.5 ? 1.00 : 1.05) + 0.001 * rsd_rng_gauss(&rng);
                        else if (i == quant)
                                x = mu[i] + (t % 2) * scale;
                        else if (i == gauss)
                                x = mu[i] + 0.005 * rsd_rng_gauss(&rng);
                        bool drop = i != flick && i != quant && i != gauss && rsd_rng_uniform(&rng) < pd[i];
                        frame[i] = drop ? 0 : (uint16_t)lround(x / scale);
                }
                CHECK_INT(rsd_stats_acc_add(&all, frame), 0);
                CHECK_INT(rsd_stats_acc_add(&half[t < 150 ? 0 : 1], frame), 0);
        }
        CHECK_INT(rsd_stats_acc_merge(&half[0], &half[1]), 0);

        rsd_stats s, sm;
        CHECK_INT(rsd_stats_finish(&all, gt, NULL, &s), 0);
        CHECK_INT(rsd_stats_finish(&half[0], gt, NULL, &sm), 0);
        int bad = 0;
        double worst_mean = 0, worst_sd = 0, worst_p = 0, worst_merge = 0;
        for (int i = 0; i < n; i++) {
                if (i == flick || i == quant || i == gauss)
                        continue;
                int k = s.n_valid[i];
                CHECK_INT(k + s.n_dropout[i], N);
                /* 5 standard errors, plus half a Z16 step for the rounding */
                double zm = fabs(s.mean_offset_m[i] - bias[i]) / (sd[i] / sqrt(k) + scale / 2);
                double zs = fabs(s.std_m[i] - sd[i]) / (sd[i] / sqrt(2.0 * (k - 1)) + scale / 2);
                double zp = fabs(s.dropout_rate[i] - pd[i]) / (sqrt(pd[i] * (1 - pd[i]) / N) + 1.0 / N);
                worst_mean = fmax(worst_mean, zm);
                worst_sd = fmax(worst_sd, zs);
                worst_p = fmax(worst_p, zp);
                bad += zm > 5 || zs > 5 || zp > 5 || s.bimodal[i];
                worst_merge = fmax(worst_merge, fabs(s.std_m[i] - sm.std_m[i]) / s.std_m[i] +
                                                        fabs(s.mean_offset_m[i] - sm.mean_offset_m[i]) +
                                                        fabs(s.bimodality[i] - sm.bimodality[i]));
                CHECK_INT(s.n_valid[i], sm.n_valid[i]);
        }
        printf("stats: worst |error|/SE: mean offset %.2f, std %.2f, dropout %.2f; merge vs sequential %.2g\n",
               worst_mean, worst_sd, worst_p, worst_merge);
        CHECK_INT(bad, 0);
        CHECK(worst_merge < 1e-6);
        printf("stats: flicker BC %.3f minor %.3f gap %.4f bimodal %d | gaussian BC %.3f bimodal %d | "
               "Z16 rounding BC %.3f gap %.5f bimodal %d\n",
               s.bimodality[flick], s.minor_share[flick], s.mode_gap_m[flick], s.bimodal[flick], s.bimodality[gauss],
               s.bimodal[gauss], s.bimodality[quant], s.mode_gap_m[quant], s.bimodal[quant]);
        CHECK(s.bimodal[flick] && s.bimodality[flick] > 0.8);
        CHECK_NEAR(s.minor_share[flick], 0.5, 0.1);
        CHECK_NEAR(s.mode_gap_m[flick], 0.05, 0.005);
        CHECK(!s.bimodal[gauss] && s.bimodality[gauss] < 0.45);
        CHECK(!s.bimodal[quant]);
        CHECK_NEAR(s.range_m[quant], scale, 1e-9);
        rsd_stats_free(&s);
        rsd_stats_free(&sm);

        /* all dropout: undefined moments, rate 1 */
        memset(frame, 0, sizeof(frame));
        rsd_stats_acc z;
        CHECK_INT(rsd_stats_acc_init(&z, w, h, scale), 0);
        CHECK_INT(rsd_stats_acc_add(&z, frame), 0);
        CHECK_INT(rsd_stats_finish(&z, NULL, NULL, &s), 0);
        CHECK(s.dropout_rate[0] == 1.0f && isnan(s.mean_m[0]) && isnan(s.std_m[0]) && isnan(s.bimodality[0]));
        rsd_stats_free(&s);
        rsd_stats_acc_done(&z);
        CHECK_INT(rsd_stats_acc_init(&z, w + 1, h, scale), 0);
        CHECK_INT(rsd_stats_acc_merge(&z, &all), -EINVAL);      /* sizes differ */
        rsd_stats_acc_done(&z);
        rsd_stats_acc_done(&all);
        rsd_stats_acc_done(&half[0]);
        rsd_stats_acc_done(&half[1]);
        CHECK_INT(rsd_stats_acc_init(&z, w, h, 0), -EINVAL);
}

int main(void) {
        test_table();
        test_plane();
        test_slant();
        test_box();
        test_distance();
        test_photometric();
        test_stats();
        return check_report("test_noise_features");
}
