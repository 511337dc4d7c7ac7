/* UVC descriptor parsing. See uvc_desc.h; layouts from the UVC 1.5 class specification
 * (§3.7 VideoControl, §3.9 VideoStreaming) and its payload-format documents (uncompressed,
 * frame-based). Every descriptor's bLength is checked against what remains and against the
 * minimum its type needs before a field is read. */
#include "daemon/device/usb/uvc_desc.h"

#include <errno.h>
#include <math.h>
#include <string.h>

#include "common/util.h"

#define DT_CONFIG 0x02
#define DT_INTERFACE 0x04
#define DT_ENDPOINT 0x05
#define DT_IAD 0x0B
#define DT_CS_INTERFACE 0x24
#define DT_SS_COMPANION 0x30

#define CC_VIDEO 0x0E
#define SC_VIDEOCONTROL 0x01
#define SC_VIDEOSTREAMING 0x02

#define VC_HEADER 0x01
#define VC_EXTENSION_UNIT 0x06

#define VS_INPUT_HEADER 0x01
#define VS_FORMAT_UNCOMPRESSED 0x04
#define VS_FRAME_UNCOMPRESSED 0x05
#define VS_FORMAT_MJPEG 0x06
#define VS_FRAME_MJPEG 0x07
#define VS_FORMAT_FRAME_BASED 0x10
#define VS_FRAME_FRAME_BASED 0x11

static uint16_t le16(const uint8_t *p) {
        return (uint16_t) (p[0] | p[1] << 8);
}

static uint32_t le32(const uint8_t *p) {
        return (uint32_t) p[0] | (uint32_t) p[1] << 8 | (uint32_t) p[2] << 16 | (uint32_t) p[3] << 24;
}

/* The GUID tail every fourcc-style format shares. */
static const uint8_t guid_tail[12] = { 0x00, 0x00, 0x10, 0x00, 0x80, 0x00, 0x00, 0xAA, 0x00, 0x38, 0x9B, 0x71 };

rsd_uvc_pixfmt rsd_uvc_guid_pixfmt(const uint8_t g[16]) {
        static const struct { uint8_t code[4]; rsd_uvc_pixfmt p; } map[] = {
                { { 0x50, 0, 0, 0 }, RSD_UVC_PIX_Z16 },        /* D3DFMT_D16, what the D4xx sends */
                { { 'Z', '1', '6', ' ' }, RSD_UVC_PIX_Z16 },
                { { 0x32, 0, 0, 0 }, RSD_UVC_PIX_Y8 },         /* D3DFMT_L8 */
                { { 'Y', '8', ' ', ' ' }, RSD_UVC_PIX_Y8 },
                { { 'G', 'R', 'E', 'Y' }, RSD_UVC_PIX_Y8 },
                { { 'Y', 'U', 'Y', '2' }, RSD_UVC_PIX_YUY2 },
                { { 'Y', 'U', 'Y', 'V' }, RSD_UVC_PIX_YUY2 },
                { { 'U', 'Y', 'V', 'Y' }, RSD_UVC_PIX_UYVY },
                { { 'Y', '8', 'I', ' ' }, RSD_UVC_PIX_OTHER },
                { { 'Y', '1', '2', 'I' }, RSD_UVC_PIX_OTHER },
                { { 'Y', '1', '6', ' ' }, RSD_UVC_PIX_OTHER },
                { { 'W', '1', '0', ' ' }, RSD_UVC_PIX_OTHER },
                { { 'M', 'J', 'P', 'G' }, RSD_UVC_PIX_OTHER },
                { { 'B', 'Y', 'R', '2' }, RSD_UVC_PIX_OTHER },
        };

        if (memcmp(g + 4, guid_tail, sizeof(guid_tail)) != 0)
                return RSD_UVC_PIX_UNKNOWN;
        for (size_t i = 0; i < RSD_ARRAY_SIZE(map); i++)
                if (memcmp(g, map[i].code, 4) == 0)
                        return map[i].p;
        return RSD_UVC_PIX_UNKNOWN;
}

const char *rsd_uvc_pixfmt_to_string(rsd_uvc_pixfmt p) {
        static const char *const names[_RSD_UVC_PIX_MAX] = {
                [RSD_UVC_PIX_UNKNOWN] = "unknown", [RSD_UVC_PIX_Z16] = "Z16", [RSD_UVC_PIX_Y8] = "Y8",
                [RSD_UVC_PIX_YUY2] = "YUY2", [RSD_UVC_PIX_UYVY] = "UYVY", [RSD_UVC_PIX_OTHER] = "other",
        };
        if ((int) p < 0 || p >= _RSD_UVC_PIX_MAX)
                return NULL;
        return names[p];
}

int rsd_uvc_pixfmt_bpp(rsd_uvc_pixfmt p) {
        switch (p) {
        case RSD_UVC_PIX_Z16:
        case RSD_UVC_PIX_YUY2:
        case RSD_UVC_PIX_UYVY:
                return 2;
        case RSD_UVC_PIX_Y8:
                return 1;
        default:
                return 0;
        }
}

/* ---- the parser ---------------------------------------------------------------------- */

typedef struct parser {
        rsd_uvc_config *c;
        int iface_class, iface_subclass;     /* of the current interface descriptor, -1 before */
        int alt;
        rsd_uvc_vc *vc;                      /* current VC interface, or NULL */
        rsd_uvc_vs *vs;                      /* current VS interface (alt 0), or NULL */
        rsd_uvc_format *fmt;                 /* current format of vs */
        bool ep_is_stream;                   /* the last endpoint was vs's streaming endpoint */
        uint8_t iad_first, iad_count;        /* the last IAD */
        bool have_iad;
} parser;

/* Intervals from a frame descriptor: at off, bFrameIntervalType at type_off. */
static int parse_intervals(const uint8_t *d, size_t len, size_t type_off, size_t off, rsd_uvc_frame *f) {
        uint8_t type = d[type_off];

        if (type == 0) {
                if (len < off + 12)
                        return -EBADMSG;
                f->continuous = true;
                f->min_interval = le32(d + off);
                f->max_interval = le32(d + off + 4);
                f->step = le32(d + off + 8);
                if (f->min_interval == 0 || f->max_interval < f->min_interval)
                        return -EBADMSG;
                return 0;
        }
        if (len < off + 4 * (size_t) type)
                return -EBADMSG;
        if (type > RSD_UVC_MAX_INTERVALS)
                return -E2BIG;
        for (unsigned i = 0; i < type; i++) {
                f->intervals[i] = le32(d + off + 4 * i);
                if (f->intervals[i] == 0)
                        return -EBADMSG;
        }
        f->n_intervals = type;
        return 0;
}

static int parse_frame(parser *p, const uint8_t *d, size_t len) {
        rsd_uvc_format *fmt = p->fmt;
        rsd_uvc_frame *f;
        int r;

        if (!fmt || len < 26)
                return -EBADMSG;
        /* a frame must match its format's kind */
        if ((d[2] == VS_FRAME_UNCOMPRESSED && fmt->subtype != VS_FORMAT_UNCOMPRESSED) ||
            (d[2] == VS_FRAME_FRAME_BASED && fmt->subtype != VS_FORMAT_FRAME_BASED) ||
            (d[2] == VS_FRAME_MJPEG && fmt->subtype != VS_FORMAT_MJPEG))
                return -EBADMSG;
        if (fmt->n_frames >= RSD_UVC_MAX_FRAMES)
                return -E2BIG;
        if (d[3] == 0 || d[3] > fmt->n_declared)
                return -EBADMSG;
        f = &fmt->frames[fmt->n_frames];
        memset(f, 0, sizeof(*f));
        f->index = d[3];
        f->width = le16(d + 5);
        f->height = le16(d + 7);
        if (f->width == 0 || f->height == 0)
                return -EBADMSG;
        if (d[2] == VS_FRAME_FRAME_BASED) {
                /* bmCapabilities, wWidth, wHeight, dwMin/MaxBitRate, dwDefaultFrameInterval(17),
                 * bFrameIntervalType(21), dwBytesPerLine(22), intervals(26) */
                f->default_interval = le32(d + 17);
                f->bytes_per_line = le32(d + 22);
                r = parse_intervals(d, len, 21, 26, f);
        } else {
                /* ..., dwMaxVideoFrameBufferSize(17), dwDefaultFrameInterval(21),
                 * bFrameIntervalType(25), intervals(26) */
                f->max_frame_size = le32(d + 17);
                f->default_interval = le32(d + 21);
                r = parse_intervals(d, len, 25, 26, f);
        }
        if (r < 0)
                return r;
        for (unsigned i = 0; i < fmt->n_frames; i++)
                if (fmt->frames[i].index == f->index)
                        return -EBADMSG;
        fmt->n_frames++;
        return 0;
}

static int parse_format(parser *p, const uint8_t *d, size_t len) {
        rsd_uvc_vs *vs = p->vs;
        rsd_uvc_format *fmt;
        size_t need = d[2] == VS_FORMAT_FRAME_BASED ? 28 : d[2] == VS_FORMAT_MJPEG ? 11 : 27;

        if (!vs || len < need)
                return -EBADMSG;
        if (p->fmt && p->fmt->n_frames != p->fmt->n_declared)
                return -EBADMSG;
        if (vs->n_formats >= RSD_UVC_MAX_FORMATS)
                return -E2BIG;
        if (d[3] == 0 || d[3] > vs->n_declared)
                return -EBADMSG;
        fmt = &vs->formats[vs->n_formats];
        memset(fmt, 0, sizeof(*fmt));
        fmt->index = d[3];
        fmt->subtype = d[2];
        fmt->n_declared = d[4];
        if (d[2] == VS_FORMAT_MJPEG) {
                memcpy(fmt->guid, "MJPG", 4);
                memcpy(fmt->guid + 4, guid_tail, sizeof(guid_tail));
                fmt->pixfmt = RSD_UVC_PIX_OTHER;
        } else {
                memcpy(fmt->guid, d + 5, 16);
                fmt->pixfmt = rsd_uvc_guid_pixfmt(fmt->guid);
                fmt->bits_per_pixel = d[21];
        }
        for (unsigned i = 0; i < vs->n_formats; i++)
                if (vs->formats[i].index == fmt->index)
                        return -EBADMSG;
        vs->n_formats++;
        p->fmt = fmt;
        return 0;
}

static int end_vs(parser *p) {
        rsd_uvc_vs *vs = p->vs;

        if (!vs)
                return 0;
        if (p->fmt && p->fmt->n_frames != p->fmt->n_declared)
                return -EBADMSG;
        if (vs->n_formats != vs->n_declared)
                return -EBADMSG;
        p->vs = NULL;
        p->fmt = NULL;
        return 0;
}

static int parse_vs_cs(parser *p, const uint8_t *d, size_t len) {
        if (p->alt != 0)
                return 0;            /* class descriptors belong to alt 0 */
        switch (d[2]) {
        case VS_INPUT_HEADER:
                if (!p->vs || len < 13 || p->vs->n_declared || p->vs->n_formats)
                        return -EBADMSG;
                p->vs->n_declared = d[3];
                if (d[3] == 0)
                        return -EBADMSG;
                p->vs->endpoint = d[6];
                p->vs->terminal_link = d[8];
                return 0;
        case VS_FORMAT_UNCOMPRESSED:
        case VS_FORMAT_FRAME_BASED:
        case VS_FORMAT_MJPEG:
                if (!p->vs || !p->vs->n_declared)
                        return -EBADMSG;
                return parse_format(p, d, len);
        case VS_FRAME_UNCOMPRESSED:
        case VS_FRAME_FRAME_BASED:
        case VS_FRAME_MJPEG:
                return parse_frame(p, d, len);
        default:
                return 0;            /* colour matching, still frames, other formats */
        }
}

static int parse_vc_cs(parser *p, const uint8_t *d, size_t len) {
        rsd_uvc_vc *vc = p->vc;
        rsd_uvc_unit *u;

        if (!vc || p->alt != 0)
                return 0;
        if (d[2] == VC_HEADER) {
                if (len < 12)
                        return -EBADMSG;
                vc->bcd_uvc = le16(d + 3);
                return 0;
        }
        if (d[2] < 0x02 || d[2] > 0x07)
                return 0;
        if (len < 4)
                return -EBADMSG;
        if (vc->n_units >= RSD_UVC_MAX_UNITS)
                return -E2BIG;
        u = &vc->units[vc->n_units];
        memset(u, 0, sizeof(*u));
        u->subtype = d[2];
        u->id = d[3];
        if (d[2] == VC_EXTENSION_UNIT) {
                /* bUnitID(3), guidExtensionCode(4..19), bNumControls(20), bNrInPins(21),
                 * baSourceID[p], bControlSize, bmControls[n], iExtension */
                size_t pins, csize;
                if (len < 24)
                        return -EBADMSG;
                pins = d[21];
                if (len < 22 + pins + 1)
                        return -EBADMSG;
                csize = d[22 + pins];
                if (len < 22 + pins + 1 + csize + 1)
                        return -EBADMSG;
                memcpy(u->guid, d + 4, 16);
                u->n_controls = d[20];
        }
        vc->n_units++;
        return 0;
}

static int parse_interface(parser *p, const uint8_t *d, size_t len) {
        rsd_uvc_config *c = p->c;
        int r;

        if (len < 9)
                return -EBADMSG;
        r = end_vs(p);
        if (r < 0)
                return r;
        p->iface_class = d[5];
        p->iface_subclass = d[6];
        p->alt = d[3];
        p->vc = NULL;
        p->ep_is_stream = false;
        if (d[5] != CC_VIDEO)
                return 0;
        if (d[6] == SC_VIDEOCONTROL) {
                if (d[3] != 0)
                        return 0;
                if (c->n_vc >= RSD_UVC_MAX_VC)
                        return -E2BIG;
                rsd_uvc_vc *vc = &c->vc[c->n_vc++];
                memset(vc, 0, sizeof(*vc));
                vc->interface = d[2];
                if (p->have_iad && d[2] >= p->iad_first && d[2] < p->iad_first + p->iad_count) {
                        vc->iad_first = p->iad_first;
                        vc->iad_count = p->iad_count;
                }
                p->vc = vc;
        } else if (d[6] == SC_VIDEOSTREAMING) {
                if (d[3] != 0) {
                        /* an alternate setting (isochronous): note it, keep alt 0's data */
                        for (unsigned i = 0; i < c->n_vs; i++)
                                if (c->vs[i].interface == d[2] && c->vs[i].n_alt < 255)
                                        c->vs[i].n_alt++;
                        return 0;
                }
                if (c->n_vs >= RSD_UVC_MAX_VS)
                        return -E2BIG;
                for (unsigned i = 0; i < c->n_vs; i++)
                        if (c->vs[i].interface == d[2])
                                return -EBADMSG;
                rsd_uvc_vs *vs = &c->vs[c->n_vs++];
                memset(vs, 0, sizeof(*vs));
                vs->interface = d[2];
                vs->vc = 0xFF;
                /* the function: the VC whose IAD covers it, else the last VC */
                for (unsigned i = 0; i < c->n_vc; i++) {
                        const rsd_uvc_vc *vc = &c->vc[i];
                        if (vc->iad_count && d[2] >= vc->iad_first && d[2] < vc->iad_first + vc->iad_count)
                                vs->vc = (uint8_t) i;
                }
                if (vs->vc == 0xFF && c->n_vc)
                        vs->vc = (uint8_t) (c->n_vc - 1);
                p->vs = vs;
                p->fmt = NULL;
        }
        return 0;
}

static int parse_endpoint(parser *p, const uint8_t *d, size_t len) {
        rsd_uvc_vs *vs = p->vs;

        if (len < 7)
                return -EBADMSG;
        p->ep_is_stream = false;
        if (!vs || p->alt != 0 || p->iface_subclass != SC_VIDEOSTREAMING)
                return 0;
        if (!(d[2] & 0x80))
                return 0;            /* an OUT endpoint: not a capture stream */
        if (vs->endpoint && vs->endpoint != d[2])
                return -EBADMSG;     /* the input header names another endpoint */
        vs->endpoint = d[2];
        vs->bulk = (d[3] & 0x03) == 0x02;
        vs->max_packet = le16(d + 4) & 0x7FF;
        if (vs->max_packet == 0)
                return -EBADMSG;
        p->ep_is_stream = true;
        return 0;
}

int rsd_uvc_parse_config(const uint8_t *buf, size_t len, rsd_uvc_config *ret) {
        parser p = { .c = ret, .iface_class = -1, .iface_subclass = -1 };
        size_t total, off;
        int r;

        if (!buf || !ret)
                return -EINVAL;
        memset(ret, 0, sizeof(*ret));
        if (len < 9 || buf[0] < 9 || buf[1] != DT_CONFIG)
                return -EBADMSG;
        total = le16(buf + 2);
        if (total < buf[0] || total > len)
                return -EBADMSG;
        ret->n_interfaces = buf[4];

        for (off = buf[0]; off < total;) {
                const uint8_t *d = buf + off;
                size_t dl;

                if (total - off < 2)
                        return -EBADMSG;
                dl = d[0];
                if (dl < 2 || dl > total - off)
                        return -EBADMSG;
                switch (d[1]) {
                case DT_IAD:
                        if (dl < 8)
                                return -EBADMSG;
                        r = end_vs(&p);
                        if (r < 0)
                                return r;
                        p.have_iad = true;
                        p.iad_first = d[2];
                        p.iad_count = d[3];
                        break;
                case DT_INTERFACE:
                        r = parse_interface(&p, d, dl);
                        if (r < 0)
                                return r;
                        break;
                case DT_ENDPOINT:
                        r = parse_endpoint(&p, d, dl);
                        if (r < 0)
                                return r;
                        break;
                case DT_SS_COMPANION:
                        if (dl < 6)
                                return -EBADMSG;
                        if (p.ep_is_stream && p.vs)
                                p.vs->max_burst = d[2];
                        break;
                case DT_CS_INTERFACE:
                        if (dl < 3)
                                return -EBADMSG;
                        if (p.iface_class != CC_VIDEO)
                                break;
                        if (p.iface_subclass == SC_VIDEOCONTROL)
                                r = parse_vc_cs(&p, d, dl);
                        else if (p.iface_subclass == SC_VIDEOSTREAMING)
                                r = parse_vs_cs(&p, d, dl);
                        else
                                r = 0;
                        if (r < 0)
                                return r;
                        break;
                default:
                        break;
                }
                off += dl;
        }
        r = end_vs(&p);
        if (r < 0)
                return r;
        for (unsigned i = 0; i < ret->n_vs; i++)
                if (!ret->vs[i].n_declared)
                        return -EBADMSG;     /* a VS interface without its input header */
        return 0;
}

/* ---- queries ------------------------------------------------------------------------- */

const rsd_uvc_vs *rsd_uvc_find_stream(const rsd_uvc_config *c, rsd_uvc_pixfmt pf,
                                      const rsd_uvc_format **ret_format) {
        for (unsigned i = 0; i < c->n_vs; i++)
                for (unsigned j = 0; j < c->vs[i].n_formats; j++)
                        if (c->vs[i].formats[j].pixfmt == pf) {
                                if (ret_format)
                                        *ret_format = &c->vs[i].formats[j];
                                return &c->vs[i];
                        }
        return NULL;
}

const rsd_uvc_unit *rsd_uvc_find_xu(const rsd_uvc_config *c, const uint8_t guid[16], const rsd_uvc_vc **ret_vc) {
        for (unsigned i = 0; i < c->n_vc; i++)
                for (unsigned j = 0; j < c->vc[i].n_units; j++) {
                        const rsd_uvc_unit *u = &c->vc[i].units[j];
                        if (u->subtype == VC_EXTENSION_UNIT && memcmp(u->guid, guid, 16) == 0) {
                                if (ret_vc)
                                        *ret_vc = &c->vc[i];
                                return u;
                        }
                }
        return NULL;
}

const rsd_uvc_unit *rsd_uvc_find_unit(const rsd_uvc_vc *vc, uint8_t subtype) {
        for (unsigned j = 0; j < vc->n_units; j++)
                if (vc->units[j].subtype == subtype)
                        return &vc->units[j];
        return NULL;
}

int rsd_uvc_interval_fps(uint32_t interval) {
        double fps;
        long r;

        if (interval == 0)
                return 0;
        fps = 1e7 / interval;
        r = lround(fps);
        if (r <= 0 || fabs(fps - (double) r) > 0.005 * (double) r)
                return 0;
        return (int) r;
}

static const int common_rates[] = { 6, 15, 25, 30, 60, 90, 100, 300 };

bool rsd_uvc_frame_has_fps(const rsd_uvc_frame *f, int fps, uint32_t *ret_interval) {
        if (fps <= 0)
                return false;
        if (f->continuous) {
                uint32_t iv = (uint32_t) lround(1e7 / fps);
                if (iv < f->min_interval || iv > f->max_interval)
                        return false;
                if (f->step && (iv - f->min_interval) % f->step != 0)
                        return false;
                if (ret_interval)
                        *ret_interval = iv;
                return true;
        }
        for (unsigned i = 0; i < f->n_intervals; i++)
                if (rsd_uvc_interval_fps(f->intervals[i]) == fps) {
                        if (ret_interval)
                                *ret_interval = f->intervals[i];
                        return true;
                }
        return false;
}

#define MAX_MODES (RSD_UVC_MAX_FRAMES * RSD_UVC_MAX_INTERVALS)

static void add_mode(rsd_camera_mode *all, int *n, int w, int h, int fps) {
        rsd_camera_mode m = { w, h, fps };

        for (int i = 0; i < *n; i++)
                if (rsd_camera_mode_equal(&all[i], &m))
                        return;
        if (*n < MAX_MODES)
                all[(*n)++] = m;
}

int rsd_uvc_format_modes(const rsd_uvc_format *f, rsd_camera_mode *modes, size_t max) {
        rsd_camera_mode all[MAX_MODES];      /* 6 kB: loop thread only */
        int n = 0;

        for (unsigned i = 0; i < f->n_frames; i++) {
                const rsd_uvc_frame *fr = &f->frames[i];
                if (fr->continuous) {
                        for (int k = (int) RSD_ARRAY_SIZE(common_rates) - 1; k >= 0; k--)
                                if (rsd_uvc_frame_has_fps(fr, common_rates[k], NULL))
                                        add_mode(all, &n, fr->width, fr->height, common_rates[k]);
                        continue;
                }
                for (unsigned j = 0; j < fr->n_intervals; j++) {
                        int fps = rsd_uvc_interval_fps(fr->intervals[j]);
                        if (fps > 0)
                                add_mode(all, &n, fr->width, fr->height, fps);
                }
        }
        if (modes && max)
                memcpy(modes, all, RSD_MIN((size_t) n, max) * sizeof(*modes));
        return n;
}

const rsd_uvc_frame *rsd_uvc_format_find_frame(const rsd_uvc_format *f, int width, int height) {
        for (unsigned i = 0; i < f->n_frames; i++)
                if (f->frames[i].width == width && f->frames[i].height == height)
                        return &f->frames[i];
        return NULL;
}
