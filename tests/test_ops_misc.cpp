// Non-convolution ops: reference paths against PyTorch goldens (tests/golden/misc,
// written by tools/golden/gen_misc.py), exact index checks for top-k ties, and
// rejection of impossible parameters.
#include "support/golden.h"

#include <algorithm>
#include <cmath>
#include <functional>
#include <string>
#include <vector>

using esm::Shape;
using esm::Tensor;
namespace ops = esm::ops;

namespace {

Tensor G(const std::string& name) { return esm_test::load_golden("misc/" + name + ".npy"); }

// Runs `f` into a guarded output of shape `s`; checks that nothing outside was written.
Tensor guarded(const Shape& s, const std::function<void(Tensor&)>& f) {
  esm_test::Guarded g(s);
  f(g.t);
  CHECK(g.intact());
  return g.t;
}

// Checks that `expr` throws esm::Error whose message contains `needle` (the field's name).
#define CHECK_REJECTS(expr, needle)                                                   \
  do {                                                                                \
    bool _thrown = false;                                                             \
    try {                                                                             \
      (void)(expr);                                                                   \
    } catch (const esm::Error& _e) {                                                  \
      _thrown = true;                                                                 \
      INFO("message: " << std::string(_e.what()));                                    \
      CHECK(std::string(_e.what()).find(needle) != std::string::npos);                \
    }                                                                                 \
    CHECK_MESSAGE(_thrown, "expected esm::Error mentioning '" << needle << "'");      \
  } while (0)

bool same_values(const Tensor& a, const Tensor& b) {
  if (a.shape() != b.shape()) return false;
  for (int64_t i = 0; i < a.numel(); ++i)
    if (a.data<float>()[i] != b.data<float>()[i]) return false;
  return true;
}

}  // namespace

// ------------------------------------------------------------------ squeeze-excite
TEST_CASE("squeeze_excite matches timm SqueezeExcite") {
  // fp32 mean + two small mat-vecs + sigmoid: relative 1e-5 (atol for values near 0).
  const double rtol = 1e-5, atol = 1e-6;
  for (const char* name : {"se_a", "se_b"}) {
    const std::string n = name;
    Tensor x = G(n + "_x"), wr = G(n + "_wr"), br = G(n + "_br"), we = G(n + "_we"), be = G(n + "_be");
    ops::SqueezeExciteParams p;
    Tensor y = guarded(ops::squeeze_excite_output_shape(x.shape(), wr.shape(), we.shape(), p),
                       [&](Tensor& out) { ops::squeeze_excite_ref(x, wr, &br, we, &be, out, p); });
    ESM_CHECK_CLOSE(y, G(n + "_y"), rtol, atol, n);
    ESM_CHECK_CLOSE(ops::squeeze_excite(x, wr, &br, we, &be), G(n + "_y"), rtol, atol, (n + " dispatch"));
    // in place (y aliases x)
    Tensor xi = x.clone();
    ops::squeeze_excite(xi, wr, &br, we, &be, xi, p);
    ESM_CHECK_CLOSE(xi, G(n + "_y"), rtol, atol, (n + " in place"));
    // nullptr bias == zero bias (exact: the same arithmetic)
    Tensor zr = Tensor::zeros(br.shape()), ze = Tensor::zeros(be.shape());
    CHECK(same_values(ops::squeeze_excite_ref(x, wr, nullptr, we, nullptr, p),
                      ops::squeeze_excite_ref(x, wr, &zr, we, &ze, p)));
  }
}

TEST_CASE("squeeze_excite rejects bad shapes") {
  Tensor x = Tensor::zeros({1, 8, 3, 3}), wr = Tensor::zeros({2, 8, 1, 1}), we = Tensor::zeros({8, 2, 1, 1});
  Tensor bad_b = Tensor::zeros({3});
  ops::SqueezeExciteParams p;
  CHECK_REJECTS(ops::squeeze_excite_ref(x, Tensor::zeros({2, 7, 1, 1}), nullptr, we, nullptr, p), "w_reduce");
  CHECK_REJECTS(ops::squeeze_excite_ref(x, wr, nullptr, Tensor::zeros({8, 3, 1, 1}), nullptr, p), "w_expand");
  CHECK_REJECTS(ops::squeeze_excite_ref(x, wr, &bad_b, we, nullptr, p), "b_reduce");
  CHECK_REJECTS(ops::squeeze_excite_ref(x, wr, nullptr, we, &bad_b, p), "b_expand");
  CHECK_REJECTS(ops::squeeze_excite_ref(Tensor::zeros({1, 8, 0, 3}), wr, nullptr, we, nullptr, p), "H, W");
  Tensor wrong = Tensor::zeros({1, 8, 3, 4});
  CHECK_REJECTS(ops::squeeze_excite_ref(x, wr, nullptr, we, nullptr, wrong, p), "output");
}

// ------------------------------------------------------------------ layernorm
TEST_CASE("layernorm_channels matches BiasFree_LayerNorm through to_3d/to_4d") {
  // (x - mu) / sqrt(var + eps) * w in fp32; PyTorch's fp32 mean/var carry ~1e-7 absolute
  // error that the division by sigma turns into ~1e-6 on O(1) outputs.
  const double rtol = 1e-5, atol = 5e-6;
  for (const char* name : {"ln_a", "ln_b", "ln_c"}) {
    const std::string n = name;
    Tensor x = G(n + "_x"), w = G(n + "_w");
    ops::LayerNormParams p;
    Tensor y = guarded(ops::layernorm_channels_output_shape(x.shape(), w.shape(), p),
                       [&](Tensor& out) { ops::layernorm_channels_ref(x, w, out, p); });
    ESM_CHECK_CLOSE(y, G(n + "_y"), rtol, atol, n);
    ESM_CHECK_CLOSE(ops::layernorm_channels(x, w), G(n + "_y"), rtol, atol, (n + " dispatch"));
  }
}

TEST_CASE("layernorm_channels rejects bad parameters") {
  Tensor x = Tensor::zeros({1, 4, 2, 2});
  ops::LayerNormParams p;
  CHECK_REJECTS(ops::layernorm_channels_ref(x, Tensor::zeros({5}), p), "weight");
  p.eps = -1.0f;
  CHECK_REJECTS(ops::layernorm_channels_ref(x, Tensor::zeros({4}), p), "eps");
  CHECK_REJECTS(ops::layernorm_channels_ref(Tensor::zeros({4, 2, 2}), Tensor::zeros({4}), ops::LayerNormParams{}),
                "x");
}

// ------------------------------------------------------------------ pixel shuffle
TEST_CASE("pixel_shuffle matches nn.PixelShuffle (r = 2, 4), with fused SiLU") {
  // Pure data movement: exact. Fused SiLU: libm exp vs PyTorch's vectorised exp, a few ulp.
  const double silu_rtol = 1e-6, silu_atol = 1e-7;
  for (auto c : {std::make_pair("ps2", 2), std::make_pair("ps4", 4)}) {
    const std::string n = c.first;
    Tensor x = G(n + "_x");
    ops::PixelShuffleParams p;
    p.upscale = c.second;
    Tensor y = guarded(ops::pixel_shuffle_output_shape(x.shape(), p),
                       [&](Tensor& out) { ops::pixel_shuffle_ref(x, out, p); });
    ESM_CHECK_CLOSE(y, G(n + "_y"), 0.0, 0.0, n);
    p.act = esm::Activation::SiLU;
    Tensor ys = guarded(ops::pixel_shuffle_output_shape(x.shape(), p),
                        [&](Tensor& out) { ops::pixel_shuffle(x, out, p); });
    ESM_CHECK_CLOSE(ys, G(n + "_silu"), silu_rtol, silu_atol, (n + " + SiLU"));
  }
}

TEST_CASE("pixel_shuffle rejects bad parameters") {
  ops::PixelShuffleParams p;
  p.upscale = 0;
  CHECK_REJECTS(ops::pixel_shuffle_output_shape(Shape{1, 8, 2, 2}, p), "upscale");
  p.upscale = 2;
  CHECK_REJECTS(ops::pixel_shuffle_output_shape(Shape{1, 6, 2, 2}, p), "upscale^2");
  CHECK_REJECTS(ops::pixel_shuffle_output_shape(Shape{8, 2, 2}, p), "x");
}

// ------------------------------------------------------------------ channel shuffle
TEST_CASE("channel_shuffle matches einops 'b (g d) h w -> b (d g) h w'") {
  // Data movement: exact.
  for (auto c : {std::make_pair("cs16", 8), std::make_pair("cs8", 8), std::make_pair("cs32", 8),
                 std::make_pair("cs12g4", 4)}) {
    const std::string n = c.first;
    Tensor x = G(n + "_x");
    ops::ChannelShuffleParams p;
    p.groups = c.second;
    Tensor y = guarded(ops::channel_shuffle_output_shape(x.shape(), p),
                       [&](Tensor& out) { ops::channel_shuffle_ref(x, out, p); });
    ESM_CHECK_CLOSE(y, G(n + "_y"), 0.0, 0.0, n);
    ESM_CHECK_CLOSE(ops::channel_shuffle(x, p), G(n + "_y"), 0.0, 0.0, (n + " dispatch"));
  }
  // C == groups: identity
  Tensor x = G("cs8_x");
  CHECK(same_values(ops::channel_shuffle(x), x));
  // [1, 16]: input channel g*2 + d -> output d*8 + g, e.g. in 1 (g 0, d 1) -> out 8
  Tensor t = Tensor::zeros({1, 16, 1, 1});
  for (int c = 0; c < 16; ++c) t.at({0, c, 0, 0}) = float(c);
  Tensor s = ops::channel_shuffle(t);
  CHECK(s.at({0, 8, 0, 0}) == 1.0f);
  CHECK(s.at({0, 1, 0, 0}) == 2.0f);
  CHECK(s.at({0, 15, 0, 0}) == 15.0f);
}

TEST_CASE("channel_shuffle rejects bad parameters") {
  ops::ChannelShuffleParams p;
  CHECK_REJECTS(ops::channel_shuffle_output_shape(Shape{1, 12, 2, 2}, p), "groups");
  p.groups = 0;
  CHECK_REJECTS(ops::channel_shuffle_output_shape(Shape{1, 8, 2, 2}, p), "groups");
  Tensor x = Tensor::zeros({1, 16, 2, 2});
  CHECK_REJECTS(ops::channel_shuffle_ref(x, x, ops::ChannelShuffleParams{}), "alias");
}

// ------------------------------------------------------------------ concat / crop / pad
TEST_CASE("concat matches torch.cat (rank 4 and 5, any dim)") {
  // Data movement: exact.
  struct Case {
    const char* name;
    std::vector<const char*> parts;
    int dim;
  };
  const std::vector<Case> cases = {{"cat4", {"a", "b", "c"}, 1},
                                   {"cat5", {"a", "b"}, 1},
                                   {"cat4d3", {"a", "b"}, -1},
                                   {"cat5d2", {"a", "b"}, 2}};
  for (const Case& c : cases) {
    const std::string n = c.name;
    std::vector<Tensor> xs;
    for (const char* part : c.parts) xs.push_back(G(n + "_" + part));
    ops::ConcatParams p;
    p.dim = c.dim;
    Tensor y = guarded(ops::concat_output_shape(xs, p), [&](Tensor& out) { ops::concat_ref(xs, out, p); });
    ESM_CHECK_CLOSE(y, G(n + "_y"), 0.0, 0.0, n);
    ESM_CHECK_CLOSE(ops::concat(xs, p), G(n + "_y"), 0.0, 0.0, (n + " dispatch"));
  }
}

TEST_CASE("crop copies a window (aggregation and up_refinement crops)") {
  // Data movement: exact.
  {
    Tensor x = G("crop5_x");
    Tensor y = guarded(Shape{1, 8, 6, 8, 10}, [&](Tensor& out) { ops::crop_ref(x, out, ops::CropParams{}); });
    ESM_CHECK_CLOSE(y, G("crop5_y"), 0.0, 0.0, "crop5 (start = zeros)");
  }
  {
    Tensor x = G("crop4_x");
    ops::CropParams p;
    p.start = {0, 0, 0, 0};
    ESM_CHECK_CLOSE(ops::crop(x, Shape{1, 16, 7, 11}, p), G("crop4_y"), 0.0, 0.0, "crop4");
  }
  {
    Tensor x = G("cropoff_x");
    ops::CropParams p;
    p.start = {1, 1, 2, 3};
    Tensor y = guarded(Shape{1, 3, 3, 4}, [&](Tensor& out) { ops::crop(x, out, p); });
    ESM_CHECK_CLOSE(y, G("cropoff_y"), 0.0, 0.0, "cropoff");
  }
}

TEST_CASE("concat and crop reject bad parameters") {
  ops::ConcatParams p;
  CHECK_REJECTS(ops::concat_output_shape(std::vector<Shape>{}, p), "empty");
  CHECK_REJECTS(ops::concat_output_shape({Shape{1, 2, 3, 4}, Shape{1, 2, 3, 5}}, p), "xs[1]");
  CHECK_REJECTS(ops::concat_output_shape({Shape{1, 2, 3, 4}, Shape{1, 2, 3}}, p), "rank");
  p.dim = 4;
  CHECK_REJECTS(ops::concat_output_shape({Shape{1, 2, 3, 4}}, p), "dim");
  ops::CropParams c;
  c.start = {0, 0, 2, 0};
  CHECK_REJECTS(ops::crop_output_shape(Shape{1, 2, 5, 5}, Shape{1, 2, 4, 5}, c), "start[2]");
  c.start = {0, 0, -1, 0};
  CHECK_REJECTS(ops::crop_output_shape(Shape{1, 2, 5, 5}, Shape{1, 2, 4, 5}, c), "start[2]");
  c.start = {0, 0};
  CHECK_REJECTS(ops::crop_output_shape(Shape{1, 2, 5, 5}, Shape{1, 2, 4, 5}, c), "start");
  CHECK_REJECTS(ops::crop_output_shape(Shape{1, 2, 5, 5}, Shape{1, 2, 4}, ops::CropParams{}), "rank");
}

TEST_CASE("pad2d matches F.pad (top/right like the KITTI convention, all sides with a value)") {
  // Data movement: exact.
  ops::Pad2dParams p;
  p.top = 3;
  p.right = 5;
  Tensor x = G("padtr_x");
  Tensor y = guarded(ops::pad2d_output_shape(x.shape(), p), [&](Tensor& out) { ops::pad2d_ref(x, out, p); });
  ESM_CHECK_CLOSE(y, G("padtr_y"), 0.0, 0.0, "padtr");
  ops::Pad2dParams q;
  q.left = 1;
  q.right = 2;
  q.top = 3;
  q.bottom = 4;
  q.value = 1.5f;
  ESM_CHECK_CLOSE(ops::pad2d(G("padall_x"), q), G("padall_y"), 0.0, 0.0, "padall");
}

TEST_CASE("pad2d rejects negative padding") {
  for (int side = 0; side < 4; ++side) {
    ops::Pad2dParams p;
    const char* names[] = {"top", "bottom", "left", "right"};
    (side == 0 ? p.top : side == 1 ? p.bottom : side == 2 ? p.left : p.right) = -1;
    CHECK_REJECTS(ops::pad2d_output_shape(Shape{1, 1, 4, 4}, p), names[side]);
  }
}

// ------------------------------------------------------------------ resize
TEST_CASE("resize (size=) matches F.interpolate, nearest and bilinear, bit for bit") {
  // Both exact: nearest copies values; bilinear reproduces PyTorch's coordinate precision,
  // weights and per-kernel operation order (channels-last kernel for C == 1, separable
  // kernel otherwise), so any difference is a semantic one.
  const double bil_rtol = 0.0, bil_atol = 0.0;
  struct Case {
    const char* name;
    int64_t oh, ow;
    ops::ResizeMode mode;
  };
  const std::vector<Case> cases = {
      {"near_up_odd", 15, 17, ops::ResizeMode::Nearest},    {"near_up2", 14, 18, ops::ResizeMode::Nearest},
      {"near_down", 7, 9, ops::ResizeMode::Nearest},         {"near_mixed", 13, 3, ops::ResizeMode::Nearest},
      {"near_x3", 9, 21, ops::ResizeMode::Nearest},          {"near_float", 74, 74, ops::ResizeMode::Nearest},
      {"bil_size_up", 15, 17, ops::ResizeMode::Bilinear},    {"bil_size_down", 7, 9, ops::ResizeMode::Bilinear},
      {"bil_size_mix", 4, 13, ops::ResizeMode::Bilinear},    {"bil_s15_size", 7, 10, ops::ResizeMode::Bilinear},
      {"bil_size_c3", 7, 10, ops::ResizeMode::Bilinear},     {"bil_hw1", 3, 4, ops::ResizeMode::Bilinear},
  };
  for (const Case& c : cases) {
    const std::string n = c.name;
    Tensor x = G(n + "_x");
    ops::ResizeParams p;
    p.out_h = c.oh;
    p.out_w = c.ow;
    p.mode = c.mode;
    Tensor y = guarded(ops::resize_output_shape(x.shape(), p), [&](Tensor& out) { ops::resize_ref(x, out, p); });
    const bool exact = c.mode == ops::ResizeMode::Nearest;
    ESM_CHECK_CLOSE(y, G(n + "_y"), exact ? 0.0 : bil_rtol, exact ? 0.0 : bil_atol, n);
    ESM_CHECK_CLOSE(ops::resize(x, p), G(n + "_y"), exact ? 0.0 : bil_rtol, exact ? 0.0 : bil_atol,
                    (n + " dispatch"));
  }
}

TEST_CASE("resize_scale (scale_factor=) matches F.interpolate, including non-integer factors") {
  const double bil_rtol = 0.0, bil_atol = 0.0;  // exact, as above
  struct Case {
    const char* name;
    double scale;
    ops::ResizeMode mode;
  };
  const std::vector<Case> cases = {
      {"bil_s2", 2.0, ops::ResizeMode::Bilinear},  {"bil_s4", 4.0, ops::ResizeMode::Bilinear},
      {"bil_s15", 1.5, ops::ResizeMode::Bilinear}, {"bil_s17", 1.7, ops::ResizeMode::Bilinear},
      {"bil_s05", 0.5, ops::ResizeMode::Bilinear}, {"near_s2", 2.0, ops::ResizeMode::Nearest},
      {"near_s23", 2.3, ops::ResizeMode::Nearest}, {"bil_s2c1", 2.0, ops::ResizeMode::Bilinear},
      {"bil_s4c1", 4.0, ops::ResizeMode::Bilinear}, {"bil_s2c1_big", 2.0, ops::ResizeMode::Bilinear},
  };
  for (const Case& c : cases) {
    const std::string n = c.name;
    Tensor x = G(n + "_x");
    Tensor y = guarded(ops::resize_scale_output_shape(x.shape(), c.scale, c.mode),
                       [&](Tensor& out) { ops::resize_scale_ref(x, out, c.scale, c.mode); });
    const bool exact = c.mode == ops::ResizeMode::Nearest;
    ESM_CHECK_CLOSE(y, G(n + "_y"), exact ? 0.0 : bil_rtol, exact ? 0.0 : bil_atol, n);
  }
  // The same input through scale_factor=1.5 and size=(7, 10): PyTorch uses 1/1.5 in the
  // first case and in/out (5/7, 7/10) in the second, and the outputs differ.
  Tensor x = G("bil_s15pair_x");
  ops::ResizeParams p;
  p.out_h = 7;
  p.out_w = 10;
  p.mode = ops::ResizeMode::Bilinear;
  Tensor by_scale = ops::resize_scale(x, 1.5);
  Tensor by_size = ops::resize(x, p);
  ESM_CHECK_CLOSE(by_scale, G("bil_s15pair_scale"), bil_rtol, bil_atol, "pair by scale");
  ESM_CHECK_CLOSE(by_size, G("bil_s15pair_size"), bil_rtol, bil_atol, "pair by size");
  CHECK_FALSE(same_values(by_scale, by_size));
}

TEST_CASE("resize rejects bad parameters") {
  ops::ResizeParams p;
  p.out_w = 4;
  CHECK_REJECTS(ops::resize_output_shape(Shape{1, 1, 4, 4}, p), "out_h");
  p.out_h = 4;
  p.out_w = -2;
  CHECK_REJECTS(ops::resize_output_shape(Shape{1, 1, 4, 4}, p), "out_w");
  p.out_w = 4;
  p.mode = static_cast<ops::ResizeMode>(7);
  CHECK_REJECTS(ops::resize_output_shape(Shape{1, 1, 4, 4}, p), "mode");
  CHECK_REJECTS(ops::resize_scale_output_shape(Shape{1, 1, 4, 4}, 0.0), "scale");
  CHECK_REJECTS(ops::resize_scale_output_shape(Shape{1, 1, 4, 4}, 0.1), "scale");
  CHECK_REJECTS(ops::resize_output_shape(Shape{1, 1, 0, 4}, ops::ResizeParams{2, 2, ops::ResizeMode::Nearest}), "H, W");
}

// ------------------------------------------------------------------ elementwise
TEST_CASE("binary add/mul match PyTorch broadcasting exactly") {
  // One fp32 rounding per element, as in PyTorch: exact.
  struct Case {
    const char* name;
    ops::BinaryOp op;
  };
  for (const Case& c : {Case{"add_same", ops::BinaryOp::Add}, Case{"mul_att", ops::BinaryOp::Mul},
                        Case{"add_low", ops::BinaryOp::Add}, Case{"mul_both", ops::BinaryOp::Mul},
                        Case{"mul_chan", ops::BinaryOp::Mul}}) {
    const std::string n = c.name;
    Tensor a = G(n + "_a"), b = G(n + "_b");
    Tensor y = guarded(ops::binary_output_shape(a.shape(), b.shape()),
                       [&](Tensor& out) { ops::binary_ref(a, b, out, c.op); });
    ESM_CHECK_CLOSE(y, G(n + "_y"), 0.0, 0.0, n);
    ESM_CHECK_CLOSE(ops::binary(a, b, c.op), G(n + "_y"), 0.0, 0.0, (n + " dispatch"));
  }
  // S variant in place: volume *= att (y aliases a, which has the output shape)
  Tensor vol = G("mul_att_a").clone();
  ops::binary(vol, G("mul_att_b"), vol, ops::BinaryOp::Mul);
  ESM_CHECK_CLOSE(vol, G("mul_att_y"), 0.0, 0.0, "mul_att in place");
  // add_inplace with and without broadcasting
  Tensor acc = G("add_same_a").clone();
  ops::add_inplace(acc, G("add_same_b"));
  ESM_CHECK_CLOSE(acc, G("add_same_y"), 0.0, 0.0, "add_inplace");
  Tensor acc2 = G("add_low_a").clone();
  ops::add_inplace(acc2, G("add_low_b"));
  ESM_CHECK_CLOSE(acc2, G("add_low_y"), 0.0, 0.0, "add_inplace broadcast");
  // scale (the final "* 4")
  Tensor x = G("scale4_x");
  Tensor y = guarded(x.shape(), [&](Tensor& out) { ops::scale_ref(x, out, 4.0f); });
  ESM_CHECK_CLOSE(y, G("scale4_y"), 0.0, 0.0, "scale4");
  ESM_CHECK_CLOSE(ops::scale(x, 4.0f), G("scale4_y"), 0.0, 0.0, "scale4 dispatch");
}

TEST_CASE("binary rejects shapes that do not broadcast") {
  CHECK_REJECTS(ops::binary_output_shape(Shape{2, 3, 4}, Shape{2, 5, 4}), "do not broadcast");
  Tensor a = Tensor::zeros({2, 3}), b = Tensor::zeros({2, 1});
  CHECK_REJECTS(ops::add_inplace(b, a), "does not broadcast to y");
  Tensor buf = Tensor::zeros({2, 3});
  Tensor row = buf.slice(0, 0, 1);  // [1, 3] sharing buf's first row: broadcast operand aliasing y
  CHECK_REJECTS(ops::binary(a, row, buf, ops::BinaryOp::Add), "alias");
  Tensor y = Tensor::zeros({3, 3});
  CHECK_REJECTS(ops::binary(a, b, y, ops::BinaryOp::Add), "output");
  CHECK_REJECTS(ops::binary(a, b, static_cast<ops::BinaryOp>(9)), "op");
}

// ------------------------------------------------------------------ cost volumes
TEST_CASE("gwc_volume matches build_gwc_volume (incl. max_disp > W)") {
  // Cg = 2: fp32 products, exact sum, /2: equal to PyTorch up to FMA contraction;
  // Cg = 4 (gwc_d): summation order differs by ~1 ulp.
  const double rtol = 1e-5, atol = 1e-6;
  struct Case {
    const char* name;
    int64_t D;
    int G;
  };
  for (const Case& c : {Case{"gwc_a", 12, 32}, Case{"gwc_b", 12, 32}, Case{"gwc_c", 24, 32}, Case{"gwc_d", 5, 4},
                        Case{"gwc_e", 48, 32}}) {
    const std::string n = c.name;
    Tensor fl = G(n + "_fl"), fr = G(n + "_fr");
    ops::GwcVolumeParams p;
    p.max_disp = c.D;
    p.groups = c.G;
    Tensor y = guarded(ops::gwc_volume_output_shape(fl.shape(), fr.shape(), p),
                       [&](Tensor& out) { ops::gwc_volume_ref(fl, fr, out, p); });
    ESM_CHECK_CLOSE(y, G(n + "_y"), rtol, atol, n);
    // borders are exactly 0
    for (int64_t d = 0; d < c.D; ++d)
      for (int64_t x = 0; x < std::min<int64_t>(d, fl.dim(3)); ++x) CHECK(y.at({0, 0, d, 0, x}) == 0.0f);
  }
  Tensor fl = G("gwc_b_fl"), fr = G("gwc_b_fr");
  ESM_CHECK_CLOSE(ops::gwc_volume(fl, fr, ops::GwcVolumeParams{12, 32}), G("gwc_b_y"), rtol, atol, "dispatch");
}

TEST_CASE("norm_corr_volume matches build_norm_correlation_volume (incl. zero pixels, max_disp > W)") {
  // Mean of C = 32..64 products of unit-norm features (|values| <= 1/C): fp32 norms and
  // sums in another order than PyTorch's, a few ulp of 1/C: rtol 1e-5 with atol 2e-8.
  const double rtol = 1e-5, atol = 2e-8;
  struct Case {
    const char* name;
    int64_t D;
  };
  for (const Case& c : {Case{"nc_a", 12}, Case{"nc_b", 12}, Case{"nc_c", 24}, Case{"nc_d", 48}}) {
    const std::string n = c.name;
    Tensor fl = G(n + "_fl"), fr = G(n + "_fr");
    ops::NormCorrVolumeParams p;
    p.max_disp = c.D;
    Tensor y = guarded(ops::norm_corr_volume_output_shape(fl.shape(), fr.shape(), p),
                       [&](Tensor& out) { ops::norm_corr_volume_ref(fl, fr, out, p); });
    ESM_CHECK_CLOSE(y, G(n + "_y"), rtol, atol, n);
    ESM_CHECK_CLOSE(ops::norm_corr_volume(fl, fr, p), G(n + "_y"), rtol, atol, (n + " dispatch"));
  }
  // the zero pixel of nc_a gives exact zeros
  Tensor y = ops::norm_corr_volume(G("nc_a_fl"), G("nc_a_fr"), ops::NormCorrVolumeParams{12, 1e-5f});
  for (int64_t d = 0; d <= 4; ++d) CHECK(y.at({0, 0, d, 1, 4}) == 0.0f);
}

TEST_CASE("cost volumes reject bad parameters") {
  Shape f{1, 64, 4, 8};
  ops::GwcVolumeParams g;
  CHECK_REJECTS(ops::gwc_volume_output_shape(f, f, g), "max_disp");
  g.max_disp = 12;
  g.groups = 7;
  CHECK_REJECTS(ops::gwc_volume_output_shape(f, f, g), "groups");
  g.groups = 0;
  CHECK_REJECTS(ops::gwc_volume_output_shape(f, f, g), "groups");
  g.groups = 32;
  CHECK_REJECTS(ops::gwc_volume_output_shape(f, Shape{1, 64, 4, 9}, g), "fr");
  ops::NormCorrVolumeParams nc;
  CHECK_REJECTS(ops::norm_corr_volume_output_shape(f, f, nc), "max_disp");
  nc.max_disp = 12;
  nc.eps = 0.0f;
  CHECK_REJECTS(ops::norm_corr_volume_output_shape(f, f, nc), "eps");
}

// ------------------------------------------------------------------ regression
TEST_CASE("regression_topk matches the reference's regression_topk (k = 2, 3)") {
  // softmax of two fp32 values and a 2-term weighted sum of indices <= 47:
  // exp implementations differ by an ulp; 1e-5 relative, 1e-5 absolute on O(10) outputs.
  const double rtol = 1e-5, atol = 1e-5;
  struct Case {
    const char* name;
    int k;
  };
  for (const Case& c : {Case{"tk_rand48", 2}, Case{"tk_rand24", 2}, Case{"tk_rand12", 2}, Case{"tk_ties48", 2},
                        Case{"tk_ties24", 2}, Case{"tk_ties17", 2}, Case{"tk_ties12", 2}, Case{"tk_ties64", 2},
                        Case{"tk_near48", 2}, Case{"tk_adv48", 2}, Case{"tk_k3", 3}}) {
    const std::string n = c.name;
    Tensor cost = G(n + "_cost");
    ops::TopkRegressionParams p;
    p.k = c.k;
    Tensor y = guarded(ops::regression_topk_output_shape(cost.shape(), p),
                       [&](Tensor& out) { ops::regression_topk_ref(cost, out, p); });
    ESM_CHECK_CLOSE(y, G(n + "_y"), rtol, atol, n);
    ESM_CHECK_CLOSE(ops::regression_topk(cost, p), G(n + "_y"), rtol, atol, (n + " dispatch"));
    // the selected indices, exactly (ties included)
    ESM_CHECK_CLOSE(ops::regression_topk_indices_ref(cost, p), G(n + "_idx"), 0.0, 0.0, (n + " indices"));
  }
}

TEST_CASE("sort_descending_like_torch reproduces torch.sort(descending=True) order on ties") {
  // Full permutations for exact ties (D = 12, 17, 24, 48, 64), near ties and the
  // heapsort fallback, compared index by index with torch.sort's output.
  for (const char* name : {"tk_ties12", "tk_ties17", "tk_ties24", "tk_ties48", "tk_ties64", "tk_near48",
                           "tk_adv48"}) {
    const std::string n = name;
    Tensor cost = G(n + "_cost"), order = G(n + "_order");
    const int64_t D = cost.dim(1), HW = cost.dim(2) * cost.dim(3);
    int64_t mismatches = 0;
    std::vector<int64_t> got(static_cast<std::size_t>(D));
    for (int64_t i = 0; i < HW; ++i) {
      ops::sort_descending_like_torch(cost.data<float>() + i, D, HW, got.data());
      for (int64_t j = 0; j < D; ++j)
        if (float(got[static_cast<std::size_t>(j)]) != order.data<float>()[j * HW + i]) ++mismatches;
    }
    INFO(n);
    CHECK(mismatches == 0);
  }
}

#if defined(__GLIBCXX__)
// torch.sort on CPU is libstdc++'s std::sort over (value, index) pairs (see regression.h);
// with libstdc++ available, compare the step-by-step reimplementation on many random
// tie-heavy inputs (sizes 1..130, few distinct values, NaNs, sorted and reversed runs).
TEST_CASE("sort_descending_like_torch equals libstdc++ std::sort with torch's comparator") {
  struct Item {
    float v;
    int64_t i;
  };
  auto before = [](const Item& a, const Item& b) { return (std::isnan(a.v) && !std::isnan(b.v)) || a.v > b.v; };
  uint64_t state = 12345;
  auto next = [&state]() {
    state = state * 6364136223846793005ull + 1442695040888963407ull;
    return static_cast<uint32_t>(state >> 33);
  };
  int64_t bad_cases = 0;
  for (int trial = 0; trial < 4000; ++trial) {
    const int64_t n = 1 + static_cast<int64_t>(next() % 130);
    const uint32_t levels = 1 + next() % 6;
    std::vector<float> v(static_cast<std::size_t>(n));
    for (auto& x : v) x = static_cast<float>(next() % levels);
    if (trial % 7 == 0) v[static_cast<std::size_t>(next() % n)] = NAN;
    if (trial % 11 == 0) std::sort(v.begin(), v.end());
    if (trial % 13 == 0) std::sort(v.begin(), v.end(), std::greater<float>());
    std::vector<Item> items(static_cast<std::size_t>(n));
    for (int64_t j = 0; j < n; ++j) items[static_cast<std::size_t>(j)] = {v[static_cast<std::size_t>(j)], j};
    std::sort(items.begin(), items.end(), before);
    std::vector<int64_t> got(static_cast<std::size_t>(n));
    ops::sort_descending_like_torch(v.data(), n, 1, got.data());
    for (int64_t j = 0; j < n; ++j)
      if (got[static_cast<std::size_t>(j)] != items[static_cast<std::size_t>(j)].i) {
        ++bad_cases;
        break;
      }
  }
  CHECK(bad_cases == 0);
}
#endif

TEST_CASE("regression_topk on flat costs: torch's tie order, not a stable one") {
  // All D costs equal. D <= 16 sorts by insertion (stable): indices 0, 1 -> 0.5.
  // D > 16 runs quicksort partitions first: torch.sort(descending=True) on CPU returns
  // these first two indices (read from PyTorch 1.13; see tk_ties*_order).
  struct Case {
    int64_t D;
    int64_t first, second;
  };
  for (const Case& c : {Case{12, 0, 1}, Case{16, 0, 1}, Case{17, 8, 16}, Case{24, 12, 23}, Case{48, 36, 25},
                        Case{64, 48, 33}}) {
    Tensor cost = Tensor::full({1, c.D, 1, 1}, 0.25f);
    Tensor idx = ops::regression_topk_indices_ref(cost, ops::TopkRegressionParams{});
    INFO("D = " << c.D);
    CHECK(idx.at({0, 0, 0, 0}) == float(c.first));
    CHECK(idx.at({0, 1, 0, 0}) == float(c.second));
    Tensor y = ops::regression_topk(cost);
    CHECK(y.at({0, 0, 0, 0}) == doctest::Approx(0.5 * double(c.first + c.second)).epsilon(1e-6));
  }
  // Heapsort fallback with a three-way tie for the maximum at 1, 24, 47: torch keeps 24 and 47.
  Tensor adv = G("tk_adv48_cost");
  Tensor idx = ops::regression_topk_indices_ref(adv, ops::TopkRegressionParams{});
  CHECK(idx.at({0, 0, 0, 2}) == 24.0f);
  CHECK(idx.at({0, 1, 0, 2}) == 47.0f);
  // NaN sorts first (torch's comparator)
  Tensor withnan = Tensor::from_vector({1, 4, 1, 1}, {1.0f, NAN, 3.0f, 2.0f});
  Tensor ni = ops::regression_topk_indices_ref(withnan, ops::TopkRegressionParams{});
  CHECK(ni.at({0, 0, 0, 0}) == 1.0f);
  CHECK(ni.at({0, 1, 0, 0}) == 2.0f);
}

TEST_CASE("regression_weighted matches disparity_regression (no softmax)") {
  // sum of D <= 48 fp32 products with |sum| up to ~100: PyTorch sums in fp32, we in
  // double; differences are a few fp32 ulps of the partial sums.
  const double rtol = 1e-5, atol = 2e-5;
  for (const char* name : {"rw24", "rw12", "rw48"}) {
    const std::string n = name;
    Tensor cost = G(n + "_cost");
    Tensor y = guarded(ops::regression_weighted_output_shape(cost.shape()),
                       [&](Tensor& out) { ops::regression_weighted_ref(cost, out); });
    ESM_CHECK_CLOSE(y, G(n + "_y"), rtol, atol, n);
    ESM_CHECK_CLOSE(ops::regression_weighted(cost), G(n + "_y"), rtol, atol, (n + " dispatch"));
  }
}

TEST_CASE("ops reject non-contiguous, non-float32 and undefined tensors") {
  Tensor big = Tensor::zeros({1, 8, 4, 6});
  Tensor view = big.slice(3, 1, 5);  // [1, 8, 4, 4], not contiguous
  CHECK_REJECTS(ops::pixel_shuffle(view), "contiguous");
  CHECK_REJECTS(ops::channel_shuffle(view), "contiguous");
  CHECK_REJECTS(ops::pad2d(view, ops::Pad2dParams{}), "contiguous");
  CHECK_REJECTS(ops::concat(std::vector<Tensor>{view, view}), "contiguous");
  Tensor half = Tensor::zeros({1, 8, 4, 4}, esm::DType::F16);
  CHECK_REJECTS(ops::resize_scale(half, 2.0), "float32");
  CHECK_REJECTS(ops::regression_weighted(Tensor()), "cost");  // shape [] is not [N, D, H, W]
  Tensor y = Tensor::zeros({1, 1, 4, 4});
  CHECK_REJECTS(ops::regression_weighted(Tensor(), y), "undefined");
  CHECK_REJECTS(ops::concat(std::vector<Tensor>{Tensor()}), "xs[0]");
}

TEST_CASE("regression ops reject bad parameters") {
  ops::TopkRegressionParams p;
  p.k = 0;
  CHECK_REJECTS(ops::regression_topk_output_shape(Shape{1, 12, 2, 2}, p), "k");
  p.k = 13;
  CHECK_REJECTS(ops::regression_topk_output_shape(Shape{1, 12, 2, 2}, p), "k");
  CHECK_REJECTS(ops::regression_topk_output_shape(Shape{1, 1, 12, 2, 2}, ops::TopkRegressionParams{}), "cost");
  CHECK_REJECTS(ops::regression_weighted_output_shape(Shape{1, 0, 2, 2}), "D");
  Tensor cost = Tensor::zeros({1, 12, 2, 2}), y = Tensor::zeros({1, 12, 2, 2});
  CHECK_REJECTS(ops::regression_weighted(cost, y), "output");
}
