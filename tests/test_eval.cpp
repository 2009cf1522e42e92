// Evaluation: esm::eval::disparity_metrics in-process, and esm-eval as a
// user runs it (subprocess; skipped when the tool is not built) on every
// ground-truth format the tool documents: KITTI 16-bit PNG, PFM with inf =
// invalid, Middlebury 8-bit PNG with a divisor, palette PNGs (GT and masks,
// from ../shared/data/stereo when it is there), masks with --mask-min,
// --max-disp, holes in the prediction, and the 8-bit-PNG-without-divisor error.
#include "support/golden.h"

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <iterator>
#include <limits>
#include <map>
#include <sstream>
#include <string>
#include <vector>

#include <sys/wait.h>

namespace {

using esm::eval::disparity_metrics;

std::string q(const std::string& p) { return "'" + p + "'"; }

std::string slurp(const std::string& p) {
  std::ifstream f(p, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(f), std::istreambuf_iterator<char>());
}

struct Run {
  int code = -1;
  std::string out, err;
};

Run run(const std::string& cmd) {
  static int n = 0;
  const std::string base = esm_test::temp_path("eval_run_" + std::to_string(n++));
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

// The machine-readable last line "epe=... bad1=... valid=... holes=..." as a map.
std::map<std::string, double> parse(const std::string& out) {
  std::map<std::string, double> m;
  const auto at = out.rfind("epe=");
  if (at == std::string::npos) return m;
  std::istringstream in(out.substr(at));
  std::string kv;
  while (in >> kv) {
    const auto eq = kv.find('=');
    if (eq != std::string::npos) m[kv.substr(0, eq)] = std::atof(kv.c_str() + eq + 1);
  }
  return m;
}

const std::string& eval_tool() {
  static const std::string p = std::string(ESM_BINARY_DIR) + "/esm-eval";
  return p;
}

// Middlebury-style 8-bit grey PNG.
void save_grey8(const std::string& path, int w, int h, const std::vector<uint8_t>& v) {
  esm::Image img;
  img.width = w;
  img.height = h;
  img.channels = 1;
  img.pixels = v;
  esm::io::save_png(path, img);
}

constexpr float kInf = std::numeric_limits<float>::infinity();

}  // namespace

TEST_CASE("metrics: EPE, bad-1/2/3 and D1 by hand") {
  // errors 0.5, 1.5, 2.5, 3.5 (gt 10: > 5 % too), 4 on gt 100 (> 3 px but not > 5 px: bad-3, not D1)
  const std::vector<float> gt = {10, 10, 10, 10, 100};
  const std::vector<float> pred = {10.5f, 8.5f, 12.5f, 13.5f, 104};
  const auto m = disparity_metrics(pred, gt);
  CHECK(m.valid == 5);
  CHECK(m.epe == doctest::Approx((0.5 + 1.5 + 2.5 + 3.5 + 4) / 5));
  CHECK(m.bad1 == doctest::Approx(4.0 / 5));
  CHECK(m.bad2 == doctest::Approx(3.0 / 5));
  CHECK(m.bad3 == doctest::Approx(2.0 / 5));
  CHECK(m.d1 == doctest::Approx(1.0 / 5));
  // invalid GT (0, negative, inf, NaN) is skipped; a masked-out pixel is skipped
  const std::vector<float> gt2 = {0, -1, kInf, std::nanf(""), 20, 30};
  const std::vector<float> pred2 = {99, 99, 99, 99, 20, 99};
  const auto m2 = disparity_metrics(pred2, gt2, {1, 1, 1, 1, 1, 0});
  CHECK(m2.valid == 1);
  CHECK(m2.epe == 0.0);
  // a hole (non-finite prediction) is an error on every threshold and adds 1000 px to the EPE sum
  const auto m3 = disparity_metrics({kInf, 5}, {5, 5});
  CHECK(m3.valid == 2);
  CHECK(m3.bad1 == doctest::Approx(0.5));
  CHECK(m3.d1 == doctest::Approx(0.5));
  CHECK(m3.epe == doctest::Approx(500.0));
  // a zero or negative prediction is just a wrong value
  const auto m4 = disparity_metrics({0, -2}, {4, 4});
  CHECK(m4.epe == doctest::Approx(5.0));
  CHECK(m4.bad3 == doctest::Approx(1.0));
  CHECK(m4.d1 == doctest::Approx(1.0));
  CHECK_THROWS_AS(disparity_metrics({1, 2}, {1, 2, 3}), esm::Error);
  CHECK_THROWS_AS(disparity_metrics({1, 2}, {1, 2}, {1}), esm::Error);
}

TEST_CASE("esm-eval: every ground-truth format, masks, --max-disp, holes") {
  if (!esm_test::file_exists(eval_tool())) {
    MESSAGE("skipping: " << eval_tool() << " not built");
    return;
  }
  const std::string ev = q(eval_tool());
  const int W = 8, H = 4, N = W * H;
  // GT: 10 px everywhere except: pixel 0 invalid, pixel 1 = 40 px.
  std::vector<float> gt(N, 10.0f);
  gt[0] = kInf;
  gt[1] = 40.0f;
  // prediction: exact except pixel 2 (+2 px), pixel 3 (+4 px), pixel 4 a hole.
  std::vector<float> pred = gt;
  pred[0] = 10.0f;
  pred[2] = 12.0f;
  pred[3] = 14.0f;
  pred[4] = std::nanf("");
  const std::string P = esm_test::temp_path("eval_pred.pfm");
  esm::io::write_pfm(P, W, H, pred);
  const int valid = N - 1;
  auto expect = [&](const Run& r, int n_valid, double epe_sum, int b1, int b2, int b3, int d1, int holes) {
    INFO("stdout: " << r.out << "stderr: " << r.err);
    REQUIRE(r.code == 0);
    const auto m = parse(r.out);
    CHECK(m.at("valid") == n_valid);
    CHECK(m.at("holes") == holes);
    CHECK(m.at("epe") == doctest::Approx(epe_sum / n_valid).epsilon(1e-5));
    CHECK(m.at("bad1") == doctest::Approx(double(b1) / n_valid).epsilon(1e-5));
    CHECK(m.at("bad2") == doctest::Approx(double(b2) / n_valid).epsilon(1e-5));
    CHECK(m.at("bad3") == doctest::Approx(double(b3) / n_valid).epsilon(1e-5));
    CHECK(m.at("d1") == doctest::Approx(double(d1) / n_valid).epsilon(1e-5));
    CHECK(r.out.find("EPE:") != std::string::npos);
    CHECK(r.out.find("D1:") != std::string::npos);
  };
  // errors: 2 (bad-1, bad-2 no: > 2 is strict), 4 (bad-1/2/3, D1: 4 > 0.5), hole (all, +1000)
  const double sum = 2 + 4 + 1000;

  SUBCASE("PFM, inf = invalid") {
    const std::string G = esm_test::temp_path("eval_gt.pfm");
    esm::io::write_pfm(G, W, H, gt);
    expect(run(ev + " --pred " + q(P) + " --gt " + q(G)), valid, sum, 3, 2, 2, 2, 1);
    // --max-disp drops the 40 px pixel (an exact one): same errors over one pixel fewer
    expect(run(ev + " --pred " + q(P) + " --gt " + q(G) + " --max-disp 30"), valid - 1, sum, 3, 2, 2, 2, 1);
    std::remove(G.c_str());
  }
  SUBCASE("KITTI 16-bit PNG, v / 256, 0 = invalid") {
    std::vector<uint16_t> v(N);
    for (int i = 0; i < N; ++i) v[i] = std::isfinite(gt[i]) ? static_cast<uint16_t>(gt[i] * 256) : 0;
    v[5] = static_cast<uint16_t>(10.5 * 256);  // a sub-pixel value: error 0.5 against the prediction's 10
    const std::string G = esm_test::temp_path("eval_gt_kitti.png");
    esm::io::save_png16(G, W, H, v);
    expect(run(ev + " --pred " + q(P) + " --gt " + q(G)), valid, sum + 0.5, 3, 2, 2, 2, 1);
    expect(run(ev + " --pred " + q(P) + " --gt " + q(G) + " --gt-format kitti"), valid, sum + 0.5, 3, 2, 2, 2, 1);
    // a mask: only pixels >= --mask-min count (here: drop the hole and the +4 px pixel)
    std::vector<uint8_t> mk(N, 255);
    mk[3] = 128;
    mk[4] = 0;
    const std::string M = esm_test::temp_path("eval_mask.png");
    save_grey8(M, W, H, mk);
    expect(run(ev + " --pred " + q(P) + " --gt " + q(G) + " --mask " + q(M)), valid - 2, 2 + 0.5, 1, 0, 0, 0, 0);
    expect(run(ev + " --pred " + q(P) + " --gt " + q(G) + " --mask " + q(M) + " --mask-min 128"), valid - 1,
           2 + 4 + 0.5, 2, 1, 1, 1, 0);
    // mask of the wrong size
    const std::string M2 = esm_test::temp_path("eval_mask_small.png");
    save_grey8(M2, W - 1, H, std::vector<uint8_t>((W - 1) * H, 255));
    const Run bad = run(ev + " --pred " + q(P) + " --gt " + q(G) + " --mask " + q(M2));
    CHECK(bad.code == 1);
    CHECK(bad.err.find("esm-eval: error: mask is 7x4, ground truth 8x4") == 0);
    const Run nomask = run(ev + " --pred " + q(P) + " --gt " + q(G) + " --mask-min 128");
    CHECK(nomask.code == 1);
    CHECK(nomask.err.find("--mask-min needs --mask") != std::string::npos);
    std::remove(G.c_str());
    std::remove(M.c_str());
    std::remove(M2.c_str());
  }
  SUBCASE("Middlebury 8-bit PNG, v / divisor, 0 = invalid; refused as KITTI") {
    std::vector<uint8_t> v(N);
    for (int i = 0; i < N; ++i) v[i] = std::isfinite(gt[i]) ? static_cast<uint8_t>(gt[i] * 4) : 0;
    const std::string G = esm_test::temp_path("eval_gt_mb.png");
    save_grey8(G, W, H, v);
    expect(run(ev + " --pred " + q(P) + " --gt " + q(G) + " --divisor 4"), valid, sum, 3, 2, 2, 2, 1);
    expect(run(ev + " --pred " + q(P) + " --gt " + q(G) + " --gt-format png --divisor 4"), valid, sum, 3, 2, 2, 2, 1);
    // without --divisor an 8-bit PNG is not silently read as KITTI (value / 256)
    const Run r = run(ev + " --pred " + q(P) + " --gt " + q(G));
    CHECK(r.code == 1);
    CHECK(r.err.find("esm-eval: error: ") == 0);
    CHECK(r.err.find("is not a KITTI 16-bit disparity PNG (bit depth 8): pass --divisor") != std::string::npos);
    std::remove(G.c_str());
  }
  std::remove(P.c_str());
}

TEST_CASE("esm-eval: the real ground truths of ../shared/data/stereo (palette PNGs, PFM scale -1/255)") {
  const std::string D = std::string(ESM_SHARED_DIR) + "/data/stereo";
  if (!esm_test::file_exists(eval_tool()) || !esm_test::file_exists(D + "/middlebury2001/tsukuba/groundtruth.png")) {
    MESSAGE("skipping: esm-eval not built or no shared stereo data");
    return;
  }
  const std::string ev = q(eval_tool());
  // tsukuba: a 4-bit palette GT (/16, 5..14 px, 79.3 % valid) and 1-bit palette nonocc mask. A prediction of
  // 0 everywhere has EPE = the mean GT, and every valid pixel is off by >= 5 px.
  {
    const int W = 384, H = 288;
    const std::string P = esm_test::temp_path("eval_tsukuba_zero.pfm");
    esm::io::write_pfm(P, W, H, std::vector<float>(W * H, 0.0f));
    const std::string G = q(D + "/middlebury2001/tsukuba/groundtruth.png");
    const Run r = run(ev + " --pred " + q(P) + " --gt " + G + " --divisor 16");
    INFO(r.out << r.err);
    REQUIRE(r.code == 0);
    const auto m = parse(r.out);
    CHECK(m.at("valid") / (W * H) == doctest::Approx(0.793).epsilon(0.005));
    CHECK(m.at("epe") > 5.0);
    CHECK(m.at("epe") < 14.0);
    CHECK(m.at("bad3") == 1.0);
    const Run rn = run(ev + " --pred " + q(P) + " --gt " + G + " --divisor 16 --mask " +
                       q(D + "/middlebury2001/tsukuba/nonocc.png"));
    INFO(rn.out << rn.err);
    REQUIRE(rn.code == 0);
    const auto mn = parse(rn.out);
    CHECK(mn.at("valid") > 0.5 * m.at("valid"));  // nonocc: most, not all, of the valid pixels
    CHECK(mn.at("valid") < m.at("valid"));
    // the 4-bit palette GT without --divisor is refused, not read as KITTI
    const Run rk = run(ev + " --pred " + q(P) + " --gt " + G);
    CHECK(rk.code == 1);
    CHECK(rk.err.find("(bit depth 4)") != std::string::npos);
    std::remove(P.c_str());
  }
  // MiddEval3 Motorcycle Q: PFM GT with scale -1/255 (only the sign matters: values are px, 9..63), and
  // mask0nocc (255 non-occluded, 128 occluded). GT scored against itself is perfect.
  {
    const std::string G = q(D + "/middlebury2014/Motorcycle_trainingQ/disp0GT.pfm");
    const std::string M = q(D + "/middlebury2014/Motorcycle_trainingQ/mask0nocc.png");
    const Run self = run(ev + " --pred " + G + " --gt " + G);
    REQUIRE(self.code == 0);
    const auto ms = parse(self.out);
    CHECK(ms.at("epe") == 0.0);
    CHECK(ms.at("valid") / (741.0 * 497.0) == doctest::Approx(0.979).epsilon(0.005));
    const std::string P = esm_test::temp_path("eval_moto_zero.pfm");
    esm::io::write_pfm(P, 741, 497, std::vector<float>(741 * 497, 0.0f));
    const auto all = parse(run(ev + " --pred " + q(P) + " --gt " + G + " --mask " + M + " --mask-min 128").out);
    const auto noc = parse(run(ev + " --pred " + q(P) + " --gt " + G + " --mask " + M).out);
    CHECK(all.at("epe") > 9.0);  // the mean GT disparity: px, not px * 255
    CHECK(all.at("epe") < 63.0);
    CHECK(noc.at("valid") < all.at("valid"));
    CHECK(all.at("valid") <= ms.at("valid"));
    std::remove(P.c_str());
  }
  // KITTI 2015: 16-bit GT, 19.1 % valid, 4.6..64.1 px.
  {
    const std::string G = q(D + "/kitti2015/000000_10/disp_occ_0.png");
    const std::string P = esm_test::temp_path("eval_kitti_zero.pfm");
    esm::io::write_pfm(P, 1242, 375, std::vector<float>(1242 * 375, 0.0f));
    const auto m = parse(run(ev + " --pred " + q(P) + " --gt " + G).out);
    REQUIRE(m.count("valid"));
    CHECK(m.at("valid") / (1242.0 * 375.0) == doctest::Approx(0.191).epsilon(0.01));
    CHECK(m.at("epe") > 4.6);
    CHECK(m.at("epe") < 64.1);
    CHECK(m.at("d1") == 1.0);
    std::remove(P.c_str());
  }
}
