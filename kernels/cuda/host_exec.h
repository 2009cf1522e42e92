// esm CUDA backend: runs a plan on the CPU with the kernel bodies.
//
// Every step calls the same ESM_HD functions as the CUDA kernels of
// kernels/cuda/*.cu: per-element bodies for each index of the step, the
// implicit-GEMM conv phases (init, then load / compute per K slice, then
// store) for every thread of every block in the kernel's order, the
// squeeze-excite pool's strided partials and tree for every thread. It is
// what the device computes (same operation order, same bits), executed
// serially per block; OpenMP spreads blocks/elements over CPU threads.
// tests/test_cuda_host.cpp uses it to check the kernels' logic against the
// CPU reference ops and the CPU model without a GPU.
#pragma once

#include <cstring>
#include <memory>
#include <vector>

#include "plan.h"

namespace esm {
namespace cuda {
namespace host {

using plan::DT;
using plan::Op;
using plan::Step;
using plan::TRef;

// The implicit-GEMM conv kernel, every block and thread in turn.
template <class Cfg, typename T>
inline void conv_gemm(const dev::ConvPtrs& p, const dev::ConvDesc& d) {
  int64_t gx;
  int gy, gz;
  dev::gemm_grid<Cfg>(d, &gx, &gy, &gz);
  const int64_t nb = gx * gy * gz;
#if defined(_OPENMP)
#pragma omp parallel
#endif
  {
    std::unique_ptr<dev::GemmSmem<Cfg>> sm(new dev::GemmSmem<Cfg>());
    std::vector<dev::GemmThread<Cfg>> th(Cfg::NT);
#if defined(_OPENMP)
#pragma omp for schedule(dynamic, 1)
#endif
    for (int64_t bi = 0; bi < nb; ++bi) {
      const int bx = static_cast<int>(bi % gx);
      const int by = static_cast<int>((bi / gx) % gy);
      const int bz = static_cast<int>(bi / (gx * gy));
      const dev::GemmBlock b = dev::gemm_block(d, bx, by, bz);
      for (int t = 0; t < Cfg::NT; ++t) dev::gemm_init<Cfg>(p, d, b, t, *sm, th[t]);
      for (int k0 = 0; k0 < d.kc; k0 += Cfg::BK) {
        for (int t = 0; t < Cfg::NT; ++t) dev::gemm_load<Cfg, T>(p, d, b, t, k0, *sm, th[t]);
        for (int t = 0; t < Cfg::NT; ++t) dev::gemm_compute<Cfg>(t, *sm, th[t]);
      }
      for (int t = 0; t < Cfg::NT; ++t) dev::gemm_store<Cfg, T>(p, d, b, t, th[t]);
    }
  }
}

template <typename T>
inline void conv_t(const dev::ConvPtrs& p, const dev::ConvDesc& d, int algo) {
  switch (algo) {
    case dev::kAlgoG64: conv_gemm<dev::CfgG64, T>(p, d); return;
    case dev::kAlgoG32: conv_gemm<dev::CfgG32, T>(p, d); return;
    case dev::kAlgoG16: conv_gemm<dev::CfgG16, T>(p, d); return;
    case dev::kAlgoG8: conv_gemm<dev::CfgG8, T>(p, d); return;
    default: {
      const int64_t n = int64_t(d.n) * d.cout * d.out_sp;
#if defined(_OPENMP)
#pragma omp parallel for schedule(static)
#endif
      for (int64_t i = 0; i < n; ++i) dev::conv_direct_body<T>(p, d, i);
    }
  }
}

template <class F>
inline void for_each(int64_t n, F f) {
#if defined(_OPENMP)
#pragma omp parallel for schedule(static)
#endif
  for (int64_t i = 0; i < n; ++i) f(i);
}

class HostRunner {
 public:
  // `weights` must outlive the runner.
  HostRunner(const plan::Plan& p, const std::vector<float>& weights) : p_(p), w_(weights.data()) {
    ESM_CHECK(p.finalized);
    // Filled with NaN bytes: a kernel that reads what no step wrote fails loudly.
    arena_.resize(static_cast<std::size_t>(p.arena_bytes / 8 + 1));
    std::memset(arena_.data(), 0xff, arena_.size() * sizeof(double));
  }

  uint8_t* ptr(const TRef& r) const {
    if (!r.defined()) return nullptr;
    const plan::BufferInfo& b = p_.bufs[static_cast<std::size_t>(r.buf)];
    return reinterpret_cast<uint8_t*>(const_cast<double*>(arena_.data())) + b.offset + r.off;
  }
  const float* wptr(int64_t off) const { return off < 0 ? nullptr : w_ + off; }

  // A float32 tensor into r (converted to r's dtype).
  void upload(const TRef& r, const Tensor& t) {
    ESM_REQUIRE(t.numel() == r.numel(), ErrorCode::ShapeMismatch, "upload: ", t.shape().str(), " into ",
                r.shape.str());
    const Tensor c = t.dtype() == DType::F32 ? t.contiguous() : t.to_float();
    const float* s = c.data<float>();
    if (r.dt == DT::F32) {
      std::memcpy(ptr(r), s, static_cast<std::size_t>(r.bytes()));
    } else if (r.dt == DT::F16) {
      dev::half_t* d = reinterpret_cast<dev::half_t*>(ptr(r));
      for (int64_t i = 0; i < r.numel(); ++i) d[i] = dev::float_to_half_rn(s[i]);
    } else {
      fail(ErrorCode::InvalidArgument, "upload: a uint8 buffer takes bytes");
    }
  }
  void upload_bytes(const TRef& r, const void* data, std::size_t bytes) {
    ESM_REQUIRE(static_cast<int64_t>(bytes) == r.bytes(), ErrorCode::ShapeMismatch, "upload: ", bytes,
                " bytes into a buffer of ", r.bytes());
    std::memcpy(ptr(r), data, bytes);
  }
  // r as a float32 tensor of r's shape.
  Tensor download(const TRef& r) const {
    Tensor t = Tensor::zeros(r.shape);
    float* d = t.data<float>();
    if (r.dt == DT::F32) {
      std::memcpy(d, ptr(r), static_cast<std::size_t>(r.bytes()));
    } else if (r.dt == DT::F16) {
      const dev::half_t* s = reinterpret_cast<const dev::half_t*>(ptr(r));
      for (int64_t i = 0; i < r.numel(); ++i) d[i] = dev::half_to_float(s[i]);
    } else {
      const uint8_t* s = ptr(r);
      for (int64_t i = 0; i < r.numel(); ++i) d[i] = s[i];
    }
    return t;
  }

  void run() {
    for (const Step& s : p_.steps) run_step(s);
  }

  void run_step(const Step& s) {
    if (s.op == Op::Convert) {
      convert(s);
      return;
    }
    DT dt = s.a.defined() ? s.a.dt : s.out.dt;
    if (s.op == Op::Normalize || s.op == Op::NcCorr) dt = s.out.dt;
    if (dt == DT::F16) run_t<dev::half_t>(s);
    else run_t<float>(s);
  }

 private:
  void convert(const Step& s) {
    const uint8_t* x = ptr(s.a);
    uint8_t* y = ptr(s.out);
    const int64_t n = s.count;
    using H = dev::half_t;
    if (s.a.dt == DT::F32 && s.out.dt == DT::F16)
      for_each(n, [&](int64_t i) { dev::convert_body(reinterpret_cast<const float*>(x), reinterpret_cast<H*>(y), i); });
    else if (s.a.dt == DT::F16 && s.out.dt == DT::F32)
      for_each(n, [&](int64_t i) { dev::convert_body(reinterpret_cast<const H*>(x), reinterpret_cast<float*>(y), i); });
    else
      std::memcpy(y, x, static_cast<std::size_t>(s.out.bytes()));
  }

  template <typename T>
  void run_t(const Step& s) {
    const T* a = reinterpret_cast<const T*>(ptr(s.a));
    const T* b = reinterpret_cast<const T*>(ptr(s.b));
    T* y = reinterpret_cast<T*>(ptr(s.out));
    const int64_t n = s.count;
    switch (s.op) {
      case Op::Conv: {
        dev::ConvPtrs p;
        p.x = a;
        p.w = wptr(s.w);
        p.bias = wptr(s.bias);
        p.y = y;
        p.res = ptr(s.res);
        p.scale = reinterpret_cast<const float*>(ptr(s.aux));
        conv_t<T>(p, s.conv, s.algo);
        break;
      }
      case Op::Binary: for_each(n, [&](int64_t i) { dev::binary_body(a, b, y, s.bin, i); }); break;
      case Op::Scale: for_each(n, [&](int64_t i) { dev::scale_body(a, y, s.scalar, i); }); break;
      case Op::Activation: for_each(n, [&](int64_t i) { dev::activation_body(a, y, s.act, i); }); break;
      case Op::LayerNorm: {
        const float* w = wptr(s.w);
        for_each(n, [&](int64_t i) { dev::layernorm_body(a, w, y, s.ln, i); });
        break;
      }
      case Op::PixelShuffle: for_each(n, [&](int64_t i) { dev::pixel_shuffle_body(a, y, s.ps, i); }); break;
      case Op::ChannelShuffle: for_each(n, [&](int64_t i) { dev::channel_shuffle_body(a, y, s.cs, i); }); break;
      case Op::Resize: for_each(n, [&](int64_t i) { dev::resize_body(a, y, s.rs, i); }); break;
      case Op::Concat: for_each(n, [&](int64_t i) { dev::concat_body(a, y, s.cc, i); }); break;
      case Op::Crop: for_each(n, [&](int64_t i) { dev::crop_body(a, y, s.cr, i); }); break;
      case Op::Pad2d: for_each(n, [&](int64_t i) { dev::pad2d_body(a, y, s.pd, i); }); break;
      case Op::Normalize: {
        const uint8_t* img = ptr(s.a);
        for_each(n, [&](int64_t i) { dev::normalize_body(img, y, s.nz, i); });
        break;
      }
      case Op::SePool: {
        float* mean = reinterpret_cast<float*>(ptr(s.out));
        const dev::SeDesc d = s.se;
#if defined(_OPENMP)
#pragma omp parallel for schedule(static)
#endif
        for (int64_t nc = 0; nc < n; ++nc) {
          float sm[dev::kSePoolThreads];
          for (int t = 0; t < dev::kSePoolThreads; ++t) sm[t] = dev::se_pool_partial(a, d, nc, t);
          for (int half = dev::kSePoolThreads / 2; half > 0; half >>= 1)
            for (int t = 0; t < dev::kSePoolThreads; ++t) dev::se_pool_tree(sm, t, half);
          mean[nc] = dev::se_pool_mean(sm, d);
        }
        break;
      }
      case Op::SeFc: {
        const float* mean = reinterpret_cast<const float*>(ptr(s.a));
        float* gate = reinterpret_cast<float*>(ptr(s.out));
        const dev::SeDesc d = s.se;
        std::vector<float> hidden(static_cast<std::size_t>(d.r));
        for (int nn = 0; nn < d.n; ++nn) {
          for (int r = 0; r < d.r; ++r)
            hidden[static_cast<std::size_t>(r)] = dev::se_hidden_body(mean, wptr(s.w), wptr(s.bias), d, nn, r);
          for (int c = 0; c < d.c; ++c)
            gate[int64_t(nn) * d.c + c] = dev::se_gate_body(hidden.data(), wptr(s.w2), wptr(s.b2), d, c);
        }
        break;
      }
      case Op::SeScale: {
        const float* gate = reinterpret_cast<const float*>(ptr(s.b));
        for_each(n, [&](int64_t i) { dev::se_scale_body(a, gate, y, s.se, i); });
        break;
      }
      case Op::Gwc: for_each(n, [&](int64_t i) { dev::gwc_body(a, b, y, s.cv, i); }); break;
      case Op::NcNormalize: {
        float* out = reinterpret_cast<float*>(ptr(s.out));
        for_each(n, [&](int64_t i) { dev::norm_corr_normalize_body(a, out, s.cv, i); });
        break;
      }
      case Op::NcCorr: {
        const float* nl = reinterpret_cast<const float*>(ptr(s.a));
        const float* nr = reinterpret_cast<const float*>(ptr(s.b));
        for_each(n, [&](int64_t i) { dev::norm_corr_body(nl, nr, y, s.cv, i); });
        break;
      }
      case Op::RegWeighted: {
        float* out = reinterpret_cast<float*>(ptr(s.out));
        for_each(n, [&](int64_t i) { dev::regression_weighted_body(a, out, s.rg, i); });
        break;
      }
      case Op::RegTopk: {
        float* out = reinterpret_cast<float*>(ptr(s.out));
        dev::SortItem* scratch = reinterpret_cast<dev::SortItem*>(ptr(s.aux));
        for_each(n, [&](int64_t i) { dev::regression_topk_body(a, out, scratch, s.rg, i); });
        break;
      }
      case Op::Convert: break;
    }
  }

  const plan::Plan& p_;
  const float* w_;
  std::vector<double> arena_;  // 8-byte aligned
};

}  // namespace host
}  // namespace cuda
}  // namespace esm
