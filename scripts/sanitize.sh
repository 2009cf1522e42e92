#!/usr/bin/env bash
# Sanitizer builds of the test suite.
#
#   bash scripts/sanitize.sh          both of the below, ASan + UBSan first
#   bash scripts/sanitize.sh --asan   AddressSanitizer + UndefinedBehaviorSanitizer build of the
#                                     whole suite (and the tools it runs) in build-asan, then ctest
#   bash scripts/sanitize.sh --tsan   ThreadSanitizer build of tests/test_concurrency.cpp in
#                                     build-tsan (without OpenMP: libgomp is not instrumented and
#                                     gives false reports), then runs it
#
# ASan runs with leak detection on; UBSan stops at the first report
# (-fno-sanitize-recover=all and halt_on_error=1, from ESM_SANITIZE in
# CMakeLists.txt), except the two stb_image cases in tests/sanitizers/ubsan.supp.
# ESM_ASAN_BUILD_DIR / ESM_TSAN_BUILD_DIR replace the build folders.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
MODE=${1:-all}
JOBS=$(nproc)

tsan() {
  BUILD=${ESM_TSAN_BUILD_DIR:-build-tsan}
  cmake -S . -B "$BUILD" -DCMAKE_BUILD_TYPE=RelWithDebInfo -DCMAKE_CXX_FLAGS_RELWITHDEBINFO="-O1 -g1 -DNDEBUG" \
    -DESM_BUILD_BENCH=OFF -DESM_BUILD_EXAMPLES=OFF -DESM_CUDA=OFF -DESM_INSTALL=OFF -DESM_TEST_UNITY=OFF \
    -DCMAKE_DISABLE_FIND_PACKAGE_OpenMP=ON -DCMAKE_CXX_FLAGS="-fsanitize=thread" \
    -DCMAKE_EXE_LINKER_FLAGS="-fsanitize=thread"
  cmake --build "$BUILD" -j "$JOBS" --target test_concurrency
  export TSAN_OPTIONS=${TSAN_OPTIONS:-halt_on_error=1:second_deadlock_stack=1}
  (cd "$BUILD/tests" && ./test_concurrency)
  echo "sanitize: ThreadSanitizer: test_concurrency passed"
}

asan() {
  BUILD=${ESM_ASAN_BUILD_DIR:-build-asan}
  # -O2 -g1 (RelWithDebInfo with its flags replaced, so no -O3 is added), line numbers in
  # reports. Measured on test_fused_ir (2-core EPYC, 2026-12-22): it compiles in the same time at
  # -O1 and -O2 (1m59 / 1m54) and runs 138 s at -O1, 122 s at -O2. (Before simd.h's x86 ops were
  # written with the intrinsics themselves it ran 287 s at -O2: xsimd's operators stayed calls
  # and the GEMM tile's accumulators lived in instrumented memory.) Not built: the benchmarks
  # (not tests), the CUDA backend (nvcc code is not instrumented; its host logic,
  # tests/test_cuda_host.cpp, is plain C++ and is part of this build) and the
  # install rules (the install_consumer packaging test builds an uninstrumented consumer; it runs
  # in scripts/test.sh).
  cmake -S . -B "$BUILD" -DCMAKE_BUILD_TYPE=RelWithDebInfo -DCMAKE_CXX_FLAGS_RELWITHDEBINFO="-O2 -g1 -DNDEBUG" \
    -DESM_SANITIZE=ON -DESM_BUILD_BENCH=OFF -DESM_CUDA=OFF -DESM_INSTALL=OFF ${ESM_CMAKE_ARGS:-}
  cmake --build "$BUILD" -j "$JOBS"
  export ASAN_OPTIONS=${ASAN_OPTIONS:-detect_leaks=1:abort_on_error=0:strict_string_checks=1:detect_stack_use_after_return=1}
  # (each test also gets these from CTest, tests/CMakeLists.txt)
  export UBSAN_OPTIONS=${UBSAN_OPTIONS:-print_stacktrace=1:halt_on_error=1:suppressions=$PWD/tests/sanitizers/ubsan.supp}
  ctest --test-dir "$BUILD" --output-on-failure -j "$JOBS"
  echo "sanitize: AddressSanitizer + UndefinedBehaviorSanitizer: all tests passed"
}

case "$MODE" in
  all) asan; tsan ;;
  --asan) asan ;;
  --tsan) tsan ;;
  *) echo "usage: $0 [--asan|--tsan]" >&2; exit 2 ;;
esac
