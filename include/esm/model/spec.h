// esm model: the parameter list of every ESMStereo variant.
//
// model_param_specs(config) gives each float32 state-dict entry (names
// without the `module.` prefix) with its shape, in the reference's
// state-dict order: modules in the order their constructors register them,
// a module's own parameters and buffers before its children's. BatchNorm
// `num_batches_tracked` counters (int64, unused at inference) are left out.
// BasicConvs built with bn=False still own a BatchNorm in the reference;
// its four tensors are listed (and ignored by the network).
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/model/spec.h directly"
#endif

#include <string>
#include <vector>

namespace esm {
namespace model {

// Channel widths and wiring constants of one variant.
struct VariantDims {
  int cv_scale = 4;     // cost volume at 1/cv_scale of the input
  int disparities = 48; // D = max_disp / cv_scale
  BackboneKind backbone = BackboneKind::EfficientNet_B2;
  int stem_channels[4] = {32, 48, 64, 0};  // stem_2, stem_4, stem_8, stem_16 (0 = absent)
  int num_stems = 2;
  int match_in = 96;    // channels into `conv` (feature + stem)
  int add_channel = 16; // aggregation widening step
};

inline VariantDims variant_dims(const ModelConfig& c) {
  validate_model_config(c);
  VariantDims d;
  switch (c.variant) {
    case Variant::L:
      d.cv_scale = 4;
      d.backbone = BackboneKind::EfficientNet_B2;
      d.num_stems = 2;
      d.stem_channels[0] = 32, d.stem_channels[1] = 48, d.stem_channels[2] = 0, d.stem_channels[3] = 0;
      d.match_in = 96;
      d.add_channel = 16;
      break;
    case Variant::M:
      d.cv_scale = 8;
      d.backbone = BackboneKind::EfficientNet_B2;
      d.num_stems = 3;
      d.stem_channels[0] = 32, d.stem_channels[1] = 48, d.stem_channels[2] = 64, d.stem_channels[3] = 0;
      d.match_in = 160;
      d.add_channel = 8;
      break;
    case Variant::S:
      d.cv_scale = 16;
      d.backbone = BackboneKind::MobileNetV2_100;
      d.num_stems = 4;
      d.stem_channels[0] = 16, d.stem_channels[1] = 24, d.stem_channels[2] = 32, d.stem_channels[3] = 40;
      d.match_in = 136;
      d.add_channel = 4;
      break;
  }
  ESM_CHECK(d.cv_scale == variant_cv_scale(c.variant));
  d.disparities = c.max_disp / d.cv_scale;
  return d;
}

// Appends entries in state-dict order.
class SpecBuilder {
 public:
  std::vector<TensorSpec> specs;

  void add(const std::string& name, const Shape& s) { specs.push_back(TensorSpec{name, s}); }
  void bn(const std::string& p, int64_t c) {
    add(p + ".weight", Shape{c});
    add(p + ".bias", Shape{c});
    add(p + ".running_mean", Shape{c});
    add(p + ".running_var", Shape{c});
  }
  void conv2d(const std::string& p, int64_t cin, int64_t cout, int64_t k, bool bias, int64_t groups = 1) {
    add(p + ".weight", Shape{cout, cin / groups, k, k});
    if (bias) add(p + ".bias", Shape{cout});
  }
  void deconv2d(const std::string& p, int64_t cin, int64_t cout, int64_t k) {
    add(p + ".weight", Shape{cin, cout, k, k});
  }
  void conv3d(const std::string& p, int64_t cin, int64_t cout, int64_t k) {
    add(p + ".weight", Shape{cout, cin, k, k, k});
  }
  void deconv3d(const std::string& p, int64_t cin, int64_t cout, int64_t k) {
    add(p + ".weight", Shape{cin, cout, k, k, k});
  }
  // BasicConv: `p.conv` (no bias) + `p.bn` (always registered).
  void basic2d(const std::string& p, int64_t cin, int64_t cout, int64_t k) {
    conv2d(p + ".conv", cin, cout, k, false);
    bn(p + ".bn", cout);
  }
  void basic_deconv2d(const std::string& p, int64_t cin, int64_t cout, int64_t k) {
    deconv2d(p + ".conv", cin, cout, k);
    bn(p + ".bn", cout);
  }
  void basic3d(const std::string& p, int64_t cin, int64_t cout, int64_t k) {
    conv3d(p + ".conv", cin, cout, k);
    bn(p + ".bn", cout);
  }
  void basic_deconv3d(const std::string& p, int64_t cin, int64_t cout, int64_t k) {
    deconv3d(p + ".conv", cin, cout, k);
    bn(p + ".bn", cout);
  }
  // Sequential(BasicConv(cin, c, 3), Conv2d(c, cout, 3, bias=False), BatchNorm2d(cout), act).
  void basic_conv_bn(const std::string& p, int64_t cin, int64_t c, int64_t cout) {
    basic2d(p + ".0", cin, c, 3);
    conv2d(p + ".1", c, cout, 3, false);
    bn(p + ".2", cout);
  }
};

// Conv2x(cin, cout, deconv=True, concat=True): deconv 4x4 then BasicConv(2 cout -> 2 cout).
inline void spec_conv2x(SpecBuilder& b, const std::string& p, int64_t cin, int64_t cout) {
  b.basic_deconv2d(p + ".conv1", cin, cout, 4);
  b.basic2d(p + ".conv2", cout * 2, cout * 2, 3);
}

// FeatUp for cv_scale 4 or 8 (chans = the backbone's five widths).
inline void spec_feature_up(SpecBuilder& b, const std::vector<int64_t>& ch, int cv_scale) {
  spec_conv2x(b, "feature_up.deconv32_16", ch[4], ch[3]);
  spec_conv2x(b, "feature_up.deconv16_8", ch[3] * 2, ch[2]);
  if (cv_scale == 8) b.basic2d("feature_up.conv8", ch[2] * 2, ch[2] * 2, 3);
  if (cv_scale == 4) {
    spec_conv2x(b, "feature_up.deconv8_4", ch[2] * 2, ch[1]);
    b.basic2d("feature_up.conv4", ch[1] * 2, ch[1] * 2, 3);
  }
}

// The 3D hourglass `aggregation(in, add)`.
inline void spec_aggregation(SpecBuilder& b, const std::string& p, int64_t in, int64_t add) {
  b.basic3d(p + ".conv1.0", in, in + add, 3);
  b.basic3d(p + ".conv1.1", in + add, in + add, 3);
  b.basic3d(p + ".conv2.0", in + add, in + 2 * add, 3);
  b.basic3d(p + ".conv2.1", in + 2 * add, in + 2 * add, 3);
  b.basic3d(p + ".conv3.0", in + 2 * add, in + 4 * add, 3);
  b.basic3d(p + ".conv3.1", in + 4 * add, in + 4 * add, 3);
  b.basic_deconv3d(p + ".conv3_up", in + 4 * add, in + 2 * add, 4);
  b.basic_deconv3d(p + ".conv2_up", in + 2 * add, in + add, 4);
  b.basic_deconv3d(p + ".conv1_up", in + add, 1, 4);
  b.basic3d(p + ".agg_0.0", 2 * in + 4 * add, in + 2 * add, 1);
  b.basic3d(p + ".agg_0.1", in + 2 * add, in + 2 * add, 3);
  b.basic3d(p + ".agg_1.0", 2 * in + 2 * add, in + add, 1);
  b.basic3d(p + ".agg_1.1", in + add, in + add, 3);
}

// The 2D hourglass `up_refinement(C, cf1, cf2)`.
inline void spec_up_refinement(SpecBuilder& b, const std::string& p, int64_t C, int64_t cf1, int64_t cf2) {
  b.basic2d(p + ".conv1.0", 1, C, 3);
  b.basic2d(p + ".conv1.1", C, C, 3);
  b.basic2d(p + ".conv2.0", C, C, 3);
  b.basic2d(p + ".conv2.1", C, C, 3);
  b.basic2d(p + ".conv3.0", C, C, 3);
  b.basic2d(p + ".conv3.1", C, C, 3);
  b.basic_deconv2d(p + ".conv3_up", C, C, 4);
  b.basic_deconv2d(p + ".conv2_up", C, C, 4);
  b.basic_deconv2d(p + ".conv1_up", C, 1, 4);
  b.basic2d(p + ".agg_0.0", 2 * C + cf1, C, 1);
  b.basic2d(p + ".agg_0.1", C, C, 3);
  b.basic2d(p + ".agg_1.0", 2 * C + cf2, C, 1);
  b.basic2d(p + ".agg_1.1", C, C, 3);
}

// SplitPointMlp(dim, ratio 2): Conv1x1(dim/2 -> dim) -> SiLU -> Conv1x1(dim -> dim/2).
inline void spec_split_mlp(SpecBuilder& b, const std::string& p, int64_t dim) {
  b.conv2d(p + ".fc.0", dim / 2, dim, 1, true);
  b.conv2d(p + ".fc.2", dim, dim / 2, 1, true);
}

inline void spec_smlayer(SpecBuilder& b, const std::string& p, int64_t dim) {
  b.add(p + ".norm1.body.weight", Shape{dim});
  b.add(p + ".norm2.body.weight", Shape{dim});
  b.conv2d(p + ".spatial", dim, dim, 7, true, dim);
  spec_split_mlp(b, p + ".mlp1", dim);
  spec_split_mlp(b, p + ".mlp2", dim);
}

inline void spec_fmblock(SpecBuilder& b, const std::string& p, int64_t dim) {
  spec_smlayer(b, p + ".net.0", dim);
  spec_smlayer(b, p + ".net.1", dim);
  b.conv2d(p + ".conv.0", dim, dim + 16, 3, true);
  b.conv2d(p + ".conv.2", dim + 16, dim, 1, true);
}

// One refinement step of an upsample module: dm{s}x, spx_{s}x, [to_feat,
// blocks,] upsampling{s}, tail{s}x, ref{s}x. `first` = the step with the
// ShuffleMixer blocks (its spx keeps C channels; later steps halve them).
struct EsmStepDims {
  std::string tag;  // "2", "4", "8"
  int64_t C = 32, cf1 = 96, cf2 = 48, n_feats = 16, upscale = 2;
  bool first = false;
};

inline void spec_esm_step(SpecBuilder& b, const std::string& p, const EsmStepDims& d) {
  const std::string t = d.tag;
  b.basic2d(p + ".dm" + t + "x.0", 1, d.C, 5);
  b.basic2d(p + ".dm" + t + "x.1", d.C, d.C, 3);
  b.basic2d(p + ".dm" + t + "x.2", d.C, d.C, 3);
  b.basic2d(p + ".dm" + t + "x.3", d.C, d.C, 1);
  b.basic_conv_bn(p + ".spx_" + t + "x", d.C + d.cf2, d.C, d.first ? d.C : d.C / 2);
  if (d.first) {
    b.conv2d(p + ".to_feat", d.C, d.n_feats, 3, false);
    spec_fmblock(b, p + ".blocks.0", d.n_feats);
    spec_fmblock(b, p + ".blocks.1", d.n_feats);
  }
  b.conv2d(p + ".upsampling" + t + ".0", d.n_feats, d.n_feats * d.upscale * d.upscale, 1, true);
  b.conv2d(p + ".tail" + t + "x", d.n_feats, 1, 3, true);
  spec_up_refinement(b, p + ".ref" + t + "x", d.C, d.cf1, d.cf2);
}

// The steps of the variant's upsample module, in order.
inline std::vector<EsmStepDims> esm_steps(Variant v) {
  std::vector<EsmStepDims> s;
  auto step = [&](const char* tag, int64_t C, int64_t cf1, int64_t cf2, int64_t nf, int64_t r, bool first) {
    EsmStepDims d;
    d.tag = tag, d.C = C, d.cf1 = cf1, d.cf2 = cf2, d.n_feats = nf, d.upscale = r, d.first = first;
    s.push_back(d);
  };
  switch (v) {
    case Variant::L:  // upsample4
      step("2", 32, 96, 48, 16, 2, true);
      step("4", 32, 48, 32, 16, 2, false);
      break;
    case Variant::M:  // upsample8
      step("2", 16, 240, 96, 8, 2, true);
      step("4", 16, 96, 24, 8, 2, false);
      step("8", 16, 24, 32, 8, 2, false);
      break;
    case Variant::S:  // upsample16
      step("2", 16, 32, 32, 8, 4, true);
      step("4", 16, 24, 24, 8, 4, false);
      break;
  }
  return s;
}

// Every float32 state-dict entry of the variant, in state-dict order.
inline std::vector<TensorSpec> model_param_specs(const ModelConfig& c) {
  const VariantDims d = variant_dims(c);
  SpecBuilder b;
  b.specs = backbone_param_specs(d.backbone);
  const std::vector<int64_t> ch = backbone_feature_channels(d.backbone);
  if (d.cv_scale == 4 || d.cv_scale == 8) spec_feature_up(b, ch, d.cv_scale);
  int64_t prev = 3;
  for (int i = 0; i < d.num_stems; ++i) {
    const std::string p = "stem_" + std::to_string(2 << i);
    const int64_t cs = d.stem_channels[i];
    b.basic_conv_bn(p, prev, cs, cs);
    prev = cs;
  }
  b.basic2d("conv", d.match_in, 64, 3);
  b.conv2d("desc", 64, 64, 1, true);
  const bool S = c.variant == Variant::S;
  if (S) {
    b.basic2d("conv_f2", 96, 32, 3);
    b.basic2d("conv_f0", 16, 24, 3);
  }
  if (c.cost == CostVolume::NormCorr) {
    if (S) {
      b.basic2d("semantic.0", 96, 32, 3);
      b.conv2d("semantic.1", 32, 8, 3, false);
    }
    b.basic3d("corr_stem", 1, 8, 3);
  } else {
    if (S) {
      b.basic2d("semantic.0", 96, 64, 3);
      b.conv2d("semantic.1", 64, 32, 3, false);
    }
    b.basic3d("group_stem", 32, 8, 3);
  }
  b.basic3d("agg", 8, 8, 3);
  for (const EsmStepDims& s : esm_steps(c.variant)) spec_esm_step(b, "upsample_module", s);
  spec_aggregation(b, "aggregation_out", 8, d.add_channel);
  return b.specs;
}

}  // namespace model
}  // namespace esm
