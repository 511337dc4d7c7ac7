#include "client/progress.h"

#include <inttypes.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ioctl.h>
#include <unistd.h>

#include "client/table.h"
#include "common/util.h"

progress_mode progress_mode_pick(bool enabled, bool lines) {
        if (!enabled)
                return PROGRESS_OFF;
        if (isatty(STDERR_FILENO)) {
                const char *term = getenv("TERM");
                /* A dumb terminal cannot redraw a line reliably. */
                if (!term || strcmp(term, "dumb") != 0)
                        return PROGRESS_BAR;
        }
        return lines ? PROGRESS_LINES : PROGRESS_OFF;
}

void progress_init(progress *p, progress_mode mode, const char *title, const char *unit) {
        memset(p, 0, sizeof(*p));
        p->mode = mode;
        p->last_decile = -1;
        snprintf(p->title, sizeof(p->title), "%s", title ? title : "");
        snprintf(p->unit, sizeof(p->unit), "%s%s", unit && *unit ? " " : "", unit ? unit : "");
}

static unsigned columns(void) {
        struct winsize ws;
        if (ioctl(STDERR_FILENO, TIOCGWINSZ, &ws) == 0 && ws.ws_col > 0)
                return ws.ws_col;
        const char *e = getenv("COLUMNS");
        long c = e ? strtol(e, NULL, 10) : 0;
        return c > 0 && c < 10000 ? (unsigned)c : 80;
}

/* with_counts: "45/200 frames  22%"; without (a fraction of work): "22%" alone. */
static void update(progress *p, uint64_t done, uint64_t total, bool with_counts, const char *detail, double eta_s) {
        if (p->mode == PROGRESS_OFF)
                return;
        if (done > total)
                done = total;
        unsigned pct = total ? (unsigned)(done * 100 / total) : 0;
        char eta[32] = "";
        if (eta_s >= 0 && done < total) {
                char b[24];
                snprintf(eta, sizeof(eta), "ETA %s", fmt_clock(eta_s, b, sizeof(b)));
        }

        if (p->mode == PROGRESS_LINES) {
                int decile = total ? (int)(done * 10 / total) : 0;
                if (decile <= p->last_decile || decile == 0)
                        return;
                p->last_decile = decile;
                if (with_counts)
                        fprintf(stderr, "%s: %" PRIu64 "/%" PRIu64 "%s (%u%%)%s%s%s%s\n", p->title, done, total, p->unit,
                                pct, detail && *detail ? ", " : "", detail ? detail : "", *eta ? ", " : "", eta);
                else
                        fprintf(stderr, "%s: %u%%%s%s%s%s\n", p->title, pct, detail && *detail ? ", " : "",
                                detail ? detail : "", *eta ? ", " : "", eta);
                fflush(stderr);
                return;
        }

        uint64_t now = rsd_now_usec();
        if (p->drawn && done < total && now - p->last_draw_usec < 50000)
                return;
        p->last_draw_usec = now;

        /* "title [=====>    ] 45/200 frames  22%  detail  ETA 0:05", fitted to the terminal
         * so that the line never wraps (a wrapped line cannot be redrawn with '\r'): the
         * bar shrinks first, then the detail goes, then the bar. */
        int cols = (int)columns() - 1;
        char line[1024];
        for (int attempt = 0; attempt < 4; attempt++) {
                bool with_unit = attempt == 0, with_detail = attempt < 2 && detail && *detail;
                char counts[64], tail[256];
                /* Fixed widths, so that the bar does not jump as the numbers grow. */
                int digits = snprintf(NULL, 0, "%" PRIu64, total);
                if (with_counts)
                        snprintf(counts, sizeof(counts), "%*" PRIu64 "/%" PRIu64 "%s %3u%%", digits, done, total,
                                 with_unit ? p->unit : "", pct);
                else
                        snprintf(counts, sizeof(counts), "%3u%%", pct);
                snprintf(tail, sizeof(tail), "%s%s%s%s", with_detail ? "  " : "", with_detail ? detail : "",
                         *eta ? "  " : "", eta);
                int fixed = (int)(strlen(p->title) + strlen(counts) + strlen(tail));
                int bar = cols - fixed - 4;   /* " [" "] " */
                if (bar > 40)
                        bar = 40;
                if (bar >= 8 || attempt == 3) {
                        if (bar >= 8) {
                                char b[48];
                                int fill = total ? (int)((uint64_t)bar * done / total) : 0;
                                for (int k = 0; k < bar; k++)
                                        b[k] = k < fill ? '=' : (k == fill ? '>' : ' ');
                                b[bar] = 0;
                                snprintf(line, sizeof(line), "%s [%s] %s%s", p->title, b, counts, tail);
                        } else
                                snprintf(line, sizeof(line), "%s %s%s", p->title, counts, tail);
                        break;
                }
        }
        if (cols > 0 && strlen(line) > (size_t)cols)
                line[cols] = 0;
        fprintf(stderr, "\r%s\033[K", line);
        fflush(stderr);
        p->drawn = true;
}

void progress_update(progress *p, uint64_t done, uint64_t total, const char *detail, double eta_s) {
        update(p, done, total, true, detail, eta_s);
}

void progress_update_fraction(progress *p, double fraction, const char *detail, double eta_s) {
        if (!(fraction >= 0))           /* also NaN */
                fraction = 0;
        if (fraction > 1)
                fraction = 1;
        update(p, (uint64_t)(fraction * 1000.0 + 0.5), 1000, false, detail, eta_s);
}

void progress_clear(progress *p) {
        if (p->mode == PROGRESS_BAR && p->drawn) {
                fputs("\r\033[K", stderr);
                fflush(stderr);
        }
        p->drawn = false;
}

void progress_note(progress *p, const char *fmt, ...) {
        bool redraw = p->drawn;
        progress_clear(p);
        va_list ap;
        va_start(ap, fmt);
        vfprintf(stderr, fmt, ap);
        va_end(ap);
        fputc('\n', stderr);
        fflush(stderr);
        /* The next update draws the bar again. */
        if (redraw)
                p->last_draw_usec = 0;
}
