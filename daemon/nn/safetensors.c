/* safetensors reader (views into the caller's buffer) and writer (to memory). */
#include <cJSON.h>
#include <errno.h>
#include <math.h>
#include <stdarg.h>
#include <stdbool.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "daemon/nn/safetensors.h"

/* The reference implementation refuses headers above 100 MB; so do we. */
#define HEADER_MAX ((uint64_t)100 << 20)

static const struct {
        const char *name;
        rsd_st_dtype dtype;
        size_t size;
} dtypes[] = {
        { "F32", RSD_ST_F32, 4 }, { "I64", RSD_ST_I64, 8 }, { "F64", RSD_ST_F64, 8 }, { "U8", RSD_ST_U8, 1 },
};

static int fail(char *err, size_t errlen, const char *fmt, ...) {
        if (err && errlen) {
                va_list ap;
                va_start(ap, fmt);
                vsnprintf(err, errlen, fmt, ap);
                va_end(ap);
        }
        return -EBADMSG;
}

static uint64_t le64(const uint8_t *p) {
        uint64_t v = 0;
        for (int i = 7; i >= 0; i--)
                v = v << 8 | p[i];
        return v;
}

/* A JSON number that is an exact non-negative integer below 2^53. */
static bool get_u53(const cJSON *j, uint64_t *out) {
        if (!cJSON_IsNumber(j))
                return false;
        double d = j->valuedouble;
        if (!(d >= 0 && d <= 9007199254740992.0) || floor(d) != d)
                return false;
        *out = (uint64_t)d;
        return true;
}

void rsd_st_reader_done(rsd_st_reader *r) {
        if (!r)
                return;
        for (int i = 0; i < r->n; i++)
                free(r->t[i].name);
        free(r->t);
        free(r->metadata_json);
        *r = (rsd_st_reader){ 0 };
}

int rsd_st_parse(const uint8_t *buf, size_t len, rsd_st_reader *r, char *err, size_t errlen) {
        *r = (rsd_st_reader){ 0 };
        if (len < 8)
                return fail(err, errlen, "file of %zu bytes is too short for a safetensors header", len);
        uint64_t hlen = le64(buf);
        if (hlen > HEADER_MAX || hlen > len - 8)
                return fail(err, errlen, "header length %llu does not fit the file of %zu bytes",
                            (unsigned long long)hlen, len);
        const uint8_t *data = buf + 8 + hlen;
        size_t data_len = len - 8 - (size_t)hlen;
        cJSON *root = cJSON_ParseWithLength((const char *)buf + 8, (size_t)hlen);
        if (!cJSON_IsObject(root)) {
                cJSON_Delete(root);
                return fail(err, errlen, "header is not a JSON object");
        }
        int k = 0, count = cJSON_GetArraySize(root);
        r->t = calloc(count ? count : 1, sizeof(*r->t));
        if (!r->t) {
                cJSON_Delete(root);
                return -ENOMEM;
        }
        const cJSON *e;
        cJSON_ArrayForEach(e, root) {
                if (!e->string) {
                        k = fail(err, errlen, "header entry without a name");
                        goto out;
                }
                if (strcmp(e->string, "__metadata__") == 0) {
                        const cJSON *m;
                        if (!cJSON_IsObject(e)) {
                                k = fail(err, errlen, "__metadata__ is not an object");
                                goto out;
                        }
                        cJSON_ArrayForEach(m, e) if (!cJSON_IsString(m)) {
                                k = fail(err, errlen, "__metadata__ value \"%s\" is not a string", m->string);
                                goto out;
                        }
                        free(r->metadata_json);
                        r->metadata_json = cJSON_PrintUnformatted(e);
                        if (!r->metadata_json) {
                                k = -ENOMEM;
                                goto out;
                        }
                        continue;
                }
                if (rsd_st_find(r, e->string)) {
                        k = fail(err, errlen, "tensor \"%s\" appears twice", e->string);
                        goto out;
                }
                rsd_st_tensor *t = &r->t[r->n];
                const cJSON *dt = cJSON_GetObjectItemCaseSensitive(e, "dtype");
                const cJSON *sh = cJSON_GetObjectItemCaseSensitive(e, "shape");
                const cJSON *off = cJSON_GetObjectItemCaseSensitive(e, "data_offsets");
                if (!cJSON_IsString(dt) || !cJSON_IsArray(sh) || !cJSON_IsArray(off) || cJSON_GetArraySize(off) != 2) {
                        k = fail(err, errlen, "tensor \"%s\" lacks dtype, shape or data_offsets", e->string);
                        goto out;
                }
                t->dtype = RSD_ST_OTHER;
                size_t esize = 0;
                for (size_t d = 0; d < sizeof(dtypes) / sizeof(dtypes[0]); d++)
                        if (strcmp(dt->valuestring, dtypes[d].name) == 0) {
                                t->dtype = dtypes[d].dtype;
                                esize = dtypes[d].size;
                        }
                t->ndim = cJSON_GetArraySize(sh);
                if (t->ndim > 8) {
                        k = fail(err, errlen, "tensor \"%s\" has %d dimensions, more than 8", e->string, t->ndim);
                        goto out;
                }
                /* Element count with an overflow guard: no dimension product beyond the file. */
                uint64_t elems = 1;
                for (int d = 0; d < t->ndim; d++) {
                        uint64_t v;
                        if (!get_u53(cJSON_GetArrayItem(sh, d), &v)) {
                                k = fail(err, errlen, "tensor \"%s\" has a bad shape", e->string);
                                goto out;
                        }
                        t->shape[d] = (int64_t)v;
                        elems = v == 0 ? 0 : (elems > UINT64_MAX / v ? UINT64_MAX : elems * v);
                }
                uint64_t b, en;
                if (!get_u53(cJSON_GetArrayItem(off, 0), &b) || !get_u53(cJSON_GetArrayItem(off, 1), &en) || b > en ||
                    en > data_len) {
                        k = fail(err, errlen, "tensor \"%s\" has data_offsets outside the %zu data bytes", e->string,
                                 data_len);
                        goto out;
                }
                if (esize && (elems > UINT64_MAX / esize || elems * esize != en - b)) {
                        k = fail(err, errlen, "tensor \"%s\" has %llu bytes for its shape's %llu", e->string,
                                 (unsigned long long)(en - b), (unsigned long long)(elems * esize));
                        goto out;
                }
                t->name = strdup(e->string);
                if (!t->name) {
                        k = -ENOMEM;
                        goto out;
                }
                t->data = data + b;
                t->nbytes = (size_t)(en - b);
                r->n++;
        }
out:
        cJSON_Delete(root);
        if (k < 0)
                rsd_st_reader_done(r);
        return k;
}

const rsd_st_tensor *rsd_st_find(const rsd_st_reader *r, const char *name) {
        for (int i = 0; i < r->n; i++)
                if (strcmp(r->t[i].name, name) == 0)
                        return &r->t[i];
        return NULL;
}

char *rsd_st_metadata(const rsd_st_reader *r, const char *key) {
        if (!r->metadata_json)
                return NULL;
        cJSON *m = cJSON_Parse(r->metadata_json);
        const cJSON *v = cJSON_GetObjectItemCaseSensitive(m, key);
        char *s = cJSON_IsString(v) ? strdup(v->valuestring) : NULL;
        cJSON_Delete(m);
        return s;
}

int rsd_st_read_f32(const rsd_st_reader *r, const char *name, float *out, size_t n) {
        const rsd_st_tensor *t = rsd_st_find(r, name);
        if (!t)
                return -ENOENT;
        if (t->dtype != RSD_ST_F32 || t->nbytes != n * sizeof(float))
                return -EINVAL;
        /* The file is little-endian, as is every target of rsd. */
        memcpy(out, t->data, t->nbytes);
        return 0;
}

typedef struct entry {
        char *name;
        rsd_st_dtype dtype;
        int ndim;
        int64_t shape[8];
        const void *data;
        size_t nbytes;
} entry;

struct rsd_st_writer {
        entry *e;
        int n, cap;
        cJSON *meta;
};

int rsd_st_writer_new(rsd_st_writer **ret) {
        rsd_st_writer *w = calloc(1, sizeof(*w));
        if (!w)
                return -ENOMEM;
        w->meta = cJSON_CreateObject();
        if (!w->meta) {
                free(w);
                return -ENOMEM;
        }
        *ret = w;
        return 0;
}

void rsd_st_writer_free(rsd_st_writer *w) {
        if (!w)
                return;
        for (int i = 0; i < w->n; i++)
                free(w->e[i].name);
        free(w->e);
        cJSON_Delete(w->meta);
        free(w);
}

int rsd_st_writer_add(rsd_st_writer *w, const char *name, rsd_st_dtype dtype, int ndim, const int64_t *shape,
                      const void *data) {
        size_t esize = 0;
        for (size_t d = 0; d < sizeof(dtypes) / sizeof(dtypes[0]); d++)
                if (dtypes[d].dtype == dtype)
                        esize = dtypes[d].size;
        if (!esize || ndim < 0 || ndim > 8 || strcmp(name, "__metadata__") == 0)
                return -EINVAL;
        if (w->n == w->cap) {
                int cap = w->cap ? 2 * w->cap : 64;
                entry *e = realloc(w->e, cap * sizeof(*e));
                if (!e)
                        return -ENOMEM;
                w->e = e;
                w->cap = cap;
        }
        entry *e = &w->e[w->n];
        *e = (entry){ .dtype = dtype, .ndim = ndim, .data = data, .nbytes = esize };
        for (int d = 0; d < ndim; d++) {
                if (shape[d] < 0)
                        return -EINVAL;
                e->shape[d] = shape[d];
                e->nbytes *= (size_t)shape[d];
        }
        e->name = strdup(name);
        if (!e->name)
                return -ENOMEM;
        w->n++;
        return 0;
}

int rsd_st_writer_metadata(rsd_st_writer *w, const char *key, const char *value) {
        cJSON_DeleteItemFromObjectCaseSensitive(w->meta, key);
        return cJSON_AddStringToObject(w->meta, key, value) ? 0 : -ENOMEM;
}

int rsd_st_writer_finish(rsd_st_writer *w, uint8_t **ret, size_t *ret_len) {
        int r = -ENOMEM;
        char *text = NULL;
        cJSON *root = cJSON_CreateObject();
        if (!root)
                goto out;
        if (cJSON_GetArraySize(w->meta) > 0) {
                cJSON_AddItemToObject(root, "__metadata__", w->meta);
                w->meta = NULL;
        }
        size_t off = 0;
        for (int i = 0; i < w->n; i++) {
                entry *e = &w->e[i];
                cJSON *t = cJSON_AddObjectToObject(root, e->name);
                cJSON *sh = cJSON_AddArrayToObject(t, "shape");
                cJSON *of = cJSON_AddArrayToObject(t, "data_offsets");
                if (!t || !sh || !of || !cJSON_AddStringToObject(t, "dtype", dtypes[e->dtype].name))
                        goto out;
                for (int d = 0; d < e->ndim; d++)
                        cJSON_AddItemToArray(sh, cJSON_CreateNumber((double)e->shape[d]));
                cJSON_AddItemToArray(of, cJSON_CreateNumber((double)off));
                cJSON_AddItemToArray(of, cJSON_CreateNumber((double)(off + e->nbytes)));
                off += e->nbytes;
        }
        text = cJSON_PrintUnformatted(root);
        if (!text)
                goto out;
        size_t tl = strlen(text), hl = (tl + 7) & ~(size_t)7;
        uint8_t *buf = malloc(8 + hl + off);
        if (!buf)
                goto out;
        for (int i = 0; i < 8; i++)
                buf[i] = (uint8_t)((uint64_t)hl >> (8 * i));
        memcpy(buf + 8, text, tl);
        memset(buf + 8 + tl, ' ', hl - tl);
        size_t p = 8 + hl;
        for (int i = 0; i < w->n; i++) {
                if (w->e[i].nbytes)
                        memcpy(buf + p, w->e[i].data, w->e[i].nbytes);
                p += w->e[i].nbytes;
        }
        *ret = buf;
        *ret_len = p;
        r = 0;
out:
        free(text);
        cJSON_Delete(root);
        rsd_st_writer_free(w);
        return r;
}
