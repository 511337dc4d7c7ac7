/* Noisy depth frames from a trained VAE. Variant calibrated: per-pixel draws at the
 * scene's resolution from the decoded distribution (vae.h). Variant thesis (§4.3.3, Figs. 4.15–4.17):
 * z ~ N(0, I); decode with the scene's condition; a 7×7 median on the residual; bilinear
 * resize of both channels to the scene's size; dropout where the resized dropout channel is
 * > 0; depth = GT + residual·10 m, 0 where dropped (or where the GT has a hole). Frame j of a
 * call uses z drawn from hash(seed, j), so the same seed gives the same frames whatever the
 * batching. */
#pragma once
#include <stddef.h>
#include <stdint.h>

#include "daemon/vae/vae.h"

typedef struct rsd_vae_gen rsd_vae_gen;

/* From a stored model (rsd_vae_save_mem's bytes), generating up to `batch` frames per decoder
 * pass. err gets a sentence on failure. */
int rsd_vae_gen_new(const uint8_t *weights, size_t len, int batch, rsd_vae_gen **ret, char *err, size_t errlen);
void rsd_vae_gen_free(rsd_vae_gen *g);
const rsd_vae_config *rsd_vae_gen_config(const rsd_vae_gen *g);

/* n frames of w×h metres into out (n·w·h floats). gt_m: 0 = hole; rgb may be NULL. */
int rsd_vae_gen_frames(rsd_vae_gen *g, const float *gt_m, const uint8_t *rgb, int w, int h, int n, uint64_t seed,
                       float *out);

/* The 7×7 (any odd k) median with replicated borders, on a float plane. */
int rsd_vae_median_filter(const float *src, float *dst, int w, int h, int k);
