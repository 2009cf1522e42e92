// esm fast path: 3x3 stride-1 conv2d by Winograd's minimal filtering
// F(2x2, 3x3) (Lavin & Gray, "Fast Algorithms for Convolutional Neural
// Networks", 2016).
//
// Each 2x2 output tile is computed from the 4x4 input patch d under it:
//
//   Y = A^T [ sum_ci (G g G^T)[co, ci] (.) (B^T d[ci] B) ] A
//
//   B^T = | 1  0 -1  0 |   G = | 1    0    0   |   A^T = | 1  1  1  0 |
//         | 0  1  1  0 |       | 1/2  1/2  1/2 |         | 0  1 -1 -1 |
//         | 0 -1  1  0 |       | 1/2 -1/2  1/2 |
//         | 0  1  0 -1 |       | 0    0    1   |
//
// (.) is the element-wise product of 4x4 matrices, so the reduction over
// input channels is 16 independent matrix products, one per position xi of
// the 4x4 transform domain: M[xi] (Cout x tiles) = U[xi] (Cout x Cin) *
// V[xi] (Cin x tiles). That is 16 multiply-adds per tile and channel pair
// instead of 36 (2.25x fewer), paid for with the input transform (32 adds
// per tile and input channel) and the output transform (24 adds per tile
// and output channel), which is why it pays only where Cin and Cout are
// small next to those: see winograd_worthwhile.
//
// Layout and loops (per image; tasks = bands of tile rows, OpenMP dynamic):
//   - the input rows a tile row needs are copied, zero-padded and split
//     into even and odd columns (fill_phase_rows, conv_fast.h), two padded
//     rows (a "row pair") at a time into one of two alternating slots, so
//     that tile column tx reads its patch columns 2tx..2tx+3 as the
//     contiguous runs E[tx], O[tx], E[tx+1], O[tx+1]: the transforms are
//     SIMD along tiles, one tile per lane;
//   - per block of NB tiles of a tile row: the input transform writes V in
//     the GEMM micro-kernel's packed-B layout (per xi and kNR tiles: Cin
//     rows of kNR floats), the micro-kernel (gemm.h tile_accumulate) writes
//     M[xi][co][tile], the output transform adds the bias, applies the
//     activation and stores the 2x2 tiles (clipped at odd edges).
// Every output is computed by one task in a fixed order: the bits do not
// depend on the number of threads.
//
// conv3d with a 3x3x3 (or 1x3x3) kernel, stride 1 (ESM's cost-volume stem
// and aggregation): the transform runs over H and W and the depth taps stay
// direct, y[od] = sum_kd conv2d(x[od - pd + kd], w[:, :, kd]), so per xi the
// reduction is over K = KD * Cin rows: M[xi] = U[xi] (Cout x KD*Cin) *
// V[xi] (KD*Cin x tiles). winograd_band3d walks the input slices of one
// tile row once, transforming each into slot (id mod KD) of a ring of KD
// slots that together form V's K rows; as the slots rotate, output slice od
// uses the weights packed in rotation (od - pd) mod KD (K block s holds tap
// (s - rotation) mod KD), so no slice is transformed twice and the GEMM
// stays one register-tiled K loop. Slices outside [0, D) (the zero padding
// along D) are zero slots.
//
// Accuracy: the transforms add up to 9 products' worth of terms with
// coefficients +-1 and +-1/2 in float32, so results differ from the
// reference's (double) by a few float32 ulps of the terms' magnitude, as
// the other fast paths do (tests/test_ops_fast.cpp: same tolerance).
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/simd/winograd.h directly"
#endif

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <initializer_list>

namespace esm {
namespace ops {
namespace simd {

// Whether F(2x2, 3x3) computes this conv: a 3x3 kernel over (H, W) with
// 1 or 3 taps along D (conv2d: depth 1), stride 1, dilation 1, groups 1
// (any padding, any channel counts).
inline bool winograd_supported(const ::esm::ops::detail::ConvGeom& g) {
  const bool depth = g.k[0] == 1 || g.k[0] == 3;
  return depth && g.stride[0] == 1 && g.dil[0] == 1 && g.k[1] == 3 && g.k[2] == 3 && g.stride[1] == 1 &&
         g.stride[2] == 1 && g.dil[1] == 1 && g.dil[2] == 1 && g.groups == 1;
}
// Whether conv_winograd runs it slice by slice (winograd_band3d) rather
// than as one 2-d conv (winograd_band).
inline bool winograd_is_3d(const ::esm::ops::detail::ConvGeom& g) {
  return g.k[0] != 1 || g.in[0] != 1 || g.out[0] != 1;
}

// Whether the dispatcher's Auto policy runs a supported conv this way: at
// least 8 input and output channels and at least 256 output tiles (below,
// the weight transform, made per call, and the short tile rows cost more
// than the GEMM saves). Same-process A/B against the implicit GEMM
// (conv_forward_gemm), 2-core AMD EPYC Zen 3 (AVX2), min of 4-8, GELU
// epilogue, pad 1: S's and M's shapes, 16->16 .. 320->320 at 24x78 ..
// 192x624 (468 .. 29952 tiles), took 1/1.06 .. 1/1.96 of the time on one
// thread and 1/1.08 .. 1/1.97 on two; losses: 8->1 at 384x1248 (0.58x),
// 3->16 (0.68x), 256->256 at 12x39 (0.70x on two threads, 120 tiles),
// 64->64 at 6x20 (0.27x, 30 tiles). conv3d 3x3x3 (tiles counted per
// slice), same machine, GELU: ESM's shapes from 8->8 and 32->8 at 24x78 to
// 8->8 at 48x96x312 took 1/1.14 .. 1/2.2 of the GEMM's time on one and two
// threads, 12->12 at 6x12x39 (120 tiles) 1/0.83 on two. See bench/RESULTS.md.
inline bool winograd_worthwhile(const ::esm::ops::detail::ConvGeom& g) {
  const int64_t tiles = ceil_div(g.out[1], 2) * ceil_div(g.out[2], 2);
  return g.cin >= 8 && g.cout >= 8 && tiles >= 256;
}

// A 1x1 conv (stride 1, groups 1) that conv_winograd runs on its output
// as each tile row of it is made, so that the Winograd conv's output y is
// never written whole: each thread keeps one tile row (2 rows x OW x Cout
// floats) in a buffer and runs the 1x1 conv's GEMM on it (one flat run of
// both rows), writing z straight away:
//   z = act(conv1x1(y, w, pad) + bias)   y: [N, C, OH, OW] -> z: [N, cout, OH + 2 pad, OW + 2 pad]
// z's border (pad > 0: ESM's dm*.3, a 1x1 conv with padding 1) sees only
// zeros: act(bias). Every output is the same sum in the same order as
// conv_pointwise on the whole y computes it: the bits are the same
// (tests/test_fused_ir.cpp).
struct WinogradPointwise {
  const float* w = nullptr;     // [cout, C, 1, 1]
  const float* bias = nullptr;  // [cout] or null
  Activation act = Activation::None;
  int64_t cout = 0, pad = 0;
  float* z = nullptr;
};

namespace detail {

// Tiles per micro-kernel column block of the GEMM: the V and M blocks of
// one tile block ((K + Cout) x 16 x NB floats, K = KD * Cin the reduction
// length) stay within ~128 KiB.
inline int64_t winograd_block_tiles(int64_t k, int64_t coutp) {
  const int64_t nb = (int64_t(32) << 10) / (16 * (k + coutp));
  return std::max<int64_t>(1, nb / kNR) * kNR;
}

struct WinogradPlan {
  int64_t cin = 0, cout = 0, coutp = 0;  // coutp: cout rounded up to kMR
  int64_t D = 1, OD = 1, pd = 0, KD = 1;  // depth: input, output slices, front pad, taps
  int64_t K = 0;                          // KD * cin: the GEMM's reduction length
  int64_t rot = 1;                        // packed weight rotations (3-d: KD)
  bool three_d = false;                   // winograd_band3d
  int64_t H = 0, W = 0, OH = 0, OW = 0, ph = 0, pw = 0;
  int64_t TY = 0, TX = 0, TXr = 0;  // tile rows, tile columns, TX rounded up to kNR
  int64_t NB = 0;                   // tiles per block (multiple of kNR)
  int64_t L2 = 0;                   // floats per phase row of the input copy
  int64_t ustride = 0;              // floats of packed U per xi and rotation
  PhaseBuffer pair;                 // one row pair of all channels (org set per fill)
  int64_t nslots = 2;               // row pair slots
  int64_t slot_floats = 0, v_floats = 0, m_floats = 0;
};

inline WinogradPlan winograd_plan(const ::esm::ops::detail::ConvGeom& g) {
  WinogradPlan p;
  p.cin = g.cin;
  p.cout = g.cout;
  p.coutp = ceil_div(g.cout, kMR) * kMR;
  p.D = g.in[0];
  p.OD = g.out[0];
  p.pd = g.pad[0];
  p.KD = g.k[0];
  p.K = p.KD * p.cin;
  p.three_d = winograd_is_3d(g);
  p.rot = p.three_d ? p.KD : 1;
  p.H = g.in[1];
  p.W = g.in[2];
  p.OH = g.out[1];
  p.OW = g.out[2];
  p.ph = g.pad[1];
  p.pw = g.pad[2];
  p.TY = ceil_div(p.OH, 2);
  p.TX = ceil_div(p.OW, 2);
  p.TXr = ceil_div(p.TX, kNR) * kNR;
  p.NB = std::min(winograd_block_tiles(p.K, p.coutp), p.TXr);
  // Patch columns of tile tx: E[tx], O[tx], E[tx+1], O[tx+1], read kW
  // lanes at a time for every tx < TXr: TXr + 1 floats per phase row.
  p.L2 = p.TXr + 1;
  p.ustride = packed_weights_size(p.cout, p.K);
  PhaseBuffer& b = p.pair;
  b.in[0] = p.D;  // org[0] picks the slice
  b.in[1] = p.H;
  b.in[2] = p.W;
  b.padl[1] = p.ph;
  b.padl[2] = p.pw;
  b.s[2] = 2;
  b.Lc[1] = 2;
  b.Lc[2] = p.L2;
  p.slot_floats = p.cin * b.plane();
  // 3-d: every input slice keeps two row pair slots (see winograd_band3d).
  p.nslots = p.three_d ? 2 * p.D : 2;
  p.v_floats = 16 * p.K * p.NB;
  p.m_floats = 16 * p.coutp * p.NB;
  return p;
}

// Floats of U for winograd_pack_weights: one packed matrix per (r, xi).
inline int64_t winograd_weight_floats(const WinogradPlan& p) { return p.rot * 16 * p.ustride; }

// U[r][xi] = (G g G^T)[xi] for every (co, kd, ci), packed as the
// micro-kernel's A panels (pack_panel's layout) over K = KD * Cin: K block
// s of rotation r holds tap kd = (s - r) mod KD (see winograd_band3d), so
// tap kd of rotation r lands in block s = (kd + r) mod KD. One packed
// matrix per (r, xi), ustride floats apart. This fills the panels
// [pn0, pn1) of every matrix (rows co of panel pn = co / kMR; rows past
// Cout are zeros), so that threads can split the panels between them.
// w: [Cout, Cin, KD, 3, 3].
inline void winograd_pack_weights(const float* w, const WinogradPlan& p, float* U, int64_t pn0, int64_t pn1) {
  // Gg = G g: [4][3]; (Gg) G^T: [4][4].
  for (int64_t pn = pn0; pn < pn1; ++pn)
    for (int64_t rr = 0; rr < kMR; ++rr) {
      const int64_t co = pn * kMR + rr;
      float* panel = U + pn * p.K * kMR + rr;  // + (r * 16 + xi) * ustride + k * kMR
      for (int64_t ci = 0; ci < p.cin; ++ci)
        for (int64_t kd = 0; kd < p.KD; ++kd) {
          float u[16] = {};
          if (co < p.cout) {
            const float* k = w + ((co * p.cin + ci) * p.KD + kd) * 9;
            float gg[4][3];
            for (int j = 0; j < 3; ++j) {
              const float k0 = k[0 * 3 + j], k1 = k[1 * 3 + j], k2 = k[2 * 3 + j];
              gg[0][j] = k0;
              gg[1][j] = 0.5f * (k0 + k1 + k2);
              gg[2][j] = 0.5f * (k0 - k1 + k2);
              gg[3][j] = k2;
            }
            for (int i = 0; i < 4; ++i) {
              const float a0 = gg[i][0], a1 = gg[i][1], a2 = gg[i][2];
              u[i * 4 + 0] = a0;
              u[i * 4 + 1] = 0.5f * (a0 + a1 + a2);
              u[i * 4 + 2] = 0.5f * (a0 - a1 + a2);
              u[i * 4 + 3] = a2;
            }
          }
          for (int64_t r = 0; r < p.rot; ++r) {
            const int64_t k = ((kd + r) % p.KD) * p.cin + ci;
            for (int xi = 0; xi < 16; ++xi) panel[(r * 16 + xi) * p.ustride + k * kMR] = u[xi];
          }
        }
    }
}

// Input transform of tiles [tx0, tx0 + nbt) of one tile row: rows r0..r3
// of each channel's even (E) and odd (O) phase rows come from the two row
// pair slots (lo: padded rows 2ty, 2ty+1; hi: 2ty+2, 2ty+3). V: per xi,
// per kNR tiles, K rows of kNR floats, of which this writes Cin rows from
// V on (3-d: V points at its ring slot's rows).
inline void winograd_input_transform(const WinogradPlan& p, const float* lo, const float* hi, int64_t tx0,
                                     int64_t nbt, float* V) {
  const int64_t plane = p.pair.plane(), L2 = p.L2, prow = 2 * L2;  // prow: a phase's two rows
  const int64_t ngroups = nbt / kNR;
  const int64_t xstride = ngroups * p.K * kNR;  // floats between xi blocks of V
  for (int64_t ci = 0; ci < p.cin; ++ci) {
    const float* rowp[4] = {lo + ci * plane, lo + ci * plane + L2, hi + ci * plane, hi + ci * plane + L2};
    for (int64_t j = 0; j < nbt; j += kW) {
      const int64_t tx = tx0 + j;
      // d[r][c]: patch row r, column c (E[tx], O[tx], E[tx+1], O[tx+1]).
      vf t[4][4];
      for (int r = 0; r < 4; ++r) {
        const float* e = rowp[r] + tx;
        const float* o = e + prow;
        const vf d0 = vload(e), d1 = vload(o), d2 = vload(e + 1), d3 = vload(o + 1);
        // row r of d B (columns combined): B's columns are B^T's rows.
        t[r][0] = vsub(d0, d2);
        t[r][1] = vadd(d1, d2);
        t[r][2] = vsub(d2, d1);
        t[r][3] = vsub(d1, d3);
      }
      float* vb = V + (j / kNR) * p.K * kNR + ci * kNR + j % kNR;
      for (int c = 0; c < 4; ++c) {
        // B^T (d B): combine rows.
        vstore(vb + (0 * 4 + c) * xstride, vsub(t[0][c], t[2][c]));
        vstore(vb + (1 * 4 + c) * xstride, vadd(t[1][c], t[2][c]));
        vstore(vb + (2 * 4 + c) * xstride, vsub(t[2][c], t[1][c]));
        vstore(vb + (3 * 4 + c) * xstride, vsub(t[1][c], t[3][c]));
      }
    }
  }
}

// M[xi][co][j] = sum_k U[xi][co][k] V[xi][k][j] for the block's tiles
// (U: one rotation's 16 packed matrices).
inline void winograd_gemm(const WinogradPlan& p, const float* U, const float* V, int64_t nbt, float* M) {
  const int64_t ngroups = nbt / kNR, panels = p.coutp / kMR;
  const int64_t xstride = ngroups * p.K * kNR;
  for (int xi = 0; xi < 16; ++xi) {
    const float* Ux = U + xi * p.ustride;
    float* Mx = M + int64_t(xi) * p.coutp * p.NB;
    for (int64_t q = 0; q < ngroups; ++q) {
      const float* Vq = V + xi * xstride + q * p.K * kNR;
      for (int64_t pn = 0; pn < panels; ++pn) {
        vf c[kMR][kNV];
        tile_accumulate<kMR>(p.K, Ux + pn * p.K * kMR, Vq, nullptr, c);
        float* m = Mx + pn * kMR * p.NB + q * kNR;
        unroll<kMR>([&](auto r) ESM_INLINE_LAMBDA {
          unroll<kNV>([&](auto v) ESM_INLINE_LAMBDA { vstore(m + r * p.NB + v * kW, c[r][v]); });
        });
      }
    }
  }
}

// Output transform of one block: y rows 2ty, 2ty+1, tile columns
// [tx0, tx0 + nbt) clipped to the output.
struct WinogradOutput {
  const WinogradPlan& p;
  const float* M;
  const float* bias;
  // Output row oy of channel co at y + co * plane + (oy - row0) * ldr: the
  // output slice od of image n (plane OD*OH*OW, ldr OW, row0 0), or one
  // tile row's buffer (WinogradPointwise: row0 = 2 ty).
  float* y;
  int64_t plane, ldr, row0;
  int64_t ty, tx0, nbt;

  template <Activation A>
  void operator()() const {
    const int64_t oy = 2 * ty;
    const bool two_rows = oy + 1 < p.OH;
    const int64_t mstride = p.coutp * p.NB;  // floats between xi blocks of M
    for (int64_t co = 0; co < p.cout; ++co) {
      const vf b = vset(bias ? bias[co] : 0.0f);
      float* y0 = y + co * plane + (oy - row0) * ldr;
      float* y1 = y0 + ldr;
      for (int64_t j = 0; j < nbt; j += kW) {
        const int64_t tx = tx0 + j;
        if (tx >= p.TX) break;
        const float* m = M + co * p.NB + j;
        vf s[2][4];
        for (int c = 0; c < 4; ++c) {
          const vf m0 = vload(m + (0 * 4 + c) * mstride), m1 = vload(m + (1 * 4 + c) * mstride);
          const vf m2 = vload(m + (2 * 4 + c) * mstride), m3 = vload(m + (3 * 4 + c) * mstride);
          s[0][c] = vadd(vadd(m0, m1), m2);
          s[1][c] = vsub(vsub(m1, m2), m3);
        }
        vf o[2][2];
        for (int i = 0; i < 2; ++i) {
          o[i][0] = act_v<A>(vadd(vadd(vadd(s[i][0], s[i][1]), s[i][2]), b));
          o[i][1] = act_v<A>(vadd(vsub(vsub(s[i][1], s[i][2]), s[i][3]), b));
        }
        const int64_t ox = 2 * tx;
        if (ox + 2 * kW <= p.OW) {
          vstore_interleaved(y0 + ox, o[0][0], o[0][1]);
          if (two_rows) vstore_interleaved(y1 + ox, o[1][0], o[1][1]);
        } else {
          alignas(64) float t[2][2 * kW];
          vstore_interleaved(t[0], o[0][0], o[0][1]);
          vstore_interleaved(t[1], o[1][0], o[1][1]);
          const int64_t n = std::min<int64_t>(2 * kW, p.OW - ox);
          std::memcpy(y0 + ox, t[0], sizeof(float) * static_cast<std::size_t>(n));
          if (two_rows) std::memcpy(y1 + ox, t[1], sizeof(float) * static_cast<std::size_t>(n));
        }
      }
    }
  }
};

inline Scratch& winograd_scratch() { return thread_scratch<ScratchUse::Winograd>(); }

// Zeroes ring slot V (Cin rows per xi and kNR tiles) of a 3-d block of nbt tiles.
inline void winograd_zero_slot(const WinogradPlan& p, int64_t nbt, float* V) {
  const int64_t ngroups = nbt / kNR;
  for (int64_t b = 0; b < 16 * ngroups; ++b)
    std::memset(V + b * p.K * kNR, 0, sizeof(float) * static_cast<std::size_t>(p.cin * kNR));
}
// Floats of a thread's scratch for winograd_band / winograd_band3d: the
// row pair slots (2-d: two; 3-d: two per input slice), V, M.
inline int64_t winograd_scratch_floats(const WinogradPlan& p) {
  return p.nslots * p.slot_floats + p.v_floats + p.m_floats + 64;
}

// The fused 1x1 conv of one image (WinogradPointwise): its packed weights
// (pack_panel) and its output image.
struct WinogradPost {
  const ::esm::ops::simd::WinogradPointwise* pw = nullptr;
  const float* A = nullptr;
  float* z = nullptr;  // [cout, OH + 2 pad, OW + 2 pad] of image n
};

// Layout of a thread's tile row buffer T for the fused 1x1 conv: channel c
// at T + c * stride, output row r (0, 1) of the tile row at r * row, row =
// OW + 2 pad (z's row length, so that the two rows are one flat GEMM run
// whose columns between them land in z's border, rewritten afterwards).
inline int64_t winograd_post_row(const WinogradPlan& p, const WinogradPointwise& pw) { return p.OW + 2 * pw.pad; }
inline int64_t winograd_post_stride(const WinogradPlan& p, const WinogradPointwise& pw) {
  return uncrowded_stride(2 * winograd_post_row(p, pw));
}
inline Scratch& winograd_post_scratch() { return thread_scratch<ScratchUse::WinogradPost>(); }
inline float* winograd_post_buffer(const WinogradPlan& p, const WinogradPointwise& pw) {
  return winograd_post_scratch().get(static_cast<std::size_t>(p.cout * winograd_post_stride(p, pw)));
}

// Sizes this thread's storage for the fused 1x1 conv (T, and the GEMM
// engine's workspace, plan and tile copy for both run lengths: two rows,
// and one for the last tile row when OH is odd, which can plan more
// tasks), so that a thread of a team allocates on no later call, whichever
// tile rows the dynamic schedule gives it.
inline void winograd_post_reserve(const WinogradPlan& p, const WinogradPointwise& pw, const float* A) {
  float* T = winograd_post_buffer(p, pw);
  const int64_t trow = winograd_post_row(p, pw), tstride = winograd_post_stride(p, pw);
  const int64_t zplane = (p.OH + 2 * pw.pad) * trow;
  for (const int64_t n : {trow + p.OW, p.OW}) {
    GemmConv& c = GemmConv::workspace(3);
    setup_flat_gemm(c, A, pw.cout, p.cout, T, p.cout * tstride, tstride, n, pw.bias, pw.act, pw.z, zplane, pw.pad);
    reserve_gemm_conv(c);
  }
}

// Tile rows [ty0, ty1) of image n, on the calling thread (2-d). With post,
// each tile row's two output rows go to this thread's buffer T instead of y
// and the 1x1 conv runs on them at once, writing z's rows 2 ty + pad and
// 2 ty + pad + 1 (their interior columns; the border is the caller's).
inline void winograd_band(const float* x, const float* U, const float* bias, float* y, const WinogradPlan& p,
                          Activation act, int64_t ty0, int64_t ty1, const WinogradPost* post = nullptr) {
  float* base = winograd_scratch().get(static_cast<std::size_t>(winograd_scratch_floats(p)));
  float* slot[2] = {base, base + p.slot_floats};
  float* V = slot[1] + p.slot_floats;
  float* M = V + p.v_floats;
  PhaseBuffer b = p.pair;
  const int64_t rows = p.cin * b.rows_per_channel();  // fill_phase_rows numbering: all channels' rows
  auto fill = [&](int64_t pair_index, float* dst) {
    b.org[1] = 2 * pair_index;  // padded rows 2*pair_index, 2*pair_index + 1
    fill_phase_rows(x, b, dst, 0, rows);
  };
  float* T = post ? winograd_post_buffer(p, *post->pw) : nullptr;
  const int64_t trow = post ? winograd_post_row(p, *post->pw) : 0;
  const int64_t tstride = post ? winograd_post_stride(p, *post->pw) : 0;
  // The columns the output transform never writes (between and after the
  // two rows) read zeros: their GEMM outputs land in z's border or are dropped.
  if (T) std::memset(T, 0, sizeof(float) * static_cast<std::size_t>(p.cout * tstride));
  fill(ty0, slot[ty0 & 1]);
  for (int64_t ty = ty0; ty < ty1; ++ty) {
    fill(ty + 1, slot[(ty + 1) & 1]);
    const float* lo = slot[ty & 1];
    const float* hi = slot[(ty + 1) & 1];
    for (int64_t tx0 = 0; tx0 < p.TX; tx0 += p.NB) {
      const int64_t nbt = std::min(p.NB, p.TXr - tx0);
      winograd_input_transform(p, lo, hi, tx0, nbt, V);
      winograd_gemm(p, U, V, nbt, M);
      if (post)
        with_activation(act, WinogradOutput{p, M, bias, T, tstride, trow, 2 * ty, ty, tx0, nbt});
      else
        with_activation(act, WinogradOutput{p, M, bias, y, p.OH * p.OW, p.OW, 0, ty, tx0, nbt});
    }
    if (post) {  // trow is z's row length too
      const WinogradPointwise& pw = *post->pw;
      const int64_t nrows = std::min<int64_t>(2, p.OH - 2 * ty);
      simd::detail::fused_gemm_run(post->A, pw.cout, p.cout, T, p.cout * tstride, tstride, (nrows - 1) * trow + p.OW,
                                   pw.bias, pw.act, post->z, (p.OH + 2 * pw.pad) * trow, (2 * ty + pw.pad) * trow + pw.pad);
    }
  }
}

// Tile rows [ty0, ty1) of every output slice of image n, on the calling
// thread (3-d; see the top of this file). Every input slice id has two row
// pair slots, pair t in slot t mod 2, so that per tile row each slice's
// rows are copied once (its upper pair, which is the next tile row's lower
// one). Then per block of NB tiles the input slices id = -pd .. OD - 1 -
// pd + KD - 1 are visited once each: slice id goes to ring slot id mod KD
// of V (zeros outside [0, D)); after it, output slice od = id + pd - (KD - 1)
// has all its KD slices in the ring.
inline void winograd_band3d(const float* x, const float* U, const float* bias, float* y, const WinogradPlan& p,
                            Activation act, int64_t ty0, int64_t ty1) {
  float* pairs = winograd_scratch().get(static_cast<std::size_t>(winograd_scratch_floats(p)));
  float* V = pairs + p.nslots * p.slot_floats;
  float* M = V + p.v_floats;
  PhaseBuffer b = p.pair;
  const int64_t rows = p.cin * b.rows_per_channel();
  auto slot = [&](int64_t id, int64_t pair_index) { return pairs + (2 * id + (pair_index & 1)) * p.slot_floats; };
  auto fill = [&](int64_t id, int64_t pair_index) {
    b.org[0] = id;
    b.org[1] = 2 * pair_index;
    fill_phase_rows(x, b, slot(id, pair_index), 0, rows);
  };
  const int64_t plane = p.OH * p.OW;
  for (int64_t id = 0; id < p.D; ++id) fill(id, ty0);
  for (int64_t ty = ty0; ty < ty1; ++ty) {
    for (int64_t id = 0; id < p.D; ++id) fill(id, ty + 1);
    for (int64_t tx0 = 0; tx0 < p.TX; tx0 += p.NB) {
      const int64_t nbt = std::min(p.NB, p.TXr - tx0);
      for (int64_t id = -p.pd; id < p.OD - p.pd + p.KD - 1; ++id) {
        float* Vs = V + ((id % p.KD + p.KD) % p.KD) * p.cin * kNR;
        if (id < 0 || id >= p.D) winograd_zero_slot(p, nbt, Vs);
        else winograd_input_transform(p, slot(id, ty), slot(id, ty + 1), tx0, nbt, Vs);
        const int64_t od = id + p.pd - (p.KD - 1);
        if (od < 0) continue;
        const int64_t r = ((od - p.pd) % p.KD + p.KD) % p.KD;
        winograd_gemm(p, U + r * 16 * p.ustride, V, nbt, M);
        with_activation(act, WinogradOutput{p, M, bias, y + od * plane, p.OD * plane, p.OW, 0, ty, tx0, nbt});
      }
    }
  }
}

}  // namespace detail

// y = act(conv(x, w) + bias) for a geometry winograd_supported accepts.
// conv2d: x: [N, Cin, H, W], w: [Cout, Cin, 3, 3], y: [N, Cout, OH, OW]
// (OH = H + 2*pad_h - 2, OW = W + 2*pad_w - 2); conv3d: x: [N, Cin, D, H, W],
// w: [Cout, Cin, KD, 3, 3], y: [N, Cout, OD, OH, OW] (OD = D + 2*pad_d - KD + 1).
// bias: [Cout] or null.
// post (2-d only): the 1x1 conv that follows, run on each tile row as it is
// made (see WinogradPointwise); y is then not written (may be null).
inline void conv_winograd(const float* x, const float* w, const float* bias, float* y,
                          const ::esm::ops::detail::ConvGeom& g, Activation act,
                          const WinogradPointwise* post = nullptr) {
  ESM_CHECK(winograd_supported(g));
  const detail::WinogradPlan p = detail::winograd_plan(g);
  ESM_CHECK(post == nullptr || (!p.three_d && post->cout > 0 && post->pad >= 0 && post->z));
  float* U = ::esm::ops::simd::detail::scratch_weights().get(static_cast<std::size_t>(detail::winograd_weight_floats(p)));
  const int64_t panels = ceil_div(p.cout, kMR);
  const int64_t in_img = p.cin * p.D * p.H * p.W, out_img = p.cout * p.OD * p.OH * p.OW;
  // The fused 1x1 conv: its weights packed beside U, its output image's size.
  const int64_t post_panels = post ? ceil_div(post->cout, kMR) : 0;
  float* A2 = post ? thread_scratch<ScratchUse::WinogradPostWeights>().get(
                         static_cast<std::size_t>(packed_weights_size(post->cout, p.cout)))
                   : nullptr;
  const int64_t z_img = post ? post->cout * (p.OH + 2 * post->pad) * (p.OW + 2 * post->pad) : 0;
  auto pack = [&](int64_t i) {  // panel i of U, then of A2
    if (i < panels) {
      detail::winograd_pack_weights(w, p, U, i, i + 1);
      return;
    }
    pack_panel(A2, post->cout, p.cout, i - panels, [&](int64_t m, int64_t k) { return post->w[m * p.cout + k]; });
  };
  auto band = [&](int64_t n, int64_t ty0, int64_t ty1) {
    if (p.three_d) {
      detail::winograd_band3d(x + n * in_img, U, bias, y + n * out_img, p, act, ty0, ty1);
      return;
    }
    detail::WinogradPost wp;
    if (post) wp.pw = post, wp.A = A2, wp.z = post->z + n * z_img;
    detail::winograd_band(x + n * in_img, U, bias, post ? nullptr : y + n * out_img, p, act, ty0, ty1,
                          post ? &wp : nullptr);
  };
  // Bands of tile rows: about four per thread, so that the dynamic
  // schedule evens out; each band copies one row pair more than it uses.
  const int nt = ::esm::ops::simd::detail::on_one_thread() ? 1 : num_threads();
  const int64_t rows_per_band = nt == 1 ? p.TY : std::max<int64_t>(2, ceil_div(p.TY, 4 * int64_t(nt)));
  const int64_t nbands = ceil_div(p.TY, rows_per_band), tasks = g.n * nbands;
  if (nt == 1) {
    for (int64_t i = 0; i < panels + post_panels; ++i) pack(i);
    for (int64_t t = 0; t < tasks; ++t) {
      const int64_t ty0 = (t % nbands) * rows_per_band;
      band(t / nbands, ty0, std::min(p.TY, ty0 + rows_per_band));
    }
  } else {
    RegionError err;  // a throw (out of memory) must not leave the region
#if defined(_OPENMP)
#pragma omp parallel num_threads(nt)
#endif
    {
      // Every thread sizes its scratch first, whichever tasks the dynamic
      // schedule then gives it (none, maybe), so that a repeated call
      // allocates on no thread.
      err.run([&] {
        detail::winograd_scratch().get(static_cast<std::size_t>(detail::winograd_scratch_floats(p)));
        if (post) detail::winograd_post_reserve(p, *post, A2);
      });
      // The weight panels, split between the threads (the packing of a wide
      // layer at 1/16 took as long as its GEMM on one thread); the loop's
      // barrier makes U whole before any band reads it.
#if defined(_OPENMP)
#pragma omp for schedule(static)
#endif
      for (int64_t i = 0; i < panels + post_panels; ++i) pack(i);
#if defined(_OPENMP)
#pragma omp for schedule(dynamic, 1) nowait  // the region's end is the barrier
#endif
      for (int64_t t = 0; t < tasks; ++t) {
        err.run([&] {
          const int64_t ty0 = (t % nbands) * rows_per_band;
          band(t / nbands, ty0, std::min(p.TY, ty0 + rows_per_band));
        });
      }
    }
    err.rethrow();
  }
  if (!post) return;
  // z's border, where the 1x1 conv sees only zero padding: act(bias), as
  // conv_pointwise writes it (this also replaces the values the flat GEMM
  // runs left in the border columns between two rows).
  const int64_t zout[3] = {1, p.OH + 2 * post->pad, p.OW + 2 * post->pad}, zpad[3] = {0, post->pad, post->pad};
  const int64_t zin[3] = {1, p.OH, p.OW};
  for (int64_t n = 0; n < g.n; ++n)
    for (int64_t co = 0; co < post->cout; ++co)
      fill_pointwise_border(post->z + n * z_img + co * zout[1] * zout[2], zout, zpad, zin,
                            apply_activation(post->act, post->bias ? post->bias[co] : 0.0f));
}

}  // namespace simd
}  // namespace ops
}  // namespace esm
