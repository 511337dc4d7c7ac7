/* The HTML report of a noise model (report.h).
 *
 * The section writers print straight into the FILE and don't check each fprintf: a failed
 * write sets the stream's error flag, which rsd_report_write_html() checks once at the end.
 * Every value read from doc goes through the j*() accessors, which turn a missing, null or
 * mistyped field into NULL or NaN, and every NaN is printed as a dash. */
#include "client/report.h"

#include <errno.h>
#include <math.h>
#include <stdarg.h>
#include <stdbool.h>
#include <stdlib.h>
#include <string.h>

#define DASH "\u2014"
#define REPLACEMENT "\ufffd"
#define NOT_YET "not computed yet"

/* The history line's colour; tests/integration/reportcheck.py looks for it. */
#define HISTORY_COLOR "#d62728"
#define OBS_COLOR "#222222"
#define BASE_COLOR "#8c8c8c"
#define CAND_COLOR "#1f77b4"

typedef struct report {
        FILE *f;
        const cJSON *doc, *model, *history, *comparison, *diagnosis;
        const rsd_report_image *images;
        size_t n_images;
} report;

/* ---- JSON access that copes with anything ---- */

static const cJSON *jget(const cJSON *o, const char *key) {
        return cJSON_IsObject(o) ? cJSON_GetObjectItemCaseSensitive(o, key) : NULL;
}

static double jnum(const cJSON *o, const char *key) {
        const cJSON *v = jget(o, key);
        return cJSON_IsNumber(v) && isfinite(v->valuedouble) ? v->valuedouble : NAN;
}

static const char *jstr(const cJSON *o, const char *key) {
        const cJSON *v = jget(o, key);
        return cJSON_IsString(v) ? v->valuestring : NULL;
}

static const cJSON *jobj(const cJSON *o, const char *key) {
        const cJSON *v = jget(o, key);
        return cJSON_IsObject(v) ? v : NULL;
}

static const cJSON *jarr(const cJSON *o, const char *key) {
        const cJSON *v = jget(o, key);
        return cJSON_IsArray(v) ? v : NULL;
}

/* 1 true, 0 false, -1 missing or not a boolean. */
static int jbool(const cJSON *o, const char *key) {
        const cJSON *v = jget(o, key);
        return cJSON_IsBool(v) ? cJSON_IsTrue(v) : -1;
}

static int jsize(const cJSON *arr) {
        return cJSON_IsArray(arr) ? cJSON_GetArraySize(arr) : 0;
}

/* ---- escaping ---- */

/* Length of the valid UTF-8 sequence at s (NUL-terminated, so the continuation test stops
 * at the terminator) and its code point in *cp; 0 when invalid. */
static size_t utf8_seq(const unsigned char *s, uint32_t *ret) {
        unsigned char c = s[0];
        uint32_t cp;
        size_t n;
        if (c < 0x80) {
                *ret = c;
                return 1;
        }
        if (c >= 0xc2 && c <= 0xdf) {
                n = 2;
                cp = c & 0x1f;
        } else if (c >= 0xe0 && c <= 0xef) {
                n = 3;
                cp = c & 0x0f;
        } else if (c >= 0xf0 && c <= 0xf4) {
                n = 4;
                cp = c & 0x07;
        } else
                return 0;
        for (size_t i = 1; i < n; i++) {
                if ((s[i] & 0xc0) != 0x80)
                        return 0;
                cp = (cp << 6) | (s[i] & 0x3f);
        }
        if ((n == 3 && cp < 0x800) || (n == 4 && (cp < 0x10000 || cp > 0x10ffff)) || (cp >= 0xd800 && cp <= 0xdfff))
                return 0;
        *ret = cp;
        return n;
}

/* Writes at most max characters of s escaped, with "…" when it was cut. */
static void put_esc_max(FILE *f, const char *s, size_t max) {
        if (!s)
                return;
        const unsigned char *p = (const unsigned char *)s;
        for (size_t chars = 0; *p; chars++) {
                if (chars == max) {
                        fputs("\u2026", f);
                        return;
                }
                switch (*p) {
                case '&':
                        fputs("&amp;", f);
                        p++;
                        continue;
                case '<':
                        fputs("&lt;", f);
                        p++;
                        continue;
                case '>':
                        fputs("&gt;", f);
                        p++;
                        continue;
                case '"':
                        fputs("&quot;", f);
                        p++;
                        continue;
                case '\'':
                        fputs("&#39;", f);
                        p++;
                        continue;
                }
                uint32_t cp = 0;
                size_t n = utf8_seq(p, &cp);
                if (n == 0) {
                        /* one replacement per bad byte: the next byte may start a valid one */
                        fputs(REPLACEMENT, f);
                        p++;
                        continue;
                }
                if ((cp < 0x20 && cp != '\t' && cp != '\n') || (cp >= 0x7f && cp < 0xa0))
                        fputs(REPLACEMENT, f);
                else
                        fwrite(p, 1, n, f);
                p += n;
        }
}

static void ht(FILE *f, const char *s) {
        put_esc_max(f, s, SIZE_MAX);
}

/* Text or DASH. */
static void ht_or_dash(FILE *f, const char *s) {
        if (s && *s)
                ht(f, s);
        else
                fputs(DASH, f);
}

/* Markup: the format and its arguments are trusted (no text from doc). */
static void hf(FILE *f, const char *fmt, ...) __attribute__((format(printf, 2, 3)));
static void hf(FILE *f, const char *fmt, ...) {
        va_list ap;
        va_start(ap, fmt);
        vfprintf(f, fmt, ap);
        va_end(ap);
}

/* Formatted text, escaped; labels only, so a cut at 511 bytes is fine. */
static void htf(FILE *f, const char *fmt, ...) __attribute__((format(printf, 2, 3)));
static void htf(FILE *f, const char *fmt, ...) {
        char buf[512];
        va_list ap;
        va_start(ap, fmt);
        vsnprintf(buf, sizeof buf, fmt, ap);
        va_end(ap);
        ht(f, buf);
}

int rsd_report_escape(const char *s, char **ret) {
        char *buf = NULL;
        size_t len = 0;
        if (!ret)
                return -EINVAL;
        FILE *f = open_memstream(&buf, &len);
        if (!f)
                return -ENOMEM;
        ht(f, s);
        bool bad = ferror(f);
        if (fclose(f) != 0 || bad) {
                free(buf);
                return -ENOMEM;
        }
        *ret = buf;
        return 0;
}

/* ---- base64 ---- */

static const char B64[] = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";

/* One quantum: n = 1..3 input bytes to 4 characters, '='-padded. */
static void b64_quantum(const uint8_t *in, size_t n, char *out) {
        uint32_t v = (uint32_t)in[0] << 16;
        if (n > 1)
                v |= (uint32_t)in[1] << 8;
        if (n > 2)
                v |= in[2];
        out[0] = B64[(v >> 18) & 63];
        out[1] = B64[(v >> 12) & 63];
        out[2] = n > 1 ? B64[(v >> 6) & 63] : '=';
        out[3] = n > 2 ? B64[v & 63] : '=';
}

int rsd_report_base64(const void *data, size_t len, char **ret) {
        if (!ret || (!data && len))
                return -EINVAL;
        if (len / 3 >= (SIZE_MAX - 5) / 4)
                return -ENOMEM;
        size_t n = (len + 2) / 3 * 4;
        char *out = malloc(n + 1);
        if (!out)
                return -ENOMEM;
        const uint8_t *p = data;
        for (size_t i = 0, o = 0; i < len; i += 3, o += 4)
                b64_quantum(p + i, len - i < 3 ? len - i : 3, out + o);
        out[n] = '\0';
        *ret = out;
        return 0;
}

/* Streams the encoding in chunks: error maps are megabytes, no need for a copy. */
static void put_base64(FILE *f, const uint8_t *p, size_t len) {
        char buf[4096];
        size_t o = 0;
        for (size_t i = 0; i < len; i += 3) {
                b64_quantum(p + i, len - i < 3 ? len - i : 3, buf + o);
                o += 4;
                if (o == sizeof buf) {
                        fwrite(buf, 1, o, f);
                        o = 0;
                }
        }
        fwrite(buf, 1, o, f);
}

/* ---- numbers for people ---- */

typedef struct numstr {
        char s[64];
} numstr;

/* sig significant digits, plain notation from 0.0001 to 10⁷. */
static numstr num(double v, int sig) {
        numstr r;
        if (!isfinite(v))
                snprintf(r.s, sizeof r.s, "%s", DASH);
        else if (v == 0)
                snprintf(r.s, sizeof r.s, "0");
        else if (fabs(v) >= 1e-4 && fabs(v) < 1e7) {
                int d = sig - 1 - (int)floor(log10(fabs(v)));
                d = d < 0 ? 0 : d > 9 ? 9 : d;
                snprintf(r.s, sizeof r.s, "%.*f", d, v);
        } else
                snprintf(r.s, sizeof r.s, "%.*e", sig > 1 ? sig - 1 : 0, v);
        return r;
}

/* The same without trailing zeros ("0.5", not "0.500"): for labels and single values. */
static numstr num_short(double v, int sig) {
        numstr r = num(v, sig);
        if (strchr(r.s, '.') && !strchr(r.s, 'e')) {
                size_t n = strlen(r.s);
                while (n > 0 && r.s[n - 1] == '0')
                        r.s[--n] = '\0';
                if (n > 0 && r.s[n - 1] == '.')
                        r.s[--n] = '\0';
        }
        if (strcmp(r.s, "-0") == 0)
                snprintf(r.s, sizeof r.s, "0");
        return r;
}

static numstr num_signed(double v, int sig) {
        numstr r = num(v, sig);
        if (isfinite(v) && v > 0 && strlen(r.s) + 1 < sizeof r.s) {
                memmove(r.s + 1, r.s, strlen(r.s) + 1);
                r.s[0] = '+';
        }
        return r;
}

static numstr num_int(double v) {
        numstr r;
        if (isfinite(v) && fabs(v) < 1e15)
                snprintf(r.s, sizeof r.s, "%.0f", v);
        else
                snprintf(r.s, sizeof r.s, "%s", DASH);
        return r;
}

/* Counts: "950", "12.3 k", "8.00 M". */
static numstr num_count(double v) {
        static const char *const suffix[] = { " k", " M", " G", " T" };
        numstr r;
        if (!isfinite(v) || fabs(v) < 1e4)
                return num_int(v);
        int k = 0;
        v /= 1e3;
        while (fabs(v) >= 1e3 && k < 3) {
                v /= 1e3;
                k++;
        }
        snprintf(r.s, sizeof r.s, "%.*f%s", fabs(v) >= 100 ? 0 : fabs(v) >= 10 ? 1 : 2, v, suffix[k]);
        return r;
}

/* Metres as mm below a metre: depth noise and CRPS are millimetres. */
static numstr num_mm(double metres) {
        numstr r;
        if (!isfinite(metres))
                return num(metres, 3);
        if (fabs(metres) < 1)
                snprintf(r.s, sizeof r.s, "%.40s mm", num(metres * 1e3, 3).s);
        else
                snprintf(r.s, sizeof r.s, "%.40s m", num(metres, 3).s);
        return r;
}

/* Two values as "a / b" (observed / predicted), each through fn. */
typedef numstr (*num_fn)(double);
static numstr num_pair(num_fn fn, double a, double b) {
        numstr r;
        snprintf(r.s, sizeof r.s, "%.30s / %.30s", fn(a).s, fn(b).s);
        return r;
}

/* A fraction as a percentage. */
static numstr num_pct(double fraction) {
        numstr r;
        if (!isfinite(fraction))
                return num(fraction, 3);
        double p = fraction * 100;
        if (fabs(p) >= 100)
                snprintf(r.s, sizeof r.s, "%.0f%%", p);
        else
                snprintf(r.s, sizeof r.s, "%.40s%%", num(p, 3).s);
        return r;
}

/* A value in its unit ("m" shown as mm, "deg" as °, "1" without unit). Output through ht():
 * the unit comes from doc. */
static numstr num_unit(double v, const char *unit) {
        numstr r;
        if (!isfinite(v))
                return num(v, 3);
        if (unit && strcmp(unit, "m") == 0)
                return num_mm(v);
        if (!unit || !*unit || strcmp(unit, "1") == 0)
                return num_short(v, 4);
        if (strcmp(unit, "deg") == 0)
                snprintf(r.s, sizeof r.s, "%.40s\u00b0", num_short(v, 4).s);
        else
                snprintf(r.s, sizeof r.s, "%.40s %.16s", num_short(v, 4).s, unit);
        return r;
}

/* The held-out score: the model's excess negative log-likelihood over what the measurements
 * allow, nats per pixel-frame, with 4 significant digits ("0.009111"). Its parts the same way. */
#define SCORE_UNIT "nats per pixel-frame"

static numstr num_score(const cJSON *scores) {
        return num(jnum(scores, "score"), 4);
}

static numstr num_part(const cJSON *scores, const char *key) {
        return num(jnum(scores, key), 4);
}

/* "12.3 mm" of a scores object's CRPS (metres). */
static numstr num_crps(const cJSON *scores) {
        return num_mm(jnum(scores, "crps_m"));
}

/* "2026-12-12T23:16:38.123Z" → "2026-12-12 23:16:38 UTC"; anything else escaped as it is. */
static void put_time(FILE *f, const char *iso) {
        if (!iso || !*iso) {
                fputs(DASH, f);
                return;
        }
        size_t n = strlen(iso);
        if (n >= 19 && iso[4] == '-' && iso[7] == '-' && iso[10] == 'T' && iso[13] == ':') {
                char buf[20];
                memcpy(buf, iso, 19);
                buf[10] = ' ';
                buf[19] = '\0';
                ht(f, buf);
                if (iso[n - 1] == 'Z')
                        fputs(" UTC", f);
                return;
        }
        ht(f, iso);
}

/* "1, 2, 3" of an array of numbers. */
static void put_int_list(FILE *f, const cJSON *arr) {
        const cJSON *it;
        int n = 0;
        cJSON_ArrayForEach(it, arr) {
                if (!cJSON_IsNumber(it))
                        continue;
                hf(f, "%s%s", n++ ? ", " : "", num_int(it->valuedouble).s);
        }
        if (!n)
                fputs(DASH, f);
}

/* The effects as chips. */
static void put_effects(FILE *f, const cJSON *arr, bool chips) {
        const cJSON *it;
        int n = 0;
        cJSON_ArrayForEach(it, arr) {
                if (!cJSON_IsString(it))
                        continue;
                if (chips) {
                        fputs("<span class=\"chip\">", f);
                        ht(f, it->valuestring);
                        fputs("</span> ", f);
                } else {
                        if (n)
                                fputs(", ", f);
                        ht(f, it->valuestring);
                }
                n++;
        }
        if (!n)
                fputs(chips ? "<span class=\"muted\">none</span>" : DASH, f);
}

static void note(FILE *f, const char *text) {
        fputs("<p class=\"note\">", f);
        ht(f, text);
        fputs("</p>\n", f);
}

/* A small horizontal bar for a share in 0..1, and its percentage. */
static void share_bar(FILE *f, double share) {
        double w = isfinite(share) ? share * 100 : 0;
        w = w < 0 ? 0 : w > 100 ? 100 : w;
        hf(f, "<span class=\"bar\"><span style=\"width:%.1f%%\"></span></span> %s", w, num_pct(share).s);
}

/* ---- SVG helpers ---- */

typedef struct axis {
        double d0, d1;  /* data range */
        double p0, p1;  /* pixel range */
} axis;

static double axmap(const axis *a, double v) {
        double span = a->d1 - a->d0;
        return span != 0 ? a->p0 + (v - a->d0) / span * (a->p1 - a->p0) : (a->p0 + a->p1) / 2;
}

static double nice_step(double span, int target) {
        if (!(span > 0) || !isfinite(span))
                return 1;
        double raw = span / target, mag = pow(10, floor(log10(raw))), r = raw / mag;
        return (r <= 1 ? 1 : r <= 2 ? 2 : r <= 2.5 ? 2.5 : r <= 5 ? 5 : 10) * mag;
}

/* Widens [lo, hi] to multiples of a round step giving about target intervals; returns it. */
static double nice_range(double *lo, double *hi, int target) {
        if (!isfinite(*lo) || !isfinite(*hi)) {
                *lo = 0;
                *hi = 1;
        }
        if (!(*hi > *lo)) {
                double d = *lo != 0 ? fabs(*lo) * 0.1 : 1;
                *lo -= d;
                *hi += d;
        }
        double step = nice_step(*hi - *lo, target);
        *lo = floor(*lo / step + 1e-9) * step;
        *hi = ceil(*hi / step - 1e-9) * step;
        return step;
}

/* Decimals that show every multiple of step exactly. */
static int tick_digits(double step) {
        int d = 0;
        double s = step;
        while (d < 6 && fabs(s - round(s)) > 1e-6 * fabs(s)) {
                s *= 10;
                d++;
        }
        return d;
}

/* Horizontal grid lines with labels on the left of x0. */
static void svg_yticks(FILE *f, const axis *y, double lo, double hi, double step, double x0, double x1) {
        int d = tick_digits(step);
        long n = lround((hi - lo) / step);
        n = n < 0 ? 0 : n > 40 ? 40 : n;
        for (long i = 0; i <= n; i++) {
                double t = lo + (double)i * step, py = axmap(y, t);
                if (fabs(t) < fabs(step) * 1e-9)
                        t = 0;
                hf(f, "<line class=\"grid\" x1=\"%.1f\" y1=\"%.1f\" x2=\"%.1f\" y2=\"%.1f\"/>"
                      "<text class=\"tick\" x=\"%.1f\" y=\"%.1f\" text-anchor=\"end\">%.*f</text>\n",
                   x0, py, x1, py, x0 - 6, py + 4, d, t);
        }
}

/* ---- the page ---- */

static const char CSS[] =
        ":root{--fg:#1f2328;--muted:#656d76;--line:#d8dee4;--soft:#f6f8fa;--accent:#1f77b4}\n"
        "*{box-sizing:border-box}\n"
        "body{margin:0;background:#fff;color:var(--fg);font:14px/1.5 system-ui,-apple-system,"
        "\"Segoe UI\",Roboto,\"Noto Sans\",\"DejaVu Sans\",sans-serif}\n"
        "main{max-width:1100px;margin:0 auto;padding:24px 24px 64px}\n"
        "h1{font-size:26px;margin:0 0 2px;font-weight:650}\n"
        "h2{font-size:19px;margin:40px 0 12px;padding-bottom:6px;border-bottom:1px solid var(--line)}\n"
        "h3{font-size:15px;margin:24px 0 8px}\n"
        "p{margin:8px 0}\n"
        ".sub,.muted{color:var(--muted)}\n"
        "nav{margin:14px 0 0;display:flex;flex-wrap:wrap;gap:6px}\n"
        "nav a{color:var(--accent);text-decoration:none;padding:2px 10px;border:1px solid var(--line);"
        "border-radius:12px;font-size:13px}\n"
        "dl.kv{display:grid;grid-template-columns:max-content 1fr;gap:4px 18px;margin:0}\n"
        "dl.kv dt{color:var(--muted)}dl.kv dd{margin:0}\n"
        ".chip{display:inline-block;background:#eef4fb;border:1px solid #cfe0f1;border-radius:10px;"
        "padding:0 8px;margin:1px 0;font-size:12.5px}\n"
        ".headline{font-size:20px;font-weight:650}\n"
        ".note{color:var(--muted);background:var(--soft);border-left:3px solid var(--line);padding:8px 12px;"
        "font-style:italic}\n"
        ".verdict{font-size:15px;padding:10px 14px;border-radius:6px;background:#eef7ee;"
        "border:1px solid #b7dcb7}\n"
        ".verdict.none{background:var(--soft);border-color:var(--line)}\n"
        ".warn{color:#9a4d00;font-weight:600}\n"
        "table{border-collapse:collapse;width:100%;font-size:13px;font-variant-numeric:tabular-nums;"
        "margin:6px 0 10px}\n"
        "th,td{padding:4px 7px;border-bottom:1px solid #eaeef2;text-align:right;vertical-align:top;"
        "white-space:nowrap}\n"
        "th{background:var(--soft);font-weight:600}\n"
        "th.l,td.l{text-align:left}\n"
        "td.l,td.doc{white-space:normal}\n"
        ".scroll{overflow-x:auto}\n"
        "td.doc{text-align:left;color:var(--muted);font-size:12.5px;max-width:340px}\n"
        "tr.cur td{background:#fff8e6}\n"
        "tr.hot td{background:#fdf1f1}\n"
        ".bar{display:inline-block;width:70px;height:9px;background:#eaeef2;vertical-align:middle;"
        "border-radius:2px;overflow:hidden}\n"
        ".bar>span{display:block;height:100%;background:#7b61b0}\n"
        "svg{max-width:100%;height:auto;display:block}\n"
        "svg text{font-size:12px;fill:#333}\n"
        "svg text.tick{font-size:11px;fill:#57606a}\n"
        "svg text.small{font-size:10.5px;fill:#57606a}\n"
        "svg text.title{font-size:13px;font-weight:600}\n"
        "svg .grid{stroke:#eaeef2;stroke-width:1}\n"
        "svg .axis{stroke:#8c959f;stroke-width:1;fill:none}\n"
        "svg.inline{display:inline-block;vertical-align:middle}\n"
        "details{border:1px solid var(--line);border-radius:6px;margin:8px 0;padding:0 12px}\n"
        "details[open]{padding-bottom:8px}\n"
        "summary{cursor:pointer;padding:8px 0;font-weight:600}\n"
        "summary .muted{font-weight:400}\n"
        ".flex{display:flex;flex-wrap:wrap;gap:24px;align-items:flex-start}\n"
        ".maps{display:grid;grid-template-columns:repeat(auto-fill,minmax(480px,1fr));gap:20px}\n"
        "figure{margin:0}\n"
        "figure img{width:100%;height:auto;display:block;border:1px solid var(--line);"
        "image-rendering:pixelated}\n"
        "figcaption{font-size:13px;margin-top:6px}\n"
        ".legend{display:flex;align-items:center;gap:8px;font-size:12px;color:var(--muted);margin-top:4px}\n"
        ".ramp{flex:1;height:12px;border:1px solid var(--line);background:linear-gradient(to right,"
        "rgb(33,102,172),rgb(146,197,222),rgb(247,247,247),rgb(244,165,130),rgb(178,24,43))}\n"
        ".swatch{display:inline-block;width:12px;height:12px;vertical-align:middle;border:1px solid #999;"
        "background:rgb(128,128,128)}\n"
        "footer{margin-top:48px;color:var(--muted);font-size:12px}\n";

static const char *model_name(const report *rp) {
        const char *s = jstr(rp->model, "name");
        if (!s)
                s = jstr(rp->history, "name");
        if (!s)
                s = jstr(rp->comparison, "model");
        return s;
}

/* The held-out scores to headline: the comparison's, else those stored with the model. */
static const cJSON *headline_scores(const report *rp, bool *from_comparison) {
        const cJSON *s = jobj(rp->comparison, "scores");
        *from_comparison = s != NULL;
        return s ? s : jobj(rp->model, "scores");
}

static void write_head(const report *rp) {
        FILE *f = rp->f;
        const char *name = model_name(rp);
        double version = jnum(rp->model, "version");
        fputs("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
              "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n<title>", f);
        fputs("Noise model ", f);
        ht_or_dash(f, name);
        if (isfinite(version))
                hf(f, " v%s", num_int(version).s);
        fputs(" \u2014 rsd report</title>\n<style>\n", f);
        fputs(CSS, f);
        fputs("</style>\n</head>\n<body>\n<main>\n<header>\n<h1>Noise model ", f);
        ht_or_dash(f, name);
        if (isfinite(version))
                hf(f, " <span class=\"muted\">v%s</span>", num_int(version).s);
        fputs("</h1>\n<p class=\"sub\">", f);
        const char *camera = jstr(rp->model, "camera");
        if (camera) {
                fputs("Camera ", f);
                ht(f, camera);
                fputs(" \u00b7 ", f);
        }
        fputs("report generated ", f);
        put_time(f, jstr(rp->doc, "generated"));
        fputs("</p>\n<nav><a href=\"#summary\">Summary</a><a href=\"#history\">History</a>"
              "<a href=\"#diagnosis\">Diagnosis</a><a href=\"#params\">Parameters</a>"
              "<a href=\"#calibration\">Calibration</a><a href=\"#tables\">Stratified tables</a>"
              "<a href=\"#maps\">Error maps</a></nav>\n</header>\n", f);
}

static void scores_header(FILE *f, const char *first) {
        hf(f, "<tr><th class=\"l\">%s</th><th title=\"held-out excess negative log-likelihood over what the "
              "measurements allow, " SCORE_UNIT "; lower is better, about 0 for a model that describes the "
              "frames\">score</th><th title=\"the dropout (Bernoulli) part of the score\">dropout part</th>"
              "<th title=\"the depth-noise part of the score (temporal spread of valid pixels)\">noise part</th>"
              "<th title=\"static offset of a pixel's mean from the ground truth, same units; not part of the "
              "score\">static</th>"
              "<th title=\"continuous ranked probability score of sampled frames, mean per pixel-frame; lower is "
              "better\">CRPS</th><th title=\"nats per pixel-frame\">joint NLL</th>"
              "<th title=\"dropout log-loss, nats per pixel-frame\">log-loss</th><th>Brier</th>"
              "<th title=\"expected calibration error of the dropout probability\">ECE</th>"
              "<th>dropout obs. / pred.</th><th>z mean / std</th>"
              "<th title=\"median over pixels of |ln(measured σ / predicted σ)|\">median |ln \u03c3 ratio|</th>"
              "<th>pixel-frames</th></tr>\n",
           first);
}

/* One row of scores; label is markup-free text. */
static void scores_row(FILE *f, const char *label, double scene, const cJSON *s) {
        fputs("<tr><td class=\"l\">", f);
        if (label)
                ht(f, label);
        else
                hf(f, "scene %s", num_int(scene).s);
        hf(f, "</td><td><b>%s</b></td><td>%s</td><td>%s</td><td class=\"muted\">%s</td>", num_score(s).s,
           num_part(s, "score_dropout").s, num_part(s, "score_noise").s, num_part(s, "score_static").s);
        hf(f, "<td>%s</td><td>%s</td><td>%s</td><td>%s</td><td>%s</td><td>%s</td><td>%s / %s</td>"
              "<td>%s</td><td>%s</td></tr>\n",
           num_crps(s).s, num(jnum(s, "nll_joint"), 4).s, num(jnum(s, "logloss"), 4).s,
           num(jnum(s, "brier"), 3).s, num(jnum(s, "ece"), 3).s,
           num_pair(num_pct, jnum(s, "obs_dropout"), jnum(s, "pred_dropout")).s,
           num(jnum(s, "z_mean"), 3).s, num(jnum(s, "z_std"), 3).s,
           num(jnum(s, "median_abs_log_sigma_ratio"), 3).s, num_count(jnum(s, "frames")).s);
}

static void write_summary(const report *rp) {
        FILE *f = rp->f;
        const cJSON *m = rp->model;
        fputs("<section id=\"summary\">\n<h2>Summary</h2>\n", f);
        if (!m) {
                note(f, "No model in this report: the model was " NOT_YET ".");
                fputs("</section>\n", f);
                return;
        }
        bool from_cmp;
        const cJSON *scores = headline_scores(rp, &from_cmp);
        fputs("<dl class=\"kv\">\n<dt>Held-out score</dt><dd>", f);
        if (isfinite(jnum(scores, "score"))) {
                hf(f, "<span class=\"headline\">%s</span> " SCORE_UNIT, num_score(scores).s);
                if (from_cmp) {
                        fputs(", scenes ", f);
                        put_int_list(f, jarr(rp->comparison, "scenes"));
                        double cv = jnum(rp->comparison, "version");
                        if (isfinite(cv) && cv != jnum(m, "version"))
                                hf(f, " <span class=\"warn\">(compared version %s, not this one)</span>",
                                   num_int(cv).s);
                } else
                        fputs(", stored with the model", f);
                hf(f, "<br>= dropout %s + noise %s <span class=\"muted\">(static offset %s, not in the score; "
                      "CRPS %s)</span><br><span class=\"muted\">The held-out excess NLL: lower is better, about 0 "
                      "when the model describes the held-out frames as well as they can be described.</span>",
                   num_part(scores, "score_dropout").s, num_part(scores, "score_noise").s,
                   num_part(scores, "score_static").s, num_crps(scores).s);
        } else
                fputs("<span class=\"muted\">" NOT_YET "</span>", f);
        fputs("</dd>\n<dt>Model</dt><dd>", f);
        ht_or_dash(f, jstr(m, "name"));
        hf(f, "</dd>\n<dt>Version</dt><dd>%s", num_int(jnum(m, "version")).s);
        const char *change = jstr(m, "change");
        if (change) {
                fputs(" \u00b7 made by <i>", f);
                ht(f, change);
                fputs("</i>", f);
        }
        const char *mkind = jstr(m, "kind");
        fputs("</dd>\n<dt>Kind</dt><dd>", f);
        ht_or_dash(f, mkind);
        if (mkind && strcmp(mkind, "vae") == 0)
                fputs(" <span class=\"muted\">(a learned generator)</span>", f);
        else if (mkind && strcmp(mkind, "physical") == 0)
                fputs(" <span class=\"muted\">(named physical effects)</span>", f);
        fputs("</dd>\n<dt>Camera</dt><dd>", f);
        ht_or_dash(f, jstr(m, "camera"));
        fputs("</dd>\n<dt>Effects</dt><dd>", f);
        put_effects(f, jarr(m, "effects"), true);
        int fitted = jbool(m, "fitted");
        fputs("</dd>\n<dt>Fitted</dt><dd>", f);
        fputs(fitted == 1 ? "yes" : fitted == 0 ? "<span class=\"warn\">no</span> (parameters are the defaults)" : DASH, f);
        fputs("</dd>\n</dl>\n", f);

        /* All held-out scores, overall and per scene. */
        const cJSON *per_scene = jarr(rp->comparison, "per_scene");
        if (scores) {
                fputs("<h3>Held-out scores</h3>\n<div class=\"scroll\"><table>\n", f);
                scores_header(f, "scenes");
                scores_row(f, from_cmp ? "all held-out" : "stored with the model", NAN, scores);
                const cJSON *it;
                cJSON_ArrayForEach(it, per_scene)
                        scores_row(f, NULL, jnum(it, "scene"), jobj(it, "scores"));
                fputs("</table></div>\n<p class=\"muted\">Score and its parts in " SCORE_UNIT ": score = dropout "
                      "part + noise part; the static offset is shown for information (a median proxy ground truth "
                      "absorbs static errors). CRPS in depth space with a dropout as the value 0; NLL and log-loss "
                      "in nats; z = (measured − predicted mean) / predicted σ should have mean 0 and std 1.</p>\n",
                      f);
        }
        fputs("</section>\n", f);
}

/* ---- history ---- */

#define HIST_W 1000
#define HIST_H 340

static void write_history_chart(FILE *f, const cJSON *const *v, int n, double current) {
        const double x0 = 72, x1 = HIST_W - 24, y0 = 28, y1 = HIST_H - 84;
        double lo = INFINITY, hi = -INFINITY;
        int n_scored = 0;
        for (int i = 0; i < n; i++) {
                double s = jnum(jobj(v[i], "scores"), "score");
                if (isfinite(s)) {
                        lo = fmin(lo, s);
                        hi = fmax(hi, s);
                        n_scored++;
                }
        }
        hf(f, "<svg id=\"history-chart\" viewBox=\"0 0 %d %d\" width=\"%d\" height=\"%d\" role=\"img\" "
              "aria-label=\"held-out score per model version\">\n",
           HIST_W, HIST_H, HIST_W, HIST_H);
        axis ya = { 0, 1, y1, y0 };
        if (n_scored) {
                bool nonneg = lo >= 0;
                double pad = (hi - lo) * 0.15;
                if (!(pad > 0))
                        pad = fabs(hi) * 0.1 + 1e-4;
                lo -= pad;
                hi += pad;
                if (nonneg && lo < 0)
                        lo = 0;
                double step = nice_range(&lo, &hi, 5);
                ya.d0 = lo;
                ya.d1 = hi;
                svg_yticks(f, &ya, lo, hi, step, x0, x1);
        } else
                hf(f, "<text x=\"%.1f\" y=\"%.1f\" text-anchor=\"middle\" class=\"small\">No version has a "
                      "held-out score: " NOT_YET ".</text>\n",
                   (x0 + x1) / 2, (y0 + y1) / 2);
        hf(f, "<path class=\"axis\" d=\"M%.1f %.1fV%.1fH%.1f\"/>\n", x0, y0, y1, x1);
        hf(f, "<text x=\"18\" y=\"%.1f\" transform=\"rotate(-90 18 %.1f)\" text-anchor=\"middle\">"
              "score, " SCORE_UNIT "</text>\n",
           (y0 + y1) / 2, (y0 + y1) / 2);
        hf(f, "<text x=\"%.1f\" y=\"%d\" text-anchor=\"middle\">model version, and the change that made it</text>\n",
           (x0 + x1) / 2, HIST_H - 8);

        /* Versions evenly spaced; labels thinned out when they would collide. */
        double inner0 = x0 + 36, inner1 = x1 - 36;
        double spacing = n > 1 ? (inner1 - inner0) / (n - 1) : inner1 - inner0;
        int every = spacing >= 36 ? 1 : (int)ceil(36 / spacing);
        size_t max_chars = spacing >= 140 ? 22 : (size_t)(spacing / 6.5);
        for (int i = 0; i < n; i++) {
                double x = n > 1 ? inner0 + i * spacing : (inner0 + inner1) / 2;
                double version = jnum(v[i], "version");
                bool cur = isfinite(version) && version == current;
                hf(f, "<line class=\"axis\" x1=\"%.1f\" y1=\"%.1f\" x2=\"%.1f\" y2=\"%.1f\"/>\n", x, y1, x, y1 + 4);
                if (cur)
                        hf(f, "<line x1=\"%.1f\" y1=\"%.1f\" x2=\"%.1f\" y2=\"%.1f\" stroke=\"#c9a227\" "
                              "stroke-dasharray=\"4 3\"/>\n",
                           x, y0, x, y1);
                if (i % every && !cur && i != n - 1)
                        continue;
                hf(f, "<text x=\"%.1f\" y=\"%.1f\" text-anchor=\"middle\"%s>v%s</text>\n", x, y1 + 18,
                   cur ? " font-weight=\"700\"" : "", num_int(version).s);
                const char *change = jstr(v[i], "change");
                if (change && every == 1 && max_chars >= 3) {
                        hf(f, "<text class=\"small\" x=\"%.1f\" y=\"%.1f\" text-anchor=\"middle\"><title>", x, y1 + 34);
                        ht(f, change);
                        fputs("</title>", f);
                        put_esc_max(f, change, max_chars);
                        fputs("</text>\n", f);
                }
                if (jbool(v[i], "fitted") == 0 && every == 1)
                        hf(f, "<text class=\"small\" x=\"%.1f\" y=\"%.1f\" text-anchor=\"middle\">not fitted</text>\n",
                           x, y1 + 48);
        }

        /* The line through the scored versions, then its points on top. */
        if (n_scored) {
                hf(f, "<polyline fill=\"none\" stroke=\"%s\" stroke-width=\"2.5\" stroke-linejoin=\"round\" points=\"",
                   HISTORY_COLOR);
                for (int i = 0; i < n; i++) {
                        double s = jnum(jobj(v[i], "scores"), "score");
                        if (isfinite(s))
                                hf(f, "%.1f,%.1f ", n > 1 ? inner0 + i * spacing : (inner0 + inner1) / 2,
                                   axmap(&ya, s));
                }
                fputs("\"/>\n", f);
                for (int i = 0; i < n; i++) {
                        const cJSON *sc = jobj(v[i], "scores");
                        double s = jnum(sc, "score");
                        if (!isfinite(s))
                                continue;
                        double x = n > 1 ? inner0 + i * spacing : (inner0 + inner1) / 2, y = axmap(&ya, s);
                        hf(f, "<circle cx=\"%.1f\" cy=\"%.1f\" r=\"5\" fill=\"%s\" stroke=\"#fff\" stroke-width=\"1.5\">"
                              "<title>v%s", x, y, HISTORY_COLOR, num_int(jnum(v[i], "version")).s);
                        const char *change = jstr(v[i], "change");
                        if (change) {
                                fputs(" (", f);
                                ht(f, change);
                                fputs(")", f);
                        }
                        hf(f, ": %s " SCORE_UNIT " (dropout %s, noise %s)</title></circle>\n", num(s, 4).s,
                           num_part(sc, "score_dropout").s, num_part(sc, "score_noise").s);
                        if (n_scored <= 16)
                                hf(f, "<text class=\"small\" x=\"%.1f\" y=\"%.1f\" text-anchor=\"middle\">%s</text>\n",
                                   x, y - 10, num_short(s, 3).s);
                }
        }
        fputs("</svg>\n", f);
}

/* ---- rounds of the loop ---- */

static const cJSON *find_version(const cJSON *const *v, int n, double version) {
        for (int i = 0; isfinite(version) && i < n; i++)
                if (jnum(v[i], "version") == version)
                        return v[i];
        return NULL;
}

/* The nearest fitted version at or above x in its parent chain (add-effect may start from an
 * unfitted version). */
static const cJSON *fitted_ancestor(const cJSON *const *v, int n, const cJSON *x) {
        for (int steps = 0; x && steps <= n; steps++) {
                if (jbool(x, "fitted") == 1)
                        return x;
                x = find_version(v, n, jnum(x, "parent"));
        }
        return NULL;
}

/* The rounds of the noise-model loop, reconstructed from the history (so they show whether
 * rsdctl model improve ran them or a user did by hand): each version made by "add-effect X"
 * and the first fitted version made from it; the score before is that of the fitted version
 * the effect was added to, after that of the fit. A later "remove-effect X" of that fit marks
 * the round as undone. */
static void write_rounds(FILE *f, const cJSON *const *v, int n) {
        int rounds = 0;
        fputs("<div id=\"rounds\">\n<h3>Rounds of the loop</h3>\n", f);
        for (int i = 0; i < n; i++) {
                const char *change = jstr(v[i], "change");
                if (!change || strncmp(change, "add-effect ", 11) != 0)
                        continue;
                if (rounds++ == 0)
                        fputs("<div class=\"scroll\"><table>\n<tr><th>round</th><th class=\"l\">effect added</th>"
                              "<th>versions</th><th title=\"" SCORE_UNIT "\">score before</th><th>score after</th>"
                              "<th>change</th><th>dropout part</th><th>noise part</th>"
                              "<th title=\"not part of the score\">static</th><th class=\"l\">note</th></tr>\n", f);
                const char *effect = change + 11;
                const cJSON *before = fitted_ancestor(v, n, find_version(v, n, jnum(v[i], "parent"))), *after = NULL;
                for (int k = i + 1; k < n && !after; k++)
                        if (jnum(v[k], "parent") == jnum(v[i], "version") && jbool(v[k], "fitted") == 1)
                                after = v[k];
                const cJSON *sb = jobj(before, "scores"), *sa = jobj(after, "scores");
                double b = jnum(sb, "score"), a = jnum(sa, "score");
                bool undone = false;
                for (int k = 0; after && k < n; k++) {
                        const char *ck = jstr(v[k], "change");
                        if (ck && strncmp(ck, "remove-effect ", 14) == 0 && strcmp(ck + 14, effect) == 0 &&
                            jnum(v[k], "parent") == jnum(after, "version"))
                                undone = true;
                }
                bool worse = isfinite(a) && isfinite(b) && !(a < b);
                hf(f, "<tr%s><td>%d</td><td class=\"l\"><b>", worse ? " class=\"hot\"" : "", rounds);
                ht(f, effect);
                hf(f, "</b></td><td>v%s \u2192 v%s</td><td>%s</td><td><b>%s</b></td><td>", num_int(jnum(before, "version")).s,
                   after ? num_int(jnum(after, "version")).s : num_int(jnum(v[i], "version")).s, num_score(sb).s,
                   after ? num_score(sa).s : "not fitted yet");
                if (isfinite(a) && isfinite(b)) {
                        fputs(num_signed(a - b, 3).s, f);
                        if (b > 0)
                                hf(f, " (%s%%)", num_signed(100 * (a - b) / b, 3).s);
                } else
                        fputs(DASH, f);
                hf(f, "</td><td>%s</td><td>%s</td><td class=\"muted\">%s</td><td class=\"l\">",
                   num_part(sa, "score_dropout").s, num_part(sa, "score_noise").s, num_part(sa, "score_static").s);
                const char *sep = "";
                const cJSON *vb = jarr(before, "val_scenes"), *va = jarr(after, "val_scenes");
                if (vb && va && !cJSON_Compare(vb, va, true)) {
                        fputs("<span class=\"warn\">other held-out scenes: not comparable</span>", f);
                        sep = "; ";
                }
                if (worse) {
                        hf(f, "%sdid not lower the score", sep);
                        sep = "; ";
                }
                if (undone)
                        hf(f, "%sremoved again", sep);
                else if (!*sep)
                        fputs(DASH, f);
                fputs("</td></tr>\n", f);
        }
        if (rounds)
                fputs("</table></div>\n<p class=\"muted\">Each round: an effect added (model add-effect, by the "
                      "diagnosis's verdict or by hand) and the version fitted; the score before is that of the "
                      "fitted version it was added to, both on the held-out scenes of the fit. Change: score after "
                      "\u2212 score before, " SCORE_UNIT ".</p>\n", f);
        else
                note(f, "No effect has been added to this model yet (model diagnose names the missing one; model "
                        "add-effect and model fit, or model improve, add it).");
        fputs("</div>\n", f);
}

static int write_history(const report *rp) {
        FILE *f = rp->f;
        fputs("<section id=\"history\">\n<h2>History</h2>\n", f);
        const cJSON *versions = jarr(rp->history, "versions");
        int n = jsize(versions);
        const cJSON **v = NULL;
        if (n > 0) {
                v = calloc((size_t)n, sizeof *v);
                if (!v)
                        return -ENOMEM;
                int i = 0;
                const cJSON *it;
                cJSON_ArrayForEach(it, versions)
                        v[i++] = it;
                fputs("<p class=\"muted\">Held-out score of each fitted version (excess NLL, " SCORE_UNIT ", "
                      "lower is better). The dashed line marks the version this report is about.</p>\n", f);
        } else if (rp->model) {
                /* No history: the model alone still makes a (one-point) chart. */
                v = calloc(1, sizeof *v);
                if (!v)
                        return -ENOMEM;
                v[0] = rp->model;
                n = 1;
                note(f, "The version history was " NOT_YET "; only this version is shown.");
        } else
                note(f, "The version history was " NOT_YET ".");
        write_history_chart(f, v, n, jnum(rp->model, "version"));

        if (n > 0) {
                fputs("<div class=\"scroll\"><table>\n<tr><th>version</th><th class=\"l\">change</th>"
                      "<th class=\"l\">effects</th><th>fitted</th><th title=\"" SCORE_UNIT "\">score</th>"
                      "<th>dropout part</th><th>noise part</th><th title=\"not part of the score\">static</th>"
                      "<th>CRPS</th><th>ECE</th><th class=\"l\">created</th></tr>\n", f);
                double current = jnum(rp->model, "version");
                for (int i = n - 1; i >= 0; i--) {
                        const cJSON *s = jobj(v[i], "scores");
                        double version = jnum(v[i], "version");
                        int fitted = jbool(v[i], "fitted");
                        hf(f, "<tr%s><td>v%s</td><td class=\"l\">", isfinite(version) && version == current ? " class=\"cur\"" : "",
                           num_int(version).s);
                        ht_or_dash(f, jstr(v[i], "change"));
                        fputs("</td><td class=\"l\">", f);
                        put_effects(f, jarr(v[i], "effects"), false);
                        hf(f, "</td><td>%s</td><td><b>%s</b></td><td>%s</td><td>%s</td><td class=\"muted\">%s</td>"
                              "<td>%s</td><td>%s</td><td class=\"l\" style=\"white-space:nowrap\">",
                           fitted == 1 ? "yes" : fitted == 0 ? "no" : DASH, num_score(s).s,
                           num_part(s, "score_dropout").s, num_part(s, "score_noise").s,
                           num_part(s, "score_static").s, num_crps(s).s, num(jnum(s, "ece"), 3).s);
                        put_time(f, jstr(v[i], "created_at") ? jstr(v[i], "created_at") : jstr(v[i], "created"));
                        fputs("</td></tr>\n", f);
                }
                fputs("</table></div>\n", f);
        }
        if (jsize(versions) > 0)
                write_rounds(f, v, n);
        free(v);
        fputs("</section>\n", f);
        return 0;
}

/* ---- diagnosis ---- */

static int cmp_gain(const void *a, const void *b) {
        const cJSON *x = *(const cJSON *const *)a, *y = *(const cJSON *const *)b;
        double gx = jnum(x, "gain"), gy = jnum(y, "gain");
        if (isfinite(gx) != isfinite(gy))
                return isfinite(gx) ? -1 : 1;
        if (isfinite(gx) && gx != gy)
                return gx > gy ? -1 : 1;
        double rx = jnum(x, "rank"), ry = jnum(y, "rank");
        if (isfinite(rx) && isfinite(ry) && rx != ry)
                return rx < ry ? -1 : 1;
        return 0;
}

/* The interval drawn for a gain: [gain_lo, the symmetric upper end], or ±1.96 se. */
static void gain_interval(const cJSON *c, double *lo, double *hi) {
        double g = jnum(c, "gain"), glo = jnum(c, "gain_lo"), se = jnum(c, "gain_se");
        if (isfinite(glo) && isfinite(g)) {
                *lo = glo;
                *hi = g + (g - glo);
        } else if (isfinite(se) && isfinite(g)) {
                *lo = g - 1.96 * se;
                *hi = g + 1.96 * se;
        } else
                *lo = *hi = g;
}

/* A line panel over n bins (x = bin index; edges[0..n] the bin boundaries for the tick
 * labels, NaN at an open end). values[s·n + i]; NaN leaves a gap. */
typedef struct series {
        const char *name, *color, *dash;
} series;

#define LABEL_LEN 48

static void svg_panel(FILE *f, double px, double py, double pw, double ph, const char *title, double yscale,
                      const double *edges, int n, const series *s, int ns, const double *values) {
        double lo = 0, hi = -INFINITY;
        for (int k = 0; k < ns * n; k++)
                if (isfinite(values[k] * yscale)) {
                        lo = fmin(lo, values[k] * yscale);
                        hi = fmax(hi, values[k] * yscale);
                }
        if (!isfinite(hi) || !(hi > lo))
                hi = lo + 1;
        hi += (hi - lo) * 0.08;
        double step = nice_range(&lo, &hi, 4);
        axis ya = { lo, hi, py + ph, py };
        hf(f, "<text class=\"title\" x=\"%.1f\" y=\"%.1f\">", px, py - 10);
        ht(f, title);
        fputs("</text>\n", f);
        svg_yticks(f, &ya, lo, hi, step, px, px + pw);
        hf(f, "<path class=\"axis\" d=\"M%.1f %.1fV%.1fH%.1f\"/>\n", px, py, py + ph, px + pw);
        double bw = pw / (n > 0 ? n : 1);
        int every = bw >= 40 ? 1 : (int)ceil(40 / bw);
        for (int i = 0; i <= n; i += every)
                if (isfinite(edges[i]))
                        hf(f, "<line class=\"axis\" x1=\"%.1f\" y1=\"%.1f\" x2=\"%.1f\" y2=\"%.1f\"/>"
                              "<text class=\"tick\" x=\"%.1f\" y=\"%.1f\" text-anchor=\"middle\">%s</text>\n",
                           px + i * bw, py + ph, px + i * bw, py + ph + 4, px + i * bw, py + ph + 16,
                           num_short(edges[i], 3).s);
        for (int k = 0; k < ns; k++) {
                const double *vv = values + (size_t)k * n;
                fputs("<path fill=\"none\" stroke-width=\"2\" d=\"", f);
                bool pen = false;
                for (int i = 0; i < n; i++) {
                        if (!isfinite(vv[i] * yscale)) {
                                pen = false;
                                continue;
                        }
                        hf(f, "%c%.1f %.1f", pen ? 'L' : 'M', px + (i + 0.5) * bw, axmap(&ya, vv[i] * yscale));
                        pen = true;
                }
                hf(f, "\" stroke=\"%s\"%s%s%s/>\n", s[k].color, s[k].dash ? " stroke-dasharray=\"" : "",
                   s[k].dash ? s[k].dash : "", s[k].dash ? "\"" : "");
                if (k == 0) /* the observations as points too: the lines are estimates */
                        for (int i = 0; i < n; i++)
                                if (isfinite(vv[i] * yscale))
                                        hf(f, "<circle cx=\"%.1f\" cy=\"%.1f\" r=\"3\" fill=\"%s\"/>", px + (i + 0.5) * bw,
                                           axmap(&ya, vv[i] * yscale), s[k].color);
        }
        fputs("\n", f);
}

/* "0.5–1", "< 0.5", "≥ 4", "= 2" for a bin. */
static void bin_label(const cJSON *bin, bool categorical, char *buf, size_t size) {
        double lo = jnum(bin, "lo"), hi = jnum(bin, "hi");
        if ((categorical && isfinite(lo)) || (isfinite(lo) && lo == hi))
                snprintf(buf, size, "%.40s", lo == floor(lo) ? num_int(lo).s : num_short(lo, 3).s);
        else if (isfinite(lo) && isfinite(hi))
                snprintf(buf, size, "%.20s \u2013 %.20s", num_short(lo, 3).s, num_short(hi, 3).s);
        else if (isfinite(hi))
                snprintf(buf, size, "< %.40s", num_short(hi, 3).s);
        else if (isfinite(lo))
                snprintf(buf, size, "\u2265 %.40s", num_short(lo, 3).s);
        else
                snprintf(buf, size, "%s", DASH);
}

/* Partial dependence along the candidate's evidence feature: observed vs the base model vs
 * the model with the candidate, for dropout and for σ. */
static int write_pd_plot(FILE *f, const cJSON *cand) {
        const cJSON *ev = jobj(cand, "evidence");
        const cJSON *bins = jarr(ev, "bins");
        int n = jsize(bins);
        if (n <= 0) {
                note(f, "No evidence bins for this candidate.");
                return 0;
        }
        double *val = calloc((size_t)n * 6, sizeof *val), *edges = calloc((size_t)n + 1, sizeof *edges);
        if (!val || !edges) {
                free(val);
                free(edges);
                return -ENOMEM;
        }
        static const char *const keys[6] = { "obs_dropout", "pred_base", "pred_candidate",
                                             "obs_sigma_m", "sigma_base", "sigma_candidate" };
        int i = 0;
        const cJSON *b;
        cJSON_ArrayForEach(b, bins) {
                bool empty = jnum(b, "frames") == 0;
                for (int k = 0; k < 6; k++)
                        val[(size_t)k * n + i] = empty ? NAN : jnum(b, keys[k]);
                /* a boundary from either neighbour: the first bin may be open below */
                edges[i] = isfinite(jnum(b, "lo")) ? jnum(b, "lo") : i > 0 ? edges[i] : NAN;
                edges[i + 1] = jnum(b, "hi");
                i++;
        }
        const char *feature = jstr(ev, "feature"), *unit = jstr(ev, "unit");
        static const series s[3] = { { "observed", OBS_COLOR, NULL },
                                     { "base model", BASE_COLOR, "6 4" },
                                     { "with the candidate", CAND_COLOR, NULL } };
        hf(f, "<svg class=\"pd\" viewBox=\"0 0 1000 270\" width=\"1000\" height=\"270\" role=\"img\" "
              "aria-label=\"partial dependence\">\n");
        svg_panel(f, 70, 40, 400, 170, "dropout rate, %", 100, edges, n, s, 3, val);
        svg_panel(f, 580, 40, 400, 170, "depth noise \u03c3, mm", 1000, edges, n, s, 3, val + (size_t)3 * n);
        hf(f, "<text x=\"500\" y=\"248\" text-anchor=\"middle\">");
        ht_or_dash(f, feature);
        if (unit && *unit && strcmp(unit, "1") != 0) {
                fputs(" (", f);
                ht(f, unit);
                fputs(")", f);
        }
        fputs("</text>\n", f);
        /* legend */
        for (int k = 0; k < 3; k++) {
                double lx = 300 + k * 150;
                hf(f, "<line x1=\"%.0f\" y1=\"264\" x2=\"%.0f\" y2=\"264\" stroke=\"%s\" stroke-width=\"2\"%s%s%s/>"
                      "<text class=\"small\" x=\"%.0f\" y=\"268\">%s</text>\n",
                   lx, lx + 24, s[k].color, s[k].dash ? " stroke-dasharray=\"" : "", s[k].dash ? s[k].dash : "",
                   s[k].dash ? "\"" : "", lx + 30, s[k].name);
        }
        fputs("</svg>\n", f);
        free(val);
        free(edges);
        return 0;
}

/* The bar of a gain and its interval, on a scale shared by the table's rows. */
static void gain_bar(FILE *f, const cJSON *c, double lo, double hi) {
        const double W = 200, H = 18;
        axis xa = { lo, hi, 4, W - 4 };
        double g = jnum(c, "gain"), ilo, ihi;
        gain_interval(c, &ilo, &ihi);
        hf(f, "<svg class=\"inline\" viewBox=\"0 0 %.0f %.0f\" width=\"%.0f\" height=\"%.0f\">", W, H, W, H);
        double x0 = axmap(&xa, 0);
        if (isfinite(g)) {
                double xg = axmap(&xa, g);
                hf(f, "<rect x=\"%.1f\" y=\"4\" width=\"%.1f\" height=\"10\" fill=\"%s\"/>", fmin(x0, xg), fabs(xg - x0),
                   jbool(c, "significant") == 1 ? "#2ca02c" : "#b8bfc6");
        }
        if (isfinite(ilo) && isfinite(ihi) && ihi > ilo) {
                double a = axmap(&xa, ilo), b = axmap(&xa, ihi);
                hf(f, "<path d=\"M%.1f 9H%.1fM%.1f 5V13M%.1f 5V13\" stroke=\"#333\" stroke-width=\"1.2\"/>", a, b, a, b);
        }
        hf(f, "<line x1=\"%.1f\" y1=\"1\" x2=\"%.1f\" y2=\"17\" stroke=\"#666\"/></svg>", x0, x0);
}

/* A bar sparkline of the bins' excess_share. */
static void share_sparkline(FILE *f, const cJSON *bins) {
        int n = jsize(bins);
        double max = 0;
        const cJSON *b;
        cJSON_ArrayForEach(b, bins) {
                double s = jnum(b, "excess_share");
                if (isfinite(s) && s > max)
                        max = s;
        }
        const double W = 220, H = 30;
        hf(f, "<svg class=\"inline\" viewBox=\"0 0 %.0f %.0f\" width=\"%.0f\" height=\"%.0f\">", W, H, W, H);
        if (n > 0 && max > 0) {
                double bw = W / n;
                int i = 0;
                cJSON_ArrayForEach(b, bins) {
                        double s = jnum(b, "excess_share");
                        if (isfinite(s) && s > 0) {
                                double h = s / max * (H - 2);
                                hf(f, "<rect x=\"%.1f\" y=\"%.1f\" width=\"%.1f\" height=\"%.1f\" fill=\"#7b61b0\"/>",
                                   i * bw + 0.5, H - h, bw > 2 ? bw - 1 : bw, h);
                        }
                        i++;
                }
        }
        hf(f, "<line x1=\"0\" y1=\"%.1f\" x2=\"%.0f\" y2=\"%.1f\" stroke=\"#999\"/></svg>", H - 0.5, W, H - 0.5);
}

static int cmp_concentration_desc(const void *a, const void *b);

static int write_unexplained(FILE *f, const cJSON *unexplained) {
        fputs("<h3>Unexplained structure</h3>\n", f);
        int n = jsize(unexplained);
        if (!unexplained) {
                note(f, "The search for unexplained structure was " NOT_YET ".");
                return 0;
        }
        if (n == 0) {
                fputs("<p>No feature concentrates the remaining loss: what is left looks like noise the "
                      "model already describes.</p>\n", f);
                return 0;
        }
        const cJSON **u = calloc((size_t)n, sizeof *u);
        if (!u)
                return -ENOMEM;
        int i = 0;
        const cJSON *it;
        cJSON_ArrayForEach(it, unexplained)
                u[i++] = it;
        qsort(u, (size_t)n, sizeof *u, cmp_concentration_desc);
        fputs("<p class=\"muted\">Loss in excess of the best model, by feature: where it piles up, no effect in "
              "the library explains it.</p>\n<table>\n<tr><th class=\"l\">feature</th><th>concentration</th>"
              "<th class=\"l\">excess share per bin</th><th class=\"l\">most in</th></tr>\n", f);
        for (i = 0; i < n; i++) {
                const cJSON *bins = jarr(u[i], "bins"), *top = NULL, *b;
                double best = -INFINITY;
                cJSON_ArrayForEach(b, bins) {
                        double s = jnum(b, "excess_share");
                        if (isfinite(s) && s > best) {
                                best = s;
                                top = b;
                        }
                }
                const char *unit = jstr(u[i], "unit");
                fputs("<tr><td class=\"l\">", f);
                ht_or_dash(f, jstr(u[i], "feature"));
                if (unit && *unit && strcmp(unit, "1") != 0) {
                        fputs(" <span class=\"muted\">(", f);
                        ht(f, unit);
                        fputs(")</span>", f);
                }
                hf(f, "</td><td>%s</td><td class=\"l\">", num(jnum(u[i], "concentration"), 3).s);
                share_sparkline(f, bins);
                fputs("</td><td class=\"l\">", f);
                if (top) {
                        char label[LABEL_LEN];
                        bin_label(top, false, label, sizeof label);
                        ht(f, label);
                        if (unit && *unit && strcmp(unit, "1") != 0) {
                                fputs(strcmp(unit, "deg") == 0 ? "" : " ", f);
                                ht(f, strcmp(unit, "deg") == 0 ? "\u00b0" : unit);
                        }
                        hf(f, " (%s of the excess)", num_pct(best).s);
                } else
                        fputs(DASH, f);
                fputs("</td></tr>\n", f);
        }
        fputs("</table>\n", f);
        free(u);
        return 0;
}

static int write_diagnosis(const report *rp) {
        FILE *f = rp->f;
        const cJSON *d = rp->diagnosis;
        int r = 0;
        fputs("<section id=\"diagnosis\">\n<h2>Diagnosis</h2>\n", f);
        if (!d) {
                note(f, "The diagnosis (which missing effect would explain the remaining error) was " NOT_YET ".");
                fputs("</section>\n", f);
                return 0;
        }
        double dv = jnum(d, "version"), mv = jnum(rp->model, "version");
        if (isfinite(dv) && isfinite(mv) && dv != mv)
                hf(f, "<p class=\"warn\">This diagnosis is of version %s; the report is about version %s.</p>\n",
                   num_int(dv).s, num_int(mv).s);

        const cJSON *cands = jarr(d, "candidates");
        int n = jsize(cands);
        const cJSON **c = n > 0 ? calloc((size_t)n, sizeof *c) : NULL;
        if (n > 0 && !c)
                return -ENOMEM;
        int i = 0;
        const cJSON *it;
        cJSON_ArrayForEach(it, cands)
                c[i++] = it;
        if (n > 0)
                qsort(c, (size_t)n, sizeof *c, cmp_gain);

        const char *verdict = jstr(d, "verdict"), *metric = jstr(d, "metric");
        const cJSON *vc = NULL;
        for (i = 0; verdict && i < n; i++)
                if (jstr(c[i], "effect") && strcmp(jstr(c[i], "effect"), verdict) == 0)
                        vc = c[i];
        if (verdict) {
                fputs("<p class=\"verdict\">Verdict: the model is missing <b>", f);
                ht(f, verdict);
                fputs("</b>.", f);
                const char *cause = jstr(vc, "cause");
                if (cause) {
                        fputc(' ', f);
                        ht(f, cause);
                }
                double g = jnum(vc, "gain");
                if (isfinite(g)) {
                        hf(f, " Adding it improves the held-out score by %s", num(g, 3).s);
                        if (isfinite(jnum(vc, "gain_se")))
                                hf(f, " \u00b1 %s", num(jnum(vc, "gain_se"), 2).s);
                        if (metric) {
                                fputs(" (", f);
                                ht(f, metric);
                                fputs(")", f);
                        }
                        fputs(".", f);
                }
                fputs("</p>\n", f);
        } else
                fputs("<p class=\"verdict none\">Verdict: no candidate effect improves the model significantly."
                      "</p>\n", f);
        fputs("<p class=\"muted\">", f);
        if (metric) {
                fputs("Metric: ", f);
                ht(f, metric);
                hf(f, "; the model as it is scores %s. ",
                   num(isfinite(jnum(d, "base_excess")) ? jnum(d, "base_excess") : jnum(d, "base_nll"), 4).s);
        }
        const char *sig = jstr(d, "significance");
        if (sig)
                ht(f, sig);
        fputs("</p>\n", f);

        fputs("<h3>Candidate effects</h3>\n", f);
        if (n == 0)
                note(f, cands ? "No candidate effect was tried." : "The candidate effects were " NOT_YET ".");
        else {
                double lo = 0, hi = 0;
                for (i = 0; i < n; i++) {
                        double a, b;
                        gain_interval(c[i], &a, &b);
                        if (isfinite(a))
                                lo = fmin(lo, a);
                        if (isfinite(b))
                                hi = fmax(hi, b);
                }
                if (!(hi > lo))
                        hi = lo + 1;
                fputs("<table>\n<tr><th>rank</th><th class=\"l\">effect</th><th class=\"l\">cause</th>"
                      "<th>gain</th><th>lower bound</th><th class=\"l\">gain and its interval</th>"
                      "<th>significant</th><th class=\"l\">fitted parameters</th></tr>\n", f);
                for (i = 0; i < n; i++) {
                        double rank = jnum(c[i], "rank");
                        int sgn = jbool(c[i], "significant");
                        hf(f, "<tr><td>%s</td><td class=\"l\"><b>", isfinite(rank) ? num_int(rank).s : num_int(i + 1).s);
                        ht_or_dash(f, jstr(c[i], "effect"));
                        fputs("</b></td><td class=\"doc\">", f);
                        ht_or_dash(f, jstr(c[i], "cause"));
                        hf(f, "</td><td>%s", num_signed(jnum(c[i], "gain"), 3).s);
                        if (isfinite(jnum(c[i], "gain_se")))
                                hf(f, " <span class=\"muted\">\u00b1 %s</span>", num(jnum(c[i], "gain_se"), 2).s);
                        hf(f, "</td><td>%s</td><td class=\"l\">", num_signed(jnum(c[i], "gain_lo"), 3).s);
                        gain_bar(f, c[i], lo, hi);
                        fputs("</td><td class=\"l\">", f);
                        fputs(sgn == 1 ? "<b>yes</b>" : sgn == 0 ? "no" : DASH, f);
                        if (sgn == 0 && jstr(c[i], "reason")) {
                                fputs("<br><span class=\"muted\">", f);
                                ht(f, jstr(c[i], "reason"));
                                fputs("</span>", f);
                        }
                        fputs("</td><td class=\"doc\">", f);
                        const cJSON *p;
                        int np = 0;
                        cJSON_ArrayForEach(p, jarr(c[i], "params")) {
                                fputs(np++ ? "<br>" : "", f);
                                ht_or_dash(f, jstr(p, "name"));
                                hf(f, " = %s", num(jnum(p, "value"), 3).s);
                                if (isfinite(jnum(p, "ci_lo")) || isfinite(jnum(p, "ci_hi")))
                                        hf(f, " [%s, %s]", num(jnum(p, "ci_lo"), 3).s, num(jnum(p, "ci_hi"), 3).s);
                        }
                        if (!np)
                                fputs(DASH, f);
                        fputs("</td></tr>\n", f);
                }
                hf(f, "</table>\n<p class=\"muted\">Gain: decrease of the held-out metric when the effect is added "
                      "and fitted (higher is better). Bars on one scale from %s to %s; the whisker runs from the "
                      "lower bound to the same distance above the gain; green bars are significant.</p>\n",
                   num(lo, 3).s, num(hi, 3).s);

                int shown = 0;
                for (i = 0; i < n && shown < 3; i++) {
                        if (jsize(jarr(jobj(c[i], "evidence"), "bins")) <= 0)
                                continue;
                        fputs("<h3>Evidence for ", f);
                        ht_or_dash(f, jstr(c[i], "effect"));
                        fputs("</h3>\n", f);
                        r = write_pd_plot(f, c[i]);
                        if (r < 0)
                                break;
                        shown++;
                }
        }
        free(c);
        if (r < 0)
                return r;
        r = write_unexplained(f, jarr(d, "unexplained"));
        fputs("</section>\n", f);
        return r;
}

/* ---- parameters ---- */

static void write_params(const report *rp) {
        FILE *f = rp->f;
        const cJSON *m = rp->model, *fit = jobj(m, "fit");
        fputs("<section id=\"params\">\n<h2>Parameters</h2>\n", f);
        if (!m) {
                note(f, "No model: the parameters were " NOT_YET ".");
                fputs("</section>\n", f);
                return;
        }
        if (jbool(m, "fitted") == 0)
                note(f, "This version is not fitted yet: the values are the effects' defaults.");
        if (fit) {
                int conv = jbool(fit, "converged");
                double a = jnum(fit, "nll_start"), b = jnum(fit, "nll_best");
                fputs("<dl class=\"kv\">\n<dt>Training scenes</dt><dd>", f);
                put_int_list(f, jarr(fit, "train_scenes"));
                fputs("</dd>\n<dt>Validation scenes</dt><dd>", f);
                put_int_list(f, jarr(fit, "val_scenes"));
                hf(f, "</dd>\n<dt>NLL</dt><dd>%s \u2192 %s", num(a, 4).s, num(b, 4).s);
                if (isfinite(a) && isfinite(b))
                        hf(f, " <span class=\"muted\">(%s)</span>", num_signed(b - a, 3).s);
                hf(f, "</dd>\n<dt>Data</dt><dd>%s pixels, %s pixel-frames</dd>\n<dt>Converged</dt><dd>%s",
                   num_count(jnum(fit, "pixels")).s, num_count(jnum(fit, "pixel_frames")).s,
                   conv == 1 ? "yes" : conv == 0 ? "<span class=\"warn\">no</span>" : DASH);
                if (isfinite(jnum(fit, "seconds")))
                        hf(f, " <span class=\"muted\">in %s s</span>", num(jnum(fit, "seconds"), 3).s);
                fputs("</dd>\n</dl>\n", f);
        } else if (jbool(m, "fitted") == 1)
                note(f, "The fit's summary is not available.");

        const cJSON *params = jarr(m, "params");
        if (jsize(params) == 0) {
                note(f, params ? "The model has no parameters." : "The parameters were " NOT_YET ".");
                fputs("</section>\n", f);
                return;
        }
        fputs("<table>\n<tr><th class=\"l\">parameter</th><th>value</th><th>95% interval</th><th>s.e.</th>"
              "<th>default</th><th>range</th><th class=\"l\">status</th><th class=\"l\">meaning</th></tr>\n", f);
        const cJSON *p;
        int n_bound = 0;
        cJSON_ArrayForEach(p, params) {
                const char *unit = jstr(p, "unit");
                int at_bound = jbool(p, "at_bound"), fixed = jbool(p, "fixed");
                n_bound += at_bound == 1;
                fputs("<tr><td class=\"l\"><code>", f);
                ht_or_dash(f, jstr(p, "name"));
                fputs("</code></td><td><b>", f);
                ht(f, num_unit(jnum(p, "value"), unit).s);
                fputs("</b></td><td>", f);
                if (isfinite(jnum(p, "ci_lo")) || isfinite(jnum(p, "ci_hi"))) {
                        fputs("[", f);
                        ht(f, num_unit(jnum(p, "ci_lo"), unit).s);
                        fputs(", ", f);
                        ht(f, num_unit(jnum(p, "ci_hi"), unit).s);
                        fputs("]", f);
                } else
                        fputs(DASH, f);
                fputs("</td><td>", f);
                ht(f, num_unit(jnum(p, "se"), unit).s);
                fputs("</td><td>", f);
                ht(f, num_unit(jnum(p, "default"), unit).s);
                fputs("</td><td>", f);
                ht(f, num_unit(jnum(p, "lo"), unit).s);
                fputs(" \u2026 ", f);
                ht(f, num_unit(jnum(p, "hi"), unit).s);
                fputs("</td><td class=\"l\">", f);
                if (fixed == 1)
                        fputs("fixed", f);
                else if (at_bound == 1)
                        fputs("<span class=\"warn\">at a bound</span>", f);
                else if (jbool(m, "fitted") == 1)
                        fputs("fitted", f);
                else
                        fputs("default", f);
                fputs("</td><td class=\"doc\">", f);
                ht_or_dash(f, jstr(p, "doc"));
                fputs("</td></tr>\n", f);
        }
        fputs("</table>\n", f);
        if (n_bound)
                fputs("<p class=\"warn\">A parameter at a bound of its range: the fit wanted to go further, "
                      "so the range or the effect may be wrong.</p>\n", f);
        fputs("<p class=\"muted\">Lengths in metres are shown in mm. Intervals are 95% confidence intervals of "
              "the fit.</p>\n</section>\n", f);
}

/* ---- calibration ---- */

static void write_reliability(FILE *f, const cJSON *calib) {
        const double W = 470, H = 420, x0 = 64, x1 = W - 20, y0 = 20, y1 = H - 96;
        double top = 0, total = 0;
        const cJSON *b;
        cJSON_ArrayForEach(b, calib) {
                double fr = jnum(b, "frames");
                if (!(fr > 0))
                        continue;
                total += fr;
                double cands[3] = { jnum(b, "hi"), jnum(b, "pred_mean"), jnum(b, "obs_rate") };
                for (int k = 0; k < 3; k++)
                        if (isfinite(cands[k]))
                                top = fmax(top, cands[k]);
        }
        /* Dropout probabilities sit near 0: zoom to the populated range. */
        double lo = 0, hi = top > 0 && top < 1 ? top : 1;
        double step = nice_range(&lo, &hi, 5);
        if (hi > 1)
                hi = 1;
        axis xa = { 0, hi, x0, x1 }, ya = { 0, hi, y1, y0 };
        hf(f, "<svg id=\"reliability\" viewBox=\"0 0 %.0f %.0f\" width=\"%.0f\" height=\"%.0f\" role=\"img\" "
              "aria-label=\"reliability diagram\">\n",
           W, H, W, H);
        svg_yticks(f, &ya, 0, hi, step, x0, x1);
        long nt = lround(hi / step);
        int d = tick_digits(step);
        for (long i = 0; i <= nt && i <= 40; i++) {
                double t = (double)i * step;
                hf(f, "<text class=\"tick\" x=\"%.1f\" y=\"%.1f\" text-anchor=\"middle\">%.*f</text>", axmap(&xa, t),
                   y1 + 16, d, t);
        }
        hf(f, "<path class=\"axis\" d=\"M%.1f %.1fV%.1fH%.1f\"/>\n", x0, y0, y1, x1);
        hf(f, "<line x1=\"%.1f\" y1=\"%.1f\" x2=\"%.1f\" y2=\"%.1f\" stroke=\"#999\" stroke-dasharray=\"5 4\"/>\n",
           x0, y1, x1, y0);
        /* The frames per bin, as a strip below the axis. */
        const double sy0 = y1 + 30, sy1 = y1 + 62;
        cJSON_ArrayForEach(b, calib) {
                double fr = jnum(b, "frames"), blo = jnum(b, "lo"), bhi = jnum(b, "hi");
                if (!(fr > 0) || !(total > 0) || !isfinite(blo) || !isfinite(bhi) || blo >= hi)
                        continue;
                double a = axmap(&xa, blo), c = axmap(&xa, fmin(bhi, hi)), h = fr / total * (sy1 - sy0);
                hf(f, "<rect x=\"%.1f\" y=\"%.1f\" width=\"%.1f\" height=\"%.1f\" fill=\"#c6cdd5\"/>", a + 0.5, sy1 - h,
                   c - a > 1 ? c - a - 1 : c - a, h);
        }
        hf(f, "<text class=\"small\" x=\"%.1f\" y=\"%.1f\">share of pixel-frames</text>\n", x0, sy1 + 12);
        fputs("<path fill=\"none\" stroke=\"" CAND_COLOR "\" stroke-width=\"2\" d=\"", f);
        bool pen = false;
        cJSON_ArrayForEach(b, calib) {
                double p = jnum(b, "pred_mean"), o = jnum(b, "obs_rate");
                if (!(jnum(b, "frames") > 0) || !isfinite(p) || !isfinite(o)) {
                        continue;
                }
                hf(f, "%c%.1f %.1f", pen ? 'L' : 'M', axmap(&xa, fmin(p, hi)), axmap(&ya, fmin(o, hi)));
                pen = true;
        }
        fputs("\"/>\n", f);
        cJSON_ArrayForEach(b, calib) {
                double p = jnum(b, "pred_mean"), o = jnum(b, "obs_rate"), fr = jnum(b, "frames");
                if (!(fr > 0) || !isfinite(p) || !isfinite(o))
                        continue;
                double rad = 2.5 + 6 * sqrt(total > 0 ? fr / total : 0);
                hf(f, "<circle cx=\"%.1f\" cy=\"%.1f\" r=\"%.1f\" fill=\"" CAND_COLOR "\" fill-opacity=\"0.8\">"
                      "<title>predicted %s, observed %s, %s pixel-frames</title></circle>\n",
                   axmap(&xa, fmin(p, hi)), axmap(&ya, fmin(o, hi)), rad, num_pct(p).s, num_pct(o).s, num_count(fr).s);
        }
        hf(f, "<text x=\"%.1f\" y=\"%.0f\" text-anchor=\"middle\">predicted dropout probability</text>\n",
           (x0 + x1) / 2, H - 6);
        hf(f, "<text x=\"16\" y=\"%.1f\" transform=\"rotate(-90 16 %.1f)\" text-anchor=\"middle\">observed dropout "
              "rate</text>\n",
           (y0 + y1) / 2, (y0 + y1) / 2);
        fputs("</svg>\n", f);
}

static void write_calibration(const report *rp) {
        FILE *f = rp->f;
        fputs("<section id=\"calibration\">\n<h2>Calibration</h2>\n", f);
        if (!rp->comparison) {
                note(f, "The held-out comparison (calibration, stratified tables, error maps) was " NOT_YET ".");
                fputs("</section>\n", f);
                return;
        }
        const cJSON *calib = jarr(rp->comparison, "calibration"), *s = jobj(rp->comparison, "scores");
        if (jsize(calib) == 0) {
                note(f, "The reliability table was " NOT_YET ".");
                fputs("</section>\n", f);
                return;
        }
        hf(f, "<p>Is a predicted dropout probability of p right p of the time? Points on the dashed diagonal are "
              "calibrated; point size is the bin's share of the pixel-frames. Expected calibration error %s, "
              "Brier score %s (of which reliability %s).</p>\n<div class=\"flex\">\n",
           num(jnum(s, "ece"), 3).s, num(jnum(s, "brier"), 3).s, num(jnum(s, "brier_reliability"), 3).s);
        write_reliability(f, calib);
        fputs("<div style=\"flex:1;min-width:300px\"><table>\n<tr><th>predicted p</th><th>mean predicted</th>"
              "<th>observed rate</th><th>pixel-frames</th></tr>\n", f);
        const cJSON *b;
        cJSON_ArrayForEach(b, calib) {
                char label[LABEL_LEN];
                bin_label(b, false, label, sizeof label);
                fputs("<tr><td>", f);
                ht(f, label);
                hf(f, "</td><td>%s</td><td>%s</td><td>%s</td></tr>\n", num_pct(jnum(b, "pred_mean")).s,
                   num_pct(jnum(b, "obs_rate")).s, num_count(jnum(b, "frames")).s);
        }
        fputs("</table></div>\n</div>\n</section>\n", f);
}

/* ---- stratified tables ---- */

/* Half the L1 distance between the bins' share of the loss and their share of the
 * pixel-frames: 0 when the loss is spread like the data, towards 1 when it sits in a few
 * bins. NaN without shares. */
static double table_concentration(const cJSON *t) {
        const cJSON *bins = jarr(t, "bins"), *b;
        double total = 0, d = 0;
        bool any = false;
        cJSON_ArrayForEach(b, bins) {
                double fr = jnum(b, "frames");
                if (fr > 0)
                        total += fr;
        }
        cJSON_ArrayForEach(b, bins) {
                double s = jnum(b, "share"), fr = jnum(b, "frames");
                if (!isfinite(s))
                        continue;
                d += fabs(s - (total > 0 && fr > 0 ? fr / total : 0));
                any = true;
        }
        return any ? d / 2 : NAN;
}

static double concentration_of(const cJSON *t) {
        double c = jnum(t, "concentration");
        return isfinite(c) ? c : table_concentration(t);
}

static int cmp_concentration_desc(const void *a, const void *b) {
        double x = concentration_of(*(const cJSON *const *)a), y = concentration_of(*(const cJSON *const *)b);
        if (isfinite(x) != isfinite(y))
                return isfinite(x) ? -1 : 1;
        return isfinite(x) && x != y ? (x > y ? -1 : 1) : 0;
}

static void write_table(FILE *f, const cJSON *t, bool open) {
        const cJSON *bins = jarr(t, "bins"), *b;
        const char *unit = jstr(t, "unit");
        bool categorical = jbool(t, "categorical") == 1;
        double total = 0;
        cJSON_ArrayForEach(b, bins) {
                double fr = jnum(b, "frames");
                if (fr > 0)
                        total += fr;
        }
        hf(f, "<details%s><summary>", open ? " open" : "");
        ht_or_dash(f, jstr(t, "feature"));
        if (unit && *unit && strcmp(unit, "1") != 0) {
                fputs(" (", f);
                ht(f, unit);
                fputs(")", f);
        }
        hf(f, " <span class=\"muted\">\u2014 loss concentration %s \u00b7 %d bins", num(concentration_of(t), 2).s,
           jsize(bins));
        double und = jnum(t, "undefined_share");
        if (und > 0)
                hf(f, " \u00b7 %s of the loss where undefined", num_pct(und).s);
        fputs("</span></summary>\n", f);
        if (jsize(bins) == 0) {
                note(f, "No bins.");
                fputs("</details>\n", f);
                return;
        }
        fputs("<div class=\"scroll\"><table>\n<tr><th>bin</th><th>pixel-frames</th><th>dropout obs. / pred.</th>"
              "<th>\u03c3 obs. / pred.</th><th>z mean</th><th>z std</th>"
              "<th title=\"mean ln(measured σ / predicted σ)\">ln \u03c3 ratio</th><th class=\"l\">share of loss</th>"
              "<th title=\"share of the dropout loss / of the depth-noise loss\">of dropout / noise loss</th></tr>\n",
              f);
        cJSON_ArrayForEach(b, bins) {
                char label[LABEL_LEN];
                double fr = jnum(b, "frames"), share = jnum(b, "share");
                double fshare = total > 0 && fr >= 0 ? fr / total : NAN;
                bool hot = isfinite(share) && isfinite(fshare) && share > 0.05 && share > 2 * fshare;
                bin_label(b, categorical, label, sizeof label);
                hf(f, "<tr%s><td>", hot ? " class=\"hot\"" : "");
                ht(f, label);
                hf(f, "</td><td>%s <span class=\"muted\">(%s)</span></td><td>%s</td><td>%s</td>"
                      "<td>%s</td><td>%s</td><td>%s</td><td class=\"l\" style=\"white-space:nowrap\">",
                   num_count(fr).s, num_pct(fshare).s,
                   num_pair(num_pct, jnum(b, "obs_dropout"), jnum(b, "pred_dropout")).s,
                   num_pair(num_mm, jnum(b, "obs_sigma_m"), jnum(b, "pred_sigma_m")).s,
                   num(jnum(b, "z_mean"), 3).s, num(jnum(b, "z_std"), 3).s,
                   num_signed(jnum(b, "log_sigma_ratio"), 3).s);
                share_bar(f, share);
                hf(f, "</td><td>%s</td></tr>\n",
                   num_pair(num_pct, jnum(b, "share_dropout"), jnum(b, "share_noise")).s);
        }
        fputs("</table></div>\n</details>\n", f);
}

static int write_tables(const report *rp) {
        FILE *f = rp->f;
        fputs("<section id=\"tables\">\n<h2>Stratified tables</h2>\n", f);
        const cJSON *tables = jarr(rp->comparison, "tables");
        int n = jsize(tables);
        if (!rp->comparison || n == 0) {
                note(f, rp->comparison ? "The stratified tables were " NOT_YET "."
                                       : "The held-out comparison was " NOT_YET ", so there are no stratified tables.");
                fputs("</section>\n", f);
                return 0;
        }
        const cJSON **t = calloc((size_t)n, sizeof *t);
        if (!t)
                return -ENOMEM;
        int i = 0;
        const cJSON *it;
        cJSON_ArrayForEach(it, tables)
                t[i++] = it;
        qsort(t, (size_t)n, sizeof *t, cmp_concentration_desc);
        fputs("<p class=\"muted\">Held-out scores per bin of each pixel feature, the features whose bins "
              "concentrate the loss first (concentration: half the L1 distance between the bins' share of the loss "
              "and their share of the pixel-frames). Highlighted rows carry more than twice their share of "
              "the loss. The features with little concentration are collapsed.</p>\n", f);
        for (i = 0; i < n; i++) {
                double c = concentration_of(t[i]);
                write_table(f, t[i], i < 3 && !(c < 0.05));
        }
        free(t);
        fputs("</section>\n", f);
        return 0;
}

/* ---- error maps ---- */

static bool png_size(const rsd_report_image *im, uint32_t *w, uint32_t *h) {
        static const uint8_t sig[8] = { 0x89, 'P', 'N', 'G', '\r', '\n', 0x1a, '\n' };
        const uint8_t *p = im->png;
        if (!p || im->len < 33 || memcmp(p, sig, 8) != 0 || memcmp(p + 12, "IHDR", 4) != 0)
                return false;
        *w = (uint32_t)p[16] << 24 | (uint32_t)p[17] << 16 | (uint32_t)p[18] << 8 | p[19];
        *h = (uint32_t)p[20] << 24 | (uint32_t)p[21] << 16 | (uint32_t)p[22] << 8 | p[23];
        return *w > 0 && *h > 0 && *w <= 1u << 16 && *h <= 1u << 16;
}

static void write_map(const report *rp, const cJSON *m) {
        FILE *f = rp->f;
        const char *kind = jstr(m, "kind");
        double scene = jnum(m, "scene"), scale = jnum(m, "scale"), idx = jnum(m, "image");
        bool dropout = kind && strcmp(kind, "dropout") == 0, noise = kind && strcmp(kind, "noise") == 0;
        const rsd_report_image *im = NULL;
        uint32_t w = 0, h = 0;
        if (isfinite(idx) && idx >= 0 && idx < (double)rp->n_images && idx == floor(idx))
                im = &rp->images[(size_t)idx];
        fputs("<figure class=\"map\">\n", f);
        if (im && png_size(im, &w, &h)) {
                hf(f, "<img width=\"%u\" height=\"%u\" alt=\"", w, h);
                htf(f, "scene %s %s error map", num_int(scene).s, kind ? kind : "");
                fputs("\" src=\"data:image/png;base64,", f);
                put_base64(f, im->png, im->len);
                fputs("\">\n", f);
        } else
                note(f, "The image of this map is missing.");
        hf(f, "<figcaption><b>Scene %s</b> \u00b7 ", num_int(scene).s);
        if (dropout)
                fputs("dropout error: observed \u2212 predicted dropout rate", f);
        else if (noise)
                fputs("noise error: ln(measured \u03c3 / predicted \u03c3)", f);
        else {
                ht_or_dash(f, kind);
                fputs(" error", f);
        }
        hf(f, " \u00b7 colour scale \u00b1%s", num(scale, 3).s);
        if (dropout && isfinite(scale))
                hf(f, " (%s points)", num(scale * 100, 3).s);
        else if (noise && isfinite(scale))
                hf(f, " (\u03c3 off by a factor %s)", num(exp(scale), 3).s);
        fputs("</figcaption>\n", f);
        hf(f, "<div class=\"legend\"><span>\u2212%s<br>blue: over-predicted</span><span class=\"ramp\"></span>"
              "<span style=\"text-align:right\">+%s<br>red: under-predicted</span></div>\n</figure>\n",
           num(scale, 3).s, num(scale, 3).s);
}

static void write_maps(const report *rp) {
        FILE *f = rp->f;
        fputs("<section id=\"maps\">\n<h2>Error maps</h2>\n", f);
        const cJSON *maps = jarr(rp->comparison, "maps");
        if (!rp->comparison || jsize(maps) == 0) {
                note(f, rp->comparison ? "The error maps were " NOT_YET "."
                                       : "The held-out comparison was " NOT_YET ", so there are no error maps.");
                fputs("</section>\n", f);
                return;
        }
        fputs("<p class=\"muted\">Per pixel, observed minus predicted: red where the model predicts too little "
              "(dropout or noise), blue where it predicts too much, white where it is right, "
              "<span class=\"swatch\"></span> grey where the pixel was not scored.</p>\n<div class=\"maps\">\n", f);
        const cJSON *m;
        cJSON_ArrayForEach(m, maps)
                write_map(rp, m);
        fputs("</div>\n</section>\n", f);
}

int rsd_report_write_html(FILE *out, const cJSON *doc, const rsd_report_image *images, size_t n_images) {
        if (!out || !cJSON_IsObject(doc) || (!images && n_images))
                return -EINVAL;
        report rp = {
                .f = out,
                .doc = doc,
                .model = jobj(doc, "model"),
                .history = jobj(doc, "history"),
                .comparison = jobj(doc, "comparison"),
                .diagnosis = jobj(doc, "diagnosis"),
                .images = images,
                .n_images = n_images,
        };
        int r;
        write_head(&rp);
        write_summary(&rp);
        r = write_history(&rp);
        if (r < 0)
                return r;
        r = write_diagnosis(&rp);
        if (r < 0)
                return r;
        write_params(&rp);
        write_calibration(&rp);
        r = write_tables(&rp);
        if (r < 0)
                return r;
        write_maps(&rp);
        fputs("<footer>Written by rsd"
#ifdef RSD_VERSION
              " " RSD_VERSION
#endif
              ". One self-contained file: no scripts, no external resources.</footer>\n</main>\n</body>\n</html>\n",
              out);
        if (fflush(out) != 0 || ferror(out))
                return -EIO;
        return 0;
}
