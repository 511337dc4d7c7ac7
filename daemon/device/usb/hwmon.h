/* The D4xx HW-monitor command channel over the depth extension unit (realsense-usb.md §5):
 * command encoding, reply decoding, device info (GVD) and calibration tables (header and
 * CRC32 checked; table 25's baseline and rectified intrinsics). Pure: no libusb. */
#pragma once
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "daemon/device/camera.h"

#define RSD_HWMON_BUF 1024                  /* SET_CUR / GET_CUR length on the XU */
#define RSD_HWMON_MAX_DATA 1000
#define RSD_HWMON_XU_SELECTOR 1
#define RSD_HWMON_XU_UNIT 3

#define RSD_HWMON_GVD 0x10
#define RSD_HWMON_GETINTCAL 0x15
#define RSD_HWMON_GTEMP 0x2A
#define RSD_HWMON_HWRST 0x20
#define RSD_HWMON_GET_ADV 0x2C
#define RSD_HWMON_ADV_DEPTH_TABLE 9        /* GET_ADV p1: the depth table (p2 0 = value) */

#define RSD_CALIB_TABLE_DEPTH 25
#define RSD_CALIB_TABLE_RGB 32

/* The depth XU GUID C9606CCB-594C-4D25-AF47-CCC496435995 in descriptor byte order. */
extern const uint8_t rsd_hwmon_xu_guid[16];

/* Encodes a command into a zero-padded RSD_HWMON_BUF buffer: u16 len (total - 4),
 * u16 0xCDAB, u32 opcode, u32 p[4], data. -EMSGSIZE when n > 1000. */
int rsd_hwmon_encode(uint32_t opcode, const uint32_t p[4], const uint8_t *data, size_t n,
                     uint8_t out[RSD_HWMON_BUF]);
/* Decodes a GET_CUR reply: its length is the u32 at offset 1020, plus 4 for the opcode word
 * the reply opens with; that word echoes the opcode (success) or is a negative error
 * (-EREMOTEIO, with the device's code in *ret_devcode if not NULL). On success *ret_data
 * and *ret_n point at what follows the opcode. -EBADMSG on a bad length. */
int rsd_hwmon_decode(const uint8_t *buf, size_t len, uint32_t opcode, const uint8_t **ret_data,
                     size_t *ret_n, int32_t *ret_devcode);

typedef struct rsd_hwmon_gvd {
        char firmware[32];                  /* "5.16.0.1" */
        char serial[32];                    /* 12 hex digits */
        char asic_serial[32];
} rsd_hwmon_gvd;

/* GVD reply data (after the opcode word): firmware at 12, serial at 48, ASIC serial at 64. */
int rsd_hwmon_parse_gvd(const uint8_t *d, size_t n, rsd_hwmon_gvd *ret);

/* GET_ADV depth-table reply data: u32 depth_units_µm first; metres per Z16 unit in *ret.
 * -EBADMSG when short or outside 1..10000 µm. */
int rsd_hwmon_parse_depth_units(const uint8_t *d, size_t n, double *ret);

/* CRC-32 (IEEE 802.3, reflected, as zlib's crc32). */
uint32_t rsd_crc32(const uint8_t *p, size_t n);

typedef struct rsd_calib_header {
        uint16_t version;                   /* big-endian in the table */
        uint16_t type;
        uint32_t size;                      /* bytes after the header */
        uint32_t param;
        uint32_t crc32;
} rsd_calib_header;

/* Checks a table: 16-byte header, size within n, CRC over the size bytes after the header.
 * -EBADMSG (truncated, bad size), -EILSEQ (CRC mismatch). */
int rsd_calib_parse_header(const uint8_t *t, size_t n, rsd_calib_header *ret);

typedef struct rsd_calib_depth {
        double baseline_m;                  /* |baseline_mm| / 1000 */
        double rect[16][4];                 /* (fx, fy, ppx, ppy) per rect_params entry */
        bool valid[16];
} rsd_calib_depth;

/* Table 25 (checked with rsd_calib_parse_header, type 25, >= 512 bytes): baseline_mm at
 * offset 160, rect_params at 256. -EBADMSG without a usable 1920x1080 entry or baseline. */
int rsd_calib_parse_depth(const uint8_t *t, size_t n, rsd_calib_depth *ret);
/* Intrinsics for a resolution: the exact rect_params entry, 848x100 from 848x480 with
 * ppy - 190, others scaled from 1920x1080 (rsd_d4xx_scale_from_1080). */
int rsd_calib_depth_intrinsics(const rsd_calib_depth *c, int width, int height, rsd_intrinsics *ret);
