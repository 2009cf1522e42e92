// `--device cuda` in esm-depth and esm-bench (subprocesses), on every
// machine: built without CUDA, both refuse it with one line naming that;
// built with CUDA (ESM_HAVE_CUDA=1, set by the top-level CMakeLists.txt)
// but without a usable device, both refuse it with one line "--device cuda:
// no CUDA device: <reason>" before reading any weights, and write nothing.
// With a device, esm-depth --device cuda (float32, float16, CUDA Graph) is
// compared with --device cpu on a 96x64 crop of the bundled pair, and
// esm-bench --device cuda ends with its summary line.
//
// Option errors that need no device (fp16 or --cuda-graph on the CPU) are
// checked everywhere. Tools that were not built are skipped with a message.
#include "support/golden.h"

#if defined(ESM_HAVE_CUDA)
#include <esm/cuda/model.h>
#endif

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <iterator>
#include <string>
#include <vector>

#include <sys/stat.h>
#include <sys/wait.h>

namespace {

std::string q(const std::string& s) { return "'" + s + "'"; }

std::string slurp(const std::string& p) {
  std::ifstream f(p, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(f), std::istreambuf_iterator<char>());
}

bool exists(const std::string& p) {
  struct stat st {};
  return ::stat(p.c_str(), &st) == 0;
}

std::string tool(const std::string& name) { return std::string(ESM_BINARY_DIR) + "/" + name; }

struct Run {
  int code = -1;
  std::string out, err;
  int err_lines() const { return static_cast<int>(std::count(err.begin(), err.end(), '\n')); }
};

Run run(const std::string& cmd) {
  static int n = 0;
  const std::string base = esm_test::temp_path("cuda_cli_run_" + std::to_string(n++));
  const std::string full = cmd + " >" + q(base + ".out") + " 2>" + q(base + ".err") + " </dev/null";
  const int st = std::system(full.c_str());
  Run r;
  r.code = WIFEXITED(st) ? WEXITSTATUS(st) : -1;
  r.out = slurp(base + ".out");
  r.err = slurp(base + ".err");
  std::remove((base + ".out").c_str());
  std::remove((base + ".err").c_str());
  return r;
}

void check_error(const Run& r, const std::string& tool_name, const std::string& what) {
  INFO("stderr: " << r.err << "stdout: " << r.out);
  CHECK(r.code == 1);
  CHECK(r.err_lines() == 1);
  CHECK(r.err.rfind(tool_name + ": error: ", 0) == 0);
  CHECK(r.err.find(what) != std::string::npos);
}

// Whether `name` was built (ESM_BUILD_EXAMPLES / ESM_BUILD_BENCH); says so once when not.
bool have_tool(const std::string& name) {
  const bool b = exists(tool(name));
  static std::string said;
  if (!b && said.find(name) == std::string::npos) {
    std::printf("test_cuda_cli: %s not built in %s -- its checks skipped\n", name.c_str(), ESM_BINARY_DIR);
    said += name + " ";
  }
  return b;
}

// True when the tools can run on a device (built with CUDA and one present).
bool device_present() {
#if defined(ESM_HAVE_CUDA)
  return esm::cuda::device_count() > 0;
#else
  return false;
#endif
}

// The reason --device cuda is refused here ("" where it runs).
std::string expected_refusal() {
#if defined(ESM_HAVE_CUDA)
  return device_present() ? "" : "--device cuda: no CUDA device: ";
#else
  return "was built without CUDA";
#endif
}

// A 96x64 crop of the bundled pair and synthetic S-gwc weights as ESMW.
struct Fixture {
  std::string dir, left, right, weights;
  Fixture() {
    dir = esm_test::temp_path("cuda_cli");
    CHECK(std::system(("rm -rf " + q(dir) + " && mkdir -p " + q(dir)).c_str()) == 0);
    const std::string data = std::string(ESM_SOURCE_DIR) + "/examples/data/";
    auto crop = [](const esm::Image& im) {
      esm::Image c;
      c.width = 96, c.height = 64, c.channels = im.channels;
      for (int y = 0; y < 64; ++y)
        for (int x = 0; x < 96; ++x)
          for (int k = 0; k < im.channels; ++k) c.pixels.push_back(im.at(300 + x, 200 + y, k));
      return c;
    };
    left = dir + "/left.png";
    right = dir + "/right.png";
    esm::io::save_png(left, crop(esm::io::load_image(data + "left.png")));
    esm::io::save_png(right, crop(esm::io::load_image(data + "right.png")));
    esm::ModelConfig cfg;
    cfg.variant = esm::Variant::S;
    cfg.cost = esm::CostVolume::Gwc;
    std::vector<std::pair<std::string, std::vector<int64_t>>> specs;
    for (const esm::TensorSpec& s : esm::model::model_param_specs(cfg)) specs.emplace_back(s.name, s.shape.to_vector());
    auto w = esm::model::synthetic_weights(specs, 2024);
    std::vector<std::pair<std::string, esm::Tensor>> tensors;
    for (const auto& s : specs) tensors.emplace_back(s.first, w.at(s.first));
    weights = dir + "/s_gwc.esmw";
    esm::save_esmw(weights, cfg, tensors);
  }
  std::string depth_cmd(const std::string& extra) const {
    return q(tool("esm-depth")) + " --weights " + q(weights) + " --left " + q(left) + " --right " + q(right) + " " +
           extra;
  }
};

const Fixture& fixture() {
  static Fixture f;
  return f;
}

std::vector<float> read_pfm_values(const std::string& path) {
  int w = 0, h = 0;
  return esm::io::read_pfm(path, w, h);
}

}  // namespace

TEST_CASE("--device cuda: refused with one line where it cannot run (no CUDA build, or no device)") {
  const bool depth = have_tool("esm-depth"), bench = have_tool("esm-bench");
  const std::string why = expected_refusal();
  if (why.empty()) {
    std::printf("test_cuda_cli: a CUDA device is present; the refusal is not exercised here\n");
    return;
  }
  std::printf("test_cuda_cli: expecting \"%s\"\n", why.c_str());
  const Fixture& f = fixture();
  const std::string out = f.dir + "/refused.pfm";
  for (const std::string& extra : {std::string(""), std::string(" --precision fp16"), std::string(" --cuda-graph")}) {
    CAPTURE(extra);
    if (depth) {
      check_error(run(f.depth_cmd("--out-pfm " + q(out) + " --device cuda" + extra)), "esm-depth", why);
      CHECK(!exists(out));
      // Refused before the weights are read: a missing weight file is not what it reports.
      check_error(run(q(tool("esm-depth")) + " --weights " + q(f.dir + "/none.esmw") + " --left " + q(f.left) +
                      " --right " + q(f.right) + " --out-pfm " + q(out) + " --device cuda" + extra),
                  "esm-depth", why);
    }
    if (bench) {
      check_error(run(q(tool("esm-bench")) + " --variant S-gwc --height 64 --width 128 --device cuda" + extra),
                  "esm-bench", why);
      check_error(run(q(tool("esm-bench")) + " --weights " + q(f.dir + "/none.esmw") + " --device cuda" + extra),
                  "esm-bench", why);
    }
  }
  // Sequence mode refuses the same way.
  if (depth)
    check_error(run(q(tool("esm-depth")) + " --weights " + q(f.weights) + " --left-dir " + q(f.dir) + " --right-dir " +
                  q(std::string(ESM_BINARY_DIR)) + " --out-dir " + q(f.dir) + " --device cuda"),
              "esm-depth", why);
}

TEST_CASE("--device options that need no device: fp16 and --cuda-graph are CUDA-only, bad values named") {
  const Fixture& f = fixture();
  if (have_tool("esm-depth")) {
    const std::string out = " --out-pfm " + q(f.dir + "/opt.pfm");
    check_error(run(f.depth_cmd(out + " --precision fp16")), "esm-depth", "--precision fp16 needs --device cuda");
    check_error(run(f.depth_cmd(out + " --cuda-graph")), "esm-depth", "--cuda-graph needs --device cuda");
    check_error(run(f.depth_cmd(out + " --device gpu")), "esm-depth", "--device must be cpu or cuda, got 'gpu'");
#if defined(ESM_HAVE_CUDA)
    // A CUDA build checks the CUDA precision before looking for a device.
    check_error(run(f.depth_cmd(out + " --device cuda --precision fp64")), "esm-depth",
                "--precision with --device cuda must be fp32 or fp16, got 'fp64'");
#endif
    CHECK(!exists(f.dir + "/opt.pfm"));
  }
  if (have_tool("esm-bench")) {
    const std::string bench = q(tool("esm-bench")) + " --variant S-gwc --height 64 --width 128 --runs 1 --warmup 0";
    check_error(run(bench + " --precision fp16"), "esm-bench", "--precision fp16 needs --device cuda");
    check_error(run(bench + " --cuda-graph"), "esm-bench", "--cuda-graph needs --device cuda");
    check_error(run(bench + " --device gpu"), "esm-bench", "--device must be cpu or cuda, got 'gpu'");
#if defined(ESM_HAVE_CUDA)
    check_error(run(bench + " --device cuda --precision fp64"), "esm-bench",
                "--precision with --device cuda must be fp32 or fp16, got 'fp64'");
#endif
  }
}

TEST_CASE("--device cuda on a GPU: esm-depth matches --device cpu; esm-bench runs") {
  if (!have_tool("esm-depth") || !have_tool("esm-bench")) return;
  if (!device_present()) {
    std::printf("test_cuda_cli: no CUDA device (or no CUDA build) -- GPU runs of the tools skipped\n");
    return;
  }
  const Fixture& f = fixture();
  const std::string cpu = f.dir + "/cpu.pfm";
  Run r = run(f.depth_cmd("--out-pfm " + q(cpu) + " --threads 2"));
  REQUIRE_MESSAGE(r.code == 0, r.err);
  const std::vector<float> want = read_pfm_values(cpu);
  double scale = 0;
  for (float v : want) scale = std::max(scale, double(std::fabs(v)));
  struct Mode {
    const char* flags;
    double rtol, atol_scale;  // float32: the CPU tolerances; float16: 2% of the scale (kernels/cuda/README.md)
  };
  for (const Mode& m : {Mode{"", 1e-4, 2e-5}, Mode{" --cuda-graph", 1e-4, 2e-5}, Mode{" --precision fp16", 1e-2, 2e-2}}) {
    CAPTURE(m.flags);
    const std::string gpu = f.dir + "/gpu.pfm";
    r = run(f.depth_cmd("--out-pfm " + q(gpu) + " --device cuda" + m.flags));
    INFO("stderr: " << r.err);
    REQUIRE(r.code == 0);
    CHECK(r.out.find("cuda ") != std::string::npos);
    const std::vector<float> got = read_pfm_values(gpu);
    REQUIRE(got.size() == want.size());
    int64_t bad = 0;
    for (std::size_t i = 0; i < got.size(); ++i)
      if (!(std::fabs(double(got[i]) - double(want[i])) <= m.atol_scale * scale + m.rtol * std::fabs(double(want[i]))))
        ++bad;
    CHECK(bad == 0);
  }
  check_error(run(f.depth_cmd("--profile --device cuda")), "esm-depth", "--profile is CPU only");
  for (const char* flags : {"", " --precision fp16 --cuda-graph"}) {
    CAPTURE(flags);
    r = run(q(tool("esm-bench")) + " --variant S-gwc --height 64 --width 128 --runs 3 --warmup 1 --device cuda" +
            flags);
    INFO("stderr: " << r.err << "stdout: " << r.out);
    REQUIRE(r.code == 0);
    CHECK(r.out.find("device_ms median=") != std::string::npos);
    const auto last = r.out.rfind("median_ms=");
    REQUIRE(last != std::string::npos);
    CHECK(r.out.find('\n', last) == r.out.size() - 1);  // the summary is the last line
  }
}
