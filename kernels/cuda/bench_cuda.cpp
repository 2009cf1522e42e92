// esm-cuda-bench: ESMStereo forward-pass timings on a GPU with the esm CUDA
// backend (synthetic weights, docs/synthetic-weights.md, seed 2024).
//
//   esm-cuda-bench [--variants S_gwc,M_gwc,L_gwc] [--height 384] [--width 1248]
//                  [--warmup 5] [--iters 30] [--dump DIR] [--profile N]
//
// For every variant: float32 and float16 activations, each without and with
// a CUDA Graph. One timed pass = launch (or graph replay) + execution +
// stream synchronisation, measured with a host clock on inputs already on
// the device (like timing a PyTorch forward with torch.cuda.synchronize).
// Prints markdown table rows: | variant | engine | precision | graph | median | min | max | device ms |.
// --dump DIR writes, per variant, the input pair it used (input_<V>.f32:
// [2, 3, H, W] float32) and the float32 final disparity (esm_final_<V>.f32:
// [H, W]) so kernels/cuda/bench/torch_bench.py can compare with PyTorch.
// --profile N prints the N slowest steps of one float32 pass per variant.
#include <esm/cuda/model.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <string>
#include <vector>

#include "device_exec.h"
#include "network.h"

namespace {

struct Stats {
  double median = 0, min = 0, max = 0;
};

Stats stats(std::vector<double> v) {
  Stats s;
  if (v.empty()) return s;
  std::sort(v.begin(), v.end());
  s.min = v.front();
  s.max = v.back();
  s.median = v.size() % 2 ? v[v.size() / 2] : 0.5 * (v[v.size() / 2 - 1] + v[v.size() / 2]);
  return s;
}

// A deterministic smooth texture; the right view is the left shifted by 8 px.
esm::Tensor make_input(int64_t H, int64_t W, int shift) {
  esm::Tensor t = esm::Tensor::zeros({1, 3, H, W});
  float* p = t.data<float>();
  for (int c = 0; c < 3; ++c)
    for (int64_t y = 0; y < H; ++y)
      for (int64_t x = 0; x < W; ++x) {
        const double u = double(x + shift), v = double(y);
        const double val = std::sin(0.11 * u + 0.7 * c) * std::cos(0.07 * v) + 0.5 * std::sin(0.013 * u * v / 7.0 + c);
        p[(c * H + y) * W + x] = static_cast<float>(val);
      }
  return t;
}

esm::ModelConfig parse_variant(const std::string& tag) {
  esm::ModelConfig c;
  ESM_REQUIRE(tag.size() >= 4 && (tag[0] == 'S' || tag[0] == 'M' || tag[0] == 'L'), esm::ErrorCode::InvalidArgument,
              "variant must be like S_gwc, M_nc, L_gwc; got ", tag);
  c.variant = tag[0] == 'S' ? esm::Variant::S : tag[0] == 'M' ? esm::Variant::M : esm::Variant::L;
  c.cost = tag.find("nc") != std::string::npos ? esm::CostVolume::NormCorr : esm::CostVolume::Gwc;
  c.max_disp = 192;
  return c;
}

void write_raw(const std::string& path, const esm::Tensor& t) {
  std::ofstream f(path, std::ios::binary);
  f.write(reinterpret_cast<const char*>(t.data<float>()), std::streamsize(t.numel() * 4));
}

}  // namespace

int main(int argc, char** argv) {
  std::vector<std::string> variants = {"S_gwc", "M_gwc", "L_gwc"};
  int64_t H = 384, W = 1248;
  int warmup = 5, iters = 30, profile = 0;
  std::string dump;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    auto next = [&]() -> std::string {
      if (i + 1 >= argc) {
        std::fprintf(stderr, "missing value after %s\n", a.c_str());
        std::exit(2);
      }
      return argv[++i];
    };
    if (a == "--variants") {
      variants.clear();
      std::string s = next();
      size_t pos = 0;
      while (pos <= s.size()) {
        const size_t c = s.find(',', pos);
        variants.push_back(s.substr(pos, c == std::string::npos ? std::string::npos : c - pos));
        if (c == std::string::npos) break;
        pos = c + 1;
      }
    } else if (a == "--height") H = std::atoll(next().c_str());
    else if (a == "--width") W = std::atoll(next().c_str());
    else if (a == "--warmup") warmup = std::atoi(next().c_str());
    else if (a == "--iters") iters = std::atoi(next().c_str());
    else if (a == "--dump") dump = next();
    else if (a == "--profile") profile = std::atoi(next().c_str());
    else {
      std::fprintf(stderr, "usage: %s [--variants S_gwc,M_gwc,L_gwc] [--height H] [--width W] [--warmup N] "
                           "[--iters N] [--dump DIR] [--profile N]\n", argv[0]);
      return 2;
    }
  }
  try {
    const std::string why = esm::cuda::device_status();
    if (!why.empty()) {
      std::printf("esm-cuda-bench: %s\n", why.c_str());
      return 3;
    }
    const esm::cuda::DeviceInfo dinfo = esm::cuda::device_info(0);
    std::printf("device: %s (sm_%d%d, %d SMs, %.1f GiB)\n", dinfo.name.c_str(), dinfo.cc_major, dinfo.cc_minor,
                dinfo.sm_count, double(dinfo.memory_bytes) / (1 << 30));
    std::printf("input %lldx%lld, %d warm-up + %d timed passes, wall-clock ms per pass (launch + run + sync)\n\n",
                static_cast<long long>(H), static_cast<long long>(W), warmup, iters);
    std::printf("| variant | engine | activations | CUDA Graph | median ms | min ms | max ms | device ms (events) | launches | arena MiB |\n");
    std::printf("|---|---|---|---|---|---|---|---|---|---|\n");
    std::fflush(stdout);
    const esm::Tensor left = make_input(H, W, 0), right = make_input(H, W, 8);
    for (const std::string& tag : variants) {
      const esm::ModelConfig cfg = parse_variant(tag);
      for (int prec = 0; prec < 2; ++prec)
        for (int graph = 0; graph < 2; ++graph) {
          esm::cuda::DeviceOptions o;
          o.precision = prec ? esm::cuda::Precision::Float16 : esm::cuda::Precision::Float32;
          o.cuda_graph = graph != 0;
          esm::cuda::DeviceModel m = esm::cuda::DeviceModel::synthetic(cfg, 2024, o);
          if (!dump.empty() && prec == 0 && graph == 0) {
            const esm::Tensor out = m.infer_tensor(left, right);
            esm::Tensor in2 = esm::Tensor::zeros({2, 3, H, W});
            std::memcpy(in2.data<float>(), left.data<float>(), size_t(left.numel()) * 4);
            std::memcpy(in2.data<float>() + left.numel(), right.data<float>(), size_t(right.numel()) * 4);
            write_raw(dump + "/input_" + tag + ".f32", in2);
            write_raw(dump + "/esm_final_" + tag + ".f32", out);
          }
          m.prepare(left, right);
          for (int i = 0; i < warmup; ++i) m.forward();
          std::vector<double> ms;
          for (int i = 0; i < iters; ++i) ms.push_back(m.forward());
          std::vector<double> dms;
          for (int i = 0; i < std::min(iters, 10); ++i) dms.push_back(m.forward_device_ms());
          const Stats s = stats(ms), d = stats(dms);
          std::printf("| %s | esm CUDA | %s | %s | %.2f | %.2f | %.2f | %.2f | %zu | %.0f |\n", tag.c_str(),
                      prec ? "float16" : "float32", graph ? "yes" : "no", s.median, s.min, s.max, d.median,
                      m.plan_steps(), double(m.arena_bytes()) / 1048576.0);
          std::fflush(stdout);
        }
    }
    for (const std::string& tag : variants) {
      if (profile <= 0) break;
      const esm::ModelConfig cfg = parse_variant(tag);
      {
        // Per-step device times of one float32 pass (internal API).
        std::vector<std::pair<std::string, std::vector<int64_t>>> specs;
        for (const esm::TensorSpec& sp : esm::model::model_param_specs(cfg)) specs.emplace_back(sp.name, sp.shape.to_vector());
        esm::model::WeightStore ws(esm::model::synthetic_weights(specs, 2024));
        esm::cuda::net::NetworkWeights nw(ws, cfg);
        const esm::cuda::net::NetPlan np = esm::cuda::net::build_network_plan(nw, H, W, esm::cuda::net::PlanOptions());
        esm::cuda::DeviceRunner r(np.plan, nw.weights().data(), 0);
        esm::Tensor in2 = esm::Tensor::zeros({2, 3, H, W});
        std::memcpy(in2.data<float>(), left.data<float>(), size_t(left.numel()) * 4);
        std::memcpy(in2.data<float>() + left.numel(), right.data<float>(), size_t(right.numel()) * 4);
        r.upload(np.input, in2);
        r.run();
        std::vector<float> t = r.profile_steps();
        t = r.profile_steps();
        std::vector<size_t> idx(t.size());
        for (size_t i = 0; i < idx.size(); ++i) idx[i] = i;
        std::sort(idx.begin(), idx.end(), [&](size_t a, size_t b) { return t[a] > t[b]; });
        double total = 0;
        for (float v : t) total += v;
        std::printf("\n%s float32 profile: %zu steps, %.2f ms total device time; slowest:\n", tag.c_str(), t.size(), total);
        for (int k = 0; k < profile && k < int(idx.size()); ++k) {
          const esm::cuda::plan::Step& s = np.plan.steps[idx[size_t(k)]];
          const double gflops = s.macs > 0 ? 2.0 * double(s.macs) / (double(t[idx[size_t(k)]]) * 1e6) : 0.0;
          std::printf("  %7.3f ms  %-16s %-40s algo %d  out %s  %.0f GFLOP/s\n", t[idx[size_t(k)]],
                      esm::cuda::plan::op_name(s.op), s.name.c_str(), s.algo, s.out.shape.str().c_str(), gflops);
        }
        std::printf("\n");
      }
    }
  } catch (const esm::Error& e) {
    std::fprintf(stderr, "esm-cuda-bench: %s\n", e.what());
    return 1;
  }
  return 0;
}
