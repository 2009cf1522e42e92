// esm op: constant 2D padding (F.pad(x, (left, right, top, bottom), value=value)).
//
// The KITTI test convention pads the normalised image on the top and on
// the right with zeros up to a multiple of 32.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/pad.h directly"
#endif

#include <cstring>

namespace esm {
namespace ops {

struct Pad2dParams {
  int64_t top = 0, bottom = 0, left = 0, right = 0;  // rows / columns added on each side
  float value = 0.0f;                                // fill value
};

// x [N, C, H, W] -> [N, C, top + H + bottom, left + W + right].
inline Shape pad2d_output_shape(const Shape& x, const Pad2dParams& p) {
  ESM_REQUIRE(x.rank() == 4, ErrorCode::ShapeMismatch, "pad2d: x must be [N, C, H, W], got ", x.str());
  ESM_REQUIRE(p.top >= 0, ErrorCode::InvalidArgument, "pad2d: top must be >= 0, got ", p.top);
  ESM_REQUIRE(p.bottom >= 0, ErrorCode::InvalidArgument, "pad2d: bottom must be >= 0, got ", p.bottom);
  ESM_REQUIRE(p.left >= 0, ErrorCode::InvalidArgument, "pad2d: left must be >= 0, got ", p.left);
  ESM_REQUIRE(p.right >= 0, ErrorCode::InvalidArgument, "pad2d: right must be >= 0, got ", p.right);
  constexpr int64_t kMaxPad = int64_t(1) << 40;
  ESM_REQUIRE(p.top < kMaxPad && p.bottom < kMaxPad && p.left < kMaxPad && p.right < kMaxPad,
              ErrorCode::ResourceLimit, "pad2d: padding of 2^40 or more");
  return Shape{x[0], x[1], x[2] + p.top + p.bottom, x[3] + p.left + p.right};
}

// y[n, c, top + h, left + w] = x[n, c, h, w]; every other element is `value`.
inline void pad2d_ref(const Tensor& x, Tensor& y, const Pad2dParams& p) {
  require_f32(x, 4, "pad2d", "x");
  const Shape out = pad2d_output_shape(x.shape(), p);
  require_out(y, out, "pad2d");
  const int64_t NC = x.dim(0) * x.dim(1), H = x.dim(2), W = x.dim(3), OH = out[2], OW = out[3];
  const float* px = x.data<float>();
  float* py = y.data<float>();
  for (int64_t nc = 0; nc < NC; ++nc) {
    float* dst = py + nc * OH * OW;
    const float* src = px + nc * H * W;
    for (int64_t oh = 0; oh < OH; ++oh) {
      float* row = dst + oh * OW;
      const int64_t h = oh - p.top;
      if (h < 0 || h >= H) {
        for (int64_t ow = 0; ow < OW; ++ow) row[ow] = p.value;
        continue;
      }
      for (int64_t ow = 0; ow < p.left; ++ow) row[ow] = p.value;
      if (W) std::memcpy(row + p.left, src + h * W, static_cast<std::size_t>(W) * sizeof(float));
      for (int64_t ow = p.left + W; ow < OW; ++ow) row[ow] = p.value;
    }
  }
}

inline Tensor pad2d_ref(const Tensor& x, const Pad2dParams& p) {
  Tensor y = Tensor::zeros(pad2d_output_shape(x.shape(), p));
  pad2d_ref(x, y, p);
  return y;
}

// Dispatch entry point (today: the reference path).
inline void pad2d(const Tensor& x, Tensor& y, const Pad2dParams& p) { pad2d_ref(x, y, p); }

inline Tensor pad2d(const Tensor& x, const Pad2dParams& p) { return pad2d_ref(x, p); }

}  // namespace ops
}  // namespace esm
