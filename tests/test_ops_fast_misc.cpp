// Fast paths of the non-convolution ops against their reference paths, and
// the uninitialised arena allocations the model uses for outputs an op
// overwrites completely.
//
// Tolerances: the elementwise fast paths (binary Add/Mul on same-shape
// operands, add_inplace of a same-shape tensor, scale) do the same single
// float operation per element as the reference: they must be bit-identical
// (tolerance 0). pixel_shuffle's fast path is a permutation: exact without an
// activation and for ReLU/ReLU6; with GELU/SiLU/Sigmoid it uses the SIMD
// epilogue of the conv fast paths, |fast - ref| <= 1e-6 + 1e-6 |ref|
// (that epilogue is within 4.8e-7 of the scalar functions, test_ops_fast).
// gwc_volume's and norm_corr_volume's fast paths do the reference's
// arithmetic in a vectorisable order (same operations per element):
// bit-identical. squeeze_excite's fast
// path sums the channel mean in double with 8 partial sums instead of one
// chain: the float mean may differ in its last bit, so
// |fast - ref| <= 1e-6 + 1e-6 |ref| (a wrong gate moves outputs by >1e-2). The model run from a NaN-poisoned arena (ESM_ARENA_POISON)
// must equal, bit for bit, the run without an arena (all outputs
// zero-initialised): any op that leaves part of an uninitialised output
// unwritten would put NaN (or a different value) into the result.
#include "support/model_golden.h"
#include "support/random.h"

#include <cmath>
#include <cstdlib>
#include <vector>

using esm::Shape;
using esm::Tensor;
namespace ops = esm::ops;

namespace {

// Arena::alloc_uninit reads ESM_ARENA_POISON once, at its first call in the
// process: set it before main.
const bool kPoisonSet = setenv("ESM_ARENA_POISON", "1", 1) == 0;

using esm_test::random_tensor;

// Small and large (parallel) sizes, odd lengths (vector tails).
const Shape kShapes[] = {Shape{1, 3, 5, 7}, Shape{1, 24, 96, 312}, Shape{2, 3, 4, 5, 6}, Shape{17}};

}  // namespace

TEST_CASE("fast binary add/mul equals the reference bit for bit") {
  uint64_t seed = 1;
  for (const Shape& s : kShapes) {
    CAPTURE(s.str());
    const Tensor a = random_tensor(s, seed++), b = random_tensor(s, seed++);
    for (ops::BinaryOp op : {ops::BinaryOp::Add, ops::BinaryOp::Mul}) {
      Tensor want = Tensor::zeros(s), got = Tensor::zeros(s);
      ops::binary_ref(a, b, want, op);
      ops::binary(a, b, got, op);
      ESM_CHECK_CLOSE(got, want, 0.0, 0.0, "binary");
      // Aliased output (y == a), as the reference allows.
      Tensor y = a.clone();
      ops::binary(y, b, y, op);
      ESM_CHECK_CLOSE(y, want, 0.0, 0.0, "binary aliased");
    }
  }
  // Broadcast operands (parallel rows): the reference's result, bit for bit.
  struct B {
    Shape a, b;
  };
  const B bcases[] = {{Shape{1, 4, 3, 8, 9}, Shape{1, 4, 1, 8, 9}},      // the attention multiply, small
                      {Shape{1, 32, 12, 24, 78}, Shape{1, 32, 1, 24, 78}},  // the same, parallel
                      {Shape{2, 5, 6, 300}, Shape{1, 5, 6, 1}},           // b broadcast along the row
                      {Shape{3, 1, 200}, Shape{4, 200}},                   // both broadcast, ranks differ
                      {Shape{7, 9}, Shape{9}}};
  for (const B& c : bcases)
    for (ops::BinaryOp op : {ops::BinaryOp::Add, ops::BinaryOp::Mul}) {
      CAPTURE(c.a.str());
      CAPTURE(c.b.str());
      const Tensor a = random_tensor(c.a, seed++), b = random_tensor(c.b, seed++);
      const Shape out = ops::binary_output_shape(c.a, c.b);
      Tensor want = Tensor::zeros(out), got = Tensor::full(out, 1e30f);
      ops::binary_ref(a, b, want, op);
      ops::binary(a, b, got, op);
      ESM_CHECK_CLOSE(got, want, 0.0, 0.0, "binary broadcast");
      Tensor got2 = Tensor::full(out, 1e30f);  // operands swapped
      ops::binary_ref(b, a, want, op);
      ops::binary(b, a, got2, op);
      ESM_CHECK_CLOSE(got2, want, 0.0, 0.0, "binary broadcast swapped");
    }
  // Shape errors are still the reference's.
  Tensor bad = Tensor::zeros(Shape{2, 3});
  CHECK_THROWS_AS(ops::binary(random_tensor(Shape{2, 3}, 1), random_tensor(Shape{2, 4}, 2), bad, ops::BinaryOp::Add),
                  esm::Error);
}

TEST_CASE("fast add_inplace and scale equal the reference bit for bit") {
  uint64_t seed = 100;
  for (const Shape& s : kShapes) {
    CAPTURE(s.str());
    const Tensor y0 = random_tensor(s, seed++), x = random_tensor(s, seed++);
    Tensor want = y0.clone(), got = y0.clone();
    ops::add_inplace_ref(want, x);
    ops::add_inplace(got, x);
    ESM_CHECK_CLOSE(got, want, 0.0, 0.0, "add_inplace");
    Tensor sw = Tensor::zeros(s), sg = Tensor::zeros(s);
    ops::scale_ref(x, sw, 4.0f);
    ops::scale(x, sg, 4.0f);
    ESM_CHECK_CLOSE(sg, sw, 0.0, 0.0, "scale");
  }
  // Broadcast x (reference path).
  const Tensor x = random_tensor(Shape{1, 5, 1, 1}, 3);
  Tensor want = random_tensor(Shape{1, 5, 6, 7}, 4), got = want.clone();
  ops::add_inplace_ref(want, x);
  ops::add_inplace(got, x);
  ESM_CHECK_CLOSE(got, want, 0.0, 0.0, "add_inplace broadcast");
  // Errors are still the reference's.
  Tensor bad = Tensor::zeros(Shape{1, 5, 6, 8});
  CHECK_THROWS_AS(ops::add_inplace(bad, random_tensor(Shape{1, 5, 6, 7}, 5)), esm::Error);
}

TEST_CASE("fast pixel_shuffle equals the reference") {
  const esm::Activation acts[] = {esm::Activation::None, esm::Activation::ReLU, esm::Activation::ReLU6,
                                  esm::Activation::GELU, esm::Activation::SiLU, esm::Activation::Sigmoid};
  struct C {
    Shape x;
    int r;
  };
  const C cases[] = {{Shape{1, 16, 5, 7}, 2}, {Shape{2, 32, 3, 9}, 4}, {Shape{1, 64, 24, 78}, 4}, {Shape{1, 3, 4, 4}, 1},
                     {Shape{1, 18, 33, 17}, 3}};
  uint64_t seed = 300;
  for (const C& c : cases)
    for (esm::Activation a : acts) {
      CAPTURE(c.x.str());
      CAPTURE(c.r);
      CAPTURE(static_cast<int>(a));
      const Tensor x = random_tensor(c.x, seed++, 4.0f);
      ops::PixelShuffleParams p;
      p.upscale = c.r;
      p.act = a;
      const Tensor want = ops::pixel_shuffle_ref(x, p);
      Tensor got = Tensor::full(want.shape(), 1e30f);
      ops::pixel_shuffle(x, got, p);
      const bool exact = a == esm::Activation::None || a == esm::Activation::ReLU || a == esm::Activation::ReLU6;
      ESM_CHECK_CLOSE(got, want, exact ? 0.0 : 1e-6, exact ? 0.0 : 1e-6, "pixel_shuffle");
    }
}

TEST_CASE("fast gwc_volume equals the reference bit for bit") {
  struct C {
    Shape f;
    int groups, max_disp;
  };
  // max_disp > W: planes that are all zero; odd widths: vector tails.
  const C cases[] = {{Shape{1, 64, 6, 19}, 32, 12}, {Shape{1, 32, 5, 7}, 32, 9}, {Shape{2, 8, 4, 33}, 4, 5},
                     {Shape{1, 96, 24, 78}, 32, 48}};
  uint64_t seed = 500;
  for (const C& c : cases) {
    CAPTURE(c.f.str());
    const Tensor l = random_tensor(c.f, seed++), r = random_tensor(c.f, seed++);
    ops::GwcVolumeParams p;
    p.groups = c.groups;
    p.max_disp = c.max_disp;
    const Tensor want = ops::gwc_volume_ref(l, r, p);
    Tensor got = Tensor::full(want.shape(), 1e30f);
    ops::gwc_volume(l, r, got, p);
    ESM_CHECK_CLOSE(got, want, 0.0, 0.0, "gwc_volume");
  }
}

TEST_CASE("fast norm_corr_volume (whole and in slices) equals the reference bit for bit") {
  struct C {
    Shape f;
    int max_disp;
  };
  // max_disp > W: planes that are all zero; odd widths: vector tails; N = 2.
  const C cases[] = {{Shape{1, 64, 6, 19}, 12}, {Shape{1, 3, 5, 7}, 9}, {Shape{2, 8, 4, 33}, 5}, {Shape{1, 48, 24, 78}, 24}};
  uint64_t seed = 600;
  const int saved = esm::num_threads();
  for (const C& c : cases) {
    CAPTURE(c.f.str());
    Tensor l = random_tensor(c.f, seed++), r = random_tensor(c.f, seed++);
    // an all-zero pixel on each side: its normalised features are exact zeros
    for (int64_t ch = 0; ch < c.f[1]; ++ch) {
      l.data<float>()[ch * c.f[2] * c.f[3] + 2] = 0.0f;
      r.data<float>()[ch * c.f[2] * c.f[3] + 1] = 0.0f;
    }
    ops::NormCorrVolumeParams p;
    p.max_disp = c.max_disp;
    const Tensor want = ops::norm_corr_volume_ref(l, r, p);
    for (int threads : {1, 2}) {
      CAPTURE(threads);
      esm::set_num_threads(threads);
      Tensor got = Tensor::full(want.shape(), 1e30f);
      ops::norm_corr_volume(l, r, got, p);
      ESM_CHECK_CLOSE(got, want, 0.0, 0.0, "norm_corr_volume");
      // disparities -1 .. 3 and D - 2 .. D + 1 as the cost stem asks for them (zeros outside [0, D))
      for (int64_t d0 : {int64_t(-1), int64_t(c.max_disp - 2)}) {
        CAPTURE(d0);
        const int64_t nd = 4, N = c.f[0], HW = c.f[2] * c.f[3];
        Tensor part = Tensor::full(Shape{N, 1, nd, c.f[2], c.f[3]}, 1e30f);
        ops::norm_corr_volume_slices(l, r, part, d0, p);
        for (int64_t n = 0; n < N; ++n)
          for (int64_t j = 0; j < nd; ++j) {
            const int64_t d = d0 + j;
            const float* g = part.data<float>() + (n * nd + j) * HW;
            int64_t bad = 0;
            for (int64_t i = 0; i < HW; ++i) {
              const float w = d < 0 || d >= c.max_disp ? 0.0f : want.data<float>()[(n * c.max_disp + d) * HW + i];
              if (!(g[i] == w)) ++bad;
            }
            CHECK(bad == 0);
          }
      }
    }
  }
  esm::set_num_threads(saved);
}

TEST_CASE("fast squeeze_excite equals the reference") {
  struct C {
    Shape x;
    int64_t r;
  };
  const C cases[] = {{Shape{1, 16, 5, 7}, 4}, {Shape{2, 24, 9, 13}, 6}, {Shape{1, 96, 48, 156}, 4}, {Shape{1, 8, 1, 1}, 2}};
  uint64_t seed = 700;
  for (const C& c : cases) {
    CAPTURE(c.x.str());
    const int64_t ch = c.x[1];
    const Tensor x = random_tensor(c.x, seed++);
    const Tensor wr = random_tensor(Shape{c.r, ch, 1, 1}, seed++, 0.5f), br = random_tensor(Shape{c.r}, seed++);
    const Tensor we = random_tensor(Shape{ch, c.r, 1, 1}, seed++, 0.5f), be = random_tensor(Shape{ch}, seed++);
    ops::SqueezeExciteParams p;
    p.act = esm::Activation::SiLU;
    p.gate = esm::Activation::Sigmoid;
    const Tensor want = ops::squeeze_excite_ref(x, wr, &br, we, &be, p);
    Tensor got = Tensor::full(want.shape(), 1e30f);
    ops::squeeze_excite(x, wr, &br, we, &be, got, p);
    ESM_CHECK_CLOSE(got, want, 1e-6, 1e-6, "squeeze_excite");
    Tensor alias = x.clone();  // y aliasing x, as the reference allows
    ops::squeeze_excite(alias, wr, &br, we, &be, alias, p);
    ESM_CHECK_CLOSE(alias, got, 0.0, 0.0, "squeeze_excite aliased");
    // No biases.
    const Tensor want0 = ops::squeeze_excite_ref(x, wr, nullptr, we, nullptr, p);
    ESM_CHECK_CLOSE(ops::squeeze_excite(x, wr, nullptr, we, nullptr, p), want0, 1e-6, 1e-6, "squeeze_excite no bias");
  }
}

TEST_CASE("parallel resize equals the reference bit for bit") {
  uint64_t seed = 900;
  for (ops::ResizeMode mode : {ops::ResizeMode::Nearest, ops::ResizeMode::Bilinear})
    for (const Shape& s : {Shape{1, 24, 48, 156}, Shape{1, 1, 96, 312}, Shape{2, 3, 5, 7}}) {
      CAPTURE(s.str());
      CAPTURE(static_cast<int>(mode));
      const Tensor x = random_tensor(s, seed++);
      ops::ResizeParams p;
      p.out_h = s[2] * 2 + 1;
      p.out_w = s[3] * 2;
      p.mode = mode;
      const Tensor want = ops::resize_ref(x, p);
      Tensor got = Tensor::full(want.shape(), 1e30f);
      ops::resize(x, got, p);
      ESM_CHECK_CLOSE(got, want, 0.0, 0.0, "resize");
      const Tensor want2 = ops::resize_scale_ref(x, 4.0, mode);
      Tensor got2 = Tensor::full(want2.shape(), 1e30f);
      ops::resize_scale(x, got2, 4.0, mode);
      ESM_CHECK_CLOSE(got2, want2, 0.0, 0.0, "resize_scale");
    }
}

TEST_CASE("arena: alloc zero-fills, alloc_uninit reuses memory without filling") {
  esm::Arena a(1 << 16);
  Tensor t = a.alloc(Shape{64});
  for (int64_t i = 0; i < 64; ++i) t.data<float>()[i] = 5.0f;
  a.reset();
  Tensor z = a.alloc(Shape{64});
  CHECK(z.data<float>() == t.data<float>());
  for (int64_t i = 0; i < 64; ++i) CHECK(z.data<float>()[i] == 0.0f);
  CHECK(a.alloc_uninit(Shape{8}).shape() == Shape{8});
}

TEST_CASE("model outputs do not depend on uninitialised arena memory (NaN-poisoned arena)") {
  REQUIRE(kPoisonSet);
  const Tensor left = random_tensor(Shape{1, 3, 64, 128}, 11), right = random_tensor(Shape{1, 3, 64, 128}, 12);
  for (const esm_test::Variant6& v : esm_test::kVariants) {
    CAPTURE(v.tag);
    const esm::ModelConfig cfg = esm_test::config_of(v);
    std::vector<std::pair<std::string, std::vector<int64_t>>> specs;
    for (const esm::TensorSpec& s : esm::model::model_param_specs(cfg)) specs.emplace_back(s.name, s.shape.to_vector());
    const esm::model::WeightStore ws(esm::model::synthetic_weights(specs, 2024));
    const esm::model::EsmStereoNet net(ws, cfg);
    // Without an arena every tensor is zero-initialised: the expected result.
    const Tensor want = net.forward(left, right, esm::model::RunContext());
    esm::Arena arena;
    esm::model::RunContext ctx;
    ctx.arena = &arena;
    for (int pass = 0; pass < 2; ++pass) {  // fresh (poisoned) memory, then reused memory
      arena.reset();
      const Tensor got = net.forward(left, right, ctx);
      ESM_CHECK_CLOSE(got, want, 0.0, 0.0, "poisoned arena run");
    }
  }
}
