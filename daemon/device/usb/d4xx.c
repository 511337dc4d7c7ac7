/* The D4xx table. See d4xx.h and ../shared/design/realsense-usb.md §1, §3. */
#include "daemon/device/usb/d4xx.h"

#include <errno.h>
#include <math.h>
#include <stddef.h>

#include "common/util.h"

static const rsd_d4xx_model models[] = {
        { 0x0AD3, "D415", 0.055, 65.0, { 1280, 720, 30 }, { 640, 480, 15 }, { 1280, 720, 30 } },
        { 0x0B07, "D435", 0.050, 87.0, { 848, 480, 30 }, { 640, 480, 15 }, { 640, 480, 30 } },
        { 0x0B3A, "D435i", 0.050, 87.0, { 848, 480, 30 }, { 640, 480, 15 }, { 640, 480, 30 } },
        { 0x0B5C, "D455", 0.095, 87.0, { 848, 480, 30 }, { 640, 480, 15 }, { 640, 480, 30 } },
};

static const uint16_t pids[] = { 0x0AD3, 0x0B07, 0x0B3A, 0x0B5C };

const rsd_d4xx_model *rsd_d4xx_lookup(uint16_t vid, uint16_t pid) {
        if (vid != RSD_D4XX_VID)
                return NULL;
        for (size_t i = 0; i < RSD_ARRAY_SIZE(models); i++)
                if (models[i].pid == pid)
                        return &models[i];
        return NULL;
}

bool rsd_d4xx_bcd_is_usb3(uint16_t bcd_usb) {
        return bcd_usb >= 0x0300;
}

int rsd_d4xx_pids(const uint16_t **ret) {
        *ret = pids;
        return (int) RSD_ARRAY_SIZE(pids);
}

void rsd_d4xx_scale_from_1080(const double rect[4], int width, int height, rsd_intrinsics *ret) {
        double s = fmax(width / 1920.0, height / 1080.0);

        *ret = (rsd_intrinsics) {
                .width = width, .height = height,
                .fx = rect[0] * s, .fy = rect[1] * s,
                .cx = rect[2] * s - (1920.0 * s - width) / 2,
                .cy = rect[3] * s - (1080.0 * s - height) / 2,
        };
}

int rsd_d4xx_default_intrinsics(const rsd_d4xx_model *m, int width, int height, rsd_intrinsics *ret) {
        double f, rect[4];

        if (!m || width <= 0 || height <= 0)
                return -EINVAL;
        f = 960.0 / tan(0.5 * m->hfov_deg * M_PI / 180.0);
        rect[0] = rect[1] = f;
        rect[2] = 959.5;
        rect[3] = 539.5;
        rsd_d4xx_scale_from_1080(rect, width, height, ret);
        return 0;
}
