/* Convolution and transposed convolution: im2col/col2im + GEMM over tiles of samples, and
 * the direct loops that test them. */
/* The copy loops are worth vectorising, and -O2 of gcc 12 hardly does; the hot ones also get
 * an AVX2 clone (CLONES), picked at load time. */
#pragma GCC optimize("O3")
#include <errno.h>
#include <math.h>
#include <string.h>

#include "daemon/nn/conv.h"
#include "daemon/nn/nn.h"

/* A tile's GEMM gets about this many columns (samples × small-side pixels): below it
 * OpenBLAS runs far from peak, and deep layers at small sizes have only 4..64 pixels. */
#define TILE_COLUMNS 1024
/* Scratch may grow past one sample's im2col up to this for the sake of a wider tile. */
#define TILE_COL_FLOATS ((size_t)8 << 20)
/* Stride 2 splits each big-side row into its even and odd pixels, on the stack, up to this
 * width (wider rows take the general loop). */
#define PHASE_MAX_W 2048
/* The transposed convolution's forward runs its GEMM over bands of output channels whose
 * rows of the column matrix come to about this many floats (at least BAND_MIN_ROWS rows,
 * for the GEMM's sake), so that col2im reads them back from cache rather than memory. */
#define BAND_FLOATS ((size_t)1 << 19)
#define BAND_MIN_ROWS 64

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define CLONES __attribute__((target_clones("avx2", "default")))
#else
#define CLONES
#endif

/* One run of channel c's values through the epilogue (vectorisable: no branches but the
 * selects). */
static inline void ep_run(const rsd_conv_epilogue *ep, int c, float *d, size_t n) {
        float a = ep->scale ? ep->scale[c] : 1.0f, b = ep->shift ? ep->shift[c] : 0.0f, leak = ep->leak;
        if (ep->act == RSD_CONV_ACT_LRELU)
                for (size_t i = 0; i < n; i++) {
                        float v = a * d[i] + b;
                        d[i] = v > 0 ? v : leak * v;
                }
        else if (ep->act == RSD_CONV_ACT_TANH)
                for (size_t i = 0; i < n; i++)
                        d[i] = tanhf(a * d[i] + b);
        else if (ep->scale || ep->shift)
                for (size_t i = 0; i < n; i++)
                        d[i] = a * d[i] + b;
}

int rsd_conv_shape_conv(rsd_conv_shape *s, int n, int cin, int cout, int h, int w, int k, int stride, int pad) {
        if (n < 1 || cin < 1 || cout < 1 || k < 1 || stride < 1 || pad < 0 || h + 2 * pad < k || w + 2 * pad < k)
                return -EINVAL;
        *s = (rsd_conv_shape){ .n = n, .cin = cin, .cout = cout, .h = h, .w = w, .k = k, .stride = stride, .pad = pad };
        s->ho = (h + 2 * pad - k) / stride + 1;
        s->wo = (w + 2 * pad - k) / stride + 1;
        return 0;
}

int rsd_conv_shape_convT(rsd_conv_shape *s, int n, int cin, int cout, int hi, int wi, int k, int stride, int pad) {
        if (n < 1 || cin < 1 || cout < 1 || k < 1 || stride < 1 || pad < 0 || hi < 1 || wi < 1)
                return -EINVAL;
        int h = (hi - 1) * stride - 2 * pad + k, w = (wi - 1) * stride - 2 * pad + k;
        if (h < 1 || w < 1)
                return -EINVAL;
        *s = (rsd_conv_shape){ .n = n, .cin = cin, .cout = cout, .h = h, .w = w, .ho = hi, .wo = wi,
                               .k = k, .stride = stride, .pad = pad };
        return 0;
}

/* Rows of the column matrix: one per (big-side channel, kh, kw). */
static size_t col_rows(const rsd_conv_shape *s, bool transposed) {
        return (size_t)(transposed ? s->cout : s->cin) * s->k * s->k;
}

static int pick_tile(const rsd_conv_shape *s, bool transposed) {
        size_t hw = (size_t)s->ho * s->wo, rows = col_rows(s, transposed);
        size_t t = (TILE_COLUMNS + hw - 1) / hw;
        if (t > (size_t)s->n)
                t = (size_t)s->n;
        size_t cap = rows * hw > TILE_COL_FLOATS ? rows * hw : TILE_COL_FLOATS;
        while (t > 1 && rows * hw * t > cap)
                t--;
        return (int)t;
}

void rsd_conv_scratch_need(const rsd_conv_shape *s, size_t *col, size_t *tmp) {
        size_t hw = (size_t)s->ho * s->wo;
        int tc = pick_tile(s, false), tt = pick_tile(s, true);
        size_t cc = col_rows(s, false) * hw * tc, ct = col_rows(s, true) * hw * tt;
        *col = cc > ct ? cc : ct;
        size_t c = (size_t)(s->cin > s->cout ? s->cin : s->cout);
        size_t m = (tc > tt ? tc : tt);
        *tmp = m > 1 ? c * hw * m : 0;
}

/* ---- im2col / col2im over (sample of the tile, channel) items ---- */

typedef struct col_job {
        const rsd_conv_shape *s;
        int c;                  /* big-side channels */
        float *big;             /* first sample of the tile */
        float *col;
        size_t ld;              /* columns of col: tile × small pixels */
        bool overwrite;         /* col2im: the big side is set, not added to (+ bias if any) */
        const float *bias;
        int c0, nc;             /* col2im: col holds channels [c0, c0 + nc) only */
        const rsd_conv_epilogue *ep;    /* col2im with overwrite: applied to each value set */
        int oh0, oh1;           /* im2col: only the columns of small-side rows [oh0, oh1) */
} col_job;

/* The range of ow whose input column ow·stride − pad + kw is inside [0, w). */
static void valid_range(int w, int wo, int stride, int pad, int kw, int *lo, int *hi) {
        int a = pad - kw;       /* ow·stride >= a */
        int l = a <= 0 ? 0 : (a + stride - 1) / stride;
        int b = w - 1 + pad - kw;       /* ow·stride <= b */
        int h = b < 0 ? 0 : b / stride + 1;
        *lo = l < wo ? l : wo;
        *hi = h < wo ? h : wo;
        if (*hi < *lo)
                *hi = *lo;
}

/* Stride 2: row ih of the image split into even (ev) and odd (od) pixels once, then each
 * kernel column kw copies a contiguous run of one of them (pixel 2·ow + off). */
CLONES static void im2col_item_s2(const col_job *j, const float *img, float *col0) {
        const rsd_conv_shape *s = j->s;
        int k = s->k, p = s->pad, wo = s->wo;
        float ev[PHASE_MAX_W / 2 + 1], od[PHASE_MAX_W / 2 + 1];
        for (int kh = 0; kh < k; kh++)
                for (int oh = j->oh0; oh < j->oh1; oh++) {
                        int ih = oh * 2 - p + kh;
                        float *d0 = col0 + (size_t)kh * k * j->ld + (size_t)oh * wo;
                        if (ih < 0 || ih >= s->h) {
                                for (int kw = 0; kw < k; kw++)
                                        memset(d0 + (size_t)kw * j->ld, 0, sizeof(float) * wo);
                                continue;
                        }
                        const float *src = img + (size_t)ih * s->w;
                        for (int i = 0; i < s->w / 2; i++) {
                                ev[i] = src[2 * i];
                                od[i] = src[2 * i + 1];
                        }
                        if (s->w & 1)
                                ev[s->w / 2] = src[s->w - 1];
                        for (int kw = 0; kw < k; kw++) {
                                float *d = d0 + (size_t)kw * j->ld;
                                int lo, hi, off = kw - p, e = off >= 0 ? off / 2 : -((1 - off) / 2);
                                valid_range(s->w, wo, 2, p, kw, &lo, &hi);
                                const float *ph = (off & 1) ? od : ev;
                                if (lo > 0)
                                        memset(d, 0, sizeof(float) * lo);
                                memcpy(d + lo, ph + lo + e, sizeof(float) * (hi - lo));
                                if (hi < wo)
                                        memset(d + hi, 0, sizeof(float) * (wo - hi));
                        }
                }
}

CLONES static void im2col_item(void *ctx, int item) {
        const col_job *j = ctx;
        const rsd_conv_shape *s = j->s;
        int t = item / j->c, c = item % j->c, k = s->k, st = s->stride, p = s->pad;
        size_t hw = (size_t)s->ho * s->wo;
        const float *img = j->big + ((size_t)t * j->c + c) * s->h * s->w;
        if (st == 2 && s->w <= PHASE_MAX_W) {
                im2col_item_s2(j, img, j->col + (size_t)c * k * k * j->ld + t * hw);
                return;
        }
        for (int kh = 0; kh < k; kh++)
                for (int kw = 0; kw < k; kw++) {
                        float *row = j->col + ((size_t)(c * k + kh) * k + kw) * j->ld + t * hw;
                        int lo, hi;
                        valid_range(s->w, s->wo, st, p, kw, &lo, &hi);
                        for (int oh = j->oh0; oh < j->oh1; oh++) {
                                float *d = row + (size_t)oh * s->wo;
                                int ih = oh * st - p + kh;
                                if (ih < 0 || ih >= s->h) {
                                        memset(d, 0, sizeof(float) * s->wo);
                                        continue;
                                }
                                const float *src = img + (size_t)ih * s->w;
                                int off = kw - p;
                                for (int ow = 0; ow < lo; ow++)
                                        d[ow] = 0;
                                if (st == 1)
                                        memcpy(d + lo, src + lo + off, sizeof(float) * (hi - lo));
                                else if (st == 2)
                                        for (int ow = lo; ow < hi; ow++)
                                                d[ow] = src[2 * ow + off];
                                else
                                        for (int ow = lo; ow < hi; ow++)
                                                d[ow] = src[ow * st + off];
                                for (int ow = hi; ow < s->wo; ow++)
                                        d[ow] = 0;
                        }
                }
}

/* Stride 2: big-side row ih gathers, from every (kh, kw) whose taps land on it, into its even
 * and odd pixels (contiguous adds), then is interleaved into the image once. */
CLONES static void col2im_item_s2(const col_job *j, float *img, const float *col0, float bias, int ch) {
        const rsd_conv_shape *s = j->s;
        int k = s->k, p = s->pad, wo = s->wo, ne = (s->w + 1) / 2, no = s->w / 2;
        float ev[PHASE_MAX_W / 2 + 1], od[PHASE_MAX_W / 2 + 1];
        for (int ih = 0; ih < s->h; ih++) {
                for (int i = 0; i < ne; i++)
                        ev[i] = 0;
                for (int i = 0; i < no; i++)
                        od[i] = 0;
                for (int kh = (ih + p) & 1; kh < k; kh += 2) {
                        int a = ih + p - kh, oh = a / 2;
                        if (a < 0 || oh >= s->ho)
                                continue;
                        const float *d0 = col0 + (size_t)kh * k * j->ld + (size_t)oh * wo;
                        for (int kw = 0; kw < k; kw++) {
                                const float *d = d0 + (size_t)kw * j->ld;
                                int lo, hi, off = kw - p, e = off >= 0 ? off / 2 : -((1 - off) / 2);
                                valid_range(s->w, wo, 2, p, kw, &lo, &hi);
                                float *ph = (off & 1) ? od : ev;
                                for (int ow = lo; ow < hi; ow++)
                                        ph[ow + e] += d[ow];
                        }
                }
                float *dst = img + (size_t)ih * s->w;
                if (j->overwrite) {
                        for (int i = 0; i < no; i++) {
                                dst[2 * i] = ev[i] + bias;
                                dst[2 * i + 1] = od[i] + bias;
                        }
                        if (ne > no)
                                dst[s->w - 1] = ev[no] + bias;
                        if (j->ep)
                                ep_run(j->ep, ch, dst, (size_t)s->w);
                } else {
                        for (int i = 0; i < no; i++) {
                                dst[2 * i] += ev[i];
                                dst[2 * i + 1] += od[i];
                        }
                        if (ne > no)
                                dst[s->w - 1] += ev[no];
                }
        }
}

CLONES static void col2im_item(void *ctx, int item) {
        const col_job *j = ctx;
        const rsd_conv_shape *s = j->s;
        int t = item / j->nc, cl = item % j->nc, c = j->c0 + cl, k = s->k, st = s->stride, p = s->pad;
        size_t hw = (size_t)s->ho * s->wo, big = (size_t)s->h * s->w;
        float *img = j->big + ((size_t)t * j->c + c) * big;
        float bias = j->overwrite && j->bias ? j->bias[c] : 0;
        if (st == 2 && s->w <= PHASE_MAX_W) {
                col2im_item_s2(j, img, j->col + (size_t)cl * k * k * j->ld + t * hw, bias, c);
                return;
        }
        if (j->overwrite)
                memset(img, 0, sizeof(float) * big);
        for (int kh = 0; kh < k; kh++)
                for (int kw = 0; kw < k; kw++) {
                        const float *row = j->col + ((size_t)(cl * k + kh) * k + kw) * j->ld + t * hw;
                        int lo, hi;
                        valid_range(s->w, s->wo, st, p, kw, &lo, &hi);
                        for (int oh = 0; oh < s->ho; oh++) {
                                int ih = oh * st - p + kh;
                                if (ih < 0 || ih >= s->h)
                                        continue;
                                const float *d = row + (size_t)oh * s->wo;
                                float *dst = img + (size_t)ih * s->w;
                                int off = kw - p;
                                if (st == 2)
                                        for (int ow = lo; ow < hi; ow++)
                                                dst[2 * ow + off] += d[ow];
                                else
                                        for (int ow = lo; ow < hi; ow++)
                                                dst[ow * st + off] += d[ow];
                        }
                }
        if (bias != 0)
                for (size_t i = 0; i < big; i++)
                        img[i] += bias;
        if (j->overwrite && j->ep)
                ep_run(j->ep, c, img, big);
}

static void im2col(const rsd_conv_shape *s, int c, const float *big, int tile, float *col) {
        col_job j = { s, c, (float *)big, col, (size_t)tile * s->ho * s->wo, false, NULL, 0, c, NULL, 0, s->ho };
        rsd_nn_parallel_for(tile * c, im2col_item, &j);
}

/* overwrite: set the tile's images (plus bias, may be NULL; then ep, may be NULL) instead of
 * adding to them. col holds channels [c0, c0 + nc) of the c. */
static void col2im_band(const rsd_conv_shape *s, int c, int c0, int nc, float *big, int tile, const float *col,
                        size_t ld, bool overwrite, const float *bias, const rsd_conv_epilogue *ep) {
        col_job j = { s, c, big, (float *)col, ld, overwrite, bias, c0, nc, ep, 0, s->ho };
        rsd_nn_parallel_for(tile * nc, col2im_item, &j);
}

static void col2im(const rsd_conv_shape *s, int c, float *big, int tile, const float *col, bool overwrite,
                   const float *bias) {
        col2im_band(s, c, 0, c, big, tile, col, (size_t)tile * s->ho * s->wo, overwrite, bias, NULL);
}

/* Tile layout [c][t·hw + pixel] ↔ NCHW [t][c][pixel], one pool item per (sample, channel). */
typedef struct move_job {
        const float *src;
        float *dst;
        const float *bias;
        int tile, c;
        size_t hw;
        bool add;
        const rsd_conv_epilogue *ep;
} move_job;

static void gather_item(void *ctx, int item) {
        const move_job *j = ctx;
        int t = item / j->c, ch = item % j->c;
        memcpy(j->dst + (size_t)ch * j->tile * j->hw + t * j->hw, j->src + ((size_t)t * j->c + ch) * j->hw,
               sizeof(float) * j->hw);
}

CLONES static void scatter_item(void *ctx, int item) {
        const move_job *j = ctx;
        int t = item / j->c, ch = item % j->c;
        const float *a = j->src + (size_t)ch * j->tile * j->hw + t * j->hw;
        float *d = j->dst + ((size_t)t * j->c + ch) * j->hw;
        if (j->add)
                for (size_t i = 0; i < j->hw; i++)
                        d[i] += a[i];
        else if (j->bias)
                for (size_t i = 0; i < j->hw; i++)
                        d[i] = a[i] + j->bias[ch];
        else
                memcpy(d, a, sizeof(float) * j->hw);
        if (j->ep)
                ep_run(j->ep, ch, d, j->hw);
}

static void gather(const float *src, int tile, int c, size_t hw, float *dst) {
        move_job j = { src, dst, NULL, tile, c, hw, false, NULL };
        rsd_nn_parallel_for(tile * c, gather_item, &j);
}

/* dst = src (+ bias per channel, then ep), or dst += src. */
static void scatter(const float *src, int tile, int c, size_t hw, float *dst, bool add, const float *bias,
                    const rsd_conv_epilogue *ep) {
        move_job j = { src, dst, bias, tile, c, hw, add, ep };
        rsd_nn_parallel_for(tile * c, scatter_item, &j);
}

CLONES static void add_bias_item(void *ctx, int item) {
        const move_job *j = ctx;
        float *d = j->dst + (size_t)item * j->hw;
        if (j->bias) {
                float v = j->bias[item % j->c];
                for (size_t p = 0; p < j->hw; p++)
                        d[p] += v;
        }
        if (j->ep)
                ep_run(j->ep, item % j->c, d, j->hw);
}

/* y += bias (may be NULL), then ep (may be NULL). */
static void add_bias(float *y, int n, int c, size_t hw, const float *b, const rsd_conv_epilogue *ep) {
        if (!b && !ep)
                return;
        move_job j = { NULL, y, b, n, c, hw, true, ep };
        rsd_nn_parallel_for(n * c, add_bias_item, &j);
}

typedef struct sum_job {
        const float *dy;
        int n, c;
        size_t hw;
        float *db;
} sum_job;

CLONES static void sum_bias_item(void *ctx, int ch) {
        const sum_job *j = ctx;
        double acc = 0;
        for (int i = 0; i < j->n; i++) {
                const float *d = j->dy + ((size_t)i * j->c + ch) * j->hw;
                float part[8] = { 0 };
                size_t p = 0;
                for (; p + 8 <= j->hw; p += 8)
                        for (int l = 0; l < 8; l++)
                                part[l] += d[p + l];
                for (; p < j->hw; p++)
                        part[0] += d[p];
                acc += (double)((part[0] + part[4]) + (part[1] + part[5])) + ((part[2] + part[6]) + (part[3] + part[7]));
        }
        j->db[ch] += (float)acc;
}

static void sum_bias(const float *dy, int n, int c, size_t hw, float *db) {
        sum_job j = { dy, n, c, hw, db };
        rsd_nn_parallel_for(c, sum_bias_item, &j);
}

/* ---- convolution ---- */

void rsd_conv2d_forward(const rsd_conv_shape *s, const float *x, const float *w, const float *b, float *y,
                        const rsd_conv_scratch *ws) {
        rsd_conv2d_forward_ep(s, x, w, b, y, ws, NULL);
}

/* One band of a sample's small-side rows: their columns of im2col, the GEMM straight into
 * y (row stride hw), bias and ep, all in one pool item while the band is in cache. */
typedef struct conv_job {
        const rsd_conv_shape *s;
        const float *x, *w, *b;
        float *y, *col;
        const rsd_conv_epilogue *ep;
        int rb;
} conv_job;

static void conv_band(void *ctx, int i) {
        const conv_job *j = ctx;
        const rsd_conv_shape *s = j->s;
        int hw = s->ho * s->wo, oh0 = i * j->rb, oh1 = oh0 + j->rb < s->ho ? oh0 + j->rb : s->ho;
        int cols = (oh1 - oh0) * s->wo, rows = (int)col_rows(s, false);
        col_job cj = { s, s->cin, (float *)j->x, j->col, (size_t)hw, false, NULL, 0, s->cin, NULL, oh0, oh1 };
        for (int c = 0; c < s->cin; c++)
                im2col_item(&cj, c);
        size_t off = (size_t)oh0 * s->wo;
        rsd_nn_gemm(false, false, s->cout, cols, rows, 1.0f, j->w, rows, j->col + off, hw, 0.0f, j->y + off, hw);
        for (int c = 0; c < s->cout; c++) {
                float *d = j->y + (size_t)c * hw + off;
                if (j->b)
                        for (int p = 0; p < cols; p++)
                                d[p] += j->b[c];
                if (j->ep)
                        ep_run(j->ep, c, d, (size_t)cols);
        }
}

void rsd_conv2d_forward_ep(const rsd_conv_shape *s, const float *x, const float *w, const float *b, float *y,
                           const rsd_conv_scratch *ws, const rsd_conv_epilogue *ep) {
        size_t hw = (size_t)s->ho * s->wo, big = (size_t)s->h * s->w, rows = col_rows(s, false);
        int tile = pick_tile(s, false);
        /* A tile of one sample: bands of its small-side rows, one pool item each, when there
         * are enough for every thread (two a thread). */
        size_t rb = BAND_FLOATS / (rows * s->wo), rbmin = (BAND_MIN_ROWS + s->wo - 1) / s->wo;
        rb = rb > rbmin ? rb : rbmin;
        int nb = (int)((s->ho + rb - 1) / rb);
        if (tile == 1 && nb >= 2 * rsd_nn_threads()) {
                for (int i = 0; i < s->n; i++) {
                        conv_job j = { s, x + (size_t)i * s->cin * big, w, b, y + (size_t)i * s->cout * hw, ws->col, ep,
                                       (int)rb };
                        rsd_nn_parallel_for(nb, conv_band, &j);
                }
                return;
        }
        for (int t0 = 0; t0 < s->n; t0 += tile) {
                int tn = s->n - t0 < tile ? s->n - t0 : tile;
                int ld = (int)(tn * hw);
                im2col(s, s->cin, x + (size_t)t0 * s->cin * big, tn, ws->col);
                float *out = tn == 1 ? y + (size_t)t0 * s->cout * hw : ws->tmp;
                rsd_nn_gemm(false, false, s->cout, ld, (int)rows, 1.0f, w, (int)rows, ws->col, ld, 0.0f, out, ld);
                if (tn > 1)
                        scatter(ws->tmp, tn, s->cout, hw, y + (size_t)t0 * s->cout * hw, false, b, ep);
                else
                        add_bias(out, 1, s->cout, hw, b, ep);
        }
}

void rsd_conv2d_backward(const rsd_conv_shape *s, const float *x, const float *w, const float *dy, float *dx,
                         float *dw, float *db, const rsd_conv_scratch *ws) {
        size_t hw = (size_t)s->ho * s->wo, big = (size_t)s->h * s->w, rows = col_rows(s, false);
        int tile = pick_tile(s, false);
        for (int t0 = 0; t0 < s->n; t0 += tile) {
                int tn = s->n - t0 < tile ? s->n - t0 : tile;
                int ld = (int)(tn * hw);
                const float *g = dy + (size_t)t0 * s->cout * hw;
                if (tn > 1) {
                        gather(g, tn, s->cout, hw, ws->tmp);
                        g = ws->tmp;
                }
                im2col(s, s->cin, x + (size_t)t0 * s->cin * big, tn, ws->col);
                rsd_nn_gemm(false, true, s->cout, (int)rows, ld, 1.0f, g, ld, ws->col, ld, 1.0f, dw, (int)rows);
                if (dx) {
                        rsd_nn_gemm(true, false, (int)rows, ld, s->cout, 1.0f, w, (int)rows, g, ld, 0.0f, ws->col, ld);
                        col2im(s, s->cin, dx + (size_t)t0 * s->cin * big, tn, ws->col, false, NULL);
                }
        }
        if (db)
                sum_bias(dy, s->n, s->cout, hw, db);
}

/* ---- transposed convolution ---- */

void rsd_convT_forward(const rsd_conv_shape *s, const float *x, const float *w, const float *b, float *y,
                       const rsd_conv_scratch *ws) {
        rsd_convT_forward_ep(s, x, w, b, y, ws, NULL);
}

/* One band of output channels of a tile: its rows of Wᵀ·x into its own rows of col (the
 * layout of the whole column matrix, so bands never share scratch), then col2im of them. */
typedef struct convT_job {
        const rsd_conv_shape *s;
        const float *in, *w, *b;
        float *y, *col;
        const rsd_conv_epilogue *ep;
        int tn, ld, cb;
} convT_job;

static void convT_band(void *ctx, int i) {
        const convT_job *j = ctx;
        const rsd_conv_shape *s = j->s;
        size_t kk = (size_t)s->k * s->k;
        int c0 = i * j->cb, nc = s->cout - c0 < j->cb ? s->cout - c0 : j->cb;
        float *col = j->col + (size_t)c0 * kk * j->ld;
        rsd_nn_gemm(true, false, (int)(nc * kk), j->ld, s->cin, 1.0f, j->w + c0 * kk, (int)(s->cout * kk), j->in, j->ld,
                    0.0f, col, j->ld);
        col2im_band(s, s->cout, c0, nc, j->y, j->tn, col, (size_t)j->ld, true, j->b, j->ep);
}

void rsd_convT_forward_ep(const rsd_conv_shape *s, const float *x, const float *w, const float *b, float *y,
                          const rsd_conv_scratch *ws, const rsd_conv_epilogue *ep) {
        size_t hw = (size_t)s->ho * s->wo, big = (size_t)s->h * s->w, kk = (size_t)s->k * s->k;
        int tile = pick_tile(s, true);
        for (int t0 = 0; t0 < s->n; t0 += tile) {
                int tn = s->n - t0 < tile ? s->n - t0 : tile;
                int ld = (int)(tn * hw);
                const float *in = x + (size_t)t0 * s->cin * hw;
                if (tn > 1) {
                        gather(in, tn, s->cin, hw, ws->tmp);
                        in = ws->tmp;
                }
                /* Channels a band: their k² rows each of the column matrix, ~BAND_FLOATS. */
                size_t cb = BAND_FLOATS / (kk * ld), cmin = (BAND_MIN_ROWS + kk - 1) / kk;
                cb = cb > cmin ? cb : cmin;
                cb = cb < (size_t)s->cout ? cb : (size_t)s->cout;
                int nb = (int)((s->cout + cb - 1) / cb);
                convT_job j = { s, in, w, b, y + (size_t)t0 * s->cout * big, ws->col, ep, tn, ld, (int)cb };
                /* Enough bands for every thread: a band each, whole (one fork per tile, each
                 * band's rows hot in its own core's cache). Else band after band, each split. */
                if (nb >= 2 * rsd_nn_threads())
                        rsd_nn_parallel_for(nb, convT_band, &j);
                else
                        for (int i = 0; i < nb; i++)
                                convT_band(&j, i);
        }
}

void rsd_convT_backward(const rsd_conv_shape *s, const float *x, const float *w, const float *dy, float *dx,
                        float *dw, float *db, const rsd_conv_scratch *ws) {
        size_t hw = (size_t)s->ho * s->wo, big = (size_t)s->h * s->w, rows = col_rows(s, true);
        int tile = pick_tile(s, true);
        for (int t0 = 0; t0 < s->n; t0 += tile) {
                int tn = s->n - t0 < tile ? s->n - t0 : tile;
                int ld = (int)(tn * hw);
                im2col(s, s->cout, dy + (size_t)t0 * s->cout * big, tn, ws->col);
                const float *in = x + (size_t)t0 * s->cin * hw;
                if (tn > 1) {
                        gather(in, tn, s->cin, hw, ws->tmp);
                        in = ws->tmp;
                }
                rsd_nn_gemm(false, true, s->cin, (int)rows, ld, 1.0f, in, ld, ws->col, ld, 1.0f, dw, (int)rows);
                if (dx) {
                        if (tn == 1) {
                                rsd_nn_gemm(false, false, s->cin, ld, (int)rows, 1.0f, w, (int)rows, ws->col, ld, 1.0f,
                                            dx + (size_t)t0 * s->cin * hw, ld);
                        } else {
                                /* tmp held the gathered input, which dW has consumed. */
                                rsd_nn_gemm(false, false, s->cin, ld, (int)rows, 1.0f, w, (int)rows, ws->col, ld, 0.0f,
                                            ws->tmp, ld);
                                scatter(ws->tmp, tn, s->cin, hw, dx + (size_t)t0 * s->cin * hw, true, NULL, NULL);
                        }
                }
        }
        if (db)
                sum_bias(dy, s->n, s->cout, big, db);
}

/* ---- the oracle: direct loops, double accumulation ---- */

#define X4(p, c, hh, ww, i, ch, y, xx) (p)[(((size_t)(i) * (c) + (ch)) * (hh) + (y)) * (ww) + (xx)]

void rsd_conv2d_forward_naive(const rsd_conv_shape *s, const float *x, const float *w, const float *b, float *y) {
        int k = s->k;
        for (int i = 0; i < s->n; i++)
                for (int co = 0; co < s->cout; co++)
                        for (int oh = 0; oh < s->ho; oh++)
                                for (int ow = 0; ow < s->wo; ow++) {
                                        double acc = b ? b[co] : 0;
                                        for (int ci = 0; ci < s->cin; ci++)
                                                for (int kh = 0; kh < k; kh++)
                                                        for (int kw = 0; kw < k; kw++) {
                                                                int ih = oh * s->stride - s->pad + kh;
                                                                int iw = ow * s->stride - s->pad + kw;
                                                                if (ih < 0 || ih >= s->h || iw < 0 || iw >= s->w)
                                                                        continue;
                                                                acc += (double)X4(x, s->cin, s->h, s->w, i, ci, ih, iw) *
                                                                       X4(w, s->cin, k, k, co, ci, kh, kw);
                                                        }
                                        X4(y, s->cout, s->ho, s->wo, i, co, oh, ow) = (float)acc;
                                }
}

void rsd_conv2d_backward_naive(const rsd_conv_shape *s, const float *x, const float *w, const float *dy, float *dx,
                               float *dw, float *db) {
        int k = s->k;
        for (int i = 0; i < s->n; i++)
                for (int co = 0; co < s->cout; co++)
                        for (int oh = 0; oh < s->ho; oh++)
                                for (int ow = 0; ow < s->wo; ow++) {
                                        float g = X4(dy, s->cout, s->ho, s->wo, i, co, oh, ow);
                                        if (db)
                                                db[co] += g;
                                        for (int ci = 0; ci < s->cin; ci++)
                                                for (int kh = 0; kh < k; kh++)
                                                        for (int kw = 0; kw < k; kw++) {
                                                                int ih = oh * s->stride - s->pad + kh;
                                                                int iw = ow * s->stride - s->pad + kw;
                                                                if (ih < 0 || ih >= s->h || iw < 0 || iw >= s->w)
                                                                        continue;
                                                                X4(dw, s->cin, k, k, co, ci, kh, kw) +=
                                                                        g * X4(x, s->cin, s->h, s->w, i, ci, ih, iw);
                                                                if (dx)
                                                                        X4(dx, s->cin, s->h, s->w, i, ci, ih, iw) +=
                                                                                g * X4(w, s->cin, k, k, co, ci, kh, kw);
                                                        }
                                }
}

void rsd_convT_forward_naive(const rsd_conv_shape *s, const float *x, const float *w, const float *b, float *y) {
        int k = s->k;
        for (int i = 0; i < s->n; i++)
                for (int co = 0; co < s->cout; co++)
                        for (int ih = 0; ih < s->h; ih++)
                                for (int iw = 0; iw < s->w; iw++) {
                                        /* Gather form: the small pixels whose kernel covers (ih, iw). */
                                        double acc = b ? b[co] : 0;
                                        for (int kh = 0; kh < k; kh++) {
                                                int a = ih + s->pad - kh;
                                                if (a < 0 || a % s->stride)
                                                        continue;
                                                int oh = a / s->stride;
                                                if (oh >= s->ho)
                                                        continue;
                                                for (int kw = 0; kw < k; kw++) {
                                                        int bb = iw + s->pad - kw;
                                                        if (bb < 0 || bb % s->stride)
                                                                continue;
                                                        int ow = bb / s->stride;
                                                        if (ow >= s->wo)
                                                                continue;
                                                        for (int ci = 0; ci < s->cin; ci++)
                                                                acc += (double)X4(x, s->cin, s->ho, s->wo, i, ci, oh, ow) *
                                                                       X4(w, s->cout, k, k, ci, co, kh, kw);
                                                }
                                        }
                                        X4(y, s->cout, s->h, s->w, i, co, ih, iw) = (float)acc;
                                }
}

void rsd_convT_backward_naive(const rsd_conv_shape *s, const float *x, const float *w, const float *dy, float *dx,
                              float *dw, float *db) {
        int k = s->k;
        for (int i = 0; i < s->n; i++)
                for (int ci = 0; ci < s->cin; ci++)
                        for (int oh = 0; oh < s->ho; oh++)
                                for (int ow = 0; ow < s->wo; ow++) {
                                        float xv = X4(x, s->cin, s->ho, s->wo, i, ci, oh, ow);
                                        for (int co = 0; co < s->cout; co++)
                                                for (int kh = 0; kh < k; kh++)
                                                        for (int kw = 0; kw < k; kw++) {
                                                                int ih = oh * s->stride - s->pad + kh;
                                                                int iw = ow * s->stride - s->pad + kw;
                                                                if (ih < 0 || ih >= s->h || iw < 0 || iw >= s->w)
                                                                        continue;
                                                                float g = X4(dy, s->cout, s->h, s->w, i, co, ih, iw);
                                                                X4(dw, s->cout, k, k, ci, co, kh, kw) += xv * g;
                                                                if (dx)
                                                                        X4(dx, s->cin, s->ho, s->wo, i, ci, oh, ow) +=
                                                                                g * X4(w, s->cout, k, k, ci, co, kh, kw);
                                                        }
                                }
        if (db)
                for (int i = 0; i < s->n; i++)
                        for (int co = 0; co < s->cout; co++)
                                for (size_t p = 0; p < (size_t)s->h * s->w; p++)
                                        db[co] += dy[((size_t)i * s->cout + co) * s->h * s->w + p];
}
