/* Training data of the VAE: processed scenes at the network's size (thesis §4.3.1).
 *
 * Per scene the condition (4×S×S: R, G, B of the colour median and the GT depth, bilinear,
 * scaled to [−1, 1] as vae.h says) and per kept frame its target: the residual (measured −
 * GT)/10 m, 0 at dropout and where the GT has a hole, clipped to [−1, 1], resized bilinearly
 * (float, never quantised), and the dropout mask, resized nearest. All of it is prepared
 * once and held in memory (S²·5 bytes a frame: 20 KB at 64, 320 KB at 256), within a budget.
 * A batch is a list of (scene, frame) pairs; soft dropout labels are drawn per batch. */
#pragma once
#include <stddef.h>
#include <stdint.h>

#include "daemon/model/dataset.h"

#define RSD_VAE_RESIDUAL_SCALE_M 10.0   /* residual and depth in units of 10 m (the thesis's) */
#define RSD_VAE_SOFT_LABEL 0.1f         /* dropout labels perturbed uniformly in ±0.1, clipped */

typedef struct rsd_vae_scene_data {
        int64_t id;
        int n_frames;
        float *cond;            /* 4×S×S */
        float *residual;        /* n_frames×S×S */
        uint8_t *dropout;       /* n_frames×S×S, 1 = dropped out */
} rsd_vae_scene_data;

typedef struct rsd_vae_dataset {
        int size;
        int n_scenes;
        rsd_vae_scene_data *scenes;
        int64_t n_frames;
        size_t bytes;
        size_t budget;          /* bytes; adding beyond it fails with -E2BIG */
} rsd_vae_dataset;

/* The condition of a scene: gt_m (metres, 0 = hole) and rgb (RGB8 or NULL: mid grey) at w×h
 * into out (4×S×S). Used for training and generation alike. */
int rsd_vae_condition(int size, const float *gt_m, const uint8_t *rgb, int w, int h, float *out);

/* The target of one measured frame: z16 (w×h, 0 = dropout, depth_scale metres per unit)
 * against gt_m into residual (S×S floats) and dropout (S×S, 1 = dropped out). scratch: w·h
 * floats and w·h bytes, or NULL (allocated here). */
int rsd_vae_target(int size, const uint16_t *z16, double depth_scale, const float *gt_m, int w, int h,
                   float *residual, uint8_t *dropout, float *scratch_f, uint8_t *scratch_u8);

/* n standard normal draws (Box–Muller on splitmix64) from seed: the ε and z of training and
 * generation, reproducible from the seed alone. */
void rsd_vae_normal_fill(float *out, size_t n, uint64_t seed);

void rsd_vae_dataset_init(rsd_vae_dataset *d, int size, size_t budget);
void rsd_vae_dataset_done(rsd_vae_dataset *d);
/* Reads a loaded scene's kept frames (decoded on two threads) and prepares them. cancelled
 * (may be NULL) is polled per frame: -ECANCELED. -E2BIG beyond the budget. */
int rsd_vae_dataset_add(rsd_vae_dataset *d, rsd_store *s, const rsd_noise_scene *sc,
                        int (*cancelled)(void *), void *user);

/* One batch of n samples: pairs[i] = {scene index, frame index}. cond n×4×S×S, target
 * n×2×S×S (residual, dropout ±1 softened with `seed`). */
int rsd_vae_dataset_batch(const rsd_vae_dataset *d, const int32_t (*pairs)[2], int n, uint64_t seed, float *cond,
                          float *target);
