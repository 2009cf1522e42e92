// Deterministic synthetic stereo images for tests that compare paths with
// each other (not with golden data): diagonal colour stripes, the right
// image the left one moved by `shift` pixels.
#pragma once

#include <esm/esm.h>

#include <cstdint>

namespace esm_test {

// An RGB image of w x h pixels: pixel (x, y), channel c = ((x + shift) * 7 + y * 13 + c * 50) mod 256.
inline esm::Image stripe_image(int w, int h, int shift) {
  esm::Image im;
  im.width = w, im.height = h, im.channels = 3;
  im.pixels.reserve(static_cast<std::size_t>(w) * static_cast<std::size_t>(h) * 3);
  for (int y = 0; y < h; ++y)
    for (int x = 0; x < w; ++x)
      for (int c = 0; c < 3; ++c) im.pixels.push_back(static_cast<uint8_t>(((x + shift) * 7 + y * 13 + c * 50) % 256));
  return im;
}

}  // namespace esm_test
