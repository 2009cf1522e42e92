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
// computed (the GEMM engine of gemm.h, on x's band rows split into the
// depthwise conv's stride phases) into a small per-thread buffer, already
// in that phase layout (rows the previous band already made are moved to
// the front, not recomputed), the depthwise conv reads them from there, and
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
  const int64_t Lc1 = std::min(B + reach, Lc1_full);  // rows per phase plane of a band
  const int64_t slack = 4 * kW + Lc2 + 64;
  const int64_t ntap = k * k;
  // Rows of phase p1 that a band of n_out output rows reads: taps i = p1,
  // p1 + s, ... reach rows (i - p1) / s further down.
  auto rows_needed = [&](int64_t p1, int64_t n_out) { return p1 < k ? n_out + (k - 1 - p1) / s : int64_t(0); };
  // Valid columns [lo2, hi2) of column phase p2 (x's columns, not padding).
  auto col_lo = [&](int64_t p2) { return std::min(Lc2, p2 >= pad ? int64_t(0) : ceil_div(pad - p2, s)); };
  auto col_hi = [&](int64_t p2) {
    return std::max(col_lo(p2), std::min(Lc2, W + pad - p2 <= 0 ? int64_t(0) : ceil_div(W + pad - p2, s)));
  };
  // Stride 2: fill_phase_rows writes a column phase 0 row and its phase 1
  // partner together.
  const int64_t fill_p2 = s == 2 ? 1 : s;
  const int nt = num_threads();
  // One contiguous run of output rows per thread, statically assigned: a
  // thread then meets the same band sizes on every call, so its reused
  // buffers (band buffers, the GEMM's task list) never grow after the first
  // call (with a dynamic schedule the thread that gets the larger run varies,
  // and its buffers grew on a later call: test_memory).
  const int64_t nseg = std::min<int64_t>(OH, int64_t(std::max(nt, 1)));
  const double work = double(mid) * double(OH * OW) * double((expand ? g.cin : 0) + ntap + (proj ? proj->cout : 0));
  (void)work;
  RegionError err;  // a throw (out of memory) must not leave the region
#if defined(_OPENMP)
#pragma omp parallel if (nt > 1 && work >= kParallelMinMacs)
#endif
  {
    thread_local Scratch t_h, t_p, t_d, t_x;
    // The expanded band lives in the depthwise conv's phase layout, one
    // channel every hs floats (hb): the expansion GEMM writes it there
    // directly, reading x's band rows phase-split the same way (xb, one
    // channel every xs floats). A 1x1 conv treats every position alike, so
    // each expanded value is the same sum as the unfused conv's; only the
    // padding, where act(bias) lands, is zeroed afterwards. This moves
    // cin floats per position instead of mid (unfused or split after the
    // expansion: 2.7 of S block1.0's 13 ms on one Zen 3 thread went into
    // splitting the expanded rows). Without the expansion, each channel of
    // x's band is split into pb and read from there.
    PhaseBuffer b;
    b.in[1] = H, b.in[2] = W;
    b.padl[1] = pad, b.padl[2] = pad;
    b.s[1] = s, b.s[2] = s;
    b.Lc[1] = Lc1, b.Lc[2] = Lc2;
    const int64_t plane = b.plane();
    // Channel strides that do not crowd the L1 (rows_crowd_l1: the GEMMs
    // read cin rows of xb, write panels of hb rows a stride apart).
    const int64_t xs = expand ? uncrowded_stride(plane) : 0;
    const int64_t hs = expand ? uncrowded_stride(plane + slack) : 0;
    float *xb = nullptr, *hb = nullptr, *pb = nullptr, *db = nullptr;
    err.run([&] {
      if (expand) {
        xb = t_x.get(static_cast<std::size_t>(g.cin * xs));
        hb = t_h.get(static_cast<std::size_t>(mid * hs));
        // The depthwise conv's reads past a plane (lanes it drops) see zeros.
        for (int64_t c = 0; c < mid; ++c)
          std::memset(hb + c * hs + plane, 0, sizeof(float) * static_cast<std::size_t>(hs - plane));
      } else {
        pb = t_p.get(static_cast<std::size_t>(plane + slack));
        std::memset(pb + plane, 0, sizeof(float) * static_cast<std::size_t>(slack));
      }
      if (proj) db = t_d.get(static_cast<std::size_t>(mid * uncrowded_stride(B * OW)));
    });
    int64_t toff[64];
    const int64_t ktaps[3] = {1, k, k}, kdil[3] = {1, 1, 1};
    phase_tap_offsets(ktaps, kdil, b, toff);  // the same layout for every band
#if defined(_OPENMP)
#pragma omp for schedule(static, 1) nowait  // the region's end is the barrier
#endif
    for (int64_t sg = 0; sg < nseg; ++sg) err.run([&] {
      const int64_t sa = OH * sg / nseg, sb = OH * (sg + 1) / nseg;
      for (int64_t o0 = sa; o0 < sb; o0 += B) {
        const int64_t o1 = std::min(o0 + B, sb), n_out = o1 - o0;
        b.org[1] = o0 * s;
        if (expand) {
          for (int64_t p1 = 0; p1 < s; ++p1) {
            // Phase p1 row l1 holds padded row (o0 + l1) * s + p1. The rows
            // the previous band (B rows up) made that this one reads move to
            // the front of their planes; the rest are computed.
            const int64_t need = rows_needed(p1, n_out);
            const int64_t keep = o0 > sa ? std::max<int64_t>(0, std::min(need, rows_needed(p1, B) - B)) : 0;
            if (keep > 0)
              for (int64_t c = 0; c < mid; ++c)
                for (int64_t p2 = 0; p2 < s; ++p2) {
                  float* pl = hb + c * hs + (p1 * s + p2) * Lc1 * Lc2;
                  std::memmove(pl, pl + B * Lc2, sizeof(float) * static_cast<std::size_t>(keep * Lc2));
                }
            if (need <= keep) continue;
            for (int64_t c = 0; c < g.cin; ++c)
              for (int64_t p2 = 0; p2 < fill_p2; ++p2) {
                const int64_t r0 = (p1 * s + p2) * Lc1;
                fill_phase_rows(x + c * HW, b, xb + c * xs, r0 + keep, r0 + need);
              }
            for (int64_t p2 = 0; p2 < s; ++p2) {
              const int64_t off = ((p1 * s + p2) * Lc1 + keep) * Lc2;
              detail::fused_gemm_run(Aa, mid, g.cin, xb + off, g.cin * xs - off, xs, (need - keep) * Lc2, ba, acta, hb,
                                     hs, off);
              // Padding: zero, as the unfused depthwise conv pads h.
              const int64_t lo2 = col_lo(p2), hi2 = col_hi(p2);
              for (int64_t l1 = keep; l1 < need; ++l1) {
                const int64_t R = (o0 + l1) * s + p1;
                const bool pad_row = R < pad || R >= H + pad;
                for (int64_t c = 0; c < mid; ++c) {
                  float* row = hb + c * hs + ((p1 * s + p2) * Lc1 + l1) * Lc2;
                  if (pad_row) {
                    std::memset(row, 0, sizeof(float) * static_cast<std::size_t>(Lc2));
                    continue;
                  }
                  for (int64_t l2 = 0; l2 < lo2; ++l2) row[l2] = 0.0f;
                  for (int64_t l2 = hi2; l2 < Lc2; ++l2) row[l2] = 0.0f;
                }
              }
            }
          }
        }
        // Depthwise over the band.
        const int64_t ds = rows_crowd_l1(n_out * OW, mid) ? uncrowded_stride(n_out * OW) : n_out * OW;
        for (int64_t c = 0; c < mid; ++c) {
          const float* src = expand ? hb + c * hs : pb;
          if (!expand) fill_phase_rows(x + c * HW, b, pb, 0, b.rows_per_channel());  // x's rows, split
          float* dst = proj ? db + c * ds : y + (c * OH + o0) * OW;
          detail::DwChannel ch{src, toff, wb + c * ntap, ntap, bb ? bb[c] : 0.0f, dst, n_out, OW, Lc2};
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
    });
  }
  err.rethrow();
}

}  // namespace simd
}  // namespace ops
}  // namespace esm
