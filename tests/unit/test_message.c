/* JSON-RPC envelope validation and message builders. */
#include <stdlib.h>

#include "check.h"
#include "proto/errors.h"
#include "proto/message.h"

static int validate(const char *text, const char **method, int *has_id) {
        int code;
        cJSON *req = rsd_msg_parse(text, strlen(text), &code);
        if (!req)
                return code;
        const cJSON *id, *params;
        const char *why;
        static char mbuf[64];
        int r = rsd_msg_validate_request(req, &id, method, &params, &why);
        if (r)
                CHECK(why && *why);
        if (*method) {
                snprintf(mbuf, sizeof(mbuf), "%s", *method);
                *method = mbuf;
        }
        *has_id = id != NULL;
        cJSON_Delete(req);
        return r;
}

static void test_validate(void) {
        const char *m;
        int has_id;
        CHECK_INT(validate("{\"jsonrpc\":\"2.0\",\"id\":1,\"method\":\"daemon.status\"}", &m, &has_id), 0);
        CHECK_STR(m, "daemon.status");
        CHECK(has_id);
        CHECK_INT(validate("{\"jsonrpc\":\"2.0\",\"method\":\"x\",\"params\":{}}", &m, &has_id), 0);
        CHECK(!has_id);   /* a notification */
        CHECK_INT(validate("{\"jsonrpc\":\"2.0\",\"id\":\"a\",\"method\":\"x\",\"params\":null}", &m, &has_id), 0);
        CHECK_INT(validate("{not json", &m, &has_id), RSD_RPC_PARSE_ERROR);
        CHECK_INT(validate("{\"a\":1} trailing", &m, &has_id), RSD_RPC_PARSE_ERROR);
        CHECK_INT(validate("[{\"jsonrpc\":\"2.0\",\"id\":1,\"method\":\"x\"}]", &m, &has_id), RSD_RPC_INVALID_REQUEST);
        CHECK_INT(validate("42", &m, &has_id), RSD_RPC_INVALID_REQUEST);
        CHECK_INT(validate("{\"id\":1,\"method\":\"x\"}", &m, &has_id), RSD_RPC_INVALID_REQUEST);
        CHECK_INT(validate("{\"jsonrpc\":\"1.0\",\"id\":1,\"method\":\"x\"}", &m, &has_id), RSD_RPC_INVALID_REQUEST);
        CHECK_INT(validate("{\"jsonrpc\":\"2.0\",\"id\":1,\"method\":7}", &m, &has_id), RSD_RPC_INVALID_REQUEST);
        CHECK_INT(validate("{\"jsonrpc\":\"2.0\",\"id\":{},\"method\":\"x\"}", &m, &has_id), RSD_RPC_INVALID_REQUEST);
        CHECK_INT(validate("{\"jsonrpc\":\"2.0\",\"id\":1,\"method\":\"x\",\"params\":[1]}", &m, &has_id),
                  RSD_RPC_INVALID_PARAMS);
        CHECK_INT(validate("{\"jsonrpc\":\"2.0\",\"id\":1,\"method\":\"x\",\"params\":3}", &m, &has_id),
                  RSD_RPC_INVALID_PARAMS);
}

static void test_builders(void) {
        cJSON *id = cJSON_CreateNumber(7);
        cJSON *m = rsd_msg_error(id, RSD_RPC_NOT_FOUND, "no scene 9", NULL);
        size_t len;
        char *line = rsd_msg_print_line(m, &len);
        CHECK(line && line[len - 1] == '\n' && strchr(line, '\n') == line + len - 1);
        CHECK(strstr(line, "\"code\":-32001") != NULL);
        CHECK(strstr(line, "\"name\":\"not_found\"") != NULL);
        CHECK(strstr(line, "\"id\":7") != NULL);
        free(line);
        cJSON_Delete(m);
        cJSON_Delete(id);

        /* attachments round-trip through the description */
        cJSON *res = cJSON_CreateObject();
        rsd_attachment a[2] = {
                {.name = "depth", .dtype = "<u2", .ndim = 2, .shape = {240, 424}, .nbytes = 240 * 424 * 2},
                {.name = "color/000001.png", .dtype = "|u1", .encoding = "png", .ndim = 1, .shape = {99}, .nbytes = 99},
        };
        CHECK_INT(rsd_msg_add_attachments(res, a, 2), 0);
        rsd_attachment back[4];
        CHECK_INT(rsd_msg_get_attachments(res, back, 4), 2);
        CHECK_STR(back[0].dtype, "<u2");
        CHECK_INT(back[0].shape[1], 424);
        CHECK_INT(back[0].nbytes, 240 * 424 * 2);
        CHECK_STR(back[1].encoding, "png");
        CHECK_STR(back[1].name, "color/000001.png");
        cJSON_Delete(res);

        CHECK_INT(rsd_dtype_size("<u2"), 2);
        CHECK_INT(rsd_dtype_size("<f4"), 4);
        CHECK_INT(rsd_dtype_size("|u1"), 1);
        CHECK_INT(rsd_dtype_size("<f2"), 0);
        CHECK_INT(rsd_dtype_size("garbage"), 0);
        /* every rsd code has a name and sits in the reserved range */
        const int codes[] = {RSD_RPC_NOT_FOUND, RSD_RPC_BUSY, RSD_RPC_NO_CAMERA, RSD_RPC_STORAGE,
                             RSD_RPC_INVALID_STATE, RSD_RPC_TOO_LARGE, RSD_RPC_UNSUPPORTED_MODE,
                             RSD_RPC_CANCELLED, RSD_RPC_SHUTTING_DOWN, RSD_RPC_TOO_MANY_CLIENTS};
        for (size_t i = 0; i < sizeof(codes) / sizeof(codes[0]); i++) {
                CHECK(codes[i] <= -32000 && codes[i] >= -32099);
                CHECK(strcmp(rsd_rpc_error_name(codes[i]), "error") != 0);
        }
}

int main(void) {
        test_validate();
        test_builders();
        return check_report("test_message");
}
