/* The HW-monitor codec, GVD and calibration-table parsing (daemon/device/usb/hwmon.c), on
 * hand-made bytes (bad CRC, truncation, error replies) and against the emulated D435's
 * depth XU (tests/usbemu). */
#include <errno.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "check.h"
#include "d435_model.h"
#include "daemon/device/usb/hwmon.h"

static void put32(uint8_t *p, uint32_t v) {
        for (int i = 0; i < 4; i++)
                p[i] = (uint8_t) (v >> (8 * i));
}

static void putf(uint8_t *p, float f) {
        uint32_t u;
        memcpy(&u, &f, 4);
        put32(p, u);
}

static void test_codec(void) {
        uint8_t b[RSD_HWMON_BUF];
        const uint32_t p[4] = { 25, 0, 0, 0 };
        const uint8_t *d;
        size_t n;
        int32_t code = 0;

        CHECK_INT(rsd_hwmon_encode(RSD_HWMON_GETINTCAL, p, NULL, 0, b), 24);
        CHECK_INT(b[0] | b[1] << 8, 20);
        CHECK_INT(b[2] | b[3] << 8, 0xCDAB);
        CHECK_INT(b[4], 0x15);
        CHECK_INT(b[8], 25);
        CHECK_INT(b[1023], 0);
        uint8_t data[1001] = { 7 };
        CHECK_INT(rsd_hwmon_encode(0x2B, p, data, 1000, b), 1024);
        CHECK_INT(b[24], 7);
        CHECK_INT(rsd_hwmon_encode(0x2B, p, data, 1001, b), -EMSGSIZE);

        memset(b, 0, sizeof(b));
        put32(b, 0x10);
        put32(b + 1020, 100);
        CHECK_INT(rsd_hwmon_decode(b, sizeof(b), 0x10, &d, &n, &code), 0);
        CHECK(d == b + 4);
        CHECK_INT(n, 100);
        CHECK_INT(rsd_hwmon_decode(b, 1023, 0x10, &d, &n, &code), -EBADMSG);
        put32(b + 1020, 1017);
        CHECK_INT(rsd_hwmon_decode(b, sizeof(b), 0x10, &d, &n, &code), -EBADMSG);
        put32(b + 1020, 0);
        put32(b, (uint32_t) -1);
        CHECK_INT(rsd_hwmon_decode(b, sizeof(b), 0x10, &d, &n, &code), -EREMOTEIO);
        CHECK_INT(code, -1);
        put32(b, 0x11);
        CHECK_INT(rsd_hwmon_decode(b, sizeof(b), 0x10, &d, &n, &code), -EBADMSG);
}

static void test_gvd(void) {
        uint8_t d[200] = { 0 };
        rsd_hwmon_gvd g;

        d[12] = 100; d[13] = 7; d[14] = 12; d[15] = 5;
        const uint8_t ser[6] = { 0x83, 0x82, 0x12, 0x07, 0x31, 0x61 };
        memcpy(d + 48, ser, 6);
        CHECK_INT(rsd_hwmon_parse_gvd(d, sizeof(d), &g), 0);
        CHECK_STR(g.firmware, "5.12.7.100");
        CHECK_STR(g.serial, "838212073161");
        CHECK_INT(rsd_hwmon_parse_gvd(d, 60, &g), -EBADMSG);
}

static void test_crc(void) {
        CHECK_INT(rsd_crc32((const uint8_t *) "123456789", 9), 0xCBF43926u);
        CHECK_INT(rsd_crc32(NULL, 0), 0);
        uint8_t x[300];
        for (int i = 0; i < 300; i++)
                x[i] = (uint8_t) (i * 13);
        CHECK_INT(rsd_crc32(x, 300), rsd_d435_crc32(x, 300));
}

/* A table 25 by the documented layout. */
static size_t make_table(uint8_t *t, float baseline) {
        memset(t, 0, 576);
        t[0] = 0x02; t[1] = 0x00;                  /* version, big-endian */
        t[2] = 25;
        put32(t + 4, 576 - 16);
        putf(t + 160, baseline);
        const float r[16][4] = {
                { 1350, 1351, 960, 540 }, { 900, 901, 640, 360 }, { 600, 601, 320, 240 }, { 430, 431, 424, 240 },
        };
        for (int i = 0; i < 16; i++)
                for (int k = 0; k < 4; k++)
                        putf(t + 256 + 16 * i + 4 * k, r[i][k]);
        put32(t + 12, rsd_crc32(t + 16, 576 - 16));
        return 576;
}

static void test_calib(void) {
        uint8_t t[576];
        rsd_calib_header h;
        rsd_calib_depth c;
        rsd_intrinsics in;
        size_t n = make_table(t, -50.0f);

        CHECK_INT(rsd_calib_parse_header(t, n, &h), 0);
        CHECK_INT(h.version, 0x0200);
        CHECK_INT(h.type, 25);
        CHECK_INT(rsd_calib_parse_depth(t, n, &c), 0);
        CHECK(fabs(c.baseline_m - 0.050) < 1e-9);
        CHECK_INT(rsd_calib_depth_intrinsics(&c, 848, 480, &in), 0);
        CHECK(in.fx == 430 && in.fy == 431 && in.cx == 424 && in.cy == 240);
        CHECK_INT(rsd_calib_depth_intrinsics(&c, 848, 100, &in), 0);
        CHECK(in.cy == 50);
        /* 424x240's entry is invalid (zero): scaled from 1920x1080 by max(424/1920, 240/1080) */
        CHECK_INT(rsd_calib_depth_intrinsics(&c, 424, 240, &in), 0);
        double s = 240.0 / 1080;
        CHECK(fabs(in.fx - 1350 * s) < 1e-3);
        CHECK(fabs(in.cx - (960 * s - (1920 * s - 424) / 2)) < 1e-3);
        CHECK(fabs(in.cy - 540 * s) < 1e-3);

        /* a bad CRC, a truncation, a size past the end, another table, no 1080 entry */
        t[300] ^= 1;
        CHECK_INT(rsd_calib_parse_depth(t, n, &c), -EILSEQ);
        t[300] ^= 1;
        CHECK_INT(rsd_calib_parse_depth(t, n - 1, &c), -EBADMSG);
        CHECK_INT(rsd_calib_parse_header(t, 15, &h), -EBADMSG);
        t[2] = 32;
        put32(t + 12, rsd_crc32(t + 16, 560));
        CHECK_INT(rsd_calib_parse_depth(t, n, &c), -EBADMSG);
        n = make_table(t, 50.0f);
        putf(t + 256, 0);
        put32(t + 12, rsd_crc32(t + 16, 560));
        CHECK_INT(rsd_calib_parse_depth(t, n, &c), -EBADMSG);
}

/* One command through the model's depth XU: SET_CUR then GET_CUR of 1024 bytes. */
static int xu_command(rsd_d435_model *m, uint32_t op, const uint32_t p[4], uint8_t *reply) {
        uint8_t cmd[RSD_HWMON_BUF];
        rsd_hwmon_encode(op, p, NULL, 0, cmd);
        uint16_t idx = RSD_HWMON_XU_UNIT << 8 | 0;
        if (rsd_d435_model_control(m, 0x21, 0x01, RSD_HWMON_XU_SELECTOR << 8, idx, cmd, RSD_HWMON_BUF) != RSD_HWMON_BUF)
                return -EIO;
        if (rsd_d435_model_control(m, 0xA1, 0x81, RSD_HWMON_XU_SELECTOR << 8, idx, reply, RSD_HWMON_BUF) != RSD_HWMON_BUF)
                return -EIO;
        return 0;
}

static void test_model(const rsd_d435_model_opts *o) {
        rsd_d435_model *m;
        uint8_t reply[RSD_HWMON_BUF];
        const uint8_t *d;
        size_t n;
        rsd_hwmon_gvd g;
        rsd_calib_depth c;
        rsd_intrinsics in;
        float want[4];

        CHECK_INT(rsd_d435_model_new(o, &m), 0);
        CHECK_INT(xu_command(m, RSD_HWMON_GVD, NULL, reply), 0);
        CHECK_INT(rsd_hwmon_decode(reply, sizeof(reply), RSD_HWMON_GVD, &d, &n, NULL), 0);
        CHECK_INT(rsd_hwmon_parse_gvd(d, n, &g), 0);
        CHECK_STR(g.firmware, RSD_D435_FIRMWARE);
        CHECK_STR(g.serial, rsd_d435_serial(o));

        const uint32_t p[4] = { RSD_CALIB_TABLE_DEPTH, 0, 0, 0 };
        CHECK_INT(xu_command(m, RSD_HWMON_GETINTCAL, p, reply), 0);
        CHECK_INT(rsd_hwmon_decode(reply, sizeof(reply), RSD_HWMON_GETINTCAL, &d, &n, NULL), 0);
        CHECK_INT(rsd_calib_parse_depth(d, n, &c), 0);
        CHECK(fabs(c.baseline_m * 1000 - rsd_d435_baseline_mm(o)) < 1e-3);
        const int res[][2] = { { 1280, 720 }, { 848, 480 }, { 640, 480 }, { 424, 240 } };
        for (int i = 0; i < 4; i++) {
                CHECK_INT(rsd_calib_depth_intrinsics(&c, res[i][0], res[i][1], &in), 0);
                if (rsd_d435_intrinsics(o, res[i][0], res[i][1], want) == 0)
                        CHECK(fabs(in.fx - want[0]) < 1e-3 && fabs(in.cy - want[3]) < 1e-3);
        }
        /* depth units from GET_ADV's depth table */
        const uint32_t pa[4] = { RSD_HWMON_ADV_DEPTH_TABLE, 0, 0, 0 };
        double scale = 0;
        CHECK_INT(xu_command(m, RSD_HWMON_GET_ADV, pa, reply), 0);
        CHECK_INT(rsd_hwmon_decode(reply, sizeof(reply), RSD_HWMON_GET_ADV, &d, &n, NULL), 0);
        CHECK_INT(rsd_hwmon_parse_depth_units(d, n, &scale), 0);
        CHECK(fabs(scale - 0.001) < 1e-12);
        uint8_t z[4] = { 0 };
        CHECK_INT(rsd_hwmon_parse_depth_units(z, 4, &scale), -EBADMSG);
        CHECK_INT(rsd_hwmon_parse_depth_units(z, 3, &scale), -EBADMSG);
        /* an unknown opcode answers with an error code */
        int32_t code = 0;
        CHECK_INT(xu_command(m, 0x7777, NULL, reply), 0);
        CHECK_INT(rsd_hwmon_decode(reply, sizeof(reply), 0x7777, &d, &n, &code), -EREMOTEIO);
        CHECK(code < 0);
        rsd_d435_model_free(m);
}

int main(void) {
        test_codec();
        test_gvd();
        test_crc();
        test_calib();
        test_model(&(rsd_d435_model_opts) { 0 });
        test_model(&(rsd_d435_model_opts) { .pid = 0x0AD3 });
        return check_report("usb_hwmon");
}
