// esm-depth: disparity and depth from a rectified stereo pair with ESMStereo.
//
//   esm-depth --weights W --left L --right R [--out-pfm D.pfm] [--out-png16 D.png]
//             [--out-color C.png] [--fx F --baseline B [--doffs X] | --calib FILE]
//             [--out-depth Z.pfm] [--out-ply P.ply] [--threads N] [--profile]
//             [--device cpu [--precision fp32|bf16] | --device cuda [--precision fp32|fp16] [--cuda-graph]]
//   esm-depth --weights W --left-dir A --right-dir B --out-dir C [--list FILE]
//             [--save pfm,png16,color,depth,ply] [camera flags] [--threads N] [--device D] [--profile]
//   esm-depth --version | --help
//
// W is an .esmw file or a PyTorch checkpoint (.ckpt/.pth, converted on the
// fly). Outputs (see docs/usage.md for the formats):
//   --out-pfm    disparity, px at the input resolution, single-channel PFM
//   --out-png16  disparity as a KITTI 16-bit PNG: round(d * 256), 0 = invalid
//   --out-color  colour-mapped disparity with the left image beside it (8-bit PNG)
//   --out-depth  depth Z = fx * baseline / (d + doffs) in the baseline's unit, PFM, inf = invalid
//   --out-ply    coloured point cloud of the valid pixels (binary little-endian PLY)
//
// Nothing partial is ever left behind: every argument, input and output
// folder is checked before the network runs; all outputs of a frame are
// written to temporary files in their folders and renamed into place only
// when every one of them was written (files they replace keep their old
// content on failure). Any error prints one line "esm-depth: error: ..."
// and exits with 1.
//
// Sequence mode pairs the images of A and B by file name (sorted; --list
// gives names and order instead), runs one Model over all of them, writes
// C/<stem>.pfm, C/<stem>.png (png16), C/<stem>_color.png, C/<stem>_depth.pfm
// and C/<stem>.ply as --save asks (default pfm), skips frames that cannot be
// read or written with a message, and ends with a timing summary.
// Exit codes: 0 every frame written; 2 some frames skipped (the others
// written); 1 an error, or no frame could be written.
//
// Test hook: ESM_DEPTH_FAIL_OUTPUT=<pfm|png16|color|depth|ply> makes writing
// that output fail (after the earlier outputs of the frame were written), to
// exercise the roll-back.
#include <esm/esm.h>

#include "common/cli.h"
#include "common/device.h"

#include <algorithm>
#include <cctype>
#include <cerrno>
#include <chrono>
#include <climits>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <functional>
#include <limits>
#include <map>
#include <memory>
#include <set>
#include <string>
#include <vector>

#include <dirent.h>
#include <sys/stat.h>
#include <unistd.h>

namespace {

using esm::ErrorCode;

const char* const kUsage =
    "usage: esm-depth --weights W --left L --right R [outputs] [camera] [options]\n"
    "       esm-depth --weights W --left-dir A --right-dir B --out-dir C [--list FILE]\n"
    "                 [--save pfm,png16,color,depth,ply] [camera] [options]\n"
    "\n"
    "  --weights W        ESMStereo weights: .esmw, or a PyTorch .ckpt/.pth (converted on load)\n"
    "  --left L --right R rectified stereo pair, same size (PNG, JPEG, BMP, TGA, PNM)\n"
    "outputs (at least one, or --profile):\n"
    "  --out-pfm D.pfm    disparity in px, single-channel little-endian PFM (rows bottom to top)\n"
    "  --out-png16 D.png  disparity as KITTI 16-bit PNG, round(d * 256), 0 = invalid\n"
    "  --out-color C.png  colour-mapped disparity beside the left image\n"
    "  --out-depth Z.pfm  depth fx * baseline / (d + doffs) in the baseline's unit, inf = invalid\n"
    "  --out-ply P.ply    coloured point cloud of the valid pixels (binary little-endian)\n"
    "camera (needed by --out-depth / --out-ply):\n"
    "  --calib FILE       Middlebury calib.txt (mm) or KITTI calib (P2/P3 or P_rect_02/P_rect_03, m)\n"
    "  --fx F --baseline B [--doffs X]\n"
    "                     focal length (px), baseline (any unit: depth comes out in it) and\n"
    "                     principal-point offset (px, default 0); principal point = image centre\n"
    "sequence mode:\n"
    "  --left-dir A --right-dir B --out-dir C\n"
    "                     every image of A with the same file name in B (sorted by name)\n"
    "  --list FILE        file names to process, one per line (instead of all of A)\n"
    "  --save KINDS       comma-separated: pfm, png16, color, depth, ply (default pfm); writes\n"
    "                     C/<stem>.pfm, .png, _color.png, _depth.pfm, .ply\n"
    "                     exit code 0: all frames written, 2: some skipped, 1: error / none written\n"
    "options:\n"
    "  --threads N        OpenMP threads (default: all cores, or OMP_NUM_THREADS)\n"
    "  --device cpu|cuda  where the network runs (default cpu; cuda needs a build with ESM_CUDA)\n"
    "  --precision fp32|bf16|fp16\n"
    "                     cpu: float32 (default) or bf16 (bfloat16 dense convs, float32 accumulation;\n"
    "                     AMX / AVX512-BF16 when the CPU has them); with --device cuda: fp32 or fp16\n"
    "                     (float16 activations, float32 math)\n"
    "  --cuda-graph       with --device cuda: capture the network once per image size, then replay it\n"
    "  --profile          print a per-stage and per-layer time table\n"
    "  --version, --help\n"
    "environment:\n"
    "  OMP_WAIT_POLICY    when it, GOMP_SPINCOUNT and KMP_BLOCKTIME are all unset, esm-depth bounds\n"
    "                     OpenMP's idle spinning (GOMP_SPINCOUNT=5000, KMP_BLOCKTIME=0) and\n"
    "                     re-executes itself once; PASSIVE suits cores shared with other busy\n"
    "                     programs, ACTIVE dedicated ones\n"
    "  ESM_PAIR_PARALLEL=0  with --threads 2 on the CPU, do not run the left and right images'\n"
    "                     feature branches side by side (on by default: S-gwc 8-18% faster, 5-45 MB\n"
    "                     more memory; docs/usage.md)\n";

// ---------------------------------------------------------------------------
// Paths.

bool path_exists(const std::string& p) {
  struct stat st {};
  return ::stat(p.c_str(), &st) == 0;
}
bool is_dir(const std::string& p) {
  struct stat st {};
  return ::stat(p.c_str(), &st) == 0 && S_ISDIR(st.st_mode);
}
std::string dir_of(const std::string& p) {
  const auto s = p.find_last_of('/');
  if (s == std::string::npos) return ".";
  return s == 0 ? "/" : p.substr(0, s);
}
std::string base_of(const std::string& p) {
  const auto s = p.find_last_of('/');
  return s == std::string::npos ? p : p.substr(s + 1);
}
std::string join(const std::string& dir, const std::string& name) {
  return dir.empty() || dir.back() == '/' ? dir + name : dir + "/" + name;
}
// Canonical form for comparing paths (the file itself need not exist).
std::string canonical(const std::string& p) {
  char buf[PATH_MAX];
  if (::realpath(p.c_str(), buf)) return buf;
  if (::realpath(dir_of(p).c_str(), buf)) return join(buf, base_of(p));
  return p;
}

// An output path: its folder must exist and be writable, it must not be a folder.
void check_output_path(const std::string& what, const std::string& path) {
  ESM_REQUIRE(!path.empty(), ErrorCode::InvalidArgument, what, " is empty");
  ESM_REQUIRE(path.back() != '/', ErrorCode::InvalidArgument, what, " '", path, "' names a folder, not a file");
  const std::string dir = dir_of(path);
  ESM_REQUIRE(path_exists(dir), ErrorCode::Io, "cannot write ", what, " '", path, "': folder '", dir,
              "' does not exist");
  ESM_REQUIRE(is_dir(dir), ErrorCode::Io, "cannot write ", what, " '", path, "': '", dir, "' is not a folder");
  ESM_REQUIRE(::access(dir.c_str(), W_OK | X_OK) == 0, ErrorCode::Io, "cannot write ", what, " '", path,
              "': folder '", dir, "' is not writable");
  ESM_REQUIRE(!is_dir(path), ErrorCode::Io, "cannot write ", what, " '", path, "': it is a folder");
  ESM_REQUIRE(base_of(path).size() <= 200, ErrorCode::InvalidArgument, what, " '", path,
              "': file name longer than 200 characters");
}

// ---------------------------------------------------------------------------
// All-or-nothing writing of one frame's outputs.

class OutputTransaction {
 public:
  OutputTransaction() {
    const char* f = std::getenv("ESM_DEPTH_FAIL_OUTPUT");
    if (f) fault_ = f;
  }
  OutputTransaction(const OutputTransaction&) = delete;
  OutputTransaction& operator=(const OutputTransaction&) = delete;
  ~OutputTransaction() {
    if (done_) return;
    for (const Item& it : items_) std::remove(it.staged.c_str());
  }

  // Writes output `kind` for `path`: `write(p)` writes the whole file to p,
  // a temporary name in path's folder.
  void add(const std::string& kind, const std::string& path, const std::function<void(const std::string&)>& write) {
    static int counter = 0;
    Item it;
    it.path = path;
    it.staged = join(dir_of(path), ".esm-depth-" + std::to_string(static_cast<long>(::getpid())) + "-" +
                                       std::to_string(counter++) + ".tmp");
    items_.push_back(it);
    ESM_REQUIRE(fault_ != kind, ErrorCode::Io, "cannot write '", path,
                "': injected failure (ESM_DEPTH_FAIL_OUTPUT=", kind, ")");
    write(it.staged);
  }

  // Renames every staged file into place. When one rename fails, the
  // files already moved are put back (the replaced ones from a hard-link
  // backup) and Io is thrown.
  void commit() {
    for (Item& it : items_) {
      if (!path_exists(it.path)) continue;
      const std::string bak = it.staged + ".bak";
      if (::link(it.path.c_str(), bak.c_str()) == 0) it.backup = bak;
    }
    for (std::size_t i = 0; i < items_.size(); ++i) {
      if (std::rename(items_[i].staged.c_str(), items_[i].path.c_str()) == 0) continue;
      const int e = errno;
      for (std::size_t j = 0; j < items_.size(); ++j) {
        const Item& it = items_[j];
        if (j < i) {
          if (!it.backup.empty()) std::rename(it.backup.c_str(), it.path.c_str());
          else std::remove(it.path.c_str());
        } else {
          std::remove(it.staged.c_str());
        }
        if (!it.backup.empty()) std::remove(it.backup.c_str());
      }
      done_ = true;
      esm::fail(ErrorCode::Io, "cannot write '", items_[i].path, "': ", std::strerror(e));
    }
    for (const Item& it : items_)
      if (!it.backup.empty()) std::remove(it.backup.c_str());
    done_ = true;
  }

  std::vector<std::string> paths() const {
    std::vector<std::string> p;
    for (const Item& it : items_) p.push_back(it.path);
    return p;
  }

 private:
  struct Item {
    std::string path, staged, backup;
  };
  std::vector<Item> items_;
  std::string fault_;
  bool done_ = false;
};

// ---------------------------------------------------------------------------
// Camera and the outputs computed from a disparity map.

struct Camera {
  bool set = false;
  esm::StereoCalib calib;
  std::string source;           // the calib file, or "" for --fx/--baseline
  bool centre_from_image = false;

  // The calibration for an image of w x h (principal point filled in when not given).
  esm::StereoCalib for_image(int w, int h) const {
    esm::StereoCalib c = calib;
    if (centre_from_image) {
      c.cx = (w - 1) / 2.0;
      c.cy = (h - 1) / 2.0;
    }
    return c;
  }
};

Camera camera_from_args(const esm_cli::Args& a) {
  Camera cam;
  const bool manual = a.has("--fx") || a.has("--baseline") || a.has("--doffs");
  if (a.has("--calib")) {
    ESM_REQUIRE(!manual, ErrorCode::InvalidArgument, "--calib cannot be combined with --fx/--baseline/--doffs");
    cam.source = a.get("--calib");
    cam.calib = esm::io::read_calib(cam.source);
    cam.set = true;
  } else if (manual) {
    ESM_REQUIRE(a.has("--fx") && a.has("--baseline"), ErrorCode::InvalidArgument,
                "--fx, --baseline and --doffs go together: pass at least --fx F and --baseline B");
    esm::StereoCalib& c = cam.calib;
    c.fx = c.fy = a.number("--fx", 0);
    c.baseline = a.number("--baseline", 0);
    c.doffs = a.number("--doffs", 0);
    ESM_REQUIRE(c.fx > 0, ErrorCode::InvalidArgument, "--fx must be positive, got ", a.get("--fx"));
    ESM_REQUIRE(c.baseline > 0, ErrorCode::InvalidArgument, "--baseline must be positive, got ", a.get("--baseline"));
    c.format = "flags";
    cam.centre_from_image = true;
    cam.set = true;
  }
  return cam;
}

void warn_if_calib_size_differs(const Camera& cam, int w, int h) {
  const esm::StereoCalib& c = cam.calib;
  if (!cam.set || cam.centre_from_image || c.width <= 0 || c.height <= 0) return;
  if (c.width == w && c.height == h) return;
  std::fprintf(stderr,
               "esm-depth: warning: calibration '%s' is for %dx%d images, the input is %dx%d "
               "(intrinsics used as given)\n",
               cam.source.c_str(), c.width, c.height, w, h);
}

std::vector<uint16_t> to_png16(const esm::Disparity& d) {
  std::vector<uint16_t> out(d.values.size());
  for (std::size_t i = 0; i < out.size(); ++i) {
    const float v = d.values[i];
    out[i] = (std::isfinite(v) && v > 0)
                 ? static_cast<uint16_t>(std::min(65535.0, std::round(static_cast<double>(v) * 256.0)))
                 : uint16_t(0);
  }
  return out;
}

std::vector<float> to_depth(const esm::Disparity& d, const esm::StereoCalib& c) {
  std::vector<float> z(d.values.size());
  for (std::size_t i = 0; i < z.size(); ++i) z[i] = static_cast<float>(c.depth(d.values[i]));
  return z;
}

void put_f32(std::vector<uint8_t>& out, float f) {
  const uint32_t b = esm::float_bits(f);
  for (int k = 0; k < 4; ++k) out.push_back(static_cast<uint8_t>(b >> (8 * k)));
}

// Binary little-endian PLY: x, y, z float32 and red, green, blue uchar per valid pixel.
// Camera frame of the left camera: x right, y down, z forward (OpenCV convention).
std::vector<uint8_t> ply_bytes(const std::vector<float>& z, int w, int h, const esm::Image& left,
                               const esm::StereoCalib& c) {
  std::size_t n = 0;
  for (float v : z)
    if (std::isfinite(v)) ++n;
  std::string header = "ply\nformat binary_little_endian 1.0\ncomment written by esm-depth " +
                       std::string(ESM_VERSION_STRING) + "\ncomment left camera frame: x right, y down, z forward";
  if (!c.unit.empty()) header += "; unit " + c.unit;
  header += "\nelement vertex " + std::to_string(n) +
            "\nproperty float x\nproperty float y\nproperty float z\n"
            "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n";
  std::vector<uint8_t> out(header.begin(), header.end());
  out.reserve(out.size() + n * 15);
  for (int v = 0; v < h; ++v)
    for (int u = 0; u < w; ++u) {
      const float Z = z[static_cast<std::size_t>(v) * static_cast<std::size_t>(w) + static_cast<std::size_t>(u)];
      if (!std::isfinite(Z)) continue;
      put_f32(out, static_cast<float>((u - c.cx) * Z / c.fx));
      put_f32(out, static_cast<float>((v - c.cy) * Z / c.fy));
      put_f32(out, Z);
      for (int k = 0; k < 3; ++k) out.push_back(left.at(u, v, left.channels == 1 ? 0 : k));
    }
  return out;
}

struct OutputPaths {
  std::string pfm, png16, color, depth, ply;
  bool any() const { return !pfm.empty() || !png16.empty() || !color.empty() || !depth.empty() || !ply.empty(); }
  bool needs_camera() const { return !depth.empty() || !ply.empty(); }
  std::vector<std::pair<std::string, std::string>> list() const {  // (what, path) of the requested ones
    std::vector<std::pair<std::string, std::string>> v;
    if (!pfm.empty()) v.emplace_back("pfm", pfm);
    if (!png16.empty()) v.emplace_back("png16", png16);
    if (!color.empty()) v.emplace_back("color", color);
    if (!depth.empty()) v.emplace_back("depth", depth);
    if (!ply.empty()) v.emplace_back("ply", ply);
    return v;
  }
};

// Computes and writes every requested output of one frame, all or nothing.
std::vector<std::string> write_outputs(const OutputPaths& o, const esm::Disparity& d, const esm::Image& left,
                                       const Camera& cam) {
  const int w = d.width, h = d.height;
  OutputTransaction tx;
  if (!o.pfm.empty()) tx.add("pfm", o.pfm, [&](const std::string& p) { esm::io::write_pfm(p, w, h, d.values); });
  if (!o.png16.empty()) {
    const std::vector<uint16_t> v = to_png16(d);
    tx.add("png16", o.png16, [&](const std::string& p) { esm::io::save_png16(p, w, h, v); });
  }
  if (!o.color.empty()) {
    const esm::Image img = esm::io::colorize_disparity(d.values, w, h, &left);
    tx.add("color", o.color, [&](const std::string& p) { esm::io::save_png(p, img); });
  }
  if (o.needs_camera()) {
    const esm::StereoCalib c = cam.for_image(w, h);
    const std::vector<float> z = to_depth(d, c);
    if (!o.depth.empty()) tx.add("depth", o.depth, [&](const std::string& p) { esm::io::write_pfm(p, w, h, z); });
    if (!o.ply.empty()) {
      const std::vector<uint8_t> bytes = ply_bytes(z, w, h, left, c);
      tx.add("ply", o.ply, [&](const std::string& p) {
        esm::io::write_file_atomic(p, [&](FILE* f) { esm::io::write_bytes(f, bytes.data(), bytes.size()); });
      });
    }
  }
  tx.commit();
  return tx.paths();
}

// ---------------------------------------------------------------------------
// Options shared by both modes.

struct Common {
  std::string weights;
  esm_cli::DeviceChoice device;  // --device, --precision, --cuda-graph (common/device.h)
  int threads = 0;
  bool profile = false;
  Camera cam;
};

// The network on the chosen device: esm::Model on the CPU, or
// esm::cuda::DeviceModel (--device cuda, built with ESM_CUDA).
class Net {
 public:
  explicit Net(const Common& c) {
    if (!c.device.cuda) {
      cpu_ = std::make_unique<esm::Model>(esm::Model::load(c.weights));
      // --precision bf16: the dense convs in bfloat16 (AMX / AVX512-BF16 when present, else float32).
      cpu_->set_precision(esm::ops::parse_precision(c.device.precision, "--precision"));
      return;
    }
#if defined(ESM_HAVE_CUDA)
    gpu_ = std::make_unique<esm::cuda::DeviceModel>(
        esm::cuda::DeviceModel::load(c.weights, esm_cli::cuda_options(c.device)));
#else
    esm::fail(ErrorCode::Unsupported, "--device cuda: esm-depth was built without CUDA");  // device_choice refused it
#endif
  }
  esm::Disparity infer(const esm::Image& left, const esm::Image& right) {
#if defined(ESM_HAVE_CUDA)
    if (gpu_) return gpu_->infer(left, right);
#endif
    return cpu_->infer(left, right);
  }
  const esm::ModelConfig& config() const {
#if defined(ESM_HAVE_CUDA)
    if (gpu_) return gpu_->config();
#endif
    return cpu_->config();
  }
  // The CPU model's profiler hook (--profile is refused on cuda).
  void set_profiler(esm::Profiler* p) {
    if (cpu_) cpu_->set_profiler(p);
  }
  // Where it runs, for the summary line: "2 thread(s)" or the CUDA device.
  std::string where() const {
#if defined(ESM_HAVE_CUDA)
    if (gpu_) return esm_cli::cuda_description(*gpu_);
#endif
    return esm::str_cat(esm::num_threads(), " thread(s)");
  }

 private:
  std::unique_ptr<esm::Model> cpu_;
#if defined(ESM_HAVE_CUDA)
  std::unique_ptr<esm::cuda::DeviceModel> gpu_;
#endif
};

Common common_from_args(const esm_cli::Args& a) {
  Common c;
  c.weights = a.require("--weights");
  ESM_REQUIRE(!c.weights.empty(), ErrorCode::InvalidArgument, "--weights is empty");
  c.threads = a.has("--threads") ? a.integer("--threads", 0, 1, 4096) : 0;
  c.device = esm_cli::device_choice(a, "esm-depth");
  // The CPU's precisions (device_choice checked the CUDA ones).
  ESM_REQUIRE(c.device.cuda || c.device.precision == "fp32" || c.device.precision == "bf16",
              ErrorCode::InvalidArgument, "--precision on --device cpu must be fp32 or bf16, got '",
              c.device.precision, "'");
  c.profile = a.has("--profile");
  ESM_REQUIRE(!(c.profile && c.device.cuda), ErrorCode::InvalidArgument,
              "--profile is CPU only; time the CUDA backend with esm-bench --device cuda");
  c.cam = camera_from_args(a);
  return c;
}

Net load_model(const Common& c) {
  esm::set_num_threads(c.threads);
  return Net(c);
}

double ms_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}

void print_profile(const esm::Profiler& prof, const Net& m, int w, int h, double infer_ms_per_run) {
  std::printf("\nprofile: ESMStereo %s, %dx%d input, %d thread(s) (%s), %d run(s); times per run\n",
              m.config().name().c_str(), w, h, esm::num_threads(), esm_cli::omp_wait_summary().c_str(), prof.runs());
  if (prof.runs() == 1) std::printf("(a single run includes one-time buffer allocation)\n");
  std::fputs(prof.table(infer_ms_per_run).c_str(), stdout);
}

std::pair<float, float> finite_range(const esm::Disparity& d) {
  float lo = std::numeric_limits<float>::infinity(), hi = -lo;
  for (float v : d.values)
    if (std::isfinite(v)) lo = std::min(lo, v), hi = std::max(hi, v);
  if (lo > hi) lo = hi = 0;
  return {lo, hi};
}

// ---------------------------------------------------------------------------
// One pair.

int run_single(const esm_cli::Args& a) {
  const Common c = common_from_args(a);
  const std::string left_path = a.require("--left"), right_path = a.require("--right");
  OutputPaths o;
  o.pfm = a.get("--out-pfm");
  o.png16 = a.get("--out-png16");
  o.color = a.get("--out-color");
  o.depth = a.get("--out-depth");
  o.ply = a.get("--out-ply");
  ESM_REQUIRE(o.any() || c.profile, ErrorCode::InvalidArgument,
              "nothing to write: pass at least one of --out-pfm, --out-png16, --out-color, --out-depth, --out-ply "
              "(or --profile)");
  ESM_REQUIRE(!o.needs_camera() || c.cam.set, ErrorCode::InvalidArgument, !o.depth.empty() ? "--out-depth" : "--out-ply",
              " needs the camera: pass --calib FILE, or --fx F --baseline B [--doffs X]");
  std::set<std::string> inputs = {canonical(left_path), canonical(right_path), canonical(c.weights)};
  if (!c.cam.source.empty()) inputs.insert(canonical(c.cam.source));
  std::set<std::string> seen;
  for (const auto& out : o.list()) {
    const std::string flag = "--out-" + out.first;
    check_output_path(flag, out.second);
    const std::string canon = canonical(out.second);
    ESM_REQUIRE(!inputs.count(canon), ErrorCode::InvalidArgument, flag, " '", out.second,
                "' would overwrite an input file");
    ESM_REQUIRE(seen.insert(canon).second, ErrorCode::InvalidArgument, flag, " '", out.second,
                "' is also given for another output");
  }

  const auto t_load = std::chrono::steady_clock::now();
  Net m = load_model(c);
  const double load_ms = ms_since(t_load);
  const esm::Image left = esm::io::load_image(left_path);
  const esm::Image right = esm::io::load_image(right_path);
  ESM_REQUIRE(left.width == right.width && left.height == right.height, ErrorCode::ShapeMismatch, "left image '",
              left_path, "' is ", left.width, "x", left.height, " but right image '", right_path, "' is ",
              right.width, "x", right.height, " (a rectified pair has one size)");
  warn_if_calib_size_differs(c.cam, left.width, left.height);

  esm::Profiler prof;
  if (c.profile) m.set_profiler(&prof);
  const auto t0 = std::chrono::steady_clock::now();
  const esm::Disparity d = m.infer(left, right);
  const double infer_ms = ms_since(t0);
  m.set_profiler(nullptr);

  const std::vector<std::string> written = o.any() ? write_outputs(o, d, left, c.cam) : std::vector<std::string>();
  const auto range = finite_range(d);
  std::printf("esm-depth: ESMStereo %s on %dx%d: %.1f ms (%s; weights loaded in %.1f ms), disparity "
              "%.2f..%.2f px\n",
              m.config().name().c_str(), d.width, d.height, infer_ms, m.where().c_str(), load_ms, range.first,
              range.second);
  for (const std::string& p : written) std::printf("  wrote %s\n", p.c_str());
  if (c.profile) print_profile(prof, m, d.width, d.height, infer_ms);
  return 0;
}

// ---------------------------------------------------------------------------
// Sequence mode.

bool has_image_extension(const std::string& name) {
  const auto dot = name.rfind('.');
  if (dot == std::string::npos) return false;
  std::string e = name.substr(dot + 1);
  for (char& ch : e) ch = static_cast<char>(std::tolower(static_cast<unsigned char>(ch)));
  static const std::set<std::string> kExt = {"png", "jpg", "jpeg", "bmp", "tga", "ppm", "pgm", "pnm"};
  return kExt.count(e) != 0;
}

// Sorted names of the regular, non-hidden image files of `dir`.
std::vector<std::string> list_images(const std::string& dir) {
  DIR* d = ::opendir(dir.c_str());
  ESM_REQUIRE(d != nullptr, ErrorCode::Io, "cannot read folder '", dir, "': ", std::strerror(errno));
  std::vector<std::string> names;
  while (const dirent* e = ::readdir(d)) {
    const std::string n = e->d_name;
    if (n.empty() || n[0] == '.' || !has_image_extension(n)) continue;
    struct stat st {};
    if (::stat(join(dir, n).c_str(), &st) == 0 && S_ISREG(st.st_mode)) names.push_back(n);
  }
  ::closedir(d);
  std::sort(names.begin(), names.end());
  return names;
}

std::vector<std::string> read_list(const std::string& path) {
  std::ifstream f(path);
  ESM_REQUIRE(f.good(), ErrorCode::Io, "cannot read --list '", path, "': ", std::strerror(errno));
  std::vector<std::string> names;
  std::string line;
  while (std::getline(f, line)) {
    while (!line.empty() && (line.back() == '\r' || line.back() == ' ' || line.back() == '\t')) line.pop_back();
    const auto a = line.find_first_not_of(" \t");
    if (a == std::string::npos || line[a] == '#') continue;
    names.push_back(line.substr(a));
  }
  ESM_REQUIRE(!names.empty(), ErrorCode::InvalidArgument, "--list '", path, "' names no frames");
  return names;
}

std::string stem_of(const std::string& name) {
  std::string s = name;
  const auto dot = s.rfind('.');
  if (dot != std::string::npos && dot > 0 && s.find('/', dot) == std::string::npos) s = s.substr(0, dot);
  for (char& ch : s)
    if (ch == '/') ch = '_';
  return s;
}

std::set<std::string> parse_save(const std::string& spec) {
  static const std::set<std::string> kKinds = {"pfm", "png16", "color", "depth", "ply"};
  std::set<std::string> kinds;
  std::size_t start = 0;
  while (start <= spec.size()) {
    const auto comma = spec.find(',', start);
    const std::string k = spec.substr(start, comma == std::string::npos ? std::string::npos : comma - start);
    ESM_REQUIRE(kKinds.count(k), ErrorCode::InvalidArgument, "--save: unknown output kind '", k,
                "' (pfm, png16, color, depth, ply)");
    kinds.insert(k);
    if (comma == std::string::npos) break;
    start = comma + 1;
  }
  return kinds;
}

// Progress on stderr: a bar redrawn in place on a terminal, plain lines otherwise.
class Progress {
 public:
  explicit Progress(int total) : total_(total), tty_(::isatty(::fileno(stderr)) != 0) {}
  void message(const std::string& line) {
    if (tty_) std::fprintf(stderr, "\r\033[K");
    std::fprintf(stderr, "%s\n", line.c_str());
    if (tty_ && done_ > 0) draw();
    std::fflush(stderr);
  }
  void frame(const std::string& name, bool ok, double ms) {
    ++done_;
    last_ = name;
    last_ms_ = ms;
    if (tty_) {
      draw();
    } else if (ok) {
      std::fprintf(stderr, "esm-depth: [%d/%d] %s: %.1f ms\n", done_, total_, name.c_str(), ms);
    }
    std::fflush(stderr);
  }
  void finish() {
    if (tty_ && done_ > 0) std::fprintf(stderr, "\n");
    std::fflush(stderr);
  }

 private:
  void draw() {
    const int width = 30;
    const int fill = total_ > 0 ? done_ * width / total_ : width;
    std::string bar(static_cast<std::size_t>(fill), '#');
    bar.resize(static_cast<std::size_t>(width), '.');
    std::fprintf(stderr, "\r\033[K[%s] %d/%d %3d%%  %s  %.1f ms", bar.c_str(), done_, total_,
                 total_ > 0 ? 100 * done_ / total_ : 100, last_.c_str(), last_ms_);
  }
  int total_, done_ = 0;
  bool tty_;
  std::string last_;
  double last_ms_ = 0;
};

double median_of(std::vector<double> v) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  const std::size_t n = v.size();
  return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}
double mean_of(const std::vector<double>& v) {
  double s = 0;
  for (double x : v) s += x;
  return v.empty() ? 0 : s / double(v.size());
}

int run_sequence(const esm_cli::Args& a) {
  const Common c = common_from_args(a);
  const std::string ldir = a.require("--left-dir"), rdir = a.require("--right-dir"), odir = a.require("--out-dir");
  ESM_REQUIRE(is_dir(ldir), ErrorCode::Io, "--left-dir '", ldir, "' is not a folder");
  ESM_REQUIRE(is_dir(rdir), ErrorCode::Io, "--right-dir '", rdir, "' is not a folder");
  ESM_REQUIRE(canonical(ldir) != canonical(rdir), ErrorCode::InvalidArgument,
              "--left-dir and --right-dir are the same folder");
  ESM_REQUIRE(is_dir(odir), ErrorCode::Io, "--out-dir '", odir, "' does not exist or is not a folder");
  ESM_REQUIRE(::access(odir.c_str(), W_OK | X_OK) == 0, ErrorCode::Io, "--out-dir '", odir, "' is not writable");
  ESM_REQUIRE(canonical(odir) != canonical(ldir) && canonical(odir) != canonical(rdir), ErrorCode::InvalidArgument,
              "--out-dir must differ from --left-dir and --right-dir");
  const std::set<std::string> kinds = parse_save(a.get("--save", "pfm"));
  ESM_REQUIRE(!(kinds.count("depth") || kinds.count("ply")) || c.cam.set, ErrorCode::InvalidArgument,
              "--save depth/ply needs the camera: pass --calib FILE, or --fx F --baseline B [--doffs X]");

  const std::vector<std::string> names = a.has("--list") ? read_list(a.get("--list")) : list_images(ldir);
  ESM_REQUIRE(!names.empty(), ErrorCode::InvalidArgument, "no images in --left-dir '", ldir, "'");
  struct Frame {
    std::string name;
    OutputPaths out;
  };
  std::vector<Frame> frames;
  std::map<std::string, std::string> claimed;  // output path -> frame
  for (const std::string& n : names) {
    Frame f;
    f.name = n;
    const std::string s = join(odir, stem_of(n));
    if (kinds.count("pfm")) f.out.pfm = s + ".pfm";
    if (kinds.count("png16")) f.out.png16 = s + ".png";
    if (kinds.count("color")) f.out.color = s + "_color.png";
    if (kinds.count("depth")) f.out.depth = s + "_depth.pfm";
    if (kinds.count("ply")) f.out.ply = s + ".ply";
    for (const auto& o : f.out.list()) {
      auto ins = claimed.emplace(o.second, n);
      ESM_REQUIRE(ins.second, ErrorCode::InvalidArgument, "frames '", ins.first->second, "' and '", n,
                  "' would both write '", o.second, "'");
      ESM_REQUIRE(base_of(o.second).size() <= 200, ErrorCode::InvalidArgument, "output name '", o.second,
                  "' is longer than 200 characters");
    }
    frames.push_back(f);
  }

  const auto t_load = std::chrono::steady_clock::now();
  Net m = load_model(c);
  const double load_ms = ms_since(t_load);
  esm::Profiler prof;
  if (c.profile) m.set_profiler(&prof);

  Progress progress(static_cast<int>(frames.size()));
  std::vector<double> frame_ms, net_ms;
  int failures = 0, prof_w = 0, prof_h = 0;
  bool warned_calib = false;
  for (const Frame& f : frames) {
    const auto t0 = std::chrono::steady_clock::now();
    try {
      const esm::Image left = esm::io::load_image(join(ldir, f.name));
      ESM_REQUIRE(path_exists(join(rdir, f.name)), ErrorCode::Io, "no right image '", join(rdir, f.name), "'");
      const esm::Image right = esm::io::load_image(join(rdir, f.name));
      ESM_REQUIRE(left.width == right.width && left.height == right.height, ErrorCode::ShapeMismatch,
                  "left image is ", left.width, "x", left.height, " but right image is ", right.width, "x",
                  right.height);
      if (!warned_calib) {
        warn_if_calib_size_differs(c.cam, left.width, left.height);
        warned_calib = true;
      }
      const auto t1 = std::chrono::steady_clock::now();
      const esm::Disparity d = m.infer(left, right);
      net_ms.push_back(ms_since(t1));
      write_outputs(f.out, d, left, c.cam);
      frame_ms.push_back(ms_since(t0));
      prof_w = d.width, prof_h = d.height;
      progress.frame(f.name, true, frame_ms.back());
    } catch (const std::exception& e) {
      ++failures;
      if (net_ms.size() > frame_ms.size()) net_ms.pop_back();  // the network ran, the writing failed
      progress.message(std::string("esm-depth: skipped frame '") + f.name + "': " + e.what());
      progress.frame(f.name, false, ms_since(t0));
    }
  }
  progress.finish();

  const int ok = static_cast<int>(frames.size()) - failures;
  std::printf("esm-depth: %zu frame(s), %d written to %s, %d failure(s) skipped; ESMStereo %s, %s, "
              "weights loaded in %.1f ms\n",
              frames.size(), ok, odir.c_str(), failures, m.config().name().c_str(), m.where().c_str(), load_ms);
  if (ok > 0)
    std::printf("esm-depth: per frame: mean %.1f ms, median %.1f ms (network: mean %.1f ms, median %.1f ms)\n",
                mean_of(frame_ms), median_of(frame_ms), mean_of(net_ms), median_of(net_ms));
  if (c.profile && prof.runs() > 0) print_profile(prof, m, prof_w, prof_h, mean_of(net_ms));
  std::fflush(stdout);
  ESM_REQUIRE(ok > 0, ErrorCode::Io, "no frame could be processed (", failures, " failure(s))");
  return failures > 0 ? 2 : 0;
}

}  // namespace

int main(int argc, char** argv) {
  esm_cli::ensure_bounded_omp_wait(argv);
  return esm_cli::run_tool("esm-depth", [&]() -> int {
    for (int i = 1; i < argc; ++i) {
      const std::string s = argv[i];
      if (s == "--help" || s == "-h") {
        std::fputs(kUsage, stdout);
        return 0;
      }
      if (s == "--version") {
        std::printf("esm-depth %s (ESMW format %u)\n", ESM_VERSION_STRING, esm::esmw::kVersion);
        return 0;
      }
    }
    const esm_cli::Args a(argc, argv,
                          {"--weights", "--left", "--right", "--out-pfm", "--out-png16", "--out-color", "--out-depth",
                           "--out-ply", "--fx", "--baseline", "--doffs", "--calib", "--threads", "--device",
                           "--precision", "--left-dir", "--right-dir", "--out-dir", "--list", "--save"},
                          {"--profile", "--cuda-graph"});
    const bool sequence = a.has("--left-dir") || a.has("--right-dir") || a.has("--out-dir") || a.has("--list") ||
                          a.has("--save");
    if (!sequence) return run_single(a);
    for (const char* f : {"--left", "--right", "--out-pfm", "--out-png16", "--out-color", "--out-depth", "--out-ply"})
      ESM_REQUIRE(!a.has(f), ErrorCode::InvalidArgument, f,
                  " is for a single pair; in sequence mode (--left-dir/--right-dir/--out-dir) use --save");
    return run_sequence(a);
  });
}
