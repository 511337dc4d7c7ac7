/* Unit tests of daemon/consolidate: the medians against naive sort-based oracles, motion
 * scores, scene rejection, speckle closing, the cross-bilateral fill, the noise
 * representation and the whole pipeline on small synthetic scenes. No timing assertions. */
#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "common/util.h"
#include "daemon/consolidate/consolidate.h"

static int n_checks, n_failed;

#define CHECK(cond, ...)                                                                \
        do {                                                                            \
                n_checks++;                                                             \
                if (!(cond)) {                                                          \
                        n_failed++;                                                     \
                        fprintf(stderr, "%s:%d: FAILED %s: ", __FILE__, __LINE__, #cond); \
                        fprintf(stderr, __VA_ARGS__);                                   \
                        fputc('\n', stderr);                                            \
                }                                                                       \
        } while (0)

/* Stop a loop of checks after the first failure, so one bug does not print thousands. */
#define CHECK_BREAK(cond, ...)                                                          \
        if (!(cond)) {                                                                  \
                CHECK(cond, __VA_ARGS__);                                               \
                break;                                                                  \
        }

static void *xmalloc(size_t n) {
        void *p = calloc(1, n ? n : 1);
        if (!p)
                abort();
        return p;
}

static int cmp_u16(const void *a, const void *b) {
        return (int)*(const uint16_t *)a - (int)*(const uint16_t *)b;
}

/* numpy median of v[0, n): the middle value, or the mean of the two middle ones. */
static double oracle_median(uint16_t *v, int n) {
        if (n == 0)
                return 0;
        qsort(v, n, sizeof(*v), cmp_u16);
        return n % 2 ? v[n / 2] : (v[n / 2 - 1] + (double)v[n / 2]) / 2;
}

/* ---- Step 4: depth median -------------------------------------------------------------- */

/* Kinds of pixel, so that every selection path (short sort, counting, quickselect) and
 * every special case (no sample, one, two) is hit. */
static uint16_t sample(rsd_rng *g, int kind, uint16_t base, int f) {
        switch (kind) {
        case 0: return 0;                                               /* never valid */
        case 1: return base;                                            /* constant */
        case 2: return (uint16_t)(base + (int)(rsd_rng_next(g) % 41) - 20); /* narrow */
        case 3: return (uint16_t)(1 + rsd_rng_next(g) % 65535);          /* wide: quickselect */
        case 4: return (uint16_t)(f % 2 ? 700 : 9000 + rsd_rng_next(g) % 3); /* bimodal */
        default: return (uint16_t)(65535 - rsd_rng_next(g) % 3);         /* top of range */
        }
}

static void test_depth_median(void) {
        static const int ns[] = { 0, 1, 2, 3, 4, 5, 7, 8, 12, 13, 16, 17, 64, 200 };
        const int w = 37, h = 23, npx = w * h;
        rsd_rng g;

        rsd_rng_seed(&g, 42);
        for (size_t t = 0; t < RSD_ARRAY_SIZE(ns); t++) {
                int n = ns[t];
                uint16_t *stack = xmalloc((size_t)(n ? n : 1) * npx * sizeof(*stack));
                const uint16_t **frames = xmalloc((n ? n : 1) * sizeof(*frames));
                uint16_t *v = xmalloc((n ? n : 1) * sizeof(*v));
                float *med = xmalloc(npx * sizeof(*med));
                uint16_t *cnt = xmalloc(npx * sizeof(*cnt));

                for (int f = 0; f < n; f++)
                        frames[f] = stack + (size_t)f * npx;
                for (int i = 0; i < npx; i++) {
                        int kind = (int)(rsd_rng_next(&g) % 6);
                        uint16_t base = (uint16_t)(300 + rsd_rng_next(&g) % 9000);
                        double pz = (double[]){ 0, 0.05, 0.5, 0.95 }[rsd_rng_next(&g) % 4];
                        for (int f = 0; f < n; f++)
                                stack[(size_t)f * npx + i] = rsd_rng_uniform(&g) < pz ? 0 : sample(&g, kind, base, f);
                }
                for (int threads = 1; threads <= 3; threads++) {
                        memset(med, 0xff, npx * sizeof(*med));
                        int r = rsd_depth_median(frames, n, w, h, threads, med, cnt);
                        CHECK(r == 0, "n=%d threads=%d r=%d", n, threads, r);
                        for (int i = 0; i < npx; i++) {
                                int k = 0;
                                for (int f = 0; f < n; f++)
                                        if (stack[(size_t)f * npx + i])
                                                v[k++] = stack[(size_t)f * npx + i];
                                double want = oracle_median(v, k);
                                CHECK_BREAK(cnt[i] == k, "n=%d threads=%d px=%d count %d want %d", n, threads, i, cnt[i], k);
                                CHECK_BREAK(med[i] == (float)want, "n=%d threads=%d px=%d count=%d median %.1f want %.1f",
                                            n, threads, i, k, med[i], want);
                        }
                }
                free(stack);
                free(frames);
                free(v);
                free(med);
                free(cnt);
        }

        /* The 2-frame rule spelled out: mean of two, or the one non-zero value. */
        uint16_t a[4] = { 1000, 0, 0, 0 }, b[4] = { 1001, 1500, 0, 7 };
        const uint16_t *fr[2] = { a, b };
        float m[4];
        uint16_t c[4];
        CHECK(rsd_depth_median(fr, 2, 4, 1, 1, m, c) == 0, "2 frames");
        CHECK(m[0] == 1000.5f && m[1] == 1500 && m[2] == 0 && m[3] == 7, "2 frames: %g %g %g %g", m[0], m[1], m[2], m[3]);
        CHECK(c[0] == 2 && c[1] == 1 && c[2] == 0 && c[3] == 1, "2 frames counts %d %d %d %d", c[0], c[1], c[2], c[3]);
        CHECK(rsd_depth_median(fr, 1, 4, 1, 1, m, c) == 0 && m[0] == 1000 && m[1] == 0 && c[0] == 1, "1 frame = itself");
        CHECK(rsd_depth_median(fr, 2, 0, 1, 1, m, c) == -EINVAL, "bad shape");
        CHECK(rsd_depth_median(NULL, 2, 4, 1, 1, m, c) == -EINVAL, "no frames");
}

/* ---- Step 1: colour median ------------------------------------------------------------- */

static void test_color_median(void) {
        static const int ns[] = { 1, 2, 3, 4, 9, 10, 33, 254, 255, 256 };   /* 256: past the byte lanes */
        const int w = 19, h = 11, ne = w * h * 3;
        rsd_rng g;

        rsd_rng_seed(&g, 7);
        for (size_t t = 0; t < RSD_ARRAY_SIZE(ns); t++) {
                int n = ns[t];
                uint8_t *stack = xmalloc((size_t)n * ne);
                const uint8_t **frames = xmalloc(n * sizeof(*frames));
                uint16_t *v = xmalloc(n * sizeof(*v)), *m2 = xmalloc(ne * sizeof(*m2));
                uint8_t *m = xmalloc(ne);

                for (int f = 0; f < n; f++)
                        frames[f] = stack + (size_t)f * ne;
                for (int i = 0; i < ne; i++) {
                        int base = (int)(rsd_rng_next(&g) % 256), spread = i % 3 ? 5 : 256;
                        for (int f = 0; f < n; f++) {
                                int x = base + (int)(rsd_rng_next(&g) % (2 * spread + 1)) - spread;
                                stack[(size_t)f * ne + i] = (uint8_t)RSD_CLAMP(x, 0, 255);
                        }
                }
                CHECK(rsd_color_median(frames, n, w, h, 2, m, m2) == 0, "n=%d", n);
                for (int i = 0; i < ne; i++) {
                        for (int f = 0; f < n; f++)
                                v[f] = stack[(size_t)f * ne + i];
                        double want = oracle_median(v, n);
                        CHECK_BREAK(m2[i] == (uint16_t)(2 * want), "n=%d el=%d median2 %d want %.1f", n, i, m2[i], 2 * want);
                        CHECK_BREAK(m[i] == (uint8_t)floor(want + 0.5), "n=%d el=%d median %d want %.1f", n, i, m[i], want);
                }
                free(stack);
                free(frames);
                free(v);
                free(m2);
                free(m);
        }
}

/* The IR median: the same numpy median on single-channel frames, odd sizes included. */
static void test_gray_median(void) {
        const int w = 37, h = 5, ne = w * h;
        const int ns[] = {1, 2, 7, 30};
        rsd_rng g;

        rsd_rng_seed(&g, 11);
        for (size_t t = 0; t < RSD_ARRAY_SIZE(ns); t++) {
                int n = ns[t];
                uint8_t *stack = xmalloc((size_t)n * ne), *m = xmalloc(ne);
                const uint8_t **frames = xmalloc(n * sizeof(*frames));
                uint16_t *v = xmalloc(n * sizeof(*v));

                for (int f = 0; f < n; f++)
                        frames[f] = stack + (size_t)f * ne;
                for (size_t i = 0; i < (size_t)n * ne; i++)
                        stack[i] = (uint8_t)(rsd_rng_next(&g) % 256);
                CHECK(rsd_gray_median(frames, n, w, h, 2, m) == 0, "n=%d", n);
                for (int i = 0; i < ne; i++) {
                        for (int f = 0; f < n; f++)
                                v[f] = stack[(size_t)f * ne + i];
                        double want = oracle_median(v, n);
                        CHECK_BREAK(m[i] == (uint8_t)floor(want + 0.5), "n=%d el=%d median %d want %.1f", n, i, m[i], want);
                }
                free(stack);
                free(m);
                free(frames);
                free(v);
        }
        CHECK(rsd_gray_median(NULL, 1, w, h, 1, (uint8_t[1]){0}) == -EINVAL, "NULL frames");
}

/* ---- Step 2: motion ---------------------------------------------------------------------- */

static void test_motion(void) {
        const int w = 64, h = 48, npx = w * h, n = 20, sq = 12;
        rsd_consolidate_params p;
        rsd_rng g;
        uint8_t *stack = xmalloc((size_t)n * npx * 3), *med = xmalloc(npx * 3);
        uint16_t *m2 = xmalloc(npx * 3 * sizeof(*m2));
        const uint8_t **frames = xmalloc(n * sizeof(*frames));
        rsd_frame_score *sc = xmalloc(n * sizeof(*sc));

        rsd_consolidate_params_init(&p);
        rsd_rng_seed(&g, 3);
        for (int f = 0; f < n; f++) {
                uint8_t *fr = stack + (size_t)f * npx * 3;
                frames[f] = fr;
                for (int y = 0; y < h; y++)
                        for (int x = 0; x < w; x++)
                                for (int c = 0; c < 3; c++)   /* texture 40..100, noise ±3 */
                                        fr[(y * w + x) * 3 + c] = (uint8_t)(40 + (x + 2 * y + 7 * c) % 58 +
                                                                            (int)(rsd_rng_next(&g) % 7));
                if (f >= 5 && f <= 7)   /* a moving bright square */
                        for (int y = 10; y < 10 + sq; y++)
                                for (int x = 5 + 15 * (f - 5); x < 5 + 15 * (f - 5) + sq; x++)
                                        memset(fr + (y * w + x) * 3, 250, 3);
                if (f == 12)            /* lighting: everything brighter */
                        for (int i = 0; i < npx * 3; i++)
                                fr[i] = (uint8_t)RSD_MIN(fr[i] + 120, 255);
        }
        CHECK(rsd_color_median(frames, n, w, h, 2, med, m2) == 0, "median");
        CHECK(rsd_motion_scores(frames, n, w, h, m2, &p, sc) == 0, "scores");
        for (int f = 0; f < n; f++) {
                bool square = f >= 5 && f <= 7, light = f == 12;
                int64_t want = square ? sq * sq : light ? npx : 0;
                CHECK(sc[f].moving_pixels == want, "frame %d moving %lld want %lld", f, (long long)sc[f].moving_pixels,
                      (long long)want);
                CHECK(fabs(sc[f].motion_fraction - (double)want / npx) < 1e-12, "frame %d fraction %g", f, sc[f].motion_fraction);
                CHECK(sc[f].verdict == (square || light ? RSD_FRAME_MOTION : RSD_FRAME_KEPT), "frame %d verdict %s", f,
                      rsd_frame_verdict_to_string(sc[f].verdict));
        }
        CHECK(strcmp(rsd_frame_verdict_to_string(RSD_FRAME_MOTION), "motion") == 0, "motion string");
        CHECK(strcmp(rsd_frame_verdict_to_string(RSD_FRAME_KEPT), "kept") == 0, "kept string");
        CHECK(rsd_frame_verdict_to_string(_RSD_FRAME_VERDICT_MAX) == NULL, "bad verdict string");

        /* The threshold is >= on the exact (possibly .5) median: median 100.5 everywhere. */
        uint8_t *fa = xmalloc(npx * 3);
        const uint8_t *one[1] = { fa };
        for (int i = 0; i < npx * 3; i++)
                m2[i] = 201;
        memset(fa, 100, npx * 3);
        memset(fa, 203, 3);             /* pixel 0: mean |Δ| 102.5 → moving */
        memset(fa + 3, 202, 3);         /* pixel 1: 101.5 → not */
        CHECK(rsd_motion_scores(one, 1, w, h, m2, &p, sc) == 0 && sc[0].moving_pixels == 1, "moving %lld want 1",
              (long long)sc[0].moving_pixels);
        /* One pixel in 3072 is 0.000326 > 0.0002: rejected; with a looser limit, kept. */
        CHECK(sc[0].verdict == RSD_FRAME_MOTION, "one pixel rejects");
        p.motion_max_fraction = 0.001;
        CHECK(rsd_motion_scores(one, 1, w, h, m2, &p, sc) == 0 && sc[0].verdict == RSD_FRAME_KEPT, "looser limit keeps");

        free(fa);
        free(stack);
        free(med);
        free(m2);
        free(frames);
        free(sc);
}

/* ---- Step 3: scene ----------------------------------------------------------------------- */

static void test_scene(void) {
        static const struct { int n, kept; rsd_scene_verdict want; } cases[] = {
                { 200, 50, RSD_SCENE_TOO_FEW_FRAMES }, { 200, 51, RSD_SCENE_OK }, { 200, 200, RSD_SCENE_OK },
                { 100, 25, RSD_SCENE_TOO_FEW_FRAMES }, { 100, 26, RSD_SCENE_OK }, { 1, 1, RSD_SCENE_OK },
                { 2, 1, RSD_SCENE_OK }, { 4, 1, RSD_SCENE_TOO_FEW_FRAMES }, { 8, 0, RSD_SCENE_TOO_FEW_FRAMES },
                { 200, 0, RSD_SCENE_TOO_FEW_FRAMES },
        };
        rsd_consolidate_params p;

        rsd_consolidate_params_init(&p);
        for (size_t i = 0; i < RSD_ARRAY_SIZE(cases); i++) {
                rsd_scene_verdict v = rsd_scene_check(cases[i].n, cases[i].kept, &p);
                CHECK(v == cases[i].want, "n=%d kept=%d: %s want %s", cases[i].n, cases[i].kept,
                      rsd_scene_verdict_to_string(v), rsd_scene_verdict_to_string(cases[i].want));
        }
        CHECK(rsd_scene_check(10, 11, &p) == _RSD_SCENE_VERDICT_INVALID, "kept > n");
        p.scene_min_kept = 0;
        CHECK(rsd_scene_check(200, 1, &p) == RSD_SCENE_OK, "limit 0 keeps any kept frame");
        CHECK(strcmp(rsd_scene_verdict_to_string(RSD_SCENE_TOO_FEW_FRAMES), "too-few-frames") == 0, "string");
}

/* ---- Step 5: speckle closing --------------------------------------------------------------- */

static void test_speckle(void) {
        const int w = 64, h = 80, npx = w * h;
        float *med = xmalloc(npx * sizeof(*med));
        uint8_t *closed = xmalloc(npx);
        int bad = 0;

        for (int i = 0; i < npx; i++)
                med[i] = 1000;
        for (int y = 10; y < 40; y++)           /* a 30×30 hole ... */
                for (int x = 10; x < 40; x++)
                        med[y * w + x] = 0;
        for (int x = 20; x < 23; x++)           /* ... with a 3-px valid island */
                med[24 * w + x] = 1234;
        for (int y = 58; y < 74; y++)           /* two holes with a 2-px valid strip between */
                for (int x = 5; x < 41; x++)
                        if (x < 21 || x > 22)
                                med[y * w + x] = 0;
        for (int y = 0; y < h; y++)             /* a hole along the right border */
                for (int x = 60; x < 64; x++)
                        med[y * w + x] = 0;

        CHECK(rsd_speckle_mask(med, w, h, 15, closed) == 0, "close");
        for (int y = 0; y < h; y++)
                for (int x = 0; x < w; x++) {
                        int i = y * w + x;
                        bool in_hole1 = y >= 10 && y < 40 && x >= 10 && x < 40;
                        bool in_box2 = y >= 58 && y < 74 && x >= 5 && x < 41;
                        if (med[i] == 0 && !closed[i])
                                bad++;          /* the closing never drops a hole pixel */
                        else if (in_hole1 && !closed[i])
                                bad++;          /* island removed */
                        else if (!in_hole1 && !in_box2 && x < 60 && closed[i])
                                bad++;          /* the large valid region is untouched */
                        else if (in_box2 && y >= 61 && y < 71 && !closed[i])
                                bad++;          /* the thin strip is removed */
                        if (bad == 1) {
                                fprintf(stderr, "speckle: first bad pixel (%d, %d) median %g closed %d\n", x, y, med[i], closed[i]);
                                bad++;
                        }
                }
        CHECK(bad == 0, "%d bad pixels", bad);

        CHECK(rsd_speckle_mask(med, w, h, 0, closed) == 0, "no closing");
        bad = 0;
        for (int i = 0; i < npx; i++)
                bad += closed[i] != (med[i] == 0);
        CHECK(bad == 0, "diameter 0 is the zero mask (%d differ)", bad);
        free(med);
        free(closed);
}

/* ---- Step 6: cross-bilateral fill ---------------------------------------------------------- */

static void test_fill_edge(void) {
        const int w = 48, h = 32, npx = w * h;
        rsd_consolidate_params p;
        rsd_rng g;
        float *d = xmalloc(npx * sizeof(*d)), *out = xmalloc(npx * sizeof(*out));
        uint8_t *gray = xmalloc(npx), *filled = xmalloc(npx), *hole = xmalloc(npx);
        float worst_side = 0;
        int n_holes = 0;

        rsd_consolidate_params_init(&p);
        rsd_rng_seed(&g, 11);
        for (int y = 0; y < h; y++)
                for (int x = 0; x < w; x++) {
                        int i = y * w + x;
                        bool left = x < 24;
                        gray[i] = left ? 50 : 200;
                        hole[i] = rsd_rng_uniform(&g) < 0.1 || (x >= 17 && x < 23 && y >= 20 && y < 26) ||
                                  (x >= 20 && x < 28 && y >= 6 && y < 12);
                        d[i] = hole[i] ? (i % 7 == 0 ? 10.0f : 0.0f) : left ? 1.0f : 2.0f; /* 10 m is a hole too */
                        n_holes += hole[i];
                }
        CHECK(rsd_cbf_fill(d, gray, w, h, &p, out, filled) == 0, "fill");
        for (int i = 0; i < npx; i++) {
                int x = i % w;
                if (!hole[i]) {
                        CHECK_BREAK(out[i] == d[i] && !filled[i], "measured pixel %d changed: %g -> %g", i, d[i], out[i]);
                        continue;
                }
                CHECK_BREAK(filled[i] && out[i] >= 1.0f && out[i] <= 2.0f, "hole %d: filled %d value %g", i, filled[i], out[i]);
                /* The guide keeps each side's depth. */
                float e = fabsf(out[i] - (x < 24 ? 1.0f : 2.0f));
                worst_side = e > worst_side ? e : worst_side;
        }
        CHECK(worst_side < 0.05f, "guided fill leaks across the edge by %g m", worst_side);
        CHECK(n_holes > 100, "test has holes (%d)", n_holes);

        /* In place, and nothing to fill from. */
        memcpy(out, d, npx * sizeof(*out));
        CHECK(rsd_cbf_fill(out, gray, w, h, &p, out, NULL) == 0, "in place");
        for (int i = 0; i < npx; i++)
                d[i] = 0;
        CHECK(rsd_cbf_fill(d, gray, w, h, &p, out, filled) == 0 && out[0] == 0 && !filled[0], "all holes");

        free(d);
        free(out);
        free(gray);
        free(filled);
        free(hole);
}

static void test_fill_plane(void) {
        const int w = 64, h = 48, npx = w * h;
        rsd_consolidate_params p;
        rsd_rng g;
        float *d = xmalloc(npx * sizeof(*d)), *out = xmalloc(npx * sizeof(*out));
        uint8_t *filled = xmalloc(npx), *gray = xmalloc(npx);
        double sum = 0, worst = 0;
        int n = 0, unfilled = 0;

        rsd_consolidate_params_init(&p);
        rsd_rng_seed(&g, 5);
        for (int pass = 0; pass < 2; pass++) {  /* flat guide, then a textured one */
                sum = worst = 0;
                n = unfilled = 0;
                for (int y = 0; y < h; y++)
                        for (int x = 0; x < w; x++) {
                                int i = y * w + x;
                                bool hole = rsd_rng_uniform(&g) < 0.1 || (x >= 30 && x < 40 && y >= 20 && y < 30);
                                d[i] = hole ? 0.0f : (float)(1.5 + 0.004 * x + 0.002 * y);
                                gray[i] = (uint8_t)(rsd_rng_next(&g) % 40 + 100);
                        }
                CHECK(rsd_cbf_fill(d, pass ? gray : NULL, w, h, &p, out, filled) == 0, "fill");
                for (int y = 0; y < h; y++)
                        for (int x = 0; x < w; x++) {
                                int i = y * w + x;
                                if (d[i] > 0)
                                        continue;
                                if (!filled[i]) {
                                        unfilled++;
                                        continue;
                                }
                                double e = fabs(out[i] - (1.5 + 0.004 * x + 0.002 * y));
                                sum += e;
                                worst = e > worst ? e : worst;
                                n++;
                        }
                CHECK(unfilled == 0, "pass %d: %d holes unfilled", pass, unfilled);
                CHECK(n > 0 && sum / n < 0.003, "pass %d: mean error %.4f m over %d holes", pass, n ? sum / n : 0, n);
                CHECK(worst < 0.02, "pass %d: worst error %.4f m", pass, worst);
        }
        free(d);
        free(out);
        free(filled);
        free(gray);
}

/* ---- Step 7 ------------------------------------------------------------------------------- */

static void test_finish(void) {
        rsd_consolidate_params p;
        float img[9 * 7];

        rsd_consolidate_params_init(&p);
        for (int i = 0; i < 63; i++)
                img[i] = 2.0f;
        img[30] = 50.0f;                /* a spike: removed by the 5×5 median */
        img[0] = 12.0f;
        CHECK(rsd_proxy_finish(img, 9, 7, &p) == 0, "finish");
        CHECK(img[30] == 2.0f && img[0] == 2.0f, "spike %g corner %g", img[30], img[0]);
        p.final_median_ksize = 0;
        img[5] = 12.0f;
        img[6] = -1.0f;
        CHECK(rsd_proxy_finish(img, 9, 7, &p) == 0 && img[5] == 10.0f && img[6] == 0.0f, "clip %g %g", img[5], img[6]);
}

/* ---- Step 8: noise ------------------------------------------------------------------------ */

static void test_noise(void) {
        const int w = 41, h = 30, npx = w * h;        /* not a multiple of 16: the scalar tail */
        rsd_consolidate_params p;
        rsd_noise_stats st;
        rsd_rng g;
        uint16_t *raw = xmalloc(npx * sizeof(*raw));
        float *gt = xmalloc(npx * sizeof(*gt)), *res = xmalloc(npx * sizeof(*res)), *sc = xmalloc(npx * sizeof(*sc));
        uint8_t *drop = xmalloc(npx);
        double sum = 0;
        int n_valid = 0, n_drop = 0;

        rsd_consolidate_params_init(&p);
        rsd_rng_seed(&g, 9);
        for (int i = 0; i < npx; i++) {
                gt[i] = i == 17 ? 0.0f : 2.0f + 0.001f * (i % 50);     /* one GT hole */
                int mm = (int)lround(gt[i] * 1000) + (int)(rsd_rng_next(&g) % 101) - 50;
                raw[i] = rsd_rng_uniform(&g) < 0.1 ? 0 : (uint16_t)mm;
                if (i == 33)
                        raw[i] = 12000;                                 /* beyond 10 m: clipped */
                if (raw[i] && gt[i] > 0) {
                        sum += fmin(raw[i] * 0.001, 10.0) - gt[i];
                        n_valid++;
                }
                n_drop += raw[i] == 0;
        }
        CHECK(rsd_noise_compute(raw, gt, w, h, 0.001, &p, res, drop, sc, &st) == 0, "noise");
        double mean = sum / n_valid;
        CHECK(st.n_valid == n_valid && st.n_dropout == n_drop, "counts %lld/%lld want %d/%d", (long long)st.n_valid,
              (long long)st.n_dropout, n_valid, n_drop);
        CHECK(fabs(st.mean_m - mean) < 1e-7, "mean %g want %g", st.mean_m, mean);
        for (int i = 0; i < npx; i++) {
                CHECK_BREAK(drop[i] == (raw[i] == 0), "dropout %d", i);
                double want = raw[i] && gt[i] > 0 ? fmin(raw[i] * 0.001, 10.0) - gt[i] : mean;
                CHECK_BREAK(fabs(res[i] - want) < 2e-6, "px %d residual %g want %g", i, res[i], want);
                CHECK_BREAK(sc[i] >= 0 && sc[i] <= 1, "px %d scaled %g", i, sc[i]);
                CHECK_BREAK(fabs(rsd_noise_unscale(sc[i], p.noise_scale_m) - res[i]) < 4e-6, "px %d round trip %g -> %g -> %g",
                            i, res[i], sc[i], rsd_noise_unscale(sc[i], p.noise_scale_m));
        }
        CHECK(res[33] == 10.0f - gt[33], "clipped raw: %g", res[33]);
        CHECK(rsd_noise_scale(0, 10) == 0.5f && rsd_noise_scale(25, 10) == 1.0f && rsd_noise_scale(-25, 10) == 0.0f,
              "scale 0/±clamp");
        CHECK(rsd_noise_unscale(0.75f, 10) == 5.0f, "unscale 0.75 -> %g", rsd_noise_unscale(0.75f, 10));
        free(raw);
        free(gt);
        free(res);
        free(sc);
        free(drop);
}

/* ---- The pipeline ------------------------------------------------------------------------- */

typedef struct scene {
        int w, h, n;
        uint16_t *depth;
        uint8_t *color;
        const uint16_t **dp;
        const uint8_t **cp;
        rsd_consolidate_input in;
} scene;

static double plane_m(int x, int y) {
        return 1.2 + 0.01 * x + 0.005 * y;
}

/* A plane at 1.2–2 m with ±3 mm noise, 5% dropout, a small hole, and motion frames. */
static void scene_make(scene *s, int w, int h, int n, const int *moving, int n_moving, uint64_t seed) {
        rsd_rng g;
        size_t npx = (size_t)w * h;

        rsd_rng_seed(&g, seed);
        *s = (scene) { .w = w, .h = h, .n = n };
        s->depth = xmalloc(n * npx * sizeof(*s->depth));
        s->color = xmalloc(n * npx * 3);
        s->dp = xmalloc(n * sizeof(*s->dp));
        s->cp = xmalloc(n * sizeof(*s->cp));
        for (int f = 0; f < n; f++) {
                uint16_t *d = s->depth + f * npx;
                uint8_t *c = s->color + f * npx * 3;
                bool mv = false;
                for (int k = 0; k < n_moving; k++)
                        mv |= moving[k] == f;
                s->dp[f] = d;
                s->cp[f] = c;
                for (int y = 0; y < h; y++)
                        for (int x = 0; x < w; x++) {
                                size_t i = (size_t)y * w + x;
                                bool hole = x >= 20 && x < 26 && y >= 10 && y < 15;
                                double z = plane_m(x, y) * 1000 + (int)(rsd_rng_next(&g) % 7) - 3;
                                d[i] = hole || rsd_rng_uniform(&g) < 0.05 ? 0 : (uint16_t)lround(z);
                                for (int ch = 0; ch < 3; ch++)
                                        c[i * 3 + ch] = (uint8_t)(60 + (x * 3 + y * 2) % 80 + rsd_rng_next(&g) % 3);
                                if (mv && x >= 2 + 4 * f && x < 10 + 4 * f && y >= 2 && y < 10)
                                        memset(c + i * 3, 255, 3);
                        }
        }
        s->in = (rsd_consolidate_input) {
                .width = w, .height = h, .n_frames = n, .depth = s->dp, .color = s->cp, .depth_scale = 0.001,
        };
}

static void scene_free(scene *s) {
        free(s->depth);
        free(s->color);
        free(s->dp);
        free(s->cp);
}

typedef struct watch {
        double last;
        bool monotonic, done;
        int noise_calls, last_frame;
        const char *cancel_at;
        const rsd_consolidate_result *res;
        double worst_res;
} watch;

static int on_progress(double fraction, const char *stage, void *userdata) {
        watch *wt = userdata;
        if (fraction < wt->last || fraction < 0 || fraction > 1 || !stage)
                wt->monotonic = false;
        wt->last = fraction;
        wt->done = strcmp(stage, "done") == 0 && fraction == 1.0;
        return wt->cancel_at && strcmp(stage, wt->cancel_at) == 0;
}

static int on_noise(const rsd_noise_frame *nf, void *userdata) {
        watch *wt = userdata;
        if (nf->frame <= wt->last_frame)
                wt->monotonic = false;
        wt->last_frame = nf->frame;
        wt->noise_calls++;
        if (fabs(nf->stats.mean_m) > wt->worst_res)
                wt->worst_res = fabs(nf->stats.mean_m);
        return 0;
}

static void test_pipeline(void) {
        static const int moving[] = { 3, 4, 9 };
        rsd_consolidate_params p;
        rsd_consolidate_result res = {};
        scene s;
        watch wt = { .monotonic = true, .last_frame = -1 };
        int r;

        rsd_consolidate_params_init(&p);
        scene_make(&s, 48, 40, 24, moving, 3, 1);
        const size_t npx = (size_t)s.w * s.h;

        r = rsd_consolidate(&s.in, &p, &res, on_progress, on_noise, &wt);
        CHECK(r == 0, "consolidate r=%d", r);
        CHECK(res.n_kept == 21 && res.scene == RSD_SCENE_OK && res.complete, "kept %d scene %s complete %d", res.n_kept,
              rsd_scene_verdict_to_string(res.scene), res.complete);
        for (int k = 0; k < 3; k++)
                CHECK(res.frames[moving[k]].verdict == RSD_FRAME_MOTION, "frame %d verdict %s", moving[k],
                      rsd_frame_verdict_to_string(res.frames[moving[k]].verdict));
        CHECK(wt.monotonic && wt.done && wt.noise_calls == 21, "progress monotonic %d done %d noise calls %d", wt.monotonic,
              wt.done, wt.noise_calls);
        CHECK(res.n_measured + res.n_filled + res.n_holes == (int64_t)npx, "classes %lld+%lld+%lld",
              (long long)res.n_measured, (long long)res.n_filled, (long long)res.n_holes);
        CHECK(res.n_holes == 0 && res.n_filled >= 30, "filled %lld holes %lld", (long long)res.n_filled, (long long)res.n_holes);
        CHECK(wt.worst_res < 0.002, "a frame's mean residual is %g m", wt.worst_res);
        double worst = 0, worst_filled = 0, worst_near = 0;
        int bad_class = 0, wx = -1, wy = -1;
        for (int y = 2; y < s.h - 2; y++)       /* the replicated border bends a plane a little */
                for (int x = 2; x < s.w - 2; x++) {
                        size_t i = (size_t)y * s.w + x;
                        double e = fabs(res.proxy_gt[i] - plane_m(x, y));
                        bool hole = x >= 20 && x < 26 && y >= 10 && y < 15;
                        /* A steep plane (10 mm/px): the filter's one-sided means near the
                         * hole's rim are off by about a slope step; measured ones are not. */
                        bool near = x >= 18 && x < 28 && y >= 8 && y < 17;     /* the 5×5 median sees the hole */
                        if (hole)
                                worst_filled = e > worst_filled ? e : worst_filled;
                        else if (near)
                                worst_near = e > worst_near ? e : worst_near;
                        else if (e > worst) {
                                worst = e;
                                wx = x;
                                wy = y;
                        }
                        bad_class += hole != (res.pixel_class[i] == RSD_PIXEL_FILLED);
                        bad_class += res.median_valid[i] != (res.valid_count[i] > 0);
                        bad_class += hole != (res.closed_mask[i] == 1);
                }
        CHECK(worst < 0.003, "measured proxy GT off the plane by %g m at (%d, %d)", worst, wx, wy);
        CHECK(worst_near < 0.01, "measured proxy GT next to the hole off the plane by %g m", worst_near);
        CHECK(worst_filled < 0.03, "filled proxy GT off the plane by %g m", worst_filled);
        CHECK(bad_class == 0, "%d pixels misclassified", bad_class);
        /* The colour median comes from the kept frames: the square is gone. */
        CHECK(res.color_median[(5 * s.w + 16) * 3] < 200, "colour median %d at a square", res.color_median[(5 * s.w + 16) * 3]);
        CHECK(res.gray && res.median && res.proxy_gt, "outputs");
        rsd_consolidate_result_free(&res);
        rsd_consolidate_result_free(&res);      /* twice is fine */
        rsd_consolidate_result_free(NULL);

        /* Cancelling leaves ret untouched. */
        rsd_consolidate_result sentinel;
        memset(&sentinel, 0x5a, sizeof(sentinel));
        res = sentinel;
        wt = (watch) { .monotonic = true, .last_frame = -1, .cancel_at = "hole-fill" };
        r = rsd_consolidate(&s.in, &p, &res, on_progress, NULL, &wt);
        CHECK(r == -ECANCELED && memcmp(&res, &sentinel, sizeof(res)) == 0, "cancel r=%d", r);

        /* Without colour: no motion rejection, a flat guide. */
        s.in.color = NULL;
        memset(&res, 0, sizeof(res));
        r = rsd_consolidate(&s.in, NULL, &res, NULL, NULL, NULL);
        CHECK(r == 0 && res.n_kept == 24 && res.complete && !res.gray && !res.color_median, "no colour r=%d kept %d", r,
              res.n_kept);
        rsd_consolidate_result_free(&res);
        s.in.color = s.cp;

        /* One frame: the median is the frame (the subset study's N = 1). */
        s.in.n_frames = 1;
        r = rsd_consolidate(&s.in, &p, &res, NULL, NULL, NULL);
        CHECK(r == 0 && res.complete && res.n_kept == 1, "one frame r=%d", r);
        if (r == 0) {
                int bad = 0;
                for (size_t i = 0; i < npx; i++)
                        bad += res.median[i] != s.depth[i];
                CHECK(bad == 0, "one frame: %d median pixels differ from the frame", bad);
        }
        rsd_consolidate_result_free(&res);
        s.in.n_frames = s.n;
        scene_free(&s);

        /* A scene with too few kept frames is rejected (a success) and stops early. */
        static const int most[] = { 0, 1, 2, 3, 4, 5, 6 };
        scene_make(&s, 32, 24, 8, most, 7, 2);
        r = rsd_consolidate(&s.in, &p, &res, NULL, NULL, NULL);
        CHECK(r == 0 && res.scene == RSD_SCENE_TOO_FEW_FRAMES && !res.complete && !res.median && res.n_kept == 1,
              "rejected r=%d scene %s complete %d kept %d", r, rsd_scene_verdict_to_string(res.scene), res.complete,
              res.n_kept);
        rsd_consolidate_result_free(&res);
        p.continue_if_rejected = true;
        r = rsd_consolidate(&s.in, &p, &res, NULL, NULL, NULL);
        CHECK(r == 0 && res.scene == RSD_SCENE_TOO_FEW_FRAMES && res.complete && res.median, "continue r=%d", r);
        rsd_consolidate_result_free(&res);
        scene_free(&s);

        /* Bad input and parameters. */
        rsd_consolidate_params_init(&p);
        CHECK(rsd_consolidate_params_check(&p) == 0, "defaults are valid");
        CHECK(p.cbf_sigma_s[0] == 12 && p.cbf_sigma_s[2] == 8 && p.cbf_sigma_r[1] == 0.08 && p.close_diameter == 15 &&
              p.motion_threshold == 102 && p.motion_max_fraction == 0.0002, "defaults");
        p.final_median_ksize = 7;
        CHECK(rsd_consolidate_params_check(&p) == -EINVAL, "ksize 7");
        rsd_consolidate_params_init(&p);
        p.cbf_sigma_r[2] = 0;
        CHECK(rsd_consolidate_params_check(&p) == -EINVAL, "sigma 0");
        rsd_consolidate_input bad = { .width = 4, .height = 4, .n_frames = 0, .depth_scale = 0.001 };
        CHECK(rsd_consolidate(&bad, NULL, &res, NULL, NULL, NULL) == -EINVAL, "no frames");
}

int main(void) {
        test_depth_median();
        test_color_median();
        test_gray_median();
        test_motion();
        test_scene();
        test_speckle();
        test_fill_edge();
        test_fill_plane();
        test_finish();
        test_noise();
        test_pipeline();
        if (n_failed)
                fprintf(stderr, "test_consolidate: %d of %d checks failed\n", n_failed, n_checks);
        else
                printf("test_consolidate: all %d checks passed\n", n_checks);
        return n_failed ? 1 : 0;
}
