// esm CUDA backend: concat, crop, pad and the input image normalisation;
// the logic is bodies/copy.cuh.
#include "launch_common.cuh"

namespace esm {
namespace cuda {
namespace kern {
template <typename T>
struct ConcatF {
  const T* x;
  T* y;
  dev::ConcatDesc d;
  __device__ void operator()(int64_t i) const { dev::concat_body(x, y, d, i); }
};
template <typename T>
struct CropF {
  const T* x;
  T* y;
  dev::CropDesc d;
  __device__ void operator()(int64_t i) const { dev::crop_body(x, y, d, i); }
};
template <typename T>
struct PadF {
  const T* x;
  T* y;
  dev::Pad2dDesc d;
  __device__ void operator()(int64_t i) const { dev::pad2d_body(x, y, d, i); }
};
template <typename T>
struct NormalizeF {
  const uint8_t* img;
  T* y;
  dev::NormalizeDesc d;
  __device__ void operator()(int64_t i) const { dev::normalize_body(img, y, d, i); }
};
}  // namespace kern

namespace launch {
void concat(const void* x, void* y, const dev::ConcatDesc& d, int64_t n, int dt, void* stream) {
  ESM_CUDA_DISPATCH(dt, kern::for_each(kern::ConcatF<T>{static_cast<const T*>(x), static_cast<T*>(y), d}, n, stream));
}
void crop(const void* x, void* y, const dev::CropDesc& d, int64_t n, int dt, void* stream) {
  ESM_CUDA_DISPATCH(dt, kern::for_each(kern::CropF<T>{static_cast<const T*>(x), static_cast<T*>(y), d}, n, stream));
}
void pad2d(const void* x, void* y, const dev::Pad2dDesc& d, int64_t n, int dt, void* stream) {
  ESM_CUDA_DISPATCH(dt, kern::for_each(kern::PadF<T>{static_cast<const T*>(x), static_cast<T*>(y), d}, n, stream));
}
void normalize(const uint8_t* img, void* y, const dev::NormalizeDesc& d, int64_t n, int dt, void* stream) {
  ESM_CUDA_DISPATCH(dt, kern::for_each(kern::NormalizeF<T>{img, static_cast<T*>(y), d}, n, stream));
}
}  // namespace launch
}  // namespace cuda
}  // namespace esm
