// esm model: deterministic synthetic weights (docs/synthetic-weights.md).
//
// The same recipe is implemented in tools/esmstereo/synthetic.py; both give
// identical float32 values bit for bit, so golden model tests need no
// stored weights. Also used by the benchmarks when no weight file is given.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/model/synthetic.h directly"
#endif

#include <cmath>
#include <map>
#include <set>
#include <string>
#include <utility>
#include <vector>

namespace esm {
namespace model {

inline uint64_t fnv1a64(const std::string& s) {
  uint64_t h = 0xcbf29ce484222325ull;
  for (unsigned char c : s) {
    h ^= c;
    h *= 0x100000001b3ull;
  }
  return h;
}

// The i-th value (i >= 0) of the splitmix64 stream started at seed64.
inline uint64_t splitmix64_at(uint64_t seed64, uint64_t i) {
  uint64_t z = seed64 + (i + 1) * 0x9E3779B97F4A7C15ull;
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  return z ^ (z >> 31);
}

// u in [-1, 1) with 16 significant bits (exact in float32).
inline float synthetic_u(uint64_t z) { return static_cast<float>(static_cast<int64_t>(z >> 48) - 32768) / 32768.0f; }

// Weights for every (name, shape) entry, following the recipe exactly.
inline std::map<std::string, Tensor> synthetic_weights(
    const std::vector<std::pair<std::string, std::vector<int64_t>>>& specs, uint64_t seed) {
  std::map<std::string, Tensor> out;
  for (auto& s : specs) {
    const std::string& name = s.first;
    Shape shape(s.second);
    if (WeightStore::ends_with(name, "num_batches_tracked")) {
      out[name] = Tensor::zeros(shape, DType::I64);
      continue;
    }
    const auto dot = name.rfind('.');
    const std::string leaf = dot == std::string::npos ? name : name.substr(dot + 1);
    enum { kMean, kVar, kOnePlus, kQuarter, kConv } kind;
    float conv_scale = 1.0f;
    if (leaf == "running_mean") kind = kMean;
    else if (leaf == "running_var") kind = kVar;
    else if (shape.rank() >= 2) {
      kind = kConv;
      int64_t fan = 1;
      for (int i = 1; i < shape.rank(); ++i) fan *= shape[i];
      int e = 0;
      while (2 * (int64_t(1) << (2 * e)) <= fan) ++e;
      conv_scale = std::ldexp(1.0f, 1 - e);
    } else if (leaf == "weight") {
      kind = kOnePlus;  // BN gamma or LayerNorm weight: the recipe treats both alike
    } else {
      kind = kQuarter;  // BN beta or conv bias
    }
    const uint64_t seed64 = fnv1a64(name) ^ (seed * 0x9E3779B97F4A7C15ull);
    Tensor t = Tensor::zeros(shape);
    float* p = t.data<float>();
    for (int64_t i = 0; i < t.numel(); ++i) {
      const float u = synthetic_u(splitmix64_at(seed64, static_cast<uint64_t>(i)));
      switch (kind) {
        case kMean: p[i] = u * 0.5f; break;
        case kVar: p[i] = 1.0f + u * 0.5f; break;
        case kOnePlus: p[i] = 1.0f + u * 0.25f; break;
        case kQuarter: p[i] = u * 0.25f; break;
        case kConv: p[i] = u * conv_scale; break;
      }
    }
    out[name] = t;
  }
  return out;
}

}  // namespace model
}  // namespace esm
