/* The simulator's alternative depth truth: forms and composition in sim_truth_alt.h. */
#include "daemon/device/sim_truth_alt.h"

#include <errno.h>
#include <math.h>
#include <stdbool.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "common/util.h"

#define DEG (M_PI / 180.0)
#define U24 16777216.0            /* the dropout draws are 24-bit uniforms */
#define MASK40 ((1ull << 40) - 1) /* the gaussian's bits (rsd_gauss_from reads 40) */

void rsd_sim_alt_params_init(rsd_sim_alt_params *p) {
        *p = (rsd_sim_alt_params) {
                .noise_s0_px = 0.06,
                .noise_a_per_m = 0.1,
                .band_margin_px = 3,
                .band_soft_px = 1.5,
                .disparity_max_px = 126,
                .shadow_spread_p1 = 0.5,
                .shadow_spread_q = 0.35,
                .shadow_spread_px = 2,
                .random_p = 0.004,
                .albedo_i0 = 0.005,
                .albedo_k = 2,
                .albedo_noise_i = 0.01,
                .albedo_noise_max = 4,
                .grazing_tan0 = tan(74 * DEG),
                .grazing_k = 3,
                .grazing_noise_c_px = 0.02,
                .grazing_noise_e = 1.5,
                .grazing_noise_max_px = 1,
                .edge_rel_jump = 0.08,
                .edge_min_jump_m = 0.04,
                .edge_p0 = 0.75,
                .edge_p_slope = 0.25,
                .edge_radius_px = 2.5,
                .range_z0_m = 3.5,
                .range_len_m = 4,
                .specular_kappa = 3,
                .specular_theta_c_deg = 35,
                .texture_half_px = 3,
                .texture_sigma0_dn = 2.5,
                .texture_p_max = 0.2,
                .texture_block_px = 4,
        };
}

/* ---- effect lists -------------------------------------------------------------------- */

static const char *const alt_ids[] = {
        "low_albedo_dropout", "grazing_dropout", "edge_flying_pixels",
        "range_limit", "specular_dropout", "textureless_dropout",
};

const char *rsd_sim_alt_effect_id(unsigned bit) {
        for (size_t k = 0; k < RSD_ARRAY_SIZE(alt_ids); k++)
                if (bit == 1u << k)
                        return alt_ids[k];
        return NULL;
}

static bool is_blank(char c) {
        return c == ' ' || c == '\t';
}

int rsd_sim_alt_parse_effects(const char *list, unsigned *ret, char *errbuf, size_t errlen) {
        unsigned mask = 0;
        bool had_default = false;
        const char *p = list ? list : "";

        while (is_blank(*p))
                p++;
        if (!*p) {
                *ret = 0;
                return 0;
        }
        for (;;) {
                const char *end = strchr(p, ','), *b, *e;
                if (!end)
                        end = p + strlen(p);
                for (b = p; b < end && is_blank(*b); b++)
                        ;
                for (e = end; e > b && is_blank(e[-1]); e--)
                        ;
                int len = (int) (e - b);
                if (len == 0) {
                        if (errbuf)
                                snprintf(errbuf, errlen, "empty item in the effect list (expected id,id,...)");
                        return -EINVAL;
                }
                unsigned bit = 0;
                bool is_default = len == 7 && memcmp(b, "default", 7) == 0;
                for (size_t k = 0; k < RSD_ARRAY_SIZE(alt_ids) && !is_default; k++)
                        if (strlen(alt_ids[k]) == (size_t) len && memcmp(b, alt_ids[k], (size_t) len) == 0)
                                bit = 1u << k;
                if (!is_default && !bit) {
                        if (errbuf)
                                snprintf(errbuf, errlen,
                                         "the alt truth has no effect \"%.*s\" (it knows default, "
                                         "low_albedo_dropout, grazing_dropout, edge_flying_pixels, range_limit, "
                                         "specular_dropout, textureless_dropout)",
                                         len > 64 ? 64 : len, b);
                        return -ENOENT;
                }
                if ((is_default && had_default) || (mask & bit)) {
                        if (errbuf)
                                snprintf(errbuf, errlen, "\"%.*s\" is listed twice", len > 64 ? 64 : len, b);
                        return -EEXIST;
                }
                had_default |= is_default;
                mask |= bit;
                if (!*end)
                        break;
                p = end + 1;
        }
        *ret = mask;
        return 0;
}

int rsd_sim_alt_format_effects(unsigned effects, char *buf, size_t n) {
        size_t used;
        int k;

        if (!buf || n == 0)
                return -ENOBUFS;
        k = snprintf(buf, n, "default");
        if (k < 0 || (size_t) k >= n)
                return -ENOBUFS;
        used = (size_t) k;
        for (size_t b = 0; b < RSD_ARRAY_SIZE(alt_ids); b++) {
                if (!(effects & (1u << b)))
                        continue;
                k = snprintf(buf + used, n - used, ",%s", alt_ids[b]);
                if (k < 0 || (size_t) k >= n - used)
                        return -ENOBUFS;
                used += (size_t) k;
        }
        return 0;
}

/* ---- the plan ------------------------------------------------------------------------ */

typedef struct alt_px {
        float d0;          /* clean disparity; 0 = never valid */
        float sigma;       /* σ_d, px */
        uint32_t thresh;   /* static dropout: drop if u24 < thresh */
        uint32_t tex;      /* textureless dropout on the block-shared u24; 0 = none */
        uint32_t fly;      /* index + 1 into fly[]; 0 = not near an edge */
} alt_px;

typedef struct alt_fly {
        float z_near, z_far;   /* m */
        uint32_t thresh;       /* flies if u24 < thresh */
} alt_fly;

struct rsd_sim_alt_plan {
        int width, height;
        double fb, depth_scale, dmax;
        int block;
        unsigned effects;
        alt_px *px;
        alt_fly *fly;
        size_t n_fly;
};

static uint32_t thresh24(double p) {
        if (!(p > 0))
                return 0;
        if (p >= 1)
                return (uint32_t) U24;
        return (uint32_t) lrint(p * U24);
}

static bool params_ok(const rsd_sim_alt_params *p) {
        return p->noise_s0_px >= 0 && p->noise_a_per_m >= 0 && p->band_soft_px >= 0 && p->disparity_max_px > 0 &&
               p->shadow_spread_p1 >= 0 && p->shadow_spread_p1 <= 1 && p->shadow_spread_q >= 0 &&
               p->shadow_spread_q <= 1 && p->shadow_spread_px >= 0 && p->shadow_spread_px <= 8 &&
               p->random_p >= 0 && p->random_p <= 1 && p->albedo_i0 >= 0 && p->albedo_k > 0 &&
               p->albedo_noise_i >= 0 && p->albedo_noise_max >= 1 && p->grazing_tan0 > 0 && p->grazing_k > 0 &&
               p->grazing_noise_c_px >= 0 && p->grazing_noise_e >= 0 && p->grazing_noise_max_px >= 0 &&
               p->edge_rel_jump >= 0 && p->edge_min_jump_m >= 0 && p->edge_p0 >= 0 && p->edge_p_slope >= 0 &&
               p->edge_radius_px >= 0.5 && p->edge_radius_px <= 8 && p->range_len_m > 0 &&
               p->specular_kappa >= 0 && p->specular_theta_c_deg > 0 && p->specular_theta_c_deg <= 90 &&
               p->texture_half_px >= 1 && p->texture_half_px <= 16 && p->texture_sigma0_dn > 0 &&
               p->texture_p_max >= 0 && p->texture_p_max <= 1 && p->texture_block_px >= 1 &&
               p->texture_block_px <= 64 && isfinite(p->band_margin_px) && isfinite(p->range_z0_m);
}

int rsd_sim_alt_params_check(const rsd_sim_alt_params *p) {
        return p && params_ok(p) ? 0 : -EINVAL;
}

/* Chebyshev distance (capped at K + 1) of every pixel to the nearest OCCLUDED pixel. */
static int shadow_distance(const rsd_sim_render *r, int K, uint8_t *dist) {
        int W = r->view.width, H = r->view.height, cap = K + 1;
        uint8_t *h = malloc((size_t) W * H);

        if (!h)
                return -ENOMEM;
        for (int y = 0; y < H; y++) {
                const uint8_t *m = r->mask + (size_t) y * W;
                uint8_t *hr = h + (size_t) y * W;
                int last = -1000;
                for (int x = 0; x < W; x++) {
                        if (m[x] & RSD_SIM_PIX_OCCLUDED)
                                last = x;
                        hr[x] = (uint8_t) RSD_MIN(cap, x - last);
                }
                last = 1000000;
                for (int x = W - 1; x >= 0; x--) {
                        if (m[x] & RSD_SIM_PIX_OCCLUDED)
                                last = x;
                        hr[x] = (uint8_t) RSD_MIN((int) hr[x], RSD_MIN(cap, last - x));
                }
        }
        for (int y = 0; y < H; y++)
                for (int x = 0; x < W; x++) {
                        int best = h[(size_t) y * W + x];
                        for (int dy = 1; dy <= K && dy < best; dy++) {
                                if (y - dy >= 0)
                                        best = RSD_MIN(best, RSD_MAX(dy, (int) h[(size_t) (y - dy) * W + x]));
                                if (y + dy < H)
                                        best = RSD_MIN(best, RSD_MAX(dy, (int) h[(size_t) (y + dy) * W + x]));
                        }
                        dist[(size_t) y * W + x] = (uint8_t) best;
                }
        free(h);
        return 0;
}

/* Local standard deviation of the clean colour's luma (DN) in a (2h+1)² box, clipped at the
 * image border, from integral images. */
static int luma_local_std(const rsd_sim_render *r, int hw, float *out) {
        int W = r->view.width, H = r->view.height;
        size_t stride = (size_t) W + 1;
        double *s1 = calloc(stride * (size_t) (H + 1), sizeof(double));
        double *s2 = calloc(stride * (size_t) (H + 1), sizeof(double));

        if (!s1 || !s2) {
                free(s1);
                free(s2);
                return -ENOMEM;
        }
        for (int y = 0; y < H; y++) {
                double a1 = 0, a2 = 0;
                for (int x = 0; x < W; x++) {
                        const uint8_t *c = r->color + 3 * ((size_t) y * W + x);
                        double Y = 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2];
                        a1 += Y;
                        a2 += Y * Y;
                        s1[(size_t) (y + 1) * stride + x + 1] = s1[(size_t) y * stride + x + 1] + a1;
                        s2[(size_t) (y + 1) * stride + x + 1] = s2[(size_t) y * stride + x + 1] + a2;
                }
        }
        for (int y = 0; y < H; y++) {
                int y0 = RSD_MAX(0, y - hw), y1 = RSD_MIN(H, y + hw + 1);
                for (int x = 0; x < W; x++) {
                        int x0 = RSD_MAX(0, x - hw), x1 = RSD_MIN(W, x + hw + 1);
                        double n = (double) (y1 - y0) * (x1 - x0);
                        double t1 = s1[(size_t) y1 * stride + x1] - s1[(size_t) y0 * stride + x1] -
                                    s1[(size_t) y1 * stride + x0] + s1[(size_t) y0 * stride + x0];
                        double t2 = s2[(size_t) y1 * stride + x1] - s2[(size_t) y0 * stride + x1] -
                                    s2[(size_t) y1 * stride + x0] + s2[(size_t) y0 * stride + x0];
                        double var = t2 / n - (t1 / n) * (t1 / n);
                        out[(size_t) y * W + x] = (float) sqrt(var > 0 ? var : 0);
                }
        }
        free(s1);
        free(s2);
        return 0;
}

typedef struct edge_near {
        float dist;            /* to the nearest edge midpoint, px; > R = none */
        float jump;            /* of that edge, m (ties go to the larger jump) */
        float z_near, z_far;
} edge_near;

static bool is_edge(double za, double zb, const rsd_sim_alt_params *p) {
        double lo = RSD_MIN(za, zb), j = fabs(za - zb);
        return lo > 0 && j > RSD_MAX(p->edge_rel_jump * lo, p->edge_min_jump_m);
}

/* Splats an edge at (ex, ey) between depths za, zb onto the pixels within R. */
static void edge_splat(edge_near *en, int W, int H, double ex, double ey, double za, double zb, double R) {
        int x0 = (int) ceil(ex - R), x1 = (int) floor(ex + R), y0 = (int) ceil(ey - R), y1 = (int) floor(ey + R);
        float zn = (float) RSD_MIN(za, zb), zf = (float) RSD_MAX(za, zb), j = zf - zn;

        for (int y = RSD_MAX(0, y0); y <= RSD_MIN(H - 1, y1); y++)
                for (int x = RSD_MAX(0, x0); x <= RSD_MIN(W - 1, x1); x++) {
                        double dx = x - ex, dy = y - ey;
                        float dd = (float) sqrt(dx * dx + dy * dy);
                        edge_near *e = &en[(size_t) y * W + x];
                        if (dd > R || dd > e->dist || (dd == e->dist && j <= e->jump))
                                continue;
                        *e = (edge_near) { dd, j, zn, zf };
                }
}

static int edges_find(const rsd_sim_render *r, const rsd_sim_alt_params *p, edge_near *en) {
        int W = r->view.width, H = r->view.height;
        double R = p->edge_radius_px;

        for (size_t i = 0; i < (size_t) W * H; i++)
                en[i] = (edge_near) { .dist = INFINITY };
        for (int y = 0; y < H; y++)
                for (int x = 0; x < W; x++) {
                        size_t i = (size_t) y * W + x;
                        double za = (r->mask[i] & RSD_SIM_PIX_HIT) ? r->z[i] : 0;
                        if (!(za > 0))
                                continue;
                        if (x + 1 < W && (r->mask[i + 1] & RSD_SIM_PIX_HIT) && is_edge(za, r->z[i + 1], p))
                                edge_splat(en, W, H, x + 0.5, y, za, r->z[i + 1], R);
                        if (y + 1 < H && (r->mask[i + W] & RSD_SIM_PIX_HIT) && is_edge(za, r->z[i + W], p))
                                edge_splat(en, W, H, x, y + 0.5, za, r->z[i + W], R);
                }
        return 0;
}

int rsd_sim_alt_plan_new(const rsd_sim_render *r, unsigned effects, const rsd_sim_alt_params *params,
                         rsd_sim_alt_plan **ret) {
        rsd_sim_alt_params def;
        const rsd_sim_alt_params *p = params;
        rsd_sim_alt_plan *plan = NULL;
        uint8_t *sdist = NULL;
        float *tstd = NULL;
        edge_near *en = NULL;
        int k = -ENOMEM;

        if (!r || !ret || (effects & ~(unsigned) RSD_SIM_ALT_ALL))
                return -EINVAL;
        if (!p) {
                rsd_sim_alt_params_init(&def);
                p = &def;
        }
        const rsd_sim_view *v = &r->view;
        int W = v->width, H = v->height;
        if (W <= 0 || H <= 0 || r->rect.x != 0 || r->rect.y != 0 || r->rect.w != W || r->rect.h != H ||
            !(v->fx > 0) || !(v->baseline_m > 0) || !(v->depth_scale > 0) || !params_ok(p))
                return -EINVAL;
        size_t n = (size_t) W * H;

        plan = calloc(1, sizeof(*plan));
        if (!plan)
                return -ENOMEM;
        plan->width = W;
        plan->height = H;
        plan->fb = rsd_sim_view_fb(v);
        plan->depth_scale = v->depth_scale;
        plan->dmax = p->disparity_max_px;
        plan->block = p->texture_block_px;
        plan->effects = effects;
        plan->px = calloc(n, sizeof(*plan->px));
        sdist = malloc(n);
        if (!plan->px || !sdist)
                goto fail;
        k = shadow_distance(r, p->shadow_spread_px, sdist);
        if (k < 0)
                goto fail;
        k = -ENOMEM;
        if (effects & RSD_SIM_ALT_TEXTURELESS) {
                tstd = malloc(n * sizeof(*tstd));
                if (!tstd || luma_local_std(r, p->texture_half_px, tstd) < 0)
                        goto fail;
        }
        if (effects & RSD_SIM_ALT_EDGE_FLYING) {
                en = malloc(n * sizeof(*en));
                if (!en)
                        goto fail;
                edges_find(r, p, en);
                size_t nf = 0;
                for (size_t i = 0; i < n; i++)
                        nf += en[i].dist <= p->edge_radius_px;
                plan->fly = malloc((nf ? nf : 1) * sizeof(*plan->fly));
                if (!plan->fly)
                        goto fail;
        }

        double fb = plan->fb, cos_c = cos(p->specular_theta_c_deg * DEG);
        for (int y = 0; y < H; y++)
                for (int x = 0; x < W; x++) {
                        size_t i = (size_t) y * W + x;
                        alt_px *q = &plan->px[i];
                        double z = r->z[i];

                        *q = (alt_px) { 0 };
                        if (!(r->mask[i] & RSD_SIM_PIX_HIT) || !(z > 0) || (r->mask[i] & RSD_SIM_PIX_OCCLUDED))
                                continue;
                        double d0 = fb / z;
                        if (d0 > p->disparity_max_px)
                                continue;

                        /* left band: soft edge M ± w beyond the geometric fB/z */
                        double m = x - d0, lo = p->band_margin_px - p->band_soft_px, p_band;
                        if (m < 0 || m < lo)
                                p_band = 1;
                        else if (m >= p->band_margin_px + p->band_soft_px)
                                p_band = 0;
                        else
                                p_band = 0.5 * (1 + cos(M_PI * (m - lo) / (2 * p->band_soft_px)));
                        if (p_band >= 1)
                                continue;

                        double p_shadow = sdist[i] >= 1 && sdist[i] <= p->shadow_spread_px
                                ? p->shadow_spread_p1 * pow(p->shadow_spread_q, sdist[i] - 1) : 0;

                        double ci = RSD_CLAMP((double) r->cos_inc[i], 0.0, 1.0);
                        double sigma_b = p->noise_s0_px * (1 + p->noise_a_per_m * z), sigma_g = 0;
                        double p_sig_keep = 1, p_match = 0;

                        if (effects & RSD_SIM_ALT_LOW_ALBEDO) {
                                double I = r->ir[i] * ci / (z * z);
                                double pa = I > 0 ? 1 - exp(-pow(p->albedo_i0 / I, p->albedo_k)) : 1;
                                double f = I > 0 ? RSD_MIN(p->albedo_noise_max, sqrt(1 + p->albedo_noise_i / I))
                                                 : p->albedo_noise_max;
                                p_sig_keep *= 1 - pa;
                                sigma_b *= f;
                        }
                        if (effects & RSD_SIM_ALT_RANGE) {
                                double pr = z > p->range_z0_m ? 1 - exp(-(z - p->range_z0_m) / p->range_len_m) : 0;
                                p_sig_keep *= 1 - pr;
                        }
                        if (effects & RSD_SIM_ALT_GRAZING) {
                                double t = ci > 1e-6 ? sqrt(1 - ci * ci) / ci : 1e6;
                                double pg = 1 - exp(-pow(t / p->grazing_tan0, p->grazing_k));
                                sigma_g = RSD_MIN(p->grazing_noise_max_px, p->grazing_noise_c_px * pow(t, p->grazing_noise_e));
                                p_match = RSD_MAX(p_match, pg);
                        }
                        if ((effects & RSD_SIM_ALT_SPECULAR) && r->gloss[i] > 0 && ci > cos_c) {
                                double th = acos(ci) / DEG, c = cos(M_PI / 2 * th / p->specular_theta_c_deg);
                                double ps = 1 - exp(-p->specular_kappa * r->gloss[i] * c * c);
                                p_match = RSD_MAX(p_match, ps);
                        }
                        double keep = (1 - p->random_p) * (1 - p_band) * (1 - p_shadow) * p_sig_keep * (1 - p_match);
                        if (!(keep > 0))
                                continue;
                        q->d0 = (float) d0;
                        q->sigma = (float) sqrt(sigma_b * sigma_b + sigma_g * sigma_g);
                        q->thresh = thresh24(1 - keep);

                        if (tstd) {
                                double s = tstd[i] / p->texture_sigma0_dn;
                                if (s < 1)
                                        q->tex = thresh24(p->texture_p_max * (1 - s * s) * (1 - s * s));
                        }
                        if (en && en[i].dist <= p->edge_radius_px) {
                                double pf = RSD_CLAMP(p->edge_p0 - p->edge_p_slope * (en[i].dist - 0.5), 0.0, 1.0);
                                uint32_t t = thresh24(pf);
                                if (t > 0) {
                                        plan->fly[plan->n_fly] = (alt_fly) { en[i].z_near, en[i].z_far, t };
                                        q->fly = (uint32_t) ++plan->n_fly;
                                }
                        }
                }
        free(sdist);
        free(tstd);
        free(en);
        *ret = plan;
        return 0;
fail:
        free(sdist);
        free(tstd);
        free(en);
        rsd_sim_alt_plan_free(plan);
        return k;
}

rsd_sim_alt_plan *rsd_sim_alt_plan_free(rsd_sim_alt_plan *plan) {
        if (plan) {
                free(plan->px);
                free(plan->fly);
                free(plan);
        }
        return NULL;
}

static inline uint16_t z16(double z, double inv_scale) {
        double zu = z * inv_scale + 0.5;
        return zu >= 1 && zu < 65536.0 ? (uint16_t) zu : 0;
}

int rsd_sim_alt_plan_draw(const rsd_sim_alt_plan *plan, uint64_t frame_seed, int row0, int row1,
                          uint16_t *depth) {
        if (!plan || !depth || row0 < 0 || row1 > plan->height || row0 > row1)
                return -EINVAL;
        int W = plan->width, b = plan->block;
        uint64_t key = rsd_hash64(frame_seed ^ 0xa17e5eedull), tkey = rsd_hash64(key ^ 0x7e47ull);
        int ox = (int) (tkey % (uint64_t) b), oy = (int) ((tkey >> 20) % (uint64_t) b);
        double fb = plan->fb, inv_scale = 1.0 / plan->depth_scale, dmax = plan->dmax;

        for (int y = row0; y < row1; y++) {
                const alt_px *row = plan->px + (size_t) y * W;
                uint16_t *out = depth + (size_t) y * W;
                for (int x = 0; x < W; x++) {
                        const alt_px *q = &row[x];
                        if (!(q->d0 > 0)) {
                                out[x] = 0;
                                continue;
                        }
                        /* a pixel's own stream: mix(s_i + k·γ), s_i = key + i·M */
                        rsd_splitmix st = { key + ((uint64_t) y * (uint64_t) W + (uint64_t) x) * 0xd1342543de82ef95ull };
                        uint64_t bits = rsd_splitmix_next(&st);
                        if ((uint32_t) (bits >> 40) < q->thresh) {
                                out[x] = 0;
                                continue;
                        }
                        if (q->tex) {
                                uint64_t bx = (uint64_t) ((x + ox) / b), by = (uint64_t) ((y + oy) / b);
                                if ((uint32_t) (rsd_hash64(tkey ^ (by << 32 | bx)) >> 40) < q->tex) {
                                        out[x] = 0;
                                        continue;
                                }
                        }
                        if (q->fly) {
                                const alt_fly *f = &plan->fly[q->fly - 1];
                                uint64_t b2 = rsd_splitmix_next(&st);
                                if ((uint32_t) (b2 >> 40) < f->thresh) {
                                        double u = (double) (b2 & MASK40) * 0x1.0p-40;
                                        out[x] = z16(f->z_near + u * (f->z_far - f->z_near), inv_scale);
                                        continue;
                                }
                        }
                        double d = q->d0 + q->sigma * rsd_gauss_from(bits & MASK40, &st);
                        out[x] = d > 0 && d <= dmax ? z16(fb / d, inv_scale) : 0;
                }
        }
        return 0;
}

int rsd_sim_alt_plan_get_pixel(const rsd_sim_alt_plan *plan, int u, int v, rsd_sim_alt_pixel *ret) {
        if (!plan || !ret || u < 0 || v < 0 || u >= plan->width || v >= plan->height)
                return -EINVAL;
        const alt_px *q = &plan->px[(size_t) v * plan->width + u];
        *ret = (rsd_sim_alt_pixel) {
                .p_static = q->d0 > 0 ? q->thresh / U24 : 1,
                .p_texture = q->tex / U24,
                .sigma_d = q->sigma,
                .disparity = q->d0,
        };
        if (q->fly) {
                const alt_fly *f = &plan->fly[q->fly - 1];
                ret->p_fly = f->thresh / U24;
                ret->z_near = f->z_near;
                ret->z_far = f->z_far;
        }
        return 0;
}
