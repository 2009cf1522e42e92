// esm op: a 3x3 stride-1 conv2d and the 1x1 conv2d after it in one call,
// fused (ops/simd/winograd.h, WinogradPointwise) when the dispatcher allows.
//
//   y = act_a(conv2d(x, w_a, a) + b_a)    x: [N, Cin, H, W] -> y: [N, C, OH, OW]
//   z = act_b(conv2d(y, w_b, b) + b_b)                      -> z: [N, Cout, OH + 2 pad_b, OW + 2 pad_b]
//
// w_a: [C, Cin, 3, 3] (stride 1, dilation 1, groups 1, any padding),
// w_b: [Cout, C, 1, 1] (stride 1, dilation 1, groups 1, padding pad_b on
// both axes). Fused, y is never written whole: each thread keeps one tile
// row of it (2 rows of C x OW floats) and runs the 1x1 conv on it at once.
// ESM's dm*.2 + dm*.3 at L's 1/2 resolution: y is 32 x 190 x 622 floats
// (15 MB) at KITTI size; its 1x1 conv alone was memory-bound (23-44% of the
// FMA peak in bench-layers, bench/RESULTS.md).
//
// The model calls conv3x3_conv1x1_fusable() first and runs the two convs
// on their own when it says no: with fusion off (ops::set_fusion,
// ESM_FUSION=0) or Winograd off, under PathPolicy::ForceReference (the
// scalar specification), when the 3x3 conv would not run by Winograd, when
// either conv would run in bf16, and for small intermediates (those stay in
// cache anyway). The fused result is bit-identical to the two fast paths
// run one after the other (tests/test_fused_ir.cpp), so the golden
// tolerances do not change.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/conv_pair.h directly"
#endif

#include <chrono>
#include <cstdint>
#include <initializer_list>

namespace esm {
namespace ops {

// Intermediates (C * OH * OW floats) below this run unfused: 1 Mi floats
// (4 MB, twice the L2 per core of the machine in bench/RESULTS.md).
constexpr int64_t kFusedConvPairMinFloats = int64_t(1) << 20;

namespace detail {

// The two convs' geometries, or false when the pair is not one that the
// fused kernel computes (shapes are not checked beyond what it needs).
inline bool conv_pair_geoms(const Shape& x, const Shape& w_a, const Conv2dParams& a, const Shape& w_b,
                            const Conv2dParams& b, ConvGeom& ga, ConvGeom& gb) {
  if (x.rank() != 4 || w_a.rank() != 4 || w_b.rank() != 4) return false;
  if (w_a[1] != x[1] || w_a[2] != 3 || w_a[3] != 3 || a.groups != 1) return false;
  if (a.stride_h != 1 || a.stride_w != 1 || a.dilation_h != 1 || a.dilation_w != 1) return false;
  if (w_b[1] != w_a[0] || w_b[2] != 1 || w_b[3] != 1 || b.groups != 1) return false;
  if (b.stride_h != 1 || b.stride_w != 1 || b.dilation_h != 1 || b.dilation_w != 1) return false;
  if (b.pad_h != b.pad_w || b.pad_h < 0 || a.pad_h < 0 || a.pad_w < 0) return false;
  const int64_t OH = x[2] + 2 * int64_t(a.pad_h) - 2, OW = x[3] + 2 * int64_t(a.pad_w) - 2;
  if (OH < 1 || OW < 1) return false;
  const Shape y{x[0], w_a[0], OH, OW};
  ga = conv2d_geom(x, w_a, y, a);
  gb = conv2d_geom(y, w_b, Shape{x[0], w_b[0], OH + 2 * int64_t(b.pad_h), OW + 2 * int64_t(b.pad_w)}, b);
  return true;
}

}  // namespace detail

// Whether fused_conv3x3_conv1x1 runs fused for these shapes and parameters
// now (see the header). x: [N, Cin, H, W], w_a: [C, Cin, 3, 3], w_b: [Cout, C, 1, 1].
inline bool conv3x3_conv1x1_fusable(const Shape& x, const Shape& w_a, const Conv2dParams& a, const Shape& w_b,
                                    const Conv2dParams& b) {
  if (path_policy() == PathPolicy::ForceReference || !fusion_enabled()) return false;
  detail::ConvGeom ga, gb;
  if (!detail::conv_pair_geoms(x, w_a, a, w_b, b, ga, gb)) return false;
  if (ga.cout * ga.out[1] * ga.out[2] < kFusedConvPairMinFloats) return false;
  const ConvPath pa = fast_conv_path(ConvOp::Conv2d, ga), pb = fast_conv_path(ConvOp::Conv2d, gb);
  if (pa != ConvPath::Winograd || pb != ConvPath::Pointwise) return false;  // (Winograd off: Gemm)
  return !conv_runs_bf16(ConvOp::Conv2d, pa, ga) && !conv_runs_bf16(ConvOp::Conv2d, pb, gb);
}

// z = act_b(conv1x1(act_a(conv3x3(x) + b_a)) + b_b) by the fused kernel;
// z preallocated with its shape (see the header), not overlapping x or the
// weights (z == x, possible when the shapes agree, is refused), biases
// [C] / [Cout] or null. Throws esm::Error on bad shapes, and ErrorCode::Unsupported for a
// pair the fused kernel does not compute (conv3x3_conv1x1_fusable's
// geometry test). It does not consult the policy: callers ask
// conv3x3_conv1x1_fusable first.
inline void fused_conv3x3_conv1x1(const Tensor& x, const Tensor& w_a, const Tensor* b_a, const Conv2dParams& a,
                                  const Tensor& w_b, const Tensor* b_b, const Conv2dParams& b, Tensor& z) {
  const char* op = "fused_conv3x3_conv1x1";
  require_f32(x, 4, op, "x");
  require_f32(w_a, 4, op, "w_a");
  require_f32(w_b, 4, op, "w_b");
  // The shapes as the two convs would check them, then the pair's own limits.
  const Shape ys = conv2d_output_shape(x.shape(), w_a.shape(), a);
  const Shape zs = conv2d_output_shape(ys, w_b.shape(), b);
  detail::ConvGeom ga, gb;
  ESM_REQUIRE(detail::conv_pair_geoms(x.shape(), w_a.shape(), a, w_b.shape(), b, ga, gb), ErrorCode::Unsupported, op, ": w_a ", w_a.shape().str(), " and w_b ", w_b.shape().str(),
              " are not a 3x3 stride-1 conv and a 1x1 stride-1 conv (groups 1, dilation 1, equal padding of the 1x1)");
  detail::conv_check_bias(b_a, w_a.dim(0), op);
  detail::conv_check_bias(b_b, w_b.dim(0), op);
  require_out(z, zs, op);
  for (const Tensor* t : {&x, &w_a, &w_b})
    ESM_REQUIRE(t->data<float>() != z.data<float>() || z.numel() == 0, ErrorCode::InvalidArgument, op,
                ": z must not alias its inputs (the 3x3 conv reads x while the 1x1 conv writes z)");
  const ConvTraceFn trace = detail::dispatch_state().trace.load();
  std::chrono::steady_clock::time_point t0;
  if (trace) t0 = std::chrono::steady_clock::now();
  simd::WinogradPointwise post;
  post.w = w_b.data<float>();
  post.bias = b_b ? b_b->data<float>() : nullptr;
  post.act = b.act;
  post.cout = w_b.dim(0);
  post.pad = b.pad_h;
  post.z = z.data<float>();
  if (z.numel() > 0)
    simd::conv_winograd(x.data<float>(), w_a.data<float>(), b_a ? b_a->data<float>() : nullptr, nullptr, ga, a.act,
                        &post);
  detail::thread_last_paths()[int(ConvOp::Conv2d)] = ConvPath::FusedWinogradPw;
  detail::dispatch_state().counts[int(ConvOp::Conv2d)][int(ConvPath::FusedWinogradPw)].fetch_add(
      1, std::memory_order_relaxed);
  if (trace) {  // one call: the 3x3 conv's x and weight, the 1x1 conv's output, both convs' MACs
    ConvCallInfo info;
    info.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    info.op = ConvOp::Conv2d;
    info.path = ConvPath::FusedWinogradPw;
    info.x = x.shape();
    info.w = w_a.shape();
    info.y = zs;
    info.pad[1] = a.pad_h, info.pad[2] = a.pad_w;
    info.act = b.act;
    info.has_bias = b_a != nullptr;
    info.macs = detail::conv_macs(ConvOp::Conv2d, ga) + detail::conv_macs(ConvOp::Conv2d, gb);
    trace(detail::dispatch_state().trace_user.load(), info);
  }
}

}  // namespace ops
}  // namespace esm
