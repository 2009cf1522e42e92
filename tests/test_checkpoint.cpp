// PyTorch checkpoint reader: zip container, safe pickle interpreter, tensor
// conversion. Positive cases compare with fixtures written by
// tools/make_test_checkpoints.py (torch 1.13); negative cases build broken
// archives and pickles here with a tiny zip writer and pickle builder.
#include "support/golden.h"

#include <algorithm>
#include <cstdint>
#include <fstream>
#include <functional>
#include <map>
#include <string>
#include <vector>

namespace {

const std::string kDir = std::string(ESM_SOURCE_DIR) + "/tests/fixtures/ckpt";

std::string slurp(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  REQUIRE_MESSAGE(f.good(), "missing fixture " << path << " (run tools/make_test_checkpoints.py)");
  return std::string((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
}

bool contains(const std::string& s, const std::string& part) { return s.find(part) != std::string::npos; }

// A byte string from a literal that may hold NULs.
template <std::size_t N>
std::string B(const char (&s)[N]) {
  return std::string(s, N - 1);
}

struct Caught {
  bool thrown = false;
  bool esm_error = false;
  esm::ErrorCode code = esm::ErrorCode::Internal;
  std::string what;
};

// Runs f; records whether it threw, and what.
Caught catch_of(const std::function<void()>& f) {
  Caught c;
  try {
    f();
  } catch (const esm::Error& e) {
    c.thrown = c.esm_error = true;
    c.code = e.code();
    c.what = e.what();
  } catch (const std::exception& e) {
    c.thrown = true;
    c.what = std::string("non-esm exception: ") + e.what();
  }
  return c;
}

Caught load_error(const std::string& bytes) {
  return catch_of([&] { esm::load_checkpoint_from_memory(bytes.data(), bytes.size(), "test.pth"); });
}

// ---------------------------------------------------------------- tiny zip writer
void put16(std::string& s, uint32_t v) {
  s += char(v & 0xff);
  s += char((v >> 8) & 0xff);
}
void put32(std::string& s, uint32_t v) {
  put16(s, v & 0xffff);
  put16(s, v >> 16);
}
void put64(std::string& s, uint64_t v) {
  put32(s, uint32_t(v));
  put32(s, uint32_t(v >> 32));
}

struct ZEntry {
  std::string name, data;
  uint16_t method = 0;
  bool bad_crc = false;
};

struct ZipOptions {
  bool zip64 = false;  // ZIP64 extra fields (0xffffffff placeholders) + ZIP64 end records
  std::string comment;
};

std::string make_zip(const std::vector<ZEntry>& entries, const ZipOptions& o = ZipOptions()) {
  std::string out, cd;
  for (const ZEntry& e : entries) {
    const uint64_t off = out.size();
    const uint32_t crc = esm::crc32(e.data.data(), e.data.size()) ^ (e.bad_crc ? 1u : 0u);
    put32(out, 0x04034b50u);
    put16(out, o.zip64 ? 45 : 20);
    put16(out, 0);
    put16(out, e.method);
    put32(out, 0);  // time, date
    put32(out, crc);
    put32(out, o.zip64 ? 0xffffffffu : uint32_t(e.data.size()));
    put32(out, o.zip64 ? 0xffffffffu : uint32_t(e.data.size()));
    put16(out, uint32_t(e.name.size()));
    put16(out, o.zip64 ? 20 : 0);
    out += e.name;
    if (o.zip64) {
      put16(out, 1);
      put16(out, 16);
      put64(out, e.data.size());
      put64(out, e.data.size());
    }
    out += e.data;

    put32(cd, 0x02014b50u);
    put16(cd, 45);
    put16(cd, o.zip64 ? 45 : 20);
    put16(cd, 0);
    put16(cd, e.method);
    put32(cd, 0);
    put32(cd, crc);
    put32(cd, o.zip64 ? 0xffffffffu : uint32_t(e.data.size()));
    put32(cd, o.zip64 ? 0xffffffffu : uint32_t(e.data.size()));
    put16(cd, uint32_t(e.name.size()));
    put16(cd, o.zip64 ? 28 : 0);
    put16(cd, 0);  // comment
    put16(cd, 0);  // disk
    put16(cd, 0);
    put32(cd, 0);
    put32(cd, o.zip64 ? 0xffffffffu : uint32_t(off));
    cd += e.name;
    if (o.zip64) {
      put16(cd, 1);
      put16(cd, 24);
      put64(cd, e.data.size());
      put64(cd, e.data.size());
      put64(cd, off);
    }
  }
  const uint64_t cd_off = out.size(), n = entries.size();
  out += cd;
  if (o.zip64) {
    const uint64_t z64 = out.size();
    put32(out, 0x06064b50u);
    put64(out, 44);
    put16(out, 45);
    put16(out, 45);
    put32(out, 0);
    put32(out, 0);
    put64(out, n);
    put64(out, n);
    put64(out, cd.size());
    put64(out, cd_off);
    put32(out, 0x07064b50u);
    put32(out, 0);
    put64(out, z64);
    put32(out, 1);
  }
  put32(out, 0x06054b50u);
  put16(out, 0);
  put16(out, 0);
  put16(out, o.zip64 ? 0xffff : uint32_t(n));
  put16(out, o.zip64 ? 0xffff : uint32_t(n));
  put32(out, o.zip64 ? 0xffffffffu : uint32_t(cd.size()));
  put32(out, o.zip64 ? 0xffffffffu : uint32_t(cd_off));
  put16(out, uint32_t(o.comment.size()));
  out += o.comment;
  return out;
}

// ---------------------------------------------------------------- tiny pickle builder
struct Pk {
  std::string s;
  Pk& op(char c) {
    s += c;
    return *this;
  }
  Pk& opb(uint8_t c) {
    s += char(c);
    return *this;
  }
  Pk& str(const std::string& v) {
    s += 'X';
    put32(s, uint32_t(v.size()));
    s += v;
    return *this;
  }
  Pk& num(int64_t v) {
    if (v >= 0 && v < 256) {
      s += 'K';
      s += char(v);
    } else if (v >= INT32_MIN && v <= INT32_MAX) {
      s += 'J';
      put32(s, uint32_t(int32_t(v)));
    } else {
      s += char(0x8a);
      s += char(8);
      put64(s, uint64_t(v));
    }
    return *this;
  }
  Pk& global(const std::string& m, const std::string& n) {
    s += 'c';
    s += m + "\n" + n + "\n";
    return *this;
  }
  Pk& ints(const std::vector<int64_t>& v) {
    op('(');
    for (int64_t x : v) num(x);
    return op('t');
  }
  // _rebuild_tensor_v2(('storage', torch.<type>, key, 'cpu', numel), offset, size, stride, False, OrderedDict())
  Pk& tensor(const std::string& key, int64_t numel, int64_t offset, const std::vector<int64_t>& size,
             const std::vector<int64_t>& stride, const std::string& type = "FloatStorage") {
    global("torch._utils", "_rebuild_tensor_v2").op('(');
    op('(').str("storage").global("torch", type).str(key).str("cpu").num(numel).op('t').op('Q');
    num(offset).ints(size).ints(stride).opb(0x89);
    global("collections", "OrderedDict").op(')').op('R');
    return op('t').op('R');
  }
};

// A protocol-2 pickle of {name: tensor, ...}, optionally wrapped as {'epoch': e, 'model': {...}}.
std::string dict_pickle(const std::vector<std::pair<std::string, Pk>>& items) {
  Pk p;
  p.opb(0x80).opb(2).op('}').op('(');
  for (const auto& it : items) p.str(it.first).s += it.second.s;
  p.op('u').op('.');
  return p.s;
}

std::string float_bytes(const std::vector<float>& v) {
  std::string s(v.size() * 4, '\0');
  std::memcpy(&s[0], v.data(), s.size());
  return s;
}

// A torch-like archive "arch/": data.pkl, data/<key> for each storage, version, extras.
std::string make_ckpt(const std::string& pickle, const std::map<std::string, std::string>& storages,
                      const std::vector<ZEntry>& extra = {}, const ZipOptions& o = ZipOptions()) {
  std::vector<ZEntry> es;
  es.push_back({"arch/data.pkl", pickle});
  for (const auto& kv : storages) es.push_back({"arch/data/" + kv.first, kv.second});
  for (const auto& e : extra) es.push_back(e);
  es.push_back({"arch/version", "3\n"});
  return make_zip(es, o);
}

// ---------------------------------------------------------------- fixtures vs expected
struct Expected {
  std::string name, dtype, shape;
  int index;
};

std::vector<Expected> read_manifest(const std::string& fixture, std::string& epoch) {
  std::ifstream f(kDir + "/expected/" + fixture + "/manifest.txt");
  REQUIRE_MESSAGE(f.good(), "missing manifest for " << fixture);
  std::vector<Expected> out;
  std::string tag;
  while (f >> tag) {
    if (tag == "epoch") {
      f >> epoch;
    } else {
      Expected e;
      f >> e.index >> e.name >> e.dtype >> e.shape;
      out.push_back(e);
    }
  }
  return out;
}

std::string shape_of(const std::vector<int64_t>& v) {
  if (v.empty()) return "scalar";
  std::string s;
  for (std::size_t i = 0; i < v.size(); ++i) s += (i ? "," : "") + std::to_string(v[i]);
  return s;
}

void check_against_expected(const esm::Checkpoint& ck, const std::string& fixture) {
  std::string epoch;
  const auto want = read_manifest(fixture, epoch);
  if (epoch == "none") {
    CHECK_FALSE(ck.epoch.has_value());
  } else {
    REQUIRE(ck.epoch.has_value());
    CHECK(*ck.epoch == std::stoll(epoch));
  }
  REQUIRE(ck.tensors.size() == want.size());
  for (std::size_t i = 0; i < want.size(); ++i) {
    const auto& got = ck.tensors[i];
    INFO(fixture << " tensor " << i << " " << want[i].name);
    CHECK(got.name == want[i].name);
    CHECK(got.source_dtype == want[i].dtype);
    CHECK(shape_of(got.source_shape) == want[i].shape);
    CHECK(got.tensor.is_contiguous());
    const bool is_float = contains(want[i].dtype, "float");
    CHECK(got.tensor.dtype() == (is_float ? esm::DType::F32 : esm::DType::I64));
    char file[16];
    std::snprintf(file, sizeof file, "%03d.npy", want[i].index);
    const esm::Tensor expect = esm_test::load_npy(kDir + "/expected/" + fixture + "/" + file);
    const esm::Tensor values = is_float ? got.tensor : got.tensor.to_float();
    const std::string what = fixture + ":" + want[i].name;
    ESM_CHECK_CLOSE(values, expect, 0.0, 0.0, what);
  }
}

}  // namespace

// ================================================================= positive cases

TEST_CASE("DataParallel + AdamW checkpoint: model tensors, epoch, optimizer skipped") {
  const esm::Checkpoint ck = esm::load_checkpoint(kDir + "/dp_adamw.pth");
  check_against_expected(ck, "dp_adamw");
  CHECK(ck.stripped_module_prefix);
  CHECK(ck.has_optimizer);
  CHECK(ck.model_key == "model");
  CHECK(ck.archive_name == "dp_adamw");
  CHECK(ck.format_version == 3);
  const esm::io::CheckpointTensor* nbt = ck.find("feature.1.num_batches_tracked");
  REQUIRE(nbt != nullptr);
  CHECK(nbt->tensor.dtype() == esm::DType::I64);
  CHECK(nbt->tensor.shape() == esm::Shape({1}));
  CHECK(nbt->tensor.data<int64_t>()[0] == 1);  // one training step
  CHECK(ck.at("deconv.weight").shape() == esm::Shape({8, 4, 4, 4, 4}));
  CHECK(ck.find("module.deconv.weight") == nullptr);
  CHECK_THROWS_WITH_AS(ck.at("nope"), doctest::Contains("no tensor 'nope'"), esm::Error);
  // From memory: the same result.
  const std::string bytes = slurp(kDir + "/dp_adamw.pth");
  const esm::Checkpoint m = esm::load_checkpoint_from_memory(bytes.data(), bytes.size(), "dp_adamw.pth");
  check_against_expected(m, "dp_adamw");
}

TEST_CASE("bare, float16, every dtype, non-contiguous views, extra values") {
  for (const char* f : {"bare", "half", "dtypes", "noncontig", "extras"}) {
    const esm::Checkpoint ck = esm::load_checkpoint(kDir + "/" + f + ".pth");
    check_against_expected(ck, f);
    CHECK_FALSE(ck.stripped_module_prefix);
    CHECK_FALSE(ck.has_optimizer);
  }
  const esm::Checkpoint dt = esm::load_checkpoint(kDir + "/dtypes.pth");
  const int64_t* i64 = dt.at("i64").data<int64_t>();
  CHECK(i64[0] == -(int64_t(1) << 40));
  CHECK(i64[1] == -1);
  CHECK(i64[3] == 7);
  CHECK(dt.at("u8").data<int64_t>()[1] == 255);
  CHECK(dt.at("i8").data<int64_t>()[0] == -128);
  CHECK(dt.at("bool").data<int64_t>()[0] == 1);
  CHECK(dt.at("bool").data<int64_t>()[1] == 0);
  CHECK(dt.at("scalar").data<float>()[0] == 2.5f);
  CHECK(dt.at("empty").shape() == esm::Shape({0, 4}));
  CHECK(esm::load_checkpoint(kDir + "/extras.pth").model_key == "state_dict");
  CHECK(esm::load_checkpoint(kDir + "/bare.pth").model_key.empty());
}

TEST_CASE("zip reader: torch archive entries, ZIP64 records, comments") {
  auto buf = esm::io::read_file(kDir + "/dp_adamw.pth");
  esm::io::ZipReader z(buf, "dp_adamw.pth");
  CHECK(z.entries().front().name == "dp_adamw/data.pkl");
  CHECK(z.contains("dp_adamw/version"));
  CHECK(z.find("dp_adamw/nope") == nullptr);
  for (const auto& e : z.entries()) {
    const esm::io::ByteView v = z.read(e);  // every CRC checks out
    CHECK(v.size == e.uncompressed_size);
    CHECK(v.data >= buf->data());
    CHECK(v.data + v.size <= buf->data() + buf->size());  // a view, no copy
  }
  CHECK(z.read("dp_adamw/version").str() == "3\n");
  CHECK_THROWS_WITH_AS(z.read("dp_adamw/nope"), doctest::Contains("no entry 'dp_adamw/nope'"), esm::Error);

  // ZIP64 everywhere (placeholders in both headers, ZIP64 end record + locator) and a comment.
  for (bool zip64 : {false, true}) {
    ZipOptions o;
    o.zip64 = zip64;
    o.comment = "a comment PK\x05\x06 with a fake signature";
    const std::string zip = make_zip({{"x/a", "hello"}, {"x/b", ""}, {"x/c", std::string(1000, 'z')}}, o);
    esm::io::ZipReader r(zip.data(), zip.size(), "t.zip");
    REQUIRE(r.entries().size() == 3);
    CHECK(r.read("x/a").str() == "hello");
    CHECK(r.read("x/b").size == 0);
    CHECK(r.read("x/c").str() == std::string(1000, 'z'));
  }
  // A whole checkpoint through ZIP64 records.
  Pk t;
  t.tensor("0", 6, 0, {2, 3}, {3, 1});
  ZipOptions o;
  o.zip64 = true;
  const std::string ck = make_ckpt(dict_pickle({{"w", t}}), {{"0", float_bytes({1, 2, 3, 4, 5, 6})}}, {}, o);
  const esm::Checkpoint c = esm::load_checkpoint_from_memory(ck.data(), ck.size());
  REQUIRE(c.tensors.size() == 1);
  CHECK(c.at("w").at({1, 2}) == 6.0f);
}

TEST_CASE("pickle interpreter: optimizer state and plain values are read, not executed") {
  auto buf = esm::io::read_file(kDir + "/dp_adamw.pth");
  esm::io::ZipReader z(buf);
  const esm::io::ByteView pkl = z.read("dp_adamw/data.pkl");
  const esm::io::PickleDoc doc = esm::io::unpickle(pkl.data, pkl.size);
  const esm::io::PyValue& root = doc.root();
  REQUIRE(root.is(esm::io::PyKind::Dict));
  CHECK(root.size() == 3);
  CHECK(root.key(0).text == "epoch");
  const esm::io::PyValue* opt = root.get("optimizer");
  REQUIRE(opt != nullptr);
  const esm::io::PyValue* groups = opt->get("param_groups");
  REQUIRE(groups != nullptr);
  REQUIRE(groups->is(esm::io::PyKind::List));
  const esm::io::PyValue& g0 = *groups->items.at(0);
  CHECK(g0.get("lr")->real == 1e-3);
  const esm::io::PyValue* betas = g0.get("betas");
  REQUIRE(betas->is(esm::io::PyKind::Tuple));
  CHECK(betas->items.at(1)->real == 0.999);
  CHECK(g0.get("amsgrad")->is(esm::io::PyKind::Bool));
  CHECK(g0.get("foreach")->is(esm::io::PyKind::None));
  CHECK(g0.get("params")->size() == 7);
  const esm::io::PyValue* state = opt->get("state");
  REQUIRE(state != nullptr);
  const esm::io::PyValue* s0 = state->get(int64_t(0));  // int keys
  REQUIRE(s0 != nullptr);
  CHECK(s0->get("exp_avg")->is(esm::io::PyKind::Tensor));
  CHECK(s0->get("exp_avg")->tensor->size == std::vector<int64_t>({8, 3, 3, 3}));
  const esm::io::PyValue* model = root.get("model");
  const esm::io::PyValue* w = model->get("module.deconv.weight");
  REQUIRE(w != nullptr);
  CHECK(w->tensor->storage.type == "FloatStorage");
  CHECK(w->tensor->storage.location == "cpu");
  CHECK(w->tensor->stride == std::vector<int64_t>({256, 64, 16, 4, 1}));

  auto b2 = esm::io::read_file(kDir + "/extras.pth");
  esm::io::ZipReader z2(b2);
  const esm::io::ByteView p2 = z2.read("extras/data.pkl");
  const esm::io::PickleDoc d2 = esm::io::unpickle(p2.data, p2.size);
  const esm::io::PyValue* args = d2.root().get("args");
  REQUIRE(args != nullptr);
  CHECK(args->get("big")->integer == (int64_t(1) << 40));
  CHECK(args->get("huge")->integer == (int64_t(1) << 62));
  CHECK(args->get("neg")->integer == -5);
  CHECK(args->get("name")->text == "tiny");
  CHECK(args->get("flags")->size() == 3);
  CHECK(args->get("nested")->get(int64_t(1))->size() == 2);
  const esm::io::PyValue* dev = d2.root().get("device");
  REQUIRE(dev->is(esm::io::PyKind::Object));
  CHECK(dev->text == "torch.device");
  CHECK(dev->items.at(0)->text == "cpu");

  // Allow-list, and the protocol 3/4 forms.
  CHECK(std::find(esm::io::pickle_allowed_globals().begin(), esm::io::pickle_allowed_globals().end(),
                  "torch._utils._rebuild_tensor_v2") != esm::io::pickle_allowed_globals().end());
  Pk p;
  p.opb(0x80).opb(4).opb(0x95);
  put64(p.s, 21);
  p.op('(').opb(0x8c).opb(3).s += "abc";
  p.opb(0x94).opb(0x8d);
  put64(p.s, 2);
  p.s += "de";
  p.opb('C').opb(1).s += "f";
  p.op('h').opb(0).op('t').op('.');
  const esm::io::PickleDoc d3 = esm::io::unpickle(p.s.data(), p.s.size());
  REQUIRE(d3.root().size() == 4);
  CHECK(d3.root().items[0]->text == "abc");
  CHECK(d3.root().items[1]->text == "de");
  CHECK(d3.root().items[2]->is(esm::io::PyKind::Bytes));
  CHECK(d3.root().items[3] == d3.root().items[0]);  // BINGET shares, never copies
}

// ================================================================= negative cases

TEST_CASE("not a zip, empty, raw pickle, legacy format") {
  Caught c = load_error("this is plain text, not a checkpoint at all");
  CHECK(c.esm_error);
  CHECK(c.code == esm::ErrorCode::Format);
  CHECK(contains(c.what, "is not a zip archive"));
  c = load_error("");
  CHECK(contains(c.what, "is not a zip archive"));
  c = load_error(std::string("PK\x03\x04", 4) + std::string(100, '\0'));
  CHECK(contains(c.what, "not a zip archive (no end of central directory record found; truncated?)"));
  c = load_error(B("\x80\x02}q\x00."));
  CHECK(contains(c.what, "raw pickle, not a torch.save zip archive"));

  c = catch_of([] { esm::load_checkpoint(kDir + "/legacy.pth"); });
  CHECK(c.code == esm::ErrorCode::Unsupported);
  CHECK(contains(c.what, "legacy (non-zip) torch.save format: re-save with torch >= 1.6 using torch.save(obj, f)"));

  c = catch_of([] { esm::load_checkpoint(kDir + "/does_not_exist.pth"); });
  CHECK(c.code == esm::ErrorCode::Io);
  CHECK(contains(c.what, "does_not_exist.pth"));
}

TEST_CASE("truncated and corrupted archives never crash") {
  for (const char* f : {"dp_adamw.pth", "bare.pth"}) {
    const std::string full = slurp(kDir + "/" + f);
    const std::size_t n = full.size();
    int attempts = 0;
    for (std::size_t cut = 0; cut < n; cut += (cut < 1024 || cut + 1024 > n) ? 1 : 7) {
      const Caught c = load_error(full.substr(0, cut));
      ++attempts;
      INFO(f << " truncated to " << cut << " bytes: " << c.what);
      REQUIRE(c.esm_error);
    }
    CHECK(attempts > 2000);
    // Middle cut out, tail (with the end records) kept: offsets now point past the data.
    for (std::size_t tail = 22; tail < 400 && tail < n; tail += 3)
      for (std::size_t cut : {std::size_t(0), std::size_t(100), n / 2, n - tail - 1}) {
        if (cut + tail >= n) continue;
        const Caught c = load_error(full.substr(0, cut) + full.substr(n - tail));
        INFO(f << " cut " << cut << " tail " << tail << ": " << c.what);
        if (cut + tail + 1 < n) REQUIRE(c.esm_error);  // most of the data is gone
        else REQUIRE((!c.thrown || c.esm_error));      // one byte dropped: may even still load
      }
    // Deterministic byte mutations: an esm::Error or a successful load, never anything else.
    uint64_t rng = 0x9e3779b97f4a7c15ull;
    for (int i = 0; i < 600; ++i) {
      std::string m = full;
      for (int k = 0; k < 1 + i % 3; ++k) {
        rng = rng * 6364136223846793005ull + 1442695040888963407ull;
        m[(rng >> 33) % n] ^= char(1 + (rng >> 20) % 255);
      }
      const Caught c = load_error(m);
      INFO(f << " mutation " << i << ": " << c.what);
      CHECK((!c.thrown || c.esm_error));
    }
  }
}

TEST_CASE("wrong CRC, compressed entries, duplicate and out-of-range zip records") {
  // Flip one byte of a storage's data inside the real file.
  std::string bytes = slurp(kDir + "/dp_adamw.pth");
  {
    esm::io::ZipReader z(bytes.data(), bytes.size());
    const esm::io::ZipEntry* e = z.find("dp_adamw/data/0");
    REQUIRE(e != nullptr);
    const esm::io::ByteView v = z.read_unverified(*e);
    bytes[std::size_t(v.data - reinterpret_cast<const uint8_t*>(bytes.data())) + 5] ^= 0x40;
  }
  Caught c = load_error(bytes);
  CHECK(c.code == esm::ErrorCode::Checksum);
  CHECK(contains(c.what, "CRC-32 mismatch in entry 'dp_adamw/data/0'"));

  c = load_error(make_ckpt("\x80\x02}.", {}, {}) /* fine */);
  CHECK(contains(c.what, "no model tensors found"));
  std::vector<ZEntry> es = {{"arch/data.pkl", "\x80\x02}.", 0, true}, {"arch/version", "3\n"}};
  c = load_error(make_zip(es));
  CHECK(contains(c.what, "CRC-32 mismatch in entry 'arch/data.pkl'"));

  c = catch_of([] { esm::load_checkpoint(kDir + "/deflate.pth"); });
  CHECK(c.code == esm::ErrorCode::Unsupported);
  CHECK(contains(c.what, "compressed entry 'bare/"));
  CHECK(contains(c.what, "(method 8) not supported"));
  es = {{"arch/data.pkl", "\x80\x02}.", 12}, {"arch/version", "3\n"}};
  c = load_error(make_zip(es));
  CHECK(contains(c.what, "compressed entry 'arch/data.pkl' (method 12) not supported"));

  es = {{"arch/data.pkl", "\x80\x02}."}, {"arch/data.pkl", "\x80\x02}."}};
  c = load_error(make_zip(es));
  CHECK(contains(c.what, "duplicate entry name 'arch/data.pkl'"));

  // Central directory offset pointing past the end.
  std::string z = make_zip({{"arch/data.pkl", "\x80\x02}."}});
  const std::size_t eocd = z.size() - 22;
  z[eocd + 16] = char(0xf0);
  c = load_error(z);
  CHECK(contains(c.what, "central directory"));
  CHECK(contains(c.what, "out of range"));
  // Local header offset pointing past the end.
  z = make_zip({{"arch/data.pkl", "\x80\x02}."}});
  const std::size_t cdh = z.size() - 22 - (46 + 13);
  z[cdh + 45] = char(0x7f);
  c = load_error(z);
  CHECK(contains(c.what, "local header of entry 'arch/data.pkl' out of range"));
  // Entry size larger than the file.
  z = make_zip({{"arch/data.pkl", "\x80\x02}."}});
  z[cdh + 20] = z[cdh + 24] = char(0x70);
  c = load_error(z);
  CHECK(contains(c.what, "data of entry 'arch/data.pkl'"));
  CHECK(contains(c.what, "out of range"));
}

TEST_CASE("missing data.pkl, missing storage, byteorder, version") {
  Caught c = load_error(make_zip({{"arch/version", "3\n"}}));
  CHECK(c.code == esm::ErrorCode::Format);
  CHECK(contains(c.what, "no 'arch/data.pkl' record"));
  c = load_error(make_zip({{"flat.pkl", "\x80\x02}."}}));
  CHECK(contains(c.what, "is not inside a folder"));

  Pk t;
  t.tensor("5", 4, 0, {4}, {1});
  c = load_error(make_ckpt(dict_pickle({{"module.conv.weight", t}}), {{"0", float_bytes({1, 2, 3, 4})}}));
  CHECK(c.code == esm::ErrorCode::Format);
  CHECK(contains(c.what, "storage record 'arch/data/5' missing (tensor 'module.conv.weight')"));

  const std::string pkl = dict_pickle({{"w", t}});
  const std::map<std::string, std::string> st = {{"5", float_bytes({1, 2, 3, 4})}};
  c = load_error(make_ckpt(pkl, st, {{"arch/byteorder", "big"}}));
  CHECK(c.code == esm::ErrorCode::Unsupported);
  CHECK(contains(c.what, "big-endian checkpoint (byteorder 'big') is not supported"));
  c = load_error(make_ckpt(pkl, st, {{"arch/byteorder", "middle"}}));
  CHECK(contains(c.what, "unknown byteorder 'middle'"));
  const esm::Checkpoint ok = esm::load_checkpoint_from_memory(
      make_ckpt(pkl, st, {{"arch/byteorder", "little"}}).data(),
      make_ckpt(pkl, st, {{"arch/byteorder", "little"}}).size());
  CHECK(ok.at("w").data<float>()[3] == 4.0f);
  // A bare state dict whose tensor happens to be called 'model'.
  const std::string named = make_ckpt(dict_pickle({{"model", t}, {"epoch", Pk().num(9)}}), st);
  const esm::Checkpoint nm = esm::load_checkpoint_from_memory(named.data(), named.size());
  CHECK(nm.model_key.empty());
  CHECK(nm.at("model").numel() == 4);
  CHECK(nm.epoch.value_or(-1) == 9);
  std::vector<ZEntry> es = {{"arch/data.pkl", pkl}, {"arch/data/5", st.at("5")}, {"arch/version", "three"}};
  c = load_error(make_zip(es));
  CHECK(contains(c.what, "malformed version record"));
}

TEST_CASE("storage offset, size and stride out of range") {
  const std::map<std::string, std::string> st = {{"0", float_bytes({1, 2, 3, 4})}};
  auto load_one = [&](const Pk& t, const std::map<std::string, std::string>& storages) {
    return load_error(make_ckpt(dict_pickle({{"w", t}}), storages));
  };
  Pk a;
  a.tensor("0", 4, 1, {4}, {1});  // offset 1 + 4 elements > 4
  Caught c = load_one(a, st);
  CHECK(c.code == esm::ErrorCode::Format);
  CHECK(contains(c.what, "tensor 'w' (offset 1, size (4), stride (1)) is out of range of storage '0' of 4 elements"));
  Pk b;
  b.tensor("0", 4, 0, {2, 2}, {3, 1});  // last element at 3 + 1 = 4
  CHECK(contains(load_one(b, st).what, "out of range of storage '0'"));
  Pk d;
  d.tensor("0", 8, 0, {8}, {1});  // numel in the persistent id disagrees with the record
  c = load_one(d, st);
  CHECK(contains(c.what, "storage '0' of tensor 'w' holds 16 bytes, expected 8 x 4"));
  Pk e;
  e.tensor("0", 4, 0, {int64_t(1) << 62, 1 << 20}, {1, 1});  // element count overflows
  c = load_one(e, st);
  CHECK(c.esm_error);
  CHECK(contains(c.what, "overflows"));
  Pk f;
  f.tensor("0", 4, 0, {3, 2}, {int64_t(1) << 62, 1});  // extent 2 * 2^62 overflows
  CHECK(contains(load_one(f, st).what, "overflows"));
  Pk g;
  g.tensor("0", 4, -1, {1}, {1});
  CHECK(contains(load_one(g, st).what, "negative storage offset"));
  Pk h;
  h.tensor("0", 4, 0, {2}, {-1});
  CHECK(contains(load_one(h, st).what, "negative size or stride"));
  Pk i;
  i.tensor("0", 4, 0, {1, 1, 1, 1, 1, 4}, {4, 4, 4, 4, 4, 1});
  CHECK(contains(load_one(i, st).what, "has rank 6"));
  Pk j;
  j.tensor("0", 4, 0, {4}, {1}, "LongStorage");  // 4 int64 need 32 bytes
  CHECK(contains(load_one(j, st).what, "holds 16 bytes, expected 4 x 8"));
  // Legal: stride 0, a size-1 dim with a huge stride, an empty tensor at the end.
  Pk k;
  k.tensor("0", 4, 2, {3, 1, 2}, {0, int64_t(1) << 61, 1});
  const std::string ok = make_ckpt(dict_pickle({{"w", k}}), st);
  const esm::Checkpoint ck = esm::load_checkpoint_from_memory(ok.data(), ok.size());
  CHECK(ck.at("w").at({2, 0, 1}) == 4.0f);
  Pk l;
  l.tensor("0", 4, 4, {0}, {1});
  const std::string ok2 = make_ckpt(dict_pickle({{"w", l}}), st);
  CHECK(esm::load_checkpoint_from_memory(ok2.data(), ok2.size()).at("w").numel() == 0);
}

TEST_CASE("malformed pickles, unknown opcodes, disallowed globals, limits") {
  auto pickle_error = [](const std::string& p) {
    return catch_of([&] { esm::io::unpickle(p.data(), p.size(), esm::io::PickleLimits(), "t.pkl"); });
  };
  // Unknown opcode, named with its byte and position.
  Caught c = pickle_error(B("\x80\x02I12\n."));
  CHECK(c.code == esm::ErrorCode::Unsupported);
  CHECK(contains(c.what, "unsupported pickle opcode 0x49 ('I')"));
  CHECK(contains(c.what, "at byte 2"));
  c = pickle_error(B("\x80\x02}\xff."));
  CHECK(contains(c.what, "unsupported pickle opcode 0xff (opcode at byte 3)"));
  // Through a checkpoint too.
  c = load_error(make_ckpt(B("\x80\x02}(X\x01\x00\x00\x00wI1\nu."), {}));
  CHECK(contains(c.what, "unsupported pickle opcode 0x49 ('I')"));
  CHECK(contains(c.what, "arch/data.pkl"));

  // Malformed: no STOP, truncated argument, stack underflow, odd SETITEMS, bad memo.
  CHECK(contains(pickle_error("\x80\x02}").what, "no STOP opcode"));
  CHECK(contains(pickle_error(B("\x80\x02X\x10\x00\x00\x00" "ab")).what, "truncated: need 16 bytes"));
  CHECK(contains(pickle_error("\x80\x02s.").what, "stack underflow"));
  CHECK(contains(pickle_error("\x80\x02}(K\x01u.").what, "odd number of items"));
  CHECK(contains(pickle_error("\x80\x02h\x07.").what, "memo key 7 not defined"));
  CHECK(contains(pickle_error("\x80\x02t.").what, "no MARK"));
  CHECK(contains(pickle_error("\x80\x02}}.").what, "2 values on the stack"));
  CHECK(contains(pickle_error("\x80\x02K\x01(a.").what, "stack underflow"));  // APPEND may not cross a MARK
  CHECK(contains(pickle_error("\x80\x02K\x01K\x02" "a.").what, "APPEND to a int"));
  CHECK(contains(pickle_error("\x80\x02}]K\x01s.").what, "dict key of type list not supported"));
  CHECK(contains(pickle_error("\x80\x09}.").what, "pickle protocol 9 not supported"));
  c = load_error(make_ckpt(B("\x80\x02}(X\x01\x00\x00\x00w"), {}));
  CHECK(c.code == esm::ErrorCode::Format);
  CHECK(contains(c.what, "pickle 'test.pth:arch/data.pkl': truncated"));

  // Disallowed globals are refused by name and never run.
  const std::string marker = esm_test::temp_path("ckpt_pwned");
  std::remove(marker.c_str());
  Pk evil;
  evil.opb(0x80).opb(2).global("os", "system").op('(').str("touch " + marker).op('t').op('R').op('.');
  c = load_error(make_ckpt(evil.s, {}));
  CHECK(c.code == esm::ErrorCode::Unsupported);
  CHECK(contains(c.what, "GLOBAL 'os.system' is not allowed"));
  CHECK_FALSE(esm_test::file_exists(marker));
  Pk ev2;
  ev2.opb(0x80).opb(2).global("builtins", "eval").op('(').str("1+1").op('t').op('R').op('.');
  CHECK(contains(pickle_error(ev2.s).what, "GLOBAL 'builtins.eval' is not allowed"));
  Pk ev3;  // STACK_GLOBAL form
  ev3.opb(0x80).opb(4).str("posix").str("system").opb(0x93).op('.');
  CHECK(contains(pickle_error(ev3.s).what, "GLOBAL 'posix.system' is not allowed"));
  Pk whole;  // torch.save(model): a pickled module class
  whole.opb(0x80).opb(2).global("__main__", "ESMStereo").op(')').opb(0x81).op('.');
  CHECK(contains(pickle_error(whole.s).what, "GLOBAL '__main__.ESMStereo' is not allowed"));
  Pk call_storage;  // an allowed global that may not be called
  call_storage.opb(0x80).opb(2).global("torch", "FloatStorage").op(')').op('R').op('.');
  CHECK(contains(pickle_error(call_storage.s).what, "REDUCE of 'torch.FloatStorage' not supported"));
  Pk bad_pid;
  bad_pid.opb(0x80).opb(2).str("x").opb(0x85).op('Q').op('.');
  CHECK(contains(pickle_error(bad_pid.s).what, "persistent id is not a ('storage'"));

  // Limits: depth, MARK nesting, cycles, sizes.
  std::string deep = "\x80\x02";
  for (int i = 0; i < 100; ++i) deep += ']';
  for (int i = 0; i < 99; ++i) deep += 'a';
  deep += '.';
  c = pickle_error(deep);
  CHECK(c.code == esm::ErrorCode::ResourceLimit);
  CHECK(contains(c.what, "nested more than 64 deep"));
  std::string marks = "\x80\x02" + std::string(1000, '(');
  CHECK(contains(pickle_error(marks).what, "more than 256 nested MARKs"));
  CHECK(contains(pickle_error(B("\x80\x02]q\x00h\x00" "a.")).what, "contains itself"));
  CHECK(contains(pickle_error(B("\x80\x02]q\x00h\x00\x85h\x00K\x01" "a.")).what, "modified after being nested"));
  esm::io::PickleLimits small;
  small.max_values = 10;
  const std::string many = "\x80\x02(KKKKKKKKKKKKKKKKKKKKKKKKKKKKKKKKKKKKKKKKKKKKKKKKK";
  c = catch_of([&] { esm::io::unpickle(many.data(), many.size(), small); });
  CHECK(contains(c.what, "more than 10 values"));
  small = esm::io::PickleLimits();
  small.max_string = 4;
  const std::string big = B("\x80\x02X\x05\x00\x00\x00hello.");
  c = catch_of([&] { esm::io::unpickle(big.data(), big.size(), small); });
  CHECK(contains(c.what, "string of 5 bytes (limit 4)"));
  const std::string huge_len = B("\x80\x02\x8d\xff\xff\xff\xff\xff\xff\xff\x7f");
  CHECK(pickle_error(huge_len).code == esm::ErrorCode::ResourceLimit);
  // Exponential sharing stays linear: each level refers to the previous one twice.
  std::string dag = "\x80\x02]";
  for (int i = 0; i < 60; ++i) dag += B("q\x00h\x00\x86");  // t = (t, t)
  dag += '.';
  const esm::io::PickleDoc d = esm::io::unpickle(dag.data(), dag.size());
  CHECK(d.value_count() == 61);
  CHECK(d.root().depth == 60);

  // Structure errors in the checkpoint layer.
  c = load_error(make_ckpt("\x80\x02]K\x01" "a.", {}));
  CHECK(contains(c.what, "the saved object is a list, expected a dict"));
  c = load_error(make_ckpt(B("\x80\x02}(X\x05\x00\x00\x00modelK\x01u."), {}));
  CHECK(contains(c.what, "entry 'model' is a int, expected a state dict"));
  c = load_error(make_ckpt(B("\x80\x02}(X\x05\x00\x00\x00model}(X\x01\x00\x00\x00wK\x01uu."), {}));
  CHECK(contains(c.what, "state dict entry 'w' is a int, expected a tensor"));
  Pk t1, t2;
  t1.tensor("0", 1, 0, {1}, {1});
  t2.tensor("0", 1, 0, {1}, {1});
  c = load_error(make_ckpt(dict_pickle({{"module.w", t1}, {"w", t2}}), {{"0", float_bytes({1})}}));
  CHECK(contains(c.what, "tensor 'w' appears twice"));
  c = load_error(make_ckpt(dict_pickle({{"w", t1}}), {{"0", float_bytes({1})}}).substr(0, 40));
  CHECK(c.esm_error);
}

TEST_CASE("fuzzed pickles never crash") {
  auto buf = esm::io::read_file(kDir + "/dp_adamw.pth");
  esm::io::ZipReader z(buf);
  const esm::io::ByteView v = z.read("dp_adamw/data.pkl");
  const std::string pkl(reinterpret_cast<const char*>(v.data), v.size);
  std::map<std::string, std::string> storages;
  for (const auto& e : z.entries())
    if (e.name.compare(0, 14, "dp_adamw/data/") == 0) storages[e.name.substr(14)] = z.read(e).str();
  REQUIRE(storages.size() > 10);
  uint64_t rng = 12345;
  int loaded = 0;
  for (int i = 0; i < 1500; ++i) {
    std::string m = pkl;
    for (int k = 0; k < 1 + i % 4; ++k) {
      rng = rng * 6364136223846793005ull + 1442695040888963407ull;
      const std::size_t at = (rng >> 33) % m.size();
      if (i % 5 == 4) m = m.substr(0, std::max<std::size_t>(at, 1));
      else m[at] = char((rng >> 24) & 0xff);
    }
    const Caught c = catch_of([&] { esm::io::unpickle(m.data(), m.size()); });
    INFO("mutation " << i << ": " << c.what);
    CHECK((!c.thrown || c.esm_error));
    // And through the loader, with all storages present (CRCs made valid by the writer).
    const Caught c2 = load_error(make_ckpt(m, storages));
    CHECK((!c2.thrown || c2.esm_error));
    loaded += c2.thrown ? 0 : 1;
  }
  MESSAGE("fuzzed pickles that still loaded: " << loaded);
}
