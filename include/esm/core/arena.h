// esm: activation arena.
//
// A bump allocator over 64-byte aligned blocks. Model code asks it for
// activation tensors; after the first inference at a resolution the arena
// holds enough memory, and reset() + the same sequence of requests hands
// out the same addresses again without allocating. Tensors taken from an
// arena are views: they must not outlive the next reset().
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/core/arena.h directly"
#endif

#include <cstddef>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <vector>

namespace esm {

class Arena {
 public:
  explicit Arena(std::size_t block_bytes = std::size_t(16) << 20) : block_bytes_(block_bytes) {}

  // A zero-filled contiguous float32 (or `dtype`) tensor of shape `s`.
  Tensor alloc(const Shape& s, DType dtype = DType::F32) { return take(s, dtype, true); }

  // As alloc, but the contents are unspecified (whatever an earlier request
  // left there): for outputs that the op writes completely (every conv path,
  // concat, crop, resize, layernorm, shuffles, elementwise ops, ...). Saves
  // a full memset pass over every activation. With the environment variable
  // ESM_ARENA_POISON set (read once), such tensors are filled with NaN
  // instead, so that an op that leaves part of its output unwritten shows up
  // in the tests.
  Tensor alloc_uninit(const Shape& s, DType dtype = DType::F32) { return take(s, dtype, false); }

  // Makes all memory available again (earlier tensors become invalid).
  void reset() {
    cur_ = 0;
    off_ = 0;
    used_ = 0;
  }

  // Bytes reserved from the system, handed out since reset, and the peak.
  std::size_t reserved() const {
    std::size_t r = 0;
    for (auto& b : blocks_) r += b->size();
    return r;
  }
  std::size_t used() const { return used_; }
  std::size_t peak() const { return peak_; }
  // Number of system allocations made so far (stays constant in steady state).
  std::size_t allocations() const { return allocations_; }
  // 0 = unlimited.
  void set_limit(std::size_t bytes) { limit_ = bytes; }

 private:
  Tensor take(const Shape& s, DType dtype, bool zero) {
    const int64_t bytes64 = checked_mul(s.numel(), static_cast<int64_t>(dtype_size(dtype)), "arena request");
    const std::size_t bytes = round_up(static_cast<std::size_t>(bytes64));
    ESM_REQUIRE(limit_ == 0 || used_total() + bytes <= limit_, ErrorCode::ResourceLimit, "arena limit of ", limit_,
                " bytes exceeded by a request of ", bytes, " bytes");
    while (cur_ < blocks_.size() && blocks_[cur_]->size() - off_ < bytes) {
      ++cur_;
      off_ = 0;
    }
    if (cur_ == blocks_.size()) {
      blocks_.push_back(Buffer::allocate(std::max(bytes, block_bytes_)));
      off_ = 0;
      ++allocations_;
    }
    Tensor t = Tensor::view_of(blocks_[cur_], off_, s, dtype);
    if (zero) {
      std::memset(blocks_[cur_]->data() + off_, 0, bytes);
    } else if (poison()) {
      std::memset(blocks_[cur_]->data() + off_, 0xff, bytes);  // all-ones: NaN in float32
    }
    off_ += bytes;
    used_ += bytes;
    peak_ = std::max(peak_, used_);
    return t;
  }

  static bool poison() {
    static const bool p = std::getenv("ESM_ARENA_POISON") != nullptr;
    return p;
  }

  static std::size_t round_up(std::size_t b) { return (b + kAlignment - 1) / kAlignment * kAlignment; }
  std::size_t used_total() const { return used_; }

  std::size_t block_bytes_;
  std::vector<std::shared_ptr<Buffer>> blocks_;
  std::size_t cur_ = 0, off_ = 0, used_ = 0, peak_ = 0, limit_ = 0, allocations_ = 0;
};

}  // namespace esm
