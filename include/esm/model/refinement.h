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

#include <algorithm>
#include <cstring>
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
    // Each intermediate is dropped after its last use (the arena reuses its memory).
    Tensor c1 = conv1_.forward(disp, ctx);
    Tensor c2 = conv2_.forward(c1, ctx);
    Tensor c3 = conv3_.forward(c2, ctx);
    Tensor up3 = conv3_up_.forward(c3, ctx);
    c3 = Tensor();
    ESM_REQUIRE(up3.dim(2) >= c2.dim(2) && up3.dim(3) >= c2.dim(3), ErrorCode::ShapeMismatch,
                "up_refinement: upsampled ", up3.shape().str(), " smaller than ", c2.shape().str());
    up3 = crop_origin(up3, Shape{up3.dim(0), up3.dim(1), c2.dim(2), c2.dim(3)}, ctx);
    // The parts of each concatenation are released once agg_of_cat has read them.
    Tensor parts2[3] = {std::move(up3), std::move(c2), f1};
    Tensor a2 = agg_of_cat(agg0_, parts2, ctx);
    Tensor up2 = conv2_up_.forward(a2, ctx);
    a2 = Tensor();
    Tensor parts1[3] = {std::move(up2), std::move(c1), f2};
    Tensor a1 = agg_of_cat(agg1_, parts1, ctx);
    return conv1_up_.forward(a1, ctx);
  }

  // A concatenation above this many floats (8 MiB) is never made whole (see agg_of_cat).
  static constexpr int64_t kBandFloats = int64_t(2) << 20;

 private:
  // agg(cat(xs)), agg's first layer a 1x1 conv (stride 1, no padding), xs
  // [1, Ci, H, W]. Where the dispatcher allows (ops/conv_cat.h) the 1x1 conv
  // reads the parts in place and no concatenation is made. Otherwise (the
  // reference path, fusion off, bf16) a large concatenation (S's
  // full-resolution step: 56 channels at 1/2, 27 MB at KITTI size) is built
  // and fed to the 1x1 conv in equal bands of rows, each band's output
  // copied into the whole output: the 1x1 conv sees each pixel on its own,
  // so every output element is computed as from the whole concatenation.
  // The three parts are released (reset) once read, before agg's later layers run.
  static Tensor agg_of_cat(const ConvSeq& agg, Tensor (&xs)[3], const RunContext& ctx) {
    const ConvLayer& pw = agg.layers.at(0);
    ESM_CHECK(pw.kind == ConvKind::Conv2d && pw.geom.kernel == 1 && pw.geom.stride == 1 && pw.geom.padding == 0);
    if (conv_of_cat_fusable(pw, xs, 3)) return seq_of_cat_forward(agg, xs, 3, ctx);  // no concatenation made
    const Tensor& x0 = xs[0];
    const int64_t H = x0.dim(2), W = x0.dim(3);
    int64_t C = 0;
    for (const Tensor& x : xs) {
      ESM_REQUIRE(x.rank() == 4 && x.dim(0) == 1 && x.dim(2) == H && x.dim(3) == W, ErrorCode::ShapeMismatch,
                  "up_refinement: concatenation of ", x.shape().str(), " and ", x0.shape().str());
      C += x.dim(1);
    }
    if (C * H * W <= kBandFloats || H < 2) return seq_of_cat_forward(agg, xs, 3, ctx);  // (makes the cat)
    const int64_t cout = pw.out_channels();
    const int64_t nbands = std::min(H, (C * H * W + kBandFloats - 1) / kBandFloats);
    const int64_t rows = (H + nbands - 1) / nbands;
    Tensor y = ctx.alloc_uninit(Shape{1, cout, H, W});
    for (int64_t r0 = 0; r0 < H; r0 += rows) {
      const int64_t n = std::min(rows, H - r0);
      Tensor band = ctx.alloc_uninit(Shape{1, C, n, W});  // cat(xs)[:, :, r0 : r0 + n]
      float* pb = band.data<float>();
      for (const Tensor& x : xs)
        for (int64_t c = 0; c < x.dim(1); ++c, pb += n * W)
          std::memcpy(pb, x.data<float>() + (c * H + r0) * W, sizeof(float) * static_cast<std::size_t>(n * W));
      Tensor yb = ctx.alloc_uninit(Shape{1, cout, n, W});
      {
        Profiler::Scope timer(ctx.profiler, pw.name, false, ctx.profiler ? pw.macs(band.shape()) : 0);
        pw.run(band, yb);
      }
      for (int64_t c = 0; c < cout; ++c)
        std::memcpy(y.data<float>() + (c * H + r0) * W, yb.data<float>() + c * n * W,
                    sizeof(float) * static_cast<std::size_t>(n * W));
    }
    for (Tensor& x : xs) x = Tensor();
    for (std::size_t i = 1; i < agg.layers.size(); ++i) y = agg.layers[i].forward(y, ctx);
    return y;
  }

  ConvSeq conv1_, conv2_, conv3_, agg0_, agg1_;
  ConvLayer conv3_up_, conv2_up_, conv1_up_;
};

}  // namespace model
}  // namespace esm
