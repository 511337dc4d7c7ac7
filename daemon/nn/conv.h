/* 2-D convolution and transposed convolution, NCHW float32, square kernels, no dilation or
 * groups. Both are described by one geometry: the "big" side (h, w) and the "small" side
 * (ho, wo) with ho = (h + 2·pad − k)/stride + 1. A convolution maps big → small, a transposed
 * convolution small → big (its adjoint). Weights are PyTorch's: conv [cout, cin, k, k],
 * convT [cin, cout, k, k].
 *
 * The fast path: im2col/col2im over a tile of samples into the caller's scratch, then one
 * GEMM per tile (rsd_nn_gemm), so small deep layers still give GEMMs wide in N. The
 * transposed convolution's forward runs its GEMM per band of output channels, whose rows of
 * the column matrix col2im then reads back from cache. The naive
 * direct loops are kept as the test oracle. Backward functions ACCUMULATE into dx, dw, db
 * (the caller zeroes), so a tensor feeding two layers sums both gradients. */
#pragma once
#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef struct rsd_conv_shape {
        int n;                  /* samples */
        int cin, cout;
        int h, w;               /* conv: input; convT: output */
        int ho, wo;             /* conv: output; convT: input */
        int k, stride, pad;
} rsd_conv_shape;

/* Fills ho, wo for a convolution from h, w (or h, w of a transposed convolution from ho, wo);
 * -EINVAL when the geometry does not fit exactly. */
int rsd_conv_shape_conv(rsd_conv_shape *s, int n, int cin, int cout, int h, int w, int k, int stride, int pad);
int rsd_conv_shape_convT(rsd_conv_shape *s, int n, int cin, int cout, int hi, int wi, int k, int stride, int pad);

/* Scratch of the fast path, sized once for the largest layer (rsd_conv_scratch_need). */
typedef struct rsd_conv_scratch {
        float *col, *tmp;
        size_t col_cap, tmp_cap;        /* floats */
} rsd_conv_scratch;

/* Floats of col and tmp a layer needs with the tiling rsd_conv_* will pick. */
void rsd_conv_scratch_need(const rsd_conv_shape *s, size_t *col, size_t *tmp);

/* conv: x n×cin×h×w, w cout×cin×k×k, b cout or NULL, y n×cout×ho×wo (overwritten). */
void rsd_conv2d_forward(const rsd_conv_shape *s, const float *x, const float *w, const float *b, float *y,
                        const rsd_conv_scratch *ws);
/* dy n×cout×ho×wo → dx (NULL: not wanted), dw, db (NULL: no bias). */
void rsd_conv2d_backward(const rsd_conv_shape *s, const float *x, const float *w, const float *dy, float *dx,
                         float *dw, float *db, const rsd_conv_scratch *ws);

/* convT: x n×cin×ho×wo, w cin×cout×k×k, b cout or NULL, y n×cout×h×w (overwritten). */
void rsd_convT_forward(const rsd_conv_shape *s, const float *x, const float *w, const float *b, float *y,
                       const rsd_conv_scratch *ws);
void rsd_convT_backward(const rsd_conv_shape *s, const float *x, const float *w, const float *dy, float *dx,
                        float *dw, float *db, const rsd_conv_scratch *ws);

/* What the forward functions may apply to each output value v of channel c as they write it,
 * while it is still in cache: y = act(scale[c]·v + shift[c]) (v includes the bias). An
 * inference-mode batch norm with its leaky ReLU, or tanh, then costs no pass of its own.
 * scale and shift NULL: 1 and 0. */
enum { RSD_CONV_ACT_NONE, RSD_CONV_ACT_LRELU, RSD_CONV_ACT_TANH };
typedef struct rsd_conv_epilogue {
        const float *scale, *shift;
        int act;
        float leak;
} rsd_conv_epilogue;

/* As rsd_conv2d_forward and rsd_convT_forward, then ep (NULL: none) on every output value. */
void rsd_conv2d_forward_ep(const rsd_conv_shape *s, const float *x, const float *w, const float *b, float *y,
                           const rsd_conv_scratch *ws, const rsd_conv_epilogue *ep);
void rsd_convT_forward_ep(const rsd_conv_shape *s, const float *x, const float *w, const float *b, float *y,
                          const rsd_conv_scratch *ws, const rsd_conv_epilogue *ep);

/* The direct loops, same contracts. */
void rsd_conv2d_forward_naive(const rsd_conv_shape *s, const float *x, const float *w, const float *b, float *y);
void rsd_conv2d_backward_naive(const rsd_conv_shape *s, const float *x, const float *w, const float *dy, float *dx,
                               float *dw, float *db);
void rsd_convT_forward_naive(const rsd_conv_shape *s, const float *x, const float *w, const float *b, float *y);
void rsd_convT_backward_naive(const rsd_conv_shape *s, const float *x, const float *w, const float *dy, float *dx,
                              float *dw, float *db);

#ifdef __cplusplus
}
#endif
