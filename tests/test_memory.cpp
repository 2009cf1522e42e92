// Memory: the lifetime-planned activation arena (core/arena.h) and
// allocation-free repeated inference (model/api.h "Buffers").
//
// - Heap allocations are counted by replacing the global operator new (every
//   form; operator delete frees with std::free). Model::infer(left, right, d)
//   at one size must make none on its second and third call (S-gwc with
//   synthetic weights at a small size, for every variant too). Not counted:
//   the OpenMP runtime's own bookkeeping (libgomp calls malloc directly).
//   Kept stages (set_keep_stages) deep-copy every stage, so they allocate by
//   design: checked only for identical outputs.
// - The arena's blocks hold the live-activation peak, planned: reserved()
//   is at least peak() (the most bytes live at once) and at most 1.25 x peak
//   plus one block (the greedy plan's slack); the peak is a fraction of the
//   bytes requested (memory is reused inside a run).
// - Results do not depend on where tensors live: every run, planned or not,
//   equals the run without an arena (every tensor a zero-filled allocation)
//   bit for bit, and so does a run with stages kept.
#include "support/images.h"
#include "support/model_golden.h"

// The replaced operator delete frees with std::free what operator new got
// from std::malloc / std::aligned_alloc: GCC cannot see that and warns.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic ignored "-Wmismatched-new-delete"
#endif

#include <atomic>
#include <cstdlib>
#include <cstring>
#include <new>
#include <thread>
#include <vector>

namespace {

std::atomic<bool> g_counting{false};
std::atomic<long> g_allocations{0};

void* counted_alloc(std::size_t n, std::size_t align) {
  if (g_counting.load(std::memory_order_relaxed)) g_allocations.fetch_add(1, std::memory_order_relaxed);
  if (n == 0) n = 1;
  if (align <= alignof(std::max_align_t)) return std::malloc(n);
  return std::aligned_alloc(align, (n + align - 1) / align * align);
}

// Counts the operator-new calls of `f()`.
template <typename F>
long allocations_of(F&& f) {
  g_allocations = 0;
  g_counting = true;
  f();
  g_counting = false;
  return g_allocations.load();
}

esm::Tensor pattern_tensor(const esm::Shape& s, uint64_t seed) {
  esm::Tensor t = esm::Tensor::zeros(s);
  float* p = t.data<float>();
  for (int64_t i = 0; i < t.numel(); ++i) p[i] = esm::model::synthetic_u(esm::model::splitmix64_at(seed, uint64_t(i)));
  return t;
}

bool bit_identical(const esm::Tensor& a, const esm::Tensor& b) {
  if (a.shape() != b.shape()) return false;
  const esm::Tensor ca = a.contiguous(), cb = b.contiguous();
  return std::memcmp(ca.data<float>(), cb.data<float>(), sizeof(float) * static_cast<std::size_t>(a.numel())) == 0;
}

}  // namespace

void* operator new(std::size_t n) {
  void* p = counted_alloc(n, 0);
  if (!p) throw std::bad_alloc();
  return p;
}
void* operator new[](std::size_t n) {
  void* p = counted_alloc(n, 0);
  if (!p) throw std::bad_alloc();
  return p;
}
void* operator new(std::size_t n, std::align_val_t a) {
  void* p = counted_alloc(n, static_cast<std::size_t>(a));
  if (!p) throw std::bad_alloc();
  return p;
}
void* operator new[](std::size_t n, std::align_val_t a) {
  void* p = counted_alloc(n, static_cast<std::size_t>(a));
  if (!p) throw std::bad_alloc();
  return p;
}
void* operator new(std::size_t n, const std::nothrow_t&) noexcept { return counted_alloc(n, 0); }
void* operator new[](std::size_t n, const std::nothrow_t&) noexcept { return counted_alloc(n, 0); }
void* operator new(std::size_t n, std::align_val_t a, const std::nothrow_t&) noexcept {
  return counted_alloc(n, static_cast<std::size_t>(a));
}
void* operator new[](std::size_t n, std::align_val_t a, const std::nothrow_t&) noexcept {
  return counted_alloc(n, static_cast<std::size_t>(a));
}
void operator delete(void* p) noexcept { std::free(p); }
void operator delete[](void* p) noexcept { std::free(p); }
void operator delete(void* p, std::size_t) noexcept { std::free(p); }
void operator delete[](void* p, std::size_t) noexcept { std::free(p); }
void operator delete(void* p, std::align_val_t) noexcept { std::free(p); }
void operator delete[](void* p, std::align_val_t) noexcept { std::free(p); }
void operator delete(void* p, std::size_t, std::align_val_t) noexcept { std::free(p); }
void operator delete[](void* p, std::size_t, std::align_val_t) noexcept { std::free(p); }

TEST_CASE("memory: the counting hook sees allocations") {
  CHECK(allocations_of([] { std::vector<int> v(100); (void)v; }) == 1);
  CHECK(allocations_of([] {}) == 0);
}

TEST_CASE("memory: repeated infer() at one size allocates nothing after the first") {
  esm::Model m = esm::Model::synthetic(esm::model_config_from_name("S-gwc"), 2024);
  const esm::Image l = esm_test::stripe_image(100, 70, 0), r = esm_test::stripe_image(100, 70, 5);  // padded to 128 x 96
  esm::Disparity d;
  m.infer(l, r, d);  // the unplanned run: the arena plans from it (and d gets its storage)
  const std::vector<float> first = d.values;
  const std::size_t arena = m.arena_bytes();
  for (int call = 2; call <= 3; ++call) {
    CAPTURE(call);
    for (float& v : d.values) v = -1.0f;
    CHECK(allocations_of([&] { m.infer(l, r, d); }) == 0);
    CHECK(d.values == first);
  }
  CHECK(m.arena_bytes() == arena);
  const esm::Disparity d1{d.width, d.height, first};
  // The value-returning infer() allocates only the result's storage.
  esm::Disparity d4;
  CHECK(allocations_of([&] { d4 = m.infer(l, r); }) == 1);
  CHECK(d4.values == d1.values);
}

namespace {
// The first infer() of `m` on (l, r) plans; the second must allocate
// nothing and give the same disparity.
void check_second_run_allocation_free(esm::Model& m, const esm::Image& l, const esm::Image& r) {
  esm::Disparity d;
  m.infer(l, r, d);
  const std::vector<float> first = d.values;
  CHECK(allocations_of([&] { m.infer(l, r, d); }) == 0);
  CHECK(d.values == first);
}
}  // namespace

TEST_CASE("memory: every variant runs allocation-free after the first run") {
  const esm::Image l = esm_test::stripe_image(64, 64, 0), r = esm_test::stripe_image(64, 64, 3);
  for (const esm_test::Variant6& v : esm_test::kVariants) {
    const std::string tag = v.tag;
    CAPTURE(tag);
    esm::Model m = esm::Model::synthetic(esm_test::config_of(v), 2024);
    check_second_run_allocation_free(m, l, r);
  }
}

// With two threads the feature branches run side by side, the right one
// on the other thread and in the Model's second arena: both stay planned.
TEST_CASE("memory: the paired feature branches run allocation-free after the first run") {
  const int threads_before = esm::num_threads();
  esm::set_num_threads(2);
  const esm::Image l = esm_test::stripe_image(100, 70, 0), r = esm_test::stripe_image(100, 70, 3);  // padded to 128 x 96
  for (const char* name : {"S-gwc", "M-nc", "L-gwc"}) {
    CAPTURE(name);
    esm::Model m = esm::Model::synthetic(esm::model_config_from_name(name), 2024);
    m.set_pair_parallel(true);
    check_second_run_allocation_free(m, l, r);
#if defined(_OPENMP)
    CHECK(m.last_run_paired());
#endif
  }
  esm::set_num_threads(threads_before);
}

// The bf16 path (AMX or AVX512-BF16 kernels) too: its per-call buffers
// (input copies, tap offsets, packed weights made on the first run) are kept.
TEST_CASE("memory: the bf16 path runs allocation-free after the first run") {
  const esm::Image l = esm_test::stripe_image(100, 70, 0), r = esm_test::stripe_image(100, 70, 3);  // padded to 128 x 96
  const bool bf16 = esm::ops::simd::best_bf16_kernel() != esm::ops::simd::Bf16Kernel::None;
  if (!bf16) MESSAGE("no AMX / AVX512-BF16 on this machine: the bf16 case runs as fp32");
  for (const char* name : {"S-gwc", "L-nc"}) {
    CAPTURE(name);
    esm::Model m = esm::Model::synthetic(esm::model_config_from_name(name), 2024);
    m.set_precision(bf16 ? esm::ops::Precision::BF16 : esm::ops::Precision::FP32);
    check_second_run_allocation_free(m, l, r);  // the automatic choice (ops::bf16_kernel_for)
    // The kernel forced, so that it runs every eligible conv (without AMX the
    // automatic choice leaves the narrow ones in float32).
    esm::Model m2 = esm::Model::synthetic(esm::model_config_from_name(name), 2024);
    m2.set_precision(bf16 ? esm::ops::Precision::BF16 : esm::ops::Precision::FP32);
    esm::ops::ScopedBf16Kernel kern(esm::ops::simd::best_bf16_kernel());
    check_second_run_allocation_free(m2, l, r);
  }
}

// The fused inverted-residual path (at model sizes only from 1.25 Mi expanded
// floats on one thread, 2 Mi on a team; called directly here, with and
// without projection).
TEST_CASE("memory: the fused block path runs allocation-free after the first call") {
  const esm::Tensor x = pattern_tensor({1, 16, 40, 70}, 5);
  const esm::Tensor wa = pattern_tensor({96, 16, 1, 1}, 6), ba = pattern_tensor({96}, 7);
  const esm::Tensor wb = pattern_tensor({96, 1, 3, 3}, 8), bb = pattern_tensor({96}, 9);
  const esm::Tensor wc = pattern_tensor({16, 96, 1, 1}, 10), bc = pattern_tensor({16}, 11);
  esm::ops::FusedIRParams p;
  p.act_expand = p.act_dw = esm::Activation::ReLU6;
  esm::Tensor z = esm::Tensor::zeros({1, 16, 40, 70}), y = esm::Tensor::zeros({1, 96, 40, 70});
  auto run = [&] {
    esm::ops::fused_inverted_residual(x, wa, &ba, wb, &bb, &wc, &bc, &x, z, p);
    esm::ops::fused_inverted_residual(x, wa, &ba, wb, &bb, nullptr, nullptr, nullptr, y, p);
  };
  run();
  const esm::Tensor z1 = z.clone(), y1 = y.clone();
  CHECK(allocations_of(run) == 0);
  CHECK(bit_identical(z, z1));
  CHECK(bit_identical(y, y1));
}

// conv_fast.h's per-thread chunks: every thread of the team reserves its
// GEMM storage for the largest chunk first (reserve_gemm_conv), whichever
// chunks the dynamic schedule then hands it. On a fresh thread (empty
// thread_local storage), a reserved call allocates nothing; unreserved, the
// same calls do (so the check can fail).
TEST_CASE("memory: reserve_gemm_conv sizes a thread's GEMM storage ahead of its calls") {
  namespace simd = esm::ops::simd;
  const int64_t M = 8, K = 16, n_big = 24 * 200 + 5, n_small = 24 * 5;  // < 2e6 MACs: on the calling thread
  std::vector<float> A(static_cast<std::size_t>(simd::packed_weights_size(M, K)), 0.5f);
  std::vector<float> X(static_cast<std::size_t>(K * n_big + 64), 0.25f), Y(static_cast<std::size_t>(M * n_big));
  auto calls_on_fresh_thread = [&](bool reserve) {
    long n = -1;
    std::thread t([&] {
      simd::GemmConv big, small;  // their phases allocate here, before counting
      simd::setup_flat_gemm(big, A.data(), M, K, X.data(), int64_t(X.size()), n_big, n_big, nullptr,
                            esm::Activation::ReLU, Y.data(), n_big, 0);
      simd::setup_flat_gemm(small, A.data(), M, K, X.data(), int64_t(X.size()), n_big, n_small, nullptr,
                            esm::Activation::ReLU, Y.data(), n_big, 0);
      if (reserve) simd::reserve_gemm_conv(big);
      n = allocations_of([&] {
        simd::run_gemm_conv(small);
        simd::run_gemm_conv(big);
      });
    });
    t.join();
    return n;
  };
  CHECK(calls_on_fresh_thread(false) > 0);
  CHECK(calls_on_fresh_thread(true) == 0);
}

// The same path through a conv: a 2-d conv with at least two 1 MiB chunks
// per thread on a team of two (the model reaches it only at sizes larger
// than this file's).
TEST_CASE("memory: a team's per-thread conv chunks run allocation-free after the first call") {
  const esm::Tensor x = pattern_tensor({1, 16, 300, 257}, 21);
  const esm::Tensor w = pattern_tensor({24, 16, 3, 3}, 22), b = pattern_tensor({24}, 23);
  const esm::Tensor w1 = pattern_tensor({1, 16, 3, 3}, 24), b1 = pattern_tensor({1}, 25);
  esm::ops::detail::ConvGeom g;
  g.n = 1, g.cin = 16, g.cout = 24;
  g.in[1] = 300, g.in[2] = 257, g.out[1] = 300, g.out[2] = 257;
  g.k[1] = g.k[2] = 3, g.pad[1] = g.pad[2] = 1;
  esm::ops::detail::ConvGeom g1 = g;
  g1.cout = 1;
  esm::Tensor y = esm::Tensor::zeros({1, 24, 300, 257}), y1 = esm::Tensor::zeros({1, 1, 300, 257});
  long first = -1, later = -1;
  esm::Tensor again, again1;
  std::thread t([&] {  // a fresh thread, with a fresh team of two
    esm::set_num_threads(2);
    auto run = [&] {
      esm::ops::simd::conv_forward_gemm(x.data<float>(), w.data<float>(), b.data<float>(), y.data<float>(), g,
                                        esm::Activation::GELU);
      esm::ops::simd::conv_forward_gemm(x.data<float>(), w1.data<float>(), b1.data<float>(), y1.data<float>(), g1,
                                        esm::Activation::None);
    };
    first = allocations_of(run);
    again = y.clone(), again1 = y1.clone();
    later = allocations_of([&] {
      for (int i = 0; i < 4; ++i) run();
    });
  });
  t.join();
#if defined(_OPENMP)
  CHECK(first > 0);  // the fresh threads size their storage on the first call
#endif
  CHECK(later == 0);
  CHECK(bit_identical(y, again));
  CHECK(bit_identical(y1, again1));
}

// The Winograd path: every thread of a team of two sizes its scratch before
// taking tasks, so that later calls allocate on no thread.
TEST_CASE("memory: the Winograd conv runs allocation-free after the first call") {
  for (const bool three_d : {false, true}) {
    CAPTURE(three_d);
    // 2-d: x [1, 16, 90, 100], w [24, 16, 3, 3]; 3-d: x [1, 16, 5, 40, 50], w [24, 16, 3, 3, 3]
    const int64_t D = three_d ? 5 : 1, H = three_d ? 40 : 90, W = three_d ? 50 : 100;
    const esm::Tensor x = three_d ? pattern_tensor({1, 16, D, H, W}, 31) : pattern_tensor({1, 16, H, W}, 31);
    const esm::Tensor w = three_d ? pattern_tensor({24, 16, 3, 3, 3}, 32) : pattern_tensor({24, 16, 3, 3}, 32);
    const esm::Tensor b = pattern_tensor({24}, 33);
    esm::ops::detail::ConvGeom g;
    g.n = 1, g.cin = 16, g.cout = 24;
    g.in[0] = g.out[0] = D, g.in[1] = g.out[1] = H, g.in[2] = g.out[2] = W;
    g.k[1] = g.k[2] = 3, g.pad[1] = g.pad[2] = 1;
    if (three_d) g.k[0] = 3, g.pad[0] = 1;
    esm::Tensor y = three_d ? esm::Tensor::zeros({1, 24, D, H, W}) : esm::Tensor::zeros({1, 24, H, W});
    long first = -1, later = -1;
    esm::Tensor again;
    std::thread t([&] {  // a fresh thread, with a fresh team of two
      esm::set_num_threads(2);
      auto run = [&] {
        esm::ops::simd::conv_winograd(x.data<float>(), w.data<float>(), b.data<float>(), y.data<float>(), g,
                                      esm::Activation::GELU);
      };
      first = allocations_of(run);
      again = y.clone();
      later = allocations_of([&] {
        for (int i = 0; i < 4; ++i) run();
      });
    });
    t.join();
    CHECK(first > 0);  // the fresh thread sizes its storage on the first call
    CHECK(later == 0);
    CHECK(bit_identical(y, again));
  }
}

// The fused 3x3 + 1x1 pair (simd::WinogradPointwise): the same, for the
// 1x1 conv's per-thread buffer and its GEMM's storage, with an odd number
// of rows (a last tile row of one row, whose GEMM run is planned apart).
TEST_CASE("memory: the fused 3x3 + 1x1 pair runs allocation-free after the first call") {
  const int64_t H = 91, W = 100;
  const esm::Tensor x = pattern_tensor({1, 16, H, W}, 41), w = pattern_tensor({24, 16, 3, 3}, 42);
  const esm::Tensor b = pattern_tensor({24}, 43), w2 = pattern_tensor({20, 24, 1, 1}, 44), b2 = pattern_tensor({20}, 45);
  esm::ops::detail::ConvGeom g;
  g.n = 1, g.cin = 16, g.cout = 24;
  g.in[1] = g.out[1] = H, g.in[2] = g.out[2] = W;
  g.k[1] = g.k[2] = 3, g.pad[1] = g.pad[2] = 1;
  esm::Tensor z = esm::Tensor::zeros({1, 20, H + 2, W + 2});
  esm::ops::simd::WinogradPointwise post;
  post.w = w2.data<float>(), post.bias = b2.data<float>(), post.act = esm::Activation::GELU;
  post.cout = 20, post.pad = 1, post.z = z.data<float>();
  long first = -1, later = -1;
  esm::Tensor again;
  std::thread t([&] {  // a fresh thread, with a fresh team of two
    esm::set_num_threads(2);
    auto run = [&] {
      esm::ops::simd::conv_winograd(x.data<float>(), w.data<float>(), b.data<float>(), nullptr, g,
                                    esm::Activation::GELU, &post);
    };
    first = allocations_of(run);
    again = z.clone();
    later = allocations_of([&] {
      for (int i = 0; i < 4; ++i) run();
    });
  });
  t.join();
  CHECK(first > 0);
  CHECK(later == 0);
  CHECK(bit_identical(z, again));
}

// The 1x1 conv of a concatenation on its parts (ops/conv_cat.h): its row
// table and GEMM storage are kept per thread, on one thread (the copied
// path: planes of 4 KiB multiples) and on a fresh team of two.
TEST_CASE("memory: the 1x1 conv of a concatenation runs allocation-free after the first call") {
  for (const int threads : {1, 2}) {
    CAPTURE(threads);
    const int64_t H = 64, W = 96;
    const esm::Tensor parts[3] = {pattern_tensor({1, 16, H, W}, 51), pattern_tensor({1, 8, H, W}, 52),
                                  pattern_tensor({1, 24, H, W}, 53)};
    const esm::Tensor w = pattern_tensor({20, 48, 1, 1}, 54), b = pattern_tensor({20}, 55);
    esm::Tensor y = esm::Tensor::zeros({1, 20, H, W});
    esm::ops::ConvOfCatParams p;
    p.act = esm::Activation::GELU;
    long first = -1, later = -1;
    esm::Tensor again;
    std::thread t([&] {  // a fresh thread (with a fresh team)
      esm::set_num_threads(threads);
      auto run = [&] { esm::ops::conv1x1_of_cat(parts, 3, w, &b, y, p); };
      first = allocations_of(run);
      again = y.clone();
      later = allocations_of([&] {
        for (int i = 0; i < 4; ++i) run();
      });
    });
    t.join();
    CHECK(first > 0);
    CHECK(later == 0);
    CHECK(bit_identical(y, again));
  }
}

TEST_CASE("memory: the model's arena holds the planned live peak, not the sum of activations") {
  const esm::Tensor left = pattern_tensor({1, 3, 128, 192}, 1), right = pattern_tensor({1, 3, 128, 192}, 2);
  for (const esm_test::Variant6& v : esm_test::kVariants) {
    const std::string tag = v.tag;
    CAPTURE(tag);
    const esm::ModelConfig cfg = esm_test::config_of(v);
    std::vector<std::pair<std::string, std::vector<int64_t>>> specs;
    for (const esm::TensorSpec& s : esm::model::model_param_specs(cfg)) specs.emplace_back(s.name, s.shape.to_vector());
    const esm::model::WeightStore ws(esm::model::synthetic_weights(specs, 2024));
    const esm::model::EsmStereoNet net(ws, cfg);
    const esm::Tensor want = net.forward(left, right, esm::model::RunContext());  // no arena
    esm::Arena arena;
    esm::model::RunContext ctx;
    ctx.arena = &arena;
    std::size_t reserved = 0, unplanned = 0, buffers = 0;
    for (int pass = 0; pass < 3; ++pass) {
      arena.reset();
      const esm::Tensor got = net.forward(left, right, ctx);
      CHECK(bit_identical(got, want));
      arena.plan();
      const std::size_t requested = arena.requested();
      INFO("pass ", pass, ": peak ", arena.peak(), " reserved ", arena.reserved(), " requested ", requested);
      CHECK(arena.peak() <= arena.reserved());
      CHECK(static_cast<double>(arena.reserved()) <= 1.25 * static_cast<double>(arena.peak()) + double(1 << 20));
      CHECK(static_cast<double>(arena.peak()) <= 0.5 * static_cast<double>(requested));
      if (pass == 0) {
        reserved = arena.reserved(), unplanned = arena.unplanned_allocations(), buffers = arena.region_buffers_created();
      } else {  // planned runs: nothing new
        CHECK(arena.reserved() == reserved);
        CHECK(arena.unplanned_allocations() == unplanned);
        CHECK(arena.region_buffers_created() == buffers);
      }
    }
  }
}

TEST_CASE("memory: kept stages do not change the result") {
  esm::Model m = esm::Model::synthetic(esm::model_config_from_name("S-gwc"), 2024);
  const esm::Tensor left = pattern_tensor({1, 3, 128, 128}, 3), right = pattern_tensor({1, 3, 128, 128}, 4);
  const esm::Tensor plain = m.infer_tensor(left, right);
  m.set_keep_stages(true);
  const esm::Tensor kept = m.infer_tensor(left, right);
  CHECK(bit_identical(plain, kept));
  CHECK(m.stages().count("volume") == 1);  // the raw volume, built only to be recorded
  CHECK(m.stages().count("volume_stem") == 1);
  m.set_keep_stages(false);
  CHECK(bit_identical(m.infer_tensor(left, right), plain));
}

TEST_CASE("arena: planned places, reuse inside a run, and a fallback when a tensor lives longer") {
  using esm::Tensor;
  esm::Arena a(1024);  // requests of 4 KB: separate allocations while unplanned
  auto fill = [](Tensor& t, float v) {
    for (int64_t i = 0; i < t.numel(); ++i) t.data<float>()[i] = v;
  };
  auto all = [](const Tensor& t, float v) {
    for (int64_t i = 0; i < t.numel(); ++i)
      if (t.data<float>()[i] != v) return false;
    return true;
  };
  // x dies before z is requested, y lives through: 2 regions live at most.
  auto run = [&](bool keep_x) {
    a.reset();
    Tensor x = a.alloc_uninit({1024});
    fill(x, 1.0f);
    Tensor y = a.alloc_uninit({1024});
    fill(y, 2.0f);
    Tensor kept = keep_x ? x : Tensor();
    x = Tensor();
    Tensor z = a.alloc_uninit({1024});
    fill(z, 3.0f);
    CHECK(all(y, 2.0f));
    if (keep_x) CHECK(all(kept, 1.0f));  // not overwritten by z
    a.plan();
  };
  run(false);
  CHECK(a.peak() == 8192);
  CHECK(a.reserved() == 8192);  // x and z share a place
  const std::size_t blocks = a.allocations();
  for (int i = 0; i < 2; ++i) {
    run(false);
    CHECK(a.allocations() == blocks);
    CHECK(a.reserved() == 8192);
  }
  run(true);  // x outlives its plan: z falls back to its own memory, then the arena plans again
  CHECK(a.reserved() == 8192 + 4096);  // the old block and one new for what does not fit
  CHECK(a.allocations() == blocks + 1);
  run(true);  // now planned
  CHECK(a.allocations() == blocks + 1);
}
