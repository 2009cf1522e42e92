// esm op: element-wise activations (ReLU, ReLU6, exact GELU, SiLU, sigmoid).
//
// `Activation` is also the fused epilogue of the convolution ops.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/activation.h directly"
#endif

#include <cmath>

namespace esm {

enum class Activation : uint8_t { None = 0, ReLU, ReLU6, GELU, SiLU, Sigmoid };

inline const char* activation_name(Activation a) {
  switch (a) {
    case Activation::None: return "none";
    case Activation::ReLU: return "relu";
    case Activation::ReLU6: return "relu6";
    case Activation::GELU: return "gelu";
    case Activation::SiLU: return "silu";
    case Activation::Sigmoid: return "sigmoid";
  }
  return "?";
}

// Scalar definitions; these are the specification.
inline float relu(float x) { return x > 0.0f ? x : 0.0f; }
inline float relu6(float x) { return x < 0.0f ? 0.0f : (x > 6.0f ? 6.0f : x); }
// Exact GELU: x * Phi(x) = 0.5 x (1 + erf(x / sqrt 2)), as torch.nn.GELU().
inline float gelu(float x) { return 0.5f * x * (1.0f + std::erf(x * 0.70710678118654752f)); }
inline float sigmoid(float x) { return 1.0f / (1.0f + std::exp(-x)); }
inline float silu(float x) { return x / (1.0f + std::exp(-x)); }

inline float apply_activation(Activation a, float x) {
  switch (a) {
    case Activation::None: return x;
    case Activation::ReLU: return relu(x);
    case Activation::ReLU6: return relu6(x);
    case Activation::GELU: return gelu(x);
    case Activation::SiLU: return silu(x);
    case Activation::Sigmoid: return sigmoid(x);
  }
  return x;
}

namespace ops {

// y = act(x), element-wise, any rank. `y` may alias `x` (in place).
// x: [...], y: [...] same shape
inline void activation_ref(const Tensor& x, Tensor& y, Activation a) {
  ESM_REQUIRE(x.defined() && x.dtype() == DType::F32 && x.is_contiguous(), ErrorCode::InvalidArgument,
              "activation: input must be contiguous float32");
  require_out(y, x.shape(), "activation");
  const float* px = x.data<float>();
  float* py = y.data<float>();
  const int64_t n = x.numel();
  for (int64_t i = 0; i < n; ++i) py[i] = apply_activation(a, px[i]);
}

inline Tensor activation_ref(const Tensor& x, Activation a) {
  Tensor y = Tensor::zeros(x.shape());
  activation_ref(x, y, a);
  return y;
}

}  // namespace ops
}  // namespace esm
