/* Shared state and helpers of rsdctl's verbs (rsdctl.c: options, verb table, help and the
 * small verbs; scene.c: the scene verbs). */
#pragma once
#include <cJSON.h>
#include <errno.h>
#include <signal.h>
#include <stdbool.h>
#include <stdint.h>

#include "client/rpc.h"

#define _unused_ __attribute__((unused))

/* Exit statuses, documented in --help. */
enum {
        EXIT_OK = 0,
        EXIT_DAEMON = 1,     /* the daemon reported an error, or a recording failed */
        EXIT_CONNECT = 2,    /* cannot connect, connection lost, timeout, protocol error */
        EXIT_USAGE = 3,      /* bad usage; for "status": rsdd is not running */
};

typedef enum json_mode {
        JSON_OFF,
        JSON_PRETTY,
        JSON_SHORT,
        _JSON_MODE_MAX,
        _JSON_MODE_INVALID = -EINVAL,
} json_mode;

/* Global options. */
extern json_mode arg_json;
extern bool arg_legend;
extern bool arg_progress;
extern uint64_t arg_timeout_usec;

/* Verb options. */
extern int64_t arg_frames, arg_width, arg_height, arg_fps;   /* -1: not given */
extern const char *arg_label;
extern const char *arg_state;
extern bool arg_no_wait;

/* Connects to the daemon, or prints why not (naming the socket, suggesting how to start
 * rsdd) and returns the exit status: EXIT_CONNECT, or EXIT_USAGE for "status". */
int connect_daemon(rpc_client **ret, bool for_status);
const char *socket_path(void);

/* Reports a failed rpc_call() on stderr; returns the exit status for it. */
int call_failed(rpc_client *c, int r);
/* "rsdctl: <message>" plus a pointer to the verb's --help; returns EXIT_USAGE. */
int usage_error(const char *verb, const char *fmt, ...) __attribute__((format(printf, 2, 3)));
/* A scene id: a decimal integer 1..2^53. */
int parse_id(const char *s, int64_t *ret);

/* Prints v on stdout as --json asks (pretty or one line). */
void print_json(const cJSON *v);
/* v as pretty JSON with a trailing newline, malloc'd; NULL on OOM. */
char *json_format_pretty(const cJSON *v);

const char *json_str(const cJSON *o, const char *key);           /* NULL unless a string */
bool json_num(const cJSON *o, const char *key, double *ret);
int64_t json_int(const cJSON *o, const char *key, int64_t def);

/* Signals: handle sigs (SIGINT, ...) by counting them in got_signal; they stay blocked
 * except while waiting on the connection, so a wait can never miss one. A second signal
 * kills the process (by the signal), after writing second_signal_note to stderr. */
extern char second_signal_note[256];
extern volatile sig_atomic_t got_signal;
extern volatile sig_atomic_t last_signal;
void trap_signals(rpc_client *c, const int *sigs, size_t n);
/* Ends the process by the signal's default action (exit status 128+sig to the shell). */
_Noreturn void die_by_signal(int sig);

/* Verbs of scene.c */
int verb_scene_record(int argc, char **argv);
int verb_scene_list(int argc, char **argv);
int verb_scene_show(int argc, char **argv);
int verb_scene_delete(int argc, char **argv);
int verb_scene_cancel(int argc, char **argv);
int verb_scene_export(int argc, char **argv);

/* Shows a scene (scene.get result) as "key: value" lines. */
void print_scene(const cJSON *scene);
