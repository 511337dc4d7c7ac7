/* Threads, counted GEMM, arenas, the parallel-for pool. */
#include <cblas.h>
#include <errno.h>
#include <fcntl.h>
#include <libgen.h>
#include <pthread.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/resource.h>
#include <sys/syscall.h>
#include <time.h>
#include <unistd.h>

#include "daemon/nn/nn.h"

#include "common/util.h"

#define POOL_MAX 64
#define POOL_NICE 10
/* A GEMM is split over the pool when it has at least this many flops (below, the fork costs
 * more than it saves) and its split side at least GEMM_SPLIT_MIN rows or columns a thread. */
#define GEMM_PAR_FLOPS 4e6
#define GEMM_SPLIT_MIN 32

static struct {
        pthread_mutex_t lock;
        pthread_cond_t wake, done;
        pthread_t th[POOL_MAX];
        int nthreads;           /* workers, not counting the caller */
        uint64_t generation;
        void (*fn)(void *, int);
        void *ctx;
        int n;
        atomic_int next;
        int active;             /* workers still in the current job */
        bool busy;              /* a caller owns the pool (two jobs may compute at once) */
        bool stop;
} pool = { .lock = PTHREAD_MUTEX_INITIALIZER, .wake = PTHREAD_COND_INITIALIZER,
           .done = PTHREAD_COND_INITIALIZER };

static int threads_total = 1;
/* Set in the pool's workers and in the caller while it runs items: a GEMM there runs whole. */
static _Thread_local bool in_pool;

static struct {
        bool on;
        double flops, seconds;
        int64_t calls;
} counters;

static void run_items(void (*fn)(void *, int), void *ctx, int n) {
        for (int i; (i = atomic_fetch_add(&pool.next, 1)) < n;)
                fn(ctx, i);
}

static void *pool_main(void *arg) {
        uint64_t seen = 0;
        in_pool = true;
        /* Background work: a nice-0 thread (the recorder) preempts this one. Best effort. */
        (void)setpriority(PRIO_PROCESS, (id_t)syscall(SYS_gettid), POOL_NICE);
        pthread_mutex_lock(&pool.lock);
        for (;;) {
                while (!pool.stop && pool.generation == seen)
                        pthread_cond_wait(&pool.wake, &pool.lock);
                if (pool.stop)
                        break;
                seen = pool.generation;
                void (*fn)(void *, int) = pool.fn;
                void *ctx = pool.ctx;
                int n = pool.n;
                pthread_mutex_unlock(&pool.lock);
                run_items(fn, ctx, n);
                pthread_mutex_lock(&pool.lock);
                if (--pool.active == 0)
                        pthread_cond_signal(&pool.done);
        }
        pthread_mutex_unlock(&pool.lock);
        return arg;
}

static void pool_stop(void) {
        pthread_mutex_lock(&pool.lock);
        pool.stop = true;
        pthread_cond_broadcast(&pool.wake);
        pthread_mutex_unlock(&pool.lock);
        for (int i = 0; i < pool.nthreads; i++)
                pthread_join(pool.th[i], NULL);
        pool.nthreads = 0;
        pool.stop = false;
}

static void pool_at_exit(void) {
        pool_stop();
}

int rsd_nn_set_threads(int n) {
        static bool registered;
        if (n <= 0) {
                long c = sysconf(_SC_NPROCESSORS_ONLN);
                n = c > 0 ? (int)c : 1;
        }
        if (n > POOL_MAX)
                n = POOL_MAX;
        /* OpenBLAS never threads: its threads would run at the caller's priority and spin
         * between calls. The pool splits GEMMs instead (rsd_nn_gemm). */
        openblas_set_num_threads(1);
        if (n == threads_total && pool.nthreads == n - 1)
                return 0;
        /* not while a job computes: call it at start-up (rsdd does, in main) */
        pool_stop();
        threads_total = n;
        for (int i = 0; i < n - 1; i++) {
                if (pthread_create(&pool.th[i], NULL, pool_main, NULL) != 0)
                        break;  /* fewer workers still work: the caller does the rest */
                pool.nthreads++;
        }
        if (!registered) {
                atexit(pool_at_exit);
                registered = true;
        }
        return 0;
}

int rsd_nn_threads(void) {
        return threads_total;
}

void rsd_nn_parallel_for(int n, void (*fn)(void *ctx, int i), void *ctx) {
        if (n <= 0)
                return;
        if (n == 1 || pool.nthreads == 0) {
                for (int i = 0; i < n; i++)
                        fn(ctx, i);
                return;
        }
        if (in_pool) {
                for (int i = 0; i < n; i++)
                        fn(ctx, i);
                return;
        }
        pthread_mutex_lock(&pool.lock);
        if (pool.busy) {
                /* another thread's job has the pool: this one computes alone rather than wait */
                pthread_mutex_unlock(&pool.lock);
                for (int i = 0; i < n; i++)
                        fn(ctx, i);
                return;
        }
        pool.busy = true;
        pool.fn = fn;
        pool.ctx = ctx;
        pool.n = n;
        atomic_store(&pool.next, 0);
        pool.active = pool.nthreads;
        pool.generation++;
        pthread_cond_broadcast(&pool.wake);
        pthread_mutex_unlock(&pool.lock);
        in_pool = true;
        run_items(fn, ctx, n);
        in_pool = false;
        pthread_mutex_lock(&pool.lock);
        while (pool.active > 0)
                pthread_cond_wait(&pool.done, &pool.lock);
        pool.busy = false;
        pthread_mutex_unlock(&pool.lock);
}

void rsd_nn_counters_get(rsd_nn_counters *c) {
        c->gemm_flops = counters.flops;
        c->gemm_seconds = counters.seconds;
        c->gemm_calls = counters.calls;
}

void rsd_nn_counters_reset(void) {
        counters.flops = counters.seconds = 0;
        counters.calls = 0;
}

void rsd_nn_counters_enable(bool on) {
        counters.on = on;
}

static double now_sec(void) {
        struct timespec ts;
        clock_gettime(CLOCK_MONOTONIC, &ts);
        return ts.tv_sec + ts.tv_nsec * 1e-9;
}

typedef struct gemm_job {
        bool ta, tb, split_n;
        int m, n, k, step;
        float alpha, beta;
        const float *a, *b;
        float *c;
        int lda, ldb, ldc;
} gemm_job;

static void sgemm(bool ta, bool tb, int m, int n, int k, float alpha, const float *a, int lda, const float *b,
                  int ldb, float beta, float *c, int ldc) {
        cblas_sgemm(CblasRowMajor, ta ? CblasTrans : CblasNoTrans, tb ? CblasTrans : CblasNoTrans, m, n, k, alpha,
                    a, lda, b, ldb, beta, c, ldc);
}

/* Part i: a block of C's columns (op(B)'s columns) or of its rows (op(A)'s rows). */
static void gemm_item(void *ctx, int i) {
        const gemm_job *j = ctx;
        int lo = i * j->step, len = (j->split_n ? j->n : j->m) - lo;
        if (len > j->step)
                len = j->step;
        if (len <= 0)
                return;
        if (j->split_n) {
                const float *b = j->tb ? j->b + (size_t)lo * j->ldb : j->b + lo;
                sgemm(j->ta, j->tb, j->m, len, j->k, j->alpha, j->a, j->lda, b, j->ldb, j->beta, j->c + lo, j->ldc);
        } else {
                const float *a = j->ta ? j->a + lo : j->a + (size_t)lo * j->lda;
                sgemm(j->ta, j->tb, len, j->n, j->k, j->alpha, a, j->lda, j->b, j->ldb, j->beta,
                      j->c + (size_t)lo * j->ldc, j->ldc);
        }
}

void rsd_nn_gemm(bool trans_a, bool trans_b, int m, int n, int k, float alpha, const float *a, int lda,
                 const float *b, int ldb, float beta, float *c, int ldc) {
        if (m <= 0 || n <= 0)
                return;
        double t0 = counters.on ? now_sec() : 0;
        int parts = threads_total;
        bool split_n = n >= m;
        int side = split_n ? n : m;
        if (in_pool || parts < 2 || 2.0 * m * n * k < GEMM_PAR_FLOPS || side < 2 * GEMM_SPLIT_MIN) {
                sgemm(trans_a, trans_b, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc);
        } else {
                if (side / parts < GEMM_SPLIT_MIN)
                        parts = side / GEMM_SPLIT_MIN;
                /* Blocks of whole cache lines of C (or of B's rows) where the side allows. */
                int step = (side + parts - 1) / parts;
                step = (step + 15) & ~15;
                gemm_job j = { trans_a, trans_b, split_n, m, n, k, step, alpha, beta, a, b, c, lda, ldb, ldc };
                rsd_nn_parallel_for((side + step - 1) / step, gemm_item, &j);
        }
        if (counters.on) {
                counters.seconds += now_sec() - t0;
                counters.flops += 2.0 * m * n * k;
                counters.calls++;
        }
}

float *rsd_nn_arena_take(rsd_nn_arena *a, size_t n) {
        size_t off = a->used;
        a->used += (n + 15) & ~(size_t)15;
        if (!a->base)
                return NULL;
        /* The second pass must ask for exactly what the first did. */
        if (a->used > a->cap)
                abort();
        return a->base + off;
}

int rsd_nn_arena_alloc(rsd_nn_arena *a) {
        size_t n = a->used ? a->used : 16;
        void *p = NULL;
        if (posix_memalign(&p, 64, n * sizeof(float)) != 0)
                return -ENOMEM;
        memset(p, 0, n * sizeof(float));
        a->base = p;
        a->cap = n;
        a->used = 0;
        return 0;
}

void rsd_nn_arena_free(rsd_nn_arena *a) {
        free(a->base);
        a->base = NULL;
        a->used = a->cap = 0;
}

int rsd_nn_write_file_atomic(const char *path, const void *buf, size_t len) {
        return rsd_write_file_atomic(path, buf, len);
}
