/* Image operations that need OpenCV, behind a C interface on plain buffers.
 * The only C++ in rsd is image.cpp: OpenCV 4 has no C API usable from C. Every function
 * catches OpenCV's exceptions and returns a negative errno instead. */
#pragma once
#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* Encode a 16-bit single-channel image as PNG. *ret is malloc'd. level: zlib 0..9. */
int rsd_png_encode_gray16(const uint16_t *data, int width, int height, int level,
                          uint8_t **ret, size_t *ret_len);
/* Encode packed RGB8 (R first) as PNG. */
int rsd_png_encode_rgb8(const uint8_t *rgb, int width, int height, int level,
                        uint8_t **ret, size_t *ret_len);

/* Decode a PNG into a malloc'd buffer. channels 1 with bits 16 gives uint16 grey,
 * channels 3 with bits 8 gives packed RGB (R first). Other layouts are converted to the
 * nearest of those two. -EBADMSG when the data is not a decodable PNG. */
int rsd_png_decode(const uint8_t *buf, size_t len, int *ret_width, int *ret_height,
                   int *ret_channels, int *ret_bits, void **ret);

#ifdef __cplusplus
}
#endif
