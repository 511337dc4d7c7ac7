/* The consolidation pipeline and its small steps; the medians are in median.c, the
 * cross-bilateral fill in cbf.c, the OpenCV calls in daemon/image/image.cpp. */
#include "daemon/consolidate/consolidate.h"

#include <errno.h>
#include <math.h>
#include <pthread.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "common/util.h"
#include "daemon/consolidate/consolidate-internal.h"
#include "daemon/image/image.h"

#ifdef __SSE2__
#include <emmintrin.h>
#endif

static const char *const frame_verdict_table[_RSD_FRAME_VERDICT_MAX] = {
        [RSD_FRAME_KEPT] = "kept",
        [RSD_FRAME_MOTION] = "motion",
};

static const char *const scene_verdict_table[_RSD_SCENE_VERDICT_MAX] = {
        [RSD_SCENE_OK] = "ok",
        [RSD_SCENE_TOO_FEW_FRAMES] = "too-few-frames",
};

static const char *const stage_table[_RSD_STAGE_MAX] = {
        [RSD_STAGE_COLOR_MEDIAN] = "color-median",
        [RSD_STAGE_MOTION] = "motion",
        [RSD_STAGE_COLOR_MEDIAN_KEPT] = "color-median-kept",
        [RSD_STAGE_DEPTH_MEDIAN] = "depth-median",
        [RSD_STAGE_SPECKLE] = "speckle",
        [RSD_STAGE_HOLE_FILL] = "hole-fill",
        [RSD_STAGE_MEDIAN_FILTER] = "median-filter",
        [RSD_STAGE_NOISE] = "noise",
};

/* Where each stage starts on the progress bar, roughly by its share of the run time. */
static const double stage_start[_RSD_STAGE_MAX + 1] = {
        [RSD_STAGE_COLOR_MEDIAN] = 0.00,
        [RSD_STAGE_MOTION] = 0.15,
        [RSD_STAGE_COLOR_MEDIAN_KEPT] = 0.25,
        [RSD_STAGE_DEPTH_MEDIAN] = 0.35,
        [RSD_STAGE_SPECKLE] = 0.65,
        [RSD_STAGE_HOLE_FILL] = 0.67,
        [RSD_STAGE_MEDIAN_FILTER] = 0.72,
        [RSD_STAGE_NOISE] = 0.75,
        [_RSD_STAGE_MAX] = 1.00,
};

const char *rsd_frame_verdict_to_string(rsd_frame_verdict v) {
        return v >= 0 && v < _RSD_FRAME_VERDICT_MAX ? frame_verdict_table[v] : NULL;
}

const char *rsd_scene_verdict_to_string(rsd_scene_verdict v) {
        return v >= 0 && v < _RSD_SCENE_VERDICT_MAX ? scene_verdict_table[v] : NULL;
}

const char *rsd_consolidate_stage_to_string(rsd_consolidate_stage s) {
        return s >= 0 && s < _RSD_STAGE_MAX ? stage_table[s] : NULL;
}

/* ---- Internal helpers ------------------------------------------------------------------ */

int rsd__threads_resolve(int threads) {
        if (threads <= 0) {
                long n = sysconf(_SC_NPROCESSORS_ONLN);
                threads = n > 0 ? (int)RSD_MIN(n, (long)RSD_CONSOLIDATE_MAX_THREADS) : 1;
        }
        return RSD_MIN(threads, RSD_CONSOLIDATE_MAX_THREADS);
}

void rsd__parallel_run(void *(*fn)(void *), void *jobs, size_t job_size, int n_jobs) {
        pthread_t tid[RSD_CONSOLIDATE_MAX_THREADS];
        bool started[RSD_CONSOLIDATE_MAX_THREADS] = {};

        n_jobs = RSD_MIN(n_jobs, RSD_CONSOLIDATE_MAX_THREADS);
        for (int i = 1; i < n_jobs; i++)
                started[i] = pthread_create(&tid[i], NULL, fn, (char *)jobs + i * job_size) == 0;
        if (n_jobs > 0)
                fn(jobs);
        for (int i = 1; i < n_jobs; i++) {
                if (started[i])
                        pthread_join(tid[i], NULL);
                else
                        fn((char *)jobs + i * job_size);
        }
}

int rsd__check_shape(int width, int height) {
        if (width <= 0 || height <= 0 || (int64_t)width * height > RSD_CONSOLIDATE_MAX_PIXELS)
                return -EINVAL;
        return 0;
}

/* ---- Parameters ------------------------------------------------------------------------ */

void rsd_consolidate_params_init(rsd_consolidate_params *p) {
        static const double sigma_s[3] = { 12, 5, 8 }, sigma_r[3] = { 0.2, 0.08, 0.02 };

        *p = (rsd_consolidate_params) {
                .motion_threshold = 102,
                .motion_max_fraction = 0.0002,
                .recompute_color_median = true,
                .scene_min_kept = 50,
                .scene_ref_frames = 200,
                .continue_if_rejected = false,
                .close_diameter = 15,
                .fill_holes = true,
                .cbf_n_scales = 3,
                .cbf_radius = 5,
                .final_median_ksize = 5,
                .max_depth_m = 10,
                .noise_scale_m = 10,
                .threads = 2,
        };
        for (int s = 0; s < 3; s++) {
                p->cbf_sigma_s[s] = sigma_s[s];
                p->cbf_sigma_r[s] = sigma_r[s];
        }
}

int rsd_consolidate_params_check(const rsd_consolidate_params *p) {
        if (!p)
                return -EINVAL;
        if (!(p->motion_threshold >= 0 && p->motion_threshold <= 255) ||
            !(p->motion_max_fraction >= 0 && p->motion_max_fraction <= 1))
                return -EINVAL;
        if (p->scene_min_kept < 0 || p->scene_ref_frames < 1 ||
            p->scene_min_kept > RSD_CONSOLIDATE_MAX_FRAMES ||
            p->scene_ref_frames > RSD_CONSOLIDATE_MAX_FRAMES)
                return -EINVAL;
        if (p->close_diameter < 0 || p->close_diameter > 1023)
                return -EINVAL;
        if (p->cbf_n_scales < 1 || p->cbf_n_scales > RSD_CBF_MAX_SCALES || p->cbf_radius < 0 ||
            p->cbf_radius > 64)
                return -EINVAL;
        for (int s = 0; s < p->cbf_n_scales; s++)
                if (!(p->cbf_sigma_s[s] > 0 && p->cbf_sigma_s[s] < 1e6) ||
                    !(p->cbf_sigma_r[s] > 0 && p->cbf_sigma_r[s] < 1e6))
                        return -EINVAL;
        if (p->final_median_ksize != 0 && p->final_median_ksize != 1 &&
            p->final_median_ksize != 3 && p->final_median_ksize != 5)
                return -EINVAL;
        if (!(p->max_depth_m > 0 && p->max_depth_m < 1e6) ||
            !(p->noise_scale_m > 0 && p->noise_scale_m < 1e6))
                return -EINVAL;
        if (p->threads < 0 || p->threads > RSD_CONSOLIDATE_MAX_THREADS)
                return -EINVAL;
        return 0;
}

/* ---- Step 2: motion and lighting ------------------------------------------------------- */

typedef struct motion_job {
        const uint8_t *const *frames;
        const uint16_t *median2;
        size_t npx;
        int first, last;        /* frame range */
        int threshold6;         /* in units of 1/6: sum over channels of |2·frame − median2| */
        int64_t *moving;
        int r;
} motion_job;

/* Pixels per chunk of the motion count: the chunk's |2·frame − median2| (uint16) stays in L1. */
#define MOTION_CHUNK 1024

/* Moving pixels of one frame: Σ_c |2·f − m2| >= threshold6. tmp holds 3·MOTION_CHUNK + 8. */
static int64_t motion_count(const uint8_t *rgb, const uint16_t *m2, size_t npx, int threshold6, int16_t *tmp) {
        int64_t moving = 0;

        for (size_t p0 = 0; p0 < npx; p0 += MOTION_CHUNK) {
                size_t np = RSD_MIN((size_t)MOTION_CHUNK, npx - p0), ne = 3 * np, e = 0, p = 0;
                const uint8_t *a = rgb + 3 * p0;
                const uint16_t *b = m2 + 3 * p0;
#ifdef __SSE2__
                /* Per element |2f − m2| in 16-bit lanes (|·| <= 510), then per pixel the sum of
                 * its three: lanes at 3·pixel of three consecutive sums, 8 pixels a round. */
                for (; e + 16 <= ne; e += 16) {
                        __m128i v = _mm_loadu_si128((const __m128i *)(a + e)), z = _mm_setzero_si128();
                        __m128i lo = _mm_unpacklo_epi8(v, z), hi = _mm_unpackhi_epi8(v, z);
                        __m128i mlo = _mm_loadu_si128((const __m128i *)(b + e));
                        __m128i mhi = _mm_loadu_si128((const __m128i *)(b + e + 8));
                        lo = _mm_add_epi16(lo, lo);
                        hi = _mm_add_epi16(hi, hi);
                        _mm_storeu_si128((__m128i *)(tmp + e),
                                         _mm_max_epi16(_mm_sub_epi16(lo, mlo), _mm_sub_epi16(mlo, lo)));
                        _mm_storeu_si128((__m128i *)(tmp + e + 8),
                                         _mm_max_epi16(_mm_sub_epi16(hi, mhi), _mm_sub_epi16(mhi, hi)));
                }
#endif
                for (; e < ne; e++)
                        tmp[e] = (int16_t)abs(2 * a[e] - b[e]);
#ifdef __SSE2__
                const __m128i thr = _mm_set1_epi16((short)(threshold6 - 1));
                const __m128i m0 = _mm_setr_epi16(-1, 0, 0, -1, 0, 0, -1, 0);
                const __m128i m1 = _mm_setr_epi16(0, -1, 0, 0, -1, 0, 0, -1);
                const __m128i m2v = _mm_setr_epi16(0, 0, -1, 0, 0, -1, 0, 0);
                __m128i acc = _mm_setzero_si128();
                for (; p + 8 <= np; p += 8) {
                        const int16_t *t = tmp + 3 * p;
                        __m128i s0 = _mm_add_epi16(_mm_add_epi16(_mm_loadu_si128((const __m128i *)t),
                                                                 _mm_loadu_si128((const __m128i *)(t + 1))),
                                                   _mm_loadu_si128((const __m128i *)(t + 2)));
                        __m128i s1 = _mm_add_epi16(_mm_add_epi16(_mm_loadu_si128((const __m128i *)(t + 8)),
                                                                 _mm_loadu_si128((const __m128i *)(t + 9))),
                                                   _mm_loadu_si128((const __m128i *)(t + 10)));
                        __m128i s2 = _mm_add_epi16(_mm_add_epi16(_mm_loadu_si128((const __m128i *)(t + 16)),
                                                                 _mm_loadu_si128((const __m128i *)(t + 17))),
                                                   _mm_loadu_si128((const __m128i *)(t + 18)));
                        acc = _mm_sub_epi16(acc, _mm_and_si128(_mm_cmpgt_epi16(s0, thr), m0));
                        acc = _mm_sub_epi16(acc, _mm_and_si128(_mm_cmpgt_epi16(s1, thr), m1));
                        acc = _mm_sub_epi16(acc, _mm_and_si128(_mm_cmpgt_epi16(s2, thr), m2v));
                }
                uint16_t lanes[8];
                _mm_storeu_si128((__m128i *)lanes, acc);
                for (int k = 0; k < 8; k++)
                        moving += lanes[k];
#endif
                for (; p < np; p++)
                        moving += tmp[3 * p] + tmp[3 * p + 1] + tmp[3 * p + 2] >= threshold6;
        }
        return moving;
}

static void *motion_worker(void *userdata) {
        motion_job *j = userdata;
        int16_t *tmp = calloc(3 * MOTION_CHUNK + 8, sizeof(*tmp));   /* padding read, unused */

        if (!tmp) {
                j->r = -ENOMEM;
                return NULL;
        }
        for (int f = j->first; f < j->last; f++)
                j->moving[f] = motion_count(j->frames[f], j->median2, j->npx, j->threshold6, tmp);
        free(tmp);
        return NULL;
}

int rsd_motion_scores(const uint8_t *const *frames, int n, int width, int height,
                      const uint16_t *median2, const rsd_consolidate_params *p,
                      rsd_frame_score *ret_scores) {
        int64_t *moving;
        motion_job jobs[RSD_CONSOLIDATE_MAX_THREADS];
        int r, nt;

        if (!frames || !median2 || !p || !ret_scores || n < 0 || n > RSD_CONSOLIDATE_MAX_FRAMES)
                return -EINVAL;
        r = rsd__check_shape(width, height);
        if (r < 0)
                return r;
        for (int f = 0; f < n; f++)
                if (!frames[f])
                        return -EINVAL;
        if (n == 0)
                return 0;
        moving = calloc(n, sizeof(*moving));
        if (!moving)
                return -ENOMEM;

        /* mean_c |f − m| >= t  ⇔  Σ_c |2f − 2m| >= 6t, and the left side is an integer: exact
         * against the even-count median's .5 without floating point per pixel. */
        int threshold6 = (int)ceil(6.0 * p->motion_threshold - 1e-9);
        nt = RSD_MIN(rsd__threads_resolve(p->threads), n);
        for (int i = 0; i < nt; i++)
                jobs[i] = (motion_job) {
                        .frames = frames,
                        .median2 = median2,
                        .npx = (size_t)width * height,
                        .first = (int)((int64_t)n * i / nt),
                        .last = (int)((int64_t)n * (i + 1) / nt),
                        .threshold6 = threshold6,
                        .moving = moving,
                };
        rsd__parallel_run(motion_worker, jobs, sizeof(jobs[0]), nt);
        for (int i = 0; i < nt; i++)
                if (jobs[i].r < 0) {
                        free(moving);
                        return jobs[i].r;
                }

        double npx = (double)width * height;
        for (int f = 0; f < n; f++) {
                double fr = moving[f] / npx;
                ret_scores[f] = (rsd_frame_score) {
                        .moving_pixels = moving[f],
                        .motion_fraction = fr,
                        .verdict = fr > p->motion_max_fraction ? RSD_FRAME_MOTION : RSD_FRAME_KEPT,
                };
        }
        free(moving);
        return 0;
}

/* ---- Step 3 ------------------------------------------------------------------------------ */

rsd_scene_verdict rsd_scene_check(int n_frames, int n_kept, const rsd_consolidate_params *p) {
        if (!p || n_frames < 0 || n_kept < 0 || n_kept > n_frames)
                return _RSD_SCENE_VERDICT_INVALID;
        if (n_kept == 0)
                return RSD_SCENE_TOO_FEW_FRAMES;
        /* kept <= min·n/ref, in integers so that 50 of 200 is exactly the limit */
        if ((int64_t)n_kept * p->scene_ref_frames <= (int64_t)p->scene_min_kept * n_frames)
                return RSD_SCENE_TOO_FEW_FRAMES;
        return RSD_SCENE_OK;
}

/* ---- Step 5 ------------------------------------------------------------------------------ */

int rsd_speckle_mask(const float *median, int width, int height, int diameter,
                     uint8_t *ret_closed) {
        int r;

        if (!median || !ret_closed || diameter < 0)
                return -EINVAL;
        r = rsd__check_shape(width, height);
        if (r < 0)
                return r;
        size_t npx = (size_t)width * height;
        for (size_t i = 0; i < npx; i++)
                ret_closed[i] = !(median[i] > 0);
        if (diameter <= 1)
                return 0;
        return rsd_image_close_disk(ret_closed, ret_closed, width, height, diameter);
}

/* ---- Step 7 ------------------------------------------------------------------------------ */

int rsd_proxy_finish(float *depth_m, int width, int height, const rsd_consolidate_params *p) {
        int r;

        if (!depth_m || !p)
                return -EINVAL;
        r = rsd__check_shape(width, height);
        if (r < 0)
                return r;
        if (p->final_median_ksize > 1) {
                r = rsd_image_median_blur_f32(depth_m, depth_m, width, height, p->final_median_ksize);
                if (r < 0)
                        return r;
        }
        float mx = (float)p->max_depth_m;
        size_t npx = (size_t)width * height;
        for (size_t i = 0; i < npx; i++) {
                float v = depth_m[i];
                depth_m[i] = !(v > 0) ? 0.0f : v > mx ? mx : v;
        }
        return 0;
}

/* ---- Step 8 ------------------------------------------------------------------------------ */

/* Pass 1 of the noise: residual = min(raw·scale, mx) − gt where raw != 0 and gt > 0,
 * dropout = raw == 0, and the sums over the valid pixels. ret_residual and ret_dropout may
 * be NULL (statistics only); invalid pixels get an unspecified residual. */
static void noise_pass1(const uint16_t *raw, const float *gt, size_t npx, float scale, float mx,
                        float *ret_residual, uint8_t *ret_dropout, rsd_noise_stats *st, double *ret_sum,
                        double *ret_sum2) {
        double sum = 0, sum2 = 0;
        int64_t nv = 0, nd = 0;
        size_t i = 0;

#ifdef __SSE2__
        const __m128i z = _mm_setzero_si128();
        const __m128 vs = _mm_set1_ps(scale), vmx = _mm_set1_ps(mx), zf = _mm_setzero_ps();
        /* Blocks of 4096 px: float lane sums stay precise, totals go to double. */
        while (i + 16 <= npx) {
                size_t stop = RSD_MIN(npx, i + 4096) & ~(size_t)15;
                if (stop <= i)
                        break;
                __m128 s1 = zf, s2 = zf;
                __m128i cv = z, cd = z;
                for (; i < stop; i += 16) {
                        __m128i v16a = _mm_loadu_si128((const __m128i *)(raw + i));
                        __m128i v16b = _mm_loadu_si128((const __m128i *)(raw + i + 8));
                        __m128i dra = _mm_cmpeq_epi16(v16a, z), drb = _mm_cmpeq_epi16(v16b, z);
                        if (ret_dropout)
                                _mm_storeu_si128((__m128i *)(ret_dropout + i),
                                                 _mm_and_si128(_mm_packs_epi16(dra, drb), _mm_set1_epi8(1)));
                        __m128i v32[4] = { _mm_unpacklo_epi16(v16a, z), _mm_unpackhi_epi16(v16a, z),
                                           _mm_unpacklo_epi16(v16b, z), _mm_unpackhi_epi16(v16b, z) };
                        for (int k = 0; k < 4; k++) {
                                __m128 g = _mm_loadu_ps(gt + i + 4 * k);
                                __m128 d = _mm_min_ps(_mm_mul_ps(_mm_cvtepi32_ps(v32[k]), vs), vmx);
                                __m128 res = _mm_sub_ps(d, g);
                                __m128i drop = _mm_cmpeq_epi32(v32[k], z);
                                __m128 ok = _mm_andnot_ps(_mm_castsi128_ps(drop), _mm_cmpgt_ps(g, zf));
                                if (ret_residual)
                                        _mm_storeu_ps(ret_residual + i + 4 * k, res);
                                res = _mm_and_ps(res, ok);
                                s1 = _mm_add_ps(s1, res);
                                s2 = _mm_add_ps(s2, _mm_mul_ps(res, res));
                                cv = _mm_sub_epi32(cv, _mm_castps_si128(ok));
                                cd = _mm_sub_epi32(cd, drop);
                        }
                }
                float f1[4], f2[4];
                int32_t c1[4], c2[4];
                _mm_storeu_ps(f1, s1);
                _mm_storeu_ps(f2, s2);
                _mm_storeu_si128((__m128i *)c1, cv);
                _mm_storeu_si128((__m128i *)c2, cd);
                for (int k = 0; k < 4; k++) {
                        sum += f1[k];
                        sum2 += f2[k];
                        nv += c1[k];
                        nd += c2[k];
                }
        }
#endif
        for (; i < npx; i++) {
                uint16_t v = raw[i];
                float g = gt[i], d = v * scale;
                float res = (d > mx ? mx : d) - g;
                bool drop = v == 0, ok = !drop && g > 0;
                if (ret_dropout)
                        ret_dropout[i] = drop;
                if (ret_residual)
                        ret_residual[i] = res;
                nd += drop;
                nv += ok;
                if (ok) {
                        sum += res;
                        sum2 += (double)res * res;
                }
        }
        st->n_valid = nv;
        st->n_dropout = nd;
        *ret_sum = sum;
        *ret_sum2 = sum2;
}

static void noise_finish_stats(rsd_noise_stats *st, double sum, double sum2) {
        if (st->n_valid > 0) {
                st->mean_m = sum / st->n_valid;
                st->rms_m = sqrt(sum2 / st->n_valid);
        }
}

int rsd_noise_compute(const uint16_t *raw, const float *proxy_gt, int width, int height,
                      double depth_scale, const rsd_consolidate_params *p, float *ret_residual,
                      uint8_t *ret_dropout, float *ret_scaled, rsd_noise_stats *ret_stats) {
        rsd_noise_stats st = {};
        double sum, sum2;
        int r;

        if (!raw || !proxy_gt || !p || !ret_residual || !ret_dropout || !(depth_scale > 0))
                return -EINVAL;
        r = rsd__check_shape(width, height);
        if (r < 0)
                return r;
        const size_t npx = (size_t)width * height;

        /* Raw depth is clipped to max_depth as the thesis clips depth and residual frames to
         * 10 m; the residual is only defined where raw and GT both have a value. */
        noise_pass1(raw, proxy_gt, npx, (float)depth_scale, (float)p->max_depth_m, ret_residual, ret_dropout, &st,
                    &sum, &sum2);
        noise_finish_stats(&st, sum, sum2);
        /* Dropout is represented by the mask alone: fill its residual with the frame's mean so
         * that the two kinds of noise are not confounded (§4.1.3). */
        const float mean = (float)st.mean_m;
        for (size_t i = 0; i < npx; i++) {
                float res = raw[i] != 0 && proxy_gt[i] > 0 ? ret_residual[i] : mean;
                ret_residual[i] = res;
                if (ret_scaled)
                        ret_scaled[i] = rsd_noise_scale(res, p->noise_scale_m);
        }
        if (ret_stats)
                *ret_stats = st;
        return 0;
}

/* Noise statistics of kept frames in parallel, when nobody wants the images. */
typedef struct noise_job {
        const rsd_consolidate_input *in;
        const rsd_consolidate_params *p;
        const float *gt;
        const int *frames;
        int first, last;
        rsd_frame_score *scores;
        int r;
} noise_job;

static void *noise_worker(void *userdata) {
        noise_job *j = userdata;
        size_t npx = (size_t)j->in->width * j->in->height;

        for (int k = j->first; k < j->last; k++) {
                int f = j->frames[k];
                rsd_noise_stats *st = &j->scores[f].noise;
                double sum, sum2;
                noise_pass1(j->in->depth[f], j->gt, npx, (float)j->in->depth_scale, (float)j->p->max_depth_m, NULL,
                            NULL, st, &sum, &sum2);
                noise_finish_stats(st, sum, sum2);
        }
        return NULL;
}

/* ---- The pipeline ------------------------------------------------------------------------ */

void rsd_consolidate_result_free(rsd_consolidate_result *r) {
        if (!r)
                return;
        free(r->frames);
        free(r->kept);
        free(r->color_median);
        free(r->gray);
        free(r->median);
        free(r->valid_count);
        free(r->median_valid);
        free(r->closed_mask);
        free(r->proxy_gt);
        free(r->pixel_class);
        memset(r, 0, sizeof(*r));
}

typedef struct run {
        rsd_consolidate_progress_fn progress;
        void *userdata;
        rsd_consolidate_result *res;
        rsd_consolidate_stage stage;
        uint64_t stage_t0;
} run;

/* Starts a stage: books the previous one's time, reports progress; -ECANCELED if asked. */
static int stage_begin(run *ru, rsd_consolidate_stage s) {
        uint64_t now = rsd_now_usec();
        if (ru->stage >= 0 && ru->stage < _RSD_STAGE_MAX)
                ru->res->stage_usec[ru->stage] += now - ru->stage_t0;
        ru->stage = s;
        ru->stage_t0 = now;
        if (s < _RSD_STAGE_MAX && ru->progress && ru->progress(stage_start[s], stage_table[s], ru->userdata))
                return -ECANCELED;
        return 0;
}

/* Progress within the current stage, fraction of it done. */
static int stage_progress(run *ru, double done) {
        double a = stage_start[ru->stage], b = stage_start[ru->stage + 1];
        if (ru->progress && ru->progress(a + (b - a) * done, stage_table[ru->stage], ru->userdata))
                return -ECANCELED;
        return 0;
}

static int check_input(const rsd_consolidate_input *in) {
        int r;

        if (!in || !in->depth || in->n_frames < 1 || in->n_frames > RSD_CONSOLIDATE_MAX_FRAMES ||
            !(in->depth_scale > 0 && in->depth_scale < 1e3))
                return -EINVAL;
        r = rsd__check_shape(in->width, in->height);
        if (r < 0)
                return r;
        for (int f = 0; f < in->n_frames; f++)
                if (!in->depth[f] || (in->color && !in->color[f]))
                        return -EINVAL;
        return 0;
}

static int consolidate_depth(const rsd_consolidate_input *in, const rsd_consolidate_params *p,
                             run *ru, rsd_consolidate_noise_fn noise, void *userdata) {
        rsd_consolidate_result *res = ru->res;
        const int w = in->width, h = in->height;
        const size_t npx = (size_t)w * h;
        const uint16_t **kept = NULL;
        float *residual = NULL, *scaled = NULL;
        uint8_t *filled = NULL, *dropout = NULL;
        int r;

        r = stage_begin(ru, RSD_STAGE_DEPTH_MEDIAN);
        if (r < 0)
                return r;
        kept = malloc(res->n_kept * sizeof(*kept));
        res->median = malloc(npx * sizeof(*res->median));
        res->valid_count = malloc(npx * sizeof(*res->valid_count));
        res->median_valid = malloc(npx);
        res->closed_mask = malloc(npx);
        res->proxy_gt = malloc(npx * sizeof(*res->proxy_gt));
        res->pixel_class = malloc(npx);
        filled = malloc(npx);
        if (!kept || !res->median || !res->valid_count || !res->median_valid ||
            !res->closed_mask || !res->proxy_gt || !res->pixel_class || !filled) {
                r = -ENOMEM;
                goto finish;
        }
        for (int k = 0; k < res->n_kept; k++)
                kept[k] = in->depth[res->kept[k]];
        r = rsd_depth_median(kept, res->n_kept, w, h, p->threads, res->median, res->valid_count);
        if (r < 0)
                goto finish;
        for (size_t i = 0; i < npx; i++)
                res->median_valid[i] = res->median[i] > 0;

        r = stage_begin(ru, RSD_STAGE_SPECKLE);
        if (r < 0)
                goto finish;
        r = rsd_speckle_mask(res->median, w, h, p->close_diameter, res->closed_mask);
        if (r < 0)
                goto finish;
        /* What survives the closing, in metres, is the fill's input. */
        float *gt = res->proxy_gt;
        for (size_t i = 0; i < npx; i++)
                gt[i] = res->closed_mask[i] ? 0.0f : (float)(res->median[i] * in->depth_scale);

        r = stage_begin(ru, RSD_STAGE_HOLE_FILL);
        if (r < 0)
                goto finish;
        if (p->fill_holes) {
                r = rsd_cbf_fill(gt, res->gray, w, h, p, gt, filled);
                if (r < 0)
                        goto finish;
        } else {
                /* Still honour "median >= max depth is a hole". */
                for (size_t i = 0; i < npx; i++)
                        if (gt[i] >= p->max_depth_m)
                                gt[i] = 0;
                memset(filled, 0, npx);
        }

        r = stage_begin(ru, RSD_STAGE_MEDIAN_FILTER);
        if (r < 0)
                goto finish;
        r = rsd_proxy_finish(gt, w, h, p);
        if (r < 0)
                goto finish;
        res->n_measured = res->n_filled = res->n_holes = 0;
        for (size_t i = 0; i < npx; i++) {
                bool measured = !res->closed_mask[i] && res->median[i] * in->depth_scale < p->max_depth_m;
                uint8_t c = !(gt[i] > 0) ? RSD_PIXEL_HOLE : measured ? RSD_PIXEL_MEASURED : RSD_PIXEL_FILLED;
                res->pixel_class[i] = c;
                res->n_measured += c == RSD_PIXEL_MEASURED;
                res->n_filled += c == RSD_PIXEL_FILLED;
                res->n_holes += c == RSD_PIXEL_HOLE;
        }

        r = stage_begin(ru, RSD_STAGE_NOISE);
        if (r < 0)
                goto finish;
        if (!noise) {
                noise_job jobs[RSD_CONSOLIDATE_MAX_THREADS];
                int nt = RSD_MIN(rsd__threads_resolve(p->threads), res->n_kept);
                for (int i = 0; i < nt; i++)
                        jobs[i] = (noise_job) {
                                .in = in, .p = p, .gt = gt, .frames = res->kept, .scores = res->frames,
                                .first = (int)((int64_t)res->n_kept * i / nt),
                                .last = (int)((int64_t)res->n_kept * (i + 1) / nt),
                        };
                rsd__parallel_run(noise_worker, jobs, sizeof(jobs[0]), nt);
                for (int i = 0; i < nt; i++)
                        if (jobs[i].r < 0) {
                                r = jobs[i].r;
                                goto finish;
                        }
        } else {
                /* In order, on this thread: the callback may write files. */
                residual = malloc(npx * sizeof(*residual));
                scaled = malloc(npx * sizeof(*scaled));
                dropout = malloc(npx);
                if (!residual || !dropout || !scaled) {
                        r = -ENOMEM;
                        goto finish;
                }
                for (int k = 0; k < res->n_kept; k++) {
                        int f = res->kept[k];
                        rsd_noise_frame nf = { .frame = f, .width = w, .height = h };
                        r = rsd_noise_compute(in->depth[f], gt, w, h, in->depth_scale, p, residual, dropout,
                                              scaled, &nf.stats);
                        if (r < 0)
                                goto finish;
                        res->frames[f].noise = nf.stats;
                        nf.residual = residual;
                        nf.dropout = dropout;
                        nf.scaled = scaled;
                        r = noise(&nf, userdata);
                        if (r != 0) {
                                r = r < 0 ? r : -r;
                                goto finish;
                        }
                        r = stage_progress(ru, (k + 1.0) / res->n_kept);
                        if (r < 0)
                                goto finish;
                }
        }
        res->complete = true;
        r = 0;

finish:
        free(kept);
        free(residual);
        free(scaled);
        free(filled);
        free(dropout);
        return r;
}

int rsd_consolidate(const rsd_consolidate_input *in, const rsd_consolidate_params *p,
                    rsd_consolidate_result *ret, rsd_consolidate_progress_fn progress,
                    rsd_consolidate_noise_fn noise, void *userdata) {
        rsd_consolidate_params defaults;
        rsd_consolidate_result res = {};
        run ru = { .progress = progress, .userdata = userdata, .res = &res, .stage = _RSD_STAGE_INVALID };
        uint16_t *median2 = NULL;
        const uint8_t **kept_color = NULL;
        int r;

        if (!ret)
                return -EINVAL;
        if (!p) {
                rsd_consolidate_params_init(&defaults);
                p = &defaults;
        }
        r = rsd_consolidate_params_check(p);
        if (r < 0)
                return r;
        r = check_input(in);
        if (r < 0)
                return r;

        const int n = in->n_frames, w = in->width, h = in->height;
        const size_t npx = (size_t)w * h;
        res.width = w;
        res.height = h;
        res.n_frames = n;
        res.frames = calloc(n, sizeof(*res.frames));
        res.kept = malloc(n * sizeof(*res.kept));
        if (!res.frames || !res.kept) {
                r = -ENOMEM;
                goto finish;
        }

        /* Steps 1–2. Every frame is scored against the median of all frames, once: a second
         * round against the kept-frame median could reject more, which neither thesis
         * version does. */
        if (in->color) {
                r = stage_begin(&ru, RSD_STAGE_COLOR_MEDIAN);
                if (r < 0)
                        goto finish;
                res.color_median = malloc(npx * 3);
                median2 = malloc(npx * 3 * sizeof(*median2));
                if (!res.color_median || !median2) {
                        r = -ENOMEM;
                        goto finish;
                }
                r = rsd_color_median(in->color, n, w, h, p->threads, res.color_median, median2);
                if (r < 0)
                        goto finish;
                r = stage_begin(&ru, RSD_STAGE_MOTION);
                if (r < 0)
                        goto finish;
                r = rsd_motion_scores(in->color, n, w, h, median2, p, res.frames);
                if (r < 0)
                        goto finish;
        } else
                for (int f = 0; f < n; f++)
                        res.frames[f].verdict = RSD_FRAME_KEPT;
        for (int f = 0; f < n; f++)
                if (res.frames[f].verdict == RSD_FRAME_KEPT)
                        res.kept[res.n_kept++] = f;

        /* Step 3. */
        res.scene = rsd_scene_check(n, res.n_kept, p);
        if (res.n_kept == 0 || (res.scene != RSD_SCENE_OK && !p->continue_if_rejected)) {
                r = stage_begin(&ru, _RSD_STAGE_MAX);
                goto done;
        }

        if (in->color) {
                /* The later thesis version: the colour median (output, guide) from the kept
                 * frames only; identical when nothing was rejected. */
                if (p->recompute_color_median && res.n_kept < n) {
                        r = stage_begin(&ru, RSD_STAGE_COLOR_MEDIAN_KEPT);
                        if (r < 0)
                                goto finish;
                        kept_color = malloc(res.n_kept * sizeof(*kept_color));
                        if (!kept_color) {
                                r = -ENOMEM;
                                goto finish;
                        }
                        for (int k = 0; k < res.n_kept; k++)
                                kept_color[k] = in->color[res.kept[k]];
                        r = rsd_color_median(kept_color, res.n_kept, w, h, p->threads, res.color_median, NULL);
                        if (r < 0)
                                goto finish;
                }
                res.gray = malloc(npx);
                if (!res.gray) {
                        r = -ENOMEM;
                        goto finish;
                }
                r = rsd_image_rgb_to_gray(res.color_median, res.gray, w, h);
                if (r < 0)
                        goto finish;
        }

        r = consolidate_depth(in, p, &ru, noise, userdata);
        if (r < 0)
                goto finish;
        r = stage_begin(&ru, _RSD_STAGE_MAX);
done:
        if (r < 0)
                goto finish;
        if (progress && progress(1.0, "done", userdata)) {
                r = -ECANCELED;
                goto finish;
        }
        *ret = res;
        memset(&res, 0, sizeof(res));
        r = 0;

finish:
        rsd_consolidate_result_free(&res);
        free(median2);
        free(kept_color);
        return r;
}
