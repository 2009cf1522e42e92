// esm CUDA backend: the convolution kernels (thin wrappers of
// bodies/conv.cuh), instantiated per family by conv2d.cu, conv3d.cu,
// conv_transpose2d.cu and conv_transpose3d.cu.
//
// SP (2 or 3 spatial dims) and TR (transposed) are compile-time: the kernel
// overwrites those descriptor fields with constants, so the compiler drops
// the depth loops and the forward/transposed branches of the bodies.
#pragma once

#include "launch_common.cuh"

namespace esm {
namespace cuda {
namespace kern {

template <int SP, int TR>
__device__ __forceinline__ dev::ConvDesc specialise(const dev::ConvDesc& in) {
  dev::ConvDesc d = in;
  d.transposed = TR;
  if (SP == 2) {
    d.in[0] = d.out[0] = d.k[0] = 1;
    d.stride[0] = d.dil[0] = 1;
    d.pad[0] = 0;
    d.ncls[0] = d.taps[0] = d.q[0] = 1;
  }
  return d;
}

template <int SP, int TR, typename T>
__global__ void __launch_bounds__(kThreads) conv_direct_kernel(dev::ConvPtrs p, dev::ConvDesc din, int64_t n) {
  const dev::ConvDesc d = specialise<SP, TR>(din);
  for (int64_t i = int64_t(blockIdx.x) * blockDim.x + threadIdx.x; i < n; i += int64_t(gridDim.x) * blockDim.x)
    dev::conv_direct_body<T>(p, d, i);
}

template <class Cfg, int SP, int TR, typename T>
__global__ void __launch_bounds__(Cfg::NT) conv_gemm_kernel(dev::ConvPtrs p, dev::ConvDesc din) {
  __shared__ __align__(16) dev::GemmSmem<Cfg> sm;
  const dev::ConvDesc d = specialise<SP, TR>(din);
  dev::GemmThread<Cfg> th;
  const dev::GemmBlock b = dev::gemm_block(d, static_cast<int>(blockIdx.x), static_cast<int>(blockIdx.y),
                                           static_cast<int>(blockIdx.z));
  const int tid = static_cast<int>(threadIdx.x);
  dev::gemm_init<Cfg>(p, d, b, tid, sm, th);
  __syncthreads();
  for (int k0 = 0; k0 < d.kc; k0 += Cfg::BK) {
    dev::gemm_load<Cfg, T>(p, d, b, tid, k0, sm, th);
    __syncthreads();
    dev::gemm_compute<Cfg>(tid, sm, th);
    __syncthreads();
  }
  dev::gemm_store<Cfg, T>(p, d, b, tid, th);
}

template <class Cfg, int SP, int TR, typename T>
inline void launch_gemm(const dev::ConvPtrs& p, const dev::ConvDesc& d, cudaStream_t s) {
  int64_t gx;
  int gy, gz;
  dev::gemm_grid<Cfg>(d, &gx, &gy, &gz);
  if (gx <= 0 || gy <= 0 || gz <= 0) return;
  conv_gemm_kernel<Cfg, SP, TR, T><<<dim3(static_cast<unsigned>(gx), gy, gz), Cfg::NT, 0, s>>>(p, d);
}

template <int SP, int TR, typename T>
inline void launch_conv_t(const dev::ConvPtrs& p, const dev::ConvDesc& d, int algo, cudaStream_t s) {
  switch (algo) {
    case dev::kAlgoG64: launch_gemm<dev::CfgG64, SP, TR, T>(p, d, s); return;
    case dev::kAlgoG32: launch_gemm<dev::CfgG32, SP, TR, T>(p, d, s); return;
    case dev::kAlgoG16: launch_gemm<dev::CfgG16, SP, TR, T>(p, d, s); return;
    case dev::kAlgoG8: launch_gemm<dev::CfgG8, SP, TR, T>(p, d, s); return;
    default: {
      const int64_t n = int64_t(d.n) * d.cout * d.out_sp;
      if (n <= 0) return;
      int64_t blocks = (n + kThreads - 1) / kThreads;
      if (blocks > (int64_t(1) << 20)) blocks = int64_t(1) << 20;
      conv_direct_kernel<SP, TR, T><<<static_cast<unsigned>(blocks), kThreads, 0, s>>>(p, d, n);
    }
  }
}

template <int SP, int TR>
inline void launch_conv_family(const dev::ConvPtrs& p, const dev::ConvDesc& d, int algo, int dt, void* stream) {
  ESM_CUDA_DISPATCH(dt, (launch_conv_t<SP, TR, T>(p, d, algo, static_cast<cudaStream_t>(stream))));
}

}  // namespace kern
}  // namespace cuda
}  // namespace esm
