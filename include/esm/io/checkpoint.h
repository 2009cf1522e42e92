// esm io: PyTorch checkpoints (torch.save zip archives, torch >= 1.6).
//
// Reads `torch.save({'epoch': e, 'model': model.state_dict(), 'optimizer':
// opt.state_dict()}, f)` -- also of an nn.DataParallel model, whose keys
// start with `module.` -- or a bare `torch.save(model.state_dict(), f)`,
// and returns the model's tensors in file order with `module.` stripped.
// The archive is `<archive>/data.pkl` (a pickle, see pickle.h),
// `<archive>/data/<key>` (one raw little-endian storage per key),
// `<archive>/version` and, in newer files, `<archive>/byteorder`. Nothing
// in the file is executed. The optimizer entry and everything else besides
// the model dict and `epoch` is parsed (so it must be well formed) and
// ignored.
//
// Floating-point tensors come back as contiguous float32 (float16,
// bfloat16 and float64 storages converted), integer and bool tensors as
// int64 (e.g. BatchNorm's num_batches_tracked); `source_dtype` says what
// the file held. A 0-dim tensor comes back with shape [1] (source_shape
// is then empty).
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/io/checkpoint.h directly"
#endif

#include <array>
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <memory>
#include <optional>
#include <string>
#include <unordered_map>
#include <unordered_set>
#include <vector>

namespace esm {
namespace io {

struct CheckpointTensor {
  std::string name;                   // state-dict key, `module.` stripped
  Tensor tensor;                      // contiguous; F32, or I64 for integer/bool storages
  std::string source_dtype;           // "float32", "float16", "bfloat16", "float64", "int64", "int32", ...
  std::vector<int64_t> source_shape;  // the shape as saved (empty for a 0-dim tensor)
};

struct Checkpoint {
  std::vector<CheckpointTensor> tensors;  // the model's tensors, in file order
  std::optional<int64_t> epoch;           // top-level 'epoch' when it is an int
  bool stripped_module_prefix = false;    // some key started with `module.` (nn.DataParallel)
  bool has_optimizer = false;             // a top-level 'optimizer' entry was present (and skipped)
  std::string model_key;                  // "model", "state_dict", or "" for a bare state dict
  std::string archive_name;               // the folder inside the zip ("archive", "a", ...)
  int64_t format_version = 0;             // <archive>/version (0 when absent)

  // The tensor named `name`, or nullptr.
  const CheckpointTensor* find(const std::string& name) const {
    for (const auto& t : tensors)
      if (t.name == name) return &t;
    return nullptr;
  }
  // The tensor named `name`; throws InvalidArgument naming it when absent.
  const Tensor& at(const std::string& name) const {
    const CheckpointTensor* t = find(name);
    ESM_REQUIRE(t != nullptr, ErrorCode::InvalidArgument, "checkpoint has no tensor '", name, "'");
    return t->tensor;
  }
};

namespace detail {

enum class CkptElem { F32, F64, F16, BF16, I64, I32, I16, I8, U8, Bool };

struct CkptStorageType {
  const char* name;     // torch.<name>
  CkptElem elem;
  std::size_t size;     // bytes per element
  const char* dtype;    // source_dtype
};

inline const CkptStorageType* ckpt_storage_type(const std::string& name) {
  static const CkptStorageType types[] = {
      {"FloatStorage", CkptElem::F32, 4, "float32"},   {"DoubleStorage", CkptElem::F64, 8, "float64"},
      {"HalfStorage", CkptElem::F16, 2, "float16"},    {"BFloat16Storage", CkptElem::BF16, 2, "bfloat16"},
      {"LongStorage", CkptElem::I64, 8, "int64"},      {"IntStorage", CkptElem::I32, 4, "int32"},
      {"ShortStorage", CkptElem::I16, 2, "int16"},     {"CharStorage", CkptElem::I8, 1, "int8"},
      {"ByteStorage", CkptElem::U8, 1, "uint8"},       {"BoolStorage", CkptElem::Bool, 1, "bool"},
  };
  for (const auto& t : types)
    if (name == t.name) return &t;
  return nullptr;
}

inline uint64_t ckpt_le(const uint8_t* p, std::size_t n) {
  uint64_t u = 0;
  for (std::size_t i = 0; i < n; ++i) u |= uint64_t(p[i]) << (8 * i);
  return u;
}

// Element `p` (little-endian, type `e`) as float32 / int64.
inline float ckpt_load_f32(const uint8_t* p, CkptElem e) {
  switch (e) {
    case CkptElem::F32: return bits_float(static_cast<uint32_t>(ckpt_le(p, 4)));
    case CkptElem::F64: {
      const uint64_t u = ckpt_le(p, 8);
      double d;
      std::memcpy(&d, &u, 8);
      return static_cast<float>(d);
    }
    case CkptElem::F16: {
      Half h;
      h.bits = static_cast<uint16_t>(ckpt_le(p, 2));
      return half_to_float(h);
    }
    case CkptElem::BF16: {
      BFloat16 b;
      b.bits = static_cast<uint16_t>(ckpt_le(p, 2));
      return bfloat16_to_float(b);
    }
    default: return 0.0f;
  }
}
inline int64_t ckpt_load_i64(const uint8_t* p, CkptElem e) {
  switch (e) {
    case CkptElem::I64: return static_cast<int64_t>(ckpt_le(p, 8));
    case CkptElem::I32: return static_cast<int32_t>(static_cast<uint32_t>(ckpt_le(p, 4)));
    case CkptElem::I16: return static_cast<int16_t>(static_cast<uint16_t>(ckpt_le(p, 2)));
    case CkptElem::I8: return static_cast<int8_t>(p[0]);
    case CkptElem::U8: return p[0];
    case CkptElem::Bool: return p[0] != 0 ? 1 : 0;
    default: return 0;
  }
}

inline bool ckpt_host_little_endian() {
  const uint16_t one = 1;
  uint8_t b;
  std::memcpy(&b, &one, 1);
  return b == 1;
}

// torch.save(..., _use_new_zipfile_serialization=False) files begin with the
// pickled magic number 0x1950a86a20f9469cfc6c (PROTO 2, LONG1 of 10 bytes).
inline bool ckpt_is_legacy(const uint8_t* d, std::size_t n) {
  static const uint8_t magic[] = {0x80, 0x02, 0x8a, 0x0a, 0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19};
  return n >= sizeof(magic) && std::memcmp(d, magic, sizeof(magic)) == 0;
}

class CheckpointLoader {
 public:
  CheckpointLoader(const uint8_t* data, std::size_t size, std::string label, std::shared_ptr<Buffer> keep)
      : data_(data), size_(size), label_(std::move(label)), keep_(std::move(keep)) {}

  Checkpoint load() {
    ESM_REQUIRE(data_ != nullptr || size_ == 0, ErrorCode::InvalidArgument, "load_checkpoint: null data");
    ESM_REQUIRE(!ckpt_is_legacy(data_, size_), ErrorCode::Unsupported, "checkpoint '", label_,
                "': legacy (non-zip) torch.save format: re-save with torch >= 1.6 using torch.save(obj, f)");
    ESM_REQUIRE(!(size_ >= 2 && data_[0] == 0x80 && data_[1] <= 5), ErrorCode::Format, "checkpoint '", label_,
                "' is a raw pickle, not a torch.save zip archive");
    ESM_REQUIRE(size_ >= 4 && data_[0] == 'P' && data_[1] == 'K', ErrorCode::Format, "checkpoint '", label_,
                "' is not a zip archive (torch.save with torch >= 1.6 writes one)");
    std::unique_ptr<ZipReader> zip(keep_ ? new ZipReader(keep_, label_) : new ZipReader(data_, size_, label_));
    zip_ = zip.get();

    Checkpoint ck;
    ESM_REQUIRE(!zip->entries().empty(), ErrorCode::Format, "checkpoint '", label_, "': empty zip archive");
    const std::string& first = zip->entries().front().name;
    const std::size_t slash = first.find('/');
    ESM_REQUIRE(slash != std::string::npos && slash > 0, ErrorCode::Format, "checkpoint '", label_,
                "': not a torch.save archive (first entry '", first, "' is not inside a folder)");
    ck.archive_name = first.substr(0, slash);
    prefix_ = ck.archive_name + "/";

    const ZipEntry* pkl = zip->find(prefix_ + "data.pkl");
    ESM_REQUIRE(pkl != nullptr, ErrorCode::Format, "checkpoint '", label_, "': no '", prefix_,
                "data.pkl' record: not a torch.save checkpoint");

    if (const ZipEntry* ver = zip->find(prefix_ + "version")) ck.format_version = parse_version(zip->read(*ver));
    if (const ZipEntry* bo = zip->find(prefix_ + "byteorder")) {
      const std::string order = trim(zip->read(*bo).str());
      ESM_REQUIRE(order != "big", ErrorCode::Unsupported, "checkpoint '", label_,
                  "': big-endian checkpoint (byteorder 'big') is not supported; re-save it on a little-endian "
                  "machine");
      ESM_REQUIRE(order == "little", ErrorCode::Format, "checkpoint '", label_, "': unknown byteorder '",
                  order.substr(0, 32), "'");
    }

    const ByteView pv = zip->read(*pkl);
    const PickleDoc doc = unpickle(pv.data, pv.size, PickleLimits(), label_ + ":" + pkl->name);
    const PyValue& root = doc.root();
    ESM_REQUIRE(root.kind == PyKind::Dict, ErrorCode::Format, "checkpoint '", label_,
                "': the saved object is a ", root.kind_name(), ", expected a dict (a state dict or "
                "{'model': state_dict, ...})");

    // {'model': sd, ...} or {'state_dict': sd, ...}; otherwise the saved dict is the state dict
    // (then an entry called 'model' would be a tensor).
    const PyValue* model = &root;
    for (const char* k : {"model", "state_dict"}) {
      const PyValue* m = root.get(std::string(k));
      if (m && m->kind != PyKind::Tensor) {
        ESM_REQUIRE(m->kind == PyKind::Dict, ErrorCode::Format, "checkpoint '", label_, "': entry '", k,
                    "' is a ", m->kind_name(), ", expected a state dict");
        model = m;
        ck.model_key = k;
        break;
      }
    }
    if (const PyValue* e = root.get(std::string("epoch")))
      if (e->kind == PyKind::Int) ck.epoch = e->integer;
    ck.has_optimizer = root.get(std::string("optimizer")) != nullptr;

    const bool bare = ck.model_key.empty();
    std::unordered_set<std::string> names;
    for (std::size_t i = 0; i < model->size(); ++i) {
      const PyValue& k = model->key(i);
      const PyValue& v = model->value(i);
      if (bare && v.kind != PyKind::Tensor) continue;  // e.g. 'epoch' next to the tensors
      ESM_REQUIRE(k.kind == PyKind::String, ErrorCode::Format, "checkpoint '", label_, "': state dict key ", i,
                  " is a ", k.kind_name(), ", expected a str");
      ESM_REQUIRE(v.kind == PyKind::Tensor, ErrorCode::Format, "checkpoint '", label_, "': state dict entry '",
                  k.text, "' is a ", v.kind_name(), ", expected a tensor");
      CheckpointTensor t;
      t.name = k.text;
      if (t.name.compare(0, 7, "module.") == 0) {
        t.name = t.name.substr(7);
        ck.stripped_module_prefix = true;
      }
      ESM_REQUIRE(names.insert(t.name).second, ErrorCode::Format, "checkpoint '", label_, "': tensor '", t.name,
                  "' appears twice (after stripping 'module.')");
      convert(k.text, *v.tensor, t);
      ck.tensors.push_back(std::move(t));
    }
    if (ck.tensors.empty()) {
      std::string keys;
      for (std::size_t i = 0; i < root.size() && i < 8; ++i)
        keys += (i ? ", " : "") + (root.key(i).kind == PyKind::String ? "'" + root.key(i).text + "'"
                                                                       : std::string(root.key(i).kind_name()));
      fail(ErrorCode::Format, "checkpoint '", label_, "': no model tensors found (top-level keys: ",
           keys.empty() ? "none" : keys, ")");
    }
    return ck;
  }

 private:
  static std::string trim(std::string s) {
    while (!s.empty() && (s.back() == '\n' || s.back() == '\r' || s.back() == ' ')) s.pop_back();
    return s;
  }

  int64_t parse_version(const ByteView& v) const {
    const std::string s = trim(v.str());
    ESM_REQUIRE(!s.empty() && s.size() <= 9 && s.find_first_not_of("0123456789") == std::string::npos,
                ErrorCode::Format, "checkpoint '", label_, "': malformed version record");
    return std::stoll(s);
  }

  // The bytes of storage `key`, CRC-checked once per key.
  ByteView storage_bytes(const std::string& key, const std::string& tensor) {
    auto it = storages_.find(key);
    if (it != storages_.end()) return it->second;
    const std::string rec = prefix_ + "data/" + key;
    const ZipEntry* e = zip_->find(rec);
    ESM_REQUIRE(e != nullptr, ErrorCode::Format, "checkpoint '", label_, "': storage record '", rec,
                "' missing (tensor '", tensor, "')");
    const ByteView v = zip_->read(*e);
    storages_.emplace(key, v);
    return v;
  }

  void convert(const std::string& name, const PyTensorRef& r, CheckpointTensor& out) {
    const CkptStorageType* st = ckpt_storage_type(r.storage.type);
    ESM_REQUIRE(st != nullptr, ErrorCode::Unsupported, "checkpoint '", label_, "': tensor '", name,
                "' has unsupported storage type torch.", r.storage.type);
    out.source_dtype = st->dtype;
    out.source_shape = r.size;
    const int rank = static_cast<int>(r.size.size());
    ESM_REQUIRE(rank <= kMaxRank, ErrorCode::Unsupported, "checkpoint '", label_, "': tensor '", name, "' has rank ",
                rank, " (esm supports up to ", kMaxRank, ")");
    const ByteView bytes = storage_bytes(r.storage.key, name);
    const int64_t es = static_cast<int64_t>(st->size);
    const int64_t storage_bytes_expected = checked_mul(r.storage.numel, es, "storage size");
    ESM_REQUIRE(static_cast<uint64_t>(storage_bytes_expected) == bytes.size, ErrorCode::Format, "checkpoint '",
                label_, "': storage '", r.storage.key, "' of tensor '", name, "' holds ", bytes.size,
                " bytes, expected ", r.storage.numel, " x ", es);
    // Bounds: offset + sum((size_i - 1) * stride_i) < numel, computed without overflow.
    ESM_REQUIRE(r.offset >= 0, ErrorCode::Format, "checkpoint '", label_, "': tensor '", name,
                "' has a negative storage offset");
    int64_t numel = 1, last = r.offset;
    for (int i = 0; i < rank; ++i) {
      const int64_t d = r.size[static_cast<std::size_t>(i)], s = r.stride[static_cast<std::size_t>(i)];
      ESM_REQUIRE(d >= 0 && s >= 0, ErrorCode::Format, "checkpoint '", label_, "': tensor '", name,
                  "' has a negative size or stride");
      numel = checked_mul(numel, d, "tensor element count");
    }
    if (numel > 0) {
      for (int i = 0; i < rank; ++i) {
        const int64_t d = r.size[static_cast<std::size_t>(i)], s = r.stride[static_cast<std::size_t>(i)];
        const int64_t ext = checked_mul(d - 1, s, "tensor extent");
        ESM_REQUIRE(ext <= INT64_MAX - last, ErrorCode::Format, "checkpoint '", label_, "': tensor '", name,
                    "' extent overflows");
        last += ext;
      }
    }
    const bool in_range = numel == 0 ? r.offset <= r.storage.numel : last < r.storage.numel;
    ESM_REQUIRE(in_range, ErrorCode::Format, "checkpoint '", label_, "': tensor '", name, "' (offset ", r.offset,
                ", size ", dims(r.size), ", stride ", dims(r.stride), ") is out of range of storage '",
                r.storage.key, "' of ", r.storage.numel, " elements");

    const bool is_float = st->elem == CkptElem::F32 || st->elem == CkptElem::F64 || st->elem == CkptElem::F16 ||
                          st->elem == CkptElem::BF16;
    const Shape shape = rank == 0 ? Shape{1} : Shape(r.size);
    out.tensor = Tensor::zeros(shape, is_float ? DType::F32 : DType::I64);
    if (numel == 0) return;
    const uint8_t* base = bytes.data + r.offset * es;

    bool contiguous = true;
    {
      int64_t expect = 1;
      for (int i = rank - 1; i >= 0; --i) {
        const int64_t d = r.size[static_cast<std::size_t>(i)];
        if (d != 1 && r.stride[static_cast<std::size_t>(i)] != expect) contiguous = false;
        expect *= d;
      }
    }
    const bool le = ckpt_host_little_endian();
    if (contiguous && le && (st->elem == CkptElem::F32 || st->elem == CkptElem::I64)) {
      std::memcpy(out.tensor.buffer()->data(), base, static_cast<std::size_t>(numel * es));
      return;
    }
    // General path: walk the (possibly non-contiguous) index space. A size-1
    // dimension's stride never matters: zero it so the walk cannot overflow.
    std::array<int64_t, kMaxRank> idx{}, stride{};
    for (int i = 0; i < rank; ++i) {
      const std::size_t u = static_cast<std::size_t>(i);
      stride[u] = r.size[u] == 1 ? 0 : r.stride[u];
    }
    float* of = is_float ? out.tensor.data<float>() : nullptr;
    int64_t* oi = is_float ? nullptr : out.tensor.data<int64_t>();
    int64_t off = 0;  // element offset from base for idx
    for (int64_t k = 0; k < numel; ++k) {
      const uint8_t* p = base + off * es;
      if (of) of[k] = ckpt_load_f32(p, st->elem);
      else oi[k] = ckpt_load_i64(p, st->elem);
      for (int i = rank - 1; i >= 0; --i) {
        const std::size_t u = static_cast<std::size_t>(i);
        off += stride[u];
        if (++idx[u] < r.size[u]) break;
        off -= idx[u] * stride[u];
        idx[u] = 0;
      }
    }
  }

  static std::string dims(const std::vector<int64_t>& v) {
    std::string s = "(";
    for (std::size_t i = 0; i < v.size(); ++i) s += (i ? ", " : "") + std::to_string(v[i]);
    return s + ")";
  }

  const uint8_t* data_;
  std::size_t size_;
  std::string label_;
  std::shared_ptr<Buffer> keep_;
  ZipReader* zip_ = nullptr;
  std::string prefix_;
  std::unordered_map<std::string, ByteView> storages_;
};

}  // namespace detail

// Loads a checkpoint held in memory (`label` names it in error messages).
inline Checkpoint load_checkpoint_from_memory(const void* data, std::size_t size,
                                              const std::string& label = "<memory>") {
  return detail::CheckpointLoader(static_cast<const uint8_t*>(data), size, label, nullptr).load();
}

// Loads a checkpoint file (read whole, at most `max_bytes`).
inline Checkpoint load_checkpoint(const std::string& path, uint64_t max_bytes = kDefaultMaxFileBytes) {
  std::shared_ptr<Buffer> buf = read_file(path, max_bytes);
  return detail::CheckpointLoader(buf->data(), buf->size(), path, buf).load();
}

}  // namespace io

using io::Checkpoint;
using io::CheckpointTensor;
using io::load_checkpoint;
using io::load_checkpoint_from_memory;

}  // namespace esm
