// esm: whole-network ESMStereo inference on an NVIDIA GPU (optional).
//
//   #include <esm/esm.h>
//   #include <esm/cuda/model.h>          // link esm::cuda (CMake option ESM_CUDA)
//
//   esm::cuda::DeviceOptions o;           // device 0, float32, no CUDA Graph
//   o.precision = esm::cuda::Precision::Float16;
//   o.cuda_graph = true;
//   auto m = esm::cuda::DeviceModel::load("esmstereo_l_gwc.esmw", o);
//   esm::Disparity d = m.infer(left, right);   // same contract as esm::Model::infer
//
// The weights are folded (BatchNorm into the convolutions, exactly as the
// CPU model does) and uploaded once. Per input resolution the network is a
// fixed plan of hand-written kernels (kernels/cuda) over one activation
// arena (one cudaMalloc, sized by liveness so buffers share memory) on one
// stream; the only host <-> device copies are the input images and the
// disparity. With cuda_graph the plan is captured once per resolution and
// replayed. Precision::Float16 stores activations as float16 (all
// arithmetic and accumulation in float32; disparity maps stay float32).
//
// Without a usable device (no driver, no GPU, bad index) every factory
// throws esm::Error(ErrorCode::Unsupported, "no CUDA device: ...").
// A DeviceModel is not safe to use from two threads at once.
#pragma once

#include <esm/esm.h>

#include <cstddef>
#include <cstdint>
#include <map>
#include <memory>
#include <string>
#include <vector>

namespace esm {
namespace cuda {

enum class Precision : uint8_t { Float32 = 0, Float16 };

struct DeviceOptions {
  int device = 0;                           // CUDA device index
  Precision precision = Precision::Float32;  // activation storage
  bool cuda_graph = false;                  // capture the plan once per resolution, then replay
};

struct DeviceInfo {
  int index = -1;
  std::string name;
  int cc_major = 0, cc_minor = 0;  // compute capability
  int sm_count = 0;
  std::size_t memory_bytes = 0;
};

// Number of usable CUDA devices (0 without a driver or GPU; never throws).
int device_count();
// The reason no device is usable ("" when one is).
std::string device_status();
// Properties of device `index` (throws esm::Error when it does not exist).
DeviceInfo device_info(int index);

class DeviceModel {
 public:
  // An .esmw weight file (variant and cost volume read from the file) or a
  // PyTorch checkpoint (.ckpt/.pth, converted on the fly), as esm::Model::load.
  static DeviceModel load(const std::string& path, const DeviceOptions& opt = DeviceOptions());
  // Float32 weights by state-dict name, as esm::Model::from_weights.
  static DeviceModel from_weights(const ModelConfig& cfg, std::map<std::string, Tensor> weights,
                                  const DeviceOptions& opt = DeviceOptions());
  // The synthetic weights of docs/synthetic-weights.md, as esm::Model::synthetic.
  static DeviceModel synthetic(const ModelConfig& cfg, uint64_t seed = 2024,
                               const DeviceOptions& opt = DeviceOptions());

  DeviceModel(DeviceModel&&) noexcept;
  DeviceModel& operator=(DeviceModel&&) noexcept;
  ~DeviceModel();

  const ModelConfig& config() const;
  const DeviceOptions& options() const;
  DeviceInfo device() const;

  // Disparity in pixels at the input resolution (8-bit images; normalised,
  // padded -- to multiples of 32 and at least the variant's smallest side,
  // as esm::Model::infer -- and cropped on the device).
  Disparity infer(const Image& left, const Image& right);
  // Normalised, padded [1, 3, H, W] (H, W multiples of 32) -> final [1, H, W].
  Tensor infer_tensor(const Tensor& left, const Tensor& right);
  // infer_tensor with the initial disparity replaced by `init_disp` (tests).
  Tensor infer_tensor_from_init(const Tensor& left, const Tensor& right, const Tensor& init_disp);

  // Keep every named stage output of the next runs (copied to the host
  // after each run; same names as esm::Model::stages()).
  void set_keep_stages(bool on);
  const std::map<std::string, Tensor>& stages() const;

  // Benchmarking: upload a normalised, padded input pair once, then time
  // forward passes on it (no copies). forward() waits for the device and
  // returns the wall-clock milliseconds of launch + execution;
  // forward_device_ms() returns the CUDA-event device time of one pass.
  void prepare(const Tensor& left, const Tensor& right);
  double forward();
  float forward_device_ms();

  std::size_t arena_bytes() const;   // activation arena of the current plan
  std::size_t weight_bytes() const;  // packed weights on the device
  std::size_t plan_steps() const;    // kernel launches per forward pass

 private:
  struct Impl;
  explicit DeviceModel(std::unique_ptr<Impl> impl);
  Impl& impl();
  const Impl& impl() const;
  std::unique_ptr<Impl> impl_;
};

}  // namespace cuda
}  // namespace esm
