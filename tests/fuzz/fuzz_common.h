// Shared by the libFuzzer targets in tests/fuzz (built by scripts/fuzz.sh).
//
// Each target feeds the bytes to one loader. An esm::Error is the expected
// outcome for hostile input and is swallowed; anything else -- a crash, a
// sanitizer report, another exception (it reaches std::terminate), a leak,
// an allocation above libFuzzer's -malloc_limit_mb, a timeout -- is a
// finding.
//
// Built with -DESM_FUZZ_STANDALONE (no libFuzzer), a target is a replay
// program instead: it runs every file named on its command line (folders:
// every file inside) once, e.g. to check a corpus or a crash file with g++.
#pragma once
#include <esm/esm.h>

#include <cstddef>
#include <cstdint>

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size);

namespace esm_fuzz {

// Runs f; esm::Error is the expected way to refuse an input.
template <typename F>
inline void expect_error_or_ok(F&& f) {
  try {
    f();
  } catch (const esm::Error&) {
  }
}

// Reads every element of a tensor (so that ASan sees each byte of a view).
inline double touch(const esm::Tensor& t) {
  if (!t.defined()) return 0.0;
  const esm::Tensor c = t.contiguous();
  double s = 0.0;
  const int64_t n = c.numel();
  switch (c.dtype()) {
    case esm::DType::F32:
      for (int64_t i = 0; i < n; ++i) s += double(c.data<float>()[i]);
      break;
    case esm::DType::F16:
      for (int64_t i = 0; i < n; ++i) s += double(esm::half_to_float(c.data<esm::Half>()[i]));
      break;
    case esm::DType::BF16:
      for (int64_t i = 0; i < n; ++i) s += double(esm::bfloat16_to_float(c.data<esm::BFloat16>()[i]));
      break;
    case esm::DType::I64:
      for (int64_t i = 0; i < n; ++i) s += double(c.data<int64_t>()[i]);
      break;
  }
  return s;
}

// Keeps a value alive so the reads above are not optimised away.
inline void sink(double v) {
  static volatile double s;
  s = s + v;
}

}  // namespace esm_fuzz

#if defined(ESM_FUZZ_STANDALONE)
#include <cstdio>
#include <dirent.h>
#include <fstream>
#include <string>
#include <sys/stat.h>
#include <vector>

namespace esm_fuzz {
inline int replay_one(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  if (!f) {
    std::fprintf(stderr, "cannot read %s\n", path.c_str());
    return 1;
  }
  std::vector<uint8_t> b((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  LLVMFuzzerTestOneInput(b.data(), b.size());
  return 0;
}
}  // namespace esm_fuzz

int main(int argc, char** argv) {
  int runs = 0, bad = 0;
  for (int i = 1; i < argc; ++i) {
    struct stat st {};
    if (stat(argv[i], &st) == 0 && S_ISDIR(st.st_mode)) {
      if (DIR* d = opendir(argv[i])) {
        while (dirent* e = readdir(d)) {
          const std::string name = e->d_name;
          if (name == "." || name == "..") continue;
          bad += esm_fuzz::replay_one(std::string(argv[i]) + "/" + name);
          ++runs;
        }
        closedir(d);
      }
    } else {
      bad += esm_fuzz::replay_one(argv[i]);
      ++runs;
    }
  }
  std::printf("%s: replayed %d inputs\n", argv[0], runs);
  return bad ? 1 : 0;
}
#endif
