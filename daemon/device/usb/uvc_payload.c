/* Payload headers and frame assembly. See uvc_payload.h. */
#include "daemon/device/usb/uvc_payload.h"

#include <errno.h>
#include <stdlib.h>
#include <string.h>

static uint32_t le32(const uint8_t *p) {
        return (uint32_t) p[0] | (uint32_t) p[1] << 8 | (uint32_t) p[2] << 16 | (uint32_t) p[3] << 24;
}

int rsd_uvc_payload_parse(const uint8_t *buf, size_t len, rsd_uvc_payload *ret) {
        rsd_uvc_payload p = { 0 };
        size_t need = 2;

        if (!buf || len < 2)
                return -EBADMSG;
        p.header_len = buf[0];
        p.info = buf[1];
        if (p.header_len < 2 || p.header_len > len)
                return -EBADMSG;
        p.fid = p.info & RSD_UVC_HDR_FID;
        p.eof = p.info & RSD_UVC_HDR_EOF;
        p.err = p.info & RSD_UVC_HDR_ERR;
        p.eoh = p.info & RSD_UVC_HDR_EOH;
        p.has_pts = p.info & RSD_UVC_HDR_PTS;
        p.has_scr = p.info & RSD_UVC_HDR_SCR;
        if (p.has_pts)
                need += 4;
        if (p.has_scr)
                need += 6;
        if (p.header_len < need)
                return -EBADMSG;
        if (p.has_pts)
                p.pts = le32(buf + 2);
        if (p.has_scr) {
                const uint8_t *s = buf + 2 + (p.has_pts ? 4 : 0);
                p.scr_stc = le32(s);
                p.scr_sof = (uint16_t) (s[4] | s[5] << 8);
        }
        p.meta = buf + need;
        p.meta_len = p.header_len - need;
        p.data = buf + p.header_len;
        p.data_len = len - p.header_len;
        *ret = p;
        return 0;
}

int rsd_uvc_meta_parse(const uint8_t *p, size_t len, rsd_uvc_meta *ret) {
        rsd_uvc_meta m = { 0 };
        size_t off = 0;
        int r = 0;

        while (len - off >= 8) {
                uint32_t type = le32(p + off), size = le32(p + off + 4);
                const uint8_t *b = p + off;
                if (size < 8 || size > len - off) {
                        r = -EBADMSG;
                        break;
                }
                /* after {type, size}: u32 version, u32 flags, then the fields */
                if (type == RSD_UVC_META_CAPTURE_TIMING && size >= 36) {
                        m.has_timing = true;
                        m.frame_counter = le32(b + 16);
                        m.sensor_timestamp_us = le32(b + 20);
                        m.exposure_us = le32(b + 28);
                        m.frame_interval_us = le32(b + 32);
                } else if (type == RSD_UVC_META_CAPTURE_TIMING && size >= 20) {
                        m.has_timing = true;
                        m.frame_counter = le32(b + 16);
                } else if (type == RSD_UVC_META_DEPTH_CONTROL && size >= 28) {
                        m.has_depth_control = true;
                        m.gain = le32(b + 16);
                        m.manual_exposure_us = le32(b + 20);
                        m.laser_power = le32(b + 24);
                }
                off += size;
        }
        if (r == 0 && off != len)
                r = -EBADMSG;        /* 1..7 trailing bytes: not a block */
        *ret = m;
        return r;
}

const char *rsd_uvc_drop_to_string(rsd_uvc_drop d) {
        static const char *const names[_RSD_UVC_DROP_MAX] = {
                [RSD_UVC_DROP_ERR] = "err", [RSD_UVC_DROP_SHORT] = "short", [RSD_UVC_DROP_LONG] = "long",
                [RSD_UVC_DROP_BAD_HEADER] = "bad_header", [RSD_UVC_DROP_FID_TOGGLE] = "fid_toggle",
                [RSD_UVC_DROP_MISSING_EOF] = "missing_eof",
        };
        if ((int) d < 0 || d >= _RSD_UVC_DROP_MAX)
                return NULL;
        return names[d];
}

uint64_t rsd_uvc_stats_dropped(const rsd_uvc_stats *s) {
        uint64_t n = 0;
        for (int i = 0; i < _RSD_UVC_DROP_MAX; i++)
                n += s->drops[i];
        return n;
}

int rsd_uvc_assembler_init(rsd_uvc_assembler *a, uint32_t frame_size, size_t xfer_size,
                           rsd_uvc_frame_cb cb, void *user) {
        if (!a || frame_size == 0 || xfer_size == 0 || !cb)
                return -EINVAL;
        *a = (rsd_uvc_assembler) { .frame_size = frame_size, .xfer_size = xfer_size, .cb = cb, .user = user,
                                   .bad = -1 };
        a->buf = malloc(frame_size);
        if (!a->buf)
                return -ENOMEM;
        return 0;
}

void rsd_uvc_assembler_done(rsd_uvc_assembler *a) {
        if (!a)
                return;
        free(a->buf);
        a->buf = NULL;
}

void rsd_uvc_assembler_set_max_payload(rsd_uvc_assembler *a, size_t max_payload) {
        a->max_payload = max_payload;
}

/* Does the payload go on in the next transfer? Only after a transfer that filled its
 * buffer, and while the payload is below dwMaxPayloadTransferSize. */
static bool continues(const rsd_uvc_assembler *a, size_t len) {
        return len == a->xfer_size && (a->max_payload == 0 || a->pay_n < a->max_payload);
}

void rsd_uvc_assembler_reset(rsd_uvc_assembler *a) {
        a->in_frame = a->cont = a->eof_pending = false;
        a->n = a->pay_n = 0;
        a->bad = -1;
}

static void mark_bad(rsd_uvc_assembler *a, rsd_uvc_drop why) {
        if (a->bad < 0)
                a->bad = (int) why;
}

/* The counter of every payload seen (in a frame delivered or not): gaps are frames that
 * never arrived. The payloads of one frame repeat its counter. */
static void note_counter(rsd_uvc_assembler *a, const rsd_uvc_meta *m) {
        if (!m->has_timing)
                return;
        uint32_t c = m->frame_counter;
        if (a->have_counter && c == a->last_counter)
                return;
        if (a->have_counter && c > a->last_counter + 1u && c - a->last_counter < (1u << 20)) {
                a->stats.lost += c - a->last_counter - 1u;
                a->lost_pending += c - a->last_counter - 1u;
        }
        a->have_counter = true;
        a->last_counter = c;
}

static void finish(rsd_uvc_assembler *a, bool by_eof) {
        if (a->bad >= 0)
                a->stats.drops[a->bad]++;
        else if (a->n < a->frame_size)
                a->stats.drops[by_eof ? RSD_UVC_DROP_SHORT : RSD_UVC_DROP_FID_TOGGLE]++;
        else {
                rsd_uvc_frame_out f = {
                        .data = a->buf, .len = a->n, .has_pts = a->has_pts, .meta = a->meta,
                        .lost_before = a->lost_pending,
                };
                if (a->has_pts) {
                        /* the 32-bit µs PTS wraps every 71 minutes */
                        if (a->pts_started && a->pts < a->last_pts && a->last_pts - a->pts > (1u << 31))
                                a->pts_hi += 1ull << 32;
                        a->pts_started = true;
                        a->last_pts = a->pts;
                        f.pts_us = a->pts_hi + a->pts;
                }
                a->lost_pending = 0;
                a->stats.frames++;
                a->cb(&f, a->user);
        }
        a->in_frame = a->eof_pending = false;
        a->n = 0;
        a->bad = -1;
}

static void append(rsd_uvc_assembler *a, const uint8_t *d, size_t n) {
        if (n == 0)
                return;
        a->stats.bytes += n;
        if (a->bad >= 0)
                return;
        if (n > a->frame_size - a->n) {
                mark_bad(a, a->n == a->frame_size && a->eof_seen ? RSD_UVC_DROP_MISSING_EOF : RSD_UVC_DROP_LONG);
                return;
        }
        memcpy(a->buf + a->n, d, n);
        a->n += n;
}

void rsd_uvc_assembler_push(rsd_uvc_assembler *a, const uint8_t *data, size_t len) {
        rsd_uvc_payload p;
        rsd_uvc_meta m;

        a->stats.transfers++;
        if (a->cont) {
                /* the previous transfer filled its buffer: this is the payload's headerless
                 * tail, and a zero-length one (ZLP) only ends it */
                if (a->in_frame)
                        append(a, data, len);
                a->pay_n += len;
                a->cont = continues(a, len);
                if (!a->cont && a->eof_pending && a->in_frame)
                        finish(a, true);
                return;
        }
        if (len == 0)
                return;                      /* a stray ZLP */
        a->stats.payloads++;
        a->pay_n = len;
        if (rsd_uvc_payload_parse(data, len, &p) < 0) {
                /* the frame this belongs to cannot be known: drop the one in progress */
                if (a->in_frame)
                        mark_bad(a, RSD_UVC_DROP_BAD_HEADER);
                else {
                        a->stats.drops[RSD_UVC_DROP_BAD_HEADER]++;
                        a->fid = -1;
                }
                a->cont = continues(a, len);
                return;
        }
        if (a->in_frame && (int) p.fid != a->fid)
                finish(a, false);            /* the FID toggle ends the previous frame */
        if (!a->in_frame) {
                a->in_frame = true;
                a->fid = p.fid;
                a->n = 0;
                a->bad = -1;
                a->has_pts = p.has_pts;
                a->pts = p.pts;
                memset(&a->meta, 0, sizeof(a->meta));
        }
        if (p.meta_len) {
                if (rsd_uvc_meta_parse(p.meta, p.meta_len, &m) < 0)
                        a->stats.meta_bad++;
                else {
                        note_counter(a, &m);
                        if (!a->meta.has_timing && !a->meta.has_depth_control)
                                a->meta = m;     /* the frame's first */
                }
        }
        if (p.err)
                mark_bad(a, RSD_UVC_DROP_ERR);
        append(a, p.data, p.data_len);
        if (p.eof) {
                a->eof_pending = true;
                a->eof_seen = true;
        }
        a->cont = continues(a, len);
        if (!a->cont && a->eof_pending)
                finish(a, true);
}
