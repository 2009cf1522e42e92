// esm CUDA backend: the shim shared by every kernel body.
//
// Every kernel's per-element (or per-thread, per-phase) logic is an
// ESM_HD inline function in kernels/cuda/bodies/*.cuh. nvcc compiles them
// as __host__ __device__ and the __global__ kernels in kernels/cuda/*.cu are
// thin wrappers around them; g++ compiles the very same functions as plain
// C++ for tests/test_cuda_host.cpp and for the host executor
// (kernels/cuda/host_exec.h), which runs a whole plan on the CPU.
//
// Numerics are chosen so that the device and the host compute the same
// bits: accumulations use explicit fmaf (nvcc is told --fmad=false so it
// never contracts a*b+c on its own), exp/erfc are our own polynomials built
// from + * fma and ldexp (no libm/libdevice difference), sqrt and division
// are IEEE on both sides, and float16 conversion rounds to nearest even on
// both. These headers include nothing from esm/: nvcc never sees esm.h.
#pragma once

#include <cstdint>

#ifdef __CUDACC__
#include <cuda_fp16.h>
#define ESM_HD __host__ __device__ __forceinline__
#else
#include <cmath>
#include <cstring>
#define ESM_HD inline
#endif

// Loop unrolling hint, for the device pass only.
#ifdef __CUDA_ARCH__
#define ESM_UNROLL _Pragma("unroll")
#define ESM_UNROLL4 _Pragma("unroll 4")
#else
#define ESM_UNROLL
#define ESM_UNROLL4
#endif

namespace esm {
namespace cuda {
namespace dev {

// Tensor element types a buffer can hold (matches plan::DT).
enum DType : int { kF32 = 0, kF16 = 1, kU8 = 2 };

// Activation codes: the values of esm::Activation.
enum Act : int { kActNone = 0, kActReLU = 1, kActReLU6 = 2, kActGELU = 3, kActSiLU = 4, kActSigmoid = 5 };

// ---------------------------------------------------------------------------
// float16 storage.
#ifdef __CUDACC__
using half_t = __half;
ESM_HD float to_f(half_t v) { return __half2float(v); }
template <typename T>
ESM_HD T from_f(float v);
template <>
ESM_HD float from_f<float>(float v) { return v; }
template <>
ESM_HD half_t from_f<half_t>(float v) { return __float2half_rn(v); }
#else
struct half_t {
  uint16_t bits;
};
inline uint32_t f_bits(float f) {
  uint32_t u;
  std::memcpy(&u, &f, 4);
  return u;
}
inline float bits_f(uint32_t u) {
  float f;
  std::memcpy(&f, &u, 4);
  return f;
}
// Round to nearest even (as __float2half_rn); NaN stays a quiet NaN.
inline half_t float_to_half_rn(float f) {
  const uint32_t x = f_bits(f);
  const uint32_t sign = (x >> 16) & 0x8000u;
  const uint32_t a = x & 0x7fffffffu;
  half_t h;
  if (a >= 0x7f800000u) {
    h.bits = static_cast<uint16_t>(sign | 0x7c00u | (a > 0x7f800000u ? 0x200u : 0u));
    return h;
  }
  if (a >= 0x477ff000u) {  // rounds to >= 65520
    h.bits = static_cast<uint16_t>(sign | 0x7c00u);
    return h;
  }
  if (a < 0x38800000u) {  // half subnormal or zero: units of 2^-24
    const float scaled = bits_f(a) * 16777216.0f;
    uint32_t m = static_cast<uint32_t>(scaled);
    const float rem = scaled - static_cast<float>(m);
    if (rem > 0.5f || (rem == 0.5f && (m & 1u))) ++m;
    h.bits = static_cast<uint16_t>(sign | m);
    return h;
  }
  const uint32_t mant = a & 0x7fffffu;
  const uint32_t e = ((a >> 23) & 0xffu) - 127u + 15u;
  uint32_t out = (e << 10) | (mant >> 13);
  const uint32_t rest = mant & 0x1fffu;
  if (rest > 0x1000u || (rest == 0x1000u && (out & 1u))) ++out;
  h.bits = static_cast<uint16_t>(sign | out);
  return h;
}
inline float half_to_float(half_t h) {
  const uint32_t sign = (static_cast<uint32_t>(h.bits) & 0x8000u) << 16;
  const uint32_t e = (h.bits >> 10) & 0x1fu;
  const uint32_t mant = h.bits & 0x3ffu;
  if (e == 0) {
    const float v = static_cast<float>(mant) * (1.0f / 16777216.0f);
    return sign ? -v : v;
  }
  if (e == 31) return bits_f(sign | 0x7f800000u | (mant << 13));
  return bits_f(sign | ((e - 15u + 127u) << 23) | (mant << 13));
}
inline float to_f(half_t v) { return half_to_float(v); }
template <typename T>
inline T from_f(float v);
template <>
inline float from_f<float>(float v) { return v; }
template <>
inline half_t from_f<half_t>(float v) { return float_to_half_rn(v); }
#endif

ESM_HD float to_f(float v) { return v; }
ESM_HD float to_f(uint8_t v) { return static_cast<float>(v); }

template <typename T>
ESM_HD float ld(const T* p, int64_t i) {
  return to_f(p[i]);
}
template <typename T>
ESM_HD void st(T* p, int64_t i, float v) {
  p[i] = from_f<T>(v);
}

// ---------------------------------------------------------------------------
// Scalar math with identical results on host and device.
#ifdef __CUDACC__
ESM_HD float fma_f(float a, float b, float c) { return fmaf(a, b, c); }
ESM_HD float sqrt_f(float a) { return sqrtf(a); }
ESM_HD double sqrt_d(double a) { return sqrt(a); }
ESM_HD float rint_f(float a) { return rintf(a); }
ESM_HD float floor_f(float a) { return floorf(a); }
ESM_HD float ldexp_f(float a, int e) { return ldexpf(a, e); }
ESM_HD bool isnan_f(float a) { return isnan(a); }
ESM_HD float inf_f() {
#ifdef __CUDA_ARCH__
  return __int_as_float(0x7f800000);
#else
  return HUGE_VALF;
#endif
}
#else
inline float fma_f(float a, float b, float c) { return std::fma(a, b, c); }
inline float sqrt_f(float a) { return std::sqrt(a); }
inline double sqrt_d(double a) { return std::sqrt(a); }
inline float rint_f(float a) { return std::rint(a); }
inline float floor_f(float a) { return std::floor(a); }
inline float ldexp_f(float a, int e) { return std::ldexp(a, e); }
inline bool isnan_f(float a) { return std::isnan(a); }
inline float inf_f() { return bits_f(0x7f800000u); }
#endif

template <typename T>
ESM_HD T min_of(T a, T b) {
  return a < b ? a : b;
}
template <typename T>
ESM_HD T max_of(T a, T b) {
  return a > b ? a : b;
}

// e^x, within 2 ulp of the true value over the float range (Cody-Waite
// reduction to |r| <= ln2/2, degree-7 Taylor polynomial, exact scaling).
ESM_HD float exp_f(float x) {
  if (isnan_f(x)) return x;
  if (x > 88.72284f) return inf_f();
  if (x < -103.97208f) return 0.0f;
  const float n = rint_f(x * 1.44269504088896341f);
  float r = fma_f(n, -0.693145751953125f, x);  // ln2 high part (exact product)
  r = fma_f(n, -1.428606765330187e-06f, r);    // ln2 low part
  float p = 1.0f / 5040.0f;
  p = fma_f(p, r, 1.0f / 720.0f);
  p = fma_f(p, r, 1.0f / 120.0f);
  p = fma_f(p, r, 1.0f / 24.0f);
  p = fma_f(p, r, 1.0f / 6.0f);
  p = fma_f(p, r, 0.5f);
  p = fma_f(p, r, 1.0f);
  p = fma_f(p, r, 1.0f);
  const int e = static_cast<int>(n);
  // Two steps keep 2^e representable for e down to -150 (subnormal results).
  if (e < -120) return ldexp_f(ldexp_f(p, e + 60), -60);
  return ldexp_f(p, e);
}

// erfc(xh + xl) for a float32 pair (xl a small correction of xh), with
// relative error ~2e-7 everywhere: Numerical Recipes' erfcc Chebyshev fit
// (fractional error < 1.2e-7) evaluated in float with fma; the dominant
// -x^2 term of the exponent uses both parts, so the rounding of an argument
// like x / sqrt(2) does not turn into a relative error of x^2 ulp.
ESM_HD float erfc2_f(float xh, float xl) {
  const bool neg = xh < 0.0f;
  const float z = neg ? -xh : xh, zl = neg ? -xl : xl;
  const float t = 1.0f / fma_f(0.5f, z, 1.0f);
  float p = 0.17087277f;
  p = fma_f(p, t, -0.82215223f);
  p = fma_f(p, t, 1.48851587f);
  p = fma_f(p, t, -1.13520398f);
  p = fma_f(p, t, 0.27886807f);
  p = fma_f(p, t, -0.18628806f);
  p = fma_f(p, t, 0.09678418f);
  p = fma_f(p, t, 0.37409196f);
  p = fma_f(p, t, 1.00002368f);
  p = fma_f(p, t, -1.26551223f);
  // -(z + zl)^2 + p = -z^2 - 2 z zl + p (zl^2 negligible).
  const float ans = t * exp_f(fma_f(-z, z, fma_f(-2.0f * z, zl, p)));
  return neg ? 2.0f - ans : ans;
}
ESM_HD float erfc_f(float x) { return erfc2_f(x, 0.0f); }

ESM_HD float act_relu(float x) { return x > 0.0f ? x : 0.0f; }
ESM_HD float act_relu6(float x) { return x < 0.0f ? 0.0f : (x > 6.0f ? 6.0f : x); }
// Exact GELU x * Phi(x) = 0.5 x erfc(-x / sqrt 2): erfc keeps the relative
// accuracy for negative x, where 1 + erf(x / sqrt 2) would cancel; -x / sqrt 2
// is passed as a float pair (1/sqrt 2 = kH + kL, the product's rounding
// error recovered with an fma).
ESM_HD float act_gelu(float x) {
  const float kH = 0.707106769084930419921875f;   // float(1 / sqrt 2)
  const float kL = 1.2101617485882343e-08f;       // 1 / sqrt 2 - kH
  const float zh = -x * kH;
  const float zl = fma_f(-x, kH, -zh) + -x * kL;
  return 0.5f * x * erfc2_f(zh, zl);
}
ESM_HD float act_sigmoid(float x) { return 1.0f / (1.0f + exp_f(-x)); }
ESM_HD float act_silu(float x) { return x / (1.0f + exp_f(-x)); }

ESM_HD float apply_act(int a, float x) {
  switch (a) {
    case kActReLU: return act_relu(x);
    case kActReLU6: return act_relu6(x);
    case kActGELU: return act_gelu(x);
    case kActSiLU: return act_silu(x);
    case kActSigmoid: return act_sigmoid(x);
    default: return x;
  }
}

// Up to rank-5 index helpers (row-major, last dim fastest).
struct Dims5 {
  int rank;
  int64_t d[5];
};

ESM_HD int64_t dims_numel(const Dims5& s) {
  int64_t n = 1;
  for (int i = 0; i < s.rank; ++i) n *= s.d[i];
  return n;
}

}  // namespace dev
}  // namespace cuda
}  // namespace esm
