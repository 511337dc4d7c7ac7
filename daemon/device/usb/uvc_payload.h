/* UVC payload headers (UVC 1.5 §2.4.3.3) with the D4xx's Intel metadata, and the frame
 * assembler that turns completed bulk transfers into whole frames by rsd's rule
 * (realsense-usb.md §4): a frame is complete when it has ended (EOF, or the next payload's
 * FID toggled) AND it holds exactly dwMaxVideoFrameSize bytes. Anything else is dropped and
 * counted by reason; nothing corrupt or partial is ever delivered. Pure: no libusb. */
#pragma once
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#define RSD_UVC_HDR_FID 0x01
#define RSD_UVC_HDR_EOF 0x02
#define RSD_UVC_HDR_PTS 0x04
#define RSD_UVC_HDR_SCR 0x08
#define RSD_UVC_HDR_STI 0x20
#define RSD_UVC_HDR_ERR 0x40
#define RSD_UVC_HDR_EOH 0x80

#define RSD_UVC_META_DEPTH_CONTROL 0x80000000u
#define RSD_UVC_META_CAPTURE_TIMING 0x80000001u
#define RSD_UVC_META_CONFIGURATION 0x80000002u
#define RSD_UVC_META_RGB_CONTROL 0x80000005u

typedef struct rsd_uvc_payload {
        uint8_t header_len;
        uint8_t info;                 /* bmHeaderInfo */
        bool fid, eof, err, eoh;
        bool has_pts, has_scr;
        uint32_t pts;                 /* the D4xx's PTS counts µs */
        uint32_t scr_stc;
        uint16_t scr_sof;             /* low 11 bits: 1 kHz SOF count */
        const uint8_t *meta;          /* header bytes after PTS/SCR: Intel metadata blocks */
        size_t meta_len;
        const uint8_t *data;          /* the payload's image bytes in this buffer */
        size_t data_len;
} rsd_uvc_payload;

/* Parses the header at the start of buf. -EBADMSG when len < 2, bHeaderLength < 2 or >
 * len, or too short for the PTS/SCR fields its flags announce. */
int rsd_uvc_payload_parse(const uint8_t *buf, size_t len, rsd_uvc_payload *ret);

/* What rsd reads from the Intel metadata blocks {u32 type; u32 size (of the whole block)}. */
typedef struct rsd_uvc_meta {
        bool has_timing;              /* capture timing (0x80000001) */
        uint32_t frame_counter;
        uint32_t sensor_timestamp_us;
        uint32_t exposure_us;
        uint32_t frame_interval_us;
        bool has_depth_control;       /* depth control (0x80000000); field offsets UNCONFIRMED */
        uint32_t gain, manual_exposure_us, laser_power;
} rsd_uvc_meta;

/* -EBADMSG on a block whose size is < 8 or runs past len (blocks before it are kept). */
int rsd_uvc_meta_parse(const uint8_t *p, size_t len, rsd_uvc_meta *ret);

typedef enum rsd_uvc_drop {
        RSD_UVC_DROP_ERR,             /* a payload of the frame had the ERR bit */
        RSD_UVC_DROP_SHORT,           /* ended by EOF with fewer bytes than the frame size */
        RSD_UVC_DROP_LONG,            /* more bytes than the frame size */
        RSD_UVC_DROP_BAD_HEADER,      /* a payload header was malformed */
        RSD_UVC_DROP_FID_TOGGLE,      /* FID toggled before the frame had all its bytes */
        RSD_UVC_DROP_MISSING_EOF,     /* the device marks frame ends with EOF, but this full
                                       * frame got none and the stream ran on with its FID */
        _RSD_UVC_DROP_MAX,
} rsd_uvc_drop;

const char *rsd_uvc_drop_to_string(rsd_uvc_drop d);

typedef struct rsd_uvc_stats {
        uint64_t transfers, payloads, frames, bytes;
        uint64_t drops[_RSD_UVC_DROP_MAX];
        uint64_t lost;                /* frames missing from the metadata frame_counter sequence */
        uint64_t meta_bad;            /* malformed metadata (the frame is kept, its metadata not) */
} rsd_uvc_stats;

typedef struct rsd_uvc_frame_out {
        const uint8_t *data;          /* frame_size bytes, valid during the callback */
        size_t len;
        bool has_pts;
        uint64_t pts_us;              /* unwrapped */
        rsd_uvc_meta meta;
        uint64_t lost_before;         /* frames lost (counter gap) since the previous one seen */
} rsd_uvc_frame_out;

typedef void (*rsd_uvc_frame_cb)(const rsd_uvc_frame_out *f, void *user);

typedef struct rsd_uvc_assembler {
        uint32_t frame_size;
        size_t xfer_size;             /* buffer length of each transfer: a full one continues */
        size_t max_payload;           /* dwMaxPayloadTransferSize, 0 = unknown */
        size_t pay_n;                 /* bytes of the current payload so far */
        rsd_uvc_frame_cb cb;
        void *user;
        uint8_t *buf;
        size_t n;
        bool in_frame, cont, eof_pending, eof_seen;
        int fid;
        int bad;                      /* -1, or the rsd_uvc_drop reason */
        bool has_pts;
        uint32_t pts, last_pts;
        uint64_t pts_hi;
        bool pts_started;
        rsd_uvc_meta meta;
        bool have_counter;
        uint32_t last_counter;
        uint64_t lost_pending;
        rsd_uvc_stats stats;
} rsd_uvc_assembler;

/* xfer_size: the length of every transfer buffer (a transfer that fills it means the
 * payload continues, headerless, in the next one). -ENOMEM, -EINVAL. */
int rsd_uvc_assembler_init(rsd_uvc_assembler *a, uint32_t frame_size, size_t xfer_size,
                           rsd_uvc_frame_cb cb, void *user);
void rsd_uvc_assembler_done(rsd_uvc_assembler *a);
/* A payload also ends when it reaches dwMaxPayloadTransferSize, without a short packet
 * (UVC 1.5 §2.4.3.2.2; uvcvideo does the same): then a transfer that fills its buffer
 * exactly at that size is not continued. 0 (the default): only short transfers end one. */
void rsd_uvc_assembler_set_max_payload(rsd_uvc_assembler *a, size_t max_payload);
/* One completed transfer of len bytes. Calls cb for every frame it completes. */
void rsd_uvc_assembler_push(rsd_uvc_assembler *a, const uint8_t *data, size_t len);
/* Forgets a partial frame, not counted (a restart or stall recovery). */
void rsd_uvc_assembler_reset(rsd_uvc_assembler *a);
uint64_t rsd_uvc_stats_dropped(const rsd_uvc_stats *s);
