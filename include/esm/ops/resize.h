// esm op: spatial resize, bit-for-bit PyTorch 1.13's F.interpolate on CPU
// (mode='nearest', and mode='bilinear' with align_corners=False).
//
// Source coordinates, per spatial dim (in = input size, out = output size),
// with PyTorch's precisions and operation order (measured on torch 1.13:
// every in <= 40 against out <= 90 (bilinear) / 130 (nearest) and 14 scale
// factors, and ~3700 random N, C, H, W, size/scale configurations, bit-exact):
//   scale = 1 / scale_factor   when interpolate(scale_factor=...)  [resize_scale]
//         = float(in) / out    when interpolate(size=...)          [resize]
//   nearest:  out == in     -> src = dst
//             out == 2 * in -> src = dst >> 1
//             otherwise     -> src = min(floor(float(dst) * scale), in - 1)
//   bilinear: out == in     -> src = dst (copy)
//             otherwise     -> s = max(0, scale * (dst + 0.5) - 0.5) in double
//                              (scale itself is the float32 above),
//                              i0 = floor(s), i1 = min(i0 + 1, in - 1),
//                              l1 = float(s - i0), l0 = 1 - l1 (float32)
//             combination, two kernels as in PyTorch:
//             C == 1 or H == W == 1 (x is channels-last contiguous too, and
//             PyTorch takes its channels-last kernel; every disparity map):
//               w_ab = float(l_a^h * l_b^w); y = float(sum of the 4 x * w_ab in double)
//             otherwise (separable kernel, float32 with FMA):
//               t_a = fma(x[ia_h, i0w], l0w, x[ia_h, i1w] * l1w)  (a = 0, 1)
//               y   = fma(t0, l0h, t1 * l1h)
// With scale_factor the output size is floor(in * scale_factor) (in double).
// For integer factors (2, 4: the model's bilinear upsampling) both rules
// agree; for others (and for nearest's special cases) they do not, which is
// why resize and resize_scale are separate entry points.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/resize.h directly"
#endif

#include <algorithm>
#include <cmath>
#include <vector>

namespace esm {
namespace ops {

enum class ResizeMode : uint8_t { Nearest = 0, Bilinear };

inline const char* resize_mode_name(ResizeMode m) { return m == ResizeMode::Nearest ? "nearest" : "bilinear"; }

struct ResizeParams {
  int64_t out_h = 0, out_w = 0;  // output size (interpolate's size=(out_h, out_w))
  ResizeMode mode = ResizeMode::Nearest;
};

namespace detail {

// Source index/weights of one spatial dimension. scale_factor <= 0: size= rule.
struct ResizeAxis {
  std::vector<int64_t> i0, i1;
  std::vector<float> l0, l1;
};

inline float resize_axis_scale(int64_t in, int64_t out, double scale_factor) {
  return scale_factor > 0.0 ? static_cast<float>(1.0 / scale_factor)
                            : static_cast<float>(in) / static_cast<float>(out);
}

// Fills `a` (its vectors keep their storage: a reused ResizeAxis allocates nothing in steady state).
inline void resize_axis_into(ResizeAxis& a, int64_t in, int64_t out, double scale_factor, ResizeMode mode) {
  const std::size_t n = static_cast<std::size_t>(out);
  a.i0.resize(n);
  a.i1.resize(n);
  a.l0.assign(n, 1.0f);
  a.l1.assign(n, 0.0f);
  const float scale = resize_axis_scale(in, out, scale_factor);
  for (int64_t dst = 0; dst < out; ++dst) {
    const std::size_t k = static_cast<std::size_t>(dst);
    if (mode == ResizeMode::Nearest) {
      int64_t src;
      if (out == in) {
        src = dst;
      } else if (out == 2 * in) {
        src = dst >> 1;
      } else {
        src = std::min(static_cast<int64_t>(std::floor(static_cast<float>(dst) * scale)), in - 1);
      }
      a.i0[k] = a.i1[k] = src;
    } else if (out == in) {
      a.i0[k] = a.i1[k] = dst;
    } else {
      // float32 scale, source coordinate in double (measured on PyTorch 1.13:
      // a float32 coordinate differs from its weights in ~1/3 of the cases).
      double s = static_cast<double>(scale) * (static_cast<double>(dst) + 0.5) - 0.5;
      if (s < 0.0) s = 0.0;
      const int64_t i0 = static_cast<int64_t>(s);
      a.i0[k] = i0;
      a.i1[k] = i0 < in - 1 ? i0 + 1 : i0;
      const float l1 = static_cast<float>(std::min(std::max(s - static_cast<double>(i0), 0.0), 1.0));
      a.l1[k] = l1;
      a.l0[k] = 1.0f - l1;
    }
  }
}

inline ResizeAxis resize_axis(int64_t in, int64_t out, double scale_factor, ResizeMode mode) {
  ResizeAxis a;
  resize_axis_into(a, in, out, scale_factor, mode);
  return a;
}

// x [N, C, H, W] -> y [N, C, OH, OW] with the given per-axis scale factors (<= 0: size rule).
// `parallel`: output rows shared out over OpenMP threads (the fast entry
// points; every row is computed exactly as in the serial reference loop).
inline void resize_impl(const Tensor& x, Tensor& y, double sf_h, double sf_w, ResizeMode mode, bool parallel = false) {
  const int64_t NC = x.dim(0) * x.dim(1), H = x.dim(2), W = x.dim(3), OH = y.dim(2), OW = y.dim(3);
  // PyTorch takes its channels-last kernel when x is also channels-last
  // contiguous, i.e. C == 1 (every disparity map) or H == W == 1.
  const bool channels_last = x.dim(1) == 1 || H * W == 1;
  thread_local ResizeAxis tl_ah, tl_aw;  // this thread's, reused (named through references below)
  resize_axis_into(tl_ah, H, OH, sf_h, mode);
  resize_axis_into(tl_aw, W, OW, sf_w, mode);
  const ResizeAxis& ah = tl_ah;
  const ResizeAxis& aw = tl_aw;
  const float* px = x.data<float>();
  float* py = y.data<float>();
  const int64_t rows = NC * OH;
  (void)parallel;
#if defined(_OPENMP)
#pragma omp parallel for schedule(static) if (parallel && rows * OW >= (int64_t(1) << 16))
#endif
  for (int64_t rr = 0; rr < rows; ++rr) {
    const int64_t nc = rr / OH, oh = rr % OH;
    const float* src = px + nc * H * W;
    float* dst = py + nc * OH * OW;
    {
      const std::size_t kh = static_cast<std::size_t>(oh);
      const float* r0 = src + ah.i0[kh] * W;
      const float* r1 = src + ah.i1[kh] * W;
      float* row = dst + oh * OW;
      if (mode == ResizeMode::Nearest) {
        for (int64_t ow = 0; ow < OW; ++ow) row[ow] = r0[aw.i0[static_cast<std::size_t>(ow)]];
        continue;
      }
      const float lh0 = ah.l0[kh], lh1 = ah.l1[kh];
      for (int64_t ow = 0; ow < OW; ++ow) {
        const std::size_t kw = static_cast<std::size_t>(ow);
        const int64_t w0 = aw.i0[kw], w1 = aw.i1[kw];
        const float lw0 = aw.l0[kw], lw1 = aw.l1[kw];
        if (channels_last) {
          const float w00 = lh0 * lw0, w01 = lh0 * lw1, w10 = lh1 * lw0, w11 = lh1 * lw1;
          const double acc = static_cast<double>(r0[w0]) * w00 + static_cast<double>(r0[w1]) * w01 +
                             static_cast<double>(r1[w0]) * w10 + static_cast<double>(r1[w1]) * w11;
          row[ow] = static_cast<float>(acc);
        } else {
          const float t0 = std::fma(r0[w0], lw0, r0[w1] * lw1);
          const float t1 = std::fma(r1[w0], lw0, r1[w1] * lw1);
          row[ow] = std::fma(t0, lh0, t1 * lh1);
        }
      }
    }
  }
}

inline void resize_check_input(const Shape& x, const char* op) {
  ESM_REQUIRE(x.rank() == 4, ErrorCode::ShapeMismatch, op, ": x must be [N, C, H, W], got ", x.str());
  ESM_REQUIRE(x[2] >= 1 && x[3] >= 1, ErrorCode::InvalidArgument, op, ": x must have H, W >= 1, got ", x.str());
}

inline void resize_check_mode(ResizeMode m, const char* op) {
  ESM_REQUIRE(m == ResizeMode::Nearest || m == ResizeMode::Bilinear, ErrorCode::InvalidArgument, op,
              ": mode must be Nearest or Bilinear, got ", static_cast<int>(m));
}

}  // namespace detail

// x [N, C, H, W] -> [N, C, out_h, out_w]   (F.interpolate(x, size=(out_h, out_w), mode=...)).
inline Shape resize_output_shape(const Shape& x, const ResizeParams& p) {
  detail::resize_check_input(x, "resize");
  detail::resize_check_mode(p.mode, "resize");
  ESM_REQUIRE(p.out_h >= 1, ErrorCode::InvalidArgument, "resize: out_h must be >= 1, got ", p.out_h);
  ESM_REQUIRE(p.out_w >= 1, ErrorCode::InvalidArgument, "resize: out_w must be >= 1, got ", p.out_w);
  return Shape{x[0], x[1], p.out_h, p.out_w};
}

inline void resize_ref(const Tensor& x, Tensor& y, const ResizeParams& p) {
  require_f32(x, 4, "resize", "x");
  const Shape out = resize_output_shape(x.shape(), p);
  require_out(y, out, "resize");
  ESM_REQUIRE(x.data<float>() != y.data<float>(), ErrorCode::InvalidArgument, "resize: y must not alias x");
  detail::resize_impl(x, y, 0.0, 0.0, p.mode);
}

inline Tensor resize_ref(const Tensor& x, const ResizeParams& p) {
  Tensor y = Tensor::zeros(resize_output_shape(x.shape(), p));
  resize_ref(x, y, p);
  return y;
}

// Dispatch entry point: the reference computation with its output rows in
// parallel (OpenMP): bit-identical to resize_ref.
inline void resize(const Tensor& x, Tensor& y, const ResizeParams& p) {
  require_f32(x, 4, "resize", "x");
  const Shape out = resize_output_shape(x.shape(), p);
  require_out(y, out, "resize");
  ESM_REQUIRE(x.data<float>() != y.data<float>(), ErrorCode::InvalidArgument, "resize: y must not alias x");
  detail::resize_impl(x, y, 0.0, 0.0, p.mode, /*parallel=*/true);
}

inline Tensor resize(const Tensor& x, const ResizeParams& p) { return resize_ref(x, p); }

// x [N, C, H, W] -> [N, C, floor(H * scale), floor(W * scale)]
// (F.interpolate(x, scale_factor=scale, mode=..., align_corners=False)).
inline Shape resize_scale_output_shape(const Shape& x, double scale, ResizeMode mode = ResizeMode::Bilinear) {
  detail::resize_check_input(x, "resize_scale");
  detail::resize_check_mode(mode, "resize_scale");
  ESM_REQUIRE(std::isfinite(scale) && scale > 0.0 && scale <= 1e6, ErrorCode::InvalidArgument,
              "resize_scale: scale must be finite and in (0, 1e6], got ", scale);
  const int64_t oh = static_cast<int64_t>(static_cast<double>(x[2]) * scale);
  const int64_t ow = static_cast<int64_t>(static_cast<double>(x[3]) * scale);
  ESM_REQUIRE(oh >= 1 && ow >= 1, ErrorCode::InvalidArgument, "resize_scale: scale ", scale, " turns ", x.str(),
              " into an empty output");
  return Shape{x[0], x[1], oh, ow};
}

inline void resize_scale_ref(const Tensor& x, Tensor& y, double scale, ResizeMode mode = ResizeMode::Bilinear) {
  require_f32(x, 4, "resize_scale", "x");
  const Shape out = resize_scale_output_shape(x.shape(), scale, mode);
  require_out(y, out, "resize_scale");
  ESM_REQUIRE(x.data<float>() != y.data<float>(), ErrorCode::InvalidArgument, "resize_scale: y must not alias x");
  detail::resize_impl(x, y, scale, scale, mode);
}

inline Tensor resize_scale_ref(const Tensor& x, double scale, ResizeMode mode = ResizeMode::Bilinear) {
  Tensor y = Tensor::zeros(resize_scale_output_shape(x.shape(), scale, mode));
  resize_scale_ref(x, y, scale, mode);
  return y;
}

// Dispatch entry point: as resize_scale_ref, output rows in parallel (bit-identical).
inline void resize_scale(const Tensor& x, Tensor& y, double scale, ResizeMode mode = ResizeMode::Bilinear) {
  require_f32(x, 4, "resize_scale", "x");
  const Shape out = resize_scale_output_shape(x.shape(), scale, mode);
  require_out(y, out, "resize_scale");
  ESM_REQUIRE(x.data<float>() != y.data<float>(), ErrorCode::InvalidArgument, "resize_scale: y must not alias x");
  detail::resize_impl(x, y, scale, scale, mode, /*parallel=*/true);
}

inline Tensor resize_scale(const Tensor& x, double scale, ResizeMode mode = ResizeMode::Bilinear) {
  return resize_scale_ref(x, scale, mode);
}

}  // namespace ops
}  // namespace esm
