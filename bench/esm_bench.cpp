// esm-bench: whole-network timing of ESMStereo, with a per-stage breakdown.
//
//   esm-bench --weights W.esmw|W.ckpt            weights from a file, or
//   esm-bench --variant S-gwc [--zero-weights]   synthetic weights (seed 2024)
//     [--height 384 --width 1248] [--threads 2] [--runs 5] [--warmup 1]
//     [--device cpu [--precision fp32|bf16] | --device cuda [--precision fp32|fp16] [--cuda-graph]]
//     [--seed 2024] [--max-disp 192] [--no-stages] [--layers]
//     [--dump-output OUT.npy|OUT.pfm] [--dump-input IN.npy] [--serve]
//
// Weights: --weights loads an ESMW file or a PyTorch checkpoint (as
// esm::Model::load does). Without it, --variant builds the model with the
// deterministic synthetic weights of docs/synthetic-weights.md
// (esm::Model::synthetic(cfg, seed)), the same values tools/esmstereo/
// synthetic.py gives the PyTorch model, or all zeros with --zero-weights.
//
// Input (synthetic, deterministic, already normalised and padded, so no
// image decoding or normalisation is timed): two [1, 3, H, W] tensors,
//   s      = fnv1a64("esm-bench.input") ^ (2024 * 0x9E3779B97F4A7C15)   (mod 2^64)
//   u(i)   = synthetic_u(splitmix64_at(s, i))   (the weight recipe's stream:
//            16-bit values in [-1, 1), exact in float32)
//   left[c][y][x]  = 2 * u((c * H + y) * W + x)
//   right[c][y][x] = left[c][y][(x + 12) mod W]  (a 12-pixel horizontal shift)
// bench/compare_peers.py builds the same tensors in numpy from the same
// formula (and checks them against --dump-input).
//
// Timing: `warmup` untimed runs, then `runs` timed runs of the whole network
// (esm::Model::infer_tensor on the tensors above, std::chrono::steady_clock),
// each printed; the last line of stdout is exactly
//   median_ms=<x> min_ms=<y> max_ms=<z>
//
// Stage breakdown (the paper's runtime table: feature extraction, cost
// volume, aggregation, ESM): after the timed runs, `runs` more runs with an
// esm::Profiler set on the model (Model::set_profiler -> RunContext::profiler;
// the stages are the ones EsmStereoNet::forward times, see core/profile.h),
// each followed by an unprofiled run, all of them unpaired (one untimed
// profiled run first, so that the arena plans for that order). Printed:
// each stage's median, its convolution time and GMACs, the profiled and the
// interleaved unprofiled medians (so the profiler's own cost is visible). --layers adds the
// per-layer table; --no-stages skips the breakdown.
//
// --serve (for bench/compare_peers.py, which interleaves esm with other
// runtimes): after loading and the warm-up, reads commands from stdin, one
// a line: `run` times one run and prints `run_ms=<x>`; `quit` (or end of
// input) prints the summary line and exits. Stages are not run.
//
// --device cuda (a build with ESM_CUDA, examples/common/device.h): the same
// weights and input on esm::cuda::DeviceModel, float32 or (--precision fp16)
// float16 activations, optionally replayed as a CUDA Graph (--cuda-graph).
// The input pair is uploaded once (DeviceModel::prepare); a timed run is one
// forward pass on it, launch + execution + stream synchronisation, host
// clock (as timing PyTorch with torch.cuda.synchronize()). The CUDA-event
// device time of each run is printed too. No stage breakdown (CPU only).
//
// --dump-output writes the first run's disparity [1, H, W] as .npy
// (float32) or .pfm; --dump-input writes the two inputs as one .npy [2, 3, H, W].
#include <esm/esm.h>

#include "../examples/common/cli.h"
#include "../examples/common/device.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <iostream>
#include <map>
#include <memory>
#include <string>
#include <utility>
#include <vector>

namespace {

using Clock = std::chrono::steady_clock;

double ms_since(Clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
}

double median(std::vector<double> v) {
  ESM_CHECK(!v.empty());
  std::sort(v.begin(), v.end());
  const std::size_t n = v.size();
  return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

void print_summary(const std::vector<double>& t) {
  if (t.empty()) {
    std::printf("median_ms=nan min_ms=nan max_ms=nan\n");
    return;
  }
  std::printf("median_ms=%.3f min_ms=%.3f max_ms=%.3f\n", median(t), *std::min_element(t.begin(), t.end()),
              *std::max_element(t.begin(), t.end()));
}

// ---------------------------------------------------------------------------
// The deterministic input (see the header comment).
constexpr int kInputShift = 12;

std::pair<esm::Tensor, esm::Tensor> make_input(int64_t H, int64_t W) {
  const uint64_t s = esm::model::fnv1a64("esm-bench.input") ^ (uint64_t(2024) * 0x9E3779B97F4A7C15ull);
  esm::Tensor l = esm::Tensor::zeros(esm::Shape{1, 3, H, W});
  esm::Tensor r = esm::Tensor::zeros(esm::Shape{1, 3, H, W});
  float* pl = l.data<float>();
  float* pr = r.data<float>();
  for (int64_t c = 0; c < 3; ++c)
    for (int64_t y = 0; y < H; ++y) {
      const int64_t row = (c * H + y) * W;
      for (int64_t x = 0; x < W; ++x)
        pl[row + x] = 2.0f * esm::model::synthetic_u(esm::model::splitmix64_at(s, static_cast<uint64_t>(row + x)));
      for (int64_t x = 0; x < W; ++x) pr[row + x] = pl[row + (x + kInputShift) % W];
    }
  return {l, r};
}

// ---------------------------------------------------------------------------
// Output files.

bool ends_with(const std::string& s, const std::string& suf) {
  return s.size() >= suf.size() && s.compare(s.size() - suf.size(), suf.size(), suf) == 0;
}

// A little-endian float32 C-order .npy (format version 1.0).
void write_npy(const std::string& path, const std::vector<int64_t>& shape, const float* data, std::size_t n) {
  std::string sh;
  for (std::size_t i = 0; i < shape.size(); ++i) sh += (i ? ", " : "") + std::to_string(shape[i]);
  if (shape.size() == 1) sh += ",";  // a 1-tuple
  std::string header = "{'descr': '<f4', 'fortran_order': False, 'shape': (" + sh + "), }";
  const std::size_t total = 10 + header.size() + 1;
  header.append((64 - total % 64) % 64, ' ');
  header.push_back('\n');
  std::string pre = "\x93NUMPY";
  pre.push_back('\x01');
  pre.push_back('\x00');
  pre.push_back(static_cast<char>(header.size() & 0xff));
  pre.push_back(static_cast<char>((header.size() >> 8) & 0xff));
  esm::io::write_file_atomic(path, [&](FILE* f) {
    esm::io::write_bytes(f, pre.data(), pre.size());
    esm::io::write_bytes(f, header.data(), header.size());
    esm::io::write_bytes(f, data, n * sizeof(float));
  });
}

void dump_output(const std::string& path, const esm::Tensor& out) {
  ESM_CHECK(out.rank() == 3);
  const esm::Tensor c = out.contiguous();
  const float* p = c.data<float>();
  const std::size_t n = static_cast<std::size_t>(c.numel());
  if (ends_with(path, ".pfm")) {
    esm::io::write_pfm(path, static_cast<int>(c.dim(2)), static_cast<int>(c.dim(1)), std::vector<float>(p, p + n));
  } else {
    ESM_REQUIRE(ends_with(path, ".npy"), esm::ErrorCode::InvalidArgument, "--dump-output '", path,
                "': the name must end in .npy or .pfm");
    write_npy(path, {c.dim(0), c.dim(1), c.dim(2)}, p, n);
  }
}

void dump_input(const std::string& path, const esm::Tensor& l, const esm::Tensor& r) {
  ESM_REQUIRE(ends_with(path, ".npy"), esm::ErrorCode::InvalidArgument, "--dump-input '", path,
              "': the name must end in .npy");
  std::vector<float> both(static_cast<std::size_t>(l.numel() + r.numel()));
  std::copy(l.data<float>(), l.data<float>() + l.numel(), both.begin());
  std::copy(r.data<float>(), r.data<float>() + r.numel(), both.begin() + l.numel());
  write_npy(path, {2, 3, l.dim(2), l.dim(3)}, both.data(), both.size());
}

// ---------------------------------------------------------------------------
// Weights.

// All-zero weights for every tensor of the variant (--zero-weights).
std::map<std::string, esm::Tensor> zero_weights(const esm::ModelConfig& cfg) {
  std::map<std::string, esm::Tensor> w;
  for (const esm::TensorSpec& s : esm::model::model_param_specs(cfg)) w[s.name] = esm::Tensor::zeros(s.shape);
  return w;
}

// The network on the chosen device (--device): esm::Model, or
// esm::cuda::DeviceModel with its input uploaded once.
class Net {
 public:
  explicit Net(esm::Model m) : cpu_(std::make_unique<esm::Model>(std::move(m))) {}
#if defined(ESM_HAVE_CUDA)
  explicit Net(esm::cuda::DeviceModel m) : gpu_(std::make_unique<esm::cuda::DeviceModel>(std::move(m))) {}
#endif
  esm::Model* cpu() { return cpu_.get(); }
  const esm::ModelConfig& config() const {
#if defined(ESM_HAVE_CUDA)
    if (gpu_) return gpu_->config();
#endif
    return cpu_->config();
  }
  // The whole network on (left, right), with its output (used for --dump-output).
  esm::Tensor infer_tensor(const esm::Tensor& left, const esm::Tensor& right) {
#if defined(ESM_HAVE_CUDA)
    if (gpu_) return gpu_->infer_tensor(left, right);
#endif
    return cpu_->infer_tensor(left, right);
  }
  // One timed run: the CPU model's infer_tensor, or a device forward pass on
  // the pair given to prepare().
  void prepare(const esm::Tensor& left, const esm::Tensor& right) {
    left_ = left, right_ = right;
#if defined(ESM_HAVE_CUDA)
    if (gpu_) gpu_->prepare(left, right);
#endif
  }
  // Returns the CPU model's output; nothing on cuda (the output stays on the device).
  esm::Tensor run() {
#if defined(ESM_HAVE_CUDA)
    if (gpu_) {
      gpu_->forward();
      return esm::Tensor();
    }
#endif
    return cpu_->infer_tensor(left_, right_);
  }
  // CUDA-event time of one device pass (cuda only).
  double device_ms() {
#if defined(ESM_HAVE_CUDA)
    if (gpu_) return gpu_->forward_device_ms();
#endif
    return 0;
  }
  std::size_t arena_bytes() const {
#if defined(ESM_HAVE_CUDA)
    if (gpu_) return gpu_->arena_bytes();
#endif
    return cpu_->arena_bytes();
  }
  std::string where(int threads) const {
#if defined(ESM_HAVE_CUDA)
    if (gpu_) return esm_cli::cuda_description(*gpu_);
#endif
    return esm::str_cat("cpu, threads ", threads, " (OpenMP max ", esm::num_threads(), "; ",
                        esm_cli::omp_wait_summary(), "), precision ", esm::ops::precision_name(cpu_->precision()),
                        cpu_->precision() == esm::ops::Precision::BF16
                            ? esm::str_cat(" (", esm::ops::simd::bf16_kernel_name(esm::ops::simd::best_bf16_kernel()), ")")
                            : std::string());
  }

 private:
  std::unique_ptr<esm::Model> cpu_;
#if defined(ESM_HAVE_CUDA)
  std::unique_ptr<esm::cuda::DeviceModel> gpu_;
#endif
  esm::Tensor left_, right_;
};

// ---------------------------------------------------------------------------
// The stage breakdown, through the model's Profiler hook (RunContext::profiler).

void run_stages(esm::Model& model, const esm::Tensor& left, const esm::Tensor& right, int runs,
                double whole_median, bool layers) {
  esm::Profiler prof;
  // Per-run stage times: differences of the profiler's running totals.
  std::vector<std::string> names;
  std::map<std::string, std::vector<double>> per_run;
  std::map<std::string, double> before;
  // Profiled runs alternate with unprofiled ones, so that the profiler's own
  // cost (and load drifting on a shared machine) shows in the two medians.
  // Both kinds run unpaired (profiled runs always do, EsmStereoNet::pairs):
  // a paired run asks the arena for other tensors in another order, so
  // alternating it with unpaired runs made every run miss the arena's plan
  // and fault its largest tensors in afresh (S-gwc: ~12k page faults per
  // run, 8 ms on the 15 MB output of upsampling4.0 alone). One untimed
  // profiled run first lets the arena plan for the unpaired order.
  const bool paired = model.pair_parallel();
  model.set_pair_parallel(false);
  model.set_profiler(&prof);
  model.infer_tensor(left, right);
  model.set_profiler(nullptr);
  prof.reset();
  std::vector<double> total, plain;
  for (int i = 0; i < runs; ++i) {
    model.set_profiler(&prof);
    auto t0 = Clock::now();
    model.infer_tensor(left, right);
    total.push_back(ms_since(t0));
    model.set_profiler(nullptr);
    for (const esm::Profiler::Entry& e : prof.stages()) {
      if (!per_run.count(e.name)) names.push_back(e.name);
      per_run[e.name].push_back(e.ms - before[e.name]);
      before[e.name] = e.ms;
    }
    t0 = Clock::now();
    model.infer_tensor(left, right);
    plain.push_back(ms_since(t0));
  }
  model.set_pair_parallel(paired);
  std::printf("\nstage breakdown (esm::Profiler via RunContext; median of %d profiled runs, each followed by an "
              "unprofiled one; all unpaired)\n", runs);
  std::printf("  %-32s %10s %7s %10s %10s\n", "stage", "ms", "%", "conv ms", "GMAC");
  double sum = 0;
  std::map<std::string, double> med;
  for (const std::string& n : names) sum += med[n] = median(per_run[n]);
  const double whole = median(total);
  for (const std::string& n : names) {
    double conv_ms = 0, macs = 0;
    for (const esm::Profiler::Entry& l : prof.layers())
      if (l.stage == n) conv_ms += l.ms / runs, macs += double(l.macs) / runs;
    std::printf("  %-32s %10.3f %6.1f%% %10.3f %10.3f\n", n.c_str(), med[n], whole > 0 ? 100.0 * med[n] / whole : 0.0,
                conv_ms, macs * 1e-9);
  }
  const double other = std::max(0.0, whole - sum);
  std::printf("  %-32s %10.3f %6.1f%%\n", "other (outside the four stages)", other, whole > 0 ? 100.0 * other / whole : 0.0);
  std::printf("  %-32s %10.3f          (profiled-run median; interleaved unprofiled median %.3f ms, timed runs "
              "above %.3f ms, paired where on)\n", "total", whole, median(plain), whole_median);
  auto get = [&](const char* n) { return med.count(n) ? med[n] : 0.0; };
  std::printf("stages_ms features=%.3f cost_volume=%.3f aggregation=%.3f esm=%.3f\n", get(esm::kStageFeatures),
              get(esm::kStageCostVolume), get(esm::kStageAggregation), get(esm::kStageEsm));
  if (layers) {
    const std::string t = prof.table(whole, true);
    std::printf("\nper-layer profile (mean per run over the %d profiled runs)\n%s", runs, t.c_str());
  }
  std::printf("\n");
}

const char* kUsage =
    "usage: esm-bench (--weights W.esmw|W.ckpt | --variant S-gwc [--zero-weights] [--seed 2024] [--max-disp 192])\n"
    "                 [--height 384] [--width 1248] [--threads 2] [--runs 5] [--warmup 1]\n"
    "                 [--device cpu|cuda [--precision fp32|fp16] [--cuda-graph]] [--precision fp32|bf16 (cpu)]\n"
    "                 [--no-stages] [--layers] [--dump-output OUT.npy|OUT.pfm] [--dump-input IN.npy] [--serve]\n"
    "Times the whole network on a deterministic synthetic input (see the source header);\n"
    "the last line is `median_ms=<x> min_ms=<y> max_ms=<z>`.\n"
    "When none of OMP_WAIT_POLICY, GOMP_SPINCOUNT and KMP_BLOCKTIME is set, esm-bench bounds\n"
    "OpenMP's idle spinning (GOMP_SPINCOUNT=5000, KMP_BLOCKTIME=0) and re-executes itself once;\n"
    "set OMP_WAIT_POLICY=PASSIVE on cores shared with other busy programs, ACTIVE on dedicated ones.\n"
    "With --threads 2 the two images' feature branches run side by side (esm::Model::set_pair_parallel;\n"
    "ESM_PAIR_PARALLEL=0 turns it off; the stage breakdown's runs are all unpaired).\n";

}  // namespace

int main(int argc, char** argv) {
  esm_cli::ensure_bounded_omp_wait(argv);
  return esm_cli::run_tool("esm-bench", [&]() -> int {
    for (int i = 1; i < argc; ++i) {
      const std::string a = argv[i];
      if (a == "--help" || a == "-h") {
        std::printf("%s", kUsage);
        return 0;
      }
      if (a == "--version") {
        std::printf("esm-bench %s\n", ESM_VERSION_STRING);
        return 0;
      }
    }
    const esm_cli::Args args(argc, argv,
                             {"--weights", "--variant", "--height", "--width", "--threads", "--runs", "--warmup",
                              "--device", "--precision", "--seed", "--max-disp", "--dump-output", "--dump-input"},
                             {"--zero-weights", "--no-stages", "--layers", "--serve", "--cuda-graph"});
    const esm_cli::DeviceChoice device = esm_cli::device_choice(args, "esm-bench");
    // The CPU's precisions (device_choice checked the CUDA ones).
    ESM_REQUIRE(device.cuda || device.precision == "fp32" || device.precision == "bf16",
                esm::ErrorCode::InvalidArgument, "--precision on --device cpu must be fp32 or bf16, got '",
                device.precision, "'");
    ESM_REQUIRE(!(device.cuda && args.has("--layers")), esm::ErrorCode::InvalidArgument,
                "--layers is CPU only (the per-layer profile comes from esm::Profiler)");
    ESM_REQUIRE(args.has("--weights") != args.has("--variant"), esm::ErrorCode::InvalidArgument,
                "give exactly one of --weights FILE or --variant NAME (e.g. S-gwc)");
    ESM_REQUIRE(!(args.has("--weights") && (args.has("--zero-weights") || args.has("--seed") || args.has("--max-disp"))),
                esm::ErrorCode::InvalidArgument, "--zero-weights, --seed and --max-disp go with --variant, not --weights");
    const int H = args.integer("--height", 384, 32, 8192);
    const int W = args.integer("--width", 1248, 32, 8192);
    ESM_REQUIRE(H % 32 == 0 && W % 32 == 0, esm::ErrorCode::InvalidArgument, "--height and --width must be multiples of 32, got ",
                H, "x", W, " (the network's input is padded to multiples of 32)");
    const int threads = args.integer("--threads", 2, 1, 1024);
    const int runs = args.integer("--runs", 5, 1, 100000);
    const int warmup = args.integer("--warmup", 1, 0, 100000);
    if (args.has("--dump-output"))
      ESM_REQUIRE(ends_with(args.get("--dump-output"), ".npy") || ends_with(args.get("--dump-output"), ".pfm"),
                  esm::ErrorCode::InvalidArgument, "--dump-output '", args.get("--dump-output"),
                  "': the name must end in .npy or .pfm");
    if (args.has("--dump-input"))
      ESM_REQUIRE(ends_with(args.get("--dump-input"), ".npy"), esm::ErrorCode::InvalidArgument, "--dump-input '",
                  args.get("--dump-input"), "': the name must end in .npy");
    const bool serve = args.has("--serve");
    const bool stages = !args.has("--no-stages") && !serve && !device.cuda;
    const double seed_d = args.number("--seed", 2024);
    ESM_REQUIRE(seed_d >= 0 && seed_d == std::floor(seed_d) && seed_d < 9007199254740992.0,
                esm::ErrorCode::InvalidArgument, "--seed needs a non-negative integer, got '", args.get("--seed"), "'");
    const uint64_t seed = static_cast<uint64_t>(seed_d);

    esm::set_num_threads(threads);
    const auto tl = Clock::now();
    std::string source;
    // On the CPU, or (--device cuda; device_choice refused it in a build without CUDA) the GPU.
#if defined(ESM_HAVE_CUDA)
    const esm::cuda::DeviceOptions cuda_opt = esm_cli::cuda_options(device);
#endif
    auto from_weights = [&](const esm::ModelConfig& c, std::map<std::string, esm::Tensor> w) {
#if defined(ESM_HAVE_CUDA)
      if (device.cuda) return Net(esm::cuda::DeviceModel::from_weights(c, std::move(w), cuda_opt));
#endif
      return Net(esm::Model::from_weights(c, std::move(w)));
    };
    Net model = [&]() {
      if (args.has("--weights")) {
        source = "weights " + args.get("--weights");
#if defined(ESM_HAVE_CUDA)
        if (device.cuda) return Net(esm::cuda::DeviceModel::load(args.get("--weights"), cuda_opt));
#endif
        return Net(esm::Model::load(args.get("--weights")));
      }
      const esm::ModelConfig c =
          esm::model_config_from_name(args.get("--variant"), args.integer("--max-disp", 192, 1, 4096));
      if (args.has("--zero-weights")) {
        source = "zero weights";
        return from_weights(c, zero_weights(c));
      }
      source = "synthetic weights, seed " + std::to_string(seed);
      std::vector<std::pair<std::string, std::vector<int64_t>>> specs;
      for (const esm::TensorSpec& t : esm::model::model_param_specs(c)) specs.emplace_back(t.name, t.shape.to_vector());
      return from_weights(c, esm::model::synthetic_weights(specs, seed));  // = Model::synthetic(c, seed)
    }();
    // --precision bf16 on the CPU: the dense convs in bfloat16 (ops/dispatch.h, "Precision").
    // Without --precision the model keeps its default (ESM_PRECISION, else fp32).
    if (model.cpu() && args.has("--precision"))
      model.cpu()->set_precision(esm::ops::parse_precision(device.precision, "--precision"));
    const esm::ModelConfig cfg = model.config();
    const double load_ms = ms_since(tl);
    const auto in = make_input(H, W);

    std::printf("esm-bench %s: ESMStereo %s (max disparity %d), %s\n", ESM_VERSION_STRING, cfg.name().c_str(),
                cfg.max_disp, source.c_str());
    std::printf("  input 1x3x%dx%d (synthetic, normalised), device %s, load %.1f ms\n", H, W,
                model.where(threads).c_str(), load_ms);
    std::fflush(stdout);
    if (args.has("--dump-input")) dump_input(args.get("--dump-input"), in.first, in.second);

    bool dumped = false;
    auto after_first = [&](const esm::Tensor& out) {
      if (dumped || !out.defined()) return;
      dumped = true;
      if (args.has("--dump-output")) dump_output(args.get("--dump-output"), out);
    };
    // On cuda the timed runs leave their output on the device: the output to
    // dump comes from one infer_tensor (upload, run, download) first.
    if (device.cuda && args.has("--dump-output")) after_first(model.infer_tensor(in.first, in.second));
    model.prepare(in.first, in.second);
    for (int i = 0; i < warmup; ++i) {
      const auto t0 = Clock::now();
      esm::Tensor out = model.run();
      std::printf("warmup %d/%d: %.3f ms\n", i + 1, warmup, ms_since(t0));
      std::fflush(stdout);
      after_first(out);
    }

    std::vector<double> times;
    if (serve) {
      std::printf("ready\n");
      std::fflush(stdout);
      std::string line;
      while (std::getline(std::cin, line)) {
        if (line == "quit") break;
        ESM_REQUIRE(line == "run", esm::ErrorCode::InvalidArgument, "--serve: unknown command '", line,
                    "' (expected run or quit)");
        const auto t0 = Clock::now();
        esm::Tensor out = model.run();
        const double ms = ms_since(t0);
        times.push_back(ms);
        after_first(out);
        std::printf("run_ms=%.3f\n", ms);
        std::fflush(stdout);
      }
      print_summary(times);
      return 0;
    }

    for (int i = 0; i < runs; ++i) {
      const auto t0 = Clock::now();
      esm::Tensor out = model.run();
      const double ms = ms_since(t0);
      times.push_back(ms);
      std::printf("run %d/%d: %.3f ms\n", i + 1, runs, ms);
      std::fflush(stdout);
      after_first(out);
    }
    std::printf("arena %.1f MiB\n", static_cast<double>(model.arena_bytes()) / (1024.0 * 1024.0));
    if (device.cuda) {
      std::vector<double> dev_ms;
      for (int i = 0; i < std::min(runs, 10); ++i) dev_ms.push_back(model.device_ms());
      std::printf("device_ms median=%.3f min=%.3f (CUDA events around %zu forward pass(es))\n", median(dev_ms),
                  *std::min_element(dev_ms.begin(), dev_ms.end()), dev_ms.size());
    }
    if (stages) run_stages(*model.cpu(), in.first, in.second, runs, median(times), args.has("--layers"));
    print_summary(times);
    return 0;
  });
}
