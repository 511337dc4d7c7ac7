/* Helpers shared by every camera source. */
#include "daemon/device/camera.h"

#include <errno.h>
#include <stdlib.h>

bool rsd_camera_mode_equal(const rsd_camera_mode *a, const rsd_camera_mode *b) {
        return a->width == b->width && a->height == b->height && a->fps == b->fps;
}

static bool mode_matches(const rsd_camera_mode *m, const rsd_camera_mode *want) {
        return (!want->width || m->width == want->width) && (!want->height || m->height == want->height) &&
               (!want->fps || m->fps == want->fps);
}

/* Several modes can match a partial request ("848x480 at any rate"). Prefer the default
 * mode, then the default's resolution, then its frame rate, then declaration order. */
static int mode_rank(const rsd_camera_mode *m, const rsd_camera_mode *def, bool have_def) {
        if (!have_def)
                return 3;
        if (rsd_camera_mode_equal(m, def))
                return 0;
        if (m->width == def->width && m->height == def->height)
                return 1;
        if (m->fps == def->fps)
                return 2;
        return 3;
}

int rsd_camera_find_mode(rsd_camera *cam, const rsd_camera_mode *want, rsd_camera_mode *ret) {
        rsd_camera_mode def, *modes, best = { 0 };
        bool have_def, found = false;
        int n, r, best_rank = 0;

        if (!cam || !want || !ret || want->width < 0 || want->height < 0 || want->fps < 0)
                return -EINVAL;
        have_def = cam->ops->get_default_mode && cam->ops->get_default_mode(cam, &def) >= 0;

        /* list_modes(cam, NULL, 0) just counts */
        n = cam->ops->list_modes(cam, NULL, 0);
        if (n < 0)
                return n;
        if (n == 0)
                return -EINVAL;
        modes = calloc((size_t) n, sizeof(*modes));
        if (!modes)
                return -ENOMEM;
        r = cam->ops->list_modes(cam, modes, (size_t) n);
        if (r < 0) {
                free(modes);
                return r;
        }
        if (r < n)
                n = r;

        for (int i = 0; i < n; i++) {
                int rank;
                if (!mode_matches(&modes[i], want))
                        continue;
                rank = mode_rank(&modes[i], &def, have_def);
                if (!found || rank < best_rank) {
                        best = modes[i];
                        best_rank = rank;
                        found = true;
                }
        }
        free(modes);
        if (!found)
                return -EINVAL;
        *ret = best;
        return 0;
}
