// esm-convert: a PyTorch ESMStereo checkpoint (.ckpt / .pth, as the
// reference training scripts save it) to an ESMW weight file.
//
//   esm-convert IN.ckpt OUT.esmw [--fp16] [--max-disp N]
//
// The variant (S/M/L) and cost volume (gwc/nc) are inferred from the keys;
// the optimizer state is skipped; missing tensors and wrong shapes are
// errors that name them; tensors the variant does not use are listed. The
// output is written atomically (a temporary file renamed into place).
#include <esm/esm.h>

#include "common/cli.h"

#include <cstdio>

int main(int argc, char** argv) {
  return esm_cli::run_tool("esm-convert", [&]() -> int {
    std::vector<std::string> pos;
    bool fp16 = false;
    int max_disp = 192;
    for (int i = 1; i < argc; ++i) {
      const std::string a = argv[i];
      if (a == "--help" || a == "-h") {
        std::printf("usage: esm-convert IN.ckpt OUT.esmw [--fp16] [--max-disp N]\n");
        return 0;
      } else if (a == "--version") {
        std::printf("esm-convert %s (ESMW format %u)\n", ESM_VERSION_STRING, esm::esmw::kVersion);
        return 0;
      } else if (a == "--fp16") {
        fp16 = true;
      } else if (a == "--max-disp") {
        ESM_REQUIRE(i + 1 < argc, esm::ErrorCode::InvalidArgument, "flag --max-disp needs a value");
        char* end = nullptr;
        const long v = std::strtol(argv[++i], &end, 10);
        ESM_REQUIRE(end && *end == 0 && v > 0 && v <= 4096, esm::ErrorCode::InvalidArgument,
                    "--max-disp needs an integer in 1..4096, got '", argv[i], "'");
        max_disp = static_cast<int>(v);
      } else if (a.size() > 1 && a[0] == '-') {
        esm::fail(esm::ErrorCode::InvalidArgument, "unknown flag '", a, "' (see --help)");
      } else {
        pos.push_back(a);
      }
    }
    ESM_REQUIRE(pos.size() == 2, esm::ErrorCode::InvalidArgument,
                "expected IN.ckpt and OUT.esmw (usage: esm-convert IN.ckpt OUT.esmw [--fp16])");
    const esm::ConvertedWeights cw = esm::convert_checkpoint_file(pos[0], max_disp);
    esm::save_esmw(pos[1], cw.config, cw.tensors, fp16 ? esm::DType::F16 : esm::DType::F32);
    std::printf("esm-convert: %s -> %s\n", pos[0].c_str(), pos[1].c_str());
    std::printf("  model: ESMStereo %s, max disparity %d (inferred from the keys)\n", cw.config.name().c_str(),
                cw.config.max_disp);
    std::printf("  tensors: %zu written as %s%s\n", cw.tensors.size(), fp16 ? "float16" : "float32",
                cw.had_module_prefix ? " ('module.' prefix stripped)" : "");
    if (cw.epoch) std::printf("  epoch: %lld\n", static_cast<long long>(*cw.epoch));
    if (cw.had_optimizer) std::printf("  optimizer state: skipped\n");
    if (!cw.unexpected.empty()) {
      std::printf("  unexpected tensors (not used by %s, skipped): %zu\n", cw.config.name().c_str(),
                  cw.unexpected.size());
      for (const auto& n : cw.unexpected) std::printf("    %s\n", n.c_str());
    }
    return 0;
  });
}
