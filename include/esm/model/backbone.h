// esm model: the ESMStereo feature extractors (timm 1.0.11 backbones).
//
// The reference's `Feature` module keeps timm's `conv_stem` and `bn1` (a
// BatchNorm with the model's activation inside) and adds its own ReLU6:
//
//   stem   = ReLU6(act(BN(conv3x3 s2(x))))            3 -> 32 channels, 1/2
//   block0 = timm stage 0      -> feature 0 (1/2)
//   block1 = timm stage 1      -> feature 1 (1/4)
//   block2 = timm stage 2      -> feature 2 (1/8)
//   block3 = timm stages 3, 4  -> feature 3 (1/16)
//   block4 = timm stage 5      -> feature 4 (1/32)   (timm stage 6 is unused)
//
// act is ReLU6 for mobilenetv2_100 (variant S) and SiLU for efficientnet_b2
// (variants M and L). Each timm block is one row of the tables below:
//
//   DepthwiseSeparable: dw kxk (stride s) -> BN+act -> [SE] -> pw 1x1 -> BN
//   InvertedResidual:   pw 1x1 (in->mid) -> BN+act -> dw kxk (stride s) ->
//                       BN+act -> [SE] -> pwl 1x1 (mid->out) -> BN
//   SE (on C channels): x * sigmoid(conv1x1(SiLU(conv1x1(mean_hw(x)))))
//                       with biases; reduce width = block input channels/4
//   residual add when stride == 1 and in == out.
//
// Padding is k // 2 everywhere. Every BatchNorm is folded into its conv at
// build time (make_conv), and the activation is the conv's fused epilogue.
//
// Checkpoint names: `feature.conv_stem.weight`, `feature.bn1.*`, and for a
// block `feature.block<G>.<S>.<B>.<layer>`: G the reference's Sequential
// (0..4), S the timm stage inside it (0, or 1 for stage 4 in block3), B the
// block inside the stage.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/model/backbone.h directly"
#endif

#include <algorithm>
#include <cstdint>
#include <map>
#include <string>
#include <utility>
#include <vector>

namespace esm {
namespace model {

enum class BackboneKind { MobileNetV2_100, EfficientNet_B2 };

inline const char* backbone_name(BackboneKind k) {
  return k == BackboneKind::MobileNetV2_100 ? "mobilenetv2_100" : "efficientnet_b2";
}

enum class BlockType : uint8_t { DepthwiseSeparable, InvertedResidual };

// One timm block. For DepthwiseSeparable blocks mid == in (no expansion).
struct BlockRow {
  int stage;      // timm stage 0..5
  int index;      // block within the stage
  BlockType type;
  int kernel;     // depthwise kernel (square)
  int stride;     // depthwise stride
  int in, mid, out;
  int se_reduce;  // SE reduce width, 0 = no SE
};

namespace detail {
constexpr BlockType kBbDS = BlockType::DepthwiseSeparable;
constexpr BlockType kBbIR = BlockType::InvertedResidual;
}  // namespace detail

// mobilenetv2_100: ReLU6 everywhere, no SE.
inline const std::vector<BlockRow>& mobilenetv2_100_blocks() {
  using detail::kBbDS;
  using detail::kBbIR;
  static const std::vector<BlockRow> rows = {
      // stage idx type  k  s   in  mid  out  se
      {0, 0, kBbDS, 3, 1, 32, 32, 16, 0},
      {1, 0, kBbIR, 3, 2, 16, 96, 24, 0},
      {1, 1, kBbIR, 3, 1, 24, 144, 24, 0},
      {2, 0, kBbIR, 3, 2, 24, 144, 32, 0},
      {2, 1, kBbIR, 3, 1, 32, 192, 32, 0},
      {2, 2, kBbIR, 3, 1, 32, 192, 32, 0},
      {3, 0, kBbIR, 3, 2, 32, 192, 64, 0},
      {3, 1, kBbIR, 3, 1, 64, 384, 64, 0},
      {3, 2, kBbIR, 3, 1, 64, 384, 64, 0},
      {3, 3, kBbIR, 3, 1, 64, 384, 64, 0},
      {4, 0, kBbIR, 3, 1, 64, 384, 96, 0},
      {4, 1, kBbIR, 3, 1, 96, 576, 96, 0},
      {4, 2, kBbIR, 3, 1, 96, 576, 96, 0},
      {5, 0, kBbIR, 3, 2, 96, 576, 160, 0},
      {5, 1, kBbIR, 3, 1, 160, 960, 160, 0},
      {5, 2, kBbIR, 3, 1, 160, 960, 160, 0},
  };
  return rows;
}

// efficientnet_b2: SiLU everywhere, SE in every block.
inline const std::vector<BlockRow>& efficientnet_b2_blocks() {
  using detail::kBbDS;
  using detail::kBbIR;
  static const std::vector<BlockRow> rows = {
      // stage idx type  k  s   in  mid   out  se
      {0, 0, kBbDS, 3, 1, 32, 32, 16, 8},
      {0, 1, kBbDS, 3, 1, 16, 16, 16, 4},
      {1, 0, kBbIR, 3, 2, 16, 96, 24, 4},
      {1, 1, kBbIR, 3, 1, 24, 144, 24, 6},
      {1, 2, kBbIR, 3, 1, 24, 144, 24, 6},
      {2, 0, kBbIR, 5, 2, 24, 144, 48, 6},
      {2, 1, kBbIR, 5, 1, 48, 288, 48, 12},
      {2, 2, kBbIR, 5, 1, 48, 288, 48, 12},
      {3, 0, kBbIR, 3, 2, 48, 288, 88, 12},
      {3, 1, kBbIR, 3, 1, 88, 528, 88, 22},
      {3, 2, kBbIR, 3, 1, 88, 528, 88, 22},
      {3, 3, kBbIR, 3, 1, 88, 528, 88, 22},
      {4, 0, kBbIR, 5, 1, 88, 528, 120, 22},
      {4, 1, kBbIR, 5, 1, 120, 720, 120, 30},
      {4, 2, kBbIR, 5, 1, 120, 720, 120, 30},
      {4, 3, kBbIR, 5, 1, 120, 720, 120, 30},
      {5, 0, kBbIR, 5, 2, 120, 720, 208, 30},
      {5, 1, kBbIR, 5, 1, 208, 1248, 208, 52},
      {5, 2, kBbIR, 5, 1, 208, 1248, 208, 52},
      {5, 3, kBbIR, 5, 1, 208, 1248, 208, 52},
      {5, 4, kBbIR, 5, 1, 208, 1248, 208, 52},
  };
  return rows;
}

inline const std::vector<BlockRow>& backbone_blocks(BackboneKind k) {
  return k == BackboneKind::MobileNetV2_100 ? mobilenetv2_100_blocks() : efficientnet_b2_blocks();
}

// The activation inside every BatchNormAct of the model (stem and blocks).
inline Activation backbone_activation(BackboneKind k) {
  return k == BackboneKind::MobileNetV2_100 ? Activation::ReLU6 : Activation::SiLU;
}

constexpr int kBackboneStemChannels = 32;
constexpr int kBackboneStages = 6;    // timm stages 0..5
constexpr int kBackboneFeatures = 5;  // outputs at 1/2 .. 1/32

// Channels of the five features: [16,24,32,96,160] or [16,24,48,120,208].
inline std::vector<int64_t> backbone_feature_channels(BackboneKind k) {
  if (k == BackboneKind::MobileNetV2_100) return {16, 24, 32, 96, 160};
  return {16, 24, 48, 120, 208};
}

// The timm stage whose output is feature f (block3 holds stages 3 and 4).
inline int backbone_feature_stage(int f) {
  static const int stage[kBackboneFeatures] = {0, 1, 2, 4, 5};
  ESM_REQUIRE(f >= 0 && f < kBackboneFeatures, ErrorCode::InvalidArgument, "backbone feature index ", f,
              " out of range 0..4");
  return stage[f];
}

// Checkpoint prefix of a block: "feature.block<G>.<S>.<B>".
inline std::string backbone_block_prefix(const BlockRow& r) {
  static const int group[kBackboneStages] = {0, 1, 2, 3, 3, 4};
  static const int sub[kBackboneStages] = {0, 0, 0, 0, 1, 0};
  ESM_CHECK(r.stage >= 0 && r.stage < kBackboneStages);
  return "feature.block" + std::to_string(group[r.stage]) + "." + std::to_string(sub[r.stage]) + "." +
         std::to_string(r.index);
}

inline bool backbone_block_has_skip(const BlockRow& r) { return r.stride == 1 && r.in == r.out; }

namespace detail {
inline void backbone_bn_specs(std::vector<TensorSpec>& out, const std::string& bn, int64_t c) {
  out.push_back({bn + ".weight", Shape{c}});
  out.push_back({bn + ".bias", Shape{c}});
  out.push_back({bn + ".running_mean", Shape{c}});
  out.push_back({bn + ".running_var", Shape{c}});
}
inline void backbone_se_specs(std::vector<TensorSpec>& out, const std::string& se, int64_t c, int64_t r) {
  out.push_back({se + ".conv_reduce.weight", Shape{r, c, 1, 1}});
  out.push_back({se + ".conv_reduce.bias", Shape{r}});
  out.push_back({se + ".conv_expand.weight", Shape{c, r, 1, 1}});
  out.push_back({se + ".conv_expand.bias", Shape{c}});
}
}  // namespace detail

// Every float32 state-dict entry of the backbone, in state-dict order, names
// prefixed "feature.". The checkpoint also holds one `num_batches_tracked`
// (an int64 scalar, unused) after each BatchNorm's running_var; they are
// not listed.
inline std::vector<TensorSpec> backbone_param_specs(BackboneKind k) {
  std::vector<TensorSpec> out;
  out.push_back({"feature.conv_stem.weight", Shape{kBackboneStemChannels, 3, 3, 3}});
  detail::backbone_bn_specs(out, "feature.bn1", kBackboneStemChannels);
  for (const BlockRow& r : backbone_blocks(k)) {
    const std::string p = backbone_block_prefix(r);
    if (r.type == BlockType::DepthwiseSeparable) {
      out.push_back({p + ".conv_dw.weight", Shape{r.in, 1, r.kernel, r.kernel}});
      detail::backbone_bn_specs(out, p + ".bn1", r.in);
      if (r.se_reduce) detail::backbone_se_specs(out, p + ".se", r.in, r.se_reduce);
      out.push_back({p + ".conv_pw.weight", Shape{r.out, r.in, 1, 1}});
      detail::backbone_bn_specs(out, p + ".bn2", r.out);
    } else {
      out.push_back({p + ".conv_pw.weight", Shape{r.mid, r.in, 1, 1}});
      detail::backbone_bn_specs(out, p + ".bn1", r.mid);
      out.push_back({p + ".conv_dw.weight", Shape{r.mid, 1, r.kernel, r.kernel}});
      detail::backbone_bn_specs(out, p + ".bn2", r.mid);
      if (r.se_reduce) detail::backbone_se_specs(out, p + ".se", r.mid, r.se_reduce);
      out.push_back({p + ".conv_pwl.weight", Shape{r.out, r.mid, 1, 1}});
      detail::backbone_bn_specs(out, p + ".bn3", r.out);
    }
  }
  return out;
}

// The synthetic weights (docs/synthetic-weights.md) of every entry above.
inline std::map<std::string, Tensor> backbone_synthetic_weights(BackboneKind k, uint64_t seed) {
  std::vector<std::pair<std::string, std::vector<int64_t>>> pairs;
  for (const TensorSpec& s : backbone_param_specs(k)) pairs.emplace_back(s.name, s.shape.to_vector());
  return synthetic_weights(pairs, seed);
}

// A backbone ready to run: BatchNorms folded, activations fused.
//
// With ctx.stages set, forward() records "feature.stem" and
// "feature.stage0" .. "feature.stage5" (timm stage outputs).
class Backbone {
 public:
  Backbone() = default;

  // Reads `feature.*` from `ws`; every shape is checked against the tables.
  Backbone(const WeightStore& ws, BackboneKind kind) : kind_(kind) {
    const Activation act = backbone_activation(kind);
    ConvGeometry g;
    g.kernel = 3;
    g.stride = 2;
    g.padding = 1;
    stem_ = make_conv(ws, ConvKind::Conv2d, "feature.conv_stem", "feature.bn1", g, act);
    check_shape(stem_, {kBackboneStemChannels, 3, 3, 3});
    int64_t prev_out = kBackboneStemChannels;
    for (const BlockRow& r : backbone_blocks(kind)) {
      ESM_CHECK(r.in == prev_out);
      prev_out = r.out;
      blocks_.push_back(make_block(ws, r, act));
    }
  }

  BackboneKind kind() const { return kind_; }
  const std::vector<BlockRow>& rows() const { return backbone_blocks(kind_); }
  bool built() const { return !blocks_.empty(); }

  // ReLU6(act(BN(conv_stem(x)))): x [N,3,H,W] -> [N,32,(H+1)/2,(W+1)/2].
  Tensor stem(const Tensor& x, const RunContext& ctx = RunContext()) const {
    require_built();
    ESM_REQUIRE(x.rank() == 4 && x.dim(1) == 3, ErrorCode::ShapeMismatch,
                "backbone: input must be [N, 3, H, W], got ", x.shape().str());
    Tensor y = stem_.forward(x.contiguous(), ctx);
    // The reference's extra ReLU6. For mobilenetv2 the fused activation is
    // already ReLU6, and ReLU6(ReLU6(v)) == ReLU6(v) exactly.
    if (stem_.act != Activation::ReLU6) ops::activation_ref(y, y, Activation::ReLU6);  // in place
    return y;
  }

  // One timm stage (0..5) on its input (the stem output or the previous stage's).
  // x by value: a caller that moves its input in lets it die after the first block.
  Tensor stage(int s, Tensor x, const RunContext& ctx = RunContext()) const {
    require_built();
    ESM_REQUIRE(s >= 0 && s < kBackboneStages, ErrorCode::InvalidArgument, "backbone stage ", s,
                " out of range 0..5");
    Tensor h = x.contiguous();
    x = Tensor();
    for (const Block& b : blocks_)
      if (b.row.stage == s) h = run_block(b, std::move(h), ctx);
    return h;
  }

  // The five features at 1/2, 1/4, 1/8, 1/16, 1/32 of x ([N,3,H,W],
  // ImageNet-normalised); channels as backbone_feature_channels().
  std::vector<Tensor> forward(const Tensor& x, const RunContext& ctx = RunContext()) const {
    std::vector<Tensor> feats;
    forward(x, ctx, feats);
    return feats;
  }
  // The same into `feats` (cleared first; a reused vector allocates nothing).
  // x by value: a caller that moves its input in lets it die after the stem conv.
  void forward(Tensor x, const RunContext& ctx, std::vector<Tensor>& feats) const {
    feats.clear();
    Tensor h = stem(x, ctx);
    x = Tensor();
    ctx.keep("feature.stem", h);
    for (int s = 0; s < kBackboneStages; ++s) {
      h = stage(s, std::move(h), ctx);
      ctx.keep("feature.stage" + std::to_string(s), h);
      if (s != 3) feats.push_back(h);  // stage 3 feeds stage 4 inside block3
    }
  }

  // Multiply-accumulates of forward() on an input of shape x (convs and SE).
  int64_t macs(const Shape& x) const {
    require_built();
    int64_t m = stem_.macs(x);
    Shape s = stem_.output_shape(x);
    for (const Block& b : blocks_) {
      m += b.conv_a.macs(s);
      s = b.conv_a.output_shape(s);
      if (b.row.type == BlockType::InvertedResidual) {
        m += b.conv_b.macs(s);
        s = b.conv_b.output_shape(s);
      }
      if (b.has_se) m += s[0] * 2 * b.row.mid * b.row.se_reduce;
      const ConvLayer& last = b.row.type == BlockType::InvertedResidual ? b.conv_c : b.conv_b;
      m += last.macs(s);
      s = last.output_shape(s);
    }
    return m;
  }

 private:
  struct Block {
    BlockRow row;
    ConvLayer conv_a;  // DS: conv_dw; IR: conv_pw (expansion)
    ConvLayer conv_b;  // DS: conv_pw; IR: conv_dw
    ConvLayer conv_c;  // IR only: conv_pwl (projection)
    bool has_se = false;
    std::string fused_name_pw_dw, fused_name_all, fused_name_dw_pw;  // profile names of the fused forms
    Tensor se_w_reduce, se_b_reduce, se_w_expand, se_b_expand;
  };

  void require_built() const {
    ESM_REQUIRE(built(), ErrorCode::InvalidArgument, "backbone: used before being built from weights");
  }

  static void check_shape(const ConvLayer& L, const std::vector<int64_t>& want) {
    ESM_REQUIRE(L.weight.shape() == Shape(want), ErrorCode::ShapeMismatch, "weights: '", L.name,
                ".weight' has shape ", L.weight.shape().str(), ", expected ", Shape(want).str());
  }

  static Block make_block(const WeightStore& ws, const BlockRow& r, Activation act) {
    const std::string p = backbone_block_prefix(r);
    Block b;
    b.row = r;
    ConvGeometry pw;  // 1x1, stride 1, no padding
    pw.kernel = 1;
    pw.padding = 0;
    ConvGeometry dw;  // depthwise kxk, padding k // 2
    dw.kernel = r.kernel;
    dw.stride = r.stride;
    dw.padding = r.kernel / 2;
    dw.groups = r.mid;
    if (r.type == BlockType::DepthwiseSeparable) {
      b.conv_a = make_conv(ws, ConvKind::Conv2d, p + ".conv_dw", p + ".bn1", dw, act);
      check_shape(b.conv_a, {r.in, 1, r.kernel, r.kernel});
      b.conv_b = make_conv(ws, ConvKind::Conv2d, p + ".conv_pw", p + ".bn2", pw, Activation::None);
      check_shape(b.conv_b, {r.out, r.in, 1, 1});
    } else {
      b.conv_a = make_conv(ws, ConvKind::Conv2d, p + ".conv_pw", p + ".bn1", pw, act);
      check_shape(b.conv_a, {r.mid, r.in, 1, 1});
      b.conv_b = make_conv(ws, ConvKind::Conv2d, p + ".conv_dw", p + ".bn2", dw, act);
      check_shape(b.conv_b, {r.mid, 1, r.kernel, r.kernel});
      b.conv_c = make_conv(ws, ConvKind::Conv2d, p + ".conv_pwl", p + ".bn3", pw, Activation::None);
      check_shape(b.conv_c, {r.out, r.mid, 1, 1});
    }
    b.fused_name_pw_dw = p + ".fused(conv_pw+conv_dw)";
    b.fused_name_all = p + ".fused(conv_pw+conv_dw+conv_pwl)";
    b.fused_name_dw_pw = p + ".fused(conv_dw+conv_pw)";
    if (r.se_reduce) {
      const int64_t c = r.mid, red = r.se_reduce;
      b.has_se = true;
      b.se_w_reduce = ws.get(p + ".se.conv_reduce.weight", Shape{red, c, 1, 1}).contiguous();
      b.se_b_reduce = ws.get(p + ".se.conv_reduce.bias", Shape{red}).contiguous();
      b.se_w_expand = ws.get(p + ".se.conv_expand.weight", Shape{c, red, 1, 1}).contiguous();
      b.se_b_expand = ws.get(p + ".se.conv_expand.bias", Shape{c}).contiguous();
    }
    return b;
  }

  // An IR block's expanded tensor (pw output) above this many floats (8 MiB)
  // is never made whole: pw and dw run on equal chunks of the expanded
  // channels (dw is per channel), each chunk's dw output written straight
  // into its channels of the dw output. Same arithmetic per element.
  static constexpr int64_t kExpandChunkFloats = int64_t(2) << 20;

  // dw(pw(x)) of an IR block: [1, in, H, W] -> [1, mid, H/s, W/s].
  static Tensor expand_depthwise(const Block& b, const Tensor& x, const RunContext& ctx) {
    const Shape hs = b.conv_a.output_shape(x.shape());  // [N, mid, H, W]
    const int64_t mid = hs[1], per_channel = hs[0] * hs[2] * hs[3];
    if (hs[0] != 1 || mid * per_channel <= kExpandChunkFloats) return b.conv_b.forward(b.conv_a.forward(x, ctx), ctx);
    const int64_t nchunks = (mid * per_channel + kExpandChunkFloats - 1) / kExpandChunkFloats;
    const int64_t cc = (mid + nchunks - 1) / nchunks;
    Tensor y = ctx.alloc_uninit(b.conv_b.output_shape(hs));
    ops::Conv2dParams pa = b.conv_a.p2(), pb = b.conv_b.p2();
    for (int64_t c0 = 0; c0 < mid; c0 += cc) {
      const int64_t c1 = std::min(mid, c0 + cc);
      const Tensor wa = b.conv_a.weight.slice(0, c0, c1), ba = b.conv_a.bias.slice(0, c0, c1);
      const Tensor wb = b.conv_b.weight.slice(0, c0, c1), bb = b.conv_b.bias.slice(0, c0, c1);
      Tensor h = ctx.alloc_uninit(Shape{1, c1 - c0, hs[2], hs[3]});
      {
        Profiler::Scope t(ctx.profiler, b.conv_a.name, false, ctx.profiler ? b.conv_a.macs(x.shape()) / mid * (c1 - c0) : 0);
        ops::detail::conv2d_dispatch(x, wa, &ba, h, pa);
      }
      Tensor yc = channel_range(y, c0, c1);
      pb.groups = c1 - c0;
      Profiler::Scope t(ctx.profiler, b.conv_b.name, false, ctx.profiler ? b.conv_b.macs(hs) / mid * (c1 - c0) : 0);
      ops::detail::conv2d_dispatch(h, wb, &bb, yc, pb);
    }
    return y;
  }

  // The fused form of an IR block (ops/inverted_residual.h): pw + dw, and
  // the projection (+ residual) too when there is no SE between them.
  // Returns an undefined tensor when the dispatcher says it does not apply.
  static Tensor run_block_fused(const Block& b, const Tensor& x, const RunContext& ctx) {
    const bool project = !b.has_se;
    const Shape xs = x.shape();
    if (!ops::inverted_residual_fusable(xs, b.row.mid, project ? b.row.out : 0)) return Tensor();
    const Shape hs = b.conv_b.output_shape(b.conv_a.output_shape(xs));
    Tensor out = ctx.alloc_uninit(project ? b.conv_c.output_shape(hs) : hs);
    ops::FusedIRParams fp;
    fp.act_expand = b.conv_a.act;
    fp.kernel = b.row.kernel, fp.stride = b.row.stride, fp.pad = b.row.kernel / 2;
    fp.act_dw = b.conv_b.act;
    fp.act_project = b.conv_c.act;
    const bool skip = project && backbone_block_has_skip(b.row);
    int64_t macs = 0;
    if (ctx.profiler) macs = b.conv_a.macs(xs) + b.conv_b.macs(b.conv_a.output_shape(xs)) + (project ? b.conv_c.macs(hs) : 0);
    Profiler::Scope t(ctx.profiler, project ? b.fused_name_all : b.fused_name_pw_dw, false, macs);
    ops::fused_inverted_residual(x, b.conv_a.weight, &b.conv_a.bias, b.conv_b.weight, &b.conv_b.bias,
                                 project ? &b.conv_c.weight : nullptr, project ? &b.conv_c.bias : nullptr,
                                 skip ? &x : nullptr, out, fp);
    return out;
  }

  // The fused form of a depthwise-separable block without SE (MobileNetV2's
  // block0): dw + pw (+ residual) per band of rows. Returns an undefined
  // tensor when the dispatcher says it does not apply.
  static Tensor run_ds_fused(const Block& b, const Tensor& x, const RunContext& ctx) {
    const Shape xs = x.shape();
    if (b.has_se || !ops::inverted_residual_fusable(xs, xs.rank() == 4 ? xs[1] : 0, b.row.out)) return Tensor();
    const Shape hs = b.conv_a.output_shape(xs);
    Tensor out = ctx.alloc_uninit(b.conv_b.output_shape(hs));
    ops::FusedIRParams fp;
    fp.kernel = b.row.kernel, fp.stride = b.row.stride, fp.pad = b.row.kernel / 2;
    fp.act_dw = b.conv_a.act;
    fp.act_project = b.conv_b.act;
    const bool skip = backbone_block_has_skip(b.row);
    int64_t macs = 0;
    if (ctx.profiler) macs = b.conv_a.macs(xs) + b.conv_b.macs(hs);
    Profiler::Scope t(ctx.profiler, b.fused_name_dw_pw, false, macs);
    ops::fused_depthwise_separable(x, b.conv_a.weight, &b.conv_a.bias, b.conv_b.weight, &b.conv_b.bias,
                                   skip ? &x : nullptr, out, fp);
    return out;
  }

  // x by value: without a residual it dies after the first conv (the arena reuses it).
  static Tensor run_block(const Block& b, Tensor x, const RunContext& ctx) {
    const bool ir = b.row.type == BlockType::InvertedResidual;
    if (ir) {
      Tensor f = run_block_fused(b, x, ctx);
      if (f.defined() && !b.has_se) return f;  // the whole block
      if (f.defined()) return finish_block(b, std::move(x), std::move(f), ctx);
    } else {
      Tensor f = run_ds_fused(b, x, ctx);
      if (f.defined()) return f;  // the whole block
    }
    // DS: dw + BN + act; IR: pw + BN + act, then dw + BN + act
    Tensor h = ir ? expand_depthwise(b, x, ctx) : b.conv_a.forward(x, ctx);
    return finish_block(b, std::move(x), std::move(h), ctx);
  }

  // SE (if any), projection, residual: the rest of a block after its first
  // one (DS) or two (IR) convs produced h.
  static Tensor finish_block(const Block& b, Tensor x, Tensor h, const RunContext& ctx) {
    const bool ir = b.row.type == BlockType::InvertedResidual;
    if (!backbone_block_has_skip(b.row)) x = Tensor();
    if (b.has_se) {
      ops::SqueezeExciteParams sp;
      sp.act = Activation::SiLU;
      sp.gate = Activation::Sigmoid;
      Tensor y = ctx.alloc_uninit(h.shape());
      ops::squeeze_excite(h, b.se_w_reduce, &b.se_b_reduce, b.se_w_expand, &b.se_b_expand, y, sp);
      h = y;
    }
    h = (ir ? b.conv_c : b.conv_b).forward(h, ctx);  // projection + BN, no activation
    if (backbone_block_has_skip(b.row)) ops::add_inplace(h, x);
    return h;
  }

  BackboneKind kind_ = BackboneKind::EfficientNet_B2;
  ConvLayer stem_;
  std::vector<Block> blocks_;
};

}  // namespace model
}  // namespace esm
