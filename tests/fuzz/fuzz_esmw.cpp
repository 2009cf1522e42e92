// libFuzzer target: the ESMW loader (esm::load_esmw_from_memory), without
// and with an expected tensor list, and with non-finite values allowed so
// that every loaded view is read end to end. Seeds: corpus/fuzz_esmw/
// (tiny files written by serialize_esmw, see make_seeds.cpp).
#include "fuzz_common.h"

#include <vector>

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  // The tensors of the seeds (make_seeds.cpp), so that the expected-list
  // checks (missing, unexpected, wrong shape) are reached too.
  static const std::vector<esm::TensorSpec> expected = {
      {"conv.weight", esm::Shape{2, 3}}, {"bn.bias", esm::Shape{3}}, {"bn.num_batches_tracked", esm::Shape{1}}};
  esm_fuzz::expect_error_or_ok([&] { esm::load_esmw_from_memory(data, size); });
  esm_fuzz::expect_error_or_ok([&] {
    const esm::WeightFile wf = esm::load_esmw_from_memory(data, size, &expected);
    for (const esm::TensorSpec& s : expected) esm_fuzz::sink(esm_fuzz::touch(wf.get(s.name)));
  });
  esm_fuzz::expect_error_or_ok([&] {
    esm::LoadOptions allow;
    allow.reject_nonfinite = false;
    const esm::WeightFile wf = esm::load_esmw_from_memory(data, size, nullptr, allow);
    double s = 0.0;
    for (const auto& kv : wf.tensors()) {
      s += esm_fuzz::touch(kv.second);
      if (kv.second.dtype() != esm::DType::I64) s += esm_fuzz::touch(wf.get_float(kv.first));
    }
    esm_fuzz::sink(s + double(wf.config().max_disp));
  });
  return 0;
}
