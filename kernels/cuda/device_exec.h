// esm CUDA backend: runs a plan on a GPU (part of the esm_cuda library).
//
// DeviceRunner allocates the plan's activation arena with one cudaMalloc,
// holds the weights on the device (its own copy, or the caller's), and
// enqueues one kernel per step on one stream (optionally captured once into
// a CUDA Graph and replayed). Host <-> device copies happen only in
// upload*/download. Same interface as host::HostRunner, so tests run the
// same one-op plans on both (kernels/cuda/testing/op_cases.h).
//
// Every CUDA failure throws esm::Error; a missing driver or device throws
// esm::Error(Unsupported, "no CUDA device: ...") from the constructor.
// Set ESM_CUDA_SYNC=1 to synchronise after every step (errors then name the
// failing step).
#pragma once

#include <cstddef>
#include <memory>
#include <string>
#include <vector>

#include "plan.h"

namespace esm {
namespace cuda {

// "" when the CUDA runtime sees at least one device, else "no CUDA device:
// <reason>" (the device count goes to *count when given). Never throws.
std::string no_device_reason(int* count = nullptr);

// Throws esm::Error(Unsupported, "no CUDA device: <reason>") unless device
// `index` can be used; then makes it current.
void require_device(int index);

class DeviceRunner {
 public:
  // Uploads its own copy of `weights`.
  DeviceRunner(const plan::Plan& p, const std::vector<float>& weights, int device = 0);
  // Uses weights already on the device and the caller's stream (a
  // cudaStream_t); both must outlive the runner.
  DeviceRunner(const plan::Plan& p, const float* device_weights, int device, void* stream);
  ~DeviceRunner();
  DeviceRunner(const DeviceRunner&) = delete;
  DeviceRunner& operator=(const DeviceRunner&) = delete;

  void upload(const plan::TRef& r, const Tensor& t);  // float32 tensor, converted to r's dtype
  void upload_bytes(const plan::TRef& r, const void* data, std::size_t bytes);
  Tensor download(const plan::TRef& r);  // float32 tensor of r's shape

  // Enqueues the plan (or replays its graph) and waits for it.
  void run();
  // Enqueues without waiting (for timing loops); sync() waits.
  void enqueue();
  void sync();
  // Captures the plan into a CUDA Graph on the next enqueue and replays it after.
  void set_use_graph(bool on);
  bool use_graph() const { return use_graph_; }
  // Device time of one enqueue(), in milliseconds (CUDA events).
  float timed_run();
  // Device time of every step of one pass (events around each launch; no graph).
  std::vector<float> profile_steps();

  std::size_t arena_bytes() const { return static_cast<std::size_t>(plan_.arena_bytes); }
  void* stream() const { return stream_; }

 private:
  void init(int device);
  void launch_all();
  void launch_step(const plan::Step& s);
  void* ptr(const plan::TRef& r) const;
  void* staging(std::size_t bytes);

  const plan::Plan& plan_;
  int device_ = 0;
  void* stream_ = nullptr;
  bool own_stream_ = false;
  uint8_t* arena_ = nullptr;
  const float* weights_ = nullptr;
  float* own_weights_ = nullptr;
  void* pinned_ = nullptr;
  std::size_t pinned_bytes_ = 0;
  bool use_graph_ = false;
  void* graph_ = nullptr;       // cudaGraph_t
  void* graph_exec_ = nullptr;  // cudaGraphExec_t
  bool sync_each_ = false;
};

// Device memory holding a float array (the DeviceModel's weights).
class DeviceBuffer {
 public:
  DeviceBuffer() = default;
  DeviceBuffer(const float* host, std::size_t n);
  ~DeviceBuffer();
  DeviceBuffer(const DeviceBuffer&) = delete;
  DeviceBuffer& operator=(const DeviceBuffer&) = delete;
  const float* get() const { return p_; }
  std::size_t bytes() const { return bytes_; }

 private:
  float* p_ = nullptr;
  std::size_t bytes_ = 0;
};

// A created stream (cudaStream_t as void*), destroyed with the object.
class DeviceStream {
 public:
  DeviceStream();
  ~DeviceStream();
  DeviceStream(const DeviceStream&) = delete;
  DeviceStream& operator=(const DeviceStream&) = delete;
  void* get() const { return s_; }

 private:
  void* s_ = nullptr;
};

}  // namespace cuda
}  // namespace esm
