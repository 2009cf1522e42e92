// esm CUDA backend: disparity regression bodies, one pixel per call.
//
// regression_weighted: y = sum_d cost[d] * d (double sum, as the CPU reference).
// regression_topk: the k best costs in torch.sort(descending=True) CPU order,
//   p = softmax over them, y = sum_j idx_j p_j (ops/regression.h).
//   Fast path: one pass keeps the best min(k+1, D) items. The chosen set of
//   k indices is unique unless the k-th and (k+1)-th costs tie (compare
//   equal, or are both NaN), and for k <= 2 the result does not depend on
//   the order inside the set (two-term sums commute exactly). Otherwise
//   (a tie at the boundary; or, for k > 2, any tie among the best k+1)
//   every cost is sorted by sort_desc_torch below, a step-by-step port of
//   the libstdc++ introsort that torch.sort runs on CPU (median-of-three
//   partitions, heapsort fallback at depth 2*floor(log2 D), final insertion
//   sort with threshold 16), so ties resolve exactly as in the reference.
//   Ranges are kept on an explicit stack instead of recursion; sorting
//   disjoint ranges is independent, so the order they are visited in does
//   not change the result.
#pragma once

#include "common.cuh"

namespace esm {
namespace cuda {
namespace dev {

struct RegressionDesc {
  int n = 1, d = 1;
  int64_t hw = 1;
  int k = 2;
};

constexpr int kTopkMaxFastK = 8;  // k up to this uses the one-pass fast path
constexpr int kTopkMaxK = 16;     // k limit of the device path
constexpr int kTopkMaxD = 65536;  // D limit (the sort's explicit stack)

struct SortItem {
  float v;
  int i;
};

ESM_HD bool sort_before(const SortItem& a, const SortItem& b) {
  return (isnan_f(a.v) && !isnan_f(b.v)) || a.v > b.v;
}
ESM_HD bool sort_equiv(const SortItem& a, const SortItem& b) { return !sort_before(a, b) && !sort_before(b, a); }
ESM_HD void sort_swap(SortItem* a, int i, int j) {
  const SortItem t = a[i];
  a[i] = a[j];
  a[j] = t;
}

ESM_HD void sort_unguarded_insert(SortItem* a, int last) {
  const SortItem val = a[last];
  int next = last - 1;
  while (sort_before(val, a[next])) {
    a[last] = a[next];
    last = next;
    --next;
  }
  a[last] = val;
}

ESM_HD void sort_insertion(SortItem* a, int first, int last) {
  if (first == last) return;
  for (int i = first + 1; i < last; ++i) {
    if (sort_before(a[i], a[first])) {
      const SortItem val = a[i];
      for (int j = i; j > first; --j) a[j] = a[j - 1];
      a[first] = val;
    } else {
      sort_unguarded_insert(a, i);
    }
  }
}

ESM_HD void sort_median_to_first(SortItem* a, int result, int x, int y, int z) {
  if (sort_before(a[x], a[y])) {
    if (sort_before(a[y], a[z])) sort_swap(a, result, y);
    else if (sort_before(a[x], a[z])) sort_swap(a, result, z);
    else sort_swap(a, result, x);
  } else if (sort_before(a[x], a[z])) {
    sort_swap(a, result, x);
  } else if (sort_before(a[y], a[z])) {
    sort_swap(a, result, z);
  } else {
    sort_swap(a, result, y);
  }
}

ESM_HD int sort_partition(SortItem* a, int first, int last, int pivot) {
  for (;;) {
    while (sort_before(a[first], a[pivot])) ++first;
    --last;
    while (sort_before(a[pivot], a[last])) --last;
    if (!(first < last)) return first;
    sort_swap(a, first, last);
    ++first;
  }
}

ESM_HD void sort_adjust_heap(SortItem* a, int base, int hole, int len, SortItem val) {
  const int top = hole;
  int child = hole;
  while (child < (len - 1) / 2) {
    child = 2 * (child + 1);
    if (sort_before(a[base + child], a[base + child - 1])) --child;
    a[base + hole] = a[base + child];
    hole = child;
  }
  if ((len & 1) == 0 && child == (len - 2) / 2) {
    child = 2 * (child + 1);
    a[base + hole] = a[base + child - 1];
    hole = child - 1;
  }
  int parent = (hole - 1) / 2;
  while (hole > top && sort_before(a[base + parent], val)) {
    a[base + hole] = a[base + parent];
    hole = parent;
    parent = (hole - 1) / 2;
  }
  a[base + hole] = val;
}

ESM_HD void sort_heap_all(SortItem* a, int first, int last) {
  const int len = last - first;
  if (len >= 2) {
    for (int parent = (len - 2) / 2;; --parent) {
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

// torch.sort(descending=True) on CPU, for a[0 .. n).
ESM_HD void sort_desc_torch(SortItem* a, int n) {
  if (n <= 0) return;
  int depth0 = 0;
  for (int m = n; m > 1; m >>= 1) ++depth0;
  depth0 *= 2;
  // Each range on the stack is (first, last, depth); a range's left part
  // stays in the loop, its right part is pushed with a smaller depth, so at
  // most depth0 + 1 <= 33 entries are live for n <= kTopkMaxD.
  int sf[40], sl[40], sd[40];
  int top = 0;
  sf[0] = 0, sl[0] = n, sd[0] = depth0;
  top = 1;
  while (top > 0) {
    --top;
    const int first = sf[top];
    int last = sl[top], depth = sd[top];
    while (last - first > 16) {
      if (depth == 0) {
        sort_heap_all(a, first, last);
        break;
      }
      --depth;
      const int mid = first + (last - first) / 2;
      sort_median_to_first(a, first, first + 1, mid, last - 1);
      const int cut = sort_partition(a, first + 1, last, first);
      sf[top] = cut, sl[top] = last, sd[top] = depth;
      ++top;
      last = cut;
    }
  }
  if (n > 16) {
    sort_insertion(a, 0, 16);
    for (int i = 16; i < n; ++i) sort_unguarded_insert(a, i);
  } else {
    sort_insertion(a, 0, n);
  }
}

template <typename T>
ESM_HD void regression_weighted_body(const T* cost, float* y, const RegressionDesc& d, int64_t pix) {
  const int64_t n = pix / d.hw, i = pix % d.hw;
  const T* c = cost + n * d.d * d.hw + i;
  double s = 0.0;
  for (int k = 0; k < d.d; ++k) {
    const float prod = ld(c, int64_t(k) * d.hw) * static_cast<float>(k);
    s += prod;
  }
  y[pix] = static_cast<float>(s);
}

// softmax-weighted index sum over the first k sorted items, in the
// reference's operation order (max as std::max, then sums in item order).
ESM_HD float topk_combine(const SortItem* a, int k) {
  float m = a[0].v;
  for (int j = 1; j < k; ++j) m = (m < a[j].v) ? a[j].v : m;
  float e[kTopkMaxK];
  float sum = 0.0f;
  for (int j = 0; j < k; ++j) {
    e[j] = exp_f(a[j].v - m);
    sum += e[j];
  }
  float acc = 0.0f;
  for (int j = 0; j < k; ++j) acc += static_cast<float>(a[j].i) * (e[j] / sum);
  return acc;
}

// The k items regression_topk uses for pixel pix, in an order whose
// combination equals the reference's.
// `scratch` holds D items per pixel ([N*H*W, D]), used only for the full sort.
template <typename T>
ESM_HD void topk_select(const T* cost, const RegressionDesc& d, int64_t pix, SortItem* out, SortItem* scratch) {
  const int64_t n = pix / d.hw, i = pix % d.hw;
  const T* c = cost + n * d.d * d.hw + i;
  const int k = d.k;
  bool need_sort = k > kTopkMaxFastK;
  if (!need_sort) {
    SortItem best[kTopkMaxFastK + 1];
    const int cap = min_of(k + 1, d.d);
    int cnt = 0;
    for (int j = 0; j < d.d; ++j) {
      const SortItem it = {ld(c, int64_t(j) * d.hw), j};
      if (cnt == cap && !sort_before(it, best[cnt - 1])) continue;
      int pos = cnt < cap ? cnt++ : cap - 1;
      while (pos > 0 && sort_before(it, best[pos - 1])) {
        best[pos] = best[pos - 1];
        --pos;
      }
      best[pos] = it;
    }
    if (cap > k && sort_equiv(best[k - 1], best[k])) need_sort = true;
    if (k > 2)
      for (int j = 0; j + 1 < cap; ++j)
        if (sort_equiv(best[j], best[j + 1])) need_sort = true;
    if (!need_sort) {
      for (int j = 0; j < k; ++j) out[j] = best[j];
      return;
    }
  }
  SortItem* a = scratch + pix * d.d;
  for (int j = 0; j < d.d; ++j) a[j] = {ld(c, int64_t(j) * d.hw), j};
  sort_desc_torch(a, d.d);
  for (int j = 0; j < k; ++j) out[j] = a[j];
}

template <typename T>
ESM_HD void regression_topk_body(const T* cost, float* y, SortItem* scratch, const RegressionDesc& d, int64_t pix) {
  SortItem top[kTopkMaxK];
  topk_select(cost, d, pix, top, scratch);
  y[pix] = topk_combine(top, d.k);
}

}  // namespace dev
}  // namespace cuda
}  // namespace esm
