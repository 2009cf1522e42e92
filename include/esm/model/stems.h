// esm model: image stems, matching features and S's side branches.
//
// stem_{2,4,8,16}: BasicConv 3x3 stride 2 -> Conv 3x3 (no bias) -> BN -> ReLU,
// chained from the image (each halves the resolution).
// Matching features: desc(conv(cat(feature, last stem))): BasicConv 3x3 to
// 64 channels, then a 1x1 conv with bias.
// S only: semantic = BasicConv 3x3 -> Conv 3x3 (no bias) on feature[3] (the
// attention over the cost volume); conv_f2 = BasicConv(96 -> 32) on
// feature[3], conv_f0 = BasicConv(16 -> 24) on feature[0].
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/model/stems.h directly"
#endif

#include <string>
#include <vector>

namespace esm {
namespace model {

inline ConvGeometry geom(int64_t kernel, int64_t stride, int64_t padding, int64_t groups = 1) {
  ConvGeometry g;
  g.kernel = kernel, g.stride = stride, g.padding = padding, g.groups = groups;
  return g;
}

// Sequential(BasicConv(3x3, stride), Conv2d 3x3 no bias, BatchNorm, act): names p.0, p.1, p.2.
inline ConvSeq basic_conv_bn(const WeightStore& ws, const std::string& p, int64_t stride, Activation act) {
  ConvSeq s;
  s.layers.push_back(basic_conv(ws, p + ".0", ConvKind::Conv2d, geom(3, stride, 1)));
  s.layers.push_back(make_conv(ws, ConvKind::Conv2d, p + ".1", p + ".2", geom(3, 1, 1), act));
  return s;
}

class Stems {
 public:
  Stems() = default;
  Stems(const WeightStore& ws, int count) {
    for (int i = 0; i < count; ++i)
      stems_.push_back(basic_conv_bn(ws, "stem_" + std::to_string(2 << i), 2, Activation::ReLU));
  }
  // [stem_2, stem_4, ...] of one image.
  std::vector<Tensor> forward(const Tensor& img, const RunContext& ctx) const {
    std::vector<Tensor> out;
    forward(img, ctx, out);
    return out;
  }
  // The same into `out` (cleared first; a reused vector allocates nothing).
  void forward(const Tensor& img, const RunContext& ctx, std::vector<Tensor>& out) const {
    out.clear();
    Tensor x = img;
    for (auto& s : stems_) {
      x = s.forward(x, ctx);
      out.push_back(x);
    }
  }

 private:
  std::vector<ConvSeq> stems_;
};

class MatchingHead {
 public:
  MatchingHead() = default;
  explicit MatchingHead(const WeightStore& ws) {
    conv_ = basic_conv(ws, "conv", ConvKind::Conv2d, geom(3, 1, 1));
    desc_ = make_conv(ws, ConvKind::Conv2d, "desc", "", geom(1, 1, 0), Activation::None, true);
  }
  Tensor forward(const Tensor& feature, const Tensor& stem, const RunContext& ctx) const {
    return desc_.forward(conv_.forward(cat_channels({feature, stem}, ctx), ctx), ctx);
  }

 private:
  ConvLayer conv_, desc_;
};

// semantic = Sequential(BasicConv 3x3, Conv2d 3x3 no bias).
inline ConvSeq make_semantic(const WeightStore& ws) {
  ConvSeq s;
  s.layers.push_back(basic_conv(ws, "semantic.0", ConvKind::Conv2d, geom(3, 1, 1)));
  s.layers.push_back(make_conv(ws, ConvKind::Conv2d, "semantic.1", "", geom(3, 1, 1), Activation::None, false));
  return s;
}

}  // namespace model
}  // namespace esm
