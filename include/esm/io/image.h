// esm io: images in and disparity maps out.
//
// - load_image: PNG / JPEG / BMP / TGA / PNM through stb_image (compiled
//   static into each translation unit, so it never clashes with a user's
//   own stb). 8-bit RGB, grey, grey+alpha, RGBA and paletted images are
//   all returned as 8-bit RGB or grey; 16-bit images are reduced to 8 bits
//   (value >> 8). The pixel count is checked against a limit BEFORE
//   anything is decoded.
// - save_png (8-bit), save_png16 (16-bit grey, the KITTI disparity
//   convention), write_pfm / read_pfm (single-channel float, little-endian,
//   rows bottom to top). Every writer is atomic: a temporary file renamed
//   into place, nothing partial left on failure.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/io/image.h directly"
#endif

#include <cmath>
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
// Loads an image file as 8-bit grey (1 channel) or RGB (3 channels).
inline Image load_image(const std::string& path, const ImageLimits& limits = {}) {
  auto buf = read_file(path, uint64_t(1) << 30);
  ESM_REQUIRE(buf->size() > 0, ErrorCode::Format, "image '", path, "' is empty");
  ESM_REQUIRE(buf->size() <= static_cast<std::size_t>(0x7fffffff), ErrorCode::ResourceLimit, "image '", path,
              "' is larger than 2 GiB");
  const auto* data = reinterpret_cast<const stbi_uc*>(buf->data());
  const int len = static_cast<int>(buf->size());
  int w = 0, h = 0, comp = 0;
  if (!stbi_info_from_memory(data, len, &w, &h, &comp))
    fail(ErrorCode::Format, "'", path, "' is not a readable image (", stbi_failure_reason(), ")");
  ESM_REQUIRE(w > 0 && h > 0, ErrorCode::Format, "image '", path, "' has no pixels");
  ESM_REQUIRE(static_cast<int64_t>(w) * h <= limits.max_pixels, ErrorCode::ResourceLimit, "image '", path, "' is ",
              w, "x", h, ", more than the limit of ", limits.max_pixels, " pixels");
  const int want = (comp == 1 || comp == 2) ? 1 : 3;  // grey(+alpha) -> grey; RGB(A)/palette -> RGB
  Image img;
  img.width = w;
  img.height = h;
  img.channels = want;
  const std::size_t n = static_cast<std::size_t>(w) * static_cast<std::size_t>(h) * static_cast<std::size_t>(want);
  img.pixels.resize(n);
  int w2 = 0, h2 = 0, c2 = 0;
  if (stbi_is_16_bit_from_memory(data, len)) {
    stbi_us* p = stbi_load_16_from_memory(data, len, &w2, &h2, &c2, want);
    if (!p) fail(ErrorCode::Format, "cannot decode image '", path, "' (", stbi_failure_reason(), ")");
    for (std::size_t i = 0; i < n; ++i) img.pixels[i] = static_cast<uint8_t>(p[i] >> 8);
    stbi_image_free(p);
  } else {
    stbi_uc* p = stbi_load_from_memory(data, len, &w2, &h2, &c2, want);
    if (!p) fail(ErrorCode::Format, "cannot decode image '", path, "' (", stbi_failure_reason(), ")");
    std::memcpy(img.pixels.data(), p, n);
    stbi_image_free(p);
  }
  ESM_REQUIRE(w2 == w && h2 == h, ErrorCode::Format, "image '", path, "' changed size while decoding");
  return img;
}

// Reads a 16-bit grey PNG (e.g. KITTI disparity) as raw values; 8-bit files are returned as is.
inline std::vector<uint16_t> load_image16(const std::string& path, int& width, int& height,
                                          const ImageLimits& limits = {}) {
  auto buf = read_file(path, uint64_t(1) << 30);
  const auto* data = reinterpret_cast<const stbi_uc*>(buf->data());
  ESM_REQUIRE(buf->size() > 0 && buf->size() <= static_cast<std::size_t>(0x7fffffff), ErrorCode::Format, "image '",
              path, "' is empty or too large");
  const int len = static_cast<int>(buf->size());
  int w = 0, h = 0, comp = 0;
  if (!stbi_info_from_memory(data, len, &w, &h, &comp))
    fail(ErrorCode::Format, "'", path, "' is not a readable image (", stbi_failure_reason(), ")");
  ESM_REQUIRE(w > 0 && h > 0 && static_cast<int64_t>(w) * h <= limits.max_pixels, ErrorCode::ResourceLimit,
              "image '", path, "' has an unsupported size ", w, "x", h);
  int w2 = 0, h2 = 0, c2 = 0;
  stbi_us* p = stbi_load_16_from_memory(data, len, &w2, &h2, &c2, 1);
  if (!p) fail(ErrorCode::Format, "cannot decode image '", path, "' (", stbi_failure_reason(), ")");
  const bool is16 = stbi_is_16_bit_from_memory(data, len) != 0;
  std::vector<uint16_t> out(static_cast<std::size_t>(w2) * static_cast<std::size_t>(h2));
  for (std::size_t i = 0; i < out.size(); ++i) out[i] = is16 ? p[i] : static_cast<uint16_t>(p[i] >> 8);
  stbi_image_free(p);
  width = w2;
  height = h2;
  return out;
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

// Reads a single-channel PFM (either endianness); returns values top row first.
inline std::vector<float> read_pfm(const std::string& path, int& width, int& height) {
  auto buf = read_file(path, uint64_t(2) << 30);
  const char* p = reinterpret_cast<const char*>(buf->data());
  const std::size_t n = buf->size();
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
  ESM_REQUIRE(!ss.empty() && *end == 0 && scale != 0.0, ErrorCode::Format, "PFM '", path, "': bad scale '", ss, "'");
  ESM_REQUIRE(pos < n, ErrorCode::Format, "PFM '", path, "' is truncated");
  ++pos;  // the single whitespace after the scale
  const std::size_t count = static_cast<std::size_t>(w) * static_cast<std::size_t>(h);
  ESM_REQUIRE(n - pos >= count * 4, ErrorCode::Format, "PFM '", path, "' is truncated: ", n - pos, " data bytes for ",
              w, "x", h);
  const bool little = scale < 0;
  std::vector<float> out(count);
  for (long y = 0; y < h; ++y) {
    const uint8_t* row = buf->data() + pos + static_cast<std::size_t>(h - 1 - y) * static_cast<std::size_t>(w) * 4;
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

}  // namespace io
}  // namespace esm
