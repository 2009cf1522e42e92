// esm: a small wall-clock profiler for forward passes.
//
//   esm::Profiler prof;
//   model.set_profiler(&prof);        // or RunContext::profiler in model code
//   model.infer(left, right);
//   std::fputs(prof.table().c_str(), stdout);
//
// Two kinds of entries, each keyed by name and accumulated over calls:
//   stages  the four parts of the paper's runtime breakdown (kStage* below),
//           timed by EsmStereoNet::forward;
//   layers  every ConvLayer::forward (checkpoint name of the conv), with its
//           multiply-accumulate count and the stage it ran in.
// Entries keep the order in which they were first seen. Timing is
// std::chrono::steady_clock around the synchronous CPU call; a GPU backend
// must synchronise before a scope ends for its numbers to mean anything.
//
// A Profiler is not thread-safe: use one per thread (like a Model). With
// no profiler set (the default) the model pays one pointer test per layer.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/core/profile.h directly"
#endif

#include <algorithm>
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <map>
#include <string>
#include <vector>

namespace esm {

// Stage names of the paper's runtime breakdown (Table "Runtime breakdown of ESMStereo components").
constexpr const char* kStageFeatures = "feature extraction";   // backbone, FeatUp, stems, matching heads (S: attention)
constexpr const char* kStageCostVolume = "cost volume";        // gwc / norm-correlation volume, built in chunks into its stem conv, + agg conv
constexpr const char* kStageAggregation = "aggregation";       // 3D hourglass, disparity regression
constexpr const char* kStageEsm = "ESM (refinement/upsampling)";  // ESM steps (S: conv_f2/conv_f0), final scale

class Profiler {
 public:
  struct Entry {
    std::string name;
    std::string stage;  // layers: the stage that was open at the first call ("" if none)
    double ms = 0;      // total over all calls
    int64_t calls = 0;
    int64_t macs = 0;   // total over all calls (0 for stages)
  };

  // Adds one call of a stage / a layer.
  void add_stage(const std::string& name, double ms) { add(stages_, stage_index_, name, "", ms, 0); }
  void add_layer(const std::string& name, double ms, int64_t macs) {
    add(layers_, layer_index_, name, current_stage_, ms, macs);
  }

  const std::vector<Entry>& stages() const { return stages_; }
  const std::vector<Entry>& layers() const { return layers_; }
  // The entry named `name`, or nullptr.
  const Entry* stage(const std::string& name) const { return find(stages_, stage_index_, name); }
  const Entry* layer(const std::string& name) const { return find(layers_, layer_index_, name); }

  // Number of forward passes recorded (set by the caller; used to print per-run times).
  int runs() const { return runs_; }
  void add_run() { ++runs_; }

  void reset() {
    stages_.clear();
    layers_.clear();
    stage_index_.clear();
    layer_index_.clear();
    current_stage_.clear();
    runs_ = 0;
  }

  // Times a scope; a null profiler makes it a no-op. `is_stage` scopes also
  // mark the stage that layers timed inside them belong to.
  class Scope {
   public:
    Scope(Profiler* p, const std::string& name, bool is_stage, int64_t macs = 0)
        : p_(p), is_stage_(is_stage), macs_(macs) {
      if (p_) start(name);
    }
    // For the stage constants: without a profiler no string is made (nothing allocated).
    Scope(Profiler* p, const char* name, bool is_stage, int64_t macs = 0) : p_(p), is_stage_(is_stage), macs_(macs) {
      if (p_) start(name);
    }
    ~Scope() { stop(); }
    // Ends the scope early (later calls and the destructor do nothing).
    void stop() {
      if (!p_) return;
      const double ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0_).count();
      if (is_stage_) {
        p_->current_stage_ = saved_stage_;
        p_->add_stage(name_, ms);
      } else {
        p_->add_layer(name_, ms, macs_);
      }
      p_ = nullptr;
    }
    Scope(const Scope&) = delete;
    Scope& operator=(const Scope&) = delete;

   private:
    void start(const std::string& name) {
      name_ = name;
      if (is_stage_) {
        saved_stage_ = p_->current_stage_;
        p_->current_stage_ = name_;
      }
      t0_ = std::chrono::steady_clock::now();
    }

    Profiler* p_;
    bool is_stage_;
    int64_t macs_;
    std::string name_, saved_stage_;
    std::chrono::steady_clock::time_point t0_;
  };

  // A human-readable table: the stages (with the share of the total and of
  // convolution time inside them), then every layer in execution order.
  // Times are per forward pass when runs() > 0, else totals. `total_ms`
  // (per run, optional) adds a row for the time outside the four stages.
  std::string table(double total_ms = 0, bool with_layers = true) const {
    const double div = runs_ > 0 ? double(runs_) : 1.0;
    double stage_sum = 0;
    for (const Entry& e : stages_) stage_sum += e.ms / div;
    const double total = total_ms > 0 ? total_ms : stage_sum;
    std::string out;
    char line[512];
    std::snprintf(line, sizeof line, "%-32s %10s %7s %10s %10s\n", "stage", "ms", "%", "conv ms", "GMAC");
    out += line;
    for (const Entry& e : stages_) {
      double conv_ms = 0, macs = 0;
      for (const Entry& l : layers_)
        if (l.stage == e.name) conv_ms += l.ms / div, macs += double(l.macs) / div;
      std::snprintf(line, sizeof line, "%-32s %10.3f %7.1f %10.3f %10.3f\n", e.name.c_str(), e.ms / div,
                    total > 0 ? 100.0 * e.ms / div / total : 0.0, conv_ms, macs * 1e-9);
      out += line;
    }
    if (total_ms > 0) {
      const double other = std::max(0.0, total_ms - stage_sum);
      std::snprintf(line, sizeof line, "%-32s %10.3f %7.1f\n", "other (normalise, pad, crop)", other,
                    100.0 * other / total_ms);
      out += line;
    }
    std::snprintf(line, sizeof line, "%-32s %10.3f %7.1f\n", "total", total, total > 0 ? 100.0 : 0.0);
    out += line;
    if (!with_layers || layers_.empty()) return out;
    std::snprintf(line, sizeof line, "\n%-4s %-44s %-28s %6s %10s %10s %8s\n", "#", "layer", "stage", "calls",
                  "ms", "MMAC", "GMAC/s");
    out += line;
    int i = 0;
    for (const Entry& l : layers_) {
      const double ms = l.ms / div, mmac = double(l.macs) / div * 1e-6;
      std::snprintf(line, sizeof line, "%-4d %-44s %-28s %6lld %10.3f %10.3f %8.2f\n", ++i, l.name.c_str(),
                    l.stage.c_str(), static_cast<long long>(l.calls), ms, mmac, ms > 0 ? mmac / ms : 0.0);
      out += line;
    }
    return out;
  }

 private:
  static void add(std::vector<Entry>& v, std::map<std::string, std::size_t>& index, const std::string& name,
                  const std::string& stage, double ms, int64_t macs) {
    auto it = index.find(name);
    if (it == index.end()) {
      it = index.emplace(name, v.size()).first;
      Entry e;
      e.name = name;
      e.stage = stage;
      v.push_back(e);
    }
    Entry& e = v[it->second];
    e.ms += ms;
    e.calls += 1;
    e.macs += macs;
  }
  static const Entry* find(const std::vector<Entry>& v, const std::map<std::string, std::size_t>& index,
                           const std::string& name) {
    auto it = index.find(name);
    return it == index.end() ? nullptr : &v[it->second];
  }

  std::vector<Entry> stages_, layers_;
  std::map<std::string, std::size_t> stage_index_, layer_index_;
  std::string current_stage_;
  int runs_ = 0;
};

}  // namespace esm
