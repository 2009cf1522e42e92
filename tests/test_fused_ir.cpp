// The fused inverted-residual path (esm/ops/inverted_residual.h,
// esm/ops/simd/fused_ir.h), the fused 3x3 + 1x1 pair (esm/ops/conv_pair.h)
// and the 1x1 conv of a concatenation (esm/ops/conv_cat.h, at the end),
// against the separate ops they replace:
//   * bit-identical to the unfused fast paths (pointwise GEMM, depthwise,
//     add_inplace), which are themselves tested against the reference in
//     test_ops_fast.cpp: over strides 1/2, kernels 3/5/7, odd widths, tiny
//     heights, tiny band buffers (one output row per band, so that rows are
//     carried from band to band), with and without projection and residual,
//     on 1 and 2 threads, and for whole models (one per backbone size);
//   * within the fast-path tolerance of the scalar reference path;
//   * the dispatcher's rules (when it fuses, path reporting), bad shapes.
#include "support/golden.h"
#include "support/images.h"
#include "support/random.h"

#include <cstring>
#include <string>
#include <vector>

#include <sys/mman.h>  // (POSIX, as the library's io/file.h: the guard-page test)
#include <unistd.h>

using esm::Activation;
using esm::Shape;
using esm::Tensor;
namespace ops = esm::ops;
namespace simd = esm::ops::simd;

namespace {

Tensor random_tensor(const Shape& s, uint64_t seed, float scale = 1.0f) {
  return esm_test::random_tensor(s, seed, scale, 777);
}

struct IRCase {
  int64_t cin, mid, cout, H, W, k, s;
  bool project, residual;
  Activation act;
  int64_t band_floats;  // simd::pw_dw_fused's band budget (small: many bands)
  bool expand = true;   // false: a depthwise-separable block (dw + pw, mid == cin)
};

struct IRData {
  Tensor x, wa, ba, wb, bb, wc, bc;
};

IRData make_data(const IRCase& c, uint64_t seed) {
  IRData d;
  d.x = random_tensor(Shape{1, c.cin, c.H, c.W}, seed);
  d.wa = random_tensor(Shape{c.mid, c.cin, 1, 1}, seed + 1, 1.0f / float(c.cin));
  d.ba = random_tensor(Shape{c.mid}, seed + 2, 0.5f);
  d.wb = random_tensor(Shape{c.mid, 1, c.k, c.k}, seed + 3, 1.0f / float(c.k * c.k));
  d.bb = random_tensor(Shape{c.mid}, seed + 4, 0.5f);
  d.wc = random_tensor(Shape{c.cout, c.mid, 1, 1}, seed + 5, 1.0f / float(c.mid));
  d.bc = random_tensor(Shape{c.cout}, seed + 6, 0.5f);
  return d;
}

// The separate convs under `policy` (fast paths or the reference).
Tensor unfused(const IRCase& c, const IRData& d, ops::PathPolicy policy) {
  ops::ScopedPathPolicy sp(policy);
  ops::Conv2dParams pa;
  pa.act = c.act;
  Tensor h = d.x;
  if (c.expand) {
    h = Tensor::zeros(ops::conv2d_output_shape(d.x.shape(), d.wa.shape(), pa));
    ops::conv2d(d.x, d.wa, &d.ba, h, pa);
  }
  ops::Conv2dParams pb;
  pb.stride_h = pb.stride_w = int(c.s);
  pb.pad_h = pb.pad_w = int(c.k / 2);
  pb.groups = int(c.mid);
  pb.act = c.act;
  Tensor y = Tensor::zeros(ops::conv2d_output_shape(h.shape(), d.wb.shape(), pb));
  ops::conv2d(h, d.wb, &d.bb, y, pb);
  if (!c.project) return y;
  ops::Conv2dParams pc;
  Tensor z = Tensor::zeros(ops::conv2d_output_shape(y.shape(), d.wc.shape(), pc));
  ops::conv2d(y, d.wc, &d.bc, z, pc);
  if (c.residual) ops::add_inplace(z, d.x);
  return z;
}

Tensor fused(const IRCase& c, const IRData& d) {
  const int64_t OH = (c.H + 2 * (c.k / 2) - c.k) / c.s + 1, OW = (c.W + 2 * (c.k / 2) - c.k) / c.s + 1;
  Tensor out = Tensor::zeros(Shape{1, c.project ? c.cout : c.mid, OH, OW});
  float* po = out.data<float>();
  for (int64_t i = 0; i < out.numel(); ++i) po[i] = 12345.0f;  // every element must be written
  simd::PwDwGeom g;
  g.cin = c.cin, g.mid = c.mid, g.H = c.H, g.W = c.W, g.k = c.k, g.stride = c.s, g.pad = c.k / 2, g.OH = OH, g.OW = OW;
  simd::PwProjection pj;
  pj.w = d.wc.data<float>();
  pj.bias = d.bc.data<float>();
  pj.cout = c.cout;
  pj.residual = c.residual ? d.x.data<float>() : nullptr;
  pj.z = out.data<float>();
  simd::pw_dw_fused(d.x.data<float>(), c.expand ? d.wa.data<float>() : nullptr, d.ba.data<float>(), c.act,
                    d.wb.data<float>(),
                    d.bb.data<float>(), c.act, c.project ? nullptr : out.data<float>(), g, c.project ? &pj : nullptr,
                    c.band_floats);
  return out;
}

std::string name_of(const IRCase& c) {
  return "cin " + std::to_string(c.cin) + " mid " + std::to_string(c.mid) + " cout " + std::to_string(c.cout) + " " +
         std::to_string(c.H) + "x" + std::to_string(c.W) + " k" + std::to_string(c.k) + " s" + std::to_string(c.s) +
         (c.project ? " proj" : "") + (c.residual ? "+res" : "") + (c.expand ? "" : " no-expand") + " band " +
         std::to_string(c.band_floats);
}

std::vector<IRCase> cases() {
  const Activation r6 = Activation::ReLU6, si = Activation::SiLU;
  return {
      // S's block1.0 / 1.1 shapes, scaled down; one output row per band.
      {16, 96, 24, 24, 78, 3, 2, true, false, r6, 1},
      {24, 144, 24, 24, 78, 3, 1, true, true, r6, 1},
      {24, 144, 24, 24, 78, 3, 1, true, true, r6, 144 * 78 * 6},  // several rows per band
      // EfficientNet kernels 5 (stride 1, 2) and SE blocks (no projection).
      {24, 144, 48, 20, 37, 5, 2, false, false, si, 1},
      {48, 288, 48, 13, 29, 5, 1, false, false, si, 288 * 29 * 7},
      {8, 16, 8, 11, 17, 7, 1, true, true, si, 1},
      // widths that are not a multiple of the vector width, tiny heights
      {5, 12, 7, 1, 33, 3, 1, true, false, r6, 1},
      {5, 12, 7, 2, 9, 3, 2, true, false, r6, 1},
      {3, 10, 3, 3, 1, 3, 1, true, true, r6, 1},
      {7, 20, 9, 17, 50, 3, 2, true, false, Activation::None, 1},
      // the default band budget (one band per thread segment on small inputs)
      {16, 96, 24, 40, 130, 3, 2, true, false, r6, simd::kFusedBandFloats},
      {32, 192, 32, 30, 100, 3, 1, true, true, r6, simd::kFusedBandFloats},
      // depthwise-separable blocks (no expansion: MobileNetV2's block0 and
      // its shape scaled down; stride 2, a residual, odd sizes)
      {32, 32, 16, 24, 78, 3, 1, true, false, r6, 1, false},
      {32, 32, 16, 40, 130, 3, 1, true, false, r6, simd::kFusedBandFloats, false},
      {16, 16, 16, 17, 50, 3, 1, true, true, r6, 16 * 50 * 3, false},
      {12, 12, 20, 13, 29, 5, 2, true, false, si, 1, false},
      // planes a multiple of 4 KiB (as 192x624 at KITTI's 1/2), whose rows
      // crowd the L1 (simd::rows_crowd_l1): x's band rows are copied, and
      // band buffers whose channel stride (16 rows x 32 = 512 floats) would
      // crowd get a longer one
      {16, 48, 24, 32, 64, 3, 2, true, false, r6, 1},
      {16, 32, 16, 32, 32, 3, 1, true, true, r6, 32 * 32 * 5},
      {16, 32, 16, 64, 32, 3, 1, true, true, r6, 18 * 32 * 32},
      {16, 16, 16, 64, 32, 3, 1, true, true, r6, 18 * 16 * 32, false},
  };
}

bool bit_equal(const Tensor& a, const Tensor& b) {
  return a.shape() == b.shape() &&
         std::memcmp(a.data<float>(), b.data<float>(), sizeof(float) * static_cast<std::size_t>(a.numel())) == 0;
}

}  // namespace

TEST_CASE("fused IR block: bit-identical to the separate fast paths, close to the reference") {
  uint64_t seed = 100;
  for (int threads : {1, 2}) {
    esm::set_num_threads(threads);
    for (const IRCase& c : cases()) {
      CAPTURE(threads);
      const std::string what = name_of(c);
      CAPTURE(what);
      const IRData d = make_data(c, seed += 10);
      const Tensor f = fused(c, d);
      const Tensor u = unfused(c, d, ops::PathPolicy::ForceFast);
      CHECK(bit_equal(f, u));
      const Tensor r = unfused(c, d, ops::PathPolicy::ForceReference);
      ESM_CHECK_CLOSE(f, r, 1e-5, 1e-5, what);
    }
  }
  esm::set_num_threads(2);
}

TEST_CASE("fused IR block: the op entry point, its rules and its errors") {
  const IRCase c{16, 96, 24, 160, 192, 3, 2, true, false, Activation::ReLU6, simd::kFusedBandFloats};
  const IRData d = make_data(c, 7);
  // 96 x 160 x 192 floats expanded: above kFusedIRMinFloats
  CHECK(ops::inverted_residual_fusable(d.x.shape(), c.mid, c.cout));
  CHECK_FALSE(ops::inverted_residual_fusable(Shape{1, 16, 8, 8}, 96, 24));  // small: stays unfused
  CHECK_FALSE(ops::inverted_residual_fusable(Shape{2, 16, 160, 192}, 96, 24));  // batch 2
  CHECK_FALSE(ops::inverted_residual_fusable(d.x.shape(), c.mid, 0));  // no projection: only from 4 Mi floats
  {
    // On one thread the bound is 1.25 Mi floats (kFusedIRMinFloatsOneThread):
    // S's 192 x 48 x 156 blocks fuse there, and not on a team of two.
    const Shape s48{1, 32, 48, 156};  // 1.44 M floats expanded to 192 channels
    const int threads_before = esm::num_threads();
    ops::ScopedPrecision fp32(ops::Precision::FP32);  // whatever ESM_PRECISION says
    esm::set_num_threads(1);
    CHECK(ops::inverted_residual_fusable(s48, 192, 32));
    CHECK_FALSE(ops::inverted_residual_fusable(Shape{1, 96, 24, 78}, 576, 96));  // 1.08 M floats: separate
    CHECK_FALSE(ops::inverted_residual_fusable(s48, 192, 0));                    // no projection: 4 Mi still
    esm::set_num_threads(2);
    if (esm::num_threads() >= 2) CHECK_FALSE(ops::inverted_residual_fusable(s48, 192, 32));
#if defined(_OPENMP)
    // Inside a parallel region (the stereo pair's images, one per thread).
    int inside = -1, team = 0;
#pragma omp parallel num_threads(2)
    {
#pragma omp master
      {
        team = omp_get_num_threads();
        inside = ops::inverted_residual_fusable(s48, 192, 32) ? 1 : 0;
      }
    }
    if (team == 2) CHECK(inside == 1);  // (an inactive one-thread region is no parallel region)
#endif
    // Under bf16, a block whose 1x1 conv would run in bf16 on its own keeps
    // the team's bound on one thread too, so that a paired run (fused, fp32)
    // and an unpaired one (separate, that conv in bf16) give the same bits.
    {
      ops::ScopedPrecision bf16(ops::Precision::BF16);
      const Shape s384{1, 64, 24, 156};  // 1.44 M floats expanded to 384 channels, projected to 64
      const bool bf16_conv = ops::bf16_pointwise_runs(64, 384) || ops::bf16_pointwise_runs(384, 64);
      esm::set_num_threads(1);
      const bool one = ops::inverted_residual_fusable(s384, 384, 64);
      CHECK(one == !bf16_conv);  // (no bf16 kernel here: the one-thread bound)
      esm::set_num_threads(2);
      if (bf16_conv) CHECK(one == ops::inverted_residual_fusable(s384, 384, 64));
    }
    esm::set_num_threads(threads_before);
  }
  {
    ops::ScopedFusion off(false);
    CHECK_FALSE(ops::inverted_residual_fusable(d.x.shape(), c.mid, c.cout));
  }
  {
    ops::ScopedPathPolicy ref(ops::PathPolicy::ForceReference);
    CHECK_FALSE(ops::inverted_residual_fusable(d.x.shape(), c.mid, c.cout));
  }
  ops::FusedIRParams p;
  p.act_expand = p.act_dw = Activation::ReLU6;
  p.kernel = 3, p.stride = 2, p.pad = 1;
  Tensor out = Tensor::zeros(Shape{1, 24, 80, 96});
  ops::fused_inverted_residual(d.x, d.wa, &d.ba, d.wb, &d.bb, &d.wc, &d.bc, nullptr, out, p);
  CHECK(ops::last_conv_path(ops::ConvOp::Conv2d) == ops::ConvPath::FusedPwDw);
  CHECK(std::string(ops::conv_path_name(ops::ConvPath::FusedPwDw)) == "fused-pw-dw");
  CHECK(bit_equal(out, unfused(c, d, ops::PathPolicy::ForceFast)));
  // bad shapes: clear errors, nothing written past out
  Tensor wrong_out = Tensor::zeros(Shape{1, 24, 80, 95});
  CHECK_THROWS_WITH_AS(ops::fused_inverted_residual(d.x, d.wa, &d.ba, d.wb, &d.bb, &d.wc, &d.bc, nullptr, wrong_out, p),
                       doctest::Contains("output has shape"), esm::Error);
  const Tensor wrong_dw = Tensor::zeros(Shape{96, 1, 5, 5});
  CHECK_THROWS_WITH_AS(ops::fused_inverted_residual(d.x, d.wa, &d.ba, wrong_dw, &d.bb, &d.wc, &d.bc, nullptr, out, p),
                       doctest::Contains("w_dw has shape"), esm::Error);
  const Tensor wrong_pw = Tensor::zeros(Shape{96, 15, 1, 1});
  CHECK_THROWS_WITH_AS(ops::fused_inverted_residual(d.x, wrong_pw, &d.ba, d.wb, &d.bb, &d.wc, &d.bc, nullptr, out, p),
                       doctest::Contains("w_expand has shape"), esm::Error);
  CHECK_THROWS_WITH_AS(ops::fused_inverted_residual(d.x, d.wa, &d.ba, d.wb, &d.bb, &d.wc, &d.bc, &out, out, p),
                       doctest::Contains("residual"), esm::Error);
  Tensor y = Tensor::zeros(Shape{1, 96, 80, 96});
  CHECK_THROWS_WITH_AS(ops::fused_inverted_residual(d.x, d.wa, &d.ba, d.wb, &d.bb, nullptr, &d.bc, nullptr, y, p),
                       doctest::Contains("needs w_project"), esm::Error);
  const Tensor x2 = Tensor::zeros(Shape{2, 16, 160, 192});
  CHECK_THROWS_WITH_AS(ops::fused_inverted_residual(x2, d.wa, &d.ba, d.wb, &d.bb, &d.wc, &d.bc, nullptr, out, p),
                       doctest::Contains("batch must be 1"), esm::Error);
}

TEST_CASE("fused depthwise-separable block: the op entry point and its errors") {
  // MobileNetV2's block0 (32 -> 16 at 1/2), 32 x 160 x 416 floats: fusable.
  const IRCase c{32, 32, 16, 160, 416, 3, 1, true, false, Activation::ReLU6, simd::kFusedBandFloats, false};
  const IRData d = make_data(c, 11);
  CHECK(ops::inverted_residual_fusable(d.x.shape(), c.cin, c.cout));
  ops::FusedIRParams p;
  p.act_dw = Activation::ReLU6;
  Tensor out = Tensor::zeros(Shape{1, 16, 160, 416});
  ops::reset_conv_path_counts();
  ops::fused_depthwise_separable(d.x, d.wb, &d.bb, d.wc, &d.bc, nullptr, out, p);
  CHECK(ops::last_conv_path(ops::ConvOp::Conv2d) == ops::ConvPath::FusedPwDw);
  CHECK(ops::conv_path_count(ops::ConvOp::Conv2d, ops::ConvPath::FusedPwDw) == 1);
  CHECK(bit_equal(out, unfused(c, d, ops::PathPolicy::ForceFast)));
  ESM_CHECK_CLOSE(out, unfused(c, d, ops::PathPolicy::ForceReference), 1e-5, 1e-5, "fused ds vs reference");
  // with a residual (16 -> 16)
  const IRCase cr{16, 16, 16, 64, 100, 3, 1, true, true, Activation::ReLU6, simd::kFusedBandFloats, false};
  const IRData dr = make_data(cr, 12);
  Tensor outr = Tensor::zeros(Shape{1, 16, 64, 100});
  ops::fused_depthwise_separable(dr.x, dr.wb, &dr.bb, dr.wc, &dr.bc, &dr.x, outr, p);
  CHECK(bit_equal(outr, unfused(cr, dr, ops::PathPolicy::ForceFast)));
  // bad shapes: clear errors
  const Tensor wrong_dw = Tensor::zeros(Shape{31, 1, 3, 3});
  CHECK_THROWS_WITH_AS(ops::fused_depthwise_separable(d.x, wrong_dw, &d.bb, d.wc, &d.bc, nullptr, out, p),
                       doctest::Contains("w_dw has shape"), esm::Error);
  const Tensor wrong_pw = Tensor::zeros(Shape{16, 31, 1, 1});
  CHECK_THROWS_WITH_AS(ops::fused_depthwise_separable(d.x, d.wb, &d.bb, wrong_pw, &d.bc, nullptr, out, p),
                       doctest::Contains("w_project has shape"), esm::Error);
  Tensor wrong_out = Tensor::zeros(Shape{1, 16, 160, 415});
  CHECK_THROWS_WITH_AS(ops::fused_depthwise_separable(d.x, d.wb, &d.bb, d.wc, &d.bc, nullptr, wrong_out, p),
                       doctest::Contains("output has shape"), esm::Error);
}

// The fused blocks are in the backbones, which the gwc and nc variants of a
// size share: S's MobileNetV2 (projection fused; at 352 x 256 its block1.0
// expands to 2.2 Mi floats; at 704 x 384 block0 is fused too) and the EfficientNet-B2 of M and L (SE blocks:
// expansion + depthwise fused, from 4 Mi floats: 704 x 256); L's dm4x.2 + dm4x.3 pair
// (ops/conv_pair.h) is fused too. Each model's disparity must not change. (Sized for the ASan build of CI: ~4 min there.)
TEST_CASE("fused IR block: the models give the unfused disparity bit for bit") {
  struct Run {
    const char* name;
    int w, h;
  };
  // S-gwc at 704 x 384: its block0 (depthwise-separable, 32 x 192 x 352 at
  // 1/2) is fused too.
  for (const Run& run : {Run{"S-gwc", 704, 384}, Run{"S-nc", 352, 256}, Run{"M-gwc", 704, 256}, Run{"L-nc", 704, 256}}) {
    CAPTURE(run.name);
    const esm::Image l = esm_test::stripe_image(run.w, run.h, 0), r = esm_test::stripe_image(run.w, run.h, 9);
    esm::Model m = esm::Model::synthetic(esm::model_config_from_name(run.name), 2024);
    ops::reset_conv_path_counts();
    const esm::Disparity fused_d = m.infer(l, r);
    CHECK(ops::conv_path_count(ops::ConvOp::Conv2d, ops::ConvPath::FusedPwDw) > 0);
    // L's dm4x.2 + dm4x.3 (32 x 126 x 350 floats between them at 704 x 256)
    if (std::string(run.name)[0] == 'L') CHECK(ops::conv_path_count(ops::ConvOp::Conv2d, ops::ConvPath::FusedWinogradPw) > 0);
    // the refinements' and the 3-d aggregation's 1x1 convs of concatenations (ops/conv_cat.h)
    CHECK(ops::conv_path_count(ops::ConvOp::Conv2d, ops::ConvPath::PointwiseCat) > 0);
    CHECK(ops::conv_path_count(ops::ConvOp::Conv3d, ops::ConvPath::PointwiseCat) > 0);
    esm::Disparity plain_d;
    {
      ops::ScopedFusion off(false);
      ops::reset_conv_path_counts();
      plain_d = m.infer(l, r);
      CHECK(ops::conv_path_count(ops::ConvOp::Conv2d, ops::ConvPath::FusedPwDw) == 0);
      CHECK(ops::conv_path_count(ops::ConvOp::Conv2d, ops::ConvPath::FusedWinogradPw) == 0);
      CHECK(ops::conv_path_count(ops::ConvOp::Conv2d, ops::ConvPath::PointwiseCat) == 0);
      CHECK(ops::conv_path_count(ops::ConvOp::Conv3d, ops::ConvPath::PointwiseCat) == 0);
    }
    REQUIRE(fused_d.values.size() == plain_d.values.size());
    CHECK(fused_d.values == plain_d.values);
  }
}

// ---------------------------------------------------------------------------
// A 3x3 Winograd conv and the 1x1 conv after it (ops/conv_pair.h,
// simd::WinogradPointwise): bit-identical to simd::conv_winograd then
// simd::conv_pointwise (the paths the dispatcher runs them on separately),
// within the fast-path tolerance of the reference, on 1 and 2 threads; the
// rules; the errors.

namespace {

struct PairCase {
  int64_t n, cin, c, cout, H, W;
  int pad_a, pad_b;
  Activation act_a, act_b;
  bool bias;
};

struct PairData {
  Tensor x, wa, ba, wb, bb;
  ops::Conv2dParams a, b;
};

PairData make_pair(const PairCase& k, uint64_t seed) {
  PairData d;
  d.x = random_tensor(Shape{k.n, k.cin, k.H, k.W}, seed);
  d.wa = random_tensor(Shape{k.c, k.cin, 3, 3}, seed + 1, 1.0f / float(3 * k.cin));
  d.ba = random_tensor(Shape{k.c}, seed + 2, 0.5f);
  d.wb = random_tensor(Shape{k.cout, k.c, 1, 1}, seed + 3, 1.0f / float(k.c));
  d.bb = random_tensor(Shape{k.cout}, seed + 4, 0.5f);
  d.a.pad_h = d.a.pad_w = k.pad_a;
  d.a.act = k.act_a;
  d.b.pad_h = d.b.pad_w = k.pad_b;
  d.b.act = k.act_b;
  return d;
}

Shape pair_out_shape(const PairData& d) {
  return ops::conv2d_output_shape(ops::conv2d_output_shape(d.x.shape(), d.wa.shape(), d.a), d.wb.shape(), d.b);
}

// The two convs one after the other: the fast paths themselves, or the reference.
Tensor pair_separate(const PairCase& k, const PairData& d, bool reference) {
  const Tensor* ba = k.bias ? &d.ba : nullptr;
  const Tensor* bb = k.bias ? &d.bb : nullptr;
  Tensor y = Tensor::zeros(ops::conv2d_output_shape(d.x.shape(), d.wa.shape(), d.a));
  Tensor z = Tensor::zeros(pair_out_shape(d));
  if (reference) {
    ops::conv2d_ref(d.x, d.wa, ba, y, d.a);
    ops::conv2d_ref(y, d.wb, bb, z, d.b);
    return z;
  }
  const ops::detail::ConvGeom ga = ops::detail::conv2d_geom(d.x.shape(), d.wa.shape(), y.shape(), d.a);
  const ops::detail::ConvGeom gb = ops::detail::conv2d_geom(y.shape(), d.wb.shape(), z.shape(), d.b);
  simd::conv_winograd(d.x.data<float>(), d.wa.data<float>(), ba ? ba->data<float>() : nullptr, y.data<float>(), ga,
                      k.act_a);
  simd::conv_pointwise(y.data<float>(), d.wb.data<float>(),
                       bb ? bb->data<float>() : nullptr, z.data<float>(), gb, k.act_b);
  return z;
}

Tensor pair_fused(const PairCase& k, const PairData& d) {
  Tensor z = Tensor::zeros(pair_out_shape(d));
  float* pz = z.data<float>();
  for (int64_t i = 0; i < z.numel(); ++i) pz[i] = 12345.0f;  // every element must be written
  ops::fused_conv3x3_conv1x1(d.x, d.wa, k.bias ? &d.ba : nullptr, d.a, d.wb, k.bias ? &d.bb : nullptr, d.b, z);
  return z;
}

}  // namespace

TEST_CASE("fused 3x3 + 1x1 convs: bit-identical to the separate fast paths, close to the reference") {
  const Activation ge = Activation::GELU, si = Activation::SiLU;
  const PairCase pairs[] = {
      {1, 32, 32, 32, 40, 70, 1, 1, ge, ge, true},    // ESM's dm*.2 + dm*.3 (1x1 with padding 1)
      {1, 16, 24, 20, 33, 45, 1, 0, si, Activation::None, true},  // odd rows: a last tile row of one row
      {2, 8, 16, 40, 17, 19, 0, 2, Activation::ReLU, ge, false},  // two images, no padding, 1x1 padding 2
      {1, 32, 32, 32, 95, 311, 1, 1, ge, ge, true},   // many tile rows per thread, W not a multiple of kNR
      {1, 8, 8, 8, 3, 3, 1, 1, ge, ge, true},         // one tile row, one tile
      {1, 16, 16, 16, 32, 64, 1, 0, ge, ge, true},    // y's planes a multiple of 4 KiB (rows_crowd_l1)
      // two images with biases, 3x3 padding 2, 12 channels between (not a
      // multiple of the micro-tile's rows), 18 and 6 outputs (partial weight
      // panels of 2 rows on every SIMD width), odd rows
      {2, 12, 12, 18, 21, 37, 2, 1, ge, si, true},
      {1, 8, 20, 6, 9, 200, 1, 1, ge, ge, true},
  };
  uint64_t seed = 900;
  for (int threads : {1, 2}) {
    esm::set_num_threads(threads);
    for (const PairCase& k : pairs) {
      CAPTURE(threads);
      const std::string what = "n " + std::to_string(k.n) + " " + std::to_string(k.cin) + "->" +
                               std::to_string(k.c) + "->" + std::to_string(k.cout) + " " + std::to_string(k.H) + "x" +
                               std::to_string(k.W) + " pads " + std::to_string(k.pad_a) + "/" +
                               std::to_string(k.pad_b);
      CAPTURE(what);
      const PairData d = make_pair(k, seed += 10);
      const Tensor f = pair_fused(k, d);
      CHECK(bit_equal(f, pair_separate(k, d, false)));
      ESM_CHECK_CLOSE(f, pair_separate(k, d, true), 1e-5, 1e-5, what);
      CHECK(ops::last_conv_path(ops::ConvOp::Conv2d) == ops::ConvPath::FusedWinogradPw);
    }
  }
  esm::set_num_threads(2);
  CHECK(std::string(ops::conv_path_name(ops::ConvPath::FusedWinogradPw)) == "fused-winograd-pw");
}

TEST_CASE("fused 3x3 + 1x1 convs: when the dispatcher fuses, and the errors") {
  // dm4x.2 + dm4x.3 of L at 1/2 of 384 x 1248: 32 x 190 x 622 floats between them.
  const PairCase big{1, 32, 32, 32, 190, 622, 1, 1, Activation::GELU, Activation::GELU, true};
  const PairData d = make_pair(big, 7);
  auto fusable = [&](const PairData& p) {
    return ops::conv3x3_conv1x1_fusable(p.x.shape(), p.wa.shape(), p.a, p.wb.shape(), p.b);
  };
  {
    ops::ScopedPrecision fp32(ops::Precision::FP32);
    CHECK(fusable(d));
    {
      ops::ScopedPathPolicy ref(ops::PathPolicy::ForceReference);
      CHECK_FALSE(fusable(d));
    }
    {
      ops::ScopedPathPolicy fast(ops::PathPolicy::ForceFast);
      CHECK(fusable(d));
    }
    {
      ops::ScopedFusion off(false);
      CHECK_FALSE(fusable(d));
    }
    {
      ops::ScopedWinograd off(false);  // the 3x3 conv would run as an implicit GEMM
      CHECK_FALSE(fusable(d));
    }
    // Below kFusedConvPairMinFloats between the convs: separate.
    const PairData small = make_pair(PairCase{1, 32, 32, 32, 96, 312, 1, 1, Activation::GELU, Activation::GELU, true}, 8);
    CHECK(32 * 96 * 312 < ops::kFusedConvPairMinFloats);
    CHECK_FALSE(fusable(small));
    // Not a 3x3 stride-1 conv and a 1x1 stride-1 conv.
    PairData strided = d;
    strided.a.stride_h = strided.a.stride_w = 2;
    CHECK_FALSE(fusable(strided));
    PairData grouped = d;
    grouped.b.groups = 2;
    grouped.wb = random_tensor(Shape{32, 16, 1, 1}, 9);
    CHECK_FALSE(fusable(grouped));
    PairData five = d;
    five.wa = random_tensor(Shape{32, 32, 5, 5}, 10);
    CHECK_FALSE(fusable(five));
    PairData mismatch = d;
    mismatch.wb = random_tensor(Shape{32, 16, 1, 1}, 11);  // 16 input channels after a 32-channel conv
    CHECK_FALSE(fusable(mismatch));
  }
  // A conv that would run in bf16 is not fused (with a forced kernel, where the machine has one).
  if (simd::best_bf16_kernel() != simd::Bf16Kernel::None) {
    ops::ScopedPrecision bf16(ops::Precision::BF16);
    ops::ScopedBf16Kernel forced(simd::best_bf16_kernel());
    CHECK_FALSE(fusable(d));
  } else {
    MESSAGE("no bf16 kernel on this machine: the bf16 rule of conv3x3_conv1x1_fusable is not exercised");
  }
  // Errors of the entry point: a pair the kernel does not compute, bad shapes.
  const PairCase k = big;
  PairData five = d;
  five.wa = random_tensor(Shape{32, 32, 5, 5}, 12);
  Tensor z5 = Tensor::zeros(pair_out_shape(five));
  CHECK_THROWS_WITH_AS(ops::fused_conv3x3_conv1x1(five.x, five.wa, &five.ba, five.a, five.wb, &five.bb, five.b, z5),
                       doctest::Contains("are not a 3x3 stride-1 conv"), esm::Error);
  Tensor wrong = Tensor::zeros(Shape{1, 32, 190, 622});  // the 1x1 conv's padding forgotten
  CHECK_THROWS_WITH_AS(ops::fused_conv3x3_conv1x1(d.x, d.wa, &d.ba, d.a, d.wb, &d.bb, d.b, wrong),
                       doctest::Contains("output has shape"), esm::Error);
  const Tensor bad_bias = random_tensor(Shape{31}, 13);
  Tensor z = Tensor::zeros(pair_out_shape(d));
  CHECK_THROWS_AS(ops::fused_conv3x3_conv1x1(d.x, d.wa, &bad_bias, d.a, d.wb, &d.bb, d.b, z), esm::Error);
  // z == x: same shape when the 3x3 conv keeps the size and the 1x1 has no padding
  PairData same = make_pair(PairCase{1, 16, 16, 16, 20, 30, 1, 0, Activation::GELU, Activation::GELU, true}, 15);
  Tensor x_as_z = same.x;
  CHECK_THROWS_WITH_AS(ops::fused_conv3x3_conv1x1(same.x, same.wa, &same.ba, same.a, same.wb, &same.bb, same.b, x_as_z),
                       doctest::Contains("must not alias"), esm::Error);
  PairData mismatch = d;
  mismatch.wb = random_tensor(Shape{32, 16, 1, 1}, 14);
  CHECK_THROWS_AS(ops::fused_conv3x3_conv1x1(mismatch.x, mismatch.wa, nullptr, mismatch.a, mismatch.wb, nullptr,
                                             mismatch.b, z),
                  esm::Error);
  // The large case itself: the same bits as the separate fast paths.
  const Tensor f = pair_fused(k, d);
  CHECK(bit_equal(f, pair_separate(k, d, false)));
}

// ---------------------------------------------------------------------------
// A 1x1 conv of a channel concatenation, on the parts (ops/conv_cat.h,
// simd::conv_pointwise_rows): bit-identical to the Pointwise path on the
// made concatenation, within the fast-path tolerance of the reference, on 1
// and 2 threads, 2-d and 3-d; the rule; the errors.

namespace {

struct CatCase {
  std::vector<int64_t> parts;  // channels of each part
  std::vector<int64_t> spatial;  // (H, W) or (D, H, W)
  int64_t cout;
  Activation act;
  bool bias;
};

Shape cat_part_shape(const CatCase& k, int64_t c) {
  return k.spatial.size() == 2 ? Shape{1, c, k.spatial[0], k.spatial[1]}
                               : Shape{1, c, k.spatial[0], k.spatial[1], k.spatial[2]};
}

struct CatData {
  std::vector<Tensor> xs;
  Tensor w, b;
};

CatData make_cat(const CatCase& k, uint64_t seed) {
  CatData d;
  int64_t c = 0;
  for (int64_t ci : k.parts) {
    d.xs.push_back(random_tensor(cat_part_shape(k, ci), seed++));
    c += ci;
  }
  d.w = k.spatial.size() == 2 ? random_tensor(Shape{k.cout, c, 1, 1}, seed, 1.0f / float(c))
                              : random_tensor(Shape{k.cout, c, 1, 1, 1}, seed, 1.0f / float(c));
  d.b = random_tensor(Shape{k.cout}, seed + 1, 0.5f);
  return d;
}

// conv(cat(xs)) by the conv entry point under `policy` (ForceFast: the
// Pointwise path), on the made concatenation.
Tensor cat_then_conv(const CatCase& k, const CatData& d, ops::PathPolicy policy) {
  int64_t c = 0;
  for (int64_t ci : k.parts) c += ci;
  Tensor cat = Tensor::zeros(cat_part_shape(k, c));
  ops::concat(d.xs.data(), d.xs.size(), cat);
  Tensor y = Tensor::zeros(cat_part_shape(k, k.cout));
  ops::ScopedPathPolicy sp(policy);
  if (k.spatial.size() == 2) {
    ops::Conv2dParams p;
    p.act = k.act;
    ops::conv2d(cat, d.w, k.bias ? &d.b : nullptr, y, p);
  } else {
    ops::Conv3dParams p;
    p.act = k.act;
    ops::conv3d(cat, d.w, k.bias ? &d.b : nullptr, y, p);
  }
  return y;
}

Tensor conv_on_parts(const CatCase& k, const CatData& d) {
  Tensor y = Tensor::zeros(cat_part_shape(k, k.cout));
  float* py = y.data<float>();
  for (int64_t i = 0; i < y.numel(); ++i) py[i] = 12345.0f;  // every element must be written
  ops::ConvOfCatParams p;
  p.act = k.act;
  ops::conv1x1_of_cat(d.xs.data(), d.xs.size(), d.w, k.bias ? &d.b : nullptr, y, p);
  return y;
}

}  // namespace

TEST_CASE("1x1 conv of a concatenation: bit-identical to the Pointwise path on the made concatenation") {
  const Activation ge = Activation::GELU;
  const CatCase cases[] = {
      {{16, 16, 24}, {40, 70}, 16, ge, true},         // S's ref agg_1 (up, skip, image feature) at a small size
      {{32, 32, 32}, {47, 155}, 32, ge, true},        // L's, P not a multiple of the micro-tile's width
      {{1, 7, 9}, {13, 17}, 5, Activation::SiLU, false},  // odd channels, a part of one channel, partial panels
      {{3}, {5, 5}, 40, ge, true},                    // one part, fewer positions than one tile
      {{16, 24}, {64, 64}, 24, ge, true},             // planes of 4 KiB multiples: the copied path on one thread
      {{40, 40}, {6, 12, 39}, 40, ge, true},          // the 3-d aggregation's agg_0 (up3, c2)
      {{8, 5}, {3, 7, 11}, 12, Activation::None, true},  // 3-d, odd sizes
      // 128 outputs: enough weight panels per task that the first panel
      // packs each tile's B rows (run_tile_packing) on every SIMD width
      {{24, 40}, {30, 70}, 128, ge, true},
  };
  uint64_t seed = 5000;
  for (int threads : {1, 2}) {
    esm::set_num_threads(threads);
    for (const CatCase& k : cases) {
      std::string what = std::to_string(k.spatial.size()) + "-d parts";
      for (int64_t c : k.parts) what += " " + std::to_string(c);
      what += " -> " + std::to_string(k.cout) + ", " + std::to_string(threads) + " thread(s)";
      CAPTURE(what);
      const CatData d = make_cat(k, seed += 10);
      const Tensor f = conv_on_parts(k, d);
      const ops::ConvOp op = k.spatial.size() == 2 ? ops::ConvOp::Conv2d : ops::ConvOp::Conv3d;
      CHECK(ops::last_conv_path(op) == ops::ConvPath::PointwiseCat);
      CHECK(bit_equal(f, cat_then_conv(k, d, ops::PathPolicy::ForceFast)));
      CHECK(ops::last_conv_path(op) == ops::ConvPath::Pointwise);  // what it is compared with
      ESM_CHECK_CLOSE(f, cat_then_conv(k, d, ops::PathPolicy::ForceReference), 1e-5, 1e-5, what);
    }
  }
  esm::set_num_threads(2);
  CHECK(std::string(ops::conv_path_name(ops::ConvPath::PointwiseCat)) == "pointwise-cat");
  // The same tensor twice is a valid concatenation (rows that coincide), on
  // a team (above kParallelMinMacs) with enough panels to pack.
  for (int threads : {1, 2}) {
    esm::set_num_threads(threads);
    CAPTURE(threads);
    const CatCase twice{{32, 32}, {40, 70}, 72, ge, true};
    CatData d = make_cat(twice, 77);
    d.xs[1] = d.xs[0];
    CHECK(bit_equal(conv_on_parts(twice, d), cat_then_conv(twice, d, ops::PathPolicy::ForceFast)));
  }
  esm::set_num_threads(2);
}

namespace {
// A tensor whose last float ends right before an inaccessible page: a read
// past its end faults (ASan cannot see over-reads that stay inside the
// 64-byte rounding of an allocation).
struct PageEndTensor {
  void* map = nullptr;
  std::size_t len = 0;
  Tensor t;
  PageEndTensor(const Shape& s, uint64_t seed) {
    const std::size_t page = static_cast<std::size_t>(sysconf(_SC_PAGESIZE));
    const std::size_t bytes = static_cast<std::size_t>(s.numel()) * sizeof(float);
    const std::size_t data_pages = (bytes + page - 1) / page;
    len = (data_pages + 1) * page;
    map = mmap(nullptr, len, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
    REQUIRE(map != MAP_FAILED);
    uint8_t* guard = static_cast<uint8_t*>(map) + data_pages * page;
    REQUIRE(mprotect(guard, page, PROT_NONE) == 0);
    t = Tensor::view_of(esm::Buffer::borrow(guard - bytes, bytes), 0, s);
    const Tensor r = random_tensor(s, seed);
    std::memcpy(t.data<float>(), r.data<float>(), bytes);
  }
  ~PageEndTensor() { munmap(map, len); }
  PageEndTensor(const PageEndTensor&) = delete;
  PageEndTensor& operator=(const PageEndTensor&) = delete;
};
}  // namespace

TEST_CASE("1x1 conv of a concatenation: no part is read past its end") {
  // 47 x 61 = 2867 positions: a tail tile on every SIMD width; 16 and 32
  // channels keep each part's start 64-byte aligned at its page's end. The
  // parts are passed highest address first or not, whatever mmap returns,
  // and in both orders.
  const CatCase k{{16, 32}, {47, 61}, 128, Activation::GELU, true};
  PageEndTensor a(cat_part_shape(k, 16), 301), b(cat_part_shape(k, 32), 302);
  for (int threads : {1, 2}) {
    esm::set_num_threads(threads);
    for (const bool swap : {false, true}) {
      CAPTURE(threads);
      CAPTURE(swap);
      CatCase kk = k;
      CatData d = make_cat(kk, 303);
      d.xs = swap ? std::vector<Tensor>{b.t, a.t} : std::vector<Tensor>{a.t, b.t};
      if (swap) kk.parts = {32, 16};
      const Tensor f = conv_on_parts(kk, d);
      CHECK(ops::last_conv_path(ops::ConvOp::Conv2d) == ops::ConvPath::PointwiseCat);
      CHECK(bit_equal(f, cat_then_conv(kk, d, ops::PathPolicy::ForceFast)));
    }
  }
  esm::set_num_threads(2);
}

TEST_CASE("1x1 conv of a concatenation: when it runs on the parts, and the errors") {
  const CatCase k{{16, 16, 24}, {40, 70}, 16, Activation::GELU, true};
  const CatData d = make_cat(k, 91);
  auto fusable = [](const CatData& c) { return ops::conv1x1_of_cat_fusable(c.xs.data(), c.xs.size(), c.w.shape()); };
  {
    ops::ScopedPrecision fp32(ops::Precision::FP32);
    CHECK(fusable(d));
    {
      ops::ScopedPathPolicy ref(ops::PathPolicy::ForceReference);
      CHECK_FALSE(fusable(d));
    }
    {
      ops::ScopedPathPolicy fast(ops::PathPolicy::ForceFast);
      CHECK(fusable(d));
    }
    {
      ops::ScopedFusion off(false);
      CHECK_FALSE(fusable(d));
    }
    CatData three = d;  // not a 1x1 kernel
    three.w = random_tensor(Shape{16, 56, 3, 3}, 92);
    CHECK_FALSE(fusable(three));
    CatData fewer = d;  // weights for 48 of the 56 channels
    fewer.w = random_tensor(Shape{16, 48, 1, 1}, 93);
    CHECK_FALSE(fusable(fewer));
    CatData batch = d;  // batch 2
    for (Tensor& x : batch.xs) x = random_tensor(Shape{2, x.dim(1), 40, 70}, 94);
    CHECK_FALSE(fusable(batch));
    CatData ragged = d;  // parts of different sizes
    ragged.xs[2] = random_tensor(Shape{1, 24, 40, 71}, 95);
    CHECK_FALSE(fusable(ragged));
    CatData one = make_cat(CatCase{{1}, {10, 10}, 1, Activation::None, false}, 96);  // 1 -> 1: the depthwise path
    CHECK_FALSE(fusable(one));
    CHECK_FALSE(ops::conv1x1_of_cat_fusable(d.xs.data(), 0, d.w.shape()));
  }
  if (simd::best_bf16_kernel() != simd::Bf16Kernel::None) {
    // A conv that would run in bf16 runs on the made concatenation (forced kernel; 256+ channels).
    const CatData wide = make_cat(CatCase{{160, 160}, {12, 39}, 64, Activation::GELU, true}, 97);
    ops::ScopedPrecision bf16(ops::Precision::BF16);
    ops::ScopedBf16Kernel forced(simd::best_bf16_kernel());
    CHECK_FALSE(fusable(wide));
  } else {
    MESSAGE("no bf16 kernel on this machine: the bf16 rule of conv1x1_of_cat_fusable is not exercised");
  }
  ops::ConvOfCatParams p;
  Tensor y = Tensor::zeros(Shape{1, 16, 40, 70});
  CHECK_THROWS_WITH_AS(ops::conv1x1_of_cat(d.xs.data(), 0, d.w, &d.b, y, p), doctest::Contains("no input parts"),
                       esm::Error);
  CatData ragged = d;
  ragged.xs[1] = random_tensor(Shape{1, 16, 41, 70}, 98);
  CHECK_THROWS_WITH_AS(ops::conv1x1_of_cat(ragged.xs.data(), 3, d.w, &d.b, y, p),
                       doctest::Contains("does not concatenate"), esm::Error);
  const Tensor w48 = random_tensor(Shape{16, 48, 1, 1}, 99);
  CHECK_THROWS_WITH_AS(ops::conv1x1_of_cat(d.xs.data(), 3, w48, &d.b, y, p), doctest::Contains("does not take"),
                       esm::Error);
  const Tensor w3 = random_tensor(Shape{16, 56, 3, 3}, 100);
  CHECK_THROWS_WITH_AS(ops::conv1x1_of_cat(d.xs.data(), 3, w3, &d.b, y, p), doctest::Contains("not a 1x1 kernel"),
                       esm::Error);
  Tensor wrong = Tensor::zeros(Shape{1, 16, 40, 71});
  CHECK_THROWS_WITH_AS(ops::conv1x1_of_cat(d.xs.data(), 3, d.w, &d.b, wrong, p), doctest::Contains("output has shape"),
                       esm::Error);
  const Tensor bad_bias = random_tensor(Shape{15}, 101);
  CHECK_THROWS_AS(ops::conv1x1_of_cat(d.xs.data(), 3, d.w, &bad_bias, y, p), esm::Error);
  CatData batch = d;
  for (Tensor& x : batch.xs) x = random_tensor(Shape{2, x.dim(1), 40, 70}, 102);
  Tensor y2 = Tensor::zeros(Shape{2, 16, 40, 70});
  CHECK_THROWS_WITH_AS(ops::conv1x1_of_cat(batch.xs.data(), 3, d.w, &d.b, y2, p), doctest::Contains("batch 2"),
                       esm::Error);
  // The output may not be one of the parts (part 0 has the output's shape here), nor the weight or bias.
  Tensor part0 = d.xs[0];
  CHECK_THROWS_WITH_AS(ops::conv1x1_of_cat(d.xs.data(), 3, d.w, &d.b, part0, p),
                       doctest::Contains("must not share memory with part 0"), esm::Error);
  Tensor big_w = random_tensor(Shape{16, 44800, 1, 1}, 103);  // 16 x 44800 = 16 x 40 x 70 x 16 floats
  Tensor y_in_w = Tensor::view_of(big_w.buffer(), 0, Shape{1, 16, 40, 70});
  const Tensor w_over_y = Tensor::view_of(y_in_w.buffer(), 0, Shape{16, 56, 1, 1});
  CHECK_THROWS_WITH_AS(ops::conv1x1_of_cat(d.xs.data(), 3, w_over_y, &d.b, y_in_w, p),
                       doctest::Contains("must not share memory with the weight"), esm::Error);
  const Tensor b_over_y = Tensor::view_of(y_in_w.buffer(), 64, Shape{16});
  CHECK_THROWS_WITH_AS(ops::conv1x1_of_cat(d.xs.data(), 3, d.w, &b_over_y, y_in_w, p),
                       doctest::Contains("must not share memory with the bias"), esm::Error);
  // A part at an address that is not float-aligned (a borrowed buffer): not
  // fusable, and the op says why.
  std::vector<uint8_t> raw(static_cast<std::size_t>(16 * 40 * 70) * sizeof(float) + 8);
  const Tensor odd = Tensor::view_of(esm::Buffer::borrow(raw.data() + 1, raw.size() - 1), 0, Shape{1, 16, 40, 70},
                                     esm::DType::F32);
  CatData shifted = d;
  shifted.xs[0] = odd;
  CHECK_FALSE(fusable(shifted));
  CHECK_THROWS_WITH_AS(ops::conv1x1_of_cat(shifted.xs.data(), 3, d.w, &d.b, y, p),
                       doctest::Contains("float-aligned"), esm::Error);
}
