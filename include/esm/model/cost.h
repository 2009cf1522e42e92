// esm model: cost volume construction and its first 3D convolutions.
//
// gwc: 32-group correlation of the 64-channel matching features -> group_stem
// (BasicConv3d 32 -> 8). norm-correlation: 1-channel cosine correlation ->
// corr_stem (BasicConv3d 1 -> 8). S multiplies by its semantic attention
// (broadcast over D): gwc before group_stem, nc after corr_stem. Then `agg`
// (BasicConv3d 8 -> 8).
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/model/cost.h directly"
#endif

namespace esm {
namespace model {

class CostStem {
 public:
  CostStem() = default;
  CostStem(const WeightStore& ws, CostVolume cost, int disparities)
      : cost_(cost), disparities_(disparities) {
    stem_ = basic_conv(ws, cost == CostVolume::Gwc ? "group_stem" : "corr_stem", ConvKind::Conv3d, geom(3, 1, 1));
    agg_ = basic_conv(ws, "agg", ConvKind::Conv3d, geom(3, 1, 1));
  }

  static constexpr int kGroups = 32;

  // The raw volume: [1, 32, D, H, W] (gwc) or [1, 1, D, H, W] (nc).
  Tensor volume(const Tensor& fl, const Tensor& fr, const RunContext& ctx) const {
    ESM_REQUIRE(fl.shape() == fr.shape() && fl.rank() == 4, ErrorCode::ShapeMismatch,
                "cost volume: left/right features ", fl.shape().str(), " vs ", fr.shape().str());
    const int64_t c = cost_ == CostVolume::Gwc ? kGroups : 1;
    Tensor v = ctx.alloc_uninit(Shape{fl.dim(0), c, disparities_, fl.dim(2), fl.dim(3)});
    if (cost_ == CostVolume::Gwc) {
      ops::GwcVolumeParams p;
      p.max_disp = disparities_;
      p.groups = kGroups;
      ops::gwc_volume(fl, fr, v, p);
    } else {
      ops::NormCorrVolumeParams p;
      p.max_disp = disparities_;
      p.eps = 1e-5f;
      ops::norm_corr_volume(fl, fr, v, p);
    }
    return v;
  }

  // volume -> (att) -> stem -> (att) -> agg. `att` is [1, C, H, W] or undefined.
  Tensor forward(const Tensor& vol, const Tensor& att, const RunContext& ctx) const {
    Tensor v = vol;
    Tensor a5;
    if (att.defined()) a5 = att.reshape(Shape{att.dim(0), att.dim(1), 1, att.dim(2), att.dim(3)});
    if (att.defined() && cost_ == CostVolume::Gwc) v = mul_broadcast(v, a5, ctx);
    v = stem_.forward(v, ctx);
    if (att.defined() && cost_ == CostVolume::NormCorr) v = mul_broadcast(v, a5, ctx);
    ctx.keep("volume_stem", v);
    return agg_.forward(v, ctx);
  }

 private:
  CostVolume cost_ = CostVolume::Gwc;
  int disparities_ = 48;
  ConvLayer stem_, agg_;
};

}  // namespace model
}  // namespace esm
