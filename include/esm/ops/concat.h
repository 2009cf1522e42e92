// esm ops: concatenation along one dimension (torch.cat) and crop (a window copy).
//
// concat: every input has the same rank (1..5) and the same sizes except
// along `dim`; the output holds them one after the other along `dim`, in
// the order given (the model always passes the upsampled tensor first).
//
// crop: y = x[s0:s0+e0, s1:s1+e1, ...] with `start` = (s0, s1, ...) and
// y's shape = (e0, e1, ...). The 3D aggregation crops the transposed-conv
// output to its skip tensor's D, H, W; up_refinement crops C, H, W.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/concat.h directly"
#endif

#include <array>
#include <cstring>
#include <vector>

namespace esm {
namespace ops {

struct ConcatParams {
  int dim = 1;  // may be negative (counts from the end, as in PyTorch)
};

struct CropParams {
  std::vector<int64_t> start;  // one entry per dimension; empty = all zeros
};

namespace detail {
inline int concat_dim(int dim, int rank) {
  ESM_REQUIRE(dim >= -rank && dim < rank, ErrorCode::InvalidArgument, "concat: dim ", dim,
              " out of range for rank ", rank);
  return dim < 0 ? dim + rank : dim;
}
}  // namespace detail

// xs[i] [..., Ki, ...] (Ki at `dim`, the rest equal) -> [..., sum Ki, ...].
inline Shape concat_output_shape(const std::vector<Shape>& xs, const ConcatParams& p) {
  ESM_REQUIRE(!xs.empty(), ErrorCode::InvalidArgument, "concat: xs is empty");
  const int rank = xs[0].rank();
  ESM_REQUIRE(rank >= 1, ErrorCode::InvalidArgument, "concat: xs[0] has no shape");
  const int d = detail::concat_dim(p.dim, rank);
  Shape out = xs[0];
  int64_t total = 0;
  for (std::size_t i = 0; i < xs.size(); ++i) {
    ESM_REQUIRE(xs[i].rank() == rank, ErrorCode::ShapeMismatch, "concat: xs[", i, "] has rank ", xs[i].rank(),
                ", xs[0] has rank ", rank);
    for (int k = 0; k < rank; ++k)
      ESM_REQUIRE(k == d || xs[i][k] == xs[0][k], ErrorCode::ShapeMismatch, "concat: xs[", i, "] has shape ",
                  xs[i].str(), ", which differs from xs[0] ", xs[0].str(), " outside dim ", d);
    total += xs[i][d];
  }
  out[d] = total;
  return out;
}

inline Shape concat_output_shape(const std::vector<Tensor>& xs, const ConcatParams& p) {
  std::vector<Shape> s;
  s.reserve(xs.size());
  for (std::size_t i = 0; i < xs.size(); ++i) {
    ESM_REQUIRE(xs[i].defined(), ErrorCode::InvalidArgument, "concat: xs[", i, "] is undefined");
    s.push_back(xs[i].shape());
  }
  return concat_output_shape(s, p);
}

// y = torch.cat(xs, dim). `y` must not overlap any input.
inline void concat_ref(const std::vector<Tensor>& xs, Tensor& y, const ConcatParams& p) {
  const Shape out = concat_output_shape(xs, p);
  for (std::size_t i = 0; i < xs.size(); ++i) require_f32(xs[i], out.rank(), "concat", "an input");
  require_out(y, out, "concat");
  const int d = detail::concat_dim(p.dim, out.rank());
  int64_t outer = 1, inner = 1;
  for (int k = 0; k < d; ++k) outer *= out[k];
  for (int k = d + 1; k < out.rank(); ++k) inner *= out[k];
  const int64_t out_block = out[d] * inner;
  float* py = y.data<float>();
  int64_t offset = 0;  // elements along dim already written, times inner
  for (const Tensor& x : xs) {
    const int64_t block = x.dim(d) * inner;
    const float* px = x.data<float>();
    if (block > 0)
      for (int64_t o = 0; o < outer; ++o)
        std::memcpy(py + o * out_block + offset, px + o * block, static_cast<std::size_t>(block) * sizeof(float));
    offset += block;
  }
}

inline Tensor concat_ref(const std::vector<Tensor>& xs, const ConcatParams& p) {
  Tensor y = Tensor::zeros(concat_output_shape(xs, p));
  concat_ref(xs, y, p);
  return y;
}

// The same as concat_ref over xs[0 .. n), without allocating (checks included).
inline void concat(const Tensor* xs, std::size_t n, Tensor& y, const ConcatParams& p = {}) {
  ESM_REQUIRE(n > 0, ErrorCode::InvalidArgument, "concat: xs is empty");
  for (std::size_t i = 0; i < n; ++i)
    ESM_REQUIRE(xs[i].defined(), ErrorCode::InvalidArgument, "concat: xs[", i, "] is undefined");
  const int rank = xs[0].rank();
  ESM_REQUIRE(rank >= 1, ErrorCode::InvalidArgument, "concat: xs[0] has no shape");
  const int d = detail::concat_dim(p.dim, rank);
  Shape out = xs[0].shape();
  int64_t total = 0;
  for (std::size_t i = 0; i < n; ++i) {
    ESM_REQUIRE(xs[i].rank() == rank, ErrorCode::ShapeMismatch, "concat: xs[", i, "] has rank ", xs[i].rank(),
                ", xs[0] has rank ", rank);
    for (int k = 0; k < rank; ++k)
      ESM_REQUIRE(k == d || xs[i].dim(k) == xs[0].dim(k), ErrorCode::ShapeMismatch, "concat: xs[", i,
                  "] has shape ", xs[i].shape().str(), ", which differs from xs[0] ", xs[0].shape().str(),
                  " outside dim ", d);
    total += xs[i].dim(d);
    require_f32(xs[i], rank, "concat", "an input");
  }
  out[d] = total;
  require_out(y, out, "concat");
  int64_t outer = 1, inner = 1;
  for (int k = 0; k < d; ++k) outer *= out[k];
  for (int k = d + 1; k < out.rank(); ++k) inner *= out[k];
  const int64_t out_block = out[d] * inner;
  float* py = y.data<float>();
  int64_t offset = 0;  // elements along dim already written, times inner
  for (std::size_t i = 0; i < n; ++i) {
    const int64_t block = xs[i].dim(d) * inner;
    const float* px = xs[i].data<float>();
    if (block > 0)
      for (int64_t o = 0; o < outer; ++o)
        std::memcpy(py + o * out_block + offset, px + o * block, static_cast<std::size_t>(block) * sizeof(float));
    offset += block;
  }
}

// Dispatch entry point (today: the reference path).
inline void concat(const std::vector<Tensor>& xs, Tensor& y, const ConcatParams& p = {}) { concat_ref(xs, y, p); }

inline Tensor concat(const std::vector<Tensor>& xs, const ConcatParams& p = {}) { return concat_ref(xs, p); }

// x [d0, d1, ...] -> extent [e0, e1, ...] (same rank), start[k] + e[k] <= d[k].
inline Shape crop_output_shape(const Shape& x, const Shape& extent, const CropParams& p) {
  const int rank = x.rank();
  ESM_REQUIRE(rank >= 1, ErrorCode::InvalidArgument, "crop: x has no shape");
  ESM_REQUIRE(extent.rank() == rank, ErrorCode::ShapeMismatch, "crop: output ", extent.str(),
              " must have the rank of x ", x.str());
  ESM_REQUIRE(p.start.empty() || static_cast<int>(p.start.size()) == rank, ErrorCode::InvalidArgument,
              "crop: start has ", p.start.size(), " entries, x has rank ", rank);
  for (int k = 0; k < rank; ++k) {
    const int64_t s = p.start.empty() ? 0 : p.start[static_cast<std::size_t>(k)];
    ESM_REQUIRE(s >= 0, ErrorCode::InvalidArgument, "crop: start[", k, "] must be >= 0, got ", s);
    ESM_REQUIRE(s <= x[k] && extent[k] <= x[k] - s, ErrorCode::ShapeMismatch, "crop: start[", k, "] (", s,
                ") + extent (", extent[k], ") exceeds x's size ", x[k], " in dim ", k);
  }
  return extent;
}

// y = x[start[0]:start[0]+y.dim(0), start[1]:..., ...].
inline void crop_ref(const Tensor& x, Tensor& y, const CropParams& p) {
  ESM_REQUIRE(x.defined(), ErrorCode::InvalidArgument, "crop: x is undefined");
  require_f32(x, x.rank(), "crop", "x");
  ESM_REQUIRE(y.defined(), ErrorCode::InvalidArgument, "crop: output is undefined (its shape gives the extent)");
  const Shape out = crop_output_shape(x.shape(), y.shape(), p);
  require_out(y, out, "crop");
  const int rank = x.rank();
  const int64_t n = out.numel();
  if (n == 0) return;
  // Copy rows along the last dim; idx walks the outer dims of y.
  std::array<int64_t, kMaxRank> idx{};
  std::array<int64_t, kMaxRank> xstride{};
  int64_t s = 1;
  for (int k = rank - 1; k >= 0; --k) {
    xstride[static_cast<std::size_t>(k)] = s;
    s *= x.dim(k);
  }
  int64_t base = 0;
  for (int k = 0; k < rank; ++k)
    base += (p.start.empty() ? 0 : p.start[static_cast<std::size_t>(k)]) * xstride[static_cast<std::size_t>(k)];
  const int64_t row = out[rank - 1];
  const float* px = x.data<float>() + base;
  float* py = y.data<float>();
  for (int64_t done = 0; done < n; done += row) {
    int64_t off = 0;
    for (int k = 0; k < rank - 1; ++k) off += idx[static_cast<std::size_t>(k)] * xstride[static_cast<std::size_t>(k)];
    std::memcpy(py + done, px + off, static_cast<std::size_t>(row) * sizeof(float));
    for (int k = rank - 2; k >= 0; --k) {
      if (++idx[static_cast<std::size_t>(k)] < out[k]) break;
      idx[static_cast<std::size_t>(k)] = 0;
    }
  }
}

inline Tensor crop_ref(const Tensor& x, const Shape& extent, const CropParams& p) {
  Tensor y = Tensor::zeros(crop_output_shape(x.shape(), extent, p));
  crop_ref(x, y, p);
  return y;
}

// Dispatch entry point (today: the reference path).
inline void crop(const Tensor& x, Tensor& y, const CropParams& p = {}) { crop_ref(x, y, p); }

inline Tensor crop(const Tensor& x, const Shape& extent, const CropParams& p = {}) { return crop_ref(x, extent, p); }

}  // namespace ops
}  // namespace esm
