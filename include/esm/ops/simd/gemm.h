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
// Cin*KH rows of ~kNR+KW floats). Bias + activation are applied in
// registers before the single store of each output (fused epilogue).
//
// Threads: OpenMP over tasks = (image, group, phase, output slice, run of q
// tiles, run of weight panels), dynamically scheduled.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/simd/gemm.h directly"
#endif

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <vector>

namespace esm {
namespace ops {
namespace simd {

// One output phase of an implicit-GEMM convolution (forward convs have one).
struct GemmPhase {
  int64_t K = 0;                // reduction length
  std::vector<int64_t> koff;    // [K]: offset of B row k inside an (n, g) input block
  const float* A = nullptr;     // packed weights of group 0 (see pack_weights)
  int64_t a_group_stride = 0;   // floats between the packed weights of consecutive groups
  int64_t UD = 1, UH = 1, UW = 1;  // output grid of the phase
  int64_t rd = 0, rh = 0, rw = 0;  // y position = stride * u + r per dim
};

// The whole problem: input buffer, output tensor, phases.
struct GemmConv {
  int64_t N = 1, G = 1, cout_g = 1;
  const float* X = nullptr;  // input buffer
  int64_t x_len = 0;         // floats readable from X (reads past it are packed)
  int64_t x_block = 0;       // floats between (n, g) input blocks: block (n, g) at X + (n*G + g)*x_block
  int64_t slice = 0;         // buffer step per output slice ud
  int64_t row = 0;           // buffer step per output row uh (q = uh*row + uw)
  float* Y = nullptr;        // [N, G*cout_g, OD, OH, OW]
  int64_t OD = 1, OH = 1, OW = 1;
  int64_t sd = 1, sh = 1, sw = 1;  // output strides of the phases (1 for forward convs)
  const float* bias = nullptr;     // [G*cout_g] or null
  Activation act = Activation::None;
  std::vector<GemmPhase> phases;
};

inline int64_t ceil_div(int64_t a, int64_t b) { return (a + b - 1) / b; }

// Floats of packed weights for an M x K matrix.
inline int64_t packed_weights_size(int64_t M, int64_t K) { return ceil_div(M, kMR) * kMR * std::max<int64_t>(K, 1); }

// Packs A[m][k] = a(m, k) (m < M, k < K) into panels of kMR rows, k-major
// inside a panel: out[(p*K + k)*kMR + r] = A[p*kMR + r][k], zero rows past M.
template <typename F>
inline void pack_weights(float* out, int64_t M, int64_t K, F&& a) {
  const int64_t panels = ceil_div(M, kMR);
  for (int64_t p = 0; p < panels; ++p) {
    float* o = out + p * K * kMR;
    for (int64_t k = 0; k < K; ++k)
      for (int r = 0; r < kMR; ++r) {
        const int64_t m = p * kMR + r;
        o[k * kMR + r] = m < M ? a(m, k) : 0.0f;
      }
  }
}

namespace detail {

// A run of a tile's columns that lands contiguously (stride ystep) in y.
struct TileSeg {
  int c0, len;
  int64_t ypos;
};

// acc[r][v] = sum_k A[k*kMR + r] * B[koff[k] + v*kW + lane]
template <int R>
ESM_ALWAYS_INLINE void tile_accumulate(int64_t K, const float* ESM_RESTRICT A, const float* ESM_RESTRICT B,
                                       const int64_t* ESM_RESTRICT koff, vf (&c)[R][kNV]) {
  for (int r = 0; r < R; ++r)
    for (int v = 0; v < kNV; ++v) c[r][v] = vzero();
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC unroll 2
#endif
  for (int64_t k = 0; k < K; ++k) {
    const float* b = B + koff[k];
    vf bv[kNV];
    for (int v = 0; v < kNV; ++v) bv[v] = vload(b + v * kW);
    const float* a = A + k * kMR;
    for (int r = 0; r < R; ++r) {
      const vf ar = vset(a[r]);
      for (int v = 0; v < kNV; ++v) c[r][v] = vfma(ar, bv[v], c[r][v]);
    }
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
      for (int r = 0; r < R; ++r) {
        const vf b = vset(bias ? bias[r] : 0.0f);
        for (int v = 0; v < kNV; ++v) vstore(y0 + r * ldy + v * kW, act_v<A>(vadd(c[r][v], b)));
      }
      return;
    }
    alignas(64) float t[R][kNR];
    for (int r = 0; r < R; ++r) {
      const vf b = vset(bias ? bias[r] : 0.0f);
      for (int v = 0; v < kNV; ++v) vstore(t[r] + v * kW, act_v<A>(vadd(c[r][v], b)));
    }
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
                     int64_t ystep) {
  vf c[R][kNV];
  tile_accumulate<R>(K, A, B, koff, c);
  with_activation(act, TileStore<R>{c, bias, y, ldy, seg, nseg, direct, ystep});
}

// Dispatches the runtime row count (1..kMR) of a weight panel to run_tile<R>.
template <int R = 1>
inline void run_tile_rows(int rows, int64_t K, const float* A, const float* B, const int64_t* koff,
                          const float* bias, Activation act, float* y, int64_t ldy, const TileSeg* seg, int nseg,
                          bool direct, int64_t ystep) {
  if constexpr (R < kMR) {
    if (rows == R) {
      run_tile<R>(K, A, B, koff, bias, act, y, ldy, seg, nseg, direct, ystep);
      return;
    }
    run_tile_rows<R + 1>(rows, K, A, B, koff, bias, act, y, ldy, seg, nseg, direct, ystep);
  } else {
    run_tile<kMR>(K, A, B, koff, bias, act, y, ldy, seg, nseg, direct, ystep);
  }
}

struct GemmTask {
  int64_t n, g, ph, ud, t0, t1, p0, p1;
};

}  // namespace detail

// Runs the problem with OpenMP. Every output position of every phase is
// written exactly once.
inline void run_gemm_conv(const GemmConv& c) {
  using detail::GemmTask;
  const int64_t panels = ceil_div(c.cout_g, kMR);
  const int nt = num_threads();
  // Count q tiles.
  int64_t total_tiles = 0;
  double macs = 0;
  for (const GemmPhase& P : c.phases) {
    if (P.UD <= 0 || P.UH <= 0 || P.UW <= 0) continue;
    const int64_t qlen = (P.UH - 1) * c.row + P.UW;
    total_tiles += c.N * c.G * P.UD * ceil_div(qlen, kNR);
    macs += double(c.N * c.G * P.UD) * double(qlen) * double(c.cout_g) * double(std::max<int64_t>(P.K, 1));
  }
  if (total_tiles == 0) return;
  const int64_t target = 12 * int64_t(nt);
  const int64_t tpc = std::max<int64_t>(1, std::min<int64_t>(64, total_tiles / std::max<int64_t>(1, target)));
  const int64_t qtasks = ceil_div(total_tiles, tpc);
  int64_t msplit = 1;
  if (qtasks < 4 * nt) msplit = std::min<int64_t>(panels, ceil_div(8 * nt, qtasks));
  const int64_t ppc = ceil_div(panels, msplit);
  std::vector<GemmTask> tasks;
  tasks.reserve(static_cast<std::size_t>(qtasks * msplit + 16));
  for (int64_t ph = 0; ph < static_cast<int64_t>(c.phases.size()); ++ph) {
    const GemmPhase& P = c.phases[static_cast<std::size_t>(ph)];
    if (P.UD <= 0 || P.UH <= 0 || P.UW <= 0) continue;
    const int64_t qlen = (P.UH - 1) * c.row + P.UW;
    const int64_t tiles = ceil_div(qlen, kNR);
    for (int64_t n = 0; n < c.N; ++n)
      for (int64_t g = 0; g < c.G; ++g)
        for (int64_t ud = 0; ud < P.UD; ++ud)
          for (int64_t t0 = 0; t0 < tiles; t0 += tpc)
            for (int64_t p0 = 0; p0 < panels; p0 += ppc)
              tasks.push_back(GemmTask{n, g, ph, ud, t0, std::min(tiles, t0 + tpc), p0, std::min(panels, p0 + ppc)});
  }
  std::vector<int64_t> koff_max(c.phases.size(), 0);
  for (std::size_t i = 0; i < c.phases.size(); ++i)
    for (int64_t o : c.phases[i].koff) koff_max[i] = std::max(koff_max[i], o);
  const int64_t ntasks = static_cast<int64_t>(tasks.size());
  const int64_t ldy = c.OD * c.OH * c.OW;
  const int64_t cout = c.G * c.cout_g;
  (void)macs;
#if defined(_OPENMP)
#pragma omp parallel if (macs > 2e5 && nt > 1)
#endif
  {
    std::vector<float> tail;      // packed B of a tile that would read past x_len
    std::vector<int64_t> tail_off;
    detail::TileSeg seg[kNR + 1];
#if defined(_OPENMP)
#pragma omp for schedule(dynamic, 1)
#endif
    for (int64_t ti = 0; ti < ntasks; ++ti) {
      const GemmTask& T = tasks[static_cast<std::size_t>(ti)];
      const GemmPhase& P = c.phases[static_cast<std::size_t>(T.ph)];
      const int64_t qlen = (P.UH - 1) * c.row + P.UW;
      const int64_t xoff = (T.n * c.G + T.g) * c.x_block + T.ud * c.slice;
      const float* B0 = c.X + xoff;
      const float* Ag = P.A + T.g * P.a_group_stride;
      float* yimg = c.Y + (T.n * cout + T.g * c.cout_g) * ldy;
      const float* bias_g = c.bias ? c.bias + T.g * c.cout_g : nullptr;
      const int64_t ybase_d = (c.sd * T.ud + P.rd) * c.OH;
      for (int64_t t = T.t0; t < T.t1; ++t) {
        const int64_t q0 = t * kNR;
        const int64_t qend = std::min(q0 + kNR, qlen);
        // Output runs of this tile.
        int nseg = 0;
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
        if (nseg == 0) continue;
        const bool direct = nseg == 1 && seg[0].len == kNR && c.sw == 1;
        // B source: the buffer, or a zero-padded copy when the tile would read past its end.
        const float* Bt = B0 + q0;
        const int64_t* ko = P.koff.data();
        if (P.K > 0 && xoff + q0 + koff_max[static_cast<std::size_t>(T.ph)] + kNR > c.x_len) {
          tail.assign(static_cast<std::size_t>(P.K * kNR), 0.0f);
          tail_off.resize(static_cast<std::size_t>(P.K));
          for (int64_t k = 0; k < P.K; ++k) {
            const int64_t start = xoff + q0 + P.koff[static_cast<std::size_t>(k)];
            const int64_t avail = std::max<int64_t>(0, std::min<int64_t>(kNR, c.x_len - start));
            if (avail > 0)
              std::memcpy(tail.data() + k * kNR, c.X + start, sizeof(float) * static_cast<std::size_t>(avail));
            tail_off[static_cast<std::size_t>(k)] = k * kNR;
          }
          Bt = tail.data();
          ko = tail_off.data();
        }
        for (int64_t p = T.p0; p < T.p1; ++p) {
          const int rows = static_cast<int>(std::min<int64_t>(kMR, c.cout_g - p * kMR));
          detail::run_tile_rows(rows, P.K, Ag + p * P.K * kMR, Bt, ko, bias_g ? bias_g + p * kMR : nullptr, c.act,
                                yimg + p * kMR * ldy, ldy, seg, nseg, direct, c.sw);
        }
      }
    }
  }
}

// C[M x N] = act(bias[m] + A[M x K] * B[K x N]), all row-major with leading
// dimensions lda, ldb and ldc = N (C contiguous). B must hold K rows of ldb
// floats (the last row at least N). A plain SGEMM on the engine above.
inline void gemm_bias_act(int64_t M, int64_t N, int64_t K, const float* A, int64_t lda, const float* B, int64_t ldb,
                          const float* bias, Activation act, float* C) {
  if (M <= 0 || N <= 0) return;
  thread_local Scratch pack;
  float* Ap = pack.get(static_cast<std::size_t>(packed_weights_size(M, K)));
  pack_weights(Ap, M, K, [&](int64_t m, int64_t k) { return A[m * lda + k]; });
  GemmConv c;
  c.N = 1, c.G = 1, c.cout_g = M;
  c.X = B;
  c.x_len = (K - 1) * ldb + N;
  if (K == 0) c.x_len = 0;
  c.x_block = 0, c.slice = 0, c.row = N;
  c.Y = C;
  c.OD = 1, c.OH = 1, c.OW = N;
  c.bias = bias;
  c.act = act;
  GemmPhase P;
  P.K = K;
  P.koff.resize(static_cast<std::size_t>(K));
  for (int64_t k = 0; k < K; ++k) P.koff[static_cast<std::size_t>(k)] = k * ldb;
  P.A = Ap;
  P.UW = N;
  c.phases.push_back(std::move(P));
  run_gemm_conv(c);
}

}  // namespace simd
}  // namespace ops
}  // namespace esm
