// esm op: per-pixel layer norm over channels (ShuffleMixer's BiasFree_LayerNorm).
//
// The reference applies BiasFree_LayerNorm to `b c h w -> b (h w) c`, i.e.
// every pixel is normalised over its C channels:
//   mu = mean_c x, var = mean_c (x - mu)^2 (biased), y = (x - mu) / sqrt(var + eps) * w[c]
// The mean *is* subtracted (despite the name "BiasFree"); there is no bias.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/layernorm.h directly"
#endif

#include <cmath>

namespace esm {
namespace ops {

struct LayerNormParams {
  float eps = 1e-5f;
};

// x [N, C, H, W], weight [C] -> [N, C, H, W].
inline Shape layernorm_channels_output_shape(const Shape& x, const Shape& weight, const LayerNormParams& p) {
  ESM_REQUIRE(x.rank() == 4, ErrorCode::ShapeMismatch, "layernorm_channels: x must be [N, C, H, W], got ",
              x.str());
  ESM_REQUIRE(x[1] >= 1, ErrorCode::InvalidArgument, "layernorm_channels: x must have C >= 1, got ", x.str());
  ESM_REQUIRE(weight.rank() == 1 && weight[0] == x[1], ErrorCode::ShapeMismatch,
              "layernorm_channels: weight must be [", x[1], "], got ", weight.str());
  ESM_REQUIRE(std::isfinite(p.eps) && p.eps >= 0.0f, ErrorCode::InvalidArgument,
              "layernorm_channels: eps must be finite and >= 0, got ", p.eps);
  return x;
}

// y = (x - mean_c x) / sqrt(var_c x + eps) * weight, per pixel. `y` may alias `x`.
inline void layernorm_channels_ref(const Tensor& x, const Tensor& weight, Tensor& y, const LayerNormParams& p) {
  require_f32(x, 4, "layernorm_channels", "x");
  require_f32(weight, 1, "layernorm_channels", "weight");
  const Shape out = layernorm_channels_output_shape(x.shape(), weight.shape(), p);
  require_out(y, out, "layernorm_channels");
  const int64_t N = x.dim(0), C = x.dim(1), HW = x.dim(2) * x.dim(3);
  const float* px = x.data<float>();
  const float* pw = weight.data<float>();
  float* py = y.data<float>();
  for (int64_t n = 0; n < N; ++n) {
    const float* xn = px + n * C * HW;
    float* yn = py + n * C * HW;
    for (int64_t i = 0; i < HW; ++i) {
      double s = 0.0;
      for (int64_t c = 0; c < C; ++c) s += xn[c * HW + i];
      const double mu = s / static_cast<double>(C);
      double v = 0.0;
      for (int64_t c = 0; c < C; ++c) {
        const double d = static_cast<double>(xn[c * HW + i]) - mu;
        v += d * d;
      }
      const float muf = static_cast<float>(mu);
      const float sd = std::sqrt(static_cast<float>(v / static_cast<double>(C)) + p.eps);
      for (int64_t c = 0; c < C; ++c) yn[c * HW + i] = (xn[c * HW + i] - muf) / sd * pw[c];
    }
  }
}

inline Tensor layernorm_channels_ref(const Tensor& x, const Tensor& weight, const LayerNormParams& p) {
  Tensor y = Tensor::zeros(layernorm_channels_output_shape(x.shape(), weight.shape(), p));
  layernorm_channels_ref(x, weight, y, p);
  return y;
}

// Dispatch entry point (today: the reference path).
inline void layernorm_channels(const Tensor& x, const Tensor& weight, Tensor& y, const LayerNormParams& p = {}) {
  layernorm_channels_ref(x, weight, y, p);
}

inline Tensor layernorm_channels(const Tensor& x, const Tensor& weight, const LayerNormParams& p = {}) {
  return layernorm_channels_ref(x, weight, p);
}

}  // namespace ops
}  // namespace esm
