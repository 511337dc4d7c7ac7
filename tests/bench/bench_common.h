/* Shared by the C benchmarks: a clock, and how many of 2 cores this process really gets (the
 * machine may be shared): the same spin work timed on 1 and on 2 threads. */
#pragma once
#include <pthread.h>
#include <stdint.h>
#include <time.h>

static inline double bench_now_s(void) {
        struct timespec ts;
        clock_gettime(CLOCK_MONOTONIC, &ts);
        return ts.tv_sec + ts.tv_nsec / 1e9;
}

static inline void *bench_spin(void *iterations) {
        volatile uint64_t x = 1;
        for (long i = 0; i < *(const long *)iterations; i++)
                x = x * 6364136223846793005ULL + 1;
        return NULL;
}

/* 2 on an idle 2-core machine, 1 when another process holds a core. */
static inline double bench_cores_free(long iterations) {
        pthread_t t[2];
        double t0 = bench_now_s();
        bench_spin(&iterations);
        double one = bench_now_s() - t0;
        t0 = bench_now_s();
        for (int i = 0; i < 2; i++)
                if (pthread_create(&t[i], NULL, bench_spin, &iterations) != 0)
                        return 1;
        for (int i = 0; i < 2; i++)
                pthread_join(t[i], NULL);
        return 2 * one / (bench_now_s() - t0);
}
