// esm fast paths: convolutions on the implicit-GEMM engine (gemm.h) and a
// direct depthwise kernel. All take the reference's detail::ConvGeom (2-d
// convs use depth 1) and contiguous float32 NC(D)HW data; the dispatcher
// (dispatch.h) validates shapes before calling them.
//
//   conv_pointwise    1x1(x1) kernels, stride 1, any padding: Y = W * X per
//                     image and group, B read straight from x (no copy); a
//                     padded border is act(bias).
//   conv_forward_gemm any forward conv (kernel, stride, padding, dilation,
//                     groups): x is copied once into a zero-padded,
//                     stride-phase-split buffer X[c][pd][ph][pw][d'][h'][w']
//                     (padded coordinate = d'*stride + pd, ...), so that each
//                     tap (ci, a, i, j) is one constant offset and output
//                     rows are contiguous runs: the GEMM needs no im2col.
//                     The copy is the size of the padded input, made in
//                     chunks of output slices/rows above 8 MiB.
//   conv_transpose_phase  transposed convs by sub-pixel decomposition: the
//                     outputs o = s*u + rho of each stride phase rho form a
//                     stride-1 correlation of the padded input with the taps
//                     k where (rho + pad - k*dil) is divisible by s, input
//                     offset e = (rho + pad - k*dil) / s. Each phase is one
//                     GEMM over (Cin/G * its taps); no col2im, no scatter-add,
//                     no intermediate larger than the padded input.
//   conv_depthwise2d  groups == Cin == Cout (2-d, any kernel/stride/
//                     dilation): per channel, a phase-split padded copy of
//                     the plane, then tiles of 2 rows x up to 5 vectors of
//                     SIMD FMAs along W, bias + activation fused (3x3 and
//                     5x5 kernels at stride 1 or 2: taps at compile-time
//                     offsets, so that rows share their input loads).
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/simd/conv_fast.h directly"
#endif

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <functional>
#include <vector>

namespace esm {
namespace ops {
namespace simd {

// Layout of a zero-padded, stride-phase-split copy of an input: per dim a
// left pad, a phase count s and an extent Lc per phase; a channel occupies
// plane = s0*s1*s2 * Lc0*Lc1*Lc2 floats, ordered [p0][p1][p2][l0][l1][l2],
// holding x[c, org0 + l0*s0 + p0 - padl0, org1 + l1*s1 + p1 - padl1, l2*s2 + p2 - padl2]
// (zero outside x).
struct PhaseBuffer {
  int64_t in[3] = {1, 1, 1};
  int64_t padl[3] = {0, 0, 0};
  int64_t s[3] = {1, 1, 1};
  int64_t Lc[3] = {1, 1, 1};
  int64_t org[3] = {0, 0, 0};  // padded coordinate of l = 0, p = 0 (a chunk's window; org[2] must be 0)
  int64_t plane() const { return s[0] * s[1] * s[2] * Lc[0] * Lc[1] * Lc[2]; }
  int64_t rows_per_channel() const { return s[0] * s[1] * s[2] * Lc[0] * Lc[1]; }
};

namespace detail {
// Short runs (a padded row is often 20..700 floats) copied and zeroed
// inline: a library call per row costs more than the copy.
// (The tails are one vector ending at n, overlapping the last whole one;
// the functions that inline these are ESM_NO_LIBCALL_LOOPS.)
ESM_ALWAYS_INLINE void copy_run(float* ESM_RESTRICT dst, const float* ESM_RESTRICT src, int64_t n) {
  if (n < kW) {
    vstore_first(dst, n, vload_first(src, n));
    return;
  }
  int64_t i = 0;
  for (; i + kW <= n; i += kW) vstore(dst + i, vload(src + i));
  if (i < n) vstore(dst + n - kW, vload(src + n - kW));
}
ESM_ALWAYS_INLINE void zero_run(float* dst, int64_t n) {
  const vf z = vzero();
  if (n < kW) {
    vstore_first(dst, n, z);
    return;
  }
  int64_t i = 0;
  for (; i + kW <= n; i += kW) vstore(dst + i, z);
  if (i < n) vstore(dst + n - kW, z);
}
// d0[l] = s[2l], d1[l] = s[2l + 1] for l < n: blocks of kW (the compiler
// turns a block into two loads and two permutes), the last block ending at n
// (overlapping the one before), so that no scalar remainder runs.
ESM_ALWAYS_INLINE void deinterleave_block(float* ESM_RESTRICT d0, float* ESM_RESTRICT d1,
                                          const float* ESM_RESTRICT s) {
  for (int q = 0; q < kW; ++q) {
    d0[q] = s[2 * q];
    d1[q] = s[2 * q + 1];
  }
}
ESM_ALWAYS_INLINE void deinterleave_run(float* ESM_RESTRICT d0, float* ESM_RESTRICT d1, const float* ESM_RESTRICT s,
                                        int64_t n) {
  if (n < kW) {
    for (int64_t l = 0; l < n; ++l) {
      d0[l] = s[2 * l];
      d1[l] = s[2 * l + 1];
    }
    return;
  }
  int64_t l = 0;
  for (; l + kW <= n; l += kW) deinterleave_block(d0 + l, d1 + l, s + 2 * l);
  if (l < n) deinterleave_block(d0 + n - kW, d1 + n - kW, s + 2 * (n - kW));
}
}  // namespace detail

// Rows per parallel fill task (fill_phase_rows's per-call set-up is a few
// divisions; a row is often a few hundred bytes).
constexpr int64_t kFillRowsPerItem = 8;

// Fills buffer rows [r0, r1) (a row = Lc[2] floats; rows of all channels
// numbered consecutively) from x [planes, in0, in1, in2].
ESM_NO_LIBCALL_LOOPS inline void fill_phase_rows(const float* x, const PhaseBuffer& b, float* buf, int64_t r0,
                                                 int64_t r1) {
  if (r0 >= r1) return;
  const int64_t L2 = b.Lc[2];
  // Row r = ((((c * s0 + p0) * s1 + p1) * s2 + p2) * Lc0 + l0) * Lc1 + l1,
  // decomposed once for r0 and then counted up (no divisions per row).
  int64_t t = r0;
  int64_t l1 = t % b.Lc[1];
  t /= b.Lc[1];
  int64_t l0 = t % b.Lc[0];
  t /= b.Lc[0];
  int64_t p2 = t % b.s[2];
  t /= b.s[2];
  int64_t p1 = t % b.s[1];
  t /= b.s[1];
  int64_t p0 = t % b.s[0];
  int64_t c = t / b.s[0];
  // Stride 2 along w: the p2 = 0 row also writes its p2 = 1 partner, so
  // that the source row is read once and the split vectorises.
  const bool pair = b.s[2] == 2;
  int64_t lohi_p2 = -1, lo = 0, hi = 0;
  for (int64_t r = r0; r < r1; ++r) {
    const int64_t cl1 = l1, cl0 = l0, cp2 = p2, cp1 = p1, cp0 = p0, cc = c;
    if (++l1 == b.Lc[1]) {
      l1 = 0;
      if (++l0 == b.Lc[0]) {
        l0 = 0;
        if (++p2 == b.s[2]) {
          p2 = 0;
          if (++p1 == b.s[1]) {
            p1 = 0;
            if (++p0 == b.s[0]) {
              p0 = 0;
              ++c;
            }
          }
        }
      }
    }
    if (pair && cp2 == 1) continue;
    float* dst = buf + r * L2;
    float* dst1 = dst + b.Lc[0] * b.Lc[1] * L2;  // the partner (pair only)
    const int64_t i0 = b.org[0] + cl0 * b.s[0] + cp0 - b.padl[0], i1 = b.org[1] + cl1 * b.s[1] + cp1 - b.padl[1];
    if (i0 < 0 || i0 >= b.in[0] || i1 < 0 || i1 >= b.in[1]) {
      detail::zero_run(dst, L2);
      if (pair) detail::zero_run(dst1, L2);
      continue;
    }
    const float* src = x + ((cc * b.in[0] + i0) * b.in[1] + i1) * b.in[2];
    if (pair) {
      const int64_t W = b.in[2], pl = b.padl[2];
      // interior: both 2l - pl and 2l + 1 - pl inside [0, W)
      int64_t plo = (pl + 1) / 2;
      int64_t phi = W - 2 + pl >= 0 ? (W - 2 + pl) / 2 + 1 : 0;
      plo = std::min(plo, L2);
      phi = std::max(plo, std::min(phi, L2));
      for (int64_t l = 0; l < plo; ++l) {
        const int64_t j = 2 * l - pl;
        dst[l] = j >= 0 && j < W ? src[j] : 0.0f;
        dst1[l] = j + 1 >= 0 && j + 1 < W ? src[j + 1] : 0.0f;
      }
      detail::deinterleave_run(dst + plo, dst1 + plo, src + (2 * plo - pl), phi - plo);
      // right border: the columns up to W, then zeros (a Winograd row's
      // padding up to a whole number of micro-kernel tiles is long)
      int64_t l = phi;
      for (; l < L2 && 2 * l - pl < W; ++l) {
        const int64_t j = 2 * l - pl;
        dst[l] = j >= 0 ? src[j] : 0.0f;
        dst1[l] = j + 1 >= 0 && j + 1 < W ? src[j + 1] : 0.0f;
      }
      if (l < L2) {
        detail::zero_run(dst + l, L2 - l);
        detail::zero_run(dst1 + l, L2 - l);
      }
      continue;
    }
    // valid l2: 0 <= l2*s2 + p2 - padl2 < in2 (computed again only when p2 changes)
    const int64_t off = cp2 - b.padl[2];
    if (cp2 != lohi_p2) {
      lohi_p2 = cp2;
      lo = off >= 0 ? 0 : ceil_div(-off, b.s[2]);
      hi = (b.in[2] - 1 - off) < 0 ? 0 : (b.in[2] - 1 - off) / b.s[2] + 1;
      lo = std::min(lo, L2);
      hi = std::max(lo, std::min(hi, L2));
    }
    if (lo > 0) detail::zero_run(dst, lo);
    if (b.s[2] == 1) {
      if (hi > lo) detail::copy_run(dst + lo, src + lo + off, hi - lo);
    } else {
      const int64_t s2 = b.s[2];
      for (int64_t l = lo; l < hi; ++l) dst[l] = src[l * s2 + off];
    }
    if (hi < L2) detail::zero_run(dst + hi, L2 - hi);
  }
}

// The parallel fill tasks of a buffer of `nfill` rows: fill_items of them,
// task i filling rows [i * kFillRowsPerItem, min(nfill, (i + 1) * kFillRowsPerItem)).
inline int64_t fill_items(int64_t nfill) { return ceil_div(nfill, kFillRowsPerItem); }
inline void fill_phase_item(const float* x, const PhaseBuffer& b, float* buf, int64_t nfill, int64_t i) {
  fill_phase_rows(x, b, buf, i * kFillRowsPerItem, std::min(nfill, (i + 1) * kFillRowsPerItem));
}

namespace detail {

inline Scratch& scratch_buffer() { return thread_scratch<ScratchUse::ConvInput>(); }
inline Scratch& scratch_weights() { return thread_scratch<ScratchUse::ConvWeights>(); }

// Floats of a GEMM's input buffer: `planes` phase-split planes of layout b,
// then a slack past them that a q tile's kNR-wide loads at a row end read.
inline int64_t gemm_buffer_floats(const PhaseBuffer& b, int64_t planes) {
  return planes * b.plane() + kNR + b.Lc[2] + 64;
}
// This thread's input buffer (scratch_buffer) for that, its slack zeroed.
inline float* gemm_buffer(const PhaseBuffer& b, int64_t planes) {
  const int64_t used = planes * b.plane(), n = gemm_buffer_floats(b, planes);
  float* buf = scratch_buffer().get(static_cast<std::size_t>(n));
  std::memset(buf + used, 0, sizeof(float) * static_cast<std::size_t>(n - used));
  return buf;
}

// Whether a conv called now runs on one thread: one thread in all, or
// inside a parallel region (a paired run's branch), where nested regions
// are inactive.
inline bool on_one_thread() { return num_threads() <= 1 || in_parallel(); }

}  // namespace detail

template <typename RowFn>
inline void conv_pointwise_copied(RowFn&& row, const float* w, const float* bias, float* y, int64_t cin,
                                  int64_t cout, int64_t P, Activation act);

// The border of one output plane [out0, out1, out2] of a padded 1x1 conv:
// every position outside the input's window [pad, pad + in) per dim, where
// the kernel sees only zeros, is set to v (= act(bias)).
inline void fill_pointwise_border(float* yp, const int64_t out[3], const int64_t pad[3], const int64_t in[3],
                                  float v) {
  for (int64_t od = 0; od < out[0]; ++od)
    for (int64_t oh = 0; oh < out[1]; ++oh) {
      float* yr = yp + (od * out[1] + oh) * out[2];
      const bool inside = od >= pad[0] && od < pad[0] + in[0] && oh >= pad[1] && oh < pad[1] + in[1];
      if (!inside) {
        std::fill(yr, yr + out[2], v);
      } else {
        std::fill(yr, yr + pad[2], v);
        std::fill(yr + pad[2] + in[2], yr + out[2], v);
      }
    }
}

// 1x1(x1) kernel, stride 1: a plain GEMM per image and group on x as it is
// (no copy). With padding (ESM's dm*.3: 1x1 pad 1) the GEMM writes the
// interior and the border, where the kernel only sees zeros, is act(bias).
// On one thread (one in all, or a paired run's branch), for one image, one
// group, no padding and channel planes whose rows would crowd the L1
// (rows_crowd_l1: planes a multiple of 4 KiB, as 192x624), x is copied in
// chunks with a longer channel stride instead (conv_pointwise_copied),
// unless copy_crowded is false (the bits are the same either way). Measured
// on a Zen 3 (same-process A/B, same output buffer, min of 20): 0.60-0.91
// of the in-place time on one thread (16->64, 16->96, 32->32, 96->32 at
// 192x624; 16->16 at 384x1248), but 1.0-1.3x on two threads, which
// therefore stay in place.
inline void conv_pointwise(const float* x, const float* w, const float* bias, float* y,
                           const ::esm::ops::detail::ConvGeom& g, Activation act, bool copy_crowded = true) {
  const int64_t G = g.groups, cin_g = g.cin / G, cout_g = g.cout / G;
  const int64_t P = g.in[0] * g.in[1] * g.in[2];
  const int64_t K = cin_g;
  const bool padded = g.pad[0] > 0 || g.pad[1] > 0 || g.pad[2] > 0;
  if (copy_crowded && detail::on_one_thread() && !padded && g.n == 1 && G == 1 && rows_crowd_l1(P, K)) {
    conv_pointwise_copied([&](int64_t k) { return x + k * P; }, w, bias, y, g.cin, g.cout, P, act);
    return;
  }
  const int64_t gstride = packed_weights_size(cout_g, K), panels = ceil_div(cout_g, kMR);
  float* Ap = detail::scratch_weights().get(static_cast<std::size_t>(G * gstride));
  GemmConv& c = GemmConv::workspace(0);  // this thread's, reused: no allocation in steady state
  c.N = g.n, c.G = G, c.cout_g = cout_g;
  c.X = x;
  c.x_len = g.n * g.cin * P;
  c.x_block = cin_g * P;
  c.Y = y;
  c.bias = bias;
  c.act = act;
  GemmPhase& ph = c.add_phase();
  ph.set_row_stride(K, P);
  ph.A = Ap;
  ph.a_group_stride = gstride;
  if (!padded) {  // one flat run of P positions
    c.slice = P, c.row = P;
    c.OD = 1, c.OH = 1, c.OW = P;
    ph.UD = 1, ph.UH = 1, ph.UW = P;
  } else {  // input grid, placed at offset pad in the output
    c.slice = g.in[1] * g.in[2], c.row = g.in[2];
    c.OD = g.out[0], c.OH = g.out[1], c.OW = g.out[2];
    ph.UD = g.in[0], ph.UH = g.in[1], ph.UW = g.in[2];
    ph.rd = g.pad[0], ph.rh = g.pad[1], ph.rw = g.pad[2];
  }
  const int64_t nborder = padded ? g.n * g.cout : 0;
  const int64_t OD = g.out[0], OH = g.out[1], OW = g.out[2];
  run_gemm_conv(c, G * panels + nborder, [&](int64_t i) {
    if (i < G * panels) {
      const int64_t gg = i / panels;
      pack_panel(Ap + gg * gstride, cout_g, K, i % panels,
                 [&](int64_t m, int64_t k) { return w[(gg * cout_g + m) * K + k]; });
      return;
    }
    // Border of output plane (n, co): act(bias).
    i -= G * panels;
    const int64_t co = i % g.cout;
    fill_pointwise_border(y + i * OD * OH * OW, g.out, g.pad, g.in, apply_activation(act, bias ? bias[co] : 0.0f));
  });
}

// 1x1 conv, stride 1, no padding, one image, one group, on K input rows
// that need not form one tensor: row k (P floats, channel k) starts at
// rows[k] (ops/conv_cat.h: the channels of a concatenation left in its
// parts). y [cout, P] = act(W [cout, K] * X + bias). Every output is the
// same sum in the same order as conv_pointwise on the rows copied into one
// tensor, so the bits are the same. In place, the GEMM addresses row k as
// base + koff[k], koff its distance from the lowest row start (rows of
// separate tensors, in the one flat address space of every target esm
// builds for); a tile reaching past P is packed (GemmConv::row_len), so no
// row is read past its end.
inline void conv_pointwise_rows(const float* const* rows, int64_t K, const float* w, const float* bias, float* y,
                                int64_t cout, int64_t P, Activation act) {
  if (K <= 0 || P <= 0 || cout <= 0) return;
  if (detail::on_one_thread() && rows_crowd_l1(P, K)) {  // as conv_pointwise
    conv_pointwise_copied([&](int64_t k) { return rows[k]; }, w, bias, y, K, cout, P, act);
    return;
  }
  const float* base = rows[0];
  for (int64_t k = 1; k < K; ++k) base = std::min(base, rows[k], std::less<const float*>());
  const std::uintptr_t base_addr = reinterpret_cast<std::uintptr_t>(base);
  const int64_t panels = ceil_div(cout, kMR);
  float* Ap = detail::scratch_weights().get(static_cast<std::size_t>(packed_weights_size(cout, K)));
  GemmConv& c = GemmConv::workspace(0);  // this thread's, reused: no allocation in steady state
  setup_flat_gemm(c, Ap, cout, K, base, 0, 0, P, bias, act, y, P, 0);
  c.row_len = P;
  GemmPhase& ph = c.phases[0];
  for (int64_t k = 0; k < K; ++k)
    ph.koff[static_cast<std::size_t>(k)] =
        static_cast<int64_t>((reinterpret_cast<std::uintptr_t>(rows[k]) - base_addr) / sizeof(float));
  run_gemm_conv(c, panels, [&](int64_t p) {
    pack_panel(Ap, cout, K, p, [&](int64_t m, int64_t k) { return w[m * K + k]; });
  });
}

// The phase-split copy is made for at most this many floats at a time
// (8 MiB): larger problems (L's cost-volume convs: 46 MB inputs, S's
// full-resolution ESM convs: 15 MB) are run in chunks of output slices
// (3-d: depth, 2-d: rows), each with the input window it needs, so the
// scratch memory (kept per thread) stays small next to the activations.
constexpr int64_t kMaxPhaseBufferFloats = int64_t(2) << 20;

// A 2-d conv that runs on one thread (one thread in all, or one branch of a
// paired run, model/esmstereo.h) copies its input in chunks of at most
// 1 MiB instead: it reads each chunk right after copying it, so the copy is
// still in L2. Measured (2-core AMD EPYC, one thread, min of 30 interleaved
// runs): 3-8% faster on the S/M/L convs at 1/1 and 1/2 of KITTI size, the
// same bits (every output's sum is formed in the same order). A team shares
// a chunk where a 2-d conv has fewer than two such chunks per thread, and
// always for 3-d convs and for grouped convs with one output channel per
// group (then the chunk is large: one parallel region with a barrier after
// its copy; 2 MiB shared chunks had measured up to 13% slower on two
// threads than 8 MiB ones); otherwise each thread takes whole 1 MiB chunks
// (kConvTeamChunks). 3-d convs keep the large chunks (smaller ones re-read
// more of their KD-deep input windows: 1.2-1.56x slower at 2 MiB,
// bench/RESULTS.md).
constexpr int64_t kMaxPhaseBufferFloatsOneThread = int64_t(1) << 18;

// On a team, a 2-d conv (one group, or more than one output channel per
// group) with at least two such chunks per thread hands each thread whole
// chunks instead (conv_forward_gemm, dynamic schedule): copy and GEMM of a
// chunk on one core, no barrier between them. False: the team shares each
// large chunk's copy and then its GEMM.
// Same-process A/B on the 2-core Zen 3, two threads, min of 10 alternating
// calls with the caches flushed before each (as in the network, where an
// input comes from an earlier layer): per-thread / shared 0.72-0.88 for the
// stems (3->16, 3->32 s2 @384x1248; 16->24 s2 @192x624), 16->16 and 8->16
// at 384x1248 and 48->16 at 192x624; 0.95-1.07 (no change) for the rest.
// Convs with one output channel (conv_one_output_channel: the refinements'
// 8->1 and 16->1 tails at full and half resolution) likewise run a chunk per
// thread: 0.45-0.70 flushed, 0.94-1.06 warm.
// Inside S (profiled, unpaired, 10 alternating rounds): stems 0.85-0.89,
// convolution time 0.966 against 0.979 for a control that changed nothing.
constexpr bool kConvTeamChunks = true;

// The dimension a conv's phase-split copy is chunked along: depth (0) for a
// 3-d conv with more than one output slice, rows (1) otherwise (2-d convs).
inline int phase_chunk_dim(const ::esm::ops::detail::ConvGeom& g) { return g.out[0] > 1 ? 0 : 1; }

inline int64_t phase_buffer_cap(const ::esm::ops::detail::ConvGeom& g, int64_t max_buffer_floats) {
  const bool two_d = phase_chunk_dim(g) == 1;
  return two_d && detail::on_one_thread() ? std::min(max_buffer_floats, kMaxPhaseBufferFloatsOneThread)
                                          : max_buffer_floats;
}

// conv_pointwise on x [1, cin, P] with crowded planes, channel k's P floats
// at row(k): chunks of q positions (at most kMaxPhaseBufferFloatsOneThread
// floats of copy, so that a chunk is still in L2 when the GEMM reads it),
// each copied with an uncrowded channel stride in the GEMM's prep loop and
// then multiplied. Every output is the same sum in the same order as in
// place. Correct on any thread count.
template <typename RowFn>
inline void conv_pointwise_copied(RowFn&& row, const float* w, const float* bias, float* y, int64_t cin,
                                  int64_t cout, int64_t P, Activation act) {
  const int64_t K = cin, panels = ceil_div(cout, kMR);
  const int64_t cap = kMaxPhaseBufferFloatsOneThread;
  const int64_t Q = std::min(P, std::max<int64_t>(kNR, cap / K / kNR * kNR));  // positions per chunk
  const int64_t Qs = uncrowded_stride(Q);
  float* Ap = detail::scratch_weights().get(static_cast<std::size_t>(packed_weights_size(cout, K)));
  float* buf = detail::scratch_buffer().get(static_cast<std::size_t>(K * Qs));
  for (int64_t q0 = 0; q0 < P; q0 += Q) {
    const int64_t nq = std::min(Q, P - q0);
    GemmConv& c = GemmConv::workspace(0);  // this thread's, reused
    setup_flat_gemm(c, Ap, cout, K, buf, K * Qs, Qs, nq, bias, act, y, P, q0);
    const int64_t npack = q0 == 0 ? panels : 0;
    run_gemm_conv(c, K + npack, [&](int64_t i) {
      if (i < K) {
        std::memcpy(buf + i * Qs, row(i) + q0, sizeof(float) * static_cast<std::size_t>(nq));
        zero_tile_tails(buf + i * Qs, 1, Qs, nq);
        return;
      }
      pack_panel(Ap, cout, K, i - K, [&](int64_t m, int64_t k) { return w[m * K + k]; });
    });
  }
}

// How a forward conv's phase-split input copy is chunked: along depth for
// 3-d convs (cd = 0), along rows for 2-d ones (cd = 1), in equal chunks of
// `chunk` output slices/rows so that a chunk's copy of `planes` channels
// stays under max_buffer_floats.
struct PhaseChunks {
  int cd = 1;
  int64_t reach = 1;       // phase rows beyond a chunk's outputs
  int64_t rows_total = 0;  // outputs along cd
  int64_t chunk = 0;
};
inline PhaseChunks plan_phase_chunks(const ::esm::ops::detail::ConvGeom& g, int64_t planes,
                                     int64_t max_buffer_floats) {
  PhaseChunks pc;
  pc.cd = phase_chunk_dim(g);
  const int cd = pc.cd;
  pc.reach = ((g.k[cd] - 1) * g.dil[cd]) / g.stride[cd] + 1;
  int64_t per_row = planes * g.stride[0] * g.stride[1] * g.stride[2];  // floats per buffer row along cd
  for (int d = 0; d < 3; ++d)
    if (d != cd) per_row *= ceil_div(g.in[d] + 2 * g.pad[d], g.stride[d]);
  pc.rows_total = g.out[cd];
  int64_t chunk = std::max<int64_t>(1, max_buffer_floats / std::max<int64_t>(1, per_row) - pc.reach);
  chunk = std::min(chunk, pc.rows_total);
  pc.chunk = ceil_div(pc.rows_total, ceil_div(pc.rows_total, chunk));  // equal chunks
  return pc;
}

// The phase buffer of the whole input of a conv.
inline PhaseBuffer whole_phase_buffer(const ::esm::ops::detail::ConvGeom& g) {
  PhaseBuffer b;
  for (int d = 0; d < 3; ++d) {
    b.in[d] = g.in[d];
    b.padl[d] = g.pad[d];
    b.s[d] = g.stride[d];
    b.Lc[d] = ceil_div(g.in[d] + 2 * g.pad[d], g.stride[d]);
  }
  return b;
}

// The phase buffer of the chunk whose outputs along pc.cd are [o0, o0 + n_out).
inline PhaseBuffer phase_buffer_for(const ::esm::ops::detail::ConvGeom& g, const PhaseChunks& pc, int64_t o0,
                                    int64_t n_out) {
  PhaseBuffer b = whole_phase_buffer(g);
  if (pc.chunk < pc.rows_total) {
    b.org[pc.cd] = o0 * g.stride[pc.cd];
    b.Lc[pc.cd] = std::min(n_out + pc.reach, b.Lc[pc.cd] - o0);
  }
  return b;
}

// Offset of kernel tap (a, i, j) inside one channel of phase buffer b:
// out[(a * k1 + i) * k2 + j], k and dil per dim (d, h, w).
inline void phase_tap_offsets(const int64_t (&k)[3], const int64_t (&dil)[3], const PhaseBuffer& b, int64_t* out) {
  for (int64_t a = 0; a < k[0]; ++a)
    for (int64_t i = 0; i < k[1]; ++i)
      for (int64_t j = 0; j < k[2]; ++j) {
        const int64_t ta = a * dil[0], ti = i * dil[1], tj = j * dil[2];
        const int64_t pa = ta % b.s[0], pi = ti % b.s[1], pj = tj % b.s[2];
        const int64_t oa = ta / b.s[0], oi = ti / b.s[1], oj = tj / b.s[2];
        out[(a * k[1] + i) * k[2] + j] =
            (((pa * b.s[1] + pi) * b.s[2] + pj) * b.Lc[0] + oa) * b.Lc[1] * b.Lc[2] + oi * b.Lc[2] + oj;
      }
}

// Any forward convolution, on the phase-split padded copy of x.
// Offsets of every (channel, tap) of the phase buffer b, k = ci * KK + t
// (the GEMM's reduction order): channel ci is ci * plane further than 0.
inline void channel_tap_offsets(const ::esm::ops::detail::ConvGeom& g, const PhaseBuffer& b, int64_t cin,
                                int64_t* off) {
  const int64_t KK = g.k[0] * g.k[1] * g.k[2], plane = b.plane();
  phase_tap_offsets(g.k, g.dil, b, off);
  for (int64_t ci = 1; ci < cin; ++ci)
    for (int64_t t = 0; t < KK; ++t) off[ci * KK + t] = ci * plane + off[t];
}

// The outputs a phase-split chunk computes: [o0, o0 + n_out) along pc.cd
// (3-d: depth slices, 2-d: rows), the whole extent along the other dims.
struct ChunkGrid {
  int64_t UD = 1, UH = 1, UW = 1;  // output grid of the chunk
  int64_t rd = 0, rh = 0;          // its first depth slice / row
};
inline ChunkGrid chunk_grid(const ::esm::ops::detail::ConvGeom& g, int cd, int64_t o0, int64_t n_out) {
  ChunkGrid c;
  c.UD = cd == 0 ? n_out : g.out[0], c.UH = cd == 0 ? g.out[1] : n_out, c.UW = g.out[2];
  c.rd = cd == 0 ? o0 : 0, c.rh = cd == 0 ? 0 : o0;
  return c;
}

namespace detail {
// One output channel: the depthwise kernel's tap loop (defined below, after DwChannel).
// Its tap offsets live in this thread's vector, kept between calls (no
// allocation in steady state).
inline std::vector<int64_t>& one_output_channel_taps() {
  thread_local std::vector<int64_t> taps;
  return taps;
}
inline void conv_one_output_channel(const float* x, const float* w, const float* bias, float* y,
                                    const ::esm::ops::detail::ConvGeom& g, Activation act, const PhaseBuffer& b,
                                    float* buf, int64_t nfill, const PhaseChunks& pc, int64_t o0, int64_t n_out);
}  // namespace detail

namespace detail {
// Sets `c` (a cleared workspace) up for the chunk [o0, o0 + n_out) along cd
// of a forward conv, its input in phase buffer `buf` (layout b, x_len floats
// readable) and its packed weights at Ap (gstride floats per group).
inline void setup_phase_gemm(GemmConv& c, const ::esm::ops::detail::ConvGeom& g, const PhaseBuffer& b, int cd,
                             int64_t o0, int64_t n_out, const float* buf, int64_t x_len, const float* Ap,
                             int64_t gstride, const float* bias, Activation act, float* y) {
  const int64_t cin_g = g.cin / g.groups, K = cin_g * g.k[0] * g.k[1] * g.k[2];
  c.N = g.n, c.G = g.groups, c.cout_g = g.cout / g.groups;
  c.X = buf;
  c.x_len = x_len;
  c.x_block = cin_g * b.plane();
  c.slice = b.Lc[1] * b.Lc[2];
  c.row = b.Lc[2];
  c.Y = y;
  c.OD = g.out[0], c.OH = g.out[1], c.OW = g.out[2];
  c.bias = bias;
  c.act = act;
  GemmPhase& ph = c.add_phase();
  ph.K = K;
  ph.koff.resize(static_cast<std::size_t>(K));
  channel_tap_offsets(g, b, cin_g, ph.koff.data());
  ph.A = Ap;
  ph.a_group_stride = gstride;
  const ChunkGrid cg = chunk_grid(g, cd, o0, n_out);
  ph.UD = cg.UD, ph.UH = cg.UH, ph.UW = cg.UW;
  ph.rd = cg.rd, ph.rh = cg.rh;
}
}  // namespace detail

inline void conv_forward_gemm(const float* x, const float* w, const float* bias, float* y,
                              const ::esm::ops::detail::ConvGeom& g, Activation act,
                              int64_t max_buffer_floats = kMaxPhaseBufferFloats,
                              bool team_chunks = kConvTeamChunks) {
  const int64_t G = g.groups, cin_g = g.cin / G, cout_g = g.cout / G;
  const int64_t KK = g.k[0] * g.k[1] * g.k[2], K = cin_g * KK;
  const int64_t planes = g.n * g.cin;
  const int64_t gstride = packed_weights_size(cout_g, K), panels = ceil_div(cout_g, kMR);
  float* Ap = detail::scratch_weights().get(static_cast<std::size_t>(G * gstride));
  // A team on a 2-d conv with at least two 1 MiB chunks per thread: each
  // thread takes whole chunks of output rows (dynamic), copies its chunk's
  // input window and runs the GEMM on it alone, so the copy is still in its
  // core's L2 when read and no barrier separates copy and GEMM (see
  // kConvTeamChunks).
  if (team_chunks && phase_chunk_dim(g) == 1 && (cout_g > 1 || G == 1) && !detail::on_one_thread()) {
    const PhaseChunks pc = plan_phase_chunks(g, planes, std::min(max_buffer_floats, kMaxPhaseBufferFloatsOneThread));
    const int64_t nchunks = ceil_div(pc.rows_total, pc.chunk);
    if (nchunks >= 2 * int64_t(num_threads())) {
      for (int64_t i = 0; i < G * panels; ++i)
        pack_panel(Ap + (i / panels) * gstride, cout_g, K, i % panels,
                   [&](int64_t m, int64_t k) { return w[((i / panels) * cout_g + m) * K + k]; });
      RegionError err;  // a throw (out of memory) must not leave the region
#if defined(_OPENMP)
#pragma omp parallel
#endif
      {
        // Every thread sizes its storage for a full chunk (the first, the
        // largest): its input buffer, its tap offsets or GEMM workspace and
        // schedule, whichever chunks the dynamic schedule gives it, so that
        // a repeated call grows none of them on any thread.
        err.run([&] {
          const PhaseBuffer b0 = phase_buffer_for(g, pc, 0, pc.chunk);
          const int64_t len0 = detail::gemm_buffer_floats(b0, planes);
          float* buf0 = detail::scratch_buffer().get(static_cast<std::size_t>(len0));
          if (cout_g == 1) {
            detail::one_output_channel_taps().reserve(static_cast<std::size_t>(K));
            return;
          }
          GemmConv& c0 = GemmConv::workspace(1);
          detail::setup_phase_gemm(c0, g, b0, pc.cd, 0, pc.chunk, buf0, len0, Ap, gstride, bias, act, y);
          reserve_gemm_conv(c0);
        });
#if defined(_OPENMP)
#pragma omp for schedule(dynamic, 1) nowait  // the region's end is the barrier
#endif
        for (int64_t ci = 0; ci < nchunks; ++ci) {
          err.run([&] {
            const int64_t o0 = ci * pc.chunk, n_out = std::min(pc.chunk, pc.rows_total - o0);
            const PhaseBuffer b = phase_buffer_for(g, pc, o0, n_out);
            float* buf = detail::gemm_buffer(b, planes);
            if (cout_g == 1) {  // fills the chunk and runs it on this thread (inside the region)
              detail::conv_one_output_channel(x, w, bias, y, g, act, b, buf, planes * b.rows_per_channel(), pc, o0,
                                              n_out);
              return;
            }
            fill_phase_rows(x, b, buf, 0, planes * b.rows_per_channel());
            GemmConv& c = GemmConv::workspace(1);  // this thread's
            detail::setup_phase_gemm(c, g, b, pc.cd, o0, n_out, buf, detail::gemm_buffer_floats(b, planes), Ap,
                                     gstride, bias, act, y);
            run_gemm_conv(c);  // inside the region: on this thread
          });
        }
      }
      err.rethrow();
      return;
    }
  }
  const PhaseChunks pc = plan_phase_chunks(g, planes, phase_buffer_cap(g, max_buffer_floats));
  const int cd = pc.cd;
  const int64_t rows_total = pc.rows_total, chunk = pc.chunk;
  for (int64_t o0 = 0; o0 < rows_total; o0 += chunk) {
    const int64_t n_out = std::min(chunk, rows_total - o0);
    const PhaseBuffer b = phase_buffer_for(g, pc, o0, n_out);
    float* buf = detail::gemm_buffer(b, planes);
    const int64_t nfill = planes * b.rows_per_channel();
    if (cout_g == 1 && G == 1) {
      detail::conv_one_output_channel(x, w, bias, y, g, act, b, buf, nfill, pc, o0, n_out);
      continue;
    }
    GemmConv& c = GemmConv::workspace(1);  // this thread's, reused: no allocation in steady state
    detail::setup_phase_gemm(c, g, b, cd, o0, n_out, buf, detail::gemm_buffer_floats(b, planes), Ap, gstride, bias,
                             act, y);
    // Prep (in the GEMM's parallel region): buffer rows, then (first chunk) weight panels.
    const int64_t npack = o0 == 0 ? G * panels : 0;
    const int64_t nfill_items = fill_items(nfill);
    run_gemm_conv(c, nfill_items + npack, [&](int64_t i) {
      if (i < nfill_items) {
        fill_phase_item(x, b, buf, nfill, i);
        return;
      }
      i -= nfill_items;
      const int64_t gg = i / panels;
      pack_panel(Ap + gg * gstride, cout_g, K, i % panels,
                 [&](int64_t m, int64_t k) { return w[(gg * cout_g + m) * K + k]; });
    });
  }
}

// Transposed convolution by stride-phase decomposition.
// w: [Cin, Cout/G, k0, k1, k2].
inline void conv_transpose_phase(const float* x, const float* w, const float* bias, float* y,
                                 const ::esm::ops::detail::ConvGeom& g, Activation act) {
  const int64_t G = g.groups, cin_g = g.cin / G, cout_g = g.cout / G;
  const int64_t KK = g.k[0] * g.k[1] * g.k[2];
  struct Tap {
    int64_t k, e;
  };
  // taps[d][rho], U[d][rho]: this thread's, kept between calls (no allocation
  // in steady state), named through references (the prep lambda runs on the
  // parallel region's threads).
  thread_local std::vector<std::vector<Tap>> tl_taps[3];
  thread_local std::vector<int64_t> tl_U[3];
  std::vector<std::vector<Tap>>* taps = tl_taps;
  std::vector<int64_t>* U = tl_U;
  int64_t PL[3] = {0, 0, 0}, PR[3] = {0, 0, 0};
  for (int d = 0; d < 3; ++d) {
    const int64_t s = g.stride[d], p = g.pad[d], dl = g.dil[d], in = g.in[d], out = g.out[d];
    if (taps[d].size() < static_cast<std::size_t>(s)) taps[d].resize(static_cast<std::size_t>(s));
    for (auto& t : taps[d]) t.clear();
    U[d].assign(static_cast<std::size_t>(s), 0);
    for (int64_t rho = 0; rho < s; ++rho) {
      const int64_t u = rho < out ? ceil_div(out - rho, s) : 0;
      U[d][static_cast<std::size_t>(rho)] = u;
      if (u == 0) continue;
      for (int64_t k = 0; k < g.k[d]; ++k) {
        const int64_t q = rho + p - k * dl;
        if (q % s != 0) continue;
        const int64_t e = q / s;  // input index = u + e
        if (e > in - 1 || e + u - 1 < 0) continue;  // never inside x
        taps[d][static_cast<std::size_t>(rho)].push_back(Tap{k, e});
        PL[d] = std::max(PL[d], -e);
        PR[d] = std::max(PR[d], e + u - 1 - (in - 1));
      }
    }
  }
  PhaseBuffer b;
  for (int d = 0; d < 3; ++d) {
    b.in[d] = g.in[d];
    b.padl[d] = PL[d];
    b.s[d] = 1;
    b.Lc[d] = PL[d] + g.in[d] + PR[d];
  }
  const int64_t plane = b.plane();
  const int64_t planes = g.n * g.cin;
  float* buf = detail::gemm_buffer(b, planes);

  GemmConv& c = GemmConv::workspace(2);  // this thread's, reused: no allocation in steady state
  c.N = g.n, c.G = G, c.cout_g = cout_g;
  c.X = buf;
  c.x_len = detail::gemm_buffer_floats(b, planes);
  c.x_block = cin_g * plane;
  c.slice = b.Lc[1] * b.Lc[2];
  c.row = b.Lc[2];
  c.Y = y;
  c.OD = g.out[0], c.OH = g.out[1], c.OW = g.out[2];
  c.sd = g.stride[0], c.sh = g.stride[1], c.sw = g.stride[2];
  c.bias = bias;
  c.act = act;
  // Phases and their packed weights.
  int64_t total_pack = 0;
  for (int64_t r0 = 0; r0 < g.stride[0]; ++r0)
    for (int64_t r1 = 0; r1 < g.stride[1]; ++r1)
      for (int64_t r2 = 0; r2 < g.stride[2]; ++r2) {
        const int64_t T = int64_t(taps[0][static_cast<std::size_t>(r0)].size()) *
                          int64_t(taps[1][static_cast<std::size_t>(r1)].size()) *
                          int64_t(taps[2][static_cast<std::size_t>(r2)].size());
        total_pack += G * packed_weights_size(cout_g, cin_g * T);
      }
  float* Ap = detail::scratch_weights().get(static_cast<std::size_t>(std::max<int64_t>(total_pack, 1)));
  int64_t pack_off = 0;
  struct PackItem {
    float* dst;  // the group's packed weights
    int64_t K, T, g, panel;
    const int64_t* widx;
  };
  thread_local std::vector<PackItem> tl_items;
  thread_local std::vector<std::vector<int64_t>> tl_widx;  // per phase: weight tap of each phase tap
  std::vector<PackItem>& items = tl_items;
  std::vector<std::vector<int64_t>>& widx_all = tl_widx;
  items.clear();
  const std::size_t nph = static_cast<std::size_t>(g.stride[0] * g.stride[1] * g.stride[2]);
  if (widx_all.size() < nph) widx_all.resize(nph);  // sized before any pointer into it is taken
  std::size_t phase_index = 0;
  for (int64_t r0 = 0; r0 < g.stride[0]; ++r0)
    for (int64_t r1 = 0; r1 < g.stride[1]; ++r1)
      for (int64_t r2 = 0; r2 < g.stride[2]; ++r2) {
        const auto& t0 = taps[0][static_cast<std::size_t>(r0)];
        const auto& t1 = taps[1][static_cast<std::size_t>(r1)];
        const auto& t2 = taps[2][static_cast<std::size_t>(r2)];
        const int64_t UD = U[0][static_cast<std::size_t>(r0)];
        const int64_t UH = U[1][static_cast<std::size_t>(r1)];
        const int64_t UW = U[2][static_cast<std::size_t>(r2)];
        const int64_t n0 = int64_t(t0.size()), n1 = int64_t(t1.size()), n2 = int64_t(t2.size());
        const int64_t T = n0 * n1 * n2, K = cin_g * T;
        const int64_t a_group_stride = packed_weights_size(cout_g, K);
        std::vector<int64_t>& widx = widx_all[phase_index++];
        widx.resize(static_cast<std::size_t>(T));
        if (UD > 0 && UH > 0 && UW > 0) {
          GemmPhase& ph = c.add_phase();
          ph.UD = UD, ph.UH = UH, ph.UW = UW;
          ph.rd = r0, ph.rh = r1, ph.rw = r2;
          ph.K = K;
          ph.koff.resize(static_cast<std::size_t>(K));
          for (int64_t a = 0; a < n0; ++a)
            for (int64_t i = 0; i < n1; ++i)
              for (int64_t j = 0; j < n2; ++j) {
                const int64_t t = (a * n1 + i) * n2 + j;
                const Tap& A0 = t0[static_cast<std::size_t>(a)];
                const Tap& A1 = t1[static_cast<std::size_t>(i)];
                const Tap& A2 = t2[static_cast<std::size_t>(j)];
                widx[static_cast<std::size_t>(t)] = (A0.k * g.k[1] + A1.k) * g.k[2] + A2.k;
                const int64_t base = ((A0.e + PL[0]) * b.Lc[1] + (A1.e + PL[1])) * b.Lc[2] + (A2.e + PL[2]);
                for (int64_t ci = 0; ci < cin_g; ++ci) ph.koff[static_cast<std::size_t>(ci * T + t)] = ci * plane + base;
              }
          ph.A = Ap + pack_off;
          ph.a_group_stride = a_group_stride;
          if (K > 0)
            for (int64_t gg = 0; gg < G; ++gg)
              for (int64_t p = 0; p < ceil_div(cout_g, kMR); ++p)
                items.push_back(PackItem{Ap + pack_off + gg * a_group_stride, K, T, gg, p, widx.data()});
        }
        pack_off += G * a_group_stride;
      }
  const int64_t nfill = planes * b.rows_per_channel();
  const int64_t nfill_items = fill_items(nfill);
  run_gemm_conv(c, nfill_items + static_cast<int64_t>(items.size()), [&](int64_t i) {
    if (i < nfill_items) {
      fill_phase_item(x, b, buf, nfill, i);
      return;
    }
    // pack_panel's layout, A[m][ci * T + t] = w[g*cin_g + ci][m][widx[t]],
    // walked in (ci, t) order: no division per element, and each (ci, panel)
    // reads one run of kMR * KK weights.
    const PackItem& it = items[static_cast<std::size_t>(i - nfill_items)];
    float* o = it.dst + it.panel * it.K * kMR;
    for (int64_t ci = 0; ci < cin_g; ++ci) {
      const float* wc = w + (it.g * cin_g + ci) * cout_g * KK;
      for (int64_t t = 0; t < it.T; ++t, o += kMR)
        for (int r = 0; r < kMR; ++r) {
          const int64_t m = it.panel * kMR + r;
          o[r] = m < cout_g ? wc[m * KK + it.widx[t]] : 0.0f;
        }
    }
  });
}

namespace detail {

template <Activation A>
ESM_ALWAYS_INLINE void dw_store(float* y, int64_t n, const vf& v) {
  if (n >= kW)
    vstore(y, act_v<A>(v));
  else
    vstore_first(y, n, act_v<A>(v));
}

// act(a) into R rows of y (ldy apart), NV vectors each, the last vector's first nlast lanes.
template <Activation A, int R, int NV>
ESM_ALWAYS_INLINE void dw_store_tile(const vf (&a)[R][NV], float* y, int64_t ldy, int64_t nlast) {
  for (int r = 0; r < R; ++r) {
    for (int v = 0; v + 1 < NV; ++v) vstore(y + r * ldy + v * kW, act_v<A>(a[r][v]));
    dw_store<A>(y + r * ldy + (NV - 1) * kW, nlast, a[r][NV - 1]);
  }
}

// R output rows x NV vectors of one channel: R * NV accumulators, so that
// enough FMAs are independent to fill both FMA pipes (4 accumulators left
// them half idle on the FMA latency). Every output is still bias + the taps
// in order, one FMA each: the same bits for any R and NV. The last vector of
// each row stores its first `nlast` lanes.
template <Activation A, int R, int NV>
ESM_HOT_INLINE void dw_tile(const float* base, int64_t row, const int64_t* toff, const float* wt, int64_t ntap,
                            const vf& bias, float* y, int64_t ldy, int64_t nlast) {
  vf a[R][NV];
  for (int r = 0; r < R; ++r)
    for (int v = 0; v < NV; ++v) a[r][v] = bias;
  for (int64_t t = 0; t < ntap; ++t) {
    const vf wv = vset(wt[t]);
    const float* p = base + toff[t];
    for (int r = 0; r < R; ++r)
      for (int v = 0; v < NV; ++v) a[r][v] = vfma(wv, vload(p + r * row + v * kW), a[r][v]);
  }
  dw_store_tile<A, R, NV>(a, y, ldy, nlast);
}

template <Activation A, int R>
ESM_ALWAYS_INLINE void dw_tile_nv(int64_t nv, const float* base, int64_t row, const int64_t* toff, const float* wt,
                                  int64_t ntap, const vf& bias, float* y, int64_t ldy, int64_t nlast) {
  switch (nv) {
    case 1: dw_tile<A, R, 1>(base, row, toff, wt, ntap, bias, y, ldy, nlast); break;
    case 2: dw_tile<A, R, 2>(base, row, toff, wt, ntap, bias, y, ldy, nlast); break;
    case 3: dw_tile<A, R, 3>(base, row, toff, wt, ntap, bias, y, ldy, nlast); break;
    case 4: dw_tile<A, R, 4>(base, row, toff, wt, ntap, bias, y, ldy, nlast); break;
    default: dw_tile<A, R, 5>(base, row, toff, wt, ntap, bias, y, ldy, nlast); break;
  }
}

// Whether toff holds the taps of a K x K kernel, K 3 or 5, with stride S,
// 1 or 2, and dilation 1 on a phase buffer whose rows are `row` floats:
// toff[i * K + j] == (i % S) * P1 + (j % S) * P2 + (i / S) * row + j / S,
// P1 and P2 the strides of the row and column phases. Those are the
// MobileNet / EfficientNet depthwise convs, which dw_tile_k runs.
inline bool dw_regular_taps(const int64_t* toff, int64_t ntap, int64_t row, int& K, int& S, int64_t& P1,
                            int64_t& P2) {
  K = ntap == 9 ? 3 : ntap == 25 ? 5 : 0;
  if (K == 0) return false;
  for (S = 1; S <= 2; ++S) {
    P1 = S == 2 ? toff[K] : 0;  // tap (1, 0)
    P2 = S == 2 ? toff[1] : 0;  // tap (0, 1)
    bool ok = true;
    for (int i = 0; i < K && ok; ++i)
      for (int j = 0; j < K && ok; ++j)
        ok = toff[i * K + j] == (i % S) * P1 + (j % S) * P2 + (i / S) * row + j / S;
    if (ok) return true;
  }
  return false;
}

// dw_tile for a regular K x K, stride-S kernel (dw_regular_taps): the tap
// offsets are compile-time multiples of row, P1 and P2, so that the input
// vectors rows r and r + 1 share (tap rows i and i + S) are loaded once.
// Same order of FMAs per output as dw_tile: the same bits.
template <Activation A, int K, int S, int R, int NV>
ESM_HOT_INLINE void dw_tile_k(const float* base, int64_t row, int64_t P1, int64_t P2, const float* wt,
                              const vf& bias, float* y, int64_t ldy, int64_t nlast) {
  vf a[R][NV];
  for (int r = 0; r < R; ++r)
    for (int v = 0; v < NV; ++v) a[r][v] = bias;
  // Unrolled whole, or the shared loads are not seen as shared.
#pragma GCC unroll 8
  for (int i = 0; i < K; ++i)
#pragma GCC unroll 8
    for (int j = 0; j < K; ++j) {
      const vf wv = vset(wt[i * K + j]);
      const float* p = base + (i % S) * P1 + (j % S) * P2 + j / S;
      for (int r = 0; r < R; ++r) {
        const float* q = p + int64_t(i / S + r) * row;
        for (int v = 0; v < NV; ++v) a[r][v] = vfma(wv, vload(q + v * kW), a[r][v]);
      }
    }
  dw_store_tile<A, R, NV>(a, y, ldy, nlast);
}

template <Activation A, int K, int S, int R>
ESM_ALWAYS_INLINE void dw_tile_k_nv(int64_t nv, const float* base, int64_t row, int64_t P1, int64_t P2,
                                    const float* wt, const vf& bias, float* y, int64_t ldy, int64_t nlast) {
  switch (nv) {
    case 1: dw_tile_k<A, K, S, R, 1>(base, row, P1, P2, wt, bias, y, ldy, nlast); break;
    case 2: dw_tile_k<A, K, S, R, 2>(base, row, P1, P2, wt, bias, y, ldy, nlast); break;
    case 3: dw_tile_k<A, K, S, R, 3>(base, row, P1, P2, wt, bias, y, ldy, nlast); break;
    case 4: dw_tile_k<A, K, S, R, 4>(base, row, P1, P2, wt, bias, y, ldy, nlast); break;
    default: dw_tile_k<A, K, S, R, 5>(base, row, P1, P2, wt, bias, y, ldy, nlast); break;
  }
}

// One channel: buf is its phase-split padded plane, toff the tap offsets.
struct DwChannel {
  const float* buf;
  const int64_t* toff;
  const float* wt;
  int64_t ntap;
  float bias;
  float* y;
  int64_t OH, OW, row;

  static constexpr int64_t kMaxNV = 5;

  // Rows two at a time, each cut into segments of at most kMaxNV vectors
  // of as equal length as can be (a 78-wide row: one segment of 5).
  template <typename Tile>
  ESM_ALWAYS_INLINE void for_tiles(Tile&& tile) const {
    const int64_t nv_total = ceil_div(OW, int64_t(kW));
    const int64_t nseg = ceil_div(nv_total, kMaxNV);
    for (int64_t oh = 0; oh < OH;) {
      const bool two = oh + 2 <= OH;
      const float* base = buf + oh * row;
      float* yr = y + oh * OW;
      int64_t v0 = 0;
      for (int64_t sgi = 0; sgi < nseg; ++sgi) {
        const int64_t nv = ceil_div(nv_total - v0, nseg - sgi);
        const int64_t ow = v0 * kW;
        const int64_t nlast = std::min(int64_t(kW), OW - (v0 + nv - 1) * kW);
        tile(two, nv, base + ow, yr + ow, nlast);
        v0 += nv;
      }
      oh += two ? 2 : 1;
    }
  }

  template <Activation A, int K, int S>
  void run_regular(int64_t P1, int64_t P2) const {
    const vf b = vset(bias);
    for_tiles([&](bool two, int64_t nv, const float* base, float* yr, int64_t nlast) ESM_INLINE_LAMBDA {
      if (two)
        dw_tile_k_nv<A, K, S, 2>(nv, base, row, P1, P2, wt, b, yr, OW, nlast);
      else
        dw_tile_k_nv<A, K, S, 1>(nv, base, row, P1, P2, wt, b, yr, OW, nlast);
    });
  }

  template <Activation A>
  void operator()() const {
    int K = 0, S = 0;
    int64_t P1 = 0, P2 = 0;
    // (GELU and sigmoid follow no depthwise conv in the networks: they take
    // the generic loop, which keeps the instantiations down.)
    if constexpr (A != Activation::GELU && A != Activation::Sigmoid) {
      if (dw_regular_taps(toff, ntap, row, K, S, P1, P2)) {
        if (K == 3 && S == 1) return run_regular<A, 3, 1>(P1, P2);
        if (K == 3 && S == 2) return run_regular<A, 3, 2>(P1, P2);
        if (K == 5 && S == 1) return run_regular<A, 5, 1>(P1, P2);
        if (K == 5 && S == 2) return run_regular<A, 5, 2>(P1, P2);
      }
    }
    const vf b = vset(bias);
    for_tiles([&](bool two, int64_t nv, const float* base, float* yr, int64_t nlast) ESM_INLINE_LAMBDA {
      if (two)
        dw_tile_nv<A, 2>(nv, base, row, toff, wt, ntap, b, yr, OW, nlast);
      else
        dw_tile_nv<A, 1>(nv, base, row, toff, wt, ntap, b, yr, OW, nlast);
    });
  }
};

}  // namespace detail

namespace detail {

// One output channel (the refinements' last convs, 8 or 16 -> 1 at full
// resolution): the GEMM would fill one of its kMR rows, so this runs the
// depthwise kernel's tap loop over all Cin x KK taps instead, one output
// row per task, on the chunk's phase buffer `buf` (filled here first).
// w: [1, Cin, KK] (tap k = ci * KK + t, the GEMM's order).
inline void conv_one_output_channel(const float* x, const float* w, const float* bias, float* y,
                                    const ::esm::ops::detail::ConvGeom& g, Activation act, const PhaseBuffer& b,
                                    float* buf, int64_t nfill, const PhaseChunks& pc, int64_t o0, int64_t n_out) {
  const int64_t KK = g.k[0] * g.k[1] * g.k[2], K = g.cin * KK, plane = b.plane();
  std::vector<int64_t>& toff = one_output_channel_taps();
  toff.resize(static_cast<std::size_t>(K));
  channel_tap_offsets(g, b, g.cin, toff.data());
  const ChunkGrid cg = chunk_grid(g, pc.cd, o0, n_out);
  const int64_t UD = cg.UD, UH = cg.UH, OW = cg.UW, rd = cg.rd, rh = cg.rh;
  const int64_t slice = b.Lc[1] * b.Lc[2], row = b.Lc[2], ldy = g.out[0] * g.out[1] * g.out[2];
  const int64_t rows = g.n * UD * UH;
  const float b0 = bias ? bias[0] : 0.0f;
  const double work = double(rows) * double(OW) * double(K);
  const bool parallel = work >= kParallelMinMacs && num_threads() > 1 && !in_parallel();
  (void)parallel;
#if defined(_OPENMP)
#pragma omp parallel if (parallel)
#endif
  {
#if defined(_OPENMP)
#pragma omp for schedule(static)
#endif
    for (int64_t i = 0; i < fill_items(nfill); ++i) fill_phase_item(x, b, buf, nfill, i);
#if defined(_OPENMP)
#pragma omp for schedule(static) nowait  // the region's end is the barrier
#endif
    for (int64_t r = 0; r < rows; ++r) {
      const int64_t n = r / (UD * UH), ud = (r / UH) % UD, uh = r % UH;
      const float* base = buf + n * g.cin * plane + ud * slice + uh * row;
      float* yr = y + n * ldy + ((rd + ud) * g.out[1] + rh + uh) * OW;
      DwChannel ch{base, toff.data(), w, K, b0, yr, 1, OW, row};
      with_activation(act, ch);
    }
  }
}

}  // namespace detail

// Depthwise 2-d convolution: groups == Cin == Cout, g.k[0] == 1.
inline void conv_depthwise2d(const float* x, const float* w, const float* bias, float* y,
                             const ::esm::ops::detail::ConvGeom& g, Activation act) {
  const PhaseBuffer b = whole_phase_buffer(g);
  const int64_t plane = b.plane();
  const int64_t slack = 4 * kW + b.Lc[2] + 64;
  const int64_t ntap = g.k[1] * g.k[2];
  thread_local std::vector<int64_t> tl_toff;  // kept between calls: no allocation in steady state
  std::vector<int64_t>& toff = tl_toff;
  toff.resize(static_cast<std::size_t>(ntap));
  phase_tap_offsets(g.k, g.dil, b, toff.data());
  const int64_t C = g.cin, planes = g.n * C;
  const int64_t OHW = g.out[1] * g.out[2];
  const double work = double(planes) * double(OHW) * double(ntap);
  (void)work;
  PhaseBuffer b1 = b;  // one channel at a time
#if defined(_OPENMP)
#pragma omp parallel if (work >= kParallelMinMacs)
#endif
  {
    thread_local Scratch tbuf;
    float* pb = tbuf.get(static_cast<std::size_t>(plane + slack));
    std::memset(pb + plane, 0, sizeof(float) * static_cast<std::size_t>(slack));
#if defined(_OPENMP)
#pragma omp for schedule(dynamic, 1) nowait  // the region's end is the barrier
#endif
    for (int64_t pc = 0; pc < planes; ++pc) {
      const int64_t c = pc % C;
      fill_phase_rows(x + pc * g.in[1] * g.in[2], b1, pb, 0, b1.rows_per_channel());
      detail::DwChannel ch{pb, toff.data(), w + c * ntap, ntap, bias ? bias[c] : 0.0f, y + pc * OHW,
                           g.out[1], g.out[2], b.Lc[2]};
      with_activation(act, ch);
    }
  }
}

}  // namespace simd
}  // namespace ops
}  // namespace esm
