// esm io: reading whole files with a size limit, and atomic writes
// (temporary file in the same folder, then rename; nothing half-written
// is left behind on failure).
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/io/file.h directly"
#endif

#include <cerrno>
#include <cstdio>
#include <cstring>
#include <memory>
#include <string>
#include <vector>

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

namespace esm {
namespace io {

// Default upper bound for files esm reads into memory (weights, checkpoints, images).
constexpr uint64_t kDefaultMaxFileBytes = uint64_t(4) << 30;

// Reads the whole file into a 64-byte aligned buffer. Throws Io when it
// cannot be opened or read, ResourceLimit when it is larger than max_bytes.
inline std::shared_ptr<Buffer> read_file(const std::string& path, uint64_t max_bytes = kDefaultMaxFileBytes) {
  FILE* f = std::fopen(path.c_str(), "rb");
  ESM_REQUIRE(f != nullptr, ErrorCode::Io, "cannot open '", path, "': ", std::strerror(errno));
  struct Closer {
    FILE* f;
    ~Closer() { std::fclose(f); }
  } closer{f};
  struct stat st {};
  ESM_REQUIRE(fstat(fileno(f), &st) == 0, ErrorCode::Io, "cannot stat '", path, "': ", std::strerror(errno));
  ESM_REQUIRE(S_ISREG(st.st_mode), ErrorCode::Io, "'", path, "' is not a regular file");
  const uint64_t size = static_cast<uint64_t>(st.st_size);
  ESM_REQUIRE(size <= max_bytes, ErrorCode::ResourceLimit, "'", path, "' has ", size, " bytes, more than the limit of ",
              max_bytes);
  auto buf = Buffer::allocate(static_cast<std::size_t>(size));
  if (size > 0) {
    const std::size_t got = std::fread(buf->data(), 1, static_cast<std::size_t>(size), f);
    ESM_REQUIRE(got == size, ErrorCode::Io, "short read of '", path, "': ", got, " of ", size, " bytes");
  }
  return buf;
}

// Writes a file atomically: `write(FILE*)` fills a temporary file next to
// `path`, which is flushed and renamed over `path` only when everything
// succeeded. On any failure the temporary file is removed and Io is thrown.
template <typename WriteFn>
inline void write_file_atomic(const std::string& path, WriteFn&& write) {
  const std::string tmp = path + ".tmp-" + std::to_string(static_cast<long>(::getpid()));
  FILE* f = std::fopen(tmp.c_str(), "wb");
  ESM_REQUIRE(f != nullptr, ErrorCode::Io, "cannot write '", path, "': ", std::strerror(errno));
  bool ok = false;
  try {
    write(f);
    ok = std::fflush(f) == 0 && !std::ferror(f);
    ok = (std::fclose(f) == 0) && ok;
    f = nullptr;
  } catch (...) {
    if (f) std::fclose(f);
    std::remove(tmp.c_str());
    throw;
  }
  if (!ok) {
    std::remove(tmp.c_str());
    fail(ErrorCode::Io, "cannot write '", path, "': write failed (disk full?)");
  }
  if (std::rename(tmp.c_str(), path.c_str()) != 0) {
    const int e = errno;
    std::remove(tmp.c_str());
    fail(ErrorCode::Io, "cannot write '", path, "': ", std::strerror(e));
  }
}

// fwrite that throws on a short write.
inline void write_bytes(FILE* f, const void* data, std::size_t n) {
  if (n == 0) return;
  ESM_REQUIRE(std::fwrite(data, 1, n, f) == n, ErrorCode::Io, "short write (", n, " bytes): ", std::strerror(errno));
}

}  // namespace io
}  // namespace esm
