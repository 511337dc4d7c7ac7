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
/* Encode an 8-bit single-channel image (masks) as PNG. */
int rsd_png_encode_gray8(const uint8_t *data, int width, int height, int level,
                         uint8_t **ret, size_t *ret_len);
/* Encode packed RGB8 (R first) as PNG. */
int rsd_png_encode_rgb8(const uint8_t *rgb, int width, int height, int level,
                        uint8_t **ret, size_t *ret_len);

/* Decode a PNG into a malloc'd buffer. channels 1 with bits 16 gives uint16 grey,
 * channels 3 with bits 8 gives packed RGB (R first). Other layouts are converted to the
 * nearest of those two. -EBADMSG when the data is not a decodable PNG. */
int rsd_png_decode(const uint8_t *buf, size_t len, int *ret_width, int *ret_height,
                   int *ret_channels, int *ret_bits, void **ret);

/* Decode an 8-bit single-channel PNG (the left IR) into a malloc'd width·height buffer.
 * -EBADMSG when the data is not a PNG of exactly that layout (no conversion). */
int rsd_png_decode_gray8(const uint8_t *buf, size_t len, int *ret_width, int *ret_height, uint8_t **ret);

/* The same for any format OpenCV reads (PNG, JPEG, ...). */
int rsd_image_decode(const uint8_t *buf, size_t len, int *ret_width, int *ret_height,
                     int *ret_channels, int *ret_bits, void **ret);

/* ---- Pictures for people (scene render) ---- */

/* Maps v (width·height floats) to colours with the turbo colour map: vmin blue, vmax red;
 * pixels where valid is 0 (valid may be NULL) or v is not finite are black. ret is RGB8. */
int rsd_image_colormap(const float *v, const uint8_t *valid, int width, int height, double vmin,
                       double vmax, uint8_t *ret);
/* Writes text on RGB8 at (x, y) (baseline left), white on a dark outline; scale 1 ≈ 22 px. */
int rsd_image_text(uint8_t *rgb, int width, int height, int x, int y, double scale, const char *text);
/* Resizes `channels` interleaved float32 or uint8 planes: bilinear (cv::INTER_LINEAR, no
 * anti-aliasing, as the thesis's resizing) or nearest. -EINVAL on bad sizes. */
int rsd_image_resize_f32(const float *src, int sw, int sh, float *ret, int dw, int dh, int nearest);
int rsd_image_resize_u8(const uint8_t *src, int sw, int sh, int channels, uint8_t *ret, int dw, int dh, int nearest);
/* Resizes RGB8 (area interpolation when shrinking, nearest otherwise). */
int rsd_image_resize_rgb(const uint8_t *src, int sw, int sh, uint8_t *ret, int dw, int dh);

/* ---- Consolidation helpers (daemon/consolidate). Buffers are row-major, unpadded. ---- */

/* Binary closing (dilate, then erode) of mask (non-zero = set) with a disk of the given
 * diameter: the pixels (i, j) of a diameter×diameter square with (i−c)² + (j−c)² <= r²,
 * c = r = (diameter − 1)/2 (scikit-image's disk(7) for 15). Outside the image counts as
 * not in the mask (as if zero-padded): the closing is a superset of the mask, and a thin
 * unset strip along the image border stays unset. ret is 0/1 and may be mask. */
int rsd_image_close_disk(const uint8_t *mask, uint8_t *ret, int width, int height, int diameter);

/* Median filter of a float image, ksize 3 or 5 (OpenCV's limit for float), replicated
 * border. ret may be src. */
int rsd_image_median_blur_f32(const float *src, float *ret, int width, int height, int ksize);

/* Packed RGB8 to grey, 0.299 R + 0.587 G + 0.114 B rounded (OpenCV, as MATLAB rgb2gray). */
int rsd_image_rgb_to_gray(const uint8_t *rgb, uint8_t *ret, int width, int height);

#ifdef __cplusplus
}
#endif
