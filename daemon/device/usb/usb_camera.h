/* The RealSense D4xx over USB: an rsd_camera (../camera.h) on the transport seam
 * (usb_transport.h), libusb by default. It enumerates the D4xx table (d4xx.h), opens and
 * claims the camera's video functions, parses its descriptors (uvc_desc.h) and offers
 * exactly the depth modes it declares, reads device info and depth calibration through the
 * HW monitor (hwmon.h; per-model defaults, flagged, when that fails), negotiates with
 * probe/commit (uvc_probe.h), streams depth (Z16) and, when the colour sensor declares the
 * same resolution and rate, colour (YUY2/UYVY to RGB8) with several bulk transfers in
 * flight, assembles frames (uvc_payload.h), recovers stalls from a watchdog, and follows
 * unplug and replug.
 *
 * Colour: the RGB sensor's own image at the depth resolution, NOT registered to depth
 * (camera.h asks for registered colour; registering needs table 32's RGB intrinsics and
 * extrinsics, whose layout rsd has not confirmed). A depth frame carries the latest colour
 * frame if it arrived within 1.5 frame periods and was not used before, else colour NULL;
 * when the colour sensor does not declare the depth mode, every frame has colour NULL. */
#pragma once
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "daemon/device/camera.h"
#include "daemon/device/usb/usb_transport.h"
#include "daemon/device/usb/uvc_payload.h"

typedef struct rsd_usb_camera_options {
        bool detach_kernel_driver;   /* let libusb detach uvcvideo while rsd holds the camera (default on) */
        unsigned n_transfers;        /* bulk transfers in flight per stream (default 4, 2..16) */
        bool color;                  /* stream colour when it pairs with the depth mode (default on) */
        unsigned rescan_ms;          /* while detached, look for the camera this often (default 1000) */
        size_t max_transfer;         /* cap on one transfer's buffer, 0 = none: smaller buffers
                                      * split payloads (tests, and hosts short of usbfs memory) */
} rsd_usb_camera_options;

void rsd_usb_camera_options_init(rsd_usb_camera_options *o);

/* Opens the first D4xx on t (taken over, and freed with the camera, also on failure; NULL
 * = libusb on loop). -ENODEV when there is none. On failure errbuf (if any) says in words
 * what went wrong and what to do (permissions: the udev rule; a busy interface). */
int rsd_usb_camera_new(uv_loop_t *loop, rsd_usb_transport *t, const rsd_usb_camera_options *o,
                       rsd_camera **ret, char *errbuf, size_t errlen);

typedef struct rsd_usb_camera_stats {
        rsd_uvc_stats depth, color;  /* of the current or last stream */
        uint64_t delivered;          /* frames handed to on_frame */
        uint64_t color_unpaired;     /* depth frames delivered without a colour frame */
        uint64_t stalls, recoveries, timeouts, overflows, xfer_errors;
        uint64_t attaches, detaches;
} rsd_usb_camera_stats;

int rsd_usb_camera_get_stats(rsd_camera *cam, rsd_usb_camera_stats *ret);
/* The last problem met while (re)opening the camera, "" if none. */
const char *rsd_usb_camera_last_error(rsd_camera *cam);
bool rsd_camera_is_usb(rsd_camera *cam);
