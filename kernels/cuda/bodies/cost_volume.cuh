// esm CUDA backend: stereo cost volumes, one volume element per call.
//   gwc:  V[n, g, d, y, x] = mean over the Cg channels of group g of fL[c, y, x] * fR[c, y, x - d]
//   corr: V[n, 0, d, y, x] = mean over C of nL[c, y, x] * nR[c, y, x - d],
//         n = f / (|f| + eps) per pixel (norm_corr_normalize_body, into a float scratch)
// Both are 0 for x < d (any max_disp, also > W).
#pragma once

#include "common.cuh"

namespace esm {
namespace cuda {
namespace dev {

struct CostVolumeDesc {
  int n = 1, c = 1, h = 1, w = 1, groups = 1, max_disp = 1;
  float eps = 1e-5f;
};

template <typename T>
ESM_HD void gwc_body(const T* fl, const T* fr, T* y, const CostVolumeDesc& d, int64_t idx) {
  const int64_t HW = int64_t(d.h) * d.w;
  const int x = static_cast<int>(idx % d.w);
  const int64_t yy = (idx / d.w) % d.h;
  const int disp = static_cast<int>((idx / HW) % d.max_disp);
  const int64_t ng = idx / (HW * d.max_disp);
  const int g = static_cast<int>(ng % d.groups);
  const int64_t n = ng / d.groups;
  if (x < disp) {
    st(y, idx, 0.0f);
    return;
  }
  const int cg = d.c / d.groups;
  const int64_t base = (n * d.c + int64_t(g) * cg) * HW + yy * d.w;
  float s = 0.0f;
  for (int c = 0; c < cg; ++c) {
    const float prod = ld(fl, base + c * HW + x) * ld(fr, base + c * HW + x - disp);
    s += prod;
  }
  st(y, idx, s / static_cast<float>(cg));
}

// Pixel pix of [N, H*W]: out[n, c, pix] = f[n, c, pix] / (float(sqrt(sum_c f^2)) + eps),
// the sum in double as the CPU reference.
template <typename T>
ESM_HD void norm_corr_normalize_body(const T* f, float* out, const CostVolumeDesc& d, int64_t pix) {
  const int64_t HW = int64_t(d.h) * d.w;
  const int64_t n = pix / HW, i = pix % HW;
  const T* p = f + n * d.c * HW + i;
  double s = 0.0;
  for (int c = 0; c < d.c; ++c) {
    const double v = static_cast<double>(ld(p, int64_t(c) * HW));
    s += v * v;
  }
  const float denom = static_cast<float>(sqrt_d(s)) + d.eps;
  float* o = out + n * d.c * HW + i;
  for (int c = 0; c < d.c; ++c) o[int64_t(c) * HW] = ld(p, int64_t(c) * HW) / denom;
}

template <typename T>
ESM_HD void norm_corr_body(const float* nl, const float* nr, T* y, const CostVolumeDesc& d, int64_t idx) {
  const int64_t HW = int64_t(d.h) * d.w;
  const int x = static_cast<int>(idx % d.w);
  const int64_t yy = (idx / d.w) % d.h;
  const int disp = static_cast<int>((idx / HW) % d.max_disp);
  const int64_t n = idx / (HW * d.max_disp);
  if (x < disp) {
    st(y, idx, 0.0f);
    return;
  }
  const int64_t base = n * d.c * HW + yy * d.w;
  float s = 0.0f;
  for (int c = 0; c < d.c; ++c) {
    const float prod = nl[base + c * HW + x] * nr[base + c * HW + x - disp];
    s += prod;
  }
  st(y, idx, s / static_cast<float>(d.c));
}

}  // namespace dev
}  // namespace cuda
}  // namespace esm
