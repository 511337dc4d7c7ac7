/* The libusb backend of the transport seam, inside the libuv loop.
 *
 * Why in the loop and not on an event thread: rsd's camera code, the recorder and the RPC
 * server all live on one loop thread. libusb lets a single-threaded program drive it from
 * its own poll loop (realsense-usb.md §6): every fd libusb wants watched gets one uv_poll
 * (libuv allows one per fd), and readiness calls libusb_handle_events_timeout() with a zero
 * timeout, which runs transfer and hotplug callbacks right there on the loop, with no
 * uv_async hand-over, locks or copies between threads. On Linux usbfs signals URB
 * completion with POLLOUT on the device fd (so UV_WRITABLE), and libusb's internal eventfd
 * and timerfd use POLLIN. libusb's own timeouts come through that timerfd when
 * libusb_pollfds_handle_timeouts() says so (always on Linux); otherwise a uv timer follows
 * libusb_get_next_timeout(). The fds can exist before the notifiers are installed, so the
 * initial set is read with libusb_get_pollfds() first. */
#include <errno.h>
#include <libusb.h>
#include <poll.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/time.h>

#include "daemon/device/usb/usb_transport.h"

typedef struct lu_transport lu_transport;

typedef struct lu_poll {
        uv_poll_t poll;
        int fd;
        lu_transport *t;
        struct lu_poll *next;
} lu_poll;

struct lu_transport {
        rsd_usb_transport t;
        libusb_context *ctx;
        lu_poll *polls;
        int open_handles;            /* uv handles not yet closed */
        bool poll_failed;            /* a descriptor libusb gave could not be watched by the loop */
        bool freeing;
        bool own_timeouts;           /* libusb's timeouts need a uv timer */
        uv_timer_t timer;
        bool have_hotplug;
        libusb_hotplug_callback_handle hotplug;
        rsd_usb_hotplug_cb hotplug_cb;
        void *hotplug_user;
};

static lu_transport *lu(rsd_usb_transport *t) {
        return (lu_transport *) t;
}

static int lu_errno(int r) {
        switch (r) {
        case LIBUSB_SUCCESS: return 0;
        case LIBUSB_ERROR_IO: return -EIO;
        case LIBUSB_ERROR_INVALID_PARAM: return -EINVAL;
        case LIBUSB_ERROR_ACCESS: return -EACCES;
        case LIBUSB_ERROR_NO_DEVICE: return -ENODEV;
        case LIBUSB_ERROR_NOT_FOUND: return -ENOENT;
        case LIBUSB_ERROR_BUSY: return -EBUSY;
        case LIBUSB_ERROR_TIMEOUT: return -ETIMEDOUT;
        case LIBUSB_ERROR_OVERFLOW: return -EOVERFLOW;
        case LIBUSB_ERROR_PIPE: return -EPIPE;
        case LIBUSB_ERROR_INTERRUPTED: return -EINTR;
        case LIBUSB_ERROR_NO_MEM: return -ENOMEM;
        case LIBUSB_ERROR_NOT_SUPPORTED: return -EOPNOTSUPP;
        default: return r < 0 ? -EIO : r;
        }
}

static void lu_handle_closed(uv_handle_t *h) {
        lu_transport *t = h->data;

        if (h->type == UV_POLL)
                free(h);             /* the uv_poll_t is the first member of its lu_poll */
        if (--t->open_handles == 0 && t->freeing)
                free(t);
}

static void lu_arm_timer(lu_transport *t);

static void lu_handle_events(lu_transport *t) {
        struct timeval zero = { 0, 0 };

        libusb_handle_events_timeout(t->ctx, &zero);
        if (t->own_timeouts)
                lu_arm_timer(t);
}

static void on_lu_timer(uv_timer_t *h) {
        lu_handle_events(h->data);
}

static void lu_arm_timer(lu_transport *t) {
        struct timeval tv;

        if (t->freeing)
                return;
        if (libusb_get_next_timeout(t->ctx, &tv) == 1)
                uv_timer_start(&t->timer, on_lu_timer, (uint64_t) tv.tv_sec * 1000 + (uint64_t) (tv.tv_usec + 999) / 1000, 0);
        else
                uv_timer_stop(&t->timer);
}

static void on_lu_poll(uv_poll_t *h, int status, int events) {
        lu_poll *p = (lu_poll *) h;
        /* on an error status too: libusb learns of a dead fd by handling it */
        lu_handle_events(p->t);
}

static int poll_events(short ev) {
        return (ev & POLLIN ? UV_READABLE : 0) | (ev & POLLOUT ? UV_WRITABLE : 0);
}

static void on_pollfd_added(int fd, short events, void *user) {
        lu_transport *t = user;
        lu_poll *p;

        for (p = t->polls; p; p = p->next)
                if (p->fd == fd) {
                        uv_poll_start(&p->poll, poll_events(events), on_lu_poll);
                        return;
                }
        p = calloc(1, sizeof(*p));
        if (!p || uv_poll_init(t->t.loop, &p->poll, fd) < 0) {
                /* No way to report from a notifier: the open that made the descriptor fails
                 * instead (a transfer on it would never be seen to complete). */
                free(p);
                t->poll_failed = true;
                return;
        }
        p->fd = fd;
        p->t = t;
        p->poll.data = t;
        p->next = t->polls;
        t->polls = p;
        t->open_handles++;
        uv_poll_start(&p->poll, poll_events(events), on_lu_poll);
}

/* Can fire inside libusb_close() or libusb_exit(). */
static void on_pollfd_removed(int fd, void *user) {
        lu_transport *t = user;

        for (lu_poll **pp = &t->polls; *pp; pp = &(*pp)->next)
                if ((*pp)->fd == fd) {
                        lu_poll *p = *pp;
                        *pp = p->next;
                        uv_poll_stop(&p->poll);
                        uv_close((uv_handle_t *) &p->poll, lu_handle_closed);
                        return;
                }
}

static void lu_free(rsd_usb_transport *tt) {
        lu_transport *t = lu(tt);

        if (!t)
                return;
        if (t->have_hotplug)
                libusb_hotplug_deregister_callback(t->ctx, t->hotplug);
        t->freeing = true;
        libusb_exit(t->ctx);         /* removal notifiers close most polls */
        while (t->polls) {
                lu_poll *p = t->polls;
                t->polls = p->next;
                uv_poll_stop(&p->poll);
                uv_close((uv_handle_t *) &p->poll, lu_handle_closed);
        }
        uv_close((uv_handle_t *) &t->timer, lu_handle_closed);
}

static int lu_get_devices(rsd_usb_transport *tt, rsd_usb_device ***ret) {
        libusb_device **list;
        ssize_t n = libusb_get_device_list(lu(tt)->ctx, &list);
        rsd_usb_device **out;

        if (n < 0)
                return lu_errno((int) n);
        out = calloc((size_t) n + 1, sizeof(*out));
        if (!out) {
                libusb_free_device_list(list, 1);
                return -ENOMEM;
        }
        for (ssize_t i = 0; i < n; i++)
                out[i] = (rsd_usb_device *) libusb_ref_device(list[i]);
        libusb_free_device_list(list, 1);
        *ret = out;
        return (int) n;
}

static void lu_free_devices(rsd_usb_transport *t, rsd_usb_device **list, int n) {
        if (!list)
                return;
        for (int i = 0; i < n; i++)
                libusb_unref_device((libusb_device *) list[i]);
        free(list);
}

static rsd_usb_device *lu_ref(rsd_usb_transport *t, rsd_usb_device *d) {
        return (rsd_usb_device *) libusb_ref_device((libusb_device *) d);
}

static void lu_unref(rsd_usb_transport *t, rsd_usb_device *d) {
        if (d)
                libusb_unref_device((libusb_device *) d);
}

static int lu_device_info(rsd_usb_transport *t, rsd_usb_device *d, rsd_usb_device_info *ret) {
        libusb_device *dev = (libusb_device *) d;
        struct libusb_device_descriptor dd;
        uint8_t ports[8];
        int r, n, off;

        r = libusb_get_device_descriptor(dev, &dd);
        if (r < 0)
                return lu_errno(r);
        *ret = (rsd_usb_device_info) {
                .vid = dd.idVendor, .pid = dd.idProduct, .bcd_usb = dd.bcdUSB,
                .bus = libusb_get_bus_number(dev), .address = libusb_get_device_address(dev),
        };
        n = libusb_get_port_numbers(dev, ports, sizeof(ports));
        off = snprintf(ret->port, sizeof(ret->port), "%u", ret->bus);
        for (int i = 0; i < n && off > 0 && (size_t) off < sizeof(ret->port); i++)
                off += snprintf(ret->port + off, sizeof(ret->port) - (size_t) off, "%c%u", i ? '.' : '-', ports[i]);
        return 0;
}

static int lu_open(rsd_usb_transport *t, rsd_usb_device *d, bool detach, rsd_usb_handle **ret) {
        libusb_device_handle *h;
        int r = libusb_open((libusb_device *) d, &h);

        if (r < 0)
                return lu_errno(r);
        lu_transport *lt = (lu_transport *) t;
        if (lt->poll_failed) {
                lt->poll_failed = false;
                libusb_close(h);
                return -EBADFD;      /* the loop cannot watch the device's descriptor */
        }
        if (detach)
                (void) libusb_set_auto_detach_kernel_driver(h, 1);   /* NOT_SUPPORTED off Linux */
        *ret = (rsd_usb_handle *) h;
        return 0;
}

static void lu_close(rsd_usb_transport *t, rsd_usb_handle *h) {
        if (h)
                libusb_close((libusb_device_handle *) h);
}

static int lu_claim(rsd_usb_transport *t, rsd_usb_handle *h, int iface) {
        return lu_errno(libusb_claim_interface((libusb_device_handle *) h, iface));
}

static int lu_release(rsd_usb_transport *t, rsd_usb_handle *h, int iface) {
        return lu_errno(libusb_release_interface((libusb_device_handle *) h, iface));
}

static int lu_control(rsd_usb_transport *t, rsd_usb_handle *h, uint8_t rt, uint8_t req, uint16_t value,
                      uint16_t index, uint8_t *data, uint16_t length, unsigned timeout_ms) {
        int r = libusb_control_transfer((libusb_device_handle *) h, rt, req, value, index, data, length, timeout_ms);
        return r < 0 ? lu_errno(r) : r;
}

static int lu_clear_halt(rsd_usb_transport *t, rsd_usb_handle *h, uint8_t ep) {
        return lu_errno(libusb_clear_halt((libusb_device_handle *) h, ep));
}

static int lu_xfer_init(rsd_usb_transport *t, rsd_usb_xfer *x) {
        x->backend = libusb_alloc_transfer(0);
        return x->backend ? 0 : -ENOMEM;
}

static void lu_xfer_done(rsd_usb_transport *t, rsd_usb_xfer *x) {
        libusb_free_transfer(x->backend);
        x->backend = NULL;
}

static void LIBUSB_CALL on_lu_xfer(struct libusb_transfer *lt) {
        rsd_usb_xfer *x = lt->user_data;

        switch (lt->status) {
        case LIBUSB_TRANSFER_COMPLETED: x->status = RSD_USB_COMPLETED; break;
        case LIBUSB_TRANSFER_TIMED_OUT: x->status = RSD_USB_TIMED_OUT; break;
        case LIBUSB_TRANSFER_CANCELLED: x->status = RSD_USB_CANCELLED; break;
        case LIBUSB_TRANSFER_STALL: x->status = RSD_USB_STALL; break;
        case LIBUSB_TRANSFER_NO_DEVICE: x->status = RSD_USB_NO_DEVICE; break;
        case LIBUSB_TRANSFER_OVERFLOW: x->status = RSD_USB_OVERFLOW; break;
        default: x->status = RSD_USB_ERROR; break;
        }
        x->actual = lt->actual_length > 0 ? (size_t) lt->actual_length : 0;
        x->cb(x);
}

static int lu_submit(rsd_usb_transport *t, rsd_usb_xfer *x) {
        struct libusb_transfer *lt = x->backend;

        if (x->length > (size_t) INT32_MAX)
                return -EINVAL;
        libusb_fill_bulk_transfer(lt, (libusb_device_handle *) x->handle, x->endpoint, x->buf, (int) x->length,
                                  on_lu_xfer, x, 0);
        return lu_errno(libusb_submit_transfer(lt));
}

static int lu_cancel(rsd_usb_transport *t, rsd_usb_xfer *x) {
        int r = libusb_cancel_transfer(x->backend);
        return r == LIBUSB_ERROR_NOT_FOUND ? 0 : lu_errno(r);    /* already completing */
}

static int put(uint8_t *buf, size_t cap, size_t *off, const void *p, size_t n) {
        if (n > cap - *off)
                return -ENOBUFS;
        if (n)
                memcpy(buf + *off, p, n);
        *off += n;
        return 0;
}

/* libusb keeps the descriptors it read from sysfs only parsed, with every class-specific
 * descriptor in the `extra` of what precedes it; writing them back in order gives the
 * original stream for the interface/endpoint layouts UVC uses. */
static int lu_config_descriptor(rsd_usb_transport *t, rsd_usb_device *d, uint8_t *buf, size_t cap) {
        struct libusb_config_descriptor *cd;
        size_t off = 0;
        int r = libusb_get_config_descriptor((libusb_device *) d, 0, &cd);

        if (r < 0)
                return lu_errno(r);
        uint8_t h[9] = { 9, 2, 0, 0, cd->bNumInterfaces, cd->bConfigurationValue, cd->iConfiguration,
                         cd->bmAttributes, cd->MaxPower };
        r = put(buf, cap, &off, h, 9);
        if (r == 0)
                r = put(buf, cap, &off, cd->extra, (size_t) cd->extra_length);
        for (int i = 0; r == 0 && i < cd->bNumInterfaces; i++)
                for (int a = 0; r == 0 && a < cd->interface[i].num_altsetting; a++) {
                        const struct libusb_interface_descriptor *id = &cd->interface[i].altsetting[a];
                        uint8_t ib[9] = { 9, 4, id->bInterfaceNumber, id->bAlternateSetting, id->bNumEndpoints,
                                          id->bInterfaceClass, id->bInterfaceSubClass, id->bInterfaceProtocol,
                                          id->iInterface };
                        r = put(buf, cap, &off, ib, 9);
                        if (r == 0)
                                r = put(buf, cap, &off, id->extra, (size_t) id->extra_length);
                        for (int e = 0; r == 0 && e < id->bNumEndpoints; e++) {
                                const struct libusb_endpoint_descriptor *ed = &id->endpoint[e];
                                uint8_t eb[9] = { ed->bLength == 9 ? 9 : 7, 5, ed->bEndpointAddress, ed->bmAttributes,
                                                  (uint8_t) ed->wMaxPacketSize, (uint8_t) (ed->wMaxPacketSize >> 8),
                                                  ed->bInterval, ed->bRefresh, ed->bSynchAddress };
                                r = put(buf, cap, &off, eb, eb[0]);
                                if (r == 0)
                                        r = put(buf, cap, &off, ed->extra, (size_t) ed->extra_length);
                        }
                }
        libusb_free_config_descriptor(cd);
        if (r < 0)
                return r;
        if (off > 0xFFFF)
                return -E2BIG;
        buf[2] = (uint8_t) off;
        buf[3] = (uint8_t) (off >> 8);
        return (int) off;
}

/* Inside libusb's event handling: only records (the camera acts from its own timer). */
static int LIBUSB_CALL on_lu_hotplug(libusb_context *ctx, libusb_device *dev, libusb_hotplug_event ev, void *user) {
        lu_transport *t = user;

        if (t->hotplug_cb && !t->freeing)
                t->hotplug_cb(&t->t, (rsd_usb_device *) dev, ev == LIBUSB_HOTPLUG_EVENT_DEVICE_ARRIVED, t->hotplug_user);
        return 0;
}

static int lu_hotplug_register(rsd_usb_transport *tt, uint16_t vid, rsd_usb_hotplug_cb cb, void *user) {
        lu_transport *t = lu(tt);
        int r;

        if (!libusb_has_capability(LIBUSB_CAP_HAS_HOTPLUG))
                return -EOPNOTSUPP;
        if (t->have_hotplug)
                return -EALREADY;
        t->hotplug_cb = cb;
        t->hotplug_user = user;
        r = libusb_hotplug_register_callback(t->ctx, LIBUSB_HOTPLUG_EVENT_DEVICE_ARRIVED | LIBUSB_HOTPLUG_EVENT_DEVICE_LEFT,
                                             0, vid, LIBUSB_HOTPLUG_MATCH_ANY, LIBUSB_HOTPLUG_MATCH_ANY,
                                             on_lu_hotplug, t, &t->hotplug);
        if (r < 0)
                return lu_errno(r);
        t->have_hotplug = true;
        return 0;
}

static const rsd_usb_transport_ops lu_ops = {
        .name = "libusb",
        .free = lu_free,
        .get_devices = lu_get_devices,
        .free_devices = lu_free_devices,
        .ref = lu_ref,
        .unref = lu_unref,
        .device_info = lu_device_info,
        .open = lu_open,
        .close = lu_close,
        .claim = lu_claim,
        .release = lu_release,
        .control = lu_control,
        .clear_halt = lu_clear_halt,
        .xfer_init = lu_xfer_init,
        .xfer_done = lu_xfer_done,
        .submit = lu_submit,
        .cancel = lu_cancel,
        .hotplug_register = lu_hotplug_register,
        .config_descriptor = lu_config_descriptor,
};

int rsd_usb_transport_libusb_new(uv_loop_t *loop, rsd_usb_transport **ret) {
        lu_transport *t = calloc(1, sizeof(*t));
        const struct libusb_pollfd **fds;
        int r;

        if (!t)
                return -ENOMEM;
        r = libusb_init(&t->ctx);    /* libusb_init_context only arrives in 1.0.27 */
        if (r < 0) {
                free(t);
                return lu_errno(r);
        }
        (void) libusb_set_option(t->ctx, LIBUSB_OPTION_LOG_LEVEL,
                                 getenv("RSD_USB_DEBUG") ? LIBUSB_LOG_LEVEL_DEBUG : LIBUSB_LOG_LEVEL_NONE);
        t->t.ops = &lu_ops;
        t->t.loop = loop;
        uv_timer_init(loop, &t->timer);
        t->timer.data = t;
        t->open_handles = 1;
        t->own_timeouts = !libusb_pollfds_handle_timeouts(t->ctx);
        fds = libusb_get_pollfds(t->ctx);
        if (fds) {
                for (int i = 0; fds[i]; i++)
                        on_pollfd_added(fds[i]->fd, fds[i]->events, t);
                libusb_free_pollfds(fds);
        }
        libusb_set_pollfd_notifiers(t->ctx, on_pollfd_added, on_pollfd_removed, t);
        *ret = &t->t;
        return 0;
}

const char *rsd_usb_status_to_string(rsd_usb_status s) {
        static const char *const names[] = {
                [RSD_USB_COMPLETED] = "completed", [RSD_USB_ERROR] = "error", [RSD_USB_TIMED_OUT] = "timed out",
                [RSD_USB_CANCELLED] = "cancelled", [RSD_USB_STALL] = "stall", [RSD_USB_NO_DEVICE] = "no device",
                [RSD_USB_OVERFLOW] = "overflow",
        };
        if ((unsigned) s >= sizeof(names) / sizeof(names[0]))
                return "unknown";
        return names[s];
}
