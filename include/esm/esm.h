// esm: ESMStereo stereo depth in plain C++ -- the one public include.
//
//   #include <esm/esm.h>
//
// Everything is header-only; internal headers refuse to be included on
// their own. Errors are reported by throwing esm::Error (see core/error.h).
#pragma once
#define ESM_INSIDE_ESM_H 1

#include "esm/version.h"

#include "esm/core/error.h"
#include "esm/core/half.h"
#include "esm/core/tensor.h"
#include "esm/core/arena.h"
#include "esm/core/parallel.h"
#include "esm/core/profile.h"

// Operators: parameters, output shape, scalar reference path (the spec).
#include "esm/ops/activation.h"
#include "esm/ops/conv2d.h"
#include "esm/ops/conv_transpose2d.h"
#include "esm/ops/conv3d.h"
#include "esm/ops/conv_transpose3d.h"
// Fast convolution paths (xsimd + OpenMP) and the dispatcher that routes
// the conv entry points above (after them: it needs their parameter types).
#include "esm/ops/simd/simd.h"
#include "esm/ops/simd/gemm.h"
#include "esm/ops/simd/conv_fast.h"
#include "esm/ops/simd/winograd.h"
#include "esm/ops/simd/fused_ir.h"
#include "esm/ops/simd/cpu_features.h"
#include "esm/ops/simd/bf16_conv.h"
#include "esm/ops/dispatch.h"
#include "esm/ops/inverted_residual.h"
#include "esm/ops/conv_pair.h"
#include "esm/ops/conv_cat.h"
#include "esm/ops/batchnorm.h"
#include "esm/ops/squeeze_excite.h"
#include "esm/ops/layernorm.h"
#include "esm/ops/pixel_shuffle.h"
#include "esm/ops/channel_shuffle.h"
#include "esm/ops/concat.h"
#include "esm/ops/pad.h"
#include "esm/ops/resize.h"
#include "esm/ops/elementwise.h"
#include "esm/ops/cost_volume.h"
#include "esm/ops/regression.h"

// I/O: checksums, ESMW weights, PyTorch checkpoints.
#include "esm/io/crc32.h"
#include "esm/io/file.h"
#include "esm/io/esmw.h"
#include "esm/io/zip.h"
#include "esm/io/pickle.h"
#include "esm/io/checkpoint.h"
#include "esm/io/image.h"
#include "esm/io/colormap.h"
#include "esm/io/calib.h"
#include "esm/eval/metrics.h"

// Model: weight store and layers, synthetic weights, network parts.
#include "esm/model/layers.h"
#include "esm/model/synthetic.h"
#include "esm/model/backbone.h"
#include "esm/model/spec.h"
#include "esm/model/feature_up.h"
#include "esm/model/stems.h"
#include "esm/model/cost.h"
#include "esm/model/aggregation.h"
#include "esm/model/refinement.h"
#include "esm/model/esm_upsample.h"
#include "esm/model/esmstereo.h"
#include "esm/model/convert.h"
#include "esm/model/api.h"


#undef ESM_INSIDE_ESM_H
