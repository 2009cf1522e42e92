// esm CUDA backend: conv2d kernels (direct and implicit GEMM, float32 and
// float16 activations); the logic is bodies/conv.cuh.
#include "conv_kernels.cuh"

namespace esm {
namespace cuda {
namespace launch {

void conv2d(const dev::ConvPtrs& p, const dev::ConvDesc& d, int algo, int dt, void* stream) {
  kern::launch_conv_family<2, 0>(p, d, algo, dt, stream);
}

void conv(const dev::ConvPtrs& p, const dev::ConvDesc& d, int algo, int dt, void* stream) {
  const bool two = conv_is_2d(d);
  if (d.transposed) {
    if (two) conv_transpose2d(p, d, algo, dt, stream);
    else conv_transpose3d(p, d, algo, dt, stream);
  } else {
    if (two) conv2d(p, d, algo, dt, stream);
    else conv3d(p, d, algo, dt, stream);
  }
}

}  // namespace launch
}  // namespace cuda
}  // namespace esm
