/* The fake transport. See usb_transport_fake.h. */
#include "usb_transport_fake.h"

#include <errno.h>
#include <stdlib.h>
#include <string.h>

#define PAYLOAD_CAP (4u << 20)
#define MAX_PENDING 64
#define N_EP 3

struct rsd_usb_device {
        int refs;
        rsd_fake_usb *f;
        bool present;
};

struct rsd_usb_handle {
        struct rsd_usb_device *dev;
};

typedef struct ep_state {
        uint8_t *payload;       /* the payload being delivered in pieces */
        size_t len, off;
        bool zlp;               /* it ended on a full transfer: a ZLP follows */
        uint64_t due_us;
        unsigned faults[5];
        uint64_t silent_until_us;
} ep_state;

struct rsd_fake_usb {
        rsd_usb_transport t;
        rsd_d435_model *m;
        rsd_d435_model_opts o;
        struct rsd_usb_device *dev;   /* the plugged-in one, or NULL */
        uv_timer_t tick;
        bool freeing;
        rsd_usb_xfer *pending[MAX_PENDING];
        int n_pending;
        bool cancelled[MAX_PENDING];
        ep_state ep[N_EP];
        bool hotplug_on;
        rsd_usb_hotplug_cb hp_cb;
        void *hp_user;
        struct { struct rsd_usb_device *dev; bool arrived; } events[8];
        int n_events;
        int open_err, claim_err;
        bool fail_xu;
        rsd_fake_usb_stats st;
};

static rsd_fake_usb *fk(rsd_usb_transport *t) {
        return (rsd_fake_usb *) t;
}

static int ep_index(uint8_t ep) {
        int s = rsd_d435_endpoint_stream(ep);
        return s >= 0 && s < N_EP ? s : -1;
}

static uint64_t now_us(rsd_fake_usb *f) {
        return uv_now(f->t.loop) * 1000;
}

static struct rsd_usb_device *dev_new(rsd_fake_usb *f) {
        struct rsd_usb_device *d = calloc(1, sizeof(*d));
        d->refs = 1;
        d->f = f;
        d->present = true;
        return d;
}

static rsd_usb_device *fk_ref(rsd_usb_transport *t, rsd_usb_device *d) {
        d->refs++;
        return d;
}

static void fk_unref(rsd_usb_transport *t, rsd_usb_device *d) {
        if (d && --d->refs == 0)
                free(d);
}

static void on_tick(uv_timer_t *h);

static void arm(rsd_fake_usb *f) {
        if (!f->freeing && !uv_is_active((uv_handle_t *) &f->tick))
                uv_timer_start(&f->tick, on_tick, 1, 1);
}

static void complete(rsd_fake_usb *f, int i, rsd_usb_status st, size_t actual) {
        rsd_usb_xfer *x = f->pending[i];
        memmove(&f->pending[i], &f->pending[i + 1], (size_t) (f->n_pending - i - 1) * sizeof(f->pending[0]));
        memmove(&f->cancelled[i], &f->cancelled[i + 1], (size_t) (f->n_pending - i - 1) * sizeof(f->cancelled[0]));
        f->n_pending--;
        f->st.pending--;
        f->st.completions++;
        x->status = st;
        x->actual = actual;
        x->cb(x);
}

/* Serves transfer i if its endpoint has something due; returns true if it completed. */
static bool serve(rsd_fake_usb *f, int i) {
        rsd_usb_xfer *x = f->pending[i];
        int e = ep_index(x->endpoint);
        ep_state *s;
        uint64_t now = now_us(f);

        if (e < 0) {
                complete(f, i, RSD_USB_ERROR, 0);
                return true;
        }
        s = &f->ep[e];
        if (s->off < s->len || s->zlp) {
                size_t n = s->len - s->off < x->length ? s->len - s->off : x->length;
                memcpy(x->buf, s->payload + s->off, n);
                s->off += n;
                if (s->off == s->len && !s->zlp && n == x->length && n > 0)
                        s->zlp = true;       /* ended on a full transfer: the next gets a ZLP */
                else if (n == 0)
                        s->zlp = false;
                complete(f, i, RSD_USB_COMPLETED, n);
                return true;
        }
        if (now < s->silent_until_us)
                return false;
        for (int k = RSD_FAKE_TIMEOUT; k <= RSD_FAKE_OVERFLOW; k++)
                if (s->faults[k]) {
                        s->faults[k]--;
                        static const rsd_usb_status st[] = { RSD_USB_TIMED_OUT, RSD_USB_ERROR, RSD_USB_OVERFLOW };
                        if (k == RSD_FAKE_OVERFLOW)     /* the payload it would have carried is lost */
                                (void) rsd_d435_model_payload(f->m, e, now, s->payload, PAYLOAD_CAP);
                        complete(f, i, st[k], 0);
                        return true;
                }
        if (now < s->due_us && !rsd_d435_model_mid_frame(f->m, e))
                return false;
        int n = rsd_d435_model_payload(f->m, e, now, s->payload, PAYLOAD_CAP);
        if (n == -EAGAIN)
                return false;
        if (n == -EPIPE) {
                complete(f, i, RSD_USB_STALL, 0);
                return true;
        }
        if (n < 0) {
                complete(f, i, RSD_USB_ERROR, 0);
                return true;
        }
        uint32_t iv = rsd_d435_model_frame_interval_us(f->m, e);
        s->due_us = (s->due_us && now - s->due_us < iv ? s->due_us : now) + iv;
        s->len = (size_t) n;
        s->off = 0;
        s->zlp = false;
        if (s->faults[RSD_FAKE_SHORT]) {
                s->faults[RSD_FAKE_SHORT]--;
                s->len /= 2;                 /* the rest never arrives */
        }
        return serve(f, i);
}

static void on_tick(uv_timer_t *h) {
        rsd_fake_usb *f = h->data;

        while (f->n_events) {
                struct rsd_usb_device *d = f->events[0].dev;
                bool arrived = f->events[0].arrived;
                memmove(&f->events[0], &f->events[1], (size_t) (f->n_events - 1) * sizeof(f->events[0]));
                f->n_events--;
                if (f->hp_cb)
                        f->hp_cb(&f->t, d, arrived, f->hp_user);
                fk_unref(&f->t, d);
        }
        for (int i = 0; i < f->n_pending;) {
                rsd_usb_xfer *x = f->pending[i];
                if (f->cancelled[i])
                        complete(f, i, RSD_USB_CANCELLED, 0);
                else if (!x->handle->dev->present)
                        complete(f, i, RSD_USB_NO_DEVICE, 0);
                else if (!serve(f, i))
                        i++;
        }
        if (f->n_pending == 0 && f->n_events == 0)
                uv_timer_stop(&f->tick);
}

static void on_closed(uv_handle_t *h) {
        rsd_fake_usb *f = h->data;
        for (int e = 0; e < N_EP; e++)
                free(f->ep[e].payload);
        fk_unref(&f->t, f->dev);
        for (int i = 0; i < f->n_events; i++)
                fk_unref(&f->t, f->events[i].dev);
        rsd_d435_model_free(f->m);
        free(f);
}

static void fk_free(rsd_usb_transport *t) {
        rsd_fake_usb *f = fk(t);
        f->freeing = true;
        uv_close((uv_handle_t *) &f->tick, on_closed);
}

static int fk_get_devices(rsd_usb_transport *t, rsd_usb_device ***ret) {
        rsd_fake_usb *f = fk(t);
        rsd_usb_device **list = calloc(2, sizeof(*list));
        int n = 0;

        if (!list)
                return -ENOMEM;
        if (f->dev)
                list[n++] = fk_ref(t, f->dev);
        *ret = list;
        return n;
}

static void fk_free_devices(rsd_usb_transport *t, rsd_usb_device **list, int n) {
        for (int i = 0; i < n; i++)
                fk_unref(t, list[i]);
        free(list);
}

static int fk_device_info(rsd_usb_transport *t, rsd_usb_device *d, rsd_usb_device_info *ret) {
        uint8_t dd[18];
        rsd_fake_usb *f = fk(t);

        if (rsd_d435_device_descriptor(&f->o, dd, sizeof(dd)) != 18)
                return -EIO;
        *ret = (rsd_usb_device_info) { .vid = (uint16_t) (dd[8] | dd[9] << 8), .pid = (uint16_t) (dd[10] | dd[11] << 8),
                                       .bcd_usb = (uint16_t) (dd[2] | dd[3] << 8), .bus = 2, .address = 7 };
        strcpy(ret->port, "2-1.4");
        return 0;
}

static int fk_open(rsd_usb_transport *t, rsd_usb_device *d, bool detach, rsd_usb_handle **ret) {
        rsd_fake_usb *f = fk(t);
        if (!d->present)
                return -ENODEV;
        if (f->open_err)
                return f->open_err;
        struct rsd_usb_handle *h = calloc(1, sizeof(*h));
        h->dev = fk_ref(t, d);
        f->st.opens++;
        f->st.open_handles++;
        *ret = h;
        return 0;
}

static void fk_close(rsd_usb_transport *t, rsd_usb_handle *h) {
        rsd_fake_usb *f = fk(t);
        if (!h)
                return;
        for (int i = 0; i < f->n_pending; i++)
                if (f->pending[i]->handle == h)
                        abort();             /* closed with a transfer in flight: a camera bug */
        f->st.closes++;
        f->st.open_handles--;
        fk_unref(t, h->dev);
        free(h);
}

static int fk_claim(rsd_usb_transport *t, rsd_usb_handle *h, int iface) {
        rsd_fake_usb *f = fk(t);
        if (!h->dev->present)
                return -ENODEV;
        if (f->claim_err)
                return f->claim_err;
        f->st.claims++;
        return 0;
}

static int fk_release(rsd_usb_transport *t, rsd_usb_handle *h, int iface) {
        return h->dev->present ? 0 : -ENODEV;
}

static int fk_control(rsd_usb_transport *t, rsd_usb_handle *h, uint8_t rt, uint8_t req, uint16_t value,
                      uint16_t index, uint8_t *data, uint16_t length, unsigned timeout_ms) {
        if (!h->dev->present)
                return -ENODEV;
        if (fk(t)->fail_xu && (rt & 0x1F) == 0x01 && index >> 8 == 3)
                return -EPIPE;
        return rsd_d435_model_control(fk(t)->m, rt, req, value, index, data, length);
}

static int fk_clear_halt(rsd_usb_transport *t, rsd_usb_handle *h, uint8_t ep) {
        rsd_fake_usb *f = fk(t);
        int e = ep_index(ep);
        if (!h->dev->present)
                return -ENODEV;
        f->st.clear_halts++;
        if (e >= 0) {
                f->ep[e].len = f->ep[e].off = 0;    /* a halted endpoint drops what it held */
                f->ep[e].zlp = false;
                rsd_d435_model_clear_halt(f->m, e);
        }
        return 0;
}

static int fk_xfer_init(rsd_usb_transport *t, rsd_usb_xfer *x) {
        return 0;
}

static void fk_xfer_done(rsd_usb_transport *t, rsd_usb_xfer *x) {
        for (int i = 0; i < fk(t)->n_pending; i++)
                if (fk(t)->pending[i] == x)
                        abort();             /* freed in flight */
}

static int fk_submit(rsd_usb_transport *t, rsd_usb_xfer *x) {
        rsd_fake_usb *f = fk(t);
        if (!x->handle->dev->present)
                return -ENODEV;
        if (f->n_pending >= MAX_PENDING)
                return -ENOMEM;
        for (int i = 0; i < f->n_pending; i++)
                if (f->pending[i] == x)
                        abort();             /* submitted twice */
        f->cancelled[f->n_pending] = false;
        f->pending[f->n_pending++] = x;
        f->st.submits++;
        f->st.pending++;
        arm(f);
        return 0;
}

static int fk_cancel(rsd_usb_transport *t, rsd_usb_xfer *x) {
        rsd_fake_usb *f = fk(t);
        for (int i = 0; i < f->n_pending; i++)
                if (f->pending[i] == x) {
                        f->cancelled[i] = true;
                        f->st.cancels++;
                        arm(f);
                        return 0;
                }
        return -ENOENT;
}

static int fk_hotplug_register(rsd_usb_transport *t, uint16_t vid, rsd_usb_hotplug_cb cb, void *user) {
        rsd_fake_usb *f = fk(t);
        if (!f->hotplug_on)
                return -EOPNOTSUPP;
        f->hp_cb = cb;
        f->hp_user = user;
        return 0;
}

static const rsd_usb_transport_ops fk_ops = {
        .name = "fake",
        .free = fk_free,
        .get_devices = fk_get_devices,
        .free_devices = fk_free_devices,
        .ref = fk_ref,
        .unref = fk_unref,
        .device_info = fk_device_info,
        .open = fk_open,
        .close = fk_close,
        .claim = fk_claim,
        .release = fk_release,
        .control = fk_control,
        .clear_halt = fk_clear_halt,
        .xfer_init = fk_xfer_init,
        .xfer_done = fk_xfer_done,
        .submit = fk_submit,
        .cancel = fk_cancel,
        .hotplug_register = fk_hotplug_register,
};

int rsd_fake_usb_new(uv_loop_t *loop, const rsd_d435_model_opts *o, bool present, rsd_fake_usb **ret_f,
                     rsd_usb_transport **ret_t) {
        rsd_fake_usb *f = calloc(1, sizeof(*f));
        int r;

        if (!f)
                return -ENOMEM;
        f->o = o ? *o : (rsd_d435_model_opts) { 0 };
        r = rsd_d435_model_new(&f->o, &f->m);
        if (r < 0) {
                free(f);
                return r;
        }
        for (int e = 0; e < N_EP; e++)
                f->ep[e].payload = malloc(PAYLOAD_CAP);
        f->t.ops = &fk_ops;
        f->t.loop = loop;
        f->hotplug_on = true;
        uv_timer_init(loop, &f->tick);
        f->tick.data = f;
        if (present)
                f->dev = dev_new(f);
        *ret_f = f;
        *ret_t = &f->t;
        return 0;
}

rsd_d435_model *rsd_fake_usb_model(rsd_fake_usb *f) {
        return f->m;
}

void rsd_fake_usb_inject(rsd_fake_usb *f, uint8_t ep, rsd_fake_fault kind, unsigned n) {
        int e = ep_index(ep);
        if (e < 0)
                return;
        if (kind == RSD_FAKE_SILENCE)
                f->ep[e].silent_until_us = now_us(f) + (uint64_t) n * 1000;
        else
                f->ep[e].faults[kind] += n;
}

static void queue_event(rsd_fake_usb *f, struct rsd_usb_device *d, bool arrived) {
        if (!f->hp_cb || f->n_events >= 8)
                return;
        f->events[f->n_events].dev = fk_ref(&f->t, d);
        f->events[f->n_events++].arrived = arrived;
        arm(f);
}

void rsd_fake_usb_unplug(rsd_fake_usb *f) {
        if (!f->dev)
                return;
        f->dev->present = false;
        queue_event(f, f->dev, false);
        fk_unref(&f->t, f->dev);
        f->dev = NULL;
        for (int e = 0; e < N_EP; e++)
                f->ep[e].len = f->ep[e].off = 0, f->ep[e].zlp = false, f->ep[e].due_us = 0;
        arm(f);
}

void rsd_fake_usb_replug(rsd_fake_usb *f, int n_arrivals) {
        if (f->dev)
                return;
        rsd_d435_model_reset(f->m);
        f->dev = dev_new(f);
        for (int i = 0; i < n_arrivals; i++)
                queue_event(f, f->dev, true);
}

void rsd_fake_usb_set_errors(rsd_fake_usb *f, int open_err, int claim_err) {
        f->open_err = open_err;
        f->claim_err = claim_err;
}

void rsd_fake_usb_fail_xu(rsd_fake_usb *f, bool on) {
        f->fail_xu = on;
}

void rsd_fake_usb_set_hotplug(rsd_fake_usb *f, bool on) {
        f->hotplug_on = on;
}

void rsd_fake_usb_get_stats(rsd_fake_usb *f, rsd_fake_usb_stats *ret) {
        *ret = f->st;
}
