/* safetensors files (https://huggingface.co/docs/safetensors): 8-byte little-endian header
 * length N, N bytes of JSON {"name": {"dtype": "F32", "shape": [...], "data_offsets": [b, e]},
 * ..., "__metadata__": {"key": "string", ...}}, then the data, offsets relative to its start.
 * A reader over a buffer (no copy of the data) and a writer to memory. Functions return 0 or
 * a negative errno (-EBADMSG on a malformed file, with a sentence in err where given). */
#pragma once
#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef enum rsd_st_dtype { RSD_ST_F32, RSD_ST_I64, RSD_ST_F64, RSD_ST_U8, RSD_ST_OTHER } rsd_st_dtype;

typedef struct rsd_st_tensor {
        char *name;
        rsd_st_dtype dtype;
        int ndim;
        int64_t shape[8];
        const uint8_t *data;    /* into the reader's buffer; little-endian */
        size_t nbytes;
} rsd_st_tensor;

typedef struct rsd_st_reader {
        int n;
        rsd_st_tensor *t;
        char *metadata_json;    /* the "__metadata__" object as JSON text, or NULL */
} rsd_st_reader;

/* buf must outlive the reader. */
int rsd_st_parse(const uint8_t *buf, size_t len, rsd_st_reader *r, char *err, size_t errlen);
void rsd_st_reader_done(rsd_st_reader *r);
const rsd_st_tensor *rsd_st_find(const rsd_st_reader *r, const char *name);
/* A metadata value (string) by key, malloc'd, or NULL. */
char *rsd_st_metadata(const rsd_st_reader *r, const char *key);
/* Copies an F32 tensor of exactly n elements into out (any alignment). -ENOENT, -EINVAL. */
int rsd_st_read_f32(const rsd_st_reader *r, const char *name, float *out, size_t n);

typedef struct rsd_st_writer rsd_st_writer;
int rsd_st_writer_new(rsd_st_writer **ret);
/* data copied later at finish: must stay valid until then. */
int rsd_st_writer_add(rsd_st_writer *w, const char *name, rsd_st_dtype dtype, int ndim, const int64_t *shape,
                      const void *data);
int rsd_st_writer_metadata(rsd_st_writer *w, const char *key, const char *value);
/* Serialises (header padded to 8 bytes) into a malloc'd buffer and frees the writer. */
int rsd_st_writer_finish(rsd_st_writer *w, uint8_t **ret, size_t *ret_len);
void rsd_st_writer_free(rsd_st_writer *w);

/* Atomic file writes (tmp, fsync, rename, fsync the directory): rsd_nn_write_file_atomic, nn.h. */


#ifdef __cplusplus
}
#endif
