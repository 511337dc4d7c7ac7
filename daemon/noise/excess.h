/* The excess of a per-pixel forecast over what the measurements allow: the one yardstick that
 * `model fit`/`compare` report as the held-out score and that `model diagnose` ranks candidate
 * effects by, so that "adding the verdict lowers the score" holds by construction.
 *
 * For one pixel with n frames, k dropouts and, over its n_v = n − k valid samples, the sum of
 * squared deviations M2 from their own mean r̄ (the fit's sufficient statistics, fit.h), and a
 * forecast (dropout probability p, mean valid depth offset μ, depth variance v = σ² + u²/12
 * with u the Z16 unit):
 *   dropout part  = NLL_Bern(p) − NLL_Bern(k/n) − c_drop(n, k)
 *   noise part    = NLL_temporal(v) − NLL_temporal(v̂) − c_noise(n_v)         (n_v >= 2)
 *   static part   = ½·n_v·(r̄ − μ)²/v − ½                                      (n_v >= 1)
 * With the fit's band split (fit.h: n_out of the n_v valid samples outside ±1 px of disparity,
 * predicted with probability q; the n_in inliers with M2_in and variance v_in) the noise part
 * is the outliers' Bernoulli part, as the dropout part with (n_v, n_out, q), plus the inliers'
 * temporal part with (n_in, M2_in, v_in).
 * with NLL_Bern(p) = −[k ln p + (n−k) ln(1−p)] (p clamped to [1e-6, 1 − 1e-6], as the fit),
 * NLL_temporal(v) = ½(n_v − 1) ln(2πv) + M2/(2v) (the fit's temporal channel), v̂ = max(M2/(n_v
 * − 1), u²/12) the pixel's own (saturated) variance, and the chance corrections
 *   c_drop(n, k)  = E[NLL(q) − NLL(K/n)], K ~ Binomial(n, q), at q = (k + ½)/(n + 1): what the
 *                   saturated model gains by chance. It is evaluated at the smoothed OBSERVED
 *                   rate, not at the forecast, so it does not depend on the model: the
 *                   difference of two models' dropout parts is exactly their NLL difference;
 *   c_noise(n_v)  = ½k(ln(k/2) − ψ(k/2)), k = n_v − 1: E[excess] when M2/v ~ χ²_k.
 * The score of a set of pixels is Σ(dropout + noise) / Σn, nats per pixel-frame: ≈ 0 for a
 * model that describes them, positive where it does not. The static part is reported apart and
 * is not in the score: a median proxy ground truth absorbs static errors (fit.h).
 *
 * Pure functions; no state. */
#pragma once

/* Dropout part (nats, summed over the pixel's frames). n >= 1, 0 <= k <= n. */
double rsd_excess_dropout(int n, int k, double p);
/* Noise part (nats); 0 when n_v < 2 or v is not finite and positive. u: Z16 unit, metres. */
double rsd_excess_noise(int n_v, double m2, double v, double u);
/* Static part (nats); 0 when n_v < 1 or v is not finite and positive. */
double rsd_excess_static(int n_v, double mean_offset, double mu, double v);
/* c_drop and c_noise above, for tests. */
double rsd_excess_dropout_chance(int n, int k);
double rsd_excess_noise_chance(int n_v);
