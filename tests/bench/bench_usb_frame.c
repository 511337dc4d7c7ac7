/* Benchmark of the USB camera's frame path on the host: payload-header parsing and frame
 * assembly (daemon/device/usb/uvc_payload.c) for depth and colour, and colour's YUY2 to
 * RGB8 conversion (yuy2.c), on payloads laid out as the D4xx sends them (one payload per
 * frame: a 12-byte header with PTS and SCR, Intel metadata, the frame; 8 distinct payloads
 * per stream, cycled, so the data is not cache-hot). Reports MB/s of
 * USB payload processed against the data rate of a mode (default the heaviest one rsd
 * offers: D415 depth 1280x720 Z16 + colour 1920x1080 YUY2 at 30 fps, 55.3 + 124.4 MB/s),
 * and the share of one core that rate costs. No USB, no loop: the code between a completed
 * transfer and on_frame.
 *
 * Usage: bench_usb_frame [--depth WxH] [--color WxH] [--fps F] [--frames N] [--xfer BYTES]
 *                        [--repeat R] [--json]
 * --xfer: transfer buffer size (default: a whole payload, rounded up to 1024 as the driver
 * does); smaller values split payloads into headerless tails. */
#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "bench_common.h"
#include "common/util.h"
#include "daemon/device/usb/uvc_payload.h"
#include "daemon/device/usb/yuy2.h"

#define META 100
#define NPAY 8

typedef struct sink {
        int w, h;
        uint8_t *rgb;
        bool color;
        uint64_t frames;
        uint64_t check;
} sink;

static void on_frame(const rsd_uvc_frame_out *f, void *user) {
        sink *s = user;
        if (s->color)
                rsd_yuy2_to_rgb8(f->data, (size_t) s->w * 2, s->rgb, (size_t) s->w * 3, s->w, s->h);
        s->check += f->data[f->len / 2];
        s->frames++;
}

static void put32(uint8_t *p, uint32_t v) {
        for (int i = 0; i < 4; i++)
                p[i] = (uint8_t) (v >> (8 * i));
}

/* One payload (header + metadata + frame) of frame k into out; returns its length. */
static size_t make_payload(uint8_t *out, const uint8_t *frame, size_t n, uint32_t k) {
        out[0] = 12 + META;
        out[1] = (uint8_t) ((k & 1) | RSD_UVC_HDR_EOF | RSD_UVC_HDR_PTS | RSD_UVC_HDR_SCR | RSD_UVC_HDR_EOH);
        put32(out + 2, k * 33333);
        put32(out + 6, k * 1000);
        out[10] = out[11] = 0;
        uint8_t *b = out + 12;
        memset(b, 0, META);
        put32(b, RSD_UVC_META_CAPTURE_TIMING);
        put32(b + 4, 40);
        put32(b + 16, k);
        put32(b + 40, RSD_UVC_META_DEPTH_CONTROL);
        put32(b + 44, META - 40);
        memcpy(out + 12 + META, frame, n);
        return 12 + META + n;
}

typedef struct stream {
        int w, h;
        size_t frame, xfer;
        uint8_t *pay[NPAY];         /* distinct payloads, cycled, so data comes from memory
                                     * (as after DMA) and not from a hot cache */
        size_t pay_len[NPAY];
        rsd_uvc_assembler as;
        sink s;
} stream;

static int stream_init(stream *st, int w, int h, bool color, size_t xfer) {
        rsd_rng rng;
        memset(st, 0, sizeof(*st));
        st->w = w;
        st->h = h;
        st->frame = (size_t) w * (size_t) h * 2;
        size_t pl = st->frame + 12 + META;
        st->xfer = xfer ? xfer : (pl + 1023) / 1024 * 1024;
        uint8_t *frame = malloc(st->frame);
        if (!frame)
                return -ENOMEM;
        rsd_rng_seed(&rng, (uint64_t) w * 7 + (uint64_t) color);
        for (size_t i = 0; i < st->frame; i += 8) {
                uint64_t v = rsd_rng_next(&rng);
                memcpy(frame + i, &v, st->frame - i < 8 ? st->frame - i : 8);
        }
        for (int k = 0; k < NPAY; k++) {
                frame[k % st->frame] ^= 0x5A;
                st->pay[k] = malloc(pl);
                if (!st->pay[k])
                        return -ENOMEM;
                st->pay_len[k] = make_payload(st->pay[k], frame, st->frame, (uint32_t) k);
        }
        free(frame);
        st->s = (sink) { .w = w, .h = h, .color = color };
        if (color) {
                st->s.rgb = malloc((size_t) w * (size_t) h * 3);
                if (!st->s.rgb)
                        return -ENOMEM;
        }
        return rsd_uvc_assembler_init(&st->as, (uint32_t) st->frame, st->xfer, on_frame, &st->s);
}

static void push_frame(stream *st, uint32_t k) {
        const uint8_t *p = st->pay[k % NPAY];
        size_t len = st->pay_len[k % NPAY], off = 0;
        while (len - off >= st->xfer) {
                rsd_uvc_assembler_push(&st->as, p + off, st->xfer);
                off += st->xfer;
        }
        rsd_uvc_assembler_push(&st->as, p + off, len - off);
}

static void stream_done(stream *st) {
        rsd_uvc_assembler_done(&st->as);
        for (int k = 0; k < NPAY; k++)
                free(st->pay[k]);
        free(st->s.rgb);
}

static int parse_wh(const char *s, int *w, int *h) {
        return sscanf(s, "%dx%d", w, h) == 2 && *w > 0 && *h > 0 && *w % 2 == 0 ? 0 : -EINVAL;
}

int main(int argc, char **argv) {
        int dw = 1280, dh = 720, cw = 1920, chh = 1080, fps = 30, frames = 60, repeat = 3;
        size_t xfer = 0;
        bool json = false;
        stream d, c;

        for (int i = 1; i < argc; i++) {
                const char *a = argv[i], *v = i + 1 < argc ? argv[i + 1] : NULL;
                if (!strcmp(a, "--json"))
                        json = true;
                else if (!strcmp(a, "--depth") && v && parse_wh(v, &dw, &dh) == 0)
                        i++;
                else if (!strcmp(a, "--color") && v && parse_wh(v, &cw, &chh) == 0)
                        i++;
                else if (!strcmp(a, "--fps") && v && (fps = atoi(v)) > 0)
                        i++;
                else if (!strcmp(a, "--frames") && v && (frames = atoi(v)) > 0)
                        i++;
                else if (!strcmp(a, "--repeat") && v && (repeat = atoi(v)) > 0)
                        i++;
                else if (!strcmp(a, "--xfer") && v && atol(v) >= 1024 && atol(v) % 512 == 0) {
                        xfer = (size_t) atol(v);
                        i++;
                } else {
                        fprintf(stderr, "usage: %s [--depth WxH] [--color WxH] [--fps F] [--frames N] [--xfer BYTES] "
                                        "[--repeat R] [--json]\n", argv[0]);
                        return 2;
                }
        }
        if (stream_init(&d, dw, dh, false, xfer) < 0 || stream_init(&c, cw, chh, true, xfer) < 0) {
                fprintf(stderr, "bench_usb_frame: out of memory\n");
                return 1;
        }
        double cores = bench_cores_free(20000000);
        double best_d = 1e30, best_c = 1e30, best_y = 1e30;
        for (int r = 0; r < repeat; r++) {
                double t0 = bench_now_s();
                for (int k = 0; k < frames; k++)
                        push_frame(&d, (uint32_t) k);
                double t1 = bench_now_s();
                c.s.color = false;                  /* assembly alone */
                for (int k = 0; k < frames; k++)
                        push_frame(&c, (uint32_t) k);
                double t2 = bench_now_s();
                c.s.color = true;                   /* assembly + conversion */
                for (int k = 0; k < frames; k++)
                        push_frame(&c, (uint32_t) k);
                double t3 = bench_now_s();
                best_d = t1 - t0 < best_d ? t1 - t0 : best_d;
                best_c = t2 - t1 < best_c ? t2 - t1 : best_c;
                best_y = t3 - t2 < best_y ? t3 - t2 : best_y;
        }
        uint64_t dropped = rsd_uvc_stats_dropped(&d.as.stats) + rsd_uvc_stats_dropped(&c.as.stats);
        double dmb = (double) d.pay_len[0] * frames / 1e6, cmb = (double) c.pay_len[0] * frames / 1e6;
        double d_rate = dmb / best_d, c_asm_rate = cmb / best_c, c_rate = cmb / best_y;
        double per_pair = (best_d + best_y) / frames;           /* s of CPU per depth+colour frame */
        double need = ((double) d.frame + (double) c.frame) * fps / 1e6;
        double total_rate = (dmb + cmb) / (best_d + best_y);
        double share = per_pair * fps;                           /* of one core */

        if (json)
                printf("{\"depth\":\"%dx%d\",\"color\":\"%dx%d\",\"fps\":%d,\"frames\":%d,\"xfer\":%zu,"
                       "\"depth_mb_s\":%.1f,\"color_assembly_mb_s\":%.1f,\"color_mb_s\":%.1f,\"total_mb_s\":%.1f,"
                       "\"required_mb_s\":%.1f,\"headroom\":%.2f,\"ms_per_frame_pair\":%.3f,\"core_share\":%.4f,"
                       "\"delivered\":%llu,\"dropped\":%llu,\"cores_free\":%.2f}\n",
                       dw, dh, cw, chh, fps, frames, d.xfer, d_rate, c_asm_rate, c_rate, total_rate, need,
                       total_rate / need, per_pair * 1e3, share,
                       (unsigned long long) (d.s.frames + c.s.frames), (unsigned long long) dropped, cores);
        else {
                printf("USB frame path, best of %d x %d frames, transfers of %zu bytes, about %.1f of 2 cores free\n",
                       repeat, frames, d.xfer, cores);
                printf("  depth %dx%d Z16 parse+assemble   %8.1f MB/s\n", dw, dh, d_rate);
                printf("  colour %dx%d YUY2 parse+assemble %8.1f MB/s\n", cw, chh, c_asm_rate);
                printf("  colour + YUY2->RGB8              %8.1f MB/s\n", c_rate);
                printf("  both streams                     %8.1f MB/s; the mode needs %.1f MB/s at %d fps (%.1fx headroom)\n",
                       total_rate, need, fps, total_rate / need);
                printf("  %.2f ms per depth+colour frame: %.1f%% of one core at %d fps\n", per_pair * 1e3, share * 100, fps);
        }
        stream_done(&d);
        stream_done(&c);
        return dropped ? 1 : 0;
}
