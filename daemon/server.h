/* The Unix-socket JSON-RPC server: connections, line framing, bounded output queues.
 *
 * It validates the JSON-RPC envelope itself and hands well-formed requests to the
 * dispatch callback, which answers with rsd_client_reply(). Output is queued per
 * client: while a client's queue is above the high-water mark, its requests are not
 * read (backpressure); an event that would push the queue over the limit disconnects
 * the client, so a client that does not read can never grow the daemon's memory. */
#pragma once
#include <cJSON.h>
#include <stdbool.h>
#include <stddef.h>
#include <uv.h>

#include "proto/message.h"

typedef struct rsd_server rsd_server;
typedef struct rsd_client rsd_client;

enum {
        RSD_TOPIC_SCENE  = 1u << 0,
        RSD_TOPIC_CAMERA = 1u << 1,
        RSD_TOPIC_JOB    = 1u << 2,
        RSD_TOPIC_ALL    = (1u << 3) - 1,
};

/* A reply under construction. Attachment data listed in atts is owned (free()d). */
typedef struct rsd_deferred rsd_deferred;

/* What a request may carry after its line ("attachments" in its params, as a result's). */
#define RSD_REQUEST_ATTACH_MAX (512ull << 20)
#define RSD_REQUEST_ATTACH_MAX_TEXT "512 MiB"
#define RSD_REQUEST_ATTACH_COUNT_MAX 256
#define RSD_REQUEST_ATTACH_COUNT_MAX_TEXT "256"

typedef struct rsd_reply {
        cJSON *result;
        int error_code;              /* 0 = success */
        char error_message[512];
        rsd_attachment *atts;
        size_t n_atts, cap_atts;
        /* set by the server for rsd_reply_defer */
        rsd_client *client;
        const cJSON *id;
        bool deferred;
        /* the request's own attachments (their bytes followed its line); valid during the
         * handler: a handler that keeps one takes its data and sets it NULL */
        rsd_attachment *in_atts;
        size_t n_in_atts;
        /* rsd_reply_pass_fd: a descriptor that goes with the answer (SCM_RIGHTS) */
        bool with_fd;
        int fd;
} rsd_reply;

/* The answer carries fd to the client as SCM_RIGHTS (the server does not close it). Only
 * for an answer sent at once, on a connection with nothing else queued for output
 * (rsd_client_output_idle): the descriptor rides on the answer's first byte, which must not
 * wait behind a libuv write. */
void rsd_reply_pass_fd(rsd_reply *r, int fd);
bool rsd_client_output_idle(const rsd_client *c);

/* In a handler: the answer comes later (rsd_deferred_send), e.g. when data a client waits
 * for is ready; the loop goes on meanwhile. NULL for a notification (no id) or without
 * memory (answer now, then). The token holds the connection: it outlives a disconnect, and
 * sending on it after one does nothing. */
rsd_deferred *rsd_reply_defer(rsd_reply *r);
/* Sends the answer in r (result with attachments, or error) and frees the token and r's
 * contents. Loop thread. */
void rsd_deferred_send(rsd_deferred *t, rsd_reply *r);
/* Frees the token without an answer (shutdown). */
void rsd_deferred_drop(rsd_deferred *t);
bool rsd_deferred_client_gone(const rsd_deferred *t);

/* Takes ownership of data (malloc'd). */
int rsd_reply_attach(rsd_reply *r, const char *name, const char *dtype, const char *encoding,
                     int ndim, const int64_t *shape, void *data, size_t nbytes);
/* Sets an error; returns code so handlers can "return rsd_reply_error(...)". */
int rsd_reply_error(rsd_reply *r, int code, const char *fmt, ...) __attribute__((format(printf, 3, 4)));
void rsd_reply_done(rsd_reply *r);   /* frees whatever is left */

typedef void (*rsd_dispatch_cb)(rsd_client *c, const char *method, const cJSON *params,
                                rsd_reply *reply, void *user);

typedef struct rsd_server_config {
        size_t max_line;             /* request line limit */
        size_t client_queue_limit;   /* output bytes queued per client */
        int max_clients;
        rsd_dispatch_cb dispatch;
        void *user;
        /* called when a connection closes (it may own things, e.g. augmentation streams) */
        void (*client_closed)(rsd_client *c, void *user);
} rsd_server_config;

int rsd_server_new(uv_loop_t *loop, const rsd_server_config *cfg, rsd_server **ret);
/* Binds PATH with mode 0660, replacing a stale socket; -EADDRINUSE if a live one answers. */
int rsd_server_listen_path(rsd_server *s, const char *path);
int rsd_server_listen_fd(rsd_server *s, int fd);
/* Stops accepting; existing clients go on. */
void rsd_server_stop_listening(rsd_server *s);
/* Closes everything; safe to call once; the server is freed when its handles are closed. */
void rsd_server_close(rsd_server *s);

void rsd_server_broadcast(rsd_server *s, unsigned topic, const cJSON *msg);
int rsd_server_client_count(rsd_server *s);
const char *rsd_server_socket_desc(rsd_server *s);

void rsd_client_set_topics(rsd_client *c, unsigned topics);
unsigned rsd_client_id(rsd_client *c);
