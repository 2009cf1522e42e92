// bench-layers: per-layer convolution microbenchmark at KITTI size (384x1248).
//
// For a list of real ESMStereo layer shapes (variants S, M, L: backbones,
// FeatUp, stems, matching head, 3D aggregation, ESM refinement), times the
// dispatcher's fast path (and the reference path for the small layers) and
// reports microseconds (median, min, max over repeated runs), GFLOP/s
// (2 x dense MACs / median time) and the percentage of this machine's FMA
// peak, which is measured in the same run with a register-only FMA loop on
// every thread (the same SIMD width the kernels use).
//
//   bench-layers [--threads N] [--reps R] [--filter SUBSTR] [--ref-max-gflop G] [--no-ref]
//   bench-layers --model S|M|L    the whole network once, its convs traced per shape
//   bench-layers --precision bf16 each layer in float32 and in bfloat16 (ops::Precision::BF16:
//                                 AMX or AVX512-BF16, whichever this CPU has), with the
//                                 bf16 kernel's peak measured in the same run by a
//                                 register-only tile / dot-product loop on every thread
//                                 (the kernel forced on every eligible layer; column
//                                 "auto": the path the automatic choice takes there);
//                                 with --model: the network in bf16 (automatic choice)
//
// Shapes are per image at batch 1 (the network runs both images through the
// backbone, stems and matching head; those layers count twice per frame).
#include <esm/esm.h>

#include "../examples/common/cli.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <functional>
#include <string>
#include <vector>

using esm::Activation;
using esm::Shape;
using esm::Tensor;
namespace ops = esm::ops;
namespace simd = esm::ops::simd;

namespace {

double now_s() {
  return std::chrono::duration<double>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

// Register-only FMA loop: as many independent accumulator chains per thread
// as the GEMM micro-kernel keeps (kMR x kNV: 24 where the ISA has 32 vector
// registers, 12 on AVX2's 16), so that the chains, the two operands and
// nothing else fit in registers. (24 chains on AVX2 spill to the stack and
// measure load/store throughput: about half the real peak on a Zen 3.)
constexpr int kPeakChains = simd::kMR * simd::kNV >= 24 ? 24 : 12;

double fma_peak_gflops(int threads) {
  double best = 0;
  for (int rep = 0; rep < 9; ++rep) {
    const int64_t iters = 10000000 * 24 / kPeakChains;  // ~40 ms per thread at full speed
    std::vector<float> sink(static_cast<std::size_t>(threads) * simd::kW, 0.0f);
    const double t0 = now_s();
#if defined(_OPENMP)
#pragma omp parallel num_threads(threads)
#endif
    {
      int tid = 0;
#if defined(_OPENMP)
      tid = omp_get_thread_num();
#endif
      // The chains live in named variables (an array of vectors may be kept
      // in memory by the compiler, which would measure store bandwidth).
      const simd::vf a = simd::vset(0.9999999f), b = simd::vset(1e-7f);
      simd::vf s = simd::vzero();
#define ESM_ACC(i) simd::vf c##i = simd::vset(0.001f * float(i + tid));
#define ESM_FMA(i) c##i = simd::vfma(c##i, a, b);
#define ESM_ADD(i) s = simd::vadd(s, c##i);
#define ESM_12(M) M(0) M(1) M(2) M(3) M(4) M(5) M(6) M(7) M(8) M(9) M(10) M(11)
#define ESM_24(M) ESM_12(M) M(12) M(13) M(14) M(15) M(16) M(17) M(18) M(19) M(20) M(21) M(22) M(23)
      if constexpr (kPeakChains == 24) {
        ESM_24(ESM_ACC)
        for (int64_t it = 0; it < iters; ++it) {
          ESM_24(ESM_FMA)
        }
        ESM_24(ESM_ADD)
      } else {
        ESM_12(ESM_ACC)
        for (int64_t it = 0; it < iters; ++it) {
          ESM_12(ESM_FMA)
        }
        ESM_12(ESM_ADD)
      }
#undef ESM_ACC
#undef ESM_FMA
#undef ESM_ADD
#undef ESM_12
#undef ESM_24
      simd::vstore(sink.data() + tid * simd::kW, s);
    }
    const double dt = now_s() - t0;
    float chk = 0;
    for (float v : sink) chk += v;
    if (chk == 12345.0f) std::printf(" ");  // keep the loop alive
    const double flops = double(threads) * double(iters) * double(kPeakChains) * simd::kW * 2.0;
    best = std::max(best, flops / dt * 1e-9);
  }
  return best;
}

// Register-only bf16 loop of kernel k on `threads` threads (ops/simd/bf16_conv.h), GFLOP/s.
double bf16_peak_gflops(simd::Bf16Kernel k, int threads) {
  if (k == simd::Bf16Kernel::None) return 0;
  const int64_t iters = k == simd::Bf16Kernel::Amx ? 2000000 : 10000000;
  const double per = k == simd::Bf16Kernel::Amx ? simd::detail::kAmxPeakMacsPerIter : simd::detail::kAvx512Bf16PeakMacsPerIter;
  double best = 0;
  for (int rep = 0; rep < 7; ++rep) {
    std::vector<float> sink(static_cast<std::size_t>(threads), 0.0f);
    const double t0 = now_s();
#if defined(_OPENMP)
#pragma omp parallel num_threads(threads)
#endif
    {
      int tid = 0;
#if defined(_OPENMP)
      tid = omp_get_thread_num();
#endif
      sink[static_cast<std::size_t>(tid)] = simd::detail::bf16_peak_loop(k, iters);
    }
    const double dt = now_s() - t0;
    if (sink[0] == 12345.0f) std::printf(" ");
    best = std::max(best, double(threads) * double(iters) * per * 2.0 / dt * 1e-9);
  }
  return best;
}

// PAIR: a 3x3 stride-1 conv and the 1x1 conv after it (cout -> cout, padding
// pad_b), as ESM's dm*.2 + dm*.3 run: fused where ops::conv3x3_conv1x1_fusable
// allows, which the path column shows.
enum class Kind { C2, DW, CT2, C3, CT3, PAIR };

struct Layer {
  const char* variants;  // which variants run it: "SML", "ML", "L", ...
  std::string name;
  Kind kind;
  int64_t cin, cout;
  std::vector<int64_t> in;  // (h, w) or (d, h, w)
  int k, stride, pad;
  Activation act;
  int pad_b = 0;  // PAIR: the 1x1 conv's padding
  // C2 / C3 1x1 convs of a concatenation: the channels of its parts. Run as
  // the model runs them (model::conv_of_cat_forward): on the parts where
  // ops::conv1x1_of_cat_fusable allows (path pointwise-cat), else the
  // concatenation made and then the conv, both timed.
  std::vector<int64_t> parts = {};
};

const Activation GE = Activation::GELU, SI = Activation::SiLU, R6 = Activation::ReLU6, RE = Activation::ReLU,
                 NO = Activation::None;

// Input 384x1248: 1/2 = 192x624, 1/4 = 96x312, 1/8 = 48x156, 1/16 = 24x78, 1/32 = 12x39.
std::vector<Layer> esmstereo_layers() {
  return {
      // Backbone (per image). S: mobilenetv2_100 (ReLU6), M/L: efficientnet_b2 (SiLU).
      {"SML", "bb.conv_stem 3->32 s2 @1/1", Kind::C2, 3, 32, {384, 1248}, 3, 2, 1, SI},
      {"SML", "bb.b0 dw3 32 @1/2", Kind::DW, 32, 32, {192, 624}, 3, 1, 1, SI},
      {"SML", "bb.b0 pw 32->16 @1/2", Kind::C2, 32, 16, {192, 624}, 1, 1, 0, NO},
      {"SML", "bb.b1.0 pw 16->96 @1/2", Kind::C2, 16, 96, {192, 624}, 1, 1, 0, R6},
      {"SML", "bb.b1.0 dw3 s2 96 @1/2", Kind::DW, 96, 96, {192, 624}, 3, 2, 1, R6},
      {"SML", "bb.b1 pwl 96->24 @1/4", Kind::C2, 96, 24, {96, 312}, 1, 1, 0, NO},
      {"SML", "bb.b1.1 pw 24->144 @1/4", Kind::C2, 24, 144, {96, 312}, 1, 1, 0, R6},
      {"SML", "bb.b1.1 dw3 144 @1/4", Kind::DW, 144, 144, {96, 312}, 3, 1, 1, R6},
      {"SML", "bb.b1.1 pwl 144->24 @1/4", Kind::C2, 144, 24, {96, 312}, 1, 1, 0, NO},
      {"ML", "bb.b2.0 dw5 s2 144 @1/4", Kind::DW, 144, 144, {96, 312}, 5, 2, 2, SI},
      // (the network runs this 48->288 expansion as two 48->144 halves, each
      // followed by its depthwise conv: Backbone::expand_depthwise)
      {"ML", "bb.b2.1 pw 48->144 (x2) @1/8", Kind::C2, 48, 144, {48, 156}, 1, 1, 0, SI},
      {"ML", "bb.b2.1 dw5 288 @1/8", Kind::DW, 288, 288, {48, 156}, 5, 1, 2, SI},
      {"ML", "bb.b2.1 pwl 288->48 @1/8", Kind::C2, 288, 48, {48, 156}, 1, 1, 0, NO},
      {"S", "bb.S.b2.1 pw 32->192 @1/8", Kind::C2, 32, 192, {48, 156}, 1, 1, 0, R6},
      {"S", "bb.S.b3.1 pw 64->384 @1/16", Kind::C2, 64, 384, {24, 78}, 1, 1, 0, R6},
      {"S", "bb.S.b3.1 pwl 384->64 @1/16", Kind::C2, 384, 64, {24, 78}, 1, 1, 0, NO},
      {"ML", "bb.b3.1 pw 88->528 @1/16", Kind::C2, 88, 528, {24, 78}, 1, 1, 0, SI},
      {"ML", "bb.b3.1 dw3 528 @1/16", Kind::DW, 528, 528, {24, 78}, 3, 1, 1, SI},
      {"ML", "bb.b3.1 pwl 528->88 @1/16", Kind::C2, 528, 88, {24, 78}, 1, 1, 0, NO},
      {"ML", "bb.b4.1 pw 120->720 @1/16", Kind::C2, 120, 720, {24, 78}, 1, 1, 0, SI},
      {"ML", "bb.b4.1 dw5 720 @1/16", Kind::DW, 720, 720, {24, 78}, 5, 1, 2, SI},
      {"ML", "bb.b4.1 pwl 720->120 @1/16", Kind::C2, 720, 120, {24, 78}, 1, 1, 0, NO},
      {"ML", "bb.b5.1 pw 208->1248 @1/32", Kind::C2, 208, 1248, {12, 39}, 1, 1, 0, SI},
      {"ML", "bb.b5.1 dw5 1248 @1/32", Kind::DW, 1248, 1248, {12, 39}, 5, 1, 2, SI},
      {"ML", "bb.b5.1 pwl 1248->208 @1/32", Kind::C2, 1248, 208, {12, 39}, 1, 1, 0, NO},
      // FeatUp (L, M): ConvTranspose2d 4x4 s2 p1 + BasicConv 3x3.
      {"ML", "featup.32_16 ct4 208->120 @1/32", Kind::CT2, 208, 120, {12, 39}, 4, 2, 1, GE},
      {"ML", "featup.32_16.conv2 240->240 @1/16", Kind::C2, 240, 240, {24, 78}, 3, 1, 1, GE},
      {"ML", "featup.16_8 ct4 240->48 @1/16", Kind::CT2, 240, 48, {24, 78}, 4, 2, 1, GE},
      {"ML", "featup.16_8.conv2 96->96 @1/8", Kind::C2, 96, 96, {48, 156}, 3, 1, 1, GE},
      {"L", "featup.8_4 ct4 96->24 @1/8", Kind::CT2, 96, 24, {48, 156}, 4, 2, 1, GE},
      {"L", "featup.conv4 48->48 @1/4", Kind::C2, 48, 48, {96, 312}, 3, 1, 1, GE},
      // Stems (per image): BasicConv 3x3 s2 -> Conv 3x3.
      {"ML", "stem_2.0 3->32 s2 @1/1", Kind::C2, 3, 32, {384, 1248}, 3, 2, 1, GE},
      {"ML", "stem_2.1 32->32 @1/2", Kind::C2, 32, 32, {192, 624}, 3, 1, 1, RE},
      {"ML", "stem_4.0 32->48 s2 @1/2", Kind::C2, 32, 48, {192, 624}, 3, 2, 1, GE},
      {"ML", "stem_4.1 48->48 @1/4", Kind::C2, 48, 48, {96, 312}, 3, 1, 1, RE},
      {"S", "S.stem_2.1 16->16 @1/2", Kind::C2, 16, 16, {192, 624}, 3, 1, 1, RE},
      {"S", "S.stem_16.1 40->40 @1/16", Kind::C2, 40, 40, {24, 78}, 3, 1, 1, RE},
      // Matching head (per image).
      {"L", "L.conv 96->64 @1/4", Kind::C2, 96, 64, {96, 312}, 3, 1, 1, GE},
      {"M", "M.conv 160->64 @1/8", Kind::C2, 160, 64, {48, 156}, 3, 1, 1, GE},
      {"S", "S.conv 136->64 @1/16", Kind::C2, 136, 64, {24, 78}, 3, 1, 1, GE},
      {"L", "L.desc 64->64 1x1 @1/4", Kind::C2, 64, 64, {96, 312}, 1, 1, 0, NO},
      {"S", "S.conv_f0 16->24 @1/2", Kind::C2, 16, 24, {192, 624}, 3, 1, 1, GE},
      // Cost volume stems and the 3D hourglass (L: D=48 at 1/4; M: D=24 at 1/8; S: D=12 at 1/16).
      {"L", "L.group_stem c3 32->8 48x96x312", Kind::C3, 32, 8, {48, 96, 312}, 3, 1, 1, GE},
      {"L", "L.agg c3 8->8 48x96x312", Kind::C3, 8, 8, {48, 96, 312}, 3, 1, 1, GE},
      {"L", "L.agg.conv1.0 c3 8->24 s2", Kind::C3, 8, 24, {48, 96, 312}, 3, 2, 1, GE},
      {"L", "L.agg.conv1.1 c3 24->24 24x48x156", Kind::C3, 24, 24, {24, 48, 156}, 3, 1, 1, GE},
      {"L", "L.agg.conv2.0 c3 24->40 s2", Kind::C3, 24, 40, {24, 48, 156}, 3, 2, 1, GE},
      {"L", "L.agg.conv2.1 c3 40->40 12x24x78", Kind::C3, 40, 40, {12, 24, 78}, 3, 1, 1, GE},
      {"L", "L.agg.conv3.1 c3 72->72 6x12x39", Kind::C3, 72, 72, {6, 12, 39}, 3, 1, 1, GE},
      {"L", "L.agg.conv3_up ct3 72->40 @6x12x39", Kind::CT3, 72, 40, {6, 12, 39}, 4, 2, 1, GE},
      {"L", "L.agg.agg_0.0 c3 1x1 80->40", Kind::C3, 80, 40, {12, 24, 78}, 1, 1, 0, GE, 0, {40, 40}},
      {"L", "L.agg.conv2_up ct3 40->24 @12x24x78", Kind::CT3, 40, 24, {12, 24, 78}, 4, 2, 1, GE},
      {"L", "L.agg.conv1_up ct3 24->1 @24x48x156", Kind::CT3, 24, 1, {24, 48, 156}, 4, 2, 1, NO},
      {"M", "M.group_stem c3 32->8 24x48x156", Kind::C3, 32, 8, {24, 48, 156}, 3, 1, 1, GE},
      {"S", "S.group_stem c3 32->8 12x24x78", Kind::C3, 32, 8, {12, 24, 78}, 3, 1, 1, GE},
      // ESM refinement, L's last step (1/2 -> 1/1) and its up_refinement at 1/1.
      {"L", "L.esm4.dm.0 1->32 5x5 p1 @1/2", Kind::C2, 1, 32, {192, 624}, 5, 1, 1, GE},
      {"L", "L.esm4.dm.1 32->32 @1/2", Kind::C2, 32, 32, {190, 622}, 3, 1, 1, GE},
      {"L", "L.esm4.dm.2+3 32->32, 1x1 p1 @1/2", Kind::PAIR, 32, 32, {190, 622}, 3, 1, 1, GE, 1},
      {"L", "L.esm4.spx.0 64->32 @1/2", Kind::C2, 64, 32, {192, 624}, 3, 1, 1, GE},
      {"L", "L.esm4.spx.1 32->16 @1/2", Kind::C2, 32, 16, {192, 624}, 3, 1, 1, GE},
      {"L", "L.esm4.upsampling 16->64 1x1 @1/2", Kind::C2, 16, 64, {192, 624}, 1, 1, 0, NO},
      {"L", "L.esm4.tail 16->1 @1/1", Kind::C2, 16, 1, {384, 1248}, 3, 1, 1, NO},
      {"L", "L.ref4.conv1.0 1->32 s2 @1/1", Kind::C2, 1, 32, {384, 1248}, 3, 2, 1, GE},
      {"L", "L.ref4.conv1.1 32->32 @1/2", Kind::C2, 32, 32, {192, 624}, 3, 1, 1, GE},
      {"L", "L.ref4.agg_1.0 96->32 1x1 @1/2", Kind::C2, 96, 32, {192, 624}, 1, 1, 0, GE, 0, {32, 32, 32}},
      {"L", "L.ref4.conv3_up ct4 32->32 @1/8", Kind::CT2, 32, 32, {48, 156}, 4, 2, 1, GE},
      {"L", "L.ref4.conv1_up ct4 32->1 @1/2", Kind::CT2, 32, 1, {192, 624}, 4, 2, 1, NO},
      // ShuffleMixer blocks of the first ESM step (L at 1/4).
      {"L", "L.fmblock dw7 16 @1/4", Kind::DW, 16, 16, {96, 312}, 7, 1, 3, NO},
      {"L", "L.fmblock mlp 8->16 1x1 @1/4", Kind::C2, 8, 16, {96, 312}, 1, 1, 0, SI},
      {"L", "L.fmblock conv.0 16->32 @1/4", Kind::C2, 16, 32, {96, 312}, 3, 1, 1, SI},
  };
}

Tensor random_tensor(const Shape& s, uint64_t seed, float scale) {
  Tensor t = Tensor::zeros(s);
  float* p = t.data<float>();
  uint64_t z = seed * 0x9E3779B97F4A7C15ull + 1;
  for (int64_t i = 0; i < t.numel(); ++i) {
    z ^= z << 13;
    z ^= z >> 7;
    z ^= z << 17;
    p[i] = scale * (static_cast<float>(static_cast<int64_t>(z >> 40) - (int64_t(1) << 23)) / float(1 << 23));
  }
  return t;
}

struct Prepared {
  Tensor x, w, b, y;
  int64_t macs = 0;
  std::function<void()> run;
  // PAIR: the 3x3 conv alone, and the 1x1 conv's MACs (the table reports
  // the 1x1 conv's share as the pair's time minus the 3x3 conv's).
  std::function<void()> run_first;
  int64_t macs_second = 0;
};

Prepared prepare(const Layer& L) {
  Prepared P;
  const bool three = L.kind == Kind::C3 || L.kind == Kind::CT3;
  const bool tr = L.kind == Kind::CT2 || L.kind == Kind::CT3;
  const int64_t groups = L.kind == Kind::DW ? L.cin : 1;
  const int64_t k = L.k;
  Shape xs = three ? Shape{1, L.cin, L.in[0], L.in[1], L.in[2]} : Shape{1, L.cin, L.in[0], L.in[1]};
  Shape ws = three ? (tr ? Shape{L.cin, L.cout, k, k, k} : Shape{L.cout, L.cin, k, k, k})
                   : (tr ? Shape{L.cin, L.cout / groups, k, k} : Shape{L.cout, L.cin / groups, k, k});
  const int64_t kk = three ? k * k * k : k * k;
  P.x = random_tensor(xs, 1, 1.0f);
  P.w = random_tensor(ws, 2, 1.0f / std::sqrt(float((L.cin / groups) * kk)));
  P.b = random_tensor(Shape{L.cout}, 3, 0.25f);
  Shape ys;
  switch (L.kind) {
    case Kind::C2:
    case Kind::DW: {
      ops::Conv2dParams p;
      p.stride_h = p.stride_w = L.stride;
      p.pad_h = p.pad_w = L.pad;
      p.groups = int(groups);
      p.act = L.act;
      ys = ops::conv2d_output_shape(xs, ws, p);
      P.y = Tensor::zeros(ys);
      // A conv's bf16 packing persists between its runs, as in the network
      // (ConvLayer::bf16_cache): timed bf16 runs do not repack the weights.
      auto cache = std::make_shared<ops::Bf16WeightCache>();
      P.run = [x = P.x, w = P.w, b = P.b, y = P.y, p, cache]() mutable {
        ops::detail::conv2d_dispatch(x, w, &b, y, p, cache.get());
      };
      break;
    }
    case Kind::PAIR: {
      ops::Conv2dParams pa, pb;
      pa.pad_h = pa.pad_w = L.pad;
      pa.act = L.act;
      pb.pad_h = pb.pad_w = L.pad_b;
      pb.act = L.act;
      const Shape mid = ops::conv2d_output_shape(xs, ws, pa);
      const Tensor wb = random_tensor(Shape{L.cout, L.cout, 1, 1}, 4, 1.0f / std::sqrt(float(L.cout)));
      const Tensor bb = random_tensor(Shape{L.cout}, 5, 0.25f);
      ys = ops::conv2d_output_shape(mid, wb.shape(), pb);
      P.y = Tensor::zeros(ys);
      Tensor h = Tensor::zeros(mid);
      P.run = [x = P.x, w = P.w, b = P.b, y = P.y, h, wb, bb, pa, pb]() mutable {
        if (ops::conv3x3_conv1x1_fusable(x.shape(), w.shape(), pa, wb.shape(), pb)) {
          ops::fused_conv3x3_conv1x1(x, w, &b, pa, wb, &bb, pb, y);
        } else {
          ops::conv2d(x, w, &b, h, pa);
          ops::conv2d(h, wb, &bb, y, pb);
        }
      };
      P.run_first = [x = P.x, w = P.w, b = P.b, h, pa]() mutable { ops::conv2d(x, w, &b, h, pa); };
      P.macs_second = ys.numel() * L.cout;
      P.macs = mid.numel() * L.cin * kk + P.macs_second;
      break;
    }
    case Kind::CT2: {
      ops::ConvTranspose2dParams p;
      p.stride_h = p.stride_w = L.stride;
      p.pad_h = p.pad_w = L.pad;
      p.act = L.act;
      ys = ops::conv_transpose2d_output_shape(xs, ws, p);
      P.y = Tensor::zeros(ys);
      P.run = [x = P.x, w = P.w, b = P.b, y = P.y, p]() mutable { ops::conv_transpose2d(x, w, &b, y, p); };
      break;
    }
    case Kind::C3: {
      ops::Conv3dParams p;
      p.stride_d = p.stride_h = p.stride_w = L.stride;
      p.pad_d = p.pad_h = p.pad_w = L.pad;
      p.act = L.act;
      ys = ops::conv3d_output_shape(xs, ws, p);
      P.y = Tensor::zeros(ys);
      auto cache = std::make_shared<ops::Bf16WeightCache>();  // as for conv2d above
      P.run = [x = P.x, w = P.w, b = P.b, y = P.y, p, cache]() mutable {
        ops::detail::conv3d_dispatch(x, w, &b, y, p, cache.get());
      };
      break;
    }
    case Kind::CT3: {
      ops::ConvTranspose3dParams p;
      p.stride_d = p.stride_h = p.stride_w = L.stride;
      p.pad_d = p.pad_h = p.pad_w = L.pad;
      p.act = L.act;
      ys = ops::conv_transpose3d_output_shape(xs, ws, p);
      P.y = Tensor::zeros(ys);
      P.run = [x = P.x, w = P.w, b = P.b, y = P.y, p]() mutable { ops::conv_transpose3d(x, w, &b, y, p); };
      break;
    }
  }
  if (!L.parts.empty()) {  // a 1x1 conv of a concatenation: the parts, and the conv run as the model runs it
    std::vector<Tensor> xp;
    Shape ps = xs;
    for (std::size_t i = 0; i < L.parts.size(); ++i) {
      ps[1] = L.parts[i];
      xp.push_back(random_tensor(ps, 10 + i, 1.0f));
    }
    auto conv = P.run;  // the conv on P.x, which holds the concatenation
    ops::ConvOfCatParams cp;
    cp.act = L.act;
    P.run = [xp, x = P.x, w = P.w, b = P.b, y = P.y, cp, conv]() mutable {
      if (ops::conv1x1_of_cat_fusable(xp.data(), xp.size(), w.shape())) {
        ops::conv1x1_of_cat(xp.data(), xp.size(), w, &b, y, cp);
      } else {
        ops::concat(xp.data(), xp.size(), x);
        conv();
      }
    };
  }
  if (L.kind != Kind::PAIR)  // (a pair's MACs are both convs', set above)
    P.macs = tr ? xs.numel() * (L.cout / groups) * kk : ys.numel() * (L.cin / groups) * kk;
  return P;
}

struct Stats {
  double med = 0, mn = 0, mx = 0;
};
Stats time_runs(const std::function<void()>& f, int reps) {
  std::vector<double> t;
  for (int r = 0; r < reps; ++r) {
    const double t0 = now_s();
    f();
    t.push_back(now_s() - t0);
  }
  std::sort(t.begin(), t.end());
  Stats s;
  s.med = t[t.size() / 2];
  s.mn = t.front();
  s.mx = t.back();
  return s;
}

// --model V: the whole network (synthetic weights, gwc) on a 1248x384 pair;
// the second inference is traced and its convolutions reported by shape.
struct TraceRow {
  std::string key;
  ops::ConvPath path = ops::ConvPath::None;
  int calls = 0;
  double seconds = 0, macs = 0;
};
struct TraceLog {
  std::vector<TraceRow> rows;
  void add(const ops::ConvCallInfo& i) {
    const char* kind = i.op == ops::ConvOp::Conv2d            ? "c2"
                       : i.op == ops::ConvOp::ConvTranspose2d ? "ct2"
                       : i.op == ops::ConvOp::Conv3d          ? "c3"
                                                              : "ct3";
    const std::string key = std::string(kind) + " x" + i.x.str() + " w" + i.w.str() + " s" +
                            std::to_string(i.stride[2]) + " p" + std::to_string(i.pad[2]) +
                            (i.groups > 1 ? " g" + std::to_string(i.groups) : std::string());
    for (TraceRow& r : rows)
      if (r.key == key) {
        ++r.calls;
        r.seconds += i.seconds;
        r.macs += double(i.macs);
        return;
      }
    rows.push_back(TraceRow{key, i.path, 1, i.seconds, double(i.macs)});
  }
};

int run_model(const std::string& v, double peak, ops::Precision prec) {
  esm::ModelConfig cfg;
  if (v == "S") cfg.variant = esm::Variant::S;
  else if (v == "M") cfg.variant = esm::Variant::M;
  else if (v == "L") cfg.variant = esm::Variant::L;
  else {
    std::fprintf(stderr, "--model takes S, M or L\n");
    return 2;
  }
  esm::Model m = esm::Model::synthetic(cfg);
  m.set_precision(prec);
  esm::Image a;
  a.width = 1248, a.height = 384, a.channels = 3;
  a.pixels.resize(std::size_t(1248) * 384 * 3);
  for (std::size_t i = 0; i < a.pixels.size(); ++i) a.pixels[i] = uint8_t((i * 7919u) % 251u);
  esm::Image b = a;
  for (std::size_t i = 0; i < b.pixels.size(); ++i) b.pixels[i] = uint8_t((i * 7919u + 13u) % 251u);
  double t0 = now_s();
  m.infer(a, b);
  const double first = now_s() - t0;
  TraceLog log;
  ops::set_conv_trace([](void* u, const ops::ConvCallInfo& i) { static_cast<TraceLog*>(u)->add(i); }, &log);
  t0 = now_s();
  m.infer(a, b);
  const double second = now_s() - t0;
  ops::set_conv_trace(nullptr);
  double ct = 0, cm = 0;
  for (const TraceRow& r : log.rows) ct += r.seconds, cm += r.macs;
  std::sort(log.rows.begin(), log.rows.end(), [](const TraceRow& x, const TraceRow& y) { return x.seconds > y.seconds; });
  std::printf("precision %s; ", ops::precision_name(prec));
  std::printf("model %s-gwc 1248x384: first infer %.1f ms, second %.1f ms; convolutions %.1f ms, %.2f GFLOP, %.1f "
              "GFLOP/s (%.0f%% of peak)\n",
              v.c_str(), first * 1e3, second * 1e3, ct * 1e3, 2 * cm * 1e-9, 2 * cm * 1e-9 / ct,
              100.0 * 2 * cm * 1e-9 / ct / peak);
  std::printf("%9s %5s %8s %7s %6s  %-16s %s\n", "ms", "calls", "GFLOP", "GF/s", "%peak", "path", "conv");
  for (const TraceRow& r : log.rows) {
    const double gf = 2 * r.macs * 1e-9;
    std::printf("%9.2f %5d %8.3f %7.1f %5.0f%%  %-16s %s\n", r.seconds * 1e3, r.calls, gf, gf / r.seconds,
                100.0 * gf / r.seconds / peak, ops::conv_path_name(r.path), r.key.c_str());
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  esm_cli::ensure_bounded_omp_wait(argv);
  int threads = esm::num_threads(), reps = 5;
  double ref_max_gflop = 0.15;
  std::string filter, model_variant;
  ops::Precision prec = ops::Precision::FP32;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    auto next = [&]() -> const char* {
      if (i + 1 >= argc) {
        std::fprintf(stderr, "missing value after %s\n", a.c_str());
        std::exit(2);
      }
      return argv[++i];
    };
    if (a == "--threads") threads = std::atoi(next());
    else if (a == "--reps") reps = std::max(1, std::atoi(next()));
    else if (a == "--filter") filter = next();
    else if (a == "--ref-max-gflop") ref_max_gflop = std::atof(next());
    else if (a == "--no-ref") ref_max_gflop = -1;
    else if (a == "--model") model_variant = next();
    else if (a == "--precision") {
      try {
        prec = ops::parse_precision(next(), "--precision");
      } catch (const esm::Error& e) {
        std::fprintf(stderr, "%s\n", e.what());
        return 2;
      }
    } else {
      std::fprintf(stderr,
                   "usage: bench-layers [--threads N] [--reps R] [--filter SUBSTR] [--ref-max-gflop G] [--no-ref] "
                   "[--model S|M|L] [--precision fp32|bf16]\n");
      return 2;
    }
  }
  esm::set_num_threads(threads);
  std::printf("esm bench-layers: SIMD %s (%d floats), micro-tile %dx%d, %d thread(s)\n", simd::isa_name(), simd::kW,
              simd::kMR, simd::kNR, threads);
  {
    double l1 = 0, l5 = 0;
    if (FILE* f = std::fopen("/proc/loadavg", "r")) {
      if (std::fscanf(f, "%lf %lf", &l1, &l5) != 2) l1 = l5 = 0;
      std::fclose(f);
    }
    const char* wp = std::getenv("OMP_WAIT_POLICY");
    std::printf("load average %.2f (1 min), %s%s\n", l1, esm_cli::omp_wait_summary().c_str(),
                l1 > 1.5 && !(wp && (wp[0] == 'p' || wp[0] == 'P'))
                    ? "  [busy machine: OMP_WAIT_POLICY=passive keeps idle threads off the shared cores]"
                    : "");
  }
  const double peak1 = fma_peak_gflops(1);
  const double peak = threads > 1 ? fma_peak_gflops(threads) : peak1;
  std::printf("measured FMA peak (best of 9): %.1f GFLOP/s on 1 thread, %.1f GFLOP/s on %d thread(s)\n", peak1, peak,
              threads);
  std::printf("GFLOP = 2 x dense MACs; GF/s med/best from the median/min time; %%peak = best GF/s / peak on %d "
              "thread(s)\n",
              threads);
  const simd::Bf16Kernel bk = simd::best_bf16_kernel();
  double bpeak = 0;
  if (prec == ops::Precision::BF16) {
    std::printf("CPU features: %s; bf16 kernel: %s\n", simd::cpu_features().str().c_str(), simd::bf16_kernel_name(bk));
    bpeak = bf16_peak_gflops(bk, threads);
    if (bpeak > 0)
      std::printf("measured %s bf16 peak (register-only loop, best of 7): %.2f TFLOP/s on %d thread(s)\n",
                  simd::bf16_kernel_name(bk), bpeak * 1e-3, threads);
    else
      std::printf("no bf16 kernel on this CPU: --precision bf16 runs float32\n");
  }
  if (!model_variant.empty()) {
    // %peak: of the bf16 kernel's peak under --precision bf16
    return run_model(model_variant, prec == ops::Precision::BF16 && bpeak > 0 ? bpeak : peak, prec);
  }
  if (prec == ops::Precision::BF16) {
    // bf16 table: every layer in float32 and in bf16, same inputs, interleaved.
    // The bf16 kernel is forced (ScopedBf16Kernel) so that every eligible
    // layer is timed on it; "auto" is the path the automatic choice takes
    // (ops::bf16_kernel_for), and the auto sum adds the time of that path.
    std::printf("%-38s %-4s %-12s %-12s %7s %9s %9s %9s %7s %6s %9s %7s\n", "layer", "var", "bf16 path", "auto",
                "GFLOP", "bf16_med", "bf16_min", "fp32_min", "TF/s", "%amx", "fp32GF/s", "speedup");
    double sf = 0, s16 = 0, s32 = 0, sauto = 0;
    for (const Layer& L : esmstereo_layers()) {
      if (!filter.empty() && L.name.find(filter) == std::string::npos) continue;
      Prepared P = prepare(L);
      const double gflop = 2.0 * double(P.macs) * 1e-9;
      const ops::ConvOp op = L.kind == Kind::CT2   ? ops::ConvOp::ConvTranspose2d
                             : L.kind == Kind::C3  ? ops::ConvOp::Conv3d
                             : L.kind == Kind::CT3 ? ops::ConvOp::ConvTranspose3d
                                                   : ops::ConvOp::Conv2d;
      const int r = gflop > 5.0 ? std::max(3, reps / 2) : reps;
      Stats b16, f32;
      ops::ConvPath path, auto_path, fp32_path;
      {
        ops::ScopedPrecision sp(ops::Precision::FP32);
        P.run();
        fp32_path = ops::last_conv_path(op);
        f32 = time_runs(P.run, r);
      }
      {
        ops::ScopedPrecision sp(ops::Precision::BF16);
        P.run();
        auto_path = ops::last_conv_path(op);
      }
      {
        ops::ScopedPrecision sp(ops::Precision::BF16);
        ops::ScopedBf16Kernel kern(bk);
        P.run();
        path = ops::last_conv_path(op);
        b16 = time_runs(P.run, r);
      }
      sf += gflop, s16 += b16.mn, s32 += f32.mn;
      sauto += auto_path == path ? b16.mn : auto_path == fp32_path ? f32.mn : 0.0;
      std::printf("%-38s %-4s %-12s %-12s %7.3f %9.0f %9.0f %9.0f %7.3f %5.0f%% %9.1f %6.2fx\n", L.name.c_str(),
                  L.variants, ops::conv_path_name(path), ops::conv_path_name(auto_path), gflop, b16.med * 1e6,
                  b16.mn * 1e6, f32.mn * 1e6, gflop / b16.mn * 1e-3, bpeak > 0 ? 100.0 * gflop / b16.mn / bpeak : 0.0,
                  gflop / f32.mn, f32.mn / b16.mn);
      std::fflush(stdout);
    }
    if (s16 > 0)
      std::printf("all listed layers: %.2f GFLOP, best sums bf16 %.1f ms (%.3f TFLOP/s, %.1f%% of the bf16 peak), "
                  "fp32 %.1f ms; speedup %.2fx; the automatic choice %.1f ms (%.2fx of fp32's speed)\n",
                  sf, s16 * 1e3, sf / s16 * 1e-3, bpeak > 0 ? 100.0 * sf / s16 / bpeak : 0.0, s32 * 1e3, s32 / s16,
                  sauto * 1e3, sauto > 0 ? s32 / sauto : 0.0);
    return 0;
  }
  std::printf("%-38s %-4s %-16s %7s %9s %9s %9s %7s %7s %6s %9s %7s\n", "layer", "var", "path", "GFLOP", "med_us",
              "min_us", "max_us", "GF/s", "best", "%peak", "ref_us", "speedup");
  double sum_flop = 0, sum_t = 0, sum_tb = 0;
  // The per-layer criterion: dense (groups 1, forward) convs with at
  // least 32 input and output channels, best GFLOP/s against the FMA peak.
  std::vector<std::pair<std::string, double>> dense32;
  for (const Layer& L : esmstereo_layers()) {
    if (!filter.empty() && L.name.find(filter) == std::string::npos) continue;
    Prepared P = prepare(L);
    const double gflop = 2.0 * double(P.macs) * 1e-9;
    P.run();  // warm-up (scratch buffers, caches)
    const ops::ConvOp op = L.kind == Kind::CT2   ? ops::ConvOp::ConvTranspose2d
                           : L.kind == Kind::C3  ? ops::ConvOp::Conv3d
                           : L.kind == Kind::CT3 ? ops::ConvOp::ConvTranspose3d
                                                 : ops::ConvOp::Conv2d;
    const ops::ConvPath path = ops::last_conv_path(op);
    const int r = gflop > 5.0 ? std::max(3, reps / 2) : reps;
    const Stats s = time_runs(P.run, r);
    sum_flop += gflop;
    sum_t += s.med;
    sum_tb += s.mn;
    char refbuf[32] = "-", spbuf[32] = "-";
    if (ref_max_gflop >= 0 && gflop <= ref_max_gflop) {
      ops::ScopedPathPolicy ref(ops::PathPolicy::ForceReference);
      const Stats rs = time_runs(P.run, 1);
      std::snprintf(refbuf, sizeof refbuf, "%.0f", rs.med * 1e6);
      std::snprintf(spbuf, sizeof spbuf, "%.0fx", rs.med / s.med);
    }
    std::printf("%-38s %-4s %-16s %7.3f %9.0f %9.0f %9.0f %7.1f %7.1f %5.0f%% %9s %7s\n", L.name.c_str(), L.variants,
                ops::conv_path_name(path), gflop, s.med * 1e6, s.mn * 1e6, s.mx * 1e6, gflop / s.med, gflop / s.mn,
                100.0 * gflop / s.mn / peak, refbuf, spbuf);
    std::fflush(stdout);
    if ((L.kind == Kind::C2 || L.kind == Kind::C3) && L.cin >= 32 && L.cout >= 32) dense32.emplace_back(L.name, gflop / s.mn);
    if (P.run_first) {
      // The 1x1 conv of a pair: what it adds to the 3x3 conv's time (best
      // times, the 3x3 conv alone timed right after the pair). It counts
      // among the dense convs; the 3x3 conv is its own row elsewhere.
      P.run_first();
      const Stats f = time_runs(P.run_first, r);
      // (a difference under 1% of the pair's time is timing noise: not counted)
      const double g2 = 2.0 * double(P.macs_second) * 1e-9, dt = s.mn - f.mn;
      const bool resolved = dt > 0.01 * s.mn;
      const double gfs = resolved ? g2 / dt : 0.0;
      std::printf("  %-36s %-4s %-16s %7.3f  the 3x3 conv alone: min %.0f us; the pair adds %.0f us: %.1f GF/s, "
                  "%.0f%%\n",
                  "(its 1x1 conv, in the pair)", L.variants, "", g2, f.mn * 1e6, dt * 1e6, gfs, 100.0 * gfs / peak);
      if (resolved && L.cin >= 32 && L.cout >= 32) dense32.emplace_back(L.name + " (the 1x1 conv)", gfs);
    }
  }
  const double peak_after = fma_peak_gflops(threads);
  std::printf("FMA peak re-measured after the table: %.1f GFLOP/s on %d thread(s)%s\n", peak_after, threads,
              peak_after > 1.1 * peak ? "  [higher: the machine was busier during the first measurement]" : "");
  if (!dense32.empty()) {  // against the higher of the two peak measurements (the stricter test)
    const double pk = std::max(peak, peak_after);
    int ok = 0;
    std::string below;
    for (const auto& d : dense32) {
      if (d.second >= 0.6 * pk) {
        ++ok;
      } else {
        char b[160];
        std::snprintf(b, sizeof b, "\n  %-38s %5.0f%%", d.first.c_str(), 100.0 * d.second / pk);
        below += b;
      }
    }
    std::printf("dense convs with >= 32 input and output channels: %d of %zu reach 60%% of the FMA peak (%.1f GFLOP/s)%s%s\n",
                ok, dense32.size(), pk, below.empty() ? "" : "; below it:", below.c_str());
  }
  if (sum_t > 0)
    std::printf("all listed layers: %.2f GFLOP, median sum %.1f ms (%.1f GFLOP/s), best sum %.1f ms (%.1f GFLOP/s, "
                "%.0f%% of peak)\n",
                sum_flop, sum_t * 1e3, sum_flop / sum_t, sum_tb * 1e3, sum_flop / sum_tb, 100.0 * sum_flop / sum_tb / peak);
  return 0;
}
