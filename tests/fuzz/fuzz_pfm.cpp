// libFuzzer target: the PFM reader (esm::io::read_pfm_from_memory).
// Seeds: corpus/fuzz_pfm/ (make_seeds.cpp).
#include "fuzz_common.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  esm_fuzz::expect_error_or_ok([&] {
    int w = 0, h = 0;
    const std::vector<float> v = esm::io::read_pfm_from_memory(data, size, w, h, "fuzz.pfm");
    if (v.size() != size_t(w) * size_t(h)) __builtin_trap();  // the reader's contract
    double s = 0.0;
    for (float x : v) s += double(x);
    esm_fuzz::sink(s);
  });
  return 0;
}
