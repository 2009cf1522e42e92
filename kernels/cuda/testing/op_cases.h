// esm CUDA backend, tests: every kernel family on golden and edge-case
// inputs, run through a Runner (host::HostRunner in tests/test_cuda_host.cpp,
// DeviceRunner in tests/test_cuda_device.cxx) and compared with the CPU
// reference ops (and PyTorch's goldens where they exist).
//
// Tolerances (|got - want| <= rtol |want| + atol_scale * max|want|):
//   float32 convs: rtol 1e-5, atol_scale 4e-6 x sqrt(K / 64) (K = the
//     reduction length; float32 FMA accumulation vs the double reference);
//   float32 data movement (shuffles, concat, crop, pad, resize, normalise,
//     broadcast add/mul): exact;
//   other float32 ops: rtol 1e-5, atol_scale 1e-6 (float vs double sums,
//     our exp/erfc vs libm);
//   float16 activations: inputs rounded to float16 first (the reference gets
//     the same rounded inputs), float32 arithmetic, output rounded to float16:
//     rtol 2e-3, atol_scale 2e-3.
// Include after doctest and tests/support/golden.h.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <string>
#include <vector>

#include "../op_plans.h"

namespace esm_cuda_test {

using esm::Shape;
using esm::Tensor;
namespace ops = esm::ops;
namespace cplan = esm::cuda::plan;
namespace op_plans = esm::cuda::op_plans;
namespace dev = esm::cuda::dev;
using cplan::DT;

inline double max_abs(const Tensor& t) {
  double m = 0;
  const Tensor c = t.contiguous();
  for (int64_t i = 0; i < c.numel(); ++i) m = std::max(m, double(std::fabs(c.data<float>()[i])));
  return m;
}

// Passes when |got - want| <= rtol |want| + atol_scale * max|want| (NaN never passes).
inline void check_close(const Tensor& got, const Tensor& want, double rtol, double atol_scale,
                        const std::string& what, bool verbose = false) {
  REQUIRE_MESSAGE(got.shape() == want.shape(), what, ": got ", got.shape().str(), " want ", want.shape().str());
  const double scale = std::max(max_abs(want), 1e-20);
  const double atol = atol_scale * scale;
  const Tensor g = got.contiguous(), w = want.contiguous();
  int64_t bad = 0, first = -1;
  double worst = 0;
  for (int64_t i = 0; i < g.numel(); ++i) {
    const double a = g.data<float>()[i], b = w.data<float>()[i];
    const double d = std::fabs(a - b);
    const bool ok = (std::isnan(a) && std::isnan(b)) || d <= atol + rtol * std::fabs(b);
    if (!ok) {
      if (first < 0) first = i;
      ++bad;
    }
    if (!std::isnan(d)) worst = std::max(worst, d);
    else if (!(std::isnan(a) && std::isnan(b))) worst = INFINITY;
  }
  if (verbose)
    std::printf("    %-44s max|want| %-9.3g max_abs_err %-9.3g (%.2g of scale)\n", what.c_str(), scale, worst,
                worst / scale);
  INFO(what << ": max|want| " << scale << ", max abs error " << worst << " (" << worst / scale << " of scale), bad "
            << bad << ", first bad " << first
            << (first >= 0 ? " got " + std::to_string(g.data<float>()[first]) + " want " +
                                 std::to_string(w.data<float>()[first])
                           : std::string()));
  CHECK(bad == 0);
}

// The float16 rounding of a float32 tensor (what a float16 buffer holds).
inline Tensor round_f16(const Tensor& t) {
  Tensor o = t.clone();
  for (int64_t i = 0; i < o.numel(); ++i) o.data<float>()[i] = esm::half_to_float(esm::float_to_half(o.data<float>()[i]));
  return o;
}

inline Tensor randn(const Shape& s, uint64_t seed, float scale = 1.0f) {
  Tensor t = Tensor::zeros(s);
  uint64_t z = seed * 0x9E3779B97F4A7C15ull + 12345;
  for (int64_t i = 0; i < t.numel(); ++i) {
    z = z * 6364136223846793005ull + 1442695040888963407ull;
    const double u1 = ((z >> 11) + 0.5) / 9007199254740992.0;
    z = z * 6364136223846793005ull + 1442695040888963407ull;
    const double u2 = ((z >> 11) + 0.5) / 9007199254740992.0;
    t.data<float>()[i] = scale * static_cast<float>(std::sqrt(-2.0 * std::log(u1)) * std::cos(6.283185307179586 * u2));
  }
  return t;
}

constexpr double kF16Rtol = 2e-3, kF16Atol = 2e-3;

// ---------------------------------------------------------------------------
// Convolutions.

enum class ConvFamily { C2, CT2, C3, CT3 };

struct ConvCase {
  std::string name;
  Tensor x, w, b, want;  // want: golden (float64 rounded) or empty (use the reference)
  cplan::ConvParamsAny p;
  bool has_bias = false;
};

inline Tensor conv_reference(const ConvCase& c, const Tensor& x, const Tensor& w) {
  const Tensor* b = c.has_bias ? &c.b : nullptr;
  const cplan::ConvParamsAny& a = c.p;
  switch (a.kind) {
    case esm::model::ConvKind::Conv2d: {
      ops::Conv2dParams p;
      p.stride_h = a.stride[1], p.stride_w = a.stride[2], p.pad_h = a.pad[1], p.pad_w = a.pad[2];
      p.dilation_h = a.dil[1], p.dilation_w = a.dil[2], p.groups = a.groups, p.act = a.act;
      return ops::conv2d_ref(x, w, b, p);
    }
    case esm::model::ConvKind::ConvTranspose2d: {
      ops::ConvTranspose2dParams p;
      p.stride_h = a.stride[1], p.stride_w = a.stride[2], p.pad_h = a.pad[1], p.pad_w = a.pad[2];
      p.dilation_h = a.dil[1], p.dilation_w = a.dil[2], p.output_pad_h = a.outpad[1], p.output_pad_w = a.outpad[2];
      p.groups = a.groups, p.act = a.act;
      return ops::conv_transpose2d_ref(x, w, b, p);
    }
    case esm::model::ConvKind::Conv3d: {
      ops::Conv3dParams p;
      p.stride_d = a.stride[0], p.stride_h = a.stride[1], p.stride_w = a.stride[2];
      p.pad_d = a.pad[0], p.pad_h = a.pad[1], p.pad_w = a.pad[2];
      p.dilation_d = a.dil[0], p.dilation_h = a.dil[1], p.dilation_w = a.dil[2], p.groups = a.groups, p.act = a.act;
      return ops::conv3d_ref(x, w, b, p);
    }
    case esm::model::ConvKind::ConvTranspose3d: {
      ops::ConvTranspose3dParams p;
      p.stride_d = a.stride[0], p.stride_h = a.stride[1], p.stride_w = a.stride[2];
      p.pad_d = a.pad[0], p.pad_h = a.pad[1], p.pad_w = a.pad[2];
      p.dilation_d = a.dil[0], p.dilation_h = a.dil[1], p.dilation_w = a.dil[2];
      p.output_pad_d = a.outpad[0], p.output_pad_h = a.outpad[1], p.output_pad_w = a.outpad[2];
      p.groups = a.groups, p.act = a.act;
      return ops::conv_transpose3d_ref(x, w, b, p);
    }
  }
  return Tensor();
}

// The golden cases of tests/test_ops_conv.cpp (tools/golden/gen_conv.py).
inline ConvCase golden_conv_case(const std::string& name) {
  auto G = [&](const char* what) { return esm_test::load_golden("conv/" + name + "_" + what + ".npy"); };
  const Tensor pt = G("p");
  std::vector<int> p;
  for (int64_t i = 0; i < pt.numel(); ++i) p.push_back(int(pt.data<float>()[i]));
  ConvCase c;
  c.name = name;
  c.x = G("x");
  c.w = G("w");
  c.want = G("y");
  cplan::ConvParamsAny& a = c.p;
  auto act = [](int code) { return static_cast<esm::Activation>(code); };
  if (name.rfind("c2_", 0) == 0) {
    REQUIRE(p.size() == 9);
    a.kind = esm::model::ConvKind::Conv2d;
    a.stride[1] = p[0], a.stride[2] = p[1], a.pad[1] = p[2], a.pad[2] = p[3], a.dil[1] = p[4], a.dil[2] = p[5];
    a.groups = p[6], a.act = act(p[7]), c.has_bias = p[8] != 0;
  } else if (name.rfind("ct2_", 0) == 0) {
    REQUIRE(p.size() == 11);
    a.kind = esm::model::ConvKind::ConvTranspose2d;
    a.stride[1] = p[0], a.stride[2] = p[1], a.pad[1] = p[2], a.pad[2] = p[3], a.outpad[1] = p[4], a.outpad[2] = p[5];
    a.dil[1] = p[6], a.dil[2] = p[7], a.groups = p[8], a.act = act(p[9]), c.has_bias = p[10] != 0;
  } else if (name.rfind("c3_", 0) == 0) {
    REQUIRE(p.size() == 12);
    a.kind = esm::model::ConvKind::Conv3d;
    for (int j = 0; j < 3; ++j) a.stride[j] = p[j], a.pad[j] = p[3 + j], a.dil[j] = p[6 + j];
    a.groups = p[9], a.act = act(p[10]), c.has_bias = p[11] != 0;
  } else {
    REQUIRE(name.rfind("ct3_", 0) == 0);
    REQUIRE(p.size() == 15);
    a.kind = esm::model::ConvKind::ConvTranspose3d;
    for (int j = 0; j < 3; ++j) a.stride[j] = p[j], a.pad[j] = p[3 + j], a.outpad[j] = p[6 + j], a.dil[j] = p[9 + j];
    a.groups = p[12], a.act = act(p[13]), c.has_bias = p[14] != 0;
  }
  if (c.has_bias) c.b = G("b");
  return c;
}

inline const std::vector<std::string>& golden_conv_names() {
  static const std::vector<std::string> names = {
      "c2_3x3_s1_p1", "c2_3x3_s1_p1_c64", "c2_3x3_s2_p1_odd", "c2_stem_s2", "c2_5x5_p1", "c2_1x1_p1",
      "c2_dw7x7_p3", "c2_dw3x3_s2_n2", "c2_g2_n2", "c2_g4", "c2_dil2", "c2_asym", "c2_w37_silu", "c2_valid_s3_k2",
      "c2_pad_gt_half", "c2_kernel_eq_input", "c2_1x1_head", "ct2_4x4_s2_p1", "ct2_4x4_s2_p1_n2_gelu", "ct2_outpad",
      "ct2_groups2", "ct2_depthwise", "ct2_dil2_outpad", "ct2_asym", "ct2_s1_p0", "c3_3x3x3_s1_p1", "c3_3x3x3_s2_p1",
      "c3_1x1x1", "c3_odd_n2", "c3_groups_dil_asym", "ct3_4x4x4_s2_p1", "ct3_4x4x4_s2_p1_to1",
      "ct3_outpad_groups_n2", "ct3_asym_dil"};
  return names;
}

// Edge cases beyond the goldens (random inputs; the reference path is the truth).
inline std::vector<ConvCase> extra_conv_cases() {
  std::vector<ConvCase> out;
  auto add = [&](const std::string& name, esm::model::ConvKind kind, const Shape& xs, const Shape& ws, int stride,
                 int pad, int groups, esm::Activation act, int dil = 1, int outpad = 0) {
    ConvCase c;
    c.name = name;
    c.p.kind = kind;
    const bool three = kind == esm::model::ConvKind::Conv3d || kind == esm::model::ConvKind::ConvTranspose3d;
    for (int j = three ? 0 : 1; j < 3; ++j) c.p.stride[j] = stride, c.p.pad[j] = pad, c.p.dil[j] = dil, c.p.outpad[j] = outpad;
    c.p.groups = groups;
    c.p.act = act;
    const uint64_t seed = out.size() + 77;
    c.x = randn(xs, seed);
    int64_t fan = 1;
    for (int i = 1; i < ws.rank(); ++i) fan *= ws[i];
    c.w = randn(ws, seed + 1000, float(1.0 / std::sqrt(double(fan))));
    const bool tr = kind == esm::model::ConvKind::ConvTranspose2d || kind == esm::model::ConvKind::ConvTranspose3d;
    c.b = randn(Shape{tr ? ws[1] * groups : ws[0]}, seed + 2000, 0.5f);
    c.has_bias = true;
    out.push_back(c);
  };
  using K = esm::model::ConvKind;
  using A = esm::Activation;
  add("pw_1x1_c96_to_24", K::Conv2d, {2, 96, 9, 13}, {24, 96, 1, 1}, 1, 0, 1, A::None);
  add("pw_1x1_c16_to_144_silu", K::Conv2d, {1, 16, 11, 7}, {144, 16, 1, 1}, 1, 0, 1, A::SiLU);
  add("c3x3_s2_odd_gelu", K::Conv2d, {1, 13, 17, 23}, {40, 13, 3, 3}, 2, 1, 1, A::GELU);
  add("c5x5_p1_cin1", K::Conv2d, {1, 1, 15, 21}, {32, 1, 5, 5}, 1, 1, 1, A::GELU);
  add("c1x1_pad1", K::Conv2d, {1, 16, 6, 9}, {16, 16, 1, 1}, 1, 1, 1, A::GELU);
  add("dw3x3_s2_odd_relu6", K::Conv2d, {1, 24, 15, 19}, {24, 1, 3, 3}, 2, 1, 24, A::ReLU6);
  add("dw5x5_s1", K::Conv2d, {2, 12, 10, 11}, {12, 1, 5, 5}, 1, 2, 12, A::SiLU);
  add("dw7x7_c16", K::Conv2d, {1, 16, 12, 20}, {16, 1, 7, 7}, 1, 3, 16, A::None);
  add("groups4_3x3", K::Conv2d, {1, 32, 9, 10}, {32, 8, 3, 3}, 1, 1, 4, A::ReLU);
  add("cout1_3x3", K::Conv2d, {1, 16, 9, 12}, {1, 16, 3, 3}, 1, 1, 1, A::None);
  add("cout3_3x3", K::Conv2d, {1, 8, 9, 12}, {3, 8, 3, 3}, 1, 1, 1, A::Sigmoid);
  add("ct2_4x4_s2_p1_c32", K::ConvTranspose2d, {1, 32, 5, 7}, {32, 32, 4, 4}, 2, 1, 1, A::GELU);
  add("ct2_4x4_s2_p1_to1", K::ConvTranspose2d, {1, 16, 6, 9}, {16, 1, 4, 4}, 2, 1, 1, A::None);
  add("ct2_3x3_s2_p1_op1", K::ConvTranspose2d, {1, 12, 5, 6}, {12, 20, 3, 3}, 2, 1, 1, A::None, 1, 1);
  add("ct2_3x3_s3_p0", K::ConvTranspose2d, {1, 8, 4, 5}, {8, 12, 3, 3}, 3, 0, 1, A::ReLU);
  add("ct2_groups2", K::ConvTranspose2d, {1, 16, 5, 6}, {16, 12, 4, 4}, 2, 1, 2, A::None);
  add("c3_3x3x3_c32_to8", K::Conv3d, {1, 32, 6, 7, 9}, {8, 32, 3, 3, 3}, 1, 1, 1, A::GELU);
  add("c3_3x3x3_s2_odd", K::Conv3d, {1, 8, 7, 9, 11}, {24, 8, 3, 3, 3}, 2, 1, 1, A::GELU);
  add("c3_1x1x1_c48", K::Conv3d, {1, 48, 3, 4, 5}, {24, 48, 1, 1, 1}, 1, 0, 1, A::GELU);
  add("ct3_4x4x4_s2_p1_c40", K::ConvTranspose3d, {1, 40, 3, 4, 5}, {40, 24, 4, 4, 4}, 2, 1, 1, A::GELU);
  add("ct3_4x4x4_s2_p1_to1", K::ConvTranspose3d, {1, 24, 4, 5, 6}, {24, 1, 4, 4, 4}, 2, 1, 1, A::None);
  return out;
}

// The algorithms worth running for c: the default choice, direct, and every
// GEMM configuration when the GEMM path applies.
inline std::vector<int> conv_algos(const ConvCase& c) {
  esm::cuda::plan::WeightBlob wb;
  const cplan::DConv L = cplan::make_dconv("probe", c.p, c.w, nullptr, wb, 0);
  std::vector<int> a = {-1, dev::kAlgoDirect};
  if (L.base.gemm_ok) a.insert(a.end(), {dev::kAlgoG64, dev::kAlgoG32, dev::kAlgoG16, dev::kAlgoG8});
  return a;
}

inline double conv_k(const ConvCase& c) {
  int64_t k = 1;
  for (int i = 1; i < c.w.rank(); ++i) k *= c.w.dim(i);
  return double(k);
}

template <class Runner>
void check_conv_case(const ConvCase& c, bool verbose) {
  const Tensor* b = c.has_bias ? &c.b : nullptr;
  const Tensor ref = conv_reference(c, c.x, c.w);
  const double atol_scale = 4e-6 * std::sqrt(std::max(1.0, conv_k(c) / 64.0));
  for (int algo : conv_algos(c)) {
    const op_plans::OpCase oc = op_plans::conv(c.x, c.w, b, c.p, algo, DT::F32);
    const std::string tag = c.name + " [" + oc.algo_name + (algo < 0 ? ", default" : "") + "]";
    const Tensor got = op_plans::run<Runner>(oc);
    check_close(got, ref, 1e-5, atol_scale, tag + " vs reference", verbose);
    if (c.want.defined()) check_close(got, c.want, 1e-5, atol_scale, tag + " vs golden");
  }
  // float16 activations, default algorithm.
  const Tensor x16 = round_f16(c.x);
  const op_plans::OpCase oc = op_plans::conv(x16, c.w, b, c.p, -1, DT::F16);
  check_close(op_plans::run<Runner>(oc), conv_reference(c, x16, c.w), kF16Rtol, kF16Atol, c.name + " [f16]",
              verbose);
}

template <class Runner>
void check_conv_goldens(bool verbose = false) {
  for (const std::string& n : golden_conv_names()) {
    CAPTURE(n);
    check_conv_case<Runner>(golden_conv_case(n), verbose);
  }
}

template <class Runner>
void check_conv_extra(bool verbose = false) {
  for (const ConvCase& c : extra_conv_cases()) {
    CAPTURE(c.name);
    check_conv_case<Runner>(c, verbose);
  }
}

// The fused epilogue: residual add and per-(n, input channel) input scale.
template <class Runner>
void check_conv_fusions(bool verbose = false) {
  for (int algo : {-1, static_cast<int>(dev::kAlgoDirect)}) {
    const Tensor x = randn({2, 24, 7, 9}, 5), w = randn({40, 24, 1, 1}, 6, 0.2f), bias = randn({40}, 7, 0.1f);
    const Tensor res = randn({2, 40, 7, 9}, 8), gate = randn({2, 24}, 9, 0.5f);
    ops::Conv2dParams p;
    p.act = esm::Activation::None;
    // reference: conv(x * gate) + res
    Tensor xs = x.clone();
    for (int64_t n = 0; n < 2; ++n)
      for (int64_t c = 0; c < 24; ++c)
        for (int64_t i = 0; i < 63; ++i) xs.data<float>()[(n * 24 + c) * 63 + i] *= gate.data<float>()[n * 24 + c];
    Tensor want = ops::conv2d_ref(xs, w, &bias, p);
    for (int64_t i = 0; i < want.numel(); ++i) want.data<float>()[i] += res.data<float>()[i];
    const op_plans::OpCase oc = op_plans::conv(x, w, &bias, cplan::conv_params(p), algo, DT::F32, &res, &gate);
    check_close(op_plans::run<Runner>(oc), want, 1e-5, 4e-6, "conv + input scale + residual [" + oc.algo_name + "]",
                verbose);
  }
}

// ---------------------------------------------------------------------------
// Other families.

inline Tensor MG(const std::string& name) { return esm_test::load_golden("misc/" + name + ".npy"); }

template <class Runner>
void check_misc_ops(bool verbose = false) {
  using op_plans::run;
  for (DT dt : {DT::F32, DT::F16}) {
    const bool h = dt == DT::F16;
    const std::string sfx = h ? " [f16]" : "";
    auto in = [&](const Tensor& t) { return h ? round_f16(t) : t; };
    const double rt = h ? kF16Rtol : 1e-5, at = h ? kF16Atol : 1e-6;
    const double ex_rt = h ? kF16Rtol : 0.0, ex_at = h ? kF16Atol : 0.0;  // exact ops in float32

    // squeeze-excite (goldens se_a, se_b)
    for (const char* name : {"se_a", "se_b"}) {
      const std::string n = name;
      const Tensor x = in(MG(n + "_x")), wr = MG(n + "_wr"), br = MG(n + "_br"), we = MG(n + "_we"), be = MG(n + "_be");
      ops::SqueezeExciteParams p;
      const Tensor want = ops::squeeze_excite_ref(x, wr, &br, we, &be, p);
      check_close(run<Runner>(op_plans::squeeze_excite(x, wr, &br, we, &be, p, dt)), want, rt, h ? at : 2e-6,
                  n + sfx, verbose);
    }
    // a big plane (the pool's strided partials and tree)
    {
      const Tensor x = in(randn({2, 6, 37, 53}, 31)), wr = randn({3, 6, 1, 1}, 32), we = randn({6, 3, 1, 1}, 33);
      ops::SqueezeExciteParams p;
      check_close(run<Runner>(op_plans::squeeze_excite(x, wr, nullptr, we, nullptr, p, dt)),
                  ops::squeeze_excite_ref(x, wr, nullptr, we, nullptr, p), rt, h ? at : 2e-6, "se big plane" + sfx,
                  verbose);
    }
    // layernorm
    for (const char* name : {"ln_a", "ln_b", "ln_c"}) {
      const std::string n = name;
      const Tensor x = in(MG(n + "_x")), w = MG(n + "_w");
      check_close(run<Runner>(op_plans::layernorm(x, w, 1e-5f, dt)), ops::layernorm_channels_ref(x, w, {}), rt,
                  h ? at : 5e-6, n + sfx, verbose);
    }
    // pixel shuffle (+ SiLU)
    for (auto c : {std::make_pair("ps2", 2), std::make_pair("ps4", 4)}) {
      const std::string n = c.first;
      const Tensor x = in(MG(n + "_x"));
      ops::PixelShuffleParams p;
      p.upscale = c.second;
      check_close(run<Runner>(op_plans::pixel_shuffle(x, c.second, esm::Activation::None, dt)),
                  ops::pixel_shuffle_ref(x, p), ex_rt, ex_at, n + sfx, verbose);
      p.act = esm::Activation::SiLU;
      check_close(run<Runner>(op_plans::pixel_shuffle(x, c.second, esm::Activation::SiLU, dt)),
                  ops::pixel_shuffle_ref(x, p), rt, h ? at : 1e-6, n + " silu" + sfx, verbose);
    }
    // channel shuffle
    for (auto c : {std::make_pair("cs16", 8), std::make_pair("cs8", 8), std::make_pair("cs32", 8),
                   std::make_pair("cs12g4", 4)}) {
      const std::string n = c.first;
      const Tensor x = in(MG(n + "_x"));
      check_close(run<Runner>(op_plans::channel_shuffle(x, c.second, dt)),
                  ops::channel_shuffle_ref(x, ops::ChannelShuffleParams{c.second}), 0.0, 0.0, n + sfx, verbose);
    }
    // concat (rank 4/5, any dim)
    {
      struct Case {
        const char* name;
        std::vector<const char*> parts;
        int dim;
      };
      for (const Case& c : std::vector<Case>{{"cat4", {"a", "b", "c"}, 1}, {"cat5", {"a", "b"}, 1},
                                             {"cat4d3", {"a", "b"}, -1}, {"cat5d2", {"a", "b"}, 2}}) {
        std::vector<Tensor> xs;
        for (const char* part : c.parts) xs.push_back(in(MG(std::string(c.name) + "_" + part)));
        ops::ConcatParams p;
        p.dim = c.dim;
        check_close(run<Runner>(op_plans::concat(xs, c.dim, dt)), ops::concat_ref(xs, p), 0.0, 0.0,
                    std::string(c.name) + sfx, verbose);
      }
    }
    // crop
    {
      const Tensor x5 = in(MG("crop5_x"));
      check_close(run<Runner>(op_plans::crop(x5, Shape{1, 8, 6, 8, 10}, {}, dt)),
                  ops::crop_ref(x5, Shape{1, 8, 6, 8, 10}, ops::CropParams{}), 0.0, 0.0, "crop5" + sfx, verbose);
      const Tensor xo = in(MG("cropoff_x"));
      ops::CropParams p;
      p.start = {1, 1, 2, 3};
      check_close(run<Runner>(op_plans::crop(xo, Shape{1, 3, 3, 4}, p.start, dt)),
                  ops::crop_ref(xo, Shape{1, 3, 3, 4}, p), 0.0, 0.0, "cropoff" + sfx, verbose);
    }
    // pad2d
    {
      ops::Pad2dParams p;
      p.top = 3;
      p.right = 5;
      const Tensor x = in(MG("padtr_x"));
      check_close(run<Runner>(op_plans::pad2d(x, p, dt)), ops::pad2d_ref(x, p), 0.0, 0.0, "padtr" + sfx, verbose);
      ops::Pad2dParams q;
      q.left = 1, q.right = 2, q.top = 3, q.bottom = 4, q.value = 1.5f;
      const Tensor xa = in(MG("padall_x"));
      check_close(run<Runner>(op_plans::pad2d(xa, q, dt)), ops::pad2d_ref(xa, q), 0.0, 0.0, "padall" + sfx, verbose);
    }
    // resize: size rule (goldens) and scale-factor rule
    {
      struct Case {
        const char* name;
        int64_t oh, ow;
        ops::ResizeMode mode;
      };
      const std::vector<Case> cases = {
          {"near_up_odd", 15, 17, ops::ResizeMode::Nearest}, {"near_up2", 14, 18, ops::ResizeMode::Nearest},
          {"near_down", 7, 9, ops::ResizeMode::Nearest},      {"near_mixed", 13, 3, ops::ResizeMode::Nearest},
          {"near_x3", 9, 21, ops::ResizeMode::Nearest},       {"near_float", 74, 74, ops::ResizeMode::Nearest},
          {"bil_size_up", 15, 17, ops::ResizeMode::Bilinear}, {"bil_size_down", 7, 9, ops::ResizeMode::Bilinear},
          {"bil_size_mix", 4, 13, ops::ResizeMode::Bilinear}, {"bil_s15_size", 7, 10, ops::ResizeMode::Bilinear},
          {"bil_size_c3", 7, 10, ops::ResizeMode::Bilinear},  {"bil_hw1", 3, 4, ops::ResizeMode::Bilinear}};
      for (const Case& c : cases) {
        const Tensor x = in(MG(std::string(c.name) + "_x"));
        ops::ResizeParams p;
        p.out_h = c.oh, p.out_w = c.ow, p.mode = c.mode;
        const Tensor want = ops::resize_ref(x, p);
        check_close(run<Runner>(op_plans::resize(x, c.oh, c.ow, c.mode, 0.0, dt)), want, ex_rt, ex_at,
                    std::string(c.name) + sfx, verbose);
        if (!h) check_close(want, MG(std::string(c.name) + "_y"), 0.0, 0.0, std::string(c.name) + " ref vs golden");
      }
      struct SCase {
        const char* name;
        double scale;
        ops::ResizeMode mode;
      };
      const std::vector<SCase> scases = {
          {"bil_s2", 2.0, ops::ResizeMode::Bilinear},   {"bil_s4", 4.0, ops::ResizeMode::Bilinear},
          {"bil_s15", 1.5, ops::ResizeMode::Bilinear},  {"bil_s17", 1.7, ops::ResizeMode::Bilinear},
          {"bil_s05", 0.5, ops::ResizeMode::Bilinear},  {"near_s2", 2.0, ops::ResizeMode::Nearest},
          {"near_s23", 2.3, ops::ResizeMode::Nearest},  {"bil_s2c1", 2.0, ops::ResizeMode::Bilinear},
          {"bil_s4c1", 4.0, ops::ResizeMode::Bilinear}, {"bil_s2c1_big", 2.0, ops::ResizeMode::Bilinear}};
      for (const SCase& c : scases) {
        const Tensor x = in(MG(std::string(c.name) + "_x"));
        const Shape os = ops::resize_scale_output_shape(x.shape(), c.scale, c.mode);
        check_close(run<Runner>(op_plans::resize(x, os[2], os[3], c.mode, c.scale, dt)),
                    ops::resize_scale_ref(x, c.scale, c.mode), ex_rt, ex_at, std::string(c.name) + sfx, verbose);
      }
    }
    // binary with broadcasting, in-place add, scale
    for (auto c : {std::make_pair("add_same", 0), std::make_pair("mul_att", 1), std::make_pair("add_low", 0),
                   std::make_pair("mul_both", 1), std::make_pair("mul_chan", 1)}) {
      const std::string n = c.first;
      const Tensor a = in(MG(n + "_a")), b = in(MG(n + "_b"));
      check_close(run<Runner>(op_plans::binary(a, b, c.second, dt)),
                  ops::binary_ref(a, b, c.second == 0 ? ops::BinaryOp::Add : ops::BinaryOp::Mul), ex_rt, ex_at,
                  n + sfx, verbose);
    }
    {
      const Tensor y = in(MG("add_low_a")), x = in(MG("add_low_b"));
      Tensor want = y.clone();
      ops::add_inplace_ref(want, x);
      check_close(run<Runner>(op_plans::add_inplace(y, x, dt)), want, ex_rt, ex_at, "add_inplace broadcast" + sfx,
                  verbose);
      const Tensor s = in(MG("scale4_x"));
      check_close(run<Runner>(op_plans::scale(s, 4.0f, dt)), ops::scale_ref(s, 4.0f), ex_rt, ex_at, "scale4" + sfx,
                  verbose);
    }
    // activations
    {
      Tensor x = Tensor::zeros({1, 1, 1, 4001});
      for (int64_t i = 0; i < x.numel(); ++i) x.data<float>()[i] = -20.0f + 0.01f * float(i);
      x = in(x);
      for (esm::Activation a : {esm::Activation::ReLU, esm::Activation::ReLU6, esm::Activation::GELU,
                                esm::Activation::SiLU, esm::Activation::Sigmoid})
        check_close(run<Runner>(op_plans::activation(x, a, dt)), ops::activation_ref(x, a), h ? kF16Rtol : 2e-6,
                    h ? kF16Atol : 1e-7, std::string("activation ") + esm::activation_name(a) + sfx, verbose);
    }
    // cost volumes (max_disp > W in gwc_e / nc_d)
    for (auto c : {std::make_pair("gwc_a", 12), std::make_pair("gwc_b", 12), std::make_pair("gwc_c", 24),
                   std::make_pair("gwc_d", 5), std::make_pair("gwc_e", 48)}) {
      const std::string n = c.first;
      const int G = n == "gwc_d" ? 4 : 32;
      const Tensor fl = in(MG(n + "_fl")), fr = in(MG(n + "_fr"));
      ops::GwcVolumeParams p;
      p.max_disp = c.second;
      p.groups = G;
      check_close(run<Runner>(op_plans::gwc(fl, fr, c.second, G, dt)), ops::gwc_volume_ref(fl, fr, p), rt,
                  h ? at : 1e-6, n + sfx, verbose);
    }
    for (auto c : {std::make_pair("nc_a", 12), std::make_pair("nc_b", 12), std::make_pair("nc_c", 24),
                   std::make_pair("nc_d", 48)}) {
      const std::string n = c.first;
      const Tensor fl = in(MG(n + "_fl")), fr = in(MG(n + "_fr"));
      ops::NormCorrVolumeParams p;
      p.max_disp = c.second;
      check_close(run<Runner>(op_plans::norm_corr(fl, fr, c.second, 1e-5f, dt)), ops::norm_corr_volume_ref(fl, fr, p),
                  rt, h ? at : 2e-6, n + sfx, verbose);
    }
    // regressions: weighted (goldens) and top-k with ties (goldens incl. the
    // heapsort fallback and D = 64; random tie-heavy costs with D > 64, k up to 5)
    for (const char* name : {"rw24", "rw12", "rw48"}) {
      const Tensor cost = in(MG(std::string(name) + "_cost"));
      check_close(run<Runner>(op_plans::regression(cost, 0, dt)), ops::regression_weighted_ref(cost), 1e-5, 1e-6,
                  std::string(name) + sfx, verbose);
    }
    for (auto c : {std::make_pair("tk_rand48", 2), std::make_pair("tk_rand24", 2), std::make_pair("tk_rand12", 2),
                   std::make_pair("tk_ties48", 2), std::make_pair("tk_ties24", 2), std::make_pair("tk_ties17", 2),
                   std::make_pair("tk_ties12", 2), std::make_pair("tk_ties64", 2), std::make_pair("tk_near48", 2),
                   std::make_pair("tk_adv48", 2), std::make_pair("tk_k3", 3)}) {
      const Tensor cost = in(MG(std::string(c.first) + "_cost"));
      ops::TopkRegressionParams p;
      p.k = c.second;
      check_close(run<Runner>(op_plans::regression(cost, c.second, dt)), ops::regression_topk_ref(cost, p), 1e-6,
                  1e-7, std::string(c.first) + sfx, verbose);
    }
    for (int k : {1, 2, 3, 5, 12}) {
      for (int64_t D : {int64_t(12), int64_t(48), int64_t(100)}) {
        if (k > D) continue;
        Tensor cost = Tensor::zeros({2, D, 5, 7});
        uint64_t z = uint64_t(k * 1000 + D);
        for (int64_t i = 0; i < cost.numel(); ++i) {
          z = z * 6364136223846793005ull + 1442695040888963407ull;
          cost.data<float>()[i] = float((z >> 40) % 4) * 0.5f;  // four levels: ties everywhere
        }
        ops::TopkRegressionParams p;
        p.k = k;
        check_close(run<Runner>(op_plans::regression(cost, k, dt)), ops::regression_topk_ref(cost, p), 1e-6, 1e-7,
                    "topk ties D=" + std::to_string(D) + " k=" + std::to_string(k) + sfx, verbose);
      }
    }
  }
  // float16 round trip of the Convert kernel: exact float16 rounding.
  {
    Tensor x = randn({1, 2, 33, 65}, 99, 100.0f);
    check_close(op_plans::run<Runner>(op_plans::convert_roundtrip(x)), round_f16(x), 0.0, 0.0, "f32 -> f16 -> f32",
                verbose);
  }
}

// Input normalisation (8-bit HWC, 1/3/4 channels, top/right padding).
template <class Runner>
void check_normalize(bool verbose = false) {
  for (int ch : {1, 3, 4}) {
    esm::Image img;
    img.width = 45, img.height = 27, img.channels = ch;
    for (int i = 0; i < img.width * img.height * ch; ++i) img.pixels.push_back(static_cast<uint8_t>((i * 37 + 11) % 256));
    // Reference: what esm::Model::infer does before the network.
    Tensor want = Tensor::zeros({1, 3, 32, 64});
    esm::detail::normalise_into(img, want, 32 - 27);
    check_close(op_plans::run<Runner>(op_plans::normalize(img, 32, 64, DT::F32)), want, 0.0, 0.0,
                "normalize " + std::to_string(ch) + " channels", verbose);
  }
}

}  // namespace esm_cuda_test
