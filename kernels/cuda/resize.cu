// esm CUDA backend: nearest / bilinear resize; the logic is bodies/resize.cuh.
#include "launch_common.cuh"

namespace esm {
namespace cuda {
namespace kern {
template <typename T>
struct ResizeF {
  const T* x;
  T* y;
  dev::ResizeDesc d;
  __device__ void operator()(int64_t i) const { dev::resize_body(x, y, d, i); }
};
}  // namespace kern

namespace launch {
void resize(const void* x, void* y, const dev::ResizeDesc& d, int64_t n, int dt, void* stream) {
  ESM_CUDA_DISPATCH(dt, kern::for_each(kern::ResizeF<T>{static_cast<const T*>(x), static_cast<T*>(y), d}, n, stream));
}
}  // namespace launch
}  // namespace cuda
}  // namespace esm
