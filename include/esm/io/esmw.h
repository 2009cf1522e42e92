// esm io: ESMW, esm's weight file (the specification is weights/FORMAT.md).
//
// One file holds the model configuration (variant, cost volume, max
// disparity) and every tensor of one ESMStereo checkpoint, under the
// checkpoint's names without DataParallel's `module.` prefix, stored as
// float32 or float16 (int64 for bookkeeping entries). Each tensor's data is
// 64-byte aligned and has its own CRC-32; the header and tensor table have
// one more. The loader reads the file once into one aligned buffer,
// validates every field before trusting it, and hands out the tensors as
// views into that buffer. Every rejection is an esm::Error with a one-line
// message that names the field or tensor.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/io/esmw.h directly"
#endif

#include <cmath>
#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <limits>
#include <memory>
#include <string>
#include <unordered_map>
#include <utility>
#include <vector>

namespace esm {

// ---------------------------------------------------------------------------
// Model configuration (shared with the model code).

// The three ESMStereo sizes: cost volume at 1/16 (S), 1/8 (M), 1/4 (L).
enum class Variant { S, M, L };

// Cost-volume kind: group-wise correlation ("gwc") or normalised correlation ("nc").
enum class CostVolume { Gwc, NormCorr };

// "S", "M" or "L".
inline const char* variant_name(Variant v) {
  switch (v) {
    case Variant::S: return "S";
    case Variant::M: return "M";
    case Variant::L: return "L";
  }
  return "?";
}

// "gwc" or "nc".
inline const char* cost_volume_name(CostVolume c) {
  switch (c) {
    case CostVolume::Gwc: return "gwc";
    case CostVolume::NormCorr: return "nc";
  }
  return "?";
}

// The cost volume's downscale of the variant: S 16, M 8, L 4 (D = max_disp / scale).
inline int variant_cv_scale(Variant v) {
  switch (v) {
    case Variant::S: return 16;
    case Variant::M: return 8;
    case Variant::L: return 4;
  }
  return 0;
}

// What an ESMW file says about the network its weights belong to.
struct ModelConfig {
  Variant variant = Variant::S;
  CostVolume cost = CostVolume::Gwc;
  int max_disp = 192;  // full-resolution disparity range; a multiple of variant_cv_scale(variant)

  // "S-gwc", "M-nc", ... (max_disp is not part of the name).
  std::string name() const { return std::string(variant_name(variant)) + "-" + cost_volume_name(cost); }

  bool operator==(const ModelConfig& o) const {
    return variant == o.variant && cost == o.cost && max_disp == o.max_disp;
  }
  bool operator!=(const ModelConfig& o) const { return !(*this == o); }
};

namespace esmw {
constexpr char kMagic[4] = {'E', 'S', 'M', 'W'};
constexpr uint32_t kVersion = 1;              // format version (independent of ESM_VERSION)
constexpr uint32_t kEndianTag = 0x01020304u;  // stored as bytes 04 03 02 01
constexpr uint64_t kFixedHeaderBytes = 64;    // the fixed header before the tensor table
constexpr uint64_t kDataAlignment = 64;       // data section and every tensor's data
constexpr uint32_t kMaxTensors = 100000;      // tensor_count limit
constexpr uint64_t kMaxNameBytes = 255;       // tensor name length limit (bytes of UTF-8)
constexpr uint64_t kMinEntryBytes = 35;       // smallest table entry: 1-byte name, rank 1
constexpr int kMaxDisp = 4096;                // max_disp limit
// dtype codes in the tensor table (not the values of esm::DType).
constexpr uint8_t kCodeF32 = 0;
constexpr uint8_t kCodeF16 = 1;
constexpr uint8_t kCodeI64 = 2;
}  // namespace esmw

// Throws InvalidArgument unless `c` has a known variant and cost volume and
// 1 <= max_disp <= 4096 with max_disp a multiple of variant_cv_scale(variant).
inline void validate_model_config(const ModelConfig& c) {
  const int v = static_cast<int>(c.variant), k = static_cast<int>(c.cost);
  ESM_REQUIRE(v >= 0 && v <= 2, ErrorCode::InvalidArgument, "model config: unknown variant ", v);
  ESM_REQUIRE(k >= 0 && k <= 1, ErrorCode::InvalidArgument, "model config: unknown cost volume ", k);
  const int scale = variant_cv_scale(c.variant);
  ESM_REQUIRE(c.max_disp >= 1 && c.max_disp <= esmw::kMaxDisp && c.max_disp % scale == 0, ErrorCode::InvalidArgument,
              "model config ", c.name(), ": max_disp ", c.max_disp, " must be in 1..", esmw::kMaxDisp,
              " and a multiple of ", scale);
}

// Parses "S-gwc", "M-nc", "L-gwc", ... (case-sensitive); throws InvalidArgument otherwise.
inline ModelConfig model_config_from_name(const std::string& name, int max_disp = 192) {
  ModelConfig c;
  c.max_disp = max_disp;
  const std::size_t dash = name.find('-');
  const std::string v = name.substr(0, dash), k = dash == std::string::npos ? "" : name.substr(dash + 1);
  ESM_REQUIRE((v == "S" || v == "M" || v == "L") && (k == "gwc" || k == "nc"), ErrorCode::InvalidArgument,
              "unknown model '", name, "': expected S, M or L, then -gwc or -nc");
  c.variant = v == "S" ? Variant::S : v == "M" ? Variant::M : Variant::L;
  c.cost = k == "gwc" ? CostVolume::Gwc : CostVolume::NormCorr;
  validate_model_config(c);
  return c;
}

// ---------------------------------------------------------------------------
// Loaded weights.

// A tensor the caller expects in a weight file: its name and exact shape.
struct TensorSpec {
  std::string name;
  Shape shape;
};

// How load_esmw treats valid-but-suspicious content.
struct LoadOptions {
  bool reject_nonfinite = true;                        // NaN/Inf in a float tensor -> Format error
  uint64_t max_file_bytes = io::kDefaultMaxFileBytes;  // larger files -> ResourceLimit
};

// A model configuration plus an ordered list of named tensors. Tensors
// loaded from ESMW are views into one shared buffer (the file, read once).
class WeightFile {
 public:
  WeightFile() = default;

  // Builds a weight set from tensors already in memory (converters, tests).
  // Names must be unique (InvalidArgument otherwise); `buffer` is the
  // storage the tensors view, if there is one; `source` names it in errors.
  WeightFile(ModelConfig config, std::vector<std::pair<std::string, Tensor>> tensors,
             std::shared_ptr<Buffer> buffer = nullptr, std::string source = "weights")
      : config_(config), tensors_(std::move(tensors)), buffer_(std::move(buffer)), source_(std::move(source)) {
    index_.reserve(tensors_.size());
    for (std::size_t i = 0; i < tensors_.size(); ++i)
      ESM_REQUIRE(index_.emplace(tensors_[i].first, i).second, ErrorCode::InvalidArgument, source_,
                  ": duplicate tensor name '", tensors_[i].first, "'");
  }

  // The model configuration stored in the file.
  const ModelConfig& config() const { return config_; }

  // Whether a tensor of this name exists.
  bool has(const std::string& name) const { return index_.count(name) != 0; }

  // The tensor (a view, dtype as stored); throws Format naming a missing tensor.
  const Tensor& get(const std::string& name) const {
    auto it = index_.find(name);
    ESM_REQUIRE(it != index_.end(), ErrorCode::Format, source_, ": no tensor named '", name, "' (", tensors_.size(),
                " tensors, model ", config_.name(), ")");
    return tensors_[it->second].second;
  }

  // The tensor as float32: the stored view itself for float32 storage (no
  // copy: do not write through it), a new float32 tensor otherwise.
  Tensor get_float(const std::string& name) const {
    const Tensor& t = get(name);
    return t.dtype() == DType::F32 ? t : t.to_float();
  }

  // Tensor names in file order.
  std::vector<std::string> names() const {
    std::vector<std::string> n;
    n.reserve(tensors_.size());
    for (auto& kv : tensors_) n.push_back(kv.first);
    return n;
  }

  // All (name, tensor) pairs in file order.
  const std::vector<std::pair<std::string, Tensor>>& tensors() const { return tensors_; }
  std::size_t size() const { return tensors_.size(); }

  // The one buffer every loaded tensor views (null for in-memory weight sets).
  const std::shared_ptr<Buffer>& buffer() const { return buffer_; }
  // The file path (or "ESMW buffer") the weights came from.
  const std::string& source() const { return source_; }

 private:
  ModelConfig config_;
  std::vector<std::pair<std::string, Tensor>> tensors_;
  std::unordered_map<std::string, std::size_t> index_;
  std::shared_ptr<Buffer> buffer_;
  std::string source_;
};

// ---------------------------------------------------------------------------
namespace detail {
namespace esmw_impl {

inline uint16_t rd16(const uint8_t* p) { return static_cast<uint16_t>(p[0] | (p[1] << 8)); }
inline uint32_t rd32(const uint8_t* p) {
  return uint32_t(p[0]) | uint32_t(p[1]) << 8 | uint32_t(p[2]) << 16 | uint32_t(p[3]) << 24;
}
inline uint64_t rd64(const uint8_t* p) { return uint64_t(rd32(p)) | uint64_t(rd32(p + 4)) << 32; }
inline void wr16(uint8_t* p, uint16_t v) {
  p[0] = uint8_t(v);
  p[1] = uint8_t(v >> 8);
}
inline void wr32(uint8_t* p, uint32_t v) {
  for (int i = 0; i < 4; ++i) p[i] = uint8_t(v >> (8 * i));
}
inline void wr64(uint8_t* p, uint64_t v) {
  for (int i = 0; i < 8; ++i) p[i] = uint8_t(v >> (8 * i));
}

inline uint64_t align_up(uint64_t n) {
  return (n + esmw::kDataAlignment - 1) / esmw::kDataAlignment * esmw::kDataAlignment;
}

inline bool host_is_little_endian() {
  const uint32_t one = 1;
  uint8_t b;
  std::memcpy(&b, &one, 1);
  return b == 1;
}

inline std::string hex(uint64_t v, int digits = 8) {
  char buf[24];
  std::snprintf(buf, sizeof(buf), "0x%0*llx", digits, static_cast<unsigned long long>(v));
  return buf;
}

// A name for messages: quoted, every byte outside printable ASCII as \xNN.
inline std::string quote_name(const std::string& s) {
  std::string out = "'";
  for (unsigned char ch : s) {
    if (ch >= 0x20 && ch < 0x7f && ch != '\\' && ch != '\'') {
      out += static_cast<char>(ch);
    } else {
      char buf[8];
      std::snprintf(buf, sizeof(buf), "\\x%02x", ch);
      out += buf;
    }
  }
  return out + "'";
}

// Index of the first byte that breaks strict UTF-8 (no overlong forms, no
// surrogates, nothing above U+10FFFF), or npos when valid.
inline std::size_t utf8_error_at(const std::string& s) {
  const auto* p = reinterpret_cast<const unsigned char*>(s.data());
  const std::size_t n = s.size();
  std::size_t i = 0;
  while (i < n) {
    const unsigned c = p[i];
    std::size_t len;
    unsigned lo = 0x80, hi = 0xbf;  // allowed range of the second byte
    if (c < 0x80)
      len = 1;
    else if (c >= 0xc2 && c <= 0xdf)
      len = 2;
    else if (c == 0xe0)
      len = 3, lo = 0xa0;
    else if ((c >= 0xe1 && c <= 0xec) || c == 0xee || c == 0xef)
      len = 3;
    else if (c == 0xed)
      len = 3, hi = 0x9f;
    else if (c == 0xf0)
      len = 4, lo = 0x90;
    else if (c >= 0xf1 && c <= 0xf3)
      len = 4;
    else if (c == 0xf4)
      len = 4, hi = 0x8f;
    else
      return i;
    if (len > n - i) return i;
    for (std::size_t k = 1; k < len; ++k) {
      const unsigned b = p[i + k];
      if (k == 1 ? (b < lo || b > hi) : (b < 0x80 || b > 0xbf)) return i;
    }
    i += len;
  }
  return std::string::npos;
}

// Why `name` is not a valid ESMW tensor name, or "" when it is.
inline std::string name_problem(const std::string& name) {
  if (name.empty()) return "is empty";
  if (name.size() > esmw::kMaxNameBytes)
    return str_cat("is ", name.size(), " bytes long, more than the limit of ", esmw::kMaxNameBytes);
  const std::size_t nul = name.find('\0');
  if (nul != std::string::npos) return str_cat("contains a NUL byte at position ", nul);
  const std::size_t bad = utf8_error_at(name);
  if (bad != std::string::npos) return str_cat("is not valid UTF-8 (byte ", bad, ")");
  return "";
}

inline bool dtype_from_code(uint8_t code, DType* out) {
  switch (code) {
    case esmw::kCodeF32: *out = DType::F32; return true;
    case esmw::kCodeF16: *out = DType::F16; return true;
    case esmw::kCodeI64: *out = DType::I64; return true;
    default: return false;
  }
}

inline uint8_t code_of(DType t) {
  switch (t) {
    case DType::F32: return esmw::kCodeF32;
    case DType::F16: return esmw::kCodeF16;
    case DType::I64: return esmw::kCodeI64;
    default: break;
  }
  fail(ErrorCode::Internal, "ESMW: no dtype code for ", dtype_name(t));
}

// a * b without overflow: false when the product exceeds INT64_MAX.
inline bool mul_fits(uint64_t a, uint64_t b, uint64_t* out) {
  constexpr uint64_t kMax = static_cast<uint64_t>(std::numeric_limits<int64_t>::max());
  if (a != 0 && b > kMax / a) return false;
  *out = a * b;
  return true;
}

inline std::string dims_str(const std::vector<int64_t>& d) {
  std::string s = "[";
  for (std::size_t i = 0; i < d.size(); ++i) s += (i ? ", " : "") + std::to_string(d[i]);
  return s + "]";
}

// Prefixes every message with the file (or buffer) it is about.
struct Ctx {
  std::string src;
  template <typename... Args>
  [[noreturn]] void fail(ErrorCode code, const Args&... args) const {
    ::esm::fail(code, src, ": ", args...);
  }
};

inline std::string list_names(const std::vector<std::string>& names, std::size_t max_shown = 8) {
  std::string s;
  for (std::size_t i = 0; i < names.size() && i < max_shown; ++i) s += (i ? ", " : "") + quote_name(names[i]);
  if (names.size() > max_shown) s += str_cat(" and ", names.size() - max_shown, " more");
  return s;
}

// Index of the first non-finite element of float tensor data, or -1.
inline int64_t first_nonfinite(const uint8_t* p, uint64_t n, DType t, bool* is_nan) {
  if (t == DType::F32) {
    for (uint64_t i = 0; i < n; ++i) {
      const uint32_t bits = rd32(p + 4 * i);
      if ((bits & 0x7f800000u) == 0x7f800000u) {
        *is_nan = (bits & 0x007fffffu) != 0;
        return static_cast<int64_t>(i);
      }
    }
  } else if (t == DType::F16) {
    for (uint64_t i = 0; i < n; ++i) {
      const uint16_t bits = rd16(p + 2 * i);
      if ((bits & 0x7c00u) == 0x7c00u) {
        *is_nan = (bits & 0x03ffu) != 0;
        return static_cast<int64_t>(i);
      }
    }
  }
  return -1;
}

struct Entry {
  std::string name;
  DType dtype;
  std::vector<int64_t> dims;
  uint64_t offset, size;
  uint32_t crc;
};

inline void check_expected(const Ctx& c, const WeightFile& wf, const std::vector<TensorSpec>& expected) {
  std::unordered_map<std::string, const TensorSpec*> want;
  want.reserve(expected.size());
  for (const TensorSpec& s : expected)
    ESM_REQUIRE(want.emplace(s.name, &s).second, ErrorCode::InvalidArgument, c.src, ": the expected tensor list names ",
                quote_name(s.name), " twice");
  std::vector<std::string> missing, unexpected;
  for (const TensorSpec& s : expected)
    if (!wf.has(s.name)) missing.push_back(s.name);
  bool module_prefix = false;
  for (auto& kv : wf.tensors())
    if (!want.count(kv.first)) {
      unexpected.push_back(kv.first);
      module_prefix = module_prefix || kv.first.rfind("module.", 0) == 0;
    }
  if (!missing.empty())
    c.fail(ErrorCode::Format, missing.size(), " tensor(s) the ", wf.config().name(),
           " model expects are missing: ", list_names(missing), " (file has ", wf.size(), " tensors, model expects ",
           expected.size(), ")");
  if (!unexpected.empty())
    c.fail(ErrorCode::Format, unexpected.size(), " unexpected tensor(s) the ", wf.config().name(),
           " model does not use: ", list_names(unexpected),
           module_prefix ? " (names must not carry DataParallel's 'module.' prefix)" : "");
  std::vector<std::string> wrong;
  for (const TensorSpec& s : expected) {
    const Shape& got = wf.get(s.name).shape();
    if (got != s.shape)
      wrong.push_back(str_cat(quote_name(s.name), " has shape ", got.str(), ", expected ", s.shape.str()));
  }
  if (!wrong.empty()) {
    std::string msg = str_cat(wrong.size(), " tensor(s) have the wrong shape: ");
    for (std::size_t i = 0; i < wrong.size() && i < 4; ++i) msg += (i ? "; " : "") + wrong[i];
    if (wrong.size() > 4) msg += str_cat("; and ", wrong.size() - 4, " more");
    c.fail(ErrorCode::ShapeMismatch, msg);
  }
}

// The validating parser behind load_esmw*: `buf` holds the whole file, 64-byte aligned.
inline WeightFile parse(std::shared_ptr<Buffer> buf, const std::string& source, const std::vector<TensorSpec>* expected,
                        const LoadOptions& opt) {
  using namespace esmw;
  const Ctx c{source};
  if (!host_is_little_endian())
    c.fail(ErrorCode::Unsupported, "ESMW tensor data is little-endian and this host is big-endian");
  const uint8_t* p = buf->data();
  const uint64_t size = buf->size();

  // Fixed header: identification first, so foreign files get a clear message.
  if (size < kFixedHeaderBytes)
    c.fail(ErrorCode::Format, "file has ", size, " bytes, too small for the ", kFixedHeaderBytes,
           "-byte ESMW header (empty or truncated file)");
  if (std::memcmp(p, kMagic, 4) != 0)
    c.fail(ErrorCode::Format, "bad magic ", hex(rd32(p)), " (bytes ",
           quote_name(std::string(reinterpret_cast<const char*>(p), 4)), "), expected 'ESMW': not an ESMW file");
  const uint32_t tag = rd32(p + 8);
  if (tag == 0x04030201u)
    c.fail(ErrorCode::Format,
           "field 'endian_tag' is byte-swapped (0x04030201): the file was written big-endian, ESMW is "
           "little-endian");
  if (tag != kEndianTag) c.fail(ErrorCode::Format, "field 'endian_tag' is ", hex(tag), ", expected ", hex(kEndianTag));
  const uint32_t version = rd32(p + 4);
  if (version != kVersion)
    c.fail(ErrorCode::Format, "field 'version' is ", version, ", this reader supports format version ", kVersion);
  const uint64_t header_size = rd32(p + 12);
  if (header_size < kFixedHeaderBytes)
    c.fail(ErrorCode::Format, "field 'header_size' is ", header_size, ", smaller than the ", kFixedHeaderBytes,
           "-byte fixed header");
  if (header_size > size - 4)
    c.fail(ErrorCode::Format, "field 'header_size' is ", header_size,
           ": the header and its 4-byte CRC do not fit in the ", size, "-byte file (truncated?)");
  const uint32_t stored_hcrc = rd32(p + header_size), hcrc = crc32(p, static_cast<std::size_t>(header_size));
  if (stored_hcrc != hcrc)
    c.fail(ErrorCode::Checksum, "header checksum mismatch: stored ", hex(stored_hcrc), ", computed ", hex(hcrc),
           " over bytes [0, ", header_size, ") (corrupted header or tensor table)");

  // The rest of the fixed header (now known to be what the writer wrote).
  const uint32_t tensor_count = rd32(p + 16);
  if (p[20] > 2) c.fail(ErrorCode::Format, "field 'variant' is ", int(p[20]), ", expected 0 (S), 1 (M) or 2 (L)");
  if (p[21] > 1) c.fail(ErrorCode::Format, "field 'cost_volume' is ", int(p[21]), ", expected 0 (gwc) or 1 (nc)");
  ModelConfig config;
  config.variant = static_cast<Variant>(p[20]);
  config.cost = static_cast<CostVolume>(p[21]);
  if (rd16(p + 22) != 0) c.fail(ErrorCode::Format, "field 'reserved16' (offset 22) is ", rd16(p + 22), ", must be 0");
  const uint32_t max_disp = rd32(p + 24);
  const uint32_t scale = static_cast<uint32_t>(variant_cv_scale(config.variant));
  if (max_disp < 1 || max_disp > static_cast<uint32_t>(kMaxDisp) || max_disp % scale != 0)
    c.fail(ErrorCode::Format, "field 'max_disp' is ", max_disp, ", expected 1..", kMaxDisp, " and a multiple of ",
           scale, " (the cost-volume scale of variant ", variant_name(config.variant), ")");
  config.max_disp = static_cast<int>(max_disp);
  const uint32_t flags = rd32(p + 28);
  if (flags != 0)
    c.fail(ErrorCode::Format, "field 'flags' is ", hex(flags), ", but format version 1 defines no flags (must be 0)");
  for (uint64_t k = 48; k < 64; ++k)
    if (p[k] != 0) c.fail(ErrorCode::Format, "reserved header byte at offset ", k, " is ", hex(p[k], 2), ", must be 0");
  if (tensor_count > kMaxTensors)
    c.fail(ErrorCode::Format, "field 'tensor_count' is ", tensor_count, ", more than the limit of ", kMaxTensors);
  const uint64_t table_bytes = header_size - kFixedHeaderBytes;
  if (uint64_t(tensor_count) * kMinEntryBytes > table_bytes)
    c.fail(ErrorCode::Format, "field 'tensor_count' is ", tensor_count, ", but a ", table_bytes,
           "-byte tensor table holds at most ", table_bytes / kMinEntryBytes, " entries");
  const uint64_t data_offset = rd64(p + 32), want_data_offset = align_up(header_size + 4);
  if (data_offset != want_data_offset)
    c.fail(ErrorCode::Format, "field 'data_offset' is ", data_offset, ", expected ", want_data_offset,
           " (header_size + 4 rounded up to a multiple of ", kDataAlignment, ")");
  const uint64_t data_size = rd64(p + 40);
  if (data_size % kDataAlignment != 0)
    c.fail(ErrorCode::Format, "field 'data_size' is ", data_size, ", not a multiple of ", kDataAlignment);
  if (data_offset > size || data_size > size - data_offset)
    c.fail(ErrorCode::Format, "file is truncated: it has ", size, " bytes, but data_offset ", data_offset,
           " + data_size ", data_size, " needs more");
  if (data_size < size - data_offset)
    c.fail(ErrorCode::Format, "file has ", size, " bytes, ", size - data_offset - data_size, " more than data_offset ",
           data_offset, " + data_size ", data_size, " (trailing bytes)");
  for (uint64_t k = header_size + 4; k < data_offset; ++k)
    if (p[k] != 0)
      c.fail(ErrorCode::Format, "nonzero padding byte ", hex(p[k], 2), " at offset ", k,
             " (between the header CRC and the data section)");

  // Tensor table: every read is bounds-checked against header_size.
  std::vector<Entry> entries;
  entries.reserve(tensor_count);
  std::unordered_map<std::string, uint32_t> seen;
  seen.reserve(tensor_count);
  uint64_t pos = kFixedHeaderBytes, running = 0;
  for (uint32_t i = 0; i < tensor_count; ++i) {
    std::string tn = str_cat("tensor #", i);  // becomes "tensor 'name'" once the name is known
    auto need = [&](uint64_t n, const char* field) {
      if (n > header_size - pos)
        c.fail(ErrorCode::Format, tn, ": field '", field, "' at offset ", pos,
               " runs past the end of the tensor table (header_size ", header_size, ")");
    };
    Entry e;
    need(2, "name_len");
    const uint64_t name_len = rd16(p + pos);
    pos += 2;
    if (name_len == 0) c.fail(ErrorCode::Format, "tensor #", i, ": field 'name_len' is 0 (names must not be empty)");
    if (name_len > kMaxNameBytes)
      c.fail(ErrorCode::Format, "tensor #", i, ": field 'name_len' is ", name_len, ", more than the limit of ",
             kMaxNameBytes, " bytes");
    need(name_len, "name");
    e.name.assign(reinterpret_cast<const char*>(p + pos), static_cast<std::size_t>(name_len));
    pos += name_len;
    const std::string why = name_problem(e.name);
    if (!why.empty()) c.fail(ErrorCode::Format, "tensor #", i, ": name ", quote_name(e.name), " ", why);
    auto dup = seen.emplace(e.name, i);
    if (!dup.second)
      c.fail(ErrorCode::Format, "duplicate tensor name ", quote_name(e.name), " (tensors #", dup.first->second, " and #", i,
             ")");
    tn = "tensor " + quote_name(e.name);
    need(4, "dtype");
    const uint8_t code = p[pos], rank = p[pos + 1];
    const uint16_t reserved = rd16(p + pos + 2);
    pos += 4;
    if (!dtype_from_code(code, &e.dtype))
      c.fail(ErrorCode::Format, tn, ": field 'dtype' is ", int(code),
             ", expected 0 (float32), 1 (float16) or 2 (int64)");
    if (rank < 1 || rank > kMaxRank)
      c.fail(ErrorCode::Format, tn, ": field 'rank' is ", int(rank), ", expected 1..", kMaxRank);
    if (reserved != 0) c.fail(ErrorCode::Format, tn, ": field 'reserved' is ", reserved, ", must be 0");
    need(8u * rank, "shape");
    uint64_t numel = 1;
    bool numel_ok = true;
    for (int k = 0; k < rank; ++k) {
      const int64_t d = static_cast<int64_t>(rd64(p + pos));
      pos += 8;
      if (d < 0) c.fail(ErrorCode::Format, tn, ": dimension ", k, " of its shape is ", d, " (negative)");
      e.dims.push_back(d);
      numel_ok = numel_ok && mul_fits(numel, static_cast<uint64_t>(d), &numel);
    }
    if (!numel_ok) c.fail(ErrorCode::Format, tn, ": shape ", dims_str(e.dims), " has more than 2^63-1 elements");
    uint64_t want_size = 0;
    if (!mul_fits(numel, dtype_size(e.dtype), &want_size))
      c.fail(ErrorCode::Format, tn, ": shape ", dims_str(e.dims), " of ", dtype_name(e.dtype),
             " needs more than 2^63-1 bytes");
    need(20, "offset");
    e.offset = rd64(p + pos);
    e.size = rd64(p + pos + 8);
    e.crc = rd32(p + pos + 16);
    pos += 20;
    if (e.size != want_size)
      c.fail(ErrorCode::Format, tn, ": field 'byte_size' is ", e.size, ", expected ", want_size, " (", numel,
             " elements of ", dtype_name(e.dtype), ", shape ", dims_str(e.dims), ")");
    if (e.offset != running)
      c.fail(ErrorCode::Format, tn, ": field 'offset' is ", e.offset, ", expected ", running,
             " (the running sum of the previous tensors' sizes, each rounded up to ", kDataAlignment, ")");
    if (e.size > data_size - e.offset)
      c.fail(ErrorCode::Format, tn, ": data [", e.offset, ", ", e.offset, " + ", e.size,
             ") runs past the end of the data section (data_size ", data_size, ")");
    running = e.offset + align_up(e.size);  // <= data_size: both are multiples of 64
    entries.push_back(std::move(e));
  }
  if (pos != header_size)
    c.fail(ErrorCode::Format, "the tensor table ends at offset ", pos, ", but field 'header_size' is ", header_size,
           " (", header_size - pos, " unparsed bytes)");
  if (running != data_size)
    c.fail(ErrorCode::Format, "field 'data_size' is ", data_size, ", but the tensors fill ", running,
           " bytes (with padding)");

  // Data: padding, checksums, values.
  std::vector<std::pair<std::string, Tensor>> tensors;
  tensors.reserve(entries.size());
  for (Entry& e : entries) {
    const std::string tn = "tensor " + quote_name(e.name);
    const uint8_t* d = p + data_offset + e.offset;
    for (uint64_t k = e.size; k < align_up(e.size); ++k)
      if (d[k] != 0)
        c.fail(ErrorCode::Format, tn, ": nonzero padding byte ", hex(d[k], 2), " at offset ",
               data_offset + e.offset + k, " after its data");
    const uint32_t crc = crc32(d, static_cast<std::size_t>(e.size));
    if (crc != e.crc)
      c.fail(ErrorCode::Checksum, tn, ": data checksum mismatch: stored ", hex(e.crc), ", computed ", hex(crc),
             " (corrupted tensor data)");
    if (opt.reject_nonfinite) {
      bool is_nan = false;
      const int64_t bad = first_nonfinite(d, e.size / dtype_size(e.dtype), e.dtype, &is_nan);
      if (bad >= 0)
        c.fail(ErrorCode::Format, tn, ": element ", bad, " is ", is_nan ? "NaN" : "infinite",
               " (non-finite weights are rejected; LoadOptions::reject_nonfinite)");
    }
    tensors.emplace_back(std::move(e.name), Tensor::view_of(buf, static_cast<std::size_t>(data_offset + e.offset),
                                                            Shape(e.dims), e.dtype));
  }
  WeightFile wf(config, std::move(tensors), buf, source);
  if (expected) check_expected(c, wf, *expected);
  return wf;
}

}  // namespace esmw_impl
}  // namespace detail

// ---------------------------------------------------------------------------
// Loading.

// Validates and loads the ESMW bytes in `buffer` (the whole file). Tensors
// view `buffer` directly when its data is 64-byte aligned; otherwise the
// bytes are copied once into an aligned buffer. `expected`, when given, is
// the exact list of tensors the caller needs (no more, no fewer, same shapes).
inline WeightFile load_esmw_from_memory(std::shared_ptr<Buffer> buffer,
                                        const std::vector<TensorSpec>* expected = nullptr,
                                        const LoadOptions& options = {}) {
  ESM_REQUIRE(buffer != nullptr, ErrorCode::InvalidArgument, "load_esmw_from_memory: null buffer");
  if (buffer->size() > 0 && reinterpret_cast<uintptr_t>(buffer->data()) % esmw::kDataAlignment != 0) {
    auto copy = Buffer::allocate(buffer->size());
    std::memcpy(copy->data(), buffer->data(), buffer->size());
    buffer = std::move(copy);
  }
  return detail::esmw_impl::parse(std::move(buffer), "ESMW buffer", expected, options);
}

// Same, from `size` bytes at `data` (copied once into an aligned buffer).
inline WeightFile load_esmw_from_memory(const void* data, std::size_t size,
                                        const std::vector<TensorSpec>* expected = nullptr,
                                        const LoadOptions& options = {}) {
  ESM_REQUIRE(data != nullptr || size == 0, ErrorCode::InvalidArgument, "load_esmw_from_memory: null data");
  auto buf = Buffer::allocate(size);
  if (size > 0) std::memcpy(buf->data(), data, size);
  return detail::esmw_impl::parse(std::move(buf), "ESMW buffer", expected, options);
}

// Same, from a byte vector (copied once).
inline WeightFile load_esmw_from_memory(const std::vector<uint8_t>& bytes,
                                        const std::vector<TensorSpec>* expected = nullptr,
                                        const LoadOptions& options = {}) {
  return load_esmw_from_memory(bytes.data(), bytes.size(), expected, options);
}

// Reads the ESMW file at `path` once into one aligned buffer and validates
// it (see load_esmw_from_memory). Throws Io when the file cannot be read,
// ResourceLimit when it exceeds options.max_file_bytes, Format, Checksum or
// ShapeMismatch when its content is wrong; messages start with the path.
inline WeightFile load_esmw(const std::string& path, const std::vector<TensorSpec>* expected = nullptr,
                            const LoadOptions& options = {}) {
  auto buf = io::read_file(path, options.max_file_bytes);
  return detail::esmw_impl::parse(std::move(buf), "ESMW file '" + path + "'", expected, options);
}

// ---------------------------------------------------------------------------
// Writing.

// The ESMW bytes for `config` and `tensors` (in that order). Float tensors
// (float32, float16, bfloat16; any strides) are stored as `storage`
// (DType::F32 or DType::F16, rounding to nearest even); int64 tensors are
// stored as int64. Throws InvalidArgument for an invalid config or storage
// type, an undefined tensor, a bad or duplicate name, a non-finite value or
// a value that overflows float16.
inline std::vector<uint8_t> serialize_esmw(const ModelConfig& config,
                                           const std::vector<std::pair<std::string, Tensor>>& tensors,
                                           DType storage = DType::F32) {
  using namespace esmw;
  using namespace detail::esmw_impl;
  const char* who = "save_esmw";
  validate_model_config(config);
  ESM_REQUIRE(storage == DType::F32 || storage == DType::F16, ErrorCode::InvalidArgument, who,
              ": storage must be float32 or float16, got ", dtype_name(storage));
  ESM_REQUIRE(tensors.size() <= kMaxTensors, ErrorCode::InvalidArgument, who, ": ", tensors.size(),
              " tensors, more than the limit of ", kMaxTensors);

  struct Item {
    const std::string* name;
    DType dtype;
    std::vector<int64_t> dims;
    Tensor src;  // contiguous; float32 for float storage
    uint64_t size, offset;
  };
  std::vector<Item> items;
  items.reserve(tensors.size());
  std::unordered_map<std::string, std::size_t> seen;
  uint64_t header_size = kFixedHeaderBytes, running = 0;
  for (const auto& kv : tensors) {
    const std::string& name = kv.first;
    const Tensor& t = kv.second;
    const std::string why = name_problem(name);
    ESM_REQUIRE(why.empty(), ErrorCode::InvalidArgument, who, ": tensor name ", quote_name(name), " ", why);
    ESM_REQUIRE(seen.emplace(name, items.size()).second, ErrorCode::InvalidArgument, who, ": duplicate tensor name ",
                quote_name(name));
    ESM_REQUIRE(t.defined(), ErrorCode::InvalidArgument, who, ": tensor ", quote_name(name), " is undefined");
    ESM_REQUIRE(t.rank() >= 1 && t.rank() <= kMaxRank, ErrorCode::InvalidArgument, who, ": tensor ", quote_name(name),
                " has rank ", t.rank(), ", expected 1..", kMaxRank);
    Item it;
    it.name = &name;
    it.dims = t.shape().to_vector();
    if (t.dtype() == DType::I64) {
      it.dtype = DType::I64;
      it.src = t.contiguous();
    } else {
      it.dtype = storage;
      it.src = t.dtype() == DType::F32 ? t.contiguous() : t.to_float();
      const float* f = it.src.data<float>();
      const int64_t n = it.src.numel();
      for (int64_t i = 0; i < n; ++i) {
        ESM_REQUIRE(std::isfinite(f[i]), ErrorCode::InvalidArgument, who, ": tensor ", quote_name(name), " element ", i,
                    " is ", std::isnan(f[i]) ? "NaN" : "infinite", " (ESMW stores finite weights only)");
        ESM_REQUIRE(storage != DType::F16 || std::isfinite(half_to_float(float_to_half(f[i]))),
                    ErrorCode::InvalidArgument, who, ": tensor ", quote_name(name), " element ", i, " = ", f[i],
                    " overflows float16 (largest finite value 65504)");
      }
    }
    it.size = static_cast<uint64_t>(checked_mul(t.numel(), static_cast<int64_t>(dtype_size(it.dtype)), "tensor bytes"));
    it.offset = running;
    running += align_up(it.size);
    header_size += 2 + name.size() + 4 + 8 * it.dims.size() + 20;
    items.push_back(std::move(it));
  }
  ESM_REQUIRE(header_size <= 0xffffffffu, ErrorCode::InvalidArgument, who, ": tensor table too large");
  const uint64_t data_offset = align_up(header_size + 4), data_size = running;
  std::vector<uint8_t> out(static_cast<std::size_t>(data_offset + data_size), 0);
  uint8_t* p = out.data();

  std::memcpy(p, kMagic, 4);
  wr32(p + 4, kVersion);
  wr32(p + 8, kEndianTag);
  wr32(p + 12, static_cast<uint32_t>(header_size));
  wr32(p + 16, static_cast<uint32_t>(items.size()));
  p[20] = static_cast<uint8_t>(config.variant);
  p[21] = static_cast<uint8_t>(config.cost);
  wr32(p + 24, static_cast<uint32_t>(config.max_disp));
  wr64(p + 32, data_offset);
  wr64(p + 40, data_size);

  uint64_t pos = kFixedHeaderBytes;
  for (const Item& it : items) {
    uint8_t* d = p + data_offset + it.offset;
    const int64_t n = it.src.numel();
    if (it.dtype == DType::F16) {
      const float* f = it.src.data<float>();
      for (int64_t i = 0; i < n; ++i) wr16(d + 2 * i, float_to_half(f[i]).bits);
    } else if (it.size > 0) {
      std::memcpy(d,
                  it.dtype == DType::I64 ? static_cast<const void*>(it.src.data<int64_t>())
                                         : static_cast<const void*>(it.src.data<float>()),
                  static_cast<std::size_t>(it.size));
    }
    wr16(p + pos, static_cast<uint16_t>(it.name->size()));
    std::memcpy(p + pos + 2, it.name->data(), it.name->size());
    pos += 2 + it.name->size();
    p[pos] = code_of(it.dtype);
    p[pos + 1] = static_cast<uint8_t>(it.dims.size());
    pos += 4;
    for (int64_t dim : it.dims) {
      wr64(p + pos, static_cast<uint64_t>(dim));
      pos += 8;
    }
    wr64(p + pos, it.offset);
    wr64(p + pos + 8, it.size);
    wr32(p + pos + 16, crc32(d, static_cast<std::size_t>(it.size)));
    pos += 20;
  }
  ESM_CHECK(pos == header_size);
  wr32(p + header_size, crc32(p, static_cast<std::size_t>(header_size)));
  return out;
}

// Writes `tensors` as an ESMW file at `path` (see serialize_esmw), atomically:
// a temporary file next to `path` is renamed over it only when complete, so
// a failure leaves any earlier file at `path` untouched and nothing behind.
inline void save_esmw(const std::string& path, const ModelConfig& config,
                      const std::vector<std::pair<std::string, Tensor>>& tensors, DType storage = DType::F32) {
  const std::vector<uint8_t> bytes = serialize_esmw(config, tensors, storage);
  io::write_file_atomic(path, [&](FILE* f) { io::write_bytes(f, bytes.data(), bytes.size()); });
}

}  // namespace esm
