// esm op: conv2d (PyTorch nn.Conv2d / F.conv2d semantics), with a fused
// bias + activation epilogue.
//
//   y[n, co, oh, ow] = act(bias[co] + sum_{ci in group(co), i, j}
//                         x[n, ci, oh*sh - ph + i*dh, ow*sw - pw + j*dw] * w[co, ci - g*Cin/G, i, j])
//
// (input positions outside x read as zero: zero padding). Groups split the
// input and output channels into `groups` equal blocks; block g of the output
// sees only block g of the input (groups == Cin == Cout is depthwise).
//
// This header also holds detail:: helpers shared by conv_transpose2d.h,
// conv3d.h and conv_transpose3d.h: every conv, forward or transposed, is
// computed by one reference loop over three spatial dims (2-d convs use a
// depth of 1).
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/conv2d.h directly"
#endif

#include <cstdint>
#include <vector>

namespace esm {
namespace ops {

struct Conv2dParams {
  int stride_h = 1, stride_w = 1;
  int pad_h = 0, pad_w = 0;  // zero padding on both sides
  int dilation_h = 1, dilation_w = 1;
  int groups = 1;
  Activation act = Activation::None;  // applied after the bias
};

namespace detail {

inline void conv_require_positive(int v, const char* op, const char* name) {
  ESM_REQUIRE(v >= 1, ErrorCode::InvalidArgument, op, ": ", name, " must be >= 1, got ", v);
}
inline void conv_require_nonneg(int v, const char* op, const char* name) {
  ESM_REQUIRE(v >= 0, ErrorCode::InvalidArgument, op, ": ", name, " must be >= 0, got ", v);
}

// Output extent of a (forward) convolution along one dim:
//   floor((in + 2*pad - dil*(k-1) - 1) / stride) + 1
// The padded input must hold at least one dilated kernel window.
inline int64_t conv_out_dim(int64_t in, int64_t k, int stride, int pad, int dil, const char* op,
                            const char* dim_name) {
  const int64_t padded = in + 2 * int64_t(pad);
  const int64_t window = int64_t(dil) * (k - 1) + 1;
  ESM_REQUIRE(window <= padded, ErrorCode::ShapeMismatch, op, ": kernel ", dim_name, " (", k, ", dilation ",
              dil, ", extent ", window, ") is larger than the padded input ", dim_name, " (", in, " + 2*", pad,
              " = ", padded, ")");
  return (padded - window) / stride + 1;
}

// Output extent of a transposed convolution along one dim (PyTorch):
//   (in - 1)*stride - 2*pad + dil*(k-1) + output_pad + 1
// PyTorch requires output_pad < stride or output_pad < dilation, and a
// positive result.
inline int64_t conv_transpose_out_dim(int64_t in, int64_t k, int stride, int pad, int out_pad, int dil,
                                      const char* op, const char* dim_name, const char* out_pad_name) {
  ESM_REQUIRE(out_pad < stride || out_pad < dil, ErrorCode::InvalidArgument, op, ": ", out_pad_name, " (",
              out_pad, ") must be smaller than the stride (", stride, ") or the dilation (", dil, ")");
  const int64_t out = (in - 1) * stride - 2 * int64_t(pad) + int64_t(dil) * (k - 1) + out_pad + 1;
  ESM_REQUIRE(out >= 1, ErrorCode::ShapeMismatch, op, ": output ", dim_name, " would be ", out, " (input ", in,
              ", kernel ", k, ", stride ", stride, ", padding ", pad, ", dilation ", dil, ", output padding ",
              out_pad, "): padding too large");
  return out;
}

inline void conv_check_bias(const Tensor* bias, int64_t cout, const char* op) {
  if (!bias) return;
  require_f32(*bias, 1, op, "bias");
  ESM_REQUIRE(bias->dim(0) == cout, ErrorCode::ShapeMismatch, op, ": bias has shape ", bias->shape().str(),
              ", expected [", cout, "]");
}

// Geometry of a convolution with three spatial dims (d, h, w); 2-d convs
// use in[0] = out[0] = k[0] = 1, stride 1, pad 0, dilation 1 along d.
struct ConvGeom {
  int64_t n = 0, cin = 0, cout = 0, groups = 1;
  int64_t in[3] = {1, 1, 1}, out[3] = {1, 1, 1}, k[3] = {1, 1, 1};
  int64_t stride[3] = {1, 1, 1}, pad[3] = {0, 0, 0}, dil[3] = {1, 1, 1};
};

// Along one spatial dim, the kernel taps k that connect output position o
// to an in-range input position i, for every o (CSR: taps of o are
// tap[off[o] .. off[o+1])). Forward conv: i = o*stride - pad + k*dil.
// Transposed conv: o = i*stride - pad + k*dil. Building these lists once
// replaces the bounds and divisibility tests in the inner loops.
struct ConvTaps {
  std::vector<int64_t> off, k, i;
};

inline ConvTaps conv_taps(int64_t out, int64_t in, int64_t ksize, int64_t stride, int64_t pad, int64_t dil,
                          bool transposed) {
  ConvTaps t;
  t.off.reserve(static_cast<std::size_t>(out + 1));
  t.off.push_back(0);
  for (int64_t o = 0; o < out; ++o) {
    for (int64_t k = 0; k < ksize; ++k) {
      int64_t i;
      if (!transposed) {
        i = o * stride - pad + k * dil;
      } else {
        const int64_t q = o + pad - k * dil;  // = i * stride
        if (q < 0 || q % stride != 0) continue;
        i = q / stride;
      }
      if (i < 0 || i >= in) continue;
      t.k.push_back(k);
      t.i.push_back(i);
    }
    t.off.push_back(static_cast<int64_t>(t.k.size()));
  }
  return t;
}

// Reference loop for forward and transposed convolutions (the
// specification). Accumulates in double, starting from the bias, and rounds
// once to float before the activation; input positions outside x are zero.
//   forward:    x: [N, Cin, D, H, W]  w: [Cout, Cin/G, kd, kh, kw]  y: [N, Cout, OD, OH, OW]
//     y[n, co, o] = bias[co] + sum_{ci in group(co), k} x[n, ci, o*s - p + k*d] * w[co, ci - grp*Cin/G, k]
//   transposed: x: [N, Cin, D, H, W]  w: [Cin, Cout/G, kd, kh, kw]  y: [N, Cout, OD, OH, OW]
//     y[n, co, o] = bias[co] + sum_{ci in group(co), k, i: o = i*s - p + k*d} x[n, ci, i] * w[ci, co - grp*Cout/G, k]
// (o, k, i per spatial dim; group(co) = the Cin/G input channels of co's group).
inline void conv_nd_ref(const float* x, const float* w, const float* bias, float* y, const ConvGeom& g,
                        Activation act, bool transposed) {
  const int64_t cin_g = g.cin / g.groups, cout_g = g.cout / g.groups;
  const int64_t ID = g.in[0], IH = g.in[1], IW = g.in[2];
  const int64_t OD = g.out[0], OH = g.out[1], OW = g.out[2];
  const int64_t KD = g.k[0], KH = g.k[1], KW = g.k[2];
  const ConvTaps td = conv_taps(OD, ID, KD, g.stride[0], g.pad[0], g.dil[0], transposed);
  const ConvTaps th = conv_taps(OH, IH, KH, g.stride[1], g.pad[1], g.dil[1], transposed);
  const ConvTaps tw = conv_taps(OW, IW, KW, g.stride[2], g.pad[2], g.dil[2], transposed);
  const int64_t rows = g.n * g.cout * OD * OH;  // one task per output row (n, co, od, oh)
#if defined(_OPENMP)
#pragma omp parallel for schedule(static)
#endif
  for (int64_t r = 0; r < rows; ++r) {
    const int64_t oh = r % OH;
    const int64_t od = (r / OH) % OD;
    const int64_t co = (r / (OH * OD)) % g.cout;
    const int64_t n = r / (OH * OD * g.cout);
    const int64_t grp = co / cout_g, cog = co % cout_g;
    float* yrow = y + r * OW;
    for (int64_t ow = 0; ow < OW; ++ow) {
      double acc = bias ? double(bias[co]) : 0.0;
      for (int64_t cig = 0; cig < cin_g; ++cig) {
        const int64_t ci = grp * cin_g + cig;
        const float* xc = x + (n * g.cin + ci) * ID * IH * IW;
        const float* wc = w + (transposed ? ci * cout_g + cog : co * cin_g + cig) * KD * KH * KW;
        for (int64_t a = td.off[od]; a < td.off[od + 1]; ++a)
          for (int64_t b = th.off[oh]; b < th.off[oh + 1]; ++b)
            for (int64_t c = tw.off[ow]; c < tw.off[ow + 1]; ++c)
              acc += double(xc[(td.i[a] * IH + th.i[b]) * IW + tw.i[c]]) *
                     double(wc[(td.k[a] * KH + th.k[b]) * KW + tw.k[c]]);
      }
      yrow[ow] = apply_activation(act, static_cast<float>(acc));
    }
  }
}

// The geometry of a 2-d conv or transposed conv (P: Conv2dParams or ConvTranspose2dParams):
// x: [N, Cin, H, W], w: [., ., KH, KW], out: [N, Cout, OH, OW] (the op's output shape).
template <class P>
inline ConvGeom conv2d_geom(const Shape& x, const Shape& w, const Shape& out, const P& p) {
  ConvGeom g;
  g.n = x[0], g.cin = x[1], g.cout = out[1], g.groups = p.groups;
  g.in[1] = x[2], g.in[2] = x[3];
  g.out[1] = out[2], g.out[2] = out[3];
  g.k[1] = w[2], g.k[2] = w[3];
  g.stride[1] = p.stride_h, g.stride[2] = p.stride_w;
  g.pad[1] = p.pad_h, g.pad[2] = p.pad_w;
  g.dil[1] = p.dilation_h, g.dil[2] = p.dilation_w;
  return g;
}
// The same in 3-d (P: Conv3dParams or ConvTranspose3dParams; here, beside ConvGeom, for all four convs):
// x: [N, Cin, D, H, W], w: [., ., KD, KH, KW], out: [N, Cout, OD, OH, OW].
template <class P>
inline ConvGeom conv3d_geom(const Shape& x, const Shape& w, const Shape& out, const P& p) {
  ConvGeom g;
  g.n = x[0], g.cin = x[1], g.cout = out[1], g.groups = p.groups;
  g.in[0] = x[2], g.in[1] = x[3], g.in[2] = x[4];
  g.out[0] = out[2], g.out[1] = out[3], g.out[2] = out[4];
  g.k[0] = w[2], g.k[1] = w[3], g.k[2] = w[4];
  g.stride[0] = p.stride_d, g.stride[1] = p.stride_h, g.stride[2] = p.stride_w;
  g.pad[0] = p.pad_d, g.pad[1] = p.pad_h, g.pad[2] = p.pad_w;
  g.dil[0] = p.dilation_d, g.dil[1] = p.dilation_h, g.dil[2] = p.dilation_w;
  return g;
}

}  // namespace detail

// Output shape; throws esm::Error naming the offending parameter.
// x: [N, Cin, H, W]   w: [Cout, Cin/groups, kh, kw]   ->   [N, Cout, OH, OW]
inline Shape conv2d_output_shape(const Shape& x, const Shape& w, const Conv2dParams& p) {
  const char* op = "conv2d";
  detail::conv_require_positive(p.stride_h, op, "stride_h");
  detail::conv_require_positive(p.stride_w, op, "stride_w");
  detail::conv_require_nonneg(p.pad_h, op, "pad_h");
  detail::conv_require_nonneg(p.pad_w, op, "pad_w");
  detail::conv_require_positive(p.dilation_h, op, "dilation_h");
  detail::conv_require_positive(p.dilation_w, op, "dilation_w");
  detail::conv_require_positive(p.groups, op, "groups");
  ESM_REQUIRE(x.rank() == 4, ErrorCode::ShapeMismatch, op, ": input x must be [N, Cin, H, W], got ", x.str());
  ESM_REQUIRE(w.rank() == 4, ErrorCode::ShapeMismatch, op, ": weight must be [Cout, Cin/groups, kh, kw], got ",
              w.str());
  ESM_REQUIRE(w[0] >= 1 && w[1] >= 1 && w[2] >= 1 && w[3] >= 1, ErrorCode::ShapeMismatch, op,
              ": weight has an empty dimension: ", w.str());
  ESM_REQUIRE(x[1] % p.groups == 0, ErrorCode::InvalidArgument, op, ": input channels (", x[1],
              ") not divisible by groups (", p.groups, ")");
  ESM_REQUIRE(w[0] % p.groups == 0, ErrorCode::InvalidArgument, op, ": output channels (weight dim 0 = ", w[0],
              ") not divisible by groups (", p.groups, ")");
  ESM_REQUIRE(w[1] * p.groups == x[1], ErrorCode::ShapeMismatch, op, ": weight ", w.str(), " expects ",
              w[1] * p.groups, " input channels (weight dim 1 x groups ", p.groups, "), input x ", x.str(),
              " has ", x[1]);
  const int64_t oh = detail::conv_out_dim(x[2], w[2], p.stride_h, p.pad_h, p.dilation_h, op, "height");
  const int64_t ow = detail::conv_out_dim(x[3], w[3], p.stride_w, p.pad_w, p.dilation_w, op, "width");
  return Shape{x[0], w[0], oh, ow};
}

// Reference path (the specification). `y` must be preallocated with
// conv2d_output_shape and must not alias x, w or bias.
// x: [N, Cin, H, W]   w: [Cout, Cin/groups, kh, kw]   bias: [Cout] or nullptr   y: [N, Cout, OH, OW]
inline void conv2d_ref(const Tensor& x, const Tensor& w, const Tensor* bias, Tensor& y, const Conv2dParams& p) {
  const char* op = "conv2d";
  require_f32(x, 4, op, "x");
  require_f32(w, 4, op, "weight");
  const Shape out = conv2d_output_shape(x.shape(), w.shape(), p);
  detail::conv_check_bias(bias, w.dim(0), op);
  require_out(y, out, op);
  const detail::ConvGeom g = detail::conv2d_geom(x.shape(), w.shape(), out, p);
  if (y.numel() == 0) return;
  detail::conv_nd_ref(x.data<float>(), w.data<float>(), bias ? bias->data<float>() : nullptr, y.data<float>(), g,
                      p.act, /*transposed=*/false);
}

inline Tensor conv2d_ref(const Tensor& x, const Tensor& w, const Tensor* bias, const Conv2dParams& p) {
  Tensor y = Tensor::zeros(conv2d_output_shape(x.shape(), w.shape(), p));
  conv2d_ref(x, w, bias, y, p);
  return y;
}

namespace detail {
// Defined in esm/ops/dispatch.h (included by esm.h after the conv headers).
inline void conv2d_dispatch(const Tensor& x, const Tensor& w, const Tensor* bias, Tensor& y, const Conv2dParams& p);
}  // namespace detail

// Dispatch entry point: the fastest path supporting the parameters, or the
// one the path policy forces (esm/ops/dispatch.h). Same checks as conv2d_ref.
inline void conv2d(const Tensor& x, const Tensor& w, const Tensor* bias, Tensor& y, const Conv2dParams& p) {
  detail::conv2d_dispatch(x, w, bias, y, p);
}

inline Tensor conv2d(const Tensor& x, const Tensor& w, const Tensor* bias, const Conv2dParams& p) {
  Tensor y = Tensor::zeros(conv2d_output_shape(x.shape(), w.shape(), p));
  conv2d(x, w, bias, y, p);
  return y;
}

}  // namespace ops
}  // namespace esm
