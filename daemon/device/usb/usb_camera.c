/* The D4xx USB camera: rsd_camera over the transport seam. See usb_camera.h.
 *
 * Everything runs on the loop thread. Transfer and hotplug callbacks only record what
 * happened (they may run inside a libusb call); what needs synchronous USB requests
 * (clear_halt, probe/commit, open, close) runs from the `work` timer, a zero-delay timer
 * restarted whenever there is something to do. A stream is an object of its own: stop()
 * marks it dead and cancels its transfers, and it is freed when the last one has called
 * back, so a new start() need not wait for the old transfers. The device handle is closed
 * only when no transfer is outstanding (realsense-usb.md §7). */
#include "daemon/device/usb/usb_camera.h"

#include <errno.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "common/util.h"
#include "daemon/device/usb/d4xx.h"
#include "daemon/device/usb/hwmon.h"
#include "daemon/device/usb/uvc_desc.h"
#include "daemon/device/usb/uvc_probe.h"
#include "daemon/device/usb/yuy2.h"

#if __BYTE_ORDER__ != __ORDER_LITTLE_ENDIAN__
#error "Z16 frames are handed out in place: little-endian hosts only"
#endif

#define CTRL_TIMEOUT_MS 100
#define PROBE_TRIES 5
#define MAX_EVENTS 16
#define MAX_RECOVERIES 3
#define MAX_XFER_ERRORS 10

#define UVC_SET_CUR 0x01
#define UVC_GET_CUR 0x81
#define REQ_SET_CLASS_IF 0x21
#define REQ_GET_CLASS_IF 0xA1
#define PU_GAIN_CONTROL 0x04
#define XU_EMITTER 2
#define XU_EXPOSURE 3
#define XU_LASER_POWER 4

typedef struct ucam ucam;
typedef struct ustream ustream;

typedef struct uxfer {
        rsd_usb_xfer x;
        ustream *s;
        bool in_flight;
} uxfer;

typedef enum { STREAM_DEPTH, STREAM_COLOR } stream_kind;

struct ustream {
        ucam *c;
        stream_kind kind;
        rsd_usb_handle *h;
        uint8_t iface, ep;
        uint16_t bcd_uvc;
        uint8_t format_index, frame_index;
        uint32_t interval;
        rsd_uvc_pixfmt pixfmt;
        int width, height;
        size_t xfer_size;
        uxfer *xfers;
        unsigned n_xfers, in_flight;
        rsd_uvc_assembler as;
        bool dead;                  /* stopped: no resubmit, no delivery */
        bool halted;                /* a STALL: clear_halt once every transfer is back */
        bool recovering;            /* the watchdog: cancel, clear_halt, re-commit, resubmit */
        uint64_t activity;          /* transfers with data since the last watchdog tick */
        int errors;                 /* consecutive transfer errors */
        int recoveries;             /* watchdog recoveries since its last frame */
        ustream *next;              /* in ucam.dying */
};

typedef struct hp_event {
        rsd_usb_device *dev;        /* referenced */
        bool arrived;
} hp_event;

struct ucam {
        rsd_camera cam;             /* first: rsd_camera * <-> ucam * */
        rsd_usb_camera_options opt;
        rsd_usb_transport *t;
        rsd_usb_device *dev;        /* referenced while open */
        rsd_usb_handle *h;
        rsd_usb_device_info dinfo;
        const rsd_d4xx_model *model;
        rsd_uvc_config *cfg;        /* of the last open; kept while detached */
        int depth_vs, color_vs;     /* indices into cfg->vs, -1 */
        const rsd_uvc_format *depth_fmt, *color_fmt;
        uint8_t xu_id, xu_iface, pu_id, pu_iface;
        bool have_xu, have_pu;
        int claimed[RSD_UVC_MAX_VC + RSD_UVC_MAX_VS];
        int n_claimed;
        rsd_camera_info info;
        rsd_camera_controls controls;
        bool have_calib;
        rsd_calib_depth calib;
        bool attached, detach_pending, closing, finalized;

        ustream *depth, *color;     /* the current stream, or NULL */
        ustream *dying;
        unsigned outstanding;       /* transfers in flight over all streams */
        rsd_camera_mode mode;

        uv_timer_t work, watchdog, rescan;
        int open_handles;

        hp_event events[MAX_EVENTS];
        int n_events;
        bool hotplug;

        uint8_t *rgb;               /* the latest colour frame, width*height*3 */
        size_t rgb_cap;
        bool rgb_fresh;
        uint64_t rgb_time_ms;       /* loop time of its arrival */
        bool rgb_has_pts;
        uint64_t rgb_pts_us;        /* its device timestamp */
        bool have_seq0;
        uint32_t seq0;
        uint64_t lost;

        rsd_usb_camera_stats stats;
        char err[256];
};

static const rsd_camera_ops usb_ops;

static ucam *ucam_from(rsd_camera *cam) {
        return (ucam *) cam;
}

bool rsd_camera_is_usb(rsd_camera *cam) {
        return cam && cam->ops == &usb_ops;
}

void rsd_usb_camera_options_init(rsd_usb_camera_options *o) {
        *o = (rsd_usb_camera_options) {
                .detach_kernel_driver = true,
                .n_transfers = 4,
                .color = true,
                .rescan_ms = 1000,
        };
}

static void set_err(ucam *c, const char *fmt, ...) __attribute__((format(printf, 2, 3)));
static void set_err(ucam *c, const char *fmt, ...) {
        va_list ap;
        va_start(ap, fmt);
        vsnprintf(c->err, sizeof(c->err), fmt, ap);
        va_end(ap);
}

static void on_work(uv_timer_t *t);
static void on_rescan(uv_timer_t *t);

static void schedule_work(ucam *c) {
        if (!c->finalized)
                uv_timer_start(&c->work, on_work, 0, 0);
}

static void emit(ucam *c, rsd_camera_event ev, int err) {
        if (c->cam.cb.on_event)
                c->cam.cb.on_event(&c->cam, ev, err, c->cam.cb.user);
}

/* ---- control requests ---------------------------------------------------------------- */

static int ctrl(ucam *c, uint8_t rt, uint8_t req, uint16_t value, uint16_t index, uint8_t *data, uint16_t len) {
        return c->t->ops->control(c->t, c->h, rt, req, value, index, data, len, CTRL_TIMEOUT_MS);
}

/* A GET_CUR of exactly len bytes on a unit. */
static int unit_get(ucam *c, uint8_t unit, uint8_t iface, uint8_t sel, uint8_t *data, uint16_t len) {
        int r = ctrl(c, REQ_GET_CLASS_IF, UVC_GET_CUR, (uint16_t) (sel << 8), (uint16_t) (unit << 8 | iface), data, len);
        if (r < 0)
                return r;
        return r == len ? 0 : -EBADMSG;
}

/* One HW-monitor command over the depth XU; *ret_data points into reply. */
static int hwmon_cmd(ucam *c, uint32_t op, const uint32_t p[4], uint8_t reply[RSD_HWMON_BUF],
                     const uint8_t **ret_data, size_t *ret_n) {
        uint8_t cmd[RSD_HWMON_BUF];
        uint16_t index = (uint16_t) (c->xu_id << 8 | c->xu_iface);
        int r;

        if (!c->have_xu)
                return -EOPNOTSUPP;
        rsd_hwmon_encode(op, p, NULL, 0, cmd);
        /* XU requests are known to stall now and then (realsense-usb.md §7): retry twice */
        for (int tries = 0; tries < 3; tries++) {
                r = ctrl(c, REQ_SET_CLASS_IF, UVC_SET_CUR, RSD_HWMON_XU_SELECTOR << 8, index, cmd, RSD_HWMON_BUF);
                if (r >= 0)
                        r = ctrl(c, REQ_GET_CLASS_IF, UVC_GET_CUR, RSD_HWMON_XU_SELECTOR << 8, index, reply,
                                 RSD_HWMON_BUF);
                if (r == -ENODEV)
                        return r;
                if (r < 0)
                        continue;
                if (r != RSD_HWMON_BUF)
                        return -EBADMSG;
                return rsd_hwmon_decode(reply, RSD_HWMON_BUF, op, ret_data, ret_n, NULL);
        }
        return r;
}

/* The controls in effect; a failed read keeps the previous (or default) value. */
static void read_controls(ucam *c) {
        uint8_t b[4] = { 0 };

        if (c->have_xu) {
                if (unit_get(c, c->xu_id, c->xu_iface, XU_EMITTER, b, 1) == 0)
                        c->controls.emitter_on = b[0] != 0;
                if (unit_get(c, c->xu_id, c->xu_iface, XU_LASER_POWER, b, 2) == 0)
                        c->controls.laser_power_mw = b[0] | b[1] << 8;
                if (unit_get(c, c->xu_id, c->xu_iface, XU_EXPOSURE, b, 4) == 0)
                        c->controls.exposure_us = (int) ((uint32_t) b[0] | (uint32_t) b[1] << 8 | (uint32_t) b[2] << 16 |
                                                         (uint32_t) b[3] << 24);
        }
        if (c->have_pu && unit_get(c, c->pu_id, c->pu_iface, PU_GAIN_CONTROL, b, 2) == 0)
                c->controls.gain = b[0] | b[1] << 8;
}

static int unit_set(ucam *c, uint8_t unit, uint8_t iface, uint8_t sel, uint8_t *data, uint16_t len) {
        int r = ctrl(c, REQ_SET_CLASS_IF, UVC_SET_CUR, (uint16_t) (sel << 8), (uint16_t) (unit << 8 | iface), data, len);
        if (r == -EPIPE)
                return -ERANGE;         /* the device stalls a value out of its range */
        return r < 0 ? r : 0;
}

static int usb_set_controls(rsd_camera *cam, const rsd_camera_controls *w, unsigned mask) {
        ucam *c = ucam_from(cam);
        uint8_t b[4];
        int r = 0;

        if (!c->attached || !c->h)
                return -ENODEV;
        if (c->depth)
                return -EBUSY;
        if ((mask & (RSD_CAMERA_CTL_EMITTER | RSD_CAMERA_CTL_LASER_POWER | RSD_CAMERA_CTL_EXPOSURE)) && !c->have_xu)
                return -EOPNOTSUPP;
        if ((mask & RSD_CAMERA_CTL_GAIN) && !c->have_pu)
                return -EOPNOTSUPP;
        if (r == 0 && (mask & RSD_CAMERA_CTL_EMITTER)) {
                b[0] = w->emitter_on ? 1 : 0;   /* 1: laser on (2 would be laser-auto) */
                r = unit_set(c, c->xu_id, c->xu_iface, XU_EMITTER, b, 1);
        }
        if (r == 0 && (mask & RSD_CAMERA_CTL_LASER_POWER)) {
                if (w->laser_power_mw < 0 || w->laser_power_mw > 0xffff)
                        return -ERANGE;
                b[0] = (uint8_t) w->laser_power_mw;
                b[1] = (uint8_t) (w->laser_power_mw >> 8);
                r = unit_set(c, c->xu_id, c->xu_iface, XU_LASER_POWER, b, 2);
        }
        if (r == 0 && (mask & RSD_CAMERA_CTL_EXPOSURE)) {
                if (w->exposure_us < 1)
                        return -ERANGE;
                for (int i = 0; i < 4; i++)
                        b[i] = (uint8_t) ((uint32_t) w->exposure_us >> (8 * i));
                r = unit_set(c, c->xu_id, c->xu_iface, XU_EXPOSURE, b, 4);
        }
        if (r == 0 && (mask & RSD_CAMERA_CTL_GAIN)) {
                if (w->gain < 0 || w->gain > 0xffff)
                        return -ERANGE;
                b[0] = (uint8_t) w->gain;
                b[1] = (uint8_t) (w->gain >> 8);
                r = unit_set(c, c->pu_id, c->pu_iface, PU_GAIN_CONTROL, b, 2);
        }
        read_controls(c);       /* what the device holds now, set or not */
        return r;
}

/* ---- opening ------------------------------------------------------------------------- */

static int read_descriptor(ucam *c, uint8_t type, uint8_t index, uint16_t lang, uint8_t *buf, uint16_t len) {
        return ctrl(c, 0x80, 0x06 /* GET_DESCRIPTOR */, (uint16_t) (type << 8 | index), lang, buf, len);
}

static int read_config(ucam *c, uint8_t **ret, size_t *ret_len) {
        uint8_t head[9], *buf;
        int r, total;

        r = read_descriptor(c, 0x02, 0, 0, head, sizeof(head));
        if (r < 0)
                return r;
        if (r < 9 || head[1] != 0x02)
                return -EBADMSG;
        total = head[2] | head[3] << 8;
        if (total < 9)
                return -EBADMSG;
        buf = malloc((size_t) total);
        if (!buf)
                return -ENOMEM;
        r = read_descriptor(c, 0x02, 0, 0, buf, (uint16_t) total);
        if (r < 0) {
                free(buf);
                return r;
        }
        *ret = buf;
        *ret_len = (size_t) r;
        return 0;
}

/* The USB serial string, ASCII, as a fallback when the HW monitor does not answer. */
static void read_usb_serial(ucam *c, char *out, size_t n) {
        uint8_t dd[18], s[128];
        int r;

        out[0] = 0;
        if (read_descriptor(c, 0x01, 0, 0, dd, sizeof(dd)) != 18 || dd[16] == 0)
                return;
        r = read_descriptor(c, 0x03, dd[16], 0x0409, s, sizeof(s));
        if (r < 4 || s[1] != 0x03)
                return;
        size_t k = 0;
        for (int i = 2; i + 1 < r && i < s[0] && k + 1 < n; i += 2)
                if (s[i] >= 0x20 && s[i] < 0x7F && s[i + 1] == 0)
                        out[k++] = (char) s[i];
        out[k] = 0;
}

static void release_all(ucam *c) {
        for (int i = c->n_claimed - 1; i >= 0; i--)
                c->t->ops->release(c->t, c->h, c->claimed[i]);
        c->n_claimed = 0;
}

static void close_device(ucam *c) {
        if (c->h) {
                release_all(c);
                c->t->ops->close(c->t, c->h);
                c->h = NULL;
        }
        if (c->dev) {
                c->t->ops->unref(c->t, c->dev);
                c->dev = NULL;
        }
}

static int claim(ucam *c, int iface) {
        int r = -EBUSY;

        for (int k = 0; k < c->n_claimed; k++)
                if (c->claimed[k] == iface)
                        return 0;
        /* uvcvideo may still be letting go: two retries 10 ms apart */
        for (int tries = 0; tries < 3; tries++) {
                r = c->t->ops->claim(c->t, c->h, iface);
                if (r != -EBUSY)
                        break;
                uv_sleep(10);
        }
        if (r < 0)
                return r;
        c->claimed[c->n_claimed++] = iface;
        return 0;
}

/* The streams rsd uses and their functions' interfaces. */
static int pick_streams(ucam *c) {
        const rsd_uvc_config *cfg = c->cfg;
        const rsd_uvc_vs *vs;
        const rsd_uvc_vc *xvc = NULL;
        const rsd_uvc_unit *u;

        c->depth_vs = c->color_vs = -1;
        c->depth_fmt = c->color_fmt = NULL;
        vs = rsd_uvc_find_stream(cfg, RSD_UVC_PIX_Z16, &c->depth_fmt);
        if (!vs)
                return -ENOENT;
        c->depth_vs = (int) (vs - cfg->vs);
        /* colour: YUY2 from the RGB sensor first; UYVY (the D415's left imager) otherwise */
        vs = rsd_uvc_find_stream(cfg, RSD_UVC_PIX_YUY2, &c->color_fmt);
        if (!vs)
                vs = rsd_uvc_find_stream(cfg, RSD_UVC_PIX_UYVY, &c->color_fmt);
        if (vs && vs->bulk)
                c->color_vs = (int) (vs - cfg->vs);
        else
                c->color_fmt = NULL;

        u = rsd_uvc_find_xu(cfg, rsd_hwmon_xu_guid, &xvc);
        c->have_xu = u != NULL;
        if (u) {
                c->xu_id = u->id;
                c->xu_iface = xvc->interface;
        }
        const rsd_uvc_vc *dvc = &cfg->vc[cfg->vs[c->depth_vs].vc < cfg->n_vc ? cfg->vs[c->depth_vs].vc : 0];
        u = cfg->n_vc ? rsd_uvc_find_unit(dvc, 0x05) : NULL;
        c->have_pu = u != NULL;
        if (u) {
                c->pu_id = u->id;
                c->pu_iface = dvc->interface;
        }
        return 0;
}

/* The function's VC interface and all its VS interfaces. */
static int claim_function(ucam *c, int vs_index) {
        const rsd_uvc_config *cfg = c->cfg;
        const rsd_uvc_vs *vs = &cfg->vs[vs_index];
        int r;

        if (vs->vc >= cfg->n_vc)
                return claim(c, vs->interface);
        r = claim(c, cfg->vc[vs->vc].interface);
        for (unsigned i = 0; i < cfg->n_vs && r == 0; i++)
                if (cfg->vs[i].vc == vs->vc)
                        r = claim(c, cfg->vs[i].interface);
        return r;
}

static int claim_streams(ucam *c) {
        int r = claim_function(c, c->depth_vs);

        if (r < 0)
                return r;
        /* colour is optional: without its function, depth streams alone */
        if (c->color_vs >= 0 && claim_function(c, c->color_vs) < 0) {
                c->color_vs = -1;
                c->color_fmt = NULL;
        }
        return 0;
}

static const char *model_name(const ucam *c) {
        return c->model ? c->model->name : "D4xx";
}

static void describe_open_error(ucam *c, int r, const char *what) {
        const char *rule = "install systemd/60-rsd.rules into /etc/udev/rules.d (group rsd, mode 0660), "
                           "reload udev and replug, and run rsdd in group rsd";

        if (r == -EACCES)
                set_err(c, "permission denied %s the RealSense %s (bus %03u, device %03u): %s", what, model_name(c),
                        c->dinfo.bus, c->dinfo.address, rule);
        else if (r == -EBUSY)
                set_err(c, "the RealSense %s (bus %03u, device %03u) is busy %s: another program holds it, or the "
                        "kernel's uvcvideo driver could not be detached%s; stop the other program, or unbind "
                        "uvcvideo from it (/sys/bus/usb/drivers/uvcvideo/unbind), and check the udev rule "
                        "systemd/60-rsd.rules", model_name(c), c->dinfo.bus, c->dinfo.address, what,
                        c->opt.detach_kernel_driver ? "" : " (automatic detaching is off)");
        else if (r == -EBADFD)
                set_err(c, "cannot open the RealSense %s (bus %03u, device %03u) %s: the event loop cannot watch its "
                        "file descriptor (not a usbfs device node?)", model_name(c), c->dinfo.bus, c->dinfo.address,
                        what);
        else
                set_err(c, "cannot open the RealSense %s (bus %03u, device %03u) %s: %s", model_name(c), c->dinfo.bus,
                        c->dinfo.address, what, strerror(-r));
}

/* Opens dev fully: handle, descriptors, claim, GVD, calibration, controls. On failure the
 * device is closed again and c->err says why. */
static int open_device(ucam *c, rsd_usb_device *dev) {
        uint8_t *raw = NULL, reply[RSD_HWMON_BUF];
        const uint8_t *d;
        size_t raw_len = 0, n;
        rsd_hwmon_gvd gvd;
        int r;

        r = c->t->ops->device_info(c->t, dev, &c->dinfo);
        if (r < 0)
                return r;
        c->model = rsd_d4xx_lookup(c->dinfo.vid, c->dinfo.pid);
        if (!c->model)
                return -ENODEV;
        c->dev = c->t->ops->ref(c->t, dev);
        r = c->t->ops->open(c->t, dev, c->opt.detach_kernel_driver, &c->h);
        if (r < 0) {
                c->h = NULL;
                describe_open_error(c, r, "opening");
                goto fail;
        }
        r = read_config(c, &raw, &raw_len);
        if (r < 0 && r != -ENODEV && c->t->ops->config_descriptor) {
                /* EP0 did not answer: what the platform read at enumeration */
                raw = malloc(65536);
                int k = raw ? c->t->ops->config_descriptor(c->t, dev, raw, 65536) : -ENOMEM;
                if (k > 0) {
                        raw_len = (size_t) k;
                        r = 0;
                } else {
                        free(raw);
                        raw = NULL;
                }
        }
        if (r < 0) {
                describe_open_error(c, r, "reading its configuration descriptor");
                goto fail;
        }
        if (!c->cfg)
                c->cfg = malloc(sizeof(*c->cfg));
        if (!c->cfg) {
                r = -ENOMEM;
                goto fail;
        }
        r = rsd_uvc_parse_config(raw, raw_len, c->cfg);
        free(raw);
        if (r < 0) {
                set_err(c, "the RealSense %s's configuration descriptor is malformed (%s)", model_name(c), strerror(-r));
                goto fail;
        }
        r = pick_streams(c);
        if (r < 0) {
                set_err(c, "the RealSense %s declares no depth (Z16) stream", model_name(c));
                goto fail;
        }
        r = claim_streams(c);
        if (r < 0) {
                describe_open_error(c, r, "claiming its video interfaces");
                goto fail;
        }

        c->info = (rsd_camera_info) {
                .baseline_m = c->model->baseline_m,
                .depth_scale = 0.001,   /* the default unit, unless GET_ADV says otherwise */
                .usb_bcd = c->dinfo.bcd_usb,
                .calibration_default = true,
        };
        snprintf(c->info.model, sizeof(c->info.model), "%s", c->model->name);
        snprintf(c->info.driver, sizeof(c->info.driver), "usb");
        snprintf(c->info.port, sizeof(c->info.port), "%s", c->dinfo.port);
        snprintf(c->info.firmware, sizeof(c->info.firmware), "unknown");
        if (hwmon_cmd(c, RSD_HWMON_GVD, NULL, reply, &d, &n) == 0 && rsd_hwmon_parse_gvd(d, n, &gvd) == 0) {
                snprintf(c->info.firmware, sizeof(c->info.firmware), "%s", gvd.firmware);
                snprintf(c->info.serial, sizeof(c->info.serial), "%s", gvd.serial);
        } else
                read_usb_serial(c, c->info.serial, sizeof(c->info.serial));
        if (!c->info.serial[0])
                snprintf(c->info.serial, sizeof(c->info.serial), "usb-%.27s", c->dinfo.port);
        const uint32_t p[4] = { RSD_CALIB_TABLE_DEPTH, 0, 0, 0 };
        c->have_calib = hwmon_cmd(c, RSD_HWMON_GETINTCAL, p, reply, &d, &n) == 0 &&
                        rsd_calib_parse_depth(d, n, &c->calib) == 0;
        if (c->have_calib) {
                c->info.baseline_m = c->calib.baseline_m;
                c->info.calibration_default = false;
        }
        /* depth units (re-read on every attach): GET_ADV's depth table; a camera outside
         * advanced mode may refuse it, and then has the default */
        const uint32_t pa[4] = { RSD_HWMON_ADV_DEPTH_TABLE, 0, 0, 0 };
        double scale;
        if (hwmon_cmd(c, RSD_HWMON_GET_ADV, pa, reply, &d, &n) == 0 && rsd_hwmon_parse_depth_units(d, n, &scale) == 0)
                c->info.depth_scale = scale;
        c->controls = (rsd_camera_controls) { .emitter_on = true, .laser_power_mw = 150, .exposure_us = 8500, .gain = 16 };
        read_controls(c);
        c->err[0] = 0;
        return 0;
fail:
        close_device(c);
        return r;
}

/* The first D4xx on the bus that opens. -ENODEV when there is none; the last error else. */
static int attach_first(ucam *c) {
        rsd_usb_device **list = NULL;
        int n, r = -ENODEV;

        n = c->t->ops->get_devices(c->t, &list);
        if (n < 0)
                return n;
        for (int i = 0; i < n && r < 0; i++) {
                rsd_usb_device_info di;
                if (c->t->ops->device_info(c->t, list[i], &di) < 0 || !rsd_d4xx_lookup(di.vid, di.pid))
                        continue;
                r = open_device(c, list[i]);
        }
        c->t->ops->free_devices(c->t, list, n);
        if (r == 0) {
                c->attached = true;
                c->stats.attaches++;
        }
        return r;
}

/* ---- streams ------------------------------------------------------------------------- */

static void on_xfer(rsd_usb_xfer *x);
static void on_depth_frame(const rsd_uvc_frame_out *f, void *user);
static void on_color_frame(const rsd_uvc_frame_out *f, void *user);

static void stream_free(ucam *c, ustream *s) {
        if (!s)
                return;
        for (unsigned i = 0; i < s->n_xfers; i++) {
                if (s->xfers[i].x.backend)
                        c->t->ops->xfer_done(c->t, &s->xfers[i].x);
                free(s->xfers[i].x.buf);
        }
        free(s->xfers);
        rsd_uvc_assembler_done(&s->as);
        free(s);
}

/* Probe, read back, check, commit; retried (librealsense tries 5 times). */
static int negotiate(ucam *c, ustream *s, rsd_uvc_probe *ret) {
        size_t len = rsd_uvc_probe_size(s->bcd_uvc);
        uint32_t expect = (uint32_t) s->width * (uint32_t) s->height * (uint32_t) rsd_uvc_pixfmt_bpp(s->pixfmt);
        uint8_t b[RSD_UVC_PROBE_MAX];
        rsd_uvc_probe want, got;
        int r = -EIO;

        rsd_uvc_probe_request(s->format_index, s->frame_index, s->interval, &want);
        for (int tries = 0; tries < PROBE_TRIES; tries++) {
                if (tries)
                        uv_sleep(10);
                rsd_uvc_probe_encode(&want, s->bcd_uvc, b, sizeof(b));
                r = ctrl(c, REQ_SET_CLASS_IF, UVC_SET_CUR, RSD_UVC_VS_PROBE_CONTROL << 8, s->iface, b, (uint16_t) len);
                if (r == -ENODEV)
                        return r;
                if (r < 0)
                        continue;
                r = ctrl(c, REQ_GET_CLASS_IF, UVC_GET_CUR, RSD_UVC_VS_PROBE_CONTROL << 8, s->iface, b, (uint16_t) len);
                if (r == -ENODEV)
                        return r;
                if (r < 0)
                        continue;
                r = rsd_uvc_probe_decode(b, (size_t) r, s->bcd_uvc, &got);
                if (r < 0)
                        continue;
                r = rsd_uvc_probe_check(&want, &got, expect);
                if (r < 0)
                        continue;
                rsd_uvc_probe_encode(&got, s->bcd_uvc, b, sizeof(b));
                r = ctrl(c, REQ_SET_CLASS_IF, UVC_SET_CUR, RSD_UVC_VS_COMMIT_CONTROL << 8, s->iface, b, (uint16_t) len);
                if (r == -ENODEV)
                        return r;
                if (r < 0)
                        continue;
                *ret = got;
                return 0;
        }
        return r;
}

static int stream_new(ucam *c, stream_kind kind, const rsd_camera_mode *m, ustream **ret) {
        const rsd_uvc_vs *vs = &c->cfg->vs[kind == STREAM_DEPTH ? c->depth_vs : c->color_vs];
        const rsd_uvc_format *fmt = kind == STREAM_DEPTH ? c->depth_fmt : c->color_fmt;
        const rsd_uvc_frame *fr = rsd_uvc_format_find_frame(fmt, m->width, m->height);
        rsd_uvc_probe got;
        ustream *s;
        uint32_t interval;
        int r;

        if (!fr || !rsd_uvc_frame_has_fps(fr, m->fps, &interval))
                return -EINVAL;
        s = calloc(1, sizeof(*s));
        if (!s)
                return -ENOMEM;
        *s = (ustream) {
                .c = c, .kind = kind, .h = c->h, .iface = vs->interface, .ep = vs->endpoint,
                .bcd_uvc = vs->vc < c->cfg->n_vc ? c->cfg->vc[vs->vc].bcd_uvc : 0x0100,
                .format_index = fmt->index, .frame_index = fr->index, .interval = interval,
                .pixfmt = fmt->pixfmt, .width = m->width, .height = m->height,
        };
        r = negotiate(c, s, &got);
        if (r < 0)
                goto fail;
        /* one transfer holds a whole payload when it is at least dwMaxPayloadTransferSize;
         * a multiple of wMaxPacketSize, or libusb may report OVERFLOW with undefined data */
        size_t pkt = vs->max_packet ? vs->max_packet : 512, want = got.max_payload_transfer_size;
        if (c->opt.max_transfer && want > c->opt.max_transfer)
                want = c->opt.max_transfer;
        s->xfer_size = (want + pkt - 1) / pkt * pkt;
        r = rsd_uvc_assembler_init(&s->as, got.max_video_frame_size, s->xfer_size,
                                   kind == STREAM_DEPTH ? on_depth_frame : on_color_frame, s);
        if (r < 0)
                goto fail;
        rsd_uvc_assembler_set_max_payload(&s->as, got.max_payload_transfer_size);
        s->n_xfers = RSD_CLAMP(c->opt.n_transfers, 2u, 16u);
        s->xfers = calloc(s->n_xfers, sizeof(*s->xfers));
        if (!s->xfers) {
                r = -ENOMEM;
                goto fail;
        }
        for (unsigned i = 0; i < s->n_xfers; i++) {
                uxfer *u = &s->xfers[i];
                u->s = s;
                u->x = (rsd_usb_xfer) { .handle = c->h, .endpoint = s->ep, .length = s->xfer_size, .cb = on_xfer, .user = u };
                u->x.buf = malloc(s->xfer_size);
                if (!u->x.buf) {
                        r = -ENOMEM;
                        goto fail;
                }
                r = c->t->ops->xfer_init(c->t, &u->x);
                if (r < 0)
                        goto fail;
        }
        *ret = s;
        return 0;
fail:
        stream_free(c, s);
        return r;
}

static int xfer_submit(ucam *c, uxfer *u) {
        int r = c->t->ops->submit(c->t, &u->x);
        if (r < 0)
                return r;
        u->in_flight = true;
        u->s->in_flight++;
        c->outstanding++;
        return 0;
}

static int stream_submit_all(ucam *c, ustream *s) {
        int r;
        for (unsigned i = 0; i < s->n_xfers; i++)
                if (!s->xfers[i].in_flight) {
                        r = xfer_submit(c, &s->xfers[i]);
                        if (r < 0)
                                return r;
                }
        return 0;
}

static void stream_cancel_all(ucam *c, ustream *s) {
        for (unsigned i = 0; i < s->n_xfers; i++)
                if (s->xfers[i].in_flight)
                        (void) c->t->ops->cancel(c->t, &s->xfers[i].x);   /* the callback follows */
}

/* Ends a stream: no more resubmits or frames. Freed once its transfers are back. */
static void stream_kill(ucam *c, ustream *s) {
        if (!s)
                return;
        /* its counters stay readable as the last stream's (device.info) */
        if (c->depth == s) {
                c->stats.depth = s->as.stats;
                c->depth = NULL;
        }
        if (c->color == s) {
                c->stats.color = s->as.stats;
                c->color = NULL;
        }
        s->dead = true;
        stream_cancel_all(c, s);
        s->next = c->dying;
        c->dying = s;
        schedule_work(c);
}

static void stop_streams(ucam *c) {
        stream_kill(c, c->depth);
        stream_kill(c, c->color);
        uv_timer_stop(&c->watchdog);
        c->rgb_fresh = false;
}

static void stream_fail(ucam *c, int err) {
        bool was = c->depth != NULL;
        stop_streams(c);
        if (was)
                emit(c, RSD_CAMERA_STREAM_ERROR, err);
}

static void on_xfer(rsd_usb_xfer *x) {
        uxfer *u = x->user;
        ustream *s = u->s;
        ucam *c = s->c;
        int r;

        u->in_flight = false;
        s->in_flight--;
        c->outstanding--;
        if (s->dead) {
                if (s->in_flight == 0)
                        schedule_work(c);
                return;
        }
        switch (x->status) {
        case RSD_USB_COMPLETED:
                s->errors = 0;
                s->activity++;
                rsd_uvc_assembler_push(&s->as, x->buf, x->actual);   /* may deliver, and stop() */
                break;
        case RSD_USB_TIMED_OUT:
                c->stats.timeouts++;
                break;
        case RSD_USB_OVERFLOW:
                /* the data is undefined: forget the frame in progress */
                c->stats.overflows++;
                rsd_uvc_assembler_reset(&s->as);
                break;
        case RSD_USB_STALL:
                c->stats.stalls++;
                s->halted = true;
                break;
        case RSD_USB_NO_DEVICE:
                c->detach_pending = true;
                schedule_work(c);
                return;
        case RSD_USB_CANCELLED:
                break;
        default:
                c->stats.xfer_errors++;
                if (++s->errors >= MAX_XFER_ERRORS) {
                        stream_fail(c, -EIO);
                        return;
                }
                break;
        }
        if (s->dead)
                return;
        if (s->halted || s->recovering) {
                rsd_uvc_assembler_reset(&s->as);
                if (s->in_flight == 0)
                        schedule_work(c);
                return;
        }
        r = xfer_submit(c, u);
        if (r == -ENODEV) {
                c->detach_pending = true;
                schedule_work(c);
        } else if (r < 0)
                stream_fail(c, r);
}

/* ---- frames -------------------------------------------------------------------------- */

static double period_ms(const ucam *c) {
        return c->mode.fps > 0 ? 1000.0 / c->mode.fps : 33.3;
}

static void on_color_frame(const rsd_uvc_frame_out *f, void *user) {
        ustream *s = user;
        ucam *c = s->c;
        size_t need = (size_t) s->width * (size_t) s->height * 3;

        if (s->dead || c->rgb_cap < need)
                return;
        if (s->pixfmt == RSD_UVC_PIX_UYVY)
                rsd_uyvy_to_rgb8(f->data, (size_t) s->width * 2, c->rgb, (size_t) s->width * 3, s->width, s->height);
        else
                rsd_yuy2_to_rgb8(f->data, (size_t) s->width * 2, c->rgb, (size_t) s->width * 3, s->width, s->height);
        c->rgb_fresh = true;
        c->rgb_time_ms = uv_now(c->cam.loop);
        c->rgb_has_pts = f->has_pts;
        c->rgb_pts_us = f->pts_us;
        s->recoveries = 0;
}

/* Depth drives delivery. The latest colour frame goes with it when it was not used yet and
 * is within 1.5 frame periods of it, by device timestamps (robust when the host loop is
 * late) or by arrival on the loop (in case the two functions' clocks differ: UNCONFIRMED);
 * otherwise depth goes alone (colour NULL): the two sensors are not hardware-synchronised,
 * and a stale picture would pair wrongly. */
static void on_depth_frame(const rsd_uvc_frame_out *f, void *user) {
        ustream *s = user;
        ucam *c = s->c;
        uint64_t now = uv_now(c->cam.loop), seq;
        const uint8_t *color = NULL;

        if (s->dead)
                return;
        c->lost += f->lost_before;
        if (f->meta.has_timing) {
                if (!c->have_seq0 || f->meta.frame_counter < c->seq0) {
                        c->have_seq0 = true;
                        c->seq0 = f->meta.frame_counter;
                }
                seq = f->meta.frame_counter - c->seq0;
        } else
                seq = c->stats.delivered + c->lost;
        double dt_dev = f->has_pts && c->rgb_has_pts ? fabs((double) f->pts_us - (double) c->rgb_pts_us) / 1000.0 : 1e9;
        if (c->color && c->rgb_fresh &&
            (dt_dev <= 1.5 * period_ms(c) || (double) (now - c->rgb_time_ms) <= 1.5 * period_ms(c))) {
                color = c->rgb;
                c->rgb_fresh = false;
        } else
                c->stats.color_unpaired++;
        rsd_frame fr = {
                .sequence = seq,
                .timestamp_ms = f->has_pts ? (double) f->pts_us / 1000.0
                                : f->meta.has_timing ? f->meta.sensor_timestamp_us / 1000.0 : (double) now,
                .width = s->width, .height = s->height,
                .depth = (const uint16_t *) (const void *) f->data,
                .color = color,
                .ir = NULL,     /* the IR stream is not opened yet */
        };
        s->recoveries = 0;
        c->stats.delivered++;
        if (c->cam.cb.on_frame)
                c->cam.cb.on_frame(&c->cam, &fr, c->cam.cb.user);
}

/* ---- the watchdog, recovery, hotplug ------------------------------------------------- */

/* ~10 frame periods without data on a stream: cancel its transfers, then (from the work
 * timer) clear_halt, re-commit and resubmit; bounded, then the stream fails. */
static void recover(ucam *c, ustream *s) {
        c->stats.recoveries++;
        s->recovering = true;
        stream_cancel_all(c, s);
        schedule_work(c);
}

static void on_watchdog(uv_timer_t *t) {
        ucam *c = t->data;
        ustream *d = c->depth, *col = c->color;

        if (!d || d->dead)
                return;
        if (!d->halted && !d->recovering && d->activity == 0) {
                if (++d->recoveries > MAX_RECOVERIES) {
                        stream_fail(c, -ETIMEDOUT);
                        return;
                }
                recover(c, d);
                if (col && !col->halted && !col->recovering)
                        recover(c, col);
        } else if (col && !col->dead && !col->halted && !col->recovering && col->activity == 0 && d->activity) {
                /* colour alone went quiet: depth goes on (delivered without colour meanwhile) */
                if (++col->recoveries > MAX_RECOVERIES)
                        stream_kill(c, col);
                else
                        recover(c, col);
        }
        d->activity = 0;
        if (c->color)
                c->color->activity = 0;
}

/* A halted or recovering stream whose transfers are all back: clear the halt, re-commit
 * after a watchdog trip, and stream again. */
static void restart_stream(ucam *c, ustream *s) {
        rsd_uvc_probe got;
        int r;

        /* synchronous requests run libusb's event handling: other transfers may call back
         * meanwhile, and a failure there may end this stream too */
        r = c->t->ops->clear_halt(c->t, c->h, s->ep);
        if (r == 0 && s->recovering && !s->dead)
                r = negotiate(c, s, &got);
        if (s->dead)
                return;
        if (r == -ENODEV) {
                c->detach_pending = true;
                return;
        }
        s->halted = s->recovering = false;
        rsd_uvc_assembler_reset(&s->as);
        if (r == 0)
                r = stream_submit_all(c, s);
        if (r == -ENODEV)
                c->detach_pending = true;
        else if (r < 0)
                stream_fail(c, r);
}

static void detach(ucam *c) {
        c->detach_pending = false;
        if (!c->attached)
                return;
        c->attached = false;
        c->stats.detaches++;
        stop_streams(c);
        emit(c, RSD_CAMERA_DETACHED, -ENODEV);
        uv_timer_start(&c->rescan, on_rescan, c->opt.rescan_ms, c->opt.rescan_ms);
}

static void try_reattach(ucam *c) {
        if (c->attached || c->h || c->outstanding || c->closing)
                return;      /* the old handle closes first (after every transfer is back) */
        if (attach_first(c) == 0) {
                uv_timer_stop(&c->rescan);
                c->have_seq0 = false;
                emit(c, RSD_CAMERA_ATTACHED, 0);
        }
}

static void on_rescan(uv_timer_t *t) {
        try_reattach(t->data);
}

/* Recorded here, acted on from the loop: an ARRIVED callback may not do synchronous
 * requests, and ENUMERATE-style duplicates are dropped when handled. */
static void on_hotplug(rsd_usb_transport *t, rsd_usb_device *dev, bool arrived, void *user) {
        ucam *c = user;

        if (c->closing || c->n_events >= MAX_EVENTS)
                return;      /* the rescan timer catches up with anything dropped */
        c->events[c->n_events++] = (hp_event) { .dev = t->ops->ref(t, dev), .arrived = arrived };
        schedule_work(c);
}

static void handle_events(ucam *c) {
        int n = c->n_events;

        c->n_events = 0;
        for (int i = 0; i < n; i++) {
                hp_event *e = &c->events[i];
                if (!e->arrived && c->attached && e->dev == c->dev)
                        c->detach_pending = true;
                else if (e->arrived && !c->attached) {
                        rsd_usb_device_info di;
                        if (c->t->ops->device_info(c->t, e->dev, &di) == 0 && rsd_d4xx_lookup(di.vid, di.pid))
                                uv_timer_start(&c->rescan, on_rescan, 0, c->opt.rescan_ms);
                }
                c->t->ops->unref(c->t, e->dev);
        }
}

static void finalize(ucam *c);

static void on_work(uv_timer_t *t) {
        ucam *c = t->data;

        handle_events(c);
        if (c->detach_pending)
                detach(c);
        ustream *cur[2] = { c->depth, c->color };
        for (int k = 0; k < 2; k++) {
                ustream *s = cur[k];
                if (s && !s->dead && (s->halted || s->recovering) && s->in_flight == 0)
                        restart_stream(c, s);
        }
        if (c->detach_pending)
                detach(c);
        for (ustream **pp = &c->dying; *pp;) {
                ustream *s = *pp;
                if (s->in_flight) {
                        pp = &s->next;
                        continue;
                }
                *pp = s->next;
                /* a bulk UVC stream stops with CLEAR_FEATURE(ENDPOINT_HALT), unless a newer
                 * stream already runs on the endpoint */
                bool busy = (c->depth && c->depth->ep == s->ep) || (c->color && c->color->ep == s->ep);
                if (c->attached && c->h == s->h && !busy)
                        (void) c->t->ops->clear_halt(c->t, c->h, s->ep);
                stream_free(c, s);
        }
        if (!c->attached && c->outstanding == 0 && c->h)
                close_device(c);
        if (c->closing && c->outstanding == 0 && !c->dying)
                finalize(c);
}

/* ---- lifecycle ----------------------------------------------------------------------- */

static void on_handle_closed(uv_handle_t *h) {
        ucam *c = h->data;
        if (--c->open_handles == 0) {
                free(c->rgb);
                free(c->cfg);
                free(c);
        }
}

static void finalize(ucam *c) {
        if (c->finalized)
                return;
        c->finalized = true;
        for (int i = 0; i < c->n_events; i++)
                c->t->ops->unref(c->t, c->events[i].dev);
        c->n_events = 0;
        close_device(c);
        c->t->ops->free(c->t);
        c->t = NULL;
        uv_close((uv_handle_t *) &c->work, on_handle_closed);
        uv_close((uv_handle_t *) &c->watchdog, on_handle_closed);
        uv_close((uv_handle_t *) &c->rescan, on_handle_closed);
}

static void usb_destroy(rsd_camera *cam) {
        ucam *c = ucam_from(cam);

        if (c->closing)
                return;
        c->closing = true;
        c->cam.cb = (rsd_camera_callbacks) { 0 };
        stop_streams(c);
        uv_timer_stop(&c->rescan);
        if (c->outstanding == 0)
                on_work(&c->work);   /* frees the dead streams and finalizes */
}

/* ---- rsd_camera ops ------------------------------------------------------------------ */

static int usb_get_info(rsd_camera *cam, rsd_camera_info *ret) {
        *ret = ucam_from(cam)->info;
        return 0;
}

static int usb_list_modes(rsd_camera *cam, rsd_camera_mode *modes, size_t max) {
        ucam *c = ucam_from(cam);
        if (!c->depth_fmt)
                return 0;
        return rsd_uvc_format_modes(c->depth_fmt, modes, max);
}

static bool mode_declared(ucam *c, const rsd_camera_mode *m) {
        const rsd_uvc_frame *fr;
        if (!m || !c->depth_fmt)
                return false;
        fr = rsd_uvc_format_find_frame(c->depth_fmt, m->width, m->height);
        return fr && rsd_uvc_frame_has_fps(fr, m->fps, NULL);
}

static int usb_get_default_mode(rsd_camera *cam, rsd_camera_mode *ret) {
        ucam *c = ucam_from(cam);
        bool usb3 = rsd_d4xx_bcd_is_usb3(c->dinfo.bcd_usb);
        rsd_camera_mode m = c->model ? (usb3 ? c->model->depth_usb3 : c->model->depth_usb2) : (rsd_camera_mode) { 0 };

        if (mode_declared(c, &m)) {
                *ret = m;
                return 0;
        }
        /* else the first mode the device declares */
        if (usb_list_modes(cam, &m, 1) < 1)
                return -ENOENT;
        *ret = m;
        return 0;
}

static int usb_get_intrinsics(rsd_camera *cam, const rsd_camera_mode *mode, rsd_intrinsics *ret) {
        ucam *c = ucam_from(cam);
        if (!mode_declared(c, mode))
                return -EINVAL;
        if (c->have_calib)
                return rsd_calib_depth_intrinsics(&c->calib, mode->width, mode->height, ret);
        return rsd_d4xx_default_intrinsics(c->model, mode->width, mode->height, ret);
}

static int usb_get_controls(rsd_camera *cam, rsd_camera_controls *ret) {
        *ret = ucam_from(cam)->controls;
        return 0;
}

static bool usb_is_attached(rsd_camera *cam) {
        return ucam_from(cam)->attached;
}

static int usb_stop(rsd_camera *cam) {
        stop_streams(ucam_from(cam));
        return 0;
}

static int usb_start(rsd_camera *cam, const rsd_camera_mode *mode) {
        ucam *c = ucam_from(cam);
        ustream *d = NULL, *col = NULL;
        int r;

        if (!c->attached || c->detach_pending)
                return -ENODEV;
        if (c->depth)
                return -EBUSY;
        if (!mode_declared(c, mode))
                return -EINVAL;
        read_controls(c);           /* the settings this stream records */
        r = stream_new(c, STREAM_DEPTH, mode, &d);
        if (r == -ENODEV) {
                c->detach_pending = true;
                schedule_work(c);
        }
        if (r < 0)
                return r;
        /* colour only when the colour sensor declares the same size and rate */
        if (c->opt.color && c->color_fmt) {
                size_t need = (size_t) mode->width * (size_t) mode->height * 3;
                if (c->rgb_cap < need) {
                        uint8_t *p = realloc(c->rgb, need);
                        if (p) {
                                c->rgb = p;
                                c->rgb_cap = need;
                        }
                }
                if (c->rgb_cap >= need && stream_new(c, STREAM_COLOR, mode, &col) < 0)
                        col = NULL;
        }
        c->mode = *mode;
        c->depth = d;
        c->color = col;
        c->have_seq0 = false;
        c->lost = 0;
        c->rgb_fresh = false;
        memset(&c->stats.depth, 0, sizeof(c->stats.depth));
        memset(&c->stats.color, 0, sizeof(c->stats.color));
        /* a clean endpoint after the commit and before the first transfer, as librealsense
         * does (a previous stream may have left it halted) */
        r = c->t->ops->clear_halt(c->t, c->h, d->ep);
        if (r != -ENODEV) {
                if (col)
                        (void) c->t->ops->clear_halt(c->t, c->h, col->ep);
                r = stream_submit_all(c, d);
        }
        if (r == 0 && col && stream_submit_all(c, col) < 0)
                stream_kill(c, col);
        if (r < 0) {
                stop_streams(c);
                if (r == -ENODEV) {
                        c->detach_pending = true;
                        schedule_work(c);
                }
                return r;
        }
        uint64_t wd = (uint64_t) (10 * period_ms(c)) + 1;
        wd = RSD_MAX(wd, 100);
        uv_timer_start(&c->watchdog, on_watchdog, wd, wd);
        return 0;
}

static const rsd_camera_ops usb_ops = {
        .name = "usb",
        .destroy = usb_destroy,
        .get_info = usb_get_info,
        .list_modes = usb_list_modes,
        .get_default_mode = usb_get_default_mode,
        .get_intrinsics = usb_get_intrinsics,
        .get_controls = usb_get_controls,
        .set_controls = usb_set_controls,
        .start = usb_start,
        .stop = usb_stop,
        .is_attached = usb_is_attached,
};

int rsd_usb_camera_get_stats(rsd_camera *cam, rsd_usb_camera_stats *ret) {
        ucam *c;
        if (!rsd_camera_is_usb(cam))
                return -EINVAL;
        c = ucam_from(cam);
        *ret = c->stats;
        if (c->depth)
                ret->depth = c->depth->as.stats;
        if (c->color)
                ret->color = c->color->as.stats;
        return 0;
}

const char *rsd_usb_camera_last_error(rsd_camera *cam) {
        return rsd_camera_is_usb(cam) ? ucam_from(cam)->err : "";
}

int rsd_usb_camera_new(uv_loop_t *loop, rsd_usb_transport *t, const rsd_usb_camera_options *o,
                       rsd_camera **ret, char *errbuf, size_t errlen) {
        ucam *c;
        int r;

        if (!t) {
                r = rsd_usb_transport_libusb_new(loop, &t);
                if (r < 0) {
                        if (errbuf)
                                snprintf(errbuf, errlen, "cannot initialise libusb: %s", strerror(-r));
                        return r;
                }
        }
        c = calloc(1, sizeof(*c));
        if (!c) {
                t->ops->free(t);
                return -ENOMEM;
        }
        c->cam.ops = &usb_ops;
        c->cam.loop = loop;
        c->t = t;
        if (o)
                c->opt = *o;
        else
                rsd_usb_camera_options_init(&c->opt);
        if (c->opt.rescan_ms == 0)
                c->opt.rescan_ms = 1000;
        c->depth_vs = c->color_vs = -1;
        uv_timer_init(loop, &c->work);
        uv_timer_init(loop, &c->watchdog);
        uv_timer_init(loop, &c->rescan);
        c->work.data = c->watchdog.data = c->rescan.data = c;
        c->open_handles = 3;

        r = attach_first(c);
        if (r < 0) {
                if (errbuf)
                        snprintf(errbuf, errlen, "%s",
                                 r == -ENODEV && !c->err[0] ? "no RealSense D4xx camera found on USB (vendor 0x8086)"
                                 : c->err[0]              ? c->err
                                                          : strerror(-r));
                c->closing = true;
                finalize(c);
                return r;
        }
        /* Hotplug where the platform has it; the rescan timer covers the rest. */
        c->hotplug = t->ops->hotplug_register(t, RSD_D4XX_VID, on_hotplug, c) == 0;
        *ret = &c->cam;
        return 0;
}
