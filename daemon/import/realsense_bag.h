/* RealSense recordings (.bag written by RealSense Viewer / librealsense's recorder) on top of
 * the ROS bag reader: device info, the depth stream (Z16 frames, intrinsics, depth units), the
 * color stream (frames converted to packed RGB8, intrinsics) and the color-from-depth
 * extrinsics.
 *
 * Topic layout (librealsense file versions 2-4):
 *   /file_version                                   std_msgs/UInt32
 *   /device_D/info                                  diagnostic_msgs/KeyValue (Name, Serial Number, ...)
 *   /device_D/sensor_S/info                         diagnostic_msgs/KeyValue (Name)
 *   /device_D/sensor_S/option/<Option>/value        std_msgs/Float32 ("Depth Units" or "Depth_Units")
 *   /device_D/sensor_S/property                     diagnostic_msgs/KeyValue (file version 2)
 *   /device_D/sensor_S/<Stream>_I/info              realsense_msgs/StreamInfo (fps, encoding)
 *   /device_D/sensor_S/<Stream>_I/info/camera_info  sensor_msgs/CameraInfo
 *   /device_D/sensor_S/<Stream>_I/image/data        sensor_msgs/Image
 *   /device_D/sensor_S/<Stream>_I/image/metadata    diagnostic_msgs/KeyValue (system_time, ...)
 *   /device_D/sensor_S/<Stream>_I/tf/<ref>          geometry_msgs/Transform (extrinsics from the
 *                                                   reference stream <ref> to this stream)
 *
 * librealsense records each sensor's raw stream: color comes from the RGB sensor and is NOT
 * registered (aligned) to depth; color_from_depth gives the rigid transform between them. */
#pragma once
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "daemon/import/rosbag.h"

#define RSD_RS_MAX_DIM 8192u                     /* width and height */
#define RSD_RS_MAX_FRAMES 100000u                /* per stream */
#define RSD_RS_DEFAULT_MAX_BYTES (4ull << 30)    /* frame memory of one read */

typedef struct rsd_rs_intrinsics {
        bool valid;                   /* a calibrated camera_info was recorded (K[0] != 0) */
        uint32_t width, height;       /* as the camera_info says */
        double fx, fy, cx, cy;        /* pixels */
        char model[32];               /* distortion model, "Brown Conrady" */
        double coeffs[5];             /* D, first 5 */
        unsigned n_coeffs;
} rsd_rs_intrinsics;

typedef struct rsd_rs_frame {
        void *data;                   /* depth: uint16_t[width * height] in depth units;
                                       * color: uint8_t[width * height * 3], RGB */
        uint64_t bag_time_ns;         /* record time (librealsense: since the recording start) */
        double timestamp_ms;          /* device frame timestamp (the image header stamp) */
        double system_time_ms;        /* host clock, ms since the epoch (metadata); NAN if absent */
        uint64_t frame_number;        /* image header seq */
} rsd_rs_frame;

typedef struct rsd_rs_stream {
        bool present;
        char topic[128];              /* its .../image/data topic */
        unsigned device_index, sensor_index, stream_index;
        char sensor_name[64];         /* "Stereo Module", "RGB Camera" */
        char encoding[32];            /* as recorded: "mono16", "rgb8", ... */
        unsigned fps;                 /* nominal, 0 when not recorded */
        uint32_t width, height;
        rsd_rs_intrinsics intrinsics;
        char timestamp_domain[32];    /* "Hardware Clock", ... ("" when absent) */
        size_t n_frames;
        rsd_rs_frame *frames;         /* in file order */
        size_t n_skipped;             /* frames not kept because of opts->max_frames */
} rsd_rs_stream;

typedef struct rsd_rs_extrinsics {
        bool valid;
        double rotation[9];           /* row-major R: p_to = R * p_from + t */
        double translation[3];        /* metres */
} rsd_rs_extrinsics;

typedef struct rsd_rs_option {
        char name[48];
        float value;
} rsd_rs_option;

typedef struct rsd_rs_kv {
        char key[48];
        char value[128];
} rsd_rs_kv;

typedef struct rsd_rs_recording {
        char source[256];             /* file name it was read from */
        uint32_t file_version;        /* librealsense's /file_version, 0 when absent */
        /* Device info (/device_D/info); "" when not recorded. */
        char name[64];                /* "Intel RealSense D435" */
        char serial[32];
        char firmware[32];
        char product_id[16];
        rsd_rs_kv info[32];           /* every key/value pair as recorded */
        size_t n_info;

        rsd_rs_stream depth;
        double depth_scale;           /* metres per depth unit */
        bool depth_scale_assumed;     /* no Depth Units option recorded: 0.001 assumed */
        double stereo_baseline_m;     /* the depth sensor's "Stereo Baseline" option (recorded in
                                       * mm); 0 when not recorded */
        rsd_rs_option depth_options[64]; /* options of the depth sensor (Laser Power, ...) */
        size_t n_depth_options;

        rsd_rs_stream color;          /* present false when the bag has none (or skip_color) */
        /* True only when the recorded color is already registered to depth: same size, same
         * intrinsics and an identity color_from_depth. Never for librealsense's raw recordings. */
        bool color_aligned_to_depth;
        rsd_rs_extrinsics color_from_depth;   /* p_color = R * p_depth + t, when recorded */
} rsd_rs_recording;

typedef struct rsd_rs_read_opts {
        size_t max_frames;            /* per stream; 0: all (at most RSD_RS_MAX_FRAMES, more is an
                                       * error); with a limit, later frames are skipped and counted */
        uint64_t max_bytes;           /* of frame data; 0: RSD_RS_DEFAULT_MAX_BYTES; more is an error */
        bool skip_color;              /* do not read color frames */
} rsd_rs_read_opts;

/* Read a RealSense recording. opts may be NULL. On success *ret is to be freed with
 * rsd_rs_recording_free(). Errors (negative errno, message naming the file in err):
 *   those of rsd_bag_open()/rsd_bag_next();
 *   -ENOENT  no depth stream, or a depth stream without frames;
 *   -EMEDIUMTYPE  8-bit "depth", or an unsupported depth or color encoding;
 *   -EBADMSG  a malformed message, data length != height * step, frames of changing size,
 *             camera_info disagreeing with the frames, implausible depth units;
 *   -EFBIG   width or height > RSD_RS_MAX_DIM, too many frames, frame memory over max_bytes. */
int rsd_realsense_bag_read(const char *path, const rsd_rs_read_opts *opts, rsd_rs_recording **ret,
                           char *err, size_t errlen);
int rsd_realsense_bag_read_buffer(const void *data, size_t len, const char *name,
                                  const rsd_rs_read_opts *opts, rsd_rs_recording **ret,
                                  char *err, size_t errlen);
/* The same from an open bag (read from its start). */
int rsd_realsense_read(rsd_bag *bag, const rsd_rs_read_opts *opts, rsd_rs_recording **ret,
                       char *err, size_t errlen);
void rsd_rs_recording_free(rsd_rs_recording *rec);

/* Depth of a frame pixel in metres (0 for no data). */
static inline double rsd_rs_depth_m(const rsd_rs_recording *rec, size_t frame, uint32_t x, uint32_t y) {
        const uint16_t *d = rec->depth.frames[frame].data;
        return d[(size_t)y * rec->depth.width + x] * rec->depth_scale;
}
