// esm CUDA backend, tests: comparing a whole-network run (host plan
// execution or DeviceModel) stage by stage with the CPU model.
//
// float32 tolerances are those of tests/test_model.cpp (there against the
// PyTorch goldens; here against the CPU model, which itself is within 2.5e-6
// of the stage scale of the goldens):
//   |got - want| <= 1e-4 |want| + 2e-5 max|want over the stage|
// L's top-2 regression is discontinuous at near-ties (see test_model.cpp):
// stages up to `cost` are checked as above, init_disp and final with the
// calibrated rule (median < 1e-4 px, p80 < 1e-3 px, <= 10% of pixels off by
// more than 0.01 px), and the ESM steps again tightly from the CPU model's
// own init_disp.
// float16 activations: see kF16NetAtolScale below.
// Include after doctest and tests/support/golden.h.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <map>
#include <string>
#include <vector>

namespace esm_cuda_test {

struct Variant6 {
  const char* tag;
  esm::Variant v;
  esm::CostVolume c;
};

inline const std::vector<Variant6>& variants6() {
  static const std::vector<Variant6> v = {{"S_gwc", esm::Variant::S, esm::CostVolume::Gwc},
                                          {"S_nc", esm::Variant::S, esm::CostVolume::NormCorr},
                                          {"M_gwc", esm::Variant::M, esm::CostVolume::Gwc},
                                          {"M_nc", esm::Variant::M, esm::CostVolume::NormCorr},
                                          {"L_gwc", esm::Variant::L, esm::CostVolume::Gwc},
                                          {"L_nc", esm::Variant::L, esm::CostVolume::NormCorr}};
  return v;
}

inline esm::ModelConfig config_of(const Variant6& v) {
  esm::ModelConfig c;
  c.variant = v.v;
  c.cost = v.c;
  c.max_disp = 192;
  return c;
}

constexpr double kNetRtol = 1e-4, kNetAtolScale = 2e-5;
// float16 activations (float32 arithmetic, float32 disparity maps): every
// stage within 2% of its scale. Measured on the host executor, which runs
// the device kernels' float16 path operation for operation: worst stage
// 0.36% of its scale (L-gwc esm1_ref), final maps 0.1% (0.18 px of 198).
constexpr double kF16NetRtol = 1e-2, kF16NetAtolScale = 2e-2;

inline bool stage_before_cost(const std::string& stage) {
  return stage.rfind("esm", 0) != 0 && stage != "init_disp" && stage != "final";
}

inline double tensor_scale(const esm::Tensor& t) {
  double m = 0;
  const esm::Tensor c = t.contiguous();
  for (int64_t i = 0; i < c.numel(); ++i) m = std::max(m, double(std::fabs(c.data<float>()[i])));
  return m;
}

// One stage: returns the max error relative to the stage's scale.
inline double check_stage(const std::string& tag, const std::string& stage, const esm::Tensor& got,
                          const esm::Tensor& want, double rtol, double atol_scale, bool print) {
  REQUIRE_MESSAGE(got.shape() == want.shape(), tag, " ", stage, ": got ", got.shape().str(), " want ",
                  want.shape().str());
  const double scale = tensor_scale(want);
  const double atol = atol_scale * std::max(scale, 1e-3);
  const esm::Tensor g = got.contiguous(), w = want.contiguous();
  int64_t bad = 0, first = -1;
  double worst = 0;
  for (int64_t i = 0; i < g.numel(); ++i) {
    const double a = g.data<float>()[i], b = w.data<float>()[i];
    const double d = std::fabs(a - b);
    if (!(d <= atol + rtol * std::fabs(b))) {
      ++bad;
      if (first < 0) first = i;
    }
    if (d > worst || std::isnan(d)) worst = std::isnan(d) ? INFINITY : d;
  }
  if (print)
    std::printf("  %-6s %-18s max|want| %-10.4g max_abs %-10.3g (%.2g of scale) bad %lld\n", tag.c_str(),
                stage.c_str(), scale, worst, scale > 0 ? worst / scale : 0.0, static_cast<long long>(bad));
  INFO(tag << " stage " << stage << ": max_abs " << worst << " atol " << atol << " rtol " << rtol << " bad " << bad
           << " first_bad " << first);
  CHECK(bad == 0);
  return scale > 0 ? worst / scale : worst;
}

// L's initial/final disparity: the calibrated rule of tests/test_model.cpp.
inline void check_calibrated(const std::string& tag, const std::string& stage, const esm::Tensor& got,
                             const esm::Tensor& want, double max_median = 1e-4, double max_p80 = 1e-3,
                             double max_frac = 0.10) {
  REQUIRE(got.shape() == want.shape());
  std::vector<double> err(static_cast<std::size_t>(got.numel()));
  int64_t over = 0;
  for (int64_t i = 0; i < got.numel(); ++i) {
    err[static_cast<std::size_t>(i)] = std::fabs(double(got.data<float>()[i]) - double(want.data<float>()[i]));
    if (!(err[static_cast<std::size_t>(i)] <= 0.01)) ++over;
  }
  std::sort(err.begin(), err.end());
  const double median = err[err.size() / 2], p80 = err[err.size() * 8 / 10], frac = double(over) / double(err.size());
  std::printf("  %-6s %-18s calibrated: median %.3g px, p80 %.3g px, %.2f%% > 0.01 px, max %.3g px\n", tag.c_str(),
              stage.c_str(), median, p80, 100.0 * frac, err.back());
  INFO(tag << " " << stage << ": median " << median << ", p80 " << p80 << ", fraction > 0.01 px " << frac);
  CHECK(median < max_median);
  CHECK(p80 < max_p80);
  CHECK(frac <= max_frac);
}

enum class StageSet { All, BeforeCost, EsmAndFinal };

// Every stage of `want` (the CPU model's) that belongs to `set` against
// `got`; every stage the CPU model records must be present. Returns the
// worst error relative to scale.
inline double compare_stages(const std::string& tag, const std::map<std::string, esm::Tensor>& got,
                             const std::map<std::string, esm::Tensor>& want, StageSet set, double rtol,
                             double atol_scale, bool print) {
  double worst = 0;
  int compared = 0;
  for (const auto& kv : want) {
    const std::string& stage = kv.first;
    const bool before = stage_before_cost(stage);
    if (set == StageSet::BeforeCost && !before) continue;
    if (set == StageSet::EsmAndFinal && (before || stage == "init_disp")) continue;
    CAPTURE(stage);
    auto it = got.find(stage);
    REQUIRE_MESSAGE(it != got.end(), tag, ": stage ", stage, " not recorded by the CUDA plan");
    worst = std::max(worst, check_stage(tag, stage, it->second, kv.second, rtol, atol_scale, print));
    ++compared;
  }
  CHECK(compared > 0);
  if (set == StageSet::All)
    for (const auto& kv : got) CHECK_MESSAGE(want.count(kv.first), tag, ": extra stage ", kv.first);
  return worst;
}

}  // namespace esm_cuda_test
