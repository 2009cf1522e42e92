// esm op: channel shuffle, einops `b (g d) h w -> b (d g) h w` (ShuffleMixer's SplitPointMlp).
//
// With G = groups and D = C / G, input channel g*D + d goes to output
// channel d*G + g (the channel index is read as a G x D matrix and
// transposed). With C == G (D = 1) it is the identity.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/channel_shuffle.h directly"
#endif

#include <cstring>

namespace esm {
namespace ops {

struct ChannelShuffleParams {
  int groups = 8;  // g in the einops pattern
};

// x [N, C, H, W] -> [N, C, H, W]; C must be a multiple of groups.
inline Shape channel_shuffle_output_shape(const Shape& x, const ChannelShuffleParams& p) {
  ESM_REQUIRE(x.rank() == 4, ErrorCode::ShapeMismatch, "channel_shuffle: x must be [N, C, H, W], got ", x.str());
  ESM_REQUIRE(p.groups >= 1, ErrorCode::InvalidArgument, "channel_shuffle: groups must be >= 1, got ", p.groups);
  ESM_REQUIRE(x[1] % p.groups == 0, ErrorCode::ShapeMismatch, "channel_shuffle: channels (", x[1],
              ") must be divisible by groups (", p.groups, ")");
  return x;
}

// y[n, d*G + g] = x[n, g*D + d]. `y` must not alias `x`.
inline void channel_shuffle_ref(const Tensor& x, Tensor& y, const ChannelShuffleParams& p) {
  require_f32(x, 4, "channel_shuffle", "x");
  const Shape out = channel_shuffle_output_shape(x.shape(), p);
  require_out(y, out, "channel_shuffle");
  const int64_t N = x.dim(0), C = x.dim(1), HW = x.dim(2) * x.dim(3);
  const int64_t G = p.groups, D = C / G;
  ESM_REQUIRE(HW == 0 || x.data<float>() != y.data<float>(), ErrorCode::InvalidArgument,
              "channel_shuffle: y must not alias x");
  const float* px = x.data<float>();
  float* py = y.data<float>();
  for (int64_t n = 0; n < N; ++n)
    for (int64_t g = 0; g < G; ++g)
      for (int64_t d = 0; d < D; ++d) {
        const float* src = px + (n * C + g * D + d) * HW;
        float* dst = py + (n * C + d * G + g) * HW;
        if (HW) std::memcpy(dst, src, static_cast<std::size_t>(HW) * sizeof(float));
      }
}

inline Tensor channel_shuffle_ref(const Tensor& x, const ChannelShuffleParams& p) {
  Tensor y = Tensor::zeros(channel_shuffle_output_shape(x.shape(), p));
  channel_shuffle_ref(x, y, p);
  return y;
}

// Dispatch entry point (today: the reference path).
inline void channel_shuffle(const Tensor& x, Tensor& y, const ChannelShuffleParams& p = {}) {
  channel_shuffle_ref(x, y, p);
}

inline Tensor channel_shuffle(const Tensor& x, const ChannelShuffleParams& p = {}) {
  return channel_shuffle_ref(x, p);
}

}  // namespace ops
}  // namespace esm
