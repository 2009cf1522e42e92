// esm eval: disparity error metrics over valid ground-truth pixels.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/eval/metrics.h directly"
#endif

#include <cmath>
#include <string>
#include <vector>

namespace esm {
namespace eval {

struct DisparityMetrics {
  int64_t valid = 0;   // pixels evaluated
  double epe = 0;      // mean |pred - gt|, px
  double bad1 = 0;     // fraction with error > 1 px
  double bad2 = 0;     // > 2 px
  double bad3 = 0;     // > 3 px
  double d1 = 0;       // KITTI D1: error > 3 px AND > 5% of gt
};

// pred, gt: row-major, same size; a gt pixel is valid when finite and > 0
// and (mask empty or mask[i] != 0). A non-finite prediction counts as an
// error of +inf (a hole is an error, never skipped).
inline DisparityMetrics disparity_metrics(const std::vector<float>& pred, const std::vector<float>& gt,
                                          const std::vector<uint8_t>& mask = {}) {
  ESM_REQUIRE(pred.size() == gt.size(), ErrorCode::ShapeMismatch, "metrics: prediction has ", pred.size(),
              " pixels, ground truth ", gt.size());
  ESM_REQUIRE(mask.empty() || mask.size() == gt.size(), ErrorCode::ShapeMismatch, "metrics: mask has ", mask.size(),
              " pixels, ground truth ", gt.size());
  DisparityMetrics m;
  double sum = 0;
  int64_t b1 = 0, b2 = 0, b3 = 0, d1 = 0;
  for (std::size_t i = 0; i < gt.size(); ++i) {
    const float g = gt[i];
    if (!std::isfinite(g) || g <= 0.0f) continue;
    if (!mask.empty() && mask[i] == 0) continue;
    const double e = std::isfinite(pred[i]) ? std::fabs(double(pred[i]) - double(g)) : INFINITY;
    ++m.valid;
    sum += std::isfinite(e) ? e : 1e3;  // a hole adds a large, finite error to the mean
    b1 += e > 1.0;
    b2 += e > 2.0;
    b3 += e > 3.0;
    d1 += (e > 3.0 && e > 0.05 * g);
  }
  if (m.valid > 0) {
    const double n = double(m.valid);
    m.epe = sum / n;
    m.bad1 = double(b1) / n;
    m.bad2 = double(b2) / n;
    m.bad3 = double(b3) / n;
    m.d1 = double(d1) / n;
  }
  return m;
}

}  // namespace eval
}  // namespace esm
