// esm ops: stereo cost volumes (build_gwc_volume, build_norm_correlation_volume).
//
// For every disparity d in [0, max_disp) and pixel (y, x):
//   gwc:       V[n, g, d, y, x] = mean over the Cg = C / G channels c of group g
//                                 (channels g*Cg .. g*Cg + Cg - 1) of fL[c, y, x] * fR[c, y, x - d]
//   norm-corr: V[n, 0, d, y, x] = mean over all C channels of
//                                 (fL[c, y, x] / (|fL[:, y, x]| + eps)) * (fR[c, y, x - d] / (|fR[:, y, x - d]| + eps))
//              with |.| the L2 norm over all channels of that pixel.
// Both are 0 where x < d (so every d >= W gives an all-zero slice: max_disp
// may exceed the width).
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/cost_volume.h directly"
#endif

#include <algorithm>
#include <cmath>
#include <vector>

namespace esm {
namespace ops {

struct GwcVolumeParams {
  int64_t max_disp = 0;  // D, the number of disparities at the volume's resolution (must be set)
  int groups = 32;       // G; must divide C
};

struct NormCorrVolumeParams {
  int64_t max_disp = 0;  // D (must be set)
  float eps = 1e-5f;     // added to each pixel's L2 norm
};

namespace detail {
inline void cost_volume_check(const Shape& fl, const Shape& fr, int64_t max_disp, const char* op) {
  ESM_REQUIRE(fl.rank() == 4, ErrorCode::ShapeMismatch, op, ": fl must be [N, C, H, W], got ", fl.str());
  ESM_REQUIRE(fr == fl, ErrorCode::ShapeMismatch, op, ": fr ", fr.str(), " must have the shape of fl ", fl.str());
  ESM_REQUIRE(fl[1] >= 1, ErrorCode::InvalidArgument, op, ": features must have C >= 1, got ", fl.str());
  ESM_REQUIRE(max_disp >= 1, ErrorCode::InvalidArgument, op, ": max_disp must be >= 1, got ", max_disp);
  ESM_REQUIRE(max_disp <= (int64_t(1) << 20), ErrorCode::InvalidArgument, op, ": max_disp ", max_disp,
              " is absurdly large");
}
}  // namespace detail

// fl, fr [N, C, H, W] -> [N, G, D, H, W].
inline Shape gwc_volume_output_shape(const Shape& fl, const Shape& fr, const GwcVolumeParams& p) {
  detail::cost_volume_check(fl, fr, p.max_disp, "gwc_volume");
  ESM_REQUIRE(p.groups >= 1, ErrorCode::InvalidArgument, "gwc_volume: groups must be >= 1, got ", p.groups);
  ESM_REQUIRE(fl[1] % p.groups == 0, ErrorCode::ShapeMismatch, "gwc_volume: channels (", fl[1],
              ") must be divisible by groups (", p.groups, ")");
  return Shape{fl[0], static_cast<int64_t>(p.groups), p.max_disp, fl[2], fl[3]};
}

inline void gwc_volume_ref(const Tensor& fl, const Tensor& fr, Tensor& y, const GwcVolumeParams& p) {
  require_f32(fl, 4, "gwc_volume", "fl");
  require_f32(fr, 4, "gwc_volume", "fr");
  const Shape out = gwc_volume_output_shape(fl.shape(), fr.shape(), p);
  require_out(y, out, "gwc_volume");
  const int64_t N = fl.dim(0), C = fl.dim(1), H = fl.dim(2), W = fl.dim(3);
  const int64_t G = p.groups, Cg = C / G, D = p.max_disp, HW = H * W;
  const float* pl = fl.data<float>();
  const float* pr = fr.data<float>();
  float* py = y.data<float>();
  for (int64_t n = 0; n < N; ++n)
    for (int64_t g = 0; g < G; ++g) {
      const float* L = pl + (n * C + g * Cg) * HW;
      const float* R = pr + (n * C + g * Cg) * HW;
      for (int64_t d = 0; d < D; ++d) {
        float* V = py + ((n * G + g) * D + d) * HW;
        for (int64_t h = 0; h < H; ++h)
          for (int64_t x = 0; x < W; ++x) {
            if (x < d) {
              V[h * W + x] = 0.0f;
              continue;
            }
            double s = 0.0;
            for (int64_t c = 0; c < Cg; ++c) {
              const float prod = L[c * HW + h * W + x] * R[c * HW + h * W + x - d];
              s += prod;
            }
            V[h * W + x] = static_cast<float>(s) / static_cast<float>(Cg);
          }
      }
    }
}

inline Tensor gwc_volume_ref(const Tensor& fl, const Tensor& fr, const GwcVolumeParams& p) {
  Tensor y = Tensor::zeros(gwc_volume_output_shape(fl.shape(), fr.shape(), p));
  gwc_volume_ref(fl, fr, y, p);
  return y;
}

namespace detail {
// This thread's accumulator row for correlate_plane: W doubles, kept
// between calls (no allocation in steady state).
inline double* correlate_acc(int64_t W) {
  thread_local std::vector<double> acc;
  if (acc.size() < static_cast<std::size_t>(W > 0 ? W : 1)) acc.resize(static_cast<std::size_t>(W > 0 ? W : 1));
  return acc.data();
}
// One disparity plane d of a correlation volume, the reference's
// arithmetic in a vectorisable order: V[h, x] = float(sum over c < chans,
// in order, in double, of the float products L[c, h, x] * R[c, h, x - d])
// / chans, 0 where x < d. L, R: [chans, H, W] planes HW apart; acc: W
// doubles of scratch; V: [H, W].
inline void correlate_plane(const float* L, const float* R, int64_t chans, int64_t H, int64_t W, int64_t d,
                            double* acc, float* V) {
  const int64_t HW = H * W, x0 = d < W ? d : W, nx = W - x0;
  for (int64_t h = 0; h < H; ++h) {
    float* Vr = V + h * W;
    for (int64_t x = 0; x < x0; ++x) Vr[x] = 0.0f;
    if (nx <= 0) continue;
    for (int64_t x = 0; x < nx; ++x) acc[x] = 0.0;
    for (int64_t c = 0; c < chans; ++c) {
      const float* Lr = L + c * HW + h * W + x0;
      const float* Rr = R + c * HW + h * W;  // x - d, x >= d
      for (int64_t x = 0; x < nx; ++x) {
        const float prod = Lr[x] * Rr[x];
        acc[x] += prod;
      }
    }
    for (int64_t x = 0; x < nx; ++x) Vr[x0 + x] = static_cast<float>(acc[x]) / static_cast<float>(chans);
  }
}
}  // namespace detail

// Fast path: the reference's arithmetic (float products, summed in double in
// channel order, one rounding, then / Cg) reorganised so that it vectorises:
// one task per (n, g, d) plane (OpenMP), per row a double accumulator row
// over x, channels outermost. Bit-identical to gwc_volume_ref.
//
// gwc_volume_slices computes only the disparities d0 .. d0 + nd - 1 into
// y [N, G, nd, H, W] (slice j holds disparity d0 + j; a disparity outside
// [0, max_disp) gives zeros, as the zero padding of a following 3-d conv
// along D): the cost stem builds the volume a few slices at a time straight
// into its convolution's input, so the whole volume is never stored.
inline void gwc_volume_slices(const Tensor& fl, const Tensor& fr, Tensor& y, int64_t d0, const GwcVolumeParams& p) {
  require_f32(fl, 4, "gwc_volume", "fl");
  require_f32(fr, 4, "gwc_volume", "fr");
  const Shape full = gwc_volume_output_shape(fl.shape(), fr.shape(), p);
  require_f32(y, 5, "gwc_volume", "y");
  const int64_t nd = y.dim(2);
  ESM_REQUIRE(y.dim(0) == full[0] && y.dim(1) == full[1] && y.dim(3) == full[3] && y.dim(4) == full[4],
              ErrorCode::ShapeMismatch, "gwc_volume: slices output has shape ", y.shape().str(), ", expected ",
              Shape{full[0], full[1], nd, full[3], full[4]}.str());
  const int64_t N = fl.dim(0), C = fl.dim(1), H = fl.dim(2), W = fl.dim(3);
  const int64_t G = p.groups, Cg = C / G, D = p.max_disp, HW = H * W;
  const float* pl = fl.data<float>();
  const float* pr = fr.data<float>();
  float* py = y.data<float>();
  const int64_t planes = N * G * nd;
#if defined(_OPENMP)
#pragma omp parallel if (planes * HW * Cg >= (int64_t(1) << 16))
#endif
  {
    double* acc = detail::correlate_acc(W);
#if defined(_OPENMP)
#pragma omp for schedule(dynamic, 1) nowait  // the region's end is the barrier
#endif
    for (int64_t t = 0; t < planes; ++t) {
      const int64_t j = t % nd, g = (t / nd) % G, n = t / (nd * G);
      const int64_t d = d0 + j;
      float* V = py + t * HW;
      if (d < 0 || d >= D) {
        std::fill(V, V + HW, 0.0f);
        continue;
      }
      detail::correlate_plane(pl + (n * C + g * Cg) * HW, pr + (n * C + g * Cg) * HW, Cg, H, W, d, acc, V);
    }
  }
}

inline void gwc_volume_fast(const Tensor& fl, const Tensor& fr, Tensor& y, const GwcVolumeParams& p) {
  require_out(y, gwc_volume_output_shape(fl.shape(), fr.shape(), p), "gwc_volume");
  gwc_volume_slices(fl, fr, y, 0, p);
}

// Dispatch entry point: the fast path (gwc_volume_ref is the specification).
inline void gwc_volume(const Tensor& fl, const Tensor& fr, Tensor& y, const GwcVolumeParams& p) {
  gwc_volume_fast(fl, fr, y, p);
}

inline Tensor gwc_volume(const Tensor& fl, const Tensor& fr, const GwcVolumeParams& p) {
  Tensor y = Tensor::zeros(gwc_volume_output_shape(fl.shape(), fr.shape(), p));
  gwc_volume(fl, fr, y, p);
  return y;
}

// fl, fr [N, C, H, W] -> [N, 1, D, H, W].
inline Shape norm_corr_volume_output_shape(const Shape& fl, const Shape& fr, const NormCorrVolumeParams& p) {
  detail::cost_volume_check(fl, fr, p.max_disp, "norm_corr_volume");
  ESM_REQUIRE(std::isfinite(p.eps) && p.eps > 0.0f, ErrorCode::InvalidArgument,
              "norm_corr_volume: eps must be finite and > 0, got ", p.eps);
  return Shape{fl[0], 1, p.max_disp, fl[2], fl[3]};
}

namespace detail {
// f / (|f| + eps) per pixel, |f| the L2 norm over channels: [C, H*W] -> [C, H*W].
inline void normalize_pixels(const float* f, int64_t C, int64_t HW, float eps, float* out) {
  for (int64_t i = 0; i < HW; ++i) {
    double s = 0.0;
    for (int64_t c = 0; c < C; ++c) s += static_cast<double>(f[c * HW + i]) * f[c * HW + i];
    const float denom = static_cast<float>(std::sqrt(s)) + eps;
    for (int64_t c = 0; c < C; ++c) out[c * HW + i] = f[c * HW + i] / denom;
  }
}
}  // namespace detail

inline void norm_corr_volume_ref(const Tensor& fl, const Tensor& fr, Tensor& y, const NormCorrVolumeParams& p) {
  require_f32(fl, 4, "norm_corr_volume", "fl");
  require_f32(fr, 4, "norm_corr_volume", "fr");
  const Shape out = norm_corr_volume_output_shape(fl.shape(), fr.shape(), p);
  require_out(y, out, "norm_corr_volume");
  const int64_t N = fl.dim(0), C = fl.dim(1), H = fl.dim(2), W = fl.dim(3), D = p.max_disp, HW = H * W;
  std::vector<float> nl(static_cast<std::size_t>(C * HW)), nr(static_cast<std::size_t>(C * HW));
  float* py = y.data<float>();
  for (int64_t n = 0; n < N; ++n) {
    detail::normalize_pixels(fl.data<float>() + n * C * HW, C, HW, p.eps, nl.data());
    detail::normalize_pixels(fr.data<float>() + n * C * HW, C, HW, p.eps, nr.data());
    for (int64_t d = 0; d < D; ++d) {
      float* V = py + (n * D + d) * HW;
      for (int64_t h = 0; h < H; ++h)
        for (int64_t x = 0; x < W; ++x) {
          if (x < d) {
            V[h * W + x] = 0.0f;
            continue;
          }
          double s = 0.0;
          for (int64_t c = 0; c < C; ++c) {
            const float prod = nl[static_cast<std::size_t>(c * HW + h * W + x)] *
                               nr[static_cast<std::size_t>(c * HW + h * W + x - d)];
            s += prod;
          }
          V[h * W + x] = static_cast<float>(s) / static_cast<float>(C);
        }
    }
  }
}

inline Tensor norm_corr_volume_ref(const Tensor& fl, const Tensor& fr, const NormCorrVolumeParams& p) {
  Tensor y = Tensor::zeros(norm_corr_volume_output_shape(fl.shape(), fr.shape(), p));
  norm_corr_volume_ref(fl, fr, y, p);
  return y;
}

namespace detail {
// normalize_pixels' arithmetic (per pixel: the double sum of squares in
// channel order, one float sqrt + eps, one float division per value)
// reorganised to run along pixels, channels outermost, so that it reads
// each channel plane in order and vectorises: bit-identical. `acc`, `denom`:
// HW doubles and floats of scratch.
inline void normalize_pixels_rows(const float* f, int64_t C, int64_t HW, float eps, float* out, double* acc,
                                  float* denom) {
  for (int64_t i = 0; i < HW; ++i) acc[i] = 0.0;
  for (int64_t c = 0; c < C; ++c) {
    const float* fc = f + c * HW;
    // a float times a float is exact in double: contracting this into an
    // FMA cannot change the sum
    for (int64_t i = 0; i < HW; ++i) acc[i] += static_cast<double>(fc[i]) * fc[i];
  }
  for (int64_t i = 0; i < HW; ++i) denom[i] = static_cast<float>(std::sqrt(acc[i])) + eps;
  for (int64_t c = 0; c < C; ++c) {
    const float* fc = f + c * HW;
    float* oc = out + c * HW;
    for (int64_t i = 0; i < HW; ++i) oc[i] = fc[i] / denom[i];
  }
}
}  // namespace detail

// Disparities d0 .. d0 + nd - 1 only, into y [N, 1, nd, H, W] (zeros for a
// disparity outside [0, max_disp)), with the reference's arithmetic
// (bit-identical to the matching slices of norm_corr_volume_ref), laid out
// as gwc_volume_slices: the features normalised once per image (channels
// outermost), then one task per disparity plane (OpenMP), per row a double
// accumulator row over x, channels outermost. The normalised features
// live in the calling thread's scratch, kept between calls.
inline void norm_corr_volume_slices(const Tensor& fl, const Tensor& fr, Tensor& y, int64_t d0,
                                    const NormCorrVolumeParams& p) {
  require_f32(fl, 4, "norm_corr_volume", "fl");
  require_f32(fr, 4, "norm_corr_volume", "fr");
  const Shape full = norm_corr_volume_output_shape(fl.shape(), fr.shape(), p);
  require_f32(y, 5, "norm_corr_volume", "y");
  const int64_t nd = y.dim(2);
  ESM_REQUIRE(y.dim(0) == full[0] && y.dim(1) == 1 && y.dim(3) == full[3] && y.dim(4) == full[4],
              ErrorCode::ShapeMismatch, "norm_corr_volume: slices output has shape ", y.shape().str(), ", expected ",
              Shape{full[0], 1, nd, full[3], full[4]}.str());
  const int64_t N = fl.dim(0), C = fl.dim(1), H = fl.dim(2), W = fl.dim(3), D = p.max_disp, HW = H * W;
  thread_local std::vector<float> nl, nr;
  thread_local std::vector<double> norms;
  thread_local std::vector<float> denom;
  if (nl.size() < static_cast<std::size_t>(C * HW)) {
    nl.resize(static_cast<std::size_t>(C * HW));
    nr.resize(static_cast<std::size_t>(C * HW));
  }
  if (norms.size() < static_cast<std::size_t>(HW)) {
    norms.resize(static_cast<std::size_t>(HW));
    denom.resize(static_cast<std::size_t>(HW));
  }
  const float* L = nl.data();
  const float* R = nr.data();
  float* py = y.data<float>();
  for (int64_t n = 0; n < N; ++n) {
    detail::normalize_pixels_rows(fl.data<float>() + n * C * HW, C, HW, p.eps, nl.data(), norms.data(), denom.data());
    detail::normalize_pixels_rows(fr.data<float>() + n * C * HW, C, HW, p.eps, nr.data(), norms.data(), denom.data());
    float* Vn = py + n * nd * HW;
#if defined(_OPENMP)
#pragma omp parallel if (nd * HW * C >= (int64_t(1) << 16))
#endif
    {
      double* acc = detail::correlate_acc(W);
#if defined(_OPENMP)
#pragma omp for schedule(dynamic, 1) nowait  // the region's end is the barrier
#endif
      for (int64_t j = 0; j < nd; ++j) {
        const int64_t d = d0 + j;
        float* V = Vn + j * HW;
        if (d < 0 || d >= D) {
          std::fill(V, V + HW, 0.0f);
          continue;
        }
        detail::correlate_plane(L, R, C, H, W, d, acc, V);
      }
    }
  }
}

// Dispatch entry point: the reference's arithmetic, without per-call allocations.
inline void norm_corr_volume(const Tensor& fl, const Tensor& fr, Tensor& y, const NormCorrVolumeParams& p) {
  require_out(y, norm_corr_volume_output_shape(fl.shape(), fr.shape(), p), "norm_corr_volume");
  norm_corr_volume_slices(fl, fr, y, 0, p);
}

inline Tensor norm_corr_volume(const Tensor& fl, const Tensor& fr, const NormCorrVolumeParams& p) {
  return norm_corr_volume_ref(fl, fr, p);
}

}  // namespace ops
}  // namespace esm
