// esm fast paths: a minimal float vector type and SIMD activation epilogues.
//
// With ESM_HAVE_XSIMD (set by the CMake target when xsimd is found) `vf` is
// xsimd::batch<float> for the best instruction set enabled at compile time
// (AVX-512, AVX2+FMA, NEON, ...). Without xsimd it is a plain struct of 4
// floats with scalar loops, so everything still builds and runs anywhere.
//
// Register tiling constants of the GEMM micro-kernel (see gemm.h):
//   kMR rows (output channels, broadcast) x kNV vectors (spatial, loaded)
//   32 vector registers (AVX-512, AArch64): 8 x 3 -> 24 accumulators
//   16 vector registers (AVX2, SSE, ...):   4 x 3 -> 12 accumulators
//
// Activation accuracy of the SIMD epilogue against the scalar specification
// (esm::apply_activation), measured over [-12, 12] in steps of 1e-5:
//   GELU:  |simd - scalar| <= 4.8e-7 absolute (<= ~2 ulp for |x| >= 1);
//          erf itself (v_erf, A&S 7.1.26) within 5.3e-7 of the exact erf
//   SiLU, Sigmoid: relative error <= 3.0e-7 (2.2e-7 against the exact value;
//          v_exp_neg of -|x|; xsimd::exp of -x measured 2.3e-7 against it)
//   None, ReLU, ReLU6: exact.
// tests/test_ops_fast.cpp re-measures these bounds.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/simd/simd.h directly"
#endif

#include <cstddef>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <new>
#include <type_traits>
#include <utility>

#if defined(ESM_HAVE_XSIMD)
// GCC 12 reports -Wuninitialized false positives inside its own AVX-512
// intrinsic headers (the `__m512 __Y = __Y;` idiom of _mm512_undefined_ps,
// GCC bug 105593) once xsimd's math is inlined; the state of these lines is
// fixed where the intrinsic headers are first included, i.e. here.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wuninitialized"
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#endif
#include <xsimd/xsimd.hpp>
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic pop
#endif
#endif

#if defined(__GNUC__) || defined(__clang__)
#define ESM_ALWAYS_INLINE inline __attribute__((always_inline))
#define ESM_INLINE_LAMBDA __attribute__((always_inline))
#define ESM_RESTRICT __restrict__
#else
#define ESM_ALWAYS_INLINE inline
#define ESM_INLINE_LAMBDA
#define ESM_RESTRICT
#endif
// GCC turns copy and fill loops (even ones written with vector intrinsics)
// into memcpy/memset calls; on rows of a few hundred bytes the call costs
// more than the copy. Functions that copy many short rows opt out.
#if defined(__GNUC__) && !defined(__clang__)
#define ESM_NO_LIBCALL_LOOPS __attribute__((optimize("no-tree-loop-distribute-patterns")))
#else
#define ESM_NO_LIBCALL_LOOPS
#endif

// ESM_HOT_INLINE: forced inline like ESM_ALWAYS_INLINE, except under
// AddressSanitizer or ThreadSanitizer, where the function stays out of line.
// For the transcendental activations (GELU, SiLU, sigmoid: ~40 vector
// operations each) and the depthwise tiles (up to 25 taps x 10 vectors).
// A GEMM tile's epilogue instantiates every activation on its 24
// accumulators (with_activation), and instrumented, those inlined copies made
// GCC 12's points-to analysis explode: run_tile_packing alone, in a file of
// its own, took 411 CPU-seconds to compile with -fsanitize=address,undefined
// and 808 with -fsanitize=address (2-core Zen 5; 41 and 22 out of line),
// which put a 5-file sanitizer build of the tests past half an hour. The
// depthwise kernel inlined 220 tiles into 6 functions: 255 s for it alone
// (116 s with its tiles out of line). Same operations in the same order
// either way, so the same bits; only the calls are added.
#if defined(__SANITIZE_ADDRESS__) || defined(__SANITIZE_THREAD__)
#define ESM_HOT_INLINE inline __attribute__((noinline))
#elif defined(__clang__) && defined(__has_feature)
#if __has_feature(address_sanitizer) || __has_feature(thread_sanitizer)
#define ESM_HOT_INLINE inline __attribute__((noinline))
#endif
#endif
#ifndef ESM_HOT_INLINE
#define ESM_HOT_INLINE ESM_ALWAYS_INLINE
#endif

namespace esm {
namespace ops {
namespace simd {

#if defined(ESM_HAVE_XSIMD)
using vf = xsimd::batch<float>;
constexpr int kW = static_cast<int>(vf::size);
inline const char* isa_name() { return vf::arch_type::name(); }
// Loads, stores, broadcast and a*b + c. On x86 these are the intrinsics
// themselves: xsimd's operators are plain `inline` functions a few calls deep,
// which a Release build inlines, but a sanitizer build (scripts/sanitize.sh)
// kept them as calls, so the GEMM tile's accumulators lived in instrumented
// memory: test_fused_ir ran 287 s under ASan + UBSan at -O2, 122 s with these.
// The Release code is the same (S-gwc bit-identical, same time). xsimd's
// default architecture has 16-float AVX-512 registers where AVX512F is on and
// 8-float AVX2 ones with FMA; the static_assert holds it to that (one set of
// wrappers, ESM_VX naming the intrinsics of the width).
#if defined(__AVX512F__)
#define ESM_VX(op) _mm512_##op
#define ESM_VX_REG __m512
#elif defined(__AVX2__) && defined(__FMA__)
#define ESM_VX(op) _mm256_##op
#define ESM_VX_REG __m256
#endif
#if defined(ESM_VX)
static_assert(sizeof(vf) == sizeof(ESM_VX_REG), "esm: xsimd's batch<float> is not the AVX-512 / AVX2 register");
ESM_ALWAYS_INLINE vf vload(const float* p) { return vf(ESM_VX(loadu_ps)(p)); }
ESM_ALWAYS_INLINE void vstore(float* p, const vf& v) { ESM_VX(storeu_ps)(p, v); }
ESM_ALWAYS_INLINE vf vset(float s) { return vf(ESM_VX(set1_ps)(s)); }
ESM_ALWAYS_INLINE vf vfma(const vf& a, const vf& b, const vf& c) { return vf(ESM_VX(fmadd_ps)(a, b, c)); }
ESM_ALWAYS_INLINE vf vfnma(const vf& a, const vf& b, const vf& c) { return vf(ESM_VX(fnmadd_ps)(a, b, c)); }
ESM_ALWAYS_INLINE vf vadd(const vf& a, const vf& b) { return vf(ESM_VX(add_ps)(a, b)); }
ESM_ALWAYS_INLINE vf vsub(const vf& a, const vf& b) { return vf(ESM_VX(sub_ps)(a, b)); }
// p[0, n) = v's first n lanes, 0 <= n <= kW (a row's last, partial vector):
// a masked store. (A copy through a stack array became `rep movs` per row.)
// vload_first: p[0, n) in the first n lanes, zeros after (nothing past p + n is read).
#if defined(__AVX512F__)
ESM_ALWAYS_INLINE void vstore_first(float* p, int64_t n, const vf& v) {
  _mm512_mask_storeu_ps(p, static_cast<__mmask16>((1u << n) - 1u), v);
}
ESM_ALWAYS_INLINE vf vload_first(const float* p, int64_t n) {
  return vf(_mm512_maskz_loadu_ps(static_cast<__mmask16>((1u << n) - 1u), p));
}
#else
ESM_ALWAYS_INLINE __m256i first_lanes_mask(int64_t n) {
  const __m256i lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  return _mm256_cmpgt_epi32(_mm256_set1_epi32(static_cast<int>(n)), lane);
}
ESM_ALWAYS_INLINE void vstore_first(float* p, int64_t n, const vf& v) {
  _mm256_maskstore_ps(p, first_lanes_mask(n), v);
}
ESM_ALWAYS_INLINE vf vload_first(const float* p, int64_t n) { return vf(_mm256_maskload_ps(p, first_lanes_mask(n))); }
#endif
#undef ESM_VX
#undef ESM_VX_REG
#else
ESM_ALWAYS_INLINE void vstore_first(float* p, int64_t n, const vf& v) {
  alignas(64) float t[kW];
  v.store_aligned(t);
  for (int64_t i = 0; i < n; ++i) p[i] = t[i];
}
ESM_ALWAYS_INLINE vf vload_first(const float* p, int64_t n) {
  alignas(64) float t[kW] = {};
  for (int64_t i = 0; i < n; ++i) t[i] = p[i];
  return vf::load_aligned(t);
}
ESM_ALWAYS_INLINE vf vload(const float* p) { return vf::load_unaligned(p); }
ESM_ALWAYS_INLINE void vstore(float* p, const vf& v) { v.store_unaligned(p); }
ESM_ALWAYS_INLINE vf vset(float s) { return vf(s); }
ESM_ALWAYS_INLINE vf vfma(const vf& a, const vf& b, const vf& c) { return xsimd::fma(a, b, c); }
ESM_ALWAYS_INLINE vf vfnma(const vf& a, const vf& b, const vf& c) { return xsimd::fnma(a, b, c); }
ESM_ALWAYS_INLINE vf vadd(const vf& a, const vf& b) { return a + b; }
ESM_ALWAYS_INLINE vf vsub(const vf& a, const vf& b) { return a - b; }
#endif
ESM_ALWAYS_INLINE vf vzero() { return vset(0.0f); }
ESM_ALWAYS_INLINE vf vmax(const vf& a, const vf& b) { return xsimd::max(a, b); }
ESM_ALWAYS_INLINE vf vmin(const vf& a, const vf& b) { return xsimd::min(a, b); }

ESM_ALWAYS_INLINE vf v_relu(const vf& x) { return xsimd::max(x, vf(0.0f)); }
// min/max order chosen so that NaN behaves like the scalar relu6 (NaN -> 6 or 0 is
// irrelevant for finite inputs; finite inputs are exact).
ESM_ALWAYS_INLINE vf v_relu6(const vf& x) { return xsimd::min(xsimd::max(x, vf(0.0f)), vf(6.0f)); }
// The two exps' shared steps. x = n ln2 + r with |r| <= ln2/2 (Cody-Waite:
// ln2 in a short head and a tail, so n ln2 is exact); returns r, sets n.
ESM_ALWAYS_INLINE vf exp_reduce(const vf& x, vf& n) {
  n = xsimd::nearbyint(x * vf(1.44269504088896341f));
  const vf r = vfnma(n, vf(0.693145751953125f), x);
  return vfnma(n, vf(1.428606765330187045e-06f), r);
}
// The last five Horner steps of e^r's Taylor series: `p` is the sum so far of
// the terms from r^5 up (divided by r^5), these add 1/4!, 1/3!, 1/2, 1 and 1.
ESM_ALWAYS_INLINE vf exp_series_tail(vf p, const vf& r) {
  p = vfma(p, r, vf(1.0f / 24.0f));
  p = vfma(p, r, vf(1.0f / 6.0f));
  p = vfma(p, r, vf(0.5f));
  p = vfma(p, r, vf(1.0f));
  return vfma(p, r, vf(1.0f));
}
// e^x for x in [-16.5, 0] (no overflow, underflow or NaN to handle): e^r by
// its Taylor series to r^6 (truncation <= 1.2e-7 relative), 2^n through the
// exponent bits.
ESM_ALWAYS_INLINE vf v_exp_small_neg(const vf& x) {
  vf n;
  const vf r = exp_reduce(x, n);
  const vf p = exp_series_tail(vfma(vf(1.0f / 720.0f), r, vf(1.0f / 120.0f)), r);
  const xsimd::batch<int32_t> e = (xsimd::to_int(n) + xsimd::batch<int32_t>(127)) << 23;
  return p * xsimd::bitwise_cast<vf>(e);
}
// erf by Abramowitz & Stegun 7.1.26 (Handbook of Mathematical Functions,
// 1964): erf(|z|) = 1 - t (a1 + t (a2 + t (a3 + t (a4 + t a5)))) e^(-z^2),
// t = 1 / (1 + p |z|), |error| <= 1.5e-7 in exact arithmetic, 5.3e-7 in
// float32 (the 1 - ... cancels for small |z|). One branch-free formula with
// one division and one exp (v_exp_small_neg: |z| is clamped to 4, where erf
// rounds to 1, so e^(-z^2) needs no range checks; xsimd::exp's were 0.53 of
// GELU's 0.83 ns per float, the whole GELU now 0.67, 2-core Zen 3; inside
// the GEMM epilogue 3->16 s2 @384x1248 and 16->16 @192x624 with GELU took
// 0.95 and 0.97 of the time): xsimd::erf evaluates two kernels, two
// polynomial ratios and branches on the vector's mix. Inside GELU it is as
// accurate (4.8e-7 absolute against the scalar specification) and S-gwc
// spends ~20 ms of ~220 ms in GELU epilogues with xsimd::erf
// (bench/RESULTS.md, 2026-12-22, Zen 3).
//
// Both use vfma/vfnma, the intrinsics, not xsimd::fma/fnma: in the tools and
// tests (large programs) GCC 12 left xsimd::fnma<float, avx512bw> out of line,
// a call per vector with its operands through memory, which doubled the
// GELU epilogue's cost (3->16 s2 @384x1248 with GELU: 2.04 -> 1.07 ms on one
// Zen 5 thread; S-gwc 75 -> 67 ms on two). On AVX2 these are the
// instructions xsimd used (same bits); xsimd 8 has no AVX-512 fma/fnma and
// multiplied and added separately there, so on AVX-512 erf's steps now round
// once instead of twice (GELU still within 5.2e-7 of the scalar GELU).
ESM_ALWAYS_INLINE vf v_erf(const vf& z) {
  const vf az = xsimd::min(xsimd::abs(z), vf(4.0f));  // erf(4) rounds to 1
  const vf t = vf(1.0f) / vfma(vf(0.3275911f), az, vf(1.0f));
  vf p = vfma(vf(1.061405429f), t, vf(-1.453152027f));
  p = vfma(p, t, vf(1.421413741f));
  p = vfma(p, t, vf(-0.284496736f));
  p = vfma(p, t, vf(0.254829592f));
  const vf r = vfnma(p * t, v_exp_small_neg(-(az * az)), vf(1.0f));  // 1 - p t e^(-z^2)
  return xsimd::select(z < vf(0.0f), -r, r);
}
ESM_HOT_INLINE vf v_gelu(const vf& x) {
  return vf(0.5f) * x * (vf(1.0f) + v_erf(x * vf(0.70710678118654752f)));
}
// e^u for u <= 0 or NaN: 0 below -87.3365 (e^u under FLT_MIN: flushed, and
// e^-inf = 0), NaN stays NaN. Same scheme as v_exp_small_neg with a
// degree-7 series (truncation <= 5e-9 relative); 2^n is one exponent field,
// since n >= -126 once u is clamped.
ESM_ALWAYS_INLINE vf v_exp_neg(const vf& u) {
  const vf lo(-87.3365f);  // ~ln(FLT_MIN): below it e^u is flushed to 0
  // max(lo, u): a NaN u passes through (the second operand is returned)
  const vf uc = xsimd::max(lo, u);
  vf n;
  const vf r = exp_reduce(uc, n);
  const vf p = exp_series_tail(vfma(vfma(vf(1.0f / 5040.0f), r, vf(1.0f / 720.0f)), r, vf(1.0f / 120.0f)), r);
  const xsimd::batch<int32_t> e = (xsimd::to_int(n) + xsimd::batch<int32_t>(127)) << 23;
  return xsimd::select(u < lo, vf(0.0f), p * xsimd::bitwise_cast<vf>(e));
}
// sigmoid and SiLU from e = e^-|x| (v_exp_neg), which never overflows:
// sigmoid(x) = 1 / (1 + e) for x >= 0 and e / (1 + e) for x < 0, SiLU x
// times that. Against e^-x over the whole range (clamped at both ends, 2^n
// in two halves, two selects), 0.70 of the time (SiLU 0.289 -> 0.203 ns per
// float, sigmoid 0.283 -> 0.205, one Zen 5 thread, L1-resident, 2026-12-25),
// within 2.2e-7 relative of the exact value over [-100, 100] wherever that
// is above 1e-30 in magnitude. Below x = -87.3365 e flushes to 0, so sigmoid
// and SiLU give 0 and -0 where the exact values are under 1.2e-38 and
// 1.1e-36 (the scalar specification keeps SiLU's, normal floats, down to
// x = -88.72). Inline, unlike xsimd::exp, which GCC kept out of line in the
// tools and tests: a call per vector (M-gwc: 2.8% of the time in the call
// itself). The special values are the scalar specification's: NaN stays
// NaN; sigmoid(-inf) = 0 and SiLU(-inf) = -inf * 0 = NaN, as
// -inf / (1 + e^inf); SiLU(+inf) = +inf.
ESM_HOT_INLINE vf v_sigmoid(const vf& x) {
  const vf e = v_exp_neg(xsimd::bitwise_or(x, vf(-0.0f)));  // -|x|: the sign bit set
  return xsimd::select(x < vf(0.0f), e, vf(1.0f)) / (vf(1.0f) + e);
}
ESM_HOT_INLINE vf v_silu(const vf& x) {
  const vf e = v_exp_neg(xsimd::bitwise_or(x, vf(-0.0f)));
  return xsimd::select(x < vf(0.0f), x * e, x) / (vf(1.0f) + e);
}
#else
constexpr int kW = 4;
struct vf {
  float v[kW];
};
inline const char* isa_name() { return "scalar"; }
ESM_ALWAYS_INLINE vf vload(const float* p) {
  vf r;
  for (int i = 0; i < kW; ++i) r.v[i] = p[i];
  return r;
}
ESM_ALWAYS_INLINE void vstore(float* p, const vf& a) {
  for (int i = 0; i < kW; ++i) p[i] = a.v[i];
}
ESM_ALWAYS_INLINE vf vset(float s) {
  vf r;
  for (int i = 0; i < kW; ++i) r.v[i] = s;
  return r;
}
ESM_ALWAYS_INLINE vf vzero() { return vset(0.0f); }
// One rounding, as the SIMD paths' FMA, wherever the target has the
// instruction. Written a * b + c there, GCC contracted it to an FMA in some
// inlined copies and not in others, so the GEMM's loop orders and thread
// counts gave different bits (test_ops_fast, built without xsimd). Without
// the instruction nothing can contract it: two roundings everywhere.
ESM_ALWAYS_INLINE vf vfma(const vf& a, const vf& b, const vf& c) {
  vf r;
#if defined(__FMA__) || defined(__ARM_FEATURE_FMA)
  for (int i = 0; i < kW; ++i) r.v[i] = std::fma(a.v[i], b.v[i], c.v[i]);
#else
  for (int i = 0; i < kW; ++i) r.v[i] = a.v[i] * b.v[i] + c.v[i];
#endif
  return r;
}
ESM_ALWAYS_INLINE vf vadd(const vf& a, const vf& b) {
  vf r;
  for (int i = 0; i < kW; ++i) r.v[i] = a.v[i] + b.v[i];
  return r;
}
ESM_ALWAYS_INLINE vf vsub(const vf& a, const vf& b) {
  vf r;
  for (int i = 0; i < kW; ++i) r.v[i] = a.v[i] - b.v[i];
  return r;
}
ESM_ALWAYS_INLINE vf vmax(const vf& a, const vf& b) {
  vf r;
  for (int i = 0; i < kW; ++i) r.v[i] = a.v[i] > b.v[i] ? a.v[i] : b.v[i];
  return r;
}
ESM_ALWAYS_INLINE vf vmin(const vf& a, const vf& b) {
  vf r;
  for (int i = 0; i < kW; ++i) r.v[i] = a.v[i] < b.v[i] ? a.v[i] : b.v[i];
  return r;
}
ESM_ALWAYS_INLINE void vstore_first(float* p, int64_t n, const vf& a) {
  for (int64_t i = 0; i < n; ++i) p[i] = a.v[i];
}
ESM_ALWAYS_INLINE vf vload_first(const float* p, int64_t n) {
  vf r;
  for (int i = 0; i < kW; ++i) r.v[i] = i < n ? p[i] : 0.0f;
  return r;
}
#define ESM_SIMD_SCALAR_ACT(fname, sfn)        \
  ESM_ALWAYS_INLINE vf fname(const vf& x) {    \
    vf r;                                      \
    for (int i = 0; i < kW; ++i) r.v[i] = sfn(x.v[i]); \
    return r;                                  \
  }
ESM_SIMD_SCALAR_ACT(v_relu, ::esm::relu)
ESM_SIMD_SCALAR_ACT(v_relu6, ::esm::relu6)
ESM_SIMD_SCALAR_ACT(v_gelu, ::esm::gelu)
ESM_SIMD_SCALAR_ACT(v_sigmoid, ::esm::sigmoid)
ESM_SIMD_SCALAR_ACT(v_silu, ::esm::silu)
#undef ESM_SIMD_SCALAR_ACT
#endif

// p[2i] = a[i], p[2i + 1] = b[i] for i < kW (2*kW floats). AVX2: the
// in-lane unpacks, then the 128-bit halves put in order; elsewhere through
// a stack copy.
ESM_ALWAYS_INLINE void vstore_interleaved(float* p, const vf& a, const vf& b) {
#if defined(ESM_HAVE_XSIMD) && defined(__AVX2__) && !defined(__AVX512F__)
  const __m256 lo = _mm256_unpacklo_ps(a, b), hi = _mm256_unpackhi_ps(a, b);
  _mm256_storeu_ps(p, _mm256_permute2f128_ps(lo, hi, 0x20));
  _mm256_storeu_ps(p + 8, _mm256_permute2f128_ps(lo, hi, 0x31));
#else
  alignas(64) float ta[kW], tb[kW];
  vstore(ta, a);
  vstore(tb, b);
  for (int i = 0; i < kW; ++i) {
    p[2 * i] = ta[i];
    p[2 * i + 1] = tb[i];
  }
#endif
}

// unroll<N>(f) calls f(std::integral_constant<int, 0>{}) ... f(<N - 1>),
// unrolled in the source. The GEMM micro-kernel (gemm.h) indexes its
// accumulator array only through it: with `for` loops over its rows and
// vectors GCC 12 kept the array on the stack (zeroed there before the K
// loop, stored after it, reloaded by the epilogue: 36 memory operations a
// tile), since its scalar replacement of aggregates runs before such loops
// are unrolled; with constant indices the accumulators stay in registers.
template <class F, int... I>
ESM_ALWAYS_INLINE void unroll_each(F&& f, std::integer_sequence<int, I...>) {
  (f(std::integral_constant<int, I>{}), ...);
}
template <int N, class F>
ESM_ALWAYS_INLINE void unroll(F&& f) {
  unroll_each(f, std::make_integer_sequence<int, N>{});
}

// Micro-kernel tile: kMR output channels x kNR = kNV * kW output positions.
#if defined(ESM_HAVE_XSIMD) && (defined(__AVX512F__) || defined(__aarch64__))
constexpr int kMR = 8;
constexpr int kNV = 3;
#elif defined(ESM_HAVE_XSIMD)
constexpr int kMR = 4;
constexpr int kNV = 3;
#else
constexpr int kMR = 4;
constexpr int kNV = 2;
#endif
constexpr int kNR = kNV * kW;

// The activation as a compile-time functor (the epilogue is instantiated
// once per activation, so there is no branch per vector).
template <Activation A>
ESM_ALWAYS_INLINE vf act_v(const vf& x) {
  if constexpr (A == Activation::None) return x;
  else if constexpr (A == Activation::ReLU) return v_relu(x);
  else if constexpr (A == Activation::ReLU6) return v_relu6(x);
  else if constexpr (A == Activation::GELU) return v_gelu(x);
  else if constexpr (A == Activation::SiLU) return v_silu(x);
  else return v_sigmoid(x);
}

// Calls f.template operator()<A>() for the runtime activation `a`.
template <typename F>
ESM_ALWAYS_INLINE void with_activation(Activation a, F&& f) {
  switch (a) {
    case Activation::None: f.template operator()<Activation::None>(); break;
    case Activation::ReLU: f.template operator()<Activation::ReLU>(); break;
    case Activation::ReLU6: f.template operator()<Activation::ReLU6>(); break;
    case Activation::GELU: f.template operator()<Activation::GELU>(); break;
    case Activation::SiLU: f.template operator()<Activation::SiLU>(); break;
    case Activation::Sigmoid: f.template operator()<Activation::Sigmoid>(); break;
  }
}

namespace detail {
struct ActInplace {
  float* y;
  int64_t n;
  template <Activation A>
  void operator()() const {
    int64_t i = 0;
    for (; i + kW <= n; i += kW) vstore(y + i, act_v<A>(vload(y + i)));
    if (i < n) {
      alignas(64) float t[kW] = {};
      for (int64_t j = i; j < n; ++j) t[j - i] = y[j];
      vstore(t, act_v<A>(vload(t)));
      for (int64_t j = i; j < n; ++j) y[j] = t[j - i];
    }
  }
};
}  // namespace detail

// y[i] = act(y[i]) for i < n, vectorised (the same epilogue the fast convs use).
inline void activation_inplace(float* y, int64_t n, Activation a) {
  if (a == Activation::None) return;
  with_activation(a, detail::ActInplace{y, n});
}

// A grow-only, 64-byte aligned float scratch area. Contents are not kept
// across grow() calls. One per calling thread (thread_local in users).
class Scratch {
 public:
  Scratch() = default;
  Scratch(const Scratch&) = delete;
  Scratch& operator=(const Scratch&) = delete;
  ~Scratch() { release(); }
  float* get(std::size_t n) {
    if (n > cap_) {
      release();
      const std::size_t bytes = (n * sizeof(float) + 63) / 64 * 64;
      void* p = ::operator new(bytes, std::align_val_t(64), std::nothrow);
      ESM_REQUIRE(p != nullptr, ErrorCode::ResourceLimit, "out of memory allocating ", bytes,
                  " bytes of convolution scratch");
      p_ = static_cast<float*>(p);
      cap_ = n;
    }
    return p_;
  }
  // Floats held (what get() grew to so far).
  std::size_t capacity() const { return cap_; }

 private:
  void release() {
    if (p_) ::operator delete(p_, std::align_val_t(64));
    p_ = nullptr;
    cap_ = 0;
  }
  float* p_ = nullptr;
  std::size_t cap_ = 0;
};

// The calling thread's Scratch for one use (kept between calls: no
// allocation in steady state). Inside a parallel region each thread gets
// its own.
enum class ScratchUse { ConvInput, ConvWeights, TileCopy, Winograd, WinogradPost, WinogradPostWeights };
template <ScratchUse U>
inline Scratch& thread_scratch() {
  thread_local Scratch s;
  return s;
}

}  // namespace simd
}  // namespace ops
}  // namespace esm
