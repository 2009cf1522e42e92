// esm CUDA backend: per-pixel channel layer norm; the logic is bodies/layernorm.cuh.
#include "launch_common.cuh"

namespace esm {
namespace cuda {
namespace kern {
template <typename T>
struct LayerNormF {
  const T* x;
  const float* w;
  T* y;
  dev::LayerNormDesc d;
  __device__ void operator()(int64_t i) const { dev::layernorm_body(x, w, y, d, i); }
};
}  // namespace kern

namespace launch {
void layernorm(const void* x, const float* w, void* y, const dev::LayerNormDesc& d, int64_t npix, int dt, void* stream) {
  ESM_CUDA_DISPATCH(dt, kern::for_each(kern::LayerNormF<T>{static_cast<const T*>(x), w, static_cast<T*>(y), d}, npix,
                                       stream));
}
}  // namespace launch
}  // namespace cuda
}  // namespace esm
