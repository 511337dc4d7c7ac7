/* Line framing for the JSON-RPC stream: one JSON object per '\n'-terminated line,
 * optionally followed by raw attachment bytes whose sizes the line announced.
 *
 * The reader is a push parser: feed it whatever read() returned, it calls back once per
 * complete line (without the '\n'). It never holds more than max_line bytes of an
 * unfinished line; when a line grows beyond that, feeding returns -E2BIG and the stream
 * is unusable (the caller reports and closes). */
#pragma once
#include <stddef.h>
#include <stdint.h>

#define RSD_LINE_MAX_DEFAULT (16u << 20)   /* 16 MiB */

typedef struct rsd_line_reader {
        char *buf;
        size_t len, cap;
        size_t max_line;
        /* Raw mode: the next raw_left bytes are attachment payload, handed to on_raw. */
        uint64_t raw_left;
        /* Input not consumed because a callback asked to pause. */
        char *pending;
        size_t pending_len;
} rsd_line_reader;

/* A line callback returns 0 to go on, RSD_LINE_PAUSE to stop after this line and keep the
 * rest of the input for rsd_line_reader_resume(), or negative to stop with an error
 * (returned from rsd_line_reader_feed). */
#define RSD_LINE_PAUSE 1
typedef int (*rsd_line_cb)(void *user, char *line, size_t len);
typedef int (*rsd_raw_cb)(void *user, const char *data, size_t len);

void rsd_line_reader_init(rsd_line_reader *r, size_t max_line);
void rsd_line_reader_free(rsd_line_reader *r);
/* Expect n raw bytes before the next line (attachments). */
void rsd_line_reader_expect_raw(rsd_line_reader *r, uint64_t n);
/* Returns 0, RSD_LINE_PAUSE (the rest is kept), or a negative error. Must not be called
 * while input is pending: resume first. */
int rsd_line_reader_feed(rsd_line_reader *r, const char *data, size_t len,
                         rsd_line_cb on_line, rsd_raw_cb on_raw, void *user);
/* Processes kept input; same returns as feed. */
int rsd_line_reader_resume(rsd_line_reader *r, rsd_line_cb on_line, rsd_raw_cb on_raw, void *user);
static inline int rsd_line_reader_paused(const rsd_line_reader *r) { return r->pending != NULL; }
