// esm: Shape and Tensor.
//
// Shapes are in PyTorch order: [N, C, H, W] for images, [N, C, D, H, W] for
// volumes. Rank 1..5. A Tensor is a typed, strided view into a shared,
// 64-byte aligned buffer; views (slice, reshape of contiguous data) never
// copy. Operators' reference paths take contiguous float32 tensors and
// throw esm::Error for anything else.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/core/tensor.h directly"
#endif

#include <array>
#include <cstddef>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <initializer_list>
#include <limits>
#include <memory>
#include <new>
#include <string>
#include <vector>

namespace esm {

constexpr int kMaxRank = 5;
constexpr std::size_t kAlignment = 64;

enum class DType : uint8_t { F32 = 0, F16 = 1, BF16 = 2, I64 = 3 };

inline std::size_t dtype_size(DType t) {
  switch (t) {
    case DType::F32: return 4;
    case DType::F16: return 2;
    case DType::BF16: return 2;
    case DType::I64: return 8;
  }
  return 0;
}

inline const char* dtype_name(DType t) {
  switch (t) {
    case DType::F32: return "float32";
    case DType::F16: return "float16";
    case DType::BF16: return "bfloat16";
    case DType::I64: return "int64";
  }
  return "?";
}

// Multiplies non-negative sizes; throws ResourceLimit instead of overflowing.
inline int64_t checked_mul(int64_t a, int64_t b, const char* what = "size") {
  if (a < 0 || b < 0) fail(ErrorCode::InvalidArgument, "negative ", what);
  if (a != 0 && b > std::numeric_limits<int64_t>::max() / a)
    fail(ErrorCode::ResourceLimit, what, " overflows 64 bits");
  return a * b;
}

class Shape {
 public:
  Shape() = default;
  Shape(std::initializer_list<int64_t> dims) {
    ESM_REQUIRE(dims.size() >= 1 && dims.size() <= kMaxRank, ErrorCode::InvalidArgument,
                "tensor rank must be 1..", kMaxRank, ", got ", dims.size());
    for (int64_t d : dims) push(d);
  }
  explicit Shape(const std::vector<int64_t>& dims) {
    ESM_REQUIRE(dims.size() >= 1 && dims.size() <= kMaxRank, ErrorCode::InvalidArgument,
                "tensor rank must be 1..", kMaxRank, ", got ", dims.size());
    for (int64_t d : dims) push(d);
  }

  int rank() const { return rank_; }
  int64_t operator[](int i) const { return d_[static_cast<std::size_t>(index(i))]; }
  int64_t& operator[](int i) { return d_[static_cast<std::size_t>(index(i))]; }

  int64_t numel() const {
    int64_t n = 1;
    for (int i = 0; i < rank_; ++i) n = checked_mul(n, d_[static_cast<std::size_t>(i)], "element count");
    return n;
  }

  std::vector<int64_t> to_vector() const { return std::vector<int64_t>(d_.begin(), d_.begin() + rank_); }

  bool operator==(const Shape& o) const {
    if (rank_ != o.rank_) return false;
    for (int i = 0; i < rank_; ++i)
      if (d_[static_cast<std::size_t>(i)] != o.d_[static_cast<std::size_t>(i)]) return false;
    return true;
  }
  bool operator!=(const Shape& o) const { return !(*this == o); }

  // "[1, 3, 32, 64]"
  std::string str() const {
    std::string s = "[";
    for (int i = 0; i < rank_; ++i) {
      if (i) s += ", ";
      s += std::to_string(d_[static_cast<std::size_t>(i)]);
    }
    return s + "]";
  }

 private:
  void push(int64_t d) {
    ESM_REQUIRE(d >= 0, ErrorCode::InvalidArgument, "negative tensor dimension ", d);
    d_[static_cast<std::size_t>(rank_++)] = d;
  }
  int index(int i) const {
    if (i < 0) i += rank_;
    ESM_REQUIRE(i >= 0 && i < rank_, ErrorCode::InvalidArgument, "dimension index ", i,
                " out of range for rank ", rank_);
    return i;
  }
  std::array<int64_t, kMaxRank> d_{};
  int rank_ = 0;
};

inline std::ostream& operator<<(std::ostream& os, const Shape& s) { return os << s.str(); }

// A 64-byte aligned byte buffer, owned or borrowed (arena, memory map).
class Buffer {
 public:
  // Allocates `bytes` (rounded up to the alignment), zero-initialised.
  static std::shared_ptr<Buffer> allocate(std::size_t bytes) {
    auto b = std::shared_ptr<Buffer>(new Buffer());
    const std::size_t rounded = (bytes + kAlignment - 1) / kAlignment * kAlignment;
    if (rounded > 0) {
      void* p = ::operator new(rounded, std::align_val_t(kAlignment), std::nothrow);
      ESM_REQUIRE(p != nullptr, ErrorCode::ResourceLimit, "out of memory allocating ", bytes, " bytes");
      std::memset(p, 0, rounded);
      b->data_ = static_cast<uint8_t*>(p);
      b->owned_ = true;
    }
    b->size_ = bytes;
    return b;
  }
  // Wraps memory owned elsewhere; `keep_alive` (may be null) is held as long as the buffer.
  static std::shared_ptr<Buffer> borrow(void* data, std::size_t bytes, std::shared_ptr<void> keep_alive = nullptr) {
    auto b = std::shared_ptr<Buffer>(new Buffer());
    b->data_ = static_cast<uint8_t*>(data);
    b->size_ = bytes;
    b->keep_alive_ = std::move(keep_alive);
    return b;
  }
  ~Buffer() {
    if (owned_ && data_) ::operator delete(data_, std::align_val_t(kAlignment));
  }
  Buffer(const Buffer&) = delete;
  Buffer& operator=(const Buffer&) = delete;

  uint8_t* data() const { return data_; }
  std::size_t size() const { return size_; }

 private:
  Buffer() = default;
  uint8_t* data_ = nullptr;
  std::size_t size_ = 0;
  bool owned_ = false;
  std::shared_ptr<void> keep_alive_;
};

class Tensor {
 public:
  Tensor() = default;

  // A new zero-filled contiguous tensor.
  static Tensor zeros(const Shape& shape, DType dtype = DType::F32) {
    Tensor t;
    t.shape_ = shape;
    t.dtype_ = dtype;
    const int64_t bytes = checked_mul(shape.numel(), static_cast<int64_t>(dtype_size(dtype)), "tensor bytes");
    t.buffer_ = Buffer::allocate(static_cast<std::size_t>(bytes));
    t.set_contiguous_strides();
    return t;
  }
  static Tensor empty(const Shape& shape, DType dtype = DType::F32) { return zeros(shape, dtype); }

  static Tensor full(const Shape& shape, float value) {
    Tensor t = zeros(shape);
    float* p = t.data<float>();
    for (int64_t i = 0; i < t.numel(); ++i) p[i] = value;
    return t;
  }

  // A contiguous float32 tensor holding a copy of `values` (size must match).
  static Tensor from_vector(const Shape& shape, const std::vector<float>& values) {
    ESM_REQUIRE(static_cast<int64_t>(values.size()) == shape.numel(), ErrorCode::ShapeMismatch,
                "from_vector: ", values.size(), " values for shape ", shape.str());
    Tensor t = zeros(shape);
    if (!values.empty()) std::memcpy(t.data<float>(), values.data(), values.size() * sizeof(float));
    return t;
  }

  // A contiguous view over `buffer` starting at byte `byte_offset` (no copy).
  static Tensor view_of(std::shared_ptr<Buffer> buffer, std::size_t byte_offset, const Shape& shape,
                        DType dtype = DType::F32) {
    const int64_t bytes = checked_mul(shape.numel(), static_cast<int64_t>(dtype_size(dtype)), "tensor bytes");
    ESM_REQUIRE(buffer && byte_offset <= buffer->size() &&
                    static_cast<uint64_t>(bytes) <= buffer->size() - byte_offset,
                ErrorCode::InvalidArgument, "view of ", shape.str(), " does not fit its buffer");
    ESM_REQUIRE(byte_offset % dtype_size(dtype) == 0, ErrorCode::InvalidArgument, "misaligned tensor view");
    Tensor t;
    t.buffer_ = std::move(buffer);
    t.shape_ = shape;
    t.dtype_ = dtype;
    t.offset_ = static_cast<int64_t>(byte_offset / dtype_size(dtype));
    t.set_contiguous_strides();
    return t;
  }

  bool defined() const { return buffer_ != nullptr; }
  const Shape& shape() const { return shape_; }
  int rank() const { return shape_.rank(); }
  int64_t dim(int i) const { return shape_[i]; }
  int64_t numel() const { return shape_.rank() ? shape_.numel() : 0; }
  DType dtype() const { return dtype_; }
  int64_t stride(int i) const {
    if (i < 0) i += rank();
    ESM_REQUIRE(i >= 0 && i < rank(), ErrorCode::InvalidArgument, "stride index out of range");
    return strides_[static_cast<std::size_t>(i)];
  }
  const std::shared_ptr<Buffer>& buffer() const { return buffer_; }

  bool is_contiguous() const {
    int64_t expect = 1;
    for (int i = rank() - 1; i >= 0; --i) {
      if (shape_[i] != 1 && strides_[static_cast<std::size_t>(i)] != expect) return false;
      expect *= shape_[i];
    }
    return true;
  }

  // Typed pointer to the first element. T must match dtype (float for F32,
  // Half for F16, BFloat16 for BF16, int64_t for I64).
  template <typename T>
  T* data() const {
    ESM_REQUIRE(defined(), ErrorCode::InvalidArgument, "access to an undefined tensor");
    ESM_REQUIRE(sizeof(T) == dtype_size(dtype_), ErrorCode::InvalidArgument, "tensor of dtype ",
                dtype_name(dtype_), " accessed with an element of ", sizeof(T), " bytes");
    return reinterpret_cast<T*>(buffer_->data()) + offset_;
  }

  // Element access by index (any strides); for tests and slow paths.
  float& at(std::initializer_list<int64_t> idx) const {
    ESM_REQUIRE(static_cast<int>(idx.size()) == rank(), ErrorCode::InvalidArgument, "at(): ", idx.size(),
                " indices for rank ", rank());
    int64_t off = 0;
    int i = 0;
    for (int64_t v : idx) {
      ESM_REQUIRE(v >= 0 && v < shape_[i], ErrorCode::InvalidArgument, "at(): index ", v, " out of range in dim ",
                  i, " of ", shape_.str());
      off += v * strides_[static_cast<std::size_t>(i)];
      ++i;
    }
    return data<float>()[off];
  }

  // View of [start, end) along `dim` (no copy).
  Tensor slice(int dim, int64_t start, int64_t end) const {
    if (dim < 0) dim += rank();
    ESM_REQUIRE(dim >= 0 && dim < rank(), ErrorCode::InvalidArgument, "slice: dim ", dim, " out of range");
    ESM_REQUIRE(0 <= start && start <= end && end <= shape_[dim], ErrorCode::InvalidArgument, "slice [", start,
                ", ", end, ") out of range for dim ", dim, " of size ", shape_[dim]);
    Tensor t = *this;
    t.offset_ += start * strides_[static_cast<std::size_t>(dim)];
    t.shape_[dim] = end - start;
    return t;
  }

  // Same data, new shape; requires a contiguous tensor with the same numel.
  Tensor reshape(const Shape& s) const {
    ESM_REQUIRE(is_contiguous(), ErrorCode::InvalidArgument, "reshape of a non-contiguous tensor");
    ESM_REQUIRE(s.numel() == numel(), ErrorCode::ShapeMismatch, "reshape ", shape_.str(), " to ", s.str());
    Tensor t = *this;
    t.shape_ = s;
    t.set_contiguous_strides();
    return t;
  }

  // A contiguous copy (or *this when already contiguous).
  Tensor contiguous() const {
    if (is_contiguous()) return *this;
    Tensor out = zeros(shape_, dtype_);
    copy_strided(*this, out);
    return out;
  }

  // A deep copy, always contiguous.
  Tensor clone() const {
    Tensor out = zeros(shape_, dtype_);
    copy_strided(*this, out);
    return out;
  }

  // Float32 copy of a float16/bfloat16/float32 tensor.
  Tensor to_float() const {
    if (dtype_ == DType::F32) return clone();
    Tensor src = contiguous();
    Tensor out = zeros(shape_);
    float* o = out.data<float>();
    const int64_t n = numel();
    if (dtype_ == DType::F16) {
      const Half* p = src.data<Half>();
      for (int64_t i = 0; i < n; ++i) o[i] = half_to_float(p[i]);
    } else if (dtype_ == DType::BF16) {
      const BFloat16* p = src.data<BFloat16>();
      for (int64_t i = 0; i < n; ++i) o[i] = bfloat16_to_float(p[i]);
    } else {
      const int64_t* p = src.data<int64_t>();
      for (int64_t i = 0; i < n; ++i) o[i] = static_cast<float>(p[i]);
    }
    return out;
  }

 private:
  void set_contiguous_strides() {
    int64_t s = 1;
    for (int i = rank() - 1; i >= 0; --i) {
      strides_[static_cast<std::size_t>(i)] = s;
      s *= shape_[i];
    }
  }

  // Copies elements of `src` into contiguous `dst` of the same shape/dtype.
  static void copy_strided(const Tensor& src, Tensor& dst) {
    const std::size_t es = dtype_size(src.dtype_);
    const int r = src.rank();
    std::array<int64_t, kMaxRank> idx{};
    const int64_t n = src.numel();
    const uint8_t* sbase = src.buffer_->data() + static_cast<std::size_t>(src.offset_) * es;
    uint8_t* d = dst.buffer_->data() + static_cast<std::size_t>(dst.offset_) * es;
    for (int64_t k = 0; k < n; ++k) {
      int64_t off = 0;
      for (int i = 0; i < r; ++i) off += idx[static_cast<std::size_t>(i)] * src.strides_[static_cast<std::size_t>(i)];
      std::memcpy(d + static_cast<std::size_t>(k) * es, sbase + off * static_cast<int64_t>(es), es);
      for (int i = r - 1; i >= 0; --i) {
        if (++idx[static_cast<std::size_t>(i)] < src.shape_[i]) break;
        idx[static_cast<std::size_t>(i)] = 0;
      }
    }
  }

  std::shared_ptr<Buffer> buffer_;
  Shape shape_;
  std::array<int64_t, kMaxRank> strides_{};
  int64_t offset_ = 0;  // in elements
  DType dtype_ = DType::F32;
};

// Throws ShapeMismatch unless `t` is a defined, contiguous float32 tensor of rank `rank`.
inline void require_f32(const Tensor& t, int rank, const char* op, const char* name) {
  ESM_REQUIRE(t.defined(), ErrorCode::InvalidArgument, op, ": ", name, " is undefined");
  ESM_REQUIRE(t.dtype() == DType::F32, ErrorCode::InvalidArgument, op, ": ", name, " must be float32, got ",
              dtype_name(t.dtype()));
  ESM_REQUIRE(t.rank() == rank, ErrorCode::ShapeMismatch, op, ": ", name, " must have rank ", rank, ", got ",
              t.shape().str());
  ESM_REQUIRE(t.is_contiguous(), ErrorCode::InvalidArgument, op, ": ", name, " must be contiguous");
}

// Throws ShapeMismatch unless `out` has exactly shape `expect` (contiguous float32).
inline void require_out(const Tensor& out, const Shape& expect, const char* op) {
  ESM_REQUIRE(out.defined() && out.dtype() == DType::F32 && out.is_contiguous(), ErrorCode::InvalidArgument, op,
              ": output must be a defined contiguous float32 tensor");
  ESM_REQUIRE(out.shape() == expect, ErrorCode::ShapeMismatch, op, ": output has shape ", out.shape().str(),
              ", expected ", expect.str());
}

// Returns `out` if it already has shape `s`, else a new zero tensor of shape `s`.
inline Tensor ensure_shape(const Tensor& out, const Shape& s) {
  if (out.defined() && out.dtype() == DType::F32 && out.is_contiguous() && out.shape() == s) return out;
  return Tensor::zeros(s);
}

}  // namespace esm
