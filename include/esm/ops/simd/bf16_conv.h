// esm fast paths: bfloat16 forward convolutions (conv2d / conv3d, groups 1)
// with float32 accumulation, on AMX tiles or AVX512-BF16 dot products.
//
//   y[n, co, o] = act(bias[co] + sum_{ci, tap} bf16(x[n, ci, o*s - p + tap*d]) * bf16(w[co, ci, tap]))
//
// x, w are rounded to bfloat16 (round to nearest even); products and sums are
// float32 (exact products of two bf16 values, float32 adds in the kernel's
// order); bias, activation and y are float32. Against the float32 reference
// the error is that of rounding x and w to 8 significant bits: per output
// about 2^-8 * sqrt(sum (x*w)^2) (random signs), at most 2^-8 * sum |x*w|;
// tests/test_ops_bf16.cpp states and checks the tolerances. Against the
// reference evaluated on bf16-rounded x and w the difference is float32
// accumulation order only.
//
// Data layout (one layout serves both kernels):
//   weights  Bf16Weights: [COB][taps][CB][16 rows][32 bf16], COB = ceil(Cout/16)
//            16-row output blocks, CB = ceil(Cin/32) 32-channel input blocks;
//            row r of block (cob, tap, cb) holds w[cob*16 + r, cb*32 + 0..31, tap]
//            (zero past Cout/Cin): exactly one AMX A tile (16 x 64 bytes).
//   input    the zero-padded, stride-phase-split copy of x of conv_fast.h
//            (PhaseBuffer), in bf16 channel PAIRS: pair-plane cp of image n holds
//            (x[2cp], x[2cp+1]) interleaved per position, i.e. one uint32 per
//            position ("VNNI" order). planeB uint32 per pair-plane (the plane plus
//            32 zero positions). An AMX B tile (16 pairs x 16 positions) for
//            (tap, cb) at output position q is 16 rows of 64 contiguous bytes at
//            pair-planes cb*16 .. cb*16+15, position tapoff[tap] + q: one strided
//            tile load, no packing per tile. AVX512-BF16 reads the same rows as
//            zmm vectors and broadcasts weight pairs (vdpbf16ps).
//   output   blocks of 32 output channels x 32 positions (flattened rows as in
//            gemm.h: q = uh*row + uw, columns past the row end are computed and
//            dropped) accumulated in float32 (4 AMX C tiles, or 16 zmm per
//            8 channels), then bias + activation (the SIMD epilogue of simd.h)
//            and stored to y.
//
// Kernels (Bf16Kernel) are compiled with function-level target attributes,
// so the library builds for any x86-64 (no -march needed) and runs them only
// when cpu_features() reports the ISA (AMX also needs the kernel's tile-data
// permission). Every thread loads the AMX tile configuration before its
// first tile instruction of a call and releases the tiles after its last.
// Results do not depend on the number of threads (every output block is
// computed by one task in a fixed order).
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/simd/bf16_conv.h directly"
#endif

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <memory>
#include <new>
#include <vector>

namespace esm {
namespace ops {
namespace simd {

enum class Bf16Kernel : uint8_t { None = 0, Avx512Bf16, Amx };

inline const char* bf16_kernel_name(Bf16Kernel k) {
  switch (k) {
    case Bf16Kernel::None: return "none (float32)";
    case Bf16Kernel::Avx512Bf16: return "avx512-bf16";
    case Bf16Kernel::Amx: return "amx";
  }
  return "?";
}

// Whether this machine can run kernel k (None: always).
inline bool bf16_kernel_available(Bf16Kernel k) {
#if defined(ESM_HAVE_X86_BF16_KERNELS)
  const CpuFeatures& f = cpu_features();
  switch (k) {
    case Bf16Kernel::None: return true;
    case Bf16Kernel::Avx512Bf16: return f.avx512bf16;
    case Bf16Kernel::Amx: return f.amx();
  }
  return false;
#else
  return k == Bf16Kernel::None;
#endif
}

// The fastest kernel this machine runs: Amx, else Avx512Bf16, else None.
inline Bf16Kernel best_bf16_kernel() {
  if (bf16_kernel_available(Bf16Kernel::Amx)) return Bf16Kernel::Amx;
  if (bf16_kernel_available(Bf16Kernel::Avx512Bf16)) return Bf16Kernel::Avx512Bf16;
  return Bf16Kernel::None;
}

// float32 -> bfloat16, round to nearest even (NaN stays a quiet NaN); the
// conversion VCVTNEPS2BF16 does for normal numbers.
inline uint16_t f32_to_bf16(float f) {
  uint32_t u;
  std::memcpy(&u, &f, 4);
  if ((u & 0x7fffffffu) > 0x7f800000u) return static_cast<uint16_t>((u >> 16) | 0x40u);
  u += 0x7fffu + ((u >> 16) & 1u);
  return static_cast<uint16_t>(u >> 16);
}
inline float bf16_to_f32(uint16_t h) {
  const uint32_t u = uint32_t(h) << 16;
  float f;
  std::memcpy(&f, &u, 4);
  return f;
}
// The float32 value of bf16(f).
inline float round_to_bf16(float f) { return bf16_to_f32(f32_to_bf16(f)); }

// A 64-byte aligned, fixed-size array of T.
template <typename T>
class AlignedArray {
 public:
  AlignedArray() = default;
  explicit AlignedArray(std::size_t n) : n_(n) {
    if (n == 0) return;
    void* p = ::operator new((n * sizeof(T) + 63) / 64 * 64, std::align_val_t(64), std::nothrow);
    ESM_REQUIRE(p != nullptr, ErrorCode::ResourceLimit, "out of memory allocating ", n * sizeof(T),
                " bytes of bf16 weights");
    p_ = static_cast<T*>(p);
    std::memset(p_, 0, n * sizeof(T));
  }
  ~AlignedArray() {
    if (p_) ::operator delete(p_, std::align_val_t(64));
  }
  AlignedArray(const AlignedArray&) = delete;
  AlignedArray& operator=(const AlignedArray&) = delete;
  T* data() { return p_; }
  const T* data() const { return p_; }
  std::size_t size() const { return n_; }

 private:
  T* p_ = nullptr;
  std::size_t n_ = 0;
};

// Forward-conv weights in bf16, packed for the kernels (layout above).
struct Bf16Weights {
  int64_t cout = 0, cin = 0, taps = 0;  // w: [cout, cin, taps...] (groups 1)
  int64_t COB = 0, CB = 0;
  AlignedArray<uint16_t> data;  // [COB][taps][CB][16][32]
  Bf16Weights(int64_t co, int64_t ci, int64_t t)
      : cout(co), cin(ci), taps(t), COB((co + 15) / 16), CB((ci + 31) / 32),
        data(static_cast<std::size_t>(COB * t * CB * 512)) {}
  int64_t cob_stride() const { return taps * CB * 512; }  // uint16 between 16-row blocks
};

// Packs w [cout][cin][taps] (float32, contiguous: a conv2d/conv3d weight with
// groups 1) into bf16.
inline std::shared_ptr<Bf16Weights> pack_bf16_weights(const float* w, int64_t cout, int64_t cin, int64_t taps) {
  auto P = std::make_shared<Bf16Weights>(cout, cin, taps);
  uint16_t* d = P->data.data();
  for (int64_t cob = 0; cob < P->COB; ++cob)
    for (int64_t t = 0; t < taps; ++t)
      for (int64_t cb = 0; cb < P->CB; ++cb) {
        uint16_t* tile = d + ((cob * taps + t) * P->CB + cb) * 512;
        for (int r = 0; r < 16; ++r) {
          const int64_t co = cob * 16 + r;
          if (co >= cout) continue;
          for (int e = 0; e < 32; ++e) {
            const int64_t ci = cb * 32 + e;
            if (ci < cin) tile[r * 32 + e] = f32_to_bf16(w[(co * cin + ci) * taps + t]);
          }
        }
      }
  return P;
}

namespace detail {

// out[i] = bf16(a[i]) | bf16(b[i]) << 16 for i < n (b == nullptr: zeros).
inline void pair_convert_scalar(const float* a, const float* b, uint32_t* out, int64_t n) {
  for (int64_t i = 0; i < n; ++i)
    out[i] = uint32_t(f32_to_bf16(a[i])) | (b ? uint32_t(f32_to_bf16(b[i])) << 16 : 0u);
}

#if defined(ESM_HAVE_X86_BF16_KERNELS)
// GCC 12 reports -Wmaybe-uninitialized false positives inside its AVX-512
// intrinsic headers (GCC bug 105593, see simd.h) in target-attributed code.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wuninitialized"
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#endif
#define ESM_TARGET_BF16 __attribute__((target("avx512f,avx512bw,avx512vl,avx512bf16")))
#define ESM_TARGET_AMX __attribute__((target("amx-tile,amx-bf16,avx512f,avx512bw,avx512vl,avx512bf16")))

ESM_TARGET_BF16 inline void pair_convert_avx512(const float* a, const float* b, uint32_t* out, int64_t n) {
  int64_t i = 0;
  for (; i + 16 <= n; i += 16) {
    const __m256i lo = (__m256i)_mm512_cvtneps_pbh(_mm512_loadu_ps(a + i));
    __m512i v = _mm512_cvtepu16_epi32(lo);
    if (b) {
      const __m256i hi = (__m256i)_mm512_cvtneps_pbh(_mm512_loadu_ps(b + i));
      v = _mm512_or_si512(v, _mm512_slli_epi32(_mm512_cvtepu16_epi32(hi), 16));
    }
    _mm512_storeu_si512(out + i, v);
  }
  if (i < n) pair_convert_scalar(a + i, b ? b + i : nullptr, out + i, n - i);
}

// The AMX tile configuration of the kernel: tiles 0-3 C (16 x 16 float32),
// 4-5 A (16 x 32 bf16), 6-7 B (16 pairs x 16 positions).
struct alignas(64) AmxTileConfig {
  uint8_t palette_id = 1, start_row = 0;
  uint8_t reserved[14] = {};
  uint16_t colsb[16] = {};
  uint8_t rows[16] = {};
};

// kp: channel pairs per k step (16, or 8 for convs with Cin <= 16: A tiles of
// 16 x 16 bf16, B tiles of 8 pairs).
ESM_TARGET_AMX inline void amx_begin(int kp = 16) {
  AmxTileConfig cfg;
  for (int t = 0; t < 8; ++t) {
    cfg.rows[t] = 16;
    cfg.colsb[t] = 64;
  }
  cfg.colsb[4] = cfg.colsb[5] = static_cast<uint16_t>(4 * kp);
  cfg.rows[6] = cfg.rows[7] = static_cast<uint8_t>(kp);
  // GCC's _tile_loadconfig tells the optimiser it reads only 8 bytes of the
  // configuration, which lets it drop the stores above (then TILEZERO faults
  // with #UD): make the whole struct visible to memory first.
  __asm__ volatile("" : : "r"(&cfg) : "memory");
  _tile_loadconfig(&cfg);
}
ESM_TARGET_AMX inline void amx_end() { _tile_release(); }

// acc[m][j] (m < 16*mb, j < 32; row stride 32 floats) = sum_{tap, ci}
//   A[block m/16][tap][ci/32][m%16][ci%32] * B(ci, tapoff[tap] + j)
// with B(ci, pos) the bf16 of pair-plane ci/2 at pos (element ci%2).
// A: the weights of the first 16-row block; a_stride uint16 to the second.
ESM_TARGET_AMX inline void amx_block(const uint16_t* A, int64_t a_stride, const uint32_t* B, int64_t planeB,
                                     const int64_t* tapoff, int64_t taps, int64_t CB, int mb, float* acc) {
  _tile_zero(0);
  _tile_zero(1);
  _tile_zero(2);
  _tile_zero(3);
  const long bstride = long(planeB) * 4;
  for (int64_t t = 0; t < taps; ++t) {
    const uint32_t* bt = B + tapoff[t];
    const uint16_t* at = A + t * CB * 512;
    for (int64_t cb = 0; cb < CB; ++cb) {
      const uint32_t* b0 = bt + cb * 16 * planeB;
      _tile_loadd(6, b0, bstride);
      _tile_loadd(7, b0 + 16, bstride);
      _tile_loadd(4, at + cb * 512, 64);
      _tile_dpbf16ps(0, 4, 6);
      _tile_dpbf16ps(1, 4, 7);
      if (mb == 2) {
        _tile_loadd(5, at + a_stride + cb * 512, 64);
        _tile_dpbf16ps(2, 5, 6);
        _tile_dpbf16ps(3, 5, 7);
      }
    }
  }
  _tile_stored(0, acc, 128);
  _tile_stored(1, acc + 16, 128);
  if (mb == 2) {
    _tile_stored(2, acc + 16 * 32, 128);
    _tile_stored(3, acc + 16 * 32 + 16, 128);
  }
}

// Same contract as amx_block, with vdpbf16ps: 8 output rows x 32 positions
// (16 zmm accumulators) at a time; kp channel pairs per input block (16, or
// 8 when Cin <= 16).
ESM_TARGET_BF16 inline void avx512bf16_block(const uint16_t* A, int64_t a_stride, const uint32_t* B, int64_t planeB,
                                             const int64_t* tapoff, int64_t taps, int64_t CB, int mb, float* acc,
                                             int kp = 16) {
  for (int m0 = 0; m0 < 16 * mb; m0 += 8) {
    const uint16_t* Ab = A + (m0 / 16) * a_stride;
    const int r0 = m0 % 16;
    __m512 c[8][2];
    for (int r = 0; r < 8; ++r) c[r][0] = c[r][1] = _mm512_setzero_ps();
    for (int64_t t = 0; t < taps; ++t) {
      const uint32_t* bt = B + tapoff[t];
      for (int64_t cb = 0; cb < CB; ++cb) {
        const uint32_t* a32 = reinterpret_cast<const uint32_t*>(Ab + (t * CB + cb) * 512) + r0 * 16;
        const uint32_t* b0 = bt + cb * 16 * planeB;
        for (int jj = 0; jj < kp; ++jj) {
          const uint32_t* bp = b0 + jj * planeB;
          const __m512bh v0 = (__m512bh)_mm512_loadu_si512(bp);
          const __m512bh v1 = (__m512bh)_mm512_loadu_si512(bp + 16);
          for (int r = 0; r < 8; ++r) {
            const __m512bh w = (__m512bh)_mm512_set1_epi32(int(a32[r * 16 + jj]));
            c[r][0] = _mm512_dpbf16_ps(c[r][0], w, v0);
            c[r][1] = _mm512_dpbf16_ps(c[r][1], w, v1);
          }
        }
      }
    }
    for (int r = 0; r < 8; ++r) {
      _mm512_storeu_ps(acc + (m0 + r) * 32, c[r][0]);
      _mm512_storeu_ps(acc + (m0 + r) * 32 + 16, c[r][1]);
    }
  }
}

// Peak-throughput loops (bench/bench_layers.cpp): `iters` rounds of
// register-only bf16 dot products, returning a value that depends on them.
// AMX: 4 independent TDPBF16PS (16x16x32 MACs each) per round, no loads.
ESM_TARGET_AMX inline float amx_peak_loop(int64_t iters) {
  alignas(64) static const uint16_t ones[16 * 32] = {};
  alignas(64) float out[16 * 16];
  amx_begin();
  _tile_zero(0);
  _tile_zero(1);
  _tile_zero(2);
  _tile_zero(3);
  _tile_loadd(4, ones, 64);
  _tile_loadd(5, ones, 64);
  _tile_loadd(6, ones, 64);
  _tile_loadd(7, ones, 64);
  for (int64_t i = 0; i < iters; ++i) {
    _tile_dpbf16ps(0, 4, 6);
    _tile_dpbf16ps(1, 4, 7);
    _tile_dpbf16ps(2, 5, 6);
    _tile_dpbf16ps(3, 5, 7);
  }
  _tile_stored(0, out, 64);
  amx_end();
  return out[0];
}
// AVX512-BF16: 24 independent VDPBF16PS (16 lanes x 2 MACs) per round.
ESM_TARGET_BF16 inline float avx512bf16_peak_loop(int64_t iters) {
  __m512 c[24];
  for (int i = 0; i < 24; ++i) c[i] = _mm512_set1_ps(float(i));
  const __m512bh a = (__m512bh)_mm512_set1_epi32(0x3f803f80), b = (__m512bh)_mm512_set1_epi32(0x00010001);
  for (int64_t it = 0; it < iters; ++it)
    for (int i = 0; i < 24; ++i) c[i] = _mm512_dpbf16_ps(c[i], a, b);
  __m512 s = _mm512_setzero_ps();
  for (int i = 0; i < 24; ++i) s = _mm512_add_ps(s, c[i]);
  return _mm512_reduce_add_ps(s);
}
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic pop
#endif
#endif

// Multiply-accumulates one round of amx_peak_loop / avx512bf16_peak_loop does.
constexpr double kAmxPeakMacsPerIter = 4.0 * 16 * 16 * 32;
constexpr double kAvx512Bf16PeakMacsPerIter = 24.0 * 32;
// Runs the peak loop of kernel k (which must be available); 0 for None.
inline float bf16_peak_loop(Bf16Kernel k, int64_t iters) {
#if defined(ESM_HAVE_X86_BF16_KERNELS)
  if (k == Bf16Kernel::Amx) return amx_peak_loop(iters);
  if (k == Bf16Kernel::Avx512Bf16) return avx512bf16_peak_loop(iters);
#else
  (void)k, (void)iters;
#endif
  return 0.0f;
}

inline void pair_convert(const float* a, const float* b, uint32_t* out, int64_t n) {
#if defined(ESM_HAVE_X86_BF16_KERNELS)
  if (cpu_features().avx512bf16) {
    pair_convert_avx512(a, b, out, n);
    return;
  }
#endif
  pair_convert_scalar(a, b, out, n);
}

// Bias + activation of a 32 x 32 accumulator block and its store to y.
struct Bf16Store {
  const float* acc;  // [32][32]
  int rows;          // valid output channels (<= 32)
  const float* bias;  // rows values or null
  float* y;           // output channel 0 of the block, at the block's first position
  int64_t ldy;        // floats between output channels
  const TileSeg* seg;
  int nseg;
  template <Activation A>
  ESM_ALWAYS_INLINE void operator()() const {
    alignas(64) float t[32];
    const bool direct = nseg == 1 && seg[0].len == 32;  // one full run: vector stores straight to y
    for (int r = 0; r < rows; ++r) {
      const float* a = acc + r * 32;
      const vf b = vset(bias ? bias[r] : 0.0f);
      float* yr = y + r * ldy;
      if (direct) {
        float* yd = yr + seg[0].ypos;
        for (int v = 0; v < 32; v += kW) vstore(yd + v, act_v<A>(vadd(vload(a + v), b)));
        continue;
      }
      for (int v = 0; v < 32; v += kW) vstore(t + v, act_v<A>(vadd(vload(a + v), b)));
      for (int s = 0; s < nseg; ++s) {
        float* yd = yr + seg[s].ypos;
        const float* ts = t + seg[s].c0;
        for (int i = 0; i < seg[s].len; ++i) yd[i] = ts[i];
      }
    }
  }
};

inline Scratch& scratch_bf16_input() {
  thread_local Scratch s;
  return s;
}

}  // namespace detail

// Any forward conv with groups == 1 (kernel, stride, padding, dilation; 2-d
// convs with depth 1), on kernel `kern` (Amx or Avx512Bf16, available).
// W: pack_bf16_weights of w [Cout, Cin, kd*kh*kw]. Chunked like
// conv_forward_gemm when the bf16 input copy would exceed max_buffer_floats
// uint32 (each holds a channel pair).
inline void conv_forward_bf16(const float* x, const Bf16Weights& W, const float* bias, float* y,
                              const ::esm::ops::detail::ConvGeom& g, Activation act, Bf16Kernel kern,
                              int64_t max_buffer_floats = kMaxPhaseBufferFloats) {
  ESM_CHECK(g.groups == 1 && W.cin == g.cin && W.cout == g.cout && W.taps == g.k[0] * g.k[1] * g.k[2]);
  ESM_REQUIRE(kern != Bf16Kernel::None && bf16_kernel_available(kern), ErrorCode::Unsupported,
              "bf16 convolution: kernel ", bf16_kernel_name(kern), " is not available on this machine");
#if !defined(ESM_HAVE_X86_BF16_KERNELS)
  (void)x, (void)bias, (void)y, (void)act, (void)max_buffer_floats;
#else
  // Channel pairs per input block: 16 (32 channels), or 8 when Cin <= 16
  // (half-height B tiles: no all-zero channel pairs to copy and read).
  const int kp = g.cin <= 16 ? 8 : 16;
  const int64_t cin = g.cin, cout = g.cout, taps = W.taps, CB = W.CB, CP = CB * kp;
  const PhaseChunks pc = plan_phase_chunks(g, g.n * CP, max_buffer_floats);
  const int cd = pc.cd;
  const int64_t rows_total = pc.rows_total, chunk = pc.chunk;
  const int64_t in_plane = g.in[0] * g.in[1] * g.in[2];
  const int64_t OD = g.out[0], OH = g.out[1], OW = g.out[2], ldy = OD * OH * OW;
  const int64_t COB2 = ceil_div(W.COB, 2);  // 32-channel output superblocks
  const int nt = num_threads();
  for (int64_t o0 = 0; o0 < rows_total; o0 += chunk) {
    const int64_t n_out = std::min(chunk, rows_total - o0);
    const PhaseBuffer b = phase_buffer_for(g, pc, o0, n_out);
    const int64_t plane = b.plane();
    const int64_t planeB = (plane + 32 + 15) / 16 * 16;
    // This thread's tap offsets, kept between calls (no allocation in steady state).
    thread_local std::vector<int64_t> tl_tapoff;
    std::vector<int64_t>& tapoff = tl_tapoff;
    tapoff.resize(static_cast<std::size_t>(taps));
    phase_tap_offsets(g.k, g.dil, b, tapoff.data());
    uint32_t* buf = reinterpret_cast<uint32_t*>(
        detail::scratch_bf16_input().get(static_cast<std::size_t>(g.n * CP * planeB)));
    const ChunkGrid cg = chunk_grid(g, cd, o0, n_out);  // output grid of this chunk
    const int64_t UD = cg.UD, UH = cg.UH, UW = cg.UW, rd = cg.rd, rh = cg.rh;
    const int64_t slice = b.Lc[1] * b.Lc[2], row = b.Lc[2];
    const int64_t qlen = (UH - 1) * row + UW;
    const int64_t qblocks = ceil_div(qlen, 32);
    const int64_t ntasks = g.n * UD * qblocks;
    const int64_t nfill = g.n * CP;
    const double macs = double(g.n) * double(UD) * double(qlen) * double(cout) * double(cin * taps);
    const bool parallel = macs >= kParallelMinMacs && nt > 1;
    (void)parallel;
#if defined(_OPENMP)
#pragma omp parallel if (parallel)
#endif
    {
#if defined(_OPENMP)
#pragma omp for schedule(static)
#endif
      for (int64_t i = 0; i < nfill; ++i) {
        const int64_t n = i / CP, cp = i % CP;
        uint32_t* dst = buf + i * planeB;
        const int64_t c0 = 2 * cp, c1 = 2 * cp + 1;
        if (c0 >= cin) {
          std::memset(dst, 0, sizeof(uint32_t) * static_cast<std::size_t>(planeB));
          continue;
        }
        thread_local Scratch tmp;
        float* t0 = tmp.get(static_cast<std::size_t>(2 * plane));
        float* t1 = t0 + plane;
        fill_phase_rows(x + (n * cin + c0) * in_plane, b, t0, 0, b.rows_per_channel());
        if (c1 < cin) fill_phase_rows(x + (n * cin + c1) * in_plane, b, t1, 0, b.rows_per_channel());
        detail::pair_convert(t0, c1 < cin ? t1 : nullptr, dst, plane);
        std::memset(dst + plane, 0, sizeof(uint32_t) * static_cast<std::size_t>(planeB - plane));
      }
      if (kern == Bf16Kernel::Amx) detail::amx_begin(kp);
      alignas(64) float acc[32 * 32];
      detail::TileSeg seg[33];
#if defined(_OPENMP)
#pragma omp for schedule(dynamic, 4) nowait  // the region's end is the barrier
#endif
      for (int64_t ti = 0; ti < ntasks; ++ti) {
        const int64_t qb = ti % qblocks, ud = (ti / qblocks) % UD, n = ti / (qblocks * UD);
        const int64_t q0 = qb * 32, qend = std::min(q0 + 32, qlen);
        int nseg = 0;
        for (int64_t q = q0; q < qend;) {
          const int64_t uh = q / row, uw = q - uh * row;
          if (uw >= UW) {
            q = (uh + 1) * row;
            continue;
          }
          const int64_t len = std::min(UW - uw, qend - q);
          seg[nseg].c0 = static_cast<int>(q - q0);
          seg[nseg].len = static_cast<int>(len);
          seg[nseg].ypos = ((ud + rd) * OH + uh + rh) * OW + uw;
          ++nseg;
          q += len;
        }
        if (nseg == 0) continue;
        const uint32_t* B = buf + n * CP * planeB + ud * slice + q0;
        for (int64_t s = 0; s < COB2; ++s) {
          const int mb = static_cast<int>(std::min<int64_t>(2, W.COB - 2 * s));
          const uint16_t* A = W.data.data() + 2 * s * W.cob_stride();
          if (kern == Bf16Kernel::Amx)
            detail::amx_block(A, W.cob_stride(), B, planeB, tapoff.data(), taps, CB, mb, acc);
          else
            detail::avx512bf16_block(A, W.cob_stride(), B, planeB, tapoff.data(), taps, CB, mb, acc, kp);
          const int rows = static_cast<int>(std::min<int64_t>(32, cout - 32 * s));
          with_activation(act, detail::Bf16Store{acc, rows, bias ? bias + 32 * s : nullptr,
                                                 y + (n * cout + 32 * s) * ldy, ldy, seg, nseg});
        }
      }
      if (kern == Bf16Kernel::Amx) detail::amx_end();
    }
  }
#endif
}

}  // namespace simd
}  // namespace ops
}  // namespace esm
