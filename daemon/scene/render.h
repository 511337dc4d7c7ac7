/* The picture of a processed scene (scene.render). */
#pragma once
#include <stddef.h>
#include <stdint.h>

#include "daemon/store/store.h"

typedef struct rsd_scene_render_out {
        uint8_t *png;          /* malloc'd */
        size_t len;
        int width, height;
        int index;             /* the raw frame shown */
} rsd_scene_render_out;

/* index < 0: the first kept frame. -ENOENT: not processed, or no such frame. */
int rsd_scene_render(rsd_store *s, int64_t scene_id, int index, rsd_scene_render_out *out);
