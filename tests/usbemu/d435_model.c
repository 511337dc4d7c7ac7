/* The emulated D435/D415: descriptors, controls, HW monitor and payloads (d435_model.h). */
#include "d435_model.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

/* ------------------------------------------------------------------ byte helpers */

static void put16(uint8_t *p, uint16_t v) {
        p[0] = (uint8_t) v;
        p[1] = (uint8_t) (v >> 8);
}

static void put32(uint8_t *p, uint32_t v) {
        p[0] = (uint8_t) v;
        p[1] = (uint8_t) (v >> 8);
        p[2] = (uint8_t) (v >> 16);
        p[3] = (uint8_t) (v >> 24);
}

static void putf(uint8_t *p, float f) {
        uint32_t v;
        memcpy(&v, &f, sizeof(v));
        put32(p, v);
}

static uint16_t get16(const uint8_t *p) {
        return (uint16_t) (p[0] | p[1] << 8);
}

static uint32_t get32(const uint8_t *p) {
        return (uint32_t) p[0] | (uint32_t) p[1] << 8 | (uint32_t) p[2] << 16 | (uint32_t) p[3] << 24;
}

uint32_t rsd_d435_crc32(const uint8_t *p, size_t n) {
        uint32_t c = 0xFFFFFFFFu;
        for (size_t i = 0; i < n; i++) {
                c ^= p[i];
                for (int k = 0; k < 8; k++)
                        c = (c >> 1) ^ (0xEDB88320u & (0u - (c & 1u)));
        }
        return c ^ 0xFFFFFFFFu;
}

/* ------------------------------------------------------------------ identity and modes */

static uint16_t opt_pid(const rsd_d435_model_opts *o) {
        return o->pid ? o->pid : RSD_D435_PID_D435;
}

static bool is_d415(const rsd_d435_model_opts *o) {
        return opt_pid(o) == RSD_D435_PID_D415;
}

static uint16_t opt_uvc(const rsd_d435_model_opts *o) {
        return o->bcd_uvc ? o->bcd_uvc : 0x0150;
}

const char *rsd_d435_product(const rsd_d435_model_opts *o) {
        return is_d415(o) ? "Intel(R) RealSense(TM) Depth Camera 415" : "Intel(R) RealSense(TM) Depth Camera 435";
}

const char *rsd_d435_serial(const rsd_d435_model_opts *o) {
        return is_d415(o) ? "821312060044" : "838212073161";
}

int rsd_d435_probe_length(const rsd_d435_model_opts *o) {
        uint16_t v = opt_uvc(o);
        return v >= 0x0150 ? 48 : v >= 0x0110 ? 34 : 26;
}

float rsd_d435_baseline_mm(const rsd_d435_model_opts *o) {
        return is_d415(o) ? 54.93f : 50.17f;
}

/* A documented subset of realsense-usb.md §3 (848x100, 256x144 and the IR-only 1280x800
 * are left out); USB2 has the reduced table (no 848x480, 1280x720 at 6 fps only). */
static const rsd_d435_mode depth_usb3[] = {
        { 1280, 720, 3, { 30, 15, 6 }, 30 },
        { 848, 480, 5, { 90, 60, 30, 15, 6 }, 30 },
        { 640, 480, 5, { 90, 60, 30, 15, 6 }, 30 },
        { 640, 360, 5, { 90, 60, 30, 15, 6 }, 30 },
        { 480, 270, 5, { 90, 60, 30, 15, 6 }, 30 },
        { 424, 240, 5, { 90, 60, 30, 15, 6 }, 30 },
};
static const rsd_d435_mode depth_usb2[] = {
        { 1280, 720, 1, { 6 }, 6 },
        { 640, 480, 3, { 30, 15, 6 }, 15 },
        { 480, 270, 4, { 60, 30, 15, 6 }, 30 },
        { 424, 240, 3, { 30, 15, 6 }, 30 },
};
static const rsd_d435_mode color_usb3[] = {
        { 1920, 1080, 3, { 30, 15, 6 }, 30 },
        { 1280, 720, 3, { 30, 15, 6 }, 30 },
        { 960, 540, 4, { 60, 30, 15, 6 }, 30 },
        { 848, 480, 4, { 60, 30, 15, 6 }, 30 },
        { 640, 480, 4, { 60, 30, 15, 6 }, 30 },
        { 640, 360, 4, { 60, 30, 15, 6 }, 30 },
        { 424, 240, 4, { 60, 30, 15, 6 }, 30 },
        { 320, 240, 4, { 60, 30, 15, 6 }, 30 },
        { 320, 180, 4, { 60, 30, 15, 6 }, 30 },
};
static const rsd_d435_mode color_usb2[] = {
        { 1280, 720, 1, { 6 }, 6 },
        { 640, 480, 3, { 30, 15, 6 }, 15 },
        { 424, 240, 3, { 30, 15, 6 }, 30 },
};

#define N_ELEM(a) ((int) (sizeof(a) / sizeof((a)[0])))

static int find_mode(const rsd_d435_mode *t, int n, int w, int h) {
        for (int i = 0; i < n; i++)
                if (t[i].width == w && t[i].height == h)
                        return i;
        return 0;
}

int rsd_d435_modes(const rsd_d435_model_opts *o, rsd_d435_stream s, const rsd_d435_mode **ret,
                   int *ret_default) {
        const rsd_d435_mode *t;
        int n, def;

        switch (s) {
        case RSD_D435_DEPTH:
        case RSD_D435_IR:
                t = o->usb2 ? depth_usb2 : depth_usb3;
                n = o->usb2 ? N_ELEM(depth_usb2) : N_ELEM(depth_usb3);
                if (o->usb2)
                        def = find_mode(t, n, 640, 480);
                else
                        def = is_d415(o) ? find_mode(t, n, 1280, 720) : find_mode(t, n, 848, 480);
                break;
        case RSD_D435_COLOR:
                t = o->usb2 ? color_usb2 : color_usb3;
                n = o->usb2 ? N_ELEM(color_usb2) : N_ELEM(color_usb3);
                def = (!o->usb2 && is_d415(o)) ? find_mode(t, n, 1280, 720) : find_mode(t, n, 640, 480);
                break;
        default:
                return -EINVAL;
        }
        *ret = t;
        if (ret_default)
                *ret_default = def;
        return n;
}

/* Calibration resolutions of table 25's rect_params, in order (0x0 = unused slot). */
static const uint16_t rect_res[16][2] = {
        { 1920, 1080 }, { 1280, 720 }, { 640, 480 }, { 848, 480 }, { 640, 360 }, { 424, 240 },
        { 320, 240 }, { 480, 270 }, { 1280, 800 }, { 960, 540 }, { 0, 0 }, { 0, 0 },
        { 640, 400 }, { 576, 576 }, { 720, 720 }, { 1152, 1152 },
};

static void model_intrinsics(const rsd_d435_model_opts *o, int w, int h, float r[4]) {
        /* Unit-like values: 16:9 modes scale with width, the others (4:3, 16:10, square)
         * with height, as a real D435's table does (848x480 fx 421.6, 640x480 fx 383.7). */
        double kw = is_d415(o) ? 0.7366 : 0.4972;
        double kh = is_d415(o) ? 1.1886 : 0.7993;
        bool wide = abs(w * 9 - h * 16) * 50 <= h * 16;   /* 848x480 and 424x240 count */
        double f = wide ? kw * w : kh * h;
        r[0] = (float) f;
        r[1] = (float) (f * 1.0007);
        r[2] = (float) ((w - 1) / 2.0 + 0.0031 * w);
        r[3] = (float) ((h - 1) / 2.0 - 0.0024 * h);
}

int rsd_d435_intrinsics(const rsd_d435_model_opts *o, int w, int h, float ret[4]) {
        for (int i = 0; i < 16; i++)
                if (rect_res[i][0] == w && rect_res[i][1] == h) {
                        model_intrinsics(o, w, h, ret);
                        return 0;
                }
        return -EINVAL;
}

/* ------------------------------------------------------------------ descriptors */

/* Descriptor writer: a fixed scratch buffer large enough for any config set this model
 * builds (about 2 KB); callers get -ENOBUFS when theirs is smaller. */
typedef struct wbuf {
        uint8_t b[8192];
        size_t n;
} wbuf;

static uint8_t *wb_take(wbuf *w, size_t n) {
        uint8_t *p = w->b + w->n;
        memset(p, 0, n);
        w->n += n;
        return p;
}

static void guid_fourcc(uint8_t g[16], const char fourcc[4]) {
        static const uint8_t tail[12] = { 0x00, 0x00, 0x10, 0x00, 0x80, 0x00, 0x00, 0xAA, 0x00, 0x38, 0x9B, 0x71 };
        memcpy(g, fourcc, 4);
        memcpy(g + 4, tail, 12);
}

/* {C9606CCB-594C-4D25-AF47-CCC496435995}, first three fields little-endian as on the wire. */
static const uint8_t depth_xu_guid[16] = {
        0xCB, 0x6C, 0x60, 0xC9, 0x4C, 0x59, 0x25, 0x4D, 0xAF, 0x47, 0xCC, 0xC4, 0x96, 0x43, 0x59, 0x95,
};

static void wb_iad(wbuf *w, uint8_t first, uint8_t count) {
        uint8_t *p = wb_take(w, 8);
        p[0] = 8, p[1] = 0x0B, p[2] = first, p[3] = count;
        p[4] = 0x0E, p[5] = 0x03, p[6] = 0x00, p[7] = 0;   /* CC_VIDEO, SC_VIDEO_INTERFACE_COLLECTION */
}

static void wb_interface(wbuf *w, uint8_t num, uint8_t n_ep, uint8_t subclass) {
        uint8_t *p = wb_take(w, 9);
        p[0] = 9, p[1] = 0x04, p[2] = num, p[3] = 0, p[4] = n_ep;
        p[5] = 0x0E, p[6] = subclass, p[7] = 0x00, p[8] = 0;
}

static void wb_bulk_ep(wbuf *w, const rsd_d435_model_opts *o, uint8_t addr) {
        uint8_t *p = wb_take(w, 7);
        p[0] = 7, p[1] = 0x05, p[2] = addr, p[3] = 0x02;
        put16(p + 4, o->usb2 ? 512 : 1024);
        p[6] = 0;
        if (!o->usb2) {
                p = wb_take(w, 6);
                p[0] = 6, p[1] = 0x30, p[2] = 15, p[3] = 0;   /* SS companion: bMaxBurst 15 */
        }
}

static void wb_vc_header(wbuf *w, const rsd_d435_model_opts *o, const uint8_t *ifs, int n_if,
                         size_t *ret_pos) {
        uint8_t *p = wb_take(w, 12 + n_if);
        p[0] = (uint8_t) (12 + n_if), p[1] = 0x24, p[2] = 0x01;
        put16(p + 3, opt_uvc(o));
        /* wTotalLength patched by the caller */
        put32(p + 7, 1000000);   /* dwClockFrequency: PTS/SCR count µs */
        p[11] = (uint8_t) n_if;
        memcpy(p + 12, ifs, n_if);
        *ret_pos = (size_t) (p - w->b);
}

static void wb_camera_terminal(wbuf *w, uint8_t id) {
        uint8_t *p = wb_take(w, 18);
        p[0] = 18, p[1] = 0x24, p[2] = 0x02, p[3] = id;
        put16(p + 4, 0x0201);   /* ITT_CAMERA */
        p[14] = 3;              /* bControlSize; bmControls all 0 */
}

static void wb_processing_unit(wbuf *w, uint8_t id, uint8_t src) {
        uint8_t *p = wb_take(w, 13);
        p[0] = 13, p[1] = 0x24, p[2] = 0x05, p[3] = id, p[4] = src;
        p[7] = 3;               /* bControlSize */
        p[9] = 0x02;            /* bmControls D9: gain */
}

static void wb_depth_xu(wbuf *w, uint8_t id, uint8_t src) {
        uint8_t *p = wb_take(w, 24 + 1 + 3);
        p[0] = 28, p[1] = 0x24, p[2] = 0x06, p[3] = id;
        memcpy(p + 4, depth_xu_guid, 16);
        p[20] = 4;              /* bNumControls */
        p[21] = 1, p[22] = src; /* bNrInPins, baSourceID */
        p[23] = 3;              /* bControlSize */
        p[24] = 0x0F;           /* selectors 1..4 */
}

static void wb_output_terminal(wbuf *w, uint8_t id, uint8_t src) {
        uint8_t *p = wb_take(w, 9);
        p[0] = 9, p[1] = 0x24, p[2] = 0x03, p[3] = id;
        put16(p + 4, 0x0101);   /* TT_STREAMING */
        p[7] = src;
}

static uint32_t fps_interval(int fps) {
        return (uint32_t) (10000000 / fps);
}

/* One VS interface: interface, input header, a single format with its frames, the bulk
 * endpoint. bpp is bits per pixel; frame_based picks 0x10/0x11 over 0x04/0x05. */
static void wb_vs(wbuf *w, const rsd_d435_model_opts *o, uint8_t ifnum, uint8_t ep, uint8_t link,
                  rsd_d435_stream s, const char fourcc[4], uint8_t bpp, bool frame_based) {
        const rsd_d435_mode *t;
        int def;
        int n = rsd_d435_modes(o, s, &t, &def);

        wb_interface(w, ifnum, 1, 0x02);
        size_t hdr = w->n;
        uint8_t *p = wb_take(w, 14);
        p[0] = 14, p[1] = 0x24, p[2] = 0x01, p[3] = 1;   /* VS_INPUT_HEADER, one format */
        p[6] = ep, p[7] = 0, p[8] = link;
        p[12] = 1;              /* bControlSize; bmaControls[0] = 0 */

        p = wb_take(w, frame_based ? 28 : 27);
        p[0] = frame_based ? 28 : 27, p[1] = 0x24, p[2] = frame_based ? 0x10 : 0x04;
        p[3] = 1, p[4] = (uint8_t) n;
        guid_fourcc(p + 5, fourcc);
        p[21] = bpp, p[22] = (uint8_t) (def + 1);
        /* aspect, interlace, copy protect (and bVariableSize) 0 */

        for (int i = 0; i < n; i++) {
                const rsd_d435_mode *m = &t[i];
                uint32_t frame = (uint32_t) m->width * m->height * bpp / 8;
                int len = 26 + 4 * m->n_fps;
                p = wb_take(w, len);
                p[0] = (uint8_t) len, p[1] = 0x24, p[2] = frame_based ? 0x11 : 0x05;
                p[3] = (uint8_t) (i + 1), p[4] = 0;
                put16(p + 5, m->width);
                put16(p + 7, m->height);
                put32(p + 9, frame * 8 * m->fps[m->n_fps - 1]);
                put32(p + 13, frame * 8 * m->fps[0]);
                uint8_t *q;
                if (frame_based) {
                        put32(p + 17, fps_interval(m->default_fps));
                        p[21] = m->n_fps;
                        put32(p + 22, (uint32_t) m->width * bpp / 8);   /* dwBytesPerLine */
                        q = p + 26;
                } else {
                        put32(p + 17, frame);   /* dwMaxVideoFrameBufferSize */
                        put32(p + 21, fps_interval(m->default_fps));
                        p[25] = m->n_fps;
                        q = p + 26;
                }
                for (int k = 0; k < m->n_fps; k++)
                        put32(q + 4 * k, fps_interval(m->fps[k]));
        }
        if (!frame_based) {
                p = wb_take(w, 6);   /* VS_COLORFORMAT: BT.709 primaries/transfer, SMPTE 170M matrix */
                p[0] = 6, p[1] = 0x24, p[2] = 0x0D, p[3] = 1, p[4] = 1, p[5] = 4;
        }
        put16(w->b + hdr + 4, (uint16_t) (w->n - hdr));
        wb_bulk_ep(w, o, ep);
}

static int wb_out(const wbuf *w, uint8_t *out, size_t cap) {
        if (cap < w->n)
                return -ENOBUFS;
        memcpy(out, w->b, w->n);
        return (int) w->n;
}

int rsd_d435_device_descriptor(const rsd_d435_model_opts *o, uint8_t *out, size_t cap) {
        uint8_t d[18] = { 18, 0x01 };
        put16(d + 2, o->usb2 ? 0x0210 : 0x0320);
        d[4] = 0xEF, d[5] = 0x02, d[6] = 0x01;
        d[7] = o->usb2 ? 64 : 9;   /* bMaxPacketSize0: 2^9 = 512 on SuperSpeed */
        put16(d + 8, RSD_D435_VID);
        put16(d + 10, opt_pid(o));
        put16(d + 12, RSD_D435_BCD_DEVICE);
        d[14] = 1, d[15] = 2, d[16] = 3, d[17] = 1;
        if (cap < sizeof(d))
                return -ENOBUFS;
        memcpy(out, d, sizeof(d));
        return (int) sizeof(d);
}

int rsd_d435_config_descriptor(const rsd_d435_model_opts *o, uint8_t *out, size_t cap) {
        wbuf *w = malloc(sizeof(*w));
        size_t vc;
        uint8_t *p;
        int r;

        if (!w)
                return -ENOMEM;
        w->n = 0;
        p = wb_take(w, 9);
        p[0] = 9, p[1] = 0x02, p[4] = RSD_D435_N_INTERFACES, p[5] = 1, p[6] = 0;
        p[7] = 0x80;                      /* bus powered */
        p[8] = o->usb2 ? 250 : 88;        /* 500 mA in 2 mA units; 704 mA in 8 mA units */

        /* IAD 1: depth and IR */
        wb_iad(w, 0, 3);
        wb_interface(w, RSD_D435_IF_DEPTH_VC, 1, 0x01);
        wb_vc_header(w, o, (const uint8_t[]) { 1, 2 }, 2, &vc);
        wb_camera_terminal(w, 1);
        wb_processing_unit(w, RSD_D435_UNIT_PU, 1);
        wb_depth_xu(w, RSD_D435_UNIT_DEPTH_XU, RSD_D435_UNIT_PU);
        wb_output_terminal(w, 4, RSD_D435_UNIT_DEPTH_XU);
        wb_output_terminal(w, 5, RSD_D435_UNIT_DEPTH_XU);
        put16(w->b + vc + 5, (uint16_t) (w->n - vc));
        p = wb_take(w, 7);                /* VC status: interrupt IN, 64 bytes */
        p[0] = 7, p[1] = 0x05, p[2] = RSD_D435_EP_STATUS, p[3] = 0x03;
        put16(p + 4, 64);
        p[6] = o->usb2 ? 8 : 4;
        if (!o->usb2) {
                p = wb_take(w, 6);
                p[0] = 6, p[1] = 0x30;
                put16(p + 4, 64);
        }
        p = wb_take(w, 5);                /* CS_ENDPOINT EP_INTERRUPT */
        p[0] = 5, p[1] = 0x25, p[2] = 0x03;
        put16(p + 3, 64);
        wb_vs(w, o, RSD_D435_IF_DEPTH_VS, RSD_D435_EP_DEPTH, 4, RSD_D435_DEPTH,
              o->mainline_z16_guid ? "Z16 " : "P\0\0\0", 16, true);
        wb_vs(w, o, RSD_D435_IF_IR_VS, RSD_D435_EP_IR, 5, RSD_D435_IR, "2\0\0\0", 8, true);

        /* IAD 2: RGB */
        wb_iad(w, RSD_D435_IF_COLOR_VC, 2);
        wb_interface(w, RSD_D435_IF_COLOR_VC, 0, 0x01);
        wb_vc_header(w, o, (const uint8_t[]) { RSD_D435_IF_COLOR_VS }, 1, &vc);
        wb_camera_terminal(w, 1);
        wb_processing_unit(w, RSD_D435_UNIT_PU, 1);
        wb_output_terminal(w, 3, RSD_D435_UNIT_PU);
        put16(w->b + vc + 5, (uint16_t) (w->n - vc));
        wb_vs(w, o, RSD_D435_IF_COLOR_VS, RSD_D435_EP_COLOR, 3, RSD_D435_COLOR, "YUY2", 16, false);

        put16(w->b + 2, (uint16_t) w->n);
        r = wb_out(w, out, cap);
        free(w);
        return r;
}

int rsd_d435_string_descriptor(const rsd_d435_model_opts *o, uint8_t index, uint8_t *out, size_t cap) {
        const char *s;
        size_t n;

        if (index == 0) {
                if (cap < 4)
                        return -ENOBUFS;
                out[0] = 4, out[1] = 0x03;
                put16(out + 2, 0x0409);
                return 4;
        }
        switch (index) {
        case 1: s = "Intel(R) RealSense(TM)"; break;
        case 2: s = rsd_d435_product(o); break;
        case 3: s = rsd_d435_serial(o); break;
        default: return -ENOENT;
        }
        n = strlen(s);
        if (cap < 2 + 2 * n)
                return -ENOBUFS;
        out[0] = (uint8_t) (2 + 2 * n), out[1] = 0x03;
        for (size_t i = 0; i < n; i++)
                put16(out + 2 + 2 * i, (uint8_t) s[i]);
        return (int) (2 + 2 * n);
}

/* ------------------------------------------------------------------ the live model */

enum {
        MD_TIMING_SIZE = 40,       /* md_capture_timing, header included */
        MD_DEPTH_CTRL_SIZE = 60,   /* md_depth_control, header included */
        HDR_BASE = 12,
        /* UVC request codes */
        SET_CUR = 0x01, GET_CUR = 0x81, GET_MIN = 0x82, GET_MAX = 0x83, GET_RES = 0x84,
        GET_LEN = 0x85, GET_INFO = 0x86, GET_DEF = 0x87,
        /* VC_REQUEST_ERROR_CODE_CONTROL codes */
        ERR_NONE = 0x00, ERR_OUT_OF_RANGE = 0x04, ERR_INVALID_UNIT = 0x05,
        ERR_INVALID_CONTROL = 0x06, ERR_INVALID_REQUEST = 0x07,
};

typedef struct probe {
        uint16_t hint;
        uint8_t format, frame;
        uint32_t interval;
} probe;

typedef struct stream_state {
        probe probe, commit;
        bool committed;
        uint8_t stream_error;
        unsigned pending[_RSD_D435_FAULT_MAX];
        unsigned delay;       /* frames to send before pending faults start */
        bool halted;
        bool fid;
        bool keep_fid;        /* a NOEOF frame: the next frame does not toggle FID */
        /* the frame being sent, payload by payload */
        bool in_frame;
        size_t f_off, f_end;  /* bytes sent; where the frame's data ends (short: half) */
        size_t f_toggle;      /* FID fault: the FID toggles at this offset (0: none) */
        size_t f_err;         /* ERR fault: the payload holding this offset has ERR (SIZE_MAX: none) */
        bool f_noeof;
        uint32_t counter;     /* metadata frame_counter of the frame being sent */
        uint64_t frame_pts;
        /* the payload being read out in transfer-sized chunks */
        uint8_t *pay;
        size_t pay_cap, pay_len, pay_off;
        uint8_t *frame;
        size_t frame_cap;
        rsd_d435_stats stats;
} stream_state;

struct rsd_d435_model {
        rsd_d435_model_opts o;
        uint32_t payload_size;   /* dwMaxPayloadTransferSize; 0: one payload per frame */
        uint8_t emitter;
        uint32_t exposure;
        uint16_t laser;
        uint16_t gain[2];     /* depth PU, colour PU */
        uint8_t request_error[2];
        uint8_t hwm_reply[RSD_D435_HWMON_SIZE];
        bool reset_requested;
        stream_state st[_RSD_D435_STREAM_MAX];
};

static const struct ctl_range {
        uint32_t min, max, res, def;
        uint16_t len;
} r_emitter = { 0, 2, 1, 1, 1 }, r_exposure = { 1, 200000, 1, 8500, 4 },
  r_laser = { 0, 360, 30, 150, 2 }, r_gain_depth = { 16, 248, 1, 16, 2 },
  r_gain_color = { 0, 128, 1, 64, 2 };

static void model_power_on(rsd_d435_model *m) {
        m->emitter = (uint8_t) r_emitter.def;
        m->exposure = r_exposure.def;
        m->laser = (uint16_t) r_laser.def;
        m->gain[0] = (uint16_t) r_gain_depth.def;
        m->gain[1] = (uint16_t) r_gain_color.def;
        m->request_error[0] = m->request_error[1] = ERR_NONE;
        memset(m->hwm_reply, 0, sizeof(m->hwm_reply));
        m->reset_requested = false;
        for (int s = 0; s < _RSD_D435_STREAM_MAX; s++) {
                stream_state *st = &m->st[s];
                memset(&st->probe, 0, sizeof(st->probe));
                memset(&st->commit, 0, sizeof(st->commit));
                memset(st->pending, 0, sizeof(st->pending));
                st->delay = 0;
                st->committed = st->halted = st->fid = st->keep_fid = st->in_frame = false;
                st->stream_error = 0;
                st->counter = 0;
                st->pay_len = st->pay_off = 0;
        }
}

int rsd_d435_model_new(const rsd_d435_model_opts *o, rsd_d435_model **ret) {
        rsd_d435_model *m = calloc(1, sizeof(*m));
        if (!m)
                return -ENOMEM;
        m->o = *o;
        m->o.pid = opt_pid(o);
        m->o.bcd_uvc = opt_uvc(o);
        if (m->o.pid != RSD_D435_PID_D435 && m->o.pid != RSD_D435_PID_D415) {
                free(m);
                return -EINVAL;
        }
        model_power_on(m);
        *ret = m;
        return 0;
}

void rsd_d435_model_free(rsd_d435_model *m) {
        if (!m)
                return;
        for (int s = 0; s < _RSD_D435_STREAM_MAX; s++) {
                free(m->st[s].pay);
                free(m->st[s].frame);
        }
        free(m);
}

void rsd_d435_model_reset(rsd_d435_model *m) {
        model_power_on(m);
}

const rsd_d435_model_opts *rsd_d435_model_get_opts(const rsd_d435_model *m) {
        return &m->o;
}

static int stream_of_interface(int ifnum) {
        switch (ifnum) {
        case RSD_D435_IF_DEPTH_VS: return RSD_D435_DEPTH;
        case RSD_D435_IF_IR_VS: return RSD_D435_IR;
        case RSD_D435_IF_COLOR_VS: return RSD_D435_COLOR;
        default: return -EINVAL;
        }
}

int rsd_d435_endpoint_stream(uint8_t ep) {
        switch (ep) {
        case RSD_D435_EP_DEPTH: return RSD_D435_DEPTH;
        case RSD_D435_EP_IR: return RSD_D435_IR;
        case RSD_D435_EP_COLOR: return RSD_D435_COLOR;
        default: return -EINVAL;
        }
}

static int bytes_per_pixel(rsd_d435_stream s) {
        return s == RSD_D435_IR ? 1 : 2;
}

static size_t header_len(rsd_d435_stream s) {
        return HDR_BASE + MD_TIMING_SIZE + (s == RSD_D435_COLOR ? 0 : MD_DEPTH_CTRL_SIZE);
}

static const rsd_d435_mode *probe_mode(const rsd_d435_model *m, rsd_d435_stream s, const probe *p) {
        const rsd_d435_mode *t;
        int n = rsd_d435_modes(&m->o, s, &t, NULL);
        if (p->format != 1 || p->frame < 1 || p->frame > n)
                return NULL;
        return &t[p->frame - 1];
}

static uint32_t frame_size(rsd_d435_stream s, const rsd_d435_mode *md) {
        return (uint32_t) md->width * md->height * (uint32_t) bytes_per_pixel(s);
}

/* The nearest declared rate to the requested interval (0: the frame's default). */
static uint32_t negotiate_interval(const rsd_d435_mode *md, uint32_t want) {
        uint32_t best = fps_interval(md->default_fps);
        if (want == 0)
                return best;
        uint32_t bestd = UINT32_MAX;
        for (int k = 0; k < md->n_fps; k++) {
                uint32_t iv = fps_interval(md->fps[k]);
                uint32_t d = iv > want ? iv - want : want - iv;
                if (d < bestd)
                        bestd = d, best = iv;
        }
        return best;
}

/* dwMaxPayloadTransferSize: the whole frame and its header, or the configured split. */
static uint32_t payload_limit(const rsd_d435_model *m, rsd_d435_stream s, const rsd_d435_mode *md) {
        uint32_t whole = frame_size(s, md) + (uint32_t) header_len(s);
        if (m->payload_size && m->payload_size < whole)
                return m->payload_size;
        return whole;
}

static void encode_probe(const rsd_d435_model *m, rsd_d435_stream s, const probe *p, uint8_t *out,
                         int len) {
        uint8_t b[48] = { 0 };
        const rsd_d435_mode *md = probe_mode(m, s, p);
        put16(b + 0, p->hint);
        b[2] = p->format, b[3] = p->frame;
        put32(b + 4, p->interval);
        if (md) {
                uint32_t fs = frame_size(s, md);
                put32(b + 18, fs);
                put32(b + 22, payload_limit(m, s, md));
        }
        put32(b + 26, 1000000);   /* dwClockFrequency */
        b[30] = 0x03;             /* bmFramingInfo: FID and EOF */
        memcpy(out, b, (size_t) len);
}

static probe default_probe(const rsd_d435_model *m, rsd_d435_stream s, int which) {
        const rsd_d435_mode *t;
        int def;
        rsd_d435_modes(&m->o, s, &t, &def);
        probe p = { .format = 1, .frame = (uint8_t) (def + 1) };
        const rsd_d435_mode *md = &t[def];
        if (which == GET_MIN)
                p.interval = fps_interval(md->fps[0]);
        else if (which == GET_MAX)
                p.interval = fps_interval(md->fps[md->n_fps - 1]);
        else
                p.interval = fps_interval(md->default_fps);
        return p;
}

static void *stream_buf(uint8_t **buf, size_t *cap, size_t need) {
        if (*cap < need) {
                uint8_t *n = realloc(*buf, need);
                if (!n)
                        return NULL;
                *buf = n;
                *cap = need;
        }
        return *buf;
}

/* GET_LEN (the control's length) and GET_INFO (GET and SET supported); 0 when buf is too short. */
static int len_info_answer(uint8_t req, uint16_t ctl_len, uint8_t *data, uint16_t len) {
        if (req == GET_LEN && len >= 2) {
                put16(data, ctl_len);
                return 2;
        }
        if (req == GET_INFO && len >= 1) {
                data[0] = 0x03;
                return 1;
        }
        return 0;
}

static int vs_request(rsd_d435_model *m, rsd_d435_stream s, uint8_t req, uint8_t sel,
                      uint8_t *data, uint16_t len, uint8_t *err) {
        stream_state *st = &m->st[s];
        int plen = rsd_d435_probe_length(&m->o), n;

        if (sel == 0x01 || sel == 0x02) {   /* VS_PROBE_CONTROL, VS_COMMIT_CONTROL */
                probe *target = sel == 0x01 ? &st->probe : &st->commit;
                switch (req) {
                case SET_CUR: {
                        if (len != plen) {
                                *err = ERR_INVALID_REQUEST;
                                return -EPIPE;
                        }
                        probe p = { .hint = get16(data), .format = data[2], .frame = data[3],
                                    .interval = get32(data + 4) };
                        const rsd_d435_mode *md = probe_mode(m, s, &p);
                        if (!md) {
                                *err = ERR_OUT_OF_RANGE;
                                return -EPIPE;
                        }
                        p.interval = negotiate_interval(md, p.interval);
                        *target = p;
                        if (sel == 0x02) {
                                size_t need = header_len(s) + frame_size(s, md);
                                if (!stream_buf(&st->pay, &st->pay_cap, need) ||
                                    !stream_buf(&st->frame, &st->frame_cap, frame_size(s, md)))
                                        return -ENOMEM;
                                st->committed = true;
                                st->pay_len = st->pay_off = 0;
                                st->in_frame = false;
                        }
                        return len;
                }
                case GET_CUR:
                case GET_MIN:
                case GET_MAX:
                case GET_DEF: {
                        uint8_t b[48];
                        probe p = req == GET_CUR ? *target : default_probe(m, s, req);
                        if (req == GET_CUR && p.format == 0)
                                p = default_probe(m, s, GET_DEF);
                        encode_probe(m, s, &p, b, plen);
                        n = len < plen ? len : plen;
                        memcpy(data, b, (size_t) n);
                        return n;
                }
                case GET_LEN:
                case GET_INFO:
                        if ((n = len_info_answer(req, (uint16_t) plen, data, len)) > 0)
                                return n;
                        break;
                default:
                        break;
                }
                *err = ERR_INVALID_REQUEST;
                return -EPIPE;
        }
        if (sel == 0x06 && req == GET_CUR && len >= 1) {   /* VS_STREAM_ERROR_CODE_CONTROL */
                data[0] = st->stream_error;
                st->stream_error = 0;
                return 1;
        }
        *err = ERR_INVALID_CONTROL;
        return -EPIPE;
}

/* A GET/SET of a scalar control with a range. */
static int scalar_request(uint8_t req, const struct ctl_range *r, uint32_t *cur, uint8_t *data,
                          uint16_t len, uint8_t *err) {
        uint32_t v;
        int n;
        switch (req) {
        case SET_CUR:
                if (len != r->len) {
                        *err = ERR_INVALID_REQUEST;
                        return -EPIPE;
                }
                v = r->len == 1 ? data[0] : r->len == 2 ? get16(data) : get32(data);
                if (v < r->min || v > r->max) {
                        *err = ERR_OUT_OF_RANGE;
                        return -EPIPE;
                }
                *cur = v;
                return len;
        case GET_CUR: v = *cur; break;
        case GET_MIN: v = r->min; break;
        case GET_MAX: v = r->max; break;
        case GET_RES: v = r->res; break;
        case GET_DEF: v = r->def; break;
        case GET_LEN:
        case GET_INFO:
                if ((n = len_info_answer(req, r->len, data, len)) > 0)
                        return n;
                goto bad;
        default:
                goto bad;
        }
        if (len < r->len)
                goto bad;
        if (r->len == 1)
                data[0] = (uint8_t) v;
        else if (r->len == 2)
                put16(data, (uint16_t) v);
        else
                put32(data, v);
        return r->len;
bad:
        *err = ERR_INVALID_REQUEST;
        return -EPIPE;
}

/* ------------------------------------------------------------------ HW monitor */

static void build_depth_table(const rsd_d435_model_opts *o, uint8_t t[RSD_D435_CALIB_DEPTH_SIZE]) {
        memset(t, 0, RSD_D435_CALIB_DEPTH_SIZE);
        t[0] = 0x02, t[1] = 0x03;   /* version 2.3, big-endian */
        put16(t + 2, RSD_D435_CALIB_DEPTH);
        put32(t + 4, RSD_D435_CALIB_DEPTH_SIZE - 16);
        /* normalized left/right intrinsics (fx/w, fy/h, ppx/w, ppy/h, then distortion 0)
         * from the 1280x720 entry; world->left and world->right rotations near identity */
        float k[4];
        model_intrinsics(o, 1280, 720, k);
        for (int side = 0; side < 2; side++) {
                uint8_t *p = t + 16 + 36 * side;
                putf(p + 0, k[0] / 1280.0f);
                putf(p + 4, k[1] / 720.0f);
                putf(p + 8, k[2] / 1280.0f + 0.001f * (float) side);
                putf(p + 12, k[3] / 720.0f);
        }
        for (int r = 0; r < 2; r++) {
                uint8_t *p = t + 88 + 36 * r;
                putf(p + 0, 1.0f), putf(p + 16, 1.0f), putf(p + 32, 1.0f);
                putf(p + 4, r ? -0.0021f : 0.0012f);
                putf(p + 12, r ? 0.0021f : -0.0012f);
        }
        putf(t + 160, rsd_d435_baseline_mm(o));
        put32(t + 164, 0);   /* brown_model */
        for (int i = 0; i < 16; i++) {
                if (!rect_res[i][0])
                        continue;
                float r[4];
                model_intrinsics(o, rect_res[i][0], rect_res[i][1], r);
                for (int c = 0; c < 4; c++)
                        putf(t + 256 + 16 * i + 4 * c, r[c]);
        }
        put32(t + 12, rsd_d435_crc32(t + 16, RSD_D435_CALIB_DEPTH_SIZE - 16));
}

static int build_rgb_table(uint8_t *t, size_t n) {
        memset(t, 0, n);
        t[0] = 0x01, t[1] = 0x02;
        put16(t + 2, RSD_D435_CALIB_RGB);
        put32(t + 4, (uint32_t) n - 16);
        /* K normalized: fx = K00*w/2, fy = K11*h/2, ppx = (1+K20)*w/2, ppy = (1+K21)*h/2 */
        putf(t + 16, 1.0662f), putf(t + 32, 1.8955f), putf(t + 40, 0.0052f), putf(t + 44, -0.0031f);
        putf(t + 48, 1.0f);
        /* 5 distortion coefficients at 52 (0); rotation at 72; translation (mm) at 108 */
        putf(t + 72, 1.0f), putf(t + 88, 1.0f), putf(t + 104, 1.0f);
        putf(t + 108, -14.71f), putf(t + 112, 0.05f), putf(t + 116, 0.31f);
        put32(t + 12, rsd_d435_crc32(t + 16, n - 16));
        return (int) n;
}

static void hwm_reply(rsd_d435_model *m, uint32_t op, const uint8_t *data, uint32_t n) {
        memset(m->hwm_reply, 0, sizeof(m->hwm_reply));
        put32(m->hwm_reply, op);
        if (n > RSD_D435_HWMON_SIZE - 8)
                n = RSD_D435_HWMON_SIZE - 8;
        if (n)
                memcpy(m->hwm_reply + 4, data, n);
        put32(m->hwm_reply + 1020, n);
}

static void hwm_command(rsd_d435_model *m, const uint8_t *cmd) {
        uint8_t d[RSD_D435_CALIB_DEPTH_SIZE];
        uint32_t op = get32(cmd + 4), p1 = get32(cmd + 8), p2 = get32(cmd + 12);
        const uint32_t wrong = (uint32_t) RSD_D435_HWMON_WRONG_COMMAND;

        if (get16(cmd + 2) != RSD_D435_HWMON_MAGIC || get16(cmd) < 20 || get16(cmd) > RSD_D435_HWMON_SIZE - 4) {
                hwm_reply(m, wrong, NULL, 0);
                return;
        }
        memset(d, 0, sizeof(d));
        switch (op) {
        case RSD_D435_OP_GVD: {
                const char *ser = rsd_d435_serial(&m->o);
                d[12] = 100, d[13] = 7, d[14] = 12, d[15] = 5;   /* 5.12.7.100, librealsense order */
                d[25] = 1;                                     /* locked */
                for (int i = 0; i < 6; i++) {
                        d[48 + i] = (uint8_t) ((ser[2 * i] - '0') << 4 | (ser[2 * i + 1] - '0'));
                        d[64 + i] = (uint8_t) (0x30 + i);      /* ASIC serial */
                }
                d[170] = 1;                                    /* active projector */
                d[174] = 1;                                    /* RGB sensor */
                hwm_reply(m, op, d, 256);
                return;
        }
        case RSD_D435_OP_GETINTCAL:
                if (p1 == RSD_D435_CALIB_DEPTH) {
                        build_depth_table(&m->o, d);
                        hwm_reply(m, op, d, RSD_D435_CALIB_DEPTH_SIZE);
                } else if (p1 == RSD_D435_CALIB_RGB) {
                        hwm_reply(m, op, d, (uint32_t) build_rgb_table(d, 256));
                } else {
                        hwm_reply(m, wrong, NULL, 0);
                }
                return;
        case RSD_D435_OP_GTEMP:
                put32(d, 38);
                hwm_reply(m, op, d, 4);
                return;
        case RSD_D435_OP_UAMG:
                hwm_reply(m, op, d, 4);   /* advanced mode off */
                return;
        case RSD_D435_OP_GET_ADV:
                if (p1 == 9 && p2 <= 2) {  /* depth table: units µm, clamps, disparity */
                        put32(d, 1000);
                        put32(d + 4, 0);
                        put32(d + 8, 65535);
                        hwm_reply(m, op, d, 20);
                } else {
                        hwm_reply(m, wrong, NULL, 0);
                }
                return;
        case RSD_D435_OP_HWRST:
                m->reset_requested = true;
                memset(m->hwm_reply, 0, sizeof(m->hwm_reply));
                return;
        default:
                hwm_reply(m, wrong, NULL, 0);
                return;
        }
}

static int xu_request(rsd_d435_model *m, uint8_t req, uint8_t sel, uint8_t *data, uint16_t len,
                      uint8_t *err) {
        uint32_t v;
        int r, n;

        switch (sel) {
        case RSD_D435_XU_HWMON:
                switch (req) {
                case SET_CUR:
                        if (len != RSD_D435_HWMON_SIZE)
                                break;
                        hwm_command(m, data);
                        return len;
                case GET_CUR:
                        if (len != RSD_D435_HWMON_SIZE)
                                break;
                        memcpy(data, m->hwm_reply, RSD_D435_HWMON_SIZE);
                        return len;
                case GET_LEN:
                case GET_INFO:
                        if ((n = len_info_answer(req, RSD_D435_HWMON_SIZE, data, len)) > 0)
                                return n;
                        break;
                default:
                        break;
                }
                *err = ERR_INVALID_REQUEST;
                return -EPIPE;
        case RSD_D435_XU_EMITTER:
                v = m->emitter;
                r = scalar_request(req, &r_emitter, &v, data, len, err);
                m->emitter = (uint8_t) v;
                return r;
        case RSD_D435_XU_EXPOSURE:
                return scalar_request(req, &r_exposure, &m->exposure, data, len, err);
        case RSD_D435_XU_LASER_POWER:
                v = m->laser;
                r = scalar_request(req, &r_laser, &v, data, len, err);
                m->laser = (uint16_t) v;
                return r;
        default:
                *err = ERR_INVALID_CONTROL;
                return -EPIPE;
        }
}

static int standard_request(rsd_d435_model *m, uint8_t type, uint8_t req, uint16_t value,
                            uint16_t index, uint8_t *data, uint16_t len) {
        uint8_t buf[8192];
        int n;

        switch (req) {
        case 0x06:   /* GET_DESCRIPTOR */
                if (!(type & 0x80))
                        return -EPIPE;
                switch (value >> 8) {
                case 1: n = rsd_d435_device_descriptor(&m->o, buf, sizeof(buf)); break;
                case 2: n = rsd_d435_config_descriptor(&m->o, buf, sizeof(buf)); break;
                case 3: n = rsd_d435_string_descriptor(&m->o, (uint8_t) value, buf, sizeof(buf)); break;
                default: return -EPIPE;
                }
                if (n < 0)
                        return -EPIPE;
                if (n > len)
                        n = len;
                memcpy(data, buf, (size_t) n);
                return n;
        case 0x00:   /* GET_STATUS */
                if (!(type & 0x80) || len < 2)
                        return -EPIPE;
                data[0] = data[1] = 0;
                return 2;
        case 0x0A:   /* GET_INTERFACE: only altsetting 0 */
                if (len < 1)
                        return -EPIPE;
                data[0] = 0;
                return 1;
        case 0x08:   /* GET_CONFIGURATION */
                if (len < 1)
                        return -EPIPE;
                data[0] = 1;
                return 1;
        case 0x01:   /* CLEAR_FEATURE(ENDPOINT_HALT) */
                if ((type & 0x1F) == 0x02 && value == 0) {
                        int s = rsd_d435_endpoint_stream((uint8_t) index);
                        if (s >= 0)
                                rsd_d435_model_clear_halt(m, (rsd_d435_stream) s);
                }
                return 0;
        case 0x03:   /* SET_FEATURE */
        case 0x09:   /* SET_CONFIGURATION */
                return 0;
        case 0x0B:   /* SET_INTERFACE: altsetting 0 only (bulk streaming) */
                return value == 0 ? 0 : -EPIPE;
        default:
                return -EPIPE;
        }
}

int rsd_d435_model_control(rsd_d435_model *m, uint8_t request_type, uint8_t request,
                           uint16_t value, uint16_t index, uint8_t *data, uint16_t length) {
        uint8_t kind = (request_type >> 5) & 3, recip = request_type & 0x1F;
        uint8_t ifnum = (uint8_t) index, entity = (uint8_t) (index >> 8), sel = (uint8_t) (value >> 8);
        uint8_t err = ERR_NONE;
        int vc, r;

        if (kind == 0)
                return standard_request(m, request_type, request, value, index, data, length);
        if (kind != 1 || recip != 1)   /* class requests to an interface only */
                return -EPIPE;
        /* IN requests must have the direction bit, SET_CUR must not */
        if ((request == SET_CUR) == !!(request_type & 0x80))
                return -EPIPE;

        vc = ifnum <= RSD_D435_IF_IR_VS ? 0 : 1;   /* the function's VC interface */
        if (ifnum >= RSD_D435_N_INTERFACES)
                return -EPIPE;
        if (ifnum == RSD_D435_IF_DEPTH_VC || ifnum == RSD_D435_IF_COLOR_VC) {
                if (entity == 0) {
                        if (sel == 0x02 && request == GET_CUR && length >= 1) {   /* VC_REQUEST_ERROR_CODE_CONTROL */
                                data[0] = m->request_error[vc];
                                return 1;
                        }
                        err = ERR_INVALID_CONTROL;
                        r = -EPIPE;
                } else if (entity == RSD_D435_UNIT_PU && sel == 0x04) {           /* PU_GAIN_CONTROL */
                        uint32_t v = m->gain[vc];
                        r = scalar_request(request, vc ? &r_gain_color : &r_gain_depth, &v, data, length, &err);
                        m->gain[vc] = (uint16_t) v;
                } else if (entity == RSD_D435_UNIT_PU) {
                        err = ERR_INVALID_CONTROL;
                        r = -EPIPE;
                } else if (entity == RSD_D435_UNIT_DEPTH_XU && vc == 0) {
                        r = xu_request(m, request, sel, data, length, &err);
                } else if (entity == 1) {
                        err = ERR_INVALID_CONTROL;   /* the camera terminal declares no controls */
                        r = -EPIPE;
                } else {
                        err = ERR_INVALID_UNIT;
                        r = -EPIPE;
                }
        } else {
                if (entity != 0) {
                        err = ERR_INVALID_UNIT;
                        r = -EPIPE;
                } else {
                        r = vs_request(m, (rsd_d435_stream) stream_of_interface(ifnum), request, sel,
                                       data, length, &err);
                }
        }
        m->request_error[vc] = r < 0 ? (err ? err : 0xFF) : ERR_NONE;
        return r;
}

/* ------------------------------------------------------------------ streaming */

bool rsd_d435_model_committed(const rsd_d435_model *m, rsd_d435_stream s) {
        return s >= 0 && s < _RSD_D435_STREAM_MAX && m->st[s].committed;
}

uint32_t rsd_d435_model_frame_interval_us(const rsd_d435_model *m, rsd_d435_stream s) {
        if (!rsd_d435_model_committed(m, s))
                return 0;
        return m->st[s].commit.interval / 10;
}

uint32_t rsd_d435_model_max_payload(const rsd_d435_model *m, rsd_d435_stream s) {
        if (!rsd_d435_model_committed(m, s))
                return 0;
        const rsd_d435_mode *md = probe_mode(m, s, &m->st[s].commit);
        return md ? payload_limit(m, s, md) : 0;
}

bool rsd_d435_model_mid_frame(const rsd_d435_model *m, rsd_d435_stream s) {
        if (!rsd_d435_model_committed(m, s))
                return false;
        const stream_state *st = &m->st[s];
        return st->in_frame || st->pay_off < st->pay_len;
}

int rsd_d435_model_fault(rsd_d435_model *m, rsd_d435_stream s, rsd_d435_fault f, unsigned n) {
        if (s < 0 || s >= _RSD_D435_STREAM_MAX || f < 0 || f >= _RSD_D435_FAULT_MAX)
                return -EINVAL;
        m->st[s].pending[f] += n;
        return 0;
}

int rsd_d435_model_fault_after(rsd_d435_model *m, rsd_d435_stream s, rsd_d435_fault f, unsigned n,
                               unsigned after) {
        int r = rsd_d435_model_fault(m, s, f, n);
        if (r == 0)
                m->st[s].delay = after;
        return r;
}

int rsd_d435_model_clear_halt(rsd_d435_model *m, rsd_d435_stream s) {
        if (s < 0 || s >= _RSD_D435_STREAM_MAX)
                return -EINVAL;
        m->st[s].halted = false;
        m->st[s].stats.clear_halts++;
        return 0;
}

int rsd_d435_model_set_payload_size(rsd_d435_model *m, uint32_t bytes) {
        if (bytes && bytes < HDR_BASE + MD_TIMING_SIZE + MD_DEPTH_CTRL_SIZE + 1024)
                return -EINVAL;
        m->payload_size = bytes;
        return 0;
}

bool rsd_d435_model_take_reset(rsd_d435_model *m) {
        bool r = m->reset_requested;
        m->reset_requested = false;
        return r;
}

int rsd_d435_model_get_stats(const rsd_d435_model *m, rsd_d435_stream s, rsd_d435_stats *ret) {
        if (s < 0 || s >= _RSD_D435_STREAM_MAX)
                return -EINVAL;
        *ret = m->st[s].stats;
        return 0;
}

static uint32_t hash3(uint32_t a, uint32_t b, uint32_t c) {
        uint32_t h = a * 0x9E3779B1u ^ b * 0x85EBCA77u ^ c * 0xC2B2AE3Du;
        h ^= h >> 15;
        h *= 0x2C1B3C6Du;
        h ^= h >> 12;
        return h;
}

/* The scene: a plane tilted from 2.0 m (top) to 1.2 m (bottom) with a box at 0.9 m in
 * the middle; the left invalid band (f*B/z) and the box's occlusion shadow are 0; depth
 * noise of a few mm grows with z^2 and is a hash of the frame counter and pixel, so every
 * frame differs but a run is reproducible. */
static void gen_frame(rsd_d435_model *m, rsd_d435_stream s, const rsd_d435_mode *md, uint32_t counter) {
        stream_state *st = &m->st[s];
        int w = md->width, h = md->height;
        float k[4];
        if (rsd_d435_intrinsics(&m->o, w, h, k) < 0)
                model_intrinsics(&m->o, w, h, k);
        double fb = k[0] * rsd_d435_baseline_mm(&m->o) * 1e-3;   /* f*B in pixel-metres */
        int bx0 = (int) (0.38 * w), bx1 = (int) (0.62 * w), by0 = (int) (0.35 * h), by1 = (int) (0.75 * h);
        double zbox = 0.9;

        for (int v = 0; v < h; v++) {
                double zrow = 2.0 - 0.8 * v / (h > 1 ? h - 1 : 1);
                for (int u = 0; u < w; u++) {
                        double z = zrow + 0.1 * ((double) u / w - 0.5);
                        bool box = u >= bx0 && u < bx1 && v >= by0 && v < by1;
                        if (box)
                                z = zbox;
                        bool invalid = u < (int) (fb / z);
                        if (!box && v >= by0 && v < by1 && u < bx0 && u >= bx0 - (int) (fb * (1 / zbox - 1 / z)))
                                invalid = true;   /* occlusion shadow left of the box */
                        uint32_t hv = hash3(counter, (uint32_t) u, (uint32_t) v);
                        size_t i = (size_t) v * w + u;
                        if (s == RSD_D435_DEPTH) {
                                double noise = ((double) (hv & 0xFF) / 255.0 - 0.5) * 4.0 * z * z;
                                uint16_t d = invalid || (hv >> 24) == 0 ? 0 : (uint16_t) lrint(z * 1000 + noise);
                                put16(st->frame + 2 * i, d);
                        } else if (s == RSD_D435_IR) {
                                /* the projector's dot pattern on a grey scene */
                                uint8_t base = box ? 120 : (uint8_t) (60 + 40 * v / h);
                                st->frame[i] = (uint8_t) (base + ((hash3(7, (uint32_t) u, (uint32_t) v) & 0x1F) == 0 ? 90 : 0) +
                                                          (hv & 3));
                        } else {
                                /* YUY2: a grey-blue gradient, a red box */
                                uint8_t y = box ? 90 : (uint8_t) (60 + 120 * v / h + 20 * u / w);
                                uint8_t c = (u & 1) ? (box ? 200 : 120) : (box ? 100 : 140);   /* V : U */
                                st->frame[2 * i] = (uint8_t) (y + (hv & 1));
                                st->frame[2 * i + 1] = c;
                        }
                }
        }
}

static void write_header(rsd_d435_model *m, rsd_d435_stream s, uint8_t *p, uint8_t info,
                         uint64_t now_us) {
        stream_state *st = &m->st[s];
        size_t hl = header_len(s);
        uint32_t interval_us = st->commit.interval / 10;

        memset(p, 0, hl);
        p[0] = (uint8_t) hl;
        p[1] = info | 0x04 | 0x08 | 0x80;   /* PTS, SCR, EOH */
        put32(p + 2, (uint32_t) st->frame_pts);
        put32(p + 6, (uint32_t) now_us);
        put16(p + 10, (uint16_t) ((now_us / 1000) & 0x7FF));
        uint8_t *md = p + HDR_BASE;
        put32(md + 0, 0x80000001u);         /* capture timing */
        put32(md + 4, MD_TIMING_SIZE);
        put32(md + 8, 1);                   /* version */
        put32(md + 12, 0x1F);               /* flags: fields valid */
        put32(md + 16, st->counter);
        put32(md + 20, (uint32_t) st->frame_pts);
        put32(md + 24, interval_us / 2);    /* readout time */
        put32(md + 28, s == RSD_D435_COLOR ? 10000 : m->exposure);
        put32(md + 32, interval_us);
        put32(md + 36, 1000);               /* pipe latency */
        if (s == RSD_D435_COLOR)
                return;
        md += MD_TIMING_SIZE;
        put32(md + 0, 0x80000000u);         /* depth control */
        put32(md + 4, MD_DEPTH_CTRL_SIZE);
        put32(md + 8, 1);
        put32(md + 12, 0x3FF);
        put32(md + 16, m->gain[0]);
        put32(md + 20, m->exposure);
        put32(md + 24, m->laser);
        put32(md + 28, 0);                  /* auto exposure off */
        put32(md + 52, 0);                  /* preset: custom */
        md[56] = m->emitter;                /* emitterMode (u8 at 56, ledPower u16 at 58) */
}

/* Marks a frame the host must not keep: RSD_D435_POISON in a 16x8 block at the top left of
 * each half, so a stored frame (or half of one) that came from a fault is recognisable. */
static void poison(stream_state *st, rsd_d435_stream s, const rsd_d435_mode *md) {
        int bpp = bytes_per_pixel(s);
        for (int half = 0; half < 2; half++)
                for (int v = 0; v < 8; v++)
                        for (int u = 0; u < 16; u++) {
                                size_t i = (size_t) (half * md->height / 2 + v) * md->width + u;
                                if (bpp == 2)
                                        put16(st->frame + 2 * i, RSD_D435_POISON);
                                else
                                        st->frame[i] = (uint8_t) RSD_D435_POISON;
                        }
}

/* Starts a frame: counter, FID, scene, and the fault it carries. */
static void start_frame(rsd_d435_model *m, rsd_d435_stream s, const rsd_d435_mode *md, uint64_t now_us) {
        stream_state *st = &m->st[s];
        size_t fs = frame_size(s, md);

        st->counter++;
        st->stats.frames++;
        st->frame_pts = now_us;
        bool merged = st->keep_fid;   /* runs on from a NOEOF frame: the host must drop it too */
        if (!st->keep_fid)
                st->fid = !st->fid;
        st->keep_fid = false;
        gen_frame(m, s, md, st->counter);

        int fault = -1;
        if (st->delay)
                st->delay--;
        else for (int f = 0; f < RSD_D435_FAULT_STALL; f++)
                if (st->pending[f]) {
                        st->pending[f]--;
                        st->stats.faults[f]++;
                        fault = f;
                        break;
                }
        st->in_frame = true;
        st->f_off = 0;
        st->f_end = fs;
        st->f_toggle = 0;
        st->f_err = SIZE_MAX;
        st->f_noeof = false;
        switch (fault) {
        case RSD_D435_FAULT_ERR:
                st->f_err = fs / 2;
                st->stream_error = 3;   /* discontinuity */
                break;
        case RSD_D435_FAULT_NOEOF:
                st->f_noeof = true;
                st->keep_fid = true;
                break;
        case RSD_D435_FAULT_FID:
                st->f_toggle = fs / 2;
                break;
        case RSD_D435_FAULT_SHORT:
                st->f_end = fs / 2;
                break;
        default:
                break;
        }
        if (fault >= 0 || merged)
                poison(st, s, md);
}

/* Builds the next payload of the stream into st->pay: the frame's next piece, at most
 * dwMaxPayloadTransferSize with its header, never across a FID-fault toggle. */
static void build_payload(rsd_d435_model *m, rsd_d435_stream s, const rsd_d435_mode *md, uint64_t now_us) {
        stream_state *st = &m->st[s];
        size_t hl = header_len(s);

        if (!st->in_frame)
                start_frame(m, s, md, now_us);
        st->stats.payloads++;
        size_t n = st->f_end - st->f_off, room = payload_limit(m, s, md) - hl;
        if (n > room)
                n = room;
        if (st->f_toggle) {
                if (st->f_off == st->f_toggle) {
                        st->fid = !st->fid;   /* the FID toggles mid-frame */
                        st->f_toggle = 0;
                } else if (st->f_off < st->f_toggle && st->f_off + n > st->f_toggle) {
                        n = st->f_toggle - st->f_off;
                }
        }
        bool last = st->f_off + n == st->f_end;
        uint8_t info = (uint8_t) st->fid;
        if (last && !st->f_noeof)
                info |= 0x02;
        if (st->f_err >= st->f_off && st->f_err < st->f_off + n)
                info |= 0x40;
        write_header(m, s, st->pay, info, now_us);
        memcpy(st->pay + hl, st->frame + st->f_off, n);
        st->pay_len = hl + n;
        st->pay_off = 0;
        st->f_off += n;
        if (last)
                st->in_frame = false;
}

int rsd_d435_model_payload(rsd_d435_model *m, rsd_d435_stream s, uint64_t now_us, uint8_t *out,
                           size_t cap) {
        if (s < 0 || s >= _RSD_D435_STREAM_MAX)
                return -EINVAL;
        stream_state *st = &m->st[s];
        if (!st->committed)
                return -EAGAIN;
        const rsd_d435_mode *md = probe_mode(m, s, &st->commit);
        if (!md)
                return -EAGAIN;
        if (st->halted) {
                st->stats.stalled_urbs++;
                return -EPIPE;
        }
        bool mid = st->in_frame || st->pay_off < st->pay_len;
        if (!mid && st->pending[RSD_D435_FAULT_STALL]) {
                st->pending[RSD_D435_FAULT_STALL]--;
                st->stats.faults[RSD_D435_FAULT_STALL]++;
                st->stats.stalled_urbs++;
                st->halted = true;
                return -EPIPE;
        }
        if (st->pay_off >= st->pay_len)
                build_payload(m, s, md, now_us);

        /* A transfer ends at a short packet: a buffer that is not a multiple of the packet
         * size takes whole packets, and a payload left over then is a babble. */
        size_t mps = m->o.usb2 ? 512 : 1024;
        size_t room = cap - cap % mps, left = st->pay_len - st->pay_off;
        if (left <= cap) {
                memcpy(out, st->pay + st->pay_off, left);
                st->pay_off = st->pay_len;
                return (int) left;
        }
        if (room == 0 || cap % mps) {
                st->pay_off = st->pay_len;   /* the rest of the payload is lost */
                return -EOVERFLOW;
        }
        memcpy(out, st->pay + st->pay_off, room);
        st->pay_off += room;
        return (int) room;
}

/* ------------------------------------------------------------------ names */

static const char *const fault_names[_RSD_D435_FAULT_MAX] = {
        [RSD_D435_FAULT_ERR] = "err",
        [RSD_D435_FAULT_NOEOF] = "noeof",
        [RSD_D435_FAULT_FID] = "fid",
        [RSD_D435_FAULT_SHORT] = "short",
        [RSD_D435_FAULT_STALL] = "stall",
};

rsd_d435_fault rsd_d435_fault_from_string(const char *s) {
        for (int i = 0; i < _RSD_D435_FAULT_MAX; i++)
                if (s && strcmp(s, fault_names[i]) == 0)
                        return (rsd_d435_fault) i;
        return _RSD_D435_FAULT_INVALID;
}

const char *rsd_d435_fault_to_string(rsd_d435_fault f) {
        return f >= 0 && f < _RSD_D435_FAULT_MAX ? fault_names[f] : NULL;
}

rsd_d435_stream rsd_d435_stream_from_string(const char *s) {
        if (!s)
                return _RSD_D435_STREAM_INVALID;
        if (strcmp(s, "depth") == 0)
                return RSD_D435_DEPTH;
        if (strcmp(s, "ir") == 0)
                return RSD_D435_IR;
        if (strcmp(s, "color") == 0 || strcmp(s, "colour") == 0)
                return RSD_D435_COLOR;
        return _RSD_D435_STREAM_INVALID;
}
