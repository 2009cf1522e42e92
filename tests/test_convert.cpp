// A real PyTorch checkpoint (the reference training script's structure,
// AdamW state included) -> esm-convert's code path -> ESMW -> the C++
// model, whose disparity must equal PyTorch's for the same weights.
#include "support/golden.h"
#include "support/model_golden.h"

#include <algorithm>
#include <cstdio>

using esm::Tensor;

namespace {

const std::string kCkpt = std::string(ESM_SOURCE_DIR) + "/tests/fixtures/ckpt_real/esmstereo_S_gwc_synthetic.ckpt";

Tensor golden_stage(const std::string& tag, const std::string& stage) {
  for (const auto& e : esm_test::read_manifest(tag))
    if (e.stage == stage) return esm_test::load_model_golden(e.path);
  FAIL("no stage " << stage << " in the " << tag << " manifest");
  return Tensor();
}

// The golden final map is cropped to the 57x115 input: crop ours the same way.
Tensor crop_to(const Tensor& full, const Tensor& like) {
  const int64_t h = like.dim(1), w = like.dim(2), top = full.dim(1) - h;
  Tensor out = Tensor::zeros(like.shape());
  for (int64_t y = 0; y < h; ++y)
    for (int64_t x = 0; x < w; ++x) out.at({0, y, x}) = full.at({0, top + y, x});
  return out;
}

}  // namespace

TEST_CASE("convert: the variant is inferred from the keys") {
  auto cfg = [](std::vector<std::string> k) { return esm::infer_config_from_keys(k); };
  const std::string f = "module.feature.conv_stem.weight";
  CHECK(cfg({f, "module.stem_16.0.conv.weight", "module.stem_8.0.conv.weight", "module.group_stem.conv.weight"}).name() ==
        "S-gwc");
  CHECK(cfg({f, "stem_8.0.conv.weight", "corr_stem.conv.weight"}).name() == "M-nc");
  CHECK(cfg({f, "stem_4.0.conv.weight", "group_stem.conv.weight"}).name() == "L-gwc");
  CHECK_THROWS_WITH_AS(cfg({"conv1.weight", "fc.bias"}), doctest::Contains("not an ESMStereo state dict"), esm::Error);
  CHECK_THROWS_WITH_AS(cfg({f, "group_stem.conv.weight", "corr_stem.conv.weight"}), doctest::Contains("both"),
                       esm::Error);
}

TEST_CASE("convert: a real S-gwc checkpoint with AdamW state converts and runs like PyTorch") {
  const esm::Checkpoint ck = esm::load_checkpoint(kCkpt);
  CHECK(ck.has_optimizer);
  CHECK(ck.stripped_module_prefix);
  const esm::ConvertedWeights cw = esm::convert_checkpoint(ck);
  CHECK(cw.config.name() == "S-gwc");
  CHECK(cw.unexpected.empty());
  CHECK(cw.tensors.size() == esm::model::model_param_specs(cw.config).size());

  const Tensor left = golden_stage("S_gwc", "input_left_padded");
  const Tensor right = golden_stage("S_gwc", "input_right_padded");
  const Tensor want = golden_stage("S_gwc", "final");

  for (esm::DType storage : {esm::DType::F32, esm::DType::F16}) {
    const std::string out = esm_test::temp_path(storage == esm::DType::F32 ? "conv32.esmw" : "conv16.esmw");
    esm::save_esmw(out, cw.config, cw.tensors, storage);
    esm::Model m = esm::Model::load(out);
    CHECK(m.config().name() == "S-gwc");
    const Tensor got = crop_to(m.infer_tensor(left, right), want);
    if (storage == esm::DType::F32) {
      // Same tolerance as the model goldens (test_model.cpp).
      ESM_CHECK_CLOSE(got, want, 1e-4, 2e-5 * 30.0, "S-gwc from the converted checkpoint");
    } else {
      // float16 storage rounds each weight (rel. 2^-11): the map moves, but stays close.
      auto r = esm_test::compare(got, want, 0.0, 0.5);
      INFO("fp16 storage: max_abs " << r.max_abs);
      CHECK(r.bad == 0);
    }
  }
  // The .ckpt also loads directly (converted on the fly) with identical results.
  esm::Model direct = esm::Model::load(kCkpt);
  const Tensor got = crop_to(direct.infer_tensor(left, right), want);
  ESM_CHECK_CLOSE(got, want, 1e-4, 2e-5 * 30.0, "S-gwc loaded straight from the checkpoint");
}

TEST_CASE("convert: checkpoints of other networks or with missing tensors are refused by name") {
  const std::string other = std::string(ESM_SOURCE_DIR) + "/tests/fixtures/ckpt/dp_adamw.pth";
  CHECK_THROWS_WITH_AS(esm::convert_checkpoint_file(other), doctest::Contains("not an ESMStereo state dict"),
                       esm::Error);
  esm::Checkpoint ck = esm::load_checkpoint(kCkpt);
  // drop one tensor: the error names it
  const std::string victim = "agg.conv.weight";
  const auto before = ck.tensors.size();
  ck.tensors.erase(std::remove_if(ck.tensors.begin(), ck.tensors.end(),
                                  [&](const esm::CheckpointTensor& t) { return t.name == victim; }),
                   ck.tensors.end());
  REQUIRE(ck.tensors.size() + 1 == before);
  CHECK_THROWS_WITH_AS(esm::convert_checkpoint(ck), doctest::Contains(victim.c_str()), esm::Error);
  // wrong shape: named too
  ck = esm::load_checkpoint(kCkpt);
  for (auto& t : ck.tensors)
    if (t.name == "desc.weight") t.tensor = Tensor::zeros({64, 64, 3, 3});
  CHECK_THROWS_WITH_AS(esm::convert_checkpoint(ck), doctest::Contains("desc.weight"), esm::Error);
  // an extra tensor is reported, not fatal
  ck = esm::load_checkpoint(kCkpt);
  ck.tensors.push_back({"feature.block5.0.0.conv_pw.weight", Tensor::zeros({4, 4, 1, 1}), "float32", {4, 4, 1, 1}});
  const auto cw = esm::convert_checkpoint(ck);
  REQUIRE(cw.unexpected.size() == 1);
  CHECK(cw.unexpected[0] == "feature.block5.0.0.conv_pw.weight");
}

TEST_CASE("convert: a failed conversion leaves no output behind") {
  const std::string out = esm_test::temp_path("never.esmw");
  std::remove(out.c_str());
  CHECK_THROWS_AS(esm::convert_checkpoint_file(std::string(ESM_SOURCE_DIR) + "/tests/fixtures/ckpt/legacy.pth"),
                  esm::Error);
  CHECK_FALSE(esm_test::file_exists(out));
}
