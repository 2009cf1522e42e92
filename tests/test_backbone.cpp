// Backbones: the ESMStereo feature extractors (mobilenetv2_100, efficientnet_b2).
//
// Goldens: tools/golden/gen_backbone.py builds the reference's `Feature`
// module from timm 1.0.11 (and checks it against the reference's own class),
// fills it with the synthetic weights of docs/synthetic-weights.md (seed
// 2024) and runs a 64x96 crop of Middlebury "cones" in float64.
//
// Tolerance: |got - want| <= 1e-4 + 1e-4 |want|. The goldens are the float64
// result rounded once; PyTorch's own float32 run of the same network differs
// from them by at most 3e-6 absolute (values are O(1), up to 6), so 1e-4
// leaves ~30x room for a different float32 summation order and BN folding,
// while a real error (e.g. a BN eps of 1e-3 instead of 1e-5, a missing SE,
// a wrong activation or padding) moves values by 1e-3 or far more.
#include "support/golden.h"

#include <fstream>
#include <map>
#include <sstream>

using esm::Shape;
using esm::Tensor;
using esm::model::Backbone;
using esm::model::BackboneKind;
using esm::model::BlockType;

namespace {

constexpr double kRtol = 1e-4;
constexpr double kAtol = 1e-4;
constexpr uint64_t kSeed = 2024;

std::string dir_of(BackboneKind k) { return std::string("backbone/") + esm::model::backbone_name(k) + "/"; }

struct KeyLine {
  std::string name;
  std::vector<int64_t> shape;
};

// keys.txt: "<name> <d0>x<d1>..." or "<name> -" for a scalar.
std::vector<KeyLine> read_keys(BackboneKind k) {
  std::ifstream f(esm_test::golden_path(dir_of(k) + "keys.txt"));
  REQUIRE(f.good());
  std::vector<KeyLine> out;
  std::string line;
  while (std::getline(f, line)) {
    if (line.empty()) continue;
    std::istringstream ls(line);
    KeyLine kl;
    std::string dims;
    ls >> kl.name >> dims;
    if (dims != "-") {
      std::stringstream ds(dims);
      std::string tok;
      while (std::getline(ds, tok, 'x')) kl.shape.push_back(std::stoll(tok));
    }
    out.push_back(kl);
  }
  return out;
}

esm::model::WeightStore synthetic_store(BackboneKind k) {
  return esm::model::WeightStore(esm::model::backbone_synthetic_weights(k, kSeed));
}

// Checks and reports the worst error of one comparison point.
void check_point(const Tensor& got, const Tensor& want, const std::string& what) {
  auto r = esm_test::compare(got, want, kRtol, kAtol);
  MESSAGE(what << ": max_abs=" << r.max_abs << " max_rel(|want|>atol)=" << r.max_rel);
  ESM_CHECK_CLOSE(got, want, kRtol, kAtol, what);
}

const BackboneKind kKinds[] = {BackboneKind::MobileNetV2_100, BackboneKind::EfficientNet_B2};

}  // namespace

TEST_CASE("backbone parameter specs equal timm's state dict") {
  for (BackboneKind k : kKinds) {
    CAPTURE(esm::model::backbone_name(k));
    const std::vector<KeyLine> keys = read_keys(k);
    const std::vector<esm::TensorSpec> spec = esm::model::backbone_param_specs(k);
    // The same entries in the same order; the int64 scalars num_batches_tracked
    // (one right after each running_var) are the only ones left out.
    size_t j = 0, nbt = 0;
    for (size_t i = 0; i < keys.size(); ++i) {
      const KeyLine& kl = keys[i];
      CAPTURE(kl.name);
      if (esm::model::WeightStore::ends_with(kl.name, "num_batches_tracked")) {
        CHECK(kl.shape.empty());
        REQUIRE(i > 0);
        CHECK(keys[i - 1].name == kl.name.substr(0, kl.name.size() - 19) + "running_var");
        ++nbt;
        continue;
      }
      REQUIRE(j < spec.size());
      CHECK(spec[j].name == kl.name);
      CHECK(spec[j].shape.to_vector() == kl.shape);
      ++j;
    }
    CHECK(j == spec.size());
    size_t bns = 0;
    for (auto& s : spec) bns += esm::model::WeightStore::ends_with(s.name, ".running_mean");
    CHECK(nbt == bns);
  }
}

TEST_CASE("backbone block tables follow timm's rules") {
  for (BackboneKind k : kKinds) {
    CAPTURE(esm::model::backbone_name(k));
    const auto& rows = esm::model::backbone_blocks(k);
    int64_t prev = esm::model::kBackboneStemChannels;
    int last_stage_out[6] = {0, 0, 0, 0, 0, 0};
    for (const auto& r : rows) {
      CAPTURE(esm::model::backbone_block_prefix(r));
      CHECK(r.in == prev);
      prev = r.out;
      last_stage_out[r.stage] = r.out;
      if (r.type == BlockType::DepthwiseSeparable) CHECK(r.mid == r.in);
      if (k == BackboneKind::EfficientNet_B2) CHECK(r.se_reduce * 4 == r.in);  // SE width from the block input
      else CHECK(r.se_reduce == 0);
      CHECK((r.index == 0 || r.stride == 1));  // only a stage's first block strides
    }
    auto ch = esm::model::backbone_feature_channels(k);
    for (int f = 0; f < 5; ++f) CHECK(last_stage_out[esm::model::backbone_feature_stage(f)] == ch[size_t(f)]);
  }
}

TEST_CASE("backbone forward matches the reference at every stage") {
  for (BackboneKind k : kKinds) {
    const std::string name = esm::model::backbone_name(k);
    CAPTURE(name);
    const std::string d = dir_of(k);
    auto ws = synthetic_store(k);
    Backbone bb(ws, k);
    CHECK(ws.unused().empty());

    const Tensor x = esm_test::load_golden(d + "input.npy");
    REQUIRE(x.shape() == Shape({1, 3, 64, 96}));
    std::vector<Tensor> want_stage;
    for (int s = 0; s < 6; ++s) want_stage.push_back(esm_test::load_golden(d + "stage" + std::to_string(s) + ".npy"));
    const Tensor want_stem = esm_test::load_golden(d + "stem.npy");

    // Each part on the reference's own input: errors do not accumulate.
    check_point(bb.stem(x), want_stem, name + " stem");
    Tensor in = want_stem;
    for (int s = 0; s < 6; ++s) {
      check_point(bb.stage(s, in), want_stage[size_t(s)], name + " stage " + std::to_string(s) + " (isolated)");
      in = want_stage[size_t(s)];
    }

    // The whole extractor, end to end, recording every stage.
    std::map<std::string, Tensor> stages;
    esm::model::RunContext ctx;
    ctx.stages = &stages;
    std::vector<Tensor> feats = bb.forward(x, ctx);
    REQUIRE(feats.size() == 5);
    REQUIRE(stages.count("feature.stem") == 1);
    check_point(stages["feature.stem"], want_stem, name + " stem (end to end)");
    for (int s = 0; s < 6; ++s) {
      const std::string key = "feature.stage" + std::to_string(s);
      REQUIRE(stages.count(key) == 1);
      check_point(stages[key], want_stage[size_t(s)], name + " stage " + std::to_string(s) + " (end to end)");
    }
    auto ch = esm::model::backbone_feature_channels(k);
    for (int f = 0; f < 5; ++f) {
      CHECK(feats[size_t(f)].dim(1) == ch[size_t(f)]);
      CHECK(feats[size_t(f)].dim(2) == 64 >> (f + 1));
      CHECK(feats[size_t(f)].dim(3) == 96 >> (f + 1));
      check_point(feats[size_t(f)], want_stage[size_t(esm::model::backbone_feature_stage(f))],
                  name + " feature " + std::to_string(f) + " (end to end)");
    }

    // From an arena (twice: the second pass reuses its memory): the same values.
    esm::Arena arena(1 << 20);
    esm::model::RunContext actx;
    actx.arena = &arena;
    for (int pass = 0; pass < 2; ++pass) {
      arena.reset();
      std::vector<Tensor> fa = bb.forward(x, actx);
      for (int f = 0; f < 5; ++f) ESM_CHECK_CLOSE(fa[size_t(f)], feats[size_t(f)], 0.0, 0.0, "arena run");
    }
  }
}

TEST_CASE("backbone handles batches and odd sizes like the reference's geometry") {
  // Batch of 2 made of the same image twice: both items equal the single run.
  const BackboneKind k = BackboneKind::EfficientNet_B2;
  auto ws = synthetic_store(k);
  Backbone bb(ws, k);
  const Tensor x = esm_test::load_golden(dir_of(k) + "input.npy");
  Tensor x2 = Tensor::zeros({2, 3, 64, 96});
  std::memcpy(x2.data<float>(), x.data<float>(), size_t(x.numel()) * sizeof(float));
  std::memcpy(x2.data<float>() + x.numel(), x.data<float>(), size_t(x.numel()) * sizeof(float));
  auto f1 = bb.forward(x);
  auto f2 = bb.forward(x2);
  for (int f = 0; f < 5; ++f) {
    Tensor a = f2[size_t(f)].slice(0, 0, 1).contiguous(), b = f2[size_t(f)].slice(0, 1, 2).contiguous();
    ESM_CHECK_CLOSE(a, f1[size_t(f)], 0.0, 1e-6, "batch item 0");
    ESM_CHECK_CLOSE(b, f1[size_t(f)], 0.0, 1e-6, "batch item 1");
  }
  // Sizes that are not multiples of 32: (H + 2p - k) / s + 1 at every stride-2 conv.
  auto fo = bb.forward(x.slice(2, 0, 50).slice(3, 0, 70).contiguous());
  const int64_t hs[5] = {25, 13, 7, 4, 2}, wsz[5] = {35, 18, 9, 5, 3};
  for (int f = 0; f < 5; ++f) {
    CHECK(fo[size_t(f)].dim(2) == hs[f]);
    CHECK(fo[size_t(f)].dim(3) == wsz[f]);
  }
}

TEST_CASE("backbone rejects bad weights and inputs with esm::Error") {
  const BackboneKind k = BackboneKind::MobileNetV2_100;
  auto all = esm::model::backbone_synthetic_weights(k, kSeed);

  auto missing = all;
  missing.erase("feature.block2.0.1.conv_dw.weight");
  try {
    Backbone bb(esm::model::WeightStore(missing), k);
    FAIL("missing tensor accepted");
  } catch (const esm::Error& e) {
    CHECK(e.code() == esm::ErrorCode::Format);
    CHECK(std::string(e.what()).find("feature.block2.0.1.conv_dw.weight") != std::string::npos);
  }

  auto wrong = all;
  wrong["feature.block1.0.1.conv_pwl.weight"] = Tensor::zeros({24, 96, 1, 1});
  try {
    Backbone bb(esm::model::WeightStore(wrong), k);
    FAIL("wrong shape accepted");
  } catch (const esm::Error& e) {
    CHECK(e.code() == esm::ErrorCode::ShapeMismatch);
    CHECK(std::string(e.what()).find("feature.block1.0.1.conv_pwl") != std::string::npos);
  }

  // efficientnet weights are not mobilenet weights (and vice versa).
  auto eff = esm::model::backbone_synthetic_weights(BackboneKind::EfficientNet_B2, kSeed);
  CHECK_THROWS_AS(Backbone(esm::model::WeightStore(eff), k), esm::Error);

  Backbone bb(esm::model::WeightStore(all), k);
  CHECK_THROWS_AS(bb.forward(Tensor::zeros({1, 1, 32, 32})), esm::Error);
  CHECK_THROWS_AS(bb.forward(Tensor::zeros({3, 32, 32})), esm::Error);
  CHECK_THROWS_AS(bb.stage(6, Tensor::zeros({1, 32, 16, 16})), esm::Error);
  CHECK_THROWS_AS(bb.stage(1, Tensor::zeros({1, 32, 16, 16})), esm::Error);  // stage 1 takes 16 channels
  CHECK_THROWS_AS(Backbone().forward(Tensor::zeros({1, 3, 32, 32})), esm::Error);
}
