// esm CUDA backend: per-pixel layer norm over channels (ShuffleMixer's
// BiasFree_LayerNorm), one pixel (n, h*w) per call:
//   mu = mean_c x, var = mean_c (x - mu)^2, y = (x - mu) / sqrt(var + eps) * w[c]
// Sums in float (the CPU reference uses double).
#pragma once

#include "common.cuh"

namespace esm {
namespace cuda {
namespace dev {

struct LayerNormDesc {
  int n = 1, c = 1;
  int64_t hw = 1;
  float eps = 1e-5f;
};

template <typename T>
ESM_HD void layernorm_body(const T* x, const float* w, T* y, const LayerNormDesc& d, int64_t pix) {
  const int64_t n = pix / d.hw, i = pix % d.hw;
  const T* xn = x + n * d.c * d.hw + i;
  T* yn = y + n * d.c * d.hw + i;
  float s = 0.0f;
  for (int c = 0; c < d.c; ++c) s += ld(xn, int64_t(c) * d.hw);
  const float mu = s / static_cast<float>(d.c);
  float v = 0.0f;
  for (int c = 0; c < d.c; ++c) {
    const float t = ld(xn, int64_t(c) * d.hw) - mu;
    v = fma_f(t, t, v);
  }
  const float sd = sqrt_f(v / static_cast<float>(d.c) + d.eps);
  for (int c = 0; c < d.c; ++c) st(yn, int64_t(c) * d.hw, (ld(xn, int64_t(c) * d.hw) - mu) / sd * w[c]);
}

}  // namespace dev
}  // namespace cuda
}  // namespace esm
