/* The camera-source interface: one for every source (the simulated D4xx, the USB driver).
 *
 * Everything runs on the daemon's loop thread: start() begins streaming and frames are
 * delivered through on_frame from the loop (a USB driver whose transfers complete on
 * another thread hands them over with uv_async first). Devices come and go: a source
 * reports RSD_CAMERA_DETACHED / RSD_CAMERA_ATTACHED through on_event, and a detach
 * while streaming ends the stream (no more frames until start() is called again). */
#pragma once
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <uv.h>

typedef struct rsd_camera rsd_camera;

typedef struct rsd_camera_mode {
        int width, height, fps;
} rsd_camera_mode;

/* Pinhole intrinsics of the depth stream (rectified left imager) for one resolution.
 * Colour is delivered registered to depth, so it shares these. */
typedef struct rsd_intrinsics {
        int width, height;
        double fx, fy, cx, cy;
} rsd_intrinsics;

typedef struct rsd_camera_info {
        char model[16];        /* "D415", "D435" */
        char serial[32];
        char firmware[32];
        char driver[16];       /* "sim", "usb" */
        char port[32];         /* USB port path, or "sim" */
        double baseline_m;     /* left-right imager baseline */
        double depth_scale;    /* metres per Z16 unit */
        int usb_bcd;           /* 0x0320 etc.; 0 for the simulator */
        bool calibration_default; /* intrinsics/baseline are per-model defaults, not read from the unit */
} rsd_camera_info;

enum {
        RSD_CAMERA_CTL_EMITTER = 1u << 0,
        RSD_CAMERA_CTL_LASER_POWER = 1u << 1,
        RSD_CAMERA_CTL_EXPOSURE = 1u << 2,
        RSD_CAMERA_CTL_GAIN = 1u << 3,
};

/* Camera controls in effect, recorded with each scene since the noise depends on them. */
typedef struct rsd_camera_controls {
        bool emitter_on;
        int laser_power_mw;
        int exposure_us;
        int gain;
} rsd_camera_controls;

enum {
        RSD_FRAME_FLAG_DISTURBED = 1u << 0, /* simulator only: a scripted disturbance touched it */
};

typedef struct rsd_frame {
        uint64_t sequence;        /* device frame counter since start() */
        double timestamp_ms;      /* device timestamp */
        int width, height;
        const uint16_t *depth;    /* width*height Z16 values, row-major; 0 = no data */
        const uint8_t *color;     /* width*height*3 RGB8 registered to depth, or NULL */
        /* width*height Y8 left IR registered to depth (it is the depth reference imager), or
         * NULL. The simulator fills it; the USB driver delivers NULL for now (the D435's IR
         * stream is separate work). */
        const uint8_t *ir;
        uint32_t flags;
} rsd_frame;

typedef enum rsd_camera_event {
        RSD_CAMERA_ATTACHED,
        RSD_CAMERA_DETACHED,      /* unplugged: a stream in progress has ended */
        RSD_CAMERA_STREAM_ERROR,  /* streaming failed (err says why); the stream has ended */
} rsd_camera_event;

typedef struct rsd_camera_callbacks {
        /* Frame buffers are valid only during the call. */
        void (*on_frame)(rsd_camera *cam, const rsd_frame *frame, void *user);
        void (*on_event)(rsd_camera *cam, rsd_camera_event event, int err, void *user);
        void *user;
} rsd_camera_callbacks;

typedef struct rsd_camera_ops {
        const char *name;
        void (*destroy)(rsd_camera *cam);
        int (*get_info)(rsd_camera *cam, rsd_camera_info *ret);
        /* Fills up to max modes, returns how many the device declares (may exceed max). */
        int (*list_modes)(rsd_camera *cam, rsd_camera_mode *modes, size_t max);
        int (*get_default_mode)(rsd_camera *cam, rsd_camera_mode *ret);
        int (*get_intrinsics)(rsd_camera *cam, const rsd_camera_mode *mode, rsd_intrinsics *ret);
        int (*get_controls)(rsd_camera *cam, rsd_camera_controls *ret);
        /* Sets the controls whose RSD_CAMERA_CTL_* bit is in mask (NULL: the source has
         * none to set). -ENODEV not attached, -ERANGE a value the device refuses, -EBUSY
         * while streaming (a scene records one setting). */
        int (*set_controls)(rsd_camera *cam, const rsd_camera_controls *want, unsigned mask);
        /* -ENODEV when not attached, -EBUSY when already streaming, -EINVAL for a mode
         * the device does not offer. */
        int (*start)(rsd_camera *cam, const rsd_camera_mode *mode);
        int (*stop)(rsd_camera *cam);   /* idempotent; no frame is delivered after it returns */
        bool (*is_attached)(rsd_camera *cam);
} rsd_camera_ops;

struct rsd_camera {
        const rsd_camera_ops *ops;
        uv_loop_t *loop;
        rsd_camera_callbacks cb;
};

static inline void rsd_camera_set_callbacks(rsd_camera *cam, const rsd_camera_callbacks *cb) {
        cam->cb = *cb;
}
/* NULL-safe. Stops streaming first. */
static inline void rsd_camera_destroy(rsd_camera *cam) {
        if (cam)
                cam->ops->destroy(cam);
}
bool rsd_camera_mode_equal(const rsd_camera_mode *a, const rsd_camera_mode *b);
/* Finds a declared mode matching the non-zero fields of want; -EINVAL if none. */
int rsd_camera_find_mode(rsd_camera *cam, const rsd_camera_mode *want, rsd_camera_mode *ret);
