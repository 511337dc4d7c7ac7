/* Line framing: split lines, partial reads, CRLF, blank lines, oversize, raw attachments. */
#include <errno.h>
#include <stdlib.h>

#include "check.h"
#include "proto/framing.h"

typedef struct collected {
        char lines[16][64];
        int n;
        char raw[256];
        size_t raw_len;
        int stop_after;   /* return an error after this many lines (0 = never) */
} collected;

static int on_line(void *user, char *line, size_t len) {
        collected *c = user;
        CHECK(strlen(line) == len);
        if (c->n < 16)
                snprintf(c->lines[c->n], sizeof(c->lines[0]), "%s", line);
        c->n++;
        return c->stop_after && c->n >= c->stop_after ? -ECANCELED : 0;
}

static int on_raw(void *user, const char *data, size_t len) {
        collected *c = user;
        CHECK(c->raw_len + len <= sizeof(c->raw));
        memcpy(c->raw + c->raw_len, data, len);
        c->raw_len += len;
        return 0;
}

static void test_split_and_partial(void) {
        rsd_line_reader r;
        collected c = {0};
        rsd_line_reader_init(&r, 1024);
        const char *stream = "{\"a\":1}\n{\"b\":2}\r\n\n{\"c\":3}\n{\"d\"";
        /* every split point must give the same lines */
        for (size_t cut = 0; cut <= strlen(stream); cut++) {
                rsd_line_reader_free(&r);
                rsd_line_reader_init(&r, 1024);
                memset(&c, 0, sizeof(c));
                CHECK_INT(rsd_line_reader_feed(&r, stream, cut, on_line, on_raw, &c), 0);
                CHECK_INT(rsd_line_reader_feed(&r, stream + cut, strlen(stream) - cut, on_line, on_raw, &c), 0);
                CHECK_INT(c.n, 3);
                CHECK_STR(c.lines[0], "{\"a\":1}");
                CHECK_STR(c.lines[1], "{\"b\":2}");   /* CR stripped */
                CHECK_STR(c.lines[2], "{\"c\":3}");   /* blank line skipped */
        }
        /* one byte at a time, then the tail completes */
        rsd_line_reader_free(&r);
        rsd_line_reader_init(&r, 1024);
        memset(&c, 0, sizeof(c));
        for (size_t i = 0; i < strlen(stream); i++)
                CHECK_INT(rsd_line_reader_feed(&r, stream + i, 1, on_line, on_raw, &c), 0);
        CHECK_INT(c.n, 3);
        CHECK_INT(rsd_line_reader_feed(&r, ":4}\n", 4, on_line, on_raw, &c), 0);
        CHECK_INT(c.n, 4);
        CHECK_STR(c.lines[3], "{\"d\":4}");
        rsd_line_reader_free(&r);
}

static void test_oversize(void) {
        rsd_line_reader r;
        collected c = {0};
        rsd_line_reader_init(&r, 16);
        /* exactly the limit is fine */
        CHECK_INT(rsd_line_reader_feed(&r, "0123456789abcdef\n", 17, on_line, on_raw, &c), 0);
        CHECK_INT(c.n, 1);
        /* one more byte, even split across reads, is not */
        CHECK_INT(rsd_line_reader_feed(&r, "0123456789", 10, on_line, on_raw, &c), 0);
        CHECK_INT(rsd_line_reader_feed(&r, "abcdefg", 7, on_line, on_raw, &c), -E2BIG);
        CHECK_INT(c.n, 1);
        /* the reader never held more than the limit */
        CHECK(r.len <= 16);
        rsd_line_reader_free(&r);
        /* a huge line without newline is refused without buffering it all */
        rsd_line_reader_init(&r, 1000);
        char *big = malloc(100000);
        memset(big, 'x', 100000);
        CHECK_INT(rsd_line_reader_feed(&r, big, 100000, on_line, on_raw, &c), -E2BIG);
        CHECK(r.cap <= 4096);
        free(big);
        rsd_line_reader_free(&r);
}

static void test_raw(void) {
        rsd_line_reader r;
        collected c = {0};
        rsd_line_reader_init(&r, 64);
        const char part1[] = "{\"att\":5}\n";
        CHECK_INT(rsd_line_reader_feed(&r, part1, strlen(part1), on_line, on_raw, &c), 0);
        CHECK_INT(c.n, 1);
        rsd_line_reader_expect_raw(&r, 5);
        /* raw bytes may contain newlines and arrive split; the next line follows them */
        CHECK_INT(rsd_line_reader_feed(&r, "a\nb", 3, on_line, on_raw, &c), 0);
        CHECK_INT(rsd_line_reader_feed(&r, "\ncnext\n", 7, on_line, on_raw, &c), 0);
        CHECK_INT((int)c.raw_len, 5);
        CHECK(memcmp(c.raw, "a\nb\nc", 5) == 0);
        CHECK_INT(c.n, 2);
        CHECK_STR(c.lines[1], "next");
        rsd_line_reader_free(&r);
}

static void test_callback_stops(void) {
        rsd_line_reader r;
        collected c = {.stop_after = 1};
        rsd_line_reader_init(&r, 64);
        CHECK_INT(rsd_line_reader_feed(&r, "a\nb\n", 4, on_line, on_raw, &c), -ECANCELED);
        CHECK_INT(c.n, 1);
        rsd_line_reader_free(&r);
}

int main(void) {
        test_split_and_partial();
        test_oversize();
        test_raw();
        test_callback_stops();
        return check_report("test_framing");
}
