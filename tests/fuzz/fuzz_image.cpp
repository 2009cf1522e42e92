// libFuzzer target: the image decode path (esm::io::load_image_from_memory
// and load_image16_from_memory, i.e. stb_image behind esm's checks).
//
// The first byte picks a mode: even = the rest as is; odd = the rest with
// every complete PNG chunk CRC repaired first, so that mutations inside PNG
// chunks reach the decoder instead of stopping at esm's CRC check.
// A 256 kpx limit keeps each run fast (the limit itself is tested in
// test_hostile.cpp). Seeds: corpus/fuzz_image/ (make_seeds.cpp).
#include "fuzz_common.h"

#include <vector>

namespace {

void repair_png_crcs(std::vector<uint8_t>& b) {
  static const uint8_t sig[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1a, '\n'};
  if (b.size() < 8 || std::memcmp(b.data(), sig, 8) != 0) return;
  size_t pos = 8;
  while (b.size() - pos >= 12) {
    const uint32_t len = uint32_t(b[pos]) << 24 | uint32_t(b[pos + 1]) << 16 | uint32_t(b[pos + 2]) << 8 | b[pos + 3];
    if (len > b.size() - pos - 12) return;
    const uint32_t crc = esm::crc32(b.data() + pos + 4, size_t(len) + 4);
    for (int k = 0; k < 4; ++k) b[pos + 8 + len + size_t(k)] = uint8_t(crc >> (24 - 8 * k));
    pos += size_t(len) + 12;
  }
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size < 1) return 0;
  std::vector<uint8_t> b(data + 1, data + size);
  if (data[0] & 1) repair_png_crcs(b);
  esm::io::ImageLimits lim;
  lim.max_pixels = int64_t(1) << 18;
  esm_fuzz::expect_error_or_ok([&] {
    const esm::Image img = esm::io::load_image_from_memory(b.data(), b.size(), "fuzz", lim);
    if (img.channels != 1 && img.channels != 3) __builtin_trap();
    if (img.pixels.size() != size_t(img.width) * size_t(img.height) * size_t(img.channels)) __builtin_trap();
    double s = 0.0;
    for (uint8_t p : img.pixels) s += p;
    esm_fuzz::sink(s);
  });
  esm_fuzz::expect_error_or_ok([&] {
    int w = 0, h = 0;
    const std::vector<uint16_t> v = esm::io::load_image16_from_memory(b.data(), b.size(), w, h, "fuzz16", lim);
    if (v.size() != size_t(w) * size_t(h)) __builtin_trap();
    double s = 0.0;
    for (uint16_t p : v) s += p;
    esm_fuzz::sink(s);
  });
  return 0;
}
