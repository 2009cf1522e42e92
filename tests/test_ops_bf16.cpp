// bfloat16 convolution paths (esm/ops/simd/bf16_conv.h, Precision::BF16 in
// esm/ops/dispatch.h): every bf16 kernel this machine has (AMX tiles,
// AVX512-BF16; a kernel the CPU lacks is skipped with a MESSAGE) against
//   (a) the float32 reference evaluated on bf16-rounded x and w: the same
//       products, so only the float32 accumulation order differs. Element
//       passes when |bf16 - ref_bf16| <= 2e-5 + 2e-5 * |ref_bf16| (the fp32
//       fast paths' error budget, doubled: AMX sums pairs of products before
//       accumulating);
//   (b) the float32 reference on the original x and w (what bf16 costs):
//       max |bf16 - ref| <= 0.02 + 0.01 * |ref| and RMS(bf16 - ref) <= 0.003.
//       Inputs are uniform in [-1, 1], weights scaled by 1/sqrt(fan-in), so
//       outputs are O(1); rounding x and w to bf16 (8 significant bits,
//       relative error <= 2^-8 each, ~2^-8/sqrt(3) RMS) gives an RMS error of
//       about 2^-8 * sqrt(2/3) * RMS(output) ~ 0.0005 (measured: RMS <= 0.00055,
//       max 0.0033 over this file, AMX and AVX512-BF16 alike; bf16 vs the
//       bf16-input reference: max 7.2e-7).
// Shapes the dispatcher keeps in float32 (1x1 with few input channels) are
// checked on the kernels directly.
// plus: AMX == AVX512-BF16 (to accumulation order), the float32 fallback
// (Bf16Kernel::None forced) is bit-identical to Precision::FP32, convs that
// must stay float32 (depthwise, groups > 1, few channels, transposed) do, the
// reference policy wins over BF16, results do not depend on the thread count
// or on chunking, bf16 rounding itself, and the model level (Model::set_precision).
#include "support/golden.h"
#include "support/random.h"

#include <cmath>
#include <cstring>
#include <string>
#include <vector>

using esm::Activation;
using esm::Shape;
using esm::Tensor;
namespace ops = esm::ops;
namespace simd = esm::ops::simd;
using ops::ConvOp;
using ops::ConvPath;
using ops::Precision;
using simd::Bf16Kernel;

namespace {

using esm_test::random_tensor;

Tensor bf16_rounded(const Tensor& t) {
  Tensor r = t.clone();
  float* p = r.data<float>();
  for (int64_t i = 0; i < r.numel(); ++i) p[i] = simd::round_to_bf16(p[i]);
  return r;
}

bool same_bits(const Tensor& a, const Tensor& b) {
  return a.shape() == b.shape() &&
         std::memcmp(a.data<float>(), b.data<float>(), sizeof(float) * static_cast<std::size_t>(a.numel())) == 0;
}

std::vector<Bf16Kernel> kernels_here(const char* what) {
  std::vector<Bf16Kernel> ks;
  for (Bf16Kernel k : {Bf16Kernel::Amx, Bf16Kernel::Avx512Bf16}) {
    if (simd::bf16_kernel_available(k)) ks.push_back(k);
    else MESSAGE(std::string(what) << ": bf16 kernel " << std::string(simd::bf16_kernel_name(k)) << " not available on this machine (CPU features: "
                      << simd::cpu_features().str() << "), skipped");
  }
  return ks;
}

// A forward conv case (2-d: in = {h, w}; 3-d: {d, h, w}); cubic kernels.
struct Case {
  std::string name;
  bool three = false;
  int64_t n = 1, cin = 16, cout = 16;
  std::vector<int64_t> in;
  int k = 3, stride = 1, pad = 1, dil = 1, groups = 1;
  Activation act = Activation::None;
};

struct Prepared {
  Tensor x, w, b;
};

Prepared prepare(const Case& c) {
  Prepared P;
  const int64_t kk = c.three ? int64_t(c.k) * c.k * c.k : int64_t(c.k) * c.k;
  const Shape xs = c.three ? Shape{c.n, c.cin, c.in[0], c.in[1], c.in[2]} : Shape{c.n, c.cin, c.in[0], c.in[1]};
  const Shape ws = c.three ? Shape{c.cout, c.cin / c.groups, c.k, c.k, c.k} : Shape{c.cout, c.cin / c.groups, c.k, c.k};
  P.x = random_tensor(xs, 11 + uint64_t(c.cin));
  P.w = random_tensor(ws, 23 + uint64_t(c.cout), 1.0f / std::sqrt(float(c.cin / c.groups * kk)));
  P.b = random_tensor(Shape{c.cout}, 5, 0.25f);
  return P;
}

// Runs the case through the dispatcher (ops::conv2d / conv3d) or the reference.
Tensor run(const Case& c, const Tensor& x, const Tensor& w, const Tensor& b, bool reference = false) {
  if (c.three) {
    ops::Conv3dParams p;
    p.stride_d = p.stride_h = p.stride_w = c.stride;
    p.pad_d = p.pad_h = p.pad_w = c.pad;
    p.dilation_d = p.dilation_h = p.dilation_w = c.dil;
    p.groups = c.groups;
    p.act = c.act;
    return reference ? ops::conv3d_ref(x, w, &b, p) : ops::conv3d(x, w, &b, p);
  }
  ops::Conv2dParams p;
  p.stride_h = p.stride_w = c.stride;
  p.pad_h = p.pad_w = c.pad;
  p.dilation_h = p.dilation_w = c.dil;
  p.groups = c.groups;
  p.act = c.act;
  return reference ? ops::conv2d_ref(x, w, &b, p) : ops::conv2d(x, w, &b, p);
}

struct Diff {
  double max_abs = 0, max_excess = 0, rms = 0;
};
Diff compare(const Tensor& got, const Tensor& want, double atol, double rtol) {
  Diff d;
  const float* g = got.data<float>();
  const float* r = want.data<float>();
  double ss = 0;
  for (int64_t i = 0; i < got.numel(); ++i) {
    const double e = std::fabs(double(g[i]) - double(r[i]));
    d.max_abs = std::max(d.max_abs, e);
    d.max_excess = std::max(d.max_excess, e - (atol + rtol * std::fabs(double(r[i]))));
    ss += e * e;
  }
  d.rms = got.numel() ? std::sqrt(ss / double(got.numel())) : 0;
  return d;
}

ConvOp op_of(const Case& c) { return c.three ? ConvOp::Conv3d : ConvOp::Conv2d; }

ops::detail::ConvGeom geom_of(const Case& c) {
  ops::detail::ConvGeom g;
  g.n = c.n, g.cin = c.cin, g.cout = c.cout, g.groups = c.groups;
  const int off = c.three ? 0 : 1;
  for (int d = off; d < 3; ++d) {
    g.in[d] = c.in[static_cast<std::size_t>(d - off)];
    g.k[d] = c.k, g.stride[d] = c.stride, g.pad[d] = c.pad, g.dil[d] = c.dil;
    g.out[d] = (g.in[d] + 2 * c.pad - c.dil * (c.k - 1) - 1) / c.stride + 1;
  }
  return g;
}

// The bf16 kernel k called directly (also for shapes the dispatcher keeps in float32).
Tensor run_kernel(const Case& c, const Prepared& P, Bf16Kernel k,
                  int64_t max_buffer_floats = simd::kMaxPhaseBufferFloats) {
  const ops::detail::ConvGeom g = geom_of(c);
  const Shape ys = c.three ? Shape{c.n, c.cout, g.out[0], g.out[1], g.out[2]} : Shape{c.n, c.cout, g.out[1], g.out[2]};
  Tensor y = Tensor::zeros(ys);
  auto W = simd::pack_bf16_weights(P.w.data<float>(), c.cout, c.cin, P.w.numel() / (c.cout * c.cin));
  simd::conv_forward_bf16(P.x.data<float>(), *W, P.b.data<float>(), y.data<float>(), g, c.act, k, max_buffer_floats);
  return y;
}
ConvPath path_of(Bf16Kernel k) { return k == Bf16Kernel::Amx ? ConvPath::Bf16Amx : ConvPath::Bf16Avx512; }

// The ESMStereo shapes the bf16 path takes (smaller spatial sizes), and the
// edges of the layout: channels not multiples of 16/32, N = 2, strides,
// padding, dilation, 1x1 with padding, 3-d.
std::vector<Case> bf16_cases() {
  const Activation GE = Activation::GELU, SI = Activation::SiLU, R6 = Activation::ReLU6, NO = Activation::None;
  std::vector<Case> v;
  auto c2 = [&](std::string name, int64_t cin, int64_t cout, int64_t h, int64_t w, int k, int s, int p, Activation a,
                int dil = 1, int64_t n = 1) {
    Case c;
    c.name = std::move(name), c.cin = cin, c.cout = cout, c.in = {h, w}, c.k = k, c.stride = s, c.pad = p, c.act = a;
    c.dil = dil, c.n = n;
    v.push_back(c);
  };
  auto c3 = [&](std::string name, int64_t cin, int64_t cout, std::vector<int64_t> in, int k, int s, int p,
                Activation a) {
    Case c;
    c.name = std::move(name), c.three = true, c.cin = cin, c.cout = cout, c.in = std::move(in), c.k = k;
    c.stride = s, c.pad = p, c.act = a;
    v.push_back(c);
  };
  c2("3x3 16->16 (stem_2.1)", 16, 16, 23, 61, 3, 1, 1, Activation::ReLU);
  c2("3x3 16->24 s2 (conv_f0 s2)", 16, 24, 24, 62, 3, 2, 1, GE);
  c2("3x3 136->64 (S.conv)", 136, 64, 12, 39, 3, 1, 1, GE);
  c2("3x3 24->32 s2", 24, 32, 20, 44, 3, 2, 1, GE);
  c2("1x1 16->96 (pw)", 16, 96, 19, 50, 1, 1, 0, R6);
  c2("1x1 144->24 (pwl)", 144, 24, 17, 40, 1, 1, 0, NO);
  c2("1x1 960->160", 960, 160, 6, 13, 1, 1, 0, NO);
  c2("1x1 32->32 pad 1 (dm.3)", 32, 32, 9, 21, 1, 1, 1, GE);
  c2("5x5 32->32 p1", 32, 32, 15, 33, 5, 1, 1, GE);
  c2("3x3 40->40 dilation 2", 40, 40, 14, 30, 3, 1, 2, SI, 2);
  c2("3x3 8->8 (smallest)", 8, 8, 10, 18, 3, 1, 1, NO);
  c2("3x3 48->80 N=2", 48, 80, 11, 27, 3, 1, 1, GE, 1, 2);
  c2("3x3 33->17 odd channels", 33, 17, 13, 29, 3, 1, 1, Activation::Sigmoid);
  c3("3x3x3 32->8 (group_stem)", 32, 8, {6, 12, 39}, 3, 1, 1, GE);
  c3("3x3x3 8->24 s2 (agg.conv1.0)", 8, 24, {8, 12, 30}, 3, 2, 1, GE);
  c3("3x3x3 24->24", 24, 24, {6, 12, 20}, 3, 1, 1, GE);
  c3("1x1x1 80->40 (agg_0)", 80, 40, {6, 12, 39}, 1, 1, 0, GE);
  return v;
}

}  // namespace

TEST_CASE("bf16: CPU features and kernel selection") {
  const simd::CpuFeatures& f = simd::cpu_features();
  MESSAGE("CPU features: " << f.str() << "; best bf16 kernel: " << std::string(simd::bf16_kernel_name(simd::best_bf16_kernel())));
  CHECK(simd::bf16_kernel_available(Bf16Kernel::None));
  if (f.amx()) CHECK(simd::best_bf16_kernel() == Bf16Kernel::Amx);
  else if (f.avx512bf16) CHECK(simd::best_bf16_kernel() == Bf16Kernel::Avx512Bf16);
  else CHECK(simd::best_bf16_kernel() == Bf16Kernel::None);
  CHECK(ops::precision_name(Precision::FP32) == std::string("fp32"));
  CHECK(ops::parse_precision("bf16") == Precision::BF16);
  CHECK(ops::parse_precision("fp32") == Precision::FP32);
  CHECK_THROWS_AS(ops::parse_precision("fp16"), esm::Error);
}

TEST_CASE("bf16: float32 -> bfloat16 rounding (round to nearest even)") {
  CHECK(simd::f32_to_bf16(1.0f) == 0x3f80);
  CHECK(simd::f32_to_bf16(-2.0f) == 0xc000);
  // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties to even (1).
  CHECK(simd::round_to_bf16(1.0f + std::ldexp(1.0f, -8)) == 1.0f);
  // 1 + 3 * 2^-8 is halfway between 1 + 2^-7 and 1 + 2^-6: ties to even (1 + 2^-6).
  CHECK(simd::round_to_bf16(1.0f + 3 * std::ldexp(1.0f, -8)) == 1.0f + std::ldexp(1.0f, -6));
  CHECK(simd::round_to_bf16(1.0f + std::ldexp(1.0f, -8) + std::ldexp(1.0f, -20)) == 1.0f + std::ldexp(1.0f, -7));
  CHECK(std::isinf(simd::round_to_bf16(INFINITY)));
  CHECK(std::isnan(simd::round_to_bf16(NAN)));
  // Relative error bound 2^-8 (unit roundoff of 8 significant bits) over a sweep.
  double worst = 0;
  for (float v = 1e-3f; v < 1e3f; v *= 1.0001f) worst = std::max(worst, double(std::fabs(simd::round_to_bf16(v) - v) / v));
  CHECK(worst <= std::ldexp(1.0, -8));  // half an ulp of 8 significant bits
}

TEST_CASE("bf16: every kernel against the reference on bf16-rounded inputs and on float32 inputs") {
  const auto ks = kernels_here("bf16 vs reference");
  for (const Case& c : bf16_cases()) {
    const Prepared P = prepare(c);
    const Tensor ref32 = run(c, P.x, P.w, P.b, true);
    const Tensor refbf = run(c, bf16_rounded(P.x), bf16_rounded(P.w), P.b, true);
    const bool dispatched = ops::bf16_conv_eligible(op_of(c), geom_of(c));
    for (Bf16Kernel k : ks) {
      ops::ScopedPrecision prec(Precision::BF16);
      ops::ScopedBf16Kernel kern(k);
      // Through the dispatcher where it takes the bf16 path, else the kernel directly.
      const Tensor y = dispatched ? run(c, P.x, P.w, P.b) : run_kernel(c, P, k);
      CAPTURE(c.name);
      const std::string kname = simd::bf16_kernel_name(k);
      CAPTURE(kname);
      if (dispatched) CHECK(ops::last_conv_path(op_of(c)) == path_of(k));
      const Diff a = compare(y, refbf, 2e-5, 2e-5);
      const Diff b = compare(y, ref32, 0.02, 0.01);
      MESSAGE(c.name << " [" << kname << "]: vs bf16-input ref max " << a.max_abs
                     << ", vs fp32 ref max " << b.max_abs << " rms " << b.rms);
      CHECK(a.max_excess <= 0);
      CHECK(b.max_excess <= 0);
      CHECK(b.rms <= 0.003);
    }
  }
}

TEST_CASE("bf16: AMX and AVX512-BF16 agree; results independent of threads and of chunking") {
  const auto ks = kernels_here("bf16 kernel agreement");
  for (const Case& c : bf16_cases()) {
    const Prepared P = prepare(c);
    std::vector<Tensor> outs;
    for (Bf16Kernel k : ks) {
      const int saved = esm::num_threads();
      esm::set_num_threads(1);
      const Tensor y1 = run_kernel(c, P, k);
      esm::set_num_threads(2);
      const Tensor y2 = run_kernel(c, P, k);
      esm::set_num_threads(saved);
      CAPTURE(c.name);
      const std::string kname = simd::bf16_kernel_name(k);
      CAPTURE(kname);
      CHECK(same_bits(y1, y2));
      // Chunked (a tiny input-copy budget): same bits.
      CHECK(same_bits(y1, run_kernel(c, P, k, /*max_buffer_floats=*/2000)));
      outs.push_back(y1);
    }
    if (outs.size() == 2) {
      CAPTURE(c.name);
      CHECK(compare(outs[0], outs[1], 2e-5, 2e-5).max_excess <= 0);
    }
  }
}

TEST_CASE("bf16: float32 fallback, float32-only convs, reference policy") {
  const Case c = bf16_cases()[2];
  const Prepared P = prepare(c);
  Tensor y32;
  {
    ops::ScopedPrecision prec(Precision::FP32);  // whatever ESM_PRECISION says
    y32 = run(c, P.x, P.w, P.b);
  }
  const ConvPath p32 = ops::last_conv_path(ConvOp::Conv2d);
  CHECK(p32 == ConvPath::Gemm);
  {
    // No bf16 kernel: Precision::BF16 runs the float32 path, bit for bit.
    ops::ScopedPrecision prec(Precision::BF16);
    ops::ScopedBf16Kernel kern(Bf16Kernel::None);
    CHECK(same_bits(run(c, P.x, P.w, P.b), y32));
    CHECK(ops::last_conv_path(ConvOp::Conv2d) == ConvPath::Gemm);
  }
  {
    // The reference policy wins over BF16.
    ops::ScopedPrecision prec(Precision::BF16);
    ops::ScopedPathPolicy ref(ops::PathPolicy::ForceReference);
    CHECK(same_bits(run(c, P.x, P.w, P.b), run(c, P.x, P.w, P.b, true)));
    CHECK(ops::last_conv_path(ConvOp::Conv2d) == ConvPath::Reference);
  }
  // Convs that stay float32 under BF16: depthwise, groups 2, too few channels, transposed.
  std::vector<Case> fp32_only;
  {
    Case d;
    d.name = "depthwise 32", d.cin = 32, d.cout = 32, d.groups = 32, d.in = {12, 30};
    fp32_only.push_back(d);
    Case g2 = d;
    g2.name = "groups 2", g2.groups = 2;
    fp32_only.push_back(g2);
    Case s = d;
    s.name = "3->32 stem", s.cin = 3, s.groups = 1, s.stride = 2;
    fp32_only.push_back(s);
    Case o = d;
    o.name = "16->1 tail", o.cin = 16, o.cout = 1, o.groups = 1;
    fp32_only.push_back(o);
    Case pw = d;
    pw.name = "1x1 32->192 (Cin < kBf16MinPointwiseCin)", pw.cin = 32, pw.cout = 192, pw.groups = 1, pw.k = 1;
    pw.pad = 0;
    fp32_only.push_back(pw);
  }
  for (const Case& f : fp32_only) {
    const Prepared Q = prepare(f);
    const Tensor a = run(f, Q.x, Q.w, Q.b);
    ops::ScopedPrecision prec(Precision::BF16);
    CAPTURE(f.name);
    CHECK(same_bits(run(f, Q.x, Q.w, Q.b), a));
    const ConvPath p = ops::last_conv_path(ConvOp::Conv2d);
    CHECK(p != ConvPath::Bf16Amx);
    CHECK(p != ConvPath::Bf16Avx512);
  }
  {
    const Tensor x = random_tensor(Shape{1, 32, 10, 20}, 3), w = random_tensor(Shape{32, 16, 4, 4}, 4, 0.05f);
    const Tensor b = random_tensor(Shape{16}, 5);
    ops::ConvTranspose2dParams p;
    p.stride_h = p.stride_w = 2;
    p.pad_h = p.pad_w = 1;
    const Tensor a = ops::conv_transpose2d(x, w, &b, p);
    ops::ScopedPrecision prec(Precision::BF16);
    CHECK(same_bits(ops::conv_transpose2d(x, w, &b, p), a));
    CHECK(ops::last_conv_path(ConvOp::ConvTranspose2d) == ConvPath::TransposedPhase);
  }
  // Forcing a kernel this machine lacks is an esm::Error, not a crash.
  for (Bf16Kernel k : {Bf16Kernel::Amx, Bf16Kernel::Avx512Bf16}) {
    if (simd::bf16_kernel_available(k)) continue;
    ops::ScopedPrecision prec(Precision::BF16);
    ops::ScopedBf16Kernel kern(k);
    CHECK_THROWS_AS(run(c, P.x, P.w, P.b), esm::Error);
  }
}

TEST_CASE("bf16: prepacked weights (the model's path) equal per-call packing") {
  const auto ks = kernels_here("bf16 prepacked");
  const Case c = bf16_cases()[3];
  const Prepared P = prepare(c);
  for (Bf16Kernel k : ks) {
    ops::ScopedPrecision prec(Precision::BF16);
    ops::ScopedBf16Kernel kern(k);
    const Tensor a = run(c, P.x, P.w, P.b);
    auto W = simd::pack_bf16_weights(P.w.data<float>(), c.cout, c.cin, c.k * c.k);
    ops::Conv2dParams p;
    p.stride_h = p.stride_w = c.stride;
    p.pad_h = p.pad_w = c.pad;
    p.act = c.act;
    Tensor y = Tensor::zeros(a.shape());
    const ops::Bf16WeightCache cache(W);
    ops::detail::conv2d_dispatch(P.x, P.w, &P.b, y, p, &cache);
    std::shared_ptr<const simd::Bf16Weights> keep;
    CHECK(cache.get(P.w.data<float>(), c.cout, c.cin, c.k * c.k, keep) == W.get());  // used as given
    CHECK(same_bits(a, y));
  }
}

TEST_CASE("bf16: model level (synthetic S-gwc): fp32 unchanged, bf16 close") {
  esm::ModelConfig cfg;
  cfg.variant = esm::Variant::S;
  esm::Model m = esm::Model::synthetic(cfg);
  CHECK(m.precision() == ops::default_precision());
  m.set_precision(Precision::FP32);
  const Tensor l = random_tensor(Shape{1, 3, 64, 128}, 7), r = random_tensor(Shape{1, 3, 64, 128}, 8);
  const Tensor a = m.infer_tensor(l, r);
  m.set_precision(Precision::BF16);
  const Tensor b = m.infer_tensor(l, r);  // the automatic choice of kernel per conv
  Tensor b_forced;
  {
    // The best kernel on every eligible conv (without AMX the automatic
    // choice leaves the narrow convs in float32).
    ops::ScopedBf16Kernel kern(simd::best_bf16_kernel());
    b_forced = m.infer_tensor(l, r);
  }
  m.set_precision(Precision::FP32);
  const Tensor a2 = m.infer_tensor(l, r);
  CHECK(same_bits(a, a2));  // a bf16 run leaves the float32 results untouched
  if (simd::best_bf16_kernel() == Bf16Kernel::None) {
    CHECK(same_bits(a, b));
    CHECK(same_bits(a, b_forced));
    MESSAGE("no bf16 kernel on this machine: Precision::BF16 ran float32");
    return;
  }
  // Synthetic weights give large, meaningless disparities (hundreds of px);
  // bf16 must stay within 1% of the output range on average.
  for (const Tensor* t : {&b, static_cast<const Tensor*>(&b_forced)}) {
    const float* pa = a.data<float>();
    const float* pb = t->data<float>();
    double lo = 1e30, hi = -1e30, sum = 0;
    for (int64_t i = 0; i < a.numel(); ++i) {
      lo = std::min(lo, double(pa[i])), hi = std::max(hi, double(pa[i]));
      sum += std::fabs(double(pa[i]) - double(pb[i]));
    }
    const double mean = sum / double(a.numel());
    const std::string how = t == &b ? "automatic" : "forced";
    MESSAGE("synthetic S-gwc 64x128 (" << how << " kernel): output range " << lo << " .. " << hi
                                       << ", mean |bf16 - fp32| " << mean);
    CHECK(std::isfinite(mean));
    CHECK(mean <= 0.01 * (hi - lo) + 1e-3);
  }
}

TEST_CASE("bf16: the automatic kernel choice (ops::bf16_kernel_for)") {
  const Bf16Kernel best = simd::best_bf16_kernel();
  MESSAGE("best bf16 kernel here: " << std::string(simd::bf16_kernel_name(best)));
  ops::detail::ConvGeom g2;  // 2-d 3x3, 32 -> 32
  g2.n = 1, g2.cin = 32, g2.cout = 32, g2.k[1] = g2.k[2] = 3;
  ops::detail::ConvGeom g3 = g2;  // 3-d 3x3x3
  g3.k[0] = 3;
  ops::detail::ConvGeom g3w = g3;  // 3-d, 64 input channels
  g3w.cin = ops::kBf16MinAvx512Cin3d;
  ops::detail::ConvGeom g2w = g2;  // 2-d 3x3, 64 -> 32
  g2w.cin = ops::kBf16MinAvx512CinWinograd2d;
  ops::detail::ConvGeom g2n = g2;  // 2-d 3x3, 63 -> 32
  g2n.cin = ops::kBf16MinAvx512CinWinograd2d - 1;
  ops::detail::ConvGeom pw = g2;  // 1x1, 256 -> 64
  pw.cin = ops::kBf16MinAvx512CinPointwise, pw.cout = 64, pw.k[1] = pw.k[2] = 1;
  ops::detail::ConvGeom pwn = pw;  // 1x1, 255 -> 64
  pwn.cin = ops::kBf16MinAvx512CinPointwise - 1;
  ops::detail::ConvGeom pw3 = pw;  // 1x1x1, 256 -> 64
  struct Want {
    ConvOp op;
    ConvPath fp32;
    const ops::detail::ConvGeom* g;
    bool on_avx512;  // chosen automatically when AVX512-BF16 is the best kernel
  };
  const Want wants[] = {
      {ConvOp::Conv2d, ConvPath::Gemm, &g2, true},       {ConvOp::Conv2d, ConvPath::Winograd, &g2, false},
      {ConvOp::Conv2d, ConvPath::Winograd, &g2w, true},  {ConvOp::Conv2d, ConvPath::Winograd, &g2n, false},
      {ConvOp::Conv2d, ConvPath::Pointwise, &pw, true},  {ConvOp::Conv2d, ConvPath::Pointwise, &pwn, false},
      {ConvOp::Conv2d, ConvPath::Gemm, &pw, false},      // a 1x1 stride-2 conv (float32 GEMM)
      {ConvOp::Conv3d, ConvPath::Pointwise, &pw3, false}, {ConvOp::Conv3d, ConvPath::Gemm, &g3, false},
      {ConvOp::Conv3d, ConvPath::Gemm, &g3w, true},      {ConvOp::Conv3d, ConvPath::Winograd, &g3w, false},
  };
  for (const Want& w : wants) {
    CAPTURE(ops::conv_path_name(w.fp32));
    CAPTURE(w.g->cin);
    const Bf16Kernel want = best == Bf16Kernel::Avx512Bf16 && !w.on_avx512 ? Bf16Kernel::None : best;
    CHECK(ops::bf16_kernel_for(w.op, w.fp32, *w.g) == want);
    for (Bf16Kernel forced : {Bf16Kernel::None, Bf16Kernel::Avx512Bf16, Bf16Kernel::Amx}) {
      ops::ScopedBf16Kernel kern(forced);  // a forced kernel runs every eligible conv
      CHECK(ops::bf16_kernel_for(w.op, w.fp32, *w.g) == forced);
    }
  }
  {
    ops::ScopedPrecision prec(Precision::BF16);
    const bool any = best != Bf16Kernel::None;
    CHECK(ops::bf16_pointwise_runs(256, 64) == any);
    CHECK(ops::bf16_pointwise_runs(144, 64) == (best == Bf16Kernel::Amx));
    CHECK(ops::bf16_pointwise_runs(ops::kBf16MinAvx512CinPointwise - 1, 64) == (best == Bf16Kernel::Amx));
    CHECK_FALSE(ops::bf16_pointwise_runs(64, 256));  // Cin < kBf16MinPointwiseCin
    // A fused inverted residual block gives way to a bf16 1x1 conv only with AMX or a
    // forced kernel (bf16_pointwise_unfuses).
    CHECK(ops::bf16_pointwise_unfuses(256, 64) == (best == Bf16Kernel::Amx));
    {
      ops::ScopedBf16Kernel kern(Bf16Kernel::Avx512Bf16);
      CHECK(ops::bf16_pointwise_unfuses(256, 64));
      CHECK_FALSE(ops::bf16_pointwise_unfuses(64, 256));
    }
  }
  {
    ops::ScopedPrecision prec(Precision::FP32);  // whatever ESM_PRECISION says
    CHECK_FALSE(ops::bf16_pointwise_runs(256, 64));
    CHECK_FALSE(ops::bf16_pointwise_unfuses(256, 64));
  }
  // Through the dispatcher: a conv with fewer than 64 input channels that float32
  // runs by Winograd stays there (same bits as FP32) unless AMX is present.
  ops::ScopedPathPolicy auto_policy(ops::PathPolicy::Auto);  // whatever ESM_CONV_PATH /
  ops::ScopedWinograd winograd_on(true);                      // ESM_WINOGRAD say
  Case c;
  c.name = "3x3 32->32 40x40", c.cin = 32, c.cout = 32, c.in = {40, 40};
  const Prepared P = prepare(c);
  Tensor y32;
  {
    ops::ScopedPrecision fp32(Precision::FP32);  // whatever ESM_PRECISION says
    y32 = run(c, P.x, P.w, P.b);
  }
  REQUIRE(ops::last_conv_path(ConvOp::Conv2d) == ConvPath::Winograd);
  ops::ScopedPrecision prec(Precision::BF16);
  const Tensor y16 = run(c, P.x, P.w, P.b);
  if (best == Bf16Kernel::Amx) {
    CHECK(ops::last_conv_path(ConvOp::Conv2d) == ConvPath::Bf16Amx);
  } else {
    CHECK(ops::last_conv_path(ConvOp::Conv2d) == ConvPath::Winograd);
    CHECK(same_bits(y16, y32));
  }
}

TEST_CASE("bf16: Bf16WeightCache packs once and keeps its packing") {
  const Tensor w = random_tensor(Shape{16, 32, 3, 3}, 3), w2 = random_tensor(Shape{8, 16, 3, 3}, 4);
  auto same_packing = [](const simd::Bf16Weights& a, const simd::Bf16Weights& b) {
    return a.cout == b.cout && a.cin == b.cin && a.taps == b.taps && a.data.size() == b.data.size() &&
           std::memcmp(a.data.data(), b.data.data(), a.data.size() * sizeof(uint16_t)) == 0;
  };
  const ops::Bf16WeightCache cache;
  CHECK(cache.packed() == nullptr);
  std::shared_ptr<const simd::Bf16Weights> k1, k2, k3;
  const simd::Bf16Weights* p1 = cache.get(w.data<float>(), 16, 32, 9, k1);
  CHECK(cache.packed() == p1);
  CHECK(same_packing(*p1, *simd::pack_bf16_weights(w.data<float>(), 16, 32, 9)));
  CHECK(cache.get(w.data<float>(), 16, 32, 9, k2) == p1);  // reused, not packed again
  // Another shape through the same cache: a packing of its own, held by
  // `keep`; the cached one stays (pointers to it stay valid).
  const simd::Bf16Weights* p3 = cache.get(w2.data<float>(), 8, 16, 9, k3);
  CHECK(p3 != p1);
  CHECK(k3.get() == p3);
  CHECK(same_packing(*p3, *simd::pack_bf16_weights(w2.data<float>(), 8, 16, 9)));
  CHECK(cache.packed() == p1);
  // Copies share the packing.
  const ops::Bf16WeightCache copy = cache;
  CHECK(copy.packed() == p1);
}
