// esm CUDA backend: the device plan runner (host code, compiled by the C++
// compiler against the CUDA runtime; the kernels are in kernels/cuda/*.cu).
#include "device_exec.h"

#include <cuda_runtime.h>

#include <cstdlib>
#include <cstring>

#include "launch.h"

namespace esm {
namespace cuda {

namespace {

[[noreturn]] void cuda_fail(cudaError_t e, const std::string& what) {
  fail(ErrorCode::Internal, "CUDA error in ", what, ": ", cudaGetErrorName(e), " (", cudaGetErrorString(e), ")");
}

void check(cudaError_t e, const char* what) {
  if (e != cudaSuccess) cuda_fail(e, what);
}

cudaStream_t S(void* s) { return static_cast<cudaStream_t>(s); }

}  // namespace

std::string no_device_reason(int* count) {
  int n = 0;
  const cudaError_t e = cudaGetDeviceCount(&n);
  if (count) *count = e == cudaSuccess ? n : 0;
  if (e == cudaSuccess) return n > 0 ? "" : "no CUDA device: the driver reports 0 devices";
  (void)cudaGetLastError();  // clear the error
  int rt = 0;
  cudaRuntimeGetVersion(&rt);
  if (e == cudaErrorInsufficientDriver)
    return str_cat("no CUDA device: no NVIDIA driver, or one older than this CUDA runtime (", rt / 1000, ".",
                   rt % 1000 / 10, ") (", cudaGetErrorName(e), ")");
  if (e == cudaErrorNoDevice) return str_cat("no CUDA device: no GPU found (", cudaGetErrorName(e), ")");
  return str_cat("no CUDA device: ", cudaGetErrorString(e), " (", cudaGetErrorName(e), ")");
}

void require_device(int index) {
  int n = 0;
  const std::string why = no_device_reason(&n);
  if (!why.empty()) fail(ErrorCode::Unsupported, why);
  ESM_REQUIRE(index >= 0 && index < n, ErrorCode::InvalidArgument, "CUDA device ", index, " does not exist (", n,
              " device", n == 1 ? "" : "s", ")");
  check(cudaSetDevice(index), "cudaSetDevice");
}

// ---------------------------------------------------------------------------
DeviceBuffer::DeviceBuffer(const float* host, std::size_t n) : bytes_(n * sizeof(float)) {
  if (n == 0) return;
  check(cudaMalloc(reinterpret_cast<void**>(&p_), bytes_), "cudaMalloc (weights)");
  check(cudaMemcpy(p_, host, bytes_, cudaMemcpyHostToDevice), "weight upload");
}
DeviceBuffer::~DeviceBuffer() {
  if (p_) cudaFree(p_);
}

DeviceStream::DeviceStream() {
  cudaStream_t s;
  check(cudaStreamCreateWithFlags(&s, cudaStreamNonBlocking), "cudaStreamCreate");
  s_ = s;
}
DeviceStream::~DeviceStream() {
  if (s_) cudaStreamDestroy(S(s_));
}

// ---------------------------------------------------------------------------
DeviceRunner::DeviceRunner(const plan::Plan& p, const std::vector<float>& weights, int device) : plan_(p) {
  init(device);
  cudaStream_t s;
  check(cudaStreamCreateWithFlags(&s, cudaStreamNonBlocking), "cudaStreamCreate");
  stream_ = s;
  own_stream_ = true;
  if (!weights.empty()) {
    check(cudaMalloc(reinterpret_cast<void**>(&own_weights_), weights.size() * sizeof(float)), "cudaMalloc (weights)");
    check(cudaMemcpy(own_weights_, weights.data(), weights.size() * sizeof(float), cudaMemcpyHostToDevice),
          "weight upload");
  }
  weights_ = own_weights_;
}

DeviceRunner::DeviceRunner(const plan::Plan& p, const float* device_weights, int device, void* stream)
    : plan_(p), stream_(stream), weights_(device_weights) {
  init(device);
}

void DeviceRunner::init(int device) {
  ESM_CHECK(plan_.finalized);
  require_device(device);
  device_ = device;
  const char* env = std::getenv("ESM_CUDA_SYNC");
  sync_each_ = env && env[0] && env[0] != '0';
  // The activation arena: one allocation for the whole plan.
  if (plan_.arena_bytes > 0) check(cudaMalloc(reinterpret_cast<void**>(&arena_), static_cast<std::size_t>(plan_.arena_bytes)),
                                   "cudaMalloc (activation arena)");
}

DeviceRunner::~DeviceRunner() {
  if (stream_) cudaStreamSynchronize(S(stream_));
  if (graph_exec_) cudaGraphExecDestroy(static_cast<cudaGraphExec_t>(graph_exec_));
  if (graph_) cudaGraphDestroy(static_cast<cudaGraph_t>(graph_));
  if (arena_) cudaFree(arena_);
  if (own_weights_) cudaFree(own_weights_);
  if (pinned_) cudaFreeHost(pinned_);
  if (own_stream_ && stream_) cudaStreamDestroy(S(stream_));
}

void* DeviceRunner::ptr(const plan::TRef& r) const {
  if (!r.defined()) return nullptr;
  return arena_ + plan_.bufs[static_cast<std::size_t>(r.buf)].offset + r.off;
}

void* DeviceRunner::staging(std::size_t bytes) {
  if (bytes > pinned_bytes_) {
    if (pinned_) cudaFreeHost(pinned_);
    pinned_ = nullptr;
    pinned_bytes_ = 0;
    check(cudaMallocHost(&pinned_, bytes), "cudaMallocHost (staging)");
    pinned_bytes_ = bytes;
  }
  return pinned_;
}

void DeviceRunner::upload(const plan::TRef& r, const Tensor& t) {
  cudaSetDevice(device_);
  ESM_REQUIRE(t.numel() == r.numel(), ErrorCode::ShapeMismatch, "upload: ", t.shape().str(), " into ", r.shape.str());
  const Tensor c = t.dtype() == DType::F32 ? t.contiguous() : t.to_float();
  const std::size_t bytes = static_cast<std::size_t>(r.bytes());
  if (bytes == 0) return;
  void* h = staging(bytes);
  const float* s = c.data<float>();
  if (r.dt == plan::DT::F32) {
    std::memcpy(h, s, bytes);
  } else if (r.dt == plan::DT::F16) {
    uint16_t* d = static_cast<uint16_t*>(h);
    for (int64_t i = 0; i < r.numel(); ++i) d[i] = float_to_half(s[i]).bits;
  } else {
    fail(ErrorCode::InvalidArgument, "upload: a uint8 buffer takes bytes");
  }
  check(cudaMemcpyAsync(ptr(r), h, bytes, cudaMemcpyHostToDevice, S(stream_)), "upload");
  check(cudaStreamSynchronize(S(stream_)), "upload");
}

void DeviceRunner::upload_bytes(const plan::TRef& r, const void* data, std::size_t bytes) {
  ESM_REQUIRE(static_cast<int64_t>(bytes) == r.bytes(), ErrorCode::ShapeMismatch, "upload: ", bytes,
              " bytes into a buffer of ", r.bytes());
  if (bytes == 0) return;
  cudaSetDevice(device_);
  void* h = staging(bytes);
  std::memcpy(h, data, bytes);
  check(cudaMemcpyAsync(ptr(r), h, bytes, cudaMemcpyHostToDevice, S(stream_)), "upload");
  check(cudaStreamSynchronize(S(stream_)), "upload");
}

Tensor DeviceRunner::download(const plan::TRef& r) {
  cudaSetDevice(device_);
  Tensor t = Tensor::zeros(r.shape);
  const std::size_t bytes = static_cast<std::size_t>(r.bytes());
  if (bytes == 0) return t;
  void* h = staging(bytes);
  check(cudaMemcpyAsync(h, ptr(r), bytes, cudaMemcpyDeviceToHost, S(stream_)), "download");
  check(cudaStreamSynchronize(S(stream_)), "download");
  float* d = t.data<float>();
  if (r.dt == plan::DT::F32) {
    std::memcpy(d, h, bytes);
  } else if (r.dt == plan::DT::F16) {
    const uint16_t* s = static_cast<const uint16_t*>(h);
    for (int64_t i = 0; i < r.numel(); ++i) {
      Half v;
      v.bits = s[i];
      d[i] = half_to_float(v);
    }
  } else {
    const uint8_t* s = static_cast<const uint8_t*>(h);
    for (int64_t i = 0; i < r.numel(); ++i) d[i] = s[i];
  }
  return t;
}

void DeviceRunner::set_use_graph(bool on) {
  if (on == use_graph_) return;
  use_graph_ = on;
  if (!on && graph_exec_) {
    cudaGraphExecDestroy(static_cast<cudaGraphExec_t>(graph_exec_));
    cudaGraphDestroy(static_cast<cudaGraph_t>(graph_));
    graph_exec_ = graph_ = nullptr;
  }
}

void DeviceRunner::launch_step(const plan::Step& s) {
  using plan::Op;
  void* st = stream_;
  const int dt = static_cast<int>(s.a.defined() ? s.a.dt : s.out.dt);
  const int odt = static_cast<int>(s.out.dt);
  auto W = [&](int64_t off) -> const float* { return off < 0 ? nullptr : weights_ + off; };
  switch (s.op) {
    case Op::Conv: {
      dev::ConvPtrs p;
      p.x = ptr(s.a);
      p.w = W(s.w);
      p.bias = W(s.bias);
      p.y = ptr(s.out);
      p.res = ptr(s.res);
      p.scale = static_cast<const float*>(ptr(s.aux));
      launch::conv(p, s.conv, s.algo, dt, st);
      break;
    }
    case Op::Binary: launch::binary(ptr(s.a), ptr(s.b), ptr(s.out), s.bin, s.count, dt, st); break;
    case Op::Scale: launch::scale(ptr(s.a), ptr(s.out), s.scalar, s.count, dt, st); break;
    case Op::Convert: launch::convert(ptr(s.a), dt, ptr(s.out), odt, s.count, st); break;
    case Op::Activation: launch::activation(ptr(s.a), ptr(s.out), s.act, s.count, dt, st); break;
    case Op::LayerNorm: launch::layernorm(ptr(s.a), W(s.w), ptr(s.out), s.ln, s.count, dt, st); break;
    case Op::PixelShuffle: launch::pixel_shuffle(ptr(s.a), ptr(s.out), s.ps, s.count, dt, st); break;
    case Op::ChannelShuffle: launch::channel_shuffle(ptr(s.a), ptr(s.out), s.cs, s.count, dt, st); break;
    case Op::Resize: launch::resize(ptr(s.a), ptr(s.out), s.rs, s.count, dt, st); break;
    case Op::Concat: launch::concat(ptr(s.a), ptr(s.out), s.cc, s.count, dt, st); break;
    case Op::Crop: launch::crop(ptr(s.a), ptr(s.out), s.cr, s.count, dt, st); break;
    case Op::Pad2d: launch::pad2d(ptr(s.a), ptr(s.out), s.pd, s.count, dt, st); break;
    case Op::Normalize:
      launch::normalize(static_cast<const uint8_t*>(ptr(s.a)), ptr(s.out), s.nz, s.count, odt, st);
      break;
    case Op::SePool: launch::se_pool(ptr(s.a), static_cast<float*>(ptr(s.out)), s.se, s.count, dt, st); break;
    case Op::SeFc:
      launch::se_fc(static_cast<const float*>(ptr(s.a)), W(s.w), W(s.bias), W(s.w2), W(s.b2),
                    static_cast<float*>(ptr(s.out)), s.se, st);
      break;
    case Op::SeScale:
      launch::se_scale(ptr(s.a), static_cast<const float*>(ptr(s.b)), ptr(s.out), s.se, s.count, dt, st);
      break;
    case Op::Gwc: launch::gwc(ptr(s.a), ptr(s.b), ptr(s.out), s.cv, s.count, dt, st); break;
    case Op::NcNormalize:
      launch::nc_normalize(ptr(s.a), static_cast<float*>(ptr(s.out)), s.cv, s.count, dt, st);
      break;
    case Op::NcCorr:
      launch::nc_corr(static_cast<const float*>(ptr(s.a)), static_cast<const float*>(ptr(s.b)), ptr(s.out), s.cv,
                      s.count, odt, st);
      break;
    case Op::RegWeighted:
      launch::regression_weighted(ptr(s.a), static_cast<float*>(ptr(s.out)), s.rg, s.count, dt, st);
      break;
    case Op::RegTopk:
      launch::regression_topk(ptr(s.a), static_cast<float*>(ptr(s.out)), ptr(s.aux), s.rg, s.count, dt, st);
      break;
  }
}

void DeviceRunner::launch_all() {
  for (std::size_t i = 0; i < plan_.steps.size(); ++i) {
    const plan::Step& s = plan_.steps[i];
    launch_step(s);
    if (sync_each_ && !use_graph_) {
      cudaError_t e = cudaGetLastError();
      if (e == cudaSuccess) e = cudaStreamSynchronize(S(stream_));
      if (e != cudaSuccess)
        cuda_fail(e, str_cat("step ", i, " (", plan::op_name(s.op), " '", s.name, "')"));
    }
  }
}

void DeviceRunner::enqueue() {
  cudaSetDevice(device_);
  if (!use_graph_) {
    launch_all();
    check(cudaGetLastError(), "kernel launch");
    return;
  }
  if (!graph_exec_) {
    cudaGraph_t g;
    check(cudaStreamBeginCapture(S(stream_), cudaStreamCaptureModeThreadLocal), "cudaStreamBeginCapture");
    launch_all();
    const cudaError_t le = cudaGetLastError();
    const cudaError_t ce = cudaStreamEndCapture(S(stream_), &g);
    check(le, "kernel launch during graph capture");
    check(ce, "cudaStreamEndCapture");
    cudaGraphExec_t ge;
    const cudaError_t ie = cudaGraphInstantiate(&ge, g, 0);
    if (ie != cudaSuccess) {
      cudaGraphDestroy(g);
      cuda_fail(ie, "cudaGraphInstantiate");
    }
    graph_ = g;
    graph_exec_ = ge;
  }
  check(cudaGraphLaunch(static_cast<cudaGraphExec_t>(graph_exec_), S(stream_)), "cudaGraphLaunch");
}

void DeviceRunner::sync() {
  cudaSetDevice(device_);
  check(cudaStreamSynchronize(S(stream_)), "plan execution");
}

void DeviceRunner::run() {
  enqueue();
  sync();
}

float DeviceRunner::timed_run() {
  cudaSetDevice(device_);
  cudaEvent_t a, b;
  check(cudaEventCreate(&a), "cudaEventCreate");
  check(cudaEventCreate(&b), "cudaEventCreate");
  check(cudaEventRecord(a, S(stream_)), "cudaEventRecord");
  enqueue();
  check(cudaEventRecord(b, S(stream_)), "cudaEventRecord");
  check(cudaEventSynchronize(b), "plan execution");
  float ms = 0;
  check(cudaEventElapsedTime(&ms, a, b), "cudaEventElapsedTime");
  cudaEventDestroy(a);
  cudaEventDestroy(b);
  return ms;
}

std::vector<float> DeviceRunner::profile_steps() {
  cudaSetDevice(device_);
  const std::size_t n = plan_.steps.size();
  std::vector<cudaEvent_t> ev(n + 1);
  for (auto& e : ev) check(cudaEventCreate(&e), "cudaEventCreate");
  check(cudaEventRecord(ev[0], S(stream_)), "cudaEventRecord");
  for (std::size_t i = 0; i < n; ++i) {
    launch_step(plan_.steps[i]);
    check(cudaEventRecord(ev[i + 1], S(stream_)), "cudaEventRecord");
  }
  check(cudaGetLastError(), "kernel launch");
  check(cudaEventSynchronize(ev[n]), "plan execution");
  std::vector<float> ms(n);
  for (std::size_t i = 0; i < n; ++i) check(cudaEventElapsedTime(&ms[i], ev[i], ev[i + 1]), "cudaEventElapsedTime");
  for (auto& e : ev) cudaEventDestroy(e);
  return ms;
}

}  // namespace cuda
}  // namespace esm
