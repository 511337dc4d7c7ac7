/* The HTML report writer (client/report.h): base64 and escaping against known vectors, a
 * realistic sample report with every section, degraded documents (sections missing, every
 * field in turn null or of the wrong type) and write errors.
 *
 * test_report [OUT.html]: with an argument, also writes the sample report there; the
 * integration test tests/integration/test_report_render.py renders it with Chromium. */
#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "client/report.h"
#include "daemon/image/image.h"
#include "daemon/noise/compare.h"
#include "check.h"

static const char *const SECTIONS[] = { "summary", "history", "diagnosis", "params", "calibration", "tables", "maps" };
#define N_SECTIONS (sizeof SECTIONS / sizeof *SECTIONS)

/* ---- base64 and escaping ---- */

static void check_b64(const void *data, size_t len, const char *want) {
        char *s = NULL;
        CHECK_INT(rsd_report_base64(data, len, &s), 0);
        CHECK_STR(s, want);
        free(s);
}

static void test_base64(void) {
        /* RFC 4648 §10 */
        check_b64("", 0, "");
        check_b64("f", 1, "Zg==");
        check_b64("fo", 2, "Zm8=");
        check_b64("foo", 3, "Zm9v");
        check_b64("foob", 4, "Zm9vYg==");
        check_b64("fooba", 5, "Zm9vYmE=");
        check_b64("foobar", 6, "Zm9vYmFy");
        /* every bit pattern of the alphabet's ends */
        static const uint8_t bin[] = { 0xff, 0xfe, 0x00, 0xfb, 0xef, 0xbe, 0x89, 0x50, 0x4e, 0x47 };
        check_b64(bin, sizeof bin, "//4A++++iVBORw==");
        char *s = NULL;
        CHECK_INT(rsd_report_base64(NULL, 0, &s), 0);
        CHECK_STR(s, "");
        free(s);
        CHECK_INT(rsd_report_base64(NULL, 3, &s), -EINVAL);
        CHECK_INT(rsd_report_base64("x", 1, NULL), -EINVAL);
}

static void check_esc(const char *in, const char *want) {
        char *s = NULL;
        CHECK_INT(rsd_report_escape(in, &s), 0);
        CHECK_STR(s, want);
        free(s);
}

static void test_escape(void) {
        check_esc("plain text", "plain text");
        check_esc("a<b>&\"'c", "a&lt;b&gt;&amp;&quot;&#39;c");
        check_esc("<script>alert(1)</script>", "&lt;script&gt;alert(1)&lt;/script&gt;");
        check_esc("&amp;", "&amp;amp;");
        check_esc(NULL, "");
        check_esc("", "");
        check_esc("tab\tand\nnewline", "tab\tand\nnewline");
        check_esc("\u03c3 = 3 mm, 20 \u00b0C, \U0001f4f7", "\u03c3 = 3 mm, 20 \u00b0C, \U0001f4f7");
        check_esc("bell\a esc\x1b del\x7f", "bell\ufffd esc\ufffd del\ufffd");
        check_esc("c1 \xc2\x85.", "c1 \ufffd.");                         /* NEL: one per sequence */
        check_esc("bad \xff byte", "bad \ufffd byte");
        check_esc("overlong \xc0\xaf", "overlong \ufffd\ufffd");
        check_esc("surrogate \xed\xa0\x80!", "surrogate \ufffd\ufffd\ufffd!");
        check_esc("cut \xe2\x82", "cut \ufffd\ufffd");
        check_esc("too big \xf4\x90\x80\x80", "too big \ufffd\ufffd\ufffd\ufffd");
        CHECK_INT(rsd_report_escape("x", NULL), -EINVAL);
}

/* ---- the sample document ---- */

static cJSON *scores(double score, double nll_joint, double logloss, double ece, double obs_d, double pred_d,
                     double z_std, double frames) {
        cJSON *s = cJSON_CreateObject();
        /* the excess NLL (nats per pixel-frame) = dropout + noise parts; static apart; the CRPS
         * (metres) is given the same number so that "12.3 mm" shows it */
        cJSON_AddNumberToObject(s, "score", score);
        cJSON_AddNumberToObject(s, "score_dropout", score * 0.6);
        cJSON_AddNumberToObject(s, "score_noise", score * 0.4);
        cJSON_AddNumberToObject(s, "score_static", 0.0021);
        cJSON_AddNumberToObject(s, "crps_m", score);
        cJSON_AddNumberToObject(s, "logloss", logloss);
        cJSON_AddNumberToObject(s, "brier", logloss * 0.31);
        cJSON_AddNumberToObject(s, "brier_reliability", ece * 0.02);
        cJSON_AddNumberToObject(s, "ece", ece);
        cJSON_AddNumberToObject(s, "nll", nll_joint - logloss - 0.4);
        cJSON_AddNumberToObject(s, "nll_joint", nll_joint);
        cJSON_AddNumberToObject(s, "z_mean", 0.012);
        cJSON_AddNumberToObject(s, "z_std", z_std);
        cJSON_AddNumberToObject(s, "median_abs_log_sigma_ratio", 0.08 + (z_std - 1) / 3);
        cJSON_AddNumberToObject(s, "obs_dropout", obs_d);
        cJSON_AddNumberToObject(s, "pred_dropout", pred_d);
        cJSON_AddNumberToObject(s, "frames", frames);
        cJSON_AddNumberToObject(s, "pixels", frames / 200);
        return s;
}

static cJSON *effects(const char *const *names, int n) {
        cJSON *a = cJSON_CreateArray();
        for (int i = 0; i < n; i++)
                cJSON_AddItemToArray(a, cJSON_CreateString(names[i]));
        return a;
}

static void add_param(cJSON *params, const char *name, double value, double se, const char *unit, double lo,
                      double hi, double def, bool fixed, const char *doc) {
        cJSON *p = cJSON_CreateObject();
        cJSON_AddStringToObject(p, "name", name);
        cJSON_AddNumberToObject(p, "value", value);
        if (!fixed) {
                cJSON_AddNumberToObject(p, "ci_lo", value - 1.96 * se);
                cJSON_AddNumberToObject(p, "ci_hi", value + 1.96 * se);
                cJSON_AddNumberToObject(p, "se", se);
        } else {
                cJSON_AddNullToObject(p, "ci_lo");
                cJSON_AddNullToObject(p, "ci_hi");
                cJSON_AddNullToObject(p, "se");
        }
        cJSON_AddStringToObject(p, "unit", unit);
        cJSON_AddNumberToObject(p, "lo", lo);
        cJSON_AddNumberToObject(p, "hi", hi);
        cJSON_AddBoolToObject(p, "at_bound", !fixed && (value <= lo || value >= hi));
        cJSON_AddBoolToObject(p, "fixed", fixed);
        cJSON_AddNumberToObject(p, "default", def);
        cJSON_AddStringToObject(p, "doc", doc);
        cJSON_AddItemToArray(params, p);
}

/* A stratified table: bin i of n over [lo, hi] (open end bins when open), pixel-frames
 * frames[i], loss weight w[i] (normalised to the shares). */
static cJSON *table(const char *feature, const char *unit, bool categorical, double lo, double hi, bool open, int n,
                    const double *frames, const double *w, double sigma0_m) {
        cJSON *t = cJSON_CreateObject();
        cJSON_AddStringToObject(t, "feature", feature);
        cJSON_AddStringToObject(t, "unit", unit);
        cJSON_AddBoolToObject(t, "categorical", categorical);
        cJSON_AddNumberToObject(t, "undefined_share", categorical ? 0 : 0.004);
        cJSON *bins = cJSON_AddArrayToObject(t, "bins");
        double wsum = 0;
        for (int i = 0; i < n; i++)
                wsum += w[i];
        for (int i = 0; i < n; i++) {
                cJSON *b = cJSON_CreateObject();
                double step = (hi - lo) / n, share = w[i] / wsum * 0.996;
                if (categorical) {
                        cJSON_AddNumberToObject(b, "lo", lo + i);
                        cJSON_AddNumberToObject(b, "hi", lo + i);
                } else {
                        if (open && i == 0)
                                cJSON_AddNullToObject(b, "lo");
                        else
                                cJSON_AddNumberToObject(b, "lo", lo + i * step);
                        if (open && i == n - 1)
                                cJSON_AddNullToObject(b, "hi");
                        else
                                cJSON_AddNumberToObject(b, "hi", lo + (i + 1) * step);
                }
                double excess = w[i] / wsum * n;        /* > 1 where the model is worse */
                cJSON_AddNumberToObject(b, "pixels", frames[i] / 200);
                cJSON_AddNumberToObject(b, "frames", frames[i]);
                cJSON_AddNumberToObject(b, "obs_dropout", 0.03 * excess);
                cJSON_AddNumberToObject(b, "pred_dropout", 0.03);
                cJSON_AddNumberToObject(b, "obs_sigma_m", sigma0_m * (1 + 0.1 * i) * sqrt(excess));
                cJSON_AddNumberToObject(b, "pred_sigma_m", sigma0_m * (1 + 0.1 * i));
                cJSON_AddNumberToObject(b, "z_mean", 0.01 * (i - n / 2));
                cJSON_AddNumberToObject(b, "z_std", sqrt(excess));
                cJSON_AddNumberToObject(b, "log_sigma_ratio", 0.5 * log(excess));
                cJSON_AddNumberToObject(b, "share", share);
                cJSON_AddNumberToObject(b, "share_dropout", share * 0.9 + 0.1 / n);
                cJSON_AddNumberToObject(b, "share_noise", share * 0.7 + 0.3 / n);
                cJSON_AddItemToArray(bins, b);
        }
        return t;
}

static cJSON *candidate(const char *effect, const char *cause, double gain, double se, bool significant, int rank,
                        const char *feature, const char *unit, double lo, double hi, int n, double strength) {
        cJSON *c = cJSON_CreateObject();
        cJSON_AddStringToObject(c, "effect", effect);
        cJSON_AddStringToObject(c, "cause", cause);
        cJSON_AddNumberToObject(c, "gain", gain);
        cJSON_AddNumberToObject(c, "gain_se", se);
        cJSON_AddNumberToObject(c, "gain_lo", gain - 1.645 * se);
        cJSON_AddBoolToObject(c, "significant", significant);
        cJSON_AddNumberToObject(c, "rank", rank);
        cJSON *ps = cJSON_AddArrayToObject(c, "params");
        cJSON *p = cJSON_CreateObject();
        char name[96];
        snprintf(name, sizeof name, "%s.p_max", effect);
        cJSON_AddStringToObject(p, "name", name);
        cJSON_AddNumberToObject(p, "value", 0.4 * strength);
        cJSON_AddNumberToObject(p, "ci_lo", 0.37 * strength);
        cJSON_AddNumberToObject(p, "ci_hi", 0.43 * strength);
        cJSON_AddItemToArray(ps, p);
        if (!feature) {
                cJSON_AddNullToObject(c, "evidence");
                return c;
        }
        cJSON *ev = cJSON_AddObjectToObject(c, "evidence");
        cJSON_AddStringToObject(ev, "feature", feature);
        cJSON_AddStringToObject(ev, "unit", unit);
        cJSON *bins = cJSON_AddArrayToObject(ev, "bins");
        for (int i = 0; i < n; i++) {
                cJSON *b = cJSON_CreateObject();
                double t = (i + 0.5) / n, bump = strength * exp(-6 * t);
                cJSON_AddNumberToObject(b, "lo", lo + i * (hi - lo) / n);
                cJSON_AddNumberToObject(b, "hi", lo + (i + 1) * (hi - lo) / n);
                cJSON_AddNumberToObject(b, "frames", i == n - 1 ? 0 : 4e5 * (1 + i));
                cJSON_AddNumberToObject(b, "obs_dropout", 0.035 + 0.5 * bump);
                cJSON_AddNumberToObject(b, "pred_base", 0.05);
                cJSON_AddNumberToObject(b, "pred_candidate", 0.036 + 0.46 * bump);
                cJSON_AddNumberToObject(b, "obs_sigma_m", 0.0041 + 0.002 * bump);
                cJSON_AddNumberToObject(b, "sigma_base", 0.0043);
                cJSON_AddNumberToObject(b, "sigma_candidate", 0.0041 + 0.0017 * bump);
                cJSON_AddNumberToObject(b, "excess_share", bump / (strength * 2.5));
                cJSON_AddItemToArray(bins, b);
        }
        return c;
}

static cJSON *sample_doc(void) {
        static const char *const E2[] = { "axial_noise", "random_dropout" };
        static const char *const E3[] = { "axial_noise", "random_dropout", "invalid_band" };
        static const char *const E5[] = { "axial_noise", "random_dropout", "invalid_band", "edge_dropout" };
        cJSON *doc = cJSON_CreateObject();
        cJSON_AddStringToObject(doc, "generated", "2026-12-13T01:50:12.345Z");

        cJSON *m = cJSON_AddObjectToObject(doc, "model");
        cJSON_AddStringToObject(m, "name", "desk-d435");
        cJSON_AddNumberToObject(m, "version", 6);
        cJSON_AddStringToObject(m, "camera", "D435");
        cJSON_AddItemToObject(m, "effects", effects(E5, 4));
        cJSON_AddStringToObject(m, "change", "fit");
        cJSON_AddBoolToObject(m, "fitted", true);
        cJSON *params = cJSON_AddArrayToObject(m, "params");
        add_param(params, "axial_noise.s", 0.0803, 0.0005, "px", 0.01, 0.5, 0.08, false,
                  "subpixel RMS of the disparity error; the depth std grows as s\u00b7z\u00b2/(f\u00b7B)");
        add_param(params, "axial_noise.floor_m", 0.00042, 0.00003, "m", 0, 0.01, 0.0005, false,
                  "depth std independent of distance (quantisation, electronics)");
        add_param(params, "random_dropout.p", 0.0213, 0.0004, "1", 0, 0.5, 0.01, false,
                  "probability that a pixel returns no depth for no visible reason");
        add_param(params, "invalid_band.width_scale", 1, 0, "1", 0.5, 2, 1, true,
                  "left invalid band width in units of f\u00b7B/z (fixed: geometry)");
        add_param(params, "edge_dropout.width_px", 2.5, 0.05, "px", 0.5, 2.5, 1.5, false,
                  "width of the dropout strip along depth edges");
        add_param(params, "edge_dropout.p", 0.61, 0.02, "1", 0, 1, 0.5, false,
                  "dropout probability inside the strip");
        add_param(params, "edge_dropout.theta_deg", 71.5, 1.1, "deg", 45, 89, 75, false,
                  "incidence angle above which slanted surfaces drop out");
        cJSON *fit = cJSON_AddObjectToObject(m, "fit");
        cJSON *tr = cJSON_AddArrayToObject(fit, "train_scenes");
        cJSON_AddItemToArray(tr, cJSON_CreateNumber(1));
        cJSON_AddItemToArray(tr, cJSON_CreateNumber(2));
        cJSON *va = cJSON_AddArrayToObject(fit, "val_scenes");
        cJSON_AddItemToArray(va, cJSON_CreateNumber(3));
        cJSON_AddNumberToObject(fit, "nll_start", 1.214);
        cJSON_AddNumberToObject(fit, "nll_best", 0.9031);
        cJSON_AddNumberToObject(fit, "pixels", 40000);
        cJSON_AddNumberToObject(fit, "pixel_frames", 8e6);
        cJSON_AddBoolToObject(fit, "converged", true);
        cJSON_AddNumberToObject(fit, "seconds", 2.14);
        cJSON_AddItemToObject(m, "scores", scores(0.0123, 0.871, 0.121, 0.0041, 0.061, 0.058, 1.06, 1.6e7));

        cJSON *h = cJSON_AddObjectToObject(doc, "history");
        cJSON_AddStringToObject(h, "name", "desk-d435");
        cJSON *vs = cJSON_AddArrayToObject(h, "versions");
        struct {
                const char *change;
                const char *const *eff;
                int n_eff;
                bool fitted;
                double score;
        } hist[] = {
                { "create", E2, 2, false, NAN },
                { "fit", E2, 2, true, 0.0211 },
                { "add-effect invalid_band", E3, 3, false, NAN },
                { "fit", E3, 3, true, 0.0158 },
                { "add-effect edge_dropout", E5, 4, false, NAN },
                { "fit", E5, 4, true, 0.0123 },
        };
        for (int i = 0; i < 6; i++) {
                cJSON *v = cJSON_CreateObject();
                char created[32];
                snprintf(created, sizeof created, "2026-12-%02dT10:%02d:00Z", 6 + i, 5 * i);
                cJSON_AddNumberToObject(v, "version", i + 1);
                if (i > 0)
                        cJSON_AddNumberToObject(v, "parent", i);
                else
                        cJSON_AddNullToObject(v, "parent");
                if (hist[i].fitted)
                        cJSON_AddItemToArray(cJSON_AddArrayToObject(v, "val_scenes"), cJSON_CreateNumber(3));
                cJSON_AddStringToObject(v, "change", hist[i].change);
                cJSON_AddItemToObject(v, "effects", effects(hist[i].eff, hist[i].n_eff));
                cJSON_AddBoolToObject(v, "fitted", hist[i].fitted);
                if (isfinite(hist[i].score))
                        cJSON_AddItemToObject(v, "scores", scores(hist[i].score, 0.87 + (hist[i].score - 0.0123) * 20,
                                                                  0.121 + (hist[i].score - 0.0123) * 4, 0.004, 0.061,
                                                                  0.058, 1.06, 1.6e7));
                else
                        cJSON_AddNullToObject(v, "scores");
                cJSON_AddStringToObject(v, "created_at", created);
                cJSON_AddItemToArray(vs, v);
        }

        cJSON *c = cJSON_AddObjectToObject(doc, "comparison");
        cJSON_AddStringToObject(c, "model", "desk-d435");
        cJSON_AddNumberToObject(c, "version", 6);
        cJSON *sc = cJSON_AddArrayToObject(c, "scenes");
        cJSON_AddItemToArray(sc, cJSON_CreateNumber(3));
        cJSON_AddItemToArray(sc, cJSON_CreateNumber(4));
        cJSON_AddItemToObject(c, "scores", scores(0.0123, 0.871, 0.121, 0.0041, 0.061, 0.058, 1.06, 1.6e7));
        cJSON *ps = cJSON_AddArrayToObject(c, "per_scene");
        for (int s = 3; s <= 4; s++) {
                cJSON *e = cJSON_CreateObject();
                cJSON_AddNumberToObject(e, "scene", s);
                cJSON_AddItemToObject(e, "scores", scores(s == 3 ? 0.0117 : 0.0129, 0.85 + 0.04 * (s - 3), 0.118, 0.005,
                                                          0.058, 0.057, 1.04, 8e6));
                cJSON_AddItemToArray(ps, e);
        }
        cJSON *cal = cJSON_AddArrayToObject(c, "calibration");
        static const double cal_pred[10] = { 0.031, 0.138, 0.262, 0.341, NAN, NAN, 0.62, NAN, NAN, NAN };
        static const double cal_obs[10] = { 0.034, 0.121, 0.236, 0.392, NAN, NAN, 0.71, NAN, NAN, NAN };
        static const double cal_frames[10] = { 1.42e7, 1.2e6, 4.1e5, 9e4, 0, 0, 2e4, 0, 0, 0 };
        for (int i = 0; i < 10; i++) {
                cJSON *b = cJSON_CreateObject();
                cJSON_AddNumberToObject(b, "lo", i / 10.0);
                cJSON_AddNumberToObject(b, "hi", (i + 1) / 10.0);
                if (isfinite(cal_pred[i])) {
                        cJSON_AddNumberToObject(b, "pred_mean", cal_pred[i]);
                        cJSON_AddNumberToObject(b, "obs_rate", cal_obs[i]);
                } else {
                        cJSON_AddNullToObject(b, "pred_mean");
                        cJSON_AddNullToObject(b, "obs_rate");
                }
                cJSON_AddNumberToObject(b, "frames", cal_frames[i]);
                cJSON_AddItemToArray(cal, b);
        }
        cJSON *tabs = cJSON_AddArrayToObject(c, "tables");
        static const double fr10[10] = { 2e5, 9e5, 2.1e6, 2.6e6, 2.4e6, 2e6, 1.8e6, 1.5e6, 1.3e6, 1.2e6 };
        static const double w_z[10] = { 0.3, 1, 2.5, 3.4, 3.6, 3.6, 4.1, 4.4, 4.9, 5.6 };
        static const double w_flat[10] = { 0.2, 0.9, 2.1, 2.6, 2.4, 2.0, 1.8, 1.5, 1.3, 1.2 };
        static const double w_luma[10] = { 5, 9, 6, 3, 2.4, 2, 1.7, 1.5, 1.3, 1.2 };
        static const double w_theta[9] = { 1, 1.3, 2, 2.1, 2.4, 2, 2.6, 4.5, 6.2 };
        static const double w_edge[8] = { 0.7, 1.1, 3.6, 1.9, 1.4, 1.2, 1.1, 5.1 };
        static const double fr3[3] = { 4e5, 1.2e7, 3.6e6 };
        static const double w3[3] = { 0.9, 10, 5.4 };
        cJSON_AddItemToArray(tabs, table("column", "px", false, 0, 848, false, 10, fr10, w_flat, 0.004));
        cJSON_AddItemToArray(tabs, table("z", "m", false, 0.3, 4.3, true, 10, fr10, w_z, 0.002));
        cJSON_AddItemToArray(tabs, table("theta", "deg", false, 0, 90, false, 9, fr10, w_theta, 0.004));
        cJSON_AddItemToArray(tabs, table("luma", "1", false, 0, 1, false, 10, fr10, w_luma, 0.004));
        cJSON_AddItemToArray(tabs, table("edge_offset", "px", false, -20, 20, true, 8, fr10 + 1, w_edge, 0.004));
        cJSON_AddItemToArray(tabs, table("gt_class", "1", true, 0, 2, false, 3, fr3, w3, 0.004));
        cJSON_AddItemToArray(tabs, table("row", "px", false, 0, 480, false, 10, fr10, w_flat, 0.004));
        cJSON *maps = cJSON_AddArrayToObject(c, "maps");
        for (int i = 0; i < 2; i++) {
                cJSON *e = cJSON_CreateObject();
                cJSON_AddNumberToObject(e, "scene", 3);
                cJSON_AddStringToObject(e, "kind", i == 0 ? "dropout" : "noise");
                cJSON_AddNumberToObject(e, "scale", i == 0 ? 0.2 : 0.5);
                cJSON_AddNumberToObject(e, "image", i);
                cJSON_AddItemToArray(maps, e);
        }

        cJSON *d = cJSON_AddObjectToObject(doc, "diagnosis");
        cJSON_AddStringToObject(d, "model", "desk-d435");
        cJSON_AddNumberToObject(d, "version", 6);
        cJSON_AddStringToObject(d, "metric", "held-out joint NLL, nats per pixel-frame");
        cJSON_AddNumberToObject(d, "base_nll", 0.871);
        cJSON_AddStringToObject(d, "verdict", "low_albedo_dropout");
        cJSON_AddStringToObject(d, "significance",
                                "A candidate is significant when its gain's one-sided 95% lower bound (gain \u2212 "
                                "1.645 se, over the held-out pixels) is above 0.01 nats per pixel-frame.");
        cJSON *cands = cJSON_AddArrayToObject(d, "candidates");
        /* not in rank order: the writer sorts by gain */
        cJSON_AddItemToArray(cands, candidate("subpixel_ripple", "Depth error that repeats with the fractional "
                                              "disparity (peak locking of the stereo matcher).", 0.0031, 0.003,
                                              false, 3, "subpixel_phase", "1", 0, 1, 10, 0.05));
        cJSON_AddItemToArray(cands, candidate("low_albedo_dropout", "Dark surfaces return too little light for the "
                                              "stereo matcher: dropout rises as luma falls.", 0.051, 0.004, true, 1,
                                              "luma", "1", 0, 1, 10, 0.8));
        cJSON_AddItemToArray(cands, candidate("specular_dropout", "Highlights saturate the imagers.", -0.0005, 0.001,
                                              false, 4, NULL, NULL, 0, 0, 0, 0.1));
        cJSON_AddItemToArray(cands, candidate("occlusion_shadow", "Pixels left of foreground objects are not seen by "
                                              "the second imager.", 0.012, 0.006, false, 2, "edge_offset", "px",
                                              -20, 20, 8, 0.3));
        cJSON *un = cJSON_AddArrayToObject(d, "unexplained");
        for (int k = 0; k < 2; k++) {
                cJSON *e = cJSON_CreateObject();
                int n = k == 0 ? 9 : 10;
                cJSON_AddStringToObject(e, "feature", k == 0 ? "theta" : "column");
                cJSON_AddStringToObject(e, "unit", k == 0 ? "deg" : "px");
                cJSON_AddNumberToObject(e, "concentration", k == 0 ? 0.21 : 0.06);
                cJSON *bins = cJSON_AddArrayToObject(e, "bins");
                for (int i = 0; i < n; i++) {
                        cJSON *b = cJSON_CreateObject();
                        double hi = k == 0 ? 90 : 848;
                        cJSON_AddNumberToObject(b, "lo", i * hi / n);
                        cJSON_AddNumberToObject(b, "hi", (i + 1) * hi / n);
                        cJSON_AddNumberToObject(b, "frames", 1e6);
                        cJSON_AddNumberToObject(b, "excess_share", k == 0 ? (i + 1.0) * (i + 1.0) / 285 : 0.1);
                        cJSON_AddItemToArray(bins, b);
                }
                cJSON_AddItemToArray(un, e);
        }
        return doc;
}

/* Error maps as the daemon makes them: rsd_cmp_colorize() then PNG. kind 0: dropout
 * (left invalid band and a dark box under-predicted, a glossy patch over-predicted, an
 * unscored corner); 1: noise (σ under-predicted far away, over-predicted near). */
static int make_map(int kind, uint8_t **png, size_t *len) {
        enum { W = 128, H = 72 };
        float *v = malloc(sizeof(float) * W * H);
        uint8_t *rgb = malloc(3 * W * H);
        int r = -ENOMEM;
        if (v && rgb) {
                for (int y = 0; y < H; y++)
                        for (int x = 0; x < W; x++) {
                                unsigned hsh = ((unsigned)x * 73856093u) ^ ((unsigned)y * 19349663u);
                                double noise = (double)(hsh % 1000) / 1000 - 0.5;
                                double e;
                                if (kind == 0) {
                                        e = 0.04 * noise;
                                        if (x < 12)
                                                e += 0.18;
                                        if (x >= 70 && x < 104 && y >= 38 && y < 64)
                                                e += 0.15;
                                        if (x >= 88 && x < 122 && y >= 4 && y < 26)
                                                e -= 0.17;
                                        if (x < 8 && y >= 60)
                                                e = NAN;
                                } else {
                                        e = -0.45 + 0.9 * x / (W - 1) + 0.1 * noise;
                                        if (x == 64 || x == 65)
                                                e = NAN;
                                }
                                v[y * W + x] = (float)e;
                        }
                r = rsd_cmp_colorize(v, W * H, kind == 0 ? 0.2 : 0.5, rgb);
                if (r == 0)
                        r = rsd_png_encode_rgb8(rgb, W, H, 6, png, len);
        }
        free(v);
        free(rgb);
        return r;
}

/* ---- rendering and checks ---- */

static char *render(const cJSON *doc, const rsd_report_image *im, size_t n, int *ret) {
        char *buf = NULL;
        size_t len = 0;
        FILE *f = open_memstream(&buf, &len);
        if (!f) {
                *ret = -ENOMEM;
                return NULL;
        }
        *ret = rsd_report_write_html(f, doc, im, n);
        fclose(f);
        return buf;
}

static size_t count(const char *s, const char *needle) {
        size_t n = 0;
        for (const char *p = s; (p = strstr(p, needle)); p += strlen(needle))
                n++;
        return n;
}

/* The page without its data: URIs (base64 may spell anything). */
static char *strip_data(const char *html) {
        char *out = strdup(html), *o = out;
        if (!out)
                return NULL;
        for (const char *p = html; *p;) {
                if (strncmp(p, "base64,", 7) == 0) {
                        p += 7;
                        while (*p && *p != '"')
                                p++;
                        continue;
                }
                *o++ = *p++;
        }
        *o = '\0';
        return out;
}

/* The text of section id up to its end. */
static char *section(const char *html, const char *id) {
        char key[64];
        snprintf(key, sizeof key, "<section id=\"%s\">", id);
        const char *a = strstr(html, key), *b = a ? strstr(a, "</section>") : NULL;
        return b ? strndup(a, (size_t)(b - a)) : NULL;
}

/* The rounds table: from <div id="rounds"> to the end of the history section it closes. */
static char *rounds_of(const char *html) {
        const char *a = strstr(html, "<div id=\"rounds\">"), *b = a ? strstr(a, "</section>") : NULL;
        return b ? strndup(a, (size_t)(b - a)) : NULL;
}

static int well_formed_failures;

/* Structure and no leaked non-numbers; what says which document. */
static void check_page(const char *html, const char *what) {
        static const char *const bad[] = { "NaN", "nan<", ">nan", " nan ", "null", "inf<", ">inf", "-inf", " inf ",
                                           "Infinity", "(null)", "e+308" };
        static const char *const pairs[][2] = { { "<section", "</section>" }, { "<svg", "</svg>" },
                                                { "<table", "</table>" }, { "<details", "</details>" },
                                                { "<tr", "</tr>" }, { "<figure", "</figure>" },
                                                { "<text", "</text>" }, { "<title", "</title>" } };
        char *s = strip_data(html);
        if (!s) {
                CHECK(s);
                return;
        }
        int before = check_failed_count;
        for (size_t i = 0; i < sizeof bad / sizeof *bad; i++)
                if (strstr(s, bad[i])) {
                        fprintf(stderr, "%s: \"%s\" in the page near: %.80s\n", what, bad[i], strstr(s, bad[i]));
                        check_failed_count++;
                }
        for (size_t i = 0; i < sizeof pairs / sizeof *pairs; i++)
                if (count(s, pairs[i][0]) != count(s, pairs[i][1])) {
                        fprintf(stderr, "%s: %zu %s but %zu %s\n", what, count(s, pairs[i][0]), pairs[i][0],
                                count(s, pairs[i][1]), pairs[i][1]);
                        check_failed_count++;
                }
        for (size_t i = 0; i < N_SECTIONS; i++) {
                char key[64];
                snprintf(key, sizeof key, "<section id=\"%s\">", SECTIONS[i]);
                if (count(s, key) != 1) {
                        fprintf(stderr, "%s: section %s %zu times\n", what, SECTIONS[i], count(s, key));
                        check_failed_count++;
                }
        }
        if (count(s, "id=\"history-chart\"") != 1) {
                fprintf(stderr, "%s: no history chart\n", what);
                check_failed_count++;
        }
        CHECK(strncmp(s, "<!DOCTYPE html>", 15) == 0);
        CHECK(strstr(s, "</html>\n") != NULL);
        CHECK(!strstr(s, "<script"));
        CHECK(!strstr(s, "http://") && !strstr(s, "https://"));  /* self-contained */
        well_formed_failures += check_failed_count != before;
        free(s);
}

static void test_sample(const rsd_report_image *im) {
        cJSON *doc = sample_doc();
        int r;
        char *html = render(doc, im, 2, &r);
        CHECK_INT(r, 0);
        if (!html) {
                cJSON_Delete(doc);
                return;
        }
        check_page(html, "sample");
        CHECK(!strstr(html, "not computed yet"));
        CHECK_INT(count(html, "data:image/png;base64,"), 2);
        for (int i = 0; i < 2; i++) {
                char *b64 = NULL;
                CHECK_INT(rsd_report_base64(im[i].png, im[i].len, &b64), 0);
                CHECK(b64 && strlen(b64) > 4096);       /* the streamed encoder crosses its chunks */
                CHECK(b64 && strstr(html, b64));
                free(b64);
        }
        CHECK(strstr(html, "width=\"128\" height=\"72\""));
        CHECK(strstr(html, "stroke=\"#d62728\""));
        CHECK(strstr(html, "<title>Noise model desk-d435 v6"));
        CHECK(strstr(html, "<span class=\"headline\">0.01230</span> nats per pixel-frame"));  /* the score */
        CHECK(strstr(html, "= dropout 0.007380 + noise 0.004920 <span class=\"muted\">(static offset 0.002100"));
        CHECK(strstr(html, "12.3 mm"));                 /* CRPS as mm, beside it */
        CHECK(strstr(html, ">score, nats per pixel-frame</text>"));                            /* the chart's axis */
        CHECK(strstr(html, "2026-12-11 10:25:00 UTC")); /* a version's created_at */
        /* the rounds of the loop, from the history: v2 -> v4 (invalid_band), v4 -> v6 (edge_dropout) */
        char *rounds = rounds_of(html);
        CHECK(rounds);
        if (rounds) {
                CHECK(strstr(rounds, "Rounds of the loop"));
                CHECK_INT(count(rounds, "<tr><td>"), 2);
                const char *r1 = strstr(rounds, "<b>invalid_band</b>"), *r2 = strstr(rounds, "<b>edge_dropout</b>");
                CHECK(r1 && r2 && r1 < r2);
                CHECK(strstr(rounds, "v2 \u2192 v4</td><td>0.02110</td><td><b>0.01580</b></td><td>-0.00530 (-25.1%)"));
                CHECK(strstr(rounds, "v4 \u2192 v6</td><td>0.01580</td><td><b>0.01230</b></td><td>-0.00350 (-22.2%)"));
                CHECK(!strstr(rounds, "did not lower"));
        }
        free(rounds);
        CHECK(strstr(html, "0.420 mm"));                /* a parameter in m as mm */
        CHECK(strstr(html, "71.5\u00b0"));              /* degrees, no trailing zeros */
        CHECK(strstr(html, "at a bound"));
        CHECK(strstr(html, "the model is missing <b>low_albedo_dropout</b>"));
        /* candidates by gain, whatever order they came in */
        const char *a = strstr(html, "<b>low_albedo_dropout</b></td>"), *b = strstr(html, "<b>occlusion_shadow</b></td>"),
                   *c = strstr(html, "<b>subpixel_ripple</b></td>"), *d = strstr(html, "<b>specular_dropout</b></td>");
        CHECK(a && b && c && d && a < b && b < c && c < d);
        /* partial-dependence plots for the three best with evidence */
        CHECK_INT(count(html, "<h3>Evidence for "), 3);
        CHECK_INT(count(html, "<svg class=\"pd\""), 3);
        /* tables: by concentration, the flat ones collapsed */
        char *tabs = section(html, "tables");
        CHECK(tabs);
        if (tabs) {
                CHECK_INT(count(tabs, "<details open>"), 3);
                CHECK_INT(count(tabs, "<details>"), 4);
                const char *col = strstr(tabs, "<summary>column"), *z = strstr(tabs, "<summary>z ("),
                           *luma = strstr(tabs, "<summary>luma");
                CHECK(col && z && luma && luma < col && z < col);
                CHECK(strstr(tabs, "<td>1</td>"));                                      /* categorical level */
                CHECK(strstr(tabs, "<td>&lt; 0.7</td>"));                              /* open end bin */
        }
        free(tabs);
        char *maps = section(html, "maps");
        CHECK(maps && strstr(maps, "blue: over-predicted") && strstr(maps, "red: under-predicted"));
        CHECK(maps && strstr(maps, "<b>Scene 3</b>"));
        free(maps);
        free(html);
        cJSON_Delete(doc);
}

/* Sections missing: each says so instead of failing. */
static void test_missing(const rsd_report_image *im) {
        int r;
        cJSON *empty = cJSON_CreateObject();
        char *html = render(empty, NULL, 0, &r);
        CHECK_INT(r, 0);
        if (html) {
                check_page(html, "{}");
                for (size_t i = 0; i < N_SECTIONS; i++) {
                        char *s = section(html, SECTIONS[i]);
                        CHECK(s && strstr(s, "not computed yet"));
                        if (s && !strstr(s, "not computed yet"))
                                fprintf(stderr, "{}: section %s does not say \"not computed yet\"\n", SECTIONS[i]);
                        free(s);
                }
        }
        free(html);
        cJSON_Delete(empty);

        /* model and history, nothing compared or diagnosed yet */
        cJSON *doc = sample_doc();
        cJSON_ReplaceItemInObject(doc, "comparison", cJSON_CreateNull());
        cJSON_ReplaceItemInObject(doc, "diagnosis", cJSON_CreateNull());
        html = render(doc, im, 2, &r);
        CHECK_INT(r, 0);
        if (html) {
                check_page(html, "no comparison");
                static const char *const missing[] = { "diagnosis", "calibration", "tables", "maps" };
                for (size_t i = 0; i < 4; i++) {
                        char *s = section(html, missing[i]);
                        CHECK(s && strstr(s, "not computed yet"));
                        free(s);
                }
                char *s = section(html, "params");
                CHECK(s && !strstr(s, "not computed yet") && strstr(s, "axial_noise.s"));
                free(s);
                s = section(html, "history");
                CHECK(s && !strstr(s, "not computed yet") && count(s, "<circle") == 3);
                free(s);
                CHECK(strstr(html, "0.01230</span>"));  /* the score stored with the model */
                CHECK(strstr(html, "12.3 mm"));
                CHECK_INT(count(html, "data:image"), 0);
        }
        free(html);

        /* a fresh model: one unfitted version, no scores anywhere */
        cJSON_DeleteItemFromObject(doc, "history");
        cJSON_DeleteItemFromObject(cJSON_GetObjectItem(doc, "model"), "scores");
        cJSON_ReplaceItemInObject(cJSON_GetObjectItem(doc, "model"), "fitted", cJSON_CreateFalse());
        html = render(doc, NULL, 0, &r);
        CHECK_INT(r, 0);
        if (html) {
                check_page(html, "fresh model");
                CHECK(strstr(html, "No version has a held-out score"));
                CHECK(strstr(html, "not fitted yet"));
        }
        free(html);
        cJSON_Delete(doc);
}

/* The rounds of the loop when one did not help: it was removed again and refitted (what
 * rsdctl model improve does), and one measured on other held-out scenes. */
static void add_version(cJSON *vs, int version, int parent, const char *change, double score, int val) {
        static const char *const E[] = { "axial_noise", "random_dropout", "invalid_band", "edge_dropout" };
        cJSON *v = cJSON_CreateObject();
        cJSON_AddNumberToObject(v, "version", version);
        cJSON_AddNumberToObject(v, "parent", parent);
        cJSON_AddStringToObject(v, "change", change);
        cJSON_AddItemToObject(v, "effects", effects(E, 4));
        cJSON_AddBoolToObject(v, "fitted", isfinite(score));
        if (isfinite(score)) {
                cJSON_AddItemToObject(v, "scores", scores(score, 0.87, 0.121, 0.004, 0.061, 0.058, 1.06, 1.6e7));
                cJSON_AddItemToArray(cJSON_AddArrayToObject(v, "val_scenes"), cJSON_CreateNumber(val));
        } else
                cJSON_AddNullToObject(v, "scores");
        cJSON_AddItemToArray(vs, v);
}

static void test_rounds(void) {
        cJSON *doc = sample_doc();
        cJSON *vs = cJSON_GetObjectItem(cJSON_GetObjectItem(doc, "history"), "versions");
        add_version(vs, 7, 6, "add-effect range_limit", NAN, 0);
        add_version(vs, 8, 7, "fit", 0.0125, 3);
        add_version(vs, 9, 8, "remove-effect range_limit", NAN, 0);
        add_version(vs, 10, 9, "fit", 0.01231, 3);
        add_version(vs, 11, 10, "add-effect specular_dropout", NAN, 0);
        add_version(vs, 12, 11, "fit", 0.0119, 4);
        add_version(vs, 13, 12, "add-effect textureless_dropout", NAN, 0);
        int r;
        char *html = render(doc, NULL, 0, &r);
        CHECK_INT(r, 0);
        char *rounds = html ? rounds_of(html) : NULL;
        CHECK(rounds);
        if (rounds) {
                CHECK_INT(count(rounds, "<tr><td>"), 4);
                CHECK_INT(count(rounds, "<tr class=\"hot\"><td>"), 1);
                const char *bad = strstr(rounds, "<b>range_limit</b>");
                CHECK(bad && strstr(bad, "v6 \u2192 v8</td><td>0.01230</td><td><b>0.01250</b></td><td>+0.000200 (+1.63%)"));
                CHECK(bad && strstr(bad, "did not lower the score; removed again"));
                const char *other = strstr(rounds, "<b>specular_dropout</b>");
                CHECK(other && strstr(other, "v10 \u2192 v12") && strstr(other, "other held-out scenes: not comparable"));
                const char *open = strstr(rounds, "<b>textureless_dropout</b>");
                CHECK(open && strstr(open, "not fitted yet"));
        }
        free(rounds);
        free(html);

        /* no round yet: a note */
        cJSON *h = cJSON_GetObjectItem(doc, "history");
        cJSON *only = cJSON_CreateArray();
        cJSON_AddItemToArray(only, cJSON_Duplicate(cJSON_GetArrayItem(vs, 0), 1));
        cJSON_AddItemToArray(only, cJSON_Duplicate(cJSON_GetArrayItem(vs, 1), 1));
        cJSON_ReplaceItemInObject(h, "versions", only);
        html = render(doc, NULL, 0, &r);
        CHECK_INT(r, 0);
        rounds = html ? rounds_of(html) : NULL;
        CHECK(rounds && strstr(rounds, "No effect has been added to this model yet"));
        free(rounds);
        free(html);
        cJSON_Delete(doc);
}

/* Hostile strings stay text. */
static void test_escaping_in_page(void) {
        cJSON *doc = sample_doc();
        cJSON *m = cJSON_GetObjectItem(doc, "model");
        cJSON_ReplaceItemInObject(m, "name", cJSON_CreateString("<script>alert('x')</script>"));
        cJSON_ReplaceItemInObject(m, "camera", cJSON_CreateString("D435\" onload=\"evil()"));
        cJSON_AddItemToArray(cJSON_GetObjectItem(m, "effects"), cJSON_CreateString("<img src=x>"));
        cJSON *v = cJSON_GetArrayItem(cJSON_GetObjectItem(cJSON_GetObjectItem(doc, "history"), "versions"), 1);
        cJSON_ReplaceItemInObject(v, "change", cJSON_CreateString("fit </text></svg><b>"));
        cJSON_ReplaceItemInObject(cJSON_GetObjectItem(doc, "diagnosis"), "verdict", cJSON_CreateString("a&b"));
        int r;
        char *html = render(doc, NULL, 0, &r);
        CHECK_INT(r, 0);
        if (html) {
                check_page(html, "hostile strings");
                CHECK(!strstr(html, "<script"));
                CHECK(strstr(html, "&lt;script&gt;alert(&#39;x&#39;)&lt;/script&gt;"));
                CHECK(!strstr(html, "\" onload="));
                CHECK(!strstr(html, "<img src=x>"));
                CHECK(strstr(html, "fit &lt;/text&gt;&lt;/svg&gt;&lt;b&gt;"));
                CHECK(strstr(html, "<b>a&amp;b</b>"));
                CHECK(strstr(html, "The image of this map is missing"));   /* maps without images */
        }
        free(html);
        cJSON_Delete(doc);
}

/* Every node of the sample in turn replaced: containers by null, by a string and by an
 * empty object; leaves (most of them alike, bins of tables) by null or by a string in turn.
 * The page is still complete and says nothing like "NaN". */
static cJSON *nth_node(cJSON *node, int *k, cJSON **parent) {
        cJSON *c;
        cJSON_ArrayForEach(c, node) {
                if ((*k)-- == 0) {
                        *parent = node;
                        return c;
                }
                cJSON *r = nth_node(c, k, parent);
                if (r)
                        return r;
        }
        return NULL;
}

static void test_mutations(const rsd_report_image *im) {
        cJSON *doc = sample_doc();
        int n = 0;
        for (;; n++) {
                int k = n;
                cJSON *parent;
                if (!nth_node(doc, &k, &parent))
                        break;
        }
        CHECK(n > 500);
        int renders = 0, failures = 0;
        for (int i = 0; i < n; i++)
                for (int kind = 0; kind < 3; kind++) {
                        int k = i;
                        cJSON *parent = NULL, *orig = nth_node(doc, &k, &parent);
                        bool container = cJSON_IsObject(orig) || cJSON_IsArray(orig);
                        if (!container && kind != i % 2)
                                continue;
                        cJSON *dup = cJSON_Duplicate(doc, true);
                        k = i;
                        cJSON *node = nth_node(dup, &k, &parent);
                        cJSON *repl = kind == 0 ? cJSON_CreateNull() : kind == 1 ? cJSON_CreateString("<x>")
                                                                                 : cJSON_CreateObject();
                        cJSON_ReplaceItemViaPointer(parent, node, repl);
                        int r;
                        char *html = render(dup, im, 2, &r);
                        int before = well_formed_failures;
                        if (r != 0 || !html) {
                                fprintf(stderr, "mutation %d/%d: rsd_report_write_html() = %d\n", i, kind, r);
                                check_failed_count++;
                        } else {
                                char what[64];
                                snprintf(what, sizeof what, "mutation %d/%d", i, kind);
                                check_page(html, what);
                        }
                        failures += well_formed_failures != before;
                        renders++;
                        free(html);
                        cJSON_Delete(dup);
                        if (failures > 5) {
                                fprintf(stderr, "mutations: stopping after %d failures\n", failures);
                                cJSON_Delete(doc);
                                return;
                        }
                }
        printf("test_report: %d mutated documents rendered\n", renders);
        cJSON_Delete(doc);
}

static void test_errors(const rsd_report_image *im) {
        cJSON *doc = sample_doc(), *arr = cJSON_CreateArray();
        CHECK_INT(rsd_report_write_html(NULL, doc, im, 2), -EINVAL);
        CHECK_INT(rsd_report_write_html(stdout, NULL, im, 2), -EINVAL);
        CHECK_INT(rsd_report_write_html(stdout, arr, im, 2), -EINVAL);
        CHECK_INT(rsd_report_write_html(stdout, doc, NULL, 2), -EINVAL);
        FILE *full = fopen("/dev/full", "w");
        if (full) {
                CHECK_INT(rsd_report_write_html(full, doc, im, 2), -EIO);
                fclose(full);
        }
        /* an image index past the array and bytes that are no PNG */
        static const uint8_t junk[40] = "GIF89a not a png at all, really not.";
        rsd_report_image bad[2] = { { junk, sizeof junk }, { NULL, 0 } };
        int r;
        char *html = render(doc, bad, 1, &r);
        CHECK_INT(r, 0);
        if (html) {
                check_page(html, "bad images");
                CHECK_INT(count(html, "The image of this map is missing"), 2);
                CHECK_INT(count(html, "data:image"), 0);
        }
        free(html);
        cJSON_Delete(arr);
        cJSON_Delete(doc);
}

int main(int argc, char **argv) {
        uint8_t *png[2] = { NULL, NULL };
        size_t len[2] = { 0, 0 };
        for (int i = 0; i < 2; i++)
                if (make_map(i, &png[i], &len[i]) < 0) {
                        fprintf(stderr, "test_report: cannot make the sample maps\n");
                        return 1;
                }
        rsd_report_image im[2] = { { png[0], len[0] }, { png[1], len[1] } };

        test_base64();
        test_escape();
        test_sample(im);
        test_missing(im);
        test_rounds();
        test_escaping_in_page();
        test_errors(im);
        test_mutations(im);

        int ret = check_report("test_report");
        if (argc > 1) {
                cJSON *doc = sample_doc();
                FILE *f = fopen(argv[1], "w");
                int r = f ? rsd_report_write_html(f, doc, im, 2) : -errno;
                if (f && fclose(f) != 0 && r == 0)
                        r = -errno;
                if (r < 0) {
                        fprintf(stderr, "test_report: writing %s: %s\n", argv[1], strerror(-r));
                        ret = 1;
                } else
                        printf("test_report: sample report written to %s\n", argv[1]);
                cJSON_Delete(doc);
        }
        free(png[0]);
        free(png[1]);
        return ret;
}
