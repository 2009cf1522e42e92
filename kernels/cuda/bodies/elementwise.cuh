// esm CUDA backend: element-wise bodies (broadcast add/mul, scale, dtype
// conversion, activation), one output element per call.
#pragma once

#include "common.cuh"

namespace esm {
namespace cuda {
namespace dev {

// y = a op b with NumPy broadcasting: `out` is the output shape (rank r),
// sa/sb the operands' strides in it (0 on broadcast dims).
struct BinaryDesc {
  int rank = 1;
  int64_t out[5] = {1, 1, 1, 1, 1};
  int64_t sa[5] = {0, 0, 0, 0, 0}, sb[5] = {0, 0, 0, 0, 0};
  int op = 0;  // 0 add, 1 mul
};

// Strides of a shape `s` (rank rs) broadcast into `out` (rank r >= rs), as
// ops::detail::broadcast_strides.
inline void broadcast_strides(const int64_t* s, int rs, const int64_t* out, int r, int64_t* st) {
  for (int k = 0; k < r; ++k) st[k] = 0;
  const int off = r - rs;
  int64_t acc = 1;
  for (int k = rs - 1; k >= 0; --k) {
    st[k + off] = (s[k] == 1 && out[k + off] != 1) ? 0 : acc;
    acc *= s[k];
  }
}

template <typename T>
ESM_HD void binary_body(const T* a, const T* b, T* y, const BinaryDesc& d, int64_t i) {
  int64_t r = i, oa = 0, ob = 0;
  for (int k = d.rank - 1; k >= 0; --k) {
    const int64_t c = r % d.out[k];
    r /= d.out[k];
    oa += c * d.sa[k];
    ob += c * d.sb[k];
  }
  const float u = ld(a, oa), v = ld(b, ob);
  st(y, i, d.op == 0 ? u + v : u * v);
}

template <typename T>
ESM_HD void scale_body(const T* x, T* y, float s, int64_t i) {
  st(y, i, ld(x, i) * s);
}

template <typename TI, typename TO>
ESM_HD void convert_body(const TI* x, TO* y, int64_t i) {
  st(y, i, ld(x, i));
}

template <typename T>
ESM_HD void activation_body(const T* x, T* y, int act, int64_t i) {
  st(y, i, apply_act(act, ld(x, i)));
}

}  // namespace dev
}  // namespace cuda
}  // namespace esm
