/* 4:2:2 to RGB8. See yuy2.h. Table-driven: the products of each 8-bit input and the clamp
 * to 0..255 are looked up (about 2x faster than computing them at -O2), built once. */
#include "daemon/device/usb/yuy2.h"

#include <pthread.h>

#define CLIP_OFF 384

static int32_t t_y[256], t_rv[256], t_gu[256], t_gv[256], t_bu[256];
static uint8_t t_clip[1024];
static pthread_once_t once = PTHREAD_ONCE_INIT;

static void init_tables(void) {
        for (int i = 0; i < 256; i++) {
                t_y[i] = 298 * (i - 16) + 128;
                t_rv[i] = 409 * (i - 128);
                t_gu[i] = -100 * (i - 128);
                t_gv[i] = -208 * (i - 128);
                t_bu[i] = 516 * (i - 128);
        }
        for (int i = 0; i < 1024; i++) {
                int v = i - CLIP_OFF;
                t_clip[i] = (uint8_t) (v < 0 ? 0 : v > 255 ? 255 : v);
        }
}

/* (c >> 8) lies in -276..535 for every input, inside the clip table */
#define CLIP(c) t_clip[((c) >> 8) + CLIP_OFF]

/* y0, u, y1, v byte positions within each 4-byte pair of pixels */
static void convert(const uint8_t *src, size_t src_stride, uint8_t *dst, size_t dst_stride, int width,
                    int height, int iy0, int iu, int iy1, int iv) {
        pthread_once(&once, init_tables);
        for (int row = 0; row < height; row++) {
                const uint8_t *s = src + (size_t) row * src_stride;
                uint8_t *d = dst + (size_t) row * dst_stride;
                for (int x = 0; x + 1 < width; x += 2, s += 4, d += 6) {
                        int32_t rv = t_rv[s[iv]], g = t_gu[s[iu]] + t_gv[s[iv]], bu = t_bu[s[iu]];
                        int32_t y0 = t_y[s[iy0]], y1 = t_y[s[iy1]];
                        d[0] = CLIP(y0 + rv);
                        d[1] = CLIP(y0 + g);
                        d[2] = CLIP(y0 + bu);
                        d[3] = CLIP(y1 + rv);
                        d[4] = CLIP(y1 + g);
                        d[5] = CLIP(y1 + bu);
                }
        }
}

void rsd_yuy2_to_rgb8(const uint8_t *src, size_t src_stride, uint8_t *dst, size_t dst_stride, int width, int height) {
        convert(src, src_stride, dst, dst_stride, width, height, 0, 1, 2, 3);
}

void rsd_uyvy_to_rgb8(const uint8_t *src, size_t src_stride, uint8_t *dst, size_t dst_stride, int width, int height) {
        convert(src, src_stride, dst, dst_stride, width, height, 1, 0, 3, 2);
}
