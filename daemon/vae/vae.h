/* The conditional VAE noise generator of the thesis (§4.2–4.3), on daemon/nn.
 *
 * Architecture (size S, kernel k = 8, b = S/32, widths from rsd_vae_config):
 *   encoder  (input: target, 2×S×S: residual, dropout)
 *     enc.i   i = 0..4: conv k×k stride 2 pad k/2−1 (no bias) → BN → leaky ReLU   S → S/32
 *     enc_mu, enc_logvar: conv b×b stride 1 pad 0 (bias), linear        → z_dim×1×1 each
 *   reparameterization: z = μ + exp(½ log σ²)·ε, ε ~ N(0, I)
 *   decoder
 *     zup     convT b×b stride 1 pad 0 (no bias) z_dim → enc[4], → BN → leaky ReLU   1 → b
 *     cond.i  i = 0..4: as enc.i on the 4-channel RGB-D condition (4 → enc[0] → … → enc[4])
 *     concat  [zup, cond.4] along channels (2·enc[4] channels, b×b)
 *     up.i    i = 0..2: convT k×k stride 2 pad k/2−1 (no bias) → BN → leaky ReLU   b → 8b
 *     res.0, drop.0: convT k×k s2 (no bias) up[2] → head, → BN → leaky ReLU         8b → 16b
 *     res.1, drop.1: convT k×k s2 (bias) head → 1, → tanh                           16b → S
 *   output: 2×S×S, channel 0 residual (res head), channel 1 dropout (drop head).
 * Leaky ReLU slope 0.2. BN: batch statistics in training (biased variance for normalising,
 * unbiased for the running average, momentum 0.1, eps 1e-5 — PyTorch's BatchNorm2d), running
 * averages in inference. Parameter names and shapes are PyTorch's state_dict of the module in
 * scripts/torch/rsd_vae.py: conv weight [out, in, k, k], convT weight [in, out, k, k], BN
 * weight/bias/running_mean/running_var/num_batches_tracked.
 *
 * Loss of a batch of n (means over all n·S·S values of a channel):
 *   total = λ·MSE(residual) + MSE(dropout) + β·KL/(2·S²),
 *   KL = (1/n) Σ_samples Σ_j −½(1 + log σ²_j − μ_j² − σ²_j)   (nats per sample)
 * β = 1 is the per-output-value ELBO of a Gaussian decoder with variance ½ in these units.
 * Adam (Kingma & Ba) with bias correction, lr 2e-4, β1 0.5 (DCGAN, Radford et al.), β2 0.999,
 * eps 1e-8, no weight decay.
 *
 * Variant "calibrated" (rsd_vae_config.variant = RSD_VAE_CALIBRATED; the default for new
 * training jobs). The thesis's heads estimate conditional means (MSE on a soft dropout label,
 * thresholded at 0 when generating; a residual whose spread is only what z carries), so the
 * generated noise is not the camera's. Here the decoder outputs a per-pixel distribution:
 *   res.1   convT k×k s2 (bias) head → 2, no activation: channel 0 μ (residual mean, target
 *           units), channel 1 t (log-σ offset); drop.1 as before but no activation: ℓ (logit).
 *   output: 3×S×S: μ, t, ℓ.
 * Loss of a batch of n (S² values per channel; y = 1 where target channel 1 > 0, i.e. the
 * soft dropout label thresholded at 0; m = 1 − y; r = target channel 0):
 *   ln σ = ln sigma0 + clamp(t, −10, 10)    (gradient 0 outside the clamp; sigma0 = 1e-3,
 *                                            1 cm in the target's 10 m units, so t starts near
 *                                            the data's scale instead of 7 nats away)
 *   g    = m·(½((r − μ)/σ)² + ln σ + ½ ln 2π)            Gaussian NLL of valid pixels
 *   c    = softplus(ℓ) − y·ℓ                              Bernoulli NLL (BCE with logits)
 *   KL_j = (1/n) Σ_samples −½(1 + log σ²_j − μ_j² − σ²_j)  per latent dimension j
 *   total = (1/(n·S²)) Σ (c + g) + β · Σ_j max(KL_j, free_bits) / S²
 * i.e. the per-value ELBO of a Bernoulli × Gaussian decoder, with free bits (Kingma et al.
 * 2016): a dimension whose batch KL is below free_bits gets no KL gradient, so the latent is
 * not pushed to collapse. Reported: residual_mse → the mean g over valid pixels (nats),
 * dropout_mse → the mean c (nats), kl = Σ_j KL_j, kl_active = dimensions with KL_j ≥ 0.01.
 * Generation (daemon/vae/vae_gen.h) draws per pixel at the camera's resolution: ℓ, ln σ and μ
 * are resized bilinearly, dropout ~ Bernoulli(sigmoid(ℓ)), residual ~ N(μ, σ²), no median.
 *
 * Data conventions (the caller prepares them, daemon/vae/vae_data.c): NCHW float32 in
 * [−1, 1]. Condition: R, G, B (value/127.5 − 1) and depth (2·clip(d/10 m, 0, 1) − 1).
 * Target: residual (measured − GT)/10 m clipped to [−1, 1], 0 at dropout; dropout +1 where
 * the pixel dropped out, −1 where valid (soft labels: the caller perturbs them).
 *
 * Memory: parameters, gradients, Adam moments and activations live in arenas allocated once
 * at rsd_vae_new for its batch size; no allocation per step. Not thread-safe: one caller at a
 * time per model. Functions return 0 or a negative errno. */
#pragma once
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define RSD_VAE_LEVELS 5

typedef enum rsd_vae_variant {
        RSD_VAE_THESIS = 0,     /* the thesis's network and loss, unchanged (the reference) */
        RSD_VAE_CALIBRATED = 1, /* per-pixel Bernoulli × Gaussian heads, ELBO with free bits */
} rsd_vae_variant;

/* "thesis" / "calibrated"; NULL or -EINVAL for anything else. */
const char *rsd_vae_variant_to_string(rsd_vae_variant v);
int rsd_vae_variant_from_string(const char *s, rsd_vae_variant *ret);

typedef struct rsd_vae_config {
        rsd_vae_variant variant;/* RSD_VAE_THESIS in rsd_vae_config_default (files without
                                 * the key are thesis models) */
        float free_bits;        /* nats per latent dimension (calibrated only), 0.05 */
        float sigma0;           /* σ at t = 0, target units (calibrated only), 1e-3 */
        int size;               /* S: network input H = W, a multiple of 32; 256 */
        int kernel;             /* k of the strided layers, even, >= 2; 8 */
        int z_dim;              /* 100 */
        int enc[RSD_VAE_LEVELS];/* encoder (and condition stream) widths; 32 64 128 256 256 */
        int up[3];              /* decoder up-sampling widths; 256 128 64 */
        int head;               /* width of each head's first layer; 32 */
        float lambda;           /* residual weight, 100 (thesis eq. 4.1) */
        float beta;             /* KL weight, 1 */
        float lr, beta1, beta2, adam_eps;       /* 2e-4, 0.5, 0.999, 1e-8 */
        float bn_momentum, bn_eps;              /* 0.1, 1e-5 */
        float leak;             /* 0.2 */
} rsd_vae_config;

/* Defaults above at input size `size`. */
void rsd_vae_config_default(rsd_vae_config *c, int size);
/* -EINVAL with a sentence in err. */
int rsd_vae_config_check(const rsd_vae_config *c, char *err, size_t errlen);
/* Parameter count (weights, biases, BN affine; not running statistics). */
int64_t rsd_vae_config_params(const rsd_vae_config *c);

typedef struct rsd_vae rsd_vae;

enum {
        RSD_VAE_TRAINING = 1 << 0,      /* gradients, Adam state, encoder activations */
};

/* A model for batches of up to `batch` samples. Weights initialised as DCGAN: conv and convT
 * weights N(0, 0.02), BN weight N(1, 0.02), BN bias and conv biases 0; from `seed`, which
 * also seeds the model's ε / z generator. One deviation: enc_logvar's weight (and bias) start
 * at 0, so log σ² = 0 for every input. Its fan-in is enc[4]·b² (16384 at 256): N(0, 0.02)
 * gives |log σ²| up to ~7 before the first step, Adam's first step moves every weight by
 * ~lr and takes it past 25, and KL (through σ² = e^{log σ²}) to 1e9 — on simulated scenes as
 * on random data. The PyTorch fixtures carry their own initial weights. Without RSD_VAE_TRAINING only the decoder's
 * inference path is usable (rsd_vae_generate), and only its memory is allocated. */
int rsd_vae_new(const rsd_vae_config *c, int batch, unsigned flags, uint64_t seed, rsd_vae **ret);
void rsd_vae_free(rsd_vae *v);  /* NULL-safe */
const rsd_vae_config *rsd_vae_get_config(const rsd_vae *v);
int rsd_vae_batch(const rsd_vae *v);
/* Bytes of the arenas (parameters, gradients, optimizer, activations, scratch). */
size_t rsd_vae_memory(const rsd_vae *v);
int64_t rsd_vae_step(const rsd_vae *v);        /* Adam steps taken */

typedef struct rsd_vae_losses {
        double total, residual_mse, dropout_mse, kl;    /* calibrated: residual_mse and
                                                         * dropout_mse hold the NLLs above */
        int kl_active;          /* latent dimensions with batch KL >= 0.01 nats */
} rsd_vae_losses;

/* One training step on n <= batch samples: forward (BN on batch statistics, running averages
 * updated), loss, backward, Adam update. cond n×4×S×S, target n×2×S×S. eps n×z_dim standard
 * normal draws, or NULL to draw them from the model's generator. -EINVAL (n, no TRAINING). */
int rsd_vae_train_step(rsd_vae *v, const float *cond, const float *target, const float *eps, int n,
                       rsd_vae_losses *out);
/* The same loss without updating anything: BN in inference mode (running averages), ε as for
 * train_step. For validation. */
int rsd_vae_eval(rsd_vae *v, const float *cond, const float *target, const float *eps, int n,
                 rsd_vae_losses *out);
/* Forward + backward only, in training mode (BN batch statistics, running averages updated),
 * no Adam update; gradients left in the model (rsd_vae_grad). For tests. */
int rsd_vae_forward_backward(rsd_vae *v, const float *cond, const float *target, const float *eps, int n,
                             rsd_vae_losses *out);

/* Channels of the output per sample: 2 (thesis) or 3 (calibrated). */
int rsd_vae_out_channels(const rsd_vae_config *c);
/* Decoder only, BN inference mode: out (n×C×S×S, C = rsd_vae_out_channels) from the condition and z
 * (n×z_dim; NULL: drawn from N(0, I) with `seed`, so a seed gives the same frames). */
int rsd_vae_generate(rsd_vae *v, const float *cond, const float *z, int n, uint64_t seed, float *out);

/* Named tensors of the model, in a fixed order (parameters first, then BN running statistics;
 * num_batches_tracked is exported but not a tensor here). For save/load and tests. */
typedef struct rsd_vae_tensor {
        const char *name;       /* PyTorch state_dict name, e.g. "enc.0.conv.weight" */
        int ndim;
        int64_t shape[4];
        float *data;            /* the live values */
        float *grad;            /* NULL for running statistics or without TRAINING */
        float *adam_m, *adam_v; /* NULL as grad */
        bool is_param;
} rsd_vae_tensor;
int rsd_vae_n_tensors(const rsd_vae *v);
const rsd_vae_tensor *rsd_vae_tensor_at(const rsd_vae *v, int i);
const rsd_vae_tensor *rsd_vae_tensor_find(const rsd_vae *v, const char *name);
/* Encoder outputs of the last forward pass (n×z_dim each), for tests. */
const float *rsd_vae_last_mu(const rsd_vae *v);
const float *rsd_vae_last_logvar(const rsd_vae *v);
const float *rsd_vae_last_output(const rsd_vae *v);    /* n×2×S×S */

/* ---- files (format: daemon/vae/FORMAT.md) ----
 * A checkpoint is a safetensors file: header JSON with "__metadata__" {"format":
 * "rsd-vae/1", "config": <JSON of rsd_vae_config>, "step": "<adam steps>", "user": <caller's
 * JSON string, e.g. epoch and RNG state of the training job>} and tensors in F32 by their
 * state_dict names; with the optimizer, "adam.m.<name>" and "adam.v.<name>" too; each BN's
 * "<bn>.num_batches_tracked" as I64 scalar. Written to path.tmp, fsync'd, renamed over path,
 * directory fsync'd. The same file without the optimizer is the PyTorch export:
 *   torch.nn.Module.load_state_dict(safetensors.torch.load_file(path)) works. */
int rsd_vae_save(const rsd_vae *v, const char *path, bool with_optimizer, const char *user_json);
/* In memory (the database stores models as blobs). *ret malloc'd. */
int rsd_vae_save_mem(const rsd_vae *v, bool with_optimizer, const char *user_json, uint8_t **ret, size_t *ret_len);
/* Loads a file from rsd_vae_save or any safetensors file with the state_dict names (a
 * PyTorch export: then "__metadata__"."config" must be present, or pass cfg). Creates the
 * model for `batch` with `flags`; Adam state restored when present and TRAINING. *user_json
 * (malloc'd, may be NULL) is the stored user string. -EINVAL/-EBADMSG with a sentence in err
 * on a malformed file or a tensor missing or of the wrong shape. */
int rsd_vae_load(const char *path, const rsd_vae_config *cfg, int batch, unsigned flags, rsd_vae **ret,
                 char **user_json, char *err, size_t errlen);
int rsd_vae_load_mem(const uint8_t *buf, size_t len, const rsd_vae_config *cfg, int batch, unsigned flags,
                     rsd_vae **ret, char **user_json, char *err, size_t errlen);

/* Config ↔ JSON text (malloc'd / parsed; unknown keys ignored, missing ones default). */
char *rsd_vae_config_to_json(const rsd_vae_config *c);
int rsd_vae_config_from_json(const char *json, rsd_vae_config *c);

#ifdef __cplusplus
}
#endif
