/* A processed scene as the noise model sees it: its camera, proxy ground truth, per-pixel
 * features, and its kept frames streamed one depth image at a time (the stack is never held).
 * Runs on the job worker with the worker's own store connection. */
#pragma once
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "daemon/noise/effects.h"
#include "daemon/noise/features.h"
#include "daemon/store/store.h"

typedef struct rsd_noise_scene {
        int64_t id;
        int width, height;
        char label[64];
        char camera_model[16];          /* as recorded: "D435", "D415", ... */
        bool camera_known;              /* camera_model is a D415 or D435 */
        rsd_noise_camera cam;           /* the scene's own calibration */
        float *gt_m;                    /* proxy GT, metres, 0 = hole */
        uint8_t *pixel_class;           /* rsd_pixel_class */
        uint8_t *color;                 /* colour median RGB8, or NULL */
        uint8_t *ir;                    /* left-IR median Y8, or NULL (recorded without IR) */
        rsd_features feat;
        int n_kept;                     /* frames the consolidation kept */
        size_t gt_pixels;               /* pixels with a GT depth */
} rsd_noise_scene;

/* Which depth the residuals and features are taken against: the consolidation's proxy GT
 * (what a real rig has), or the simulator's clean depth of a simulated recording (an
 * independent GT: a median GT absorbs static errors such as edge fattening, effects.md §5.1). */
typedef enum rsd_noise_gt {
        RSD_NOISE_GT_PROXY,
        RSD_NOISE_GT_TRUTH,
} rsd_noise_gt;

/* -ENOENT: no such scene; -ENODATA: not processed (no proxy GT), or no simulator truth for
 * RSD_NOISE_GT_TRUTH; -EINVAL: no kept frame; storage errors as negative errnos. errbuf gets
 * a sentence for the job's error. The scene must be processed either way (its kept frames). */
int rsd_noise_scene_load(rsd_store *s, int64_t scene_id, rsd_noise_gt gt, rsd_noise_scene *ret, char *errbuf,
                         size_t errlen);
void rsd_noise_scene_free(rsd_noise_scene *sc);
/* A scene from a clean RGB-D image a client sent (no recording, no kept frames): depth in
 * metres (0 = hole), colour RGB8 or NULL; takes both buffers (freed on error too). Every
 * pixel with depth counts as measured. */
int rsd_noise_scene_from_image(const rsd_noise_camera *cam, float *depth_m, uint8_t *color, rsd_noise_scene *ret);

/* Calls fn for every kept frame (Z16, width·height) in index order; decodes in batches on
 * two threads. fn returns 0 to go on, or a negative value that stops and is returned. */
typedef int (*rsd_noise_frame_fn)(const uint16_t *z16, int index, void *user);
int rsd_noise_scene_frames(rsd_store *s, const rsd_noise_scene *sc, rsd_noise_frame_fn fn, void *user);

/* Processed scenes (scene_gt rows) with this label (NULL: any), oldest first; *ret malloc'd. */
int rsd_noise_scene_ids(rsd_store *s, const char *label, int64_t **ret, int *ret_n);
