/* rsd JSON-RPC error codes: the standard ones and rsd's own, in one place.
 * Documented in proto/PROTOCOL.md ("Errors"); keep the two in step. */
#pragma once

enum rsd_rpc_error {
        /* JSON-RPC 2.0 */
        RSD_RPC_PARSE_ERROR      = -32700,
        RSD_RPC_INVALID_REQUEST  = -32600,
        RSD_RPC_METHOD_NOT_FOUND = -32601,
        RSD_RPC_INVALID_PARAMS   = -32602,
        RSD_RPC_INTERNAL_ERROR   = -32603,

        /* rsd, -32000..-32099 */
        RSD_RPC_NOT_FOUND        = -32001, /* no such scene, device, ... */
        RSD_RPC_BUSY             = -32002, /* the camera is recording already */
        RSD_RPC_NO_CAMERA        = -32003, /* no camera attached, or it went away */
        RSD_RPC_STORAGE          = -32004, /* the database failed (disk full, I/O error) */
        RSD_RPC_INVALID_STATE    = -32005, /* e.g. deleting a scene while it records */
        RSD_RPC_TOO_LARGE        = -32006, /* request line longer than the limit */
        RSD_RPC_UNSUPPORTED_MODE = -32007, /* the camera does not offer that mode */
        RSD_RPC_CANCELLED        = -32008, /* the activity was cancelled */
        RSD_RPC_SHUTTING_DOWN    = -32009, /* the daemon is stopping */
        RSD_RPC_TOO_MANY_CLIENTS = -32010, /* connection limit reached; the connection is closed */
};

/* A short stable name for a code ("not_found"), for logs and rsdctl --json. */
const char *rsd_rpc_error_name(int code);
