#!/usr/bin/env bash
# Builds the libFuzzer targets of tests/fuzz (clang, -fsanitize=fuzzer,
# address,undefined) in build-fuzz/ and runs each for SECONDS (default 60).
#
#   bash scripts/fuzz.sh [SECONDS] [TARGET...]     e.g. bash scripts/fuzz.sh 3600 fuzz_image
#
# Targets: fuzz_esmw fuzz_checkpoint fuzz_image fuzz_pfm. Each starts from
# its checked-in seeds (tests/fuzz/corpus/<target>/, read only) plus the
# inputs earlier runs found (build-fuzz/corpus/<target>/, kept between runs).
# A finding (crash, sanitizer report, exception other than esm::Error, leak,
# >2 GB allocation, >10 s input) stops that target and leaves the input in
# build-fuzz/artifacts/; the script then fails. Replay one with
#   build-fuzz/<target> build-fuzz/artifacts/<file>
# Environment: ESM_FUZZ_JOBS=N runs N processes per target (default 1),
# ESM_FUZZ_FLAGS adds libFuzzer flags, ESM_FUZZ_BUILD_DIR replaces build-fuzz.
set -euo pipefail
cd "$(dirname "$0")/.."
SECS=${1:-60}
shift || true
TARGETS=("$@")
[ ${#TARGETS[@]} -gt 0 ] || TARGETS=(fuzz_esmw fuzz_checkpoint fuzz_image fuzz_pfm)
OUT=${ESM_FUZZ_BUILD_DIR:-build-fuzz}

bash scripts/setup.sh
# clang with the libFuzzer and sanitizer runtimes (Debian: clang + libclang-rt-<v>-dev).
CXX=""
for c in clang++ clang++-14 clang++-15 clang++-16; do
  if command -v "$c" > /dev/null; then CXX=$c; break; fi
done
probe() {
  echo 'extern "C" int LLVMFuzzerTestOneInput(const unsigned char*, unsigned long) { return 0; }' > "$OUT/probe.cpp"
  "$CXX" -fsanitize=fuzzer,address,undefined "$OUT/probe.cpp" -o "$OUT/probe" > /dev/null 2>&1
}
mkdir -p "$OUT"
if [ -z "$CXX" ] || ! probe; then
  echo "fuzz: installing clang and its libFuzzer/sanitizer runtimes"
  SUDO=""
  if [ "$(id -u)" != 0 ]; then SUDO=sudo; fi
  $SUDO apt-get update -q
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q --no-install-recommends clang libclang-rt-dev ||
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q --no-install-recommends clang-14 libclang-rt-14-dev
  for c in clang++ clang++-14; do
    if command -v "$c" > /dev/null; then CXX=$c; break; fi
  done
  probe || { echo "fuzz: $CXX cannot link -fsanitize=fuzzer" >&2; exit 1; }
fi

FLAGS=(-std=c++17 -g -O1 -fno-omit-frame-pointer -Wall -Wextra
       -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all -fsanitize-recover=shift-exponent,signed-integer-overflow
       -Iinclude -Itests/fuzz -I/usr/include/stb -DESM_HAVE_STB=1)
for t in "${TARGETS[@]}"; do
  if [ ! -x "$OUT/$t" ] || [ -n "$(find include tests/fuzz -newer "$OUT/$t" -name '*.h' -o -newer "$OUT/$t" -name "$t.cpp" | head -1)" ]; then
    echo "fuzz: building $t"
    "$CXX" "${FLAGS[@]}" "tests/fuzz/$t.cpp" -o "$OUT/$t"
  fi
done

export ASAN_OPTIONS=${ASAN_OPTIONS:-detect_leaks=1:allocator_may_return_null=0}
# shift-exponent and signed-integer-overflow are recoverable only so that
# tests/sanitizers/ubsan.supp can name the two known stb_image 2.27 cases;
# halt_on_error=1 stops at any other.
export UBSAN_OPTIONS=${UBSAN_OPTIONS:-print_stacktrace=1:halt_on_error=1:suppressions=$PWD/tests/sanitizers/ubsan.supp}
status=0
summary=()
for t in "${TARGETS[@]}"; do
  mkdir -p "$OUT/corpus/$t" "$OUT/artifacts"
  echo "fuzz: $t for ${SECS}s"
  log="$OUT/$t.log"
  set +e
  "$OUT/$t" "$OUT/corpus/$t" "tests/fuzz/corpus/$t" -max_total_time="$SECS" -timeout=10 -rss_limit_mb=2048 \
    -malloc_limit_mb=2048 -print_final_stats=1 -artifact_prefix="$OUT/artifacts/$t-" \
    ${ESM_FUZZ_JOBS:+-jobs=$ESM_FUZZ_JOBS -workers=$ESM_FUZZ_JOBS} ${ESM_FUZZ_FLAGS:-} > "$log" 2>&1
  rc=$?
  set -e
  execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | awk '{s += $2} END {print s + 0}')
  cov=$(grep -o 'cov: [0-9]*' "$log" | tail -1 | awk '{print $2}')
  if [ $rc -ne 0 ]; then
    status=1
    summary+=("$t: FINDING (exit $rc) after $execs runs; see $log and $OUT/artifacts/")
    grep -E 'ERROR|SUMMARY|runtime error|Test unit written|terminate' "$log" | head -20 || true
  else
    summary+=("$t: ok, $execs runs in ${SECS}s, coverage $cov edges, corpus $(ls "$OUT/corpus/$t" | wc -l) files")
  fi
done
printf 'fuzz: %s\n' "${summary[@]}"
exit $status
