/* Logging to stderr with syslog priority prefixes ("<6>"), which journald maps to
 * priorities. Library code returns errors; only the edges (main, RPC handlers) log. */
#pragma once
#include <syslog.h>

void rsd_log_set_max_level(int level);   /* LOG_INFO by default, LOG_DEBUG with --verbose */
int rsd_log_get_max_level(void);
void rsd_log_set_ident(const char *ident);
/* Returns -abs(err) when err != 0 so that "return rsd_log_errno(r, ...)" reads well. */
int rsd_log_internal(int level, int err, const char *file, int line, const char *fmt, ...)
        __attribute__((format(printf, 5, 6)));

#define rsd_log(level, ...)         rsd_log_internal(level, 0, __FILE__, __LINE__, __VA_ARGS__)
#define log_error(...)   rsd_log(LOG_ERR, __VA_ARGS__)
#define log_warning(...) rsd_log(LOG_WARNING, __VA_ARGS__)
#define log_notice(...)  rsd_log(LOG_NOTICE, __VA_ARGS__)
#define log_info(...)    rsd_log(LOG_INFO, __VA_ARGS__)
#define log_debug(...)   rsd_log(LOG_DEBUG, __VA_ARGS__)
/* %m in fmt prints strerror(-err). */
#define log_error_errno(err, ...)   rsd_log_internal(LOG_ERR, (err), __FILE__, __LINE__, __VA_ARGS__)
#define log_warning_errno(err, ...) rsd_log_internal(LOG_WARNING, (err), __FILE__, __LINE__, __VA_ARGS__)
