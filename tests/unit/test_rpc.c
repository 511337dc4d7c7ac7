/* JSON-RPC dispatch: every method's parameter checking and the error codes it can give,
 * against a real store and the simulated camera, without a socket. */
#include <errno.h>
#include <stdlib.h>
#include <unistd.h>

#include "check.h"
#include "daemon/daemon.h"
#include "daemon/rpc.h"
#include "daemon/scene/recorder.h"
#include "proto/errors.h"

static rsd_daemon d;

/* Dispatches "method" with params given as JSON text; returns the error code (0 = ok) and
 * hands back the result. */
static int call(const char *method, const char *params_json, cJSON **ret) {
        cJSON *params = params_json ? cJSON_Parse(params_json) : NULL;
        if (params_json && !params) {
                fprintf(stderr, "bad test JSON: %s\n", params_json);
                exit(99);
        }
        rsd_reply r = {0};
        rsd_rpc_dispatch(NULL, method, params, &r, &d);
        cJSON_Delete(params);
        int code = r.error_code;
        if (code)
                CHECK(r.error_message[0] != 0);
        if (code)
                CHECK(r.result == NULL);
        if (ret) {
                *ret = r.result;
                r.result = NULL;
        }
        rsd_reply_done(&r);
        return code;
}

static void test_without_camera(void) {
        CHECK_INT(call("no.such.method", NULL, NULL), RSD_RPC_METHOD_NOT_FOUND);
        CHECK_INT(call("daemon.status", NULL, NULL), 0);
        CHECK_INT(call("daemon.status", "{\"bogus\":1}", NULL), RSD_RPC_INVALID_PARAMS);
        CHECK_INT(call("device.info", NULL, NULL), RSD_RPC_NO_CAMERA);
        CHECK_INT(call("scene.record", NULL, NULL), RSD_RPC_NO_CAMERA);
        cJSON *res;
        CHECK_INT(call("device.list", NULL, &res), 0);
        CHECK_INT(cJSON_GetArraySize(cJSON_GetObjectItem(res, "devices")), 0);
        cJSON_Delete(res);
}

static void test_params(void) {
        CHECK_INT(call("scene.get", NULL, NULL), RSD_RPC_INVALID_PARAMS);          /* missing id */
        CHECK_INT(call("scene.get", "{\"id\":\"x\"}", NULL), RSD_RPC_INVALID_PARAMS);
        CHECK_INT(call("scene.get", "{\"id\":1.5}", NULL), RSD_RPC_INVALID_PARAMS);
        CHECK_INT(call("scene.get", "{\"id\":0}", NULL), RSD_RPC_INVALID_PARAMS);
        CHECK_INT(call("scene.get", "{\"id\":12345}", NULL), RSD_RPC_NOT_FOUND);
        CHECK_INT(call("scene.delete", "{\"id\":12345}", NULL), RSD_RPC_NOT_FOUND);
        CHECK_INT(call("scene.cancel", "{\"id\":12345}", NULL), RSD_RPC_NOT_FOUND);
        CHECK_INT(call("scene.export", "{\"id\":12345}", NULL), RSD_RPC_NOT_FOUND);
        CHECK_INT(call("scene.frame", "{\"id\":12345,\"index\":0}", NULL), RSD_RPC_NOT_FOUND);
        CHECK_INT(call("scene.frame", "{\"id\":1}", NULL), RSD_RPC_INVALID_PARAMS);
        CHECK_INT(call("scene.list", "{\"state\":\"happy\"}", NULL), RSD_RPC_INVALID_PARAMS);
        CHECK_INT(call("scene.list", "{\"limit\":0}", NULL), RSD_RPC_INVALID_PARAMS);
        CHECK_INT(call("scene.list", "{\"label\":5}", NULL), RSD_RPC_INVALID_PARAMS);
        CHECK_INT(call("scene.record", "{\"frames\":-1}", NULL), RSD_RPC_INVALID_PARAMS);
        CHECK_INT(call("scene.record", "{\"frames\":\"many\"}", NULL), RSD_RPC_INVALID_PARAMS);
        CHECK_INT(call("scene.record", "{\"frames\":100001}", NULL), RSD_RPC_INVALID_PARAMS);
        CHECK_INT(call("scene.record", "{\"framez\":10}", NULL), RSD_RPC_INVALID_PARAMS);
        CHECK_INT(call("events.subscribe", "{\"topics\":[\"weather\"]}", NULL), RSD_RPC_INVALID_PARAMS);
        CHECK_INT(call("events.subscribe", "{\"topics\":\"scene\"}", NULL), RSD_RPC_INVALID_PARAMS);
        CHECK_INT(call("events.subscribe", "{\"topics\":[\"scene\",\"camera\"]}", NULL), 0);
}

static void run_until_idle(void) {
        for (int i = 0; i < 20000 && (d.recorder || uv_loop_alive(d.loop)); i++) {
                uv_run(d.loop, UV_RUN_ONCE);
                if (!d.recorder)
                        break;
        }
}

static void on_frame(rsd_camera *cam, const rsd_frame *f, void *user) {
        rsd_recorder_on_frame(user, f);
}

static void test_with_sim(void) {
        rsd_sim_options o;
        rsd_sim_options_init(&o);
        o.mode = (rsd_camera_mode){424, 240, 90};
        CHECK_INT(rsd_sim_camera_new(d.loop, &o, &d.camera), 0);
        /* frames go straight to the recorder, as main.c wires them */
        rsd_camera_callbacks cb = {.on_frame = on_frame, .user = &d};
        rsd_camera_set_callbacks(d.camera, &cb);

        cJSON *res;
        CHECK_INT(call("device.info", NULL, &res), 0);
        CHECK_STR(cJSON_GetObjectItem(res, "model")->valuestring, "D435");
        CHECK(cJSON_GetArraySize(cJSON_GetObjectItem(res, "modes")) > 5);
        cJSON_Delete(res);
        CHECK_INT(call("device.info", "{\"serial\":\"nope\"}", NULL), RSD_RPC_NOT_FOUND);
        CHECK_INT(call("scene.record", "{\"width\":123,\"height\":45}", NULL), RSD_RPC_UNSUPPORTED_MODE);
        CHECK_INT(call("scene.record", "{\"fps\":7}", NULL), RSD_RPC_UNSUPPORTED_MODE);

        CHECK_INT(call("scene.record", "{\"frames\":5,\"label\":\"t\"}", &res), 0);
        int id = cJSON_GetObjectItem(res, "scene_id")->valueint;
        CHECK(id > 0);
        CHECK_INT(cJSON_GetObjectItem(cJSON_GetObjectItem(res, "mode"), "width")->valueint, 424);
        cJSON_Delete(res);
        CHECK_INT(call("scene.record", "{\"frames\":5}", NULL), RSD_RPC_BUSY);
        char buf[64];
        snprintf(buf, sizeof(buf), "{\"id\":%d}", id);
        CHECK_INT(call("scene.delete", buf, NULL), RSD_RPC_INVALID_STATE);
        run_until_idle();
        CHECK(d.recorder == NULL);
        CHECK_INT(call("scene.get", buf, &res), 0);
        CHECK_STR(cJSON_GetObjectItem(res, "state")->valuestring, "complete");
        CHECK_INT(cJSON_GetObjectItem(res, "frames_stored")->valueint, 5);
        cJSON_Delete(res);
        CHECK_INT(call("scene.cancel", buf, NULL), RSD_RPC_INVALID_STATE);   /* not recording */
        snprintf(buf, sizeof(buf), "{\"id\":%d,\"start\":5}", id);
        CHECK_INT(call("scene.export", buf, NULL), RSD_RPC_INVALID_PARAMS);  /* beyond the end */
        snprintf(buf, sizeof(buf), "{\"id\":%d,\"index\":4}", id);
        CHECK_INT(call("scene.frame", buf, &res), 0);
        cJSON_Delete(res);

        /* cancel a recording in progress */
        CHECK_INT(call("scene.record", "{\"frames\":1000}", &res), 0);
        id = cJSON_GetObjectItem(res, "scene_id")->valueint;
        cJSON_Delete(res);
        snprintf(buf, sizeof(buf), "{\"id\":%d}", id);
        CHECK_INT(call("scene.cancel", buf, NULL), 0);
        CHECK(d.recorder == NULL);
        CHECK_INT(call("scene.get", buf, &res), 0);
        CHECK_STR(cJSON_GetObjectItem(res, "state")->valuestring, "failed");
        CHECK_STR(cJSON_GetObjectItem(res, "reason")->valuestring, "cancelled");
        cJSON_Delete(res);
        CHECK_INT(call("scene.delete", buf, NULL), 0);
        CHECK_INT(call("scene.get", buf, NULL), RSD_RPC_NOT_FOUND);

        d.stopping = true;
        CHECK_INT(call("scene.record", NULL, NULL), RSD_RPC_SHUTTING_DOWN);
        rsd_camera_destroy(d.camera);
        d.camera = NULL;
        uv_run(d.loop, UV_RUN_DEFAULT);
}

int main(void) {
        char dir[] = "/tmp/rsd-test-rpc-XXXXXX", path[300];
        if (!mkdtemp(dir))
                return 99;
        snprintf(path, sizeof(path), "%s/rpc.db", dir);
        char *err = NULL;
        d.loop = uv_default_loop();
        if (rsd_store_open(path, rsd_migrations, rsd_migrations_count, &d.store, &err) < 0) {
                fprintf(stderr, "%s\n", err);
                return 99;
        }
        d.opt.client_queue_limit = 1 << 20;
        test_without_camera();
        test_params();
        test_with_sim();
        rsd_store_close(d.store);
        CHECK_INT(uv_loop_close(d.loop), 0);
        snprintf(path, sizeof(path), "rm -rf %s", dir);
        if (system(path) != 0)
                fprintf(stderr, "cannot remove %s\n", dir);
        return check_report("test_rpc");
}
