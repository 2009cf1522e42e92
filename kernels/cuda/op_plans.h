// esm CUDA backend: one-op plans, for testing each kernel family against
// the CPU reference ops on the host (host::HostRunner) and on a device
// (DeviceRunner), with the same inputs.
//
//   OpCase c = op_plans::conv(x, w, &b, plan::conv_params(p2), algo, DT::F32);
//   Tensor y = op_plans::run(c, runner_factory);
#pragma once

#include <utility>
#include <vector>

#include "plan.h"

namespace esm {
namespace cuda {
namespace op_plans {

using plan::Builder;
using plan::DT;
using plan::TRef;

struct OpCase {
  plan::Plan plan;
  plan::WeightBlob wb;
  std::vector<std::pair<TRef, Tensor>> inputs;                 // float tensors
  std::vector<std::pair<TRef, std::vector<uint8_t>>> byte_inputs;  // uint8 inputs
  TRef out;
  std::string algo_name;
};

// Runs a case with any runner (HostRunner, DeviceRunner): R(plan, weights).
template <class Runner>
inline Tensor run(const OpCase& c) {
  Runner r(c.plan, c.wb.data());
  for (auto& in : c.inputs) r.upload(in.first, in.second);
  for (auto& in : c.byte_inputs) r.upload_bytes(in.first, in.second.data(), in.second.size());
  r.run();
  return r.download(c.out);
}

inline TRef input(OpCase& c, Builder& b, const Tensor& t, DT dt) {
  TRef r = b.alloc(t.shape(), dt, "input");
  b.pin(r);
  c.inputs.emplace_back(r, t);
  return r;
}

inline void finish(OpCase& c, Builder& b, const TRef& out) {
  b.pin(out);
  c.out = out;
  c.plan.finalize();
  c.plan.validate();
}

// Any conv: y = act(conv(x, w) + bias) [+ res], x scaled by `scale` [N, Cin] when given.
inline OpCase conv(const Tensor& x, const Tensor& w, const Tensor* bias, const plan::ConvParamsAny& a, int algo,
                   DT dt, const Tensor* res = nullptr, const Tensor* scale = nullptr) {
  OpCase c;
  Builder b(c.plan, dt);
  const plan::DConv L = plan::make_dconv("conv", a, w, bias, c.wb, algo);
  c.algo_name = L.algo == dev::kAlgoDirect ? "direct" : L.algo == dev::kAlgoG64 ? "gemm64" : L.algo == dev::kAlgoG32 ? "gemm32" : L.algo == dev::kAlgoG16 ? "gemm16" : "gemm8";
  const TRef xr = input(c, b, x, dt);
  TRef rr, sr;
  if (res) rr = input(c, b, *res, dt);
  if (scale) sr = input(c, b, *scale, DT::F32);
  // Outputs beyond the real ones catch no overrun by themselves; guards do.
  finish(c, b, b.conv(L, xr, rr, sr));
  return c;
}

inline OpCase binary(const Tensor& a, const Tensor& bt, int op, DT dt) {
  OpCase c;
  Builder b(c.plan, dt);
  const TRef ar = input(c, b, a, dt), br = input(c, b, bt, dt);
  finish(c, b, b.binary(ar, br, op));
  return c;
}

// y += x (in place), x broadcast.
inline OpCase add_inplace(const Tensor& y, const Tensor& x, DT dt) {
  OpCase c;
  Builder b(c.plan, dt);
  const TRef yr = input(c, b, y, dt), xr = input(c, b, x, dt);
  b.add_into(yr, xr);
  finish(c, b, yr);
  return c;
}

inline OpCase scale(const Tensor& x, float s, DT dt) {
  OpCase c;
  Builder b(c.plan, dt);
  finish(c, b, b.scale(input(c, b, x, dt), s));
  return c;
}

inline OpCase activation(const Tensor& x, Activation a, DT dt) {
  OpCase c;
  Builder b(c.plan, dt);
  finish(c, b, b.activation(input(c, b, x, dt), a, false));
  return c;
}

inline OpCase convert_roundtrip(const Tensor& x) {
  OpCase c;
  Builder b(c.plan, DT::F16);
  const TRef xr = input(c, b, x, DT::F32);
  finish(c, b, b.to_f32(b.to_act(xr)));
  return c;
}

inline OpCase layernorm(const Tensor& x, const Tensor& w, float eps, DT dt) {
  OpCase c;
  Builder b(c.plan, dt);
  const int64_t wo = c.wb.add(w);
  finish(c, b, b.layernorm(input(c, b, x, dt), wo, eps));
  return c;
}

inline OpCase pixel_shuffle(const Tensor& x, int r, Activation a, DT dt) {
  OpCase c;
  Builder b(c.plan, dt);
  finish(c, b, b.pixel_shuffle(input(c, b, x, dt), r, a));
  return c;
}

inline OpCase channel_shuffle(const Tensor& x, int g, DT dt) {
  OpCase c;
  Builder b(c.plan, dt);
  finish(c, b, b.channel_shuffle(input(c, b, x, dt), g));
  return c;
}

// scale_factor > 0: resize_scale's rule, else the size rule.
inline OpCase resize(const Tensor& x, int64_t oh, int64_t ow, ops::ResizeMode m, double scale_factor, DT dt) {
  OpCase c;
  Builder b(c.plan, dt);
  finish(c, b, b.resize(input(c, b, x, dt), oh, ow, m, scale_factor, scale_factor));
  return c;
}

inline OpCase concat(const std::vector<Tensor>& xs, int dim, DT dt) {
  OpCase c;
  Builder b(c.plan, dt);
  std::vector<TRef> rs;
  for (auto& x : xs) rs.push_back(input(c, b, x, dt));
  finish(c, b, b.concat(rs, dim));
  return c;
}

inline OpCase crop(const Tensor& x, const Shape& extent, const std::vector<int64_t>& start, DT dt) {
  OpCase c;
  Builder b(c.plan, dt);
  finish(c, b, b.crop(input(c, b, x, dt), extent, start));
  return c;
}

inline OpCase pad2d(const Tensor& x, const ops::Pad2dParams& p, DT dt) {
  OpCase c;
  Builder b(c.plan, dt);
  finish(c, b, b.pad2d(input(c, b, x, dt), p));
  return c;
}

// The whole squeeze_excite op: gate, then y = x * gate.
inline OpCase squeeze_excite(const Tensor& x, const Tensor& wr, const Tensor* br, const Tensor& we, const Tensor* be,
                             const ops::SqueezeExciteParams& sp, DT dt) {
  OpCase c;
  Builder b(c.plan, dt);
  const int64_t wro = c.wb.add(wr), weo = c.wb.add(we);
  const int64_t bro = br ? c.wb.add(*br) : -1, beo = be ? c.wb.add(*be) : -1;
  const TRef xr = input(c, b, x, dt);
  const TRef gate = b.se_gate(xr, static_cast<int>(wr.dim(0)), wro, bro, weo, beo, sp.act, sp.gate);
  finish(c, b, b.se_scale(xr, gate));
  return c;
}

inline OpCase gwc(const Tensor& fl, const Tensor& fr, int64_t D, int groups, DT dt) {
  OpCase c;
  Builder b(c.plan, dt);
  const TRef l = input(c, b, fl, dt), r = input(c, b, fr, dt);
  finish(c, b, b.gwc_volume(l, r, D, groups));
  return c;
}

inline OpCase norm_corr(const Tensor& fl, const Tensor& fr, int64_t D, float eps, DT dt) {
  OpCase c;
  Builder b(c.plan, dt);
  const TRef l = input(c, b, fl, dt), r = input(c, b, fr, dt);
  finish(c, b, b.norm_corr_volume(l, r, D, eps));
  return c;
}

inline OpCase regression(const Tensor& cost, int k, DT dt) {  // k = 0: weighted
  OpCase c;
  Builder b(c.plan, dt);
  const TRef x = input(c, b, cost, dt);
  finish(c, b, k == 0 ? b.regression_weighted(x) : b.regression_topk(x, k));
  return c;
}

// One 8-bit HWC image into a [1, 3, Hp, Wp] normalised, top/right padded tensor.
inline OpCase normalize(const Image& img, int64_t Hp, int64_t Wp, DT dt) {
  OpCase c;
  Builder b(c.plan, dt);
  const TRef ir = b.alloc(Shape{static_cast<int64_t>(img.pixels.size())}, DT::U8, "image");
  b.pin(ir);
  c.byte_inputs.emplace_back(ir, img.pixels);
  const TRef y = b.act(Shape{1, 3, Hp, Wp}, "normalized");
  b.normalize_image(ir, img.height, img.width, img.channels, y, 0);
  finish(c, b, y);
  return c;
}

}  // namespace op_plans
}  // namespace cuda
}  // namespace esm
