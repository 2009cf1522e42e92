// Fast convolution paths (esm/ops/simd/*) and the dispatcher (esm/ops/dispatch.h):
// every fast path against the reference path (the specification) over the
// ESMStereo layer shapes and their edges, the SIMD activation epilogue, the
// SGEMM, path forcing and reporting, thread-count determinism, and the
// PyTorch conv goldens through the fast paths.
//
// Tolerance (fast vs reference): element passes when
//   |fast - ref| <= 1e-5 + 1e-5 * |ref|.
// Inputs are uniform in [-1, 1] and weights scaled by 1/sqrt(fan-in), so
// outputs are O(1). The reference accumulates in double and rounds once; the
// fast paths accumulate in float32 with FMAs (error ~ sqrt(K) * 6e-8 of the
// accumulated magnitude: measured max |error| over this file 2.1e-6, at
// K = 864 / 1248) and use SIMD activations (GELU within 4.8e-7 absolute of
// the scalar one), so the tolerance leaves ~5x room.
// A wrong tap, padding, stride phase, group or epilogue moves values by 1e-2
// or more.
#include "support/golden.h"
#include "support/random.h"

#include <cmath>
#include <cstring>
#include <limits>
#include <string>
#include <thread>
#include <vector>

using esm::Activation;
using esm::Shape;
using esm::Tensor;
namespace ops = esm::ops;
using ops::ConvOp;
using ops::ConvPath;
using ops::PathPolicy;

namespace {

constexpr double kFastRtol = 1e-5, kFastAtol = 1e-5;

using esm_test::random_tensor;  // deterministic uniform values in [-scale, scale)

const Activation kActs[] = {Activation::None, Activation::ReLU, Activation::ReLU6,
                            Activation::GELU, Activation::SiLU, Activation::Sigmoid};

// One conv case of any kind. Spatial vectors are (h, w) or (d, h, w).
struct Case {
  std::string name;
  ConvOp op = ConvOp::Conv2d;
  int64_t n = 1, cin = 8, cout = 8;
  std::vector<int64_t> in, k;
  std::vector<int> stride, pad, dil, opad;
  int groups = 1;
  Activation act = Activation::None;
  bool bias = true;
  ConvPath expect = ConvPath::None;  // None: don't check which fast path ran
  bool winograd = true;              // false: the Winograd path switched off (ScopedWinograd)
};

bool is3d(ConvOp op) { return op == ConvOp::Conv3d || op == ConvOp::ConvTranspose3d; }
bool transposed(ConvOp op) { return op == ConvOp::ConvTranspose2d || op == ConvOp::ConvTranspose3d; }

int at(const std::vector<int>& v, std::size_t i, int dflt) { return i < v.size() ? v[i] : dflt; }

ops::Conv2dParams p2(const Case& c) {
  ops::Conv2dParams p;
  p.stride_h = at(c.stride, 0, 1), p.stride_w = at(c.stride, 1, 1);
  p.pad_h = at(c.pad, 0, 0), p.pad_w = at(c.pad, 1, 0);
  p.dilation_h = at(c.dil, 0, 1), p.dilation_w = at(c.dil, 1, 1);
  p.groups = c.groups, p.act = c.act;
  return p;
}
ops::ConvTranspose2dParams pt2(const Case& c) {
  ops::ConvTranspose2dParams p;
  p.stride_h = at(c.stride, 0, 1), p.stride_w = at(c.stride, 1, 1);
  p.pad_h = at(c.pad, 0, 0), p.pad_w = at(c.pad, 1, 0);
  p.output_pad_h = at(c.opad, 0, 0), p.output_pad_w = at(c.opad, 1, 0);
  p.dilation_h = at(c.dil, 0, 1), p.dilation_w = at(c.dil, 1, 1);
  p.groups = c.groups, p.act = c.act;
  return p;
}
ops::Conv3dParams p3(const Case& c) {
  ops::Conv3dParams p;
  p.stride_d = at(c.stride, 0, 1), p.stride_h = at(c.stride, 1, 1), p.stride_w = at(c.stride, 2, 1);
  p.pad_d = at(c.pad, 0, 0), p.pad_h = at(c.pad, 1, 0), p.pad_w = at(c.pad, 2, 0);
  p.dilation_d = at(c.dil, 0, 1), p.dilation_h = at(c.dil, 1, 1), p.dilation_w = at(c.dil, 2, 1);
  p.groups = c.groups, p.act = c.act;
  return p;
}
ops::ConvTranspose3dParams pt3(const Case& c) {
  ops::ConvTranspose3dParams p;
  p.stride_d = at(c.stride, 0, 1), p.stride_h = at(c.stride, 1, 1), p.stride_w = at(c.stride, 2, 1);
  p.pad_d = at(c.pad, 0, 0), p.pad_h = at(c.pad, 1, 0), p.pad_w = at(c.pad, 2, 0);
  p.output_pad_d = at(c.opad, 0, 0), p.output_pad_h = at(c.opad, 1, 0), p.output_pad_w = at(c.opad, 2, 0);
  p.dilation_d = at(c.dil, 0, 1), p.dilation_h = at(c.dil, 1, 1), p.dilation_w = at(c.dil, 2, 1);
  p.groups = c.groups, p.act = c.act;
  return p;
}

Shape x_shape(const Case& c) {
  if (is3d(c.op)) return Shape{c.n, c.cin, c.in[0], c.in[1], c.in[2]};
  return Shape{c.n, c.cin, c.in[0], c.in[1]};
}
Shape w_shape(const Case& c) {
  const int64_t a = transposed(c.op) ? c.cin : c.cout;
  const int64_t b = transposed(c.op) ? c.cout / c.groups : c.cin / c.groups;
  if (is3d(c.op)) return Shape{a, b, c.k[0], c.k[1], c.k[2]};
  return Shape{a, b, c.k[0], c.k[1]};
}
int64_t fan_in(const Case& c) {
  int64_t kk = 1;
  for (int64_t v : c.k) kk *= v;
  return (transposed(c.op) ? c.cin / c.groups : c.cin / c.groups) * kk;
}

Shape out_shape(const Case& c) {
  switch (c.op) {
    case ConvOp::Conv2d: return ops::conv2d_output_shape(x_shape(c), w_shape(c), p2(c));
    case ConvOp::ConvTranspose2d: return ops::conv_transpose2d_output_shape(x_shape(c), w_shape(c), pt2(c));
    case ConvOp::Conv3d: return ops::conv3d_output_shape(x_shape(c), w_shape(c), p3(c));
    case ConvOp::ConvTranspose3d: return ops::conv_transpose3d_output_shape(x_shape(c), w_shape(c), pt3(c));
  }
  return Shape{};
}

// The engine's geometry of a forward conv case (2-d: depth 1), as the dispatcher builds it.
esm::ops::detail::ConvGeom geom_of(const Case& c) {
  const Shape s = out_shape(c);
  esm::ops::detail::ConvGeom g;
  const bool d3 = is3d(c.op);
  g.n = c.n, g.cin = c.cin, g.cout = c.cout, g.groups = c.groups;
  for (int d = 0; d < 3; ++d) {
    const int i = d3 ? d : d - 1;
    if (i < 0) continue;
    g.in[d] = c.in[std::size_t(i)];
    g.out[d] = s[2 + i];
    g.k[d] = c.k[std::size_t(i)];
    g.stride[d] = at(c.stride, std::size_t(i), 1);
    g.pad[d] = at(c.pad, std::size_t(i), 0);
    g.dil[d] = at(c.dil, std::size_t(i), 1);
  }
  return g;
}

void run_ref(const Case& c, const Tensor& x, const Tensor& w, const Tensor* b, Tensor& y) {
  switch (c.op) {
    case ConvOp::Conv2d: ops::conv2d_ref(x, w, b, y, p2(c)); break;
    case ConvOp::ConvTranspose2d: ops::conv_transpose2d_ref(x, w, b, y, pt2(c)); break;
    case ConvOp::Conv3d: ops::conv3d_ref(x, w, b, y, p3(c)); break;
    case ConvOp::ConvTranspose3d: ops::conv_transpose3d_ref(x, w, b, y, pt3(c)); break;
  }
}
void run_dispatch(const Case& c, const Tensor& x, const Tensor& w, const Tensor* b, Tensor& y) {
  switch (c.op) {
    case ConvOp::Conv2d: ops::conv2d(x, w, b, y, p2(c)); break;
    case ConvOp::ConvTranspose2d: ops::conv_transpose2d(x, w, b, y, pt2(c)); break;
    case ConvOp::Conv3d: ops::conv3d(x, w, b, y, p3(c)); break;
    case ConvOp::ConvTranspose3d: ops::conv_transpose3d(x, w, b, y, pt3(c)); break;
  }
}

bool identical(const Tensor& a, const Tensor& b) {
  if (a.shape() != b.shape()) return false;
  return a.numel() == 0 || std::memcmp(a.data<float>(), b.data<float>(), size_t(a.numel()) * sizeof(float)) == 0;
}

struct Inputs {
  Tensor x, w, b;
};
Inputs make_inputs(const Case& c, uint64_t seed) {
  Inputs in;
  in.x = random_tensor(x_shape(c), seed);
  in.w = random_tensor(w_shape(c), seed + 1, 1.0f / std::sqrt(float(std::max<int64_t>(1, fan_in(c)))));
  if (c.bias) in.b = random_tensor(Shape{c.cout}, seed + 2, 0.5f);
  return in;
}

// Fast path (forced, guarded output) against the reference path.
void check_fast_case(const Case& c, uint64_t seed = 7) {
  CAPTURE(c.name);
  const Inputs in = make_inputs(c, seed);
  const Tensor* bp = c.bias ? &in.b : nullptr;
  const Shape s = out_shape(c);
  Tensor want = Tensor::zeros(s);
  run_ref(c, in.x, in.w, bp, want);
  esm_test::Guarded y(s);
  // Poison the output: the fast path must write every element.
  for (int64_t i = 0; i < y.t.numel(); ++i) y.t.data<float>()[i] = std::nanf("");
  {
    ops::ScopedPathPolicy force(PathPolicy::ForceFast);
    ops::ScopedWinograd wino(c.winograd);
    run_dispatch(c, in.x, in.w, bp, y.t);
  }
  const ConvPath ran = ops::last_conv_path(c.op);
  CHECK(ran != ConvPath::Reference);
  CHECK(ran != ConvPath::None);
  if (c.expect != ConvPath::None) CHECK(ops::conv_path_name(ran) == std::string(ops::conv_path_name(c.expect)));
  CHECK(y.intact());
  const std::string what = c.name + " [" + ops::conv_path_name(ran) + ", " + esm::activation_name(c.act) + "]";
  ESM_CHECK_CLOSE(y.t, want, kFastRtol, kFastAtol, what);
}

Case c2(const std::string& name, int64_t n, int64_t cin, int64_t cout, int64_t h, int64_t w, int64_t kh, int64_t kw,
        std::vector<int> stride, std::vector<int> pad, int groups = 1, Activation act = Activation::None,
        bool bias = true, std::vector<int> dil = {}) {
  Case c;
  c.name = name, c.op = ConvOp::Conv2d, c.n = n, c.cin = cin, c.cout = cout, c.in = {h, w}, c.k = {kh, kw};
  c.stride = stride, c.pad = pad, c.groups = groups, c.act = act, c.bias = bias, c.dil = dil;
  return c;
}
Case ct2(const std::string& name, int64_t n, int64_t cin, int64_t cout, int64_t h, int64_t w, int64_t k,
         std::vector<int> stride, std::vector<int> pad, int groups = 1, Activation act = Activation::None,
         bool bias = true, std::vector<int> opad = {}, std::vector<int> dil = {}) {
  Case c;
  c.name = name, c.op = ConvOp::ConvTranspose2d, c.n = n, c.cin = cin, c.cout = cout, c.in = {h, w}, c.k = {k, k};
  c.stride = stride, c.pad = pad, c.groups = groups, c.act = act, c.bias = bias, c.opad = opad, c.dil = dil;
  c.expect = ConvPath::TransposedPhase;
  return c;
}
Case c3(const std::string& name, int64_t n, int64_t cin, int64_t cout, std::vector<int64_t> in, int64_t k,
        std::vector<int> stride, std::vector<int> pad, int groups = 1, Activation act = Activation::None,
        bool bias = true, std::vector<int> dil = {}) {
  Case c;
  c.name = name, c.op = ConvOp::Conv3d, c.n = n, c.cin = cin, c.cout = cout, c.in = in, c.k = {k, k, k};
  c.stride = stride, c.pad = pad, c.groups = groups, c.act = act, c.bias = bias, c.dil = dil;
  return c;
}
Case ct3(const std::string& name, int64_t n, int64_t cin, int64_t cout, std::vector<int64_t> in, int64_t k,
         std::vector<int> stride, std::vector<int> pad, int groups = 1, Activation act = Activation::None,
         bool bias = true, std::vector<int> opad = {}, std::vector<int> dil = {}) {
  Case c;
  c.name = name, c.op = ConvOp::ConvTranspose3d, c.n = n, c.cin = cin, c.cout = cout, c.in = in, c.k = {k, k, k};
  c.stride = stride, c.pad = pad, c.groups = groups, c.act = act, c.bias = bias, c.opad = opad, c.dil = dil;
  c.expect = ConvPath::TransposedPhase;
  return c;
}
Case expect(Case c, ConvPath p) {
  c.expect = p;
  return c;
}
// The same case with the Winograd path switched off: a 3x3 stride-1 conv
// that Auto runs as Winograd reaches the implicit GEMM this way.
Case no_winograd(Case c) {
  c.winograd = false;
  return c;
}

}  // namespace

TEST_CASE("fast conv2d: dense and grouped convs match the reference") {
  const ConvPath G = ConvPath::Gemm, P = ConvPath::Pointwise, WG = ConvPath::Winograd;
  const Activation A0 = Activation::None, GE = Activation::GELU, SI = Activation::SiLU, R6 = Activation::ReLU6;
  const std::vector<Case> cases = {
      // 3x3 stride 1 pad 1: the bulk of ESMStereo's 2-d FLOPs (odd sizes, W not a multiple of the SIMD width)
      expect(c2("3x3 32->32 13x37 gelu", 1, 32, 32, 13, 37, 3, 3, {1, 1}, {1, 1}, 1, GE), G),
      expect(no_winograd(c2("3x3 64->64 24x78", 1, 64, 64, 24, 78, 3, 3, {1, 1}, {1, 1}, 1, A0, false)), G),
      expect(c2("3x3 64->64 24x78 (winograd)", 1, 64, 64, 24, 78, 3, 3, {1, 1}, {1, 1}, 1, A0, false), WG),
      expect(c2("3x3 16->24 N=2 33x35 gelu (winograd)", 2, 16, 24, 33, 35, 3, 3, {1, 1}, {1, 1}, 1, GE), WG),
      expect(c2("3x3 8->8 p0 36x41 silu (winograd)", 1, 8, 8, 36, 41, 3, 3, {1, 1}, {0, 0}, 1, SI), WG),
      expect(c2("3x3 136->64 12x20 (conv)", 1, 136, 64, 12, 20, 3, 3, {1, 1}, {1, 1}, 1, GE, false), G),
      expect(c2("3x3 16->16 N=2 31x9", 2, 16, 16, 31, 9, 3, 3, {1, 1}, {1, 1}, 1, GE), G),
      expect(c2("3x3 16->1 (tail) 17x45", 1, 16, 1, 17, 45, 3, 3, {1, 1}, {1, 1}, 1, A0), G),
      // one output channel: the direct tap loop inside the gemm path
      expect(c2("3x3 8->1 N=2 s2 gelu 21x67", 2, 8, 1, 21, 67, 3, 3, {2, 2}, {1, 1}, 1, GE), G),
      expect(c2("3x3 5->1 dil2 p2 bias 9x80", 1, 5, 1, 9, 80, 3, 3, {1, 1}, {2, 2}, 1, SI, true, {2, 2}), G),
      expect(c2("5x5 2->1 p1 W=3", 1, 2, 1, 6, 3, 5, 5, {1, 1}, {1, 1}, 1, A0), G),
      expect(c2("3x3 1->32 s2 (refinement conv1.0) 19x41", 1, 1, 32, 19, 41, 3, 3, {2, 2}, {1, 1}, 1, GE, false), G),
      expect(c2("3x3 32->20 s1 W=1", 1, 32, 20, 7, 1, 3, 3, {1, 1}, {1, 1}, 1, A0), G),
      expect(c2("3x3 12->13 H=1 W=70", 1, 12, 13, 1, 70, 3, 3, {1, 1}, {1, 1}, 1, SI), G),
      // stride 2 (stems, backbone stem)
      expect(c2("3x3 s2 3->32 stem 33x65 relu6", 1, 3, 32, 33, 65, 3, 3, {2, 2}, {1, 1}, 1, R6, false), G),
      expect(c2("3x3 s2 16->24 N=2 32x50 silu", 2, 16, 24, 32, 50, 3, 3, {2, 2}, {1, 1}, 1, SI), G),
      expect(c2("3x3 s2 24->40 odd 23x47", 1, 24, 40, 23, 47, 3, 3, {2, 2}, {1, 1}, 1, GE), G),
      // 5x5 pad 1 (dm*.0) and 1x1 pad 1 (dm*.3)
      expect(c2("5x5 p1 1->16 20x31 gelu", 1, 1, 16, 20, 31, 5, 5, {1, 1}, {1, 1}, 1, GE, false), G),
      expect(c2("5x5 p1 1->32 N=2 10x50", 2, 1, 32, 10, 50, 5, 5, {1, 1}, {1, 1}, 1, GE, false), G),
      expect(c2("1x1 p1 16->16 9x17 gelu", 1, 16, 16, 9, 17, 1, 1, {1, 1}, {1, 1}, 1, GE, false), P),
      expect(c2("1x1 p1 32->32 N=2 bias silu", 2, 32, 32, 7, 50, 1, 1, {1, 1}, {1, 1}, 1, SI, true), P),
      expect(c2("1x1 p(2,0) g2 sigmoid", 1, 8, 6, 5, 9, 1, 1, {1, 1}, {2, 0}, 2, Activation::Sigmoid), P),
      // 1x1 pointwise (backbone expansions/projections, desc, SE-free MLPs, upsampling)
      expect(c2("1x1 24->144 11x29 silu", 1, 24, 144, 11, 29, 1, 1, {1, 1}, {0, 0}, 1, SI, false), P),
      expect(c2("1x1 1248->208 3x13", 1, 1248, 208, 3, 13, 1, 1, {1, 1}, {0, 0}, 1, A0, false), P),
      expect(c2("1x1 208->1248 12x39 silu", 1, 208, 1248, 12, 39, 1, 1, {1, 1}, {0, 0}, 1, SI, false), P),
      expect(c2("1x1 96->24 N=2 7x9", 2, 96, 24, 7, 9, 1, 1, {1, 1}, {0, 0}, 1, A0), P),
      expect(c2("1x1 20->13 5x5 sigmoid", 1, 20, 13, 5, 5, 1, 1, {1, 1}, {0, 0}, 1, Activation::Sigmoid), P),
      expect(c2("1x1 8->16 (mlp fc.0) 33x61 silu", 1, 8, 16, 33, 61, 1, 1, {1, 1}, {0, 0}, 1, SI), P),
      expect(c2("1x1 1->1 1x1 (one channel: depthwise)", 1, 1, 1, 1, 1, 1, 1, {1, 1}, {0, 0}, 1, A0),
             ConvPath::Depthwise),
      expect(c2("1x1 stride 2", 1, 8, 12, 9, 11, 1, 1, {2, 2}, {0, 0}, 1, A0), G),
      // groups
      expect(c2("3x3 g2 8->12 N=2", 2, 8, 12, 9, 14, 3, 3, {1, 1}, {1, 1}, 2, GE), G),
      expect(c2("3x3 g4 16->8", 1, 16, 8, 10, 12, 3, 3, {1, 1}, {1, 1}, 4, A0), G),
      expect(c2("1x1 g2 16->32", 1, 16, 32, 6, 21, 1, 1, {1, 1}, {0, 0}, 2, SI), P),
      expect(c2("3x3 channel multiplier 2 (groups=Cin)", 1, 6, 12, 8, 19, 3, 3, {1, 1}, {1, 1}, 6, A0), G),
      // dilation, asymmetric and odd geometry
      expect(c2("3x3 dil2 p2", 1, 8, 8, 12, 23, 3, 3, {1, 1}, {2, 2}, 1, A0, true, {2, 2}), G),
      expect(c2("3x3 dil(1,3) stride(2,1) pad(0,2)", 1, 5, 7, 13, 25, 3, 3, {2, 1}, {0, 2}, 1, GE, true, {1, 3}), G),
      expect(c2("2x2 s3 valid", 1, 4, 6, 11, 14, 2, 2, {3, 3}, {0, 0}, 1, A0), G),
      expect(c2("3x5 s(1,2) p(2,1)", 1, 6, 9, 10, 21, 3, 5, {1, 2}, {2, 1}, 1, Activation::ReLU), G),
      expect(c2("kernel == input", 1, 3, 5, 4, 6, 4, 6, {1, 1}, {0, 0}, 1, A0), G),
      expect(c2("pad > half kernel", 1, 3, 4, 5, 5, 3, 3, {1, 1}, {3, 3}, 1, A0), G),
      expect(c2("7x7 s2 p3 dense", 1, 3, 10, 15, 29, 7, 7, {2, 2}, {3, 3}, 1, SI), G),
  };
  for (const Case& c : cases) check_fast_case(c);
}

TEST_CASE("fast conv2d: depthwise path matches the reference") {
  const ConvPath D = ConvPath::Depthwise;
  std::vector<Case> cases;
  for (int k : {3, 5, 7})
    for (int s : {1, 2})
      for (int64_t w : {1, 5, 16, 17, 39, 70, 170}) {  // 170: rows cut into several segments of vectors
        const std::string name = "dw " + std::to_string(k) + "x" + std::to_string(k) + " s" + std::to_string(s) +
                                 " W=" + std::to_string(w);
        cases.push_back(expect(c2(name, 2, 12, 12, 9, w, k, k, {s, s}, {k / 2, k / 2}, 12, Activation::SiLU), D));
      }
  cases.push_back(expect(c2("dw 7x7 p3 bias 16ch 24x78 (SMLayer)", 1, 16, 16, 24, 78, 7, 7, {1, 1}, {3, 3}, 16,
                            Activation::None, true), D));
  cases.push_back(expect(c2("dw 3x3 s2 96ch 20x40 relu6", 1, 96, 96, 20, 40, 3, 3, {2, 2}, {1, 1}, 96,
                            Activation::ReLU6, false), D));
  cases.push_back(expect(c2("dw 5x5 s2 odd 21x43 gelu", 1, 24, 24, 21, 43, 5, 5, {2, 2}, {2, 2}, 24,
                            Activation::GELU, false), D));
  cases.push_back(expect(c2("dw 3x3 dil 2", 1, 4, 4, 11, 19, 3, 3, {1, 1}, {2, 2}, 4, Activation::None, true, {2, 2}),
                         D));
  cases.push_back(expect(c2("dw 3x3 no pad s(2,1)", 1, 3, 3, 12, 20, 3, 3, {2, 1}, {0, 0}, 3), D));
  cases.push_back(expect(c2("single channel 3x3", 1, 1, 1, 10, 33, 3, 3, {1, 1}, {1, 1}, 1), D));
  for (const Case& c : cases) check_fast_case(c);
}

TEST_CASE("fast conv2d: every activation in the fused epilogue") {
  for (Activation a : kActs) {
    const std::string an = esm::activation_name(a);
    check_fast_case(expect(c2("3x3 16->24 " + an, 1, 16, 24, 11, 35, 3, 3, {1, 1}, {1, 1}, 1, a), ConvPath::Gemm));
    check_fast_case(expect(c2("1x1 16->24 " + an, 1, 16, 24, 11, 35, 1, 1, {1, 1}, {0, 0}, 1, a),
                           ConvPath::Pointwise));
    check_fast_case(expect(c2("dw 3x3 " + an, 1, 8, 8, 11, 35, 3, 3, {1, 1}, {1, 1}, 8, a), ConvPath::Depthwise));
    check_fast_case(ct2("ct 4x4 s2 p1 " + an, 1, 8, 8, 5, 9, 4, {2, 2}, {1, 1}, 1, a));
    check_fast_case(expect(c3("3x3x3 " + an, 1, 4, 8, {3, 5, 9}, 3, {1, 1, 1}, {1, 1, 1}, 1, a), ConvPath::Gemm));
  }
}

TEST_CASE("fast conv_transpose2d matches the reference") {
  const Activation GE = Activation::GELU, A0 = Activation::None;
  const std::vector<Case> cases = {
      ct2("4x4 s2 p1 32->32 6x13 gelu", 1, 32, 32, 6, 13, 4, {2, 2}, {1, 1}, 1, GE, false),
      ct2("4x4 s2 p1 32->1 N=2 (conv1_up)", 2, 32, 1, 7, 20, 4, {2, 2}, {1, 1}, 1, A0, false),
      ct2("4x4 s2 p1 208->120 3x5", 1, 208, 120, 3, 5, 4, {2, 2}, {1, 1}, 1, GE, true),
      ct2("4x4 s2 p1 96->24 12x39", 1, 96, 24, 12, 39, 4, {2, 2}, {1, 1}, 1, GE, false),
      ct2("4x4 s2 p1 H=1 W=1", 1, 5, 3, 1, 1, 4, {2, 2}, {1, 1}, 1, A0),
      ct2("3x3 s2 p1 outpad 1", 1, 6, 5, 5, 7, 3, {2, 2}, {1, 1}, 1, A0, true, {1, 1}),
      ct2("4x4 s2 p1 groups 2", 1, 8, 6, 5, 6, 4, {2, 2}, {1, 1}, 2, GE),
      ct2("3x3 depthwise s2", 1, 6, 6, 6, 9, 3, {2, 2}, {1, 1}, 6, A0),
      ct2("3x3 s2 dil2 outpad", 1, 4, 5, 5, 6, 3, {2, 2}, {2, 2}, 1, A0, true, {1, 1}, {2, 2}),
      ct2("3x3 s1 p0", 1, 7, 9, 6, 11, 3, {1, 1}, {0, 0}, 1, Activation::SiLU),
      ct2("2x2 s3 (phases without taps: bias only)", 1, 4, 5, 4, 5, 2, {3, 3}, {0, 0}, 1, GE, true, {2, 1}),
      ct2("5x5 s(2,3) p(2,1)", 1, 3, 4, 6, 7, 5, {2, 3}, {2, 1}, 1, A0),
      ct2("4x4 s2 p3 (pad > taps)", 1, 3, 4, 6, 7, 4, {2, 2}, {3, 3}, 1, A0),
  };
  for (const Case& c : cases) check_fast_case(c);
}

TEST_CASE("fast conv3d matches the reference") {
  const ConvPath G = ConvPath::Gemm, P = ConvPath::Pointwise, WG = ConvPath::Winograd;
  const Activation GE = Activation::GELU, A0 = Activation::None;
  const std::vector<Case> cases = {
      expect(c3("3x3x3 32->8 (group_stem) 6x9x21 gelu", 1, 32, 8, {6, 9, 21}, 3, {1, 1, 1}, {1, 1, 1}, 1, GE, false), G),
      expect(c3("3x3x3 32->8 6x40x80 gelu (winograd)", 1, 32, 8, {6, 40, 80}, 3, {1, 1, 1}, {1, 1, 1}, 1, GE), WG),
      expect(no_winograd(c3("3x3x3 32->8 6x40x80 gelu", 1, 32, 8, {6, 40, 80}, 3, {1, 1, 1}, {1, 1, 1}, 1, GE)), G),
      expect(c3("3x3x3 8->8 N=2 5x33x31 (winograd)", 2, 8, 8, {5, 33, 31}, 3, {1, 1, 1}, {1, 1, 1}, 1, A0), WG),
      expect(c3("3x3x3 8->8 (agg) 12x6x19", 1, 8, 8, {12, 6, 19}, 3, {1, 1, 1}, {1, 1, 1}, 1, GE, false), G),
      expect(c3("3x3x3 1->8 (corr_stem)", 1, 1, 8, {5, 7, 18}, 3, {1, 1, 1}, {1, 1, 1}, 1, GE, false), G),
      expect(c3("3x3x3 s2 8->12 7x10x19", 1, 8, 12, {7, 10, 19}, 3, {2, 2, 2}, {1, 1, 1}, 1, GE, false), G),
      expect(c3("3x3x3 s2 N=2 odd", 2, 4, 6, {5, 5, 9}, 3, {2, 2, 2}, {1, 1, 1}, 1, A0), G),
      expect(c3("1x1x1 24->12 N=2", 2, 24, 12, {3, 5, 7}, 1, {1, 1, 1}, {0, 0, 0}, 1, GE), P),
      expect(c3("1x1x1 80->40 (agg_0.0)", 1, 80, 40, {3, 6, 10}, 1, {1, 1, 1}, {0, 0, 0}, 1, GE, false), P),
      expect(c3("1x1x1 pad (1,0,2) N=2", 2, 5, 7, {3, 4, 6}, 1, {1, 1, 1}, {1, 0, 2}, 1, GE), P),
      expect(c3("3x3x3 groups 2 dil (1,2,1)", 1, 4, 6, {5, 8, 9}, 3, {1, 1, 1}, {1, 2, 1}, 2, A0, true, {1, 2, 1}), G),
      expect(c3("3x3x3 s(1,2,2) p(0,1,1)", 1, 3, 5, {4, 9, 10}, 3, {1, 2, 2}, {0, 1, 1}, 1, A0), G),
  };
  for (const Case& c : cases) check_fast_case(c);
}

TEST_CASE("fast conv_transpose3d matches the reference") {
  const Activation GE = Activation::GELU, A0 = Activation::None;
  const std::vector<Case> cases = {
      ct3("4x4x4 s2 p1 16->8 3x5x9 gelu", 1, 16, 8, {3, 5, 9}, 4, {2, 2, 2}, {1, 1, 1}, 1, GE, false),
      ct3("4x4x4 s2 p1 72->40 (conv3_up) 2x3x5", 1, 72, 40, {2, 3, 5}, 4, {2, 2, 2}, {1, 1, 1}, 1, GE, false),
      ct3("4x4x4 s2 p1 12->1 (conv1_up) N=2", 2, 12, 1, {3, 4, 6}, 4, {2, 2, 2}, {1, 1, 1}, 1, A0, false),
      ct3("3x3x3 s2 outpad groups 2 N=2", 2, 4, 6, {3, 4, 5}, 3, {2, 2, 2}, {1, 1, 1}, 2, A0, true, {1, 0, 1}),
      ct3("3x3x3 s(1,2,2) dil 2", 1, 3, 4, {3, 4, 5}, 3, {1, 2, 2}, {1, 1, 2}, 1, A0, true, {0, 1, 1}, {2, 1, 2}),
  };
  for (const Case& c : cases) check_fast_case(c);
}

TEST_CASE("fast paths: empty batch and ESMStereo-size layers") {
  // N = 0: nothing to write, no crash.
  {
    Case c = c2("empty batch", 1, 8, 8, 5, 5, 3, 3, {1, 1}, {1, 1});
    const Inputs in = make_inputs(c, 3);
    Tensor x0 = Tensor::zeros(Shape{0, 8, 5, 5});
    Tensor y0 = Tensor::zeros(Shape{0, 8, 5, 5});
    ops::ScopedPathPolicy force(PathPolicy::ForceFast);
    CHECK_NOTHROW(ops::conv2d(x0, in.w, &in.b, y0, p2(c)));
  }
  // A few layers at their real KITTI sizes (1/8 .. 1/32: many tasks, tails, long K).
  check_fast_case(expect(c2("1x1 720->120 12x39", 1, 720, 120, 12, 39, 1, 1, {1, 1}, {0, 0}, 1, Activation::None,
                            false), ConvPath::Pointwise));
  check_fast_case(expect(no_winograd(c2("3x3 48->48 48x156 gelu", 1, 48, 48, 48, 156, 3, 3, {1, 1}, {1, 1}, 1,
                                        Activation::GELU, false)),
                         ConvPath::Gemm));
  check_fast_case(expect(c2("3x3 48->48 48x156 gelu", 1, 48, 48, 48, 156, 3, 3, {1, 1}, {1, 1}, 1, Activation::GELU,
                            false),
                         ConvPath::Winograd));
  check_fast_case(expect(c2("3x3 16->16 192x624 gelu", 1, 16, 16, 192, 624, 3, 3, {1, 1}, {1, 1}, 1,
                            Activation::GELU, false),
                         ConvPath::Winograd));
  check_fast_case(expect(c2("dw 5x5 720 24x78 silu", 1, 720, 720, 24, 78, 5, 5, {1, 1}, {2, 2}, 720,
                            Activation::SiLU, false), ConvPath::Depthwise));
}

TEST_CASE("fast conv: chunked phase buffer (bounded scratch) gives the same result") {
  // conv_forward_gemm splits large problems into chunks of output slices
  // (3-d: depth, 2-d: rows); force tiny chunks and compare with one chunk.
  const std::vector<Case> cases = {
      c3("3d s1 p1", 1, 4, 9, {9, 7, 13}, 3, {1, 1, 1}, {1, 1, 1}, 1, Activation::GELU),
      c3("3d s2 p1 N=2", 2, 3, 5, {9, 8, 11}, 3, {2, 2, 2}, {1, 1, 1}),
      c3("3d dil2 pad(2,1,1)", 1, 2, 3, {10, 6, 9}, 3, {1, 1, 1}, {2, 1, 1}, 1, Activation::None, true, {2, 1, 1}),
      c2("2d s1 p1", 1, 5, 7, 23, 17, 3, 3, {1, 1}, {1, 1}, 1, Activation::SiLU),
      c2("2d s2 5x5 p2 g2", 2, 6, 4, 21, 19, 5, 5, {2, 2}, {2, 2}, 2),
      c2("2d one output channel s1", 2, 7, 1, 23, 37, 3, 3, {1, 1}, {1, 1}, 1, Activation::ReLU6),
      c2("2d one output channel s2", 1, 3, 1, 22, 41, 3, 3, {2, 2}, {1, 1}, 1),
      c3("3d one output channel", 2, 4, 1, {9, 7, 13}, 3, {1, 1, 1}, {1, 1, 1}, 1, Activation::GELU),
  };
  for (const Case& c : cases) {
    CAPTURE(c.name);
    const Inputs in = make_inputs(c, 21);
    const Shape s = out_shape(c);
    Tensor want = Tensor::zeros(s);
    run_ref(c, in.x, in.w, &in.b, want);
    const esm::ops::detail::ConvGeom g = geom_of(c);
    for (int64_t cap : {int64_t(1), int64_t(700), int64_t(5000), int64_t(1) << 30}) {
      CAPTURE(cap);
      esm_test::Guarded y(s);
      ops::simd::conv_forward_gemm(in.x.data<float>(), in.w.data<float>(), in.b.data<float>(), y.t.data<float>(), g,
                                   c.act, cap);
      CHECK(y.intact());
      ESM_CHECK_CLOSE(y.t, want, kFastRtol, kFastAtol, c.name);
    }
  }
}

// Winograd F(2x2, 3x3) called directly (any size the dispatcher would
// leave to the GEMM too): odd and tiny extents (one tile, a partial last
// tile row and column, W below a SIMD vector), pads 0..2, channel counts
// that are not multiples of the micro-kernel's rows, no bias, every
// activation; the output poisoned and guarded (every element written,
// nothing past it).
TEST_CASE("fast conv2d/conv3d: Winograd F(2x2, 3x3) matches the reference") {
  std::vector<Case> cases = {
      c2("1x1 out", 1, 3, 5, 1, 1, 3, 3, {1, 1}, {1, 1}),
      c2("3x3 in p0", 1, 4, 4, 3, 3, 3, 3, {1, 1}, {0, 0}),
      c2("odd 5->7", 1, 5, 7, 13, 11, 3, 3, {1, 1}, {1, 1}, 1, Activation::GELU),
      c2("N=3 9->13 p2", 3, 9, 13, 10, 29, 3, 3, {1, 1}, {2, 2}, 1, Activation::SiLU, false),
      c2("pad h0 w1", 1, 8, 6, 9, 50, 3, 3, {1, 1}, {0, 1}, 1, Activation::ReLU6),
      c2("W=2 H=40", 1, 16, 16, 40, 2, 3, 3, {1, 1}, {1, 1}, 1, Activation::ReLU),
      c2("wide 1x131", 1, 12, 17, 1, 131, 3, 3, {1, 1}, {1, 1}, 1, Activation::Sigmoid),
      c2("many tiles 40->16", 1, 40, 16, 37, 203, 3, 3, {1, 1}, {1, 1}, 1, Activation::GELU),
      c2("136->64 (block of one kNR)", 1, 136, 64, 12, 20, 3, 3, {1, 1}, {1, 1}, 1, Activation::None),
      // conv3d: 3x3 over (H, W), the depth taps direct (ring of KD slices)
      c3("3d 32->8 (group_stem) p1", 1, 32, 8, {6, 9, 21}, 3, {1, 1, 1}, {1, 1, 1}, 1, Activation::GELU),
      c3("3d N=2 5->7 pad d0", 2, 5, 7, {5, 8, 11}, 3, {1, 1, 1}, {0, 1, 1}, 1, Activation::SiLU),
      c3("3d pad (2,1,0)", 1, 8, 9, {4, 7, 30}, 3, {1, 1, 1}, {2, 1, 0}, 1, Activation::ReLU, false),
      c3("3d D=1 pad d1", 1, 6, 10, {1, 10, 10}, 3, {1, 1, 1}, {1, 1, 1}, 1, Activation::GELU),
      c3("3d D=3 pad d0 (one output slice)", 1, 4, 4, {3, 6, 6}, 3, {1, 1, 1}, {0, 1, 1}),
      c3("3d one output channel", 1, 16, 1, {7, 5, 13}, 3, {1, 1, 1}, {1, 1, 1}, 1, Activation::GELU),
      c3("3d many tiles 24->24 (several blocks)", 1, 24, 24, {5, 12, 130}, 3, {1, 1, 1}, {1, 1, 1}, 1,
         Activation::GELU),
  };
  Case k133 = c3("3d kernel 1x3x3", 2, 8, 12, {4, 9, 17}, 3, {1, 1, 1}, {0, 1, 1}, 1, Activation::GELU);
  k133.k = {1, 3, 3};
  cases.push_back(k133);
  const int saved = esm::num_threads();
  for (const Case& c : cases) {
    CAPTURE(c.name);
    const Inputs in = make_inputs(c, 31);
    const Tensor* bp = c.bias ? &in.b : nullptr;
    const Shape s = out_shape(c);
    Tensor want = Tensor::zeros(s);
    run_ref(c, in.x, in.w, bp, want);
    const esm::ops::detail::ConvGeom g = geom_of(c);
    REQUIRE(ops::simd::winograd_supported(g));
    Tensor first;
    for (int threads : {1, 2}) {
      CAPTURE(threads);
      esm::set_num_threads(threads);
      esm_test::Guarded y(s);
      for (int64_t i = 0; i < y.t.numel(); ++i) y.t.data<float>()[i] = std::nanf("");
      ops::simd::conv_winograd(in.x.data<float>(), in.w.data<float>(), bp ? bp->data<float>() : nullptr,
                               y.t.data<float>(), g, c.act);
      CHECK(y.intact());
      ESM_CHECK_CLOSE(y.t, want, kFastRtol, kFastAtol, c.name);
      if (threads == 1) first = y.t.clone();
      else CHECK(identical(first, y.t));  // the same bits on any number of threads
    }
  }
  esm::set_num_threads(saved);
  // What it supports, and what the dispatcher's Auto leaves to the GEMM.
  auto geom = [](int64_t cin, int64_t cout, int64_t h, int64_t w) {
    return geom_of(c2("g", 1, cin, cout, h, w, 3, 3, {1, 1}, {1, 1}));
  };
  CHECK_FALSE(ops::simd::winograd_supported(geom_of(c2("s2", 1, 8, 8, 40, 40, 3, 3, {2, 2}, {1, 1}))));
  CHECK_FALSE(ops::simd::winograd_supported(geom_of(c2("5x5", 1, 8, 8, 40, 40, 5, 5, {1, 1}, {2, 2}))));
  CHECK_FALSE(ops::simd::winograd_supported(geom_of(c2("g2", 1, 8, 8, 40, 40, 3, 3, {1, 1}, {1, 1}, 2))));
  Case dil = c2("dil2", 1, 8, 8, 40, 40, 3, 3, {1, 1}, {2, 2});
  dil.dil = {2, 2};
  CHECK_FALSE(ops::simd::winograd_supported(geom_of(dil)));
  CHECK_FALSE(ops::simd::winograd_supported(geom_of(c3("3d s(1,2,2)", 1, 8, 8, {4, 9, 9}, 3, {1, 2, 2}, {1, 1, 1}))));
  CHECK_FALSE(ops::simd::winograd_supported(geom_of(c3("3d s(2,1,1)", 1, 8, 8, {4, 9, 9}, 3, {2, 1, 1}, {1, 1, 1}))));
  CHECK_FALSE(ops::simd::winograd_supported(geom_of(c3("3d 5x5x5", 1, 8, 8, {6, 9, 9}, 5, {1, 1, 1}, {2, 2, 2}))));
  CHECK_FALSE(
      ops::simd::winograd_supported(geom_of(c3("3d dil d2", 1, 8, 8, {6, 9, 9}, 3, {1, 1, 1}, {2, 1, 1}, 1,
                                               Activation::None, true, {2, 1, 1}))));
  CHECK_FALSE(ops::simd::winograd_supported(geom_of(c3("3d g2", 1, 8, 8, {4, 9, 9}, 3, {1, 1, 1}, {1, 1, 1}, 2))));
  CHECK(ops::simd::winograd_worthwhile(geom(16, 16, 192, 624)));
  CHECK(ops::simd::winograd_worthwhile(geom(136, 64, 24, 78)));
  CHECK_FALSE(ops::simd::winograd_worthwhile(geom(8, 1, 384, 1248)));  // one output channel
  CHECK_FALSE(ops::simd::winograd_worthwhile(geom(3, 16, 384, 1248)));  // three input channels
  CHECK_FALSE(ops::simd::winograd_worthwhile(geom(64, 64, 6, 20)));     // 30 tiles
  CHECK_FALSE(ops::simd::winograd_worthwhile(geom(256, 256, 12, 39)));  // 120 tiles
  CHECK(ops::simd::winograd_worthwhile(geom(240, 240, 24, 78)));        // 468 tiles
  // ESM_WINOGRAD / set_winograd / ScopedWinograd switch it off, and the GEMM runs instead.
  {
    const Case c = c2("3x3 16->16 40x40", 1, 16, 16, 40, 40, 3, 3, {1, 1}, {1, 1});
    const Inputs in = make_inputs(c, 5);
    Tensor y = Tensor::zeros(out_shape(c));
    run_dispatch(c, in.x, in.w, &in.b, y);
    CHECK(ops::last_conv_path(ConvOp::Conv2d) == ConvPath::Winograd);
    {
      ops::ScopedWinograd off(false);
      CHECK_FALSE(ops::winograd_enabled());
      run_dispatch(c, in.x, in.w, &in.b, y);
      CHECK(ops::last_conv_path(ConvOp::Conv2d) == ConvPath::Gemm);
    }
    CHECK(ops::winograd_enabled());
    CHECK(std::string(ops::conv_path_name(ConvPath::Winograd)) == "winograd");
  }
}

TEST_CASE("fast paths: results do not depend on the thread count") {
  const int saved = esm::num_threads();
  const std::vector<Case> cases = {
      c2("3x3 32->40", 1, 32, 40, 23, 57, 3, 3, {1, 1}, {1, 1}, 1, Activation::GELU),
      c2("3x3 24->20 (winograd)", 2, 24, 20, 47, 61, 3, 3, {1, 1}, {1, 1}, 1, Activation::GELU),
      c2("1x1 64->200", 1, 64, 200, 9, 31, 1, 1, {1, 1}, {0, 0}),
      c2("dw 5x5 s2", 1, 16, 16, 23, 57, 5, 5, {2, 2}, {2, 2}, 16),
      ct2("ct 4x4 s2 p1", 1, 24, 16, 9, 21, 4, {2, 2}, {1, 1}),
      c3("3x3x3", 1, 8, 16, {6, 8, 21}, 3, {1, 1, 1}, {1, 1, 1}),
  };
  ops::ScopedPathPolicy force(PathPolicy::ForceFast);
  for (const Case& c : cases) {
    CAPTURE(c.name);
    const Inputs in = make_inputs(c, 11);
    Tensor y1 = Tensor::zeros(out_shape(c)), y2 = Tensor::zeros(out_shape(c));
    esm::set_num_threads(1);
    run_dispatch(c, in.x, in.w, &in.b, y1);
    esm::set_num_threads(2);
    run_dispatch(c, in.x, in.w, &in.b, y2);
    CHECK(identical(y1, y2));
  }
  esm::set_num_threads(saved);
}

TEST_CASE("fast conv2d: one thread copies its input in 1 MiB chunks, a team in 8 MiB ones") {
  // 16 x 132 x 259 padded floats (2.2 MB): one chunk for a team of two,
  // three for one thread (ops/simd/conv_fast.h, phase_buffer_cap). Same bits
  // either way, and the reference's result.
  const int saved = esm::num_threads();
  const Case c = c2("3x3 16->24 130x257", 1, 16, 24, 130, 257, 3, 3, {1, 1}, {1, 1}, 1, Activation::ReLU);
  const Inputs in = make_inputs(c, 5);
  Tensor want = Tensor::zeros(out_shape(c));
  run_ref(c, in.x, in.w, &in.b, want);
  const esm::ops::detail::ConvGeom g = geom_of(c);
  esm::ops::detail::ConvGeom g3 = g;  // a 3-d conv keeps the large chunks on one thread too
  g3.in[0] = g3.out[0] = 4, g3.k[0] = 3, g3.pad[0] = 1;
  const int64_t big = ops::simd::kMaxPhaseBufferFloats, small = ops::simd::kMaxPhaseBufferFloatsOneThread;
  ops::ScopedPathPolicy force(PathPolicy::ForceFast);
  ops::ScopedWinograd gemm_path(false);  // the implicit GEMM's chunks are under test
  esm::set_num_threads(1);
  CHECK(ops::simd::phase_buffer_cap(g, big) == small);
  CHECK(ops::simd::phase_buffer_cap(g, 100) == 100);  // a smaller cap stays
  CHECK(ops::simd::phase_buffer_cap(g3, big) == big);
  Tensor y1 = Tensor::zeros(out_shape(c)), y2 = Tensor::zeros(out_shape(c)), y3 = Tensor::zeros(out_shape(c));
  run_dispatch(c, in.x, in.w, &in.b, y1);
  esm::set_num_threads(2);
#if defined(_OPENMP)
  CHECK(ops::simd::phase_buffer_cap(g, big) == big);
#else
  CHECK(ops::simd::phase_buffer_cap(g, big) == small);  // no OpenMP: one thread, whatever was asked
#endif
  run_dispatch(c, in.x, in.w, &in.b, y2);
  // Inside a parallel region (a paired run's branch) a conv runs on its thread alone.
  bool inner_small = false;
#if defined(_OPENMP)
#pragma omp parallel num_threads(2)
  {
#pragma omp single
    {
      ops::ScopedWinograd inner_gemm(false);  // a thread of its own: the override is per thread
      inner_small = ops::simd::phase_buffer_cap(g, big) == small;
      run_dispatch(c, in.x, in.w, &in.b, y3);
    }
  }
#else
  inner_small = true;
  run_dispatch(c, in.x, in.w, &in.b, y3);
#endif
  CHECK(inner_small);
  CHECK(identical(y1, y2));
  CHECK(identical(y1, y3));
  ESM_CHECK_CLOSE(y1, want, kFastRtol, kFastAtol, c.name);
  esm::set_num_threads(saved);
  // What the copy really used: a fresh thread's scratch (thread_local) after one conv.
  auto scratch_after = [&](int threads) {
    std::size_t floats = 0;
    std::thread t([&] {
      esm::set_num_threads(threads);
      Tensor y = Tensor::zeros(out_shape(c));
      ops::simd::conv_forward_gemm(in.x.data<float>(), in.w.data<float>(), in.b.data<float>(), y.data<float>(), g,
                                   c.act);
      floats = ops::simd::detail::scratch_buffer().capacity();
    });
    t.join();
    return floats;
  };
  const std::size_t one = scratch_after(1), team = scratch_after(2);
  CHECK(one <= std::size_t(small + 2048));  // a chunk plus its slack
#if defined(_OPENMP)
  CHECK(team >= std::size_t(16 * 132 * 259));  // the whole padded input at once
#else
  CHECK(team <= std::size_t(small + 2048));  // no OpenMP: there is no team
#endif
}

TEST_CASE("dispatcher: forcing a path really runs it, and it is reported") {
  ops::reset_conv_path_counts();
  struct Expect {
    Case c;
    ConvPath fast;
  };
  const std::vector<Expect> cases = {
      {c2("gemm", 1, 8, 16, 9, 13, 3, 3, {1, 1}, {1, 1}, 1, Activation::GELU), ConvPath::Gemm},
      {c2("pointwise", 1, 8, 16, 9, 13, 1, 1, {1, 1}, {0, 0}), ConvPath::Pointwise},
      {c2("depthwise", 1, 8, 8, 9, 13, 3, 3, {1, 1}, {1, 1}, 8), ConvPath::Depthwise},
      {ct2("ct2", 1, 8, 4, 5, 7, 4, {2, 2}, {1, 1}), ConvPath::TransposedPhase},
      {c3("c3", 1, 4, 8, {3, 5, 7}, 3, {1, 1, 1}, {1, 1, 1}), ConvPath::Gemm},
      {ct3("ct3", 1, 4, 2, {2, 3, 4}, 4, {2, 2, 2}, {1, 1, 1}), ConvPath::TransposedPhase},
  };
  for (const Expect& e : cases) {
    const Case& c = e.c;
    CAPTURE(c.name);
    const Inputs in = make_inputs(c, 5);
    Tensor want = Tensor::zeros(out_shape(c));
    run_ref(c, in.x, in.w, &in.b, want);
    const uint64_t ref0 = ops::conv_path_count(c.op, ConvPath::Reference);
    const uint64_t fast0 = ops::conv_path_count(c.op, e.fast);
    {
      ops::ScopedPathPolicy r(PathPolicy::ForceReference);
      CHECK(ops::path_policy() == PathPolicy::ForceReference);
      Tensor y = Tensor::zeros(out_shape(c));
      run_dispatch(c, in.x, in.w, &in.b, y);
      CHECK(ops::last_conv_path(c.op) == ConvPath::Reference);
      CHECK(identical(y, want));  // the reference path, bit for bit
      {
        ops::ScopedPathPolicy f(PathPolicy::ForceFast);  // nests
        Tensor yf = Tensor::zeros(out_shape(c));
        run_dispatch(c, in.x, in.w, &in.b, yf);
        CHECK(ops::last_conv_path(c.op) == e.fast);
        ESM_CHECK_CLOSE(yf, want, kFastRtol, kFastAtol, c.name);
      }
      CHECK(ops::path_policy() == PathPolicy::ForceReference);  // restored
    }
    CHECK(ops::conv_path_count(c.op, ConvPath::Reference) == ref0 + 1);
    CHECK(ops::conv_path_count(c.op, e.fast) == fast0 + 1);
    // Auto picks the fast path.
    {
      ops::ScopedPathPolicy a(PathPolicy::Auto);
      Tensor y = Tensor::zeros(out_shape(c));
      run_dispatch(c, in.x, in.w, &in.b, y);
      CHECK(ops::last_conv_path(c.op) == e.fast);
      CHECK(ops::conv_path_count(c.op, e.fast) == fast0 + 2);
    }
  }
  // The process-wide default, under no thread override.
  const PathPolicy saved = ops::path_policy();
  ops::set_path_policy(PathPolicy::ForceReference);
  CHECK(ops::path_policy() == PathPolicy::ForceReference);
  {
    const Case c = c2("default", 1, 4, 4, 5, 6, 3, 3, {1, 1}, {1, 1});
    const Inputs in = make_inputs(c, 1);
    Tensor y = Tensor::zeros(out_shape(c));
    run_dispatch(c, in.x, in.w, &in.b, y);
    CHECK(ops::last_conv_path(ConvOp::Conv2d) == ConvPath::Reference);
    ops::ScopedPathPolicy f(PathPolicy::Auto);
    run_dispatch(c, in.x, in.w, &in.b, y);
    CHECK(ops::last_conv_path(ConvOp::Conv2d) == ConvPath::Gemm);
  }
  ops::set_path_policy(saved);
  ops::reset_conv_path_counts();
  CHECK(ops::conv_path_count(ConvOp::Conv2d, ConvPath::Gemm) == 0);
  CHECK(std::string(ops::conv_path_name(ConvPath::TransposedPhase)) == "transposed-phase");
}

TEST_CASE("dispatcher: the fast paths keep the reference's argument checks") {
  const Tensor x = Tensor::zeros({1, 8, 10, 12}), w = Tensor::zeros({4, 8, 3, 3});
  ops::Conv2dParams p;
  p.pad_h = p.pad_w = 1;
  ops::ScopedPathPolicy f(PathPolicy::ForceFast);
  Tensor bad_y = Tensor::zeros({1, 4, 10, 11});
  CHECK_THROWS_AS(ops::conv2d(x, w, nullptr, bad_y, p), esm::Error);
  const Tensor bad_bias = Tensor::zeros({5});
  Tensor y = Tensor::zeros({1, 4, 10, 12});
  CHECK_THROWS_AS(ops::conv2d(x, w, &bad_bias, y, p), esm::Error);
  CHECK_THROWS_AS(ops::conv2d(x.slice(3, 0, 6), w, nullptr, y, p), esm::Error);
  CHECK_THROWS_AS(ops::conv3d(Tensor::zeros({1, 2, 3, 3, 3}), Tensor::zeros({2, 3, 1, 1, 1}), nullptr, y,
                              ops::Conv3dParams{}),
                  esm::Error);
}

TEST_CASE("dispatcher: the trace hook sees every call with its path and shapes") {
  struct Log {
    std::vector<ops::ConvCallInfo> calls;
  } log;
  ops::set_conv_trace([](void* u, const ops::ConvCallInfo& i) { static_cast<Log*>(u)->calls.push_back(i); }, &log);
  const Case c = ct2("traced", 1, 6, 4, 5, 7, 4, {2, 2}, {1, 1}, 2, Activation::GELU);
  const Inputs in = make_inputs(c, 2);
  Tensor y = Tensor::zeros(out_shape(c));
  run_dispatch(c, in.x, in.w, &in.b, y);
  ops::set_conv_trace(nullptr);
  run_dispatch(c, in.x, in.w, &in.b, y);  // not traced
  REQUIRE(log.calls.size() == 1);
  const ops::ConvCallInfo& i = log.calls[0];
  CHECK(i.op == ConvOp::ConvTranspose2d);
  CHECK(i.path == ConvPath::TransposedPhase);
  CHECK(i.x == x_shape(c));
  CHECK(i.w == w_shape(c));
  CHECK(i.y == out_shape(c));
  CHECK(i.stride[1] == 2);
  CHECK(i.pad[2] == 1);
  CHECK(i.groups == 2);
  CHECK(i.act == Activation::GELU);
  CHECK(i.has_bias);
  CHECK(i.macs == 1 * 6 * 5 * 7 * 2 * 16);
  CHECK(i.seconds >= 0);
}

TEST_CASE("SIMD activation epilogue: accuracy against the scalar specification") {
  // Dense sweep over [-12, 12] (plus the extremes) through the vectorised epilogue.
  std::vector<float> xs;
  for (double v = -12.0; v < 12.0; v += 3e-5) xs.push_back(float(v));
  // SiLU's and sigmoid's far negative tail, past where the textbook form's e^-x overflows (x < -88.72); the relative
  // error counts while the exact value is above 1e-30 (SiLU down to about -73, sigmoid to -69).
  for (double v = -100.0; v < -12.0; v += 1e-3) xs.push_back(float(v));
  for (float v : {-1e30f, -100.0f, -88.0f, -20.0f, -1e-30f, 0.0f, 1e-30f, 20.0f, 88.0f, 100.0f, 1e30f}) xs.push_back(v);
  for (Activation a : kActs) {
    CAPTURE(esm::activation_name(a));
    std::vector<float> y = xs;
    ops::simd::activation_inplace(y.data(), int64_t(y.size()), a);
    double max_abs = 0, max_rel = 0;
    int64_t nonfinite = 0;
    for (std::size_t i = 0; i < xs.size(); ++i) {
      const double want = esm::apply_activation(a, xs[i]);
      if (!std::isfinite(y[i])) ++nonfinite;
      const double d = std::fabs(double(y[i]) - want);
      max_abs = std::max(max_abs, d);
      if (std::fabs(want) > 1e-30) max_rel = std::max(max_rel, d / std::fabs(want));
    }
    INFO("max_abs=" << max_abs << " max_rel=" << max_rel);
    CHECK(nonfinite == 0);
    switch (a) {
      case Activation::None:
      case Activation::ReLU:
      case Activation::ReLU6: CHECK(max_abs == 0.0); break;
      // GELU: absolute error bound (|x| * 1e-7 scale: ~1 ulp of the result for |x| >= 1).
      case Activation::GELU: CHECK(max_abs <= 1e-6); break;
      // relative bound (3.0e-7 measured, the tail included; 1 ulp = 1.2e-7); the tails of SiLU near -inf
      // are 1e-30-ish.
      case Activation::SiLU:
      case Activation::Sigmoid: CHECK(max_rel <= 1e-6); break;
    }
  }
  // Non-finite and huge inputs, through the vector code (64 values, not a
  // scalar tail), give what the scalar specification (std::exp) gives:
  // NaN stays NaN, e^(+inf) is inf, e^(-inf) is 0.
  const float inf = std::numeric_limits<float>::infinity(), nan = std::numeric_limits<float>::quiet_NaN();
  const float special[] = {nan, inf, -inf, 1e30f, -1e30f, 89.0f, -89.0f, 0.0f};
  for (Activation a : {Activation::SiLU, Activation::Sigmoid}) {
    CAPTURE(esm::activation_name(a));
    std::vector<float> x(64);
    for (std::size_t i = 0; i < x.size(); ++i) x[i] = special[i % 8];
    std::vector<float> y = x;
    ops::simd::activation_inplace(y.data(), int64_t(y.size()), a);
    for (std::size_t i = 0; i < x.size(); ++i) {
      CAPTURE(x[i]);
      const float want = esm::apply_activation(a, x[i]);
      if (std::isnan(want)) {
        CHECK(std::isnan(y[i]));
      } else {
        CHECK((y[i] == want || std::fabs(double(y[i]) - double(want)) <= 1e-6 * std::fabs(double(want)) + 1e-30));
      }
    }
  }
}

TEST_CASE("SGEMM: gemm_bias_act against a double-precision product, in every loop order") {
  // On a team of two or more threads Auto loops {200, 1000, 40} panels outer (gemm.h), the others tiles outer.
  for (auto mnk : {std::vector<int64_t>{1, 1, 1}, {7, 5, 3}, {8, 48, 16}, {13, 97, 33}, {64, 300, 200}, {3, 1000, 0},
                   {200, 1000, 40}, {101, 5000, 16}}) {
    const int64_t M = mnk[0], N = mnk[1], K = mnk[2];
    CAPTURE(M);
    CAPTURE(N);
    CAPTURE(K);
    const int64_t lda = K + 3, ldb = N + 5;
    const Tensor A = random_tensor(Shape{M, lda}, 1), B = random_tensor(Shape{std::max<int64_t>(K, 1), ldb}, 2);
    const Tensor bias = random_tensor(Shape{M}, 3);
    esm_test::Guarded C(Shape{M, N});
    ops::simd::gemm_bias_act(M, N, K, A.data<float>(), lda, B.data<float>(), ldb, bias.data<float>(),
                             Activation::ReLU, C.t.data<float>());
    CHECK(C.intact());
    for (ops::simd::GemmOrder order : {ops::simd::GemmOrder::TilesOuter, ops::simd::GemmOrder::PanelsOuter}) {
      CAPTURE(static_cast<int>(order));
      esm_test::Guarded C2(Shape{M, N});
      ops::simd::gemm_bias_act(M, N, K, A.data<float>(), lda, B.data<float>(), ldb, bias.data<float>(),
                               Activation::ReLU, C2.t.data<float>(), order);
      CHECK(C2.intact());
      CHECK(identical(C2.t, C.t));  // the same sums in the same order
    }
    Tensor want = Tensor::zeros(Shape{M, N});
    for (int64_t m = 0; m < M; ++m)
      for (int64_t n = 0; n < N; ++n) {
        double s = bias.data<float>()[m];
        for (int64_t k = 0; k < K; ++k) s += double(A.data<float>()[m * lda + k]) * double(B.data<float>()[k * ldb + n]);
        want.data<float>()[m * N + n] = esm::relu(float(s));
      }
    ESM_CHECK_CLOSE(C.t, want, 1e-5, 1e-5 * std::sqrt(double(std::max<int64_t>(K, 1))), "gemm");
  }
}

TEST_CASE("fast paths match the PyTorch conv goldens") {
  // The golden cases of test_ops_conv.cpp, through the forced fast path (same
  // tolerance as the reference there, widened by the float32 accumulation).
  const auto load = [](const std::string& n, const char* what) {
    return esm_test::load_golden("conv/" + n + "_" + what + ".npy");
  };
  const auto ints = [&](const std::string& n) {
    const Tensor t = load(n, "p");
    std::vector<int> v;
    for (int64_t i = 0; i < t.numel(); ++i) v.push_back(int(t.data<float>()[i]));
    return v;
  };
  ops::ScopedPathPolicy force(PathPolicy::ForceFast);
  for (const std::string n : {"c2_3x3_s1_p1", "c2_3x3_s1_p1_c64", "c2_3x3_s2_p1_odd", "c2_stem_s2", "c2_5x5_p1",
                              "c2_1x1_p1", "c2_dw7x7_p3", "c2_dw3x3_s2_n2", "c2_g2_n2", "c2_g4", "c2_dil2",
                              "c2_asym", "c2_w37_silu", "c2_valid_s3_k2", "c2_pad_gt_half", "c2_kernel_eq_input",
                              "c2_1x1_head", "ct2_4x4_s2_p1", "ct2_4x4_s2_p1_n2_gelu", "ct2_outpad", "ct2_groups2",
                              "ct2_depthwise", "ct2_dil2_outpad", "ct2_asym", "ct2_s1_p0", "c3_3x3x3_s1_p1",
                              "c3_3x3x3_s2_p1", "c3_1x1x1", "c3_odd_n2", "c3_groups_dil_asym", "ct3_4x4x4_s2_p1",
                              "ct3_4x4x4_s2_p1_to1", "ct3_outpad_groups_n2", "ct3_asym_dil"}) {
    CAPTURE(n);
    const std::vector<int> p = ints(n);
    const Tensor x = load(n, "x"), w = load(n, "w"), want = load(n, "y");
    Tensor b;
    Tensor y = Tensor::zeros(want.shape());
    if (n.rfind("c2_", 0) == 0) {
      REQUIRE(p.size() == 9);
      ops::Conv2dParams q;
      q.stride_h = p[0], q.stride_w = p[1], q.pad_h = p[2], q.pad_w = p[3], q.dilation_h = p[4], q.dilation_w = p[5];
      q.groups = p[6], q.act = Activation(p[7]);
      if (p[8]) b = load(n, "b");
      ops::conv2d(x, w, p[8] ? &b : nullptr, y, q);
    } else if (n.rfind("ct2_", 0) == 0) {
      REQUIRE(p.size() == 11);
      ops::ConvTranspose2dParams q;
      q.stride_h = p[0], q.stride_w = p[1], q.pad_h = p[2], q.pad_w = p[3], q.output_pad_h = p[4];
      q.output_pad_w = p[5], q.dilation_h = p[6], q.dilation_w = p[7], q.groups = p[8], q.act = Activation(p[9]);
      if (p[10]) b = load(n, "b");
      ops::conv_transpose2d(x, w, p[10] ? &b : nullptr, y, q);
    } else if (n.rfind("c3_", 0) == 0) {
      REQUIRE(p.size() == 12);
      ops::Conv3dParams q;
      q.stride_d = p[0], q.stride_h = p[1], q.stride_w = p[2], q.pad_d = p[3], q.pad_h = p[4], q.pad_w = p[5];
      q.dilation_d = p[6], q.dilation_h = p[7], q.dilation_w = p[8], q.groups = p[9], q.act = Activation(p[10]);
      if (p[11]) b = load(n, "b");
      ops::conv3d(x, w, p[11] ? &b : nullptr, y, q);
    } else {
      REQUIRE(p.size() == 15);
      ops::ConvTranspose3dParams q;
      q.stride_d = p[0], q.stride_h = p[1], q.stride_w = p[2], q.pad_d = p[3], q.pad_h = p[4], q.pad_w = p[5];
      q.output_pad_d = p[6], q.output_pad_h = p[7], q.output_pad_w = p[8];
      q.dilation_d = p[9], q.dilation_h = p[10], q.dilation_w = p[11], q.groups = p[12], q.act = Activation(p[13]);
      if (p[14]) b = load(n, "b");
      ops::conv_transpose3d(x, w, p[14] ? &b : nullptr, y, q);
    }
    CHECK(ops::last_conv_path(ConvOp::Conv2d) != ConvPath::Reference);
    ESM_CHECK_CLOSE(y, want, kFastRtol, kFastAtol, n);
  }
}

TEST_CASE("fast paths: which row strides crowd the L1 (gemm.h rows_crowd_l1)") {
  // 192x624 planes: a multiple of 4 KiB, every row in one line slot
  CHECK(ops::simd::rows_crowd_l1(192 * 624, 16));
  CHECK(ops::simd::rows_crowd_l1(384 * 1248, 96));
  CHECK(ops::simd::rows_crowd_l1(512, 24));  // 2 KiB: two slots
  // 96x312 planes fall into 4 slots; few rows never crowd
  CHECK_FALSE(ops::simd::rows_crowd_l1(96 * 312, 24));
  CHECK_FALSE(ops::simd::rows_crowd_l1(96 * 312, 144));
  CHECK_FALSE(ops::simd::rows_crowd_l1(192 * 624, 8));
  CHECK_FALSE(ops::simd::rows_crowd_l1(194 * 626, 144));
  // the strides it picks: multiples of 16 floats, never below n, never crowded
  CHECK(ops::simd::uncrowded_stride(512) == 528);
  CHECK(ops::simd::uncrowded_stride(500) == 528);
  CHECK(ops::simd::uncrowded_stride(1000) == 1008);
  CHECK(ops::simd::uncrowded_stride(1) == 16);
  for (int64_t n : {int64_t(1), int64_t(100), int64_t(1024), int64_t(192 * 624), int64_t(16 * 312)}) {
    const int64_t s = ops::simd::uncrowded_stride(n);
    CHECK(s >= n);
    CHECK(s % 16 == 0);
    CHECK_FALSE(ops::simd::rows_crowd_l1(s, 1000));
  }
}

TEST_CASE("fast paths: whose B rows are packed (gemm.h rows_packable)") {
  using ops::simd::kNR;
  using ops::simd::detail::rows_packable;
  const int64_t Q = 96 * 312;  // a phase plane
  CHECK(rows_packable({}));
  CHECK(rows_packable({0, Q, 2 * Q, 3 * Q}));  // a 1x1 conv: a plane apart
  CHECK(rows_packable({2 * kNR, kNR, 0}));     // exactly kNR apart, either direction
  CHECK_FALSE(rows_packable({0, kNR - 1}));
  CHECK_FALSE(rows_packable({0, 1, 2, Q, Q + 1, Q + 2}));  // a stride-1 3x3 conv's taps: in place
  // A stride-2 conv's phase-split taps (0,0), (0,1), (0,2): neighbours in k
  // lie in different phases (packing measured faster) though 0 and 2 overlap.
  CHECK(rows_packable({0, Q, 1}));
  CHECK_FALSE(rows_packable({0, Q, Q + 3}));
}

TEST_CASE("fast conv2d: a team with two or more 1 MiB chunks per thread hands each thread whole chunks") {
  // 16 x 302 x 259 padded floats (4.9 MB): five one-thread chunks, so on a
  // team of two each thread copies and multiplies whole chunks
  // (kConvTeamChunks); with team_chunks = false the team shares one large
  // chunk as before. Same bits as one thread, the reference's result.
  const int saved = esm::num_threads();
  const Case c = c2("3x3 16->24 300x257", 1, 16, 24, 300, 257, 3, 3, {1, 1}, {1, 1}, 1, Activation::GELU);
  const Case s2 = c2("3x3 s2 3->16 800x601", 1, 3, 16, 800, 601, 3, 3, {2, 2}, {1, 1}, 1, Activation::ReLU6);
  // One output channel (the refinements' tails) runs its tap loop per chunk the same way.
  const Case one = c2("3x3 16->1 300x257", 1, 16, 1, 300, 257, 3, 3, {1, 1}, {1, 1}, 1, Activation::None);
  const int64_t small = ops::simd::kMaxPhaseBufferFloatsOneThread;
  for (const Case& cc : {c, s2, one}) {
    CAPTURE(cc.name);
    const Inputs in = make_inputs(cc, 7);
    Tensor want = Tensor::zeros(out_shape(cc));
    run_ref(cc, in.x, in.w, &in.b, want);
    const esm::ops::detail::ConvGeom g = geom_of(cc);
    auto run = [&](int threads, bool team_chunks, std::size_t* scratch) {
      Tensor y = Tensor::zeros(out_shape(cc));
      std::thread t([&] {  // a fresh thread: its scratch shows what this call used
        esm::set_num_threads(threads);
        ops::simd::conv_forward_gemm(in.x.data<float>(), in.w.data<float>(), in.b.data<float>(), y.data<float>(), g,
                                     cc.act, ops::simd::kMaxPhaseBufferFloats, team_chunks);
        *scratch = ops::simd::detail::scratch_buffer().capacity();
      });
      t.join();
      return y;
    };
    std::size_t s1 = 0, s_team = 0, s_shared = 0;
    const Tensor y1 = run(1, true, &s1), y_team = run(2, true, &s_team), y_shared = run(2, false, &s_shared);
    CHECK(identical(y1, y_team));
    CHECK(identical(y1, y_shared));
    ESM_CHECK_CLOSE(y1, want, kFastRtol, kFastAtol, cc.name);
    CHECK(s1 > 0);
    CHECK(s1 <= std::size_t(small + 4096));
    CHECK(s_team > 0);
    CHECK(s_team <= std::size_t(small + 4096));  // one chunk (plus slack), not the whole input
#if defined(_OPENMP)
    CHECK(s_shared >= std::size_t(3 * small));  // the team's shared chunk: the whole input
#endif
  }
  esm::set_num_threads(saved);
}

TEST_CASE("fast 1x1 conv: crowded planes copied in chunks give the in-place bits") {
  // Planes a multiple of 4 KiB (rows_crowd_l1): conv_pointwise_copied (the
  // default on one thread) in one chunk or several (at most
  // kMaxPhaseBufferFloatsOneThread floats each), tails not a multiple of the
  // tile width, on one thread and on a team.
  const std::vector<Case> cases = {
      c2("1x1 16->24 32x64", 1, 16, 24, 32, 64, 1, 1, {1, 1}, {0, 0}, 1, Activation::ReLU6),
      c2("1x1 12->40 128x256 (chunks)", 1, 12, 40, 128, 256, 1, 1, {1, 1}, {0, 0}, 1, Activation::SiLU),
      c2("1x1 96->32 64x64 (chunks)", 1, 96, 32, 64, 64, 1, 1, {1, 1}, {0, 0}, 1, Activation::None),
      c2("1x1 9->3 16x32 no bias", 1, 9, 3, 16, 32, 1, 1, {1, 1}, {0, 0}, 1, Activation::GELU, false),
  };
  for (int threads : {1, 2}) {
    esm::set_num_threads(threads);
    for (const Case& c : cases) {
      CAPTURE(threads);
      CAPTURE(c.name);
      const Inputs in = make_inputs(c, 31);
      const esm::ops::detail::ConvGeom g = geom_of(c);
      REQUIRE(ops::simd::rows_crowd_l1(g.in[1] * g.in[2], g.cin));
      const Shape s = out_shape(c);
      Tensor want = Tensor::zeros(s);
      run_ref(c, in.x, in.w, c.bias ? &in.b : nullptr, want);
      const float* b = c.bias ? in.b.data<float>() : nullptr;
      esm_test::Guarded copied(s), in_place(s);
      esm_test::Guarded by_default(s);
      const float* x = in.x.data<float>();
      const int64_t P = g.in[1] * g.in[2];
      ops::simd::conv_pointwise_copied([&](int64_t k) { return x + k * P; }, in.w.data<float>(), b,
                                       copied.t.data<float>(), g.cin, g.cout, P, c.act);
      ops::simd::conv_pointwise(in.x.data<float>(), in.w.data<float>(), b, in_place.t.data<float>(), g, c.act, false);
      ops::simd::conv_pointwise(in.x.data<float>(), in.w.data<float>(), b, by_default.t.data<float>(), g, c.act);
      CHECK(copied.intact());
      CHECK(in_place.intact());
      CHECK(by_default.intact());
      const std::size_t bytes = sizeof(float) * std::size_t(want.numel());
      CHECK(std::memcmp(copied.t.data<float>(), in_place.t.data<float>(), bytes) == 0);
      CHECK(std::memcmp(by_default.t.data<float>(), in_place.t.data<float>(), bytes) == 0);
      ESM_CHECK_CLOSE(copied.t, want, kFastRtol, kFastAtol, c.name);
    }
  }
  esm::set_num_threads(2);
}
