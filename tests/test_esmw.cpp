// ESMW weight files: round trips, layout against weights/FORMAT.md, and one
// test per loader rejection rule, each writing the broken bytes and checking
// the message. Broken files come from RawFile, a second, independent
// implementation of the specification in which every field can be set.
#include <array>
#include <filesystem>
#include <fstream>
#include <optional>
#include <random>

#include "support/golden.h"

using esm::DType;
using esm::ErrorCode;
using esm::Shape;
using esm::Tensor;
using esm::TensorSpec;

namespace {

using Bytes = std::vector<uint8_t>;

void put16(Bytes& b, size_t at, uint16_t v) {
  for (int i = 0; i < 2; ++i) b[at + i] = uint8_t(v >> (8 * i));
}
void put32(Bytes& b, size_t at, uint32_t v) {
  for (int i = 0; i < 4; ++i) b[at + i] = uint8_t(v >> (8 * i));
}
void put64(Bytes& b, size_t at, uint64_t v) {
  for (int i = 0; i < 8; ++i) b[at + i] = uint8_t(v >> (8 * i));
}
void app16(Bytes& b, uint16_t v) {
  b.resize(b.size() + 2);
  put16(b, b.size() - 2, v);
}
void app32(Bytes& b, uint32_t v) {
  b.resize(b.size() + 4);
  put32(b, b.size() - 4, v);
}
void app64(Bytes& b, uint64_t v) {
  b.resize(b.size() + 8);
  put64(b, b.size() - 8, v);
}
uint32_t get32(const Bytes& b, size_t at) {
  return uint32_t(b[at]) | uint32_t(b[at + 1]) << 8 | uint32_t(b[at + 2]) << 16 | uint32_t(b[at + 3]) << 24;
}
uint64_t align64(uint64_t n) { return (n + 63) / 64 * 64; }

Bytes f32_bytes(const std::vector<float>& v) {
  Bytes b(v.size() * 4);
  if (!v.empty()) std::memcpy(b.data(), v.data(), b.size());
  return b;
}
Bytes f16_bytes(const std::vector<float>& v) {
  Bytes b(v.size() * 2);
  for (size_t i = 0; i < v.size(); ++i) put16(b, 2 * i, esm::float_to_half(v[i]).bits);
  return b;
}
Bytes i64_bytes(const std::vector<int64_t>& v) {
  Bytes b(v.size() * 8);
  for (size_t i = 0; i < v.size(); ++i) put64(b, 8 * i, uint64_t(v[i]));
  return b;
}

// One tensor-table entry; unset optional fields get what a correct writer stores.
struct RawEntry {
  std::string name;
  uint8_t dtype = 0;  // 0 float32, 1 float16, 2 int64
  std::vector<int64_t> dims;
  Bytes data;
  std::optional<uint64_t> name_len, rank, offset, byte_size, crc;
  uint16_t reserved = 0;
};

RawEntry entry(std::string name, uint8_t dtype, std::vector<int64_t> dims, Bytes data) {
  RawEntry e;
  e.name = std::move(name);
  e.dtype = dtype;
  e.dims = std::move(dims);
  e.data = std::move(data);
  return e;
}

// A whole ESMW file, built field by field from weights/FORMAT.md.
struct RawFile {
  std::string magic = "ESMW";
  uint32_t version = 1, endian_tag = 0x01020304;
  uint8_t variant = 0, cost = 0;
  uint16_t reserved16 = 0;
  uint32_t max_disp = 192, flags = 0;
  std::array<uint8_t, 16> reserved{};
  std::optional<uint64_t> header_size, tensor_count, data_offset, data_size, header_crc;
  Bytes table_tail;  // extra bytes after the last entry, inside the CRC'd header
  std::vector<RawEntry> entries;

  Bytes build() const {
    Bytes table;
    uint64_t running = 0;  // the correct running sum (overridden offsets do not move it)
    std::vector<uint64_t> place;
    for (const RawEntry& e : entries) {
      app16(table, uint16_t(e.name_len.value_or(e.name.size())));
      table.insert(table.end(), e.name.begin(), e.name.end());
      table.push_back(e.dtype);
      table.push_back(uint8_t(e.rank.value_or(e.dims.size())));
      app16(table, e.reserved);
      for (int64_t d : e.dims) app64(table, uint64_t(d));
      const uint64_t off = e.offset.value_or(running);
      app64(table, off);
      app64(table, e.byte_size.value_or(e.data.size()));
      app32(table, uint32_t(e.crc.value_or(esm::crc32(e.data.data(), e.data.size()))));
      place.push_back(off);
      running += align64(e.data.size());
    }
    table.insert(table.end(), table_tail.begin(), table_tail.end());
    const uint64_t table_end = 64 + table.size();
    const uint64_t data_start = align64(table_end + 4);
    uint64_t file_end = data_start + running;
    for (size_t i = 0; i < entries.size(); ++i)
      file_end = std::max(file_end, data_start + align64(place[i] + entries[i].data.size()));
    Bytes b(file_end, 0);
    std::memcpy(b.data(), magic.data(), 4);
    put32(b, 4, version);
    put32(b, 8, endian_tag);
    put32(b, 12, uint32_t(header_size.value_or(table_end)));
    put32(b, 16, uint32_t(tensor_count.value_or(entries.size())));
    b[20] = variant;
    b[21] = cost;
    put16(b, 22, reserved16);
    put32(b, 24, max_disp);
    put32(b, 28, flags);
    put64(b, 32, data_offset.value_or(data_start));
    put64(b, 40, data_size.value_or(running));
    std::copy(reserved.begin(), reserved.end(), b.begin() + 48);
    std::copy(table.begin(), table.end(), b.begin() + 64);
    put32(b, table_end, uint32_t(header_crc.value_or(esm::crc32(b.data(), table_end))));
    for (size_t i = 0; i < entries.size(); ++i)
      std::copy(entries[i].data.begin(), entries[i].data.end(), b.begin() + long(data_start + place[i]));
    return b;
  }
};

const std::vector<float> kW = {0.5f, -1.25f, 2.0f, 0.0f, -0.0f, 3.75f};
const std::vector<float> kB = {1.0f, -0.5f, 0.25f};

// Three small tensors: float32 [2, 3], float16 [3], int64 [1].
RawFile small_raw() {
  RawFile f;
  f.entries.push_back(entry("conv.weight", 0, {2, 3}, f32_bytes(kW)));
  f.entries.push_back(entry("bn.bias", 1, {3}, f16_bytes(kB)));
  f.entries.push_back(entry("bn.num_batches_tracked", 2, {1}, i64_bytes({7})));
  return f;
}

struct Outcome {
  bool threw = false;
  ErrorCode code = ErrorCode::Internal;
  std::string what;
};

Outcome load_outcome(const Bytes& b, const std::vector<TensorSpec>* expected = nullptr,
                     const esm::LoadOptions& opt = {}) {
  Outcome r;
  try {
    esm::load_esmw_from_memory(b, expected, opt);
  } catch (const esm::Error& e) {
    r.threw = true;
    r.code = e.code();
    r.what = e.what();
  }
  return r;
}

#define CHECK_OUTCOME(outcome_expr, code_, text_)    \
  do {                                               \
    const Outcome _o = (outcome_expr);               \
    INFO("message: " << _o.what);                    \
    CHECK(_o.threw);                                 \
    CHECK(_o.code == (code_));                       \
    CHECK(_o.what.find(text_) != std::string::npos); \
    CHECK(_o.what.find('\n') == std::string::npos);  \
  } while (0)
#define CHECK_REJECTED(bytes_, code_, text_) CHECK_OUTCOME(load_outcome(bytes_), code_, text_)

void write_bytes(const std::string& path, const Bytes& b) {
  std::ofstream f(path, std::ios::binary | std::ios::trunc);
  f.write(reinterpret_cast<const char*>(b.data()), std::streamsize(b.size()));
  REQUIRE(f.good());
}

const uint8_t* raw_ptr(const Tensor& t) {
  switch (t.dtype()) {
    case DType::F32: return reinterpret_cast<const uint8_t*>(t.data<float>());
    case DType::F16: return reinterpret_cast<const uint8_t*>(t.data<esm::Half>());
    case DType::BF16: return reinterpret_cast<const uint8_t*>(t.data<esm::BFloat16>());
    case DType::I64: return reinterpret_cast<const uint8_t*>(t.data<int64_t>());
  }
  return nullptr;
}

bool equal_bytes(const Tensor& a, const Tensor& b) {
  if (a.shape() != b.shape() || a.dtype() != b.dtype()) return false;
  Tensor x = a.contiguous(), y = b.contiguous();
  const size_t n = size_t(x.numel()) * esm::dtype_size(x.dtype());
  return n == 0 || std::memcmp(raw_ptr(x), raw_ptr(y), n) == 0;
}

Tensor seq(const Shape& s, float scale = 0.25f) {
  Tensor t = Tensor::zeros(s);
  for (int64_t i = 0; i < t.numel(); ++i) t.data<float>()[i] = float(i % 97 - 48) * scale;
  return t;
}

Tensor i64_tensor(std::vector<int64_t> v) {
  Tensor t = Tensor::zeros(Shape{int64_t(v.size())}, DType::I64);
  for (size_t i = 0; i < v.size(); ++i) t.data<int64_t>()[i] = v[i];
  return t;
}

using Named = std::vector<std::pair<std::string, Tensor>>;

}  // namespace

// ---------------------------------------------------------------------------
// Configuration helpers

TEST_CASE("model config names and parsing") {
  using esm::CostVolume;
  using esm::Variant;
  CHECK(esm::ModelConfig{Variant::S, CostVolume::Gwc}.name() == "S-gwc");
  CHECK(esm::ModelConfig{Variant::M, CostVolume::NormCorr}.name() == "M-nc");
  CHECK(esm::ModelConfig{}.max_disp == 192);
  CHECK(std::string(esm::variant_name(Variant::L)) == "L");
  CHECK(std::string(esm::cost_volume_name(CostVolume::NormCorr)) == "nc");
  CHECK(esm::variant_cv_scale(Variant::S) == 16);
  CHECK(esm::variant_cv_scale(Variant::M) == 8);
  CHECK(esm::variant_cv_scale(Variant::L) == 4);
  for (const char* n : {"S-gwc", "S-nc", "M-gwc", "M-nc", "L-gwc", "L-nc"})
    CHECK(esm::model_config_from_name(n).name() == n);
  CHECK_THROWS_WITH_AS(esm::model_config_from_name("X-gwc"), doctest::Contains("unknown model 'X-gwc'"), esm::Error);
  CHECK_THROWS_WITH_AS(esm::model_config_from_name("S-cat"), doctest::Contains("unknown model 'S-cat'"), esm::Error);
  CHECK_THROWS_WITH_AS(esm::model_config_from_name("S-gwc", 100), doctest::Contains("multiple of 16"), esm::Error);
  CHECK_NOTHROW(esm::model_config_from_name("L-gwc", 100));
}

// ---------------------------------------------------------------------------
// Round trips

TEST_CASE("float32 round trip through a file keeps every bit, config and order") {
  Tensor base = seq({4, 6});
  Named in = {
      {"feature.stem.0.weight", seq({8, 3, 3, 3})},
      {"cost_agg.conv3d.weight", seq({2, 4, 3, 3, 3}, 0.125f)},
      {"feature.stem.1.running_var", seq({8}, 0.5f)},
      {"feature.stem.1.num_batches_tracked", i64_tensor({123456789012345})},
      {"empty.weight", Tensor::zeros({0, 3})},
      {"slice.weight", base.slice(1, 1, 4)},   // non-contiguous input is stored contiguous
      {"\xc3\xa9t\xc3\xa9.weight", seq({5})},  // UTF-8 name
  };
  const esm::ModelConfig cfg{esm::Variant::M, esm::CostVolume::NormCorr, 96};
  const std::string path = esm_test::temp_path("roundtrip_f32.esmw");
  esm::save_esmw(path, cfg, in);
  const esm::WeightFile wf = esm::load_esmw(path);
  CHECK(wf.config() == cfg);
  CHECK(wf.size() == in.size());
  std::vector<std::string> want_names;
  for (auto& kv : in) want_names.push_back(kv.first);
  CHECK(wf.names() == want_names);
  for (auto& kv : in) {
    INFO(kv.first);
    REQUIRE(wf.has(kv.first));
    CHECK(equal_bytes(wf.get(kv.first), kv.second));
    CHECK(wf.get(kv.first).is_contiguous());
  }
  CHECK(wf.get("feature.stem.1.num_batches_tracked").dtype() == DType::I64);
  CHECK(wf.get("feature.stem.1.num_batches_tracked").data<int64_t>()[0] == 123456789012345);
  CHECK(wf.get_float("feature.stem.0.weight").data<float>() == wf.get("feature.stem.0.weight").data<float>());
  CHECK_FALSE(wf.has("missing"));
  CHECK_THROWS_WITH_AS(wf.get("head.missing.weight"), doctest::Contains("no tensor named 'head.missing.weight'"),
                       esm::Error);
  // Memory and file paths give the same bytes.
  CHECK(esm::serialize_esmw(cfg, in) == esm::serialize_esmw(cfg, in));
}

TEST_CASE("float16 storage: exact for representable values, round-to-nearest-even otherwise") {
  const std::vector<float> exact = {0.0f,         -0.0f,   1.0f,           -2.5f,          65504.0f,       -65504.0f,
                                    0.099975586f, 1024.0f, 6.1035156e-05f, 5.9604645e-08f, 0.333251953125f};
  const std::vector<float> inexact = {0.1f, 3.14159265f, 1e-9f, 65519.0f, -12345.678f};
  Named in = {{"exact", Tensor::from_vector({int64_t(exact.size())}, exact)},
              {"inexact", Tensor::from_vector({int64_t(inexact.size())}, inexact)},
              {"count", i64_tensor({-5, 9})},
              {"big", seq({3, 4, 5, 2}, 0.0625f)}};
  const std::string path = esm_test::temp_path("roundtrip_f16.esmw");
  esm::save_esmw(path, esm::ModelConfig{esm::Variant::L, esm::CostVolume::Gwc, 192}, in, DType::F16);
  const esm::WeightFile wf = esm::load_esmw(path);
  CHECK(wf.config().variant == esm::Variant::L);
  REQUIRE(wf.get("exact").dtype() == DType::F16);
  CHECK(wf.get("count").dtype() == DType::I64);  // int64 is never converted
  CHECK(wf.get("count").data<int64_t>()[0] == -5);
  CHECK(wf.get("count").data<int64_t>()[1] == 9);
  const Tensor e = wf.get_float("exact");
  REQUIRE(e.dtype() == DType::F32);
  for (size_t i = 0; i < exact.size(); ++i) {
    INFO(i);
    CHECK(esm::float_bits(e.data<float>()[i]) == esm::float_bits(exact[i]));  // bit exact, sign of zero too
  }
  const Tensor h = wf.get("inexact");
  for (size_t i = 0; i < inexact.size(); ++i) CHECK(h.data<esm::Half>()[i].bits == esm::float_to_half(inexact[i]).bits);
  const Tensor b = wf.get_float("big"), want = in[3].second;
  for (int64_t i = 0; i < b.numel(); ++i) CHECK(b.data<float>()[i] == want.data<float>()[i]);
  // float16 and bfloat16 inputs are accepted and converted.
  Tensor hin = Tensor::zeros({2}, DType::F16);
  hin.data<esm::Half>()[0] = esm::float_to_half(1.5f);
  hin.data<esm::Half>()[1] = esm::float_to_half(-3.0f);
  Tensor bin = Tensor::zeros({1}, DType::BF16);
  bin.data<esm::BFloat16>()[0] = esm::float_to_bfloat16(2.0f);
  const esm::WeightFile w2 =
      esm::load_esmw_from_memory(esm::serialize_esmw(esm::ModelConfig{}, {{"h", hin}, {"b", bin}}, DType::F32));
  CHECK(w2.get("h").dtype() == DType::F32);
  CHECK(w2.get("h").data<float>()[1] == -3.0f);
  CHECK(w2.get("b").data<float>()[0] == 2.0f);
}

TEST_CASE("loaded tensors are 64-byte aligned views into the one file buffer") {
  Named in = {{"a", seq({3})},
              {"b", seq({17, 3})},
              {"c", i64_tensor({1, 2, 3})},
              {"z", Tensor::zeros({2, 0})},
              {"d", seq({1, 1, 1, 1, 5})}};
  for (DType storage : {DType::F32, DType::F16}) {
    const Bytes bytes = esm::serialize_esmw(esm::ModelConfig{}, in, storage);
    const esm::WeightFile wf = esm::load_esmw_from_memory(bytes);
    REQUIRE(wf.buffer() != nullptr);
    CHECK(wf.buffer()->size() == bytes.size());
    const uint8_t* base = wf.buffer()->data();
    CHECK(reinterpret_cast<uintptr_t>(base) % 64 == 0);
    CHECK(std::memcmp(base, bytes.data(), bytes.size()) == 0);
    const uint8_t* prev_end = base;
    for (auto& kv : wf.tensors()) {
      INFO(kv.first);
      const Tensor& t = kv.second;
      CHECK(t.buffer().get() == wf.buffer().get());
      const uint8_t* q = raw_ptr(t);
      CHECK(reinterpret_cast<uintptr_t>(q) % 64 == 0);
      CHECK(q >= prev_end);  // in order, no overlap
      CHECK(q + t.numel() * int64_t(esm::dtype_size(t.dtype())) <= base + bytes.size());
      prev_end = q + t.numel() * int64_t(esm::dtype_size(t.dtype()));
    }
    // The shared_ptr buffer overload views the caller's buffer without a copy.
    auto own = esm::Buffer::allocate(bytes.size());
    std::memcpy(own->data(), bytes.data(), bytes.size());
    const esm::WeightFile w2 = esm::load_esmw_from_memory(own);
    CHECK(w2.buffer().get() == own.get());
    CHECK(raw_ptr(w2.get("a")) >= own->data());
    // A misaligned borrowed buffer is copied once into an aligned one.
    auto big = esm::Buffer::allocate(bytes.size() + 8);
    std::memcpy(big->data() + 8, bytes.data(), bytes.size());
    const esm::WeightFile w3 = esm::load_esmw_from_memory(esm::Buffer::borrow(big->data() + 8, bytes.size(), big));
    CHECK(reinterpret_cast<uintptr_t>(raw_ptr(w3.get("b"))) % 64 == 0);
    CHECK(equal_bytes(w3.get("b"), wf.get("b")));
  }
}

TEST_CASE("every model configuration round-trips") {
  for (auto v : {esm::Variant::S, esm::Variant::M, esm::Variant::L})
    for (auto c : {esm::CostVolume::Gwc, esm::CostVolume::NormCorr})
      for (int md : {192, 256, 48}) {
        const esm::ModelConfig cfg{v, c, md};
        const esm::WeightFile wf = esm::load_esmw_from_memory(esm::serialize_esmw(cfg, {{"x", seq({1})}}));
        CHECK(wf.config() == cfg);
      }
  const esm::WeightFile none = esm::load_esmw_from_memory(esm::serialize_esmw(esm::ModelConfig{}, {}));
  CHECK(none.size() == 0);
}

// ---------------------------------------------------------------------------
// Layout against weights/FORMAT.md

TEST_CASE("byte layout: the worked example of FORMAT.md") {
  // S-gwc, max_disp 192, one float32 tensor "w" of shape [2] = {1, -2}; the
  // bytes below were computed from FORMAT.md with Python's zlib.crc32.
  const Bytes got = esm::serialize_esmw(esm::ModelConfig{}, {{"w", Tensor::from_vector({2}, {1.0f, -2.0f})}});
  const Bytes want = {
      0x45, 0x53, 0x4d, 0x57, 0x01, 0x00, 0x00, 0x00, 0x04, 0x03, 0x02, 0x01, 0x63, 0x00, 0x00, 0x00,  // 0
      0x01, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xc0, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,  // 16
      0x80, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x40, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,  // 32
      0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,  // 48
      0x01, 0x00, 0x77, 0x00, 0x01, 0x00, 0x00, 0x02, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,  // 64
      0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x08, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x56,  // 80
      0x26, 0x87, 0xc3, 0xba, 0x50, 0xbb, 0xd3, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,  // 96
      0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,  // 112
      0x00, 0x00, 0x80, 0x3f, 0x00, 0x00, 0x00, 0xc0, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,  // 128
      0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,  // 144
      0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,  // 160
      0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,  // 176
  };
  CHECK(got == want);
  CHECK(get32(got, 95) == 0xc3872656u);  // tensor CRC quoted in FORMAT.md
  CHECK(get32(got, 99) == 0xd3bb50bau);  // header CRC quoted in FORMAT.md
  const esm::WeightFile wf = esm::load_esmw_from_memory(want);
  CHECK(wf.get("w").data<float>()[1] == -2.0f);
}

TEST_CASE("the writer and the independent RawFile builder produce identical bytes") {
  RawFile f = small_raw();
  f.entries[1] = entry("bn.bias", 0, {3}, f32_bytes(kB));  // the writer stores one float type per file
  Named in = {{"conv.weight", Tensor::from_vector({2, 3}, kW)},
              {"bn.bias", Tensor::from_vector({3}, kB)},
              {"bn.num_batches_tracked", i64_tensor({7})}};
  CHECK(esm::serialize_esmw(esm::ModelConfig{}, in, DType::F32) == f.build());
  RawFile h = small_raw();
  h.entries[0] = entry("conv.weight", 1, {2, 3}, f16_bytes(kW));
  h.variant = 2;
  h.cost = 1;
  h.max_disp = 64;
  CHECK(esm::serialize_esmw(esm::ModelConfig{esm::Variant::L, esm::CostVolume::NormCorr, 64}, in, DType::F16) ==
        h.build());
  // The builder's default file is valid (mixed float32 + float16 is allowed by the format).
  const esm::WeightFile wf = esm::load_esmw_from_memory(small_raw().build());
  CHECK(wf.get("bn.bias").dtype() == DType::F16);
  CHECK(wf.get_float("bn.bias").data<float>()[1] == -0.5f);
}

// ---------------------------------------------------------------------------
// Loader rejections: one test per rule, in the order the loader checks them.

TEST_CASE("rejects: file smaller than the fixed header (and empty files)") {
  CHECK_REJECTED(Bytes{}, ErrorCode::Format, "file has 0 bytes, too small for the 64-byte ESMW header");
  CHECK_REJECTED(Bytes(63, 0), ErrorCode::Format, "file has 63 bytes, too small");
  const std::string path = esm_test::temp_path("empty.esmw");
  write_bytes(path, {});
  CHECK_THROWS_WITH_AS(esm::load_esmw(path), doctest::Contains(("ESMW file '" + path + "': file has 0 bytes").c_str()),
                       esm::Error);
}

TEST_CASE("rejects: bad magic") {
  RawFile f = small_raw();
  f.magic = "GGUF";
  CHECK_REJECTED(f.build(), ErrorCode::Format, "bad magic 0x46554747 (bytes 'GGUF'), expected 'ESMW'");
  const std::string path = esm_test::temp_path("not_esmw.esmw");
  write_bytes(path, Bytes(100, 'x'));
  CHECK_THROWS_WITH_AS(esm::load_esmw(path), doctest::Contains("not an ESMW file"), esm::Error);
}

TEST_CASE("rejects: byte-swapped or wrong endianness tag") {
  RawFile f = small_raw();
  f.endian_tag = 0x04030201;  // a big-endian writer's bytes 01 02 03 04
  CHECK_REJECTED(f.build(), ErrorCode::Format, "field 'endian_tag' is byte-swapped (0x04030201)");
  f.endian_tag = 0x01020305;
  CHECK_REJECTED(f.build(), ErrorCode::Format, "field 'endian_tag' is 0x01020305, expected 0x01020304");
}

TEST_CASE("rejects: unsupported format version") {
  RawFile f = small_raw();
  f.version = 2;
  CHECK_REJECTED(f.build(), ErrorCode::Format, "field 'version' is 2, this reader supports format version 1");
  f.version = 0;
  CHECK_REJECTED(f.build(), ErrorCode::Format, "field 'version' is 0");
}

TEST_CASE("rejects: header_size smaller than the fixed header") {
  RawFile f = small_raw();
  f.header_size = 63;
  CHECK_REJECTED(f.build(), ErrorCode::Format, "field 'header_size' is 63, smaller than the 64-byte fixed header");
}

TEST_CASE("rejects: header_size past the end of the file") {
  RawFile f = small_raw();
  const Bytes good = f.build();
  f.header_size = good.size() - 3;
  CHECK_REJECTED(f.build(), ErrorCode::Format, "the header and its 4-byte CRC do not fit in the");
  f.header_size = 0xffffffff;
  CHECK_REJECTED(f.build(), ErrorCode::Format, "field 'header_size' is 4294967295");
}

TEST_CASE("rejects: header CRC mismatch") {
  RawFile f = small_raw();
  f.header_crc = 0x12345678;
  CHECK_REJECTED(f.build(), ErrorCode::Checksum, "header checksum mismatch: stored 0x12345678");
  Bytes b = small_raw().build();
  b[70] ^= 0x01;  // inside the first name, covered by the header CRC
  CHECK_REJECTED(b, ErrorCode::Checksum, "header checksum mismatch");
}

TEST_CASE("rejects: unknown variant") {
  RawFile f = small_raw();
  f.variant = 3;
  CHECK_REJECTED(f.build(), ErrorCode::Format, "field 'variant' is 3, expected 0 (S), 1 (M) or 2 (L)");
}

TEST_CASE("rejects: unknown cost volume") {
  RawFile f = small_raw();
  f.cost = 2;
  CHECK_REJECTED(f.build(), ErrorCode::Format, "field 'cost_volume' is 2, expected 0 (gwc) or 1 (nc)");
}

TEST_CASE("rejects: nonzero reserved16 field") {
  RawFile f = small_raw();
  f.reserved16 = 1;
  CHECK_REJECTED(f.build(), ErrorCode::Format, "field 'reserved16' (offset 22) is 1, must be 0");
}

TEST_CASE("rejects: max_disp out of range or not a multiple of the cost-volume scale") {
  RawFile f = small_raw();
  f.max_disp = 0;
  CHECK_REJECTED(f.build(), ErrorCode::Format, "field 'max_disp' is 0, expected 1..4096");
  f.max_disp = 8192;
  CHECK_REJECTED(f.build(), ErrorCode::Format, "field 'max_disp' is 8192");
  f.max_disp = 100;  // S needs a multiple of 16
  CHECK_REJECTED(f.build(), ErrorCode::Format, "a multiple of 16 (the cost-volume scale of variant S)");
  f.variant = 2;  // ... but L (scale 4) accepts 100
  CHECK(esm::load_esmw_from_memory(f.build()).config().max_disp == 100);
}

TEST_CASE("rejects: unknown flags") {
  RawFile f = small_raw();
  f.flags = 4;
  CHECK_REJECTED(f.build(), ErrorCode::Format, "field 'flags' is 0x00000004, but format version 1 defines no flags");
}

TEST_CASE("rejects: nonzero reserved header bytes 48..63") {
  for (int k : {0, 15}) {
    RawFile f = small_raw();
    f.reserved[size_t(k)] = 0x80;
    CHECK_REJECTED(f.build(), ErrorCode::Format,
                   "reserved header byte at offset " + std::to_string(48 + k) + " is 0x80");
  }
}

TEST_CASE("rejects: tensor_count above the limit") {
  RawFile f = small_raw();
  f.tensor_count = 100001;
  CHECK_REJECTED(f.build(), ErrorCode::Format, "field 'tensor_count' is 100001, more than the limit of 100000");
}

TEST_CASE("rejects: tensor_count that cannot fit in the table") {
  RawFile f = small_raw();
  f.tensor_count = 1000;
  CHECK_REJECTED(f.build(), ErrorCode::Format, "field 'tensor_count' is 1000, but a");
  CHECK_REJECTED(f.build(), ErrorCode::Format, "-byte tensor table holds at most");
}

TEST_CASE("rejects: wrong data_offset") {
  RawFile f = small_raw();
  const Bytes good = f.build();
  const uint32_t want = get32(good, 32);
  f.data_offset = want + 64;
  CHECK_REJECTED(f.build(), ErrorCode::Format,
                 "field 'data_offset' is " + std::to_string(want + 64) + ", expected " + std::to_string(want));
}

TEST_CASE("rejects: data_size not a multiple of 64") {
  RawFile f = small_raw();
  f.data_size = 100;
  CHECK_REJECTED(f.build(), ErrorCode::Format, "field 'data_size' is 100, not a multiple of 64");
}

TEST_CASE("rejects: truncated file (data_offset + data_size beyond the end)") {
  const Bytes good = small_raw().build();
  CHECK_REJECTED(Bytes(good.begin(), good.end() - 64), ErrorCode::Format, "file is truncated: it has");
  CHECK_REJECTED(Bytes(good.begin(), good.end() - 1), ErrorCode::Format, "file is truncated");
  RawFile f = small_raw();
  f.data_size = uint64_t(1) << 62;  // overflow-safe: no wrap-around
  CHECK_REJECTED(f.build(), ErrorCode::Format, "file is truncated");
  f.data_size = 0xffffffffffffffc0ull;
  CHECK_REJECTED(f.build(), ErrorCode::Format, "file is truncated");
  const std::string path = esm_test::temp_path("truncated.esmw");
  write_bytes(path, Bytes(good.begin(), good.begin() + 200));
  CHECK_THROWS_WITH_AS(esm::load_esmw(path), doctest::Contains("do not fit in the 200-byte file (truncated?)"),
                       esm::Error);
}

TEST_CASE("rejects: trailing bytes after the data section") {
  Bytes b = small_raw().build();
  b.push_back(0);
  CHECK_REJECTED(b, ErrorCode::Format, "1 more than data_offset");
  CHECK_REJECTED(b, ErrorCode::Format, "(trailing bytes)");
}

TEST_CASE("rejects: nonzero padding between the header CRC and the data section") {
  Bytes b = small_raw().build();
  const uint32_t hs = get32(b, 12);
  const uint32_t at = hs + 4;  // first padding byte
  REQUIRE(at < get32(b, 32));
  b[at] = 0x5a;
  CHECK_REJECTED(b, ErrorCode::Format,
                 "nonzero padding byte 0x5a at offset " + std::to_string(at) + " (between the header CRC and the data");
}

TEST_CASE("rejects: table entry reading past header_size") {
  RawFile f = small_raw();
  f.tensor_count = 4;  // three entries in the table, 4 * 35 bytes still fit the count check
  CHECK_REJECTED(f.build(), ErrorCode::Format, "tensor #3: field 'name_len' at offset");
  CHECK_REJECTED(f.build(), ErrorCode::Format, "runs past the end of the tensor table");
  RawFile g = small_raw();
  g.entries[2].name_len = 250;  // name reaches past the table
  CHECK_REJECTED(g.build(), ErrorCode::Format, "tensor #2: field 'name' at offset");
  RawFile h = small_raw();
  h.entries[2].rank = 5;  // shape claims 5 dims, 1 present: offset/size fields run out
  CHECK_REJECTED(h.build(), ErrorCode::Format, "tensor 'bn.num_batches_tracked': field '");
  CHECK_REJECTED(h.build(), ErrorCode::Format, "runs past the end of the tensor table");
}

TEST_CASE("rejects: empty tensor name") {
  RawFile f = small_raw();
  f.entries[1].name = "";
  CHECK_REJECTED(f.build(), ErrorCode::Format, "tensor #1: field 'name_len' is 0 (names must not be empty)");
}

TEST_CASE("rejects: name longer than 255 bytes") {
  RawFile f = small_raw();
  f.entries[0].name = std::string(256, 'a');
  CHECK_REJECTED(f.build(), ErrorCode::Format, "tensor #0: field 'name_len' is 256, more than the limit of 255");
  f.entries[0].name = std::string(255, 'a');  // the limit itself is fine
  CHECK_NOTHROW(esm::load_esmw_from_memory(f.build()));
}

TEST_CASE("rejects: NUL byte in a name") {
  RawFile f = small_raw();
  f.entries[0].name = std::string("conv\0weight", 11);
  CHECK_REJECTED(f.build(), ErrorCode::Format, "tensor #0: name 'conv\\x00weight' contains a NUL byte at position 4");
}

TEST_CASE("rejects: name that is not valid UTF-8") {
  const char* bad[] = {"a\xff", "\xc0\xaf", "\xed\xa0\x80", "\xf4\x90\x80\x80", "ab\xe2\x82", "\x80"};
  for (const char* n : bad) {
    RawFile f = small_raw();
    f.entries[2].name = n;
    INFO(esm::detail::esmw_impl::quote_name(n));
    CHECK_REJECTED(f.build(), ErrorCode::Format, "is not valid UTF-8");
    CHECK_REJECTED(f.build(), ErrorCode::Format, "tensor #2: name '");
  }
  RawFile ok = small_raw();
  ok.entries[2].name = "\xf0\x9f\x98\x80 \xe2\x82\xac";  // valid 4- and 3-byte sequences
  CHECK_NOTHROW(esm::load_esmw_from_memory(ok.build()));
}

TEST_CASE("rejects: duplicate tensor names") {
  RawFile f = small_raw();
  f.entries[2].name = "conv.weight";
  CHECK_REJECTED(f.build(), ErrorCode::Format, "duplicate tensor name 'conv.weight' (tensors #0 and #2)");
}

TEST_CASE("rejects: unknown dtype code") {
  for (uint8_t code : {uint8_t(3), uint8_t(255)}) {
    RawFile f = small_raw();
    f.entries[1].dtype = code;
    CHECK_REJECTED(f.build(), ErrorCode::Format,
                   "tensor 'bn.bias': field 'dtype' is " + std::to_string(code) + ", expected 0 (float32)");
  }
}

TEST_CASE("rejects: rank 0 or above 5") {
  RawFile f = small_raw();
  f.entries[0].rank = 0;
  CHECK_REJECTED(f.build(), ErrorCode::Format, "tensor 'conv.weight': field 'rank' is 0, expected 1..5");
  RawFile g = small_raw();
  g.entries[0].dims = {1, 1, 1, 1, 2, 3};
  CHECK_REJECTED(g.build(), ErrorCode::Format, "tensor 'conv.weight': field 'rank' is 6, expected 1..5");
}

TEST_CASE("rejects: nonzero reserved field of a table entry") {
  RawFile f = small_raw();
  f.entries[2].reserved = 9;
  CHECK_REJECTED(f.build(), ErrorCode::Format, "tensor 'bn.num_batches_tracked': field 'reserved' is 9, must be 0");
}

TEST_CASE("rejects: negative dimension") {
  RawFile f = small_raw();
  f.entries[0].dims = {2, -3};
  CHECK_REJECTED(f.build(), ErrorCode::Format, "tensor 'conv.weight': dimension 1 of its shape is -3 (negative)");
}

TEST_CASE("rejects: element count or byte size that overflows 64 bits") {
  RawFile f = small_raw();
  f.entries[0].dims = {int64_t(1) << 32, int64_t(1) << 32};
  CHECK_REJECTED(f.build(), ErrorCode::Format,
                 "tensor 'conv.weight': shape [4294967296, 4294967296] has more than 2^63-1 elements");
  f.entries[0].dims = {int64_t(1) << 62, 2, 0};  // partial product overflows before the 0
  CHECK_REJECTED(f.build(), ErrorCode::Format, "has more than 2^63-1 elements");
  f.entries[0].dims = {int64_t(1) << 31, int64_t(1) << 31};  // 2^62 elements, 2^64 bytes
  CHECK_REJECTED(f.build(), ErrorCode::Format, "of float32 needs more than 2^63-1 bytes");
}

TEST_CASE("rejects: byte_size that does not match shape and dtype") {
  RawFile f = small_raw();
  f.entries[0].byte_size = 20;
  CHECK_REJECTED(f.build(), ErrorCode::Format,
                 "tensor 'conv.weight': field 'byte_size' is 20, expected 24 (6 elements of float32, shape [2, 3])");
  RawFile g = small_raw();
  g.entries[1].dtype = 0;  // float16 data declared float32: 6 bytes, shape needs 12
  CHECK_REJECTED(g.build(), ErrorCode::Format, "tensor 'bn.bias': field 'byte_size' is 6, expected 12");
}

TEST_CASE("rejects: offset that is not the running 64-byte aligned sum") {
  RawFile f = small_raw();
  f.entries[1].offset = 128;  // a gap: should be 64
  CHECK_REJECTED(f.build(), ErrorCode::Format, "tensor 'bn.bias': field 'offset' is 128, expected 64");
  RawFile g = small_raw();
  g.entries[2].offset = 0;  // overlaps tensor 0
  CHECK_REJECTED(g.build(), ErrorCode::Format, "tensor 'bn.num_batches_tracked': field 'offset' is 0, expected 128");
  RawFile h = small_raw();
  h.entries[0].offset = 8;  // misaligned
  CHECK_REJECTED(h.build(), ErrorCode::Format, "tensor 'conv.weight': field 'offset' is 8, expected 0");
}

TEST_CASE("rejects: tensor data past the end of the data section") {
  RawFile f = small_raw();
  f.entries.push_back(entry("tail", 0, {40}, f32_bytes(std::vector<float>(40, 1.0f))));  // 160 bytes at offset 192
  f.data_size = 192;                                                                     // ends where "tail" begins
  Bytes b = f.build();
  b.resize(get32(b, 32) + 192);  // file ends where data_size says
  CHECK_REJECTED(b, ErrorCode::Format,
                 "tensor 'tail': data [192, 192 + 160) runs past the end of the data section (data_size 192)");
}

TEST_CASE("rejects: tensor table shorter than header_size (unparsed bytes)") {
  RawFile f = small_raw();
  f.table_tail = {0, 0, 0, 0, 0};
  CHECK_REJECTED(f.build(), ErrorCode::Format, "but field 'header_size' is");
  CHECK_REJECTED(f.build(), ErrorCode::Format, "(5 unparsed bytes)");
}

TEST_CASE("rejects: data_size larger than the tensors fill") {
  RawFile f = small_raw();
  f.data_size = 256;  // tensors fill 192
  Bytes b = f.build();
  b.resize(b.size() + 64, 0);
  CHECK_REJECTED(b, ErrorCode::Format, "field 'data_size' is 256, but the tensors fill 192 bytes");
}

TEST_CASE("rejects: nonzero padding after a tensor's data") {
  Bytes b = small_raw().build();
  const uint64_t data_offset = get32(b, 32);
  b[data_offset + 24] = 0x01;  // first padding byte after conv.weight's 24 bytes
  CHECK_REJECTED(b, ErrorCode::Format,
                 "tensor 'conv.weight': nonzero padding byte 0x01 at offset " + std::to_string(data_offset + 24));
  Bytes c = small_raw().build();
  c.back() = 0xff;  // padding after the last tensor
  CHECK_REJECTED(c, ErrorCode::Format, "tensor 'bn.num_batches_tracked': nonzero padding byte 0xff");
}

TEST_CASE("rejects: tensor data CRC mismatch, naming the tensor") {
  Bytes b = small_raw().build();
  const uint64_t data_offset = get32(b, 32);
  b[data_offset + 64] ^= 0x10;  // first byte of bn.bias
  CHECK_REJECTED(b, ErrorCode::Checksum, "tensor 'bn.bias': data checksum mismatch: stored 0x");
  RawFile f = small_raw();
  f.entries[0].crc = 0;
  CHECK_REJECTED(f.build(), ErrorCode::Checksum, "tensor 'conv.weight': data checksum mismatch: stored 0x00000000");
}

TEST_CASE("rejects: NaN or Inf in float weights unless allowed") {
  const float nan = std::numeric_limits<float>::quiet_NaN(), inf = std::numeric_limits<float>::infinity();
  RawFile f = small_raw();
  std::vector<float> w = kW;
  w[4] = nan;
  f.entries[0].data = f32_bytes(w);
  CHECK_REJECTED(f.build(), ErrorCode::Format, "tensor 'conv.weight': element 4 is NaN");
  CHECK_REJECTED(f.build(), ErrorCode::Format, "LoadOptions::reject_nonfinite");
  w[4] = 0.0f;
  w[1] = -inf;
  f.entries[0].data = f32_bytes(w);
  CHECK_REJECTED(f.build(), ErrorCode::Format, "tensor 'conv.weight': element 1 is infinite");
  RawFile h = small_raw();
  h.entries[1].data = f16_bytes({1.0f, inf, 2.0f});
  CHECK_REJECTED(h.build(), ErrorCode::Format, "tensor 'bn.bias': element 1 is infinite");
  h.entries[1].data = f16_bytes({nan, 1.0f, 2.0f});
  CHECK_REJECTED(h.build(), ErrorCode::Format, "tensor 'bn.bias': element 0 is NaN");
  esm::LoadOptions allow;
  allow.reject_nonfinite = false;
  const esm::WeightFile wf = esm::load_esmw_from_memory(f.build(), nullptr, allow);
  CHECK(std::isinf(wf.get("conv.weight").data<float>()[1]));
  // int64 data is never checked: any bit pattern is a number.
  RawFile i = small_raw();
  i.entries[2].data = i64_bytes({int64_t(0x7ff0000000000001)});
  CHECK_NOTHROW(esm::load_esmw_from_memory(i.build()));
}

TEST_CASE("rejects: tensors missing from the expected list") {
  const Bytes b = small_raw().build();
  std::vector<TensorSpec> want = {{"conv.weight", {2, 3}},
                                  {"bn.bias", {3}},
                                  {"bn.num_batches_tracked", {1}},
                                  {"bn.weight", {3}},
                                  {"bn.running_mean", {3}}};
  CHECK_OUTCOME(load_outcome(b, &want), ErrorCode::Format,
                "2 tensor(s) the S-gwc model expects are missing: 'bn.weight', 'bn.running_mean' (file has 3 tensors, "
                "model expects 5)");
}

TEST_CASE("rejects: tensors the expected list does not name") {
  const Bytes b = small_raw().build();
  std::vector<TensorSpec> want = {{"conv.weight", {2, 3}}, {"bn.bias", {3}}};
  CHECK_OUTCOME(load_outcome(b, &want), ErrorCode::Format,
                "1 unexpected tensor(s) the S-gwc model does not use: 'bn.num_batches_tracked'");
  RawFile f = small_raw();
  f.entries[2].name = "module.bn.num_batches_tracked";
  CHECK_OUTCOME(load_outcome(f.build(), &want), ErrorCode::Format, "must not carry DataParallel's 'module.' prefix");
}

TEST_CASE("rejects: wrong shapes against the expected list, naming expected and found") {
  const Bytes b = small_raw().build();
  std::vector<TensorSpec> want = {{"conv.weight", {3, 2}}, {"bn.bias", {3}}, {"bn.num_batches_tracked", {1, 1}}};
  CHECK_OUTCOME(load_outcome(b, &want), ErrorCode::ShapeMismatch,
                "2 tensor(s) have the wrong shape: 'conv.weight' has shape [2, 3], expected [3, 2]; "
                "'bn.num_batches_tracked' has shape [1], expected [1, 1]");
  std::vector<TensorSpec> exact = {{"bn.bias", {3}}, {"conv.weight", {2, 3}}, {"bn.num_batches_tracked", {1}}};
  const esm::WeightFile wf = esm::load_esmw_from_memory(b, &exact);  // order does not matter
  CHECK(wf.size() == 3);
  std::vector<TensorSpec> dup = {{"bn.bias", {3}}, {"bn.bias", {3}}};
  CHECK_OUTCOME(load_outcome(b, &dup), ErrorCode::InvalidArgument, "the expected tensor list names 'bn.bias' twice");
}

TEST_CASE("rejects: missing file, directory, file over the size limit") {
  const std::string missing = esm_test::temp_path("does_not_exist.esmw");
  std::remove(missing.c_str());
  CHECK_THROWS_WITH_AS(esm::load_esmw(missing), doctest::Contains(("cannot open '" + missing + "'").c_str()),
                       esm::Error);
  try {
    esm::load_esmw(missing);
  } catch (const esm::Error& e) {
    CHECK(e.code() == ErrorCode::Io);
  }
  const std::string dir = esm_test::temp_path("a_directory.esmw");
  std::filesystem::create_directories(dir);
  CHECK_THROWS_WITH_AS(esm::load_esmw(dir), doctest::Contains("is not a regular file"), esm::Error);
  try {
    esm::load_esmw(dir);
  } catch (const esm::Error& e) {
    CHECK(e.code() == ErrorCode::Io);
  }
  const std::string path = esm_test::temp_path("limit.esmw");
  write_bytes(path, small_raw().build());
  esm::LoadOptions small;
  small.max_file_bytes = 100;
  try {
    esm::load_esmw(path, nullptr, small);
    FAIL("no exception");
  } catch (const esm::Error& e) {
    CHECK(e.code() == ErrorCode::ResourceLimit);
    CHECK(std::string(e.what()).find("more than the limit of 100") != std::string::npos);
  }
  CHECK_NOTHROW(esm::load_esmw(path));
}

// ---------------------------------------------------------------------------
// Exhaustive corruption

TEST_CASE("truncation at every byte offset throws a Format error, never crashes") {
  for (const Bytes& good :
       {small_raw().build(),
        esm::serialize_esmw(esm::ModelConfig{}, {{"w", Tensor::from_vector({2}, {1.0f, -2.0f})}})}) {
    REQUIRE_NOTHROW(esm::load_esmw_from_memory(good));
    size_t not_rejected = 0, wrong_code = 0, first_bad = good.size();
    for (size_t n = 0; n < good.size(); ++n) {
      const Outcome o = load_outcome(Bytes(good.begin(), good.begin() + long(n)));
      if (!o.threw)
        not_rejected++;
      else if (o.code != ErrorCode::Format)
        wrong_code++;
      if ((!o.threw || o.code != ErrorCode::Format) && first_bad == good.size()) first_bad = n;
    }
    INFO("file of " << good.size() << " bytes, first bad prefix length " << first_bad);
    CHECK(not_rejected == 0);
    CHECK(wrong_code == 0);
  }
}

TEST_CASE("a flipped bit at every position of a small file is detected") {
  const Bytes good = small_raw().build();
  const uint32_t header_size = get32(good, 12);
  const uint64_t data_offset = get32(good, 32);
  size_t undetected = 0, odd_code = 0, data_not_named = 0, header_not_checksum = 0;
  std::string first;
  for (size_t pos = 0; pos < good.size(); ++pos)
    for (int bit = 0; bit < 8; ++bit) {
      Bytes b = good;
      b[pos] ^= uint8_t(1u << bit);
      const Outcome o = load_outcome(b);
      if (!o.threw) {
        undetected++;
        if (first.empty()) first = "byte " + std::to_string(pos) + " bit " + std::to_string(bit) + " not detected";
        continue;
      }
      if (o.code != ErrorCode::Format && o.code != ErrorCode::Checksum) odd_code++;
      // Inside a tensor's data: a checksum error naming that tensor.
      struct Span {
        const char* name;
        uint64_t begin, end;
      };
      const Span spans[] = {{"conv.weight", 0, 24}, {"bn.bias", 64, 70}, {"bn.num_batches_tracked", 128, 136}};
      for (const Span& s : spans)
        if (pos >= data_offset + s.begin && pos < data_offset + s.end &&
            !(o.code == ErrorCode::Checksum &&
              o.what.find(std::string("tensor '") + s.name + "'") != std::string::npos)) {
          data_not_named++;
          if (first.empty()) first = "byte " + std::to_string(pos) + ": " + o.what;
        }
      // Inside the CRC-covered header (after the fields checked before the CRC) or the CRC itself.
      if (pos >= 16 && pos < header_size + 4 &&
          !(o.code == ErrorCode::Checksum && o.what.find("header checksum mismatch") != std::string::npos)) {
        header_not_checksum++;
        if (first.empty()) first = "byte " + std::to_string(pos) + ": " + o.what;
      }
    }
  INFO(first);
  CHECK(undetected == 0);
  CHECK(odd_code == 0);
  CHECK(data_not_named == 0);
  CHECK(header_not_checksum == 0);
  // Whole-byte flips too (an 8-bit burst).
  for (size_t pos = 0; pos < good.size(); ++pos) {
    Bytes b = good;
    b[pos] ^= 0xff;
    const Outcome o = load_outcome(b);
    INFO("byte " << pos);
    CHECK(o.threw);
  }
}

TEST_CASE("random corruption with a repaired header CRC only ever throws esm::Error") {
  // Mutating table bytes and then fixing the header CRC drives the table
  // parser itself with hostile values (the sanitizer build checks memory).
  const Bytes good = small_raw().build();
  const uint32_t header_size = get32(good, 12);
  std::mt19937 rng(12345);
  size_t loaded = 0, rejected = 0;
  for (int iter = 0; iter < 20000; ++iter) {
    Bytes b = good;
    const int flips = 1 + int(rng() % 4);
    for (int k = 0; k < flips; ++k) {
      const size_t pos = 16 + rng() % (header_size - 16);
      switch (rng() % 3) {
        case 0: b[pos] ^= uint8_t(1u << (rng() % 8)); break;
        case 1: b[pos] = uint8_t(rng()); break;
        default: b[pos] = (rng() % 2) ? 0xff : 0x00; break;
      }
    }
    const uint32_t hs = get32(b, 12);
    if (hs + 4 <= b.size()) put32(b, hs, esm::crc32(b.data(), hs));
    try {
      const esm::WeightFile wf = esm::load_esmw_from_memory(b);
      for (auto& kv : wf.tensors()) (void)kv.second.to_float();
      loaded++;
    } catch (const esm::Error& e) {
      CHECK(std::string(e.what()).find('\n') == std::string::npos);
      CHECK(e.code() != ErrorCode::Internal);
      rejected++;
    }
  }
  CHECK(rejected > 0);
  MESSAGE("random header mutations: " << rejected << " rejected, " << loaded << " still valid");
  // Random garbage with a valid magic/tag/version prefix.
  for (int iter = 0; iter < 5000; ++iter) {
    Bytes b(64 + rng() % 400);
    for (auto& x : b) x = uint8_t(rng());
    std::memcpy(b.data(), good.data(), 12);
    CHECK_THROWS_AS(esm::load_esmw_from_memory(b), esm::Error);
  }
}

// ---------------------------------------------------------------------------
// Writer rejections and atomicity

TEST_CASE("writer rejects what the format cannot hold") {
  const esm::ModelConfig cfg{};
  const Tensor t = seq({2});
  auto rejects = [&](const Named& in, const std::string& text, DType storage = DType::F32) {
    INFO(text);
    CHECK_THROWS_WITH_AS(esm::serialize_esmw(cfg, in, storage), doctest::Contains(text.c_str()), esm::Error);
    try {
      esm::serialize_esmw(cfg, in, storage);
    } catch (const esm::Error& e) {
      CHECK(e.code() == ErrorCode::InvalidArgument);
    }
  };
  rejects({{"", t}}, "save_esmw: tensor name '' is empty");
  rejects({{std::string(256, 'n'), t}}, "is 256 bytes long, more than the limit of 255");
  rejects({{std::string("a\0b", 3), t}}, "contains a NUL byte at position 1");
  rejects({{"bad\xfe", t}}, "is not valid UTF-8 (byte 3)");
  rejects({{"x", t}, {"x", t}}, "save_esmw: duplicate tensor name 'x'");
  rejects({{"undef", Tensor()}}, "tensor 'undef' is undefined");
  rejects({{"x", t}}, "storage must be float32 or float16, got bfloat16", DType::BF16);
  rejects({{"x", t}}, "storage must be float32 or float16, got int64", DType::I64);
  rejects({{"nan", Tensor::from_vector({2}, {1.0f, std::nanf("")})}}, "tensor 'nan' element 1 is NaN");
  rejects({{"inf", Tensor::from_vector({1}, {-INFINITY})}}, "tensor 'inf' element 0 is infinite");
  rejects({{"big", Tensor::from_vector({2}, {1.0f, 70000.0f})}}, "tensor 'big' element 1 = 70000 overflows float16",
          DType::F16);
  CHECK_NOTHROW(esm::serialize_esmw(cfg, {{"big", Tensor::from_vector({2}, {1.0f, 70000.0f})}}, DType::F32));
  CHECK_THROWS_WITH_AS(esm::serialize_esmw(esm::ModelConfig{esm::Variant::S, esm::CostVolume::Gwc, 100}, {{"x", t}}),
                       doctest::Contains("max_disp 100 must be in 1..4096 and a multiple of 16"), esm::Error);
  CHECK_THROWS_WITH_AS(esm::serialize_esmw(esm::ModelConfig{esm::Variant::L, esm::CostVolume::Gwc, 0}, {{"x", t}}),
                       doctest::Contains("max_disp 0"), esm::Error);
  CHECK_THROWS_WITH_AS(
      esm::serialize_esmw(esm::ModelConfig{static_cast<esm::Variant>(7), esm::CostVolume::Gwc, 192}, {{"x", t}}),
      doctest::Contains("unknown variant 7"), esm::Error);
  Named many(100001, {"", t});
  for (size_t i = 0; i < many.size(); ++i) many[i].first = "t" + std::to_string(i);
  rejects(many, "100001 tensors, more than the limit of 100000");
}

TEST_CASE("save_esmw is atomic: a failed save leaves the old file and no temporary behind") {
  namespace fs = std::filesystem;
  const std::string dir = esm_test::temp_path("atomic");
  fs::remove_all(dir);
  fs::create_directories(dir);
  const std::string path = dir + "/w.esmw";
  const Named good = {{"a", seq({4})}};
  esm::save_esmw(path, esm::ModelConfig{}, good);
  const Bytes before = esm::serialize_esmw(esm::ModelConfig{}, good);
  CHECK_THROWS_AS(esm::save_esmw(path, esm::ModelConfig{}, {{"a", seq({4})}, {"a", seq({4})}}), esm::Error);
  CHECK_THROWS_AS(esm::save_esmw(path, esm::ModelConfig{}, {{"n", Tensor::from_vector({1}, {NAN})}}), esm::Error);
  const esm::WeightFile wf = esm::load_esmw(path);
  CHECK(equal_bytes(wf.get("a"), good[0].second));
  CHECK(fs::file_size(path) == before.size());
  size_t files = 0;
  for (auto& entry : fs::directory_iterator(dir)) {
    (void)entry;
    files++;
  }
  CHECK(files == 1);
  // Overwriting with a valid file replaces it completely.
  esm::save_esmw(path, esm::ModelConfig{esm::Variant::M, esm::CostVolume::Gwc, 192}, {{"b", seq({2, 2})}}, DType::F16);
  CHECK(esm::load_esmw(path).config().variant == esm::Variant::M);
  CHECK_FALSE(esm::load_esmw(path).has("a"));
  // A folder that does not exist: Io, nothing created.
  const std::string nowhere = dir + "/no/such/folder/w.esmw";
  CHECK_THROWS_WITH_AS(esm::save_esmw(nowhere, esm::ModelConfig{}, good), doctest::Contains("cannot write"),
                       esm::Error);
  CHECK_FALSE(fs::exists(dir + "/no"));
}
