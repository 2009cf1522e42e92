// esm io: CRC-32 (IEEE 802.3 / zlib polynomial 0xEDB88320), used by ESMW
// checksums and to verify the entries of PyTorch's zip checkpoints.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/io/crc32.h directly"
#endif

#include <array>
#include <cstddef>
#include <cstdint>

namespace esm {
namespace detail {
// Slicing-by-8 tables, built once.
inline const std::array<std::array<uint32_t, 256>, 8>& crc32_tables() {
  static const std::array<std::array<uint32_t, 256>, 8> tables = [] {
    std::array<std::array<uint32_t, 256>, 8> t{};
    for (uint32_t i = 0; i < 256; ++i) {
      uint32_t c = i;
      for (int k = 0; k < 8; ++k) c = (c & 1u) ? 0xEDB88320u ^ (c >> 1) : (c >> 1);
      t[0][i] = c;
    }
    for (uint32_t i = 0; i < 256; ++i)
      for (int s = 1; s < 8; ++s) t[s][i] = (t[s - 1][i] >> 8) ^ t[0][t[s - 1][i] & 0xffu];
    return t;
  }();
  return tables;
}
}  // namespace detail

// Continues a CRC-32: crc32_update(crc32_update(0, a), b) == crc32(a + b).
inline uint32_t crc32_update(uint32_t crc, const void* data, std::size_t n) {
  const auto& t = detail::crc32_tables();
  const uint8_t* p = static_cast<const uint8_t*>(data);
  uint32_t c = ~crc;
  while (n >= 8) {
    const uint32_t lo = c ^ (uint32_t(p[0]) | uint32_t(p[1]) << 8 | uint32_t(p[2]) << 16 | uint32_t(p[3]) << 24);
    const uint32_t hi = uint32_t(p[4]) | uint32_t(p[5]) << 8 | uint32_t(p[6]) << 16 | uint32_t(p[7]) << 24;
    c = t[7][lo & 0xffu] ^ t[6][(lo >> 8) & 0xffu] ^ t[5][(lo >> 16) & 0xffu] ^ t[4][lo >> 24] ^
        t[3][hi & 0xffu] ^ t[2][(hi >> 8) & 0xffu] ^ t[1][(hi >> 16) & 0xffu] ^ t[0][hi >> 24];
    p += 8;
    n -= 8;
  }
  while (n--) c = t[0][(c ^ *p++) & 0xffu] ^ (c >> 8);
  return ~c;
}

// CRC-32 of a byte range ("123456789" -> 0xCBF43926).
inline uint32_t crc32(const void* data, std::size_t n) { return crc32_update(0u, data, n); }

}  // namespace esm
