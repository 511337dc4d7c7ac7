/* The network library's core: threads, the counted GEMM every layer goes through, arenas and
 * a tiny parallel-for for the non-GEMM work. Layers: conv.h (convolution, transposed
 * convolution), layers.h (batch norm, activations, concat, reparameterization, losses, Adam);
 * files: safetensors.h. Tensors are float32 NCHW, contiguous. Functions return 0 or a
 * negative errno. */
#pragma once
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* The pool of n threads (n <= 0: all cores): the caller and n − 1 workers. Every compute
 * thread of the network is one of these: OpenBLAS is pinned to one thread
 * (openblas_set_num_threads(1)) and rsd_nn_gemm splits a large GEMM over the pool itself,
 * each part a single-threaded cblas_sgemm (OpenBLAS is safe to call so from several threads).
 * The workers lower their own priority when created (setpriority(PRIO_PROCESS, gettid(),
 * 10)), so a nice-0 thread such as the recorder preempts them; the calling thread keeps its
 * own (the trainer renices itself). On 2 cores this costs no GEMM throughput against
 * OpenBLAS's own threads (tests/bench/bench_vae). Calling it again replaces the pool. */
int rsd_nn_set_threads(int n);
int rsd_nn_threads(void);

/* Global GEMM counters, for benchmarks. Timing (clock_gettime around each sgemm) only when
 * enabled; flops = 2·M·N·K per call. */
typedef struct rsd_nn_counters {
        double gemm_flops;
        double gemm_seconds;
        int64_t gemm_calls;
} rsd_nn_counters;
void rsd_nn_counters_get(rsd_nn_counters *c);
void rsd_nn_counters_reset(void);
void rsd_nn_counters_enable(bool on);

/* Row-major C = alpha·op(A)·op(B) + beta·C, cblas_sgemm's meaning, counted. Split over the
 * pool by columns (or rows, the longer side) when large; inside a pool item it runs whole. */
void rsd_nn_gemm(bool trans_a, bool trans_b, int m, int n, int k, float alpha, const float *a, int lda,
                 const float *b, int ldb, float beta, float *c, int ldc);

/* Runs fn(ctx, i) for i in [0, n) on the pool (the caller takes a share); returns when all
 * are done. Falls back to a plain loop for n == 1 or one thread; called again from inside fn
 * (a GEMM in an item) it also runs as a plain loop. */
void rsd_nn_parallel_for(int n, void (*fn)(void *ctx, int i), void *ctx);

/* A bump arena of floats. Planned twice: with base NULL it only counts (rsd_nn_arena_take
 * returns NULL), then with the memory allocated it hands out the same views. Every view is
 * rounded to 16 floats, so views are 64-byte aligned. */
typedef struct rsd_nn_arena {
        float *base;
        size_t used, cap;       /* floats */
} rsd_nn_arena;
float *rsd_nn_arena_take(rsd_nn_arena *a, size_t n);
/* Allocates a->used floats (zeroed, 64-byte aligned) and rewinds for the second pass. */
int rsd_nn_arena_alloc(rsd_nn_arena *a);
void rsd_nn_arena_free(rsd_nn_arena *a);

/* tmp, fsync, rename over path, fsync the directory. */
int rsd_nn_write_file_atomic(const char *path, const void *buf, size_t len);

#ifdef __cplusplus
}
#endif
