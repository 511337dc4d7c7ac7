/* Import of existing recordings as scenes: the export layout, the thesis code's layout and
 * RealSense .bag files. Everything is read and checked first, then stored in one
 * transaction, so a failed import leaves nothing behind. */
#include <dirent.h>
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <unistd.h>

#include "common/log.h"
#include "common/util.h"
#include "daemon/image/image.h"
#include "daemon/import/npy.h"
#include "daemon/import/realsense_bag.h"
#include "daemon/scene/process.h"

#define MAX_IMPORT_FRAMES 10000
#define MAX_FILE_BYTES (256u << 20)
#define IMPORT_CHUNK 16   /* frames per transaction */

typedef struct import_frame {
        uint16_t *depth;
        uint8_t *color;       /* may be NULL */
        void *ir_png;         /* the left IR as stored (Y8 PNG, checked), or NULL */
        size_t ir_len;
        double timestamp_ms;
} import_frame;

typedef struct import_scene {
        char format[16];
        rsd_camera_info cam;
        rsd_intrinsics intr;
        int fps;
        int n;
        import_frame *frames;
        char note[160];       /* what the user should know (e.g. colour not registered) */
} import_scene;

/* dir + "/" + name into buf; false when it does not fit. */
static bool join(char *buf, size_t n, const char *dir, const char *name) {
        int k = snprintf(buf, n, "%s/%s", dir, name);
        return k >= 0 && (size_t)k < n;
}

static void import_scene_free(import_scene *s) {
        for (int i = 0; i < s->n; i++) {
                free(s->frames[i].depth);
                free(s->frames[i].color);
                free(s->frames[i].ir_png);
        }
        free(s->frames);
        s->frames = NULL;
        s->n = 0;
}

static int add_frame(import_scene *s, rsd_job_ctx *c, const char *path) {
        if (s->n >= MAX_IMPORT_FRAMES)
                return rsd_job_fail(c, -EFBIG, "%s: more than %d frames", path, MAX_IMPORT_FRAMES);
        /* decoded depth + colour, and about as much again encoded before storing */
        uint64_t per = (uint64_t)RSD_MAX(s->intr.width, 1) * (uint64_t)RSD_MAX(s->intr.height, 1) * 8;
        if ((uint64_t)(s->n + 1) * per > rsd_memory_budget())
                return rsd_job_fail(c, -EFBIG, "%s: %d frames of %dx%d are more than this machine's memory "
                                    "budget allows in one import", path, s->n + 1, s->intr.width, s->intr.height);
        import_frame *f = realloc(s->frames, (size_t)(s->n + 1) * sizeof(*f));
        if (!f)
                return rsd_job_fail(c, -ENOMEM, "out of memory");
        s->frames = f;
        memset(&f[s->n++], 0, sizeof(*f));
        return 0;
}

static int read_file(rsd_job_ctx *c, const char *path, void **ret, size_t *ret_len) {
        int fd = open(path, O_RDONLY | O_CLOEXEC);
        if (fd < 0)
                return rsd_job_fail(c, -errno, "%s: cannot open: %s", path, strerror(errno));
        struct stat st;
        if (fstat(fd, &st) < 0 || !S_ISREG(st.st_mode)) {
                close(fd);
                return rsd_job_fail(c, -EINVAL, "%s: not a regular file", path);
        }
        if ((uint64_t)st.st_size > MAX_FILE_BYTES) {
                close(fd);
                return rsd_job_fail(c, -EFBIG, "%s: %lld bytes, more than the %u MiB limit", path,
                                    (long long)st.st_size, MAX_FILE_BYTES >> 20);
        }
        size_t n = (size_t)st.st_size;
        char *buf = malloc(n ? n : 1);
        size_t got = 0;
        while (buf && got < n) {
                ssize_t k = read(fd, buf + got, n - got);
                if (k <= 0)
                        break;
                got += (size_t)k;
        }
        close(fd);
        if (!buf)
                return rsd_job_fail(c, -ENOMEM, "out of memory");
        if (got != n) {
                free(buf);
                return rsd_job_fail(c, -EIO, "%s: read error", path);
        }
        *ret = buf;
        *ret_len = n;
        return 0;
}

/* The PNG header tells what the file holds before decoding converts it. */
static int png_header(const uint8_t *b, size_t n, int *w, int *h, int *bits, int *ctype) {
        static const uint8_t sig[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1a, '\n'};
        if (n < 33 || memcmp(b, sig, 8) != 0 || memcmp(b + 12, "IHDR", 4) != 0)
                return -EBADMSG;
        *w = (int)((uint32_t)b[16] << 24 | (uint32_t)b[17] << 16 | (uint32_t)b[18] << 8 | b[19]);
        *h = (int)((uint32_t)b[20] << 24 | (uint32_t)b[21] << 16 | (uint32_t)b[22] << 8 | b[23]);
        *bits = b[24];
        *ctype = b[25];
        return 0;
}

static int load_depth_png(rsd_job_ctx *c, const char *path, int width, int height, uint16_t **ret) {
        void *buf;
        size_t len;
        int k = read_file(c, path, &buf, &len);
        if (k < 0)
                return k;
        int w, h, bits, ctype, ch;
        if (png_header(buf, len, &w, &h, &bits, &ctype) < 0) {
                free(buf);
                return rsd_job_fail(c, -EBADMSG, "%s: not a PNG file", path);
        }
        if (ctype != 0 || bits != 16) {
                free(buf);
                return rsd_job_fail(c, -EMEDIUMTYPE, "%s: depth must be a 16-bit greyscale PNG, this one is "
                                    "%d-bit %s", path, bits, ctype == 0 ? "greyscale" : "colour");
        }
        if (w != width || h != height || w <= 0 || h <= 0) {
                free(buf);
                return rsd_job_fail(c, -EBADMSG, "%s: %dx%d, but camera.json says %dx%d", path, w, h, width, height);
        }
        void *px;
        k = rsd_png_decode(buf, len, &w, &h, &ch, &bits, &px);
        free(buf);
        if (k < 0)
                return rsd_job_fail(c, k, "%s: cannot decode the PNG (truncated or corrupt)", path);
        *ret = px;
        return 0;
}

static int load_color(rsd_job_ctx *c, const char *path, int width, int height, uint8_t **ret) {
        void *buf;
        size_t len;
        int k = read_file(c, path, &buf, &len);
        if (k < 0)
                return k;
        int w, h, ch, bits;
        void *px;
        k = rsd_image_decode(buf, len, &w, &h, &ch, &bits, &px);
        free(buf);
        if (k < 0)
                return rsd_job_fail(c, k, "%s: cannot decode the image (truncated, corrupt or not PNG/JPEG)", path);
        if (ch != 3 || w != width || h != height) {
                free(px);
                return rsd_job_fail(c, -EBADMSG, "%s: %dx%d with %d channel(s), but the depth is %dx%d", path, w,
                                    h, ch, width, height);
        }
        *ret = px;
        return 0;
}

/* An IR frame of rsd's export: kept as the PNG it is, once it decodes as Y8 of the depth's size. */
static int load_ir(rsd_job_ctx *c, const char *path, int width, int height, void **ret, size_t *ret_len) {
        void *buf;
        size_t len;
        int k = read_file(c, path, &buf, &len);
        if (k < 0)
                return k;
        int w, h;
        uint8_t *px = NULL;
        k = rsd_png_decode_gray8(buf, len, &w, &h, &px);
        free(px);
        if (k < 0 || w != width || h != height) {
                free(buf);
                return k < 0 ? rsd_job_fail(c, k, "%s: cannot decode it as an 8-bit greyscale PNG", path)
                             : rsd_job_fail(c, -EBADMSG, "%s: %dx%d, but the depth is %dx%d", path, w, h, width, height);
        }
        *ret = buf;
        *ret_len = len;
        return 0;
}

static int cmp_str(const void *a, const void *b) {
        return strcmp(*(char *const *)a, *(char *const *)b);
}

/* Names in dir matching prefix + digits + suffix, sorted. */
static int list_numbered(rsd_job_ctx *c, const char *dir, const char *prefix, const char *suffix, char ***ret,
                         int *ret_n) {
        DIR *d = opendir(dir);
        if (!d)
                return -errno;
        char **names = NULL;
        int n = 0, r = 0;
        struct dirent *e;
        size_t lp = strlen(prefix), ls = strlen(suffix);
        while ((e = readdir(d))) {
                size_t l = strlen(e->d_name);
                if (l <= lp + ls || strncmp(e->d_name, prefix, lp) != 0 || strcmp(e->d_name + l - ls, suffix) != 0)
                        continue;
                bool digits = true;
                for (size_t i = lp; i < l - ls; i++)
                        digits &= e->d_name[i] >= '0' && e->d_name[i] <= '9';
                if (!digits)
                        continue;
                if (n >= MAX_IMPORT_FRAMES) {
                        r = rsd_job_fail(c, -EFBIG, "%s: more than %d frames", dir, MAX_IMPORT_FRAMES);
                        break;
                }
                char **nn = realloc(names, (size_t)(n + 1) * sizeof(*nn));
                if (!nn || !(nn[n] = strdup(e->d_name))) {
                        names = nn ? nn : names;
                        r = -ENOMEM;
                        break;
                }
                names = nn;
                n++;
        }
        closedir(d);
        if (r < 0) {
                for (int i = 0; i < n; i++)
                        free(names[i]);
                free(names);
                return r;
        }
        qsort(names, (size_t)n, sizeof(*names), cmp_str);
        *ret = names;
        *ret_n = n;
        return 0;
}

static void free_names(char **names, int n) {
        for (int i = 0; i < n; i++)
                free(names[i]);
        free(names);
}

static const char *json_str(const cJSON *o, const char *k, const char *def) {
        const cJSON *v = cJSON_GetObjectItemCaseSensitive(o, k);
        return cJSON_IsString(v) ? v->valuestring : def;
}

static int json_num(rsd_job_ctx *c, const cJSON *o, const char *path, const char *k, double min, double max,
                    double *out) {
        const cJSON *v = cJSON_GetObjectItemCaseSensitive(o, k);
        if (!cJSON_IsNumber(v) || !(v->valuedouble >= min && v->valuedouble <= max))
                return rsd_job_fail(c, -EBADMSG, "%s: \"%s\" must be a number from %g to %g", path, k, min, max);
        *out = v->valuedouble;
        return 0;
}

static int import_export_layout(rsd_job_ctx *c, const char *dir, import_scene *s) {
        char path[4096];
        if (!join(path, sizeof(path), dir, "camera.json")) return rsd_job_fail(c, -ENAMETOOLONG, "%s: path too long", dir);
        void *buf;
        size_t len;
        int k = read_file(c, path, &buf, &len);
        if (k < 0)
                return k;
        cJSON *cj = cJSON_ParseWithLength(buf, len);
        free(buf);
        if (!cJSON_IsObject(cj)) {
                cJSON_Delete(cj);
                return rsd_job_fail(c, -EBADMSG, "%s: not a JSON object", path);
        }
        double w, h, fx, fy, cx, cy, scale, baseline, fps = 30;
        if ((k = json_num(c, cj, path, "width", 1, 8192, &w)) < 0 || (k = json_num(c, cj, path, "height", 1, 8192, &h)) < 0 ||
            (k = json_num(c, cj, path, "fx", 1, 1e5, &fx)) < 0 || (k = json_num(c, cj, path, "fy", 1, 1e5, &fy)) < 0 ||
            (k = json_num(c, cj, path, "cx", -1e5, 1e5, &cx)) < 0 || (k = json_num(c, cj, path, "cy", -1e5, 1e5, &cy)) < 0 ||
            (k = json_num(c, cj, path, "depth_scale", 1e-6, 1, &scale)) < 0 ||
            (k = json_num(c, cj, path, "baseline_m", 1e-3, 1, &baseline)) < 0) {
                cJSON_Delete(cj);
                return k;
        }
        if (cJSON_GetObjectItem(cj, "fps") && json_num(c, cj, path, "fps", 1, 1000, &fps) < 0) {
                cJSON_Delete(cj);
                return -EBADMSG;
        }
        snprintf(s->cam.model, sizeof(s->cam.model), "%s", json_str(cj, "model", "D435"));
        snprintf(s->cam.serial, sizeof(s->cam.serial), "%s", json_str(cj, "serial", "import"));
        cJSON_Delete(cj);
        s->cam.baseline_m = baseline;
        s->cam.depth_scale = scale;
        s->intr = (rsd_intrinsics){(int)w, (int)h, fx, fy, cx, cy};
        s->fps = (int)fps;

        char ddir[4096], cdir[4096], idir[4096];
        if (!join(ddir, sizeof(ddir), dir, "depth")) return rsd_job_fail(c, -ENAMETOOLONG, "%s: path too long", dir);
        if (!join(cdir, sizeof(cdir), dir, "color")) return rsd_job_fail(c, -ENAMETOOLONG, "%s: path too long", dir);
        if (!join(idir, sizeof(idir), dir, "ir")) return rsd_job_fail(c, -ENAMETOOLONG, "%s: path too long", dir);
        char **dn = NULL, **cn = NULL, **in = NULL;
        int nd = 0, nc = 0, ni = 0;
        k = list_numbered(c, ddir, "", ".png", &dn, &nd);
        if (k < 0)
                return rsd_job_fail(c, k, "%s: cannot list it: %s", ddir, strerror(-k));
        if (nd == 0) {
                free_names(dn, nd);
                return rsd_job_fail(c, -ENOENT, "%s: no NNNNNN.png depth frames", ddir);
        }
        k = list_numbered(c, cdir, "", ".png", &cn, &nc);
        if (k == -ENOENT)
                nc = 0;   /* colour is optional: no motion rejection then */
        else if (k < 0) {
                free_names(dn, nd);
                return rsd_job_fail(c, k, "%s: cannot list it: %s", cdir, strerror(-k));
        }
        k = list_numbered(c, idir, "", ".png", &in, &ni);
        if (k == -ENOENT)
                ni = 0;   /* IR is optional (older exports, other cameras) */
        else if (k < 0) {
                free_names(dn, nd);
                free_names(cn, nc);
                return rsd_job_fail(c, k, "%s: cannot list it: %s", idir, strerror(-k));
        }
        int r = 0;
        if (nc && nc != nd) {
                r = rsd_job_fail(c, -EBADMSG, "%s has %d frames but %s has %d", ddir, nd, cdir, nc);
                goto out;
        }
        if (ni && ni != nd) {
                r = rsd_job_fail(c, -EBADMSG, "%s has %d frames but %s has %d", ddir, nd, idir, ni);
                goto out;
        }
        for (int i = 0; i < nd && r == 0; i++) {
                if (nc && strcmp(dn[i], cn[i]) != 0) {
                        r = rsd_job_fail(c, -EBADMSG, "%s/%s has no colour frame of the same name", ddir, dn[i]);
                        break;
                }
                if (ni && strcmp(dn[i], in[i]) != 0) {
                        r = rsd_job_fail(c, -EBADMSG, "%s/%s has no IR frame of the same name", ddir, dn[i]);
                        break;
                }
                if ((r = add_frame(s, c, ddir)) < 0)
                        break;
                import_frame *f = &s->frames[s->n - 1];
                f->timestamp_ms = i * 1000.0 / s->fps;
                if (!join(path, sizeof(path), ddir, dn[i])) { r = rsd_job_fail(c, -ENAMETOOLONG, "%s: path too long", ddir); break; }
                if ((r = load_depth_png(c, path, s->intr.width, s->intr.height, &f->depth)) < 0)
                        break;
                if (nc) {
                        if (!join(path, sizeof(path), cdir, cn[i])) { r = rsd_job_fail(c, -ENAMETOOLONG, "%s: path too long", cdir); break; }
                        r = load_color(c, path, s->intr.width, s->intr.height, &f->color);
                }
                if (r == 0 && ni) {
                        if (!join(path, sizeof(path), idir, in[i])) { r = rsd_job_fail(c, -ENAMETOOLONG, "%s: path too long", idir); break; }
                        r = load_ir(c, path, s->intr.width, s->intr.height, &f->ir_png, &f->ir_len);
                }
                rsd_job_progress(c, 0.8 * (i + 1) / nd, "reading", 0);
                if (r == 0 && rsd_job_cancelled(c))
                        r = rsd_job_fail(c, -ECANCELED, "cancelled");
        }
out:
        free_names(dn, nd);
        free_names(cn, nc);
        free_names(in, ni);
        return r;
}

/* Intrinsics of a D435 at a resolution when nothing better is known: the measured focal
 * lengths of ../shared/design/effects.md §1.1 (424.2 px at 848x480, 384.2 px at 640x480),
 * scaled with the width, principal point at the centre. */
static rsd_intrinsics d435_default_intrinsics(int w, int h) {
        bool four_three = w * 3 == h * 4;
        double fx = four_three ? 384.2 * w / 640.0 : 424.2 * w / 848.0;
        return (rsd_intrinsics){w, h, fx, fx, (w - 1) / 2.0, (h - 1) / 2.0};
}

static int import_thesis_layout(rsd_job_ctx *c, const char *dir, import_scene *s) {
        char ddir[4096], idir[4096], path[4096];
        if (!join(ddir, sizeof(ddir), dir, "depths")) return rsd_job_fail(c, -ENAMETOOLONG, "%s: path too long", dir);
        if (!join(idir, sizeof(idir), dir, "images")) return rsd_job_fail(c, -ENAMETOOLONG, "%s: path too long", dir);
        char **dn = NULL;
        int nd = 0;
        const char *prefix = "raw_";
        int k = list_numbered(c, ddir, prefix, ".npy", &dn, &nd);
        if (k == 0 && nd == 0) {
                free_names(dn, nd);
                prefix = "depth_";
                k = list_numbered(c, ddir, prefix, ".npy", &dn, &nd);
        }
        if (k < 0)
                return rsd_job_fail(c, k, "%s: cannot list it: %s", ddir, strerror(-k));
        if (nd == 0) {
                free_names(dn, nd);
                return rsd_job_fail(c, -ENOENT, "%s: no raw_NNNN.npy or depth_NNNN.npy frames", ddir);
        }
        int r = 0;
        snprintf(s->cam.model, sizeof(s->cam.model), "D435");   /* the thesis recorded with a D435 */
        snprintf(s->cam.serial, sizeof(s->cam.serial), "thesis-import");
        s->cam.baseline_m = 0.05;
        s->cam.depth_scale = 0.001;   /* uint16 millimetres */
        s->cam.calibration_default = true;
        s->fps = 30;
        for (int i = 0; i < nd && r == 0; i++) {
                if (!join(path, sizeof(path), ddir, dn[i])) { r = rsd_job_fail(c, -ENAMETOOLONG, "%s: path too long", ddir); break; }
                rsd_npy_array a;
                char err[RSD_NPY_ERR_MAX];
                k = rsd_npy_read(path, &a, err, sizeof(err));
                if (k < 0) {
                        r = rsd_job_fail(c, k, "%s", err);
                        break;
                }
                if (a.ndim != 2 || a.dtype != RSD_NPY_U2) {
                        r = rsd_job_fail(c, -EMEDIUMTYPE, "%s: depth must be a 2-D uint16 array (millimetres), this "
                                         "one is %u-D %s", path, a.ndim, rsd_npy_dtype_name(a.dtype));
                        rsd_npy_array_free(&a);
                        break;
                }
                int w = (int)a.shape[1], h = (int)a.shape[0];
                if (i == 0)
                        s->intr = d435_default_intrinsics(w, h);
                else if (w != s->intr.width || h != s->intr.height) {
                        r = rsd_job_fail(c, -EBADMSG, "%s: %dx%d, but the first frame is %dx%d", path, w, h,
                                         s->intr.width, s->intr.height);
                        rsd_npy_array_free(&a);
                        break;
                }
                if ((r = add_frame(s, c, ddir)) < 0) {
                        rsd_npy_array_free(&a);
                        break;
                }
                import_frame *f = &s->frames[s->n - 1];
                f->depth = a.data;   /* taken */
                a.data = NULL;
                rsd_npy_array_free(&a);
                f->timestamp_ms = i * 1000.0 / s->fps;
                /* the frame number of depths/raw_0007.npy is 0007: images/color_0007.jpg */
                const char *num = dn[i] + strlen(prefix);
                char cname[64];
                snprintf(cname, sizeof(cname), "color_%.*s.jpg", (int)RSD_MIN(strlen(num) - 4, 40), num);
                if (!join(path, sizeof(path), idir, cname)) {
                        r = rsd_job_fail(c, -ENAMETOOLONG, "%s: path too long", idir);
                        break;
                }
                if (access(path, F_OK) == 0)
                        r = load_color(c, path, w, h, &f->color);
                else if (i > 0 && s->frames[0].color)
                        r = rsd_job_fail(c, -ENOENT, "%s: missing (the other frames have colour)", path);
                rsd_job_progress(c, 0.8 * (i + 1) / nd, "reading", 0);
                if (r == 0 && rsd_job_cancelled(c))
                        r = rsd_job_fail(c, -ECANCELED, "cancelled");
        }
        /* colour on some frames only cannot be used for motion rejection */
        for (int i = 1; r == 0 && i < s->n; i++)
                if (!s->frames[i].color != !s->frames[0].color)
                        r = rsd_job_fail(c, -ENOENT, "%s: some frames have a colour image and some do not", idir);
        free_names(dn, nd);
        return r;
}

/* Nearest-neighbour resampling of a colour frame onto the depth grid through the two
 * intrinsics, ignoring the offset between the sensors (a few centimetres: at 1 m about
 * f·B/z ≈ 8 px on a D435, so edges of near objects are off by that much). */
static uint8_t *register_color(const rsd_rs_stream *cs, const uint8_t *rgb, const rsd_intrinsics *d) {
        const rsd_rs_intrinsics *ci = &cs->intrinsics;
        uint8_t *out = malloc((size_t)d->width * d->height * 3);
        if (!out)
                return NULL;
        double cfx = ci->valid ? ci->fx : d->fx * cs->width / d->width, cfy = ci->valid ? ci->fy : d->fy * cs->height / d->height;
        double ccx = ci->valid ? ci->cx : (cs->width - 1) / 2.0, ccy = ci->valid ? ci->cy : (cs->height - 1) / 2.0;
        for (int v = 0; v < d->height; v++)
                for (int u = 0; u < d->width; u++) {
                        int uc = (int)lround(ccx + cfx * (u - d->cx) / d->fx);
                        int vc = (int)lround(ccy + cfy * (v - d->cy) / d->fy);
                        uint8_t *o = out + 3 * ((size_t)v * d->width + u);
                        if (uc < 0 || vc < 0 || uc >= (int)cs->width || vc >= (int)cs->height) {
                                o[0] = o[1] = o[2] = 0;
                                continue;
                        }
                        memcpy(o, rgb + 3 * ((size_t)vc * cs->width + uc), 3);
                }
        return out;
}

static int import_bag(rsd_job_ctx *c, const char *path, import_scene *s) {
        rsd_rs_recording *rec = NULL;
        char err[512];
        rsd_job_progress(c, 0.05, "reading the bag", 0);
        int k = rsd_realsense_bag_read(path, NULL, &rec, err, sizeof(err));
        if (k < 0)
                return rsd_job_fail(c, k, "%s", err);
        const rsd_rs_stream *ds = &rec->depth;
        const char *name = rec->name;
        const char *model = strstr(name, "D4") ? strstr(name, "D4") : "D435";
        snprintf(s->cam.model, sizeof(s->cam.model), "%.*s", (int)strcspn(model, " "), model);
        snprintf(s->cam.serial, sizeof(s->cam.serial), "%s", rec->serial[0] ? rec->serial : "bag-import");
        snprintf(s->cam.firmware, sizeof(s->cam.firmware), "%s", rec->firmware);
        s->cam.depth_scale = rec->depth_scale;
        s->cam.baseline_m = rec->stereo_baseline_m > 0 ? rec->stereo_baseline_m
                            : strncmp(s->cam.model, "D415", 4) == 0 ? 0.055 : 0.05;
        s->cam.calibration_default = !ds->intrinsics.valid;
        if (ds->intrinsics.valid)
                s->intr = (rsd_intrinsics){(int)ds->width, (int)ds->height, ds->intrinsics.fx, ds->intrinsics.fy,
                                           ds->intrinsics.cx, ds->intrinsics.cy};
        else
                s->intr = d435_default_intrinsics((int)ds->width, (int)ds->height);
        s->fps = ds->fps ? (int)ds->fps : 30;
        int r = 0;
        size_t npx = (size_t)ds->width * ds->height;
        for (size_t i = 0; i < ds->n_frames && r == 0; i++) {
                if ((r = add_frame(s, c, path)) < 0)
                        break;
                import_frame *f = &s->frames[s->n - 1];
                f->timestamp_ms = ds->frames[i].timestamp_ms;
                f->depth = malloc(npx * 2);
                if (!f->depth) {
                        r = rsd_job_fail(c, -ENOMEM, "out of memory");
                        break;
                }
                memcpy(f->depth, ds->frames[i].data, npx * 2);
                if (rec->color.present && rec->color.n_frames > 0) {
                        /* the colour frame nearest in recording time */
                        size_t best = 0;
                        uint64_t t = ds->frames[i].bag_time_ns, bd = UINT64_MAX;
                        for (size_t j = 0; j < rec->color.n_frames; j++) {
                                uint64_t ct = rec->color.frames[j].bag_time_ns, dd = ct > t ? ct - t : t - ct;
                                if (dd < bd) {
                                        bd = dd;
                                        best = j;
                                }
                        }
                        if (rec->color_aligned_to_depth) {
                                f->color = malloc(npx * 3);
                                if (f->color)
                                        memcpy(f->color, rec->color.frames[best].data, npx * 3);
                        } else
                                f->color = register_color(&rec->color, rec->color.frames[best].data, &s->intr);
                        if (!f->color)
                                r = rsd_job_fail(c, -ENOMEM, "out of memory");
                }
        }
        if (rec->color.present && !rec->color_aligned_to_depth)
                snprintf(s->note, sizeof(s->note), "colour from the %ux%u colour sensor, resampled to the depth grid "
                         "without the sensors' offset", rec->color.width, rec->color.height);
        rsd_rs_recording_free(rec);
        return r;
}

static int store_import(rsd_job_ctx *c, import_scene *is, const char *label, const char *path,
                        int64_t *ret_id) {
        rsd_store *s = rsd_job_store(c);
        snprintf(is->cam.driver, sizeof(is->cam.driver), "import");
        snprintf(is->cam.port, sizeof(is->cam.port), "import");
        /* A camera rsd knows already (an export of its own scenes) keeps its record: the
         * import's view of it (driver "import", no firmware) must not overwrite it. */
        int64_t cam = 0;
        sqlite3_stmt *q;
        if (sqlite3_prepare_v2(rsd_store_db(s), "SELECT id FROM cameras WHERE serial = ?1", -1, &q, NULL) == SQLITE_OK) {
                sqlite3_bind_text(q, 1, is->cam.serial, -1, SQLITE_TRANSIENT);
                if (sqlite3_step(q) == SQLITE_ROW)
                        cam = sqlite3_column_int64(q, 0);
                sqlite3_finalize(q);
        }
        int k = cam ? 0 : rsd_store_camera_upsert(s, &is->cam, &is->intr, 1, &cam);
        if (k < 0)
                return rsd_job_fail(c, k, "storage: %s", rsd_store_errmsg(s));
        /* Encode first: the transaction then only writes. */
        int n = is->n;
        uint8_t **dpng = calloc((size_t)n, sizeof(*dpng)), **cpng = calloc((size_t)n, sizeof(*cpng));
        size_t *dlen = calloc((size_t)n, sizeof(*dlen)), *clen = calloc((size_t)n, sizeof(*clen));
        int r = 0;
        if (!dpng || !cpng || !dlen || !clen)
                r = rsd_job_fail(c, -ENOMEM, "out of memory");
        for (int i = 0; r == 0 && i < n; i++) {
                k = rsd_png_encode_gray16(is->frames[i].depth, is->intr.width, is->intr.height, 1, &dpng[i], &dlen[i]);
                if (k == 0 && is->frames[i].color)
                        k = rsd_png_encode_rgb8(is->frames[i].color, is->intr.width, is->intr.height, 1, &cpng[i], &clen[i]);
                if (k < 0)
                        r = rsd_job_fail(c, k, "encoding frame %d failed", i);
                rsd_job_progress(c, 0.8 + 0.15 * (i + 1) / n, "encoding", 0);
        }
        char now[32];
        rsd_format_iso8601(rsd_wall_time(), now, sizeof(now));
        sqlite3 *db = rsd_store_db(s);
        sqlite3_stmt *st = NULL;
        int rc = SQLITE_OK;
        if (r < 0)
                goto out;
        /* The scene row first, as 'recording' (an import in progress), then the frames in
         * short transactions so that a recording going on meanwhile is never locked out for
         * long, then 'complete'. A failure deletes what was written; a crash leaves a
         * 'recording' import, which the next start deletes (rsd_store_recover). */
        int64_t id = 0;
        rc = sqlite3_prepare_v2(db, "INSERT INTO scenes (label, camera_id, width, height, fps, fx, fy, cx, cy, "
                                "baseline_m, depth_scale, state, frames_requested, frames_stored, bytes, created_at, "
                                "source, source_path) VALUES (?1,?2,?3,?4,?5,?6,?7,?8,?9,?10,?11,"
                                "'recording',?12,?12,?13,?14,?15,?16)", -1, &st, NULL);
        if (rc != SQLITE_OK)
                goto fail;
        int64_t bytes = 0;
        for (int i = 0; i < n; i++)
                bytes += (int64_t)(dlen[i] + clen[i] + is->frames[i].ir_len);
        char source[32];
        snprintf(source, sizeof(source), "import:%s", is->format);
        sqlite3_bind_text(st, 1, label, -1, SQLITE_TRANSIENT);
        sqlite3_bind_int64(st, 2, cam);
        sqlite3_bind_int(st, 3, is->intr.width);
        sqlite3_bind_int(st, 4, is->intr.height);
        sqlite3_bind_int(st, 5, is->fps);
        sqlite3_bind_double(st, 6, is->intr.fx);
        sqlite3_bind_double(st, 7, is->intr.fy);
        sqlite3_bind_double(st, 8, is->intr.cx);
        sqlite3_bind_double(st, 9, is->intr.cy);
        sqlite3_bind_double(st, 10, is->cam.baseline_m);
        sqlite3_bind_double(st, 11, is->cam.depth_scale);
        sqlite3_bind_int(st, 12, n);
        sqlite3_bind_int64(st, 13, bytes);
        sqlite3_bind_text(st, 14, now, -1, SQLITE_TRANSIENT);
        sqlite3_bind_text(st, 15, source, -1, SQLITE_TRANSIENT);
        sqlite3_bind_text(st, 16, path, -1, SQLITE_TRANSIENT);
        rc = sqlite3_step(st);
        sqlite3_finalize(st);
        st = NULL;
        if (rc != SQLITE_DONE)
                goto fail;
        id = sqlite3_last_insert_rowid(db);
        rc = sqlite3_prepare_v2(db, "INSERT INTO frames (scene_id, idx, sequence, timestamp_ms, depth_png, "
                                "color_png, ir_png, flags) VALUES (?1, ?2, ?2, ?3, ?4, ?5, ?6, 0)", -1, &st, NULL);
        if (rc != SQLITE_OK)
                goto fail;
        for (int i = 0; i < n; i++) {
                if (i % IMPORT_CHUNK == 0) {
                        if (rsd_job_cancelled(c)) {
                                r = rsd_job_fail(c, -ECANCELED, "cancelled");
                                goto undo;
                        }
                        if ((r = rsd_store_begin(s)) < 0) {
                                r = rsd_job_fail(c, r, "storage: %s", rsd_store_errmsg(s));
                                goto undo;
                        }
                }
                sqlite3_reset(st);
                sqlite3_bind_int64(st, 1, id);
                sqlite3_bind_int(st, 2, i);
                sqlite3_bind_double(st, 3, is->frames[i].timestamp_ms);
                sqlite3_bind_blob64(st, 4, dpng[i], dlen[i], SQLITE_STATIC);
                if (cpng[i])
                        sqlite3_bind_blob64(st, 5, cpng[i], clen[i], SQLITE_STATIC);
                else
                        sqlite3_bind_null(st, 5);
                if (is->frames[i].ir_png)
                        sqlite3_bind_blob64(st, 6, is->frames[i].ir_png, is->frames[i].ir_len, SQLITE_STATIC);
                else
                        sqlite3_bind_null(st, 6);
                rc = sqlite3_step(st);
                if (rc != SQLITE_DONE)
                        goto fail;
                if ((i + 1) % IMPORT_CHUNK == 0 || i == n - 1) {
                        if ((r = rsd_store_commit(s)) < 0) {
                                r = rsd_job_fail(c, r, "storage: %s", rsd_store_errmsg(s));
                                goto undo;
                        }
                }
        }
        sqlite3_finalize(st);
        st = NULL;
        rc = sqlite3_prepare_v2(db, "UPDATE scenes SET state = 'complete', finished_at = ?2 WHERE id = ?1", -1, &st, NULL);
        if (rc != SQLITE_OK)
                goto fail;
        sqlite3_bind_int64(st, 1, id);
        sqlite3_bind_text(st, 2, now, -1, SQLITE_TRANSIENT);
        rc = sqlite3_step(st);
        sqlite3_finalize(st);
        st = NULL;
        if (rc != SQLITE_DONE)
                goto fail;
        *ret_id = id;
        goto out;
fail:
        sqlite3_finalize(st);
        st = NULL;
        r = rsd_store_fail(s, rc);
        r = rsd_job_fail(c, r, "storage: %s", rsd_store_errmsg(s));
undo:
        sqlite3_finalize(st);
        if (id > 0) {   /* nothing half-imported stays */
                rsd_store_fail(s, SQLITE_ABORT);   /* ends an open transaction */
                if (rsd_store_scene_delete(s, id) < 0)
                        log_warning("import: cannot remove the partial scene %lld: %s; the next start removes it",
                                    (long long)id, rsd_store_errmsg(s));
        }
out:
        for (int i = 0; i < n; i++) {
                if (dpng) free(dpng[i]);
                if (cpng) free(cpng[i]);
        }
        free(dpng);
        free(cpng);
        free(dlen);
        free(clen);
        return r;
}

static bool is_file_with_magic(const char *path, const char *magic) {
        char buf[16] = {0};
        int fd = open(path, O_RDONLY | O_CLOEXEC);
        if (fd < 0)
                return false;
        ssize_t k = read(fd, buf, strlen(magic));
        close(fd);
        return k == (ssize_t)strlen(magic) && memcmp(buf, magic, strlen(magic)) == 0;
}

int rsd_import_run(rsd_job_ctx *c) {
        const cJSON *params = rsd_job_params(c);
        const char *path = json_str(params, "path", NULL), *format = json_str(params, "format", "auto");
        const char *label = json_str(params, "label", "");
        if (!path)
                return rsd_job_fail(c, -EINVAL, "no path");
        struct stat st;
        if (stat(path, &st) < 0)
                return rsd_job_fail(c, -errno, "%s: %s", path, strerror(errno));
        char sub[4096];
        if (strcmp(format, "auto") == 0) {
                if (S_ISREG(st.st_mode) && is_file_with_magic(path, "#ROSBAG V2.0"))
                        format = "bag";
                else if (S_ISDIR(st.st_mode) && (snprintf(sub, sizeof(sub), "%s/camera.json", path), access(sub, F_OK) == 0))
                        format = "export";
                else if (S_ISDIR(st.st_mode) && (snprintf(sub, sizeof(sub), "%s/depths", path), access(sub, F_OK) == 0))
                        format = "thesis";
                else
                        return rsd_job_fail(c, -EMEDIUMTYPE, "%s: not a recording rsd knows (a ROS bag, or a "
                                            "directory with camera.json or depths/)", path);
        }
        import_scene is = {0};
        snprintf(is.format, sizeof(is.format), "%s", format);
        int r;
        if (strcmp(format, "bag") == 0)
                r = S_ISREG(st.st_mode) ? import_bag(c, path, &is) : rsd_job_fail(c, -EISDIR, "%s: not a file", path);
        else if (strcmp(format, "export") == 0)
                r = S_ISDIR(st.st_mode) ? import_export_layout(c, path, &is) : rsd_job_fail(c, -ENOTDIR, "%s: not a directory", path);
        else if (strcmp(format, "thesis") == 0)
                r = S_ISDIR(st.st_mode) ? import_thesis_layout(c, path, &is) : rsd_job_fail(c, -ENOTDIR, "%s: not a directory", path);
        else
                r = rsd_job_fail(c, -EINVAL, "unknown format \"%s\"", format);
        int64_t id = 0;
        if (r == 0)
                r = store_import(c, &is, label, path, &id);
        if (r == 0) {
                cJSON *res = cJSON_CreateObject();
                cJSON_AddNumberToObject(res, "scene_id", (double)id);
                cJSON_AddNumberToObject(res, "frames", is.n);
                cJSON_AddStringToObject(res, "format", is.format);
                cJSON_AddNumberToObject(res, "width", is.intr.width);
                cJSON_AddNumberToObject(res, "height", is.intr.height);
                if (is.note[0])
                        cJSON_AddStringToObject(res, "note", is.note);
                rsd_job_set_result(c, res);
                rsd_job_emit(c, RSD_TOPIC_SCENE, "scene.state", rsd_scene_state_params(id, "complete", NULL));
                rsd_job_progress(c, 1.0, "done", id);
        }
        import_scene_free(&is);
        return r;
}
