// esm: activation arena, planned from tensor lifetimes.
//
// Model code asks the arena for activation tensors. Every request gets its
// own region Buffer, so the region is live exactly as long as some tensor
// views it (the Buffer's use count); the arena notices a region's death at
// its next request. A run is the sequence of requests between two reset()s.
//
//   Unplanned run (the first at a resolution, or after a change): a request
//   goes to the smallest gap between live regions of the arena's blocks that
//   holds it (best fit); when none does, a request below block_bytes gets a
//   new block of block_bytes, a larger one a separate allocation, freed as
//   soon as its tensors are gone. So the memory held follows the live
//   activations at each moment. The arena records each request's size and
//   lifetime (from its request number to the request at which it was found
//   dead).
//   plan() (or reset()) after it plans: regions sorted by size (largest
//   first), each put at the lowest offset where it overlaps no region alive
//   at the same time (greedy by size), all in one block: the largest
//   existing block when the plan fits in it, else a new block of the plan's
//   height (the other blocks are released).
//   Planned run: request k gets its planned place (and the region Buffer it
//   had before, so nothing is allocated) when its size matches the plan and
//   no live region overlaps that place. Anything else (another size, a
//   tensor kept longer than planned, more requests) falls back to a separate
//   allocation, and reset() plans again.
//
// Blocks and separate allocations are mapped from the OS directly where
// possible (mmap: zero pages, counted as resident only once touched, and
// returned to the OS as soon as they are released), so the memory of an
// unplanned run's dead regions and of a plan not yet used is not resident.
//
// So repeated runs at one resolution allocate nothing after the first, and
// the arena holds about the peak of simultaneously live activations, not
// their sum. Tensors taken from an arena must not be used after the next
// reset() (their memory may be handed out again).
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/core/arena.h directly"
#endif

#include <algorithm>
#if defined(__unix__) || defined(__APPLE__)
#include <sys/mman.h>
#define ESM_ARENA_MMAP 1
#endif
#include <cstddef>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <memory>
#include <utility>
#include <vector>

namespace esm {

class Arena {
 public:
  // Blocks made for small requests in unplanned runs have `block_bytes`.
  explicit Arena(std::size_t block_bytes = std::size_t(1) << 20) : block_bytes_(block_bytes) {}
  Arena(const Arena&) = delete;
  Arena& operator=(const Arena&) = delete;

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

  // Ends a run and starts the next: all memory becomes available again
  // (earlier tensors become invalid). Plans from the run just ended when it
  // did not follow the current plan.
  void reset() {
    plan();
    live_.clear();
    live_bytes_ = 0;
    requested_ = 0;
    request_ = 0;
  }

  // Plans from the requests of this run so far when they did not follow the
  // current plan (reset() does it too). Call it at the end of a run, while
  // its result is still in use, so that the next run's reset() has nothing
  // to do: the planning's allocations then happen in this run. Memory
  // handed out stays valid until reset().
  void plan() {
    sweep();
    const std::size_t n = request_;
    for (const Live& l : live_) trace_[l.request].death = n;  // alive at the end
    if (n > 0 && off_plan_) {
      make_plan(n);
      for (Live& l : live_) l.block = kNone;  // still viewed, but outside the new plan's block
    }
    off_plan_ = false;
  }

  // Bytes of the blocks (what the arena keeps between runs).
  std::size_t reserved() const {
    std::size_t r = 0;
    for (auto& b : blocks_) r += b->size();
    return r;
  }
  // Bytes of regions live now (as of the last request), and the highest
  // such value since construction: the live-activation peak.
  std::size_t used() const { return live_bytes_; }
  std::size_t peak() const { return peak_; }
  // Bytes handed out since reset (live or dead): what an arena without
  // reuse would need.
  std::size_t requested() const { return requested_; }
  // Blocks allocated so far (constant in steady state).
  std::size_t allocations() const { return allocations_; }
  // Separate allocations of requests that had no planned place (unplanned
  // runs, fallbacks), and region Buffers created; both constant in steady state.
  std::size_t unplanned_allocations() const { return unplanned_; }
  std::size_t region_buffers_created() const { return regions_created_; }
  // Number of requests the current plan covers.
  std::size_t planned_requests() const { return plan_.size(); }
  // Limit on live bytes; 0 = unlimited.
  void set_limit(std::size_t bytes) { limit_ = bytes; }

 private:
  static constexpr std::size_t kNone = std::numeric_limits<std::size_t>::max();
  struct Live {  // a region handed out in this run
    std::shared_ptr<Buffer> buf;  // free once only the arena holds it
    std::size_t request, bytes;
    std::size_t block;  // planned block, or kNone (a separate allocation)
    std::size_t offset;
  };
  struct Record {  // a request of the last run: size and lifetime [birth, death)
    std::size_t bytes, birth, death;
  };
  struct Place {  // a planned request
    std::size_t bytes, block, offset;
    std::shared_ptr<Buffer> buf;  // its region Buffer, reused run after run
  };

  Tensor take(const Shape& s, DType dtype, bool zero) {
    const int64_t bytes64 = checked_mul(s.numel(), static_cast<int64_t>(dtype_size(dtype)), "arena request");
    const std::size_t bytes = round_up(static_cast<std::size_t>(bytes64));
    sweep();
    ESM_REQUIRE(limit_ == 0 || live_bytes_ + bytes <= limit_, ErrorCode::ResourceLimit, "arena limit of ", limit_,
                " bytes exceeded by a request of ", bytes, " bytes");
    const std::size_t k = request_;
    Live l{nullptr, k, bytes, kNone, 0};
    if (k < plan_.size() && plan_[k].bytes == bytes && place_is_free(plan_[k])) {
      Place& p = plan_[k];
      if (!p.buf || p.buf.use_count() > 1) {  // first use, or still viewed from before reset()
        p.buf = Buffer::borrow(blocks_[p.block]->data() + p.offset, bytes, blocks_[p.block]);
        ++regions_created_;
      }
      l.buf = p.buf, l.block = p.block, l.offset = p.offset;
      if (zero) std::memset(l.buf->data(), 0, bytes);
    } else {
      off_plan_ = true;
      best_fit(bytes, l.block, l.offset);
      if (l.block == kNone && bytes < block_bytes_) {
        blocks_.push_back(zeroed_memory(block_bytes_));
        ++allocations_;
        l.block = blocks_.size() - 1, l.offset = 0;
      }
      if (l.block == kNone) {
        l.buf = zeroed_memory(bytes);
        ++unplanned_;
      } else {
        l.buf = Buffer::borrow(blocks_[l.block]->data() + l.offset, bytes, blocks_[l.block]);
        if (zero) std::memset(l.buf->data(), 0, bytes);
      }
      ++regions_created_;
    }
    if (!zero && poison()) std::memset(l.buf->data(), 0xff, bytes);  // all-ones: NaN in float32
    if (k >= trace_.size()) trace_.resize(k + 1);
    trace_[k] = Record{bytes, k, kNone};
    live_.push_back(l);
    live_bytes_ += bytes;
    requested_ += bytes;
    peak_ = std::max(peak_, live_bytes_);
    ++request_;
    return Tensor::view_of(l.buf, 0, s, dtype);
  }

  // Drops regions no tensor refers to any more, recording when they died.
  void sweep() {
    std::size_t keep = 0;
    for (std::size_t i = 0; i < live_.size(); ++i) {
      Live& l = live_[i];
      const bool planned = l.block != kNone && l.request < plan_.size() && plan_[l.request].buf == l.buf;
      if (l.buf.use_count() > (planned ? 2 : 1)) {  // tensors still view it (besides live_ and the plan)
        if (keep != i) live_[keep] = std::move(l);
        ++keep;
      } else {
        trace_[l.request].death = request_;
        live_bytes_ -= l.bytes;
      }
    }
    live_.resize(keep);
  }

  // The smallest gap between live regions of a block that holds `bytes`
  // (block = kNone when there is none).
  void best_fit(std::size_t bytes, std::size_t& block, std::size_t& offset) {
    block = kNone;
    std::size_t best = 0;
    for (std::size_t b = 0; b < blocks_.size(); ++b) {
      busy_.clear();
      for (const Live& l : live_)
        if (l.block == b) busy_.emplace_back(l.offset, l.offset + l.bytes);
      std::sort(busy_.begin(), busy_.end());
      std::size_t start = 0;
      for (std::size_t i = 0; i <= busy_.size(); ++i) {
        const std::size_t end = i < busy_.size() ? busy_[i].first : blocks_[b]->size();
        if (end >= start + bytes && (block == kNone || end - start < best)) block = b, offset = start, best = end - start;
        if (i < busy_.size()) start = std::max(start, busy_[i].second);
      }
    }
  }

  // True when no live region overlaps planned place p.
  bool place_is_free(const Place& p) const {
    for (const Live& l : live_)
      if (l.block == p.block && l.offset < p.offset + p.bytes && p.offset < l.offset + l.bytes) return false;
    return true;
  }

  // Greedy by size over the last run's n requests (see the top of the file).
  void make_plan(std::size_t n) {
    std::vector<std::size_t> order(n);
    for (std::size_t i = 0; i < n; ++i) order[i] = i;
    std::stable_sort(order.begin(), order.end(),
                     [&](std::size_t a, std::size_t b) { return trace_[a].bytes > trace_[b].bytes; });
    std::vector<Place> plan(n);
    std::size_t height = 0;          // bytes the plan needs
    std::vector<std::size_t> placed;  // requests placed so far
    for (std::size_t i : order) {
      const Record& r = trace_[i];
      busy_.clear();
      for (std::size_t j : placed) {
        const Record& q = trace_[j];
        if (q.birth < r.death && r.birth < q.death) busy_.emplace_back(plan[j].offset, plan[j].offset + q.bytes);
      }
      std::sort(busy_.begin(), busy_.end());
      std::size_t start = 0;  // lowest offset past the conflicting regions so far
      for (const auto& u : busy_) {
        if (u.first >= start + r.bytes) break;  // the gap before u fits
        start = std::max(start, u.second);
      }
      plan[i] = Place{r.bytes, 0, start, nullptr};
      height = std::max(height, start + r.bytes);
      placed.push_back(i);
    }
    // One block: the largest existing one when the plan fits in it, else a
    // new one; the others are released (views from before keep theirs alive).
    std::size_t keep = blocks_.size();
    for (std::size_t b = 0; b < blocks_.size(); ++b)
      if (blocks_[b]->size() >= height && (keep == blocks_.size() || blocks_[b]->size() > blocks_[keep]->size())) keep = b;
    std::shared_ptr<Buffer> block = keep < blocks_.size() ? blocks_[keep] : zeroed_memory(height);
    if (keep == blocks_.size()) ++allocations_;
    blocks_.clear();
    blocks_.push_back(block);
    for (Place& p : plan) {  // the region Buffers, made now so that planned runs allocate nothing
      p.buf = Buffer::borrow(block->data() + p.offset, p.bytes, block);
      ++regions_created_;
    }
    plan_ = std::move(plan);
  }

  // `bytes` of zero-filled, 64-byte aligned memory: an anonymous mapping
  // where available (see the top of the file), else Buffer::allocate.
  static std::shared_ptr<Buffer> zeroed_memory(std::size_t bytes) {
#if defined(ESM_ARENA_MMAP)
    if (bytes > 0) {
      void* p = ::mmap(nullptr, bytes, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
      ESM_REQUIRE(p != MAP_FAILED, ErrorCode::ResourceLimit, "out of memory mapping ", bytes, " bytes of activations");
      std::shared_ptr<void> mapping(p, [bytes](void* q) { ::munmap(q, bytes); });
      return Buffer::borrow(p, bytes, std::move(mapping));
    }
#endif
    return Buffer::allocate(bytes);
  }

  static bool poison() {
    static const bool p = std::getenv("ESM_ARENA_POISON") != nullptr;
    return p;
  }

  static std::size_t round_up(std::size_t b) { return (b + kAlignment - 1) / kAlignment * kAlignment; }

  std::size_t block_bytes_;
  std::vector<std::shared_ptr<Buffer>> blocks_;  // blocks for regions (planned or best fit)
  std::vector<Place> plan_;                      // by request number
  std::vector<Live> live_;                       // regions of this run still viewed
  std::vector<Record> trace_;                    // this run's requests
  std::vector<std::pair<std::size_t, std::size_t>> busy_;  // scratch: [offset, end) of regions in a block
  bool off_plan_ = false;                        // a request of this run had no planned place
  std::size_t live_bytes_ = 0, peak_ = 0, requested_ = 0, limit_ = 0;
  std::size_t allocations_ = 0, unplanned_ = 0, regions_created_ = 0, request_ = 0;
};

}  // namespace esm
