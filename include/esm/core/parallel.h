// esm: thin OpenMP helpers (serial when OpenMP is absent).
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/core/parallel.h directly"
#endif

#include <atomic>
#include <exception>

#if defined(_OPENMP)
#include <omp.h>
#endif

namespace esm {

// Number of threads parallel regions use.
inline int num_threads() {
#if defined(_OPENMP)
  return omp_get_max_threads();
#else
  return 1;
#endif
}

// Whether the caller is inside an active parallel region (nested regions
// then run on one thread; the kernels do not open them).
inline bool in_parallel() {
#if defined(_OPENMP)
  return omp_in_parallel() != 0;
#else
  return false;
#endif
}

// Sets the number of threads (n <= 0: leave the OpenMP default).
inline void set_num_threads(int n) {
#if defined(_OPENMP)
  if (n > 0) omp_set_num_threads(n);
#else
  (void)n;
#endif
}

// Runs f(0) and f(1): on two threads when OpenMP gives a team of two (each
// branch's own parallel loops then run on its one thread, as nested regions
// are inactive), else one after the other. Both run to the end; then the
// exception of the first that threw, if any, is rethrown.
template <class F>
inline void parallel_pair(F&& f) {
  std::exception_ptr err[2];
  auto run = [&](int b) {
    try {
      f(b);
    } catch (...) {
      err[b] = std::current_exception();
    }
  };
#if defined(_OPENMP)
#pragma omp parallel num_threads(2)
  {
    const int nth = omp_get_num_threads();
    for (int b = omp_get_thread_num(); b < 2; b += nth) run(b);
  }
#else
  for (int b = 0; b < 2; ++b) run(b);
#endif
  for (const std::exception_ptr& e : err)
    if (e) std::rethrow_exception(e);
}

// Carries the first exception thrown on any thread of a parallel region out
// of it: an exception may not leave an OpenMP region (the process would
// terminate). Inside the region, run(f) calls f unless some f has thrown
// already; after it, rethrow() throws that first exception, if any.
class RegionError {
 public:
  template <class F>
  void run(F&& f) {
    if (failed_.load(std::memory_order_relaxed)) return;
    try {
      f();
    } catch (...) {
#if defined(_OPENMP)
#pragma omp critical(esm_region_error)
#endif
      {
        if (!err_) err_ = std::current_exception();
      }
      failed_.store(true, std::memory_order_relaxed);
    }
  }
  void rethrow() const {
    if (err_) std::rethrow_exception(err_);
  }

 private:
  std::exception_ptr err_;
  std::atomic<bool> failed_{false};
};

}  // namespace esm
