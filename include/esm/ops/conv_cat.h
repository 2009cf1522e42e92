// esm op: a 1x1 (1x1x1) conv of a channel concatenation, without making
// the concatenation.
//
//   y = act(conv(cat(xs, dim=1), w) + b)
//   xs[i]: [1, C_i, H, W] (or [1, C_i, D, H, W]), w: [Cout, sum C_i, 1, 1] (or 1, 1, 1)
//   y: [1, Cout, H, W] (or [1, Cout, D, H, W])
//
// Stride 1, no padding, groups 1, batch 1. The GEMM reads each input
// channel in place from the tensor that holds it (simd::conv_pointwise_rows),
// so the concatenation (S's refinement at 1/2: 56 x 192 x 624 floats, 27 MB
// at KITTI size; L's 96 channels there, 46 MB) is neither written nor read
// back. The result is bit-identical to conv2d / conv3d on the concatenation
// by the Pointwise path: every output is the same sum in the same order.
//
// The model calls conv1x1_of_cat_fusable() first and otherwise makes the
// concatenation and runs the conv as before: with fusion off
// (ops::set_fusion, ESM_FUSION=0), under PathPolicy::ForceReference (the
// scalar specification runs on the made concatenation), when the conv
// would run in bf16, and for shapes outside the ones above.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/conv_cat.h directly"
#endif

#include <algorithm>
#include <chrono>
#include <cstddef>
#include <cstdint>
#include <functional>
#include <string>
#include <vector>

namespace esm {
namespace ops {

struct ConvOfCatParams {
  Activation act = Activation::None;
};

namespace detail {

// Whether t's floats can be rows of the in-place GEMM: a contiguous
// float32 tensor at a float-aligned address (a borrowed buffer may be
// neither). The buffer's start is tested: a view's offset counts whole
// elements, and no misaligned float pointer is formed.
inline bool float_rows_ok(const Tensor& t) {
  return t.defined() && t.dtype() == DType::F32 && t.is_contiguous() &&
         reinterpret_cast<std::uintptr_t>(t.buffer()->data()) % alignof(float) == 0;
}

// The geometry of the conv on the concatenation, or false when xs and w are
// not parts and weights that conv1x1_of_cat computes (see the header). The
// shapes are checked only as far as that needs; conv1x1_of_cat reports what
// is wrong.
inline bool conv_cat_geom(const Tensor* xs, std::size_t n, const Shape& w, ConvGeom& g) {
  if (n == 0 || !xs[0].defined()) return false;
  const int r = xs[0].rank();
  if ((r != 4 && r != 5) || w.rank() != r || xs[0].dim(0) != 1) return false;
  int64_t c = 0;
  for (std::size_t i = 0; i < n; ++i) {
    const Tensor& x = xs[i];
    if (!float_rows_ok(x) || x.rank() != r) return false;
    for (int d = 0; d < r; ++d)
      if (d != 1 && x.dim(d) != xs[0].dim(d)) return false;
    c += x.dim(1);
  }
  if (w[1] != c) return false;
  for (int d = 2; d < r; ++d)
    if (w[d] != 1) return false;
  g = ConvGeom();
  g.n = 1, g.cin = c, g.cout = w[0], g.groups = 1;
  for (int d = 0; d < 3; ++d) {
    const int src = r == 5 ? 2 + d : (d == 0 ? -1 : 1 + d);
    g.in[d] = g.out[d] = src < 0 ? 1 : xs[0].dim(src);
  }
  return true;
}

inline ConvOp conv_cat_op(const Tensor* xs) { return xs[0].rank() == 5 ? ConvOp::Conv3d : ConvOp::Conv2d; }

// Whether [a, a + na) and [b, b + nb) share an element.
inline bool floats_overlap(const float* a, int64_t na, const float* b, int64_t nb) {
  if (na <= 0 || nb <= 0) return false;
  const std::less<const float*> lt;
  return lt(a, b + nb) && lt(b, a + na);
}

}  // namespace detail

// Whether conv1x1_of_cat runs now for these parts and weights (see the
// header). xs: n tensors [1, C_i, (D,) H, W]; w: [Cout, sum C_i, 1, 1(, 1)].
inline bool conv1x1_of_cat_fusable(const Tensor* xs, std::size_t n, const Shape& w) {
  if (path_policy() == PathPolicy::ForceReference || !fusion_enabled()) return false;
  detail::ConvGeom g;
  if (!detail::conv_cat_geom(xs, n, w, g)) return false;
  const ConvOp op = detail::conv_cat_op(xs);
  if (fast_conv_path(op, g) != ConvPath::Pointwise) return false;  // (1 -> 1 channel: Depthwise)
  return !conv_runs_bf16(op, ConvPath::Pointwise, g);
}

// y = act(conv1x1(cat(xs)) + bias) by the in-place GEMM, y preallocated
// [1, Cout, (D,) H, W], sharing no memory with any part, w or the bias;
// bias [Cout] or null. Parts may share memory with each other (the same
// part twice is a valid concatenation). Throws esm::Error on bad shapes or aliasing, and
// ErrorCode::Unsupported for parts the kernel does not take (batch above 1).
// It does not consult the policy: callers ask conv1x1_of_cat_fusable first.
inline void conv1x1_of_cat(const Tensor* xs, std::size_t n, const Tensor& w, const Tensor* bias, Tensor& y,
                           const ConvOfCatParams& p) {
  const char* op = "conv1x1_of_cat";
  ESM_REQUIRE(n > 0, ErrorCode::InvalidArgument, op, ": no input parts");
  const int r = xs[0].defined() ? xs[0].rank() : 0;
  ESM_REQUIRE(r == 4 || r == 5, ErrorCode::ShapeMismatch, op, ": parts must have rank 4 or 5, got ",
              xs[0].defined() ? xs[0].shape().str() : std::string("undefined"));
  Shape cat = xs[0].shape();
  int64_t c = 0;
  for (std::size_t i = 0; i < n; ++i) {
    require_f32(xs[i], r, op, "part");
    ESM_REQUIRE(detail::float_rows_ok(xs[i]), ErrorCode::InvalidArgument, op, ": part ", i,
                " is not at a float-aligned address");
    for (int d = 0; d < r; ++d)
      ESM_REQUIRE(d == 1 || xs[i].dim(d) == cat[d], ErrorCode::ShapeMismatch, op, ": part ", xs[i].shape().str(),
                  " does not concatenate with ", cat.str(), " along channels");
    c += xs[i].dim(1);
  }
  cat[1] = c;
  require_f32(w, r, op, "weight");
  ESM_REQUIRE(w.dim(1) == c, ErrorCode::ShapeMismatch, op, ": weight ", w.shape().str(), " does not take the ", c,
              " channels of the parts");
  for (int d = 2; d < r; ++d)
    ESM_REQUIRE(w.dim(d) == 1, ErrorCode::Unsupported, op, ": weight ", w.shape().str(), " is not a 1x1 kernel");
  ESM_REQUIRE(cat[0] == 1, ErrorCode::Unsupported, op, ": batch ", cat[0], " (only batch 1 runs on the parts)");
  detail::conv_check_bias(bias, w.dim(0), op);
  Shape ys = cat;
  ys[1] = w.dim(0);
  require_out(y, ys, op);
  for (std::size_t i = 0; i < n; ++i)
    ESM_REQUIRE(!detail::floats_overlap(y.data<float>(), y.numel(), xs[i].data<float>(), xs[i].numel()),
                ErrorCode::InvalidArgument, op, ": the output must not share memory with part ", i);
  ESM_REQUIRE(!detail::floats_overlap(y.data<float>(), y.numel(), w.data<float>(), w.numel()),
              ErrorCode::InvalidArgument, op, ": the output must not share memory with the weight");
  ESM_REQUIRE(!bias || !detail::floats_overlap(y.data<float>(), y.numel(), bias->data<float>(), bias->numel()),
              ErrorCode::InvalidArgument, op, ": the output must not share memory with the bias");
  detail::ConvGeom g;
  ESM_CHECK(detail::conv_cat_geom(xs, n, w.shape(), g));
  const ConvOp cop = detail::conv_cat_op(xs);
  const ConvTraceFn trace = detail::dispatch_state().trace.load();
  std::chrono::steady_clock::time_point t0;
  if (trace) t0 = std::chrono::steady_clock::now();
  const int64_t P = g.in[0] * g.in[1] * g.in[2];
  if (y.numel() > 0 && c > 0) {
    // Channel k's row: its part's plane. This thread's table keeps its
    // storage, so a repeated call allocates nothing.
    thread_local std::vector<const float*> rows;
    rows.resize(static_cast<std::size_t>(c));
    std::size_t k = 0;
    for (std::size_t i = 0; i < n; ++i)
      for (int64_t ci = 0; ci < xs[i].dim(1); ++ci) rows[k++] = xs[i].data<float>() + ci * P;
    simd::conv_pointwise_rows(rows.data(), c, w.data<float>(), bias ? bias->data<float>() : nullptr, y.data<float>(),
                              g.cout, P, p.act);
  } else if (y.numel() > 0) {  // no input channels: every output is act(bias)
    for (int64_t co = 0; co < g.cout; ++co)
      std::fill(y.data<float>() + co * P, y.data<float>() + (co + 1) * P,
                apply_activation(p.act, bias ? bias->data<float>()[co] : 0.0f));
  }
  detail::thread_last_paths()[int(cop)] = ConvPath::PointwiseCat;
  detail::dispatch_state().counts[int(cop)][int(ConvPath::PointwiseCat)].fetch_add(1, std::memory_order_relaxed);
  if (trace) {
    ConvCallInfo info;
    info.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    info.op = cop;
    info.path = ConvPath::PointwiseCat;
    info.x = cat;
    info.w = w.shape();
    info.y = ys;
    info.act = p.act;
    info.has_bias = bias != nullptr;
    info.macs = detail::conv_macs(cop, g);
    trace(detail::dispatch_state().trace_user.load(), info);
  }
}

}  // namespace ops
}  // namespace esm
