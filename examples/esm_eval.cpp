// esm-eval: scores a predicted disparity map against ground truth.
//
//   esm-eval --pred P.pfm --gt GT [--gt-format auto|kitti|pfm|png] [--divisor N]
//            [--mask M.png [--mask-min V]] [--max-disp D]
//
// Ground truth: KITTI uint16 PNG (value / 256, 0 = invalid), PFM (inf =
// invalid) or a Middlebury 8-bit PNG scaled by --divisor (0 = invalid).
// A mask PNG selects pixels whose value is >= --mask-min (default 255).
// Prints EPE, bad-1/2/3 and KITTI D1 over valid pixels, one line each, and
// a final machine-readable line.
#include <esm/esm.h>

#include "common/cli.h"

#include <cstdio>

namespace {

std::string ext_of(const std::string& p) {
  const auto dot = p.rfind('.');
  return dot == std::string::npos ? "" : p.substr(dot + 1);
}

std::vector<float> read_disparity(const std::string& path, std::string format, double divisor, int& w, int& h) {
  if (format == "auto") {
    const std::string e = ext_of(path);
    ESM_REQUIRE(e == "pfm" || e == "png", esm::ErrorCode::InvalidArgument, "cannot tell the format of '", path,
                "': pass --gt-format");
    format = e == "pfm" ? "pfm" : "kitti";
  }
  if (format == "pfm") return esm::io::read_pfm(path, w, h);
  ESM_REQUIRE(format == "kitti" || format == "png", esm::ErrorCode::InvalidArgument, "unknown --gt-format '", format,
              "' (auto, kitti, pfm, png)");
  auto raw = esm::io::load_image16(path, w, h);
  std::vector<float> out(raw.size());
  const bool kitti = format == "kitti";
  // load_image16 returns 8-bit files with their 8-bit values
  for (size_t i = 0; i < raw.size(); ++i) {
    const double v = raw[i];
    out[i] = v == 0 ? 0.0f : static_cast<float>(kitti ? v / 256.0 : v / divisor);
  }
  return out;
}

}  // namespace

int main(int argc, char** argv) {
  return esm_cli::run_tool("esm-eval", [&]() -> int {
    if (argc == 2 && (std::string(argv[1]) == "--help" || std::string(argv[1]) == "-h")) {
      std::printf(
          "usage: esm-eval --pred P.pfm --gt GT [--gt-format auto|kitti|pfm|png] [--divisor N]\n"
          "                [--mask M.png [--mask-min V]] [--max-disp D]\n");
      return 0;
    }
    esm_cli::Args args(argc, argv, {"--pred", "--gt", "--gt-format", "--divisor", "--mask", "--mask-min", "--max-disp"},
                       {});
    int pw = 0, ph = 0, gw = 0, gh = 0;
    auto pred = read_disparity(args.require("--pred"), "pfm", 1.0, pw, ph);
    const double divisor = args.number("--divisor", 1.0);
    ESM_REQUIRE(divisor > 0, esm::ErrorCode::InvalidArgument, "--divisor must be positive");
    std::string fmt = args.get("--gt-format", "auto");
    if (fmt == "auto" && args.has("--divisor")) fmt = "png";
    auto gt = read_disparity(args.require("--gt"), fmt, divisor, gw, gh);
    ESM_REQUIRE(pw == gw && ph == gh, esm::ErrorCode::ShapeMismatch, "prediction is ", pw, "x", ph,
                ", ground truth ", gw, "x", gh);
    const double max_disp = args.number("--max-disp", 1e9);
    for (auto& g : gt)
      if (g > max_disp) g = 0;
    std::vector<uint8_t> mask;
    if (args.has("--mask")) {
      int mw = 0, mh = 0;
      auto m = esm::io::load_image16(args.get("--mask"), mw, mh);
      ESM_REQUIRE(mw == gw && mh == gh, esm::ErrorCode::ShapeMismatch, "mask is ", mw, "x", mh, ", ground truth ", gw,
                  "x", gh);
      const int thr = args.integer("--mask-min", 255, 0, 65535);
      mask.resize(m.size());
      for (size_t i = 0; i < m.size(); ++i) mask[i] = (m[i] >= thr) ? 1 : 0;
    }
    auto r = esm::eval::disparity_metrics(pred, gt, mask);
    ESM_REQUIRE(r.valid > 0, esm::ErrorCode::InvalidArgument, "no valid ground-truth pixels to evaluate");
    std::printf("valid pixels: %lld\nEPE:   %.4f px\nbad-1: %.2f %%\nbad-2: %.2f %%\nbad-3: %.2f %%\nD1:    %.2f %%\n",
                static_cast<long long>(r.valid), r.epe, 100 * r.bad1, 100 * r.bad2, 100 * r.bad3, 100 * r.d1);
    std::printf("epe=%.6f bad1=%.6f bad2=%.6f bad3=%.6f d1=%.6f valid=%lld\n", r.epe, r.bad1, r.bad2, r.bad3, r.d1,
                static_cast<long long>(r.valid));
    return 0;
  });
}
