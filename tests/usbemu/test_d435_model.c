/* Self-checks of the emulated D435's model (no USB): the descriptor set is well formed
 * and says what realsense-usb.md says, probe/commit negotiates, the HW monitor answers
 * with a calibration table whose CRC holds, and payloads carry the right header. */
#include "d435_model.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "tests/unit/check.h"

static uint16_t g16(const uint8_t *p) {
        return (uint16_t) (p[0] | p[1] << 8);
}

static uint32_t g32(const uint8_t *p) {
        return (uint32_t) p[0] | (uint32_t) p[1] << 8 | (uint32_t) p[2] << 16 | (uint32_t) p[3] << 24;
}

static void check_config(const rsd_d435_model_opts *o) {
        uint8_t buf[8192], dev[18];
        int n = rsd_d435_config_descriptor(o, buf, sizeof(buf));
        CHECK(n > 0);
        CHECK(rsd_d435_config_descriptor(o, buf, 100) == -ENOBUFS);
        CHECK(rsd_d435_device_descriptor(o, dev, sizeof(dev)) == 18);
        CHECK(g16(dev + 2) == (o->usb2 ? 0x0210 : 0x0320));
        CHECK(dev[4] == 0xEF && dev[5] == 0x02 && dev[6] == 0x01);
        CHECK(g16(buf + 2) == n);
        int ifaces = 0, iads = 0, frames_z16 = 0, eps = 0, cur_if = -1, companions = 0;
        bool seen_848 = false, seen_xu = false, seen_d16 = false;
        for (int off = 0; off < n;) {
                const uint8_t *d = buf + off;
                CHECK(d[0] >= 2 && off + d[0] <= n);
                if (d[0] < 2)
                        break;
                if (d[1] == 0x04)
                        ifaces++, cur_if = d[2];
                if (d[1] == 0x0B)
                        iads++;
                if (d[1] == 0x30)
                        { companions++; CHECK(d[2] == 15 || d[2] == 0); }
                if (d[1] == 0x05) {
                        eps++;
                        if (d[3] == 0x02)
                                CHECK(g16(d + 4) == (o->usb2 ? 512 : 1024));
                }
                if (d[1] == 0x24 && d[2] == 0x06 && cur_if == 0) {
                        static const uint8_t guid[16] = { 0xCB, 0x6C, 0x60, 0xC9, 0x4C, 0x59, 0x25, 0x4D,
                                                          0xAF, 0x47, 0xCC, 0xC4, 0x96, 0x43, 0x59, 0x95 };
                        seen_xu = d[3] == 3 && memcmp(d + 4, guid, 16) == 0;
                }
                if (d[1] == 0x24 && d[2] == 0x10 && cur_if == 1)
                        seen_d16 = d[5] == (o->mainline_z16_guid ? 'Z' : 'P');
                if (d[1] == 0x24 && d[2] == 0x11 && cur_if == 1) {
                        frames_z16++;
                        if (g16(d + 5) == 848 && g16(d + 7) == 480)
                                seen_848 = true;
                        CHECK(d[0] == 26 + 4 * d[21]);
                        CHECK(g32(d + 22) == (uint32_t) g16(d + 5) * 2);
                }
                off += d[0];
        }
        CHECK(ifaces == 5);
        CHECK(buf[4] == 5);
        CHECK(iads == 2);
        CHECK(eps == 4);
        CHECK(companions == (o->usb2 ? 0 : 4));
        CHECK(seen_xu);
        CHECK(seen_d16);
        CHECK(seen_848 == !o->usb2);
        const rsd_d435_mode *t;
        CHECK(frames_z16 == rsd_d435_modes(o, RSD_D435_DEPTH, &t, NULL));
}

static void put32le(uint8_t *p, uint32_t v) {
        p[0] = (uint8_t) v, p[1] = (uint8_t) (v >> 8), p[2] = (uint8_t) (v >> 16), p[3] = (uint8_t) (v >> 24);
}

static int ctl(rsd_d435_model *m, uint8_t type, uint8_t req, uint16_t val, uint16_t idx, uint8_t *d, uint16_t len) {
        return rsd_d435_model_control(m, type, req, val, idx, d, len);
}

static void check_live(void) {
        rsd_d435_model_opts o = { 0 };
        rsd_d435_model *m;
        uint8_t b[1024], p[48];
        CHECK(rsd_d435_model_new(&o, &m) == 0);

        /* probe/commit 424x240@30 on the depth interface */
        const rsd_d435_mode *t;
        int n = rsd_d435_modes(&o, RSD_D435_DEPTH, &t, NULL), fi = 0;
        for (int i = 0; i < n; i++)
                if (t[i].width == 424)
                        fi = i + 1;
        CHECK(ctl(m, 0xA1, 0x83, 0x0100, 1, p, 48) == 48);
        memset(p, 0, sizeof(p));
        p[0] = 1, p[2] = 1, p[3] = (uint8_t) fi;
        p[4] = 0x15, p[5] = 0x16, p[6] = 0x05;   /* 333333 = 30 fps */
        CHECK(ctl(m, 0x21, 0x01, 0x0100, 1, p, 48) == 48);
        memset(p, 0, sizeof(p));
        CHECK(ctl(m, 0xA1, 0x81, 0x0100, 1, p, 48) == 48);
        CHECK(g32(p + 18) == 424 * 240 * 2);
        CHECK(g32(p + 22) == 424 * 240 * 2 + 112);
        CHECK(ctl(m, 0x21, 0x01, 0x0100, 1, p, 34) == -EPIPE);   /* wrong length for UVC 1.5 */
        CHECK(ctl(m, 0x21, 0x01, 0x0200, 1, p, 48) == 48);
        CHECK(rsd_d435_model_committed(m, RSD_D435_DEPTH));
        CHECK(rsd_d435_model_frame_interval_us(m, RSD_D435_DEPTH) == 33333);

        /* payloads: header, FID toggles, faults */
        static uint8_t pay[424 * 240 * 2 + 4096];
        int fid = -1;
        for (int i = 0; i < 3; i++) {
                int r = rsd_d435_model_payload(m, RSD_D435_DEPTH, 1000 + 33333u * i, pay, sizeof(pay));
                CHECK(r == 424 * 240 * 2 + 112);
                CHECK(pay[0] == 112);
                CHECK((pay[1] & 0x02) && !(pay[1] & 0x40));
                CHECK(fid < 0 || (pay[1] & 1) != fid);
                fid = pay[1] & 1;
                CHECK(g32(pay + 12) == 0x80000001u && g32(pay + 28) == (uint32_t) i + 1);
        }
        CHECK(rsd_d435_model_payload(m, RSD_D435_DEPTH, 0, pay, 1000) == -EOVERFLOW);
        CHECK(rsd_d435_model_payload(m, RSD_D435_DEPTH, 0, pay, 16384) == 16384);   /* chunked */
        CHECK(rsd_d435_model_mid_frame(m, RSD_D435_DEPTH));
        while (rsd_d435_model_mid_frame(m, RSD_D435_DEPTH))
                CHECK(rsd_d435_model_payload(m, RSD_D435_DEPTH, 0, pay, 16384) > 0);
        CHECK(rsd_d435_model_fault(m, RSD_D435_DEPTH, RSD_D435_FAULT_FID, 1) == 0);
        int r1 = rsd_d435_model_payload(m, RSD_D435_DEPTH, 0, pay, sizeof(pay));
        int f1 = pay[1] & 1;
        CHECK(r1 == 424 * 240 + 112 && !(pay[1] & 2));
        CHECK(rsd_d435_model_mid_frame(m, RSD_D435_DEPTH));
        int r2 = rsd_d435_model_payload(m, RSD_D435_DEPTH, 0, pay, sizeof(pay));
        CHECK(r2 == 424 * 240 + 112 && (pay[1] & 2) && (pay[1] & 1) != f1);
        CHECK(rsd_d435_model_fault(m, RSD_D435_DEPTH, RSD_D435_FAULT_STALL, 1) == 0);
        CHECK(rsd_d435_model_payload(m, RSD_D435_DEPTH, 0, pay, sizeof(pay)) == -EPIPE);
        CHECK(rsd_d435_model_payload(m, RSD_D435_DEPTH, 0, pay, sizeof(pay)) == -EPIPE);
        CHECK(rsd_d435_model_clear_halt(m, RSD_D435_DEPTH) == 0);
        CHECK(rsd_d435_model_payload(m, RSD_D435_DEPTH, 0, pay, sizeof(pay)) > 0);

        /* several payloads per frame: each with a header, one FID, EOF on the last; a FID
         * fault toggles at the middle, a short frame ends there */
        CHECK(rsd_d435_model_set_payload_size(m, 100) == -EINVAL);
        CHECK(rsd_d435_model_set_payload_size(m, 16384) == 0);
        memset(p, 0, sizeof(p));
        p[0] = 1, p[2] = 1, p[3] = (uint8_t) fi;
        put32le(p + 4, 333333);
        CHECK(ctl(m, 0x21, 0x01, 0x0200, 1, p, 48) == 48);
        CHECK(ctl(m, 0xA1, 0x81, 0x0200, 1, p, 48) == 48);
        CHECK(g32(p + 22) == 16384);
        CHECK(rsd_d435_model_max_payload(m, RSD_D435_DEPTH) == 16384);
        for (int fault = -1; fault <= RSD_D435_FAULT_SHORT; fault++) {
                if (fault >= 0)
                        CHECK(rsd_d435_model_fault(m, RSD_D435_DEPTH, (rsd_d435_fault) fault, 1) == 0);
                size_t data = 0;
                int np = 0, eofs = 0, errs = 0, toggles = 0, fid0 = -1, prev = -1;
                do {
                        int r = rsd_d435_model_payload(m, RSD_D435_DEPTH, 0, pay, sizeof(pay));
                        CHECK(r > 112 && r <= 16384 && pay[0] == 112);
                        if (r <= 112)
                                break;
                        data += (size_t) r - 112;
                        np++;
                        eofs += !!(pay[1] & 2);
                        errs += !!(pay[1] & 0x40);
                        if (fid0 < 0)
                                fid0 = pay[1] & 1;
                        if (prev >= 0 && (pay[1] & 1) != prev)
                                toggles++;
                        prev = pay[1] & 1;
                } while (rsd_d435_model_mid_frame(m, RSD_D435_DEPTH) && np < 100);
                size_t fs = 424 * 240 * 2;
                switch (fault) {
                case -1: CHECK(data == fs && eofs == 1 && np == 13 && !errs && !toggles); break;
                case RSD_D435_FAULT_ERR: CHECK(data == fs && eofs == 1 && errs == 1); break;
                case RSD_D435_FAULT_NOEOF: CHECK(data == fs && eofs == 0); break;
                case RSD_D435_FAULT_FID: CHECK(data == fs && eofs == 1 && toggles == 1); break;
                case RSD_D435_FAULT_SHORT: CHECK(data == fs / 2 && eofs == 1); break;
                }
        }
        CHECK(rsd_d435_model_set_payload_size(m, 0) == 0);

        /* HW monitor: GVD and table 25 */
        memset(b, 0, sizeof(b));
        b[0] = 20, b[2] = 0xAB, b[3] = 0xCD, b[4] = 0x10;
        CHECK(ctl(m, 0x21, 0x01, 0x0100, 0x0300, b, 1024) == 1024);
        CHECK(ctl(m, 0xA1, 0x81, 0x0100, 0x0300, b, 1024) == 1024);
        CHECK(g32(b) == 0x10 && g32(b + 1020) == 256);
        CHECK(b[4 + 15] == 5 && b[4 + 14] == 12 && b[4 + 48] == 0x83 && b[4 + 53] == 0x61);
        memset(b, 0, sizeof(b));
        b[0] = 20, b[2] = 0xAB, b[3] = 0xCD, b[4] = 0x15, b[8] = 25;
        CHECK(ctl(m, 0x21, 0x01, 0x0100, 0x0300, b, 1024) == 1024);
        CHECK(ctl(m, 0xA1, 0x81, 0x0100, 0x0300, b, 1024) == 1024);
        CHECK(g32(b) == 0x15 && g32(b + 1020) == 512);
        const uint8_t *tab = b + 4;
        CHECK(g16(tab + 2) == 25 && g32(tab + 4) == 496);
        CHECK(g32(tab + 12) == rsd_d435_crc32(tab + 16, 496));
        float bl;
        memcpy(&bl, tab + 160, 4);
        CHECK(bl > 50.16f && bl < 50.18f);
        float fx;
        memcpy(&fx, tab + 256 + 16 * 5, 4);   /* 424x240 */
        CHECK(fx > 200 && fx < 220);

        /* controls */
        uint8_t v[4] = { 0 };
        CHECK(ctl(m, 0xA1, 0x83, 0x0400, 0x0300, v, 2) == 2 && g16(v) == 360);
        CHECK(ctl(m, 0xA1, 0x87, 0x0400, 0x0200, v, 2) == 2 && g16(v) == 16);   /* PU gain default */
        v[0] = 0, v[1] = 0x10;
        CHECK(ctl(m, 0x21, 0x01, 0x0400, 0x0200, v, 2) == -EPIPE);              /* 4096: out of range */
        CHECK(ctl(m, 0xA1, 0x81, 0x0200, 0x0000, v, 1) == 1 && v[0] == 0x04);
        v[0] = 0;
        CHECK(ctl(m, 0x21, 0x01, 0x0200, 0x0300, v, 1) == 1);                   /* emitter off */
        CHECK(ctl(m, 0xA1, 0x81, 0x0200, 0x0300, v, 1) == 1 && v[0] == 0);
        CHECK(ctl(m, 0xA1, 0x81, 0x0900, 0x0300, v, 1) == -EPIPE);              /* unknown selector */

        /* strings */
        CHECK(ctl(m, 0x80, 0x06, 0x0303, 0x0409, b, 255) == 2 + 24);
        CHECK(b[2] == '8');
        rsd_d435_model_free(m);
}

int main(void) {
        for (int usb2 = 0; usb2 < 2; usb2++)
                for (int z = 0; z < 2; z++) {
                        rsd_d435_model_opts o = { .usb2 = usb2, .mainline_z16_guid = z };
                        check_config(&o);
                        o.pid = RSD_D435_PID_D415;
                        check_config(&o);
                }
        check_live();
        return check_report("test_d435_model");
}
