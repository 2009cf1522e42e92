#!/usr/bin/env bash
# The one prepared script for a GPU session (issue #5). On one NVIDIA GPU,
# from the repository root, in about 4-6 minutes (hard budget
# ESM_GPU_BUDGET_S, default 460 s, for all steps together):
#   1. configure + build (ESM_CUDA=ON, the GPU's own architecture, default
#      sm_90): esm_cuda, test_cuda_device, test_cuda_cli, esm-cuda-bench,
#      esm-depth, esm-bench
#   2. test_cuda_device: every op kernel vs the CPU reference ops, all six
#      variants stage by stage vs the CPU model (float32: the CPU tolerances;
#      float16: 2% of each stage's scale), CUDA Graph replay, 8-bit images
#   3. test_cuda_cli: esm-depth --device cuda (fp32, fp16, CUDA Graph) vs
#      --device cpu, esm-bench --device cuda
#   4. esm-cuda-bench: S/M/L-gwc at 384x1248, float32/float16, with and
#      without CUDA Graphs (synthetic weights, seed 2024), per-step profile
#   5. kernels/cuda/bench/torch_bench.py: PyTorch eager (tools/esmstereo/
#      model.py) on the same weights and the same input, in the same run,
#      and esm-vs-PyTorch final disparity
#   6. esm-bench --device cuda (the user-facing tool) on S-gwc and L-gwc
#   7. compute-sanitizer memcheck on a few op tests (only if time is left)
# Every step has a timeout; a failed step is recorded and the script goes
# on. Results: $OUT/gpu_results.md (OUT defaults to ./gpu_out), logs next to
# it; the same markdown (GPU name, steps, tests, both benchmarks, a summary
# with the targets S-gwc < 2 ms, L-gwc < 6 ms, >= 2x PyTorch eager) is
# printed at the end, between "BEGIN/END bench/RESULTS.md block" lines.
# Exit code 0 unless the build failed.
#
# Header-only dependencies the device image may lack -- doctest (tests), stb
# (image files: esm-depth, test_cuda_cli), xsimd (the CPU reference's SIMD
# paths, optional) -- are looked up in the usual places and in
# build-gpu-deps/ (ignored by git). Prepare it here and pass
# carry=["build-gpu-deps"] to the run:
#   mkdir -p build-gpu-deps/doctest build-gpu-deps/stb
#   cp /usr/include/doctest/doctest.h build-gpu-deps/doctest/
#   cp /usr/include/stb/stb_image.h /usr/include/stb/stb_image_write.h build-gpu-deps/stb/
#   cp -r /usr/include/xsimd build-gpu-deps/
# Python: the first of python3, python, /usr/bin/python3 whose torch sees a
# GPU runs PyTorch (the device image's torch is in python3's venv, not in
# /usr/bin/python3); ESM_GPU_PYTHON overrides.
#
# Usage (repository root):  bash scripts/gpu_check.sh
set -o pipefail
cd "$(dirname "$0")/.." || exit 2
ROOT=$(pwd)
OUT=${OUT:-$ROOT/gpu_out}
mkdir -p "$OUT"
RES="$OUT/gpu_results.md"
BUILD=${ESM_GPU_BUILD_DIR:-/tmp/esm-gpu-build}
DUMP=$OUT/dump
mkdir -p "$DUMP"
START=$(date +%s)
BUDGET=${ESM_GPU_BUDGET_S:-460}
DEADLINE=$((START + BUDGET))
JOBS=$(nproc 2>/dev/null || echo 8)
STATUS=()

export PATH="$PATH:/usr/local/cuda/bin"
PY=${ESM_GPU_PYTHON:-}
if [ -z "$PY" ]; then
  for p in python3 python /usr/bin/python3; do
    if command -v "$p" >/dev/null 2>&1 && "$p" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)" \
      >/dev/null 2>&1; then PY=$(command -v "$p"); break; fi
  done
fi
[ -n "$PY" ] || PY=$(command -v python3 || echo /usr/bin/python3)

# run_step NAME CAP_SECONDS LOG CMD...: runs CMD under a timeout of
# min(CAP, time left - 5 s), appends its output to LOG, records the status.
run_step() {
  local name=$1 cap=$2 log=$3
  shift 3
  local now left t rc t0
  now=$(date +%s)
  left=$((DEADLINE - now - 5))
  if [ "$left" -lt 15 ]; then
    STATUS+=("| $name | skipped (no time left) | 0 s |")
    echo "--- $name: skipped (no time left)"
    return 99
  fi
  t=$cap
  [ "$t" -gt "$left" ] && t=$left
  t0=$(date +%s)
  echo "--- $name (timeout ${t}s)"
  echo "=== $name (timeout ${t}s): $*" >>"$log"
  timeout -k 5 "$t" "$@" >>"$log" 2>&1
  rc=$?
  local dt=$(($(date +%s) - t0))
  if [ $rc -eq 0 ]; then STATUS+=("| $name | ok | $dt s |");
  elif [ $rc -eq 124 ] || [ $rc -eq 137 ]; then STATUS+=("| $name | TIMEOUT after ${t}s | $dt s |");
  else STATUS+=("| $name | FAILED (exit $rc) | $dt s |"); fi
  echo "    -> exit $rc after $dt s"
  return $rc
}

# --- 0. environment ---------------------------------------------------------
ENVLOG="$OUT/env.log"
{
  date -u
  uname -a
  nvidia-smi 2>&1 | head -20
  nvidia-smi --query-gpu=name,compute_cap,driver_version,memory.total --format=csv 2>&1
  nvcc --version 2>&1 | tail -2
  cmake --version 2>&1 | head -1
  ninja --version 2>&1
  ${CXX:-c++} --version 2>&1 | head -1
  echo "python: $PY"
  "$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, 'cuDNN', torch.backends.cudnn.version())" 2>&1
} >"$ENVLOG" 2>&1
GPU_NAME=$(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null | head -1)
[ -n "$GPU_NAME" ] || GPU_NAME="unknown GPU (nvidia-smi unavailable)"
# The GPU's own architecture (e.g. 9.0 -> 90); sm_90 when it cannot be read.
ARCH=$(nvidia-smi --query-gpu=compute_cap --format=csv,noheader 2>/dev/null | head -1 | tr -d ' .')
case "$ARCH" in ''|*[!0-9]*) ARCH=90 ;; esac
ARCH=${ESM_GPU_ARCH:-$ARCH}
echo "GPU: $GPU_NAME (sm_$ARCH); results in $RES"

# --- 1. build ---------------------------------------------------------------
DOCTEST_DIR=""
for d in "${ESM_DOCTEST_DIR:-}" /usr/include /usr/local/include "$ROOT/build-gpu-deps"; do
  if [ -n "$d" ] && [ -f "$d/doctest/doctest.h" ]; then DOCTEST_DIR=$d; break; fi
done
DEPS=()
if [ ! -f /usr/include/stb/stb_image.h ] && [ ! -f /usr/include/stb_image.h ] && [ -f "$ROOT/build-gpu-deps/stb/stb_image.h" ]; then
  DEPS+=("-DESM_STB_INCLUDE_DIR=$ROOT/build-gpu-deps/stb")
fi
if [ ! -f /usr/include/xsimd/xsimd.hpp ] && [ -f "$ROOT/build-gpu-deps/xsimd/xsimd.hpp" ]; then
  DEPS+=("-DESM_XSIMD_INCLUDE_DIR=$ROOT/build-gpu-deps")
fi
GEN=()
command -v ninja >/dev/null 2>&1 && GEN=(-G Ninja)
TESTS=ON
[ -z "$DOCTEST_DIR" ] && TESTS=OFF
BLOG="$OUT/build.log"
: >"$BLOG"
run_step "configure (sm_$ARCH)" 90 "$BLOG" cmake -S "$ROOT" -B "$BUILD" "${GEN[@]}" -DCMAKE_BUILD_TYPE=Release \
  -DESM_CUDA=ON -DCMAKE_CUDA_ARCHITECTURES="$ARCH" -DESM_BUILD_EXAMPLES=ON -DESM_BUILD_BENCH=ON \
  -DESM_BUILD_TESTS=$TESTS ${DOCTEST_DIR:+-DESM_DOCTEST_INCLUDE_DIR=$DOCTEST_DIR} -DESM_INSTALL=OFF "${DEPS[@]}"
TARGETS=(esm-cuda-bench esm-depth esm-bench)
[ "$TESTS" = ON ] && TARGETS+=(test_cuda_device test_cuda_cli)
run_step "build (sm_$ARCH, -j$JOBS)" 240 "$BLOG" cmake --build "$BUILD" --target "${TARGETS[@]}" -j "$JOBS"
BUILD_RC=$?
bin() { find "$BUILD" -name "$1" -type f -perm -u+x 2>/dev/null | head -1; }
BENCH_BIN=$(bin esm-cuda-bench)
TEST_BIN=$(bin test_cuda_device)
CLI_BIN=$(bin test_cuda_cli)
TOOL_BENCH=$(bin esm-bench)

# --- 2. device test ---------------------------------------------------------
TLOG="$OUT/test_cuda_device.log"
: >"$TLOG"
if [ -n "$TEST_BIN" ]; then
  # ESM_CUDA_SYNC=1: synchronise after every kernel, so a failure names its step.
  run_step "test_cuda_device" 200 "$TLOG" env ESM_CUDA_SYNC=1 "$TEST_BIN"
else
  STATUS+=("| test_cuda_device | not built (doctest found: ${DOCTEST_DIR:-no}) | 0 s |")
fi

# --- 3. the tools on the device ---------------------------------------------
CLOG="$OUT/test_cuda_cli.log"
: >"$CLOG"
if [ -n "$CLI_BIN" ]; then
  run_step "test_cuda_cli (esm-depth/esm-bench --device cuda)" 60 "$CLOG" "$CLI_BIN"
else
  STATUS+=("| test_cuda_cli | not built | 0 s |")
fi

# --- 4. esm CUDA benchmark --------------------------------------------------
ELOG="$OUT/bench_esm.log"
: >"$ELOG"
if [ -n "$BENCH_BIN" ]; then
  run_step "esm-cuda-bench (S/M/L-gwc, 384x1248)" 120 "$ELOG" "$BENCH_BIN" --variants S_gwc,M_gwc,L_gwc \
    --height 384 --width 1248 --warmup 5 --iters 30 --dump "$DUMP" --profile 12
else
  STATUS+=("| esm-cuda-bench | not built | 0 s |")
fi

# --- 5. PyTorch eager on the same weights and input -------------------------
PLOG="$OUT/bench_torch.log"
: >"$PLOG"
export PYTHONUNBUFFERED=1
run_step "torch_bench (PyTorch eager, same weights)" 150 "$PLOG" "$PY" "$ROOT/kernels/cuda/bench/torch_bench.py" \
  --variants S_gwc,M_gwc,L_gwc --height 384 --width 1248 --warmup 5 --iters 30 --dump "$DUMP"

# --- 6. esm-bench --device cuda ---------------------------------------------
TBLOG="$OUT/esm_bench_cuda.log"
: >"$TBLOG"
if [ -n "$TOOL_BENCH" ]; then
  for v in S-gwc L-gwc; do
    run_step "esm-bench --device cuda --variant $v --cuda-graph" 40 "$TBLOG" env OMP_WAIT_POLICY=PASSIVE \
      "$TOOL_BENCH" --variant "$v" --height 384 --width 1248 --runs 20 --warmup 3 --device cuda --cuda-graph
  done
else
  STATUS+=("| esm-bench --device cuda | not built | 0 s |")
fi

# --- 7. memory checker on a few op tests (optional) -------------------------
SLOG="$OUT/sanitizer.log"
: >"$SLOG"
if [ -n "$TEST_BIN" ] && command -v compute-sanitizer >/dev/null 2>&1; then
  run_step "compute-sanitizer memcheck (op tests)" 90 "$SLOG" \
    compute-sanitizer --tool memcheck --error-exitcode 7 "$TEST_BIN" -tc="*conv kernels on edge*,*layernorm*"
  SUM=$(grep -E "ERROR SUMMARY" "$SLOG" | tail -1)
  [ -n "$SUM" ] && STATUS+=("| compute-sanitizer summary | $SUM | |")
fi

# --- results ----------------------------------------------------------------
{
  echo "## CUDA backend on $GPU_NAME (scripts/gpu_check.sh)"
  echo
  echo "$(date -u), sm_$ARCH build, total $(($(date +%s) - START)) s of a ${BUDGET} s budget."
  echo
  echo '```'
  grep -E "NVIDIA-SMI|Driver|release|^torch|cmake version" "$ENVLOG" | head -6
  echo '```'
  echo
  echo "| step | status | time |"
  echo "|---|---|---|"
  for s in "${STATUS[@]}"; do echo "$s"; done
  echo
  echo "### Tests on the device"
  echo '```'
  grep -E "test_cuda_device:|test_cuda_cli:|ERROR|FATAL|bit mismatches|host vs device|differ from the host|test cases:|assertions:|Status:" \
    "$TLOG" "$CLOG" | sed "s|^$OUT/||" | head -60
  echo '```'
  echo
  echo "Worst stage errors (device vs CPU model) and L's calibrated maps:"
  echo '```'
  grep -E "of scale" "$TLOG" | sed 's/.*(\(.*\) of scale).*/\1 &/' | sort -g | tail -8 | cut -d' ' -f2-
  grep -E "calibrated" "$TLOG" | head -8
  echo '```'
  echo
  echo "### Summary: esm CUDA vs PyTorch eager (384x1248, same synthetic weights and input)"
  echo
  "$PY" "$ROOT/kernels/cuda/bench/summarize.py" "$ELOG" "$PLOG" 2>&1
  echo
  echo "### esm-cuda-bench"
  echo
  grep -E "^device:|^input|^\|" "$ELOG"
  echo
  echo '```'
  grep -A13 "float32 profile" "$ELOG" | head -45
  echo '```'
  echo
  echo "### PyTorch eager (kernels/cuda/bench/torch_bench.py)"
  echo
  grep -E "^device:|^input|^\||^\(L var|^esm CUDA" "$PLOG"
  echo
  echo "### esm-bench --device cuda"
  echo '```'
  grep -E "^esm-bench|^  input|^device_ms|^median_ms|error" "$TBLOG"
  echo '```'
} >"$RES"
echo
echo "==== BEGIN bench/RESULTS.md block ===="
cat "$RES"
echo "==== END bench/RESULTS.md block ===="
[ "$BUILD_RC" -eq 0 ] || exit 1
exit 0
