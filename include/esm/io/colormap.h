// esm io: turning a disparity map into a picture (a turbo-like colour ramp
// over a robust range), with the left image beside it.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/io/colormap.h directly"
#endif

#include <algorithm>
#include <cmath>
#include <vector>

namespace esm {
namespace io {

// A turbo-like colour ramp (dark blue -> cyan -> green -> yellow -> red),
// 11 control points linearly interpolated; t in [0, 1] -> sRGB 0..255.
inline void turbo_rgb(float t, uint8_t rgb[3]) {
  static const uint8_t kRamp[11][3] = {{35, 23, 27},   {73, 88, 221},  {47, 158, 245}, {39, 215, 195},
                                       {78, 249, 131}, {150, 250, 80}, {223, 220, 50}, {255, 163, 35},
                                       {244, 92, 23},  {184, 32, 8},   {144, 13, 0}};
  t = std::min(1.0f, std::max(0.0f, std::isfinite(t) ? t : 0.0f)) * 10.0f;
  const int i = std::min(9, static_cast<int>(t));
  const float f = t - static_cast<float>(i);
  for (int c = 0; c < 3; ++c)
    rgb[c] = static_cast<uint8_t>(std::lround(kRamp[i][c] + f * (float(kRamp[i + 1][c]) - float(kRamp[i][c]))));
}

// Colours `disp` (row-major width x height) with turbo between its 1st and
// 99th percentile of finite positive values (near = warm); invalid pixels
// (<= 0 or not finite) are black. When `left` has the same size it is put
// on the left of the picture.
inline Image colorize_disparity(const std::vector<float>& disp, int width, int height, const Image* left = nullptr) {
  ESM_REQUIRE(width > 0 && height > 0 && disp.size() == std::size_t(width) * std::size_t(height),
              ErrorCode::InvalidArgument, "colorize: ", disp.size(), " values for ", width, "x", height);
  std::vector<float> valid;
  valid.reserve(disp.size());
  for (float v : disp)
    if (std::isfinite(v) && v > 0) valid.push_back(v);
  float lo = 0, hi = 1;
  if (!valid.empty()) {
    const std::size_t a = valid.size() / 100, b = valid.size() - 1 - valid.size() / 100;
    std::nth_element(valid.begin(), valid.begin() + static_cast<std::ptrdiff_t>(a), valid.end());
    lo = valid[a];
    std::nth_element(valid.begin(), valid.begin() + static_cast<std::ptrdiff_t>(b), valid.end());
    hi = valid[b];
    if (hi <= lo) hi = lo + 1.0f;
  }
  const bool beside = left && left->width == width && left->height == height && !left->empty();
  Image out;
  out.width = beside ? 2 * width : width;
  out.height = height;
  out.channels = 3;
  out.pixels.assign(std::size_t(out.width) * std::size_t(height) * 3, 0);
  const int x0 = beside ? width : 0;
  for (int y = 0; y < height; ++y) {
    for (int x = 0; x < width; ++x) {
      uint8_t* px = &out.pixels[(std::size_t(y) * std::size_t(out.width) + std::size_t(x0 + x)) * 3];
      const float v = disp[std::size_t(y) * std::size_t(width) + std::size_t(x)];
      if (std::isfinite(v) && v > 0) turbo_rgb((v - lo) / (hi - lo), px);
      if (beside) {
        uint8_t* lp = &out.pixels[(std::size_t(y) * std::size_t(out.width) + std::size_t(x)) * 3];
        for (int c = 0; c < 3; ++c) lp[c] = left->at(x, y, left->channels == 1 ? 0 : c);
      }
    }
  }
  return out;
}

}  // namespace io
}  // namespace esm
