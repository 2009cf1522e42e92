// esm fast path: an inverted-residual block's expansion 1x1 conv and its
// depthwise conv (optionally also its projection 1x1 conv and residual add),
// fused over bands of output rows.
//
//   h = act_a(pw_a(x))            x: [1, Cin, H, W]  -> h: [1, Cmid, H, W]
//   y = act_b(dw(h))                                 -> y: [1, Cmid, OH, OW]
//   z = act_c(pw_c(y)) (+ r)      (optional)         -> z: [1, Cout, OH, OW]
//
// Unfused, h (S's block1.0: 96 x 192 x 624 floats, 46 MB) is written to
// memory and read back, and so is y: on the 2-core machines of
// bench/RESULTS.md these passes, not the arithmetic, bound the
// high-resolution blocks. Here each thread owns a contiguous run of output
// rows and walks it in bands of B rows: the expanded rows a band needs are
// computed (the GEMM engine of gemm.h, on the rows of x in place) into a
// small per-thread buffer (rows the previous band already made are moved to
// its front, not recomputed), the depthwise conv reads them from there, and
// with a projection its output band goes straight into the second GEMM.
// Only the band buffers (a few hundred KB per thread) are touched between
// the reads of x and the writes of y / z.
//
// Without the expansion (wa null) the same loop runs a depthwise-separable
// block, dw + pw (+ residual), the depthwise conv reading x's rows directly.
//
// Same arithmetic per element as the unfused fast paths (conv_pointwise,
// conv_depthwise2d, add_inplace): every output is the same sequence of float
// operations, so results are bit-identical to them (tests/test_fused_ir.cpp).
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/simd/fused_ir.h directly"
#endif

#include <algorithm>
#include <cstdint>
#include <cstring>

namespace esm {
namespace ops {
namespace simd {

// Geometry of the fused pair (depthwise: square kernel, dilation 1).
struct PwDwGeom {
  int64_t cin = 0, mid = 0;  // x channels, expanded channels
  int64_t H = 0, W = 0;      // x (and h) spatial size
  int64_t k = 3, stride = 1, pad = 1;
  int64_t OH = 0, OW = 0;  // depthwise output size
};

// The optional third conv: z = act(pw(y) + bias) (+ residual), y the depthwise output.
struct PwProjection {
  const float* w = nullptr;     // [cout, mid, 1, 1]
  const float* bias = nullptr;  // [cout] or null
  Activation act = Activation::None;
  int64_t cout = 0;
  const float* residual = nullptr;  // [1, cout, OH, OW] added after act, or null
  float* z = nullptr;               // [1, cout, OH, OW]
};

// A band holds at most this many floats of expanded rows (2 MB, the L2 of
// the machines in bench/RESULTS.md; measured against 0.4, 1, 1.5 and 4 MB
// there: 0.4 MB loses to the unfused convs on narrow inputs, where each band
// is a GEMM of a few tiles), and at least one output row.
constexpr int64_t kFusedBandFloats = int64_t(512) << 10;

namespace detail {

inline Scratch& fused_packed_b() {  // the projection's packed weights
  thread_local Scratch s;
  return s;
}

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

// y = act_b(dw(act_a(pw_a(x)))) and, with proj, z = act_c(pw_c(y)) (+ r);
// y is then not written (may be null). Weights as PyTorch stores them:
// wa [mid, cin, 1, 1], wb [mid, 1, k, k]. wa null: no expansion, h = x
// (a depthwise-separable block, dw + pw; mid must equal cin, ba and acta
// are unused). Shapes are the caller's to check (ops/inverted_residual.h).
inline void pw_dw_fused(const float* x, const float* wa, const float* ba, Activation acta, const float* wb,
                        const float* bb, Activation actb, float* y, const PwDwGeom& g,
                        const PwProjection* proj = nullptr, int64_t band_floats = kFusedBandFloats) {
  const int64_t H = g.H, W = g.W, HW = H * W, s = g.stride, k = g.k, pad = g.pad;
  const int64_t OH = g.OH, OW = g.OW, mid = g.mid;
  if (OH <= 0 || OW <= 0 || mid <= 0) return;
  // Band of B output rows: its expanded rows number (B - 1) * s + k.
  const int64_t per_row = std::max<int64_t>(1, mid * W);
  const int64_t B = std::max<int64_t>(1, std::min<int64_t>(OH, (band_floats / per_row - k) / s + 1));
  const int64_t cap = (B - 1) * s + k;  // rows the expanded band buffer holds
  const bool expand = wa != nullptr;
  // Weight panels, packed once by the calling thread.
  float* Aa = nullptr;
  if (expand) {
    Aa = detail::scratch_weights().get(static_cast<std::size_t>(packed_weights_size(mid, g.cin)));
    for (int64_t p = 0; p < ceil_div(mid, kMR); ++p)
      pack_panel(Aa, mid, g.cin, p, [&](int64_t m, int64_t kk) { return wa[m * g.cin + kk]; });
  }
  float* Ac = nullptr;
  if (proj) {
    Ac = detail::fused_packed_b().get(static_cast<std::size_t>(packed_weights_size(proj->cout, mid)));
    for (int64_t p = 0; p < ceil_div(proj->cout, kMR); ++p)
      pack_panel(Ac, proj->cout, mid, p, [&](int64_t m, int64_t kk) { return proj->w[m * mid + kk]; });
  }
  // Depthwise phase-split layout of one band (see PhaseBuffer).
  const int64_t Lc1_full = ceil_div(H + 2 * pad, s), Lc2 = ceil_div(W + 2 * pad, s);
  const int64_t reach = (k - 1) / s + 1;
  const int64_t plane_max = s * s * std::min(B + reach, Lc1_full) * Lc2;
  const int64_t slack = 4 * kW + Lc2 + 64;
  const int64_t ntap = k * k;
  const int nt = num_threads();
  // One contiguous run of output rows per thread, statically assigned: a
  // thread then meets the same band sizes on every call, so its reused
  // buffers (band buffers, the GEMM's task list) never grow after the first
  // call (with a dynamic schedule the thread that gets the larger run varies,
  // and its buffers grew on a later call: test_memory).
  const int64_t nseg = std::min<int64_t>(OH, int64_t(std::max(nt, 1)));
  const double work = double(mid) * double(OH * OW) * double((expand ? g.cin : 0) + ntap + (proj ? proj->cout : 0));
  (void)work;
#if defined(_OPENMP)
#pragma omp parallel if (nt > 1 && work >= kParallelMinMacs)
#endif
  {
    thread_local Scratch t_h, t_p, t_d, t_x;
    float* hb = expand ? t_h.get(static_cast<std::size_t>(mid * cap * W)) : nullptr;
    float* pb = t_p.get(static_cast<std::size_t>(plane_max + slack));
    // x's rows of a band, copied where its channel stride would crowd the
    // L1 (a plane a multiple of 4 KiB, e.g. 192x624: the expansion runs
    // 20% slower in place, RESULTS.md 2026-12-22); the depthwise outputs'
    // band likewise gets a channel stride that does not (rows_crowd_l1).
    const bool copy_x = expand && rows_crowd_l1(HW, g.cin);
    const int64_t xs = copy_x ? uncrowded_stride(cap * W) : 0;
    float* xb = copy_x ? t_x.get(static_cast<std::size_t>(g.cin * xs)) : nullptr;
    const int64_t ds_max = uncrowded_stride(B * OW);
    float* db = proj ? t_d.get(static_cast<std::size_t>(mid * ds_max)) : nullptr;
    int64_t toff[64];
    const int64_t ktaps[3] = {1, k, k}, kdil[3] = {1, 1, 1};
#if defined(_OPENMP)
#pragma omp for schedule(static, 1) nowait  // the region's end is the barrier
#endif
    for (int64_t sg = 0; sg < nseg; ++sg) {
      const int64_t sa = OH * sg / nseg, sb = OH * (sg + 1) / nseg;
      int64_t have_lo = 0, have_hi = 0;  // expanded rows [have_lo, have_hi) at hb rows 0 ..
      for (int64_t o0 = sa; o0 < sb; o0 += B) {
        const int64_t o1 = std::min(o0 + B, sb), n_out = o1 - o0;
        const int64_t lo = std::max<int64_t>(0, o0 * s - pad), hi = std::min<int64_t>(H, (o1 - 1) * s - pad + k);
        // Rows the previous band made: moved to the front of each channel.
        int64_t new_lo = lo;
        if (expand && have_hi > have_lo && lo >= have_lo && lo < have_hi) {
          const int64_t keep = std::min(hi, have_hi) - lo;
          if (lo > have_lo)
            for (int64_t c = 0; c < mid; ++c)
              std::memmove(hb + c * cap * W, hb + (c * cap + (lo - have_lo)) * W,
                           sizeof(float) * static_cast<std::size_t>(keep * W));
          new_lo = lo + keep;
        }
        if (expand && hi > new_lo) {
          const int64_t nq = (hi - new_lo) * W;
          if (copy_x) {
            for (int64_t c = 0; c < g.cin; ++c)
              std::memcpy(xb + c * xs, x + c * HW + new_lo * W, sizeof(float) * static_cast<std::size_t>(nq));
            zero_tile_tails(xb, g.cin, xs, nq);
            detail::fused_gemm_run(Aa, mid, g.cin, xb, g.cin * xs, xs, nq, ba, acta, hb, cap * W, (new_lo - lo) * W);
          } else {
            detail::fused_gemm_run(Aa, mid, g.cin, x + new_lo * W, g.cin * HW - new_lo * W, HW, nq, ba, acta, hb,
                                   cap * W, (new_lo - lo) * W);
          }
        }
        have_lo = lo, have_hi = std::max(hi, lo);
        // Depthwise over the band: phase buffer rows for outputs [o0, o1).
        PhaseBuffer b;
        b.in[1] = hi - lo, b.in[2] = W;
        b.padl[1] = pad + lo, b.padl[2] = pad;
        b.s[1] = s, b.s[2] = s;
        b.Lc[1] = std::min(n_out + reach, Lc1_full - o0), b.Lc[2] = Lc2;
        b.org[1] = o0 * s;
        phase_tap_offsets(ktaps, kdil, b, toff);
        const int64_t ds = rows_crowd_l1(n_out * OW, mid) ? uncrowded_stride(n_out * OW) : n_out * OW;
        const int64_t plane = b.plane();
        std::memset(pb + plane, 0, sizeof(float) * static_cast<std::size_t>(slack));
        for (int64_t c = 0; c < mid; ++c) {
          // Rows [lo, hi) of channel c: the expanded band, or x itself.
          fill_phase_rows(expand ? hb + c * cap * W : x + c * HW + lo * W, b, pb, 0, b.rows_per_channel());
          float* dst = proj ? db + c * ds : y + (c * OH + o0) * OW;
          detail::DwChannel ch{pb, toff, wb + c * ntap, ntap, bb ? bb[c] : 0.0f, dst, n_out, OW, Lc2};
          with_activation(actb, ch);
        }
        if (!proj) continue;
        zero_tile_tails(db, mid, ds, n_out * OW);  // nothing to do unless ds was lengthened
        detail::fused_gemm_run(Ac, proj->cout, mid, db, mid * ds, ds, n_out * OW, proj->bias,
                               proj->act, proj->z, OH * OW, o0 * OW);
        if (proj->residual)
          for (int64_t co = 0; co < proj->cout; ++co) {
            float* zr = proj->z + co * OH * OW + o0 * OW;
            const float* rr = proj->residual + co * OH * OW + o0 * OW;
            for (int64_t i = 0; i < n_out * OW; ++i) zr[i] = zr[i] + rr[i];
          }
      }
    }
  }
}

}  // namespace simd
}  // namespace ops
}  // namespace esm
