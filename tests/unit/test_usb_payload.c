/* UVC payload headers, Intel metadata, the frame assembler with every fault (ERR, missing
 * EOF, FID toggle mid-frame, short and long frames, garbage headers, bHeaderLength > len,
 * transfers shorter than the payload, metadata counter gaps), the emulated D435's own
 * payloads, and YUY2/UYVY to RGB. */
#include <errno.h>
#include <stdlib.h>
#include <string.h>

#include "check.h"
#include "common/util.h"
#include "d435_model.h"
#include "daemon/device/usb/uvc_payload.h"
#include "daemon/device/usb/uvc_probe.h"
#include "daemon/device/usb/yuy2.h"

#define FRAME 1000

typedef struct sink {
        int n;
        uint8_t last[FRAME];
        size_t last_len;
        uint64_t pts[64];
        uint32_t counter[64];
        uint64_t lost_before[64];
} sink;

static void on_frame(const rsd_uvc_frame_out *f, void *user) {
        sink *s = user;
        if (s->n < 64) {
                s->pts[s->n] = f->pts_us;
                s->counter[s->n] = f->meta.frame_counter;
                s->lost_before[s->n] = f->lost_before;
        }
        s->n++;
        s->last_len = f->len;
        memcpy(s->last, f->data, RSD_MIN(f->len, sizeof(s->last)));
}

static void put32(uint8_t *p, uint32_t v) {
        for (int i = 0; i < 4; i++)
                p[i] = (uint8_t) (v >> (8 * i));
}

/* A payload: header (PTS, SCR, optional capture-timing block) then n bytes of data. */
static size_t payload(uint8_t *out, uint8_t flags, uint32_t pts, int counter, const uint8_t *data, size_t n) {
        size_t h = 12;
        out[1] = (uint8_t) (flags | RSD_UVC_HDR_PTS | RSD_UVC_HDR_SCR | RSD_UVC_HDR_EOH);
        put32(out + 2, pts);
        put32(out + 6, pts * 3);
        out[10] = 0x34;
        out[11] = 0x12;
        if (counter >= 0) {
                uint8_t *b = out + 12;
                memset(b, 0, 40);
                put32(b, RSD_UVC_META_CAPTURE_TIMING);
                put32(b + 4, 40);
                put32(b + 16, (uint32_t) counter);
                put32(b + 20, pts);
                h += 40;
        }
        out[0] = (uint8_t) h;
        memcpy(out + h, data, n);
        return h + n;
}

static uint8_t img[4][FRAME];

static void fill_images(void) {
        for (int k = 0; k < 4; k++)
                for (int i = 0; i < FRAME; i++)
                        img[k][i] = (uint8_t) (i * 7 + k * 31);
}

static void test_parse(void) {
        uint8_t b[256];
        rsd_uvc_payload p;
        rsd_uvc_meta m;
        size_t n = payload(b, RSD_UVC_HDR_FID | RSD_UVC_HDR_EOF, 123456, 77, img[0], 10);

        CHECK_INT(rsd_uvc_payload_parse(b, n, &p), 0);
        CHECK(p.fid && p.eof && !p.err && p.eoh && p.has_pts && p.has_scr);
        CHECK_INT(p.pts, 123456);
        CHECK_INT(p.scr_stc, 123456 * 3);
        CHECK_INT(p.scr_sof, 0x1234);
        CHECK_INT(p.header_len, 52);
        CHECK_INT(p.meta_len, 40);
        CHECK_INT(p.data_len, 10);
        CHECK(memcmp(p.data, img[0], 10) == 0);
        CHECK_INT(rsd_uvc_meta_parse(p.meta, p.meta_len, &m), 0);
        CHECK(m.has_timing);
        CHECK_INT(m.frame_counter, 77);
        CHECK_INT(m.sensor_timestamp_us, 123456);

        /* faults */
        CHECK_INT(rsd_uvc_payload_parse(b, 1, &p), -EBADMSG);
        CHECK_INT(rsd_uvc_payload_parse(b, 51, &p), -EBADMSG);   /* bHeaderLength > len */
        b[0] = 1;
        CHECK_INT(rsd_uvc_payload_parse(b, n, &p), -EBADMSG);
        b[0] = 8;                                                /* too short for PTS + SCR */
        CHECK_INT(rsd_uvc_payload_parse(b, n, &p), -EBADMSG);
        b[0] = 2;
        b[1] = RSD_UVC_HDR_EOH;
        CHECK_INT(rsd_uvc_payload_parse(b, 2, &p), 0);           /* a bare header */
        CHECK_INT(p.data_len, 0);
        /* metadata: a block running past the end, a size < 8, trailing bytes */
        uint8_t md[24] = { 0 };
        put32(md, RSD_UVC_META_CAPTURE_TIMING);
        put32(md + 4, 40);
        CHECK_INT(rsd_uvc_meta_parse(md, sizeof(md), &m), -EBADMSG);
        put32(md + 4, 4);
        CHECK_INT(rsd_uvc_meta_parse(md, sizeof(md), &m), -EBADMSG);
        put32(md + 4, 20);
        put32(md + 16, 9);
        CHECK_INT(rsd_uvc_meta_parse(md, 20, &m), 0);
        CHECK(m.has_timing && m.frame_counter == 9);
        CHECK_INT(rsd_uvc_meta_parse(md, 23, &m), -EBADMSG);
}

typedef struct rig {
        rsd_uvc_assembler a;
        sink s;
        uint8_t buf[4 * FRAME];
        int fid;
} rig;

static void rig_init(rig *r, size_t xfer) {
        memset(&r->s, 0, sizeof(r->s));
        CHECK_INT(rsd_uvc_assembler_init(&r->a, FRAME, xfer, on_frame, &r->s), 0);
        r->fid = 0;
}

/* One whole frame as one payload, delivered in transfers of the assembler's xfer_size. */
static void send_split(rig *r, uint8_t flags, uint32_t pts, int counter, const uint8_t *data, size_t n) {
        size_t len = payload(r->buf, flags, pts, counter, data, n), x = r->a.xfer_size, off = 0;
        while (len - off >= x) {
                rsd_uvc_assembler_push(&r->a, r->buf + off, x);
                off += x;
        }
        rsd_uvc_assembler_push(&r->a, r->buf + off, len - off);   /* short or ZLP */
}

static void frame(rig *r, uint8_t extra, uint32_t pts, int counter, const uint8_t *data, size_t n) {
        send_split(r, (uint8_t) ((r->fid ? RSD_UVC_HDR_FID : 0) | RSD_UVC_HDR_EOF | extra), pts, counter, data, n);
        r->fid ^= 1;
}

static void test_assemble_good(void) {
        rig r;

        rig_init(&r, 4096);
        for (int k = 0; k < 3; k++)
                frame(&r, 0, 1000u * (uint32_t) k, k, img[k], FRAME);
        CHECK_INT(r.s.n, 3);
        CHECK(memcmp(r.s.last, img[2], FRAME) == 0);
        CHECK_INT(r.s.pts[1], 1000);
        CHECK_INT(r.a.stats.frames, 3);
        CHECK_INT(rsd_uvc_stats_dropped(&r.a.stats), 0);
        CHECK_INT(r.a.stats.lost, 0);
        rsd_uvc_assembler_done(&r.a);

        /* transfers shorter than the payload: 256-byte buffers, headerless tails; 1052 bytes
         * per payload = 4 full + 28, and with 1024 + 52 ... exact multiples end with a ZLP */
        rig_init(&r, 256);
        for (int k = 0; k < 3; k++)
                frame(&r, 0, 10, k, img[k], FRAME);
        CHECK_INT(r.s.n, 3);
        CHECK(memcmp(r.s.last, img[2], FRAME) == 0);
        rsd_uvc_assembler_done(&r.a);
        rig_init(&r, 263);                              /* 1052 = 4 x 263: a ZLP ends each */
        for (int k = 0; k < 3; k++)
                frame(&r, 0, 10, k, img[k], FRAME);
        CHECK_INT(r.s.n, 3);
        CHECK_INT(rsd_uvc_stats_dropped(&r.a.stats), 0);
        rsd_uvc_assembler_done(&r.a);

        /* multi-payload frames: 3 payloads, EOF on the last */
        rig_init(&r, 4096);
        for (int k = 0; k < 2; k++) {
                uint8_t fid = k & 1 ? RSD_UVC_HDR_FID : 0;
                send_split(&r, fid, 5, -1, img[k], 300);
                send_split(&r, fid, 5, -1, img[k] + 300, 300);
                send_split(&r, fid | RSD_UVC_HDR_EOF, 5, -1, img[k] + 600, 400);
        }
        CHECK_INT(r.s.n, 2);
        CHECK(memcmp(r.s.last, img[1], FRAME) == 0);
        CHECK_INT(r.a.stats.payloads, 6);
        rsd_uvc_assembler_done(&r.a);

        /* a device that never sets EOF: frames end at the FID toggle */
        rig_init(&r, 4096);
        for (int k = 0; k < 3; k++)
                send_split(&r, k & 1 ? RSD_UVC_HDR_FID : 0, 5, k, img[k], FRAME);
        CHECK_INT(r.s.n, 2);                            /* the third waits for the next toggle */
        CHECK(memcmp(r.s.last, img[1], FRAME) == 0);
        CHECK_INT(rsd_uvc_stats_dropped(&r.a.stats), 0);
        rsd_uvc_assembler_done(&r.a);
}

/* Payloads of exactly dwMaxPayloadTransferSize = the transfer size: each fills its transfer
 * with no short packet and ends all the same; a device may still send a ZLP after one. */
static void test_max_payload(void) {
        for (int zlp = 0; zlp < 2; zlp++) {
                rig r;
                uint8_t p[256];
                rig_init(&r, 256);
                rsd_uvc_assembler_set_max_payload(&r.a, 256);
                for (int k = 0; k < 3; k++) {
                        size_t off = 0;
                        while (off < FRAME) {
                                size_t n = RSD_MIN((size_t) FRAME - off, 256 - 12);
                                uint8_t fl = (uint8_t) ((k & 1 ? RSD_UVC_HDR_FID : 0) | (off + n == FRAME ? RSD_UVC_HDR_EOF : 0));
                                p[0] = 12;
                                p[1] = (uint8_t) (fl | RSD_UVC_HDR_PTS | RSD_UVC_HDR_SCR | RSD_UVC_HDR_EOH);
                                memset(p + 2, 0, 10);
                                memcpy(p + 12, img[k] + off, n);
                                rsd_uvc_assembler_push(&r.a, p, 12 + n);
                                if (zlp && 12 + n == 256)
                                        rsd_uvc_assembler_push(&r.a, p, 0);
                                off += n;
                        }
                }
                CHECK_INT(r.s.n, 3);
                CHECK(memcmp(r.s.last, img[2], FRAME) == 0);
                CHECK_INT(rsd_uvc_stats_dropped(&r.a.stats), 0);
                rsd_uvc_assembler_done(&r.a);
        }
}

static void test_assemble_faults(void) {
        rig r;
        uint8_t big[FRAME + 10];

        memset(big, 1, sizeof(big));
        rig_init(&r, 4096);
        frame(&r, 0, 0, 0, img[0], FRAME);
        frame(&r, RSD_UVC_HDR_ERR, 0, 1, img[1], FRAME);            /* ERR */
        frame(&r, 0, 0, 2, img[2], FRAME - 1);                      /* short, EOF */
        frame(&r, 0, 0, 3, big, sizeof(big));                       /* long */
        frame(&r, 0, 0, 4, img[3], FRAME);
        CHECK_INT(r.s.n, 2);
        CHECK(memcmp(r.s.last, img[3], FRAME) == 0);
        CHECK_INT(r.a.stats.drops[RSD_UVC_DROP_ERR], 1);
        CHECK_INT(r.a.stats.drops[RSD_UVC_DROP_SHORT], 1);
        CHECK_INT(r.a.stats.drops[RSD_UVC_DROP_LONG], 1);
        CHECK_INT(r.a.stats.lost, 0);

        /* FID toggle mid-frame: half a frame, then a new frame */
        send_split(&r, (uint8_t) (r.fid ? RSD_UVC_HDR_FID : 0), 0, 5, img[0], 500);
        r.fid ^= 1;
        frame(&r, 0, 0, 6, img[1], FRAME);
        CHECK_INT(r.a.stats.drops[RSD_UVC_DROP_FID_TOGGLE], 1);
        CHECK_INT(r.s.n, 3);

        /* missing EOF: a full frame without EOF, and the stream runs on with its FID */
        send_split(&r, (uint8_t) (r.fid ? RSD_UVC_HDR_FID : 0), 0, 7, img[2], FRAME);
        send_split(&r, (uint8_t) ((r.fid ? RSD_UVC_HDR_FID : 0) | RSD_UVC_HDR_EOF), 0, 8, img[2], FRAME);
        r.fid ^= 1;
        CHECK_INT(r.a.stats.drops[RSD_UVC_DROP_MISSING_EOF], 1);
        CHECK_INT(r.s.n, 3);

        /* garbage and a header longer than its transfer: the frame in progress is dropped */
        send_split(&r, (uint8_t) (r.fid ? RSD_UVC_HDR_FID : 0), 0, 9, img[0], 400);
        uint8_t g[16] = { 0xFF, 0x13, 1, 2, 3 };
        rsd_uvc_assembler_push(&r.a, g, sizeof(g));                 /* bHeaderLength 255 > 16 */
        send_split(&r, (uint8_t) ((r.fid ? RSD_UVC_HDR_FID : 0) | RSD_UVC_HDR_EOF), 0, 10, img[0] + 400, 600);
        r.fid ^= 1;
        CHECK_INT(r.a.stats.drops[RSD_UVC_DROP_BAD_HEADER], 1);
        uint8_t one = 0x01;
        rsd_uvc_assembler_push(&r.a, &one, 1);                      /* 1 byte: no header */
        CHECK_INT(r.a.stats.drops[RSD_UVC_DROP_BAD_HEADER], 2);
        frame(&r, 0, 0, 11, img[3], FRAME);
        CHECK_INT(r.s.n, 4);
        CHECK(memcmp(r.s.last, img[3], FRAME) == 0);

        /* counter gap: frames 12..14 never arrive */
        frame(&r, 0, 0, 15, img[0], FRAME);
        CHECK_INT(r.a.stats.lost, 3);
        CHECK_INT(r.s.n, 5);
        CHECK_INT(r.s.lost_before[4], 3);
        CHECK_INT(r.s.counter[4], 15);
        /* a reset of the counter is not a loss */
        frame(&r, 0, 0, 0, img[0], FRAME);
        CHECK_INT(r.a.stats.lost, 3);
        CHECK_INT(r.s.n, 6);

        /* nothing dropped was ever delivered: every delivered frame was whole */
        CHECK_INT(r.s.last_len, FRAME);
        rsd_uvc_assembler_done(&r.a);

        /* a short transfer that cuts a long payload: the tail is missing, EOF ends it short */
        rig_init(&r, 256);
        size_t len = payload(r.buf, RSD_UVC_HDR_EOF, 0, -1, img[0], FRAME);
        rsd_uvc_assembler_push(&r.a, r.buf, 256);
        rsd_uvc_assembler_push(&r.a, r.buf + 256, 100);             /* ends the payload early */
        CHECK_INT(r.a.stats.drops[RSD_UVC_DROP_SHORT], 1);
        (void) len;
        /* an overflowing tail: more bytes than the frame holds */
        rsd_uvc_assembler_reset(&r.a);
        len = payload(r.buf, RSD_UVC_HDR_FID | RSD_UVC_HDR_EOF, 0, -1, img[0], FRAME);
        for (size_t off = 0; off < len + 256; off += 256)
                rsd_uvc_assembler_push(&r.a, r.buf + RSD_MIN(off, len - 256), 256);
        rsd_uvc_assembler_push(&r.a, r.buf, 0);
        CHECK_INT(r.a.stats.drops[RSD_UVC_DROP_LONG], 1);
        CHECK_INT(r.s.n, 0);
        rsd_uvc_assembler_done(&r.a);
        CHECK_INT(rsd_uvc_assembler_init(&r.a, 0, 1, on_frame, NULL), -EINVAL);
}

/* Random transfers of garbage and truncated payloads: never a crash, never a wrong-sized
 * frame. */
static void test_fuzz(void) {
        rig r;
        rsd_rng rng;
        uint8_t b[600];

        rsd_rng_seed(&rng, 3);
        rig_init(&r, 512);
        for (int it = 0; it < 20000; it++) {
                size_t n = rsd_rng_next(&rng) % (sizeof(b) + 1);
                for (size_t i = 0; i < n; i++)
                        b[i] = (uint8_t) rsd_rng_next(&rng);
                if (n && rsd_rng_next(&rng) % 2)
                        b[0] = (uint8_t) (2 + rsd_rng_next(&rng) % 60);
                rsd_uvc_assembler_push(&r.a, b, RSD_MIN(n, 512));
        }
        CHECK(r.s.n == 0 || r.s.last_len == FRAME);
        rsd_uvc_assembler_done(&r.a);
}

/* The emulated D435's real payloads, committed through its probe/commit: whole frames,
 * and the faults it injects counted by the matching reason. */
static void test_model(void) {
        rsd_d435_model_opts o = { 0 };
        rsd_d435_model *m;
        uint8_t pb[48];
        rsd_uvc_probe p, got;
        const rsd_d435_mode *modes;
        int def;

        CHECK_INT(rsd_d435_model_new(&o, &m), 0);
        rsd_d435_modes(&o, RSD_D435_DEPTH, &modes, &def);
        /* 424x240 keeps the test fast; find its frame index */
        int idx = -1;
        for (int i = 0; i < 16; i++)
                if (modes[i].width == 424 && modes[i].height == 240) {
                        idx = i + 1;
                        break;
                }
        CHECK(idx > 0);
        rsd_uvc_probe_request(1, (uint8_t) idx, 333333, &p);
        rsd_uvc_probe_encode(&p, 0x0150, pb, sizeof(pb));
        CHECK_INT(rsd_d435_model_control(m, 0x21, 0x01, 0x0100, 1, pb, 48), 48);
        CHECK_INT(rsd_d435_model_control(m, 0xA1, 0x81, 0x0100, 1, pb, 48), 48);
        CHECK_INT(rsd_uvc_probe_decode(pb, 48, 0x0150, &got), 0);
        CHECK_INT(rsd_uvc_probe_check(&p, &got, 424 * 240 * 2), 0);
        CHECK_INT(rsd_d435_model_control(m, 0x21, 0x01, 0x0200, 1, pb, 48), 48);
        CHECK(rsd_d435_model_committed(m, RSD_D435_DEPTH));

        size_t xfer = (got.max_payload_transfer_size + 1023) / 1024 * 1024;
        uint8_t *buf = malloc(xfer);
        sink *s = calloc(1, sizeof(*s));
        rsd_uvc_assembler a;
        CHECK_INT(rsd_uvc_assembler_init(&a, got.max_video_frame_size, xfer, on_frame, s), 0);
        rsd_d435_model_fault(m, RSD_D435_DEPTH, RSD_D435_FAULT_ERR, 1);
        int sent = 0;
        uint64_t t = 0;
        for (int k = 0; k < 40; k++, t += 33333) {
                if (k == 10)
                        rsd_d435_model_fault(m, RSD_D435_DEPTH, RSD_D435_FAULT_SHORT, 1);
                if (k == 20)
                        rsd_d435_model_fault(m, RSD_D435_DEPTH, RSD_D435_FAULT_FID, 1);
                if (k == 30)
                        rsd_d435_model_fault(m, RSD_D435_DEPTH, RSD_D435_FAULT_NOEOF, 1);
                int n = rsd_d435_model_payload(m, RSD_D435_DEPTH, t, buf, xfer);
                CHECK(n > 0);
                if (n <= 0)
                        break;
                sent++;
                rsd_uvc_assembler_push(&a, buf, (size_t) n);
        }
        rsd_d435_stats st;
        rsd_d435_model_get_stats(m, RSD_D435_DEPTH, &st);
        CHECK_INT(a.stats.drops[RSD_UVC_DROP_ERR], 1);
        /* the FID fault's two halves: the first ends by the toggle, the second by EOF, short */
        CHECK_INT(a.stats.drops[RSD_UVC_DROP_SHORT], 2);
        CHECK_INT(a.stats.drops[RSD_UVC_DROP_FID_TOGGLE], 1);
        CHECK(a.stats.drops[RSD_UVC_DROP_MISSING_EOF] + a.stats.drops[RSD_UVC_DROP_LONG] >= 1);
        CHECK(s->n >= 30);
        CHECK_INT(s->last_len, 424 * 240 * 2);
        CHECK_INT(a.stats.lost, 0);
        /* delivered frames have increasing counters and timestamps */
        for (int i = 1; i < s->n && i < 64; i++) {
                CHECK(s->counter[i] > s->counter[i - 1]);
                CHECK(s->pts[i] > s->pts[i - 1]);
        }
        rsd_uvc_assembler_done(&a);
        free(buf);
        free(s);
        rsd_d435_model_free(m);
}

static void test_yuy2(void) {
        /* black, white, and BT.601 limited-range red (Y 81, U 90, V 240) */
        uint8_t yuy2[12] = { 16, 128, 235, 128, 81, 90, 81, 240 };
        uint8_t rgb[12];

        rsd_yuy2_to_rgb8(yuy2, 8, rgb, 12, 4, 1);
        CHECK(rgb[0] == 0 && rgb[1] == 0 && rgb[2] == 0);
        CHECK(rgb[3] == 255 && rgb[4] == 255 && rgb[5] == 255);
        CHECK(rgb[6] >= 250 && rgb[7] <= 3 && rgb[8] <= 3);
        uint8_t uyvy[8] = { 128, 16, 128, 235, 90, 81, 240, 81 };
        uint8_t rgb2[12];
        rsd_uyvy_to_rgb8(uyvy, 8, rgb2, 12, 4, 1);
        CHECK(memcmp(rgb, rgb2, 12) == 0);
}

/* The table-driven conversion against the formula, for every (Y, U, V). */
static uint8_t ref_clamp(int v) {
        return (uint8_t) (v < 0 ? 0 : v > 255 ? 255 : v);
}

static void test_yuy2_exhaustive(void) {
        uint8_t src[256 * 2 * 2], dst[256 * 2 * 3];
        int bad = 0;

        for (int u = 0; u < 256; u++)
                for (int v = 0; v < 256; v++) {
                        for (int y = 0; y < 256; y++) {
                                uint8_t *p = src + 4 * y;
                                p[0] = (uint8_t) y, p[1] = (uint8_t) u, p[2] = (uint8_t) (255 - y), p[3] = (uint8_t) v;
                        }
                        rsd_yuy2_to_rgb8(src, sizeof(src), dst, sizeof(dst), 512, 1);
                        for (int k = 0; k < 512; k++) {
                                int y = k & 1 ? 255 - (k >> 1) : k >> 1, c = 298 * (y - 16) + 128;
                                int d = u - 128, e = v - 128;
                                const uint8_t *o = dst + 3 * k;
                                bad += o[0] != ref_clamp((c + 409 * e) >> 8) || o[1] != ref_clamp((c - 100 * d - 208 * e) >> 8) ||
                                       o[2] != ref_clamp((c + 516 * d) >> 8);
                        }
                }
        CHECK_INT(bad, 0);
}

int main(void) {
        fill_images();
        test_yuy2_exhaustive();
        test_parse();
        test_assemble_good();
        test_max_payload();
        test_assemble_faults();
        test_fuzz();
        test_model();
        test_yuy2();
        return check_report("usb_payload");
}
