/* Small helpers with no better home. */
#pragma once
#include <stddef.h>
#include <stdint.h>

/* Monotonic and wall-clock time. */
uint64_t rsd_now_usec(void);        /* CLOCK_MONOTONIC */
double rsd_wall_time(void);         /* seconds since the epoch, CLOCK_REALTIME */
/* ISO 8601 UTC with milliseconds, "2026-12-12T23:16:38.123Z". buf >= 32. */
void rsd_format_iso8601(double t, char *buf, size_t n);

/* Write a whole buffer to path atomically: temp file, fsync, rename. */
/* path.tmp.PID, fsync, rename over path, fsync the directory. */
int rsd_write_file_atomic(const char *path, const void *data, size_t len);
/* mkdir -p with mode. */
int rsd_mkdir_p(const char *path, unsigned mode);

/* Bytes a job may hold decoded at once: half the machine's memory (so a 10000-frame scene
 * fails with a message instead of meeting the OOM killer). */
uint64_t rsd_memory_budget(void);

/* Deterministic PRNG (xoshiro256**), seeded through splitmix64. */
typedef struct rsd_rng { uint64_t s[4]; } rsd_rng;
void rsd_rng_seed(rsd_rng *r, uint64_t seed);
uint64_t rsd_rng_next(rsd_rng *r);
double rsd_rng_uniform(rsd_rng *r);          /* [0, 1) */
double rsd_rng_gauss(rsd_rng *r);            /* N(0, 1) */

/* splitmix64's finaliser: a bijective 64-bit mix, inline because the samplers call it per pixel. */
static inline uint64_t rsd_hash64(uint64_t x) {
        x += 0x9e3779b97f4a7c15ull;
        x = (x ^ (x >> 30)) * 0xbf58476d1ce4e5b9ull;
        x = (x ^ (x >> 27)) * 0x94d049bb133111ebull;
        return x ^ (x >> 31);
}

/* A counter-based stream (splitmix64) of one state word: cheap enough to seed per pixel, so a
 * pixel's draws depend on (seed, pixel) only and rows can be drawn on any thread. */
typedef struct rsd_splitmix { uint64_t s; } rsd_splitmix;
static inline uint64_t rsd_splitmix_next(rsd_splitmix *r) {
        uint64_t x = r->s;
        r->s += 0x9e3779b97f4a7c15ull;   /* splitmix64's gamma: draws are mix(s + k·γ) */
        return rsd_hash64(x);
}
static inline double rsd_splitmix_uniform(rsd_splitmix *r) {   /* [0, 1) */
        return (double)(rsd_splitmix_next(r) >> 11) * 0x1.0p-53;
}
/* N(0, 1) by Marsaglia and Tsang's ziggurat (128 layers): one draw and a compare in 98.8%
 * of calls, against Box–Muller's log, sqrt and cos. The layer index and the magnitude come
 * from different bits of the draw (Doornik 2005: shared bits correlate them). */
double rsd_splitmix_gauss(rsd_splitmix *r);
/* The same from 40 random bits already drawn (7 for the layer, 32 for the magnitude and sign);
 * r supplies more only when the ziggurat rejects. */
double rsd_gauss_from(uint64_t bits40, rsd_splitmix *r);

#define RSD_ARRAY_SIZE(a) (sizeof(a) / sizeof((a)[0]))
#define RSD_MIN(a, b) ((a) < (b) ? (a) : (b))
#define RSD_MAX(a, b) ((a) > (b) ? (a) : (b))
#define RSD_CLAMP(x, lo, hi) ((x) < (lo) ? (lo) : (x) > (hi) ? (hi) : (x))
