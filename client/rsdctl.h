/* Shared state and helpers of rsdctl's verbs (rsdctl.c: options, verb table, help and the
 * small verbs; scene.c: the scene verbs; job.c: background jobs and waiting for them). */
#pragma once
#include <cJSON.h>
#include <errno.h>
#include <signal.h>
#include <stdbool.h>
#include <stdint.h>

#include "client/progress.h"
#include "client/rpc.h"

#define _unused_ __attribute__((unused))

/* Exit statuses, documented in --help. */
enum {
        EXIT_OK = 0,
        EXIT_DAEMON = 1,     /* the daemon reported an error, a recording or a job failed */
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
extern const char *arg_format;                              /* scene import */
extern bool arg_all;                                        /* scene process */
extern double arg_motion_threshold, arg_motion_max_fraction; /* NAN: not given */
extern int64_t arg_min_kept, arg_close_diameter, arg_max_frames; /* -1: not given */
extern int64_t arg_frame;                                   /* scene render; -1: not given */
extern bool arg_show_frames;                                /* scene show --frames */
extern bool arg_no_noise, arg_noise_png;                    /* scene export */
extern const char *arg_job_state;                           /* job list */
extern const char *arg_camera, *arg_effects, *arg_candidates; /* model */
extern const char *arg_params;                              /* model create: "name=value,..." */
extern const char *arg_gt;                                  /* model fit: "proxy" or "truth" */
extern const char *arg_scenes, *arg_val_scenes;             /* model: "ID,ID,..." */
extern int64_t arg_size, arg_epochs, arg_patience, arg_batch, arg_seed;  /* train; -1: not given */
extern const char *arg_kind, *arg_variant, *arg_name, *arg_config;
extern int64_t arg_samples, arg_max_pixels;    /* model; -1: not given */
extern int64_t arg_max_rounds;                 /* model improve; -1: not given */
extern const char *arg_generator, *arg_out, *arg_files_format; /* augment run */
extern int64_t arg_per_scene;                  /* augment run; -1: not given */
extern bool arg_follow;                        /* job log */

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
int oom(void);      /* "out of memory" on stderr; returns EXIT_CONNECT */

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
int verb_scene_import(int argc, char **argv);
int verb_scene_list(int argc, char **argv);
int verb_scene_show(int argc, char **argv);
int verb_scene_process(int argc, char **argv);
int verb_scene_render(int argc, char **argv);
int verb_scene_delete(int argc, char **argv);
int verb_scene_cancel(int argc, char **argv);
int verb_scene_export(int argc, char **argv);

/* The export layout's files (scene.c; scene export and augment run write them). */
/* An attachment name is a relative path of [a-z0-9_.] components, none "." or "..". */
bool export_name_valid(const char *s);
/* DIR/name atomically, making name's directories; prints why not on stderr. */
int export_write_file(const char *dir, const char *name, const void *data, size_t len);
/* The .npy file of an attachment named *.npy: as it is when it is one (*ret NULL), else a raw
 * array with a .npy 1.0 header in front (*ret malloc'd). -EBADMSG when neither. */
int export_npy_file(const cJSON *meta, const rsd_attachment *a, char **ret, size_t *ret_len);

/* One attachment of an export-layout answer written under dir (its name checked, a raw
 * .npy array given its header); adds its size to *bytes. An exit status, after a message
 * (the progress line cleared first). */
int export_write_attachment(progress *p, const char *dir, const cJSON *meta, const rsd_attachment *a,
                            uint64_t *bytes);

/* "1,2,3" as a JSON array of scene ids; NULL after a usage error (*ret its exit status). */
cJSON *parse_id_list(const char *verb, const char *opt, const char *s, int *ret);

/* Verbs of augment.c */
int verb_augment_run(int argc, char **argv);

/* Verbs of model.c */
int verb_model_effects(int argc, char **argv);
int verb_model_create(int argc, char **argv);
int verb_model_list(int argc, char **argv);
int verb_model_show(int argc, char **argv);
int verb_model_delete(int argc, char **argv);
int verb_model_add_effect(int argc, char **argv);
int verb_model_remove_effect(int argc, char **argv);
int verb_model_history(int argc, char **argv);
int verb_model_fit(int argc, char **argv);
int verb_model_compare(int argc, char **argv);
int verb_model_diagnose(int argc, char **argv);
int verb_model_improve(int argc, char **argv);
int verb_model_report(int argc, char **argv);
int verb_train_start(int argc, char **argv);
int verb_model_export(int argc, char **argv);

/* Connects and, unless --no-wait, subscribes to job events with Ctrl-C trapped to cancel. */
int connect_for_job(rpc_client **ret);
/* Progress notes on stderr are wanted. */
bool notes_enabled(void);

/* Verbs of job.c */
int verb_job_list(int argc, char **argv);
int verb_job_show(int argc, char **argv);
int verb_job_cancel(int argc, char **argv);
int verb_job_wait(int argc, char **argv);
int verb_job_log(int argc, char **argv);

/* Shows a scene (scene.get result) as "key: value" lines, its consolidation (when
 * processed) as a section of its own; the per-frame records only as a count. */
void print_scene(const cJSON *scene);
/* "key: value" lines of an object's members, nested objects flattened ("camera.model"). */
void print_fields(const cJSON *o, const char *prefix);
/* The scenes of a process job's result ({"scenes":[{scene_id, state, kept, rejected,
 * gt_fill}]}) as a table. Returns 0 or -ENOMEM. */
int print_process_table(const cJSON *result);

/* ---- jobs (job.c) ---- */

/* events.subscribe to one topic; returns the exit status. */
int subscribe_topic(rpc_client *c, const char *topic);

/* How wait_job() reacts to Ctrl-C (after trap_signals()): cancel the job once and keep
 * waiting for its end (scene import, scene process), or stop waiting (job wait). */
typedef enum job_sigint {
        JOB_SIGINT_CANCEL,
        JOB_SIGINT_STOP,
} job_sigint;

/* Waits until job id ends, drawing a progress bar from its job.progress events. The caller
 * subscribed to "job" events before creating the job or before checking that it had not
 * ended. Returns EXIT_OK with *ret the params of the final job.state ({job_id, kind, state,
 * error, result}; state done, failed or cancelled), or the exit status of a failure
 * (reported on stderr). title: "import job 3". */
int wait_job(rpc_client *c, int64_t id, const char *title, job_sigint on_sigint, cJSON **ret);
/* Calls a method that queues a job (params taken). Returns an exit status; *ret_job is the
 * job to wait for, or 0 when there is none to wait for (--no-wait: printed already). */
int start_job(rpc_client *c, const char *method, cJSON *params, rpc_msg **ret_m, int64_t *ret_job);
/* Asks the daemon to cancel what rsdctl waits for: method "scene.cancel" or "job.cancel",
 * noun "scene" or "job" for messages. Returns 0 to keep waiting, or an exit status. */
int send_cancel_request(rpc_client *c, progress *p, const char *method, const char *noun, int64_t id);
/* Reports a job that did not end done ("rsdctl: import failed: ERROR") from its final
 * job.state params; returns EXIT_DAEMON. what: "import". */
int job_not_done(const cJSON *final, const char *what);

/* One line about a job's result: "scene 8, 2 frames 640x480 (bag)". buf is returned. */
char *job_result_summary(const cJSON *result, char *buf, size_t n);
