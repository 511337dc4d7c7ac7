/* rsd-usbemu: runs a program against an emulated RealSense D435 under umockdev.
 *
 *   rsd-usbemu [OPTIONS] -- PROGRAM [ARGS...]
 *
 * It builds a umockdev testbed holding one USB device (sysfs attributes and the binary
 * "descriptors" from tests/usbemu/d435_model.c, node /dev/bus/usb/002/NNN), serves the
 * usbfs ioctls libusb 1.0.26 issues on that node from the model, and runs PROGRAM with
 * UMOCKDEV_DIR and LD_PRELOAD=libumockdev-preload.so.0, so the program's own libusb
 * enumerates, opens, claims and streams from the emulated camera. The preload forwards each
 * ioctl over a socket to this process (as umockdev-run does), where the testbed's worker
 * thread runs the handler. It exits with PROGRAM's status (128+N for signal N).
 *
 * Options:
 *   --d415            a D415 (PID 0x0AD3) instead of a D435
 *   --usb2            a USB 2.1 link: bcdUSB 0x0210, high speed, 512-byte packets, USB2 modes
 *   --uvc 0x0110      the bcdUVC (0x0100, 0x0110, 0x0150: probe control 26/34/48 bytes)
 *   --z16             the mainline 'Z16 ' depth GUID instead of Intel's D16
 *   --uvcvideo        interfaces start bound to "uvcvideo": claiming needs a detach first
 *   --payload-size N  frames in payloads of at most N bytes each (dwMaxPayloadTransferSize),
 *                     not one payload per frame
 *   --unplugged       start with the camera unplugged (a "plug" command attaches it)
 *   --control PATH    also accept commands on a Unix stream socket at PATH (a line each,
 *                     answered by one line; any number per connection); PROGRAM finds
 *                     the path in $RSD_USBEMU_CONTROL
 *   --verbose         log every ioctl to stderr
 *
 * Commands (stdin, or --control), each answered "usbemu: ok ..." or "usbemu: error ..." (on
 * stdout for stdin; stdin at EOF is ignored):
 *   unplug                     URBs in flight end with -ESHUTDOWN (LIBUSB_TRANSFER_NO_DEVICE),
 *                              later ioctls fail with ENODEV, the device leaves the testbed
 *                              with a "remove" uevent (libusb hotplug: LEFT)
 *   plug                       the device comes back at a new address ("add" uevent), in its
 *                              power-on state
 *   fault err|noeof|fid|short|stall N [depth|ir|color [after K]]
 *                              inject N faults into the stream's next frames (default depth;
 *                              see rsd_d435_fault in d435_model.h), or after K more good ones
 *   stats [depth|ir|color]     "ok frames=F payloads=P err=.. noeof=.. fid=.. short=.. stall=..
 *                              stalled_urbs=.. clear_halts=.. committed=0|1 interval_us=.."
 *   state                      "ok attached=0|1 devnode=... claimed=MASK bound=MASK (held by
 *                              uvcvideo) submits=N reaps=N pending=DEPTH,IR,COLOR done=N
 *                              ready=0|1 fifo_bytes=N (the node's readiness) last_ioctl=REQ
 *                              last_result=R errors=N last_ioctl_ms_ago=MS"
 *   quit                       SIGTERM to PROGRAM; exit with its status when it ends
 * A HWRST command to the camera re-enumerates it (unplug, plug 300 ms later).
 *
 * Frames are paced by the committed frame interval (a 1 ms timer completes the bulk URBs
 * that are due). The device node is a FIFO held by the harness instead of umockdev's
 * regular file, and is writable (POLLOUT, as usbfs signals completions) exactly while
 * completed URBs wait to be reaped: so the program's poll()/epoll (libusb's own, or a
 * libuv uv_poll on libusb's pollfds) sleeps until there is something to reap. A regular
 * file would be always ready for poll() and refused by epoll_ctl (EPERM).
 *
 * $RSD_USBEMU_FIFO_DELAY_MS delays making the node a FIFO on a replug (a test of the race
 * that plug_locked avoids).
 */
#include "d435_model.h"

#include <errno.h>
#include <glib-unix.h>
#include <glib.h>
#include <gio/gio.h>
#include <gio/gunixsocketaddress.h>
#include <sys/ioctl.h>
#include <linux/usbdevice_fs.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <fcntl.h>
#include <sys/prctl.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <umockdev.h>
#include <unistd.h>

#define BUSNUM 2
#define DEVPATH "/devices/pci0000:00/0000:00:14.0/usb2/2-1"
#define SYSPATH "/sys" DEVPATH

typedef struct urb {
        UMockdevIoctlClient *owner;   /* the connection that submitted it (reaped only there) */
        UMockdevIoctlData *data;      /* struct usbdevfs_urb, as resolved at submit */
        UMockdevIoctlData *buf;       /* its buffer */
        gulong addr;                  /* the client's urb pointer (DISCARDURB) */
        int generation;               /* the attachment it was submitted on */
        uint8_t endpoint, type;
} urb;

typedef struct emu {
        GMutex lock;                  /* everything below: the worker thread serves ioctls */
        UMockdevTestbed *tb;
        UMockdevIoctlBase *handler;
        rsd_d435_model *model;
        rsd_d435_model_opts opts;
        bool uvcvideo, verbose;
        bool attached;
        int generation;               /* bumped by every plug */
        int devnum;
        char devnode[64];
        GQueue pending[_RSD_D435_STREAM_MAX];   /* bulk IN URBs per stream, in order */
        GQueue idle;                  /* interrupt URBs: complete only when discarded or unplugged */
        GQueue done;                  /* completed URBs, reaped in order */
        gint64 next_due[_RSD_D435_STREAM_MAX];
        gint64 t0;
        uint32_t claimed;
        uint64_t reaps, submits;      /* REAPURB(NDELAY) and SUBMITURB calls, for "state" */
        gint64 last_ioctl;            /* when, and which, the last ioctl was */
        gulong last_request;
        long last_result;
        uint64_t errors;              /* ioctls answered with an error other than EAGAIN */
        uint32_t bound;               /* interfaces the "kernel driver" holds */
        /* The node under $UMOCKDEV_DIR/dev is a FIFO we hold open, standing in for the usbfs
         * fd's readiness: writable (POLLOUT) exactly while URBs wait to be reaped. umockdev
         * makes it a regular file, which poll() always reports ready (libusb would spin) and
         * epoll refuses (EPERM: a libuv program could not watch it at all). */
        int fifo, old_fifo;           /* the current attachment's, the last unplugged one's */
        int old_generation;
        bool ready, old_ready;
        GMainLoop *loop;
        GPid child;
        int child_status;
        bool child_exited, quitting;
} emu;

static emu E;

#define logv(...) do { if (E.verbose) fprintf(stderr, "usbemu: " __VA_ARGS__); } while (0)

/* ------------------------------------------------------------------ URB bookkeeping */

static void urb_free(urb *u) {
        if (!u)
                return;
        g_clear_object(&u->buf);
        g_clear_object(&u->data);
        g_clear_object(&u->owner);
        g_free(u);
}

static struct usbdevfs_urb *urb_struct(urb *u) {
        return (struct usbdevfs_urb *) u->data->data;
}

static void urb_finish(urb *u, int status, int actual) {
        struct usbdevfs_urb *s = urb_struct(u);
        s->status = status;
        s->actual_length = actual;
        g_queue_push_tail(&E.done, u);
}

/* A full pipe is not writable; reading one page (written page by page) frees a slot. */
static void fifo_set(int fd, bool ready) {
        static const char page[4096];
        char buf[4096];
        if (fd < 0)
                return;
        if (ready) {
                if (read(fd, buf, sizeof(buf)) < 0)
                        fprintf(stderr, "usbemu: fifo read: %m\n");
        } else {
                while (write(fd, page, sizeof(page)) == (ssize_t) sizeof(page))
                        ;
        }
}

static void update_ready(void) {
        bool cur = false, old = false;
        for (GList *l = E.done.head; l; l = l->next) {
                urb *u = l->data;
                if (u->generation == E.generation && E.fifo >= 0)
                        cur = true;
                else if (u->generation == E.old_generation)
                        old = true;
        }
        if (cur != E.ready)
                fifo_set(E.fifo, cur);
        E.ready = cur;
        if (old != E.old_ready)
                fifo_set(E.old_fifo, old);
        E.old_ready = old;
}

static int fifo_create(const char *root, const char *devnode) {
        g_autofree char *path = g_build_filename(root, devnode, NULL);
        if (unlink(path) < 0 || mkfifo(path, 0644) < 0)
                return -errno;
        int fd = open(path, O_RDWR | O_NONBLOCK | O_CLOEXEC);
        if (fd < 0)
                return -errno;
        fifo_set(fd, false);
        return fd;
}

/* Completes the due bulk URBs of a stream with payloads from the model. */
static void service_stream(rsd_d435_stream s, gint64 now) {
        GQueue *q = &E.pending[s];
        while (!g_queue_is_empty(q) && rsd_d435_model_committed(E.model, s)) {
                urb *u = g_queue_peek_head(q);
                bool mid = rsd_d435_model_mid_frame(E.model, s);
                if (!mid && now < E.next_due[s])
                        break;
                /* a frame's timestamps are its scheduled time, as a sensor's would be, not
                 * when this thread got round to it */
                gint64 t = (mid || E.next_due[s] == 0) ? now : E.next_due[s];
                int r = rsd_d435_model_payload(E.model, s, (uint64_t) (t - E.t0), u->buf->data,
                                               (size_t) urb_struct(u)->buffer_length);
                if (r == -EAGAIN)
                        break;
                g_queue_pop_head(q);
                if (r < 0) {
                        urb_finish(u, r, 0);
                        continue;
                }
                urb_finish(u, 0, r);
                if (!rsd_d435_model_mid_frame(E.model, s)) {
                        /* Keep the frame clock; a host more than a frame late restarts it. */
                        gint64 iv = rsd_d435_model_frame_interval_us(E.model, s);
                        E.next_due[s] += iv;
                        if (E.next_due[s] <= now)
                                E.next_due[s] = now + iv;
                }
        }
}

static urb *take_done(UMockdevIoctlClient *c) {
        for (GList *l = E.done.head; l; l = l->next) {
                urb *u = l->data;
                if (u->owner == c) {
                        g_queue_delete_link(&E.done, l);
                        return u;
                }
        }
        return NULL;
}

/* Moves every URB in flight to the done queue with a status (unplug: -ESHUTDOWN). */
static void kill_all(int status) {
        for (int s = 0; s < _RSD_D435_STREAM_MAX; s++) {
                urb *u;
                while ((u = g_queue_pop_head(&E.pending[s])))
                        urb_finish(u, status, 0);
        }
        urb *u;
        while ((u = g_queue_pop_head(&E.idle)))
                urb_finish(u, status, 0);
}

static bool discard(gulong addr) {
        GQueue *qs[_RSD_D435_STREAM_MAX + 1];
        for (int s = 0; s < _RSD_D435_STREAM_MAX; s++)
                qs[s] = &E.pending[s];
        qs[_RSD_D435_STREAM_MAX] = &E.idle;
        for (int i = 0; i <= _RSD_D435_STREAM_MAX; i++)
                for (GList *l = qs[i]->head; l; l = l->next) {
                        urb *u = l->data;
                        if (u->addr == addr) {
                                g_queue_delete_link(qs[i], l);
                                urb_finish(u, -ENOENT, 0);
                                return true;
                        }
                }
        return false;
}

/* ------------------------------------------------------------------ plug / unplug */

static void unplug_locked(void);
static int plug_locked(void);

static int describe_device(char **ret) {
        uint8_t dev[18], cfg[8192];
        int nd = rsd_d435_device_descriptor(&E.opts, dev, sizeof(dev));
        int nc = rsd_d435_config_descriptor(&E.opts, cfg, sizeof(cfg));
        if (nd < 0)
                return nd;
        if (nc < 0)
                return nc;
        GString *hex = g_string_new(NULL);
        for (int i = 0; i < nd; i++)
                g_string_append_printf(hex, "%02x", dev[i]);
        for (int i = 0; i < nc; i++)
                g_string_append_printf(hex, "%02x", cfg[i]);
        const rsd_d435_model_opts *o = &E.opts;
        *ret = g_strdup_printf(
                "P: %s\n"
                "N: bus/usb/%03d/%03d\n"
                "E: SUBSYSTEM=usb\n"
                "E: DEVTYPE=usb_device\n"
                "E: DRIVER=usb\n"
                "E: BUSNUM=%03d\n"
                "E: DEVNUM=%03d\n"
                "E: DEVNAME=/dev/bus/usb/%03d/%03d\n"
                "E: PRODUCT=8086/%x/%x\n"
                "E: ID_VENDOR_ID=8086\n"
                "E: ID_MODEL_ID=%04x\n"
                "E: ID_SERIAL_SHORT=%s\n"
                "A: idVendor=8086\\n\n"
                "A: idProduct=%04x\\n\n"
                "A: bcdDevice=%04x\\n\n"
                "A: bDeviceClass=ef\\n\n"
                "A: bNumConfigurations=1\\n\n"
                "A: bConfigurationValue=1\\n\n"
                "A: bNumInterfaces= 5\\n\n"
                "A: busnum=%d\\n\n"
                "A: devnum=%d\\n\n"
                "A: devpath=1\\n\n"
                "A: speed=%s\\n\n"
                "A: version=%s\\n\n"
                "A: maxchild=0\\n\n"
                "A: manufacturer=Intel(R) RealSense(TM)\\n\n"
                "A: product=%s\\n\n"
                "A: serial=%s\\n\n"
                "H: descriptors=%s\n",
                DEVPATH, BUSNUM, E.devnum, BUSNUM, E.devnum, BUSNUM, E.devnum,
                o->pid, RSD_D435_BCD_DEVICE, o->pid, rsd_d435_serial(o), o->pid,
                RSD_D435_BCD_DEVICE, BUSNUM, E.devnum, o->usb2 ? "480" : "5000",
                o->usb2 ? " 2.10" : " 3.20", rsd_d435_product(o), rsd_d435_serial(o), hex->str);
        g_string_free(hex, TRUE);
        return 0;
}

/* umockdev delivers uevents to the sockets $UMOCKDEV_DIR/event<N> that the programs' udev
 * monitors bind: renamed, they receive nothing. */
static void uevents_hold(const char *root, bool hold) {
        GDir *d = g_dir_open(root, 0, NULL);
        const char *name;
        const char *from = hold ? "event" : "held-event";
        if (!d)
                return;
        while ((name = g_dir_read_name(d))) {
                if (!g_str_has_prefix(name, from) || !g_ascii_isdigit(name[strlen(from)]))
                        continue;
                g_autofree char *a = g_build_filename(root, name, NULL);
                g_autofree char *b = g_strdup_printf("%s/%s%s", root, hold ? "held-event" : "event",
                                                     name + strlen(from));
                if (rename(a, b) < 0)
                        fprintf(stderr, "usbemu: rename %s: %m\n", a);
        }
        g_dir_close(d);
}

static int plug_locked(void) {
        g_autoptr(GError) err = NULL;
        g_autofree char *desc = NULL;
        int r;

        if (E.attached)
                return -EALREADY;
        E.devnum++;
        E.generation++;
        snprintf(E.devnode, sizeof(E.devnode), "/dev/bus/usb/%03d/%03d", BUSNUM, E.devnum);
        rsd_d435_model_reset(E.model);
        E.claimed = 0;
        E.bound = E.uvcvideo ? (1u << RSD_D435_N_INTERFACES) - 1 : 0;
        for (int s = 0; s < _RSD_D435_STREAM_MAX; s++)
                E.next_due[s] = 0;
        r = describe_device(&desc);
        if (r < 0)
                return r;
        /* the ioctl socket must exist before the node appears (libusb may open it at once) */
        if (!umockdev_testbed_attach_ioctl(E.tb, E.devnode, E.handler, &err)) {
                fprintf(stderr, "usbemu: attach_ioctl %s: %s\n", E.devnode, err->message);
                return -EIO;
        }
        /* add_from_string sends the "add" uevent before the node can become a FIFO: hold
         * the listeners back meanwhile, and announce the device when it is ready */
        g_autofree char *root = umockdev_testbed_get_root_dir(E.tb);
        uevents_hold(root, true);
        if (!umockdev_testbed_add_from_string(E.tb, desc, &err)) {
                uevents_hold(root, false);
                fprintf(stderr, "usbemu: add device: %s\n", err->message);
                return -EIO;
        }
        const char *delay = getenv("RSD_USBEMU_FIFO_DELAY_MS");   /* to test the race */
        if (delay && E.generation > 1)
                g_usleep((gulong) atoi(delay) * 1000);
        E.fifo = fifo_create(root, E.devnode);
        uevents_hold(root, false);
        if (E.fifo < 0) {
                fprintf(stderr, "usbemu: cannot make %s%s a FIFO: %s\n", root, E.devnode, g_strerror(-E.fifo));
                return E.fifo;
        }
        E.ready = false;
        E.attached = true;
        umockdev_testbed_uevent(E.tb, SYSPATH, "add");
        logv("plugged at %s\n", E.devnode);
        return 0;
}

static void unplug_locked(void) {
        g_autoptr(GError) err = NULL;
        if (!E.attached)
                return;
        E.attached = false;
        if (E.old_fifo >= 0) {
                fifo_set(E.old_fifo, false);   /* a client still holding it must not spin */
                close(E.old_fifo);
        }
        E.old_fifo = E.fifo;
        E.old_generation = E.generation;
        E.old_ready = E.ready;
        E.fifo = -1;
        E.ready = false;
        kill_all(-ESHUTDOWN);
        update_ready();
        /* umockdev 0.17 does not send "remove" from remove_device (later versions do: a
         * duplicate removal is harmless to libusb) */
        umockdev_testbed_uevent(E.tb, SYSPATH, "remove");
        umockdev_testbed_remove_device(E.tb, SYSPATH);
        if (!umockdev_testbed_detach_ioctl(E.tb, E.devnode, &err))
                fprintf(stderr, "usbemu: detach_ioctl %s: %s\n", E.devnode, err->message);
        rsd_d435_model_reset(E.model);
        logv("unplugged %s\n", E.devnode);
}

static gboolean replug_cb(gpointer user) {
        g_mutex_lock(&E.lock);
        plug_locked();
        g_mutex_unlock(&E.lock);
        return G_SOURCE_REMOVE;
}

static gboolean hwrst_cb(gpointer user) {
        g_mutex_lock(&E.lock);
        unplug_locked();
        g_mutex_unlock(&E.lock);
        g_timeout_add(300, replug_cb, NULL);
        return G_SOURCE_REMOVE;
}

/* Should a program still open the node before it became a FIFO (plug_locked holds the
 * uevent back, so only if the way umockdev finds listeners changes), it would hold a
 * regular file its poll loop cannot use. A client's open has finished when it connects the
 * ioctl socket: check then whether the program holds the unlinked file, and if so
 * re-enumerate the camera, as a flaky hub would. */
static bool child_holds_stale_node(const char *devnode) {
        g_autofree char *root = umockdev_testbed_get_root_dir(E.tb);
        g_autofree char *stale = g_strdup_printf("%s%s (deleted)", root, devnode);
        g_autofree char *dir = g_strdup_printf("/proc/%d/fd", (int) E.child);
        GDir *d = E.child > 0 ? g_dir_open(dir, 0, NULL) : NULL;
        const char *name;
        bool found = false;
        if (!d)
                return false;
        while (!found && (name = g_dir_read_name(d))) {
                g_autofree char *link = g_build_filename(dir, name, NULL);
                g_autofree char *target = g_file_read_link(link, NULL);
                found = target && strcmp(target, stale) == 0;
        }
        g_dir_close(d);
        return found;
}

static gboolean replug_now_cb(gpointer user) {
        g_mutex_lock(&E.lock);
        unplug_locked();
        g_mutex_unlock(&E.lock);
        g_timeout_add(200, replug_cb, NULL);
        return G_SOURCE_REMOVE;
}

static void client_connected_cb(UMockdevIoctlBase *handler, UMockdevIoctlClient *client, gpointer user) {
        g_mutex_lock(&E.lock);
        bool current = E.attached && strcmp(umockdev_ioctl_client_get_devnode(client), E.devnode) == 0;
        g_autofree char *node = g_strdup(E.devnode);
        g_mutex_unlock(&E.lock);
        if (current && child_holds_stale_node(node)) {
                fprintf(stderr, "usbemu: the program opened %s before it became a FIFO; re-plugging\n", node);
                g_idle_add(replug_now_cb, NULL);
        }
}

/* ------------------------------------------------------------------ ioctl handler */

static int endpoint_known(uint8_t ep) {
        return ep == RSD_D435_EP_STATUS || rsd_d435_endpoint_stream(ep) >= 0;
}

static void after_control(void) {
        if (rsd_d435_model_take_reset(E.model))
                g_idle_add(hwrst_cb, NULL);   /* on the main thread, outside the handler */
}

static int do_control(uint8_t *setup, uint8_t *data) {
        uint16_t value = (uint16_t) (setup[2] | setup[3] << 8);
        uint16_t index = (uint16_t) (setup[4] | setup[5] << 8);
        uint16_t len = (uint16_t) (setup[6] | setup[7] << 8);
        int r = rsd_d435_model_control(E.model, setup[0], setup[1], value, index, data, len);
        logv("control %02x %02x %04x %04x len %u -> %d\n", setup[0], setup[1], value, index, len, r);
        after_control();
        return r;
}

/* Returns the ioctl result (>= 0) or a negative errno; a URB reaped goes into *ret_reaped. */
static long handle(UMockdevIoctlClient *c, gulong request, UMockdevIoctlData *arg, urb **ret_reaped) {
        g_autoptr(GError) err = NULL;
        bool current = E.attached && strcmp(umockdev_ioctl_client_get_devnode(c), E.devnode) == 0;
        gint64 now = g_get_monotonic_time();

        switch (request) {
        case USBDEVFS_REAPURB:
        case USBDEVFS_REAPURBNDELAY: {
                /* blocking REAPURB is answered like NDELAY: libusb only uses NDELAY */
                E.reaps++;
                if (current)
                        for (int s = 0; s < _RSD_D435_STREAM_MAX; s++)
                                service_stream((rsd_d435_stream) s, now);
                urb *u = take_done(c);
                if (!u)
                        return current ? -EAGAIN : -ENODEV;
                *ret_reaped = u;
                return 0;
        }
        case USBDEVFS_DISCARDURB:
                return discard(*(gulong *) arg->data) ? 0 : -EINVAL;
        default:
                break;
        }
        if (!current)
                return -ENODEV;

        switch (request) {
        case USBDEVFS_GET_CAPABILITIES: {
                g_autoptr(UMockdevIoctlData) d = umockdev_ioctl_data_resolve(arg, 0, sizeof(guint32), &err);
                if (!d)
                        return -EFAULT;
                *(guint32 *) d->data = USBDEVFS_CAP_ZERO_PACKET | USBDEVFS_CAP_BULK_CONTINUATION |
                                       USBDEVFS_CAP_NO_PACKET_SIZE_LIM | USBDEVFS_CAP_BULK_SCATTER_GATHER |
                                       USBDEVFS_CAP_REAP_AFTER_DISCONNECT;
                return 0;
        }
        case USBDEVFS_CLAIMINTERFACE:
        case USBDEVFS_RELEASEINTERFACE: {
                g_autoptr(UMockdevIoctlData) d = umockdev_ioctl_data_resolve(arg, 0, sizeof(unsigned int), &err);
                if (!d)
                        return -EFAULT;
                unsigned int ifn = *(unsigned int *) d->data;
                if (ifn >= RSD_D435_N_INTERFACES)
                        return -ENOENT;
                if (request == USBDEVFS_RELEASEINTERFACE) {
                        if (!(E.claimed & (1u << ifn)))
                                return -EINVAL;
                        E.claimed &= ~(1u << ifn);
                        return 0;
                }
                if (E.bound & (1u << ifn))
                        return -EBUSY;   /* held by uvcvideo */
                E.claimed |= 1u << ifn;
                return 0;
        }
        case USBDEVFS_DISCONNECT_CLAIM: {
                g_autoptr(UMockdevIoctlData) d = umockdev_ioctl_data_resolve(arg, 0, sizeof(struct usbdevfs_disconnect_claim), &err);
                if (!d)
                        return -EFAULT;
                struct usbdevfs_disconnect_claim *dc = (void *) d->data;
                if (dc->interface >= RSD_D435_N_INTERFACES)
                        return -ENOENT;
                bool bound = E.bound & (1u << dc->interface);
                bool match = bound && strcmp(dc->driver, "uvcvideo") == 0;
                if ((dc->flags & USBDEVFS_DISCONNECT_CLAIM_IF_DRIVER) && bound && !match)
                        return -EBUSY;
                if ((dc->flags & USBDEVFS_DISCONNECT_CLAIM_EXCEPT_DRIVER) && match)
                        return -EBUSY;
                E.bound &= ~(1u << dc->interface);
                E.claimed |= 1u << dc->interface;
                return 0;
        }
        case USBDEVFS_GETDRIVER: {
                g_autoptr(UMockdevIoctlData) d = umockdev_ioctl_data_resolve(arg, 0, sizeof(struct usbdevfs_getdriver), &err);
                if (!d)
                        return -EFAULT;
                struct usbdevfs_getdriver *gd = (void *) d->data;
                if (gd->interface >= RSD_D435_N_INTERFACES)
                        return -EINVAL;
                if (E.claimed & (1u << gd->interface)) {
                        snprintf(gd->driver, sizeof(gd->driver), "usbfs");
                        return 0;
                }
                if (!(E.bound & (1u << gd->interface)))
                        return -ENODATA;
                snprintf(gd->driver, sizeof(gd->driver), "uvcvideo");
                return 0;
        }
        case USBDEVFS_IOCTL: {
                g_autoptr(UMockdevIoctlData) d = umockdev_ioctl_data_resolve(arg, 0, sizeof(struct usbdevfs_ioctl), &err);
                if (!d)
                        return -EFAULT;
                struct usbdevfs_ioctl *io = (void *) d->data;
                if (io->ifno < 0 || io->ifno >= RSD_D435_N_INTERFACES)
                        return -EINVAL;
                if (io->ioctl_code == (int) USBDEVFS_DISCONNECT) {
                        if (!(E.bound & (1u << io->ifno)))
                                return -ENODATA;
                        E.bound &= ~(1u << io->ifno);
                        return 0;
                }
                if (io->ioctl_code == (int) USBDEVFS_CONNECT) {
                        if (!(E.claimed & (1u << io->ifno)))
                                E.bound |= E.uvcvideo ? 1u << io->ifno : 0;
                        return 0;
                }
                return -ENOTTY;
        }
        case USBDEVFS_CONNECTINFO: {
                g_autoptr(UMockdevIoctlData) d = umockdev_ioctl_data_resolve(arg, 0, sizeof(struct usbdevfs_connectinfo), &err);
                if (!d)
                        return -EFAULT;
                struct usbdevfs_connectinfo *ci = (void *) d->data;
                ci->devnum = (unsigned) E.devnum;
                ci->slow = 0;
                return 0;
        }
        case USBDEVFS_GET_SPEED:
                return E.opts.usb2 ? 3 : 5;   /* USB_SPEED_HIGH, USB_SPEED_SUPER */
        case USBDEVFS_SETCONFIGURATION:
                return 0;
        case USBDEVFS_SETINTERFACE: {
                g_autoptr(UMockdevIoctlData) d = umockdev_ioctl_data_resolve(arg, 0, sizeof(struct usbdevfs_setinterface), &err);
                if (!d)
                        return -EFAULT;
                struct usbdevfs_setinterface *si = (void *) d->data;
                if (si->interface >= RSD_D435_N_INTERFACES || si->altsetting != 0)
                        return -EINVAL;
                return 0;
        }
        case USBDEVFS_CLEAR_HALT:
        case USBDEVFS_RESETEP: {
                g_autoptr(UMockdevIoctlData) d = umockdev_ioctl_data_resolve(arg, 0, sizeof(unsigned int), &err);
                if (!d)
                        return -EFAULT;
                unsigned int ep = *(unsigned int *) d->data;
                if (!endpoint_known((uint8_t) ep))
                        return -ENOENT;
                int s = rsd_d435_endpoint_stream((uint8_t) ep);
                if (s >= 0 && request == USBDEVFS_CLEAR_HALT)
                        rsd_d435_model_clear_halt(E.model, (rsd_d435_stream) s);
                logv("clear_halt 0x%02x\n", ep);
                return 0;
        }
        case USBDEVFS_RESET:
                rsd_d435_model_reset(E.model);
                return 0;
        case USBDEVFS_CONTROL: {
                g_autoptr(UMockdevIoctlData) d = umockdev_ioctl_data_resolve(arg, 0, sizeof(struct usbdevfs_ctrltransfer), &err);
                if (!d)
                        return -EFAULT;
                struct usbdevfs_ctrltransfer *ct = (void *) d->data;
                uint8_t setup[8] = { ct->bRequestType, ct->bRequest, (uint8_t) ct->wValue, (uint8_t) (ct->wValue >> 8),
                                     (uint8_t) ct->wIndex, (uint8_t) (ct->wIndex >> 8), (uint8_t) ct->wLength,
                                     (uint8_t) (ct->wLength >> 8) };
                g_autoptr(UMockdevIoctlData) buf = NULL;
                uint8_t scratch[1];
                uint8_t *data = scratch;
                if (ct->wLength) {
                        buf = umockdev_ioctl_data_resolve(d, G_STRUCT_OFFSET(struct usbdevfs_ctrltransfer, data), ct->wLength, &err);
                        if (!buf)
                                return -EFAULT;
                        data = buf->data;
                }
                return do_control(setup, data);
        }
        case USBDEVFS_SUBMITURB: {
                g_autoptr(UMockdevIoctlData) d = umockdev_ioctl_data_resolve(arg, 0, sizeof(struct usbdevfs_urb), &err);
                if (!d)
                        return -EFAULT;
                struct usbdevfs_urb *s = (void *) d->data;
                E.submits++;
                if (s->buffer_length < 0)
                        return -EINVAL;
                urb *u = g_new0(urb, 1);
                u->owner = g_object_ref(c);
                u->data = g_object_ref(d);
                u->generation = E.generation;
                u->endpoint = s->endpoint;
                u->type = s->type;
                u->addr = d->client_addr;   /* what DISCARDURB names it by */
                if (s->buffer_length > 0) {
                        u->buf = umockdev_ioctl_data_resolve(d, G_STRUCT_OFFSET(struct usbdevfs_urb, buffer),
                                                             (gsize) s->buffer_length, &err);
                        if (!u->buf) {
                                urb_free(u);
                                return -EFAULT;
                        }
                }
                switch (s->type) {
                case USBDEVFS_URB_TYPE_CONTROL: {
                        if (s->buffer_length < 8) {
                                urb_free(u);
                                return -EINVAL;
                        }
                        int r = do_control(u->buf->data, u->buf->data + 8);
                        if (r < 0)
                                urb_finish(u, r, 0);
                        else
                                urb_finish(u, 0, r);
                        return 0;
                }
                case USBDEVFS_URB_TYPE_BULK: {
                        int st = rsd_d435_endpoint_stream(s->endpoint);
                        if (st < 0 || !(s->endpoint & 0x80) || !u->buf) {
                                urb_free(u);
                                return -ENOENT;
                        }
                        g_queue_push_tail(&E.pending[st], u);
                        return 0;
                }
                case USBDEVFS_URB_TYPE_INTERRUPT:
                        if (s->endpoint != RSD_D435_EP_STATUS) {
                                urb_free(u);
                                return -ENOENT;
                        }
                        g_queue_push_tail(&E.idle, u);
                        return 0;
                default:
                        urb_free(u);
                        return -EINVAL;
                }
        }
        default:
                logv("unhandled ioctl 0x%lx\n", request);
                return -ENOTTY;
        }
}

static gboolean handle_ioctl_cb(UMockdevIoctlBase *handler, UMockdevIoctlClient *client, gpointer user) {
        gulong request = umockdev_ioctl_client_get_request(client);
        UMockdevIoctlData *arg = umockdev_ioctl_client_get_arg(client);
        urb *reaped = NULL;
        long r;

        g_mutex_lock(&E.lock);
        E.last_ioctl = g_get_monotonic_time();
        E.last_request = request;
        r = handle(client, request, arg, &reaped);
        if (reaped) {
                g_autoptr(GError) err = NULL;
                g_autoptr(UMockdevIoctlData) p = umockdev_ioctl_data_resolve(arg, 0, sizeof(gpointer), &err);
                if (p)
                        umockdev_ioctl_data_set_ptr(p, 0, reaped->data);
                else
                        r = -EFAULT;
                urb_free(reaped);   /* set_ptr holds the data until it is flushed */
        }
        E.last_result = r;
        if (r < 0 && r != -EAGAIN)
                E.errors++;
        update_ready();
        g_mutex_unlock(&E.lock);
        if (request != USBDEVFS_REAPURBNDELAY || r != -EAGAIN)
                logv("ioctl 0x%lx on %s -> %ld\n", request, umockdev_ioctl_client_get_devnode(client), r);
        if (r < 0)
                umockdev_ioctl_client_complete(client, -1, (int) -r);
        else
                umockdev_ioctl_client_complete(client, r, 0);
        return TRUE;
}

/* Frames come due on the frame clock, not only when the host reaps. */
static gboolean tick_cb(gpointer user) {
        g_mutex_lock(&E.lock);
        if (E.attached) {
                gint64 now = g_get_monotonic_time();
                for (int s = 0; s < _RSD_D435_STREAM_MAX; s++)
                        service_stream((rsd_d435_stream) s, now);
        }
        update_ready();
        g_mutex_unlock(&E.lock);
        return G_SOURCE_CONTINUE;
}

/* ------------------------------------------------------------------ commands */

static char *command(const char *line) {
        g_auto(GStrv) w = g_strsplit_set(line, " \t\r\n", -1);
        int n = 0;
        char *v[8] = { 0 };
        for (int i = 0; w[i] && n < 8; i++)
                if (*w[i])
                        v[n++] = w[i];
        if (n == 0)
                return NULL;

        g_mutex_lock(&E.lock);
        char *reply = NULL;
        if (strcmp(v[0], "unplug") == 0) {
                if (!E.attached)
                        reply = g_strdup("error not attached");
                else {
                        unplug_locked();
                        reply = g_strdup("ok unplugged");
                }
        } else if (strcmp(v[0], "plug") == 0) {
                int r = plug_locked();
                reply = r < 0 ? g_strdup_printf("error plug: %s", g_strerror(-r))
                              : g_strdup_printf("ok plugged %s", E.devnode);
        } else if (strcmp(v[0], "fault") == 0 && n >= 3) {
                rsd_d435_fault f = rsd_d435_fault_from_string(v[1]);
                rsd_d435_stream s = n >= 4 ? rsd_d435_stream_from_string(v[3]) : RSD_D435_DEPTH;
                char *end, *end2 = (char *) "";
                unsigned long cnt = strtoul(v[2], &end, 10), after = 0;
                if (n >= 6 && strcmp(v[4], "after") == 0)
                        after = strtoul(v[5], &end2, 10);
                if (f < 0 || s < 0 || *end || *end2 || cnt == 0 || cnt > 1000000 || after > 1000000 ||
                    (n >= 5 && n != 6) || (n == 6 && strcmp(v[4], "after") != 0))
                        reply = g_strdup("error usage: fault err|noeof|fid|short|stall N [depth|ir|color [after K]]");
                else {
                        rsd_d435_model_fault_after(E.model, s, f, (unsigned) cnt, (unsigned) after);
                        reply = g_strdup_printf("ok fault %s %lu", v[1], cnt);
                }
        } else if (strcmp(v[0], "stats") == 0) {
                rsd_d435_stream s = n >= 2 ? rsd_d435_stream_from_string(v[1]) : RSD_D435_DEPTH;
                rsd_d435_stats st;
                if (s < 0 || rsd_d435_model_get_stats(E.model, s, &st) < 0)
                        reply = g_strdup("error usage: stats [depth|ir|color]");
                else
                        reply = g_strdup_printf("ok frames=%" G_GUINT64_FORMAT " payloads=%" G_GUINT64_FORMAT
                                                " err=%" G_GUINT64_FORMAT " noeof=%" G_GUINT64_FORMAT
                                                " fid=%" G_GUINT64_FORMAT " short=%" G_GUINT64_FORMAT
                                                " stall=%" G_GUINT64_FORMAT " stalled_urbs=%" G_GUINT64_FORMAT
                                                " clear_halts=%" G_GUINT64_FORMAT " committed=%d interval_us=%u",
                                                st.frames, st.payloads, st.faults[RSD_D435_FAULT_ERR],
                                                st.faults[RSD_D435_FAULT_NOEOF], st.faults[RSD_D435_FAULT_FID],
                                                st.faults[RSD_D435_FAULT_SHORT], st.faults[RSD_D435_FAULT_STALL],
                                                st.stalled_urbs, st.clear_halts, rsd_d435_model_committed(E.model, s),
                                                rsd_d435_model_frame_interval_us(E.model, s));
        } else if (strcmp(v[0], "state") == 0) {
                int queued = -1;
                if (E.fifo >= 0 && ioctl(E.fifo, FIONREAD, &queued) < 0)
                        queued = -1;
                reply = g_strdup_printf("ok attached=%d devnode=%s claimed=0x%x bound=0x%x submits=%" G_GUINT64_FORMAT
                                        " reaps=%" G_GUINT64_FORMAT " pending=%u,%u,%u done=%u ready=%d fifo_bytes=%d"
                                        " last_ioctl=0x%lx last_result=%ld errors=%" G_GUINT64_FORMAT
                                        " last_ioctl_ms_ago=%" G_GINT64_FORMAT,
                                        E.attached, E.devnode, E.claimed, E.bound, E.submits, E.reaps,
                                        E.pending[0].length, E.pending[1].length, E.pending[2].length,
                                        E.done.length, E.ready, queued, E.last_request, E.last_result, E.errors,
                                        E.last_ioctl ? (g_get_monotonic_time() - E.last_ioctl) / 1000 : -1);
        } else if (strcmp(v[0], "quit") == 0) {
                E.quitting = true;
                if (E.child > 0 && !E.child_exited)
                        kill(E.child, SIGTERM);
                reply = g_strdup("ok quitting");
        } else {
                reply = g_strdup_printf("error unknown command '%s'", v[0]);
        }
        g_mutex_unlock(&E.lock);
        return reply;
}

static gboolean stdin_cb(GIOChannel *ch, GIOCondition cond, gpointer user) {
        g_autofree char *line = NULL;
        gsize len;
        GIOStatus st = g_io_channel_read_line(ch, &line, &len, NULL, NULL);
        if (st == G_IO_STATUS_EOF || st == G_IO_STATUS_ERROR)
                return G_SOURCE_REMOVE;   /* EOF: keep serving until the child ends */
        if (!line)
                return G_SOURCE_CONTINUE;
        g_autofree char *reply = command(line);
        if (reply) {
                printf("usbemu: %s\n", reply);
                fflush(stdout);
        }
        return G_SOURCE_CONTINUE;
}

static gboolean control_cb(GSocketService *svc, GSocketConnection *conn, GObject *src, gpointer user) {
        /* Served synchronously on the main loop: commands are short. */
        GDataInputStream *in = g_data_input_stream_new(g_io_stream_get_input_stream(G_IO_STREAM(conn)));
        GOutputStream *out = g_io_stream_get_output_stream(G_IO_STREAM(conn));
        char *line;
        while ((line = g_data_input_stream_read_line(in, NULL, NULL, NULL))) {
                char *reply = command(line);
                g_free(line);
                if (!reply)
                        continue;
                char *msg = g_strdup_printf("usbemu: %s\n", reply);
                g_free(reply);
                gboolean ok = g_output_stream_write_all(out, msg, strlen(msg), NULL, NULL, NULL);
                g_free(msg);
                if (!ok)
                        break;
        }
        g_object_unref(in);
        return TRUE;
}

/* ------------------------------------------------------------------ main */

static void child_setup(gpointer user) {
        prctl(PR_SET_PDEATHSIG, SIGKILL);   /* the program dies with the harness */
}

static void child_exit_cb(GPid pid, gint status, gpointer user) {
        E.child_exited = true;
        E.child_status = status;
        g_spawn_close_pid(pid);
        g_main_loop_quit(E.loop);
}

static gboolean signal_cb(gpointer user) {
        if (E.child > 0 && !E.child_exited)
                kill(E.child, GPOINTER_TO_INT(user));
        return G_SOURCE_CONTINUE;
}

static char **child_environment(const char *root, const char *control) {
        char **env = g_get_environ();
        if (control)
                env = g_environ_setenv(env, "RSD_USBEMU_CONTROL", control, TRUE);
        const char *pre = g_environ_getenv(env, "LD_PRELOAD");
        g_autofree char *preload = pre && *pre ? g_strdup_printf("libumockdev-preload.so.0:%s", pre)
                                               : g_strdup("libumockdev-preload.so.0");
        env = g_environ_setenv(env, "UMOCKDEV_DIR", root, TRUE);
        env = g_environ_setenv(env, "LD_PRELOAD", preload, TRUE);
        /* An ASan-built program would refuse to start with the preload listed before the
         * ASan runtime. */
        const char *asan = g_environ_getenv(env, "ASAN_OPTIONS");
        g_autofree char *a = asan && *asan ? g_strdup_printf("%s:verify_asan_link_order=0", asan)
                                           : g_strdup("verify_asan_link_order=0");
        env = g_environ_setenv(env, "ASAN_OPTIONS", a, TRUE);
        return env;
}

static void usage(void) {
        fprintf(stderr, "usage: rsd-usbemu [--d415] [--usb2] [--uvc BCD] [--z16] [--uvcvideo] "
                        "[--payload-size N] [--unplugged] [--control PATH] [--verbose] -- PROGRAM [ARGS...]\n");
}

int main(int argc, char **argv) {
        const char *control = NULL;
        unsigned long payload_size = 0;
        bool unplugged = false;
        int i;
        g_autoptr(GError) err = NULL;

        for (i = 1; i < argc; i++) {
                const char *a = argv[i];
                if (strcmp(a, "--") == 0) {
                        i++;
                        break;
                } else if (strcmp(a, "--d415") == 0) {
                        E.opts.pid = RSD_D435_PID_D415;
                } else if (strcmp(a, "--usb2") == 0) {
                        E.opts.usb2 = true;
                } else if (strcmp(a, "--uvc") == 0 && i + 1 < argc) {
                        E.opts.bcd_uvc = (uint16_t) strtoul(argv[++i], NULL, 16);
                } else if (strcmp(a, "--z16") == 0) {
                        E.opts.mainline_z16_guid = true;
                } else if (strcmp(a, "--uvcvideo") == 0) {
                        E.uvcvideo = true;
                } else if (strcmp(a, "--unplugged") == 0) {
                        unplugged = true;
                } else if (strcmp(a, "--payload-size") == 0 && i + 1 < argc) {
                        payload_size = strtoul(argv[++i], NULL, 0);
                } else if (strcmp(a, "--control") == 0 && i + 1 < argc) {
                        control = argv[++i];
                } else if (strcmp(a, "--verbose") == 0) {
                        E.verbose = true;
                } else if (strcmp(a, "--help") == 0 || strcmp(a, "-h") == 0) {
                        usage();
                        return 0;
                } else {
                        usage();
                        return 2;
                }
        }
        if (i >= argc) {
                usage();
                return 2;
        }
        if (!E.opts.pid)
                E.opts.pid = RSD_D435_PID_D435;

        g_mutex_init(&E.lock);
        E.fifo = E.old_fifo = -1;
        E.old_generation = -1;
        for (int s = 0; s < _RSD_D435_STREAM_MAX; s++)
                g_queue_init(&E.pending[s]);
        g_queue_init(&E.idle);
        g_queue_init(&E.done);
        E.t0 = g_get_monotonic_time();
        if (rsd_d435_model_new(&E.opts, &E.model) < 0 ||
            rsd_d435_model_set_payload_size(E.model, (uint32_t) payload_size) < 0) {
                fprintf(stderr, "usbemu: bad model options\n");
                return 2;
        }
        E.loop = g_main_loop_new(NULL, FALSE);
        E.tb = umockdev_testbed_new();
        E.handler = umockdev_ioctl_base_new();
        g_signal_connect(E.handler, "handle-ioctl", G_CALLBACK(handle_ioctl_cb), NULL);
        g_signal_connect(E.handler, "client-connected", G_CALLBACK(client_connected_cb), NULL);
        g_mutex_lock(&E.lock);
        int r = unplugged ? 0 : plug_locked();
        g_mutex_unlock(&E.lock);
        if (r < 0)
                return 1;

        GSocketService *svc = NULL;
        if (control) {
                unlink(control);
                svc = g_socket_service_new();
                GSocketAddress *addr = g_unix_socket_address_new(control);
                if (!g_socket_listener_add_address(G_SOCKET_LISTENER(svc), addr, G_SOCKET_TYPE_STREAM,
                                                   G_SOCKET_PROTOCOL_DEFAULT, NULL, NULL, &err)) {
                        fprintf(stderr, "usbemu: cannot listen on %s: %s\n", control, err->message);
                        return 1;
                }
                g_object_unref(addr);
                g_signal_connect(svc, "incoming", G_CALLBACK(control_cb), NULL);
                g_socket_service_start(svc);
        }

        g_autofree char *root = umockdev_testbed_get_root_dir(E.tb);
        g_auto(GStrv) env = child_environment(root, control);
        if (!g_spawn_async(NULL, argv + i, env, G_SPAWN_DO_NOT_REAP_CHILD | G_SPAWN_SEARCH_PATH,
                           child_setup, NULL, &E.child, &err)) {
                fprintf(stderr, "usbemu: cannot run %s: %s\n", argv[i], err->message);
                return 127;
        }
        g_child_watch_add(E.child, child_exit_cb, NULL);
        g_timeout_add(1, tick_cb, NULL);
        g_unix_signal_add(SIGTERM, signal_cb, GINT_TO_POINTER(SIGTERM));
        g_unix_signal_add(SIGINT, signal_cb, GINT_TO_POINTER(SIGINT));

        GIOChannel *in = g_io_channel_unix_new(STDIN_FILENO);
        g_io_add_watch(in, G_IO_IN | G_IO_HUP | G_IO_ERR, stdin_cb, NULL);

        g_main_loop_run(E.loop);

        if (svc) {
                g_socket_service_stop(svc);
                g_object_unref(svc);
                unlink(control);
        }
        g_io_channel_unref(in);
        g_mutex_lock(&E.lock);
        kill_all(-ESHUTDOWN);
        urb *u;
        while ((u = g_queue_pop_head(&E.done)))
                urb_free(u);
        if (E.fifo >= 0)
                close(E.fifo);
        if (E.old_fifo >= 0)
                close(E.old_fifo);
        g_mutex_unlock(&E.lock);
        /* Dropping the testbed removes its temporary directory. */
        g_clear_object(&E.tb);
        g_clear_object(&E.handler);
        rsd_d435_model_free(E.model);
        g_main_loop_unref(E.loop);

        int st = E.child_status;
        if (WIFEXITED(st))
                return WEXITSTATUS(st);
        if (WIFSIGNALED(st))
                return 128 + WTERMSIG(st);
        return 1;
}
