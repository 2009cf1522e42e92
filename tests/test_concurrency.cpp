// Threads (the rule is documented at the top of include/esm/model/api.h):
//   * two Models in two threads at once give exactly what they give when run
//     one after the other;
//   * one Model called from two threads at once is safe: infer* serialise on
//     a mutex inside the Model, so every call returns what the same call
//     returns alone.
// Small inputs (64x64) and the S-gwc variant with synthetic weights keep it
// quick; it also runs under ThreadSanitizer (scripts/sanitize.sh --tsan).
#include "support/golden.h"

#include <atomic>
#include <thread>
#include <vector>

using esm::Image;
using esm::Model;

namespace {

Image pattern(int w, int h, int seed) {
  Image img;
  img.width = w;
  img.height = h;
  img.channels = 3;
  img.pixels.resize(size_t(w) * size_t(h) * 3);
  for (int y = 0; y < h; ++y)
    for (int x = 0; x < w; ++x)
      for (int c = 0; c < 3; ++c)
        img.pixels[(size_t(y) * size_t(w) + size_t(x)) * 3 + size_t(c)] =
            uint8_t((x * (7 + seed) + y * 13 + c * 50 + seed * 31) % 256);
  return img;
}

// The right view: the left one shifted by `d` pixels (a plausible stereo pair).
Image shifted(const Image& l, int d) {
  Image r = l;
  for (int y = 0; y < l.height; ++y)
    for (int x = 0; x < l.width; ++x)
      for (int c = 0; c < 3; ++c)
        r.pixels[(size_t(y) * size_t(l.width) + size_t(x)) * 3 + size_t(c)] =
            l.pixels[(size_t(y) * size_t(l.width) + size_t(std::min(l.width - 1, x + d))) * 3 + size_t(c)];
  return r;
}

struct Pair {
  Image left, right;
};

std::vector<Pair> pairs(int n) {
  std::vector<Pair> v;
  for (int i = 0; i < n; ++i) {
    Image l = pattern(64, 64, i);
    v.push_back({l, shifted(l, 2 + i)});
  }
  return v;
}

const esm::ModelConfig kCfg = esm::model_config_from_name("S-gwc");
constexpr int kRounds = 3;

// Spins until `n` threads have arrived, so that their calls overlap.
void arrive_and_wait(std::atomic<int>& count, int n) {
  count.fetch_add(1);
  while (count.load() < n) std::this_thread::yield();
}

}  // namespace

TEST_CASE("concurrency: two Models in two threads give the sequential results") {
  Model a = Model::synthetic(kCfg, 2024), b = Model::synthetic(kCfg, 7);
  const std::vector<Pair> in = pairs(2);
  // sequential reference: each model on its own pair
  const std::vector<float> want_a = a.infer(in[0].left, in[0].right).values;
  const std::vector<float> want_b = b.infer(in[1].left, in[1].right).values;
  REQUIRE(want_a != want_b);

  std::vector<std::vector<float>> got_a(kRounds), got_b(kRounds);
  std::atomic<int> ready{0};
  std::atomic<int> errors{0};
  auto work = [&](Model& m, const Pair& p, std::vector<std::vector<float>>& out) {
    arrive_and_wait(ready, 2);
    try {
      for (int r = 0; r < kRounds; ++r) out[size_t(r)] = m.infer(p.left, p.right).values;
    } catch (...) {
      errors.fetch_add(1);
    }
  };
  std::thread ta(work, std::ref(a), std::cref(in[0]), std::ref(got_a));
  std::thread tb(work, std::ref(b), std::cref(in[1]), std::ref(got_b));
  ta.join();
  tb.join();
  REQUIRE(errors.load() == 0);
  for (int r = 0; r < kRounds; ++r) {
    CAPTURE(r);
    CHECK(got_a[size_t(r)] == want_a);  // bit for bit
    CHECK(got_b[size_t(r)] == want_b);
  }
}

TEST_CASE("concurrency: one Model called from two threads at once is serialised, results unchanged") {
  Model m = Model::synthetic(kCfg, 2024);
  const std::vector<Pair> in = pairs(2);
  const std::vector<float> want0 = m.infer(in[0].left, in[0].right).values;
  const std::vector<float> want1 = m.infer(in[1].left, in[1].right).values;
  REQUIRE(want0 != want1);
  // infer_tensor on a padded tensor, sequential reference
  const esm::Tensor lt = esm::Tensor::full({1, 3, 64, 64}, 0.25f), rt = esm::Tensor::full({1, 3, 64, 64}, -0.5f);
  const esm::Tensor want_t = m.infer_tensor(lt, rt);

  std::vector<std::vector<float>> got0(kRounds), got1(kRounds);
  std::vector<esm::Tensor> got_t(kRounds);
  std::atomic<int> ready{0};
  std::atomic<int> errors{0};
  std::thread t0([&] {
    arrive_and_wait(ready, 3);
    try {
      for (int r = 0; r < kRounds; ++r) got0[size_t(r)] = m.infer(in[0].left, in[0].right).values;
    } catch (...) {
      errors.fetch_add(1);
    }
  });
  std::thread t1([&] {
    arrive_and_wait(ready, 3);
    try {
      for (int r = 0; r < kRounds; ++r) got1[size_t(r)] = m.infer(in[1].left, in[1].right).values;
    } catch (...) {
      errors.fetch_add(1);
    }
  });
  std::thread t2([&] {
    arrive_and_wait(ready, 3);
    try {
      for (int r = 0; r < kRounds; ++r) got_t[size_t(r)] = m.infer_tensor(lt, rt);
    } catch (...) {
      errors.fetch_add(1);
    }
  });
  t0.join();
  t1.join();
  t2.join();
  REQUIRE(errors.load() == 0);
  for (int r = 0; r < kRounds; ++r) {
    CAPTURE(r);
    CHECK(got0[size_t(r)] == want0);
    CHECK(got1[size_t(r)] == want1);
    ESM_CHECK_CLOSE(got_t[size_t(r)], want_t, 0.0, 0.0, "infer_tensor from a third thread");
  }
}
