// esm io: stereo calibration files (what turns disparity into depth).
//
//   esm::StereoCalib c = esm::io::read_calib("calib.txt");
//   double z = c.depth(d);   // fx * baseline / (d + doffs), in c.unit; inf if invalid
//
// Formats, detected from the keys (one "key: values" or "key=value" per line):
// - Middlebury / MiddEval3 / ETH3D `calib.txt`:
//     cam0=[f 0 cx; 0 f cy; 0 0 1]   left camera (fy may differ from fx)
//     cam1=[f 0 cx1; 0 f cy; 0 0 1]  right camera (optional)
//     doffs=32.778                   cx1 - cx0 in px (taken from cam1 when absent, else 0)
//     baseline=193.001               in millimetres
//     width=741 height=497           optional: the image size it is for
//   unit "mm".
// - KITTI stereo 2012 / 2015 `calib/*.txt` (and `calib_cam_to_cam` style files):
//     P2: 12 numbers (3x4 row-major rectified projection of the left colour camera)
//     P3: 12 numbers (right colour camera)
//   or P_rect_02: / P_rect_03: (raw-data `calib_cam_to_cam.txt`; S_rect_02 gives the size).
//   fx = P2[0], fy = P2[5], cx = P2[2], cy = P2[6],
//   baseline = -(P3[3] - P2[3]) / fx in metres, doffs = P3[2] - P2[2] (0 for KITTI).
//   unit "m".
// Every problem throws esm::Error naming the file and, where there is one, the line.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/io/calib.h directly"
#endif

#include <cmath>
#include <cstdlib>
#include <limits>
#include <map>
#include <sstream>
#include <string>
#include <vector>

namespace esm {

// A rectified stereo pair's geometry, left camera as the reference view.
struct StereoCalib {
  double fx = 0, fy = 0;   // focal lengths, px
  double cx = 0, cy = 0;   // principal point of the left camera, px
  double baseline = 0;     // distance between the optical centres, in `unit`
  double doffs = 0;        // x-difference of the principal points, right - left, px
  std::string unit;        // unit of baseline and so of depth: "mm" (Middlebury), "m" (KITTI)
  std::string format;      // "middlebury", "kitti" (P2/P3) or "kitti-raw" (P_rect_02/P_rect_03)
  int width = 0, height = 0;  // image size the file is for, when it says so (else 0)

  // Depth of a pixel with disparity d (px): fx * baseline / (d + doffs) in `unit`;
  // +inf where d is not finite, d <= 0 or d + doffs <= 0 (no valid depth).
  double depth(double d) const {
    if (!std::isfinite(d) || d <= 0 || d + doffs <= 0) return std::numeric_limits<double>::infinity();
    return fx * baseline / (d + doffs);
  }
};

namespace io {
namespace detail {

inline std::string calib_trim(const std::string& s) {
  const auto a = s.find_first_not_of(" \t\r\n");
  if (a == std::string::npos) return "";
  const auto b = s.find_last_not_of(" \t\r\n");
  return s.substr(a, b - a + 1);
}

struct CalibLine {
  int line = 0;
  std::string value;
};

// Whitespace-separated numbers of `value` (brackets and ';' count as spaces).
inline std::vector<double> calib_numbers(const std::string& source, const CalibLine& l, const std::string& key) {
  std::string v = l.value;
  for (char& c : v)
    if (c == '[' || c == ']' || c == ';' || c == ',') c = ' ';
  std::istringstream in(v);
  std::vector<double> out;
  std::string tok;
  while (in >> tok) {
    char* end = nullptr;
    const double x = std::strtod(tok.c_str(), &end);
    ESM_REQUIRE(end && *end == 0 && std::isfinite(x), ErrorCode::Format, "calibration '", source, "' line ", l.line,
                ": ", key, " has '", tok, "', not a number");
    out.push_back(x);
  }
  return out;
}

}  // namespace detail

// Parses calibration text (see the file comment); `source` names it in errors.
inline StereoCalib parse_calib(const std::string& text, const std::string& source = "<text>") {
  std::map<std::string, detail::CalibLine> kv;
  std::istringstream in(text);
  std::string raw;
  int n = 0;
  while (std::getline(in, raw)) {
    ++n;
    const std::string line = detail::calib_trim(raw);
    if (line.empty() || line[0] == '#') continue;
    const auto sep = line.find_first_of(":=");
    if (sep == std::string::npos) continue;  // not a key line: ignored, as the formats' readers do
    const std::string key = detail::calib_trim(line.substr(0, sep));
    if (key.empty()) continue;
    ESM_REQUIRE(!kv.count(key), ErrorCode::Format, "calibration '", source, "' line ", n, ": '", key,
                "' is given twice (first on line ", kv[key].line, ")");
    kv[key] = detail::CalibLine{n, detail::calib_trim(line.substr(sep + 1))};
  }
  auto has = [&](const char* k) { return kv.count(k) != 0; };
  auto numbers = [&](const std::string& k, std::size_t want) {
    const detail::CalibLine& l = kv.at(k);
    std::vector<double> v = detail::calib_numbers(source, l, k);
    ESM_REQUIRE(v.size() == want, ErrorCode::Format, "calibration '", source, "' line ", l.line, ": ", k, " has ",
                v.size(), " numbers, expected ", want);
    return v;
  };
  StereoCalib c;
  const bool raw_kitti = has("P_rect_02") || has("P_rect_03");
  const bool kitti = has("P2") || has("P3");
  if (raw_kitti || kitti) {
    const std::string k2 = raw_kitti ? "P_rect_02" : "P2", k3 = raw_kitti ? "P_rect_03" : "P3";
    ESM_REQUIRE(has(k2.c_str()) && has(k3.c_str()), ErrorCode::Format, "calibration '", source, "' (KITTI) has ",
                has(k2.c_str()) ? k2 : k3, " but no ", has(k2.c_str()) ? k3 : k2,
                ": both rectified projections of the colour pair are needed");
    const std::vector<double> p2 = numbers(k2, 12), p3 = numbers(k3, 12);
    c.format = raw_kitti ? "kitti-raw" : "kitti";
    c.unit = "m";
    c.fx = p2[0];
    c.fy = p2[5];
    c.cx = p2[2];
    c.cy = p2[6];
    ESM_REQUIRE(c.fx > 0 && c.fy > 0, ErrorCode::Format, "calibration '", source, "' line ", kv.at(k2).line, ": ", k2,
                " has focal lengths ", c.fx, ", ", c.fy, "; they must be positive");
    c.baseline = -(p3[3] - p2[3]) / c.fx;
    c.doffs = p3[2] - p2[2];
    ESM_REQUIRE(c.baseline > 0, ErrorCode::Format, "calibration '", source, "': baseline -(", k3, "[3] - ", k2,
                "[3]) / fx = ", c.baseline, " m is not positive (is ", k3, " the right camera?)");
    if (raw_kitti && has("S_rect_02")) {
      const std::vector<double> s = numbers("S_rect_02", 2);
      c.width = static_cast<int>(s[0]);
      c.height = static_cast<int>(s[1]);
    }
    return c;
  }
  if (has("cam0")) {
    ESM_REQUIRE(has("baseline"), ErrorCode::Format, "calibration '", source,
                "' (Middlebury) has cam0 but no baseline= line");
    const std::vector<double> m = numbers("cam0", 9);
    const int l0 = kv.at("cam0").line;
    ESM_REQUIRE(m[3] == 0 && m[6] == 0 && m[7] == 0 && m[8] == 1, ErrorCode::Format, "calibration '", source,
                "' line ", l0, ": cam0 must be [f 0 cx; 0 f cy; 0 0 1]");
    c.format = "middlebury";
    c.unit = "mm";
    c.fx = m[0];
    c.fy = m[4];
    c.cx = m[2];
    c.cy = m[5];
    ESM_REQUIRE(c.fx > 0 && c.fy > 0, ErrorCode::Format, "calibration '", source, "' line ", l0,
                ": cam0 has focal lengths ", c.fx, ", ", c.fy, "; they must be positive");
    c.baseline = numbers("baseline", 1)[0];
    ESM_REQUIRE(c.baseline > 0, ErrorCode::Format, "calibration '", source, "' line ", kv.at("baseline").line,
                ": baseline ", c.baseline, " must be positive");
    if (has("doffs")) {
      c.doffs = numbers("doffs", 1)[0];
    } else if (has("cam1")) {
      c.doffs = numbers("cam1", 9)[2] - c.cx;
    }
    for (const char* k : {"width", "height"}) {
      if (!has(k)) continue;
      const double v = numbers(k, 1)[0];
      ESM_REQUIRE(v >= 1 && v <= (1 << 20) && v == std::floor(v), ErrorCode::Format, "calibration '", source,
                  "' line ", kv.at(k).line, ": ", k, " ", v, " is not a positive integer");
      (k[0] == 'w' ? c.width : c.height) = static_cast<int>(v);
    }
    return c;
  }
  fail(ErrorCode::Format, "calibration '", source,
       "' is not a recognised format: expected Middlebury (cam0=[f 0 cx; 0 f cy; 0 0 1], doffs=, baseline=) or "
       "KITTI (P2: and P3:, or P_rect_02: and P_rect_03:)");
}

// Reads and parses a calibration file (see the file comment).
inline StereoCalib read_calib(const std::string& path) {
  auto buf = read_file(path, uint64_t(1) << 20);
  const std::string text(reinterpret_cast<const char*>(buf->data()), buf->size());
  ESM_REQUIRE(text.find('\0') == std::string::npos, ErrorCode::Format, "calibration '", path,
              "' is not a text file");
  return parse_calib(text, path);
}

}  // namespace io
}  // namespace esm
