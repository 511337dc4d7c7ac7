/* JSON-RPC 2.0 message helpers shared by rsdd and rsdctl. */
#pragma once
#include <cJSON.h>
#include <stddef.h>
#include <stdint.h>

#define RSD_PROTOCOL_VERSION 1

/* One attachment: raw bytes that follow the JSON line, in order of the array. */
typedef struct rsd_attachment {
        char name[64];
        char dtype[8];      /* numpy-style: "<u2", "|u1", "<f4" */
        char encoding[8];   /* "" for a raw array, "png" for a PNG file */
        int ndim;
        int64_t shape[4];
        const void *data;   /* borrowed */
        size_t nbytes;
} rsd_attachment;

/* Build messages. All return a new cJSON object or NULL on OOM; id is duplicated. */
cJSON *rsd_msg_request(const char *method, cJSON *params /* taken */, int64_t id);
cJSON *rsd_msg_result(const cJSON *id, cJSON *result /* taken */);
cJSON *rsd_msg_error(const cJSON *id, int code, const char *message, cJSON *data /* taken */);
cJSON *rsd_msg_notification(const char *method, cJSON *params /* taken */);

/* Adds "attachments":[...] describing atts to obj (the result object). */
int rsd_msg_add_attachments(cJSON *obj, const rsd_attachment *atts, size_t n);

/* Serialise obj minified with a trailing '\n'. Returns malloc'd buffer, sets *len. */
char *rsd_msg_print_line(const cJSON *obj, size_t *len);

/* Parse one line. Returns NULL and sets *err_code to -32700 on bad JSON. */
cJSON *rsd_msg_parse(const char *line, size_t len, int *err_code);

/* Read an attachments array from a result; returns count or negative errno.
 * Fills at most max entries (data pointers left NULL). */
int rsd_msg_get_attachments(const cJSON *result, rsd_attachment *atts, size_t max);

/* Checks the JSON-RPC 2.0 envelope of a parsed request. Returns 0 and sets the out
 * pointers (borrowed from req; *ret_id NULL for a notification, *ret_params NULL when
 * absent or null), or an error code with *ret_message saying why (static string) and
 * *ret_id set when the id itself was valid. */
int rsd_msg_validate_request(const cJSON *req, const cJSON **ret_id, const char **ret_method,
                             const cJSON **ret_params, const char **ret_message);

/* Size in bytes of one element of dtype, 0 if unknown. */
size_t rsd_dtype_size(const char *dtype);
