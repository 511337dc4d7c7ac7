/* A blocking JSON-RPC client for rsdd: one connection, one call in flight at a time,
 * notifications queued in arrival order while a call waits for its response.
 *
 * The socket is non-blocking and every wait goes through poll() (or ppoll() with a signal
 * mask, so that a caller blocking SIGINT can be woken by it without races). */
#pragma once
#include <cJSON.h>
#include <signal.h>
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "proto/framing.h"
#include "proto/message.h"

/* Limits on what the daemon may make us allocate. */
#define RPC_LINE_MAX        (64u << 20)   /* one JSON line */
#define RPC_ATTACHMENTS_MAX 4096          /* attachments per response */
#define RPC_ATTACH_BYTES_MAX (1ull << 30) /* attachment bytes per response */

/* rpc_call() result when the daemon answered with an error object (see rpc_client.err_*). */
#define RPC_ERR_DAEMON 1

typedef struct rpc_msg {
        struct rpc_msg *next;
        cJSON *json;            /* the whole message */
        /* Responses */
        const cJSON *result;    /* "result", or NULL */
        const cJSON *error;     /* "error", or NULL */
        /* Notifications */
        const char *method;     /* NULL for responses */
        const cJSON *params;
        /* Attachments of a result, data pointing into .data, in the order of the array. */
        rsd_attachment *atts;
        size_t n_atts;
        char *data;
        uint64_t n_data, got;
} rpc_msg;

typedef struct rpc_client {
        int fd;
        char *path;
        rsd_line_reader reader;
        char *rbuf;
        size_t rbuf_size;
        int64_t next_id;
        int64_t waiting_id;         /* id of the call in flight, 0 if none */
        uint64_t timeout_usec;      /* per call; 0 = no timeout */

        rpc_msg *pending;           /* response whose attachments are still arriving */
        rpc_msg *response;          /* the response to waiting_id, once complete */
        rpc_msg *queue_head, **queue_tail;   /* notifications not yet consumed */
        int feed_error;             /* set by the reader callbacks */

        /* When set, waits use ppoll() with this mask (the caller blocks the signals it
         * handles everywhere else). */
        const sigset_t *wait_mask;

        /* The last failure, for messages: */
        char errmsg[512];           /* transport or protocol error */
        int err_code;               /* the daemon's error code, message and name */
        char *err_message;
        char *err_name;
} rpc_client;

/* Connects to path, waiting at most timeout_usec (0 = forever) if the listen queue is full.
 * Returns -errno; on success *ret is a new client. */
int rpc_connect(const char *path, uint64_t timeout_usec, rpc_client **ret);
rpc_client *rpc_client_free(rpc_client *c);

/* Sends method(params) (params taken, may be NULL) and waits for the response, queueing
 * notifications that arrive meanwhile. Returns 0 and *ret (free with rpc_msg_free), or
 * RPC_ERR_DAEMON (err_code/err_message set), or -errno with errmsg set: -ETIMEDOUT,
 * -ECONNRESET (connection closed), -EBADMSG (protocol error), ... */
int rpc_call(rpc_client *c, const char *method, cJSON *params, rpc_msg **ret);

/* Returns the next notification, reading as needed without timeout. Returns 0 and *ret,
 * -EINTR when a signal arrived and interruptible is set (only with wait_mask), or -errno
 * (connection closed, protocol error) with errmsg set. */
int rpc_next_notification(rpc_client *c, bool interruptible, rpc_msg **ret);

rpc_msg *rpc_msg_free(rpc_msg *m);
