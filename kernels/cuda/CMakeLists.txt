# The optional CUDA backend: static library esm_cuda (alias esm::cuda),
# added by the top-level CMakeLists.txt when ESM_CUDA is ON.
#
# Kernels (*.cu) include only kernels/cuda/bodies and launch.h (never
# esm.h); host code (*.cpp: device runner, DeviceModel) is C++ against the
# CUDA runtime. No cuDNN/cuBLAS/TensorRT. Architectures:
# CMAKE_CUDA_ARCHITECTURES (default "87;90", set by the top level).
find_package(CUDAToolkit REQUIRED)

add_library(esm_cuda STATIC
  conv2d.cu conv3d.cu conv_transpose2d.cu conv_transpose3d.cu
  elementwise.cu layernorm.cu shuffle.cu resize.cu concat.cu
  squeeze_excite.cu cost_volume.cu regression.cu
  device_exec.cpp model.cpp)
add_library(esm::cuda ALIAS esm_cuda)
set_target_properties(esm_cuda PROPERTIES
  CUDA_STANDARD 17 CUDA_STANDARD_REQUIRED ON
  POSITION_INDEPENDENT_CODE ON)
target_link_libraries(esm_cuda PUBLIC esm::esm CUDA::cudart_static)
# --fmad=false: no implicit a*b+c contraction, so the kernels compute the
# same bits as the bodies run on the host (tests/test_cuda_host.cpp); the
# hot loops use explicit fmaf.
target_compile_options(esm_cuda PRIVATE
  $<$<COMPILE_LANGUAGE:CUDA>:--fmad=false -Xcompiler=-Wall,-Wextra>
  $<$<COMPILE_LANGUAGE:CXX>:-Wall -Wextra>)
if(ESM_NATIVE)
  target_compile_options(esm_cuda PRIVATE $<$<COMPILE_LANGUAGE:CXX>:-march=native>)
endif()

# The benchmark of scripts/gpu_check.sh.
add_executable(esm-cuda-bench bench_cuda.cpp)
target_link_libraries(esm-cuda-bench PRIVATE esm::cuda esm_build_flags)

# The device test: runs only where a GPU is present (skips with a message otherwise).
if(ESM_BUILD_TESTS AND TARGET esm_test_main)
  add_executable(test_cuda_device ${PROJECT_SOURCE_DIR}/tests/test_cuda_device.cxx)
  target_link_libraries(test_cuda_device PRIVATE esm_test_main esm::cuda)
  add_test(NAME test_cuda_device COMMAND test_cuda_device WORKING_DIRECTORY ${PROJECT_BINARY_DIR}/tests)
  set_tests_properties(test_cuda_device PROPERTIES TIMEOUT 1800)
endif()
