// esm CUDA backend: execution plans (host side, plain C++; g++ only, it
// includes esm.h).
//
// A Plan is a fixed list of Steps (one kernel family call each, with its
// descriptor from kernels/cuda/bodies) over virtual buffers. finalize()
// gives every buffer an offset in one arena from the buffers' lifetimes
// (first and last step that touches them; pinned buffers live throughout),
// so a whole network at one resolution needs one allocation. Weights live
// in a separate WeightBlob (float32, uploaded once).
//
// The same Plan runs on the CPU (kernels/cuda/host_exec.h: the bodies and
// the GEMM phases executed for every index/thread) and on a GPU
// (kernels/cuda/device_exec.h: the kernels of kernels/cuda/*.cu), which is
// how tests/test_cuda_host.cpp checks the device logic without a device.
#pragma once

#include <esm/esm.h>

#include <algorithm>
#include <climits>
#include <cstdint>
#include <map>
#include <string>
#include <vector>

#include "bodies/common.cuh"
#include "bodies/conv.cuh"
#include "bodies/copy.cuh"
#include "bodies/cost_volume.cuh"
#include "bodies/elementwise.cuh"
#include "bodies/layernorm.cuh"
#include "bodies/regression.cuh"
#include "bodies/resize.cuh"
#include "bodies/se.cuh"
#include "bodies/shuffle.cuh"

namespace esm {
namespace cuda {
namespace plan {

enum class DT : uint8_t { F32 = dev::kF32, F16 = dev::kF16, U8 = dev::kU8 };

inline std::size_t dt_size(DT t) { return t == DT::F32 ? 4 : t == DT::F16 ? 2 : 1; }
inline const char* dt_name(DT t) { return t == DT::F32 ? "float32" : t == DT::F16 ? "float16" : "uint8"; }

constexpr int64_t kAlign = 256;  // arena offsets (bytes)

// A tensor of a plan: a (view of a) buffer with a dtype and a shape.
struct TRef {
  int buf = -1;
  int64_t off = 0;  // bytes from the buffer's start
  DT dt = DT::F32;
  Shape shape;
  bool defined() const { return buf >= 0; }
  int64_t numel() const { return shape.rank() ? shape.numel() : 0; }
  int64_t bytes() const { return numel() * static_cast<int64_t>(dt_size(dt)); }
  int64_t dim(int i) const { return shape[i]; }
  int rank() const { return shape.rank(); }
};

struct BufferInfo {
  int64_t bytes = 0;
  int first = INT_MAX, last = -1;  // steps touching it
  bool pinned = false;             // live for the whole plan (inputs, outputs, kept stages)
  int64_t offset = -1;             // in the arena, after finalize()
  std::string what;
};

enum class Op : uint8_t {
  Conv,
  Binary,
  Scale,
  Convert,
  Activation,
  LayerNorm,
  PixelShuffle,
  ChannelShuffle,
  Resize,
  Concat,
  Crop,
  Pad2d,
  Normalize,
  SePool,
  SeFc,
  SeScale,
  Gwc,
  NcNormalize,
  NcCorr,
  RegWeighted,
  RegTopk,
};

inline const char* op_name(Op o) {
  switch (o) {
    case Op::Conv: return "conv";
    case Op::Binary: return "binary";
    case Op::Scale: return "scale";
    case Op::Convert: return "convert";
    case Op::Activation: return "activation";
    case Op::LayerNorm: return "layernorm";
    case Op::PixelShuffle: return "pixel_shuffle";
    case Op::ChannelShuffle: return "channel_shuffle";
    case Op::Resize: return "resize";
    case Op::Concat: return "concat";
    case Op::Crop: return "crop";
    case Op::Pad2d: return "pad2d";
    case Op::Normalize: return "normalize";
    case Op::SePool: return "se_pool";
    case Op::SeFc: return "se_fc";
    case Op::SeScale: return "se_scale";
    case Op::Gwc: return "gwc_volume";
    case Op::NcNormalize: return "nc_normalize";
    case Op::NcCorr: return "nc_corr";
    case Op::RegWeighted: return "regression_weighted";
    case Op::RegTopk: return "regression_topk";
  }
  return "?";
}

// One kernel-family call. Tensor roles per op:
//   Conv          a = x, res (optional), aux = input scale [N, Cin] (optional), out = y
//   Binary        a, b, out (out may be a: in place)
//   Scale/Convert/Activation/LayerNorm/PixelShuffle/ChannelShuffle/Resize/Crop/Pad2d: a -> out
//   Concat        a = one input, out = the concat buffer (one step per input)
//   Normalize     a = uint8 HWC image -> out (one image into its batch slot)
//   SePool        a = x -> out = mean [N, C] (float32)
//   SeFc          a = mean -> out = gate [N, C] (float32)
//   SeScale       a = x, b = gate -> out
//   Gwc           a = fl, b = fr -> out
//   NcNormalize   a = f -> out (float32 [N, C, H, W])
//   NcCorr        a = normalised fl, b = normalised fr -> out
//   RegWeighted   a = cost -> out (float32)
//   RegTopk       a = cost, aux = sort scratch -> out (float32)
// Weights (offsets in floats into the WeightBlob, -1 = none): w, b (conv:
// weight and bias; LayerNorm: w; SeFc: reduce weight and bias) and w2, b2
// (SeFc: expand weight and bias).
struct Step {
  Op op = Op::Conv;
  std::string name;
  TRef a, b, res, aux, out;
  int64_t w = -1, bias = -1, w2 = -1, b2 = -1;
  int64_t count = 0;  // body calls: elements, pixels or (SePool) planes
  int algo = 0;       // Conv: dev::ConvAlgo
  float scalar = 0.0f;
  int act = 0;
  dev::ConvDesc conv;
  dev::BinaryDesc bin;
  dev::LayerNormDesc ln;
  dev::PixelShuffleDesc ps;
  dev::ChannelShuffleDesc cs;
  dev::ResizeDesc rs;
  dev::ConcatDesc cc;
  dev::CropDesc cr;
  dev::Pad2dDesc pd;
  dev::NormalizeDesc nz;
  dev::SeDesc se;
  dev::CostVolumeDesc cv;
  dev::RegressionDesc rg;
  int64_t macs = 0;  // multiply-accumulates (convs), for profiles
};

struct Plan {
  std::vector<Step> steps;
  std::vector<BufferInfo> bufs;
  int64_t arena_bytes = 0;
  bool finalized = false;
  std::map<std::string, TRef> stages;  // named outputs (kept buffers)

  // Assigns arena offsets: buffers sorted by size (largest first), each at
  // the lowest aligned offset that overlaps no placed buffer whose lifetime
  // intersects its own.
  void finalize() {
    const int nsteps = static_cast<int>(steps.size());
    std::vector<int> order;
    for (int i = 0; i < static_cast<int>(bufs.size()); ++i) {
      BufferInfo& b = bufs[static_cast<std::size_t>(i)];
      if (b.pinned || b.last < 0) {
        b.first = std::min(b.first, 0);
        b.last = std::max(b.last, nsteps);
      }
      order.push_back(i);
    }
    std::stable_sort(order.begin(), order.end(), [&](int x, int y) {
      return bufs[static_cast<std::size_t>(x)].bytes > bufs[static_cast<std::size_t>(y)].bytes;
    });
    std::vector<int> placed;
    arena_bytes = 0;
    for (int i : order) {
      BufferInfo& b = bufs[static_cast<std::size_t>(i)];
      const int64_t size = round_up(std::max<int64_t>(b.bytes, 1));
      std::vector<std::pair<int64_t, int64_t>> busy;
      for (int j : placed) {
        const BufferInfo& o = bufs[static_cast<std::size_t>(j)];
        if (o.first <= b.last && b.first <= o.last) busy.emplace_back(o.offset, o.offset + round_up(std::max<int64_t>(o.bytes, 1)));
      }
      std::sort(busy.begin(), busy.end());
      int64_t off = 0;
      for (auto& iv : busy) {
        if (iv.first >= off + size) break;
        off = std::max(off, iv.second);
      }
      b.offset = off;
      arena_bytes = std::max(arena_bytes, off + size);
      placed.push_back(i);
    }
    finalized = true;
  }

  // Throws Internal when two buffers that are live at the same step overlap.
  void validate() const {
    ESM_CHECK(finalized);
    for (std::size_t i = 0; i < bufs.size(); ++i)
      for (std::size_t j = i + 1; j < bufs.size(); ++j) {
        const BufferInfo &a = bufs[i], &b = bufs[j];
        if (!(a.first <= b.last && b.first <= a.last)) continue;
        const bool overlap = a.offset < b.offset + std::max<int64_t>(b.bytes, 1) &&
                             b.offset < a.offset + std::max<int64_t>(a.bytes, 1);
        ESM_REQUIRE(!overlap, ErrorCode::Internal, "plan: buffers '", a.what, "' and '", b.what,
                    "' overlap while both live");
      }
  }

  int64_t total_macs() const {
    int64_t m = 0;
    for (auto& s : steps) m += s.macs;
    return m;
  }
  int64_t sum_buffer_bytes() const {
    int64_t m = 0;
    for (auto& b : bufs) m += round_up(b.bytes);
    return m;
  }

  static int64_t round_up(int64_t b) { return (b + kAlign - 1) / kAlign * kAlign; }
};

// Float32 weights of a plan, each entry 16-byte aligned.
class WeightBlob {
 public:
  int64_t add(const float* p, int64_t n) {
    const int64_t off = static_cast<int64_t>(data_.size());
    data_.insert(data_.end(), p, p + n);
    while (data_.size() % 4) data_.push_back(0.0f);
    return off;
  }
  int64_t add(const Tensor& t) {
    const Tensor c = t.dtype() == DType::F32 ? t.contiguous() : t.to_float();
    return add(c.data<float>(), c.numel());
  }
  int64_t reserve(int64_t n) {
    const int64_t off = static_cast<int64_t>(data_.size());
    data_.resize(static_cast<std::size_t>(off + n), 0.0f);
    while (data_.size() % 4) data_.push_back(0.0f);
    return off;
  }
  float* at(int64_t off) { return data_.data() + off; }
  const std::vector<float>& data() const { return data_; }
  std::size_t bytes() const { return data_.size() * sizeof(float); }

 private:
  std::vector<float> data_;
};

// ---------------------------------------------------------------------------
// Convolution layers.

// A convolution ready for the plan: geometry (spatial sizes unset), the
// algorithm and its packed weight in a WeightBlob.
struct DConv {
  std::string name;
  model::ConvKind kind = model::ConvKind::Conv2d;
  int outpad[3] = {0, 0, 0};  // transposed convs' output padding
  Shape wshape;            // PyTorch weight shape
  dev::ConvDesc base;      // spatial in/out sizes and n unset
  int algo = dev::kAlgoDirect;
  int64_t w = -1, bias = -1;
  int act = 0;
  int spatial() const { return kind == model::ConvKind::Conv2d || kind == model::ConvKind::ConvTranspose2d ? 2 : 3; }
  bool transposed() const { return kind == model::ConvKind::ConvTranspose2d || kind == model::ConvKind::ConvTranspose3d; }
};

// Per-dim geometry of any conv op's parameters.
struct ConvParamsAny {
  model::ConvKind kind = model::ConvKind::Conv2d;
  int stride[3] = {1, 1, 1}, pad[3] = {0, 0, 0}, dil[3] = {1, 1, 1}, outpad[3] = {0, 0, 0};
  int groups = 1;
  Activation act = Activation::None;
};

inline ConvParamsAny conv_params(const ops::Conv2dParams& p) {
  ConvParamsAny a;
  a.kind = model::ConvKind::Conv2d;
  a.stride[1] = p.stride_h, a.stride[2] = p.stride_w, a.pad[1] = p.pad_h, a.pad[2] = p.pad_w;
  a.dil[1] = p.dilation_h, a.dil[2] = p.dilation_w, a.groups = p.groups, a.act = p.act;
  return a;
}
inline ConvParamsAny conv_params(const ops::ConvTranspose2dParams& p) {
  ConvParamsAny a;
  a.kind = model::ConvKind::ConvTranspose2d;
  a.stride[1] = p.stride_h, a.stride[2] = p.stride_w, a.pad[1] = p.pad_h, a.pad[2] = p.pad_w;
  a.dil[1] = p.dilation_h, a.dil[2] = p.dilation_w, a.outpad[1] = p.output_pad_h, a.outpad[2] = p.output_pad_w;
  a.groups = p.groups, a.act = p.act;
  return a;
}
inline ConvParamsAny conv_params(const ops::Conv3dParams& p) {
  ConvParamsAny a;
  a.kind = model::ConvKind::Conv3d;
  a.stride[0] = p.stride_d, a.stride[1] = p.stride_h, a.stride[2] = p.stride_w;
  a.pad[0] = p.pad_d, a.pad[1] = p.pad_h, a.pad[2] = p.pad_w;
  a.dil[0] = p.dilation_d, a.dil[1] = p.dilation_h, a.dil[2] = p.dilation_w;
  a.groups = p.groups, a.act = p.act;
  return a;
}
inline ConvParamsAny conv_params(const ops::ConvTranspose3dParams& p) {
  ConvParamsAny a;
  a.kind = model::ConvKind::ConvTranspose3d;
  a.stride[0] = p.stride_d, a.stride[1] = p.stride_h, a.stride[2] = p.stride_w;
  a.pad[0] = p.pad_d, a.pad[1] = p.pad_h, a.pad[2] = p.pad_w;
  a.dil[0] = p.dilation_d, a.dil[1] = p.dilation_h, a.dil[2] = p.dilation_w;
  a.outpad[0] = p.output_pad_d, a.outpad[1] = p.output_pad_h, a.outpad[2] = p.output_pad_w;
  a.groups = p.groups, a.act = p.act;
  return a;
}

inline ConvParamsAny conv_params(const model::ConvLayer& L) {
  ConvParamsAny a;
  a.kind = L.kind;
  const bool three = L.kind == model::ConvKind::Conv3d || L.kind == model::ConvKind::ConvTranspose3d;
  for (int j = three ? 0 : 1; j < 3; ++j) {
    a.stride[j] = static_cast<int>(L.geom.stride);
    a.pad[j] = static_cast<int>(L.geom.padding);
    a.dil[j] = static_cast<int>(L.geom.dilation);
  }
  a.groups = static_cast<int>(L.geom.groups);
  a.act = L.act;
  return a;
}

// The op's output shape (validated by the CPU op's *_output_shape).
inline Shape conv_output_shape(const ConvParamsAny& a, const Shape& x, const Shape& w) {
  switch (a.kind) {
    case model::ConvKind::Conv2d: {
      ops::Conv2dParams p;
      p.stride_h = a.stride[1], p.stride_w = a.stride[2], p.pad_h = a.pad[1], p.pad_w = a.pad[2];
      p.dilation_h = a.dil[1], p.dilation_w = a.dil[2], p.groups = a.groups;
      return ops::conv2d_output_shape(x, w, p);
    }
    case model::ConvKind::ConvTranspose2d: {
      ops::ConvTranspose2dParams p;
      p.stride_h = a.stride[1], p.stride_w = a.stride[2], p.pad_h = a.pad[1], p.pad_w = a.pad[2];
      p.dilation_h = a.dil[1], p.dilation_w = a.dil[2], p.output_pad_h = a.outpad[1], p.output_pad_w = a.outpad[2];
      p.groups = a.groups;
      return ops::conv_transpose2d_output_shape(x, w, p);
    }
    case model::ConvKind::Conv3d: {
      ops::Conv3dParams p;
      p.stride_d = a.stride[0], p.stride_h = a.stride[1], p.stride_w = a.stride[2];
      p.pad_d = a.pad[0], p.pad_h = a.pad[1], p.pad_w = a.pad[2];
      p.dilation_d = a.dil[0], p.dilation_h = a.dil[1], p.dilation_w = a.dil[2], p.groups = a.groups;
      return ops::conv3d_output_shape(x, w, p);
    }
    case model::ConvKind::ConvTranspose3d: {
      ops::ConvTranspose3dParams p;
      p.stride_d = a.stride[0], p.stride_h = a.stride[1], p.stride_w = a.stride[2];
      p.pad_d = a.pad[0], p.pad_h = a.pad[1], p.pad_w = a.pad[2];
      p.dilation_d = a.dil[0], p.dilation_h = a.dil[1], p.dilation_w = a.dil[2];
      p.output_pad_d = a.outpad[0], p.output_pad_h = a.outpad[1], p.output_pad_w = a.outpad[2];
      p.groups = a.groups;
      return ops::conv_transpose3d_output_shape(x, w, p);
    }
  }
  return x;
}

// A DConv from a weight (PyTorch layout) and bias (nullptr: zeros); the
// weight is packed into `wb` for `algo` (-1: dev::conv_choose_algo).
inline DConv make_dconv(const std::string& name, const ConvParamsAny& a, const Tensor& weight, const Tensor* bias,
                        WeightBlob& wb, int algo = -1) {
  DConv L;
  L.name = name;
  L.kind = a.kind;
  L.wshape = weight.shape();
  const int sp = L.spatial();
  ESM_REQUIRE(weight.rank() == 2 + sp, ErrorCode::ShapeMismatch, "cuda conv '", name, "': weight ",
              weight.shape().str(), " has the wrong rank");
  dev::ConvDesc& d = L.base;
  d.transposed = L.transposed() ? 1 : 0;
  d.groups = a.groups;
  d.cin = static_cast<int>(L.transposed() ? weight.dim(0) : weight.dim(1) * a.groups);
  d.cout = static_cast<int>(L.transposed() ? weight.dim(1) * a.groups : weight.dim(0));
  for (int j = 0; j < 3; ++j) {
    const int wd = j - (3 - sp);
    d.k[j] = wd >= 0 ? static_cast<int>(weight.dim(2 + wd)) : 1;
    d.stride[j] = a.stride[j];
    d.pad[j] = a.pad[j];
    d.dil[j] = a.dil[j];
  }
  d.act = static_cast<int>(a.act);
  L.act = d.act;
  for (int j = 0; j < 3; ++j) L.outpad[j] = a.outpad[j];
  dev::conv_setup(d);
  L.algo = algo < 0 ? dev::conv_choose_algo(d) : algo;
  if (L.algo != dev::kAlgoDirect)
    ESM_REQUIRE(d.gemm_ok, ErrorCode::Unsupported, "cuda conv '", name, "': the GEMM path does not support it");
  const Tensor w = weight.dtype() == DType::F32 ? weight.contiguous() : weight.to_float();
  if (L.algo == dev::kAlgoDirect) {
    L.w = wb.add(w);
  } else {
    L.w = wb.reserve(dev::conv_gemm_weight_size(d));
    dev::conv_pack_gemm(d, w.data<float>(), wb.at(L.w));
  }
  if (bias) {
    ESM_REQUIRE(bias->rank() == 1 && bias->dim(0) == d.cout, ErrorCode::ShapeMismatch, "cuda conv '", name,
                "': bias ", bias->shape().str(), ", expected [", d.cout, "]");
    L.bias = wb.add(*bias);
  }
  return L;
}

inline DConv make_dconv(const model::ConvLayer& layer, WeightBlob& wb, int algo = -1) {
  return make_dconv(layer.name, conv_params(layer), layer.weight, &layer.bias, wb, algo);
}

// ---------------------------------------------------------------------------
// The builder: emits steps, tracks buffer lifetimes.
class Builder {
 public:
  explicit Builder(Plan& p, DT act = DT::F32) : p_(p), act_(act) {}

  DT act_dt() const { return act_; }
  Plan& plan() { return p_; }

  TRef alloc(const Shape& s, DT dt, const std::string& what = "") {
    BufferInfo b;
    b.bytes = s.numel() * static_cast<int64_t>(dt_size(dt));
    b.what = what;
    p_.bufs.push_back(b);
    TRef r;
    r.buf = static_cast<int>(p_.bufs.size()) - 1;
    r.dt = dt;
    r.shape = s;
    return r;
  }
  TRef act(const Shape& s, const std::string& what = "") { return alloc(s, act_, what); }
  void pin(const TRef& r) { p_.bufs[static_cast<std::size_t>(r.buf)].pinned = true; }

  // Records a named stage: its buffer stays live (readable after a run).
  void keep(const std::string& name, const TRef& r) {
    if (!keep_stages) return;
    pin(r);
    p_.stages[name] = r;
  }
  bool keep_stages = false;

  // Views (no copy).
  static TRef reshape(const TRef& r, const Shape& s) {
    ESM_CHECK(s.numel() == r.numel());
    TRef o = r;
    o.shape = s;
    return o;
  }
  // Batch item n of r (contiguous).
  static TRef batch_item(const TRef& r, int64_t n) {
    TRef o = r;
    o.shape[0] = 1;
    o.off += n * (r.numel() / r.dim(0)) * static_cast<int64_t>(dt_size(r.dt));
    return o;
  }
  // Channels [c0, c1) of a batch-1 tensor (contiguous).
  static TRef channel_range(const TRef& r, int64_t c0, int64_t c1) {
    ESM_REQUIRE(r.dim(0) == 1, ErrorCode::InvalidArgument, "channel_range needs batch 1");
    const int64_t inner = r.numel() / r.dim(1);
    TRef o = r;
    o.shape[1] = c1 - c0;
    o.off += c0 * inner * static_cast<int64_t>(dt_size(r.dt));
    return o;
  }

  // Converts to the activation dtype (no-op when it already is).
  TRef to_act(const TRef& x) { return x.dt == act_ ? x : convert(x, act_); }
  TRef to_f32(const TRef& x) { return x.dt == DT::F32 ? x : convert(x, DT::F32); }

  TRef convert(const TRef& x, DT to) {
    Step s = base(Op::Convert, "convert");
    s.a = x;
    s.out = alloc(x.shape, to, "convert");
    s.count = x.numel();
    return push(s);
  }

  // y = act(conv(x) + bias) [+ res], x scaled per (n, input channel) by `scale`.
  TRef conv(const DConv& L, const TRef& x, const TRef& res = TRef(), const TRef& scale = TRef()) {
    Step s = base(Op::Conv, L.name);
    const Shape ys = conv_output_shape(conv_any(L), x.shape, L.wshape);
    ESM_REQUIRE(x.dt == act_, ErrorCode::Internal, "conv '", L.name, "': input dtype ", dt_name(x.dt));
    s.conv = L.base;
    fill_spatial(s.conv, x.shape, ys, L.spatial());
    s.conv.has_res = res.defined() ? 1 : 0;
    s.conv.has_scale = scale.defined() ? 1 : 0;
    dev::conv_setup(s.conv);
    s.algo = L.algo;
    s.w = L.w;
    s.bias = L.bias;
    s.a = x;
    s.res = res;
    s.aux = scale;
    if (res.defined()) ESM_CHECK(res.shape == ys && res.dt == act_);
    if (scale.defined()) ESM_CHECK(scale.numel() == int64_t(s.conv.n) * s.conv.cin && scale.dt == DT::F32);
    s.out = act(ys, L.name);
    s.count = s.out.numel();
    const int64_t kvol = s.conv.kvol;
    s.macs = L.transposed() ? x.numel() * (s.conv.cout_g) * kvol : s.out.numel() * s.conv.cin_g * kvol;
    return push(s);
  }

  // y = a op b (broadcast b), into `into` when given (in place).
  TRef binary(const TRef& a, const TRef& b, int op, const TRef& into = TRef()) {
    Step s = base(Op::Binary, op == 0 ? "add" : "mul");
    ESM_CHECK(a.dt == b.dt);
    const Shape out = ops::binary_output_shape(a.shape, b.shape);
    s.bin.rank = out.rank();
    s.bin.op = op;
    int64_t od[5], sa[5], sb[5], ad[5], bd[5];
    for (int k = 0; k < out.rank(); ++k) od[k] = out[k], s.bin.out[k] = out[k];
    for (int k = 0; k < a.rank(); ++k) ad[k] = a.dim(k);
    for (int k = 0; k < b.rank(); ++k) bd[k] = b.dim(k);
    dev::broadcast_strides(ad, a.rank(), od, out.rank(), sa);
    dev::broadcast_strides(bd, b.rank(), od, out.rank(), sb);
    for (int k = 0; k < out.rank(); ++k) s.bin.sa[k] = sa[k], s.bin.sb[k] = sb[k];
    s.a = a;
    s.b = b;
    if (into.defined()) {
      ESM_CHECK(into.shape == out && into.dt == a.dt);
      s.out = into;
    } else {
      s.out = alloc(out, a.dt, "binary");
    }
    s.count = out.numel();
    return push(s);
  }
  // y += x (x broadcast to y; converted to y's dtype first when needed).
  void add_into(const TRef& y, const TRef& x) {
    const TRef xx = x.dt == y.dt ? x : convert(x, y.dt);
    binary(y, xx, 0, y);
  }

  TRef scale(const TRef& x, float v) {
    Step s = base(Op::Scale, "scale");
    s.a = x;
    s.scalar = v;
    s.out = alloc(x.shape, x.dt, "scale");
    s.count = x.numel();
    return push(s);
  }

  TRef activation(const TRef& x, Activation a, bool in_place) {
    Step s = base(Op::Activation, activation_name(a));
    s.a = x;
    s.act = static_cast<int>(a);
    s.out = in_place ? x : alloc(x.shape, x.dt, "activation");
    s.count = x.numel();
    return push(s);
  }

  TRef layernorm(const TRef& x, int64_t w_off, float eps) {
    Step s = base(Op::LayerNorm, "layernorm");
    ESM_CHECK(x.rank() == 4);
    s.ln.n = static_cast<int>(x.dim(0));
    s.ln.c = static_cast<int>(x.dim(1));
    s.ln.hw = x.dim(2) * x.dim(3);
    s.ln.eps = eps;
    s.w = w_off;
    s.a = x;
    s.out = alloc(x.shape, x.dt, "layernorm");
    s.count = x.dim(0) * s.ln.hw;
    return push(s);
  }

  TRef pixel_shuffle(const TRef& x, int r, Activation a) {
    Step s = base(Op::PixelShuffle, "pixel_shuffle");
    const Shape out = ops::pixel_shuffle_output_shape(x.shape, ops::PixelShuffleParams{r, a});
    s.ps.n = static_cast<int>(x.dim(0));
    s.ps.c = static_cast<int>(out[1]);
    s.ps.h = static_cast<int>(x.dim(2));
    s.ps.w = static_cast<int>(x.dim(3));
    s.ps.r = r;
    s.ps.act = static_cast<int>(a);
    s.a = x;
    s.out = alloc(out, x.dt, "pixel_shuffle");
    s.count = out.numel();
    return push(s);
  }

  TRef channel_shuffle(const TRef& x, int groups) {
    Step s = base(Op::ChannelShuffle, "channel_shuffle");
    ops::ChannelShuffleParams cp;
    cp.groups = groups;
    ops::channel_shuffle_output_shape(x.shape, cp);
    s.cs.n = static_cast<int>(x.dim(0));
    s.cs.c = static_cast<int>(x.dim(1));
    s.cs.groups = groups;
    s.cs.hw = x.dim(2) * x.dim(3);
    s.a = x;
    s.out = alloc(x.shape, x.dt, "channel_shuffle");
    s.count = x.numel();
    return push(s);
  }

  // size rule (scale_factor <= 0) or interpolate(scale_factor=) rule.
  TRef resize(const TRef& x, int64_t oh, int64_t ow, ops::ResizeMode mode, double sf_h = 0.0, double sf_w = 0.0) {
    Step s = base(Op::Resize, mode == ops::ResizeMode::Nearest ? "resize_nearest" : "resize_bilinear");
    ESM_CHECK(x.rank() == 4);
    s.rs.nc = x.dim(0) * x.dim(1);
    s.rs.in_h = x.dim(2);
    s.rs.in_w = x.dim(3);
    s.rs.out_h = oh;
    s.rs.out_w = ow;
    s.rs.scale_h = ops::detail::resize_axis_scale(x.dim(2), oh, sf_h);
    s.rs.scale_w = ops::detail::resize_axis_scale(x.dim(3), ow, sf_w);
    s.rs.bilinear = mode == ops::ResizeMode::Bilinear ? 1 : 0;
    s.rs.channels_last = (x.dim(1) == 1 || x.dim(2) * x.dim(3) == 1) ? 1 : 0;
    s.a = x;
    s.out = alloc(Shape{x.dim(0), x.dim(1), oh, ow}, x.dt, "resize");
    s.count = s.out.numel();
    return push(s);
  }

  // torch.cat(xs, dim) (one copy step per input).
  TRef concat(const std::vector<TRef>& xs, int dim = 1) {
    ESM_CHECK(!xs.empty());
    std::vector<Shape> shapes;
    for (auto& x : xs) {
      shapes.push_back(x.shape);
      ESM_CHECK(x.dt == xs[0].dt);
    }
    ops::ConcatParams cp;
    cp.dim = dim;
    const Shape out = ops::concat_output_shape(shapes, cp);
    const int d = dim < 0 ? dim + out.rank() : dim;
    TRef y = alloc(out, xs[0].dt, "concat");
    int64_t outer = 1, inner = 1;
    for (int k = 0; k < d; ++k) outer *= out[k];
    for (int k = d + 1; k < out.rank(); ++k) inner *= out[k];
    int64_t offset = 0;
    for (auto& x : xs) {
      Step s = base(Op::Concat, "concat");
      s.cc.outer = outer;
      s.cc.inner_x = x.dim(d) * inner;
      s.cc.inner_y = out[d] * inner;
      s.cc.offset = offset;
      offset += s.cc.inner_x;
      s.a = x;
      s.out = y;
      s.count = x.numel();
      if (s.count) push(s);
    }
    return y;
  }

  // x[start : start + extent] (start = 0s when empty).
  TRef crop(const TRef& x, const Shape& extent, const std::vector<int64_t>& start = {}) {
    ops::CropParams cp;
    cp.start = start;
    ops::crop_output_shape(x.shape, extent, cp);
    Step s = base(Op::Crop, "crop");
    s.cr.rank = x.rank();
    for (int k = 0; k < x.rank(); ++k) {
      s.cr.in[k] = x.dim(k);
      s.cr.out[k] = extent[k];
      s.cr.start[k] = start.empty() ? 0 : start[static_cast<std::size_t>(k)];
    }
    s.a = x;
    s.out = alloc(extent, x.dt, "crop");
    s.count = extent.numel();
    return push(s);
  }
  // The model's crop at the origin (a no-op when the extent is the shape).
  TRef crop_origin(const TRef& x, const Shape& extent) { return extent == x.shape ? x : crop(x, extent); }

  TRef pad2d(const TRef& x, const ops::Pad2dParams& p) {
    const Shape out = ops::pad2d_output_shape(x.shape, p);
    Step s = base(Op::Pad2d, "pad2d");
    s.pd.nc = x.dim(0) * x.dim(1);
    s.pd.h = x.dim(2);
    s.pd.w = x.dim(3);
    s.pd.top = p.top;
    s.pd.left = p.left;
    s.pd.out_h = out[2];
    s.pd.out_w = out[3];
    s.pd.value = p.value;
    s.a = x;
    s.out = alloc(out, x.dt, "pad2d");
    s.count = out.numel();
    return push(s);
  }

  // One 8-bit image (h x w x channels, a U8 tensor [h*w*channels]) into
  // batch item `n` of `y` [N, 3, Hp, Wp], padded at the top and the right.
  void normalize_image(const TRef& img, int h, int w, int channels, const TRef& y, int64_t n) {
    Step s = base(Op::Normalize, "normalize");
    s.nz.h = h;
    s.nz.w = w;
    s.nz.channels = channels;
    s.nz.out_h = static_cast<int>(y.dim(2));
    s.nz.out_w = static_cast<int>(y.dim(3));
    s.nz.top = static_cast<int>(y.dim(2) - h);
    s.a = img;
    s.out = batch_item(y, n);
    s.count = s.out.numel();
    push(s);
  }

  // Squeeze-excite gate [N, C] (float32) of x: mean, then the two 1x1 layers.
  TRef se_gate(const TRef& x, int r, int64_t wr, int64_t br, int64_t we, int64_t be, Activation a, Activation g) {
    ESM_REQUIRE(r <= dev::kSeMaxReduce, ErrorCode::Unsupported, "cuda squeeze-excite: reduce width ", r, " > ",
                dev::kSeMaxReduce);
    dev::SeDesc d;
    d.n = static_cast<int>(x.dim(0));
    d.c = static_cast<int>(x.dim(1));
    d.r = r;
    d.hw = x.dim(2) * x.dim(3);
    d.act = static_cast<int>(a);
    d.gate = static_cast<int>(g);
    Step s = base(Op::SePool, "se_pool");
    s.se = d;
    s.a = x;
    s.out = alloc(Shape{x.dim(0), x.dim(1)}, DT::F32, "se_mean");
    s.count = x.dim(0) * x.dim(1);
    const TRef mean = push(s);
    Step f = base(Op::SeFc, "se_fc");
    f.se = d;
    f.a = mean;
    f.w = wr, f.bias = br, f.w2 = we, f.b2 = be;
    f.out = alloc(Shape{x.dim(0), x.dim(1)}, DT::F32, "se_gate");
    f.count = x.dim(0);
    return push(f);
  }
  TRef se_scale(const TRef& x, const TRef& gate) {
    Step s = base(Op::SeScale, "se_scale");
    s.se.n = static_cast<int>(x.dim(0));
    s.se.c = static_cast<int>(x.dim(1));
    s.se.hw = x.dim(2) * x.dim(3);
    s.a = x;
    s.b = gate;
    s.out = alloc(x.shape, x.dt, "se_scale");
    s.count = x.numel();
    return push(s);
  }

  TRef gwc_volume(const TRef& fl, const TRef& fr, int64_t max_disp, int groups) {
    ops::GwcVolumeParams gp;
    gp.max_disp = max_disp;
    gp.groups = groups;
    const Shape out = ops::gwc_volume_output_shape(fl.shape, fr.shape, gp);
    Step s = base(Op::Gwc, "gwc_volume");
    s.cv = cv_desc(fl, max_disp);
    s.cv.groups = groups;
    s.a = fl;
    s.b = fr;
    s.out = alloc(out, fl.dt, "volume");
    s.count = out.numel();
    return push(s);
  }

  TRef norm_corr_volume(const TRef& fl, const TRef& fr, int64_t max_disp, float eps) {
    ops::NormCorrVolumeParams np;
    np.max_disp = max_disp;
    np.eps = eps;
    const Shape out = ops::norm_corr_volume_output_shape(fl.shape, fr.shape, np);
    TRef n[2];
    const TRef f[2] = {fl, fr};
    for (int i = 0; i < 2; ++i) {
      Step s = base(Op::NcNormalize, "nc_normalize");
      s.cv = cv_desc(fl, max_disp);
      s.cv.eps = eps;
      s.a = f[i];
      s.out = alloc(fl.shape, DT::F32, "nc_normalized");
      s.count = fl.dim(0) * fl.dim(2) * fl.dim(3);
      n[i] = push(s);
    }
    Step s = base(Op::NcCorr, "nc_corr");
    s.cv = cv_desc(fl, max_disp);
    s.cv.eps = eps;
    s.a = n[0];
    s.b = n[1];
    s.out = alloc(out, fl.dt, "volume");
    s.count = out.numel();
    return push(s);
  }

  // cost [N, D, H, W] -> [N, 1, H, W] float32.
  TRef regression_weighted(const TRef& cost) {
    ops::regression_weighted_output_shape(cost.shape);
    Step s = base(Op::RegWeighted, "regression_weighted");
    s.rg = rg_desc(cost, 0);
    s.a = cost;
    s.out = alloc(Shape{cost.dim(0), 1, cost.dim(2), cost.dim(3)}, DT::F32, "disparity");
    s.count = cost.dim(0) * cost.dim(2) * cost.dim(3);
    return push(s);
  }
  TRef regression_topk(const TRef& cost, int k) {
    ops::TopkRegressionParams tp;
    tp.k = k;
    ops::regression_topk_output_shape(cost.shape, tp);
    ESM_REQUIRE(k <= dev::kTopkMaxK && cost.dim(1) <= dev::kTopkMaxD, ErrorCode::Unsupported,
                "cuda regression_topk: k ", k, " (max ", dev::kTopkMaxK, ") or D ", cost.dim(1), " (max ",
                dev::kTopkMaxD, ") too large");
    Step s = base(Op::RegTopk, "regression_topk");
    s.rg = rg_desc(cost, k);
    s.a = cost;
    const int64_t pix = cost.dim(0) * cost.dim(2) * cost.dim(3);
    // Sort scratch: D (value, index) pairs per pixel, 8 bytes each.
    s.aux = alloc(Shape{pix, cost.dim(1), 2}, DT::F32, "topk_scratch");
    s.out = alloc(Shape{cost.dim(0), 1, cost.dim(2), cost.dim(3)}, DT::F32, "disparity");
    s.count = pix;
    return push(s);
  }

 private:
  Step base(Op op, const std::string& name) {
    Step s;
    s.op = op;
    s.name = name;
    return s;
  }
  TRef push(Step& s) {
    const int idx = static_cast<int>(p_.steps.size());
    for (const TRef* r : {&s.a, &s.b, &s.res, &s.aux, &s.out})
      if (r->defined()) {
        BufferInfo& b = p_.bufs[static_cast<std::size_t>(r->buf)];
        ESM_CHECK(r->off + r->bytes() <= b.bytes);
        b.first = std::min(b.first, idx);
        b.last = std::max(b.last, idx);
      }
    p_.steps.push_back(s);
    return s.out;
  }
  static ConvParamsAny conv_any(const DConv& L) {
    ConvParamsAny a;
    a.kind = L.kind;
    for (int j = 0; j < 3; ++j)
      a.stride[j] = L.base.stride[j], a.pad[j] = L.base.pad[j], a.dil[j] = L.base.dil[j], a.outpad[j] = L.outpad[j];
    a.groups = L.base.groups;
    return a;
  }
  static void fill_spatial(dev::ConvDesc& d, const Shape& x, const Shape& y, int sp) {
    d.n = static_cast<int>(x[0]);
    for (int j = 0; j < 3; ++j) {
      const int k = j - (3 - sp);
      d.in[j] = k >= 0 ? static_cast<int>(x[2 + k]) : 1;
      d.out[j] = k >= 0 ? static_cast<int>(y[2 + k]) : 1;
    }
  }
  static dev::CostVolumeDesc cv_desc(const TRef& f, int64_t max_disp) {
    dev::CostVolumeDesc d;
    d.n = static_cast<int>(f.dim(0));
    d.c = static_cast<int>(f.dim(1));
    d.h = static_cast<int>(f.dim(2));
    d.w = static_cast<int>(f.dim(3));
    d.max_disp = static_cast<int>(max_disp);
    return d;
  }
  static dev::RegressionDesc rg_desc(const TRef& c, int k) {
    dev::RegressionDesc d;
    d.n = static_cast<int>(c.dim(0));
    d.d = static_cast<int>(c.dim(1));
    d.hw = c.dim(2) * c.dim(3);
    d.k = k;
    return d;
  }

  Plan& p_;
  DT act_;
};

}  // namespace plan
}  // namespace cuda
}  // namespace esm
