// esm: the public inference API.
//
//   esm::Model m = esm::Model::load("esmstereo_l_gwc.esmw");
//   esm::Disparity d = m.infer(left, right);   // 8-bit images, same size
//   float px = d.at(x, y);                     // disparity in pixels
//
// infer() converts to RGB float (x / 255, ImageNet mean/std), pads the top
// and right with zeros (after normalisation) to multiples of 32, runs the
// network and crops the result back to the input size.
//
// Buffers: activations come from an esm::Arena owned by the Model, planned
// from the tensor lifetimes of the first run at a resolution (core/arena.h:
// it holds about the peak of simultaneously live activations: 52 MB for
// S-gwc and 125 MB for L-gwc at KITTI's 1242x375), and the padded input
// tensors are kept. After the first call at a resolution, infer(left,
// right, d) with a reused Disparity allocates nothing at all (no heap
// allocation: tests/test_memory.cpp); infer(left, right) allocates only the
// returned map. Kept stages (deep copies) and a profiler allocate.
//
// Threads: separate Models share no mutable state, so two Models may run in
// two threads at the same time (each op also uses OpenMP inside). One Model
// may be called from several threads too: infer(), infer_tensor() and
// infer_tensor_from_init() take a mutex inside the Model, so concurrent
// calls run one after the other (same results as sequential calls, no
// speed-up: use one Model per thread for that). The setters
// (set_keep_stages, set_profiler, set_max_pixels) and stages() are not
// synchronised: call them while no inference is running.
//
// Limits: infer() refuses (ResourceLimit, before allocating anything) an
// input whose padded size exceeds max_pixels() -- default
// kDefaultMaxPixels = 8 Mpx (8388608; a 3840x2160 frame pads to 3840x2176
// and fits). Activations take roughly 2 KB (S), 4 KB (M) and 6 KB (L) per
// padded pixel, so the default bounds them to ~16-50 GB; lower it with
// set_max_pixels(n) on small machines, set_max_pixels(0) removes the limit.
// The same limit applies to infer_tensor().
//
// Small images: any size from 1x1 up is accepted. The 1/16 cost volume of S
// needs a padded input of at least 64x64 (M and L: 32x32), so infer() pads
// small images further (zeros, top and right, as always) and crops back.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/model/api.h directly"
#endif

#include <algorithm>
#include <cstdint>
#include <cstdlib>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <utility>
#include <vector>

namespace esm {

// Images: esm::Image (esm/io/image.h), 8-bit interleaved HWC; channels
// 1 = grey (replicated to RGB), 3 = RGB, 4 = RGBA (alpha ignored).

// A disparity map in pixels at the input resolution, row-major.
struct Disparity {
  int width = 0, height = 0;
  std::vector<float> values;
  float at(int x, int y) const {
    ESM_REQUIRE(x >= 0 && x < width && y >= 0 && y < height, ErrorCode::InvalidArgument, "Disparity::at(", x, ", ",
                y, ") outside the ", width, "x", height, " map");
    return values[static_cast<std::size_t>(y) * static_cast<std::size_t>(width) + static_cast<std::size_t>(x)];
  }
};

namespace detail {

// ImageNet normalisation of one 8-bit image into rows [top, top + h) and
// columns [0, w) of a zero-filled [1, 3, Hp, Wp] tensor, in float32 as
// torchvision does it: (p / 255 - mean) / std.
inline void normalise_into(const Image& img, Tensor& t, int64_t top) {
  static const float kMean[3] = {0.485f, 0.456f, 0.406f};
  static const float kStd[3] = {0.229f, 0.224f, 0.225f};
  const int64_t H = t.dim(2), W = t.dim(3);
  float* p = t.data<float>();
  std::fill(p, p + t.numel(), 0.0f);
  const int ch = img.channels;
  for (int c = 0; c < 3; ++c) {
    const int src_c = ch == 1 ? 0 : c;
    float* plane = p + c * H * W;
    for (int y = 0; y < img.height; ++y) {
      const uint8_t* row = img.pixels.data() + static_cast<std::size_t>(y) * static_cast<std::size_t>(img.width) * ch;
      float* out = plane + (top + y) * W;
      for (int x = 0; x < img.width; ++x) {
        const float v = static_cast<float>(row[static_cast<std::size_t>(x) * ch + src_c]) / 255.0f;
        out[x] = (v - kMean[c]) / kStd[c];
      }
    }
  }
}

inline void check_image(const Image& img, const char* which) {
  ESM_REQUIRE(img.width > 0 && img.height > 0, ErrorCode::InvalidArgument, which, " image is empty (", img.width,
              "x", img.height, ")");
  ESM_REQUIRE(img.channels == 1 || img.channels == 3 || img.channels == 4, ErrorCode::InvalidArgument, which,
              " image has ", img.channels, " channels; supported: 1 (grey), 3 (RGB), 4 (RGBA)");
  const uint64_t need = uint64_t(img.width) * uint64_t(img.height) * uint64_t(img.channels);
  ESM_REQUIRE(img.pixels.size() == need, ErrorCode::InvalidArgument, which, " image holds ", img.pixels.size(),
              " bytes, expected ", need, " for ", img.width, "x", img.height, "x", img.channels);
}

inline int64_t round_up32(int64_t v) { return (v + 31) / 32 * 32; }

// The smallest padded side the network runs at: S's 1/16 cost volume needs
// at least 4 cells (its 5x5 convolutions pad by 1), so S needs 64, M and L 32.
inline int64_t min_padded_side(Variant v) { return v == Variant::S ? 64 : 32; }

// ESM_PAIR_PARALLEL=0 (or off, no) turns Model::set_pair_parallel's default off.
inline bool pair_parallel_from_env() { return ops::detail::env_switch("ESM_PAIR_PARALLEL", true); }

}  // namespace detail

class Model {
 public:
  // A weight file: an .esmw (variant and cost volume read from the file),
  // or a PyTorch checkpoint (.ckpt/.pth, the reference training scripts'
  // format), converted on the fly with the variant inferred from its keys.
  static Model load(const std::string& path) {
    if (!looks_like_esmw(path)) {
      ConvertedWeights cw = convert_checkpoint_file(path);
      std::map<std::string, Tensor> w;
      for (auto& kv : cw.tensors) w[kv.first] = kv.second;
      return from_weights(cw.config, std::move(w));
    }
    return load_esmw_file(path);
  }

  // An .esmw weight file only.
  static Model load_esmw_file(const std::string& esmw_path) {
    // One read: the file's format and checksums are validated here...
    WeightFile wf = load_esmw(esmw_path, nullptr);
    const ModelConfig cfg = wf.config();
    std::vector<TensorSpec> expect = model::model_param_specs(cfg);
    for (auto& kv : wf.tensors())  // int64 BatchNorm counters are allowed, and ignored
      if (model::WeightStore::ends_with(kv.first, "num_batches_tracked")) expect.push_back({kv.first, kv.second.shape()});
    // ...then the tensor list is checked against the variant's spec (same bytes, no second read).
    try {
      wf = load_esmw_from_memory(wf.buffer(), &expect);
    } catch (const Error& e) {
      throw Error(e.code(), "ESMW file '" + esmw_path + "' (" + cfg.name() + "): " + e.what());
    }
    std::map<std::string, Tensor> w;
    for (const TensorSpec& s : expect) w[s.name] = wf.get_float(s.name);
    return from_weights(cfg, std::move(w));
  }

  // Float32 weights by state-dict name (a leading `module.` is stripped).
  // Every entry of model_param_specs(cfg) must be present with its shape;
  // others (e.g. num_batches_tracked) are ignored.
  static Model from_weights(const ModelConfig& cfg, std::map<std::string, Tensor> weights) {
    std::map<std::string, Tensor> w;
    for (auto& kv : weights) {
      std::string name = kv.first;
      if (name.compare(0, 7, "module.") == 0) name = name.substr(7);
      w[name] = std::move(kv.second);
    }
    std::map<std::string, Tensor> used;
    for (const TensorSpec& s : model::model_param_specs(cfg)) {
      auto it = w.find(s.name);
      ESM_REQUIRE(it != w.end(), ErrorCode::Format, "weights: missing tensor '", s.name, "' of the ",
                  cfg.name(), " model");
      ESM_REQUIRE(it->second.shape() == s.shape, ErrorCode::ShapeMismatch, "weights: tensor '", s.name,
                  "' has shape ", it->second.shape().str(), ", expected ", s.shape.str());
      ESM_REQUIRE(it->second.dtype() != DType::I64, ErrorCode::Format, "weights: tensor '", s.name,
                  "' is int64, expected a float tensor");
      used[s.name] = it->second.dtype() == DType::F32 ? it->second.contiguous() : it->second.to_float();
    }
    Model m;
    m.s_ = std::make_unique<State>(cfg, std::move(used));
    return m;
  }

  // The deterministic synthetic weights of docs/synthetic-weights.md.
  static Model synthetic(const ModelConfig& cfg, uint64_t seed = 2024) {
    std::vector<std::pair<std::string, std::vector<int64_t>>> specs;
    for (const TensorSpec& s : model::model_param_specs(cfg)) specs.emplace_back(s.name, s.shape.to_vector());
    return from_weights(cfg, model::synthetic_weights(specs, seed));
  }

  Model(Model&&) noexcept = default;
  Model& operator=(Model&&) noexcept = default;

  const ModelConfig& config() const { return state().cfg; }

  // Disparity in pixels at the input resolution.
  Disparity infer(const Image& left, const Image& right) {
    Disparity d;
    infer(left, right, d);
    return d;
  }

  // The same into `d`, reusing its storage: repeated calls at one size
  // allocate nothing after the first (the arena is planned, model/api.h
  // "Buffers"), unless stages are kept or a profiler is set.
  void infer(const Image& left, const Image& right, Disparity& d) {
    detail::check_image(left, "left");
    detail::check_image(right, "right");
    ESM_REQUIRE(left.width == right.width && left.height == right.height, ErrorCode::ShapeMismatch,
                "left image is ", left.width, "x", left.height, " but right image is ", right.width, "x",
                right.height);
    State& s = state();
    std::lock_guard<std::mutex> lock(s.mu);
    const int64_t H = left.height, W = left.width;
    const int64_t min_side = detail::min_padded_side(s.cfg.variant);
    const int64_t Hp = std::max(detail::round_up32(H), min_side), Wp = std::max(detail::round_up32(W), min_side);
    if (!pixels_fit(s, Hp, Wp)) check_pixels(s, Hp, Wp, str_cat(W, "x", H, " images (padded to ", Wp, "x", Hp, ")"));
    // The normalised inputs live in the arenas, the right one in the pair
    // arena when its branch runs there: each is gone once its branch's
    // backbone and stems have read it (S-gwc at KITTI size: 5.6 MB each).
    const Shape in{1, 3, Hp, Wp};
    const int64_t top = Hp - H;
    reset_arenas(s);
    const ops::ScopedPrecision precision(s.precision);  // pairs() reads it
    model::RunContext ctx = run_context(s);
    Tensor li = s.arena.alloc_uninit(in);
    Tensor ri = (model::EsmStereoNet::pairs(ctx) ? s.pair_arena : s.arena).alloc_uninit(in);
    detail::normalise_into(left, li, top);
    detail::normalise_into(right, ri, top);
    Tensor full = run_reset(std::move(li), std::move(ri), ctx, model::ForwardOptions());
    d.width = left.width;
    d.height = left.height;
    d.values.resize(static_cast<std::size_t>(H * W));
    const float* p = full.data<float>();
    for (int64_t y = 0; y < H; ++y)
      std::copy(p + (top + y) * Wp, p + (top + y) * Wp + W, d.values.begin() + y * W);
  }

  // Normalised, padded [1, 3, H, W] (H, W multiples of 32) -> final [1, H, W] (pixels, times 4).
  Tensor infer_tensor(const Tensor& left, const Tensor& right) {
    std::lock_guard<std::mutex> lock(state().mu);
    return run(left, right, model::ForwardOptions()).clone();
  }

  // infer_tensor with the initial disparity replaced by `init_disp`
  // ([1, 1, H/cv, W/cv]): runs the ESM steps from a given init (tests).
  Tensor infer_tensor_from_init(const Tensor& left, const Tensor& right, const Tensor& init_disp) {
    std::lock_guard<std::mutex> lock(state().mu);
    model::ForwardOptions o;
    o.init_disp = init_disp;
    return run(left, right, o).clone();
  }

  // Keep every named stage output of the next runs (deep copies) in stages().
  void set_keep_stages(bool on) {
    state().keep = on;
    if (!on) state().stages.clear();
  }
  const std::map<std::string, Tensor>& stages() const { return state().stages; }

  // Time the stages and layers of the next runs into `p` (nullptr: stop).
  // The Profiler must outlive its use; each run adds to it (see Profiler::runs()).
  void set_profiler(Profiler* p) { state().profiler = p; }
  Profiler* profiler() const { return state().profiler; }

  // Largest padded input infer()/infer_tensor() accept, in pixels (H x W
  // after padding); 0 = unlimited. See "Limits" at the top of this file.
  static constexpr int64_t kDefaultMaxPixels = int64_t(1) << 23;
  void set_max_pixels(int64_t pixels) {
    ESM_REQUIRE(pixels >= 0, ErrorCode::InvalidArgument, "set_max_pixels: negative limit ", pixels);
    state().max_pixels = pixels;
  }
  int64_t max_pixels() const { return state().max_pixels; }

  // Arithmetic of the network's dense convolutions (ops/dispatch.h,
  // "Precision"): Precision::FP32 (the default unless ESM_PRECISION=bf16 is
  // set) or Precision::BF16 (bf16 weights and inputs, float32 accumulation,
  // on AMX or AVX512-BF16 when this CPU has them, else float32 anyway).
  // The bf16 weights are packed once, on the first BF16 run, and kept.
  // Not synchronised, like the other setters.
  void set_precision(ops::Precision p) { state().precision = p; }
  ops::Precision precision() const { return state().precision; }

  // Pairing (on by default): with exactly two OpenMP threads, the left and
  // right images' feature branches (backbone, FeatUp, stems, matching
  // features: about two thirds of an S run) run side by side, one thread
  // each, the right one in a second arena, instead of one after the other
  // with every op split over both threads (model/esmstereo.h). Same result
  // bit for bit, in float32 and bf16. Measured at 384x1248 (bench/RESULTS.md,
  // noisy 2-core machines, the tools' bounded spin): S-gwc 8-18%, M-gwc
  // 8-35% and L-gwc 0-30% faster by median; the gain grows with the load
  // other programs put on the cores (far fewer synchronisation points).
  // The second arena holds the right branch's peak for the whole run;
  // esm-depth at KITTI size peaks at 93 MB for S-gwc (88 unpaired), 152 MB
  // for M-gwc and 259 MB for L-gwc (214 unpaired), inside issue #4's
  // 100 / 300 MB budgets.
  // set_pair_parallel(false), or ESM_PAIR_PARALLEL=0 (off, no) in the
  // environment when the Model is made, turns it off. Not used at other
  // thread counts, while stages are kept, a profiler or conv trace is set,
  // or when called from inside a parallel region. Not synchronised.
  void set_pair_parallel(bool on) { state().pair_parallel = on; }
  bool pair_parallel() const { return state().pair_parallel; }
  // Whether the last run did run its two feature branches side by side.
  bool last_run_paired() const { return state().last_paired; }

  // Bytes the activation arenas hold (stable across calls at one size).
  std::size_t arena_bytes() const { return state().arena.reserved() + state().pair_arena.reserved(); }

 private:
  struct State {
    // The layers keep what they need (BatchNorm folded): the checkpoint
    // tensors are released once they are built (S: 3.6 MB, L: 27 MB).
    State(const ModelConfig& c, std::map<std::string, Tensor> w) : cfg(c), ws(std::move(w)), net(ws, c) {
      ws = model::WeightStore();
    }
    ModelConfig cfg;
    model::WeightStore ws;
    model::EsmStereoNet net;
    Arena arena;
    Arena pair_arena;  // the right image's feature branch when it runs beside the left one
    bool pair_parallel = detail::pair_parallel_from_env();
    bool last_paired = false;
    bool keep = false;
    int64_t max_pixels = kDefaultMaxPixels;
    std::mutex mu;  // held by infer* for the whole call
    std::map<std::string, Tensor> stages;
    Profiler* profiler = nullptr;
    ops::Precision precision = ops::default_precision();
  };

  Model() = default;
  State& state() {
    ESM_REQUIRE(s_ != nullptr, ErrorCode::InvalidArgument, "use of a moved-from esm::Model");
    return *s_;
  }
  const State& state() const {
    ESM_REQUIRE(s_ != nullptr, ErrorCode::InvalidArgument, "use of a moved-from esm::Model");
    return *s_;
  }

  // Whether an Hp x Wp padded input fits max_pixels (check_pixels throws
  // otherwise; its message is only built then, so a passing check allocates nothing).
  static bool pixels_fit(const State& s, int64_t Hp, int64_t Wp) { return s.max_pixels == 0 || Hp * Wp <= s.max_pixels; }

  // ResourceLimit unless an Hp x Wp padded input fits max_pixels.
  static void check_pixels(const State& s, int64_t Hp, int64_t Wp, const std::string& what) {
    ESM_REQUIRE(s.max_pixels == 0 || Hp * Wp <= s.max_pixels, ErrorCode::ResourceLimit, "infer: ", what, " are ",
                Hp * Wp, " pixels, more than the limit of ", s.max_pixels,
                " (Model::set_max_pixels; activations need ~110 B (S) to ~260 B (L) per pixel)");
  }

  // The result is an arena view, valid until the next run. Callers hold s.mu.
  Tensor run(const Tensor& left, const Tensor& right, const model::ForwardOptions& opt) {
    State& s = state();
    if (left.defined() && left.rank() == 4) {
      const int64_t H = left.dim(2), W = left.dim(3), min_side = detail::min_padded_side(s.cfg.variant);
      if (!pixels_fit(s, H, W)) check_pixels(s, H, W, str_cat("input tensors of ", W, "x", H));
      ESM_REQUIRE(H >= min_side && W >= min_side, ErrorCode::ShapeMismatch, "infer: the ", s.cfg.name(),
                  " model needs padded inputs of at least ", min_side, "x", min_side, ", got ", W, "x", H,
                  " (infer() pads small images itself)");
    }
    reset_arenas(s);
    return run_reset(left, right, run_context(s), opt);
  }

  // Starts a run: the memory of the last one becomes available again.
  static void reset_arenas(State& s) {
    s.arena.reset();
    s.pair_arena.reset();
  }
  static model::RunContext run_context(State& s) {
    model::RunContext ctx;
    ctx.arena = &s.arena;
    if (s.pair_parallel) ctx.pair_arena = &s.pair_arena;
    ctx.profiler = s.profiler;
    if (s.keep) ctx.stages = &s.stages;
    return ctx;
  }
  // The forward pass of a run whose arenas were just reset.
  Tensor run_reset(Tensor left, Tensor right, const model::RunContext& ctx, const model::ForwardOptions& opt) {
    State& s = state();
    const ops::ScopedPrecision precision(s.precision);  // this thread's convs, for this run
    if (s.profiler) s.profiler->add_run();
    if (s.keep) s.stages.clear();
    Tensor out = s.net.forward(std::move(left), std::move(right), ctx, opt);
    s.arena.plan();  // a run off the arena's plan is planned now, in this call, not at the next one's start
    s.pair_arena.plan();
    s.last_paired = s.pair_arena.requested() > 0;  // only the right feature branch asks it for memory
    return out;
  }

  std::unique_ptr<State> s_;
};

}  // namespace esm
