// esm model: the ESM upsampling modules (upsample4 / upsample8 / upsample16).
//
// Each module is a chain of steps; step s takes the current disparity d and
//   dm   = dm{s}x(d)        conv 5x5 pad 1 (H-2), 3x3, 3x3, conv 1x1 **pad 1** (H+2):
//                           the last output's 1-pixel border is GELU(BN(0)), not 0
//   spx  = spx_{s}x(cat(dm, feature))   BasicConv 3x3, Conv 3x3 + BN + GELU
//   x    = spx; first step only: x = blocks(to_feat(x))   (two FMBlocks)
//   x    = SiLU(pixel_shuffle(upsampling{s}(x), r))        (conv 1x1 with bias)
//   x    = up_refinement(tail{s}x(x), f1, f2)
//   d'   = bilinear(d, x r) + x
// r = 2 (L, M) or 4 (S). The caller wires the features per variant.
//
// ShuffleMixer pieces (FMBlock):
//   FMBlock(x): x = net(x) + x; x = conv(x) + x,  net = two SMLayers,
//               conv = Conv3x3(dim -> dim+16, bias) -> SiLU -> Conv1x1(dim+16 -> dim, bias)
//   SMLayer(x): x = mlp1(LN1(x)) + x; x = dwconv7x7(x) (bias, no residual); x = mlp2(LN2(x)) + x
//   SplitPointMlp(x): halves (x1, x2); x1 = Conv1x1(dim/2 -> dim) -> SiLU -> Conv1x1(dim -> dim/2);
//                     channel_shuffle(cat(x1, x2), g = 8)
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/model/esm_upsample.h directly"
#endif

#include <string>
#include <vector>

namespace esm {
namespace model {

class SplitPointMlp {
 public:
  SplitPointMlp() = default;
  SplitPointMlp(const WeightStore& ws, const std::string& p) {
    fc0_ = make_conv(ws, ConvKind::Conv2d, p + ".fc.0", "", geom(1, 1, 0), Activation::SiLU, true);
    fc2_ = make_conv(ws, ConvKind::Conv2d, p + ".fc.2", "", geom(1, 1, 0), Activation::None, true);
  }
  Tensor forward(const Tensor& x, const RunContext& ctx) const {
    const int64_t dim = x.dim(1);
    ESM_REQUIRE(dim % 2 == 0 && dim % 8 == 0, ErrorCode::ShapeMismatch, "SplitPointMlp: ", dim,
                " channels (must be a multiple of 8)");
    Tensor h = fc2_.forward(fc0_.forward(channel_range(x, 0, dim / 2), ctx), ctx);
    return channel_shuffle(cat_channels({h, channel_range(x, dim / 2, dim)}, ctx), 8, ctx);
  }

 private:
  ConvLayer fc0_, fc2_;
};

class SMLayer {
 public:
  SMLayer() = default;
  SMLayer(const WeightStore& ws, const std::string& p, int64_t dim) {
    norm1_ = ws.get(p + ".norm1.body.weight", Shape{dim});
    norm2_ = ws.get(p + ".norm2.body.weight", Shape{dim});
    spatial_ = make_conv(ws, ConvKind::Conv2d, p + ".spatial", "", geom(7, 1, 3, dim), Activation::None, true);
    mlp1_ = SplitPointMlp(ws, p + ".mlp1");
    mlp2_ = SplitPointMlp(ws, p + ".mlp2");
  }
  Tensor forward(const Tensor& x0, const RunContext& ctx) const {
    Tensor x = mlp1_.forward(layernorm_channels(x0, norm1_, ctx), ctx);
    add_into(x, x0);
    x = spatial_.forward(x, ctx);
    Tensor y = mlp2_.forward(layernorm_channels(x, norm2_, ctx), ctx);
    add_into(y, x);
    return y;
  }

 private:
  Tensor norm1_, norm2_;
  ConvLayer spatial_;
  SplitPointMlp mlp1_, mlp2_;
};

class FMBlock {
 public:
  FMBlock() = default;
  FMBlock(const WeightStore& ws, const std::string& p, int64_t dim) {
    net0_ = SMLayer(ws, p + ".net.0", dim);
    net1_ = SMLayer(ws, p + ".net.1", dim);
    conv0_ = make_conv(ws, ConvKind::Conv2d, p + ".conv.0", "", geom(3, 1, 1), Activation::SiLU, true);
    conv2_ = make_conv(ws, ConvKind::Conv2d, p + ".conv.2", "", geom(1, 1, 0), Activation::None, true);
  }
  Tensor forward(const Tensor& x, const RunContext& ctx) const {
    Tensor y = net1_.forward(net0_.forward(x, ctx), ctx);
    add_into(y, x);
    Tensor z = conv2_.forward(conv0_.forward(y, ctx), ctx);
    add_into(z, y);
    return z;
  }

 private:
  SMLayer net0_, net1_;
  ConvLayer conv0_, conv2_;
};

// The image features one step uses.
struct EsmStepFeatures {
  Tensor spx;  // concatenated after dm (at the input disparity's resolution)
  Tensor f1;   // up_refinement's first feature (1/4 of the step's output resolution)
  Tensor f2;   // up_refinement's second feature (1/2 of the step's output resolution)
};

class EsmStep {
 public:
  EsmStep() = default;
  EsmStep(const WeightStore& ws, const std::string& p, const EsmStepDims& d) : dims_(d) {
    const std::string t = d.tag;
    dm_.layers = {basic_conv(ws, p + ".dm" + t + "x.0", ConvKind::Conv2d, geom(5, 1, 1)),
                  basic_conv(ws, p + ".dm" + t + "x.1", ConvKind::Conv2d, geom(3, 1, 1)),
                  basic_conv(ws, p + ".dm" + t + "x.2", ConvKind::Conv2d, geom(3, 1, 1)),
                  basic_conv(ws, p + ".dm" + t + "x.3", ConvKind::Conv2d, geom(1, 1, 1))};
    dm_fused_name_ = p + ".dm" + t + "x.fused(2+3)";
    spx_ = basic_conv_bn(ws, p + ".spx_" + t + "x", 1, Activation::GELU);
    if (d.first) {
      to_feat_ = make_conv(ws, ConvKind::Conv2d, p + ".to_feat", "", geom(3, 1, 1), Activation::None, false);
      blocks_.emplace_back(ws, p + ".blocks.0", d.n_feats);
      blocks_.emplace_back(ws, p + ".blocks.1", d.n_feats);
    }
    up_ = make_conv(ws, ConvKind::Conv2d, p + ".upsampling" + t + ".0", "", geom(1, 1, 0), Activation::None, true);
    tail_ = make_conv(ws, ConvKind::Conv2d, p + ".tail" + t + "x", "", geom(3, 1, 1), Activation::None, true);
    ref_ = UpRefinement(ws, p + ".ref" + t + "x");
  }

  const EsmStepDims& dims() const { return dims_; }

  // disp [1, 1, h, w] -> [1, 1, h r, w r]. Intermediates are kept as `stage`_<name>.
  Tensor forward(const Tensor& disp, const EsmStepFeatures& f, const std::string& stage,
                 const RunContext& ctx) const {
    // dm.2 + dm.3 fused where the dispatcher allows (L's 1/2 step).
    Tensor dm = dm_.layers[1].forward(dm_.layers[0].forward(disp, ctx), ctx);
    dm = conv3x3_conv1x1_forward(dm_.layers[2], dm_.layers[3], dm_fused_name_, dm, ctx);
    ctx.keep(stage + "_dm", dm);
    Tensor cat = cat_channels({dm, f.spx}, ctx);
    dm = Tensor();  // intermediates are dropped after their last use (the arena reuses them)
    Tensor x = spx_.forward(std::move(cat), ctx);
    ctx.keep(stage + "_spx", x);
    if (dims_.first) {
      x = to_feat_.forward(x, ctx);
      ctx.keep(stage + "_to_feat", x);
      for (const FMBlock& b : blocks_) x = b.forward(x, ctx);
      ctx.keep(stage + "_blocks", x);
    }
    x = pixel_shuffle(up_.forward(x, ctx), dims_.upscale, Activation::SiLU, ctx);
    ctx.keep(stage + "_shuffle", x);
    x = tail_.forward(x, ctx);
    ctx.keep(stage + "_tail", x);
    x = ref_.forward(x, f.f1, f.f2, ctx);
    ctx.keep(stage + "_ref", x);
    Tensor out = upsample_bilinear(disp, dims_.upscale, ctx);
    add_into(out, x);
    return out;
  }

 private:
  EsmStepDims dims_;
  ConvSeq dm_, spx_;
  std::string dm_fused_name_;  // the profile's name for dm.2 + dm.3 fused
  ConvLayer to_feat_, up_, tail_;
  std::vector<FMBlock> blocks_;
  UpRefinement ref_;
};

// upsample4 (L), upsample8 (M) or upsample16 (S).
class EsmUpsample {
 public:
  EsmUpsample() = default;
  EsmUpsample(const WeightStore& ws, Variant v) {
    for (const EsmStepDims& d : esm_steps(v)) steps_.emplace_back(ws, "upsample_module", d);
  }
  std::size_t num_steps() const { return steps_.size(); }
  const EsmStep& step(std::size_t i) const { return steps_.at(i); }

 private:
  std::vector<EsmStep> steps_;
};

}  // namespace model
}  // namespace esm
