// esm-eval: scores a predicted disparity map against ground truth.
//
//   esm-eval --pred P.pfm --gt GT [--gt-format auto|kitti|pfm|png] [--divisor N]
//            [--mask M.png [--mask-min V]] [--max-disp D]
//
// Prediction: a single-channel PFM in pixels (what esm-depth --out-pfm
// writes). A non-finite prediction (inf/NaN) is a hole: it counts as an
// error on every threshold and adds 1000 px to the EPE sum; it is never
// skipped. Holes a method marks with 0 or a negative value are plain wrong
// disparities and count as errors through their value.
//
// Ground truth, disparity in px at the prediction's resolution:
//   kitti  16-bit grey PNG, value / 256, 0 = invalid (KITTI 2012/2015)
//   pfm    single-channel PFM, +inf (any non-finite or <= 0) = invalid
//          (Middlebury 2014, ETH3D, SceneFlow); only the sign of the scale
//          field is used (endianness), the values are already px
//   png    Middlebury 8-bit (or 1/2/4-bit palette) PNG, value / --divisor,
//          0 = invalid; palette PNGs are decoded through their palette
// auto (default): .pfm -> pfm; .png -> png with --divisor, kitti for a
// 16-bit PNG without it; an 8-bit PNG without --divisor is an error (its
// scale is dataset-specific: Middlebury 2001 tsukuba 16, venus 8, 2003
// cones/teddy 4, 2005 half size 2, 2006 full size 1).
//
// A mask PNG (same size; palette PNGs through their palette) selects the
// pixels whose value is >= --mask-min (default 255): Middlebury v2
// nonocc/all/disc.png (255 = evaluated), MiddEval3 mask0nocc.png (255 =
// non-occluded, 128 = occluded: --mask-min 128 for all valid pixels).
// --max-disp D drops ground-truth pixels above D.
//
// Prints, over the valid ground-truth pixels: their count, the holes among
// them, EPE, bad-1/2/3 (error > 1/2/3 px) and KITTI D1 (error > 3 px and >
// 5 % of the ground truth), one line each, then one machine-readable line
//   epe=... bad1=... bad2=... bad3=... d1=... valid=... holes=...
// (fractions, not percent).
#include <esm/esm.h>

#include "common/cli.h"

#include <cctype>
#include <cmath>
#include <cstdio>
#include <fstream>

namespace {

std::string ext_of(const std::string& p) {
  const auto dot = p.rfind('.');
  std::string e = dot == std::string::npos ? "" : p.substr(dot + 1);
  for (auto& c : e) c = static_cast<char>(std::tolower(static_cast<unsigned char>(c)));
  return e;
}

// Bit depth of a PNG from its IHDR (0 when the file is not a PNG: the
// decoder then reports what is wrong with it).
int png_bit_depth(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  unsigned char h[26] = {};
  if (!f.read(reinterpret_cast<char*>(h), sizeof h)) return 0;
  static const unsigned char sig[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1a, '\n'};
  for (int i = 0; i < 8; ++i)
    if (h[i] != sig[i]) return 0;
  if (h[12] != 'I' || h[13] != 'H' || h[14] != 'D' || h[15] != 'R') return 0;
  return h[24];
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
  const bool kitti = format == "kitti";
  if (kitti) {
    const int depth = png_bit_depth(path);
    ESM_REQUIRE(depth == 0 || depth == 16, esm::ErrorCode::InvalidArgument, "'", path,
                "' is not a KITTI 16-bit disparity PNG (bit depth ", depth,
                "): pass --divisor N for a Middlebury-style PNG (disparity = value / N)");
  }
  auto raw = esm::io::load_image16(path, w, h);
  std::vector<float> out(raw.size());
  // load_image16 returns 8-bit files (and palette files, through their
  // palette) with their 8-bit values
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
          "                [--mask M.png [--mask-min V]] [--max-disp D]\n"
          "\n"
          "  --pred P.pfm     predicted disparity (px), single-channel PFM; inf/NaN = hole (an error)\n"
          "  --gt GT          ground truth: KITTI 16-bit PNG (v/256, 0 = invalid), PFM (inf = invalid)\n"
          "                   or Middlebury 8-bit/palette PNG (v/divisor, 0 = invalid)\n"
          "  --gt-format F    auto (default: .pfm -> pfm, .png -> png with --divisor, else kitti), kitti, pfm, png\n"
          "  --divisor N      Middlebury PNG scale (tsukuba 16, venus 8, cones/teddy 4, ...)\n"
          "  --mask M.png     evaluate only pixels whose mask value is >= --mask-min (default 255)\n"
          "  --max-disp D     ignore ground-truth pixels above D px\n"
          "prints EPE, bad-1/2/3 (%% of valid pixels with error > 1/2/3 px) and KITTI D1 (> 3 px and > 5 %%),\n"
          "then one line: epe= bad1= bad2= bad3= d1= valid= holes= (fractions)\n");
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
    } else {
      ESM_REQUIRE(!args.has("--mask-min"), esm::ErrorCode::InvalidArgument, "--mask-min needs --mask");
    }
    auto r = esm::eval::disparity_metrics(pred, gt, mask);
    ESM_REQUIRE(r.valid > 0, esm::ErrorCode::InvalidArgument, "no valid ground-truth pixels to evaluate");
    long long holes = 0;  // same validity rule as disparity_metrics
    for (size_t i = 0; i < gt.size(); ++i)
      if (std::isfinite(gt[i]) && gt[i] > 0.0f && (mask.empty() || mask[i] != 0) && !std::isfinite(pred[i])) ++holes;
    std::printf(
        "valid pixels: %lld\nholes: %lld\nEPE:   %.4f px\nbad-1: %.2f %%\nbad-2: %.2f %%\nbad-3: %.2f %%\nD1:    %.2f "
        "%%\n",
        static_cast<long long>(r.valid), holes, r.epe, 100 * r.bad1, 100 * r.bad2, 100 * r.bad3, 100 * r.d1);
    std::printf("epe=%.6f bad1=%.6f bad2=%.6f bad3=%.6f d1=%.6f valid=%lld holes=%lld\n", r.epe, r.bad1, r.bad2,
                r.bad3, r.d1, static_cast<long long>(r.valid), holes);
    return 0;
  });
}
