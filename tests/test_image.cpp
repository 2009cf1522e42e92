// Image loading (real pairs from ../shared and hostile files) and the disparity writers.
#include "support/golden.h"

#include <fstream>

using esm::Image;
namespace io = esm::io;

static void write_bytes_file(const std::string& path, const std::string& bytes) {
  std::ofstream f(path, std::ios::binary);
  f.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
}

static std::string slurp(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return std::string((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
}

TEST_CASE("loads real stereo images from shared data") {
  const std::string p = esm_test::shared_path("data/stereo/middlebury2003/cones_quarter/left.png");
  if (!esm_test::file_exists(p)) {
    MESSAGE("skipping: shared data not found at " << p);
    return;
  }
  Image img = io::load_image(p);
  CHECK(img.width == 450);
  CHECK(img.height == 375);
  CHECK(img.channels == 3);
  CHECK(img.pixels.size() == size_t(450) * 375 * 3);
}

TEST_CASE("16-bit KITTI ground truth reads as raw values") {
  const std::string p = esm_test::shared_path("data/stereo/kitti2015/000000_10/disp_occ_0.png");
  if (!esm_test::file_exists(p)) {
    MESSAGE("skipping: shared data not found");
    return;
  }
  int w = 0, h = 0;
  auto v = io::load_image16(p, w, h);
  CHECK(w == 1242);
  CHECK(h == 375);
  uint16_t mx = 0;
  for (auto x : v) mx = std::max(mx, x);
  CHECK(mx / 256.0 > 60.0);  // max disparity 64.1 px (SOURCES.md)
  CHECK(mx / 256.0 < 65.0);
}

TEST_CASE("png16 and pfm round trip") {
  const std::string png = esm_test::temp_path("rt16.png");
  std::vector<uint16_t> vals(7 * 5);
  for (size_t i = 0; i < vals.size(); ++i) vals[i] = static_cast<uint16_t>(i * 1871 % 65536);
  io::save_png16(png, 7, 5, vals);
  int w = 0, h = 0;
  auto back = io::load_image16(png, w, h);
  CHECK(w == 7);
  CHECK(h == 5);
  CHECK(back == vals);

  const std::string pfm = esm_test::temp_path("rt.pfm");
  std::vector<float> f(6 * 4);
  for (size_t i = 0; i < f.size(); ++i) f[i] = float(i) * 0.25f - 1.0f;
  f[3] = INFINITY;
  io::write_pfm(pfm, 6, 4, f);
  auto fb = io::read_pfm(pfm, w, h);
  CHECK(w == 6);
  CHECK(h == 4);
  CHECK(fb == f);
  // rows are stored bottom to top: the first stored value is the bottom-left pixel
  std::string bytes = slurp(pfm);
  float first;
  std::memcpy(&first, bytes.data() + bytes.find("-1\n") + 3, 4);
  CHECK(first == f[3 * 6]);
}

TEST_CASE("reads the Middlebury ground-truth PFM") {
  const std::string p = esm_test::shared_path("data/stereo/middlebury2014/Motorcycle_trainingQ/disp0GT.pfm");
  if (!esm_test::file_exists(p)) return;
  int w = 0, h = 0;
  auto v = io::read_pfm(p, w, h);
  CHECK(w == 741);
  CHECK(h == 497);
}

TEST_CASE("hostile image files get clear errors") {
  CHECK_THROWS_WITH_AS(io::load_image("/nonexistent/left.png"), doctest::Contains("cannot open"), esm::Error);
  const std::string empty = esm_test::temp_path("empty.png");
  write_bytes_file(empty, "");
  CHECK_THROWS_WITH_AS(io::load_image(empty), doctest::Contains("empty"), esm::Error);
  const std::string text = esm_test::temp_path("text.png");
  write_bytes_file(text, "this is not an image at all");
  CHECK_THROWS_WITH_AS(io::load_image(text), doctest::Contains("not a readable image"), esm::Error);
  CHECK_THROWS_AS(io::load_image(esm_test::temp_path("")), esm::Error);  // a directory

  // a valid PNG, then truncated at many lengths: never a crash
  const std::string good = esm_test::temp_path("good.png");
  Image img;
  img.width = 33;
  img.height = 17;
  img.channels = 3;
  img.pixels.resize(size_t(33) * 17 * 3);
  for (size_t i = 0; i < img.pixels.size(); ++i) img.pixels[i] = static_cast<uint8_t>(i * 37);
  io::save_png(good, img);
  CHECK(io::load_image(good).pixels == img.pixels);
  const std::string bytes = slurp(good);
  const std::string cut = esm_test::temp_path("cut.png");
  for (size_t len = 0; len < bytes.size(); len += 7) {
    write_bytes_file(cut, bytes.substr(0, len));
    CHECK_THROWS_AS(io::load_image(cut), esm::Error);
  }
  // a pixel limit is enforced before decoding
  io::ImageLimits lim;
  lim.max_pixels = 100;
  CHECK_THROWS_WITH_AS(io::load_image(good, lim), doctest::Contains("limit"), esm::Error);
}

TEST_CASE("grey, grey+alpha and RGBA images") {
  const std::string p = esm_test::temp_path("ga.png");
  Image ga;
  ga.width = 4;
  ga.height = 3;
  ga.channels = 4;
  ga.pixels.assign(4 * 3 * 4, 200);
  io::save_png(p, ga);
  Image back = io::load_image(p);
  CHECK(back.channels == 3);
  CHECK(back.pixels[0] == 200);
  Image g;
  g.width = 5;
  g.height = 2;
  g.channels = 1;
  g.pixels.assign(10, 17);
  io::save_png(p, g);
  back = io::load_image(p);
  CHECK(back.channels == 1);
  CHECK(back.pixels[9] == 17);
}

TEST_CASE("writers leave nothing behind when the folder is missing") {
  std::vector<float> f(4, 1.0f);
  CHECK_THROWS_WITH_AS(io::write_pfm("/nonexistent-dir/x.pfm", 2, 2, f), doctest::Contains("cannot write"), esm::Error);
  CHECK_THROWS_AS(io::write_pfm(esm_test::temp_path("bad.pfm"), 3, 2, f), esm::Error);
  CHECK_FALSE(esm_test::file_exists(esm_test::temp_path("bad.pfm")));
}
