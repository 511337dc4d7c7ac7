/* Probe/commit control blocks. See uvc_probe.h; layout from UVC 1.5 Table 4-75. */
#include "daemon/device/usb/uvc_probe.h"

#include <errno.h>
#include <string.h>

static void put16(uint8_t *p, uint16_t v) {
        p[0] = (uint8_t) v;
        p[1] = (uint8_t) (v >> 8);
}

static void put32(uint8_t *p, uint32_t v) {
        for (int i = 0; i < 4; i++)
                p[i] = (uint8_t) (v >> (8 * i));
}

static uint16_t get16(const uint8_t *p) {
        return (uint16_t) (p[0] | p[1] << 8);
}

static uint32_t get32(const uint8_t *p) {
        return (uint32_t) p[0] | (uint32_t) p[1] << 8 | (uint32_t) p[2] << 16 | (uint32_t) p[3] << 24;
}

size_t rsd_uvc_probe_size(uint16_t bcd_uvc) {
        if (bcd_uvc < 0x0110)
                return 26;
        if (bcd_uvc < 0x0150)
                return 34;
        return 48;
}

int rsd_uvc_probe_encode(const rsd_uvc_probe *p, uint16_t bcd_uvc, uint8_t *out, size_t cap) {
        size_t n = rsd_uvc_probe_size(bcd_uvc);

        if (cap < n)
                return -ENOBUFS;
        memset(out, 0, n);
        put16(out + 0, p->hint);
        out[2] = p->format_index;
        out[3] = p->frame_index;
        put32(out + 4, p->frame_interval);
        put16(out + 8, p->key_frame_rate);
        put16(out + 10, p->p_frame_rate);
        put16(out + 12, p->comp_quality);
        put16(out + 14, p->comp_window_size);
        put16(out + 16, p->delay);
        put32(out + 18, p->max_video_frame_size);
        put32(out + 22, p->max_payload_transfer_size);
        if (n >= 34) {
                put32(out + 26, p->clock_frequency);
                out[30] = p->framing_info;
                out[31] = p->preferred_version;
                out[32] = p->min_version;
                out[33] = p->max_version;
        }
        if (n >= 48) {
                out[34] = p->usage;
                out[35] = p->bit_depth_luma;
                out[36] = p->settings;
                out[37] = p->max_ref_frames_plus1;
                put16(out + 38, p->rate_control_modes);
                for (int i = 0; i < 4; i++)
                        put16(out + 40 + 2 * i, p->layout_per_stream[i]);
        }
        return (int) n;
}

int rsd_uvc_probe_decode(const uint8_t *in, size_t len, uint16_t bcd_uvc, rsd_uvc_probe *ret) {
        size_t n = rsd_uvc_probe_size(bcd_uvc);
        rsd_uvc_probe p = { 0 };

        if (!in || len != n)
                return -EBADMSG;
        p.hint = get16(in);
        p.format_index = in[2];
        p.frame_index = in[3];
        p.frame_interval = get32(in + 4);
        p.key_frame_rate = get16(in + 8);
        p.p_frame_rate = get16(in + 10);
        p.comp_quality = get16(in + 12);
        p.comp_window_size = get16(in + 14);
        p.delay = get16(in + 16);
        p.max_video_frame_size = get32(in + 18);
        p.max_payload_transfer_size = get32(in + 22);
        if (n >= 34) {
                p.clock_frequency = get32(in + 26);
                p.framing_info = in[30];
                p.preferred_version = in[31];
                p.min_version = in[32];
                p.max_version = in[33];
        }
        if (n >= 48) {
                p.usage = in[34];
                p.bit_depth_luma = in[35];
                p.settings = in[36];
                p.max_ref_frames_plus1 = in[37];
                p.rate_control_modes = get16(in + 38);
                for (int i = 0; i < 4; i++)
                        p.layout_per_stream[i] = get16(in + 40 + 2 * i);
        }
        *ret = p;
        return 0;
}

void rsd_uvc_probe_request(uint8_t format_index, uint8_t frame_index, uint32_t interval, rsd_uvc_probe *ret) {
        *ret = (rsd_uvc_probe) {
                .hint = 1,
                .format_index = format_index,
                .frame_index = frame_index,
                .frame_interval = interval,
        };
}

int rsd_uvc_probe_check(const rsd_uvc_probe *want, const rsd_uvc_probe *got, uint32_t expect_frame_size) {
        if (got->format_index != want->format_index || got->frame_index != want->frame_index ||
            got->frame_interval != want->frame_interval)
                return -EPROTO;
        if (got->max_video_frame_size == 0 || got->max_payload_transfer_size == 0)
                return -EBADMSG;
        if (got->max_video_frame_size != expect_frame_size)
                return -EPROTO;
        return 0;
}
