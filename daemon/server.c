#include "daemon/server.h"

#include <errno.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/un.h>
#include <unistd.h>

#include "common/log.h"
#include "common/util.h"
#include "proto/errors.h"
#include "proto/framing.h"

#define READ_CHUNK (64u * 1024u)

struct rsd_client {
        uv_pipe_t pipe;               /* first: the handle's address is the client's */
        rsd_server *server;
        rsd_client *next, *prev;
        unsigned id;
        rsd_line_reader reader;
        char *readbuf;
        size_t queued;                /* output bytes handed to uv_write and not yet written */
        unsigned topics;
        bool reading, closing, close_after_write, resuming;
        int refs;                     /* deferred answers that point here */
        bool dead;                    /* closed, kept only for those */
        /* a request whose attachments are arriving: dispatched once they are all here */
        cJSON *att_req;
        rsd_attachment *in_atts;
        size_t n_in, in_cur;
        uint64_t in_off;
        bool in_discard;              /* too large: read and dropped, then refused */
};

struct rsd_deferred {
        rsd_client *client;
        cJSON *id;
};

struct rsd_server {
        uv_loop_t *loop;
        uv_pipe_t listener;
        bool listening, listener_open, closed;
        rsd_server_config cfg;
        rsd_client *clients;
        int n_clients;
        unsigned next_id;
        char desc[256];
};

typedef struct write_req {
        uv_write_t req;
        rsd_client *client;
        size_t bytes;
        size_t n_bufs;
        uv_buf_t bufs[];              /* bufs[i].base are malloc'd and owned */
} write_req;

/* ---- replies ---- */

int rsd_reply_attach(rsd_reply *r, const char *name, const char *dtype, const char *encoding,
                     int ndim, const int64_t *shape, void *data, size_t nbytes) {
        if (r->n_atts == r->cap_atts) {
                size_t cap = r->cap_atts ? r->cap_atts * 2 : 8;
                rsd_attachment *a = realloc(r->atts, cap * sizeof(*a));
                if (!a) {
                        free(data);
                        return -ENOMEM;
                }
                r->atts = a;
                r->cap_atts = cap;
        }
        rsd_attachment *a = &r->atts[r->n_atts++];
        memset(a, 0, sizeof(*a));
        snprintf(a->name, sizeof(a->name), "%s", name);
        snprintf(a->dtype, sizeof(a->dtype), "%s", dtype);
        if (encoding)
                snprintf(a->encoding, sizeof(a->encoding), "%s", encoding);
        a->ndim = ndim < 4 ? ndim : 4;
        for (int i = 0; i < a->ndim; i++)
                a->shape[i] = shape[i];
        a->data = data;
        a->nbytes = nbytes;
        return 0;
}

int rsd_reply_error(rsd_reply *r, int code, const char *fmt, ...) {
        r->error_code = code;
        va_list ap;
        va_start(ap, fmt);
        vsnprintf(r->error_message, sizeof(r->error_message), fmt, ap);
        va_end(ap);
        return code;
}

void rsd_reply_done(rsd_reply *r) {
        cJSON_Delete(r->result);
        r->result = NULL;
        for (size_t i = 0; i < r->n_atts; i++)
                free((void *)r->atts[i].data);
        free(r->atts);
        r->atts = NULL;
        r->n_atts = r->cap_atts = 0;
}

/* ---- clients ---- */

static void in_atts_free(rsd_client *c) {
        for (size_t i = 0; i < c->n_in; i++)
                free((void *)c->in_atts[i].data);
        free(c->in_atts);
        c->in_atts = NULL;
        c->n_in = c->in_cur = 0;
        c->in_off = 0;
        cJSON_Delete(c->att_req);
        c->att_req = NULL;
        c->in_discard = false;
}

static void client_on_close(uv_handle_t *h) {
        rsd_client *c = (rsd_client *)h;
        rsd_server *s = c->server;
        if (s->cfg.client_closed)
                s->cfg.client_closed(c, s->cfg.user);
        if (c->prev)
                c->prev->next = c->next;
        else
                s->clients = c->next;
        if (c->next)
                c->next->prev = c->prev;
        s->n_clients--;
        rsd_line_reader_free(&c->reader);
        in_atts_free(c);
        free(c->readbuf);
        c->readbuf = NULL;
        log_debug("client %u: closed", c->id);
        c->dead = true;
        c->server = NULL;
        if (c->refs == 0)
                free(c);
        if (s->closed && !s->clients && !s->listener_open)
                free(s);
}

static void client_close(rsd_client *c) {
        if (c->closing)
                return;
        c->closing = true;
        uv_close((uv_handle_t *)&c->pipe, client_on_close);
}

static void client_pause_or_resume(rsd_client *c);
static int on_line(void *user, char *line, size_t len);
static int on_raw(void *user, const char *data, size_t len);
static void on_alloc(uv_handle_t *h, size_t suggested, uv_buf_t *buf);
static void on_read(uv_stream_t *st, ssize_t nread, const uv_buf_t *buf);

static void on_write(uv_write_t *req, int status) {
        write_req *w = (write_req *)req;
        rsd_client *c = w->client;
        c->queued -= w->bytes;
        for (size_t i = 0; i < w->n_bufs; i++)
                free(w->bufs[i].base);
        free(w);
        if (status < 0 && status != UV_ECANCELED && !c->closing) {
                log_debug("client %u: write failed: %s", c->id, uv_strerror(status));
                client_close(c);
                return;
        }
        if (c->close_after_write && c->queued == 0) {
                client_close(c);
                return;
        }
        client_pause_or_resume(c);
}

/* Queues line + attachment payloads as one write so nothing can come between them.
 * Takes ownership of line and of every atts[i].data. */
static int client_write(rsd_client *c, char *line, size_t len, rsd_attachment *atts, size_t n_atts,
                        bool is_event) {
        size_t total = len;
        for (size_t i = 0; i < n_atts; i++)
                total += atts[i].nbytes;
        int r = 0;
        write_req *w = NULL;
        if (c->closing) {
                r = -EPIPE;
                goto drop;
        }
        if (is_event && c->queued + total > c->server->cfg.client_queue_limit) {
                log_warning("client %u is not reading its events (%zu bytes queued, limit %zu); "
                            "disconnecting it", c->id, c->queued, c->server->cfg.client_queue_limit);
                client_close(c);
                r = -ENOBUFS;
                goto drop;
        }
        w = malloc(sizeof(*w) + (1 + n_atts) * sizeof(uv_buf_t));
        if (!w) {
                r = -ENOMEM;
                goto drop;
        }
        w->client = c;
        w->bytes = total;
        w->n_bufs = 1;
        w->bufs[0] = uv_buf_init(line, (unsigned)len);
        for (size_t i = 0; i < n_atts; i++) {
                if (atts[i].nbytes == 0) {
                        free((void *)atts[i].data);
                        continue;
                }
                w->bufs[w->n_bufs++] = uv_buf_init((char *)atts[i].data, (unsigned)atts[i].nbytes);
        }
        int k = uv_write(&w->req, (uv_stream_t *)&c->pipe, w->bufs, (unsigned)w->n_bufs, on_write);
        if (k < 0) {
                for (size_t i = 0; i < w->n_bufs; i++)
                        free(w->bufs[i].base);
                free(w);
                client_close(c);
                return k;
        }
        c->queued += total;
        client_pause_or_resume(c);
        return 0;
drop:
        free(line);
        for (size_t i = 0; i < n_atts; i++)
                free((void *)atts[i].data);
        return r;
}

static int client_send_json(rsd_client *c, const cJSON *msg, rsd_attachment *atts, size_t n_atts,
                            bool is_event) {
        size_t len;
        char *line = msg ? rsd_msg_print_line(msg, &len) : NULL;
        if (!line) {
                for (size_t i = 0; i < n_atts; i++)
                        free((void *)atts[i].data);
                return -ENOMEM;
        }
        return client_write(c, line, len, atts, n_atts, is_event);
}

bool rsd_client_output_idle(const rsd_client *c) {
        return c->queued == 0 && !c->closing;
}

void rsd_reply_pass_fd(rsd_reply *r, int fd) {
        r->with_fd = true;
        r->fd = fd;
}

/* The line with fd as SCM_RIGHTS, written directly: libuv cannot send a descriptor on a
 * non-IPC pipe, and with nothing queued for this client a direct write cannot overtake or
 * split another. Whatever the socket does not take at once goes on through the queue. */
static int client_send_line_with_fd(rsd_client *c, char *line, size_t len, int fd) {
        if (!rsd_client_output_idle(c)) {
                free(line);
                return -EBUSY;
        }
        uv_os_fd_t sock;
        if (uv_fileno((uv_handle_t *)&c->pipe, &sock) < 0) {
                free(line);
                return -EBADF;
        }
        char ctl[CMSG_SPACE(sizeof(int))] = {0};
        struct iovec iov = {.iov_base = line, .iov_len = len};
        struct msghdr mh = {.msg_iov = &iov, .msg_iovlen = 1, .msg_control = ctl, .msg_controllen = sizeof(ctl)};
        struct cmsghdr *cm = CMSG_FIRSTHDR(&mh);
        cm->cmsg_level = SOL_SOCKET;
        cm->cmsg_type = SCM_RIGHTS;
        cm->cmsg_len = CMSG_LEN(sizeof(int));
        memcpy(CMSG_DATA(cm), &fd, sizeof(int));
        ssize_t n;
        do
                n = sendmsg(sock, &mh, MSG_NOSIGNAL | MSG_DONTWAIT);
        while (n < 0 && errno == EINTR);
        if (n < 0) {
                int k = -errno;
                free(line);
                client_close(c);
                return k;
        }
        if ((size_t)n == len) {
                free(line);
                return 0;
        }
        char *rest = malloc(len - (size_t)n);
        if (!rest) {
                free(line);
                client_close(c);
                return -ENOMEM;
        }
        memcpy(rest, line + n, len - (size_t)n);
        free(line);
        return client_write(c, rest, len - (size_t)n, NULL, 0, false);
}

static void client_send_error(rsd_client *c, const cJSON *id, int code, const char *message) {
        cJSON *m = rsd_msg_error(id, code, message, NULL);
        client_send_json(c, m, NULL, 0, false);
        cJSON_Delete(m);
}

/* Answers request id on c with r (result and attachments, or its error); takes r's contents. */
static void send_reply(rsd_client *c, const cJSON *id, rsd_reply *r) {
        cJSON *msg;
        if (r->error_code) {
                msg = rsd_msg_error(id, r->error_code, r->error_message, NULL);
                rsd_reply_done(r);
                client_send_json(c, msg, NULL, 0, false);
        } else {
                cJSON *result = r->result ? r->result : cJSON_CreateObject();
                r->result = NULL;
                if (r->n_atts && result)
                        rsd_msg_add_attachments(result, r->atts, r->n_atts);
                msg = rsd_msg_result(id, result);
                if (r->with_fd) {
                        size_t len;
                        char *line = rsd_msg_print_line(msg, &len);
                        int k = line ? client_send_line_with_fd(c, line, len, r->fd) : -ENOMEM;
                        if (k < 0)
                                log_warning("client %u: cannot pass a descriptor with an answer: %s", c->id,
                                            strerror(-k));
                        rsd_reply_done(r);
                        cJSON_Delete(msg);
                        return;
                }
                /* ownership of the attachment buffers passes to the write */
                client_send_json(c, msg, r->atts, r->n_atts, false);
                r->n_atts = 0;
                rsd_reply_done(r);
        }
        cJSON_Delete(msg);
}

rsd_deferred *rsd_reply_defer(rsd_reply *r) {
        if (!r->client || !r->id)
                return NULL;
        rsd_deferred *t = calloc(1, sizeof(*t));
        if (!t || !(t->id = cJSON_Duplicate(r->id, 1))) {
                free(t);
                return NULL;
        }
        t->client = r->client;
        t->client->refs++;
        r->deferred = true;
        return t;
}

bool rsd_deferred_client_gone(const rsd_deferred *t) {
        return t->client->dead || t->client->closing;
}

void rsd_deferred_drop(rsd_deferred *t) {
        if (!t)
                return;
        rsd_client *c = t->client;
        cJSON_Delete(t->id);
        free(t);
        if (--c->refs == 0 && c->dead)
                free(c);
}

void rsd_deferred_send(rsd_deferred *t, rsd_reply *r) {
        if (!rsd_deferred_client_gone(t))
                send_reply(t->client, t->id, r);
        rsd_reply_done(r);
        rsd_deferred_drop(t);
}

static void handle_request(rsd_client *c, cJSON *req) {
        rsd_server *s = c->server;
        const cJSON *id, *params;
        const char *method, *why;
        rsd_reply reply = {0};
        int code = rsd_msg_validate_request(req, &id, &method, &params, &why);
        reply.client = c;
        reply.id = id;
        reply.in_atts = c->in_atts;
        reply.n_in_atts = c->n_in;
        if (!code && c->in_discard)
                code = RSD_RPC_TOO_LARGE, why = "the request's attachments are larger than the "
                                                  RSD_REQUEST_ATTACH_MAX_TEXT " a request may carry";
        if (code == RSD_RPC_INVALID_REQUEST) {
                /* Without a valid envelope this cannot be a notification: always answer. */
                client_send_error(c, id, code, why);
                return;
        }
        if (code)
                rsd_reply_error(&reply, code, "%s", why);
        else
                s->cfg.dispatch(c, method, params, &reply, s->cfg.user);
        if (!id || reply.deferred) {   /* a notification: no reply; deferred: later */
                rsd_reply_done(&reply);
                return;
        }
        send_reply(c, id, &reply);
}

/* A request with "attachments" in its params: their bytes follow its line (as a result's
 * follow the response line). Takes req; 1 when it waits for the bytes, 0 when it has none,
 * negative for a malformed list (the stream cannot be resynchronised). */
static int expect_attachments(rsd_client *c, cJSON *req) {
        cJSON *params = cJSON_GetObjectItemCaseSensitive(req, "params");
        cJSON *list = cJSON_IsObject(params) ? cJSON_DetachItemFromObjectCaseSensitive(params, "attachments") : NULL;
        if (!list)
                return 0;
        int n = cJSON_IsArray(list) ? cJSON_GetArraySize(list) : -1;
        uint64_t total = 0;
        const cJSON *a;
        bool ok = n >= 0 && n <= RSD_REQUEST_ATTACH_COUNT_MAX;
        const cJSON *items = ok ? list : NULL;
        cJSON_ArrayForEach(a, items) {
                const cJSON *nb = cJSON_GetObjectItemCaseSensitive(a, "nbytes");
                const cJSON *nm = cJSON_GetObjectItemCaseSensitive(a, "name");
                ok = ok && cJSON_IsNumber(nb) && nb->valuedouble >= 0 && nb->valuedouble <= 1e15 &&
                     nb->valuedouble == (double)(uint64_t)nb->valuedouble && cJSON_IsString(nm);
                if (ok)
                        total += (uint64_t)nb->valuedouble;
        }
        if (!ok) {
                cJSON_Delete(list);
                return -EBADMSG;
        }
        c->in_atts = n ? calloc((size_t)n, sizeof(*c->in_atts)) : NULL;
        c->n_in = (size_t)n;
        c->in_discard = total > RSD_REQUEST_ATTACH_MAX;
        int i = 0;
        cJSON_ArrayForEach(a, list) {
                rsd_attachment *t = &c->in_atts[i++];
                snprintf(t->name, sizeof(t->name), "%s", cJSON_GetObjectItemCaseSensitive(a, "name")->valuestring);
                const cJSON *dt = cJSON_GetObjectItemCaseSensitive(a, "dtype"), *sh, *d;
                if (cJSON_IsString(dt))
                        snprintf(t->dtype, sizeof(t->dtype), "%s", dt->valuestring);
                sh = cJSON_GetObjectItemCaseSensitive(a, "shape");
                if (!cJSON_IsArray(sh))
                        sh = NULL;
                cJSON_ArrayForEach(d, sh)
                        if (t->ndim < 4 && cJSON_IsNumber(d))
                                t->shape[t->ndim++] = (int64_t)d->valuedouble;
                t->nbytes = (size_t)cJSON_GetObjectItemCaseSensitive(a, "nbytes")->valuedouble;
                if (!c->in_discard && !(t->data = malloc(t->nbytes ? t->nbytes : 1)))
                        c->in_discard = true;   /* refused like one too large */
        }
        cJSON_Delete(list);
        c->att_req = req;
        c->in_cur = 0;
        c->in_off = 0;
        if (total == 0)
                return 1;   /* the caller dispatches at once */
        rsd_line_reader_expect_raw(&c->reader, total);
        return 2;
}

/* Attachment bytes of the request waiting in att_req; dispatches it after the last. */
static int on_raw(void *user, const char *data, size_t len) {
        rsd_client *c = user;
        while (len > 0 && c->in_cur < c->n_in) {
                rsd_attachment *t = &c->in_atts[c->in_cur];
                size_t n = t->nbytes - (size_t)c->in_off < len ? t->nbytes - (size_t)c->in_off : len;
                if (!c->in_discard)
                        memcpy((char *)t->data + c->in_off, data, n);
                c->in_off += n;
                data += n;
                len -= n;
                if (c->in_off == t->nbytes) {
                        c->in_cur++;
                        c->in_off = 0;
                }
        }
        while (c->in_cur < c->n_in && c->in_atts[c->in_cur].nbytes == 0)
                c->in_cur++;
        if (c->in_cur == c->n_in && c->att_req) {
                cJSON *req = c->att_req;
                c->att_req = NULL;
                handle_request(c, req);
                cJSON_Delete(req);
                in_atts_free(c);
                if (c->closing)
                        return -ECONNRESET;
        }
        return 0;
}

static int on_line(void *user, char *line, size_t len) {
        rsd_client *c = user;
        int code;
        cJSON *req = rsd_msg_parse(line, len, &code);
        if (!req) {
                client_send_error(c, NULL, RSD_RPC_PARSE_ERROR, "parse error: the line is not valid JSON");
                return 0;
        }
        int w = expect_attachments(c, req);
        if (w < 0) {
                log_warning("client %u: a request with a malformed \"attachments\" list; closing the connection",
                            c->id);
                client_send_error(c, cJSON_GetObjectItemCaseSensitive(req, "id"), RSD_RPC_INVALID_REQUEST,
                                  "\"attachments\" must be a list of at most " RSD_REQUEST_ATTACH_COUNT_MAX_TEXT
                                  " objects with a name and an integer nbytes");
                cJSON_Delete(req);
                c->close_after_write = true;
                if (c->reading)
                        uv_read_stop((uv_stream_t *)&c->pipe);
                c->reading = false;
                if (c->queued == 0)
                        client_close(c);
                return -ECONNRESET;
        }
        if (w == 2)
                return 0;               /* on_raw dispatches it */
        if (w == 1)
                return on_raw(c, NULL, 0) < 0 ? -ECONNRESET : 0;
        handle_request(c, req);
        cJSON_Delete(req);
        /* A handler may have closed the client, or it may now be over its high-water mark:
         * then the rest of this read waits (backpressure holds within one read, too). */
        if (c->closing)
                return -ECONNRESET;
        return c->queued > c->server->cfg.client_queue_limit / 2 ? RSD_LINE_PAUSE : 0;
}

static void on_alloc(uv_handle_t *h, size_t suggested, uv_buf_t *buf) {
        rsd_client *c = (rsd_client *)h;
        buf->base = c->readbuf;
        buf->len = READ_CHUNK;
}

static void client_feed_result(rsd_client *c, int r) {
        if (r == -E2BIG) {
                char msg[128];
                snprintf(msg, sizeof(msg), "request too large: a line may hold at most %zu bytes",
                         c->reader.max_line);
                log_warning("client %u: %s; closing the connection", c->id, msg);
                c->close_after_write = true;   /* first: the write must not restart reading */
                if (c->reading)
                        uv_read_stop((uv_stream_t *)&c->pipe);
                c->reading = false;
                client_send_error(c, NULL, RSD_RPC_TOO_LARGE, msg);
                if (c->queued == 0)
                        client_close(c);
        } else if (r == RSD_LINE_PAUSE) {
                client_pause_or_resume(c);
        } else if (r < 0 && r != -ECONNRESET) {
                log_warning_errno(r, "client %u: %m; closing the connection", c->id);
                client_close(c);
        }
}

static void on_read(uv_stream_t *st, ssize_t nread, const uv_buf_t *buf) {
        rsd_client *c = (rsd_client *)st;
        if (nread < 0) {
                if (nread != UV_EOF)
                        log_debug("client %u: read failed: %s", c->id, uv_strerror((int)nread));
                client_close(c);
                return;
        }
        if (nread == 0 || c->closing)
                return;
        client_feed_result(c, rsd_line_reader_feed(&c->reader, buf->base, (size_t)nread, on_line, on_raw, c));
}

/* Backpressure: stop reading requests while the output queue is above half the limit;
 * go on (with the lines already read, then the socket) once it has drained to a quarter. */
static void client_pause_or_resume(rsd_client *c) {
        if (c->closing || c->close_after_write || c->resuming)
                return;
        size_t high = c->server->cfg.client_queue_limit / 2;
        if (c->queued > high) {
                if (c->reading)
                        uv_read_stop((uv_stream_t *)&c->pipe);
                c->reading = false;
                return;
        }
        if (c->reading || c->queued > high / 2)
                return;
        if (rsd_line_reader_paused(&c->reader)) {
                c->resuming = true;
                int k = rsd_line_reader_resume(&c->reader, on_line, on_raw, c);
                c->resuming = false;
                if (k != 0) {
                        /* paused again: the next completed write comes back here */
                        client_feed_result(c, k);
                        return;
                }
                if (c->closing || c->close_after_write || c->queued > high / 2)
                        return;
        }
        if (uv_read_start((uv_stream_t *)&c->pipe, on_alloc, on_read) == 0)
                c->reading = true;
}

static void on_connection(uv_stream_t *listener, int status) {
        rsd_server *s = listener->data;
        if (status < 0) {
                log_warning("accept failed: %s", uv_strerror(status));
                return;
        }
        rsd_client *c = calloc(1, sizeof(*c));
        if (!c || !(c->readbuf = malloc(READ_CHUNK))) {
                free(c);
                log_error("accept: out of memory");
                return;
        }
        c->server = s;
        c->id = ++s->next_id;
        rsd_line_reader_init(&c->reader, s->cfg.max_line);
        uv_pipe_init(s->loop, &c->pipe, 0);
        c->next = s->clients;
        if (s->clients)
                s->clients->prev = c;
        s->clients = c;
        s->n_clients++;
        if (uv_accept(listener, (uv_stream_t *)&c->pipe) < 0) {
                client_close(c);
                return;
        }
        if (s->n_clients > s->cfg.max_clients) {
                log_warning("connection limit (%d) reached; refusing a client", s->cfg.max_clients);
                c->close_after_write = true;   /* first: the write must not start reading */
                client_send_error(c, NULL, RSD_RPC_TOO_MANY_CLIENTS, "too many clients are connected");
                return;
        }
        log_debug("client %u: connected", c->id);
        if (uv_read_start((uv_stream_t *)&c->pipe, on_alloc, on_read) == 0)
                c->reading = true;
        else
                client_close(c);
}

/* ---- server ---- */

int rsd_server_new(uv_loop_t *loop, const rsd_server_config *cfg, rsd_server **ret) {
        rsd_server *s = calloc(1, sizeof(*s));
        if (!s)
                return -ENOMEM;
        s->loop = loop;
        s->cfg = *cfg;
        if (!s->cfg.max_line)
                s->cfg.max_line = RSD_LINE_MAX_DEFAULT;
        if (!s->cfg.client_queue_limit)
                s->cfg.client_queue_limit = 64u << 20;
        if (s->cfg.max_clients <= 0)
                s->cfg.max_clients = 64;
        *ret = s;
        return 0;
}

static int start_listening(rsd_server *s) {
        s->listener.data = s;
        int r = uv_listen((uv_stream_t *)&s->listener, 64, on_connection);
        if (r < 0)
                return r;
        s->listening = true;
        return 0;
}

/* A socket file that nobody answers on is left from a crash: remove it. */
static int remove_stale_socket(const char *path) {
        struct stat st;
        if (lstat(path, &st) < 0)
                return errno == ENOENT ? 0 : -errno;
        if (!S_ISSOCK(st.st_mode))
                return -EEXIST;
        int fd = socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
        if (fd < 0)
                return -errno;
        struct sockaddr_un sa = {.sun_family = AF_UNIX};
        snprintf(sa.sun_path, sizeof(sa.sun_path), "%s", path);
        int k = connect(fd, (struct sockaddr *)&sa, sizeof(sa));
        close(fd);
        if (k == 0)
                return -EADDRINUSE;
        if (unlink(path) < 0 && errno != ENOENT)
                return -errno;
        return 0;
}

int rsd_server_listen_path(rsd_server *s, const char *path) {
        if (strlen(path) >= sizeof(((struct sockaddr_un *)0)->sun_path))
                return -ENAMETOOLONG;
        int r = remove_stale_socket(path);
        if (r < 0)
                return r;
        r = uv_pipe_init(s->loop, &s->listener, 0);
        if (r < 0)
                return r;
        s->listener_open = true;
        /* Bind with the final mode already in place: no window with a wider one. */
        mode_t old = umask(0117);
        r = uv_pipe_bind(&s->listener, path);
        umask(old);
        if (r < 0)
                return r;
        if (chmod(path, 0660) < 0)
                return -errno;
        snprintf(s->desc, sizeof(s->desc), "%s", path);
        return start_listening(s);
}

int rsd_server_listen_fd(rsd_server *s, int fd) {
        int r = uv_pipe_init(s->loop, &s->listener, 0);
        if (r < 0)
                return r;
        s->listener_open = true;
        r = uv_pipe_open(&s->listener, fd);
        if (r < 0)
                return r;
        char name[200];
        size_t n = sizeof(name);
        if (uv_pipe_getsockname(&s->listener, name, &n) == 0 && n > 0 && n < sizeof(name)) {
                name[n] = 0;
                snprintf(s->desc, sizeof(s->desc), "%s", name);
        } else
                snprintf(s->desc, sizeof(s->desc), "(socket activation, fd %d)", fd);
        return start_listening(s);
}

static void on_listener_close(uv_handle_t *h) {
        rsd_server *s = h->data;
        s->listener_open = false;   /* set before the check below */
        if (s->closed && !s->clients)
                free(s);
}

void rsd_server_stop_listening(rsd_server *s) {
        if (s->listener_open && !uv_is_closing((uv_handle_t *)&s->listener)) {
                s->listener.data = s;
                uv_close((uv_handle_t *)&s->listener, on_listener_close);
        }
        s->listening = false;
}

void rsd_server_close(rsd_server *s) {
        if (!s || s->closed)
                return;
        s->closed = true;
        rsd_server_stop_listening(s);
        bool waiting = s->listener_open || s->clients;
        for (rsd_client *c = s->clients; c; c = c->next)
                client_close(c);
        /* Otherwise the last close callback frees it: they touch the server. */
        if (!waiting)
                free(s);
}

void rsd_server_broadcast(rsd_server *s, unsigned topic, const cJSON *msg) {
        size_t len;
        char *line = NULL;
        for (rsd_client *c = s->clients, *next; c; c = next) {
                next = c->next;
                if (!(c->topics & topic) || c->closing)
                        continue;
                if (!line && !(line = rsd_msg_print_line(msg, &len)))
                        return;
                char *copy = malloc(len);
                if (!copy)
                        break;
                memcpy(copy, line, len);
                client_write(c, copy, len, NULL, 0, true);
        }
        free(line);
}

int rsd_server_client_count(rsd_server *s) { return s->n_clients; }
const char *rsd_server_socket_desc(rsd_server *s) { return s->desc; }
void rsd_client_set_topics(rsd_client *c, unsigned topics) { c->topics = topics; }
unsigned rsd_client_id(rsd_client *c) { return c->id; }
