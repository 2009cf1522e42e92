// esm CUDA backend: disparity regressions (weighted sum; top-k softmax with
// torch.sort's tie order); the logic is bodies/regression.cuh.
#include "launch_common.cuh"

namespace esm {
namespace cuda {
namespace kern {
template <typename T>
struct RegWeightedF {
  const T* cost;
  float* y;
  dev::RegressionDesc d;
  __device__ void operator()(int64_t i) const { dev::regression_weighted_body(cost, y, d, i); }
};
template <typename T>
struct RegTopkF {
  const T* cost;
  float* y;
  dev::SortItem* scratch;
  dev::RegressionDesc d;
  __device__ void operator()(int64_t i) const { dev::regression_topk_body(cost, y, scratch, d, i); }
};
}  // namespace kern

namespace launch {
void regression_weighted(const void* cost, float* y, const dev::RegressionDesc& d, int64_t npix, int dt, void* stream) {
  ESM_CUDA_DISPATCH(dt, kern::for_each(kern::RegWeightedF<T>{static_cast<const T*>(cost), y, d}, npix, stream));
}
void regression_topk(const void* cost, float* y, void* scratch, const dev::RegressionDesc& d, int64_t npix, int dt,
                     void* stream) {
  ESM_CUDA_DISPATCH(dt, kern::for_each(kern::RegTopkF<T>{static_cast<const T*>(cost), y,
                                                          static_cast<dev::SortItem*>(scratch), d},
                                       npix, stream));
}
}  // namespace launch
}  // namespace cuda
}  // namespace esm
