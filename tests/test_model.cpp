// The whole network: parameter specs, stage-by-stage goldens, public API.
//
// Goldens: tools/golden/gen_model.py runs tools/esmstereo/model.py (our
// PyTorch definition, whose state dict equals the reference's) in float32
// with one thread, synthetic weights (docs/synthetic-weights.md, seed 2024),
// on a 57x115 KITTI crop normalised and padded top/right to 64x128. Every
// stage in <variant>/manifest.txt is compared here.
//
// Tolerances (per element, want = golden):
//   |got - want| <= kRtol * |want| + kAtolScale * max|want over the tensor|
// with kRtol = 1e-4 and kAtolScale = 2e-5, for every stage. Measured today
// (reference ops): the worst stage is 2.5e-6 of its scale (S_nc esm1_ref,
// L_nc esm1_ref), most are below 1e-6, so the bound has ~10x headroom for
// faster float32 paths. Why this shape: the goldens are PyTorch float32; our
// reference convolutions accumulate in double, and BatchNorm is folded into
// the weights (a different rounding of the same affine map). Both sides are
// therefore within a few float32 ulps (~1e-7 relative) per layer, and the
// difference grows with depth (up to ~60 layers before the final map) and
// with cancellation: values near zero inside a tensor whose scale is
// max|want| carry an absolute error of order ulp(max|want|) * depth, which is
// what the scale-relative atol covers. A real wiring mistake (wrong concat
// order, missing residual, a pad-0 instead of pad-1 conv, BN eps 1e-3, tanh
// GELU) moves values by 1e-3 of the scale or far more.
//
// L regresses its initial disparity with a top-2 softmax, which is
// discontinuous at near-ties of the 2nd and 3rd cost; with random weights
// the cost volume is very flat, so tiny float differences move some pixels
// by whole disparity steps (docs: the reference itself moves ~4% of its
// output pixels between 1 and 2 threads). For L we therefore
//   * check every stage up to `cost` with the tolerances above,
//   * judge init_disp and the final map by the calibrated rule of
//     shared/docs/reference-network.md: median error < 1e-4 px, 80th
//     percentile < 1e-3 px, at most 10% of pixels off by more than 0.01 px,
//   * and re-run the ESM steps from the golden init_disp, where every ESM
//     stage and the final map must again match tightly.
#include "support/golden.h"
#include "support/images.h"
#include "support/model_golden.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <map>
#include <sstream>
#include <string>
#include <vector>

using esm::CostVolume;
using esm::Model;
using esm::ModelConfig;
using esm::Shape;
using esm::Tensor;
using esm::Variant;
using namespace esm_test;  // model goldens: kVariants, read_manifest, ...

namespace {

constexpr uint64_t kSeed = 2024;
constexpr double kRtol = 1e-4;
constexpr double kAtolScale = 2e-5;

double max_abs_of(const Tensor& t) {
  double m = 0;
  const float* p = t.data<float>();
  for (int64_t i = 0; i < t.numel(); ++i) m = std::max(m, double(std::fabs(p[i])));
  return m;
}

// Checks one stage with the tolerances of the file comment; prints its errors.
void check_stage(const std::string& tag, const std::string& stage, const Tensor& got, const Tensor& want) {
  const double scale = max_abs_of(want);
  const double atol = kAtolScale * std::max(scale, 1e-3);
  auto r = esm_test::compare(got, want, kRtol, atol);
  std::printf("  %-6s %-18s max|want| %-10.4g max_abs %-10.3g (%.2g of scale) max_rel %-10.3g bad %lld\n",
              tag.c_str(), stage.c_str(), scale, r.max_abs, scale > 0 ? r.max_abs / scale : 0.0, r.max_rel,
              static_cast<long long>(r.bad));
  INFO(tag << " stage " << stage << ": got " << got.shape().str() << " want " << want.shape().str()
           << " max_abs=" << r.max_abs << " atol=" << atol << " rtol=" << kRtol << " bad=" << r.bad
           << " first_bad=" << r.worst);
  CHECK(r.shape_ok);
  CHECK(r.bad == 0);
}

// The calibrated rule for L's top-2 regression (see the file comment).
void check_calibrated(const std::string& tag, const std::string& stage, const Tensor& got, const Tensor& want) {
  REQUIRE(got.shape() == want.shape());
  std::vector<double> err(static_cast<std::size_t>(got.numel()));
  int64_t over = 0;
  for (int64_t i = 0; i < got.numel(); ++i) {
    err[static_cast<std::size_t>(i)] = std::fabs(double(got.data<float>()[i]) - double(want.data<float>()[i]));
    if (err[static_cast<std::size_t>(i)] > 0.01) ++over;
  }
  std::sort(err.begin(), err.end());
  const double median = err[err.size() / 2], p80 = err[err.size() * 8 / 10], frac = double(over) / double(err.size());
  std::printf("  %-6s %-18s calibrated: median %.3g px, p80 %.3g px, %.2f%% > 0.01 px, max %.3g px\n", tag.c_str(),
              stage.c_str(), median, p80, 100.0 * frac, err.back());
  INFO(tag << " " << stage << ": median " << median << ", p80 " << p80 << ", fraction > 0.01 px " << frac);
  CHECK(median < 1e-4);
  CHECK(p80 < 1e-3);
  CHECK(frac <= 0.10);
}

// final [1, 64, 128] -> the golden's crop disp[top:, :W].
Tensor crop_final(const Tensor& full, int64_t h, int64_t w) {
  const int64_t top = full.dim(1) - h;
  Tensor out = Tensor::zeros(Shape{1, h, w});
  for (int64_t y = 0; y < h; ++y)
    for (int64_t x = 0; x < w; ++x) out.at({0, y, x}) = full.at({0, top + y, x});
  return out;
}

bool before_cost(const std::string& stage) {
  return stage.rfind("esm", 0) != 0 && stage != "init_disp" && stage != "final";
}

}  // namespace

TEST_CASE("model: parameter specs equal the reference state dict, all six variants") {
  for (const Variant6& v : kVariants) {
    CAPTURE(v.tag);
    std::ifstream f(esm_test::golden_path(std::string("model/params_") + v.tag + ".txt"));
    REQUIRE(f.good());
    // Lines `name d0 d1 ...`; BatchNorm's int64 scalar `num_batches_tracked`
    // (no dims) is not part of model_param_specs: each must directly follow
    // the running_var of the same BatchNorm.
    std::vector<esm::TensorSpec> want;
    std::string line, prev;
    int counters = 0;
    while (std::getline(f, line)) {
      if (line.empty()) continue;
      std::istringstream ls(line);
      std::string name;
      ls >> name;
      std::vector<int64_t> dims;
      int64_t d;
      while (ls >> d) dims.push_back(d);
      if (dims.empty()) {
        const std::string stem = name.substr(0, name.rfind('.'));
        CHECK_MESSAGE(name == stem + ".num_batches_tracked", name);
        CHECK_MESSAGE(prev == stem + ".running_var", name, " after ", prev);
        ++counters;
      } else {
        want.push_back({name, Shape(dims)});
      }
      prev = name;
    }
    const std::vector<esm::TensorSpec> got = esm::model::model_param_specs(config_of(v));
    CHECK(counters > 0);
    REQUIRE(got.size() == want.size());
    for (std::size_t i = 0; i < got.size(); ++i) {
      INFO("entry " << i << ": got " << got[i].name << " " << got[i].shape.str() << ", want " << want[i].name << " "
                    << want[i].shape.str());
      CHECK(got[i].name == want[i].name);
      CHECK(got[i].shape == want[i].shape);
    }
  }
}

TEST_CASE("model: every stage of all six variants matches the PyTorch goldens") {
  const Tensor left = load_model_golden("input_left_padded.npy");
  const Tensor right = load_model_golden("input_right_padded.npy");
  for (const Variant6& v : kVariants) {
    CAPTURE(v.tag);
    const std::vector<ManifestEntry> manifest = read_manifest(v.tag);
    Model m = Model::synthetic(config_of(v), kSeed);
    CHECK(m.config().variant == v.v);
    CHECK(m.config().cost == v.c);
    m.set_keep_stages(true);
    const Tensor final_full = m.infer_tensor(left, right);
    REQUIRE(final_full.shape() == Shape({1, 64, 128}));
    const std::map<std::string, Tensor> stages = m.stages();
    const bool L = v.v == Variant::L;
    std::printf("%s (from its own initial disparity):\n", v.tag);
    int compared = 0;
    Tensor golden_init;
    for (const ManifestEntry& e : manifest) {
      CAPTURE(e.stage);
      const Tensor want = load_model_golden(e.path);
      REQUIRE(want.shape() == Shape(e.shape));
      if (e.stage == "init_disp") golden_init = want;
      Tensor got;
      if (e.stage == "input_left_padded" || e.stage == "input_right_padded") {
        got = stages.at(e.stage == "input_left_padded" ? "input_left" : "input_right");
      } else if (e.stage == "final") {
        got = crop_final(final_full, want.dim(1), want.dim(2));
        CHECK(esm_test::compare(crop_final(stages.at("final"), want.dim(1), want.dim(2)), got, 0, 0).bad == 0);
      } else {
        REQUIRE_MESSAGE(stages.count(e.stage), "stage ", e.stage, " not recorded by the C++ network");
        got = stages.at(e.stage);
      }
      if (!L || before_cost(e.stage)) check_stage(v.tag, e.stage, got, want);
      else if (e.stage == "init_disp" || e.stage == "final") check_calibrated(v.tag, e.stage, got, want);
      ++compared;
    }
    CHECK(compared == static_cast<int>(manifest.size()));

    if (L) {
      // The ESM steps from the reference's own initial disparity: tight again.
      REQUIRE(golden_init.defined());
      std::printf("%s (ESM steps from the golden init_disp):\n", v.tag);
      const Tensor f2 = m.infer_tensor_from_init(left, right, golden_init);
      const std::map<std::string, Tensor> st2 = m.stages();
      int esm_checked = 0;
      for (const ManifestEntry& e : manifest) {
        if (before_cost(e.stage) || e.stage == "init_disp") continue;
        CAPTURE(e.stage);
        const Tensor want = load_model_golden(e.path);
        const Tensor got = e.stage == "final" ? crop_final(f2, want.dim(1), want.dim(2)) : st2.at(e.stage);
        check_stage(v.tag, e.stage, got, want);
        ++esm_checked;
      }
      CHECK(esm_checked >= 8);  // esm1_dm .. esm1_disp, esm2_disp, final
    }
  }
}

TEST_CASE("model: infer() on the raw 8-bit crop (normalise, pad, crop) matches the golden final map") {
  const esm::Image left = image_from_golden("input_left.npy");
  const esm::Image right = image_from_golden("input_right.npy");
  REQUIRE(left.width == 115);
  REQUIRE(left.height == 57);
  const Tensor left_padded = load_model_golden("input_left_padded.npy");
  for (const Variant6& v : kVariants) {
    CAPTURE(v.tag);
    if (v.c == CostVolume::NormCorr && v.v != Variant::L) continue;  // S_gwc, M_gwc, L_gwc, L_nc
    Model m = Model::synthetic(config_of(v), kSeed);
    m.set_keep_stages(true);
    const esm::Disparity d = m.infer(left, right);
    REQUIRE(d.width == 115);
    REQUIRE(d.height == 57);
    REQUIRE(d.values.size() == std::size_t(115 * 57));
    // The normalised, padded input equals PyTorch's (same float32 op order:
    // (p / 255 - mean) / std): allow one ulp.
    ESM_CHECK_CLOSE(m.stages().at("input_left"), left_padded, 2e-7, 1e-7, "normalised padded input");
    const Tensor want = load_model_golden(std::string(v.tag) + "/final.npy");
    Tensor got = Tensor::zeros(want.shape());
    for (int y = 0; y < d.height; ++y)
      for (int x = 0; x < d.width; ++x) got.at({0, y, x}) = d.at(x, y);
    if (v.v == Variant::L) check_calibrated(v.tag, "infer()", got, want);
    else check_stage(v.tag, "final", got, want);
    // Disparity::at bounds.
    CHECK_THROWS_AS(d.at(115, 0), esm::Error);
    CHECK_THROWS_AS(d.at(0, -1), esm::Error);
  }
}

TEST_CASE("model: infer() rejects bad images with esm::Error") {
  Model m = Model::synthetic(config_of(kVariants[0]), kSeed);
  auto img = [](int w, int h, int c) {
    esm::Image im;
    im.width = w, im.height = h, im.channels = c;
    im.pixels.assign(static_cast<std::size_t>(w * h * c), 128);
    return im;
  };
  CHECK_THROWS_AS(m.infer(img(40, 32, 3), img(41, 32, 3)), esm::Error);  // size mismatch
  CHECK_THROWS_AS(m.infer(img(40, 32, 3), img(40, 33, 3)), esm::Error);
  CHECK_THROWS_AS(m.infer(img(0, 0, 3), img(0, 0, 3)), esm::Error);      // empty
  CHECK_THROWS_AS(m.infer(img(40, 32, 2), img(40, 32, 2)), esm::Error);  // unsupported channels
  CHECK_THROWS_AS(m.infer(img(40, 32, 5), img(40, 32, 5)), esm::Error);
  esm::Image bad = img(40, 32, 3);
  bad.pixels.pop_back();
  CHECK_THROWS_AS(m.infer(bad, img(40, 32, 3)), esm::Error);  // pixel buffer of the wrong size
  try {
    m.infer(img(40, 32, 3), img(41, 32, 3));
  } catch (const esm::Error& e) {
    CHECK(std::string(e.what()).find("40x32") != std::string::npos);
  }
  // infer_tensor wants a padded [1, 3, H, W] with H, W multiples of 32.
  CHECK_THROWS_AS(m.infer_tensor(Tensor::zeros({1, 3, 60, 128}), Tensor::zeros({1, 3, 60, 128})), esm::Error);
  CHECK_THROWS_AS(m.infer_tensor(Tensor::zeros({1, 3, 64, 128}), Tensor::zeros({1, 3, 64, 96})), esm::Error);
}

TEST_CASE("model: grey, RGB and RGBA inputs agree; repeated calls reuse the arena") {
  Model m = Model::synthetic(config_of(kVariants[0]), kSeed);
  const int W = 70, H = 40;  // padded to 96 x 64
  esm::Image g, rgb, rgba, g2, rgb2;
  g.width = rgb.width = rgba.width = W;
  g.height = rgb.height = rgba.height = H;
  g.channels = 1, rgb.channels = 3, rgba.channels = 4;
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x) {
      const uint8_t v = static_cast<uint8_t>((x * 7 + y * 13) % 256);
      g.pixels.push_back(v);
      for (int c = 0; c < 3; ++c) rgb.pixels.push_back(v);
      for (int c = 0; c < 3; ++c) rgba.pixels.push_back(v);
      rgba.pixels.push_back(static_cast<uint8_t>(x));  // alpha: ignored
    }
  g2 = g;
  for (auto& p : g2.pixels) p = static_cast<uint8_t>(p / 2 + 20);
  rgb2 = rgb;
  for (auto& p : rgb2.pixels) p = static_cast<uint8_t>(p / 2 + 20);
  const esm::Disparity a = m.infer(g, g2);
  const std::size_t arena = m.arena_bytes();
  const esm::Disparity b = m.infer(rgb, rgb2);
  esm::Image rgba2 = rgba;
  for (std::size_t i = 0; i < rgba2.pixels.size(); ++i)
    if (i % 4 != 3) rgba2.pixels[i] = rgb2.pixels[i / 4 * 3 + i % 4];
  const esm::Disparity c = m.infer(rgba, rgba2);
  REQUIRE(a.width == W);
  REQUIRE(a.height == H);
  CHECK(a.values == b.values);
  CHECK(a.values == c.values);
  CHECK(m.arena_bytes() == arena);  // same resolution: no new arena blocks
  for (float v : a.values) CHECK(std::isfinite(v));
}

TEST_CASE("model: from_weights validates names and shapes") {
  const ModelConfig cfg = config_of(kVariants[0]);
  std::vector<std::pair<std::string, std::vector<int64_t>>> specs;
  for (const esm::TensorSpec& s : esm::model::model_param_specs(cfg)) specs.emplace_back(s.name, s.shape.to_vector());
  auto w = esm::model::synthetic_weights(specs, kSeed);
  {
    auto missing = w;
    missing.erase("desc.weight");
    try {
      Model::from_weights(cfg, missing);
      FAIL("missing tensor accepted");
    } catch (const esm::Error& e) {
      CHECK(std::string(e.what()).find("desc.weight") != std::string::npos);
    }
  }
  {
    auto wrong = w;
    wrong["desc.weight"] = Tensor::zeros({64, 64, 3, 3});
    CHECK_THROWS_AS(Model::from_weights(cfg, wrong), esm::Error);
  }
  {
    // DataParallel's prefix is accepted and stripped.
    std::map<std::string, Tensor> pref;
    for (auto& kv : w) pref["module." + kv.first] = kv.second;
    Model m = Model::from_weights(cfg, pref);
    CHECK(m.config().variant == Variant::S);
  }
  // The variant's structure does not fit another variant's weights.
  ModelConfig other = cfg;
  other.variant = Variant::M;
  CHECK_THROWS_AS(Model::from_weights(other, w), esm::Error);
  CHECK_THROWS_AS(Model::load("/nonexistent/weights.esmw"), esm::Error);
}

TEST_CASE("model: the network reads every spec entry except the BatchNorms the reference never runs") {
  for (const Variant6& v : kVariants) {
    CAPTURE(v.tag);
    const ModelConfig cfg = config_of(v);
    std::vector<std::pair<std::string, std::vector<int64_t>>> specs;
    for (const esm::TensorSpec& s : esm::model::model_param_specs(cfg)) specs.emplace_back(s.name, s.shape.to_vector());
    esm::model::WeightStore ws(esm::model::synthetic_weights(specs, kSeed));
    esm::model::EsmStereoNet net(ws, cfg);
    // BasicConv(bn=False) still registers a BatchNorm: the last deconv of each
    // hourglass (aggregation_out.conv1_up, ref*x.conv1_up). Nothing else may be unused.
    for (const std::string& name : ws.unused()) {
      INFO("unused weight " << name);
      CHECK(name.find("conv1_up.bn.") != std::string::npos);
    }
    const std::size_t hourglasses = 1 + esm::model::esm_steps(v.v).size();
    CHECK(ws.unused().size() == 4 * hourglasses);
  }
}

TEST_CASE("model: Model::load reads an ESMW file and gives the same result as the in-memory weights") {
  const ModelConfig cfg = config_of(kVariants[0]);  // S-gwc: the quickest
  const std::vector<esm::TensorSpec> spec = esm::model::model_param_specs(cfg);
  std::vector<std::pair<std::string, std::vector<int64_t>>> pairs;
  for (const esm::TensorSpec& s : spec) pairs.emplace_back(s.name, s.shape.to_vector());
  auto w = esm::model::synthetic_weights(pairs, kSeed);
  std::vector<std::pair<std::string, Tensor>> tensors;
  for (const esm::TensorSpec& s : spec) {
    tensors.emplace_back(s.name, w.at(s.name));
    // A checkpoint's int64 BatchNorm counter may ride along; it is ignored.
    if (s.name == "stem_2.0.bn.running_var")
      tensors.emplace_back("stem_2.0.bn.num_batches_tracked", Tensor::zeros({1}, esm::DType::I64));
  }
  const std::string path = esm_test::temp_path("model_s_gwc.esmw");
  esm::save_esmw(path, cfg, tensors);
  Model loaded = Model::load(path);
  CHECK(loaded.config() == cfg);
  Model mem = Model::synthetic(cfg, kSeed);
  const Tensor left = load_model_golden("input_left_padded.npy");
  const Tensor right = load_model_golden("input_right_padded.npy");
  // Same float32 weights, same code path: bit-identical output.
  ESM_CHECK_CLOSE(loaded.infer_tensor(left, right), mem.infer_tensor(left, right), 0.0, 0.0, "load vs synthetic");

  // A file that lacks a tensor, or carries one the variant does not use, is rejected by name.
  auto without = tensors;
  without.erase(without.begin() + 3);
  esm::save_esmw(path, cfg, without);
  CHECK_THROWS_AS(Model::load(path), esm::Error);
  auto extra = tensors;
  extra.emplace_back("not_a_layer.weight", Tensor::zeros({4}));
  esm::save_esmw(path, cfg, extra);
  try {
    Model::load(path);
    FAIL("unexpected tensor accepted");
  } catch (const esm::Error& e) {
    CHECK(std::string(e.what()).find("not_a_layer.weight") != std::string::npos);
  }
  // Weights of S stored under an M config: the spec does not match.
  ModelConfig m_cfg = cfg;
  m_cfg.variant = Variant::M;
  esm::save_esmw(path, m_cfg, tensors);
  CHECK_THROWS_AS(Model::load(path), esm::Error);
}

// With two threads the left and right feature branches run side by side
// (Model::set_pair_parallel, model/esmstereo.h); the disparity must be the
// serial one bit for bit (float32 and bf16), and the pairing must not be
// used where the Model documents that it is not.
TEST_CASE("model: the paired feature branches give the serial result bit for bit, all six variants") {
  const int threads_before = esm::num_threads();
  esm::set_num_threads(2);
  const esm::Image l = stripe_image(96, 70, 0), r = stripe_image(96, 70, 4);  // padded to 96 x 96
  for (const Variant6& v : kVariants) {
    const std::string tag = v.tag;
    CAPTURE(tag);
    Model m = Model::synthetic(config_of(v), 2024);
    m.set_pair_parallel(false);
    const esm::Disparity serial = m.infer(l, r);
    CHECK_FALSE(m.last_run_paired());
    m.set_pair_parallel(true);
    for (int call = 0; call < 2; ++call) {  // unplanned, then planned pair arena
      const esm::Disparity paired = m.infer(l, r);
#if defined(_OPENMP)
      CHECK(m.last_run_paired());
#endif
      CHECK(paired.values == serial.values);
    }
  }
  // bf16 pairs too: the first paired run packs the bf16 weights of the
  // layers both branches share (the backbone, the stems) from two threads
  // at once (ConvLayer::bf16_cache publishes them atomically). The best
  // kernel is forced, so that it runs every eligible conv (without AMX the
  // automatic choice leaves the narrow ones in float32).
  const esm::ops::ScopedBf16Kernel forced_kernel(esm::ops::simd::best_bf16_kernel());
  for (const Variant6& v : kVariants) {
    const std::string tag = v.tag;
    CAPTURE(tag);
    Model mb = Model::synthetic(config_of(v), 2024);
    mb.set_precision(esm::ops::Precision::BF16);
    mb.set_pair_parallel(true);
    const esm::Disparity first = mb.infer(l, r);
#if defined(_OPENMP)
    CHECK(mb.last_run_paired());
#endif
    mb.set_pair_parallel(false);
    CHECK(mb.infer(l, r).values == first.values);
    CHECK_FALSE(mb.last_run_paired());
  }
  // Not paired: stages kept, profiled, one thread.
  Model m = Model::synthetic(esm::model_config_from_name("S-gwc"), 2024);
  m.set_pair_parallel(true);
  const esm::Disparity paired = m.infer(l, r);
  m.set_keep_stages(true);
  CHECK(m.infer(l, r).values == paired.values);
  CHECK_FALSE(m.last_run_paired());
  m.set_keep_stages(false);
  esm::Profiler prof;
  m.set_profiler(&prof);
  CHECK(m.infer(l, r).values == paired.values);
  CHECK_FALSE(m.last_run_paired());
  m.set_profiler(nullptr);
  esm::set_num_threads(1);
  CHECK(m.infer(l, r).values == paired.values);
  CHECK_FALSE(m.last_run_paired());
  esm::set_num_threads(threads_before);
}
