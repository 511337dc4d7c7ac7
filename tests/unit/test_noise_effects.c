/* The noise-effect library: every effect's sampler agrees with its prediction (dropout rate
 * and valid-depth mean/std per feature bin), composition, determinism, lookup, bounds,
 * per-camera defaults and Intel's RMS anchor (effects.md §1.2). */
#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "common/util.h"
#include "daemon/noise/effects.h"
#include "tests/unit/check.h"

#define W 200
#define H 200
#define NBINS 10
#define FRAMES 50

typedef double (*setup_fn)(int u, int v, rsd_pixel_features *f);

/* A depth sweep that is continuous over pixels (row adds a sub-column step), so bins hold
 * many distinct disparities. */
static double sweep(int u, int v, double lo, double hi) {
        return lo + (hi - lo) * (u + v / (double)H) / W;
}
static double lin(int u, double lo, double hi) {
        return lo + (hi - lo) * u / (W - 1.0);
}
static double logsweep(int u, double lo, double hi) {
        return exp(lin(u, log(lo), log(hi)));
}

static double set_zsweep(int u, int v, rsd_pixel_features *f) {
        rsd_pixel_features_init(f, sweep(u, v, 0.5, 3.0), u, v);
        return f->z;
}
static double set_flat(int u, int v, rsd_pixel_features *f) {
        /* scattered over 3 mm so Z16 rounding errors spread evenly */
        double x = (u * H + v) * 0.6180339887498949;
        rsd_pixel_features_init(f, 1.5 + 0.003 * (x - floor(x)), u, v);
        return f->z;
}
static double set_band(int u, int v, rsd_pixel_features *f) {
        rsd_pixel_features_init(f, lin(v, 0.5, 2.0), u, v);
        return f->z;
}
static double set_occ(int u, int v, rsd_pixel_features *f) {
        set_flat(u, v, f);
        f->visible_right = (v % NBINS) >= u / (W / NBINS); /* hidden share rises with the bin */
        return f->z;
}
static double set_albedo(int u, int v, rsd_pixel_features *f) {
        set_flat(u, v, f);
        f->ir = logsweep(u, 0.003, 1.0);
        return f->z;
}
static double set_angle(int u, int v, rsd_pixel_features *f) {
        set_flat(u, v, f);
        f->theta_x = lin(u, 0, 85 * M_PI / 180);
        f->theta_y = lin(v, 0, 80 * M_PI / 180);
        f->theta = fmax(f->theta_x, f->theta_y);
        return f->z;
}
static double set_grazing(int u, int v, rsd_pixel_features *f) {
        set_flat(u, v, f);
        f->theta = lin(u, 60 * M_PI / 180, 89 * M_PI / 180);
        return f->z;
}
static double set_range(int u, int v, rsd_pixel_features *f) {
        rsd_pixel_features_init(f, sweep(u, v, 0.1, 6.5), u, v);
        return f->z;
}
static double set_edge(int u, int v, rsd_pixel_features *f) {
        rsd_pixel_features_init(f, 2.0 + 0.001 * v, u, v);
        f->near_edge_offset = -(0.8 * (u / (W / NBINS)) + 0.2 * (v % 4));
        f->near_edge_z = 1.0;
        f->edge_dist = fabs(f->near_edge_offset);
        return f->z;
}
static double set_spec(int u, int v, rsd_pixel_features *f) {
        set_flat(u, v, f);
        f->highlight = lin(u, 0, 1);
        return f->z;
}
static double set_tex(int u, int v, rsd_pixel_features *f) {
        set_flat(u, v, f);
        f->texture = logsweep(u, 1e-4, 1.0);
        return f->z;
}
static double set_proj(int u, int v, rsd_pixel_features *f) {
        set_flat(u, v, f);
        f->texture = logsweep(u, 1e-4, 0.5);
        f->projector_lit = v % 2 == 0;
        return f->z;
}

static rsd_noise_camera test_camera(rsd_noise_camera_kind kind) {
        rsd_noise_camera cam;
        if (kind == RSD_NOISE_D435)
                rsd_noise_camera_nominal(kind, 848, 480, &cam);
        else
                rsd_noise_camera_nominal(kind, 1280, 720, &cam);
        /* a small synthetic image with the mode's intrinsics; 100 µm unit keeps Z16 rounding small */
        cam.width = W;
        cam.height = H;
        cam.depth_scale = 1e-4;
        return cam;
}

/* Samples FRAMES frames and compares, per column bin, the dropout rate with the mean
 * predicted p (|rate − p̄| < 4·√(p̄(1−p̄)/n) + 0.002) and the valid returns' mean and std
 * about the predicted mean (std within 10%, Z16 rounding u²/12 added to the prediction). */
static void scenario(const char *name, const char *ids, rsd_noise_camera_kind kind, const char *overrides,
                     setup_fn fn) {
        rsd_noise_model *m = NULL;
        int r = rsd_noise_model_new_from_list(kind, ids, &m);
        CHECK_INT(r, 0);
        if (r < 0)
                return;
        if (overrides)
                CHECK_INT(rsd_noise_model_set_overrides(m, overrides), 0);
        rsd_noise_camera cam = test_camera(kind);
        rsd_pixel_features *feat = calloc(W * H, sizeof(*feat));
        rsd_pixel_pred *pred = calloc(W * H, sizeof(*pred));
        float *clean = calloc(W * H, sizeof(*clean));
        uint16_t *out = calloc(W * H, sizeof(*out));
        double u2 = cam.depth_scale * cam.depth_scale / 12;
        struct { double n, drop, sp, nv, sr, sr2, sv, sb; } b[NBINS];
        memset(b, 0, sizeof(b));
        for (int v = 0; v < H; v++)
                for (int u = 0; u < W; u++) {
                        int i = v * W + u;
                        clean[i] = (float)fn(u, v, &feat[i]);
                        feat[i].z = clean[i];
                        CHECK_INT(rsd_noise_model_predict(m, &cam, &feat[i], -1, &pred[i]), 0);
                }
        for (int t = 0; t < FRAMES; t++) {
                CHECK_INT(rsd_noise_model_sample(m, &cam, clean, feat, 1000 + (uint64_t)t, out), 0);
                for (int i = 0; i < W * H; i++) {
                        int k = (i % W) / (W / NBINS);
                        b[k].n++;
                        b[k].sp += pred[i].p;
                        if (!out[i]) {
                                b[k].drop++;
                                continue;
                        }
                        double res = out[i] * cam.depth_scale - pred[i].mean_z;
                        b[k].nv++;
                        b[k].sr += res;
                        b[k].sr2 += res * res;
                        b[k].sv += pred[i].std_z * pred[i].std_z + u2;
                        b[k].sb += pred[i].mean_z - clean[i];
                }
        }
        printf("%-22s bin      p_pred    p_emp   std_pred(mm) std_emp(mm)  mean_res(mm) bias_pred(mm)\n", name);
        for (int k = 0; k < NBINS; k++) {
                double pb = b[k].sp / b[k].n, rate = b[k].drop / b[k].n;
                double tol = 4 * sqrt(pb * (1 - pb) / b[k].n) + 0.002;
                bool ok = fabs(rate - pb) < tol;
                double sp = NAN, se = NAN, mr = NAN;
                if (b[k].nv >= 500) {
                        sp = sqrt(b[k].sv / b[k].nv);
                        mr = b[k].sr / b[k].nv;
                        se = sqrt(b[k].sr2 / b[k].nv - mr * mr);
                        if (sp > 2 * cam.depth_scale)
                                ok = ok && fabs(se / sp - 1) < 0.10;
                        else /* only Z16 rounding left: u/√12 up to the spread of the offsets */
                                ok = ok && fabs(se - sp) < 0.5 * cam.depth_scale;
                        ok = ok && fabs(mr) < 4 * sp / sqrt(b[k].nv) + 0.5 * cam.depth_scale;
                }
                printf("%-22s %2d  %9.5f %9.5f %12.4f %12.4f %12.4f %12.4f%s\n", "", k, pb, rate,
                       sp * 1e3, se * 1e3, mr * 1e3, b[k].nv ? b[k].sb / b[k].nv * 1e3 : NAN,
                       ok ? "" : "  <-- FAIL");
                if (!ok)
                        fprintf(stderr, "%s bin %d: sampler disagrees with prediction\n", name, k);
                CHECK(ok);
        }
        free(feat);
        free(pred);
        free(clean);
        free(out);
        rsd_noise_model_free(m);
}

static void predict1(const char *ids, rsd_noise_camera_kind kind, const rsd_pixel_features *f,
                     rsd_pixel_pred *p) {
        rsd_noise_model *m = NULL;
        CHECK_INT(rsd_noise_model_new_from_list(kind, ids, &m), 0);
        rsd_noise_camera cam = test_camera(kind);
        CHECK_INT(rsd_noise_model_predict(m, &cam, f, -1, p), 0);
        rsd_noise_model_free(m);
}

static void test_composition(void) {
        rsd_pixel_features f;
        rsd_pixel_features_init(&f, 2.0, 100, 100);
        f.visible_right = false;
        f.theta_x = 1.2;
        f.theta_y = 0.6;
        f.texture = 0.01;
        rsd_pixel_pred a, b, ab, c, abc;
        predict1("random_dropout", RSD_NOISE_D435, &f, &a);
        predict1("occlusion_shadow", RSD_NOISE_D435, &f, &b);
        predict1("random_dropout,occlusion_shadow", RSD_NOISE_D435, &f, &ab);
        printf("composition: p1=%.4f p2=%.4f p12=%.6f expect %.6f\n", a.p, b.p, ab.p,
               1 - (1 - a.p) * (1 - b.p));
        CHECK(fabs(ab.p - (1 - (1 - a.p) * (1 - b.p))) < 1e-12);
        predict1("axial_noise", RSD_NOISE_D435, &f, &a);
        predict1("incidence_angle", RSD_NOISE_D435, &f, &b);
        predict1("axial_noise,incidence_angle", RSD_NOISE_D435, &f, &ab);
        printf("composition: sd1=%.4f sd2=%.4f sd12=%.6f expect %.6f px\n", a.sigma_d, b.sigma_d,
               ab.sigma_d, sqrt(a.sigma_d * a.sigma_d + b.sigma_d * b.sigma_d));
        CHECK(fabs(ab.sigma_d * ab.sigma_d - (a.sigma_d * a.sigma_d + b.sigma_d * b.sigma_d)) < 1e-12);
        CHECK(a.sigma_d > 0 && b.sigma_d > 0);
        predict1("quantization", RSD_NOISE_D435, &f, &b);
        predict1("axial_noise,quantization", RSD_NOISE_D435, &f, &ab);
        CHECK(fabs(ab.sigma_d * ab.sigma_d - (a.sigma_d * a.sigma_d + 1.0 / (32 * 32 * 12))) < 1e-12);
        /* biases add in disparity */
        predict1("subpixel_ripple", RSD_NOISE_D435, &f, &a);
        predict1("calibration_warp", RSD_NOISE_D435, &f, &c);
        rsd_noise_model *m = NULL;
        CHECK_INT(rsd_noise_model_new_from_list(RSD_NOISE_D435, "subpixel_ripple,calibration_warp", &m), 0);
        CHECK_INT(rsd_noise_model_set_param(m, "calibration_warp.delta", 0.1), 0);
        rsd_noise_camera cam = test_camera(RSD_NOISE_D435);
        CHECK_INT(rsd_noise_model_predict(m, &cam, &f, -1, &abc), 0);
        CHECK(fabs(abc.bias_d - (a.bias_d + 0.1)) < 1e-12);
        /* only_effect restricts to one effect */
        CHECK_INT(rsd_noise_model_predict(m, &cam, &f, 1, &abc), 0);
        CHECK(fabs(abc.bias_d - 0.1) < 1e-12);
        CHECK_INT(rsd_noise_model_predict(m, &cam, &f, 2, &abc), -EINVAL);
        /* the depth bias is fB/(d + b_d) − z: a positive disparity bias reads nearer */
        double fB = cam.fx * cam.baseline_m;
        CHECK(fabs(abc.bias_z - (fB / (fB / 2.0 + 0.1) - 2.0)) < 1e-12);
        CHECK(abc.bias_z < 0);
        rsd_noise_model_free(m);
}

static void test_determinism(void) {
        rsd_noise_model *m = NULL;
        CHECK_INT(rsd_noise_model_new_from_list(RSD_NOISE_D435,
                                                "axial_noise,random_dropout,edge_flying_pixels", &m), 0);
        rsd_noise_camera cam = test_camera(RSD_NOISE_D435);
        rsd_pixel_features *feat = calloc(W * H, sizeof(*feat));
        float *clean = calloc(W * H, sizeof(*clean));
        uint16_t *a = calloc(W * H, sizeof(*a)), *b = calloc(W * H, sizeof(*b));
        for (int i = 0; i < W * H; i++)
                clean[i] = (float)set_edge(i % W, i / W, &feat[i]);
        CHECK_INT(rsd_noise_model_sample(m, &cam, clean, feat, 42, a), 0);
        CHECK_INT(rsd_noise_model_sample(m, &cam, clean, feat, 42, b), 0);
        CHECK(memcmp(a, b, W * H * sizeof(*a)) == 0);
        CHECK_INT(rsd_noise_model_sample(m, &cam, clean, feat, 43, b), 0);
        int diff = 0;
        for (int i = 0; i < W * H; i++)
                diff += a[i] != b[i];
        printf("determinism: seed 42 twice identical; seed 43 differs in %d of %d pixels\n", diff, W * H);
        CHECK(diff > W * H / 2);
        /* no ground truth → 0 */
        clean[0] = 0;
        clean[1] = NAN;
        CHECK_INT(rsd_noise_model_sample(m, &cam, clean, feat, 42, b), 0);
        CHECK(b[0] == 0 && b[1] == 0);
        CHECK_INT(rsd_noise_model_sample(m, NULL, clean, feat, 42, b), -EINVAL);

        /* a plan drawn in row bands, in any order, is the frame rsd_noise_model_sample draws */
        rsd_noise_plan *plan = NULL;
        CHECK_INT(rsd_noise_model_sample(m, &cam, clean, feat, 42, a), 0);
        CHECK_INT(rsd_noise_plan_new(m, &cam, clean, feat, &plan), 0);
        memset(b, 0xff, W * H * sizeof(*b));
        CHECK_INT(rsd_noise_plan_sample(plan, 42, H / 3, H, b), 0);
        CHECK_INT(rsd_noise_plan_sample(plan, 42, 0, H / 3, b), 0);
        CHECK(memcmp(a, b, W * H * sizeof(*a)) == 0);
        CHECK_INT(rsd_noise_plan_sample(plan, 42, 0, H + 1, b), -EINVAL);
        CHECK(rsd_noise_plan_bytes(plan) >= (size_t)W * H * 16);
        rsd_noise_plan_free(plan);
        free(feat);
        free(clean);
        free(a);
        free(b);
        rsd_noise_model_free(m);
}

static void test_lookup_and_bounds(void) {
        const rsd_effect_desc *d = NULL;
        static const char *required[] = { "axial_noise", "invalid_band", "occlusion_shadow",
                "low_albedo_dropout", "incidence_angle", "range_limit", "edge_flying_pixels",
                "specular_dropout", "textureless_dropout", "random_dropout", "gaussian_noise" };
        for (size_t i = 0; i < sizeof(required) / sizeof(required[0]); i++) {
                CHECK_INT(rsd_effect_lookup(required[i], &d), 0);
                CHECK(d && d->cause && strlen(d->cause) > 20 && d->predict);
        }
        for (int i = 0; i < rsd_effect_count(); i++) {
                const rsd_effect_desc *e = rsd_effect_at(i);
                for (int j = 0; j < e->n_params; j++)
                        for (int c = 0; c < RSD_NOISE_CAMERA_COUNT; c++) {
                                const rsd_effect_param *p = &e->params[j];
                                CHECK(p->lo[c] <= p->def[c] && p->def[c] <= p->hi[c]);
                        }
        }
        CHECK_INT(rsd_effect_lookup("no_such_effect", &d), -ENOENT);
        rsd_noise_model *m = NULL;
        const char *bad[] = { "axial_noise", "no_such_effect" };
        CHECK_INT(rsd_noise_model_new(RSD_NOISE_D435, bad, 2, &m), -ENOENT);
        CHECK_INT(rsd_noise_model_new_from_list(RSD_NOISE_D435, "axial_noise,axial_noise", &m), -EEXIST);
        CHECK_INT(rsd_noise_model_new_from_list(RSD_NOISE_D435, " axial_noise , invalid_band,random_dropout", &m), 0);
        CHECK_INT(rsd_noise_model_n_effects(m), 3);
        CHECK_INT(rsd_noise_model_n_params(m), 5);
        char name[64];
        CHECK_INT(rsd_noise_model_param_name(m, 4, name, sizeof(name)), 0);
        CHECK_STR(name, "random_dropout.p0");
        double x = 0;
        CHECK_INT(rsd_noise_model_get_param(m, "axial_noise.s", &x), 0);
        CHECK(x == 0.08);
        CHECK_INT(rsd_noise_model_get_param(m, "axial_noise.nope", &x), -ENOENT);
        CHECK_INT(rsd_noise_model_get_param(m, "gaussian_noise.sigma", &x), -ENOENT);
        CHECK_INT(rsd_noise_model_set_param(m, "axial_noise.s", 0.6), -ERANGE);
        CHECK_INT(rsd_noise_model_set_param(m, "axial_noise.s", NAN), -ERANGE);
        CHECK_INT(rsd_noise_model_set_param(m, "axial_noise.s", 0.005), -ERANGE);
        CHECK_INT(rsd_noise_model_get_param(m, "axial_noise.s", &x), 0);
        CHECK(x == 0.08);
        CHECK_INT(rsd_noise_model_set_param(m, "axial_noise.s", 0.12), 0);
        double v[5], lo[5], hi[5];
        CHECK_INT(rsd_noise_model_params_vector(m, v, 5), 0);
        CHECK(v[0] == 0.12);
        CHECK_INT(rsd_noise_model_params_vector(m, v, 4), -EINVAL);
        CHECK_INT(rsd_noise_model_bounds_vector(m, lo, hi, 5), 0);
        v[0] = 0.2;
        v[4] = 1.5; /* out of bounds: nothing changes */
        CHECK_INT(rsd_noise_model_set_vector(m, v, 5), -ERANGE);
        CHECK_INT(rsd_noise_model_get_param(m, "axial_noise.s", &x), 0);
        CHECK(x == 0.12);
        v[4] = 0.1;
        CHECK_INT(rsd_noise_model_set_vector(m, v, 5), 0);
        CHECK_INT(rsd_noise_model_get_param(m, "random_dropout.p0", &x), 0);
        CHECK(x == 0.1);
        CHECK_INT(rsd_noise_model_set_overrides(m, "axial_noise.s=0.09, invalid_band.margin=4"), 0);
        CHECK_INT(rsd_noise_model_get_param(m, "invalid_band.margin", &x), 0);
        CHECK(x == 4);
        CHECK_INT(rsd_noise_model_set_overrides(m, "axial_noise.s=0.07,invalid_band.margin=99"), -ERANGE);
        CHECK_INT(rsd_noise_model_get_param(m, "axial_noise.s", &x), 0);
        CHECK(x == 0.09); /* all or nothing */
        CHECK_INT(rsd_noise_model_set_overrides(m, "axial_noise.s"), -EINVAL);
        CHECK_INT(rsd_noise_model_set_overrides(m, "bogus.x=1"), -ENOENT);
        rsd_noise_model_reset_defaults(m);
        CHECK_INT(rsd_noise_model_get_param(m, "axial_noise.s", &x), 0);
        CHECK(x == 0.08);
        rsd_noise_model_free(m);
        printf("lookup/bounds: %d effects in the library\n", rsd_effect_count());
}

static void test_cameras(void) {
        rsd_noise_model *m415 = NULL, *m435 = NULL;
        CHECK_INT(rsd_noise_model_new_from_list(RSD_NOISE_D415, "gaussian_noise,invalid_band", &m415), 0);
        CHECK_INT(rsd_noise_model_new_from_list(RSD_NOISE_D435, "gaussian_noise,invalid_band", &m435), 0);
        double s415 = 0, s435 = 0;
        CHECK_INT(rsd_noise_model_get_param(m415, "gaussian_noise.sigma", &s415), 0);
        CHECK_INT(rsd_noise_model_get_param(m435, "gaussian_noise.sigma", &s435), 0);
        printf("cameras: gaussian_noise.sigma D415 %.4f m, D435 %.4f m\n", s415, s435);
        CHECK(s415 < s435); /* larger fB on the D415 (§1.2) */
        /* baseline-dependent band width at 1 m: D435 848×480 ≈ 21 px, D415 1280×720 ≈ 55 px */
        rsd_noise_camera c415, c435;
        CHECK_INT(rsd_noise_camera_nominal(RSD_NOISE_D415, 1280, 720, &c415), 0);
        CHECK_INT(rsd_noise_camera_nominal(RSD_NOISE_D435, 848, 480, &c435), 0);
        CHECK(c415.baseline_m == 0.055 && c435.baseline_m == 0.050);
        rsd_pixel_features f;
        rsd_pixel_pred p;
        int edge415 = -1, edge435 = -1;
        for (int u = 0; u < 200; u++) {
                rsd_pixel_features_init(&f, 1.0, u, 300);
                CHECK_INT(rsd_noise_model_predict(m415, &c415, &f, -1, &p), 0);
                if (p.p < 1 && edge415 < 0)
                        edge415 = u;
                CHECK_INT(rsd_noise_model_predict(m435, &c435, &f, -1, &p), 0);
                if (p.p < 1 && edge435 < 0)
                        edge435 = u;
        }
        printf("cameras: invalid band at 1 m ends at u=%d (D415 1280x720), u=%d (D435 848x480)\n",
               edge415, edge435);
        CHECK(edge415 == 56 && edge435 == 22);
        /* range gate MinZ at DS = 0: D435 848×480 ≈ 168 mm (§1.3) */
        rsd_noise_model *mr = NULL;
        CHECK_INT(rsd_noise_model_new_from_list(RSD_NOISE_D435, "range_limit", &mr), 0);
        rsd_pixel_features_init(&f, 0.165, 400, 240);
        CHECK_INT(rsd_noise_model_predict(mr, &c435, &f, -1, &p), 0);
        CHECK(p.p == 1);
        rsd_pixel_features_init(&f, 0.171, 400, 240);
        CHECK_INT(rsd_noise_model_predict(mr, &c435, &f, -1, &p), 0);
        CHECK(p.p < 0.01);
        rsd_noise_model_free(mr);
        rsd_noise_model_free(m415);
        rsd_noise_model_free(m435);
}

/* Intel's RMS model at s = 0.08 px, D435 848×480 (f ≈ 424 px, B = 50 mm): 3.8 mm at 1 m and
 * 15 mm at 2 m (effects.md §1.2). */
static void test_intel_anchor(void) {
        rsd_noise_model *m = NULL;
        CHECK_INT(rsd_noise_model_new_from_list(RSD_NOISE_D435, "axial_noise", &m), 0);
        rsd_noise_camera cam;
        CHECK_INT(rsd_noise_camera_nominal(RSD_NOISE_D435, 848, 480, &cam), 0);
        rsd_pixel_features f;
        rsd_pixel_pred p1, p2;
        rsd_pixel_features_init(&f, 1.0, 400, 240);
        CHECK_INT(rsd_noise_model_predict(m, &cam, &f, -1, &p1), 0);
        rsd_pixel_features_init(&f, 2.0, 400, 240);
        CHECK_INT(rsd_noise_model_predict(m, &cam, &f, -1, &p2), 0);
        printf("intel anchor: D435 848x480 f=%.1f s=0.08: sigma_z %.2f mm at 1 m, %.2f mm at 2 m\n",
               cam.fx, p1.sigma_z * 1e3, p2.sigma_z * 1e3);
        CHECK(fabs(p1.sigma_z - 0.0038) < 0.0002);
        CHECK(fabs(p2.sigma_z - 0.0151) < 0.0006);
        CHECK(p1.p == 0 && p1.bias_z == 0);
        rsd_noise_model_free(m);
}

/* The ziggurat against N(0, 1): moments and the tail beyond its first layer. */
static void test_gauss(void) {
        rsd_splitmix r = {7};
        const int n = 2000000;
        double s1 = 0, s2 = 0, s4 = 0;
        int over2 = 0, tail = 0;
        for (int i = 0; i < n; i++) {
                double x = rsd_splitmix_gauss(&r);
                s1 += x;
                s2 += x * x;
                s4 += x * x * x * x;
                over2 += fabs(x) > 2;
                tail += fabs(x) > 3.442619855899;
        }
        double mean = s1 / n, var = s2 / n - mean * mean, kurt = s4 / n;
        printf("gauss: %d draws, mean %.5f var %.5f kurtosis %.4f P(|x|>2) %.5f P(|x|>R) %.6f\n", n, mean,
               var, kurt, (double)over2 / n, (double)tail / n);
        CHECK(fabs(mean) < 5 * sqrt(1.0 / n));
        CHECK(fabs(var - 1) < 5 * sqrt(2.0 / n));
        CHECK(fabs(kurt - 3) < 5 * sqrt(96.0 / n));
        CHECK(fabs((double)over2 / n - 0.0455003) < 5 * sqrt(0.0455 / n));
        CHECK(fabs((double)tail / n - 0.000576) < 5 * sqrt(0.000576 / n));
}

int main(void) {
        test_gauss();
        test_intel_anchor();
        test_lookup_and_bounds();
        test_cameras();
        test_composition();
        test_determinism();

        scenario("axial_noise", "axial_noise", RSD_NOISE_D435, NULL, set_zsweep);
        scenario("axial_noise(D415,flr)", "axial_noise", RSD_NOISE_D415, "axial_noise.floor=0.0005",
                 set_zsweep);
        scenario("gaussian_noise", "gaussian_noise", RSD_NOISE_D435, NULL, set_zsweep);
        scenario("random_dropout", "random_dropout", RSD_NOISE_D435, NULL, set_flat);
        scenario("invalid_band", "invalid_band", RSD_NOISE_D435, "invalid_band.margin=5", set_band);
        scenario("occlusion_shadow", "occlusion_shadow", RSD_NOISE_D435, NULL, set_occ);
        scenario("low_albedo_dropout", "low_albedo_dropout", RSD_NOISE_D435, NULL, set_albedo);
        scenario("incidence_angle", "incidence_angle", RSD_NOISE_D435, "incidence_angle.cw=0.25",
                 set_angle);
        scenario("grazing_dropout", "grazing_dropout", RSD_NOISE_D435, NULL, set_grazing);
        scenario("range_limit", "range_limit", RSD_NOISE_D435, NULL, set_range);
        scenario("edge_flying_pixels", "edge_flying_pixels", RSD_NOISE_D435, NULL, set_edge);
        scenario("specular_dropout", "specular_dropout", RSD_NOISE_D435, NULL, set_spec);
        scenario("textureless_dropout", "textureless_dropout", RSD_NOISE_D435, NULL, set_tex);
        scenario("projector_shadow", "projector_shadow", RSD_NOISE_D435, NULL, set_proj);
        scenario("quantization", "quantization", RSD_NOISE_D415, NULL, set_zsweep);
        scenario("subpixel_ripple", "subpixel_ripple", RSD_NOISE_D435, NULL, set_zsweep);
        scenario("calibration_warp", "calibration_warp", RSD_NOISE_D435, "calibration_warp.delta=0.1",
                 set_zsweep);
        /* compositions through the sampler */
        scenario("axial+angle+drop+occ", "axial_noise,incidence_angle,random_dropout,occlusion_shadow",
                 RSD_NOISE_D435, NULL, set_angle);
        scenario("axial+quantization", "axial_noise,quantization", RSD_NOISE_D435, NULL, set_zsweep);
        scenario("axial+edge+ripple", "axial_noise,edge_flying_pixels,subpixel_ripple", RSD_NOISE_D435,
                 NULL, set_edge);
        return check_report("test_noise_effects");
}
