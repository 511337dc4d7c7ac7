#include "client/table.h"

#include <inttypes.h>
#include <math.h>
#include <stdarg.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <wchar.h>

typedef struct cell {
        table_cell_type type;
        union {
                char *s;
                int64_t i;
                double d;
                bool b;
                uint64_t size;
        };
} cell;

struct table {
        size_t n_columns;
        char **headers;
        int *precision;
        cell *cells;
        size_t n_cells, cap;
};

/* ---- strings ---- */

/* Decodes one UTF-8 sequence; returns its length, or 0 when invalid. */
static size_t utf8_decode(const unsigned char *s, uint32_t *ret) {
        uint32_t cp;
        size_t n;
        if (s[0] < 0x80) {
                *ret = s[0];
                return 1;
        } else if ((s[0] & 0xe0) == 0xc0) {
                cp = s[0] & 0x1f;
                n = 2;
        } else if ((s[0] & 0xf0) == 0xe0) {
                cp = s[0] & 0x0f;
                n = 3;
        } else if ((s[0] & 0xf8) == 0xf0) {
                cp = s[0] & 0x07;
                n = 4;
        } else
                return 0;
        for (size_t i = 1; i < n; i++) {
                if ((s[i] & 0xc0) != 0x80)
                        return 0;
                cp = (cp << 6) | (s[i] & 0x3f);
        }
        static const uint32_t min[] = { 0, 0, 0x80, 0x800, 0x10000 };
        if (cp < min[n] || cp > 0x10ffff || (cp >= 0xd800 && cp <= 0xdfff))
                return 0;
        *ret = cp;
        return n;
}

char *str_escape(const char *s) {
        if (!s)
                s = "";
        size_t len = strlen(s);
        char *out = malloc(len * 4 + 1), *o = out;
        if (!out)
                return NULL;
        const unsigned char *p = (const unsigned char *)s;
        while (*p) {
                uint32_t cp;
                size_t n = utf8_decode(p, &cp);
                if (n == 0) {
                        o += sprintf(o, "\\x%02x", *p);
                        p++;
                        continue;
                }
                if (cp < 0x20 || cp == 0x7f || (cp >= 0x80 && cp < 0xa0)) {
                        if (cp == '\n')
                                o += sprintf(o, "\\n");
                        else if (cp == '\t')
                                o += sprintf(o, "\\t");
                        else if (cp == '\r')
                                o += sprintf(o, "\\r");
                        else
                                for (size_t i = 0; i < n; i++)
                                        o += sprintf(o, "\\x%02x", p[i]);
                } else {
                        memcpy(o, p, n);
                        o += n;
                }
                p += n;
        }
        *o = 0;
        return out;
}

size_t str_width(const char *s) {
        size_t w = 0;
        const unsigned char *p = (const unsigned char *)s;
        while (*p) {
                uint32_t cp;
                size_t n = utf8_decode(p, &cp);
                if (n == 0) {
                        w++;
                        p++;
                        continue;
                }
                int cw = wcwidth((wchar_t)cp);
                w += cw < 0 ? 1 : (size_t)cw;
                p += n;
        }
        return w;
}

/* ---- formatting ---- */

char *fmt_size(uint64_t bytes, char *buf, size_t n) {
        static const char suffix[] = "KMGTPE";
        if (bytes < 1024) {
                snprintf(buf, n, "%" PRIu64 "B", bytes);
                return buf;
        }
        double v = (double)bytes;
        size_t i = 0;
        v /= 1024.0;
        while (v >= 1024.0 && i + 1 < sizeof(suffix) - 1) {
                v /= 1024.0;
                i++;
        }
        snprintf(buf, n, v < 10.0 ? "%.1f%c" : "%.0f%c", v, suffix[i]);
        return buf;
}

char *fmt_duration(double s, char *buf, size_t n) {
        if (!isfinite(s) || s < 0) {
                snprintf(buf, n, "-");
                return buf;
        }
        if (s < 60.0) {
                snprintf(buf, n, s < 10.0 ? "%.1fs" : "%.0fs", s);
                return buf;
        }
        uint64_t t = (uint64_t)llround(s);
        uint64_t d = t / 86400, h = t / 3600 % 24, m = t / 60 % 60, sec = t % 60;
        if (d > 0)
                snprintf(buf, n, "%" PRIu64 "d %" PRIu64 "h %" PRIu64 "min", d, h, m);
        else if (h > 0)
                snprintf(buf, n, "%" PRIu64 "h %" PRIu64 "min %" PRIu64 "s", h, m, sec);
        else
                snprintf(buf, n, "%" PRIu64 "min %" PRIu64 "s", m, sec);
        return buf;
}

char *fmt_clock(double s, char *buf, size_t n) {
        if (!isfinite(s) || s < 0 || s > 1e7) {
                snprintf(buf, n, "--:--");
                return buf;
        }
        uint64_t t = (uint64_t)llround(s);
        if (t >= 3600)
                snprintf(buf, n, "%" PRIu64 ":%02" PRIu64 ":%02" PRIu64, t / 3600, t / 60 % 60, t % 60);
        else
                snprintf(buf, n, "%" PRIu64 ":%02" PRIu64, t / 60, t % 60);
        return buf;
}

char *fmt_percent(double fraction, int digits, char *buf, size_t n) {
        if (!isfinite(fraction)) {
                snprintf(buf, n, "-");
                return buf;
        }
        double pct = fraction * 100.0;
        for (;; digits++) {
                snprintf(buf, n, "%.*f%%", digits, pct);
                double shown = strtod(buf, NULL);
                bool misleading = (shown == 0.0 && pct != 0.0) || (shown == 100.0 && pct < 100.0) ||
                                  (shown == 100.0 && pct > 100.0);
                if (!misleading || digits >= 4)
                        return buf;
        }
}

double parse_iso8601(const char *iso) {
        if (!iso)
                return -1;
        struct tm tm = { 0 };
        int ms = 0, consumed = 0;
        if (sscanf(iso, "%4d-%2d-%2dT%2d:%2d:%2d%n", &tm.tm_year, &tm.tm_mon, &tm.tm_mday, &tm.tm_hour,
                   &tm.tm_min, &tm.tm_sec, &consumed) != 6)
                return -1;
        const char *p = iso + consumed;
        if (*p == '.') {
                p++;
                int digits = 0;
                while (*p >= '0' && *p <= '9') {
                        if (digits < 3) {
                                ms = ms * 10 + (*p - '0');
                                digits++;
                        }
                        p++;
                }
                while (digits++ < 3)
                        ms *= 10;
        }
        if (strcmp(p, "Z") != 0 && strcmp(p, "+00:00") != 0)
                return -1;
        tm.tm_year -= 1900;
        tm.tm_mon -= 1;
        time_t t = timegm(&tm);
        if (t == (time_t)-1)
                return -1;
        return (double)t + ms / 1000.0;
}

char *fmt_timestamp(const char *iso, bool ms, bool zone, char *buf, size_t n) {
        double t = parse_iso8601(iso);
        if (t < 0) {
                char *e = str_escape(iso);
                snprintf(buf, n, "%s", e ? e : "-");
                free(e);
                return buf;
        }
        time_t sec = (time_t)t;
        struct tm tm;
        localtime_r(&sec, &tm);
        char a[64], z[16] = "";
        strftime(a, sizeof(a), "%Y-%m-%d %H:%M:%S", &tm);
        if (zone)
                strftime(z, sizeof(z), " %Z", &tm);
        if (ms)
                snprintf(buf, n, "%s.%03d%s", a, (int)llround((t - (double)sec) * 1000.0) % 1000, z);
        else
                snprintf(buf, n, "%s%s", a, z);
        return buf;
}

void kv_print(FILE *f, int width, const char *key, const char *fmt, ...) {
        char *v = NULL;
        va_list ap;
        va_start(ap, fmt);
        int r = vasprintf(&v, fmt, ap);
        va_end(ap);
        if (r < 0)
                return;
        char *e = str_escape(v);
        fprintf(f, "%*s: %s\n", width, key, e ? e : "");
        free(e);
        free(v);
}

/* ---- tables ---- */

table *table_new(const char *header, ...) {
        table *t = calloc(1, sizeof(*t));
        if (!t)
                return NULL;
        va_list ap;
        va_start(ap, header);
        for (const char *h = header; h; h = va_arg(ap, const char *))
                t->n_columns++;
        va_end(ap);
        t->headers = calloc(t->n_columns, sizeof(char *));
        t->precision = calloc(t->n_columns, sizeof(int));
        if (!t->headers || !t->precision)
                return table_free(t);
        va_start(ap, header);
        size_t i = 0;
        for (const char *h = header; h; h = va_arg(ap, const char *), i++) {
                t->headers[i] = strdup(h);
                t->precision[i] = 2;
                if (!t->headers[i]) {
                        va_end(ap);
                        return table_free(t);
                }
        }
        va_end(ap);
        return t;
}

table *table_free(table *t) {
        if (!t)
                return NULL;
        for (size_t i = 0; i < t->n_cells; i++)
                if (t->cells[i].type == TABLE_STRING || t->cells[i].type == TABLE_TIMESTAMP)
                        free(t->cells[i].s);
        if (t->headers)
                for (size_t i = 0; i < t->n_columns; i++)
                        free(t->headers[i]);
        free(t->headers);
        free(t->precision);
        free(t->cells);
        free(t);
        return NULL;
}

void table_set_precision(table *t, size_t column, int digits) {
        if (column < t->n_columns)
                t->precision[column] = digits;
}

void table_set_significant(table *t, size_t column, int digits) {
        if (column < t->n_columns && digits > 0)
                t->precision[column] = -digits;
}

char *fmt_sig(double v, int digits, char *buf, size_t n) {
        if (digits < 1)
                digits = 1;
        if (!isfinite(v))
                snprintf(buf, n, "-");
        else if (v == 0)
                snprintf(buf, n, "0");
        else if (fabs(v) >= 1e-4 && fabs(v) < 1e6) {
                int d = digits - 1 - (int)floor(log10(fabs(v)));
                snprintf(buf, n, "%.*f", d < 0 ? 0 : d > 12 ? 12 : d, v);
        } else
                snprintf(buf, n, "%.*e", digits - 1, v);
        return buf;
}

static cell *new_cell(table *t, table_cell_type type) {
        if (t->n_cells == t->cap) {
                size_t cap = t->cap ? t->cap * 2 : 64;
                cell *c = realloc(t->cells, cap * sizeof(*c));
                if (!c)
                        return NULL;
                t->cells = c;
                t->cap = cap;
        }
        cell *c = &t->cells[t->n_cells++];
        memset(c, 0, sizeof(*c));
        c->type = type;
        return c;
}

int table_add_empty(table *t) {
        return new_cell(t, TABLE_EMPTY) ? 0 : -ENOMEM;
}

static int add_str(table *t, table_cell_type type, const char *s) {
        char *d = strdup(s ? s : "");
        if (!d)
                return -ENOMEM;
        cell *c = new_cell(t, type);
        if (!c) {
                free(d);
                return -ENOMEM;
        }
        c->s = d;
        return 0;
}

int table_add_string(table *t, const char *s) {
        return add_str(t, TABLE_STRING, s);
}

int table_add_timestamp(table *t, const char *iso) {
        return add_str(t, TABLE_TIMESTAMP, iso);
}

int table_add_int(table *t, int64_t v) {
        cell *c = new_cell(t, TABLE_INT);
        if (!c)
                return -ENOMEM;
        c->i = v;
        return 0;
}

int table_add_double(table *t, double v) {
        cell *c = new_cell(t, TABLE_DOUBLE);
        if (!c)
                return -ENOMEM;
        c->d = v;
        return 0;
}

int table_add_percent(table *t, double fraction) {
        cell *c = new_cell(t, TABLE_PERCENT);
        if (!c)
                return -ENOMEM;
        c->d = fraction;
        return 0;
}

int table_add_bool(table *t, bool v) {
        cell *c = new_cell(t, TABLE_BOOL);
        if (!c)
                return -ENOMEM;
        c->b = v;
        return 0;
}

int table_add_size(table *t, uint64_t v) {
        cell *c = new_cell(t, TABLE_SIZE);
        if (!c)
                return -ENOMEM;
        c->size = v;
        return 0;
}

int table_add_json(table *t, table_cell_type type, const cJSON *v) {
        switch (type) {
        case TABLE_STRING:
                if (cJSON_IsString(v))
                        return table_add_string(t, v->valuestring);
                if (cJSON_IsNumber(v)) {
                        char b[64];
                        snprintf(b, sizeof(b), "%.15g", v->valuedouble);
                        return table_add_string(t, b);
                }
                break;
        case TABLE_TIMESTAMP:
                if (cJSON_IsString(v))
                        return table_add_timestamp(t, v->valuestring);
                break;
        case TABLE_INT:
                if (cJSON_IsNumber(v) && fabs(v->valuedouble) < 9.2e18)
                        return table_add_int(t, (int64_t)v->valuedouble);
                break;
        case TABLE_DOUBLE:
                if (cJSON_IsNumber(v))
                        return table_add_double(t, v->valuedouble);
                break;
        case TABLE_PERCENT:
                if (cJSON_IsNumber(v))
                        return table_add_percent(t, v->valuedouble);
                break;
        case TABLE_BOOL:
                if (cJSON_IsBool(v))
                        return table_add_bool(t, cJSON_IsTrue(v));
                break;
        case TABLE_SIZE:
                if (cJSON_IsNumber(v) && v->valuedouble >= 0 && v->valuedouble < 1.8e19)
                        return table_add_size(t, (uint64_t)v->valuedouble);
                break;
        default:
                break;
        }
        return table_add_empty(t);
}

size_t table_rows(const table *t) {
        return t->n_columns ? t->n_cells / t->n_columns : 0;
}

static char *render(const table *t, const cell *c, size_t column) {
        char b[128], *s = NULL;
        switch (c->type) {
        case TABLE_STRING:
                return str_escape(c->s && c->s[0] ? c->s : "-");
        case TABLE_TIMESTAMP:
                return strdup(fmt_timestamp(c->s, false, false, b, sizeof(b)));
        case TABLE_INT:
                snprintf(b, sizeof(b), "%" PRId64, c->i);
                break;
        case TABLE_DOUBLE:
                if (t->precision[column] < 0)
                        fmt_sig(c->d, -t->precision[column], b, sizeof(b));
                else
                        snprintf(b, sizeof(b), "%.*f", t->precision[column], c->d);
                break;
        case TABLE_PERCENT:
                fmt_percent(c->d, t->precision[column], b, sizeof(b));
                break;
        case TABLE_BOOL:
                snprintf(b, sizeof(b), "%s", c->b ? "yes" : "no");
                break;
        case TABLE_SIZE:
                fmt_size(c->size, b, sizeof(b));
                break;
        default:
                snprintf(b, sizeof(b), "-");
                break;
        }
        s = strdup(b);
        return s;
}

static bool right_aligned(table_cell_type type) {
        return type == TABLE_INT || type == TABLE_DOUBLE || type == TABLE_SIZE || type == TABLE_PERCENT;
}

int table_print(const table *t, FILE *f, bool legend) {
        size_t nc = t->n_columns, rows = table_rows(t);
        char **text = calloc(t->n_cells ? t->n_cells : 1, sizeof(char *));
        size_t *width = calloc(nc, sizeof(size_t));
        bool *right = calloc(nc, sizeof(bool)), *numeric = calloc(nc, sizeof(bool)),
             *textual = calloc(nc, sizeof(bool));
        int r = 0;
        if (!text || !width || !right || !numeric || !textual) {
                r = -ENOMEM;
                goto finish;
        }
        for (size_t i = 0; i < nc; i++)
                width[i] = legend ? str_width(t->headers[i]) : 0;
        for (size_t i = 0; i < rows * nc; i++) {
                text[i] = render(t, &t->cells[i], i % nc);
                if (!text[i]) {
                        r = -ENOMEM;
                        goto finish;
                }
                width[i % nc] = width[i % nc] > str_width(text[i]) ? width[i % nc] : str_width(text[i]);
                /* A column is numeric when all its non-empty cells are. */
                if (t->cells[i].type != TABLE_EMPTY) {
                        if (right_aligned(t->cells[i].type))
                                numeric[i % nc] = true;
                        else
                                textual[i % nc] = true;
                }
        }
        for (size_t i = 0; i < nc; i++)
                right[i] = numeric[i] && !textual[i];
        for (size_t row = legend ? 0 : 1; row <= rows; row++) {
                for (size_t col = 0; col < nc; col++) {
                        const char *s = row == 0 ? t->headers[col] : text[(row - 1) * nc + col];
                        size_t pad = width[col] - str_width(s);
                        bool last = col + 1 == nc;
                        if (right[col])
                                fprintf(f, "%*s%s", (int)pad, "", s);
                        else
                                fprintf(f, "%s%*s", s, last ? 0 : (int)pad, "");
                        if (!last)
                                fputs("  ", f);
                }
                fputc('\n', f);
        }
finish:
        if (text)
                for (size_t i = 0; i < t->n_cells; i++)
                        free(text[i]);
        free(text);
        free(width);
        free(right);
        free(numeric);
        free(textual);
        return r;
}
