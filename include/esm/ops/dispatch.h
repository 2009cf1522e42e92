// esm ops: the convolution dispatcher (path policy, path reporting, tracing).
//
// ops::conv2d / conv_transpose2d / conv3d / conv_transpose3d (the dispatch
// entry points the model calls) validate their arguments exactly as the
// reference paths do and then run the path chosen here.
//
// Path policy (which implementation runs):
//   PathPolicy::Auto            the fastest path that supports the parameters (default)
//   PathPolicy::ForceReference  always the scalar reference path (*_ref, the specification)
//   PathPolicy::ForceFast       always a fast path; throws esm::Error(Unsupported) if none
//                               supports the parameters (today every valid parameter set
//                               has one, so ForceFast == Auto)
// The effective policy of a call is the calling thread's override when one is
// active (ScopedPathPolicy), else the process-wide default (set_path_policy;
// initially read once from the environment variable ESM_CONV_PATH = "auto",
// "ref"/"reference" or "fast"; anything else or unset: Auto).
//
// Paths (ConvPath) and what they handle:
//   Reference        the *_ref loop (double accumulation)
//   Pointwise        conv2d/conv3d, every kernel dim 1, stride 1 (any padding; groups): GEMM on x
//                    as is, the padded border (zeros in, so act(bias) out) written directly
//   Gemm             any other conv2d/conv3d (any kernel, stride, padding, dilation, groups)
//                    except 2-d depthwise: implicit GEMM on a padded, stride-phase-split copy
//   Winograd         conv2d 3x3 / conv3d 3x3x3 (or 1x3x3), stride 1, dilation 1, groups 1 where
//                    winograd_worthwhile (Cin, Cout >= 8, enough output tiles per slice):
//                    Winograd F(2x2, 3x3) over (H, W), depth taps direct (simd/winograd.h)
//   Depthwise        conv2d with groups == Cin == Cout: direct SIMD kernel
//   TransposedPhase  every conv_transpose2d/3d: sub-pixel (stride phase) decomposition into
//                    stride-1 implicit GEMMs
//   Bf16Amx          under Precision::BF16 (below): an eligible conv (any fast path) in bfloat16 on AMX tiles
//   Bf16Avx512       the same on AVX512-BF16 dot products (CPUs without AMX)
// Fast paths accumulate in float32 (FMA) in a different order than the
// reference (double): results agree to ~1e-6 relative of the accumulated
// magnitude; see tests/test_ops_fast.cpp for the stated tolerance.
//
// Precision (which arithmetic the dense forward convs use):
//   Precision::FP32   float32 everywhere (default; results never depend on the bf16 code)
//   Precision::BF16   conv2d / conv3d with groups 1 that would run a fast path, with
//                     Cin >= kBf16MinChannels and Cout >= kBf16MinChannels (1x1: Cin >=
//                     kBf16MinPointwiseCin; bf16_conv_worthwhile), run in bfloat16
//                     (x and w rounded to bf16, float32 accumulation, float32 bias, activation
//                     and output; simd/bf16_conv.h) on the best kernel this machine has:
//                     AMX tiles (Bf16Amx), else AVX512-BF16 (Bf16Avx512: only on the convs
//                     where it beats float32, bf16_kernel_for), else float32 as with
//                     FP32 (the fallback). Depthwise and transposed convs, small convs and
//                     every non-conv op (cost volumes, regression, ...) stay float32.
//                     PathPolicy::ForceReference wins over BF16 (the reference is float32).
// The effective precision of a call is the calling thread's override (ScopedPrecision), else
// the process-wide default (set_precision; initially ESM_PRECISION = "fp32" or "bf16" from
// the environment, anything else or unset: FP32). Which bf16 kernel runs can be forced per
// thread with ScopedBf16Kernel (tests); forcing a kernel this machine lacks throws
// esm::Error(Unsupported) at the conv call; Bf16Kernel::None forces the float32 fallback.
//
// Reporting which path ran:
//   last_conv_path(op)          path of the calling thread's last call of `op` (None before any)
//   conv_path_count(op, path)   process-wide number of calls of `op` that ran `path`
//   reset_conv_path_counts()
//   set_conv_trace(fn, user)    fn(user, info) after every dispatched conv (any thread), with
//                               shapes, parameters, path and wall time; nullptr switches it off.
//                               Set it while no conv runs. conv_trace_on() says whether one is set.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/dispatch.h directly"
#endif

#include <atomic>
#include <chrono>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <string>

namespace esm {
namespace ops {

enum class PathPolicy : uint8_t { Auto = 0, ForceReference, ForceFast };
enum class ConvOp : uint8_t { Conv2d = 0, ConvTranspose2d, Conv3d, ConvTranspose3d };
// FusedPwDw: an inverted-residual block's 1x1 expansion + depthwise conv
// (+ projection) in one pass over row bands (ops/inverted_residual.h).
// FusedWinogradPw: a 3x3 Winograd conv + the 1x1 conv after it, the 1x1 conv
// run on each tile row as it is made (ops/conv_pair.h).
// PointwiseCat: a 1x1 conv of a channel concatenation, each channel read in
// place from its part (ops/conv_cat.h).
enum class ConvPath : uint8_t {
  None = 0,
  Reference,
  Pointwise,
  Gemm,
  Depthwise,
  TransposedPhase,
  Bf16Amx,
  Bf16Avx512,
  FusedPwDw,
  Winograd,
  FusedWinogradPw,
  PointwiseCat
};
constexpr int kNumConvOps = 4;
constexpr int kNumConvPaths = 12;
enum class Precision : uint8_t { FP32 = 0, BF16 };
// bf16 only for convs with at least this many input and output channels
// (the kernels pad Cin to 32 and Cout to 16: smaller convs gain nothing).
constexpr int64_t kBf16MinChannels = 8;
// 1x1(x1) convs only from this many input channels: with a short reduction
// (K = Cin) the bf16 path is bound by its input conversion and output
// epilogue and measured no faster than float32 (bench-layers --precision
// bf16: 0.2-1.1x below 128 input channels, 1.1-1.6x from 144 up; kernels
// > 1 tap: 1.4-8x).
constexpr int64_t kBf16MinPointwiseCin = 128;
// On AVX512-BF16 chosen automatically (bf16_kernel_for), the fewest input
// channels for bf16: 3-d convs (not those float32 runs by Winograd) ...
constexpr int64_t kBf16MinAvx512Cin3d = 64;
// ... 2-d convs that float32 runs by Winograd ...
constexpr int64_t kBf16MinAvx512CinWinograd2d = 64;
// ... and 2-d 1x1 stride-1 convs (float32's Pointwise path).
constexpr int64_t kBf16MinAvx512CinPointwise = 256;
// Whether bf16 pays for a groups-1 forward conv of this size (taps = kd*kh*kw).
inline bool bf16_conv_worthwhile(int64_t cin, int64_t cout, int64_t taps) {
  return cin >= kBf16MinChannels && cout >= kBf16MinChannels && (taps > 1 || cin >= kBf16MinPointwiseCin);
}

inline const char* precision_name(Precision p) { return p == Precision::BF16 ? "bf16" : "fp32"; }
// "fp32" / "bf16" -> Precision; throws esm::Error(InvalidArgument) naming `what` otherwise.
inline Precision parse_precision(const std::string& s, const char* what = "precision") {
  if (s == "fp32" || s == "float32") return Precision::FP32;
  if (s == "bf16" || s == "bfloat16") return Precision::BF16;
  fail(ErrorCode::InvalidArgument, what, " must be fp32 or bf16, got '", s, "'");
}

inline const char* path_policy_name(PathPolicy p) {
  switch (p) {
    case PathPolicy::Auto: return "auto";
    case PathPolicy::ForceReference: return "reference";
    case PathPolicy::ForceFast: return "fast";
  }
  return "?";
}
inline const char* conv_op_name(ConvOp op) {
  switch (op) {
    case ConvOp::Conv2d: return "conv2d";
    case ConvOp::ConvTranspose2d: return "conv_transpose2d";
    case ConvOp::Conv3d: return "conv3d";
    case ConvOp::ConvTranspose3d: return "conv_transpose3d";
  }
  return "?";
}
inline const char* conv_path_name(ConvPath p) {
  switch (p) {
    case ConvPath::None: return "none";
    case ConvPath::Reference: return "reference";
    case ConvPath::Pointwise: return "pointwise";
    case ConvPath::Gemm: return "gemm";
    case ConvPath::Depthwise: return "depthwise";
    case ConvPath::TransposedPhase: return "transposed-phase";
    case ConvPath::Bf16Amx: return "bf16-amx";
    case ConvPath::Bf16Avx512: return "bf16-avx512";
    case ConvPath::FusedPwDw: return "fused-pw-dw";
    case ConvPath::Winograd: return "winograd";
    case ConvPath::FusedWinogradPw: return "fused-winograd-pw";
    case ConvPath::PointwiseCat: return "pointwise-cat";
  }
  return "?";
}

// What a trace callback receives. Spatial arrays are (d, h, w); 2-d convs
// have d = 1 (kernel 1, stride 1, pad 0, dilation 1, output_pad 0).
struct ConvCallInfo {
  ConvOp op = ConvOp::Conv2d;
  ConvPath path = ConvPath::None;
  Shape x, w, y;
  int stride[3] = {1, 1, 1}, pad[3] = {0, 0, 0}, dilation[3] = {1, 1, 1}, output_pad[3] = {0, 0, 0};
  int groups = 1;
  Activation act = Activation::None;
  bool has_bias = false;
  double seconds = 0;  // wall time of the op itself
  int64_t macs = 0;    // multiply-accumulates the op performs (dense count, as the reference)
};
using ConvTraceFn = void (*)(void* user, const ConvCallInfo& info);

namespace detail {

struct DispatchState {
  std::atomic<int> policy{-1};  // -1: not yet read from the environment
  std::atomic<int> precision{-1};  // -1: not yet read from the environment
  std::atomic<int> fusion{-1};     // -1: not yet read from the environment
  std::atomic<int> winograd{-1};   // -1: not yet read from the environment
  std::atomic<uint64_t> counts[kNumConvOps][kNumConvPaths];
  std::atomic<ConvTraceFn> trace{nullptr};
  std::atomic<void*> trace_user{nullptr};
  DispatchState() {
    for (auto& row : counts)
      for (auto& c : row) c.store(0);
  }
};
inline DispatchState& dispatch_state() {
  static DispatchState s;
  return s;
}
inline int& thread_policy_override() {  // -1: none
  thread_local int p = -1;
  return p;
}
inline int& thread_precision_override() {  // -1: none
  thread_local int p = -1;
  return p;
}
inline int& thread_fusion_override() {  // -1: none
  thread_local int f = -1;
  return f;
}
// ESM_FUSION=0 (or off, no) turns the fused paths off (the backbone's blocks,
// ops/inverted_residual.h; the ESM 3x3 + 1x1 pair, ops/conv_pair.h; the 1x1
// conv of a concatenation on its parts, ops/conv_cat.h); anything else or unset: on.
// An on/off switch from the environment variable `name`: "1", "on", "yes"
// switch it on, "0", "off", "no" off; unset or anything else: default_on.
inline bool env_switch(const char* name, bool default_on) {
  const char* e = std::getenv(name);
  if (e == nullptr) return default_on;
  if (std::strcmp(e, "1") == 0 || std::strcmp(e, "on") == 0 || std::strcmp(e, "yes") == 0) return true;
  if (std::strcmp(e, "0") == 0 || std::strcmp(e, "off") == 0 || std::strcmp(e, "no") == 0) return false;
  return default_on;
}
inline int fusion_from_env() { return env_switch("ESM_FUSION", true) ? 1 : 0; }
inline int& thread_winograd_override() {  // -1: none
  thread_local int f = -1;
  return f;
}
// ESM_WINOGRAD=0 (or off, no) turns the Winograd path off; anything else or unset: on.
inline int winograd_from_env() { return env_switch("ESM_WINOGRAD", true) ? 1 : 0; }
inline int& thread_bf16_kernel_override() {  // -1: none (best available)
  thread_local int k = -1;
  return k;
}
inline Precision precision_from_env() {
  const char* e = std::getenv("ESM_PRECISION");
  if (e && (std::strcmp(e, "bf16") == 0 || std::strcmp(e, "bfloat16") == 0)) return Precision::BF16;
  return Precision::FP32;
}
inline ConvPath* thread_last_paths() {
  thread_local ConvPath last[kNumConvOps] = {ConvPath::None, ConvPath::None, ConvPath::None, ConvPath::None};
  return last;
}
inline PathPolicy policy_from_env() {
  const char* e = std::getenv("ESM_CONV_PATH");
  if (!e) return PathPolicy::Auto;
  if (std::strcmp(e, "ref") == 0 || std::strcmp(e, "reference") == 0) return PathPolicy::ForceReference;
  if (std::strcmp(e, "fast") == 0) return PathPolicy::ForceFast;
  return PathPolicy::Auto;
}

// A process-wide setting kept in `st` (-1: not yet read from the environment);
// the first read takes `from_env()`.
template <class FromEnv>
inline int process_setting(std::atomic<int>& st, FromEnv from_env) {
  int v = st.load();
  if (v < 0) {
    int expected = -1;
    st.compare_exchange_strong(expected, int(from_env()));
    v = st.load();
  }
  return v;
}

// An on/off switch: the thread's override (-1: none), else the process-wide
// setting `st` (first read from the environment by `from_env`).
inline bool switch_on(int thread_override, std::atomic<int>& st, int (*from_env)()) {
  if (thread_override >= 0) return thread_override != 0;
  return process_setting(st, from_env) != 0;
}

// Overrides a thread_local setting (`slot`, -1 = none) for the lifetime of the
// object; nests.
class ScopedThreadSetting {
 public:
  ScopedThreadSetting(int& slot, int value) : slot_(slot), saved_(slot) { slot_ = value; }
  ~ScopedThreadSetting() { slot_ = saved_; }
  ScopedThreadSetting(const ScopedThreadSetting&) = delete;
  ScopedThreadSetting& operator=(const ScopedThreadSetting&) = delete;

 private:
  int& slot_;
  int saved_;
};

}  // namespace detail

// Process-wide default policy.
inline void set_path_policy(PathPolicy p) { detail::dispatch_state().policy.store(int(p)); }
inline PathPolicy default_path_policy() {
  return PathPolicy(detail::process_setting(detail::dispatch_state().policy, detail::policy_from_env));
}
// The policy a call on this thread uses now.
inline PathPolicy path_policy() {
  const int o = detail::thread_policy_override();
  return o >= 0 ? PathPolicy(o) : default_path_policy();
}

// Overrides the policy on the calling thread for the lifetime of the object (nests).
class ScopedPathPolicy : detail::ScopedThreadSetting {
 public:
  explicit ScopedPathPolicy(PathPolicy p) : ScopedThreadSetting(detail::thread_policy_override(), int(p)) {}
};

// Process-wide default precision, and the effective one of this thread.
inline void set_precision(Precision p) { detail::dispatch_state().precision.store(int(p)); }
inline Precision default_precision() {
  return Precision(detail::process_setting(detail::dispatch_state().precision, detail::precision_from_env));
}
inline Precision precision() {
  const int o = detail::thread_precision_override();
  return o >= 0 ? Precision(o) : default_precision();
}

// Fused multi-conv paths (ops/inverted_residual.h): on by default; off gives
// the separate per-conv paths (same results bit for bit; for comparisons).
inline void set_fusion(bool on) { detail::dispatch_state().fusion.store(on ? 1 : 0); }
inline bool fusion_enabled() {
  return detail::switch_on(detail::thread_fusion_override(), detail::dispatch_state().fusion, detail::fusion_from_env);
}
class ScopedFusion : detail::ScopedThreadSetting {
 public:
  explicit ScopedFusion(bool on) : ScopedThreadSetting(detail::thread_fusion_override(), on ? 1 : 0) {}
};

// The Winograd path (simd/winograd.h): on by default; off runs its convs on
// the implicit GEMM (Gemm) instead (results then differ by float32 rounding
// only; for comparisons and for tests that reach the GEMM on large 3x3 convs).
inline void set_winograd(bool on) { detail::dispatch_state().winograd.store(on ? 1 : 0); }
inline bool winograd_enabled() {
  return detail::switch_on(detail::thread_winograd_override(), detail::dispatch_state().winograd,
                           detail::winograd_from_env);
}
class ScopedWinograd : detail::ScopedThreadSetting {
 public:
  explicit ScopedWinograd(bool on) : ScopedThreadSetting(detail::thread_winograd_override(), on ? 1 : 0) {}
};

// Overrides the precision on the calling thread for the lifetime of the object (nests).
class ScopedPrecision : detail::ScopedThreadSetting {
 public:
  explicit ScopedPrecision(Precision p) : ScopedThreadSetting(detail::thread_precision_override(), int(p)) {}
};

// The bf16 kernel BF16 convs use on this thread: the ScopedBf16Kernel override, else the
// best this machine has (simd::best_bf16_kernel).
inline simd::Bf16Kernel bf16_kernel() {
  const int o = detail::thread_bf16_kernel_override();
  return o >= 0 ? simd::Bf16Kernel(o) : simd::best_bf16_kernel();
}
class ScopedBf16Kernel : detail::ScopedThreadSetting {
 public:
  explicit ScopedBf16Kernel(simd::Bf16Kernel k) : ScopedThreadSetting(detail::thread_bf16_kernel_override(), int(k)) {}
};

// The calling thread's overrides (policy, precision, fusion, Winograd, bf16 kernel),
// captured to be applied in another thread that works for it (the model's
// left/right feature branches, model/esmstereo.h): that thread's convs then
// run as the caller's would.
struct ThreadSettings {
  int policy = -1, precision = -1, fusion = -1, winograd = -1, bf16_kernel = -1;
  static ThreadSettings current() {
    ThreadSettings t;
    t.policy = detail::thread_policy_override();
    t.precision = detail::thread_precision_override();
    t.fusion = detail::thread_fusion_override();
    t.winograd = detail::thread_winograd_override();
    t.bf16_kernel = detail::thread_bf16_kernel_override();
    return t;
  }
};
// Applies captured ThreadSettings on the calling thread for the lifetime of the object.
class ScopedThreadSettings {
 public:
  explicit ScopedThreadSettings(const ThreadSettings& t)
      : policy_(detail::thread_policy_override(), t.policy),
        precision_(detail::thread_precision_override(), t.precision),
        fusion_(detail::thread_fusion_override(), t.fusion),
        winograd_(detail::thread_winograd_override(), t.winograd),
        bf16_kernel_(detail::thread_bf16_kernel_override(), t.bf16_kernel) {}

 private:
  detail::ScopedThreadSetting policy_, precision_, fusion_, winograd_, bf16_kernel_;
};

// Whether a forward conv with this (validated) geometry runs in bf16 when the
// precision is BF16 and a bf16 kernel is available (see "Precision" above).
inline bool bf16_conv_eligible(ConvOp op, const detail::ConvGeom& g) {
  if (op != ConvOp::Conv2d && op != ConvOp::Conv3d) return false;
  return g.groups == 1 && bf16_conv_worthwhile(g.cin, g.cout, g.k[0] * g.k[1] * g.k[2]);  // never depthwise
}

// A conv's weights packed for the bf16 kernels (simd::pack_bf16_weights), made
// the first time a bf16 kernel runs the conv and then reused, so that a conv
// that stays float32 never packs any. A copy shares the packing made before
// it (later ones are its own). Safe when two threads run the conv at once
// (the paired feature branches share the backbone): the pointer is read and
// published atomically, a thread that loses the race drops its own packing,
// and once published the packing is never replaced, so a pointer to it stays
// valid while the cache lives. Assigning to a cache that another thread is
// running is not supported (as for the conv's other members).
class Bf16WeightCache {
 public:
  Bf16WeightCache() = default;
  Bf16WeightCache(const Bf16WeightCache& o) : packed_(std::atomic_load(&o.packed_)) {}
  Bf16WeightCache& operator=(const Bf16WeightCache& o) {
    if (this != &o) std::atomic_store(&packed_, std::atomic_load(&o.packed_));
    return *this;
  }
  // Starts from weights packed elsewhere (tests).
  explicit Bf16WeightCache(std::shared_ptr<const simd::Bf16Weights> packed) : packed_(std::move(packed)) {}
  // The packing of w: [cout, cin, taps...] (float32, the conv's weights),
  // kept alive by the cache and by `keep`. A shape other than the cached
  // one gets a packing of its own for this call, held by `keep` only.
  const simd::Bf16Weights* get(const float* w, int64_t cout, int64_t cin, int64_t taps,
                               std::shared_ptr<const simd::Bf16Weights>& keep) const {
    auto fits = [&](const simd::Bf16Weights& p) { return p.cout == cout && p.cin == cin && p.taps == taps; };
    keep = std::atomic_load(&packed_);
    if (keep && fits(*keep)) return keep.get();
    std::shared_ptr<const simd::Bf16Weights> fresh = simd::pack_bf16_weights(w, cout, cin, taps);
    if (!keep) {
      std::shared_ptr<const simd::Bf16Weights> expected;
      if (!std::atomic_compare_exchange_strong(&packed_, &expected, fresh) && fits(*expected)) {
        keep = expected;  // another thread published first
        return keep.get();
      }
    }
    keep = fresh;
    return keep.get();
  }
  // The packing, or nullptr before the first bf16 run.
  const simd::Bf16Weights* packed() const { return std::atomic_load(&packed_).get(); }

 private:
  mutable std::shared_ptr<const simd::Bf16Weights> packed_;
};

// The bf16 kernel an eligible conv (bf16_conv_eligible) runs on under Precision::BF16, whose
// float32 fast path would be `fp32_path`; None: it stays float32. A kernel forced with
// ScopedBf16Kernel runs every eligible conv (tests reach it that way). Chosen automatically:
//   - AMX wherever eligible (its tiles peaked at ~14x the FMA rate, bench/RESULTS.md);
//   - AVX512-BF16 (register-only peak 1.47x the FMA peak, 0.85 vs 0.58 TFLOP/s on 2 Zen 5
//     threads) only on the kinds of conv that measured faster than float32 in (nearly)
//     every one of five runs of bench-layers --precision bf16 (2 threads, weights packed
//     once, 2026-12-24 20:00 UTC, a busy host; bf16 / fp32 speedup, range over the runs):
//       2-d convs not run by Winograd (32->48 s2: 1.12-1.40x);
//       2-d Winograd convs from 64 input channels (64->32 1.05-1.31x, 96->64 1.09-1.27x,
//         136->64 1.00-1.08x, 160->64 1.15-1.30x, 96->96 1.09-1.35x, 240->240 1.09-1.36x;
//         below: 48->48 0.76-0.99x, 40->40 0.63-0.73x, 16->24 0.63-0.93x);
//       2-d 1x1 stride-1 convs from 256 input channels (288->48 0.75-1.31x, 384->64
//         0.89-1.49x, 528->88 1.00-1.47x, 720->120 1.19-1.60x, 1248->208 1.49-1.96x;
//         below: 208->1248 0.92-1.44x, 144->24 0.46-0.80x, and the 192->32 / 192->64
//         projections of S, not measured), but only outside a fused inverted residual
//         block, which stays fused in float32 (bf16_pointwise_unfuses); other 1x1 convs
//         (stride 2, 1x1x1) stay float32;
//       3-d convs from 64 input channels that float32 does not run by Winograd (72->72:
//         1.28-1.42x; every 3-d Winograd conv and the narrow 3-d ones: 0.23-0.94x).
inline simd::Bf16Kernel bf16_kernel_for(ConvOp op, ConvPath fp32_path, const detail::ConvGeom& g) {
  if (detail::thread_bf16_kernel_override() >= 0) return bf16_kernel();
  const simd::Bf16Kernel k = simd::best_bf16_kernel();
  if (k != simd::Bf16Kernel::Avx512Bf16) return k;
  const int64_t taps = g.k[0] * g.k[1] * g.k[2];
  const bool three_d = op == ConvOp::Conv3d && g.k[0] > 1;
  bool wins;
  if (taps == 1) wins = op == ConvOp::Conv2d && fp32_path == ConvPath::Pointwise && g.cin >= kBf16MinAvx512CinPointwise;
  else if (three_d) wins = fp32_path != ConvPath::Winograd && g.cin >= kBf16MinAvx512Cin3d;
  else if (fp32_path == ConvPath::Winograd) wins = g.cin >= kBf16MinAvx512CinWinograd2d;
  else wins = true;
  return wins ? k : simd::Bf16Kernel::None;
}

// Whether a conv with this (validated) geometry, whose float32 path is
// `fp32_path`, runs in bf16 now (the current precision and bf16 kernel).
inline bool conv_runs_bf16(ConvOp op, ConvPath fp32_path, const detail::ConvGeom& g) {
  return fp32_path != ConvPath::Reference && precision() == Precision::BF16 && bf16_conv_eligible(op, g) &&
         bf16_kernel_for(op, fp32_path, g) != simd::Bf16Kernel::None;
}

// Whether a groups-1 1x1 conv2d with these channels runs in bf16 under
// Precision::BF16 when it runs on its own.
inline bool bf16_pointwise_runs(int64_t cin, int64_t cout) {
  if (precision() != Precision::BF16 || !bf16_conv_worthwhile(cin, cout, 1)) return false;
  detail::ConvGeom g;
  g.cin = cin, g.cout = cout;
  return bf16_kernel_for(ConvOp::Conv2d, ConvPath::Pointwise, g) != simd::Bf16Kernel::None;
}

// Whether a fused inverted residual block with this 1x1 conv runs unfused so that the conv
// runs in bf16 (inverted_residual_fusable): with AMX or a forced kernel, yes; with
// AVX512-BF16 chosen automatically, no: the fused float32 block never writes its expanded
// tensor, and bf16 gains 1.5x at most on such a conv. (At KITTI size no fused block of the
// shipped networks has a 1x1 conv that wide: M and L's blocks have squeeze-excitation, so
// their projections always run on their own; this matters for S on larger inputs.)
inline bool bf16_pointwise_unfuses(int64_t cin, int64_t cout) {
  if (!bf16_pointwise_runs(cin, cout)) return false;
  return detail::thread_bf16_kernel_override() >= 0 || simd::best_bf16_kernel() != simd::Bf16Kernel::Avx512Bf16;
}

inline ConvPath last_conv_path(ConvOp op) { return detail::thread_last_paths()[int(op)]; }
inline uint64_t conv_path_count(ConvOp op, ConvPath p) {
  return detail::dispatch_state().counts[int(op)][int(p)].load();
}
inline void reset_conv_path_counts() {
  for (auto& row : detail::dispatch_state().counts)
    for (auto& c : row) c.store(0);
}
inline bool conv_trace_on() { return detail::dispatch_state().trace.load() != nullptr; }
inline void set_conv_trace(ConvTraceFn fn, void* user = nullptr) {
  detail::dispatch_state().trace_user.store(user);
  detail::dispatch_state().trace.store(fn);
}

// The fast path the dispatcher runs for a (validated) geometry; None when no
// fast path supports it.
inline ConvPath fast_conv_path(ConvOp op, const detail::ConvGeom& g) {
  if (op == ConvOp::ConvTranspose2d || op == ConvOp::ConvTranspose3d) return ConvPath::TransposedPhase;
  const bool two_d = g.k[0] == 1 && g.in[0] == 1 && g.out[0] == 1;
  if (op == ConvOp::Conv2d && two_d && g.groups == g.cin && g.cout == g.cin) return ConvPath::Depthwise;
  bool pointwise = true;
  for (int d = 0; d < 3; ++d)
    if (g.k[d] != 1 || g.stride[d] != 1) pointwise = false;
  if (pointwise) return ConvPath::Pointwise;
  if ((op == ConvOp::Conv2d || op == ConvOp::Conv3d) && simd::winograd_supported(g) && simd::winograd_worthwhile(g) &&
      winograd_enabled()) return ConvPath::Winograd;
  return ConvPath::Gemm;
}

// The path a call with these parameters takes under `policy`.
inline ConvPath select_conv_path(ConvOp op, const detail::ConvGeom& g, PathPolicy policy) {
  if (policy == PathPolicy::ForceReference) return ConvPath::Reference;
  const ConvPath f = fast_conv_path(op, g);
  if (f == ConvPath::None) {
    ESM_REQUIRE(policy != PathPolicy::ForceFast, ErrorCode::Unsupported, conv_op_name(op),
                ": no fast path supports these parameters (path policy ForceFast)");
    return ConvPath::Reference;
  }
  return f;
}

namespace detail {

inline int64_t conv_macs(ConvOp op, const ConvGeom& g) {
  const int64_t kk = g.k[0] * g.k[1] * g.k[2];
  const bool tr = op == ConvOp::ConvTranspose2d || op == ConvOp::ConvTranspose3d;
  if (tr) return g.n * g.cin * g.in[0] * g.in[1] * g.in[2] * (g.cout / g.groups) * kk;
  return g.n * g.cout * g.out[0] * g.out[1] * g.out[2] * (g.cin / g.groups) * kk;
}

inline void run_fast_conv(ConvPath path, const float* x, const float* w, const float* b, float* y, const ConvGeom& g,
                          Activation act) {
  switch (path) {
    case ConvPath::Pointwise: simd::conv_pointwise(x, w, b, y, g, act); break;
    case ConvPath::Gemm: simd::conv_forward_gemm(x, w, b, y, g, act); break;
    case ConvPath::Depthwise: simd::conv_depthwise2d(x, w, b, y, g, act); break;
    case ConvPath::Winograd: simd::conv_winograd(x, w, b, y, g, act); break;
    case ConvPath::TransposedPhase: simd::conv_transpose_phase(x, w, b, y, g, act); break;
    default: ESM_CHECK(false);
  }
}

// Shared tail of the four dispatchers: geometry validated, y checked.
// `bf16w`: where the conv keeps its weights packed for the bf16 kernels
// (nullptr: packed for this call only, when it runs in bf16).
template <typename RefFn>
inline void dispatch_conv(ConvOp op, const Tensor& x, const Tensor& w, const Tensor* bias, Tensor& y,
                          const ConvGeom& g, Activation act, const int* out_pad, RefFn&& ref,
                          const Bf16WeightCache* bf16w = nullptr) {
  ConvPath path = select_conv_path(op, g, path_policy());
  simd::Bf16Kernel kern = simd::Bf16Kernel::None;
  if (conv_runs_bf16(op, path, g)) {
    kern = bf16_kernel_for(op, path, g);
    ESM_REQUIRE(simd::bf16_kernel_available(kern), ErrorCode::Unsupported, conv_op_name(op), ": bf16 kernel ",
                simd::bf16_kernel_name(kern), " forced, but this machine lacks it (CPU features: ",
                simd::cpu_features().str(), ")");
    if (kern == simd::Bf16Kernel::Amx) path = ConvPath::Bf16Amx;
    else if (kern == simd::Bf16Kernel::Avx512Bf16) path = ConvPath::Bf16Avx512;
  }
  const ConvTraceFn trace = dispatch_state().trace.load();
  std::chrono::steady_clock::time_point t0;
  if (trace) t0 = std::chrono::steady_clock::now();
  if (path == ConvPath::Reference) {
    ref();
  } else if (path == ConvPath::Bf16Amx || path == ConvPath::Bf16Avx512) {
    if (y.numel() > 0) {
      const int64_t taps = g.k[0] * g.k[1] * g.k[2];
      const Bf16WeightCache local;
      std::shared_ptr<const simd::Bf16Weights> keep;
      const simd::Bf16Weights* packed = (bf16w ? *bf16w : local).get(w.data<float>(), g.cout, g.cin, taps, keep);
      simd::conv_forward_bf16(x.data<float>(), *packed, bias ? bias->data<float>() : nullptr, y.data<float>(), g, act,
                              kern);
    }
  } else if (y.numel() > 0) {
    run_fast_conv(path, x.data<float>(), w.data<float>(), bias ? bias->data<float>() : nullptr, y.data<float>(), g,
                  act);
  }
  thread_last_paths()[int(op)] = path;
  dispatch_state().counts[int(op)][int(path)].fetch_add(1, std::memory_order_relaxed);
  if (trace) {
    ConvCallInfo info;
    info.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    info.op = op;
    info.path = path;
    info.x = x.shape();
    info.w = w.shape();
    info.y = y.shape();
    for (int d = 0; d < 3; ++d) {
      info.stride[d] = int(g.stride[d]);
      info.pad[d] = int(g.pad[d]);
      info.dilation[d] = int(g.dil[d]);
      info.output_pad[d] = out_pad ? out_pad[d] : 0;
    }
    info.groups = int(g.groups);
    info.act = act;
    info.has_bias = bias != nullptr;
    info.macs = conv_macs(op, g);
    trace(dispatch_state().trace_user.load(), info);
  }
}

inline void conv2d_dispatch(const Tensor& x, const Tensor& w, const Tensor* bias, Tensor& y, const Conv2dParams& p,
                            const Bf16WeightCache* bf16w) {
  const char* op = "conv2d";
  require_f32(x, 4, op, "x");
  require_f32(w, 4, op, "weight");
  const Shape out = conv2d_output_shape(x.shape(), w.shape(), p);
  conv_check_bias(bias, w.dim(0), op);
  require_out(y, out, op);
  const ConvGeom g = conv2d_geom(x.shape(), w.shape(), out, p);
  dispatch_conv(ConvOp::Conv2d, x, w, bias, y, g, p.act, nullptr, [&] { conv2d_ref(x, w, bias, y, p); }, bf16w);
}
inline void conv2d_dispatch(const Tensor& x, const Tensor& w, const Tensor* bias, Tensor& y, const Conv2dParams& p) {
  conv2d_dispatch(x, w, bias, y, p, nullptr);
}

inline void conv_transpose2d_dispatch(const Tensor& x, const Tensor& w, const Tensor* bias, Tensor& y,
                                      const ConvTranspose2dParams& p) {
  const char* op = "conv_transpose2d";
  require_f32(x, 4, op, "x");
  require_f32(w, 4, op, "weight");
  const Shape out = conv_transpose2d_output_shape(x.shape(), w.shape(), p);
  conv_check_bias(bias, out[1], op);
  require_out(y, out, op);
  const ConvGeom g = conv2d_geom(x.shape(), w.shape(), out, p);
  const int opad[3] = {0, p.output_pad_h, p.output_pad_w};
  dispatch_conv(ConvOp::ConvTranspose2d, x, w, bias, y, g, p.act, opad,
                [&] { conv_transpose2d_ref(x, w, bias, y, p); });
}

inline void conv3d_dispatch(const Tensor& x, const Tensor& w, const Tensor* bias, Tensor& y, const Conv3dParams& p,
                            const Bf16WeightCache* bf16w) {
  const char* op = "conv3d";
  require_f32(x, 5, op, "x");
  require_f32(w, 5, op, "weight");
  const Shape out = conv3d_output_shape(x.shape(), w.shape(), p);
  conv_check_bias(bias, w.dim(0), op);
  require_out(y, out, op);
  const ConvGeom g = conv3d_geom(x.shape(), w.shape(), out, p);
  dispatch_conv(ConvOp::Conv3d, x, w, bias, y, g, p.act, nullptr, [&] { conv3d_ref(x, w, bias, y, p); }, bf16w);
}
inline void conv3d_dispatch(const Tensor& x, const Tensor& w, const Tensor* bias, Tensor& y, const Conv3dParams& p) {
  conv3d_dispatch(x, w, bias, y, p, nullptr);
}

inline void conv_transpose3d_dispatch(const Tensor& x, const Tensor& w, const Tensor* bias, Tensor& y,
                                      const ConvTranspose3dParams& p) {
  const char* op = "conv_transpose3d";
  require_f32(x, 5, op, "x");
  require_f32(w, 5, op, "weight");
  const Shape out = conv_transpose3d_output_shape(x.shape(), w.shape(), p);
  conv_check_bias(bias, out[1], op);
  require_out(y, out, op);
  const ConvGeom g = conv3d_geom(x.shape(), w.shape(), out, p);
  const int opad[3] = {p.output_pad_d, p.output_pad_h, p.output_pad_w};
  dispatch_conv(ConvOp::ConvTranspose3d, x, w, bias, y, g, p.act, opad,
                [&] { conv_transpose3d_ref(x, w, bias, y, p); });
}

}  // namespace detail
}  // namespace ops
}  // namespace esm
