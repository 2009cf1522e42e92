// esm model: the weight store and ready-to-run layers (BatchNorm folded).
//
// Model code asks the WeightStore for a layer by its checkpoint names,
// e.g. conv_bn("stem_2.0.conv", "stem_2.0.bn", ...) for a BasicConv. At
// load time the BatchNorm is folded into the convolution and the
// activation becomes the convolution's fused epilogue, so running a layer
// is one op call.
//
// Forward passes take a RunContext: where activations come from (an Arena,
// so repeated runs at one resolution reuse memory) and where named stage
// outputs are recorded, and optionally a Profiler that times every
// ConvLayer::forward and each network stage. The op glue at the end of this file (concat, crop,
// resize, ...) allocates its outputs from the context.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/model/layers.h directly"
#endif

#include <initializer_list>
#include <map>
#include <memory>
#include <set>
#include <string>
#include <vector>

namespace esm {
namespace model {

// Float32 weights by checkpoint name (without the `module.` prefix).
class WeightStore {
 public:
  WeightStore() = default;
  explicit WeightStore(std::map<std::string, Tensor> tensors) : tensors_(std::move(tensors)) {}

  void set(const std::string& name, Tensor t) { tensors_[name] = std::move(t); }
  bool has(const std::string& name) const { return tensors_.count(name) != 0; }

  // The tensor `name`; throws Format naming it when absent. Records the use.
  const Tensor& get(const std::string& name) const {
    auto it = tensors_.find(name);
    ESM_REQUIRE(it != tensors_.end(), ErrorCode::Format, "weights: missing tensor '", name, "'");
    used_.insert(name);
    return it->second;
  }
  // `get` plus a shape check naming the tensor.
  const Tensor& get(const std::string& name, const Shape& expect) const {
    const Tensor& t = get(name);
    ESM_REQUIRE(t.shape() == expect, ErrorCode::ShapeMismatch, "weights: tensor '", name, "' has shape ",
                t.shape().str(), ", expected ", expect.str());
    return t;
  }

  const std::map<std::string, Tensor>& all() const { return tensors_; }
  // Names never asked for (after a model was built): unexpected tensors.
  std::vector<std::string> unused() const {
    std::vector<std::string> out;
    for (auto& kv : tensors_)
      if (!used_.count(kv.first) && !ends_with(kv.first, "num_batches_tracked")) out.push_back(kv.first);
    return out;
  }

  static bool ends_with(const std::string& s, const std::string& suffix) {
    return s.size() >= suffix.size() && s.compare(s.size() - suffix.size(), suffix.size(), suffix) == 0;
  }

 private:
  std::map<std::string, Tensor> tensors_;
  mutable std::set<std::string> used_;
};

// Where a forward pass takes its activation tensors from and where it
// records named stage outputs. With an arena, tensors are arena views that
// stay valid until the arena's next reset(); recorded stages are deep copies.
struct RunContext {
  Arena* arena = nullptr;                         // null: plain allocations
  std::map<std::string, Tensor>* stages = nullptr;  // null: stages not kept
  Profiler* profiler = nullptr;                   // null: nothing timed
  // A second arena for the right image's feature branch, which then runs
  // on its own thread beside the left one (model/esmstereo.h, "pair");
  // null: the branches run one after the other.
  Arena* pair_arena = nullptr;

  Tensor alloc(const Shape& s) const { return arena ? arena->alloc(s) : Tensor::zeros(s); }
  // Contents unspecified (Arena::alloc_uninit): only for outputs the op overwrites completely.
  Tensor alloc_uninit(const Shape& s) const { return arena ? arena->alloc_uninit(s) : Tensor::zeros(s); }
  bool keeping() const { return stages != nullptr; }
  void keep(const std::string& name, const Tensor& t) const {
    if (stages) (*stages)[name] = t.clone();
  }
};

enum class ConvKind : uint8_t { Conv2d, ConvTranspose2d, Conv3d, ConvTranspose3d };

// Geometry of a convolution, for every kind (3D fields ignored in 2D).
struct ConvGeometry {
  int64_t kernel = 3;  // cubic/square kernels only (all ESMStereo layers)
  int64_t stride = 1;
  int64_t padding = 0;
  int64_t groups = 1;
  int64_t dilation = 1;
};

// One convolution with folded BatchNorm, bias and fused activation.
struct ConvLayer {
  std::string name;  // checkpoint name of the conv, for errors and profiles
  ConvKind kind = ConvKind::Conv2d;
  ConvGeometry geom;
  Tensor weight;  // PyTorch layout of `kind`
  Tensor bias;    // [Cout]; always defined after folding (zeros when none)
  Activation act = Activation::None;

  int64_t out_channels() const {
    const bool tr = kind == ConvKind::ConvTranspose2d || kind == ConvKind::ConvTranspose3d;
    return tr ? weight.dim(1) * geom.groups : weight.dim(0);
  }

  // The weights in bf16, packed for the bf16 kernels (ops/simd/bf16_conv.h)
  // on the first run of this conv on one of them, then reused; copies of the
  // layer share them. Not made while the precision is FP32, nor for a conv
  // that stays float32 under BF16 (ops::bf16_kernel_for).
  ops::Bf16WeightCache bf16_cache;

  // y = act(conv(x) + bias), y preallocated with the output shape. Under
  // ops::Precision::BF16 the dense convs run in bfloat16 (ops/dispatch.h).
  void run(const Tensor& x, Tensor& y) const {
    switch (kind) {
      case ConvKind::Conv2d: ops::detail::conv2d_dispatch(x, weight, &bias, y, p2(), &bf16_cache); break;
      case ConvKind::ConvTranspose2d: ops::conv_transpose2d(x, weight, &bias, y, pt2()); break;
      case ConvKind::Conv3d: ops::detail::conv3d_dispatch(x, weight, &bias, y, p3(), &bf16_cache); break;
      case ConvKind::ConvTranspose3d: ops::conv_transpose3d(x, weight, &bias, y, pt3()); break;
    }
  }
  Shape output_shape(const Shape& x) const {
    switch (kind) {
      case ConvKind::Conv2d: return ops::conv2d_output_shape(x, weight.shape(), p2());
      case ConvKind::ConvTranspose2d: return ops::conv_transpose2d_output_shape(x, weight.shape(), pt2());
      case ConvKind::Conv3d: return ops::conv3d_output_shape(x, weight.shape(), p3());
      case ConvKind::ConvTranspose3d: return ops::conv_transpose3d_output_shape(x, weight.shape(), pt3());
    }
    return x;
  }
  // y = act(conv(x) + bias), y taken from the context.
  Tensor forward(const Tensor& x, const RunContext& ctx) const {
    Tensor y = ctx.alloc_uninit(output_shape(x.shape()));  // every conv path writes all of y
    Profiler::Scope timer(ctx.profiler, name, false, ctx.profiler ? macs(x.shape()) : 0);
    run(x, y);
    return y;
  }
  Tensor operator()(const Tensor& x) const {
    Tensor y = Tensor::zeros(output_shape(x.shape()));
    run(x, y);
    return y;
  }
  // Multiply-accumulate count for an input of shape x (for profiles/benchmarks).
  int64_t macs(const Shape& x) const {
    const Shape y = output_shape(x);
    int64_t k = 1;
    for (int i = 2; i < weight.rank(); ++i) k *= weight.dim(i);
    const bool tr = kind == ConvKind::ConvTranspose2d || kind == ConvKind::ConvTranspose3d;
    if (tr) return x.numel() / x[0] * x[0] * weight.dim(1) * k;  // every input pixel scatters Cout/g*k
    return y.numel() * weight.dim(1) * k;
  }

  ops::Conv2dParams p2() const {
    ops::Conv2dParams p;
    p.stride_h = p.stride_w = geom.stride;
    p.pad_h = p.pad_w = geom.padding;
    p.dilation_h = p.dilation_w = geom.dilation;
    p.groups = geom.groups;
    p.act = act;
    return p;
  }
  ops::ConvTranspose2dParams pt2() const {
    ops::ConvTranspose2dParams p;
    p.stride_h = p.stride_w = geom.stride;
    p.pad_h = p.pad_w = geom.padding;
    p.dilation_h = p.dilation_w = geom.dilation;
    p.groups = geom.groups;
    p.act = act;
    return p;
  }
  ops::Conv3dParams p3() const {
    ops::Conv3dParams p;
    p.stride_d = p.stride_h = p.stride_w = geom.stride;
    p.pad_d = p.pad_h = p.pad_w = geom.padding;
    p.dilation_d = p.dilation_h = p.dilation_w = geom.dilation;
    p.groups = geom.groups;
    p.act = act;
    return p;
  }
  ops::ConvTranspose3dParams pt3() const {
    ops::ConvTranspose3dParams p;
    p.stride_d = p.stride_h = p.stride_w = geom.stride;
    p.pad_d = p.pad_h = p.pad_w = geom.padding;
    p.dilation_d = p.dilation_h = p.dilation_w = geom.dilation;
    p.groups = geom.groups;
    p.act = act;
    return p;
  }
};

// Builds a ConvLayer from checkpoint tensors:
//   conv_name + ".weight" (and ".bias" when has_bias),
//   bn_name + ".{weight,bias,running_mean,running_var}" when bn_name is not empty.
// The BatchNorm (eps 1e-5) is folded into the weights; `act` is fused.
inline ConvLayer make_conv(const WeightStore& ws, ConvKind kind, const std::string& conv_name,
                           const std::string& bn_name, const ConvGeometry& geom, Activation act,
                           bool has_bias = false) {
  ConvLayer L;
  L.name = conv_name;
  L.kind = kind;
  L.geom = geom;
  L.act = act;
  const Tensor& w = ws.get(conv_name + ".weight");
  const int want_rank = (kind == ConvKind::Conv2d || kind == ConvKind::ConvTranspose2d) ? 4 : 5;
  ESM_REQUIRE(w.rank() == want_rank, ErrorCode::ShapeMismatch, "weights: '", conv_name, ".weight' has shape ",
              w.shape().str(), ", expected rank ", want_rank);
  for (int i = 2; i < w.rank(); ++i)
    ESM_REQUIRE(w.dim(i) == geom.kernel, ErrorCode::ShapeMismatch, "weights: '", conv_name, ".weight' has shape ",
                w.shape().str(), ", expected kernel ", geom.kernel);
  const bool transposed = kind == ConvKind::ConvTranspose2d || kind == ConvKind::ConvTranspose3d;
  const int64_t cout = transposed ? w.dim(1) * geom.groups : w.dim(0);
  const Tensor* b = nullptr;
  if (has_bias) b = &ws.get(conv_name + ".bias", Shape{cout});
  if (!bn_name.empty()) {
    const Shape c{cout};
    ops::FoldedConv f = ops::fold_batchnorm(w, b, ws.get(bn_name + ".weight", c), ws.get(bn_name + ".bias", c),
                                            ws.get(bn_name + ".running_mean", c),
                                            ws.get(bn_name + ".running_var", c), 1e-5f, transposed);
    L.weight = f.weight;
    L.bias = f.bias;
  } else {
    L.weight = w.contiguous();
    L.bias = b ? b->contiguous() : Tensor::zeros({cout});
  }
  return L;
}

// A Sequential of BasicConvs / plain convs run one after another.
struct ConvSeq {
  std::vector<ConvLayer> layers;
  // x by value: a caller that moves its input in lets it die after the first layer.
  Tensor forward(Tensor x, const RunContext& ctx) const {
    ESM_CHECK(!layers.empty());
    Tensor y = layers[0].forward(x, ctx);
    x = Tensor();
    for (std::size_t i = 1; i < layers.size(); ++i) y = layers[i].forward(y, ctx);
    return y;
  }
  int64_t macs(Shape s) const {
    int64_t m = 0;
    for (auto& l : layers) {
      m += l.macs(s);
      s = l.output_shape(s);
    }
    return m;
  }
  Shape output_shape(Shape s) const {
    for (auto& l : layers) s = l.output_shape(s);
    return s;
  }
};

// b(a(x)) for a 3x3 stride-1 conv a and a 1x1 conv b (ESM's dm*.2, dm*.3),
// in one fused call where ops::conv3x3_conv1x1_fusable allows it (the same
// bits as the two convs one after the other, ops/conv_pair.h); profiled as
// `fused_name`.
inline Tensor conv3x3_conv1x1_forward(const ConvLayer& a, const ConvLayer& b, const std::string& fused_name,
                                      const Tensor& x, const RunContext& ctx) {
  const bool two_d = a.kind == ConvKind::Conv2d && b.kind == ConvKind::Conv2d;
  if (!two_d || !ops::conv3x3_conv1x1_fusable(x.shape(), a.weight.shape(), a.p2(), b.weight.shape(), b.p2()))
    return b.forward(a.forward(x, ctx), ctx);
  const Shape ys = a.output_shape(x.shape());
  Tensor z = ctx.alloc_uninit(b.output_shape(ys));  // the fused kernel writes all of z
  Profiler::Scope timer(ctx.profiler, fused_name, false, ctx.profiler ? a.macs(x.shape()) + b.macs(ys) : 0);
  ops::fused_conv3x3_conv1x1(x, a.weight, &a.bias, a.p2(), b.weight, &b.bias, b.p2(), z);
  return z;
}

// A BasicConv of the reference: conv (no bias) -> BN -> GELU, names
// `prefix.conv` and `prefix.bn`; `bn`/`gelu` switch them off as the reference's flags do.
inline ConvLayer basic_conv(const WeightStore& ws, const std::string& prefix, ConvKind kind, const ConvGeometry& g,
                            bool bn = true, bool gelu = true) {
  return make_conv(ws, kind, prefix + ".conv", bn ? prefix + ".bn" : "", g,
                   gelu ? Activation::GELU : Activation::None, false);
}

// ---------------------------------------------------------------------------
// Op glue for model code: each helper takes its output from the context and
// calls the op's dispatch entry point.

// torch.cat(xs[0..n), dim=1) for rank-4 or rank-5 tensors. Allocates
// nothing but its output.
inline Tensor cat_channels(const Tensor* xs, std::size_t n, const RunContext& ctx) {
  ESM_CHECK(n > 0);
  Shape s = xs[0].shape();
  int64_t c = 0;
  for (std::size_t j = 0; j < n; ++j) {
    const Tensor& x = xs[j];
    ESM_REQUIRE(x.rank() == s.rank(), ErrorCode::ShapeMismatch, "concat: ", x.shape().str(), " vs ", s.str());
    for (int i = 0; i < s.rank(); ++i)
      ESM_REQUIRE(i == 1 || x.dim(i) == s[i], ErrorCode::ShapeMismatch, "concat along channels of ",
                  x.shape().str(), " and ", s.str());
    c += x.dim(1);
  }
  s[1] = c;
  Tensor y = ctx.alloc_uninit(s);
  ops::ConcatParams p;
  p.dim = 1;
  ops::concat(xs, n, y, p);
  return y;
}
// cat_channels({a, b}, ctx): an initializer list.
inline Tensor cat_channels(std::initializer_list<Tensor> xs, const RunContext& ctx) {
  return cat_channels(xs.begin(), xs.size(), ctx);
}

// Whether the 1x1 conv `pw` runs on cat(parts) without making it
// (ops/conv_cat.h): stride 1, no padding, groups 1, and the dispatcher's
// rule (ops::conv1x1_of_cat_fusable).
inline bool conv_of_cat_fusable(const ConvLayer& pw, const Tensor* parts, std::size_t n) {
  const bool one = (pw.kind == ConvKind::Conv2d || pw.kind == ConvKind::Conv3d) && pw.geom.kernel == 1 &&
                   pw.geom.stride == 1 && pw.geom.padding == 0 && pw.geom.groups == 1;
  return one && ops::conv1x1_of_cat_fusable(parts, n, pw.weight.shape());
}

// pw(cat(parts[0..n), dim=1)) for the 1x1 conv pw: on the parts where
// conv_of_cat_fusable says so (the same bits), else on the made
// concatenation. The parts are released (reset) as soon as they are read:
// after the conv on the parts, or once the concatenation is made.
inline Tensor conv_of_cat_forward(const ConvLayer& pw, Tensor* parts, std::size_t n, const RunContext& ctx) {
  auto release = [&] {
    for (std::size_t i = 0; i < n; ++i) parts[i] = Tensor();
  };
  if (!conv_of_cat_fusable(pw, parts, n)) {
    Tensor cat = cat_channels(parts, n, ctx);
    release();
    return pw.forward(cat, ctx);
  }
  Shape s = parts[0].shape();
  s[1] = 0;
  for (std::size_t i = 0; i < n; ++i) s[1] += parts[i].dim(1);
  Tensor y = ctx.alloc_uninit(pw.output_shape(s));  // the op writes all of y
  {
    Profiler::Scope timer(ctx.profiler, pw.name, false, ctx.profiler ? pw.macs(s) : 0);
    ops::ConvOfCatParams p;
    p.act = pw.act;
    ops::conv1x1_of_cat(parts, n, pw.weight, &pw.bias, y, p);
  }
  release();
  return y;
}

// seq(cat(parts)) for a sequence whose first layer is a 1x1 conv; the parts
// are released as conv_of_cat_forward does, before the later layers run.
inline Tensor seq_of_cat_forward(const ConvSeq& seq, Tensor* parts, std::size_t n, const RunContext& ctx) {
  ESM_CHECK(!seq.layers.empty());
  Tensor y = conv_of_cat_forward(seq.layers[0], parts, n, ctx);
  for (std::size_t i = 1; i < seq.layers.size(); ++i) y = seq.layers[i].forward(y, ctx);
  return y;
}

// x[..., 0:extent] (a window at the origin, as the reference's slicing).
inline Tensor crop_origin(const Tensor& x, const Shape& extent, const RunContext& ctx) {
  if (extent == x.shape()) return x;
  Tensor y = ctx.alloc_uninit(extent);
  ops::CropParams p;  // start empty: the origin (no allocation)
  ops::crop(x, y, p);
  return y;
}

// F.interpolate(x, size=(h, w), mode).
inline Tensor resize_to(const Tensor& x, int64_t h, int64_t w, ops::ResizeMode mode, const RunContext& ctx) {
  Tensor y = ctx.alloc_uninit(Shape{x.dim(0), x.dim(1), h, w});
  ops::ResizeParams p;
  p.out_h = h;
  p.out_w = w;
  p.mode = mode;
  ops::resize(x, y, p);
  return y;
}

// F.interpolate(x, scale_factor=s, mode='bilinear', align_corners=False).
inline Tensor upsample_bilinear(const Tensor& x, int64_t s, const RunContext& ctx) {
  Tensor y = ctx.alloc_uninit(Shape{x.dim(0), x.dim(1), x.dim(2) * s, x.dim(3) * s});
  ops::resize_scale(x, y, static_cast<float>(s));
  return y;
}

// y += x (same shape).
inline void add_into(Tensor& y, const Tensor& x) { ops::add_inplace(y, x); }

// a * b with broadcasting of b (same rank, size-1 dims broadcast).
inline Tensor mul_broadcast(const Tensor& a, const Tensor& b, const RunContext& ctx) {
  Tensor y = ctx.alloc_uninit(a.shape());
  ops::binary(a, b, y, ops::BinaryOp::Mul);
  return y;
}

// Per-pixel LayerNorm over channels (weight only, biased variance, eps 1e-5).
inline Tensor layernorm_channels(const Tensor& x, const Tensor& w, const RunContext& ctx) {
  Tensor y = ctx.alloc_uninit(x.shape());
  ops::LayerNormParams p;
  p.eps = 1e-5f;
  ops::layernorm_channels(x, w, y, p);
  return y;
}

// nn.PixelShuffle(r) followed by `act`.
inline Tensor pixel_shuffle(const Tensor& x, int64_t r, Activation act, const RunContext& ctx) {
  ESM_REQUIRE(x.rank() == 4 && x.dim(1) % (r * r) == 0, ErrorCode::ShapeMismatch, "pixel shuffle by ", r, " of ",
              x.shape().str());
  Tensor y = ctx.alloc_uninit(Shape{x.dim(0), x.dim(1) / (r * r), x.dim(2) * r, x.dim(3) * r});
  ops::PixelShuffleParams p;
  p.upscale = static_cast<int>(r);
  p.act = act;
  ops::pixel_shuffle(x, y, p);
  return y;
}

// rearrange 'b (g d) h w -> b (d g) h w'.
inline Tensor channel_shuffle(const Tensor& x, int64_t groups, const RunContext& ctx) {
  Tensor y = ctx.alloc_uninit(x.shape());
  ops::ChannelShuffleParams p;
  p.groups = static_cast<int>(groups);
  ops::channel_shuffle(x, y, p);
  return y;
}

// Channels [c0, c1) of a batch-1 tensor: a contiguous view, no copy.
inline Tensor channel_range(const Tensor& x, int64_t c0, int64_t c1) {
  ESM_REQUIRE(x.dim(0) == 1, ErrorCode::InvalidArgument, "channel_range needs batch 1, got ", x.shape().str());
  return x.slice(1, c0, c1);
}

}  // namespace model
}  // namespace esm
