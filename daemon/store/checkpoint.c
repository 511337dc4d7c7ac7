#include "daemon/store/checkpoint.h"

#include <errno.h>
#include <stdlib.h>

#include "common/log.h"

struct rsd_store_checkpointer {
        uv_timer_t timer;
        uv_work_t work;
        sqlite3 *db;
        bool busy, stopping, timer_closed;
        int rc;                 /* of the last checkpoint */
};

static void maybe_free(rsd_store_checkpointer *c) {
        if (!c->stopping || c->busy || !c->timer_closed)
                return;
        sqlite3_close_v2(c->db);
        free(c);
}

static void checkpoint_work(uv_work_t *w) {
        rsd_store_checkpointer *c = w->data;
        int log_frames = 0, done = 0;
        c->rc = sqlite3_wal_checkpoint_v2(c->db, NULL, SQLITE_CHECKPOINT_PASSIVE, &log_frames, &done);
}

static void checkpoint_done(uv_work_t *w, int status) {
        rsd_store_checkpointer *c = w->data;
        c->busy = false;
        /* SQLITE_BUSY: a writer or reader was in the way; the next tick tries again */
        if (status == 0 && c->rc != SQLITE_OK && c->rc != SQLITE_BUSY)
                log_warning("WAL checkpoint failed: %s", sqlite3_errstr(c->rc));
        maybe_free(c);
}

static void on_tick(uv_timer_t *t) {
        rsd_store_checkpointer *c = t->data;
        if (c->busy || c->stopping)
                return;
        c->work.data = c;
        if (uv_queue_work(t->loop, &c->work, checkpoint_work, checkpoint_done) == 0)
                c->busy = true;
}

static void on_timer_closed(uv_handle_t *h) {
        rsd_store_checkpointer *c = h->data;
        c->timer_closed = true;
        maybe_free(c);
}

int rsd_store_checkpointer_start(uv_loop_t *loop, rsd_store *loop_store, unsigned interval_ms,
                                 rsd_store_checkpointer **ret) {
        rsd_store_checkpointer *c = calloc(1, sizeof(*c));
        if (!c)
                return -ENOMEM;
        int rc = sqlite3_open_v2(rsd_store_path(loop_store), &c->db, SQLITE_OPEN_READWRITE | SQLITE_OPEN_NOMUTEX,
                                 NULL);
        if (rc != SQLITE_OK) {
                sqlite3_close_v2(c->db);
                free(c);
                return -EIO;
        }
        sqlite3_wal_autocheckpoint(rsd_store_db(loop_store), 0);
        uv_timer_init(loop, &c->timer);
        c->timer.data = c;
        uv_timer_start(&c->timer, on_tick, interval_ms, interval_ms);
        *ret = c;
        return 0;
}

void rsd_store_checkpointer_stop(rsd_store_checkpointer *c) {
        if (!c || c->stopping)
                return;
        c->stopping = true;
        uv_close((uv_handle_t *)&c->timer, on_timer_closed);
}
