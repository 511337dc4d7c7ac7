#include "daemon/vae/vae_train.h"

#include <errno.h>
#include <inttypes.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/resource.h>
#include <sys/stat.h>
#include <sys/syscall.h>
#include <unistd.h>

#include "common/log.h"
#include "common/util.h"
#include "daemon/model/model_jobs.h"
#include "daemon/model/model_store.h"
#include "daemon/vae/vae_data.h"

#define DEFAULT_EPOCHS 200
#define DEFAULT_PATIENCE 50             /* thesis §4.3: stop after 50 epochs without improvement */
#define DEFAULT_BATCH 20                /* thesis §4.3 */
#define DEFAULT_VAL_FRAMES 200          /* validation frames per epoch, evenly spaced */
#define DEFAULT_SAMPLES 16

static double num(const cJSON *p, const char *k, double def) {
        const cJSON *v = cJSON_GetObjectItemCaseSensitive(p, k);
        return cJSON_IsNumber(v) ? v->valuedouble : def;
}

int rsd_vae_train_config(const cJSON *params, rsd_vae_config *cfg, char *err, size_t errlen) {
        int size = (int)num(params, "size", 256);
        rsd_vae_config_default(cfg, size);
        /* absent in a job queued before variants existed: those trained the thesis's */
        const cJSON *var = cJSON_GetObjectItemCaseSensitive(params, "variant");
        if (var && (!cJSON_IsString(var) || rsd_vae_variant_from_string(var->valuestring, &cfg->variant) < 0)) {
                snprintf(err, errlen, "parameter \"variant\" must be \"calibrated\" or \"thesis\"");
                return -EINVAL;
        }
        const cJSON *over = cJSON_GetObjectItemCaseSensitive(params, "config");
        if (over && !cJSON_IsNull(over)) {
                if (!cJSON_IsObject(over)) {
                        snprintf(err, errlen, "parameter \"config\" must be an object of VAE settings");
                        return -EINVAL;
                }
                /* defaults at this size, then the caller's keys on top */
                char *txt = rsd_vae_config_to_json(cfg);
                cJSON *merged = txt ? cJSON_Parse(txt) : NULL;
                free(txt);
                if (!merged)
                        return -ENOMEM;
                const cJSON *e;
                cJSON_ArrayForEach(e, over) {
                        if (!cJSON_GetObjectItemCaseSensitive(merged, e->string)) {
                                snprintf(err, errlen, "unknown VAE setting \"%.64s\"", e->string);
                                cJSON_Delete(merged);
                                return -EINVAL;
                        }
                        if (strcmp(e->string, "size") == 0)
                                continue;       /* "size" is its own parameter */
                        cJSON_ReplaceItemInObjectCaseSensitive(merged, e->string, cJSON_Duplicate(e, 1));
                }
                txt = cJSON_PrintUnformatted(merged);
                cJSON_Delete(merged);
                int k = txt ? rsd_vae_config_from_json(txt, cfg) : -ENOMEM;
                free(txt);
                if (k < 0) {
                        snprintf(err, errlen, "parameter \"config\" has a value of the wrong type");
                        return -EINVAL;
                }
        }
        return rsd_vae_config_check(cfg, err, errlen);
}

/* ---- job state kept in the checkpoint ---- */

typedef struct train_state {
        int epoch;                      /* epochs completed */
        double best_val;
        int best_epoch, since_best;
        double seconds;                 /* training time so far, over all runs */
        cJSON *history;                 /* per epoch */
        int resumed_from;               /* epoch of the checkpoint this run started from, or -1 */
} train_state;

static char *state_json(const train_state *t) {
        cJSON *o = cJSON_CreateObject();
        cJSON_AddNumberToObject(o, "epoch", t->epoch);
        cJSON_AddNumberToObject(o, "best_val", t->best_val);
        cJSON_AddNumberToObject(o, "best_epoch", t->best_epoch);
        cJSON_AddNumberToObject(o, "since_best", t->since_best);
        cJSON_AddNumberToObject(o, "seconds", t->seconds);
        cJSON_AddItemToObject(o, "history", cJSON_Duplicate(t->history, 1));
        char *s = cJSON_PrintUnformatted(o);
        cJSON_Delete(o);
        return s;
}

static int state_parse(const char *json, train_state *t) {
        cJSON *o = json ? cJSON_Parse(json) : NULL;
        const cJSON *h = cJSON_GetObjectItemCaseSensitive(o, "history");
        if (!o || !cJSON_IsArray(h)) {
                cJSON_Delete(o);
                return -EBADMSG;
        }
        t->epoch = (int)num(o, "epoch", 0);
        t->best_val = num(o, "best_val", INFINITY);
        t->best_epoch = (int)num(o, "best_epoch", 0);
        t->since_best = (int)num(o, "since_best", 0);
        t->seconds = num(o, "seconds", 0);
        cJSON_Delete(t->history);
        t->history = cJSON_Duplicate(h, 1);
        cJSON_Delete(o);
        return 0;
}

/* ---- helpers ---- */

typedef struct loss_sum {
        double total, res, drop, kl, kl_active;
        int n;
} loss_sum;

static void loss_add(loss_sum *s, const rsd_vae_losses *l, int n) {
        s->total += l->total * n;
        s->res += l->residual_mse * n;
        s->drop += l->dropout_mse * n;
        s->kl += l->kl * n;
        s->kl_active += (double)l->kl_active * n;
        s->n += n;
}

/* The loss parts under their own names: the calibrated variant's are likelihoods. */
static cJSON *loss_json(const loss_sum *s, rsd_vae_variant variant) {
        cJSON *o = cJSON_CreateObject();
        double n = s->n ? s->n : 1;
        bool cal = variant == RSD_VAE_CALIBRATED;
        cJSON_AddNumberToObject(o, "total", s->total / n);
        cJSON_AddNumberToObject(o, cal ? "residual_nll" : "residual_mse", s->res / n);
        cJSON_AddNumberToObject(o, cal ? "dropout_nll" : "dropout_mse", s->drop / n);
        cJSON_AddNumberToObject(o, "kl", s->kl / n);
        cJSON_AddNumberToObject(o, "kl_active", s->kl_active / n);
        return o;
}

static uint64_t mix(uint64_t seed, uint64_t a, uint64_t b) {
        return rsd_hash64(seed ^ rsd_hash64(a * 0x100000001b3ull ^ rsd_hash64(b + 0x51ed27)));
}

static int cancelled_cb(void *user) {
        return rsd_job_cancelled(user);
}

static int file_exists(const char *p) {
        struct stat st;
        return stat(p, &st) == 0;
}

/* vae-checkpoints/ next to the database */
static int checkpoint_paths(rsd_job_ctx *c, char *ckpt, char *best, size_t n) {
        const char *db = rsd_store_path(rsd_job_store(c));
        char dir[4096];
        snprintf(dir, sizeof(dir), "%s", db);
        char *slash = strrchr(dir, '/');
        if (slash)
                *slash = 0;
        else
                snprintf(dir, sizeof(dir), ".");
        size_t l = strlen(dir);
        snprintf(dir + l, sizeof(dir) - l, "/vae-checkpoints");
        if (mkdir(dir, 0750) < 0 && errno != EEXIST)
                return -errno;
        snprintf(ckpt, n, "%s/job-%" PRId64 ".ckpt", dir, rsd_job_id(c));
        snprintf(best, n, "%s/job-%" PRId64 ".best", dir, rsd_job_id(c));
        return 0;
}

static int read_file(const char *path, uint8_t **ret, size_t *ret_len) {
        FILE *f = fopen(path, "rb");
        if (!f)
                return -errno;
        uint8_t *buf = NULL;
        size_t len = 0, cap = 0;
        for (;;) {
                if (len == cap) {
                        cap = cap ? 2 * cap : 1 << 20;
                        uint8_t *t = realloc(buf, cap);
                        if (!t) {
                                free(buf);
                                fclose(f);
                                return -ENOMEM;
                        }
                        buf = t;
                }
                size_t r = fread(buf + len, 1, cap - len, f);
                len += r;
                if (r == 0)
                        break;
        }
        int err = ferror(f) ? -EIO : 0;
        fclose(f);
        if (err) {
                free(buf);
                return err;
        }
        *ret = buf;
        *ret_len = len;
        return 0;
}

/* Validation over a fixed, evenly spaced set of held-out frames with fixed ε. */
static int validate(rsd_vae *v, const rsd_vae_dataset *val, int max_frames, uint64_t seed, float *cond,
                    float *target, float *eps, int batch, loss_sum *out) {
        const rsd_vae_config *cfg = rsd_vae_get_config(v);
        int64_t total = val->n_frames, take = total < max_frames ? total : max_frames;
        int32_t (*pairs)[2] = malloc((size_t)batch * sizeof(*pairs));
        if (!pairs)
                return -ENOMEM;
        memset(out, 0, sizeof(*out));
        int nb = 0, k = 0;
        for (int64_t i = 0; i < take && k == 0; i++) {
                int64_t flat = take < total ? i * total / take : i;
                int si = 0;
                while (flat >= val->scenes[si].n_frames)
                        flat -= val->scenes[si++].n_frames;
                pairs[nb][0] = si;
                pairs[nb][1] = (int32_t)flat;
                if (++nb == batch || i == take - 1) {
                        rsd_vae_losses l;
                        rsd_vae_normal_fill(eps, (size_t)nb * cfg->z_dim, mix(seed, 0xfa1, (uint64_t)i));
                        k = rsd_vae_dataset_batch(val, (const int32_t (*)[2])pairs, nb, mix(seed, 0xfa2, (uint64_t)i),
                                                  cond, target);
                        if (k == 0)
                                k = rsd_vae_eval(v, cond, target, eps, nb, &l);
                        if (k == 0)
                                loss_add(out, &l, nb);
                        nb = 0;
                }
        }
        free(pairs);
        return k;
}

/* The recorder needs both cores and the disk: wait while a recording runs (polled between
 * batches, before validation and before each checkpoint). */
static void yield_to_recording(rsd_job_ctx *c, double fraction) {
        bool paused = false;
        while (rsd_job_recording(c) && !rsd_job_cancelled(c)) {
                if (!paused)
                        rsd_job_progress_detail(c, fraction, "paused while a recording runs", NULL, true);
                paused = true;
                usleep(20 * 1000);
        }
}

/* ---- the job ---- */

int rsd_vae_train_run(rsd_job_ctx *c) {
        const cJSON *p = rsd_job_params(c);
        rsd_store *s = rsd_job_store(c);
        rsd_vae_config cfg;
        rsd_vae_dataset train, val;
        rsd_vae *v = NULL;
        train_state ts = {.best_val = INFINITY, .history = cJSON_CreateArray(), .resumed_from = -1};
        int64_t *ids = NULL;
        bool *is_val = NULL;
        int32_t (*order)[2] = NULL;
        float *cond = NULL, *target = NULL, *eps = NULL;
        char err[256], ckpt[4200] = "", best[4200] = "", name[RSD_MODEL_NAME_MAX + 1];
        int n = 0, k;
        rsd_noise_camera_kind camera = RSD_NOISE_D435;
        bool camera_set = false;

        rsd_vae_dataset_init(&train, 0, 0);
        rsd_vae_dataset_init(&val, 0, 0);
        if ((k = rsd_vae_train_config(p, &cfg, err, sizeof(err))) < 0)
                return rsd_job_fail(c, k, "%s", err);
        const char *pname = cJSON_GetStringValue(cJSON_GetObjectItemCaseSensitive(p, "name"));
        if (pname)
                snprintf(name, sizeof(name), "%s", pname);
        else
                snprintf(name, sizeof(name), "vae-%" PRId64, rsd_job_id(c));
        int batch = (int)num(p, "batch", DEFAULT_BATCH), max_epochs = (int)num(p, "epochs", DEFAULT_EPOCHS);
        int patience = (int)num(p, "patience", DEFAULT_PATIENCE), val_frames = (int)num(p, "val_frames",
                                                                                          DEFAULT_VAL_FRAMES);
        uint64_t seed = (uint64_t)num(p, "seed", 1);
        rsd_noise_gt gt = strcmp(cJSON_GetStringValue(cJSON_GetObjectItemCaseSensitive(p, "gt")) ?: "proxy", "truth")
                                  == 0 ? RSD_NOISE_GT_TRUTH : RSD_NOISE_GT_PROXY;
        /* background work: the loop and the recorder's encoders go first (the thread's own
         * nice value; restored at the end, the worker runs other jobs too) */
        pid_t tid = (pid_t)syscall(SYS_gettid);
        errno = 0;
        int old_nice = getpriority(PRIO_PROCESS, (id_t)tid);
        bool reniced = errno == 0 && setpriority(PRIO_PROCESS, (id_t)tid, 10) == 0;

        if ((k = rsd_model_job_scenes(c, &ids, &n)) < 0)
                goto out;
        if (!(is_val = calloc((size_t)n, sizeof(*is_val)))) {
                k = rsd_job_fail(c, -ENOMEM, "out of memory");
                goto out;
        }
        if (n < 2) {
                k = rsd_job_fail(c, -EINVAL, "training needs at least 2 processed scenes (one is held out for "
                                 "validation), got %d", n);
                goto out;
        }
        if ((k = rsd_model_job_split(c, ids, n, 0.2, is_val)) < 0)
                goto out;

        /* the scenes at the network's size, in memory: a quarter of the machine at most */
        size_t budget = (size_t)(sysconf(_SC_PHYS_PAGES) / 4) * (size_t)sysconf(_SC_PAGESIZE);
        rsd_vae_dataset_init(&train, cfg.size, budget);
        rsd_vae_dataset_init(&val, cfg.size, budget);
        for (int i = 0; i < n; i++) {
                rsd_noise_scene sc;
                char stage[96];
                snprintf(stage, sizeof(stage), "reading scene %" PRId64 " (%d of %d)", ids[i], i + 1, n);
                rsd_job_progress(c, 0.02 * i / n, stage, ids[i]);
                if ((k = rsd_noise_scene_load(s, ids[i], gt, &sc, err, sizeof(err))) < 0) {
                        k = rsd_job_fail(c, k, "%s", err);
                        goto out;
                }
                if (sc.camera_known) {
                        if (camera_set && sc.cam.kind != camera) {
                                rsd_noise_scene_free(&sc);
                                k = rsd_job_fail(c, -EINVAL, "the scenes come from a D415 and a D435: train one "
                                                 "model per camera (their noise differs, thesis §4.3)");
                                goto out;
                        }
                        camera = sc.cam.kind;
                        camera_set = true;
                }
                rsd_vae_dataset *d = is_val[i] ? &val : &train;
                d->budget = budget - train.bytes - val.bytes + d->bytes;
                k = rsd_vae_dataset_add(d, s, &sc, cancelled_cb, c);
                rsd_noise_scene_free(&sc);
                if (k == -E2BIG) {
                        k = rsd_job_fail(c, k, "the scenes at size %d need more than a quarter of this machine's "
                                         "memory (%.1f GB): train on fewer scenes or at a smaller size",
                                         cfg.size, budget / 1e9);
                        goto out;
                }
                if (k < 0) {
                        k = rsd_job_fail(c, k, k == -ECANCELED ? "cancelled" : "scene %" PRId64 ": cannot read its "
                                         "frames: %s", ids[i], strerror(-k));
                        goto out;
                }
        }

        if ((k = checkpoint_paths(c, ckpt, best, sizeof(ckpt))) < 0) {
                k = rsd_job_fail(c, k, "cannot make the checkpoint directory next to the database: %s", strerror(-k));
                goto out;
        }
        if (file_exists(ckpt)) {
                char *user = NULL;
                k = rsd_vae_load(ckpt, NULL, batch, RSD_VAE_TRAINING, &v, &user, err, sizeof(err));
                if (k == 0 && (k = state_parse(user, &ts)) < 0)
                        snprintf(err, sizeof(err), "its job state is unreadable");
                free(user);
                if (k < 0) {
                        /* a damaged checkpoint is kept for inspection; training starts over */
                        log_warning("job %" PRId64 ": checkpoint %s does not load (%s), starting over", rsd_job_id(c),
                                    ckpt, err);
                        rsd_vae_free(v);
                        v = NULL;
                        ts.epoch = 0;
                        ts.best_val = INFINITY;
                        ts.since_best = ts.best_epoch = 0;
                        ts.seconds = 0;
                        cJSON_Delete(ts.history);
                        ts.history = cJSON_CreateArray();
                        rename(ckpt, best);     /* out of the way; .best is rewritten at the first epoch */
                } else {
                        ts.resumed_from = ts.epoch;
                        log_info("job %" PRId64 ": resuming from the checkpoint of epoch %d", rsd_job_id(c), ts.epoch);
                }
        }
        if (!v && (k = rsd_vae_new(&cfg, batch, RSD_VAE_TRAINING, seed, &v)) < 0) {
                k = rsd_job_fail(c, k, "cannot make the model: %s", strerror(-k));
                goto out;
        }
        cfg = *rsd_vae_get_config(v);

        size_t ss = (size_t)cfg.size * (size_t)cfg.size;
        int64_t nf = train.n_frames;
        cond = malloc((size_t)batch * 4 * ss * sizeof(float));
        target = malloc((size_t)batch * 2 * ss * sizeof(float));
        eps = malloc((size_t)batch * (size_t)cfg.z_dim * sizeof(float));
        order = malloc((size_t)nf * sizeof(*order));
        if (!cond || !target || !eps || !order) {
                k = rsd_job_fail(c, -ENOMEM, "out of memory");
                goto out;
        }
        int batches = (int)((nf + batch - 1) / batch);
        const char *stop_reason = "max_epochs";
        double run_start = rsd_now_usec() / 1e6, run_seconds0 = ts.seconds;
        int run_epochs = 0;
        while (ts.epoch < max_epochs) {
                int epoch = ts.epoch;
                double t_epoch = rsd_now_usec() / 1e6;
                /* this epoch's order: every training frame once, shuffled from (seed, epoch) */
                int64_t f = 0;
                for (int si = 0; si < train.n_scenes; si++)
                        for (int fi = 0; fi < train.scenes[si].n_frames; fi++, f++) {
                                order[f][0] = si;
                                order[f][1] = fi;
                        }
                uint64_t rs = mix(seed, 0x5eed, (uint64_t)epoch);
                for (int64_t i = nf - 1; i > 0; i--) {
                        rs = rsd_hash64(rs + 1);
                        int64_t j = (int64_t)(rs % (uint64_t)(i + 1));
                        int32_t t0 = order[i][0], t1 = order[i][1];
                        order[i][0] = order[j][0];
                        order[i][1] = order[j][1];
                        order[j][0] = t0;
                        order[j][1] = t1;
                }
                loss_sum tl = {0};
                for (int b = 0; b < batches; b++) {
                        yield_to_recording(c, (epoch + (double)b / batches) / max_epochs);
                        if (rsd_job_cancelled(c)) {
                                k = -ECANCELED;
                                goto cancelled;
                        }
                        int m = (int)(nf - (int64_t)b * batch < batch ? nf - (int64_t)b * batch : batch);
                        rsd_vae_losses l;
                        rsd_vae_normal_fill(eps, (size_t)m * cfg.z_dim, mix(seed, (uint64_t)epoch, (uint64_t)b * 2));
                        k = rsd_vae_dataset_batch(&train, (const int32_t (*)[2])(order + (int64_t)b * batch), m,
                                                  mix(seed, (uint64_t)epoch, (uint64_t)b * 2 + 1), cond, target);
                        if (k == 0)
                                k = rsd_vae_train_step(v, cond, target, eps, m, &l);
                        if (k < 0) {
                                k = rsd_job_fail(c, k, "training step failed: %s", strerror(-k));
                                goto out;
                        }
                        if (!isfinite(l.total)) {
                                k = rsd_job_fail(c, -EDOM, "the training loss diverged (not finite) at epoch %d, "
                                                 "batch %d: try a smaller learning rate", epoch + 1, b + 1);
                                goto out;
                        }
                        loss_add(&tl, &l, m);
                        double now = rsd_now_usec() / 1e6;
                        double per_epoch = run_epochs ? (now - run_start) / (run_epochs + (double)(b + 1) / batches)
                                                      : (now - t_epoch) * batches / (b + 1);
                        double eta = per_epoch * (max_epochs - epoch - (double)(b + 1) / batches);
                        char stage[200], bests[48] = "";
                        if (isfinite(ts.best_val))
                                snprintf(bests, sizeof(bests), ", best val %.5f", ts.best_val);
                        snprintf(stage, sizeof(stage), "epoch %d/%d, batch %d/%d, loss %.5f%s", epoch + 1,
                                 max_epochs, b + 1, batches, tl.total / tl.n, bests);
                        cJSON *det = cJSON_CreateObject();
                        cJSON_AddNumberToObject(det, "epoch", epoch + 1);
                        cJSON_AddNumberToObject(det, "epochs", max_epochs);
                        cJSON_AddNumberToObject(det, "batch", b + 1);
                        cJSON_AddNumberToObject(det, "batches", batches);
                        cJSON_AddNumberToObject(det, "train_loss", tl.total / tl.n);
                        if (isfinite(ts.best_val))
                                cJSON_AddNumberToObject(det, "best_val_loss", ts.best_val);
                        cJSON_AddNumberToObject(det, "eta_s", eta);
                        /* throttled, but the first batch of an epoch always reports */
                        rsd_job_progress_detail(c, (epoch + (double)(b + 1) / batches) / max_epochs, stage, det, b == 0);
                }
                loss_sum vl;
                yield_to_recording(c, (double)(epoch + 1) / max_epochs);
                if ((k = validate(v, &val, val_frames, seed, cond, target, eps, batch, &vl)) < 0) {
                        k = rsd_job_fail(c, k, "validation failed: %s", strerror(-k));
                        goto out;
                }
                double val_loss = vl.total / (vl.n ? vl.n : 1);
                ts.epoch = epoch + 1;
                run_epochs++;
                ts.seconds = run_seconds0 + (rsd_now_usec() / 1e6 - run_start);
                bool improved = val_loss < ts.best_val;
                if (improved) {
                        ts.best_val = val_loss;
                        ts.best_epoch = ts.epoch;
                        ts.since_best = 0;
                        if ((k = rsd_vae_save(v, best, false, NULL)) < 0) {
                                k = rsd_job_fail(c, k, "cannot write the best weights to %s: %s", best, strerror(-k));
                                goto out;
                        }
                } else {
                        ts.since_best++;
                }
                cJSON *h = cJSON_CreateObject();
                cJSON_AddNumberToObject(h, "epoch", ts.epoch);
                cJSON_AddItemToObject(h, "train", loss_json(&tl, cfg.variant));
                cJSON_AddItemToObject(h, "val", loss_json(&vl, cfg.variant));
                cJSON_AddNumberToObject(h, "seconds", rsd_now_usec() / 1e6 - t_epoch);
                cJSON_AddItemToArray(ts.history, h);
                char *user = state_json(&ts);
                yield_to_recording(c, (double)ts.epoch / max_epochs);   /* fsync competes with its commits */
                k = user ? rsd_vae_save(v, ckpt, true, user) : -ENOMEM;
                free(user);
                if (k < 0) {
                        k = rsd_job_fail(c, k, "cannot write the checkpoint %s: %s", ckpt, strerror(-k));
                        goto out;
                }
                cJSON *det = cJSON_CreateObject();
                cJSON_AddNumberToObject(det, "epoch", ts.epoch);
                cJSON_AddNumberToObject(det, "epochs", max_epochs);
                cJSON_AddNumberToObject(det, "batch", batches);
                cJSON_AddNumberToObject(det, "batches", batches);
                cJSON_AddNumberToObject(det, "train_loss", tl.total / (tl.n ? tl.n : 1));
                cJSON_AddNumberToObject(det, "val_loss", val_loss);
                cJSON_AddNumberToObject(det, "best_val_loss", ts.best_val);
                cJSON_AddBoolToObject(det, "checkpoint", true);
                char stage[160];
                snprintf(stage, sizeof(stage), "epoch %d/%d done: loss %.5f, val %.5f%s", ts.epoch, max_epochs,
                         tl.total / (tl.n ? tl.n : 1), val_loss, improved ? " (best)" : "");
                rsd_job_progress_detail(c, (double)ts.epoch / max_epochs, stage, det, true);
                if (ts.since_best >= patience) {
                        stop_reason = "early_stop";
                        break;
                }
        }

        /* the best weights become the model */
        rsd_job_progress(c, 0.97, "storing the model", 0);
        uint8_t *w = NULL;
        size_t wlen = 0;
        if ((k = read_file(best, &w, &wlen)) < 0) {
                k = rsd_job_fail(c, k, "cannot read the best weights %s: %s", best, strerror(-k));
                goto out;
        }
        cJSON *fit = cJSON_CreateObject();
        cJSON *tr = cJSON_AddArrayToObject(fit, "train_scenes"), *va = cJSON_AddArrayToObject(fit, "val_scenes");
        for (int i = 0; i < n; i++)
                cJSON_AddItemToArray(is_val[i] ? va : tr, cJSON_CreateNumber((double)ids[i]));
        char *cfg_json = rsd_vae_config_to_json(&cfg);
        cJSON_AddItemToObject(fit, "config", cJSON_Parse(cfg_json ? cfg_json : "null"));
        cJSON_AddNumberToObject(fit, "parameters", (double)rsd_vae_config_params(&cfg));
        cJSON_AddNumberToObject(fit, "batch", batch);
        cJSON_AddNumberToObject(fit, "seed", (double)seed);
        cJSON_AddStringToObject(fit, "gt", gt == RSD_NOISE_GT_TRUTH ? "truth" : "proxy");
        cJSON_AddNumberToObject(fit, "train_frames", (double)train.n_frames);
        cJSON_AddNumberToObject(fit, "val_frames", (double)val.n_frames);
        cJSON_AddStringToObject(fit, "variant", rsd_vae_variant_to_string(cfg.variant));
        cJSON_AddNumberToObject(fit, "epochs", ts.epoch);
        cJSON_AddNumberToObject(fit, "best_epoch", ts.best_epoch);
        cJSON_AddNumberToObject(fit, "best_val_loss", ts.best_val);
        cJSON_AddStringToObject(fit, "stopped", stop_reason);
        cJSON_AddNumberToObject(fit, "patience", patience);
        cJSON_AddNumberToObject(fit, "seconds", ts.seconds);
        if (ts.resumed_from >= 0)
                cJSON_AddNumberToObject(fit, "resumed_from_epoch", ts.resumed_from);
        else
                cJSON_AddNullToObject(fit, "resumed_from_epoch");
        cJSON_AddItemToObject(fit, "history", cJSON_Duplicate(ts.history, 1));
        cJSON_AddNumberToObject(fit, "job_id", (double)rsd_job_id(c));
        k = rsd_model_vae_create(s, name, camera, fit, NULL, cfg_json ? cfg_json : "{}", w, wlen);
        free(w);
        free(cfg_json);
        if (k == -EEXIST) {
                /* stored by this very job before a crash took it (the checkpoint outlived the commit) */
                rsd_model_version ev;
                if (rsd_model_version_load(s, name, 1, &ev) == 0) {
                        const cJSON *jid = cJSON_GetObjectItemCaseSensitive(ev.fit, "job_id");
                        if (cJSON_IsNumber(jid) && (int64_t)jid->valuedouble == rsd_job_id(c))
                                k = 0;
                        rsd_model_version_done(&ev);
                }
        }
        if (k < 0) {
                cJSON_Delete(fit);
                if (k == -EEXIST)
                        k = rsd_job_fail(c, k, "a model named \"%s\" was made while this one trained; the weights "
                                         "are kept in %s", name, best);
                else
                        k = rsd_job_fail(c, k, "cannot store model \"%s\" (%s); the weights are kept in %s", name,
                                         rsd_store_errmsg(s), best);
                goto out_keep;
        }
        /* scored on the held-out scenes like any generator: model.compare's numbers */
        rsd_model_version mv;
        cJSON *scores = NULL;
        if ((k = rsd_model_version_load(s, name, 1, &mv)) == 0) {
                int n_val = cJSON_GetArraySize(va);
                int64_t *vids = calloc((size_t)n_val, sizeof(*vids));
                for (int i = 0, j = 0; vids && i < n; i++)
                        if (is_val[i])
                                vids[j++] = ids[i];
                k = vids ? rsd_model_score_version(c, &mv, vids, n_val, (int)num(p, "samples", DEFAULT_SAMPLES), 0.97,
                                                   0.03, &scores)
                         : rsd_job_fail(c, -ENOMEM, "out of memory");
                free(vids);
                if (k == 0)
                        k = rsd_model_version_set_scores(s, mv.model_id, 1, scores);
                rsd_model_version_done(&mv);
        }
        if (k < 0) {
                /* the model is stored; only its scores are missing (model.compare makes them) */
                log_warning("job %" PRId64 ": model \"%s\" stored, scoring it failed", rsd_job_id(c), name);
                cJSON_Delete(scores);
                scores = NULL;
        }
        unlink(ckpt);
        unlink(best);
        cJSON *res = cJSON_CreateObject();
        cJSON_AddStringToObject(res, "model", name);
        cJSON_AddNumberToObject(res, "version", 1);
        cJSON_AddStringToObject(res, "kind", "vae");
        cJSON_AddStringToObject(res, "camera", rsd_noise_camera_kind_name(camera));
        cJSON_AddItemToObject(res, "scores", scores ? scores : cJSON_CreateNull());
        cJSON_DeleteItemFromObject(fit, "history");
        cJSON_AddItemToObject(res, "fit", fit);
        rsd_job_set_result(c, res);
        k = 0;
        goto out;

cancelled:
        if (rsd_job_stopping(c)) {
                k = rsd_job_fail(c, -ECANCELED, "interrupted by a stop at epoch %d; resumes from its checkpoint",
                                 ts.epoch);
                goto out_keep;
        }
        k = rsd_job_fail(c, -ECANCELED, "cancelled");
out:
        if (ckpt[0] && k < 0 && !rsd_job_stopping(c)) {
                unlink(ckpt);
                unlink(best);
        }
out_keep:
        if (reniced)
                setpriority(PRIO_PROCESS, (id_t)tid, old_nice);
        cJSON_Delete(ts.history);
        rsd_vae_free(v);
        rsd_vae_dataset_done(&train);
        rsd_vae_dataset_done(&val);
        free(ids);
        free(is_val);
        free(order);
        free(cond);
        free(target);
        free(eps);
        return k;
}
