/* Per-pixel features: geometry from the back-projected proxy GT, depth edges, visibility
 * scans, photometric window statistics. Single-threaded and O(pixels·radius); about 0.2 s
 * at 848×480 (-O2), once per scene, small next to consolidation. */
#include "daemon/noise/features.h"

#include <errno.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "common/util.h"

#define DEG (180.0 / M_PI)

static const rsd_feature_info_t feature_table[_RSD_FEAT_MAX] = {
        [RSD_FEAT_Z] = { "z", "m", 0.0f, 6.0f, 24, false, "proxy-GT depth" },
        [RSD_FEAT_DISPARITY] = { "disparity", "px", 0.0f, 128.0f, 32, false, "fx*B/z" },
        [RSD_FEAT_SUBPIXEL_PHASE] = { "subpixel_phase", "1", 0.0f, 1.0f, 16, false, "frac(disparity)" },
        [RSD_FEAT_BAND] = { "band", "px", -64.0f, 64.0f, 32, false, "u - fx*B/z; < 0 inside the left invalid band" },
        [RSD_FEAT_NORMAL_X] = { "normal_x", "1", -1.0f, 1.0f, 20, false, "unit normal x (camera frame, facing the camera)" },
        [RSD_FEAT_NORMAL_Y] = { "normal_y", "1", -1.0f, 1.0f, 20, false, "unit normal y" },
        [RSD_FEAT_NORMAL_Z] = { "normal_z", "1", -1.0f, 1.0f, 20, false, "unit normal z" },
        [RSD_FEAT_THETA] = { "theta", "deg", 0.0f, 90.0f, 18, false, "incidence angle between normal and viewing ray" },
        [RSD_FEAT_THETA_X] = { "theta_x", "deg", -90.0f, 90.0f, 36, false, "slant along the baseline; > 0 when depth grows with u" },
        [RSD_FEAT_THETA_Y] = { "theta_y", "deg", -90.0f, 90.0f, 36, false, "slant across the baseline; > 0 when depth grows with v" },
        [RSD_FEAT_EDGE_DIST] = { "edge_dist", "px", 0.0f, 32.0f, 32, false, "Euclidean distance to the nearest depth-edge pixel" },
        [RSD_FEAT_EDGE_OFFSET] = { "edge_offset", "px", -32.0f, 32.0f, 64, false, "signed column offset to the nearest horizontal jump's nearer surface; < 0 edge to the right" },
        [RSD_FEAT_EDGE_SIDE] = { "edge_side", "1", -1.0f, 1.0f, 3, true, "+1 on the nearer surface of that jump, -1 on the farther" },
        [RSD_FEAT_VISIBLE] = { "visible", "1", 0.0f, 1.0f, 2, true, "seen by the second imager (geometric shadow test)" },
        [RSD_FEAT_PROJECTOR_LIT] = { "projector_lit", "1", 0.0f, 1.0f, 2, true, "seen by the projector (same test, projector baseline)" },
        [RSD_FEAT_LUMA] = { "luma", "1", 0.0f, 1.0f, 20, false, "linear-light Rec. 709 luminance of the colour median" },
        [RSD_FEAT_TEXTURE] = { "texture", "1", 0.0f, 0.25f, 25, false, "std of luma over the texture window" },
        [RSD_FEAT_HIGHLIGHT] = { "highlight", "1", 0.0f, 1.0f, 10, false, "fraction of colour channels >= saturation level in the window" },
        [RSD_FEAT_IR] = { "ir", "1", 0.0f, 1.0f, 20, false, "left IR / 255" },
        [RSD_FEAT_IR_TEXTURE] = { "ir_texture", "1", 0.0f, 0.25f, 25, false, "std of IR / 255 over the texture window" },
        [RSD_FEAT_IR_SATURATION] = { "ir_saturation", "1", 0.0f, 1.0f, 10, false, "fraction of IR >= saturation level in the window" },
        [RSD_FEAT_COLUMN] = { "column", "px", 0.0f, 1280.0f, 32, false, "u" },
        [RSD_FEAT_ROW] = { "row", "px", 0.0f, 720.0f, 24, false, "v" },
        [RSD_FEAT_BORDER_DIST] = { "border_dist", "px", 0.0f, 64.0f, 32, false, "distance to the nearest image border" },
        [RSD_FEAT_FOV_ANGLE] = { "fov_angle", "deg", 0.0f, 60.0f, 12, false, "angle of the viewing ray from the optical axis" },
        [RSD_FEAT_GT_CLASS] = { "gt_class", "1", 0.0f, 2.0f, 3, true, "0 hole, 1 measured, 2 filled" },
};

const rsd_feature_info_t *rsd_feature_info(rsd_feature_id id) {
        return id >= 0 && id < _RSD_FEAT_MAX ? &feature_table[id] : NULL;
}

const char *rsd_feature_id_to_string(rsd_feature_id id) {
        return id >= 0 && id < _RSD_FEAT_MAX ? feature_table[id].name : NULL;
}

rsd_feature_id rsd_feature_id_from_string(const char *s) {
        if (!s)
                return _RSD_FEAT_INVALID;
        for (int i = 0; i < _RSD_FEAT_MAX; i++)
                if (strcmp(feature_table[i].name, s) == 0)
                        return (rsd_feature_id)i;
        return _RSD_FEAT_INVALID;
}

void rsd_features_params_init(rsd_features_params *p) {
        *p = (rsd_features_params){
                .edge_rel_jump = 0.05,
                .edge_min_disp_px = 0.0,
                .normal_radius = 2,
                .texture_radius = 3,
                .saturation_level = 250,
                .projector_baseline_m = 0.0,
        };
}

int rsd_features_params_check(const rsd_features_params *p) {
        if (!p)
                return -EINVAL;
        if (!(p->edge_rel_jump > 0 && p->edge_rel_jump < 10))
                return -EINVAL;
        if (!(p->edge_min_disp_px >= 0 && p->edge_min_disp_px < 1000))
                return -EINVAL;
        if (p->normal_radius < 1 || p->normal_radius > 32)
                return -EINVAL;
        if (p->texture_radius < 1 || p->texture_radius > 64)
                return -EINVAL;
        if (p->saturation_level < 1 || p->saturation_level > 255)
                return -EINVAL;
        if (!isfinite(p->projector_baseline_m) || fabs(p->projector_baseline_m) > 10)
                return -EINVAL;
        return 0;
}

static inline bool depth_ok(float z) {
        return isfinite(z) && z > 0;
}

static bool sizes_ok(int width, int height) {
        return width > 0 && height > 0 && (int64_t)width * height <= RSD_FEATURES_MAX_PIXELS;
}

int rsd_features_visibility(int width, int height, const float *depth_m, double fx,
                            double baseline_m, float *out) {
        if (!sizes_ok(width, height) || !depth_m || !out || !(fx > 0) || !isfinite(baseline_m) ||
            baseline_m == 0)
                return -EINVAL;
        /* Tolerance in px: a plane has u − d monotonic but float rounding can make
         * neighbours tie; only a real ordering violation hides a pixel. */
        const double eps = 1e-4;
        double fb = fx * baseline_m;
        for (int v = 0; v < height; v++) {
                const float *zr = depth_m + (size_t)v * width;
                float *o = out + (size_t)v * width;
                if (baseline_m > 0) {
                        /* Viewpoint to the right: occluders are to the right of the pixel. */
                        double m = INFINITY;
                        for (int u = width - 1; u >= 0; u--) {
                                if (!depth_ok(zr[u])) {
                                        o[u] = NAN;
                                        continue;
                                }
                                double x2 = u - fb / zr[u];
                                o[u] = m < x2 - eps ? 0.0f : 1.0f;
                                if (x2 < m)
                                        m = x2;
                        }
                } else {
                        double m = -INFINITY;
                        for (int u = 0; u < width; u++) {
                                if (!depth_ok(zr[u])) {
                                        o[u] = NAN;
                                        continue;
                                }
                                double x2 = u - fb / zr[u];
                                o[u] = m > x2 + eps ? 0.0f : 1.0f;
                                if (x2 > m)
                                        m = x2;
                        }
                }
        }
        return 0;
}

/* 1-D squared distance transform of f (Felzenszwalb & Huttenlocher 2012). v, zz are
 * scratch of n and n + 1. Doubles because non-features carry 1e20 and q² must survive. */
static void edt_1d(const double *f, int n, double *d, int *v, double *zz) {
        int k = 0;
        v[0] = 0;
        zz[0] = -INFINITY;
        zz[1] = INFINITY;
        for (int q = 1; q < n; q++) {
                double s;
                /* zz[0] = −∞ stops the pop at k = 0 */
                for (;;) {
                        int p = v[k];
                        s = ((f[q] + (double)q * q) - (f[p] + (double)p * p)) / (2.0 * (q - p));
                        if (s > zz[k])
                                break;
                        k--;
                }
                k++;
                v[k] = q;
                zz[k] = s;
                zz[k + 1] = INFINITY;
        }
        k = 0;
        for (int q = 0; q < n; q++) {
                while (zz[k + 1] < q)
                        k++;
                double dq = q - v[k];
                d[q] = dq * dq + f[v[k]];
        }
}

int rsd_features_distance(int width, int height, const uint8_t *mask, float *out) {
        if (!sizes_ok(width, height) || !mask || !out)
                return -EINVAL;
        const double big = 1e20;
        size_t n = (size_t)width * height;
        int len = RSD_MAX(width, height);
        double *g = malloc(n * sizeof(double));
        double *f = malloc((size_t)len * sizeof(double));
        double *d = malloc((size_t)len * sizeof(double));
        double *zz = malloc(((size_t)len + 1) * sizeof(double));
        int *v = malloc((size_t)len * sizeof(int));
        int r = 0;
        if (!g || !f || !d || !zz || !v) {
                r = -ENOMEM;
                goto finish;
        }
        /* Columns, then rows: the squared EDT separates. */
        for (int x = 0; x < width; x++) {
                for (int y = 0; y < height; y++)
                        f[y] = mask[(size_t)y * width + x] ? 0.0 : big;
                edt_1d(f, height, d, v, zz);
                for (int y = 0; y < height; y++)
                        g[(size_t)y * width + x] = d[y];
        }
        for (int y = 0; y < height; y++) {
                edt_1d(g + (size_t)y * width, width, d, v, zz);
                for (int x = 0; x < width; x++)
                        out[(size_t)y * width + x] = d[x] >= big * 0.5 ? RSD_FEATURE_FAR : (float)sqrt(d[x]);
        }
finish:
        free(g);
        free(f);
        free(d);
        free(zz);
        free(v);
        return r;
}

typedef struct edge_ctx {
        double rel, min_disp, fb;
} edge_ctx;

static bool is_jump(const edge_ctx *e, float za, float zb) {
        if (!depth_ok(za) || !depth_ok(zb))
                return false;   /* a hole boundary is unknown, not an edge */
        double lo = RSD_MIN(za, zb), hi = RSD_MAX(za, zb);
        if (hi - lo <= e->rel * lo)
                return false;
        return e->fb / lo - e->fb / hi > e->min_disp;
}

/* Tangent endpoints along one axis: walk up to r px each way while the chain stays on one
 * surface (valid, no jump between consecutive pixels), so differences never cross an edge. */
static void reach(const float *z, const uint8_t *cls, int width, int height, int u, int v, int du, int dv,
                  int r, const edge_ctx *e, int *ret_u, int *ret_v) {
        int cu = u, cv = v;
        for (int k = 1; k <= r; k++) {
                int nu = u + k * du, nv = v + k * dv;
                if (nu < 0 || nv < 0 || nu >= width || nv >= height)
                        break;
                if (is_jump(e, z[(size_t)cv * width + cu], z[(size_t)nv * width + nu]) ||
                    !depth_ok(z[(size_t)nv * width + nu]) || (cls && cls[(size_t)nv * width + nu] != 1))
                        break;
                cu = nu;
                cv = nv;
        }
        *ret_u = cu;
        *ret_v = cv;
}

static void backproject(const rsd_features_input *in, int u, int v, double P[3]) {
        double z = in->depth_m[(size_t)v * in->width + u];
        P[0] = (u - in->cx) / in->fx * z;
        P[1] = (v - in->cy) / in->fy * z;
        P[2] = z;
}

static void compute_normals(const rsd_features_input *in, const edge_ctx *e, int r,
                            rsd_features *f) {
        int w = in->width, h = in->height;
        float *nx = rsd_features_plane(f, RSD_FEAT_NORMAL_X), *ny = rsd_features_plane(f, RSD_FEAT_NORMAL_Y),
              *nz = rsd_features_plane(f, RSD_FEAT_NORMAL_Z), *th = rsd_features_plane(f, RSD_FEAT_THETA),
              *thx = rsd_features_plane(f, RSD_FEAT_THETA_X), *thy = rsd_features_plane(f, RSD_FEAT_THETA_Y);
        for (int v = 0; v < h; v++)
                for (int u = 0; u < w; u++) {
                        size_t i = (size_t)v * w + u;
                        /* a filled pixel's depth is the fill's guess (a smooth ramp across a
                         * shadow or a dropout), not a surface: no normal there, and none through it */
                        const uint8_t *cls = in->pixel_class;
                        if (!depth_ok(in->depth_m[i]) || (cls && cls[i] != 1))
                                continue;
                        int u0, v0, u1, v1, u2, v2, u3, v3;
                        reach(in->depth_m, cls, w, h, u, v, -1, 0, r, e, &u0, &v0);
                        reach(in->depth_m, cls, w, h, u, v, +1, 0, r, e, &u1, &v1);
                        reach(in->depth_m, cls, w, h, u, v, 0, -1, r, e, &u2, &v2);
                        reach(in->depth_m, cls, w, h, u, v, 0, +1, r, e, &u3, &v3);
                        if (u0 == u1 || v2 == v3)
                                continue;       /* an isolated column or row: no normal */
                        double a[3], b[3], c[3], dd[3], tx[3], ty[3], n[3], P[3];
                        backproject(in, u0, v0, a);
                        backproject(in, u1, v1, b);
                        backproject(in, u2, v2, c);
                        backproject(in, u3, v3, dd);
                        backproject(in, u, v, P);
                        for (int k = 0; k < 3; k++) {
                                tx[k] = b[k] - a[k];
                                ty[k] = dd[k] - c[k];
                        }
                        n[0] = tx[1] * ty[2] - tx[2] * ty[1];
                        n[1] = tx[2] * ty[0] - tx[0] * ty[2];
                        n[2] = tx[0] * ty[1] - tx[1] * ty[0];
                        double nn = sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
                        double pn = sqrt(P[0] * P[0] + P[1] * P[1] + P[2] * P[2]);
                        if (!(nn > 0) || !(pn > 0))
                                continue;
                        double s = (n[0] * P[0] + n[1] * P[1] + n[2] * P[2]) > 0 ? -1.0 / nn : 1.0 / nn;
                        for (int k = 0; k < 3; k++)
                                n[k] *= s;
                        /* Frame aligned with the viewing ray: ez along the ray, ex the baseline
                         * direction made orthogonal to it, ey = ez × ex (points down-ish). */
                        double ez[3] = { P[0] / pn, P[1] / pn, P[2] / pn };
                        double ex[3] = { 1.0 - ez[0] * ez[0], -ez[0] * ez[1], -ez[0] * ez[2] };
                        double exn = sqrt(ex[0] * ex[0] + ex[1] * ex[1] + ex[2] * ex[2]);
                        for (int k = 0; k < 3; k++)
                                ex[k] /= exn;
                        double ey[3] = { ez[1] * ex[2] - ez[2] * ex[1], ez[2] * ex[0] - ez[0] * ex[2],
                                         ez[0] * ex[1] - ez[1] * ex[0] };
                        double px = n[0] * ex[0] + n[1] * ex[1] + n[2] * ex[2];
                        double py = n[0] * ey[0] + n[1] * ey[1] + n[2] * ey[2];
                        double pz = n[0] * ez[0] + n[1] * ez[1] + n[2] * ez[2];     /* <= 0 */
                        nx[i] = (float)n[0];
                        ny[i] = (float)n[1];
                        nz[i] = (float)n[2];
                        th[i] = (float)(acos(RSD_MIN(1.0, fabs(pz))) * DEG);
                        thx[i] = (float)(atan2(px, -pz) * DEG);
                        thy[i] = (float)(atan2(py, -pz) * DEG);
                }
}

/* Nearest horizontal jump per row: offset u − u_e to the nearer surface's first column,
 * side +1 on the nearer surface, −1 on the farther. */
static int compute_edge_offset(const rsd_features_input *in, const edge_ctx *e, rsd_features *f) {
        int w = in->width, h = in->height;
        float *off = rsd_features_plane(f, RSD_FEAT_EDGE_OFFSET), *side = rsd_features_plane(f, RSD_FEAT_EDGE_SIDE);
        int *ue = malloc((size_t)w * sizeof(int));             /* first column of the nearer surface */
        int *jx = malloc((size_t)w * sizeof(int));             /* jump between jx and jx + 1 */
        if (!ue || !jx) {
                free(ue);
                free(jx);
                return -ENOMEM;
        }
        for (int v = 0; v < h; v++) {
                const float *z = in->depth_m + (size_t)v * w;
                int nj = 0;
                for (int u = 0; u + 1 < w; u++)
                        if (is_jump(e, z[u], z[u + 1])) {
                                jx[nj] = u;
                                ue[nj] = z[u + 1] < z[u] ? u + 1 : u;
                                nj++;
                        }
                int k = 0;
                for (int u = 0; u < w; u++) {
                        size_t i = (size_t)v * w + u;
                        if (!depth_ok(z[u]))
                                continue;
                        if (nj == 0) {
                                off[i] = RSD_FEATURE_FAR;
                                continue;
                        }
                        /* Jumps sit at jx + 0.5; advance while the next one is at least as
                         * close (ties go to the right-hand jump, where shadows fall). */
                        while (k + 1 < nj && fabs(jx[k + 1] + 0.5 - u) <= fabs(jx[k] + 0.5 - u))
                                k++;
                        off[i] = (float)(u - ue[k]);
                        bool near_right = ue[k] == jx[k] + 1;
                        side[i] = (near_right ? u > jx[k] : u <= jx[k]) ? 1.0f : -1.0f;
                }
        }
        free(ue);
        free(jx);
        return 0;
}

/* Mean and std of src over a (2r+1)² window clipped to the image, via integral images;
 * src must be finite everywhere. Either output may be NULL. */
static int box_stats(int w, int h, const float *src, int r, float *ret_mean, float *ret_std) {
        size_t W = (size_t)w + 1;
        double *s1 = calloc(W * (h + 1), sizeof(double));
        double *s2 = calloc(W * (h + 1), sizeof(double));
        if (!s1 || !s2) {
                free(s1);
                free(s2);
                return -ENOMEM;
        }
        for (int y = 0; y < h; y++) {
                double a = 0, b = 0;
                for (int x = 0; x < w; x++) {
                        double val = src[(size_t)y * w + x];
                        a += val;
                        b += val * val;
                        s1[(y + 1) * W + x + 1] = s1[y * W + x + 1] + a;
                        s2[(y + 1) * W + x + 1] = s2[y * W + x + 1] + b;
                }
        }
        for (int y = 0; y < h; y++) {
                int y0 = RSD_MAX(0, y - r), y1 = RSD_MIN(h, y + r + 1);
                for (int x = 0; x < w; x++) {
                        int x0 = RSD_MAX(0, x - r), x1 = RSD_MIN(w, x + r + 1);
                        double n = (double)(y1 - y0) * (x1 - x0);
                        double a = s1[y1 * W + x1] - s1[y0 * W + x1] - s1[y1 * W + x0] + s1[y0 * W + x0];
                        double b = s2[y1 * W + x1] - s2[y0 * W + x1] - s2[y1 * W + x0] + s2[y0 * W + x0];
                        double m = a / n, var = b / n - m * m;
                        if (ret_mean)
                                ret_mean[(size_t)y * w + x] = (float)m;
                        if (ret_std)
                                ret_std[(size_t)y * w + x] = (float)sqrt(var > 0 ? var : 0);
                }
        }
        free(s1);
        free(s2);
        return 0;
}

static double srgb_to_linear(double c) {
        return c <= 0.04045 ? c / 12.92 : pow((c + 0.055) / 1.055, 2.4);
}

static int compute_photometric(const rsd_features_input *in, const rsd_features_params *p,
                               rsd_features *f, float *tmp) {
        int w = in->width, h = in->height, r;
        size_t n = (size_t)w * h;
        if (in->color) {
                float lut[256];
                for (int k = 0; k < 256; k++)
                        lut[k] = (float)srgb_to_linear(k / 255.0);
                float *L = rsd_features_plane(f, RSD_FEAT_LUMA);
                for (size_t i = 0; i < n; i++) {
                        const uint8_t *c = in->color + 3 * i;
                        L[i] = 0.2126f * lut[c[0]] + 0.7152f * lut[c[1]] + 0.0722f * lut[c[2]];
                        tmp[i] = ((c[0] >= p->saturation_level) + (c[1] >= p->saturation_level) +
                                  (c[2] >= p->saturation_level)) / 3.0f;
                }
                r = box_stats(w, h, L, p->texture_radius, NULL, rsd_features_plane(f, RSD_FEAT_TEXTURE));
                if (r < 0)
                        return r;
                r = box_stats(w, h, tmp, p->texture_radius, rsd_features_plane(f, RSD_FEAT_HIGHLIGHT), NULL);
                if (r < 0)
                        return r;
        }
        if (in->ir) {
                float *I = rsd_features_plane(f, RSD_FEAT_IR);
                for (size_t i = 0; i < n; i++) {
                        I[i] = in->ir[i] / 255.0f;
                        tmp[i] = in->ir[i] >= p->saturation_level;
                }
                r = box_stats(w, h, I, p->texture_radius, NULL, rsd_features_plane(f, RSD_FEAT_IR_TEXTURE));
                if (r < 0)
                        return r;
                r = box_stats(w, h, tmp, p->texture_radius, rsd_features_plane(f, RSD_FEAT_IR_SATURATION), NULL);
                if (r < 0)
                        return r;
        }
        return 0;
}

int rsd_features_compute(const rsd_features_input *in, const rsd_features_params *p,
                         rsd_features *ret) {
        rsd_features_params defaults;
        int r;

        if (!p) {
                rsd_features_params_init(&defaults);
                p = &defaults;
        }
        if (!in || !ret || !in->depth_m || !sizes_ok(in->width, in->height))
                return -EINVAL;
        if (!(in->fx > 0) || !(in->fy > 0) || !isfinite(in->cx) || !isfinite(in->cy) ||
            !(in->baseline_m > 0) || !isfinite(in->fx) || !isfinite(in->fy) || !isfinite(in->baseline_m))
                return -EINVAL;
        r = rsd_features_params_check(p);
        if (r < 0)
                return r;

        int w = in->width, h = in->height;
        size_t n = (size_t)w * h;
        rsd_features f = { .width = w, .height = h };
        f.data = malloc(n * _RSD_FEAT_MAX * sizeof(float));
        float *tmp = malloc(n * sizeof(float));
        uint8_t *edge = calloc(n, 1);
        if (!f.data || !tmp || !edge) {
                r = -ENOMEM;
                goto fail;
        }
        for (size_t i = 0; i < n * _RSD_FEAT_MAX; i++)
                f.data[i] = NAN;

        edge_ctx e = { .rel = p->edge_rel_jump, .min_disp = p->edge_min_disp_px, .fb = in->fx * in->baseline_m };
        float *Z = rsd_features_plane(&f, RSD_FEAT_Z), *D = rsd_features_plane(&f, RSD_FEAT_DISPARITY),
              *PH = rsd_features_plane(&f, RSD_FEAT_SUBPIXEL_PHASE), *BA = rsd_features_plane(&f, RSD_FEAT_BAND),
              *CO = rsd_features_plane(&f, RSD_FEAT_COLUMN), *RO = rsd_features_plane(&f, RSD_FEAT_ROW),
              *BD = rsd_features_plane(&f, RSD_FEAT_BORDER_DIST), *FOV = rsd_features_plane(&f, RSD_FEAT_FOV_ANGLE),
              *GC = rsd_features_plane(&f, RSD_FEAT_GT_CLASS);
        for (int v = 0; v < h; v++)
                for (int u = 0; u < w; u++) {
                        size_t i = (size_t)v * w + u;
                        float z = in->depth_m[i];
                        bool ok = depth_ok(z);
                        CO[i] = (float)u;
                        RO[i] = (float)v;
                        BD[i] = (float)RSD_MIN(RSD_MIN(u, v), RSD_MIN(w - 1 - u, h - 1 - v));
                        double xn = (u - in->cx) / in->fx, yn = (v - in->cy) / in->fy;
                        FOV[i] = (float)(atan(sqrt(xn * xn + yn * yn)) * DEG);
                        GC[i] = in->pixel_class ? (float)in->pixel_class[i] : (ok ? 1.0f : 0.0f);
                        if (!ok)
                                continue;
                        double d = e.fb / z;
                        Z[i] = z;
                        D[i] = (float)d;
                        PH[i] = (float)(d - floor(d));
                        BA[i] = (float)(u - d);
                        /* Mark both pixels of a jump with their right and lower neighbours. */
                        if (u + 1 < w && is_jump(&e, z, in->depth_m[i + 1]))
                                edge[i] = edge[i + 1] = 1;
                        if (v + 1 < h && is_jump(&e, z, in->depth_m[i + w]))
                                edge[i] = edge[i + w] = 1;
                }

        compute_normals(in, &e, p->normal_radius, &f);

        float *ED = rsd_features_plane(&f, RSD_FEAT_EDGE_DIST);
        r = rsd_features_distance(w, h, edge, ED);
        if (r < 0)
                goto fail;
        for (size_t i = 0; i < n; i++)
                if (!depth_ok(in->depth_m[i]))
                        ED[i] = NAN;
        r = compute_edge_offset(in, &e, &f);
        if (r < 0)
                goto fail;

        r = rsd_features_visibility(w, h, in->depth_m, in->fx, in->baseline_m, rsd_features_plane(&f, RSD_FEAT_VISIBLE));
        if (r < 0)
                goto fail;
        if (p->projector_baseline_m != 0) {
                r = rsd_features_visibility(w, h, in->depth_m, in->fx, p->projector_baseline_m,
                                            rsd_features_plane(&f, RSD_FEAT_PROJECTOR_LIT));
                if (r < 0)
                        goto fail;
        }

        r = compute_photometric(in, p, &f, tmp);
        if (r < 0)
                goto fail;

        free(tmp);
        free(edge);
        *ret = f;
        return 0;
fail:
        free(f.data);
        free(tmp);
        free(edge);
        return r;
}

void rsd_features_free(rsd_features *f) {
        if (!f)
                return;
        free(f->data);
        f->data = NULL;
}
