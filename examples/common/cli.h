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

#if defined(__unix__) || defined(__APPLE__)
#include <unistd.h>
#endif

namespace esm_cli {

// OpenMP's default wait policy spins idle threads for a while after every
// parallel region; on shared or oversubscribed cores that costs 2-10x (the
// spinning threads steal the cores the working ones need). libgomp reads
// OMP_WAIT_POLICY once, at program load, so setting it from main is too
// late: when it is unset, this sets OMP_WAIT_POLICY=PASSIVE and re-executes
// the program once (execv of /proc/self/exe with the same arguments). The
// marker ESM_REEXECED guards against loops; if the exec fails (no /proc,
// not Linux) the program simply goes on with the default policy. An
// explicitly set OMP_WAIT_POLICY (e.g. ACTIVE on dedicated cores) is kept.
// Call it first thing in main.
inline void ensure_passive_omp_wait(char** argv) {
#if defined(__linux__)
  if (std::getenv("OMP_WAIT_POLICY") != nullptr || std::getenv("ESM_REEXECED") != nullptr) return;
  if (setenv("OMP_WAIT_POLICY", "PASSIVE", 1) != 0) return;
  if (setenv("ESM_REEXECED", "1", 1) != 0) return;
  std::fflush(nullptr);
  execv("/proc/self/exe", argv);
  // exec failed: go on as before (the policy stays libgomp's default).
  unsetenv("OMP_WAIT_POLICY");
  unsetenv("ESM_REEXECED");
#else
  (void)argv;
#endif
}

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
