// esm CUDA backend: pixel shuffle (with a fused activation) and channel
// shuffle, one output element per call.
#pragma once

#include "common.cuh"

namespace esm {
namespace cuda {
namespace dev {

// x [N, C*r*r, H, W] -> y [N, C, H*r, W*r]:
//   y[n, c, h*r + i, w*r + j] = act(x[n, c*r*r + i*r + j, h, w]).
struct PixelShuffleDesc {
  int n = 1, c = 1, h = 1, w = 1, r = 2;
  int act = kActNone;
};

template <typename T>
ESM_HD void pixel_shuffle_body(const T* x, T* y, const PixelShuffleDesc& d, int64_t idx) {
  const int OW = d.w * d.r, OH = d.h * d.r;
  int64_t t = idx;
  const int ow = static_cast<int>(t % OW);
  t /= OW;
  const int oh = static_cast<int>(t % OH);
  t /= OH;
  const int64_t nc = t;  // n * C + c
  const int ic = (oh % d.r) * d.r + ow % d.r;
  const int64_t src = ((nc * d.r * d.r + ic) * d.h + oh / d.r) * d.w + ow / d.r;
  st(y, idx, apply_act(d.act, ld(x, src)));
}

// b (g d) h w -> b (d g) h w: y[n, dd*G + g] = x[n, g*D + dd].
struct ChannelShuffleDesc {
  int n = 1, c = 1, groups = 1;
  int64_t hw = 1;
};

template <typename T>
ESM_HD void channel_shuffle_body(const T* x, T* y, const ChannelShuffleDesc& d, int64_t idx) {
  const int64_t i = idx % d.hw;
  const int64_t nc = idx / d.hw;
  const int oc = static_cast<int>(nc % d.c);
  const int64_t n = nc / d.c;
  const int D = d.c / d.groups;
  const int dd = oc / d.groups, g = oc % d.groups;
  st(y, idx, ld(x, (n * d.c + g * D + dd) * d.hw + i));
}

}  // namespace dev
}  // namespace cuda
}  // namespace esm
