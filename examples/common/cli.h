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

// How long idle OpenMP threads spin before they sleep. An inference runs
// some 450 parallel regions and 280 barriers (S-gwc); with sleeping threads
// (OMP_WAIT_POLICY=PASSIVE) every one of them first wakes a thread, tens of
// microseconds each on a VM, and S-gwc at 384x1248 on 2 threads took
// 189-203 ms instead of 156 ms (bench/RESULTS.md, 2026-12-14). libgomp's own
// default spins up to ~3 ms and ACTIVE spins without end: on shared or
// oversubscribed cores those made an inference 2-10x slower. So the tools
// bound the spin: when none of OMP_WAIT_POLICY, GOMP_SPINCOUNT and
// KMP_BLOCKTIME is set, this sets GOMP_SPINCOUNT=kToolSpinCount (libgomp:
// a few tens to a few hundred microseconds, by the CPU's `pause` latency)
// and KMP_BLOCKTIME=0 (LLVM's libomp: sleep at once; it has no finer
// setting) and re-executes the program once, since both runtimes read them
// only at program load (execv of /proc/self/exe with the same arguments).
// The marker ESM_REEXECED guards against loops; if the exec fails (no
// /proc, not Linux) the program goes on with the runtime's default. Any of
// the three set by the user is kept: OMP_WAIT_POLICY=PASSIVE on a machine
// shared with other busy programs, ACTIVE on dedicated cores.
// Call it first thing in main.
constexpr const char* kToolSpinCount = "5000";

inline void ensure_bounded_omp_wait(char** argv) {
#if defined(__linux__)
  for (const char* v : {"OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME", "ESM_REEXECED"})
    if (std::getenv(v) != nullptr) return;
  const bool set = setenv("GOMP_SPINCOUNT", kToolSpinCount, 1) == 0 && setenv("KMP_BLOCKTIME", "0", 1) == 0 &&
                   setenv("ESM_REEXECED", "1", 1) == 0;
  if (set) {
    std::fflush(nullptr);
    execv("/proc/self/exe", argv);
  }
  // setenv or exec failed: go on as before (the runtime's default policy).
  unsetenv("GOMP_SPINCOUNT");
  unsetenv("KMP_BLOCKTIME");
  unsetenv("ESM_REEXECED");
#else
  (void)argv;
#endif
}

// The OpenMP idle-wait settings this process runs with, for the tools'
// headers: "OMP_WAIT_POLICY=(unset) GOMP_SPINCOUNT=5000 KMP_BLOCKTIME=0".
inline std::string omp_wait_summary() {
  std::string out;
  for (const char* v : {"OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME"}) {
    const char* e = std::getenv(v);
    if (!out.empty()) out += ' ';
    out += std::string(v) + "=" + (e ? e : "(unset)");
  }
  return out;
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
