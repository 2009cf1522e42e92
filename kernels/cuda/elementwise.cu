// esm CUDA backend: element-wise kernels (broadcast add/mul, scale, dtype
// conversion, activation); the logic is bodies/elementwise.cuh.
#include "launch_common.cuh"

namespace esm {
namespace cuda {
namespace kern {

template <typename T>
struct BinaryF {
  const T* a;
  const T* b;
  T* y;
  dev::BinaryDesc d;
  __device__ void operator()(int64_t i) const { dev::binary_body(a, b, y, d, i); }
};
template <typename T>
struct ScaleF {
  const T* x;
  T* y;
  float s;
  __device__ void operator()(int64_t i) const { dev::scale_body(x, y, s, i); }
};
template <typename TI, typename TO>
struct ConvertF {
  const TI* x;
  TO* y;
  __device__ void operator()(int64_t i) const { dev::convert_body(x, y, i); }
};
template <typename T>
struct ActF {
  const T* x;
  T* y;
  int act;
  __device__ void operator()(int64_t i) const { dev::activation_body(x, y, act, i); }
};

}  // namespace kern

namespace launch {

void binary(const void* a, const void* b, void* y, const dev::BinaryDesc& d, int64_t n, int dt, void* stream) {
  ESM_CUDA_DISPATCH(dt, kern::for_each(kern::BinaryF<T>{static_cast<const T*>(a), static_cast<const T*>(b),
                                                         static_cast<T*>(y), d},
                                       n, stream));
}

void scale(const void* x, void* y, float s, int64_t n, int dt, void* stream) {
  ESM_CUDA_DISPATCH(dt, kern::for_each(kern::ScaleF<T>{static_cast<const T*>(x), static_cast<T*>(y), s}, n, stream));
}

void convert(const void* x, int dt_in, void* y, int dt_out, int64_t n, void* stream) {
  using H = dev::half_t;
  if (dt_in == dev::kF32 && dt_out == dev::kF16)
    kern::for_each(kern::ConvertF<float, H>{static_cast<const float*>(x), static_cast<H*>(y)}, n, stream);
  else if (dt_in == dev::kF16 && dt_out == dev::kF32)
    kern::for_each(kern::ConvertF<H, float>{static_cast<const H*>(x), static_cast<float*>(y)}, n, stream);
  else if (dt_in == dev::kF32 && dt_out == dev::kF32)
    kern::for_each(kern::ConvertF<float, float>{static_cast<const float*>(x), static_cast<float*>(y)}, n, stream);
  else
    kern::for_each(kern::ConvertF<H, H>{static_cast<const H*>(x), static_cast<H*>(y)}, n, stream);
}

void activation(const void* x, void* y, int act, int64_t n, int dt, void* stream) {
  ESM_CUDA_DISPATCH(dt, kern::for_each(kern::ActF<T>{static_cast<const T*>(x), static_cast<T*>(y), act}, n, stream));
}

}  // namespace launch
}  // namespace cuda
}  // namespace esm
