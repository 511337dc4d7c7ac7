/* The libusb transport (daemon/device/usb/usb_transport_libusb.c) and the USB camera over
 * the real libusb inside a uv loop, against the emulated D435 served by
 * tests/usbemu/rsd-usbemu (umockdev): enumeration, device info, the configuration
 * descriptor rebuilt from libusb's cache (byte for byte the model's), open, claim, the HW
 * monitor, probe/commit, bulk streaming with frames on the loop, and unplug/replug through
 * libusb hotplug. Runs as the harness's child (meson registers it so); alone it skips. */
#include <errno.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <unistd.h>

#include "check.h"
#include "d435_model.h"
#include "emu_control.h"
#include "daemon/device/usb/usb_camera.h"
#include "daemon/device/usb/usb_transport.h"

/* One command to the harness, its one-line answer into reply. */
static int emu(const char *cmd, char *reply, size_t n) {
        return rsd_usbemu_command(cmd, reply, n);
}

static void test_transport(uv_loop_t *loop) {
        rsd_usb_transport *t;
        rsd_usb_device **list = NULL;
        rsd_usb_device_info info;
        rsd_d435_model_opts o = { 0 };
        uint8_t want[8192], got[8192];
        int n, found = -1;

        CHECK_INT(rsd_usb_transport_libusb_new(loop, &t), 0);
        n = t->ops->get_devices(t, &list);
        CHECK(n >= 1);
        for (int i = 0; i < n; i++)
                if (t->ops->device_info(t, list[i], &info) == 0 && info.vid == 0x8086 && info.pid == 0x0B07)
                        found = i;
        CHECK(found >= 0);
        if (found >= 0) {
                t->ops->device_info(t, list[found], &info);
                CHECK(info.bcd_usb >= 0x0300);
                CHECK(info.port[0] != 0);
                int nw = rsd_d435_config_descriptor(&o, want, sizeof(want));
                int ng = t->ops->config_descriptor(t, list[found], got, sizeof(got));
                CHECK_INT(ng, nw);
                CHECK(ng == nw && memcmp(got, want, (size_t) nw) == 0);
                rsd_usb_handle *h;
                CHECK_INT(t->ops->open(t, list[found], true, &h), 0);
                uint8_t dd[18];
                CHECK_INT(t->ops->control(t, h, 0x80, 0x06, 0x0100, 0, dd, 18, 100), 18);
                CHECK_INT(dd[1], 1);
                CHECK_INT(t->ops->claim(t, h, 0), 0);
                CHECK_INT(t->ops->release(t, h, 0), 0);
                t->ops->close(t, h);
        }
        t->ops->free_devices(t, list, n);
        t->ops->free(t);
        uv_run(loop, UV_RUN_DEFAULT);
}

typedef struct rig {
        uv_loop_t *loop;
        int frames, color, attached, detached, errors;
} rig;

static void on_frame(rsd_camera *cam, const rsd_frame *f, void *user) {
        rig *r = user;
        r->frames++;
        r->color += f->color != NULL;
}

static void on_event(rsd_camera *cam, rsd_camera_event ev, int err, void *user) {
        rig *r = user;
        if (ev == RSD_CAMERA_ATTACHED)
                r->attached++;
        else if (ev == RSD_CAMERA_DETACHED)
                r->detached++;
        else
                r->errors++;
}

#define RUN_UNTIL(loop, ms, cond)                                                        \
        do {                                                                             \
                uv_update_time(loop);                                                    \
                uint64_t t0_ = uv_now(loop);                                             \
                while (!(cond) && uv_now(loop) - t0_ < (ms)) {                           \
                        uv_run(loop, UV_RUN_NOWAIT);                                     \
                        uv_sleep(1);                                                     \
                        uv_update_time(loop);                                            \
                }                                                                        \
        } while (0)

static void test_camera(uv_loop_t *loop) {
        rsd_usb_camera_options co;
        rsd_camera *cam = NULL;
        rsd_camera_info info;
        rsd_d435_model_opts o = { 0 };
        rig r = { .loop = loop };
        char err[512] = "", reply[256];

        rsd_usb_camera_options_init(&co);
        co.rescan_ms = 200;
        CHECK_INT(rsd_usb_camera_new(loop, NULL, &co, &cam, err, sizeof(err)), 0);
        if (!cam) {
                fprintf(stderr, "camera: %s\n", err);
                return;
        }
        rsd_camera_callbacks cb = { .on_frame = on_frame, .on_event = on_event, .user = &r };
        rsd_camera_set_callbacks(cam, &cb);
        cam->ops->get_info(cam, &info);
        CHECK_STR(info.serial, rsd_d435_serial(&o));
        CHECK_STR(info.firmware, RSD_D435_FIRMWARE);
        CHECK(!info.calibration_default);
        rsd_camera_mode m = { 640, 480, 30 };
        CHECK_INT(cam->ops->start(cam, &m), 0);
        RUN_UNTIL(loop, 5000, r.frames >= 10);
        CHECK(r.frames >= 10);
        CHECK(r.color >= 5);
        CHECK_INT(cam->ops->stop(cam), 0);
        CHECK_INT(emu("fault err 2", reply, sizeof(reply)), 0);
        r.frames = 0;
        CHECK_INT(cam->ops->start(cam, &m), 0);
        RUN_UNTIL(loop, 5000, r.frames >= 5);
        rsd_usb_camera_stats st;
        rsd_usb_camera_get_stats(cam, &st);
        CHECK_INT(st.depth.drops[RSD_UVC_DROP_ERR], 2);
        /* unplugged while streaming, back: one DETACHED, one ATTACHED, streaming again */
        CHECK_INT(emu("unplug", reply, sizeof(reply)), 0);
        RUN_UNTIL(loop, 5000, r.detached > 0);
        CHECK_INT(r.detached, 1);
        CHECK(!cam->ops->is_attached(cam));
        CHECK_INT(emu("plug", reply, sizeof(reply)), 0);
        RUN_UNTIL(loop, 5000, r.attached > 0);
        CHECK_INT(r.attached, 1);
        r.frames = 0;
        CHECK_INT(cam->ops->start(cam, &m), 0);
        RUN_UNTIL(loop, 5000, r.frames >= 5);
        CHECK(r.frames >= 5);
        CHECK_INT(r.errors, 0);
        rsd_camera_destroy(cam);
        uv_run(loop, UV_RUN_DEFAULT);
}

int main(void) {
        uv_loop_t loop;

        if (!getenv("RSD_USBEMU_CONTROL")) {
                printf("test_usb_libusb: not under tests/usbemu/rsd-usbemu, skipping\n");
                return 77;
        }
        uv_loop_init(&loop);
        test_transport(&loop);
        test_camera(&loop);
        CHECK_INT(uv_loop_close(&loop), 0);
        return check_report("usb_libusb");
}
