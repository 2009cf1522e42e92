// esm CUDA backend: squeeze-and-excite (pool, the two 1x1 layers, scale);
// the logic is bodies/se.cuh.
#include "launch_common.cuh"

namespace esm {
namespace cuda {
namespace kern {

// One block per plane (n, c): strided partial sums, then a tree.
template <typename T>
__global__ void __launch_bounds__(dev::kSePoolThreads) se_pool_kernel(const T* x, float* mean, dev::SeDesc d) {
  __shared__ float sm[dev::kSePoolThreads];
  const int tid = static_cast<int>(threadIdx.x);
  const int64_t nc = blockIdx.x;
  sm[tid] = dev::se_pool_partial(x, d, nc, tid);
  __syncthreads();
  for (int half = dev::kSePoolThreads / 2; half > 0; half >>= 1) {
    dev::se_pool_tree(sm, tid, half);
    __syncthreads();
  }
  if (tid == 0) mean[nc] = dev::se_pool_mean(sm, d);
}

// One block per image n: hidden into shared memory, then the gate.
__global__ void __launch_bounds__(dev::kSeFcThreads) se_fc_kernel(const float* mean, const float* wr, const float* br,
                                                                  const float* we, const float* be, float* gate,
                                                                  dev::SeDesc d) {
  __shared__ float hidden[dev::kSeMaxReduce];
  const int n = static_cast<int>(blockIdx.x);
  for (int r = threadIdx.x; r < d.r; r += blockDim.x) hidden[r] = dev::se_hidden_body(mean, wr, br, d, n, r);
  __syncthreads();
  for (int c = threadIdx.x; c < d.c; c += blockDim.x)
    gate[int64_t(n) * d.c + c] = dev::se_gate_body(hidden, we, be, d, c);
}

template <typename T>
struct SeScaleF {
  const T* x;
  const float* gate;
  T* y;
  dev::SeDesc d;
  __device__ void operator()(int64_t i) const { dev::se_scale_body(x, gate, y, d, i); }
};

}  // namespace kern

namespace launch {
void se_pool(const void* x, float* mean, const dev::SeDesc& d, int64_t planes, int dt, void* stream) {
  if (planes <= 0) return;
  ESM_CUDA_DISPATCH(dt, (kern::se_pool_kernel<T><<<static_cast<unsigned>(planes), dev::kSePoolThreads, 0,
                                                     static_cast<cudaStream_t>(stream)>>>(static_cast<const T*>(x),
                                                                                          mean, d)));
}
void se_fc(const float* mean, const float* wr, const float* br, const float* we, const float* be, float* gate,
           const dev::SeDesc& d, void* stream) {
  if (d.n <= 0) return;
  kern::se_fc_kernel<<<static_cast<unsigned>(d.n), dev::kSeFcThreads, 0, static_cast<cudaStream_t>(stream)>>>(
      mean, wr, br, we, be, gate, d);
}
void se_scale(const void* x, const float* gate, void* y, const dev::SeDesc& d, int64_t n, int dt, void* stream) {
  ESM_CUDA_DISPATCH(dt, kern::for_each(kern::SeScaleF<T>{static_cast<const T*>(x), gate, static_cast<T*>(y), d}, n,
                                       stream));
}
}  // namespace launch
}  // namespace cuda
}  // namespace esm
