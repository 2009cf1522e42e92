// The command-line tools as a user runs them (subprocesses), and the
// calibration reader they use.
//
// esm-depth runs on a 96x64 crop of the bundled Middlebury pair with the
// synthetic S-gwc weights (docs/synthetic-weights.md, seed 2024) saved as
// ESMW; every network run stays that small. Failure cases check the one
// line "esm-depth: error: ..." on stderr, the exit code and that nothing
// (not even a temporary file) is left in the output folder.
#include "support/golden.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <iterator>
#include <set>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include <dirent.h>
#include <sys/stat.h>
#include <sys/wait.h>

namespace {

using esm::StereoCalib;

// ---------------------------------------------------------------------------
// Calibration files (in-process).

const char* kKittiStereo =  // KITTI stereo 2015 calib/000000.txt style (values of a real KITTI sequence)
    "P0: 7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 7.215377e+02 1.728540e+02 "
    "0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00\n"
    "P1: 7.215377e+02 0.000000e+00 6.095593e+02 -3.875744e+02 0.000000e+00 7.215377e+02 1.728540e+02 "
    "0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00\n"
    "P2: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 "
    "2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03\n"
    "P3: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 "
    "2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03\n"
    "R0_rect: 9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 "
    "7.402527e-03 4.351614e-03 9.999631e-01\n"
    "Tr_velo_to_cam: 7.533745e-03 -9.999714e-01 -6.166020e-04 -4.069766e-03 1.480249e-02 7.280733e-04 "
    "-9.998902e-01 -7.631618e-02 9.998621e-01 7.523790e-03 1.480755e-02 -2.717806e-01\n";

const char* kKittiRaw =  // calib_cam_to_cam.txt style (raw data / scene flow 2015 calib_cam_to_cam)
    "calib_time: 09-Jan-2012 13:57:47\n"
    "corner_dist: 9.950000e-02\n"
    "S_02: 1.392000e+03 5.120000e+02\n"
    "K_02: 9.597910e+02 0.000000e+00 6.960217e+02 0.000000e+00 9.569251e+02 2.241806e+02 0.000000e+00 "
    "0.000000e+00 1.000000e+00\n"
    "S_rect_02: 1.242000e+03 3.750000e+02\n"
    "P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 "
    "1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03\r\n"
    "S_rect_03: 1.242000e+03 3.750000e+02\n"
    "P_rect_03: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 "
    "1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03\n";

std::string error_of(const std::string& text) {
  try {
    esm::io::parse_calib(text, "t.txt");
  } catch (const esm::Error& e) {
    CHECK(e.code() == esm::ErrorCode::Format);
    return e.what();
  }
  return "";
}

}  // namespace

TEST_CASE("calib: the bundled MiddEval3 calib.txt") {
  const StereoCalib c = esm::io::read_calib(std::string(ESM_SOURCE_DIR) + "/examples/data/calib.txt");
  CHECK(c.format == "middlebury");
  CHECK(c.unit == "mm");
  CHECK(c.fx == doctest::Approx(999.421));
  CHECK(c.fy == doctest::Approx(999.421));
  CHECK(c.cx == doctest::Approx(294.182));
  CHECK(c.cy == doctest::Approx(252.932));
  CHECK(c.doffs == doctest::Approx(32.778));
  CHECK(c.baseline == doctest::Approx(193.001));
  CHECK(c.width == 741);
  CHECK(c.height == 497);
  // Z = f * B / (d + doffs): 999.421 * 193.001 / (40 + 32.778) mm.
  CHECK(c.depth(40.0) == doctest::Approx(999.421 * 193.001 / 72.778));
  CHECK(std::isinf(c.depth(0.0)));
  CHECK(std::isinf(c.depth(-1.0)));
  CHECK(std::isinf(c.depth(std::nan(""))));
  // doffs from cam1 when the doffs line is missing; an ETH3D-style file (doffs=0).
  const StereoCalib m = esm::io::parse_calib(
      "cam0=[1000 0 300; 0 1000 200; 0 0 1]\ncam1=[1000 0 310.5; 0 1000 200; 0 0 1]\nbaseline=100\n");
  CHECK(m.doffs == doctest::Approx(10.5));
  CHECK(m.width == 0);
  const StereoCalib e = esm::io::parse_calib(
      "cam0=[541.764 0 553.869; 0 541.764 232.396; 0 0 1]\ncam1=[541.764 0 553.869; 0 541.764 232.396; 0 0 1]\n"
      "doffs=0\nbaseline=60.2774\nwidth=941\nheight=490\nndisp=64\n");
  CHECK(e.doffs == 0.0);
  CHECK(std::isinf(e.depth(0.0)));
  CHECK(std::isinf(m.depth(-10.5)));  // d + doffs <= 0
}

TEST_CASE("calib: KITTI stereo (P2/P3) and raw (P_rect_02/P_rect_03) files") {
  const std::string path = esm_test::temp_path("kitti_calib.txt");
  {
    std::ofstream f(path, std::ios::binary);
    f << kKittiStereo;
  }
  const StereoCalib k = esm::io::read_calib(path);
  CHECK(k.format == "kitti");
  CHECK(k.unit == "m");
  CHECK(k.fx == doctest::Approx(721.5377));
  CHECK(k.fy == doctest::Approx(721.5377));
  CHECK(k.cx == doctest::Approx(609.5593));
  CHECK(k.cy == doctest::Approx(172.8540));
  CHECK(k.doffs == 0.0);
  const double b = (44.85728 + 339.5242) / 721.5377;  // -(P3[3] - P2[3]) / fx: the KITTI colour baseline, ~0.533 m
  CHECK(k.baseline == doctest::Approx(b));
  CHECK(k.baseline > 0.5);
  CHECK(k.baseline < 0.56);
  CHECK(k.depth(50.0) == doctest::Approx(721.5377 * b / 50.0));
  const StereoCalib r = esm::io::parse_calib(kKittiRaw, "calib_cam_to_cam.txt");
  CHECK(r.format == "kitti-raw");
  CHECK(r.baseline == doctest::Approx(b));
  CHECK(r.width == 1242);
  CHECK(r.height == 375);
}

TEST_CASE("calib: clear errors") {
  CHECK(error_of("hello world\n").find("not a recognised format") != std::string::npos);
  CHECK(error_of("").find("not a recognised format") != std::string::npos);
  const std::string p2_only = std::string(kKittiStereo).substr(0, std::string(kKittiStereo).find("P3:"));
  CHECK(error_of(p2_only).find("has P2 but no P3") != std::string::npos);
  CHECK(error_of("P2: 1 2 3\nP3: 1 2 3 4 5 6 7 8 9 10 11 12\n").find("line 1: P2 has 3 numbers, expected 12") !=
        std::string::npos);
  CHECK(error_of("P2: 7 0 6 4 0 7 1 0 0 0 1 0\nP3: 7 0 6 x 0 7 1 0 0 0 1 0\n").find("line 2: P3 has 'x'") !=
        std::string::npos);
  // P2 and P3 swapped: the baseline would be negative.
  CHECK(error_of("P2: 700 0 600 -300 0 700 170 0 0 0 1 0\nP3: 700 0 600 40 0 700 170 0 0 0 1 0\n")
            .find("not positive") != std::string::npos);
  CHECK(error_of("cam0=[1000 0 300; 0 1000 200; 0 0 1]\ndoffs=3\n").find("no baseline") != std::string::npos);
  CHECK(error_of("cam0=[1000 0 300; 0 1000 200]\nbaseline=1\n").find("cam0 has 6 numbers") != std::string::npos);
  CHECK(error_of("cam0=[1000 0 300; 0 1000 200; 0 0 1]\nbaseline=-5\n").find("baseline -5 must be positive") !=
        std::string::npos);
  CHECK(error_of("cam0=[1000 0 300; 0 1000 200; 0 0 1]\nbaseline=5\nbaseline=6\n").find("line 3") !=
        std::string::npos);
  try {
    esm::io::read_calib("/nonexistent/calib.txt");
    FAIL("missing file accepted");
  } catch (const esm::Error& e) {
    CHECK(e.code() == esm::ErrorCode::Io);
    CHECK(std::string(e.what()).find("/nonexistent/calib.txt") != std::string::npos);
  }
}

TEST_CASE("library: two Models in two threads at once give their serial results; profilers stay separate") {
  // docs/usage.md promises this: a Model is not thread-safe, but Models share no mutable state.
  esm::Image a, b;
  a.width = b.width = 90, a.height = b.height = 60, a.channels = b.channels = 3;
  uint32_t s = 12345;
  for (int i = 0; i < 90 * 60 * 3; ++i) {
    s = s * 1664525u + 1013904223u;
    a.pixels.push_back(static_cast<uint8_t>(s >> 24));
  }
  b.pixels = a.pixels;
  for (int y = 0; y < 60; ++y)  // b = a shifted left by 3 px
    for (int x = 0; x < 87; ++x)
      for (int c = 0; c < 3; ++c) b.pixels[std::size_t((y * 90 + x) * 3 + c)] = a.pixels[std::size_t((y * 90 + x + 3) * 3 + c)];
  esm::Model m1 = esm::Model::synthetic(esm::model_config_from_name("S-gwc"));
  esm::Model m2 = esm::Model::synthetic(esm::model_config_from_name("S-nc"));
  const esm::Disparity want1 = m1.infer(a, b), want2 = m2.infer(b, a);
  esm::Profiler p1, p2;
  m1.set_profiler(&p1);
  m2.set_profiler(&p2);
  std::vector<esm::Disparity> got1, got2;
  std::string err1, err2;
  auto work = [](esm::Model& m, const esm::Image& l, const esm::Image& r, std::vector<esm::Disparity>& out,
                 std::string& err) {
    try {
      for (int i = 0; i < 3; ++i) out.push_back(m.infer(l, r));
    } catch (const std::exception& e) {
      err = e.what();
    }
  };
  std::thread t1(work, std::ref(m1), std::cref(a), std::cref(b), std::ref(got1), std::ref(err1));
  std::thread t2(work, std::ref(m2), std::cref(b), std::cref(a), std::ref(got2), std::ref(err2));
  t1.join();
  t2.join();
  CHECK(err1.empty());
  CHECK(err2.empty());
  REQUIRE(got1.size() == 3);
  REQUIRE(got2.size() == 3);
  for (int i = 0; i < 3; ++i) {
    CHECK(got1[std::size_t(i)].values == want1.values);
    CHECK(got2[std::size_t(i)].values == want2.values);
  }
  CHECK(want1.values != want2.values);
  CHECK(p1.runs() == 3);
  CHECK(p2.runs() == 3);
  for (const esm::Profiler* p : {&p1, &p2}) {
    REQUIRE(p->stages().size() == 4);
    CHECK(p->stages()[0].name == esm::kStageFeatures);
    CHECK(p->stages()[3].name == esm::kStageEsm);
    for (const auto& st : p->stages()) CHECK(st.calls == 3);
    const esm::Profiler::Entry* stem = p->layer("stem_2.0.conv");
    REQUIRE(stem != nullptr);
    CHECK(stem->calls == 6);  // left and right, three runs
    CHECK(stem->stage == esm::kStageFeatures);
    CHECK(stem->macs > 0);
  }
  // S-gwc has group_stem, S-nc corr_stem: each profiler saw only its own model.
  CHECK(p1.layer("group_stem.conv") != nullptr);
  CHECK(p1.layer("corr_stem.conv") == nullptr);
  CHECK(p2.layer("corr_stem.conv") != nullptr);
  CHECK(p2.layer("group_stem.conv") == nullptr);
  CHECK(p1.table(0).find("feature extraction") != std::string::npos);
}

#if defined(ESM_TEST_TOOLS)

namespace {

std::string tool(const std::string& name) { return std::string(ESM_BINARY_DIR) + "/" + name; }

std::string slurp(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return std::string((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
}
void write_text(const std::string& path, const std::string& text) {
  std::ofstream f(path, std::ios::binary);
  f << text;
}
std::vector<std::string> list_dir(const std::string& dir) {
  std::vector<std::string> out;
  if (DIR* d = ::opendir(dir.c_str())) {
    while (const dirent* e = ::readdir(d)) {
      const std::string n = e->d_name;
      if (n != "." && n != "..") out.push_back(n);
    }
    ::closedir(d);
  }
  std::sort(out.begin(), out.end());
  return out;
}
std::string q(const std::string& s) { return "'" + s + "'"; }
void sh(const std::string& cmd) { REQUIRE_MESSAGE(std::system(cmd.c_str()) == 0, cmd); }
// Temporary files any esm writer might leave (".esm-depth-*", "*.tmp-<pid>") anywhere under `dir`.
bool no_temporaries(const std::string& dir) {
  for (const std::string& n : list_dir(dir)) {
    if (n.rfind(".esm-depth-", 0) == 0 || n.find(".tmp") != std::string::npos) return false;
    struct stat st {};
    if (::stat((dir + "/" + n).c_str(), &st) == 0 && S_ISDIR(st.st_mode) && !no_temporaries(dir + "/" + n))
      return false;
  }
  return true;
}

struct Run {
  int code = -1;
  std::string out, err;
  int err_lines() const { return static_cast<int>(std::count(err.begin(), err.end(), '\n')); }
};

// Runs `cmd` (a shell command line) with stdout and stderr captured.
Run run(const std::string& cmd, const std::string& env = "") {
  static int n = 0;
  const std::string base = esm_test::temp_path("cli_run_" + std::to_string(n++));
  const std::string full = env + " " + cmd + " >" + q(base + ".out") + " 2>" + q(base + ".err") + " </dev/null";
  const int st = std::system(full.c_str());
  Run r;
  r.code = WIFEXITED(st) ? WEXITSTATUS(st) : -1;
  r.out = slurp(base + ".out");
  r.err = slurp(base + ".err");
  std::remove((base + ".out").c_str());
  std::remove((base + ".err").c_str());
  return r;
}

// One-line error of `tool_name` containing `what`, exit code 1.
void check_error(const Run& r, const std::string& tool_name, const std::string& what) {
  INFO("stderr: " << r.err << "stdout: " << r.out);
  CHECK(r.code == 1);
  CHECK(r.err_lines() == 1);
  CHECK(r.err.rfind(tool_name + ": error: ", 0) == 0);
  CHECK(r.err.find(what) != std::string::npos);
}

// Shared inputs: a 96x64 crop of the bundled pair and synthetic S-gwc weights.
struct Fixture {
  std::string dir, left, right, right_small, weights, corrupt;
  esm::Image left_img;
  Fixture() {
    dir = esm_test::temp_path("cli");
    sh("rm -rf " + q(dir) + " && mkdir -p " + q(dir));
    const std::string data = std::string(ESM_SOURCE_DIR) + "/examples/data/";
    auto crop = [](const esm::Image& im, int x0, int y0, int w, int h) {
      esm::Image c;
      c.width = w, c.height = h, c.channels = im.channels;
      for (int y = 0; y < h; ++y)
        for (int x = 0; x < w; ++x)
          for (int k = 0; k < im.channels; ++k) c.pixels.push_back(im.at(x0 + x, y0 + y, k));
      return c;
    };
    const esm::Image L = esm::io::load_image(data + "left.png"), R = esm::io::load_image(data + "right.png");
    left_img = crop(L, 300, 200, 96, 64);
    left = dir + "/left.png";
    right = dir + "/right.png";
    right_small = dir + "/right_80.png";
    esm::io::save_png(left, left_img);
    esm::io::save_png(right, crop(R, 300, 200, 96, 64));
    esm::io::save_png(right_small, crop(R, 300, 200, 80, 64));
    corrupt = dir + "/corrupt.png";
    write_text(corrupt, "\x89PNG\r\n\x1a\nthis is not a PNG body");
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
  // A fresh, empty output folder.
  std::string out_dir(const std::string& name) const {
    const std::string d = dir + "/" + name;
    sh("rm -rf " + q(d) + " && mkdir -p " + q(d));
    return d;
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

struct Ply {
  std::string format;
  long vertices = -1;
  std::vector<std::string> properties;
  std::size_t header_bytes = 0;
};
Ply parse_ply_header(const std::string& bytes) {
  Ply p;
  const auto end = bytes.find("end_header\n");
  if (bytes.rfind("ply\n", 0) != 0 || end == std::string::npos) return p;
  p.header_bytes = end + 11;
  std::istringstream in(bytes.substr(0, end));
  std::string line;
  while (std::getline(in, line)) {
    if (line.rfind("format ", 0) == 0) p.format = line.substr(7);
    if (line.rfind("element vertex ", 0) == 0) p.vertices = std::stol(line.substr(15));
    if (line.rfind("property ", 0) == 0) p.properties.push_back(line.substr(9));
  }
  return p;
}
float f32_at(const std::string& b, std::size_t off) {
  uint32_t u = 0;
  for (int k = 0; k < 4; ++k) u |= uint32_t(static_cast<uint8_t>(b[off + static_cast<std::size_t>(k)])) << (8 * k);
  return esm::bits_float(u);
}

}  // namespace

TEST_CASE("esm-depth: --version and --help") {
  const Run v = run(q(tool("esm-depth")) + " --version");
  CHECK(v.code == 0);
  CHECK(v.out == std::string("esm-depth ") + ESM_VERSION_STRING + " (ESMW format " +
                     std::to_string(esm::esmw::kVersion) + ")\n");
  const Run h = run(q(tool("esm-depth")) + " --help");
  CHECK(h.code == 0);
  for (const char* flag : {"--weights", "--out-pfm", "--out-png16", "--out-color", "--out-depth", "--out-ply",
                           "--calib", "--fx", "--baseline", "--doffs", "--threads", "--device", "--profile",
                           "--left-dir", "--right-dir", "--out-dir", "--list", "--save"})
    CHECK_MESSAGE(h.out.find(flag) != std::string::npos, flag);
}

// The tools bound OpenMP's idle spin themselves (examples/common/cli.h,
// ensure_bounded_omp_wait): with none of the three variables set they
// re-execute with GOMP_SPINCOUNT=5000 and KMP_BLOCKTIME=0; a variable the
// user set is kept and nothing is added. --profile's header reports them.
TEST_CASE("esm-depth: the OpenMP wait settings, bounded by default, the user's kept") {
  const Fixture& f = fixture();
  const std::string o = f.out_dir("omp_wait");
  const std::string clean = "env -u OMP_WAIT_POLICY -u GOMP_SPINCOUNT -u KMP_BLOCKTIME -u ESM_REEXECED";
  const Run d = run(f.depth_cmd("--out-pfm " + q(o + "/a.pfm") + " --threads 2 --profile"), clean);
  INFO("stdout: " << d.out << "\nstderr: " << d.err);
  REQUIRE(d.code == 0);
  CHECK(d.out.find("OMP_WAIT_POLICY=(unset) GOMP_SPINCOUNT=5000 KMP_BLOCKTIME=0") != std::string::npos);
  const Run p = run(f.depth_cmd("--out-pfm " + q(o + "/b.pfm") + " --threads 2 --profile"),
                    clean + " OMP_WAIT_POLICY=PASSIVE");
  INFO("stdout: " << p.out << "\nstderr: " << p.err);
  REQUIRE(p.code == 0);
  CHECK(p.out.find("OMP_WAIT_POLICY=PASSIVE GOMP_SPINCOUNT=(unset) KMP_BLOCKTIME=(unset)") != std::string::npos);
  const Run s = run(f.depth_cmd("--out-pfm " + q(o + "/c.pfm") + " --threads 2 --profile"),
                    clean + " GOMP_SPINCOUNT=100");
  REQUIRE(s.code == 0);
  CHECK(s.out.find("OMP_WAIT_POLICY=(unset) GOMP_SPINCOUNT=100 KMP_BLOCKTIME=(unset)") != std::string::npos);
}

TEST_CASE("esm-depth: every output on a 96x64 pair, well-formed, depth formula") {
  const Fixture& f = fixture();
  const std::string o = f.out_dir("all");
  const double fx = 999.421, B = 193.001, doffs = 32.778;
  const Run r = run(f.depth_cmd("--out-pfm " + q(o + "/d.pfm") + " --out-png16 " + q(o + "/d16.png") +
                                " --out-color " + q(o + "/c.png") + " --out-depth " + q(o + "/z.pfm") +
                                " --out-ply " + q(o + "/p.ply") + " --fx 999.421 --baseline 193.001 --doffs 32.778" +
                                " --threads 2 --profile"));
  INFO("stdout: " << r.out << "\nstderr: " << r.err);
  REQUIRE(r.code == 0);
  CHECK(r.err.empty());
  CHECK(list_dir(o) == std::vector<std::string>({"c.png", "d.pfm", "d16.png", "p.ply", "z.pfm"}));

  // Disparity PFM: input size, finite.
  int w = 0, h = 0;
  const std::vector<float> d = esm::io::read_pfm(o + "/d.pfm", w, h);
  REQUIRE(w == 96);
  REQUIRE(h == 64);
  CHECK(slurp(o + "/d.pfm").rfind("Pf\n96 64\n-1\n", 0) == 0);
  for (float v : d) REQUIRE(std::isfinite(v));
  // PNG16: round(d * 256), 0 where d <= 0.
  int w16 = 0, h16 = 0;
  const std::vector<uint16_t> d16 = esm::io::load_image16(o + "/d16.png", w16, h16);
  REQUIRE(w16 == 96);
  REQUIRE(h16 == 64);
  for (std::size_t i = 0; i < d.size(); ++i) {
    const double want = d[i] > 0 ? std::min(65535.0, std::round(double(d[i]) * 256.0)) : 0.0;
    REQUIRE(double(d16[i]) == want);
  }
  // Colour: disparity beside the left image.
  const esm::Image col = esm::io::load_image(o + "/c.png");
  CHECK(col.width == 192);
  CHECK(col.height == 64);
  CHECK(col.channels == 3);
  CHECK(col.at(10, 20, 0) == f.left_img.at(10, 20, 0));
  // Depth: Z = fx * B / (d + doffs), inf where invalid.
  int wz = 0, hz = 0;
  const std::vector<float> z = esm::io::read_pfm(o + "/z.pfm", wz, hz);
  REQUIRE(wz == 96);
  REQUIRE(hz == 64);
  long valid = 0;
  for (std::size_t i = 0; i < d.size(); ++i) {
    if (d[i] > 0 && d[i] + doffs > 0) {
      ++valid;
      REQUIRE(z[i] == doctest::Approx(fx * B / (double(d[i]) + doffs)).epsilon(1e-6));
    } else {
      REQUIRE(std::isinf(z[i]));
    }
  }
  const std::size_t px = 37 * 96 + 51;  // one pixel, spelled out
  CHECK(z[px] == doctest::Approx(999.421 * 193.001 / (d[px] + 32.778)).epsilon(1e-6));
  // PLY: header, one vertex per valid pixel, x/y from the image centre.
  const std::string ply = slurp(o + "/p.ply");
  const Ply p = parse_ply_header(ply);
  CHECK(p.format == "binary_little_endian 1.0");
  CHECK(p.vertices == valid);
  CHECK(p.properties == std::vector<std::string>({"float x", "float y", "float z", "uchar red", "uchar green",
                                                  "uchar blue"}));
  CHECK(ply.size() == p.header_bytes + std::size_t(valid) * 15);
  if (valid > 0) {
    std::size_t first = 0;
    while (!(d[first] > 0)) ++first;
    const int u = int(first % 96), v = int(first / 96);
    const double Z = fx * B / (double(d[first]) + doffs);
    CHECK(f32_at(ply, p.header_bytes + 0) == doctest::Approx((u - 47.5) * Z / fx).epsilon(1e-5));
    CHECK(f32_at(ply, p.header_bytes + 4) == doctest::Approx((v - 31.5) * Z / fx).epsilon(1e-5));
    CHECK(f32_at(ply, p.header_bytes + 8) == doctest::Approx(Z).epsilon(1e-6));
    CHECK(static_cast<uint8_t>(ply[p.header_bytes + 12]) == f.left_img.at(u, v, 0));
  }
  // The profile table: the paper's four stages and the layers.
  for (const char* s : {esm::kStageFeatures, esm::kStageCostVolume, esm::kStageAggregation, esm::kStageEsm})
    CHECK_MESSAGE(r.out.find(s) != std::string::npos, s);
  CHECK(r.out.find("conv_f2.conv") != std::string::npos);
  CHECK(r.out.find("aggregation_out.conv1.0.conv") != std::string::npos);
  CHECK(r.out.find("2 thread(s)") != std::string::npos);
}

TEST_CASE("esm-depth: --calib (KITTI) depth, and a .ckpt gives the same disparity as its .esmw") {
  const Fixture& f = fixture();
  const std::string o = f.out_dir("calib");
  write_text(f.dir + "/kitti.txt", kKittiStereo);
  const Run r = run(f.depth_cmd("--calib " + q(f.dir + "/kitti.txt") + " --out-depth " + q(o + "/z.pfm") +
                                " --out-pfm " + q(o + "/d.pfm")));
  INFO(r.err);
  REQUIRE(r.code == 0);
  int w = 0, h = 0;
  const std::vector<float> d = esm::io::read_pfm(o + "/d.pfm", w, h);
  const std::vector<float> z = esm::io::read_pfm(o + "/z.pfm", w, h);
  const StereoCalib k = esm::io::parse_calib(kKittiStereo);
  for (std::size_t i = 0; i < d.size(); ++i) {
    if (d[i] > 0) REQUIRE(z[i] == doctest::Approx(k.fx * k.baseline / double(d[i])).epsilon(1e-6));
    else REQUIRE(std::isinf(z[i]));
  }
  // The reference-format checkpoint of the same synthetic weights, straight to --weights.
  const std::string ckpt = std::string(ESM_SOURCE_DIR) + "/tests/fixtures/ckpt_real/esmstereo_S_gwc_synthetic.ckpt";
  if (!esm_test::file_exists(ckpt)) return;
  const Run c = run(q(tool("esm-depth")) + " --weights " + q(ckpt) + " --left " + q(f.left) + " --right " +
                    q(f.right) + " --out-pfm " + q(o + "/ckpt.pfm"));
  INFO(c.err);
  REQUIRE(c.code == 0);
  CHECK(slurp(o + "/ckpt.pfm") == slurp(o + "/d.pfm"));
}

TEST_CASE("esm-depth: errors are one line, exit 1, and leave nothing behind") {
  const Fixture& f = fixture();
  const std::string exe = q(tool("esm-depth"));
  const std::string o = f.out_dir("errors");
  const std::string outs = " --out-pfm " + q(o + "/d.pfm") + " --out-color " + q(o + "/c.png");
  struct Case {
    const char* name;
    std::string cmd, what;
  };
  const std::vector<Case> cases = {
      {"unknown flag", f.depth_cmd("--bogus 1" + outs), "unknown argument '--bogus'"},
      {"missing value", f.depth_cmd(outs + " --threads"), "flag --threads needs a value"},
      {"value is a flag", f.depth_cmd("--out-pfm --profile"), "needs a value, got the flag --profile"},
      {"missing --left", exe + " --weights " + q(f.weights) + " --right " + q(f.right) + outs,
       "missing required flag --left"},
      {"missing --weights", exe + " --left " + q(f.left) + " --right " + q(f.right) + outs,
       "missing required flag --weights"},
      {"unreadable weights", exe + " --weights " + q(f.dir + "/none.esmw") + " --left " + q(f.left) + " --right " +
                                 q(f.right) + outs,
       "none.esmw"},
      {"no output", f.depth_cmd(""), "nothing to write"},
      {"unreadable image", exe + " --weights " + q(f.weights) + " --left " + q(f.corrupt) + " --right " + q(f.right) +
                               outs,
       "corrupt.png"},
      {"missing image", exe + " --weights " + q(f.weights) + " --left " + q(f.dir + "/nope.png") + " --right " +
                            q(f.right) + outs,
       "nope.png"},
      {"size mismatch", exe + " --weights " + q(f.weights) + " --left " + q(f.left) + " --right " +
                            q(f.right_small) + outs,
       "is 96x64 but right image"},
      {"unwritable output dir", f.depth_cmd("--out-pfm " + q(o + "/d.pfm") + " --out-png16 /nonexistent/dir/d.png"),
       "folder '/nonexistent/dir' does not exist"},
      {"output is a folder", f.depth_cmd("--out-pfm " + q(o + "/d.pfm") + " --out-color " + q(o)), "it is a folder"},
      {"output under a file", f.depth_cmd("--out-pfm " + q(f.left + "/d.pfm")), "is not a folder"},
      {"same output twice", f.depth_cmd("--out-pfm " + q(o + "/d.pfm") + " --out-depth " + q(o + "/d.pfm") +
                                        " --fx 1 --baseline 1"),
       "is also given for another output"},
      {"overwrite an input", f.depth_cmd("--out-png16 " + q(f.left)), "would overwrite an input"},
      {"depth without camera", f.depth_cmd("--out-depth " + q(o + "/z.pfm")), "needs the camera"},
      {"fx without baseline", f.depth_cmd("--out-depth " + q(o + "/z.pfm") + " --fx 700"), "go together"},
      {"negative baseline", f.depth_cmd("--out-depth " + q(o + "/z.pfm") + " --fx 700 --baseline -1"),
       "--baseline must be positive"},
      {"calib and fx", f.depth_cmd("--out-depth " + q(o + "/z.pfm") + " --fx 700 --baseline 1 --calib " +
                                   q(std::string(ESM_SOURCE_DIR) + "/examples/data/calib.txt")),
       "cannot be combined"},
      {"bad calib", f.depth_cmd("--out-ply " + q(o + "/p.ply") + " --calib " + q(f.left)), "left.png"},
      {"bad number", f.depth_cmd(outs + " --fx 7x0 --baseline 1"), "flag --fx needs a number, got '7x0'"},
      {"threads 0", f.depth_cmd(outs + " --threads 0"), "--threads needs an integer"},
      {"bad device", f.depth_cmd(outs + " --device tpu"), "--device must be cpu or cuda"},
#if !defined(ESM_HAVE_CUDA)
      {"cuda not built", f.depth_cmd(outs + " --device cuda"), "built without CUDA"},
#endif
      {"mixed modes", f.depth_cmd(outs + " --out-dir " + q(o)), "is for a single pair"},
  };
  for (const Case& c : cases) {
    CAPTURE(c.name);
    check_error(run(c.cmd), "esm-depth", c.what);
    CHECK(list_dir(o).empty());
  }
  CHECK(no_temporaries(f.dir));
}

TEST_CASE("esm-depth: a failing later output rolls back; existing files are replaced only on success") {
  const Fixture& f = fixture();
  const std::string o = f.out_dir("atomic");
  const std::string cmd = f.depth_cmd("--out-pfm " + q(o + "/d.pfm") + " --out-png16 " + q(o + "/d.png") +
                                      " --out-color " + q(o + "/c.png"));
  // Nothing there before: the pfm and png16 written before the colour output failed are removed.
  Run r = run(cmd, "ESM_DEPTH_FAIL_OUTPUT=color");
  check_error(r, "esm-depth", "injected failure");
  CHECK(list_dir(o).empty());
  // Old files keep their content when the run fails...
  write_text(o + "/d.pfm", "old pfm");
  write_text(o + "/c.png", "old png");
  r = run(cmd, "ESM_DEPTH_FAIL_OUTPUT=color");
  check_error(r, "esm-depth", "cannot write '" + o + "/c.png'");
  CHECK(slurp(o + "/d.pfm") == "old pfm");
  CHECK(slurp(o + "/c.png") == "old png");
  CHECK(list_dir(o) == std::vector<std::string>({"c.png", "d.pfm"}));
  // ...and are replaced when it succeeds.
  r = run(cmd);
  INFO(r.err);
  REQUIRE(r.code == 0);
  CHECK(list_dir(o) == std::vector<std::string>({"c.png", "d.pfm", "d.png"}));
  CHECK(no_temporaries(o));
  int w = 0, h = 0;
  esm::io::read_pfm(o + "/d.pfm", w, h);
  CHECK(w == 96);
  CHECK(esm::io::load_image(o + "/c.png").width == 192);
}

TEST_CASE("esm-depth: sequence mode skips a corrupt frame, writes the others, summarises, exits 2") {
  const Fixture& f = fixture();
  const std::string A = f.out_dir("seq_left"), B = f.out_dir("seq_right"), C = f.out_dir("seq_out");
  for (const char* n : {"000000.png", "000001.png", "000002.png"}) {
    sh("cp " + q(n == std::string("000001.png") ? f.corrupt : f.left) + " " + q(A + "/" + n));
    sh("cp " + q(f.right) + " " + q(B + "/" + n));
  }
  write_text(A + "/notes.txt", "not an image: ignored");
  const std::string base = q(tool("esm-depth")) + " --weights " + q(f.weights) + " --left-dir " + q(A) +
                           " --right-dir " + q(B) + " --out-dir " + q(C);
  const Run r = run(base + " --save pfm,png16");
  INFO("stdout: " << r.out << "\nstderr: " << r.err);
  CHECK(r.code == 2);  // documented: some frames skipped
  CHECK(r.err.find("esm-depth: skipped frame '000001.png'") != std::string::npos);
  CHECK(r.err.find("[1/3] 000000.png") != std::string::npos);  // plain progress lines (stderr is not a terminal)
  CHECK(r.err.find("[3/3] 000002.png") != std::string::npos);
  CHECK(r.out.find("3 frame(s), 2 written") != std::string::npos);
  CHECK(r.out.find("1 failure(s)") != std::string::npos);
  CHECK(r.out.find("per frame: mean") != std::string::npos);
  CHECK(r.out.find("median") != std::string::npos);
  CHECK(list_dir(C) == std::vector<std::string>({"000000.pfm", "000000.png", "000002.pfm", "000002.png"}));
  int w = 0, h = 0;
  esm::io::read_pfm(C + "/000002.pfm", w, h);
  CHECK(w == 96);
  CHECK(h == 64);
  // Same frames as a single run: the model and its buffers are reused without changing results.
  const Run one = run(f.depth_cmd("--out-pfm " + q(f.dir + "/one.pfm")));
  REQUIRE(one.code == 0);
  CHECK(slurp(f.dir + "/one.pfm") == slurp(C + "/000000.pfm"));
  std::remove((f.dir + "/one.pfm").c_str());

  // --list picks frames (and their order); every frame fine: exit 0.
  const std::string C2 = f.out_dir("seq_out2");
  write_text(f.dir + "/list.txt", "# frames\n000002.png\n\n");
  const Run l = run(base.substr(0, base.find(" --out-dir")) + " --out-dir " + q(C2) + " --list " +
                    q(f.dir + "/list.txt") + " --save color");
  INFO(l.err);
  CHECK(l.code == 0);
  CHECK(list_dir(C2) == std::vector<std::string>({"000002_color.png"}));
  // Fatal problems are found before any frame runs.
  check_error(run(base + " --save pfm,jpeg"), "esm-depth", "unknown output kind 'jpeg'");
  check_error(run(base + " --save depth"), "esm-depth", "needs the camera");
  check_error(run(q(tool("esm-depth")) + " --weights " + q(f.weights) + " --left-dir " + q(A) + " --right-dir " +
                  q(B) + " --out-dir " + q(f.dir + "/missing")),
              "esm-depth", "does not exist");
  check_error(run(q(tool("esm-depth")) + " --weights " + q(f.weights) + " --left-dir " + q(A) + " --right-dir " +
                  q(B) + " --out-dir " + q(A)),
              "esm-depth", "must differ");
  // Every frame failing is an error (exit 1) after the summary.
  const std::string C3 = f.out_dir("seq_out3");
  write_text(f.dir + "/bad.txt", "000001.png\n");
  const Run bad = run(q(tool("esm-depth")) + " --weights " + q(f.weights) + " --left-dir " + q(A) + " --right-dir " +
                      q(B) + " --out-dir " + q(C3) + " --list " + q(f.dir + "/bad.txt"));
  CHECK(bad.code == 1);
  CHECK(bad.err.find("esm-depth: error: no frame could be processed") != std::string::npos);
  CHECK(list_dir(C3).empty());
  CHECK(no_temporaries(f.dir));
}

TEST_CASE("esm-convert and esm-eval: error cases") {
  const Fixture& f = fixture();
  const std::string conv = q(tool("esm-convert")), eval = q(tool("esm-eval"));
  const std::string o = f.out_dir("convert");
  check_error(run(conv), "esm-convert", "expected IN.ckpt and OUT.esmw");
  check_error(run(conv + " --bogus a b"), "esm-convert", "unknown flag '--bogus'");
  check_error(run(conv + " " + q(f.dir + "/none.ckpt") + " " + q(o + "/w.esmw")), "esm-convert", "none.ckpt");
  check_error(run(conv + " " + q(f.left) + " " + q(o + "/w.esmw")), "esm-convert", "left.png");
  check_error(run(conv + " a.ckpt b.esmw --max-disp 0"), "esm-convert", "--max-disp");
  CHECK(list_dir(o).empty());
  const std::string ckpt = std::string(ESM_SOURCE_DIR) + "/tests/fixtures/ckpt_real/esmstereo_S_gwc_synthetic.ckpt";
  if (esm_test::file_exists(ckpt)) {
    check_error(run(conv + " " + q(ckpt) + " /nonexistent/dir/w.esmw"), "esm-convert", "/nonexistent/dir/w.esmw");
    const Run ok = run(conv + " " + q(ckpt) + " " + q(o + "/w.esmw"));
    INFO(ok.err);
    CHECK(ok.code == 0);
    CHECK(list_dir(o) == std::vector<std::string>({"w.esmw"}));
  }

  // esm-eval: a prediction scored against itself is perfect; mistakes are one-line errors.
  std::vector<float> disp(96 * 64, 5.0f);
  esm::io::write_pfm(f.dir + "/pred.pfm", 96, 64, disp);
  esm::io::write_pfm(f.dir + "/pred_small.pfm", 80, 64, std::vector<float>(80 * 64, 5.0f));
  const Run self = run(eval + " --pred " + q(f.dir + "/pred.pfm") + " --gt " + q(f.dir + "/pred.pfm"));
  CHECK(self.code == 0);
  CHECK(self.out.find("epe=0.000000") != std::string::npos);
  check_error(run(eval + " --gt " + q(f.dir + "/pred.pfm")), "esm-eval", "missing required flag --pred");
  check_error(run(eval + " --pred " + q(f.dir + "/pred.pfm") + " --gt " + q(f.dir + "/pred.pfm") + " --bogus"),
              "esm-eval", "unknown argument '--bogus'");
  check_error(run(eval + " --pred " + q(f.corrupt) + " --gt " + q(f.dir + "/pred.pfm")), "esm-eval", "corrupt.png");
  check_error(run(eval + " --pred " + q(f.dir + "/pred.pfm") + " --gt " + q(f.dir + "/pred_small.pfm")), "esm-eval",
              "prediction is 96x64, ground truth 80x64");
  check_error(run(eval + " --pred " + q(f.dir + "/pred.pfm") + " --gt " + q(f.dir + "/pred.pfm") + " --divisor 0"),
              "esm-eval", "--divisor must be positive");
  check_error(run(eval + " --pred " + q(f.dir + "/pred.pfm") + " --gt " + q(f.dir + "/x.txt")), "esm-eval",
              "cannot tell the format");
  std::remove((f.dir + "/pred.pfm").c_str());
  std::remove((f.dir + "/pred_small.pfm").c_str());
}

#endif  // ESM_TEST_TOOLS
