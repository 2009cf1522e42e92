// esm CUDA backend: convolution bodies (conv2d/3d, depthwise, grouped,
// transposed 2d/3d), with the fused epilogue
//   y = act2(act(bias + sum)) [+ residual]
// and an optional per-(n, input channel) input scale (the squeeze-excite
// gate folded into the following 1x1 convolution).
//
// Every conv, 2d or 3d, forward or transposed, is described by one
// ConvDesc over three spatial dims (2d convs use depth 1). Two algorithms:
//
// * direct (conv_direct_body): one output element per call, the loops of
//   the CPU reference (ops::detail::conv_nd_ref) in float with fma. Used
//   for depthwise convs, Cout/groups <= 2, and transposed convs with a
//   dilation (rare).
// * implicit GEMM (conv_gemm_*): per group, C[m, p] = sum_k A[k, m] B[k, p]
//   with m the output channel in the group, p = (n, output position) and
//   k = (input channel in the group, kernel tap). A is the weight, packed
//   once at load time (conv_pack_gemm) as [group][class][K][M]; B is
//   gathered from x on the fly (zero outside the input). Transposed convs
//   (dilation 1) are split by output parity: along a dim with stride s, the
//   outputs o = r + s*q of class r only see kernel taps k = k0(r) + s*j, so
//   each class is a dense conv with ceil(k/s) taps per dim (4x4 s2 -> 2x2)
//   and no wasted multiplications by the zeros of the dilated input.
//   A thread block computes a BM x BN tile of C; its kernel is four phases
//   separated by barriers (init; per BK-slice of K: load, compute; store),
//   each an ESM_HD function of (block, thread index, shared memory, thread
//   state). kernels/cuda/conv*.cu run the phases with __syncthreads()
//   between them; kernels/cuda/host_exec.h runs them for every thread of a
//   block in turn, which is the same computation.
//
// Every output is acc = bias; acc = fma(a_k, b_k, acc) for k ascending
// (padding terms are exact zeros), then act, then + residual: the host and
// the device produce the same bits.
#pragma once

#include "common.cuh"

namespace esm {
namespace cuda {
namespace dev {

struct ConvDesc {
  int n = 1, cin = 1, cout = 1, groups = 1;
  int in[3] = {1, 1, 1}, out[3] = {1, 1, 1}, k[3] = {1, 1, 1};
  int stride[3] = {1, 1, 1}, pad[3] = {0, 0, 0}, dil[3] = {1, 1, 1};
  int transposed = 0;
  int act = kActNone;
  int act2 = kActNone;  // a second activation after the first (the backbone stem's ReLU6)
  int has_res = 0, has_scale = 0;
  // Derived (conv_setup).
  int cin_g = 1, cout_g = 1, kvol = 1;
  int64_t in_sp = 1, out_sp = 1;
  // Implicit-GEMM view (conv_setup; gemm_ok = 0 when not applicable).
  int gemm_ok = 0;
  int ncls[3] = {1, 1, 1}, taps[3] = {1, 1, 1}, q[3] = {1, 1, 1};
  int ncls_all = 1, taps_all = 1, kc = 1, qvol = 1;
  int64_t P = 1;
  int pointwise = 0;  // 1x1, stride 1, no padding, forward: B = x as is
};

// Pointers of one conv call. x, y, res hold the activation type T
// (float or half_t); w, bias, scale are float32.
struct ConvPtrs {
  const void* x = nullptr;
  const float* w = nullptr;  // direct: PyTorch layout; GEMM: conv_pack_gemm layout
  const float* bias = nullptr;
  void* y = nullptr;
  const void* res = nullptr;   // [N, Cout, out...] like y, when has_res
  const float* scale = nullptr;  // [N, Cin], when has_scale
};

constexpr int kGemmMaxTaps = 128;
constexpr int kTapInvalid = -(1 << 28);  // an offset that fails every bounds check

// Fills the derived fields of d (geometry fields must be set).
inline void conv_setup(ConvDesc& d) {
  d.cin_g = d.cin / d.groups;
  d.cout_g = d.cout / d.groups;
  d.kvol = d.k[0] * d.k[1] * d.k[2];
  d.in_sp = int64_t(d.in[0]) * d.in[1] * d.in[2];
  d.out_sp = int64_t(d.out[0]) * d.out[1] * d.out[2];
  bool ok = true;
  for (int j = 0; j < 3; ++j) {
    if (!d.transposed) {
      d.ncls[j] = 1;
      d.taps[j] = d.k[j];
      d.q[j] = d.out[j];
    } else {
      if (d.dil[j] != 1) ok = false;
      d.ncls[j] = d.stride[j];
      d.taps[j] = (d.k[j] + d.stride[j] - 1) / d.stride[j];
      d.q[j] = (d.out[j] + d.stride[j] - 1) / d.stride[j];
    }
  }
  d.ncls_all = d.ncls[0] * d.ncls[1] * d.ncls[2];
  d.taps_all = d.taps[0] * d.taps[1] * d.taps[2];
  d.kc = d.cin_g * d.taps_all;
  d.qvol = d.q[0] * d.q[1] * d.q[2];
  d.P = int64_t(d.n) * d.qvol;
  if (d.taps_all > kGemmMaxTaps) ok = false;
  d.gemm_ok = ok ? 1 : 0;
  d.pointwise = !d.transposed && d.kvol == 1;
  for (int j = 0; j < 3; ++j)
    if (d.stride[j] != 1 || d.pad[j] != 0) d.pointwise = 0;
}

// Input index along one dim for output o and kernel tap kk; -1 when none.
ESM_HD int conv_in_index(const ConvDesc& d, int j, int o, int kk) {
  if (!d.transposed) {
    const int i = o * d.stride[j] - d.pad[j] + kk * d.dil[j];
    return (i >= 0 && i < d.in[j]) ? i : -1;
  }
  const int qq = o + d.pad[j] - kk * d.dil[j];
  if (qq < 0 || qq % d.stride[j] != 0) return -1;
  const int i = qq / d.stride[j];
  return i < d.in[j] ? i : -1;
}

// act(acc) [+ residual] stored to y[oidx]; acc already includes the bias.
template <typename T>
ESM_HD void conv_store(const ConvPtrs& p, const ConvDesc& d, int64_t oidx, float acc) {
  float v = apply_act(d.act2, apply_act(d.act, acc));
  if (d.has_res) v = v + ld(static_cast<const T*>(p.res), oidx);
  st(static_cast<T*>(p.y), oidx, v);
}

// ---------------------------------------------------------------------------
// Direct: one output element y[idx], idx over [N, Cout, OD, OH, OW].
template <typename T>
ESM_HD void conv_direct_body(const ConvPtrs& p, const ConvDesc& d, int64_t idx) {
  int64_t r = idx;
  const int ow = static_cast<int>(r % d.out[2]);
  r /= d.out[2];
  const int oh = static_cast<int>(r % d.out[1]);
  r /= d.out[1];
  const int od = static_cast<int>(r % d.out[0]);
  r /= d.out[0];
  const int co = static_cast<int>(r % d.cout);
  const int n = static_cast<int>(r / d.cout);
  const int grp = co / d.cout_g, cog = co % d.cout_g;
  const T* x = static_cast<const T*>(p.x);
  // Taps along each dim: all for forward convs; for transposed convs with
  // dilation 1 only k = (o + pad) mod stride, +stride, ... can reach an input
  // (the others are skipped exactly as conv_in_index would reject them).
  int ks[3] = {0, 0, 0}, kst[3] = {1, 1, 1};
  const int oo[3] = {od, oh, ow};
  if (d.transposed) {
    ESM_UNROLL
    for (int j = 0; j < 3; ++j)
      if (d.dil[j] == 1) {
        ks[j] = (oo[j] + d.pad[j]) % d.stride[j];
        kst[j] = d.stride[j];
      }
  }
  float acc = p.bias ? p.bias[co] : 0.0f;
  for (int cig = 0; cig < d.cin_g; ++cig) {
    const int ci = grp * d.cin_g + cig;
    const T* xc = x + (int64_t(n) * d.cin + ci) * d.in_sp;
    const float sc = d.has_scale ? p.scale[int64_t(n) * d.cin + ci] : 1.0f;
    const float* wc =
        p.w + (d.transposed ? int64_t(ci) * d.cout_g + cog : int64_t(co) * d.cin_g + cig) * d.kvol;
    for (int a = ks[0]; a < d.k[0]; a += kst[0]) {
      const int id = conv_in_index(d, 0, od, a);
      if (id < 0) continue;
      for (int b = ks[1]; b < d.k[1]; b += kst[1]) {
        const int ih = conv_in_index(d, 1, oh, b);
        if (ih < 0) continue;
        for (int c = ks[2]; c < d.k[2]; c += kst[2]) {
          const int iw = conv_in_index(d, 2, ow, c);
          if (iw < 0) continue;
          float xv = ld(xc, (int64_t(id) * d.in[1] + ih) * d.in[2] + iw);
          if (d.has_scale) xv = xv * sc;
          acc = fma_f(xv, wc[(a * d.k[1] + b) * d.k[2] + c], acc);
        }
      }
    }
  }
  conv_store<T>(p, d, idx, acc);
}

// ---------------------------------------------------------------------------
// Implicit GEMM.

template <int BM_, int BN_, int BK_, int TM_, int TN_>
struct GemmCfg {
  static constexpr int BM = BM_, BN = BN_, BK = BK_, TM = TM_, TN = TN_;
  static constexpr int TX = BN / TN, TY = BM / TM, NT = TX * TY;
  // B tile: each thread owns CPT fixed columns and RPT rows (step RS).
  static constexpr int CPT = NT >= BN ? 1 : BN / NT;
  static constexpr int RS = NT >= BN ? NT / BN : 1;
  static constexpr int RPT = BK / RS;
  static_assert(BM % TM == 0 && BN % TN == 0, "tile");
  static_assert(NT >= BN ? NT % BN == 0 : BN % NT == 0, "B columns per thread");
  static_assert(BK % RS == 0, "B rows per thread");
};

// The configurations the backend instantiates (algo codes of conv_choose_algo).
enum ConvAlgo : int { kAlgoDirect = 0, kAlgoG64 = 1, kAlgoG32 = 2, kAlgoG16 = 3, kAlgoG8 = 4 };
using CfgG64 = GemmCfg<64, 64, 16, 4, 4>;   // 256 threads
using CfgG32 = GemmCfg<32, 128, 16, 4, 4>;  // 256 threads
using CfgG16 = GemmCfg<16, 128, 16, 4, 4>;  // 128 threads
using CfgG8 = GemmCfg<8, 256, 16, 8, 2>;    // 128 threads

template <class Cfg>
struct GemmSmem {
  float As[Cfg::BK][Cfg::BM];
  float Bs[Cfg::BK][Cfg::BN];
  int toff[3][kGemmMaxTaps];
};

template <class Cfg>
struct GemmThread {
  float acc[Cfg::TM][Cfg::TN];
  int64_t xb[Cfg::CPT];  // offset of x[n, group's first channel, 0, 0, 0]
  int xn[Cfg::CPT];      // n (for the input scale)
  int bd[Cfg::CPT], bh[Cfg::CPT], bw[Cfg::CPT];  // input position of tap offset 0
  int64_t sp[Cfg::CPT];  // its offset in an input plane (used by pointwise convs)
  int pv[Cfg::CPT];      // column inside P
};

struct GemmBlock {
  int pt, mt, g, cls;
  int r[3];  // the parity class along each dim (transposed), else 0
};

ESM_HD GemmBlock gemm_block(const ConvDesc& d, int bx, int by, int bz) {
  GemmBlock b;
  b.pt = bx;
  b.mt = by;
  b.g = bz / d.ncls_all;
  b.cls = bz % d.ncls_all;
  b.r[2] = b.cls % d.ncls[2];
  b.r[1] = (b.cls / d.ncls[2]) % d.ncls[1];
  b.r[0] = b.cls / (d.ncls[2] * d.ncls[1]);
  return b;
}

// Transposed conv, class r along dim j: first tap k0 and input offset c
// (o = r + s*q reads i = q + c - t with tap k = k0 + s*t).
ESM_HD int gemm_k0(const ConvDesc& d, int j, int r) { return (r + d.pad[j]) % d.stride[j]; }
ESM_HD int gemm_c(const ConvDesc& d, int j, int r) { return (r + d.pad[j] - gemm_k0(d, j, r)) / d.stride[j]; }

// Output position along dim j of GEMM coordinate q (class r); may be >= out.
ESM_HD int gemm_out_pos(const ConvDesc& d, int j, int r, int q) { return d.transposed ? r + d.stride[j] * q : q; }

// Phase 1: tap table, per-thread column state, acc = bias.
template <class Cfg>
ESM_HD void gemm_init(const ConvPtrs& p, const ConvDesc& d, const GemmBlock& b, int tid, GemmSmem<Cfg>& sm,
                      GemmThread<Cfg>& th) {
  for (int t = tid; t < d.taps_all; t += Cfg::NT) {
    const int tw = t % d.taps[2], thh = (t / d.taps[2]) % d.taps[1], td = t / (d.taps[2] * d.taps[1]);
    const int tt[3] = {td, thh, tw};
    bool valid = true;
    ESM_UNROLL
    for (int j = 0; j < 3; ++j) {
      if (!d.transposed) {
        sm.toff[j][t] = tt[j] * d.dil[j];
      } else {
        sm.toff[j][t] = -tt[j];
        if (gemm_k0(d, j, b.r[j]) + d.stride[j] * tt[j] >= d.k[j]) valid = false;
      }
    }
    if (!valid) sm.toff[0][t] = kTapInvalid;
  }
  ESM_UNROLL
  for (int c = 0; c < Cfg::CPT; ++c) {
    const int col = Cfg::NT >= Cfg::BN ? tid % Cfg::BN : tid + c * Cfg::NT;
    const int64_t pg = int64_t(b.pt) * Cfg::BN + col;
    th.pv[c] = pg < d.P ? 1 : 0;
    const int64_t pp = th.pv[c] ? pg : 0;
    const int n = static_cast<int>(pp / d.qvol);
    int rem = static_cast<int>(pp % d.qvol);
    const int qw = rem % d.q[2];
    rem /= d.q[2];
    const int qh = rem % d.q[1];
    const int qd = rem / d.q[1];
    if (d.transposed) {
      th.bd[c] = qd + gemm_c(d, 0, b.r[0]);
      th.bh[c] = qh + gemm_c(d, 1, b.r[1]);
      th.bw[c] = qw + gemm_c(d, 2, b.r[2]);
    } else {
      th.bd[c] = qd * d.stride[0] - d.pad[0];
      th.bh[c] = qh * d.stride[1] - d.pad[1];
      th.bw[c] = qw * d.stride[2] - d.pad[2];
    }
    th.xn[c] = n;
    th.xb[c] = (int64_t(n) * d.cin + int64_t(b.g) * d.cin_g) * d.in_sp;
    th.sp[c] = (int64_t(th.bd[c]) * d.in[1] + th.bh[c]) * d.in[2] + th.bw[c];
  }
  const int ty = tid / Cfg::TX;
  ESM_UNROLL
  for (int i = 0; i < Cfg::TM; ++i) {
    const int m = b.mt * Cfg::BM + ty * Cfg::TM + i;
    const float bias = (p.bias && m < d.cout_g) ? p.bias[b.g * d.cout_g + m] : 0.0f;
    ESM_UNROLL
    for (int j = 0; j < Cfg::TN; ++j) th.acc[i][j] = bias;
  }
}

// Phase 2 (per K slice starting at k0): A and B tiles into shared memory.
template <class Cfg, typename T>
ESM_HD void gemm_load(const ConvPtrs& p, const ConvDesc& d, const GemmBlock& b, int tid, int k0,
                      GemmSmem<Cfg>& sm, const GemmThread<Cfg>& th) {
  const float* wg = p.w + (int64_t(b.g) * d.ncls_all + b.cls) * int64_t(d.kc) * d.cout_g;
  for (int e = tid; e < Cfg::BK * Cfg::BM; e += Cfg::NT) {
    const int kk = e / Cfg::BM, mm = e % Cfg::BM;
    const int k = k0 + kk, m = b.mt * Cfg::BM + mm;
    sm.As[kk][mm] = (k < d.kc && m < d.cout_g) ? wg[int64_t(k) * d.cout_g + m] : 0.0f;
  }
  const T* x = static_cast<const T*>(p.x);
  const int row0 = Cfg::NT >= Cfg::BN ? tid / Cfg::BN : 0;
  // (input channel, tap) of the thread's first row; later rows advance by
  // RS without a division.
  const int kfirst = k0 + row0;
  const int cig0 = kfirst / d.taps_all;
  const int t0 = kfirst - cig0 * d.taps_all;
  ESM_UNROLL
  for (int c = 0; c < Cfg::CPT; ++c) {
    const int col = Cfg::NT >= Cfg::BN ? tid % Cfg::BN : tid + c * Cfg::NT;
    int cig = cig0, t = t0;
    ESM_UNROLL4
    for (int rr = 0; rr < Cfg::RPT; ++rr) {
      const int kk = row0 + rr * Cfg::RS;
      float v = 0.0f;
      if (th.pv[c] && k0 + kk < d.kc) {
        if (d.pointwise) {
          v = ld(x, th.xb[c] + int64_t(cig) * d.in_sp + th.sp[c]);
          if (d.has_scale) v = v * p.scale[int64_t(th.xn[c]) * d.cin + int64_t(b.g) * d.cin_g + cig];
        } else {
          const int id = th.bd[c] + sm.toff[0][t];
          const int ih = th.bh[c] + sm.toff[1][t];
          const int iw = th.bw[c] + sm.toff[2][t];
          if (id >= 0 && id < d.in[0] && ih >= 0 && ih < d.in[1] && iw >= 0 && iw < d.in[2]) {
            v = ld(x, th.xb[c] + int64_t(cig) * d.in_sp + (int64_t(id) * d.in[1] + ih) * d.in[2] + iw);
            if (d.has_scale) v = v * p.scale[int64_t(th.xn[c]) * d.cin + int64_t(b.g) * d.cin_g + cig];
          }
        }
      }
      sm.Bs[kk][col] = v;
      t += Cfg::RS;
      while (t >= d.taps_all) {
        t -= d.taps_all;
        ++cig;
      }
    }
  }
}

// Phase 3: acc += A^T B over the slice (k ascending).
template <class Cfg>
ESM_HD void gemm_compute(int tid, const GemmSmem<Cfg>& sm, GemmThread<Cfg>& th) {
  const int ty = tid / Cfg::TX, tx = tid % Cfg::TX;
ESM_UNROLL
  for (int kk = 0; kk < Cfg::BK; ++kk) {
    float a[Cfg::TM], bv[Cfg::TN];
ESM_UNROLL
    for (int i = 0; i < Cfg::TM; ++i) a[i] = sm.As[kk][ty * Cfg::TM + i];
ESM_UNROLL
    for (int j = 0; j < Cfg::TN; ++j) bv[j] = sm.Bs[kk][tx * Cfg::TN + j];
ESM_UNROLL
    for (int i = 0; i < Cfg::TM; ++i)
ESM_UNROLL
      for (int j = 0; j < Cfg::TN; ++j) th.acc[i][j] = fma_f(a[i], bv[j], th.acc[i][j]);
  }
}

// Phase 4: epilogue and store of the thread's TM x TN outputs.
template <class Cfg, typename T>
ESM_HD void gemm_store(const ConvPtrs& p, const ConvDesc& d, const GemmBlock& b, int tid,
                       const GemmThread<Cfg>& th) {
  const int ty = tid / Cfg::TX, tx = tid % Cfg::TX;
  ESM_UNROLL
  for (int j = 0; j < Cfg::TN; ++j) {
    const int64_t pg = int64_t(b.pt) * Cfg::BN + tx * Cfg::TN + j;
    if (pg >= d.P) continue;
    const int n = static_cast<int>(pg / d.qvol);
    int rem = static_cast<int>(pg % d.qvol);
    const int qw = rem % d.q[2];
    rem /= d.q[2];
    const int qh = rem % d.q[1];
    const int qd = rem / d.q[1];
    const int od = gemm_out_pos(d, 0, b.r[0], qd);
    const int oh = gemm_out_pos(d, 1, b.r[1], qh);
    const int ow = gemm_out_pos(d, 2, b.r[2], qw);
    if (od >= d.out[0] || oh >= d.out[1] || ow >= d.out[2]) continue;
    const int64_t sp = (int64_t(od) * d.out[1] + oh) * d.out[2] + ow;
    ESM_UNROLL
    for (int i = 0; i < Cfg::TM; ++i) {
      const int m = b.mt * Cfg::BM + ty * Cfg::TM + i;
      if (m >= d.cout_g) continue;
      const int co = b.g * d.cout_g + m;
      conv_store<T>(p, d, (int64_t(n) * d.cout + co) * d.out_sp + sp, th.acc[i][j]);
    }
  }
}

// Grid of the GEMM kernel for configuration Cfg.
template <class Cfg>
inline void gemm_grid(const ConvDesc& d, int64_t* gx, int* gy, int* gz) {
  *gx = (d.P + Cfg::BN - 1) / Cfg::BN;
  *gy = (d.cout_g + Cfg::BM - 1) / Cfg::BM;
  *gz = d.groups * d.ncls_all;
}

// Floats of the packed GEMM weight.
inline int64_t conv_gemm_weight_size(const ConvDesc& d) {
  return int64_t(d.groups) * d.ncls_all * d.kc * d.cout_g;
}

// Packs a PyTorch-layout weight (forward [Cout, Cin/G, k...], transposed
// [Cin, Cout/G, k...]) as A[group][class][k = cin_g * taps + t][m]; taps
// outside the kernel (transposed classes) are zeros.
inline void conv_pack_gemm(const ConvDesc& d, const float* w, float* out) {
  for (int g = 0; g < d.groups; ++g)
    for (int cls = 0; cls < d.ncls_all; ++cls) {
      const GemmBlock b = gemm_block(d, 0, 0, g * d.ncls_all + cls);
      float* dst = out + (int64_t(g) * d.ncls_all + cls) * int64_t(d.kc) * d.cout_g;
      for (int cig = 0; cig < d.cin_g; ++cig)
        for (int t = 0; t < d.taps_all; ++t) {
          const int tt[3] = {t / (d.taps[2] * d.taps[1]), (t / d.taps[2]) % d.taps[1], t % d.taps[2]};
          int kk[3];
          bool valid = true;
          for (int j = 0; j < 3; ++j) {
            kk[j] = d.transposed ? gemm_k0(d, j, b.r[j]) + d.stride[j] * tt[j] : tt[j];
            if (kk[j] >= d.k[j]) valid = false;
          }
          const int tap = valid ? (kk[0] * d.k[1] + kk[1]) * d.k[2] + kk[2] : 0;
          for (int m = 0; m < d.cout_g; ++m) {
            float v = 0.0f;
            if (valid) {
              const int64_t src = d.transposed
                                      ? ((int64_t(g) * d.cin_g + cig) * d.cout_g + m) * d.kvol + tap
                                      : ((int64_t(g) * d.cout_g + m) * d.cin_g + cig) * d.kvol + tap;
              v = w[src];
            }
            dst[(int64_t(cig) * d.taps_all + t) * d.cout_g + m] = v;
          }
        }
    }
}

// The algorithm the backend runs for d (see the file comment).
inline int conv_choose_algo(const ConvDesc& d) {
  if (!d.gemm_ok || d.cout_g <= 2 || (d.cin_g == 1 && d.cout_g == 1)) return kAlgoDirect;
  if (d.groups > 1 && d.cin_g <= 2) return kAlgoDirect;
  // Padded M times (1 + gather cost per FMA): a tile of BM x BN loads
  // BM + BN values per BM * BN multiply-adds, and the gathered B loads
  // (index math, bounds checks) cost about 8 FMAs each.
  const int bm[4] = {64, 32, 16, 8};
  const int bn[4] = {64, 128, 128, 256};
  int best = 0;
  double best_cost = 1e300;
  for (int i = 0; i < 4; ++i) {
    const double per_fma = 1.0 + 8.0 * double(bm[i] + bn[i]) / double(bm[i] * bn[i]);
    const double c = double((d.cout_g + bm[i] - 1) / bm[i] * bm[i]) * per_fma;
    if (c < best_cost) best_cost = c, best = i;
  }
  return kAlgoG64 + best;
}

}  // namespace dev
}  // namespace cuda
}  // namespace esm
