/* The VAE model (daemon/vae/vae.h) on a tiny config: whole-model finite-difference gradients
 * from every layer, training reduces the loss, generation, files (round trips, resumed Adam,
 * corruption), config checks and memory. The comparison with PyTorch is test_vae_torch. */
#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "common/util.h"
#include "daemon/vae/vae.h"
#include "tests/unit/check.h"

#define N 4
#define S 64

static void tiny_config(rsd_vae_config *c) {
        rsd_vae_config_default(c, S);
        c->kernel = 4;
        c->z_dim = 4;
        int enc[5] = { 3, 4, 4, 4, 4 }, up[3] = { 4, 4, 3 };
        memcpy(c->enc, enc, sizeof(enc));
        memcpy(c->up, up, sizeof(up));
        c->head = 3;
}

typedef struct batch {
        float cond[N * 4 * S * S], target[N * 2 * S * S], eps[N * 4];
} batch;

static void make_batch(batch *b, uint64_t seed) {
        rsd_rng r;
        rsd_rng_seed(&r, seed);
        for (size_t i = 0; i < RSD_ARRAY_SIZE(b->cond); i++)
                b->cond[i] = (float)(2 * rsd_rng_uniform(&r) - 1);
        for (int n = 0; n < N; n++)
                for (int p = 0; p < S * S; p++) {
                        int y = p / S, x = p % S;
                        /* structure the network can learn: a ramp in the residual, dropout on a band */
                        b->target[(2 * n) * S * S + p] = (float)(0.3 * sin(0.2 * x + n) + 0.05 * rsd_rng_gauss(&r));
                        b->target[(2 * n + 1) * S * S + p] = (x + y + 4 * n) % 11 < 3 ? 0.9f : -0.9f;
                }
        for (size_t i = 0; i < RSD_ARRAY_SIZE(b->eps); i++)
                b->eps[i] = (float)rsd_rng_gauss(&r);
}

static size_t numel(const rsd_vae_tensor *t) {
        size_t n = 1;
        for (int d = 0; d < t->ndim; d++)
                n *= (size_t)t->shape[d];
        return n;
}

static double loss_at(rsd_vae *v, const batch *b) {
        rsd_vae_losses l;
        CHECK_INT(rsd_vae_forward_backward(v, b->cond, b->target, b->eps, N, &l), 0);
        return l.total;
}

/* Whole model, BN in training mode (the loss is a function of the batch; FD on the same
 * batch). Size 64 and batch 4 so the deepest BN normalises 16 values, not 3, which keeps the
 * loss close to linear over the step. Per parameter tensor: the derivative along g/|g| with a
 * step of 3e-4 of the tensor's norm, against |g|; and the largest-gradient element, h = 1e-3.
 * Float rounding of the loss (~1e-7) over 2h leaves ~1e-4 absolute; the O(h²) curvature and
 * leaky ReLU kinks crossed by the step add a little: tolerance 3% relative + 2e-3. */
static void test_gradients(void) {
        rsd_vae_config c;
        tiny_config(&c);
        c.lambda = 1;
        rsd_vae *v;
        CHECK_INT(rsd_vae_new(&c, N, RSD_VAE_TRAINING, 1, &v), 0);
        batch *b = malloc(sizeof(*b));
        make_batch(b, 2);
        loss_at(v, b);
        int nt = rsd_vae_n_tensors(v), checked = 0;
        for (int i = 0; i < nt; i++) {
                const rsd_vae_tensor *t = rsd_vae_tensor_at(v, i);
                if (!t->is_param)
                        continue;
                CHECK(t->grad != NULL);
                loss_at(v, b);  /* the gradient at the unperturbed point */
                size_t n = numel(t);
                float *g = malloc(sizeof(float) * n), *keep = malloc(sizeof(float) * n);
                memcpy(g, t->grad, sizeof(float) * n);
                memcpy(keep, t->data, sizeof(float) * n);
                double gn = 0, wn = 0;
                size_t imax = 0;
                for (size_t k = 0; k < n; k++) {
                        gn += (double)g[k] * g[k];
                        wn += (double)keep[k] * keep[k];
                        if (fabs(g[k]) > fabs(g[imax]))
                                imax = k;
                }
                gn = sqrt(gn);
                wn = sqrt(wn);
                /* Along g/|g| by 3e-4 of the tensor's norm: the directional derivative is |g|. */
                double eps = 3e-4 * fmax(wn, 0.1);
                for (size_t k = 0; k < n; k++)
                        t->data[k] = (float)(keep[k] + eps * g[k] / gn);
                double lp = loss_at(v, b);
                for (size_t k = 0; k < n; k++)
                        t->data[k] = (float)(keep[k] - eps * g[k] / gn);
                double lm = loss_at(v, b);
                memcpy(t->data, keep, sizeof(float) * n);
                double fd = (lp - lm) / (2 * eps);
                if (!(fabs(fd - gn) <= 0.03 * gn + 2e-3)) {
                        fprintf(stderr, "%s: directional FD %.6g, backward |g| %.6g\n", t->name, fd, gn);
                        check_failed_count++;
                }
                const float h = 1e-3f;
                t->data[imax] = keep[imax] + h;
                lp = loss_at(v, b);
                t->data[imax] = keep[imax] - h;
                lm = loss_at(v, b);
                t->data[imax] = keep[imax];
                fd = (lp - lm) / (2 * h);
                if (!(fabs(fd - g[imax]) <= 0.03 * fabs(g[imax]) + 2e-3)) {
                        fprintf(stderr, "%s[%zu]: FD %.6g, backward %.6g\n", t->name, imax, fd, g[imax]);
                        check_failed_count++;
                }
                checked++;
                free(g);
                free(keep);
        }
        CHECK(checked >= 40);   /* every layer: 20 convs, 16 BNs (×2), 4 biases */
        rsd_vae_free(v);
        free(b);
}

static void test_train(void) {
        rsd_vae_config c;
        tiny_config(&c);
        c.lr = 2e-3f;
        rsd_vae *v;
        CHECK_INT(rsd_vae_new(&c, N, RSD_VAE_TRAINING, 3, &v), 0);
        batch *b = malloc(sizeof(*b));
        make_batch(b, 4);
        rsd_vae_losses first, l;
        CHECK_INT(rsd_vae_eval(v, b->cond, b->target, b->eps, N, &first), 0);
        for (int i = 0; i < 50; i++)
                CHECK_INT(rsd_vae_train_step(v, b->cond, b->target, NULL, N, &l), 0);
        rsd_vae_losses last;
        CHECK_INT(rsd_vae_train_step(v, b->cond, b->target, b->eps, N, &last), 0);
        CHECK_INT(rsd_vae_step(v), 51);
        printf("train: loss %.4f → %.4f (residual %.4f → %.4f, dropout %.4f → %.4f)\n", first.total, last.total,
               first.residual_mse, last.residual_mse, first.dropout_mse, last.dropout_mse);
        CHECK(last.total < 0.5 * first.total);
        CHECK(isfinite(last.kl) && last.kl >= 0);
        const rsd_vae_tensor *nb = rsd_vae_tensor_find(v, "enc.0.bn.running_var");
        CHECK(nb && !nb->is_param && nb->grad == NULL);
        /* misuse */
        CHECK_INT(rsd_vae_train_step(v, b->cond, b->target, NULL, N + 1, &l), -EINVAL);
        CHECK_INT(rsd_vae_train_step(v, b->cond, b->target, NULL, 0, &l), -EINVAL);
        rsd_vae_free(v);
        free(b);
}

static void test_generate(void) {
        rsd_vae_config c;
        tiny_config(&c);
        rsd_vae *v;
        CHECK_INT(rsd_vae_new(&c, N, RSD_VAE_TRAINING, 5, &v), 0);
        batch *b = malloc(sizeof(*b));
        make_batch(b, 6);
        for (int i = 0; i < 3; i++)
                CHECK_INT(rsd_vae_train_step(v, b->cond, b->target, NULL, N, NULL), 0);
        size_t no = (size_t)N * 2 * S * S;
        float *o1 = malloc(sizeof(float) * no), *o2 = malloc(sizeof(float) * no), *o3 = malloc(sizeof(float) * no);
        CHECK_INT(rsd_vae_generate(v, b->cond, NULL, N, 7, o1), 0);
        CHECK_INT(rsd_vae_generate(v, b->cond, NULL, N, 8, o2), 0);
        CHECK_INT(rsd_vae_eval(v, b->cond, b->target, NULL, N, NULL), 0);
        CHECK_INT(rsd_vae_generate(v, b->cond, NULL, N, 7, o3), 0);
        CHECK(memcmp(o1, o3, sizeof(float) * no) == 0);
        CHECK(memcmp(o1, o2, sizeof(float) * no) != 0);
        bool in_range = true;
        for (size_t i = 0; i < no; i++)
                in_range = in_range && o1[i] >= -1 && o1[i] <= 1;
        CHECK(in_range);
        /* One sample alone is that sample's row (BN in inference mode does not mix samples). */
        float z[N * 4];
        for (int i = 0; i < N * 4; i++)
                z[i] = 0.1f * i;
        CHECK_INT(rsd_vae_generate(v, b->cond, z, N, 0, o1), 0);
        CHECK_INT(rsd_vae_generate(v, b->cond + 4 * S * S, z + 4, 1, 0, o2), 0);
        double worst = 0;
        for (size_t i = 0; i < 2 * S * S; i++)
                worst = fmax(worst, fabs(o2[i] - o1[2 * S * S + i]));
        CHECK(worst < 1e-6);
        CHECK_INT(rsd_vae_generate(v, b->cond, NULL, N + 1, 0, o1), -EINVAL);
        rsd_vae_free(v);
        free(b), free(o1), free(o2), free(o3);
}

static bool same_tensors(const rsd_vae *a, const rsd_vae *b, bool optimizer) {
        if (rsd_vae_n_tensors(a) != rsd_vae_n_tensors(b))
                return false;
        for (int i = 0; i < rsd_vae_n_tensors(a); i++) {
                const rsd_vae_tensor *x = rsd_vae_tensor_at(a, i), *y = rsd_vae_tensor_find(b, x->name);
                if (!y || numel(x) != numel(y) || memcmp(x->data, y->data, sizeof(float) * numel(x)))
                        return false;
                if (optimizer && x->is_param &&
                    (memcmp(x->adam_m, y->adam_m, sizeof(float) * numel(x)) ||
                     memcmp(x->adam_v, y->adam_v, sizeof(float) * numel(x))))
                        return false;
        }
        return true;
}

static void test_files(void) {
        rsd_vae_config c;
        tiny_config(&c);
        batch *b = malloc(sizeof(*b));
        make_batch(b, 8);
        char err[256] = "";
        rsd_vae *a, *ref;
        /* Adam resumes identically: 6 steps straight == 3, save, load, 3 (ε from the model's
         * generator, whose state the checkpoint keeps). */
        CHECK_INT(rsd_vae_new(&c, N, RSD_VAE_TRAINING, 9, &ref), 0);
        CHECK_INT(rsd_vae_new(&c, N, RSD_VAE_TRAINING, 9, &a), 0);
        rsd_vae_losses lr = { 0 }, la = { 0 };
        for (int i = 0; i < 6; i++)
                CHECK_INT(rsd_vae_train_step(ref, b->cond, b->target, NULL, N, &lr), 0);
        for (int i = 0; i < 3; i++)
                CHECK_INT(rsd_vae_train_step(a, b->cond, b->target, NULL, N, &la), 0);
        char path[] = "/tmp/rsd-test-vae-XXXXXX";
        CHECK(mkdtemp(path) != NULL);
        char file[300];
        snprintf(file, sizeof(file), "%s/ck.safetensors", path);
        CHECK_INT(rsd_vae_save(a, file, true, "{\"epoch\":1}"), 0);
        rsd_vae *a2 = NULL;
        char *user = NULL;
        CHECK_INT(rsd_vae_load(file, NULL, N, RSD_VAE_TRAINING, &a2, &user, err, sizeof(err)), 0);
        CHECK_STR(user, "{\"epoch\":1}");
        free(user);
        if (a2) {
                CHECK(same_tensors(a, a2, true));
                CHECK_INT(rsd_vae_step(a2), 3);
                for (int i = 0; i < 3; i++)
                        CHECK_INT(rsd_vae_train_step(a2, b->cond, b->target, NULL, N, &la), 0);
                CHECK(same_tensors(ref, a2, true));
                CHECK(la.total == lr.total);
                CHECK_INT(rsd_vae_step(a2), 6);
        }
        /* Without the optimizer, in memory, into an inference-only model: same frames, bit for bit. */
        uint8_t *buf = NULL;
        size_t len = 0;
        CHECK_INT(rsd_vae_save_mem(ref, false, NULL, &buf, &len), 0);
        rsd_vae *g = NULL;
        CHECK_INT(rsd_vae_load_mem(buf, len, NULL, N, 0, &g, &user, err, sizeof(err)), 0);
        CHECK(user == NULL);
        size_t no = (size_t)N * 2 * S * S;
        float *o1 = malloc(sizeof(float) * no), *o2 = malloc(sizeof(float) * no);
        if (g) {
                CHECK_INT(rsd_vae_generate(ref, b->cond, NULL, N, 11, o1), 0);
                CHECK_INT(rsd_vae_generate(g, b->cond, NULL, N, 11, o2), 0);
                CHECK(memcmp(o1, o2, sizeof(float) * no) == 0);
                CHECK_INT(rsd_vae_step(g), 6);
                CHECK_INT(rsd_vae_train_step(g, b->cond, b->target, NULL, N, NULL), -EINVAL);
                CHECK_INT(rsd_vae_eval(g, b->cond, b->target, NULL, N, NULL), -EINVAL);
                CHECK_INT(rsd_vae_save_mem(g, true, NULL, &(uint8_t *){ NULL }, &(size_t){ 0 }), -EINVAL);
        }
        /* A training model from an export: weights and statistics, fresh Adam at step 0. */
        rsd_vae *t = NULL;
        CHECK_INT(rsd_vae_load_mem(buf, len, NULL, N, RSD_VAE_TRAINING, &t, NULL, err, sizeof(err)), 0);
        if (t) {
                CHECK(same_tensors(ref, t, false));
                CHECK_INT(rsd_vae_step(t), 0);
        }
        /* Truncated anywhere, or a flipped byte in the header or the data: -EBADMSG and a sentence. */
        bool all = true;
        size_t cuts[] = { 0, 7, 8, 20, len / 2, len - 1 };
        for (size_t i = 0; i < RSD_ARRAY_SIZE(cuts); i++) {
                rsd_vae *x = NULL;
                err[0] = 0;
                int r = rsd_vae_load_mem(buf, cuts[i], NULL, N, 0, &x, NULL, err, sizeof(err));
                if (r != -EBADMSG || !err[0] || x) {
                        fprintf(stderr, "truncated at %zu: %d (%s)\n", cuts[i], r, err);
                        all = false;
                }
        }
        CHECK(all);
        uint8_t *bad = malloc(len);
        size_t flips[] = { 8, len - 5, len / 2 };
        for (size_t i = 0; i < RSD_ARRAY_SIZE(flips); i++) {
                memcpy(bad, buf, len);
                bad[flips[i]] ^= 0x41;
                rsd_vae *x = NULL;
                err[0] = 0;
                int r = rsd_vae_load_mem(bad, len, NULL, N, 0, &x, NULL, err, sizeof(err));
                if (r != -EBADMSG || !err[0] || x)
                        fprintf(stderr, "flipped byte %zu: %d (%s)\n", flips[i], r, err);
                CHECK_INT(r, -EBADMSG);
                CHECK(err[0] != 0);
        }
        /* A different config's shapes: a sentence naming the tensor. */
        rsd_vae_config other = c;
        other.enc[0] = 5;
        rsd_vae *x = NULL;
        err[0] = 0;
        CHECK_INT(rsd_vae_load_mem(buf, len, &other, N, 0, &x, NULL, err, sizeof(err)), -EINVAL);
        CHECK(strstr(err, "cond.0") != NULL);
        unlink(file);
        rmdir(path);
        rsd_vae_free(a), rsd_vae_free(a2), rsd_vae_free(ref), rsd_vae_free(g), rsd_vae_free(t);
        free(buf), free(bad), free(o1), free(o2), free(b);
}

static void test_config(void) {
        rsd_vae_config c, d;
        char err[200];
        rsd_vae_config_default(&c, 256);
        CHECK_INT(rsd_vae_config_check(&c, err, sizeof(err)), 0);
        CHECK(c.size == 256 && c.kernel == 8 && c.z_dim == 100 && c.enc[3] == 256 && c.up[2] == 64 && c.head == 32);
        /* the parameter count of vae.h's architecture at the defaults, by hand */
        int64_t k2 = 64, p = 0;
        int enc[5] = { 32, 64, 128, 256, 256 };
        for (int i = 0; i < 5; i++)
                p += (int64_t)((i ? enc[i - 1] : 2) + (i ? enc[i - 1] : 4)) * enc[i] * k2 + 4 * enc[i];
        p += 2 * ((int64_t)256 * 100 * 64 + 100) + (int64_t)100 * 256 * 64 + 2 * 256;
        p += (int64_t)512 * 256 * k2 + 512 + (int64_t)256 * 128 * k2 + 256 + (int64_t)128 * 64 * k2 + 128;
        p += 2 * ((int64_t)64 * 32 * k2 + 64 + 32 * k2 + 1);
        CHECK_INT(rsd_vae_config_params(&c), p);
        char *j = rsd_vae_config_to_json(&c);
        CHECK(j != NULL);
        memset(&d, 0, sizeof(d));
        CHECK_INT(rsd_vae_config_from_json(j, &d), 0);
        CHECK(memcmp(&c, &d, sizeof(c)) == 0);
        free(j);
        CHECK_INT(rsd_vae_config_from_json("{\"size\": 64, \"lr\": 0.001}", &d), 0);
        CHECK(d.size == 64 && d.lr == 0.001f && d.z_dim == 100);
        CHECK_INT(rsd_vae_config_from_json("[1]", &d), -EINVAL);
        CHECK_INT(rsd_vae_config_from_json("{\"enc\": [1, 2]}", &d), -EINVAL);

        const char *bad[] = { "size 48", "size 0", "kernel 3", "kernel 0", "enc 0", "up 0", "head 0", "z_dim 0",
                              "lambda < 0", "beta NaN", "lr 0", "beta1 1", "adam_eps 0", "bn_momentum 2", "bn_eps 0",
                              "leak -1" };
        for (size_t i = 0; i < RSD_ARRAY_SIZE(bad); i++) {
                rsd_vae_config_default(&d, 64);
                switch (i) {
                case 0: d.size = 48; break;
                case 1: d.size = 0; break;
                case 2: d.kernel = 3; break;
                case 3: d.kernel = 0; break;
                case 4: d.enc[2] = 0; break;
                case 5: d.up[1] = 0; break;
                case 6: d.head = 0; break;
                case 7: d.z_dim = 0; break;
                case 8: d.lambda = -1; break;
                case 9: d.beta = NAN; break;
                case 10: d.lr = 0; break;
                case 11: d.beta1 = 1; break;
                case 12: d.adam_eps = 0; break;
                case 13: d.bn_momentum = 2; break;
                case 14: d.bn_eps = 0; break;
                case 15: d.leak = -1; break;
                }
                err[0] = 0;
                int r = rsd_vae_config_check(&d, err, sizeof(err));
                if (r != -EINVAL || !err[0])
                        fprintf(stderr, "config %s: accepted\n", bad[i]);
                CHECK_INT(r, -EINVAL);
                rsd_vae *v = NULL;
                CHECK_INT(rsd_vae_new(&d, 1, 0, 0, &v), -EINVAL);
        }
}

static void test_memory_and_names(void) {
        rsd_vae_config c;
        tiny_config(&c);
        rsd_vae *t, *g;
        CHECK_INT(rsd_vae_new(&c, N, RSD_VAE_TRAINING, 1, &t), 0);
        CHECK_INT(rsd_vae_new(&c, N, 0, 1, &g), 0);
        printf("memory: %zu bytes training, %zu inference\n", rsd_vae_memory(t), rsd_vae_memory(g));
        CHECK(rsd_vae_memory(g) < rsd_vae_memory(t) / 2);
        CHECK_INT(rsd_vae_batch(t), N);
        CHECK(rsd_vae_get_config(t)->size == S);
        int64_t params = 0;
        for (int i = 0; i < rsd_vae_n_tensors(t); i++) {
                const rsd_vae_tensor *x = rsd_vae_tensor_at(t, i);
                if (x->is_param)
                        params += (int64_t)numel(x);
        }
        CHECK_INT(params, rsd_vae_config_params(&c));
        /* Parameters first, then running statistics. */
        bool order = true, seen_stat = false;
        for (int i = 0; i < rsd_vae_n_tensors(t); i++) {
                bool p = rsd_vae_tensor_at(t, i)->is_param;
                order = order && !(p && seen_stat);
                seen_stat = seen_stat || !p;
        }
        CHECK(order);
        const rsd_vae_tensor *w = rsd_vae_tensor_find(t, "enc.0.conv.weight");
        CHECK(w && w->ndim == 4 && w->shape[0] == 3 && w->shape[1] == 2 && w->shape[2] == 4 && w->shape[3] == 4);
        w = rsd_vae_tensor_find(t, "zup.conv.weight");   /* convT: [in, out, k, k], k = b = S/32 */
        CHECK(w && w->shape[0] == 4 && w->shape[1] == 4 && w->shape[2] == S / 32);
        w = rsd_vae_tensor_find(t, "up.0.conv.weight");
        CHECK(w && w->shape[0] == 8 && w->shape[1] == 4);
        CHECK(rsd_vae_tensor_find(t, "enc_mu.bias") && rsd_vae_tensor_find(t, "res.1.conv.bias") &&
              rsd_vae_tensor_find(t, "drop.0.bn.running_mean"));
        CHECK(rsd_vae_tensor_find(g, "enc.0.conv.weight") == NULL);     /* decoder only */
        CHECK(rsd_vae_tensor_find(g, "cond.0.conv.weight") != NULL);
        /* DCGAN init: BN weight ≈ N(1, 0.02), conv weights ≈ N(0, 0.02), biases 0; from the seed */
        const rsd_vae_tensor *bw = rsd_vae_tensor_find(t, "up.2.bn.weight"), *cw = rsd_vae_tensor_find(t, "up.0.conv.weight");
        CHECK(fabsf(bw->data[0] - 1) < 0.1f && fabsf(cw->data[0]) < 0.1f && rsd_vae_tensor_find(t, "enc_mu.bias")->data[0] == 0);
        /* except enc_logvar, which starts at 0 (log σ² = 0) */
        const rsd_vae_tensor *lw = rsd_vae_tensor_find(t, "enc_logvar.weight");
        bool lw_zero = lw != NULL;
        for (size_t i = 0; lw && i < numel(lw); i++)
                lw_zero &= lw->data[i] == 0;
        CHECK(lw_zero && rsd_vae_tensor_find(t, "enc_logvar.bias")->data[0] == 0);
        /* the same seed gives the same decoder weights with or without TRAINING */
        CHECK(memcmp(rsd_vae_tensor_find(g, "up.0.conv.weight")->data, cw->data, sizeof(float) * numel(cw)) == 0);
        rsd_vae_free(t);
        rsd_vae_free(g);
        rsd_vae_free(NULL);
}

int main(void) {
        test_config();
        test_memory_and_names();
        test_gradients();
        test_train();
        test_generate();
        test_files();
        return check_report("vae");
}
