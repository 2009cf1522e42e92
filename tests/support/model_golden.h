// Test support: the model goldens of tools/golden/gen_model.py, resolved
// through each variant's manifest.txt (identical tensors are stored once).
#pragma once
#include "support/golden.h"

#include <fstream>
#include <sstream>
#include <string>
#include <vector>

namespace esm_test {

using esm::CostVolume;
using esm::ModelConfig;
using esm::Tensor;
using esm::Variant;

struct Variant6 {
  const char* tag;
  Variant v;
  CostVolume c;
};
inline const Variant6 kVariants[] = {{"S_gwc", Variant::S, CostVolume::Gwc}, {"S_nc", Variant::S, CostVolume::NormCorr},
                              {"M_gwc", Variant::M, CostVolume::Gwc}, {"M_nc", Variant::M, CostVolume::NormCorr},
                              {"L_gwc", Variant::L, CostVolume::Gwc}, {"L_nc", Variant::L, CostVolume::NormCorr}};

inline ModelConfig config_of(const Variant6& v) {
  ModelConfig c;
  c.variant = v.v;
  c.cost = v.c;
  c.max_disp = 192;
  return c;
}

struct ManifestEntry {
  std::string stage, path;
  std::vector<int64_t> shape;
};

inline std::vector<ManifestEntry> read_manifest(const std::string& tag) {
  std::ifstream f(esm_test::golden_path("model/" + tag + "/manifest.txt"));
  REQUIRE_MESSAGE(f.good(), "missing golden manifest for ", tag);
  std::vector<ManifestEntry> out;
  std::string line;
  while (std::getline(f, line)) {
    if (line.empty()) continue;
    std::istringstream ls(line);
    ManifestEntry e;
    std::string dtype;
    ls >> e.stage >> e.path >> dtype;
    REQUIRE(dtype == "float32");
    int64_t d;
    while (ls >> d) e.shape.push_back(d);
    out.push_back(e);
  }
  return out;
}

inline Tensor load_model_golden(const std::string& rel) { return esm_test::load_golden("model/" + rel); }

inline esm::Image image_from_golden(const std::string& rel) {
  Tensor t = load_model_golden(rel);  // int32 [H, W, 3] as float
  REQUIRE(t.rank() == 3);
  esm::Image im;
  im.height = static_cast<int>(t.dim(0));
  im.width = static_cast<int>(t.dim(1));
  im.channels = static_cast<int>(t.dim(2));
  im.pixels.resize(static_cast<std::size_t>(t.numel()));
  for (int64_t i = 0; i < t.numel(); ++i) im.pixels[static_cast<std::size_t>(i)] = static_cast<uint8_t>(t.data<float>()[i]);
  return im;
}


}  // namespace esm_test
