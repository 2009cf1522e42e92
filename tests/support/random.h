// Deterministic test tensors: uniform values in [-scale, scale) from a
// xorshift64 stream seeded by (seed, salt). The same (seed, salt) gives the
// same tensor on every machine.
#pragma once

#include <esm/esm.h>

#include <cstdint>

namespace esm_test {

inline esm::Tensor random_tensor(const esm::Shape& s, uint64_t seed, float scale = 1.0f, uint64_t salt = 12345) {
  esm::Tensor t = esm::Tensor::zeros(s);
  float* p = t.data<float>();
  uint64_t z = seed * 0x9E3779B97F4A7C15ull + salt;
  for (int64_t i = 0; i < t.numel(); ++i) {
    z ^= z << 13;
    z ^= z >> 7;
    z ^= z << 17;
    p[i] = scale * (static_cast<float>(static_cast<int64_t>(z >> 40) - (int64_t(1) << 23)) / float(1 << 23));
  }
  return t;
}

}  // namespace esm_test
