// esm model: cost volume construction and its first 3D convolutions.
//
// gwc: 32-group correlation of the 64-channel matching features -> group_stem
// (BasicConv3d 32 -> 8). norm-correlation: 1-channel cosine correlation ->
// corr_stem (BasicConv3d 1 -> 8). S multiplies by its semantic attention
// (broadcast over D): gwc before group_stem, nc after corr_stem. Then `agg`
// (BasicConv3d 8 -> 8).
//
// forward() never stores the whole raw volume (L's gwc volume is
// [1, 32, 48, H/4, W/4]: 184 MB in float32 at KITTI size): the volume is
// built a few disparity slices at a time (plus one halo slice each side,
// zeros outside [0, D) as the stem's zero padding along D) straight into
// the stem convolution's input, and each chunk's stem output is copied into
// the stem output [1, 8, D, H, W]. The arithmetic of every output element
// is that of the unchunked volume -> stem; volume() builds the whole raw
// volume (for recorded stages and tests).
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/model/cost.h directly"
#endif

#include <algorithm>
#include <cstring>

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

  // (fl, fr) -> volume -> (att) -> stem -> (att) -> agg, the volume built in
  // chunks (see the top of this file). fl, fr [1, 64, H, W] matching
  // features; `att` is [1, C, H, W] or undefined. Returns [1, 8, D, H, W].
  Tensor forward(const Tensor& fl, const Tensor& fr, const Tensor& att, const RunContext& ctx) const {
    Tensor a5;
    if (att.defined()) a5 = att.reshape(Shape{att.dim(0), att.dim(1), 1, att.dim(2), att.dim(3)});
    Tensor v = stem_of_volume(fl, fr, cost_ == CostVolume::Gwc ? a5 : Tensor(), ctx);
    if (att.defined() && cost_ == CostVolume::NormCorr) multiply_slices(v, a5, 0, disparities_);  // in place
    ctx.keep("volume_stem", v);
    return agg_.forward(v, ctx);
  }

  // Floats of one chunk's stem input at most (16 MiB); at least one slice plus the halo.
  static constexpr int64_t kChunkFloats = int64_t(4) << 20;

 private:
  // stem(volume * a5) (a5 undefined: stem(volume)), the volume built in chunks of disparities.
  Tensor stem_of_volume(const Tensor& fl, const Tensor& fr, const Tensor& a5, const RunContext& ctx) const {
    ESM_REQUIRE(fl.shape() == fr.shape() && fl.rank() == 4, ErrorCode::ShapeMismatch,
                "cost volume: left/right features ", fl.shape().str(), " vs ", fr.shape().str());
    ESM_CHECK(stem_.geom.kernel == 3 && stem_.geom.stride == 1 && stem_.geom.padding == 1 &&
              stem_.geom.dilation == 1 && stem_.geom.groups == 1);
    const int64_t N = fl.dim(0), H = fl.dim(2), W = fl.dim(3), HW = H * W, D = disparities_;
    const int64_t c = cost_ == CostVolume::Gwc ? kGroups : 1, cout = stem_.out_channels();
    if (a5.defined())
      ESM_REQUIRE(a5.dim(0) == N && a5.dim(1) == c && a5.dim(3) == H && a5.dim(4) == W, ErrorCode::ShapeMismatch,
                  "cost volume: attention ", a5.shape().str(), " does not match the volume's ", c, " x ", H, " x ", W);
    // Output slices per chunk: equal chunks whose input (nd + 2 slices) fits kChunkFloats.
    const int64_t slice = std::max<int64_t>(1, N * c * HW);
    int64_t nd = std::min(D, std::max<int64_t>(1, kChunkFloats / slice - 2));
    nd = (D + (D + nd - 1) / nd - 1) / ((D + nd - 1) / nd);
    Tensor out = ctx.alloc_uninit(Shape{N, cout, D, H, W});
    Profiler::Scope timer(ctx.profiler, stem_.name, false, ctx.profiler ? stem_.macs(Shape{N, c, D, H, W}) : 0);
    ops::Conv3dParams p = stem_.p3();
    p.pad_d = 0;  // the chunk carries its halo slices (zeros outside [0, D))
    for (int64_t d0 = 0; d0 < D; d0 += nd) {
      const int64_t n = std::min(nd, D - d0);
      // in [N, c, n + 2, H, W]: disparities d0 - 1 .. d0 + n.
      Tensor in = ctx.alloc_uninit(Shape{N, c, n + 2, H, W});
      if (cost_ == CostVolume::Gwc) {
        ops::GwcVolumeParams gp;
        gp.max_disp = D;
        gp.groups = kGroups;
        ops::gwc_volume_slices(fl, fr, in, d0 - 1, gp);
      } else {
        ops::NormCorrVolumeParams np;
        np.max_disp = D;
        np.eps = 1e-5f;
        ops::norm_corr_volume_slices(fl, fr, in, d0 - 1, np);
      }
      if (a5.defined()) multiply_slices(in, a5, d0 - 1, D);
      Tensor y = n == D ? out : ctx.alloc_uninit(Shape{N, cout, n, H, W});
      ops::detail::conv3d_dispatch(in, stem_.weight, &stem_.bias, y, p, &stem_.bf16_cache);
      if (n != D)  // y [N, cout, n, H, W] -> out[:, :, d0 : d0 + n]
        for (int64_t i = 0; i < N * cout; ++i)
          std::memcpy(out.data<float>() + (i * D + d0) * HW, y.data<float>() + i * n * HW,
                      sizeof(float) * static_cast<std::size_t>(n * HW));
    }
    return out;
  }

  // v[:, g, j] *= a5[:, g, 0] for the slices j holding a disparity d0 + j in [0, D)
  // (the halo's zero slices stay +0, as the stem's zero padding); in place,
  // the arithmetic of mul_broadcast (one float product per element).
  static void multiply_slices(Tensor& v, const Tensor& a5, int64_t d0, int64_t D) {
    const int64_t N = v.dim(0), c = v.dim(1), nd = v.dim(2), HW = v.dim(3) * v.dim(4);
    float* pv = v.data<float>();
    const float* pa = a5.data<float>();
    for (int64_t i = 0; i < N * c; ++i)
      for (int64_t j = 0; j < nd; ++j) {
        if (d0 + j < 0 || d0 + j >= D) continue;
        float* row = pv + (i * nd + j) * HW;
        const float* a = pa + i * HW;
        for (int64_t k = 0; k < HW; ++k) row[k] = row[k] * a[k];
      }
  }

  CostVolume cost_ = CostVolume::Gwc;
  int disparities_ = 48;
  ConvLayer stem_, agg_;
};

}  // namespace model
}  // namespace esm
