/* Typed table cells rendered as aligned columns for people, and formatting helpers for
 * the human output of rsdctl. Every string that came from the daemon is escaped before it
 * reaches the terminal (labels and reasons are user input). */
#pragma once
#include <cJSON.h>
#include <errno.h>
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>

typedef enum table_cell_type {
        TABLE_EMPTY,       /* missing or null: "-" */
        TABLE_STRING,      /* left-aligned, escaped; "" shows as "-" */
        TABLE_INT,         /* right-aligned */
        TABLE_DOUBLE,      /* right-aligned, the column's precision */
        TABLE_BOOL,        /* "yes" / "no" */
        TABLE_SIZE,        /* bytes, shown as "12.3M" (IEC) */
        TABLE_TIMESTAMP,   /* ISO 8601 UTC string, shown in local time */
        TABLE_PERCENT,     /* a fraction (0.997), right-aligned as "99.7%", the column's precision */
        _TABLE_CELL_TYPE_MAX,
        _TABLE_CELL_TYPE_INVALID = -EINVAL,
} table_cell_type;

typedef struct table table;

/* Column headers, NULL-terminated. */
table *table_new(const char *header, ...) __attribute__((sentinel));
table *table_free(table *t);
/* Digits after the point for TABLE_DOUBLE cells of a column (default 2). */
void table_set_precision(table *t, size_t column, int digits);
/* digits significant digits instead ("0.01234", "-0.0002500", "3.100e-05"), for values
 * whose magnitude varies, such as the held-out score in nats per pixel-frame. */
void table_set_significant(table *t, size_t column, int digits);

/* Cells fill rows left to right. All return 0 or -ENOMEM. */
int table_add_empty(table *t);
int table_add_string(table *t, const char *s);
int table_add_int(table *t, int64_t v);
int table_add_double(table *t, double v);
int table_add_bool(table *t, bool v);
int table_add_size(table *t, uint64_t v);
int table_add_timestamp(table *t, const char *iso);
int table_add_percent(table *t, double fraction);
/* A cell of the given type from a JSON value; a missing, null or mistyped value is empty. */
int table_add_json(table *t, table_cell_type type, const cJSON *v);

size_t table_rows(const table *t);
/* Aligned columns separated by two spaces; the header only with legend. */
int table_print(const table *t, FILE *f, bool legend);

/* Formatting helpers; all return buf. */
char *fmt_size(uint64_t bytes, char *buf, size_t n);           /* "12.3M" */
/* digits significant digits, plain from 1e-4 to 1e6, else with an exponent; "-" when not
 * finite. */
char *fmt_sig(double v, int digits, char *buf, size_t n);
char *fmt_duration(double seconds, char *buf, size_t n);       /* "1h 2min 3s", "6.3s" */
char *fmt_clock(double seconds, char *buf, size_t n);          /* "1:02:03", "0:06" */
/* A fraction as a percentage with digits decimals ("99.7%"), more when that would round a
 * value that is not exactly 0 or 1 to "0.0%" or "100.0%". */
char *fmt_percent(double fraction, int digits, char *buf, size_t n);
/* ISO 8601 UTC → local "2026-12-12 23:20:01" (+".002" with ms, +" UTC" with zone);
 * an unparsable string is returned escaped as it is. */
char *fmt_timestamp(const char *iso, bool ms, bool zone, char *buf, size_t n);
/* Parses "2026-12-12T23:16:38.123Z"; returns seconds since the epoch or -1. */
double parse_iso8601(const char *iso);

/* Escapes control characters, C1 controls and invalid UTF-8 for a terminal. Returns a
 * malloc'd string or NULL on OOM. */
char *str_escape(const char *s);
/* Display width of a UTF-8 string (wcwidth per code point). */
size_t str_width(const char *s);

/* "Key: value" line with the key right-aligned to width (systemctl status style); the
 * value is escaped. */
void kv_print(FILE *f, int width, const char *key, const char *fmt, ...) __attribute__((format(printf, 4, 5)));
