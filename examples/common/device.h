// Where the tools run the network: --device cpu|cuda, and for cuda
// --precision fp32|fp16 (float16 activations, float32 arithmetic) and
// --cuda-graph (capture the plan once per resolution, then replay it).
//
// Built with the CUDA backend (CMake option ESM_CUDA: the tools link
// esm::cuda and get ESM_HAVE_CUDA=1), --device cuda runs
// esm::cuda::DeviceModel; without it, or without a usable device at run
// time, --device cuda is refused with a one-line esm::Error before any
// weights are read.
#pragma once

#include <esm/esm.h>
#if defined(ESM_HAVE_CUDA)
#include <esm/cuda/model.h>
#endif

#include <string>

#include "cli.h"

namespace esm_cli {

struct DeviceChoice {
  bool cuda = false;               // --device cuda
  std::string precision = "fp32";  // --precision
  bool graph = false;              // --cuda-graph
};

// True when this program was built with the CUDA backend.
inline bool built_with_cuda() {
#if defined(ESM_HAVE_CUDA)
  return true;
#else
  return false;
#endif
}

// Reads --device, --precision and --cuda-graph (flags the tool declared).
// On --device cuda: refuses a build without CUDA, a machine without a
// usable device, and a precision other than fp32/fp16. On --device cpu:
// refuses fp16 and --cuda-graph; other CPU precisions are the tool's to check.
inline DeviceChoice device_choice(const Args& a, const std::string& tool) {
  DeviceChoice d;
  const std::string dev = a.get("--device", "cpu");
  ESM_REQUIRE(dev == "cpu" || dev == "cuda", esm::ErrorCode::InvalidArgument, "--device must be cpu or cuda, got '",
              dev, "'");
  d.cuda = dev == "cuda";
  d.precision = a.get("--precision", "fp32");
  d.graph = a.has("--cuda-graph");
  if (!d.cuda) {
    ESM_REQUIRE(d.precision != "fp16", esm::ErrorCode::InvalidArgument,
                "--precision fp16 needs --device cuda (float16 activations are a CUDA backend option)");
    ESM_REQUIRE(!d.graph, esm::ErrorCode::InvalidArgument, "--cuda-graph needs --device cuda");
    return d;
  }
  ESM_REQUIRE(built_with_cuda(), esm::ErrorCode::Unsupported, "--device cuda: ", tool,
              " was built without CUDA (rebuild with nvcc installed and the CMake option ESM_CUDA=ON)");
  ESM_REQUIRE(d.precision == "fp32" || d.precision == "fp16", esm::ErrorCode::InvalidArgument,
              "--precision with --device cuda must be fp32 or fp16, got '", d.precision, "'");
#if defined(ESM_HAVE_CUDA)
  const std::string why = esm::cuda::device_status();  // "" when a device is usable
  ESM_REQUIRE(why.empty(), esm::ErrorCode::Unsupported, "--device cuda: ", why);
#endif
  return d;
}

#if defined(ESM_HAVE_CUDA)
inline esm::cuda::DeviceOptions cuda_options(const DeviceChoice& d) {
  esm::cuda::DeviceOptions o;
  o.precision = d.precision == "fp16" ? esm::cuda::Precision::Float16 : esm::cuda::Precision::Float32;
  o.cuda_graph = d.graph;
  return o;
}

// "cuda NVIDIA H100 80GB HBM3 (sm_90), float16 activations, CUDA Graph"
inline std::string cuda_description(const esm::cuda::DeviceModel& m) {
  const esm::cuda::DeviceInfo i = m.device();
  return esm::str_cat("cuda ", i.name, " (sm_", i.cc_major, i.cc_minor, "), ",
                      m.options().precision == esm::cuda::Precision::Float16 ? "float16" : "float32", " activations",
                      m.options().cuda_graph ? ", CUDA Graph" : "");
}
#endif

}  // namespace esm_cli
