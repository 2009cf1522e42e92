// esm: error handling.
//
// The one error mechanism of esm: every failure caused by user-controlled
// input (files, shapes, parameters, images) throws esm::Error, a
// std::runtime_error with a machine-readable code and a one-line message
// that names the offending field, tensor or file. The library never calls
// abort(), exit() or assert() on user input. Internal invariants that cannot
// be reached from user input are checked with ESM_CHECK, which also throws
// (code Internal) rather than aborting.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/core/error.h directly"
#endif

#include <sstream>
#include <stdexcept>
#include <string>
#include <utility>

namespace esm {

enum class ErrorCode {
  InvalidArgument,  // bad parameter or shape passed to an op or the API
  ShapeMismatch,    // tensors whose shapes do not fit together
  Io,               // a file could not be opened, read or written
  Format,           // a file's bytes do not follow its format
  Checksum,         // a stored checksum does not match
  Unsupported,      // valid input that esm does not handle (e.g. a pickle opcode)
  ResourceLimit,    // an allocation would exceed a configured limit
  Internal,         // a broken invariant inside esm (a bug: please report)
};

inline const char* error_code_name(ErrorCode c) {
  switch (c) {
    case ErrorCode::InvalidArgument: return "invalid argument";
    case ErrorCode::ShapeMismatch: return "shape mismatch";
    case ErrorCode::Io: return "I/O error";
    case ErrorCode::Format: return "format error";
    case ErrorCode::Checksum: return "checksum error";
    case ErrorCode::Unsupported: return "unsupported";
    case ErrorCode::ResourceLimit: return "resource limit";
    case ErrorCode::Internal: return "internal error";
  }
  return "error";
}

class Error : public std::runtime_error {
 public:
  Error(ErrorCode code, const std::string& message)
      : std::runtime_error(message), code_(code) {}
  ErrorCode code() const noexcept { return code_; }

 private:
  ErrorCode code_;
};

namespace detail {
inline void format_into(std::ostringstream&) {}
template <typename T, typename... Rest>
inline void format_into(std::ostringstream& os, const T& v, const Rest&... rest) {
  os << v;
  format_into(os, rest...);
}
}  // namespace detail

// Concatenates its arguments with operator<< into one string.
template <typename... Args>
inline std::string str_cat(const Args&... args) {
  std::ostringstream os;
  detail::format_into(os, args...);
  return os.str();
}

// Throws esm::Error(code, message built from args).
template <typename... Args>
[[noreturn]] inline void fail(ErrorCode code, const Args&... args) {
  throw Error(code, str_cat(args...));
}

}  // namespace esm

// Checks a condition that depends on user input; throws with the given code.
#define ESM_REQUIRE(cond, code, ...)                 \
  do {                                               \
    if (!(cond)) ::esm::fail((code), __VA_ARGS__);   \
  } while (0)

// Checks an internal invariant; throws ErrorCode::Internal, never aborts.
#define ESM_CHECK(cond)                                                       \
  do {                                                                        \
    if (!(cond))                                                              \
      ::esm::fail(::esm::ErrorCode::Internal, "internal check failed: " #cond, \
                  " at ", __FILE__, ":", __LINE__);                           \
  } while (0)
