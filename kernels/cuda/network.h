// esm CUDA backend: the ESMStereo network as a plan (all six variants).
//
// NetworkWeights builds every layer once from a WeightStore with the CPU
// model's own builders (model::make_conv / basic_conv / basic_conv_bn, so
// BatchNorm is folded exactly as in esm::model::EsmStereoNet) and packs the
// weights into one WeightBlob. build_network_plan() then emits the forward
// pass of esm/model/esmstereo.h step by step for one input resolution, with
// the same stage names as the CPU model's RunContext::keep.
//
// Differences from the CPU forward that do not change results:
//  * left and right run as one batch of 2 through the backbone, FeatUp, the
//    stems and the matching head (per-image arithmetic is unchanged; batch
//    items are contiguous views);
//  * BN-folded convs fuse the backbone stem's extra ReLU6, the projection's
//    residual add, FMBlock's `conv(x) + x` and the squeeze-excite gate
//    (as the next 1x1 conv's input scale).
// With float16 activations (PlanOptions::act = F16) every feature map,
// volume and cost is stored as float16 (float32 arithmetic); the disparity
// maps (regression output, the ESM steps' bilinear upsampling and residual
// sum, the final map) stay float32.
#pragma once

#include <map>
#include <string>
#include <vector>

#include "plan.h"

namespace esm {
namespace cuda {
namespace net {

using plan::Builder;
using plan::DConv;
using plan::DT;
using plan::TRef;
using plan::WeightBlob;
using model::ConvKind;
using model::geom;

inline DConv dconv(const model::ConvLayer& L, WeightBlob& wb) { return plan::make_dconv(L, wb); }

struct DSeq {
  std::vector<DConv> layers;
  DSeq() = default;
  DSeq(const model::ConvSeq& s, WeightBlob& wb) {
    for (auto& l : s.layers) layers.push_back(dconv(l, wb));
  }
  TRef emit(Builder& b, TRef x) const {
    for (auto& l : layers) x = b.conv(l, x);
    return x;
  }
};

inline DSeq seq(std::initializer_list<model::ConvLayer> ls, WeightBlob& wb) {
  DSeq s;
  for (auto& l : ls) s.layers.push_back(dconv(l, wb));
  return s;
}

// ---------------------------------------------------------------------------
class DBackbone {
 public:
  DBackbone() = default;
  DBackbone(const model::WeightStore& ws, model::BackboneKind kind, WeightBlob& wb) {
    const Activation act = model::backbone_activation(kind);
    model::ConvLayer stem = model::make_conv(ws, ConvKind::Conv2d, "feature.conv_stem", "feature.bn1", geom(3, 2, 1), act);
    stem_ = dconv(stem, wb);
    if (act != Activation::ReLU6) stem_.base.act2 = static_cast<int>(Activation::ReLU6);
    for (const model::BlockRow& r : model::backbone_blocks(kind)) {
      const std::string p = model::backbone_block_prefix(r);
      Block b;
      b.row = r;
      const model::ConvGeometry pw = geom(1, 1, 0);
      const model::ConvGeometry dw = geom(r.kernel, r.stride, r.kernel / 2, r.mid);
      if (r.type == model::BlockType::DepthwiseSeparable) {
        b.a = dconv(model::make_conv(ws, ConvKind::Conv2d, p + ".conv_dw", p + ".bn1", dw, act), wb);
        b.last = dconv(model::make_conv(ws, ConvKind::Conv2d, p + ".conv_pw", p + ".bn2", pw, Activation::None), wb);
      } else {
        b.a = dconv(model::make_conv(ws, ConvKind::Conv2d, p + ".conv_pw", p + ".bn1", pw, act), wb);
        b.b = dconv(model::make_conv(ws, ConvKind::Conv2d, p + ".conv_dw", p + ".bn2", dw, act), wb);
        b.last = dconv(model::make_conv(ws, ConvKind::Conv2d, p + ".conv_pwl", p + ".bn3", pw, Activation::None), wb);
      }
      if (r.se_reduce) {
        const int64_t c = r.mid, red = r.se_reduce;
        b.se = true;
        b.wr = wb.add(ws.get(p + ".se.conv_reduce.weight", Shape{red, c, 1, 1}));
        b.br = wb.add(ws.get(p + ".se.conv_reduce.bias", Shape{red}));
        b.we = wb.add(ws.get(p + ".se.conv_expand.weight", Shape{c, red, 1, 1}));
        b.be = wb.add(ws.get(p + ".se.conv_expand.bias", Shape{c}));
      }
      blocks_.push_back(b);
    }
  }

  // The five features at 1/2 .. 1/32 of x [N, 3, H, W].
  std::vector<TRef> emit(Builder& bl, const TRef& x) const {
    std::vector<TRef> feats;
    TRef h = bl.conv(stem_, x);
    for (int s = 0; s < model::kBackboneStages; ++s) {
      for (const Block& b : blocks_)
        if (b.row.stage == s) h = run_block(bl, b, h);
      if (s != 3) feats.push_back(h);
    }
    return feats;
  }

 private:
  struct Block {
    model::BlockRow row{};
    DConv a, b, last;
    bool se = false;
    int64_t wr = -1, br = -1, we = -1, be = -1;
  };
  static TRef run_block(Builder& bl, const Block& b, const TRef& x) {
    const bool ir = b.row.type == model::BlockType::InvertedResidual;
    TRef h = bl.conv(b.a, x);
    if (ir) h = bl.conv(b.b, h);
    TRef gate;
    if (b.se) gate = bl.se_gate(h, b.row.se_reduce, b.wr, b.br, b.we, b.be, Activation::SiLU, Activation::Sigmoid);
    const TRef res = model::backbone_block_has_skip(b.row) ? x : TRef();
    return bl.conv(b.last, h, res, gate);
  }
  DConv stem_;
  std::vector<Block> blocks_;
};

// ---------------------------------------------------------------------------
class DFeatUp {
 public:
  DFeatUp() = default;
  DFeatUp(const model::WeightStore& ws, int cv, WeightBlob& wb) : cv_(cv) {
    d32_16_ = conv2x(ws, "feature_up.deconv32_16", wb);
    d16_8_ = conv2x(ws, "feature_up.deconv16_8", wb);
    if (cv == 8) conv8_ = dconv(model::basic_conv(ws, "feature_up.conv8", ConvKind::Conv2d, geom(3, 1, 1)), wb);
    if (cv == 4) {
      d8_4_ = conv2x(ws, "feature_up.deconv8_4", wb);
      conv4_ = dconv(model::basic_conv(ws, "feature_up.conv4", ConvKind::Conv2d, geom(3, 1, 1)), wb);
    }
  }
  std::vector<TRef> emit(Builder& b, const std::vector<TRef>& f) const {
    TRef x4 = f[1], x8 = f[2], x16 = f[3];
    const TRef x32 = f[4];
    x16 = run2x(b, d32_16_, x32, x16);
    x8 = run2x(b, d16_8_, x16, x8);
    if (cv_ == 8) x8 = b.conv(conv8_, x8);
    if (cv_ == 4) {
      x4 = run2x(b, d8_4_, x8, x4);
      x4 = b.conv(conv4_, x4);
    }
    return {x4, x8, x16, x32};
  }

 private:
  struct C2x {
    DConv deconv, conv;
  };
  static C2x conv2x(const model::WeightStore& ws, const std::string& p, WeightBlob& wb) {
    C2x c;
    c.deconv = dconv(model::basic_conv(ws, p + ".conv1", ConvKind::ConvTranspose2d, geom(4, 2, 1)), wb);
    c.conv = dconv(model::basic_conv(ws, p + ".conv2", ConvKind::Conv2d, geom(3, 1, 1)), wb);
    return c;
  }
  static TRef run2x(Builder& b, const C2x& c, const TRef& x, const TRef& skip) {
    TRef up = b.conv(c.deconv, x);
    if (up.dim(2) != skip.dim(2) || up.dim(3) != skip.dim(3))
      up = b.resize(up, skip.dim(2), skip.dim(3), ops::ResizeMode::Nearest);
    return b.conv(c.conv, b.concat({up, skip}));
  }
  int cv_ = 4;
  C2x d32_16_, d16_8_, d8_4_;
  DConv conv8_, conv4_;
};

// ---------------------------------------------------------------------------
class DAggregation {
 public:
  DAggregation() = default;
  DAggregation(const model::WeightStore& ws, const std::string& p, WeightBlob& wb) {
    const ConvKind k3 = ConvKind::Conv3d, t3 = ConvKind::ConvTranspose3d;
    conv1_ = seq({model::basic_conv(ws, p + ".conv1.0", k3, geom(3, 2, 1)), model::basic_conv(ws, p + ".conv1.1", k3, geom(3, 1, 1))}, wb);
    conv2_ = seq({model::basic_conv(ws, p + ".conv2.0", k3, geom(3, 2, 1)), model::basic_conv(ws, p + ".conv2.1", k3, geom(3, 1, 1))}, wb);
    conv3_ = seq({model::basic_conv(ws, p + ".conv3.0", k3, geom(3, 2, 1)), model::basic_conv(ws, p + ".conv3.1", k3, geom(3, 1, 1))}, wb);
    conv3_up_ = dconv(model::basic_conv(ws, p + ".conv3_up", t3, geom(4, 2, 1)), wb);
    conv2_up_ = dconv(model::basic_conv(ws, p + ".conv2_up", t3, geom(4, 2, 1)), wb);
    conv1_up_ = dconv(model::basic_conv(ws, p + ".conv1_up", t3, geom(4, 2, 1), false, false), wb);
    agg0_ = seq({model::basic_conv(ws, p + ".agg_0.0", k3, geom(1, 1, 0)), model::basic_conv(ws, p + ".agg_0.1", k3, geom(3, 1, 1))}, wb);
    agg1_ = seq({model::basic_conv(ws, p + ".agg_1.0", k3, geom(1, 1, 0)), model::basic_conv(ws, p + ".agg_1.1", k3, geom(3, 1, 1))}, wb);
  }
  TRef emit(Builder& b, const TRef& x) const {
    TRef c1 = conv1_.emit(b, x);
    TRef c2 = conv2_.emit(b, c1);
    TRef c3 = conv3_.emit(b, c2);
    TRef up3 = up_to(b, b.conv(conv3_up_, c3), c2);
    c2 = agg0_.emit(b, b.concat({up3, c2}));
    TRef up2 = up_to(b, b.conv(conv2_up_, c2), c1);
    c1 = agg1_.emit(b, b.concat({up2, c1}));
    return b.conv(conv1_up_, c1);
  }

 private:
  static TRef up_to(Builder& b, const TRef& up, const TRef& like) {
    ESM_REQUIRE(up.dim(2) >= like.dim(2) && up.dim(3) >= like.dim(3) && up.dim(4) >= like.dim(4),
                ErrorCode::ShapeMismatch, "aggregation: upsampled ", up.shape.str(), " smaller than skip ",
                like.shape.str());
    return b.crop_origin(up, Shape{up.dim(0), up.dim(1), like.dim(2), like.dim(3), like.dim(4)});
  }
  DSeq conv1_, conv2_, conv3_, agg0_, agg1_;
  DConv conv3_up_, conv2_up_, conv1_up_;
};

// ---------------------------------------------------------------------------
class DUpRefinement {
 public:
  DUpRefinement() = default;
  DUpRefinement(const model::WeightStore& ws, const std::string& p, WeightBlob& wb) {
    const ConvKind k2 = ConvKind::Conv2d, t2 = ConvKind::ConvTranspose2d;
    conv1_ = seq({model::basic_conv(ws, p + ".conv1.0", k2, geom(3, 2, 1)), model::basic_conv(ws, p + ".conv1.1", k2, geom(3, 1, 1))}, wb);
    conv2_ = seq({model::basic_conv(ws, p + ".conv2.0", k2, geom(3, 2, 1)), model::basic_conv(ws, p + ".conv2.1", k2, geom(3, 1, 1))}, wb);
    conv3_ = seq({model::basic_conv(ws, p + ".conv3.0", k2, geom(3, 2, 1)), model::basic_conv(ws, p + ".conv3.1", k2, geom(3, 1, 1))}, wb);
    conv3_up_ = dconv(model::basic_conv(ws, p + ".conv3_up", t2, geom(4, 2, 1)), wb);
    conv2_up_ = dconv(model::basic_conv(ws, p + ".conv2_up", t2, geom(4, 2, 1)), wb);
    conv1_up_ = dconv(model::basic_conv(ws, p + ".conv1_up", t2, geom(4, 2, 1), false, false), wb);
    agg0_ = seq({model::basic_conv(ws, p + ".agg_0.0", k2, geom(1, 1, 0)), model::basic_conv(ws, p + ".agg_0.1", k2, geom(3, 1, 1))}, wb);
    agg1_ = seq({model::basic_conv(ws, p + ".agg_1.0", k2, geom(1, 1, 0)), model::basic_conv(ws, p + ".agg_1.1", k2, geom(3, 1, 1))}, wb);
  }
  TRef emit(Builder& b, const TRef& disp, const TRef& f1, const TRef& f2) const {
    TRef c1 = conv1_.emit(b, disp);
    TRef c2 = conv2_.emit(b, c1);
    TRef c3 = conv3_.emit(b, c2);
    TRef up3 = b.conv(conv3_up_, c3);
    ESM_REQUIRE(up3.dim(2) >= c2.dim(2) && up3.dim(3) >= c2.dim(3), ErrorCode::ShapeMismatch,
                "up_refinement: upsampled ", up3.shape.str(), " smaller than ", c2.shape.str());
    up3 = b.crop_origin(up3, Shape{up3.dim(0), up3.dim(1), c2.dim(2), c2.dim(3)});
    c2 = agg0_.emit(b, b.concat({up3, c2, f1}));
    TRef up2 = b.conv(conv2_up_, c2);
    c1 = agg1_.emit(b, b.concat({up2, c1, f2}));
    return b.conv(conv1_up_, c1);
  }

 private:
  DSeq conv1_, conv2_, conv3_, agg0_, agg1_;
  DConv conv3_up_, conv2_up_, conv1_up_;
};

// ---------------------------------------------------------------------------
class DSplitMlp {
 public:
  DSplitMlp() = default;
  DSplitMlp(const model::WeightStore& ws, const std::string& p, WeightBlob& wb) {
    fc0_ = dconv(model::make_conv(ws, ConvKind::Conv2d, p + ".fc.0", "", geom(1, 1, 0), Activation::SiLU, true), wb);
    fc2_ = dconv(model::make_conv(ws, ConvKind::Conv2d, p + ".fc.2", "", geom(1, 1, 0), Activation::None, true), wb);
  }
  TRef emit(Builder& b, const TRef& x) const {
    const int64_t dim = x.dim(1);
    ESM_REQUIRE(dim % 2 == 0 && dim % 8 == 0, ErrorCode::ShapeMismatch, "SplitPointMlp: ", dim, " channels");
    TRef h = b.conv(fc2_, b.conv(fc0_, Builder::channel_range(x, 0, dim / 2)));
    return b.channel_shuffle(b.concat({h, Builder::channel_range(x, dim / 2, dim)}), 8);
  }

 private:
  DConv fc0_, fc2_;
};

class DSMLayer {
 public:
  DSMLayer() = default;
  DSMLayer(const model::WeightStore& ws, const std::string& p, int64_t dim, WeightBlob& wb) {
    norm1_ = wb.add(ws.get(p + ".norm1.body.weight", Shape{dim}));
    norm2_ = wb.add(ws.get(p + ".norm2.body.weight", Shape{dim}));
    spatial_ = dconv(model::make_conv(ws, ConvKind::Conv2d, p + ".spatial", "", geom(7, 1, 3, dim), Activation::None, true), wb);
    mlp1_ = DSplitMlp(ws, p + ".mlp1", wb);
    mlp2_ = DSplitMlp(ws, p + ".mlp2", wb);
  }
  TRef emit(Builder& b, const TRef& x0) const {
    TRef x = mlp1_.emit(b, b.layernorm(x0, norm1_, 1e-5f));
    b.add_into(x, x0);
    x = b.conv(spatial_, x);
    TRef y = mlp2_.emit(b, b.layernorm(x, norm2_, 1e-5f));
    b.add_into(y, x);
    return y;
  }

 private:
  int64_t norm1_ = -1, norm2_ = -1;
  DConv spatial_;
  DSplitMlp mlp1_, mlp2_;
};

class DFMBlock {
 public:
  DFMBlock() = default;
  DFMBlock(const model::WeightStore& ws, const std::string& p, int64_t dim, WeightBlob& wb) {
    net0_ = DSMLayer(ws, p + ".net.0", dim, wb);
    net1_ = DSMLayer(ws, p + ".net.1", dim, wb);
    conv0_ = dconv(model::make_conv(ws, ConvKind::Conv2d, p + ".conv.0", "", geom(3, 1, 1), Activation::SiLU, true), wb);
    conv2_ = dconv(model::make_conv(ws, ConvKind::Conv2d, p + ".conv.2", "", geom(1, 1, 0), Activation::None, true), wb);
  }
  TRef emit(Builder& b, const TRef& x) const {
    TRef y = net1_.emit(b, net0_.emit(b, x));
    b.add_into(y, x);
    return b.conv(conv2_, b.conv(conv0_, y), /*res=*/y);
  }

 private:
  DSMLayer net0_, net1_;
  DConv conv0_, conv2_;
};

struct StepFeatures {
  TRef spx, f1, f2;
};

class DEsmStep {
 public:
  DEsmStep() = default;
  DEsmStep(const model::WeightStore& ws, const std::string& p, const model::EsmStepDims& d, WeightBlob& wb) : dims_(d) {
    const std::string t = d.tag;
    const ConvKind k2 = ConvKind::Conv2d;
    dm_ = seq({model::basic_conv(ws, p + ".dm" + t + "x.0", k2, geom(5, 1, 1)),
               model::basic_conv(ws, p + ".dm" + t + "x.1", k2, geom(3, 1, 1)),
               model::basic_conv(ws, p + ".dm" + t + "x.2", k2, geom(3, 1, 1)),
               model::basic_conv(ws, p + ".dm" + t + "x.3", k2, geom(1, 1, 1))},
              wb);
    spx_ = DSeq(model::basic_conv_bn(ws, p + ".spx_" + t + "x", 1, Activation::GELU), wb);
    if (d.first) {
      to_feat_ = dconv(model::make_conv(ws, k2, p + ".to_feat", "", geom(3, 1, 1), Activation::None, false), wb);
      blocks_.emplace_back(ws, p + ".blocks.0", d.n_feats, wb);
      blocks_.emplace_back(ws, p + ".blocks.1", d.n_feats, wb);
    }
    up_ = dconv(model::make_conv(ws, k2, p + ".upsampling" + t + ".0", "", geom(1, 1, 0), Activation::None, true), wb);
    tail_ = dconv(model::make_conv(ws, k2, p + ".tail" + t + "x", "", geom(3, 1, 1), Activation::None, true), wb);
    ref_ = DUpRefinement(ws, p + ".ref" + t + "x", wb);
  }

  // disp [1, 1, h, w] float32 -> [1, 1, h r, w r] float32.
  TRef emit(Builder& b, const TRef& disp, const StepFeatures& f, const std::string& stage) const {
    TRef dm = dm_.emit(b, b.to_act(disp));
    b.keep(stage + "_dm", dm);
    TRef x = spx_.emit(b, b.concat({dm, f.spx}));
    b.keep(stage + "_spx", x);
    if (dims_.first) {
      x = b.conv(to_feat_, x);
      b.keep(stage + "_to_feat", x);
      for (const DFMBlock& blk : blocks_) x = blk.emit(b, x);
      b.keep(stage + "_blocks", x);
    }
    x = b.pixel_shuffle(b.conv(up_, x), static_cast<int>(dims_.upscale), Activation::SiLU);
    b.keep(stage + "_shuffle", x);
    x = b.conv(tail_, x);
    b.keep(stage + "_tail", x);
    x = ref_.emit(b, x, f.f1, f.f2);
    b.keep(stage + "_ref", x);
    const int64_t r = dims_.upscale;
    TRef out = b.resize(disp, disp.dim(2) * r, disp.dim(3) * r, ops::ResizeMode::Bilinear, double(float(r)),
                        double(float(r)));
    b.add_into(out, x);
    return out;
  }

 private:
  model::EsmStepDims dims_;
  DSeq dm_, spx_;
  DConv to_feat_, up_, tail_;
  std::vector<DFMBlock> blocks_;
  DUpRefinement ref_;
};

// ---------------------------------------------------------------------------
// All layers of one model, weights packed.
class NetworkWeights {
 public:
  NetworkWeights(const model::WeightStore& ws, const ModelConfig& c) : cfg_(c), dims_(model::variant_dims(c)) {
    backbone_ = DBackbone(ws, dims_.backbone, wb_);
    if (dims_.cv_scale == 4 || dims_.cv_scale == 8) featup_ = DFeatUp(ws, dims_.cv_scale, wb_);
    for (int i = 0; i < dims_.num_stems; ++i)
      stems_.emplace_back(model::basic_conv_bn(ws, "stem_" + std::to_string(2 << i), 2, Activation::ReLU), wb_);
    match_conv_ = dconv(model::basic_conv(ws, "conv", ConvKind::Conv2d, geom(3, 1, 1)), wb_);
    match_desc_ = dconv(model::make_conv(ws, ConvKind::Conv2d, "desc", "", geom(1, 1, 0), Activation::None, true), wb_);
    if (c.variant == Variant::S) {
      conv_f2_ = dconv(model::basic_conv(ws, "conv_f2", ConvKind::Conv2d, geom(3, 1, 1)), wb_);
      conv_f0_ = dconv(model::basic_conv(ws, "conv_f0", ConvKind::Conv2d, geom(3, 1, 1)), wb_);
      semantic_ = DSeq(model::make_semantic(ws), wb_);
    }
    const bool gwc = c.cost == CostVolume::Gwc;
    cost_stem_ = dconv(model::basic_conv(ws, gwc ? "group_stem" : "corr_stem", ConvKind::Conv3d, geom(3, 1, 1)), wb_);
    cost_agg_ = dconv(model::basic_conv(ws, "agg", ConvKind::Conv3d, geom(3, 1, 1)), wb_);
    aggregation_ = DAggregation(ws, "aggregation_out", wb_);
    for (const model::EsmStepDims& d : model::esm_steps(c.variant)) steps_.emplace_back(ws, "upsample_module", d, wb_);
  }

  const ModelConfig& config() const { return cfg_; }
  const model::VariantDims& dims() const { return dims_; }
  const WeightBlob& weights() const { return wb_; }

  const DBackbone& backbone() const { return backbone_; }
  const DFeatUp& featup() const { return featup_; }
  const std::vector<DSeq>& stems() const { return stems_; }
  const DConv& match_conv() const { return match_conv_; }
  const DConv& match_desc() const { return match_desc_; }
  const DConv& conv_f2() const { return conv_f2_; }
  const DConv& conv_f0() const { return conv_f0_; }
  const DSeq& semantic() const { return semantic_; }
  const DConv& cost_stem() const { return cost_stem_; }
  const DConv& cost_agg() const { return cost_agg_; }
  const DAggregation& aggregation() const { return aggregation_; }
  const std::vector<DEsmStep>& steps() const { return steps_; }

 private:
  ModelConfig cfg_;
  model::VariantDims dims_;
  WeightBlob wb_;
  DBackbone backbone_;
  DFeatUp featup_;
  std::vector<DSeq> stems_;
  DConv match_conv_, match_desc_, conv_f2_, conv_f0_;
  DSeq semantic_;
  DConv cost_stem_, cost_agg_;
  DAggregation aggregation_;
  std::vector<DEsmStep> steps_;
};

// How a plan takes its inputs.
enum class InputKind : uint8_t {
  Tensors,  // normalised, padded float32 [1, 3, H, W] pair
  Images,   // 8-bit HWC images (h x w x channels), normalised and padded on the device
};

struct PlanOptions {
  DT act = DT::F32;
  bool keep_stages = false;
  bool init_override = false;  // take the initial disparity from an input (test hook)
  InputKind input = InputKind::Tensors;
  int img_h = 0, img_w = 0, img_channels = 3;  // InputKind::Images
};

struct NetPlan {
  plan::Plan plan;
  PlanOptions opt;
  int64_t H = 0, W = 0;  // padded network input size
  // Inputs: Tensors: `input` [2, 3, H, W] float32 (left = item 0, right = 1).
  // Images: img_left / img_right uint8 [h * w * channels].
  TRef input, img_left, img_right, init_in;
  TRef out;  // Tensors: [1, H, W] float32; Images: [1, h, w] float32 (cropped)
};

inline void keep_pair(Builder& b, const std::string& tag, const std::vector<TRef>& f) {
  for (std::size_t i = 0; i < f.size(); ++i) {
    b.keep(tag + "_left_" + std::to_string(i), Builder::batch_item(f[i], 0));
    b.keep(tag + "_right_" + std::to_string(i), Builder::batch_item(f[i], 1));
  }
}

// The forward pass of esm::model::EsmStereoNet at padded input size H x W.
inline NetPlan build_network_plan(const NetworkWeights& nw, int64_t H, int64_t W, const PlanOptions& opt) {
  ESM_REQUIRE(H > 0 && W > 0 && H % 32 == 0 && W % 32 == 0, ErrorCode::ShapeMismatch,
              "ESMStereo (cuda): input height and width must be positive multiples of 32, got ", H, "x", W);
  NetPlan np;
  np.opt = opt;
  np.H = H;
  np.W = W;
  Builder b(np.plan, opt.act);
  b.keep_stages = opt.keep_stages;
  const ModelConfig& cfg = nw.config();
  const model::VariantDims& dims = nw.dims();
  const bool S = cfg.variant == Variant::S;

  // Inputs -> one [2, 3, H, W] batch in the activation dtype.
  TRef in2;
  if (opt.input == InputKind::Tensors) {
    np.input = b.alloc(Shape{2, 3, H, W}, DT::F32, "input");
    b.pin(np.input);
    in2 = b.to_act(np.input);
  } else {
    ESM_REQUIRE(opt.img_h >= 1 && opt.img_w >= 1 && opt.img_h <= H && opt.img_w <= W &&
                    (opt.img_channels == 1 || opt.img_channels == 3 || opt.img_channels == 4),
                ErrorCode::InvalidArgument, "ESMStereo (cuda): bad image geometry");
    const int64_t n = int64_t(opt.img_h) * opt.img_w * opt.img_channels;
    np.img_left = b.alloc(Shape{n}, DT::U8, "image_left");
    np.img_right = b.alloc(Shape{n}, DT::U8, "image_right");
    b.pin(np.img_left);
    b.pin(np.img_right);
    in2 = b.act(Shape{2, 3, H, W}, "input");
    b.normalize_image(np.img_left, opt.img_h, opt.img_w, opt.img_channels, in2, 0);
    b.normalize_image(np.img_right, opt.img_h, opt.img_w, opt.img_channels, in2, 1);
  }
  b.keep("input_left", Builder::batch_item(in2, 0));
  b.keep("input_right", Builder::batch_item(in2, 1));

  std::vector<TRef> f = nw.backbone().emit(b, in2);
  keep_pair(b, "feat", f);
  if (!S) {
    f = nw.featup().emit(b, f);
    keep_pair(b, "featup", f);
  }
  std::vector<TRef> stems;
  {
    TRef x = in2;
    for (const DSeq& s : nw.stems()) {
      x = s.emit(b, x);
      stems.push_back(x);
    }
  }
  for (std::size_t i = 0; i < stems.size(); ++i) {
    b.keep("stem_left_" + std::to_string(2 << i), Builder::batch_item(stems[i], 0));
    b.keep("stem_right_" + std::to_string(2 << i), Builder::batch_item(stems[i], 1));
  }
  auto L0 = [](const TRef& t) { return Builder::batch_item(t, 0); };

  const std::size_t mi = cfg.variant == Variant::L ? 0 : cfg.variant == Variant::M ? 1 : 3;
  const TRef match = b.conv(nw.match_desc(), b.conv(nw.match_conv(), b.concat({f[mi], stems.back()})));
  const TRef ml = Builder::batch_item(match, 0), mr = Builder::batch_item(match, 1);
  b.keep("match_left", ml);
  b.keep("match_right", mr);

  TRef att5;
  if (S) {
    const TRef att = nw.semantic().emit(b, L0(f[3]));
    att5 = Builder::reshape(att, Shape{att.dim(0), att.dim(1), 1, att.dim(2), att.dim(3)});
    b.keep("att", att5);
  }

  // Cost volume, stem, agg, aggregation.
  const int64_t D = dims.disparities;
  TRef vol = cfg.cost == CostVolume::Gwc ? b.gwc_volume(ml, mr, D, model::CostStem::kGroups)
                                         : b.norm_corr_volume(ml, mr, D, 1e-5f);
  b.keep("volume", vol);
  TRef v = vol;
  if (att5.defined() && cfg.cost == CostVolume::Gwc) v = b.binary(v, att5, 1);
  v = b.conv(nw.cost_stem(), v);
  if (att5.defined() && cfg.cost == CostVolume::NormCorr) v = b.binary(v, att5, 1);
  b.keep("volume_stem", v);
  v = b.conv(nw.cost_agg(), v);
  b.keep("volume_agg", v);
  const TRef cost = nw.aggregation().emit(b, v);
  b.keep("cost", cost);

  const TRef c4 = Builder::reshape(cost, Shape{cost.dim(0), cost.dim(2), cost.dim(3), cost.dim(4)});
  TRef init = cfg.variant == Variant::L ? b.regression_topk(c4, 2) : b.regression_weighted(c4);
  b.keep("init_disp", init);
  if (opt.init_override) {
    np.init_in = b.alloc(init.shape, DT::F32, "init_override");
    b.pin(np.init_in);
    init = np.init_in;
  }

  TRef f2, f0;
  if (S) {
    f2 = b.conv(nw.conv_f2(), L0(f[3]));
    f0 = b.conv(nw.conv_f0(), L0(f[0]));
    b.keep("f2", f2);
    b.keep("f0", f0);
  }
  std::vector<StepFeatures> wires;
  switch (cfg.variant) {
    case Variant::L: wires = {{L0(f[0]), L0(f[1]), L0(f[0])}, {L0(stems[0]), L0(f[0]), L0(stems[0])}}; break;
    case Variant::M:
      wires = {{L0(f[1]), L0(f[2]), L0(f[1])}, {L0(f[0]), L0(f[1]), L0(f[0])}, {L0(stems[0]), L0(f[0]), L0(stems[0])}};
      break;
    case Variant::S: wires = {{f2, f2, L0(f[2])}, {L0(f[1]), L0(f[1]), f0}}; break;
  }
  ESM_CHECK(wires.size() == nw.steps().size());
  TRef d = init;
  for (std::size_t i = 0; i < wires.size(); ++i) {
    const std::string name = "esm" + std::to_string(i + 1);
    d = nw.steps()[i].emit(b, d, wires[i], name);
    b.keep(name + "_disp", d);
  }
  TRef out = b.scale(Builder::reshape(d, Shape{d.dim(0), d.dim(2), d.dim(3)}), 4.0f);
  b.keep("final", out);
  if (opt.input == InputKind::Images) {
    const int64_t top = H - opt.img_h;
    out = b.crop(out, Shape{1, opt.img_h, opt.img_w}, {0, top, 0});
  }
  b.pin(out);
  np.out = out;
  np.plan.finalize();
  return np;
}

}  // namespace net
}  // namespace cuda
}  // namespace esm
