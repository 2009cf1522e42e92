// esm ops: element-wise add / multiply with NumPy/PyTorch broadcasting,
// in-place add, and multiplication by a scalar.
//
// Broadcasting: shapes are aligned on the right (a lower-rank operand gets
// leading 1s); in every dim the sizes must be equal or one of them 1. The
// S variant multiplies the volume [N, C, D, H, W] by att [N, C, 1, H, W];
// residual adds and the "interpolate(...) + x" of the upsamplers are
// same-shape adds; the final disparity is scale(x, y, 4).
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/elementwise.h directly"
#endif

#include <algorithm>
#include <array>
#include <vector>

namespace esm {
namespace ops {

enum class BinaryOp : uint8_t { Add = 0, Mul };

inline const char* binary_op_name(BinaryOp op) { return op == BinaryOp::Add ? "add" : "mul"; }

// a [...], b [...] (broadcastable) -> the broadcast shape (rank = max rank).
inline Shape binary_output_shape(const Shape& a, const Shape& b) {
  ESM_REQUIRE(a.rank() >= 1 && b.rank() >= 1, ErrorCode::InvalidArgument, "binary: operands must have a shape");
  const int r = std::max(a.rank(), b.rank());
  std::vector<int64_t> out(static_cast<std::size_t>(r));
  for (int k = 0; k < r; ++k) {
    const int ka = k - (r - a.rank()), kb = k - (r - b.rank());
    const int64_t da = ka >= 0 ? a[ka] : 1, db = kb >= 0 ? b[kb] : 1;
    ESM_REQUIRE(da == db || da == 1 || db == 1, ErrorCode::ShapeMismatch, "binary: shapes ", a.str(), " (a) and ",
                b.str(), " (b) do not broadcast in dim ", k, " of the output");
    out[static_cast<std::size_t>(k)] = da == 1 ? db : da;
  }
  return Shape(out);
}

namespace detail {
// Strides of `s` viewed in an output of rank r (0 on broadcast dims).
inline std::array<int64_t, kMaxRank> broadcast_strides(const Shape& s, const Shape& out) {
  std::array<int64_t, kMaxRank> st{};
  const int r = out.rank(), off = r - s.rank();
  int64_t acc = 1;
  for (int k = s.rank() - 1; k >= 0; --k) {
    st[static_cast<std::size_t>(k + off)] = (s[k] == 1 && out[k + off] != 1) ? 0 : acc;
    acc *= s[k];
  }
  return st;
}

template <typename F>
inline void broadcast_apply(const float* pa, const Shape& sa, const float* pb, const Shape& sb, float* py,
                            const Shape& out, F f) {
  const int64_t n = out.numel();
  if (n == 0) return;
  const int r = out.rank();
  const auto ta = broadcast_strides(sa, out), tb = broadcast_strides(sb, out);
  const int64_t inner = out[r - 1];
  const int64_t ia = ta[static_cast<std::size_t>(r - 1)], ib = tb[static_cast<std::size_t>(r - 1)];
  std::array<int64_t, kMaxRank> idx{};
  for (int64_t done = 0; done < n; done += inner) {
    int64_t oa = 0, ob = 0;
    for (int k = 0; k < r - 1; ++k) {
      oa += idx[static_cast<std::size_t>(k)] * ta[static_cast<std::size_t>(k)];
      ob += idx[static_cast<std::size_t>(k)] * tb[static_cast<std::size_t>(k)];
    }
    for (int64_t i = 0; i < inner; ++i) py[done + i] = f(pa[oa + i * ia], pb[ob + i * ib]);
    for (int k = r - 2; k >= 0; --k) {
      if (++idx[static_cast<std::size_t>(k)] < out[k]) break;
      idx[static_cast<std::size_t>(k)] = 0;
    }
  }
}

inline void require_dense(const Tensor& t, const char* op, const char* name) {
  ESM_REQUIRE(t.defined(), ErrorCode::InvalidArgument, op, ": ", name, " is undefined");
  require_f32(t, t.rank(), op, name);
}
}  // namespace detail

// y = a + b or a * b, broadcast. `y` may alias `a` (or `b`) when that operand
// already has the output shape.
inline void binary_ref(const Tensor& a, const Tensor& b, Tensor& y, BinaryOp op) {
  detail::require_dense(a, "binary", "a");
  detail::require_dense(b, "binary", "b");
  ESM_REQUIRE(op == BinaryOp::Add || op == BinaryOp::Mul, ErrorCode::InvalidArgument,
              "binary: op must be Add or Mul, got ", static_cast<int>(op));
  const Shape out = binary_output_shape(a.shape(), b.shape());
  require_out(y, out, "binary");
  float* py = y.data<float>();
  ESM_REQUIRE((py != a.data<float>() || a.shape() == out) && (py != b.data<float>() || b.shape() == out),
              ErrorCode::InvalidArgument, "binary: y may alias only an operand that has the output shape");
  if (op == BinaryOp::Add)
    detail::broadcast_apply(a.data<float>(), a.shape(), b.data<float>(), b.shape(), py, out,
                            [](float u, float v) { return u + v; });
  else
    detail::broadcast_apply(a.data<float>(), a.shape(), b.data<float>(), b.shape(), py, out,
                            [](float u, float v) { return u * v; });
}

inline Tensor binary_ref(const Tensor& a, const Tensor& b, BinaryOp op) {
  Tensor y = Tensor::zeros(binary_output_shape(a.shape(), b.shape()));
  binary_ref(a, b, y, op);
  return y;
}

namespace detail {
// Fast path for operands of the output's shape: a flat elementwise loop
// (vectorised, OpenMP over large tensors). Bit-identical to the reference
// (the same single float operation per element).
template <typename F>
inline void same_shape_apply(const float* pa, const float* pb, float* py, int64_t n, F f) {
#if defined(_OPENMP)
#pragma omp parallel for schedule(static) if (n >= (int64_t(1) << 16))
#endif
  for (int64_t i = 0; i < n; ++i) py[i] = f(pa[i], pb[i]);
}

// broadcast_apply with the rows (runs along the last dim) shared out over
// OpenMP threads, each row's operand offsets computed from its index. The
// same operation per element as broadcast_apply: bit-identical.
template <typename F>
inline void broadcast_apply_parallel(const float* pa, const Shape& sa, const float* pb, const Shape& sb, float* py,
                                     const Shape& out, F f) {
  const int64_t n = out.numel();
  if (n == 0) return;
  const int r = out.rank();
  const auto ta = broadcast_strides(sa, out), tb = broadcast_strides(sb, out);
  const int64_t inner = out[r - 1];
  const int64_t ia = ta[static_cast<std::size_t>(r - 1)], ib = tb[static_cast<std::size_t>(r - 1)];
  const int64_t rows = n / inner;
#if defined(_OPENMP)
#pragma omp parallel for schedule(static) if (n >= (int64_t(1) << 16))
#endif
  for (int64_t row = 0; row < rows; ++row) {
    int64_t oa = 0, ob = 0, t = row;
    for (int k = r - 2; k >= 0; --k) {
      const int64_t i = t % out[k];
      t /= out[k];
      oa += i * ta[static_cast<std::size_t>(k)];
      ob += i * tb[static_cast<std::size_t>(k)];
    }
    float* yr = py + row * inner;
    const float* ar = pa + oa;
    const float* br = pb + ob;
    if (ia == 1 && ib == 1) {
      for (int64_t i = 0; i < inner; ++i) yr[i] = f(ar[i], br[i]);
    } else if (ia == 1 && ib == 0) {
      const float v = br[0];
      for (int64_t i = 0; i < inner; ++i) yr[i] = f(ar[i], v);
    } else {
      for (int64_t i = 0; i < inner; ++i) yr[i] = f(ar[i * ia], br[i * ib]);
    }
  }
}
}  // namespace detail

// Dispatch entry point: the flat fast path when both operands have the
// output's shape, else the reference path.
inline void binary(const Tensor& a, const Tensor& b, Tensor& y, BinaryOp op) {
  if ((op == BinaryOp::Add || op == BinaryOp::Mul) && a.defined() && b.defined() && y.defined() &&
      a.dtype() == DType::F32 && b.dtype() == DType::F32 && y.dtype() == DType::F32 && a.is_contiguous() &&
      b.is_contiguous() && y.is_contiguous() && a.shape() == b.shape() && y.shape() == a.shape() &&
      (y.data<float>() == a.data<float>() || y.data<float>() == b.data<float>() ||
       (y.data<float>() + y.numel() <= a.data<float>() || a.data<float>() + a.numel() <= y.data<float>()))) {
    if (op == BinaryOp::Add)
      detail::same_shape_apply(a.data<float>(), b.data<float>(), y.data<float>(), a.numel(),
                               [](float u, float v) { return u + v; });
    else
      detail::same_shape_apply(a.data<float>(), b.data<float>(), y.data<float>(), a.numel(),
                               [](float u, float v) { return u * v; });
    return;
  }
  // Broadcast operands (e.g. the cost volume times the attention map): the
  // reference's checks, then its loop in parallel rows. y must not overlap
  // an operand here (the reference allows only exact aliasing of an operand
  // with the output shape, which the flat path above handles).
  if ((op == BinaryOp::Add || op == BinaryOp::Mul) && a.defined() && b.defined() && y.defined() &&
      a.dtype() == DType::F32 && b.dtype() == DType::F32 && y.dtype() == DType::F32 && a.is_contiguous() &&
      b.is_contiguous() && y.is_contiguous() && a.rank() >= 1 && b.rank() >= 1 &&
      y.data<float>() != a.data<float>() && y.data<float>() != b.data<float>()) {
    const Shape out = binary_output_shape(a.shape(), b.shape());
    require_out(y, out, "binary");
    const float *ya = y.data<float>(), *ye = ya + y.numel();
    const bool disjoint = (ye <= a.data<float>() || a.data<float>() + a.numel() <= ya) &&
                          (ye <= b.data<float>() || b.data<float>() + b.numel() <= ya);
    if (disjoint && out.rank() >= 1) {
      if (op == BinaryOp::Add)
        detail::broadcast_apply_parallel(a.data<float>(), a.shape(), b.data<float>(), b.shape(), y.data<float>(), out,
                                         [](float u, float v) { return u + v; });
      else
        detail::broadcast_apply_parallel(a.data<float>(), a.shape(), b.data<float>(), b.shape(), y.data<float>(), out,
                                         [](float u, float v) { return u * v; });
      return;
    }
  }
  binary_ref(a, b, y, op);
}

inline Tensor binary(const Tensor& a, const Tensor& b, BinaryOp op) { return binary_ref(a, b, op); }

// y += x, with x broadcast to y's shape (y's shape does not change).
inline void add_inplace_ref(Tensor& y, const Tensor& x) {
  detail::require_dense(y, "add_inplace", "y");
  detail::require_dense(x, "add_inplace", "x");
  const Shape out = binary_output_shape(y.shape(), x.shape());
  ESM_REQUIRE(out == y.shape(), ErrorCode::ShapeMismatch, "add_inplace: x ", x.shape().str(),
              " does not broadcast to y ", y.shape().str());
  float* py = y.data<float>();
  ESM_REQUIRE(py != x.data<float>() || x.shape() == out, ErrorCode::InvalidArgument,
              "add_inplace: x must not alias y");
  detail::broadcast_apply(py, y.shape(), x.data<float>(), x.shape(), py, out, [](float u, float v) { return u + v; });
}

// Dispatch entry point: the flat fast path when x has y's shape (the
// residual adds), else the reference path. Bit-identical to the reference.
inline void add_inplace(Tensor& y, const Tensor& x) {
  if (y.defined() && x.defined() && y.dtype() == DType::F32 && x.dtype() == DType::F32 && y.is_contiguous() &&
      x.is_contiguous() && x.shape() == y.shape() && x.data<float>() != y.data<float>()) {
    float* py = y.data<float>();
    detail::same_shape_apply(py, x.data<float>(), py, y.numel(), [](float u, float v) { return u + v; });
    return;
  }
  add_inplace_ref(y, x);
}

// x [...] -> [...] same shape.
inline Shape scale_output_shape(const Shape& x) { return x; }

// y = x * s. `y` may alias `x`.
inline void scale_ref(const Tensor& x, Tensor& y, float s) {
  detail::require_dense(x, "scale", "x");
  require_out(y, x.shape(), "scale");
  const float* px = x.data<float>();
  float* py = y.data<float>();
  const int64_t n = x.numel();
  for (int64_t i = 0; i < n; ++i) py[i] = px[i] * s;
}

inline Tensor scale_ref(const Tensor& x, float s) {
  Tensor y = Tensor::zeros(x.shape());
  scale_ref(x, y, s);
  return y;
}

// Dispatch entry point (the reference loop, parallel over large tensors: bit-identical).
inline void scale(const Tensor& x, Tensor& y, float s) {
  if (x.defined() && y.defined() && x.dtype() == DType::F32 && y.dtype() == DType::F32 && x.is_contiguous() &&
      y.is_contiguous() && x.shape() == y.shape()) {
    detail::same_shape_apply(x.data<float>(), x.data<float>(), y.data<float>(), x.numel(),
                             [s](float u, float) { return u * s; });
    return;
  }
  scale_ref(x, y, s);
}

inline Tensor scale(const Tensor& x, float s) { return scale_ref(x, s); }

}  // namespace ops
}  // namespace esm
