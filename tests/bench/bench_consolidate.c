/* Benchmark of daemon/consolidate: generates a realistic static scene (depth 1–4 m, noise
 * growing with z², about 5% dropout, flying pixels at edges, a few frames with a moving
 * hand), times the C depth median and the whole consolidation, and reports peak memory.
 * With --out DIR it writes the stack and the C median for scripts/bench/consolidate, which
 * runs numpy's nanmedian on the same frames and compares.
 *
 * Usage: bench_consolidate [--width W] [--height H] [--frames N] [--threads T]
 *                          [--repeat R] [--seed S] [--out DIR] */
#include <errno.h>
#include <getopt.h>
#include <math.h>
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/resource.h>
#include <unistd.h>

#include "common/util.h"
#include "tests/bench/bench_common.h"
#include "daemon/consolidate/consolidate.h"

#define GAUSS_TABLE 65536

typedef struct bench {
        int w, h, n, threads, repeat;
        uint64_t seed;
        const char *out;
        uint16_t *depth;
        uint8_t *color;
        const uint16_t **dp;
        const uint8_t **cp;
} bench;

static double mb(double bytes) {
        return bytes / (1024.0 * 1024.0);
}

static double rss_now_bytes(void) {
        long pages = 0, resident = 0;
        FILE *f = fopen("/proc/self/statm", "re");
        if (f) {
                if (fscanf(f, "%ld %ld", &pages, &resident) != 2)
                        resident = 0;
                fclose(f);
        }
        return (double)resident * sysconf(_SC_PAGESIZE);
}

static double rss_peak_bytes(void) {
        struct rusage ru;
        getrusage(RUSAGE_SELF, &ru);
        return ru.ru_maxrss * 1024.0;
}

static double now_s(void) {
        return rsd_now_usec() / 1e6;
}

/* The static scene: z in metres, a base colour, and a dropout probability. */
static double scene_z(const bench *b, int x, int y) {
        double u = (double)x / b->w, v = (double)y / b->h;
        double z = 3.6 + 0.4 * u;                                       /* back wall */
        if (v > 0.6)
                z = fmin(z, 1.0 + (1.0 - v) / 0.4 * 2.8);               /* floor */
        if (u > 0.15 && u < 0.35 && v > 0.3 && v < 0.75)
                z = 1.6 + 0.3 * (u - 0.15);                             /* a box, slanted */
        if (u > 0.55 && u < 0.8 && v > 0.2 && v < 0.5)
                z = 2.4;                                                /* a shelf */
        double dx = (u - 0.47) * b->w, dy = (v - 0.72) * b->h, r = 0.07 * b->w;
        if (dx * dx + dy * dy < r * r)
                z = 1.1 - 0.1 * sqrt(1 - (dx * dx + dy * dy) / (r * r)); /* a ball */
        return z;
}

static void scene_color(const bench *b, int x, int y, uint8_t rgb[3]) {
        double u = (double)x / b->w, v = (double)y / b->h;
        int t = (int)(rsd_hash64((uint64_t)(x / 4) * 7919 + (uint64_t)(y / 4)) % 24); /* texture */
        int base[3] = { 150, 150, 140 };
        if (v > 0.6)
                base[0] = 120, base[1] = 90, base[2] = 60;
        if (u > 0.15 && u < 0.35 && v > 0.3 && v < 0.75)
                base[0] = 180, base[1] = 60, base[2] = 50;
        if (u > 0.55 && u < 0.8 && v > 0.2 && v < 0.5)
                base[0] = u < 0.63 ? 25 : 90, base[1] = u < 0.63 ? 25 : 110, base[2] = u < 0.63 ? 30 : 160;
        for (int c = 0; c < 3; c++)
                rgb[c] = (uint8_t)RSD_CLAMP(base[c] + t - 12, 0, 255);
}

static int generate(bench *b) {
        const size_t npx = (size_t)b->w * b->h;
        float *z = malloc(npx * sizeof(*z));
        uint16_t *pdrop = malloc(npx * sizeof(*pdrop)), *pfly = malloc(npx * sizeof(*pfly));
        float *zalt = malloc(npx * sizeof(*zalt));
        uint8_t *base = malloc(npx * 3);
        float *gauss = malloc(GAUSS_TABLE * sizeof(*gauss));
        rsd_rng g;
        double drop_sum = 0;

        b->depth = malloc((size_t)b->n * npx * sizeof(*b->depth));
        b->color = malloc((size_t)b->n * npx * 3);
        b->dp = malloc(b->n * sizeof(*b->dp));
        b->cp = malloc(b->n * sizeof(*b->cp));
        if (!z || !pdrop || !pfly || !zalt || !base || !gauss || !b->depth || !b->color || !b->dp || !b->cp)
                return -ENOMEM;
        rsd_rng_seed(&g, b->seed);
        for (int i = 0; i < GAUSS_TABLE; i++)   /* inverse CDF by sampling, sorted is not needed */
                gauss[i] = (float)rsd_rng_gauss(&g);

        for (int y = 0; y < b->h; y++)
                for (int x = 0; x < b->w; x++) {
                        size_t i = (size_t)y * b->w + x;
                        z[i] = (float)scene_z(b, x, y);
                        scene_color(b, x, y, base + 3 * i);
                }
        /* Dropout: 2% everywhere, 40% within 2 px of a depth edge (where half the returns
         * also fly to the other side), 30% on the dark part of the shelf. */
        for (int y = 0; y < b->h; y++)
                for (int x = 0; x < b->w; x++) {
                        size_t i = (size_t)y * b->w + x;
                        double p = 0.02, fly = 0;
                        float other = z[i];
                        for (int dy = -2; dy <= 2; dy++)
                                for (int dx = -2; dx <= 2; dx++) {
                                        int xx = RSD_CLAMP(x + dx, 0, b->w - 1), yy = RSD_CLAMP(y + dy, 0, b->h - 1);
                                        float o = z[(size_t)yy * b->w + xx];
                                        if (fabsf(o - z[i]) > 0.15f) {
                                                p = 0.4;
                                                fly = 0.25;
                                                other = o;
                                        }
                                }
                        if (base[3 * i] < 40)
                                p = fmax(p, 0.3);
                        double u = (double)x / b->w, v = (double)y / b->h;
                        if (u > 0.62 && u < 0.72 && v > 0.08 && v < 0.18)
                                p = 1.0;        /* a monitor: no return at all, a hole */
                        if (u > 0.05 && u < 0.12 && v > 0.1 && v < 0.25)
                                p = 0.997;      /* a window: rare returns, speckle in the median */
                        pdrop[i] = p >= 1.0 ? 65535 : (uint16_t)(p * 65535);
                        pfly[i] = (uint16_t)(fly * 65535);
                        zalt[i] = other;
                        drop_sum += p;
                }

        int hand0 = b->n * 3 / 10, hand1 = hand0 + 3;   /* frames with a hand moving through */
        for (int f = 0; f < b->n; f++) {
                uint16_t *d = b->depth + (size_t)f * npx;
                uint8_t *c = b->color + (size_t)f * npx * 3;
                b->dp[f] = d;
                b->cp[f] = c;
                for (size_t i = 0; i < npx; i++) {
                        uint64_t r = rsd_rng_next(&g);
                        uint16_t rg = (uint16_t)r, rd = (uint16_t)(r >> 16), rf = (uint16_t)(r >> 32);
                        float zz = rf < pfly[i] ? zalt[i] : z[i];
                        float sigma = 0.0015f * zz * zz;                /* 1.5 mm at 1 m, 24 mm at 4 m */
                        long mm = lroundf((zz + sigma * gauss[rg]) * 1000.0f);
                        d[i] = rd < pdrop[i] || pdrop[i] == 65535 ? 0 : (uint16_t)RSD_CLAMP(mm, 1, 65535);
                        uint64_t q = r >> 48;   /* ±2 colour noise from the rest of the bits */
                        for (int ch = 0; ch < 3; ch++, q >>= 3)
                                c[3 * i + ch] = (uint8_t)RSD_CLAMP(base[3 * i + ch] + (int)(q & 3) - 2 + (int)((q >> 2) & 1), 0, 255);
                }
                if (f >= hand0 && f < hand1) {
                        int x0 = b->w / 10 + (f - hand0) * b->w / 8, y0 = b->h / 3;
                        for (int y = y0; y < y0 + b->h / 6; y++)
                                for (int x = x0; x < x0 + b->w / 12 && x < b->w; x++) {
                                        size_t i = (size_t)y * b->w + x;
                                        d[i] = 600;     /* a dark sleeve */
                                        c[3 * i] = 15, c[3 * i + 1] = 15, c[3 * i + 2] = 20;
                                }
                }
        }
        printf("scene: depth 1.0-4.0 m, noise 1.5 mm·z², mean dropout probability %.1f%%, "
               "hand in frames %d-%d\n", 100 * drop_sum / npx, hand0, hand1 - 1);
        free(z);
        free(pdrop);
        free(pfly);
        free(zalt);
        free(base);
        free(gauss);
        return 0;
}

static int write_file(const char *dir, const char *name, const void *data, size_t len) {
        char path[4096];
        snprintf(path, sizeof(path), "%s/%s", dir, name);
        FILE *f = fopen(path, "we");
        if (!f)
                return -errno;
        size_t done = fwrite(data, 1, len, f);
        if (fclose(f) != 0 || done != len)
                return -EIO;
        return 0;
}

static double cores_available(void) {
        return bench_cores_free(50000000L);
}

static void print_load(void) {
        char buf[128] = "?";
        FILE *f = fopen("/proc/loadavg", "re");
        if (f) {
                if (!fgets(buf, sizeof(buf), f))
                        strcpy(buf, "?");
                fclose(f);
        }
        buf[strcspn(buf, "\n")] = 0;
        printf("machine: %ld CPUs, load average %s, about %.1f cores free for 2 threads\n",
               sysconf(_SC_NPROCESSORS_ONLN), buf, cores_available());
}

static int cmp_double(const void *a, const void *b) {
        double x = *(const double *)a, y = *(const double *)b;
        return x < y ? -1 : x > y;
}

/* Times rsd_depth_median: returns the minimum over repeat runs, *ret_median the median. */
static double time_median(const bench *b, int threads, float *med, uint16_t *cnt, double *ret_median) {
        double t[64];
        int rep = RSD_CLAMP(b->repeat, 1, 64);
        for (int k = 0; k < rep; k++) {
                double t0 = now_s();
                int r = rsd_depth_median(b->dp, b->n, b->w, b->h, threads, med, cnt);
                t[k] = now_s() - t0;
                if (r < 0) {
                        fprintf(stderr, "rsd_depth_median: %s\n", strerror(-r));
                        exit(1);
                }
        }
        qsort(t, rep, sizeof(*t), cmp_double);
        if (ret_median)
                *ret_median = t[rep / 2];
        return t[0];
}

int main(int argc, char **argv) {
        static const struct option opts[] = {
                { "width", required_argument, NULL, 'w' },   { "height", required_argument, NULL, 'h' },
                { "frames", required_argument, NULL, 'n' },  { "threads", required_argument, NULL, 't' },
                { "repeat", required_argument, NULL, 'r' },  { "seed", required_argument, NULL, 's' },
                { "out", required_argument, NULL, 'o' },     {}
        };
        bench b = { .w = 848, .h = 480, .n = 200, .threads = 2, .repeat = 5, .seed = 1 };
        int c, r;

        while ((c = getopt_long(argc, argv, "", opts, NULL)) >= 0) {
                switch (c) {
                case 'w': b.w = atoi(optarg); break;
                case 'h': b.h = atoi(optarg); break;
                case 'n': b.n = atoi(optarg); break;
                case 't': b.threads = atoi(optarg); break;
                case 'r': b.repeat = atoi(optarg); break;
                case 's': b.seed = strtoull(optarg, NULL, 0); break;
                case 'o': b.out = optarg; break;
                default: return 2;
                }
        }
        if (b.w < 16 || b.h < 16 || b.n < 1 || b.n > RSD_CONSOLIDATE_MAX_FRAMES || b.threads < 1) {
                fprintf(stderr, "bad size\n");
                return 2;
        }
        const size_t npx = (size_t)b.w * b.h;
        const double depth_bytes = (double)b.n * npx * 2, color_bytes = (double)b.n * npx * 3;

        printf("== %dx%d, %d frames, %d threads\n", b.w, b.h, b.n, b.threads);
        print_load();
        double t0 = now_s();
        r = generate(&b);
        if (r < 0) {
                fprintf(stderr, "generate: %s\n", strerror(-r));
                return 1;
        }
        printf("generated in %.2f s; raw stack: depth %.1f MB, colour %.1f MB\n", now_s() - t0, mb(depth_bytes),
               mb(color_bytes));

        float *med = malloc(npx * sizeof(*med));
        uint16_t *cnt = malloc(npx * sizeof(*cnt));
        if (!med || !cnt)
                return 1;
        memset(med, 0, npx * sizeof(*med));     /* resident before measuring */
        memset(cnt, 0, npx * sizeof(*cnt));

        /* Peak memory of the median alone: RSS high-water mark over what is resident now
         * (the stack and the two outputs, which the caller owns). */
        double rss0 = rss_now_bytes(), peak0 = rss_peak_bytes();
        double tmed_all, tmed = time_median(&b, b.threads, med, cnt, &tmed_all);
        double extra = fmax(0, rss_peak_bytes() - fmax(rss0, peak0));
        double tmed1 = time_median(&b, 1, med, cnt, NULL);
        size_t lib_bytes = (size_t)b.threads * (64 * (size_t)b.n * 2);     /* one tile per thread */
        printf("C depth median: %.3f s (min of %d, median %.3f), 1 thread %.3f s; %.0f Mpx-samples/s\n", tmed, b.repeat,
               tmed_all, tmed1, b.n * npx / tmed / 1e6);
        printf("  memory: process peak RSS %.1f MB = %.2fx the raw stacks (depth+colour, held by the caller); "
               "the median's own peak above stack+outputs %.1f MB measured, %.2f MB scratch by construction "
               "(outputs %.1f MB)\n", mb(rss_peak_bytes()), rss_peak_bytes() / (depth_bytes + color_bytes), mb(extra),
               mb(lib_bytes), mb(npx * 6.0));
        printf("  stack read rate %.1f GB/s\n", depth_bytes / tmed / 1e9);
        int64_t nz = 0;
        for (size_t i = 0; i < npx; i++)
                nz += med[i] == 0;
        printf("  median zeros: %lld px (%.3f%%)\n", (long long)nz, 100.0 * nz / npx);

        if (b.out) {
                r = write_file(b.out, "stack.u16", b.depth, (size_t)depth_bytes);
                if (r >= 0)
                        r = write_file(b.out, "median.f32", med, npx * sizeof(*med));
                if (r < 0) {
                        fprintf(stderr, "write %s: %s\n", b.out, strerror(-r));
                        return 1;
                }
        }
        free(med);
        free(cnt);

        /* The whole consolidation. */
        rsd_consolidate_params p;
        rsd_consolidate_params_init(&p);
        p.threads = b.threads;
        rsd_consolidate_input in = {
                .width = b.w, .height = b.h, .n_frames = b.n, .depth = b.dp, .color = b.cp, .depth_scale = 0.001,
        };
        rsd_consolidate_result res = {};
        double rss1 = rss_now_bytes(), peak1 = rss_peak_bytes(), tall = 1e9;
        int rep = RSD_CLAMP(b.repeat, 1, 64);
        for (int k = 0; k < rep; k++) {   /* keep the fastest run's result */
                rsd_consolidate_result tmp = {};
                t0 = now_s();
                r = rsd_consolidate(&in, &p, &tmp, NULL, NULL, NULL);
                double t = now_s() - t0;
                if (r < 0) {
                        fprintf(stderr, "rsd_consolidate: %s\n", strerror(-r));
                        return 1;
                }
                if (t < tall) {
                        tall = t;
                        rsd_consolidate_result_free(&res);
                        res = tmp;
                } else
                        rsd_consolidate_result_free(&tmp);
        }
        double extra_all = fmax(0, rss_peak_bytes() - fmax(rss1, peak1));
        printf("C full consolidation: %.3f s (min of %d); kept %d/%d, scene %s; measured %lld, filled %lld, holes %lld px\n",
               tall, rep, res.n_kept, b.n, rsd_scene_verdict_to_string(res.scene), (long long)res.n_measured,
               (long long)res.n_filled, (long long)res.n_holes);
        printf("  rejected:");
        for (int f = 0; f < b.n; f++)
                if (res.frames[f].verdict != RSD_FRAME_KEPT)
                        printf(" %d (%s, %.4f)", f, rsd_frame_verdict_to_string(res.frames[f].verdict),
                               res.frames[f].motion_fraction);
        printf("\n");
        printf("  stages:");
        for (int s = 0; s < _RSD_STAGE_MAX; s++)
                printf(" %s %.1f ms%s", rsd_consolidate_stage_to_string(s), res.stage_usec[s] / 1e3,
                       s + 1 < _RSD_STAGE_MAX ? "," : "\n");
        int64_t closed = 0;
        for (size_t i = 0; i < npx; i++)
                closed += res.closed_mask[i] && res.median[i] > 0;
        printf("  closing removed %lld valid median px; peak RSS above the stacks %.1f MB (%.3fx the raw stacks), "
               "process peak %.2fx the raw stacks\n", (long long)closed, mb(extra_all),
               extra_all / (depth_bytes + color_bytes), rss_peak_bytes() / (depth_bytes + color_bytes));
        rsd_consolidate_result_free(&res);

        /* The hole fill alone on a harder case: everything the closing left, plus 20% holes. */
        {
                float *dm = malloc(npx * sizeof(*dm));
                uint8_t *gray = malloc(npx);
                rsd_rng g;
                rsd_rng_seed(&g, 99);
                for (int y = 0; y < b.h; y++)
                        for (int x = 0; x < b.w; x++) {
                                size_t i = (size_t)y * b.w + x;
                                uint8_t rgb[3];
                                scene_color(&b, x, y, rgb);
                                gray[i] = (uint8_t)((rgb[0] * 77 + rgb[1] * 150 + rgb[2] * 29) >> 8);
                                dm[i] = rsd_rng_uniform(&g) < 0.2 ? 0 : (float)scene_z(&b, x, y);
                        }
                t0 = now_s();
                r = rsd_cbf_fill(dm, gray, b.w, b.h, &p, dm, NULL);
                printf("C hole fill alone, 20%% random holes: %.1f ms (r=%d)\n", (now_s() - t0) * 1e3, r);
                free(dm);
                free(gray);
        }

        printf("RESULT width=%d height=%d frames=%d threads=%d c_median_s=%.6f c_median_1t_s=%.6f "
               "c_full_s=%.6f depth_stack_mb=%.1f peak_rss_mb=%.1f median_extra_mb=%.2f\n",
               b.w, b.h, b.n, b.threads, tmed, tmed1, tall, mb(depth_bytes), mb(rss_peak_bytes()), mb(extra));
        free(b.depth);
        free(b.color);
        free(b.dp);
        free(b.cp);
        return 0;
}
