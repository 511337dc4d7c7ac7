/* The transport seam: the dozen libusb calls rsd's USB camera uses, behind an ops table, so
 * the camera (usb_camera.c) runs unchanged over libusb (usb_transport_libusb.c) and over a
 * fault-injecting fake in the unit tests (tests/unit/usb_transport_fake.c).
 *
 * Rules every backend keeps:
 * - Everything runs on the loop thread; transfer and hotplug callbacks are called from the
 *   loop (never from inside submit() or cancel()).
 * - A submitted transfer's callback runs exactly once (completed, failed or cancelled).
 * - Control transfers are synchronous (short, 100 ms-bounded EP0 requests at open and
 *   stream start); bulk transfers are asynchronous.
 * - Functions return 0 (or a byte count) or a negative errno: -ENODEV once the device is
 *   gone, -EBUSY for an interface held by another driver, -EACCES without permission,
 *   -EPIPE for a STALL, -ETIMEDOUT. */
#pragma once
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <uv.h>

typedef struct rsd_usb_transport rsd_usb_transport;
typedef struct rsd_usb_device rsd_usb_device;     /* a device on the bus, reference-counted */
typedef struct rsd_usb_handle rsd_usb_handle;     /* an open device */
typedef struct rsd_usb_xfer rsd_usb_xfer;

typedef struct rsd_usb_device_info {
        uint16_t vid, pid, bcd_usb;
        uint8_t bus, address;
        char port[32];                            /* "bus-port.port", the attachment */
} rsd_usb_device_info;

typedef enum rsd_usb_status {
        RSD_USB_COMPLETED,
        RSD_USB_ERROR,
        RSD_USB_TIMED_OUT,
        RSD_USB_CANCELLED,
        RSD_USB_STALL,
        RSD_USB_NO_DEVICE,
        RSD_USB_OVERFLOW,                         /* the device sent more: data undefined */
} rsd_usb_status;

typedef void (*rsd_usb_xfer_cb)(rsd_usb_xfer *x);

/* A bulk IN transfer. The caller owns it and its buffer; xfer_init/xfer_done attach the
 * backend's state. */
struct rsd_usb_xfer {
        rsd_usb_handle *handle;
        uint8_t endpoint;
        uint8_t *buf;
        size_t length;
        size_t actual;                            /* set before cb */
        rsd_usb_status status;                    /* set before cb */
        rsd_usb_xfer_cb cb;
        void *user;
        void *backend;
};

/* From the loop, never inside a libusb call the camera made: record and act later. */
typedef void (*rsd_usb_hotplug_cb)(rsd_usb_transport *t, rsd_usb_device *dev, bool arrived, void *user);

typedef struct rsd_usb_transport_ops {
        const char *name;
        /* Frees after every handle is closed and every transfer has called back; uv
         * handles are closed asynchronously (run the loop afterwards). */
        void (*free)(rsd_usb_transport *t);
        /* The devices on the bus, each referenced; count or -errno. */
        int (*get_devices)(rsd_usb_transport *t, rsd_usb_device ***ret);
        void (*free_devices)(rsd_usb_transport *t, rsd_usb_device **list, int n);
        rsd_usb_device *(*ref)(rsd_usb_transport *t, rsd_usb_device *d);
        void (*unref)(rsd_usb_transport *t, rsd_usb_device *d);
        int (*device_info)(rsd_usb_transport *t, rsd_usb_device *d, rsd_usb_device_info *ret);
        /* Opens with automatic kernel-driver detach when detach is set. */
        int (*open)(rsd_usb_transport *t, rsd_usb_device *d, bool detach, rsd_usb_handle **ret);
        void (*close)(rsd_usb_transport *t, rsd_usb_handle *h);
        int (*claim)(rsd_usb_transport *t, rsd_usb_handle *h, int iface);
        int (*release)(rsd_usb_transport *t, rsd_usb_handle *h, int iface);
        /* Returns the bytes transferred. */
        int (*control)(rsd_usb_transport *t, rsd_usb_handle *h, uint8_t request_type, uint8_t request,
                       uint16_t value, uint16_t index, uint8_t *data, uint16_t length, unsigned timeout_ms);
        int (*clear_halt)(rsd_usb_transport *t, rsd_usb_handle *h, uint8_t endpoint);
        int (*xfer_init)(rsd_usb_transport *t, rsd_usb_xfer *x);
        void (*xfer_done)(rsd_usb_transport *t, rsd_usb_xfer *x);
        int (*submit)(rsd_usb_transport *t, rsd_usb_xfer *x);
        int (*cancel)(rsd_usb_transport *t, rsd_usb_xfer *x);
        /* Optional (may be NULL): the configuration descriptor set as the platform cached it
         * at enumeration, for when GET_DESCRIPTOR on EP0 fails. Returns the byte count. */
        int (*config_descriptor)(rsd_usb_transport *t, rsd_usb_device *d, uint8_t *buf, size_t cap);
        /* Arrival/removal of vid devices; -EOPNOTSUPP when the platform has no hotplug. */
        int (*hotplug_register)(rsd_usb_transport *t, uint16_t vid, rsd_usb_hotplug_cb cb, void *user);
} rsd_usb_transport_ops;

struct rsd_usb_transport {
        const rsd_usb_transport_ops *ops;
        uv_loop_t *loop;
};

/* libusb inside the loop (usb_transport_libusb.c). */
int rsd_usb_transport_libusb_new(uv_loop_t *loop, rsd_usb_transport **ret);

/* "Bus 001, device 004" style for messages. */
const char *rsd_usb_status_to_string(rsd_usb_status s);
