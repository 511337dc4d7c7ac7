/* rsdd: the rsd capture daemon. One libuv loop; see README.md and proto/PROTOCOL.md. */
#include <errno.h>
#include <getopt.h>
#include <libusb.h>
#include <limits.h>
#include <malloc.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <unistd.h>

#include "common/log.h"
#include "common/util.h"
#include "daemon/daemon.h"
#include "daemon/device/usb/usb_camera.h"
#include "daemon/jobs/jobs.h"
#include "daemon/store/checkpoint.h"
#include "daemon/model/model_jobs.h"
#include "daemon/augment/augment.h"
#include "daemon/nn/nn.h"
#include "daemon/vae/vae_train.h"
#include "daemon/noise/effects.h"
#include "daemon/notify.h"
#include "daemon/rpc.h"
#include "daemon/scene/process.h"
#include "daemon/scene/recorder.h"

typedef struct rsd_main {
        rsd_daemon d;
        uv_signal_t sigterm, sigint;
        uv_timer_t watchdog;
        bool watchdog_on;
        rsd_store_checkpointer *checkpointer;
} rsd_main;

static void help(void) {
        printf("Usage: rsdd [OPTIONS]\n"
               "\n"
               "The rsd capture daemon: owns a RealSense D415/D435 camera (or the simulator), records\n"
               "static scenes into an SQLite database and serves JSON-RPC on a Unix socket\n"
               "(protocol: proto/PROTOCOL.md; client: rsdctl).\n"
               "\n"
               "Options:\n"
               "  --socket PATH            listen on PATH (default: $RUNTIME_DIRECTORY/rsd.sock under\n"
               "                           systemd, /run/rsd/rsd.sock as root, else\n"
               "                           $XDG_RUNTIME_DIR/rsd.sock); a socket passed by systemd socket\n"
               "                           activation (LISTEN_FDS) takes precedence\n"
               "  --db PATH                the database (default: $STATE_DIRECTORY/rsd.db, else ./rsd.db)\n"
               "  --camera sim|usb|auto    camera source: sim, the simulator; usb, the first connected\n"
               "                           RealSense D415/D435/D435i/D455 over libusb (an error if none);\n"
               "                           auto (default), the same: a connected D4xx, else an error, as\n"
               "                           rsdd never falls back to the simulator by itself. The camera\n"
               "                           needs the udev rule systemd/60-rsd.rules (group rsd); uvcvideo\n"
               "                           is detached from it while rsdd holds it\n"
               "  --db-max-bytes BYTES     cap the database at BYTES; a recording that would grow it\n"
               "                           further fails as on a full disk (default: no cap)\n"
               "  --max-line BYTES         longest request line accepted (default 16777216)\n"
               "  --client-queue-limit BYTES\n"
               "                           output queued per client before a client that does not read\n"
               "                           its events is disconnected (default 67108864)\n"
               "  --max-clients N          concurrent connections (default 64)\n"
               "  --job-workers N          background jobs that run at once (default 2, 1..16)\n"
               "  --max-training-jobs N    of them, training jobs (default 1; 0: no limit)\n"
               "  -v, --verbose            debug logging\n"
               "  --list-methods           print the JSON-RPC methods and exit\n"
               "  -h, --help               this help\n"
               "  --version                print the version\n"
               "\n"
               "Simulator (--camera sim):\n"
               "  --sim-model D415|D435    model to simulate (default D435)\n"
               "  --sim-seed N             seed; equal seeds give byte-identical recordings (default 1)\n"
               "  --sim-width W, --sim-height H, --sim-fps F\n"
               "                           default mode (D435 848x480@30, D415 1280x720@30)\n"
               "  --sim-scene-per-recording\n"
               "                           each recording shows a new procedural scene\n"
               "  --sim-disturb SPEC       scripted disturbances, frame indices from each recording's\n"
               "                           start, comma-separated, e.g. motion@50+5,unplug@120:\n"
               "                           motion@START+COUNT (an object crosses the view) and\n"
               "                           lighting@START+COUNT[:GAIN] (colour x GAIN) in every recording;\n"
               "                           drop@START+COUNT (frames lost); unplug@FRAME[:MS] and\n"
               "                           error@FRAME fire once, in the first recording reaching FRAME\n"
               "  --sim-replug-ms MS       after an unplug, re-attach after MS ms (default 1000; -1 never)\n"
               "  --sim-effects LIST       take the depth noise from the effect library instead of the\n"
               "                           built-in simulation: effect ids, comma-separated; \"default\"\n"
               "                           is the default model's set (%s),\n"
               "                           e.g. default,low_albedo_dropout (--list-effects shows them)\n"
               "  --sim-effect-params LIST parameter overrides for --sim-effects, e.g.\n"
               "                           low_albedo_dropout.i50=0.1,axial_noise.s=0.12\n"
               "  --sim-truth library|alt  where the depth noise of --sim-effects comes from. library\n"
               "                           (default): the effect library itself. alt: a second,\n"
               "                           independent truth whose functional forms were designed apart\n"
               "                           from the library and deliberately differ from it (noise\n"
               "                           growing with range, a soft band edge, shadows that spread,\n"
               "                           flying pixels at depth edges, block-wise textureless loss;\n"
               "                           see daemon/device/sim_truth_alt.h), so that diagnosing a\n"
               "                           missing effect can be tested on data the fitted model did\n"
               "                           not make. With alt, --sim-effects only names what is hidden:\n"
               "                           default (the alt base, always on) plus any of\n"
               "                           low_albedo_dropout, grazing_dropout, edge_flying_pixels,\n"
               "                           range_limit, specular_dropout, textureless_dropout; without\n"
               "                           --sim-effects, the alt base only. Its strengths are fixed\n"
               "                           (no --sim-effect-params)\n"
               "  --list-effects           print the effect library (id, parameters, cause) and exit\n"
               "\n"
               "Signals: SIGTERM and SIGINT stop the daemon cleanly (a recording in progress is marked\n"
               "failed). systemd: Type=notify (READY=1, STATUS=, STOPPING=1, WATCHDOG=1).\n"
               "Logs go to stderr with syslog priority prefixes (<3> error ... <7> debug).\n",
               RSD_NOISE_DEFAULT_EFFECTS);
}

/* The effect library, for --sim-effects users: one block per effect. */
static void list_effects(void) {
        for (int i = 0; i < rsd_effect_count(); i++) {
                const rsd_effect_desc *e = rsd_effect_at(i);
                printf("%s%s\n  %s\n", e->id, e->baseline ? " (naive baseline)" : "", e->cause);
                for (int j = 0; j < e->n_params; j++) {
                        const rsd_effect_param *p = &e->params[j];
                        printf("  %s.%s [%s] D415 %g (%g..%g), D435 %g (%g..%g)\n", e->id, p->name, p->unit,
                               p->def[RSD_NOISE_D415], p->lo[RSD_NOISE_D415], p->hi[RSD_NOISE_D415],
                               p->def[RSD_NOISE_D435], p->lo[RSD_NOISE_D435], p->hi[RSD_NOISE_D435]);
                }
        }
}

enum {
        ARG_SOCKET = 0x100, ARG_DB, ARG_DB_MAX, ARG_CAMERA, ARG_MAX_LINE, ARG_QUEUE_LIMIT, ARG_MAX_CLIENTS,
        ARG_LIST_METHODS, ARG_VERSION, ARG_SIM_MODEL, ARG_SIM_SEED, ARG_SIM_WIDTH, ARG_SIM_HEIGHT,
        ARG_SIM_FPS, ARG_SIM_SCENE_PER_REC, ARG_SIM_DISTURB, ARG_SIM_REPLUG,
        ARG_SIM_EFFECTS, ARG_SIM_EFFECT_PARAMS, ARG_LIST_EFFECTS, ARG_JOB_WORKERS, ARG_MAX_TRAINING,
        ARG_SIM_TRUTH,
};

static int parse_size(const char *s, const char *opt, unsigned long long min, unsigned long long max,
                      unsigned long long *out) {
        char *end;
        errno = 0;
        unsigned long long v = strtoull(s, &end, 10);
        if (errno || end == s || *end || v < min || v > max || s[0] == '-') {
                fprintf(stderr, "rsdd: %s must be an integer from %llu to %llu, not \"%s\"\n", opt, min, max, s);
                return -EINVAL;
        }
        *out = v;
        return 0;
}

/* Returns 1 to go on, 0 to exit successfully, < 0 on a usage error. */
static int parse_args(int argc, char **argv, rsd_options *o) {
        static const struct option opts[] = {
                {"socket", required_argument, NULL, ARG_SOCKET},
                {"db", required_argument, NULL, ARG_DB},
                {"db-max-bytes", required_argument, NULL, ARG_DB_MAX},
                {"camera", required_argument, NULL, ARG_CAMERA},
                {"max-line", required_argument, NULL, ARG_MAX_LINE},
                {"client-queue-limit", required_argument, NULL, ARG_QUEUE_LIMIT},
                {"max-clients", required_argument, NULL, ARG_MAX_CLIENTS},
                {"job-workers", required_argument, NULL, ARG_JOB_WORKERS},
                {"max-training-jobs", required_argument, NULL, ARG_MAX_TRAINING},
                {"verbose", no_argument, NULL, 'v'},
                {"list-methods", no_argument, NULL, ARG_LIST_METHODS},
                {"help", no_argument, NULL, 'h'},
                {"version", no_argument, NULL, ARG_VERSION},
                {"sim-model", required_argument, NULL, ARG_SIM_MODEL},
                {"sim-seed", required_argument, NULL, ARG_SIM_SEED},
                {"sim-width", required_argument, NULL, ARG_SIM_WIDTH},
                {"sim-height", required_argument, NULL, ARG_SIM_HEIGHT},
                {"sim-fps", required_argument, NULL, ARG_SIM_FPS},
                {"sim-scene-per-recording", no_argument, NULL, ARG_SIM_SCENE_PER_REC},
                {"sim-disturb", required_argument, NULL, ARG_SIM_DISTURB},
                {"sim-replug-ms", required_argument, NULL, ARG_SIM_REPLUG},
                {"sim-effects", required_argument, NULL, ARG_SIM_EFFECTS},
                {"sim-effect-params", required_argument, NULL, ARG_SIM_EFFECT_PARAMS},
                {"list-effects", no_argument, NULL, ARG_LIST_EFFECTS},
                {"sim-truth", required_argument, NULL, ARG_SIM_TRUTH},
                {0},
        };
        unsigned long long v;
        const char *sim_effects = NULL, *sim_effect_params = NULL;
        bool sim_truth_alt = false;
        int c, k;
        while ((c = getopt_long(argc, argv, "vh", opts, NULL)) >= 0) {
                switch (c) {
                case ARG_SOCKET: free(o->socket_path); o->socket_path = strdup(optarg); break;
                case ARG_DB: free(o->db_path); o->db_path = strdup(optarg); break;
                case ARG_CAMERA:
                        if (strcmp(optarg, "sim") == 0) o->camera = RSD_CAMERA_SIM;
                        else if (strcmp(optarg, "usb") == 0) o->camera = RSD_CAMERA_USB;
                        else if (strcmp(optarg, "auto") == 0) o->camera = RSD_CAMERA_AUTO;
                        else {
                                fprintf(stderr, "rsdd: --camera must be sim, usb or auto, not \"%s\"\n", optarg);
                                return -EINVAL;
                        }
                        break;
                case ARG_DB_MAX:
                        if (parse_size(optarg, "--db-max-bytes", 65536, 1ull << 50, &v) < 0) return -EINVAL;
                        o->db_max_bytes = v;
                        break;
                case ARG_JOB_WORKERS:
                        if (parse_size(optarg, "--job-workers", 1, 16, &v) < 0) return -EINVAL;
                        o->job_workers = (int)v;
                        break;
                case ARG_MAX_TRAINING:
                        if (parse_size(optarg, "--max-training-jobs", 0, 16, &v) < 0) return -EINVAL;
                        o->max_training_jobs = (int)v;
                        break;
                case ARG_MAX_LINE:
                        if (parse_size(optarg, "--max-line", 1024, 1ull << 31, &v) < 0) return -EINVAL;
                        o->max_line = v;
                        break;
                case ARG_QUEUE_LIMIT:
                        if (parse_size(optarg, "--client-queue-limit", 1024, 1ull << 34, &v) < 0) return -EINVAL;
                        o->client_queue_limit = v;
                        break;
                case ARG_MAX_CLIENTS:
                        if (parse_size(optarg, "--max-clients", 1, 100000, &v) < 0) return -EINVAL;
                        o->max_clients = (int)v;
                        break;
                case 'v': o->verbose = true; break;
                case ARG_LIST_METHODS:
                        for (int i = 0; rsd_rpc_method_name(i); i++)
                                printf("%s\n", rsd_rpc_method_name(i));
                        return 0;
                case 'h': help(); return 0;
                case ARG_VERSION: printf("rsdd %s (protocol %d)\n", RSD_VERSION, RSD_PROTOCOL_VERSION); return 0;
                case ARG_SIM_MODEL:
                        if (strcmp(optarg, "D415") != 0 && strcmp(optarg, "D435") != 0) {
                                fprintf(stderr, "rsdd: --sim-model must be D415 or D435, not \"%s\"\n", optarg);
                                return -EINVAL;
                        }
                        snprintf(o->sim.model, sizeof(o->sim.model), "%s", optarg);
                        break;
                case ARG_SIM_SEED:
                        if (parse_size(optarg, "--sim-seed", 0, ULLONG_MAX, &v) < 0) return -EINVAL;
                        o->sim.seed = v;
                        break;
                case ARG_SIM_WIDTH:
                        if (parse_size(optarg, "--sim-width", 16, 4096, &v) < 0) return -EINVAL;
                        o->sim.mode.width = (int)v;
                        break;
                case ARG_SIM_HEIGHT:
                        if (parse_size(optarg, "--sim-height", 16, 4096, &v) < 0) return -EINVAL;
                        o->sim.mode.height = (int)v;
                        break;
                case ARG_SIM_FPS:
                        if (parse_size(optarg, "--sim-fps", 1, 300, &v) < 0) return -EINVAL;
                        o->sim.mode.fps = (int)v;
                        break;
                case ARG_SIM_SCENE_PER_REC: o->sim.scene_per_recording = true; break;
                case ARG_SIM_DISTURB:
                        k = rsd_sim_options_parse_disturb(&o->sim, optarg);
                        if (k < 0) {
                                fprintf(stderr, "rsdd: cannot parse --sim-disturb \"%s\": expected e.g. "
                                        "motion@50+5,lighting@100+10,unplug@120\n", optarg);
                                return -EINVAL;
                        }
                        break;
                case ARG_SIM_REPLUG: {
                        char *end;
                        long ms = strtol(optarg, &end, 10);
                        if (*end || end == optarg || ms < -1 || ms > 3600000) {
                                fprintf(stderr, "rsdd: --sim-replug-ms must be -1 or 0..3600000\n");
                                return -EINVAL;
                        }
                        o->sim.replug_after_ms = (int)ms;
                        break;
                }
                case ARG_SIM_EFFECTS: sim_effects = optarg; break;
                case ARG_SIM_EFFECT_PARAMS: sim_effect_params = optarg; break;
                case ARG_LIST_EFFECTS: list_effects(); return 0;
                case ARG_SIM_TRUTH:
                        if (strcmp(optarg, "alt") == 0) sim_truth_alt = true;
                        else if (strcmp(optarg, "library") == 0) sim_truth_alt = false;
                        else {
                                fprintf(stderr, "rsdd: --sim-truth must be library or alt, not \"%s\"\n", optarg);
                                return -EINVAL;
                        }
                        break;
                default:
                        fprintf(stderr, "Try 'rsdd --help'.\n");
                        return -EINVAL;
                }
        }
        if (optind < argc) {
                fprintf(stderr, "rsdd: unexpected argument \"%s\"; try 'rsdd --help'\n", argv[optind]);
                return -EINVAL;
        }
        if (sim_truth_alt && sim_effect_params) {
                fprintf(stderr, "rsdd: --sim-effect-params applies to the library truth only; --sim-truth alt "
                        "has fixed built-in strengths\n");
                return -EINVAL;
        }
        if (sim_effect_params && !sim_effects) {
                fprintf(stderr, "rsdd: --sim-effect-params needs --sim-effects\n");
                return -EINVAL;
        }
        if (sim_truth_alt) {
                char err[320];
                k = rsd_sim_options_set_truth_alt(&o->sim, sim_effects ? sim_effects : "default", err, sizeof(err));
                if (k < 0) {
                        fprintf(stderr, "rsdd: --sim-truth alt --sim-effects \"%s\": %s\n",
                                sim_effects ? sim_effects : "default", err);
                        return -EINVAL;
                }
        } else if (sim_effects) {
                char err[160];
                /* after the loop: the defaults and bounds depend on --sim-model */
                k = rsd_sim_options_set_noise(&o->sim, sim_effects, sim_effect_params, err, sizeof(err));
                if (k < 0) {
                        fprintf(stderr, "rsdd: --sim-effects \"%s\"%s%s%s: %s\n", sim_effects,
                                sim_effect_params ? " --sim-effect-params \"" : "",
                                sim_effect_params ? sim_effect_params : "", sim_effect_params ? "\"" : "", err);
                        return -EINVAL;
                }
        }
        return 1;
}

static char *path_join(const char *dir, const char *name) {
        char *p;
        return asprintf(&p, "%s/%s", dir, name) < 0 ? NULL : p;
}

static char *default_socket_path(void) {
        const char *e = getenv("RUNTIME_DIRECTORY");
        if (e && *e)
                return path_join(strtok(strdupa(e), ":"), "rsd.sock");
        if (geteuid() == 0) {
                rsd_mkdir_p("/run/rsd", 0755);
                return strdup("/run/rsd/rsd.sock");
        }
        e = getenv("XDG_RUNTIME_DIR");
        if (e && *e)
                return path_join(e, "rsd.sock");
        return NULL;
}

static char *default_db_path(void) {
        const char *e = getenv("STATE_DIRECTORY");
        if (e && *e)
                return path_join(strtok(strdupa(e), ":"), "rsd.db");
        return strdup("rsd.db");
}

/* ---- camera ---- */

static void camera_on_frame(rsd_camera *cam, const rsd_frame *f, void *user) {
        rsd_recorder_on_frame(user, f);
}

static void camera_on_event(rsd_camera *cam, rsd_camera_event ev, int err, void *user) {
        rsd_daemon *d = user;
        rsd_camera_info info = {0};
        cam->ops->get_info(cam, &info);
        if (ev == RSD_CAMERA_STREAM_ERROR)
                log_error_errno(err, "camera %s %s: stream failed: %m", info.model, info.serial);
        else
                log_notice("camera %s %s: %s", info.model, info.serial,
                           ev == RSD_CAMERA_ATTACHED ? "attached" : "detached");
        rsd_recorder_camera_event(d, ev, err);
        /* what arrives may be another unit (a swapped camera): scenes from now on belong
         * to its row, with its serial and calibration */
        if (ev == RSD_CAMERA_ATTACHED && rsd_daemon_register_camera(d) < 0)
                log_warning("camera %s %s: cannot record it in the database, ignoring", info.model, info.serial);
        if (ev != RSD_CAMERA_STREAM_ERROR) {
                cJSON *p = cJSON_CreateObject();
                cJSON_AddStringToObject(p, "state", ev == RSD_CAMERA_ATTACHED ? "attached" : "detached");
                cJSON_AddStringToObject(p, "model", info.model);
                cJSON_AddStringToObject(p, "serial", info.serial);
                rsd_daemon_emit(d, RSD_TOPIC_CAMERA, "camera.state", p);
        }
        rsd_daemon_status_changed(d);
}

static int camera_open(rsd_daemon *d) {
        if (d->opt.camera == RSD_CAMERA_SIM) {
                int k = rsd_sim_camera_new(d->loop, &d->opt.sim, &d->camera);
                if (k < 0)
                        return log_error_errno(k, "cannot create the simulated camera: %m");
        } else {
                /* usb and auto alike: the first D4xx that opens (daemon/device/usb/), else an error */
                char err[512] = "";
                int k = rsd_usb_camera_new(d->loop, NULL, NULL, &d->camera, err, sizeof(err));
                if (k == -ENODEV && strncmp(err, "no RealSense", 12) == 0)
                        return log_error_errno(k, "no RealSense D4xx camera found on USB (vendor 0x8086); connect "
                                               "one, or run with --camera sim to use the simulator");
                if (k < 0)
                        return log_error_errno(k, "cannot use the RealSense camera: %s", err[0] ? err : strerror(-k));
        }
        rsd_camera_callbacks cb = {.on_frame = camera_on_frame, .on_event = camera_on_event, .user = d};
        rsd_camera_set_callbacks(d->camera, &cb);
        if (d->camera->ops->is_attached(d->camera)) {
                int k = rsd_daemon_register_camera(d);
                if (k < 0)
                        log_warning_errno(k, "cannot record the camera in the database: %m, ignoring");
        }
        rsd_camera_info info;
        if (d->camera->ops->get_info(d->camera, &info) == 0)
                log_info("camera: %s %s (%s), baseline %.1f mm", info.model, info.serial, info.driver,
                         info.baseline_m * 1000);
        return 0;
}

/* ---- lifecycle ---- */

static void on_handle_closed(uv_handle_t *h) {}

static void on_client_closed(rsd_client *c, void *user) {
        rsd_daemon *d = user;
        rsd_augment_client_closed(d->augment, c);   /* NULL-safe: after the stop there is none */
}

static void shutdown_daemon(rsd_main *m, const char *why) {
        rsd_daemon *d = &m->d;
        if (d->stopping)
                return;
        d->stopping = true;
        log_info("%s: stopping", why);
        rsd_notify("STOPPING=1");
        rsd_recorder_abort(d, "interrupted: rsdd is stopping");
        if (d->server)
                rsd_server_close(d->server);
        d->server = NULL;
        rsd_camera_destroy(d->camera);
        d->camera = NULL;
        rsd_jobs_free(d->jobs);   /* a running job is stopped and marked failed */
        d->jobs = NULL;
        rsd_augment_free(d->augment);
        d->augment = NULL;
        uv_close((uv_handle_t *)&m->sigterm, on_handle_closed);
        uv_close((uv_handle_t *)&m->sigint, on_handle_closed);
        if (m->watchdog_on)
                uv_close((uv_handle_t *)&m->watchdog, on_handle_closed);
        rsd_store_checkpointer_stop(m->checkpointer);
        m->checkpointer = NULL;
        /* The loop now runs until pending encodes and closes finish. */
}

static void on_signal(uv_signal_t *s, int signum) {
        shutdown_daemon(s->data, signum == SIGTERM ? "SIGTERM" : "SIGINT");
}

static void on_watchdog(uv_timer_t *t) {
        rsd_notify("WATCHDOG=1");
}

static int listen_socket(rsd_daemon *d) {
        const char *pid = getenv("LISTEN_PID"), *fds = getenv("LISTEN_FDS");
        if (pid && fds && strtol(pid, NULL, 10) == (long)getpid() && strtol(fds, NULL, 10) >= 1) {
                unsetenv("LISTEN_PID");
                unsetenv("LISTEN_FDS");
                unsetenv("LISTEN_FDNAMES");
                int k = rsd_server_listen_fd(d->server, 3);
                if (k < 0)
                        return log_error_errno(k, "cannot listen on the socket passed by systemd (fd 3): %s",
                                               uv_strerror(k));
                log_info("listening on %s (socket activation)", rsd_server_socket_desc(d->server));
                return 0;
        }
        char *path = d->opt.socket_path ? strdup(d->opt.socket_path) : default_socket_path();
        if (!path)
                return log_error_errno(-EINVAL, "no socket path: pass --socket PATH, or set XDG_RUNTIME_DIR");
        int k = rsd_server_listen_path(d->server, path);
        if (k == -EADDRINUSE)
                log_error("another rsdd is already listening on %s", path);
        else if (k == -EEXIST)
                log_error("%s exists and is not a socket; refusing to replace it", path);
        else if (k < 0)
                log_error("cannot listen on %s: %s", path, k > -4096 && k < 0 ? strerror(-k) : uv_strerror(k));
        else
                log_info("listening on %s", path);
        free(path);
        return k;
}

int main(int argc, char **argv) {
        static rsd_main m;
        rsd_daemon *d = &m.d;
        rsd_log_set_ident(NULL);
        rsd_sim_options_init(&d->opt.sim);
        d->opt.camera = RSD_CAMERA_AUTO;
        d->opt.max_line = 16u << 20;
        d->opt.client_queue_limit = 64u << 20;
        d->opt.max_clients = 64;
        d->opt.max_training_jobs = -1;
        int k = parse_args(argc, argv, &d->opt);
        if (k <= 0)
                return k < 0 ? 2 : 0;
        rsd_log_set_max_level(d->opt.verbose ? LOG_DEBUG : LOG_INFO);
        signal(SIGPIPE, SIG_IGN);
        /* Augmentation batches and decoded frames are 1-60 MB buffers made and freed many
         * times a second: left to glibc's defaults they are mmap'd and unmapped each time and
         * every page faults again (a third of an augmentation stream's time at 848x480). Kept
         * in the heap up to 64 MB apiece, with 256 MB of free heap kept, they are reused. */
        mallopt(M_MMAP_THRESHOLD, 64 << 20);
        mallopt(M_TRIM_THRESHOLD, 256 << 20);

        d->loop = uv_default_loop();
        d->started_wall = rsd_wall_time();
        d->started_usec = rsd_now_usec();
        int status = 1;

        d->db_path = d->opt.db_path ? strdup(d->opt.db_path) : default_db_path();
        char *err = NULL;
        k = rsd_store_open(d->db_path, rsd_migrations, rsd_migrations_count, &d->store, &err);
        if (k < 0) {
                log_error("%s", err ? err : "cannot open the database");
                free(err);
                goto out;
        }
        log_info("database %s (schema version %d)", d->db_path, rsd_store_schema_version(d->store));
        if (d->opt.db_max_bytes && (k = rsd_store_set_max_bytes(d->store, d->opt.db_max_bytes)) < 0)
                log_warning_errno(k, "cannot cap the database size: %m, ignoring");
        if ((k = rsd_store_checkpointer_start(d->loop, d->store, 1000, &m.checkpointer)) < 0)
                log_warning_errno(k, "cannot checkpoint the database off the loop: %m; the loop's own commits do it");
        k = rsd_store_recover(d->store);
        if (k > 0)
                log_warning("%d scene(s) were interrupted by an earlier stop and are now marked failed", k);
        else if (k < 0)
                log_warning_errno(k, "cannot check for interrupted scenes: %m, ignoring");

        /* what people wait for first: scenes become usable, then models; training last */
        static const rsd_job_kind job_kinds[] = {
                {"import", rsd_import_run, .priority = 20},
                {"process", rsd_process_run, .priority = 20},
                {"model_fit", rsd_model_fit_run, .priority = 10},
                {"model_compare", rsd_model_compare_run, .priority = 10},
                {"model_diagnose", rsd_model_diagnose_run, .priority = 10},
                {"vae_train", rsd_vae_train_run, .resumable = true, .group = RSD_JOB_GROUP_TRAINING},
        };
        /* the network's threads (daemon/nn): every core, below the loop's priority; set once,
         * before any job computes */
        rsd_nn_set_threads(0);
        rsd_jobs_config jc;
        rsd_jobs_config_init(&jc);
        if (d->opt.job_workers > 0)
                jc.workers = d->opt.job_workers;
        if (d->opt.max_training_jobs >= 0)
                jc.group_limit[RSD_JOB_GROUP_TRAINING] = d->opt.max_training_jobs;
        if (rsd_jobs_new(d, job_kinds, RSD_ARRAY_SIZE(job_kinds), &jc, &d->jobs) < 0)
                goto out;

        if (rsd_augment_new(d, &d->augment) < 0)
                goto out;
        if (camera_open(d) < 0)
                goto out;

        rsd_server_config cfg = {
                .max_line = d->opt.max_line, .client_queue_limit = d->opt.client_queue_limit,
                .max_clients = d->opt.max_clients, .dispatch = rsd_rpc_dispatch, .user = d,
                .client_closed = on_client_closed,
        };
        if (rsd_server_new(d->loop, &cfg, &d->server) < 0 || listen_socket(d) < 0)
                goto out;

        uv_signal_init(d->loop, &m.sigterm);
        uv_signal_init(d->loop, &m.sigint);
        m.sigterm.data = m.sigint.data = &m;
        uv_signal_start(&m.sigterm, on_signal, SIGTERM);
        uv_signal_start(&m.sigint, on_signal, SIGINT);
        unsigned long long wd = rsd_watchdog_usec();
        if (wd > 0) {
                /* Pinging from a loop timer means a stuck loop stops the pings. */
                uv_timer_init(d->loop, &m.watchdog);
                uv_timer_start(&m.watchdog, on_watchdog, 0, RSD_MAX(wd / 2000, 1));
                m.watchdog_on = true;
        }
        rsd_notify("READY=1");
        rsd_daemon_status_changed(d);
        log_info("rsdd %s ready", RSD_VERSION);

        uv_run(d->loop, UV_RUN_DEFAULT);
        status = 0;
out:
        if (!d->stopping) {   /* a start-up failure: close what was opened */
                if (d->server)
                        rsd_server_close(d->server);
                rsd_camera_destroy(d->camera);
                rsd_jobs_free(d->jobs);
                rsd_augment_free(d->augment);
                d->augment = NULL;
                rsd_store_checkpointer_stop(m.checkpointer);
                uv_run(d->loop, UV_RUN_DEFAULT);
        }
        rsd_store_close(d->store);
        k = uv_loop_close(d->loop);
        if (k < 0)
                log_warning("the loop still had open handles at exit (%s)", uv_strerror(k));
        free(d->db_path);
        free(d->opt.socket_path);
        free(d->opt.db_path);
        if (status == 0)
                log_info("stopped");
        return status;
}
