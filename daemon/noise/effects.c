/* The effect table: each effect's cause, parameters with per-camera defaults and bounds, and
 * its per-pixel contribution. Forms and anchors: /work/shared/design/effects.md §2. */
#include "daemon/noise/effects.h"

#include <errno.h>
#include <math.h>
#include <string.h>
#include <strings.h>

/* ---- helpers ---- */

static double logistic(double x) {
        if (x >= 0)
                return 1.0 / (1.0 + exp(-x));
        double e = exp(x);
        return e / (1.0 + e);
}

#define RSD_MIN_D(a, b) ((a) < (b) ? (a) : (b))

static double clamp01(double x) {
        return x < 0 ? 0 : x > 1 ? 1 : x;
}

/* IR when recorded, else luma: RGB is a weak NIR proxy (effects.md low_albedo_dropout). */
static double intensity(const rsd_pixel_features *f) {
        return isnan(f->ir) ? f->luma : f->ir;
}

/* Kinect-style angle term θ²/(π/2 − θ)², with θ capped at 80°: the form is fitted up to about
 * there, beyond it a return is grazing (grazing_dropout), and an angle estimated from a
 * smoothed proxy GT near an edge must not turn into an unbounded σ (the term is 64 at 80°,
 * 2.5·10⁶ at 89.94°). */
static double angle_term(double th) {
        th = fabs(th);
        const double lim = 80.0 * M_PI / 180;
        if (th > lim)
                th = lim;
        double r = th / (M_PI / 2 - th);
        return r * r;
}

void rsd_pixel_pred_init(rsd_pixel_pred *p) {
        memset(p, 0, sizeof(*p));
        p->keep = 1.0;
}

void rsd_pred_add_dropout(rsd_pixel_pred *p, double p_k) {
        p->keep *= 1.0 - clamp01(p_k);
}

void rsd_pred_add_var_d(rsd_pixel_pred *p, double var_d) {
        if (var_d > 0)
                p->var_d += var_d;
}

/* A depth std converts to disparity at this pixel: σ_d = σ_z·fB/z². */
void rsd_pred_add_sigma_z(rsd_pixel_pred *p, const rsd_effect_ctx *c, double sigma_z) {
        double sd = sigma_z * c->fB / (c->z * c->z);
        rsd_pred_add_var_d(p, sd * sd);
}

void rsd_pred_add_bias_d(rsd_pixel_pred *p, double b_d) {
        p->bias_d += b_d;
}

/* Moments of fB/D for D = D0 + N(0, s²), to second order in s/D0. */
static void comp_moments(double fB, double D0, double s2, double *m1, double *m2) {
        /* the series in s/D0 is meaningless once the noise reaches the disparity itself:
         * keep its terms at the size they have there */
        double z = fB / D0, r = RSD_MIN_D(s2 / (D0 * D0), 0.25);
        *m1 = z * (1 + r);
        *m2 = z * z * (1 + 3 * r);
}

static double norm_cdf(double x) {
        return 0.5 * erfc(-x / M_SQRT2);
}

static double norm_pdf(double x) {
        return exp(-0.5 * x * x) / sqrt(2 * M_PI);
}

int rsd_pixel_pred_band(const rsd_pixel_pred *p, const rsd_effect_ctx *c, double band_px, double *ret_q,
                        double *ret_v_in) {
        if (!(band_px > 0) || !isfinite(p->mean_z))
                return -EINVAL;
        double lo = c->d - band_px, hi = c->d + band_px, fB = c->fB;
        double D0 = c->d + p->bias_d, s = p->sigma_d;
        double w_alt = p->w_alt, w_fly = p->w_fly, Da = p->d_alt + p->bias_d;
        if (Da <= 0 || !(w_alt + w_fly > 0))
                w_alt = w_fly = 0;
        double w0 = 1 - w_alt - w_fly;
        /* inlier components in depth: weight, mean, variance */
        double W = 0, S1 = 0, S2 = 0;
        /* main: the Gaussian in disparity truncated to the band (variance of a truncated
         * normal), mapped to depth by dz/dd = z²/fB at its centre */
        double zb = fB / D0, jz = zb * zb / fB, mass, var_d;
        if (s > 0 && (hi - D0) > 8 * s && (D0 - lo) > 8 * s) {
                /* the common pixel: the tails beyond the band weigh < 1e-15 */
                mass = 1;
                var_d = s * s;
        } else if (s > 0) {
                double al = (lo - D0) / s, be = (hi - D0) / s;
                mass = norm_cdf(be) - norm_cdf(al);
                double pa = norm_pdf(al), pb = norm_pdf(be);
                double r = mass > 1e-300 ? (pa - pb) / mass : 0;
                var_d = mass > 1e-300 ? s * s * (1 + (al * pa - be * pb) / mass - r * r) : 0;
                if (!(var_d > 0))
                        var_d = 0;
        } else {
                mass = D0 >= lo && D0 <= hi;
                var_d = 0;
        }
        double wm = w0 * mass, vm = var_d * jz * jz;
        W += wm;
        S1 += wm * zb;
        S2 += wm * (vm + zb * zb);
        if (w_alt > 0 && Da >= lo && Da <= hi) {
                double za = fB / Da, ja = za * za / fB;
                W += w_alt;
                S1 += w_alt * za;
                S2 += w_alt * (s * s * ja * ja + za * za);
        }
        if (w_fly > 0) {
                /* uniform in disparity between D0 and Da; its part inside the band */
                double a = D0 < Da ? D0 : Da, b = D0 < Da ? Da : D0;
                double ia = a > lo ? a : lo, ib = b < hi ? b : hi;
                if (b - a < 1e-12) {
                        if (a >= lo && a <= hi) {
                                W += w_fly;
                                S1 += w_fly * fB / a;
                                S2 += w_fly * (fB / a) * (fB / a);
                        }
                } else if (ib > ia) {
                        double f = (ib - ia) / (b - a), dm = 0.5 * (ia + ib), zm = fB / dm, jm = zm * zm / fB;
                        double vz = (ib - ia) * (ib - ia) / 12 * jm * jm;
                        W += w_fly * f;
                        S1 += w_fly * f * zm;
                        S2 += w_fly * f * (vz + zm * zm);
                }
        }
        double q = 1 - W;
        *ret_q = q < 0 ? 0 : q > 1 ? 1 : q;
        if (W > 1e-12) {
                double m = S1 / W, v = S2 / W - m * m;
                *ret_v_in = v > 0 ? v : 0;
        } else {
                *ret_v_in = p->sigma_z * p->sigma_z;
        }
        return 0;
}

void rsd_pixel_pred_finish(rsd_pixel_pred *p, const rsd_effect_ctx *c) {
        p->p = clamp01(1.0 - p->keep);
        double var = p->var_d + p->var_grid;
        p->sigma_d = sqrt(var);
        double D0 = c->d + p->bias_d;
        if (D0 <= 0) {
                /* the bias pushes the match outside the search: every return is invalid */
                p->p = 1;
                p->sigma_z = p->bias_z = p->mean_z = p->std_z = NAN;
                return;
        }
        double zb = c->fB / D0;
        p->bias_z = zb - c->z;
        p->sigma_z = zb * zb * p->sigma_d / c->fB;

        double w_alt = p->w_alt, w_fly = p->w_fly;
        double Da = p->d_alt + p->bias_d;
        if (Da <= 0 || !(w_alt + w_fly > 0))
                w_alt = w_fly = 0;
        double w0 = 1 - w_alt - w_fly;
        double m1, m2, M1 = 0, M2 = 0;
        comp_moments(c->fB, D0, var, &m1, &m2);
        M1 += w0 * m1;
        M2 += w0 * m2;
        if (w_alt > 0) {
                comp_moments(c->fB, Da, var, &m1, &m2);
                M1 += w_alt * m1;
                M2 += w_alt * m2;
        }
        if (w_fly > 0) {
                /* D uniform on [d1, d2]: E[fB/D] = fB·ln(d2/d1)/(d2−d1), E[(fB/D)²] = fB²/(d1·d2);
                 * the Gaussian part adds σ²·E[z⁴]/fB² = σ²·fB²·(d1⁻³ − d2⁻³)/(3(d2−d1)). */
                double d1 = D0 < Da ? D0 : Da, d2 = D0 < Da ? Da : D0;
                double fB = c->fB;
                if (d2 - d1 < 1e-9) {
                        comp_moments(fB, d1, var, &m1, &m2);
                } else {
                        m1 = fB * log(d2 / d1) / (d2 - d1);
                        m2 = fB * fB / (d1 * d2) +
                             var * fB * fB * (1 / (d1 * d1 * d1) - 1 / (d2 * d2 * d2)) /
                                     (3 * (d2 - d1));
                }
                M1 += w_fly * m1;
                M2 += w_fly * m2;
        }
        p->mean_z = M1;
        double vz = M2 - M1 * M1;
        p->std_z = vz > 0 ? sqrt(vz) : 0;
}

/* ---- effects ---- */

#define BOTH(x) { (x), (x) }
#define PARAM(nm, un, dc, def_, lo_, hi_) { nm, un, dc, BOTH(def_), BOTH(lo_), BOTH(hi_) }

/* axial_noise: σ_d = s (constant in disparity), plus a depth floor σ₀ in quadrature. */
static const rsd_effect_param axial_params[] = {
        PARAM("s", "px", "subpixel RMS; 0.08 typical, 0.05-0.2 (Intel RMS model, §1.2 [est])",
              0.08, 0.01, 0.5),
        PARAM("floor", "m", "depth floor added in quadrature, 0-1 mm (axial_noise [start])",
              0.0, 0.0, 0.001),
};
static void axial_predict(const rsd_effect_ctx *c, const double *q, rsd_pixel_pred *io) {
        rsd_pred_add_var_d(io, q[0] * q[0]);
        rsd_pred_add_sigma_z(io, c, q[1]);
}

/* invalid_band: the left columns with no match in the right image, u < fB/z + m; plus an
 * optional border of half a matching window on every side. */
static const rsd_effect_param band_params[] = {
        PARAM("margin", "px", "extra band width; spec is too narrow, DSO-9802 (invalid_band [rep]); "
                              "default 0 [start]", 0.0, 0.0, 30.0),
        PARAM("border", "px", "invalid border on every side, ~w/2 (invalid_band [der]); default 0",
              0.0, 0.0, 10.0),
};
static void band_predict(const rsd_effect_ctx *c, const double *q, rsd_pixel_pred *io) {
        const rsd_pixel_features *f = c->f;
        bool in = f->u < c->d + q[0] || f->border_dist < q[1];
        rsd_pred_add_dropout(io, in ? 1.0 : 0.0);
}

/* occlusion_shadow: hidden from the right imager → invalidated by the left-right check.
 * The 1 px dilation of the hidden mask belongs to the feature scan. */
static const rsd_effect_param occ_params[] = {
        PARAM("p", "1", "dropout of hidden pixels, 0.7-1 per preset (occlusion_shadow [start])",
              0.95, 0.5, 1.0),
};
static void occ_predict(const rsd_effect_ctx *c, const double *q, rsd_pixel_pred *io) {
        if (!c->f->visible_right)
                rsd_pred_add_dropout(io, q[0]);
}

/* low_albedo_dropout: p = σ(b·ln(I/I₅₀)) with I the albedo (IR, else luma) times (1 m/z)^kz;
 * noise: the axial SNR factor (I/I_ref)^−½ written as
 * an added variance s_a²·(I_ref/I − 1) for I < I_ref, so that with s_a = s it reproduces the
 * multiplicative form on top of axial_noise and still composes by adding variances. */
static const rsd_effect_param albedo_params[] = {
        PARAM("i50", "1", "intensity at 50% dropout (low_albedo_dropout [start]; fit per exposure)",
              0.03, 1e-4, 0.5),
        PARAM("b", "1", "logistic slope in ln I (low_albedo_dropout [start])", -2.0, -10.0, -0.2),
        PARAM("s", "px", "disparity noise scale of the SNR term (= axial s [start])", 0.08, 0.0, 0.5),
        PARAM("i_ref", "1", "intensity above which the SNR term vanishes [start]", 0.5, 0.01, 1.0),
        PARAM("kz", "1", "range exponent of the return, I·(1 m/z)^kz: the projector's irradiance falls "
              "as 1/z² (2 for a point source [der]); 0 by default, the albedo alone", 0.0, 0.0, 4.0),
};
static void albedo_predict(const rsd_effect_ctx *c, const double *q, rsd_pixel_pred *io) {
        double I = intensity(c->f);
        if (q[4] != 0)
                I *= pow(c->z, -q[4]);
        if (!(I > 1e-6))
                I = 1e-6;
        rsd_pred_add_dropout(io, logistic(q[1] * log(I / q[0])));
        if (I < q[3])
                rsd_pred_add_var_d(io, q[2] * q[2] * (q[3] / I - 1));
}

/* incidence_angle: Kinect-style per axis, σ_z,a = k_a·z^q·θ_a²/(π/2−θ_a)² in quadrature, plus
 * the window-slant term σ_d = c_w·B·tanθ_x/z (effects.md incidence_angle, alternative [der]). */
static const rsd_effect_param angle_params[] = {
        PARAM("kx", "m/m^q", "along-baseline coefficient, 0.1 mm (Fankhauser [rep], [start] on D4xx)",
              1e-4, 0.0, 0.01),
        PARAM("ky_ratio", "1", "k_y/k_x, slant across the baseline hurts less [start]", 0.5, 0.0, 2.0),
        PARAM("q", "1", "range exponent, 1.5 (Fankhauser [rep])", 1.5, 0.0, 3.0),
        PARAM("cw", "px", "window-slant term; 0.25 suggested [start], off by default so the Kinect "
                          "form is the default", 0.0, 0.0, 2.0),
};
static void angle_predict(const rsd_effect_ctx *c, const double *q, rsd_pixel_pred *io) {
        const rsd_pixel_features *f = c->f;
        double zq = pow(c->z, q[2]);
        double sx = q[0] * zq * angle_term(f->theta_x);
        double sy = q[0] * q[1] * zq * angle_term(f->theta_y);
        rsd_pred_add_sigma_z(io, c, sx);
        rsd_pred_add_sigma_z(io, c, sy);
        if (q[3] > 0) {
                double th = fabs(f->theta_x);
                if (th > M_PI / 2 - 1e-3)
                        th = M_PI / 2 - 1e-3;
                double sd = q[3] * c->cam->baseline_m * tan(th) / c->z;
                rsd_pred_add_var_d(io, sd * sd);
        }
}

/* grazing_dropout: p = σ((θ − θ₀)/w_θ). */
static const rsd_effect_param grazing_params[] = {
        PARAM("theta0", "rad", "50% angle, 75° (grazing_dropout [start]; simulators assume 75°)",
              75.0 * M_PI / 180, 40.0 * M_PI / 180, 89.0 * M_PI / 180),
        PARAM("width", "rad", "logistic width, 3° [start]", 3.0 * M_PI / 180, 0.5 * M_PI / 180,
              20.0 * M_PI / 180),
};
static void grazing_predict(const rsd_effect_ctx *c, const double *q, rsd_pixel_pred *io) {
        rsd_pred_add_dropout(io, logistic((fabs(c->f->theta) - q[0]) / q[1]));
}

/* range_limit: the 126 px search window gates MinZ = fB/(126+DS) and MaxZ = fB/DS (DS > 0)
 * [est]; beyond, a soft rise p = σ((z − z₅₀)/w_z) [der]. */
static const rsd_effect_param range_params[] = {
        PARAM("z50", "m", "50% dropout range, 6 m indoors with emitter (range_limit [start])",
              6.0, 1.0, 20.0),
        PARAM("wz", "m", "logistic width, 1 m [start]", 1.0, 0.05, 5.0),
};
static void range_predict(const rsd_effect_ctx *c, const double *q, rsd_pixel_pred *io) {
        double ds = c->cam->disparity_shift;
        if (c->d > 126.0 + ds || (ds > 0 && c->d < ds)) {
                rsd_pred_add_dropout(io, 1.0);
                return;
        }
        rsd_pred_add_dropout(io, logistic((c->z - q[0]) / q[1]));
}

/* edge_flying_pixels: near a depth edge the window mixes both surfaces. With X the signed
 * distance into the farther surface (X = |s| >= 1 on the far side, X = −|s| <= 0 on the nearer
 * surface, whose border pixel is X = 0), a pixel reads the nearer surface with probability
 * σ((s₀ − X)/w): far-side pixels read the near depth over ~s₀ px (foreground fattening), and
 * nearer-surface pixels read the far depth with 1 − σ((s₀ − X)/w), which is negligible when the
 * ground truth's edge is the true one (s₀ ≫ w) and symmetric flicker around the edge when the
 * ground truth is a median of the flickering frames (its edge sits where the two are equally
 * likely: s₀ ≈ ½). In-between values uniform in disparity with weight ε·2σ(−D/w), D = X on the
 * far side and 1 − X on the near side (peaking at the edge). The per-frame edge jitter σ_L is
 * folded into the logistic width (w² + 3σ_L²/π², equal variance) — frame-coherent jitter is not
 * sampled yet. */
static const rsd_effect_param edge_params[] = {
        PARAM("s0", "px", "fattening reach, 2 px (edge_flying_pixels [start])", 2.0, 0.0, 8.0),
        PARAM("w", "px", "logistic width, 1.5 px [start]", 1.5, 0.1, 5.0),
        PARAM("eps_fly", "1", "weight of in-between values at the edge, 0.05 [start]", 0.05, 0.0, 0.5),
        /* fixed (lo = hi): it only widens the logistic, exactly as w does, so the data cannot tell
         * the two apart and a fit of both wanders along the ridge to a bound */
        PARAM("sigma_l", "px", "per-frame edge jitter, 0.9 px (Kinect 0.8-1.1, D435 ~1 [rep]); fixed "
              "until frame-coherent jitter is sampled: the fit adjusts w", 0.9, 0.9, 0.9),
};
static void edge_predict(const rsd_effect_ctx *c, const double *q, rsd_pixel_pred *io) {
        const rsd_pixel_features *f = c->f;
        if (!isfinite(f->near_edge_offset))
                return;
        double w = sqrt(q[1] * q[1] + 3 * q[3] * q[3] / (M_PI * M_PI)), s = fabs(f->near_edge_offset);
        double z_alt, w_other, D;
        if (f->near_edge_z > 0 && f->near_edge_z < c->z) {
                w_other = logistic((q[0] - s) / w);
                z_alt = f->near_edge_z;
                D = s;
        } else if (f->far_edge_z > c->z) {
                w_other = 1 - logistic((q[0] + s) / w);
                z_alt = f->far_edge_z;
                D = 1 + s;
        } else
                return;
        double w_fly = q[2] * 2 * logistic(-D / w); /* ε at D = 0 */
        io->w_alt = w_other * (1 - w_fly);
        io->w_fly = w_fly;
        io->d_alt = c->fB / z_alt;
}

/* specular_dropout: saturated highlights differ between the imagers, p = σ((h − h₅₀)/w). */
static const rsd_effect_param spec_params[] = {
        PARAM("h50", "1", "highlight fraction at 50% dropout (specular_dropout [start])", 0.5, 0.01, 1.0),
        PARAM("width", "1", "logistic width in highlight fraction [start]", 0.1, 0.01, 1.0),
};
static void spec_predict(const rsd_effect_ctx *c, const double *q, rsd_pixel_pred *io) {
        rsd_pred_add_dropout(io, logistic((c->f->highlight - q[0]) / q[1]));
}

/* textureless_dropout: the preset's texture thresholds gate validity, p = σ((ln T₀ − ln T)/w). */
static const rsd_effect_param tex_params[] = {
        PARAM("t0", "1", "texture energy at 50% dropout (textureless_dropout [der] form, [start] value)",
              0.01, 1e-5, 0.5),
        PARAM("w", "1", "logistic width in ln T [start]", 0.5, 0.05, 3.0),
};
static void tex_predict(const rsd_effect_ctx *c, const double *q, rsd_pixel_pred *io) {
        double T = c->f->texture > 1e-12 ? c->f->texture : 1e-12;
        rsd_pred_add_dropout(io, logistic((log(q[0]) - log(T)) / q[1]));
}

/* projector_shadow: unlit pixels (scan with the projector offset) drop where passive texture
 * is low, p = U·p_ps·σ((ln T₀ − ln T)/w_T). */
static const rsd_effect_param proj_params[] = {
        PARAM("p", "1", "dropout of unlit texture-less pixels, 0.5 (projector_shadow [start])",
              0.5, 0.0, 1.0),
        PARAM("t0", "1", "passive texture at half effect [start]", 0.01, 1e-5, 0.5),
        PARAM("w", "1", "logistic width in ln T [start]", 0.5, 0.05, 3.0),
};
static void proj_predict(const rsd_effect_ctx *c, const double *q, rsd_pixel_pred *io) {
        if (c->f->projector_lit)
                return;
        double T = c->f->texture > 1e-12 ? c->f->texture : 1e-12;
        rsd_pred_add_dropout(io, q[0] * logistic((log(q[1]) - log(T)) / q[2]));
}

/* quantization: disparity on a 1/n px grid (the Z16 unit is applied by the sampler anyway). */
static const rsd_effect_param quant_params[] = {
        PARAM("steps", "1/px", "subpixel steps per px, 32 (quantization [rep])", 32.0, 4.0, 1024.0),
};
static void quant_predict(const rsd_effect_ctx *c, const double *q, rsd_pixel_pred *io) {
        (void)c;
        double g = 1.0 / q[0];
        io->disp_grid = g;
        io->var_grid = g * g / 12; /* Sheppard; a static φ-dependent offset when σ_d ≪ g */
}

/* subpixel_ripple: static bias b_d(φ) = Σ_{k≤2} a_k sin 2πkφ + c_k cos 2πkφ, φ = frac(d). */
static const rsd_effect_param ripple_params[] = {
        PARAM("a1", "px", "first sine harmonic, 0.03 px (subpixel_ripple [start])", 0.03, -0.2, 0.2),
        PARAM("c1", "px", "first cosine harmonic [start]", 0.0, -0.2, 0.2),
        PARAM("a2", "px", "second sine harmonic [start]", 0.0, -0.2, 0.2),
        PARAM("c2", "px", "second cosine harmonic [start]", 0.0, -0.2, 0.2),
};
static void ripple_predict(const rsd_effect_ctx *c, const double *q, rsd_pixel_pred *io) {
        double phi = c->d - floor(c->d);
        double t = 2 * M_PI * phi;
        rsd_pred_add_bias_d(io, q[0] * sin(t) + q[1] * cos(t) + q[2] * sin(2 * t) + q[3] * cos(2 * t));
}

/* calibration_warp: a disparity offset δ, 1/z_meas = 1/z + δ/(fB); the P₂ field is not yet in. */
static const rsd_effect_param warp_params[] = {
        PARAM("delta", "px", "disparity offset, 0 ±0.2 px (calibration_warp [start])", 0.0, -0.2, 0.2),
};
static void warp_predict(const rsd_effect_ctx *c, const double *q, rsd_pixel_pred *io) {
        (void)c;
        rsd_pred_add_bias_d(io, q[0]);
}

/* random_dropout (baseline): constant p₀. Default 6.7%, the per-frame invalid share of Intel's
 * D435 sample recording (§1.2 [rep]). */
static const rsd_effect_param rdrop_params[] = {
        PARAM("p0", "1", "global invalid rate; 6.7% in Intel's D435 sample (§1.2 [rep])", 0.067, 0.0, 1.0),
};
static void rdrop_predict(const rsd_effect_ctx *c, const double *q, rsd_pixel_pred *io) {
        (void)c;
        rsd_pred_add_dropout(io, q[0]);
}

/* gaussian_noise (baseline): constant depth std σ₀. The default is the Intel RMS model at
 * s = 0.08 px and z = 1.5 m for each camera's recommended mode (§1.2 [der]): D435 848×480
 * fB ≈ 21.2 px·m → 8.5 mm; D415 1280×720 fB ≈ 55.25 px·m → 3.3 mm. */
static const rsd_effect_param gauss_params[] = {
        { "sigma", "m", "global depth std (Intel RMS at 1.5 m, §1.2 [der])",
          { 0.0033, 0.0085 }, { 0.0, 0.0 }, { 0.2, 0.2 } },
};
static void gauss_predict(const rsd_effect_ctx *c, const double *q, rsd_pixel_pred *io) {
        rsd_pred_add_sigma_z(io, c, q[0]);
}

#define N(a) ((int)(sizeof(a) / sizeof((a)[0])))

static const rsd_effect_desc effects[] = {
        { "axial_noise", "The subpixel position of the stereo matching cost peak has a random error "
          "roughly constant in disparity, so depth noise grows as z².", "[est]",
          axial_params, N(axial_params), RSD_EFFECT_READS_Z, RSD_CHANNEL_NOISE, false, axial_predict },
        { "invalid_band", "The left imager is the reference, so its leftmost columns (a band fB/z px "
          "wide) have no match in the right image.", "geometry [est], extra width [rep]",
          band_params, N(band_params), RSD_EFFECT_READS_Z | RSD_EFFECT_READS_UV | RSD_EFFECT_READS_BORDER,
          RSD_CHANNEL_DROPOUT, false, band_predict },
        { "occlusion_shadow", "A nearer object hides from the right imager background that the left "
          "imager sees, and the left-right check invalidates it.", "side/width [der], geometry [est]",
          occ_params, N(occ_params), RSD_EFFECT_READS_VISIBLE_RIGHT, RSD_CHANNEL_DROPOUT, false, occ_predict },
        { "low_albedo_dropout", "Surfaces that are dark in the near infrared return too little "
          "projector light, so matching has a low SNR and fails.", "[rep]/[der]",
          albedo_params, N(albedo_params), RSD_EFFECT_READS_IR | RSD_EFFECT_READS_LUMA,
          RSD_CHANNEL_DROPOUT | RSD_CHANNEL_NOISE, false, albedo_predict },
        { "incidence_angle", "Block matching assumes fronto-parallel patches; on a slant the "
          "disparity varies across the window and the cost peak blurs.", "Kinect forms [est]/[rep]",
          angle_params, N(angle_params), RSD_EFFECT_READS_Z | RSD_EFFECT_READS_THETA_XY, RSD_CHANNEL_NOISE, false,
          angle_predict },
        { "grazing_dropout", "At grazing angles too little pattern falls on each pixel and the "
          "left-right check fails.", "[rep]",
          grazing_params, N(grazing_params), RSD_EFFECT_READS_THETA, RSD_CHANNEL_DROPOUT, false, grazing_predict },
        { "range_limit", "The disparity search window is fixed (126 px), and far away the projector "
          "irradiance falls and the dots blur.", "gate [est], soft part [der]",
          range_params, N(range_params), RSD_EFFECT_READS_Z, RSD_CHANNEL_DROPOUT, false, range_predict },
        { "edge_flying_pixels", "Near a depth edge the matching window straddles both surfaces and "
          "mixes them: foreground fattening, pixels that flip between the surfaces and in-between values.", "effect [est], values [rep]/[start]",
          edge_params, N(edge_params), RSD_EFFECT_READS_NEAR_EDGE | RSD_EFFECT_READS_Z, RSD_CHANNEL_MIXTURE, false,
          edge_predict },
        { "specular_dropout", "View-dependent highlights differ between the two imagers and "
          "saturate them, so matching fails.", "[rep]/[der]",
          spec_params, N(spec_params), RSD_EFFECT_READS_HIGHLIGHT, RSD_CHANNEL_DROPOUT, false, spec_predict },
        { "textureless_dropout", "Where neither the projector pattern nor the surface gives texture, "
          "the preset's texture thresholds reject the match.", "thresholds [est], form [der]",
          tex_params, N(tex_params), RSD_EFFECT_READS_TEXTURE, RSD_CHANNEL_DROPOUT, false, tex_predict },
        { "projector_shadow", "The projector is offset from the left imager, so some visible "
          "surfaces get no pattern and fail where passive texture is low.", "[der]",
          proj_params, N(proj_params), RSD_EFFECT_READS_PROJECTOR_LIT | RSD_EFFECT_READS_TEXTURE, RSD_CHANNEL_DROPOUT,
          false, proj_predict },
        { "quantization", "Disparity is computed on a grid of about 1/32 px, so depth takes discrete "
          "values spaced z²/(32fB).", "grid [rep]",
          quant_params, N(quant_params), RSD_EFFECT_READS_Z, RSD_CHANNEL_NOISE, false, quant_predict },
        { "subpixel_ripple", "Interpolation between integer disparities is not linear (pixel "
          "locking), leaving a static bias periodic in the subpixel phase.", "effect [est], form [der]",
          ripple_params, N(ripple_params), RSD_EFFECT_READS_Z, RSD_CHANNEL_BIAS, false, ripple_predict },
        { "calibration_warp", "A residual disparity offset from calibration biases depth by an amount "
          "growing as z².", "[rep]/[der]",
          warp_params, N(warp_params), RSD_EFFECT_READS_Z, RSD_CHANNEL_BIAS, false, warp_predict },
        { "random_dropout", "Naive baseline: every pixel drops out independently at the global "
          "invalid rate.", "baseline",
          rdrop_params, N(rdrop_params), 0, RSD_CHANNEL_DROPOUT, true, rdrop_predict },
        { "gaussian_noise", "Naive baseline: every valid pixel gets independent Gaussian depth noise "
          "of one global std.", "baseline",
          gauss_params, N(gauss_params), 0, RSD_CHANNEL_NOISE, true, gauss_predict },
};

int rsd_effect_count(void) {
        return N(effects);
}

const rsd_effect_desc *rsd_effect_at(int i) {
        return i >= 0 && i < N(effects) ? &effects[i] : NULL;
}

int rsd_effect_lookup(const char *id, const rsd_effect_desc **ret) {
        if (!id)
                return -EINVAL;
        for (int i = 0; i < N(effects); i++)
                if (strcmp(effects[i].id, id) == 0) {
                        if (ret)
                                *ret = &effects[i];
                        return 0;
                }
        return -ENOENT;
}

/* ---- camera ---- */

int rsd_noise_camera_kind_parse(const char *s, rsd_noise_camera_kind *ret) {
        if (!s)
                return -EINVAL;
        if (strcasecmp(s, "D415") == 0)
                *ret = RSD_NOISE_D415;
        else if (strcasecmp(s, "D435") == 0 || strcasecmp(s, "D435i") == 0)
                *ret = RSD_NOISE_D435;
        else
                return -EINVAL;
        return 0;
}

const char *rsd_noise_camera_kind_name(rsd_noise_camera_kind k) {
        return k == RSD_NOISE_D415 ? "D415" : k == RSD_NOISE_D435 ? "D435" : "?";
}

int rsd_noise_camera_nominal(rsd_noise_camera_kind kind, int width, int height, rsd_noise_camera *ret) {
        if ((kind != RSD_NOISE_D415 && kind != RSD_NOISE_D435) || width <= 0 || height <= 0 || !ret)
                return -EINVAL;
        static const struct { rsd_noise_camera_kind k; int w, h; double fx; } measured[] = {
                { RSD_NOISE_D435, 848, 480, 424.2 },  { RSD_NOISE_D435, 640, 480, 384.2 },
                { RSD_NOISE_D435, 640, 360, 320.2 },  { RSD_NOISE_D435, 1280, 720, 637.6 },
                { RSD_NOISE_D415, 1280, 720, 1004.6 },
        };
        double fx = 0;
        for (int i = 0; i < N(measured); i++)
                if (measured[i].k == kind && measured[i].w == width && measured[i].h == height)
                        fx = measured[i].fx;
        if (fx == 0) {
                /* datasheet depth HFOV: 16:9-ish modes vs 4:3 (§1.1) */
                bool wide = (double)width / height > 1.5;
                double hfov = kind == RSD_NOISE_D415 ? (wide ? 65.0 : 50.0) : (wide ? 87.0 : 75.0);
                fx = 0.5 * width / tan(0.5 * hfov * M_PI / 180);
        }
        *ret = (rsd_noise_camera){
                .kind = kind, .fx = fx, .fy = fx, .cx = 0.5 * (width - 1), .cy = 0.5 * (height - 1),
                .baseline_m = kind == RSD_NOISE_D415 ? 0.055 : 0.050,
                .width = width, .height = height, .depth_scale = 0.001, .disparity_shift = 0,
        };
        return 0;
}

void rsd_pixel_features_init(rsd_pixel_features *f, double z, int u, int v) {
        *f = (rsd_pixel_features){
                .z = z, .theta = 0, .theta_x = 0, .theta_y = 0, .has_normal = true,
                .edge_dist = INFINITY, .near_edge_offset = INFINITY, .near_edge_z = NAN, .far_edge_z = NAN,
                .visible_right = true, .projector_lit = true,
                .luma = 0.5, .ir = NAN, .texture = 0.1, .highlight = 0,
                .u = u, .v = v, .border_dist = 1e9, .gt_measured = true,
        };
}
