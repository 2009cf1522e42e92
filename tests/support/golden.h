// Test support: golden tensors written by PyTorch (tools/golden/*.py) as
// .npy files, comparison with stated tolerances, guard bytes, temp paths.
#pragma once
#include <esm/esm.h>
#include <doctest/doctest.h>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <sstream>
#include <string>
#include <vector>

namespace esm_test {

inline std::string golden_path(const std::string& rel) { return std::string(ESM_GOLDEN_DIR) + "/" + rel; }
inline std::string shared_path(const std::string& rel) { return std::string(ESM_SHARED_DIR) + "/" + rel; }
inline bool file_exists(const std::string& p) { std::ifstream f(p, std::ios::binary); return f.good(); }

// Reads a little-endian C-order .npy of float32 (<f4), float64 (<f8, converted),
// int64 (<i8, converted to float) or int32 (<i4, converted) into a float32 tensor.
inline esm::Tensor load_npy(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  if (!f) throw std::runtime_error("cannot open golden file " + path);
  std::string all((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  if (all.size() < 10 || all.compare(0, 6, "\x93NUMPY") != 0) throw std::runtime_error("not an npy file: " + path);
  const int major = static_cast<unsigned char>(all[6]);
  size_t hlen, hstart;
  if (major == 1) { hlen = static_cast<unsigned char>(all[8]) | (static_cast<unsigned char>(all[9]) << 8); hstart = 10; }
  else { hlen = 0; for (int i = 0; i < 4; ++i) hlen |= size_t(static_cast<unsigned char>(all[8 + i])) << (8 * i); hstart = 12; }
  const std::string header = all.substr(hstart, hlen);
  auto descr_pos = header.find("'descr'");
  auto q1 = header.find('\'', descr_pos + 7);
  auto q2 = header.find('\'', q1 + 1);
  const std::string descr = header.substr(q1 + 1, q2 - q1 - 1);
  if (header.find("'fortran_order': False") == std::string::npos) throw std::runtime_error("fortran order npy: " + path);
  auto sp = header.find("'shape'");
  auto p1 = header.find('(', sp), p2 = header.find(')', p1);
  std::vector<int64_t> dims;
  std::stringstream ss(header.substr(p1 + 1, p2 - p1 - 1));
  std::string tok;
  while (std::getline(ss, tok, ',')) {
    if (tok.find_first_not_of(" ") == std::string::npos) continue;
    dims.push_back(std::stoll(tok));
  }
  if (dims.empty()) dims.push_back(1);
  esm::Tensor t = esm::Tensor::zeros(esm::Shape(dims));
  const char* data = all.data() + hstart + hlen;
  const int64_t n = t.numel();
  float* out = t.data<float>();
  size_t es = descr == "<f4" ? 4 : descr == "<f8" ? 8 : descr == "<i8" ? 8 : descr == "<i4" ? 4 : 0;
  if (es == 0) throw std::runtime_error("unsupported npy dtype " + descr + " in " + path);
  if (all.size() < hstart + hlen + size_t(n) * es) throw std::runtime_error("truncated npy " + path);
  for (int64_t i = 0; i < n; ++i) {
    const char* p = data + i * es;
    if (descr == "<f4") { float v; std::memcpy(&v, p, 4); out[i] = v; }
    else if (descr == "<f8") { double v; std::memcpy(&v, p, 8); out[i] = float(v); }
    else if (descr == "<i8") { int64_t v; std::memcpy(&v, p, 8); out[i] = float(v); }
    else { int32_t v; std::memcpy(&v, p, 4); out[i] = float(v); }
  }
  return t;
}

inline esm::Tensor load_golden(const std::string& rel) { return load_npy(golden_path(rel)); }

struct CompareResult {
  double max_abs = 0, max_rel = 0;
  int64_t worst = -1, bad = 0;
  bool shape_ok = true;
};

// Element i passes when |a - b| <= atol + rtol * |b| (b = expected).
inline CompareResult compare(const esm::Tensor& got, const esm::Tensor& want, double rtol, double atol) {
  CompareResult r;
  if (got.shape() != want.shape()) { r.shape_ok = false; return r; }
  esm::Tensor g = got.contiguous(), w = want.contiguous();
  const float* pg = g.data<float>();
  const float* pw = w.data<float>();
  for (int64_t i = 0; i < g.numel(); ++i) {
    const double d = std::fabs(double(pg[i]) - double(pw[i]));
    const double rel = d / std::max(1e-30, std::fabs(double(pw[i])));
    if (!(d <= atol + rtol * std::fabs(double(pw[i])))) { ++r.bad; if (r.worst < 0) r.worst = i; }
    if (std::isnan(pg[i]) != std::isnan(pw[i])) { ++r.bad; }
    if (d > r.max_abs) r.max_abs = d;
    if (rel > r.max_rel && std::fabs(double(pw[i])) > atol) r.max_rel = rel;
  }
  return r;
}

// doctest check with a message that names the case and the worst error.
#define ESM_CHECK_CLOSE(got, want, rtol, atol, what)                                                     \
  do {                                                                                                   \
    auto _r = ::esm_test::compare((got), (want), (rtol), (atol));                                        \
    INFO(what << ": got shape " << (got).shape().str() << " want " << (want).shape().str()                 \
              << ", max_abs=" << _r.max_abs << " max_rel=" << _r.max_rel << " bad=" << _r.bad               \
              << " first_bad=" << _r.worst);                                                             \
    CHECK(_r.shape_ok);                                                                                  \
    CHECK(_r.bad == 0);                                                                                  \
  } while (0)

// An output tensor with guard floats before and after it; call check() after
// the op wrote `t` to catch out-of-bounds writes.
class Guarded {
 public:
  explicit Guarded(const esm::Shape& s, int64_t guard = 64) : guard_(guard), n_(s.numel()) {
    buf_ = esm::Buffer::allocate(size_t(n_ + 2 * guard_) * sizeof(float));
    float* p = reinterpret_cast<float*>(buf_->data());
    for (int64_t i = 0; i < n_ + 2 * guard_; ++i) p[i] = kSentinel;
    t = esm::Tensor::view_of(buf_, size_t(guard_) * sizeof(float), s);
    for (int64_t i = 0; i < n_; ++i) t.data<float>()[i] = 0.0f;
  }
  bool intact() const {
    const float* p = reinterpret_cast<const float*>(buf_->data());
    for (int64_t i = 0; i < guard_; ++i)
      if (!same(p[i]) || !same(p[guard_ + n_ + i])) return false;
    return true;
  }
  esm::Tensor t;

 private:
  static constexpr float kSentinel = -12345.678f;
  static bool same(float v) { return v == kSentinel; }
  std::shared_ptr<esm::Buffer> buf_;
  int64_t guard_, n_;
};

// A fresh path under the build tree's test scratch folder.
inline std::string temp_path(const std::string& name) {
  std::string dir = std::string(ESM_BINARY_DIR) + "/test_tmp";
  std::string cmd = "mkdir -p '" + dir + "'";
  if (std::system(cmd.c_str()) != 0) throw std::runtime_error("cannot create " + dir);
  return dir + "/" + name;
}

}  // namespace esm_test
