// esm CUDA backend: group-wise correlation and normalised correlation cost
// volumes; the logic is bodies/cost_volume.cuh.
#include "launch_common.cuh"

namespace esm {
namespace cuda {
namespace kern {
template <typename T>
struct GwcF {
  const T* fl;
  const T* fr;
  T* y;
  dev::CostVolumeDesc d;
  __device__ void operator()(int64_t i) const { dev::gwc_body(fl, fr, y, d, i); }
};
template <typename T>
struct NcNormF {
  const T* f;
  float* out;
  dev::CostVolumeDesc d;
  __device__ void operator()(int64_t i) const { dev::norm_corr_normalize_body(f, out, d, i); }
};
template <typename T>
struct NcCorrF {
  const float* nl;
  const float* nr;
  T* y;
  dev::CostVolumeDesc d;
  __device__ void operator()(int64_t i) const { dev::norm_corr_body(nl, nr, y, d, i); }
};
}  // namespace kern

namespace launch {
void gwc(const void* fl, const void* fr, void* y, const dev::CostVolumeDesc& d, int64_t n, int dt, void* stream) {
  ESM_CUDA_DISPATCH(dt, kern::for_each(kern::GwcF<T>{static_cast<const T*>(fl), static_cast<const T*>(fr),
                                                      static_cast<T*>(y), d},
                                       n, stream));
}
void nc_normalize(const void* f, float* out, const dev::CostVolumeDesc& d, int64_t npix, int dt, void* stream) {
  ESM_CUDA_DISPATCH(dt, kern::for_each(kern::NcNormF<T>{static_cast<const T*>(f), out, d}, npix, stream));
}
void nc_corr(const float* nl, const float* nr, void* y, const dev::CostVolumeDesc& d, int64_t n, int dt, void* stream) {
  ESM_CUDA_DISPATCH(dt, kern::for_each(kern::NcCorrF<T>{nl, nr, static_cast<T*>(y), d}, n, stream));
}
}  // namespace launch
}  // namespace cuda
}  // namespace esm
