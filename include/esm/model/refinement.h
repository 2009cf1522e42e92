// esm model: `up_refinement`, the 2D hourglass on a disparity map.
//
//   c1 = conv1(disp)  (stride 2, 1 -> C)    c2 = conv2(c1) (stride 2)    c3 = conv3(c2) (stride 2)
//   c2 = agg_0(cat(crop(conv3_up(c3)), c2, f1))    (f1 at c2's resolution, cf1 channels)
//   c1 = agg_1(cat(conv2_up(c2), c1, f2))          (f2 at c1's resolution, cf2 channels)
//   out = conv1_up(c1)                              (deconv to 1 channel, no BN, no GELU)
// Each agg is a 1x1 BasicConv then a 3x3 BasicConv. The concat order is
// (upsampled, skip, image feature).
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/model/refinement.h directly"
#endif

#include <string>

namespace esm {
namespace model {

class UpRefinement {
 public:
  UpRefinement() = default;
  UpRefinement(const WeightStore& ws, const std::string& p) {
    const ConvKind k2 = ConvKind::Conv2d;
    conv1_.layers = {basic_conv(ws, p + ".conv1.0", k2, geom(3, 2, 1)), basic_conv(ws, p + ".conv1.1", k2, geom(3, 1, 1))};
    conv2_.layers = {basic_conv(ws, p + ".conv2.0", k2, geom(3, 2, 1)), basic_conv(ws, p + ".conv2.1", k2, geom(3, 1, 1))};
    conv3_.layers = {basic_conv(ws, p + ".conv3.0", k2, geom(3, 2, 1)), basic_conv(ws, p + ".conv3.1", k2, geom(3, 1, 1))};
    conv3_up_ = basic_conv(ws, p + ".conv3_up", ConvKind::ConvTranspose2d, geom(4, 2, 1));
    conv2_up_ = basic_conv(ws, p + ".conv2_up", ConvKind::ConvTranspose2d, geom(4, 2, 1));
    conv1_up_ = basic_conv(ws, p + ".conv1_up", ConvKind::ConvTranspose2d, geom(4, 2, 1), false, false);
    agg0_.layers = {basic_conv(ws, p + ".agg_0.0", k2, geom(1, 1, 0)), basic_conv(ws, p + ".agg_0.1", k2, geom(3, 1, 1))};
    agg1_.layers = {basic_conv(ws, p + ".agg_1.0", k2, geom(1, 1, 0)), basic_conv(ws, p + ".agg_1.1", k2, geom(3, 1, 1))};
  }

  // disp [1, 1, H, W], f1 [1, cf1, H/4, W/4], f2 [1, cf2, H/2, W/2] -> [1, 1, H, W].
  Tensor forward(const Tensor& disp, const Tensor& f1, const Tensor& f2, const RunContext& ctx) const {
    Tensor c1 = conv1_.forward(disp, ctx);
    Tensor c2 = conv2_.forward(c1, ctx);
    Tensor c3 = conv3_.forward(c2, ctx);
    Tensor up3 = conv3_up_.forward(c3, ctx);
    ESM_REQUIRE(up3.dim(2) >= c2.dim(2) && up3.dim(3) >= c2.dim(3), ErrorCode::ShapeMismatch,
                "up_refinement: upsampled ", up3.shape().str(), " smaller than ", c2.shape().str());
    up3 = crop_origin(up3, Shape{up3.dim(0), up3.dim(1), c2.dim(2), c2.dim(3)}, ctx);
    c2 = agg0_.forward(cat_channels({up3, c2, f1}, ctx), ctx);
    Tensor up2 = conv2_up_.forward(c2, ctx);
    c1 = agg1_.forward(cat_channels({up2, c1, f2}, ctx), ctx);
    return conv1_up_.forward(c1, ctx);
  }

 private:
  ConvSeq conv1_, conv2_, conv3_, agg0_, agg1_;
  ConvLayer conv3_up_, conv2_up_, conv1_up_;
};

}  // namespace model
}  // namespace esm
