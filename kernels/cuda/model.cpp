// esm CUDA backend: esm::cuda::DeviceModel (include/esm/cuda/model.h).
//
// Host code (C++ compiler + CUDA runtime): builds the layers once
// (kernels/cuda/network.h), uploads their packed weights once, and keeps one
// plan + device runner for the current input resolution and mode.
#include <esm/cuda/model.h>

#include <cuda_runtime.h>

#include <algorithm>
#include <chrono>
#include <cstring>

#include "device_exec.h"
#include "network.h"

namespace esm {
namespace cuda {

int device_count() {
  int n = 0;
  no_device_reason(&n);
  return n;
}

std::string device_status() { return no_device_reason(); }

DeviceInfo device_info(int index) {
  require_device(index);
  cudaDeviceProp p;
  const cudaError_t e = cudaGetDeviceProperties(&p, index);
  ESM_REQUIRE(e == cudaSuccess, ErrorCode::Internal, "cudaGetDeviceProperties: ", cudaGetErrorString(e));
  DeviceInfo d;
  d.index = index;
  d.name = p.name;
  d.cc_major = p.major;
  d.cc_minor = p.minor;
  d.sm_count = p.multiProcessorCount;
  d.memory_bytes = p.totalGlobalMem;
  return d;
}

namespace {

// Model::from_weights' validation: every spec entry present with its shape.
std::map<std::string, Tensor> checked_weights(const ModelConfig& cfg, std::map<std::string, Tensor> weights) {
  std::map<std::string, Tensor> w;
  for (auto& kv : weights) {
    std::string name = kv.first;
    if (name.compare(0, 7, "module.") == 0) name = name.substr(7);
    w[name] = std::move(kv.second);
  }
  std::map<std::string, Tensor> used;
  for (const TensorSpec& s : model::model_param_specs(cfg)) {
    auto it = w.find(s.name);
    ESM_REQUIRE(it != w.end(), ErrorCode::Format, "weights: missing tensor '", s.name, "' of the ", cfg.name(),
                " model");
    ESM_REQUIRE(it->second.shape() == s.shape, ErrorCode::ShapeMismatch, "weights: tensor '", s.name,
                "' has shape ", it->second.shape().str(), ", expected ", s.shape.str());
    ESM_REQUIRE(it->second.dtype() != DType::I64, ErrorCode::Format, "weights: tensor '", s.name,
                "' is int64, expected a float tensor");
    used[s.name] = it->second.dtype() == DType::F32 ? it->second.contiguous() : it->second.to_float();
  }
  return used;
}

struct PlanKey {
  int64_t H = 0, W = 0;
  net::InputKind input = net::InputKind::Tensors;
  int img_h = 0, img_w = 0, img_c = 0;
  bool keep = false, init = false;
  bool operator==(const PlanKey& o) const {
    return H == o.H && W == o.W && input == o.input && img_h == o.img_h && img_w == o.img_w && img_c == o.img_c &&
           keep == o.keep && init == o.init;
  }
};

}  // namespace

struct DeviceModel::Impl {
  Impl(const ModelConfig& c, std::map<std::string, Tensor> w, const DeviceOptions& o)
      : cfg(c), opt(o), ws(std::move(w)), nw(ws, c) {
    require_device(o.device);
    stream = std::make_unique<DeviceStream>();
    weights = std::make_unique<DeviceBuffer>(nw.weights().data().data(), nw.weights().data().size());
  }
  ~Impl() {
    runner.reset();  // before the weights and the stream
  }

  // The plan for `key` (rebuilt and its arena reallocated when the key changes).
  void ensure(const PlanKey& key) {
    if (runner && key == current) return;
    runner.reset();
    np.reset();
    net::PlanOptions po;
    po.act = opt.precision == Precision::Float16 ? plan::DT::F16 : plan::DT::F32;
    po.keep_stages = key.keep;
    po.init_override = key.init;
    po.input = key.input;
    po.img_h = key.img_h, po.img_w = key.img_w, po.img_channels = key.img_c;
    np = std::make_unique<net::NetPlan>(net::build_network_plan(nw, key.H, key.W, po));
    runner = std::make_unique<DeviceRunner>(np->plan, weights->get(), opt.device, stream->get());
    runner->set_use_graph(opt.cuda_graph);
    current = key;
  }

  void upload_pair(const Tensor& left, const Tensor& right) {
    for (const Tensor* t : {&left, &right}) {
      require_f32(*t, 4, "ESMStereo (cuda)", t == &left ? "left" : "right");
      ESM_REQUIRE(t->dim(0) == 1 && t->dim(1) == 3, ErrorCode::ShapeMismatch, "ESMStereo (cuda): image must be [1, 3, H, W], got ",
                  t->shape().str());
    }
    ESM_REQUIRE(left.shape() == right.shape(), ErrorCode::ShapeMismatch, "left image ", left.shape().str(),
                " and right image ", right.shape().str(), " differ in size");
    Tensor in = Tensor::zeros(Shape{2, 3, left.dim(2), left.dim(3)});
    std::memcpy(in.data<float>(), left.data<float>(), static_cast<std::size_t>(left.numel()) * sizeof(float));
    std::memcpy(in.data<float>() + left.numel(), right.data<float>(),
                static_cast<std::size_t>(right.numel()) * sizeof(float));
    runner->upload(np->input, in);
  }

  void read_stages() {
    stages.clear();
    if (!keep) return;
    for (auto& kv : np->plan.stages) stages[kv.first] = runner->download(kv.second);
  }

  // The padded input size checks of esm::Model (multiples of 32, the variant's smallest side).
  void check_padded(const Tensor& left) const {
    ESM_REQUIRE(left.rank() == 4, ErrorCode::ShapeMismatch, "ESMStereo (cuda): left image must be [1, 3, H, W], got ",
                left.shape().str());
    const int64_t H = left.dim(2), W = left.dim(3), min_side = detail::min_padded_side(cfg.variant);
    ESM_REQUIRE(H % 32 == 0 && W % 32 == 0, ErrorCode::ShapeMismatch,
                "ESMStereo (cuda): padded inputs must be multiples of 32, got ", W, "x", H);
    ESM_REQUIRE(H >= min_side && W >= min_side, ErrorCode::ShapeMismatch, "infer: the ", cfg.name(),
                " model needs padded inputs of at least ", min_side, "x", min_side, ", got ", W, "x", H,
                " (infer() pads small images itself)");
  }

  Tensor run_tensors(const Tensor& left, const Tensor& right, const Tensor* init) {
    check_padded(left);
    PlanKey k;
    k.H = left.dim(2);
    k.W = left.dim(3);
    k.keep = keep;
    k.init = init != nullptr;
    ensure(k);
    upload_pair(left, right);
    if (init) {
      ESM_REQUIRE(init->shape() == np->init_in.shape, ErrorCode::ShapeMismatch, "init_disp override has shape ",
                  init->shape().str(), ", expected ", np->init_in.shape.str());
      runner->upload(np->init_in, *init);
    }
    runner->run();
    read_stages();
    return runner->download(np->out);
  }

  ModelConfig cfg;
  DeviceOptions opt;
  model::WeightStore ws;
  net::NetworkWeights nw;
  std::unique_ptr<DeviceStream> stream;
  std::unique_ptr<DeviceBuffer> weights;
  std::unique_ptr<net::NetPlan> np;
  std::unique_ptr<DeviceRunner> runner;
  PlanKey current;
  bool keep = false;
  std::map<std::string, Tensor> stages;
};

DeviceModel::DeviceModel(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
DeviceModel::DeviceModel(DeviceModel&&) noexcept = default;
DeviceModel& DeviceModel::operator=(DeviceModel&&) noexcept = default;
DeviceModel::~DeviceModel() = default;

DeviceModel::Impl& DeviceModel::impl() {
  ESM_REQUIRE(impl_ != nullptr, ErrorCode::InvalidArgument, "use of a moved-from esm::cuda::DeviceModel");
  return *impl_;
}
const DeviceModel::Impl& DeviceModel::impl() const {
  ESM_REQUIRE(impl_ != nullptr, ErrorCode::InvalidArgument, "use of a moved-from esm::cuda::DeviceModel");
  return *impl_;
}

DeviceModel DeviceModel::from_weights(const ModelConfig& cfg, std::map<std::string, Tensor> weights,
                                      const DeviceOptions& opt) {
  require_device(opt.device);  // fail fast, before folding any weights
  return DeviceModel(std::make_unique<Impl>(cfg, checked_weights(cfg, std::move(weights)), opt));
}

DeviceModel DeviceModel::synthetic(const ModelConfig& cfg, uint64_t seed, const DeviceOptions& opt) {
  require_device(opt.device);
  std::vector<std::pair<std::string, std::vector<int64_t>>> specs;
  for (const TensorSpec& s : model::model_param_specs(cfg)) specs.emplace_back(s.name, s.shape.to_vector());
  return from_weights(cfg, model::synthetic_weights(specs, seed), opt);
}

DeviceModel DeviceModel::load(const std::string& path, const DeviceOptions& opt) {
  require_device(opt.device);
  if (!looks_like_esmw(path)) {  // a PyTorch checkpoint, converted as esm::Model::load does
    ConvertedWeights cw = convert_checkpoint_file(path);
    std::map<std::string, Tensor> w;
    for (auto& kv : cw.tensors) w[kv.first] = kv.second;
    return from_weights(cw.config, std::move(w), opt);
  }
  const std::string& esmw_path = path;
  WeightFile wf = load_esmw(esmw_path, nullptr);
  const ModelConfig cfg = wf.config();
  std::vector<TensorSpec> expect = model::model_param_specs(cfg);
  for (auto& kv : wf.tensors())
    if (model::WeightStore::ends_with(kv.first, "num_batches_tracked")) expect.push_back({kv.first, kv.second.shape()});
  try {
    wf = load_esmw_from_memory(wf.buffer(), &expect);
  } catch (const Error& e) {
    throw Error(e.code(), "ESMW file '" + esmw_path + "' (" + cfg.name() + "): " + e.what());
  }
  std::map<std::string, Tensor> w;
  for (const TensorSpec& s : expect) w[s.name] = wf.get_float(s.name);
  return from_weights(cfg, std::move(w), opt);
}

const ModelConfig& DeviceModel::config() const { return impl().cfg; }
const DeviceOptions& DeviceModel::options() const { return impl().opt; }
DeviceInfo DeviceModel::device() const { return device_info(impl().opt.device); }

Disparity DeviceModel::infer(const Image& left, const Image& right) {
  detail::check_image(left, "left");
  detail::check_image(right, "right");
  ESM_REQUIRE(left.width == right.width && left.height == right.height, ErrorCode::ShapeMismatch, "left image is ",
              left.width, "x", left.height, " but right image is ", right.width, "x", right.height);
  ESM_REQUIRE(left.channels == right.channels, ErrorCode::InvalidArgument, "left image has ", left.channels,
              " channels but right image has ", right.channels);
  Impl& m = impl();
  PlanKey k;
  // As esm::Model::infer: pad to multiples of 32, and at least the variant's smallest side.
  const int64_t min_side = detail::min_padded_side(m.cfg.variant);
  k.H = std::max(detail::round_up32(left.height), min_side);
  k.W = std::max(detail::round_up32(left.width), min_side);
  k.input = net::InputKind::Images;
  k.img_h = left.height, k.img_w = left.width, k.img_c = left.channels;
  k.keep = m.keep;
  m.ensure(k);
  m.runner->upload_bytes(m.np->img_left, left.pixels.data(), left.pixels.size());
  m.runner->upload_bytes(m.np->img_right, right.pixels.data(), right.pixels.size());
  m.runner->run();
  m.read_stages();
  const Tensor out = m.runner->download(m.np->out);  // [1, h, w]
  Disparity d;
  d.width = left.width;
  d.height = left.height;
  d.values.assign(out.data<float>(), out.data<float>() + out.numel());
  return d;
}

Tensor DeviceModel::infer_tensor(const Tensor& left, const Tensor& right) {
  return impl().run_tensors(left, right, nullptr);
}

Tensor DeviceModel::infer_tensor_from_init(const Tensor& left, const Tensor& right, const Tensor& init_disp) {
  return impl().run_tensors(left, right, &init_disp);
}

void DeviceModel::set_keep_stages(bool on) {
  impl().keep = on;
  if (!on) impl().stages.clear();
}
const std::map<std::string, Tensor>& DeviceModel::stages() const { return impl().stages; }

void DeviceModel::prepare(const Tensor& left, const Tensor& right) {
  Impl& m = impl();
  m.check_padded(left);
  PlanKey k;
  k.H = left.dim(2);
  k.W = left.dim(3);
  m.ensure(k);
  m.upload_pair(left, right);
}

double DeviceModel::forward() {
  Impl& m = impl();
  ESM_REQUIRE(m.runner != nullptr, ErrorCode::InvalidArgument, "forward: call prepare() first");
  const auto t0 = std::chrono::steady_clock::now();
  m.runner->run();
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}

float DeviceModel::forward_device_ms() {
  Impl& m = impl();
  ESM_REQUIRE(m.runner != nullptr, ErrorCode::InvalidArgument, "forward_device_ms: call prepare() first");
  return m.runner->timed_run();
}

std::size_t DeviceModel::arena_bytes() const { return impl().runner ? impl().runner->arena_bytes() : 0; }
std::size_t DeviceModel::weight_bytes() const { return impl().weights->bytes(); }
std::size_t DeviceModel::plan_steps() const { return impl().np ? impl().np->plan.steps.size() : 0; }

}  // namespace cuda
}  // namespace esm
