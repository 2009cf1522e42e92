// Core: Shape, Tensor views, half conversions, Arena, errors.
#include "support/golden.h"

#include <atomic>
#include <string>

using esm::Shape;
using esm::Tensor;

TEST_CASE("shape basics and rejections") {
  Shape s{1, 3, 4, 5};
  CHECK(s.rank() == 4);
  CHECK(s.numel() == 60);
  CHECK(s.str() == "[1, 3, 4, 5]");
  CHECK(s[-1] == 5);
  CHECK_THROWS_AS(Shape({1, 2, 3, 4, 5, 6}), esm::Error);
  CHECK_THROWS_AS(Shape({-1}), esm::Error);
  CHECK_THROWS_AS(s[4], esm::Error);
  Shape huge{int64_t(1) << 40, int64_t(1) << 40};
  CHECK_THROWS_AS(huge.numel(), esm::Error);
}

TEST_CASE("tensor alignment, views and copies") {
  Tensor t = Tensor::zeros({2, 3, 4});
  CHECK(reinterpret_cast<uintptr_t>(t.data<float>()) % esm::kAlignment == 0);
  for (int64_t i = 0; i < t.numel(); ++i) t.data<float>()[i] = float(i);
  Tensor v = t.slice(2, 1, 3);
  CHECK(v.shape() == Shape({2, 3, 2}));
  CHECK_FALSE(v.is_contiguous());
  CHECK(v.at({1, 2, 0}) == doctest::Approx(1 * 12 + 2 * 4 + 1));
  v.at({0, 0, 0}) = 100.0f;  // a view writes through
  CHECK(t.at({0, 0, 1}) == 100.0f);
  Tensor c = v.contiguous();
  CHECK(c.is_contiguous());
  CHECK(c.at({1, 2, 1}) == doctest::Approx(1 * 12 + 2 * 4 + 2));
  Tensor r = t.reshape({6, 4});
  CHECK(r.data<float>() == t.data<float>());
  CHECK_THROWS_AS(v.reshape({12}), esm::Error);
  CHECK_THROWS_AS(t.slice(0, 1, 3), esm::Error);
  CHECK_THROWS_AS(t.data<double>(), esm::Error);
}

TEST_CASE("float16 and bfloat16 round trips") {
  const float vals[] = {0.0f, 1.0f, -2.5f, 65504.0f, 6.1035156e-05f, 5.9604645e-08f, 0.1f, 3.14159f};
  for (float v : vals) {
    float h = esm::half_to_float(esm::float_to_half(v));
    CHECK(h == doctest::Approx(v).epsilon(1e-3));
  }
  CHECK(std::isinf(esm::half_to_float(esm::float_to_half(1e6f))));
  CHECK(std::isnan(esm::half_to_float(esm::float_to_half(NAN))));
  CHECK(esm::float_to_half(1.0f).bits == 0x3c00);
  CHECK(esm::float_to_half(-2.0f).bits == 0xc000);
  CHECK(esm::float_to_bfloat16(1.0f).bits == 0x3f80);
  CHECK(esm::bfloat16_to_float(esm::float_to_bfloat16(3.0f)) == 3.0f);
  CHECK(std::isnan(esm::bfloat16_to_float(esm::float_to_bfloat16(NAN))));
  // round to nearest even: 1 + 2^-8 (a tie) rounds down to 1 in bf16
  CHECK(esm::bfloat16_to_float(esm::float_to_bfloat16(1.00390625f)) == 1.0f);
}

TEST_CASE("arena reuses memory in steady state") {
  esm::Arena a(1 << 16);
  for (int frame = 0; frame < 3; ++frame) {
    a.reset();
    Tensor x = a.alloc({1, 8, 16, 16});
    Tensor y = a.alloc({1, 8, 64, 64});
    CHECK(reinterpret_cast<uintptr_t>(x.data<float>()) % esm::kAlignment == 0);
    CHECK(reinterpret_cast<uintptr_t>(y.data<float>()) % esm::kAlignment == 0);
    CHECK(y.data<float>()[0] == 0.0f);
    y.data<float>()[0] = 5.0f;
  }
  CHECK(a.allocations() == 2);
  a.set_limit(1024);
  a.reset();
  CHECK_THROWS_AS(a.alloc({1, 1024}), esm::Error);
}

TEST_CASE("errors carry a code and a message") {
  try {
    esm::fail(esm::ErrorCode::Format, "field ", "magic", " is wrong");
  } catch (const esm::Error& e) {
    CHECK(e.code() == esm::ErrorCode::Format);
    CHECK(std::string(e.what()) == "field magic is wrong");
  }
}

TEST_CASE("RegionError carries the first exception out of a parallel region") {
  // An exception may not leave an OpenMP region (std::terminate): the
  // kernels that allocate inside one (conv_fast.h's per-thread chunks) run
  // their work through RegionError and rethrow after the region.
  esm::RegionError err;
  std::atomic<int> ran{0};
#if defined(_OPENMP)
#pragma omp parallel for num_threads(2) schedule(dynamic, 1)
#endif
  for (int i = 0; i < 64; ++i)
    err.run([&] {
      ran.fetch_add(1);
      if (i == 3) esm::fail(esm::ErrorCode::ResourceLimit, "out of memory (test)");
    });
  CHECK(ran.load() >= 1);  // the throwing call ran; those after it may be skipped
  CHECK(ran.load() <= 64);
  try {
    err.rethrow();
    CHECK_MESSAGE(false, "rethrow() did not throw");
  } catch (const esm::Error& e) {
    CHECK(e.code() == esm::ErrorCode::ResourceLimit);
    CHECK(std::string(e.what()) == "out of memory (test)");
  }
  esm::RegionError none;
  int calls = 0;
  none.run([&] { ++calls; });
  none.run([&] { ++calls; });
  CHECK(calls == 2);
  CHECK_NOTHROW(none.rethrow());
}

TEST_CASE("activations match their definitions") {
  Tensor x = Tensor::from_vector({5}, {-7.0f, -1.0f, 0.0f, 0.5f, 8.0f});
  Tensor y = esm::ops::activation_ref(x, esm::Activation::ReLU6);
  CHECK(y.data<float>()[0] == 0.0f);
  CHECK(y.data<float>()[4] == 6.0f);
  CHECK(esm::gelu(1.0f) == doctest::Approx(0.8413447f));
  CHECK(esm::silu(1.0f) == doctest::Approx(0.7310586f));
}
