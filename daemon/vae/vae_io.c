/* Checkpoints and exports of the VAE: safetensors files (format: FORMAT.md). */
#include <errno.h>
#include <fcntl.h>
#include <inttypes.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <unistd.h>

#include "daemon/nn/nn.h"
#include "daemon/nn/safetensors.h"
#include "daemon/vae/vae.h"

/* From vae.c. */
int rsd__vae_n_bn(const rsd_vae *v);
const char *rsd__vae_bn_name(const rsd_vae *v, int i);
int64_t *rsd__vae_bn_tracked(rsd_vae *v, int i);
void rsd__vae_set_step(rsd_vae *v, int64_t step);
uint64_t *rsd__vae_rng_state(rsd_vae *v); /* 4 words */
unsigned rsd__vae_flags(const rsd_vae *v);

#define FORMAT "rsd-vae/1"
/* Checkpoints are read whole; a limit keeps a wrong path from eating memory. */
#define FILE_MAX ((off_t)16 << 30)

static int fail(int r, char *err, size_t errlen, const char *fmt, ...) {
        if (err && errlen) {
                va_list ap;
                va_start(ap, fmt);
                vsnprintf(err, errlen, fmt, ap);
                va_end(ap);
        }
        return r;
}

/* A 64-bit hash of the data section, so flipped bits in weights are caught, not trained on. */
typedef struct hasher {
        uint64_t h, tail;
        int ntail;
        uint64_t len;
} hasher;

/* splitmix64's finaliser (common/util.h's rsd_hash64; that header cannot be included next to
 * safetensors.h, whose rsd_write_file_atomic is declared differently). */
static uint64_t mix64(uint64_t x) {
        x ^= x >> 30;
        x *= UINT64_C(0xbf58476d1ce4e5b9);
        x ^= x >> 27;
        x *= UINT64_C(0x94d049bb133111eb);
        return x ^ (x >> 31);
}

static void hash_bytes(hasher *s, const uint8_t *p, size_t n) {
        s->len += n;
        while (n && s->ntail) {
                s->tail |= (uint64_t)*p++ << (8 * s->ntail);
                n--;
                if (++s->ntail == 8) {
                        s->h = mix64(s->h ^ s->tail);
                        s->tail = 0;
                        s->ntail = 0;
                }
        }
        for (; n >= 8; p += 8, n -= 8) {
                uint64_t w;
                memcpy(&w, p, 8);
                s->h = mix64(s->h ^ w);
        }
        while (n--) {
                s->tail |= (uint64_t)*p++ << (8 * s->ntail);
                s->ntail++;
        }
}

static uint64_t hash_done(hasher *s) {
        return mix64(s->h ^ s->tail ^ mix64(s->len));
}

static int add(rsd_st_writer *w, hasher *hs, const char *name, rsd_st_dtype dt, int ndim, const int64_t *shape,
               const void *data, size_t nbytes) {
        hash_bytes(hs, data, nbytes);
        return rsd_st_writer_add(w, name, dt, ndim, shape, data);
}

int rsd_vae_save_mem(const rsd_vae *cv, bool with_optimizer, const char *user_json, uint8_t **ret, size_t *ret_len) {
        rsd_vae *v = (rsd_vae *)cv;     /* only for the BN counters' addresses */
        if (with_optimizer && !(rsd__vae_flags(v) & RSD_VAE_TRAINING))
                return -EINVAL;
        rsd_st_writer *w;
        int r = rsd_st_writer_new(&w);
        if (r < 0)
                return r;
        hasher hs = { 0 };
        char name[96];
        int n = rsd_vae_n_tensors(v);
        for (int i = 0; i < n && r == 0; i++) {
                const rsd_vae_tensor *t = rsd_vae_tensor_at(v, i);
                size_t cnt = 1;
                for (int d = 0; d < t->ndim; d++)
                        cnt *= (size_t)t->shape[d];
                r = add(w, &hs, t->name, RSD_ST_F32, t->ndim, t->shape, t->data, cnt * sizeof(float));
        }
        for (int i = 0; i < rsd__vae_n_bn(v) && r == 0; i++) {
                snprintf(name, sizeof(name), "%s.bn.num_batches_tracked", rsd__vae_bn_name(v, i));
                r = add(w, &hs, name, RSD_ST_I64, 0, NULL, rsd__vae_bn_tracked(v, i), sizeof(int64_t));
        }
        for (int m = 0; with_optimizer && m < 2; m++)
                for (int i = 0; i < n && r == 0; i++) {
                        const rsd_vae_tensor *t = rsd_vae_tensor_at(v, i);
                        if (!t->is_param)
                                continue;
                        size_t cnt = 1;
                        for (int d = 0; d < t->ndim; d++)
                                cnt *= (size_t)t->shape[d];
                        snprintf(name, sizeof(name), "adam.%c.%s", m ? 'v' : 'm', t->name);
                        r = add(w, &hs, name, RSD_ST_F32, t->ndim, t->shape, m ? t->adam_v : t->adam_m,
                                cnt * sizeof(float));
                }
        char *cfg = rsd_vae_config_to_json(rsd_vae_get_config(v));
        char step[32], hash[32], rng[80];
        const uint64_t *g = rsd__vae_rng_state(v);
        snprintf(step, sizeof(step), "%" PRId64, rsd_vae_step(v));
        snprintf(hash, sizeof(hash), "%016" PRIx64, hash_done(&hs));
        snprintf(rng, sizeof(rng), "%016" PRIx64 "%016" PRIx64 "%016" PRIx64 "%016" PRIx64, g[0], g[1], g[2], g[3]);
        if (r == 0)
                r = cfg ? 0 : -ENOMEM;
        if (r == 0)
                r = rsd_st_writer_metadata(w, "format", FORMAT);
        if (r == 0)
                r = rsd_st_writer_metadata(w, "config", cfg);
        if (r == 0)
                r = rsd_st_writer_metadata(w, "step", step);
        if (r == 0)
                r = rsd_st_writer_metadata(w, "rng", rng);
        if (r == 0)
                r = rsd_st_writer_metadata(w, "data_hash", hash);
        if (r == 0 && user_json)
                r = rsd_st_writer_metadata(w, "user", user_json);
        free(cfg);
        if (r < 0) {
                rsd_st_writer_free(w);
                return r;
        }
        return rsd_st_writer_finish(w, ret, ret_len);
}

int rsd_vae_save(const rsd_vae *v, const char *path, bool with_optimizer, const char *user_json) {
        uint8_t *buf;
        size_t len;
        int r = rsd_vae_save_mem(v, with_optimizer, user_json, &buf, &len);
        if (r < 0)
                return r;
        r = rsd_nn_write_file_atomic(path, buf, len);
        free(buf);
        return r;
}

static bool same_shape(const rsd_st_tensor *f, const rsd_vae_tensor *t) {
        if (f->ndim != t->ndim)
                return false;
        for (int d = 0; d < t->ndim; d++)
                if (f->shape[d] != t->shape[d])
                        return false;
        return true;
}

static int parse_hex64(const char *s, uint64_t *out) {
        uint64_t v = 0;
        for (int i = 0; i < 16; i++) {
                char c = s[i];
                int d = c >= '0' && c <= '9' ? c - '0' : c >= 'a' && c <= 'f' ? c - 'a' + 10 : -1;
                if (d < 0)
                        return -EINVAL;
                v = v << 4 | (uint64_t)d;
        }
        *out = v;
        return 0;
}

static int load_tensors(rsd_vae *v, const rsd_st_reader *rd, char *err, size_t errlen) {
        char name[96];
        bool train = rsd__vae_flags(v) & RSD_VAE_TRAINING;
        int n = rsd_vae_n_tensors(v);
        const rsd_vae_tensor *t0 = rsd_vae_tensor_at(v, 0);
        snprintf(name, sizeof(name), "adam.m.%s", t0->name);
        bool adam = train && rsd_st_find(rd, name);
        for (int m = -1; m < (adam ? 2 : 0); m++)
                for (int i = 0; i < n; i++) {
                        const rsd_vae_tensor *t = rsd_vae_tensor_at(v, i);
                        if (m >= 0 && !t->is_param)
                                continue;
                        if (m < 0)
                                snprintf(name, sizeof(name), "%s", t->name);
                        else
                                snprintf(name, sizeof(name), "adam.%c.%s", m ? 'v' : 'm', t->name);
                        const rsd_st_tensor *f = rsd_st_find(rd, name);
                        if (!f)
                                return fail(-EINVAL, err, errlen, "tensor \"%s\" is missing", name);
                        if (f->dtype != RSD_ST_F32 || !same_shape(f, t))
                                return fail(-EINVAL, err, errlen, "tensor \"%s\" is not F32 of the model's shape", name);
                        float *dst = m < 0 ? t->data : m ? t->adam_v : t->adam_m;
                        memcpy(dst, f->data, f->nbytes);
                }
        for (int i = 0; i < rsd__vae_n_bn(v); i++) {
                snprintf(name, sizeof(name), "%s.bn.num_batches_tracked", rsd__vae_bn_name(v, i));
                const rsd_st_tensor *f = rsd_st_find(rd, name);
                if (!f)
                        continue;       /* an export without them still loads */
                if (f->dtype != RSD_ST_I64 || f->nbytes != sizeof(int64_t))
                        return fail(-EINVAL, err, errlen, "tensor \"%s\" is not an I64 scalar", name);
                memcpy(rsd__vae_bn_tracked(v, i), f->data, sizeof(int64_t));
        }
        /* A step count without its moments would skew Adam's bias correction: a fresh
         * optimizer starts at 0, as torch.optim.Adam would. */
        char *step = rsd_st_metadata(rd, "step");
        int64_t s = 0;
        if (step && (adam || !train)) {
                char *end;
                long long x = strtoll(step, &end, 10);
                if (*step && !*end && x >= 0)
                        s = x;
        }
        free(step);
        rsd__vae_set_step(v, s);
        char *rng = rsd_st_metadata(rd, "rng");
        if (rng && strlen(rng) == 64) {
                uint64_t g[4];
                bool ok = true;
                for (int i = 0; i < 4; i++)
                        ok = ok && parse_hex64(rng + 16 * i, &g[i]) == 0;
                if (ok)
                        memcpy(rsd__vae_rng_state(v), g, sizeof(g));
        }
        free(rng);
        return 0;
}

int rsd_vae_load_mem(const uint8_t *buf, size_t len, const rsd_vae_config *cfg, int batch, unsigned flags,
                     rsd_vae **ret, char **user_json, char *err, size_t errlen) {
        rsd_st_reader rd;
        int r = rsd_st_parse(buf, len, &rd, err, errlen);
        if (r < 0)
                return r;
        rsd_vae *v = NULL;
        char *meta_cfg = NULL, *fmt = NULL, *hash = NULL;
        fmt = rsd_st_metadata(&rd, "format");
        if (fmt && strcmp(fmt, FORMAT) != 0) {
                r = fail(-EBADMSG, err, errlen, "format \"%s\" is not " FORMAT, fmt);
                goto out;
        }
        hash = rsd_st_metadata(&rd, "data_hash");
        if (hash) {
                uint64_t want, hl;
                memcpy(&hl, buf, 8);    /* validated by rsd_st_parse; little-endian host */
                hasher hs = { 0 };
                hash_bytes(&hs, buf + 8 + hl, len - 8 - (size_t)hl);
                if (strlen(hash) != 16 || parse_hex64(hash, &want) < 0 || want != hash_done(&hs)) {
                        r = fail(-EBADMSG, err, errlen, "tensor data does not match its hash: the file is corrupt");
                        goto out;
                }
        }
        rsd_vae_config c;
        if (cfg) {
                c = *cfg;
        } else {
                meta_cfg = rsd_st_metadata(&rd, "config");
                if (!meta_cfg) {
                        r = fail(-EINVAL, err, errlen, "the file has no __metadata__.config and no config was given");
                        goto out;
                }
                if (rsd_vae_config_from_json(meta_cfg, &c) < 0) {
                        r = fail(-EBADMSG, err, errlen, "__metadata__.config is not a config object");
                        goto out;
                }
        }
        char why[160];
        if (rsd_vae_config_check(&c, why, sizeof(why)) < 0) {
                r = fail(-EINVAL, err, errlen, "bad config: %s", why);
                goto out;
        }
        r = rsd_vae_new(&c, batch, flags, 0, &v);
        if (r < 0) {
                fail(r, err, errlen, "cannot create the model: %s", strerror(-r));
                goto out;
        }
        r = load_tensors(v, &rd, err, errlen);
        if (r < 0)
                goto out;
        if (user_json)
                *user_json = rsd_st_metadata(&rd, "user");
        *ret = v;
        v = NULL;
out:
        rsd_vae_free(v);
        free(meta_cfg);
        free(fmt);
        free(hash);
        rsd_st_reader_done(&rd);
        return r;
}

int rsd_vae_load(const char *path, const rsd_vae_config *cfg, int batch, unsigned flags, rsd_vae **ret,
                 char **user_json, char *err, size_t errlen) {
        int fd = open(path, O_RDONLY | O_CLOEXEC);
        if (fd < 0) {
                int r = -errno;
                return fail(r, err, errlen, "cannot open %s: %s", path, strerror(-r));
        }
        struct stat st;
        if (fstat(fd, &st) < 0 || st.st_size > FILE_MAX) {
                close(fd);
                return fail(-EFBIG, err, errlen, "%s is not a readable file below 16 GiB", path);
        }
        size_t len = (size_t)st.st_size;
        uint8_t *buf = malloc(len ? len : 1);
        if (!buf) {
                close(fd);
                return -ENOMEM;
        }
        size_t got = 0;
        while (got < len) {
                ssize_t k = read(fd, buf + got, len - got);
                if (k < 0 && errno == EINTR)
                        continue;
                if (k <= 0)
                        break;
                got += (size_t)k;
        }
        close(fd);
        int r = rsd_vae_load_mem(buf, got, cfg, batch, flags, ret, user_json, err, errlen);
        free(buf);
        return r;
}
