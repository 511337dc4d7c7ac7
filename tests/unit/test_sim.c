/* Unit tests of the simulated D415/D435: geometry and noise invariants of sim_scene, the
 * disturbance parser, and the libuv camera (pacing, disturbances, unplug, clean shutdown). */
#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <uv.h>

#include "common/util.h"
#include "daemon/device/camera.h"
#include "daemon/device/sim.h"
#include "daemon/device/sim_scene.h"

static int n_checks, n_failed;

#define CHECK(cond, ...)                                                        \
        do {                                                                    \
                n_checks++;                                                     \
                if (!(cond)) {                                                  \
                        n_failed++;                                             \
                        fprintf(stderr, "%s:%d: FAILED %s: ", __FILE__, __LINE__, #cond); \
                        fprintf(stderr, __VA_ARGS__);                           \
                        fputc('\n', stderr);                                    \
                }                                                               \
        } while (0)

/* Setup that the rest of a test cannot do without. */
#define MUST(expr)                                                              \
        do {                                                                    \
                if (!(expr)) {                                                  \
                        fprintf(stderr, "%s:%d: setup failed: %s\n", __FILE__, __LINE__, #expr); \
                        exit(1);                                                \
                }                                                               \
        } while (0)

static double now_ms(void) {
        struct timespec ts;
        clock_gettime(CLOCK_MONOTONIC, &ts);
        return ts.tv_sec * 1e3 + ts.tv_nsec / 1e6;
}

/* ---- scene helpers ------------------------------------------------------------------- */

static rsd_sim_scene *plane_scene(double z, float ir) {
        rsd_sim_scene *s = NULL;
        rsd_sim_material m;
        double p[3] = { 0, 0, z }, n[3] = { 0, 0, -1 };

        if (rsd_sim_scene_new(&s) < 0)
                abort();
        rsd_sim_material_init(&m, 0.8f, 0.8f, 0.8f);
        if (ir > 0)
                m.ir_albedo = ir;
        if (rsd_sim_scene_add_plane(s, p, n, &m) < 0)
                abort();
        return s;
}

static rsd_sim_render *render_of(const rsd_sim_view *v, const rsd_sim_scene *s, const rsd_sim_effects *e) {
        rsd_sim_render *r = NULL;

        if (rsd_sim_render_new(v, NULL, &r) < 0)
                abort();
        rsd_sim_render_scene(r, s, NULL);
        rsd_sim_render_effects(r, e);
        return r;
}

static size_t centre(const rsd_sim_render *r) {
        return (size_t) (r->view.height / 2) * r->view.width + r->view.width / 2;
}

static void view_exact(rsd_sim_view *v, rsd_sim_model m, int w, int h) {
        rsd_sim_view_init(v, m, w, h);   /* principal point exactly at the centre */
}

/* mean / std of valid depth (mm) over columns >= u0, over nf frames */
static void plane_stats(const rsd_sim_render *r, const rsd_sim_effects *e, int u0, int nf, double *mean,
                        double *std, double *valid_frac) {
        int w = r->view.width, h = r->view.height;
        uint16_t *d = malloc((size_t) w * h * sizeof(*d));
        double s1 = 0, s2 = 0;
        size_t n = 0, tot = 0;

        for (int f = 0; f < nf; f++) {
                rsd_sim_synthesize(r, e, 1000 + f, 1.0, d, NULL);
                for (int y = 0; y < h; y++)
                        for (int x = u0; x < w; x++) {
                                uint16_t z = d[(size_t) y * w + x];
                                tot++;
                                if (!z)
                                        continue;
                                s1 += z;
                                s2 += (double) z * z;
                                n++;
                        }
        }
        *mean = n ? s1 / n : 0;
        *std = n > 1 ? sqrt((s2 - s1 * s1 / n) / (n - 1)) : 0;
        *valid_frac = tot ? (double) n / tot : 0;
        free(d);
}

/* ---- sim_scene tests ----------------------------------------------------------------- */

static void test_gauss(void) {
        rsd_rng g;
        double s1 = 0, s2 = 0, s4 = 0;
        long n = 2000000, t3 = 0;

        rsd_rng_seed(&g, 11);
        for (long i = 0; i < n; i++) {
                double x = rsd_sim_gauss(&g);
                s1 += x;
                s2 += x * x;
                s4 += x * x * x * x;
                t3 += fabs(x) > 3;
        }
        double m = s1 / n, var = s2 / n - m * m, kurt = s4 / n / (var * var), p3 = (double) t3 / n;
        CHECK(fabs(m) < 0.003, "mean %g", m);
        CHECK(fabs(var - 1) < 0.005, "var %g", var);
        CHECK(fabs(kurt - 3) < 0.05, "kurtosis %g", kurt);
        CHECK(fabs(p3 - 0.0027) < 0.0003, "P(|x|>3) %g", p3);
}

static void test_views(void) {
        rsd_sim_view v, v2;

        rsd_sim_view_init(&v, RSD_SIM_D435, 848, 480);
        CHECK(fabs(v.fx - 424.0 / tan(43.5 * M_PI / 180)) < 1e-9 && fabs(v.fx - 446.8) < 0.5, "D435 fx %g", v.fx);
        CHECK(v.fy == v.fx && fabs(v.cx - 423.5) < 1e-12 && fabs(v.cy - 239.5) < 1e-12, "D435 pp %g %g", v.cx, v.cy);
        CHECK(fabs(v.baseline_m - 0.050) < 1e-12 && v.depth_scale == 0.001, "D435 B %g", v.baseline_m);
        rsd_sim_view_init(&v, RSD_SIM_D415, 1280, 720);
        CHECK(fabs(v.fx - 1004.6) < 0.5 && fabs(v.baseline_m - 0.055) < 1e-12, "D415 fx %g B %g", v.fx, v.baseline_m);
        rsd_sim_view_init(&v, RSD_SIM_D435, 640, 480);
        CHECK(fabs(v.fx - 320.0 / tan(37.5 * M_PI / 180)) < 1e-9, "D435 4:3 fx %g", v.fx);

        /* per-unit offset: small, seed-dependent, the same fraction in every mode */
        rsd_sim_view_init(&v, RSD_SIM_D435, 848, 480);
        rsd_sim_view_apply_unit_offset(&v, 42);
        rsd_sim_view_init(&v2, RSD_SIM_D435, 424, 240);
        rsd_sim_view_apply_unit_offset(&v2, 42);
        CHECK(fabs(v.cx - 423.5) <= 0.004 * 848 && fabs(v.cy - 239.5) <= 0.004 * 480, "offset %g %g", v.cx, v.cy);
        CHECK(fabs((v.cx - 423.5) / 848 - (v2.cx - 211.5) / 424) < 1e-12, "offset not scale-consistent");
        rsd_sim_view_init(&v2, RSD_SIM_D435, 848, 480);
        rsd_sim_view_apply_unit_offset(&v2, 43);
        CHECK(v2.cx != v.cx, "offset does not depend on the seed");
}

/* A fronto-parallel plane comes back at its depth, with σ_z = z²·s/(fB). */
static void test_plane_noise(void) {
        rsd_sim_view v;
        rsd_sim_effects e;
        const double zs[] = { 1.0, 2.0, 3.0 };
        double sig[3];

        view_exact(&v, RSD_SIM_D435, 848, 480);
        double fb = rsd_sim_view_fb(&v);
        rsd_sim_effects_init_minimal(&e);
        for (int k = 0; k < 3; k++) {
                rsd_sim_scene *s = plane_scene(zs[k], 0);
                rsd_sim_render *r = render_of(&v, s, &e);
                double mean, std, valid, want = zs[k] * zs[k] * 0.08 / fb * 1000;

                plane_stats(r, &e, (int) ceil(fb / zs[k]) + 1, 2, &mean, &std, &valid);
                CHECK(fabs(mean - zs[k] * 1000) < 0.5, "z=%g: mean %.3f mm", zs[k], mean);
                CHECK(fabs(std / want - 1) < 0.03, "z=%g: std %.3f mm, want %.3f", zs[k], std, want);
                CHECK(valid == 1.0, "z=%g: valid %.5f with no dropout effects", zs[k], valid);
                CHECK(fabs(r->sigma_d[centre(r)] - 0.08) < 1e-6, "sigma_d %g", r->sigma_d[centre(r)]);
                sig[k] = std;
                rsd_sim_render_free(r);
                rsd_sim_scene_free(s);
        }
        CHECK(fabs(sig[2] / sig[0] / 9 - 1) < 0.05, "σ(3 m)/σ(1 m) = %.3f, want 9 (z²)", sig[2] / sig[0]);

        /* the default model on a bright plane: quantisation adds (1/32)²/12 px², dropout is
         * the random 0.3 % */
        rsd_sim_effects_init(&e);
        rsd_sim_scene *s = plane_scene(2.0, 0);
        rsd_sim_render *r = render_of(&v, s, &e);
        double mean, std, valid, want = 4 * sqrt(0.08 * 0.08 + 1.0 / (32 * 32 * 12)) / fb * 1000;
        plane_stats(r, &e, (int) ceil(fb / 2) + 1, 2, &mean, &std, &valid);
        CHECK(fabs(mean - 2000) < 0.5, "default: mean %.3f", mean);
        CHECK(fabs(std / want - 1) < 0.03, "default: std %.3f, want %.3f", std, want);
        CHECK(fabs((1 - valid) - 0.003) < 0.0006, "default: dropout %.5f, want 0.003", 1 - valid);
        rsd_sim_render_free(r);
        rsd_sim_scene_free(s);

        /* a dark (low NIR albedo) plane drops out more: I = 0.02·cosθ/z², 0.005 on the axis */
        s = plane_scene(2.0, 0.02f);
        r = render_of(&v, s, &e);
        double p_axis = 1 - (1 - 0.003) * (1 - 1 / (1 + pow(0.005 / 0.004, 2.5))), p_mean = 0;
        int u0 = (int) ceil(fb / 2) + 1;
        size_t np = 0;
        CHECK(fabs(r->p_drop[centre(r)] - p_axis) < 2e-3, "dark plane p on the axis %.4f, want %.4f",
              r->p_drop[centre(r)], p_axis);
        for (int y = 0; y < v.height; y++)
                for (int x = u0; x < v.width; x++, np++)
                        p_mean += 1 - (1 - 0.003) * (1 - rsd_sim_effect_low_albedo_p(&e, 0.02, r->cos_inc[(size_t) y * v.width + x], 2.0));
        p_mean /= np;
        plane_stats(r, &e, u0, 1, &mean, &std, &valid);
        CHECK(p_mean > p_axis && fabs((1 - valid) - p_mean) < 0.005, "dark plane dropout %.4f, want %.4f",
              1 - valid, p_mean);
        CHECK(r->sigma_d[centre(r)] > 0.08 * 2.4, "dark plane σ_d %g not raised", r->sigma_d[centre(r)]);
        rsd_sim_render_free(r);
        rsd_sim_scene_free(s);
}

/* Left invalid band: u invalid iff u < fB/z. */
static void test_band(void) {
        rsd_sim_view v;
        rsd_sim_effects e;
        const double zs[] = { 0.5, 1.0 };
        uint16_t *d;

        view_exact(&v, RSD_SIM_D435, 848, 480);
        rsd_sim_effects_init_minimal(&e);
        d = malloc((size_t) v.width * v.height * sizeof(*d));
        for (int k = 0; k < 2; k++) {
                rsd_sim_scene *s = plane_scene(zs[k], 0);
                rsd_sim_render *r = render_of(&v, s, &e);
                double want = rsd_sim_view_fb(&v) / zs[k];
                int bad = 0, first0 = -1;

                rsd_sim_synthesize(r, &e, 5, 1.0, d, NULL);
                for (int y = 0; y < v.height; y++) {
                        int first = 0;
                        while (first < v.width && !d[(size_t) y * v.width + first])
                                first++;
                        if (y == 0)
                                first0 = first;
                        /* first valid column is the first u >= fB/z */
                        if (first != (int) ceil(want))
                                bad++;
                }
                CHECK(bad == 0 && fabs(first0 - want) < 1, "z=%g: band %d px (want %.2f), %d rows off", zs[k],
                      first0, want, bad);
                rsd_sim_render_free(r);
                rsd_sim_scene_free(s);
        }
        free(d);
}

/* Occlusion shadow: left of a foreground box, fB·(1/z_fg − 1/z_bg) wide, none on the right. */
static void test_shadow(void) {
        rsd_sim_view v;
        rsd_sim_effects e;
        rsd_sim_scene *s = plane_scene(2.0, 0);
        rsd_sim_material m;
        const double zf = 0.6, c[3] = { 0, 0, zf + 0.1 }, half[3] = { 0.15, 0.15, 0.1 };
        uint16_t *d;
        int rows = 0, bad_left = 0, bad_right = 0;
        double wsum = 0;

        rsd_sim_material_init(&m, 0.6f, 0.3f, 0.2f);
        CHECK(rsd_sim_scene_add_box(s, c, half, 0, 0, &m) == 0, "add_box");
        view_exact(&v, RSD_SIM_D435, 848, 480);
        rsd_sim_effects_init_minimal(&e);
        rsd_sim_render *r = render_of(&v, s, &e);
        double want = rsd_sim_view_fb(&v) * (1 / zf - 1 / 2.0);

        d = malloc((size_t) v.width * v.height * sizeof(*d));
        rsd_sim_synthesize(r, &e, 9, 1.0, d, NULL);
        for (int y = 0; y < v.height; y++) {
                const float *z = r->z + (size_t) y * v.width;
                const uint16_t *dr = d + (size_t) y * v.width;
                int ul = -1, ur = -1, w = 0, wr = 0;
                for (int x = 0; x < v.width; x++)
                        if (z[x] < 1.0f) {
                                if (ul < 0)
                                        ul = x;
                                ur = x;
                        }
                /* rows through the box face only, away from its top and bottom edges */
                if (ul < 0 || fabs(y - v.cy) > 0.12 * v.fy / zf)
                        continue;
                rows++;
                for (int x = ul - 1; x >= 0 && !dr[x]; x--)
                        w++;
                for (int x = ur + 1; x < v.width && !dr[x]; x++)
                        wr++;
                wsum += w;
                if (fabs(w - want) > 1.0)
                        bad_left++;
                if (wr != 0)
                        bad_right++;
                /* the mask agrees: occluded pixels are all left of the box */
                for (int x = ur + 1; x < v.width; x++)
                        if (r->mask[(size_t) y * v.width + x] & RSD_SIM_PIX_OCCLUDED)
                                bad_right++;
        }
        CHECK(rows > 50, "box rows %d", rows);
        CHECK(bad_left == 0, "%d rows with shadow width off; mean %.2f px, want %.2f", bad_left, wsum / rows, want);
        CHECK(bad_right == 0, "%d rows with invalid pixels right of the box", bad_right);
        free(d);
        rsd_sim_render_free(r);
        rsd_sim_scene_free(s);
}

static void test_reproducible(void) {
        rsd_sim_view v;
        rsd_sim_effects e;
        rsd_sim_scene *s1, *s2, *s3;
        size_t n;

        view_exact(&v, RSD_SIM_D435, 424, 240);
        rsd_sim_effects_init(&e);
        n = (size_t) v.width * v.height;
        MUST(rsd_sim_scene_new_procedural(7, 3, &s1) == 0);
        MUST(rsd_sim_scene_new_procedural(7, 3, &s2) == 0);
        MUST(rsd_sim_scene_new_procedural(8, 3, &s3) == 0);
        rsd_sim_render *r1 = render_of(&v, s1, &e), *r2 = render_of(&v, s2, &e), *r3 = render_of(&v, s3, &e);
        CHECK(memcmp(r1->z, r2->z, n * sizeof(float)) == 0 && memcmp(r1->color, r2->color, 3 * n) == 0 &&
                      memcmp(r1->mask, r2->mask, n) == 0,
              "same seed, different render");
        CHECK(memcmp(r1->z, r3->z, n * sizeof(float)) != 0, "different seed, same render");

        uint16_t *d1 = malloc(n * 2), *d2 = malloc(n * 2);
        uint8_t *c1 = malloc(n * 3), *c2 = malloc(n * 3);
        rsd_sim_synthesize(r1, &e, 77, 1.0, d1, c1);
        rsd_sim_synthesize(r2, &e, 77, 1.0, d2, c2);
        CHECK(memcmp(d1, d2, n * 2) == 0 && memcmp(c1, c2, n * 3) == 0, "same frame seed, different frame");
        rsd_sim_synthesize(r2, &e, 78, 1.0, d2, c2);
        CHECK(memcmp(d1, d2, n * 2) != 0 && memcmp(c1, c2, n * 3) != 0, "different frame seed, same frame");
        free(d1);
        free(d2);
        free(c1);
        free(c2);
        rsd_sim_render_free(r1);
        rsd_sim_render_free(r2);
        rsd_sim_render_free(r3);
        rsd_sim_scene_free(s1);
        rsd_sim_scene_free(s2);
        rsd_sim_scene_free(s3);
}

/* Every procedural scene gives the effects something to act on. */
static void test_procedural(void) {
        const struct {
                rsd_sim_model m;
                int w, h;
        } views[] = { { RSD_SIM_D435, 424, 240 }, { RSD_SIM_D415, 640, 360 } };
        rsd_sim_effects e;
        int n_scenes = 0;
        double min_edges = 1e9, min_dark = 1e9, min_occ = 1e9, valid_lo = 100, valid_hi = 0;

        rsd_sim_effects_init(&e);
        for (size_t vi = 0; vi < RSD_ARRAY_SIZE(views); vi++)
                for (uint64_t seed = 1; seed <= 3; seed++)
                        for (uint32_t idx = 0; idx < 4; idx++) {
                                rsd_sim_view v;
                                rsd_sim_scene *s;
                                view_exact(&v, views[vi].m, views[vi].w, views[vi].h);
                                MUST(rsd_sim_scene_new_procedural(seed, idx, &s) == 0);
                                rsd_sim_render *r = render_of(&v, s, &e);
                                size_t hit = 0, dark = 0, glossy = 0, occ = 0, grazing = 0, slanted = 0, edges = 0;
                                double zmin = 1e9, zmax = 0, fb = rsd_sim_view_fb(&v);
                                for (int y = 0; y < v.height; y++)
                                        for (int x = 0; x < v.width; x++) {
                                                size_t i = (size_t) y * v.width + x;
                                                uint8_t mk = r->mask[i];
                                                if (!(mk & RSD_SIM_PIX_HIT))
                                                        continue;
                                                hit++;
                                                zmin = RSD_MIN(zmin, r->z[i]);
                                                zmax = RSD_MAX(zmax, r->z[i]);
                                                dark += !!(mk & RSD_SIM_PIX_DARK);
                                                glossy += !!(mk & RSD_SIM_PIX_GLOSSY);
                                                occ += !!(mk & RSD_SIM_PIX_OCCLUDED);
                                                grazing += r->cos_inc[i] < cos(70 * M_PI / 180);
                                                slanted += r->cos_inc[i] < cos(45 * M_PI / 180);
                                                /* a depth edge: > 1 px disparity step to the right or lower neighbour */
                                                if ((x + 1 < v.width && r->z[i + 1] > 0 && fabs(fb / r->z[i] - fb / r->z[i + 1]) > 1) ||
                                                    (y + 1 < v.height && r->z[i + v.width] > 0 &&
                                                     fabs(fb / r->z[i] - fb / r->z[i + v.width]) > 1))
                                                        edges++;
                                        }
                                size_t n = (size_t) v.width * v.height;
                                uint16_t *d = malloc(n * 2);
                                rsd_sim_synthesize(r, &e, 1, 1.0, d, NULL);
                                size_t valid = 0;
                                for (size_t i = 0; i < n; i++)
                                        valid += d[i] != 0;
                                free(d);
#define PCT(x) (100.0 * (double) (x) / (double) n)
                                CHECK(hit == n, "seed %llu scene %u: %zu of %zu pixels hit", (unsigned long long) seed, idx, hit, n);
                                CHECK(zmin >= 0.3 && zmax <= 10, "seed %llu scene %u: z %.2f..%.2f", (unsigned long long) seed, idx, zmin, zmax);
                                CHECK(zmax > 3.5, "seed %llu scene %u: no far wall, zmax %.2f", (unsigned long long) seed, idx, zmax);
                                CHECK(PCT(dark) > 0.5, "seed %llu scene %u: dark %.2f%%", (unsigned long long) seed, idx, PCT(dark));
                                CHECK(PCT(glossy) > 0.5, "seed %llu scene %u: glossy %.2f%%", (unsigned long long) seed, idx, PCT(glossy));
                                CHECK(PCT(occ) > 0.1, "seed %llu scene %u: occluded %.2f%%", (unsigned long long) seed, idx, PCT(occ));
                                CHECK(PCT(grazing) > 0.5, "seed %llu scene %u: grazing %.2f%%", (unsigned long long) seed, idx, PCT(grazing));
                                CHECK(PCT(slanted) > 5, "seed %llu scene %u: slanted %.2f%%", (unsigned long long) seed, idx, PCT(slanted));
                                CHECK(edges >= (size_t) v.height, "seed %llu scene %u: %zu depth-edge pixels", (unsigned long long) seed, idx, edges);
                                min_edges = RSD_MIN(min_edges, (double) edges / v.height);
                                min_dark = RSD_MIN(min_dark, PCT(dark));
                                min_occ = RSD_MIN(min_occ, PCT(occ));
                                valid_lo = RSD_MIN(valid_lo, PCT(valid));
                                valid_hi = RSD_MAX(valid_hi, PCT(valid));
                                CHECK(PCT(valid) > 60 && PCT(valid) < 99.5, "seed %llu scene %u: valid %.1f%%", (unsigned long long) seed, idx, PCT(valid));
#undef PCT
                                rsd_sim_render_free(r);
                                rsd_sim_scene_free(s);
                                n_scenes++;
                        }
        CHECK(n_scenes == 24, "scenes %d", n_scenes);
        printf("procedural: min edge px/row %.1f, min dark %.1f%%, min occluded %.2f%%, valid %.1f..%.1f%%\n",
               min_edges, min_dark, min_occ, valid_lo, valid_hi);
}

/* The motion disturbance: overlaying the sphere on the static render is exact, and the
 * sphere's rect holds everything it changes. */
static void test_overlay(void) {
        rsd_sim_view v;
        rsd_sim_effects e;
        rsd_sim_scene *s;
        int bad = 0, outside = 0, covered = 0, visible = 0;

        view_exact(&v, RSD_SIM_D435, 424, 240);
        rsd_sim_effects_init(&e);
        MUST(rsd_sim_scene_new_procedural(2, 1, &s) == 0);
        rsd_sim_render *base = render_of(&v, s, &e), *full_view;
        MUST(rsd_sim_render_new(&v, NULL, &full_view) == 0);
        for (double prog = 0.1; prog < 1; prog += 0.2) {
                rsd_sim_sphere sp;
                rsd_sim_rect rc;
                rsd_sim_render *a, *b;

                rsd_sim_motion_sphere(&v, prog, &sp);
                rsd_sim_sphere_rect(&v, &sp, &rc);
                CHECK(rc.w > 0 && rc.h > 0, "sphere rect empty at %g", prog);
                MUST(rsd_sim_render_new(&v, &rc, &a) == 0);
                MUST(rsd_sim_render_new(&v, &rc, &b) == 0);
                int vis = rsd_sim_render_overlay(a, base, s, &sp, &e);
                CHECK(vis >= 0, "overlay: %d", vis);
                visible += RSD_MAX(vis, 0);
                rsd_sim_render_scene(b, s, &sp);
                rsd_sim_render_effects(b, &e);
                for (size_t i = 0; i < a->n; i++)
                        if (a->z[i] != b->z[i] || a->mask[i] != b->mask[i] || a->p_thresh[i] != b->p_thresh[i] ||
                            a->sigma_d[i] != b->sigma_d[i] || memcmp(&a->color[3 * i], &b->color[3 * i], 3))
                                bad++;
                for (size_t i = 0; i < a->n; i++)
                        covered += !!(a->mask[i] & RSD_SIM_PIX_EXTRA);
                /* nothing outside the rect changes */
                rsd_sim_render_scene(full_view, s, &sp);
                for (int y = 0; y < v.height; y++)
                        for (int x = 0; x < v.width; x++) {
                                size_t i = (size_t) y * v.width + x;
                                if (x >= rc.x && x < rc.x + rc.w && y >= rc.y && y < rc.y + rc.h)
                                        continue;
                                if (full_view->z[i] != base->z[i] || full_view->mask[i] != (base->mask[i] & ~(RSD_SIM_PIX_BAND | RSD_SIM_PIX_RANGE)))
                                        outside++;
                        }
                rsd_sim_render_free(a);
                rsd_sim_render_free(b);
        }
        CHECK(bad == 0, "overlay differs from a full render in %d pixels", bad);
        CHECK(outside == 0, "%d pixels outside the sphere rect changed", outside);
        CHECK(covered > 5 * 2000, "sphere covers only %d pixels", covered);
        CHECK(visible == covered, "overlay says %d pixels show the sphere, the masks %d", visible, covered);
        rsd_sim_render_free(full_view);
        rsd_sim_render_free(base);
        rsd_sim_scene_free(s);
}

/* Informational: per-frame cost at the D435 default mode. */
static void test_timing(void) {
        rsd_sim_view v;
        rsd_sim_effects e;
        rsd_sim_scene *s;
        const int nf = 20;

        rsd_sim_view_init(&v, RSD_SIM_D435, 848, 480);
        rsd_sim_effects_init(&e);
        MUST(rsd_sim_scene_new_procedural(1, 0, &s) == 0);
        double t0 = now_ms();
        rsd_sim_render *r = render_of(&v, s, &e);
        double t1 = now_ms();
        uint16_t *d = malloc(r->n * 2);
        uint8_t *c = malloc(r->n * 3);
        for (int k = 0; k < nf; k++)
                rsd_sim_synthesize(r, &e, k, 1.0, d, c);
        double t2 = now_ms();
        printf("848x480: clean render %.1f ms, per frame %.2f ms (depth + colour)\n", t1 - t0, (t2 - t1) / nf);
        free(d);
        free(c);
        rsd_sim_render_free(r);
        rsd_sim_scene_free(s);
}

/* ---- options ------------------------------------------------------------------------- */

static void test_parse(void) {
        rsd_sim_options o, o2;
        static const char *const bad[] = {
                "foo@1", "motion", "motion@", "motion@x", "motion@5+0", "motion@5+", "unplug@5+3", "error@3:1",
                "motion@1:2", "motion@5,,unplug@3", "motion@5,", ",motion@5", "motion@-1", "motion@+3",
                "motion@99999999999999999999", "motion@18446744073709551615+2", "lighting@1+1:abc",
                "lighting@1+1:-1", "lighting@1+1:", "unplug@3:1.5", "Motion@3", "motion @3", "motion@3 +2",
        };

        rsd_sim_options_init(&o);
        CHECK(strcmp(o.model, "D435") == 0 && o.replug_after_ms == 1000 && o.n_disturb == 0, "defaults");
        CHECK(rsd_sim_options_parse_disturb(&o, "") == 0 && o.n_disturb == 0, "empty spec");
        CHECK(rsd_sim_options_parse_disturb(&o, "motion@50+5,lighting@100+10,unplug@120") == 0, "spec");
        CHECK(o.n_disturb == 3, "n %zu", o.n_disturb);
        CHECK(o.disturb[0].type == RSD_SIM_DISTURB_MOTION && o.disturb[0].start == 50 && o.disturb[0].count == 5 &&
                      !o.disturb[0].has_arg,
              "motion item");
        CHECK(o.disturb[1].type == RSD_SIM_DISTURB_LIGHTING && o.disturb[1].start == 100 && o.disturb[1].count == 10,
              "lighting item");
        CHECK(o.disturb[2].type == RSD_SIM_DISTURB_UNPLUG && o.disturb[2].start == 120 && o.disturb[2].count == 1,
              "unplug item");
        CHECK(rsd_sim_options_parse_disturb(&o, " lighting@7+2:0.25 , unplug@9:-1,error@4,drop@3 ") == 0 &&
                      o.n_disturb == 7,
              "spec with args and blanks, n %zu", o.n_disturb);
        CHECK(o.disturb[3].has_arg && o.disturb[3].arg == 0.25 && o.disturb[4].has_arg && o.disturb[4].arg == -1 &&
                      o.disturb[5].type == RSD_SIM_DISTURB_ERROR && o.disturb[6].type == RSD_SIM_DISTURB_DROP &&
                      o.disturb[6].count == 1,
              "args");

        for (size_t i = 0; i < RSD_ARRAY_SIZE(bad); i++) {
                o2 = o;
                int r = rsd_sim_options_parse_disturb(&o2, bad[i]);
                CHECK(r == -EINVAL, "\"%s\" gave %d", bad[i], r);
                CHECK(memcmp(&o2, &o, sizeof(o)) == 0, "\"%s\" changed the options", bad[i]);
        }
        /* "motion@1,..." 26 more fit (7 + 25 = 32), 26 do not */
        char spec[512] = "";
        for (int i = 0; i < 26; i++)
                strcat(spec, i ? ",motion@1" : "motion@1");
        o2 = o;
        CHECK(rsd_sim_options_parse_disturb(&o2, spec) == -E2BIG && o2.n_disturb == 7, "too many");
        spec[strlen(spec) - strlen(",motion@1")] = 0;
        CHECK(rsd_sim_options_parse_disturb(&o2, spec) == 0 && o2.n_disturb == 32, "exactly full: %zu", o2.n_disturb);
        CHECK(rsd_sim_options_parse_disturb(&o2, NULL) == -EINVAL, "NULL spec");
}

/* ---- the libuv camera ---------------------------------------------------------------- */

#define MAX_FRAMES 64

typedef struct ctx {
        uv_loop_t *loop;
        rsd_camera *cam;
        int want;                   /* stop the loop after this many frames (0 = never) */
        bool destroy_in_frame;
        int n;
        uint64_t seq[MAX_FRAMES];
        uint32_t flags[MAX_FRAMES];
        double ts[MAX_FRAMES], t_arrive[MAX_FRAMES], mean_rgb[MAX_FRAMES];
        uint64_t hash[MAX_FRAMES];
        uint16_t *depth[MAX_FRAMES];
        int w, h;
        int n_events;
        rsd_camera_event events[16];
        int event_err[16];
        int start_when_detached;
        bool attached_when_detached;
        bool stop_on_event;
        int stall_at;               /* busy the loop for stall_ms in frame stall_at's callback */
        int stall_ms;
        bool timed_out;
} ctx;

static uint64_t hash_bytes(const void *p, size_t n, uint64_t h) {
        const uint8_t *b = p;
        size_t i = 0;
        for (; i + 8 <= n; i += 8) {
                uint64_t w;
                memcpy(&w, b + i, 8);
                h = rsd_hash64(h ^ w);
        }
        for (; i < n; i++)
                h = rsd_hash64(h ^ b[i]);
        return h;
}

static void on_frame(rsd_camera *cam, const rsd_frame *f, void *user) {
        ctx *c = user;
        size_t n = (size_t) f->width * f->height;

        if (c->n < MAX_FRAMES) {
                double sum = 0;
                for (size_t i = 0; i < 3 * n; i++)
                        sum += f->color[i];
                c->seq[c->n] = f->sequence;
                c->flags[c->n] = f->flags;
                c->ts[c->n] = f->timestamp_ms;
                c->t_arrive[c->n] = now_ms();
                c->mean_rgb[c->n] = sum / (3 * n);
                c->hash[c->n] = hash_bytes(f->color, 3 * n, hash_bytes(f->depth, 2 * n, 0));
                c->depth[c->n] = malloc(2 * n);
                memcpy(c->depth[c->n], f->depth, 2 * n);
                c->w = f->width;
                c->h = f->height;
        }
        c->n++;
        if (c->stall_ms > 0 && f->sequence == (uint64_t) c->stall_at) {
                double t = now_ms();
                while (now_ms() - t < c->stall_ms)
                        ;
        }
        if (c->destroy_in_frame) {
                rsd_camera_destroy(cam);
                c->cam = NULL;
                uv_stop(c->loop);
                return;
        }
        if (c->want && c->n >= c->want) {
                CHECK(cam->ops->stop(cam) == 0, "stop");
                CHECK(cam->ops->stop(cam) == 0, "second stop");
                uv_stop(c->loop);
        }
}

static void on_event(rsd_camera *cam, rsd_camera_event ev, int err, void *user) {
        ctx *c = user;

        if (c->n_events < 16) {
                c->events[c->n_events] = ev;
                c->event_err[c->n_events] = err;
        }
        c->n_events++;
        if (ev == RSD_CAMERA_DETACHED) {
                c->attached_when_detached = cam->ops->is_attached(cam);
                c->start_when_detached = cam->ops->start(cam, NULL);
        }
        if (c->stop_on_event)
                uv_stop(c->loop);
}

static void ctx_reset(ctx *c) {
        for (int i = 0; i < MAX_FRAMES; i++) {
                free(c->depth[i]);
                c->depth[i] = NULL;
        }
        c->n = 0;
        c->n_events = 0;
        c->timed_out = false;
}

static void on_guard(uv_timer_t *t) {
        ctx *c = t->data;
        c->timed_out = true;
        uv_stop(c->loop);
}

/* Runs the loop until a callback stops it or ms pass. */
static void run_for(ctx *c, uint64_t ms) {
        uv_timer_t guard;

        uv_timer_init(c->loop, &guard);
        guard.data = c;
        uv_timer_start(&guard, on_guard, ms, 0);
        uv_run(c->loop, UV_RUN_DEFAULT);
        uv_close((uv_handle_t *) &guard, NULL);
        uv_run(c->loop, UV_RUN_NOWAIT);
}

static rsd_camera *new_camera(uv_loop_t *loop, ctx *c, uint64_t seed, const char *spec) {
        rsd_sim_options o;
        rsd_camera *cam = NULL;
        rsd_camera_callbacks cb = { .on_frame = on_frame, .on_event = on_event, .user = c };

        rsd_sim_options_init(&o);
        o.seed = seed;
        o.mode = (rsd_camera_mode) { 424, 240, 90 };
        o.max_lag_ms = -1;   /* exact frame sets even when sanitizers slow us below 90 fps */
        if (spec)
                CHECK(rsd_sim_options_parse_disturb(&o, spec) == 0, "spec %s", spec);
        MUST(rsd_sim_camera_new(loop, &o, &cam) == 0);
        rsd_camera_set_callbacks(cam, &cb);
        c->loop = loop;
        c->cam = cam;
        return cam;
}

static void close_loop(uv_loop_t *loop) {
        uv_run(loop, UV_RUN_DEFAULT);   /* close callbacks, a render in flight */
        int r = uv_loop_close(loop);
        CHECK(r == 0, "uv_loop_close %d (%s)", r, r ? uv_strerror(r) : "");
}

/* Pixels valid in both frames whose disparity differs by more than 2 px (noise: 0.08 px). */
static size_t count_changed(const uint16_t *a, const uint16_t *b, size_t n) {
        size_t k = 0;
        for (size_t i = 0; i < n; i++)
                if (a[i] && b[i] && fabs(1000.0 / a[i] - 1000.0 / b[i]) * 11.17 > 2)
                        k++;
        return k;
}

static void test_camera_info(void) {
        uv_loop_t loop;
        ctx c = { 0 };
        rsd_camera_info info;
        rsd_camera_controls ctl;
        rsd_camera_mode m, modes[64];
        rsd_intrinsics in;
        rsd_sim_options o;
        rsd_camera *cam;

        uv_loop_init(&loop);
        cam = new_camera(&loop, &c, 5, NULL);
        CHECK(cam->ops->get_info(cam, &info) == 0, "get_info");
        CHECK(strcmp(info.model, "D435") == 0 && strncmp(info.serial, "SIM", 3) == 0 && strlen(info.serial) == 12 &&
                      strcmp(info.firmware, "5.16.0.1-sim") == 0 && strcmp(info.driver, "sim") == 0 &&
                      strcmp(info.port, "sim") == 0 && info.usb_bcd == 0 && !info.calibration_default &&
                      info.depth_scale == 0.001 && info.baseline_m == 0.05,
              "info %s %s", info.model, info.serial);
        CHECK(cam->ops->get_controls(cam, &ctl) == 0 && ctl.emitter_on && ctl.laser_power_mw == 150 &&
                      ctl.exposure_us == 8500 && ctl.gain == 16,
              "controls");
        CHECK(cam->ops->list_modes(cam, modes, RSD_ARRAY_SIZE(modes)) == 28, "28 modes");
        CHECK(cam->ops->list_modes(cam, modes, 2) == 28, "count beyond max");
        CHECK(cam->ops->get_default_mode(cam, &m) == 0 && rsd_camera_mode_equal(&m, &(rsd_camera_mode) { 424, 240, 90 }),
              "default from options %dx%d@%d", m.width, m.height, m.fps);
        CHECK(cam->ops->get_intrinsics(cam, &(rsd_camera_mode) { 848, 480, 30 }, &in) == 0 &&
                      fabs(in.fx - 446.8) < 0.5 && in.width == 848 && fabs(in.cx - 423.5) < 4,
              "intrinsics fx %g cx %g", in.fx, in.cx);
        CHECK(cam->ops->get_intrinsics(cam, &(rsd_camera_mode) { 800, 600, 30 }, &in) == -EINVAL, "bad intrinsics mode");
        CHECK(rsd_camera_find_mode(cam, &(rsd_camera_mode) { 0, 0, 0 }, &m) == 0 && m.width == 424 && m.fps == 90, "find default");
        CHECK(rsd_camera_find_mode(cam, &(rsd_camera_mode) { 848, 480, 0 }, &m) == 0 && m.fps == 90, "find 848x480 -> %d", m.fps);
        CHECK(rsd_camera_find_mode(cam, &(rsd_camera_mode) { 1280, 0, 0 }, &m) == 0 && m.height == 720 && m.fps == 30, "find 1280");
        CHECK(rsd_camera_find_mode(cam, &(rsd_camera_mode) { 1280, 720, 90 }, &m) == -EINVAL, "1280x720@90 is no mode");
        CHECK(rsd_camera_find_mode(cam, &(rsd_camera_mode) { 0, 0, -1 }, &m) == -EINVAL, "negative");
        CHECK(cam->ops->start(cam, &(rsd_camera_mode) { 1280, 720, 90 }) == -EINVAL, "start in a bad mode");
        rsd_camera_destroy(cam);

        /* D415: default 1280x720@30; find_mode prefers the default's resolution, then fps */
        rsd_sim_options_init(&o);
        snprintf(o.model, sizeof(o.model), "D415");
        CHECK(rsd_sim_camera_new(&loop, &o, &cam) == 0, "D415");
        CHECK(cam->ops->get_default_mode(cam, &m) == 0 && m.width == 1280 && m.height == 720 && m.fps == 30, "D415 default");
        CHECK(cam->ops->get_info(cam, &info) == 0 && strcmp(info.model, "D415") == 0 && info.baseline_m == 0.055, "D415 info");
        CHECK(rsd_camera_find_mode(cam, &(rsd_camera_mode) { 0, 0, 15 }, &m) == 0 && m.width == 1280 && m.fps == 15, "find @15");
        CHECK(rsd_camera_find_mode(cam, &(rsd_camera_mode) { 640, 0, 0 }, &m) == 0 && m.height == 480 && m.fps == 30, "find 640");
        rsd_camera_destroy(cam);
        snprintf(o.model, sizeof(o.model), "D455");
        CHECK(rsd_sim_camera_new(&loop, &o, &cam) == -EINVAL, "unknown model");
        snprintf(o.model, sizeof(o.model), "D435");
        o.mode = (rsd_camera_mode) { 1280, 720, 90 };
        CHECK(rsd_sim_camera_new(&loop, &o, &cam) == -EINVAL, "bad default mode");
        close_loop(&loop);
}

static void test_camera_stream(void) {
        uv_loop_t loop;
        ctx c = { 0 }, c2 = { 0 };
        rsd_camera *cam, *cam2;
        size_t n = 424 * 240;
        uint32_t idx;

        uv_loop_init(&loop);
        cam = new_camera(&loop, &c, 5, "motion@5+3,lighting@12+2,drop@15+2");
        CHECK(rsd_sim_camera_get_scene_index(cam, &idx) == -ENODATA, "scene index before start");
        c.want = 24;
        CHECK(cam->ops->start(cam, NULL) == 0, "start");
        CHECK(cam->ops->start(cam, NULL) == -EBUSY, "start twice");
        run_for(&c, 5000);
        CHECK(!c.timed_out && c.n == 24, "frames %d, timed out %d", c.n, c.timed_out);

        /* 0..25 without the dropped 15, 16 */
        bool seq_ok = true, ts_ok = true;
        for (int i = 0; i < c.n && i < MAX_FRAMES; i++) {
                uint64_t want = (uint64_t) i + (i >= 15 ? 2 : 0);
                seq_ok &= c.seq[i] == want;
                ts_ok &= fabs(c.ts[i] - (double) (c.seq[i] + 1) * 1000.0 / 90) < 1e-9;
        }
        CHECK(seq_ok, "sequence numbers");
        CHECK(ts_ok, "timestamps");
        for (int i = 0; i < c.n && i < MAX_FRAMES; i++) {
                bool want = (c.seq[i] >= 5 && c.seq[i] < 8) || (c.seq[i] >= 12 && c.seq[i] < 14);
                CHECK(!!(c.flags[i] & RSD_FRAME_FLAG_DISTURBED) == want, "frame %llu flags %#x",
                      (unsigned long long) c.seq[i], c.flags[i]);
        }
        /* pacing: frames never come faster than the mode's rate (25 periods between the first
         * and the last frame, 2 dropped). No upper bound: a loaded machine may be slower, and a
         * test must not depend on time. */
        double rate = 25 * 1000.0 / 90, got = c.t_arrive[23] - c.t_arrive[0];
        CHECK(got > 0.9 * rate, "frames 0..25 in %.1f ms, want at least %.1f", got, rate);

        /* motion changes depth in a sizeable part of frames 5..7 (vs 4), and only there */
        size_t mv = count_changed(c.depth[4], c.depth[6], n), still = count_changed(c.depth[3], c.depth[4], n);
        CHECK(mv > n / 50 && mv > 10 * still, "motion: %zu pixels changed (still frames: %zu)", mv, still);
        /* lighting: colour dimmed to ~0.3 by default */
        CHECK(c.mean_rgb[12] < 0.5 * c.mean_rgb[11] && c.mean_rgb[13] < 0.5 * c.mean_rgb[14], "lighting %.1f vs %.1f",
              c.mean_rgb[12], c.mean_rgb[11]);
        CHECK(fabs(c.mean_rgb[11] - c.mean_rgb[4]) < 2, "unlit means %.1f %.1f", c.mean_rgb[11], c.mean_rgb[4]);

        /* stopped: nothing more arrives */
        int n_before = c.n;
        c.want = 0;
        run_for(&c, 100);
        CHECK(c.n == n_before, "frames after stop: %d", c.n - n_before);
        CHECK(rsd_sim_camera_get_scene_index(cam, &idx) == 0 && idx == 0, "scene index %u", idx);
        const rsd_sim_render *gt = rsd_sim_camera_get_render(cam);
        CHECK(gt && gt->view.width == 424 && gt->z[gt->n / 2] > 0, "ground truth");

        /* restart, same scene (cached render): the same frame indices give the same bytes */
        uint64_t h[MAX_FRAMES];
        memcpy(h, c.hash, sizeof(h));
        ctx_reset(&c);
        c.want = 6;
        CHECK(cam->ops->start(cam, NULL) == 0, "restart");
        run_for(&c, 5000);
        CHECK(c.n == 6 && c.seq[0] == 0, "restart frames %d seq0 %llu", c.n, (unsigned long long) c.seq[0]);
        for (int i = 0; i < 6; i++)
                CHECK(c.hash[i] == h[i], "recording 2 frame %d differs", i);

        /* another unit with the same seed: identical frames; another seed: different */
        cam2 = new_camera(&loop, &c2, 5, "motion@5+3,lighting@12+2,drop@15+2");
        c2.want = 7;
        CHECK(cam2->ops->start(cam2, NULL) == 0, "start 2");
        run_for(&c2, 5000);
        CHECK(c2.n == 7 && c2.hash[3] == h[3] && c2.hash[6] == h[6], "same seed, different frames");
        rsd_camera_destroy(cam2);
        ctx_reset(&c2);
        cam2 = new_camera(&loop, &c2, 6, NULL);
        c2.want = 4;
        CHECK(cam2->ops->start(cam2, NULL) == 0, "start 3");
        run_for(&c2, 5000);
        CHECK(c2.n == 4 && c2.hash[3] != h[3], "different seed, same frame");
        rsd_camera_destroy(cam2);
        ctx_reset(&c2);

        rsd_camera_destroy(cam);
        rsd_camera_destroy(NULL);
        ctx_reset(&c);
        close_loop(&loop);
}

static void test_camera_unplug(void) {
        uv_loop_t loop;
        ctx c = { 0 };
        rsd_camera *cam;

        uv_loop_init(&loop);
        cam = new_camera(&loop, &c, 9, "unplug@4:150,error@2");
        /* error@2 fires in the first recording, unplug@4 in the next one that gets there */
        c.stop_on_event = true;
        CHECK(cam->ops->start(cam, NULL) == 0, "start");
        run_for(&c, 5000);
        CHECK(c.n == 2 && c.n_events == 1 && c.events[0] == RSD_CAMERA_STREAM_ERROR && c.event_err[0] == -EIO,
              "error: %d frames, %d events, first %d err %d", c.n, c.n_events, c.events[0], c.event_err[0]);
        CHECK(cam->ops->is_attached(cam), "attached after a stream error");

        ctx_reset(&c);
        CHECK(cam->ops->start(cam, NULL) == 0, "start after error");
        double t0 = now_ms();
        run_for(&c, 5000);   /* to DETACHED */
        CHECK(c.n == 4 && c.n_events == 1 && c.events[0] == RSD_CAMERA_DETACHED, "unplug: %d frames, %d events", c.n,
              c.n_events);
        CHECK(!c.attached_when_detached && c.start_when_detached == -ENODEV, "in DETACHED: attached %d, start %d",
              c.attached_when_detached, c.start_when_detached);
        CHECK(!cam->ops->is_attached(cam) && cam->ops->start(cam, NULL) == -ENODEV, "detached");
        CHECK(cam->ops->stop(cam) == 0, "stop while detached");
        run_for(&c, 5000);   /* to ATTACHED */
        double dt = now_ms() - t0 - 4 * 1000.0 / 90;
        CHECK(c.n_events == 2 && c.events[1] == RSD_CAMERA_ATTACHED, "replug: %d events", c.n_events);
        CHECK(dt > 140, "replugged after %.0f ms, want no sooner than 150", dt);   /* no upper bound: load */
        CHECK(cam->ops->is_attached(cam), "attached again");

        /* both faults are spent: this recording runs past frame 4 */
        ctx_reset(&c);
        c.stop_on_event = false;
        c.want = 8;
        CHECK(cam->ops->start(cam, NULL) == 0, "start after replug");
        run_for(&c, 5000);
        CHECK(c.n == 8 && c.n_events == 0, "after replug: %d frames, %d events", c.n, c.n_events);

        /* by hand */
        CHECK(rsd_sim_camera_set_attached(cam, false) == 0 && !cam->ops->is_attached(cam) && c.n_events == 1 &&
                      c.events[0] == RSD_CAMERA_DETACHED,
              "set_attached(false)");
        CHECK(rsd_sim_camera_set_attached(cam, true) == 0 && cam->ops->is_attached(cam) && c.n_events == 2 &&
                      c.events[1] == RSD_CAMERA_ATTACHED,
              "set_attached(true)");

        /* destroy while unplugged with a replug pending */
        rsd_camera_destroy(cam);
        cam = new_camera(&loop, &c, 9, "unplug@1:10000");
        ctx_reset(&c);
        c.stop_on_event = true;
        CHECK(cam->ops->start(cam, NULL) == 0, "start");
        run_for(&c, 5000);
        CHECK(c.n_events == 1 && c.events[0] == RSD_CAMERA_DETACHED, "detached");
        rsd_camera_destroy(cam);
        ctx_reset(&c);
        close_loop(&loop);
}

static void test_camera_lifecycle(void) {
        uv_loop_t loop;
        ctx c = { 0 };
        rsd_camera *cam;
        rsd_sim_options o;
        uint32_t idx;

        /* destroy from inside on_frame */
        uv_loop_init(&loop);
        new_camera(&loop, &c, 3, NULL);
        c.destroy_in_frame = true;
        CHECK(c.cam->ops->start(c.cam, NULL) == 0, "start");
        run_for(&c, 5000);
        CHECK(c.n == 1 && !c.cam, "destroy in callback: %d frames", c.n);
        ctx_reset(&c);
        c.destroy_in_frame = false;

        /* stop before the first frame (render still in flight): nothing is delivered */
        cam = new_camera(&loop, &c, 4, NULL);
        CHECK(cam->ops->start(cam, NULL) == 0, "start");
        CHECK(cam->ops->stop(cam) == 0, "stop while starting");
        run_for(&c, 300);
        CHECK(c.n == 0, "frames after stop while starting: %d", c.n);

        /* restart while a render is in flight for another mode: the latest start wins */
        CHECK(cam->ops->start(cam, &(rsd_camera_mode) { 480, 270, 90 }) == 0, "start 480x270");
        CHECK(cam->ops->stop(cam) == 0, "stop");
        CHECK(cam->ops->start(cam, &(rsd_camera_mode) { 424, 240, 60 }) == 0, "start 424x240@60");
        c.want = 2;
        run_for(&c, 5000);
        CHECK(c.n == 2 && c.w == 424 && c.h == 240, "latest start: %d frames %dx%d", c.n, c.w, c.h);

        /* destroy while a render is in flight */
        ctx_reset(&c);
        CHECK(cam->ops->start(cam, &(rsd_camera_mode) { 640, 360, 30 }) == 0, "start 640x360");
        rsd_camera_destroy(cam);
        close_loop(&loop);
        CHECK(c.n == 0, "frames after destroy: %d", c.n);

        /* a stalled loop loses frames (sequence skips) rather than getting a burst */
        uv_loop_init(&loop);
        cam = new_camera(&loop, &c, 4, NULL);
        rsd_camera_destroy(cam);
        rsd_sim_options_init(&o);
        o.mode = (rsd_camera_mode) { 424, 240, 90 };
        CHECK(o.max_lag_ms == 250, "default max_lag_ms %d", o.max_lag_ms);
        CHECK(rsd_sim_camera_new(&loop, &o, &cam) == 0, "new");
        rsd_camera_set_callbacks(cam, &(rsd_camera_callbacks) { .on_frame = on_frame, .on_event = on_event, .user = &c });
        c.cam = cam;
        c.stall_at = 2;
        c.stall_ms = 600;
        c.want = 5;
        CHECK(cam->ops->start(cam, NULL) == 0, "start");
        run_for(&c, 5000);
        /* 600 ms late: frame 3 is skipped up to about 2 + 600/11.1 = 56 */
        CHECK(c.n == 5 && c.seq[2] == 2 && c.seq[3] > 40 && c.seq[4] == c.seq[3] + 1, "after stall: %llu %llu %llu",
              (unsigned long long) c.seq[2], (unsigned long long) c.seq[3], (unsigned long long) c.seq[4]);
        CHECK(fabs(c.ts[3] - (double) (c.seq[3] + 1) * 1000.0 / 90) < 1e-9, "timestamp after the stall");
        c.stall_ms = 0;
        rsd_camera_destroy(cam);
        ctx_reset(&c);
        close_loop(&loop);

        /* scene_per_recording: a new scene per start */
        uv_loop_init(&loop);
        rsd_sim_options_init(&o);
        o.mode = (rsd_camera_mode) { 424, 240, 90 };
        o.scene_per_recording = true;
        o.scene_index = 10;
        CHECK(rsd_sim_camera_new(&loop, &o, &cam) == 0, "new");
        rsd_camera_set_callbacks(cam, &(rsd_camera_callbacks) { .on_frame = on_frame, .on_event = on_event, .user = &c });
        c.loop = &loop;
        c.cam = cam;
        uint64_t hashes[2];
        for (int k = 0; k < 2; k++) {
                ctx_reset(&c);
                c.want = 1;
                CHECK(cam->ops->start(cam, NULL) == 0, "start %d", k);
                run_for(&c, 5000);
                CHECK(c.n == 1, "frames %d", c.n);
                CHECK(rsd_sim_camera_get_scene_index(cam, &idx) == 0 && idx == 10u + k, "scene index %u", idx);
                hashes[k] = c.hash[0];
        }
        CHECK(hashes[0] != hashes[1], "same frame in two scenes");
        rsd_camera_destroy(cam);
        ctx_reset(&c);
        close_loop(&loop);
}

int main(void) {
        struct {
                const char *name;
                void (*fn)(void);
        } tests[] = {
                { "gauss", test_gauss },
                { "views", test_views },
                { "plane_noise", test_plane_noise },
                { "band", test_band },
                { "shadow", test_shadow },
                { "reproducible", test_reproducible },
                { "procedural", test_procedural },
                { "overlay", test_overlay },
                { "timing", test_timing },
                { "parse", test_parse },
                { "camera_info", test_camera_info },
                { "camera_stream", test_camera_stream },
                { "camera_unplug", test_camera_unplug },
                { "camera_lifecycle", test_camera_lifecycle },
        };

        for (size_t i = 0; i < RSD_ARRAY_SIZE(tests); i++) {
                int before = n_failed;
                double t0 = now_ms();
                tests[i].fn();
                printf("%-18s %s (%.0f ms)\n", tests[i].name, n_failed == before ? "ok" : "FAILED", now_ms() - t0);
        }
        printf("%d checks, %d failed\n", n_checks, n_failed);
        return n_failed ? 1 : 0;
}
