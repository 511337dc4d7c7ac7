/* daemon/nn: each layer's fast path against the direct oracle, finite-difference gradient
 * checks of every backward, Adam against a hand computation, the pool, the counters and
 * safetensors files.
 *
 * Tolerances. Fast vs naive: both compute the same sums in a different order in float, so
 * 1e-5 of the tensor's largest value. Finite differences: central, in float with double
 * accumulation of the scalar L = Σ r·y (r fixed random weights). Linear layers (conv, convT,
 * concat) are exact in the step, so h = 0.05 and the error is rounding only (≈1e-6·|L|/h);
 * smooth non-linear ones (BN, tanh, reparameterisation, losses) take h = 1e-2, where the
 * O(h²) truncation and the rounding are both ≈1e-4 of the gradient scale; tolerance 2e-3 of
 * the largest gradient plus 2e-3 relative. Leaky ReLU is checked on inputs at least 0.1 from
 * its kink with h = 1e-2 so the step never crosses it. */
#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "daemon/nn/conv.h"
#include "daemon/nn/layers.h"
#include "daemon/nn/nn.h"
#include "daemon/nn/safetensors.h"
#include "tests/unit/check.h"

/* common/util.h cannot be included next to safetensors.h (see there): a local generator. */
#define RSD_ARRAY_SIZE(a) (sizeof(a) / sizeof((a)[0]))
static uint64_t rng_state;

static double uniform(void) {
        uint64_t z = (rng_state += UINT64_C(0x9e3779b97f4a7c15));
        z = (z ^ (z >> 30)) * UINT64_C(0xbf58476d1ce4e5b9);
        z = (z ^ (z >> 27)) * UINT64_C(0x94d049bb133111eb);
        return ((z ^ (z >> 31)) >> 11) * 0x1.0p-53;
}

static float *randv(size_t n, float scale) {
        float *p = malloc(sizeof(float) * (n ? n : 1));
        for (size_t i = 0; i < n; i++)
                p[i] = (float)(scale * (2 * uniform() - 1));
        return p;
}

static float *zeros(size_t n) {
        return calloc(n ? n : 1, sizeof(float));
}

static double maxabs(const float *a, size_t n) {
        double m = 0;
        for (size_t i = 0; i < n; i++)
                m = fmax(m, fabs(a[i]));
        return m;
}

/* max |a − b| <= rtol · max|b| (+ a floor for all-zero tensors). */
static void check_close(const char *what, const float *a, const float *b, size_t n, double rtol) {
        double scale = fmax(maxabs(b, n), 1e-6), worst = 0;
        size_t at = 0;
        for (size_t i = 0; i < n; i++) {
                double d = fabs((double)a[i] - b[i]);
                if (d > worst) {
                        worst = d;
                        at = i;
                }
        }
        if (worst > rtol * scale) {
                fprintf(stderr, "%s: max |diff| %.3g at %zu (%.9g vs %.9g), scale %.3g, tolerance %.3g\n", what, worst, at,
                        a[at], b[at], scale, rtol * scale);
                check_failed_count++;
        }
}

/* ---- finite differences ---- */

typedef double (*loss_fn)(void *ctx);

static void fd_check(const char *what, float *param, size_t n, const float *grad, loss_fn L, void *ctx, float h,
                     double tol) {
        double gscale = fmax(maxabs(grad, n), 1e-8);
        size_t step = n > 40 ? n / 40 : 1;
        int bad = 0;
        for (size_t i = 0; i < n; i += step) {
                float keep = param[i];
                param[i] = keep + h;
                double lp = L(ctx);
                param[i] = keep - h;
                double lm = L(ctx);
                param[i] = keep;
                double fd = (lp - lm) / (2.0 * h);
                if (fabs(fd - grad[i]) > tol * gscale + tol * fabs(fd)) {
                        if (bad++ < 3)
                                fprintf(stderr, "%s[%zu]: finite difference %.6g, backward %.6g (scale %.3g)\n", what, i,
                                        fd, grad[i], gscale);
                }
        }
        if (bad)
                check_failed_count++;
}

static double dot(const float *r, const float *y, size_t n) {
        double s = 0;
        for (size_t i = 0; i < n; i++)
                s += (double)r[i] * y[i];
        return s;
}

/* ---- convolution ---- */

typedef struct conv_case {
        rsd_conv_shape s;
        bool transposed;
        float *x, *w, *b, *y, *r;
        rsd_conv_scratch ws;
} conv_case;

static size_t in_n(const conv_case *c) {
        return c->transposed ? (size_t)c->s.n * c->s.cin * c->s.ho * c->s.wo : (size_t)c->s.n * c->s.cin * c->s.h * c->s.w;
}

static size_t out_n(const conv_case *c) {
        return c->transposed ? (size_t)c->s.n * c->s.cout * c->s.h * c->s.w : (size_t)c->s.n * c->s.cout * c->s.ho * c->s.wo;
}

static double conv_loss(void *ctx) {
        conv_case *c = ctx;
        if (c->transposed)
                rsd_convT_forward(&c->s, c->x, c->w, c->b, c->y, &c->ws);
        else
                rsd_conv2d_forward(&c->s, c->x, c->w, c->b, c->y, &c->ws);
        return dot(c->r, c->y, out_n(c));
}

static void conv_test(bool transposed, int n, int cin, int cout, int hw, int k, int stride, int pad, bool bias) {
        conv_case c = { .transposed = transposed };
        int r = transposed ? rsd_conv_shape_convT(&c.s, n, cin, cout, hw, hw, k, stride, pad)
                           : rsd_conv_shape_conv(&c.s, n, cin, cout, hw, hw, k, stride, pad);
        CHECK_INT(r, 0);
        char what[128];
        snprintf(what, sizeof(what), "%s n%d %d→%d %dpx k%d s%d p%d%s", transposed ? "convT" : "conv", n, cin, cout, hw,
                 k, stride, pad, bias ? " bias" : "");
        size_t nw = (size_t)cin * cout * k * k, nx = in_n(&c), ny = out_n(&c);
        rsd_conv_scratch_need(&c.s, &c.ws.col_cap, &c.ws.tmp_cap);
        c.ws.col = zeros(c.ws.col_cap);
        c.ws.tmp = zeros(c.ws.tmp_cap);
        c.x = randv(nx, 1);
        c.w = randv(nw, 0.5f);
        c.b = bias ? randv(cout, 1) : NULL;
        c.y = zeros(ny);
        c.r = randv(ny, 1);
        float *yn = zeros(ny), *dx = zeros(nx), *dw = zeros(nw), *db = zeros(cout);
        float *dxn = zeros(nx), *dwn = zeros(nw), *dbn = zeros(cout);

        conv_loss(&c);
        if (transposed) {
                rsd_convT_forward_naive(&c.s, c.x, c.w, c.b, yn);
                rsd_convT_backward(&c.s, c.x, c.w, c.r, dx, dw, bias ? db : NULL, &c.ws);
                rsd_convT_backward_naive(&c.s, c.x, c.w, c.r, dxn, dwn, bias ? dbn : NULL);
        } else {
                rsd_conv2d_forward_naive(&c.s, c.x, c.w, c.b, yn);
                rsd_conv2d_backward(&c.s, c.x, c.w, c.r, dx, dw, bias ? db : NULL, &c.ws);
                rsd_conv2d_backward_naive(&c.s, c.x, c.w, c.r, dxn, dwn, bias ? dbn : NULL);
        }
        char sub[160];
        snprintf(sub, sizeof(sub), "%s forward", what);
        check_close(sub, c.y, yn, ny, 1e-5);
        snprintf(sub, sizeof(sub), "%s dx", what);
        check_close(sub, dx, dxn, nx, 1e-5);
        snprintf(sub, sizeof(sub), "%s dw", what);
        check_close(sub, dw, dwn, nw, 1e-5);
        if (bias) {
                snprintf(sub, sizeof(sub), "%s db", what);
                check_close(sub, db, dbn, cout, 1e-5);
        }
        /* Accumulation: a second backward adds the same again. */
        if (transposed)
                rsd_convT_backward(&c.s, c.x, c.w, c.r, dx, dw, NULL, &c.ws);
        else
                rsd_conv2d_backward(&c.s, c.x, c.w, c.r, dx, dw, NULL, &c.ws);
        for (size_t i = 0; i < nw; i++)
                dwn[i] *= 2;
        snprintf(sub, sizeof(sub), "%s dw accumulates", what);
        check_close(sub, dw, dwn, nw, 1e-5);
        for (size_t i = 0; i < nw; i++)
                dwn[i] /= 2;
        /* Finite differences of the fast path against the oracle's gradients. */
        snprintf(sub, sizeof(sub), "%s FD x", what);
        fd_check(sub, c.x, nx, dxn, conv_loss, &c, 0.05f, 2e-3);
        snprintf(sub, sizeof(sub), "%s FD w", what);
        fd_check(sub, c.w, nw, dwn, conv_loss, &c, 0.05f, 2e-3);
        if (bias) {
                snprintf(sub, sizeof(sub), "%s FD b", what);
                fd_check(sub, c.b, cout, dbn, conv_loss, &c, 0.05f, 2e-3);
        }
        free(c.ws.col), free(c.ws.tmp), free(c.x), free(c.w), free(c.b), free(c.y), free(c.r);
        free(yn), free(dx), free(dw), free(db), free(dxn), free(dwn), free(dbn);
}

static void test_conv(void) {
        /* The model's geometries (k even, pad k/2 − 1, stride 2; b×b stride 1 pad 0), odd ones,
         * and batches that make the fast path tile: 32 px → 16×16 = 256 columns a sample, so
         * tiles of 4 and a partial tile of 2 out of 6. */
        int cases[][8] = {
                { 3, 3, 5, 8, 4, 2, 1, 0 }, { 2, 2, 4, 16, 8, 2, 3, 1 }, { 2, 3, 2, 7, 3, 1, 1, 1 },
                { 4, 2, 3, 8, 2, 2, 0, 0 }, { 5, 6, 4, 4, 4, 1, 0, 1 },  { 6, 2, 3, 32, 4, 2, 1, 0 },
                { 3, 2, 3, 9, 3, 3, 2, 1 },  { 2, 2, 3, 9, 3, 2, 1, 1 },  { 2, 3, 2, 11, 6, 2, 2, 0 },
        };
        for (size_t i = 0; i < RSD_ARRAY_SIZE(cases); i++) {
                int *c = cases[i];
                conv_test(false, c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]);
        }
        /* convT: the small side's size; 4 → 8 (k4 s2 p1), 1 → b (zup), 8 → 16 (k8 s2 p3). */
        int tcases[][8] = {
                { 3, 3, 5, 4, 4, 2, 1, 0 }, { 4, 5, 3, 1, 4, 1, 0, 0 }, { 2, 3, 2, 8, 8, 2, 3, 1 },
                { 2, 3, 2, 5, 3, 1, 1, 1 }, { 6, 2, 3, 16, 4, 2, 1, 1 }, { 3, 2, 2, 4, 3, 3, 1, 0 },
                { 2, 2, 3, 5, 3, 2, 1, 1 }, { 2, 3, 2, 4, 5, 2, 2, 0 },
        };
        for (size_t i = 0; i < RSD_ARRAY_SIZE(tcases); i++) {
                int *c = tcases[i];
                conv_test(true, c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]);
        }
        rsd_conv_shape s;
        CHECK_INT(rsd_conv_shape_conv(&s, 1, 1, 1, 2, 2, 8, 2, 0), -EINVAL);
}

/* The forward functions' epilogue (scale, shift, leaky ReLU or tanh, as they write), the
 * transposed convolution's bands of output channels (a column matrix too wide for one: 64
 * channels × 8² taps × 2500 columns, 3 channels a band, the last one short; and tiles of 4
 * samples, 8 channels a band) and the convolution's bands of output rows, against the
 * oracle. */
static void ep_ref(const rsd_conv_epilogue *ep, int n, int c, size_t hw, float *y) {
        for (int i = 0; i < n; i++)
                for (int ch = 0; ch < c; ch++)
                        for (size_t p = 0; p < hw; p++) {
                                float *d = &y[((size_t)i * c + ch) * hw + p];
                                double v = (double)(ep->scale ? ep->scale[ch] : 1) * *d + (ep->shift ? ep->shift[ch] : 0);
                                *d = (float)(ep->act == RSD_CONV_ACT_LRELU ? (v > 0 ? v : ep->leak * v)
                                             : ep->act == RSD_CONV_ACT_TANH ? tanh(v) : v);
                        }
}

static void ep_test(bool transposed, int n, int cin, int cout, int hw, int k, int stride, int pad, int act) {
        rsd_conv_shape s;
        int r = transposed ? rsd_conv_shape_convT(&s, n, cin, cout, hw, hw, k, stride, pad)
                           : rsd_conv_shape_conv(&s, n, cin, cout, hw, hw, k, stride, pad);
        CHECK_INT(r, 0);
        size_t big = (size_t)s.h * s.w, small = (size_t)s.ho * s.wo;
        size_t nx = (size_t)n * cin * (transposed ? small : big), ny = (size_t)n * cout * (transposed ? big : small);
        rsd_conv_scratch ws;
        rsd_conv_scratch_need(&s, &ws.col_cap, &ws.tmp_cap);
        ws.col = zeros(ws.col_cap);
        ws.tmp = zeros(ws.tmp_cap);
        float *x = randv(nx, 1), *w = randv((size_t)cin * cout * k * k, 0.5f), *b = randv(cout, 1);
        float *sc = randv(cout, 1), *sh = randv(cout, 1), *y = zeros(ny), *yn = zeros(ny);
        rsd_conv_epilogue ep = { sc, sh, act, 0.2f };
        if (transposed) {
                rsd_convT_forward_ep(&s, x, w, b, y, &ws, &ep);
                rsd_convT_forward_naive(&s, x, w, b, yn);
        } else {
                rsd_conv2d_forward_ep(&s, x, w, b, y, &ws, &ep);
                rsd_conv2d_forward_naive(&s, x, w, b, yn);
        }
        ep_ref(&ep, n, cout, transposed ? big : small, yn);
        char what[128];
        snprintf(what, sizeof(what), "%s n%d %d→%d %dpx k%d s%d p%d act %d epilogue", transposed ? "convT" : "conv", n,
                 cin, cout, hw, k, stride, pad, act);
        check_close(what, y, yn, ny, 1e-5);
        /* without the epilogue as well (the bands alone) */
        if (transposed) {
                rsd_convT_forward(&s, x, w, b, y, &ws);
                rsd_convT_forward_naive(&s, x, w, b, yn);
                snprintf(what, sizeof(what), "convT n%d %d→%d %dpx k%d bands", n, cin, cout, hw, k);
                check_close(what, y, yn, ny, 1e-5);
        }
        free(ws.col), free(ws.tmp), free(x), free(w), free(b), free(sc), free(sh), free(y), free(yn);
}

static void test_epilogue(void) {
        ep_test(true, 2, 2, 64, 50, 8, 2, 3, RSD_CONV_ACT_LRELU);
        ep_test(true, 6, 3, 40, 16, 8, 2, 3, RSD_CONV_ACT_TANH);
        ep_test(true, 3, 3, 5, 16, 4, 2, 1, RSD_CONV_ACT_NONE);         /* one band */
        ep_test(true, 2, 3, 2, 5, 3, 1, 1, RSD_CONV_ACT_LRELU);         /* stride 1: col2im, then a pass */
        ep_test(false, 2, 16, 4, 120, 8, 2, 3, RSD_CONV_ACT_LRELU);     /* bands of 8 of 60 rows */
        ep_test(false, 6, 2, 3, 32, 4, 2, 1, RSD_CONV_ACT_LRELU);       /* tiles: in the scatter */
        ep_test(false, 1, 2, 3, 32, 4, 2, 1, RSD_CONV_ACT_TANH);        /* one sample: a pass */
        ep_test(false, 2, 3, 4, 8, 2, 2, 0, RSD_CONV_ACT_NONE);
}

/* ---- batch norm ---- */

typedef struct bn_case {
        int n, c;
        size_t hw;
        float *x, *g, *b, *y, *r, *mean, *inv, *rm, *rv;
        bool fused;
} bn_case;

static double bn_loss(void *ctx) {
        bn_case *t = ctx;
        if (t->fused)
                rsd_bn_lrelu_forward_train(t->n, t->c, t->hw, t->x, t->g, t->b, 1e-5f, 0.1f, 0.2f, NULL, NULL, t->mean,
                                           t->inv, t->y);
        else
                rsd_bn_forward_train(t->n, t->c, t->hw, t->x, t->g, t->b, 1e-5f, 0.1f, NULL, NULL, t->mean, t->inv, t->y);
        return dot(t->r, t->y, (size_t)t->n * t->c * t->hw);
}

static void test_bn(void) {
        bn_case t = { .n = 3, .c = 4, .hw = 5 };
        size_t N = (size_t)t.n * t.c * t.hw;
        t.x = randv(N, 2);
        t.g = randv(t.c, 1);
        t.b = randv(t.c, 1);
        t.y = zeros(N);
        t.r = randv(N, 1);
        t.mean = zeros(t.c);
        t.inv = zeros(t.c);
        t.rm = randv(t.c, 1);
        t.rv = randv(t.c, 1);
        for (int c = 0; c < t.c; c++)
                t.rv[c] += 2;
        float rm0[4], rv0[4];
        memcpy(rm0, t.rm, sizeof(rm0));
        memcpy(rv0, t.rv, sizeof(rv0));
        rsd_bn_forward_train(t.n, t.c, t.hw, t.x, t.g, t.b, 1e-5f, 0.1f, t.rm, t.rv, t.mean, t.inv, t.y);
        /* The oracle in double: biased variance normalises, unbiased goes to running_var. */
        for (int c = 0; c < t.c; c++) {
                double s = 0, ss = 0, cnt = (double)t.n * t.hw;
                for (int i = 0; i < t.n; i++)
                        for (size_t p = 0; p < t.hw; p++)
                                s += t.x[(i * t.c + c) * t.hw + p];
                double m = s / cnt;
                for (int i = 0; i < t.n; i++)
                        for (size_t p = 0; p < t.hw; p++) {
                                double d = t.x[(i * t.c + c) * t.hw + p] - m;
                                ss += d * d;
                        }
                double var = ss / cnt, inv = 1 / sqrt(var + 1e-5);
                for (int i = 0; i < t.n; i++)
                        for (size_t p = 0; p < t.hw; p++) {
                                size_t k = (i * t.c + c) * t.hw + p;
                                double want = t.g[c] * (t.x[k] - m) * inv + t.b[c];
                                CHECK(fabs(t.y[k] - want) < 1e-5 * (1 + fabs(want)));
                        }
                CHECK(fabs(t.rm[c] - (0.9 * rm0[c] + 0.1 * m)) < 1e-6);
                CHECK(fabs(t.rv[c] - (0.9 * rv0[c] + 0.1 * ss / (cnt - 1))) < 1e-5);
        }
        /* Inference on the running statistics. */
        rsd_bn_forward_infer(t.n, t.c, t.hw, t.x, t.g, t.b, t.rm, t.rv, 1e-5f, t.y);
        for (size_t k = 0; k < N; k++) {
                int c = (int)(k / t.hw) % t.c;
                double want = t.g[c] * (t.x[k] - t.rm[c]) / sqrt(t.rv[c] + 1e-5) + t.b[c];
                CHECK(fabs(t.y[k] - want) < 1e-5 * (1 + fabs(want)));
        }
        /* Training-mode backward by finite differences, in x, γ and β. */
        float *dx = zeros(N), *dg = zeros(t.c), *db = zeros(t.c);
        bn_loss(&t);
        rsd_bn_backward(t.n, t.c, t.hw, t.x, t.mean, t.inv, t.g, t.r, dx, dg, db);
        fd_check("bn FD x", t.x, N, dx, bn_loss, &t, 1e-2f, 2e-3);
        fd_check("bn FD gamma", t.g, t.c, dg, bn_loss, &t, 1e-2f, 2e-3);
        fd_check("bn FD beta", t.b, t.c, db, bn_loss, &t, 1e-2f, 2e-3);
        /* dx may alias dy. */
        float *inplace = zeros(N), *dg2 = zeros(t.c), *db2 = zeros(t.c);
        memcpy(inplace, t.r, sizeof(float) * N);
        rsd_bn_backward(t.n, t.c, t.hw, t.x, t.mean, t.inv, t.g, inplace, inplace, dg2, db2);
        check_close("bn backward in place", inplace, dx, N, 1e-6);

        /* Fused BN + leaky ReLU == BN then leaky ReLU, forward and backward. */
        float *ybn = zeros(N), *ya = zeros(N), *yf = zeros(N), *dyb = zeros(N), *dxc = zeros(N);
        float *dgc = zeros(t.c), *dbc = zeros(t.c), *dgf = zeros(t.c), *dbf = zeros(t.c), *dyf = zeros(N);
        rsd_bn_forward_train(t.n, t.c, t.hw, t.x, t.g, t.b, 1e-5f, 0.1f, NULL, NULL, t.mean, t.inv, ybn);
        rsd_lrelu_forward(N, ybn, ya, 0.2f);
        rsd_bn_lrelu_forward_train(t.n, t.c, t.hw, t.x, t.g, t.b, 1e-5f, 0.1f, 0.2f, NULL, NULL, t.mean, t.inv, yf);
        check_close("bn+lrelu fused forward", yf, ya, N, 1e-6);
        rsd_lrelu_backward(N, ybn, t.r, dyb, 0.2f);
        rsd_bn_backward(t.n, t.c, t.hw, t.x, t.mean, t.inv, t.g, dyb, dxc, dgc, dbc);
        memcpy(dyf, t.r, sizeof(float) * N);
        rsd_bn_lrelu_backward(t.n, t.c, t.hw, t.x, t.mean, t.inv, t.g, t.b, 0.2f, dyf, dgf, dbf);
        check_close("bn+lrelu fused dx", dyf, dxc, N, 1e-5);
        check_close("bn+lrelu fused dgamma", dgf, dgc, t.c, 1e-5);
        check_close("bn+lrelu fused dbeta", dbf, dbc, t.c, 1e-5);
        free(t.x), free(t.g), free(t.b), free(t.y), free(t.r), free(t.mean), free(t.inv), free(t.rm), free(t.rv);
        free(dx), free(dg), free(db), free(inplace), free(dg2), free(db2), free(ybn), free(ya), free(yf), free(dyb);
        free(dxc), free(dgc), free(dbc), free(dgf), free(dbf), free(dyf);
}

/* ---- elementwise layers, concat, reparameterisation, losses ---- */

typedef struct ew_case {
        int kind;
        size_t n;
        float *x, *x2, *x3, *y, *r;
} ew_case;

enum { EW_LRELU, EW_TANH, EW_REPARAM, EW_MSE, EW_KL, EW_CONCAT };

static double ew_loss(void *ctx) {
        ew_case *e = ctx;
        switch (e->kind) {
        case EW_LRELU:
                rsd_lrelu_forward(e->n, e->x, e->y, 0.2f);
                return dot(e->r, e->y, e->n);
        case EW_TANH:
                rsd_tanh_forward(e->n, e->x, e->y);
                return dot(e->r, e->y, e->n);
        case EW_REPARAM:
                rsd_reparam_forward(e->n, e->x, e->x2, e->x3, e->y);
                return dot(e->r, e->y, e->n);
        case EW_MSE:
                return 3.0 * rsd_mse_forward(e->n, e->x, e->x2);
        case EW_KL:
                return 3.0 * rsd_kl_forward(2, (int)e->n / 2, e->x, e->x2);
        case EW_CONCAT:
                /* a: 2×2×3, b: 2×1×3 → y 2×3×3 */
                rsd_concat_forward(2, 2, 1, 3, e->x, e->x2, e->y);
                return dot(e->r, e->y, 18);
        }
        return 0;
}

static void test_elementwise(void) {
        const size_t n = 24;
        ew_case e = { .n = n, .x = randv(n, 2), .x2 = randv(n, 1), .x3 = randv(n, 1.5f), .y = zeros(n),
                      .r = randv(n, 1) };
        float *d1 = zeros(n), *d2 = zeros(n);

        e.kind = EW_LRELU;
        for (size_t i = 0; i < n; i++)
                e.x[i] = (i % 2 ? -1 : 1) * (0.1f + fabsf(e.x[i]));     /* away from the kink */
        rsd_lrelu_backward(n, e.x, e.r, d1, 0.2f);
        fd_check("lrelu FD", e.x, n, d1, ew_loss, &e, 1e-2f, 2e-3);
        ew_loss(&e);
        for (size_t i = 0; i < n; i++)
                CHECK(e.y[i] == (e.x[i] > 0 ? e.x[i] : 0.2f * e.x[i]));
        /* from the output: same sign, same gradient */
        rsd_lrelu_backward(n, e.y, e.r, d2, 0.2f);
        check_close("lrelu backward from output", d2, d1, n, 0);

        e.kind = EW_TANH;
        ew_loss(&e);
        rsd_tanh_backward(n, e.y, e.r, d1);
        fd_check("tanh FD", e.x, n, d1, ew_loss, &e, 1e-2f, 2e-3);

        e.kind = EW_REPARAM;
        memset(d1, 0, sizeof(float) * n);
        memset(d2, 0, sizeof(float) * n);
        ew_loss(&e);
        for (size_t i = 0; i < n; i++)
                CHECK(fabs(e.y[i] - (e.x[i] + exp(0.5 * e.x2[i]) * e.x3[i])) < 1e-5);
        rsd_reparam_backward(n, e.x2, e.x3, e.r, d1, d2);
        fd_check("reparam FD mu", e.x, n, d1, ew_loss, &e, 1e-2f, 2e-3);
        fd_check("reparam FD logvar", e.x2, n, d2, ew_loss, &e, 1e-2f, 2e-3);

        e.kind = EW_MSE;
        memset(d1, 0, sizeof(float) * n);
        double mse = rsd_mse_forward(n, e.x, e.x2), want = 0;
        for (size_t i = 0; i < n; i++)
                want += ((double)e.x[i] - e.x2[i]) * ((double)e.x[i] - e.x2[i]) / n;
        CHECK(fabs(mse - want) < 1e-12);
        rsd_mse_backward(n, e.x, e.x2, 3.0f, d1);
        fd_check("mse FD", e.x, n, d1, ew_loss, &e, 1e-2f, 2e-3);

        e.kind = EW_KL;
        memset(d1, 0, sizeof(float) * n);
        memset(d2, 0, sizeof(float) * n);
        want = 0;
        for (size_t i = 0; i < n; i++)
                want += -0.5 * (1 + e.x2[i] - (double)e.x[i] * e.x[i] - exp(e.x2[i])) / 2;
        double kl = rsd_kl_forward(2, (int)n / 2, e.x, e.x2);
        if (!(fabs(kl - want) < 1e-7 * fabs(want)))
                fprintf(stderr, "kl %.17g want %.17g\n", kl, want);
        CHECK(fabs(kl - want) < 1e-7 * fabs(want));
        rsd_kl_backward(2, (int)n / 2, e.x, e.x2, 3.0f, d1, d2);
        fd_check("kl FD mu", e.x, n, d1, ew_loss, &e, 1e-2f, 2e-3);
        fd_check("kl FD logvar", e.x2, n, d2, ew_loss, &e, 1e-2f, 2e-3);

        e.kind = EW_CONCAT;
        memset(d1, 0, sizeof(float) * n);
        memset(d2, 0, sizeof(float) * n);
        ew_loss(&e);
        CHECK(e.y[0] == e.x[0] && e.y[5] == e.x[5] && e.y[6] == e.x2[0] && e.y[9] == e.x[6] && e.y[17] == e.x2[5]);
        rsd_concat_backward(2, 2, 1, 3, e.r, d1, d2);
        fd_check("concat FD a", e.x, 12, d1, ew_loss, &e, 0.05f, 2e-3);
        fd_check("concat FD b", e.x2, 6, d2, ew_loss, &e, 0.05f, 2e-3);
        free(e.x), free(e.x2), free(e.x3), free(e.y), free(e.r), free(d1), free(d2);
}

/* ---- the calibrated variant's likelihood layers ---- */

typedef struct lik_case {
        int kind;
        size_t n;
        float *mu, *t, *r, *label, *logit, *lv;
        double *kl_dim;
        float ls0, fb;
} lik_case;

enum { LIK_GAUSS, LIK_BCE, LIK_KL_FB };

static double lik_loss(void *ctx) {
        lik_case *c = ctx;
        switch (c->kind) {
        case LIK_GAUSS:
                return 3.0 * rsd_gauss_nll_forward(c->n, c->mu, c->t, c->r, c->label, c->ls0, NULL);
        case LIK_BCE:
                return 3.0 * rsd_bce_logits_forward(c->n, c->logit, c->label);
        case LIK_KL_FB: {       /* Σ_j max(KL_j, fb), n = 4 samples × 6 dims */
                double kd[6], s = 0;
                rsd_kl_per_dim(4, 6, c->mu, c->lv, kd);
                for (int j = 0; j < 6; j++)
                        s += kd[j] > c->fb ? kd[j] : c->fb;
                return 3.0 * s;
        }
        }
        return 0;
}

static void test_likelihoods(void) {
        const size_t n = 24;
        lik_case c = { .n = n, .mu = randv(n, 0.5f), .t = randv(n, 2), .r = randv(n, 0.5f), .label = randv(n, 1),
                       .logit = randv(n, 3), .lv = randv(n, 1), .ls0 = -1.0f };
        float *d1 = zeros(n), *d2 = zeros(n);
        c.t[0] = 11.0f;         /* outside the clamp: no gradient, σ as at 10 */
        c.t[1] = -12.0f;
        c.label[0] = c.label[1] = -0.5f;        /* valid, so the clamp is seen */

        /* Gaussian NLL by hand, valid pixels only */
        c.kind = LIK_GAUSS;
        size_t nv = 0, want_nv = 0;
        double want = 0;
        for (size_t i = 0; i < n; i++) {
                if (c.label[i] > 0)
                        continue;
                double t = c.t[i] > 10 ? 10 : c.t[i] < -10 ? -10 : c.t[i], ls = -1.0 + t;
                double z = ((double)c.r[i] - c.mu[i]) / exp(ls);
                want += 0.5 * z * z + ls + 0.5 * log(2 * M_PI);
                want_nv++;
        }
        double got = rsd_gauss_nll_forward(n, c.mu, c.t, c.r, c.label, c.ls0, &nv);
        if (!(fabs(got - want) < 1e-9 * fabs(want)))
                fprintf(stderr, "gauss nll %.17g want %.17g\n", got, want);
        CHECK(nv == want_nv && nv > 4 && nv < n - 4);
        CHECK(fabs(got - want) < 1e-9 * fabs(want));
        rsd_gauss_nll_backward(n, c.mu, c.t, c.r, c.label, c.ls0, 3.0f, d1, d2);
        CHECK(d2[0] == 0 && d2[1] == 0);
        for (size_t i = 0; i < n; i++)
                if (c.label[i] > 0)
                        CHECK(d1[i] == 0 && d2[i] == 0);
        c.t[0] = 1.5f;  /* the FD check stays inside the clamp but for index 1 (FD of 0 there) */
        memset(d1, 0, sizeof(float) * n);
        memset(d2, 0, sizeof(float) * n);
        rsd_gauss_nll_backward(n, c.mu, c.t, c.r, c.label, c.ls0, 3.0f, d1, d2);
        fd_check("gauss nll FD mu", c.mu, n, d1, lik_loss, &c, 1e-3f, 2e-3);
        fd_check("gauss nll FD t", c.t, n, d2, lik_loss, &c, 1e-3f, 2e-3);

        /* BCE with logits: softplus(ℓ) − yℓ, stable for large |ℓ| */
        c.kind = LIK_BCE;
        c.logit[2] = 80.0f;
        c.logit[3] = -80.0f;
        want = 0;
        for (size_t i = 0; i < n; i++)
                want += log1p(exp(-fabs(c.logit[i]))) + fmax(c.logit[i], 0) - (c.label[i] > 0 ? c.logit[i] : 0);
        got = rsd_bce_logits_forward(n, c.logit, c.label);
        CHECK(isfinite(got) && fabs(got - want) < 1e-9 * fabs(want));
        memset(d1, 0, sizeof(float) * n);
        rsd_bce_logits_backward(n, c.logit, c.label, 3.0f, d1);
        fd_check("bce FD", c.logit, n, d1, lik_loss, &c, 1e-3f, 2e-3);

        /* per-dimension KL sums to rsd_kl_forward; free bits cut the gradient of small dims */
        c.kind = LIK_KL_FB;
        double kd[6];
        double tot = rsd_kl_per_dim(4, 6, c.mu, c.lv, kd);
        CHECK(fabs(tot - rsd_kl_forward(4, 6, c.mu, c.lv)) < 1e-9 * fabs(tot));
        double sorted[6];
        memcpy(sorted, kd, sizeof(kd));
        for (int i = 0; i < 6; i++)
                for (int j = i + 1; j < 6; j++)
                        if (sorted[j] < sorted[i]) {
                                double x = sorted[i];
                                sorted[i] = sorted[j];
                                sorted[j] = x;
                        }
        c.fb = (float)(0.5 * (sorted[2] + sorted[3]));  /* 3 dims below, 3 above */
        memset(d1, 0, sizeof(float) * n);
        memset(d2, 0, sizeof(float) * n);
        rsd_kl_free_bits_backward(4, 6, c.mu, c.lv, kd, c.fb, 3.0f, d1, d2);
        int zero_dims = 0;
        for (int j = 0; j < 6; j++) {
                bool z = true;
                for (int i = 0; i < 4; i++)
                        z = z && d1[i * 6 + j] == 0 && d2[i * 6 + j] == 0;
                zero_dims += z;
                CHECK(z == (kd[j] < c.fb));
        }
        CHECK(zero_dims == 3);
        fd_check("kl free bits FD mu", c.mu, n, d1, lik_loss, &c, 1e-4f, 2e-3);
        fd_check("kl free bits FD logvar", c.lv, n, d2, lik_loss, &c, 1e-4f, 2e-3);
        free(c.mu), free(c.t), free(c.r), free(c.label), free(c.logit), free(c.lv), free(d1), free(d2);
}

static void test_adam(void) {
        /* (Checked to float rounding of 1 − β: 1 − 0.999f is 0.99998713e-3.)
         * By hand, lr 0.1, β 0.9/0.999, eps 1e-8, from m = v = 0:
         * t=1, g=0.5:   m=0.05, v=2.5e-4, m̂=0.5, v̂=0.25, p = 1 − 0.1·0.5/0.5 = 0.9
         * t=2, g=−0.25: m=0.02, v=3.1225e-4, m̂=0.02/0.19=0.1052632, v̂=3.1225e-4/0.001999=0.1562031,
         *               p = 0.9 − 0.1·0.1052632/0.3952254 = 0.8733663 */
        float p = 1, m = 0, v = 0, g = 0.5f;
        rsd_adam_step(1, &p, &g, &m, &v, 0.1f, 0.9f, 0.999f, 1e-8f, 1);
        if (!(fabsf(m - 0.05f) < 1e-7f && fabsf(v - 2.5e-4f) < 1e-8f))
                fprintf(stderr, "adam m %.9g v %.9g p %.9g\n", m, v, p);
        CHECK(fabsf(m - 0.05f) < 1e-7f && fabsf(v - 2.5e-4f) < 1e-8f);
        CHECK(fabsf(p - 0.9f) < 1e-6f);
        g = -0.25f;
        rsd_adam_step(1, &p, &g, &m, &v, 0.1f, 0.9f, 0.999f, 1e-8f, 2);
        CHECK(fabsf(m - 0.02f) < 1e-7f && fabsf(v - 3.1225e-4f) < 1e-8f);
        CHECK(fabsf(p - 0.8733663f) < 2e-6f);
        /* Many elements go through the pool in chunks; each equals the scalar result. */
        size_t n = 200000;
        float *P = zeros(n), *G = zeros(n), *M = zeros(n), *V = zeros(n);
        for (size_t i = 0; i < n; i++) {
                P[i] = 1;
                G[i] = 0.5f;
        }
        rsd_adam_step(n, P, G, M, V, 0.1f, 0.9f, 0.999f, 1e-8f, 1);
        bool same = true;
        for (size_t i = 0; i < n; i++)
                same = same && fabsf(P[i] - 0.9f) < 1e-6f;
        CHECK(same);
        free(P), free(G), free(M), free(V);
}

static void mark(void *ctx, int i) {
        ((int *)ctx)[i]++;
}

static void test_pool_and_counters(void) {
        CHECK_INT(rsd_nn_set_threads(2), 0);
        CHECK_INT(rsd_nn_threads(), 2);
        int hits[1000] = { 0 };
        rsd_nn_parallel_for(1000, mark, hits);
        rsd_nn_parallel_for(1000, mark, hits);
        bool ok = true;
        for (int i = 0; i < 1000; i++)
                ok = ok && hits[i] == 2;
        CHECK(ok);
        float a[64 * 64], b[64 * 64], c[64 * 64];
        for (int i = 0; i < 64 * 64; i++)
                a[i] = b[i] = 1;
        rsd_nn_counters_reset();
        rsd_nn_counters_enable(true);
        rsd_nn_gemm(false, false, 64, 64, 32, 1, a, 32, b, 64, 0, c, 64);
        rsd_nn_gemm(false, true, 64, 64, 32, 1, a, 32, b, 32, 0, c, 64);
        rsd_nn_counters_enable(false);
        rsd_nn_gemm(false, false, 64, 64, 32, 1, a, 32, b, 64, 0, c, 64);
        rsd_nn_counters cnt;
        rsd_nn_counters_get(&cnt);
        CHECK_INT(cnt.gemm_calls, 2);
        CHECK(cnt.gemm_flops == 2 * 2.0 * 64 * 64 * 32);
        CHECK(cnt.gemm_seconds > 0);
        CHECK(c[0] == 32);
        rsd_nn_counters_reset();
        rsd_nn_counters_get(&cnt);
        CHECK(cnt.gemm_calls == 0 && cnt.gemm_flops == 0);
}

/* ---- safetensors ---- */

static void test_safetensors(void) {
        rsd_st_writer *w;
        CHECK_INT(rsd_st_writer_new(&w), 0);
        float a[6] = { 1, 2, 3, 4, 5, 6 };
        int64_t k = 42, sa[2] = { 2, 3 };
        CHECK_INT(rsd_st_writer_add(w, "a.weight", RSD_ST_F32, 2, sa, a), 0);
        CHECK_INT(rsd_st_writer_add(w, "a.num_batches_tracked", RSD_ST_I64, 0, NULL, &k), 0);
        CHECK_INT(rsd_st_writer_metadata(w, "format", "test/1"), 0);
        CHECK_INT(rsd_st_writer_metadata(w, "json", "{\"x\": [1, 2]}"), 0);
        uint8_t *buf;
        size_t len;
        CHECK_INT(rsd_st_writer_finish(w, &buf, &len), 0);
        uint64_t hl;
        memcpy(&hl, buf, 8);
        CHECK(hl % 8 == 0 && buf[8] == '{' && len == 8 + hl + 24 + 8);
        rsd_st_reader r;
        char err[200] = "";
        CHECK_INT(rsd_st_parse(buf, len, &r, err, sizeof(err)), 0);
        CHECK_INT(r.n, 2);
        const rsd_st_tensor *t = rsd_st_find(&r, "a.weight");
        CHECK(t && t->dtype == RSD_ST_F32 && t->ndim == 2 && t->shape[0] == 2 && t->shape[1] == 3 && t->nbytes == 24);
        float back[6];
        CHECK_INT(rsd_st_read_f32(&r, "a.weight", back, 6), 0);
        CHECK(memcmp(back, a, sizeof(a)) == 0);
        CHECK_INT(rsd_st_read_f32(&r, "a.weight", back, 5), -EINVAL);
        CHECK_INT(rsd_st_read_f32(&r, "nope", back, 6), -ENOENT);
        t = rsd_st_find(&r, "a.num_batches_tracked");
        CHECK(t && t->dtype == RSD_ST_I64 && t->ndim == 0 && t->nbytes == 8 && memcmp(t->data, &k, 8) == 0);
        char *m = rsd_st_metadata(&r, "json");
        CHECK_STR(m, "{\"x\": [1, 2]}");
        free(m);
        CHECK(rsd_st_metadata(&r, "absent") == NULL);
        rsd_st_reader_done(&r);

        /* Every truncation fails cleanly with a sentence. */
        bool all = true;
        for (size_t cut = 0; cut < len; cut++) {
                err[0] = 0;
                int e = rsd_st_parse(buf, cut, &r, err, sizeof(err));
                all = all && e == -EBADMSG && err[0];
        }
        CHECK(all);
        /* A corrupted header, a non-string metadata value, offsets past the end. */
        const char *bad[] = {
                "{\"a\": {\"dtype\": \"F32\", \"shape\": [2], \"data_offsets\": [0, 4]}}",
                "{\"a\": {\"dtype\": \"F32\", \"shape\": [1], \"data_offsets\": [0, 400]}}",
                "{\"__metadata__\": {\"step\": 3}}",
                "{\"a\": {\"dtype\": \"F32\", \"shape\": [-1], \"data_offsets\": [0, 4]}}",
                "{\"a\": {\"dtype\": \"F32\", \"shape\": [1], \"data_offsets\": [0, 4]}, \"a\": {\"dtype\": \"F32\", "
                "\"shape\": [1], \"data_offsets\": [0, 4]}}",
                "[1, 2]",
                "{\"a\": ",
        };
        for (size_t i = 0; i < RSD_ARRAY_SIZE(bad); i++) {
                size_t hlen = strlen(bad[i]);
                uint8_t *f = calloc(1, 8 + hlen + 4);
                for (int b = 0; b < 8; b++)
                        f[b] = (uint8_t)(hlen >> (8 * b));
                memcpy(f + 8, bad[i], hlen);
                err[0] = 0;
                CHECK_INT(rsd_st_parse(f, 8 + hlen + 4, &r, err, sizeof(err)), -EBADMSG);
                CHECK(err[0] != 0);
                free(f);
        }
        free(buf);
}

int main(void) {
        rng_state = 12345;
        test_pool_and_counters();
        test_conv();
        test_epilogue();
        test_bn();
        test_elementwise();
        test_likelihoods();
        test_adam();
        test_safetensors();
        return check_report("nn");
}
