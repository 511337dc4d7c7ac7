/* Plain libusb against the emulated D435, run as the child of rsd-usbemu (so it goes
 * through umockdev's preload and the harness's ioctl handler in another process):
 * enumeration and descriptors, strings, open/claim with kernel-driver detach, the HW
 * monitor, probe/commit, bulk payloads (header, length, FID, pacing), a STALL and its
 * clear, async transfers with cancellation, and unplug/replug through hotplug.
 *
 * Needs $RSD_USBEMU_CONTROL (rsd-usbemu --control PATH) for the fault and hotplug parts.
 * Exit 0 = pass, 1 = fail, 77 = skipped (not under the harness). */
#include <errno.h>
#include <libusb.h>
#include <poll.h>
#include <stdbool.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <time.h>
#include <unistd.h>

#include "emu_control.h"

#include "tests/unit/check.h"

/* CHECK_INT that names the libusb error */
#define CHECK_RC(expr, want) do { \
        int rc_ = (expr); \
        if (rc_ != (want)) { \
                fprintf(stderr, "%s:%d: %s = %d (%s), want %d\n", __FILE__, __LINE__, #expr, rc_, \
                        rc_ < 0 ? libusb_error_name(rc_) : "", (want)); \
                check_failed_count++; \
        } \
} while (0)

#define FRAME_BYTES (424 * 240 * 2)
#define HDR 112
#define BUF_BYTES ((HDR + FRAME_BYTES + 1023) / 1024 * 1024)

static uint32_t g32(const uint8_t *p) {
        return (uint32_t) p[0] | (uint32_t) p[1] << 8 | (uint32_t) p[2] << 16 | (uint32_t) p[3] << 24;
}

static double now_ms(void) {
        struct timespec ts;
        clock_gettime(CLOCK_MONOTONIC, &ts);
        return ts.tv_sec * 1e3 + ts.tv_nsec / 1e6;
}

/* One command to the harness; returns 0 when it answered "ok". */
static int harness(const char *cmd) {
        char reply[512];
        int r = rsd_usbemu_command(cmd, reply, sizeof(reply));
        fprintf(stderr, "harness %s: %s", cmd, reply);
        return r;
}

static int ctrl(libusb_device_handle *h, uint8_t type, uint8_t req, uint16_t val, uint16_t idx,
                uint8_t *d, uint16_t len) {
        return libusb_control_transfer(h, type, req, val, idx, d, len, 1000);
}

static void put32(uint8_t *p, uint32_t v) {
        p[0] = (uint8_t) v, p[1] = (uint8_t) (v >> 8), p[2] = (uint8_t) (v >> 16), p[3] = (uint8_t) (v >> 24);
}

/* Finds the 424x240 frame index in the depth VS interface's class descriptors. */
static int find_frame(const struct libusb_interface_descriptor *vs, int w, int h, bool *frame_based) {
        const uint8_t *e = vs->extra;
        for (int off = 0; off + 2 < vs->extra_length && e[off] >= 3; off += e[off]) {
                const uint8_t *d = e + off;
                if (d[1] == 0x24 && d[2] == 0x10)
                        *frame_based = d[5] == 'P' || d[5] == 'Z';
                if (d[1] == 0x24 && (d[2] == 0x11 || d[2] == 0x05) &&
                    (d[5] | d[6] << 8) == w && (d[7] | d[8] << 8) == h)
                        return d[3];
        }
        return -1;
}

static int hotplug_arrived, hotplug_left;

static int hotplug_cb(libusb_context *ctx, libusb_device *dev, libusb_hotplug_event ev, void *user) {
        if (ev == LIBUSB_HOTPLUG_EVENT_DEVICE_ARRIVED)
                hotplug_arrived++;
        else
                hotplug_left++;
        return 0;
}

typedef struct xfer_state {
        int done;
        enum libusb_transfer_status status;
        int actual;
} xfer_state;

static void LIBUSB_CALL xfer_cb(struct libusb_transfer *t) {
        xfer_state *s = t->user_data;
        s->done = 1;
        s->status = t->status;
        s->actual = t->actual_length;
}

static void pump(libusb_context *ctx, int *flag, int want, double timeout_ms) {
        double end = now_ms() + timeout_ms;
        struct timeval tv = { 0, 10000 };
        while (*flag < want && now_ms() < end)
                libusb_handle_events_timeout_completed(ctx, &tv, NULL);
}

static int probe_commit(libusb_device_handle *h, int frame) {
        uint8_t p[48];
        memset(p, 0, sizeof(p));
        p[0] = 1;
        p[2] = 1;
        p[3] = (uint8_t) frame;
        put32(p + 4, 333333);
        if (ctrl(h, 0x21, 0x01, 0x0100, 1, p, 48) != 48)
                return -1;
        memset(p, 0, sizeof(p));
        if (ctrl(h, 0xA1, 0x81, 0x0100, 1, p, 48) != 48)
                return -1;
        CHECK(g32(p + 18) == FRAME_BYTES);
        CHECK(g32(p + 22) == HDR + FRAME_BYTES);
        CHECK(g32(p + 4) == 333333);
        return ctrl(h, 0x21, 0x01, 0x0200, 1, p, 48) == 48 ? 0 : -1;
}

int main(void) {
        libusb_context *ctx;
        libusb_device **list;
        libusb_device *dev = NULL;
        libusb_device_handle *h;
        struct libusb_device_descriptor dd;
        struct libusb_config_descriptor *cfg;
        unsigned char s[64];
        static uint8_t buf[BUF_BYTES], buf2[BUF_BYTES];
        int n, actual;

        if (!getenv("UMOCKDEV_DIR")) {
                fprintf(stderr, "SKIP: run under rsd-usbemu\n");
                return 77;
        }
        CHECK_RC(libusb_init(&ctx), 0);
        n = (int) libusb_get_device_list(ctx, &list);
        for (int i = 0; i < n; i++) {
                libusb_get_device_descriptor(list[i], &dd);
                if (dd.idVendor == 0x8086 && dd.idProduct == 0x0B07)
                        dev = libusb_ref_device(list[i]);
        }
        libusb_free_device_list(list, 1);
        if (!dev) {
                fprintf(stderr, "FAIL: no 8086:0b07 among %d devices\n", n);
                return 1;
        }
        libusb_get_device_descriptor(dev, &dd);
        CHECK(dd.bcdUSB == 0x0320);
        CHECK(dd.bDeviceClass == 0xEF);
        CHECK(libusb_get_device_speed(dev) == LIBUSB_SPEED_SUPER);
        CHECK_RC(libusb_get_active_config_descriptor(dev, &cfg), 0);
        CHECK(cfg->bNumInterfaces == 5);
        const struct libusb_interface_descriptor *vs = &cfg->interface[1].altsetting[0];
        CHECK(vs->bInterfaceClass == 0x0E && vs->bInterfaceSubClass == 0x02);
        CHECK(vs->bNumEndpoints == 1 && vs->endpoint[0].bEndpointAddress == 0x82);
        CHECK(vs->endpoint[0].wMaxPacketSize == 1024);
        bool frame_based = false;
        int frame = find_frame(vs, 424, 240, &frame_based);
        CHECK(frame > 0 && frame_based);
        libusb_free_config_descriptor(cfg);

        CHECK_RC(libusb_open(dev, &h), 0);
        n = libusb_get_string_descriptor_ascii(h, dd.iSerialNumber, s, sizeof(s));
        CHECK(n == 12 && memcmp(s, "838212073161", 12) == 0);
        CHECK_RC(libusb_set_auto_detach_kernel_driver(h, 1), 0);
        CHECK_RC(libusb_claim_interface(h, 0), 0);
        CHECK_RC(libusb_claim_interface(h, 1), 0);

        /* HW monitor: GVD */
        uint8_t hw[1024] = { 20, 0, 0xAB, 0xCD, 0x10 };
        CHECK_RC(ctrl(h, 0x21, 0x01, 0x0100, 0x0300, hw, 1024), 1024);
        memset(hw, 0, sizeof(hw));
        CHECK_RC(ctrl(h, 0xA1, 0x81, 0x0100, 0x0300, hw, 1024), 1024);
        CHECK(g32(hw) == 0x10 && hw[4 + 15] == 5 && hw[4 + 14] == 12);
        /* an unknown XU selector stalls */
        CHECK_RC(ctrl(h, 0xA1, 0x81, 0x0900, 0x0300, hw, 1), LIBUSB_ERROR_PIPE);

        /* probe/commit 424x240@30, then one payload */
        uint8_t p[48];
        CHECK_RC(ctrl(h, 0xA1, 0x83, 0x0100, 1, p, 48), 48);
        CHECK(probe_commit(h, frame) == 0);
        CHECK_RC(libusb_clear_halt(h, 0x82), 0);
        CHECK_RC(libusb_bulk_transfer(h, 0x82, buf, sizeof(buf), &actual, 2000), 0);
        CHECK(actual == HDR + FRAME_BYTES);
        CHECK(buf[0] == HDR && (buf[1] & 0x02) && !(buf[1] & 0x40) && (buf[1] & 0x0C) == 0x0C);
        CHECK(g32(buf + 12) == 0x80000001u);
        uint32_t counter = g32(buf + 12 + 16);
        double t1 = now_ms();
        CHECK_RC(libusb_bulk_transfer(h, 0x82, buf2, sizeof(buf2), &actual, 2000), 0);
        double dt = now_ms() - t1;
        CHECK(actual == HDR + FRAME_BYTES);
        CHECK((buf2[1] & 1) != (buf[1] & 1));          /* FID toggled */
        CHECK(g32(buf2 + 12 + 16) == counter + 1);     /* frame_counter */
        CHECK(dt > 15 && dt < 500);                    /* paced at ~33 ms */
        /* the scene: a valid depth pixel in the middle of the box (0.9 m) */
        uint16_t z = (uint16_t) (buf2[HDR + 2 * (120 * 424 + 212)] | buf2[HDR + 2 * (120 * 424 + 212) + 1] << 8);
        CHECK(z == 0 || (z > 850 && z < 950));
        fprintf(stderr, "payload %d bytes, frame %u, %.1f ms apart, z(212,120) = %u mm\n", actual,
                counter, dt, z);

        /* a buffer smaller than the payload: whole packets now, the rest (no header) next */
        static uint8_t big[10 * 65536];
        int total = 0, chunks = 0;
        do {
                CHECK_RC(libusb_bulk_transfer(h, 0x82, big + total, 65536, &actual, 2000), 0);
                if (chunks == 0)
                        CHECK(actual == 65536 && big[0] == HDR);
                total += actual;
                chunks++;
        } while (actual == 65536 && chunks < 10);
        CHECK(total == HDR + FRAME_BYTES && chunks == 4);
        /* a buffer that is not a multiple of wMaxPacketSize and too small: babble */
        CHECK_RC(libusb_bulk_transfer(h, 0x82, buf, 1000, &actual, 2000), LIBUSB_ERROR_OVERFLOW);

        if (getenv("RSD_USBEMU_CONTROL")) {
                /* a STALL: the transfer fails with PIPE until clear_halt */
                CHECK_RC(harness("fault stall 1"), 0);
                CHECK_RC(libusb_bulk_transfer(h, 0x82, buf, sizeof(buf), &actual, 2000), LIBUSB_ERROR_PIPE);
                CHECK_RC(libusb_bulk_transfer(h, 0x82, buf, sizeof(buf), &actual, 2000), LIBUSB_ERROR_PIPE);
                CHECK_RC(libusb_clear_halt(h, 0x82), 0);
                CHECK_RC(libusb_bulk_transfer(h, 0x82, buf, sizeof(buf), &actual, 2000), 0);
                CHECK(actual == HDR + FRAME_BYTES);
                /* an ERR frame */
                CHECK_RC(harness("fault err 1"), 0);
                CHECK_RC(libusb_bulk_transfer(h, 0x82, buf, sizeof(buf), &actual, 2000), 0);
                CHECK(buf[1] & 0x40);
                CHECK(buf[HDR] == 0xDE && buf[HDR + 1] == 0xFA);   /* RSD_D435_POISON */
                uint8_t ec = 0xFF;
                CHECK_RC(ctrl(h, 0xA1, 0x81, 0x0600, 1, &ec, 1), 1);
                CHECK(ec == 3);
        }

        /* async: two in flight, one cancelled */
        struct libusb_transfer *t[2];
        xfer_state st[2] = { { 0 } };
        for (int i = 0; i < 2; i++) {
                t[i] = libusb_alloc_transfer(0);
                libusb_fill_bulk_transfer(t[i], h, 0x82, i ? buf2 : buf, BUF_BYTES, xfer_cb, &st[i], 2000);
                CHECK_RC(libusb_submit_transfer(t[i]), 0);
        }
        pump(ctx, &st[0].done, 1, 2000);
        CHECK(st[0].done && st[0].status == LIBUSB_TRANSFER_COMPLETED && st[0].actual == HDR + FRAME_BYTES);
        if (!st[1].done) {
                CHECK_RC(libusb_cancel_transfer(t[1]), 0);
                pump(ctx, &st[1].done, 1, 2000);
                CHECK(st[1].done && (st[1].status == LIBUSB_TRANSFER_CANCELLED || st[1].status == LIBUSB_TRANSFER_COMPLETED));
        }

        if (getenv("RSD_USBEMU_CONTROL") && libusb_has_capability(LIBUSB_CAP_HAS_HOTPLUG)) {
                libusb_hotplug_callback_handle hp;
                CHECK_RC(libusb_hotplug_register_callback(ctx, LIBUSB_HOTPLUG_EVENT_DEVICE_ARRIVED | LIBUSB_HOTPLUG_EVENT_DEVICE_LEFT,
                                                          0, 0x8086, 0x0B07, LIBUSB_HOTPLUG_MATCH_ANY, hotplug_cb,
                                                          NULL, &hp), 0);
                /* unplug with a transfer in flight (not reaped before: libusb reaps only in
                 * handle_events): it ends with NO_DEVICE */
                xfer_state u = { 0 };
                libusb_fill_bulk_transfer(t[0], h, 0x82, buf, BUF_BYTES, xfer_cb, &u, 0);
                CHECK_RC(libusb_submit_transfer(t[0]), 0);
                CHECK_RC(harness("unplug"), 0);
                pump(ctx, &hotplug_left, 1, 5000);
                CHECK(hotplug_left == 1);
                fprintf(stderr, "hotplug: %d left, %d arrived\n", hotplug_left, hotplug_arrived);
                pump(ctx, &u.done, 1, 3000);
                CHECK(u.done && (u.status == LIBUSB_TRANSFER_NO_DEVICE || u.status == LIBUSB_TRANSFER_COMPLETED));
                fprintf(stderr, "in-flight transfer at unplug: status %d\n", u.status);
                CHECK_RC(libusb_bulk_transfer(h, 0x82, buf, sizeof(buf), &actual, 500), LIBUSB_ERROR_NO_DEVICE);
                libusb_release_interface(h, 1);
                libusb_release_interface(h, 0);
                libusb_close(h);
                h = NULL;
                libusb_unref_device(dev);
                dev = NULL;

                CHECK_RC(harness("plug"), 0);
                pump(ctx, &hotplug_arrived, 1, 5000);
                CHECK(hotplug_arrived == 1);
                h = libusb_open_device_with_vid_pid(ctx, 0x8086, 0x0B07);
                CHECK(h != NULL);
                if (h) {
                        CHECK_RC(libusb_claim_interface(h, 0), 0);
                        CHECK_RC(libusb_claim_interface(h, 1), 0);
                        CHECK(probe_commit(h, frame) == 0);
                        CHECK_RC(libusb_bulk_transfer(h, 0x82, buf, sizeof(buf), &actual, 2000), 0);
                        CHECK(actual == HDR + FRAME_BYTES);
                        CHECK(g32(buf + 12 + 16) == 1);   /* frame counter from power-on */
                        /* HWRST: no reply; the camera re-enumerates */
                        uint8_t rst[1024] = { 20, 0, 0xAB, 0xCD, 0x20 };
                        CHECK_RC(ctrl(h, 0x21, 0x01, 0x0100, 0x0300, rst, 1024), 1024);
                        pump(ctx, &hotplug_left, 2, 5000);
                        pump(ctx, &hotplug_arrived, 2, 5000);
                        CHECK(hotplug_left == 2 && hotplug_arrived == 2);
                }
                libusb_hotplug_deregister_callback(ctx, hp);
        } else {
                fprintf(stderr, "note: no hotplug part (no control socket or no hotplug capability)\n");
        }

        libusb_free_transfer(t[0]);
        libusb_free_transfer(t[1]);
        if (h) {
                libusb_release_interface(h, 1);
                libusb_release_interface(h, 0);
                libusb_close(h);
        }
        if (dev)
                libusb_unref_device(dev);
        libusb_exit(ctx);
        if (check_failed_count) {
                fprintf(stderr, "FAIL: %d checks failed\n", check_failed_count);
                return 1;
        }
        fprintf(stderr, "PASS\n");
        return 0;
}
