/* Unit tests of the ROS bag reader and the RealSense layer: the real D435 recording (path in
 * argv[1], a failure when missing), synthetic bags built here (compressions, encodings, error
 * cases), and truncations and bit flips of the real bag that must fail cleanly. */
#include <bzlib.h>
#include <errno.h>
#include <lz4frame.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "common/util.h"
#include "daemon/import/realsense_bag.h"
#include "daemon/import/rosbag.h"

#define DEFAULT_BAG "/work/shared/data/realsense/single_depth_color_640x480.bag"

/* Build with -DFUZZ_SCALE=50 for a long bit-flip run. */
#ifndef FUZZ_SCALE
#define FUZZ_SCALE 1
#endif

static int n_passed, n_failed;

#define CHECK(cond, ...)                                                                       \
        do {                                                                                   \
                if (cond)                                                                      \
                        n_passed++;                                                            \
                else {                                                                         \
                        n_failed++;                                                            \
                        fprintf(stderr, "%s:%d: FAILED %s: ", __FILE__, __LINE__, #cond);      \
                        fprintf(stderr, __VA_ARGS__);                                          \
                        fputc('\n', stderr);                                                   \
                }                                                                              \
        } while (0)

static uint8_t *slurp(const char *path, size_t *len) {
        FILE *f = fopen(path, "rb");
        if (!f)
                return NULL;
        fseek(f, 0, SEEK_END);
        long n = ftell(f);
        fseek(f, 0, SEEK_SET);
        uint8_t *p = malloc(n > 0 ? (size_t)n : 1);
        if (p && fread(p, 1, (size_t)n, f) != (size_t)n) {
                free(p);
                p = NULL;
        }
        fclose(f);
        *len = (size_t)n;
        return p;
}

static int cmp_u16(const void *a, const void *b) {
        uint16_t x = *(const uint16_t *)a, y = *(const uint16_t *)b;
        return x < y ? -1 : x > y;
}

/* ---- the real recording ---------------------------------------------------------------- */

static void test_real_container(const char *path) {
        char err[RSD_BAG_ERR_MAX] = "";
        rsd_bag *b = NULL;
        int r = rsd_bag_open(path, &b, err, sizeof(err));
        CHECK(r == 0, "open %s: %d %s", path, r, err);
        if (r < 0)
                return;
        CHECK(rsd_bag_indexed(b), "bag is indexed");
        CHECK(rsd_bag_n_connections(b) == 70, "70 connections, got %zu", rsd_bag_n_connections(b));
        CHECK(rsd_bag_n_chunks(b) == 2, "2 chunks, got %zu", rsd_bag_n_chunks(b));

        const rsd_bag_connection *d = rsd_bag_find_topic(b, "/device_0/sensor_0/Depth_0/image/data");
        const rsd_bag_connection *c = rsd_bag_find_topic(b, "/device_0/sensor_1/Color_0/image/data");
        CHECK(d && !strcmp(d->type, "sensor_msgs/Image") && d->message_count == 2, "depth connection %s %llu",
              d ? d->type : "(none)", d ? (unsigned long long)d->message_count : 0ull);
        CHECK(c && c->message_count == 1, "color connection count %llu", c ? (unsigned long long)c->message_count : 0ull);
        CHECK(d && strlen(d->md5sum) == 32 && strstr(d->message_definition, "uint32 height"),
              "depth md5 '%s' and definition", d ? d->md5sum : "");
        const rsd_bag_connection *u = rsd_bag_find_topic(b, "/device_0/sensor_0/option/Depth Units/value");
        CHECK(u && !strcmp(u->type, "std_msgs/Float32"), "Depth Units option topic");

        uint64_t total = 0;
        for (size_t i = 0; i < rsd_bag_n_chunks(b); i++)
                total += rsd_bag_chunk_at(b, i)->message_count;
        size_t n = 0, n_depth = 0;
        uint64_t last_depth_t = 0;
        rsd_bag_message m;
        while ((r = rsd_bag_next(b, &m, err, sizeof(err))) > 0) {
                n++;
                if (m.conn == d) {
                        n_depth++;
                        CHECK(m.len == 614444, "depth image message is %zu bytes", m.len);
                        CHECK(m.time_ns > last_depth_t || n_depth == 1, "depth times increase");
                        last_depth_t = m.time_ns;
                }
        }
        CHECK(r == 0, "iteration ends cleanly: %d %s", r, err);
        CHECK(n == total && n == 135, "135 messages as the chunk infos say (%llu), got %zu",
              (unsigned long long)total, n);
        CHECK(n_depth == 2, "2 depth messages, got %zu", n_depth);

        /* Rewind gives the same again. */
        rsd_bag_rewind(b);
        size_t n2 = 0;
        while ((r = rsd_bag_next(b, &m, err, sizeof(err))) > 0)
                n2++;
        CHECK(r == 0 && n2 == n, "after rewind %zu messages (r %d)", n2, r);
        rsd_bag_close(b);
}

static void test_real_recording(const char *path) {
        char err[RSD_BAG_ERR_MAX] = "";
        rsd_rs_recording *rec = NULL;
        int r = rsd_realsense_bag_read(path, NULL, &rec, err, sizeof(err));
        CHECK(r == 0 && rec, "read %s: %d %s", path, r, err);
        if (r < 0)
                return;

        printf("device: %s, serial %s, firmware %s, product %s, file version %u\n", rec->name, rec->serial,
               rec->firmware, rec->product_id, rec->file_version);
        CHECK(strstr(rec->name, "D435") != NULL, "model name '%s'", rec->name);
        CHECK(rec->serial[0] != 0, "serial is non-empty");
        CHECK(!strcmp(rec->serial, "728612070259"), "serial '%s'", rec->serial);
        CHECK(!strcmp(rec->firmware, "05.09.14.00"), "firmware '%s'", rec->firmware);
        CHECK(rec->file_version == 3, "file version %u", rec->file_version);

        const rsd_rs_stream *d = &rec->depth, *c = &rec->color;
        const rsd_rs_intrinsics *di = &d->intrinsics, *ci = &c->intrinsics;
        printf("depth: %s %ux%u %s %u fps, %zu frames, fx %.4f fy %.4f cx %.4f cy %.4f (%s), scale %g m\n",
               d->topic, d->width, d->height, d->encoding, d->fps, d->n_frames, di->fx, di->fy, di->cx, di->cy,
               di->model, rec->depth_scale);
        CHECK(d->present && d->width == 640 && d->height == 480, "depth %ux%u", d->width, d->height);
        CHECK(d->n_frames == 2, "2 depth frames, got %zu", d->n_frames);
        CHECK(!strcmp(d->encoding, "mono16"), "depth encoding %s", d->encoding);
        CHECK(d->fps == 6, "depth fps %u", d->fps);
        CHECK(!strcmp(d->sensor_name, "Stereo Module"), "depth sensor '%s'", d->sensor_name);
        CHECK(di->valid && di->fx > 380 && di->fx < 395 && di->fy > 380 && di->fy < 395, "depth fx %f fy %f",
              di->fx, di->fy);
        CHECK(di->cx > 300 && di->cx < 340 && di->cy > 220 && di->cy < 260, "depth cx %f cy %f", di->cx, di->cy);
        CHECK(di->width == 640 && di->height == 480 && !strcmp(di->model, "Brown Conrady"), "depth camera_info %ux%u %s",
              di->width, di->height, di->model);
        CHECK(fabs(rec->depth_scale - 0.001) < 1e-12 && !rec->depth_scale_assumed, "depth scale %.12g (assumed %d)",
              rec->depth_scale, rec->depth_scale_assumed);

        bool laser = false, emitter = false;
        for (size_t i = 0; i < rec->n_depth_options; i++) {
                if (!strcmp(rec->depth_options[i].name, "Laser Power"))
                        laser = rec->depth_options[i].value == 150.0f;
                if (!strcmp(rec->depth_options[i].name, "Emitter Enabled"))
                        emitter = rec->depth_options[i].value == 1.0f;
        }
        CHECK(laser && emitter, "laser power 150 and emitter on among %zu options", rec->n_depth_options);
        CHECK(fabs(rec->stereo_baseline_m - 0.0501707) < 1e-6, "stereo baseline %.7f m", rec->stereo_baseline_m);

        /* Timestamps: header stamps in the hardware clock, 6 fps apart; host time from metadata. */
        if (d->n_frames == 2) {
                const rsd_rs_frame *f0 = &d->frames[0], *f1 = &d->frames[1];
                printf("depth frames: #%llu t %.3f ms sys %.3f bag %llu ns; #%llu t %.3f ms sys %.3f bag %llu ns\n",
                       (unsigned long long)f0->frame_number, f0->timestamp_ms, f0->system_time_ms,
                       (unsigned long long)f0->bag_time_ns, (unsigned long long)f1->frame_number, f1->timestamp_ms,
                       f1->system_time_ms, (unsigned long long)f1->bag_time_ns);
                double dt = f1->timestamp_ms - f0->timestamp_ms;
                CHECK(fabs(dt - 1000.0 / 6) < 5, "frame interval %.3f ms at 6 fps", dt);
                CHECK(f1->frame_number == f0->frame_number + 1, "consecutive frame numbers %llu %llu",
                      (unsigned long long)f0->frame_number, (unsigned long long)f1->frame_number);
                CHECK(fabs(f0->timestamp_ms - 360815.089) < 0.01, "frame 0 timestamp %.3f", f0->timestamp_ms);
                CHECK(isfinite(f0->system_time_ms) && f0->system_time_ms > 1.5e12 && f0->system_time_ms < 1.6e12,
                      "frame 0 system time %.3f (2018)", f0->system_time_ms);
                CHECK(f1->bag_time_ns > f0->bag_time_ns, "bag times increase");
                CHECK(!strcmp(d->timestamp_domain, "Hardware Clock"), "domain '%s'", d->timestamp_domain);

                /* Depth in mm: an office scene at 0.3..4 m, mostly valid, and two frames of a
                 * static scene agree to a few mm. */
                size_t np = (size_t)d->width * d->height, nz = 0, nd = 0;
                const uint16_t *a = f0->data, *bb = f1->data;
                uint16_t *vals = malloc(np * sizeof(*vals)), *diffs = malloc(np * sizeof(*diffs));
                for (size_t i = 0; i < np; i++) {
                        if (a[i])
                                vals[nz++] = a[i];
                        if (a[i] && bb[i])
                                diffs[nd++] = (uint16_t)abs((int)a[i] - (int)bb[i]);
                }
                qsort(vals, nz, sizeof(*vals), cmp_u16);
                qsort(diffs, nd, sizeof(*diffs), cmp_u16);
                double valid = (double)nz / (double)np;
                unsigned med = nz ? vals[nz / 2] : 0, p5 = nz ? vals[nz / 20] : 0, p95 = nz ? vals[nz * 19 / 20] : 0;
                unsigned dmed = nd ? diffs[nd / 2] : 9999;
                printf("depth frame 0: %.1f%% valid, median %u mm (5%% %u, 95%% %u), center %u mm; "
                       "median |frame1 - frame0| %u mm\n", valid * 100, med, p5, p95,
                       a[240 * 640 + 320], dmed);
                CHECK(valid > 0.8, "valid fraction %.3f", valid);
                CHECK(med > 500 && med < 4000, "median depth %u mm", med);
                CHECK(p5 > 200 && p95 < 6000, "depth range %u..%u mm", p5, p95);
                CHECK(dmed <= 10, "temporal median difference %u mm", dmed);
                CHECK(fabs(rsd_rs_depth_m(rec, 0, 320, 240) - a[240 * 640 + 320] * 0.001) < 1e-9, "depth_m helper");
                free(vals);
                free(diffs);
        }

        printf("color: %s %ux%u %s, %zu frames, fx %.4f fy %.4f cx %.4f cy %.4f\n", c->topic, c->width, c->height,
               c->encoding, c->n_frames, ci->fx, ci->fy, ci->cx, ci->cy);
        CHECK(c->present && c->width == 640 && c->height == 480 && c->n_frames == 1, "color %ux%u, %zu frames",
              c->width, c->height, c->n_frames);
        CHECK(!strcmp(c->encoding, "rgb8") && !strcmp(c->sensor_name, "RGB Camera"), "color %s from '%s'",
              c->encoding, c->sensor_name);
        CHECK(ci->valid && ci->fx > 580 && ci->fx < 650 && ci->cx > 300 && ci->cx < 340, "color fx %f cx %f",
              ci->fx, ci->cx);
        if (c->n_frames) {
                const uint8_t *px = c->frames[0].data;
                double mean = 0;
                for (size_t i = 0; i < (size_t)c->width * c->height * 3; i++)
                        mean += px[i];
                mean /= (double)c->width * c->height * 3;
                CHECK(mean > 40 && mean < 220, "color mean %.1f", mean);
                CHECK(c->frames[0].bag_time_ns > d->frames[0].bag_time_ns, "color between the depth frames");
        }

        /* Not registered: separate sensors, the extrinsics say how they relate. */
        const rsd_rs_extrinsics *e = &rec->color_from_depth;
        printf("color_from_depth: t = (%.6f, %.6f, %.6f) m, R = [%.6f %.6f %.6f; %.6f %.6f %.6f; %.6f %.6f %.6f]\n",
               e->translation[0], e->translation[1], e->translation[2], e->rotation[0], e->rotation[1],
               e->rotation[2], e->rotation[3], e->rotation[4], e->rotation[5], e->rotation[6], e->rotation[7],
               e->rotation[8]);
        CHECK(!rec->color_aligned_to_depth, "color is not aligned to depth");
        CHECK(e->valid, "extrinsics recorded");
        double tn = sqrt(e->translation[0] * e->translation[0] + e->translation[1] * e->translation[1] +
                         e->translation[2] * e->translation[2]);
        CHECK(tn > 0.01 && tn < 0.03 && fabs(e->translation[0]) > 0.01, "baseline depth-color %.4f m", tn);
        double orth = 0;
        for (int i = 0; i < 3; i++)
                for (int j = 0; j < 3; j++) {
                        double v = 0;
                        for (int k = 0; k < 3; k++)
                                v += e->rotation[3 * i + k] * e->rotation[3 * j + k];
                        orth = fmax(orth, fabs(v - (i == j)));
                }
        CHECK(orth < 1e-9 && e->rotation[0] > 0.999, "rotation orthonormal (%g) and small", orth);
        rsd_rs_recording_free(rec);

        /* Options: one frame per stream, no color, a memory limit. */
        rsd_rs_read_opts o = { .max_frames = 1 };
        r = rsd_realsense_bag_read(path, &o, &rec, err, sizeof(err));
        CHECK(r == 0 && rec->depth.n_frames == 1 && rec->depth.n_skipped == 1 && rec->color.n_frames == 1,
              "max_frames 1: %d %s", r, r < 0 ? err : "");
        rsd_rs_recording_free(rec);
        o = (rsd_rs_read_opts) { .skip_color = true };
        r = rsd_realsense_bag_read(path, &o, &rec, err, sizeof(err));
        CHECK(r == 0 && rec->depth.n_frames == 2 && !rec->color.present, "skip_color: %d %s", r, r < 0 ? err : "");
        rsd_rs_recording_free(rec);
        o = (rsd_rs_read_opts) { .max_bytes = 1000000 };
        r = rsd_realsense_bag_read(path, &o, &rec, err, sizeof(err));
        CHECK(r == -EFBIG && strstr(err, "limit") && !rec, "max_bytes: %d %s", r, err);

        /* The buffer variant reads the same. */
        size_t len;
        uint8_t *buf = slurp(path, &len);
        rsd_rs_recording *r2 = NULL;
        r = rsd_realsense_bag_read_buffer(buf, len, "mem.bag", NULL, &r2, err, sizeof(err));
        CHECK(r == 0 && r2->depth.n_frames == 2 && !strcmp(r2->serial, "728612070259"), "buffer read: %d %s", r, err);
        rsd_rs_recording_free(r2);
        free(buf);

        r = rsd_realsense_bag_read("/nonexistent/x.bag", NULL, &rec, err, sizeof(err));
        CHECK(r == -ENOENT && strstr(err, "/nonexistent/x.bag"), "missing file: %d %s", r, err);
}

/* ---- synthetic bags -------------------------------------------------------------------- */

typedef struct bb {
        uint8_t *p;
        size_t n, cap;
} bb;

static void bb_put(bb *b, const void *p, size_t n) {
        if (b->n + n > b->cap) {
                b->cap = RSD_MAX(b->cap * 2, b->n + n + 256);
                b->p = realloc(b->p, b->cap);
                if (!b->p)
                        abort();
        }
        if (n)
                memcpy(b->p + b->n, p, n);
        b->n += n;
}

static void bb_u8(bb *b, uint8_t v) { bb_put(b, &v, 1); }
static void bb_u32(bb *b, uint32_t v) {
        uint8_t x[4] = { (uint8_t)v, (uint8_t)(v >> 8), (uint8_t)(v >> 16), (uint8_t)(v >> 24) };
        bb_put(b, x, 4);
}
static void bb_u64(bb *b, uint64_t v) {
        bb_u32(b, (uint32_t)v);
        bb_u32(b, (uint32_t)(v >> 32));
}
static void bb_f64(bb *b, double d) {
        uint64_t u;
        memcpy(&u, &d, 8);
        bb_u64(b, u);
}
static void bb_f32(bb *b, float f) {
        uint32_t u;
        memcpy(&u, &f, 4);
        bb_u32(b, u);
}
static void bb_str(bb *b, const char *s) {
        bb_u32(b, (uint32_t)strlen(s));
        bb_put(b, s, strlen(s));
}
static void bb_free(bb *b) {
        free(b->p);
        *b = (bb) { 0 };
}

/* Header fields "name=value". */
static void field(bb *h, const char *name, const void *v, size_t n) {
        bb_u32(h, (uint32_t)(strlen(name) + 1 + n));
        bb_put(h, name, strlen(name));
        bb_u8(h, '=');
        bb_put(h, v, n);
}
static void field_u32(bb *h, const char *name, uint32_t v) {
        uint8_t x[4] = { (uint8_t)v, (uint8_t)(v >> 8), (uint8_t)(v >> 16), (uint8_t)(v >> 24) };
        field(h, name, x, 4);
}
static void field_u64(bb *h, const char *name, uint64_t v) {
        bb t = { 0 };
        bb_u64(&t, v);
        field(h, name, t.p, 8);
        bb_free(&t);
}
static void field_op(bb *h, uint8_t op) { field(h, "op", &op, 1); }
static void field_time(bb *h, const char *name, uint32_t sec, uint32_t nsec) {
        bb t = { 0 };
        bb_u32(&t, sec);
        bb_u32(&t, nsec);
        field(h, name, t.p, 8);
        bb_free(&t);
}

static void record(bb *out, const bb *hdr, const void *data, size_t n) {
        bb_u32(out, (uint32_t)hdr->n);
        bb_put(out, hdr->p, hdr->n);
        bb_u32(out, (uint32_t)n);
        bb_put(out, data, n);
}

typedef struct sconn {
        uint32_t id;
        char topic[128], type[64];
        uint32_t count_in_chunk;
} sconn;

typedef struct synth {
        bb out, chunk;
        sconn conns[128];
        size_t n_conns;
        uint64_t chunk_pos[16];
        uint32_t chunk_counts[16][128];
        size_t n_chunks;
        size_t header_pos_index;   /* offset of the index_pos value in out */
        bool unindexed;
} synth;

static void synth_begin(synth *s) {
        memset(s, 0, sizeof(*s));
        bb_put(&s->out, "#ROSBAG V2.0\n", 13);
        bb h = { 0 };
        field_op(&h, 0x03);
        field_u64(&h, "index_pos", 0);
        field_u32(&h, "conn_count", 0);
        field_u32(&h, "chunk_count", 0);
        /* Patched at the end; the value of index_pos is the last 8 bytes of its field. */
        bb_u32(&s->out, (uint32_t)h.n);
        bb_put(&s->out, h.p, h.n);
        s->header_pos_index = 13 + 4;
        /* ROS pads the bag header record to 4096 bytes with spaces. */
        size_t pad = 4096 - 4 - h.n - 4;
        bb_u32(&s->out, (uint32_t)pad);
        for (size_t i = 0; i < pad; i++)
                bb_u8(&s->out, ' ');
        bb_free(&h);
}

static size_t find_field_value(const uint8_t *h, size_t n, const char *name) {
        size_t off = 0, nl = strlen(name);
        while (off + 4 <= n) {
                uint32_t fl = h[off] | h[off + 1] << 8 | h[off + 2] << 16 | (uint32_t)h[off + 3] << 24;
                if (fl > nl && !memcmp(h + off + 4, name, nl) && h[off + 4 + nl] == '=')
                        return off + 4 + nl + 1;
                off += 4 + fl;
        }
        abort();
}

static void conn_data(bb *d, const char *topic, const char *type) {
        field(d, "topic", topic, strlen(topic));
        field(d, "type", type, strlen(type));
        field(d, "md5sum", "0123456789abcdef0123456789abcdef", 32);
        field(d, "message_definition", "# synthetic\n", 12);
}

static uint32_t synth_conn(synth *s, const char *topic, const char *type) {
        if (s->n_conns >= RSD_ARRAY_SIZE(s->conns))
                abort();
        sconn *c = &s->conns[s->n_conns];
        c->id = (uint32_t)s->n_conns;
        snprintf(c->topic, sizeof(c->topic), "%s", topic);
        snprintf(c->type, sizeof(c->type), "%s", type);
        s->n_conns++;
        bb h = { 0 }, d = { 0 };
        field_op(&h, 0x07);
        field_u32(&h, "conn", c->id);
        field(&h, "topic", topic, strlen(topic));
        conn_data(&d, topic, type);
        record(&s->chunk, &h, d.p, d.n);
        bb_free(&h);
        bb_free(&d);
        return c->id;
}

static void synth_msg(synth *s, uint32_t conn, uint64_t t_ns, const void *data, size_t n) {
        bb h = { 0 };
        field_op(&h, 0x02);
        field_u32(&h, "conn", conn);
        field_time(&h, "time", (uint32_t)(t_ns / 1000000000u), (uint32_t)(t_ns % 1000000000u));
        record(&s->chunk, &h, data, n);
        bb_free(&h);
        s->conns[conn].count_in_chunk++;
}

static void synth_flush(synth *s, const char *compression) {
        bb comp = { 0 };
        if (!strcmp(compression, "lz4")) {
                LZ4F_preferences_t prefs = { 0 };
                prefs.frameInfo.contentChecksumFlag = LZ4F_contentChecksumEnabled;
                size_t cap = LZ4F_compressFrameBound(s->chunk.n, &prefs);
                comp.p = malloc(cap);
                comp.n = LZ4F_compressFrame(comp.p, cap, s->chunk.p, s->chunk.n, &prefs);
                if (LZ4F_isError(comp.n))
                        abort();
        } else if (!strcmp(compression, "bz2")) {
                unsigned int cap = (unsigned int)(s->chunk.n + s->chunk.n / 100 + 600);
                comp.p = malloc(cap);
                if (BZ2_bzBuffToBuffCompress((char *)comp.p, &cap, (char *)s->chunk.p, (unsigned int)s->chunk.n, 9, 0, 0) != BZ_OK)
                        abort();
                comp.n = cap;
        } else
                bb_put(&comp, s->chunk.p, s->chunk.n);

        if (s->n_chunks >= RSD_ARRAY_SIZE(s->chunk_pos))
                abort();
        s->chunk_pos[s->n_chunks] = s->out.n;
        bb h = { 0 };
        field_op(&h, 0x05);
        field(&h, "compression", compression, strlen(compression));
        field_u32(&h, "size", (uint32_t)s->chunk.n);
        record(&s->out, &h, comp.p, comp.n);
        bb_free(&h);
        bb_free(&comp);
        /* Index data records after the chunk (the reader skips them; offsets left 0). */
        for (size_t i = 0; i < s->n_conns; i++) {
                sconn *c = &s->conns[i];
                s->chunk_counts[s->n_chunks][i] = c->count_in_chunk;
                if (!c->count_in_chunk)
                        continue;
                bb ih = { 0 }, id = { 0 };
                field_op(&ih, 0x04);
                field_u32(&ih, "ver", 1);
                field_u32(&ih, "conn", c->id);
                field_u32(&ih, "count", c->count_in_chunk);
                for (uint32_t k = 0; k < c->count_in_chunk; k++) {
                        bb_u64(&id, 0);
                        bb_u32(&id, 0);
                }
                record(&s->out, &ih, id.p, id.n);
                bb_free(&ih);
                bb_free(&id);
                c->count_in_chunk = 0;
        }
        s->n_chunks++;
        s->chunk.n = 0;
}

/* Write the index and patch the bag header; returns the bag (owned by s->out). */
static bb *synth_end(synth *s) {
        uint64_t index_pos = s->out.n;
        for (size_t i = 0; i < s->n_conns; i++) {
                bb h = { 0 }, d = { 0 };
                field_op(&h, 0x07);
                field_u32(&h, "conn", s->conns[i].id);
                field(&h, "topic", s->conns[i].topic, strlen(s->conns[i].topic));
                conn_data(&d, s->conns[i].topic, s->conns[i].type);
                record(&s->out, &h, d.p, d.n);
                bb_free(&h);
                bb_free(&d);
        }
        for (size_t k = 0; k < s->n_chunks; k++) {
                bb h = { 0 }, d = { 0 };
                uint32_t n = 0;
                for (size_t i = 0; i < s->n_conns; i++)
                        if (s->chunk_counts[k][i]) {
                                bb_u32(&d, s->conns[i].id);
                                bb_u32(&d, s->chunk_counts[k][i]);
                                n++;
                        }
                field_op(&h, 0x06);
                field_u32(&h, "ver", 1);
                field_u64(&h, "chunk_pos", s->chunk_pos[k]);
                field_time(&h, "start_time", 0, 0);
                field_time(&h, "end_time", 1, 0);
                field_u32(&h, "count", n);
                record(&s->out, &h, d.p, d.n);
                bb_free(&h);
                bb_free(&d);
        }
        uint8_t *hdr = s->out.p + s->header_pos_index;
        uint32_t hl = (uint32_t)(s->out.p[13] | s->out.p[14] << 8 | s->out.p[15] << 16 | (uint32_t)s->out.p[16] << 24);
        size_t v = find_field_value(hdr, hl, "index_pos");
        uint64_t ip = s->unindexed ? 0 : index_pos;
        for (int i = 0; i < 8; i++)
                hdr[v + i] = (uint8_t)(ip >> (8 * i));
        v = find_field_value(hdr, hl, "conn_count");
        for (int i = 0; i < 4; i++)
                hdr[v + i] = (uint8_t)(s->n_conns >> (8 * i));
        v = find_field_value(hdr, hl, "chunk_count");
        for (int i = 0; i < 4; i++)
                hdr[v + i] = (uint8_t)(s->n_chunks >> (8 * i));
        bb_free(&s->chunk);
        return &s->out;
}

/* ROS messages. */
static void msg_header(bb *m, uint32_t seq, double t_s) {
        bb_u32(m, seq);
        bb_u32(m, (uint32_t)t_s);
        bb_u32(m, (uint32_t)((t_s - floor(t_s)) * 1e9));
        bb_str(m, "0");
}

static void msg_image(bb *m, uint32_t seq, double t_s, uint32_t w, uint32_t h, const char *enc, uint8_t be,
                      uint32_t step, const void *data, size_t n) {
        msg_header(m, seq, t_s);
        bb_u32(m, h);
        bb_u32(m, w);
        bb_str(m, enc);
        bb_u8(m, be);
        bb_u32(m, step);
        bb_u32(m, (uint32_t)n);
        bb_put(m, data, n);
}

static void msg_camera_info(bb *m, uint32_t w, uint32_t h, double fx, double fy, double cx, double cy) {
        msg_header(m, 0, 0);
        bb_u32(m, h);
        bb_u32(m, w);
        bb_str(m, "Brown Conrady");
        bb_u32(m, 5);
        for (int i = 0; i < 5; i++)
                bb_f64(m, 0.01 * i);
        double K[9] = { fx, 0, cx, 0, fy, cy, 0, 0, 1 };
        for (int i = 0; i < 9; i++)
                bb_f64(m, K[i]);
        for (int i = 0; i < 9 + 12; i++)
                bb_f64(m, 0);
        bb_u32(m, 0);
        bb_u32(m, 0);
        for (int i = 0; i < 4; i++)
                bb_u32(m, 0);
        bb_u8(m, 0);
}

static void msg_kv(bb *m, const char *k, const char *v) {
        bb_str(m, k);
        bb_str(m, v);
}

static void msg_transform(bb *m, const double t[3], const double q[4]) {
        for (int i = 0; i < 3; i++)
                bb_f64(m, t[i]);
        for (int i = 0; i < 4; i++)
                bb_f64(m, q[i]);
}

/* A small RealSense-like bag: device info, depth WxH (mono16 unless told), a color stream. */
typedef struct scene_opts {
        const char *compression;
        const char *depth_enc;       /* NULL: no depth stream */
        uint32_t depth_w, depth_h, depth_step;
        uint8_t depth_be;
        size_t depth_data_extra;     /* bytes added to the data (size mismatch) */
        const char *color_enc;       /* NULL: no color */
        uint32_t color_w, color_h;
        const char *units_topic;     /* option name or NULL */
        float units;
        uint32_t cam_w;              /* camera_info width override */
        int n_depth_frames;
        bool change_size;
        bool unindexed;
        bool aligned;                /* color recorded already registered to depth */
} scene_opts;

static uint8_t depth_byte(size_t i) { return (uint8_t)(i * 7 + 3); }

static bb *make_scene(synth *s, const scene_opts *o) {
        bb m = { 0 };
        const char *comp = o->compression ? o->compression : "none";
        uint32_t dw = o->depth_w ? o->depth_w : 4, dh = o->depth_h ? o->depth_h : 3;

        synth_begin(s);
        s->unindexed = o->unindexed;
        uint32_t ver = synth_conn(s, "/file_version", "std_msgs/UInt32");
        bb_u32(&m, 3);
        synth_msg(s, ver, 1, m.p, m.n);
        m.n = 0;
        uint32_t info = synth_conn(s, "/device_0/info", "diagnostic_msgs/KeyValue");
        const char *kv[][2] = { { "Name", "Intel RealSense D415" }, { "Serial Number", "123456789" },
                                { "Firmware Version", "05.12.07.100" } };
        for (size_t i = 0; i < 3; i++) {
                msg_kv(&m, kv[i][0], kv[i][1]);
                synth_msg(s, info, 1, m.p, m.n);
                m.n = 0;
        }
        if (o->units_topic) {
                char topic[128];
                snprintf(topic, sizeof(topic), "/device_0/sensor_0/option/%s/value", o->units_topic);
                uint32_t u = synth_conn(s, topic, "std_msgs/Float32");
                bb_f32(&m, o->units);
                synth_msg(s, u, 1, m.p, m.n);
                m.n = 0;
        }
        uint32_t dcam = synth_conn(s, "/device_0/sensor_0/Depth_0/info/camera_info", "sensor_msgs/CameraInfo");
        msg_camera_info(&m, o->cam_w ? o->cam_w : dw, dh, 300, 301, 2.0, 1.5);
        synth_msg(s, dcam, 1, m.p, m.n);
        m.n = 0;
        double t0[3] = { 0, 0, 0 }, q0[4] = { 0, 0, 0, 1 }, t1[3] = { 0.015, 0, 0 }, q1[4] = { 0, 0, 0, 1 };
        uint32_t dtf = synth_conn(s, "/device_0/sensor_0/Depth_0/tf/0", "geometry_msgs/Transform");
        msg_transform(&m, t0, q0);
        synth_msg(s, dtf, 1, m.p, m.n);
        m.n = 0;
        if (o->color_enc) {
                uint32_t ctf = synth_conn(s, "/device_0/sensor_1/Color_0/tf/0", "geometry_msgs/Transform");
                msg_transform(&m, o->aligned ? t0 : t1, q1);
                synth_msg(s, ctf, 1, m.p, m.n);
                m.n = 0;
                uint32_t ccam = synth_conn(s, "/device_0/sensor_1/Color_0/info/camera_info", "sensor_msgs/CameraInfo");
                if (o->aligned)
                        msg_camera_info(&m, dw, dh, 300, 301, 2.0, 1.5);
                else
                        msg_camera_info(&m, o->color_w ? o->color_w : 4, o->color_h ? o->color_h : 2, 600, 600, 2, 1);
                synth_msg(s, ccam, 1, m.p, m.n);
                m.n = 0;
        }
        synth_flush(s, comp);

        if (o->depth_enc) {
                uint32_t dimg = synth_conn(s, "/device_0/sensor_0/Depth_0/image/data", "sensor_msgs/Image");
                uint32_t step = o->depth_step ? o->depth_step : dw * 2;
                for (int f = 0; f < (o->n_depth_frames ? o->n_depth_frames : 2); f++) {
                        uint32_t h = dh + (o->change_size && f == 1 ? 1 : 0);
                        size_t n = (size_t)step * h + o->depth_data_extra;
                        uint8_t *px = malloc(n);
                        for (size_t i = 0; i < n; i++)
                                px[i] = depth_byte(i);
                        msg_image(&m, (uint32_t)(10 + f), 100.0 + f / 30.0, dw, h, o->depth_enc, o->depth_be, step, px, n);
                        synth_msg(s, dimg, 1000000ull * (uint64_t)(f + 1), m.p, m.n);
                        m.n = 0;
                        free(px);
                }
        }
        if (o->color_enc) {
                uint32_t cw = o->color_w ? o->color_w : 4, ch = o->color_h ? o->color_h : 2;
                uint32_t cimg = synth_conn(s, "/device_0/sensor_1/Color_0/image/data", "sensor_msgs/Image");
                unsigned bpp = !strcmp(o->color_enc, "yuyv") || !strcmp(o->color_enc, "yuv422") ? 2
                               : !strcmp(o->color_enc, "mono8") ? 1
                               : !strcmp(o->color_enc, "rgba8") || !strcmp(o->color_enc, "bgra8") ? 4 : 3;
                size_t n = (size_t)cw * ch * bpp;
                uint8_t *px = malloc(n);
                for (size_t i = 0; i < n; i++)
                        px[i] = (uint8_t)(i * 11);
                if (bpp == 2)   /* Y=235 U=V=128 (white), Y=16 (black) alternating */
                        for (size_t i = 0; i < n; i += 4) {
                                px[i] = 235; px[i + 1] = 128; px[i + 2] = 16; px[i + 3] = 128;
                        }
                msg_image(&m, 5, 100.01, cw, ch, o->color_enc, 0, cw * bpp, px, n);
                synth_msg(s, cimg, 1500000, m.p, m.n);
                m.n = 0;
                free(px);
        }
        synth_flush(s, comp);
        bb_free(&m);
        return synth_end(s);
}

static int read_scene(const scene_opts *o, rsd_rs_recording **rec, char *err, size_t errlen) {
        synth *s = calloc(1, sizeof(*s));
        bb *bag = make_scene(s, o);
        int r = rsd_realsense_bag_read_buffer(bag->p, bag->n, "synthetic.bag", NULL, rec, err, errlen);
        bb_free(&s->out);
        free(s);
        return r;
}

static void test_synthetic_ok(void) {
        const char *comps[] = { "none", "lz4", "bz2" };
        char err[RSD_BAG_ERR_MAX];

        for (size_t ci = 0; ci < RSD_ARRAY_SIZE(comps); ci++) {
                scene_opts o = { .compression = comps[ci], .depth_enc = "mono16", .color_enc = "bgr8",
                                 .units_topic = "Depth Units", .units = 0.0001f };
                rsd_rs_recording *rec = NULL;
                err[0] = 0;
                int r = read_scene(&o, &rec, err, sizeof(err));
                CHECK(r == 0, "%s: read %d %s", comps[ci], r, err);
                if (r < 0)
                        continue;
                CHECK(rec->depth.n_frames == 2 && rec->depth.width == 4 && rec->depth.height == 3, "%s: depth %zu %ux%u",
                      comps[ci], rec->depth.n_frames, rec->depth.width, rec->depth.height);
                const uint16_t *d = rec->depth.frames[0].data;
                bool ok = true;
                for (size_t i = 0; i < 12; i++)
                        ok &= d[i] == (uint16_t)(depth_byte(2 * i) | depth_byte(2 * i + 1) << 8);
                CHECK(ok, "%s: depth values little-endian", comps[ci]);
                CHECK(fabs(rec->depth_scale - 0.0001) < 1e-12 && !rec->depth_scale_assumed, "%s: scale %g",
                      comps[ci], rec->depth_scale);
                CHECK(rec->depth.intrinsics.fx == 300 && rec->depth.intrinsics.fy == 301 && rec->depth.intrinsics.cx == 2.0,
                      "%s: intrinsics", comps[ci]);
                CHECK(!strcmp(rec->serial, "123456789") && strstr(rec->name, "D415"), "%s: device", comps[ci]);
                /* bgr8 -> rgb */
                const uint8_t *c = rec->color.frames[0].data;
                CHECK(rec->color.n_frames == 1 && c[0] == (uint8_t)(2 * 11) && c[1] == 11 && c[2] == 0,
                      "%s: bgr swapped: %u %u %u", comps[ci], c[0], c[1], c[2]);
                CHECK(rec->color_from_depth.valid && fabs(rec->color_from_depth.translation[0] - 0.015) < 1e-12 &&
                      !rec->color_aligned_to_depth, "%s: extrinsics", comps[ci]);
                CHECK(fabs(rec->depth.frames[1].timestamp_ms - (100.0 + 1 / 30.0) * 1e3) < 1e-3 &&
                      rec->depth.frames[1].frame_number == 11 && rec->depth.frames[1].bag_time_ns == 2000000,
                      "%s: timestamps %.6f", comps[ci], rec->depth.frames[1].timestamp_ms);
                rsd_rs_recording_free(rec);
        }

        /* Big-endian depth with a padded step; "Depth_Units"; unindexed. */
        scene_opts o = { .depth_enc = "16UC1", .depth_be = 1, .depth_step = 10, .units_topic = "Depth_Units",
                         .units = 0.00025f, .unindexed = true, .compression = "lz4" };
        rsd_rs_recording *rec = NULL;
        int r = read_scene(&o, &rec, err, sizeof(err));
        CHECK(r == 0, "big-endian padded: %d %s", r, r < 0 ? err : "");
        if (r == 0) {
                const uint16_t *d = rec->depth.frames[0].data;
                bool ok = true;
                for (size_t y = 0; y < 3; y++)
                        for (size_t x = 0; x < 4; x++) {
                                size_t i = y * 10 + 2 * x;
                                ok &= d[y * 4 + x] == (uint16_t)(depth_byte(i) << 8 | depth_byte(i + 1));
                        }
                CHECK(ok, "big-endian values with step padding");
                CHECK(fabs(rec->depth_scale - 0.00025) < 1e-12, "Depth_Units %g", rec->depth_scale);
                CHECK(!rec->color.present, "no color stream");
                rsd_rs_recording_free(rec);
        }

        /* No units recorded: 0.001 assumed. YUYV color. */
        o = (scene_opts) { .depth_enc = "mono16", .color_enc = "yuyv" };
        r = read_scene(&o, &rec, err, sizeof(err));
        CHECK(r == 0, "yuyv: %d %s", r, r < 0 ? err : "");
        if (r == 0) {
                const uint8_t *c = rec->color.frames[0].data;
                CHECK(rec->depth_scale == 0.001 && rec->depth_scale_assumed, "assumed scale");
                CHECK(c[0] == 255 && c[1] == 255 && c[2] == 255 && c[3] == 0 && c[4] == 0 && c[5] == 0,
                      "yuyv white/black: %u %u %u %u %u %u", c[0], c[1], c[2], c[3], c[4], c[5]);
                rsd_rs_recording_free(rec);
        }
        o = (scene_opts) { .depth_enc = "mono16", .color_enc = "rgba8", .color_w = 4, .color_h = 3, .aligned = true };
        r = read_scene(&o, &rec, err, sizeof(err));
        CHECK(r == 0 && rec->color_aligned_to_depth && rec->color.intrinsics.fx == 300, "aligned color: %d %s", r,
              r < 0 ? err : "");
        if (r == 0) {
                const uint8_t *c = rec->color.frames[0].data;
                CHECK(c[3] == 44 && c[4] == 55 && c[5] == 66, "rgba8 drops alpha: %u %u %u", c[3], c[4], c[5]);
        }
        rsd_rs_recording_free(rec);
        o = (scene_opts) { .depth_enc = "mono16", .color_enc = "mono8" };
        r = read_scene(&o, &rec, err, sizeof(err));
        CHECK(r == 0 && ((uint8_t *)rec->color.frames[0].data)[3] == 11 && ((uint8_t *)rec->color.frames[0].data)[5] == 11,
              "mono8 color replicated: %d %s", r, r < 0 ? err : "");
        rsd_rs_recording_free(rec);
}

static void expect_fail(const scene_opts *o, int want, const char *needle, const char *what) {
        char err[RSD_BAG_ERR_MAX] = "";
        rsd_rs_recording *rec = NULL;
        int r = read_scene(o, &rec, err, sizeof(err));
        CHECK(r == want && strstr(err, needle) && strstr(err, "synthetic.bag") && !rec,
              "%s: got %d (want %d) \"%s\" (want \"%s\")", what, r, want, err, needle);
        if (r == want)
                printf("  %s -> %s\n", what, err);
        rsd_rs_recording_free(rec);
}

static void test_synthetic_errors(void) {
        expect_fail(&(scene_opts) { .depth_enc = "mono8" }, -EMEDIUMTYPE, "8-bit", "8-bit depth");
        expect_fail(&(scene_opts) { .depth_enc = "32FC1" }, -EMEDIUMTYPE, "unsupported encoding", "float depth");
        expect_fail(&(scene_opts) { .depth_enc = "mono16", .color_enc = "jpeg" }, -EMEDIUMTYPE,
                    "unsupported encoding \"jpeg\"", "jpeg color");
        expect_fail(&(scene_opts) { .depth_enc = "mono16", .depth_data_extra = 2 }, -EBADMSG,
                    "height 3 x step 8", "data length != height*step");
        expect_fail(&(scene_opts) { .depth_enc = "mono16", .depth_step = 6 }, -EBADMSG, "step 6 is less",
                    "step too small");
        expect_fail(&(scene_opts) { .color_enc = "rgb8" }, -ENOENT, "no depth stream", "missing depth");
        expect_fail(&(scene_opts) { .depth_enc = "mono16", .depth_w = 9000, .depth_h = 1 }, -EFBIG, "9000x1",
                    "absurd width");
        expect_fail(&(scene_opts) { .depth_enc = "mono16", .cam_w = 8 }, -EBADMSG, "camera_info", "camera_info size");
        expect_fail(&(scene_opts) { .depth_enc = "mono16", .change_size = true }, -EBADMSG, "earlier frames",
                    "changing size");
        expect_fail(&(scene_opts) { .depth_enc = "mono16", .units_topic = "Depth Units", .units = -1 }, -EBADMSG,
                    "depth units", "negative depth units");
        expect_fail(&(scene_opts) { .depth_enc = "mono16", .compression = "zstd" }, -EPROTONOSUPPORT,
                    "unsupported compression \"zstd\"", "zstd chunk");

        /* Corrupt compressed data: flip a byte in the middle of the second chunk's data. */
        const char *comps[] = { "lz4", "bz2" };
        for (size_t i = 0; i < 2; i++) {
                synth *s = calloc(1, sizeof(*s));
                scene_opts o = { .depth_enc = "mono16", .compression = comps[i], .n_depth_frames = 20,
                                 .depth_w = 64, .depth_h = 48 };
                bb *bag = make_scene(s, &o);
                size_t mid = (size_t)s->chunk_pos[1] + 200;
                bag->p[mid] ^= 0x5a;
                char err[RSD_BAG_ERR_MAX] = "";
                rsd_rs_recording *rec = NULL;
                int r = rsd_realsense_bag_read_buffer(bag->p, bag->n, "synthetic.bag", NULL, &rec, err, sizeof(err));
                CHECK(r == -EBADMSG && strstr(err, i == 0 ? "corrupt LZ4" : "corrupt BZ2"), "corrupt %s: %d %s",
                      comps[i], r, err);
                printf("  corrupt %s -> %s\n", comps[i], err);
                /* A declared chunk size over the limit is refused before allocating. */
                bag->p[mid] ^= 0x5a;
                size_t hl = bag->p[s->chunk_pos[1]] | bag->p[s->chunk_pos[1] + 1] << 8;
                size_t v = find_field_value(bag->p + s->chunk_pos[1] + 4, hl, "size");
                uint8_t *sz = bag->p + s->chunk_pos[1] + 4 + v;
                sz[0] = 0; sz[1] = 0; sz[2] = 0; sz[3] = 0x30;   /* 768 MiB */
                r = rsd_realsense_bag_read_buffer(bag->p, bag->n, "synthetic.bag", NULL, &rec, err, sizeof(err));
                CHECK(r == -EFBIG && strstr(err, "limit"), "huge chunk: %d %s", r, err);
                bb_free(&s->out);
                free(s);
        }

        /* Not a bag, another version, empty. */
        char err[RSD_BAG_ERR_MAX] = "";
        rsd_bag *b = NULL;
        const char *png = "\x89PNG\r\n\x1a\n0000000000000";
        int r = rsd_bag_open_buffer(png, 20, "x.png", &b, err, sizeof(err));
        CHECK(r == -EBADMSG && strstr(err, "bad magic") && strstr(err, "x.png"), "bad magic: %d %s", r, err);
        r = rsd_bag_open_buffer("#ROSBAG V1.2\n", 13, "old.bag", &b, err, sizeof(err));
        CHECK(r == -EPROTONOSUPPORT && strstr(err, "1.2"), "v1.2: %d %s", r, err);
        r = rsd_bag_open_buffer("", 0, "empty.bag", &b, err, sizeof(err));
        CHECK(r == -ENODATA && strstr(err, "truncated at byte 0") && strstr(err, "empty.bag"), "empty: %d %s", r, err);
        r = rsd_bag_open_buffer("#ROSBAG V2", 10, "cut.bag", &b, err, sizeof(err));
        CHECK(r == -ENODATA && strstr(err, "truncated at byte 10"), "cut magic: %d %s", r, err);

        /* Too many frames: 100001 tiny depth frames. */
        synth *s = calloc(1, sizeof(*s));
        bb m = { 0 };
        synth_begin(s);
        uint32_t c = synth_conn(s, "/device_0/sensor_0/Depth_0/image/data", "sensor_msgs/Image");
        uint16_t px = 1000;
        for (uint32_t i = 0; i <= RSD_RS_MAX_FRAMES; i++) {
                msg_image(&m, i, i / 30.0, 1, 1, "mono16", 0, 2, &px, 2);
                synth_msg(s, c, (uint64_t)i * 1000 + 1, m.p, m.n);
                m.n = 0;
                if (s->chunk.n > (4u << 20))
                        synth_flush(s, "lz4");
        }
        synth_flush(s, "lz4");
        bb *bag = synth_end(s);
        rsd_rs_recording *rec = NULL;
        r = rsd_realsense_bag_read_buffer(bag->p, bag->n, "many.bag", NULL, &rec, err, sizeof(err));
        CHECK(r == -EFBIG && strstr(err, "more than 100000"), "100001 frames: %d %s", r, err);
        rsd_rs_read_opts o = { .max_frames = 10 };
        r = rsd_realsense_bag_read_buffer(bag->p, bag->n, "many.bag", &o, &rec, err, sizeof(err));
        CHECK(r == 0 && rec->depth.n_frames == 10 && rec->depth.n_skipped == RSD_RS_MAX_FRAMES + 1 - 10,
              "max_frames 10 of 100001: %d %s skipped %zu", r, r < 0 ? err : "", rec ? rec->depth.n_skipped : 0);
        rsd_rs_recording_free(rec);
        bb_free(&m);
        bb_free(&s->out);
        free(s);
}

/* ---- truncations and flips ------------------------------------------------------------- */

static bool same_frames(const rsd_rs_recording *a, const rsd_rs_recording *b) {
        if (a->depth.n_frames != b->depth.n_frames || a->color.n_frames != b->color.n_frames ||
            a->depth.width != b->depth.width || a->depth.height != b->depth.height ||
            a->color.width != b->color.width || a->color.height != b->color.height)
                return false;
        for (size_t f = 0; f < a->depth.n_frames; f++)
                if (memcmp(a->depth.frames[f].data, b->depth.frames[f].data, (size_t)a->depth.width * a->depth.height * 2))
                        return false;
        for (size_t f = 0; f < a->color.n_frames; f++)
                if (memcmp(a->color.frames[f].data, b->color.frames[f].data, (size_t)a->color.width * a->color.height * 3))
                        return false;
        return true;
}

/* Read and touch every frame; when like is given, also report whether the frames equal its. */
static int read_cmp(const uint8_t *p, size_t n, const char *name, char *err, size_t errlen,
                    const rsd_rs_recording *like, bool *same) {
        rsd_rs_recording *rec = NULL;
        int r = rsd_realsense_bag_read_buffer(p, n, name, NULL, &rec, err, errlen);
        if (r == 0) {
                /* Touch every frame so ASan sees any bad size. */
                volatile unsigned sum = 0;
                for (size_t f = 0; f < rec->depth.n_frames; f++)
                        for (size_t i = 0; i < (size_t)rec->depth.width * rec->depth.height; i++)
                                sum += ((uint16_t *)rec->depth.frames[f].data)[i];
                for (size_t f = 0; f < rec->color.n_frames; f++)
                        for (size_t i = 0; i < (size_t)rec->color.width * rec->color.height * 3; i++)
                                sum += ((uint8_t *)rec->color.frames[f].data)[i];
                (void)sum;
                if (like && same)
                        *same = same_frames(rec, like);
        }
        rsd_rs_recording_free(rec);
        return r;
}

static int read_all(const uint8_t *p, size_t n, const char *name, char *err, size_t errlen) {
        return read_cmp(p, n, name, err, errlen, NULL, NULL);
}

static void test_fuzz(const char *path) {
        size_t len;
        uint8_t *orig = slurp(path, &len);
        char err[RSD_BAG_ERR_MAX];
        CHECK(orig != NULL, "read %s", path);
        if (!orig)
                return;
        uint8_t *buf = malloc(len);
        rsd_rng rng;
        rsd_rng_seed(&rng, 20240611);

        /* Truncations: every small offset, around the records of the chunks and the index, and
         * a spread over the whole file. Each must fail, say "truncated" and name the file. */
        size_t offs[400], n_offs = 0;
        for (size_t i = 0; i < 40; i++)
                offs[n_offs++] = i;
        for (size_t i = 4090; i < 4140; i++)
                offs[n_offs++] = i;
        rsd_bag *b = NULL;
        if (rsd_bag_open(path, &b, err, sizeof(err)) == 0) {
                for (size_t k = 0; k < rsd_bag_n_chunks(b); k++)
                        for (int d = -2; d < 40; d += 3)
                                offs[n_offs++] = (size_t)((int64_t)rsd_bag_chunk_at(b, k)->pos + d);
                rsd_bag_close(b);
        }
        for (size_t k = 1; k <= 40; k++)
                offs[n_offs++] = len - k;
        while (n_offs < RSD_ARRAY_SIZE(offs))
                offs[n_offs++] = (size_t)(rsd_rng_uniform(&rng) * (double)len);
        size_t n_trunc_ok = 0;
        for (size_t i = 0; i < n_offs; i++) {
                size_t n = offs[i];
                if (n >= len)
                        continue;
                err[0] = 0;
                int r = read_all(orig, n, "cut.bag", err, sizeof(err));
                bool ok = r < 0 && strstr(err, "cut.bag") && strstr(err, "truncated");
                n_trunc_ok += ok;
                CHECK(ok, "truncated at %zu: %d \"%s\"", n, r, err);
        }
        printf("truncation: %zu of %zu cuts failed cleanly\n", n_trunc_ok, n_offs);

        /* A truncated file through the fd path. */
        char tmp[] = "/tmp/rsd-test-rosbag-XXXXXX";
        int fd = mkstemp(tmp);
        if (fd >= 0) {
                ssize_t w = write(fd, orig, 500000);
                close(fd);
                rsd_rs_recording *rec = NULL;
                int r = rsd_realsense_bag_read(tmp, NULL, &rec, err, sizeof(err));
                CHECK(w == 500000 && r == -ENODATA && strstr(err, tmp) && strstr(err, "truncated at byte 500000"),
                      "truncated file: %d %s", r, err);
                unlink(tmp);
        }

        /* Bit flips: never a crash; inside the LZ4 data of a chunk (which has a content checksum)
         * always an error. */
        size_t chunk_lo[2] = { 0 }, chunk_hi[2] = { 0 }, n_chunks = 0;
        if (rsd_bag_open(path, &b, err, sizeof(err)) == 0) {
                for (size_t k = 0; k < rsd_bag_n_chunks(b) && k < 2; k++) {
                        size_t p = (size_t)rsd_bag_chunk_at(b, k)->pos;
                        uint32_t hl = orig[p] | orig[p + 1] << 8 | orig[p + 2] << 16 | (uint32_t)orig[p + 3] << 24;
                        size_t dp = p + 4 + hl;
                        uint32_t dl = orig[dp] | orig[dp + 1] << 8 | orig[dp + 2] << 16 | (uint32_t)orig[dp + 3] << 24;
                        chunk_lo[n_chunks] = dp + 4;
                        chunk_hi[n_chunks] = dp + 4 + dl;
                        n_chunks++;
                }
                rsd_bag_close(b);
        }
        CHECK(n_chunks == 2, "found the chunks' data");
        /* A flip in LZ4 data can leave the output unchanged (a match offset into a run of
         * equal bytes): then the content checksum rightly passes. So inside compressed data the
         * rule is: an error, or exactly the original frames. */
        rsd_rs_recording *orig_rec = NULL;
        CHECK(rsd_realsense_bag_read_buffer(orig, len, "orig.bag", NULL, &orig_rec, err, sizeof(err)) == 0,
              "read the original: %s", err);
        size_t n_flip = 0, n_flip_err = 0, n_in_chunk = 0, n_in_chunk_err = 0, n_harmless = 0;
        for (int i = 0; i < 400 * FUZZ_SCALE; i++) {
                size_t off;
                /* Half in the record headers and index (the first 4200 bytes, around the chunk
                 * headers, the index section), half anywhere. */
                double u = rsd_rng_uniform(&rng);
                if (i % 4 == 0)
                        off = (size_t)(u * 4200);
                else if (i % 4 == 1)
                        off = (size_t)(len - 1 - u * (double)(len - chunk_hi[1]));
                else if (i % 4 == 2)
                        off = (size_t)(chunk_lo[1] - 120 + u * 240);
                else
                        off = (size_t)(u * (double)len);
                memcpy(buf, orig, len);
                buf[off] ^= (uint8_t)(1u << (rsd_rng_next(&rng) & 7));
                if (i % 10 == 0 && off + 3 < len) {   /* some multi-byte damage too */
                        buf[off + 1] ^= 0xff;
                        buf[off + 3] = 0x7f;
                }
                err[0] = 0;
                bool same = false;
                int r = read_cmp(buf, len, "flip.bag", err, sizeof(err), orig_rec, &same);
                n_flip++;
                n_flip_err += r < 0;
                CHECK(r == 0 || (r < 0 && strstr(err, "flip.bag")), "flip at %zu: %d \"%s\"", off, r, err);
                bool in_chunk = false;
                for (size_t k = 0; k < n_chunks; k++)
                        in_chunk |= off >= chunk_lo[k] && off + 4 <= chunk_hi[k];
                if (in_chunk) {
                        n_in_chunk++;
                        n_in_chunk_err += r < 0;
                        n_harmless += r == 0 && same;
                        CHECK(r < 0 || (orig_rec && same), "flip at %zu inside LZ4 data changed the frames unnoticed", off);
                }
        }
        printf("flips: %zu of %zu gave an error (%zu of %zu inside compressed data, %zu there left the "
               "output unchanged)\n", n_flip_err, n_flip, n_in_chunk_err, n_in_chunk, n_harmless);
        rsd_rs_recording_free(orig_rec);
        free(buf);
        free(orig);
}

/* The real recording rewritten with uncompressed chunks: the same content must come out, and
 * flips then reach the message deserializers instead of the LZ4 checksum. */
static void test_reencoded(const char *path) {
        char err[RSD_BAG_ERR_MAX] = "";
        rsd_bag *b = NULL;
        int r = rsd_bag_open(path, &b, err, sizeof(err));
        CHECK(r == 0, "open: %s", err);
        if (r < 0)
                return;
        synth *s = calloc(1, sizeof(*s));
        uint32_t map[128];
        memset(map, 0xff, sizeof(map));
        synth_begin(s);
        rsd_bag_message m;
        size_t n_msgs = 0;
        while ((r = rsd_bag_next(b, &m, err, sizeof(err))) > 0) {
                if (m.conn->id >= RSD_ARRAY_SIZE(map))
                        abort();
                if (map[m.conn->id] == UINT32_MAX)
                        map[m.conn->id] = synth_conn(s, m.conn->topic, m.conn->type);
                synth_msg(s, map[m.conn->id], m.time_ns, m.data, m.len);
                if (++n_msgs % 50 == 0)
                        synth_flush(s, "none");
        }
        synth_flush(s, "none");
        rsd_bag_close(b);
        bb *bag = synth_end(s);

        rsd_rs_recording *a = NULL, *c = NULL;
        r = rsd_realsense_bag_read(path, NULL, &a, err, sizeof(err));
        int r2 = rsd_realsense_bag_read_buffer(bag->p, bag->n, "plain.bag", NULL, &c, err, sizeof(err));
        CHECK(r == 0 && r2 == 0, "read both: %d %d %s", r, r2, err);
        if (r == 0 && r2 == 0) {
                bool same = a->depth.n_frames == c->depth.n_frames && c->color.n_frames == a->color.n_frames &&
                            !strcmp(a->serial, c->serial) && a->depth_scale == c->depth_scale &&
                            a->depth.intrinsics.fx == c->depth.intrinsics.fx;
                for (size_t f = 0; same && f < a->depth.n_frames; f++)
                        same = !memcmp(a->depth.frames[f].data, c->depth.frames[f].data, 640 * 480 * 2) &&
                               a->depth.frames[f].system_time_ms == c->depth.frames[f].system_time_ms;
                same = same && !memcmp(a->color.frames[0].data, c->color.frames[0].data, 640 * 480 * 3);
                CHECK(same, "uncompressed copy reads the same");
        }
        rsd_rs_recording_free(a);
        rsd_rs_recording_free(c);

        uint8_t *buf = malloc(bag->n);
        rsd_rng rng;
        rsd_rng_seed(&rng, 7);
        size_t n_err = 0, n_cut_ok = 0, n_cuts = 0;
        for (int i = 0; i < 300 * FUZZ_SCALE; i++) {
                memcpy(buf, bag->p, bag->n);
                /* Bias to the small messages in front of the images: headers, strings, lengths. */
                size_t off = i % 2 ? (size_t)(rsd_rng_uniform(&rng) * (double)bag->n)
                                   : 4096 + (size_t)(rsd_rng_uniform(&rng) * 30000);
                buf[off] ^= (uint8_t)(1u << (rsd_rng_next(&rng) & 7));
                if (i % 3 == 0 && off + 2 < bag->n)
                        buf[off + 2] = 0xff;   /* blow up a length */
                err[0] = 0;
                r = read_all(buf, bag->n, "plain.bag", err, sizeof(err));
                n_err += r < 0;
                CHECK(r == 0 || strstr(err, "plain.bag"), "flip at %zu: %d \"%s\"", off, r, err);
        }
        for (int i = 0; i < 60 * FUZZ_SCALE; i++) {
                size_t n = (size_t)(rsd_rng_uniform(&rng) * (double)bag->n);
                r = read_all(bag->p, n, "plain.bag", err, sizeof(err));
                n_cuts++;
                n_cut_ok += r < 0 && strstr(err, "truncated");
        }
        CHECK(n_cut_ok == n_cuts, "%zu of %zu cuts of the uncompressed copy failed cleanly", n_cut_ok, n_cuts);
        printf("uncompressed copy (%zu bytes): %zu of %d flips gave an error, %zu of %zu cuts failed cleanly\n",
               bag->n, n_err, 300 * FUZZ_SCALE, n_cut_ok, n_cuts);
        free(buf);
        bb_free(&s->out);
        free(s);
}

int main(int argc, char **argv) {
        const char *path = argc > 1 ? argv[1] : DEFAULT_BAG;

        if (access(path, R_OK) != 0) {
                fprintf(stderr, "test_rosbag: the RealSense recording %s is missing: %m\n", path);
                printf("test_rosbag: 0 passed, 1 failed\n");
                return 1;
        }
        test_real_container(path);
        test_real_recording(path);
        test_synthetic_ok();
        test_synthetic_errors();
        test_fuzz(path);
        test_reencoded(path);
        printf("test_rosbag: %d passed, %d failed\n", n_passed, n_failed);
        return n_failed ? 1 : 0;
}
