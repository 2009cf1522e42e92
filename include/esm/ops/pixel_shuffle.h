// esm op: pixel shuffle (torch.nn.PixelShuffle) with an optional fused activation.
//
// PyTorch order: input channel c*r*r + i*r + j goes to output channel c,
// pixel (h*r + i, w*r + j). In the model, SiLU follows every pixel shuffle
// (act = SiLU fuses it).
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/pixel_shuffle.h directly"
#endif

namespace esm {
namespace ops {

struct PixelShuffleParams {
  int upscale = 2;                    // r
  Activation act = Activation::None;  // applied to every output element
};

// x [N, C*r*r, H, W] -> [N, C, H*r, W*r].
inline Shape pixel_shuffle_output_shape(const Shape& x, const PixelShuffleParams& p) {
  ESM_REQUIRE(x.rank() == 4, ErrorCode::ShapeMismatch, "pixel_shuffle: x must be [N, C*r*r, H, W], got ", x.str());
  ESM_REQUIRE(p.upscale >= 1, ErrorCode::InvalidArgument, "pixel_shuffle: upscale must be >= 1, got ", p.upscale);
  const int64_t r = p.upscale;
  ESM_REQUIRE(x[1] % (r * r) == 0, ErrorCode::ShapeMismatch, "pixel_shuffle: input channels (", x[1],
              ") must be divisible by upscale^2 (", r * r, ")");
  return Shape{x[0], x[1] / (r * r), checked_mul(x[2], r, "pixel_shuffle output height"),
               checked_mul(x[3], r, "pixel_shuffle output width")};
}

// y[n, c, h*r + i, w*r + j] = act(x[n, c*r*r + i*r + j, h, w]).
inline void pixel_shuffle_ref(const Tensor& x, Tensor& y, const PixelShuffleParams& p) {
  require_f32(x, 4, "pixel_shuffle", "x");
  const Shape out = pixel_shuffle_output_shape(x.shape(), p);
  require_out(y, out, "pixel_shuffle");
  const int64_t r = p.upscale;
  const int64_t N = out[0], C = out[1], H = x.dim(2), W = x.dim(3), OH = out[2], OW = out[3];
  const float* px = x.data<float>();
  float* py = y.data<float>();
  for (int64_t n = 0; n < N; ++n)
    for (int64_t c = 0; c < C; ++c)
      for (int64_t i = 0; i < r; ++i)
        for (int64_t j = 0; j < r; ++j) {
          const float* src = px + ((n * C + c) * r * r + i * r + j) * H * W;
          float* dst = py + (n * C + c) * OH * OW;
          for (int64_t h = 0; h < H; ++h)
            for (int64_t w = 0; w < W; ++w)
              dst[(h * r + i) * OW + w * r + j] = apply_activation(p.act, src[h * W + w]);
        }
}

inline Tensor pixel_shuffle_ref(const Tensor& x, const PixelShuffleParams& p) {
  Tensor y = Tensor::zeros(pixel_shuffle_output_shape(x.shape(), p));
  pixel_shuffle_ref(x, y, p);
  return y;
}

namespace detail {
// dst[w * R + j] = src[j * plane + w] for w < W, j < R.
template <int R>
inline void interleave_rows(float* ESM_RESTRICT dst, const float* ESM_RESTRICT src, int64_t plane, int64_t W) {
  for (int64_t w = 0; w < W; ++w)
    for (int j = 0; j < R; ++j) dst[w * R + j] = src[j * plane + w];
}
}  // namespace detail

// Fast path: one task per output row (OpenMP), the row interleaved from its
// r source rows, then the activation in place with the SIMD epilogue
// (simd::activation_inplace, as the conv fast paths: None/ReLU/ReLU6 exact,
// GELU/SiLU/Sigmoid within ~1e-6 of the scalar apply_activation).
inline void pixel_shuffle_fast(const Tensor& x, Tensor& y, const PixelShuffleParams& p = {}) {
  require_f32(x, 4, "pixel_shuffle", "x");
  const Shape out = pixel_shuffle_output_shape(x.shape(), p);
  require_out(y, out, "pixel_shuffle");
  const int64_t r = p.upscale;
  const int64_t N = out[0], C = out[1], H = x.dim(2), W = x.dim(3), OH = out[2], OW = out[3];
  const float* px = x.data<float>();
  float* py = y.data<float>();
  const int64_t rows = N * C * OH;
#if defined(_OPENMP)
#pragma omp parallel for schedule(static) if (rows * OW >= (int64_t(1) << 16))
#endif
  for (int64_t row = 0; row < rows; ++row) {
    const int64_t oh = row % OH, nc = row / OH;
    const int64_t h = oh / r, i = oh % r;
    float* dst = py + row * OW;
    const float* src = px + (nc * r * r + i * r) * H * W + h * W;  // sub-pixel j's plane is j * H * W further
    switch (r) {  // the network's factors: the r source rows interleaved with contiguous stores, vectorised
      case 2: detail::interleave_rows<2>(dst, src, H * W, W); break;
      case 4: detail::interleave_rows<4>(dst, src, H * W, W); break;
      default:
        for (int64_t j = 0; j < r; ++j)
          for (int64_t w = 0; w < W; ++w) dst[w * r + j] = src[j * H * W + w];
    }
    if (p.act != Activation::None) simd::activation_inplace(dst, OW, p.act);
  }
}

// Dispatch entry point: the fast path (pixel_shuffle_ref is the specification).
inline void pixel_shuffle(const Tensor& x, Tensor& y, const PixelShuffleParams& p = {}) { pixel_shuffle_fast(x, y, p); }

inline Tensor pixel_shuffle(const Tensor& x, const PixelShuffleParams& p = {}) {
  Tensor y = Tensor::zeros(pixel_shuffle_output_shape(x.shape(), p));
  pixel_shuffle(x, y, p);
  return y;
}

}  // namespace ops
}  // namespace esm
