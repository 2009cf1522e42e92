// esm fast paths: the implicit-GEMM engine behind every fast convolution.
//
// A convolution (forward or one stride phase of a transposed one) is, per
// image n and group g, the matrix product
//
//   Y[co, q] = act(bias[co] + sum_k A[co, k] * B[k, q])
//
// with A the weights (cout/G x K, packed once per call into kMR-row panels)
// and B never materialised: row k of B is a contiguous run of an input
// buffer, B[k, q] = X[koff[k] + q]. The input buffer is laid out (see
// conv_fast.h) so that every kernel tap k is a constant offset koff[k] and
// the output position q advances by 1 along a row and by `row` per output
// row ("flattened rows": the columns between the end of an output row and
// the start of the next are computed and dropped). For 1x1 convolutions the
// buffer is the input tensor itself (a plain GEMM, no copy).
//
// Register tiling: a micro-kernel keeps kMR x kNR accumulators (kNR = kNV
// SIMD vectors along q) in registers over the whole K loop: per k it loads
// kNV vectors of B and broadcasts kMR weights (8 x 48 on AVX-512). The tile
// loop for one block of q visits every weight panel while that block's B
// rows are hot in L1/L2 (for a 3x3 conv the K rows of one q tile overlap:
// Cin*KH rows of ~kNR+KW floats); a team's 1/16 expansions (short K, many
// panels) loop the other way round, each panel over a run of tiles
// (GemmOrder). Bias + activation are applied in registers before the single
// store of each output (fused epilogue).
//
// Where B's rows overlap (a 3x3 conv: the taps of one input row are
// neighbouring offsets, so a tile's Cin*KH rows of ~kNR+KW floats serve all
// its K rows) they are read in place: a packed K x kNR copy would triple the
// tile's L1 footprint (measured 2-16% slower). Where each row lies apart
// from the one before it in k (1x1 convs, plain GEMMs: K streams a plane
// apart; stride-2 convs, whose taps alternate between phase planes: see
// rows_packable) a tile that feeds many weight panels has its first panel
// write the B vectors it loads into a contiguous copy, which the other
// panels read (see kPackMinPanels). The next tile's output lines are
// prefetched for writing. Per task the output slices (3-d depth) are the
// outer loop, then the stride phases, then the q tiles, so a 3-d conv
// re-reads each input slice from L2 for its KD output slices and a
// transposed conv its input region for all phases.
//
// Threads: one OpenMP region per call: a prep loop (input copy, weight
// packing), then dynamically scheduled tasks = (image, group, run of q
// tiles, run of output slices, run of weight panels). Problems under
// kParallelMinMacs run on the calling thread. Every output element is
// computed by one task in a fixed order: results do not depend on the
// number of threads (bit for bit).
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/simd/gemm.h directly"
#endif

#include <algorithm>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <vector>

namespace esm {
namespace ops {
namespace simd {

// One output phase of an implicit-GEMM convolution (forward convs have one).
struct GemmPhase {
  int64_t K = 0;                // reduction length
  std::vector<int64_t> koff;    // [K]: offset of B row k inside an (n, g) input block
  const float* A = nullptr;     // packed weights of group 0 (see pack_panel)
  int64_t a_group_stride = 0;   // floats between the packed weights of consecutive groups
  int64_t UD = 1, UH = 1, UW = 1;  // output grid of the phase
  int64_t rd = 0, rh = 0, rw = 0;  // y position = stride * u + r per dim

  // K rows of B, row k at k * stride (a 1x1 conv's input channels, a plain
  // GEMM's rows). koff keeps its storage: no allocation in steady state.
  void set_row_stride(int64_t k_rows, int64_t stride) {
    K = k_rows;
    koff.resize(static_cast<std::size_t>(K));
    for (int64_t k = 0; k < K; ++k) koff[static_cast<std::size_t>(k)] = k * stride;
  }
};

// The loop order inside a task (run_gemm_conv). Tiles outer: each q tile
// visits every weight panel while its B rows are hot in L1. Panels outer:
// each panel sweeps the task's run of tiles, writing its output rows left to
// right. Auto picks panels outer only where it measured faster (a team's
// expansions at 1/16; see run_gemm_conv), tiles outer otherwise. Every output
// is the same sum in the same order either way: the bits do not depend on it.
enum class GemmOrder { Auto, TilesOuter, PanelsOuter };

// The whole problem: input buffer, output tensor, phases.
struct GemmConv {
  int64_t N = 1, G = 1, cout_g = 1;
  const float* X = nullptr;  // input buffer
  int64_t x_len = 0;         // floats readable from X (reads past it are packed)
  // When > 0: each B row holds only row_len readable floats from its start
  // (B rows taken from separate tensors, conv_pointwise_rows), and a tile
  // reaching past that is packed instead; x_len is then not consulted.
  int64_t row_len = 0;
  int64_t x_block = 0;       // floats between (n, g) input blocks: block (n, g) at X + (n*G + g)*x_block
  int64_t slice = 0;         // buffer step per output slice ud
  int64_t row = 0;           // buffer step per output row uh (q = uh*row + uw)
  float* Y = nullptr;        // [N, G*cout_g, OD, OH, OW]
  int64_t OD = 1, OH = 1, OW = 1;
  int64_t sd = 1, sh = 1, sw = 1;  // output strides of the phases (1 for forward convs)
  const float* bias = nullptr;     // [G*cout_g] or null
  Activation act = Activation::None;
  GemmOrder order = GemmOrder::Auto;  // PanelsOuter applies to single-phase 2-d problems only
  // phases[0 .. num_phases): the problem's phases. The vector only grows, so
  // a GemmConv reused call after call (a thread's workspace, see
  // workspace()) keeps the phases' koff storage: no allocation in steady state.
  std::vector<GemmPhase> phases;
  std::size_t num_phases = 0;

  // Appends a phase (fields reset, koff emptied but its storage kept).
  GemmPhase& add_phase() {
    if (num_phases == phases.size()) phases.emplace_back();
    GemmPhase& p = phases[num_phases++];
    std::vector<int64_t> koff = std::move(p.koff);
    p = GemmPhase();
    p.koff = std::move(koff);
    p.koff.clear();
    return p;
  }
  // Resets every field to its default, keeping the phases' storage.
  void clear() {
    std::vector<GemmPhase> keep = std::move(phases);
    *this = GemmConv();
    phases = std::move(keep);
  }
  // This thread's reusable problem object number `slot` (one per call site,
  // so that their phase counts stay stable), cleared.
  static GemmConv& workspace(int slot) {
    thread_local GemmConv ws[4];
    ws[slot].clear();
    return ws[slot];
  }
};

inline int64_t ceil_div(int64_t a, int64_t b) { return (a + b - 1) / b; }

// Whether K rows of B, `stride` floats apart and read in place, crowd the
// L1 data cache: its sets repeat every 4 KiB (64 sets of 64-byte lines on
// every x86 kind in bench/RESULTS.md), so rows whose starts fall into fewer
// than 4 distinct line slots modulo 4 KiB compete for the same few sets'
// ways and evict each other between the weight panels that reuse them.
// Planes of 192x624 floats (a multiple of 4 KiB) cost 20-35% in 1x1 GEMMs
// with K = 16..96 on a Zen 3 against a stride 16 floats longer; 96x312
// planes (4 slots) cost nothing measurable (RESULTS.md, 2026-12-22, Zen 3).
inline bool rows_crowd_l1(int64_t stride, int64_t K) {
  if (K <= 8) return false;
  constexpr int64_t kPeriod = 1024, kSlot = 16;  // floats: 4 KiB, one 64-byte line
  bool seen[kPeriod / kSlot] = {};
  int distinct = 0;
  for (int64_t k = 0; k < std::min<int64_t>(K, kPeriod / kSlot); ++k) {
    const int64_t slot = (k * stride) % kPeriod / kSlot;
    if (!seen[slot]) seen[slot] = true, ++distinct;
  }
  return distinct < 4;
}

// The smallest row stride >= n, a multiple of 16 floats, whose rows do not
// crowd the L1 (rows_crowd_l1) for any K: for a buffer the caller lays out.
inline int64_t uncrowded_stride(int64_t n) {
  int64_t s = ceil_div(std::max<int64_t>(n, 1), 16) * 16;
  while (rows_crowd_l1(s, 64)) s += 16;
  return s;
}

// For a buffer that a GEMM reads in place, `rows` rows `stride` floats apart
// with the first n floats of each written: zeroes each row's columns
// [n, min(stride, n rounded up to kNR)), which the last q tile computes and
// drops, so that they read zeros, not stale or never-written floats.
inline void zero_tile_tails(float* buf, int64_t rows, int64_t stride, int64_t n) {
  const int64_t tail = std::min(stride, ceil_div(n, kNR) * kNR) - n;
  if (tail <= 0) return;
  for (int64_t r = 0; r < rows; ++r)
    std::memset(buf + r * stride + n, 0, sizeof(float) * static_cast<std::size_t>(tail));
}

// Floats of packed weights for an M x K matrix.
inline int64_t packed_weights_size(int64_t M, int64_t K) { return ceil_div(M, kMR) * kMR * std::max<int64_t>(K, 1); }

// Packs panel p of A[m][k] = a(m, k) (m < M, k < K): panels of kMR rows,
// k-major inside a panel: out[(p*K + k)*kMR + r] = A[p*kMR + r][k], zero
// rows past M. All panels: packed_weights_size(M, K) floats.
template <typename F>
inline void pack_panel(float* out, int64_t M, int64_t K, int64_t p, F&& a) {
  float* o = out + p * K * kMR;
  for (int64_t k = 0; k < K; ++k)
    for (int r = 0; r < kMR; ++r) {
      const int64_t m = p * kMR + r;
      o[k * kMR + r] = m < M ? a(m, k) : 0.0f;
    }
}

namespace detail {

// A run of a tile's columns that lands contiguously (stride ystep) in y.
struct TileSeg {
  int c0, len;
  int64_t ypos;
};

// K-loop unrolling of the micro-kernel (4 measured best on AVX-512: +5% over 2).
#ifndef ESM_KUNROLL
#define ESM_KUNROLL 4
#endif
#ifndef ESM_GEMM_PREFETCH
#define ESM_GEMM_PREFETCH 1
#endif
// Tiles outer, a q tile whose B rows are packable (rows_packable: each at
// least kNR floats from the one before it in k),
// with K >= kPackMinK and at least kPackMinPanels weight panels in its task,
// runs its first panel on the rows in place while copying them into one
// contiguous K x kNR panel (run_tile_packing), and its other panels on the
// copy: their loads are then one sequential stream instead of K rows a
// plane apart, with no per-k offset lookup. Same bits (the same values in
// the same order). Same-process A/B, 2-core AMD EPYC (Zen 3, AVX2), min of
// 10 alternating calls: the 1x1 convs of S/M/L with >= 8 panels took
// 0.66-0.95 of the time on one thread and 0.74-0.91 on two (cache-warm
// inputs), 0.79-1.0 with the caches flushed between calls; ties (0.97-1.06)
// at 4-6 panels or K = 8, hence the limits. Inside the networks (profiled,
// 8 alternating rounds): M's pw/pwl convs median 0.93 (pwl 0.76-0.92),
// depthwise convs (untouched) 1.00. ESM_GEMM_PACK_TILES=0 turns it off.
// AVX-512 machines were not measured.
#ifndef ESM_GEMM_PACK_TILES
#define ESM_GEMM_PACK_TILES 1
#endif
constexpr int64_t kPackMinPanels = 8, kPackMinK = 16;
#define ESM_PRAGMA_(x) _Pragma(#x)
#if defined(__GNUC__) && !defined(__clang__)
#define ESM_GCC_UNROLL(n) ESM_PRAGMA_(GCC unroll n)
#else
#define ESM_GCC_UNROLL(n)
#endif

// One k step: c[r][v] += A[k*kMR + r] * b[v*kW + lane].
template <int R>
ESM_ALWAYS_INLINE void tile_zero(vf (&c)[R][kNV]) {
  unroll<R>([&](auto r) ESM_INLINE_LAMBDA { unroll<kNV>([&](auto v) ESM_INLINE_LAMBDA { c[r][v] = vzero(); }); });
}
// c[r][v] += a[r] * bv[v]: one k step on B vectors already loaded.
template <int R>
ESM_ALWAYS_INLINE void tile_fma(const float* ESM_RESTRICT a, const vf (&bv)[kNV], vf (&c)[R][kNV]) {
  unroll<R>([&](auto r) ESM_INLINE_LAMBDA {
    const vf ar = vset(a[r]);
    unroll<kNV>([&](auto v) ESM_INLINE_LAMBDA { c[r][v] = vfma(ar, bv[v], c[r][v]); });
  });
}
template <int R>
ESM_ALWAYS_INLINE void tile_step(const float* ESM_RESTRICT a, const float* ESM_RESTRICT b, vf (&c)[R][kNV]) {
  vf bv[kNV];
  unroll<kNV>([&](auto v) ESM_INLINE_LAMBDA { bv[v] = vload(b + v * kW); });
  tile_fma<R>(a, bv, c);
}

// B row k of the next tile (pf: that tile's B, the same koff) into L2.
ESM_ALWAYS_INLINE void prefetch_tile_row(const float* pf, const int64_t* ESM_RESTRICT koff, int64_t k) {
#if defined(__GNUC__) || defined(__clang__)
  unroll<kNV>([&](auto v) ESM_INLINE_LAMBDA { __builtin_prefetch(pf + koff[k] + v * kW, 0, 2); });
#else
  (void)pf, (void)koff, (void)k;
#endif
}

// Whether panels of R rows accumulate in one set (U == 1 in tile_accumulate).
constexpr bool tile_single_set(int64_t R) { return R * kNV >= 8; }

// acc[r][v] = sum_k A[k*kMR + r] * B[koff[k] + v*kW + lane]
// (koff == nullptr: B is packed, row k at B + k*kNR). With pf (in place
// only), step k also prefetches row k of the next tile (prefetch_tile_row);
// panels of few rows (U > 1 below) take no pf: run_gemm_conv prefetches for
// them before the panel.
// Panels of few rows (R*kNV < 8 accumulators: cout 1..2 where kNV = 3, as
// on AVX-512 and AVX2; e.g. ESM's 16->1 tails and 32->1 deconvs) would be
// bound by the FMA latency, so they keep U interleaved accumulator sets
// over k (k mod U), summed at the end.
template <int R>
ESM_ALWAYS_INLINE void tile_accumulate(int64_t K, const float* ESM_RESTRICT A, const float* ESM_RESTRICT B,
                                       const int64_t* ESM_RESTRICT koff, vf (&c)[R][kNV], const float* pf = nullptr) {
  constexpr int U = tile_single_set(R) ? 1 : (8 + R * kNV - 1) / (R * kNV);
  tile_zero<R>(c);
  if (!koff) pf = nullptr;
  if constexpr (U == 1) {
    if (pf) {
      ESM_GCC_UNROLL(ESM_KUNROLL)
      for (int64_t k = 0; k < K; ++k) {
        prefetch_tile_row(pf, koff, k);
        tile_step<R>(A + k * kMR, B + koff[k], c);
      }
    } else if (koff) {
      ESM_GCC_UNROLL(ESM_KUNROLL)
      for (int64_t k = 0; k < K; ++k) tile_step<R>(A + k * kMR, B + koff[k], c);
    } else {
      ESM_GCC_UNROLL(ESM_KUNROLL)
      for (int64_t k = 0; k < K; ++k) tile_step<R>(A + k * kMR, B + k * kNR, c);
    }
  } else {
    vf cu[U][R][kNV];
    for (int u = 0; u < U; ++u)
      for (int r = 0; r < R; ++r)
        for (int v = 0; v < kNV; ++v) cu[u][r][v] = vzero();
    int64_t k = 0;
    for (; k + U <= K; k += U)
      for (int u = 0; u < U; ++u)
        tile_step<R>(A + (k + u) * kMR, koff ? B + koff[k + u] : B + (k + u) * kNR, cu[u]);
    for (; k < K; ++k) tile_step<R>(A + k * kMR, koff ? B + koff[k] : B + k * kNR, cu[0]);
    for (int u = 0; u < U; ++u)
      for (int r = 0; r < R; ++r)
        for (int v = 0; v < kNV; ++v) c[r][v] = vadd(c[r][v], cu[u][r][v]);
  }
}

template <int R>
struct TileStore {
  vf (&c)[R][kNV];
  const float* bias;  // R values or null
  float* y;           // row 0 of the output rows (channel plane start)
  int64_t ldy;        // floats between output channels
  const TileSeg* seg;
  int nseg;
  bool direct;
  int64_t ystep;

  template <Activation A>
  ESM_ALWAYS_INLINE void operator()() const {
    if (direct) {
      float* y0 = y + seg[0].ypos;
      unroll<R>([&](auto r) ESM_INLINE_LAMBDA {
        const vf b = vset(bias ? bias[r] : 0.0f);
        unroll<kNV>([&](auto v) ESM_INLINE_LAMBDA { vstore(y0 + r * ldy + v * kW, act_v<A>(vadd(c[r][v], b))); });
#if defined(__GNUC__) || defined(__clang__)
        // The next tile's output lines (the same rows, kNR further): large
        // outputs are write-allocate misses, which this overlaps with compute.
        for (int v = 0; v < kNV; ++v) __builtin_prefetch(y0 + r * ldy + kNR + v * kW, 1, 3);
#endif
      });
      return;
    }
    alignas(64) float t[R][kNR];
    unroll<R>([&](auto r) ESM_INLINE_LAMBDA {
      const vf b = vset(bias ? bias[r] : 0.0f);
      unroll<kNV>([&](auto v) ESM_INLINE_LAMBDA { vstore(t[r] + v * kW, act_v<A>(vadd(c[r][v], b))); });
    });
    for (int s = 0; s < nseg; ++s) {
      const TileSeg& g = seg[s];
      for (int r = 0; r < R; ++r) {
        float* yr = y + r * ldy + g.ypos;
        const float* tr = t[r] + g.c0;
        if (ystep == 1) {
          std::memcpy(yr, tr, sizeof(float) * static_cast<std::size_t>(g.len));
        } else {
          for (int i = 0; i < g.len; ++i) yr[i * ystep] = tr[i];
        }
      }
    }
  }
};

template <int R>
inline void run_tile(int64_t K, const float* A, const float* B, const int64_t* koff, const float* bias,
                     Activation act, float* y, int64_t ldy, const TileSeg* seg, int nseg, bool direct,
                     int64_t ystep, const float* pf = nullptr) {
  vf c[R][kNV];
  tile_accumulate<R>(K, A, B, koff, c, pf);
  with_activation(act, TileStore<R>{c, bias, y, ldy, seg, nseg, direct, ystep});
}

// As run_tile for a full panel reading B in place (koff), and also writing
// every B vector it loads to bp (row k at bp + k*kNR): the copy the tile's
// later panels read (run_gemm_conv). Its loads are the ones the FMAs wait
// on anyway, so the copy costs the stores only. pf: as in tile_accumulate.
inline void run_tile_packing(int64_t K, const float* A, const float* B, const int64_t* koff, float* bp,
                             const float* bias, Activation act, float* y, int64_t ldy, const TileSeg* seg, int nseg,
                             bool direct, int64_t ystep, const float* pf) {
  vf c[kMR][kNV];
  tile_zero<kMR>(c);
  ESM_GCC_UNROLL(ESM_KUNROLL)
  for (int64_t k = 0; k < K; ++k) {
    if (pf) prefetch_tile_row(pf, koff, k);
    const float* b = B + koff[k];
    float* ESM_RESTRICT d = bp + k * kNR;
    vf bv[kNV];
    unroll<kNV>([&](auto v) ESM_INLINE_LAMBDA {
      bv[v] = vload(b + v * kW);
      vstore(d + v * kW, bv[v]);
    });
    tile_fma<kMR>(A + k * kMR, bv, c);
  }
  with_activation(act, TileStore<kMR>{c, bias, y, ldy, seg, nseg, direct, ystep});
}

// Dispatches the runtime row count (1..kMR) of a weight panel to run_tile<R>.
template <int R = 1>
inline void run_tile_rows(int rows, int64_t K, const float* A, const float* B, const int64_t* koff,
                          const float* bias, Activation act, float* y, int64_t ldy, const TileSeg* seg, int nseg,
                          bool direct, int64_t ystep, const float* pf = nullptr) {
  if constexpr (R < kMR) {
    if (rows == R) {
      run_tile<R>(K, A, B, koff, bias, act, y, ldy, seg, nseg, direct, ystep, pf);
      return;
    }
    run_tile_rows<R + 1>(rows, K, A, B, koff, bias, act, y, ldy, seg, nseg, direct, ystep, pf);
  } else {
    run_tile<kMR>(K, A, B, koff, bias, act, y, ldy, seg, nseg, direct, ystep, pf);
  }
}

struct GemmTask {
  int64_t n, g, u0, u1, t0, t1, p0, p1;
};

// Whether a tile's B rows are packed (see kPackMinPanels): each row lies at
// least kNR floats from the row before it in k. That holds for 1x1 convs
// and plain GEMMs (rows a plane apart) and for stride-2 convs, whose
// phase-split taps (0,0), (0,1), (0,2) lie at 0, Q, 1 (Q: a phase plane):
// neighbours in k sit in different phases although taps 0 and 2 overlap.
// It fails for stride-1 convs, whose taps along a row are 1 float apart
// (their Cin*KH overlapping rows stay in L1; packing every 3x3 tile had
// measured 1.07-1.16x slower). Same-process A/B, 2-core Zen 3, min of 10
// alternating calls, caches flushed, packed / in place, the 3x3 s2 convs of
// S/M/L with >= 8 panels (24->32 @96x312 ... 48->64 @96x312, 32->48
// @192x624, 3-d 24->40 and 40->72): 0.81-0.95 on one thread, 0.84-0.96 on
// two; the 3->32 stem (K = 27) 1.01-1.03; a 4-panel control (never packed)
// 0.99-1.01 (bench/RESULTS.md). So the overlap of non-neighbours is left
// alone on purpose.
inline bool rows_packable(const std::vector<int64_t>& koff) {
  for (std::size_t k = 1; k < koff.size(); ++k)
    if (std::abs(koff[k] - koff[k - 1]) < kNR) return false;
  return true;
}

// One run_gemm_conv call's schedule (plan_gemm_conv), in this thread's
// storage (this_thread_plan): kept between calls, so a repeated call
// allocates nothing.
struct GemmPlan {
  std::vector<int64_t> tiles_of, koff_max;  // per phase: q tiles, largest B row offset
  std::vector<char> packable;               // per phase: rows_packable(koff)
  std::vector<GemmTask> tasks;
  int64_t tiles_max = 0, k_max = 0;
  bool parallel = false, panel_outer = false;
};
inline GemmPlan& this_thread_plan() {
  thread_local GemmPlan plan;
  return plan;
}
// This thread's copy of a tile's B rows (a tail tile, or a packed tile),
// sized for K up to k_max (a repeated call never grows it).
inline Scratch& this_thread_tile_copy(int64_t k_max) {
  Scratch& s = thread_scratch<ScratchUse::TileCopy>();
  s.get(static_cast<std::size_t>(std::max<int64_t>(k_max, 1) * kNR));
  return s;
}

}  // namespace detail

// Convolutions below this many multiply-accumulates run on the calling
// thread only: a parallel region costs a few microseconds on an idle
// machine but up to a scheduler time slice when the cores are shared.
constexpr double kParallelMinMacs = 2e6;

namespace detail {
// run_gemm_conv's schedule for `c` into `pl`: per-phase tiles, B row
// offsets and packability, the loop order and the task list (tiles_max 0: no
// output). Computes nothing; reserve_gemm_conv uses it to size a thread's
// storage ahead of a call.
inline void plan_gemm_conv(const GemmConv& c, GemmPlan& pl) {
  const int64_t panels = ceil_div(c.cout_g, kMR);
  const int nt = num_threads();
  // Tasks: (image, group, run of q tiles, run of output slices, run of
  // weight panels). Inside a task the slices are the outer loop, then the
  // phases, then the q tiles: a 3-d conv's input slices (each used by KD
  // consecutive output slices) and a transposed conv's input region (used
  // by every stride phase) are re-read from L2, not from memory.
  int64_t tiles_max = 0, ud_max = 0, k_max = 0;  // over the phases
  double macs = 0;
  std::vector<int64_t>& tiles_of = pl.tiles_of;
  std::vector<int64_t>& koff_max = pl.koff_max;
  std::vector<GemmTask>& tasks = pl.tasks;
  std::vector<char>& packable = pl.packable;
  tiles_of.assign(c.num_phases, 0);
  koff_max.assign(c.num_phases, 0);
  packable.assign(c.num_phases, 1);
  for (std::size_t i = 0; i < c.num_phases; ++i) {
    const GemmPhase& P = c.phases[i];
    for (int64_t o : P.koff) koff_max[i] = std::max(koff_max[i], o);
    packable[i] = rows_packable(P.koff) ? 1 : 0;
    k_max = std::max(k_max, P.K);
    if (P.UD <= 0 || P.UH <= 0 || P.UW <= 0) continue;
    const int64_t qlen = (P.UH - 1) * c.row + P.UW;
    tiles_of[i] = ceil_div(qlen, kNR);
    tiles_max = std::max(tiles_max, tiles_of[i]);
    ud_max = std::max(ud_max, P.UD);
    macs += double(c.N * c.G * P.UD) * double(qlen) * double(c.cout_g) * double(std::max<int64_t>(P.K, 1));
  }
  pl.tiles_max = tiles_max;
  pl.k_max = k_max;
  tasks.clear();
  if (tiles_max == 0) return;  // no output: nothing to prepare either
  const int64_t target = 12 * int64_t(nt);
  const int64_t tiles_all = c.N * c.G * tiles_max;
  // Panels outer (GemmOrder) for a team's 2-d single-phase problems with
  // K <= 128, at least 12 panels and fewer than two tiles per task in the
  // tiles-outer split: the expansions at 1/16 (64->384, 88->528, 120->720).
  // Tiles outer, each of their tasks is one tile visiting every panel, and
  // the two threads' tiles interleave along every output row (why that is
  // slow is not pinned down: suppressing the store's prefetch of the next
  // tile's lines changed nothing). Same-process interleaved A/B (plain GEMM
  // + SiLU, min of 40 runs, three runs, 2-core EPYC, 2026-12-22): on two
  // threads panels outer took 0.63-0.85 of the time for those three,
  // 0.97-1.32 for the expansions at 1/2-1/8, 1.25-1.44 for 208->1248 and
  // 96->32; on one thread 0.99-1.11 for all of them. So the tiles stay outer
  // elsewhere. A task then holds a run of tiles whose B rows (about 128K
  // floats) stay in L2 while each of its panels sweeps them.
  const bool parallel = pl.parallel = macs >= kParallelMinMacs && nt > 1 && !in_parallel();
  const bool panel_outer = pl.panel_outer = c.num_phases == 1 && ud_max == 1 &&
                           (c.order == GemmOrder::PanelsOuter ||
                            (c.order == GemmOrder::Auto && parallel && k_max <= 128 && panels >= 12 &&
                             tiles_all < 2 * target));
  int64_t tpc = std::max<int64_t>(1, std::min<int64_t>(16, tiles_all / target));
  if (panel_outer) {
    const int64_t cap = std::max<int64_t>(1, (int64_t(128) << 10) / (std::max<int64_t>(k_max, 1) * kNR));
    tpc = std::min(tiles_max, cap);
    tpc = ceil_div(tiles_max, ceil_div(tiles_max, tpc));  // equal runs
  }
  const int64_t qtasks = c.N * c.G * ceil_div(tiles_max, tpc);
  const int64_t udsplit = qtasks < target ? std::min<int64_t>(ud_max, ceil_div(target, qtasks)) : 1;
  const int64_t udc = ceil_div(ud_max, udsplit);
  int64_t msplit = 1;
  if (panel_outer) msplit = std::min<int64_t>(panels, ceil_div(target, qtasks * udsplit));
  else if (qtasks * udsplit < 4 * nt) msplit = std::min<int64_t>(panels, ceil_div(8 * nt, qtasks * udsplit));
  const int64_t ppc = ceil_div(panels, msplit);
  tasks.reserve(static_cast<std::size_t>(qtasks * udsplit * msplit + 16));
  for (int64_t n = 0; n < c.N; ++n)
    for (int64_t g = 0; g < c.G; ++g)
      for (int64_t t0 = 0; t0 < tiles_max; t0 += tpc)
        for (int64_t u0 = 0; u0 < ud_max; u0 += udc)
          for (int64_t p0 = 0; p0 < panels; p0 += ppc)
            tasks.push_back(GemmTask{n, g, u0, std::min(ud_max, u0 + udc), t0, std::min(tiles_max, t0 + tpc), p0,
                                     std::min(panels, p0 + ppc)});
}
}  // namespace detail

// Sizes this thread's storage for a later run_gemm_conv(c) on this thread
// (its schedule and tile copy), computing nothing: a team whose threads
// take whole chunks calls it for the largest chunk on every thread, so that
// no call grows it, whichever chunks the dynamic schedule hands out.
inline void reserve_gemm_conv(const GemmConv& c) {
  detail::GemmPlan& pl = detail::this_thread_plan();
  detail::plan_gemm_conv(c, pl);
  detail::this_thread_tile_copy(pl.k_max);
}

// Runs the problem with OpenMP, in one parallel region: first prep(i) for
// i < nprep (input copies, weight packing; statically scheduled, then a
// barrier), then the GEMM tasks. Every output position of every phase is
// written exactly once.
template <typename Prep>
inline void run_gemm_conv(const GemmConv& c, int64_t nprep, Prep&& prep) {
  // The schedule, in this thread's storage; inside the region below the
  // workers read it through these references (their own would be empty).
  detail::GemmPlan& pl = detail::this_thread_plan();
  detail::plan_gemm_conv(c, pl);
  if (pl.tiles_max == 0) return;  // no output: nothing to prepare either
  const std::vector<int64_t>& tiles_of = pl.tiles_of;
  const std::vector<int64_t>& koff_max = pl.koff_max;
  const std::vector<char>& packable = pl.packable;
  const std::vector<detail::GemmTask>& tasks = pl.tasks;
  const int64_t k_max = pl.k_max;
  const bool parallel = pl.parallel, panel_outer = pl.panel_outer;
  (void)parallel;  // unused without OpenMP
  const int64_t ntasks = static_cast<int64_t>(tasks.size());
  const int64_t nphases = static_cast<int64_t>(c.num_phases);
  const int64_t ldy = c.OD * c.OH * c.OW;
  const int64_t cout = c.G * c.cout_g;
#if defined(_OPENMP)
#pragma omp parallel if (parallel)
#endif
  {
    // Every thread sees the same nprep: with nothing to prepare the loop and
    // its barrier are skipped (under passive waiting each barrier costs a
    // sleeping thread's wake-up, tens of microseconds on a VM).
    if (nprep > 0) {
#if defined(_OPENMP)
#pragma omp for schedule(static)
#endif
      for (int64_t i = 0; i < nprep; ++i) prep(i);
    }
    // This thread's copy of a tail tile, sized here by every thread of the
    // team (which thread gets the tail task varies): a repeated call then
    // never grows it, on any thread.
    Scratch& packed = detail::this_thread_tile_copy(k_max);
    detail::TileSeg seg[kNR + 1];
#if defined(_OPENMP)
#pragma omp for schedule(dynamic, 1) nowait  // the region's end is the barrier
#endif
    for (int64_t ti = 0; ti < ntasks; ++ti) {
      const detail::GemmTask& T = tasks[static_cast<std::size_t>(ti)];
      float* yimg = c.Y + (T.n * cout + T.g * c.cout_g) * ldy;
      const float* bias_g = c.bias ? c.bias + T.g * c.cout_g : nullptr;
      for (int64_t ud = T.u0; ud < T.u1; ++ud) {
        const int64_t xoff = (T.n * c.G + T.g) * c.x_block + ud * c.slice;
        const float* B0 = c.X + xoff;
        for (int64_t ph = 0; ph < nphases; ++ph) {
          const GemmPhase& P = c.phases[static_cast<std::size_t>(ph)];
          if (ud >= P.UD || P.UH <= 0 || P.UW <= 0) continue;
          const int64_t qlen = (P.UH - 1) * c.row + P.UW;
          const float* Ag = P.A + T.g * P.a_group_stride;
          const int64_t ybase_d = (c.sd * ud + P.rd) * c.OH;
          const int64_t t_end = std::min(T.t1, tiles_of[static_cast<std::size_t>(ph)]);
          // Tile t's output runs, B rows and layout; false: no output in it.
          auto tile_setup = [&](int64_t t, int& nseg, bool& direct, const float*& Bt, const int64_t*& ko) {
            const int64_t q0 = t * kNR;
            const int64_t qend = std::min(q0 + kNR, qlen);
            nseg = 0;
            for (int64_t q = q0; q < qend;) {
              const int64_t uh = q / c.row, uw = q - uh * c.row;
              if (uw >= P.UW) {
                q = (uh + 1) * c.row;
                continue;
              }
              const int64_t len = std::min(P.UW - uw, qend - q);
              seg[nseg].c0 = static_cast<int>(q - q0);
              seg[nseg].len = static_cast<int>(len);
              seg[nseg].ypos = (ybase_d + c.sh * uh + P.rh) * c.OW + c.sw * uw + P.rw;
              ++nseg;
              q += len;
            }
            if (nseg == 0) return false;
            direct = nseg == 1 && seg[0].len == kNR && c.sw == 1;
            // B rows are read in place (a copy for the later panels may be
            // made below); a tile that would read past the end of the
            // buffer is copied here.
            Bt = B0 + q0;
            ko = P.koff.data();
            const bool past_end = c.row_len > 0 ? q0 + kNR > c.row_len
                                                : xoff + q0 + koff_max[static_cast<std::size_t>(ph)] + kNR > c.x_len;
            if (P.K > 0 && past_end) {
              float* bp = packed.get(static_cast<std::size_t>(P.K * kNR));
              for (int64_t k = 0; k < P.K; ++k) {
                const int64_t start = xoff + q0 + P.koff[static_cast<std::size_t>(k)];
                const int64_t left = c.row_len > 0 ? c.row_len - q0 : c.x_len - start;
                const int64_t avail = std::max<int64_t>(0, std::min<int64_t>(kNR, left));
                for (int64_t i = 0; i < kNR; ++i) bp[k * kNR + i] = i < avail ? c.X[start + i] : 0.0f;
              }
              Bt = bp;
              ko = nullptr;  // packed: row k at bp + k*kNR
            }
            return true;
          };
          // Panel p's output rows: kMR, fewer in a group's last panel.
          auto panel_rows = [&](int64_t p) { return static_cast<int>(std::min<int64_t>(kMR, c.cout_g - p * kMR)); };
          auto tile_panel = [&](int64_t p, int nseg, bool direct, const float* Bt, const int64_t* ko,
                                const float* pf = nullptr) {
            detail::run_tile_rows(panel_rows(p), P.K, Ag + p * P.K * kMR, Bt, ko, bias_g ? bias_g + p * kMR : nullptr,
                                  c.act, yimg + p * kMR * ldy, ldy, seg, nseg, direct, c.sw, pf);
          };
          int nseg = 0;
          bool direct = false;
          const float* Bt = nullptr;
          const int64_t* ko = nullptr;
          if (panel_outer) {
            for (int64_t p = T.p0; p < T.p1; ++p)
              for (int64_t t = T.t0; t < t_end; ++t)
                if (tile_setup(t, nseg, direct, Bt, ko)) tile_panel(p, nseg, direct, Bt, ko);
            continue;
          }
          for (int64_t t = T.t0; t < t_end; ++t) {
            if (!tile_setup(t, nseg, direct, Bt, ko)) continue;
            // The next tile's B rows, into L2: a 1x1 conv's K rows (or a 3x3
            // conv's Cin*KH rows) are K separate streams, more than the
            // hardware prefetchers follow, so without this the first panel
            // of every tile waits on memory. A first panel that accumulates
            // in one set (tile_single_set: >= 3 rows where kNV = 3) issues
            // them row by row in its k loop (pfn), spread over its FMAs; one
            // of 1-2 rows (a k step of 3-6 FMAs) gets them in one burst
            // before it, as every tile's first panel did until 2026-12-25. Same
            // loads and FMAs either way: same bits. Measured against the
            // burst (bench/RESULTS.md, 2026-12-25, pair-ratio medians): L's
            // ref4.agg_1.0 (96 -> 32 1x1 of a concatenation, 46 MB read from
            // memory) 0.78-0.82, L.agg.agg_0.0 0.89-0.97, the L3-resident
            // 1x1 convs within the noise; the 32->1 transposed conv (1-row
            // panels) 1.07-1.18 in the loop, hence the burst there.
            const float* pfn = nullptr;
#if defined(__GNUC__) || defined(__clang__)
            if (ESM_GEMM_PREFETCH && ko && t + 1 < t_end) {
              if (detail::tile_single_set(panel_rows(T.p0))) {
                pfn = Bt + kNR;
              } else {
                for (int64_t k = 0; k < P.K; ++k) detail::prefetch_tile_row(Bt + kNR, ko, k);
              }
            }
#endif
            int64_t p = T.p0;
            if (ESM_GEMM_PACK_TILES && ko && packable[static_cast<std::size_t>(ph)] && P.K >= detail::kPackMinK &&
                T.p1 - T.p0 >= detail::kPackMinPanels && panel_rows(p) == kMR) {
              float* bp = packed.get(static_cast<std::size_t>(P.K * kNR));
              detail::run_tile_packing(P.K, Ag + p * P.K * kMR, Bt, ko, bp, bias_g ? bias_g + p * kMR : nullptr, c.act,
                                       yimg + p * kMR * ldy, ldy, seg, nseg, direct, c.sw, pfn);
              Bt = bp;
              ko = nullptr;
              ++p;
              pfn = nullptr;
            }
            for (; p < T.p1; ++p) {
              tile_panel(p, nseg, direct, Bt, ko, pfn);
              pfn = nullptr;  // the first panel's loads bring the rows in for the rest
            }
          }
        }
      }
    }
  }
}

inline void run_gemm_conv(const GemmConv& c) {
  run_gemm_conv(c, 0, [](int64_t) {});
}

// Sets `c` (a cleared workspace) up for one flat run of `n` positions:
// rows 0..M of act(A * X + bias) with A packed (packed_weights_size(M, K)
// floats, pack_panel), X row k at X + k * ldx (x_len floats readable), and
// output channel m at Y + m * ldy + yoff. Used by gemm_bias_act and the
// fused inverted-residual blocks (fused_ir.h).
inline void setup_flat_gemm(GemmConv& c, const float* A, int64_t M, int64_t K, const float* X, int64_t x_len,
                            int64_t ldx, int64_t n, const float* bias, Activation act, float* Y, int64_t ldy,
                            int64_t yoff) {
  c.N = 1, c.G = 1, c.cout_g = M;
  c.X = X;
  c.x_len = x_len;
  c.x_block = 0, c.slice = 0, c.row = n;
  c.Y = Y;
  c.OD = 1, c.OH = 1, c.OW = ldy;  // ldy = OD*OH*OW: the channel stride of Y
  c.bias = bias;
  c.act = act;
  GemmPhase& P = c.add_phase();
  P.set_row_stride(K, ldx);
  P.A = A;
  P.UD = 1, P.UH = 1, P.UW = n;
  P.rw = yoff;
}

namespace detail {

// act(A * X) for a flat run of `n` positions (setup_flat_gemm), on the
// calling thread's workspace: the caller is inside a parallel region.
inline void fused_gemm_run(const float* A, int64_t M, int64_t K, const float* X, int64_t x_len, int64_t koff_step,
                           int64_t n, const float* bias, Activation act, float* Y, int64_t ldy, int64_t yoff) {
  if (n <= 0) return;
  GemmConv& c = GemmConv::workspace(3);  // this thread's, reused
  setup_flat_gemm(c, A, M, K, X, x_len, koff_step, n, bias, act, Y, ldy, yoff);
  run_gemm_conv(c);
}

}  // namespace detail

// C[M x N] = act(bias[m] + A[M x K] * B[K x N]), all row-major with leading
// dimensions lda, ldb and ldc = N (C contiguous). B must hold K rows of ldb
// floats (the last row at least N). A plain SGEMM on the engine above.
inline void gemm_bias_act(int64_t M, int64_t N, int64_t K, const float* A, int64_t lda, const float* B, int64_t ldb,
                          const float* bias, Activation act, float* C, GemmOrder order = GemmOrder::Auto) {
  if (M <= 0 || N <= 0) return;
  thread_local Scratch pack;
  float* Ap = pack.get(static_cast<std::size_t>(packed_weights_size(M, K)));
  GemmConv& c = GemmConv::workspace(3);
  setup_flat_gemm(c, Ap, M, K, B, K == 0 ? 0 : (K - 1) * ldb + N, ldb, N, bias, act, C, N, 0);
  c.order = order;
  run_gemm_conv(c, ceil_div(M, kMR), [&](int64_t p) {
    pack_panel(Ap, M, K, p, [&](int64_t m, int64_t k) { return A[m * lda + k]; });
  });
}

}  // namespace simd
}  // namespace ops
}  // namespace esm
