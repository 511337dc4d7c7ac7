#include "daemon/augment/augment.h"

#include <errno.h>
#include <inttypes.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <fcntl.h>
#include <sys/mman.h>
#include <sys/resource.h>
#include <sys/syscall.h>
#include <unistd.h>

#include "common/log.h"
#include "common/util.h"
#include "daemon/image/image.h"
#include "daemon/model/dataset.h"
#include "daemon/nn/nn.h"
#include "daemon/model/model_rpc.h"
#include "daemon/model/model_store.h"
#include "daemon/noise/fit.h"
#include "daemon/rpc.h"
#include "daemon/vae/vae_gen.h"
#include "proto/errors.h"

#define MAX_STREAMS 8
#define MAX_LOOKAHEAD 16
#define MAX_BATCH_BYTES (64 << 20)
#define MAX_SLOTS (MAX_LOOKAHEAD + 3)
enum { SLOT_FREE, SLOT_BUSY /* the producer's or queued */, SLOT_HELD /* delivered, not released */ };
#define NAIVE_EFFECTS "random_dropout,gaussian_noise"

typedef enum gen_kind { GEN_PHYSICAL, GEN_VAE, GEN_NAIVE } gen_kind;
/* What a batch carries: the four arrays (online), or files of the export layout (offline:
 * rsdctl augment run writes them). */
typedef enum out_kind { OUT_ARRAYS, OUT_PNG, OUT_NPY } out_kind;

/* One file of an offline batch; the client writes it under its name (a raw float array
 * named *.npy gets its .npy header there, as scene.export's). */
typedef struct aug_file {
        char name[64];
        uint8_t *data;
        size_t len;
        int ndim;               /* 0: bytes (PNG, JSON); 2: <f4 [height, width] */
        int64_t shape[2];
} aug_file;
#define FILES_PER_SAMPLE 5      /* depth, color, and with a scene's first sample proxy_gt.png/.npy, camera.json */

typedef struct aug_batch {
        int64_t index;
        double generate_s;      /* the producer's wall time for this batch */
        int n;                  /* samples (a finite stream's last batch can be short) */
        bool end;               /* a finite stream's end: no samples */
        aug_file *files;        /* OUT_PNG/OUT_NPY */
        int n_files;
        int slot;               /* shared-memory transport: the arrays live in this slot; -1: on the heap */
        float *depth, *clean;
        uint8_t *color, *valid;
        cJSON *samples;
} aug_batch;

typedef struct aug_stream {
        rsd_augment *a;
        int64_t id;
        rsd_client *client;
        /* settings, fixed at open */
        gen_kind kind;
        char model[RSD_MODEL_NAME_MAX + 1];
        int version;
        int64_t *ids;
        int n_ids;
        rsd_noise_gt gt;
        int batch, width, height, lookahead, rank, world;
        uint64_t seed;
        char *db_path;
        /* images the client sent (augment.open's attachments) instead of scenes: ids are
         * their indices, the arrays n_ids × height × width */
        bool images;
        float *img_depth;
        uint8_t *img_color;
        rsd_noise_camera img_cam;
        /* offline (finite) streams: sample g is frame g % per_scene of scene ids[g / per_scene] */
        int64_t per_scene, start, total;
        out_kind out;
        bool ended;                     /* loop side: the end was delivered */
        /* shared-memory transport: n_slots slots of slot_bytes in a sealed memfd the client
         * maps; the producer fills only free slots, the client releases what it got */
        int shm_fd;
        uint8_t *shm;
        size_t slot_bytes;
        int n_slots;
        uint8_t slot_state[MAX_SLOTS];  /* under lock */
        /* the producer */
        uv_thread_t thread;
        bool started;
        uv_mutex_t lock;
        uv_cond_t cond;
        bool stop, exited;              /* under lock */
        aug_batch *ring[MAX_LOOKAHEAD]; /* under lock */
        int head, count;
        int err;                        /* under lock: the producer failed */
        char errmsg[256];
        /* loop side */
        rsd_deferred *waiting;
        int64_t delivered;
        struct aug_stream *next;
} aug_stream;

struct rsd_augment {
        rsd_daemon *d;
        uv_async_t async;
        aug_stream *streams;            /* open */
        aug_stream *zombies;            /* closed, producer still finishing */
        int64_t next_id;
};

static void batch_free(aug_batch *b) {
        if (!b)
                return;
        if (b->slot >= 0)
                b->depth = b->clean = NULL, b->color = b->valid = NULL; /* the slot's, not ours */
        free(b->depth);
        free(b->clean);
        free(b->color);
        free(b->valid);
        for (int i = 0; i < b->n_files; i++)
                free(b->files[i].data);
        free(b->files);
        cJSON_Delete(b->samples);
        free(b);
}

/* ---- the producer thread ---- */

typedef struct scene_cache {
        bool loaded;
        rsd_noise_scene sc;
        rsd_noise_plan *plan;   /* physical and naive: the model's draw parameters on the scene */
        /* offline: at the stream's size, made once */
        uint8_t *color_png;
        size_t color_png_len;
        float *clean;           /* NULL when the scene is at the stream's size (gt_m is) */
        uint8_t *color;
} scene_cache;

static int fail(aug_stream *s, int k, const char *fmt, ...) __attribute__((format(printf, 3, 4)));
static int fail(aug_stream *s, int k, const char *fmt, ...) {
        va_list ap;
        uv_mutex_lock(&s->lock);
        va_start(ap, fmt);
        vsnprintf(s->errmsg, sizeof(s->errmsg), fmt, ap);
        va_end(ap);
        s->err = k < 0 ? k : -EIO;
        uv_mutex_unlock(&s->lock);
        return k;
}

static bool stopping(aug_stream *s) {
        uv_mutex_lock(&s->lock);
        bool r = s->stop;
        uv_mutex_unlock(&s->lock);
        return r;
}

/* Loads scene i once; for the noise models also its plan, after which the features go: a
 * stream draws every frame of the scene from the plan. */
static int scene_get(aug_stream *s, rsd_store *st, scene_cache *cache, int i, const rsd_noise_model *m) {
        scene_cache *c = &cache[i];
        if (c->loaded)
                return 0;
        char err[256];
        int k;
        if (s->images) {
                size_t n = (size_t)s->img_cam.width * (size_t)s->img_cam.height;
                float *d = malloc(n * sizeof(float));
                uint8_t *col = s->img_color ? malloc(n * 3) : NULL;
                if (!d || (s->img_color && !col)) {
                        free(d);
                        free(col);
                        return fail(s, -ENOMEM, "out of memory");
                }
                memcpy(d, s->img_depth + (size_t)i * n, n * sizeof(float));
                if (col)
                        memcpy(col, s->img_color + (size_t)i * n * 3, n * 3);
                if ((k = rsd_noise_scene_from_image(&s->img_cam, d, col, &c->sc)) < 0)
                        return fail(s, k, "image %d: cannot compute its features: %s", i, strerror(-k));
        } else if ((k = rsd_noise_scene_load(st, s->ids[i], s->gt, &c->sc, err, sizeof(err))) < 0) {
                return fail(s, k, "%s", err);
        }
        size_t npx = (size_t)c->sc.width * (size_t)c->sc.height;
        for (size_t p = 0; p < npx; p++)        /* holes as 0, once: samples copy the clean depth */
                if (!(c->sc.gt_m[p] > 0) || !isfinite(c->sc.gt_m[p]))
                        c->sc.gt_m[p] = 0;
        if (m) {
                c->sc.cam.kind = rsd_noise_model_camera(m); /* the model's camera, as model.compare does */
                size_t n = (size_t)c->sc.width * (size_t)c->sc.height;
                rsd_pixel_features *pf = malloc(n * sizeof(*pf));
                if (!pf) {
                        rsd_noise_scene_free(&c->sc);
                        return fail(s, -ENOMEM, "out of memory");
                }
                for (size_t p = 0; p < n; p++)
                        rsd_fit_features_from_planes(&c->sc.feat, p, &pf[p]);
                k = rsd_noise_plan_new(m, &c->sc.cam, c->sc.gt_m, pf, &c->plan);
                free(pf);
                if (k < 0) {
                        rsd_noise_scene_free(&c->sc);
                        return fail(s, k, "scene %" PRId64 ": cannot prepare the noise model: %s", s->ids[i],
                                    strerror(-k));
                }
        }
        c->loaded = true;
        return 0;
}

/* One sample of a batch: what a pool item needs, and what it reports. */
typedef struct sample_job {
        aug_stream *s;
        aug_batch *bt;
        scene_cache *cache;
        rsd_vae_gen *g;
        int *scene;             /* cache index of sample j */
        uint64_t *seed;         /* its noise seed */
        int64_t *frame;         /* offline: its frame number within its scene */
        float *tmp;             /* batch × tmp_n scratch */
        size_t tmp_n;
        int *err;               /* per sample */
} sample_job;

static aug_file *file_slot(aug_batch *bt, int j, int f) {
        return &bt->files[j * FILES_PER_SAMPLE + f];
}

/* The frame's files: depth/N.png (Z16 in the scene's depth unit) or depth/N.npy (float32
 * metres), and color/N.png (the scene's colour median, one per frame as in an export). */
static int sample_files(aug_stream *s, aug_batch *bt, int j, scene_cache *c, int64_t scene, int64_t frame) {
        size_t out_n = (size_t)s->width * (size_t)s->height;
        const float *od = bt->depth + (size_t)j * out_n;
        aug_file *f = file_slot(bt, j, 0);
        int k;
        if (s->out == OUT_PNG) {
                uint16_t *z = malloc(out_n * sizeof(*z));
                if (!z)
                        return -ENOMEM;
                double inv = 1.0 / c->sc.cam.depth_scale;
                for (size_t p = 0; p < out_n; p++) {
                        double q = rint(od[p] * inv);
                        z[p] = q >= 0 && q <= 65535 ? (uint16_t)q : 0;
                }
                k = rsd_png_encode_gray16(z, s->width, s->height, 1, &f->data, &f->len);
                free(z);
                if (k < 0)
                        return k;
                snprintf(f->name, sizeof(f->name), "scene_%06" PRId64 "/depth/%06" PRId64 ".png", scene, frame);
        } else {
                if (!(f->data = malloc(out_n * sizeof(float))))
                        return -ENOMEM;
                memcpy(f->data, od, out_n * sizeof(float));
                f->len = out_n * sizeof(float);
                f->ndim = 2;
                f->shape[0] = s->height;
                f->shape[1] = s->width;
                snprintf(f->name, sizeof(f->name), "scene_%06" PRId64 "/depth/%06" PRId64 ".npy", scene, frame);
        }
        f = file_slot(bt, j, 1);
        if (!(f->data = malloc(c->color_png_len)))
                return -ENOMEM;
        memcpy(f->data, c->color_png, c->color_png_len);
        f->len = c->color_png_len;
        snprintf(f->name, sizeof(f->name), "scene_%06" PRId64 "/color/%06" PRId64 ".png", scene, frame);
        return 0;
}

/* Offline, once per scene and stream: its colour and clean depth at the stream's size and
 * the colour PNG every frame repeats. On the producer thread, before the batch's samples. */
static int scene_offline_prepare(aug_stream *s, scene_cache *c) {
        if (c->color_png)
                return 0;
        rsd_noise_scene *sc = &c->sc;
        size_t out_n = (size_t)s->width * (size_t)s->height;
        bool same = sc->width == s->width && sc->height == s->height;
        int k = 0;
        if (!same) {
                if (!(c->clean = malloc(out_n * sizeof(float))) || !(c->color = calloc(out_n, 3)))
                        return -ENOMEM;
                k = rsd_image_resize_f32(sc->gt_m, sc->width, sc->height, c->clean, s->width, s->height, 1);
                if (k == 0 && sc->color)
                        k = rsd_image_resize_u8(sc->color, sc->width, sc->height, 3, c->color, s->width, s->height, 0);
        } else if (!sc->color && !(c->color = calloc(out_n, 3))) {
                return -ENOMEM;
        }
        if (k == 0)
                k = rsd_png_encode_rgb8(c->color ? c->color : sc->color, s->width, s->height, 1, &c->color_png,
                                        &c->color_png_len);
        return k;
}

/* A scene's own files, with the first of its frames a stream writes: proxy_gt.png (Z16) and
 * proxy_gt.npy (float32 metres) of the clean depth the frames came from, and camera.json
 * (the scene's calibration scaled to the stream's size), so the directory imports as an
 * export (rsdctl scene import). */
static int scene_files(aug_stream *s, aug_batch *bt, int j, scene_cache *c, int64_t scene) {
        rsd_noise_scene *sc = &c->sc;
        size_t out_n = (size_t)s->width * (size_t)s->height;
        const float *clean = c->clean ? c->clean : sc->gt_m;
        uint16_t *z = malloc(out_n * sizeof(*z));
        float *npy = malloc(out_n * sizeof(float));
        if (!z || !npy) {
                free(z);
                free(npy);
                return -ENOMEM;
        }
        for (size_t p = 0; p < out_n; p++) {
                float v = clean[p] > 0 && isfinite(clean[p]) ? clean[p] : 0;
                double q = rint(v / sc->cam.depth_scale);
                npy[p] = v;
                z[p] = q >= 0 && q <= 65535 ? (uint16_t)q : 0;
        }
        aug_file *f = file_slot(bt, j, 2);
        int k = rsd_png_encode_gray16(z, s->width, s->height, 1, &f->data, &f->len);
        free(z);
        snprintf(f->name, sizeof(f->name), "scene_%06" PRId64 "/proxy_gt.png", scene);
        f = file_slot(bt, j, 3);
        f->data = (uint8_t *)npy;
        f->len = out_n * sizeof(float);
        f->ndim = 2;
        f->shape[0] = s->height;
        f->shape[1] = s->width;
        snprintf(f->name, sizeof(f->name), "scene_%06" PRId64 "/proxy_gt.npy", scene);
        if (k < 0)
                return k;
        double sx = (double)s->width / sc->width, sy = (double)s->height / sc->height;
        cJSON *cj = cJSON_CreateObject();
        cJSON_AddStringToObject(cj, "model", sc->camera_model);
        cJSON_AddStringToObject(cj, "serial", "synthetic");
        cJSON_AddNumberToObject(cj, "width", s->width);
        cJSON_AddNumberToObject(cj, "height", s->height);
        cJSON_AddNumberToObject(cj, "fx", sc->cam.fx * sx);
        cJSON_AddNumberToObject(cj, "fy", sc->cam.fy * sy);
        cJSON_AddNumberToObject(cj, "cx", (sc->cam.cx + 0.5) * sx - 0.5);
        cJSON_AddNumberToObject(cj, "cy", (sc->cam.cy + 0.5) * sy - 0.5);
        cJSON_AddNumberToObject(cj, "depth_scale", sc->cam.depth_scale);
        cJSON_AddNumberToObject(cj, "baseline_m", sc->cam.baseline_m);
        cJSON_AddStringToObject(cj, "label", sc->label);
        cJSON_AddNumberToObject(cj, "scene_id", (double)scene);
        cJSON_AddNumberToObject(cj, "frames", (double)s->per_scene);
        cJSON_AddTrueToObject(cj, "synthetic");
        char *txt = cJSON_Print(cj);
        cJSON_Delete(cj);
        if (!txt)
                return -ENOMEM;
        f = file_slot(bt, j, 4);
        f->data = (uint8_t *)txt;
        f->len = strlen(txt);
        snprintf(f->name, sizeof(f->name), "scene_%06" PRId64 "/camera.json", scene);
        return 0;
}

/* Sample j of the batch: noisy depth (drawn or decoded), clean depth and colour at the
 * stream's size, validity. Runs on a pool thread for the noise models. */
static void sample_make(void *arg, int j) {
        sample_job *J = arg;
        aug_stream *s = J->s;
        scene_cache *c = &J->cache[J->scene[j]];
        rsd_noise_scene *sc = &c->sc;
        size_t n = (size_t)sc->width * (size_t)sc->height, out_n = (size_t)s->width * (size_t)s->height;
        float *tmp = J->tmp + (size_t)j * J->tmp_n;
        float *od = J->bt->depth + (size_t)j * out_n, *oc = J->bt->clean + (size_t)j * out_n;
        uint8_t *ocol = J->bt->color + (size_t)j * out_n * 3, *ov = J->bt->valid + (size_t)j * out_n;
        bool same = sc->width == s->width && sc->height == s->height;
        int k;
        if (!J->g && same) {
                /* the common case: drawn straight into the batch, nothing to convert or resize */
                k = rsd_noise_plan_sample_metres(c->plan, J->seed[j], 0, sc->height, od, ov);
                memcpy(oc, sc->gt_m, n * sizeof(float));
                if (sc->color)
                        memcpy(ocol, sc->color, n * 3);
                else
                        memset(ocol, 0, n * 3);
                if (k == 0 && s->out != OUT_ARRAYS)
                        k = sample_files(s, J->bt, j, c, s->ids[J->scene[j]], J->frame[j]);
                J->err[j] = k;
                return;
        }
        if (J->g) {
                k = rsd_vae_gen_frames(J->g, sc->gt_m, sc->color, sc->width, sc->height, 1, J->seed[j], tmp);
        } else {
                /* the Z16 frame in the scratch's first half, converted in place from the top */
                uint16_t *z16 = (uint16_t *)tmp;
                k = rsd_noise_plan_sample(c->plan, J->seed[j], 0, sc->height, z16);
                for (size_t p = n; k == 0 && p-- > 0;)
                        tmp[p] = (float)(z16[p] * sc->cam.depth_scale);
        }
        if (k == 0 && same) {
                memcpy(od, tmp, n * sizeof(float));
                memcpy(oc, sc->gt_m, n * sizeof(float));
        } else if (k == 0) {
                /* nearest for depth: an interpolated depth would be a new, wrong one */
                k = rsd_image_resize_f32(tmp, sc->width, sc->height, od, s->width, s->height, 1);
                if (k == 0)
                        k = rsd_image_resize_f32(sc->gt_m, sc->width, sc->height, oc, s->width, s->height, 1);
        }
        if (k == 0 && sc->color)
                k = same ? (memcpy(ocol, sc->color, n * 3), 0)
                         : rsd_image_resize_u8(sc->color, sc->width, sc->height, 3, ocol, s->width, s->height, 0);
        else if (k == 0)
                memset(ocol, 0, out_n * 3);
        for (size_t p = 0; k == 0 && p < out_n; p++) {
                if (!(od[p] > 0) || !isfinite(od[p]))
                        od[p] = 0;
                if (!(oc[p] > 0))
                        oc[p] = 0;
                ov[p] = od[p] > 0;
        }
        if (k == 0 && s->out != OUT_ARRAYS)
                k = sample_files(s, J->bt, j, c, s->ids[J->scene[j]], J->frame[j]);
        J->err[j] = k;
}

static int produce(aug_stream *s, rsd_store *st) {
        rsd_model_version v = {0};
        rsd_noise_model *m = NULL;
        rsd_vae_gen *g = NULL;
        scene_cache *cache = calloc((size_t)s->n_ids, sizeof(*cache));
        sample_job J = {.s = s, .cache = cache};
        int k = 0;
        char err[256] = "";

        J.scene = calloc((size_t)s->batch, sizeof(int));
        J.seed = calloc((size_t)s->batch, sizeof(uint64_t));
        J.err = calloc((size_t)s->batch, sizeof(int));
        J.frame = calloc((size_t)s->batch, sizeof(int64_t));
        if (!cache || !J.scene || !J.seed || !J.err || !J.frame) {
                k = fail(s, -ENOMEM, "out of memory");
                goto out;
        }
        if (s->kind == GEN_NAIVE) {
                k = rsd_noise_model_new_from_list(RSD_NOISE_D435, NAIVE_EFFECTS, &m);
        } else if ((k = rsd_model_version_load(st, s->model, s->version, &v)) == 0) {
                if (s->kind == GEN_PHYSICAL) {
                        k = rsd_model_build(&v, &m);
                } else {
                        uint8_t *w = NULL;
                        size_t len = 0;
                        k = rsd_model_vae_weights(st, v.model_id, v.version, &w, &len);
                        if (k == 0)
                                k = rsd_vae_gen_new(w, len, 1, &g, err, sizeof(err));
                        free(w);
                }
        }
        if (k < 0) {
                fail(s, k, "generator %s: cannot load it: %s", s->kind == GEN_NAIVE ? "naive" : s->model,
                     err[0] ? err : strerror(-k));
                goto out;
        }
        J.g = g;
        size_t out_n = (size_t)s->width * (size_t)s->height;
        for (int64_t b = 0; !stopping(s); b++) {
                /* room in the ring, and with shared memory a slot the client has released */
                int slot = -1;
                uv_mutex_lock(&s->lock);
                for (;;) {
                        if (!s->stop && s->count < s->lookahead && s->shm)
                                for (int i = 0; i < s->n_slots && slot < 0; i++)
                                        if (s->slot_state[i] == SLOT_FREE)
                                                slot = i;
                        if (s->stop || (s->count < s->lookahead && (!s->shm || slot >= 0)))
                                break;
                        uv_cond_wait(&s->cond, &s->lock);
                }
                bool stop = s->stop;
                if (!stop && slot >= 0)
                        s->slot_state[slot] = SLOT_BUSY;
                uv_mutex_unlock(&s->lock);
                if (stop)
                        break;
                uint64_t t0 = rsd_now_usec();
                aug_batch *bt = calloc(1, sizeof(*bt));
                if (bt && slot >= 0) {
                        uint8_t *base = s->shm + (size_t)slot * s->slot_bytes;
                        size_t np = (size_t)s->batch * out_n;
                        bt->slot = slot;
                        bt->depth = (float *)base;
                        bt->clean = (float *)(base + np * 4);
                        bt->color = base + np * 8;
                        bt->valid = base + np * 11;
                } else if (bt) {
                        bt->slot = -1;
                        bt->depth = malloc(s->batch * out_n * sizeof(float));
                        bt->clean = malloc(s->batch * out_n * sizeof(float));
                        bt->color = malloc(s->batch * out_n * 3);
                        bt->valid = malloc(s->batch * out_n);
                }
                if (!bt || !bt->depth || !bt->clean || !bt->color || !bt->valid ||
                    !(bt->samples = cJSON_CreateArray())) {
                        batch_free(bt);
                        k = fail(s, -ENOMEM, "out of memory");
                        goto out;
                }
                bt->index = b;
                J.bt = bt;
                int64_t g0 = s->start + b * s->batch;
                bt->n = s->per_scene ? (int)RSD_MIN((int64_t)s->batch, s->total - g0) : s->batch;
                if (bt->n <= 0) {
                        /* a finite stream's end: one empty batch says so, then the producer stops */
                        bt->n = 0;
                        bt->end = true;
                        uv_mutex_lock(&s->lock);
                        s->ring[(s->head + s->count) % s->lookahead] = bt;
                        s->count++;
                        uv_mutex_unlock(&s->lock);
                        uv_async_send(&s->a->async);
                        break;
                }
                if (s->out != OUT_ARRAYS && !(bt->files = calloc((size_t)s->batch * FILES_PER_SAMPLE, sizeof(aug_file)))) {
                        batch_free(bt);
                        k = fail(s, -ENOMEM, "out of memory");
                        goto out;
                }
                /* which scene and seed each sample gets, and the scenes loaded, on this thread */
                size_t need = 0;
                for (int j = 0; j < bt->n; j++) {
                        uint64_t gi;
                        int si;
                        if (s->per_scene) {
                                /* offline: keyed by (seed, scene, frame) alone, so a resumed run
                                 * (another start, another batch size) writes the same frames */
                                gi = (uint64_t)(g0 + j);
                                si = (int)(gi / (uint64_t)s->per_scene);
                                J.frame[j] = (int64_t)(gi % (uint64_t)s->per_scene);
                                J.seed[j] = rsd_hash64(s->seed ^ rsd_hash64(((uint64_t)s->ids[si] << 32) ^
                                                                            (uint64_t)J.frame[j]));
                        } else {
                                gi = (uint64_t)((b * s->batch + j) * s->world + s->rank);
                                uint64_t h = rsd_hash64(s->seed ^ rsd_hash64(gi + 1));
                                si = (int)(h % (uint64_t)s->n_ids);
                                J.seed[j] = rsd_hash64(h + 0x51ed);
                        }
                        if ((k = scene_get(s, st, cache, si, m)) < 0) {
                                batch_free(bt);
                                goto out;
                        }
                        J.scene[j] = si;
                        if (s->out != OUT_ARRAYS) {
                                if ((k = scene_offline_prepare(s, &cache[si])) == 0 &&
                                    (J.frame[j] == 0 || (int64_t)gi == s->start))
                                        k = scene_files(s, bt, j, &cache[si], s->ids[si]);
                                if (k < 0) {
                                        fail(s, k, "scene %" PRId64 ": cannot encode its files: %s", s->ids[si],
                                             strerror(-k));
                                        batch_free(bt);
                                        goto out;
                                }
                        }
                        size_t n = (size_t)cache[si].sc.width * (size_t)cache[si].sc.height;
                        need = RSD_MAX(need, n);
                        cJSON *e = cJSON_CreateObject();
                        cJSON_AddNumberToObject(e, "index", (double)gi);
                        cJSON_AddNumberToObject(e, s->images ? "image" : "scene", (double)s->ids[si]);
                        if (s->per_scene)
                                cJSON_AddNumberToObject(e, "frame", (double)J.frame[j]);
                        cJSON_AddItemToArray(bt->samples, e);
                }
                if (need > J.tmp_n) {
                        free(J.tmp);
                        J.tmp_n = need;
                        if (!(J.tmp = malloc((size_t)s->batch * need * sizeof(float)))) {
                                J.tmp_n = 0;
                                batch_free(bt);
                                k = fail(s, -ENOMEM, "out of memory");
                                goto out;
                        }
                }
                if (stopping(s)) {
                        batch_free(bt);
                        break;
                }
                /* The noise models draw samples on the pool, in parallel; the VAE generator is
                 * one network whose GEMMs already use the pool, so its samples go one by one. */
                if (g)
                        for (int j = 0; j < bt->n; j++)
                                sample_make(&J, j);
                else
                        rsd_nn_parallel_for(bt->n, sample_make, &J);
                if (bt->files) {
                        /* the used slots, in order */
                        int nf = 0;
                        for (int i = 0; i < bt->n * FILES_PER_SAMPLE; i++)
                                if (bt->files[i].data)
                                        bt->files[nf++] = bt->files[i];
                        bt->n_files = nf;
                }
                for (int j = 0; j < bt->n; j++)
                        if ((k = J.err[j]) < 0) {
                                fail(s, k, "scene %" PRId64 ": generating a frame failed: %s", s->ids[J.scene[j]],
                                     strerror(-k));
                                batch_free(bt);
                                goto out;
                        }
                bt->generate_s = (double)(rsd_now_usec() - t0) / 1e6;
                uv_mutex_lock(&s->lock);
                s->ring[(s->head + s->count) % s->lookahead] = bt;
                s->count++;
                uv_mutex_unlock(&s->lock);
                uv_async_send(&s->a->async);
        }
        k = 0;
out:
        for (int i = 0; cache && i < s->n_ids; i++)
                if (cache[i].loaded) {
                        rsd_noise_scene_free(&cache[i].sc);
                        rsd_noise_plan_free(cache[i].plan);
                        free(cache[i].color_png);
                        free(cache[i].clean);
                        free(cache[i].color);
                }
        free(cache);
        free(J.tmp);
        free(J.scene);
        free(J.seed);
        free(J.err);
        free(J.frame);
        rsd_noise_model_free(m);
        rsd_vae_gen_free(g);
        rsd_model_version_done(&v);
        return k;
}

static void producer(void *arg) {
        aug_stream *s = arg;
        /* background work: the loop and the recorder go first */
        setpriority(PRIO_PROCESS, (id_t)syscall(SYS_gettid), 10);
        rsd_store *st = NULL;
        char *err = NULL;
        int k = rsd_store_open(s->db_path, rsd_migrations, rsd_migrations_count, &st, &err);
        if (k < 0)
                fail(s, k, "cannot open the database: %s", err ? err : strerror(-k));
        else
                produce(s, st);
        free(err);
        rsd_store_close(st);
        uv_mutex_lock(&s->lock);
        s->exited = true;
        uv_mutex_unlock(&s->lock);
        uv_async_send(&s->a->async);
}

/* ---- the loop side ---- */

static void stream_free(aug_stream *s) {
        for (int i = 0; i < s->count; i++)
                batch_free(s->ring[(s->head + i) % s->lookahead]);
        uv_mutex_destroy(&s->lock);
        uv_cond_destroy(&s->cond);
        if (s->shm)
                munmap(s->shm, s->slot_bytes * (size_t)s->n_slots);
        if (s->shm_fd >= 0)
                close(s->shm_fd);
        free(s->ids);
        free(s->db_path);
        free(s->img_depth);
        free(s->img_color);
        free(s);
}

/* The batch is in r (k < 0: an attachment could not be added, r says so instead). */
static void batch_sent(aug_stream *s, aug_batch *b, rsd_reply *r, int k) {
        batch_free(b);
        if (k < 0) {
                cJSON_Delete(r->result);
                r->result = NULL;
                rsd_reply_error(r, RSD_RPC_INTERNAL_ERROR, "out of memory");
        }
        s->delivered++;
}

/* Answers r with the oldest batch of s (taken off the ring). */
static void batch_reply(aug_stream *s, aug_batch *b, rsd_reply *r) {
        int64_t B = b->n, H = s->height, W = s->width;     /* a finite stream's last batch: fewer */
        int64_t shape3[3] = {B, H, W}, shape4[4] = {B, H, W, 3};
        size_t n = (size_t)(B * H * W);
        r->result = cJSON_CreateObject();
        cJSON_AddNumberToObject(r->result, "stream", (double)s->id);
        cJSON_AddNumberToObject(r->result, "index", (double)b->index);
        if (b->end) {
                cJSON_AddTrueToObject(r->result, "end");
                cJSON_AddItemToObject(r->result, "samples", b->samples);
                b->samples = NULL;
                batch_free(b);
                s->ended = true;
                return;
        }
        cJSON_AddNumberToObject(r->result, "generate_s", b->generate_s);
        cJSON_AddItemToObject(r->result, "samples", b->samples);
        b->samples = NULL;
        if (b->slot >= 0) {
                /* the arrays are in the client's mapping already: say where */
                cJSON_AddNumberToObject(r->result, "slot", b->slot);
                uv_mutex_lock(&s->lock);
                s->slot_state[b->slot] = SLOT_HELD;
                uv_mutex_unlock(&s->lock);
                batch_free(b);
                s->delivered++;
                return;
        }
        if (b->files) {
                int k = 0;
                for (int i = 0; i < b->n_files; i++) {
                        aug_file *f = &b->files[i];
                        int64_t len = (int64_t)f->len;
                        k |= f->ndim ? rsd_reply_attach(r, f->name, "<f4", NULL, 2, f->shape, f->data, f->len)
                                     : rsd_reply_attach(r, f->name, "|u1", strstr(f->name, ".png") ? "png" : NULL, 1,
                                                        &len, f->data, f->len);
                        f->data = NULL;
                }
                batch_sent(s, b, r, k);
                return;
        }
        int k = rsd_reply_attach(r, "depth", "<f4", NULL, 3, shape3, b->depth, n * sizeof(float));
        b->depth = NULL;
        k |= rsd_reply_attach(r, "clean", "<f4", NULL, 3, shape3, b->clean, n * sizeof(float));
        b->clean = NULL;
        k |= rsd_reply_attach(r, "color", "|u1", NULL, 4, shape4, b->color, n * 3);
        b->color = NULL;
        k |= rsd_reply_attach(r, "valid", "|u1", NULL, 3, shape3, b->valid, n);
        b->valid = NULL;
        batch_sent(s, b, r, k);
}

static aug_batch *take(aug_stream *s) {
        uv_mutex_lock(&s->lock);
        aug_batch *b = NULL;
        if (s->count > 0) {
                b = s->ring[s->head];
                s->head = (s->head + 1) % s->lookahead;
                s->count--;
                uv_cond_signal(&s->cond);       /* room for the producer */
        }
        uv_mutex_unlock(&s->lock);
        return b;
}

/* Unlinks s and lets its producer finish in the background (the loop never waits for it). */
static void stream_close(rsd_augment *a, aug_stream *s, const char *why) {
        for (aug_stream **p = &a->streams; *p; p = &(*p)->next)
                if (*p == s) {
                        *p = s->next;
                        break;
                }
        if (s->waiting) {
                rsd_reply r = {0};
                rsd_reply_error(&r, RSD_RPC_NOT_FOUND, "stream %" PRId64 " was closed: %s", s->id, why);
                rsd_deferred_send(s->waiting, &r);
                s->waiting = NULL;
        }
        uv_mutex_lock(&s->lock);
        s->stop = true;
        uv_cond_broadcast(&s->cond);
        uv_mutex_unlock(&s->lock);
        s->next = a->zombies;
        a->zombies = s;
        uv_async_send(&a->async);
}

static void reap(rsd_augment *a, bool wait) {
        for (aug_stream **p = &a->zombies; *p;) {
                aug_stream *s = *p;
                uv_mutex_lock(&s->lock);
                bool done = s->exited || !s->started;
                uv_mutex_unlock(&s->lock);
                if (!done && !wait) {
                        p = &s->next;
                        continue;
                }
                if (s->started)
                        uv_thread_join(&s->thread);
                *p = s->next;
                stream_free(s);
        }
}

static void on_async(uv_async_t *h) {
        rsd_augment *a = h->data;
        for (aug_stream *s = a->streams, *next; s; s = next) {
                next = s->next;
                if (!s->waiting)
                        continue;
                aug_batch *b = take(s);
                if (b) {
                        rsd_reply r = {0};
                        batch_reply(s, b, &r);
                        rsd_deferred_send(s->waiting, &r);
                        s->waiting = NULL;
                        continue;
                }
                uv_mutex_lock(&s->lock);
                int err = s->err;
                char msg[256];
                snprintf(msg, sizeof(msg), "%s", s->errmsg);
                uv_mutex_unlock(&s->lock);
                if (err) {
                        rsd_reply r = {0};
                        rsd_reply_error(&r, RSD_RPC_INTERNAL_ERROR, "stream %" PRId64 ": %s", s->id, msg);
                        rsd_deferred_send(s->waiting, &r);
                        s->waiting = NULL;
                        log_warning("augment stream %" PRId64 ": %s; closed", s->id, msg);
                        stream_close(a, s, msg);
                }
        }
        reap(a, false);
}

int rsd_augment_new(rsd_daemon *d, rsd_augment **ret) {
        rsd_augment *a = calloc(1, sizeof(*a));
        if (!a)
                return -ENOMEM;
        a->d = d;
        a->next_id = 1;
        int k = uv_async_init(d->loop, &a->async, on_async);
        if (k < 0) {
                free(a);
                return k;
        }
        a->async.data = a;
        *ret = a;
        return 0;
}

static void on_closed(uv_handle_t *h) {
        free(h->data);
}

void rsd_augment_free(rsd_augment *a) {
        if (!a)
                return;
        while (a->streams) {
                aug_stream *s = a->streams;
                if (s->waiting) {
                        rsd_deferred_drop(s->waiting);
                        s->waiting = NULL;
                }
                stream_close(a, s, "rsdd is stopping");
        }
        reap(a, true);
        uv_close((uv_handle_t *)&a->async, on_closed);
}

void rsd_augment_client_closed(rsd_augment *a, rsd_client *c) {
        for (aug_stream *s = a ? a->streams : NULL, *next; s; s = next) {
                next = s->next;
                if (s->client != c)
                        continue;
                if (s->waiting) {
                        rsd_deferred_drop(s->waiting);  /* nobody to answer */
                        s->waiting = NULL;
                }
                stream_close(a, s, "its connection closed");
        }
}

int rsd_augment_streams(rsd_augment *a) {
        int n = 0;
        for (aug_stream *s = a ? a->streams : NULL; s; s = s->next)
                n++;
        return n;
}

/* ---- methods ---- */

static aug_stream *find(rsd_augment *a, rsd_client *c, int64_t id) {
        for (aug_stream *s = a->streams; s; s = s->next)
                if (s->id == id && s->client == c)
                        return s;
        return NULL;
}

/* Size of a processed scene; -ENOENT no scene, -ENODATA not processed. */
static int scene_size(rsd_store *st, int64_t id, int *w, int *h) {
        sqlite3_stmt *q;
        int rc = sqlite3_prepare_v2(rsd_store_db(st), "SELECT s.width, s.height, (SELECT count(*) FROM scene_gt g "
                                    "WHERE g.scene_id = s.id) FROM scenes s WHERE s.id = ?1", -1, &q, NULL);
        if (rc != SQLITE_OK)
                return rsd_store_fail(st, rc);
        sqlite3_bind_int64(q, 1, id);
        rc = sqlite3_step(q);
        int k = rc == SQLITE_ROW ? 0 : rc == SQLITE_DONE ? -ENOENT : rsd_store_fail(st, rc);
        if (k == 0) {
                *w = sqlite3_column_int(q, 0);
                *h = sqlite3_column_int(q, 1);
                if (sqlite3_column_int(q, 2) == 0)
                        k = -ENODATA;
        }
        sqlite3_finalize(q);
        return k;
}

static double num_or(const cJSON *o, const char *key, double def) {
        const cJSON *v = cJSON_GetObjectItemCaseSensitive(o, key);
        return cJSON_IsNumber(v) ? v->valuedouble : def;
}

/* The clean images a client sent as augment.open's attachments: "depth" (<f4 metres, [n, h, w]
 * or [h, w], 0 = hole) and optionally "color" (|u1, [n, h, w, 3]); "image" describes their
 * camera. The stream takes the arrays. */
static int images_param(aug_stream *s, const cJSON *image, const cJSON *params, const char *label, int64_t per_scene,
                        rsd_reply *r) {
        if (image && !cJSON_IsObject(image))
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"image\" must be an object (the "
                                       "images' camera: camera, fx, fy, cx, cy, baseline_m, depth_scale)");
        if (label || cJSON_GetObjectItemCaseSensitive(params, "scenes") || per_scene)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "images come instead of \"scenes\" or \"label\", "
                                       "and not in a finite stream (\"per_scene\")");
        rsd_attachment *dep = NULL, *col = NULL;
        for (size_t i = 0; i < r->n_in_atts; i++) {
                rsd_attachment *a = &r->in_atts[i];
                if (strcmp(a->name, "depth") == 0 && !dep)
                        dep = a;
                else if (strcmp(a->name, "color") == 0 && !col)
                        col = a;
                else
                        return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "attachment \"%s\": an augment.open takes one "
                                               "\"depth\" and at most one \"color\"", a->name);
        }
        if (!dep)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "with \"image\", attach the clean depth as "
                                       "\"depth\" (<f4, [n, height, width], metres)");
        int n = dep->ndim == 3 ? (int)dep->shape[0] : 1, h = (int)dep->shape[dep->ndim - 2],
            w = (int)dep->shape[dep->ndim - 1];
        if (strcmp(dep->dtype, "<f4") || (dep->ndim != 2 && dep->ndim != 3) || n < 1 || n > 4096 || w < 16 ||
            h < 16 || w > 4096 || h > 4096 || dep->nbytes != (size_t)n * h * w * 4)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "attachment \"depth\" must be <f4 [n, height, "
                                       "width] (1..4096 images of 16..4096 pixels a side) with nbytes to match");
        if (col && (strcmp(col->dtype, "|u1") || col->ndim != (dep->ndim == 3 ? 4 : 3) ||
                    col->nbytes != (size_t)n * h * w * 3 || col->shape[col->ndim - 1] != 3 ||
                    col->shape[col->ndim - 2] != w || col->shape[col->ndim - 3] != h))
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "attachment \"color\" must be |u1 [n, height, "
                                       "width, 3], the depth's images");
        const cJSON *cm = image ? cJSON_GetObjectItemCaseSensitive(image, "camera") : NULL;
        if (cm && (!cJSON_IsString(cm) || (strcmp(cm->valuestring, "D435") && strcmp(cm->valuestring, "D415"))))
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "image.camera must be D435 or D415");
        rsd_noise_camera *cam = &s->img_cam;
        if (rsd_noise_camera_nominal(cm && strcmp(cm->valuestring, "D415") == 0 ? RSD_NOISE_D415 : RSD_NOISE_D435, w,
                                     h, cam) < 0)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "no nominal calibration for %dx%d: give image.fx", w, h);
        cam->fx = num_or(image, "fx", cam->fx);
        cam->fy = num_or(image, "fy", cam->fy);
        cam->cx = num_or(image, "cx", cam->cx);
        cam->cy = num_or(image, "cy", cam->cy);
        cam->baseline_m = num_or(image, "baseline_m", cam->baseline_m);
        cam->depth_scale = num_or(image, "depth_scale", cam->depth_scale);
        if (!(cam->fx > 0 && cam->fy > 0 && cam->baseline_m > 0 && cam->baseline_m < 1 && cam->depth_scale > 0 &&
              cam->depth_scale <= 0.01))
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "image: fx and fy must be > 0, baseline_m in (0, 1) m, "
                                       "depth_scale in (0, 0.01] m");
        if (!(s->ids = calloc((size_t)n, sizeof(*s->ids))))
                return rsd_reply_error(r, RSD_RPC_INTERNAL_ERROR, "out of memory");
        for (int i = 0; i < n; i++)
                s->ids[i] = i;
        s->n_ids = n;
        s->images = true;
        s->width = w;
        s->height = h;
        s->img_depth = (float *)dep->data;      /* taken from the request */
        dep->data = NULL;
        if (col) {
                s->img_color = (uint8_t *)col->data;
                col->data = NULL;
        }
        return 0;
}

int rsd_rpc_augment_open(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        rsd_augment *a = d->augment;
        const char *gen, *label, *gt, *files, *transport;
        int64_t batch, width, height, seed, rank, world, lookahead, per_scene, start;
        if (!a)
                return rsd_rpc_no_jobs(d, r);
        if (rsd_rpc_param_str(r, params, "generator", 80, &gen) < 0 ||
            rsd_rpc_param_str(r, params, "label", 200, &label) < 0 || rsd_rpc_param_str(r, params, "gt", 8, &gt) < 0 ||
            rsd_rpc_param_int(r, params, "batch", false, 8, 1, 64, &batch) < 0 ||
            rsd_rpc_param_int(r, params, "width", false, 0, 16, 4096, &width) < 0 ||
            rsd_rpc_param_int(r, params, "height", false, 0, 16, 4096, &height) < 0 ||
            rsd_rpc_param_int(r, params, "seed", false, 1, 0, INT64_MAX, &seed) < 0 ||
            rsd_rpc_param_int(r, params, "world", false, 1, 1, 1024, &world) < 0 ||
            rsd_rpc_param_int(r, params, "rank", false, 0, 0, 1023, &rank) < 0 ||
            rsd_rpc_param_int(r, params, "lookahead", false, 4, 1, MAX_LOOKAHEAD, &lookahead) < 0 ||
            rsd_rpc_param_int(r, params, "per_scene", false, 0, 1, 1000000, &per_scene) < 0 ||
            rsd_rpc_param_int(r, params, "start", false, 0, 0, INT64_MAX, &start) < 0 ||
            rsd_rpc_param_str(r, params, "files", 8, &files) < 0 ||
            rsd_rpc_param_str(r, params, "transport", 8, &transport) < 0)
                return r->error_code;
        bool shm = transport && strcmp(transport, "shm") == 0;
        if (transport && !shm && strcmp(transport, "socket"))
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"transport\" must be socket or shm");
        if (shm && files)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "\"files\" go over the socket: leave out "
                                       "\"transport\"");
        if (shm && !rsd_client_output_idle(c))
                return rsd_reply_error(r, RSD_RPC_INVALID_STATE, "the shared memory is handed over on an idle "
                                       "connection: wait for the answers and events already on their way, then "
                                       "open the stream");
        if (files && strcmp(files, "png") && strcmp(files, "npy"))
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"files\" must be png or npy");
        if ((files || start) && !per_scene)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "\"files\" and \"start\" need \"per_scene\" "
                                       "(a finite stream)");
        if (per_scene && world > 1)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "a finite stream (\"per_scene\") is not split "
                                       "by rank: give \"start\" ranges instead");
        if (!gen)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "missing parameter \"generator\" (a model name, "
                                       "NAME@VERSION, or \"naive\")");
        if (rank >= world)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"rank\" must be below \"world\"");
        if ((width == 0) != (height == 0))
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "give \"width\" and \"height\" together");
        if (gt && strcmp(gt, "proxy") && strcmp(gt, "truth"))
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"gt\" must be proxy or truth");
        if (rsd_augment_streams(a) >= MAX_STREAMS)
                return rsd_reply_error(r, RSD_RPC_INVALID_STATE, "%d augmentation streams are open already (the "
                                       "limit): close one", MAX_STREAMS);
        aug_stream *s = calloc(1, sizeof(*s));
        if (!s)
                return rsd_reply_error(r, RSD_RPC_INTERNAL_ERROR, "out of memory");
        s->a = a;
        s->client = c;
        s->shm_fd = -1;
        s->batch = (int)batch;
        s->seed = (uint64_t)seed;
        s->rank = (int)rank;
        s->world = (int)world;
        s->lookahead = (int)lookahead;
        s->gt = gt && strcmp(gt, "truth") == 0 ? RSD_NOISE_GT_TRUTH : RSD_NOISE_GT_PROXY;
        s->per_scene = per_scene;
        s->start = start;
        s->out = !files ? OUT_ARRAYS : strcmp(files, "png") == 0 ? OUT_PNG : OUT_NPY;
        uv_mutex_init(&s->lock);
        uv_cond_init(&s->cond);
        cJSON *gj = cJSON_CreateObject();
        int k = 0;
        if (strcmp(gen, "naive") == 0) {
                s->kind = GEN_NAIVE;
                cJSON_AddStringToObject(gj, "name", "naive");
                cJSON_AddNullToObject(gj, "version");
                cJSON_AddStringToObject(gj, "kind", "naive");
                cJSON_AddStringToObject(gj, "effects", NAIVE_EFFECTS);
        } else {
                char name[RSD_MODEL_NAME_MAX + 16];
                snprintf(name, sizeof(name), "%s", gen);
                char *at = strchr(name, '@');
                int version = 0;
                if (at) {
                        *at = 0;
                        char *end;
                        long vl = strtol(at + 1, &end, 10);
                        if (*end || vl < 1 || vl > 1000000) {
                                k = rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "generator \"%s\": the version after "
                                                    "'@' must be a positive integer", gen);
                                goto fail;
                        }
                        version = (int)vl;
                }
                rsd_model_version v;
                if (!rsd_model_name_valid(name) || (k = rsd_model_version_load(d->store, name, version, &v)) == -ENOENT) {
                        k = rsd_reply_error(r, RSD_RPC_NOT_FOUND, "no generator \"%s\" (a model of rsdctl model list, "
                                            "or \"naive\")", gen);
                        goto fail;
                }
                if (k < 0) {
                        k = rsd_rpc_storage_error(d, r, k, "cannot read the model");
                        goto fail;
                }
                s->kind = strcmp(v.kind, "vae") == 0 ? GEN_VAE : GEN_PHYSICAL;
                snprintf(s->model, sizeof(s->model), "%s", v.name);
                s->version = v.version;
                cJSON_AddStringToObject(gj, "name", v.name);
                cJSON_AddNumberToObject(gj, "version", v.version);
                cJSON_AddStringToObject(gj, "kind", s->kind == GEN_VAE ? "vae" : "physical");
                rsd_model_version_done(&v);
        }
        const cJSON *image = cJSON_GetObjectItemCaseSensitive(params, "image");
        if (image || r->n_in_atts) {
                if ((k = images_param(s, image, params, label, per_scene, r)) < 0)
                        goto fail;
                goto sized;
        }
        /* the scenes */
        cJSON *ids = cJSON_CreateObject();
        if (rsd_rpc_copy_scene_ids(r, params, "scenes", ids) < 0) {
                cJSON_Delete(ids);
                k = r->error_code;
                goto fail;
        }
        const cJSON *arr = cJSON_GetObjectItemCaseSensitive(ids, "scenes"), *e;
        if (arr && label) {
                cJSON_Delete(ids);
                k = rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "give \"scenes\" or \"label\", not both");
                goto fail;
        }
        if (arr) {
                s->ids = calloc((size_t)cJSON_GetArraySize(arr), sizeof(*s->ids));
                cJSON_ArrayForEach(e, arr)
                        if (s->ids)
                                s->ids[s->n_ids++] = (int64_t)e->valuedouble;
        } else if ((k = rsd_noise_scene_ids(d->store, label, &s->ids, &s->n_ids)) < 0) {
                cJSON_Delete(ids);
                k = rsd_rpc_storage_error(d, r, k, "cannot list the scenes");
                goto fail;
        }
        cJSON_Delete(ids);
        if (!s->ids || s->n_ids == 0) {
                k = rsd_reply_error(r, label ? RSD_RPC_NOT_FOUND : RSD_RPC_INVALID_STATE,
                                    label ? "no processed scene has the label \"%s\"" : "no processed scene%s (rsdctl "
                                    "scene process)", label ? label : "");
                goto fail;
        }
        for (int i = 0; i < s->n_ids; i++) {
                int w = 0, h = 0;
                k = scene_size(d->store, s->ids[i], &w, &h);
                if (k == -ENOENT || k == -ENODATA) {
                        k = rsd_reply_error(r, k == -ENOENT ? RSD_RPC_NOT_FOUND : RSD_RPC_INVALID_STATE,
                                            k == -ENOENT ? "no scene %" PRId64 : "scene %" PRId64 " is not processed "
                                            "(rsdctl scene process)", s->ids[i]);
                        goto fail;
                }
                if (k < 0) {
                        k = rsd_rpc_storage_error(d, r, k, "cannot read the scenes");
                        goto fail;
                }
                if (width == 0 && i > 0 && (w != s->width || h != s->height)) {
                        k = rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "the scenes differ in size (%dx%d and %dx%d): "
                                            "give \"width\" and \"height\"", s->width, s->height, w, h);
                        goto fail;
                }
                if (width == 0) {
                        s->width = w;
                        s->height = h;
                }
        }
sized:
        if (width) {
                s->width = (int)width;
                s->height = (int)height;
        }
        if (per_scene) {
                s->total = per_scene * s->n_ids;
                if (start >= s->total) {
                        k = rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"start\" is %" PRId64 " but the "
                                            "stream has %" PRId64 " samples (%d scenes x %" PRId64 ")", start, s->total,
                                            s->n_ids, per_scene);
                        goto fail;
                }
        }
        /* one answer is one write: keep it within what a client's queue holds */
        double bytes = 13.0 * s->batch * s->width * s->height;
        if (bytes > (double)MAX_BATCH_BYTES) {
                k = rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "a batch of %d at %dx%d is %.0f MiB, above the %d MiB "
                                    "a batch may have: ask for a smaller batch or size", s->batch, s->width, s->height,
                                    bytes / 1048576.0, MAX_BATCH_BYTES >> 20);
                goto fail;
        }
        if (shm) {
                /* Sealed against resizing: the client maps it too, and a file shrunk under the
                 * producer would kill the daemon with SIGBUS. The daemon only writes to it. */
                s->n_slots = s->lookahead + 3;
                s->slot_bytes = ((size_t)bytes + 4095) & ~(size_t)4095;
                size_t total = s->slot_bytes * (size_t)s->n_slots;
                s->shm_fd = memfd_create("rsd-augment", MFD_CLOEXEC | MFD_ALLOW_SEALING);
                if (s->shm_fd < 0 || ftruncate(s->shm_fd, (off_t)total) < 0 ||
                    fcntl(s->shm_fd, F_ADD_SEALS, F_SEAL_SHRINK | F_SEAL_GROW | F_SEAL_SEAL) < 0 ||
                    (s->shm = mmap(NULL, total, PROT_READ | PROT_WRITE, MAP_SHARED, s->shm_fd, 0)) == MAP_FAILED) {
                        s->shm = NULL;
                        k = rsd_reply_error(r, RSD_RPC_INTERNAL_ERROR, "cannot make %.0f MiB of shared memory: %s",
                                            total / 1048576.0, strerror(errno));
                        goto fail;
                }
        }
        if (!(s->db_path = strdup(rsd_store_path(d->store)))) {
                k = rsd_reply_error(r, RSD_RPC_INTERNAL_ERROR, "out of memory");
                goto fail;
        }
        s->id = a->next_id++;
        if ((k = uv_thread_create(&s->thread, producer, s)) < 0) {
                k = rsd_reply_error(r, RSD_RPC_INTERNAL_ERROR, "cannot start the stream's thread: %s", uv_strerror(k));
                goto fail;
        }
        s->started = true;
        s->next = a->streams;
        a->streams = s;
        log_info("augment stream %" PRId64 ": %s, %d scenes, batches of %d at %dx%d", s->id,
                 s->kind == GEN_NAIVE ? "naive" : s->model, s->n_ids, s->batch, s->width, s->height);

        r->result = cJSON_CreateObject();
        cJSON_AddNumberToObject(r->result, "stream", (double)s->id);
        cJSON_AddItemToObject(r->result, "generator", gj);
        if (s->images) {
                cJSON_AddNumberToObject(r->result, "images", s->n_ids);
        } else {
                cJSON *sa = cJSON_AddArrayToObject(r->result, "scenes");
                for (int i = 0; i < s->n_ids; i++)
                        cJSON_AddItemToArray(sa, cJSON_CreateNumber((double)s->ids[i]));
        }
        cJSON_AddNumberToObject(r->result, "batch", s->batch);
        cJSON_AddNumberToObject(r->result, "width", s->width);
        cJSON_AddNumberToObject(r->result, "height", s->height);
        if (per_scene) {
                cJSON_AddNumberToObject(r->result, "per_scene", (double)per_scene);
                cJSON_AddNumberToObject(r->result, "start", (double)start);
                cJSON_AddNumberToObject(r->result, "total", (double)s->total);
                cJSON_AddNumberToObject(r->result, "seed", (double)seed);
        }
        if (files) {
                cJSON_AddStringToObject(r->result, "files", files);
                return 0;
        }
        cJSON *arrays = cJSON_AddArrayToObject(r->result, "arrays");
        cJSON *shm_o = NULL;
        if (shm) {
                shm_o = cJSON_AddObjectToObject(r->result, "shm");
                cJSON_AddNumberToObject(shm_o, "slots", s->n_slots);
                cJSON_AddNumberToObject(shm_o, "slot_bytes", (double)s->slot_bytes);
                cJSON_AddNumberToObject(shm_o, "bytes", (double)(s->slot_bytes * (size_t)s->n_slots));
                rsd_reply_pass_fd(r, s->shm_fd);
        }
        size_t np = (size_t)s->batch * (size_t)s->width * (size_t)s->height;
        const size_t offsets[4] = {0, np * 4, np * 8, np * 11};
        const char *names[4] = {"depth", "clean", "color", "valid"}, *dtypes[4] = {"<f4", "<f4", "|u1", "|u1"};
        for (int i = 0; i < 4; i++) {
                cJSON *o = cJSON_CreateObject();
                cJSON_AddStringToObject(o, "name", names[i]);
                cJSON_AddStringToObject(o, "dtype", dtypes[i]);
                cJSON *sh = cJSON_AddArrayToObject(o, "shape");
                cJSON_AddItemToArray(sh, cJSON_CreateNumber(s->batch));
                cJSON_AddItemToArray(sh, cJSON_CreateNumber(s->height));
                cJSON_AddItemToArray(sh, cJSON_CreateNumber(s->width));
                if (i == 2)
                        cJSON_AddItemToArray(sh, cJSON_CreateNumber(3));
                if (shm)
                        cJSON_AddNumberToObject(o, "offset", (double)offsets[i]);
                cJSON_AddItemToArray(arrays, o);
        }
        return 0;
fail:
        cJSON_Delete(gj);
        free(s->img_depth);
        free(s->img_color);
        if (s->shm)
                munmap(s->shm, s->slot_bytes * (size_t)s->n_slots);
        if (s->shm_fd >= 0)
                close(s->shm_fd);
        free(s->ids);
        free(s->db_path);
        uv_mutex_destroy(&s->lock);
        uv_cond_destroy(&s->cond);
        free(s);
        return k;
}

/* The stream a request names, on this connection; NULL after an error reply. */
static aug_stream *stream_param(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        int64_t id;
        if (rsd_rpc_param_int(r, params, "stream", true, 0, 1, INT64_MAX, &id) < 0)
                return NULL;
        aug_stream *s = d->augment ? find(d->augment, c, id) : NULL;
        if (!s)
                rsd_reply_error(r, RSD_RPC_NOT_FOUND, "no augmentation stream %" PRId64 " on this connection", id);
        return s;
}

/* The client's credits: shared-memory slots it is done with (all checked before any is
 * freed). A NULL list releases nothing. */
static int slots_release(aug_stream *s, const cJSON *rel, rsd_reply *r) {
        if (!rel)
                return 0;
        const cJSON *e;
        bool ok = cJSON_IsArray(rel) && s->shm, seen[MAX_SLOTS] = {false};
        uv_mutex_lock(&s->lock);
        cJSON_ArrayForEach(e, rel) {
                ok = ok && cJSON_IsNumber(e) && e->valuedouble >= 0 && e->valuedouble < s->n_slots &&
                     e->valuedouble == (int)e->valuedouble && s->slot_state[(int)e->valuedouble] == SLOT_HELD &&
                     !seen[(int)e->valuedouble];
                if (ok)
                        seen[(int)e->valuedouble] = true;
        }
        if (ok) {
                cJSON_ArrayForEach(e, rel)
                        s->slot_state[(int)e->valuedouble] = SLOT_FREE;
                uv_cond_signal(&s->cond);
        }
        uv_mutex_unlock(&s->lock);
        if (!ok)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "parameter \"release\" must list slots of stream "
                                       "%" PRId64 " this connection holds (%s)", s->id,
                                       s->shm ? "delivered and not released yet" : "it has no shared memory");
        return 0;
}

int rsd_rpc_augment_release(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        aug_stream *s = stream_param(d, c, params, r);
        if (!s)
                return r->error_code;
        const cJSON *rel = cJSON_GetObjectItemCaseSensitive(params, "release");
        if (!rel)
                return rsd_reply_error(r, RSD_RPC_INVALID_PARAMS, "missing parameter \"release\" (slot numbers)");
        if (slots_release(s, rel, r) < 0)
                return r->error_code;
        r->result = cJSON_CreateObject();
        cJSON_AddNumberToObject(r->result, "stream", (double)s->id);
        cJSON_AddNumberToObject(r->result, "released", cJSON_GetArraySize(rel));
        return 0;
}

int rsd_rpc_augment_next(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        aug_stream *s = stream_param(d, c, params, r);
        if (!s)
                return r->error_code;
        int64_t id = s->id;
        if (s->waiting)
                return rsd_reply_error(r, RSD_RPC_INVALID_STATE, "an augment.next of stream %" PRId64 " is pending",
                                       id);
        if (slots_release(s, cJSON_GetObjectItemCaseSensitive(params, "release"), r) < 0)
                return r->error_code;
        if (s->ended) {
                r->result = cJSON_CreateObject();
                cJSON_AddNumberToObject(r->result, "stream", (double)id);
                cJSON_AddNumberToObject(r->result, "index", (double)(s->total - s->start + s->batch - 1) / s->batch);
                cJSON_AddTrueToObject(r->result, "end");
                cJSON_AddArrayToObject(r->result, "samples");
                return 0;
        }
        aug_batch *b = take(s);
        if (b) {
                batch_reply(s, b, r);
                return 0;
        }
        uv_mutex_lock(&s->lock);
        int err = s->err;
        char msg[256];
        snprintf(msg, sizeof(msg), "%s", s->errmsg);
        uv_mutex_unlock(&s->lock);
        if (err) {
                stream_close(d->augment, s, msg);
                return rsd_reply_error(r, RSD_RPC_INTERNAL_ERROR, "stream %" PRId64 ": %s", id, msg);
        }
        if (!(s->waiting = rsd_reply_defer(r)))
                return rsd_reply_error(r, RSD_RPC_INTERNAL_ERROR, "cannot wait for the batch");
        return 0;
}

int rsd_rpc_augment_close(rsd_daemon *d, rsd_client *c, const cJSON *params, rsd_reply *r) {
        aug_stream *s = stream_param(d, c, params, r);
        if (!s)
                return r->error_code;
        r->result = cJSON_CreateObject();
        cJSON_AddNumberToObject(r->result, "stream", (double)s->id);
        cJSON_AddNumberToObject(r->result, "batches", (double)s->delivered);
        stream_close(d->augment, s, "closed by augment.close");
        return 0;
}
