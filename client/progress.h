/* Progress reporting on stderr: a bar redrawn with '\r' on a terminal, or plain lines at
 * every 10% when stderr is not a terminal (logs, CI), or nothing. */
#pragma once
#include <stdbool.h>
#include <stdint.h>

typedef enum progress_mode {
        PROGRESS_OFF,
        PROGRESS_BAR,
        PROGRESS_LINES,
        _PROGRESS_MODE_MAX,
} progress_mode;

typedef struct progress {
        progress_mode mode;
        char title[96];          /* "Recording scene 7" */
        char unit[24];           /* " frames" */
        bool drawn;              /* a bar is on screen */
        int last_decile;         /* PROGRESS_LINES: the last 10% step printed */
        uint64_t last_draw_usec;
} progress;

/* enabled: the user did not ask for --no-progress. lines: print plain lines when stderr
 * is not a terminal (otherwise nothing). */
progress_mode progress_mode_pick(bool enabled, bool lines);

void progress_init(progress *p, progress_mode mode, const char *title, const char *unit);
/* done/total plus a free-form detail ("3 dropped, 0 flagged, 30.1 fps") and the time left
 * (negative: unknown). Bars are redrawn at most 20 times per second unless final. */
void progress_update(progress *p, uint64_t done, uint64_t total, const char *detail, double eta_s);
/* The same for work measured as a fraction in 0..1 (a job's progress): the bar and the
 * percentage, no counts. */
void progress_update_fraction(progress *p, double fraction, const char *detail, double eta_s);
/* Removes the bar from the screen (nothing for lines). */
void progress_clear(progress *p);
/* Prints a line of text on stderr without garbling the bar. */
void progress_note(progress *p, const char *fmt, ...) __attribute__((format(printf, 2, 3)));
