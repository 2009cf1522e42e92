// esm io: images in and disparity maps out.
//
// - load_image: PNG / JPEG / BMP / TGA / PNM through stb_image (compiled
//   static into each translation unit, so it never clashes with a user's
//   own stb). 8-bit RGB, grey, grey+alpha, RGBA and paletted images are
//   all returned as 8-bit RGB or grey; 16-bit images are reduced to 8 bits
//   (value >> 8). The pixel count is checked against a limit BEFORE
//   anything is decoded, and PNG chunk CRCs are verified (stb does not).
//   load_image_from_memory / load_image16_from_memory / read_pfm_from_memory
//   decode bytes already in memory (the file functions use them).
//   Debian 12 ships stb_image 2.27; the checks in detail:: run before it
//   and stand in front of the bugs fuzzing found there (tests/fuzz,
//   docs/robustness.md): JPEG Huffman tables of more than 256 codes or
//   used undefined, truncated JPEG scans (no EOI), PNM header numbers above
//   2^31-1, 16-bit PNM (refused: read byte-swapped).
// - save_png (8-bit), save_png16 (16-bit grey, the KITTI disparity
//   convention), write_pfm / read_pfm (single-channel float, little-endian,
//   rows bottom to top). Every writer is atomic: a temporary file renamed
//   into place, nothing partial left on failure.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/io/image.h directly"
#endif

#include <cmath>
#include <cstdlib>
#include <cstdio>
#include <cstring>
#include <string>
#include <vector>

#if defined(ESM_HAVE_STB)
#ifndef STB_IMAGE_STATIC
#define STB_IMAGE_STATIC
#endif
#ifndef STB_IMAGE_WRITE_STATIC
#define STB_IMAGE_WRITE_STATIC
#endif
#define STB_IMAGE_IMPLEMENTATION
#define STB_IMAGE_WRITE_IMPLEMENTATION
// Only the documented formats are compiled in: stb's GIF, PSD, HDR and PIC
// decoders are attack surface no stereo pair needs.
#define STBI_ONLY_PNG
#define STBI_ONLY_JPEG
#define STBI_ONLY_BMP
#define STBI_ONLY_TGA
#define STBI_ONLY_PNM
// stb 2.27 decodes a JPEG scan with a Huffman table no DHT defined from
// uninitialised memory (found by tests/fuzz): every allocation is zeroed.
// Its assertions are compiled out in every build, as in release builds:
// esm never aborts on input.
#if !defined(STBI_MALLOC) && !defined(STBI_REALLOC) && !defined(STBI_FREE)
#define STBI_MALLOC(sz) calloc(1, sz)
#define STBI_REALLOC(p, newsz) realloc(p, newsz)
#define STBI_FREE(p) free(p)
#endif
#ifndef STBI_ASSERT
#define STBI_ASSERT(x) ((void)0)
#endif
#define STBI_NO_STDIO_UNUSED_WARNING
#if defined(__GNUC__)
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wunused-function"
#pragma GCC diagnostic ignored "-Wsign-compare"
#pragma GCC diagnostic ignored "-Wmissing-field-initializers"
#pragma GCC diagnostic ignored "-Wunused-but-set-variable"
#pragma GCC diagnostic ignored "-Wimplicit-fallthrough"
#pragma GCC diagnostic ignored "-Wdouble-promotion"
#pragma GCC diagnostic ignored "-Wconversion"
#pragma GCC diagnostic ignored "-Wshadow"
#if !defined(__clang__)
#pragma GCC diagnostic ignored "-Wstringop-overflow"  // false positives in stbi__convert_format at -O3
#endif
#endif
#include <stb_image.h>
#include <stb_image_write.h>
#if defined(__GNUC__)
#pragma GCC diagnostic pop
#endif
#endif

namespace esm {

// An 8-bit image, pixels interleaved row by row (HWC): channels 1 (grey) or 3 (RGB);
// RGBA (4) is accepted by the model too, alpha ignored.
struct Image {
  int width = 0;
  int height = 0;
  int channels = 0;
  std::vector<uint8_t> pixels;

  bool empty() const { return width <= 0 || height <= 0 || pixels.empty(); }
  uint8_t at(int x, int y, int c) const {
    return pixels[(static_cast<std::size_t>(y) * static_cast<std::size_t>(width) + static_cast<std::size_t>(x)) *
                      static_cast<std::size_t>(channels) +
                  static_cast<std::size_t>(c)];
  }
};

namespace io {

struct ImageLimits {
  // Largest accepted image, in pixels (default 64 Mpx, ~8k x 8k).
  int64_t max_pixels = int64_t(64) << 20;
};

#if defined(ESM_HAVE_STB)
namespace detail {
// Checks the bytes handed to stb (which takes an int length).
inline int stb_len(const void* data, std::size_t size, const std::string& label) {
  ESM_REQUIRE(data != nullptr || size == 0, ErrorCode::InvalidArgument, "image '", label, "': null data");
  ESM_REQUIRE(size > 0, ErrorCode::Format, "image '", label, "' is empty");
  ESM_REQUIRE(size <= static_cast<std::size_t>(0x7fffffff), ErrorCode::ResourceLimit, "image '", label,
              "' is larger than 2 GiB");
  return static_cast<int>(size);
}

// stb_image does not verify PNG chunk CRCs (a flipped byte would decode to
// wrong pixels): walk the chunks up to IEND, checking each one's length
// (Format: truncated) and CRC (Checksum).
inline void check_png_crcs(const uint8_t* d, std::size_t n, const std::string& label) {
  static const uint8_t sig[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1a, '\n'};
  if (n < 8 || std::memcmp(d, sig, 8) != 0) return;
  std::size_t pos = 8;
  while (true) {
    ESM_REQUIRE(n - pos >= 12, ErrorCode::Format, "PNG '", label, "' is truncated: no IEND chunk after ", pos,
                " bytes");
    const uint32_t len = uint32_t(d[pos]) << 24 | uint32_t(d[pos + 1]) << 16 | uint32_t(d[pos + 2]) << 8 | d[pos + 3];
    ESM_REQUIRE(len <= n - pos - 12, ErrorCode::Format, "PNG '", label, "': the chunk at offset ", pos, " announces ",
                len, " bytes, past the end of the file (truncated?)");
    const uint8_t* c = d + pos + 8 + len;
    const uint32_t stored = uint32_t(c[0]) << 24 | uint32_t(c[1]) << 16 | uint32_t(c[2]) << 8 | c[3];
    const uint32_t got = crc32(d + pos + 4, std::size_t(len) + 4);
    std::string type;
    for (int k = 4; k < 8; ++k) {
      const uint8_t ch = d[pos + static_cast<std::size_t>(k)];
      type += (ch >= 0x20 && ch < 0x7f) ? static_cast<char>(ch) : '?';
    }
    ESM_REQUIRE(stored == got, ErrorCode::Checksum, "PNG '", label, "': CRC mismatch in chunk '", type, "' at offset ",
                pos, " (corrupted file)");
    if (type == "IEND") return;
    pos += std::size_t(len) + 12;
  }
}

// stb_image 2.27 (Debian 12's libstb) overflows its Huffman tables when a
// JPEG DHT table declares more than 256 codes (fixed upstream in 2.28), and
// decodes a scan whose components select a Huffman table that no DHT
// defined with an all-zero table (garbage pixels, no error). Walk the JPEG
// the way stb does -- segments skipped by their length, the entropy-coded
// data after SOS scanned for markers, bytes between segments scanned for
// 0xFF -- and refuse both before stb sees them. Every place where stb could
// read a DHT or an SOS is visited (and a few where it would not).
// The same walk refuses a JPEG whose scans are not followed by an EOI
// marker: a truncated file, which stb would decode without an error, the
// missing rows grey (and 2.27 runs out of scan bits with a shift of a zero
// by 32 or more bits there, undefined behaviour though harmless; 2.28 reads
// zeros instead; docs/robustness.md).
inline void check_jpeg_markers(const uint8_t* d, std::size_t n, const std::string& label) {
  std::size_t pos = 0;
  while (pos < n && d[pos] == 0xff) ++pos;
  if (pos == 0 || pos >= n || d[pos] != 0xd8) return;  // no SOI: not a JPEG for stb either
  ++pos;
  auto byte = [&](std::size_t at) -> unsigned { return at < n ? d[at] : 0u; };  // stb reads 0 past the end
  bool defined[2][4] = {};  // [DC, AC][table id]: defined by a DHT so far
  bool progressive = false;
  std::size_t last_scan = n;  // offset of the last SOS seen (n: none)
  while (pos < n) {
    if (d[pos] != 0xff) {
      ++pos;
      continue;
    }
    while (pos < n && d[pos] == 0xff) ++pos;
    if (pos >= n) break;
    const unsigned m = d[pos++];
    if (m == 0x00 || (m >= 0xd0 && m <= 0xd7)) continue;  // stuffed 0xFF, restart marker
    if (m == 0xd9) return;                                // EOI: stb stops here
    const std::size_t seg = pos;                           // the length field
    const int64_t len = int64_t(byte(seg) << 8 | byte(seg + 1));
    if (m == 0xc4) {
      int64_t L = len - 2;
      std::size_t at = seg + 2;
      while (L > 0) {  // stb's table loop, with its length accounting
        const unsigned q = byte(at++);
        if ((q >> 4) > 1 || (q & 15) > 3) return;  // stb refuses the table
        unsigned codes = 0;
        for (int i = 0; i < 16; ++i) codes += byte(at++);
        ESM_REQUIRE(codes <= 256, ErrorCode::Format, "JPEG '", label, "': Huffman table (DHT at offset ", seg - 2,
                    ") declares ", codes, " codes, more than 256 (corrupt file)");
        defined[q >> 4][q & 15] = true;
        at += codes;
        L -= 17 + int64_t(codes);
      }
    } else if (m == 0xc2) {
      progressive = true;
    } else if (m == 0xda) {
      // SOS: Ns, Ns x (component id, DC table << 4 | AC table), Ss, Se, Ah << 4 | Al.
      // A baseline scan uses both tables of each component; a progressive
      // one the DC table in a first DC scan (Ss = 0, Ah = 0), the AC table
      // in an AC scan (Ss > 0), none in a DC refinement.
      const unsigned ns = byte(seg + 2);
      if (ns < 1 || ns > 4 || len != int64_t(6 + 2 * ns)) return;  // stb refuses the scan header
      const unsigned ss = byte(seg + 3 + 2 * ns), ah = byte(seg + 5 + 2 * ns) >> 4;
      const bool uses_dc = !progressive || (ss == 0 && ah == 0), uses_ac = !progressive || ss != 0;
      for (unsigned k = 0; k < ns; ++k) {
        const unsigned t = byte(seg + 4 + 2 * k), dc = t >> 4, ac = t & 15;
        if (dc > 3 || ac > 3) return;  // stb refuses the scan header
        ESM_REQUIRE(!uses_dc || defined[0][dc], ErrorCode::Format, "JPEG '", label, "': the scan at offset ", seg - 2,
                    " uses DC Huffman table ", dc, ", which no DHT before it defines (corrupt file)");
        ESM_REQUIRE(!uses_ac || defined[1][ac], ErrorCode::Format, "JPEG '", label, "': the scan at offset ", seg - 2,
                    " uses AC Huffman table ", ac, ", which no DHT before it defines (corrupt file)");
      }
      last_scan = seg - 2;
    }
    pos = seg + std::size_t(len);  // after SOS, the scan's data is scanned for markers like a gap
  }
  ESM_REQUIRE(last_scan == n, ErrorCode::Format, "JPEG '", label, "' is truncated: no EOI marker after the scan at offset ",
              last_scan);
}

// stb 2.27 accumulates the width, height and maxval of a PNM header in an
// int without an overflow check (undefined behaviour): parse the header the
// way stb does and refuse a number above INT_MAX first.
inline void check_pnm_header(const uint8_t* d, std::size_t n, const std::string& label) {
  if (n < 2 || d[0] != 'P' || (d[1] != '5' && d[1] != '6')) return;
  std::size_t i = 2;
  auto eof = [&] { return i >= n; };
  auto get8 = [&]() -> char { return i < n ? static_cast<char>(d[i++]) : '\0'; };
  auto space = [](char ch) { return ch == ' ' || ch == '\t' || ch == '\n' || ch == '\v' || ch == '\f' || ch == '\r'; };
  char c = get8();
  static const char* const fields[3] = {"width", "height", "maxval"};
  for (const char* field : fields) {
    for (;;) {  // whitespace and # comments
      while (!eof() && space(c)) c = get8();
      if (eof() || c != '#') break;
      while (!eof() && c != '\n' && c != '\r') c = get8();
    }
    int64_t v = 0;
    while (!eof() && c >= '0' && c <= '9') {
      v = v * 10 + (c - '0');
      ESM_REQUIRE(v <= 0x7fffffff, ErrorCode::Format, "PNM '", label, "': header field '", field,
                  "' is larger than 2^31-1 (corrupt file)");
      c = get8();
    }
  }
}

// stb 2.27 returns the samples of a 16-bit PNM (maxval > 255) byte-swapped
// on little-endian hosts and mis-sizes their channel conversion: refused.
inline void refuse_pnm16(const uint8_t* d, int len, const std::string& label) {
  if (len >= 2 && d[0] == 'P' && (d[1] == '5' || d[1] == '6') && stbi_is_16_bit_from_memory(d, len))
    fail(ErrorCode::Unsupported, "image '", label,
         "' is a 16-bit PNM (maxval above 255), which esm does not read; convert it to a 16-bit PNG");
}
}  // namespace detail

// Decodes an image held in memory (`label` names it in error messages) as
// 8-bit grey (1 channel) or RGB (3 channels); the pixel count is checked
// against `limits` before anything is decoded.
inline Image load_image_from_memory(const void* bytes, std::size_t size, const std::string& label = "<memory>",
                                    const ImageLimits& limits = {}) {
  const int len = detail::stb_len(bytes, size, label);
  const auto* data = static_cast<const stbi_uc*>(bytes);
  detail::check_png_crcs(data, size, label);
  detail::check_jpeg_markers(data, size, label);
  detail::check_pnm_header(data, size, label);
  int w = 0, h = 0, comp = 0;
  if (!stbi_info_from_memory(data, len, &w, &h, &comp))
    fail(ErrorCode::Format, "'", label, "' is not a readable image (", stbi_failure_reason(), ")");
  ESM_REQUIRE(w > 0 && h > 0, ErrorCode::Format, "image '", label, "' has no pixels");
  detail::refuse_pnm16(data, len, label);
  ESM_REQUIRE(static_cast<int64_t>(w) * h <= limits.max_pixels, ErrorCode::ResourceLimit, "image '", label, "' is ",
              w, "x", h, ", more than the limit of ", limits.max_pixels, " pixels");
  const int want = (comp == 1 || comp == 2) ? 1 : 3;  // grey(+alpha) -> grey; RGB(A)/palette -> RGB
  Image img;
  img.width = w;
  img.height = h;
  img.channels = want;
  const std::size_t n = static_cast<std::size_t>(w) * static_cast<std::size_t>(h) * static_cast<std::size_t>(want);
  img.pixels.resize(n);
  int w2 = 0, h2 = 0, c2 = 0;
  // The decoder's size must be the one checked above before a single pixel is copied.
  auto same_size = [&](void* p) {
    if (w2 == w && h2 == h) return;
    stbi_image_free(p);
    fail(ErrorCode::Format, "image '", label, "' changed size while decoding (", w, "x", h, " in the header, ", w2,
         "x", h2, " decoded)");
  };
  if (stbi_is_16_bit_from_memory(data, len)) {
    stbi_us* p = stbi_load_16_from_memory(data, len, &w2, &h2, &c2, want);
    if (!p) fail(ErrorCode::Format, "cannot decode image '", label, "' (", stbi_failure_reason(), ")");
    same_size(p);
    for (std::size_t i = 0; i < n; ++i) img.pixels[i] = static_cast<uint8_t>(p[i] >> 8);
    stbi_image_free(p);
  } else {
    stbi_uc* p = stbi_load_from_memory(data, len, &w2, &h2, &c2, want);
    if (!p) fail(ErrorCode::Format, "cannot decode image '", label, "' (", stbi_failure_reason(), ")");
    same_size(p);
    std::memcpy(img.pixels.data(), p, n);
    stbi_image_free(p);
  }
  return img;
}

// Loads an image file as 8-bit grey (1 channel) or RGB (3 channels).
inline Image load_image(const std::string& path, const ImageLimits& limits = {}) {
  auto buf = read_file(path, uint64_t(1) << 30);
  return load_image_from_memory(buf->data(), buf->size(), path, limits);
}

// Decodes a 16-bit grey PNG held in memory (e.g. KITTI disparity) as raw
// values; 8-bit images are returned with their 8-bit values.
inline std::vector<uint16_t> load_image16_from_memory(const void* bytes, std::size_t size, int& width, int& height,
                                                      const std::string& label = "<memory>",
                                                      const ImageLimits& limits = {}) {
  const int len = detail::stb_len(bytes, size, label);
  const auto* data = static_cast<const stbi_uc*>(bytes);
  detail::check_png_crcs(data, size, label);
  detail::check_jpeg_markers(data, size, label);
  detail::check_pnm_header(data, size, label);
  int w = 0, h = 0, comp = 0;
  if (!stbi_info_from_memory(data, len, &w, &h, &comp))
    fail(ErrorCode::Format, "'", label, "' is not a readable image (", stbi_failure_reason(), ")");
  ESM_REQUIRE(w > 0 && h > 0 && static_cast<int64_t>(w) * h <= limits.max_pixels, ErrorCode::ResourceLimit,
              "image '", label, "' has an unsupported size ", w, "x", h);
  detail::refuse_pnm16(data, len, label);
  // Decoded with the file's own channels (c2) and reduced to grey here:
  // stb 2.27 converts a 16-bit PNM to another channel count with its 8-bit
  // routine and returns a buffer half the size it promises.
  int w2 = 0, h2 = 0, c2 = 0;
  stbi_us* p = stbi_load_16_from_memory(data, len, &w2, &h2, &c2, 0);
  if (!p) fail(ErrorCode::Format, "cannot decode image '", label, "' (", stbi_failure_reason(), ")");
  if (w2 != w || h2 != h || c2 < 1 || c2 > 4) {
    stbi_image_free(p);
    fail(ErrorCode::Format, "image '", label, "' changed size while decoding");
  }
  const bool is16 = stbi_is_16_bit_from_memory(data, len) != 0;
  std::vector<uint16_t> out(static_cast<std::size_t>(w2) * static_cast<std::size_t>(h2));
  const std::size_t cs = static_cast<std::size_t>(c2);
  for (std::size_t i = 0; i < out.size(); ++i) {
    const stbi_us* px = p + i * cs;
    // 8-bit files come back as v * 257: their 8-bit values (>> 8) are returned
    const uint32_t r = is16 ? px[0] : px[0] >> 8u;
    uint32_t v = r;
    if (c2 >= 3) {  // stb's grey conversion: (77 r + 150 g + 29 b) >> 8
      const uint32_t g = is16 ? px[1] : px[1] >> 8u, b = is16 ? px[2] : px[2] >> 8u;
      v = (r * 77u + g * 150u + b * 29u) >> 8u;
    }
    out[i] = static_cast<uint16_t>(v);
  }
  stbi_image_free(p);
  width = w2;
  height = h2;
  return out;
}

// Reads a 16-bit grey PNG file (e.g. KITTI disparity) as raw values; 8-bit files are returned as is.
inline std::vector<uint16_t> load_image16(const std::string& path, int& width, int& height,
                                          const ImageLimits& limits = {}) {
  auto buf = read_file(path, uint64_t(1) << 30);
  return load_image16_from_memory(buf->data(), buf->size(), width, height, path, limits);
}

// Writes an 8-bit PNG (1, 3 or 4 channels), atomically.
inline void save_png(const std::string& path, const Image& img) {
  ESM_REQUIRE(!img.empty() && (img.channels == 1 || img.channels == 3 || img.channels == 4) &&
                  img.pixels.size() == static_cast<std::size_t>(img.width) * static_cast<std::size_t>(img.height) *
                                           static_cast<std::size_t>(img.channels),
              ErrorCode::InvalidArgument, "save_png: malformed image");
  int len = 0;
  unsigned char* png = stbi_write_png_to_mem(img.pixels.data(), img.width * img.channels, img.width, img.height,
                                             img.channels, &len);
  ESM_REQUIRE(png != nullptr, ErrorCode::Io, "cannot encode PNG for '", path, "'");
  try {
    write_file_atomic(path, [&](FILE* f) { write_bytes(f, png, static_cast<std::size_t>(len)); });
  } catch (...) {
    STBIW_FREE(png);
    throw;
  }
  STBIW_FREE(png);
}

namespace detail {
inline void put_be32(std::vector<uint8_t>& v, uint32_t x) {
  v.push_back(static_cast<uint8_t>(x >> 24));
  v.push_back(static_cast<uint8_t>(x >> 16));
  v.push_back(static_cast<uint8_t>(x >> 8));
  v.push_back(static_cast<uint8_t>(x));
}
inline void png_chunk(std::vector<uint8_t>& out, const char* type, const std::vector<uint8_t>& data) {
  put_be32(out, static_cast<uint32_t>(data.size()));
  const std::size_t start = out.size();
  out.insert(out.end(), type, type + 4);
  out.insert(out.end(), data.begin(), data.end());
  put_be32(out, crc32(out.data() + start, out.size() - start));
}
}  // namespace detail

// Writes a 16-bit greyscale PNG (values as given), atomically.
inline void save_png16(const std::string& path, int width, int height, const std::vector<uint16_t>& values) {
  ESM_REQUIRE(width > 0 && height > 0 &&
                  values.size() == static_cast<std::size_t>(width) * static_cast<std::size_t>(height),
              ErrorCode::InvalidArgument, "save_png16: ", values.size(), " values for ", width, "x", height);
  std::vector<uint8_t> raw;
  raw.reserve(static_cast<std::size_t>(height) * (static_cast<std::size_t>(width) * 2 + 1));
  for (int y = 0; y < height; ++y) {
    raw.push_back(0);  // filter: none
    for (int x = 0; x < width; ++x) {
      const uint16_t v = values[static_cast<std::size_t>(y) * static_cast<std::size_t>(width) + static_cast<std::size_t>(x)];
      raw.push_back(static_cast<uint8_t>(v >> 8));
      raw.push_back(static_cast<uint8_t>(v & 0xff));
    }
  }
  int zlen = 0;
  unsigned char* z = stbi_zlib_compress(raw.data(), static_cast<int>(raw.size()), &zlen, 6);
  ESM_REQUIRE(z != nullptr, ErrorCode::Io, "cannot compress PNG for '", path, "'");
  std::vector<uint8_t> idat(z, z + zlen);
  STBIW_FREE(z);
  std::vector<uint8_t> png = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1a, '\n'};
  std::vector<uint8_t> ihdr;
  detail::put_be32(ihdr, static_cast<uint32_t>(width));
  detail::put_be32(ihdr, static_cast<uint32_t>(height));
  ihdr.push_back(16);  // bit depth
  ihdr.push_back(0);   // colour type: grey
  ihdr.push_back(0);
  ihdr.push_back(0);
  ihdr.push_back(0);
  detail::png_chunk(png, "IHDR", ihdr);
  detail::png_chunk(png, "IDAT", idat);
  detail::png_chunk(png, "IEND", {});
  write_file_atomic(path, [&](FILE* f) { write_bytes(f, png.data(), png.size()); });
}
#endif  // ESM_HAVE_STB

// Writes a single-channel PFM ("Pf", scale -1 = little-endian, rows bottom to top), atomically.
// values: row-major, top row first.
inline void write_pfm(const std::string& path, int width, int height, const std::vector<float>& values) {
  ESM_REQUIRE(width > 0 && height > 0 &&
                  values.size() == static_cast<std::size_t>(width) * static_cast<std::size_t>(height),
              ErrorCode::InvalidArgument, "write_pfm: ", values.size(), " values for ", width, "x", height);
  write_file_atomic(path, [&](FILE* f) {
    const std::string header = "Pf\n" + std::to_string(width) + " " + std::to_string(height) + "\n-1\n";
    write_bytes(f, header.data(), header.size());
    std::vector<uint8_t> row(static_cast<std::size_t>(width) * 4);
    for (int y = height - 1; y >= 0; --y) {
      for (int x = 0; x < width; ++x) {
        const uint32_t b = float_bits(values[static_cast<std::size_t>(y) * static_cast<std::size_t>(width) +
                                             static_cast<std::size_t>(x)]);
        for (int k = 0; k < 4; ++k) row[static_cast<std::size_t>(x) * 4 + static_cast<std::size_t>(k)] =
            static_cast<uint8_t>(b >> (8 * k));
      }
      write_bytes(f, row.data(), row.size());
    }
  });
}

// Parses a single-channel PFM held in memory (either endianness; `label`
// names it in error messages); returns values top row first.
inline std::vector<float> read_pfm_from_memory(const void* bytes, std::size_t size, int& width, int& height,
                                               const std::string& label = "<memory>") {
  ESM_REQUIRE(bytes != nullptr || size == 0, ErrorCode::InvalidArgument, "PFM '", label, "': null data");
  const std::string& path = label;
  const char* p = static_cast<const char*>(bytes);
  const uint8_t* data = static_cast<const uint8_t*>(bytes);
  const std::size_t n = size;
  std::size_t pos = 0;
  auto token = [&]() {
    while (pos < n && (p[pos] == ' ' || p[pos] == '\n' || p[pos] == '\r' || p[pos] == '\t')) ++pos;
    std::string t;
    while (pos < n && !(p[pos] == ' ' || p[pos] == '\n' || p[pos] == '\r' || p[pos] == '\t') && t.size() < 32)
      t += p[pos++];
    return t;
  };
  const std::string magic = token();
  ESM_REQUIRE(magic == "Pf", ErrorCode::Format, "'", path, "' is not a single-channel PFM (magic '", magic, "')");
  const std::string ws = token(), hs = token(), ss = token();
  char* end = nullptr;
  const long w = std::strtol(ws.c_str(), &end, 10);
  ESM_REQUIRE(!ws.empty() && *end == 0 && w > 0 && w <= 1 << 20, ErrorCode::Format, "PFM '", path, "': bad width '", ws, "'");
  const long h = std::strtol(hs.c_str(), &end, 10);
  ESM_REQUIRE(!hs.empty() && *end == 0 && h > 0 && h <= 1 << 20, ErrorCode::Format, "PFM '", path, "': bad height '", hs, "'");
  const double scale = std::strtod(ss.c_str(), &end);
  ESM_REQUIRE(!ss.empty() && *end == 0 && scale != 0.0 && std::isfinite(scale), ErrorCode::Format, "PFM '", path, "': bad scale '", ss, "'");
  ESM_REQUIRE(pos < n, ErrorCode::Format, "PFM '", path, "' is truncated");
  ++pos;  // the single whitespace after the scale
  const std::size_t count = static_cast<std::size_t>(w) * static_cast<std::size_t>(h);
  ESM_REQUIRE(n - pos >= count * 4, ErrorCode::Format, "PFM '", path, "' is truncated: ", n - pos, " data bytes for ",
              w, "x", h);
  const bool little = scale < 0;
  std::vector<float> out(count);
  for (long y = 0; y < h; ++y) {
    const uint8_t* row = data + pos + static_cast<std::size_t>(h - 1 - y) * static_cast<std::size_t>(w) * 4;
    for (long x = 0; x < w; ++x) {
      const uint8_t* b = row + x * 4;
      const uint32_t u = little ? (uint32_t(b[0]) | uint32_t(b[1]) << 8 | uint32_t(b[2]) << 16 | uint32_t(b[3]) << 24)
                                : (uint32_t(b[3]) | uint32_t(b[2]) << 8 | uint32_t(b[1]) << 16 | uint32_t(b[0]) << 24);
      out[static_cast<std::size_t>(y) * static_cast<std::size_t>(w) + static_cast<std::size_t>(x)] = bits_float(u);
    }
  }
  width = static_cast<int>(w);
  height = static_cast<int>(h);
  return out;
}

// Reads a single-channel PFM file (either endianness); returns values top row first.
inline std::vector<float> read_pfm(const std::string& path, int& width, int& height) {
  auto buf = read_file(path, uint64_t(2) << 30);
  return read_pfm_from_memory(buf->data(), buf->size(), width, height, path);
}

}  // namespace io
}  // namespace esm
