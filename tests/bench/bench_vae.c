/* Benchmark of the conditional VAE (daemon/vae/vae.h) at the default widths for input size S:
 * training samples/s (Adam steps on batches of B after warm-up), generation frames/s (batches
 * of 1 and of B, an inference-only model as the daemon uses), GEMM GFLOP/s from the nn
 * counters and the share of the step spent in GEMM, the arenas (rsd_vae_memory) and the
 * process peak RSS. scripts/bench/vae runs it next to the PyTorch peer
 * (scripts/torch/bench_vae.py), each in its own process.
 *
 * With --sgemm-peak it only times cblas_sgemm: square 2048 (the machine's peak) and the
 * forward GEMM shape of every convolution of the network at S and B (M = output channels,
 * N = output pixels of the batch, K = input channels·k²), and reports the best; and the rate
 * sgemm itself reaches on the whole step's GEMM shapes (backward ones too), which is what
 * the C convolutions' GEMMs could reach at best with whole-batch im2col.
 *
 * Usage: bench_vae [--size S] [--batch B] [--threads T] [--steps N] [--gen N] [--warmup N]
 *                  [--json] [--sgemm-peak] */
#include <cblas.h>
#include <errno.h>
#include <getopt.h>
#include <math.h>
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/resource.h>
#include <time.h>
#include <unistd.h>

#include "tests/bench/bench_common.h"
#include "daemon/nn/nn.h"
#include "daemon/vae/vae.h"

enum {
        ARG_SIZE = 0x100, ARG_BATCH, ARG_THREADS, ARG_STEPS, ARG_GEN, ARG_WARMUP, ARG_JSON, ARG_SGEMM_PEAK, ARG_VARIANT,
};

typedef struct bench {
        int size, batch, threads, steps, gen, warmup;
        bool json, sgemm_peak;
        rsd_vae_variant variant;
} bench;

static double now_s(void) {
        struct timespec ts;
        clock_gettime(CLOCK_MONOTONIC, &ts);
        return ts.tv_sec + ts.tv_nsec / 1e9;
}

static double mb(double bytes) {
        return bytes / (1024.0 * 1024.0);
}

static double rss_peak_bytes(void) {
        struct rusage ru;
        getrusage(RUSAGE_SELF, &ru);
        return ru.ru_maxrss * 1024.0;
}

static const char *coretype(void) {
        const char *e = getenv("OPENBLAS_CORETYPE");
        return e && *e ? e : "(unset)";
}

static double cores_free(void) {
        return bench_cores_free(30000000L);
}

/* Uniform in [−1, 1): a xorshift, so the data costs nothing to make. */
static void fill_uniform(float *x, size_t n, uint64_t seed) {
        uint64_t s = seed * 0x9E3779B97F4A7C15ULL + 1;
        for (size_t i = 0; i < n; i++) {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                x[i] = (float)((s >> 40) * (2.0 / 16777216.0) - 1.0);
        }
}

/* GFLOP/s of cblas_sgemm (row-major, no transposes) for m×k · k×n, best of a few runs of at
 * least 0.2 s in all. */
static double time_sgemm(int m, int n, int k) {
        float *a = malloc((size_t)m * k * sizeof(float)), *b = malloc((size_t)k * n * sizeof(float)),
              *c = malloc((size_t)m * n * sizeof(float));
        if (!a || !b || !c) {
                free(a);
                free(b);
                free(c);
                return 0;
        }
        fill_uniform(a, (size_t)m * k, 1);
        fill_uniform(b, (size_t)k * n, 2);
        memset(c, 0, (size_t)m * n * sizeof(float));
        cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasNoTrans, m, n, k, 1, a, k, b, n, 0, c, n); /* warm */
        double best = 0, spent = 0, flops = 2.0 * m * n * k;
        int runs = 0;
        while (runs < 3 || (spent < 0.2 && runs < 1000)) {
                double t0 = now_s();
                cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasNoTrans, m, n, k, 1, a, k, b, n, 0, c, n);
                double t = now_s() - t0;
                spent += t;
                runs++;
                if (t > 0)
                        best = fmax(best, flops / t / 1e9);
        }
        free(a);
        free(b);
        free(c);
        return best;
}

typedef struct gemm_shape {
        const char *layer;
        int m, n, k;
} gemm_shape;

/* The forward GEMM of every convolution of the default network at size s, batch nb: conv
 * y[cout, pixels] = W[cout, cin·k²]·col; convT col[cout·k², pixels_in] = Wᵀ·x. */
static int network_shapes(int s, int nb, gemm_shape *out, int cap) {
        rsd_vae_config c;
        rsd_vae_config_default(&c, s);
        int n = 0, k = c.kernel, h = s;
        static const char *const enc_names[] = { "enc.0", "enc.1", "enc.2", "enc.3", "enc.4" };
        static const char *const up_names[] = { "up.0", "up.1", "up.2" };
        for (int i = 0; i < RSD_VAE_LEVELS && n < cap; i++) {
                int cin = i ? c.enc[i - 1] : 4;
                h /= 2;
                out[n++] = (gemm_shape){ enc_names[i], c.enc[i], nb * h * h, cin * k * k };
        }
        int cin = 2 * c.enc[4];
        for (int i = 0; i < 3 && n < cap; i++) {
                out[n++] = (gemm_shape){ up_names[i], c.up[i] * k * k, nb * h * h, cin };
                cin = c.up[i];
                h *= 2;
        }
        if (n < cap)
                out[n++] = (gemm_shape){ "res.0/drop.0", c.head * k * k, nb * h * h, cin };
        h *= 2;
        if (n < cap)
                out[n++] = (gemm_shape){ "res.1/drop.1", 1 * k * k, nb * h * h, c.head };
        return n;
}

/* The rate cblas_sgemm reaches on the network's own GEMMs in a training step: per layer the
 * forward shape (m, n, k) and the backward's two, (k, n, m) for the input gradient and
 * (m, k, n) for the weight gradient, all of 2mnk flops; the encoder's and the condition
 * stream's layers count twice, as do the two heads. Time-weighted: total flops / total time. */
static double network_attainable(const gemm_shape *sh, int n) {
        double flops = 0, secs = 0;
        for (int i = 0; i < n; i++) {
                const gemm_shape *x = &sh[i];
                int mult = strncmp(x->layer, "enc", 3) == 0 || strncmp(x->layer, "res", 3) == 0 ? 2 : 1;
                int t[3][3] = { { x->m, x->n, x->k }, { x->k, x->n, x->m }, { x->m, x->k, x->n } };
                for (int j = 0; j < 3; j++) {
                        double f = 2.0 * t[j][0] * t[j][1] * t[j][2] * mult;
                        double g = time_sgemm(t[j][0], t[j][1], t[j][2]);
                        if (g > 0) {
                                flops += f;
                                secs += f / (g * 1e9);
                        }
                }
        }
        return secs > 0 ? flops / secs / 1e9 : 0;
}

static int run_sgemm_peak(const bench *b) {
        gemm_shape sh[16];
        int n = network_shapes(b->size, b->batch, sh, 16);
        double free0 = cores_free();
        double sq = time_sgemm(2048, 2048, 2048), best = sq;
        double g[16];
        for (int i = 0; i < n; i++) {
                g[i] = time_sgemm(sh[i].m, sh[i].n, sh[i].k);
                best = fmax(best, g[i]);
        }
        sq = fmax(sq, time_sgemm(2048, 2048, 2048));    /* again: the machine may be shared */
        best = fmax(best, sq);
        double net = network_attainable(sh, n);
        double cf = fmin(free0, cores_free());
        if (b->json) {
                printf("{\"mode\":\"sgemm-peak\",\"threads\":%d,\"openblas_coretype\":\"%s\",\"openblas_core\":\"%s\","
                       "\"sgemm_2048_gflops\":%.2f,\"sgemm_peak_gflops\":%.2f,\"network_shapes_gflops\":%.2f,"
                       "\"cores_free\":%.2f,\"shapes\":[",
                       b->threads, coretype(), openblas_get_corename(), sq, best, net, cf);
                for (int i = 0; i < n; i++)
                        printf("%s{\"layer\":\"%s\",\"m\":%d,\"n\":%d,\"k\":%d,\"gflops\":%.2f}", i ? "," : "",
                               sh[i].layer, sh[i].m, sh[i].n, sh[i].k, g[i]);
                printf("]}\n");
        } else {
                printf("cblas_sgemm, %d threads, OPENBLAS_CORETYPE %s (core %s), about %.1f of 2 cores free\n",
                       b->threads, coretype(), openblas_get_corename(), cf);
                printf("  %-14s %6d %8d %6d  %7.1f GFLOP/s\n", "square", 2048, 2048, 2048, sq);
                for (int i = 0; i < n; i++)
                        printf("  %-14s %6d %8d %6d  %7.1f GFLOP/s\n", sh[i].layer, sh[i].m, sh[i].n, sh[i].k, g[i]);
                printf("peak %.1f GFLOP/s; the network's training GEMM shapes (forward and both backward "
                       "products, flop-weighted) %.1f GFLOP/s\n", best, net);
        }
        return 0;
}

static int die(const char *what, int r) {
        fprintf(stderr, "bench_vae: %s: %s\n", what, strerror(-r));
        return 1;
}

static int run_model(const bench *b) {
        rsd_vae_config c;
        char err[256] = "";
        rsd_vae_config_default(&c, b->size);
        c.variant = b->variant;
        int r = rsd_vae_config_check(&c, err, sizeof(err));
        if (r < 0) {
                fprintf(stderr, "bench_vae: %s\n", err);
                return 2;
        }
        const size_t s2 = (size_t)b->size * b->size, nb = (size_t)b->batch;
        float *cond = malloc(nb * 4 * s2 * sizeof(float)), *target = malloc(nb * 2 * s2 * sizeof(float)),
              *out = malloc(nb * rsd_vae_out_channels(&c) * s2 * sizeof(float));
        if (!cond || !target || !out)
                return die("data", -ENOMEM);
        fill_uniform(cond, nb * 4 * s2, 3);
        fill_uniform(target, nb * 2 * s2, 4);

        double free0 = cores_free();
        rsd_vae *v = NULL, *g = NULL;
        r = rsd_vae_new(&c, b->batch, RSD_VAE_TRAINING, 1, &v);
        if (r < 0)
                return die("rsd_vae_new", r);
        rsd_vae_losses l = {};
        double t0 = now_s();
        for (int i = 0; i < b->warmup; i++)
                if ((r = rsd_vae_train_step(v, cond, target, NULL, b->batch, &l)) < 0)
                        return die("rsd_vae_train_step", r);
        double t_warm = now_s() - t0;

        rsd_nn_counters cnt;
        rsd_nn_counters_reset();
        rsd_nn_counters_enable(true);
        t0 = now_s();
        for (int i = 0; i < b->steps; i++)
                if ((r = rsd_vae_train_step(v, cond, target, NULL, b->batch, &l)) < 0)
                        return die("rsd_vae_train_step", r);
        double t_train = now_s() - t0;
        rsd_nn_counters_enable(false);
        rsd_nn_counters_get(&cnt);
        size_t mem_train = rsd_vae_memory(v);
        double loss = l.total;
        rsd_vae_free(v);

        /* generation: the daemon's inference-only model */
        r = rsd_vae_new(&c, b->batch, 0, 1, &g);
        if (r < 0)
                return die("rsd_vae_new (inference)", r);
        size_t mem_gen = rsd_vae_memory(g);
        double t_gen[2] = { 0, 0 };
        int gen_n[2] = { 1, b->batch };
        for (int j = 0; j < 2; j++) {
                if ((r = rsd_vae_generate(g, cond, NULL, gen_n[j], 1, out)) < 0)       /* warm */
                        return die("rsd_vae_generate", r);
                t0 = now_s();
                for (int i = 0; i < b->gen; i++)
                        if ((r = rsd_vae_generate(g, cond, NULL, gen_n[j], (uint64_t)i + 2, out)) < 0)
                                return die("rsd_vae_generate", r);
                t_gen[j] = now_s() - t0;
        }
        rsd_vae_free(g);
        double cf = fmin(free0, cores_free());

        double sps = b->steps * (double)b->batch / t_train;
        double fps1 = b->gen / t_gen[0], fpsb = b->gen * (double)b->batch / t_gen[1];
        double gflops = cnt.gemm_seconds > 0 ? cnt.gemm_flops / cnt.gemm_seconds / 1e9 : 0;
        double share = t_train > 0 ? cnt.gemm_seconds / t_train : 0;
        double peak = rss_peak_bytes();
        if (b->json) {
                printf("{\"impl\":\"c\",\"size\":%d,\"batch\":%d,\"threads\":%d,\"steps\":%d,\"warmup\":%d,"
                       "\"gen\":%d,\"openblas_coretype\":\"%s\",\"openblas_core\":\"%s\",\"params\":%lld,"
                       "\"train_samples_per_s\":%.4f,\"step_s\":%.4f,\"warmup_s\":%.3f,\"loss\":%.6g,"
                       "\"gen1_frames_per_s\":%.4f,\"genb_frames_per_s\":%.4f,"
                       "\"gemm_gflops\":%.3f,\"gemm_share\":%.4f,\"gemm_calls_per_step\":%.1f,"
                       "\"gemm_gflop_per_step\":%.3f,\"memory_train_mb\":%.2f,\"memory_gen_mb\":%.2f,"
                       "\"peak_rss_mb\":%.2f,\"cores_free\":%.2f}\n",
                       b->size, b->batch, b->threads, b->steps, b->warmup, b->gen, coretype(), openblas_get_corename(),
                       (long long)rsd_vae_config_params(&c), sps, t_train / b->steps, t_warm, loss, fps1, fpsb,
                       gflops, share, (double)cnt.gemm_calls / b->steps, cnt.gemm_flops / b->steps / 1e9,
                       mb(mem_train), mb(mem_gen), mb(peak), cf);
        } else {
                printf("== C VAE, size %d, batch %d, %d threads, OPENBLAS_CORETYPE %s (core %s), %lld parameters\n",
                       b->size, b->batch, b->threads, coretype(), openblas_get_corename(),
                       (long long)rsd_vae_config_params(&c));
                printf("train: %.2f samples/s (%.3f s per step, %d steps after %d warm-up in %.2f s), loss %.4g\n", sps,
                       t_train / b->steps, b->steps, b->warmup, t_warm, loss);
                printf("  GEMM: %.1f GFLOP/s, %.0f%% of the step, %.1f GFLOP and %.0f calls per step\n", gflops,
                       100 * share, cnt.gemm_flops / b->steps / 1e9, (double)cnt.gemm_calls / b->steps);
                printf("generate: %.2f frames/s at batch 1, %.2f frames/s at batch %d\n", fps1, fpsb, b->batch);
                printf("memory: arenas %.1f MB training, %.1f MB inference; process peak RSS %.1f MB\n", mb(mem_train),
                       mb(mem_gen), mb(peak));
                printf("machine: about %.1f of 2 cores free (before and after, the lower)\n", cf);
        }
        free(cond);
        free(target);
        free(out);
        return 0;
}

int main(int argc, char **argv) {
        static const struct option opts[] = {
                { "size", required_argument, NULL, ARG_SIZE },     { "batch", required_argument, NULL, ARG_BATCH },
                { "threads", required_argument, NULL, ARG_THREADS }, { "steps", required_argument, NULL, ARG_STEPS },
                { "gen", required_argument, NULL, ARG_GEN },       { "warmup", required_argument, NULL, ARG_WARMUP },
                { "json", no_argument, NULL, ARG_JSON },           { "sgemm-peak", no_argument, NULL, ARG_SGEMM_PEAK },
                { "variant", required_argument, NULL, ARG_VARIANT },
                { "help", no_argument, NULL, 'h' },                {}
        };
        bench b = { .size = 128, .batch = 20, .threads = 2, .steps = 5, .gen = 5, .warmup = 2,
                    .variant = RSD_VAE_CALIBRATED };
        int c;
        while ((c = getopt_long(argc, argv, "h", opts, NULL)) >= 0) {
                switch (c) {
                case ARG_SIZE: b.size = atoi(optarg); break;
                case ARG_BATCH: b.batch = atoi(optarg); break;
                case ARG_THREADS: b.threads = atoi(optarg); break;
                case ARG_STEPS: b.steps = atoi(optarg); break;
                case ARG_GEN: b.gen = atoi(optarg); break;
                case ARG_WARMUP: b.warmup = atoi(optarg); break;
                case ARG_JSON: b.json = true; break;
                case ARG_SGEMM_PEAK: b.sgemm_peak = true; break;
                case ARG_VARIANT:
                        if (rsd_vae_variant_from_string(optarg, &b.variant) < 0) {
                                fprintf(stderr, "bench_vae: --variant is calibrated or thesis\n");
                                return 2;
                        }
                        break;
                case 'h':
                        printf("usage: %s [--size S] [--batch B] [--threads T] [--steps N] [--gen N] [--warmup N] "
                               "[--variant calibrated|thesis] [--json] [--sgemm-peak]\n", argv[0]);
                        return 0;
                default: return 2;
                }
        }
        if (b.size < 32 || b.size > 4096 || b.batch < 1 || b.batch > 4096 || b.threads < 1 || b.threads > 256 ||
            b.steps < 1 || b.gen < 1 || b.warmup < 0) {
                fprintf(stderr, "bench_vae: bad arguments\n");
                return 2;
        }
        int r = rsd_nn_set_threads(b.threads);
        if (r < 0)
                return die("rsd_nn_set_threads", r);
        /* the peak is OpenBLAS's own, threaded by OpenBLAS (rsd_nn_set_threads keeps OpenBLAS at
         * one thread and splits the network's GEMMs over its own pool instead) */
        if (b.sgemm_peak)
                openblas_set_num_threads(b.threads);
        return b.sgemm_peak ? run_sgemm_peak(&b) : run_model(&b);
}
