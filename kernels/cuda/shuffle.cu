// esm CUDA backend: pixel shuffle (+ activation) and channel shuffle; the
// logic is bodies/shuffle.cuh.
#include "launch_common.cuh"

namespace esm {
namespace cuda {
namespace kern {
template <typename T>
struct PixelShuffleF {
  const T* x;
  T* y;
  dev::PixelShuffleDesc d;
  __device__ void operator()(int64_t i) const { dev::pixel_shuffle_body(x, y, d, i); }
};
template <typename T>
struct ChannelShuffleF {
  const T* x;
  T* y;
  dev::ChannelShuffleDesc d;
  __device__ void operator()(int64_t i) const { dev::channel_shuffle_body(x, y, d, i); }
};
}  // namespace kern

namespace launch {
void pixel_shuffle(const void* x, void* y, const dev::PixelShuffleDesc& d, int64_t n, int dt, void* stream) {
  ESM_CUDA_DISPATCH(dt, kern::for_each(kern::PixelShuffleF<T>{static_cast<const T*>(x), static_cast<T*>(y), d}, n,
                                       stream));
}
void channel_shuffle(const void* x, void* y, const dev::ChannelShuffleDesc& d, int64_t n, int dt, void* stream) {
  ESM_CUDA_DISPATCH(dt, kern::for_each(kern::ChannelShuffleF<T>{static_cast<const T*>(x), static_cast<T*>(y), d}, n,
                                       stream));
}
}  // namespace launch
}  // namespace cuda
}  // namespace esm
