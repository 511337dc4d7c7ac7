#include "proto/message.h"
#include "proto/errors.h"

#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

const char *rsd_rpc_error_name(int code) {
        switch (code) {
        case RSD_RPC_PARSE_ERROR: return "parse_error";
        case RSD_RPC_INVALID_REQUEST: return "invalid_request";
        case RSD_RPC_METHOD_NOT_FOUND: return "method_not_found";
        case RSD_RPC_INVALID_PARAMS: return "invalid_params";
        case RSD_RPC_INTERNAL_ERROR: return "internal_error";
        case RSD_RPC_NOT_FOUND: return "not_found";
        case RSD_RPC_BUSY: return "busy";
        case RSD_RPC_NO_CAMERA: return "no_camera";
        case RSD_RPC_STORAGE: return "storage";
        case RSD_RPC_INVALID_STATE: return "invalid_state";
        case RSD_RPC_TOO_LARGE: return "too_large";
        case RSD_RPC_UNSUPPORTED_MODE: return "unsupported_mode";
        case RSD_RPC_CANCELLED: return "cancelled";
        case RSD_RPC_SHUTTING_DOWN: return "shutting_down";
        case RSD_RPC_TOO_MANY_CLIENTS: return "too_many_clients";
        default: return "error";
        }
}

static cJSON *envelope(void) {
        cJSON *o = cJSON_CreateObject();
        if (o && !cJSON_AddStringToObject(o, "jsonrpc", "2.0")) {
                cJSON_Delete(o);
                return NULL;
        }
        return o;
}

static int add_id(cJSON *o, const cJSON *id) {
        cJSON *copy = id ? cJSON_Duplicate(id, 1) : cJSON_CreateNull();
        if (!copy)
                return -ENOMEM;
        cJSON_AddItemToObject(o, "id", copy);
        return 0;
}

cJSON *rsd_msg_request(const char *method, cJSON *params, int64_t id) {
        cJSON *o = envelope();
        if (!o)
                goto fail;
        if (!cJSON_AddNumberToObject(o, "id", (double)id) ||
            !cJSON_AddStringToObject(o, "method", method))
                goto fail;
        if (params)
                cJSON_AddItemToObject(o, "params", params);
        return o;
fail:
        cJSON_Delete(params);
        cJSON_Delete(o);
        return NULL;
}

cJSON *rsd_msg_result(const cJSON *id, cJSON *result) {
        cJSON *o = envelope();
        if (!o || add_id(o, id) < 0) {
                cJSON_Delete(result);
                cJSON_Delete(o);
                return NULL;
        }
        cJSON_AddItemToObject(o, "result", result ? result : cJSON_CreateObject());
        return o;
}

cJSON *rsd_msg_error(const cJSON *id, int code, const char *message, cJSON *data) {
        cJSON *o = envelope();
        cJSON *e = cJSON_CreateObject();
        if (!o || !e || add_id(o, id) < 0)
                goto fail;
        cJSON_AddNumberToObject(e, "code", code);
        cJSON_AddStringToObject(e, "message", message ? message : rsd_rpc_error_name(code));
        if (!data)
                data = cJSON_CreateObject();
        if (data && cJSON_IsObject(data) && !cJSON_GetObjectItemCaseSensitive(data, "name"))
                cJSON_AddStringToObject(data, "name", rsd_rpc_error_name(code));
        if (data)
                cJSON_AddItemToObject(e, "data", data);
        cJSON_AddItemToObject(o, "error", e);
        return o;
fail:
        cJSON_Delete(data);
        cJSON_Delete(e);
        cJSON_Delete(o);
        return NULL;
}

cJSON *rsd_msg_notification(const char *method, cJSON *params) {
        cJSON *o = envelope();
        if (!o || !cJSON_AddStringToObject(o, "method", method)) {
                cJSON_Delete(params);
                cJSON_Delete(o);
                return NULL;
        }
        cJSON_AddItemToObject(o, "params", params ? params : cJSON_CreateObject());
        return o;
}

int rsd_msg_add_attachments(cJSON *obj, const rsd_attachment *atts, size_t n) {
        cJSON *arr = cJSON_AddArrayToObject(obj, "attachments");
        if (!arr)
                return -ENOMEM;
        for (size_t i = 0; i < n; i++) {
                cJSON *a = cJSON_CreateObject();
                if (!a)
                        return -ENOMEM;
                cJSON_AddItemToArray(arr, a);
                cJSON_AddStringToObject(a, "name", atts[i].name);
                cJSON_AddStringToObject(a, "dtype", atts[i].dtype);
                cJSON *shape = cJSON_AddArrayToObject(a, "shape");
                for (int d = 0; d < atts[i].ndim; d++)
                        cJSON_AddItemToArray(shape, cJSON_CreateNumber((double)atts[i].shape[d]));
                cJSON_AddNumberToObject(a, "nbytes", (double)atts[i].nbytes);
                if (atts[i].encoding[0])
                        cJSON_AddStringToObject(a, "encoding", atts[i].encoding);
        }
        return 0;
}

char *rsd_msg_print_line(const cJSON *obj, size_t *len) {
        char *s = cJSON_PrintUnformatted(obj);
        if (!s)
                return NULL;
        size_t n = strlen(s);
        char *out = realloc(s, n + 2);
        if (!out) {
                free(s);
                return NULL;
        }
        out[n] = '\n';
        out[n + 1] = 0;
        *len = n + 1;
        return out;
}

cJSON *rsd_msg_parse(const char *line, size_t len, int *err_code) {
        const char *end = NULL;
        cJSON *o = cJSON_ParseWithLengthOpts(line, len, &end, 0);
        if (!o) {
                *err_code = RSD_RPC_PARSE_ERROR;
                return NULL;
        }
        /* Trailing garbage after the object is a parse error too. */
        while (end && end < line + len && (*end == ' ' || *end == '\t' || *end == '\r'))
                end++;
        if (end && end < line + len && *end) {
                cJSON_Delete(o);
                *err_code = RSD_RPC_PARSE_ERROR;
                return NULL;
        }
        *err_code = 0;
        return o;
}

size_t rsd_dtype_size(const char *dtype) {
        if (!dtype || strlen(dtype) != 3)
                return 0;
        int n = dtype[2] - '0';
        if (n != 1 && n != 2 && n != 4 && n != 8)
                return 0;
        if (dtype[1] != 'u' && dtype[1] != 'i' && dtype[1] != 'f')
                return 0;
        if (dtype[1] == 'f' && n < 4)
                return 0;
        return (size_t)n;
}

int rsd_msg_get_attachments(const cJSON *result, rsd_attachment *atts, size_t max) {
        const cJSON *arr = cJSON_GetObjectItemCaseSensitive(result, "attachments");
        if (!arr)
                return 0;
        if (!cJSON_IsArray(arr))
                return -EBADMSG;
        int n = 0;
        const cJSON *a;
        cJSON_ArrayForEach(a, arr) {
                const cJSON *nb = cJSON_GetObjectItemCaseSensitive(a, "nbytes");
                if (!cJSON_IsNumber(nb) || nb->valuedouble < 0 || nb->valuedouble > 1e12)
                        return -EBADMSG;
                if ((size_t)n < max) {
                        rsd_attachment *t = &atts[n];
                        memset(t, 0, sizeof(*t));
                        t->nbytes = (size_t)nb->valuedouble;
                        const cJSON *name = cJSON_GetObjectItemCaseSensitive(a, "name");
                        const cJSON *dt = cJSON_GetObjectItemCaseSensitive(a, "dtype");
                        if (cJSON_IsString(name))
                                snprintf(t->name, sizeof(t->name), "%s", name->valuestring);
                        if (cJSON_IsString(dt))
                                snprintf(t->dtype, sizeof(t->dtype), "%s", dt->valuestring);
                        const cJSON *enc = cJSON_GetObjectItemCaseSensitive(a, "encoding");
                        if (cJSON_IsString(enc))
                                snprintf(t->encoding, sizeof(t->encoding), "%s", enc->valuestring);
                        const cJSON *shape = cJSON_GetObjectItemCaseSensitive(a, "shape"), *d;
                        cJSON_ArrayForEach(d, shape) {
                                if (t->ndim < 4 && cJSON_IsNumber(d))
                                        t->shape[t->ndim++] = (int64_t)d->valuedouble;
                        }
                }
                n++;
        }
        return n;
}

int rsd_msg_validate_request(const cJSON *req, const cJSON **ret_id, const char **ret_method,
                             const cJSON **ret_params, const char **ret_message) {
        *ret_id = NULL;
        *ret_method = NULL;
        *ret_params = NULL;
        *ret_message = NULL;
        if (cJSON_IsArray(req)) {
                *ret_message = "batch requests are not supported";
                return RSD_RPC_INVALID_REQUEST;
        }
        if (!cJSON_IsObject(req)) {
                *ret_message = "a request must be a JSON object";
                return RSD_RPC_INVALID_REQUEST;
        }
        const cJSON *id = cJSON_GetObjectItemCaseSensitive(req, "id");
        if (id && !cJSON_IsString(id) && !cJSON_IsNumber(id) && !cJSON_IsNull(id)) {
                *ret_message = "\"id\" must be a string, a number or null";
                return RSD_RPC_INVALID_REQUEST;
        }
        *ret_id = id;
        const cJSON *v = cJSON_GetObjectItemCaseSensitive(req, "jsonrpc");
        if (!cJSON_IsString(v) || strcmp(v->valuestring, "2.0") != 0) {
                *ret_message = "\"jsonrpc\" must be \"2.0\"";
                return RSD_RPC_INVALID_REQUEST;
        }
        const cJSON *method = cJSON_GetObjectItemCaseSensitive(req, "method");
        if (!cJSON_IsString(method) || !method->valuestring[0]) {
                *ret_message = "\"method\" must be a non-empty string";
                return RSD_RPC_INVALID_REQUEST;
        }
        *ret_method = method->valuestring;
        const cJSON *params = cJSON_GetObjectItemCaseSensitive(req, "params");
        if (params && !cJSON_IsObject(params) && !cJSON_IsNull(params)) {
                *ret_message = "\"params\" must be an object (by-position params are not supported)";
                return RSD_RPC_INVALID_PARAMS;
        }
        *ret_params = cJSON_IsObject(params) ? params : NULL;
        return 0;
}
