// esm op: conv_transpose3d (PyTorch nn.ConvTranspose3d semantics), with a
// fused bias + activation epilogue.
//
// The adjoint of conv3d; same rules as conv_transpose2d with one more
// spatial dim. Output size per dim:
//   (in - 1)*stride - 2*pad + dilation*(k - 1) + output_pad + 1
// Weight layout is PyTorch's: [Cin, Cout/groups, kd, kh, kw].
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/conv_transpose3d.h directly"
#endif

#include "esm/ops/conv2d.h"  // detail:: conv helpers

namespace esm {
namespace ops {

struct ConvTranspose3dParams {
  int stride_d = 1, stride_h = 1, stride_w = 1;
  int pad_d = 0, pad_h = 0, pad_w = 0;
  int output_pad_d = 0, output_pad_h = 0, output_pad_w = 0;
  int dilation_d = 1, dilation_h = 1, dilation_w = 1;
  int groups = 1;
  Activation act = Activation::None;  // applied after the bias
};

// x: [N, Cin, D, H, W]   w: [Cin, Cout/groups, kd, kh, kw]   ->   [N, Cout, OD, OH, OW]
inline Shape conv_transpose3d_output_shape(const Shape& x, const Shape& w, const ConvTranspose3dParams& p) {
  const char* op = "conv_transpose3d";
  detail::conv_require_positive(p.stride_d, op, "stride_d");
  detail::conv_require_positive(p.stride_h, op, "stride_h");
  detail::conv_require_positive(p.stride_w, op, "stride_w");
  detail::conv_require_nonneg(p.pad_d, op, "pad_d");
  detail::conv_require_nonneg(p.pad_h, op, "pad_h");
  detail::conv_require_nonneg(p.pad_w, op, "pad_w");
  detail::conv_require_nonneg(p.output_pad_d, op, "output_pad_d");
  detail::conv_require_nonneg(p.output_pad_h, op, "output_pad_h");
  detail::conv_require_nonneg(p.output_pad_w, op, "output_pad_w");
  detail::conv_require_positive(p.dilation_d, op, "dilation_d");
  detail::conv_require_positive(p.dilation_h, op, "dilation_h");
  detail::conv_require_positive(p.dilation_w, op, "dilation_w");
  detail::conv_require_positive(p.groups, op, "groups");
  ESM_REQUIRE(x.rank() == 5, ErrorCode::ShapeMismatch, op, ": input x must be [N, Cin, D, H, W], got ", x.str());
  ESM_REQUIRE(w.rank() == 5, ErrorCode::ShapeMismatch, op,
              ": weight must be [Cin, Cout/groups, kd, kh, kw], got ", w.str());
  ESM_REQUIRE(w[0] >= 1 && w[1] >= 1 && w[2] >= 1 && w[3] >= 1 && w[4] >= 1, ErrorCode::ShapeMismatch, op,
              ": weight has an empty dimension: ", w.str());
  ESM_REQUIRE(x[1] % p.groups == 0, ErrorCode::InvalidArgument, op, ": input channels (", x[1],
              ") not divisible by groups (", p.groups, ")");
  ESM_REQUIRE(w[0] == x[1], ErrorCode::ShapeMismatch, op, ": weight ", w.str(), " has dim 0 = ", w[0],
              ", must equal the input channels of x ", x.str());
  const int64_t od = detail::conv_transpose_out_dim(x[2], w[2], p.stride_d, p.pad_d, p.output_pad_d,
                                                    p.dilation_d, op, "depth", "output_pad_d");
  const int64_t oh = detail::conv_transpose_out_dim(x[3], w[3], p.stride_h, p.pad_h, p.output_pad_h,
                                                    p.dilation_h, op, "height", "output_pad_h");
  const int64_t ow = detail::conv_transpose_out_dim(x[4], w[4], p.stride_w, p.pad_w, p.output_pad_w,
                                                    p.dilation_w, op, "width", "output_pad_w");
  return Shape{x[0], w[1] * p.groups, od, oh, ow};
}

// Reference path (the specification). `y` preallocated, not aliasing inputs.
// x: [N, Cin, D, H, W]   w: [Cin, Cout/groups, kd, kh, kw]   bias: [Cout] or nullptr   y: [N, Cout, OD, OH, OW]
inline void conv_transpose3d_ref(const Tensor& x, const Tensor& w, const Tensor* bias, Tensor& y,
                                 const ConvTranspose3dParams& p) {
  const char* op = "conv_transpose3d";
  require_f32(x, 5, op, "x");
  require_f32(w, 5, op, "weight");
  const Shape out = conv_transpose3d_output_shape(x.shape(), w.shape(), p);
  detail::conv_check_bias(bias, out[1], op);
  require_out(y, out, op);
  const detail::ConvGeom g = detail::conv3d_geom(x.shape(), w.shape(), out, p);
  if (y.numel() == 0) return;
  detail::conv_nd_ref(x.data<float>(), w.data<float>(), bias ? bias->data<float>() : nullptr, y.data<float>(), g,
                      p.act, /*transposed=*/true);
}

inline Tensor conv_transpose3d_ref(const Tensor& x, const Tensor& w, const Tensor* bias,
                                   const ConvTranspose3dParams& p) {
  Tensor y = Tensor::zeros(conv_transpose3d_output_shape(x.shape(), w.shape(), p));
  conv_transpose3d_ref(x, w, bias, y, p);
  return y;
}

namespace detail {
// Defined in esm/ops/dispatch.h (included by esm.h after the conv headers).
inline void conv_transpose3d_dispatch(const Tensor& x, const Tensor& w, const Tensor* bias, Tensor& y,
                                      const ConvTranspose3dParams& p);
}  // namespace detail

// Dispatch entry point: the fastest path supporting the parameters, or the
// one the path policy forces (esm/ops/dispatch.h). Same checks as the ref.
inline void conv_transpose3d(const Tensor& x, const Tensor& w, const Tensor* bias, Tensor& y,
                             const ConvTranspose3dParams& p) {
  detail::conv_transpose3d_dispatch(x, w, bias, y, p);
}

inline Tensor conv_transpose3d(const Tensor& x, const Tensor& w, const Tensor* bias,
                               const ConvTranspose3dParams& p) {
  Tensor y = Tensor::zeros(conv_transpose3d_output_shape(x.shape(), w.shape(), p));
  conv_transpose3d(x, w, bias, y, p);
  return y;
}

}  // namespace ops
}  // namespace esm
