// esm op: squeeze-and-excitation, as in timm's efficientnet blocks.
//
//   s = mean over H, W of x                 [N, C, 1, 1]
//   r = act(conv1x1(s, w_reduce) + b_reduce)  [N, R, 1, 1]   (act = SiLU)
//   e = gate(conv1x1(r, w_expand) + b_expand) [N, C, 1, 1]   (gate = sigmoid)
//   y = x * e                                 [N, C, H, W]
//
// The two 1x1 convolutions act on a single pixel, so they are plain
// matrix-vector products written out here (no dependency on conv2d.h).
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/squeeze_excite.h directly"
#endif

#include <vector>

namespace esm {
namespace ops {

struct SqueezeExciteParams {
  Activation act = Activation::SiLU;      // after the reduce conv
  Activation gate = Activation::Sigmoid;  // after the expand conv
};

// x [N, C, H, W], w_reduce [R, C, 1, 1], w_expand [C, R, 1, 1] -> [N, C, H, W].
inline Shape squeeze_excite_output_shape(const Shape& x, const Shape& w_reduce, const Shape& w_expand,
                                         const SqueezeExciteParams& /*p*/) {
  ESM_REQUIRE(x.rank() == 4, ErrorCode::ShapeMismatch, "squeeze_excite: x must be [N, C, H, W], got ", x.str());
  ESM_REQUIRE(x[2] >= 1 && x[3] >= 1, ErrorCode::InvalidArgument,
              "squeeze_excite: x must have H, W >= 1 (the mean over H, W is undefined), got ", x.str());
  ESM_REQUIRE(w_reduce.rank() == 4 && w_reduce[1] == x[1] && w_reduce[2] == 1 && w_reduce[3] == 1 &&
                  w_reduce[0] >= 1,
              ErrorCode::ShapeMismatch, "squeeze_excite: w_reduce must be [R, ", x[1], ", 1, 1] with R >= 1, got ",
              w_reduce.str());
  ESM_REQUIRE(w_expand.rank() == 4 && w_expand[0] == x[1] && w_expand[1] == w_reduce[0] && w_expand[2] == 1 &&
                  w_expand[3] == 1,
              ErrorCode::ShapeMismatch, "squeeze_excite: w_expand must be [", x[1], ", ", w_reduce[0],
              ", 1, 1], got ", w_expand.str());
  return x;
}

// Checks every argument of squeeze_excite_{ref,fast} (dtypes, shapes, the
// optional biases, the output's shape); throws esm::Error on the first bad one.
inline void check_squeeze_excite_args(const Tensor& x, const Tensor& w_reduce, const Tensor* b_reduce,
                                      const Tensor& w_expand, const Tensor* b_expand, const Tensor& y,
                                      const SqueezeExciteParams& p) {
  require_f32(x, 4, "squeeze_excite", "x");
  require_f32(w_reduce, 4, "squeeze_excite", "w_reduce");
  require_f32(w_expand, 4, "squeeze_excite", "w_expand");
  const Shape out = squeeze_excite_output_shape(x.shape(), w_reduce.shape(), w_expand.shape(), p);
  const int64_t C = x.dim(1), R = w_reduce.dim(0);
  if (b_reduce) {
    require_f32(*b_reduce, 1, "squeeze_excite", "b_reduce");
    ESM_REQUIRE(b_reduce->dim(0) == R, ErrorCode::ShapeMismatch, "squeeze_excite: b_reduce must be [", R,
                "], got ", b_reduce->shape().str());
  }
  if (b_expand) {
    require_f32(*b_expand, 1, "squeeze_excite", "b_expand");
    ESM_REQUIRE(b_expand->dim(0) == C, ErrorCode::ShapeMismatch, "squeeze_excite: b_expand must be [", C,
                "], got ", b_expand->shape().str());
  }
  require_out(y, out, "squeeze_excite");
}

// y = x * gate(conv1x1(act(conv1x1(mean_hw(x), w_reduce) + b_reduce), w_expand) + b_expand).
// b_reduce [R] and b_expand [C] may be nullptr (no bias). `y` may alias `x`.
inline void squeeze_excite_ref(const Tensor& x, const Tensor& w_reduce, const Tensor* b_reduce,
                               const Tensor& w_expand, const Tensor* b_expand, Tensor& y,
                               const SqueezeExciteParams& p) {
  check_squeeze_excite_args(x, w_reduce, b_reduce, w_expand, b_expand, y, p);
  const int64_t N = x.dim(0), C = x.dim(1), HW = x.dim(2) * x.dim(3), R = w_reduce.dim(0);

  const float* px = x.data<float>();
  const float* wr = w_reduce.data<float>();  // [R, C]
  const float* we = w_expand.data<float>();  // [C, R]
  const float* br = b_reduce ? b_reduce->data<float>() : nullptr;
  const float* be = b_expand ? b_expand->data<float>() : nullptr;
  float* py = y.data<float>();
  std::vector<float> mean(static_cast<std::size_t>(C)), hidden(static_cast<std::size_t>(R)),
      gate(static_cast<std::size_t>(C));
  for (int64_t n = 0; n < N; ++n) {
    const float* xn = px + n * C * HW;
    for (int64_t c = 0; c < C; ++c) {  // squeeze: mean over H, W
      double s = 0.0;
      for (int64_t i = 0; i < HW; ++i) s += xn[c * HW + i];
      mean[static_cast<std::size_t>(c)] = static_cast<float>(s / static_cast<double>(HW));
    }
    for (int64_t r = 0; r < R; ++r) {  // reduce: [R, C] x [C]
      double s = br ? br[r] : 0.0;
      for (int64_t c = 0; c < C; ++c) s += static_cast<double>(wr[r * C + c]) * mean[static_cast<std::size_t>(c)];
      hidden[static_cast<std::size_t>(r)] = apply_activation(p.act, static_cast<float>(s));
    }
    for (int64_t c = 0; c < C; ++c) {  // expand: [C, R] x [R]
      double s = be ? be[c] : 0.0;
      for (int64_t r = 0; r < R; ++r) s += static_cast<double>(we[c * R + r]) * hidden[static_cast<std::size_t>(r)];
      gate[static_cast<std::size_t>(c)] = apply_activation(p.gate, static_cast<float>(s));
    }
    float* yn = py + n * C * HW;
    for (int64_t c = 0; c < C; ++c) {  // excite
      const float g = gate[static_cast<std::size_t>(c)];
      for (int64_t i = 0; i < HW; ++i) yn[c * HW + i] = xn[c * HW + i] * g;
    }
  }
}

inline Tensor squeeze_excite_ref(const Tensor& x, const Tensor& w_reduce, const Tensor* b_reduce,
                                 const Tensor& w_expand, const Tensor* b_expand, const SqueezeExciteParams& p) {
  Tensor y = Tensor::zeros(squeeze_excite_output_shape(x.shape(), w_reduce.shape(), w_expand.shape(), p));
  squeeze_excite_ref(x, w_reduce, b_reduce, w_expand, b_expand, y, p);
  return y;
}

// Fast path: the two passes over x (the mean per channel, the excite
// multiply) in parallel over (n, c) (OpenMP); the mean sums in double with 8
// interleaved partial sums (vectorised; the reference sums in one chain, so
// the mean may differ in the last float bit: |fast - ref| <= 1e-6 relative,
// tests/test_ops_fast_misc.cpp). The tiny reduce/expand products are the
// reference's code.
inline void squeeze_excite_fast(const Tensor& x, const Tensor& w_reduce, const Tensor* b_reduce,
                                const Tensor& w_expand, const Tensor* b_expand, Tensor& y,
                                const SqueezeExciteParams& p) {
  check_squeeze_excite_args(x, w_reduce, b_reduce, w_expand, b_expand, y, p);
  const int64_t N = x.dim(0), C = x.dim(1), HW = x.dim(2) * x.dim(3), R = w_reduce.dim(0);
  const float* px = x.data<float>();
  const float* wr = w_reduce.data<float>();  // [R, C]
  const float* we = w_expand.data<float>();  // [C, R]
  const float* br = b_reduce ? b_reduce->data<float>() : nullptr;
  const float* be = b_expand ? b_expand->data<float>() : nullptr;
  float* py = y.data<float>();
  const int64_t NC = N * C;
  const bool par = NC * HW >= (int64_t(1) << 16);
  // This thread's vectors, kept between calls (no allocation in steady state);
  // named through references, which the parallel loops share.
  thread_local std::vector<float> tl_mean, tl_gate, tl_hidden;
  std::vector<float>& mean = tl_mean;
  std::vector<float>& gate = tl_gate;
  std::vector<float>& hidden = tl_hidden;
  mean.assign(static_cast<std::size_t>(NC), 0.0f);
  gate.assign(static_cast<std::size_t>(NC), 0.0f);
  hidden.assign(static_cast<std::size_t>(R), 0.0f);
  (void)par;
#if defined(_OPENMP)
#pragma omp parallel for schedule(static) if (par)
#endif
  for (int64_t nc = 0; nc < NC; ++nc) {  // squeeze
    const float* xc = px + nc * HW;
    double part[8] = {0, 0, 0, 0, 0, 0, 0, 0};
    int64_t i = 0;
    for (; i + 8 <= HW; i += 8)
      for (int k = 0; k < 8; ++k) part[k] += xc[i + k];
    for (int k = 0; i < HW; ++i, ++k) part[k] += xc[i];
    const double s = ((part[0] + part[1]) + (part[2] + part[3])) + ((part[4] + part[5]) + (part[6] + part[7]));
    mean[static_cast<std::size_t>(nc)] = static_cast<float>(s / static_cast<double>(HW));
  }
  for (int64_t n = 0; n < N; ++n) {
    const float* m = mean.data() + n * C;
    for (int64_t r = 0; r < R; ++r) {  // reduce: [R, C] x [C]
      double s = br ? br[r] : 0.0;
      for (int64_t c = 0; c < C; ++c) s += static_cast<double>(wr[r * C + c]) * m[c];
      hidden[static_cast<std::size_t>(r)] = apply_activation(p.act, static_cast<float>(s));
    }
    for (int64_t c = 0; c < C; ++c) {  // expand: [C, R] x [R]
      double s = be ? be[c] : 0.0;
      for (int64_t r = 0; r < R; ++r) s += static_cast<double>(we[c * R + r]) * hidden[static_cast<std::size_t>(r)];
      gate[static_cast<std::size_t>(n * C + c)] = apply_activation(p.gate, static_cast<float>(s));
    }
  }
#if defined(_OPENMP)
#pragma omp parallel for schedule(static) if (par)
#endif
  for (int64_t nc = 0; nc < NC; ++nc) {  // excite
    const float g = gate[static_cast<std::size_t>(nc)];
    const float* xc = px + nc * HW;
    float* yc = py + nc * HW;
    for (int64_t i = 0; i < HW; ++i) yc[i] = xc[i] * g;
  }
}

// Dispatch entry point: the fast path (squeeze_excite_ref is the specification).
inline void squeeze_excite(const Tensor& x, const Tensor& w_reduce, const Tensor* b_reduce, const Tensor& w_expand,
                           const Tensor* b_expand, Tensor& y, const SqueezeExciteParams& p = {}) {
  squeeze_excite_fast(x, w_reduce, b_reduce, w_expand, b_expand, y, p);
}

inline Tensor squeeze_excite(const Tensor& x, const Tensor& w_reduce, const Tensor* b_reduce, const Tensor& w_expand,
                             const Tensor* b_expand, const SqueezeExciteParams& p = {}) {
  Tensor y = Tensor::zeros(squeeze_excite_output_shape(x.shape(), w_reduce.shape(), w_expand.shape(), p));
  squeeze_excite(x, w_reduce, b_reduce, w_expand, b_expand, y, p);
  return y;
}

}  // namespace ops
}  // namespace esm
