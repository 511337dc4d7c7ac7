/* NumPy .npy files (format versions 1.0, 2.0, 3.0): a reader of 2-D and 3-D C-order arrays of
 * the common numeric dtypes, and a writer of 2-D '<f4' and '<u2' arrays (rsd exports
 * proxy_gt.npy as float32 metres).
 *
 * Layout: "\x93NUMPY", major, minor, header length (uint16 LE for 1.x, uint32 LE for 2.x/3.x),
 * a Python dict literal {'descr': '<f4', 'fortran_order': False, 'shape': (480, 640), }
 * padded with spaces and '\n' (3.0 allows UTF-8 in it), then the raw data.
 *
 * Functions return 0 or a negative errno, with a message naming the file in err:
 *   -EBADMSG  bad magic, malformed header, data length mismatch ("trailing bytes")
 *   -ENODATA  truncated file
 *   -EMEDIUMTYPE  unsupported dtype, fortran_order True, unsupported ndim
 *   -EPROTONOSUPPORT  unknown format version
 *   -EFBIG    absurd shape (a dimension > RSD_NPY_MAX_DIM or more than RSD_NPY_MAX_BYTES of data)
 *   -ENOMEM, or the errno of open/read/write. */
#pragma once
#include <stddef.h>
#include <stdint.h>

#define RSD_NPY_ERR_MAX 512
#define RSD_NPY_MAX_DIM (1u << 20)
#define RSD_NPY_MAX_BYTES (1ull << 30)
#define RSD_NPY_MAX_HEADER 65536u

typedef enum rsd_npy_dtype {
        RSD_NPY_U1,                   /* uint8   '|u1' '<u1' */
        RSD_NPY_U2,                   /* uint16  '<u2' '>u2' */
        RSD_NPY_I2,                   /* int16 */
        RSD_NPY_I4,                   /* int32 */
        RSD_NPY_F4,                   /* float32 */
        RSD_NPY_F8,                   /* float64 */
} rsd_npy_dtype;

typedef struct rsd_npy_array {
        rsd_npy_dtype dtype;
        unsigned ndim;                /* 2 or 3 */
        size_t shape[3];              /* rows, cols[, channels]; shape[ndim..] = 1 */
        size_t n_elems;
        size_t elem_size;
        void *data;                   /* native byte order, C order; free with rsd_npy_array_free */
        unsigned version_major, version_minor;
} rsd_npy_array;

const char *rsd_npy_dtype_name(rsd_npy_dtype t);   /* "uint16", ... */
size_t rsd_npy_dtype_size(rsd_npy_dtype t);

int rsd_npy_read(const char *path, rsd_npy_array *out, char *err, size_t errlen);
/* Parse a whole file held in memory; name is used in messages. */
int rsd_npy_parse(const void *buf, size_t len, const char *name, rsd_npy_array *out, char *err,
                  size_t errlen);
void rsd_npy_array_free(rsd_npy_array *a);

/* Element i (C order) as a double, whatever the dtype. */
double rsd_npy_get(const rsd_npy_array *a, size_t i);

/* Encode a rows x cols array, version 1.0, header padded so data starts at a multiple of 64.
 * *ret is malloc'ed. dtype: RSD_NPY_F4 (data is float[]) or RSD_NPY_U2 (uint16_t[]). */
int rsd_npy_encode(rsd_npy_dtype dtype, const void *data, size_t rows, size_t cols, void **ret,
                   size_t *ret_len, char *err, size_t errlen);
/* Write atomically (temporary file, fsync, rename). */
int rsd_npy_write_f32(const char *path, const float *data, size_t rows, size_t cols, char *err,
                      size_t errlen);
int rsd_npy_write_u16(const char *path, const uint16_t *data, size_t rows, size_t cols, char *err,
                      size_t errlen);
