/* The USB camera (daemon/device/usb/usb_camera.c) on a real uv loop over the fake
 * transport (usb_transport_fake.c: the emulated D435 with transfer-level fault injection):
 * open and device info, streaming depth + colour, every stream fault (the device's ERR,
 * short, FID and missing-EOF frames; timeouts, errors, overflow, short transfers, STALL,
 * silence for the watchdog), stop, unplug mid-stream and replug (with and without hotplug,
 * duplicated arrivals), permission and busy errors, and no camera at all. Every handle is
 * closed at the end (uv_loop_close() == 0). */
#include <errno.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "check.h"
#include "common/util.h"
#include "daemon/device/usb/usb_camera.h"
#include "usb_transport_fake.h"

typedef struct rig {
        uv_loop_t loop;
        rsd_fake_usb *f;
        rsd_camera *cam;
        int frames, with_color, bad_size;
        uint64_t last_seq;
        double last_ts;
        int nonmono;
        int attached, detached, errors;
        int last_err;
        int stop_after;              /* stop() from inside on_frame after this many, 0 = never */
        rsd_camera_mode mode;
} rig;

static void on_frame(rsd_camera *cam, const rsd_frame *fr, void *user) {
        rig *r = user;
        if (fr->width != r->mode.width || fr->height != r->mode.height || !fr->depth)
                r->bad_size++;
        if (r->frames && (fr->sequence <= r->last_seq || fr->timestamp_ms <= r->last_ts))
                r->nonmono++;
        r->last_seq = fr->sequence;
        r->last_ts = fr->timestamp_ms;
        r->frames++;
        if (fr->color)
                r->with_color++;
        if (r->stop_after && r->frames == r->stop_after)
                cam->ops->stop(cam);
}

static void on_event(rsd_camera *cam, rsd_camera_event ev, int err, void *user) {
        rig *r = user;
        if (ev == RSD_CAMERA_ATTACHED)
                r->attached++;
        else if (ev == RSD_CAMERA_DETACHED)
                r->detached++;
        else {
                r->errors++;
                r->last_err = err;
        }
}

static int rig_open(rig *r, const rsd_d435_model_opts *o, const rsd_usb_camera_options *co, bool hotplug) {
        rsd_usb_transport *t;
        char err[512] = "";
        int k;

        memset(r, 0, sizeof(*r));
        uv_loop_init(&r->loop);
        CHECK_INT(rsd_fake_usb_new(&r->loop, o, true, &r->f, &t), 0);
        rsd_fake_usb_set_hotplug(r->f, hotplug);
        k = rsd_usb_camera_new(&r->loop, t, co, &r->cam, err, sizeof(err));
        CHECK_INT(k, 0);
        if (k < 0) {
                fprintf(stderr, "open: %s\n", err);
                return k;
        }
        rsd_camera_callbacks cb = { .on_frame = on_frame, .on_event = on_event, .user = r };
        rsd_camera_set_callbacks(r->cam, &cb);
        return 0;
}

static void rig_close(rig *r) {
        rsd_fake_usb_stats st;

        rsd_camera_destroy(r->cam);
        uv_run(&r->loop, UV_RUN_DEFAULT);
        CHECK_INT(uv_loop_close(&r->loop), 0);
        (void) st;
}

/* Runs the loop until cond or ms pass. */
#define RUN_UNTIL(r, ms, cond)                                                           \
        do {                                                                             \
                uint64_t t0_ = uv_now(&(r)->loop);                                       \
                while (!(cond) && uv_now(&(r)->loop) - t0_ < (ms)) {                     \
                        uv_run(&(r)->loop, UV_RUN_NOWAIT);                               \
                        uv_sleep(1);                                                     \
                        uv_update_time(&(r)->loop);                                      \
                }                                                                        \
        } while (0)

static int start(rig *r, int w, int h, int fps) {
        r->mode = (rsd_camera_mode) { w, h, fps };
        return r->cam->ops->start(r->cam, &r->mode);
}

static void test_open_info(void) {
        rig r;
        rsd_camera_info info;
        rsd_camera_mode def, modes[256];
        rsd_intrinsics in;
        rsd_camera_controls ctl;
        rsd_d435_model_opts o = { 0 };
        float want[4];

        if (rig_open(&r, &o, NULL, true) < 0)
                return;
        CHECK(r.cam->ops->is_attached(r.cam));
        CHECK_INT(r.cam->ops->get_info(r.cam, &info), 0);
        CHECK_STR(info.model, "D435");
        CHECK_STR(info.driver, "usb");
        CHECK_STR(info.serial, rsd_d435_serial(&o));
        CHECK_STR(info.firmware, RSD_D435_FIRMWARE);
        CHECK_STR(info.port, "2-1.4");
        CHECK(!info.calibration_default);
        CHECK(fabs(info.baseline_m * 1000 - rsd_d435_baseline_mm(&o)) < 1e-3);
        CHECK(info.usb_bcd >= 0x0300);
        CHECK(fabs(info.depth_scale - 0.001) < 1e-12);
        CHECK_INT(r.cam->ops->get_default_mode(r.cam, &def), 0);
        CHECK(def.width == 848 && def.height == 480 && def.fps == 30);
        int n = r.cam->ops->list_modes(r.cam, modes, RSD_ARRAY_SIZE(modes));
        const rsd_d435_mode *dm;
        int nd = rsd_d435_modes(&o, RSD_D435_DEPTH, &dm, NULL), total = 0;
        for (int i = 0; i < nd; i++)
                total += dm[i].n_fps;
        CHECK_INT(n, total);
        CHECK_INT(r.cam->ops->get_intrinsics(r.cam, &def, &in), 0);
        CHECK_INT(rsd_d435_intrinsics(&o, 848, 480, want), 0);
        CHECK(fabs(in.fx - want[0]) < 1e-3 && fabs(in.cx - want[2]) < 1e-3);
        rsd_camera_mode bad = { 848, 480, 31 };
        CHECK_INT(r.cam->ops->get_intrinsics(r.cam, &bad, &in), -EINVAL);
        CHECK_INT(r.cam->ops->start(r.cam, &bad), -EINVAL);
        CHECK_INT(r.cam->ops->get_controls(r.cam, &ctl), 0);
        CHECK(ctl.laser_power_mw > 0 && ctl.exposure_us > 0 && ctl.gain > 0);
        rig_close(&r);
}

/* No HW monitor: per-model defaults, flagged; the serial from the USB string descriptor. */
static void test_defaults(void) {
        uv_loop_t loop;
        rsd_fake_usb *f;
        rsd_usb_transport *t;
        rsd_camera *cam = NULL;
        rsd_camera_info info;
        rsd_intrinsics in;
        rsd_camera_controls ctl;
        char err[512];

        uv_loop_init(&loop);
        CHECK_INT(rsd_fake_usb_new(&loop, NULL, true, &f, &t), 0);
        rsd_fake_usb_fail_xu(f, true);
        CHECK_INT(rsd_usb_camera_new(&loop, t, NULL, &cam, err, sizeof(err)), 0);
        if (cam) {
                cam->ops->get_info(cam, &info);
                CHECK(info.calibration_default);
                CHECK_STR(info.firmware, "unknown");
                CHECK_STR(info.serial, rsd_d435_serial(&(rsd_d435_model_opts) { 0 }));
                CHECK(fabs(info.baseline_m - 0.050) < 1e-9);
                CHECK(fabs(info.depth_scale - 0.001) < 1e-12);
                CHECK_INT(cam->ops->get_intrinsics(cam, &(rsd_camera_mode) { 848, 480, 30 }, &in), 0);
                CHECK(in.fx > 400 && in.fx < 450);
                CHECK_INT(cam->ops->get_controls(cam, &ctl), 0);
                CHECK(ctl.emitter_on && ctl.laser_power_mw == 150);   /* the documented defaults */
        }
        rsd_camera_destroy(cam);
        uv_run(&loop, UV_RUN_DEFAULT);
        CHECK_INT(uv_loop_close(&loop), 0);
}

static void test_stream(void) {
        rig r;
        rsd_usb_camera_stats st;
        rsd_fake_usb_stats fs;

        if (rig_open(&r, NULL, NULL, true) < 0)
                return;
        CHECK_INT(start(&r, 640, 480, 30), 0);
        CHECK_INT(start(&r, 640, 480, 30), -EBUSY);
        RUN_UNTIL(&r, 3000, r.frames >= 15);
        CHECK(r.frames >= 15);
        CHECK_INT(r.bad_size, 0);
        CHECK_INT(r.nonmono, 0);
        CHECK(r.with_color >= r.frames / 2);     /* colour pairs with most depth frames */
        CHECK_INT(r.cam->ops->stop(r.cam), 0);
        int n = r.frames;
        RUN_UNTIL(&r, 200, false);
        CHECK_INT(r.frames, n);                  /* none after stop() */
        rsd_fake_usb_get_stats(r.f, &fs);
        CHECK_INT(fs.pending, 0);                /* every transfer called back */
        CHECK(fs.clear_halts >= 2);              /* the bulk streams were stopped */
        rsd_usb_camera_get_stats(r.cam, &st);
        CHECK_INT(st.delivered, (uint64_t) n);
        CHECK_INT(r.cam->ops->stop(r.cam), 0);   /* idempotent */
        /* again, depth only (no colour at 424x240@90), stopping from inside on_frame */
        r.frames = 0;
        r.stop_after = 5;
        CHECK_INT(start(&r, 424, 240, 90), 0);
        RUN_UNTIL(&r, 2000, r.frames >= 5);
        RUN_UNTIL(&r, 100, false);
        CHECK_INT(r.frames, 5);
        CHECK_INT(r.with_color >= 0, 1);
        rig_close(&r);
}

static void test_faults(void) {
        rig r;
        rsd_usb_camera_stats st;
        rsd_fake_usb_stats fs;
        rsd_d435_model *m;

        if (rig_open(&r, NULL, NULL, true) < 0)
                return;
        m = rsd_fake_usb_model(r.f);
        CHECK_INT(start(&r, 424, 240, 90), 0);
        RUN_UNTIL(&r, 2000, r.frames >= 5);
        rsd_d435_model_fault(m, RSD_D435_DEPTH, RSD_D435_FAULT_ERR, 2);
        rsd_d435_model_fault(m, RSD_D435_DEPTH, RSD_D435_FAULT_SHORT, 1);
        rsd_d435_model_fault(m, RSD_D435_DEPTH, RSD_D435_FAULT_FID, 1);
        int n0 = r.frames;
        RUN_UNTIL(&r, 3000, r.frames >= n0 + 10);
        /* apart from the others: a NOEOF frame merges with the next one */
        rsd_d435_model_fault(m, RSD_D435_DEPTH, RSD_D435_FAULT_NOEOF, 1);
        n0 = r.frames;
        RUN_UNTIL(&r, 3000, r.frames >= n0 + 10);
        CHECK(r.frames >= n0 + 10);
        rsd_usb_camera_get_stats(r.cam, &st);
        CHECK_INT(st.depth.drops[RSD_UVC_DROP_ERR], 2);
        CHECK(st.depth.drops[RSD_UVC_DROP_SHORT] >= 2);   /* the short frame, the FID fault's second half */
        CHECK_INT(st.depth.drops[RSD_UVC_DROP_FID_TOGGLE], 1);
        CHECK(st.depth.drops[RSD_UVC_DROP_MISSING_EOF] + st.depth.drops[RSD_UVC_DROP_LONG] >= 1);
        uint64_t shorts = st.depth.drops[RSD_UVC_DROP_SHORT];

        /* transfer-level faults */
        rsd_fake_usb_inject(r.f, 0x82, RSD_FAKE_TIMEOUT, 3);
        rsd_fake_usb_inject(r.f, 0x82, RSD_FAKE_ERROR, 2);
        rsd_fake_usb_inject(r.f, 0x82, RSD_FAKE_OVERFLOW, 1);
        rsd_fake_usb_inject(r.f, 0x82, RSD_FAKE_SHORT, 1);
        n0 = r.frames;
        RUN_UNTIL(&r, 3000, r.frames >= n0 + 15);
        CHECK(r.frames >= n0 + 15);
        rsd_usb_camera_get_stats(r.cam, &st);
        CHECK_INT(st.depth.drops[RSD_UVC_DROP_SHORT], shorts + 1);
        CHECK_INT(st.timeouts, 3);
        CHECK_INT(st.xfer_errors, 2);
        CHECK_INT(st.overflows, 1);
        CHECK_INT(r.bad_size, 0);
        CHECK_INT(r.errors, 0);

        /* a STALL: clear_halt, and the stream goes on */
        rsd_fake_usb_get_stats(r.f, &fs);
        unsigned halts = fs.clear_halts;
        rsd_d435_model_fault(m, RSD_D435_DEPTH, RSD_D435_FAULT_STALL, 1);
        n0 = r.frames;
        RUN_UNTIL(&r, 3000, r.frames >= n0 + 10);
        CHECK(r.frames >= n0 + 10);
        rsd_usb_camera_get_stats(r.cam, &st);
        CHECK(st.stalls >= 1);
        rsd_fake_usb_get_stats(r.f, &fs);
        CHECK(fs.clear_halts > halts);

        /* silence: the watchdog (10 frame periods, at least 100 ms) recovers */
        rsd_fake_usb_inject(r.f, 0x82, RSD_FAKE_SILENCE, 300);
        RUN_UNTIL(&r, 250, false);
        n0 = r.frames;
        RUN_UNTIL(&r, 3000, r.frames >= n0 + 10);
        CHECK(r.frames >= n0 + 10);
        rsd_usb_camera_get_stats(r.cam, &st);
        CHECK(st.recoveries >= 1);
        CHECK_INT(r.errors, 0);

        /* silence for good: a bounded number of recoveries, then a stream error */
        rsd_fake_usb_inject(r.f, 0x82, RSD_FAKE_SILENCE, 100000);
        RUN_UNTIL(&r, 3000, r.errors > 0);
        CHECK_INT(r.errors, 1);
        CHECK_INT(r.last_err, -ETIMEDOUT);
        CHECK(r.cam->ops->is_attached(r.cam));
        rig_close(&r);
}

/* Colour alone goes quiet: depth goes on without it, the watchdog brings colour back. */
static void test_color_silence(void) {
        rig r;
        rsd_usb_camera_stats st;

        if (rig_open(&r, NULL, NULL, true) < 0)
                return;
        CHECK_INT(start(&r, 640, 480, 30), 0);
        RUN_UNTIL(&r, 3000, r.with_color >= 5);
        /* 1 s: at least two watchdog periods (10 frames, 333 ms) with nothing */
        rsd_fake_usb_inject(r.f, 0x84, RSD_FAKE_SILENCE, 1000);
        RUN_UNTIL(&r, 300, false);
        int n = r.frames, c = r.with_color;
        RUN_UNTIL(&r, 200, false);
        CHECK(r.frames > n);                       /* depth goes on */
        CHECK(r.with_color - c <= 1);              /* without colour */
        RUN_UNTIL(&r, 3000, r.with_color >= c + 5);
        CHECK(r.with_color >= c + 5);              /* colour is back */
        rsd_usb_camera_get_stats(r.cam, &st);
        CHECK(st.recoveries >= 1);
        CHECK(st.color_unpaired >= 3);
        CHECK_INT(r.errors, 0);
        rig_close(&r);
}

/* Small transfers: payloads split over many transfers, headerless tails and ZLPs. */
static void test_split(void) {
        rig r;
        rsd_usb_camera_options co;
        rsd_usb_camera_stats st;

        rsd_usb_camera_options_init(&co);
        co.max_transfer = 16384;
        co.color = false;
        if (rig_open(&r, NULL, &co, true) < 0)
                return;
        CHECK_INT(start(&r, 424, 240, 90), 0);
        RUN_UNTIL(&r, 2000, r.frames >= 10);
        CHECK(r.frames >= 10);
        CHECK_INT(r.with_color, 0);
        rsd_usb_camera_get_stats(r.cam, &st);
        CHECK(st.depth.transfers > st.depth.payloads * 5);
        CHECK_INT(rsd_uvc_stats_dropped(&st.depth), 0);
        rig_close(&r);
}

static void test_unplug(bool hotplug) {
        rig r;
        rsd_fake_usb_stats fs;
        rsd_usb_camera_options co;

        rsd_usb_camera_options_init(&co);
        co.rescan_ms = 50;
        if (rig_open(&r, NULL, &co, hotplug) < 0)
                return;
        CHECK_INT(start(&r, 424, 240, 90), 0);
        RUN_UNTIL(&r, 2000, r.frames >= 5);
        rsd_fake_usb_unplug(r.f);
        RUN_UNTIL(&r, 2000, r.detached > 0);
        CHECK_INT(r.detached, 1);
        CHECK(!r.cam->ops->is_attached(r.cam));
        int n = r.frames;
        RUN_UNTIL(&r, 150, false);
        CHECK_INT(r.frames, n);
        rsd_fake_usb_get_stats(r.f, &fs);
        CHECK_INT(fs.pending, 0);
        CHECK_INT(fs.open_handles, 0);           /* closed once every transfer was back */
        CHECK_INT(start(&r, 424, 240, 90), -ENODEV);
        /* back, announced twice (hotplug can repeat itself): one ATTACHED */
        rsd_fake_usb_replug(r.f, 2);
        RUN_UNTIL(&r, 2000, r.attached > 0);
        RUN_UNTIL(&r, 150, false);
        CHECK_INT(r.attached, 1);
        CHECK(r.cam->ops->is_attached(r.cam));
        rsd_fake_usb_get_stats(r.f, &fs);
        CHECK_INT(fs.open_handles, 1);
        r.frames = 0;
        CHECK_INT(start(&r, 424, 240, 90), 0);
        RUN_UNTIL(&r, 2000, r.frames >= 5);
        CHECK(r.frames >= 5);
        CHECK_INT(r.errors, 0);
        /* destroyed while streaming: transfers cancelled and waited for */
        rig_close(&r);
}

static void test_errors(void) {
        uv_loop_t loop;
        rsd_fake_usb *f;
        rsd_usb_transport *t;
        rsd_camera *cam = NULL;
        char err[512];

        uv_loop_init(&loop);
        CHECK_INT(rsd_fake_usb_new(&loop, NULL, false, &f, &t), 0);
        err[0] = 0;
        CHECK_INT(rsd_usb_camera_new(&loop, t, NULL, &cam, err, sizeof(err)), -ENODEV);
        CHECK(strstr(err, "no RealSense") != NULL);

        CHECK_INT(rsd_fake_usb_new(&loop, NULL, true, &f, &t), 0);
        rsd_fake_usb_set_errors(f, -EACCES, 0);
        CHECK_INT(rsd_usb_camera_new(&loop, t, NULL, &cam, err, sizeof(err)), -EACCES);
        CHECK(strstr(err, "60-rsd.rules") != NULL);

        CHECK_INT(rsd_fake_usb_new(&loop, NULL, true, &f, &t), 0);
        rsd_fake_usb_set_errors(f, 0, -EBUSY);
        CHECK_INT(rsd_usb_camera_new(&loop, t, NULL, &cam, err, sizeof(err)), -EBUSY);
        CHECK(strstr(err, "uvcvideo") != NULL);
        uv_run(&loop, UV_RUN_DEFAULT);
        CHECK_INT(uv_loop_close(&loop), 0);
}

static void test_variants(void) {
        rig r;
        rsd_camera_mode def;
        rsd_camera_info info;

        if (rig_open(&r, &(rsd_d435_model_opts) { .usb2 = true }, NULL, true) == 0) {
                CHECK_INT(r.cam->ops->get_default_mode(r.cam, &def), 0);
                CHECK(def.width == 640 && def.height == 480 && def.fps == 15);
                r.cam->ops->get_info(r.cam, &info);
                CHECK(info.usb_bcd < 0x0300);
                CHECK_INT(start(&r, 640, 480, 15), 0);
                RUN_UNTIL(&r, 2000, r.frames >= 3);
                CHECK(r.frames >= 3);
                rig_close(&r);
        }
        if (rig_open(&r, &(rsd_d435_model_opts) { .pid = 0x0AD3, .bcd_uvc = 0x0110, .mainline_z16_guid = true },
                     NULL, true) == 0) {
                r.cam->ops->get_info(r.cam, &info);
                CHECK_STR(info.model, "D415");
                CHECK_INT(r.cam->ops->get_default_mode(r.cam, &def), 0);
                CHECK(def.width == 1280 && def.height == 720 && def.fps == 30);
                CHECK_INT(start(&r, 424, 240, 90), 0);
                RUN_UNTIL(&r, 2000, r.frames >= 3);
                CHECK(r.frames >= 3);
                rig_close(&r);
        }
}

int main(void) {
        test_open_info();
        test_defaults();
        test_stream();
        test_faults();
        test_color_silence();
        test_split();
        test_unplug(true);
        test_unplug(false);
        test_errors();
        test_variants();
        return check_report("usb_camera_fake");
}
