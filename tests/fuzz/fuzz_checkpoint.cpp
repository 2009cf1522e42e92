// libFuzzer target: PyTorch checkpoints (esm::load_checkpoint_from_memory:
// zip reader, pickle interpreter, tensor rebuild) and the conversion that
// Model::load applies to them (esm::convert_checkpoint).
//
// The first byte picks a mode (byte % 3):
//   0: the rest is a checkpoint file as is;
//   1: the rest is a pickle for the interpreter alone (esm::io::unpickle);
//   2: the rest is a frame (ckpt_frame.h): a pickle and storages that are
//      zipped with correct CRCs before loading, so that mutations get past
//      the zip checksums into the pickle and the tensor rebuild.
// Seeds: corpus/fuzz_checkpoint/ (the tests/fixtures/ckpt files in all
// three forms, see make_seeds.cpp).
#include "fuzz_common.h"

#include "ckpt_frame.h"

namespace {

// Visits a bounded number of values (values may be shared: not a tree walk).
double walk(const esm::io::PyValue& v, int depth, int& budget) {
  if (--budget < 0 || depth > 80) return 0.0;
  double s = double(v.integer) + double(v.text.size()) + (v.boolean ? 1.0 : 0.0);
  if (v.kind == esm::io::PyKind::Dict) {
    for (size_t i = 0; i < v.size(); ++i) s += walk(v.key(i), depth + 1, budget) + walk(v.value(i), depth + 1, budget);
  } else {
    for (const esm::io::PyValue* x : v.items) s += walk(*x, depth + 1, budget);
  }
  if (v.tensor) s += double(v.tensor->offset) + double(v.tensor->size.size());
  return s;
}

void load(const uint8_t* data, size_t size) {
  esm_fuzz::expect_error_or_ok([&] {
    const esm::Checkpoint ck = esm::load_checkpoint_from_memory(data, size, "fuzz.ckpt");
    double s = 0.0;
    for (const esm::CheckpointTensor& t : ck.tensors) s += esm_fuzz::touch(t.tensor);
    esm_fuzz::sink(s);
    const esm::ConvertedWeights cw = esm::convert_checkpoint(ck);
    esm_fuzz::sink(double(cw.tensors.size()));
  });
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size < 1) return 0;
  const uint8_t mode = data[0] % 3;
  const uint8_t* rest = data + 1;
  const size_t n = size - 1;
  if (mode == 0) {
    load(rest, n);
  } else if (mode == 1) {
    esm_fuzz::expect_error_or_ok([&] {
      const esm::io::PickleDoc doc = esm::io::unpickle(rest, n, esm::io::PickleLimits(), "fuzz.pkl");
      int budget = 100000;
      esm_fuzz::sink(walk(doc.root(), 0, budget));
    });
  } else {
    const std::vector<uint8_t> zip = esm_fuzz::make_torch_zip(esm_fuzz::parse_frame(rest, n));
    load(zip.data(), zip.size());
  }
  return 0;
}
