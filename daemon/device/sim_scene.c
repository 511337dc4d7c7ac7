/* Simulated D415/D435: scenes, ray caster and noise effects. See sim_scene.h. */
#include "daemon/device/sim_scene.h"

#include <math.h>
#include <pthread.h>
#include <stdlib.h>
#include <string.h>
#include <strings.h>

#define SIM_MAX_PRIMS 256
#define DEG (M_PI / 180.0)

/* ---- models and views ---------------------------------------------------------------- */

static const struct {
        const char *name;
        double baseline_m;
        double hfov_wide_deg, hfov_43_deg;
} sim_models[_RSD_SIM_MODEL_MAX] = {
        [RSD_SIM_D435] = { "D435", 0.050, 87.0, 75.0 },
        [RSD_SIM_D415] = { "D415", 0.055, 65.0, 50.0 },
};

const char *rsd_sim_model_to_string(rsd_sim_model m) {
        if (m < 0 || m >= _RSD_SIM_MODEL_MAX)
                return NULL;
        return sim_models[m].name;
}

rsd_sim_model rsd_sim_model_from_string(const char *s) {
        if (!s)
                return _RSD_SIM_MODEL_INVALID;
        for (int m = 0; m < _RSD_SIM_MODEL_MAX; m++)
                if (strcasecmp(s, sim_models[m].name) == 0)
                        return m;
        return _RSD_SIM_MODEL_INVALID;
}

double rsd_sim_model_baseline_m(rsd_sim_model m) {
        if (m < 0 || m >= _RSD_SIM_MODEL_MAX)
                return 0;
        return sim_models[m].baseline_m;
}

double rsd_sim_model_hfov_deg(rsd_sim_model m, int width, int height) {
        if (m < 0 || m >= _RSD_SIM_MODEL_MAX || width <= 0 || height <= 0)
                return 0;
        return (double) width / height < 1.5 ? sim_models[m].hfov_43_deg : sim_models[m].hfov_wide_deg;
}

void rsd_sim_view_init(rsd_sim_view *v, rsd_sim_model m, int width, int height) {
        double hfov = rsd_sim_model_hfov_deg(m, width, height) * DEG;

        *v = (rsd_sim_view) {
                .width = width,
                .height = height,
                .fx = 0.5 * width / tan(0.5 * hfov),
                .cx = 0.5 * (width - 1),   /* pixel centres at integer coordinates */
                .cy = 0.5 * (height - 1),
                .baseline_m = rsd_sim_model_baseline_m(m),
                .depth_scale = 0.001,
        };
        v->fy = v->fx;
}

void rsd_sim_view_apply_unit_offset(rsd_sim_view *v, uint64_t unit_seed) {
        uint64_t h = rsd_hash64(unit_seed ^ 0x9c0ffee5eedull);
        double ox = ((double) (h & 0xffffffff) / 4294967296.0 - 0.5) * 0.008;
        double oy = ((double) (h >> 32) / 4294967296.0 - 0.5) * 0.008;

        v->cx += ox * v->width;
        v->cy += oy * v->height;
}

/* ---- vectors ------------------------------------------------------------------------- */

typedef struct vec3 {
        double x, y, z;
} vec3;

static inline vec3 v3(double x, double y, double z) { return (vec3) { x, y, z }; }
static inline vec3 v3_add(vec3 a, vec3 b) { return v3(a.x + b.x, a.y + b.y, a.z + b.z); }
static inline vec3 v3_sub(vec3 a, vec3 b) { return v3(a.x - b.x, a.y - b.y, a.z - b.z); }
static inline vec3 v3_scale(vec3 a, double k) { return v3(a.x * k, a.y * k, a.z * k); }
static inline double v3_dot(vec3 a, vec3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
static inline vec3 v3_cross(vec3 a, vec3 b) {
        return v3(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x);
}
static inline vec3 v3_normalize(vec3 a) {
        double l = sqrt(v3_dot(a, a));
        return l > 0 ? v3_scale(a, 1.0 / l) : a;
}
static inline vec3 v3_from(const double a[3]) { return v3(a[0], a[1], a[2]); }

/* Row-major 3×3 whose columns are the local axes in the parent frame. */
static inline vec3 mat_mul(const double R[9], vec3 a) {
        return v3(R[0] * a.x + R[1] * a.y + R[2] * a.z,
                  R[3] * a.x + R[4] * a.y + R[5] * a.z,
                  R[6] * a.x + R[7] * a.y + R[8] * a.z);
}
static inline vec3 mat_tmul(const double R[9], vec3 a) {
        return v3(R[0] * a.x + R[3] * a.y + R[6] * a.z,
                  R[1] * a.x + R[4] * a.y + R[7] * a.z,
                  R[2] * a.x + R[5] * a.y + R[8] * a.z);
}

/* R = R_y(yaw)·R_x(pitch): yaw > 0 turns +z towards +x, pitch > 0 turns +z towards +y (down). */
static void mat_yaw_pitch(double R[9], double yaw, double pitch) {
        double cy = cos(yaw), sy = sin(yaw), cp = cos(pitch), sp = sin(pitch);
        double ry[9] = { cy, 0, sy, 0, 1, 0, -sy, 0, cy };
        double rp[9] = { 1, 0, 0, 0, cp, sp, 0, -sp, cp };

        for (int i = 0; i < 3; i++)
                for (int j = 0; j < 3; j++)
                        R[i * 3 + j] = ry[i * 3] * rp[j] + ry[i * 3 + 1] * rp[3 + j] + ry[i * 3 + 2] * rp[6 + j];
}

/* ---- primitives ---------------------------------------------------------------------- */

typedef enum prim_type {
        PRIM_PLANE,
        PRIM_BOX,
        PRIM_CYLINDER,
        PRIM_SPHERE,
} prim_type;

typedef struct sim_prim {
        prim_type type;
        vec3 c;              /* plane: a point on it; others: centre */
        vec3 n, t1, t2;      /* plane: unit normal and tangents (patch coordinates) */
        double R[9];         /* box: local → world */
        vec3 half;           /* box: half extents; cylinder: y = half height */
        double radius;       /* cylinder, sphere */
        double bound2;       /* squared bounding-sphere radius; 0 = unbounded (plane) */
        bool room_wall;      /* bounds a convex room: never between two points inside it */
        rsd_sim_material mat;
        uint32_t id;
} sim_prim;

struct rsd_sim_scene {
        sim_prim *prims;
        size_t n, cap;
        vec3 cam_pos;
        double cam_R[9];
        vec3 light;
        double light_power, ambient;
};

typedef struct sim_hit {
        double t;
        int face;
        const sim_prim *prim;
} sim_hit;

/* Each intersector returns the nearest t in (tmin, tmax), or false. d need not be unit. */
static bool isect_plane(const sim_prim *p, vec3 o, vec3 d, double tmin, double tmax, sim_hit *h) {
        double den = v3_dot(d, p->n), t;

        if (fabs(den) < 1e-15)
                return false;
        t = v3_dot(v3_sub(p->c, o), p->n) / den;
        if (!(t > tmin && t < tmax))
                return false;
        h->t = t;
        h->face = 0;
        return true;
}

static bool isect_box(const sim_prim *p, vec3 o, vec3 d, double tmin, double tmax, sim_hit *h) {
        vec3 ol = mat_tmul(p->R, v3_sub(o, p->c)), dl = mat_tmul(p->R, d);
        double oa[3] = { ol.x, ol.y, ol.z }, da[3] = { dl.x, dl.y, dl.z }, ha[3] = { p->half.x, p->half.y, p->half.z };
        double tn = -INFINITY, tf = INFINITY;
        int fn = -1, ff = -1;

        for (int k = 0; k < 3; k++) {
                if (fabs(da[k]) < 1e-15) {
                        if (fabs(oa[k]) > ha[k])
                                return false;
                        continue;
                }
                double inv = 1.0 / da[k];
                double t1 = (-ha[k] - oa[k]) * inv, t2 = (ha[k] - oa[k]) * inv;
                /* face 2k is the −half side, 2k+1 the +half side */
                int f1 = 2 * k, f2 = 2 * k + 1;
                if (t1 > t2) {
                        double t = t1; t1 = t2; t2 = t;
                        int f = f1; f1 = f2; f2 = f;
                }
                if (t1 > tn) {
                        tn = t1;
                        fn = f1;
                }
                if (t2 < tf) {
                        tf = t2;
                        ff = f2;
                }
                if (tn > tf)
                        return false;
        }
        if (tn > tmin && tn < tmax) {
                h->t = tn;
                h->face = fn;
                return true;
        }
        if (tf > tmin && tf < tmax) {   /* the ray starts inside */
                h->t = tf;
                h->face = ff;
                return true;
        }
        return false;
}

static bool isect_cylinder(const sim_prim *p, vec3 o, vec3 d, double tmin, double tmax, sim_hit *h) {
        double ox = o.x - p->c.x, oy = o.y - p->c.y, oz = o.z - p->c.z, r = p->radius, hh = p->half.y;
        double best = tmax;
        int face = -1;

        /* side: face 0 */
        double a = d.x * d.x + d.z * d.z;
        if (a > 1e-15) {
                double b = 2 * (ox * d.x + oz * d.z), c = ox * ox + oz * oz - r * r;
                double disc = b * b - 4 * a * c;
                if (disc >= 0) {
                        double sq = sqrt(disc);
                        double ts[2] = { (-b - sq) / (2 * a), (-b + sq) / (2 * a) };
                        for (int i = 0; i < 2; i++) {
                                double t = ts[i];
                                if (t > tmin && t < best && fabs(oy + t * d.y) <= hh) {
                                        best = t;
                                        face = 0;
                                        break;
                                }
                        }
                }
        }
        /* caps: face 1 at y = −hh (top, y is down), face 2 at y = +hh */
        if (fabs(d.y) > 1e-15)
                for (int i = 0; i < 2; i++) {
                        double yc = i == 0 ? -hh : hh, t = (yc - oy) / d.y;
                        if (t > tmin && t < best) {
                                double x = ox + t * d.x, z = oz + t * d.z;
                                if (x * x + z * z <= r * r) {
                                        best = t;
                                        face = 1 + i;
                                }
                        }
                }
        if (face < 0)
                return false;
        h->t = best;
        h->face = face;
        return true;
}

static bool isect_sphere(const sim_prim *p, vec3 o, vec3 d, double tmin, double tmax, sim_hit *h) {
        vec3 oc = v3_sub(o, p->c);
        double a = v3_dot(d, d), b = 2 * v3_dot(oc, d), c = v3_dot(oc, oc) - p->radius * p->radius;
        double disc = b * b - 4 * a * c, sq, t;

        if (disc < 0)
                return false;
        sq = sqrt(disc);
        t = (-b - sq) / (2 * a);
        if (!(t > tmin && t < tmax)) {
                t = (-b + sq) / (2 * a);
                if (!(t > tmin && t < tmax))
                        return false;
        }
        h->t = t;
        h->face = 0;
        return true;
}

static inline bool isect_prim(const sim_prim *p, vec3 o, vec3 d, double dd, double tmin, double tmax, sim_hit *h) {
        if (p->bound2 > 0) {
                /* cheap reject: the line misses the bounding sphere */
                vec3 oc = v3_sub(p->c, o);
                double tca = v3_dot(oc, d);
                if (v3_dot(oc, oc) - tca * tca / dd > p->bound2)
                        return false;
        }
        switch (p->type) {
        case PRIM_PLANE:
                return isect_plane(p, o, d, tmin, tmax, h);
        case PRIM_BOX:
                return isect_box(p, o, d, tmin, tmax, h);
        case PRIM_CYLINDER:
                return isect_cylinder(p, o, d, tmin, tmax, h);
        case PRIM_SPHERE:
                return isect_sphere(p, o, d, tmin, tmax, h);
        }
        return false;
}

static vec3 prim_normal(const sim_prim *p, vec3 P, int face) {
        switch (p->type) {
        case PRIM_PLANE:
                return p->n;
        case PRIM_BOX: {
                double l[3] = { 0, 0, 0 };
                l[face / 2] = face & 1 ? 1 : -1;
                return mat_mul(p->R, v3(l[0], l[1], l[2]));
        }
        case PRIM_CYLINDER:
                if (face == 1)
                        return v3(0, -1, 0);
                if (face == 2)
                        return v3(0, 1, 0);
                return v3_normalize(v3(P.x - p->c.x, 0, P.z - p->c.z));
        case PRIM_SPHERE:
                return v3_normalize(v3_sub(P, p->c));
        }
        return v3(0, 0, -1);
}

/* Surface coordinates in metres, for the patchwork. */
static void prim_surface_coords(const sim_prim *p, vec3 P, int face, double *s, double *u) {
        vec3 r = v3_sub(P, p->c);

        switch (p->type) {
        case PRIM_PLANE:
                *s = v3_dot(r, p->t1);
                *u = v3_dot(r, p->t2);
                return;
        case PRIM_BOX: {
                vec3 l = mat_tmul(p->R, r);
                double la[3] = { l.x + p->half.x, l.y + p->half.y, l.z + p->half.z };
                int k = face / 2;
                *s = la[(k + 1) % 3];
                *u = la[(k + 2) % 3];
                return;
        }
        case PRIM_CYLINDER:
                if (face == 0) {
                        *s = atan2(r.z, r.x) * p->radius;
                        *u = r.y;
                } else {
                        *s = r.x;
                        *u = r.z;
                }
                return;
        case PRIM_SPHERE:
                *s = atan2(r.z, r.x) * p->radius;
                *u = asin(RSD_CLAMP(r.y / p->radius, -1.0, 1.0)) * p->radius;
                return;
        }
        *s = *u = 0;
}

/* ---- materials ----------------------------------------------------------------------- */

void rsd_sim_material_init(rsd_sim_material *m, float r, float g, float b) {
        *m = (rsd_sim_material) {
                .albedo = { r, g, b },
                .ir_albedo = 0.2126f * r + 0.7152f * g + 0.0722f * b,
                .shininess = 40,
        };
}

typedef struct sim_surface {
        float albedo[3];
        float ir, gloss, shininess;
        bool dark;
} sim_surface;

static inline double hash_unit(uint64_t h, int shift, int bits) {
        return (double) ((h >> shift) & ((1ull << bits) - 1)) / (double) (1ull << bits);
}

static void material_sample(const rsd_sim_material *m, uint32_t prim_id, int face, double s, double u,
                            sim_surface *out) {
        *out = (sim_surface) {
                .albedo = { m->albedo[0], m->albedo[1], m->albedo[2] },
                .ir = m->ir_albedo,
                .gloss = m->gloss,
                .shininess = m->shininess > 0 ? m->shininess : 40,
        };
        if (m->patch_m > 0) {
                int64_t i = (int64_t) floor(s / m->patch_m), j = (int64_t) floor(u / m->patch_m);
                uint64_t h = rsd_hash64(m->seed ^ rsd_hash64(((uint64_t) prim_id << 8 | (uint64_t) face) ^
                                                             rsd_hash64((uint64_t) i * 0x9e3779b97f4a7c15ull ^ (uint64_t) j)));
                double cls = hash_unit(h, 0, 16), bright = 0.7 + 0.6 * hash_unit(h, 16, 16);

                for (int k = 0; k < 3; k++)
                        out->albedo[k] = (float) RSD_MIN(0.95, out->albedo[k] * bright * (0.88 + 0.24 * hash_unit(h, 32 + 8 * k, 8)));
                out->ir = (float) RSD_MIN(0.95, out->ir * bright * (0.85 + 0.3 * hash_unit(h, 56, 8)));
                if (cls < m->dark_frac) {
                        for (int k = 0; k < 3; k++)
                                out->albedo[k] *= 0.06f;
                        out->ir *= 0.08f;
                } else if (cls < m->dark_frac + m->glossy_frac) {
                        out->gloss = RSD_MAX(out->gloss, 0.6f);
                        out->shininess = 60;
                }
        }
        out->dark = 0.2126f * out->albedo[0] + 0.7152f * out->albedo[1] + 0.0722f * out->albedo[2] < 0.08f;
}

/* ---- scenes -------------------------------------------------------------------------- */

int rsd_sim_scene_new(rsd_sim_scene **ret) {
        rsd_sim_scene *s = calloc(1, sizeof(*s));

        if (!s)
                return -ENOMEM;
        mat_yaw_pitch(s->cam_R, 0, 0);
        s->light_power = 4;
        s->ambient = 0.2;
        *ret = s;
        return 0;
}

rsd_sim_scene *rsd_sim_scene_free(rsd_sim_scene *s) {
        if (s) {
                free(s->prims);
                free(s);
        }
        return NULL;
}

void rsd_sim_scene_set_camera(rsd_sim_scene *s, const double pos[3], double yaw, double pitch) {
        s->cam_pos = v3_from(pos);
        mat_yaw_pitch(s->cam_R, yaw, pitch);
}

void rsd_sim_scene_set_light(rsd_sim_scene *s, const double pos[3], double power, double ambient) {
        s->light = v3_from(pos);
        s->light_power = power;
        s->ambient = ambient;
}

size_t rsd_sim_scene_count(const rsd_sim_scene *s) {
        return s->n;
}

static sim_prim *scene_push(rsd_sim_scene *s, prim_type type, const rsd_sim_material *m) {
        if (s->n >= SIM_MAX_PRIMS)
                return NULL;
        if (s->n == s->cap) {
                size_t cap = s->cap ? s->cap * 2 : 16;
                sim_prim *p = realloc(s->prims, cap * sizeof(*p));
                if (!p)
                        return NULL;
                s->prims = p;
                s->cap = cap;
        }
        sim_prim *p = &s->prims[s->n];
        *p = (sim_prim) { .type = type, .mat = *m, .id = (uint32_t) s->n };
        s->n++;
        return p;
}

#define PUSH_OR_FAIL(p, s, type, m)                                     \
        do {                                                            \
                if ((s)->n >= SIM_MAX_PRIMS)                            \
                        return -E2BIG;                                  \
                (p) = scene_push(s, type, m);                           \
                if (!(p))                                               \
                        return -ENOMEM;                                 \
        } while (0)

int rsd_sim_scene_add_plane(rsd_sim_scene *s, const double point[3], const double normal[3],
                            const rsd_sim_material *m) {
        vec3 n = v3_from(normal), a;
        sim_prim *p;

        if (v3_dot(n, n) < 1e-24)
                return -EINVAL;
        PUSH_OR_FAIL(p, s, PRIM_PLANE, m);
        p->c = v3_from(point);
        p->n = v3_normalize(n);
        a = fabs(p->n.y) < 0.9 ? v3(0, 1, 0) : v3(1, 0, 0);
        p->t1 = v3_normalize(v3_cross(p->n, a));
        p->t2 = v3_cross(p->n, p->t1);
        return 0;
}

int rsd_sim_scene_add_box(rsd_sim_scene *s, const double center[3], const double half[3],
                          double yaw, double pitch, const rsd_sim_material *m) {
        sim_prim *p;

        if (!(half[0] > 0 && half[1] > 0 && half[2] > 0))
                return -EINVAL;
        PUSH_OR_FAIL(p, s, PRIM_BOX, m);
        p->c = v3_from(center);
        p->half = v3_from(half);
        mat_yaw_pitch(p->R, yaw, pitch);
        p->bound2 = v3_dot(p->half, p->half) * 1.0001;
        return 0;
}

int rsd_sim_scene_add_cylinder(rsd_sim_scene *s, const double center[3], double radius,
                               double half_height, const rsd_sim_material *m) {
        sim_prim *p;

        if (!(radius > 0 && half_height > 0))
                return -EINVAL;
        PUSH_OR_FAIL(p, s, PRIM_CYLINDER, m);
        p->c = v3_from(center);
        p->radius = radius;
        p->half = v3(radius, half_height, radius);
        p->bound2 = (radius * radius + half_height * half_height) * 1.0001;
        return 0;
}

int rsd_sim_scene_add_sphere(rsd_sim_scene *s, const double center[3], double radius,
                             const rsd_sim_material *m) {
        sim_prim *p;

        if (!(radius > 0))
                return -EINVAL;
        PUSH_OR_FAIL(p, s, PRIM_SPHERE, m);
        p->c = v3_from(center);
        p->radius = radius;
        p->bound2 = radius * radius * 1.0001;
        return 0;
}

static double uni(rsd_rng *r, double lo, double hi) {
        return lo + (hi - lo) * rsd_rng_uniform(r);
}

static void random_material(rsd_rng *r, rsd_sim_material *m, double lo, double hi, double patch_lo,
                            double patch_hi, double dark, double glossy) {
        /* one draw per statement: argument and initializer-list evaluation order is
         * unspecified in C, and scenes must not depend on the compiler */
        float cr = (float) uni(r, lo, hi), cg = (float) uni(r, lo, hi), cb = (float) uni(r, lo, hi);
        rsd_sim_material_init(m, cr, cg, cb);
        double ir = m->ir_albedo * uni(r, 0.7, 1.3);   /* not inside RSD_CLAMP: it evaluates x twice */
        m->ir_albedo = (float) RSD_CLAMP(ir, 0.02, 0.95);
        m->patch_m = (float) uni(r, patch_lo, patch_hi);
        m->dark_frac = (float) dark;
        m->glossy_frac = (float) glossy;
        m->seed = (uint32_t) rsd_rng_next(r);
}

/* Puts an object with horizontal bounding radius br on the floor in front of the camera,
 * inside the room and at least 0.5 m (plus its size) from the camera. */
static void place_object(rsd_rng *r, vec3 cam, double yaw, double room_w, double room_d, double br,
                         double dist_lo, double dist_hi, double *x, double *z) {
        double a = yaw + uni(r, -0.55, 0.55), dist = uni(r, dist_lo, dist_hi);

        dist = RSD_MAX(dist, br + 0.55);
        *x = RSD_CLAMP(cam.x + dist * sin(a), -room_w / 2 + br + 0.05, room_w / 2 - br - 0.05);
        *z = RSD_CLAMP(cam.z + dist * cos(a), br + 0.05, room_d - br - 0.05);
        /* clamping may have pulled it towards the camera; push it back out along the view */
        double dx = *x - cam.x, dz = *z - cam.z, h = sqrt(dx * dx + dz * dz);
        if (h < br + 0.55) {
                *x = cam.x + (br + 0.55) * sin(a);
                *z = cam.z + (br + 0.55) * cos(a);
        }
}

int rsd_sim_scene_new_procedural(uint64_t seed, uint32_t index, rsd_sim_scene **ret) {
        rsd_sim_scene *s = NULL;
        rsd_sim_material m;
        rsd_rng rng;
        int r;

        r = rsd_sim_scene_new(&s);
        if (r < 0)
                return r;
        rsd_rng_seed(&rng, rsd_hash64(seed) ^ rsd_hash64(0x5ce9e000ull + index));

        /* Room: floor at y = 0, ceiling at y = −H, back wall at z = 0, far wall at z = D. */
        double W = uni(&rng, 3.6, 6.0), D = uni(&rng, 4.5, 7.5), H = uni(&rng, 2.5, 3.1);
        double cam[3];   /* one draw per statement, see random_material() */
        cam[0] = uni(&rng, -W / 5, W / 5);
        cam[1] = -uni(&rng, 0.9, 1.5);
        cam[2] = uni(&rng, 0.3, 0.8);
        double yaw = uni(&rng, -22, 22) * DEG, pitch = uni(&rng, 6, 20) * DEG;
        rsd_sim_scene_set_camera(s, cam, yaw, pitch);

        /* Keep every visible depth inside the range: pull the far wall in until no room
         * corner is deeper than 9.3 m along the optical axis. */
        for (;;) {
                double maxz = 0;
                for (int i = 0; i < 8; i++) {
                        vec3 c = v3(i & 1 ? W / 2 : -W / 2, i & 2 ? -H : 0, i & 4 ? D : 0);
                        maxz = RSD_MAX(maxz, mat_tmul(s->cam_R, v3_sub(c, s->cam_pos)).z);
                }
                if (maxz <= 9.3 || D < 3)
                        break;
                D -= 0.1;
        }

        struct {
                double p[3], n[3];
        } walls[6] = {
                { { 0, 0, 0 }, { 0, -1, 0 } },      /* floor */
                { { 0, -H, 0 }, { 0, 1, 0 } },      /* ceiling */
                { { -W / 2, 0, 0 }, { 1, 0, 0 } },  /* left */
                { { W / 2, 0, 0 }, { -1, 0, 0 } },  /* right */
                { { 0, 0, D }, { 0, 0, -1 } },      /* far */
                { { 0, 0, 0 }, { 0, 0, 1 } },       /* behind the camera */
        };
        for (int i = 0; i < 6; i++) {
                if (i == 0)        /* floor: darker, glossier (varnished wood, tiles) */
                        random_material(&rng, &m, 0.2, 0.5, 0.25, 0.45, 0.12, 0.15);
                else if (i == 1)
                        random_material(&rng, &m, 0.7, 0.85, 0.6, 1.0, 0.03, 0.0);
                else
                        random_material(&rng, &m, 0.45, 0.8, 0.35, 0.7, 0.08, 0.06);
                r = rsd_sim_scene_add_plane(s, walls[i].p, walls[i].n, &m);
                if (r < 0)
                        goto fail;
                s->prims[s->n - 1].room_wall = true;
        }

        double light[3];
        light[0] = uni(&rng, -W / 4, W / 4);
        light[1] = -H + 0.15;
        light[2] = uni(&rng, 1.5, RSD_MAX(1.6, D - 1.0));
        double power = uni(&rng, 8, 14), ambient = uni(&rng, 0.1, 0.22);
        rsd_sim_scene_set_light(s, light, power, ambient);

        int n_box = 3 + (int) (rsd_rng_next(&rng) % 4), n_cyl = 1 + (int) (rsd_rng_next(&rng) % 3);
        bool board = rsd_rng_uniform(&rng) < 0.7;
        vec3 cp = s->cam_pos;

        for (int i = 0; i < n_box; i++) {
                double half[3], c[3];
                half[0] = uni(&rng, 0.1, 0.45);
                half[1] = uni(&rng, 0.1, 0.6);
                half[2] = uni(&rng, 0.1, 0.45);
                double br = sqrt(half[0] * half[0] + half[2] * half[2]);

                place_object(&rng, cp, yaw, W, D, br, 0.7, 4.0, &c[0], &c[2]);
                c[1] = -half[1];
                random_material(&rng, &m, 0.15, 0.85, 0.06, 0.2, 0.1, 0.12);
                if (i == 0) {            /* one very dark object (black plastic, fabric) */
                        float cr = (float) uni(&rng, 0.02, 0.05), cg = (float) uni(&rng, 0.02, 0.05),
                              cb = (float) uni(&rng, 0.02, 0.05);
                        rsd_sim_material_init(&m, cr, cg, cb);
                        m.ir_albedo = (float) uni(&rng, 0.02, 0.06);
                } else if (i == 1) {     /* one glossy object */
                        m.gloss = 0.7f;
                        m.shininess = 50;
                        m.glossy_frac = 0;
                }
                double box_yaw = uni(&rng, -M_PI, M_PI);
                r = rsd_sim_scene_add_box(s, c, half, box_yaw, 0, &m);
                if (r < 0)
                        goto fail;
        }
        for (int i = 0; i < n_cyl; i++) {
                double rad = uni(&rng, 0.08, 0.3), hh = uni(&rng, 0.2, 0.9), c[3];

                place_object(&rng, cp, yaw, W, D, rad, 0.7, 4.0, &c[0], &c[2]);
                c[1] = -hh;
                random_material(&rng, &m, 0.15, 0.85, 0.06, 0.2, 0.1, 0.12);
                r = rsd_sim_scene_add_cylinder(s, c, rad, hh, &m);
                if (r < 0)
                        goto fail;
        }
        if (board) {
                /* a thin board leaning back, roughly facing the camera: slanted in both axes */
                double half[3], c[3];
                half[0] = uni(&rng, 0.35, 0.6);
                half[1] = uni(&rng, 0.5, 0.9);
                half[2] = 0.012;
                double tilt = uni(&rng, 15, 35) * DEG;

                place_object(&rng, cp, yaw, W, D, half[0] + 0.3, 1.2, 3.5, &c[0], &c[2]);
                c[1] = -half[1] * cos(tilt);
                random_material(&rng, &m, 0.3, 0.8, 0.08, 0.2, 0.1, 0.1);
                double board_yaw = yaw + uni(&rng, -0.5, 0.5);
                r = rsd_sim_scene_add_box(s, c, half, board_yaw, tilt, &m);
                if (r < 0)
                        goto fail;
        }

        *ret = s;
        return 0;
fail:
        rsd_sim_scene_free(s);
        return r;
}

void rsd_sim_motion_sphere(const rsd_sim_view *v, double progress, rsd_sim_sphere *ret) {
        const double z = 1.1;
        double edge = z * (0.5 * v->width) / v->fx;

        *ret = (rsd_sim_sphere) {
                .center = { (-1 + 2 * progress) * edge, 0, z },
                .radius = 0.2,
        };
        rsd_sim_material_init(&ret->material, 0.8f, 0.25f, 0.1f);
        ret->material.patch_m = 0.08f;
        ret->material.dark_frac = 0.1f;
        ret->material.glossy_frac = 0.2f;
        ret->material.seed = 0x5feeu;
}

/* ---- effects ------------------------------------------------------------------------- */

void rsd_sim_effects_init(rsd_sim_effects *e) {
        *e = (rsd_sim_effects) {
                .axial_noise_s = 0.08,
                .incidence_angle_c_w = 0.25,
                .quantization_step_px = 1.0 / 32,
                .invalid_band = true,
                .invalid_band_margin_px = 0,
                .occlusion_shadow_p = 1.0,
                .random_dropout_p = 0.003,
                .low_albedo_i50 = 0.004,
                .low_albedo_slope = 2.5,
                .low_albedo_noise_iref = 0.03,
                .low_albedo_noise_max = 8,
                .grazing_theta0_deg = 75,
                .grazing_width_deg = 3,
                .specular_p_max = 0.5,
                .specular_k = 20,
                .range_max_m = 10,
                .range_disparity_max_px = 126,
                .color_noise_read_dn = 1.0,
                .color_noise_shot = 0.06,
        };
        rsd_sim_ir_params_init(&e->ir);
}

void rsd_sim_ir_params_init(rsd_sim_ir_params *p) {
        *p = (rsd_sim_ir_params) {
                .ambient_dn = 120,
                .projector_dn = 220,
                .specular_dn = 3000,
                .specular_n = 20,
                .read_dn = 1.5,
                .shot = 0.1,
                .exposure = 1,
        };
}

double rsd_sim_ir_auto_exposure(const rsd_sim_render *r, const rsd_sim_ir_params *p) {
        enum { NB = 4096, TARGET = 230 };
        static _Thread_local uint32_t hist[NB];
        size_t n = 0;

        memset(hist, 0, sizeof(hist));
        for (size_t i = 0; i < r->n; i++) {
                double z = r->z[i];
                if (!(z > 0))
                        continue;
                double dn = r->ir[i] * (p->ambient_dn + p->projector_dn * RSD_CLAMP(r->cos_inc[i], 0.0f, 1.0f) /
                                                                RSD_MAX(z * z, 1e-6));
                hist[dn >= NB - 1 ? NB - 1 : (int) dn]++;
                n++;
        }
        if (!n)
                return 1;
        size_t above = 0, lim = n / 200;
        int b = NB - 1;
        while (b > 0 && above + hist[b] <= lim)
                above += hist[b--];
        return b + 1 > TARGET ? (double) TARGET / (b + 1) : 1.0;
}

double rsd_sim_ir_clean_dn(const rsd_sim_ir_params *p, double ir_albedo, double cos_inc, double z,
                           double gloss, double gain) {
        double c = RSD_CLAMP(cos_inc, 0.0, 1.0), v;

        if (!(z > 0))
                return 0;
        /* diffuse: room light, and the projector's pattern falling off as 1/z² */
        v = ir_albedo * (p->ambient_dn * gain + p->projector_dn * c / RSD_MAX(z * z, 1e-6));
        /* the projector's specular return: projector and imager are ~1 cm apart, so the
         * mirror direction points back into the imager where the surface faces the camera */
        if (gloss > 0 && p->specular_dn > 0)
                v += gloss * p->specular_dn * pow(c, p->specular_n);
        return v * p->exposure;
}

void rsd_sim_effects_init_minimal(rsd_sim_effects *e) {
        rsd_sim_effects_init(e);
        e->incidence_angle_c_w = 0;
        e->quantization_step_px = 0;
        e->random_dropout_p = 0;
        e->low_albedo_i50 = 0;
        e->grazing_width_deg = 0;
        e->specular_p_max = 0;
}

static inline double logistic(double x) {
        return 1.0 / (1.0 + exp(-x));
}

/* NIR return: projector irradiance falls as 1/z², Lambertian reflection. */
static inline double ir_return(double ir, double cos_inc, double z) {
        return ir * RSD_MAX(cos_inc, 0.02) / RSD_MAX(z * z, 1e-6);
}

double rsd_sim_effect_low_albedo_p(const rsd_sim_effects *e, double ir, double cos_inc, double z) {
        if (e->low_albedo_i50 <= 0)
                return 0;
        double i = ir_return(ir, cos_inc, z);
        return 1.0 / (1.0 + pow(i / e->low_albedo_i50, e->low_albedo_slope));
}

double rsd_sim_effect_low_albedo_noise_factor(const rsd_sim_effects *e, double ir, double cos_inc, double z) {
        if (e->low_albedo_i50 <= 0 || e->low_albedo_noise_iref <= 0)
                return 1;
        double i = ir_return(ir, cos_inc, z);
        if (i >= e->low_albedo_noise_iref)
                return 1;
        double f = sqrt(e->low_albedo_noise_iref / RSD_MAX(i, 1e-12));
        return e->low_albedo_noise_max >= 1 ? RSD_MIN(f, e->low_albedo_noise_max) : f;
}

double rsd_sim_effect_grazing_p(const rsd_sim_effects *e, double cos_inc) {
        if (e->grazing_width_deg <= 0)
                return 0;
        double theta = acos(RSD_CLAMP(cos_inc, 0.0, 1.0)) / DEG;
        return logistic((theta - e->grazing_theta0_deg) / e->grazing_width_deg);
}

double rsd_sim_effect_specular_p(const rsd_sim_effects *e, double gloss, double cos_inc) {
        if (e->specular_p_max <= 0 || gloss <= 0)
                return 0;
        return RSD_MIN(1.0, e->specular_p_max * gloss * pow(RSD_CLAMP(cos_inc, 0.0, 1.0), e->specular_k));
}

double rsd_sim_effect_incidence_sigma_d(const rsd_sim_effects *e, double dgrad) {
        return e->incidence_angle_c_w * dgrad;
}

bool rsd_sim_effect_in_band(const rsd_sim_effects *e, double u, double disparity) {
        /* the left imager's leftmost columns have no match in the right image */
        return e->invalid_band && u < disparity + e->invalid_band_margin_px;
}

bool rsd_sim_effect_out_of_range(const rsd_sim_effects *e, double z, double disparity) {
        return (e->range_max_m > 0 && z > e->range_max_m) ||
               (e->range_disparity_max_px > 0 && disparity > e->range_disparity_max_px);
}

/* ---- renders ------------------------------------------------------------------------- */

static bool rect_in_view(const rsd_sim_view *v, const rsd_sim_rect *rc) {
        return rc->w > 0 && rc->h > 0 && rc->x >= 0 && rc->y >= 0 && rc->x + rc->w <= v->width &&
               rc->y + rc->h <= v->height;
}

int rsd_sim_render_new(const rsd_sim_view *v, const rsd_sim_rect *rect, rsd_sim_render **ret) {
        rsd_sim_rect rc = rect ? *rect : (rsd_sim_rect) { 0, 0, v->width, v->height };
        rsd_sim_render *r;

        if (v->width <= 0 || v->height <= 0 || !rect_in_view(v, &rc))
                return -EINVAL;
        r = calloc(1, sizeof(*r));
        if (!r)
                return -ENOMEM;
        r->view = *v;
        r->rect = rc;
        r->n = r->cap = (size_t) rc.w * rc.h;
        r->z = calloc(r->n, sizeof(float));
        r->cos_inc = calloc(r->n, sizeof(float));
        r->dgrad = calloc(r->n, sizeof(float));
        r->ir = calloc(r->n, sizeof(float));
        r->gloss = calloc(r->n, sizeof(float));
        r->mask = calloc(r->n, 1);
        r->color = calloc(r->n, 3);
        r->disp = calloc(r->n, sizeof(float));
        r->sigma_d = calloc(r->n, sizeof(float));
        r->p_drop = calloc(r->n, sizeof(float));
        r->p_thresh = calloc(r->n, sizeof(uint32_t));
        if (!r->z || !r->cos_inc || !r->dgrad || !r->ir || !r->gloss || !r->mask || !r->color ||
            !r->disp || !r->sigma_d || !r->p_drop || !r->p_thresh) {
                rsd_sim_render_free(r);
                return -ENOMEM;
        }
        *ret = r;
        return 0;
}

int rsd_sim_render_set_rect(rsd_sim_render *r, const rsd_sim_rect *rect) {
        if (!rect_in_view(&r->view, rect))
                return -EINVAL;
        if ((size_t) rect->w * rect->h > r->cap)
                return -ENOBUFS;
        r->rect = *rect;
        r->n = (size_t) rect->w * rect->h;
        return 0;
}

rsd_sim_render *rsd_sim_render_free(rsd_sim_render *r) {
        if (r) {
                free(r->z);
                free(r->cos_inc);
                free(r->dgrad);
                free(r->ir);
                free(r->gloss);
                free(r->mask);
                free(r->color);
                free(r->disp);
                free(r->sigma_d);
                free(r->p_drop);
                free(r->p_thresh);
                free(r);
        }
        return NULL;
}

/* ---- tables -------------------------------------------------------------------------- */

/* 256-layer ziggurat (Marsaglia & Tsang 2000). zig_w[i] is the width of layer i (zig_w[0]
 * the pseudo-width of the base strip with its tail), zig_f[i] = exp(−zig_w[i]²/2). The fast
 * path compares 23 random bits against zig_k[i] = 2²³·zig_w[i+1]/zig_w[i]. */
#define ZIG_R 3.6541528853610088
#define ZIG_V 4.92867323399e-3
static double zig_w[257], zig_f[257], zig_ws[256];
static uint32_t zig_k[256];
/* N(0,1)·256 for the colour noise, where 16 random bits per sample are plenty. */
static int16_t gauss_q8[65536];
/* Plain 1/2.2 gamma, enough for a synthetic sensor; tabulated over √lin, which keeps the
 * steps near black well below 1 DN. */
#define GAMMA_LUT 4096
static uint8_t gamma_lut[GAMMA_LUT + 1];
static pthread_once_t tables_once = PTHREAD_ONCE_INIT;

static double zig_slow(uint32_t bits, rsd_rng *rng);

static inline double zig_from_bits(uint32_t bits, rsd_rng *rng) {
        uint32_t i = bits & 0xff, k = bits >> 9;

        if (__builtin_expect(k < zig_k[i], 1)) {
                double x = k * zig_ws[i];
                return bits & 0x100 ? -x : x;
        }
        return zig_slow(bits, rng);
}

static __attribute__((noinline)) double zig_slow(uint32_t bits, rsd_rng *rng) {
        for (;;) {
                uint32_t i = bits & 0xff, k = bits >> 9;
                bool neg = bits & 0x100;
                double x = k * zig_ws[i];

                if (k < zig_k[i])
                        return neg ? -x : x;
                if (i == 0) {
                        /* the tail beyond R */
                        double xt, y;
                        do {
                                xt = -log(1.0 - rsd_rng_uniform(rng)) / ZIG_R;
                                y = -log(1.0 - rsd_rng_uniform(rng));
                        } while (2 * y < xt * xt);
                        return neg ? -(ZIG_R + xt) : ZIG_R + xt;
                }
                if (zig_f[i] + rsd_rng_uniform(rng) * (zig_f[i + 1] - zig_f[i]) < exp(-0.5 * x * x))
                        return neg ? -x : x;
                bits = (uint32_t) rsd_rng_next(rng);
        }
}

static void tables_init_once(void) {
        zig_w[0] = ZIG_V / exp(-0.5 * ZIG_R * ZIG_R);
        zig_w[1] = ZIG_R;
        for (int i = 1; i < 255; i++)
                zig_w[i + 1] = sqrt(-2 * log(ZIG_V / zig_w[i] + exp(-0.5 * zig_w[i] * zig_w[i])));
        zig_w[256] = 0;
        for (int i = 0; i <= 256; i++)
                zig_f[i] = exp(-0.5 * zig_w[i] * zig_w[i]);
        for (int i = 0; i < 256; i++) {
                zig_ws[i] = zig_w[i] / 8388608.0;
                zig_k[i] = (uint32_t) (zig_w[i + 1] / zig_w[i] * 8388608.0);
        }

        rsd_rng rng;
        rsd_rng_seed(&rng, 0x6a055ull);
        for (size_t i = 0; i < RSD_ARRAY_SIZE(gauss_q8); i++) {
                double g = zig_from_bits((uint32_t) rsd_rng_next(&rng), &rng) * 256.0;
                gauss_q8[i] = (int16_t) RSD_CLAMP(lrint(g), -32767, 32767);
        }

        for (int i = 0; i <= GAMMA_LUT; i++)
                gamma_lut[i] = (uint8_t) lrint(255.0 * pow((double) i / GAMMA_LUT, 2 / 2.2));
}

static inline void tables_init(void) {
        pthread_once(&tables_once, tables_init_once);
}

double rsd_sim_gauss(rsd_rng *rng) {
        tables_init();
        return zig_from_bits((uint32_t) rsd_rng_next(rng), rng);
}

static inline uint8_t encode_srgb(double lin) {
        if (lin <= 0)
                return 0;
        if (lin >= 1)
                return 255;
        return gamma_lut[(int) (sqrt(lin) * GAMMA_LUT + 0.5)];
}

/* ---- ray casting --------------------------------------------------------------------- */

/* A primitive's conservative image rect (from its bounding sphere, not clipped to the
 * view), so that a pixel only tests what can cover it. */
typedef struct prim_bounds {
        const sim_prim *p;
        bool always;          /* unbounded, or reaching the camera plane */
        double u0, u1, v0, v1;
} prim_bounds;

/* false: entirely behind the camera, so neither a camera ray nor a segment between two
 * points at z ≥ 0 can meet it. */
static bool prim_project(const sim_prim *p, const rsd_sim_scene *s, const rsd_sim_view *v, prim_bounds *b) {
        *b = (prim_bounds) { .p = p, .always = true };
        if (p->bound2 <= 0)
                return true;

        vec3 c = mat_tmul(s->cam_R, v3_sub(p->c, s->cam_pos));
        double rad = sqrt(p->bound2), zn = c.z - rad, zf = c.z + rad;
        if (zf <= 0)
                return false;
        if (zn <= 0.01)
                return true;
        /* the sphere lies in the box c ± rad; x/z and y/z are extreme at its corners */
        b->always = false;
        b->u0 = v->cx + v->fx * RSD_MIN((c.x - rad) / zn, (c.x - rad) / zf) - 1;
        b->u1 = v->cx + v->fx * RSD_MAX((c.x + rad) / zn, (c.x + rad) / zf) + 1;
        b->v0 = v->cy + v->fy * RSD_MIN((c.y - rad) / zn, (c.y - rad) / zf) - 1;
        b->v1 = v->cy + v->fy * RSD_MAX((c.y + rad) / zn, (c.y + rad) / zf) + 1;
        return true;
}

/* Is anything strictly between o + tmin·d and o + tmax·d? skip: a plane the segment starts
 * or ends on (it cannot block itself; convex solids can, e.g. a face the right imager sees
 * from behind). */
static bool any_hit(const prim_bounds *const *list, size_t n, const sim_prim *skip, vec3 o, vec3 d,
                    double tmin, double tmax) {
        double dd = v3_dot(d, d);
        sim_hit h;

        for (size_t i = 0; i < n; i++)
                if (list[i]->p != skip && isect_prim(list[i]->p, o, d, dd, tmin, tmax, &h))
                        return true;
        return false;
}

/* What a render pass needs besides the render: candidate lists and the extra sphere. */
typedef struct cast_ctx {
        const rsd_sim_scene *s;
        const rsd_sim_view *v;
        vec3 o, o2;                     /* left and right imager, world */
        sim_prim xp;                    /* the extra sphere, if has_extra */
        bool has_extra;
        prim_bounds *bounds;
        size_t nb;
        const prim_bounds **all;        /* light-shadow casters: static, not room walls */
        size_t nall;
        const prim_bounds **row_list;   /* what can cover the current row */
        size_t nrow;
        const prim_bounds **occ_list;   /* scratch for the occlusion test */
} cast_ctx;

static int cast_ctx_init(cast_ctx *c, const rsd_sim_scene *s, const rsd_sim_view *v, const rsd_sim_sphere *extra) {
        const double *R = s->cam_R;

        *c = (cast_ctx) { .s = s, .v = v, .o = s->cam_pos };
        c->o2 = v3_add(c->o, mat_mul(R, v3(v->baseline_m, 0, 0)));
        c->bounds = calloc(s->n + 1, sizeof(*c->bounds));
        c->all = calloc(3 * (s->n + 1), sizeof(*c->all));
        if (!c->bounds || !c->all) {
                free(c->bounds);
                free(c->all);
                return -ENOMEM;
        }
        c->row_list = c->all + (s->n + 1);
        c->occ_list = c->row_list + (s->n + 1);

        for (size_t i = 0; i < s->n; i++)
                if (prim_project(&s->prims[i], s, v, &c->bounds[c->nb]))
                        c->nb++;
        for (size_t i = 0; i < c->nb; i++)
                if (!c->bounds[i].p->room_wall)
                        c->all[c->nall++] = &c->bounds[i];
        if (extra) {
                /* added after the light-shadow list: the extra sphere casts no light shadow */
                c->xp = (sim_prim) {
                        .type = PRIM_SPHERE,
                        .c = v3_add(c->o, mat_mul(R, v3_from(extra->center))),
                        .radius = extra->radius,
                        .bound2 = extra->radius * extra->radius * 1.0001,
                        .mat = extra->material,
                        .id = SIM_MAX_PRIMS,
                };
                c->has_extra = true;
                if (prim_project(&c->xp, s, v, &c->bounds[c->nb]))
                        c->nb++;
        }
        return 0;
}

static void cast_ctx_done(cast_ctx *c) {
        free(c->bounds);
        free(c->all);
}

static void cast_ctx_row(cast_ctx *c, int vv) {
        c->nrow = 0;
        for (size_t i = 0; i < c->nb; i++)
                if (c->bounds[i].always || (vv >= c->bounds[i].v0 && vv <= c->bounds[i].v1))
                        c->row_list[c->nrow++] = &c->bounds[i];
}

/* Unnormalised camera-frame ray of pixel (u, v), q.z = 1, so the hit parameter t is z. */
static inline vec3 pixel_ray(const rsd_sim_view *v, int u, int vv) {
        return v3((u - v->cx) / v->fx, (vv - v->cy) / v->fy, 1.0);
}

/* Everything after the primary hit: geometry features, occlusion, material, colour. */
static void shade_pixel(cast_ctx *c, rsd_sim_render *r, size_t i, int u, vec3 q, const sim_hit *h) {
        const rsd_sim_view *v = c->v;
        const double *R = c->s->cam_R;
        vec3 d = mat_mul(R, q);
        uint8_t mask = RSD_SIM_PIX_HIT;
        size_t nocc = 0;

        if (c->has_extra && h->prim == &c->xp)
                mask |= RSD_SIM_PIX_EXTRA;

        double z = h->t;
        vec3 P = v3_add(c->o, v3_scale(d, z));
        vec3 N = prim_normal(h->prim, P, h->face);
        if (v3_dot(N, d) > 0)
                N = v3_scale(N, -1);
        vec3 nc = mat_tmul(R, N);
        double nq = fabs(v3_dot(nc, q));
        r->z[i] = (float) z;
        r->cos_inc[i] = (float) (nq / sqrt(v3_dot(q, q)));
        /* d = fB·(n·q)/c on a plane n·P = c, so ∂d/∂u = B·n_x / (z·(n·q)) */
        r->dgrad[i] = (float) (nq > 1e-9 ? v->baseline_m * fabs(nc.x) / (z * nq) : 1e3);

        /* Occlusion shadow: can the right imager see P? The segment from it to P projects
         * onto this row, right of u (epipolar geometry), so only what reaches there can
         * block it. */
        const sim_prim *skip = h->prim->type == PRIM_PLANE ? h->prim : NULL;
        for (size_t k = 0; k < c->nrow; k++)
                if (!c->row_list[k]->p->room_wall && (c->row_list[k]->always || c->row_list[k]->u1 >= u))
                        c->occ_list[nocc++] = c->row_list[k];
        vec3 D = v3_sub(P, c->o2);
        double dlen = sqrt(v3_dot(D, D));
        if (any_hit(c->occ_list, nocc, skip, c->o2, D, 1e-9, 1.0 - 1e-4 / dlen))
                mask |= RSD_SIM_PIX_OCCLUDED;

        sim_surface sf;
        double ss, su;
        prim_surface_coords(h->prim, P, h->face, &ss, &su);
        material_sample(&h->prim->mat, h->prim->id, h->face, ss, su, &sf);
        if (sf.dark)
                mask |= RSD_SIM_PIX_DARK;
        if (sf.gloss > 0)
                mask |= RSD_SIM_PIX_GLOSSY;
        r->ir[i] = sf.ir;
        r->gloss[i] = sf.gloss;

        /* colour: ambient + Lambertian point light with cast shadows + Blinn-Phong highlight
         * on glossy surfaces */
        vec3 L = v3_sub(c->s->light, P);
        double dl2 = v3_dot(L, L), dl = sqrt(dl2), direct = 0, spec = 0;
        vec3 l = v3_scale(L, 1.0 / dl);
        double ndl = v3_dot(N, l);
        if (ndl > 0 && !any_hit(c->all, c->nall, skip, P, L, 1e-5 / dl, 1.0 - 1e-5 / dl)) {
                double E = c->s->light_power / dl2;
                direct = E * ndl;
                if (sf.gloss > 0) {
                        vec3 view = v3_normalize(v3_scale(d, -1));
                        vec3 hv = v3_normalize(v3_add(l, view));
                        double nh = RSD_MAX(0.0, v3_dot(N, hv));
                        spec = sf.gloss * E * pow(nh, sf.shininess);
                }
        }
        for (int k = 0; k < 3; k++)
                r->color[3 * i + k] = encode_srgb(sf.albedo[k] * (c->s->ambient + direct) + spec);
        r->mask[i] = mask;
}

static void clear_pixel(rsd_sim_render *r, size_t i) {
        r->z[i] = r->cos_inc[i] = r->dgrad[i] = r->ir[i] = r->gloss[i] = 0;
        r->mask[i] = 0;
        memset(&r->color[3 * i], 0, 3);
}

void rsd_sim_render_scene(rsd_sim_render *r, const rsd_sim_scene *s, const rsd_sim_sphere *extra) {
        const rsd_sim_view *v = &r->view;
        cast_ctx c;

        tables_init();
        if (cast_ctx_init(&c, s, v, extra) < 0) {
                /* a few kB failed: nothing sensible to draw */
                for (size_t i = 0; i < r->n; i++)
                        clear_pixel(r, i);
                return;
        }
        for (int row = 0; row < r->rect.h; row++) {
                int vv = r->rect.y + row;

                cast_ctx_row(&c, vv);
                for (int col = 0; col < r->rect.w; col++) {
                        size_t i = (size_t) row * r->rect.w + col;
                        int u = r->rect.x + col;
                        vec3 q = pixel_ray(v, u, vv), d = mat_mul(s->cam_R, q);
                        double dd = v3_dot(d, d), tmax = 1e4;
                        sim_hit h = { .prim = NULL }, th;

                        for (size_t k = 0; k < c.nrow; k++) {
                                const prim_bounds *b = c.row_list[k];
                                if (!b->always && (u < b->u0 || u > b->u1))
                                        continue;
                                if (isect_prim(b->p, c.o, d, dd, 1e-6, tmax, &th)) {
                                        tmax = th.t;
                                        h = th;
                                        h.prim = b->p;
                                }
                        }
                        if (h.prim)
                                shade_pixel(&c, r, i, u, q, &h);
                        else
                                clear_pixel(r, i);
                }
        }
        cast_ctx_done(&c);
}

/* ---- effects pass -------------------------------------------------------------------- */

/* Below this a hazard is not worth a pow()/exp() per pixel. */
#define P_NEGLIGIBLE 1e-7

typedef struct fx_cut {
        double i_cut, cos_cut;   /* beyond them low_albedo / grazing give < P_NEGLIGIBLE */
} fx_cut;

static void fx_cut_init(fx_cut *c, const rsd_sim_effects *e) {
        double theta_cut = e->grazing_theta0_deg + e->grazing_width_deg * log(P_NEGLIGIBLE);

        c->i_cut = e->low_albedo_i50 > 0 && e->low_albedo_slope > 0
                ? e->low_albedo_i50 * pow(1 / P_NEGLIGIBLE, 1 / e->low_albedo_slope) : 0;
        c->cos_cut = e->grazing_width_deg > 0 && theta_cut > 0 ? cos(theta_cut * DEG) : 2;
}

static void effects_pixel(rsd_sim_render *r, size_t i, int u, const rsd_sim_effects *e, const fx_cut *cut) {
        uint8_t mask = r->mask[i] & ~(RSD_SIM_PIX_BAND | RSD_SIM_PIX_RANGE);
        double z = r->z[i], ci = r->cos_inc[i], fb = rsd_sim_view_fb(&r->view), d0, keep, p;

        if (!(mask & RSD_SIM_PIX_HIT) || z <= 0) {
                r->mask[i] = mask;
                r->disp[i] = r->sigma_d[i] = 0;
                r->p_drop[i] = 1;
                r->p_thresh[i] = UINT32_MAX;
                return;
        }
        d0 = fb / z;
        if (rsd_sim_effect_in_band(e, u, d0))
                mask |= RSD_SIM_PIX_BAND;
        if (rsd_sim_effect_out_of_range(e, z, d0))
                mask |= RSD_SIM_PIX_RANGE;
        r->mask[i] = mask;

        keep = 1 - RSD_CLAMP(e->random_dropout_p, 0.0, 1.0);
        if (mask & RSD_SIM_PIX_OCCLUDED)
                keep *= 1 - RSD_CLAMP(e->occlusion_shadow_p, 0.0, 1.0);
        if (ir_return(r->ir[i], ci, z) < cut->i_cut)
                keep *= 1 - rsd_sim_effect_low_albedo_p(e, r->ir[i], ci, z);
        if (ci < cut->cos_cut)
                keep *= 1 - rsd_sim_effect_grazing_p(e, ci);
        if (r->gloss[i] > 0)
                keep *= 1 - rsd_sim_effect_specular_p(e, r->gloss[i], ci);
        p = 1 - keep;
        if ((mask & (RSD_SIM_PIX_BAND | RSD_SIM_PIX_RANGE)) || p >= 1) {
                r->disp[i] = r->sigma_d[i] = 0;
                r->p_drop[i] = 1;
                r->p_thresh[i] = UINT32_MAX;
                return;
        }
        double s = e->axial_noise_s * rsd_sim_effect_low_albedo_noise_factor(e, r->ir[i], ci, z);
        double si = rsd_sim_effect_incidence_sigma_d(e, r->dgrad[i]);
        r->disp[i] = (float) d0;
        r->sigma_d[i] = (float) sqrt(s * s + si * si);
        r->p_drop[i] = (float) p;
        r->p_thresh[i] = p * 4294967296.0 >= 4294967295.0 ? UINT32_MAX : (uint32_t) (p * 4294967296.0);
}

void rsd_sim_render_effects(rsd_sim_render *r, const rsd_sim_effects *e) {
        fx_cut cut;

        fx_cut_init(&cut, e);
        for (int row = 0; row < r->rect.h; row++)
                for (int col = 0; col < r->rect.w; col++)
                        effects_pixel(r, (size_t) row * r->rect.w + col, r->rect.x + col, e, &cut);
}

int rsd_sim_render_overlay(rsd_sim_render *r, const rsd_sim_render *base, const rsd_sim_scene *s,
                           const rsd_sim_sphere *sp, const rsd_sim_effects *e) {
        const rsd_sim_view *v = &r->view;
        cast_ctx c;
        fx_cut cut;
        int W = v->width, rr;

        if (base->rect.x != 0 || base->rect.y != 0 || base->rect.w != W || base->rect.h != v->height ||
            base->view.width != W || base->view.height != v->height)
                return -EINVAL;
        tables_init();
        rr = cast_ctx_init(&c, s, v, sp);
        if (rr < 0)
                return rr;
        fx_cut_init(&cut, e);
        int visible = 0;

        for (int row = 0; row < r->rect.h; row++) {
                int vv = r->rect.y + row;

                cast_ctx_row(&c, vv);
                for (int col = 0; col < r->rect.w; col++) {
                        size_t i = (size_t) row * r->rect.w + col, bi = (size_t) vv * W + r->rect.x + col;
                        int u = r->rect.x + col;
                        vec3 q = pixel_ray(v, u, vv), d = mat_mul(s->cam_R, q);
                        double tmax = base->z[bi] > 0 ? base->z[bi] : 1e4;
                        sim_hit h;

                        if (isect_prim(&c.xp, c.o, d, v3_dot(d, d), 1e-6, tmax, &h)) {
                                /* the sphere is in front: cast in full */
                                h.prim = &c.xp;
                                shade_pixel(&c, r, i, u, q, &h);
                                effects_pixel(r, i, u, e, &cut);
                                visible++;
                                continue;
                        }
                        r->z[i] = base->z[bi];
                        r->cos_inc[i] = base->cos_inc[bi];
                        r->dgrad[i] = base->dgrad[bi];
                        r->ir[i] = base->ir[bi];
                        r->gloss[i] = base->gloss[bi];
                        r->mask[i] = base->mask[bi];
                        memcpy(&r->color[3 * i], &base->color[3 * bi], 3);
                        r->disp[i] = base->disp[bi];
                        r->sigma_d[i] = base->sigma_d[bi];
                        r->p_drop[i] = base->p_drop[bi];
                        r->p_thresh[i] = base->p_thresh[bi];
                        if (!(r->mask[i] & RSD_SIM_PIX_HIT) || (r->mask[i] & RSD_SIM_PIX_OCCLUDED))
                                continue;
                        /* does the sphere hide this point from the right imager? */
                        vec3 P = v3_add(c.o, v3_scale(d, r->z[i]));
                        vec3 D = v3_sub(P, c.o2);
                        double dlen = sqrt(v3_dot(D, D));
                        if (isect_prim(&c.xp, c.o2, D, v3_dot(D, D), 1e-9, 1.0 - 1e-4 / dlen, &h)) {
                                r->mask[i] |= RSD_SIM_PIX_OCCLUDED;
                                effects_pixel(r, i, u, e, &cut);
                        }
                }
        }
        cast_ctx_done(&c);
        return visible;
}

void rsd_sim_sphere_rect(const rsd_sim_view *v, const rsd_sim_sphere *sp, rsd_sim_rect *ret) {
        double X = sp->center[0], Y = sp->center[1], Z = sp->center[2], rad = sp->radius;
        double zn = Z - rad, zf = Z + rad;
        int x0, x1, y0, y1;

        if (zf <= 0) {
                *ret = (rsd_sim_rect) { 0, 0, 0, 0 };
                return;
        }
        if (zn <= 0.05) {   /* too close to bound simply: all of it */
                *ret = (rsd_sim_rect) { 0, 0, v->width, v->height };
                return;
        }
        double umin = v->cx + v->fx * RSD_MIN((X - rad) / zn, (X - rad) / zf);
        double umax = v->cx + v->fx * RSD_MAX((X + rad) / zn, (X + rad) / zf);
        double vmin = v->cy + v->fy * RSD_MIN((Y - rad) / zn, (Y - rad) / zf);
        double vmax = v->cy + v->fy * RSD_MAX((Y + rad) / zn, (Y + rad) / zf);
        umin -= rsd_sim_view_fb(v) / zn;   /* its occlusion shadow falls on the left */

        x0 = (int) RSD_MAX(0.0, floor(umin) - 2);
        x1 = (int) RSD_MIN((double) v->width, ceil(umax) + 3);
        y0 = (int) RSD_MAX(0.0, floor(vmin) - 2);
        y1 = (int) RSD_MIN((double) v->height, ceil(vmax) + 3);
        if (x1 <= x0 || y1 <= y0)
                *ret = (rsd_sim_rect) { 0, 0, 0, 0 };
        else
                *ret = (rsd_sim_rect) { x0, y0, x1 - x0, y1 - y0 };
}

/* ---- per-frame pass ------------------------------------------------------------------ */

/* With quantised disparity d = n·q, Z16 is a function of n alone: a table of n_max + 1
 * entries replaces a division per pixel. NULL (use the division) when quantisation is off,
 * the table would be large, or malloc fails. */
static uint16_t *depth_lut_new(const rsd_sim_view *v, const rsd_sim_effects *e, int *ret_n) {
        double q = e->quantization_step_px, fb = rsd_sim_view_fb(v);
        double dmax = e->range_disparity_max_px > 0 ? e->range_disparity_max_px : 512;
        double zmax = e->range_max_m > 0 ? e->range_max_m : INFINITY;
        uint16_t *lut;
        int n;

        if (!(q > 0) || dmax / q > 65536)
                return NULL;
        n = (int) floor(dmax / q + 1e-9);
        lut = malloc(((size_t) n + 1) * sizeof(*lut));
        if (!lut)
                return NULL;
        lut[0] = 0;
        for (int k = 1; k <= n; k++) {
                double z = fb / (k * q), zu = z / v->depth_scale + 0.5;
                lut[k] = z > zmax || zu >= 65536.0 ? 0 : (uint16_t) zu;
        }
        *ret_n = n;
        return lut;
}

static void synth_depth(const rsd_sim_render *r, const rsd_sim_effects *e, uint64_t seed, uint16_t *depth) {
        const rsd_sim_view *v = &r->view;
        double fb = rsd_sim_view_fb(v), inv_scale = 1.0 / v->depth_scale;
        double q = e->quantization_step_px, inv_q = q > 0 ? 1.0 / q : 0;
        double zmax = e->range_max_m > 0 ? e->range_max_m : INFINITY;
        double dmax = e->range_disparity_max_px > 0 ? e->range_disparity_max_px : INFINITY;
        int n_lut = 0;
        uint16_t *lut = depth_lut_new(v, e, &n_lut);
        double lut_lim = n_lut + 0.5;
        rsd_rng rng;

        rsd_rng_seed(&rng, seed);
        for (int row = 0; row < r->rect.h; row++) {
                uint16_t *out = depth + (size_t) (r->rect.y + row) * v->width + r->rect.x;
                size_t base = (size_t) row * r->rect.w;
                for (int col = 0; col < r->rect.w; col++) {
                        size_t i = base + col;
                        float d0 = r->disp[i];
                        uint64_t bits;
                        double d, z, zu;

                        if (d0 <= 0) {
                                out[col] = 0;
                                continue;
                        }
                        /* low half: the dropout draw; high half: the ziggurat's first try */
                        bits = rsd_rng_next(&rng);
                        if ((uint32_t) bits < r->p_thresh[i]) {
                                out[col] = 0;
                                continue;
                        }
                        /* noise is uniform in disparity, so σ_z = z²σ_d/(fB) */
                        d = d0 + r->sigma_d[i] * zig_from_bits((uint32_t) (bits >> 32), &rng);
                        if (lut) {
                                double x = d * inv_q + 0.5;
                                /* x < 1 rounds to n ≤ 0: no valid disparity */
                                out[col] = x >= 1 && x < lut_lim ? lut[(int) x] : 0;
                                continue;
                        }
                        if (q > 0)
                                d = floor(d * inv_q + 0.5) * q;
                        if (d <= 0 || d > dmax) {
                                out[col] = 0;
                                continue;
                        }
                        z = fb / d;
                        zu = z * inv_scale + 0.5;
                        out[col] = z > zmax || zu >= 65536.0 ? 0 : (uint16_t) zu;
                }
        }
        free(lut);
}

static void synth_color(const rsd_sim_render *r, const rsd_sim_effects *e, uint64_t seed, double gain,
                        uint8_t *color) {
        const rsd_sim_view *v = &r->view;
        uint8_t lut[256];
        int32_t sig[256];
        rsd_rng rng;

        for (int x = 0; x < 256; x++) {
                lut[x] = (uint8_t) RSD_CLAMP(lrint(x * gain), 0, 255);
                sig[x] = (int32_t) lrint(256.0 * sqrt(e->color_noise_read_dn * e->color_noise_read_dn +
                                                       e->color_noise_shot * x));
        }
        rsd_rng_seed(&rng, seed);
        for (int row = 0; row < r->rect.h; row++) {
                const uint8_t *src = r->color + (size_t) row * r->rect.w * 3;
                uint8_t *dst = color + ((size_t) (r->rect.y + row) * v->width + r->rect.x) * 3;
                int n = r->rect.w * 3;
                uint64_t bits = 0;

                for (int k = 0; k < n; k++) {
                        if ((k & 3) == 0)
                                bits = rsd_rng_next(&rng);
                        int x = lut[src[k]];
                        /* q8 gaussian × q8 σ → q16 */
                        int32_t nz = (int32_t) gauss_q8[bits & 0xffff] * sig[x];
                        bits >>= 16;
                        x += (nz + 32768) >> 16;
                        dst[k] = (uint8_t) RSD_CLAMP(x, 0, 255);
                }
        }
}

void rsd_sim_synthesize_ir(const rsd_sim_render *r, const rsd_sim_ir_params *p, uint64_t frame_seed,
                           double gain, uint8_t *ir) {
        const rsd_sim_view *v = &r->view;
        /* the diffuse part per pixel without pow() (the lobe only on glossy pixels), the
         * noise from the q8 Gaussian table as for colour: ~2 ms at 848x480 */
        double amb = p->ambient_dn * gain * p->exposure, proj = p->projector_dn * p->exposure;
        int32_t sig[256];
        rsd_rng rng;

        tables_init();
        for (int x = 0; x < 256; x++)
                sig[x] = (int32_t) lrint(256.0 * sqrt(p->read_dn * p->read_dn + RSD_MAX(p->shot, 0.0) * x));
        rsd_rng_seed(&rng, rsd_hash64(frame_seed ^ 0x1f4a3ull));
        for (int row = 0; row < r->rect.h; row++) {
                size_t base = (size_t) row * r->rect.w;
                uint8_t *dst = ir + (size_t) (r->rect.y + row) * v->width + r->rect.x;
                uint64_t bits = 0;

                for (int col = 0; col < r->rect.w; col++) {
                        size_t i = base + col;
                        double z = r->z[i], c = r->cos_inc[i], dn = 0;

                        if ((col & 3) == 0)
                                bits = rsd_rng_next(&rng);
                        if (z > 0) {
                                dn = r->ir[i] * (amb + proj * c / RSD_MAX(z * z, 1e-6));
                                if (r->gloss[i] > 0)
                                        dn = rsd_sim_ir_clean_dn(p, r->ir[i], c, z, r->gloss[i], gain);
                        }
                        /* far above full scale the noise cannot bring it back: skip the table */
                        int x = dn >= 1023 ? 1023 : (int) (dn + 0.5);
                        int32_t nz = (int32_t) gauss_q8[bits & 0xffff] * sig[RSD_MIN(x, 255)];
                        bits >>= 16;
                        x += (nz + 32768) >> 16;
                        dst[col] = (uint8_t) RSD_CLAMP(x, 0, 255);
                }
        }
}

void rsd_sim_synthesize(const rsd_sim_render *r, const rsd_sim_effects *e, uint64_t frame_seed,
                        double color_gain, uint16_t *depth, uint8_t *color) {
        tables_init();
        if (depth)
                synth_depth(r, e, rsd_hash64(frame_seed ^ 0xde97ull), depth);
        if (color)
                synth_color(r, e, rsd_hash64(frame_seed ^ 0xc0104ull), color_gain, color);
}
