// esm: float16 and bfloat16 storage types and their exact conversions.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/core/half.h directly"
#endif

#include <cstdint>
#include <cstring>

namespace esm {

// IEEE 754 binary16, storage only (compute happens in float32).
struct Half {
  uint16_t bits = 0;
};

// bfloat16 (the upper 16 bits of a float32), storage only.
struct BFloat16 {
  uint16_t bits = 0;
};

inline uint32_t float_bits(float f) {
  uint32_t u;
  std::memcpy(&u, &f, 4);
  return u;
}

inline float bits_float(uint32_t u) {
  float f;
  std::memcpy(&f, &u, 4);
  return f;
}

// Round to nearest even; NaN stays NaN, overflow goes to inf.
inline Half float_to_half(float f) {
  const uint32_t x = float_bits(f);
  const uint32_t sign = (x >> 16) & 0x8000u;
  const uint32_t absx = x & 0x7fffffffu;
  Half h;
  if (absx >= 0x7f800000u) {  // inf or NaN
    h.bits = static_cast<uint16_t>(sign | 0x7c00u | (absx > 0x7f800000u ? 0x200u : 0u));
    return h;
  }
  if (absx >= 0x477ff000u) {  // rounds to >= 65520: overflow to inf
    h.bits = static_cast<uint16_t>(sign | 0x7c00u);
    return h;
  }
  if (absx < 0x38800000u) {  // subnormal half or zero
    // value = absx as float; half subnormal unit is 2^-24
    const float a = bits_float(absx);
    // scale so that one half-subnormal ulp is 1.0, then round to nearest even
    const float scaled = a * 16777216.0f;  // 2^24
    uint32_t m = static_cast<uint32_t>(scaled);
    const float rem = scaled - static_cast<float>(m);
    if (rem > 0.5f || (rem == 0.5f && (m & 1u))) ++m;
    h.bits = static_cast<uint16_t>(sign | m);
    return h;
  }
  // normal: rebias exponent 127 -> 15, keep 10 mantissa bits, round to nearest even
  uint32_t mant = absx & 0x7fffffu;
  uint32_t exp = ((absx >> 23) & 0xffu) - 127u + 15u;
  uint32_t out = (exp << 10) | (mant >> 13);
  const uint32_t rest = mant & 0x1fffu;
  if (rest > 0x1000u || (rest == 0x1000u && (out & 1u))) ++out;  // may carry into exponent: fine
  h.bits = static_cast<uint16_t>(sign | out);
  return h;
}

inline float half_to_float(Half h) {
  const uint32_t sign = (static_cast<uint32_t>(h.bits) & 0x8000u) << 16;
  const uint32_t exp = (h.bits >> 10) & 0x1fu;
  const uint32_t mant = h.bits & 0x3ffu;
  if (exp == 0) {
    const float v = static_cast<float>(mant) * (1.0f / 16777216.0f);
    return sign ? -v : v;
  }
  if (exp == 31) return bits_float(sign | 0x7f800000u | (mant << 13));
  return bits_float(sign | ((exp - 15u + 127u) << 23) | (mant << 13));
}

// Round to nearest even; NaN stays a quiet NaN.
inline BFloat16 float_to_bfloat16(float f) {
  uint32_t x = float_bits(f);
  BFloat16 b;
  if ((x & 0x7fffffffu) > 0x7f800000u) {
    b.bits = static_cast<uint16_t>((x >> 16) | 0x40u);
    return b;
  }
  const uint32_t lsb = (x >> 16) & 1u;
  x += 0x7fffu + lsb;
  b.bits = static_cast<uint16_t>(x >> 16);
  return b;
}

inline float bfloat16_to_float(BFloat16 b) { return bits_float(static_cast<uint32_t>(b.bits) << 16); }

}  // namespace esm
