/* The excess over the saturated model; see excess.h. */
#include "daemon/noise/excess.h"

#include <math.h>

#define P_CLAMP 1e-6    /* as the likelihood in fit.c */

static double clamp_p(double p) {
        return !(p >= P_CLAMP) ? P_CLAMP : p > 1 - P_CLAMP ? 1 - P_CLAMP : p;
}

static double digamma(double x) {
        double r = 0;
        while (x < 6) {
                r -= 1 / x;
                x += 1;
        }
        double f = 1 / (x * x);
        return r + log(x) - 0.5 / x -
               f * (1.0 / 12 - f * (1.0 / 120 - f * (1.0 / 252 - f * (1.0 / 240 - f / 132))));
}

/* Saturated Bernoulli NLL of k dropouts in n. */
static double bern_sat(int n, int k) {
        double a = k > 0 ? k * log((double)k / n) : 0;
        double b = k < n ? (n - k) * log((double)(n - k) / n) : 0;
        return -(a + b);
}

static double bern_nll(int n, int k, double p) {
        p = clamp_p(p);
        return -((k > 0 ? k * log(p) : 0) + (n - k > 0 ? (n - k) * log1p(-p) : 0));
}

double rsd_excess_dropout_chance(int n, int k) {
        if (n < 1)
                return 0;
        double q = (k + 0.5) / (n + 1.0);
        /* E[NLL(q) − NLL(K/n)] = n·H(q) − E[sat(K)], summed outwards from the mode until the
         * terms vanish, renormalised over what was summed */
        double em = -n * (q * log(q) + (1 - q) * log1p(-q));
        int m = (int)floor((n + 1) * q);
        if (m > n)
                m = n;
        double lp = lgamma(n + 1.0) - lgamma(m + 1.0) - lgamma(n - m + 1.0) + m * log(q) +
                    (n - m) * log1p(-q);
        double pm = exp(lp), r = q / (1 - q);
        double sum = pm * bern_sat(n, m), w = pm, t = pm;
        for (int j = m; j < n; j++) {
                t *= (double)(n - j) / (j + 1) * r;
                if (t < 1e-12 * pm)
                        break;
                sum += t * bern_sat(n, j + 1);
                w += t;
        }
        t = pm;
        for (int j = m; j > 0; j--) {
                t *= (double)j / (n - j + 1) / r;
                if (t < 1e-12 * pm)
                        break;
                sum += t * bern_sat(n, j - 1);
                w += t;
        }
        return em - sum / w;
}

double rsd_excess_dropout(int n, int k, double p) {
        if (n < 1)
                return 0;
        return bern_nll(n, k, p) - bern_sat(n, k) - rsd_excess_dropout_chance(n, k);
}

double rsd_excess_noise_chance(int n_v) {
        if (n_v < 2)
                return 0;
        double k = n_v - 1;
        return 0.5 * k * (log(k / 2.0) - digamma(k / 2.0));
}

double rsd_excess_noise(int n_v, double m2, double v, double u) {
        if (n_v < 2 || !(v > 0) || !isfinite(v))
                return 0;
        double k = n_v - 1, qv = u * u / 12.0;
        double vs = fmax(m2 / k, qv);
        if (!(vs > 0))
                vs = 1e-18;
        double model = 0.5 * k * log(2 * M_PI * v) + m2 / (2 * v);
        double sat = 0.5 * k * log(2 * M_PI * vs) + m2 / (2 * vs);
        return model - sat - rsd_excess_noise_chance(n_v);
}

double rsd_excess_static(int n_v, double mean_offset, double mu, double v) {
        if (n_v < 1 || !(v > 0) || !isfinite(v) || !isfinite(mean_offset) || !isfinite(mu))
                return 0;
        double d = mean_offset - mu;
        return 0.5 * n_v * d * d / v - 0.5;
}
