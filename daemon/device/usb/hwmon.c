/* HW-monitor codec and calibration tables. See hwmon.h. */
#include "daemon/device/usb/hwmon.h"

#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "daemon/device/usb/d4xx.h"

/* C9606CCB-594C-4D25-AF47-CCC496435995: the first three groups little-endian, as a UVC
 * descriptor stores a GUID. */
const uint8_t rsd_hwmon_xu_guid[16] = {
        0xCB, 0x6C, 0x60, 0xC9, 0x4C, 0x59, 0x25, 0x4D, 0xAF, 0x47, 0xCC, 0xC4, 0x96, 0x43, 0x59, 0x95,
};

static void put32(uint8_t *p, uint32_t v) {
        for (int i = 0; i < 4; i++)
                p[i] = (uint8_t) (v >> (8 * i));
}

static uint32_t le32(const uint8_t *p) {
        return (uint32_t) p[0] | (uint32_t) p[1] << 8 | (uint32_t) p[2] << 16 | (uint32_t) p[3] << 24;
}

static float lef(const uint8_t *p) {
        uint32_t u = le32(p);
        float f;
        memcpy(&f, &u, sizeof(f));
        return f;
}

int rsd_hwmon_encode(uint32_t opcode, const uint32_t p[4], const uint8_t *data, size_t n,
                     uint8_t out[RSD_HWMON_BUF]) {
        size_t total = 24 + n;

        if (n > RSD_HWMON_MAX_DATA || (n && !data))
                return -EMSGSIZE;
        memset(out, 0, RSD_HWMON_BUF);
        out[0] = (uint8_t) (total - 4);
        out[1] = (uint8_t) ((total - 4) >> 8);
        out[2] = 0xAB;
        out[3] = 0xCD;
        put32(out + 4, opcode);
        for (int i = 0; i < 4; i++)
                put32(out + 8 + 4 * i, p ? p[i] : 0);
        if (n)
                memcpy(out + 24, data, n);
        return (int) total;
}

int rsd_hwmon_decode(const uint8_t *buf, size_t len, uint32_t opcode, const uint8_t **ret_data,
                     size_t *ret_n, int32_t *ret_devcode) {
        uint32_t n;
        int32_t code;

        if (!buf || len != RSD_HWMON_BUF)
                return -EBADMSG;
        n = le32(buf + 1020);
        if (n > 1020 - 4)
                return -EBADMSG;
        code = (int32_t) le32(buf);
        if ((uint32_t) code != opcode) {
                if (ret_devcode)
                        *ret_devcode = code;
                return code < 0 ? -EREMOTEIO : -EBADMSG;
        }
        *ret_data = buf + 4;
        *ret_n = n;
        return 0;
}

int rsd_hwmon_parse_gvd(const uint8_t *d, size_t n, rsd_hwmon_gvd *ret) {
        rsd_hwmon_gvd g = { 0 };

        if (!d || n < 70)
                return -EBADMSG;
        snprintf(g.firmware, sizeof(g.firmware), "%u.%u.%u.%u", d[15], d[14], d[13], d[12]);
        for (int i = 0; i < 6; i++) {
                snprintf(g.serial + 2 * i, sizeof(g.serial) - 2 * i, "%02X", d[48 + i]);
                snprintf(g.asic_serial + 2 * i, sizeof(g.asic_serial) - 2 * i, "%02X", d[64 + i]);
        }
        *ret = g;
        return 0;
}

int rsd_hwmon_parse_depth_units(const uint8_t *d, size_t n, double *ret) {
        uint32_t um;

        if (!d || n < 4)
                return -EBADMSG;
        um = le32(d);
        if (um < 1 || um > 10000)
                return -EBADMSG;
        *ret = um * 1e-6;
        return 0;
}

uint32_t rsd_crc32(const uint8_t *p, size_t n) {
        static uint32_t table[256];
        static int ready;
        uint32_t c = 0xFFFFFFFFu;

        if (!ready) {   /* idempotent, so a race between threads only repeats the work */
                for (uint32_t i = 0; i < 256; i++) {
                        uint32_t v = i;
                        for (int k = 0; k < 8; k++)
                                v = v & 1 ? 0xEDB88320u ^ (v >> 1) : v >> 1;
                        table[i] = v;
                }
                ready = 1;
        }
        for (size_t i = 0; i < n; i++)
                c = table[(c ^ p[i]) & 0xFF] ^ (c >> 8);
        return c ^ 0xFFFFFFFFu;
}

int rsd_calib_parse_header(const uint8_t *t, size_t n, rsd_calib_header *ret) {
        rsd_calib_header h;

        if (!t || n < 16)
                return -EBADMSG;
        h.version = (uint16_t) (t[0] << 8 | t[1]);
        h.type = (uint16_t) (t[2] | t[3] << 8);
        h.size = le32(t + 4);
        h.param = le32(t + 8);
        h.crc32 = le32(t + 12);
        if (h.size == 0 || h.size > n - 16)
                return -EBADMSG;
        if (rsd_crc32(t + 16, h.size) != h.crc32)
                return -EILSEQ;
        *ret = h;
        return 0;
}

static bool rect_ok(const double r[4]) {
        for (int i = 0; i < 4; i++)
                if (!isfinite(r[i]))
                        return false;
        return r[0] > 0 && r[1] > 0 && r[2] > 0 && r[3] > 0;
}

int rsd_calib_parse_depth(const uint8_t *t, size_t n, rsd_calib_depth *ret) {
        rsd_calib_header h;
        rsd_calib_depth c = { 0 };
        double b;
        int r;

        r = rsd_calib_parse_header(t, n, &h);
        if (r < 0)
                return r;
        if (h.type != RSD_CALIB_TABLE_DEPTH || 16 + (size_t) h.size < 512)
                return -EBADMSG;
        b = fabs((double) lef(t + 160));
        if (!isfinite(b) || b < 1 || b > 1000)
                return -EBADMSG;
        c.baseline_m = b / 1000.0;
        for (int i = 0; i < 16; i++) {
                for (int k = 0; k < 4; k++)
                        c.rect[i][k] = lef(t + 256 + 16 * i + 4 * k);
                c.valid[i] = rect_ok(c.rect[i]);
        }
        if (!c.valid[0])
                return -EBADMSG;
        *ret = c;
        return 0;
}

/* rect_params order; entries 10 and 11 are unused. */
static const int rect_res[16][2] = {
        { 1920, 1080 }, { 1280, 720 }, { 640, 480 }, { 848, 480 }, { 640, 360 }, { 424, 240 },
        { 320, 240 }, { 480, 270 }, { 1280, 800 }, { 960, 540 }, { 0, 0 }, { 0, 0 },
        { 640, 400 }, { 576, 576 }, { 720, 720 }, { 1152, 1152 },
};

int rsd_calib_depth_intrinsics(const rsd_calib_depth *c, int width, int height, rsd_intrinsics *ret) {
        if (!c || width <= 0 || height <= 0)
                return -EINVAL;
        for (int i = 0; i < 16; i++)
                if (rect_res[i][0] == width && rect_res[i][1] == height && c->valid[i]) {
                        *ret = (rsd_intrinsics) { width, height, c->rect[i][0], c->rect[i][1], c->rect[i][2], c->rect[i][3] };
                        return 0;
                }
        if (width == 848 && height == 100 && c->valid[3]) {
                *ret = (rsd_intrinsics) { width, height, c->rect[3][0], c->rect[3][1], c->rect[3][2], c->rect[3][3] - 190 };
                return 0;
        }
        rsd_d4xx_scale_from_1080(c->rect[0], width, height, ret);
        return 0;
}
