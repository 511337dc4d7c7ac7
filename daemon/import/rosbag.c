/* ROS bag 2.0 reader. Layout (wiki.ros.org/Bags/Format/2.0):
 *   "#ROSBAG V2.0\n", then records: uint32 header_len, header (fields: uint32 len, "name=value"),
 *   uint32 data_len, data. The bag header record (op 3) is padded to 4096 bytes and points at the
 *   index section (connection records op 7 and chunk info records op 6) after the chunks.
 *   Chunks (op 5) hold connection and message data (op 2) records, each followed in the file
 *   by index data records (op 4). */
#include "daemon/import/rosbag.h"

#include <bzlib.h>
#include <errno.h>
#include <fcntl.h>
#include <lz4frame.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <unistd.h>

#include "common/util.h"

#define BAG_MAGIC "#ROSBAG V2.0\n"
#define BAG_MAGIC_LEN 13

enum {
        OP_MSG_DATA = 0x02,
        OP_BAG_HEADER = 0x03,
        OP_INDEX_DATA = 0x04,
        OP_CHUNK = 0x05,
        OP_CHUNK_INFO = 0x06,
        OP_CONNECTION = 0x07,
};

/* Fields of a record header that any op uses; has_* say which were present. */
typedef struct rec_fields {
        int op;                        /* -1 when absent */
        bool has_conn, has_time, has_index_pos, has_conn_count, has_chunk_count, has_size;
        bool has_ver, has_count, has_chunk_pos, has_start_time, has_end_time;
        uint32_t conn, size, conn_count, chunk_count, ver, count;
        uint32_t sec, nsec, start_sec, start_nsec, end_sec, end_nsec;
        uint64_t index_pos, chunk_pos;
        const uint8_t *topic, *compression;
        size_t topic_len, compression_len;
} rec_fields;

/* One record located in memory: header and data. */
typedef struct rec {
        uint64_t pos;                  /* offset of its header_len field */
        const uint8_t *hdr;
        size_t hdr_len;
        uint64_t data_pos;
        uint32_t data_len;
        uint64_t end;                  /* offset just past it */
} rec;

typedef struct conn_count {
        uint32_t conn, count;
} conn_count;

struct rsd_bag {
        char *name;
        int fd;                        /* -1 when reading a buffer */
        const uint8_t *mem;
        uint64_t size;

        uint64_t data_start, index_pos;
        uint32_t conn_count, chunk_count;

        rsd_bag_connection **conns;    /* sorted by id */
        size_t n_conns, cap_conns;
        rsd_bag_chunk_info *chunks;
        size_t n_chunks;

        /* iteration */
        uint64_t pos;
        size_t chunks_seen;
        const uint8_t *chunk;          /* uncompressed chunk being walked */
        size_t chunk_len, chunk_off;
        uint64_t chunk_pos;
        bool in_chunk;

        uint8_t *hdr_buf, *raw_buf, *chunk_buf, *rec_buf;
        size_t hdr_cap, raw_cap, chunk_cap, rec_cap;

        int failed;
        char *failed_msg;
};

/* ---- errors ---------------------------------------------------------------------------- */

__attribute__((format(printf, 5, 6)))
static int fail(rsd_bag *b, char *err, size_t errlen, int r, const char *fmt, ...) {
        char msg[RSD_BAG_ERR_MAX];
        va_list ap;

        va_start(ap, fmt);
        vsnprintf(msg, sizeof(msg), fmt, ap);
        va_end(ap);
        if (err && errlen > 0)
                snprintf(err, errlen, "%s: %s", b->name, msg);
        /* Iteration errors are sticky: the position is lost, so every later call reports it. */
        if (!b->failed) {
                b->failed = r;
                free(b->failed_msg);
                if (asprintf(&b->failed_msg, "%s: %s", b->name, msg) < 0)
                        b->failed_msg = NULL;
        }
        return r;
}

static int fail_truncated(rsd_bag *b, char *err, size_t errlen, const char *what, uint64_t pos,
                          uint64_t need) {
        return fail(b, err, errlen, -ENODATA,
                    "truncated at byte %llu: the %s at byte %llu needs %llu bytes, only %llu remain",
                    (unsigned long long)b->size, what, (unsigned long long)pos,
                    (unsigned long long)need, (unsigned long long)(b->size - RSD_MIN(pos, b->size)));
}

/* ---- byte access ----------------------------------------------------------------------- */

static inline uint32_t le32(const uint8_t *p) {
        return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}

static inline uint64_t le64(const uint8_t *p) {
        return (uint64_t)le32(p) | (uint64_t)le32(p + 4) << 32;
}

static int grow(uint8_t **buf, size_t *cap, size_t need) {
        if (need <= *cap && *buf)
                return 0;
        size_t n = need ? need : 1;
        uint8_t *p = realloc(*buf, n);
        if (!p)
                return -ENOMEM;
        *buf = p;
        *cap = n;
        return 0;
}

/* Make [off, off+len) of the file available at *out: a pointer into the buffer source, or read
 * into *buf for a file. The caller has checked the range against the size. */
static int fetch(rsd_bag *b, uint64_t off, size_t len, uint8_t **buf, size_t *cap,
                 const uint8_t **out, char *err, size_t errlen) {
        if (b->mem) {
                *out = b->mem + off;
                return 0;
        }
        if (grow(buf, cap, len) < 0)
                return fail(b, err, errlen, -ENOMEM, "out of memory reading %zu bytes at byte %llu",
                            len, (unsigned long long)off);
        size_t done = 0;
        while (done < len) {
                ssize_t n = pread(b->fd, *buf + done, len - done, (off_t)(off + done));
                if (n < 0) {
                        if (errno == EINTR)
                                continue;
                        int r = -errno;
                        return fail(b, err, errlen, r, "read error at byte %llu: %s",
                                    (unsigned long long)(off + done), strerror(-r));
                }
                if (n == 0) /* the file shrank under us */
                        return fail_truncated(b, err, errlen, "data", off, len);
                done += (size_t)n;
        }
        *out = *buf;
        return 0;
}

/* ---- record headers -------------------------------------------------------------------- */

static bool field_is(const uint8_t *name, size_t n, const char *want) {
        return strlen(want) == n && memcmp(name, want, n) == 0;
}

static int field_u32(rsd_bag *b, char *err, size_t errlen, uint64_t pos, const char *name,
                     const uint8_t *v, size_t n, uint32_t *out, bool *has) {
        if (n != 4)
                return fail(b, err, errlen, -EBADMSG,
                            "record at byte %llu: field '%s' has %zu bytes, expected 4",
                            (unsigned long long)pos, name, n);
        *out = le32(v);
        *has = true;
        return 0;
}

static int field_u64(rsd_bag *b, char *err, size_t errlen, uint64_t pos, const char *name,
                     const uint8_t *v, size_t n, uint64_t *out, bool *has) {
        if (n != 8)
                return fail(b, err, errlen, -EBADMSG,
                            "record at byte %llu: field '%s' has %zu bytes, expected 8",
                            (unsigned long long)pos, name, n);
        *out = le64(v);
        *has = true;
        return 0;
}

static int field_time(rsd_bag *b, char *err, size_t errlen, uint64_t pos, const char *name,
                      const uint8_t *v, size_t n, uint32_t *sec, uint32_t *nsec, bool *has) {
        if (n != 8)
                return fail(b, err, errlen, -EBADMSG,
                            "record at byte %llu: field '%s' has %zu bytes, expected 8",
                            (unsigned long long)pos, name, n);
        *sec = le32(v);
        *nsec = le32(v + 4);
        *has = true;
        return 0;
}

/* Walk "uint32 len, name=value" fields; calls cb for each. Used for record headers and for the
 * data of connection records, which has the same shape. */
typedef int (*field_cb)(rsd_bag *b, void *ud, const uint8_t *name, size_t nlen,
                        const uint8_t *val, size_t vlen, uint64_t pos, char *err, size_t errlen);

static int walk_fields(rsd_bag *b, const uint8_t *h, size_t n, uint64_t pos, field_cb cb, void *ud,
                       char *err, size_t errlen) {
        size_t off = 0;
        while (off < n) {
                if (n - off < 4)
                        return fail(b, err, errlen, -EBADMSG,
                                    "record at byte %llu: header field length cut off",
                                    (unsigned long long)pos);
                uint32_t fl = le32(h + off);
                off += 4;
                if (fl > n - off)
                        return fail(b, err, errlen, -EBADMSG,
                                    "record at byte %llu: header field of %u bytes overruns the "
                                    "%zu-byte header", (unsigned long long)pos, fl, n);
                const uint8_t *f = h + off;
                const uint8_t *eq = memchr(f, '=', fl);
                if (!eq)
                        return fail(b, err, errlen, -EBADMSG,
                                    "record at byte %llu: header field without '='",
                                    (unsigned long long)pos);
                size_t nl = (size_t)(eq - f);
                int r = cb(b, ud, f, nl, eq + 1, fl - nl - 1, pos, err, errlen);
                if (r < 0)
                        return r;
                off += fl;
        }
        return 0;
}

static int rec_field_cb(rsd_bag *b, void *ud, const uint8_t *name, size_t nl, const uint8_t *v,
                        size_t vl, uint64_t pos, char *err, size_t errlen) {
        rec_fields *f = ud;

        if (field_is(name, nl, "op")) {
                if (vl != 1)
                        return fail(b, err, errlen, -EBADMSG,
                                    "record at byte %llu: field 'op' has %zu bytes, expected 1",
                                    (unsigned long long)pos, vl);
                f->op = v[0];
        } else if (field_is(name, nl, "conn"))
                return field_u32(b, err, errlen, pos, "conn", v, vl, &f->conn, &f->has_conn);
        else if (field_is(name, nl, "time"))
                return field_time(b, err, errlen, pos, "time", v, vl, &f->sec, &f->nsec, &f->has_time);
        else if (field_is(name, nl, "index_pos"))
                return field_u64(b, err, errlen, pos, "index_pos", v, vl, &f->index_pos, &f->has_index_pos);
        else if (field_is(name, nl, "conn_count"))
                return field_u32(b, err, errlen, pos, "conn_count", v, vl, &f->conn_count, &f->has_conn_count);
        else if (field_is(name, nl, "chunk_count"))
                return field_u32(b, err, errlen, pos, "chunk_count", v, vl, &f->chunk_count, &f->has_chunk_count);
        else if (field_is(name, nl, "size"))
                return field_u32(b, err, errlen, pos, "size", v, vl, &f->size, &f->has_size);
        else if (field_is(name, nl, "ver"))
                return field_u32(b, err, errlen, pos, "ver", v, vl, &f->ver, &f->has_ver);
        else if (field_is(name, nl, "count"))
                return field_u32(b, err, errlen, pos, "count", v, vl, &f->count, &f->has_count);
        else if (field_is(name, nl, "chunk_pos"))
                return field_u64(b, err, errlen, pos, "chunk_pos", v, vl, &f->chunk_pos, &f->has_chunk_pos);
        else if (field_is(name, nl, "start_time"))
                return field_time(b, err, errlen, pos, "start_time", v, vl, &f->start_sec,
                                  &f->start_nsec, &f->has_start_time);
        else if (field_is(name, nl, "end_time"))
                return field_time(b, err, errlen, pos, "end_time", v, vl, &f->end_sec, &f->end_nsec,
                                  &f->has_end_time);
        else if (field_is(name, nl, "topic")) {
                f->topic = v;
                f->topic_len = vl;
        } else if (field_is(name, nl, "compression")) {
                f->compression = v;
                f->compression_len = vl;
        }
        /* Other fields (encryptor, ...) are not ours to interpret. */
        return 0;
}

static int parse_fields(rsd_bag *b, const rec *r, rec_fields *f, char *err, size_t errlen) {
        memset(f, 0, sizeof(*f));
        f->op = -1;
        int k = walk_fields(b, r->hdr, r->hdr_len, r->pos, rec_field_cb, f, err, errlen);
        if (k < 0)
                return k;
        if (f->op < 0)
                return fail(b, err, errlen, -EBADMSG, "record at byte %llu has no 'op' field",
                            (unsigned long long)r->pos);
        return 0;
}

#define REQUIRE(b, err, errlen, cond, r, what, field)                                         \
        do {                                                                                   \
                if (!(cond))                                                                   \
                        return fail(b, err, errlen, -EBADMSG, "%s record at byte %llu lacks field '%s'", \
                                    what, (unsigned long long)(r)->pos, field);                \
        } while (0)

/* ---- records in the file and in chunks ------------------------------------------------- */

static int check_data_len(rsd_bag *b, char *err, size_t errlen, uint64_t pos, uint32_t dl) {
        if (dl > RSD_BAG_MAX_CHUNK)
                return fail(b, err, errlen, -EFBIG,
                            "record at byte %llu has %u bytes of data, more than the limit of %u MiB",
                            (unsigned long long)pos, dl, RSD_BAG_MAX_CHUNK >> 20);
        return 0;
}

/* Read the header of the record at pos; the data is located, not read. */
static int read_record(rsd_bag *b, uint64_t pos, rec *r, char *err, size_t errlen) {
        const uint8_t *p;
        int k;

        if (pos > b->size || b->size - pos < 4)
                return fail_truncated(b, err, errlen, "record", pos, 4);
        if ((k = fetch(b, pos, 4, &b->hdr_buf, &b->hdr_cap, &p, err, errlen)) < 0)
                return k;
        uint32_t hl = le32(p);
        if (hl > RSD_BAG_MAX_HEADER)
                return fail(b, err, errlen, -EBADMSG,
                            "record at byte %llu has an implausible header length %u",
                            (unsigned long long)pos, hl);
        if (b->size - pos - 4 < (uint64_t)hl + 4)
                return fail_truncated(b, err, errlen, "record", pos, (uint64_t)hl + 8);
        if ((k = fetch(b, pos + 4, (size_t)hl + 4, &b->hdr_buf, &b->hdr_cap, &p, err, errlen)) < 0)
                return k;
        r->pos = pos;
        r->hdr = p;
        r->hdr_len = hl;
        r->data_len = le32(p + hl);
        r->data_pos = pos + 8 + hl;
        if ((k = check_data_len(b, err, errlen, pos, r->data_len)) < 0)
                return k;
        if (b->size - r->data_pos < r->data_len)
                return fail_truncated(b, err, errlen, "record", pos, (uint64_t)hl + 8 + r->data_len);
        r->end = r->data_pos + r->data_len;
        return 0;
}

static int read_data(rsd_bag *b, const rec *r, uint8_t **buf, size_t *cap, const uint8_t **out,
                     char *err, size_t errlen) {
        return fetch(b, r->data_pos, r->data_len, buf, cap, out, err, errlen);
}

/* A record inside the uncompressed chunk at b->chunk; positions are chunk offsets. */
static int chunk_record(rsd_bag *b, size_t off, rec *r, const uint8_t **data, char *err, size_t errlen) {
        const uint8_t *c = b->chunk;
        size_t n = b->chunk_len;

        if (n - off < 4 || n - off - 4 < le32(c + off) || n - off - 4 - le32(c + off) < 4)
                return fail(b, err, errlen, -EBADMSG,
                            "chunk at byte %llu: record at chunk offset %zu truncated at chunk byte %zu",
                            (unsigned long long)b->chunk_pos, off, n);
        uint32_t hl = le32(c + off);
        uint32_t dl = le32(c + off + 4 + hl);
        if (n - off - 8 - hl < dl)
                return fail(b, err, errlen, -EBADMSG,
                            "chunk at byte %llu: record at chunk offset %zu (%u bytes of data) "
                            "truncated at chunk byte %zu", (unsigned long long)b->chunk_pos, off, dl, n);
        r->pos = off;
        r->hdr = c + off + 4;
        r->hdr_len = hl;
        r->data_pos = off + 8 + hl;
        r->data_len = dl;
        r->end = r->data_pos + dl;
        *data = c + r->data_pos;
        return 0;
}

/* ---- connections ----------------------------------------------------------------------- */

static void connection_free(rsd_bag_connection *c) {
        if (!c)
                return;
        free(c->topic);
        free(c->type);
        free(c->md5sum);
        free(c->message_definition);
        free(c->callerid);
        free(c);
}

static char *dup_bytes(const uint8_t *p, size_t n) {
        char *s = malloc(n + 1);
        if (!s)
                return NULL;
        if (n)
                memcpy(s, p, n);
        s[n] = 0;
        return s;
}

static int conn_field_cb(rsd_bag *b, void *ud, const uint8_t *name, size_t nl, const uint8_t *v,
                         size_t vl, uint64_t pos, char *err, size_t errlen) {
        rsd_bag_connection *c = ud;
        char **dst = NULL;

        (void)pos;

        if (field_is(name, nl, "topic"))
                dst = &c->topic;
        else if (field_is(name, nl, "type"))
                dst = &c->type;
        else if (field_is(name, nl, "md5sum"))
                dst = &c->md5sum;
        else if (field_is(name, nl, "message_definition"))
                dst = &c->message_definition;
        else if (field_is(name, nl, "callerid"))
                dst = &c->callerid;
        else if (field_is(name, nl, "latching")) {
                c->latching = vl == 1 && v[0] == '1';
                return 0;
        } else
                return 0;
        free(*dst);
        if (!(*dst = dup_bytes(v, vl)))
                return fail(b, err, errlen, -ENOMEM, "out of memory");
        return 0;
}

static size_t conn_lower_bound(const rsd_bag *b, uint32_t id) {
        size_t lo = 0, hi = b->n_conns;
        while (lo < hi) {
                size_t mid = lo + (hi - lo) / 2;
                if (b->conns[mid]->id < id)
                        lo = mid + 1;
                else
                        hi = mid;
        }
        return lo;
}

const rsd_bag_connection *rsd_bag_connection_by_id(const rsd_bag *b, uint32_t id) {
        size_t i = conn_lower_bound(b, id);
        return i < b->n_conns && b->conns[i]->id == id ? b->conns[i] : NULL;
}

/* A connection record (op 7), from the index section or a chunk. A connection seen twice must
 * agree on its topic. */
static int add_connection(rsd_bag *b, const rec *r, const rec_fields *f, const uint8_t *data,
                          char *err, size_t errlen) {
        REQUIRE(b, err, errlen, f->has_conn, r, "connection", "conn");
        if (!f->topic)
                return fail(b, err, errlen, -EBADMSG, "connection record at byte %llu lacks field 'topic'",
                            (unsigned long long)r->pos);

        size_t i = conn_lower_bound(b, f->conn);
        if (i < b->n_conns && b->conns[i]->id == f->conn) {
                const char *t = b->conns[i]->topic;
                if (strlen(t) != f->topic_len || memcmp(t, f->topic, f->topic_len) != 0)
                        return fail(b, err, errlen, -EBADMSG,
                                    "connection %u redefined with another topic at byte %llu",
                                    f->conn, (unsigned long long)r->pos);
                return 0;
        }
        if (b->n_conns >= RSD_BAG_MAX_CONNECTIONS)
                return fail(b, err, errlen, -EFBIG, "more than %u connections",
                            RSD_BAG_MAX_CONNECTIONS);

        rsd_bag_connection *c = calloc(1, sizeof(*c));
        if (!c)
                return fail(b, err, errlen, -ENOMEM, "out of memory");
        c->id = f->conn;
        int k = walk_fields(b, data, r->data_len, r->pos, conn_field_cb, c, err, errlen);
        if (k < 0) {
                connection_free(c);
                return k;
        }
        /* The record header's topic is the authoritative one. */
        free(c->topic);
        c->topic = dup_bytes(f->topic, f->topic_len);
        char **strs[] = { &c->type, &c->md5sum, &c->message_definition, &c->callerid };
        for (size_t j = 0; j < sizeof(strs) / sizeof(strs[0]); j++)
                if (!*strs[j])
                        *strs[j] = dup_bytes(NULL, 0);
        if (!c->topic || !c->type || !c->md5sum || !c->message_definition || !c->callerid) {
                connection_free(c);
                return fail(b, err, errlen, -ENOMEM, "out of memory");
        }
        if (b->n_conns == b->cap_conns) {
                size_t nc = b->cap_conns ? b->cap_conns * 2 : 16;
                rsd_bag_connection **p = realloc(b->conns, nc * sizeof(*p));
                if (!p) {
                        connection_free(c);
                        return fail(b, err, errlen, -ENOMEM, "out of memory");
                }
                b->conns = p;
                b->cap_conns = nc;
        }
        memmove(b->conns + i + 1, b->conns + i, (b->n_conns - i) * sizeof(*b->conns));
        b->conns[i] = c;
        b->n_conns++;
        return 0;
}

/* ---- open ------------------------------------------------------------------------------ */

static int cmp_chunk(const void *a, const void *b) {
        const rsd_bag_chunk_info *x = a, *y = b;
        return x->pos < y->pos ? -1 : x->pos > y->pos;
}

static int read_index(rsd_bag *b, char *err, size_t errlen) {
        conn_count *counts = NULL;
        size_t n_counts = 0, cap_counts = 0;
        size_t n_conn_recs = 0;
        uint64_t pos = b->index_pos;
        int k = 0;

        while (pos < b->size) {
                rec r;
                rec_fields f;
                const uint8_t *data;

                if ((k = read_record(b, pos, &r, err, errlen)) < 0 || (k = parse_fields(b, &r, &f, err, errlen)) < 0)
                        goto out;
                if (f.op == OP_CONNECTION) {
                        if ((k = read_data(b, &r, &b->raw_buf, &b->raw_cap, &data, err, errlen)) < 0 ||
                            (k = add_connection(b, &r, &f, data, err, errlen)) < 0)
                                goto out;
                        n_conn_recs++;
                } else if (f.op == OP_CHUNK_INFO) {
                        if (!f.has_ver || !f.has_chunk_pos || !f.has_count || !f.has_start_time || !f.has_end_time) {
                                k = fail(b, err, errlen, -EBADMSG,
                                         "chunk info record at byte %llu lacks a field",
                                         (unsigned long long)pos);
                                goto out;
                        }
                        if (f.ver != 1) {
                                k = fail(b, err, errlen, -EPROTONOSUPPORT,
                                         "chunk info record at byte %llu has version %u, only 1 is known",
                                         (unsigned long long)pos, f.ver);
                                goto out;
                        }
                        if (f.chunk_pos < b->data_start || f.chunk_pos >= b->index_pos) {
                                k = fail(b, err, errlen, -EBADMSG,
                                         "chunk info at byte %llu points at byte %llu, outside the chunks",
                                         (unsigned long long)pos, (unsigned long long)f.chunk_pos);
                                goto out;
                        }
                        if ((uint64_t)f.count * 8 != r.data_len) {
                                k = fail(b, err, errlen, -EBADMSG,
                                         "chunk info at byte %llu: %u entries in %u bytes",
                                         (unsigned long long)pos, f.count, r.data_len);
                                goto out;
                        }
                        if (b->n_chunks >= b->chunk_count) {
                                k = fail(b, err, errlen, -EBADMSG,
                                         "more chunk info records than the %u chunks of the bag header",
                                         b->chunk_count);
                                goto out;
                        }
                        if ((k = read_data(b, &r, &b->raw_buf, &b->raw_cap, &data, err, errlen)) < 0)
                                goto out;
                        rsd_bag_chunk_info *ci = &b->chunks[b->n_chunks++];
                        *ci = (rsd_bag_chunk_info) {
                                .pos = f.chunk_pos,
                                .start_sec = f.start_sec, .start_nsec = f.start_nsec,
                                .end_sec = f.end_sec, .end_nsec = f.end_nsec,
                        };
                        if (n_counts + f.count > cap_counts) {
                                size_t nc = RSD_MAX(cap_counts * 2, n_counts + f.count);
                                conn_count *p = realloc(counts, nc * sizeof(*p));
                                if (!p) {
                                        k = fail(b, err, errlen, -ENOMEM, "out of memory");
                                        goto out;
                                }
                                counts = p;
                                cap_counts = nc;
                        }
                        for (uint32_t i = 0; i < f.count; i++) {
                                counts[n_counts] = (conn_count) { le32(data + 8 * i), le32(data + 8 * i + 4) };
                                ci->message_count += counts[n_counts].count;
                                n_counts++;
                        }
                } else {
                        k = fail(b, err, errlen, -EBADMSG,
                                 "unexpected record (op 0x%02x) at byte %llu in the index section",
                                 f.op, (unsigned long long)pos);
                        goto out;
                }
                pos = r.end;
        }

        /* A file cut at a record boundary inside the index still parses: the header's counts
         * tell. */
        if (n_conn_recs < b->conn_count || b->n_chunks < b->chunk_count) {
                k = fail(b, err, errlen, -ENODATA,
                         "truncated at byte %llu: the index has %zu of %u connections and %zu of %u "
                         "chunk infos", (unsigned long long)b->size, n_conn_recs, b->conn_count,
                         b->n_chunks, b->chunk_count);
                goto out;
        }
        if (n_conn_recs > b->conn_count) {
                k = fail(b, err, errlen, -EBADMSG, "the index has %zu connections, the bag header says %u",
                         n_conn_recs, b->conn_count);
                goto out;
        }
        qsort(b->chunks, b->n_chunks, sizeof(*b->chunks), cmp_chunk);
        for (size_t i = 1; i < b->n_chunks; i++)
                if (b->chunks[i].pos == b->chunks[i - 1].pos) {
                        k = fail(b, err, errlen, -EBADMSG, "two chunk infos for the chunk at byte %llu",
                                 (unsigned long long)b->chunks[i].pos);
                        goto out;
                }
        for (size_t i = 0; i < n_counts; i++) {
                size_t j = conn_lower_bound(b, counts[i].conn);
                if (j >= b->n_conns || b->conns[j]->id != counts[i].conn) {
                        k = fail(b, err, errlen, -EBADMSG, "chunk info counts messages of unknown connection %u",
                                 counts[i].conn);
                        goto out;
                }
                b->conns[j]->message_count += counts[i].count;
        }
out:
        free(counts);
        return k;
}

static int bag_open(rsd_bag *b, char *err, size_t errlen) {
        const uint8_t *p;
        rec r;
        rec_fields f;
        int k;

        if (b->size < BAG_MAGIC_LEN) {
                size_t n = (size_t)b->size;
                if ((k = fetch(b, 0, n, &b->hdr_buf, &b->hdr_cap, &p, err, errlen)) < 0)
                        return k;
                if (n == 0)   /* most likely a recording that never got written */
                        return fail(b, err, errlen, -ENODATA, "truncated at byte 0: the file is empty");
                if (memcmp(p, BAG_MAGIC, n) == 0)
                        return fail(b, err, errlen, -ENODATA, "truncated at byte %zu: the file ends "
                                    "inside the \"#ROSBAG V2.0\" line", n);
                return fail(b, err, errlen, -EBADMSG, "not a ROS bag (bad magic: %zu-byte file)", n);
        }
        if ((k = fetch(b, 0, BAG_MAGIC_LEN, &b->hdr_buf, &b->hdr_cap, &p, err, errlen)) < 0)
                return k;
        if (memcmp(p, BAG_MAGIC, BAG_MAGIC_LEN) != 0) {
                if (memcmp(p, "#ROSBAG V", 9) == 0) {
                        char v[5] = { 0 };
                        for (int i = 0; i < 4 && p[9 + i] >= 0x20 && p[9 + i] < 0x7f; i++)
                                v[i] = (char)p[9 + i];
                        return fail(b, err, errlen, -EPROTONOSUPPORT,
                                    "ROS bag version \"%s\" is not supported (only 2.0)", v);
                }
                return fail(b, err, errlen, -EBADMSG,
                            "not a ROS bag (bad magic: does not start with \"#ROSBAG V2.0\")");
        }
        if ((k = read_record(b, BAG_MAGIC_LEN, &r, err, errlen)) < 0 ||
            (k = parse_fields(b, &r, &f, err, errlen)) < 0)
                return k;
        if (f.op != OP_BAG_HEADER)
                return fail(b, err, errlen, -EBADMSG, "the first record is op 0x%02x, not a bag header",
                            f.op);
        REQUIRE(b, err, errlen, f.has_index_pos, &r, "bag header", "index_pos");
        REQUIRE(b, err, errlen, f.has_conn_count, &r, "bag header", "conn_count");
        REQUIRE(b, err, errlen, f.has_chunk_count, &r, "bag header", "chunk_count");
        b->data_start = r.end;
        b->index_pos = f.index_pos;
        b->conn_count = f.conn_count;
        b->chunk_count = f.chunk_count;

        if (b->index_pos != 0) {
                if (b->index_pos > b->size)
                        return fail(b, err, errlen, -ENODATA,
                                    "truncated at byte %llu: the index should start at byte %llu",
                                    (unsigned long long)b->size, (unsigned long long)b->index_pos);
                if (b->index_pos < b->data_start)
                        return fail(b, err, errlen, -EBADMSG,
                                    "index position %llu lies inside the bag header",
                                    (unsigned long long)b->index_pos);
                if (b->conn_count > RSD_BAG_MAX_CONNECTIONS)
                        return fail(b, err, errlen, -EFBIG, "bag header announces %u connections, "
                                    "more than the limit of %u", b->conn_count, RSD_BAG_MAX_CONNECTIONS);
                /* Each chunk takes more than 8 bytes, so a count the file cannot hold is corrupt. */
                if (b->chunk_count > RSD_BAG_MAX_CHUNKS || b->chunk_count > (b->index_pos - b->data_start) / 8)
                        return fail(b, err, errlen, -EBADMSG, "bag header announces an implausible %u chunks",
                                    b->chunk_count);
                if (b->chunk_count) {
                        b->chunks = calloc(b->chunk_count, sizeof(*b->chunks));
                        if (!b->chunks)
                                return fail(b, err, errlen, -ENOMEM, "out of memory");
                }
                if ((k = read_index(b, err, errlen)) < 0)
                        return k;
        }
        b->failed = 0;
        rsd_bag_rewind(b);
        return 0;
}

static int bag_new(const char *name, rsd_bag **ret) {
        rsd_bag *b = calloc(1, sizeof(*b));
        if (!b)
                return -ENOMEM;
        b->fd = -1;
        if (!(b->name = strdup(name ? name : "(buffer)"))) {
                free(b);
                return -ENOMEM;
        }
        *ret = b;
        return 0;
}

static void set_err(char *err, size_t errlen, const char *name, const char *what, int r) {
        if (err && errlen)
                snprintf(err, errlen, "%s: %s%s", name, what, strerror(-r));
}

int rsd_bag_open(const char *path, rsd_bag **ret, char *err, size_t errlen) {
        rsd_bag *b = NULL;
        struct stat st;
        int k;

        *ret = NULL;
        if ((k = bag_new(path, &b)) < 0) {
                set_err(err, errlen, path, "", k);
                return k;
        }
        b->fd = open(path, O_RDONLY | O_CLOEXEC);
        if (b->fd < 0) {
                k = -errno;
                set_err(err, errlen, path, "cannot open: ", k);
                rsd_bag_close(b);
                return k;
        }
        if (fstat(b->fd, &st) < 0) {
                k = -errno;
                set_err(err, errlen, path, "cannot stat: ", k);
                rsd_bag_close(b);
                return k;
        }
        if (!S_ISREG(st.st_mode)) {
                k = S_ISDIR(st.st_mode) ? -EISDIR : -EINVAL;
                set_err(err, errlen, path, "not a regular file: ", k);
                rsd_bag_close(b);
                return k;
        }
        b->size = (uint64_t)st.st_size;
        if ((k = bag_open(b, err, errlen)) < 0) {
                rsd_bag_close(b);
                return k;
        }
        *ret = b;
        return 0;
}

int rsd_bag_open_buffer(const void *data, size_t len, const char *name, rsd_bag **ret, char *err,
                        size_t errlen) {
        rsd_bag *b = NULL;
        int k;

        *ret = NULL;
        if ((k = bag_new(name, &b)) < 0) {
                set_err(err, errlen, name ? name : "(buffer)", "", k);
                return k;
        }
        /* A non-NULL pointer marks the buffer source, even for an empty buffer. */
        b->mem = data ? data : (const uint8_t *)"";
        b->size = data ? len : 0;
        if ((k = bag_open(b, err, errlen)) < 0) {
                rsd_bag_close(b);
                return k;
        }
        *ret = b;
        return 0;
}

void rsd_bag_close(rsd_bag *b) {
        if (!b)
                return;
        if (b->fd >= 0)
                close(b->fd);
        for (size_t i = 0; i < b->n_conns; i++)
                connection_free(b->conns[i]);
        free(b->conns);
        free(b->chunks);
        free(b->hdr_buf);
        free(b->raw_buf);
        free(b->chunk_buf);
        free(b->rec_buf);
        free(b->failed_msg);
        free(b->name);
        free(b);
}

const char *rsd_bag_name(const rsd_bag *b) { return b->name; }
uint64_t rsd_bag_size(const rsd_bag *b) { return b->size; }
bool rsd_bag_indexed(const rsd_bag *b) { return b->index_pos != 0; }
size_t rsd_bag_n_connections(const rsd_bag *b) { return b->n_conns; }

const rsd_bag_connection *rsd_bag_connection_at(const rsd_bag *b, size_t i) {
        return i < b->n_conns ? b->conns[i] : NULL;
}

const rsd_bag_connection *rsd_bag_find_topic(const rsd_bag *b, const char *topic) {
        for (size_t i = 0; i < b->n_conns; i++)
                if (strcmp(b->conns[i]->topic, topic) == 0)
                        return b->conns[i];
        return NULL;
}

size_t rsd_bag_n_chunks(const rsd_bag *b) { return b->n_chunks; }

const rsd_bag_chunk_info *rsd_bag_chunk_at(const rsd_bag *b, size_t i) {
        return i < b->n_chunks ? &b->chunks[i] : NULL;
}

/* ---- chunks ---------------------------------------------------------------------------- */

static int decompress_lz4(rsd_bag *b, const uint8_t *src, size_t n, uint8_t *dst, size_t size,
                          char *err, size_t errlen) {
        LZ4F_dctx *dctx = NULL;
        size_t in = 0, out = 0, hint = 1;
        int k = 0;

        if (LZ4F_isError(LZ4F_createDecompressionContext(&dctx, LZ4F_VERSION)))
                return fail(b, err, errlen, -ENOMEM, "cannot create an LZ4 decompression context");
        /* roslz4 writes one LZ4 frame (magic 0x184D2204) per chunk; accept concatenated frames. */
        while (in < n) {
                size_t dn = size - out, sn = n - in;
                hint = LZ4F_decompress(dctx, dst + out, &dn, src + in, &sn, NULL);
                if (LZ4F_isError(hint)) {
                        k = fail(b, err, errlen, -EBADMSG,
                                 "chunk at byte %llu: corrupt LZ4 data (%s)",
                                 (unsigned long long)b->chunk_pos, LZ4F_getErrorName(hint));
                        goto out;
                }
                in += sn;
                out += dn;
                if (dn == 0 && sn == 0) {
                        k = fail(b, err, errlen, -EBADMSG,
                                 "chunk at byte %llu: LZ4 data decompresses to more than the "
                                 "declared %zu bytes", (unsigned long long)b->chunk_pos, size);
                        goto out;
                }
        }
        if (hint != 0) {
                k = fail(b, err, errlen, -EBADMSG,
                         "chunk at byte %llu: corrupt LZ4 data: the frame is cut off after %zu "
                         "compressed bytes", (unsigned long long)b->chunk_pos, n);
                goto out;
        }
        if (out != size)
                k = fail(b, err, errlen, -EBADMSG,
                         "chunk at byte %llu: LZ4 data decompresses to %zu bytes, the chunk header "
                         "says %zu", (unsigned long long)b->chunk_pos, out, size);
out:
        LZ4F_freeDecompressionContext(dctx);
        return k;
}

static int decompress_bz2(rsd_bag *b, const uint8_t *src, size_t n, uint8_t *dst, size_t size,
                          char *err, size_t errlen) {
        unsigned int dn = (unsigned int)size;
        int rc = BZ2_bzBuffToBuffDecompress((char *)dst, &dn, (char *)(uintptr_t)src, (unsigned int)n, 0, 0);
        const char *why;

        switch (rc) {
        case BZ_OK:
                if (dn != size)
                        return fail(b, err, errlen, -EBADMSG,
                                    "chunk at byte %llu: BZ2 data decompresses to %u bytes, the "
                                    "chunk header says %zu", (unsigned long long)b->chunk_pos, dn, size);
                return 0;
        case BZ_MEM_ERROR:
                return fail(b, err, errlen, -ENOMEM, "out of memory decompressing BZ2");
        case BZ_OUTBUFF_FULL: why = "more data than the declared size"; break;
        case BZ_DATA_ERROR_MAGIC: why = "bad BZ2 magic"; break;
        case BZ_UNEXPECTED_EOF: why = "the stream is cut off"; break;
        case BZ_DATA_ERROR: why = "integrity check failed"; break;
        default: why = "decompression failed"; break;
        }
        return fail(b, err, errlen, -EBADMSG, "chunk at byte %llu: corrupt BZ2 data (%s, code %d)",
                    (unsigned long long)b->chunk_pos, why, rc);
}

static int open_chunk(rsd_bag *b, const rec *r, const rec_fields *f, char *err, size_t errlen) {
        const uint8_t *src;
        int k;

        b->chunk_pos = r->pos;
        if (!f->compression)
                return fail(b, err, errlen, -EBADMSG, "chunk record at byte %llu lacks field 'compression'",
                            (unsigned long long)r->pos);
        REQUIRE(b, err, errlen, f->has_size, r, "chunk", "size");
        if (f->size > RSD_BAG_MAX_CHUNK)
                return fail(b, err, errlen, -EFBIG,
                            "chunk at byte %llu uncompresses to %u bytes, more than the limit of %u MiB",
                            (unsigned long long)r->pos, f->size, RSD_BAG_MAX_CHUNK >> 20);
        if (b->index_pos) {
                if (b->chunks_seen >= b->n_chunks || b->chunks[b->chunks_seen].pos != r->pos)
                        return fail(b, err, errlen, -EBADMSG,
                                    "chunk at byte %llu is not the next chunk of the index",
                                    (unsigned long long)r->pos);
        }
        if ((k = read_data(b, r, &b->raw_buf, &b->raw_cap, &src, err, errlen)) < 0)
                return k;

        bool none = f->compression_len == 4 && memcmp(f->compression, "none", 4) == 0;
        bool lz4 = f->compression_len == 3 && memcmp(f->compression, "lz4", 3) == 0;
        bool bz2 = f->compression_len == 3 && memcmp(f->compression, "bz2", 3) == 0;
        if (none) {
                if (f->size != r->data_len)
                        return fail(b, err, errlen, -EBADMSG,
                                    "uncompressed chunk at byte %llu has %u bytes, its header says %u",
                                    (unsigned long long)r->pos, r->data_len, f->size);
                b->chunk = src;
        } else if (lz4 || bz2) {
                if (grow(&b->chunk_buf, &b->chunk_cap, f->size) < 0)
                        return fail(b, err, errlen, -ENOMEM, "out of memory for a %u-byte chunk", f->size);
                k = lz4 ? decompress_lz4(b, src, r->data_len, b->chunk_buf, f->size, err, errlen)
                        : decompress_bz2(b, src, r->data_len, b->chunk_buf, f->size, err, errlen);
                if (k < 0)
                        return k;
                b->chunk = b->chunk_buf;
        } else {
                char c[32];
                size_t n = RSD_MIN(f->compression_len, sizeof(c) - 1);
                for (size_t i = 0; i < n; i++)
                        c[i] = f->compression[i] >= 0x20 && f->compression[i] < 0x7f ? (char)f->compression[i] : '?';
                c[n] = 0;
                return fail(b, err, errlen, -EPROTONOSUPPORT,
                            "chunk at byte %llu uses unsupported compression \"%s\" (known: none, lz4, bz2)",
                            (unsigned long long)r->pos, c);
        }
        b->chunk_len = f->size;
        b->chunk_off = 0;
        b->in_chunk = true;
        b->chunks_seen++;
        return 0;
}

static int fill_message(rsd_bag *b, const rec *r, const rec_fields *f, const uint8_t *data, bool in_chunk,
                        rsd_bag_message *m, char *err, size_t errlen) {
        if (!f->has_conn || !f->has_time)
                return fail(b, err, errlen, -EBADMSG, "message record at %s %llu lacks field '%s'",
                            in_chunk ? "chunk offset" : "byte", (unsigned long long)r->pos,
                            f->has_conn ? "time" : "conn");
        const rsd_bag_connection *c = rsd_bag_connection_by_id(b, f->conn);
        if (!c)
                return fail(b, err, errlen, -EBADMSG,
                            "message record at %s %llu%s belongs to unknown connection %u",
                            in_chunk ? "chunk offset" : "byte", (unsigned long long)r->pos,
                            in_chunk ? " of a chunk" : "", f->conn);
        *m = (rsd_bag_message) {
                .conn = c,
                .sec = f->sec,
                .nsec = f->nsec,
                .time_ns = (uint64_t)f->sec * 1000000000u + f->nsec,
                .data = data,
                .len = r->data_len,
                .offset = r->pos,
                .in_chunk = in_chunk,
        };
        return 1;
}

void rsd_bag_rewind(rsd_bag *b) {
        b->pos = b->data_start;
        b->chunks_seen = 0;
        b->in_chunk = false;
        b->chunk = NULL;
        b->chunk_len = b->chunk_off = 0;
}

int rsd_bag_next(rsd_bag *b, rsd_bag_message *m, char *err, size_t errlen) {
        int k;

        if (b->failed) {
                if (err && errlen)
                        snprintf(err, errlen, "%s", b->failed_msg ? b->failed_msg : b->name);
                return b->failed;
        }
        for (;;) {
                rec r;
                rec_fields f;
                const uint8_t *data;

                if (b->in_chunk) {
                        if (b->chunk_off >= b->chunk_len) {
                                b->in_chunk = false;
                                continue;
                        }
                        if ((k = chunk_record(b, b->chunk_off, &r, &data, err, errlen)) < 0 ||
                            (k = parse_fields(b, &r, &f, err, errlen)) < 0)
                                return k;
                        b->chunk_off = r.end;
                        if (f.op == OP_CONNECTION) {
                                if ((k = add_connection(b, &r, &f, data, err, errlen)) < 0)
                                        return k;
                                continue;
                        }
                        if (f.op == OP_MSG_DATA)
                                return fill_message(b, &r, &f, data, true, m, err, errlen);
                        return fail(b, err, errlen, -EBADMSG,
                                    "chunk at byte %llu: unexpected record (op 0x%02x) at chunk offset %llu",
                                    (unsigned long long)b->chunk_pos, f.op, (unsigned long long)r.pos);
                }

                uint64_t end = b->index_pos ? b->index_pos : b->size;
                if (b->pos >= end) {
                        if (b->index_pos && b->chunks_seen != b->n_chunks)
                                return fail(b, err, errlen, -EBADMSG,
                                            "found %zu chunks before the index, the index lists %zu",
                                            b->chunks_seen, b->n_chunks);
                        return 0;
                }
                if ((k = read_record(b, b->pos, &r, err, errlen)) < 0 ||
                    (k = parse_fields(b, &r, &f, err, errlen)) < 0)
                        return k;
                if (r.end > end)
                        return fail(b, err, errlen, -EBADMSG,
                                    "record at byte %llu runs into the index at byte %llu",
                                    (unsigned long long)r.pos, (unsigned long long)end);
                b->pos = r.end;
                switch (f.op) {
                case OP_CHUNK:
                        if ((k = open_chunk(b, &r, &f, err, errlen)) < 0)
                                return k;
                        break;
                case OP_INDEX_DATA:
                case OP_CHUNK_INFO:
                        /* The per-chunk index only speeds up seeking; we read in file order. */
                        break;
                case OP_CONNECTION:
                        if ((k = read_data(b, &r, &b->raw_buf, &b->raw_cap, &data, err, errlen)) < 0 ||
                            (k = add_connection(b, &r, &f, data, err, errlen)) < 0)
                                return k;
                        break;
                case OP_MSG_DATA:
                        if ((k = read_data(b, &r, &b->rec_buf, &b->rec_cap, &data, err, errlen)) < 0)
                                return k;
                        return fill_message(b, &r, &f, data, false, m, err, errlen);
                default:
                        return fail(b, err, errlen, -EBADMSG, "unexpected record (op 0x%02x) at byte %llu",
                                    f.op, (unsigned long long)r.pos);
                }
        }
}

/* ---- ROS1 message deserialization ------------------------------------------------------ */

void rsd_ros_cursor_init(rsd_ros_cursor *c, const void *data, size_t len) {
        *c = (rsd_ros_cursor) { .p = data, .len = data ? len : 0 };
}

size_t rsd_ros_left(const rsd_ros_cursor *c) {
        return c->failed ? 0 : c->len - c->off;
}

const uint8_t *rsd_ros_skip(rsd_ros_cursor *c, size_t n) {
        if (c->failed || c->len - c->off < n) {
                c->failed = true;
                return NULL;
        }
        const uint8_t *p = c->p + c->off;
        c->off += n;
        return p;
}

uint8_t rsd_ros_u8(rsd_ros_cursor *c) {
        const uint8_t *p = rsd_ros_skip(c, 1);
        return p ? p[0] : 0;
}

uint32_t rsd_ros_u32(rsd_ros_cursor *c) {
        const uint8_t *p = rsd_ros_skip(c, 4);
        return p ? le32(p) : 0;
}

uint64_t rsd_ros_u64(rsd_ros_cursor *c) {
        const uint8_t *p = rsd_ros_skip(c, 8);
        return p ? le64(p) : 0;
}

float rsd_ros_f32(rsd_ros_cursor *c) {
        uint32_t u = rsd_ros_u32(c);
        float f;
        memcpy(&f, &u, sizeof(f));
        return f;
}

double rsd_ros_f64(rsd_ros_cursor *c) {
        uint64_t u = rsd_ros_u64(c);
        double d;
        memcpy(&d, &u, sizeof(d));
        return d;
}

const uint8_t *rsd_ros_bytes(rsd_ros_cursor *c, size_t *len) {
        uint32_t n = rsd_ros_u32(c);
        const uint8_t *p = rsd_ros_skip(c, n);
        *len = p ? n : 0;
        return p;
}

size_t rsd_ros_string(rsd_ros_cursor *c, char *buf, size_t n) {
        size_t len;
        const uint8_t *p = rsd_ros_bytes(c, &len);
        if (n > 0) {
                size_t k = p ? RSD_MIN(len, n - 1) : 0;
                if (k)
                        memcpy(buf, p, k);
                buf[k] = 0;
        }
        return len;
}

void rsd_ros_read_header(rsd_ros_cursor *c, rsd_ros_header *h) {
        h->seq = rsd_ros_u32(c);
        h->sec = rsd_ros_u32(c);
        h->nsec = rsd_ros_u32(c);
        rsd_ros_string(c, h->frame_id, sizeof(h->frame_id));
}
