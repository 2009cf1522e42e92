// Writes the seed corpora of the fuzz targets into tests/fuzz/corpus/<target>/
// (they are checked in; rerun after a format change):
//
//   g++ -std=c++17 -O1 -Iinclude -I/usr/include/stb -DESM_HAVE_STB=1 tests/fuzz/make_seeds.cpp -o /tmp/make_seeds
//   /tmp/make_seeds .        (from the repository root)
//
// fuzz_esmw: tiny ESMW files from serialize_esmw. fuzz_image: small PNGs of
// every colour type and depth, a JPEG, BMP, TGA and PNM (mode byte 0 = as
// is, 1 = PNG CRCs repaired). fuzz_pfm: small PFMs of both byte orders.
// fuzz_checkpoint: each tests/fixtures/ckpt/*.pth as a file (mode 0), its
// data.pkl alone (mode 1) and as a frame of pickle + storages (mode 2).
#include <esm/esm.h>

#include "ckpt_frame.h"

#include <cstdio>
#include <dirent.h>
#include <fstream>
#include <map>
#include <string>
#include <sys/stat.h>
#include <vector>

using Bytes = std::vector<uint8_t>;

namespace {

std::string g_root;

void write(const std::string& target, const std::string& name, const Bytes& b, int mode = -1) {
  const std::string dir = g_root + "/tests/fuzz/corpus/" + target;
  ::mkdir((g_root + "/tests/fuzz/corpus").c_str(), 0755);
  ::mkdir(dir.c_str(), 0755);
  Bytes out;
  if (mode >= 0) out.push_back(uint8_t(mode));
  out.insert(out.end(), b.begin(), b.end());
  std::ofstream f(dir + "/" + name, std::ios::binary | std::ios::trunc);
  f.write(reinterpret_cast<const char*>(out.data()), std::streamsize(out.size()));
  std::printf("  %s/%s: %zu bytes\n", target.c_str(), name.c_str(), out.size());
}

Bytes slurp(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return Bytes((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
}

esm::Tensor seq(const esm::Shape& s) {
  esm::Tensor t = esm::Tensor::zeros(s);
  for (int64_t i = 0; i < t.numel(); ++i) t.data<float>()[i] = float(i % 7) * 0.5f - 1.0f;
  return t;
}

void esmw_seeds() {
  esm::Tensor counter = esm::Tensor::zeros({1}, esm::DType::I64);
  counter.data<int64_t>()[0] = 7;
  const std::vector<std::pair<std::string, esm::Tensor>> small = {
      {"conv.weight", seq({2, 3})}, {"bn.bias", seq({3})}, {"bn.num_batches_tracked", counter}};
  esm::ModelConfig cfg;
  write("fuzz_esmw", "small_f32.esmw", esm::serialize_esmw(cfg, small, esm::DType::F32));
  cfg.variant = esm::Variant::L;
  cfg.cost = esm::CostVolume::NormCorr;
  cfg.max_disp = 256;
  write("fuzz_esmw", "small_f16_L_nc.esmw", esm::serialize_esmw(cfg, small, esm::DType::F16));
  const std::vector<std::pair<std::string, esm::Tensor>> odd = {
      {"a.rank5", seq({1, 2, 1, 2, 1})}, {"b.empty", esm::Tensor::zeros({0, 4})}, {"c.\xc3\xa9t\xc3\xa9", seq({1})}};
  write("fuzz_esmw", "rank5_empty_utf8.esmw", esm::serialize_esmw(esm::ModelConfig(), odd));
  write("fuzz_esmw", "no_tensors.esmw", esm::serialize_esmw(esm::ModelConfig(), {}));
}

// --- images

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
// rows: packed scanlines without the filter byte; filter cycles 0..4 per row.
Bytes png(int w, int h, int depth, int colour, const std::vector<Bytes>& rows, const Bytes& plte = {},
          const Bytes& trns = {}) {
  Bytes raw;
  int y = 0;
  for (const Bytes& r : rows) {
    raw.push_back(uint8_t(y++ % 5));  // any filter type decodes; the values do not matter for a seed
    raw.insert(raw.end(), r.begin(), r.end());
  }
  int zlen = 0;
  unsigned char* z = stbi_zlib_compress(raw.data(), int(raw.size()), &zlen, 6);
  Bytes idat(z, z + zlen);
  STBIW_FREE(z);
  Bytes out = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1a, '\n'};
  Bytes ihdr;
  be32(ihdr, uint32_t(w));
  be32(ihdr, uint32_t(h));
  for (uint8_t b : {uint8_t(depth), uint8_t(colour), uint8_t(0), uint8_t(0), uint8_t(0)}) ihdr.push_back(b);
  chunk(out, "IHDR", ihdr);
  if (!plte.empty()) chunk(out, "PLTE", plte);
  if (!trns.empty()) chunk(out, "tRNS", trns);
  // split the data over two IDAT chunks
  const size_t half = idat.size() / 2;
  chunk(out, "IDAT", Bytes(idat.begin(), idat.begin() + long(half)));
  chunk(out, "IDAT", Bytes(idat.begin() + long(half), idat.end()));
  chunk(out, "IEND", {});
  return out;
}

void sink(void* ctx, void* data, int size) {
  auto* v = static_cast<Bytes*>(ctx);
  v->insert(v->end(), static_cast<uint8_t*>(data), static_cast<uint8_t*>(data) + size);
}

void image_seeds() {
  const int w = 6, h = 5;
  struct Kind {
    const char* name;
    int depth, colour, spp;
  };
  const Kind kinds[] = {{"grey8", 8, 0, 1},   {"grey16", 16, 0, 1}, {"grey1", 1, 0, 1},  {"ga8", 8, 4, 2},
                        {"ga16", 16, 4, 2},   {"rgb8", 8, 2, 3},    {"rgb16", 16, 2, 3}, {"rgba8", 8, 6, 4},
                        {"rgba16", 16, 6, 4}, {"pal4", 4, 3, 1},    {"pal8", 8, 3, 1}};
  Bytes plte;
  for (int i = 0; i < 16; ++i)
    for (int c = 0; c < 3; ++c) plte.push_back(uint8_t(i * 16 + c * 40));
  for (const Kind& k : kinds) {
    std::vector<Bytes> rows;
    const size_t bits = size_t(w) * size_t(k.spp) * size_t(k.depth);
    for (int y = 0; y < h; ++y) {
      Bytes r((bits + 7) / 8);
      for (size_t i = 0; i < r.size(); ++i) r[i] = uint8_t((i * 29 + size_t(y) * 71) & (k.colour == 3 ? 0x77 : 0xff));
      rows.push_back(r);
    }
    const Bytes trns = k.colour == 3 ? Bytes{0, 128, 255} : Bytes{};
    const Bytes b = png(w, h, k.depth, k.colour, rows, k.colour == 3 ? plte : Bytes{}, trns);
    write("fuzz_image", std::string(k.name) + ".png", b, 0);
    write("fuzz_image", std::string(k.name) + "_crcfix.png", b, 1);
  }
  esm::Image img;
  img.width = 16;
  img.height = 12;
  img.channels = 3;
  for (int i = 0; i < 16 * 12 * 3; ++i) img.pixels.push_back(uint8_t((i * 37) ^ (i >> 4)));
  Bytes jpg, bmp, tga;
  stbi_write_jpg_to_func(sink, &jpg, 16, 12, 3, img.pixels.data(), 80);
  write("fuzz_image", "rgb.jpg", jpg, 0);
  Bytes grey_jpg;
  std::vector<uint8_t> grey(16 * 12);
  for (size_t i = 0; i < grey.size(); ++i) grey[i] = uint8_t(i * 3);
  stbi_write_jpg_to_func(sink, &grey_jpg, 16, 12, 1, grey.data(), 60);
  write("fuzz_image", "grey.jpg", grey_jpg, 0);
  stbi_write_bmp_to_func(sink, &bmp, 16, 12, 3, img.pixels.data());
  write("fuzz_image", "rgb.bmp", bmp, 0);
  stbi_write_tga_to_func(sink, &tga, 16, 12, 3, img.pixels.data());
  write("fuzz_image", "rgb_rle.tga", tga, 0);
  std::string ppm = "P6\n4 3\n255\n";
  for (int i = 0; i < 36; ++i) ppm += char(i * 7);
  write("fuzz_image", "rgb.ppm", Bytes(ppm.begin(), ppm.end()), 0);
  std::string pgm = "P5 3 2 255\n";
  for (int i = 0; i < 6; ++i) pgm += char(i * 40);
  write("fuzz_image", "grey.pgm", Bytes(pgm.begin(), pgm.end()), 0);
}

void pfm_seeds() {
  auto pfm = [](const std::string& header, int n, bool little) {
    Bytes b(header.begin(), header.end());
    for (int i = 0; i < n; ++i) {
      const uint32_t u = esm::float_bits(float(i) * 0.75f - 2.0f);
      for (int k = 0; k < 4; ++k) b.push_back(uint8_t(u >> (8 * (little ? k : 3 - k))));
    }
    return b;
  };
  write("fuzz_pfm", "le_3x2.pfm", pfm("Pf\n3 2\n-1\n", 6, true));
  write("fuzz_pfm", "be_2x2.pfm", pfm("Pf\n2 2\n1.0\n", 4, false));
  write("fuzz_pfm", "crlf_1x1.pfm", pfm("Pf\r\n1 1\r\n-0.5\n", 1, true));
}

void checkpoint_seeds() {
  const std::string dir = g_root + "/tests/fixtures/ckpt";
  DIR* d = opendir(dir.c_str());
  if (!d) {
    std::fprintf(stderr, "no %s\n", dir.c_str());
    return;
  }
  std::vector<std::string> names;
  while (dirent* e = readdir(d)) {
    const std::string n = e->d_name;
    if (n.size() > 4 && n.compare(n.size() - 4, 4, ".pth") == 0) names.push_back(n);
  }
  closedir(d);
  for (const std::string& n : names) {
    const Bytes file = slurp(dir + "/" + n);
    write("fuzz_checkpoint", "file_" + n, file, 0);
    try {
      esm::io::ZipReader zip(file.data(), file.size(), n);
      const std::string first = zip.entries().front().name;
      const std::string prefix = first.substr(0, first.find('/') + 1);
      esm_fuzz::CkptParts parts;
      const esm::io::ByteView pkl = zip.read_unverified(*zip.find(prefix + "data.pkl"));
      parts.pickle.assign(pkl.data, pkl.data + pkl.size);
      std::map<int, Bytes> storages;
      for (const esm::io::ZipEntry& e : zip.entries()) {
        if (e.name.compare(0, prefix.size() + 5, prefix + "data/") != 0) continue;
        const esm::io::ByteView v = zip.read_unverified(e);
        storages[std::stoi(e.name.substr(prefix.size() + 5))] = Bytes(v.data, v.data + v.size);
      }
      if (!storages.empty()) parts.storages.resize(size_t(storages.rbegin()->first) + 1);
      for (auto& kv : storages) parts.storages[size_t(kv.first)] = kv.second;
      write("fuzz_checkpoint", "pickle_" + n, parts.pickle, 1);
      write("fuzz_checkpoint", "frame_" + n, esm_fuzz::make_frame(parts), 2);
    } catch (const esm::Error& e) {
      std::printf("  (%s: %s; file seed only)\n", n.c_str(), e.what());
    }
  }
}

}  // namespace

int main(int argc, char** argv) {
  g_root = argc > 1 ? argv[1] : ".";
  esmw_seeds();
  image_seeds();
  pfm_seeds();
  checkpoint_seeds();
  return 0;
}
