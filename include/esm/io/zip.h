// esm io: a read-only zip reader over a buffer in memory.
//
// Enough of the zip format (APPNOTE 6.3) to read PyTorch's torch.save
// archives: end-of-central-directory search (also behind a comment), ZIP64
// end record + locator and ZIP64 extra fields (torch always writes the
// ZIP64 end records), central directory, local headers. Only STORED entries
// are handed out (torch never compresses); a compressed entry is refused by
// name. Every offset and size read from the file is bounds-checked against
// the buffer without overflowing, and every entry's CRC-32 is verified
// before its bytes are returned. Entries come back as views into the buffer
// (no copies); they stay valid as long as the ZipReader or the buffer lives.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/io/zip.h directly"
#endif

#include <cstddef>
#include <cstdint>
#include <cstring>
#include <memory>
#include <string>
#include <unordered_map>
#include <utility>
#include <vector>

namespace esm {
namespace io {

// A read-only view of bytes owned elsewhere.
struct ByteView {
  const uint8_t* data = nullptr;
  std::size_t size = 0;
  std::string str() const { return std::string(reinterpret_cast<const char*>(data), size); }
};

// One central-directory record.
struct ZipEntry {
  std::string name;
  uint16_t method = 0;        // 0 = stored, 8 = deflate, ...
  uint16_t flags = 0;         // general purpose bit flag
  uint32_t crc32 = 0;         // as stored in the central directory
  uint64_t compressed_size = 0;
  uint64_t uncompressed_size = 0;
  uint64_t local_header_offset = 0;
};

namespace detail {
inline uint16_t zip_u16(const uint8_t* p) { return static_cast<uint16_t>(p[0] | (p[1] << 8)); }
inline uint32_t zip_u32(const uint8_t* p) {
  return uint32_t(p[0]) | (uint32_t(p[1]) << 8) | (uint32_t(p[2]) << 16) | (uint32_t(p[3]) << 24);
}
inline uint64_t zip_u64(const uint8_t* p) { return uint64_t(zip_u32(p)) | (uint64_t(zip_u32(p + 4)) << 32); }
// [off, off + len) lies inside [0, size): checked without overflow.
inline bool zip_fits(uint64_t off, uint64_t len, uint64_t size) { return off <= size && len <= size - off; }
}  // namespace detail

class ZipReader {
 public:
  // Upper bound on the number of entries accepted (a torch checkpoint has one per storage).
  static constexpr uint64_t kMaxEntries = 1u << 20;

  // Reads the archive held by `buffer` (kept alive by the reader). `label`
  // names the archive in error messages (usually its path).
  explicit ZipReader(std::shared_ptr<Buffer> buffer, std::string label = "<memory>")
      : keep_(std::move(buffer)), label_(std::move(label)) {
    ESM_REQUIRE(keep_ != nullptr, ErrorCode::InvalidArgument, "ZipReader: null buffer");
    data_ = keep_->data();
    size_ = keep_->size();
    parse();
  }
  // Reads an archive in memory owned by the caller (must outlive the reader and its views).
  ZipReader(const void* data, std::size_t size, std::string label = "<memory>")
      : data_(static_cast<const uint8_t*>(data)), size_(size), label_(std::move(label)) {
    ESM_REQUIRE(data_ != nullptr || size_ == 0, ErrorCode::InvalidArgument, "ZipReader: null data");
    parse();
  }

  const std::string& label() const { return label_; }
  // Entries in central-directory order.
  const std::vector<ZipEntry>& entries() const { return entries_; }
  // The entry named `name` (exact, case-sensitive), or nullptr.
  const ZipEntry* find(const std::string& name) const {
    auto it = index_.find(name);
    return it == index_.end() ? nullptr : &entries_[it->second];
  }
  bool contains(const std::string& name) const { return find(name) != nullptr; }

  // The bytes of entry `name`, CRC-checked. Throws Format if there is no such entry.
  ByteView read(const std::string& name) const {
    const ZipEntry* e = find(name);
    ESM_REQUIRE(e != nullptr, ErrorCode::Format, "zip '", label_, "': no entry '", name, "'");
    return read(*e);
  }

  // The bytes of `e` (an entry of this reader), after checking its method,
  // its local header and its CRC-32.
  ByteView read(const ZipEntry& e) const {
    ByteView v = locate(e);
    const uint32_t got = esm::crc32(v.data, v.size);
    ESM_REQUIRE(got == e.crc32, ErrorCode::Checksum, "zip '", label_, "': CRC-32 mismatch in entry '", e.name,
                "' (stored 0x", hex32(e.crc32), ", computed 0x", hex32(got), ")");
    return v;
  }

  // The bytes of `e` without CRC verification (method and bounds still checked).
  ByteView read_unverified(const ZipEntry& e) const { return locate(e); }

 private:
  static std::string hex32(uint32_t v) {
    static const char* digits = "0123456789abcdef";
    std::string s(8, '0');
    for (int i = 7; i >= 0; --i, v >>= 4) s[static_cast<std::size_t>(i)] = digits[v & 0xfu];
    return s;
  }

  [[noreturn]] void bad(const std::string& what) const {
    fail(ErrorCode::Format, "zip '", label_, "': ", what);
  }

  void parse() {
    using namespace detail;
    // End of central directory: 22 bytes + a comment of up to 65535 bytes.
    ESM_REQUIRE(size_ >= 22, ErrorCode::Format, "'", label_, "' is not a zip archive (", size_,
                " bytes; no end of central directory record; truncated?)");
    const uint64_t lowest = size_ - 22 > 65535 ? size_ - 22 - 65535 : 0;
    uint64_t eocd = UINT64_MAX;
    for (uint64_t pos = size_ - 22 + 1; pos-- > lowest;) {
      const uint8_t* p = data_ + pos;
      if (zip_u32(p) == 0x06054b50u && pos + 22 + zip_u16(p + 20) == size_) {
        eocd = pos;
        break;
      }
    }
    ESM_REQUIRE(eocd != UINT64_MAX, ErrorCode::Format, "'", label_,
                "' is not a zip archive (no end of central directory record found; truncated?)");
    const uint8_t* e = data_ + eocd;
    const uint16_t disk = zip_u16(e + 4), cd_disk = zip_u16(e + 6);
    uint64_t n_disk = zip_u16(e + 8), n_total = zip_u16(e + 10);
    uint64_t cd_size = zip_u32(e + 12), cd_off = zip_u32(e + 16);
    uint64_t cd_limit = eocd;  // the central directory must end before this

    // ZIP64 end of central directory locator: the 20 bytes right before the EOCD.
    if (eocd >= 20 && zip_u32(data_ + eocd - 20) == 0x07064b50u) {
      const uint8_t* loc = data_ + eocd - 20;
      const uint64_t z64 = zip_u64(loc + 8);
      if (zip_u32(loc + 4) != 0 || zip_u32(loc + 16) > 1) bad("multi-disk archives are not supported");
      if (!zip_fits(z64, 56, eocd - 20)) bad("ZIP64 end of central directory record out of range");
      const uint8_t* z = data_ + z64;
      if (zip_u32(z) != 0x06064b50u) bad("bad ZIP64 end of central directory signature");
      const uint64_t rec = zip_u64(z + 4);  // size of the rest of the record
      if (rec < 44 || !zip_fits(z64 + 12, rec, eocd - 20)) bad("ZIP64 end of central directory record truncated");
      if (zip_u32(z + 16) != 0 || zip_u32(z + 20) != 0) bad("multi-disk archives are not supported");
      n_disk = zip_u64(z + 24);
      n_total = zip_u64(z + 32);
      cd_size = zip_u64(z + 40);
      cd_off = zip_u64(z + 48);
      cd_limit = z64;
    } else {
      if (disk != 0 || cd_disk != 0) bad("multi-disk archives are not supported");
      if (n_total == 0xffffu || cd_size == 0xffffffffu || cd_off == 0xffffffffu)
        bad("ZIP64 sizes announced but no ZIP64 end of central directory locator");
    }
    if (n_disk != n_total) bad("multi-disk archives are not supported");
    if (n_total > kMaxEntries) fail(ErrorCode::ResourceLimit, "zip '", label_, "': ", n_total,
                                     " entries, more than the limit of ", kMaxEntries);
    if (!zip_fits(cd_off, cd_size, cd_limit))
      bad(str_cat("central directory (offset ", cd_off, ", ", cd_size, " bytes) out of range (truncated?)"));
    if (n_total > cd_size / 46) bad(str_cat(n_total, " entries cannot fit a central directory of ", cd_size, " bytes"));

    entries_.reserve(static_cast<std::size_t>(n_total));
    uint64_t pos = cd_off;
    const uint64_t cd_end = cd_off + cd_size;
    for (uint64_t i = 0; i < n_total; ++i) {
      if (!zip_fits(pos, 46, cd_end)) bad(str_cat("central directory entry ", i, " truncated"));
      const uint8_t* c = data_ + pos;
      if (zip_u32(c) != 0x02014b50u) bad(str_cat("bad central directory signature in entry ", i));
      ZipEntry z;
      z.flags = zip_u16(c + 8);
      z.method = zip_u16(c + 10);
      z.crc32 = zip_u32(c + 16);
      z.compressed_size = zip_u32(c + 20);
      z.uncompressed_size = zip_u32(c + 24);
      const uint64_t nlen = zip_u16(c + 28), xlen = zip_u16(c + 30), clen = zip_u16(c + 32);
      const uint16_t disk_start = zip_u16(c + 34);
      z.local_header_offset = zip_u32(c + 42);
      if (!zip_fits(pos + 46, nlen + xlen + clen, cd_end)) bad(str_cat("central directory entry ", i, " truncated"));
      z.name.assign(reinterpret_cast<const char*>(c + 46), static_cast<std::size_t>(nlen));
      parse_zip64_extra(c + 46 + nlen, xlen, z);
      if (disk_start != 0 && disk_start != 0xffffu) bad("multi-disk archives are not supported");  // 0xffff: in ZIP64 extra
      if (!index_.emplace(z.name, entries_.size()).second) bad(str_cat("duplicate entry name '", z.name, "'"));
      entries_.push_back(std::move(z));
      pos += 46 + nlen + xlen + clen;
    }
  }

  // Replaces the 0xffffffff placeholders of `z` by the 64-bit values of the
  // ZIP64 extended information extra field (id 0x0001).
  void parse_zip64_extra(const uint8_t* x, uint64_t xlen, ZipEntry& z) const {
    using namespace detail;
    const bool need_u = z.uncompressed_size == 0xffffffffu, need_c = z.compressed_size == 0xffffffffu,
               need_o = z.local_header_offset == 0xffffffffu;
    bool found = false;
    uint64_t off = 0;
    while (off + 4 <= xlen) {
      const uint16_t id = zip_u16(x + off), len = zip_u16(x + off + 2);
      if (len > xlen - off - 4) bad(str_cat("extra field of entry '", z.name, "' truncated"));
      if (id == 0x0001 && !found) {
        found = true;
        const uint8_t* f = x + off + 4;
        uint64_t k = 0;
        auto take = [&](uint64_t& v) {
          if (k + 8 > len) bad(str_cat("ZIP64 extra field of entry '", z.name, "' too short"));
          v = zip_u64(f + k);
          k += 8;
        };
        if (need_u) take(z.uncompressed_size);
        if (need_c) take(z.compressed_size);
        if (need_o) take(z.local_header_offset);
      }
      off += 4 + uint64_t(len);
    }
    if ((need_u || need_c || need_o) && !found)
      bad(str_cat("entry '", z.name, "' announces ZIP64 sizes but has no ZIP64 extra field"));
  }

  ByteView locate(const ZipEntry& e) const {
    using namespace detail;
    ESM_REQUIRE(e.method == 0, ErrorCode::Unsupported, "zip '", label_, "': compressed entry '", e.name,
                "' (method ", e.method, ") not supported (torch.save writes stored entries only)");
    ESM_REQUIRE((e.flags & 0x0001u) == 0, ErrorCode::Unsupported, "zip '", label_, "': encrypted entry '", e.name,
                "' not supported");
    if (e.compressed_size != e.uncompressed_size)
      bad(str_cat("stored entry '", e.name, "' has compressed size ", e.compressed_size, " != size ",
                  e.uncompressed_size));
    const uint64_t lh = e.local_header_offset;
    if (!zip_fits(lh, 30, size_)) bad(str_cat("local header of entry '", e.name, "' out of range (truncated?)"));
    const uint8_t* p = data_ + lh;
    if (zip_u32(p) != 0x04034b50u) bad(str_cat("bad local header signature for entry '", e.name, "'"));
    const uint64_t nlen = zip_u16(p + 26), xlen = zip_u16(p + 28);
    if (!zip_fits(lh + 30, nlen + xlen, size_))
      bad(str_cat("local header of entry '", e.name, "' truncated"));
    if (nlen != e.name.size() || std::memcmp(p + 30, e.name.data(), e.name.size()) != 0)
      bad(str_cat("local header name differs from central directory name '", e.name, "'"));
    if (zip_u16(p + 8) != e.method)
      bad(str_cat("local header method differs from central directory for entry '", e.name, "'"));
    const uint64_t data = lh + 30 + nlen + xlen;
    if (!zip_fits(data, e.uncompressed_size, size_))
      bad(str_cat("data of entry '", e.name, "' (", e.uncompressed_size, " bytes at offset ", data,
                  ") out of range (truncated?)"));
    ByteView v;
    v.data = data_ + data;
    v.size = static_cast<std::size_t>(e.uncompressed_size);
    return v;
  }

  std::shared_ptr<Buffer> keep_;
  const uint8_t* data_ = nullptr;
  uint64_t size_ = 0;
  std::string label_;
  std::vector<ZipEntry> entries_;
  std::unordered_map<std::string, std::size_t> index_;
};

}  // namespace io
}  // namespace esm
