#!/usr/bin/env bash
# Builds the operator tests without xsimd, on the scalar `vf` fallback of
# include/esm/ops/simd/simd.h (what a compiler without xsimd's headers
# gets), and runs them: the fast paths against the scalar specifications and
# their bit-identity checks (loop orders, thread counts).
#
#   bash scripts/scalar_ops.sh      build in build-scalar (ESM_SCALAR_BUILD_DIR), then ctest -L ops
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
BUILD=${ESM_SCALAR_BUILD_DIR:-build-scalar}
# A -NOTFOUND value keeps CMakeLists.txt's find_path for xsimd from adding it.
cmake -S . -B "$BUILD" -DCMAKE_BUILD_TYPE=Release -DESM_XSIMD_INCLUDE_DIR=ESM_XSIMD_INCLUDE_DIR-NOTFOUND \
  -DESM_CUDA=OFF -DESM_BUILD_BENCH=OFF -DESM_BUILD_EXAMPLES=OFF -DESM_INSTALL=OFF
if grep -q ESM_HAVE_XSIMD "$BUILD/tests/CMakeFiles/tests_ops.dir/flags.make"; then
  echo "scalar_ops: the build still has xsimd" >&2
  exit 1
fi
cmake --build "$BUILD" -j "$(nproc)" --target tests_ops
ctest --test-dir "$BUILD" --output-on-failure -j "$(nproc)" -L '^ops$' --no-tests=error
echo "scalar_ops: the ops tests passed on the scalar fallback (no xsimd)"
