// esm ops: disparity regression from a cost volume.
//
// regression_topk (L variants; the reference's regression_topk):
//   per pixel, sort the D costs descending with torch.sort's CPU order,
//   keep the first k, p = softmax(those k costs), y = sum_j index_j * p_j.
// regression_weighted (S and M variants; disparity_regression on the raw
// cost, no softmax):  y = sum_d cost[d] * d.
//
// torch.sort tie order. torch.sort(dim, descending=True) (stable=False) on
// CPU in PyTorch 1.13 runs libstdc++'s std::sort over (value, index) pairs
// with the comparator "a before b iff (isnan(a) && !isnan(b)) || a > b".
// That is an introsort: for D <= 16 it reduces to insertion sort, which is
// stable (exact ties keep ascending index order); for D > 16 (D = 48 in the
// L variants) median-of-three quicksort partitions run first and exact ties
// come out in an order that depends on all D values (often not ascending).
// sort_descending_like_torch() below performs that same algorithm step by
// step (including the heapsort fallback at depth 2*floor(log2 D)), so ties
// are resolved exactly as the reference resolves them. A faster path only
// needs it when the k-th and (k+1)-th sorted costs are equal; otherwise the
// chosen set of k indices is unique.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/regression.h directly"
#endif

#include <algorithm>
#include <cmath>
#include <vector>

namespace esm {
namespace ops {

struct TopkRegressionParams {
  int k = 2;  // number of best disparities kept (1 <= k <= D)
};

namespace detail {

struct SortItem {
  float v;
  int64_t i;
};

// The comparator of torch's descending CPU sort: NaN first, then larger values.
inline bool sort_desc_before(const SortItem& a, const SortItem& b) {
  return (std::isnan(a.v) && !std::isnan(b.v)) || a.v > b.v;
}

inline void sort_swap(SortItem* a, int64_t i, int64_t j) {
  const SortItem t = a[i];
  a[i] = a[j];
  a[j] = t;
}

// Shifts a[last] left into the sorted run before it; a[first] <= a[last] is known
// (no lower bound check), as libstdc++'s unguarded linear insertion.
inline void sort_unguarded_insert(SortItem* a, int64_t last) {
  const SortItem val = a[last];
  int64_t next = last - 1;
  while (sort_desc_before(val, a[next])) {
    a[last] = a[next];
    last = next;
    --next;
  }
  a[last] = val;
}

inline void sort_insertion(SortItem* a, int64_t first, int64_t last) {
  if (first == last) return;
  for (int64_t i = first + 1; i < last; ++i) {
    if (sort_desc_before(a[i], a[first])) {
      const SortItem val = a[i];
      for (int64_t j = i; j > first; --j) a[j] = a[j - 1];
      a[first] = val;
    } else {
      sort_unguarded_insert(a, i);
    }
  }
}

constexpr int64_t kSortThreshold = 16;

inline void sort_final_insertion(SortItem* a, int64_t first, int64_t last) {
  if (last - first > kSortThreshold) {
    sort_insertion(a, first, first + kSortThreshold);
    for (int64_t i = first + kSortThreshold; i < last; ++i) sort_unguarded_insert(a, i);
  } else {
    sort_insertion(a, first, last);
  }
}

// Moves the median of a[x], a[y], a[z] to a[result].
inline void sort_median_to_first(SortItem* a, int64_t result, int64_t x, int64_t y, int64_t z) {
  if (sort_desc_before(a[x], a[y])) {
    if (sort_desc_before(a[y], a[z])) sort_swap(a, result, y);
    else if (sort_desc_before(a[x], a[z])) sort_swap(a, result, z);
    else sort_swap(a, result, x);
  } else if (sort_desc_before(a[x], a[z])) {
    sort_swap(a, result, x);
  } else if (sort_desc_before(a[y], a[z])) {
    sort_swap(a, result, z);
  } else {
    sort_swap(a, result, y);
  }
}

// Hoare partition of [first, last) around a[pivot] (pivot outside the range).
inline int64_t sort_partition(SortItem* a, int64_t first, int64_t last, int64_t pivot) {
  for (;;) {
    while (sort_desc_before(a[first], a[pivot])) ++first;
    --last;
    while (sort_desc_before(a[pivot], a[last])) --last;
    if (!(first < last)) return first;
    sort_swap(a, first, last);
    ++first;
  }
}

// Sift-down then sift-up of `val` from `hole` in the heap a[base .. base+len).
inline void sort_adjust_heap(SortItem* a, int64_t base, int64_t hole, int64_t len, SortItem val) {
  const int64_t top = hole;
  int64_t child = hole;
  while (child < (len - 1) / 2) {
    child = 2 * (child + 1);
    if (sort_desc_before(a[base + child], a[base + child - 1])) --child;
    a[base + hole] = a[base + child];
    hole = child;
  }
  if ((len & 1) == 0 && child == (len - 2) / 2) {
    child = 2 * (child + 1);
    a[base + hole] = a[base + child - 1];
    hole = child - 1;
  }
  int64_t parent = (hole - 1) / 2;
  while (hole > top && sort_desc_before(a[base + parent], val)) {
    a[base + hole] = a[base + parent];
    hole = parent;
    parent = (hole - 1) / 2;
  }
  a[base + hole] = val;
}

inline void sort_heap_all(SortItem* a, int64_t first, int64_t last) {
  const int64_t len = last - first;
  if (len >= 2) {
    for (int64_t parent = (len - 2) / 2;; --parent) {
      sort_adjust_heap(a, first, parent, len, a[first + parent]);
      if (parent == 0) break;
    }
  }
  while (last - first > 1) {
    --last;
    const SortItem val = a[last];
    a[last] = a[first];
    sort_adjust_heap(a, first, 0, last - first, val);
  }
}

inline void sort_introsort_loop(SortItem* a, int64_t first, int64_t last, int64_t depth) {
  while (last - first > kSortThreshold) {
    if (depth == 0) {
      sort_heap_all(a, first, last);
      return;
    }
    --depth;
    const int64_t mid = first + (last - first) / 2;
    sort_median_to_first(a, first, first + 1, mid, last - 1);
    const int64_t cut = sort_partition(a, first + 1, last, first);
    sort_introsort_loop(a, cut, last, depth);
    last = cut;
  }
}

inline int64_t floor_log2(int64_t n) {
  int64_t l = 0;
  while (n > 1) {
    n >>= 1;
    ++l;
  }
  return l;
}

// Sorts a[0 .. n) as torch.sort(descending=True) does on CPU (see the top of this file).
inline void sort_desc_like_torch(SortItem* a, int64_t n) {
  if (n <= 0) return;
  sort_introsort_loop(a, 0, n, 2 * floor_log2(n));
  sort_final_insertion(a, 0, n);
}

inline void regression_check_cost(const Shape& cost, const char* op) {
  ESM_REQUIRE(cost.rank() == 4, ErrorCode::ShapeMismatch, op, ": cost must be [N, D, H, W], got ", cost.str());
  ESM_REQUIRE(cost[1] >= 1, ErrorCode::InvalidArgument, op, ": cost must have D >= 1, got ", cost.str());
}

}  // namespace detail

// order[j] = the index (0 .. n-1) of the j-th element of torch.sort(v, descending=True)
// on CPU, for the n values v[0], v[stride], ..., v[(n-1)*stride].
inline void sort_descending_like_torch(const float* v, int64_t n, int64_t stride, int64_t* order) {
  ESM_REQUIRE(n >= 0 && (n == 0 || (v != nullptr && order != nullptr)), ErrorCode::InvalidArgument,
              "sort_descending_like_torch: bad arguments");
  std::vector<detail::SortItem> a(static_cast<std::size_t>(n));
  for (int64_t j = 0; j < n; ++j) a[static_cast<std::size_t>(j)] = {v[j * stride], j};
  detail::sort_desc_like_torch(a.data(), n);
  for (int64_t j = 0; j < n; ++j) order[j] = a[static_cast<std::size_t>(j)].i;
}

// cost [N, D, H, W] -> [N, 1, H, W].
inline Shape regression_topk_output_shape(const Shape& cost, const TopkRegressionParams& p) {
  detail::regression_check_cost(cost, "regression_topk");
  ESM_REQUIRE(p.k >= 1 && p.k <= cost[1], ErrorCode::InvalidArgument, "regression_topk: k must be in [1, D = ",
              cost[1], "], got ", p.k);
  return Shape{cost[0], 1, cost[2], cost[3]};
}

namespace detail {
// Sorts every pixel's D costs; f(n, pixel index in H*W, sorted items) consumes them.
template <typename F>
inline void topk_for_each_pixel(const Tensor& cost, F f) {
  const int64_t N = cost.dim(0), D = cost.dim(1), HW = cost.dim(2) * cost.dim(3);
  const float* pc = cost.data<float>();
  thread_local std::vector<SortItem> tl_a;  // kept between calls: no allocation in steady state
  std::vector<SortItem>& a = tl_a;
  a.resize(static_cast<std::size_t>(D));
  for (int64_t n = 0; n < N; ++n)
    for (int64_t i = 0; i < HW; ++i) {
      const float* c = pc + n * D * HW + i;
      for (int64_t d = 0; d < D; ++d) a[static_cast<std::size_t>(d)] = {c[d * HW], d};
      sort_desc_like_torch(a.data(), D);
      f(n, i, a.data());
    }
}
}  // namespace detail

// y[n, 0, h, w] = sum_{j < k} idx_j * softmax(cost[n, idx_0..idx_{k-1}, h, w])_j,
// idx_j the j-th index of torch.sort(cost[n, :, h, w], descending=True).
inline void regression_topk_ref(const Tensor& cost, Tensor& y, const TopkRegressionParams& p) {
  require_f32(cost, 4, "regression_topk", "cost");
  const Shape out = regression_topk_output_shape(cost.shape(), p);
  require_out(y, out, "regression_topk");
  const int64_t HW = out[2] * out[3];
  const int k = p.k;
  float* py = y.data<float>();
  thread_local std::vector<float> tl_e;  // kept between calls: no allocation in steady state
  std::vector<float>& e = tl_e;
  e.assign(static_cast<std::size_t>(k), 0.0f);
  detail::topk_for_each_pixel(cost, [&](int64_t n, int64_t i, const detail::SortItem* a) {
    float m = a[0].v;  // softmax: exp(v - max) / sum
    for (int j = 1; j < k; ++j) m = std::max(m, a[j].v);
    float sum = 0.0f;
    for (int j = 0; j < k; ++j) {
      e[static_cast<std::size_t>(j)] = std::exp(a[j].v - m);
      sum += e[static_cast<std::size_t>(j)];
    }
    float acc = 0.0f;
    for (int j = 0; j < k; ++j) acc += static_cast<float>(a[j].i) * (e[static_cast<std::size_t>(j)] / sum);
    py[n * HW + i] = acc;
  });
}

inline Tensor regression_topk_ref(const Tensor& cost, const TopkRegressionParams& p) {
  Tensor y = Tensor::zeros(regression_topk_output_shape(cost.shape(), p));
  regression_topk_ref(cost, y, p);
  return y;
}

// The indices regression_topk selects, as float: cost [N, D, H, W] -> [N, k, H, W]
// (= torch.sort(cost, 1, True)[1][:, :k]); for tests and for checking fast paths.
inline Tensor regression_topk_indices_ref(const Tensor& cost, const TopkRegressionParams& p) {
  require_f32(cost, 4, "regression_topk", "cost");
  const Shape one = regression_topk_output_shape(cost.shape(), p);
  Tensor y = Tensor::zeros(Shape{one[0], static_cast<int64_t>(p.k), one[2], one[3]});
  const int64_t HW = one[2] * one[3];
  float* py = y.data<float>();
  detail::topk_for_each_pixel(cost, [&](int64_t n, int64_t i, const detail::SortItem* a) {
    for (int j = 0; j < p.k; ++j) py[(n * p.k + j) * HW + i] = static_cast<float>(a[j].i);
  });
  return y;
}

// Dispatch entry point (today: the reference path).
inline void regression_topk(const Tensor& cost, Tensor& y, const TopkRegressionParams& p = {}) {
  regression_topk_ref(cost, y, p);
}

inline Tensor regression_topk(const Tensor& cost, const TopkRegressionParams& p = {}) {
  return regression_topk_ref(cost, p);
}

// cost [N, D, H, W] -> [N, 1, H, W].
inline Shape regression_weighted_output_shape(const Shape& cost) {
  detail::regression_check_cost(cost, "regression_weighted");
  return Shape{cost[0], 1, cost[2], cost[3]};
}

// y[n, 0, h, w] = sum_d cost[n, d, h, w] * d (raw cost, no softmax).
inline void regression_weighted_ref(const Tensor& cost, Tensor& y) {
  require_f32(cost, 4, "regression_weighted", "cost");
  const Shape out = regression_weighted_output_shape(cost.shape());
  require_out(y, out, "regression_weighted");
  const int64_t N = cost.dim(0), D = cost.dim(1), HW = cost.dim(2) * cost.dim(3);
  const float* pc = cost.data<float>();
  float* py = y.data<float>();
  for (int64_t n = 0; n < N; ++n)
    for (int64_t i = 0; i < HW; ++i) {
      double s = 0.0;
      for (int64_t d = 0; d < D; ++d) {
        const float prod = pc[(n * D + d) * HW + i] * static_cast<float>(d);
        s += prod;
      }
      py[n * HW + i] = static_cast<float>(s);
    }
}

inline Tensor regression_weighted_ref(const Tensor& cost) {
  Tensor y = Tensor::zeros(regression_weighted_output_shape(cost.shape()));
  regression_weighted_ref(cost, y);
  return y;
}

// Dispatch entry point (today: the reference path).
inline void regression_weighted(const Tensor& cost, Tensor& y) { regression_weighted_ref(cost, y); }

inline Tensor regression_weighted(const Tensor& cost) { return regression_weighted_ref(cost); }

}  // namespace ops
}  // namespace esm
