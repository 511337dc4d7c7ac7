/* YUY2 / UYVY (4:2:2) to RGB8 on the host, as librealsense does (the D4xx never sends RGB).
 * BT.601 limited range ("studio swing": Y 16..235, Cb/Cr 16..240), which is what the D4xx
 * RGB sensor's YUY2 uses, in 8.8 fixed point:
 *   R = 1.164 (Y-16) + 1.596 (V-128)
 *   G = 1.164 (Y-16) - 0.391 (U-128) - 0.813 (V-128)
 *   B = 1.164 (Y-16) + 2.018 (U-128)
 * clamped to 0..255. width must be even; strides in bytes. */
#pragma once
#include <stddef.h>
#include <stdint.h>

void rsd_yuy2_to_rgb8(const uint8_t *src, size_t src_stride, uint8_t *dst, size_t dst_stride, int width, int height);
void rsd_uyvy_to_rgb8(const uint8_t *src, size_t src_stride, uint8_t *dst, size_t dst_stride, int width, int height);
