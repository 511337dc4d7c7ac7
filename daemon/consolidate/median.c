/* Per-element medians over a frame-major stack: the depth median (zeros ignored) and the
 * colour median. The result is the sum of the two middle values, so the even-count mean is
 * exact.
 *
 * The stack is frame-major (frame after frame) and a median wants, per pixel, all its
 * samples. Each thread walks its share of the image (contiguous rows) in tiles of TILE
 * elements; for every frame, the tile's TILE contiguous samples (two cache lines for
 * depth, read sequentially from tile to tile) are copied into a small frame-major tile
 * buffer (TILE·n uint16, 25 KB at n = 200: it stays in L1), so the stack is read exactly
 * once.
 *
 * Selection (x86-64, SSE2, which every x86-64 has): 8 pixels per vector, one per lane, no
 * transpose. Per lane, a binary search over the value range [min, max] of that pixel for
 * the smallest t with count(samples <= t) > k, where each step counts the tile column with
 * one compare and one subtract per 8 samples; the number of steps is ceil(log2(range + 1))
 * of the widest lane of the 8, so a static pixel's narrow range (noise of a few mm) needs
 * few, and a flying pixel costs at most 16. One more pass finds, for an even count, the
 * next larger value. No data-dependent branch anywhere. Samples are stored biased,
 * (v − 1) ^ 0x8000 for depth, so that a signed 16-bit compare orders them and a zero maps
 * to the largest value and never counts as "<= t".
 *
 * Elsewhere (or with -DRSD_MEDIAN_SCALAR, which the tests use as a cross-check): a
 * pixel-major transpose that drops zeros, then a counting selection over [min, max] for a
 * narrow range and quickselect for a wide one. */
#include "daemon/consolidate/consolidate.h"

#include <errno.h>
#include <stdbool.h>
#include <stdlib.h>
#include <string.h>

#include "common/util.h"
#include "daemon/consolidate/consolidate-internal.h"

#if defined(__SSE2__) && !defined(RSD_MEDIAN_SCALAR)
#define MEDIAN_SIMD 1
#include <emmintrin.h>
#endif

/* Elements per tile: 8 vectors of 8 lanes. */
#define TILE 64
/* Software prefetch distance, in tiles: halved the copy phase at 848×480×200. */
#define PREFETCH_TILES 2
#define HIST_BINS 4096
#define SMALL_SORT 12

typedef struct median_job {
        const void *const *frames;
        int n;
        bool bytes;             /* uint8 frames (colour) instead of uint16 (depth) */
        bool ignore_zero;
        size_t begin, end;      /* element range */
        float *out_median;      /* depth: median, depth units */
        uint16_t *out_count;    /* depth: non-zero samples (may be NULL) */
        uint8_t *out_u8;        /* colour: rounded median */
        uint16_t *out_sum2;     /* colour: sum of the two middle values (may be NULL) */
        int r;
} median_job;

#if !MEDIAN_SIMD
static void insertion_sort(uint16_t *v, int n) {
        for (int i = 1; i < n; i++) {
                uint16_t x = v[i];
                int j = i - 1;
                while (j >= 0 && v[j] > x) {
                        v[j + 1] = v[j];
                        j--;
                }
                v[j + 1] = x;
        }
}

static inline uint16_t median3(uint16_t a, uint16_t b, uint16_t c) {
        if (a > b) {
                uint16_t t = a;
                a = b;
                b = t;
        }
        /* a <= b */
        return c <= a ? a : c >= b ? b : c;
}

/* Rearranges v so that v[k] is the k-th smallest, everything before it <= v[k] and
 * everything after it >= v[k] (Hoare partition, median-of-three pivot). */
static uint16_t nth_element(uint16_t *v, int n, int k) {
        int lo = 0, hi = n - 1;

        while (hi > lo) {
                if (hi - lo < SMALL_SORT) {
                        insertion_sort(v + lo, hi - lo + 1);
                        break;
                }
                uint16_t piv = median3(v[lo], v[lo + (hi - lo) / 2], v[hi]);
                int i = lo, j = hi;
                while (i <= j) {
                        while (v[i] < piv)
                                i++;
                        while (v[j] > piv)
                                j--;
                        if (i <= j) {
                                uint16_t t = v[i];
                                v[i] = v[j];
                                v[j] = t;
                                i++;
                                j--;
                        }
                }
                /* [lo, j] <= piv, (j, i) == piv, [i, hi] >= piv */
                if (k <= j)
                        hi = j;
                else if (k >= i)
                        lo = i;
                else
                        break;
        }
        return v[k];
}

/* Sum of the k1 = (n−1)/2-th and k2 = n/2-th smallest of v[0, n), n >= 1; v is scratch,
 * hist is HIST_BINS zeroed counters and is left zeroed. */
static uint32_t middle_sum(uint16_t *v, int n, uint16_t *hist) {
        int k1 = (n - 1) / 2, k2 = n / 2;

        if (n <= SMALL_SORT) {
                insertion_sort(v, n);
                return (uint32_t)v[k1] + v[k2];
        }

        uint16_t mn = 0xffff, mx = 0;
        for (int i = 0; i < n; i++) {
                mn = v[i] < mn ? v[i] : mn;
                mx = v[i] > mx ? v[i] : mx;
        }
        unsigned range = (unsigned)mx - mn;
        if (range == 0)
                return 2u * mn;

        if (range < HIST_BINS) {
                for (int i = 0; i < n; i++)
                        hist[v[i] - mn]++;
                unsigned b = 0;
                int c = hist[0];
                while (c <= k1)
                        c += hist[++b];
                uint32_t s;
                if (c > k2)     /* both middles in bin b */
                        s = 2u * (b + mn);
                else {
                        unsigned b2 = b + 1;
                        while (!hist[b2])
                                b2++;
                        s = b + b2 + 2u * mn;
                }
                memset(hist, 0, (range + 1) * sizeof(*hist));
                return s;
        }

        uint32_t a = nth_element(v, n, k1);
        if (k2 == k1)
                return 2 * a;
        uint16_t b = 0xffff;    /* everything after k1 is >= v[k1]: the next is their min */
        for (int i = k1 + 1; i < n; i++)
                b = v[i] < b ? v[i] : b;
        return a + b;
}

#endif /* !MEDIAN_SIMD */

static void store_result(const median_job *j, size_t e, int count, uint32_t s) {
        if (j->out_median)
                j->out_median[e] = (float)s * 0.5f;
        if (j->out_count)
                j->out_count[e] = (uint16_t)count;
        if (j->out_u8)
                j->out_u8[e] = (uint8_t)((s + 1) >> 1);
        if (j->out_sum2)
                j->out_sum2[e] = (uint16_t)s;
}

#if MEDIAN_SIMD

#define G (TILE / 8)

static inline __m128i select_si128(__m128i mask, __m128i a, __m128i b) {
        return _mm_or_si128(_mm_and_si128(mask, a), _mm_andnot_si128(mask, b));
}

/* Number of samples of the n-row column t (stride G vectors) greater than x, per lane. */
static inline __m128i count_gt(const __m128i *t, int n, __m128i x) {
        __m128i a0 = _mm_setzero_si128(), a1 = a0, a2 = a0, a3 = a0;
        int f = 0;
        for (; f + 4 <= n; f += 4) {    /* four accumulators: no add-latency chain */
                a0 = _mm_sub_epi16(a0, _mm_cmpgt_epi16(_mm_load_si128(t + (size_t)f * G), x));
                a1 = _mm_sub_epi16(a1, _mm_cmpgt_epi16(_mm_load_si128(t + (size_t)(f + 1) * G), x));
                a2 = _mm_sub_epi16(a2, _mm_cmpgt_epi16(_mm_load_si128(t + (size_t)(f + 2) * G), x));
                a3 = _mm_sub_epi16(a3, _mm_cmpgt_epi16(_mm_load_si128(t + (size_t)(f + 3) * G), x));
        }
        for (; f < n; f++)
                a0 = _mm_sub_epi16(a0, _mm_cmpgt_epi16(_mm_load_si128(t + (size_t)f * G), x));
        return _mm_add_epi16(_mm_add_epi16(a0, a1), _mm_add_epi16(a2, a3));
}

static void *median_worker(void *userdata) {
        median_job *j = userdata;
        const int n = j->n;
        const __m128i bias = _mm_set1_epi16((short)0x8000), one = _mm_set1_epi16(1);
        const __m128i top = _mm_set1_epi16(0x7fff), vn = _mm_set1_epi16((short)n);
        __m128i *tile = NULL;

        if (j->begin >= j->end)
                return NULL;
        tile = aligned_alloc(64, (size_t)n * G * sizeof(__m128i));
        if (!tile) {
                j->r = -ENOMEM;
                return NULL;
        }

        for (size_t e0 = j->begin; e0 < j->end; e0 += TILE) {
                int m = (int)(j->end - e0 < TILE ? j->end - e0 : TILE);
                __m128i zeros[G], lo[G], hi[G];
                uint16_t pad[TILE];

                for (int g = 0; g < G; g++) {
                        zeros[g] = _mm_setzero_si128();
                        lo[g] = top;                    /* signed min of the biased samples */
                        hi[g] = bias;                   /* signed max */
                }
                /* Copy the tile, biased, and take per-lane count, min and max. */
                for (int f = 0; f < n; f++) {
                        __m128i *row = tile + (size_t)f * G;
                        if (j->bytes) {
                                const uint8_t *src = (const uint8_t *)j->frames[f] + e0;
                                uint8_t tmp[TILE];
                                if (e0 + (PREFETCH_TILES + 1) * TILE <= j->end)
                                        _mm_prefetch((const char *)(src + PREFETCH_TILES * TILE), _MM_HINT_T0);
                                if (m < TILE) {
                                        memset(tmp, 0, sizeof(tmp));
                                        memcpy(tmp, src, m);
                                        src = tmp;
                                }
                                for (int g = 0; g < G; g++) {
                                        __m128i v = _mm_loadl_epi64((const __m128i *)(src + 8 * g));
                                        v = _mm_xor_si128(_mm_unpacklo_epi8(v, _mm_setzero_si128()), bias);
                                        _mm_store_si128(row + g, v);
                                        lo[g] = _mm_min_epi16(lo[g], v);
                                        hi[g] = _mm_max_epi16(hi[g], v);
                                }
                        } else {
                                const uint16_t *src = (const uint16_t *)j->frames[f] + e0;
                                /* 200 streams are more than the hardware prefetcher follows:
                                 * ask for this frame's lines PREFETCH_TILES tiles ahead. */
                                if (e0 + (PREFETCH_TILES + 1) * TILE <= j->end) {
                                        _mm_prefetch((const char *)(src + PREFETCH_TILES * TILE), _MM_HINT_T0);
                                        _mm_prefetch((const char *)(src + PREFETCH_TILES * TILE + 32), _MM_HINT_T0);
                                }
                                if (m < TILE) {
                                        memset(pad, 0, sizeof(pad));
                                        memcpy(pad, src, (size_t)m * sizeof(*src));
                                        src = pad;
                                }
                                for (int g = 0; g < G; g++) {
                                        __m128i v = _mm_loadu_si128((const __m128i *)(src + 8 * g));
                                        __m128i vb = _mm_xor_si128(v, bias);
                                        /* (v − 1)^0x8000: 0 becomes 0x7fff, above every sample */
                                        __m128i x = _mm_sub_epi16(vb, one);
                                        _mm_store_si128(row + g, x);
                                        zeros[g] = _mm_sub_epi16(zeros[g], _mm_cmpeq_epi16(v, _mm_setzero_si128()));
                                        lo[g] = _mm_min_epi16(lo[g], x);
                                        hi[g] = _mm_max_epi16(hi[g], vb);
                                }
                        }
                }

                for (int g = 0; g < G && g * 8 < m; g++) {
                        const __m128i *col = tile + g;
                        __m128i cnt = _mm_sub_epi16(vn, zeros[g]);
                        __m128i l = lo[g], h = j->bytes ? hi[g] : _mm_sub_epi16(hi[g], one);
                        /* A lane without samples has l = 0x7fff > h; make it an empty search. */
                        h = _mm_max_epi16(h, l);
                        __m128i k1 = _mm_srli_epi16(_mm_sub_epi16(cnt, one), 1);
                        __m128i k2 = _mm_srli_epi16(cnt, 1);
                        __m128i thr1 = _mm_sub_epi16(vn, k1), thr2 = _mm_sub_epi16(vn, k2);
                        uint16_t range[8];
                        unsigned widest = 0;

                        _mm_storeu_si128((__m128i *)range, _mm_sub_epi16(h, l));
                        for (int k = 0; k < 8; k++)
                                widest = range[k] > widest ? range[k] : widest;
                        int steps = widest ? 32 - __builtin_clz(widest) : 0;

                        /* Smallest t with count(<= t) > k1, i.e. count(> t) < n − k1. */
                        for (int it = 0; it < steps; it++) {
                                __m128i mid = _mm_add_epi16(l, _mm_srli_epi16(_mm_sub_epi16(h, l), 1));
                                __m128i le = _mm_cmpgt_epi16(thr1, count_gt(col, n, mid));
                                h = select_si128(le, mid, h);
                                l = select_si128(le, l, _mm_add_epi16(mid, one));
                        }
                        /* The k2-th: the same value if more than k2 samples are <= it, else the
                         * smallest sample above it. */
                        __m128i a = l, gt_count = _mm_setzero_si128(), next = top;
                        for (int f = 0; f < n; f++) {
                                __m128i x = _mm_load_si128(col + (size_t)f * G);
                                __m128i gt = _mm_cmpgt_epi16(x, a);
                                gt_count = _mm_sub_epi16(gt_count, gt);
                                next = _mm_min_epi16(next, select_si128(gt, x, top));
                        }
                        __m128i b = select_si128(_mm_cmpgt_epi16(thr2, gt_count), a, next);

                        uint16_t va[8], vb[8], vc[8];
                        _mm_storeu_si128((__m128i *)va, _mm_xor_si128(a, bias));
                        _mm_storeu_si128((__m128i *)vb, _mm_xor_si128(b, bias));
                        _mm_storeu_si128((__m128i *)vc, cnt);
                        for (int k = 0; k < 8 && g * 8 + k < m; k++) {
                                uint32_t s = 0;
                                if (vc[k] > 0)
                                        s = j->bytes ? (uint32_t)va[k] + vb[k] : (uint32_t)va[k] + vb[k] + 2;
                                store_result(j, e0 + g * 8 + k, vc[k], s);
                        }
                }
        }
        free(tile);
        return NULL;
}

/* The colour median with n <= 255 frames: the same search on 16 byte lanes per vector,
 * counts in bytes. Unsigned order by xor 0x80 and a signed compare; the raw bytes give
 * min, max and the midpoints (SSE2 has unsigned byte min/max and average, no byte shift). */
#define G8 (TILE / 16)

static inline __m128i count_gt_u8(const __m128i *t, int n, __m128i xb) {
        __m128i a0 = _mm_setzero_si128(), a1 = a0, a2 = a0, a3 = a0;
        int f = 0;
        for (; f + 4 <= n; f += 4) {
                a0 = _mm_sub_epi8(a0, _mm_cmpgt_epi8(_mm_load_si128(t + (size_t)f * G8), xb));
                a1 = _mm_sub_epi8(a1, _mm_cmpgt_epi8(_mm_load_si128(t + (size_t)(f + 1) * G8), xb));
                a2 = _mm_sub_epi8(a2, _mm_cmpgt_epi8(_mm_load_si128(t + (size_t)(f + 2) * G8), xb));
                a3 = _mm_sub_epi8(a3, _mm_cmpgt_epi8(_mm_load_si128(t + (size_t)(f + 3) * G8), xb));
        }
        for (; f < n; f++)
                a0 = _mm_sub_epi8(a0, _mm_cmpgt_epi8(_mm_load_si128(t + (size_t)f * G8), xb));
        return _mm_add_epi8(_mm_add_epi8(a0, a1), _mm_add_epi8(a2, a3));
}

static void *median_worker_u8(void *userdata) {
        median_job *j = userdata;
        const int n = j->n;
        const __m128i b8 = _mm_set1_epi8((char)0x80), ones = _mm_set1_epi8((char)0xff);
        const __m128i low7 = _mm_set1_epi8(0x7f), one8 = _mm_set1_epi8(1);
        __m128i *tile = NULL;

        if (j->begin >= j->end)
                return NULL;
        tile = aligned_alloc(64, (size_t)n * G8 * sizeof(__m128i));
        if (!tile) {
                j->r = -ENOMEM;
                return NULL;
        }
        /* Ranks: k1 = (n − 1)/2, k2 = n/2; count(> t) < n − k  ⇔  count(<= t) > k. */
        const __m128i thr1 = _mm_xor_si128(_mm_set1_epi8((char)(n - (n - 1) / 2)), b8);
        const __m128i thr2 = _mm_xor_si128(_mm_set1_epi8((char)(n - n / 2)), b8);

        for (size_t e0 = j->begin; e0 < j->end; e0 += TILE) {
                int m = (int)(j->end - e0 < TILE ? j->end - e0 : TILE);
                __m128i lo[G8], hi[G8];

                for (int g = 0; g < G8; g++) {
                        lo[g] = ones;
                        hi[g] = _mm_setzero_si128();
                }
                for (int f = 0; f < n; f++) {
                        const uint8_t *src = (const uint8_t *)j->frames[f] + e0;
                        uint8_t tmp[TILE];
                        if (e0 + (PREFETCH_TILES + 1) * TILE <= j->end)
                                _mm_prefetch((const char *)(src + PREFETCH_TILES * TILE), _MM_HINT_T0);
                        if (m < TILE) {
                                memset(tmp, 0, sizeof(tmp));
                                memcpy(tmp, src, m);
                                src = tmp;
                        }
                        for (int g = 0; g < G8; g++) {
                                __m128i v = _mm_loadu_si128((const __m128i *)(src + 16 * g));
                                _mm_store_si128(tile + (size_t)f * G8 + g, _mm_xor_si128(v, b8));
                                lo[g] = _mm_min_epu8(lo[g], v);
                                hi[g] = _mm_max_epu8(hi[g], v);
                        }
                }
                for (int g = 0; g < G8 && g * 16 < m; g++) {
                        const __m128i *col = tile + g;
                        __m128i l = lo[g], h = hi[g];
                        uint8_t range[16];
                        unsigned widest = 0;

                        _mm_storeu_si128((__m128i *)range, _mm_sub_epi8(h, l));
                        for (int k = 0; k < 16; k++)
                                widest = range[k] > widest ? range[k] : widest;
                        int steps = widest ? 32 - __builtin_clz(widest) : 0;
                        for (int it = 0; it < steps; it++) {
                                /* floor((l + h)/2) without overflow or a byte shift */
                                __m128i mid = _mm_add_epi8(_mm_and_si128(l, h),
                                                           _mm_and_si128(_mm_srli_epi16(_mm_xor_si128(l, h), 1), low7));
                                __m128i gt = count_gt_u8(col, n, _mm_xor_si128(mid, b8));
                                __m128i le = _mm_cmpgt_epi8(thr1, _mm_xor_si128(gt, b8));
                                h = select_si128(le, mid, h);
                                l = select_si128(le, l, _mm_add_epi8(mid, one8));
                        }
                        __m128i a = l, ab = _mm_xor_si128(a, b8), gt_count = _mm_setzero_si128(), next = ones;
                        for (int f = 0; f < n; f++) {
                                __m128i x = _mm_load_si128(col + (size_t)f * G8);
                                __m128i gt = _mm_cmpgt_epi8(x, ab);
                                gt_count = _mm_sub_epi8(gt_count, gt);
                                next = _mm_min_epu8(next, select_si128(gt, _mm_xor_si128(x, b8), ones));
                        }
                        __m128i b = select_si128(_mm_cmpgt_epi8(thr2, _mm_xor_si128(gt_count, b8)), a, next);

                        uint8_t va[16], vb[16];
                        _mm_storeu_si128((__m128i *)va, a);
                        _mm_storeu_si128((__m128i *)vb, b);
                        for (int k = 0; k < 16 && g * 16 + k < m; k++)
                                store_result(j, e0 + g * 16 + k, n, (uint32_t)va[k] + vb[k]);
                }
        }
        free(tile);
        return NULL;
}

#else /* !MEDIAN_SIMD */

static void *median_worker(void *userdata) {
        median_job *j = userdata;
        const int n = j->n;
        uint16_t *buf = NULL, *hist = NULL;
        int *cnt = NULL;

        if (j->begin >= j->end)
                return NULL;
        buf = malloc((size_t)TILE * (n > 0 ? n : 1) * sizeof(*buf));
        hist = calloc(HIST_BINS + 1, sizeof(*hist));
        cnt = malloc(TILE * sizeof(*cnt));
        if (!buf || !hist || !cnt) {
                j->r = -ENOMEM;
                goto finish;
        }

        for (size_t e0 = j->begin; e0 < j->end; e0 += TILE) {
                int m = (int)(j->end - e0 < TILE ? j->end - e0 : TILE);

                if (j->bytes) {
                        for (int f = 0; f < n; f++) {
                                const uint8_t *src = (const uint8_t *)j->frames[f] + e0;
                                uint16_t *dst = buf + f;
                                for (int k = 0; k < m; k++)
                                        dst[(size_t)k * n] = src[k];
                        }
                        for (int k = 0; k < m; k++)
                                cnt[k] = n;
                } else if (j->ignore_zero) {
                        memset(cnt, 0, (size_t)m * sizeof(*cnt));
                        for (int f = 0; f < n; f++) {
                                const uint16_t *src = (const uint16_t *)j->frames[f] + e0;
                                for (int k = 0; k < m; k++) {
                                        uint16_t v = src[k];
                                        /* always store, advance only for a sample: no branch */
                                        buf[(size_t)k * n + cnt[k]] = v;
                                        cnt[k] += v != 0;
                                }
                        }
                } else {
                        for (int f = 0; f < n; f++) {
                                const uint16_t *src = (const uint16_t *)j->frames[f] + e0;
                                for (int k = 0; k < m; k++)
                                        buf[(size_t)k * n + f] = src[k];
                        }
                        for (int k = 0; k < m; k++)
                                cnt[k] = n;
                }

                for (int k = 0; k < m; k++)
                        store_result(j, e0 + k, cnt[k], cnt[k] > 0 ? middle_sum(buf + (size_t)k * n, cnt[k], hist) : 0);
        }

finish:
        free(buf);
        free(hist);
        free(cnt);
        return NULL;
}

#endif /* MEDIAN_SIMD */

/* Splits [0, total) into one contiguous range per thread (whole rows when the caller's
 * elements are rows of pixels) and runs the workers. */
static int median_run(void *(*worker)(void *), median_job *proto, size_t total, int threads) {
        int nt = rsd__threads_resolve(threads);
        median_job *jobs;
        size_t per;
        int r = 0;

        if (total == 0)
                return 0;
        /* No point in a thread for less than a few tiles. */
        if ((size_t)nt * TILE * 4 > total)
                nt = (int)(total / (TILE * 4)) > 0 ? (int)(total / (TILE * 4)) : 1;
        jobs = calloc(nt, sizeof(*jobs));
        if (!jobs)
                return -ENOMEM;
        per = (total + nt - 1) / nt;
        per = (per + TILE - 1) / TILE * TILE;
        for (int i = 0; i < nt; i++) {
                jobs[i] = *proto;
                jobs[i].begin = RSD_MIN((size_t)i * per, total);
                jobs[i].end = RSD_MIN((size_t)(i + 1) * per, total);
                jobs[i].r = 0;
        }
        rsd__parallel_run(worker, jobs, sizeof(*jobs), nt);
        for (int i = 0; i < nt; i++)
                if (jobs[i].r < 0)
                        r = jobs[i].r;
        free(jobs);
        return r;
}

int rsd_depth_median(const uint16_t *const *frames, int n, int width, int height, int threads,
                     float *ret_median, uint16_t *ret_count) {
        int r;

        if (!ret_median || n < 0 || n > RSD_CONSOLIDATE_MAX_FRAMES || (n > 0 && !frames))
                return -EINVAL;
        r = rsd__check_shape(width, height);
        if (r < 0)
                return r;
        for (int f = 0; f < n; f++)
                if (!frames[f])
                        return -EINVAL;

        size_t npx = (size_t)width * height;
        if (n == 0) {
                memset(ret_median, 0, npx * sizeof(*ret_median));
                if (ret_count)
                        memset(ret_count, 0, npx * sizeof(*ret_count));
                return 0;
        }
        median_job proto = {
                .frames = (const void *const *)frames,
                .n = n,
                .ignore_zero = true,
                .out_median = ret_median,
                .out_count = ret_count,
        };
        return median_run(median_worker, &proto, npx, threads);
}

/* The median of n uint8 frames of `per_px` interleaved channels, element by element. */
static int bytes_median(const uint8_t *const *frames, int n, int width, int height, int per_px, int threads,
                        uint8_t *ret_median, uint16_t *ret_median2) {
        int r;

        if (!frames || !ret_median || n < 1 || n > RSD_CONSOLIDATE_MAX_FRAMES)
                return -EINVAL;
        r = rsd__check_shape(width, height);
        if (r < 0)
                return r;
        for (int f = 0; f < n; f++)
                if (!frames[f])
                        return -EINVAL;

        /* Channels are independent: treat the packed frame as per_px·w·h elements. */
        median_job proto = {
                .frames = (const void *const *)frames,
                .n = n,
                .bytes = true,
                .out_u8 = ret_median,
                .out_sum2 = ret_median2,
        };
        size_t total = (size_t)width * height * per_px;
#if MEDIAN_SIMD
        if (n <= 255)
                return median_run(median_worker_u8, &proto, total, threads);
#endif
        return median_run(median_worker, &proto, total, threads);
}

int rsd_color_median(const uint8_t *const *frames, int n, int width, int height, int threads,
                     uint8_t *ret_median, uint16_t *ret_median2) {
        return bytes_median(frames, n, width, height, 3, threads, ret_median, ret_median2);
}

int rsd_gray_median(const uint8_t *const *frames, int n, int width, int height, int threads, uint8_t *ret_median) {
        return bytes_median(frames, n, width, height, 1, threads, ret_median, NULL);
}
