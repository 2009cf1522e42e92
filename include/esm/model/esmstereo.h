// esm model: the ESMStereo network (all six variants).
//
// forward(left, right): normalised, padded images [1, 3, H, W] (H, W
// multiples of 32) -> the final disparity [1, H, W] in pixels (the last
// ESM output times 4). Layers are built once from a WeightStore with
// BatchNorm folded and activations fused.
//
// Data flow (cv = cost-volume scale, D = max_disp / cv):
//   features = backbone(image)                     5 maps at 1/2 .. 1/32
//   L, M: features = FeatUp(features)              [x4, x8, x16, x32]
//   stems = stem_2, stem_4 (, stem_8 (, stem_16))  of each image
//   match = desc(conv(cat(feature at 1/cv, last stem)))
//   S: att = semantic(features[3]); f2 = conv_f2(features[3]); f0 = conv_f0(features[0])
//   volume = gwc (32 groups) or norm-correlation of (match_left, match_right)
//   cost = aggregation_out(agg(stem(volume)))      [1, 1, D, H/cv, W/cv]
//   init = top-2 softmax regression (L) or sum_d cost[d] * d (S, M)
//   disparity = ESM upsampling steps(init), times 4
//
// With ctx.profiler set, the four parts of the paper's runtime breakdown
// are timed as stages (kStageFeatures .. kStageEsm, core/profile.h) and
// every convolution as a layer inside its stage.
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/model/esmstereo.h directly"
#endif

#include <array>
#include <map>
#include <memory>
#include <string>
#include <vector>

namespace esm {
namespace model {

struct ForwardOptions {
  // When defined, replaces the regressed initial disparity (a test hook to
  // run the ESM steps from the reference's own init). Shape [1, 1, H/cv, W/cv].
  Tensor init_disp;
};

class EsmStereoNet {
 public:
  EsmStereoNet(const WeightStore& ws, const ModelConfig& c)
      : cfg_(c), dims_(variant_dims(c)), backbone_(ws, dims_.backbone) {
    if (dims_.cv_scale == 4 || dims_.cv_scale == 8) feature_up_ = FeatUp(ws, dims_.cv_scale);
    stems_ = Stems(ws, dims_.num_stems);
    match_ = MatchingHead(ws);
    if (c.variant == Variant::S) {
      conv_f2_ = basic_conv(ws, "conv_f2", ConvKind::Conv2d, geom(3, 1, 1));
      conv_f0_ = basic_conv(ws, "conv_f0", ConvKind::Conv2d, geom(3, 1, 1));
      semantic_ = make_semantic(ws);
    }
    cost_ = CostStem(ws, c.cost, dims_.disparities);
    aggregation_ = Aggregation3d(ws, "aggregation_out");
    upsample_ = EsmUpsample(ws, c.variant);
  }

  const ModelConfig& config() const { return cfg_; }
  const VariantDims& dims() const { return dims_; }

  // Whether forward() runs the two feature branches side by side: with two
  // threads and a pair arena (Model::set_pair_parallel) each runs on its own
  // thread, the right one in ctx.pair_arena, which beats splitting every op
  // of both over two threads (docs/usage.md, "Threads"). Not while stages
  // are kept, timed or traced (those sinks are one thread's).
  static bool pairs(const RunContext& ctx) {
    return ctx.pair_arena != nullptr && !ctx.keeping() && ctx.profiler == nullptr && !in_parallel() &&
           num_threads() == 2 && !ops::conv_trace_on();
  }

  // left, right: [1, 3, H, W], normalised and padded. Taken by value: a
  // caller that moves them in (Model::infer, whose inputs live in the
  // arenas) lets each image's memory go once its branch has read it.
  Tensor forward(Tensor left, Tensor right, const RunContext& ctx, const ForwardOptions& opt = ForwardOptions()) const {
    check_input(left, "left");
    check_input(right, "right");
    ESM_REQUIRE(left.shape() == right.shape(), ErrorCode::ShapeMismatch, "left image ", left.shape().str(),
                " and right image ", right.shape().str(), " differ in size");
    const bool S = cfg_.variant == Variant::S;

    // Features.
    Profiler::Scope stage_timer(ctx.profiler, kStageFeatures, true);
    ctx.keep("input_left", left);
    ctx.keep("input_right", right);
    // This thread's feature lists, reused call after call (no allocation in
    // steady state); emptied before the pass ends.
    thread_local std::vector<Tensor> tl_fl, tl_fr, tl_sl, tl_sr;
    std::vector<Tensor>& fl = tl_fl;
    std::vector<Tensor>& fr = tl_fr;
    std::vector<Tensor>& sl = tl_sl;
    std::vector<Tensor>& sr = tl_sr;
    // Matching features at 1/cv: feature index 0 (L: 1/4), 1 (M: 1/8), 3 (S: 1/16).
    const std::size_t mi = cfg_.variant == Variant::L ? 0 : cfg_.variant == Variant::M ? 1 : 3;
    Tensor ml, mr;
    // One image's branch: backbone (+ FeatUp), stems, matching features.
    auto branch = [&](bool left_side, const RunContext& c, std::vector<Tensor>& f, std::vector<Tensor>& st,
                      Tensor& m) {
      Tensor& img = left_side ? left : right;
      const char* side = left_side ? "left" : "right";
      // Memory: the image is read by the backbone's first conv and the
      // stems only. Where only the last (smallest) stem is kept (S; the
      // right image), the stems run first and the backbone drops the image
      // after its first conv, before its peak. The left stem_2 of L and M
      // (read by the last ESM step) would outweigh the image there, so that
      // side runs the stems last.
      const bool stems_first = S || !left_side;
      // S reads only the last stem of each image (matching); L, M also the left stem_2.
      auto stems = [&]() {
        stems_.forward(img, c, st);
        if (!stems_first) img = Tensor();
        for (std::size_t i = 0; i < st.size(); ++i) {
          if (c.keeping()) c.keep(str_cat("stem_", side, "_", 2 << i), st[i]);
          if (i + 1 < st.size() && (S || !left_side)) st[i] = Tensor();
        }
      };
      if (stems_first) stems();
      // The backbone records its own timm-stage names; give it the arena (and profiler) only.
      RunContext bc;
      bc.arena = c.arena;
      bc.profiler = c.profiler;
      if (stems_first)
        backbone_.forward(std::move(img), bc, f);
      else
        backbone_.forward(img, bc, f);
      ESM_CHECK(f.size() == 5);
      keep_side(c, "feat", side, f);
      if (!S) {
        feature_up_.forward_in_place(f, c);
        keep_side(c, "featup", side, f);
      }
      // Memory: of the right image's features only the matching one is read from here on.
      if (!left_side)
        for (std::size_t i = 0; i < f.size(); ++i)
          if (i != mi) f[i] = Tensor();
      if (!stems_first) stems();
      m = match_.forward(f[mi], st.back(), c);
      if (c.keeping()) c.keep(str_cat("match_", side), m);
      if (!left_side) f.clear(), st.clear();
    };
    // The two branches are independent (pairs(): side by side or not).
    const bool pair = pairs(ctx);
    if (pair) {
      RunContext rc = ctx;
      rc.arena = ctx.pair_arena;
      const ops::ThreadSettings ts = ops::ThreadSettings::current();
      parallel_pair([&](int b) {
        const ops::ScopedThreadSettings same(ts);
        if (b == 0)
          branch(true, ctx, fl, sl, ml);
        else
          branch(false, rc, fr, sr, mr);
      });
    } else {
      branch(true, ctx, fl, sl, ml);
      branch(false, ctx, fr, sr, mr);
    }
    ESM_CHECK(fr.empty() && sr.empty());
    // Memory: drop every tensor the rest of the pass does not read, so the
    // arena can reuse it (the right image's features and stems, dropped in
    // its branch; S: stems and 1/32; M: x32; L: x16, x32, stems but stem_2).
    switch (cfg_.variant) {
      case Variant::S: sl.clear(), fl[4] = Tensor(); break;
      case Variant::M: sl.resize(1), fl[3] = Tensor(); break;
      case Variant::L: sl.resize(1), fl[2] = Tensor(), fl[3] = Tensor(); break;
    }

    Tensor att, f2, f0;
    if (S) {
      att = semantic_.forward(fl[3], ctx);
      ctx.keep("att", att.reshape(Shape{att.dim(0), att.dim(1), 1, att.dim(2), att.dim(3)}));
    }

    stage_timer.stop();

    // Cost volume and aggregation. The volume is built in chunks straight
    // into the stem conv's input (model/cost.h), so the cost-volume stage
    // includes the stem and agg convs; the whole raw volume is built only
    // to record it as a stage.
    if (ctx.keeping()) ctx.keep("volume", cost_.volume(ml, mr, ctx));
    Profiler::Scope volume_timer(ctx.profiler, kStageCostVolume, true);
    Tensor v = cost_.forward(ml, mr, att, ctx);
    ml = mr = att = Tensor();
    volume_timer.stop();
    ctx.keep("volume_agg", v);
    Profiler::Scope agg_timer(ctx.profiler, kStageAggregation, true);
    Tensor cost = aggregation_.forward(std::move(v), ctx);
    ctx.keep("cost", cost);

    // Initial disparity [1, 1, h, w].
    const Shape c4{cost.dim(0), cost.dim(2), cost.dim(3), cost.dim(4)};
    Tensor init = ctx.alloc_uninit(Shape{cost.dim(0), 1, cost.dim(3), cost.dim(4)});
    if (cfg_.variant == Variant::L) {
      ops::TopkRegressionParams p;
      p.k = 2;
      ops::regression_topk(cost.reshape(c4), init, p);
    } else {
      ops::regression_weighted(cost.reshape(c4), init);
    }
    cost = Tensor();
    ctx.keep("init_disp", init);
    if (opt.init_disp.defined()) {
      ESM_REQUIRE(opt.init_disp.shape() == init.shape(), ErrorCode::ShapeMismatch, "init_disp override has shape ",
                  opt.init_disp.shape().str(), ", expected ", init.shape().str());
      init = opt.init_disp.contiguous();
    }
    agg_timer.stop();

    Profiler::Scope esm_timer(ctx.profiler, kStageEsm, true);
    if (S) {
      f2 = conv_f2_.forward(fl[3], ctx);
      f0 = conv_f0_.forward(fl[0], ctx);
      ctx.keep("f2", f2);
      ctx.keep("f0", f0);
    }

    // ESM steps, wired per variant (follow the shapes, not the reference's argument names).
    std::array<EsmStepFeatures, 3> wires;
    std::size_t steps = 0;
    switch (cfg_.variant) {
      case Variant::L:  // fl = [x4, x8, x16, x32]
        wires[0] = {fl[0], fl[1], fl[0]}, wires[1] = {sl[0], fl[0], sl[0]}, steps = 2;
        break;
      case Variant::M:  // fl = [x4, x8, x16, x32]
        wires[0] = {fl[1], fl[2], fl[1]}, wires[1] = {fl[0], fl[1], fl[0]}, wires[2] = {sl[0], fl[0], sl[0]};
        steps = 3;
        break;
      case Variant::S:  // fl = [x2, x4, x8, x16, x32]
        wires[0] = {f2, f2, fl[2]}, wires[1] = {fl[1], fl[1], f0}, steps = 2;
        break;
    }
    ESM_CHECK(steps == upsample_.num_steps());
    fl.clear(), sl.clear(), f2 = f0 = Tensor();  // now held by `wires` only: each step's features die after it
    Tensor d = std::move(init);
    for (std::size_t i = 0; i < steps; ++i) {
      static const char* const kNames[3] = {"esm1", "esm2", "esm3"};
      const std::string name = kNames[i];
      d = upsample_.step(i).forward(d, wires[i], name, ctx);
      wires[i] = EsmStepFeatures();
      ctx.keep(name + "_disp", d);
    }

    Tensor out = ctx.alloc_uninit(Shape{d.dim(0), d.dim(2), d.dim(3)});
    ops::scale(d.reshape(out.shape()), out, 4.0f);
    ctx.keep("final", out);
    return out;
  }

 private:
  // Keeps f[i] as "<tag>_<side>_<i>" ("feat_left_0", ...) when stages are kept.
  static void keep_side(const RunContext& ctx, const char* tag, const char* side, const std::vector<Tensor>& f) {
    if (!ctx.keeping()) return;
    for (std::size_t i = 0; i < f.size(); ++i) ctx.keep(str_cat(tag, "_", side, "_", i), f[i]);
  }

  static void check_input(const Tensor& x, const char* which) {
    require_f32(x, 4, "ESMStereo", which);
    ESM_REQUIRE(x.dim(0) == 1 && x.dim(1) == 3, ErrorCode::ShapeMismatch, "ESMStereo: ", which,
                " image must be [1, 3, H, W], got ", x.shape().str());
    ESM_REQUIRE(x.dim(2) > 0 && x.dim(3) > 0 && x.dim(2) % 32 == 0 && x.dim(3) % 32 == 0,
                ErrorCode::ShapeMismatch, "ESMStereo: ", which, " image height and width must be positive multiples of 32, got ",
                x.shape().str(), " (pad first)");
  }

  ModelConfig cfg_;
  VariantDims dims_;
  Backbone backbone_;
  FeatUp feature_up_;
  Stems stems_;
  MatchingHead match_;
  ConvLayer conv_f2_, conv_f0_;
  ConvSeq semantic_;
  CostStem cost_;
  Aggregation3d aggregation_;
  EsmUpsample upsample_;
};

}  // namespace model
}  // namespace esm
