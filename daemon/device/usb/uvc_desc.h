/* A UVC configuration-descriptor parser: the whole configuration set as read from the
 * device (GET_DESCRIPTOR), into video-control functions (bcdUVC, units, extension units
 * with their GUID) and video-streaming interfaces (formats, frames, intervals, the bulk
 * endpoint). Uncompressed (0x04/0x05) and frame-based (0x10/0x11) formats, since the D4xx
 * sends depth and IR as frame-based D16/L8. Pure: no libusb. */
#pragma once
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "daemon/device/camera.h"

#define RSD_UVC_MAX_VC 4
#define RSD_UVC_MAX_VS 8
#define RSD_UVC_MAX_UNITS 16
#define RSD_UVC_MAX_FORMATS 8
#define RSD_UVC_MAX_FRAMES 32
#define RSD_UVC_MAX_INTERVALS 16

typedef enum rsd_uvc_pixfmt {
        RSD_UVC_PIX_UNKNOWN,
        RSD_UVC_PIX_Z16,      /* Intel's D16 ('P' 0x50) or mainline 'Z16 ' */
        RSD_UVC_PIX_Y8,       /* L8 (0x32) or 'Y8  ' */
        RSD_UVC_PIX_YUY2,
        RSD_UVC_PIX_UYVY,
        RSD_UVC_PIX_OTHER,    /* a known-but-unused fourcc (Y8I, Y12I, Y16, W10, MJPG, BYR2) */
        _RSD_UVC_PIX_MAX,
} rsd_uvc_pixfmt;

typedef struct rsd_uvc_frame {
        uint8_t index;               /* bFrameIndex */
        uint16_t width, height;
        uint32_t max_frame_size;     /* dwMaxVideoFrameBufferSize (uncompressed), else 0 */
        uint32_t bytes_per_line;     /* dwBytesPerLine (frame-based), else 0 */
        uint32_t default_interval;   /* 100 ns units */
        bool continuous;             /* min/max/step instead of a list */
        uint32_t min_interval, max_interval, step;
        uint8_t n_intervals;
        uint32_t intervals[RSD_UVC_MAX_INTERVALS];
} rsd_uvc_frame;

typedef struct rsd_uvc_format {
        uint8_t index;               /* bFormatIndex */
        uint8_t subtype;             /* 0x04 uncompressed, 0x10 frame-based, 0x06 MJPEG */
        uint8_t guid[16];
        rsd_uvc_pixfmt pixfmt;
        uint8_t bits_per_pixel;
        uint8_t n_declared;          /* bNumFrameDescriptors */
        uint8_t n_frames;
        rsd_uvc_frame frames[RSD_UVC_MAX_FRAMES];
} rsd_uvc_format;

typedef struct rsd_uvc_vs {
        uint8_t interface;
        uint8_t vc;                  /* index into rsd_uvc_config.vc of its function */
        uint8_t endpoint;            /* bEndpointAddress of the input header (and the endpoint) */
        bool bulk;                   /* the endpoint is bulk (isochronous needs alt settings) */
        uint16_t max_packet;         /* wMaxPacketSize & 0x7ff */
        uint8_t max_burst;           /* SuperSpeed companion bMaxBurst, 0 without */
        uint8_t terminal_link;
        uint8_t n_alt;               /* alternate settings beyond 0 seen */
        uint8_t n_declared;          /* bNumFormats */
        uint8_t n_formats;
        rsd_uvc_format formats[RSD_UVC_MAX_FORMATS];
} rsd_uvc_vs;

typedef struct rsd_uvc_unit {
        uint8_t id;
        uint8_t subtype;             /* 0x02 input terminal, 0x03 output, 0x05 processing, 0x06 extension */
        uint8_t guid[16];            /* extension units */
        uint8_t n_controls;          /* extension units: bNumControls */
} rsd_uvc_unit;

typedef struct rsd_uvc_vc {
        uint8_t interface;
        uint8_t iad_first, iad_count;   /* the IAD's interface range, count 0 without an IAD */
        uint16_t bcd_uvc;
        uint8_t n_units;
        rsd_uvc_unit units[RSD_UVC_MAX_UNITS];
} rsd_uvc_vc;

typedef struct rsd_uvc_config {
        uint8_t n_interfaces;        /* bNumInterfaces */
        uint8_t n_vc, n_vs;
        rsd_uvc_vc vc[RSD_UVC_MAX_VC];
        rsd_uvc_vs vs[RSD_UVC_MAX_VS];
} rsd_uvc_config;

/* Parses a whole configuration set (it begins with the 9-byte configuration descriptor and
 * holds wTotalLength bytes). -EBADMSG on malformed or truncated input (never reads past
 * len), -E2BIG when it declares more than the limits above. The result is large (about
 * 150 kB): allocate it. */
int rsd_uvc_parse_config(const uint8_t *buf, size_t len, rsd_uvc_config *ret);

/* The pixel format of a format GUID. */
rsd_uvc_pixfmt rsd_uvc_guid_pixfmt(const uint8_t guid[16]);
const char *rsd_uvc_pixfmt_to_string(rsd_uvc_pixfmt p);
/* Bytes per pixel of the formats rsd streams (2 for Z16/YUY2/UYVY, 1 for Y8), else 0. */
int rsd_uvc_pixfmt_bpp(rsd_uvc_pixfmt p);

/* The first VS interface offering pixfmt, or NULL; its format via *ret_format. */
const rsd_uvc_vs *rsd_uvc_find_stream(const rsd_uvc_config *c, rsd_uvc_pixfmt p,
                                      const rsd_uvc_format **ret_format);
/* The first extension unit with this GUID in any VC function: its VC via *ret_vc. */
const rsd_uvc_unit *rsd_uvc_find_xu(const rsd_uvc_config *c, const uint8_t guid[16],
                                    const rsd_uvc_vc **ret_vc);
/* The first processing unit of a VC function. */
const rsd_uvc_unit *rsd_uvc_find_unit(const rsd_uvc_vc *vc, uint8_t subtype);

/* Frames per second of an interval in 100 ns units, when it is an integral rate (within
 * 0.5%), else 0. */
int rsd_uvc_interval_fps(uint32_t interval);
/* Does the frame declare this integral fps? Sets *ret_interval to the declared interval. */
bool rsd_uvc_frame_has_fps(const rsd_uvc_frame *f, int fps, uint32_t *ret_interval);

/* The modes of one format: every (width, height, fps) it declares, in declaration order,
 * without duplicates; continuous ranges offer the common rates (6..300) they contain.
 * Fills up to max, returns the number declared. */
int rsd_uvc_format_modes(const rsd_uvc_format *f, rsd_camera_mode *modes, size_t max);
/* The frame of a format with this size, or NULL. */
const rsd_uvc_frame *rsd_uvc_format_find_frame(const rsd_uvc_format *f, int width, int height);
