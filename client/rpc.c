#include "client/rpc.h"

#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <time.h>
#include <unistd.h>

#include "common/util.h"
#include "proto/errors.h"

#define RBUF_SIZE (256u << 10)

static int set_error(rpc_client *c, int r, const char *fmt, ...) __attribute__((format(printf, 3, 4)));
static int set_error(rpc_client *c, int r, const char *fmt, ...) {
        va_list ap;
        va_start(ap, fmt);
        vsnprintf(c->errmsg, sizeof(c->errmsg), fmt, ap);
        va_end(ap);
        return r;
}

rpc_msg *rpc_msg_free(rpc_msg *m) {
        if (!m)
                return NULL;
        cJSON_Delete(m->json);
        free(m->atts);
        free(m->data);
        free(m);
        return NULL;
}

static void free_queue(rpc_client *c) {
        while (c->queue_head) {
                rpc_msg *m = c->queue_head;
                c->queue_head = m->next;
                rpc_msg_free(m);
        }
        c->queue_tail = &c->queue_head;
}

rpc_client *rpc_client_free(rpc_client *c) {
        if (!c)
                return NULL;
        if (c->fd >= 0)
                close(c->fd);
        free(c->path);
        rsd_line_reader_free(&c->reader);
        free(c->rbuf);
        rpc_msg_free(c->pending);
        rpc_msg_free(c->response);
        free_queue(c);
        free(c->err_message);
        free(c->err_name);
        free(c);
        return NULL;
}

int rpc_connect(const char *path, uint64_t timeout_usec, rpc_client **ret) {
        struct sockaddr_un sa = { .sun_family = AF_UNIX };
        size_t n = strlen(path);
        if (n == 0)
                return -EINVAL;
        if (n >= sizeof(sa.sun_path))
                return -ENAMETOOLONG;
        memcpy(sa.sun_path, path, n);

        int fd = socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC | SOCK_NONBLOCK, 0);
        if (fd < 0)
                return -errno;
        /* A non-blocking AF_UNIX connect fails with EAGAIN when the listen queue is full
         * rather than waiting; retry a little until the deadline. */
        uint64_t deadline = timeout_usec ? rsd_now_usec() + timeout_usec : 0;
        for (;;) {
                if (connect(fd, (struct sockaddr *)&sa, sizeof(sa)) == 0)
                        break;
                int r = -errno;
                if (r == -EINTR)
                        continue;
                if (r == -EAGAIN && (!deadline || rsd_now_usec() < deadline)) {
                        struct timespec ts = { 0, 10 * 1000 * 1000 };
                        nanosleep(&ts, NULL);
                        continue;
                }
                close(fd);
                return r == -EAGAIN ? -ETIMEDOUT : r;
        }

        rpc_client *c = calloc(1, sizeof(*c));
        if (!c) {
                close(fd);
                return -ENOMEM;
        }
        c->fd = fd;
        c->path = strdup(path);
        c->rbuf_size = RBUF_SIZE;
        c->rbuf = malloc(c->rbuf_size);
        c->queue_tail = &c->queue_head;
        c->timeout_usec = 30 * 1000000ull;
        rsd_line_reader_init(&c->reader, RPC_LINE_MAX);
        if (!c->path || !c->rbuf) {
                rpc_client_free(c);
                return -ENOMEM;
        }
        *ret = c;
        return 0;
}

/* Waits until fd is ready for events or the deadline (0 = none) passes.
 * Returns 1 ready, -ETIMEDOUT, -EINTR (signal, only reported when interruptible), -errno. */
static int wait_fd(rpc_client *c, short events, uint64_t deadline, bool interruptible) {
        for (;;) {
                struct timespec ts, *tsp = NULL;
                if (deadline) {
                        uint64_t now = rsd_now_usec();
                        if (now >= deadline)
                                return -ETIMEDOUT;
                        uint64_t left = deadline - now;
                        ts.tv_sec = (time_t)(left / 1000000u);
                        ts.tv_nsec = (long)(left % 1000000u) * 1000;
                        tsp = &ts;
                }
                struct pollfd p = { .fd = c->fd, .events = events };
                int r = ppoll(&p, 1, tsp, c->wait_mask);
                if (r < 0) {
                        if (errno == EINTR) {
                                if (interruptible && c->wait_mask)
                                        return -EINTR;
                                continue;
                        }
                        return -errno;
                }
                if (r > 0)
                        return 1;
        }
}

static int send_all(rpc_client *c, const char *buf, size_t len, uint64_t deadline) {
        while (len > 0) {
                ssize_t n = send(c->fd, buf, len, MSG_NOSIGNAL);
                if (n < 0) {
                        if (errno == EINTR)
                                continue;
                        if (errno == EAGAIN) {
                                int r = wait_fd(c, POLLOUT, deadline, false);
                                if (r < 0)
                                        return r;
                                continue;
                        }
                        return -errno;
                }
                buf += n;
                len -= (size_t)n;
        }
        return 0;
}

static void deliver(rpc_client *c, rpc_msg *m) {
        if (m->method) {
                *c->queue_tail = m;
                c->queue_tail = &m->next;
                return;
        }
        c->response = m;
}

static int protocol_error(rpc_client *c, const char *what) {
        set_error(c, -EBADMSG, "protocol error: %s", what);
        c->feed_error = -EBADMSG;
        return -EBADMSG;
}

static int setup_attachments(rpc_client *c, rpc_msg *m) {
        int n = rsd_msg_get_attachments(m->result, NULL, 0);
        if (n < 0)
                return protocol_error(c, "rsdd sent a malformed \"attachments\" array");
        if (n == 0)
                return 0;
        if (n > RPC_ATTACHMENTS_MAX)
                return protocol_error(c, "rsdd announced too many attachments");
        m->atts = calloc((size_t)n, sizeof(*m->atts));
        if (!m->atts)
                return -ENOMEM;
        m->n_atts = (size_t)rsd_msg_get_attachments(m->result, m->atts, (size_t)n);
        uint64_t total = 0;
        for (size_t i = 0; i < m->n_atts; i++) {
                total += m->atts[i].nbytes;
                if (total > RPC_ATTACH_BYTES_MAX)
                        return protocol_error(c, "rsdd announced more than 1 GiB of attachments");
        }
        if (total > 0) {
                m->data = malloc((size_t)total);
                if (!m->data)
                        return -ENOMEM;
        }
        m->n_data = total;
        return 0;
}

static void finish_attachments(rpc_msg *m) {
        uint64_t off = 0;
        for (size_t i = 0; i < m->n_atts; i++) {
                m->atts[i].data = m->data + off;
                off += m->atts[i].nbytes;
        }
}

static int on_line(void *user, char *line, size_t len) {
        rpc_client *c = user;
        int code;
        cJSON *j = rsd_msg_parse(line, len, &code);
        if (!j)
                return protocol_error(c, "rsdd sent a line that is not valid JSON");
        rpc_msg *m = calloc(1, sizeof(*m));
        if (!m) {
                cJSON_Delete(j);
                c->feed_error = -ENOMEM;
                return -ENOMEM;
        }
        m->json = j;
        int r;
        if (!cJSON_IsObject(j)) {
                r = protocol_error(c, "rsdd sent a JSON value that is not an object");
                goto fail;
        }
        const cJSON *id = cJSON_GetObjectItemCaseSensitive(j, "id");
        const cJSON *method = cJSON_GetObjectItemCaseSensitive(j, "method");
        if (!id) {
                if (!cJSON_IsString(method)) {
                        r = protocol_error(c, "rsdd sent a message with neither \"id\" nor \"method\"");
                        goto fail;
                }
                m->method = method->valuestring;
                m->params = cJSON_GetObjectItemCaseSensitive(j, "params");
                deliver(c, m);
                return 0;
        }

        /* A response: to the call in flight, or an error with "id": null (e.g. a request
         * line the daemon found too long). */
        if (!c->waiting_id || c->response) {
                r = protocol_error(c, "rsdd sent a response to no request");
                goto fail;
        }
        if (!cJSON_IsNull(id) && !(cJSON_IsNumber(id) && id->valuedouble == (double)c->waiting_id)) {
                r = protocol_error(c, "rsdd answered with an unexpected id");
                goto fail;
        }
        m->result = cJSON_GetObjectItemCaseSensitive(j, "result");
        m->error = cJSON_GetObjectItemCaseSensitive(j, "error");
        if (!!m->result == !!m->error || (m->error && !cJSON_IsObject(m->error))) {
                r = protocol_error(c, "rsdd sent a response with neither a result nor an error object");
                goto fail;
        }
        if (cJSON_IsNull(id) && !m->error) {
                r = protocol_error(c, "rsdd sent a result with \"id\": null");
                goto fail;
        }
        if (m->result && cJSON_IsObject(m->result)) {
                r = setup_attachments(c, m);
                if (r < 0) {
                        c->feed_error = r;
                        goto fail;
                }
        }
        if (m->n_data > 0) {
                c->pending = m;
                rsd_line_reader_expect_raw(&c->reader, m->n_data);
        } else
                deliver(c, m);
        return 0;
fail:
        rpc_msg_free(m);
        return r;
}

static int on_raw(void *user, const char *data, size_t len) {
        rpc_client *c = user;
        rpc_msg *m = c->pending;
        if (!m || m->got + len > m->n_data)
                return protocol_error(c, "unexpected attachment bytes");
        memcpy(m->data + m->got, data, len);
        m->got += len;
        if (m->got == m->n_data) {
                finish_attachments(m);
                c->pending = NULL;
                deliver(c, m);
        }
        return 0;
}

/* Reads once (waiting until the deadline) and feeds the reader. */
static int read_some(rpc_client *c, uint64_t deadline, bool interruptible) {
        for (;;) {
                ssize_t n = read(c->fd, c->rbuf, c->rbuf_size);
                if (n < 0) {
                        if (errno == EINTR)
                                continue;
                        if (errno != EAGAIN)
                                return set_error(c, -errno, "cannot read from rsdd at %s: %s", c->path,
                                                 strerror(errno));
                        int r = wait_fd(c, POLLIN, deadline, interruptible);
                        if (r < 0)
                                return r;
                        continue;
                }
                if (n == 0)
                        return set_error(c, -ECONNRESET, "rsdd closed the connection%s",
                                         c->pending ? " in the middle of a response's attachments" : "");
                c->feed_error = 0;
                int r = rsd_line_reader_feed(&c->reader, c->rbuf, (size_t)n, on_line, on_raw, c);
                if (r == -E2BIG)
                        return set_error(c, -EBADMSG, "protocol error: rsdd sent a line longer than %u MiB",
                                         RPC_LINE_MAX >> 20);
                if (r < 0) {
                        if (r == -ENOMEM)
                                return set_error(c, r, "out of memory");
                        return c->feed_error ? c->feed_error : set_error(c, r, "protocol error: %s", strerror(-r));
                }
                return 0;
        }
}

static void clear_rpc_error(rpc_client *c) {
        c->err_code = 0;
        free(c->err_message);
        free(c->err_name);
        c->err_message = c->err_name = NULL;
}

static int take_error(rpc_client *c, const char *method, const cJSON *e) {
        clear_rpc_error(c);
        const cJSON *code = cJSON_GetObjectItemCaseSensitive(e, "code");
        const cJSON *msg = cJSON_GetObjectItemCaseSensitive(e, "message");
        const cJSON *data = cJSON_GetObjectItemCaseSensitive(e, "data");
        const cJSON *name = cJSON_GetObjectItemCaseSensitive(data, "name");
        c->err_code = cJSON_IsNumber(code) ? (int)code->valuedouble : RSD_RPC_INTERNAL_ERROR;
        c->err_name = strdup(cJSON_IsString(name) ? name->valuestring : rsd_rpc_error_name(c->err_code));
        if (cJSON_IsString(msg) && msg->valuestring[0])
                c->err_message = strdup(msg->valuestring);
        else if (asprintf(&c->err_message, "%s failed: %s (%d)", method, rsd_rpc_error_name(c->err_code),
                          c->err_code) < 0)
                c->err_message = NULL;
        if (!c->err_message || !c->err_name)
                return set_error(c, -ENOMEM, "out of memory");
        return RPC_ERR_DAEMON;
}

int rpc_call(rpc_client *c, const char *method, cJSON *params, rpc_msg **ret) {
        if (c->waiting_id || c->fd < 0) {
                cJSON_Delete(params);
                return set_error(c, -EBUSY, "internal error: a call is already in flight");
        }
        int64_t id = ++c->next_id;
        cJSON *req = rsd_msg_request(method, params, id);
        if (!req)
                return set_error(c, -ENOMEM, "out of memory");
        size_t len;
        char *line = rsd_msg_print_line(req, &len);
        cJSON_Delete(req);
        if (!line)
                return set_error(c, -ENOMEM, "out of memory");

        uint64_t deadline = c->timeout_usec ? rsd_now_usec() + c->timeout_usec : 0;
        int r = send_all(c, line, len, deadline);
        free(line);
        if (r == -ETIMEDOUT)
                goto timeout;
        if (r < 0)
                return set_error(c, r, "cannot send %s to rsdd at %s: %s", method, c->path,
                                 r == -EPIPE || r == -ECONNRESET ? "rsdd closed the connection" : strerror(-r));
        c->waiting_id = id;
        while (!c->response) {
                r = read_some(c, deadline, false);
                if (r == -ETIMEDOUT)
                        goto timeout;
                if (r < 0) {
                        /* The stream is unusable after an error: stop using it. */
                        c->waiting_id = 0;
                        return r;
                }
        }
        c->waiting_id = 0;
        rpc_msg *m = c->response;
        c->response = NULL;
        if (m->error) {
                r = take_error(c, method, m->error);
                rpc_msg_free(m);
                return r;
        }
        *ret = m;
        return 0;

timeout:
        c->waiting_id = 0;
        /* A late response would be taken for the next call's: this connection is done. */
        close(c->fd);
        c->fd = -1;
        return set_error(c, -ETIMEDOUT, "timed out after %g s waiting for rsdd to answer %s (see --timeout)",
                         (double)c->timeout_usec / 1e6, method);
}

int rpc_next_notification(rpc_client *c, bool interruptible, rpc_msg **ret) {
        for (;;) {
                if (c->queue_head) {
                        rpc_msg *m = c->queue_head;
                        c->queue_head = m->next;
                        if (!c->queue_head)
                                c->queue_tail = &c->queue_head;
                        m->next = NULL;
                        *ret = m;
                        return 0;
                }
                if (c->fd < 0)
                        return set_error(c, -ENOTCONN, "not connected");
                int r = read_some(c, 0, interruptible);
                if (r < 0)
                        return r;
        }
}
