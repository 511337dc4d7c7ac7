/* The layers other than convolution: batch normalisation, leaky ReLU, tanh, concatenation
 * along channels, the reparameterisation, the loss terms and Adam. NCHW float32; `count` is
 * a number of values. Backward functions ACCUMULATE parameter gradients; where a backward
 * function says "dx may alias dy" it reads each dy before writing the same dx. */
#pragma once
#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* Batch normalisation over n×c×hw, PyTorch's BatchNorm2d. Training: batch mean and biased
 * variance normalise; running_mean/var (NULL: not kept) move by momentum towards the batch
 * mean and the UNBIASED variance; mean and invstd (c each) are kept for backward. */
void rsd_bn_forward_train(int n, int c, size_t hw, const float *x, const float *gamma, const float *beta,
                          float eps, float momentum, float *running_mean, float *running_var, float *mean,
                          float *invstd, float *y);
void rsd_bn_forward_infer(int n, int c, size_t hw, const float *x, const float *gamma, const float *beta,
                          const float *running_mean, const float *running_var, float eps, float *y);
/* Training-mode backward (the batch statistics depend on x). dx may alias dy. */
void rsd_bn_backward(int n, int c, size_t hw, const float *x, const float *mean, const float *invstd,
                     const float *gamma, const float *dy, float *dx, float *dgamma, float *dbeta);

/* BN followed by leaky ReLU in one pass, as the model uses them: y = lrelu(bn(x)). Backward
 * takes the gradient of y in dy and leaves that of x there (the sign of bn(x) is recomputed
 * from x, so only x and y are kept). */
void rsd_bn_lrelu_forward_train(int n, int c, size_t hw, const float *x, const float *gamma, const float *beta,
                                float eps, float momentum, float leak, float *running_mean, float *running_var,
                                float *mean, float *invstd, float *y);
void rsd_bn_lrelu_forward_infer(int n, int c, size_t hw, const float *x, const float *gamma, const float *beta,
                                const float *running_mean, const float *running_var, float eps, float leak, float *y);
void rsd_bn_lrelu_backward(int n, int c, size_t hw, const float *x, const float *mean, const float *invstd,
                           const float *gamma, const float *beta, float leak, float *dy, float *dgamma,
                           float *dbeta);

/* Leaky ReLU; backward from the input or the output (same sign). dx may alias dy. */
void rsd_lrelu_forward(size_t count, const float *x, float *y, float leak);
void rsd_lrelu_backward(size_t count, const float *x, const float *dy, float *dx, float leak);
/* tanh; backward from the output. dx may alias dy. */
void rsd_tanh_forward(size_t count, const float *x, float *y);
void rsd_tanh_backward(size_t count, const float *y, const float *dy, float *dx);

/* y = [a, b] along channels: a n×ca×hw, b n×cb×hw, y n×(ca+cb)×hw. Backward accumulates. */
void rsd_concat_forward(int n, int ca, int cb, size_t hw, const float *a, const float *b, float *y);
void rsd_concat_backward(int n, int ca, int cb, size_t hw, const float *dy, float *da, float *db);

/* z = μ + exp(½ log σ²)·ε. Backward accumulates into dmu, dlogvar. */
void rsd_reparam_forward(size_t count, const float *mu, const float *logvar, const float *eps, float *z);
void rsd_reparam_backward(size_t count, const float *logvar, const float *eps, const float *dz, float *dmu,
                          float *dlogvar);

/* Mean squared error over count values; backward adds scale·d(MSE)/dy to dy. */
double rsd_mse_forward(size_t count, const float *y, const float *t);
void rsd_mse_backward(size_t count, const float *y, const float *t, float scale, float *dy);
/* KL(N(μ, σ²) ‖ N(0, I)) summed over z_dim and averaged over n samples; backward adds
 * scale·dKL to dmu, dlogvar. */
double rsd_kl_forward(int n, int zdim, const float *mu, const float *logvar);
void rsd_kl_backward(int n, int zdim, const float *mu, const float *logvar, float scale, float *dmu, float *dlogvar);

/* Per-dimension KL, averaged over n samples, into kl_dim[zdim]; returns Σ_j kl_dim[j]. */
double rsd_kl_per_dim(int n, int zdim, const float *mu, const float *logvar, double *kl_dim);
/* The gradient of scale·Σ_j max(kl_dim[j], free_bits) (free bits, Kingma et al. 2016): as
 * rsd_kl_backward for the dimensions with kl_dim[j] >= free_bits, nothing for the others. */
void rsd_kl_free_bits_backward(int n, int zdim, const float *mu, const float *logvar, const double *kl_dim,
                               float free_bits, float scale, float *dmu, float *dlogvar);

/* Bernoulli NLL from logits, summed over count values: Σ softplus(ℓ) − y·ℓ with y = 1 where
 * label > 0, else 0. Backward adds scale·(sigmoid(ℓ) − y) to dlogit. */
double rsd_bce_logits_forward(size_t count, const float *logit, const float *label);
void rsd_bce_logits_backward(size_t count, const float *logit, const float *label, float scale, float *dlogit);

/* Gaussian NLL of the values whose label is <= 0 (valid pixels), summed: with
 * ln σ = ln_sigma0 + clamp(t, −10, 10), Σ ½((r − μ)/σ)² + ln σ + ½ ln 2π; *n_valid (may be
 * NULL) counts them. Backward adds scale·∂/∂μ to dmu and scale·∂/∂t to dt (0 outside the
 * clamp, as torch.clamp). */
double rsd_gauss_nll_forward(size_t count, const float *mu, const float *t, const float *r, const float *label,
                             float ln_sigma0, size_t *n_valid);
void rsd_gauss_nll_backward(size_t count, const float *mu, const float *t, const float *r, const float *label,
                            float ln_sigma0, float scale, float *dmu, float *dt);
#define RSD_GAUSS_T_CLAMP 10.0f
/* ln σ of those layers: ln_sigma0 + clamp(t, ±RSD_GAUSS_T_CLAMP). */
static inline double rsd_gauss_log_sigma(float ln_sigma0, float t) {
        return ln_sigma0 + (t < -RSD_GAUSS_T_CLAMP ? -RSD_GAUSS_T_CLAMP : t > RSD_GAUSS_T_CLAMP ? RSD_GAUSS_T_CLAMP : t);
}

/* One Adam step (t >= 1 counts steps including this one), torch.optim.Adam without weight
 * decay: m = β1·m + (1−β1)·g; v = β2·v + (1−β2)·g²;
 * p −= lr·(m/(1−β1^t)) / (sqrt(v/(1−β2^t)) + eps). */
void rsd_adam_step(size_t count, float *p, const float *g, float *m, float *v, float lr, float beta1, float beta2,
                   float eps, int64_t t);

#ifdef __cplusplus
}
#endif
