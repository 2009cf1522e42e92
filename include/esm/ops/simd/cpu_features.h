// esm fast paths: run-time CPU feature detection for the bfloat16 kernels.
//
//   cpu_features()   what this CPU and OS support, detected once (cached):
//     avx512f, avx512bw, avx512bf16   CPUID leaf 7 (sub-leaf 0 and 1) plus
//                                     XGETBV (the OS saves the zmm/opmask state)
//     amx_tile, amx_bf16              CPUID leaf 7, XGETBV (XTILECFG/XTILEDATA
//                                     enabled in XCR0) and, on Linux, the
//                                     per-process permission to use tile data,
//                                     requested from the kernel with
//                                     arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)
//     amx_permitted                   that request succeeded (false: AMX unusable
//                                     even if the CPU has it; the AVX512-BF16 or
//                                     float32 path runs instead)
//
// Everything is false on non-x86-64 targets and on compilers without the
// intrinsics (then only the float32 paths exist). Nothing here needs
// -march=native: the kernels that use these features are compiled with
// function-level target attributes (bf16_conv.h) and only called when the
// corresponding flag is true.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/simd/cpu_features.h directly"
#endif

#include <cstdint>
#include <string>

// ESM_HAVE_X86_BF16_KERNELS: the compiler can build the AMX / AVX512-BF16
// kernels with target attributes (GCC >= 11, Clang >= 12, x86-64).
#if !defined(ESM_NO_BF16_KERNELS) && defined(__x86_64__) &&                                   \
    ((defined(__clang__) && __clang_major__ >= 12) || (!defined(__clang__) && defined(__GNUC__) && __GNUC__ >= 11))
#define ESM_HAVE_X86_BF16_KERNELS 1
#include <cpuid.h>
#include <immintrin.h>
#if defined(__linux__)
#include <sys/syscall.h>
#include <unistd.h>
#endif
#endif

namespace esm {
namespace ops {
namespace simd {

struct CpuFeatures {
  bool avx512f = false, avx512bw = false, avx512bf16 = false;
  bool amx_tile = false, amx_bf16 = false, amx_permitted = false;
  std::string str() const {
    std::string s;
    auto add = [&](bool on, const char* n) {
      if (on) s += (s.empty() ? "" : " ") + std::string(n);
    };
    add(avx512f, "avx512f");
    add(avx512bw, "avx512bw");
    add(avx512bf16, "avx512_bf16");
    add(amx_tile, "amx_tile");
    add(amx_bf16, "amx_bf16");
    add(amx_permitted, "amx_permitted");
    return s.empty() ? "none" : s;
  }
  // AMX usable: CPU, OS state and the kernel's permission.
  bool amx() const { return amx_tile && amx_bf16 && amx_permitted; }
};

namespace detail {

#if defined(ESM_HAVE_X86_BF16_KERNELS)
inline uint64_t xgetbv0() {
  uint32_t lo = 0, hi = 0;
  __asm__ volatile("xgetbv" : "=a"(lo), "=d"(hi) : "c"(0));
  return (uint64_t(hi) << 32) | lo;
}
#endif

inline CpuFeatures detect_cpu_features() {
  CpuFeatures f;
#if defined(ESM_HAVE_X86_BF16_KERNELS)
  unsigned a = 0, b = 0, c = 0, d = 0;
  if (!__get_cpuid(1, &a, &b, &c, &d)) return f;
  const bool osxsave = (c >> 27) & 1;
  if (!osxsave) return f;
  const uint64_t xcr0 = xgetbv0();
  const bool os_avx512 = (xcr0 & 0xE6) == 0xE6;            // xmm, ymm, opmask, zmm_hi256, hi16_zmm
  const bool os_amx = (xcr0 & (3ull << 17)) == (3ull << 17);  // XTILECFG, XTILEDATA
  if (__get_cpuid_max(0, nullptr) < 7) return f;
  __cpuid_count(7, 0, a, b, c, d);
  f.avx512f = os_avx512 && ((b >> 16) & 1);
  f.avx512bw = os_avx512 && ((b >> 30) & 1);
  f.amx_bf16 = os_amx && ((d >> 22) & 1);
  f.amx_tile = os_amx && ((d >> 24) & 1);
  unsigned a1 = 0, b1 = 0, c1 = 0, d1 = 0;
  __cpuid_count(7, 1, a1, b1, c1, d1);
  f.avx512bf16 = f.avx512f && f.avx512bw && ((a1 >> 5) & 1);
#if defined(__linux__)
  if (f.amx_tile && f.amx_bf16) {
    constexpr long kArchReqXcompPerm = 0x1023, kXfeatureXtiledata = 18;
    f.amx_permitted = syscall(SYS_arch_prctl, kArchReqXcompPerm, kXfeatureXtiledata) == 0;
  }
#else
  f.amx_permitted = f.amx_tile && f.amx_bf16;  // other OSes enable AMX state without a request
#endif
  // The AMX kernel's epilogue and packing use AVX-512 too.
  if (!(f.avx512f && f.avx512bw)) f.amx_permitted = false;
#endif
  return f;
}

}  // namespace detail

// Detected once per process (thread-safe static initialisation).
inline const CpuFeatures& cpu_features() {
  static const CpuFeatures f = detail::detect_cpu_features();
  return f;
}

}  // namespace simd
}  // namespace ops
}  // namespace esm
