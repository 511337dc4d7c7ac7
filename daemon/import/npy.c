/* NumPy .npy reader and writer (numpy.org/doc/stable/reference/generated/numpy.lib.format). */
#include "daemon/import/npy.h"

#include <errno.h>
#include <fcntl.h>
#include <stdarg.h>
#include <stdbool.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <unistd.h>

#include "common/util.h"

#define NPY_MAGIC "\x93NUMPY"
#define NPY_MAGIC_LEN 6

__attribute__((format(printf, 4, 5)))
static void fail(char *err, size_t errlen, const char *name, const char *fmt, ...) {
        char msg[RSD_NPY_ERR_MAX];
        va_list ap;

        va_start(ap, fmt);
        vsnprintf(msg, sizeof(msg), fmt, ap);
        va_end(ap);
        if (err && errlen)
                snprintf(err, errlen, "%s: %s", name, msg);
}

/* Write the message and evaluate to r. */
#define FAIL(r, ...) (fail(err, errlen, name, __VA_ARGS__), (r))

const char *rsd_npy_dtype_name(rsd_npy_dtype t) {
        switch (t) {
        case RSD_NPY_U1: return "uint8";
        case RSD_NPY_U2: return "uint16";
        case RSD_NPY_I2: return "int16";
        case RSD_NPY_I4: return "int32";
        case RSD_NPY_F4: return "float32";
        case RSD_NPY_F8: return "float64";
        }
        return "?";
}

size_t rsd_npy_dtype_size(rsd_npy_dtype t) {
        switch (t) {
        case RSD_NPY_U1: return 1;
        case RSD_NPY_U2: case RSD_NPY_I2: return 2;
        case RSD_NPY_I4: case RSD_NPY_F4: return 4;
        case RSD_NPY_F8: return 8;
        }
        return 0;
}

/* ---- header dict ----------------------------------------------------------------------- */

typedef struct hdr_parser {
        const char *p, *end;
} hdr_parser;

static void skip_ws(hdr_parser *h) {
        while (h->p < h->end && (*h->p == ' ' || *h->p == '\t' || *h->p == '\n' || *h->p == '\r'))
                h->p++;
}

static bool eat(hdr_parser *h, char c) {
        skip_ws(h);
        if (h->p < h->end && *h->p == c) {
                h->p++;
                return true;
        }
        return false;
}

/* A Python string literal without escapes (numpy never writes any in these keys). */
static bool parse_str(hdr_parser *h, char *buf, size_t n) {
        skip_ws(h);
        if (h->p >= h->end || (*h->p != '\'' && *h->p != '"'))
                return false;
        char q = *h->p++;
        size_t k = 0;
        while (h->p < h->end && *h->p != q) {
                if (*h->p == '\\' || k + 1 >= n)
                        return false;
                buf[k++] = *h->p++;
        }
        if (h->p >= h->end)
                return false;
        h->p++;
        buf[k] = 0;
        return true;
}

static bool parse_word(hdr_parser *h, const char *w) {
        size_t n = strlen(w);
        skip_ws(h);
        if ((size_t)(h->end - h->p) < n || memcmp(h->p, w, n) != 0)
                return false;
        h->p += n;
        return true;
}

/* (), (n,), (a, b), (a, b, c): at most 4 dims are parsed so that ndim errors name the count. */
static bool parse_shape(hdr_parser *h, uint64_t *dims, unsigned *ndim) {
        *ndim = 0;
        if (!eat(h, '('))
                return false;
        for (;;) {
                if (eat(h, ')'))
                        return true;
                skip_ws(h);
                if (h->p >= h->end || *h->p < '0' || *h->p > '9')
                        return false;
                uint64_t v = 0;
                while (h->p < h->end && *h->p >= '0' && *h->p <= '9') {
                        v = v * 10 + (uint64_t)(*h->p - '0');
                        if (v > (1ull << 40))
                                v = 1ull << 40;   /* saturate: reported as "over 2^40", not wrapped */
                        h->p++;
                }
                if (h->p < h->end && *h->p == 'L')   /* Python 2 longs */
                        h->p++;
                if (*ndim < 4)
                        dims[*ndim] = v;
                (*ndim)++;
                if (*ndim > 32)
                        return false;
                if (eat(h, ','))
                        continue;
                if (eat(h, ')'))
                        return true;
                return false;
        }
}

typedef struct npy_header {
        char descr[32];
        bool fortran;
        uint64_t dims[4];
        unsigned ndim;
} npy_header;

static int parse_header(const char *s, size_t n, npy_header *out, const char *name, char *err, size_t errlen) {
        hdr_parser h = { s, s + n };
        bool has_descr = false, has_fortran = false, has_shape = false;
        char key[32];

        if (!eat(&h, '{'))
                return FAIL(-EBADMSG, "malformed header: no '{'");
        for (;;) {
                if (eat(&h, '}'))
                        break;
                if (!parse_str(&h, key, sizeof(key)) || !eat(&h, ':'))
                        return FAIL(-EBADMSG, "malformed header near offset %zu", (size_t)(h.p - s));
                if (!strcmp(key, "descr")) {
                        skip_ws(&h);
                        if (h.p < h.end && *h.p == '[')
                                return FAIL(-EMEDIUMTYPE, "unsupported dtype: structured arrays are not supported");
                        if (!parse_str(&h, out->descr, sizeof(out->descr)))
                                return FAIL(-EBADMSG, "malformed header: bad 'descr' value");
                        has_descr = true;
                } else if (!strcmp(key, "fortran_order")) {
                        if (parse_word(&h, "True"))
                                out->fortran = true;
                        else if (parse_word(&h, "False"))
                                out->fortran = false;
                        else
                                return FAIL(-EBADMSG, "malformed header: bad 'fortran_order' value");
                        has_fortran = true;
                } else if (!strcmp(key, "shape")) {
                        if (!parse_shape(&h, out->dims, &out->ndim))
                                return FAIL(-EBADMSG, "malformed header: bad 'shape' value");
                        has_shape = true;
                } else
                        return FAIL(-EBADMSG, "malformed header: unknown key '%s'", key);
                if (eat(&h, ','))
                        continue;
                if (eat(&h, '}'))
                        break;
                return FAIL(-EBADMSG, "malformed header near offset %zu", (size_t)(h.p - s));
        }
        skip_ws(&h);
        if (h.p != h.end)
                return FAIL(-EBADMSG, "malformed header: junk after the dict");
        if (!has_descr || !has_fortran || !has_shape)
                return FAIL(-EBADMSG, "malformed header: missing '%s'",
                            !has_descr ? "descr" : !has_fortran ? "fortran_order" : "shape");
        return 0;
}

/* '<u2' and friends. *swap is set for data of the other byte order. */
static int parse_descr(const char *d, rsd_npy_dtype *t, bool *swap, const char *name, char *err, size_t errlen) {
        const bool host_le = __BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__;
        char order = '=';
        const char *p = d;

        if (*p == '<' || *p == '>' || *p == '|' || *p == '=')
                order = *p++;
        if (!strcmp(p, "u1"))
                *t = RSD_NPY_U1;
        else if (!strcmp(p, "u2"))
                *t = RSD_NPY_U2;
        else if (!strcmp(p, "i2"))
                *t = RSD_NPY_I2;
        else if (!strcmp(p, "i4"))
                *t = RSD_NPY_I4;
        else if (!strcmp(p, "f4"))
                *t = RSD_NPY_F4;
        else if (!strcmp(p, "f8"))
                *t = RSD_NPY_F8;
        else
                return FAIL(-EMEDIUMTYPE, "unsupported dtype '%s' (supported: u1, u2, i2, i4, f4, f8)", d);
        if (order == '|' && *t != RSD_NPY_U1)
                return FAIL(-EMEDIUMTYPE, "unsupported dtype '%s': no byte order for a multi-byte type", d);
        *swap = rsd_npy_dtype_size(*t) > 1 && ((order == '<' && !host_le) || (order == '>' && host_le));
        return 0;
}

static void swap_bytes(uint8_t *p, size_t n, size_t es) {
        for (size_t i = 0; i < n; i++, p += es)
                for (size_t a = 0, b = es - 1; a < b; a++, b--) {
                        uint8_t t = p[a];
                        p[a] = p[b];
                        p[b] = t;
                }
}

/* Parse buf; when owned is true buf is a malloc'ed copy of the file that becomes the data. */
static int parse(uint8_t *buf, size_t len, bool owned, const char *name, rsd_npy_array *out, char *err,
                 size_t errlen) {
        npy_header h = { 0 };
        rsd_npy_dtype t;
        bool swap;
        int k;

        memset(out, 0, sizeof(*out));
        if (len < NPY_MAGIC_LEN + 2) {
                if (len > 0 && memcmp(buf, NPY_MAGIC, RSD_MIN(len, (size_t)NPY_MAGIC_LEN)) == 0)
                        return FAIL(-ENODATA, "truncated at byte %zu: the file ends in the NPY preamble", len);
                return FAIL(-EBADMSG, "not a NumPy .npy file (bad magic: %zu-byte file)", len);
        }
        if (memcmp(buf, NPY_MAGIC, NPY_MAGIC_LEN) != 0)
                return FAIL(-EBADMSG, "not a NumPy .npy file (bad magic)");
        unsigned major = buf[6], minor = buf[7];
        size_t hl, off;
        if (major == 1) {
                if (len < 10)
                        return FAIL(-ENODATA, "truncated at byte %zu: the file ends in the NPY preamble", len);
                hl = (size_t)buf[8] | (size_t)buf[9] << 8;
                off = 10;
        } else if (major == 2 || major == 3) {
                if (len < 12)
                        return FAIL(-ENODATA, "truncated at byte %zu: the file ends in the NPY preamble", len);
                hl = (size_t)buf[8] | (size_t)buf[9] << 8 | (size_t)buf[10] << 16 | (size_t)buf[11] << 24;
                off = 12;
        } else
                return FAIL(-EPROTONOSUPPORT, "NPY format version %u.%u is not supported (1.0, 2.0, 3.0)",
                            major, minor);
        if (minor != 0)
                return FAIL(-EPROTONOSUPPORT, "NPY format version %u.%u is not supported (1.0, 2.0, 3.0)",
                            major, minor);
        if (hl > RSD_NPY_MAX_HEADER)
                return FAIL(-EBADMSG, "implausible header length %zu", hl);
        if (len - off < hl)
                return FAIL(-ENODATA, "truncated at byte %zu: the header needs %zu bytes", len, off + hl);
        if ((k = parse_header((const char *)buf + off, hl, &h, name, err, errlen)) < 0)
                return k;
        if ((k = parse_descr(h.descr, &t, &swap, name, err, errlen)) < 0)
                return k;
        if (h.fortran)
                return FAIL(-EMEDIUMTYPE, "fortran_order True is not supported: save a C-order array "
                            "(numpy.ascontiguousarray)");
        if (h.ndim != 2 && h.ndim != 3)
                return FAIL(-EMEDIUMTYPE, "%u-D array: only 2-D and 3-D arrays are supported", h.ndim);
        size_t es = rsd_npy_dtype_size(t);
        uint64_t n = 1;
        for (unsigned i = 0; i < h.ndim; i++) {
                if (h.dims[i] == 0)
                        return FAIL(-EMEDIUMTYPE, "empty array (dimension %u is 0)", i);
                if (h.dims[i] > RSD_NPY_MAX_DIM)
                        return FAIL(-EFBIG, "absurd shape: dimension %u is %s%llu (limit %u)", i,
                                    h.dims[i] >= 1ull << 40 ? "at least " : "",
                                    (unsigned long long)h.dims[i], RSD_NPY_MAX_DIM);
                n *= h.dims[i];   /* each <= 2^20, at most 3: no overflow */
        }
        if (n > RSD_NPY_MAX_BYTES / es)
                return FAIL(-EFBIG, "absurd shape: %llu elements of %zu bytes exceed the limit of %llu MiB",
                            (unsigned long long)n, es, RSD_NPY_MAX_BYTES >> 20);
        size_t bytes = (size_t)n * es;
        off += hl;
        if (len - off < bytes)
                return FAIL(-ENODATA, "truncated at byte %zu: the data is %zu bytes, the shape needs %zu",
                            len, len - off, bytes);
        if (len - off > bytes)
                return FAIL(-EBADMSG, "data length mismatch: %zu bytes of data, the shape needs %zu "
                            "(trailing bytes)", len - off, bytes);

        uint8_t *data;
        if (owned) {
                memmove(buf, buf + off, bytes);
                data = realloc(buf, bytes);
                if (!data)
                        data = buf;
        } else {
                data = malloc(bytes);
                if (!data)
                        return FAIL(-ENOMEM, "out of memory for %zu bytes", bytes);
                memcpy(data, buf + off, bytes);
        }
        if (swap)
                swap_bytes(data, (size_t)n, es);
        *out = (rsd_npy_array) {
                .dtype = t,
                .ndim = h.ndim,
                .shape = { (size_t)h.dims[0], (size_t)h.dims[1], h.ndim > 2 ? (size_t)h.dims[2] : 1 },
                .n_elems = (size_t)n,
                .elem_size = es,
                .data = data,
                .version_major = major,
                .version_minor = minor,
        };
        return 0;
}

int rsd_npy_parse(const void *buf, size_t len, const char *name, rsd_npy_array *out, char *err,
                  size_t errlen) {
        if (!name)
                name = "(buffer)";
        return parse((uint8_t *)(uintptr_t)(buf ? buf : ""), buf ? len : 0, false, name, out, err, errlen);
}

int rsd_npy_read(const char *path, rsd_npy_array *out, char *err, size_t errlen) {
        const char *name = path;
        struct stat st;
        uint8_t *buf = NULL;
        int fd, k;

        memset(out, 0, sizeof(*out));
        fd = open(path, O_RDONLY | O_CLOEXEC);
        if (fd < 0) {
                k = -errno;
                return FAIL(k, "cannot open: %s", strerror(-k));
        }
        if (fstat(fd, &st) < 0) {
                k = -errno;
                close(fd);
                return FAIL(k, "cannot stat: %s", strerror(-k));
        }
        if (!S_ISREG(st.st_mode)) {
                close(fd);
                return FAIL(-EINVAL, "not a regular file");
        }
        if ((uint64_t)st.st_size > RSD_NPY_MAX_BYTES + RSD_NPY_MAX_HEADER + 16) {
                close(fd);
                return FAIL(-EFBIG, "file of %llu bytes exceeds the limit of %llu MiB",
                            (unsigned long long)st.st_size, RSD_NPY_MAX_BYTES >> 20);
        }
        size_t len = (size_t)st.st_size, done = 0;
        buf = malloc(len ? len : 1);
        if (!buf) {
                close(fd);
                return FAIL(-ENOMEM, "out of memory for %zu bytes", len);
        }
        while (done < len) {
                ssize_t r = read(fd, buf + done, len - done);
                if (r < 0 && errno == EINTR)
                        continue;
                if (r < 0) {
                        k = -errno;
                        close(fd);
                        free(buf);
                        return FAIL(k, "read error: %s", strerror(-k));
                }
                if (r == 0)
                        break;   /* shrank: parse what is there, it reports the truncation */
                done += (size_t)r;
        }
        close(fd);
        k = parse(buf, done, true, name, out, err, errlen);
        if (k < 0)
                free(buf);
        return k;
}

void rsd_npy_array_free(rsd_npy_array *a) {
        if (!a)
                return;
        free(a->data);
        a->data = NULL;
}

double rsd_npy_get(const rsd_npy_array *a, size_t i) {
        const uint8_t *p = (const uint8_t *)a->data + i * a->elem_size;
        switch (a->dtype) {
        case RSD_NPY_U1: return *p;
        case RSD_NPY_U2: { uint16_t v; memcpy(&v, p, 2); return v; }
        case RSD_NPY_I2: { int16_t v; memcpy(&v, p, 2); return v; }
        case RSD_NPY_I4: { int32_t v; memcpy(&v, p, 4); return v; }
        case RSD_NPY_F4: { float v; memcpy(&v, p, 4); return v; }
        case RSD_NPY_F8: { double v; memcpy(&v, p, 8); return v; }
        }
        return 0;
}

/* ---- writer ---------------------------------------------------------------------------- */

static int encode(const char *name, rsd_npy_dtype dtype, const void *data, size_t rows, size_t cols,
                  void **ret, size_t *ret_len, char *err, size_t errlen) {
        const char *descr;
        char hdr[128];

        *ret = NULL;
        *ret_len = 0;
        if (dtype == RSD_NPY_F4)
                descr = "<f4";
        else if (dtype == RSD_NPY_U2)
                descr = "<u2";
        else
                return FAIL(-EINVAL, "the writer supports float32 and uint16, not %s", rsd_npy_dtype_name(dtype));
        if (rows == 0 || cols == 0 || rows > RSD_NPY_MAX_DIM || cols > RSD_NPY_MAX_DIM)
                return FAIL(-EINVAL, "cannot write a %zux%zu array (each side 1..%u)", rows, cols, RSD_NPY_MAX_DIM);
        size_t es = rsd_npy_dtype_size(dtype);
        if ((uint64_t)rows * cols > RSD_NPY_MAX_BYTES / es)
                return FAIL(-EFBIG, "%zux%zu array exceeds the limit of %llu MiB", rows, cols, RSD_NPY_MAX_BYTES >> 20);

        int n = snprintf(hdr, sizeof(hdr), "{'descr': '%s', 'fortran_order': False, 'shape': (%zu, %zu), }",
                         descr, rows, cols);
        /* Pad with spaces and a final '\n' so the data starts 64-byte aligned, as numpy does. */
        size_t hl = (size_t)n + 1;
        hl += (64 - (10 + hl) % 64) % 64;
        size_t bytes = rows * cols * es, total = 10 + hl + bytes;
        uint8_t *out = malloc(total);
        if (!out)
                return FAIL(-ENOMEM, "out of memory for %zu bytes", total);
        memcpy(out, NPY_MAGIC, NPY_MAGIC_LEN);
        out[6] = 1;
        out[7] = 0;
        out[8] = (uint8_t)(hl & 0xff);
        out[9] = (uint8_t)(hl >> 8);
        memcpy(out + 10, hdr, (size_t)n);
        memset(out + 10 + n, ' ', hl - (size_t)n - 1);
        out[10 + hl - 1] = '\n';

        uint8_t *d = out + 10 + hl;
        const uint8_t *s = data;
        /* Little-endian whatever the host. */
        for (size_t i = 0; i < rows * cols; i++, s += es, d += es) {
                if (es == 2) {
                        uint16_t u;
                        memcpy(&u, s, 2);
                        d[0] = (uint8_t)u;
                        d[1] = (uint8_t)(u >> 8);
                } else {
                        uint32_t v;
                        memcpy(&v, s, 4);
                        d[0] = (uint8_t)v;
                        d[1] = (uint8_t)(v >> 8);
                        d[2] = (uint8_t)(v >> 16);
                        d[3] = (uint8_t)(v >> 24);
                }
        }
        *ret = out;
        *ret_len = total;
        return 0;
}

int rsd_npy_encode(rsd_npy_dtype dtype, const void *data, size_t rows, size_t cols, void **ret,
                   size_t *ret_len, char *err, size_t errlen) {
        return encode("npy", dtype, data, rows, cols, ret, ret_len, err, errlen);
}

static int write_npy(const char *path, rsd_npy_dtype t, const void *data, size_t rows, size_t cols,
                     char *err, size_t errlen) {
        const char *name = path;
        void *buf;
        size_t len;
        int k = encode(path, t, data, rows, cols, &buf, &len, err, errlen);
        if (k < 0)
                return k;
        k = rsd_write_file_atomic(path, buf, len);
        free(buf);
        if (k < 0)
                return FAIL(k, "cannot write: %s", strerror(-k));
        return 0;
}

int rsd_npy_write_f32(const char *path, const float *data, size_t rows, size_t cols, char *err,
                      size_t errlen) {
        return write_npy(path, RSD_NPY_F4, data, rows, cols, err, errlen);
}

int rsd_npy_write_u16(const char *path, const uint16_t *data, size_t rows, size_t cols, char *err,
                      size_t errlen) {
        return write_npy(path, RSD_NPY_U2, data, rows, cols, err, errlen);
}
