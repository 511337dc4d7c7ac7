/* The C conditional VAE (daemon/vae/vae.h) against the PyTorch reference of
 * scripts/torch/rsd_vae.py: the fixtures of scripts/make-vae-fixtures (layout at the top of
 * that script) hold initial weights, inputs, ε, and the float64 reference of the forward pass,
 * the losses, every gradient, the BN running statistics, three Adam steps, the evaluation loss
 * and generation. Each fixture is loaded with rsd_vae_load (a Python-written weights file read
 * by C), run with the same ε / z, and compared per tensor. With the Python path as the second
 * argument, the C export of the trained model is loaded back by PyTorch with
 * load_state_dict(strict=True) (scripts/torch/rsd_vae.py check-export).
 *
 * Fixtures: k8_s32 and k4_s64 (variant thesis), cal_k4_s64 (variant calibrated: outputs μ, t, ℓ,
 * 3 channels (rsd_vae_out_channels), the Bernoulli × Gaussian NLL with free bits; its losses
 * have a 5th value, kl_active, compared exactly; the fixture is made so that in every training
 * pass some latent dimensions are below free_bits and some above, and some t lie above the
 * clamp at 10, none within 1e-3 of it — both branches of max and of the clamp are exercised).
 *
 * Usage: test_vae_torch FIXTURE_DIR [PYTHON]
 *
 * Tolerances. The reference is float64; C is float32. The fixture script runs the same
 * computation in float32 torch and prints its worst error per quantity: that is what a correct
 * float32 implementation looks like, and each tolerance is 10-30x that, while the bugs this
 * test is for (a wrong variance, a missing term, a constant not read from the config, a
 * transposed weight) are orders of magnitude larger. Errors are measured against the scale of
 * the tensor (max |reference| over it), since float32 rounding is relative to the magnitudes
 * summed, not to one element:
 *   forward out, μ, log σ², generate       2e-5 of scale   (float32 torch: <= 8e-7)
 *   BN running statistics                  2e-5 of scale + 1e-7
 *   losses total, residual, dropout        1e-4 relative   (float32 torch: <= 7e-6; C may sum
 *                                                           the 3·S² squares in float)
 *   KL                                     1e-4 relative + 2e-6 absolute: 1 + log σ² − μ² − σ²
 *                                          cancels for small μ, log σ² (after three steps
 *                                          KL ≈ 1e-6, float32 torch off by 3%), each of the
 *                                          z terms carries about one float32 ulp of 1
 *   gradients                              1e-4 of scale   (float32 torch: <= 8e-6). The scale
 *                                          of a conv bias's gradient is at least that of its
 *                                          weight's: with b = S/32 = 1 the zup BN removes any
 *                                          shift of μ common to the batch, so enc_mu.bias's
 *                                          gradient is only the tiny KL term plus rounding
 *                                          noise of the size of the weight gradient's
 *   weights after 3 Adam steps             0.05·lr absolute + 1e-6 relative: Adam moves every
 *                                          weight by about lr per step whatever the gradient's
 *                                          size, so the error is in units of lr (float32 torch:
 *                                          <= 3e-3 lr), and a gradient element as small as
 *                                          its rounding noise can move differently
 *   checkpoint round trip (C ↔ C)          exact
 * The calibrated fixture (cal_k4_s64) against its own float32 torch run (make-vae-fixtures
 * prints it): forward 1.2e-6 of scale, generate 5e-8, BN 4.5e-7, gradients 1.0e-5, weights
 * after 3 steps 2.5e-4 lr; losses: total 2.5e-6 and residual 3.2e-5 relative, the worst at
 * values near 0 (the NLLs are means of terms of both signs, ln σ < 0: step 2's residual NLL
 * is −0.04, step 3's total −0.30), 2.7e-6 absolute; dropout 7e-8, KL 2.9e-3 relative but
 * 3.4e-8 absolute (evaluation, KL 9e-6), kl_active exact. So the tolerances above, except
 * that total and residual_mse of the calibrated variant get 5e-5 absolute on top of 1e-4
 * relative (20x the float32 absolute error), and kl_active must be equal. The fixture can
 * see the variant's own terms: without the clamp its total is 2% and gradients 14% of scale
 * off, without free bits (β 300 there) 2e-4 and 2.5%.
 * The fixtures are chosen (by seed) so that no leaky ReLU input of a training pass lies within
 * 5e-6 of its tensor's RMS of 0: there float32 and float64 can fall on opposite sides of the
 * kink, and the gradient through that value jumps by (1 − leak), which no tolerance above
 * absorbs (scripts/make-vae-fixtures, KINK_MARGIN). */
#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "daemon/nn/safetensors.h"
#include "daemon/vae/vae.h"
#include "tests/unit/check.h"

#define N 3

static const char *const LOSS_NAMES[5] = { "total", "residual_mse", "dropout_mse", "kl", "kl_active" };

typedef struct fixture {
        const char *name;
        char path[4096];
        uint8_t *buf;
        size_t len;
        rsd_st_reader r;
        rsd_vae_config cfg;
} fixture;

/* The worst error of a kind of quantity over the tensors compared, for the summary. */
typedef struct worst {
        const char *kind;
        double ratio;           /* error / tolerance, the largest */
        double err_rel;         /* that tensor's error / its scale */
        char tensor[256];
} worst;

enum { W_FWD, W_BN, W_LOSS, W_GRAD, W_STEP, W_GEN, _W_MAX };
static worst worsts[_W_MAX] = {
        [W_FWD] = { "forward (out, mu, logvar)" }, [W_BN] = { "BN running stats" },
        [W_LOSS] = { "losses" }, [W_GRAD] = { "gradients" }, [W_STEP] = { "weights after 3 Adam steps" },
        [W_GEN] = { "generate" },
};

static int read_file(const char *path, uint8_t **ret, size_t *ret_len) {
        FILE *f = fopen(path, "rbe");
        if (!f)
                return -errno;
        if (fseek(f, 0, SEEK_END) != 0) {
                fclose(f);
                return -EIO;
        }
        long len = ftell(f);
        rewind(f);
        uint8_t *buf = malloc(len > 0 ? (size_t)len : 1);
        if (!buf || fread(buf, 1, (size_t)len, f) != (size_t)len) {
                free(buf);
                fclose(f);
                return -EIO;
        }
        fclose(f);
        *ret = buf;
        *ret_len = (size_t)len;
        return 0;
}

static int64_t numel(const rsd_st_tensor *t) {
        int64_t n = 1;
        for (int i = 0; i < t->ndim; i++)
                n *= t->shape[i];
        return n;
}

/* An F32 tensor of exactly n elements, malloc'd; aborts the test on a fixture error. */
static float *fx_f32(const fixture *fx, const char *name, size_t n) {
        float *out = malloc((n ? n : 1) * sizeof(float));
        int r = out ? rsd_st_read_f32(&fx->r, name, out, n) : -ENOMEM;
        if (r < 0) {
                fprintf(stderr, "%s: tensor %s (%zu floats): %s\n", fx->name, name, n, strerror(-r));
                exit(1);
        }
        return out;
}

static double fx_f64(const fixture *fx, const char *name, size_t i) {
        const rsd_st_tensor *t = rsd_st_find(&fx->r, name);
        if (!t || t->dtype != RSD_ST_F64 || (int64_t)i >= numel(t)) {
                fprintf(stderr, "%s: F64 tensor %s[%zu] missing\n", fx->name, name, i);
                exit(1);
        }
        double d;
        memcpy(&d, t->data + i * sizeof(d), sizeof(d));
        return d;
}

/* The unit of the reported error of W_STEP (lr); others are relative to the scale. */
static double step_unit;

/* max |got − ref| <= rtol·scale + atol with scale = max(max |ref|, scale_min). */
static void compare(const fixture *fx, int kind, const char *name, const float *got, const float *ref, size_t n,
                    double rtol, double atol, double scale_min) {
        double scale = scale_min, err = 0;
        size_t at = 0;
        int nonfinite = 0;
        for (size_t i = 0; i < n; i++)
                scale = fmax(scale, fabs(ref[i]));
        for (size_t i = 0; i < n; i++) {
                if (!isfinite(got[i]))
                        nonfinite++;
                double e = fabs((double)got[i] - ref[i]);
                if (e > err)
                        err = e, at = i;
        }
        double tol = rtol * scale + atol, ratio = nonfinite ? INFINITY : err / tol;
        if (!(ratio <= 1)) {
                fprintf(stderr, "%s: %s: max |C - torch| %.3g at [%zu] (C %.9g, torch %.9g), scale %.3g: %.3g of "
                        "scale, tolerance %.3g%s\n", fx->name, name, err, at, got[at], ref[at], scale,
                        err / fmax(scale, 1e-300), tol, nonfinite ? " (non-finite values)" : "");
                check_failed_count++;
        }
        if (ratio > worsts[kind].ratio || !worsts[kind].tensor[0]) {
                worsts[kind].ratio = ratio;
                worsts[kind].err_rel = kind == W_STEP ? err / step_unit : err / fmax(scale, 1e-300);
                snprintf(worsts[kind].tensor, sizeof(worsts[kind].tensor), "%s %s", fx->name, name);
        }
}

static void compare_tensor(const fixture *fx, int kind, const char *ref_name, const float *got, size_t n,
                           double rtol, double atol, double scale_min) {
        float *ref = fx_f32(fx, ref_name, n);
        compare(fx, kind, ref_name, got, ref, n, rtol, atol, scale_min);
        free(ref);
}

/* Output channels per sample of the fixture's model: 2 (thesis) or 3 (calibrated). */
static size_t out_channels(const fixture *fx) {
        return (size_t)rsd_vae_out_channels(&fx->cfg);
}

/* Losses per row of the fixture's loss tensors: 4, or 5 with kl_active (the calibrated
 * fixture's). "loss." is the forward pass's 0-dim tensors; else a [rows, cols] or [cols] F64. */
static int loss_cols(const fixture *fx, const char *ref_name) {
        if (strcmp(ref_name, "loss.") == 0)
                return rsd_st_find(&fx->r, "loss.kl_active") ? 5 : 4;
        const rsd_st_tensor *t = rsd_st_find(&fx->r, ref_name);
        if (!t || t->ndim < 1 || t->ndim > 2 || (t->shape[t->ndim - 1] != 4 && t->shape[t->ndim - 1] != 5)) {
                fprintf(stderr, "%s: F64 tensor %s missing or not of 4 or 5 losses per row\n", fx->name, ref_name);
                exit(1);
        }
        return (int)t->shape[t->ndim - 1];
}

static void compare_losses(const fixture *fx, const char *what, const rsd_vae_losses *l, const char *ref_name,
                           size_t row) {
        const int cols = loss_cols(fx, ref_name);
        const bool calibrated = fx->cfg.variant == RSD_VAE_CALIBRATED;
        double got[5] = { l->total, l->residual_mse, l->dropout_mse, l->kl, l->kl_active };
        for (int k = 0; k < cols; k++) {
                char nm[64];
                double ref;
                if (strcmp(ref_name, "loss.") == 0) {
                        snprintf(nm, sizeof(nm), "loss.%s", LOSS_NAMES[k]);
                        ref = fx_f64(fx, nm, 0);
                } else
                        ref = fx_f64(fx, ref_name, row * (size_t)cols + (size_t)k);
                /* kl_active is a count: exact. The calibrated NLLs (total, residual) can be near 0. */
                double tol = k == 4 ? 0 : 1e-4 * fabs(ref) + (k == 3 ? 2e-6 : 0) + (calibrated && k <= 1 ? 5e-5 : 0),
                       err = fabs(got[k] - ref);
                char label[96];
                snprintf(label, sizeof(label), "%s %s", what, LOSS_NAMES[k]);
                if (!(err <= tol)) {
                        fprintf(stderr, "%s: %s: C %.9g, torch %.9g (|diff| %.3g, relative %.3g, tolerance %.3g)\n",
                                fx->name, label, got[k], ref, err, err / fmax(fabs(ref), 1e-300), tol);
                        check_failed_count++;
                }
                double ratio = !isfinite(err) ? INFINITY : tol > 0 ? err / tol : err > 0 ? INFINITY : 0;
                if (ratio > worsts[W_LOSS].ratio || !worsts[W_LOSS].tensor[0]) {
                        worsts[W_LOSS].ratio = ratio;
                        worsts[W_LOSS].err_rel = err / fmax(fabs(ref), 1e-300);
                        snprintf(worsts[W_LOSS].tensor, sizeof(worsts[W_LOSS].tensor), "%s %s", fx->name, label);
                }
        }
}

static size_t tensor_numel(const rsd_vae_tensor *t) {
        size_t n = 1;
        for (int i = 0; i < t->ndim; i++)
                n *= (size_t)t->shape[i];
        return n;
}

static bool is_reference_name(const char *name) {
        static const char *const prefixes[] = { "input.", "fwd.", "loss.", "grad.", "bn1.", "train.",
                                                "step.", "step3.", "eval.", "gen." };
        for (size_t i = 0; i < sizeof(prefixes) / sizeof(*prefixes); i++)
                if (strncmp(name, prefixes[i], strlen(prefixes[i])) == 0)
                        return true;
        return false;
}

static bool ends_with(const char *s, const char *suffix) {
        size_t a = strlen(s), b = strlen(suffix);
        return a >= b && strcmp(s + a - b, suffix) == 0;
}

/* The gradient scale floor of a tensor: for a conv bias, its weight's gradient scale. */
static double grad_scale_min(const fixture *fx, const rsd_vae *v, const rsd_vae_tensor *t) {
        if (!ends_with(t->name, "conv.bias") && strcmp(t->name, "enc_mu.bias") != 0 &&
            strcmp(t->name, "enc_logvar.bias") != 0)
                return 0;
        char wname[128], gname[140];
        snprintf(wname, sizeof(wname), "%.*sweight", (int)(strlen(t->name) - 4), t->name);
        const rsd_vae_tensor *w = rsd_vae_tensor_find(v, wname);
        if (!w)
                return 0;
        snprintf(gname, sizeof(gname), "grad.%s", wname);
        size_t n = tensor_numel(w);
        float *g = fx_f32(fx, gname, n);
        double s = 0;
        for (size_t i = 0; i < n; i++)
                s = fmax(s, fabs(g[i]));
        free(g);
        return s;
}

static int fixture_open(fixture *fx, const char *dir, const char *name) {
        char err[256] = "";
        fx->name = name;
        snprintf(fx->path, sizeof(fx->path), "%s/%s.safetensors", dir, name);
        int r = read_file(fx->path, &fx->buf, &fx->len);
        if (r < 0) {
                fprintf(stderr, "%s: %s\n", fx->path, strerror(-r));
                return r;
        }
        r = rsd_st_parse(fx->buf, fx->len, &fx->r, err, sizeof(err));
        if (r < 0) {
                fprintf(stderr, "%s: %s\n", fx->path, err);
                return r;
        }
        char *cfg = rsd_st_metadata(&fx->r, "config");
        char *fmt = rsd_st_metadata(&fx->r, "format");
        CHECK_STR(fmt, "rsd-vae/1");
        r = cfg ? rsd_vae_config_from_json(cfg, &fx->cfg) : -ENOENT;
        free(cfg);
        free(fmt);
        if (r < 0) {
                fprintf(stderr, "%s: config: %s\n", fx->path, strerror(-r));
                return r;
        }
        r = rsd_vae_config_check(&fx->cfg, err, sizeof(err));
        if (r < 0)
                fprintf(stderr, "%s: config: %s\n", fx->path, err);
        return r;
}

static void fixture_close(fixture *fx) {
        rsd_st_reader_done(&fx->r);
        free(fx->buf);
}

static rsd_vae *load(const fixture *fx, unsigned flags) {
        char err[256] = "";
        char *user = NULL;
        rsd_vae *v = NULL;
        int r = rsd_vae_load(fx->path, NULL, N, flags, &v, &user, err, sizeof(err));
        if (r < 0) {
                fprintf(stderr, "%s: rsd_vae_load: %s (%s)\n", fx->name, strerror(-r), err);
                exit(1);
        }
        free(user);
        return v;
}

/* The model's tensors against the fixture's state_dict names, both ways, and the config's
 * parameter count. */
static void check_names(const fixture *fx, const rsd_vae *v) {
        int64_t params = 0;
        for (int i = 0; i < rsd_vae_n_tensors(v); i++) {
                const rsd_vae_tensor *t = rsd_vae_tensor_at(v, i);
                const rsd_st_tensor *s = rsd_st_find(&fx->r, t->name);
                if (!s) {
                        fprintf(stderr, "%s: C tensor %s is not in the PyTorch state_dict\n", fx->name, t->name);
                        check_failed_count++;
                        continue;
                }
                CHECK_INT(s->ndim, t->ndim);
                for (int d = 0; d < t->ndim && d < s->ndim; d++)
                        CHECK_INT(s->shape[d], t->shape[d]);
                if (t->is_param)
                        params += (int64_t)tensor_numel(t);
                CHECK(t->is_param == !(ends_with(t->name, "running_mean") || ends_with(t->name, "running_var")));
        }
        for (int i = 0; i < fx->r.n; i++) {
                const char *name = fx->r.t[i].name;
                if (is_reference_name(name) || ends_with(name, "num_batches_tracked"))
                        continue;
                if (!rsd_vae_tensor_find(v, name)) {
                        fprintf(stderr, "%s: state_dict tensor %s has no C tensor\n", fx->name, name);
                        check_failed_count++;
                }
        }
        CHECK_INT(params, rsd_vae_config_params(&fx->cfg));
}

typedef struct batch {
        float *cond, *target, *eps;
} batch;

static batch batch_read(const fixture *fx, const char *prefix) {
        const size_t s = (size_t)fx->cfg.size;
        char a[64], b[64], c[64];
        snprintf(a, sizeof(a), "%s.cond", prefix);
        snprintf(b, sizeof(b), "%s.target", prefix);
        snprintf(c, sizeof(c), "%s.eps", prefix);
        return (batch){ fx_f32(fx, a, N * 4 * s * s), fx_f32(fx, b, N * 2 * s * s),
                        fx_f32(fx, c, (size_t)N * fx->cfg.z_dim) };
}

static void batch_free(batch *b) {
        free(b->cond);
        free(b->target);
        free(b->eps);
}

/* Forward + backward from the initial weights: outputs, losses, gradients, running stats. */
static void test_forward_backward(const fixture *fx) {
        const size_t s2 = (size_t)fx->cfg.size * fx->cfg.size, nz = (size_t)N * fx->cfg.z_dim;
        const size_t ch = out_channels(fx);
        rsd_vae *v = load(fx, RSD_VAE_TRAINING);
        CHECK_INT(rsd_vae_get_config(v)->variant, fx->cfg.variant);
        check_names(fx, v);
        batch in = batch_read(fx, "input");
        rsd_vae_losses l = {};
        int r = rsd_vae_forward_backward(v, in.cond, in.target, in.eps, N, &l);
        CHECK_INT(r, 0);
        if (r < 0)
                goto out;
        CHECK_INT(rsd_vae_step(v), 0);
        compare_losses(fx, "forward", &l, "loss.", 0);
        compare_tensor(fx, W_FWD, "fwd.out", rsd_vae_last_output(v), N * ch * s2, 2e-5, 0, 0);
        compare_tensor(fx, W_FWD, "fwd.mu", rsd_vae_last_mu(v), nz, 2e-5, 0, 0);
        compare_tensor(fx, W_FWD, "fwd.logvar", rsd_vae_last_logvar(v), nz, 2e-5, 0, 0);
        for (int i = 0; i < rsd_vae_n_tensors(v); i++) {
                const rsd_vae_tensor *t = rsd_vae_tensor_at(v, i);
                char nm[160];
                size_t n = tensor_numel(t);
                if (t->is_param) {
                        CHECK(t->grad != NULL);
                        if (!t->grad)
                                continue;
                        snprintf(nm, sizeof(nm), "grad.%s", t->name);
                        compare_tensor(fx, W_GRAD, nm, t->grad, n, 1e-4, 0, grad_scale_min(fx, v, t));
                        /* no update: the weights are still the initial ones */
                        float *w0 = fx_f32(fx, t->name, n);
                        CHECK(memcmp(w0, t->data, n * sizeof(float)) == 0);
                        free(w0);
                } else {
                        snprintf(nm, sizeof(nm), "bn1.%s", t->name);
                        compare_tensor(fx, W_BN, nm, t->data, n, 2e-5, 1e-7, 0);
                }
        }
out:
        batch_free(&in);
        rsd_vae_free(v);
}

static void compare_step3(const fixture *fx, const rsd_vae *v) {
        step_unit = fx->cfg.lr;
        for (int i = 0; i < rsd_vae_n_tensors(v); i++) {
                const rsd_vae_tensor *t = rsd_vae_tensor_at(v, i);
                char nm[160];
                snprintf(nm, sizeof(nm), "step3.%s", t->name);
                size_t n = tensor_numel(t);
                if (t->is_param) {
                        /* absolute in units of lr, plus float32 rounding of the weight */
                        float *ref = fx_f32(fx, nm, n);
                        double wmax = 0;
                        for (size_t j = 0; j < n; j++)
                                wmax = fmax(wmax, fabs(ref[j]));
                        compare(fx, W_STEP, nm, t->data, ref, n, 0, 0.05 * fx->cfg.lr + 1e-6 * wmax, 0);
                        free(ref);
                } else
                        compare_tensor(fx, W_BN, nm, t->data, n, 2e-5, 1e-7, 0);
        }
}

static void compare_models_exact(const fixture *fx, const char *what, const rsd_vae *a, const rsd_vae *b) {
        CHECK_INT(rsd_vae_n_tensors(a), rsd_vae_n_tensors(b));
        for (int i = 0; i < rsd_vae_n_tensors(a) && i < rsd_vae_n_tensors(b); i++) {
                const rsd_vae_tensor *x = rsd_vae_tensor_at(a, i), *y = rsd_vae_tensor_at(b, i);
                size_t n = tensor_numel(x);
                bool same = strcmp(x->name, y->name) == 0 && n == tensor_numel(y) &&
                            memcmp(x->data, y->data, n * sizeof(float)) == 0;
                if (same && x->adam_m && y->adam_m)
                        same = memcmp(x->adam_m, y->adam_m, n * sizeof(float)) == 0 &&
                               memcmp(x->adam_v, y->adam_v, n * sizeof(float)) == 0;
                if (!same) {
                        fprintf(stderr, "%s: %s: tensor %s differs\n", fx->name, what, x->name);
                        check_failed_count++;
                }
        }
}

/* Three Adam steps, evaluation, generation, the checkpoint round trip and the export. */
static void test_train(const fixture *fx, const char *python) {
        const size_t s2 = (size_t)fx->cfg.size * fx->cfg.size, nz = (size_t)N * fx->cfg.z_dim;
        const size_t ch = out_channels(fx);
        rsd_vae *v = load(fx, RSD_VAE_TRAINING), *v2 = NULL, *g = NULL;
        batch b[3] = { batch_read(fx, "input"), batch_read(fx, "train.1"), batch_read(fx, "train.2") };
        float *gz = fx_f32(fx, "gen.z", nz);
        float *out = calloc(N * ch * s2, sizeof(float)), *out2 = calloc(N * ch * s2, sizeof(float));
        uint8_t *ck = NULL;
        size_t ck_len = 0;
        char err[256] = "";
        int r;

        for (int k = 0; k < 3; k++) {
                rsd_vae_losses l = {};
                r = rsd_vae_train_step(v, b[k].cond, b[k].target, b[k].eps, N, &l);
                CHECK_INT(r, 0);
                char what[32];
                snprintf(what, sizeof(what), "step %d", k + 1);
                compare_losses(fx, what, &l, "step.losses", (size_t)k);
        }
        CHECK_INT(rsd_vae_step(v), 3);
        compare_step3(fx, v);

        rsd_vae_losses le = {};
        r = rsd_vae_eval(v, b[0].cond, b[0].target, b[0].eps, N, &le);
        CHECK_INT(r, 0);
        compare_losses(fx, "eval", &le, "eval.losses", 0);
        compare_step3(fx, v);   /* eval updates nothing, running statistics included */

        r = rsd_vae_generate(v, b[0].cond, gz, N, 0, out);
        CHECK_INT(r, 0);
        compare_tensor(fx, W_GEN, "gen.out", out, N * ch * s2, 2e-5, 0, 0);
        /* generation of one sample is that sample's row of the batch (BN in inference mode) */
        r = rsd_vae_generate(v, b[0].cond + 4 * s2, gz + fx->cfg.z_dim, 1, 0, out2);
        CHECK_INT(r, 0);
        compare(fx, W_GEN, "gen.out[1] alone", out2, out + ch * s2, ch * s2, 2e-5, 0, 0);
        /* z from the seed: reproducible */
        CHECK_INT(rsd_vae_generate(v, b[0].cond, NULL, N, 7, out), 0);
        CHECK_INT(rsd_vae_generate(v, b[0].cond, NULL, N, 7, out2), 0);
        CHECK(memcmp(out, out2, N * ch * s2 * sizeof(float)) == 0);

        /* checkpoint with the optimizer: a resumed model takes the same next step */
        r = rsd_vae_save_mem(v, true, "{\"epoch\":3}", &ck, &ck_len);
        CHECK_INT(r, 0);
        char *user = NULL;
        r = ck ? rsd_vae_load_mem(ck, ck_len, NULL, N, RSD_VAE_TRAINING, &v2, &user, err, sizeof(err)) : -EINVAL;
        if (r < 0)
                fprintf(stderr, "%s: rsd_vae_load_mem: %s (%s)\n", fx->name, strerror(-r), err);
        CHECK_INT(r, 0);
        CHECK_STR(user, "{\"epoch\":3}");
        free(user);
        if (v2) {
                CHECK_INT(rsd_vae_step(v2), 3);
                compare_models_exact(fx, "checkpoint", v, v2);
                rsd_vae_losses l1 = {}, l2 = {};
                CHECK_INT(rsd_vae_train_step(v, b[1].cond, b[1].target, b[1].eps, N, &l1), 0);
                CHECK_INT(rsd_vae_train_step(v2, b[1].cond, b[1].target, b[1].eps, N, &l2), 0);
                CHECK(l1.total == l2.total && l1.kl == l2.kl && l1.kl_active == l2.kl_active);
                compare_models_exact(fx, "resumed step", v, v2);
        }

        /* an inference-only model from the checkpoint generates the same frames */
        if (ck) {
                r = rsd_vae_load_mem(ck, ck_len, NULL, N, 0, &g, NULL, err, sizeof(err));
                if (r < 0)
                        fprintf(stderr, "%s: rsd_vae_load_mem (inference): %s (%s)\n", fx->name, strerror(-r), err);
                CHECK_INT(r, 0);
                if (g) {
                        CHECK_INT(rsd_vae_generate(g, b[0].cond, gz, N, 0, out), 0);
                        float *ref = fx_f32(fx, "gen.out", N * ch * s2);
                        compare(fx, W_GEN, "gen.out (inference-only model)", out, ref, N * ch * s2, 2e-5, 0, 0);
                        free(ref);
                        CHECK(rsd_vae_memory(g) < rsd_vae_memory(v));
                }
        }

        /* the export loads into PyTorch, strict */
        if (python && ck) {
                char tmpl[] = "/tmp/rsd-test-vae-XXXXXX", file[64], cmd[8192];
                const char *src = getenv("RSD_SOURCE_DIR");
                rsd_vae *e = NULL;
                r = rsd_vae_load_mem(ck, ck_len, NULL, N, RSD_VAE_TRAINING, &e, NULL, err, sizeof(err));
                CHECK_INT(r, 0);
                if (!mkdtemp(tmpl) || !e) {
                        CHECK(!"mkdtemp");
                } else {
                        snprintf(file, sizeof(file), "%s/export.safetensors", tmpl);
                        CHECK_INT(rsd_vae_save(e, file, false, NULL), 0);
                        snprintf(cmd, sizeof(cmd), "'%s' '%s/scripts/torch/rsd_vae.py' check-export '%s' '%s' step3. 3",
                                 python, src ? src : ".", file, fx->path);
                        int st = system(cmd);
                        if (st != 0)
                                fprintf(stderr, "%s: %s: exit status %d\n", fx->name, cmd, st);
                        CHECK(st == 0);
                        unlink(file);
                        rmdir(tmpl);
                }
                rsd_vae_free(e);
        }

        free(ck);
        free(gz);
        free(out);
        free(out2);
        for (int k = 0; k < 3; k++)
                batch_free(&b[k]);
        rsd_vae_free(g);
        rsd_vae_free(v2);
        rsd_vae_free(v);
}

int main(int argc, char **argv) {
        static const char *const names[] = { "k8_s32", "k4_s64", "cal_k4_s64" };
        if (argc < 2) {
                fprintf(stderr, "usage: %s FIXTURE_DIR [PYTHON]\n", argv[0]);
                return 2;
        }
        const char *python = argc > 2 && access(argv[2], X_OK) == 0 ? argv[2] : NULL;
        if (python) {
                /* the PyTorch load of the export needs torch (python3-torch); CI machines may not have it */
                char cmd[4200];
                snprintf(cmd, sizeof(cmd), "'%s' -c 'import torch' 2>/dev/null", python);
                if (system(cmd) != 0) {
                        printf("PyTorch is not installed for %s: the strict load of the export is skipped\n", python);
                        python = NULL;
                }
        }
        for (size_t i = 0; i < sizeof(names) / sizeof(*names); i++) {
                fixture fx = {};
                if (fixture_open(&fx, argv[1], names[i]) < 0) {
                        check_failed_count++;
                        continue;
                }
                test_forward_backward(&fx);
                test_train(&fx, python);
                fixture_close(&fx);
        }
        for (int k = 0; k < _W_MAX; k++)
                printf("worst %-28s %.3g of tolerance (%.3g %s) at %s\n", worsts[k].kind, worsts[k].ratio,
                       worsts[k].err_rel, k == W_LOSS ? "relative" : k == W_STEP ? "lr" : "of scale",
                       worsts[k].tensor);
        return check_report("vae_torch");
}
