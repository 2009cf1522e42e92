// esm CUDA backend: conv3d kernels (direct and implicit GEMM, float32 and
// float16 activations); the logic is bodies/conv.cuh.
#include "conv_kernels.cuh"

namespace esm {
namespace cuda {
namespace launch {

void conv3d(const dev::ConvPtrs& p, const dev::ConvDesc& d, int algo, int dt, void* stream) {
  kern::launch_conv_family<3, 0>(p, d, algo, dt, stream);
}

}  // namespace launch
}  // namespace cuda
}  // namespace esm
