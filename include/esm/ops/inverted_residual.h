// esm op: an inverted-residual block's convolutions in one call, fused
// (ops/simd/fused_ir.h) when the dispatcher allows it.
//
//   h   = act_expand(conv1x1(x, w_expand) + b_expand)        x: [1, Cin, H, W] -> [1, Cmid, H, W]
//   y   = act_dw(depthwise kxk(h, w_dw, stride, pad) + b_dw)                   -> [1, Cmid, OH, OW]
//   out = y                                   (no projection), or
//   out = act_project(conv1x1(y, w_project) + b_project) (+ residual)         -> [1, Cout, OH, OW]
//
// w_expand: [Cmid, Cin, 1, 1], w_dw: [Cmid, 1, k, k], w_project: [Cout, Cmid, 1, 1].
//
// The model calls inverted_residual_fusable() first and runs the separate
// convs when it says no: with fusion off (ops::set_fusion, ESM_FUSION=0),
// under PathPolicy::ForceReference (the scalar specification), for batches
// > 1, when a 1x1 conv would run in bf16 under Precision::BF16 with AMX or a
// forced kernel (bf16_pointwise_unfuses), and for small expanded tensors
// (those stay in cache anyway; the bound is lower on one thread, see
// kFusedIRMinFloatsOneThread). The fused result is bit-identical to the
// separate fast paths (tests/test_fused_ir.cpp), so the golden tolerances do
// not change.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/inverted_residual.h directly"
#endif

#include <chrono>
#include <cstdint>

namespace esm {
namespace ops {

struct FusedIRParams {
  Activation act_expand = Activation::None;
  int64_t kernel = 3, stride = 1, pad = 1;  // depthwise (square, dilation 1)
  Activation act_dw = Activation::None;
  Activation act_project = Activation::None;  // used when w_project is given
};

// Expanded tensors (Cmid * H * W floats) below this run unfused on a team
// of threads, and on one thread where a 1x1 conv of the block would run in
// bf16 on its own: 2 Mi floats (8 MB, twice the L2 of the machines in
// bench/RESULTS.md; otherwise on one thread see kFusedIRMinFloatsOneThread).
// Smaller ones stay in cache between the separate convs, and there fusing measured
// slower in the whole model (S's 1/16-resolution blocks, 0.7-1.1 M floats:
// 4.3-9.8 ms fused against 4.0-5.9 ms separate). Without the projection (SE blocks: the squeeze needs the whole
// depthwise output first) only the expanded tensor is saved, and fusing
// measured a gain only for the largest ones (16 MiB and up; M/L's
// block1.0.0 at KITTI size is 46 MB).
constexpr int64_t kFusedIRMinFloats = int64_t(1) << 21;
constexpr int64_t kFusedIRMinFloatsNoProjection = int64_t(1) << 22;
// On one thread (threads = 1, or inside a parallel region: the stereo
// pair's two images run one per thread) fusing with a projection pays from
// 1.25 Mi floats. Same-process A/B on the Zen 5 of bench/RESULTS.md
// (2026-12-25; 2 MiB L2, 32 MiB L3), fused / separate, median of 21
// alternating calls: S's 192 x 48 x 156 blocks (block2.0.1/2.0.2, stride 1;
// block3.0.0, stride 2) 0.81-0.93 on one thread, 0.91-1.10 on two; the
// 1/16 and 1/32 blocks (0.45-1.08 M floats) 1.06-1.18 on one thread and
// 1.04-1.32 on two, so those stay separate. Not where one of the block's
// 1x1 convs would run in bf16 on its own (Precision::BF16): see below.
constexpr int64_t kFusedIRMinFloatsOneThread = int64_t(5) << 18;

// Whether fused_inverted_residual runs fused for an input x: [N, Cin, H, W]
// expanded to `mid` channels (projection to `cout` channels, 0: none).
inline bool inverted_residual_fusable(const Shape& x, int64_t mid, int64_t cout) {
  if (path_policy() == PathPolicy::ForceReference || !fusion_enabled()) return false;
  if (x.rank() != 4 || x[0] != 1) return false;
  // The one-thread bound only where the block's 1x1 convs run in float32
  // when separate too: otherwise a paired run (one thread per image) would
  // compute them fused in float32 and an unpaired one separately in bf16,
  // and the two must give the same bits (api.h, Model::set_pair_parallel).
  const bool one_thread = simd::detail::on_one_thread() && !bf16_pointwise_runs(x[1], mid) &&
                          (cout == 0 || !bf16_pointwise_runs(mid, cout));
  const int64_t min_floats = cout == 0    ? kFusedIRMinFloatsNoProjection
                             : one_thread ? kFusedIRMinFloatsOneThread
                                          : kFusedIRMinFloats;
  if (mid * x[2] * x[3] < min_floats) return false;
  if (bf16_pointwise_unfuses(x[1], mid) || (cout > 0 && bf16_pointwise_unfuses(mid, cout)))
    return false;  // that 1x1 conv runs in bf16 unfused
  return true;
}

// The fused block (see the header). `out` preallocated: [1, Cmid, OH, OW]
// without w_project, [1, Cout, OH, OW] with it; `residual` (projection only)
// has out's shape and must not alias it. Throws esm::Error on bad shapes.
namespace detail {

// Both fused blocks: w_expand null is the depthwise-separable one (h = x).
inline void fused_block(const char* op, const Tensor& x, const Tensor* w_expand, const Tensor* b_expand,
                        const Tensor& w_dw, const Tensor* b_dw, const Tensor* w_project, const Tensor* b_project,
                        const Tensor* residual, Tensor& out, const FusedIRParams& p) {
  require_f32(x, 4, op, "x");
  if (w_expand) require_f32(*w_expand, 4, op, "w_expand");
  require_f32(w_dw, 4, op, "w_dw");
  ESM_REQUIRE(x.dim(0) == 1, ErrorCode::ShapeMismatch, op, ": batch must be 1, got x ", x.shape().str());
  const int64_t cin = x.dim(1), H = x.dim(2), W = x.dim(3), mid = w_expand ? w_expand->dim(0) : cin;
  if (w_expand)
    ESM_REQUIRE(w_expand->shape() == Shape({mid, cin, 1, 1}), ErrorCode::ShapeMismatch, op, ": w_expand has shape ",
                w_expand->shape().str(), ", expected [", mid, ", ", cin, ", 1, 1]");
  else
    ESM_REQUIRE(b_expand == nullptr, ErrorCode::InvalidArgument, op, ": an expansion bias needs w_expand");
  ESM_REQUIRE(p.kernel >= 1 && p.kernel <= 7 && p.stride >= 1 && p.pad >= 0, ErrorCode::InvalidArgument, op,
              ": depthwise kernel ", p.kernel, " stride ", p.stride, " pad ", p.pad, " unsupported (kernel 1..7)");
  ESM_REQUIRE(w_dw.shape() == Shape({mid, 1, p.kernel, p.kernel}), ErrorCode::ShapeMismatch, op, ": w_dw has shape ",
              w_dw.shape().str(), ", expected [", mid, ", 1, ", p.kernel, ", ", p.kernel, "]");
  detail::conv_check_bias(b_expand, mid, op);
  detail::conv_check_bias(b_dw, mid, op);
  const int64_t OH = (H + 2 * p.pad - p.kernel) / p.stride + 1, OW = (W + 2 * p.pad - p.kernel) / p.stride + 1;
  ESM_REQUIRE(H + 2 * p.pad >= p.kernel && W + 2 * p.pad >= p.kernel, ErrorCode::ShapeMismatch, op, ": input ",
              x.shape().str(), " is smaller than the depthwise kernel ", p.kernel, " with padding ", p.pad);
  int64_t cout = mid;
  if (w_project) {
    require_f32(*w_project, 4, op, "w_project");
    cout = w_project->dim(0);
    ESM_REQUIRE(w_project->shape() == Shape({cout, mid, 1, 1}), ErrorCode::ShapeMismatch, op,
                ": w_project has shape ", w_project->shape().str(), ", expected [", cout, ", ", mid, ", 1, 1]");
    detail::conv_check_bias(b_project, cout, op);
  } else {
    ESM_REQUIRE(!residual && !b_project, ErrorCode::InvalidArgument, op,
                ": a residual or projection bias needs w_project");
  }
  const Shape oshape{1, cout, OH, OW};
  require_out(out, oshape, op);
  if (residual) {
    require_out(*residual, oshape, op);
    ESM_REQUIRE(residual->data<float>() != out.data<float>(), ErrorCode::InvalidArgument, op,
                ": residual must not alias out");
  }
  const ConvTraceFn trace = detail::dispatch_state().trace.load();
  std::chrono::steady_clock::time_point t0;
  if (trace) t0 = std::chrono::steady_clock::now();
  simd::PwDwGeom g;
  g.cin = cin, g.mid = mid, g.H = H, g.W = W;
  g.k = p.kernel, g.stride = p.stride, g.pad = p.pad;
  g.OH = OH, g.OW = OW;
  simd::PwProjection pj;
  if (w_project) {
    pj.w = w_project->data<float>();
    pj.bias = b_project ? b_project->data<float>() : nullptr;
    pj.act = p.act_project;
    pj.cout = cout;
    pj.residual = residual ? residual->data<float>() : nullptr;
    pj.z = out.data<float>();
  }
  simd::pw_dw_fused(x.data<float>(), w_expand ? w_expand->data<float>() : nullptr,
                    b_expand ? b_expand->data<float>() : nullptr,
                    p.act_expand, w_dw.data<float>(), b_dw ? b_dw->data<float>() : nullptr, p.act_dw,
                    w_project ? nullptr : out.data<float>(), g, w_project ? &pj : nullptr);
  detail::thread_last_paths()[int(ConvOp::Conv2d)] = ConvPath::FusedPwDw;
  detail::dispatch_state().counts[int(ConvOp::Conv2d)][int(ConvPath::FusedPwDw)].fetch_add(1,
                                                                                          std::memory_order_relaxed);
  if (trace) {  // one call: the expansion's x and weight, the block's output, all three convs' MACs
    ConvCallInfo info;
    info.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    info.op = ConvOp::Conv2d;
    info.path = ConvPath::FusedPwDw;
    info.x = x.shape();
    info.w = w_expand ? w_expand->shape() : w_dw.shape();
    info.y = oshape;
    info.stride[1] = info.stride[2] = int(p.stride);
    info.pad[1] = info.pad[2] = int(p.pad);
    info.act = w_project ? p.act_project : p.act_dw;
    info.has_bias = b_expand != nullptr;
    info.macs = (w_expand ? mid * H * W * cin : 0) + mid * OH * OW * p.kernel * p.kernel +
                (w_project ? cout * OH * OW * mid : 0);
    trace(detail::dispatch_state().trace_user.load(), info);
  }
}

}  // namespace detail

inline void fused_inverted_residual(const Tensor& x, const Tensor& w_expand, const Tensor* b_expand,
                                    const Tensor& w_dw, const Tensor* b_dw, const Tensor* w_project,
                                    const Tensor* b_project, const Tensor* residual, Tensor& out,
                                    const FusedIRParams& p) {
  detail::fused_block("fused_inverted_residual", x, &w_expand, b_expand, w_dw, b_dw, w_project, b_project, residual,
                      out, p);
}

// A depthwise-separable block fused the same way: z = act_c(pw_c(act_b(dw(x))))
// (+ residual), x: [1, C, H, W], w_dw [C, 1, k, k], w_project [Cout, C, 1, 1];
// p.act_expand is unused. The depthwise output (MobileNetV2's block0 at 1/2:
// 32 x 192 x 624 floats at KITTI size, 15 MB) is never whole.
inline void fused_depthwise_separable(const Tensor& x, const Tensor& w_dw, const Tensor* b_dw,
                                      const Tensor& w_project, const Tensor* b_project, const Tensor* residual,
                                      Tensor& out, const FusedIRParams& p) {
  detail::fused_block("fused_depthwise_separable", x, nullptr, nullptr, w_dw, b_dw, &w_project, b_project, residual,
                      out, p);
}

}  // namespace ops
}  // namespace esm
