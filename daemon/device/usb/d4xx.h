/* The one table of Intel RealSense D4xx cameras rsd drives: USB ids, model names, and the
 * per-model defaults used when the unit's own calibration cannot be read. */
#pragma once
#include <stdbool.h>
#include <stdint.h>

#include "daemon/device/camera.h"

#define RSD_D4XX_VID 0x8086

typedef struct rsd_d4xx_model {
        uint16_t pid;
        const char *name;              /* "D415", ... */
        double baseline_m;             /* nominal; a unit's calibration replaces it */
        double hfov_deg;               /* nominal depth HFOV at 16:9, for default intrinsics */
        rsd_camera_mode depth_usb3, depth_usb2;   /* default depth modes */
        rsd_camera_mode color_usb3;
} rsd_d4xx_model;

/* NULL unless vid:pid is a D4xx of the table. */
const rsd_d4xx_model *rsd_d4xx_lookup(uint16_t vid, uint16_t pid);
/* bcdUSB 0x0300 and up is SuperSpeed; 0x0200/0x0201/0x0210 are USB2 (the D4xx has no USB2 PID). */
bool rsd_d4xx_bcd_is_usb3(uint16_t bcd_usb);
/* The table's PIDs, for hotplug registration and the udev rule. */
int rsd_d4xx_pids(const uint16_t **ret);

/* Depth intrinsics of a resolution from the model's nominal field of view, laid out like a
 * calibration table's 1920x1080 entry and scaled the same way (rsd_hwmon_rect_for). These
 * are defaults: callers flag them as calibration_default. */
int rsd_d4xx_default_intrinsics(const rsd_d4xx_model *m, int width, int height, rsd_intrinsics *ret);

/* Intrinsics for width x height from a 1920x1080 (fx, fy, ppx, ppy) entry: scaled by the
 * larger of the two ratios and cropped about the centre (what the firmware's scaler does). */
void rsd_d4xx_scale_from_1080(const double rect1080[4], int width, int height, rsd_intrinsics *ret);
