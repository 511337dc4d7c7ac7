/* A fake USB transport for the camera's stream-level tests: the emulated D435
 * (tests/usbemu/d435_model.h) behind rsd_usb_transport_ops, on a real uv loop, with
 * fault injection at the transfer level (timeouts, STALL, errors, overflow, short
 * transfers, silence) and unplug/replug. */
#pragma once
#include <stdbool.h>
#include <stdint.h>
#include <uv.h>

#include "d435_model.h"
#include "daemon/device/usb/usb_transport.h"

typedef struct rsd_fake_usb rsd_fake_usb;

typedef enum rsd_fake_fault {
        RSD_FAKE_TIMEOUT,       /* a transfer completes TIMED_OUT, no data */
        RSD_FAKE_ERROR,         /* ... ERROR */
        RSD_FAKE_OVERFLOW,      /* ... OVERFLOW (a payload's data lost) */
        RSD_FAKE_SHORT,         /* a payload cut to half its length */
        RSD_FAKE_SILENCE,       /* the endpoint sends nothing for n ms */
} rsd_fake_fault;

typedef struct rsd_fake_usb_stats {
        unsigned opens, closes, open_handles, claims;
        unsigned submits, cancels, clear_halts, completions;
        unsigned pending;       /* transfers submitted and not yet called back */
} rsd_fake_usb_stats;

/* The transport is owned by whoever it is given to (freed with ops->free); f stays valid
 * until then. present: a camera is plugged in at first. */
int rsd_fake_usb_new(uv_loop_t *loop, const rsd_d435_model_opts *o, bool present, rsd_fake_usb **ret_f,
                     rsd_usb_transport **ret_t);
rsd_d435_model *rsd_fake_usb_model(rsd_fake_usb *f);
void rsd_fake_usb_inject(rsd_fake_usb *f, uint8_t ep, rsd_fake_fault kind, unsigned n);
/* In-flight transfers end with NO_DEVICE, the device leaves the list; with hotplug, LEFT. */
void rsd_fake_usb_unplug(rsd_fake_usb *f);
/* A new device object (a new attachment), the model back at power-on; ARRIVED times n. */
void rsd_fake_usb_replug(rsd_fake_usb *f, int n_arrivals);
void rsd_fake_usb_set_errors(rsd_fake_usb *f, int open_err, int claim_err);
void rsd_fake_usb_set_hotplug(rsd_fake_usb *f, bool on);   /* before the camera registers */
/* Every request to the depth XU (unit 3) STALLs: no HW monitor, no XU controls. */
void rsd_fake_usb_fail_xu(rsd_fake_usb *f, bool on);
void rsd_fake_usb_get_stats(rsd_fake_usb *f, rsd_fake_usb_stats *ret);
