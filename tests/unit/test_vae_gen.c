/* The VAE's data and generation path on simulated scenes (daemon/vae/vae_data.h,
 * vae_gen.h): targets and conditions in range, the 7×7 median against a sort, and a tiny
 * VAE trained for a short time on simulated frames — training and validation losses fall,
 * generated frames have the scene's size, sensible depths and a dropout rate in the range
 * of the measured frames, and the same seed gives the same frames. */
#include <math.h>
#include <stdbool.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "check.h"
#include "common/util.h"
#include "daemon/device/sim_scene.h"
#include "daemon/vae/vae.h"
#include "daemon/vae/vae_data.h"
#include "daemon/vae/vae_gen.h"

#define W 212     /* half of 424x240: the disparity noise of a real mode, not of a thumbnail */
#define H 120
#define S 32
#define FRAMES 24
#define SCENES 6        /* five to train on, one held out */
#define BATCH 8
#define STEPS 1200      /* 240 under the sanitizers: the same code, 3x slower, no rate checks */

typedef struct sim_scene {
        float gt[W * H];
        uint8_t rgb[W * H * 3];
        uint16_t depth[FRAMES][W * H];
        float cond[4 * S * S];
        float res[FRAMES][S * S];
        uint8_t drop[FRAMES][S * S];
        double drop_rate[FRAMES];
} sim_scene;

static void make_scene(sim_scene *o, uint32_t index) {
        rsd_sim_view v;
        rsd_sim_effects e;
        rsd_sim_scene *s = NULL;
        rsd_sim_render *r = NULL;
        rsd_sim_view_init(&v, RSD_SIM_D435, W, H);
        rsd_sim_effects_init(&e);
        if (rsd_sim_scene_new_procedural(5, index, &s) < 0 || rsd_sim_render_new(&v, NULL, &r) < 0)
                abort();
        rsd_sim_render_scene(r, s, NULL);
        rsd_sim_render_effects(r, &e);
        memcpy(o->gt, r->z, sizeof(o->gt));
        memcpy(o->rgb, r->color, sizeof(o->rgb));
        CHECK(rsd_vae_condition(S, o->gt, o->rgb, W, H, o->cond) == 0);
        for (int f = 0; f < FRAMES; f++) {
                rsd_sim_synthesize(r, &e, 100 * index + f, 1.0, o->depth[f], NULL);
                CHECK(rsd_vae_target(S, o->depth[f], v.depth_scale, o->gt, W, H, o->res[f], o->drop[f], NULL, NULL)
                      == 0);
                int dropped = 0, have_gt = 0;
                for (int i = 0; i < W * H; i++)
                        if (o->gt[i] > 0) {
                                have_gt++;
                                dropped += o->depth[f][i] == 0;
                        }
                o->drop_rate[f] = have_gt ? (double)dropped / have_gt : 0;
        }
        rsd_sim_render_free(r);
        rsd_sim_scene_free(s);
}

static void test_median(void) {
        float src[9 * 7], dst[9 * 7];
        uint64_t st = 3;
        for (int i = 0; i < 9 * 7; i++) {
                st = rsd_hash64(st + i);
                src[i] = (float)(st % 1000) / 10.0f;
        }
        CHECK(rsd_vae_median_filter(src, dst, 9, 7, 7) == 0);
        int bad = 0;
        for (int y = 0; y < 7; y++)
                for (int x = 0; x < 9; x++) {
                        float win[49];
                        int n = 0;
                        for (int dy = -3; dy <= 3; dy++)
                                for (int dx = -3; dx <= 3; dx++) {
                                        int yy = RSD_CLAMP(y + dy, 0, 6), xx = RSD_CLAMP(x + dx, 0, 8);
                                        win[n++] = src[yy * 9 + xx];
                                }
                        for (int i = 1; i < n; i++)     /* insertion sort: the oracle */
                                for (int j = i; j > 0 && win[j - 1] > win[j]; j--) {
                                        float t = win[j];
                                        win[j] = win[j - 1];
                                        win[j - 1] = t;
                                }
                        bad += dst[y * 9 + x] != win[24];
                }
        CHECK_INT(bad, 0);
        CHECK(rsd_vae_median_filter(src, dst, 9, 7, 4) < 0);     /* even sizes have no median pixel */
}

static void fill_batch(sim_scene *sc, const int *scene_of, int n, uint64_t seed, float *cond, float *target) {
        for (int b = 0; b < n; b++) {
                seed = rsd_hash64(seed + 1);
                sim_scene *o = &sc[scene_of[b]];
                int f = (int)(seed % FRAMES);
                memcpy(cond + (size_t)b * 4 * S * S, o->cond, sizeof(o->cond));
                memcpy(target + (size_t)b * 2 * S * S, o->res[f], sizeof(o->res[f]));
                for (int i = 0; i < S * S; i++)
                        target[(size_t)b * 2 * S * S + S * S + i] = o->drop[f][i] ? 1.0f : -1.0f;
        }
}

static double val_loss(rsd_vae *v, sim_scene *sc, float *cond, float *target, float *eps) {
        int scene_of[BATCH];
        double sum = 0;
        for (int b = 0; b < BATCH; b++)
                scene_of[b] = SCENES - 1;
        for (int i = 0; i < BATCH * 8; i++)
                eps[i] = (float)sin(i * 1.7);   /* fixed */
        for (int rep = 0; rep < 3; rep++) {
                rsd_vae_losses l;
                fill_batch(sc, scene_of, BATCH, 1000 + rep, cond, target);
                CHECK(rsd_vae_eval(v, cond, target, eps, BATCH, &l) == 0);
                sum += l.total;
        }
        return sum / 3;
}

int main(void) {
        test_median();

        sim_scene *sc = calloc(SCENES, sizeof(*sc));
        if (!sc)
                return 1;
        for (int i = 0; i < SCENES; i++)
                make_scene(&sc[i], (uint32_t)i);
        /* targets and conditions in the documented ranges */
        int cond_out = 0, res_out = 0, res_big = 0, drop_out = 0, dropped = 0, res_dropped = 0;
        for (int i = 0; i < SCENES; i++) {
                for (int j = 0; j < 4 * S * S; j++)
                        cond_out += !(sc[i].cond[j] >= -1 && sc[i].cond[j] <= 1);
                for (int f = 0; f < FRAMES; f++)
                        for (int j = 0; j < S * S; j++) {
                                res_out += !(fabsf(sc[i].res[f][j]) <= 1);
                                res_big += fabsf(sc[i].res[f][j]) > 0.01f;   /* 10 cm: edges only */
                                dropped += sc[i].drop[f][j];
                                drop_out += sc[i].drop[f][j] > 1;
                                res_dropped += sc[i].drop[f][j] && sc[i].res[f][j] != 0 &&
                                               fabsf(sc[i].res[f][j]) > 0.01f;
                        }
        }
        printf("targets: %d of %d residuals above 10 cm, %d dropped\n", res_big, SCENES * FRAMES * S * S, dropped);
        CHECK_INT(cond_out, 0);
        CHECK_INT(res_out, 0);
        CHECK_INT(drop_out, 0);
        CHECK(res_big < SCENES * FRAMES * S * S / 4);   /* far and edge pixels (σ_z grows with z²) */
        CHECK(dropped > 0);

        rsd_vae_config cfg;
        rsd_vae_config_default(&cfg, S);
        const int enc[5] = {4, 8, 8, 16, 16}, up[3] = {16, 8, 8};
        memcpy(cfg.enc, enc, sizeof(enc));
        memcpy(cfg.up, up, sizeof(up));
        cfg.head = 4;
        cfg.z_dim = 8;
        cfg.lr = 2e-3f;         /* a short run: ten times the thesis's rate */
        rsd_vae *v = NULL;
        CHECK(rsd_vae_new(&cfg, BATCH, RSD_VAE_TRAINING, 7, &v) == 0);
        if (!v)
                return check_report("test_vae_gen");
        float *cond = malloc(sizeof(float) * BATCH * 4 * S * S), *target = malloc(sizeof(float) * BATCH * 2 * S * S);
        float *eps = malloc(sizeof(float) * BATCH * 8);
        const char *san = getenv("RSD_SANITIZED");
        bool sanitized = san && strcmp(san, "1") == 0;
        int steps = sanitized ? STEPS / 5 : STEPS;
        double val0 = val_loss(v, sc, cond, target, eps), first = 0, last = 0;
        for (int step = 0; step < steps; step++) {
                int scene_of[BATCH];
                for (int b = 0; b < BATCH; b++)
                        scene_of[b] = (step + b) % (SCENES - 1);
                fill_batch(sc, scene_of, BATCH, (uint64_t)step * 77, cond, target);
                rsd_vae_losses l;
                CHECK(rsd_vae_train_step(v, cond, target, NULL, BATCH, &l) == 0);
                if (step < 20)
                        first += l.total / 20;
                if (step >= steps - 20)
                        last += l.total / 20;
        }
        double val1 = val_loss(v, sc, cond, target, eps);
        printf("train loss %.5f -> %.5f, validation %.5f -> %.5f\n", first, last, val0, val1);
        CHECK(last < 0.5 * first);
        CHECK(val1 < 0.8 * val0);   /* a scene it has not seen: less than on the training scenes */

        /* generation on the held-out scene */
        uint8_t *blob = NULL;
        size_t len = 0;
        char err[200] = "";
        rsd_vae_gen *g = NULL;
        CHECK(rsd_vae_save_mem(v, false, NULL, &blob, &len) == 0);
        CHECK(rsd_vae_gen_new(blob, len, 4, &g, err, sizeof(err)) == 0);
        if (!g) {
                fprintf(stderr, "gen: %s\n", err);
                return check_report("test_vae_gen");
        }
        enum { NGEN = 8 };
        float *out = malloc(sizeof(float) * NGEN * W * H), *again = malloc(sizeof(float) * NGEN * W * H);
        sim_scene *hs = &sc[SCENES - 1];
        CHECK(rsd_vae_gen_frames(g, hs->gt, hs->rgb, W, H, NGEN, 42, out) == 0);
        double lo = 1, hi = 0, gen_rate = 0, abs_err = 0;
        int bad = 0, n_valid = 0;
        for (int f = 0; f < FRAMES; f++) {
                lo = fmin(lo, hs->drop_rate[f]);
                hi = fmax(hi, hs->drop_rate[f]);
        }
        for (int f = 0; f < NGEN; f++) {
                int have_gt = 0, drop = 0;
                for (int i = 0; i < W * H; i++) {
                        float d = out[(size_t)f * W * H + i];
                        bad += !isfinite(d) || d < 0 || (hs->gt[i] <= 0 && d != 0);
                        if (hs->gt[i] > 0) {
                                have_gt++;
                                drop += d == 0;
                                if (d > 0) {
                                        abs_err += fabs(d - hs->gt[i]);
                                        n_valid++;
                                }
                        }
                }
                gen_rate += (double)drop / have_gt / NGEN;
        }
        abs_err /= n_valid ? n_valid : 1;
        /* the same on a training scene: what it has seen, it reproduces */
        float *o2 = malloc(sizeof(float) * NGEN * W * H);
        CHECK(rsd_vae_gen_frames(g, sc[0].gt, sc[0].rgb, W, H, NGEN, 42, o2) == 0);
        int hg = 0, dr = 0;
        for (int f = 0; f < NGEN; f++)
                for (int i = 0; i < W * H; i++)
                        if (sc[0].gt[i] > 0) {
                                hg++;
                                dr += o2[(size_t)f * W * H + i] == 0;
                        }
        double train_lo = 1, train_hi = 0, train_gen = (double)dr / hg;
        for (int f = 0; f < FRAMES; f++) {
                train_lo = fmin(train_lo, sc[0].drop_rate[f]);
                train_hi = fmax(train_hi, sc[0].drop_rate[f]);
        }
        printf("training scene: measured dropout %.4f..%.4f, generated %.4f\n", train_lo, train_hi, train_gen);
        if (!sanitized)
                CHECK(train_gen >= 0.8 * train_lo && train_gen <= 1.2 * train_hi);
        free(o2);
        printf("measured dropout %.4f..%.4f, generated %.4f; generated |depth - GT| %.4f m\n", lo, hi, gen_rate,
               abs_err);
        CHECK_INT(bad, 0);
        CHECK(n_valid > 0);
        /* on the unseen scene the measured range widened to a factor 1.5 either way: five
         * training scenes and a tiny model generalise only roughly */
        if (!sanitized)
                CHECK(gen_rate >= lo / 1.5 && gen_rate <= hi * 1.5);
        CHECK(abs_err < 0.1);   /* residuals near the measured ones' millimetres to centimetres */
        CHECK(rsd_vae_gen_frames(g, hs->gt, hs->rgb, W, H, NGEN, 42, again) == 0);
        CHECK(memcmp(out, again, sizeof(float) * NGEN * W * H) == 0);
        CHECK(rsd_vae_gen_frames(g, hs->gt, hs->rgb, W, H, NGEN, 43, again) == 0);
        CHECK(memcmp(out, again, sizeof(float) * NGEN * W * H) != 0);
        /* frame j does not depend on the batching (frame 5 from a call of 6, in a batch of 2
         * instead of 4): equal up to the GEMM's summation order */
        float *six = malloc(sizeof(float) * 6 * W * H);
        CHECK(rsd_vae_gen_frames(g, hs->gt, hs->rgb, W, H, 6, 42, six) == 0);
        double maxdiff = 0;
        int flipped = 0;
        for (int i = 0; i < W * H; i++) {
                float a = six[5 * W * H + i], b = out[5 * W * H + i];
                if ((a == 0) != (b == 0))
                        flipped++;
                else
                        maxdiff = fmax(maxdiff, fabs(a - b));
        }
        printf("batching: max |diff| %.3g m, %d dropout flips\n", maxdiff, flipped);
        CHECK(maxdiff < 1e-4);
        CHECK(flipped <= W * H / 1000);

        free(six);
        free(out);
        free(again);
        free(blob);
        rsd_vae_gen_free(g);
        rsd_vae_free(v);
        free(cond);
        free(target);
        free(eps);
        free(sc);
        return check_report("test_vae_gen");
}
