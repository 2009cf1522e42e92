// esm op: eval-mode batch normalisation (PyTorch nn.BatchNorm2d/3d with
// track_running_stats, model.eval()), with a fused activation, and folding
// of BN into the preceding convolution.
//
//   y[n, c, ...] = act((x[n, c, ...] - mean[c]) / sqrt(var[c] + eps) * gamma[c] + beta[c])
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/batchnorm.h directly"
#endif

#include <cmath>
#include <vector>

namespace esm {
namespace ops {

struct BatchNormParams {
  double eps = 1e-5;
  Activation act = Activation::None;  // applied after the affine transform
};

namespace detail {

// Checks that a per-channel BN parameter is a float32 vector of C values.
inline void bn_check_param(const Tensor& t, int64_t c, const char* op, const char* name) {
  require_f32(t, 1, op, name);
  ESM_REQUIRE(t.dim(0) == c, ErrorCode::ShapeMismatch, op, ": ", name, " has shape ", t.shape().str(),
              ", expected [", c, "] (one value per channel)");
}

inline void bn_check_eps(double eps, const char* op) {
  ESM_REQUIRE(eps >= 0.0 && std::isfinite(eps), ErrorCode::InvalidArgument, op, ": eps must be finite and >= 0, got ",
              eps);
}

inline void bn_check_param_shape(const Shape& s, int64_t c, const char* op, const char* name) {
  ESM_REQUIRE(s.rank() == 1 && s[0] == c, ErrorCode::ShapeMismatch, op, ": ", name, " has shape ", s.str(),
              ", expected [", c, "] (one value per channel)");
}

}  // namespace detail

// x: [N, C, H, W] or [N, C, D, H, W]; gamma, beta, mean, var: [C]  ->  x's shape
inline Shape batchnorm_output_shape(const Shape& x, const Shape& gamma, const Shape& beta, const Shape& mean,
                                    const Shape& var, const BatchNormParams& p) {
  const char* op = "batchnorm";
  detail::bn_check_eps(p.eps, op);
  ESM_REQUIRE(x.rank() == 4 || x.rank() == 5, ErrorCode::ShapeMismatch, op,
              ": input x must be [N, C, H, W] or [N, C, D, H, W], got ", x.str());
  detail::bn_check_param_shape(gamma, x[1], op, "gamma");
  detail::bn_check_param_shape(beta, x[1], op, "beta");
  detail::bn_check_param_shape(mean, x[1], op, "mean");
  detail::bn_check_param_shape(var, x[1], op, "var");
  return x;
}

// Reference path (the specification); computed in double per element, then
// rounded to float before the activation. `y` may alias `x` (in place).
// x: [N, C, ...]   gamma, beta, mean, var: [C]   y: [N, C, ...]
inline void batchnorm_ref(const Tensor& x, const Tensor& gamma, const Tensor& beta, const Tensor& mean,
                          const Tensor& var, Tensor& y, const BatchNormParams& p) {
  const char* op = "batchnorm";
  ESM_REQUIRE(x.rank() == 4 || x.rank() == 5, ErrorCode::ShapeMismatch, op,
              ": input x must be [N, C, H, W] or [N, C, D, H, W], got ", x.shape().str());
  require_f32(x, x.rank(), op, "x");
  const int64_t C = x.dim(1);
  detail::bn_check_param(gamma, C, op, "gamma");
  detail::bn_check_param(beta, C, op, "beta");
  detail::bn_check_param(mean, C, op, "mean");
  detail::bn_check_param(var, C, op, "var");
  const Shape out = batchnorm_output_shape(x.shape(), gamma.shape(), beta.shape(), mean.shape(), var.shape(), p);
  require_out(y, out, op);
  const int64_t N = x.dim(0);
  const int64_t inner = C == 0 || N == 0 ? 0 : x.numel() / (N * C);
  const float* px = x.data<float>();
  float* py = y.data<float>();
  const float* pg = gamma.data<float>();
  const float* pb = beta.data<float>();
  const float* pm = mean.data<float>();
  const float* pv = var.data<float>();
  const double eps = p.eps;
  const Activation act = p.act;
#if defined(_OPENMP)
#pragma omp parallel for schedule(static)
#endif
  for (int64_t nc = 0; nc < N * C; ++nc) {
    const int64_t c = nc % C;
    const double inv_std = 1.0 / std::sqrt(double(pv[c]) + eps);
    const double g = double(pg[c]), b = double(pb[c]), m = double(pm[c]);
    const float* xs = px + nc * inner;
    float* ys = py + nc * inner;
    for (int64_t i = 0; i < inner; ++i)
      ys[i] = apply_activation(act, static_cast<float>((double(xs[i]) - m) * inv_std * g + b));
  }
}

inline Tensor batchnorm_ref(const Tensor& x, const Tensor& gamma, const Tensor& beta, const Tensor& mean,
                            const Tensor& var, const BatchNormParams& p) {
  Tensor y = Tensor::zeros(batchnorm_output_shape(x.shape(), gamma.shape(), beta.shape(), mean.shape(),
                                                  var.shape(), p));
  batchnorm_ref(x, gamma, beta, mean, var, y, p);
  return y;
}

// Dispatch entry point (today: the reference path).
inline void batchnorm(const Tensor& x, const Tensor& gamma, const Tensor& beta, const Tensor& mean,
                      const Tensor& var, Tensor& y, const BatchNormParams& p) {
  batchnorm_ref(x, gamma, beta, mean, var, y, p);
}

inline Tensor batchnorm(const Tensor& x, const Tensor& gamma, const Tensor& beta, const Tensor& mean,
                        const Tensor& var, const BatchNormParams& p) {
  Tensor y = Tensor::zeros(batchnorm_output_shape(x.shape(), gamma.shape(), beta.shape(), mean.shape(),
                                                  var.shape(), p));
  batchnorm(x, gamma, beta, mean, var, y, p);
  return y;
}

// A convolution with BN folded in: conv(x, weight, &bias) == BN(conv(x, w, b)).
struct FoldedConv {
  Tensor weight;  // same shape as the input weight
  Tensor bias;    // [Cout], always defined
};

// Folds eval-mode BN (over the conv's output channels) into the conv:
//   s[c] = gamma[c] / sqrt(var[c] + eps)
//   weight'[.. c ..] = w[.. c ..] * s[c]
//   bias'[c] = (bias[c] - mean[c]) * s[c] + beta[c]     (bias = 0 when bias_or_null is null)
// computed in double and rounded to float once.
// transposed = false: w is [Cout, Cin/groups, k...] (conv1d/2d/3d, any
//   groups): output channel = dim 0.
// transposed = true: w is [Cin, Cout, k...] (ConvTranspose, groups == 1
//   only): output channel = dim 1.
inline FoldedConv fold_batchnorm(const Tensor& w, const Tensor* bias_or_null, const Tensor& gamma,
                                 const Tensor& beta, const Tensor& mean, const Tensor& var, double eps,
                                 bool transposed) {
  const char* op = "fold_batchnorm";
  detail::bn_check_eps(eps, op);
  ESM_REQUIRE(w.rank() >= 3 && w.rank() <= 5, ErrorCode::ShapeMismatch, op,
              ": weight must be a conv weight of rank 3..5, got ", w.shape().str());
  require_f32(w, w.rank(), op, "weight");
  const int64_t C = transposed ? w.dim(1) : w.dim(0);
  // A grouped transposed conv has weight dim 1 = Cout/groups: BN's channel
  // count then differs from dim 1, which we reject (groups == 1 only).
  ESM_REQUIRE(gamma.defined() && gamma.rank() == 1 && gamma.dim(0) == C, ErrorCode::ShapeMismatch, op,
              ": gamma has shape ", gamma.defined() ? gamma.shape().str() : std::string("undefined"),
              ", expected [", C, "] = weight dim ", transposed ? 1 : 0, " of ", w.shape().str(),
              transposed ? " (transposed folding supports groups == 1 only)" : "");
  detail::bn_check_param(gamma, C, op, "gamma");
  detail::bn_check_param(beta, C, op, "beta");
  detail::bn_check_param(mean, C, op, "mean");
  detail::bn_check_param(var, C, op, "var");
  if (bias_or_null) detail::bn_check_param(*bias_or_null, C, op, "bias");

  std::vector<double> scale(static_cast<std::size_t>(C));
  FoldedConv f;
  f.weight = Tensor::zeros(w.shape());
  f.bias = Tensor::zeros(Shape{C});
  const float* pg = gamma.data<float>();
  const float* pb = beta.data<float>();
  const float* pm = mean.data<float>();
  const float* pv = var.data<float>();
  const float* pbias = bias_or_null ? bias_or_null->data<float>() : nullptr;
  float* fb = f.bias.data<float>();
  for (int64_t c = 0; c < C; ++c) {
    const double s = double(pg[c]) / std::sqrt(double(pv[c]) + eps);
    scale[static_cast<std::size_t>(c)] = s;
    const double b = pbias ? double(pbias[c]) : 0.0;
    fb[c] = static_cast<float>((b - double(pm[c])) * s + double(pb[c]));
  }
  // View the weight as [outer, C, inner] with C the output-channel dim.
  int64_t inner = 1;
  for (int i = transposed ? 2 : 1; i < w.rank(); ++i) inner *= w.dim(i);
  const int64_t outer = transposed ? w.dim(0) : 1;
  const float* pw = w.data<float>();
  float* fw = f.weight.data<float>();
  for (int64_t o = 0; o < outer; ++o)
    for (int64_t c = 0; c < C; ++c) {
      const double s = scale[static_cast<std::size_t>(c)];
      const int64_t base = (o * C + c) * inner;
      for (int64_t i = 0; i < inner; ++i) fw[base + i] = static_cast<float>(double(pw[base + i]) * s);
    }
  return f;
}

}  // namespace ops
}  // namespace esm
