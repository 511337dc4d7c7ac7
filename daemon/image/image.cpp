// OpenCV shim: the only C++ file. Plain buffers in, plain buffers out, no exceptions out.
#include "daemon/image/image.h"

#include <cerrno>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <vector>

#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

static int to_malloc(const std::vector<uchar> &v, uint8_t **ret, size_t *ret_len) {
        uint8_t *p = static_cast<uint8_t *>(std::malloc(v.size() ? v.size() : 1));
        if (!p)
                return -ENOMEM;
        std::memcpy(p, v.data(), v.size());
        *ret = p;
        *ret_len = v.size();
        return 0;
}

static int encode(const cv::Mat &m, int level, uint8_t **ret, size_t *ret_len) {
        std::vector<uchar> out;
        // Huffman-only: depth and colour noise defeat LZ77 matching anyway; measured 25% faster
        // and 10% smaller than the default strategy on simulated 848x480 frames.
        std::vector<int> params = {cv::IMWRITE_PNG_COMPRESSION, level < 0 ? 1 : level > 9 ? 9 : level,
                                   cv::IMWRITE_PNG_STRATEGY, cv::IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY};
        if (!cv::imencode(".png", m, out, params))
                return -EIO;
        return to_malloc(out, ret, ret_len);
}

extern "C" int rsd_png_encode_gray16(const uint16_t *data, int width, int height, int level,
                                     uint8_t **ret, size_t *ret_len) {
        if (!data || width <= 0 || height <= 0)
                return -EINVAL;
        try {
                cv::Mat m(height, width, CV_16UC1, const_cast<uint16_t *>(data));
                return encode(m, level, ret, ret_len);
        } catch (const cv::Exception &) {
                return -EIO;
        } catch (const std::bad_alloc &) {
                return -ENOMEM;
        }
}

extern "C" int rsd_png_encode_gray8(const uint8_t *data, int width, int height, int level,
                                    uint8_t **ret, size_t *ret_len) {
        if (!data || width <= 0 || height <= 0)
                return -EINVAL;
        try {
                cv::Mat m(height, width, CV_8UC1, const_cast<uint8_t *>(data));
                return encode(m, level, ret, ret_len);
        } catch (const cv::Exception &) {
                return -EIO;
        } catch (const std::bad_alloc &) {
                return -ENOMEM;
        }
}

extern "C" int rsd_png_encode_rgb8(const uint8_t *rgb, int width, int height, int level,
                                   uint8_t **ret, size_t *ret_len) {
        if (!rgb || width <= 0 || height <= 0)
                return -EINVAL;
        try {
                cv::Mat m(height, width, CV_8UC3, const_cast<uint8_t *>(rgb)), bgr;
                cv::cvtColor(m, bgr, cv::COLOR_RGB2BGR);   // OpenCV writes BGR
                return encode(bgr, level, ret, ret_len);
        } catch (const cv::Exception &) {
                return -EIO;
        } catch (const std::bad_alloc &) {
                return -ENOMEM;
        }
}

extern "C" int rsd_png_decode(const uint8_t *buf, size_t len, int *ret_width, int *ret_height,
                              int *ret_channels, int *ret_bits, void **ret) {
        static const uint8_t sig[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1a, '\n'};
        if (!buf || len < 8 || std::memcmp(buf, sig, 8) != 0)
                return -EBADMSG;
        return rsd_image_decode(buf, len, ret_width, ret_height, ret_channels, ret_bits, ret);
}

extern "C" int rsd_png_decode_gray8(const uint8_t *buf, size_t len, int *ret_width, int *ret_height,
                                    uint8_t **ret) {
        static const uint8_t sig[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1a, '\n'};
        if (!buf || len < 8 || len > (size_t)INT32_MAX || std::memcmp(buf, sig, 8) != 0)
                return -EBADMSG;
        try {
                cv::Mat in(1, (int)len, CV_8UC1, const_cast<uint8_t *>(buf));
                cv::Mat m = cv::imdecode(in, cv::IMREAD_UNCHANGED);
                // strict: converting another layout would hide a wrong blob behind plausible grey
                if (m.empty() || m.type() != CV_8UC1)
                        return -EBADMSG;
                if (!m.isContinuous())
                        m = m.clone();
                size_t n = m.total();
                uint8_t *p = static_cast<uint8_t *>(std::malloc(n ? n : 1));
                if (!p)
                        return -ENOMEM;
                std::memcpy(p, m.data, n);
                *ret_width = m.cols;
                *ret_height = m.rows;
                *ret = p;
                return 0;
        } catch (const cv::Exception &) {
                return -EBADMSG;
        } catch (const std::bad_alloc &) {
                return -ENOMEM;
        }
}

extern "C" int rsd_image_decode(const uint8_t *buf, size_t len, int *ret_width, int *ret_height,
                                int *ret_channels, int *ret_bits, void **ret) {
        if (!buf || len < 8 || len > (size_t)INT32_MAX)
                return -EBADMSG;
        try {
                cv::Mat in(1, (int)len, CV_8UC1, const_cast<uint8_t *>(buf));
                cv::Mat m = cv::imdecode(in, cv::IMREAD_UNCHANGED);
                if (m.empty())
                        return -EBADMSG;
                cv::Mat out;
                int channels, bits;
                if (m.channels() == 1) {
                        channels = 1;
                        bits = 16;
                        if (m.depth() == CV_16U)
                                out = m;
                        else
                                m.convertTo(out, CV_16U);
                } else {
                        channels = 3;
                        bits = 8;
                        cv::Mat m8;
                        if (m.depth() != CV_8U)
                                m.convertTo(m8, CV_8U, 1.0 / 257.0);
                        else
                                m8 = m;
                        cv::cvtColor(m8, out, m8.channels() == 4 ? cv::COLOR_BGRA2RGB : cv::COLOR_BGR2RGB);
                }
                if (!out.isContinuous())
                        out = out.clone();
                size_t n = out.total() * out.elemSize();
                void *p = std::malloc(n ? n : 1);
                if (!p)
                        return -ENOMEM;
                std::memcpy(p, out.data, n);
                *ret_width = out.cols;
                *ret_height = out.rows;
                *ret_channels = channels;
                *ret_bits = bits;
                *ret = p;
                return 0;
        } catch (const cv::Exception &) {
                return -EBADMSG;
        } catch (const std::bad_alloc &) {
                return -ENOMEM;
        }
}

// ---- Consolidation helpers -------------------------------------------------------------

extern "C" int rsd_image_close_disk(const uint8_t *mask, uint8_t *ret, int width, int height,
                                    int diameter) {
        if (!mask || !ret || width <= 0 || height <= 0 || diameter < 1 || diameter > 1023)
                return -EINVAL;
        try {
                // Our own disk rather than MORPH_ELLIPSE, whose 15×15 differs from the
                // x² + y² <= r² disk that the thesis code's scikit-image/scipy use.
                cv::Mat k(diameter, diameter, CV_8UC1);
                double c = (diameter - 1) / 2.0;
                for (int i = 0; i < diameter; i++)
                        for (int j = 0; j < diameter; j++)
                                k.at<uchar>(i, j) = (i - c) * (i - c) + (j - c) * (j - c) <= c * c + 1e-9;
                cv::Mat in(height, width, CV_8UC1, const_cast<uint8_t *>(mask)), bin, pad, out;
                cv::compare(in, 0, bin, cv::CMP_NE);   // 0/255
                // Outside the image is "not in the mask": pad by more than the radius, so
                // neither operation sees OpenCV's own border (+inf for erosion, which would
                // close every thin valid strip along the image border).
                int m = diameter;
                cv::copyMakeBorder(bin, pad, m, m, m, m, cv::BORDER_CONSTANT, cv::Scalar(0));
                cv::morphologyEx(pad, out, cv::MORPH_CLOSE, k);
                cv::Mat dst(height, width, CV_8UC1, ret);
                cv::threshold(out(cv::Rect(m, m, width, height)), dst, 0, 1, cv::THRESH_BINARY);
                if (dst.data != ret)
                        return -EIO;
                return 0;
        } catch (const cv::Exception &) {
                return -EIO;
        } catch (const std::bad_alloc &) {
                return -ENOMEM;
        }
}

extern "C" int rsd_image_median_blur_f32(const float *src, float *ret, int width, int height,
                                         int ksize) {
        if (!src || !ret || width <= 0 || height <= 0 || (ksize != 3 && ksize != 5))
                return -EINVAL;
        try {
                cv::Mat in(height, width, CV_32FC1, const_cast<float *>(src)), out;
                cv::medianBlur(in, out, ksize);
                std::memcpy(ret, out.ptr<float>(0), (size_t)width * height * sizeof(float));
                return 0;
        } catch (const cv::Exception &) {
                return -EIO;
        } catch (const std::bad_alloc &) {
                return -ENOMEM;
        }
}

extern "C" int rsd_image_rgb_to_gray(const uint8_t *rgb, uint8_t *ret, int width, int height) {
        if (!rgb || !ret || width <= 0 || height <= 0)
                return -EINVAL;
        try {
                cv::Mat in(height, width, CV_8UC3, const_cast<uint8_t *>(rgb));
                cv::Mat out(height, width, CV_8UC1, ret);
                cv::cvtColor(in, out, cv::COLOR_RGB2GRAY);
                if (out.data != ret)
                        return -EIO;   // OpenCV reallocated: shape mismatch, cannot happen
                return 0;
        } catch (const cv::Exception &) {
                return -EIO;
        } catch (const std::bad_alloc &) {
                return -ENOMEM;
        }
}

/* ---- pictures for people ---- */

extern "C" int rsd_image_colormap(const float *v, const uint8_t *valid, int width, int height, double vmin,
                                  double vmax, uint8_t *ret) {
        if (!v || !ret || width <= 0 || height <= 0)
                return -EINVAL;
        try {
                cv::Mat src(height, width, CV_32FC1, const_cast<float *>(v)), g8(height, width, CV_8UC1), bgr;
                double span = vmax > vmin ? vmax - vmin : 1;
                for (int y = 0; y < height; y++)
                        for (int x = 0; x < width; x++) {
                                float f = src.at<float>(y, x);
                                double t = std::isfinite(f) ? (f - vmin) / span : 0;
                                g8.at<uint8_t>(y, x) = (uint8_t)(t < 0 ? 0 : t > 1 ? 255 : t * 255 + 0.5);
                        }
                cv::applyColorMap(g8, bgr, cv::COLORMAP_TURBO);
                cv::Mat out(height, width, CV_8UC3, ret);
                cv::cvtColor(bgr, out, cv::COLOR_BGR2RGB);
                for (int y = 0; y < height; y++)
                        for (int x = 0; x < width; x++) {
                                size_t i = (size_t)y * width + x;
                                if ((valid && !valid[i]) || !std::isfinite(v[i]))
                                        out.at<cv::Vec3b>(y, x) = cv::Vec3b(0, 0, 0);
                        }
                return 0;
        } catch (const cv::Exception &) {
                return -EIO;
        } catch (const std::bad_alloc &) {
                return -ENOMEM;
        }
}

extern "C" int rsd_image_text(uint8_t *rgb, int width, int height, int x, int y, double scale, const char *text) {
        if (!rgb || !text || width <= 0 || height <= 0)
                return -EINVAL;
        try {
                cv::Mat m(height, width, CV_8UC3, rgb);
                int thick = scale >= 1 ? 2 : 1;
                cv::putText(m, text, cv::Point(x, y), cv::FONT_HERSHEY_SIMPLEX, 0.6 * scale, cv::Scalar(0, 0, 0),
                            thick + 2, cv::LINE_AA);
                cv::putText(m, text, cv::Point(x, y), cv::FONT_HERSHEY_SIMPLEX, 0.6 * scale,
                            cv::Scalar(255, 255, 255), thick, cv::LINE_AA);
                return 0;
        } catch (const cv::Exception &) {
                return -EIO;
        }
}

extern "C" int rsd_image_resize_f32(const float *src, int sw, int sh, float *ret, int dw, int dh, int nearest) {
        if (!src || !ret || sw <= 0 || sh <= 0 || dw <= 0 || dh <= 0)
                return -EINVAL;
        try {
                cv::Mat in(sh, sw, CV_32FC1, const_cast<float *>(src)), out(dh, dw, CV_32FC1, ret);
                cv::resize(in, out, cv::Size(dw, dh), 0, 0, nearest ? cv::INTER_NEAREST : cv::INTER_LINEAR);
                return out.data == (uchar *)ret ? 0 : -EIO;
        } catch (const cv::Exception &) {
                return -EIO;
        } catch (const std::bad_alloc &) {
                return -ENOMEM;
        }
}

extern "C" int rsd_image_resize_u8(const uint8_t *src, int sw, int sh, int channels, uint8_t *ret, int dw, int dh,
                                   int nearest) {
        if (!src || !ret || sw <= 0 || sh <= 0 || dw <= 0 || dh <= 0 || channels < 1 || channels > 4)
                return -EINVAL;
        try {
                cv::Mat in(sh, sw, CV_8UC(channels), const_cast<uint8_t *>(src)), out(dh, dw, CV_8UC(channels), ret);
                cv::resize(in, out, cv::Size(dw, dh), 0, 0, nearest ? cv::INTER_NEAREST : cv::INTER_LINEAR);
                return out.data == ret ? 0 : -EIO;
        } catch (const cv::Exception &) {
                return -EIO;
        } catch (const std::bad_alloc &) {
                return -ENOMEM;
        }
}

extern "C" int rsd_image_resize_rgb(const uint8_t *src, int sw, int sh, uint8_t *ret, int dw, int dh) {
        if (!src || !ret || sw <= 0 || sh <= 0 || dw <= 0 || dh <= 0)
                return -EINVAL;
        try {
                cv::Mat in(sh, sw, CV_8UC3, const_cast<uint8_t *>(src)), out(dh, dw, CV_8UC3, ret);
                cv::resize(in, out, cv::Size(dw, dh), 0, 0, dw < sw ? cv::INTER_AREA : cv::INTER_NEAREST);
                return 0;
        } catch (const cv::Exception &) {
                return -EIO;
        } catch (const std::bad_alloc &) {
                return -ENOMEM;
        }
}
