// esm CUDA backend: helpers shared by the kernel files (nvcc only).
#pragma once

#include <cuda_runtime.h>

#include "launch.h"

namespace esm {
namespace cuda {
namespace kern {

constexpr int kThreads = 256;

// Grid-stride loop over [0, n) calling f(i): the thin wrapper of every
// per-element body.
template <class F>
__global__ void __launch_bounds__(kThreads) for_each_kernel(F f, int64_t n) {
  for (int64_t i = int64_t(blockIdx.x) * blockDim.x + threadIdx.x; i < n; i += int64_t(gridDim.x) * blockDim.x) f(i);
}

template <class F>
inline void for_each(F f, int64_t n, void* stream) {
  if (n <= 0) return;
  int64_t blocks = (n + kThreads - 1) / kThreads;
  if (blocks > (int64_t(1) << 20)) blocks = int64_t(1) << 20;
  for_each_kernel<F><<<static_cast<unsigned>(blocks), kThreads, 0, static_cast<cudaStream_t>(stream)>>>(f, n);
}

}  // namespace kern
}  // namespace cuda
}  // namespace esm

// Runs `body` with T = float or dev::half_t for activation dtype `dt`.
#define ESM_CUDA_DISPATCH(dt, ...)  \
  do {                              \
    if ((dt) == ::esm::cuda::dev::kF16) { \
      using T = ::esm::cuda::dev::half_t; \
      __VA_ARGS__;                  \
    } else {                        \
      using T = float;              \
      __VA_ARGS__;                  \
    }                               \
  } while (0)
