#!/usr/bin/env bash
# Cross-builds esm for 64-bit ARM (AArch64: NEON through xsimd, the
# Jetson-class boards) with Debian's cross toolchain and runs the operator
# tests under qemu's user-mode emulator (cmake/aarch64-linux-gnu.cmake):
# the scalar specifications, every SIMD path against them, the PyTorch
# goldens and the SIMD activations' accuracy bounds, on NEON.
#
#   bash scripts/cross_arm64.sh      build in build-arm64 (ESM_ARM64_BUILD_DIR), then ctest
#
# Under emulation the tests run ~20x slower than natively; the model-level
# tests are left to native ARM machines.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh g++-aarch64-linux-gnu qemu-user
BUILD=${ESM_ARM64_BUILD_DIR:-build-arm64}
cmake -S . -B "$BUILD" -DCMAKE_TOOLCHAIN_FILE=cmake/aarch64-linux-gnu.cmake -DCMAKE_BUILD_TYPE=Release \
  -DESM_NATIVE=OFF -DESM_CUDA=OFF -DESM_BUILD_BENCH=OFF -DESM_BUILD_EXAMPLES=OFF -DESM_INSTALL=OFF
# The ops group (tests/CMakeLists.txt: _esm_group_ops) is one unity executable,
# and its tests carry the label `ops`; a file added to the group is run here too.
cmake --build "$BUILD" -j "$(nproc)" --target tests_ops
ctest --test-dir "$BUILD" --output-on-failure -j "$(nproc)" -L '^ops$' --no-tests=error
echo "cross_arm64: AArch64 (NEON) build: the ops tests ($(ctest --test-dir "$BUILD" -N -L '^ops$' | grep -cE 'Test +#')) passed under qemu"
