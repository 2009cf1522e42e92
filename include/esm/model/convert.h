// esm model: from a PyTorch checkpoint to a model configuration and weights.
//
// The authors' checkpoints do not store the variant; it is inferred from
// the keys (reference-network.md): `stem_16` => S, `stem_8` without
// `stem_16` => M, neither => L; `group_stem` => gwc, `corr_stem` => nc.
// The checkpoint must then hold every tensor of that variant with the
// right shape; missing tensors and wrong shapes are errors that name them,
// tensors the variant does not use are reported (and skipped).
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/model/convert.h directly"
#endif

#include <set>
#include <string>
#include <utility>
#include <vector>

namespace esm {

// The result of converting a checkpoint.
struct ConvertedWeights {
  ModelConfig config;
  // Every tensor of model::model_param_specs(config), in that order, float32.
  std::vector<std::pair<std::string, Tensor>> tensors;
  // Checkpoint tensors the variant does not use (num_batches_tracked excluded).
  std::vector<std::string> unexpected;
  std::optional<int64_t> epoch;
  bool had_module_prefix = false;
  bool had_optimizer = false;
};

// Variant and cost volume from state-dict names (with or without `module.`).
inline ModelConfig infer_config_from_keys(const std::vector<std::string>& names, int max_disp = 192) {
  bool stem16 = false, stem8 = false, group = false, corr = false, feature = false;
  for (const std::string& raw : names) {
    const std::string n = raw.compare(0, 7, "module.") == 0 ? raw.substr(7) : raw;
    stem16 |= n.compare(0, 8, "stem_16.") == 0;
    stem8 |= n.compare(0, 7, "stem_8.") == 0;
    group |= n.compare(0, 11, "group_stem.") == 0;
    corr |= n.compare(0, 10, "corr_stem.") == 0;
    feature |= n.compare(0, 18, "feature.conv_stem.") == 0;
  }
  ESM_REQUIRE(feature && (group || corr), ErrorCode::Format,
              "not an ESMStereo state dict: no 'feature.conv_stem' and no 'group_stem'/'corr_stem' tensors (",
              names.size(), " tensors)");
  ESM_REQUIRE(!(group && corr), ErrorCode::Format,
              "state dict has both 'group_stem' and 'corr_stem': cannot tell gwc from norm-correlation");
  ModelConfig c;
  c.variant = stem16 ? Variant::S : stem8 ? Variant::M : Variant::L;
  c.cost = group ? CostVolume::Gwc : CostVolume::NormCorr;
  c.max_disp = max_disp;
  validate_model_config(c);
  return c;
}

// Checks `ck` against its inferred variant and returns the weights.
inline ConvertedWeights convert_checkpoint(const Checkpoint& ck, int max_disp = 192) {
  std::vector<std::string> names;
  names.reserve(ck.tensors.size());
  for (const CheckpointTensor& t : ck.tensors) names.push_back(t.name);
  ConvertedWeights out;
  out.config = infer_config_from_keys(names, max_disp);
  out.epoch = ck.epoch;
  out.had_module_prefix = ck.stripped_module_prefix;
  out.had_optimizer = ck.has_optimizer;
  const std::vector<TensorSpec> specs = model::model_param_specs(out.config);
  std::set<std::string> wanted;
  std::vector<std::string> missing, wrong;
  for (const TensorSpec& s : specs) {
    wanted.insert(s.name);
    const CheckpointTensor* t = ck.find(s.name);
    if (!t) {
      missing.push_back(s.name);
      continue;
    }
    if (t->tensor.dtype() != DType::F32 || t->tensor.shape() != s.shape) {
      wrong.push_back(s.name + " (" + t->source_dtype + " " + t->tensor.shape().str() + ", expected float " +
                      s.shape.str() + ")");
      continue;
    }
    out.tensors.emplace_back(s.name, t->tensor);
  }
  auto list = [](const std::vector<std::string>& v) {
    std::string s;
    for (std::size_t i = 0; i < v.size() && i < 10; ++i) s += (i ? ", " : "") + v[i];
    if (v.size() > 10) s += ", ... (" + std::to_string(v.size()) + " in all)";
    return s;
  };
  ESM_REQUIRE(missing.empty(), ErrorCode::Format, "checkpoint looks like ESMStereo ", out.config.name(), " but ",
              missing.size(), " of its ", specs.size(), " tensors are missing: ", list(missing));
  ESM_REQUIRE(wrong.empty(), ErrorCode::ShapeMismatch, "checkpoint tensors with the wrong shape or type for ",
              out.config.name(), ": ", list(wrong));
  for (const std::string& n : names)
    if (!wanted.count(n) && !model::WeightStore::ends_with(n, "num_batches_tracked")) out.unexpected.push_back(n);
  return out;
}

// Reads a checkpoint file and converts it.
inline ConvertedWeights convert_checkpoint_file(const std::string& path, int max_disp = 192) {
  try {
    return convert_checkpoint(load_checkpoint(path), max_disp);
  } catch (const Error& e) {
    const std::string msg = e.what();
    if (msg.find(path) != std::string::npos) throw;
    throw Error(e.code(), "checkpoint '" + path + "': " + msg);
  }
}

// True when the file starts like an ESMW file ("ESMW"), false for anything else.
inline bool looks_like_esmw(const std::string& path) {
  FILE* f = std::fopen(path.c_str(), "rb");
  if (!f) return false;
  char m[4] = {0, 0, 0, 0};
  const std::size_t got = std::fread(m, 1, 4, f);
  std::fclose(f);
  return got == 4 && std::memcmp(m, "ESMW", 4) == 0;
}

}  // namespace esm
