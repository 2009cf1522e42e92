// esm: thin OpenMP helpers (serial when OpenMP is absent).
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/core/parallel.h directly"
#endif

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

}  // namespace esm
