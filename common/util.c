#include "common/util.h"

#include <errno.h>
#include <fcntl.h>
#include <libgen.h>
#include <limits.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <time.h>
#include <unistd.h>

uint64_t rsd_now_usec(void) {
        struct timespec ts;
        clock_gettime(CLOCK_MONOTONIC, &ts);
        return (uint64_t)ts.tv_sec * 1000000u + (uint64_t)ts.tv_nsec / 1000u;
}

double rsd_wall_time(void) {
        struct timespec ts;
        clock_gettime(CLOCK_REALTIME, &ts);
        return (double)ts.tv_sec + ts.tv_nsec * 1e-9;
}

void rsd_format_iso8601(double t, char *buf, size_t n) {
        time_t sec = (time_t)t;
        struct tm tm;
        gmtime_r(&sec, &tm);
        int ms = (int)((t - (double)sec) * 1000.0);
        if (ms < 0) ms = 0;
        if (ms > 999) ms = 999;
        snprintf(buf, n, "%04d-%02d-%02dT%02d:%02d:%02d.%03dZ", tm.tm_year + 1900, tm.tm_mon + 1,
                 tm.tm_mday, tm.tm_hour, tm.tm_min, tm.tm_sec, ms);
}

int rsd_write_file_atomic(const char *path, const void *data, size_t len) {
        char *tmp = NULL;
        if (asprintf(&tmp, "%s.tmp.%d", path, (int)getpid()) < 0)
                return -ENOMEM;
        int fd = open(tmp, O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
        if (fd < 0) {
                int r = -errno;
                free(tmp);
                return r;
        }
        const char *p = data;
        size_t left = len;
        int r = 0;
        while (left > 0) {
                ssize_t w = write(fd, p, left);
                if (w < 0) {
                        if (errno == EINTR)
                                continue;
                        r = -errno;
                        break;
                }
                p += w;
                left -= (size_t)w;
        }
        if (r == 0 && fsync(fd) < 0)
                r = -errno;
        if (close(fd) < 0 && r == 0)
                r = -errno;
        if (r == 0 && rename(tmp, path) < 0)
                r = -errno;
        if (r < 0)
                unlink(tmp);
        free(tmp);
        if (r < 0)
                return r;
        /* the rename is durable only once the directory entry is */
        char *dir = strdup(path);
        if (!dir)
                return -ENOMEM;
        int dfd = open(dirname(dir), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
        free(dir);
        if (dfd < 0)
                return -errno;
        if (fsync(dfd) < 0)
                r = -errno;
        close(dfd);
        return r;
}

int rsd_mkdir_p(const char *path, unsigned mode) {
        char buf[PATH_MAX];
        size_t n = strlen(path);
        if (n == 0 || n >= sizeof(buf))
                return -ENAMETOOLONG;
        memcpy(buf, path, n + 1);
        for (char *p = buf + 1; *p; p++) {
                if (*p != '/')
                        continue;
                *p = 0;
                if (mkdir(buf, mode) < 0 && errno != EEXIST)
                        return -errno;
                *p = '/';
        }
        if (mkdir(buf, mode) < 0 && errno != EEXIST)
                return -errno;
        return 0;
}

void rsd_rng_seed(rsd_rng *r, uint64_t seed) {
        uint64_t x = seed;
        for (int i = 0; i < 4; i++) {
                x += 0x9e3779b97f4a7c15ull;
                r->s[i] = rsd_hash64(x);
        }
}

static inline uint64_t rotl(uint64_t x, int k) {
        return (x << k) | (x >> (64 - k));
}

uint64_t rsd_rng_next(rsd_rng *r) {
        uint64_t *s = r->s;
        uint64_t result = rotl(s[1] * 5, 7) * 9;
        uint64_t t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = rotl(s[3], 45);
        return result;
}

double rsd_rng_uniform(rsd_rng *r) {
        return (double)(rsd_rng_next(r) >> 11) * 0x1.0p-53;
}

double rsd_rng_gauss(rsd_rng *r) {
        /* Box–Muller; one of the pair is discarded, which keeps the state small and the
         * stream position a pure function of the draw count. */
        double u1 = rsd_rng_uniform(r), u2 = rsd_rng_uniform(r);
        if (u1 < 1e-300)
                u1 = 1e-300;
        return sqrt(-2.0 * log(u1)) * cos(2.0 * M_PI * u2);
}

uint64_t rsd_memory_budget(void) {
        long pages = sysconf(_SC_PHYS_PAGES), size = sysconf(_SC_PAGESIZE);
        if (pages <= 0 || size <= 0)
                return UINT64_C(4) << 30;
        return (uint64_t)pages * (uint64_t)size / 2;
}

/* ---- the ziggurat (Marsaglia & Tsang, "The Ziggurat Method for Generating Random
 * Variables", 2000): 128 layers of equal area under the half-normal density ---- */

#define ZIG_LAYERS 128
#define ZIG_R 3.442619855899           /* start of the tail */
#define ZIG_V 9.91256303526217e-3      /* area of each layer */

static uint32_t zig_k[ZIG_LAYERS];     /* accept |hz| < k[i] without evaluating the density */
static double zig_w[ZIG_LAYERS];       /* x = hz * w[i] */
static double zig_f[ZIG_LAYERS];       /* density at the layer's right edge */

__attribute__((constructor)) static void zig_tables(void) {
        const double m = 2147483648.0; /* 2^31: hz is a signed 32-bit magnitude */
        double dn = ZIG_R, tn = dn;
        double q = ZIG_V / exp(-0.5 * dn * dn);
        zig_k[0] = (uint32_t)(dn / q * m);
        zig_k[1] = 0;
        zig_w[0] = q / m;
        zig_w[ZIG_LAYERS - 1] = dn / m;
        zig_f[0] = 1.0;
        zig_f[ZIG_LAYERS - 1] = exp(-0.5 * dn * dn);
        for (int i = ZIG_LAYERS - 2; i >= 1; i--) {
                dn = sqrt(-2.0 * log(ZIG_V / dn + exp(-0.5 * dn * dn)));
                zig_k[i + 1] = (uint32_t)(dn / tn * m);
                tn = dn;
                zig_f[i] = exp(-0.5 * dn * dn);
                zig_w[i] = dn / m;
        }
}

double rsd_gauss_from(uint64_t u, rsd_splitmix *r) {
        for (;;) {
                int i = (int)(u & (ZIG_LAYERS - 1));
                int32_t hz = (int32_t)(uint32_t)(u >> 8);
                uint32_t mag = hz < 0 ? (uint32_t)(-(int64_t)hz) : (uint32_t)hz;
                double x = hz * zig_w[i];
                if (mag < zig_k[i])
                        return x;
                if (i == 0) {
                        /* the tail beyond R, by Marsaglia's exponential rejection */
                        double t, y;
                        do {
                                t = -log(1.0 - rsd_splitmix_uniform(r)) / ZIG_R;
                                y = -log(1.0 - rsd_splitmix_uniform(r));
                        } while (y + y < t * t);
                        return hz > 0 ? ZIG_R + t : -ZIG_R - t;
                }
                double f = zig_f[i] + rsd_splitmix_uniform(r) * (zig_f[i - 1] - zig_f[i]);
                if (f < exp(-0.5 * x * x))
                        return x;
                u = rsd_splitmix_next(r);
        }
}

double rsd_splitmix_gauss(rsd_splitmix *r) {
        return rsd_gauss_from(rsd_splitmix_next(r), r);
}
