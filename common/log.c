#include "common/log.h"

#include <errno.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static int max_level = LOG_INFO;
static const char *ident = NULL;

void rsd_log_set_max_level(int level) { max_level = level; }
int rsd_log_get_max_level(void) { return max_level; }
void rsd_log_set_ident(const char *s) { ident = s; }

int rsd_log_internal(int level, int err, const char *file, int line, const char *fmt, ...) {
        int r = err < 0 ? err : -err;
        if (level > max_level)
                return r;
        int saved = errno;
        /* %m means the error passed in, not whatever errno happens to hold. */
        errno = err < 0 ? -err : err;
        char msg[2048];
        va_list ap;
        va_start(ap, fmt);
        vsnprintf(msg, sizeof(msg), fmt, ap);
        va_end(ap);
        if (max_level >= LOG_DEBUG)
                fprintf(stderr, "<%d>%s%s%s:%d: %s\n", level, ident ? ident : "", ident ? ": " : "",
                        file, line, msg);
        else
                fprintf(stderr, "<%d>%s%s%s\n", level, ident ? ident : "", ident ? ": " : "", msg);
        errno = saved;
        return r;
}
