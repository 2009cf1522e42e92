// esm CUDA backend: resize (nearest; bilinear with align_corners=False),
// one output element per call, bit-for-bit the CPU reference
// (ops::detail::resize_axis / resize_impl, which match PyTorch 1.13): the
// same float32 scale, the same double-precision source coordinate, the
// same two combination kernels.
#pragma once

#include "common.cuh"

namespace esm {
namespace cuda {
namespace dev {

struct ResizeDesc {
  int64_t nc = 1, in_h = 1, in_w = 1, out_h = 1, out_w = 1;
  float scale_h = 1.0f, scale_w = 1.0f;  // ops::detail::resize_axis_scale of each axis
  int bilinear = 0;
  int channels_last = 0;  // C == 1 or H == W == 1: PyTorch's channels-last kernel
};

struct ResizeTap {
  int64_t i0, i1;
  float l0, l1;
};

ESM_HD ResizeTap resize_tap(int64_t in, int64_t out, float scale, int bilinear, int64_t dst) {
  ResizeTap t;
  t.l0 = 1.0f;
  t.l1 = 0.0f;
  if (!bilinear) {
    int64_t src;
    if (out == in) src = dst;
    else if (out == 2 * in) src = dst >> 1;
    else src = min_of<int64_t>(static_cast<int64_t>(floor_f(static_cast<float>(dst) * scale)), in - 1);
    t.i0 = t.i1 = src;
  } else if (out == in) {
    t.i0 = t.i1 = dst;
  } else {
    double s = static_cast<double>(scale) * (static_cast<double>(dst) + 0.5) - 0.5;
    if (s < 0.0) s = 0.0;
    const int64_t i0 = static_cast<int64_t>(s);
    t.i0 = i0;
    t.i1 = i0 < in - 1 ? i0 + 1 : i0;
    const double f = min_of(max_of(s - static_cast<double>(i0), 0.0), 1.0);
    t.l1 = static_cast<float>(f);
    t.l0 = 1.0f - t.l1;
  }
  return t;
}

template <typename T>
ESM_HD void resize_body(const T* x, T* y, const ResizeDesc& d, int64_t idx) {
  const int64_t ow = idx % d.out_w;
  const int64_t oh = (idx / d.out_w) % d.out_h;
  const int64_t nc = idx / (d.out_w * d.out_h);
  const T* src = x + nc * d.in_h * d.in_w;
  const ResizeTap th = resize_tap(d.in_h, d.out_h, d.scale_h, d.bilinear, oh);
  const ResizeTap tw = resize_tap(d.in_w, d.out_w, d.scale_w, d.bilinear, ow);
  const T* r0 = src + th.i0 * d.in_w;
  const T* r1 = src + th.i1 * d.in_w;
  if (!d.bilinear) {
    st(y, idx, ld(r0, tw.i0));
    return;
  }
  if (d.channels_last) {
    const float w00 = th.l0 * tw.l0, w01 = th.l0 * tw.l1, w10 = th.l1 * tw.l0, w11 = th.l1 * tw.l1;
    const double acc = static_cast<double>(ld(r0, tw.i0)) * w00 + static_cast<double>(ld(r0, tw.i1)) * w01 +
                       static_cast<double>(ld(r1, tw.i0)) * w10 + static_cast<double>(ld(r1, tw.i1)) * w11;
    st(y, idx, static_cast<float>(acc));
  } else {
    const float t0 = fma_f(ld(r0, tw.i0), tw.l0, ld(r0, tw.i1) * tw.l1);
    const float t1 = fma_f(ld(r1, tw.i0), tw.l0, ld(r1, tw.i1) * tw.l1);
    st(y, idx, fma_f(t0, th.l0, t1 * th.l1));
  }
}

}  // namespace dev
}  // namespace cuda
}  // namespace esm
