/* Unit tests of the .npy reader and writer: hand-written files of each format version, error
 * cases, truncations and flips, the writer's layout; then, when the Python given in argv[1]
 * (default /usr/bin/python3) has numpy, files numpy writes and a round trip of our writer
 * through np.load. */
#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/wait.h>
#include <unistd.h>

#include "common/util.h"
#include "daemon/import/npy.h"

static int n_passed, n_failed;

#define CHECK(cond, ...)                                                                       \
        do {                                                                                   \
                if (cond)                                                                      \
                        n_passed++;                                                            \
                else {                                                                         \
                        n_failed++;                                                            \
                        fprintf(stderr, "%s:%d: FAILED %s: ", __FILE__, __LINE__, #cond);      \
                        fprintf(stderr, __VA_ARGS__);                                          \
                        fputc('\n', stderr);                                                   \
                }                                                                              \
        } while (0)

/* Build a file: magic, version, header (padded to 64 like numpy), data. */
static size_t make_npy(uint8_t *out, unsigned major, const char *dict, const void *data, size_t n) {
        size_t pre = major == 1 ? 10 : 12, dl = strlen(dict);
        size_t hl = dl + 1;
        hl += (64 - (pre + hl) % 64) % 64;
        memcpy(out, "\x93NUMPY", 6);
        out[6] = (uint8_t)major;
        out[7] = 0;
        out[8] = (uint8_t)hl;
        out[9] = (uint8_t)(hl >> 8);
        if (major > 1)
                out[10] = out[11] = 0;
        memcpy(out + pre, dict, dl);
        memset(out + pre + dl, ' ', hl - dl - 1);
        out[pre + hl - 1] = '\n';
        memcpy(out + pre + hl, data, n);
        return pre + hl + n;
}

static void test_versions(void) {
        uint8_t buf[1024];
        char err[RSD_NPY_ERR_MAX];
        rsd_npy_array a;

        /* 1.0, '<u2', (2, 3) */
        const uint8_t u2[] = { 1, 0, 2, 0, 3, 0, 0xe8, 0x03, 0xff, 0xff, 0, 1 };
        size_t n = make_npy(buf, 1, "{'descr': '<u2', 'fortran_order': False, 'shape': (2, 3), }", u2, sizeof(u2));
        int r = rsd_npy_parse(buf, n, "a.npy", &a, err, sizeof(err));
        CHECK(r == 0 && a.dtype == RSD_NPY_U2 && a.ndim == 2 && a.shape[0] == 2 && a.shape[1] == 3 && a.n_elems == 6,
              "1.0 <u2: %d %s", r, r < 0 ? err : "");
        if (r == 0) {
                const uint16_t *d = a.data;
                CHECK(d[0] == 1 && d[3] == 1000 && d[4] == 65535 && d[5] == 256 && rsd_npy_get(&a, 3) == 1000,
                      "u2 values %u %u %u", d[0], d[3], d[4]);
                CHECK(a.version_major == 1, "version %u", a.version_major);
        }
        rsd_npy_array_free(&a);

        /* 2.0, '<f4', (2, 2), double quotes and no trailing comma */
        float f4[4] = { 0.5f, -1.25f, 3.0e-3f, 1000.0f };
        n = make_npy(buf, 2, "{\"descr\": \"<f4\", \"fortran_order\": False, \"shape\": (2,2)}", f4, sizeof(f4));
        r = rsd_npy_parse(buf, n, "b.npy", &a, err, sizeof(err));
        CHECK(r == 0 && a.dtype == RSD_NPY_F4 && ((float *)a.data)[1] == -1.25f && a.version_major == 2,
              "2.0 <f4: %d %s", r, r < 0 ? err : "");
        rsd_npy_array_free(&a);

        /* 3.0, '|u1', (2, 2, 3) */
        uint8_t u1[12];
        for (int i = 0; i < 12; i++)
                u1[i] = (uint8_t)(i * 20);
        n = make_npy(buf, 3, "{'descr': '|u1', 'fortran_order': False, 'shape': (2, 2, 3), }", u1, sizeof(u1));
        r = rsd_npy_parse(buf, n, "c.npy", &a, err, sizeof(err));
        CHECK(r == 0 && a.dtype == RSD_NPY_U1 && a.ndim == 3 && a.shape[2] == 3 && ((uint8_t *)a.data)[11] == 220,
              "3.0 |u1 3-D: %d %s", r, r < 0 ? err : "");
        rsd_npy_array_free(&a);

        /* Big-endian '>i2', '>f8', '>i4' are converted; Python 2 'L' suffixes. */
        const uint8_t i2be[] = { 0xff, 0xfe, 0x01, 0x00 };   /* -2, 256 */
        n = make_npy(buf, 1, "{'descr': '>i2', 'fortran_order': False, 'shape': (1L, 2L), }", i2be, sizeof(i2be));
        r = rsd_npy_parse(buf, n, "d.npy", &a, err, sizeof(err));
        CHECK(r == 0 && ((int16_t *)a.data)[0] == -2 && ((int16_t *)a.data)[1] == 256, ">i2: %d %s", r, r < 0 ? err : "");
        rsd_npy_array_free(&a);
        const uint8_t f8be[] = { 0x40, 0x09, 0x21, 0xfb, 0x54, 0x44, 0x2d, 0x18 };   /* pi */
        n = make_npy(buf, 1, "{'descr': '>f8', 'fortran_order': False, 'shape': (1, 1), }", f8be, sizeof(f8be));
        r = rsd_npy_parse(buf, n, "e.npy", &a, err, sizeof(err));
        CHECK(r == 0 && ((double *)a.data)[0] == M_PI, ">f8: %d %s", r, r < 0 ? err : "");
        rsd_npy_array_free(&a);
        const uint8_t i4le[] = { 0xff, 0xff, 0xff, 0x7f, 0, 0, 0, 0x80 };
        n = make_npy(buf, 1, "{'descr': '<i4', 'fortran_order': False, 'shape': (2, 1), }", i4le, sizeof(i4le));
        r = rsd_npy_parse(buf, n, "f.npy", &a, err, sizeof(err));
        CHECK(r == 0 && ((int32_t *)a.data)[0] == INT32_MAX && ((int32_t *)a.data)[1] == INT32_MIN, "<i4: %d %s", r,
              r < 0 ? err : "");
        rsd_npy_array_free(&a);
}

static void expect(const uint8_t *buf, size_t n, int want, const char *needle, const char *what) {
        char err[RSD_NPY_ERR_MAX] = "";
        rsd_npy_array a;
        int r = rsd_npy_parse(buf, n, "bad.npy", &a, err, sizeof(err));
        CHECK(r == want && strstr(err, needle) && strstr(err, "bad.npy") && !a.data,
              "%s: got %d (want %d) \"%s\" (want \"%s\")", what, r, want, err, needle);
        if (r == want)
                printf("  %s -> %s\n", what, err);
        rsd_npy_array_free(&a);
}

static void test_errors(void) {
        uint8_t buf[1024];
        uint16_t d6[6] = { 0 };
        size_t n;

        expect((const uint8_t *)"PK\x03\x04 not numpy", 16, -EBADMSG, "bad magic", "zip file");
        expect((const uint8_t *)"\x93NUMPY\x01", 7, -ENODATA, "truncated", "cut preamble");
        n = make_npy(buf, 1, "{'descr': '<u2', 'fortran_order': False, 'shape': (2, 3), }", d6, sizeof(d6));
        expect(buf, 40, -ENODATA, "truncated at byte 40", "cut header");
        expect(buf, n - 1, -ENODATA, "truncated", "cut data");
        memcpy(buf + n, "xx", 2);
        expect(buf, n + 2, -EBADMSG, "trailing bytes", "data too long");
        n = make_npy(buf, 1, "{'descr': '<u2', 'fortran_order': True, 'shape': (2, 3), }", d6, sizeof(d6));
        expect(buf, n, -EMEDIUMTYPE, "fortran_order", "fortran order");
        n = make_npy(buf, 1, "{'descr': '<i8', 'fortran_order': False, 'shape': (2, 3), }", d6, sizeof(d6));
        expect(buf, n, -EMEDIUMTYPE, "unsupported dtype '<i8'", "int64");
        n = make_npy(buf, 1, "{'descr': '<c8', 'fortran_order': False, 'shape': (1, 1), }", d6, 8);
        expect(buf, n, -EMEDIUMTYPE, "unsupported dtype", "complex");
        n = make_npy(buf, 1, "{'descr': [('a', '<f4')], 'fortran_order': False, 'shape': (1, 1), }", d6, 4);
        expect(buf, n, -EMEDIUMTYPE, "structured", "structured dtype");
        n = make_npy(buf, 1, "{'descr': '|u2', 'fortran_order': False, 'shape': (2, 3), }", d6, sizeof(d6));
        expect(buf, n, -EMEDIUMTYPE, "byte order", "|u2");
        n = make_npy(buf, 1, "{'descr': '<u2', 'fortran_order': False, 'shape': (12,), }", d6, sizeof(d6));
        expect(buf, n, -EMEDIUMTYPE, "1-D", "1-D");
        n = make_npy(buf, 1, "{'descr': '<u2', 'fortran_order': False, 'shape': (1, 2, 3, 1), }", d6, sizeof(d6));
        expect(buf, n, -EMEDIUMTYPE, "4-D", "4-D");
        n = make_npy(buf, 1, "{'descr': '<u2', 'fortran_order': False, 'shape': (100000, 100000), }", d6, sizeof(d6));
        expect(buf, n, -EFBIG, "absurd shape", "10^10 elements");
        n = make_npy(buf, 1, "{'descr': '<u2', 'fortran_order': False, 'shape': (99999999999999999999, 1), }", d6, 2);
        expect(buf, n, -EFBIG, "absurd shape", "huge dimension");
        n = make_npy(buf, 1, "{'descr': '<u2', 'fortran_order': False, 'shape': (0, 3), }", d6, 0);
        expect(buf, n, -EMEDIUMTYPE, "empty", "empty array");
        n = make_npy(buf, 1, "{'descr': '<u2', 'fortran_order': False, }", d6, sizeof(d6));
        expect(buf, n, -EBADMSG, "missing 'shape'", "no shape");
        n = make_npy(buf, 1, "{'descr': '<u2', 'fortran_order': Maybe, 'shape': (2, 3), }", d6, sizeof(d6));
        expect(buf, n, -EBADMSG, "fortran_order", "bad bool");
        n = make_npy(buf, 1, "{'descr': '<u2', 'shape': (2, 3), 'fortran_order': False, 'x': 1}", d6, sizeof(d6));
        expect(buf, n, -EBADMSG, "unknown key", "extra key");
        n = make_npy(buf, 1, "['descr', '<u2']", d6, sizeof(d6));
        expect(buf, n, -EBADMSG, "malformed header", "not a dict");
        n = make_npy(buf, 1, "{'descr': '<u2', 'fortran_order': False, 'shape': (2, 3), }", d6, sizeof(d6));
        buf[6] = 4;
        expect(buf, n, -EPROTONOSUPPORT, "version 4.0", "version 4");
        buf[6] = 1;
        buf[8] = 0xff;
        buf[9] = 0xff;
        expect(buf, n, -ENODATA, "truncated", "header length past the end");

        char err[RSD_NPY_ERR_MAX];
        rsd_npy_array a;
        int r = rsd_npy_read("/nonexistent/x.npy", &a, err, sizeof(err));
        CHECK(r == -ENOENT && strstr(err, "/nonexistent/x.npy"), "missing file: %d %s", r, err);

        /* Every truncation of a valid file fails; flips never crash. */
        n = make_npy(buf, 1, "{'descr': '<u2', 'fortran_order': False, 'shape': (2, 3), }", d6, sizeof(d6));
        int bad = 0;
        for (size_t k = 0; k < n; k++) {
                r = rsd_npy_parse(buf, k, "cut.npy", &a, err, sizeof(err));
                bad += !(r < 0 && strstr(err, "cut.npy"));
                rsd_npy_array_free(&a);
        }
        CHECK(bad == 0, "%d truncations of %zu parsed", bad, n);
        uint8_t flip[1024];
        for (size_t k = 0; k < n * 8; k++) {
                memcpy(flip, buf, n);
                flip[k / 8] ^= (uint8_t)(1u << (k % 8));
                r = rsd_npy_parse(flip, n, "flip.npy", &a, err, sizeof(err));
                if (r == 0)
                        for (size_t i = 0; i < a.n_elems; i++)
                                (void)rsd_npy_get(&a, i);
                rsd_npy_array_free(&a);
        }
        n_passed++;
}

static void test_writer(const char *dir) {
        char err[RSD_NPY_ERR_MAX];
        float f[6] = { 0.5f, 1.0f, -2.0f, 1e-6f, 3.4e38f, 0 };
        void *enc;
        size_t len;
        rsd_npy_array a;

        int r = rsd_npy_encode(RSD_NPY_F4, f, 2, 3, &enc, &len, err, sizeof(err));
        CHECK(r == 0 && len == 128 + 24, "encode f4 2x3: %d, %zu bytes", r, len);
        if (r == 0 && enc) {
                const uint8_t *p = enc;
                size_t hl = p[8] | p[9] << 8;
                CHECK((10 + hl) % 64 == 0 && p[10 + hl - 1] == '\n' && p[6] == 1 && p[7] == 0, "layout: header %zu", hl);
                CHECK(memmem(p, 10 + hl, "'descr': '<f4'", 14) && memmem(p, 10 + hl, "'shape': (2, 3)", 15),
                      "header text %.*s", (int)hl, p + 10);
                r = rsd_npy_parse(enc, len, "enc.npy", &a, err, sizeof(err));
                CHECK(r == 0 && a.dtype == RSD_NPY_F4 && a.shape[0] == 2 && a.shape[1] == 3 &&
                      !memcmp(a.data, f, sizeof(f)), "re-read: %d %s", r, r < 0 ? err : "");
                rsd_npy_array_free(&a);
                free(enc);
        }
        r = rsd_npy_encode(RSD_NPY_F8, f, 2, 3, &enc, &len, err, sizeof(err));
        CHECK(r == -EINVAL && !enc, "f8 is not written: %d %s", r, err);
        r = rsd_npy_encode(RSD_NPY_U2, f, 0, 3, &enc, &len, err, sizeof(err));
        CHECK(r == -EINVAL, "0 rows refused: %d %s", r, err);

        char path[512];
        uint16_t u[480 * 2];
        for (int i = 0; i < 960; i++)
                u[i] = (uint16_t)(i * 67);
        snprintf(path, sizeof(path), "%s/u16.npy", dir);
        r = rsd_npy_write_u16(path, u, 480, 2, err, sizeof(err));
        CHECK(r == 0, "write u16: %d %s", r, r < 0 ? err : "");
        r = rsd_npy_read(path, &a, err, sizeof(err));
        CHECK(r == 0 && a.dtype == RSD_NPY_U2 && a.shape[0] == 480 && !memcmp(a.data, u, sizeof(u)), "read back u16: %d %s",
              r, r < 0 ? err : "");
        rsd_npy_array_free(&a);
        r = rsd_npy_write_f32("/nonexistent/dir/x.npy", f, 2, 3, err, sizeof(err));
        CHECK(r == -ENOENT && strstr(err, "/nonexistent/dir/x.npy"), "write to a missing dir: %d %s", r, err);
}

/* ---- numpy ----------------------------------------------------------------------------- */

static int run(const char *cmd) {
        int st = system(cmd);
        return st == -1 ? -1 : WIFEXITED(st) ? WEXITSTATUS(st) : 128;
}

/* Value of element i as the Python script makes it, per dtype kind. */
static double expected(const char *descr, size_t i) {
        char kind = descr[1];
        if (kind == 'f')
                return (double)(int)(i % 1000) * 0.25 - 7.5;
        if (kind == 'i')
                return (double)((long)(i * 37 % 20011) - 10000);
        return (double)(i * 37 % (descr[2] == '1' ? 251 : 65521));
}

static void test_numpy(const char *python, const char *dir) {
        char cmd[4096];

        snprintf(cmd, sizeof(cmd), "'%s' -c 'import numpy' >/dev/null 2>&1", python);
        if (run(cmd) != 0) {
                printf("test_npy: %s has no numpy: skipping the numpy part\n", python);
                return;
        }
        /* numpy writes every dtype, both byte orders, 2-D and 3-D, versions 1.0, 2.0, 3.0. */
        static const char *const descrs[] = { "<u2", "<u1", "|u1", "<f4", "<f8", "<i2", "<i4",
                                               ">u2", ">i2", ">i4", ">f4", ">f8" };
        FILE *py;
        snprintf(cmd, sizeof(cmd), "%s/gen.py", dir);
        py = fopen(cmd, "w");
        if (!py) {
                CHECK(0, "cannot write %s", cmd);
                return;
        }
        fprintf(py,
                "import numpy as np, sys\n"
                "d = sys.argv[1]\n"
                "def vals(descr, n):\n"
                "    i = np.arange(n, dtype=np.int64)\n"
                "    k = descr[1]\n"
                "    if k == 'f': return (i %% 1000) * 0.25 - 7.5\n"
                "    if k == 'i': return (i * 37 %% 20011) - 10000\n"
                "    return i * 37 %% (251 if descr[2] == '1' else 65521)\n"
                "descrs = %s\n"
                "shapes = [(48, 64), (12, 16, 3)]\n"
                "for j, de in enumerate(descrs):\n"
                "    for s, shape in enumerate(shapes):\n"
                "        a = vals(de, int(np.prod(shape))).astype(np.dtype(de)).reshape(shape)\n"
                "        v = [(1, 0), (2, 0), (3, 0)][(j + s) %% 3]\n"
                "        with open('%%s/t%%d_%%d.npy' %% (d, j, s), 'wb') as f:\n"
                "            np.lib.format.write_array(f, a, version=v)\n"
                "np.save(d + '/fortran.npy', np.asfortranarray(np.zeros((3, 4), np.float32)))\n"
                "np.save(d + '/big.npy', np.zeros((3, 4), np.int64))\n",
                "['<u2', '<u1', '|u1', '<f4', '<f8', '<i2', '<i4', '>u2', '>i2', '>i4', '>f4', '>f8']");
        fclose(py);
        snprintf(cmd, sizeof(cmd), "'%s' '%s/gen.py' '%s'", python, dir, dir);
        int rc = run(cmd);
        CHECK(rc == 0, "numpy generation exited %d", rc);
        if (rc != 0)
                return;

        int n_files = 0;
        for (size_t j = 0; j < RSD_ARRAY_SIZE(descrs); j++)
                for (int s = 0; s < 2; s++) {
                        char path[512], err[RSD_NPY_ERR_MAX];
                        rsd_npy_array a;
                        snprintf(path, sizeof(path), "%s/t%zu_%d.npy", dir, j, s);
                        int r = rsd_npy_read(path, &a, err, sizeof(err));
                        CHECK(r == 0, "%s (%s): %d %s", path, descrs[j], r, err);
                        if (r < 0)
                                continue;
                        size_t want_n = s == 0 ? 48 * 64 : 12 * 16 * 3;
                        CHECK(a.ndim == (unsigned)(s + 2) && a.n_elems == want_n && a.shape[0] == (s ? 12u : 48u),
                              "%s: shape ndim %u n %zu", descrs[j], a.ndim, a.n_elems);
                        CHECK(a.version_major == (unsigned)((j + s) % 3 + 1), "%s: version %u", descrs[j], a.version_major);
                        size_t bad = 0;
                        for (size_t i = 0; i < a.n_elems; i++)
                                bad += rsd_npy_get(&a, i) != expected(descrs[j], i);
                        CHECK(bad == 0, "%s shape %d: %zu wrong values (e.g. [1] = %g, want %g)", descrs[j], s, bad,
                              rsd_npy_get(&a, 1), expected(descrs[j], 1));
                        rsd_npy_array_free(&a);
                        n_files++;
                }
        printf("test_npy: read %d files numpy wrote\n", n_files);

        char path[512], err[RSD_NPY_ERR_MAX];
        rsd_npy_array a;
        snprintf(path, sizeof(path), "%s/fortran.npy", dir);
        int r = rsd_npy_read(path, &a, err, sizeof(err));
        CHECK(r == -EMEDIUMTYPE && strstr(err, "fortran_order"), "numpy fortran: %d %s", r, err);
        snprintf(path, sizeof(path), "%s/big.npy", dir);
        r = rsd_npy_read(path, &a, err, sizeof(err));
        CHECK(r == -EMEDIUMTYPE && strstr(err, "<i8"), "numpy int64: %d %s", r, err);

        /* Round trip of the writer: proxy_gt-like float32 metres and a uint16 depth image. */
        enum { H = 48, W = 64 };
        float *fm = malloc(H * W * sizeof(float));
        uint16_t *um = malloc(H * W * sizeof(uint16_t));
        for (int i = 0; i < H * W; i++) {
                fm[i] = i % 7 == 0 ? NAN : 0.3f + (float)i * 0.001f;
                um[i] = (uint16_t)(i * 13);
        }
        char fpath[512], upath[512];
        snprintf(fpath, sizeof(fpath), "%s/proxy_gt.npy", dir);
        snprintf(upath, sizeof(upath), "%s/depth_u16.npy", dir);
        CHECK(rsd_npy_write_f32(fpath, fm, H, W, err, sizeof(err)) == 0, "write f32: %s", err);
        CHECK(rsd_npy_write_u16(upath, um, H, W, err, sizeof(err)) == 0, "write u16: %s", err);
        snprintf(cmd, sizeof(cmd),
                 "'%s' -c \"import numpy as np, sys\n"
                 "f = np.load('%s'); u = np.load('%s')\n"
                 "i = np.arange(%d * %d)\n"
                 "ef = (0.3 + i.astype(np.float32) * np.float32(0.001)).astype(np.float32); ef[i %% 7 == 0] = np.nan\n"
                 "ok = f.dtype == np.float32 and f.shape == (%d, %d) and f.flags.c_contiguous\n"
                 "ok = ok and np.array_equal(f.ravel(), ef, equal_nan=True)\n"
                 "ok = ok and u.dtype == np.uint16 and u.shape == (%d, %d) and np.array_equal(u.ravel(), (i * 13) %% 65536)\n"
                 "sys.exit(0 if ok else 1)\"",
                 python, fpath, upath, H, W, H, W, H, W);
        rc = run(cmd);
        CHECK(rc == 0, "np.load of our float32 and uint16 files: exit %d", rc);
        if (rc == 0)
                printf("test_npy: numpy loads our float32 and uint16 files\n");
        free(fm);
        free(um);
}

int main(int argc, char **argv) {
        const char *python = argc > 1 ? argv[1] : "/usr/bin/python3";
        char dir[] = "/tmp/rsd-test-npy-XXXXXX";

        if (!mkdtemp(dir)) {
                perror("mkdtemp");
                return 1;
        }
        test_versions();
        test_errors();
        test_writer(dir);
        test_numpy(python, dir);

        char cmd[600];
        snprintf(cmd, sizeof(cmd), "rm -rf '%s'", dir);
        if (run(cmd) != 0)
                fprintf(stderr, "test_npy: could not remove %s\n", dir);
        printf("test_npy: %d passed, %d failed\n", n_passed, n_failed);
        return n_failed ? 1 : 0;
}
