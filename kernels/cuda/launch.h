// esm CUDA backend: the kernel launchers (defined in kernels/cuda/*.cu).
//
// Plain C++ declarations (no CUDA headers), so host code compiled by g++
// (kernels/cuda/device_exec.cpp) can call them. Every pointer is a device
// pointer; `dt` is the activation dtype (dev::kF32 or dev::kF16) of the
// tensors typed `void*`; `stream` is a cudaStream_t. Launchers enqueue and
// return (errors surface at the next synchronisation or cudaGetLastError).
#pragma once

#include <cstdint>

#include "bodies/conv.cuh"
#include "bodies/copy.cuh"
#include "bodies/cost_volume.cuh"
#include "bodies/elementwise.cuh"
#include "bodies/layernorm.cuh"
#include "bodies/regression.cuh"
#include "bodies/resize.cuh"
#include "bodies/se.cuh"
#include "bodies/shuffle.cuh"

namespace esm {
namespace cuda {
namespace launch {

// conv2d.cu, conv3d.cu, conv_transpose2d.cu, conv_transpose3d.cu
void conv(const dev::ConvPtrs& p, const dev::ConvDesc& d, int algo, int dt, void* stream);
void conv2d(const dev::ConvPtrs& p, const dev::ConvDesc& d, int algo, int dt, void* stream);
void conv3d(const dev::ConvPtrs& p, const dev::ConvDesc& d, int algo, int dt, void* stream);
void conv_transpose2d(const dev::ConvPtrs& p, const dev::ConvDesc& d, int algo, int dt, void* stream);
void conv_transpose3d(const dev::ConvPtrs& p, const dev::ConvDesc& d, int algo, int dt, void* stream);
// Whether d is a 2-d conv (depth 1, no depth padding): the 2-d kernels run it.
inline bool conv_is_2d(const dev::ConvDesc& d) {
  return d.in[0] == 1 && d.out[0] == 1 && d.k[0] == 1 && d.pad[0] == 0;
}

// elementwise.cu
void binary(const void* a, const void* b, void* y, const dev::BinaryDesc& d, int64_t n, int dt, void* stream);
void scale(const void* x, void* y, float s, int64_t n, int dt, void* stream);
void convert(const void* x, int dt_in, void* y, int dt_out, int64_t n, void* stream);
void activation(const void* x, void* y, int act, int64_t n, int dt, void* stream);

// layernorm.cu
void layernorm(const void* x, const float* w, void* y, const dev::LayerNormDesc& d, int64_t npix, int dt, void* stream);

// shuffle.cu
void pixel_shuffle(const void* x, void* y, const dev::PixelShuffleDesc& d, int64_t n, int dt, void* stream);
void channel_shuffle(const void* x, void* y, const dev::ChannelShuffleDesc& d, int64_t n, int dt, void* stream);

// resize.cu
void resize(const void* x, void* y, const dev::ResizeDesc& d, int64_t n, int dt, void* stream);

// concat.cu (concat, crop, pad, input normalisation)
void concat(const void* x, void* y, const dev::ConcatDesc& d, int64_t n, int dt, void* stream);
void crop(const void* x, void* y, const dev::CropDesc& d, int64_t n, int dt, void* stream);
void pad2d(const void* x, void* y, const dev::Pad2dDesc& d, int64_t n, int dt, void* stream);
void normalize(const uint8_t* img, void* y, const dev::NormalizeDesc& d, int64_t n, int dt, void* stream);

// squeeze_excite.cu
void se_pool(const void* x, float* mean, const dev::SeDesc& d, int64_t planes, int dt, void* stream);
void se_fc(const float* mean, const float* wr, const float* br, const float* we, const float* be, float* gate,
           const dev::SeDesc& d, void* stream);
void se_scale(const void* x, const float* gate, void* y, const dev::SeDesc& d, int64_t n, int dt, void* stream);

// cost_volume.cu
void gwc(const void* fl, const void* fr, void* y, const dev::CostVolumeDesc& d, int64_t n, int dt, void* stream);
void nc_normalize(const void* f, float* out, const dev::CostVolumeDesc& d, int64_t npix, int dt, void* stream);
void nc_corr(const float* nl, const float* nr, void* y, const dev::CostVolumeDesc& d, int64_t n, int dt, void* stream);

// regression.cu
void regression_weighted(const void* cost, float* y, const dev::RegressionDesc& d, int64_t npix, int dt, void* stream);
void regression_topk(const void* cost, float* y, void* scratch, const dev::RegressionDesc& d, int64_t npix, int dt,
                     void* stream);

}  // namespace launch
}  // namespace cuda
}  // namespace esm
