/* The UVC descriptor parser (daemon/device/usb/uvc_desc.c) and the D4xx table, on the
 * emulated D435's descriptor set (tests/usbemu/d435_model.c, built from the documented
 * layout) in its variants, truncated and mutated copies, and hand-made fault cases; and
 * the probe/commit codec. */
#include <errno.h>
#include <stdlib.h>
#include <string.h>

#include "check.h"
#include "common/util.h"
#include "d435_model.h"
#include "daemon/device/usb/d4xx.h"
#include "daemon/device/usb/hwmon.h"
#include "daemon/device/usb/uvc_desc.h"
#include "daemon/device/usb/uvc_probe.h"

static uint8_t cfg[8192];

static int build(const rsd_d435_model_opts *o) {
        int n = rsd_d435_config_descriptor(o, cfg, sizeof(cfg));
        CHECK(n > 9);
        return n;
}

/* The model's declared modes of a stream, flattened like rsd_uvc_format_modes. */
static int model_modes(const rsd_d435_model_opts *o, rsd_d435_stream s, rsd_camera_mode *out, int max) {
        const rsd_d435_mode *m;
        int n = rsd_d435_modes(o, s, &m, NULL), k = 0;
        for (int i = 0; i < n; i++)
                for (int j = 0; j < m[i].n_fps && k < max; j++)
                        out[k++] = (rsd_camera_mode) { m[i].width, m[i].height, m[i].fps[j] };
        return k;
}

static void check_modes(const rsd_d435_model_opts *o, const rsd_uvc_format *f, rsd_d435_stream s) {
        rsd_camera_mode got[256], want[256];
        int ng = rsd_uvc_format_modes(f, got, RSD_ARRAY_SIZE(got));
        int nw = model_modes(o, s, want, RSD_ARRAY_SIZE(want));
        CHECK(nw > 0);
        CHECK_INT(ng, nw);
        for (int i = 0; i < ng && i < nw; i++)
                CHECK(rsd_camera_mode_equal(&got[i], &want[i]));
        /* counting without a buffer gives the same number */
        CHECK_INT(rsd_uvc_format_modes(f, NULL, 0), ng);
}

static void test_d435(const rsd_d435_model_opts *o) {
        rsd_uvc_config *c = calloc(1, sizeof(*c));
        const rsd_uvc_format *fd = NULL, *fi = NULL, *fc = NULL;
        const rsd_uvc_vs *vd, *vi, *vc;
        const rsd_uvc_vc *xvc = NULL;
        int n = build(o);
        uint16_t bcd = o->bcd_uvc ? o->bcd_uvc : 0x0150;

        CHECK_INT(rsd_uvc_parse_config(cfg, (size_t) n, c), 0);
        CHECK_INT(c->n_interfaces, 5);
        CHECK_INT(c->n_vc, 2);
        CHECK_INT(c->n_vs, 3);
        CHECK_INT(c->vc[0].interface, 0);
        CHECK_INT(c->vc[1].interface, 3);
        CHECK_INT(c->vc[0].bcd_uvc, bcd);
        CHECK_INT(c->vc[0].iad_first, 0);
        CHECK_INT(c->vc[0].iad_count, 3);
        CHECK_INT(c->vc[1].iad_first, 3);
        CHECK_INT(c->vc[1].iad_count, 2);

        const rsd_uvc_unit *xu = rsd_uvc_find_xu(c, rsd_hwmon_xu_guid, &xvc);
        CHECK(xu != NULL);
        if (xu) {
                CHECK_INT(xu->id, 3);
                CHECK(xvc == &c->vc[0]);
        }
        CHECK(rsd_uvc_find_unit(&c->vc[0], 0x05) != NULL);   /* processing unit (gain) */

        vd = rsd_uvc_find_stream(c, RSD_UVC_PIX_Z16, &fd);
        vi = rsd_uvc_find_stream(c, RSD_UVC_PIX_Y8, &fi);
        vc = rsd_uvc_find_stream(c, RSD_UVC_PIX_YUY2, &fc);
        CHECK(vd && vi && vc);
        if (!vd || !vi || !vc) {
                free(c);
                return;
        }
        CHECK_INT(vd->interface, 1);
        CHECK_INT(vd->endpoint, 0x82);
        CHECK_INT(vd->vc, 0);
        CHECK(vd->bulk);
        CHECK_INT(vd->max_packet, o->usb2 ? 512 : 1024);
        CHECK_INT(vd->max_burst, o->usb2 ? 0 : 15);
        CHECK_INT(fd->subtype, 0x10);                /* frame-based */
        CHECK_INT(fd->guid[0], o->mainline_z16_guid ? 'Z' : 0x50);
        CHECK_INT(vi->interface, 2);
        CHECK_INT(vi->endpoint, 0x83);
        CHECK_INT(fi->subtype, 0x10);
        CHECK_INT(vc->interface, 4);
        CHECK_INT(vc->endpoint, 0x84);
        CHECK_INT(vc->vc, 1);
        CHECK_INT(fc->subtype, 0x04);                /* uncompressed */
        for (unsigned i = 0; i < fd->n_frames; i++)
                CHECK_INT(fd->frames[i].bytes_per_line, fd->frames[i].width * 2u);
        check_modes(o, fd, RSD_D435_DEPTH);
        check_modes(o, fi, RSD_D435_IR);
        check_modes(o, fc, RSD_D435_COLOR);

        /* USB2's reduced table has no 848x480 */
        const rsd_uvc_frame *f848 = rsd_uvc_format_find_frame(fd, 848, 480);
        CHECK(o->usb2 ? f848 == NULL : f848 != NULL);
        if (f848) {
                uint32_t iv = 0;
                CHECK(rsd_uvc_frame_has_fps(f848, 30, &iv));
                CHECK_INT(iv, 333333);
                CHECK(!rsd_uvc_frame_has_fps(f848, 31, NULL));
        }
        free(c);
}

static void test_device_descriptor(void) {
        uint8_t d[18];
        rsd_d435_model_opts o = { 0 };

        CHECK_INT(rsd_d435_device_descriptor(&o, d, sizeof(d)), 18);
        uint16_t bcd = (uint16_t) (d[2] | d[3] << 8);
        CHECK(rsd_d4xx_bcd_is_usb3(bcd));
        const rsd_d4xx_model *m = rsd_d4xx_lookup((uint16_t) (d[8] | d[9] << 8), (uint16_t) (d[10] | d[11] << 8));
        CHECK(m && strcmp(m->name, "D435") == 0);
        o.usb2 = true;
        o.pid = 0x0AD3;
        CHECK_INT(rsd_d435_device_descriptor(&o, d, sizeof(d)), 18);
        bcd = (uint16_t) (d[2] | d[3] << 8);
        CHECK_INT(bcd, 0x0210);
        CHECK(!rsd_d4xx_bcd_is_usb3(bcd));
        m = rsd_d4xx_lookup(0x8086, (uint16_t) (d[10] | d[11] << 8));
        CHECK(m && strcmp(m->name, "D415") == 0);
}

static void test_d4xx_table(void) {
        const uint16_t *pids;
        rsd_intrinsics in;
        int n = rsd_d4xx_pids(&pids);

        CHECK_INT(n, 4);
        for (int i = 0; i < n; i++)
                CHECK(rsd_d4xx_lookup(0x8086, pids[i]) != NULL);
        CHECK(rsd_d4xx_lookup(0x8087, 0x0B07) == NULL);
        CHECK(rsd_d4xx_lookup(0x8086, 0x0ADB) == NULL);   /* DFU: not a camera */
        CHECK(rsd_d4xx_bcd_is_usb3(0x0300) && rsd_d4xx_bcd_is_usb3(0x0320));
        CHECK(!rsd_d4xx_bcd_is_usb3(0x0200) && !rsd_d4xx_bcd_is_usb3(0x0201));
        const rsd_d4xx_model *m = rsd_d4xx_lookup(0x8086, 0x0B07);
        CHECK_INT(rsd_d4xx_default_intrinsics(m, 848, 480, &in), 0);
        CHECK(in.fx > 400 && in.fx < 450 && in.width == 848);
        CHECK(in.cx > 420 && in.cx < 428 && in.cy > 236 && in.cy < 244);
        CHECK_INT(rsd_d4xx_default_intrinsics(m, 0, 480, &in), -EINVAL);
}

static void test_guids(void) {
        uint8_t g[16] = { 0x50, 0, 0, 0, 0x00, 0x00, 0x10, 0x00, 0x80, 0x00, 0x00, 0xAA, 0x00, 0x38, 0x9B, 0x71 };

        CHECK_INT(rsd_uvc_guid_pixfmt(g), RSD_UVC_PIX_Z16);
        memcpy(g, "Z16 ", 4);
        CHECK_INT(rsd_uvc_guid_pixfmt(g), RSD_UVC_PIX_Z16);
        memcpy(g, "\x32\0\0\0", 4);
        CHECK_INT(rsd_uvc_guid_pixfmt(g), RSD_UVC_PIX_Y8);
        memcpy(g, "Y8  ", 4);
        CHECK_INT(rsd_uvc_guid_pixfmt(g), RSD_UVC_PIX_Y8);
        memcpy(g, "YUY2", 4);
        CHECK_INT(rsd_uvc_guid_pixfmt(g), RSD_UVC_PIX_YUY2);
        memcpy(g, "UYVY", 4);
        CHECK_INT(rsd_uvc_guid_pixfmt(g), RSD_UVC_PIX_UYVY);
        memcpy(g, "Y12I", 4);
        CHECK_INT(rsd_uvc_guid_pixfmt(g), RSD_UVC_PIX_OTHER);
        memcpy(g, "ABCD", 4);
        CHECK_INT(rsd_uvc_guid_pixfmt(g), RSD_UVC_PIX_UNKNOWN);
        memcpy(g, "YUY2", 4);
        g[15] = 0;                                  /* not the fourcc GUID tail */
        CHECK_INT(rsd_uvc_guid_pixfmt(g), RSD_UVC_PIX_UNKNOWN);
        CHECK_INT(rsd_uvc_interval_fps(333333), 30);
        CHECK_INT(rsd_uvc_interval_fps(333334), 30);
        CHECK_INT(rsd_uvc_interval_fps(1666666), 6);
        CHECK_INT(rsd_uvc_interval_fps(400000), 25);
        CHECK_INT(rsd_uvc_interval_fps(350000), 0);   /* 28.57 fps: not integral */
        CHECK_INT(rsd_uvc_interval_fps(0), 0);
}

/* Every truncation: with the original wTotalLength it is always -EBADMSG; with a patched
 * one the parse may succeed (a cut at an interface boundary) but never reads out of
 * bounds (ASan checks the exact-size heap copies). */
static void test_truncated(void) {
        rsd_d435_model_opts o = { 0 };
        rsd_uvc_config *c = calloc(1, sizeof(*c));
        int n = build(&o), ok = 0;

        for (int len = 0; len < n; len++) {
                uint8_t *b = malloc((size_t) len + 1);
                memcpy(b, cfg, (size_t) len);
                CHECK_INT(rsd_uvc_parse_config(b, (size_t) len, c), -EBADMSG);
                if (len >= 4) {
                        b[2] = (uint8_t) len;
                        b[3] = (uint8_t) (len >> 8);
                        int r = rsd_uvc_parse_config(b, (size_t) len, c);
                        CHECK(r == 0 || r == -EBADMSG);
                        ok += r == 0;
                }
                free(b);
        }
        CHECK(ok < n / 4);     /* most cuts are caught */
        free(c);
}

static void test_mutated(void) {
        rsd_d435_model_opts o = { 0 };
        rsd_uvc_config *c = calloc(1, sizeof(*c));
        int n = build(&o);
        uint8_t *b = malloc((size_t) n);
        rsd_rng rng;

        rsd_rng_seed(&rng, 7);
        for (int it = 0; it < 3000; it++) {
                memcpy(b, cfg, (size_t) n);
                for (int k = 0; k < 1 + it % 4; k++)
                        b[rsd_rng_next(&rng) % (uint64_t) n] = (uint8_t) rsd_rng_next(&rng);
                int r = rsd_uvc_parse_config(b, (size_t) n, c);
                CHECK(r == 0 || r == -EBADMSG || r == -E2BIG);
        }
        free(b);
        free(c);
}

/* Hand-made faults at known places. */
static int find_desc(const uint8_t *b, int n, uint8_t type, uint8_t subtype, int nth) {
        for (int off = b[0]; off + 2 < n && b[off] >= 2; off += b[off])
                if (b[off + 1] == type && (type != 0x24 || b[off + 2] == subtype) && nth-- == 0)
                        return off;
        return -1;
}

static void test_faults(void) {
        rsd_d435_model_opts o = { 0 };
        rsd_uvc_config *c = calloc(1, sizeof(*c));
        int n = build(&o), off;
        uint8_t *b = malloc((size_t) n);

        /* bLength 0 */
        memcpy(b, cfg, (size_t) n);
        b[9] = 0;
        CHECK_INT(rsd_uvc_parse_config(b, (size_t) n, c), -EBADMSG);
        /* a frame-based frame claiming more intervals than it holds */
        memcpy(b, cfg, (size_t) n);
        off = find_desc(b, n, 0x24, 0x11, 0);
        CHECK(off > 0);
        if (off > 0) {
                b[off + 21] = 40;
                CHECK_INT(rsd_uvc_parse_config(b, (size_t) n, c), -EBADMSG);
        }
        /* a format declaring one frame more than follows */
        memcpy(b, cfg, (size_t) n);
        off = find_desc(b, n, 0x24, 0x10, 0);
        if (off > 0) {
                b[off + 4]++;
                CHECK_INT(rsd_uvc_parse_config(b, (size_t) n, c), -EBADMSG);
        }
        /* an input header declaring an extra format */
        memcpy(b, cfg, (size_t) n);
        off = find_desc(b, n, 0x24, 0x01, 1);       /* 0: the VC header, 1: the first VS header */
        if (off > 0) {
                CHECK_INT(b[off + 3], 1);
                b[off + 3] = 2;
                CHECK_INT(rsd_uvc_parse_config(b, (size_t) n, c), -EBADMSG);
        }
        /* wTotalLength beyond the buffer */
        memcpy(b, cfg, (size_t) n);
        b[2] = (uint8_t) (n + 1);
        b[3] = (uint8_t) ((n + 1) >> 8);
        CHECK_INT(rsd_uvc_parse_config(b, (size_t) n, c), -EBADMSG);
        /* not a configuration descriptor */
        memcpy(b, cfg, (size_t) n);
        b[1] = 1;
        CHECK_INT(rsd_uvc_parse_config(b, (size_t) n, c), -EBADMSG);
        CHECK_INT(rsd_uvc_parse_config(NULL, 0, c), -EINVAL);
        free(b);
        free(c);
}

static void test_continuous(void) {
        rsd_uvc_format f = { .index = 1, .n_frames = 1, .pixfmt = RSD_UVC_PIX_Z16 };
        rsd_camera_mode m[16];

        f.frames[0] = (rsd_uvc_frame) { .index = 1, .width = 640, .height = 480, .continuous = true,
                                        .min_interval = 333333, .max_interval = 1666666, .step = 1 };
        int n = rsd_uvc_format_modes(&f, m, RSD_ARRAY_SIZE(m));
        CHECK_INT(n, 3);                          /* 30, 15, 6 */
        CHECK(n >= 1 && m[0].fps == 30);
        CHECK(!rsd_uvc_frame_has_fps(&f.frames[0], 60, NULL));
}

static void test_probe(void) {
        rsd_uvc_probe p, q;
        uint8_t b[RSD_UVC_PROBE_MAX];

        CHECK_INT(rsd_uvc_probe_size(0x0100), 26);
        CHECK_INT(rsd_uvc_probe_size(0x0110), 34);
        CHECK_INT(rsd_uvc_probe_size(0x0150), 48);
        rsd_uvc_probe_request(1, 4, 333333, &p);
        CHECK_INT(rsd_uvc_probe_encode(&p, 0x0150, b, sizeof(b)), 48);
        CHECK_INT(b[0], 1);
        CHECK_INT(b[2], 1);
        CHECK_INT(b[3], 4);
        CHECK_INT(b[4] | b[5] << 8 | b[6] << 16 | b[7] << 24, 333333);
        for (int i = 18; i < 26; i++)
                CHECK_INT(b[i], 0);                  /* both sizes 0: the device fills them */
        CHECK_INT(rsd_uvc_probe_encode(&p, 0x0110, b, 33), -ENOBUFS);
        uint16_t bcds[] = { 0x0100, 0x0110, 0x0150 };
        for (int k = 0; k < 3; k++) {
                size_t sz = rsd_uvc_probe_size(bcds[k]);
                p.max_video_frame_size = 814080;
                p.max_payload_transfer_size = 814192;
                p.clock_frequency = 1000000;
                p.bit_depth_luma = 8;
                p.layout_per_stream[3] = 0x1234;
                CHECK_INT(rsd_uvc_probe_encode(&p, bcds[k], b, sizeof(b)), (int) sz);
                CHECK_INT(rsd_uvc_probe_decode(b, sz, bcds[k], &q), 0);
                CHECK_INT(q.max_video_frame_size, 814080);
                CHECK_INT(q.max_payload_transfer_size, 814192);
                CHECK_INT(q.clock_frequency, sz >= 34 ? 1000000 : 0);
                CHECK_INT(q.layout_per_stream[3], sz >= 48 ? 0x1234 : 0);
                CHECK_INT(rsd_uvc_probe_decode(b, sz - 1, bcds[k], &q), -EBADMSG);
        }
        rsd_uvc_probe_request(1, 4, 333333, &p);
        q = p;
        q.max_video_frame_size = 814080;
        q.max_payload_transfer_size = 814192;
        CHECK_INT(rsd_uvc_probe_check(&p, &q, 814080), 0);
        CHECK_INT(rsd_uvc_probe_check(&p, &q, 814082), -EPROTO);
        q.frame_interval = 666666;
        CHECK_INT(rsd_uvc_probe_check(&p, &q, 814080), -EPROTO);
        q.frame_interval = 333333;
        q.max_payload_transfer_size = 0;
        CHECK_INT(rsd_uvc_probe_check(&p, &q, 814080), -EBADMSG);
}

int main(void) {
        test_d435(&(rsd_d435_model_opts) { 0 });
        test_d435(&(rsd_d435_model_opts) { .mainline_z16_guid = true });
        test_d435(&(rsd_d435_model_opts) { .usb2 = true });
        test_d435(&(rsd_d435_model_opts) { .pid = 0x0AD3 });
        test_d435(&(rsd_d435_model_opts) { .bcd_uvc = 0x0110 });
        test_d435(&(rsd_d435_model_opts) { .bcd_uvc = 0x0100, .usb2 = true });
        test_device_descriptor();
        test_d4xx_table();
        test_guids();
        test_truncated();
        test_mutated();
        test_faults();
        test_continuous();
        test_probe();
        return check_report("usb_desc");
}
