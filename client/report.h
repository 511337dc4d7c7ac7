/* The HTML report of a noise model: one self-contained file (inline CSS, charts as inline
 * SVG, error maps as data: URIs), readable offline and safe to mail around.
 *
 * doc = { "model": MODEL, "history": HISTORY, "comparison": COMPARISON|null,
 *         "diagnosis": DIAGNOSIS|null, "generated": "ISO 8601 time" }
 * in the shapes of the daemon's noise-model results (model, its version history, the
 * held-out comparison with calibration, stratified tables and error maps, and the
 * diagnosis of missing effects). Any field may be missing, null or of the wrong type: the
 * page then says "not computed yet" (or shows a dash for a number) instead of failing.
 * Every string from doc is escaped; non-finite numbers never reach the page as "NaN".
 *
 * The page has the sections summary, history (SVG id "history-chart", and the rounds of the
 * loop reconstructed from the versions, id "rounds"), diagnosis, params, calibration, tables
 * and maps, each an element with that id. The held-out score is the excess NLL in nats per
 * pixel-frame (scores.score, with its parts score_dropout, score_noise and score_static);
 * the CRPS (scores.crps_m) is shown beside it. */
#pragma once
#include <cJSON.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>

#ifdef __cplusplus
extern "C" {
#endif

/* An error-map PNG; comparison.maps[].image indexes an array of these. */
typedef struct rsd_report_image {
        const uint8_t *png;
        size_t len;
} rsd_report_image;

/* Writes the page to out. images may be NULL when n_images is 0; a map whose image is
 * missing or not a PNG is shown as a note. -EINVAL (out or doc missing, doc not an object),
 * -ENOMEM, -EIO (a write failed). */
int rsd_report_write_html(FILE *out, const cJSON *doc, const rsd_report_image *images, size_t n_images);

/* Helpers, public for the unit tests. */

/* Standard base64 (RFC 4648 §4, with '=' padding) of len bytes as a malloc'd string.
 * -EINVAL, -ENOMEM. */
int rsd_report_base64(const void *data, size_t len, char **ret);
/* s escaped for HTML text and attribute values (& < > " ' as entities; control characters
 * other than tab and newline, C1 controls and invalid UTF-8 as U+FFFD), malloc'd.
 * NULL s gives "". -ENOMEM. */
int rsd_report_escape(const char *s, char **ret);

#ifdef __cplusplus
}
#endif
