/* RealSense layer over the bag reader: one pass over the messages, keeping the small
 * per-stream and per-sensor records (camera_info, stream info, tf, options, names) of every
 * stream, and the frames of the chosen depth and color streams only. */
#include "daemon/import/realsense_bag.h"

#include <errno.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <strings.h>

#include "common/util.h"

#define MAX_STREAM_RECS 64
#define MAX_OPTIONS 512
#define MAX_SENSOR_NAMES 32

/* "/device_D/sensor_S/Type_I/rest", any suffix absent. */
typedef struct topic_parts {
        bool device, sensor, stream;
        unsigned dev, sen, idx;
        char type[24];                /* "Depth", "Color", ... */
        const char *rest;             /* after the deepest part present: "" or "/..." */
} topic_parts;

typedef struct stream_key {
        unsigned dev, sen, idx;
        char type[24];
} stream_key;

typedef struct stream_rec {
        stream_key key;
        bool has_info, has_cam, has_tf;
        unsigned fps;
        char encoding[32];
        rsd_rs_intrinsics cam;
        unsigned tf_ref;
        double R[9], t[3];
} stream_rec;

typedef struct option_rec {
        unsigned dev, sen;
        char name[48];
        float value;
} option_rec;

typedef struct sensor_name {
        unsigned dev, sen;
        char name[64];
} sensor_name;

typedef struct ctx {
        rsd_bag *bag;
        rsd_rs_recording *rec;
        rsd_rs_read_opts opts;
        uint64_t bytes;
        stream_rec streams[MAX_STREAM_RECS];
        size_t n_streams;
        option_rec options[MAX_OPTIONS];
        size_t n_options;
        sensor_name names[MAX_SENSOR_NAMES];
        size_t n_names;
        /* Device info of every device; the depth stream's device is kept at the end. */
        struct { unsigned dev; rsd_rs_kv kv; } info[64];
        size_t n_info;
        size_t cap_depth, cap_color;
        char *err;
        size_t errlen;
} ctx;

__attribute__((format(printf, 3, 4)))
static int fail(ctx *c, int r, const char *fmt, ...) {
        char msg[RSD_BAG_ERR_MAX];
        va_list ap;

        va_start(ap, fmt);
        vsnprintf(msg, sizeof(msg), fmt, ap);
        va_end(ap);
        if (c->err && c->errlen)
                snprintf(c->err, c->errlen, "%s: %s", rsd_bag_name(c->bag), msg);
        return r;
}

/* Copy, truncating to n - 1 bytes (recorded strings may be longer than our fields). */
static void copy_str(char *dst, size_t n, const char *src) {
        size_t k = strnlen(src, n - 1);
        memcpy(dst, src, k);
        dst[k] = 0;
}

/* ---- topics ---------------------------------------------------------------------------- */

static bool parse_uint(const char **s, unsigned *v) {
        const char *p = *s;
        unsigned long x = 0;
        if (*p < '0' || *p > '9')
                return false;
        while (*p >= '0' && *p <= '9') {
                x = x * 10 + (unsigned)(*p - '0');
                if (x > 1000000)
                        return false;
                p++;
        }
        *v = (unsigned)x;
        *s = p;
        return true;
}

static bool parse_prefix_num(const char **s, const char *prefix, unsigned *v) {
        size_t n = strlen(prefix);
        const char *p = *s;
        if (strncmp(p, prefix, n) != 0)
                return false;
        p += n;
        if (!parse_uint(&p, v) || (*p && *p != '/'))
                return false;
        *s = p;
        return true;
}

static void parse_topic(const char *topic, topic_parts *tp) {
        const char *p = topic;

        memset(tp, 0, sizeof(*tp));
        tp->rest = topic;
        if (!parse_prefix_num(&p, "/device_", &tp->dev))
                return;
        tp->device = true;
        tp->rest = p;
        if (!parse_prefix_num(&p, "/sensor_", &tp->sen))
                return;
        tp->sensor = true;
        tp->rest = p;
        /* "/Type_I": letters, '_', digits. */
        if (*p != '/')
                return;
        const char *q = p + 1;
        size_t n = 0;
        while ((q[n] >= 'A' && q[n] <= 'Z') || (q[n] >= 'a' && q[n] <= 'z'))
                n++;
        if (n == 0 || n >= sizeof(tp->type) || q[n] != '_')
                return;
        const char *r = q + n + 1;
        unsigned idx;
        if (!parse_uint(&r, &idx) || (*r && *r != '/'))
                return;
        /* "option" and "info" are not streams, and cannot match: they have no "_N". */
        memcpy(tp->type, q, n);
        tp->type[n] = 0;
        tp->idx = idx;
        tp->stream = true;
        tp->rest = r;
}

static bool key_eq(const stream_key *k, const topic_parts *tp) {
        return k->dev == tp->dev && k->sen == tp->sen && k->idx == tp->idx && strcmp(k->type, tp->type) == 0;
}

static stream_rec *stream_rec_get(ctx *c, const topic_parts *tp) {
        for (size_t i = 0; i < c->n_streams; i++)
                if (key_eq(&c->streams[i].key, tp))
                        return &c->streams[i];
        if (c->n_streams >= MAX_STREAM_RECS)
                return NULL;   /* a bag with that many streams: the rest keep no side info */
        stream_rec *s = &c->streams[c->n_streams++];
        memset(s, 0, sizeof(*s));
        s->key = (stream_key) { .dev = tp->dev, .sen = tp->sen, .idx = tp->idx };
        copy_str(s->key.type, sizeof(s->key.type), tp->type);
        return s;
}

static const stream_rec *stream_rec_find(const ctx *c, const rsd_rs_stream *st, const char *type) {
        for (size_t i = 0; i < c->n_streams; i++) {
                const stream_key *k = &c->streams[i].key;
                if (k->dev == st->device_index && k->sen == st->sensor_index && k->idx == st->stream_index &&
                    strcmp(k->type, type) == 0)
                        return &c->streams[i];
        }
        return NULL;
}

/* ---- messages -------------------------------------------------------------------------- */

static bool type_is(const rsd_bag_message *m, const char *type) {
        return strcmp(m->conn->type, type) == 0;
}

static int bad_msg(ctx *c, const rsd_bag_message *m, const char *what) {
        return fail(c, -EBADMSG, "malformed %s message on %s (%zu bytes)", what, m->conn->topic, m->len);
}

static int read_keyvalue(ctx *c, const rsd_bag_message *m, char *key, size_t kn, char *val, size_t vn) {
        rsd_ros_cursor cur;
        rsd_ros_cursor_init(&cur, m->data, m->len);
        rsd_ros_string(&cur, key, kn);
        rsd_ros_string(&cur, val, vn);
        return cur.failed ? bad_msg(c, m, "diagnostic_msgs/KeyValue") : 0;
}

/* Option names differ between file versions: "Depth Units" and "Depth_Units". */
static bool option_name_eq(const char *a, const char *b) {
        for (; *a && *b; a++, b++) {
                char x = *a == '_' ? ' ' : *a, y = *b == '_' ? ' ' : *b;
                if ((x | 0x20) != (y | 0x20))
                        return false;
        }
        return *a == *b;
}

static void add_option(ctx *c, unsigned dev, unsigned sen, const char *name, float value) {
        for (size_t i = 0; i < c->n_options; i++) {
                option_rec *o = &c->options[i];
                if (o->dev == dev && o->sen == sen && option_name_eq(o->name, name)) {
                        o->value = value;   /* a later value (option changed) wins */
                        return;
                }
        }
        if (c->n_options >= MAX_OPTIONS)
                return;
        option_rec *o = &c->options[c->n_options++];
        o->dev = dev;
        o->sen = sen;
        o->value = value;
        copy_str(o->name, sizeof(o->name), name);
}

static int on_option(ctx *c, const topic_parts *tp, const rsd_bag_message *m) {
        /* rest is "/option/<Name>/value" */
        const char *name = tp->rest + strlen("/option/");
        const char *slash = strrchr(name, '/');
        if (!slash || strcmp(slash, "/value") != 0 || !type_is(m, "std_msgs/Float32"))
                return 0;
        if (m->len != 4)
                return bad_msg(c, m, "std_msgs/Float32");
        char opt[48];
        size_t n = RSD_MIN((size_t)(slash - name), sizeof(opt) - 1);
        memcpy(opt, name, n);
        opt[n] = 0;
        rsd_ros_cursor cur;
        rsd_ros_cursor_init(&cur, m->data, m->len);
        add_option(c, tp->dev, tp->sen, opt, rsd_ros_f32(&cur));
        return 0;
}

static int on_property(ctx *c, const topic_parts *tp, const rsd_bag_message *m) {
        char key[48], val[64];
        if (!type_is(m, "diagnostic_msgs/KeyValue"))
                return 0;
        int k = read_keyvalue(c, m, key, sizeof(key), val, sizeof(val));
        if (k < 0)
                return k;
        char *end;
        double v = strtod(val, &end);
        if (end != val && *end == 0)
                add_option(c, tp->dev, tp->sen, key, (float)v);
        return 0;
}

static int on_sensor_info(ctx *c, const topic_parts *tp, const rsd_bag_message *m) {
        char key[48], val[64];
        if (!type_is(m, "diagnostic_msgs/KeyValue"))
                return 0;
        int k = read_keyvalue(c, m, key, sizeof(key), val, sizeof(val));
        if (k < 0)
                return k;
        if (strcmp(key, "Name") != 0 || c->n_names >= MAX_SENSOR_NAMES)
                return 0;
        sensor_name *s = &c->names[c->n_names++];
        s->dev = tp->dev;
        s->sen = tp->sen;
        copy_str(s->name, sizeof(s->name), val);
        return 0;
}

static int on_device_info(ctx *c, const topic_parts *tp, const rsd_bag_message *m) {
        char key[48], val[128];
        if (!type_is(m, "diagnostic_msgs/KeyValue"))
                return 0;
        int k = read_keyvalue(c, m, key, sizeof(key), val, sizeof(val));
        if (k < 0)
                return k;
        if (c->n_info >= RSD_ARRAY_SIZE(c->info))
                return 0;
        c->info[c->n_info].dev = tp->dev;
        copy_str(c->info[c->n_info].kv.key, sizeof(c->info[0].kv.key), key);
        copy_str(c->info[c->n_info].kv.value, sizeof(c->info[0].kv.value), val);
        c->n_info++;
        return 0;
}

static int on_stream_info(ctx *c, const topic_parts *tp, const rsd_bag_message *m) {
        if (!type_is(m, "realsense_msgs/StreamInfo"))
                return 0;
        rsd_ros_cursor cur;
        char enc[32];
        rsd_ros_cursor_init(&cur, m->data, m->len);
        uint32_t fps = rsd_ros_u32(&cur);
        rsd_ros_string(&cur, enc, sizeof(enc));
        (void)rsd_ros_u8(&cur);   /* is_recommended */
        if (cur.failed)
                return bad_msg(c, m, "realsense_msgs/StreamInfo");
        stream_rec *s = stream_rec_get(c, tp);
        if (s) {
                s->has_info = true;
                s->fps = fps;
                copy_str(s->encoding, sizeof(s->encoding), enc);
        }
        return 0;
}

static int on_camera_info(ctx *c, const topic_parts *tp, const rsd_bag_message *m) {
        rsd_ros_cursor cur;
        rsd_ros_header h;
        rsd_rs_intrinsics in = { 0 };
        double K[9];

        if (!type_is(m, "sensor_msgs/CameraInfo"))
                return 0;
        rsd_ros_cursor_init(&cur, m->data, m->len);
        rsd_ros_read_header(&cur, &h);
        in.height = rsd_ros_u32(&cur);
        in.width = rsd_ros_u32(&cur);
        rsd_ros_string(&cur, in.model, sizeof(in.model));
        uint32_t nd = rsd_ros_u32(&cur);
        if (nd > 64)
                return fail(c, -EBADMSG, "camera_info on %s has %u distortion coefficients",
                            m->conn->topic, nd);
        for (uint32_t i = 0; i < nd; i++) {
                double d = rsd_ros_f64(&cur);
                if (i < RSD_ARRAY_SIZE(in.coeffs))
                        in.coeffs[i] = d;
        }
        in.n_coeffs = RSD_MIN(nd, (uint32_t)RSD_ARRAY_SIZE(in.coeffs));
        for (int i = 0; i < 9; i++)
                K[i] = rsd_ros_f64(&cur);
        /* R[9], P[12], binning_x, binning_y, roi{x_offset, y_offset, height, width, do_rectify} */
        rsd_ros_skip(&cur, 9 * 8 + 12 * 8 + 4 + 4 + 4 * 4 + 1);
        if (cur.failed)
                return bad_msg(c, m, "sensor_msgs/CameraInfo");
        in.fx = K[0];
        in.fy = K[4];
        in.cx = K[2];
        in.cy = K[5];
        /* ROS: K[0] == 0 marks an uncalibrated camera. */
        in.valid = isfinite(in.fx) && isfinite(in.fy) && isfinite(in.cx) && isfinite(in.cy) &&
                   in.fx > 0 && in.fy > 0;
        stream_rec *s = stream_rec_get(c, tp);
        if (s) {
                s->has_cam = true;
                s->cam = in;
        }
        return 0;
}

static void quat_to_R(double x, double y, double z, double w, double R[9]) {
        R[0] = 1 - 2 * (y * y + z * z); R[1] = 2 * (x * y - z * w);     R[2] = 2 * (x * z + y * w);
        R[3] = 2 * (x * y + z * w);     R[4] = 1 - 2 * (x * x + z * z); R[5] = 2 * (y * z - x * w);
        R[6] = 2 * (x * z - y * w);     R[7] = 2 * (y * z + x * w);     R[8] = 1 - 2 * (x * x + y * y);
}

static int on_tf(ctx *c, const topic_parts *tp, const rsd_bag_message *m) {
        const char *p = tp->rest + strlen("/tf/");
        unsigned ref;
        if (!type_is(m, "geometry_msgs/Transform") || !parse_uint(&p, &ref) || *p)
                return 0;
        if (m->len != 7 * 8)
                return bad_msg(c, m, "geometry_msgs/Transform");
        rsd_ros_cursor cur;
        double v[7];
        rsd_ros_cursor_init(&cur, m->data, m->len);
        for (int i = 0; i < 7; i++)
                v[i] = rsd_ros_f64(&cur);
        double qn = sqrt(v[3] * v[3] + v[4] * v[4] + v[5] * v[5] + v[6] * v[6]);
        for (int i = 0; i < 7; i++)
                if (!isfinite(v[i]))
                        return fail(c, -EBADMSG, "non-finite transform on %s", m->conn->topic);
        if (qn < 0.5 || qn > 2)
                return fail(c, -EBADMSG, "transform on %s has a non-unit quaternion (norm %g)",
                            m->conn->topic, qn);
        stream_rec *s = stream_rec_get(c, tp);
        if (!s)
                return 0;
        s->has_tf = true;
        s->tf_ref = ref;
        s->t[0] = v[0];
        s->t[1] = v[1];
        s->t[2] = v[2];
        quat_to_R(v[3] / qn, v[4] / qn, v[5] / qn, v[6] / qn, s->R);
        return 0;
}

/* ---- frames ---------------------------------------------------------------------------- */

typedef enum pix {
        PIX_NONE,
        PIX_Z16,
        PIX_8BIT,   /* 8-bit: wrong for depth */
        PIX_RGB8, PIX_BGR8, PIX_RGBA8, PIX_BGRA8, PIX_YUYV, PIX_UYVY, PIX_GRAY8,
} pix;

static pix depth_pix(const char *enc) {
        if (!strcasecmp(enc, "mono16") || !strcasecmp(enc, "16UC1") || !strcasecmp(enc, "Z16"))
                return PIX_Z16;
        if (!strcasecmp(enc, "mono8") || !strcasecmp(enc, "8UC1") || !strcasecmp(enc, "Y8") ||
            !strcasecmp(enc, "RAW8"))
                return PIX_8BIT;
        return PIX_NONE;
}

static pix color_pix(const char *enc) {
        if (!strcasecmp(enc, "rgb8")) return PIX_RGB8;
        if (!strcasecmp(enc, "bgr8")) return PIX_BGR8;
        if (!strcasecmp(enc, "rgba8")) return PIX_RGBA8;
        if (!strcasecmp(enc, "bgra8")) return PIX_BGRA8;
        /* librealsense writes YUYV as "YUYV"; ROS's "yuv422" is UYVY byte order. */
        if (!strcasecmp(enc, "yuyv") || !strcasecmp(enc, "yuv422_yuy2")) return PIX_YUYV;
        if (!strcasecmp(enc, "uyvy") || !strcmp(enc, "yuv422")) return PIX_UYVY;
        if (!strcasecmp(enc, "mono8") || !strcasecmp(enc, "8UC1") || !strcasecmp(enc, "Y8")) return PIX_GRAY8;
        return PIX_NONE;
}

static unsigned pix_bpp(pix p) {
        switch (p) {
        case PIX_Z16: case PIX_YUYV: case PIX_UYVY: return 2;
        case PIX_RGB8: case PIX_BGR8: return 3;
        case PIX_RGBA8: case PIX_BGRA8: return 4;
        default: return 1;
        }
}

static inline uint8_t clamp8(int v) {
        return (uint8_t)(v < 0 ? 0 : v > 255 ? 255 : v);
}

/* BT.601 limited range, as librealsense's own YUY2 unpacking. */
static void yuv_to_rgb(int y, int u, int v, uint8_t *o) {
        int cy = 298 * (y - 16), d = u - 128, e = v - 128;
        o[0] = clamp8((cy + 409 * e + 128) >> 8);
        o[1] = clamp8((cy - 100 * d - 208 * e + 128) >> 8);
        o[2] = clamp8((cy + 516 * d + 128) >> 8);
}

static void convert_row(pix p, const uint8_t *s, uint8_t *o, uint32_t w, bool big_endian) {
        switch (p) {
        case PIX_Z16: {
                uint16_t *d = (uint16_t *)(void *)o;
                for (uint32_t x = 0; x < w; x++)
                        d[x] = big_endian ? (uint16_t)(s[2 * x] << 8 | s[2 * x + 1])
                                          : (uint16_t)(s[2 * x] | s[2 * x + 1] << 8);
                break;
        }
        case PIX_RGB8:
                memcpy(o, s, (size_t)w * 3);
                break;
        case PIX_BGR8:
                for (uint32_t x = 0; x < w; x++, s += 3, o += 3) {
                        o[0] = s[2]; o[1] = s[1]; o[2] = s[0];
                }
                break;
        case PIX_RGBA8:
                for (uint32_t x = 0; x < w; x++, s += 4, o += 3) {
                        o[0] = s[0]; o[1] = s[1]; o[2] = s[2];
                }
                break;
        case PIX_BGRA8:
                for (uint32_t x = 0; x < w; x++, s += 4, o += 3) {
                        o[0] = s[2]; o[1] = s[1]; o[2] = s[0];
                }
                break;
        case PIX_YUYV:   /* Y0 U Y1 V */
                for (uint32_t x = 0; x + 1 < w; x += 2, s += 4, o += 6) {
                        yuv_to_rgb(s[0], s[1], s[3], o);
                        yuv_to_rgb(s[2], s[1], s[3], o + 3);
                }
                break;
        case PIX_UYVY:   /* U Y0 V Y1 */
                for (uint32_t x = 0; x + 1 < w; x += 2, s += 4, o += 6) {
                        yuv_to_rgb(s[1], s[0], s[2], o);
                        yuv_to_rgb(s[3], s[0], s[2], o + 3);
                }
                break;
        case PIX_GRAY8:
                for (uint32_t x = 0; x < w; x++, o += 3)
                        o[0] = o[1] = o[2] = s[x];
                break;
        default:
                break;
        }
}

static void choose_stream(rsd_rs_stream *st, const topic_parts *tp, const char *topic) {
        st->present = true;
        st->device_index = tp->dev;
        st->sensor_index = tp->sen;
        st->stream_index = tp->idx;
        copy_str(st->topic, sizeof(st->topic), topic);
}

static bool stream_is(const rsd_rs_stream *st, const char *topic) {
        return st->present && strcmp(st->topic, topic) == 0;
}

static bool stream_full(const ctx *c, const rsd_rs_stream *st) {
        return c->opts.max_frames && st->n_frames >= c->opts.max_frames;
}

static int on_image(ctx *c, rsd_rs_stream *st, bool is_depth, const rsd_bag_message *m) {
        const char *what = is_depth ? "depth" : "color";
        rsd_ros_cursor cur;
        rsd_ros_header h;
        char enc[32];
        size_t dlen;

        if (!type_is(m, "sensor_msgs/Image"))
                return fail(c, -EBADMSG, "%s topic %s has type %s, expected sensor_msgs/Image", what,
                            m->conn->topic, m->conn->type);
        if (stream_full(c, st)) {
                st->n_skipped++;
                return 0;
        }
        rsd_ros_cursor_init(&cur, m->data, m->len);
        rsd_ros_read_header(&cur, &h);
        uint32_t height = rsd_ros_u32(&cur);
        uint32_t width = rsd_ros_u32(&cur);
        rsd_ros_string(&cur, enc, sizeof(enc));
        uint8_t big_endian = rsd_ros_u8(&cur);
        uint32_t step = rsd_ros_u32(&cur);
        const uint8_t *data = rsd_ros_bytes(&cur, &dlen);
        if (cur.failed)
                return bad_msg(c, m, "sensor_msgs/Image");

        pix p = is_depth ? depth_pix(enc) : color_pix(enc);
        if (is_depth && p == PIX_8BIT)
                return fail(c, -EMEDIUMTYPE, "depth stream %s has 8-bit encoding \"%s\": depth must be "
                            "16-bit (mono16, 16UC1)", m->conn->topic, enc);
        if (p == PIX_NONE)
                return fail(c, -EMEDIUMTYPE, "%s stream %s has unsupported encoding \"%s\" (%s)", what,
                            m->conn->topic, enc,
                            is_depth ? "supported: mono16, 16UC1"
                                     : "supported: rgb8, bgr8, rgba8, bgra8, yuyv, uyvy, mono8; or skip color");
        if (width == 0 || height == 0 || width > RSD_RS_MAX_DIM || height > RSD_RS_MAX_DIM)
                return fail(c, width && height ? -EFBIG : -EBADMSG,
                            "%s frame on %s is %ux%u: width and height must be 1..%u", what,
                            m->conn->topic, width, height, RSD_RS_MAX_DIM);
        if ((p == PIX_YUYV || p == PIX_UYVY) && width % 2)
                return fail(c, -EBADMSG, "%s frame on %s is %s with an odd width %u", what,
                            m->conn->topic, enc, width);
        uint64_t row = (uint64_t)width * pix_bpp(p);
        if (step < row)
                return fail(c, -EBADMSG, "%s frame on %s: step %u is less than width %u x %u bytes",
                            what, m->conn->topic, step, width, pix_bpp(p));
        if ((uint64_t)height * step != dlen)
                return fail(c, -EBADMSG, "%s frame on %s: data is %zu bytes, height %u x step %u = %llu",
                            what, m->conn->topic, dlen, height, step,
                            (unsigned long long)height * step);
        if (st->n_frames == 0) {
                st->width = width;
                st->height = height;
                copy_str(st->encoding, sizeof(st->encoding), enc);
        } else if (width != st->width || height != st->height || strcmp(enc, st->encoding) != 0)
                return fail(c, -EBADMSG, "%s frame %zu on %s is %ux%u %s, earlier frames are %ux%u %s",
                            what, st->n_frames, m->conn->topic, width, height, enc, st->width,
                            st->height, st->encoding);

        size_t limit = c->opts.max_frames ? c->opts.max_frames : RSD_RS_MAX_FRAMES;
        if (st->n_frames >= RSD_RS_MAX_FRAMES)
                return fail(c, -EFBIG, "more than %u %s frames on %s: read fewer (max_frames)",
                            RSD_RS_MAX_FRAMES, what, m->conn->topic);
        size_t out_row = is_depth ? (size_t)width * 2 : (size_t)width * 3;
        size_t bytes = out_row * height;
        if (c->bytes + bytes > c->opts.max_bytes)
                return fail(c, -EFBIG, "the frames need more than the limit of %llu MiB: read fewer "
                            "(max_frames)", (unsigned long long)(c->opts.max_bytes >> 20));
        size_t *cap = is_depth ? &c->cap_depth : &c->cap_color;
        if (st->n_frames == *cap) {
                size_t nc = RSD_MIN(*cap ? *cap * 2 : 16, limit);
                rsd_rs_frame *f = realloc(st->frames, nc * sizeof(*f));
                if (!f)
                        return fail(c, -ENOMEM, "out of memory");
                st->frames = f;
                *cap = nc;
        }
        uint8_t *out = malloc(bytes);
        if (!out)
                return fail(c, -ENOMEM, "out of memory for a %ux%u %s frame", width, height, what);
        for (uint32_t y = 0; y < height; y++)
                convert_row(p, data + (size_t)y * step, out + (size_t)y * out_row, width, big_endian != 0);
        st->frames[st->n_frames++] = (rsd_rs_frame) {
                .data = out,
                .bag_time_ns = m->time_ns,
                .timestamp_ms = h.sec * 1e3 + h.nsec * 1e-6,
                .system_time_ms = NAN,
                .frame_number = h.seq,
        };
        c->bytes += bytes;
        return 0;
}

static int on_metadata(ctx *c, rsd_rs_stream *st, const rsd_bag_message *m) {
        char key[48], val[64];
        if (!type_is(m, "diagnostic_msgs/KeyValue"))
                return 0;
        int k = read_keyvalue(c, m, key, sizeof(key), val, sizeof(val));
        if (k < 0)
                return k;
        if (strcmp(key, "timestamp_domain") == 0 && !st->timestamp_domain[0])
                copy_str(st->timestamp_domain, sizeof(st->timestamp_domain), val);
        /* Metadata follows its frame with the same record time. */
        if (strcmp(key, "system_time") == 0 && st->n_frames > 0) {
                rsd_rs_frame *f = &st->frames[st->n_frames - 1];
                char *end;
                double v = strtod(val, &end);
                if (f->bag_time_ns == m->time_ns && end != val && isfinite(v))
                        f->system_time_ms = v;
        }
        return 0;
}

/* ---- stream choice --------------------------------------------------------------------- */

static bool is_image_topic(const topic_parts *tp, const char *type) {
        return tp->stream && strcmp(tp->type, type) == 0 && strcmp(tp->rest, "/image/data") == 0;
}

/* Indexed bags list their connections up front: take the first depth stream with messages,
 * and a color stream of the same device. Unindexed bags choose at their first frame. */
static void choose_from_connections(ctx *c) {
        rsd_rs_recording *rec = c->rec;
        for (int pass = 0; pass < 2; pass++) {
                const char *type = pass == 0 ? "Depth" : "Color";
                rsd_rs_stream *st = pass == 0 ? &rec->depth : &rec->color;
                topic_parts best = { 0 };
                const char *best_topic = NULL;
                for (size_t i = 0; i < rsd_bag_n_connections(c->bag); i++) {
                        const rsd_bag_connection *cn = rsd_bag_connection_at(c->bag, i);
                        topic_parts tp;
                        parse_topic(cn->topic, &tp);
                        if (!is_image_topic(&tp, type) || cn->message_count == 0)
                                continue;
                        if (pass == 1 && rec->depth.present && tp.dev != rec->depth.device_index)
                                continue;
                        if (!best_topic || tp.dev < best.dev || (tp.dev == best.dev && tp.sen < best.sen) ||
                            (tp.dev == best.dev && tp.sen == best.sen && tp.idx < best.idx)) {
                                best = tp;
                                best_topic = cn->topic;
                        }
                }
                if (best_topic)
                        choose_stream(st, &best, best_topic);
        }
}

static int on_message(ctx *c, const rsd_bag_message *m) {
        rsd_rs_recording *rec = c->rec;
        const char *topic = m->conn->topic;
        topic_parts tp;

        if (strcmp(topic, "/file_version") == 0) {
                if (type_is(m, "std_msgs/UInt32") && m->len == 4) {
                        rsd_ros_cursor cur;
                        rsd_ros_cursor_init(&cur, m->data, m->len);
                        rec->file_version = rsd_ros_u32(&cur);
                }
                return 0;
        }
        parse_topic(topic, &tp);
        if (!tp.device)
                return 0;
        if (tp.stream) {
                if (is_image_topic(&tp, "Depth")) {
                        if (!rec->depth.present)
                                choose_stream(&rec->depth, &tp, topic);
                        return stream_is(&rec->depth, topic) ? on_image(c, &rec->depth, true, m) : 0;
                }
                if (is_image_topic(&tp, "Color")) {
                        if (c->opts.skip_color)
                                return 0;
                        if (!rec->color.present && (!rec->depth.present || rec->depth.device_index == tp.dev))
                                choose_stream(&rec->color, &tp, topic);
                        return stream_is(&rec->color, topic) ? on_image(c, &rec->color, false, m) : 0;
                }
                if (strcmp(tp.rest, "/image/metadata") == 0) {
                        char data_topic[160];
                        size_t n = (size_t)(tp.rest - topic);
                        snprintf(data_topic, sizeof(data_topic), "%.*s/image/data", (int)n, topic);
                        if (stream_is(&rec->depth, data_topic))
                                return on_metadata(c, &rec->depth, m);
                        if (stream_is(&rec->color, data_topic))
                                return on_metadata(c, &rec->color, m);
                        return 0;
                }
                if (strcmp(tp.rest, "/info") == 0)
                        return on_stream_info(c, &tp, m);
                if (strcmp(tp.rest, "/info/camera_info") == 0)
                        return on_camera_info(c, &tp, m);
                if (strncmp(tp.rest, "/tf/", 4) == 0)
                        return on_tf(c, &tp, m);
                return 0;
        }
        if (tp.sensor) {
                if (strcmp(tp.rest, "/info") == 0)
                        return on_sensor_info(c, &tp, m);
                if (strncmp(tp.rest, "/option/", 8) == 0)
                        return on_option(c, &tp, m);
                if (strcmp(tp.rest, "/property") == 0)
                        return on_property(c, &tp, m);
                return 0;
        }
        if (strcmp(tp.rest, "/info") == 0)
                return on_device_info(c, &tp, m);
        return 0;
}

/* ---- after the pass -------------------------------------------------------------------- */

static int no_depth(ctx *c) {
        char found[256] = "";
        size_t n = 0, len = 0;
        for (size_t i = 0; i < rsd_bag_n_connections(c->bag); i++) {
                const rsd_bag_connection *cn = rsd_bag_connection_at(c->bag, i);
                if (strcmp(cn->type, "sensor_msgs/Image") != 0)
                        continue;
                if (len < sizeof(found) - 1)
                        len += (size_t)snprintf(found + len, sizeof(found) - len, "%s%s", n ? ", " : "", cn->topic);
                len = RSD_MIN(len, sizeof(found) - 1);
                n++;
        }
        return fail(c, -ENOENT, "no depth stream: no /device_N/sensor_N/Depth_N/image/data topic "
                    "among %zu topics (%zu image topic%s%s%s)", rsd_bag_n_connections(c->bag), n,
                    n == 1 ? "" : "s", n ? ": " : "", found);
}

static int finish_stream(ctx *c, rsd_rs_stream *st, const char *type) {
        const stream_rec *s = stream_rec_find(c, st, type);
        if (s && s->has_info)
                st->fps = s->fps;
        if (s && s->has_cam) {
                st->intrinsics = s->cam;
                if (st->n_frames && s->cam.width && s->cam.height &&
                    (s->cam.width != st->width || s->cam.height != st->height))
                        return fail(c, -EBADMSG, "camera_info of %s says %ux%u but its frames are %ux%u",
                                    st->topic, s->cam.width, s->cam.height, st->width, st->height);
        }
        for (size_t i = 0; i < c->n_names; i++)
                if (c->names[i].dev == st->device_index && c->names[i].sen == st->sensor_index)
                        copy_str(st->sensor_name, sizeof(st->sensor_name), c->names[i].name);
        return 0;
}

static void finish_extrinsics(ctx *c) {
        rsd_rs_recording *rec = c->rec;
        const stream_rec *d = stream_rec_find(c, &rec->depth, "Depth");
        const stream_rec *col = rec->color.present ? stream_rec_find(c, &rec->color, "Color") : NULL;
        if (!d || !col || !d->has_tf || !col->has_tf || d->tf_ref != col->tf_ref)
                return;
        /* Both map the reference stream into themselves: color_from_depth = T_c * T_d^-1,
         * R = Rc Rd^T, t = tc - R td. With depth the reference (librealsense) T_d = I. */
        rsd_rs_extrinsics *e = &rec->color_from_depth;
        for (int i = 0; i < 3; i++)
                for (int j = 0; j < 3; j++) {
                        double v = 0;
                        for (int k = 0; k < 3; k++)
                                v += col->R[3 * i + k] * d->R[3 * j + k];
                        e->rotation[3 * i + j] = v;
                }
        for (int i = 0; i < 3; i++)
                e->translation[i] = col->t[i] - (e->rotation[3 * i] * d->t[0] + e->rotation[3 * i + 1] * d->t[1] +
                                                 e->rotation[3 * i + 2] * d->t[2]);
        e->valid = true;
}

static bool aligned(const rsd_rs_recording *rec) {
        const rsd_rs_stream *d = &rec->depth, *col = &rec->color;
        const rsd_rs_extrinsics *e = &rec->color_from_depth;
        if (!col->present || !col->n_frames || !e->valid || d->width != col->width || d->height != col->height)
                return false;
        if (!d->intrinsics.valid || !col->intrinsics.valid ||
            fabs(d->intrinsics.fx - col->intrinsics.fx) > 1e-3 || fabs(d->intrinsics.fy - col->intrinsics.fy) > 1e-3 ||
            fabs(d->intrinsics.cx - col->intrinsics.cx) > 1e-3 || fabs(d->intrinsics.cy - col->intrinsics.cy) > 1e-3)
                return false;
        for (int i = 0; i < 9; i++)
                if (fabs(e->rotation[i] - (i % 4 == 0 ? 1.0 : 0.0)) > 1e-6)
                        return false;
        return fabs(e->translation[0]) < 1e-6 && fabs(e->translation[1]) < 1e-6 && fabs(e->translation[2]) < 1e-6;
}

/* Options are float32: give 0.0010000000474974513 back as the 0.001 that was meant. */
static double float_decimal(float f) {
        char b[32];
        snprintf(b, sizeof(b), "%.7g", (double)f);
        return strtod(b, NULL);
}

/* With an index, frames past an early stop are counted from it. */
static void count_skipped(ctx *c, rsd_rs_stream *st) {
        const rsd_bag_connection *cn = rsd_bag_find_topic(c->bag, st->topic);
        if (cn && rsd_bag_indexed(c->bag) && cn->message_count > st->n_frames)
                st->n_skipped = (size_t)(cn->message_count - st->n_frames);
}

static int finish(ctx *c) {
        rsd_rs_recording *rec = c->rec;
        int k;

        if (!rec->depth.present)
                return no_depth(c);
        if (rec->depth.n_frames == 0)
                return fail(c, -ENOENT, "depth stream %s has no frames", rec->depth.topic);
        if ((k = finish_stream(c, &rec->depth, "Depth")) < 0)
                return k;
        count_skipped(c, &rec->depth);
        if (rec->color.present) {
                if (rec->color.n_frames == 0)
                        memset(&rec->color, 0, sizeof(rec->color));   /* announced but never sent */
                else if ((k = finish_stream(c, &rec->color, "Color")) < 0)
                        return k;
                else
                        count_skipped(c, &rec->color);
        }

        unsigned dev = rec->depth.device_index;
        for (size_t i = 0; i < c->n_info; i++) {
                if (c->info[i].dev != dev)
                        continue;
                const rsd_rs_kv *kv = &c->info[i].kv;
                if (rec->n_info < RSD_ARRAY_SIZE(rec->info))
                        rec->info[rec->n_info++] = *kv;
                if (!strcmp(kv->key, "Name"))
                        copy_str(rec->name, sizeof(rec->name), kv->value);
                else if (!strcmp(kv->key, "Serial Number"))
                        copy_str(rec->serial, sizeof(rec->serial), kv->value);
                else if (!strcmp(kv->key, "Firmware Version"))
                        copy_str(rec->firmware, sizeof(rec->firmware), kv->value);
                else if (!strcmp(kv->key, "Product Id"))
                        copy_str(rec->product_id, sizeof(rec->product_id), kv->value);
        }

        rec->depth_scale = 0.001;      /* the D400 default */
        rec->depth_scale_assumed = true;
        for (size_t i = 0; i < c->n_options; i++) {
                const option_rec *o = &c->options[i];
                if (o->dev != dev || o->sen != rec->depth.sensor_index)
                        continue;
                if (rec->n_depth_options < RSD_ARRAY_SIZE(rec->depth_options)) {
                        rsd_rs_option *ro = &rec->depth_options[rec->n_depth_options++];
                        copy_str(ro->name, sizeof(ro->name), o->name);
                        ro->value = o->value;
                }
                if (option_name_eq(o->name, "Stereo Baseline") && isfinite(o->value) && o->value > 0 &&
                    o->value < 1000)
                        rec->stereo_baseline_m = float_decimal(o->value) / 1000.0;
                if (option_name_eq(o->name, "Depth Units")) {
                        if (!isfinite(o->value) || o->value <= 0 || o->value > 0.1f)
                                return fail(c, -EBADMSG, "implausible depth units %g m on sensor %u",
                                            (double)o->value, o->sen);
                        rec->depth_scale = float_decimal(o->value);
                        rec->depth_scale_assumed = false;
                }
        }

        finish_extrinsics(c);
        rec->color_aligned_to_depth = aligned(rec);
        return 0;
}

/* ---- entry points ---------------------------------------------------------------------- */

void rsd_rs_recording_free(rsd_rs_recording *rec) {
        if (!rec)
                return;
        for (size_t i = 0; i < rec->depth.n_frames; i++)
                free(rec->depth.frames[i].data);
        for (size_t i = 0; i < rec->color.n_frames; i++)
                free(rec->color.frames[i].data);
        free(rec->depth.frames);
        free(rec->color.frames);
        free(rec);
}

int rsd_realsense_read(rsd_bag *bag, const rsd_rs_read_opts *opts, rsd_rs_recording **ret, char *err,
                       size_t errlen) {
        ctx *c = calloc(1, sizeof(*c));
        rsd_rs_recording *rec = calloc(1, sizeof(*rec));
        int k = 0;

        *ret = NULL;
        if (!c || !rec) {
                free(c);
                free(rec);
                if (err && errlen)
                        snprintf(err, errlen, "%s: out of memory", rsd_bag_name(bag));
                return -ENOMEM;
        }
        c->bag = bag;
        c->rec = rec;
        c->err = err;
        c->errlen = errlen;
        if (opts)
                c->opts = *opts;
        if (!c->opts.max_bytes)
                c->opts.max_bytes = RSD_RS_DEFAULT_MAX_BYTES;
        if (c->opts.max_frames > RSD_RS_MAX_FRAMES)
                c->opts.max_frames = RSD_RS_MAX_FRAMES;
        copy_str(rec->source, sizeof(rec->source), rsd_bag_name(bag));

        choose_from_connections(c);
        if (c->opts.skip_color)
                memset(&rec->color, 0, sizeof(rec->color));
        rsd_bag_rewind(bag);
        for (;;) {
                rsd_bag_message m;
                k = rsd_bag_next(bag, &m, err, errlen);
                if (k <= 0)
                        break;
                if ((k = on_message(c, &m)) < 0)
                        break;
                /* With a frame limit, stop once both streams are full. */
                if (c->opts.max_frames && stream_full(c, &rec->depth) &&
                    (!rec->color.present || stream_full(c, &rec->color)) && rec->depth.n_skipped > 0)
                        break;
        }
        if (k == 0)
                k = finish(c);
        free(c);
        if (k < 0) {
                rsd_rs_recording_free(rec);
                return k;
        }
        *ret = rec;
        return 0;
}

int rsd_realsense_bag_read(const char *path, const rsd_rs_read_opts *opts, rsd_rs_recording **ret,
                           char *err, size_t errlen) {
        rsd_bag *bag = NULL;
        int k;

        *ret = NULL;
        if ((k = rsd_bag_open(path, &bag, err, errlen)) < 0)
                return k;
        k = rsd_realsense_read(bag, opts, ret, err, errlen);
        rsd_bag_close(bag);
        return k;
}

int rsd_realsense_bag_read_buffer(const void *data, size_t len, const char *name,
                                  const rsd_rs_read_opts *opts, rsd_rs_recording **ret, char *err,
                                  size_t errlen) {
        rsd_bag *bag = NULL;
        int k;

        *ret = NULL;
        if ((k = rsd_bag_open_buffer(data, len, name, &bag, err, errlen)) < 0)
                return k;
        k = rsd_realsense_read(bag, opts, ret, err, errlen);
        rsd_bag_close(bag);
        return k;
}
