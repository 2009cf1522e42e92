// The CUDA backend on a GPU: every op kernel against the CPU reference ops,
// all six variants' stage outputs against the CPU model, CUDA Graph replay,
// float16 activations, the 8-bit image path. Runs only where a CUDA device
// is present; otherwise it checks that the API refuses with
// esm::Error("no CUDA device: ...") and passes with a message.
//
// (A .cxx file: compiled by the C++ compiler, linked with esm::cuda; CTest
// registers it only when ESM_CUDA is on. The tests/test_*.cpp glob does not
// pick it up.)
//
// Tolerances: float32 as the CPU (kernels/cuda/testing/op_cases.h,
// net_cases.h: the model's stages within 1e-4 relative + 2e-5 of the stage
// scale of the CPU model); float16 activations: every stage within 2% of its
// scale. The kernels are also expected to reproduce the host executor
// (kernels/cuda/host_exec.h) bit for bit; differences are reported as
// warnings, not failures.
#include "support/golden.h"

#include <esm/cuda/model.h>

#include <cstdio>
#include <cstring>
#include <map>
#include <string>

#include "../kernels/cuda/device_exec.h"
#include "../kernels/cuda/host_exec.h"
#include "../kernels/cuda/network.h"
#include "../kernels/cuda/testing/net_cases.h"
#include "../kernels/cuda/testing/op_cases.h"

using esm::Tensor;
namespace ec = esm::cuda;
namespace cplan = esm::cuda::plan;
namespace cnet = esm::cuda::net;
using Dev = esm::cuda::DeviceRunner;
using Host = esm::cuda::host::HostRunner;

namespace {

bool have_device() {
  static const bool has = [] {
    const std::string why = ec::device_status();
    if (!why.empty()) {
      std::printf("test_cuda_device: %s -- device checks skipped\n", why.c_str());
      return false;
    }
    const ec::DeviceInfo d = ec::device_info(0);
    std::printf("test_cuda_device: %s, compute capability %d.%d, %d SMs, %.1f GiB\n", d.name.c_str(), d.cc_major,
                d.cc_minor, d.sm_count, double(d.memory_bytes) / (1 << 30));
    return true;
  }();
  return has;
}

int64_t bit_mismatches(const Tensor& a, const Tensor& b) {
  if (a.shape() != b.shape()) return a.numel() + b.numel();
  int64_t n = 0;
  for (int64_t i = 0; i < a.numel(); ++i)
    if (std::memcmp(a.data<float>() + i, b.data<float>() + i, 4) != 0) ++n;
  return n;
}

}  // namespace

TEST_CASE("cuda device: without a device the API throws esm::Error(no CUDA device)") {
  if (have_device()) {
    CHECK(ec::device_count() >= 1);
    CHECK_THROWS_AS(ec::device_info(ec::device_count()), esm::Error);  // index out of range
    ec::DeviceOptions o;
    o.device = 99;
    CHECK_THROWS_AS(ec::DeviceModel::synthetic(esm_cuda_test::config_of(esm_cuda_test::variants6()[0]), 2024, o),
                    esm::Error);
    return;
  }
  CHECK(ec::device_count() == 0);
  bool threw = false;
  try {
    ec::DeviceModel::synthetic(esm_cuda_test::config_of(esm_cuda_test::variants6()[0]));
  } catch (const esm::Error& e) {
    threw = true;
    CHECK(e.code() == esm::ErrorCode::Unsupported);
    CHECK(std::string(e.what()).rfind("no CUDA device: ", 0) == 0);
  }
  CHECK(threw);
  cplan::Plan p;
  p.finalize();
  CHECK_THROWS_AS(Dev(p, std::vector<float>(), 0), esm::Error);
  CHECK_THROWS_AS(ec::DeviceModel::load("/nonexistent.esmw"), esm::Error);
}

TEST_CASE("cuda device: conv kernels (every algorithm) on the PyTorch golden cases") {
  if (!have_device()) return;
  esm_cuda_test::check_conv_goldens<Dev>(false);
}

TEST_CASE("cuda device: conv kernels on edge cases and fused epilogues") {
  if (!have_device()) return;
  esm_cuda_test::check_conv_extra<Dev>(false);
  esm_cuda_test::check_conv_fusions<Dev>(false);
}

TEST_CASE("cuda device: layernorm, shuffles, resizes, concat/crop/pad, broadcasting, SE, cost volumes, regressions") {
  if (!have_device()) return;
  esm_cuda_test::check_misc_ops<Dev>(false);
  esm_cuda_test::check_normalize<Dev>(false);
}

TEST_CASE("cuda device: kernels reproduce the host executor bit for bit (reported)") {
  if (!have_device()) return;
  int64_t total = 0, cases = 0;
  auto cmp = [&](const esm::cuda::op_plans::OpCase& c, const std::string& what) {
    const Tensor h = esm::cuda::op_plans::run<Host>(c), d = esm::cuda::op_plans::run<Dev>(c);
    const int64_t m = bit_mismatches(h, d);
    if (m) std::printf("  bit mismatches host vs device: %s: %lld of %lld\n", what.c_str(), (long long)m, (long long)h.numel());
    total += m;
    ++cases;
  };
  for (const std::string& n : esm_cuda_test::golden_conv_names()) {
    const esm_cuda_test::ConvCase c = esm_cuda_test::golden_conv_case(n);
    for (int algo : esm_cuda_test::conv_algos(c))
      cmp(esm::cuda::op_plans::conv(c.x, c.w, c.has_bias ? &c.b : nullptr, c.p, algo, cplan::DT::F32),
          n + " algo " + std::to_string(algo));
  }
  for (const esm_cuda_test::ConvCase& c : esm_cuda_test::extra_conv_cases()) {
    cmp(esm::cuda::op_plans::conv(c.x, c.w, &c.b, c.p, -1, cplan::DT::F32), c.name);
    cmp(esm::cuda::op_plans::conv(esm_cuda_test::round_f16(c.x), c.w, &c.b, c.p, -1, cplan::DT::F16), c.name + " f16");
  }
  std::printf("  host vs device: %lld cases, %lld differing elements\n", (long long)cases, (long long)total);
  WARN(total == 0);
}

TEST_CASE("cuda device: all six variants match the CPU model stage by stage (float32), graphs replay identically") {
  if (!have_device()) return;
  const Tensor left = esm_test::load_golden("model/input_left_padded.npy");
  const Tensor right = esm_test::load_golden("model/input_right_padded.npy");
  for (const esm_cuda_test::Variant6& v : esm_cuda_test::variants6()) {
    CAPTURE(v.tag);
    const esm::ModelConfig cfg = esm_cuda_test::config_of(v);
    esm::Model m = esm::Model::synthetic(cfg, 2024);
    m.set_keep_stages(true);
    const Tensor want_final = m.infer_tensor(left, right);
    const std::map<std::string, Tensor> want = m.stages();
    ec::DeviceModel d = ec::DeviceModel::synthetic(cfg, 2024);
    d.set_keep_stages(true);
    const Tensor got_final = d.infer_tensor(left, right);
    const std::map<std::string, Tensor> got = d.stages();
    std::printf("%s float32 (device):\n", v.tag);
    const bool L = v.v == esm::Variant::L;
    if (!L) {
      esm_cuda_test::compare_stages(v.tag, got, want, esm_cuda_test::StageSet::All, esm_cuda_test::kNetRtol,
                                    esm_cuda_test::kNetAtolScale, true);
      esm_cuda_test::check_close(got_final, want_final, esm_cuda_test::kNetRtol, esm_cuda_test::kNetAtolScale, "final");
    } else {
      esm_cuda_test::compare_stages(v.tag, got, want, esm_cuda_test::StageSet::BeforeCost, esm_cuda_test::kNetRtol,
                                    esm_cuda_test::kNetAtolScale, true);
      esm_cuda_test::check_calibrated(v.tag, "init_disp", got.at("init_disp"), want.at("init_disp"));
      esm_cuda_test::check_calibrated(v.tag, "final", got.at("final"), want.at("final"));
      const Tensor init = want.at("init_disp");
      const Tensor want_f2 = m.infer_tensor_from_init(left, right, init);
      const std::map<std::string, Tensor> want2 = m.stages();
      const Tensor got_f2 = d.infer_tensor_from_init(left, right, init);
      std::printf("%s float32 (device), ESM steps from the CPU init_disp:\n", v.tag);
      esm_cuda_test::compare_stages(v.tag, d.stages(), want2, esm_cuda_test::StageSet::EsmAndFinal,
                                    esm_cuda_test::kNetRtol, esm_cuda_test::kNetAtolScale, true);
      esm_cuda_test::check_close(got_f2, want_f2, esm_cuda_test::kNetRtol, esm_cuda_test::kNetAtolScale, "final from init");
    }
    // Without stages, with and without a CUDA Graph: the same kernels, the same bits.
    d.set_keep_stages(false);
    const Tensor plain = d.infer_tensor(left, right);
    ec::DeviceOptions go;
    go.cuda_graph = true;
    ec::DeviceModel g = ec::DeviceModel::synthetic(cfg, 2024, go);
    const Tensor g1 = g.infer_tensor(left, right), g2 = g.infer_tensor(left, right);
    CHECK(bit_mismatches(plain, got_final) == 0);
    CHECK(bit_mismatches(g1, plain) == 0);
    CHECK(bit_mismatches(g2, plain) == 0);
    // Bit-exactness with the host executor (reported).
    {
      std::vector<std::pair<std::string, std::vector<int64_t>>> specs;
      for (const esm::TensorSpec& s : esm::model::model_param_specs(cfg)) specs.emplace_back(s.name, s.shape.to_vector());
      esm::model::WeightStore ws(esm::model::synthetic_weights(specs, 2024));
      cnet::NetworkWeights nw(ws, cfg);
      const cnet::NetPlan np = cnet::build_network_plan(nw, 64, 128, cnet::PlanOptions());
      Host hr(np.plan, nw.weights().data());
      Tensor in = Tensor::zeros({2, 3, 64, 128});
      std::memcpy(in.data<float>(), left.data<float>(), size_t(left.numel()) * 4);
      std::memcpy(in.data<float>() + left.numel(), right.data<float>(), size_t(right.numel()) * 4);
      hr.upload(np.input, in);
      hr.run();
      const int64_t mism = bit_mismatches(hr.download(np.out), plain);
      std::printf("  %s final map: %lld of %lld elements differ from the host executor's bits\n", v.tag,
                  (long long)mism, (long long)plain.numel());
      WARN(mism == 0);
    }
  }
}

TEST_CASE("cuda device: float16 activations, all six variants") {
  if (!have_device()) return;
  const Tensor left = esm_test::load_golden("model/input_left_padded.npy");
  const Tensor right = esm_test::load_golden("model/input_right_padded.npy");
  for (const esm_cuda_test::Variant6& v : esm_cuda_test::variants6()) {
    CAPTURE(v.tag);
    const esm::ModelConfig cfg = esm_cuda_test::config_of(v);
    esm::Model m = esm::Model::synthetic(cfg, 2024);
    m.set_keep_stages(true);
    m.infer_tensor(left, right);
    const std::map<std::string, Tensor> want = m.stages();
    ec::DeviceOptions o;
    o.precision = ec::Precision::Float16;
    ec::DeviceModel d = ec::DeviceModel::synthetic(cfg, 2024, o);
    d.set_keep_stages(true);
    d.infer_tensor(left, right);
    std::printf("%s float16 (device):\n", v.tag);
    const bool L = v.v == esm::Variant::L;
    esm_cuda_test::compare_stages(v.tag, d.stages(), want, L ? esm_cuda_test::StageSet::BeforeCost : esm_cuda_test::StageSet::All,
                                  esm_cuda_test::kF16NetRtol, esm_cuda_test::kF16NetAtolScale, true);
    if (L) {
      const Tensor init = want.at("init_disp");
      m.infer_tensor_from_init(left, right, init);
      d.infer_tensor_from_init(left, right, init);
      esm_cuda_test::compare_stages(v.tag, d.stages(), m.stages(), esm_cuda_test::StageSet::EsmAndFinal,
                                    esm_cuda_test::kF16NetRtol, esm_cuda_test::kF16NetAtolScale, true);
    }
  }
}

TEST_CASE("cuda device: infer() on 8-bit images equals esm::Model::infer") {
  if (!have_device()) return;
  auto image = [](const Tensor& x) {
    esm::Image im;
    im.height = int(x.dim(0)), im.width = int(x.dim(1)), im.channels = int(x.dim(2));
    for (int64_t i = 0; i < x.numel(); ++i) im.pixels.push_back(static_cast<uint8_t>(x.data<float>()[i]));
    return im;
  };
  const esm::Image left = image(esm_test::load_golden("model/input_left.npy"));
  const esm::Image right = image(esm_test::load_golden("model/input_right.npy"));
  for (int vi : {0, 2}) {  // S-gwc, M-gwc
    const esm::ModelConfig cfg = esm_cuda_test::config_of(esm_cuda_test::variants6()[static_cast<std::size_t>(vi)]);
    esm::Model m = esm::Model::synthetic(cfg, 2024);
    const esm::Disparity want = m.infer(left, right);
    for (bool graph : {false, true}) {
      ec::DeviceOptions o;
      o.cuda_graph = graph;
      ec::DeviceModel d = ec::DeviceModel::synthetic(cfg, 2024, o);
      const esm::Disparity got = d.infer(left, right);
      REQUIRE(got.width == want.width);
      REQUIRE(got.height == want.height);
      esm_cuda_test::check_close(Tensor::from_vector({1, got.height, got.width}, got.values),
                                 Tensor::from_vector({1, want.height, want.width}, want.values), esm_cuda_test::kNetRtol,
                                 esm_cuda_test::kNetAtolScale, graph ? "infer() with graph" : "infer()");
      // Repeated calls at one size reuse the plan and the arena.
      const std::size_t arena = d.arena_bytes();
      const esm::Disparity again = d.infer(left, right);
      CHECK(again.values == got.values);
      CHECK(d.arena_bytes() == arena);
    }
  }
  ec::DeviceModel d = ec::DeviceModel::synthetic(esm_cuda_test::config_of(esm_cuda_test::variants6()[0]));
  esm::Image bad = left;
  bad.width += 1;
  CHECK_THROWS_AS(d.infer(bad, right), esm::Error);
  CHECK_THROWS_AS(d.infer_tensor(Tensor::zeros({1, 3, 60, 128}), Tensor::zeros({1, 3, 60, 128})), esm::Error);
}
