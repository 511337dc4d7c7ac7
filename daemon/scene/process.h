/* Background jobs on scenes: consolidation into proxy ground truth ("process") and import
 * of existing recordings ("import"). Both run on the job worker (daemon/jobs). */
#pragma once
#include "daemon/jobs/jobs.h"

int rsd_process_run(rsd_job_ctx *c);
int rsd_import_run(rsd_job_ctx *c);

/* The proxy ground truth of a processed scene as stored (buffers malloc'd). */
typedef struct rsd_scene_gt {
        int width, height;
        float *proxy_gt;        /* metres */
        float *median;          /* depth units */
        uint16_t *valid_count;
        uint8_t *pixel_class;
        uint8_t *closed_mask;
        void *color_median_png;
        size_t color_median_len;
        void *ir_median_png;    /* Y8 PNG, NULL when the frames had no IR */
        size_t ir_median_len;
        cJSON *summary, *params;
} rsd_scene_gt;

/* -ENOENT when the scene is not processed. */
int rsd_scene_gt_load(rsd_store *s, int64_t scene_id, rsd_scene_gt *ret);
void rsd_scene_gt_free(rsd_scene_gt *g);
/* The simulator's clean depth of a scene (metres), -ENOENT when none was stored. */
int rsd_scene_truth_load(rsd_store *s, int64_t scene_id, int *ret_w, int *ret_h, float **ret);
int rsd_scene_truth_save(rsd_store *s, int64_t scene_id, int w, int h, const float *depth_m);

/* Decodes a stored frame: depth (Z16) and colour (RGB8, NULL when absent). */
int rsd_scene_frame_decode(rsd_store *s, int64_t scene_id, int index, int width, int height,
                           uint16_t **ret_depth, uint8_t **ret_color);
/* Decodes a stored frame's left IR (Y8, width·height, malloc'd): -ENODATA when the frame has
 * none, -ENOENT when there is no such frame, -EBADMSG when it is not a width×height Y8 PNG. */
int rsd_scene_frame_decode_ir(rsd_store *s, int64_t scene_id, int index, int width, int height,
                              uint8_t **ret_ir);
