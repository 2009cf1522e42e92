// esm model: the 3D hourglass `aggregation` over the cost volume.
//
//   c1 = conv1(x)  (stride 2, in -> in+a)        c2 = conv2(c1) (stride 2, -> in+2a)
//   c3 = conv3(c2) (stride 2, -> in+4a)
//   c2 = agg_0(cat(crop(conv3_up(c3), c2), c2))  (deconv 4^3 s2 p1, cropped to c2's D,H,W)
//   c1 = agg_1(cat(crop(conv2_up(c2), c1), c1))
//   out = conv1_up(c1)                            (deconv to 1 channel, no BN, no GELU)
// The crop keeps the window at the origin, as the reference's slicing does.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/model/aggregation.h directly"
#endif

#include <string>

namespace esm {
namespace model {

class Aggregation3d {
 public:
  Aggregation3d() = default;
  Aggregation3d(const WeightStore& ws, const std::string& p) {
    const ConvKind k3 = ConvKind::Conv3d;
    conv1_.layers = {basic_conv(ws, p + ".conv1.0", k3, geom(3, 2, 1)), basic_conv(ws, p + ".conv1.1", k3, geom(3, 1, 1))};
    conv2_.layers = {basic_conv(ws, p + ".conv2.0", k3, geom(3, 2, 1)), basic_conv(ws, p + ".conv2.1", k3, geom(3, 1, 1))};
    conv3_.layers = {basic_conv(ws, p + ".conv3.0", k3, geom(3, 2, 1)), basic_conv(ws, p + ".conv3.1", k3, geom(3, 1, 1))};
    conv3_up_ = basic_conv(ws, p + ".conv3_up", ConvKind::ConvTranspose3d, geom(4, 2, 1));
    conv2_up_ = basic_conv(ws, p + ".conv2_up", ConvKind::ConvTranspose3d, geom(4, 2, 1));
    conv1_up_ = basic_conv(ws, p + ".conv1_up", ConvKind::ConvTranspose3d, geom(4, 2, 1), false, false);
    agg0_.layers = {basic_conv(ws, p + ".agg_0.0", k3, geom(1, 1, 0)), basic_conv(ws, p + ".agg_0.1", k3, geom(3, 1, 1))};
    agg1_.layers = {basic_conv(ws, p + ".agg_1.0", k3, geom(1, 1, 0)), basic_conv(ws, p + ".agg_1.1", k3, geom(3, 1, 1))};
  }

  // x [1, C, D, H, W] -> cost [1, 1, D, H, W] when D, H, W are multiples of 8; otherwise the
  // crops keep the reference's shapes (its output is 2x the first stage's size).
  // x by value: moved in, it dies after the first convolution. Every
  // intermediate is dropped after its last use (the arena reuses its memory).
  Tensor forward(Tensor x, const RunContext& ctx) const {
    Tensor c1 = conv1_.forward(std::move(x), ctx);
    Tensor c2 = conv2_.forward(c1, ctx);
    Tensor c3 = conv3_.forward(c2, ctx);
    Tensor up3 = up_to(conv3_up_.forward(c3, ctx), c2, ctx);
    c3 = Tensor();
    // agg_0(cat(up3, c2)): the concatenation is not made where the dispatcher allows; the parts
    // are released once read.
    Tensor parts2[2] = {std::move(up3), std::move(c2)};
    c2 = seq_of_cat_forward(agg0_, parts2, 2, ctx);
    Tensor up2 = up_to(conv2_up_.forward(c2, ctx), c1, ctx);
    c2 = Tensor();
    Tensor parts1[2] = {std::move(up2), std::move(c1)};
    c1 = seq_of_cat_forward(agg1_, parts1, 2, ctx);
    return conv1_up_.forward(c1, ctx);
  }

 private:
  // up[:, :, 0:D, 0:H, 0:W] of `like`.
  static Tensor up_to(const Tensor& up, const Tensor& like, const RunContext& ctx) {
    ESM_REQUIRE(up.dim(2) >= like.dim(2) && up.dim(3) >= like.dim(3) && up.dim(4) >= like.dim(4),
                ErrorCode::ShapeMismatch, "aggregation: upsampled ", up.shape().str(), " smaller than skip ",
                like.shape().str());
    return crop_origin(up, Shape{up.dim(0), up.dim(1), like.dim(2), like.dim(3), like.dim(4)}, ctx);
  }

  ConvSeq conv1_, conv2_, conv3_, agg0_, agg1_;
  ConvLayer conv3_up_, conv2_up_, conv1_up_;
};

}  // namespace model
}  // namespace esm
