// The CUDA backend's logic, checked on the CPU (no GPU, no nvcc needed).
//
// The kernels of kernels/cuda/*.cu are thin __global__ wrappers around the
// ESM_HD functions of kernels/cuda/bodies/*.cuh; the host executor
// (kernels/cuda/host_exec.h) runs those same functions over the whole index
// space (and the GEMM conv's phases for every thread of every block, in the
// kernel's order). Here they are compared with the CPU reference ops
// (golden shapes and edge cases: odd sizes, stride 2, groups, depthwise,
// transposed 4x4 s2 p1, max_disp > W, top-k ties), and whole plans of all six
// variants with the CPU model, stage by stage, in float32 and float16.
// Tolerances: kernels/cuda/testing/op_cases.h and net_cases.h.
#include "support/golden.h"

#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <map>
#include <string>
#include <vector>

#include "../kernels/cuda/host_exec.h"
#include "../kernels/cuda/network.h"
#include "../kernels/cuda/testing/net_cases.h"
#include "../kernels/cuda/testing/op_cases.h"

using esm::Shape;
using esm::Tensor;
using esm_cuda_test::check_close;
namespace dev = esm::cuda::dev;
namespace cplan = esm::cuda::plan;
namespace cnet = esm::cuda::net;
using Host = esm::cuda::host::HostRunner;

namespace {

// ESM_CUDA_TEST_VERBOSE=1 prints every op comparison's error.
bool verbose() { return std::getenv("ESM_CUDA_TEST_VERBOSE") != nullptr; }

double ulp_distance(float a, float b) {
  if (a == b) return 0;
  return std::fabs(double(a) - double(b)) / double(std::nextafter(std::fabs(b), INFINITY) - std::fabs(b));
}

}  // namespace

TEST_CASE("cuda bodies: exp, erfc and the activations agree with libm and the CPU ops") {
  // GELU: relative error where it is not vanishing (x >= -4): the float32
  // exponent of erfc's e^(-z^2 - 1.27 + ...) carries half an ulp of |z^2|
  // (~5e-7 absolute near z = 2.7), so ~1e-6 relative is the float32 limit of
  // this formula (the CPU op's 1 + erf form cancels far worse there). Below
  // -4 the values are < 1.3e-4 |x|: absolute error.
  double worst_exp = 0, worst_gelu = 0, worst_gelu_tail = 0, worst_silu = 0, worst_sig = 0;
  for (int i = -400000; i <= 400000; ++i) {
    const float x = float(i) * 2.2e-4f;  // [-88, 88]
    worst_exp = std::max(worst_exp, ulp_distance(dev::exp_f(x), float(std::exp(double(x)))));
    const double g = 0.5 * double(x) * std::erfc(-double(x) / std::sqrt(2.0));
    if (x >= -4.0f && std::fabs(g) > 1e-30) worst_gelu = std::max(worst_gelu, std::fabs(dev::act_gelu(x) - g) / std::fabs(g));
    if (x < -4.0f) worst_gelu_tail = std::max(worst_gelu_tail, std::fabs(dev::act_gelu(x) - g));
    const double s = 1.0 / (1.0 + std::exp(-double(x)));
    worst_sig = std::max(worst_sig, std::fabs(dev::act_sigmoid(x) - s) / s);
    if (x != 0) worst_silu = std::max(worst_silu, std::fabs(dev::act_silu(x) - x * s) / std::fabs(x * s));
  }
  std::printf("  exp_f max %.2f ulp; relative errors: gelu %.2g (x >= -4; below: absolute %.2g), silu %.2g, sigmoid %.2g\n",
              worst_exp, worst_gelu, worst_gelu_tail, worst_silu, worst_sig);
  CHECK(worst_exp <= 2.0);
  CHECK(worst_gelu < 2e-6);
  CHECK(worst_gelu_tail < 3e-10);
  CHECK(worst_silu < 1e-6);
  CHECK(worst_sig < 1e-6);
  // Limits and special values.
  CHECK(dev::exp_f(0.0f) == 1.0f);
  CHECK(dev::exp_f(-200.0f) == 0.0f);
  CHECK(std::isinf(dev::exp_f(100.0f)));
  CHECK(std::isnan(dev::exp_f(NAN)));
  CHECK(ulp_distance(dev::exp_f(-100.0f), float(std::exp(-100.0))) <= 2.0);  // subnormal result
  CHECK(dev::act_gelu(-30.0f) == 0.0f);
  CHECK(dev::act_gelu(30.0f) == 30.0f);
  CHECK(dev::act_relu6(7.0f) == 6.0f);
  CHECK(dev::act_relu(-1.0f) == 0.0f);
  // Against the CPU ops' own (libm-based) definitions, as used by the reference paths.
  for (int i = -2000; i <= 2000; ++i) {
    const float x = float(i) * 0.01f;
    CHECK(std::fabs(dev::act_gelu(x) - esm::gelu(x)) <= 2e-7f * std::max(1.0f, std::fabs(x)));
    CHECK(std::fabs(dev::act_silu(x) - esm::silu(x)) <= 2e-7f * std::max(1.0f, std::fabs(x)));
  }
}

TEST_CASE("cuda bodies: float16 conversion rounds like esm::float_to_half (and __float2half_rn)") {
  for (uint32_t h = 0; h < 65536; ++h) {
    dev::half_t a;
    a.bits = static_cast<uint16_t>(h);
    esm::Half b;
    b.bits = static_cast<uint16_t>(h);
    const float fa = dev::half_to_float(a), fb = esm::half_to_float(b);
    CHECK((fa == fb || (std::isnan(fa) && std::isnan(fb))));
  }
  uint64_t z = 1;
  int64_t mismatches = 0;
  for (int i = 0; i < 2000000; ++i) {
    z = z * 6364136223846793005ull + 1442695040888963407ull;
    uint32_t bits = static_cast<uint32_t>(z >> 32);
    if (i % 3 == 0) bits = (bits & 0x807fffffu) | ((100u + (bits >> 24) % 50u) << 23);  // near the half range
    float f;
    std::memcpy(&f, &bits, 4);
    if (dev::float_to_half_rn(f).bits != esm::float_to_half(f).bits) ++mismatches;
  }
  CHECK(mismatches == 0);
}

TEST_CASE("cuda bodies: sort_desc_torch is torch.sort's CPU order (== ops::sort_descending_like_torch)") {
  uint64_t state = 777;
  auto next = [&state]() {
    state = state * 6364136223846793005ull + 1442695040888963407ull;
    return static_cast<uint32_t>(state >> 33);
  };
  int64_t bad = 0;
  for (int trial = 0; trial < 6000; ++trial) {
    const int n = 1 + static_cast<int>(next() % 200);
    const uint32_t levels = 1 + next() % 6;
    std::vector<float> v(static_cast<std::size_t>(n));
    for (auto& x : v) x = static_cast<float>(next() % levels);
    if (trial % 7 == 0) v[static_cast<std::size_t>(next() % n)] = NAN;
    if (trial % 11 == 0) std::sort(v.begin(), v.end());
    if (trial % 13 == 0) std::sort(v.begin(), v.end(), std::greater<float>());
    std::vector<int64_t> want(static_cast<std::size_t>(n));
    esm::ops::sort_descending_like_torch(v.data(), n, 1, want.data());
    std::vector<dev::SortItem> a(static_cast<std::size_t>(n));
    for (int j = 0; j < n; ++j) a[static_cast<std::size_t>(j)] = {v[static_cast<std::size_t>(j)], j};
    dev::sort_desc_torch(a.data(), n);
    for (int j = 0; j < n; ++j)
      if (a[static_cast<std::size_t>(j)].i != want[static_cast<std::size_t>(j)]) {
        ++bad;
        break;
      }
  }
  CHECK(bad == 0);
  // The golden permutations of PyTorch 1.13 (ties, near ties, heapsort fallback).
  for (const char* name : {"tk_ties12", "tk_ties17", "tk_ties24", "tk_ties48", "tk_ties64", "tk_near48", "tk_adv48"}) {
    const Tensor cost = esm_cuda_test::MG(std::string(name) + "_cost"), order = esm_cuda_test::MG(std::string(name) + "_order");
    const int D = static_cast<int>(cost.dim(1));
    const int64_t HW = cost.dim(2) * cost.dim(3);
    int64_t mism = 0;
    for (int64_t i = 0; i < HW; ++i) {
      std::vector<dev::SortItem> a(static_cast<std::size_t>(D));
      for (int j = 0; j < D; ++j) a[static_cast<std::size_t>(j)] = {cost.data<float>()[j * HW + i], j};
      dev::sort_desc_torch(a.data(), D);
      for (int j = 0; j < D; ++j)
        if (float(a[static_cast<std::size_t>(j)].i) != order.data<float>()[j * HW + i]) ++mism;
    }
    INFO(name);
    CHECK(mism == 0);
  }
}

TEST_CASE("cuda bodies: top-k selection picks the reference's index set (fast path and full sort)") {
  // Tie-heavy costs: the selected set must equal regression_topk_indices_ref's exactly
  // (as a set for k <= 2, in order for k > 2).
  for (int k : {1, 2, 3, 4}) {
    for (int D : {5, 12, 17, 48, 100}) {
      Tensor cost = Tensor::zeros({1, D, 4, 9});
      uint64_t z = uint64_t(k * 100 + D);
      for (int64_t i = 0; i < cost.numel(); ++i) {
        z = z * 6364136223846793005ull + 1442695040888963407ull;
        cost.data<float>()[i] = float((z >> 40) % 3);
      }
      esm::ops::TopkRegressionParams p;
      p.k = k;
      const Tensor want = esm::ops::regression_topk_indices_ref(cost, p);
      dev::RegressionDesc d;
      d.n = 1, d.d = D, d.hw = 36, d.k = k;
      std::vector<dev::SortItem> scratch(static_cast<std::size_t>(36 * D));
      int64_t bad = 0;
      for (int64_t pix = 0; pix < 36; ++pix) {
        dev::SortItem top[dev::kTopkMaxK];
        dev::topk_select(cost.data<float>(), d, pix, top, scratch.data());
        std::vector<float> g, w;
        for (int j = 0; j < k; ++j) g.push_back(float(top[j].i)), w.push_back(want.data<float>()[j * 36 + pix]);
        if (k <= 2) {
          std::sort(g.begin(), g.end());
          std::sort(w.begin(), w.end());
        }
        if (g != w) ++bad;
      }
      INFO("k = " << k << ", D = " << D);
      CHECK(bad == 0);
    }
  }
}

TEST_CASE("cuda plan: conv GEMM packing, algorithm choice and descriptors") {
  // 4x4 s2 p1 transposed 3d: 8 parity classes of 2x2x2 taps; K = Cin * 8.
  esm::cuda::plan::WeightBlob wb;
  cplan::ConvParamsAny a;
  a.kind = esm::model::ConvKind::ConvTranspose3d;
  for (int j = 0; j < 3; ++j) a.stride[j] = 2, a.pad[j] = 1;
  const Tensor w = esm_cuda_test::randn({24, 1, 4, 4, 4}, 3);
  const cplan::DConv L = cplan::make_dconv("t", a, w, nullptr, wb);
  CHECK(L.base.gemm_ok == 1);
  CHECK(L.base.ncls_all == 8);
  CHECK(L.base.taps_all == 8);
  CHECK(L.base.kc == 24 * 8);
  CHECK(L.algo == dev::kAlgoDirect);  // Cout = 1
  // Depthwise -> direct; wide 1x1 -> the 64x64 tile; 8 outputs -> the 8-row tile.
  cplan::ConvParamsAny dw;
  dw.groups = 32;
  dw.pad[1] = dw.pad[2] = 1;
  CHECK(cplan::make_dconv("dw", dw, esm_cuda_test::randn({32, 1, 3, 3}, 4), nullptr, wb).algo == dev::kAlgoDirect);
  CHECK(cplan::make_dconv("pw", cplan::ConvParamsAny(), esm_cuda_test::randn({256, 24, 1, 1}, 5), nullptr, wb).algo ==
        dev::kAlgoG64);
  cplan::ConvParamsAny c3;
  c3.kind = esm::model::ConvKind::Conv3d;
  CHECK(cplan::make_dconv("c3", c3, esm_cuda_test::randn({8, 32, 3, 3, 3}, 6), nullptr, wb).algo == dev::kAlgoG8);
  // A dilated transposed conv has no GEMM form: forcing it is refused.
  cplan::ConvParamsAny td;
  td.kind = esm::model::ConvKind::ConvTranspose2d;
  td.dil[1] = td.dil[2] = 2;
  CHECK_THROWS_AS(cplan::make_dconv("td", td, esm_cuda_test::randn({4, 4, 3, 3}, 7), nullptr, wb, dev::kAlgoG16),
                  esm::Error);
}

TEST_CASE("cuda host: conv kernels (every algorithm) on the PyTorch golden cases") {
  esm_cuda_test::check_conv_goldens<Host>(verbose());
}

TEST_CASE("cuda host: conv kernels on edge cases (odd sizes, stride 2, groups, depthwise, 4x4 s2 p1 3d)") {
  esm_cuda_test::check_conv_extra<Host>(verbose());
  esm_cuda_test::check_conv_fusions<Host>(verbose());
}

TEST_CASE("cuda host: layernorm, shuffles, resizes, concat/crop/pad, broadcasting, SE, cost volumes, regressions") {
  esm_cuda_test::check_misc_ops<Host>(verbose());
  esm_cuda_test::check_normalize<Host>(verbose());
}

// ---------------------------------------------------------------------------
// Whole network.

namespace {

struct HostNet {
  esm::model::WeightStore ws;
  cnet::NetworkWeights nw;
  HostNet(const esm::ModelConfig& cfg, uint64_t seed) : ws(make_ws(cfg, seed)), nw(ws, cfg) {}

  static std::map<std::string, Tensor> make_ws(const esm::ModelConfig& cfg, uint64_t seed) {
    std::vector<std::pair<std::string, std::vector<int64_t>>> specs;
    for (const esm::TensorSpec& s : esm::model::model_param_specs(cfg)) specs.emplace_back(s.name, s.shape.to_vector());
    return esm::model::synthetic_weights(specs, seed);
  }

  // Runs the plan on the host; returns the stages and (via `final_out`) the output.
  std::map<std::string, Tensor> run(const Tensor& left, const Tensor& right, cplan::DT act, const Tensor* init,
                                    Tensor* final_out) const {
    cnet::PlanOptions o;
    o.act = act;
    o.keep_stages = true;
    o.init_override = init != nullptr;
    const cnet::NetPlan np = cnet::build_network_plan(nw, left.dim(2), left.dim(3), o);
    np.plan.validate();
    Host r(np.plan, nw.weights().data());
    Tensor in = Tensor::zeros({2, 3, left.dim(2), left.dim(3)});
    std::memcpy(in.data<float>(), left.data<float>(), size_t(left.numel()) * 4);
    std::memcpy(in.data<float>() + left.numel(), right.data<float>(), size_t(right.numel()) * 4);
    r.upload(np.input, in);
    if (init) r.upload(np.init_in, *init);
    r.run();
    std::map<std::string, Tensor> st;
    for (auto& kv : np.plan.stages) st[kv.first] = r.download(kv.second);
    if (final_out) *final_out = r.download(np.out);
    return st;
  }
};

}  // namespace

TEST_CASE("cuda host: whole-network plans of all six variants match the CPU model stage by stage (float32)") {
  const Tensor left = esm_test::load_golden("model/input_left_padded.npy");
  const Tensor right = esm_test::load_golden("model/input_right_padded.npy");
  for (const esm_cuda_test::Variant6& v : esm_cuda_test::variants6()) {
    CAPTURE(v.tag);
    const esm::ModelConfig cfg = esm_cuda_test::config_of(v);
    esm::Model m = esm::Model::synthetic(cfg, 2024);
    m.set_keep_stages(true);
    const Tensor want_final = m.infer_tensor(left, right);
    const std::map<std::string, Tensor> want = m.stages();
    const auto t0 = std::chrono::steady_clock::now();
    HostNet hn(cfg, 2024);
    Tensor got_final;
    const std::map<std::string, Tensor> got = hn.run(left, right, cplan::DT::F32, nullptr, &got_final);
    const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    std::printf("%s float32 (host plan, %.1f s):\n", v.tag, secs);
    const bool L = v.v == esm::Variant::L;
    if (!L) {
      esm_cuda_test::compare_stages(v.tag, got, want, esm_cuda_test::StageSet::All, esm_cuda_test::kNetRtol,
                                    esm_cuda_test::kNetAtolScale, true);
      check_close(got_final, want_final, esm_cuda_test::kNetRtol, esm_cuda_test::kNetAtolScale, "final output");
    } else {
      esm_cuda_test::compare_stages(v.tag, got, want, esm_cuda_test::StageSet::BeforeCost, esm_cuda_test::kNetRtol,
                                    esm_cuda_test::kNetAtolScale, true);
      esm_cuda_test::check_calibrated(v.tag, "init_disp", got.at("init_disp"), want.at("init_disp"));
      esm_cuda_test::check_calibrated(v.tag, "final", got.at("final"), want.at("final"));
      // The ESM steps from the CPU model's own initial disparity: tight again.
      const Tensor init = want.at("init_disp");
      const Tensor want_f2 = m.infer_tensor_from_init(left, right, init);
      const std::map<std::string, Tensor> want2 = m.stages();
      Tensor got_f2;
      const std::map<std::string, Tensor> got2 = hn.run(left, right, cplan::DT::F32, &init, &got_f2);
      std::printf("%s float32, ESM steps from the CPU init_disp:\n", v.tag);
      esm_cuda_test::compare_stages(v.tag, got2, want2, esm_cuda_test::StageSet::EsmAndFinal, esm_cuda_test::kNetRtol,
                                    esm_cuda_test::kNetAtolScale, true);
      check_close(got_f2, want_f2, esm_cuda_test::kNetRtol, esm_cuda_test::kNetAtolScale, "final output from init");
    }
  }
}

TEST_CASE("cuda host: whole-network plans with float16 activations, all six variants") {
  const Tensor left = esm_test::load_golden("model/input_left_padded.npy");
  const Tensor right = esm_test::load_golden("model/input_right_padded.npy");
  for (const char* tag : {"S_gwc", "S_nc", "M_gwc", "M_nc", "L_gwc", "L_nc"}) {
    const esm_cuda_test::Variant6* vp = nullptr;
    for (auto& v : esm_cuda_test::variants6())
      if (std::string(v.tag) == tag) vp = &v;
    REQUIRE(vp);
    CAPTURE(tag);
    const esm::ModelConfig cfg = esm_cuda_test::config_of(*vp);
    esm::Model m = esm::Model::synthetic(cfg, 2024);
    m.set_keep_stages(true);
    m.infer_tensor(left, right);
    const std::map<std::string, Tensor> want = m.stages();
    HostNet hn(cfg, 2024);
    const bool L = vp->v == esm::Variant::L;
    std::printf("%s float16 activations (host plan):\n", tag);
    const std::map<std::string, Tensor> got = hn.run(left, right, cplan::DT::F16, nullptr, nullptr);
    esm_cuda_test::compare_stages(tag, got, want, L ? esm_cuda_test::StageSet::BeforeCost : esm_cuda_test::StageSet::All,
                                  esm_cuda_test::kF16NetRtol, esm_cuda_test::kF16NetAtolScale, true);
    if (L) {
      const Tensor init = want.at("init_disp");
      m.infer_tensor_from_init(left, right, init);
      const std::map<std::string, Tensor> want2 = m.stages();
      const std::map<std::string, Tensor> got2 = hn.run(left, right, cplan::DT::F16, &init, nullptr);
      esm_cuda_test::compare_stages(tag, got2, want2, esm_cuda_test::StageSet::EsmAndFinal,
                                    esm_cuda_test::kF16NetRtol, esm_cuda_test::kF16NetAtolScale, true);
    }
  }
}

TEST_CASE("cuda host: 8-bit image input plan (normalise + pad + crop on the device) equals Model::infer") {
  const Tensor t = esm_test::load_golden("model/input_left.npy");
  const Tensor t2 = esm_test::load_golden("model/input_right.npy");
  auto image = [](const Tensor& x) {
    esm::Image im;
    im.height = int(x.dim(0)), im.width = int(x.dim(1)), im.channels = int(x.dim(2));
    for (int64_t i = 0; i < x.numel(); ++i) im.pixels.push_back(static_cast<uint8_t>(x.data<float>()[i]));
    return im;
  };
  const esm::Image left = image(t), right = image(t2);
  const esm::ModelConfig cfg = esm_cuda_test::config_of(esm_cuda_test::variants6()[0]);  // S-gwc
  esm::Model m = esm::Model::synthetic(cfg, 2024);
  const esm::Disparity want = m.infer(left, right);
  HostNet hn(cfg, 2024);
  cnet::PlanOptions o;
  o.input = cnet::InputKind::Images;
  o.img_h = left.height, o.img_w = left.width, o.img_channels = left.channels;
  const cnet::NetPlan np = cnet::build_network_plan(hn.nw, 64, 128, o);
  Host r(np.plan, hn.nw.weights().data());
  r.upload_bytes(np.img_left, left.pixels.data(), left.pixels.size());
  r.upload_bytes(np.img_right, right.pixels.data(), right.pixels.size());
  r.run();
  const Tensor got = r.download(np.out);
  REQUIRE(got.shape() == Shape({1, 57, 115}));
  const Tensor w = Tensor::from_vector({1, 57, 115}, want.values);
  check_close(got, w, esm_cuda_test::kNetRtol, esm_cuda_test::kNetAtolScale, "infer() via images");
}

TEST_CASE("cuda plan: memory planning (no live overlap) and sizes at 384x1248") {
  for (const esm_cuda_test::Variant6& v : esm_cuda_test::variants6()) {
    CAPTURE(v.tag);
    HostNet hn(esm_cuda_test::config_of(v), 2024);
    for (cplan::DT dt : {cplan::DT::F32, cplan::DT::F16}) {
      cnet::PlanOptions o;
      o.act = dt;
      const cnet::NetPlan np = cnet::build_network_plan(hn.nw, 384, 1248, o);
      np.plan.validate();
      CHECK(np.plan.arena_bytes <= np.plan.sum_buffer_bytes());
      CHECK(np.plan.arena_bytes > 0);
      std::printf("  %-6s %s 384x1248: %zu steps, %.2f GMAC, arena %.0f MiB (sum of buffers %.0f MiB), weights %.1f MiB\n",
                  v.tag, cplan::dt_name(dt), np.plan.steps.size(), double(np.plan.total_macs()) * 1e-9,
                  double(np.plan.arena_bytes) / 1048576.0, double(np.plan.sum_buffer_bytes()) / 1048576.0,
                  double(hn.nw.weights().bytes()) / 1048576.0);
    }
  }
  // Bad input sizes are rejected with esm::Error.
  HostNet hn(esm_cuda_test::config_of(esm_cuda_test::variants6()[0]), 2024);
  CHECK_THROWS_AS(cnet::build_network_plan(hn.nw, 60, 128, cnet::PlanOptions()), esm::Error);
  CHECK_THROWS_AS(cnet::build_network_plan(hn.nw, 64, 0, cnet::PlanOptions()), esm::Error);
}
