// The smallest complete esm program: load a model, infer the disparity of a
// rectified stereo pair, turn it into depth and write it.
//
//   esm-consumer LEFT RIGHT CALIB DEPTH.pfm [WEIGHTS]
//
// CALIB: a Middlebury calib.txt or a KITTI calibration file. WEIGHTS: an
// .esmw or the authors' .ckpt; without it the deterministic synthetic
// S-gwc weights are used (a smoke test: the depth is not meaningful).
#include <esm/esm.h>

#include <cstdio>
#include <vector>

int main(int argc, char** argv) {
  if (argc != 5 && argc != 6) {
    std::fprintf(stderr, "usage: esm-consumer LEFT RIGHT CALIB DEPTH.pfm [WEIGHTS]\n");
    return 2;
  }
  try {
    esm::Model model = argc == 6 ? esm::Model::load(argv[5])
                                 : esm::Model::synthetic(esm::model_config_from_name("S-gwc"));
    const esm::Image left = esm::io::load_image(argv[1]);
    const esm::Image right = esm::io::load_image(argv[2]);
    const esm::StereoCalib calib = esm::io::read_calib(argv[3]);

    const esm::Disparity disp = model.infer(left, right);  // px, left view, input resolution

    std::vector<float> depth(disp.values.size());
    for (std::size_t i = 0; i < depth.size(); ++i)
      depth[i] = static_cast<float>(calib.depth(disp.values[i]));  // calib.unit; inf = no depth
    esm::io::write_pfm(argv[4], disp.width, disp.height, depth);
    std::printf("%s: %dx%d, ESMStereo %s, depth in %s\n", argv[4], disp.width, disp.height,
                model.config().name().c_str(), calib.unit.c_str());
    return 0;
  } catch (const esm::Error& e) {
    std::fprintf(stderr, "esm-consumer: %s\n", e.what());
    return 1;
  }
}
