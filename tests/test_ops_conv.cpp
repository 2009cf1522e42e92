// Ops: conv2d, conv_transpose2d, conv3d, conv_transpose3d, batchnorm and
// fold_batchnorm, reference paths against PyTorch goldens
// (tools/golden/gen_conv.py; expected outputs computed in float64 and rounded
// to float32), plus every rejection of the *_output_shape functions.
#include "support/golden.h"

#include <cmath>
#include <cstring>
#include <string>
#include <vector>

using esm::Activation;
using esm::Shape;
using esm::Tensor;
namespace ops = esm::ops;

namespace {

// Tolerances: element passes when |got - want| <= atol + rtol * |want|.
// The reference paths accumulate in double and round once before the
// activation, so against float64 goldens the only error is that rounding
// plus the float32 activation (erf/exp): without an activation the results
// are bit-exact; measured max |error| with one is 2.4e-7 (values are O(1)).
constexpr double kConvRtol = 2e-6, kConvAtol = 2e-6;
// BatchNorm: one float32 rounding of a double-precision affine map, then a
// float32 activation (measured max |error| 2.4e-7).
constexpr double kBnRtol = 1e-6, kBnAtol = 1e-6;
// fold_batchnorm's weight and bias: float64 math rounded once, the same
// formula as gen_conv.py (measured: bit-exact); allow 1 ulp in case the
// compiler contracts a multiply-add into an FMA.
constexpr double kFoldParamRtol = 1.2e-7, kFoldParamAtol = 1e-30;
// conv with the folded float32 weights vs act(BN(conv)) in float64: each
// folded weight carries one float32 rounding (measured max |error| 4.8e-7).
constexpr double kFoldFwdRtol = 3e-6, kFoldFwdAtol = 3e-6;

Tensor golden(const std::string& name, const char* what) { return esm_test::load_golden("conv/" + name + "_" + what + ".npy"); }

std::vector<int> params(const std::string& name, const char* what = "p") {
  Tensor t = golden(name, what);
  std::vector<int> v;
  for (int64_t i = 0; i < t.numel(); ++i) v.push_back(int(t.data<float>()[i]));
  return v;
}

Activation act_of(int code) {
  REQUIRE(code >= 0);
  REQUIRE(code <= int(Activation::Sigmoid));
  return Activation(code);
}

// Which conv op a case name selects (its prefix, after an optional "fold_").
enum class Kind { C2, CT2, C3, CT3 };
Kind kind_of(const std::string& name) {
  const std::string n = name.rfind("fold_", 0) == 0 ? name.substr(5) : name;
  if (n.rfind("c2_", 0) == 0) return Kind::C2;
  if (n.rfind("ct2_", 0) == 0) return Kind::CT2;
  if (n.rfind("c3_", 0) == 0) return Kind::C3;
  REQUIRE(n.rfind("ct3_", 0) == 0);
  return Kind::CT3;
}

// Decoded parameter vector of a case (layout documented in gen_conv.py).
struct AnyConvParams {
  ops::Conv2dParams c2;
  ops::ConvTranspose2dParams ct2;
  ops::Conv3dParams c3;
  ops::ConvTranspose3dParams ct3;
  bool has_bias = false;
};

AnyConvParams decode(Kind k, const std::vector<int>& p) {
  AnyConvParams a;
  switch (k) {
    case Kind::C2:
      REQUIRE(p.size() == 9);
      a.c2.stride_h = p[0], a.c2.stride_w = p[1], a.c2.pad_h = p[2], a.c2.pad_w = p[3];
      a.c2.dilation_h = p[4], a.c2.dilation_w = p[5], a.c2.groups = p[6], a.c2.act = act_of(p[7]);
      a.has_bias = p[8] != 0;
      break;
    case Kind::CT2:
      REQUIRE(p.size() == 11);
      a.ct2.stride_h = p[0], a.ct2.stride_w = p[1], a.ct2.pad_h = p[2], a.ct2.pad_w = p[3];
      a.ct2.output_pad_h = p[4], a.ct2.output_pad_w = p[5], a.ct2.dilation_h = p[6], a.ct2.dilation_w = p[7];
      a.ct2.groups = p[8], a.ct2.act = act_of(p[9]);
      a.has_bias = p[10] != 0;
      break;
    case Kind::C3:
      REQUIRE(p.size() == 12);
      a.c3.stride_d = p[0], a.c3.stride_h = p[1], a.c3.stride_w = p[2];
      a.c3.pad_d = p[3], a.c3.pad_h = p[4], a.c3.pad_w = p[5];
      a.c3.dilation_d = p[6], a.c3.dilation_h = p[7], a.c3.dilation_w = p[8];
      a.c3.groups = p[9], a.c3.act = act_of(p[10]);
      a.has_bias = p[11] != 0;
      break;
    case Kind::CT3:
      REQUIRE(p.size() == 15);
      a.ct3.stride_d = p[0], a.ct3.stride_h = p[1], a.ct3.stride_w = p[2];
      a.ct3.pad_d = p[3], a.ct3.pad_h = p[4], a.ct3.pad_w = p[5];
      a.ct3.output_pad_d = p[6], a.ct3.output_pad_h = p[7], a.ct3.output_pad_w = p[8];
      a.ct3.dilation_d = p[9], a.ct3.dilation_h = p[10], a.ct3.dilation_w = p[11];
      a.ct3.groups = p[12], a.ct3.act = act_of(p[13]);
      a.has_bias = p[14] != 0;
      break;
  }
  return a;
}

Shape out_shape(Kind k, const Tensor& x, const Tensor& w, const AnyConvParams& a) {
  switch (k) {
    case Kind::C2: return ops::conv2d_output_shape(x.shape(), w.shape(), a.c2);
    case Kind::CT2: return ops::conv_transpose2d_output_shape(x.shape(), w.shape(), a.ct2);
    case Kind::C3: return ops::conv3d_output_shape(x.shape(), w.shape(), a.c3);
    case Kind::CT3: return ops::conv_transpose3d_output_shape(x.shape(), w.shape(), a.ct3);
  }
  return Shape{};
}

void run_ref(Kind k, const Tensor& x, const Tensor& w, const Tensor* b, Tensor& y, const AnyConvParams& a) {
  switch (k) {
    case Kind::C2: ops::conv2d_ref(x, w, b, y, a.c2); break;
    case Kind::CT2: ops::conv_transpose2d_ref(x, w, b, y, a.ct2); break;
    case Kind::C3: ops::conv3d_ref(x, w, b, y, a.c3); break;
    case Kind::CT3: ops::conv_transpose3d_ref(x, w, b, y, a.ct3); break;
  }
}

// The allocating dispatch entry point.
Tensor run_dispatch(Kind k, const Tensor& x, const Tensor& w, const Tensor* b, const AnyConvParams& a) {
  switch (k) {
    case Kind::C2: return ops::conv2d(x, w, b, a.c2);
    case Kind::CT2: return ops::conv_transpose2d(x, w, b, a.ct2);
    case Kind::C3: return ops::conv3d(x, w, b, a.c3);
    case Kind::CT3: return ops::conv_transpose3d(x, w, b, a.ct3);
  }
  return Tensor{};
}

bool identical(const Tensor& a, const Tensor& b) {
  if (a.shape() != b.shape()) return false;
  return std::memcmp(a.data<float>(), b.data<float>(), size_t(a.numel()) * sizeof(float)) == 0;
}

// Runs one golden conv case through the ref path (guarded output) and the
// dispatch entry point.
void check_conv_case(const std::string& name, Kind expect_kind) {
  CAPTURE(name);
  const Kind k = kind_of(name);
  REQUIRE(k == expect_kind);
  const AnyConvParams a = decode(k, params(name));
  const Tensor x = golden(name, "x"), w = golden(name, "w"), want = golden(name, "y");
  Tensor b;
  if (a.has_bias) b = golden(name, "b");
  const Tensor* bp = a.has_bias ? &b : nullptr;
  const Shape s = out_shape(k, x, w, a);
  REQUIRE(s == want.shape());
  esm_test::Guarded y(s);
  run_ref(k, x, w, bp, y.t, a);
  CHECK(y.intact());
  ESM_CHECK_CLOSE(y.t, want, kConvRtol, kConvAtol, name);
  {
    // Forced to the reference path, the dispatch entry point is the reference, bit for bit.
    esm::ops::ScopedPathPolicy ref(esm::ops::PathPolicy::ForceReference);
    CHECK(identical(run_dispatch(k, x, w, bp, a), y.t));
  }
  // The default (fast) path meets the same PyTorch tolerance (test_ops_fast.cpp
  // checks it against the reference path over a wider sweep).
  const std::string label = name + " (dispatch, default path)";
  ESM_CHECK_CLOSE(run_dispatch(k, x, w, bp, a), want, 1e-5, 1e-5, label);
}

// Checks that `f` throws esm::Error whose message contains `needle`.
template <typename F>
void check_rejects(F&& f, const std::string& needle) {
  CAPTURE(needle);
  bool threw = false;
  try {
    f();
  } catch (const esm::Error& e) {
    threw = true;
    const std::string msg = e.what();
    CAPTURE(msg);
    CHECK(msg.find(needle) != std::string::npos);
  }
  CHECK(threw);
}

}  // namespace

TEST_CASE("conv2d reference path matches PyTorch") {
  for (const char* name : {"c2_3x3_s1_p1", "c2_3x3_s1_p1_c64", "c2_3x3_s2_p1_odd", "c2_stem_s2", "c2_5x5_p1",
                           "c2_1x1_p1", "c2_dw7x7_p3", "c2_dw3x3_s2_n2", "c2_g2_n2", "c2_g4", "c2_dil2", "c2_asym",
                           "c2_w37_silu", "c2_valid_s3_k2", "c2_pad_gt_half", "c2_kernel_eq_input",
                           "c2_1x1_head"})
    check_conv_case(name, Kind::C2);
}

TEST_CASE("conv_transpose2d reference path matches PyTorch") {
  for (const char* name : {"ct2_4x4_s2_p1", "ct2_4x4_s2_p1_n2_gelu", "ct2_outpad", "ct2_groups2", "ct2_depthwise",
                           "ct2_dil2_outpad", "ct2_asym", "ct2_s1_p0"})
    check_conv_case(name, Kind::CT2);
}

TEST_CASE("conv3d reference path matches PyTorch") {
  for (const char* name : {"c3_3x3x3_s1_p1", "c3_3x3x3_s2_p1", "c3_1x1x1", "c3_odd_n2", "c3_groups_dil_asym"})
    check_conv_case(name, Kind::C3);
}

TEST_CASE("conv_transpose3d reference path matches PyTorch") {
  for (const char* name : {"ct3_4x4x4_s2_p1", "ct3_4x4x4_s2_p1_to1", "ct3_outpad_groups_n2", "ct3_asym_dil"})
    check_conv_case(name, Kind::CT3);
}

TEST_CASE("batchnorm reference path matches PyTorch") {
  for (const std::string name : {"bn_r4_n2", "bn_r4_gelu", "bn_r4_eps3_relu6", "bn_r5", "bn_r5_n2_silu"}) {
    CAPTURE(name);
    const std::vector<int> p = params(name);
    REQUIRE(p.size() == 2);
    ops::BatchNormParams bp;
    bp.act = act_of(p[0]);
    bp.eps = p[1] == 5 ? 1e-5 : p[1] == 3 ? 1e-3 : std::pow(10.0, -p[1]);
    const Tensor x = golden(name, "x"), gamma = golden(name, "gamma"), beta = golden(name, "beta");
    const Tensor mean = golden(name, "mean"), var = golden(name, "var"), want = golden(name, "y");
    const Shape s = ops::batchnorm_output_shape(x.shape(), gamma.shape(), beta.shape(), mean.shape(), var.shape(), bp);
    REQUIRE(s == want.shape());
    esm_test::Guarded y(s);
    ops::batchnorm_ref(x, gamma, beta, mean, var, y.t, bp);
    CHECK(y.intact());
    ESM_CHECK_CLOSE(y.t, want, kBnRtol, kBnAtol, name);
    CHECK(identical(ops::batchnorm(x, gamma, beta, mean, var, bp), y.t));
    // in place (y aliases x)
    Tensor inplace = x.clone();
    ops::batchnorm_ref(inplace, gamma, beta, mean, var, inplace, bp);
    CHECK(identical(inplace, y.t));
  }
}

TEST_CASE("fold_batchnorm: conv with folded BN matches conv -> BN -> act") {
  for (const std::string name : {"fold_c2_3x3_gelu", "fold_c2_1x1_p1_gelu", "fold_c2_bias_silu", "fold_c2_dw_relu6",
                                 "fold_ct2_4x4_s2_p1_gelu", "fold_c3_3x3x3_gelu", "fold_ct3_4x4x4_s2_p1_gelu"}) {
    CAPTURE(name);
    const Kind k = kind_of(name);
    const AnyConvParams a = decode(k, params(name));
    const std::vector<int> q = params(name, "q");
    REQUIRE(q.size() == 2);
    const bool transposed = q[0] != 0;
    CHECK(transposed == (k == Kind::CT2 || k == Kind::CT3));
    const double eps = q[1] == 5 ? 1e-5 : q[1] == 3 ? 1e-3 : std::pow(10.0, -q[1]);
    const Tensor x = golden(name, "x"), w = golden(name, "w"), want = golden(name, "y");
    const Tensor gamma = golden(name, "gamma"), beta = golden(name, "beta");
    const Tensor mean = golden(name, "mean"), var = golden(name, "var");
    Tensor b;
    if (a.has_bias) b = golden(name, "b");
    const ops::FoldedConv f = ops::fold_batchnorm(w, a.has_bias ? &b : nullptr, gamma, beta, mean, var, eps, transposed);
    const std::string what_w = name + " folded weight", what_b = name + " folded bias";
    const std::string what_y = name + " forward";
    ESM_CHECK_CLOSE(f.weight, golden(name, "wf"), kFoldParamRtol, kFoldParamAtol, what_w);
    ESM_CHECK_CLOSE(f.bias, golden(name, "bf"), kFoldParamRtol, kFoldParamAtol, what_b);
    esm_test::Guarded y(out_shape(k, x, f.weight, a));
    run_ref(k, x, f.weight, &f.bias, y.t, a);
    CHECK(y.intact());
    ESM_CHECK_CLOSE(y.t, want, kFoldFwdRtol, kFoldFwdAtol, what_y);
  }
}

TEST_CASE("conv2d rejects impossible parameters") {
  const Shape x{1, 8, 10, 12}, w{4, 8, 3, 3};
  auto shape = [&](ops::Conv2dParams p, Shape xs, Shape ws) { return [=] { ops::conv2d_output_shape(xs, ws, p); }; };
  ops::Conv2dParams ok;
  ok.pad_h = ok.pad_w = 1;
  CHECK(ops::conv2d_output_shape(x, w, ok) == Shape({1, 4, 10, 12}));
  { auto p = ok; p.stride_h = 0; check_rejects(shape(p, x, w), "stride_h"); }
  { auto p = ok; p.stride_w = -1; check_rejects(shape(p, x, w), "stride_w"); }
  { auto p = ok; p.pad_h = -1; check_rejects(shape(p, x, w), "pad_h"); }
  { auto p = ok; p.pad_w = -2; check_rejects(shape(p, x, w), "pad_w"); }
  { auto p = ok; p.dilation_h = 0; check_rejects(shape(p, x, w), "dilation_h"); }
  { auto p = ok; p.dilation_w = 0; check_rejects(shape(p, x, w), "dilation_w"); }
  { auto p = ok; p.groups = 0; check_rejects(shape(p, x, w), "groups"); }
  { auto p = ok; p.groups = 3; check_rejects(shape(p, x, Shape{3, 8, 3, 3}), "not divisible by groups"); }
  { auto p = ok; p.groups = 2; check_rejects(shape(p, x, Shape{3, 4, 3, 3}), "output channels"); }
  check_rejects(shape(ok, x, Shape{4, 7, 3, 3}), "input channels");
  { auto p = ok; p.groups = 2; check_rejects(shape(p, x, Shape{4, 8, 3, 3}), "input channels"); }
  check_rejects(shape(ok, Shape{1, 8, 10}, w), "input x");
  check_rejects(shape(ok, x, Shape{4, 8, 3}), "weight");
  check_rejects(shape(ok, x, Shape{0, 8, 3, 3}), "empty");
  // kernel larger than the padded input
  check_rejects(shape(ops::Conv2dParams{}, Shape{1, 8, 2, 12}, w), "height");
  check_rejects(shape(ops::Conv2dParams{}, Shape{1, 8, 10, 2}, w), "width");
  { auto p = ops::Conv2dParams{}; p.dilation_w = 6; check_rejects(shape(p, x, w), "width"); }
  // ref path: bias and output checks
  const Tensor tx = Tensor::zeros(x), tw = Tensor::zeros(w);
  Tensor y = Tensor::zeros({1, 4, 10, 12});
  const Tensor bad_bias = Tensor::zeros({5});
  check_rejects([&] { ops::conv2d_ref(tx, tw, &bad_bias, y, ok); }, "bias");
  Tensor bad_y = Tensor::zeros({1, 4, 10, 11});
  check_rejects([&] { ops::conv2d_ref(tx, tw, nullptr, bad_y, ok); }, "output");
  check_rejects([&] { ops::conv2d_ref(tx, Tensor::zeros({4, 8, 3, 3}, esm::DType::F16), nullptr, y, ok); }, "float32");
  check_rejects([&] { ops::conv2d(tx.slice(3, 0, 12), tw.slice(3, 0, 2), nullptr, y, ok); }, "weight");
  CHECK_NOTHROW(ops::conv2d(tx, tw, nullptr, y, ok));
}

TEST_CASE("conv_transpose2d rejects impossible parameters") {
  const Shape x{1, 6, 5, 7}, w{6, 4, 4, 4};
  auto shape = [&](ops::ConvTranspose2dParams p, Shape xs, Shape ws) {
    return [=] { ops::conv_transpose2d_output_shape(xs, ws, p); };
  };
  ops::ConvTranspose2dParams ok;
  ok.stride_h = ok.stride_w = 2;
  ok.pad_h = ok.pad_w = 1;
  CHECK(ops::conv_transpose2d_output_shape(x, w, ok) == Shape({1, 4, 10, 14}));
  { auto p = ok; p.output_pad_h = 1; p.output_pad_w = 1; CHECK(ops::conv_transpose2d_output_shape(x, w, p) == Shape({1, 4, 11, 15})); }
  { auto p = ok; p.stride_h = 0; check_rejects(shape(p, x, w), "stride_h"); }
  { auto p = ok; p.stride_w = 0; check_rejects(shape(p, x, w), "stride_w"); }
  { auto p = ok; p.pad_h = -1; check_rejects(shape(p, x, w), "pad_h"); }
  { auto p = ok; p.pad_w = -1; check_rejects(shape(p, x, w), "pad_w"); }
  { auto p = ok; p.output_pad_h = -1; check_rejects(shape(p, x, w), "output_pad_h"); }
  { auto p = ok; p.output_pad_w = -1; check_rejects(shape(p, x, w), "output_pad_w"); }
  { auto p = ok; p.dilation_h = 0; check_rejects(shape(p, x, w), "dilation_h"); }
  { auto p = ok; p.dilation_w = 0; check_rejects(shape(p, x, w), "dilation_w"); }
  { auto p = ok; p.groups = 0; check_rejects(shape(p, x, w), "groups"); }
  { auto p = ok; p.groups = 4; check_rejects(shape(p, x, w), "not divisible by groups"); }
  // output padding must be < stride or < dilation (as PyTorch)
  { auto p = ok; p.output_pad_h = 2; check_rejects(shape(p, x, w), "output_pad_h"); }
  { auto p = ok; p.output_pad_w = 2; check_rejects(shape(p, x, w), "output_pad_w"); }
  {
    ops::ConvTranspose2dParams p;  // stride 1, dilation 2: output_pad 1 is allowed, 2 is not
    p.dilation_h = 2;
    p.output_pad_h = 1;
    CHECK_NOTHROW(ops::conv_transpose2d_output_shape(x, w, p));
    p.output_pad_h = 2;
    check_rejects(shape(p, x, w), "output_pad_h");
  }
  check_rejects(shape(ok, x, Shape{5, 4, 4, 4}), "input channels");
  check_rejects(shape(ok, Shape{1, 6, 5}, w), "input x");
  check_rejects(shape(ok, x, Shape{6, 4, 4}), "weight");
  check_rejects(shape(ok, x, Shape{6, 0, 4, 4}), "empty");
  // padding so large the output would be empty
  { auto p = ops::ConvTranspose2dParams{}; p.pad_h = 2; check_rejects(shape(p, Shape{1, 6, 1, 7}, Shape{6, 4, 3, 3}), "height"); }
  { auto p = ops::ConvTranspose2dParams{}; p.pad_w = 2; check_rejects(shape(p, Shape{1, 6, 5, 1}, Shape{6, 4, 3, 3}), "width"); }
  const Tensor tx = Tensor::zeros(x), tw = Tensor::zeros(w);
  Tensor y = Tensor::zeros({1, 4, 10, 14});
  const Tensor bad_bias = Tensor::zeros({6});
  check_rejects([&] { ops::conv_transpose2d_ref(tx, tw, &bad_bias, y, ok); }, "bias");
  Tensor bad_y = Tensor::zeros({1, 4, 10, 15});
  check_rejects([&] { ops::conv_transpose2d_ref(tx, tw, nullptr, bad_y, ok); }, "output");
}

TEST_CASE("conv3d rejects impossible parameters") {
  const Shape x{1, 4, 5, 6, 7}, w{8, 4, 3, 3, 3};
  auto shape = [&](ops::Conv3dParams p, Shape xs, Shape ws) { return [=] { ops::conv3d_output_shape(xs, ws, p); }; };
  ops::Conv3dParams ok;
  ok.pad_d = ok.pad_h = ok.pad_w = 1;
  CHECK(ops::conv3d_output_shape(x, w, ok) == Shape({1, 8, 5, 6, 7}));
  { auto p = ok; p.stride_d = 2; p.stride_h = 2; p.stride_w = 2; CHECK(ops::conv3d_output_shape(x, w, p) == Shape({1, 8, 3, 3, 4})); }
  { auto p = ok; p.stride_d = 0; check_rejects(shape(p, x, w), "stride_d"); }
  { auto p = ok; p.stride_h = 0; check_rejects(shape(p, x, w), "stride_h"); }
  { auto p = ok; p.stride_w = 0; check_rejects(shape(p, x, w), "stride_w"); }
  { auto p = ok; p.pad_d = -1; check_rejects(shape(p, x, w), "pad_d"); }
  { auto p = ok; p.pad_h = -1; check_rejects(shape(p, x, w), "pad_h"); }
  { auto p = ok; p.pad_w = -1; check_rejects(shape(p, x, w), "pad_w"); }
  { auto p = ok; p.dilation_d = 0; check_rejects(shape(p, x, w), "dilation_d"); }
  { auto p = ok; p.dilation_h = 0; check_rejects(shape(p, x, w), "dilation_h"); }
  { auto p = ok; p.dilation_w = 0; check_rejects(shape(p, x, w), "dilation_w"); }
  { auto p = ok; p.groups = 0; check_rejects(shape(p, x, w), "groups"); }
  { auto p = ok; p.groups = 3; check_rejects(shape(p, x, Shape{6, 4, 3, 3, 3}), "not divisible by groups"); }
  { auto p = ok; p.groups = 2; check_rejects(shape(p, x, Shape{7, 2, 3, 3, 3}), "output channels"); }
  check_rejects(shape(ok, x, Shape{8, 3, 3, 3, 3}), "input channels");
  check_rejects(shape(ok, Shape{1, 4, 5, 6}, w), "input x");
  check_rejects(shape(ok, x, Shape{8, 4, 3, 3}), "weight");
  check_rejects(shape(ok, x, Shape{8, 4, 0, 3, 3}), "empty");
  check_rejects(shape(ops::Conv3dParams{}, Shape{1, 4, 2, 6, 7}, w), "depth");
  check_rejects(shape(ops::Conv3dParams{}, Shape{1, 4, 5, 2, 7}, w), "height");
  check_rejects(shape(ops::Conv3dParams{}, Shape{1, 4, 5, 6, 2}, w), "width");
  const Tensor tx = Tensor::zeros(x), tw = Tensor::zeros(w);
  Tensor y = Tensor::zeros({1, 8, 5, 6, 7});
  const Tensor bad_bias = Tensor::zeros({4});
  check_rejects([&] { ops::conv3d_ref(tx, tw, &bad_bias, y, ok); }, "bias");
  Tensor bad_y = Tensor::zeros({1, 8, 5, 6, 6});
  check_rejects([&] { ops::conv3d_ref(tx, tw, nullptr, bad_y, ok); }, "output");
}

TEST_CASE("conv_transpose3d rejects impossible parameters") {
  const Shape x{1, 8, 3, 4, 5}, w{8, 2, 4, 4, 4};
  auto shape = [&](ops::ConvTranspose3dParams p, Shape xs, Shape ws) {
    return [=] { ops::conv_transpose3d_output_shape(xs, ws, p); };
  };
  ops::ConvTranspose3dParams ok;
  ok.stride_d = ok.stride_h = ok.stride_w = 2;
  ok.pad_d = ok.pad_h = ok.pad_w = 1;
  CHECK(ops::conv_transpose3d_output_shape(x, w, ok) == Shape({1, 2, 6, 8, 10}));
  { auto p = ok; p.groups = 2; CHECK(ops::conv_transpose3d_output_shape(x, w, p) == Shape({1, 4, 6, 8, 10})); }
  { auto p = ok; p.stride_d = 0; check_rejects(shape(p, x, w), "stride_d"); }
  { auto p = ok; p.stride_h = 0; check_rejects(shape(p, x, w), "stride_h"); }
  { auto p = ok; p.stride_w = 0; check_rejects(shape(p, x, w), "stride_w"); }
  { auto p = ok; p.pad_d = -1; check_rejects(shape(p, x, w), "pad_d"); }
  { auto p = ok; p.pad_h = -1; check_rejects(shape(p, x, w), "pad_h"); }
  { auto p = ok; p.pad_w = -1; check_rejects(shape(p, x, w), "pad_w"); }
  { auto p = ok; p.output_pad_d = 2; check_rejects(shape(p, x, w), "output_pad_d"); }
  { auto p = ok; p.output_pad_h = 2; check_rejects(shape(p, x, w), "output_pad_h"); }
  { auto p = ok; p.output_pad_w = 3; check_rejects(shape(p, x, w), "output_pad_w"); }
  { auto p = ok; p.output_pad_w = -1; check_rejects(shape(p, x, w), "output_pad_w"); }
  { auto p = ok; p.dilation_d = 0; check_rejects(shape(p, x, w), "dilation_d"); }
  { auto p = ok; p.dilation_h = 0; check_rejects(shape(p, x, w), "dilation_h"); }
  { auto p = ok; p.dilation_w = 0; check_rejects(shape(p, x, w), "dilation_w"); }
  { auto p = ok; p.groups = 0; check_rejects(shape(p, x, w), "groups"); }
  { auto p = ok; p.groups = 3; check_rejects(shape(p, x, w), "not divisible by groups"); }
  check_rejects(shape(ok, x, Shape{4, 2, 4, 4, 4}), "input channels");
  check_rejects(shape(ok, Shape{1, 8, 3, 4}, w), "input x");
  check_rejects(shape(ok, x, Shape{8, 2, 4, 4}), "weight");
  check_rejects(shape(ok, x, Shape{8, 2, 4, 0, 4}), "empty");
  { auto p = ops::ConvTranspose3dParams{}; p.pad_d = 3; check_rejects(shape(p, Shape{1, 8, 1, 4, 5}, Shape{8, 2, 3, 3, 3}), "depth"); }
  const Tensor tx = Tensor::zeros(x), tw = Tensor::zeros(w);
  Tensor y = Tensor::zeros({1, 2, 6, 8, 10});
  const Tensor bad_bias = Tensor::zeros({8});
  check_rejects([&] { ops::conv_transpose3d_ref(tx, tw, &bad_bias, y, ok); }, "bias");
  Tensor bad_y = Tensor::zeros({1, 2, 6, 8, 9});
  check_rejects([&] { ops::conv_transpose3d_ref(tx, tw, nullptr, bad_y, ok); }, "output");
}

TEST_CASE("batchnorm and fold_batchnorm reject impossible parameters") {
  const Shape x{1, 4, 3, 5}, c{4}, c3{3};
  ops::BatchNormParams ok;
  CHECK(ops::batchnorm_output_shape(x, c, c, c, c, ok) == x);
  CHECK(ops::batchnorm_output_shape(Shape{2, 4, 3, 3, 5}, c, c, c, c, ok) == Shape({2, 4, 3, 3, 5}));
  auto shape = [&](Shape xs, Shape g, Shape b, Shape m, Shape v, ops::BatchNormParams p) {
    return [=] { ops::batchnorm_output_shape(xs, g, b, m, v, p); };
  };
  check_rejects(shape(Shape{4, 3, 5}, c, c, c, c, ok), "input x");
  check_rejects(shape(x, c3, c, c, c, ok), "gamma");
  check_rejects(shape(x, c, c3, c, c, ok), "beta");
  check_rejects(shape(x, c, c, c3, c, ok), "mean");
  check_rejects(shape(x, c, c, c, Shape{4, 1}, ok), "var");
  { auto p = ok; p.eps = -1e-5; check_rejects(shape(x, c, c, c, c, p), "eps"); }
  const Tensor tx = Tensor::zeros(x), t4 = Tensor::full(c, 1.0f), t3 = Tensor::full(c3, 1.0f);
  Tensor y = Tensor::zeros(x);
  check_rejects([&] { ops::batchnorm_ref(tx, t4, t4, t4, t3, y, ok); }, "var");
  Tensor bad_y = Tensor::zeros({1, 4, 3, 4});
  check_rejects([&] { ops::batchnorm_ref(tx, t4, t4, t4, t4, bad_y, ok); }, "output");

  // fold_batchnorm
  const Tensor w = Tensor::full({4, 2, 3, 3}, 1.0f), wt = Tensor::full({2, 4, 3, 3}, 1.0f);
  CHECK_NOTHROW(ops::fold_batchnorm(w, nullptr, t4, t4, t4, t4, 1e-5, false));
  CHECK_NOTHROW(ops::fold_batchnorm(wt, nullptr, t4, t4, t4, t4, 1e-5, true));
  check_rejects([&] { ops::fold_batchnorm(wt, nullptr, t4, t4, t4, t4, 1e-5, false); }, "gamma");
  // a grouped transposed conv (dim 1 = Cout/groups) is refused
  check_rejects([&] { ops::fold_batchnorm(Tensor::full({4, 2, 3, 3}, 1.0f), nullptr, t4, t4, t4, t4, 1e-5, true); },
                "groups == 1");
  check_rejects([&] { ops::fold_batchnorm(w, nullptr, t4, t3, t4, t4, 1e-5, false); }, "beta");
  check_rejects([&] { ops::fold_batchnorm(w, nullptr, t4, t4, t3, t4, 1e-5, false); }, "mean");
  check_rejects([&] { ops::fold_batchnorm(w, nullptr, t4, t4, t4, t3, 1e-5, false); }, "var");
  check_rejects([&] { ops::fold_batchnorm(w, &t3, t4, t4, t4, t4, 1e-5, false); }, "bias");
  check_rejects([&] { ops::fold_batchnorm(w, nullptr, t4, t4, t4, t4, -1.0, false); }, "eps");
  check_rejects([&] { ops::fold_batchnorm(Tensor::full({4, 2}, 1.0f), nullptr, t4, t4, t4, t4, 1e-5, false); },
                "weight");
}
