/* Unit tests of the simulator's alternative depth truth (daemon/device/sim_truth_alt.h): each
 * form on a hand-built scene, its strength on procedural rooms, determinism, the option
 * plumbing and the camera streaming from it. */
#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <uv.h>

#include "common/util.h"
#include "daemon/device/camera.h"
#include "daemon/device/sim.h"
#include "daemon/device/sim_scene.h"
#include "daemon/device/sim_truth_alt.h"
#include "tests/unit/check.h"

/* CHECK with a line of context when it fails (cond is evaluated twice: keep it pure). */
#define CHECKF(cond, ...)                                                       \
        do {                                                                    \
                CHECK(cond);                                                    \
                if (!(cond)) {                                                  \
                        fprintf(stderr, "    ");                                \
                        fprintf(stderr, __VA_ARGS__);                           \
                        fputc('\n', stderr);                                    \
                }                                                               \
        } while (0)

#define MUST(expr)                                                              \
        do {                                                                    \
                if (!(expr)) {                                                  \
                        fprintf(stderr, "%s:%d: setup failed: %s\n", __FILE__, __LINE__, #expr); \
                        exit(1);                                                \
                }                                                               \
        } while (0)

#define W 424
#define H 240
#define NPIX ((size_t) W * H)

/* ---- helpers ------------------------------------------------------------------------- */

static void view_424(rsd_sim_view *v) {
        rsd_sim_view_init(v, RSD_SIM_D435, W, H);   /* principal point exactly at the centre */
}

static rsd_sim_scene *plane_scene(double z, float ir, float gloss) {
        rsd_sim_scene *s = NULL;
        rsd_sim_material m;
        double p[3] = { 0, 0, z }, n[3] = { 0, 0, -1 };

        MUST(rsd_sim_scene_new(&s) == 0);
        rsd_sim_material_init(&m, 0.8f, 0.8f, 0.8f);
        if (ir > 0)
                m.ir_albedo = ir;
        m.gloss = gloss;
        MUST(rsd_sim_scene_add_plane(s, p, n, &m) == 0);
        return s;
}

static rsd_sim_render *render_of(const rsd_sim_view *v, const rsd_sim_scene *s) {
        rsd_sim_render *r = NULL;

        MUST(rsd_sim_render_new(v, NULL, &r) == 0);
        rsd_sim_render_scene(r, s, NULL);
        return r;
}

static rsd_sim_alt_plan *plan_of(const rsd_sim_render *r, unsigned effects) {
        rsd_sim_alt_plan *p = NULL;
        MUST(rsd_sim_alt_plan_new(r, effects, NULL, &p) == 0);
        return p;
}

/* Per-pixel tallies over nf frames: zeros, and sum / sum² of valid depth (m). */
typedef struct tally {
        int nf;
        int *zero;
        double *s1, *s2;
} tally;

static void tally_frames(const rsd_sim_alt_plan *p, int nf, uint64_t seed0, tally *t) {
        uint16_t *d = malloc(NPIX * sizeof(*d));

        MUST(d);
        t->nf = nf;
        t->zero = calloc(NPIX, sizeof(int));
        t->s1 = calloc(NPIX, sizeof(double));
        t->s2 = calloc(NPIX, sizeof(double));
        MUST(t->zero && t->s1 && t->s2);
        for (int f = 0; f < nf; f++) {
                MUST(rsd_sim_alt_plan_draw(p, seed0 + (uint64_t) f, 0, H, d) == 0);
                for (size_t i = 0; i < NPIX; i++) {
                        if (!d[i]) {
                                t->zero[i]++;
                                continue;
                        }
                        double z = d[i] * 0.001;
                        t->s1[i] += z;
                        t->s2[i] += z * z;
                }
        }
        free(d);
}

static void tally_free(tally *t) {
        free(t->zero);
        free(t->s1);
        free(t->s2);
}

/* Dropout fraction over columns [u0, u1) of all rows. */
static double drop_cols(const tally *t, int u0, int u1) {
        double z = 0, n = 0;
        for (int y = 0; y < H; y++)
                for (int x = u0; x < u1; x++) {
                        z += t->zero[(size_t) y * W + x];
                        n += t->nf;
                }
        return n ? z / n : 0;
}

/* ---- option lists -------------------------------------------------------------------- */

static void test_parse(void) {
        unsigned m = 77;
        char err[320], buf[256];

        CHECK(rsd_sim_alt_parse_effects(NULL, &m, NULL, 0) == 0 && m == 0);
        CHECK(rsd_sim_alt_parse_effects("default", &m, NULL, 0) == 0 && m == 0);
        CHECK(rsd_sim_alt_parse_effects(" default , range_limit,edge_flying_pixels ", &m, NULL, 0) == 0 &&
              m == (RSD_SIM_ALT_RANGE | RSD_SIM_ALT_EDGE_FLYING));
        CHECK(rsd_sim_alt_parse_effects("low_albedo_dropout,grazing_dropout,edge_flying_pixels,range_limit,"
                                        "specular_dropout,textureless_dropout", &m, NULL, 0) == 0 &&
              m == RSD_SIM_ALT_ALL);
        m = 77;
        CHECK(rsd_sim_alt_parse_effects("default,axial_noise", &m, err, sizeof(err)) == -ENOENT && m == 77);
        CHECKF(strstr(err, "\"axial_noise\"") != NULL, "error: %s", err);
        CHECK(rsd_sim_alt_parse_effects("range_limit,range_limit", &m, err, sizeof(err)) == -EEXIST);
        CHECK(rsd_sim_alt_parse_effects("default,default", &m, NULL, 0) == -EEXIST);
        CHECK(rsd_sim_alt_parse_effects("default,,range_limit", &m, NULL, 0) == -EINVAL);
        CHECK(rsd_sim_alt_parse_effects("range_limit,", &m, NULL, 0) == -EINVAL);
        CHECK(rsd_sim_alt_parse_effects("Range_Limit", &m, NULL, 0) == -ENOENT);

        CHECK(rsd_sim_alt_format_effects(RSD_SIM_ALT_TEXTURELESS | RSD_SIM_ALT_LOW_ALBEDO, buf, sizeof(buf)) == 0);
        CHECK_STR(buf, "default,low_albedo_dropout,textureless_dropout");
        CHECK(rsd_sim_alt_format_effects(RSD_SIM_ALT_ALL, buf, 20) == -ENOBUFS);
        CHECK_STR(rsd_sim_alt_effect_id(RSD_SIM_ALT_GRAZING), "grazing_dropout");
        CHECK(rsd_sim_alt_effect_id(3) == NULL);

        /* the options setter: switches truths, leaves o alone on failure */
        rsd_sim_options o;
        rsd_sim_options_init(&o);
        CHECK(!o.truth_alt && o.alt.random_p == 0.004);
        o.noise_library = true;
        CHECK(rsd_sim_options_set_truth_alt(&o, "default,nope", err, sizeof(err)) == -ENOENT);
        CHECK(!o.truth_alt && o.noise_library);
        CHECK(rsd_sim_options_set_truth_alt(&o, "specular_dropout", NULL, 0) == 0);
        CHECK(o.truth_alt && !o.noise_library && o.alt_effects == RSD_SIM_ALT_SPECULAR);

        rsd_sim_alt_params p;
        rsd_sim_alt_params_init(&p);
        CHECK(rsd_sim_alt_params_check(&p) == 0);
        p.random_p = 1.5;
        CHECK(rsd_sim_alt_params_check(&p) == -EINVAL);
        rsd_sim_alt_params_init(&p);
        p.edge_radius_px = NAN;
        CHECK(rsd_sim_alt_params_check(&p) == -EINVAL);
}

static void test_errors(void) {
        rsd_sim_view v;
        rsd_sim_scene *s = plane_scene(2, 0, 0);
        rsd_sim_render *r = NULL, *part = NULL;
        rsd_sim_alt_plan *p = NULL;
        rsd_sim_alt_params bad;
        rsd_sim_alt_pixel px;
        uint16_t d[4];

        view_424(&v);
        r = render_of(&v, s);
        MUST(rsd_sim_render_new(&v, &(rsd_sim_rect) { 10, 10, 20, 20 }, &part) == 0);
        CHECK(rsd_sim_alt_plan_new(part, 0, NULL, &p) == -EINVAL && p == NULL);
        CHECK(rsd_sim_alt_plan_new(r, 1u << 6, NULL, &p) == -EINVAL);
        rsd_sim_alt_params_init(&bad);
        bad.texture_block_px = 0;
        CHECK(rsd_sim_alt_plan_new(r, 0, &bad, &p) == -EINVAL);
        MUST(rsd_sim_alt_plan_new(r, RSD_SIM_ALT_ALL, NULL, &p) == 0);
        CHECK(rsd_sim_alt_plan_draw(p, 1, -1, 3, d) == -EINVAL);
        CHECK(rsd_sim_alt_plan_draw(p, 1, 0, H + 1, d) == -EINVAL);
        CHECK(rsd_sim_alt_plan_draw(p, 1, 5, 4, d) == -EINVAL);
        CHECK(rsd_sim_alt_plan_draw(p, 1, 5, 5, d) == 0);   /* no rows: nothing written */
        CHECK(rsd_sim_alt_plan_get_pixel(p, W, 0, &px) == -EINVAL);
        CHECK(rsd_sim_alt_plan_get_pixel(p, 0, -1, &px) == -EINVAL);
        CHECK(rsd_sim_alt_plan_free(p) == NULL && rsd_sim_alt_plan_free(NULL) == NULL);
        rsd_sim_render_free(part);
        rsd_sim_render_free(r);
        rsd_sim_scene_free(s);
}

/* ---- the base ------------------------------------------------------------------------ */

/* On a bright matte plane: the only dropout away from the band is the random 0.4 %; the
 * band ends on a soft edge 1.5–4.5 px beyond fB/z; σ_d grows with z. */
static void test_base_plane(void) {
        rsd_sim_view v;
        const double zs[3] = { 1.0, 2.0, 3.0 };
        double stdz[3];

        view_424(&v);
        double fb = rsd_sim_view_fb(&v);
        for (int k = 0; k < 3; k++) {
                double z = zs[k], d0 = fb / z;
                rsd_sim_scene *s = plane_scene(z, 0, 0);
                rsd_sim_render *r = render_of(&v, s);
                rsd_sim_alt_plan *p = plan_of(r, 0);
                tally t;

                tally_frames(p, 24, 100, &t);
                int u_clear = (int) ceil(d0 + 4.5);
                double drop = drop_cols(&t, u_clear, W);
                CHECKF(fabs(drop - 0.004) < 0.0012, "z=%g: dropout %.5f away from the band, want 0.004", z, drop);
                /* inside the hard part of the band: always invalid, also where fB/z ≤ u */
                CHECKF(drop_cols(&t, 0, (int) floor(d0 + 1.5)) == 1.0, "z=%g: band not solid", z);
                int geo = (int) ceil(d0);
                double pg = drop_cols(&t, geo, geo + 1);
                CHECKF(pg == 1.0, "z=%g: column %d (first geometric valid) drops %.3f, want 1 (margin)", z, geo, pg);
                /* a ramp: some column in the soft edge is partly valid */
                int partial = 0;
                for (int u = (int) floor(d0 + 1.5); u < u_clear; u++) {
                        double pu = drop_cols(&t, u, u + 1);
                        partial += pu > 0.05 && pu < 0.95;
                }
                CHECKF(partial >= 1, "z=%g: no soft band edge", z);

                /* noise: σ_z = z²·σ_d/fB with σ_d = 0.06·(1 + 0.1·z) (quantised to mm) */
                double sum2 = 0, cnt = 0;
                for (int y = 0; y < H; y++)
                        for (int x = u_clear; x < W; x++) {
                                size_t i = (size_t) y * W + x;
                                int nv = t.nf - t.zero[i];
                                if (nv < 2)
                                        continue;
                                double m = t.s1[i] / nv;
                                sum2 += t.s2[i] - nv * m * m;
                                cnt += nv - 1;
                        }
                stdz[k] = sqrt(sum2 / cnt);
                double want = z * z * 0.06 * (1 + 0.1 * z) / fb;
                want = sqrt(want * want + 0.001 * 0.001 / 12);
                CHECKF(fabs(stdz[k] / want - 1) < 0.04, "z=%g: σ_z %.2f mm, want %.2f", z, stdz[k] * 1e3, want * 1e3);
                rsd_sim_alt_pixel px;
                CHECK(rsd_sim_alt_plan_get_pixel(p, W / 2, H / 2, &px) == 0);
                CHECKF(fabs(px.disparity - fb / z) < 1e-3 * fb && px.p_fly == 0 && px.p_texture == 0,
                       "z=%g: pixel d0 %g fly %g tex %g", z, px.disparity, px.p_fly, px.p_texture);
                tally_free(&t);
                rsd_sim_alt_plan_free(p);
                rsd_sim_render_free(r);
                rsd_sim_scene_free(s);
        }
        /* not constant in disparity: σ(3 m)/σ(1 m) = 9·1.3/1.1, not the 9 of constant σ_d */
        double ratio = stdz[2] / stdz[0];
        CHECKF(fabs(ratio / (9 * 1.3 / 1.1) - 1) < 0.06, "σ(3 m)/σ(1 m) = %.2f, want %.2f", ratio, 9 * 1.3 / 1.1);
}

/* A box in front of a plane: occluded pixels always drop, the shadow spreads 1–2 px with
 * decreasing probability, pixels farther from it only the random 0.4 %. */
static void test_base_shadow(void) {
        rsd_sim_view v;
        rsd_sim_scene *s = plane_scene(2.5, 0, 0);
        rsd_sim_material m;
        const double c[3] = { 0, 0, 1.1 }, half[3] = { 0.2, 0.2, 0.1 };
        double zero[5] = { 0 }, n[5] = { 0 };
        size_t occ = 0, occ_drop = 0;
        tally t;

        rsd_sim_material_init(&m, 0.6f, 0.5f, 0.4f);
        MUST(rsd_sim_scene_add_box(s, c, half, 0, 0, &m) == 0);
        view_424(&v);
        rsd_sim_render *r = render_of(&v, s);
        rsd_sim_alt_plan *p = plan_of(r, 0);
        tally_frames(p, 40, 7, &t);
        for (int y = 0; y < H; y++) {
                const uint8_t *mk = r->mask + (size_t) y * W;
                int first_occ = -1;
                for (int x = 0; x < W; x++) {
                        size_t i = (size_t) y * W + x;
                        if (mk[x] & RSD_SIM_PIX_OCCLUDED) {
                                occ += t.nf;
                                occ_drop += t.zero[i];
                                if (first_occ < 0)
                                        first_occ = x;
                        }
                }
                /* rows through the box face, away from its top and bottom: the background
                 * left of the shadow at distance k = 1..4 */
                if (first_occ < 0 || fabs(y - v.cy) > 0.15 * v.fy / 1.0)
                        continue;
                for (int k = 1; k <= 4; k++) {
                        int x = first_occ - k;
                        if (x < 40)
                                continue;
                        zero[k] += t.zero[(size_t) y * W + x];
                        n[k] += t.nf;
                }
        }
        CHECKF(occ > 1000 && occ_drop == occ, "occluded pixels: %zu of %zu dropped", occ_drop, occ);
        double p1 = zero[1] / n[1], p2 = zero[2] / n[2], p3 = zero[3] / n[3], p4 = zero[4] / n[4];
        CHECKF(n[1] > 2000 && fabs(p1 - (1 - 0.996 * 0.5)) < 0.05, "shadow spread at 1 px: %.3f, want 0.50", p1);
        CHECKF(fabs(p2 - (1 - 0.996 * 0.825)) < 0.04, "shadow spread at 2 px: %.3f, want 0.18", p2);
        CHECKF(p3 < 0.015 && p4 < 0.015, "beyond the spread: %.3f %.3f, want 0.004", p3, p4);
        tally_free(&t);
        rsd_sim_alt_plan_free(p);
        rsd_sim_render_free(r);
        rsd_sim_scene_free(s);
}

/* ---- the hidden effects -------------------------------------------------------------- */

/* A dark square (NIR albedo 0.02, 2 cm proud of a bright plane at 2 m) drops out only with
 * low_albedo_dropout: p = 1 − exp(−(0.005/I)²), I ≈ 0.02/2² → 0.63, and gets noisier. */
static void test_low_albedo(void) {
        rsd_sim_view v;
        rsd_sim_scene *s = plane_scene(2.0, 0, 0);
        rsd_sim_material dark;
        const double c[3] = { 0.2, 0, 1.99 }, half[3] = { 0.25, 0.25, 0.01 };

        rsd_sim_material_init(&dark, 0.05f, 0.05f, 0.05f);
        dark.ir_albedo = 0.02f;
        MUST(rsd_sim_scene_add_box(s, c, half, 0, 0, &dark) == 0);
        view_424(&v);
        rsd_sim_render *r = render_of(&v, s);
        double res[2][2];   /* [effect off/on][dark/bright] */
        double sig[2];
        for (int on = 0; on < 2; on++) {
                rsd_sim_alt_plan *p = plan_of(r, on ? RSD_SIM_ALT_LOW_ALBEDO : 0);
                tally t;
                double z[2] = { 0 }, n[2] = { 0 };

                tally_frames(p, 16, 300, &t);
                for (int y = 0; y < H; y++)
                        for (int x = 20; x < W; x++) {
                                size_t i = (size_t) y * W + x;
                                bool in_dark = r->ir[i] < 0.03f;
                                /* interior of either region, 3 px from the square's outline */
                                bool edge = false;
                                for (int dy = -3; dy <= 3 && !edge; dy++)
                                        for (int dx = -3; dx <= 3 && !edge; dx++) {
                                                int xx = RSD_CLAMP(x + dx, 0, W - 1), yy = RSD_CLAMP(y + dy, 0, H - 1);
                                                edge = (r->ir[(size_t) yy * W + xx] < 0.03f) != in_dark;
                                        }
                                if (edge)
                                        continue;
                                z[!in_dark] += t.zero[i];
                                n[!in_dark] += t.nf;
                        }
                res[on][0] = z[0] / n[0];
                res[on][1] = z[1] / n[1];
                rsd_sim_alt_pixel px;
                int ud = (int) lrint(v.cx + v.fx * 0.2 / 1.99);
                CHECK(rsd_sim_alt_plan_get_pixel(p, ud, H / 2, &px) == 0);
                sig[on] = px.sigma_d;
                tally_free(&t);
                rsd_sim_alt_plan_free(p);
        }
        CHECKF(res[0][0] < 0.01 && res[0][1] < 0.01, "off: dark %.4f bright %.4f, want 0.004", res[0][0], res[0][1]);
        CHECKF(res[1][0] > 0.5 && res[1][0] < 0.75, "on: dark square drops %.3f, want ~0.63", res[1][0]);
        CHECKF(res[1][1] < 0.01, "on: bright plane drops %.4f", res[1][1]);
        CHECKF(sig[1] > 1.5 * sig[0], "σ_d on the dark square %.3f, without the effect %.3f", sig[1], sig[0]);
        rsd_sim_render_free(r);
        rsd_sim_scene_free(s);
}

/* At depth edges pixels read, frame by frame, depths strictly between the two surfaces,
 * spread over the whole gap; pixels away from edges (and every pixel without the effect)
 * never do. */
static void test_edge_flying(void) {
        rsd_sim_view v;
        rsd_sim_scene *s = plane_scene(2.5, 0, 0);
        rsd_sim_material m;
        const double zf = 1.0, zb = 2.5, c[3] = { 0, 0, zf + 0.1 }, half[3] = { 0.2, 0.2, 0.1 };
        uint16_t *d = malloc(NPIX * sizeof(*d));

        MUST(d);
        rsd_sim_material_init(&m, 0.6f, 0.5f, 0.4f);
        MUST(rsd_sim_scene_add_box(s, c, half, 0, 0, &m) == 0);
        view_424(&v);
        rsd_sim_render *r = render_of(&v, s);
        /* the box's right edge at this row: background side not occluded */
        int y0 = H / 2, ur = -1;
        for (int x = 0; x < W; x++)
                if (r->z[(size_t) y0 * W + x] < 1.5f)
                        ur = x;
        MUST(ur > 0 && ur < W - 10);

        for (int on = 0; on < 2; on++) {
                rsd_sim_alt_plan *p = plan_of(r, on ? RSD_SIM_ALT_EDGE_FLYING : 0);
                size_t near_between = 0, near_valid = 0, far_between = 0, far_valid = 0;
                double sum_between = 0, lo = 1e9, hi = 0;
                int nf = 30;

                for (int f = 0; f < nf; f++) {
                        MUST(rsd_sim_alt_plan_draw(p, 900 + (uint64_t) f, 0, H, d) == 0);
                        for (int y = 0; y < H; y++)
                                for (int x = 0; x < W; x++) {
                                        size_t i = (size_t) y * W + x;
                                        if (!d[i])
                                                continue;
                                        double z = d[i] * 0.001;
                                        bool between = z > zf + 0.08 && z < zb - 0.25;
                                        if (y == y0 || y == y0 + 10) {
                                                if (x >= ur - 1 && x <= ur + 2) {   /* within 2 px of the edge */
                                                        near_valid++;
                                                        near_between += between;
                                                        if (between) {
                                                                sum_between += z;
                                                                lo = RSD_MIN(lo, z);
                                                                hi = RSD_MAX(hi, z);
                                                        }
                                                }
                                        }
                                        /* every pixel more than 5 px from any depth edge */
                                        bool far = true;
                                        for (int dy = -5; dy <= 5 && far; dy += 5)
                                                for (int dx = -5; dx <= 5 && far; dx++) {
                                                        int xx = RSD_CLAMP(x + dx, 0, W - 1), yy = RSD_CLAMP(y + dy, 0, H - 1);
                                                        far = fabs(r->z[(size_t) yy * W + xx] - r->z[i]) < 0.3;
                                                }
                                        if (far) {
                                                far_valid++;
                                                far_between += between;
                                        }
                                }
                }
                if (on) {
                        double frac = (double) near_between / near_valid;
                        CHECKF(frac > 0.3 && frac < 0.8, "edge pixels in between: %.3f of %zu", frac, near_valid);
                        double mean = sum_between / (double) near_between, mid = 0.5 * (zf + 0.08 + zb - 0.25);
                        CHECKF(fabs(mean - mid) < 0.12 && lo < zf + 0.25 && hi > zb - 0.45,
                               "flying depths mean %.3f (want ~%.3f), range %.3f..%.3f", mean, mid, lo, hi);
                        rsd_sim_alt_pixel px;
                        CHECK(rsd_sim_alt_plan_get_pixel(p, ur, y0, &px) == 0);
                        CHECKF(fabs(px.z_near - zf) < 0.01 && fabs(px.z_far - zb) < 0.01 && px.p_fly >= 0.5 &&
                                       px.p_fly <= 0.75,
                               "edge pixel: near %.3f far %.3f p %.3f", px.z_near, px.z_far, px.p_fly);
                        CHECK(rsd_sim_alt_plan_get_pixel(p, ur + 6, y0, &px) == 0 && px.p_fly == 0);
                } else
                        CHECKF(near_between == 0, "without the effect %zu edge pixels in between", near_between);
                CHECKF(far_valid > 100000 && far_between == 0, "%zu of %zu pixels far from edges in between",
                       far_between, far_valid);
                rsd_sim_alt_plan_free(p);
        }
        free(d);
        rsd_sim_render_free(r);
        rsd_sim_scene_free(s);
}

/* range_limit: p = 1 − exp(−(z − 3.5)/4): nothing at 2 m, 0.58 at 7 m. */
static void test_range(void) {
        rsd_sim_view v;
        const double zs[2] = { 2.0, 7.0 };

        view_424(&v);
        for (int k = 0; k < 2; k++) {
                rsd_sim_scene *s = plane_scene(zs[k], 0, 0);
                rsd_sim_render *r = render_of(&v, s);
                int u0 = (int) ceil(rsd_sim_view_fb(&v) / zs[k] + 5);
                for (int on = 0; on < 2; on++) {
                        rsd_sim_alt_plan *p = plan_of(r, on ? RSD_SIM_ALT_RANGE : 0);
                        tally t;
                        tally_frames(p, 8, 40, &t);
                        double drop = drop_cols(&t, u0, W);
                        double want = on && zs[k] > 3.5 ? 1 - 0.996 * exp(-(zs[k] - 3.5) / 4) : 0.004;
                        CHECKF(fabs(drop - want) < 0.01, "z=%g range_limit %s: dropout %.4f, want %.4f", zs[k],
                               on ? "on" : "off", drop, want);
                        tally_free(&t);
                        rsd_sim_alt_plan_free(p);
                }
                rsd_sim_render_free(r);
                rsd_sim_scene_free(s);
        }
}

/* A floor seen from 1 m, looking 40° down (incidence ~20° at the bottom of the image to
 * ~80° at the top): dropout rises with the angle only with grazing_dropout, and the pixels
 * that stay valid get noisier. */
static void test_grazing(void) {
        rsd_sim_view v;
        rsd_sim_scene *s = NULL;
        rsd_sim_material m;
        const double pt[3] = { 0, 0, 0 }, nrm[3] = { 0, -1, 0 }, cam[3] = { 0, -1.0, 0 };

        MUST(rsd_sim_scene_new(&s) == 0);
        rsd_sim_scene_set_camera(s, cam, 0, 40 * M_PI / 180);
        rsd_sim_material_init(&m, 0.7f, 0.7f, 0.7f);
        MUST(rsd_sim_scene_add_plane(s, pt, nrm, &m) == 0);
        view_424(&v);
        rsd_sim_render *r = render_of(&v, s);
        double drop[2][2], sig[2][2], want[2] = { 0 };   /* [off/on][θ < 60° / θ > 78°] */

        for (int on = 0; on < 2; on++) {
                rsd_sim_alt_plan *p = plan_of(r, on ? RSD_SIM_ALT_GRAZING : 0);
                tally t;
                double z[2] = { 0 }, n[2] = { 0 }, sg[2] = { 0 }, ns[2] = { 0 };

                tally_frames(p, 8, 70, &t);
                for (int y = 0; y < H; y++)
                        for (int x = 30; x < W; x++) {
                                size_t i = (size_t) y * W + x;
                                if (!(r->mask[i] & RSD_SIM_PIX_HIT))
                                        continue;
                                double th = acos(r->cos_inc[i]) * 180 / M_PI;
                                int b = th < 60 ? 0 : th > 78 ? 1 : -1;
                                if (b < 0)
                                        continue;
                                rsd_sim_alt_pixel px;
                                rsd_sim_alt_plan_get_pixel(p, x, y, &px);
                                z[b] += t.zero[i];
                                n[b] += t.nf;
                                if (on) {   /* p = 1 − exp(−(tanθ/tan 74°)³) */
                                        double tt = tan(th * M_PI / 180) / tan(74 * M_PI / 180);
                                        want[b] += t.nf * (1 - 0.996 * exp(-tt * tt * tt));
                                }
                                if (px.p_static < 1) {
                                        sg[b] += px.sigma_d / (0.06 * (1 + 0.1 * r->z[i]));
                                        ns[b]++;
                                }
                        }
                CHECKF(n[0] > 5000 && n[1] > 5000, "θ bins: %.0f %.0f pixel-frames", n[0], n[1]);
                for (int b = 0; b < 2; b++) {
                        if (on)
                                want[b] /= n[b];
                        drop[on][b] = z[b] / n[b];
                        sig[on][b] = sg[b] / ns[b];
                }
                tally_free(&t);
                rsd_sim_alt_plan_free(p);
        }
        CHECKF(drop[0][1] < 0.02, "off: grazing dropout %.4f", drop[0][1]);
        CHECKF(fabs(drop[1][0] - want[0]) < 0.01 && drop[1][0] < 0.06, "on: dropout at θ < 60° %.4f, want %.4f",
               drop[1][0], want[0]);
        CHECKF(fabs(drop[1][1] - want[1]) < 0.02 && drop[1][1] > 0.5, "on: dropout at θ > 78° %.4f, want %.4f",
               drop[1][1], want[1]);
        CHECKF(fabs(sig[0][1] - 1) < 1e-3, "off: σ_d at grazing ×%.3f of the base", sig[0][1]);
        CHECKF(sig[1][1] > 1.5, "on: σ_d at grazing ×%.3f of the base", sig[1][1]);
        rsd_sim_render_free(r);
        rsd_sim_scene_free(s);
}

/* A glossy plane facing the camera washes out (p = 1 − exp(−3·0.7·cos²(π/2·θ/35°)), 0.88 on
 * the axis); a matte one does not, and neither does the glossy one without the effect. */
static void test_specular(void) {
        rsd_sim_view v;
        double res[2][2], want = 0, n = 0;   /* [matte/glossy][off/on] */

        view_424(&v);
        for (int g = 0; g < 2; g++) {
                rsd_sim_scene *s = plane_scene(2.0, 0, g ? 0.7f : 0);
                rsd_sim_render *r = render_of(&v, s);
                for (int on = 0; on < 2; on++) {
                        rsd_sim_alt_plan *p = plan_of(r, on ? RSD_SIM_ALT_SPECULAR : 0);
                        tally t;
                        tally_frames(p, 8, 11, &t);
                        /* the centre of the view, θ < 14° */
                        double z = 0, nz = 0;
                        for (int y = H / 2 - 40; y < H / 2 + 40; y++)
                                for (int x = W / 2 - 40; x < W / 2 + 40; x++) {
                                        size_t i = (size_t) y * W + x;
                                        z += t.zero[i];
                                        nz += t.nf;
                                        if (g && on) {
                                                double th = acos(r->cos_inc[i]) * 180 / M_PI, c = cos(M_PI / 2 * th / 35);
                                                want += 1 - 0.996 * exp(-3 * 0.7 * c * c);
                                                n++;
                                        }
                                }
                        res[g][on] = z / nz;
                        tally_free(&t);
                        rsd_sim_alt_plan_free(p);
                }
                rsd_sim_render_free(r);
                rsd_sim_scene_free(s);
        }
        CHECKF(res[0][0] < 0.01 && res[0][1] < 0.01 && res[1][0] < 0.01, "matte %.4f/%.4f, glossy off %.4f",
               res[0][0], res[0][1], res[1][0]);
        want /= n;
        CHECKF(want > 0.75 && fabs(res[1][1] - want) < 0.02, "glossy on: %.3f, want %.3f", res[1][1], want);
}

/* A uniform plane has no passive texture: ~20 % dropout, in blocks, only with
 * textureless_dropout; a finely patterned one keeps most of its pixels. */
static void test_textureless(void) {
        rsd_sim_view v;
        rsd_sim_scene *plain = plane_scene(2.0, 0, 0), *patt = NULL;
        rsd_sim_material m;
        const double pt[3] = { 0, 0, 2.0 }, nrm[3] = { 0, 0, -1 };

        MUST(rsd_sim_scene_new(&patt) == 0);
        rsd_sim_material_init(&m, 0.6f, 0.6f, 0.6f);
        m.patch_m = 0.02f;   /* ~2 px squares of varying brightness */
        m.seed = 5;
        MUST(rsd_sim_scene_add_plane(patt, pt, nrm, &m) == 0);
        view_424(&v);
        rsd_sim_render *rp = render_of(&v, plain), *rt = render_of(&v, patt);
        int u0 = 20;

        rsd_sim_alt_plan *p0 = plan_of(rp, 0), *p1 = plan_of(rp, RSD_SIM_ALT_TEXTURELESS), *p2 = plan_of(rt, RSD_SIM_ALT_TEXTURELESS);
        tally t0, t1, t2;
        tally_frames(p0, 8, 3, &t0);
        tally_frames(p1, 8, 3, &t1);
        tally_frames(p2, 8, 3, &t2);
        double d0 = drop_cols(&t0, u0, W), d1 = drop_cols(&t1, u0, W), d2 = drop_cols(&t2, u0, W);
        CHECKF(d0 < 0.01, "plain, off: %.4f", d0);
        CHECKF(d1 > 0.15 && d1 < 0.24, "plain, on: %.4f, want ~0.2", d1);
        CHECKF(d2 < 0.5 * d1, "patterned, on: %.4f (plain %.4f)", d2, d1);

        /* blobs, not pixels: a dropped pixel's right neighbour is mostly dropped too */
        uint16_t *d = malloc(NPIX * sizeof(*d));
        size_t both = 0, first = 0;
        MUST(d && rsd_sim_alt_plan_draw(p1, 12345, 0, H, d) == 0);
        for (int y = 0; y < H; y++)
                for (int x = u0; x < W - 1; x++)
                        if (!d[(size_t) y * W + x]) {
                                first++;
                                both += !d[(size_t) y * W + x + 1];
                        }
        double cond = (double) both / (double) first;
        CHECKF(cond > 0.6, "P(right neighbour dropped | dropped) = %.3f, want blobs (> 0.6)", cond);
        free(d);
        tally_free(&t0);
        tally_free(&t1);
        tally_free(&t2);
        rsd_sim_alt_plan_free(p0);
        rsd_sim_alt_plan_free(p1);
        rsd_sim_alt_plan_free(p2);
        rsd_sim_render_free(rp);
        rsd_sim_render_free(rt);
        rsd_sim_scene_free(plain);
        rsd_sim_scene_free(patt);
}

/* ---- procedural rooms ---------------------------------------------------------------- */

/* Every hidden effect leaves a clearly visible signal on the procedural rooms at 424x240,
 * and the base alone is modest. */
static void test_rooms(void) {
        rsd_sim_view v;
        const unsigned fx[] = { 0, RSD_SIM_ALT_LOW_ALBEDO, RSD_SIM_ALT_GRAZING, RSD_SIM_ALT_EDGE_FLYING,
                                RSD_SIM_ALT_RANGE, RSD_SIM_ALT_SPECULAR, RSD_SIM_ALT_TEXTURELESS };
        double drop[7] = { 0 }, fly[7] = { 0 };
        int ns = 4, nf = 2;
        uint16_t *d = malloc(NPIX * sizeof(*d));

        MUST(d);
        view_424(&v);
        for (int sc = 0; sc < ns; sc++) {
                rsd_sim_scene *s;
                MUST(rsd_sim_scene_new_procedural(1, (uint32_t) sc, &s) == 0);
                rsd_sim_render *r = render_of(&v, s);
                for (size_t e = 0; e < RSD_ARRAY_SIZE(fx); e++) {
                        rsd_sim_alt_plan *p = plan_of(r, fx[e]);
                        for (int f = 0; f < nf; f++) {
                                MUST(rsd_sim_alt_plan_draw(p, (uint64_t) (50 * sc + f), 0, H, d) == 0);
                                for (size_t i = 0; i < NPIX; i++) {
                                        if (!d[i])
                                                drop[e] += 1;
                                        else if (fabs(d[i] * 0.001 - r->z[i]) > 0.15 * r->z[i])
                                                fly[e] += 1;   /* far off its own surface */
                                }
                        }
                        rsd_sim_alt_plan_free(p);
                }
                rsd_sim_render_free(r);
                rsd_sim_scene_free(s);
        }
        for (size_t e = 0; e < RSD_ARRAY_SIZE(fx); e++) {
                drop[e] /= (double) ns * nf * NPIX;
                fly[e] /= (double) ns * nf * NPIX;
                printf("  rooms: %-20s dropout %5.2f %%  far off %5.2f %%\n", e ? rsd_sim_alt_effect_id(fx[e]) : "base",
                       100 * drop[e], 100 * fly[e]);
        }
        CHECKF(drop[0] > 0.01 && drop[0] < 0.08, "base dropout %.4f", drop[0]);
        for (size_t e = 1; e < RSD_ARRAY_SIZE(fx); e++) {
                if (fx[e] == RSD_SIM_ALT_EDGE_FLYING)
                        CHECKF(fly[e] - fly[0] > 0.005 && fabs(drop[e] - drop[0]) < 1e-3, "edge_flying_pixels: +%.4f off",
                               fly[e] - fly[0]);
                else
                        CHECKF(drop[e] - drop[0] > 0.015, "%s: +%.4f dropout", rsd_sim_alt_effect_id(fx[e]),
                               drop[e] - drop[0]);
        }
        free(d);
}

/* Same plan and seed: the same frame (also drawn in row bands); another seed: another. */
static void test_deterministic(void) {
        rsd_sim_view v;
        rsd_sim_scene *s;
        uint16_t *a = malloc(NPIX * 2), *b = malloc(NPIX * 2);

        MUST(a && b);
        view_424(&v);
        MUST(rsd_sim_scene_new_procedural(3, 2, &s) == 0);
        rsd_sim_render *r1 = render_of(&v, s), *r2 = render_of(&v, s);
        rsd_sim_alt_plan *p1 = plan_of(r1, RSD_SIM_ALT_ALL), *p2 = plan_of(r2, RSD_SIM_ALT_ALL);
        rsd_sim_render_free(r2);   /* the plan does not need its render */
        MUST(rsd_sim_alt_plan_draw(p1, 42, 0, H, a) == 0);
        memset(b, 0xff, NPIX * 2);
        MUST(rsd_sim_alt_plan_draw(p2, 42, 0, 100, b) == 0);
        MUST(rsd_sim_alt_plan_draw(p2, 42, 100, H, b) == 0);
        CHECK(memcmp(a, b, NPIX * 2) == 0);
        MUST(rsd_sim_alt_plan_draw(p1, 43, 0, H, b) == 0);
        size_t diff = 0;
        for (size_t i = 0; i < NPIX; i++)
                diff += a[i] != b[i];
        CHECKF(diff > NPIX / 4, "seeds 42 and 43 differ in %zu pixels only", diff);
        rsd_sim_alt_plan_free(p1);
        rsd_sim_alt_plan_free(p2);
        rsd_sim_render_free(r1);
        rsd_sim_scene_free(s);
        free(a);
        free(b);
}

/* ---- the camera ---------------------------------------------------------------------- */

typedef struct cam_ctx {
        uv_loop_t *loop;
        int n, want;
        uint16_t *depth[4];
        int err;
} cam_ctx;

static void on_frame(rsd_camera *cam, const rsd_frame *f, void *user) {
        cam_ctx *c = user;
        size_t n = (size_t) f->width * f->height;

        if (c->n < 4) {
                c->depth[c->n] = malloc(n * 2);
                MUST(c->depth[c->n]);
                memcpy(c->depth[c->n], f->depth, n * 2);
        }
        if (++c->n >= c->want) {
                cam->ops->stop(cam);
                uv_stop(c->loop);
        }
}

static void on_event(rsd_camera *cam, rsd_camera_event ev, int err, void *user) {
        cam_ctx *c = user;
        if (ev == RSD_CAMERA_STREAM_ERROR) {
                c->err = err ? err : -EIO;
                uv_stop(c->loop);
        }
}

static void on_guard(uv_timer_t *t) {
        uv_stop(t->loop);
}

/* Streams want frames from a camera with these options into c. */
static void stream(const rsd_sim_options *o, cam_ctx *c) {
        uv_loop_t loop;
        uv_timer_t guard;
        rsd_camera *cam = NULL;
        rsd_camera_callbacks cb = { .on_frame = on_frame, .on_event = on_event, .user = c };

        uv_loop_init(&loop);
        c->loop = &loop;
        MUST(rsd_sim_camera_new(&loop, o, &cam) == 0);
        rsd_camera_set_callbacks(cam, &cb);
        uv_timer_init(&loop, &guard);
        uv_timer_start(&guard, on_guard, 20000, 0);
        CHECK(cam->ops->start(cam, NULL) == 0);
        uv_run(&loop, UV_RUN_DEFAULT);
        rsd_camera_destroy(cam);
        uv_close((uv_handle_t *) &guard, NULL);
        uv_run(&loop, UV_RUN_DEFAULT);
        CHECK(uv_loop_close(&loop) == 0);
}

static void cam_ctx_free(cam_ctx *c) {
        for (int i = 0; i < 4; i++)
                free(c->depth[i]);
}

/* The camera streams from the alt truth: reproducibly, and with its band margin (the first
 * valid column of a row lies beyond the geometric fB/z + 1.5). */
static void test_camera(void) {
        rsd_sim_options o;
        rsd_camera *cam = NULL;
        uv_loop_t loop;
        cam_ctx a = { .want = 3 }, b = { .want = 3 }, lib = { .want = 1 };

        rsd_sim_options_init(&o);
        o.seed = 9;
        o.mode = (rsd_camera_mode) { W, H, 90 };
        o.max_lag_ms = -1;
        stream(&o, &lib);

        MUST(rsd_sim_options_set_truth_alt(&o, "default,edge_flying_pixels,range_limit", NULL, 0) == 0);
        stream(&o, &a);
        stream(&o, &b);
        CHECKF(a.err == 0 && b.err == 0 && a.n == 3 && b.n == 3, "alt streams: %d/%d frames, errors %d/%d", a.n, b.n,
               a.err, b.err);
        if (a.n == 3 && b.n == 3 && lib.n == 1) {
                CHECK(memcmp(a.depth[0], b.depth[0], NPIX * 2) == 0 && memcmp(a.depth[2], b.depth[2], NPIX * 2) == 0);
                CHECK(memcmp(a.depth[0], a.depth[1], NPIX * 2) != 0);
                CHECK(memcmp(a.depth[0], lib.depth[0], NPIX * 2) != 0);
                /* the band: with z of the first valid pixel, u ≥ fB/z + 1.5 (geometric: fB/z) */
                rsd_sim_view v;
                rsd_sim_view_init(&v, RSD_SIM_D435, W, H);
                double fb = rsd_sim_view_fb(&v);
                int bad = 0, rows = 0;
                for (int f = 0; f < 3; f++)
                        for (int y = 0; y < H; y++) {
                                const uint16_t *row = a.depth[f] + (size_t) y * W;
                                int x = 0;
                                while (x < W && !row[x])
                                        x++;
                                if (x == W)
                                        continue;
                                rows++;
                                /* a flying or noisy value may read a little nearer: 20 % slack */
                                bad += x < fb / (row[x] * 0.001) * 0.8 + 1.5;
                        }
                CHECKF(rows > 600 && bad < rows / 50, "%d of %d rows start inside the alt band", bad, rows);
        }

        /* both truths at once, or bad strengths: refused */
        uv_loop_init(&loop);
        o.noise_library = true;
        CHECK(rsd_sim_camera_new(&loop, &o, &cam) == -EINVAL);
        o.noise_library = false;
        o.alt.texture_half_px = 0;
        CHECK(rsd_sim_camera_new(&loop, &o, &cam) == -EINVAL);
        uv_run(&loop, UV_RUN_DEFAULT);
        CHECK(uv_loop_close(&loop) == 0);
        cam_ctx_free(&a);
        cam_ctx_free(&b);
        cam_ctx_free(&lib);
}

int main(void) {
        struct {
                const char *name;
                void (*fn)(void);
        } tests[] = {
                { "parse", test_parse },
                { "errors", test_errors },
                { "base_plane", test_base_plane },
                { "base_shadow", test_base_shadow },
                { "low_albedo", test_low_albedo },
                { "edge_flying", test_edge_flying },
                { "range", test_range },
                { "grazing", test_grazing },
                { "specular", test_specular },
                { "textureless", test_textureless },
                { "rooms", test_rooms },
                { "deterministic", test_deterministic },
                { "camera", test_camera },
        };

        for (size_t i = 0; i < RSD_ARRAY_SIZE(tests); i++) {
                int before = check_failed_count;
                tests[i].fn();
                printf("%-14s %s\n", tests[i].name, check_failed_count == before ? "ok" : "FAILED");
        }
        return check_report("test_sim_alt");
}
