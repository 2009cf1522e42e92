// esm model: FeatUp, the feature decoder of the L and M variants.
//
// Conv2x: ConvTranspose2d 4x4 stride 2 pad 1 -> BN -> GELU; when the result's
// size differs from the skip tensor's, nearest-resize it to the skip's size;
// concat [upsampled, skip]; BasicConv 3x3 (2 cout -> 2 cout).
// FeatUp (cv_scale 4 or 8) runs on the five backbone features and returns
// four: [x4, x8, x16, x32] (x2 is dropped), with x16, x8 (and x4 for L)
// replaced by their decoded versions.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/model/feature_up.h directly"
#endif

#include <string>
#include <vector>

namespace esm {
namespace model {

class Conv2x {
 public:
  Conv2x() = default;
  Conv2x(const WeightStore& ws, const std::string& p) {
    ConvGeometry up;
    up.kernel = 4, up.stride = 2, up.padding = 1;
    deconv_ = basic_conv(ws, p + ".conv1", ConvKind::ConvTranspose2d, up);
    ConvGeometry g3;
    g3.kernel = 3, g3.padding = 1;
    conv_ = basic_conv(ws, p + ".conv2", ConvKind::Conv2d, g3);
  }

  Tensor forward(const Tensor& x, const Tensor& skip, const RunContext& ctx) const {
    Tensor up = deconv_.forward(x, ctx);
    if (up.dim(2) != skip.dim(2) || up.dim(3) != skip.dim(3))
      up = resize_to(up, skip.dim(2), skip.dim(3), ops::ResizeMode::Nearest, ctx);
    return conv_.forward(cat_channels({up, skip}, ctx), ctx);
  }

 private:
  ConvLayer deconv_, conv_;
};

class FeatUp {
 public:
  FeatUp() = default;
  FeatUp(const WeightStore& ws, int cv_scale) : cv_scale_(cv_scale) {
    ESM_REQUIRE(cv_scale == 4 || cv_scale == 8, ErrorCode::InvalidArgument, "FeatUp: cv_scale must be 4 or 8, got ",
                cv_scale);
    d32_16_ = Conv2x(ws, "feature_up.deconv32_16");
    d16_8_ = Conv2x(ws, "feature_up.deconv16_8");
    ConvGeometry g3;
    g3.kernel = 3, g3.padding = 1;
    if (cv_scale == 8) conv8_ = basic_conv(ws, "feature_up.conv8", ConvKind::Conv2d, g3);
    if (cv_scale == 4) {
      d8_4_ = Conv2x(ws, "feature_up.deconv8_4");
      conv4_ = basic_conv(ws, "feature_up.conv4", ConvKind::Conv2d, g3);
    }
  }

  // f = [x2, x4, x8, x16, x32] -> [x4, x8, x16, x32].
  std::vector<Tensor> forward(const std::vector<Tensor>& f, const RunContext& ctx) const {
    std::vector<Tensor> out = f;
    forward_in_place(out, ctx);
    return out;
  }
  // The same in place: f = [x2, x4, x8, x16, x32] becomes [x4, x8, x16, x32]
  // (no allocation besides the activations).
  void forward_in_place(std::vector<Tensor>& f, const RunContext& ctx) const {
    ESM_REQUIRE(f.size() == 5, ErrorCode::InvalidArgument, "FeatUp expects 5 backbone features, got ", f.size());
    Tensor x4 = f[1], x8 = f[2], x16 = f[3];
    const Tensor x32 = f[4];
    x16 = d32_16_.forward(x32, x16, ctx);
    x8 = d16_8_.forward(x16, x8, ctx);
    if (cv_scale_ == 8) x8 = conv8_.forward(x8, ctx);
    if (cv_scale_ == 4) {
      x4 = d8_4_.forward(x8, x4, ctx);
      x4 = conv4_.forward(x4, ctx);
    }
    f[0] = x4, f[1] = x8, f[2] = x16, f[3] = x32;
    f.pop_back();
  }

 private:
  int cv_scale_ = 4;
  Conv2x d32_16_, d16_8_, d8_4_;
  ConvLayer conv8_, conv4_;
};

}  // namespace model
}  // namespace esm
