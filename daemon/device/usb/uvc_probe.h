/* UVC VS_PROBE_CONTROL / VS_COMMIT_CONTROL: the streaming-parameter block, whose length
 * depends on the function's bcdUVC (26 bytes for 1.0, 34 for 1.1, 48 for 1.5), and the
 * checks rsd applies to what the device negotiated. Pure: no libusb. */
#pragma once
#include <stddef.h>
#include <stdint.h>

#define RSD_UVC_PROBE_MAX 48
#define RSD_UVC_VS_PROBE_CONTROL 0x01
#define RSD_UVC_VS_COMMIT_CONTROL 0x02
#define RSD_UVC_VS_STREAM_ERROR_CODE_CONTROL 0x06

typedef struct rsd_uvc_probe {
        uint16_t hint;                    /* bmHint: 1 = keep dwFrameInterval */
        uint8_t format_index, frame_index;
        uint32_t frame_interval;          /* 100 ns units */
        uint16_t key_frame_rate, p_frame_rate, comp_quality, comp_window_size, delay;
        uint32_t max_video_frame_size;
        uint32_t max_payload_transfer_size;
        /* 1.1 */
        uint32_t clock_frequency;
        uint8_t framing_info, preferred_version, min_version, max_version;
        /* 1.5 */
        uint8_t usage, bit_depth_luma, settings, max_ref_frames_plus1;
        uint16_t rate_control_modes;
        uint16_t layout_per_stream[4];
} rsd_uvc_probe;

/* 26, 34 or 48 by bcdUVC (0x0100, 0x0110, 0x0150 and later). */
size_t rsd_uvc_probe_size(uint16_t bcd_uvc);
/* Encodes the first rsd_uvc_probe_size(bcd_uvc) bytes; returns that size or -ENOBUFS. */
int rsd_uvc_probe_encode(const rsd_uvc_probe *p, uint16_t bcd_uvc, uint8_t *out, size_t cap);
/* Decodes a block of exactly rsd_uvc_probe_size(bcd_uvc) bytes (-EBADMSG otherwise);
 * fields the layout lacks are 0. */
int rsd_uvc_probe_decode(const uint8_t *in, size_t len, uint16_t bcd_uvc, rsd_uvc_probe *ret);
/* The request rsd sends: bmHint 1, the indices and interval, both sizes 0 so the device
 * fills them in (realsense-usb.md §4). */
void rsd_uvc_probe_request(uint8_t format_index, uint8_t frame_index, uint32_t interval, rsd_uvc_probe *ret);
/* Checks a GET_CUR read-back against the request: same format and frame, the interval
 * kept, dwMaxVideoFrameSize == expect_frame_size (w·h·bpp) and a nonzero payload size.
 * -EPROTO on a mismatch (the device renegotiated), -EBADMSG on absent sizes. */
int rsd_uvc_probe_check(const rsd_uvc_probe *want, const rsd_uvc_probe *got, uint32_t expect_frame_size);
