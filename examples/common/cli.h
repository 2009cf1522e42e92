// Shared by esm's command-line tools: a strict flag parser (unknown flags,
// missing values and malformed numbers are errors, never ignored) and the
// one-line error reporting every tool uses.
#pragma once
#include <esm/esm.h>

#include <cstdio>
#include <cstdlib>
#include <map>
#include <set>
#include <string>
#include <vector>

namespace esm_cli {

class Args {
 public:
  // `flags`: flags that take a value; `switches`: flags without one.
  Args(int argc, char** argv, const std::set<std::string>& flags, const std::set<std::string>& switches) {
    for (int i = 1; i < argc; ++i) {
      const std::string a = argv[i];
      if (switches.count(a)) {
        set_[a] = "1";
      } else if (flags.count(a)) {
        ESM_REQUIRE(i + 1 < argc, esm::ErrorCode::InvalidArgument, "flag ", a, " needs a value");
        const std::string v = argv[++i];
        ESM_REQUIRE(!(v.size() > 2 && v.compare(0, 2, "--") == 0), esm::ErrorCode::InvalidArgument, "flag ", a,
                    " needs a value, got the flag ", v);
        set_[a] = v;
      } else {
        esm::fail(esm::ErrorCode::InvalidArgument, "unknown argument '", a, "' (see --help)");
      }
    }
  }
  bool has(const std::string& f) const { return set_.count(f) != 0; }
  std::string get(const std::string& f, const std::string& def = "") const {
    auto it = set_.find(f);
    return it == set_.end() ? def : it->second;
  }
  std::string require(const std::string& f) const {
    ESM_REQUIRE(has(f), esm::ErrorCode::InvalidArgument, "missing required flag ", f);
    return get(f);
  }
  double number(const std::string& f, double def) const {
    if (!has(f)) return def;
    const std::string v = get(f);
    char* end = nullptr;
    const double x = std::strtod(v.c_str(), &end);
    ESM_REQUIRE(!v.empty() && end && *end == 0 && std::isfinite(x), esm::ErrorCode::InvalidArgument, "flag ", f,
                " needs a number, got '", v, "'");
    return x;
  }
  int integer(const std::string& f, int def, int lo, int hi) const {
    const double x = number(f, def);
    ESM_REQUIRE(x == std::floor(x) && x >= lo && x <= hi, esm::ErrorCode::InvalidArgument, "flag ", f,
                " needs an integer in [", lo, ", ", hi, "], got '", get(f), "'");
    return static_cast<int>(x);
  }

 private:
  std::map<std::string, std::string> set_;
};

// Runs `body`, turning any exception into "<tool>: error: <message>" and exit code 1.
template <typename Body>
int run_tool(const char* tool, Body&& body) {
  try {
    return body();
  } catch (const esm::Error& e) {
    std::fprintf(stderr, "%s: error: %s\n", tool, e.what());
  } catch (const std::exception& e) {
    std::fprintf(stderr, "%s: error: %s\n", tool, e.what());
  }
  return 1;
}

}  // namespace esm_cli
