/* Unit tests of the simulated left IR image (rsd_sim_synthesize_ir): the projector's specular
 * return saturates glossy surfaces facing the camera and nothing else, matte surfaces sit in
 * the middle of the range, the noise is unbiased and a seed gives the same frame. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "common/util.h"
#include "daemon/device/sim_scene.h"
#include "tests/unit/check.h"

#define W 848
#define H 480

static double now_ms(void) {
        struct timespec ts;
        clock_gettime(CLOCK_MONOTONIC, &ts);
        return ts.tv_sec * 1e3 + ts.tv_nsec / 1e6;
}

/* A plane through (0, 0, z) whose normal is turned tilt_deg about y away from the camera. */
static rsd_sim_render *plane_render(const rsd_sim_view *v, double z, double tilt_deg, float ir, float gloss) {
        rsd_sim_scene *s = NULL;
        rsd_sim_render *r = NULL;
        rsd_sim_material m;
        double t = tilt_deg * M_PI / 180, p[3] = { 0, 0, z }, n[3] = { sin(t), 0, -cos(t) };

        if (rsd_sim_scene_new(&s) < 0)
                abort();
        rsd_sim_material_init(&m, 0.5f, 0.5f, 0.5f);
        m.ir_albedo = ir;
        m.gloss = gloss;
        if (rsd_sim_scene_add_plane(s, p, n, &m) < 0 || rsd_sim_render_new(v, NULL, &r) < 0)
                abort();
        rsd_sim_render_scene(r, s, NULL);
        rsd_sim_scene_free(s);
        return r;
}

/* Over the centre box of half size b: mean DN and the fraction at 255. */
static void centre_stats(const uint8_t *ir, int b, double *mean, double *sat) {
        double sum = 0;
        size_t n = 0, ns = 0;

        for (int y = H / 2 - b; y < H / 2 + b; y++)
                for (int x = W / 2 - b; x < W / 2 + b; x++) {
                        uint8_t d = ir[(size_t) y * W + x];
                        sum += d;
                        ns += d == 255;
                        n++;
                }
        *mean = sum / n;
        *sat = (double) ns / n;
}

static size_t count_sat(const uint8_t *ir, size_t n) {
        size_t k = 0;
        for (size_t i = 0; i < n; i++)
                k += ir[i] == 255;
        return k;
}

int main(void) {
        rsd_sim_view v;
        rsd_sim_ir_params p;
        uint8_t *a = malloc(W * H), *b = malloc(W * H);
        double mean, sat;

        if (!a || !b)
                return 1;
        rsd_sim_view_init(&v, RSD_SIM_D435, W, H);
        rsd_sim_ir_params_init(&p);

        {       /* the effects defaults carry the IR defaults */
                rsd_sim_effects e;
                rsd_sim_effects_init(&e);
                CHECK(memcmp(&e.ir, &p, sizeof(p)) == 0);
        }

        {       /* a typical matte surface at 1.5 m: mid-range, unbiased noise, never saturated */
                rsd_sim_render *r = plane_render(&v, 1.5, 0, 0.5f, 0);
                size_t i = (size_t) (H / 2) * W + W / 2;
                double clean = rsd_sim_ir_clean_dn(&p, r->ir[i], r->cos_inc[i], r->z[i], 0, 1);
                rsd_sim_synthesize_ir(r, &p, 1, 1.0, a);
                centre_stats(a, 20, &mean, &sat);
                printf("matte, ir albedo 0.5, 1.5 m, facing: clean %.1f DN, mean %.1f DN, saturated %.3f\n",
                       clean, mean, sat);
                CHECK(clean > 80 && clean < 160);
                CHECK(fabs(mean - clean) < 1.0);
                CHECK(count_sat(a, W * H) == 0);
                /* the same seed gives the same frame, another seed another */
                rsd_sim_synthesize_ir(r, &p, 1, 1.0, b);
                CHECK(memcmp(a, b, W * H) == 0);
                rsd_sim_synthesize_ir(r, &p, 2, 1.0, b);
                CHECK(memcmp(a, b, W * H) != 0);
                /* dimmed room light lowers it (the projector stays) */
                rsd_sim_synthesize_ir(r, &p, 1, 0.3, b);
                double dim;
                centre_stats(b, 20, &dim, &sat);
                CHECK(dim < mean - 20 && dim > 40);

                /* cost at 848x480 */
                double t0 = now_ms();
                for (int k = 0; k < 20; k++)
                        rsd_sim_synthesize_ir(r, &p, (uint64_t) k, 1.0, a);
                printf("IR synthesis at %dx%d: %.2f ms per frame\n", W, H, (now_ms() - t0) / 20);
                rsd_sim_render_free(r);
        }

        {       /* white matte at 1.5 m and dark matte at 0.6 m: not saturated either */
                rsd_sim_render *r = plane_render(&v, 1.5, 0, 0.9f, 0);
                rsd_sim_synthesize_ir(r, &p, 3, 1.0, a);
                centre_stats(a, 20, &mean, &sat);
                printf("matte, ir albedo 0.9, 1.5 m: mean %.1f DN\n", mean);
                CHECK(count_sat(a, W * H) == 0);
                rsd_sim_render_free(r);
                r = plane_render(&v, 0.6, 0, 0.95f * 0.08f, 0);
                rsd_sim_synthesize_ir(r, &p, 4, 1.0, a);
                centre_stats(a, 20, &mean, &sat);
                printf("dark matte, ir albedo 0.076, 0.6 m: mean %.1f DN\n", mean);
                CHECK(count_sat(a, W * H) == 0);
                CHECK(mean > 10 && mean < 200);
                rsd_sim_render_free(r);
                /* dark and glossy (the glossy patch class never applies to dark patches, but a
                 * dark glossy material can be built): the lobe does not depend on albedo */
        }

        {       /* glossy (gloss 0.6, the glossy patches') facing the camera at 1.5 m and at 4 m:
                 * saturated where it faces the camera, not towards the edges of the view */
                for (int k = 0; k < 2; k++) {
                        double z = k ? 4.0 : 1.5;
                        rsd_sim_render *r = plane_render(&v, z, 0, 0.5f, 0.6f);
                        rsd_sim_synthesize_ir(r, &p, 5, 1.0, a);
                        centre_stats(a, 20, &mean, &sat);
                        printf("glossy 0.6 at %.1f m, facing: mean %.1f DN, saturated %.3f\n", z, mean, sat);
                        CHECK(sat == 1.0);
                        /* the angle off facing where it stops saturating */
                        double lim = 0;
                        for (int x = W / 2; x < W; x++) {
                                size_t i = (size_t) (H / 2) * W + x;
                                if (a[i] == 255)
                                        lim = acos(r->cos_inc[i]) * 180 / M_PI;
                        }
                        printf("  saturated out to %.1f deg off facing\n", lim);
                        CHECK(lim > 20 && lim < 35);
                        CHECK(a[(size_t) (H / 2) * W + W - 1] < 255);   /* 43° at the edge */
                        rsd_sim_render_free(r);
                }
        }

        {       /* glossy seen at 60°: nowhere near saturation in the centre, and no pixel that
                 * is 50° or more off facing saturates */
                rsd_sim_render *r = plane_render(&v, 1.5, 60, 0.5f, 0.7f);
                size_t bad = 0;
                rsd_sim_synthesize_ir(r, &p, 6, 1.0, a);
                centre_stats(a, 20, &mean, &sat);
                printf("glossy 0.7 at 60 deg: mean %.1f DN, saturated %.3f\n", mean, sat);
                CHECK(sat == 0);
                CHECK(mean < 160);
                for (size_t i = 0; i < r->n; i++)
                        bad += r->z[i] > 0 && r->cos_inc[i] < cos(50 * M_PI / 180) && a[i] == 255;
                CHECK(bad == 0);
                rsd_sim_render_free(r);
        }

        {       /* a partial rect writes only the rect; nothing hit gives 0 (plus read noise) */
                rsd_sim_scene *s = NULL;
                rsd_sim_render *r = NULL;
                rsd_sim_rect rc = { 100, 50, 64, 32 };
                if (rsd_sim_scene_new(&s) < 0 || rsd_sim_render_new(&v, &rc, &r) < 0)
                        return 1;
                rsd_sim_render_scene(r, s, NULL);
                memset(a, 77, W * H);
                rsd_sim_synthesize_ir(r, &p, 7, 1.0, a);
                size_t outside = 0, inside_hi = 0;
                for (int y = 0; y < H; y++)
                        for (int x = 0; x < W; x++) {
                                bool in = x >= rc.x && x < rc.x + rc.w && y >= rc.y && y < rc.y + rc.h;
                                uint8_t d = a[(size_t) y * W + x];
                                outside += !in && d != 77;
                                inside_hi += in && d > 10;
                        }
                CHECK(outside == 0);
                CHECK(inside_hi == 0);
                rsd_sim_render_free(r);
                rsd_sim_scene_free(s);
        }

        {       /* procedural scenes: glossy surfaces saturate; matte ones only when bright and
                 * close (fixed exposure, 1/z² projector): never beyond 1.3 m */
                for (uint32_t idx = 0; idx < 3; idx++) {
                        rsd_sim_scene *s = NULL;
                        rsd_sim_render *r = NULL;
                        size_t ns = 0, ns_glossy = 0, nm = 0, ns_far_matte = 0;
                        double msum = 0;
                        if (rsd_sim_scene_new_procedural(1, idx, &s) < 0 || rsd_sim_render_new(&v, NULL, &r) < 0)
                                return 1;
                        rsd_sim_render_scene(r, s, NULL);
                        rsd_sim_synthesize_ir(r, &p, 8, 1.0, a);
                        for (size_t i = 0; i < r->n; i++) {
                                if (a[i] == 255) {
                                        ns++;
                                        ns_glossy += (r->mask[i] & RSD_SIM_PIX_GLOSSY) != 0;
                                        ns_far_matte += !(r->mask[i] & RSD_SIM_PIX_GLOSSY) && r->z[i] > 1.3;
                                }
                                if (r->z[i] > 1 && r->z[i] < 2 && !(r->mask[i] & (RSD_SIM_PIX_GLOSSY | RSD_SIM_PIX_DARK))) {
                                        nm++;
                                        msum += a[i];
                                }
                        }
                        printf("procedural scene (1, %u): saturated %.4f of pixels (%.3f of them glossy); "
                               "matte 1-2 m mean %.1f DN\n", idx, (double) ns / r->n, ns ? (double) ns_glossy / ns : 1.0,
                               nm ? msum / nm : 0);
                        CHECK((double) ns / r->n < 0.2);
                        CHECK(ns_far_matte == 0);
                        if (idx == 0)   /* the daemon's default scene: what saturates is glossy */
                                CHECK(ns > 0 && ns_glossy == ns);
                        /* with the scene's auto-exposure the matte surfaces do not clip (but for
                         * noise on the last 0.5%), the glossy ones facing the camera still do */
                        rsd_sim_ir_params pe = p;
                        pe.exposure = rsd_sim_ir_auto_exposure(r, &p);
                        rsd_sim_synthesize_ir(r, &pe, 8, 1.0, a);
                        size_t nsm = 0, nsg = 0, ng_facing = 0, nmat = 0;
                        for (size_t i = 0; i < r->n; i++) {
                                bool glossy = (r->mask[i] & RSD_SIM_PIX_GLOSSY) != 0;
                                if (!(r->z[i] > 0))
                                        continue;
                                nmat += !glossy;
                                nsm += !glossy && a[i] == 255;
                                if (glossy && r->gloss[i] >= 0.5 && r->cos_inc[i] > 0.98) {
                                        ng_facing++;
                                        nsg += a[i] == 255;
                                }
                        }
                        printf("  auto-exposure %.3f: matte saturated %.4f, glossy facing (cos > 0.98) saturated %zu of %zu\n",
                               pe.exposure, nmat ? (double) nsm / nmat : 0.0, nsg, ng_facing);
                        CHECK(pe.exposure > 0 && pe.exposure <= 1);
                        CHECK(nmat == 0 || (double) nsm / nmat < 0.006);
                        CHECK(nsg == ng_facing);
                        rsd_sim_render_free(r);
                        rsd_sim_scene_free(s);
                }
        }

        free(a);
        free(b);
        return check_report("test_sim_ir");
}
