#include "proto/framing.h"

#include <errno.h>
#include <stdlib.h>
#include <string.h>

void rsd_line_reader_init(rsd_line_reader *r, size_t max_line) {
        memset(r, 0, sizeof(*r));
        r->max_line = max_line ? max_line : RSD_LINE_MAX_DEFAULT;
}

void rsd_line_reader_free(rsd_line_reader *r) {
        free(r->buf);
        free(r->pending);
        r->buf = r->pending = NULL;
        r->len = r->cap = r->pending_len = 0;
}

void rsd_line_reader_expect_raw(rsd_line_reader *r, uint64_t n) {
        r->raw_left += n;
}

static int reserve(rsd_line_reader *r, size_t need) {
        if (need <= r->cap)
                return 0;
        size_t cap = r->cap ? r->cap : 4096;
        while (cap < need)
                cap *= 2;
        char *b = realloc(r->buf, cap);
        if (!b)
                return -ENOMEM;
        r->buf = b;
        r->cap = cap;
        return 0;
}

int rsd_line_reader_feed(rsd_line_reader *r, const char *data, size_t len,
                         rsd_line_cb on_line, rsd_raw_cb on_raw, void *user) {
        while (len > 0) {
                if (r->raw_left > 0) {
                        size_t n = len < r->raw_left ? len : (size_t)r->raw_left;
                        r->raw_left -= n;
                        if (on_raw) {
                                int k = on_raw(user, data, n);
                                if (k < 0)
                                        return k;
                        }
                        data += n;
                        len -= n;
                        continue;
                }
                const char *nl = memchr(data, '\n', len);
                size_t chunk = nl ? (size_t)(nl - data) : len;
                /* The limit counts the line without its '\n'. */
                if (r->len + chunk > r->max_line)
                        return -E2BIG;
                int k = reserve(r, r->len + chunk + 1);
                if (k < 0)
                        return k;
                memcpy(r->buf + r->len, data, chunk);
                r->len += chunk;
                if (!nl)
                        return 0;
                data += chunk + 1;
                len -= chunk + 1;
                size_t n = r->len;
                if (n > 0 && r->buf[n - 1] == '\r')
                        n--;
                r->buf[n] = 0;
                r->len = 0;
                if (n == 0)
                        continue;   /* blank lines are ignored */
                k = on_line(user, r->buf, n);
                if (k < 0)
                        return k;
                if (k == RSD_LINE_PAUSE) {
                        if (len > 0) {
                                r->pending = malloc(len);
                                if (!r->pending)
                                        return -ENOMEM;
                                memcpy(r->pending, data, len);
                                r->pending_len = len;
                        }
                        return RSD_LINE_PAUSE;
                }
        }
        return 0;
}

int rsd_line_reader_resume(rsd_line_reader *r, rsd_line_cb on_line, rsd_raw_cb on_raw, void *user) {
        char *p = r->pending;
        size_t n = r->pending_len;
        r->pending = NULL;
        r->pending_len = 0;
        if (!p)
                return 0;
        int k = rsd_line_reader_feed(r, p, n, on_line, on_raw, user);
        free(p);
        return k;
}
