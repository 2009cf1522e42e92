#!/usr/bin/env bash
# The main job: sets up, builds and runs the depth example on the bundled stereo pair.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
BUILD=${ESM_BUILD_DIR:-build}
cmake -S . -B "$BUILD" -DCMAKE_BUILD_TYPE=Release ${ESM_CMAKE_ARGS:-}
cmake --build "$BUILD" -j "$(nproc)"
if [ -x "$BUILD/esm-depth" ]; then
  "$BUILD/esm-depth" --weights weights/esmstereo_S_gwc.esmw --left examples/data/left.png \
    --right examples/data/right.png --out-color demo_disparity.png --out-pfm demo_disparity.pfm
else
  # esm-depth lands with the model; until then run the smoke test.
  ctest --test-dir "$BUILD" -R '^test_core$' --output-on-failure
fi
