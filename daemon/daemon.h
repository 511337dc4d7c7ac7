/* The daemon's shared state: one per process, owned by main.c, lives on the loop thread. */
#pragma once
#include <cJSON.h>
#include <stdbool.h>
#include <stdint.h>
#include <uv.h>

#include "daemon/device/camera.h"
#include "daemon/device/sim.h"
#include "daemon/server.h"
#include "daemon/store/store.h"

typedef enum rsd_camera_kind {
        RSD_CAMERA_AUTO,
        RSD_CAMERA_SIM,
        RSD_CAMERA_USB,
} rsd_camera_kind;

typedef struct rsd_options {
        char *socket_path;           /* NULL: default (see rsd_default_socket_path) */
        char *db_path;
        rsd_camera_kind camera;
        rsd_sim_options sim;
        size_t max_line;
        size_t client_queue_limit;
        int max_clients;
        uint64_t db_max_bytes;       /* 0 = no cap */
        int job_workers;             /* 0: the default (2) */
        int max_training_jobs;       /* -1: the default (1); 0: no limit */
        bool verbose;
} rsd_options;

typedef struct rsd_recorder rsd_recorder;
typedef struct rsd_jobs rsd_jobs;
typedef struct rsd_augment rsd_augment;

typedef struct rsd_daemon {
        uv_loop_t *loop;
        rsd_options opt;
        rsd_store *store;
        rsd_server *server;
        rsd_camera *camera;          /* NULL when no source exists */
        int64_t camera_db_id;        /* cameras.id once known, else 0 */
        rsd_recorder *recorder;      /* the recording in progress, or NULL */
        int recording_active;        /* recorder != NULL, for other threads (__atomic) */
        rsd_jobs *jobs;              /* background jobs (import, processing) */
        rsd_augment *augment;        /* online augmentation streams */
        double started_wall;
        uint64_t started_usec;
        bool stopping;
        char *db_path;               /* resolved */
} rsd_daemon;

/* Sends a notification to every client subscribed to topic. Takes params. */
void rsd_daemon_emit(rsd_daemon *d, unsigned topic, const char *method, cJSON *params);
/* The params of a scene.state notification (reason may be NULL). */
cJSON *rsd_scene_state_params(int64_t scene_id, const char *state, const char *reason);
/* Re-sends systemd's STATUS= line after a state change. */
void rsd_daemon_status_changed(rsd_daemon *d);
/* Records the camera in the database (on attach), setting camera_db_id. */
int rsd_daemon_register_camera(rsd_daemon *d);
