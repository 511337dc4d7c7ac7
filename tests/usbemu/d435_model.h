/* A model of an Intel RealSense D435 (or D415) as seen from the USB host: descriptors,
 * UVC probe/commit, PU/XU controls, the HW monitor over the depth XU, and the bulk video
 * payloads, with fault injection. Pure C (no glib, no libusb), so unit tests can use the
 * byte fixtures directly and tests/usbemu/rsd-usbemu.c can serve it under umockdev.
 *
 * The layout follows /work/shared/design/realsense-usb.md §1-5 and UVC 1.5:
 *   IAD 1 (depth): interface 0 VideoControl (header, camera input terminal 1, processing
 *     unit 2 with gain, depth extension unit 3 {C9606CCB-594C-4D25-AF47-CCC496435995},
 *     output terminals 4 (depth) and 5 (IR), interrupt status EP 0x87),
 *     interface 1 VideoStreaming Z16 (VS_FORMAT_FRAME_BASED, GUID D16 'P' or 'Z16 '),
 *     bulk EP 0x82; interface 2 VideoStreaming IR L8 (frame-based), bulk EP 0x83.
 *   IAD 2 (RGB): interface 3 VideoControl (no endpoints; input terminal 1, processing
 *     unit 2, output terminal 3), interface 4 VideoStreaming YUY2 (uncompressed), EP 0x84.
 * Bulk endpoints: 1024-byte packets with a SuperSpeed companion (bMaxBurst 15) on USB3,
 * 512-byte packets on USB2. GUIDs are stored as in real descriptors (first three fields
 * little-endian). The mode table is a documented subset of §3 (see d435_model.c).
 *
 * The device sends one payload per frame: a header of 12 + 100 bytes (depth, IR: Intel
 * capture-timing and depth-control metadata) or 12 + 40 (colour: capture timing), then
 * the whole frame, so dwMaxPayloadTransferSize = header + dwMaxVideoFrameSize (or, with
 * rsd_d435_model_set_payload_size, several payloads of a frame each with its header). A
 * FID fault splits a frame at its middle (see rsd_d435_fault). */
#pragma once
#include <errno.h>
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#define RSD_D435_VID        0x8086
#define RSD_D435_PID_D435   0x0B07
#define RSD_D435_PID_D415   0x0AD3
#define RSD_D435_BCD_DEVICE 0x5012
#define RSD_D435_FIRMWARE   "5.12.7.100"   /* GVD bytes 12..15 = build, patch, minor, major */
#define RSD_D435_DEPTH_XU_GUID_STR "C9606CCB-594C-4D25-AF47-CCC496435995"

/* Interfaces, units and endpoints (the fixed layout above). */
enum {
        RSD_D435_IF_DEPTH_VC = 0,
        RSD_D435_IF_DEPTH_VS = 1,
        RSD_D435_IF_IR_VS = 2,
        RSD_D435_IF_COLOR_VC = 3,
        RSD_D435_IF_COLOR_VS = 4,
        RSD_D435_N_INTERFACES = 5,
        RSD_D435_UNIT_PU = 2,
        RSD_D435_UNIT_DEPTH_XU = 3,
        RSD_D435_EP_STATUS = 0x87,
        RSD_D435_EP_DEPTH = 0x82,
        RSD_D435_EP_IR = 0x83,
        RSD_D435_EP_COLOR = 0x84,
};

/* Depth XU selectors and the HW-monitor opcodes the model answers. */
enum {
        RSD_D435_XU_HWMON = 1,          /* 1024 bytes */
        RSD_D435_XU_EMITTER = 2,        /* u8: 0 off, 1 laser, 2 laser auto */
        RSD_D435_XU_EXPOSURE = 3,       /* u32 µs */
        RSD_D435_XU_LASER_POWER = 4,    /* u16 mW */
        RSD_D435_HWMON_SIZE = 1024,
        RSD_D435_HWMON_MAGIC = 0xCDAB,
        RSD_D435_OP_GVD = 0x10,
        RSD_D435_OP_GETINTCAL = 0x15,
        RSD_D435_OP_HWRST = 0x20,
        RSD_D435_OP_GTEMP = 0x2A,
        RSD_D435_OP_GET_ADV = 0x2C,
        RSD_D435_OP_UAMG = 0x30,
        RSD_D435_CALIB_DEPTH = 25,      /* table 25: 512 bytes with its 16-byte header */
        RSD_D435_CALIB_RGB = 32,
        RSD_D435_CALIB_DEPTH_SIZE = 512,
        RSD_D435_HWMON_WRONG_COMMAND = -1,  /* the reply's first u32 for an unknown opcode */
};

typedef struct rsd_d435_model_opts {
        uint16_t pid;            /* 0x0B07 (D435, default when 0) or 0x0AD3 (D415) */
        bool usb2;               /* bcdUSB 0x0210, 512-byte bulk packets, the reduced USB2 mode table */
        uint16_t bcd_uvc;        /* 0x0150 when 0 */
        bool mainline_z16_guid;  /* depth format GUID 'Z16 ' instead of Intel's D16 ('P') */
} rsd_d435_model_opts;

typedef enum rsd_d435_stream {
        RSD_D435_DEPTH,          /* Z16, interface 1, EP 0x82 */
        RSD_D435_IR,             /* L8, interface 2, EP 0x83 */
        RSD_D435_COLOR,          /* YUY2, interface 4, EP 0x84 */
        _RSD_D435_STREAM_MAX,
        _RSD_D435_STREAM_INVALID = -EINVAL,
} rsd_d435_stream;

/* One frame descriptor: a resolution and its rates (descending), as the device declares. */
typedef struct rsd_d435_mode {
        uint16_t width, height;
        uint8_t n_fps;
        uint8_t fps[5];
        uint8_t default_fps;
} rsd_d435_mode;

/* Both return the byte count written, or a negative errno if cap is too small. */
int rsd_d435_device_descriptor(const rsd_d435_model_opts *o, uint8_t *out, size_t cap);  /* 18 bytes */
int rsd_d435_config_descriptor(const rsd_d435_model_opts *o, uint8_t *out, size_t cap);  /* whole config set */
/* String descriptor index 0 (LANGID 0x0409), 1 manufacturer, 2 product, 3 serial;
 * -ENOENT for others, -ENOBUFS if cap is too small. */
int rsd_d435_string_descriptor(const rsd_d435_model_opts *o, uint8_t index, uint8_t *out, size_t cap);
/* "Intel RealSense D435" / "... D415", and the 12-digit serial (also GVD bytes 48..53 as
 * 6 bytes whose hex digits spell it). */
const char *rsd_d435_product(const rsd_d435_model_opts *o);
const char *rsd_d435_serial(const rsd_d435_model_opts *o);
/* The modes of a stream in descriptor order (frame index = position + 1); returns the count
 * and the default's index in *ret_default (may be NULL). */
int rsd_d435_modes(const rsd_d435_model_opts *o, rsd_d435_stream s, const rsd_d435_mode **ret,
                   int *ret_default);
/* (fx, fy, ppx, ppy) of the depth stream at w x h as the calibration table holds it; -EINVAL
 * for a resolution the table has no entry for. */
int rsd_d435_intrinsics(const rsd_d435_model_opts *o, int w, int h, float ret[4]);
float rsd_d435_baseline_mm(const rsd_d435_model_opts *o);
/* The standard CRC-32 (zlib's), as calibration tables use. */
uint32_t rsd_d435_crc32(const uint8_t *p, size_t n);
/* The probe/commit control length for the UVC version: 26 (1.0), 34 (1.1), 48 (1.5). */
int rsd_d435_probe_length(const rsd_d435_model_opts *o);

/* ------------------------------------------------------------------ the live device */

typedef struct rsd_d435_model rsd_d435_model;

/* Faulted frames (and the frame a NOEOF runs into) carry this value (Z16 and YUY2: u16;
 * L8: its low byte) in a 16x8 block at the top left of each half: a host that keeps one,
 * or half of one, stores a recognisable pixel (64222 mm is far outside the scene). */
#define RSD_D435_POISON 0xFADE

typedef enum rsd_d435_fault {
        RSD_D435_FAULT_ERR,      /* ERR on the payload holding the frame's middle (VS error code 3) */
        RSD_D435_FAULT_NOEOF,    /* a frame's last payload without EOF, and the next frame keeps its FID */
        RSD_D435_FAULT_FID,      /* the FID toggles at the frame's middle (a payload boundary there) */
        RSD_D435_FAULT_SHORT,    /* EOF after half the frame's bytes */
        RSD_D435_FAULT_STALL,    /* the endpoint halts: bulk URBs fail with -EPIPE until CLEAR_HALT */
        _RSD_D435_FAULT_MAX,
        _RSD_D435_FAULT_INVALID = -EINVAL,
} rsd_d435_fault;

/* Frames sent and faults injected per stream, for tests to compare with what the host counted. */
typedef struct rsd_d435_stats {
        uint64_t payloads, frames;
        uint64_t faults[_RSD_D435_FAULT_MAX];
        uint64_t stalled_urbs;
        uint64_t clear_halts;    /* CLEAR_HALTs received on the stream's endpoint */
} rsd_d435_stats;

int rsd_d435_model_new(const rsd_d435_model_opts *o, rsd_d435_model **ret);
void rsd_d435_model_free(rsd_d435_model *m);   /* NULL-safe */
const rsd_d435_model_opts *rsd_d435_model_get_opts(const rsd_d435_model *m);

/* A control transfer on EP0: standard GET_DESCRIPTOR/GET_STATUS/SET_INTERFACE/…, UVC class
 * requests (probe/commit, stream error code, PU gain, depth XU including the HW monitor).
 * data holds wLength bytes (filled for IN). Returns the bytes transferred, or -EPIPE for a
 * STALL (an unknown or invalid request; VC_REQUEST_ERROR_CODE_CONTROL then says why). */
int rsd_d435_model_control(rsd_d435_model *m, uint8_t request_type, uint8_t request,
                           uint16_t value, uint16_t index, uint8_t *data, uint16_t length);

/* The stream served on a bulk IN endpoint (0x82/0x83/0x84), or -EINVAL. */
int rsd_d435_endpoint_stream(uint8_t ep);
/* True once VS_COMMIT succeeded on the stream's interface. */
bool rsd_d435_model_committed(const rsd_d435_model *m, rsd_d435_stream s);
/* The committed frame interval in µs; 0 when not committed. */
uint32_t rsd_d435_model_frame_interval_us(const rsd_d435_model *m, rsd_d435_stream s);
/* The committed mode's dwMaxPayloadTransferSize (header + frame); 0 when not committed. */
uint32_t rsd_d435_model_max_payload(const rsd_d435_model *m, rsd_d435_stream s);
/* Whether the next payload continues the current frame (the second half of a FID fault):
 * then it is due at once, not a frame interval later. */
bool rsd_d435_model_mid_frame(const rsd_d435_model *m, rsd_d435_stream s);

/* The next bulk payload of the stream into out (a transfer buffer of cap bytes): the
 * payload header, Intel metadata, then frame data; now_us is the device clock (PTS, SCR and
 * the metadata timestamps). Returns its length; -EAGAIN when not committed; -EPIPE while
 * the endpoint is halted (a STALL fault); -EOVERFLOW when cap is smaller than the payload
 * (the host's buffer is too small: a real device babbles, and usbfs reports -EOVERFLOW). */
int rsd_d435_model_payload(rsd_d435_model *m, rsd_d435_stream s, uint64_t now_us, uint8_t *out,
                           size_t cap);
/* Injects n faults of a kind into the stream's next frames (a stall: the next payload
 * request fails, n times, each until CLEAR_HALT). */
int rsd_d435_model_fault(rsd_d435_model *m, rsd_d435_stream s, rsd_d435_fault f, unsigned n);
/* The same, but the stream's pending faults start only after `after` more good frames. */
int rsd_d435_model_fault_after(rsd_d435_model *m, rsd_d435_stream s, rsd_d435_fault f, unsigned n,
                               unsigned after);
/* USBDEVFS_CLEAR_HALT on the stream's endpoint: the halt ends. */
int rsd_d435_model_clear_halt(rsd_d435_model *m, rsd_d435_stream s);
/* Sends frames in several payloads of at most bytes each (header included; the probe's
 * dwMaxPayloadTransferSize says so), 0 = one payload per frame (the default, as the D4xx
 * does); -EINVAL below header + 1024. Takes effect at the next commit's negotiation. */
int rsd_d435_model_set_payload_size(rsd_d435_model *m, uint32_t bytes);
/* True once, after a HWRST command (the device would re-enumerate). */
bool rsd_d435_model_take_reset(rsd_d435_model *m);
int rsd_d435_model_get_stats(const rsd_d435_model *m, rsd_d435_stream s, rsd_d435_stats *ret);
/* Back to power-on state (controls, probe, commit, FID, halts; stats kept): a replug. */
void rsd_d435_model_reset(rsd_d435_model *m);

/* "err", "noeof", "fid", "short", "stall" and back. */
rsd_d435_fault rsd_d435_fault_from_string(const char *s);
const char *rsd_d435_fault_to_string(rsd_d435_fault f);
rsd_d435_stream rsd_d435_stream_from_string(const char *s);   /* "depth", "ir", "color" */
