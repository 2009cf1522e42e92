// esm CUDA backend: squeeze-and-excite bodies.
//
//   mean[n, c] = mean over H, W of x          (se_pool: one block per (n, c))
//   hidden[r]  = act(b_r[r] + sum_c w_r[r, c] mean[n, c])
//   gate[n, c] = gate(b_e[c] + sum_r w_e[c, r] hidden[r])   (se_fc: one block per n)
//   y = x * gate[n, c]                        (se_scale, or fused into the
//                                              next 1x1 conv as its input scale)
// The pool is a block reduction: each thread sums a strided subset, then
// a shared-memory tree; both are ESM_HD phases (the host runs them for
// every thread in turn), so host and device sum in the same order.
#pragma once

#include "common.cuh"

namespace esm {
namespace cuda {
namespace dev {

constexpr int kSePoolThreads = 256;
constexpr int kSeFcThreads = 256;
constexpr int kSeMaxReduce = 256;  // R (hidden width) limit of se_fc

struct SeDesc {
  int n = 1, c = 1, r = 1;
  int64_t hw = 1;
  int act = kActSiLU, gate = kActSigmoid;
};

// Phase 1 of the pool of plane nc: thread tid's partial sum.
template <typename T>
ESM_HD float se_pool_partial(const T* x, const SeDesc& d, int64_t nc, int tid) {
  const T* p = x + nc * d.hw;
  float s = 0.0f;
  for (int64_t i = tid; i < d.hw; i += kSePoolThreads) s += ld(p, i);
  return s;
}

// Phase 2: one tree level (stride `half`): sm[tid] += sm[tid + half] for tid < half.
ESM_HD void se_pool_tree(float* sm, int tid, int half) {
  if (tid < half) sm[tid] += sm[tid + half];
}

// Phase 3: the mean from the tree's root.
ESM_HD float se_pool_mean(const float* sm, const SeDesc& d) { return sm[0] / static_cast<float>(d.hw); }

// hidden[r] of image n.
ESM_HD float se_hidden_body(const float* mean, const float* wr, const float* br, const SeDesc& d, int n, int r) {
  float s = br ? br[r] : 0.0f;
  const float* m = mean + int64_t(n) * d.c;
  for (int c = 0; c < d.c; ++c) s = fma_f(wr[int64_t(r) * d.c + c], m[c], s);
  return apply_act(d.act, s);
}

// gate[n, c] from the hidden vector of image n.
ESM_HD float se_gate_body(const float* hidden, const float* we, const float* be, const SeDesc& d, int c) {
  float s = be ? be[c] : 0.0f;
  for (int r = 0; r < d.r; ++r) s = fma_f(we[int64_t(c) * d.r + r], hidden[r], s);
  return apply_act(d.gate, s);
}

template <typename T>
ESM_HD void se_scale_body(const T* x, const float* gate, T* y, const SeDesc& d, int64_t i) {
  st(y, i, ld(x, i) * gate[i / d.hw]);
}

}  // namespace dev
}  // namespace cuda
}  // namespace esm
