// Hostile inputs: one test per rule that the loader-specific suites
// (test_esmw, test_checkpoint, test_image, test_model) do not already pin
// down. Each test writes the broken input itself and checks the error code
// and text. Rules:
//   ESMW through Model::load: NaN/Inf weights named; a tensor whose shape
//     does not fit the configured variant; weights of one variant labelled
//     as another.
//   Checkpoints through Model::load: a state dict of some other network,
//     a file that is neither ESMW nor a zip.
//   Images: corrupt PNG (flipped bytes: chunk CRCs are verified), corrupt
//     JPEG (bad markers refused, flipped scan bytes never crash), formats
//     that are not compiled in (GIF, PSD, HDR), 16-bit
//     PNG (grey, grey+alpha, RGB), grey, grey+alpha, RGBA, paletted (4- and
//     8-bit, and the 4-bit Tsukuba ground truth), a header announcing a huge
//     image (refused before decoding), PFM from memory, and the stb 2.27
//     bugs the fuzzers found (JPEG Huffman tables, PNM headers, 16-bit PNM).
//   Model::infer: left/right size mismatch, tiny images (padded and run),
//     the pixel limit (refused before allocating), infer_tensor limits.
//   Tools: esm-convert / esm-eval / esm-depth exit with status 1 and one
//     "<tool>: error: ..." line on hostile input (unknown flags, flags
//     without their value, unreadable inputs, unwritable outputs), never a
//     signal or a sanitizer report; an existing output is kept on failure
//     and replaced atomically on success (esm-depth's own cases:
//     test_cli.cpp).
#include "support/golden.h"

#include <dirent.h>
#include <sys/wait.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <limits>
#include <map>
#include <set>
#include <string>
#include <vector>

using esm::ErrorCode;
using esm::Image;
using esm::Model;
using esm::Shape;
using esm::Tensor;
namespace io = esm::io;

namespace {

using Bytes = std::vector<uint8_t>;

void write_file(const std::string& path, const Bytes& b) {
  std::ofstream f(path, std::ios::binary | std::ios::trunc);
  f.write(reinterpret_cast<const char*>(b.data()), std::streamsize(b.size()));
  REQUIRE(f.good());
}

Bytes slurp(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return Bytes((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
}

struct Caught {
  bool threw = false;
  ErrorCode code = ErrorCode::Internal;
  std::string what;
};

// Runs f; an esm::Error is recorded, anything else propagates (a test failure).
template <typename F>
Caught caught(F&& f) {
  Caught c;
  try {
    f();
  } catch (const esm::Error& e) {
    c.threw = true;
    c.code = e.code();
    c.what = e.what();
  }
  return c;
}

// The expression must throw esm::Error with this code and a one-line message containing text.
#define CHECK_ERROR(expr, code_, text_)                    \
  do {                                                     \
    const Caught _c = caught([&] { (void)(expr); });       \
    INFO("message: " << _c.what);                          \
    CHECK(_c.threw);                                       \
    CHECK(_c.code == (code_));                             \
    CHECK(_c.what.find(text_) != std::string::npos);       \
    CHECK(_c.what.find('\n') == std::string::npos);        \
  } while (0)

// ---------------------------------------------------------------------------
// ESMW helpers

uint16_t rd16(const Bytes& b, size_t at) { return uint16_t(b[at] | b[at + 1] << 8); }
uint32_t rd32(const Bytes& b, size_t at) {
  return uint32_t(b[at]) | uint32_t(b[at + 1]) << 8 | uint32_t(b[at + 2]) << 16 | uint32_t(b[at + 3]) << 24;
}
uint64_t rd64(const Bytes& b, size_t at) { return uint64_t(rd32(b, at)) | uint64_t(rd32(b, at + 4)) << 32; }
void wr32(Bytes& b, size_t at, uint32_t v) {
  for (int i = 0; i < 4; ++i) b[at + size_t(i)] = uint8_t(v >> (8 * i));
}

using Named = std::vector<std::pair<std::string, Tensor>>;

// Every tensor of the variant (spec order), synthetic weights.
Named variant_tensors(const esm::ModelConfig& cfg) {
  std::vector<std::pair<std::string, std::vector<int64_t>>> specs;
  for (const esm::TensorSpec& s : esm::model::model_param_specs(cfg)) specs.emplace_back(s.name, s.shape.to_vector());
  auto w = esm::model::synthetic_weights(specs, 2024);
  Named out;
  for (const auto& s : specs) out.emplace_back(s.first, w.at(s.first));
  return out;
}

// Overwrites element `index` of float32 tensor `name` in ESMW bytes and
// repairs that tensor's CRC and the header CRC (weights/FORMAT.md layout),
// so that only the value rule can reject the file.
void poke_f32(Bytes& b, const std::string& name, size_t index, float value) {
  const uint32_t header_size = rd32(b, 12), count = rd32(b, 16);
  const uint64_t data_offset = rd64(b, 32);
  size_t pos = 64;
  for (uint32_t i = 0; i < count; ++i) {
    const size_t nl = rd16(b, pos);
    const std::string n(reinterpret_cast<const char*>(b.data() + pos + 2), nl);
    pos += 2 + nl;
    const uint8_t dtype = b[pos], rank = b[pos + 1];
    pos += 4 + 8 * size_t(rank);
    const uint64_t off = rd64(b, pos), size = rd64(b, pos + 8);
    const size_t crc_at = pos + 16;
    pos += 20;
    if (n != name) continue;
    REQUIRE(dtype == 0);
    REQUIRE((index + 1) * 4 <= size);
    std::memcpy(b.data() + data_offset + off + index * 4, &value, 4);
    wr32(b, crc_at, esm::crc32(b.data() + data_offset + off, size_t(size)));
    wr32(b, header_size, esm::crc32(b.data(), header_size));
    return;
  }
  FAIL("no tensor " << name);
}

// ---------------------------------------------------------------------------
// PNG / JPEG builders

void be32(Bytes& v, uint32_t x) {
  for (int s = 24; s >= 0; s -= 8) v.push_back(uint8_t(x >> s));
}
void chunk(Bytes& out, const char* type, const Bytes& data) {
  be32(out, uint32_t(data.size()));
  const size_t start = out.size();
  out.insert(out.end(), type, type + 4);
  out.insert(out.end(), data.begin(), data.end());
  be32(out, esm::crc32(out.data() + start, out.size() - start));
}

// A PNG of `w` x `h` from already packed scanlines (no filter byte: added
// here). colour: 0 grey, 2 RGB, 3 palette, 4 grey+alpha, 6 RGBA.
Bytes make_png(int w, int h, int depth, int colour, const std::vector<Bytes>& rows, const Bytes& palette = {}) {
  Bytes raw;
  for (const Bytes& r : rows) {
    raw.push_back(0);
    raw.insert(raw.end(), r.begin(), r.end());
  }
  int zlen = 0;
  unsigned char* z = stbi_zlib_compress(raw.data(), int(raw.size()), &zlen, 6);
  REQUIRE(z != nullptr);
  Bytes idat(z, z + zlen);
  STBIW_FREE(z);
  Bytes png = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1a, '\n'};
  Bytes ihdr;
  be32(ihdr, uint32_t(w));
  be32(ihdr, uint32_t(h));
  ihdr.push_back(uint8_t(depth));
  ihdr.push_back(uint8_t(colour));
  ihdr.push_back(0);
  ihdr.push_back(0);
  ihdr.push_back(0);
  chunk(png, "IHDR", ihdr);
  if (!palette.empty()) chunk(png, "PLTE", palette);
  chunk(png, "IDAT", idat);
  chunk(png, "IEND", {});
  return png;
}

// Sample value k of pixel (x, y): deterministic, varied.
uint16_t sample16(int x, int y, int k) { return uint16_t((x * 2477 + y * 7919 + k * 30011) & 0xffff); }

Image load_mem(const Bytes& b, const std::string& label = "mem.png") {
  return io::load_image_from_memory(b.data(), b.size(), label);
}

// A small baseline JPEG (16x12 RGB, 3 components, 4 Huffman tables): the
// fuzz seed, after its mode byte. (stb_image_write's JPEG encoder is not
// used here: it shifts signed ints past their range, which UBSan reports.)
Bytes seed_jpeg() {
  const Bytes f = slurp(std::string(ESM_SOURCE_DIR) + "/tests/fuzz/corpus/fuzz_image/rgb.jpg");
  REQUIRE(f.size() > 100);
  return Bytes(f.begin() + 1, f.end());
}

Image pattern(int w, int h, int c) {
  Image img;
  img.width = w;
  img.height = h;
  img.channels = c;
  img.pixels.resize(size_t(w) * size_t(h) * size_t(c));
  for (size_t i = 0; i < img.pixels.size(); ++i) img.pixels[i] = uint8_t((i * 37) ^ (i >> 5));
  return img;
}

// A flipped byte either gives a clear esm::Error or a consistent image
// (of w x h, or of any size when w = 0: a flipped JPEG size field is a
// valid, different image); never a crash.
void check_flips(const Bytes& good, size_t from, size_t to, int w, int h, int* errors, int* decoded) {
  for (size_t pos = from; pos < to; ++pos) {
    Bytes b = good;
    b[pos] ^= 0x5a;
    try {
      const Image img = load_mem(b);
      if (w > 0) {
        CHECK(img.width == w);
        CHECK(img.height == h);
      }
      CHECK(img.pixels.size() == size_t(img.width) * size_t(img.height) * size_t(img.channels));
      ++*decoded;
    } catch (const esm::Error& e) {
      CHECK(std::string(e.what()).find("mem.png") != std::string::npos);
      ++*errors;
    }
  }
}

Model s_gwc() { return Model::synthetic(esm::model_config_from_name("S-gwc"), 2024); }

bool finite_map(const esm::Disparity& d) {
  for (float v : d.values)
    if (!std::isfinite(v)) return false;
  return true;
}

}  // namespace

// ---------------------------------------------------------------------------
// ESMW through Model::load

TEST_CASE("hostile ESMW: NaN and Inf weights are reported by tensor name (Model::load)") {
  const esm::ModelConfig cfg = esm::model_config_from_name("S-gwc");
  const Named tensors = variant_tensors(cfg);
  const Bytes good = esm::serialize_esmw(cfg, tensors);
  const std::string path = esm_test::temp_path("hostile_nan.esmw");
  // a float32 tensor of at least 4 elements, deep inside the file
  std::string victim;
  for (size_t i = tensors.size() / 2; i < tensors.size() && victim.empty(); ++i)
    if (tensors[i].second.numel() >= 4) victim = tensors[i].first;
  REQUIRE(!victim.empty());

  Bytes b = good;
  poke_f32(b, victim, 3, std::numeric_limits<float>::quiet_NaN());
  write_file(path, b);
  CHECK_ERROR(Model::load(path), ErrorCode::Format, "tensor '" + victim + "': element 3 is NaN");
  CHECK_ERROR(Model::load(path), ErrorCode::Format, "ESMW file '" + path + "'");

  b = good;
  poke_f32(b, tensors.front().first, 0, -std::numeric_limits<float>::infinity());
  write_file(path, b);
  CHECK_ERROR(Model::load(path), ErrorCode::Format, "tensor '" + tensors.front().first + "': element 0 is infinite");

  // the repaired file without the bad value loads: only the value rule rejected it
  b = good;
  poke_f32(b, victim, 3, 0.5f);
  write_file(path, b);
  CHECK_NOTHROW(Model::load(path));
}

TEST_CASE("hostile ESMW: a tensor whose shape does not fit the configured variant (Model::load)") {
  const esm::ModelConfig cfg = esm::model_config_from_name("S-gwc");
  Named tensors = variant_tensors(cfg);
  const std::string path = esm_test::temp_path("hostile_shape.esmw");
  std::string victim, want;
  for (auto& kv : tensors)
    if (kv.first == "desc.weight") {
      want = kv.second.shape().str();
      std::vector<int64_t> d = kv.second.shape().to_vector();
      d[0] += 1;
      kv.second = Tensor::zeros(Shape(d));
      victim = kv.first;
    }
  REQUIRE(!victim.empty());
  esm::save_esmw(path, cfg, tensors);
  CHECK_ERROR(Model::load(path), ErrorCode::ShapeMismatch,
              "1 tensor(s) have the wrong shape: 'desc.weight' has shape ");
  CHECK_ERROR(Model::load(path), ErrorCode::ShapeMismatch, ", expected " + want);
  CHECK_ERROR(Model::load(path), ErrorCode::ShapeMismatch, "ESMW file '" + path + "' (S-gwc)");

  // S weights under an M header: the M tensors are missing, by name
  esm::ModelConfig m = cfg;
  m.variant = esm::Variant::M;
  esm::save_esmw(path, m, variant_tensors(cfg));
  CHECK_ERROR(Model::load(path), ErrorCode::Format, "tensor(s) the M-gwc model expects are missing: '");
}

// ---------------------------------------------------------------------------
// Checkpoints through Model::load

TEST_CASE("hostile checkpoint: the state dict of some other network is refused clearly (Model::load)") {
  for (const char* name : {"dp_adamw.pth", "bare.pth", "half.pth"}) {
    const std::string p = std::string(ESM_SOURCE_DIR) + "/tests/fixtures/ckpt/" + name;
    CAPTURE(p);
    CHECK_ERROR(Model::load(p), ErrorCode::Format,
                "not an ESMStereo state dict: no 'feature.conv_stem' and no 'group_stem'/'corr_stem' tensors");
    CHECK_ERROR(Model::load(p), ErrorCode::Format, p);
  }
  // neither ESMW nor a zip
  const std::string junk = esm_test::temp_path("hostile_junk.ckpt");
  write_file(junk, Bytes(100, 'x'));
  CHECK_ERROR(Model::load(junk), ErrorCode::Format, "is not a zip archive");
  write_file(junk, {});
  CHECK_ERROR(Model::load(junk), ErrorCode::Format, "is not a zip archive");
  // "ESMW" followed by garbage: the ESMW loader explains
  write_file(junk, {'E', 'S', 'M', 'W', 1, 0, 0, 0});
  CHECK_ERROR(Model::load(junk), ErrorCode::Format, "too small for the 64-byte ESMW header");
}

// ---------------------------------------------------------------------------
// Images

TEST_CASE("hostile PNG: flipped bytes are caught by the chunk CRCs") {
  const Image img = pattern(64, 48, 3);
  int len = 0;
  unsigned char* png = stbi_write_png_to_mem(img.pixels.data(), 64 * 3, 64, 48, 3, &len);
  REQUIRE(png != nullptr);
  const Bytes good(png, png + len);
  STBIW_FREE(png);
  CHECK(load_mem(good).pixels == img.pixels);
  // flip one byte in the middle of the compressed stream
  Bytes b = good;
  b[b.size() / 2] ^= 0x01;
  CHECK_ERROR(load_mem(b), ErrorCode::Checksum, "PNG 'mem.png': CRC mismatch in chunk 'IDAT' at offset 33");
  // a run of bytes overwritten mid-stream, and through the file loader
  b = good;
  for (size_t k = 0; k < 32; ++k) b[b.size() / 2 + k] = 0xff;
  const std::string path = esm_test::temp_path("hostile_corrupt.png");
  write_file(path, b);
  CHECK_ERROR(io::load_image(path), ErrorCode::Checksum, "PNG '" + path + "': CRC mismatch in chunk 'IDAT'");
  int w16 = 0, h16 = 0;
  CHECK_ERROR(io::load_image16(path, w16, h16), ErrorCode::Checksum, "CRC mismatch in chunk 'IDAT'");
  // IHDR corrupted (width byte)
  b = good;
  b[17] ^= 0x40;
  CHECK_ERROR(load_mem(b), ErrorCode::Checksum, "CRC mismatch in chunk 'IHDR' at offset 8");
  // every byte after the signature, flipped in turn: always an error
  int errors = 0, decoded = 0;
  check_flips(good, 8, good.size(), 64, 48, &errors, &decoded);
  CHECK(decoded == 0);
  CHECK(errors == int(good.size()) - 8);
  // the signature itself: not an image
  b = good;
  b[1] = 'Q';
  CHECK_ERROR(load_mem(b), ErrorCode::Format, "'mem.png' is not a readable image");
}

TEST_CASE("formats outside PNG/JPEG/BMP/TGA/PNM are not decoded (GIF, PSD, HDR, PIC)") {
  const std::string gif = std::string("GIF89a\x01\x00\x01\x00\x80\x00\x00", 13) + std::string(20, '\0');
  const std::string psd = std::string("8BPS\x00\x01", 6) + std::string(40, '\0');
  const std::string hdr = "#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 1 +X 1\n\x80\x80\x80\x80";
  for (const std::string& f : {gif, psd, hdr}) {
    const Bytes b(f.begin(), f.end());
    CHECK_ERROR(load_mem(b), ErrorCode::Format, "'mem.png' is not a readable image");
  }
}

TEST_CASE("hostile JPEG: bad markers are refused, flipped scan bytes never crash") {
  const Bytes good = seed_jpeg();
  const Image back = load_mem(good);
  CHECK(back.width == 16);
  CHECK(back.height == 12);
  CHECK(back.channels == 3);
  // find the start-of-scan marker; corrupt the marker byte after the header segments
  size_t sos = 0;
  for (size_t i = 2; i + 1 < good.size(); ++i)
    if (good[i] == 0xff && good[i + 1] == 0xda) {
      sos = i;
      break;
    }
  REQUIRE(sos > 0);
  Bytes b = good;
  b[sos + 1] = 0x01;  // not a marker esm's decoder knows
  CHECK_ERROR(load_mem(b), ErrorCode::Format, "cannot decode image 'mem.png'");
  // JPEG has no checksums: a flipped entropy-coded byte may decode to other
  // pixels. Every flip from the headers to the end: an error or a consistent image.
  int errors = 0, decoded = 0;
  check_flips(good, 2, good.size(), 0, 0, &errors, &decoded);
  MESSAGE("JPEG flips: " << errors << " refused, " << decoded << " decoded");
  CHECK(errors > 0);
  // truncated: refused. Once the scan header is complete, by esm's own check
  // (stb would decode the rows it has and fill the rest, without an error);
  // before that, stb refuses the file itself.
  const size_t scan_data = sos + 2 + (size_t(good[sos + 2]) << 8 | good[sos + 3]);
  int truncated = 0;
  for (size_t cut = sos; cut < good.size(); ++cut) {
    CAPTURE(cut);
    b.assign(good.begin(), good.begin() + long(cut));
    if (cut >= scan_data) {
      CHECK_ERROR(load_mem(b), ErrorCode::Format,
                  "JPEG 'mem.png' is truncated: no EOI marker after the scan at offset " + std::to_string(sos));
      int w = 0, h = 0;
      CHECK_ERROR(io::load_image16_from_memory(b.data(), b.size(), w, h, "j16"), ErrorCode::Format,
                  "is truncated: no EOI marker");
      ++truncated;
    } else {
      CHECK_THROWS_AS(load_mem(b), esm::Error);
    }
  }
  CHECK(truncated > 100);
}

TEST_CASE("16-bit PNGs (grey, grey+alpha, RGB) are reduced to 8 bits") {
  const int w = 7, h = 5;
  for (int colour : {0, 4, 2, 6}) {
    CAPTURE(colour);
    const int spp = colour == 0 ? 1 : colour == 4 ? 2 : colour == 2 ? 3 : 4;
    std::vector<Bytes> rows;
    for (int y = 0; y < h; ++y) {
      Bytes r;
      for (int x = 0; x < w; ++x)
        for (int k = 0; k < spp; ++k) {
          const uint16_t v = sample16(x, y, k);
          r.push_back(uint8_t(v >> 8));
          r.push_back(uint8_t(v));
        }
      rows.push_back(r);
    }
    const Image img = load_mem(make_png(w, h, 16, colour, rows));
    const int want_c = (colour == 0 || colour == 4) ? 1 : 3;
    REQUIRE(img.channels == want_c);
    REQUIRE(img.width == w);
    REQUIRE(img.height == h);
    for (int y = 0; y < h; ++y)
      for (int x = 0; x < w; ++x)
        for (int c = 0; c < want_c; ++c) CHECK(img.at(x, y, c) == (sample16(x, y, c) >> 8));
  }
  // load_image16 keeps the raw 16-bit grey values
  std::vector<Bytes> rows;
  for (int y = 0; y < h; ++y) {
    Bytes r;
    for (int x = 0; x < w; ++x) {
      r.push_back(uint8_t(sample16(x, y, 0) >> 8));
      r.push_back(uint8_t(sample16(x, y, 0)));
    }
    rows.push_back(r);
  }
  const Bytes g16 = make_png(w, h, 16, 0, rows);
  int ww = 0, hh = 0;
  const std::vector<uint16_t> raw = io::load_image16_from_memory(g16.data(), g16.size(), ww, hh, "g16");
  REQUIRE(ww == w);
  REQUIRE(hh == h);
  CHECK(raw[size_t(2 * w + 3)] == sample16(3, 2, 0));
}

TEST_CASE("8-bit grey, grey+alpha, RGBA and paletted PNGs: exact pixels") {
  const int w = 9, h = 4;
  auto s8 = [](int x, int y, int k) { return uint8_t(sample16(x, y, k) >> 3); };
  for (int colour : {0, 4, 2, 6}) {
    CAPTURE(colour);
    const int spp = colour == 0 ? 1 : colour == 4 ? 2 : colour == 2 ? 3 : 4;
    std::vector<Bytes> rows;
    for (int y = 0; y < h; ++y) {
      Bytes r;
      for (int x = 0; x < w; ++x)
        for (int k = 0; k < spp; ++k) r.push_back(s8(x, y, k));
      rows.push_back(r);
    }
    const Image img = load_mem(make_png(w, h, 8, colour, rows));
    const int want_c = (colour == 0 || colour == 4) ? 1 : 3;  // alpha is dropped
    REQUIRE(img.channels == want_c);
    for (int y = 0; y < h; ++y)
      for (int x = 0; x < w; ++x)
        for (int c = 0; c < want_c; ++c) CHECK(img.at(x, y, c) == s8(x, y, c));
  }
  // paletted, 4-bit and 8-bit indices
  Bytes pal;
  for (int i = 0; i < 16; ++i) {
    pal.push_back(uint8_t(i * 16));
    pal.push_back(uint8_t(255 - i * 16));
    pal.push_back(uint8_t(i * 5));
  }
  auto idx = [](int x, int y) { return (x * 3 + y * 5) % 16; };
  for (int depth : {4, 8}) {
    CAPTURE(depth);
    std::vector<Bytes> rows;
    for (int y = 0; y < h; ++y) {
      Bytes r;
      for (int x = 0; x < w; ++x) {
        if (depth == 8) {
          r.push_back(uint8_t(idx(x, y)));
        } else if (x % 2 == 0) {
          r.push_back(uint8_t(idx(x, y) << 4));
        } else {
          r.back() = uint8_t(r.back() | idx(x, y));
        }
      }
      rows.push_back(r);
    }
    const Image img = load_mem(make_png(w, h, depth, 3, rows, pal));
    REQUIRE(img.channels == 3);
    for (int y = 0; y < h; ++y)
      for (int x = 0; x < w; ++x)
        for (int c = 0; c < 3; ++c) CHECK(img.at(x, y, c) == pal[size_t(idx(x, y) * 3 + c)]);
  }
  // An index past the end of the palette: stb does not check it (its colour
  // is unspecified; docs/robustness.md), but it never reads out of bounds.
  std::vector<Bytes> rows(size_t(h), Bytes(size_t(w), 255));
  const Bytes short_pal(pal.begin(), pal.begin() + 3 * 4);
  const Image odd = load_mem(make_png(w, h, 8, 3, rows, short_pal));
  CHECK(odd.pixels.size() == size_t(w) * size_t(h) * 3);
  // a paletted PNG without a PLTE chunk is refused
  CHECK_ERROR(load_mem(make_png(w, h, 8, 3, rows)), ErrorCode::Format, "'mem.png' is not a readable image");
}

TEST_CASE("the 4-bit paletted Tsukuba ground truth loads as grey RGB") {
  const std::string p = esm_test::shared_path("data/stereo/middlebury2001/tsukuba/groundtruth.png");
  if (!esm_test::file_exists(p)) {
    MESSAGE("skipping: shared data not found at " << p);
    return;
  }
  const Image img = io::load_image(p);
  CHECK(img.width == 384);
  CHECK(img.height == 288);
  REQUIRE(img.channels == 3);
  // its palette: 0, 224, 176, 160, 128, 112, 96, 80 (grey); disparity = value / 16
  const std::set<int> palette = {0, 224, 176, 160, 128, 112, 96, 80};
  std::set<int> seen;
  bool grey = true, in_palette = true;
  for (int y = 0; y < img.height; ++y)
    for (int x = 0; x < img.width; ++x) {
      const int v = img.at(x, y, 0);
      grey = grey && img.at(x, y, 1) == v && img.at(x, y, 2) == v;
      in_palette = in_palette && palette.count(v);
      seen.insert(v);
    }
  CHECK(grey);
  CHECK(in_palette);
  CHECK(seen.size() >= 6);
}

TEST_CASE("an image header announcing a huge image is refused before decoding") {
  // a one-row IDAT under an IHDR that claims 20000 x 20000 grey (400 Mpx)
  const Bytes huge = make_png(20000, 20000, 8, 0, {Bytes(20000, 0)});
  CHECK(huge.size() < 400);
  CHECK_ERROR(load_mem(huge), ErrorCode::ResourceLimit,
              "image 'mem.png' is 20000x20000, more than the limit of 67108864 pixels");
  int w = 0, h = 0;
  CHECK_ERROR(io::load_image16_from_memory(huge.data(), huge.size(), w, h, "big"), ErrorCode::ResourceLimit,
              "unsupported size 20000x20000");
  // more than 1 GiB decoded: stb's own header check refuses it
  const Bytes giga = make_png(100000, 100000, 8, 2, {Bytes(3, 0)});
  CHECK_ERROR(load_mem(giga), ErrorCode::Format, "'mem.png' is not a readable image");
  // a stricter configured limit
  io::ImageLimits lim;
  lim.max_pixels = 63;
  const Bytes small = make_png(8, 8, 8, 0, std::vector<Bytes>(8, Bytes(8, 7)));
  CHECK_ERROR(io::load_image_from_memory(small.data(), small.size(), "s", lim), ErrorCode::ResourceLimit,
              "more than the limit of 63 pixels");
  lim.max_pixels = 64;
  CHECK(io::load_image_from_memory(small.data(), small.size(), "s", lim).pixels == Bytes(64, 7));
  // nothing at all
  CHECK_ERROR(io::load_image_from_memory(nullptr, 0, "none"), ErrorCode::Format, "image 'none' is empty");
  CHECK_ERROR(io::load_image_from_memory(nullptr, 5, "none"), ErrorCode::InvalidArgument, "null data");
}

// Findings of the fuzzers (tests/fuzz): each input is rebuilt here by hand.
TEST_CASE("fuzz finding: a JPEG Huffman table of more than 256 codes is refused (stb 2.27 overflows)") {
  // SOI, DHT declaring 14 x 0 + 150 + 150 = 300 codes (and 300 symbols), EOI
  Bytes j = {0xff, 0xd8, 0xff, 0xc4};
  const unsigned len = 2 + 17 + 300;
  j.push_back(uint8_t(len >> 8));
  j.push_back(uint8_t(len));
  j.push_back(0x00);  // class 0 (DC), table 0
  for (int i = 0; i < 14; ++i) j.push_back(0);
  j.push_back(150);
  j.push_back(150);
  for (int i = 0; i < 300; ++i) j.push_back(uint8_t(i));
  j.push_back(0xff);
  j.push_back(0xd9);
  CHECK_ERROR(load_mem(j), ErrorCode::Format, "JPEG 'mem.png': Huffman table (DHT at offset 2) declares 300 codes");
  int w = 0, h = 0;
  CHECK_ERROR(io::load_image16_from_memory(j.data(), j.size(), w, h, "j"), ErrorCode::Format, "declares 300 codes");
  // the same table after the scan of a real JPEG (where a progressive file has its later tables)
  const Bytes good = seed_jpeg();
  Bytes late(good.begin(), good.end() - 2);  // without EOI
  late.insert(late.end(), j.begin() + 2, j.end());
  CHECK_ERROR(load_mem(late), ErrorCode::Format, "declares 300 codes, more than 256");
  // 256 codes is the most a table may hold: not refused by this rule
  j[4 + 2 + 1 + 14] = 106;
  CHECK_THROWS_AS(load_mem(j), esm::Error);  // (no frame: stb refuses it later)
  try {
    load_mem(j);
  } catch (const esm::Error& e) {
    CHECK(std::string(e.what()).find("codes") == std::string::npos);
  }
}

TEST_CASE("fuzz finding: JPEG scans that use Huffman tables no DHT defined") {
  // stb 2.27 reads such tables from uninitialised memory (and trips an
  // assert in debug builds); esm zeroes stb's allocations, compiles its
  // asserts out, and refuses the scan before stb sees it (zeroed tables
  // would decode to garbage pixels without an error). The fuzzer's input
  // is replayed below (regress_*.bin).
  const Bytes good = seed_jpeg();
  size_t sos = 0;
  for (size_t i = 2; i + 1 < good.size(); ++i)
    if (good[i] == 0xff && good[i + 1] == 0xda) {
      sos = i;
      break;
    }
  REQUIRE(sos > 0);
  REQUIRE(good[sos + 4] == 3);  // three components: (id, DC << 4 | AC) pairs follow
  Bytes b = good;
  for (int c = 0; c < 3; ++c) b[sos + 6 + size_t(2 * c)] = 0x23;  // DC table 2, AC table 3: never defined
  CHECK_ERROR(load_mem(b), ErrorCode::Format,
              "JPEG 'mem.png': the scan at offset " + std::to_string(sos) +
                  " uses DC Huffman table 2, which no DHT before it defines");
  int w = 0, h = 0;
  CHECK_ERROR(io::load_image16_from_memory(b.data(), b.size(), w, h, "j16"), ErrorCode::Format,
              "uses DC Huffman table 2");
  // only the AC table of the last component undefined
  b = good;
  b[sos + 6 + 4] = uint8_t((good[sos + 6 + 4] & 0xf0) | 3);
  CHECK_ERROR(load_mem(b), ErrorCode::Format, "uses AC Huffman table 3, which no DHT before it defines");
  // the tables the seed does define are accepted in any combination
  b = good;
  for (int c = 0; c < 3; ++c) b[sos + 6 + size_t(2 * c)] = good[sos + 6];
  CHECK_NOTHROW(load_mem(b));
}

// A grey baseline JPEG of 64x8 pixels (8 blocks) whose DC table holds one
// 9-bit code (category 15) and whose AC table one 10-bit code (end of
// block), followed by `zeros` bytes of scan data and EOI.
Bytes short_scan_jpeg(size_t zeros) {
  Bytes j = {0xff, 0xd8};
  auto segment = [&](uint8_t marker, const Bytes& payload) {
    j.push_back(0xff);
    j.push_back(marker);
    j.push_back(uint8_t((payload.size() + 2) >> 8));
    j.push_back(uint8_t(payload.size() + 2));
    j.insert(j.end(), payload.begin(), payload.end());
  };
  Bytes dqt(65, 1);
  dqt[0] = 0;  // 8-bit table 0
  segment(0xdb, dqt);
  segment(0xc0, {8, 0, 8, 0, 64, 1, 1, 0x11, 0});  // 8-bit, 8 high, 64 wide, 1 component
  Bytes dht(18, 0);
  dht[0] = 0x00;  // DC table 0
  dht[1 + 8] = 1;  // one code of 9 bits
  dht[17] = 15;    // category 15
  segment(0xc4, dht);
  dht[0] = 0x10;  // AC table 0
  dht[1 + 8] = 0;
  dht[1 + 9] = 1;  // one code of 10 bits
  dht[17] = 0x00;  // end of block
  segment(0xc4, dht);
  segment(0xda, {1, 1, 0x00, 0, 63, 0});
  j.insert(j.end(), zeros, 0);
  j.push_back(0xff);
  j.push_back(0xd9);
  return j;
}

TEST_CASE("fuzz finding: a JPEG scan that runs out of data before its last block") {
  // Each block needs 9 + 15 + 10 = 34 bits; 19 bytes hold 4 of the 8. stb
  // 2.27 meets EOI inside a 15-bit read with 7 bits left, its bit count goes
  // to -8 and the next refill shifts a zero by 32 bits: undefined behaviour,
  // harmless (0 on every target), the one report tests/sanitizers/ubsan.supp
  // names (stb 2.28 reads zeros there). JPEG carries no length of its scan
  // data, so esm cannot refuse this without decoding it: the missing blocks
  // decode as stb fills them, a known limitation (docs/robustness.md). The
  // point here: a consistent image, and under scripts/sanitize.sh no other
  // report (also for the shorter and longer scans around it).
  for (size_t zeros = 1; zeros <= 40; ++zeros) {
    CAPTURE(zeros);
    const Bytes j = short_scan_jpeg(zeros);
    const Image img = load_mem(j);
    CHECK(img.width == 64);
    CHECK(img.height == 8);
    CHECK(img.channels == 1);
    CHECK(img.pixels.size() == size_t(64 * 8));
  }
  // the fuzzer's input is this file (after its mode byte)
  const Bytes raw = slurp(std::string(ESM_SOURCE_DIR) + "/tests/fuzz/corpus/fuzz_image/regress_jpeg_scan_out_of_bits.bin");
  CHECK(Bytes(raw.begin() + 1, raw.end()) == short_scan_jpeg(19));
  // without its EOI, the same file is refused as truncated
  Bytes cut = short_scan_jpeg(19);
  cut.resize(cut.size() - 2);
  CHECK_ERROR(load_mem(cut), ErrorCode::Format, "is truncated: no EOI marker after the scan at offset");
}

// Every input a fuzzer found (tests/fuzz/corpus/<target>/regress_*.bin, mode
// byte first) goes through the same calls as its fuzz target: an esm::Error
// or a consistent result, nothing else (under scripts/sanitize.sh: no report).
TEST_CASE("fuzz findings: the saved inputs replay cleanly") {
  const std::string dir = std::string(ESM_SOURCE_DIR) + "/tests/fuzz/corpus/fuzz_image/";
  int replayed = 0;
  for (const char* name : {"regress_jpeg_dht_codes.bin", "regress_pnm16_rgb_to_grey.bin",
                           "regress_pnm_header_overflow.bin", "regress_jpeg_undefined_huffman.bin",
                           "regress_jpeg_scan_out_of_bits.bin", "regress_jpeg_dc_overflow.bin"}) {
    CAPTURE(name);
    const Bytes raw = slurp(dir + name);
    REQUIRE(raw.size() > 1);
    const Bytes b(raw.begin() + 1, raw.end());  // mode byte 0: as is
    io::ImageLimits lim;
    lim.max_pixels = int64_t(1) << 18;  // as in fuzz_image.cpp
    try {
      const Image img = io::load_image_from_memory(b.data(), b.size(), name, lim);
      CHECK(img.pixels.size() == size_t(img.width) * size_t(img.height) * size_t(img.channels));
    } catch (const esm::Error& e) {
      CHECK(std::string(e.what()).find(name) != std::string::npos);
    }
    try {
      int w = 0, h = 0;
      const std::vector<uint16_t> v = io::load_image16_from_memory(b.data(), b.size(), w, h, name, lim);
      CHECK(v.size() == size_t(w) * size_t(h));
    } catch (const esm::Error& e) {
      CHECK(std::string(e.what()).find(name) != std::string::npos);
    }
    ++replayed;
  }
  CHECK(replayed == 6);
}

TEST_CASE("fuzz finding: 16-bit PNM is refused (stb 2.27 byte-swaps it and mis-sizes its grey conversion)") {
  std::string rgb = "P6\n4 3\n420\n";
  rgb += std::string(4 * 3 * 3 * 2, '\x11');
  int w = 0, h = 0;
  CHECK_ERROR(io::load_image16_from_memory(rgb.data(), rgb.size(), w, h, "p.ppm"), ErrorCode::Unsupported,
              "image 'p.ppm' is a 16-bit PNM (maxval above 255)");
  CHECK_ERROR(io::load_image_from_memory(rgb.data(), rgb.size(), "p.ppm"), ErrorCode::Unsupported, "16-bit PNM");
  std::string grey = "P5 2 1 65535\n";
  grey += std::string("\x01\x02\x03\x04", 4);
  CHECK_ERROR(io::load_image16_from_memory(grey.data(), grey.size(), w, h, "g.pgm"), ErrorCode::Unsupported,
              "convert it to a 16-bit PNG");
  // a header number past 2^31-1 (stb 2.27 overflows an int on it)
  std::string huge = "P5\n" + std::string(120, '2') + " 1 255\n";
  huge += std::string(16, 'x');
  CHECK_ERROR(io::load_image_from_memory(huge.data(), huge.size(), "h.pgm"), ErrorCode::Format,
              "PNM 'h.pgm': header field 'width' is larger than 2^31-1");
  huge = "P6 # comment\n4 # another\n99999999999 255\n";
  CHECK_ERROR(io::load_image16_from_memory(huge.data(), huge.size(), w, h, "h.ppm"), ErrorCode::Format,
              "header field 'height' is larger than 2^31-1");
  // 8-bit PNM still loads, also as grey through load_image16 (stb's grey weights)
  std::string ppm = "P6\n2 1\n255\n";
  ppm += std::string("\x10\x20\x30\xff\x00\x00", 6);
  const Image im = io::load_image_from_memory(ppm.data(), ppm.size(), "ok.ppm");
  CHECK(im.pixels == Bytes({0x10, 0x20, 0x30, 0xff, 0x00, 0x00}));
  const std::vector<uint16_t> g = io::load_image16_from_memory(ppm.data(), ppm.size(), w, h, "ok.ppm");
  REQUIRE(g.size() == 2);
  CHECK(g[0] == ((0x10 * 77 + 0x20 * 150 + 0x30 * 29) >> 8));
  CHECK(g[1] == ((0xff * 77) >> 8));
}

TEST_CASE("hostile PFM from memory") {
  int w = 0, h = 0;
  auto pfm = [&](const std::string& s) { return io::read_pfm_from_memory(s.data(), s.size(), w, h, "d.pfm"); };
  CHECK_ERROR(pfm(""), ErrorCode::Format, "'d.pfm' is not a single-channel PFM");
  CHECK_ERROR(pfm("PF\n2 2\n-1\n"), ErrorCode::Format, "is not a single-channel PFM (magic 'PF')");
  CHECK_ERROR(pfm("Pf\n0 2\n-1\n"), ErrorCode::Format, "bad width '0'");
  CHECK_ERROR(pfm("Pf\n2 99999999\n-1\n"), ErrorCode::Format, "bad height '99999999'");
  CHECK_ERROR(pfm("Pf\n2 2\nnan\n"), ErrorCode::Format, "bad scale 'nan'");
  CHECK_ERROR(pfm("Pf\n2 2\n0\n"), ErrorCode::Format, "bad scale '0'");
  CHECK_ERROR(pfm("Pf\n2 2\n-1"), ErrorCode::Format, "'d.pfm' is truncated");
  CHECK_ERROR(pfm("Pf\n1048576 1048576\n-1\n" + std::string(64, 'x')), ErrorCode::Format,
              "truncated: 64 data bytes for 1048576x1048576");
  std::string ok = "Pf\n2 1\n-1\n";
  const float v[2] = {1.5f, -2.0f};
  ok.append(reinterpret_cast<const char*>(v), 8);
  CHECK(pfm(ok) == std::vector<float>({1.5f, -2.0f}));
  CHECK(w == 2);
  CHECK(h == 1);
}

// ---------------------------------------------------------------------------
// Model::infer

TEST_CASE("infer: left and right of different sizes") {
  Model m = s_gwc();
  const Image a = pattern(40, 32, 3), b = pattern(41, 32, 3), c = pattern(40, 33, 1);
  CHECK_ERROR(m.infer(a, b), ErrorCode::ShapeMismatch, "left image is 40x32 but right image is 41x32");
  CHECK_ERROR(m.infer(a, c), ErrorCode::ShapeMismatch, "left image is 40x32 but right image is 40x33");
  CHECK(m.arena_bytes() == 0);  // refused before anything was allocated
}

TEST_CASE("infer: tiny images are padded to the smallest size the network runs at") {
  Model m = s_gwc();
  const Image l = pattern(5, 7, 3);
  Image r = l;
  for (auto& p : r.pixels) p = uint8_t(p / 2 + 30);
  const esm::Disparity d = m.infer(l, r);
  CHECK(d.width == 5);
  CHECK(d.height == 7);
  REQUIRE(d.values.size() == 35);
  CHECK(finite_map(d));
  CHECK(m.infer(l, r).values == d.values);  // deterministic
  const esm::Disparity one = m.infer(pattern(1, 1, 1), pattern(1, 1, 1));
  CHECK(one.values.size() == 1);
  CHECK(finite_map(one));
  // M and L run at 32 x 32
  Model mm = Model::synthetic(esm::model_config_from_name("M-nc"), 2024);
  CHECK(finite_map(mm.infer(l, r)));
  // infer_tensor takes padded tensors: too small for S is a clear error
  CHECK_ERROR(m.infer_tensor(Tensor::zeros({1, 3, 32, 32}), Tensor::zeros({1, 3, 32, 32})),
              ErrorCode::ShapeMismatch, "the S-gwc model needs padded inputs of at least 64x64, got 32x32");
  CHECK(m.infer_tensor(Tensor::zeros({1, 3, 64, 64}), Tensor::zeros({1, 3, 64, 64})).numel() == 64 * 64);
}

TEST_CASE("infer: the pixel limit refuses huge inputs before allocating") {
  Model m = s_gwc();
  CHECK(m.max_pixels() == Model::kDefaultMaxPixels);
  CHECK(Model::kDefaultMaxPixels == 8388608);
  // default limit: a 4000 x 3000 pair pads to 4000 x 3008 = 12.0 Mpx
  const Image big = pattern(4000, 3000, 1);
  CHECK_ERROR(m.infer(big, big), ErrorCode::ResourceLimit,
              "infer: 4000x3000 images (padded to 4000x3008) are 12032000 pixels, more than the limit of 8388608");
  CHECK(m.arena_bytes() == 0);
  // a configured limit
  m.set_max_pixels(10000);
  const Image a = pattern(100, 70, 3);  // padded to 128 x 96 = 12288
  CHECK_ERROR(m.infer(a, a), ErrorCode::ResourceLimit, "are 12288 pixels, more than the limit of 10000");
  CHECK_ERROR(m.infer_tensor(Tensor::zeros({1, 3, 128, 128}), Tensor::zeros({1, 3, 128, 128})),
              ErrorCode::ResourceLimit, "input tensors of 128x128 are 16384 pixels");
  CHECK(m.arena_bytes() == 0);
  m.set_max_pixels(12288);
  CHECK(m.infer(a, a).values.size() == 7000);
  m.set_max_pixels(0);  // unlimited
  CHECK(m.infer(a, a).values.size() == 7000);
  CHECK_ERROR(m.set_max_pixels(-1), ErrorCode::InvalidArgument, "negative limit");
}

// ---------------------------------------------------------------------------
// Tools

namespace {

struct ToolRun {
  bool signalled = false;
  int status = -1;
  std::string err;
};

ToolRun run_tool(const std::string& exe, const std::string& args) {
  const std::string errf = esm_test::temp_path("hostile_tool_stderr.txt");
  const std::string cmd = "'" + exe + "' " + args + " > /dev/null 2> '" + errf + "'";
  const int rc = std::system(cmd.c_str());
  ToolRun r;
  r.signalled = WIFSIGNALED(rc);
  r.status = WIFEXITED(rc) ? WEXITSTATUS(rc) : -1;
  const Bytes e = slurp(errf);
  r.err.assign(e.begin(), e.end());
  return r;
}

}  // namespace

TEST_CASE("tools: hostile inputs give exit status 1 and one error line") {
  const std::string bin = ESM_BINARY_DIR;
  auto q = [](const std::string& p) { return "'" + p + "'"; };
  const std::string junk = esm_test::temp_path("hostile_tool_junk.bin");
  write_file(junk, Bytes(300, 0xab));
  const std::string other = std::string(ESM_SOURCE_DIR) + "/tests/fixtures/ckpt/dp_adamw.pth";
  const std::string out = esm_test::temp_path("hostile_tool_out.esmw");
  const std::string pfm = esm_test::temp_path("hostile_tool_out.pfm");
  std::remove(out.c_str());
  std::remove(pfm.c_str());
  // valid S-gwc weights and a left/right pair of different sizes, for esm-depth
  const std::string weights = esm_test::temp_path("hostile_tool_s_gwc.esmw");
  const esm::ModelConfig cfg = esm::model_config_from_name("S-gwc");
  esm::save_esmw(weights, cfg, variant_tensors(cfg));
  const std::string left = esm_test::temp_path("hostile_tool_left.png"), right = esm_test::temp_path("hostile_tool_right.png");
  io::save_png(left, pattern(40, 32, 3));
  io::save_png(right, pattern(41, 32, 3));
  const std::string depth = "--out-pfm " + q(pfm) + " --weights ";
  const std::map<std::string, std::vector<std::string>> cases = {
      {"esm-convert",
       {q(junk) + " " + q(out), q(other) + " " + q(out), "/nonexistent.ckpt " + q(out), "--no-such-flag",
        "--max-disp 7x a b"}},
      {"esm-eval", {"--pred " + q(junk) + " --gt " + q(junk), "--pred /nonexistent.pfm --gt x.png", "--no-such-flag"}},
      {"esm-depth",
       {depth + q(junk) + " --left " + q(left) + " --right " + q(left),
        depth + q(other) + " --left " + q(left) + " --right " + q(left),
        depth + q(weights) + " --left " + q(junk) + " --right " + q(left),
        depth + q(weights) + " --left " + q(left) + " --right " + q(right), "--no-such-flag",
        "--left " + q(left)}},
  };
  int ran = 0;
  for (const auto& kv : cases) {
    const std::string exe = bin + "/" + kv.first;
    if (!esm_test::file_exists(exe)) {
      MESSAGE("skipping " << kv.first << ": not built");
      continue;
    }
    for (const std::string& args : kv.second) {
      const ToolRun r = run_tool(exe, args);
      INFO(kv.first << " " << args << " -> status " << r.status << ", stderr: " << r.err);
      CHECK_FALSE(r.signalled);
      CHECK(r.status == 1);
      CHECK(r.err.find(kv.first + ": error: ") == 0);
      CHECK(r.err.find("Sanitizer") == std::string::npos);
      CHECK(r.err.find("runtime error") == std::string::npos);
      ++ran;
    }
  }
  CHECK_FALSE(esm_test::file_exists(out));  // nothing half-written
  CHECK_FALSE(esm_test::file_exists(pfm));
  MESSAGE(ran << " hostile tool runs");
}

namespace {

std::vector<std::string> dir_entries(const std::string& dir) {
  std::vector<std::string> v;
  if (DIR* d = opendir(dir.c_str())) {
    while (dirent* e = readdir(d)) {
      const std::string n = e->d_name;
      if (n != "." && n != "..") v.push_back(n);
    }
    closedir(d);
  }
  std::sort(v.begin(), v.end());
  return v;
}

}  // namespace

TEST_CASE("tools: missing flag values, unwritable outputs, existing outputs replaced only on success") {
  const std::string bin = ESM_BINARY_DIR;
  auto q = [](const std::string& p) { return "'" + p + "'"; };
  const std::string conv = bin + "/esm-convert", eval = bin + "/esm-eval", depth = bin + "/esm-depth";
  if (!esm_test::file_exists(conv) || !esm_test::file_exists(eval) || !esm_test::file_exists(depth)) {
    MESSAGE("skipping: tools not built");
    return;
  }
  const std::string dir = esm_test::temp_path("hostile_tools_out");
  REQUIRE(std::system(("rm -rf " + q(dir) + " && mkdir -p " + q(dir)).c_str()) == 0);
  const std::string ckpt = std::string(ESM_SOURCE_DIR) + "/tests/fixtures/ckpt_real/esmstereo_S_gwc_synthetic.ckpt";
  const std::string other = std::string(ESM_SOURCE_DIR) + "/tests/fixtures/ckpt/dp_adamw.pth";
  const std::string pfm = esm_test::temp_path("hostile_tools_pred.pfm");
  io::write_pfm(pfm, 2, 2, std::vector<float>(4, 1.0f));

  struct Case {
    std::string exe, args, what;
  };
  const std::vector<Case> cases = {
      // a flag at the end of the line without its value
      {conv, q(ckpt) + " " + q(dir + "/w.esmw") + " --max-disp", "esm-convert: error: flag --max-disp needs a value"},
      {eval, "--gt " + q(pfm) + " --pred", "esm-eval: error: "},
      {depth, "--left a.png --right b.png --out-pfm x.pfm --weights", "esm-depth: error: "},
      // outputs that cannot be written
      {conv, q(ckpt) + " /nonexistent/dir/w.esmw", "esm-convert: error: "},
      {conv, q(ckpt) + " " + q(dir), "esm-convert: error: "},  // a folder
      {conv, q(ckpt) + " " + q(pfm + "/w.esmw"), "esm-convert: error: "},  // under a file
  };
  for (const Case& c : cases) {
    const ToolRun r = run_tool(c.exe, c.args);
    INFO(c.exe << " " << c.args << " -> status " << r.status << ", stderr: " << r.err);
    CHECK_FALSE(r.signalled);
    CHECK(r.status == 1);
    CHECK(r.err.find(c.what) == 0);
    CHECK(std::count(r.err.begin(), r.err.end(), '\n') == 1);  // one line
  }
  CHECK(dir_entries(dir).empty());

  // An existing output file: a failing conversion leaves it untouched (and no
  // temporary behind); a successful one replaces it atomically.
  const std::string out = dir + "/w.esmw";
  write_file(out, Bytes{'o', 'l', 'd'});
  ToolRun r = run_tool(conv, q(other) + " " + q(out));
  CHECK(r.status == 1);
  CHECK(r.err.find("esm-convert: error: ") == 0);
  CHECK(slurp(out) == Bytes({'o', 'l', 'd'}));
  CHECK(dir_entries(dir) == std::vector<std::string>({"w.esmw"}));
  r = run_tool(conv, q(ckpt) + " " + q(out));
  INFO(r.err);
  REQUIRE(r.status == 0);
  CHECK(dir_entries(dir) == std::vector<std::string>({"w.esmw"}));
  CHECK(Model::load(out).config().name() == "S-gwc");
  // a second conversion over it (fp16 now) replaces it again
  const Bytes f32 = slurp(out);
  r = run_tool(conv, q(ckpt) + " " + q(out) + " --fp16");
  REQUIRE(r.status == 0);
  CHECK(slurp(out).size() < f32.size());
  CHECK(dir_entries(dir) == std::vector<std::string>({"w.esmw"}));
  std::remove(pfm.c_str());
}
