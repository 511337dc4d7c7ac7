/* rsdctl: the command-line client of rsdd.
 *
 * One verb table drives dispatch, argument counts, --help (top level and per command) and
 * the completion data (--list-commands, COMMAND --list-options). Global options are
 * accepted before and after the command; each command adds its own. */
#include "client/rsdctl.h"

#include <getopt.h>
#include <inttypes.h>
#include <limits.h>
#include <langinfo.h>
#include <locale.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include "client/table.h"
#include "common/util.h"
#include "proto/errors.h"
#include "proto/message.h"

#ifndef RSD_VERSION
#define RSD_VERSION "unknown"
#endif

#define SYSTEM_SOCKET "/run/rsd/rsd.sock"

json_mode arg_json = JSON_OFF;
bool arg_legend = true;
bool arg_progress = true;
uint64_t arg_timeout_usec = 30 * 1000000ull;
int64_t arg_frames = -1, arg_width = -1, arg_height = -1, arg_fps = -1;
const char *arg_label = NULL;
const char *arg_state = NULL;
bool arg_no_wait = false;
const char *arg_format = NULL;
bool arg_all = false;
double arg_motion_threshold = NAN, arg_motion_max_fraction = NAN;
int64_t arg_min_kept = -1, arg_close_diameter = -1, arg_max_frames = -1;
int64_t arg_frame = -1;
bool arg_show_frames = false;
bool arg_no_noise = false, arg_noise_png = false;
const char *arg_job_state = NULL;
const char *arg_camera = NULL, *arg_effects = NULL, *arg_candidates = NULL, *arg_params = NULL, *arg_gt = NULL;
const char *arg_scenes = NULL, *arg_val_scenes = NULL;
int64_t arg_samples = -1, arg_max_pixels = -1;
int64_t arg_max_rounds = -1;
int64_t arg_size = -1, arg_epochs = -1, arg_patience = -1, arg_batch = -1, arg_seed = -1;
const char *arg_kind = NULL, *arg_variant = NULL, *arg_name = NULL, *arg_config = NULL;
const char *arg_generator = NULL, *arg_out = NULL, *arg_files_format = NULL;
int64_t arg_per_scene = -1;
static int arg_emitter = -1;                            /* device set: -1 not given */
static int64_t arg_laser_power = -1, arg_exposure = -1, arg_gain = -1;
bool arg_follow = false;

static const char *arg_socket = NULL;
static bool arg_help = false, arg_version = false, arg_list_commands = false, arg_list_options = false;

/* ---- helpers shared with scene.c ---- */

const char *socket_path(void) {
        static char buf[PATH_MAX];
        if (arg_socket)
                return arg_socket;
        const char *e = getenv("RSD_SOCKET");
        if (e && *e)
                return e;
        if (access(SYSTEM_SOCKET, F_OK) == 0)
                return SYSTEM_SOCKET;
        e = getenv("XDG_RUNTIME_DIR");
        if (e && *e && snprintf(buf, sizeof(buf), "%s/rsd.sock", e) < (int)sizeof(buf))
                return buf;
        return SYSTEM_SOCKET;
}

static void connect_hint(int r, const char *path) {
        switch (-r) {
        case ENOENT:
        case ECONNREFUSED:
                if (-r == ECONNREFUSED)
                        fprintf(stderr, "rsdctl: The socket exists but nobody accepts connections on it (stale socket).\n");
                fprintf(stderr,
                        "rsdctl: Start the system service with 'systemctl start rsdd.socket', or your own daemon\n"
                        "rsdctl: with 'rsdd --socket %s'; --socket and $RSD_SOCKET choose another socket.\n",
                        path);
                break;
        case EACCES:
        case EPERM:
                fprintf(stderr, "rsdctl: The system socket is for members of the group 'rsd' "
                                "(sudo usermod -aG rsd $USER, then log in again).\n");
                break;
        case ENAMETOOLONG:
                fprintf(stderr, "rsdctl: A Unix socket path has at most 107 bytes.\n");
                break;
        default:
                break;
        }
}

int connect_daemon(rpc_client **ret, bool for_status) {
        const char *path = socket_path();
        rpc_client *c = NULL;
        int r = rpc_connect(path, arg_timeout_usec, &c);
        if (r < 0) {
                if (for_status)
                        fprintf(stderr, "rsdctl: rsdd is not running (cannot connect to %s: %s)\n", path,
                                strerror(-r));
                else
                        fprintf(stderr, "rsdctl: cannot connect to rsdd at %s: %s\n", path, strerror(-r));
                connect_hint(r, path);
                return for_status ? EXIT_USAGE : EXIT_CONNECT;
        }
        c->timeout_usec = arg_timeout_usec;
        *ret = c;
        return EXIT_OK;
}

int call_failed(rpc_client *c, int r) {
        if (r == RPC_ERR_DAEMON) {
                fprintf(stderr, "rsdctl: %s\n", c->err_message);
                /* With --json, scripts get the error as an object on stdout too. */
                if (arg_json) {
                        cJSON *o = cJSON_CreateObject(), *e = cJSON_AddObjectToObject(o, "error");
                        cJSON_AddNumberToObject(e, "code", c->err_code);
                        cJSON_AddStringToObject(e, "message", c->err_message);
                        cJSON_AddStringToObject(e, "name", c->err_name);
                        if (e)
                                print_json(o);
                        cJSON_Delete(o);
                }
                return EXIT_DAEMON;
        }
        fprintf(stderr, "rsdctl: %s\n", c->errmsg[0] ? c->errmsg : strerror(-r));
        return EXIT_CONNECT;
}

int usage_error(const char *verb, const char *fmt, ...) {
        va_list ap;
        fputs("rsdctl: ", stderr);
        va_start(ap, fmt);
        vfprintf(stderr, fmt, ap);
        va_end(ap);
        fprintf(stderr, "\nTry 'rsdctl %s%s--help' for more information.\n", verb ? verb : "", verb ? " " : "");
        return EXIT_USAGE;
}

static int parse_int(const char *s, int64_t min, int64_t max, int64_t *ret) {
        if (!s || !*s || *s == ' ' || *s == '+')
                return -EINVAL;
        char *end;
        errno = 0;
        long long v = strtoll(s, &end, 10);
        if (errno || *end || v < min || v > max)
                return -EINVAL;
        *ret = v;
        return 0;
}

int parse_id(const char *s, int64_t *ret) {
        return parse_int(s, 1, (int64_t)1 << 53, ret);
}

int oom(void) {
        fprintf(stderr, "rsdctl: out of memory\n");
        return EXIT_CONNECT;
}

/* jq-style pretty printing, two spaces per level; scalars (and their escaping) by cJSON. */
static void print_json_pretty(FILE *f, const cJSON *v, int depth) {
        if ((cJSON_IsObject(v) || cJSON_IsArray(v)) && v->child) {
                bool obj = cJSON_IsObject(v);
                fputc(obj ? '{' : '[', f);
                const cJSON *it;
                cJSON_ArrayForEach(it, v) {
                        fprintf(f, "\n%*s", 2 * (depth + 1), "");
                        if (obj) {
                                cJSON *k = cJSON_CreateString(it->string ? it->string : "");
                                char *ks = k ? cJSON_PrintUnformatted(k) : NULL;
                                fprintf(f, "%s: ", ks ? ks : "\"\"");
                                free(ks);
                                cJSON_Delete(k);
                        }
                        print_json_pretty(f, it, depth + 1);
                        if (it->next)
                                fputc(',', f);
                }
                fprintf(f, "\n%*s%c", 2 * depth, "", obj ? '}' : ']');
                return;
        }
        char *s = cJSON_PrintUnformatted(v);
        fputs(s ? s : "null", f);
        free(s);
}

char *json_format_pretty(const cJSON *v) {
        char *buf = NULL;
        size_t len = 0;
        FILE *f = open_memstream(&buf, &len);
        if (!f)
                return NULL;
        print_json_pretty(f, v, 0);
        fputc('\n', f);
        if (fclose(f) != 0) {
                free(buf);
                return NULL;
        }
        return buf;
}

void print_json(const cJSON *v) {
        if (arg_json == JSON_SHORT) {
                char *s = cJSON_PrintUnformatted(v);
                if (!s) {
                        fprintf(stderr, "rsdctl: out of memory\n");
                        return;
                }
                fputs(s, stdout);
                fputc('\n', stdout);
                free(s);
        } else {
                print_json_pretty(stdout, v, 0);
                fputc('\n', stdout);
        }
}

const char *json_str(const cJSON *o, const char *key) {
        const cJSON *v = cJSON_GetObjectItemCaseSensitive(o, key);
        return cJSON_IsString(v) ? v->valuestring : NULL;
}

bool json_num(const cJSON *o, const char *key, double *ret) {
        const cJSON *v = cJSON_GetObjectItemCaseSensitive(o, key);
        if (!cJSON_IsNumber(v))
                return false;
        *ret = v->valuedouble;
        return true;
}

int64_t json_int(const cJSON *o, const char *key, int64_t def) {
        double d;
        if (!json_num(o, key, &d) || !isfinite(d) || fabs(d) > 9e15)
                return def;
        return (int64_t)d;
}

volatile sig_atomic_t got_signal = 0;
volatile sig_atomic_t last_signal = 0;
static sigset_t saved_mask;
static bool signals_trapped = false;

char second_signal_note[256] = "";

static void on_signal(int sig) {
        got_signal++;
        last_signal = sig;
        /* A second signal ends rsdctl at once, even inside a call that waits for a stuck
         * daemon: the default action, raised now, is taken when the handler returns (the
         * signal is blocked until then). Only async-signal-safe calls here. */
        if (got_signal >= 2) {
                if (second_signal_note[0]) {
                        ssize_t k = write(STDERR_FILENO, second_signal_note, strlen(second_signal_note));
                        (void) k;
                }
                struct sigaction sa = { .sa_handler = SIG_DFL };
                sigemptyset(&sa.sa_mask);
                sigaction(sig, &sa, NULL);
                raise(sig);
        }
}

void trap_signals(rpc_client *c, const int *sigs, size_t n) {
        struct sigaction sa = { .sa_handler = on_signal };   /* no SA_RESTART: wake ppoll */
        sigemptyset(&sa.sa_mask);
        sigset_t block;
        sigemptyset(&block);
        for (size_t i = 0; i < n; i++) {
                sigaction(sigs[i], &sa, NULL);
                sigaddset(&block, sigs[i]);
        }
        sigprocmask(SIG_BLOCK, &block, signals_trapped ? NULL : &saved_mask);
        signals_trapped = true;
        c->wait_mask = &saved_mask;
}

_Noreturn void die_by_signal(int sig) {
        fflush(stdout);
        fflush(stderr);
        signal(sig, SIG_DFL);
        raise(sig);        /* pending while blocked */
        sigset_t s;
        sigemptyset(&s);
        sigaddset(&s, sig);
        sigprocmask(SIG_UNBLOCK, &s, NULL);
        _exit(128 + sig);
}

/* ---- options and verbs ---- */

enum {
        ARG_VERSION = 0x100,
        ARG_SOCKET,
        ARG_JSON,
        ARG_NO_LEGEND,
        ARG_NO_PROGRESS,
        ARG_TIMEOUT,
        ARG_LIST_COMMANDS,
        ARG_LIST_OPTIONS,
        ARG_FRAMES,
        ARG_LABEL,
        ARG_WIDTH,
        ARG_HEIGHT,
        ARG_FPS,
        ARG_NO_WAIT,
        ARG_STATE,
        ARG_FORMAT,
        ARG_ALL,
        ARG_MOTION_THRESHOLD,
        ARG_MOTION_MAX_FRACTION,
        ARG_MIN_KEPT,
        ARG_CLOSE_DIAMETER,
        ARG_MAX_FRAMES,
        ARG_FRAME,
        ARG_SHOW_FRAMES,
        ARG_NO_NOISE,
        ARG_NOISE_PNG,
        ARG_JOB_STATE,
        ARG_CAMERA,
        ARG_EFFECTS,
        ARG_CANDIDATES,
        ARG_SCENES,
        ARG_VAL_SCENES,
        ARG_SAMPLES,
        ARG_MAX_PIXELS,
        ARG_PARAMS,
        ARG_GT,
        ARG_KIND,
        ARG_VARIANT,
        ARG_SIZE,
        ARG_EPOCHS,
        ARG_PATIENCE,
        ARG_NAME,
        ARG_BATCH,
        ARG_SEED,
        ARG_CONFIG,
        ARG_GENERATOR,
        ARG_PER_SCENE,
        ARG_OUT,
        ARG_FILES_FORMAT,
        ARG_FOLLOW,
        ARG_EMITTER,
        ARG_LASER_POWER,
        ARG_EXPOSURE,
        ARG_GAIN,
        ARG_MAX_ROUNDS,
};

typedef struct option_def {
        const char *name;
        int short_name;      /* 0: none */
        int has_arg;         /* no_argument, required_argument, optional_argument */
        int id;
        const char *metavar;
        const char *help;
} option_def;

static const option_def global_options[] = {
        { "help", 'h', no_argument, 'h', NULL, "Show this help (with a command: the command's help)" },
        { "version", 0, no_argument, ARG_VERSION, NULL, "Show the versions of rsdctl and of the daemon" },
        { "socket", 0, required_argument, ARG_SOCKET, "PATH", "Talk to the rsdd listening at PATH" },
        { "json", 0, optional_argument, ARG_JSON, "MODE",
          "Print the result as JSON: pretty (the default\nwith no MODE), short (one line) or off" },
        { "no-legend", 0, no_argument, ARG_NO_LEGEND, NULL, "Print tables without header and footer" },
        { "no-progress", 0, no_argument, ARG_NO_PROGRESS, NULL, "Do not report progress on stderr" },
        { "timeout", 0, required_argument, ARG_TIMEOUT, "SEC",
          "Wait at most SEC seconds for each answer of\nrsdd (default 30, 0 waits forever)" },
        { "list-commands", 0, no_argument, ARG_LIST_COMMANDS, NULL, "List the commands, one per line" },
        { "list-options", 0, no_argument, ARG_LIST_OPTIONS, NULL,
          "List the options (of COMMAND when given),\none per line" },
};

static const option_def record_options[] = {
        { "frames", 0, required_argument, ARG_FRAMES, "N", "Frames to store, 1..10000 (default 200)" },
        { "label", 0, required_argument, ARG_LABEL, "LABEL", "A label for the scene, up to 200 bytes" },
        { "width", 0, required_argument, ARG_WIDTH, "W", "Mode width in pixels" },
        { "height", 0, required_argument, ARG_HEIGHT, "H", "Mode height in pixels" },
        { "fps", 0, required_argument, ARG_FPS, "F", "Mode frame rate" },
        { "no-wait", 0, no_argument, ARG_NO_WAIT, NULL, "Print the scene id and return at once" },
};

static const option_def list_options[] = {
        { "label", 0, required_argument, ARG_LABEL, "LABEL", "Only scenes with exactly this label" },
        { "state", 0, required_argument, ARG_STATE, "STATE",
          "Only scenes in STATE: recording, complete,\nfailed or rejected" },
};

static const option_def import_options[] = {
        { "label", 0, required_argument, ARG_LABEL, "LABEL", "A label for the new scene, up to 200 bytes" },
        { "format", 0, required_argument, ARG_FORMAT, "FORMAT",
          "What PATH holds: auto (the default: decided\nby its content), export, thesis or bag" },
        { "no-wait", 0, no_argument, ARG_NO_WAIT, NULL, "Print the job id and return at once" },
};

static const option_def show_options[] = {
        { "frames", 0, no_argument, ARG_SHOW_FRAMES, NULL,
          "Also list every stored frame: index, time,\nmotion score and the consolidation's verdict" },
};

static const option_def process_options[] = {
        { "all", 0, no_argument, ARG_ALL, NULL, "Process every scene that is complete or\nrejected, in one job" },
        { "motion-threshold", 0, required_argument, ARG_MOTION_THRESHOLD, "X",
          "A pixel moved when its colour differs from\nthe colour median by X or more (mean over\n"
          "R, G, B; 0..255, default 102)" },
        { "motion-max-fraction", 0, required_argument, ARG_MOTION_MAX_FRACTION, "F",
          "Reject a frame when more than the fraction F\nof its pixels moved (0..1, default 0.0002)" },
        { "min-kept", 0, required_argument, ARG_MIN_KEPT, "N",
          "Reject the scene when it keeps at most N\nframes per 200 stored (default 50, scaled\n"
          "to the scene's frame count)" },
        { "close-diameter", 0, required_argument, ARG_CLOSE_DIAMETER, "D",
          "Diameter in pixels of the disk that closes\nthe median's holes to remove speckle\n"
          "(0..101, default 15)" },
        { "max-frames", 0, required_argument, ARG_MAX_FRAMES, "N",
          "Use only the first N stored frames (to study\nhow many frames a scene needs)" },
        { "no-wait", 0, no_argument, ARG_NO_WAIT, NULL, "Print the job id and return at once" },
};

static const option_def render_options[] = {
        { "frame", 0, required_argument, ARG_FRAME, "N",
          "The raw frame to show, by index (default:\nthe first kept frame)" },
};

static const option_def export_options[] = {
        { "no-noise", 0, no_argument, ARG_NO_NOISE, NULL,
          "Leave out the per-frame noise files of a\nprocessed scene (dropout/, residual/)" },
        { "noise-png", 0, no_argument, ARG_NOISE_PNG, NULL,
          "Also write the thesis's 8-bit noise images\nnoise/NNNNNN.png (lossy, about 78 mm a level)" },
};

static const option_def job_list_options[] = {
        { "state", 0, required_argument, ARG_JOB_STATE, "STATE",
          "Only jobs in STATE: queued, running, done,\nfailed or cancelled" },
};

static const option_def device_set_options[] = {
        { "emitter", 0, required_argument, ARG_EMITTER, "on|off", "The IR projector" },
        { "laser-power", 0, required_argument, ARG_LASER_POWER, "MW", "Its power in mW (D435: 0..360, steps of 30)" },
        { "exposure", 0, required_argument, ARG_EXPOSURE, "US", "Depth exposure in microseconds (1..200000)" },
        { "gain", 0, required_argument, ARG_GAIN, "G", "Depth gain (16..248)" },
};

static const option_def job_log_options[] = {
        { "follow", 'f', no_argument, ARG_FOLLOW, NULL,
          "Print lines as the job writes them, until it\nends; exit 0 if it is done, 1 otherwise" },
};

static const option_def model_create_options[] = {
        { "camera", 0, required_argument, ARG_CAMERA, "MODEL", "D435 (the default) or D415: the camera's\nparameter defaults and bounds" },
        { "effects", 0, required_argument, ARG_EFFECTS, "LIST",
          "Effect ids, comma-separated (default:\naxial_noise,invalid_band,occlusion_shadow,\nrandom_dropout; "
          "'rsdctl model effects' lists\nthem)" },
};

static const option_def model_effects_options[] = {
        { "camera", 0, required_argument, ARG_CAMERA, "MODEL", "Show the defaults and bounds of D435 (the\ndefault) or D415" },
};

#define MODEL_JOB_OPTIONS \
        { "samples", 0, required_argument, ARG_SAMPLES, "M", "Sampled frames per pixel for the CRPS score\n(2..256, default 16)" }, \
        { "no-wait", 0, no_argument, ARG_NO_WAIT, NULL, "Print the job id and return at once" }

static const option_def model_fit_options[] = {
        { "scenes", 0, required_argument, ARG_SCENES, "ID,...", "Fit and validate on these scenes (default:\nevery processed scene)" },
        { "label", 0, required_argument, ARG_LABEL, "LABEL", "Use the processed scenes with this label" },
        { "val-scenes", 0, required_argument, ARG_VAL_SCENES, "ID,...",
          "Hold out these scenes for validation (default:\n20% of the scenes, chosen by a hash of their\nids: "
          "the same scenes give the same split)" },
        { "max-pixels", 0, required_argument, ARG_MAX_PIXELS, "N",
          "Pixels per training scene the likelihood uses\n(a seeded random subset; default 40000)" },
        { "gt", 0, required_argument, ARG_GT, "proxy|truth",
          "Measure against the proxy ground truth (the\ndefault) or, for simulated recordings, the\n"
          "simulator's clean depth; compare and diagnose\nfollow the fit" },
        MODEL_JOB_OPTIONS,
};

static const option_def model_compare_options[] = {
        { "scenes", 0, required_argument, ARG_SCENES, "ID,...", "Score on these scenes (default: the version's\nheld-out scenes)" },
        { "label", 0, required_argument, ARG_LABEL, "LABEL", "Score on the processed scenes with this label" },
        MODEL_JOB_OPTIONS,
};

static const option_def train_start_options[] = {
        { "kind", 0, required_argument, ARG_KIND, "KIND", "What to train: vae (the one kind; required)" },
        { "variant", 0, required_argument, ARG_VARIANT, "V",
          "calibrated (default: per-pixel dropout\nprobability and noise, trained by likelihood)\nor thesis (the thesis's network and loss)" },
        { "scenes", 0, required_argument, ARG_SCENES, "ID,...", "Train and validate on these scenes (default:\nevery processed scene)" },
        { "label", 0, required_argument, ARG_LABEL, "LABEL", "Use the processed scenes with this label" },
        { "val-scenes", 0, required_argument, ARG_VAL_SCENES, "ID,...",
          "Hold out these scenes for validation (default:\n20% of the scenes, chosen by a hash of their\nids)" },
        { "name", 0, required_argument, ARG_NAME, "NAME", "The model's name (default vae-JOB)" },
        { "size", 0, required_argument, ARG_SIZE, "S",
          "Network input S x S, a multiple of 32 (default\n256, the thesis's; 64 trains ~16x faster)" },
        { "epochs", 0, required_argument, ARG_EPOCHS, "N", "At most N epochs (passes over every training\nframe; default 200)" },
        { "patience", 0, required_argument, ARG_PATIENCE, "N",
          "Stop after N epochs without a better validation\nloss (default 50, the thesis's)" },
        { "batch", 0, required_argument, ARG_BATCH, "N", "Frames per step (default 20, the thesis's)" },
        { "seed", 0, required_argument, ARG_SEED, "N", "Seed of the weights, order and noise (default 1)" },
        { "config", 0, required_argument, ARG_CONFIG, "JSON",
          "Network settings over the defaults, e.g.\n'{\"enc\":[16,32,64,128,128],\"z_dim\":32,\"beta\":0.5}'\n"
          "(keys: kernel z_dim enc up head lambda beta\nlr beta1 beta2 adam_eps bn_momentum bn_eps leak)" },
        { "gt", 0, required_argument, ARG_GT, "proxy|truth",
          "Residuals against the proxy ground truth (the\ndefault) or the simulator's clean depth" },
        MODEL_JOB_OPTIONS,
};

static const option_def model_diagnose_options[] = {
        { "candidates", 0, required_argument, ARG_CANDIDATES, "LIST",
          "Try only these effects (default: every\nphysical effect of the library the model lacks)" },
        { "max-pixels", 0, required_argument, ARG_MAX_PIXELS, "N", "Pixels per scene (default 40000)" },
        MODEL_JOB_OPTIONS,
};

static const option_def model_improve_options[] = {
        { "max-rounds", 0, required_argument, ARG_MAX_ROUNDS, "N",
          "At most N rounds of diagnose, add, refit\n(1..100, default 3)" },
        { "scenes", 0, required_argument, ARG_SCENES, "ID,...",
          "First fit (when the newest version is not\nfitted): on these scenes (default: every\nprocessed scene)" },
        { "label", 0, required_argument, ARG_LABEL, "LABEL", "First fit: on the processed scenes with this\nlabel" },
        { "val-scenes", 0, required_argument, ARG_VAL_SCENES, "ID,...",
          "First fit: hold out these scenes (default:\n20% of the scenes, chosen by a hash of their\nids)" },
        { "gt", 0, required_argument, ARG_GT, "proxy|truth",
          "First fit: against the proxy ground truth (the\ndefault) or the simulator's clean depth" },
        { "max-pixels", 0, required_argument, ARG_MAX_PIXELS, "N",
          "Pixels per training scene of the fits and the\ndiagnoses (default: as the version started\nfrom was fitted; 40000)" },
        { "candidates", 0, required_argument, ARG_CANDIDATES, "LIST",
          "Diagnose only these effects (default: every\nphysical effect of the library the model lacks)" },
        { "samples", 0, required_argument, ARG_SAMPLES, "M", "Sampled frames per pixel for the CRPS\n(2..256, default 16)" },
};

static const option_def augment_run_options[] = {
        { "generator", 0, required_argument, ARG_GENERATOR, "NAME",
          "The generator: a model (NAME or NAME@VERSION,\nphysical or vae) or naive (random dropout and\n"
          "Gaussian noise at D435 defaults); required" },
        { "scenes", 0, required_argument, ARG_SCENES, "ID,...", "Source scenes (default: every processed scene)" },
        { "label", 0, required_argument, ARG_LABEL, "LABEL", "Use the processed scenes with this label" },
        { "per-scene", 0, required_argument, ARG_PER_SCENE, "N", "Synthetic frames per scene, 1..1000000 (required)" },
        { "out", 0, required_argument, ARG_OUT, "DIR", "Write them under DIR (required)" },
        { "format", 0, required_argument, ARG_FILES_FORMAT, "png|npy",
          "Noisy depth as 16-bit PNG in the scene's depth\nunit (default) or as float32 metres in .npy" },
        { "seed", 0, required_argument, ARG_SEED, "N", "Seed (default 1): the same seed gives the same\nfiles" },
        { "width", 0, required_argument, ARG_WIDTH, "W", "Output width (with --height; default the\nscenes' own)" },
        { "height", 0, required_argument, ARG_HEIGHT, "H", "Output height" },
        { "gt", 0, required_argument, ARG_GT, "proxy|truth",
          "Add the noise to the proxy ground truth (the\ndefault) or the simulator's clean depth" },
        { "batch", 0, required_argument, ARG_BATCH, "N", "Frames per transfer, 1..64 (default 8)" },
};

static int verb_status(int argc, char **argv);
static int verb_device_list(int argc, char **argv);
static int verb_device_info(int argc, char **argv);
static int verb_device_set(int argc, char **argv);
static int verb_monitor(int argc, char **argv);
static int verb_help(int argc, char **argv);

typedef struct verb {
        const char *name;            /* "scene record" */
        unsigned min_args, max_args; /* positional arguments */
        int (*run)(int argc, char **argv);
        const char *args;            /* their synopsis, "ID DIR" */
        const char *summary;
        const char *description;
        const option_def *options;
        size_t n_options;
} verb;

#define OPTIONS(o) .options = (o), .n_options = RSD_ARRAY_SIZE(o)

static const verb verbs[] = {
        {
                .name = "status", .run = verb_status, .min_args = 0, .max_args = 0,
                .args = "",
                .summary = "Show the daemon's state, camera and scene counts",
                .description =
                        "Shows the daemon's version and protocol, its uptime, database and socket, the camera's\n"
                        "state, model and serial, scene counts by state and the recording in progress.\n"
                        "Exits with status 3 when rsdd is not running.\n",
        },
        {
                .name = "device list", .run = verb_device_list, .min_args = 0, .max_args = 0,
                .args = "",
                .summary = "List the cameras rsdd knows",
                .description =
                        "Lists the cameras with serial, model, driver, port and whether each is attached and\n"
                        "streaming.\n",
        },
        {
                .name = "device info", .run = verb_device_info, .min_args = 0, .max_args = 1,
                .args = "[SERIAL]",
                .summary = "Show a camera's modes, intrinsics and controls",
                .description =
                        "Shows everything known about the camera with serial SERIAL (default: the daemon's\n"
                        "camera): firmware, driver and USB port, baseline and depth scale, the modes it offers\n"
                        "with the intrinsics of each resolution, and the controls in effect.\n",
        },
        {
                .name = "device set", .run = verb_device_set, .min_args = 0, .max_args = 0,
                .args = "",
                .summary = "Set the camera's emitter, laser power, exposure or gain",
                .description =
                        "Sets the controls given, between recordings (a scene records the setting it was made\n"
                        "with: 'scene show'), and prints the controls then in effect. The simulator keeps and\n"
                        "records them but its noise does not follow them.\n",
                OPTIONS(device_set_options),
        },
        {
                .name = "scene record", .run = verb_scene_record, .min_args = 0, .max_args = 0,
                .args = "",
                .summary = "Record a scene and wait until it is stored",
                .description =
                        "Records a static scene: the camera stores --frames frames in the given mode (fields\n"
                        "not given come from the camera's default mode). rsdctl waits until the scene is\n"
                        "complete or failed, showing progress on stderr (a bar on a terminal, a line every\n"
                        "10% otherwise), then shows the scene as 'scene show' does. Ctrl-C cancels the\n"
                        "recording (a second Ctrl-C stops waiting). Exits with status 1 when the scene\n"
                        "ends failed, the reason on stderr. With --no-wait, prints the new scene's id\n"
                        "and returns while the daemon records.\n",
                OPTIONS(record_options),
        },
        {
                .name = "scene import", .run = verb_scene_import, .min_args = 1, .max_args = 1,
                .args = "PATH",
                .summary = "Import a recording (export, thesis, .bag) as a scene",
                .description =
                        "Imports an existing recording as a new scene. rsdd reads PATH itself, in the\n"
                        "background (a job), so PATH must be readable by the daemon's user: the system\n"
                        "service runs as the user 'rsd' and sees home directories read-only. rsdctl makes\n"
                        "PATH absolute before sending it.\n"
                        "\n"
                        "PATH is a directory in the export layout (camera.json, color/NNNNNN.png,\n"
                        "depth/NNNNNN.png: what 'rsdctl scene export' writes), a directory in the thesis\n"
                        "layout (depths/raw_NNNN.npy or depths/depth_NNNN.npy, uint16 millimetres, and\n"
                        "images/color_NNNN.jpg; the intrinsics are D435 defaults), or a RealSense .bag\n"
                        "file (ROS bag 2.0 as the RealSense Viewer records it; its colour is resampled to\n"
                        "the depth grid). --format names the layout instead of letting rsdd decide by\n"
                        "the content.\n"
                        "\n"
                        "rsdctl waits for the import, showing its progress on stderr, then shows the new\n"
                        "scene as 'scene show' does. Ctrl-C cancels the import (a second Ctrl-C stops\n"
                        "waiting); a cancelled or failed import leaves nothing in the database. Exits\n"
                        "with status 1 when the import fails, with rsdd's reason on stderr (it names the\n"
                        "file and the problem). With --no-wait, prints the job's id and returns at once\n"
                        "('rsdctl job wait ID' waits for it later).\n",
                OPTIONS(import_options),
        },
        {
                .name = "scene list", .run = verb_scene_list, .min_args = 0, .max_args = 0,
                .args = "",
                .summary = "List scenes, newest first",
                .description =
                        "Lists the scenes (id, label, state, creation time, frames, mode, camera), newest\n"
                        "first, optionally only those with a label or in a state.\n",
                OPTIONS(list_options),
        },
        {
                .name = "scene show", .run = verb_scene_show, .min_args = 1, .max_args = 1,
                .args = "ID",
                .summary = "Show a scene's details and its consolidation",
                .description =
                        "Shows the fields of scene ID as 'key: value' lines; nested objects are flattened\n"
                        "('camera.model: D435').\n"
                        "\n"
                        "A processed scene gets a section 'Consolidation': the frames kept and rejected,\n"
                        "per reason with the indices of the rejected frames as ranges (20-24,60-63); the\n"
                        "fill rates (the fraction of the image with depth) of the raw frames on average,\n"
                        "of their median and of the final proxy ground truth; the holes left in the\n"
                        "ground truth; how many of its pixels were measured and how many filled; the RMS\n"
                        "of the kept frames' noise against it; the parameters used and the time each\n"
                        "stage took.\n"
                        "\n"
                        "The per-frame records (index, timestamp, motion score, whether the frame was\n"
                        "rejected and why) are listed with --frames only. With --json, the scene is\n"
                        "printed as rsdd sends it, the per-frame records included.\n",
                OPTIONS(show_options),
        },
        {
                .name = "scene process", .run = verb_scene_process, .min_args = 0, .max_args = 1,
                .args = "ID|--all",
                .summary = "Consolidate scenes into proxy ground truth",
                .description =
                        "Consolidates scene ID, or with --all every scene that is complete or rejected,\n"
                        "into a proxy ground truth, in the background (one job for all of them). Frames\n"
                        "in which something moved or the lighting changed are rejected by comparing their\n"
                        "colour with the per-pixel colour median; a scene that keeps too few frames is\n"
                        "rejected; the per-pixel median of the kept frames' depth has its speckle removed\n"
                        "by a closing and its holes filled by a cross-bilateral filter guided by the\n"
                        "colour median; then the noise of every kept frame against the result is\n"
                        "computed. Processing a scene again replaces its earlier result. The options\n"
                        "override the consolidation's defaults.\n"
                        "\n"
                        "rsdctl waits for the job, showing its progress on stderr, then prints a table of\n"
                        "the processed scenes: id, the state each ended in (complete, or rejected when\n"
                        "it kept too few frames: a result, not an error), the frames kept and rejected\n"
                        "and the fill rate of the ground truth; 'rsdctl scene show ID' has the details.\n"
                        "With --json, prints the job's result, {\"scenes\": [{\"scene_id\", \"state\",\n"
                        "\"kept\", \"rejected\", \"gt_fill\"}]}. Ctrl-C cancels the job, leaving the\n"
                        "database as it was (a second Ctrl-C stops waiting). Exits with status 1 when\n"
                        "the job fails or is cancelled. With --no-wait, prints the job's id and returns\n"
                        "at once.\n",
                OPTIONS(process_options),
        },
        {
                .name = "scene render", .run = verb_scene_render, .min_args = 2, .max_args = 2,
                .args = "ID OUT.png",
                .summary = "Render a processed scene's consolidation as a PNG",
                .description =
                        "Renders processed scene ID as a PNG panel that a person reads at a glance: the\n"
                        "colour median, the unfilled depth median, the median after the closing, the\n"
                        "proxy ground truth (measured and filled pixels), one raw frame (--frame; by\n"
                        "default the first kept one) with its residual against the ground truth and its\n"
                        "dropout mask, and the motion score of every frame against the threshold.\n"
                        "\n"
                        "The image is written atomically to OUT.png (an existing file is replaced) and\n"
                        "its path is printed (--json: {\"path\", \"bytes\"}). Fails (status 1) when the\n"
                        "scene has not been processed.\n",
                OPTIONS(render_options),
        },
        {
                .name = "scene delete", .run = verb_scene_delete, .min_args = 1, .max_args = 1,
                .args = "ID",
                .summary = "Delete a scene and its frames",
                .description =
                        "Deletes scene ID and its frames from the database. A scene that is recording must\n"
                        "be cancelled first.\n",
        },
        {
                .name = "scene cancel", .run = verb_scene_cancel, .min_args = 1, .max_args = 1,
                .args = "ID",
                .summary = "Cancel a recording in progress",
                .description =
                        "Cancels the recording of scene ID, which ends failed with reason 'cancelled'; the\n"
                        "frames stored so far stay.\n",
        },
        {
                .name = "scene export", .run = verb_scene_export, .min_args = 2, .max_args = 2,
                .args = "ID DIR",
                .summary = "Write a scene's frames and consolidation to DIR",
                .description =
                        "Writes scene ID to the directory DIR (created if needed) in the export layout:\n"
                        "DIR/camera.json (camera, intrinsics and scene metadata), DIR/depth/NNNNNN.png (16-bit\n"
                        "grey, Z16 units of depth_scale, 0 = no data), DIR/color/NNNNNN.png (8-bit RGB) and,\n"
                        "when the camera recorded it, DIR/ir/NNNNNN.png (8-bit left infrared).\n"
                        "\n"
                        "A processed scene also gets its consolidation: DIR/proxy_gt.png (16-bit, units\n"
                        "of depth_scale, 0 = hole), DIR/proxy_gt.npy (float32 metres), DIR/proxy_gt_mask.png\n"
                        "(255 measured, 128 filled, 0 hole), DIR/median.png (the unfilled median, 16-bit)\n"
                        "and DIR/color_median.png (and DIR/ir_median.png with IR); and for the kept frames\n"
                        "their noise:\n"
                        "DIR/dropout/NNNNNN.png (255 where the raw depth is 0) and DIR/residual/NNNNNN.npy\n"
                        "(float32 metres, the raw depth minus the ground truth), with --noise-png also\n"
                        "DIR/noise/NNNNNN.png. --no-noise leaves the per-frame noise files out.\n"
                        "\n"
                        "Every file is written atomically; existing files are replaced. Reports the number\n"
                        "of frames, files and bytes written (--json: {\"dir\", \"frames\", \"files\",\n"
                        "\"bytes\"}). Ctrl-C stops between two files. 'rsdctl scene import DIR' reads such\n"
                        "a directory back.\n",
                OPTIONS(export_options),
        },
        {
                .name = "model effects", .run = verb_model_effects, .min_args = 0, .max_args = 0,
                .args = "",
                .summary = "List the library's noise effects",
                .description =
                        "Lists every effect a noise model can be made of: its id, what it acts on (dropout,\n"
                        "noise, bias, mixture), the per-pixel features it reads, its parameters and the\n"
                        "physical cause in one sentence. --json adds units, defaults, bounds and sources.\n",
                OPTIONS(model_effects_options),
        },
        {
                .name = "model create", .run = verb_model_create, .min_args = 1, .max_args = 1,
                .args = "NAME",
                .summary = "Create a noise model (version 1)",
                .description =
                        "Creates a physical noise model from named effects at the camera's default\n"
                        "parameters. NAME: 1-64 letters, digits, '_', '.', '-'. Fit it with 'model fit'.\n",
                OPTIONS(model_create_options),
        },
        {
                .name = "model list", .run = verb_model_list, .min_args = 0, .max_args = 0,
                .args = "",
                .summary = "List noise models",
                .description = "Lists the models with camera, newest version, newest fitted version, its held-out\n"
                               "score (excess NLL, nats per pixel-frame) and the effects.\n",
        },
        {
                .name = "model show", .run = verb_model_show, .min_args = 1, .max_args = 1,
                .args = "NAME[@VERSION]",
                .summary = "Show a model's effects, parameters and scores",
                .description = "Shows a version of the model (NAME@3: version 3; default the newest): its effects, each parameter with its 95% confidence\n"
                               "interval, unit and default, the scenes it was fitted and validated on, and its\n"
                               "held-out scores.\n",
        },
        {
                .name = "model delete", .run = verb_model_delete, .min_args = 1, .max_args = 1,
                .args = "NAME",
                .summary = "Delete a model with all its versions and results",
        },
        {
                .name = "model add-effect", .run = verb_model_add_effect, .min_args = 2, .max_args = 2,
                .args = "NAME EFFECT",
                .summary = "Add an effect (a new version; fit it next)",
                .description = "Makes a new version with EFFECT added at its default parameters; the other\n"
                               "parameters keep their fitted values. Then run 'model fit NAME'.\n",
        },
        {
                .name = "model remove-effect", .run = verb_model_remove_effect, .min_args = 2, .max_args = 2,
                .args = "NAME EFFECT",
                .summary = "Remove an effect (a new version; fit it next)",
        },
        {
                .name = "model fit", .run = verb_model_fit, .min_args = 1, .max_args = 1,
                .args = "NAME[@VERSION]",
                .summary = "Fit a model to recorded scenes (a new version)",
                .description =
                        "Fits a version (NAME@3: version 3; default the newest): every parameter by\n"
                        "maximum likelihood (Bernoulli for dropout, Gaussian for the depth of valid\n"
                        "returns) on the per-pixel statistics of the training scenes, with 95% confidence\n"
                        "intervals from the likelihood's curvature; then scores the result on held-out\n"
                        "scenes (split by scene). The fit is stored as a new version. Scenes must be\n"
                        "processed ('scene process').\n",
                OPTIONS(model_fit_options),
        },
        {
                .name = "model compare", .run = verb_model_compare, .min_args = 1, .max_args = 1,
                .args = "NAME[@VERSION]",
                .summary = "Score a model against measured frames",
                .description =
                        "Scores a version (NAME@3; default the newest) on held-out scenes. The score is the\n"
                        "model's excess negative log-likelihood over what the measurements allow, in nats\n"
                        "per pixel-frame (lower is better; about 0 when the model describes the frames as\n"
                        "well as they can be described), the quantity 'model diagnose' ranks effects by; it\n"
                        "is shown with its dropout and depth-noise parts, and the static offset of a pixel's\n"
                        "mean from the ground truth apart (not in the score: a median proxy ground truth\n"
                        "absorbs static errors). Then dropout log-loss, Brier and calibration error;\n"
                        "depth-noise NLL, z-scores and |ln sigma ratio|; the CRPS in mm with dropout as a\n"
                        "point mass at 0 m, computed from sampled frames (so any generator is scored\n"
                        "alike); the scores per scene, and the bins where the loss concentrates. --json has\n"
                        "every stratified table and the calibration table; the error maps are in the\n"
                        "report.\n",
                OPTIONS(model_compare_options),
        },
        {
                .name = "model diagnose", .run = verb_model_diagnose, .min_args = 1, .max_args = 1,
                .args = "NAME[@VERSION]",
                .summary = "Find the physical effect a fitted model is missing",
                .description =
                        "For every library effect the model (NAME@3; default its newest fitted version) lacks: adds it alone, refits on the training\n"
                        "scenes and measures the gain in held-out likelihood (an honest ablation), with a\n"
                        "bootstrap over scene tiles for its uncertainty. Ranks the candidates, names the\n"
                        "one that helps significantly (the verdict, or none), shows the evidence and the\n"
                        "residual structure no candidate explains. The gain is in the units of the held-out\n"
                        "score (nats per pixel-frame). 'model improve' runs diagnose, add-effect and fit in\n"
                        "a loop.\n",
                OPTIONS(model_diagnose_options),
        },
        {
                .name = "model improve", .run = verb_model_improve, .min_args = 1, .max_args = 1,
                .args = "NAME",
                .summary = "Run the noise-model loop: diagnose, add the verdict, refit, repeat",
                .description =
                        "Runs the noise-model loop on model NAME with the single steps' jobs: if its newest\n"
                        "version is not fitted, fits it first (--scenes or --label, --val-scenes, --gt);\n"
                        "then, round after round: 'model diagnose' on the best version so far; if there is\n"
                        "a verdict, 'model add-effect' with it and 'model fit' of the new version; the round\n"
                        "counts when the held-out score fell.\n"
                        "\n"
                        "Every fit of the loop uses the split of the version it starts from: the same\n"
                        "training scenes, the same held-out scenes (passed to the fit explicitly), the same\n"
                        "ground truth and pixels per scene, so the scores before and after a round are\n"
                        "measured on the same frames. The score is the held-out excess negative\n"
                        "log-likelihood in nats per pixel-frame (lower is better; about 0 when the model\n"
                        "describes the held-out frames as well as they can be described), the quantity the\n"
                        "diagnosis ranks effects by.\n"
                        "\n"
                        "The loop stops when the diagnosis names no missing effect (verdict none: the reason\n"
                        "is printed), after --max-rounds rounds, or when adding the verdict did not lower\n"
                        "the held-out score. Then it says so (\"adding X did not lower the held-out score:\n"
                        "A -> B\") and leaves the model at its best state: it removes the effect again\n"
                        "('model remove-effect') and refits that version on the same split, so the newest\n"
                        "version has the effects of the best one and every step stays in 'model history'\n"
                        "(add-effect X, fit, remove-effect X, fit). Nothing is deleted.\n"
                        "\n"
                        "Prints a row per round: the verdict, its gain and the lower end of its 95%\n"
                        "interval from the diagnosis, the score before -> after, the parts of the after\n"
                        "score (DROPOUT + NOISE = AFTER; STATIC, the static offset, is not part of it) and\n"
                        "the relative change; then one summary line: rounds, effects added, score first ->\n"
                        "last and its relative change, and why it stopped (none, max rounds, no\n"
                        "improvement). --json prints one object instead: {\"model\", \"version\" (the best,\n"
                        "newest), \"start_version\", \"fitted_first\", \"train_scenes\", \"val_scenes\",\n"
                        "\"score_first\", \"score_last\", \"rounds\": [{\"round\", \"verdict\" (null: none),\n"
                        "\"candidate\", \"gain\", \"gain_lo\", \"score_before\", \"score_after\", \"parts\":\n"
                        "{\"dropout\", \"noise\", \"static\"}, \"kept\", \"version_before\", \"version_added\",\n"
                        "\"version_fitted\", ...}], \"stopped\" (\"none\", \"max_rounds\", \"no_improvement\",\n"
                        "\"failed\", \"cancelled\"), \"reason\", \"effects_added\", \"removed_again\"}.\n"
                        "\n"
                        "Ctrl-C cancels the running job and stops the loop (the model keeps every version\n"
                        "made so far). Exit status: 0 when the loop stopped on verdict none or after\n"
                        "--max-rounds; 1 when adding a verdict did not lower the score (the model is left\n"
                        "at its best state), when rsdd refused a step (an unknown model, a VAE, no held-out\n"
                        "scene) or a job failed or was cancelled; 2 when rsdd cannot be reached. The report\n"
                        "('model report') shows the rounds, whether run by this command or by hand.\n",
                OPTIONS(model_improve_options),
        },
        {
                .name = "model history", .run = verb_model_history, .min_args = 1, .max_args = 1,
                .args = "NAME",
                .summary = "Show every version and its held-out error",
                .description = "Lists the versions with the change that made each and its held-out scores: the\n"
                               "score (excess NLL, nats per pixel-frame) with its dropout and noise parts, the\n"
                               "static offset (not in the score), the CRPS in mm, ECE and z std; and charts the\n"
                               "score of the fitted versions: the error falling.\n",
        },
        {
                .name = "model report", .run = verb_model_report, .min_args = 2, .max_args = 2,
                .args = "NAME OUT.html",
                .summary = "Write a self-contained HTML report of a model",
                .description =
                        "Writes one HTML page (no external files): the held-out score with its parts, the\n"
                        "history chart, the rounds of the loop (each effect added and the fitted score\n"
                        "before and after it, reconstructed from the versions, whether 'model improve' or a\n"
                        "user made them), the diagnosis with its evidence plots, fitted parameters,\n"
                        "calibration, stratified tables and error maps of the newest comparison.\n",
        },
        {
                .name = "model export", .run = verb_model_export, .min_args = 2, .max_args = 2,
                .args = "NAME[@VERSION] OUT.safetensors",
                .summary = "Write a VAE's weights to a safetensors file",
                .description =
                        "Writes the weights of a trained VAE (kind vae; NAME@1 for a version) as a\n"
                        "safetensors file with the network's settings in its metadata. It loads in PyTorch\n"
                        "into the module of scripts/torch/rsd_vae.py (load_state_dict, strict), and in C\n"
                        "with rsd_vae_load (daemon/vae/vae.h). Format: daemon/vae/FORMAT.md.\n",
        },
        {
                .name = "augment run", .run = verb_augment_run, .min_args = 0, .max_args = 0, .args = "",
                .summary = "Write synthetic noisy frames of processed scenes (offline augmentation)",
                .description =
                        "Generates --per-scene noisy depth frames of each source scene with a generator and\n"
                        "writes them under DIR in the export layout, one directory per scene:\n"
                        "scene_ID/depth/NNNNNN.png (or .npy), scene_ID/color/NNNNNN.png (the scene's colour\n"
                        "median), scene_ID/proxy_gt.png and .npy (the clean depth the noise was added to)\n"
                        "and scene_ID/camera.json, so each directory imports with 'scene import'.\n"
                        "DIR/manifest.json records the generator and its version, the seed, the settings and,\n"
                        "once complete, the source scene and frame of every file. Frame N of a scene is a\n"
                        "function of (generator version, seed, scene, N) alone: the same command writes the\n"
                        "same files, and after an interruption (Ctrl-C, a lost daemon) it continues where\n"
                        "the manifest says the run stopped. The daemon generates (on its workers, behind\n"
                        "recordings); rsdctl writes the files, which are yours.\n",
                OPTIONS(augment_run_options),
        },
        {
                .name = "train start", .run = verb_train_start, .min_args = 0, .max_args = 0, .args = "",
                .summary = "Train a learned noise generator (a VAE) as a background job",
                .description =
                        "Trains a conditional VAE after the thesis's (encoder of the residual and dropout,\n"
                        "decoder conditioned on the scene's RGB-D proxy ground truth) on processed scenes,\n"
                        "one camera at a time. --variant calibrated (the default) predicts each pixel's\n"
                        "dropout probability and noise and is trained by their likelihood; --variant\n"
                        "thesis is the thesis's network and loss, for reference. An epoch is one pass over every kept frame of the training\n"
                        "scenes; after each the held-out loss is measured and a checkpoint written, so the\n"
                        "job resumes where it was after a restart or a crash. Stops after --patience\n"
                        "epochs without improvement or after --epochs. The best weights become model\n"
                        "NAME of kind vae, scored on the held-out scenes like a physical model ('model\n"
                        "compare NAME' scores it again, on any scenes). Training waits while a recording\n"
                        "runs. Follow it with 'job wait', stop it with 'job cancel'.\n",
                OPTIONS(train_start_options),
        },
        {
                .name = "job list", .run = verb_job_list, .min_args = 0, .max_args = 0,
                .args = "",
                .summary = "List background jobs, newest first",
                .description =
                        "Lists the 100 newest background jobs (imports, processing), optionally only those\n"
                        "in a state: id, kind, state, progress, the scene concerned, when the job was\n"
                        "created, and a detail: the stage of a running job, the error of a failed one,\n"
                        "the outcome of a finished one.\n",
                OPTIONS(job_list_options),
        },
        {
                .name = "job show", .run = verb_job_show, .min_args = 1, .max_args = 1,
                .args = "ID",
                .summary = "Show a job's state, progress and result",
                .description =
                        "Shows job ID: its kind and state, progress and stage, the scene concerned, when\n"
                        "it was created, started and finished, and its error or its result.\n",
        },
        {
                .name = "job wait", .run = verb_job_wait, .min_args = 1, .max_args = 1,
                .args = "ID",
                .summary = "Wait until a job ends",
                .description =
                        "Waits until job ID ends, showing its progress on stderr, then shows it as 'job\n"
                        "show' does. Exits with status 0 when the job is done, 1 when it failed or was\n"
                        "cancelled. Ctrl-C stops waiting and leaves the job running ('rsdctl job cancel\n"
                        "ID' stops it).\n",
        },
        {
                .name = "job log", .run = verb_job_log, .min_args = 1, .max_args = 1,
                .args = "ID",
                .summary = "Show what a job said while it ran",
                .description =
                        "Prints the log of job ID, oldest first: when it started and with what parameters,\n"
                        "each new stage it went through (a training's epochs with their losses), warnings,\n"
                        "restarts after rsdd stopped, and how it ended. Times are UTC. The log is kept in\n"
                        "the database with the job. With --follow, waits for new lines until the job ends.\n",
                OPTIONS(job_log_options),
        },
        {
                .name = "job cancel", .run = verb_job_cancel, .min_args = 1, .max_args = 1,
                .args = "ID",
                .summary = "Cancel a queued or running job",
                .description =
                        "Cancels job ID, queued or running: it ends cancelled (a running job stops at its\n"
                        "next check and leaves the database as it was). Fails with status 1 when the job\n"
                        "has ended already.\n",
        },
        {
                .name = "monitor", .run = verb_monitor, .min_args = 0, .max_args = UINT_MAX,
                .args = "[TOPIC...]",
                .summary = "Print events as they happen, until Ctrl-C",
                .description =
                        "Subscribes to the events of the topics given (scene, camera, job; default: all)\n"
                        "and prints one line per event until interrupted or rsdd closes the connection: a\n"
                        "readable line, or with --json the notification as one JSON object per line.\n",
        },
        {
                .name = "help", .run = verb_help, .min_args = 0, .max_args = UINT_MAX,
                .args = "[COMMAND...]",
                .summary = "Show the help of a command",
                .description =
                        "Shows the help of COMMAND, or this program's help without one.\n",
        },
};

static bool has_options(const verb *v) {
        return v->n_options > 0;
}

static const verb *find_verb(int argc, char **argv, int *consumed) {
        for (size_t i = 0; i < RSD_ARRAY_SIZE(verbs); i++) {
                const char *p = verbs[i].name;
                int k = 0;
                for (;;) {
                        const char *sp = strchr(p, ' ');
                        size_t n = sp ? (size_t)(sp - p) : strlen(p);
                        if (k >= argc || strlen(argv[k]) != n || strncmp(argv[k], p, n) != 0)
                                break;
                        k++;
                        if (!sp) {
                                *consumed = k;
                                return &verbs[i];
                        }
                        p = sp + 1;
                }
        }
        return NULL;
}

/* "scene" for "scene record": commands grouped under a first word. */
static bool is_group(const char *word) {
        size_t n = strlen(word);
        for (size_t i = 0; i < RSD_ARRAY_SIZE(verbs); i++)
                if (strncmp(verbs[i].name, word, n) == 0 && verbs[i].name[n] == ' ')
                        return true;
        return false;
}

static void option_synopsis(const option_def *o, char *buf, size_t n) {
        if (o->has_arg == required_argument)
                snprintf(buf, n, "--%s=%s", o->name, o->metavar);
        else if (o->has_arg == optional_argument)
                snprintf(buf, n, "--%s[=%s]", o->name, o->metavar);
        else
                snprintf(buf, n, "--%s", o->name);
}

static void print_options(FILE *f, const option_def *opts, size_t n) {
        for (size_t i = 0; i < n; i++) {
                char syn[64], sh[8] = "   ";
                option_synopsis(&opts[i], syn, sizeof(syn));
                if (opts[i].short_name)
                        snprintf(sh, sizeof(sh), "-%c ", opts[i].short_name);
                if (strlen(syn) > 21)
                        fprintf(f, "  %s%s\n%27s", sh, syn, "");
                else
                        fprintf(f, "  %s%-21s ", sh, syn);
                /* Continuation lines of the help text line up with its first line. */
                for (const char *p = opts[i].help; *p; p++) {
                        fputc(*p, f);
                        if (*p == '\n')
                                fprintf(f, "%27s", "");
                }
                fputc('\n', f);
        }
}

static void verb_synopsis(const verb *v, bool expand_options, char *buf, size_t n) {
        size_t len = (size_t)snprintf(buf, n, "%s", v->name);
        if (has_options(v) && len < n) {
                if (!expand_options)
                        len += (size_t)snprintf(buf + len, n - len, " [OPTIONS...]");
                else
                        for (size_t i = 0; i < v->n_options && len < n; i++) {
                                char syn[64];
                                option_synopsis(&v->options[i], syn, sizeof(syn));
                                len += (size_t)snprintf(buf + len, n - len, " [%s]", syn);
                        }
        }
        if (v->args[0] && len < n)
                snprintf(buf + len, n - len, " %s", v->args);
}

static void print_commands(FILE *f, const char *group) {
        for (size_t i = 0; i < RSD_ARRAY_SIZE(verbs); i++) {
                const verb *v = &verbs[i];
                if (group && !(strncmp(v->name, group, strlen(group)) == 0 && v->name[strlen(group)] == ' '))
                        continue;
                char syn[128];
                verb_synopsis(v, false, syn, sizeof(syn));
                /* A long synopsis gets the summary on a line of its own. */
                if (strlen(syn) > 26)
                        fprintf(f, "  %s\n  %-26s %s\n", syn, "", v->summary);
                else
                        fprintf(f, "  %-26s %s\n", syn, v->summary);
        }
}

static void help_main(void) {
        printf("rsdctl - control rsdd, the RealSense depth capture daemon\n"
               "\n"
               "SYNOPSIS\n"
               "  rsdctl [OPTIONS...] COMMAND [ARGS...]\n"
               "\n"
               "DESCRIPTION\n"
               "  rsdctl talks to rsdd over its Unix socket (JSON-RPC 2.0, one JSON object per\n"
               "  line). Results are shown as tables or 'key: value' lines, or with --json as\n"
               "  JSON on stdout; errors and progress go to stderr (with --json, an error of\n"
               "  rsdd is also printed on stdout as {\"error\": {\"code\", \"message\", \"name\"}}).\n"
               "\n"
               "COMMANDS\n");
        print_commands(stdout, NULL);
        printf("\n"
               "  'rsdctl COMMAND --help' and 'rsdctl help COMMAND' show a command's options.\n"
               "\n"
               "OPTIONS\n"
               "  Accepted before or after the command.\n");
        print_options(stdout, global_options, RSD_ARRAY_SIZE(global_options));
        printf("\n"
               "EXIT STATUS\n"
               "  0  Success.\n"
               "  1  rsdd reported an error (its message on stderr), a recording ended failed, a\n"
               "     job (import, processing) failed or was cancelled, or 'scene export' or\n"
               "     'scene render' could not write its files.\n"
               "  2  rsdd could not be reached, the connection broke or timed out, or it sent\n"
               "     something rsdctl does not understand.\n"
               "  3  Usage error: an unknown command or option, a bad argument. 'status' also\n"
               "     exits with 3 when rsdd is not running.\n"
               "  A command killed by a signal (a second Ctrl-C) exits with 128 + the signal.\n"
               "\n"
               "ENVIRONMENT\n"
               "  RSD_SOCKET       The socket to use when --socket is not given.\n"
               "  XDG_RUNTIME_DIR  A user's own rsdd listens at $XDG_RUNTIME_DIR/rsd.sock, used\n"
               "                   when the system socket does not exist.\n"
               "\n"
               "FILES\n"
               "  " SYSTEM_SOCKET "\n"
               "      The system service's socket (rsdd.socket); members of the group 'rsd' may\n"
               "      connect.\n"
               "  $XDG_RUNTIME_DIR/rsd.sock\n"
               "      The socket of a user's own daemon ('rsdd --socket PATH').\n"
               "\n"
               "  The socket used is the first of: --socket, $RSD_SOCKET, " SYSTEM_SOCKET " if\n"
               "  it exists, $XDG_RUNTIME_DIR/rsd.sock.\n"
               "\n"
               "EXAMPLES\n"
               "  rsdctl status\n"
               "  rsdctl device info\n"
               "  rsdctl scene record --frames 300 --label desk --width 848 --height 480\n"
               "  id=$(rsdctl scene record --no-wait --frames 50)\n"
               "  rsdctl scene list --state complete\n"
               "  rsdctl --json=short scene show 7\n"
               "  rsdctl scene process 7\n"
               "  rsdctl scene show 7 --frames\n"
               "  rsdctl scene render 7 desk.png\n"
               "  rsdctl scene export 7 ~/data/desk\n"
               "  rsdctl scene import /srv/data/desk.bag --label desk\n"
               "  rsdctl scene process --all --motion-max-fraction 0.001\n"
               "  rsdctl job list --state running\n"
               "  rsdctl --json monitor scene job\n"
               "\n"
               "SEE ALSO\n"
               "  rsdd(8), proto/PROTOCOL.md (the protocol)\n"
               "\n"
               "rsdctl %s, protocol %d\n",
               RSD_VERSION, RSD_PROTOCOL_VERSION);
}

/* Prints text filled to width columns: single newlines are spaces, blank lines separate
 * paragraphs. */
static void print_wrapped(const char *text, size_t width) {
        size_t col = 0;
        for (const char *p = text; *p;) {
                if (p[0] == '\n' && p[1] == '\n') {
                        fputs(col ? "\n\n" : "\n", stdout);
                        col = 0;
                        p += 2;
                        continue;
                }
                if (*p == ' ' || *p == '\n') {
                        p++;
                        continue;
                }
                size_t n = strcspn(p, " \n");
                if (col > 0 && col + 1 + n > width) {
                        putchar('\n');
                        col = 0;
                } else if (col > 0) {
                        putchar(' ');
                        col++;
                }
                fwrite(p, 1, n, stdout);
                col += n;
                p += n;
        }
        if (col)
                putchar('\n');
}

static void help_verb(const verb *v) {
        char syn[512];
        verb_synopsis(v, true, syn, sizeof(syn));
        /* The synopsis, wrapped before an option at 79 columns. */
        const char *lead = "Usage: rsdctl [OPTIONS...] ";
        size_t col = strlen(lead);
        fputs(lead, stdout);
        for (char *w = strtok(syn, " "); w; w = strtok(NULL, " ")) {
                if (col > strlen(lead) && col + 1 + strlen(w) > 79 && w[0] == '[') {
                        printf("\n%*s", (int)strlen(lead), "");
                        col = strlen(lead);
                } else if (col > strlen(lead)) {
                        putchar(' ');
                        col++;
                }
                fputs(w, stdout);
                col += strlen(w);
        }
        printf("\n\n%s.\n\n", v->summary);
        print_wrapped(v->description, 79);
        if (has_options(v)) {
                printf("\nOptions:\n");
                print_options(stdout, v->options, v->n_options);
        }
        printf("\nGlobal options (see 'rsdctl --help'):\n");
        /* Without the completion helpers, which come last. */
        print_options(stdout, global_options, RSD_ARRAY_SIZE(global_options) - 2);
}

static void help_group(const char *group) {
        printf("Usage: rsdctl [OPTIONS...] %s SUBCOMMAND [ARGS...]\n\nSubcommands:\n", group);
        print_commands(stdout, group);
        printf("\nSee 'rsdctl %s SUBCOMMAND --help'.\n", group);
}

static void list_option_names(const option_def *opts, size_t n) {
        for (size_t i = 0; i < n; i++) {
                if (opts[i].has_arg != required_argument)
                        printf("--%s\n", opts[i].name);
                if (opts[i].has_arg != no_argument)
                        printf("--%s=\n", opts[i].name);
                if (opts[i].short_name)
                        printf("-%c\n", opts[i].short_name);
        }
}

/* The help verb, also reached through --help. */
static int verb_help(int argc, char **argv) {
        if (argc == 0) {
                help_main();
                return EXIT_OK;
        }
        int consumed = 0;
        const verb *v = find_verb(argc, argv, &consumed);
        if (v && consumed == argc) {
                help_verb(v);
                return EXIT_OK;
        }
        if (!v && argc == 1 && is_group(argv[0])) {
                help_group(argv[0]);
                return EXIT_OK;
        }
        return usage_error(NULL, "no such command: '%s%s%s'", argv[0], argc > 1 ? " " : "", argc > 1 ? argv[1] : "");
}

static int parse_json_mode(const char *s) {
        if (!s || strcmp(s, "pretty") == 0)
                return JSON_PRETTY;
        if (strcmp(s, "short") == 0)
                return JSON_SHORT;
        if (strcmp(s, "off") == 0)
                return JSON_OFF;
        return _JSON_MODE_INVALID;
}

static int parse_dim(const char *vn, const char *opt, const char *s, int64_t *ret) {
        if (parse_int(s, 1, INT_MAX, ret) < 0)
                return usage_error(vn, "invalid value for %s: '%s' (expected a positive integer)", opt, s);
        return 0;
}

static int parse_real(const char *vn, const char *opt, const char *s, double min, double max, double *ret) {
        char *end;
        errno = 0;
        double v = strtod(s, &end);
        if (errno || end == s || *end || !isfinite(v) || v < min || v > max || *s == ' ')
                return usage_error(vn, "invalid value for %s: '%s' (expected a number %g..%g)", opt, s, min, max);
        *ret = v;
        return 0;
}

/* Handles option c; returns 0, an exit status > 0 for a usage error, or -1 when c is not
 * an option of these tables (the caller reports it). */
static int handle_option(int c, const char *vn) {
        int64_t v;
        switch (c) {
        case 'h':
                arg_help = true;
                return 0;
        case ARG_VERSION:
                arg_version = true;
                return 0;
        case ARG_SOCKET:
                if (!*optarg)
                        return usage_error(vn, "--socket needs a path");
                arg_socket = optarg;
                return 0;
        case ARG_JSON: {
                int m = parse_json_mode(optarg);
                if (m < 0)
                        return usage_error(vn, "invalid --json mode '%s' (expected pretty, short or off)", optarg);
                arg_json = (json_mode)m;
                return 0;
        }
        case ARG_NO_LEGEND:
                arg_legend = false;
                return 0;
        case ARG_NO_PROGRESS:
                arg_progress = false;
                return 0;
        case ARG_TIMEOUT: {
                char *end;
                errno = 0;
                double t = strtod(optarg, &end);
                if (errno || end == optarg || *end || !isfinite(t) || t < 0 || t > 1e7)
                        return usage_error(vn, "invalid --timeout '%s' (expected seconds, 0 for none)", optarg);
                arg_timeout_usec = (uint64_t)llround(t * 1e6);
                if (t > 0 && arg_timeout_usec == 0)
                        arg_timeout_usec = 1;
                return 0;
        }
        case ARG_LIST_COMMANDS:
                arg_list_commands = true;
                return 0;
        case ARG_LIST_OPTIONS:
                arg_list_options = true;
                return 0;
        case ARG_FRAMES:
                if (parse_int(optarg, 1, INT_MAX, &v) < 0)
                        return usage_error(vn, "invalid --frames '%s' (expected a positive integer)", optarg);
                arg_frames = v;
                return 0;
        case ARG_LABEL:
                arg_label = optarg;
                return 0;
        case ARG_WIDTH:
                return parse_dim(vn, "--width", optarg, &arg_width);
        case ARG_HEIGHT:
                return parse_dim(vn, "--height", optarg, &arg_height);
        case ARG_FPS:
                return parse_dim(vn, "--fps", optarg, &arg_fps);
        case ARG_NO_WAIT:
                arg_no_wait = true;
                return 0;
        case ARG_STATE: {
                static const char *const states[] = { "recording", "complete", "failed", "rejected" };
                for (size_t i = 0; i < RSD_ARRAY_SIZE(states); i++)
                        if (strcmp(optarg, states[i]) == 0) {
                                arg_state = optarg;
                                return 0;
                        }
                return usage_error(vn, "invalid --state '%s' (expected recording, complete, failed or rejected)",
                                   optarg);
        }
        case ARG_FORMAT: {
                static const char *const formats[] = { "auto", "export", "thesis", "bag" };
                for (size_t i = 0; i < RSD_ARRAY_SIZE(formats); i++)
                        if (strcmp(optarg, formats[i]) == 0) {
                                arg_format = optarg;
                                return 0;
                        }
                return usage_error(vn, "invalid --format '%s' (expected auto, export, thesis or bag)", optarg);
        }
        case ARG_ALL:
                arg_all = true;
                return 0;
        case ARG_MOTION_THRESHOLD:
                return parse_real(vn, "--motion-threshold", optarg, 0, 255, &arg_motion_threshold);
        case ARG_MOTION_MAX_FRACTION:
                return parse_real(vn, "--motion-max-fraction", optarg, 0, 1, &arg_motion_max_fraction);
        case ARG_MIN_KEPT:
                if (parse_int(optarg, 0, INT_MAX, &arg_min_kept) < 0)
                        return usage_error(vn, "invalid --min-kept '%s' (expected an integer >= 0)", optarg);
                return 0;
        case ARG_CLOSE_DIAMETER:
                if (parse_int(optarg, 0, 101, &arg_close_diameter) < 0)
                        return usage_error(vn, "invalid --close-diameter '%s' (expected an integer 0..101)", optarg);
                return 0;
        case ARG_MAX_FRAMES:
                return parse_dim(vn, "--max-frames", optarg, &arg_max_frames);
        case ARG_FRAME:
                if (parse_int(optarg, 0, INT_MAX, &arg_frame) < 0)
                        return usage_error(vn, "invalid --frame '%s' (expected a frame index >= 0)", optarg);
                return 0;
        case ARG_SHOW_FRAMES:
                arg_show_frames = true;
                return 0;
        case ARG_NO_NOISE:
                arg_no_noise = true;
                return 0;
        case ARG_NOISE_PNG:
                arg_noise_png = true;
                return 0;
        case ARG_CAMERA:
                if (strcmp(optarg, "D415") && strcmp(optarg, "D435"))
                        return usage_error(vn, "invalid --camera '%s' (expected D415 or D435)", optarg);
                arg_camera = optarg;
                return 0;
        case ARG_EFFECTS:
                arg_effects = optarg;
                return 0;
        case ARG_GT:
                if (strcmp(optarg, "proxy") && strcmp(optarg, "truth"))
                        return usage_error(vn, "invalid --gt '%s' (expected proxy or truth)", optarg);
                arg_gt = optarg;
                return 0;
        case ARG_PARAMS:
                arg_params = optarg;
                return 0;
        case ARG_KIND:
                arg_kind = optarg;
                return 0;
        case ARG_VARIANT:
                arg_variant = optarg;
                return 0;
        case ARG_NAME:
                arg_name = optarg;
                return 0;
        case ARG_CONFIG:
                arg_config = optarg;
                return 0;
        case ARG_SIZE:
                if (parse_int(optarg, 32, 1024, &arg_size) < 0 || arg_size % 32)
                        return usage_error(vn, "invalid --size '%s' (expected a multiple of 32, 32..1024)", optarg);
                return 0;
        case ARG_EPOCHS:
                if (parse_int(optarg, 1, 1000000, &arg_epochs) < 0)
                        return usage_error(vn, "invalid --epochs '%s' (expected 1..1000000)", optarg);
                return 0;
        case ARG_PATIENCE:
                if (parse_int(optarg, 1, 1000000, &arg_patience) < 0)
                        return usage_error(vn, "invalid --patience '%s' (expected 1..1000000)", optarg);
                return 0;
        case ARG_BATCH:
                if (parse_int(optarg, 1, 256, &arg_batch) < 0)
                        return usage_error(vn, "invalid --batch '%s' (expected 1..256)", optarg);
                return 0;
        case ARG_SEED:
                if (parse_int(optarg, 0, INT64_MAX, &arg_seed) < 0)
                        return usage_error(vn, "invalid --seed '%s' (expected an integer >= 0)", optarg);
                return 0;

        case ARG_CANDIDATES:
                arg_candidates = optarg;
                return 0;
        case ARG_GENERATOR:
                arg_generator = optarg;
                return 0;
        case ARG_PER_SCENE:
                if (parse_int(optarg, 1, 1000000, &arg_per_scene) < 0)
                        return usage_error(vn, "invalid --per-scene '%s' (expected 1..1000000)", optarg);
                return 0;
        case ARG_OUT:
                arg_out = optarg;
                return 0;
        case ARG_FOLLOW:
                arg_follow = true;
                return 0;
        case ARG_EMITTER:
                if (strcmp(optarg, "on") && strcmp(optarg, "off"))
                        return usage_error(vn, "invalid --emitter '%s' (expected on or off)", optarg);
                arg_emitter = strcmp(optarg, "on") == 0;
                return 0;
        case ARG_LASER_POWER:
                if (parse_int(optarg, 0, 65535, &arg_laser_power) < 0)
                        return usage_error(vn, "invalid --laser-power '%s' (expected mW, 0..65535)", optarg);
                return 0;
        case ARG_EXPOSURE:
                if (parse_int(optarg, 1, 10000000, &arg_exposure) < 0)
                        return usage_error(vn, "invalid --exposure '%s' (expected microseconds, >= 1)", optarg);
                return 0;
        case ARG_GAIN:
                if (parse_int(optarg, 0, 65535, &arg_gain) < 0)
                        return usage_error(vn, "invalid --gain '%s' (expected 0..65535)", optarg);
                return 0;
        case ARG_FILES_FORMAT:
                if (strcmp(optarg, "png") && strcmp(optarg, "npy"))
                        return usage_error(vn, "invalid --format '%s' (expected png or npy)", optarg);
                arg_files_format = optarg;
                return 0;
        case ARG_SCENES:
                arg_scenes = optarg;
                return 0;
        case ARG_MAX_ROUNDS:
                if (parse_int(optarg, 1, 100, &arg_max_rounds) < 0)
                        return usage_error(vn, "invalid --max-rounds '%s' (expected 1..100)", optarg);
                return 0;
        case ARG_VAL_SCENES:
                arg_val_scenes = optarg;
                return 0;
        case ARG_SAMPLES:
                if (parse_int(optarg, 2, 256, &arg_samples) < 0)
                        return usage_error(vn, "invalid --samples '%s' (expected 2..256)", optarg);
                return 0;
        case ARG_MAX_PIXELS:
                if (parse_int(optarg, 100, 10000000, &arg_max_pixels) < 0)
                        return usage_error(vn, "invalid --max-pixels '%s' (expected 100..10000000)", optarg);
                return 0;
        case ARG_JOB_STATE: {
                static const char *const states[] = { "queued", "running", "done", "failed", "cancelled" };
                for (size_t i = 0; i < RSD_ARRAY_SIZE(states); i++)
                        if (strcmp(optarg, states[i]) == 0) {
                                arg_job_state = optarg;
                                return 0;
                        }
                return usage_error(vn, "invalid --state '%s' (expected queued, running, done, failed or cancelled)",
                                   optarg);
        }
        default:
                return -1;
        }
}

/* Parses argv with the global options and the verb's (if any); "+" stops at the first
 * non-option (the command) in the first pass. */
static int parse_options(int argc, char **argv, const verb *v, bool stop_at_command) {
        size_t n = RSD_ARRAY_SIZE(global_options) + (v ? v->n_options : 0);
        struct option *lo = calloc(n + 1, sizeof(*lo));
        if (!lo) {
                fprintf(stderr, "rsdctl: out of memory\n");
                return EXIT_CONNECT;
        }
        size_t k = 0;
        for (size_t i = 0; i < RSD_ARRAY_SIZE(global_options); i++, k++)
                lo[k] = (struct option){ global_options[i].name, global_options[i].has_arg, NULL, global_options[i].id };
        for (size_t i = 0; v && i < v->n_options; i++, k++)
                lo[k] = (struct option){ v->options[i].name, v->options[i].has_arg, NULL, v->options[i].id };

        const char *vn = v ? v->name : NULL;
        int r = 0, c;
        opterr = 0;
        optind = 0;   /* glibc: full reinitialisation */
        while ((c = getopt_long(argc, argv, stop_at_command ? "+:h" : ":h", lo, NULL)) >= 0) {
                if (c == '?') {
                        if (optopt && optopt < 0x100)
                                r = usage_error(vn, "invalid option -- '%c'", optopt);
                        else
                                r = usage_error(vn, "invalid option '%s'%s", argv[optind - 1],
                                                optopt ? " (it takes no argument)" : "");
                        break;
                }
                if (c == ':') {
                        r = usage_error(vn, "option '%s' needs an argument", argv[optind - 1]);
                        break;
                }
                r = handle_option(c, vn);
                if (r < 0)
                        r = usage_error(vn, "invalid option '%s'", argv[optind - 1]);
                if (r != 0)
                        break;
        }
        free(lo);
        return r;
}

/* ---- version ---- */

static int do_version(void) {
        rpc_client *c = NULL;
        rpc_msg *m = NULL;
        const char *path = socket_path();
        char why[600] = "";
        int r = rpc_connect(path, arg_timeout_usec, &c);
        if (r < 0)
                snprintf(why, sizeof(why), "%s", strerror(-r));
        else {
                c->timeout_usec = arg_timeout_usec;
                r = rpc_call(c, "daemon.status", NULL, &m);
                if (r == RPC_ERR_DAEMON)
                        snprintf(why, sizeof(why), "%s", c->err_message);
                else if (r < 0)
                        snprintf(why, sizeof(why), "%s", c->errmsg);
        }
        const cJSON *res = m ? m->result : NULL;
        if (arg_json) {
                cJSON *o = cJSON_CreateObject(), *cl = cJSON_AddObjectToObject(o, "rsdctl");
                cJSON_AddStringToObject(cl, "version", RSD_VERSION);
                cJSON_AddNumberToObject(cl, "protocol", RSD_PROTOCOL_VERSION);
                if (res) {
                        cJSON *d = cJSON_AddObjectToObject(o, "rsdd");
                        cJSON_AddItemToObject(d, "version", cJSON_Duplicate(cJSON_GetObjectItem(res, "version"), 1));
                        cJSON_AddItemToObject(d, "protocol", cJSON_Duplicate(cJSON_GetObjectItem(res, "protocol"), 1));
                        cJSON_AddStringToObject(d, "socket", path);
                } else
                        cJSON_AddNullToObject(o, "rsdd");
                print_json(o);
                cJSON_Delete(o);
        } else {
                printf("rsdctl %s (protocol %d)\n", RSD_VERSION, RSD_PROTOCOL_VERSION);
                if (res) {
                        const char *ver = json_str(res, "version");
                        int64_t proto = json_int(res, "protocol", -1);
                        char *e = str_escape(ver ? ver : "?");
                        printf("rsdd %s (protocol %" PRId64 ") at %s\n", e, proto, path);
                        free(e);
                        if (proto != RSD_PROTOCOL_VERSION)
                                fprintf(stderr, "rsdctl: warning: rsdd speaks protocol %" PRId64
                                                ", rsdctl protocol %d\n", proto, RSD_PROTOCOL_VERSION);
                } else
                        printf("rsdd: not reachable at %s: %s\n", path, why);
        }
        rpc_msg_free(m);
        rpc_client_free(c);
        return EXIT_OK;
}

/* ---- status ---- */

static int verb_status(_unused_ int argc, _unused_ char **argv) {
        rpc_client *c = NULL;
        rpc_msg *m = NULL;
        int r = connect_daemon(&c, true);
        if (r != EXIT_OK)
                return r;
        r = rpc_call(c, "daemon.status", NULL, &m);
        if (r != 0) {
                r = call_failed(c, r);
                goto finish;
        }
        const cJSON *s = m->result;
        if (arg_json) {
                print_json(s);
                goto finish;
        }
        char b1[64], b2[64];
        double up = -1;
        json_num(s, "uptime_s", &up);
        const char *ver = json_str(s, "version"), *started = json_str(s, "started_at");
        kv_print(stdout, 10, "Daemon", "rsdd %s, protocol %" PRId64 ", pid %" PRId64, ver ? ver : "?",
                 json_int(s, "protocol", -1), json_int(s, "pid", -1));
        if (up >= 0)
                kv_print(stdout, 10, "Uptime", "%s%s%s%s", fmt_duration(up, b1, sizeof(b1)), started ? " (since " : "",
                         started ? fmt_timestamp(started, false, true, b2, sizeof(b2)) : "", started ? ")" : "");
        if (json_str(s, "database"))
                kv_print(stdout, 10, "Database", "%s", json_str(s, "database"));
        kv_print(stdout, 10, "Socket", "%s", json_str(s, "socket") ? json_str(s, "socket") : socket_path());

        const cJSON *cam = cJSON_GetObjectItemCaseSensitive(s, "camera");
        if (cJSON_IsObject(cam)) {
                const char *st = json_str(cam, "state"), *model = json_str(cam, "model"),
                           *serial = json_str(cam, "serial"), *driver = json_str(cam, "driver");
                const cJSON *streaming = cJSON_GetObjectItemCaseSensitive(cam, "streaming");
                if (st && strcmp(st, "none") == 0)
                        kv_print(stdout, 10, "Camera", "none (no camera source)");
                else
                        kv_print(stdout, 10, "Camera", "%s%s%s%s%s%s%s%s%s", st ? st : "?", model ? ", " : "",
                                 model ? model : "", serial ? " " : "", serial ? serial : "", driver ? " (" : "",
                                 driver ? driver : "", driver ? ")" : "",
                                 cJSON_IsTrue(streaming) ? ", streaming" : "");
        }
        const cJSON *sc = cJSON_GetObjectItemCaseSensitive(s, "scenes"), *it;
        if (cJSON_IsObject(sc)) {
                char line[512];
                int n = snprintf(line, sizeof(line), "%" PRId64, json_int(sc, "total", 0));
                const char *sep = " (";
                cJSON_ArrayForEach(it, sc) {
                        if (!it->string || strcmp(it->string, "total") == 0 || !cJSON_IsNumber(it) || n >= (int)sizeof(line))
                                continue;
                        n += snprintf(line + n, sizeof(line) - (size_t)n, "%s%.0f %s", sep, it->valuedouble, it->string);
                        sep = ", ";
                }
                if (strcmp(sep, ", ") == 0 && n < (int)sizeof(line))
                        snprintf(line + n, sizeof(line) - (size_t)n, ")");
                kv_print(stdout, 10, "Scenes", "%s", line);
        }
        const cJSON *rec = cJSON_GetObjectItemCaseSensitive(s, "recording");
        if (cJSON_IsObject(rec))
                kv_print(stdout, 10, "Recording", "scene %" PRId64 ", %" PRId64 "/%" PRId64 " frames",
                         json_int(rec, "scene_id", -1), json_int(rec, "frames", 0), json_int(rec, "total", 0));
        else
                kv_print(stdout, 10, "Recording", "none");
        const cJSON *jobs = cJSON_GetObjectItemCaseSensitive(s, "jobs");
        if (cJSON_IsObject(jobs))
                kv_print(stdout, 10, "Jobs", "%" PRId64 " running, %" PRId64 " queued", json_int(jobs, "running", 0),
                         json_int(jobs, "queued", 0));
        if (cJSON_GetObjectItemCaseSensitive(s, "clients"))
                kv_print(stdout, 10, "Clients", "%" PRId64, json_int(s, "clients", 0));
finish:
        rpc_msg_free(m);
        rpc_client_free(c);
        return r;
}

/* ---- device ---- */

static int verb_device_list(_unused_ int argc, _unused_ char **argv) {
        rpc_client *c = NULL;
        rpc_msg *m = NULL;
        table *t = NULL;
        int r = connect_daemon(&c, false);
        if (r != EXIT_OK)
                return r;
        r = rpc_call(c, "device.list", NULL, &m);
        if (r != 0) {
                r = call_failed(c, r);
                goto finish;
        }
        if (arg_json) {
                print_json(m->result);
                goto finish;
        }
        t = table_new("SERIAL", "MODEL", "DRIVER", "PORT", "ATTACHED", "STREAMING", NULL);
        if (!t)
                goto oom;
        const cJSON *d, *devs = cJSON_GetObjectItemCaseSensitive(m->result, "devices");
        cJSON_ArrayForEach(d, devs) {
                if (table_add_json(t, TABLE_STRING, cJSON_GetObjectItemCaseSensitive(d, "serial")) < 0 ||
                    table_add_json(t, TABLE_STRING, cJSON_GetObjectItemCaseSensitive(d, "model")) < 0 ||
                    table_add_json(t, TABLE_STRING, cJSON_GetObjectItemCaseSensitive(d, "driver")) < 0 ||
                    table_add_json(t, TABLE_STRING, cJSON_GetObjectItemCaseSensitive(d, "port")) < 0 ||
                    table_add_json(t, TABLE_BOOL, cJSON_GetObjectItemCaseSensitive(d, "attached")) < 0 ||
                    table_add_json(t, TABLE_BOOL, cJSON_GetObjectItemCaseSensitive(d, "streaming")) < 0)
                        goto oom;
        }
        if (table_rows(t) > 0 || arg_legend)
                if (table_print(t, stdout, arg_legend) < 0)
                        goto oom;
        if (arg_legend)
                printf("\n%zu device%s listed.\n", table_rows(t), table_rows(t) == 1 ? "" : "s");
        goto finish;
oom:
        fprintf(stderr, "rsdctl: out of memory\n");
        r = EXIT_CONNECT;
finish:
        table_free(t);
        rpc_msg_free(m);
        rpc_client_free(c);
        return r;
}

static void format_usb(int64_t bcd, char *buf, size_t n) {
        if (bcd <= 0) {
                snprintf(buf, n, "-");
                return;
        }
        unsigned major = (unsigned)(bcd >> 8) & 0xff, minor = (unsigned)(bcd >> 4) & 0xf, sub = (unsigned)bcd & 0xf;
        if (sub)
                snprintf(buf, n, "%x.%x.%x", major, minor, sub);
        else
                snprintf(buf, n, "%x.%x", major, minor);
}

static const char *yes_no(const cJSON *v) {
        return cJSON_IsBool(v) ? (cJSON_IsTrue(v) ? "yes" : "no") : "-";
}

static int cmp_int64(const void *a, const void *b) {
        int64_t x = *(const int64_t *)a, y = *(const int64_t *)b;
        return x < y ? -1 : x > y;
}

/* Modes grouped by resolution, with the intrinsics of each resolution. */
static int print_modes(const cJSON *info) {
        const cJSON *modes = cJSON_GetObjectItemCaseSensitive(info, "modes");
        const cJSON *intr = cJSON_GetObjectItemCaseSensitive(info, "intrinsics");
        int n = cJSON_GetArraySize(modes);
        if (n <= 0)
                return 0;
        table *t = table_new("RESOLUTION", "FPS", "FX", "FY", "CX", "CY", NULL);
        bool *done = calloc((size_t)n, sizeof(bool));
        int r = 0;
        if (!t || !done) {
                r = -ENOMEM;
                goto finish;
        }
        for (int i = 0; i < n; i++) {
                if (done[i])
                        continue;
                const cJSON *mi = cJSON_GetArrayItem(modes, i);
                int64_t w = json_int(mi, "width", -1), h = json_int(mi, "height", -1);
                char res[48], fps[256] = "";
                int64_t rates[64];
                size_t n_rates = 0, len = 0;
                snprintf(res, sizeof(res), "%" PRId64 "x%" PRId64, w, h);
                for (int j = i; j < n; j++) {
                        const cJSON *mj = cJSON_GetArrayItem(modes, j);
                        if (json_int(mj, "width", -2) != w || json_int(mj, "height", -2) != h)
                                continue;
                        done[j] = true;
                        if (n_rates < RSD_ARRAY_SIZE(rates))
                                rates[n_rates++] = json_int(mj, "fps", 0);
                }
                qsort(rates, n_rates, sizeof(rates[0]), cmp_int64);
                for (size_t j = 0; j < n_rates && len < sizeof(fps); j++)
                        len += (size_t)snprintf(fps + len, sizeof(fps) - len, "%s%" PRId64, j ? "," : "", rates[j]);
                const cJSON *k = NULL, *x;
                cJSON_ArrayForEach(x, intr)
                        if (json_int(x, "width", -2) == w && json_int(x, "height", -2) == h) {
                                k = x;
                                break;
                        }
                if (table_add_string(t, res) < 0 || table_add_string(t, fps) < 0 ||
                    table_add_json(t, TABLE_DOUBLE, cJSON_GetObjectItemCaseSensitive(k, "fx")) < 0 ||
                    table_add_json(t, TABLE_DOUBLE, cJSON_GetObjectItemCaseSensitive(k, "fy")) < 0 ||
                    table_add_json(t, TABLE_DOUBLE, cJSON_GetObjectItemCaseSensitive(k, "cx")) < 0 ||
                    table_add_json(t, TABLE_DOUBLE, cJSON_GetObjectItemCaseSensitive(k, "cy")) < 0) {
                        r = -ENOMEM;
                        goto finish;
                }
        }
        putchar('\n');
        r = table_print(t, stdout, arg_legend);
finish:
        free(done);
        table_free(t);
        return r;
}

static int verb_device_set(_unused_ int argc, _unused_ char **argv) {
        if (arg_emitter < 0 && arg_laser_power < 0 && arg_exposure < 0 && arg_gain < 0)
                return usage_error("device set", "give at least one of --emitter, --laser-power, --exposure, --gain");
        cJSON *p = cJSON_CreateObject();
        if (!p)
                return oom();
        if (arg_emitter >= 0)
                cJSON_AddBoolToObject(p, "emitter_on", arg_emitter);
        const struct { const char *k; int64_t v; } n[] = {
                {"laser_power_mw", arg_laser_power}, {"exposure_us", arg_exposure}, {"gain", arg_gain},
        };
        for (size_t i = 0; i < RSD_ARRAY_SIZE(n); i++)
                if (n[i].v >= 0)
                        cJSON_AddNumberToObject(p, n[i].k, (double)n[i].v);
        rpc_client *c = NULL;
        rpc_msg *m = NULL;
        int r = connect_daemon(&c, false);
        if (r != EXIT_OK) {
                cJSON_Delete(p);
                return r;
        }
        r = rpc_call(c, "device.set_controls", p, &m);
        if (r != 0) {
                r = call_failed(c, r);
        } else if (arg_json) {
                print_json(m->result);
        } else {
                const cJSON *co = cJSON_GetObjectItemCaseSensitive(m->result, "controls");
                printf("emitter %s, laser power %" PRId64 " mW, exposure %" PRId64 " us, gain %" PRId64 "\n",
                       cJSON_IsTrue(cJSON_GetObjectItemCaseSensitive(co, "emitter_on")) ? "on" : "off",
                       json_int(co, "laser_power_mw", 0), json_int(co, "exposure_us", 0), json_int(co, "gain", 0));
        }
        rpc_msg_free(m);
        rpc_client_free(c);
        return r;
}

static int verb_device_info(int argc, char **argv) {
        rpc_client *c = NULL;
        rpc_msg *m = NULL;
        int r = connect_daemon(&c, false);
        if (r != EXIT_OK)
                return r;
        cJSON *params = NULL;
        if (argc > 0) {
                params = cJSON_CreateObject();
                cJSON_AddStringToObject(params, "serial", argv[0]);
        }
        r = rpc_call(c, "device.info", params, &m);
        if (r != 0) {
                r = call_failed(c, r);
                goto finish;
        }
        const cJSON *d = m->result;
        if (arg_json) {
                print_json(d);
                goto finish;
        }
        const int w = 12;
        char b[64];
        kv_print(stdout, w, "Serial", "%s", json_str(d, "serial") ? json_str(d, "serial") : "-");
        kv_print(stdout, w, "Model", "%s", json_str(d, "model") ? json_str(d, "model") : "-");
        kv_print(stdout, w, "Firmware", "%s", json_str(d, "firmware") ? json_str(d, "firmware") : "-");
        kv_print(stdout, w, "Driver", "%s", json_str(d, "driver") ? json_str(d, "driver") : "-");
        kv_print(stdout, w, "Port", "%s", json_str(d, "port") ? json_str(d, "port") : "-");
        format_usb(json_int(d, "usb_bcd", 0), b, sizeof(b));
        kv_print(stdout, w, "USB", "%s", b);
        kv_print(stdout, w, "Attached", "%s", yes_no(cJSON_GetObjectItemCaseSensitive(d, "attached")));
        kv_print(stdout, w, "Streaming", "%s", yes_no(cJSON_GetObjectItemCaseSensitive(d, "streaming")));
        double v;
        if (json_num(d, "baseline_m", &v))
                kv_print(stdout, w, "Baseline", "%.1f mm", v * 1000.0);
        if (json_num(d, "depth_scale", &v))
                kv_print(stdout, w, "Depth scale", "%g mm per unit", v * 1000.0);
        const cJSON *cal = cJSON_GetObjectItemCaseSensitive(d, "calibration_default");
        if (cJSON_IsBool(cal))
                kv_print(stdout, w, "Calibration", "%s",
                         cJSON_IsTrue(cal) ? "per-model defaults (not read from the unit)" : "read from the unit");
        const cJSON *dm = cJSON_GetObjectItemCaseSensitive(d, "default_mode");
        if (cJSON_IsObject(dm))
                kv_print(stdout, w, "Default mode", "%" PRId64 "x%" PRId64 " @ %" PRId64 " fps", json_int(dm, "width", 0),
                         json_int(dm, "height", 0), json_int(dm, "fps", 0));
        const cJSON *ctl = cJSON_GetObjectItemCaseSensitive(d, "controls");
        if (cJSON_IsObject(ctl))
                kv_print(stdout, w, "Controls",
                         "emitter %s, laser %" PRId64 " mW, exposure %" PRId64 " us, gain %" PRId64,
                         cJSON_IsTrue(cJSON_GetObjectItemCaseSensitive(ctl, "emitter_on")) ? "on" : "off",
                         json_int(ctl, "laser_power_mw", 0), json_int(ctl, "exposure_us", 0), json_int(ctl, "gain", 0));
        if (print_modes(d) < 0) {
                fprintf(stderr, "rsdctl: out of memory\n");
                r = EXIT_CONNECT;
        }
finish:
        rpc_msg_free(m);
        rpc_client_free(c);
        return r;
}

/* ---- monitor ---- */

static void print_event(const rpc_msg *m) {
        const cJSON *p = m->params;
        char ts[32], line[1024], b[32], b2[32];
        struct timespec now;
        clock_gettime(CLOCK_REALTIME, &now);
        struct tm tm;
        localtime_r(&now.tv_sec, &tm);
        size_t k = strftime(ts, sizeof(ts), "%H:%M:%S", &tm);
        snprintf(ts + k, sizeof(ts) - k, ".%03ld", now.tv_nsec / 1000000);

        if (strcmp(m->method, "scene.progress") == 0) {
                double fps = 0, eta = -1, el = -1;
                json_num(p, "fps", &fps);
                json_num(p, "eta_s", &eta);
                json_num(p, "elapsed_s", &el);
                snprintf(line, sizeof(line),
                         "scene %" PRId64 ": %" PRId64 "/%" PRId64 " frames, %" PRId64 " dropped, %" PRId64
                         " flagged, %.1f fps, %s elapsed, ETA %s",
                         json_int(p, "scene_id", -1), json_int(p, "frames", 0), json_int(p, "total", 0),
                         json_int(p, "dropped", 0), json_int(p, "flagged", 0), fps, fmt_duration(el, b, sizeof(b)),
                         fmt_duration(eta, b2, sizeof(b2)));
        } else if (strcmp(m->method, "scene.state") == 0) {
                const char *st = json_str(p, "state"), *reason = json_str(p, "reason");
                snprintf(line, sizeof(line), "scene %" PRId64 ": %s%s%s%s", json_int(p, "scene_id", -1),
                         st ? st : "?", reason ? " (" : "", reason ? reason : "", reason ? ")" : "");
        } else if (strcmp(m->method, "camera.state") == 0) {
                const char *st = json_str(p, "state"), *model = json_str(p, "model"), *serial = json_str(p, "serial");
                snprintf(line, sizeof(line), "camera %s%s%s%s%s", st ? st : "?", model ? ": " : "",
                         model ? model : "", serial ? " " : "", serial ? serial : "");
        } else if (strcmp(m->method, "job.progress") == 0) {
                double prog = 0;
                json_num(p, "progress", &prog);
                const char *kind = json_str(p, "kind"), *stage = json_str(p, "stage");
                int64_t sid = json_int(p, "scene_id", -1);
                char sc[48] = "";
                /* The stage usually names the scene already ("scene 7: depth-median"). */
                if (sid > 0 && !(stage && strncmp(stage, "scene ", 6) == 0))
                        snprintf(sc, sizeof(sc), ", scene %" PRId64, sid);
                snprintf(line, sizeof(line), "job %" PRId64 " (%s): %s%s%s%s", json_int(p, "job_id", -1),
                         kind ? kind : "?", fmt_percent(prog, 0, b, sizeof(b)), sc, stage ? ", " : "",
                         stage ? stage : "");
        } else if (strcmp(m->method, "job.log") == 0) {
                const char *kind = json_str(p, "kind"), *lv = json_str(p, "level"), *msg = json_str(p, "message");
                snprintf(line, sizeof(line), "job %" PRId64 " (%s) %s: %s", json_int(p, "job_id", -1), kind ? kind : "?",
                         lv ? lv : "?", msg ? msg : "");
        } else if (strcmp(m->method, "job.state") == 0) {
                const char *kind = json_str(p, "kind"), *st = json_str(p, "state"), *err = json_str(p, "error");
                const cJSON *res = cJSON_GetObjectItemCaseSensitive(p, "result");
                char summary[512] = "";
                if (st && strcmp(st, "done") == 0 && res && !cJSON_IsNull(res))
                        job_result_summary(res, summary, sizeof(summary));
                snprintf(line, sizeof(line), "job %" PRId64 " (%s): %s%s%s%s%s", json_int(p, "job_id", -1),
                         kind ? kind : "?", st ? st : "?", err || *summary ? ": " : "", err ? err : "",
                         err && *summary ? "; " : "", summary);
        } else {
                char *s = p ? cJSON_PrintUnformatted(p) : NULL;
                snprintf(line, sizeof(line), "%s", s ? s : "");
                free(s);
        }
        char *e = str_escape(line), *me = str_escape(m->method);
        printf("%s %-15s %s\n", ts, me ? me : "", e ? e : "");
        free(e);
        free(me);
}

static int verb_monitor(int argc, char **argv) {
        rpc_client *c = NULL;
        rpc_msg *m = NULL;
        int r = connect_daemon(&c, false);
        if (r != EXIT_OK)
                return r;
        cJSON *params = NULL;
        if (argc > 0) {
                params = cJSON_CreateObject();
                cJSON *topics = cJSON_AddArrayToObject(params, "topics");
                for (int i = 0; i < argc; i++)
                        cJSON_AddItemToArray(topics, cJSON_CreateString(argv[i]));
        }
        static const int sigs[] = { SIGINT, SIGTERM };
        trap_signals(c, sigs, RSD_ARRAY_SIZE(sigs));
        r = rpc_call(c, "events.subscribe", params, &m);
        if (r != 0) {
                r = call_failed(c, r);
                goto finish;
        }
        if (!arg_json && isatty(STDERR_FILENO)) {
                char topics[256] = "";
                size_t len = 0;
                const cJSON *t;
                cJSON_ArrayForEach(t, cJSON_GetObjectItemCaseSensitive(m->result, "topics"))
                        if (cJSON_IsString(t) && len < sizeof(topics))
                                len += (size_t)snprintf(topics + len, sizeof(topics) - len, "%s%s", len ? ", " : "",
                                                        t->valuestring);
                char *e = str_escape(topics);
                fprintf(stderr, "Monitoring %s events of rsdd at %s; press Ctrl-C to stop.\n", e ? e : "",
                        socket_path());
                free(e);
        }
        m = rpc_msg_free(m);
        for (;;) {
                if (got_signal)
                        break;
                r = rpc_next_notification(c, true, &m);
                if (r == -EINTR)
                        continue;
                if (r == -ECONNRESET) {
                        fprintf(stderr, "rsdctl: %s\n", c->errmsg);
                        r = EXIT_OK;
                        break;
                }
                if (r < 0) {
                        r = call_failed(c, r);
                        goto finish;
                }
                if (arg_json) {
                        cJSON_DeleteItemFromObjectCaseSensitive(m->json, "jsonrpc");
                        char *s = cJSON_PrintUnformatted(m->json);
                        if (s)
                                puts(s);
                        free(s);
                } else
                        print_event(m);
                fflush(stdout);
                m = rpc_msg_free(m);
        }
        r = EXIT_OK;
finish:
        rpc_msg_free(m);
        rpc_client_free(c);
        return r;
}

/* ---- main ---- */

int main(int argc, char **argv) {
        /* For display widths only (output passes the daemon's UTF-8 through): fall back
         * to C.UTF-8 when the environment's locale is not UTF-8. */
        setlocale(LC_CTYPE, "");
        if (strcmp(nl_langinfo(CODESET), "UTF-8") != 0)
                setlocale(LC_CTYPE, "C.UTF-8");

        int r = parse_options(argc, argv, NULL, true);
        if (r != 0)
                return r;
        if (arg_list_commands) {
                for (size_t i = 0; i < RSD_ARRAY_SIZE(verbs); i++)
                        puts(verbs[i].name);
                return EXIT_OK;
        }
        int rest_argc = argc - optind;
        char **rest = argv + optind;
        const verb *v;
        int consumed = 0;
        if (rest_argc == 0) {
                if (arg_help) {
                        help_main();
                        return EXIT_OK;
                }
                if (arg_list_options) {
                        list_option_names(global_options, RSD_ARRAY_SIZE(global_options));
                        return EXIT_OK;
                }
                if (arg_version)
                        return do_version();
                fprintf(stderr, "Usage: rsdctl [OPTIONS...] COMMAND [ARGS...]\n\nCommands:\n");
                print_commands(stderr, NULL);
                return usage_error(NULL, "no command given");
        } else {
                v = find_verb(rest_argc, rest, &consumed);
                if (!v) {
                        if (is_group(rest[0])) {
                                if (arg_help || (rest_argc > 1 && strcmp(rest[1], "--help") == 0)) {
                                        help_group(rest[0]);
                                        return EXIT_OK;
                                }
                                if (rest_argc > 1 && rest[1][0] != '-')
                                        usage_error(rest[0], "unknown command '%s %s'", rest[0], rest[1]);
                                else
                                        usage_error(rest[0], "'%s' needs a subcommand", rest[0]);
                                fprintf(stderr, "\n%s subcommands:\n", rest[0]);
                                print_commands(stderr, rest[0]);
                                return EXIT_USAGE;
                        }
                        return usage_error(NULL, "unknown command '%s'", rest[0]);
                }
        }

        /* Second pass: the command's arguments with the global and the command's options.
         * argv[0] of the sub-vector is a placeholder that getopt skips. */
        int sub_argc = rest_argc - consumed + 1;
        char **sub = calloc((size_t)sub_argc + 1, sizeof(char *));
        if (!sub) {
                fprintf(stderr, "rsdctl: out of memory\n");
                return EXIT_CONNECT;
        }
        sub[0] = argv[0];
        for (int i = 1; i < sub_argc; i++)
                sub[i] = rest[consumed + i - 1];
        r = parse_options(sub_argc, sub, v, false);
        if (r != 0)
                goto finish;
        if (arg_list_options) {
                list_option_names(global_options, RSD_ARRAY_SIZE(global_options));
                list_option_names(v->options, v->n_options);
                goto finish;
        }
        if (arg_help) {
                help_verb(v);
                goto finish;
        }
        if (arg_version) {
                r = do_version();
                goto finish;
        }
        unsigned nargs = (unsigned)(sub_argc - optind);
        if (nargs < v->min_args || nargs > v->max_args) {
                if (v->max_args == 0)
                        r = usage_error(v->name, "'%s' takes no arguments", v->name);
                else if (nargs < v->min_args)
                        r = usage_error(v->name, "'%s' needs %s", v->name, v->args);
                else
                        r = usage_error(v->name, "too many arguments for '%s' (expected %s)", v->name, v->args);
                goto finish;
        }
        r = v->run((int)nargs, sub + optind);
        if (fflush(stdout) != 0 || ferror(stdout)) {
                fprintf(stderr, "rsdctl: cannot write to stdout: %s\n", strerror(errno));
                if (r == EXIT_OK)
                        r = EXIT_CONNECT;
        }
finish:
        free(sub);
        return r;
}
