// esm CUDA backend: data movement bodies (concat, crop, pad, the input
// image normalisation), one output element per call.
#pragma once

#include "common.cuh"

namespace esm {
namespace cuda {
namespace dev {

// One input of a concat: x viewed as [outer, inner_x] goes to the columns
// [offset, offset + inner_x) of y viewed as [outer, inner_y].
struct ConcatDesc {
  int64_t outer = 1, inner_x = 1, inner_y = 1, offset = 0;
};

template <typename T>
ESM_HD void concat_body(const T* x, T* y, const ConcatDesc& d, int64_t i) {
  const int64_t o = i / d.inner_x, r = i % d.inner_x;
  y[o * d.inner_y + d.offset + r] = x[i];
}

// y = x[s0:s0+e0, ...] (rank <= 5): `in` the shape of x, `out` of y.
struct CropDesc {
  int rank = 1;
  int64_t in[5] = {1, 1, 1, 1, 1}, out[5] = {1, 1, 1, 1, 1}, start[5] = {0, 0, 0, 0, 0};
};

template <typename T>
ESM_HD void crop_body(const T* x, T* y, const CropDesc& d, int64_t i) {
  int64_t r = i, off = 0, stride = 1;
  for (int k = d.rank - 1; k >= 0; --k) {
    const int64_t c = r % d.out[k];
    r /= d.out[k];
    off += (c + d.start[k]) * stride;
    stride *= d.in[k];
  }
  y[i] = x[off];
}

// F.pad(x, (left, right, top, bottom), value): x [N, C, H, W].
struct Pad2dDesc {
  int64_t nc = 1, h = 1, w = 1, top = 0, left = 0, out_h = 1, out_w = 1;
  float value = 0.0f;
};

template <typename T>
ESM_HD void pad2d_body(const T* x, T* y, const Pad2dDesc& d, int64_t i) {
  const int64_t ow = i % d.out_w, oh = (i / d.out_w) % d.out_h, nc = i / (d.out_w * d.out_h);
  const int64_t h = oh - d.top, w = ow - d.left;
  if (h < 0 || h >= d.h || w < 0 || w >= d.w) st(y, i, d.value);
  else y[i] = x[(nc * d.h + h) * d.w + w];
}

// An 8-bit HWC image (1, 3 or 4 channels) into rows [top, top + h),
// columns [0, w) of a zero-filled [3, Hp, Wp] float plane set, ImageNet
// normalisation in float32 exactly as esm::detail::normalise_into:
// (p / 255 - mean) / std.
struct NormalizeDesc {
  int h = 1, w = 1, channels = 3, out_h = 1, out_w = 1, top = 0;
};

ESM_HD float imagenet_mean(int c) { return c == 0 ? 0.485f : (c == 1 ? 0.456f : 0.406f); }
ESM_HD float imagenet_std(int c) { return c == 0 ? 0.229f : (c == 1 ? 0.224f : 0.225f); }

template <typename T>
ESM_HD void normalize_body(const uint8_t* img, T* y, const NormalizeDesc& d, int64_t i) {
  const int x = static_cast<int>(i % d.out_w);
  const int row = static_cast<int>((i / d.out_w) % d.out_h);
  const int c = static_cast<int>(i / (int64_t(d.out_w) * d.out_h));
  const int yy = row - d.top;
  float v = 0.0f;
  if (yy >= 0 && yy < d.h && x < d.w) {
    const int sc = d.channels == 1 ? 0 : c;
    const float p = static_cast<float>(img[(int64_t(yy) * d.w + x) * d.channels + sc]) / 255.0f;
    v = (p - imagenet_mean(c)) / imagenet_std(c);
  }
  st(y, i, v);
}

}  // namespace dev
}  // namespace cuda
}  // namespace esm
