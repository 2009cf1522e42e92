"""Our own PyTorch definition of ESMStereo (all six variants).

The module tree (attribute names and registration order) is laid out so that
``state_dict()`` has exactly the keys, shapes and order of the public
reference implementation (github M2219/ESMStereo), which lets the released
checkpoints load with ``strict=True`` once the ``module.`` prefix of
``nn.DataParallel`` is stripped.

Public API
----------
build_model(variant, cost, maxdisp=192) -> ESMStereo
    variant in {'S', 'M', 'L'}, cost in {'gwc', 'nc'}.
ESMStereo.forward(left, right, train_status) -> list[Tensor]
    training: multi-scale list (finest first, each [B, H, W], times 4);
    eval: [final] ([B, H, W], times 4).
ESMStereo.forward_stages(left, right) -> dict[str, Tensor]
    every intermediate stage output (see ``STAGE_DOC`` below).
infer_variant_from_keys(keys) -> (variant, cost)
VARIANTS: the per-variant configuration table.
"""

from __future__ import annotations

import math
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = [
    "VARIANTS",
    "ESMStereo",
    "build_model",
    "infer_variant_from_keys",
    "STAGE_DOC",
]

# variant -> (backbone, cost-volume scale)
VARIANTS: Dict[str, Tuple[str, int]] = {
    "S": ("mobilenetv2_100", 16),
    "M": ("efficientnet_b2", 8),
    "L": ("efficientnet_b2", 4),
}
BACKBONE_CHANNELS = {
    "efficientnet_b2": [16, 24, 48, 120, 208],
    "mobilenetv2_100": [16, 24, 32, 96, 160],
}

STAGE_DOC = """
Stage names returned by ESMStereo.forward_stages (B = batch, s = cv scale):
  input_left, input_right           the network inputs [B,3,H,W]
  feat_{left,right}_{0..4}          backbone features at 1/2 .. 1/32
  featup_{left,right}_{0..3}        FeatUp outputs [x4, x8, x16, x32] (M, L)
  stem_{left,right}_{2,4,8,16}      image stems (16 only S; 8 only S, M)
  match_left, match_right           matching features (64 ch at 1/s)
  att                               S only: semantic(feat[3]).unsqueeze(2)
  f2, f0                            S only: conv_f2(feat[3]), conv_f0(feat[0])
  volume                            cost volume as built [B,G,D,H/s,W/s]
  volume_stem                       input of `agg` (after group/corr stem,
                                    including the att product in S)
  volume_agg                        after `agg`
  cost                              aggregation_out(...) [B,1,D,H/s,W/s]
  init_disp                         initial disparity [B,1,H/s,W/s]
  esm{k}_dm                         dm{N}x output          (k = 1, 2, ...)
  esm{k}_spx                        spx_{N}x output
  esm1_to_feat, esm1_blocks         first stage only: to_feat, after FMBlocks
  esm{k}_shuffle                    upsampling{N} output (1x1 conv ->
                                    pixel shuffle -> SiLU)
  esm{k}_tail                       tail{N}x output
  esm{k}_ref                        ref{N}x output (the residual)
  esm{k}_disp                       interp(previous disparity) + residual
  final                             eval output [B,H,W] (= 4 * last esm disp)
"""


# ---------------------------------------------------------------------------
# basic layers
# ---------------------------------------------------------------------------

class BasicConv(nn.Module):
    """conv (no bias) -> optional BN -> optional exact GELU.

    The BN module is always created (so its keys exist) even if unused."""

    def __init__(self, cin: int, cout: int, deconv: bool = False,
                 is_3d: bool = False, bn: bool = True, gelu: bool = True,
                 **conv_args) -> None:
        super().__init__()
        self.use_bn = bn
        self.gelu = gelu
        if is_3d:
            conv_cls = nn.ConvTranspose3d if deconv else nn.Conv3d
            bn_cls = nn.BatchNorm3d
        else:
            conv_cls = nn.ConvTranspose2d if deconv else nn.Conv2d
            bn_cls = nn.BatchNorm2d
        self.conv = conv_cls(cin, cout, bias=False, **conv_args)
        self.bn = bn_cls(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.conv(x)
        if self.use_bn:
            y = self.bn(y)
        if self.gelu:
            y = F.gelu(y)
        return y


class Conv2x(nn.Module):
    """Feature decoder step: deconv 4x4 s2 -> (nearest resize) -> concat -> conv."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.conv1 = BasicConv(cin, cout, True, False, kernel_size=4, stride=2, padding=1)
        self.conv2 = BasicConv(cout * 2, cout * 2, False, False, kernel_size=3, stride=1, padding=1)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        up = self.conv1(x)
        if up.shape != skip.shape:
            up = F.interpolate(up, size=(skip.shape[-2], skip.shape[-1]), mode="nearest")
        return self.conv2(torch.cat((up, skip), 1))


def _init_like_reference(module: nn.Module) -> None:
    """He-style normal init used by the reference for its FeatUp module."""
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.Conv3d)):
            fan_out = m.out_channels
            for k in m.kernel_size:
                fan_out *= k
            m.weight.data.normal_(0.0, math.sqrt(2.0 / fan_out))
        elif isinstance(m, (nn.BatchNorm2d, nn.BatchNorm3d)):
            m.weight.data.fill_(1.0)
            m.bias.data.zero_()


# ---------------------------------------------------------------------------
# backbone
# ---------------------------------------------------------------------------

class Feature(nn.Module):
    """timm backbone: conv_stem -> bn1 (BN + act) -> ReLU6 -> stages.

    Stage slices [0:1], [1:2], [2:3], [3:5], [5:6] give 1/2 .. 1/32."""

    def __init__(self, backbone: str) -> None:
        super().__init__()
        import timm  # local import: only needed when building the model

        if backbone not in BACKBONE_CHANNELS:
            raise ValueError(f"unknown backbone {backbone!r}")
        net = timm.create_model(backbone, pretrained=False, features_only=True)
        self.backbone = backbone
        self.chans = list(BACKBONE_CHANNELS[backbone])
        self.conv_stem = net.conv_stem
        self.bn1 = net.bn1
        self.act1 = nn.ReLU6()
        bounds = [0, 1, 2, 3, 5, 6]
        for i in range(5):
            stages = [net.blocks[j] for j in range(bounds[i], bounds[i + 1])]
            setattr(self, f"block{i}", nn.Sequential(*stages))

    def forward(self, x: torch.Tensor) -> List[torch.Tensor]:
        y = self.act1(self.bn1(self.conv_stem(x)))
        outs = []
        for i in range(5):
            y = getattr(self, f"block{i}")(y)
            outs.append(y)
        return outs


class FeatUp(nn.Module):
    """Top-down decoder of the backbone features down to the volume scale."""

    def __init__(self, chans: Sequence[int], vol_size: int) -> None:
        super().__init__()
        self.v = vol_size
        c = list(chans)
        self.deconv32_16 = Conv2x(c[4], c[3])
        if vol_size == 16:
            self.conv16 = BasicConv(c[3] * 2, c[2] * 2, kernel_size=3, stride=1, padding=1)
        if vol_size in (8, 4):
            self.deconv16_8 = Conv2x(c[3] * 2, c[2])
        if vol_size == 8:
            self.conv8 = BasicConv(c[2] * 2, c[2] * 2, kernel_size=3, stride=1, padding=1)
        if vol_size == 4:
            self.deconv8_4 = Conv2x(c[2] * 2, c[1])
            self.conv4 = BasicConv(c[1] * 2, c[1] * 2, kernel_size=3, stride=1, padding=1)
        _init_like_reference(self)

    def run(self, feats: List[torch.Tensor]) -> List[torch.Tensor]:
        f2, f4, f8, f16, f32 = feats
        f16 = self.deconv32_16(f32, f16)
        if self.v == 16:
            f16 = self.conv16(f16)
        if self.v in (8, 4):
            f8 = self.deconv16_8(f16, f8)
        if self.v == 8:
            f8 = self.conv8(f8)
        if self.v == 4:
            f4 = self.conv4(self.deconv8_4(f8, f4))
        return [f4, f8, f16, f32]

    def forward(self, feat_l: List[torch.Tensor], feat_r: List[torch.Tensor]
                ) -> Tuple[List[torch.Tensor], List[torch.Tensor]]:
        return self.run(feat_l), self.run(feat_r)


# ---------------------------------------------------------------------------
# ShuffleMixer blocks
# ---------------------------------------------------------------------------

class _BiasFreeLN(nn.Module):
    """LayerNorm over the last dim, weight only, mean subtracted."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mu = x.mean(-1, keepdim=True)
        var = x.var(-1, keepdim=True, unbiased=False)
        return (x - mu) / torch.sqrt(var + 1e-5) * self.weight


class ChannelLayerNorm(nn.Module):
    """Per-pixel LayerNorm over channels of an NCHW tensor."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.body = _BiasFreeLN(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        tokens = x.permute(0, 2, 3, 1).reshape(b, h * w, c)
        return self.body(tokens).reshape(b, h, w, c).permute(0, 3, 1, 2)


class SplitPointMlp(nn.Module):
    """MLP on the first channel half, concat, then channel shuffle (g = 8)."""

    def __init__(self, dim: int, mlp_ratio: int = 2) -> None:
        super().__init__()
        half = dim // 2
        hidden = int(half * mlp_ratio)
        self.fc = nn.Sequential(
            nn.Conv2d(half, hidden, 1, 1, 0),
            nn.SiLU(),
            nn.Conv2d(hidden, half, 1, 1, 0),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a, b = x.chunk(2, dim=1)
        y = torch.cat([self.fc(a), b], dim=1)
        n, c, h, w = y.shape
        g = 8
        # b (g d) h w -> b (d g) h w
        return y.reshape(n, g, c // g, h, w).transpose(1, 2).reshape(n, c, h, w)


class SMLayer(nn.Module):
    def __init__(self, dim: int, kernel_size: int, mlp_ratio: int = 2) -> None:
        super().__init__()
        self.norm1 = ChannelLayerNorm(dim)
        self.norm2 = ChannelLayerNorm(dim)
        self.spatial = nn.Conv2d(dim, dim, kernel_size, 1, kernel_size // 2, groups=dim)
        self.mlp1 = SplitPointMlp(dim, mlp_ratio)
        self.mlp2 = SplitPointMlp(dim, mlp_ratio)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.mlp1(self.norm1(x)) + x
        x = self.spatial(x)  # no residual around the depthwise conv
        return self.mlp2(self.norm2(x)) + x


class FMBlock(nn.Module):
    def __init__(self, dim: int, kernel_size: int = 7, mlp_ratio: int = 2) -> None:
        super().__init__()
        self.net = nn.Sequential(SMLayer(dim, kernel_size, mlp_ratio),
                                 SMLayer(dim, kernel_size, mlp_ratio))
        self.conv = nn.Sequential(
            nn.Conv2d(dim, dim + 16, 3, 1, 1),
            nn.SiLU(),
            nn.Conv2d(dim + 16, dim, 1, 1, 0),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.net(x) + x
        return self.conv(x) + x


# ---------------------------------------------------------------------------
# 3D hourglass and 2D refinement hourglass
# ---------------------------------------------------------------------------

def _bc3(cin: int, cout: int, k: int = 3, s: int = 1, p: int = 1) -> BasicConv:
    return BasicConv(cin, cout, is_3d=True, kernel_size=k, stride=s, padding=p)


class Aggregation(nn.Module):
    """3D hourglass: three stride-2 levels, transposed convs back up."""

    def __init__(self, cin: int, add: int) -> None:
        super().__init__()
        c1, c2, c3 = cin + add, cin + 2 * add, cin + 4 * add
        self.conv1 = nn.Sequential(_bc3(cin, c1, s=2), _bc3(c1, c1))
        self.conv2 = nn.Sequential(_bc3(c1, c2, s=2), _bc3(c2, c2))
        self.conv3 = nn.Sequential(_bc3(c2, c3, s=2), _bc3(c3, c3))
        self.conv3_up = BasicConv(c3, c2, deconv=True, is_3d=True, kernel_size=4, stride=2, padding=1)
        self.conv2_up = BasicConv(c2, c1, deconv=True, is_3d=True, kernel_size=4, stride=2, padding=1)
        self.conv1_up = BasicConv(c1, 1, deconv=True, is_3d=True, bn=False, gelu=False,
                                  kernel_size=4, stride=2, padding=1)
        self.agg_0 = nn.Sequential(_bc3(cin + c3, c2, k=1, p=0), _bc3(c2, c2))
        self.agg_1 = nn.Sequential(_bc3(cin + c2, c1, k=1, p=0), _bc3(c1, c1))

    @staticmethod
    def _crop_to(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
        return x[:, :, :ref.shape[2], :ref.shape[3], :ref.shape[4]]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        l1 = self.conv1(x)
        l2 = self.conv2(l1)
        l3 = self.conv3(l2)
        l2 = self.agg_0(torch.cat((self._crop_to(self.conv3_up(l3), l2), l2), 1))
        l1 = self.agg_1(torch.cat((self._crop_to(self.conv2_up(l2), l1), l1), 1))
        return self.conv1_up(l1)


def _bc2(cin: int, cout: int, k: int = 3, s: int = 1, p: int = 1) -> BasicConv:
    return BasicConv(cin, cout, kernel_size=k, stride=s, padding=p)


class UpRefinement(nn.Module):
    """2D hourglass on a disparity residual with two image-feature skips."""

    def __init__(self, c: int, cf1: int, cf2: int) -> None:
        super().__init__()
        self.conv1 = nn.Sequential(_bc2(1, c, s=2), _bc2(c, c))
        self.conv2 = nn.Sequential(_bc2(c, c, s=2), _bc2(c, c))
        self.conv3 = nn.Sequential(_bc2(c, c, s=2), _bc2(c, c))
        self.conv3_up = BasicConv(c, c, deconv=True, kernel_size=4, stride=2, padding=1)
        self.conv2_up = BasicConv(c, c, deconv=True, kernel_size=4, stride=2, padding=1)
        self.conv1_up = BasicConv(c, 1, deconv=True, bn=False, gelu=False,
                                  kernel_size=4, stride=2, padding=1)
        self.agg_0 = nn.Sequential(_bc2(2 * c + cf1, c, k=1, p=0), _bc2(c, c))
        self.agg_1 = nn.Sequential(_bc2(2 * c + cf2, c, k=1, p=0), _bc2(c, c))

    def forward(self, disp: torch.Tensor, feat_a: torch.Tensor, feat_b: torch.Tensor) -> torch.Tensor:
        """feat_a joins at the 1/4 level of the hourglass (cf1 channels),
        feat_b at the 1/2 level (cf2 channels)."""
        l1 = self.conv1(disp)
        l2 = self.conv2(l1)
        l3 = self.conv3(l2)
        up3 = self.conv3_up(l3)[:, :l2.shape[1], :l2.shape[2], :l2.shape[3]]
        l2 = self.agg_0(torch.cat((up3, l2, feat_a), 1))
        l1 = self.agg_1(torch.cat((self.conv2_up(l2), l1, feat_b), 1))
        return self.conv1_up(l1)


# ---------------------------------------------------------------------------
# ESM upsampling stages
# ---------------------------------------------------------------------------

def _dm(c: int) -> nn.Sequential:
    # 5x5 pad 1 shrinks by 2, the final 1x1 pad 1 grows back by 2
    return nn.Sequential(_bc2(1, c, k=5, p=1), _bc2(c, c), _bc2(c, c), _bc2(c, c, k=1, p=1))


def _spx(c: int, guide_ch: int, cout: int) -> nn.Sequential:
    return nn.Sequential(_bc2(c + guide_ch, c),
                         nn.Conv2d(c, cout, 3, 1, 1, bias=False),
                         nn.BatchNorm2d(cout), nn.GELU())


# Per-variant layout of the ESM stages.  For each stage: level name N (the
# attribute suffix), hourglass width C, and the channel counts of the spx
# guide feature and of the two refinement skips (cf1, cf2).
_ESM_LAYOUT = {
    # vol scale: (n_feats, pixel-shuffle / interp factor, stages)
    16: (8, 4, [(2, 16, 32, 32, 32), (4, 16, 24, 24, 24)]),
    8: (8, 2, [(2, 16, 96, 240, 96), (4, 16, 24, 96, 24), (8, 16, 32, 24, 32)]),
    4: (16, 2, [(2, 32, 48, 96, 48), (4, 32, 32, 48, 32)]),
}


class ESMUpsampler(nn.Module):
    """The chain of ESM stages (the reference's upsample4/8/16 modules).

    forward(init_disp, guides, ref_feats) where, for stage k, guides[k] is
    the image feature concatenated before spx (at the stage's input
    resolution) and ref_feats[k] = (feat_a, feat_b) are the refinement skips.
    Returns the stage disparities, coarse to fine."""

    def __init__(self, vol_size: int) -> None:
        super().__init__()
        n_feats, r, stages = _ESM_LAYOUT[vol_size]
        self.r = r
        self.levels = [s[0] for s in stages]
        for k, (n, c, guide_ch, cf1, cf2) in enumerate(stages):
            setattr(self, f"dm{n}x", _dm(c))
            if k == 0:
                setattr(self, f"spx_{n}x", _spx(c, guide_ch, c))
                self.to_feat = nn.Conv2d(c, n_feats, 3, 1, 1, bias=False)
                self.blocks = nn.Sequential(FMBlock(n_feats, 7, 2), FMBlock(n_feats, 7, 2))
            else:
                setattr(self, f"spx_{n}x", _spx(c, guide_ch, c // 2))
            setattr(self, f"upsampling{n}", nn.Sequential(
                nn.Conv2d(n_feats, n_feats * r * r, 1, 1, 0),
                nn.PixelShuffle(r),
                nn.SiLU()))
            setattr(self, f"tail{n}x", nn.Conv2d(n_feats, 1, 3, 1, 1))
            setattr(self, f"ref{n}x", UpRefinement(c, cf1, cf2))

    def forward(self, init_disp: torch.Tensor, guides: Sequence[torch.Tensor],
                ref_feats: Sequence[Tuple[torch.Tensor, torch.Tensor]],
                rec: Optional[Dict[str, torch.Tensor]] = None) -> List[torch.Tensor]:
        def keep(name: str, t: torch.Tensor) -> None:
            if rec is not None:
                rec[name] = t.detach().clone()

        disp = init_disp
        outs: List[torch.Tensor] = []
        for k, n in enumerate(self.levels):
            tag = f"esm{k + 1}"
            x = getattr(self, f"dm{n}x")(disp)
            keep(tag + "_dm", x)
            x = getattr(self, f"spx_{n}x")(torch.cat((x, guides[k]), 1))
            keep(tag + "_spx", x)
            if k == 0:
                x = self.to_feat(x)
                keep(tag + "_to_feat", x)
                x = self.blocks(x)
                keep(tag + "_blocks", x)
            x = getattr(self, f"upsampling{n}")(x)
            keep(tag + "_shuffle", x)
            x = getattr(self, f"tail{n}x")(x)
            keep(tag + "_tail", x)
            x = getattr(self, f"ref{n}x")(x, ref_feats[k][0], ref_feats[k][1])
            keep(tag + "_ref", x)
            disp = F.interpolate(disp, scale_factor=self.r, mode="bilinear", align_corners=False) + x
            keep(tag + "_disp", disp)
            outs.append(disp)
        return outs


# ---------------------------------------------------------------------------
# cost volumes and regression
# ---------------------------------------------------------------------------

def gwc_volume(fl: torch.Tensor, fr: torch.Tensor, ndisp: int, groups: int) -> torch.Tensor:
    """C[g,d,y,x] = mean_{c in g} fl[c,y,x] * fr[c,y,x-d]; 0 where x < d."""
    b, c, h, w = fl.shape
    vol = fl.new_zeros([b, groups, ndisp, h, w])
    for d in range(ndisp):
        if d == 0:
            vol[:, :, 0] = (fl * fr).view(b, groups, c // groups, h, w).mean(dim=2)
        elif d < w:
            prod = fl[:, :, :, d:] * fr[:, :, :, :-d]
            vol[:, :, d, :, d:] = prod.view(b, groups, c // groups, h, w - d).mean(dim=2)
    return vol.contiguous()


def _unit(f: torch.Tensor) -> torch.Tensor:
    return f / (torch.norm(f, 2, 1, True) + 1e-05)


def norm_corr_volume(fl: torch.Tensor, fr: torch.Tensor, ndisp: int) -> torch.Tensor:
    """1-channel normalised correlation volume; 0 where x < d."""
    b, c, h, w = fl.shape
    vol = fl.new_zeros([b, 1, ndisp, h, w])
    for d in range(ndisp):
        if d == 0:
            vol[:, :, 0] = torch.mean(_unit(fl) * _unit(fr), dim=1, keepdim=True)
        elif d < w:
            vol[:, :, d, :, d:] = torch.mean(_unit(fl[:, :, :, d:]) * _unit(fr[:, :, :, :-d]),
                                             dim=1, keepdim=True)
    return vol.contiguous()


def regression_weighted_sum(cost: torch.Tensor) -> torch.Tensor:
    """sum_d cost[d] * d on the raw cost [B,D,H,W] -> [B,1,H,W]."""
    d = cost.shape[1]
    idx = torch.arange(0, d, dtype=cost.dtype, device=cost.device).view(1, d, 1, 1)
    return torch.sum(cost * idx, 1, keepdim=False).unsqueeze(1)


def regression_top2(cost: torch.Tensor, k: int = 2) -> torch.Tensor:
    """softmax over the k largest costs, weighted sum of their indices."""
    b, d, h, w = cost.shape
    samples = torch.arange(0, d, dtype=cost.dtype, device=cost.device)
    samples = samples.view(1, d, 1, 1).repeat(b, 1, h, w)
    _, order = cost.sort(1, True)
    top = order[:, :k]
    prob = F.softmax(torch.gather(cost, 1, top), 1)
    return torch.sum(torch.gather(samples, 1, top) * prob, dim=1, keepdim=True)


# ---------------------------------------------------------------------------
# the network
# ---------------------------------------------------------------------------

def _stem(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(_bc2(cin, cout, s=2),
                         nn.Conv2d(cout, cout, 3, 1, 1, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU())


class ESMStereo(nn.Module):
    def __init__(self, maxdisp: int = 192, gwc: bool = True, norm_correlation: bool = False,
                 backbone: str = "efficientnet_b2", cv_scale: int = 4) -> None:
        super().__init__()
        if gwc == norm_correlation:
            raise ValueError("choose exactly one of gwc / norm_correlation")
        if cv_scale not in (4, 8, 16):
            raise ValueError("cv_scale must be 4, 8 or 16")
        self.maxdisp = maxdisp
        self.vol_size = cv_scale
        self.gwc = gwc
        self.norm_correlation = norm_correlation
        self.backbone = backbone

        self.feature = Feature(backbone)
        if cv_scale in (4, 8):
            self.feature_up = FeatUp(self.feature.chans, cv_scale)

        stem_ch = {4: [3, 32, 48], 8: [3, 32, 48, 64], 16: [3, 16, 24, 32, 40]}[cv_scale]
        self.stem_levels = [2 ** (i + 1) for i in range(len(stem_ch) - 1)]
        for i, lvl in enumerate(self.stem_levels):
            setattr(self, f"stem_{lvl}", _stem(stem_ch[i], stem_ch[i + 1]))

        match_in = {4: 96, 8: 160, 16: 136}[cv_scale]
        self.conv = BasicConv(match_in, 64, kernel_size=3, padding=1, stride=1)
        self.desc = nn.Conv2d(64, 64, kernel_size=1, padding=0, stride=1)
        if cv_scale == 16:
            self.conv_f2 = BasicConv(96, 32, kernel_size=3, padding=1, stride=1)
            self.conv_f0 = BasicConv(16, 24, kernel_size=3, padding=1, stride=1)

        red = 8
        if norm_correlation:
            if cv_scale == 16:
                self.semantic = nn.Sequential(_bc2(96, 32), nn.Conv2d(32, 8, 3, 1, 1, bias=False))
            self.corr_stem = _bc3(1, red)
        if gwc:
            if cv_scale == 16:
                self.semantic = nn.Sequential(_bc2(96, 64), nn.Conv2d(64, 32, 3, 1, 1, bias=False))
            self.num_groups = 32
            self.group_stem = _bc3(self.num_groups, red)
        self.agg = _bc3(red, red)
        self.upsample_module = ESMUpsampler(cv_scale)
        self.aggregation_out = Aggregation(red, {4: 16, 8: 8, 16: 4}[cv_scale])

    # -- core ---------------------------------------------------------------
    def _run(self, left: torch.Tensor, right: torch.Tensor,
             rec: Optional[Dict[str, torch.Tensor]] = None) -> List[torch.Tensor]:
        def keep(name: str, t: torch.Tensor) -> None:
            if rec is not None:
                rec[name] = t.detach().clone()

        keep("input_left", left)
        keep("input_right", right)
        fl = self.feature(left)
        fr = self.feature(right)
        for i in range(5):
            keep(f"feat_left_{i}", fl[i])
            keep(f"feat_right_{i}", fr[i])
        if self.vol_size in (4, 8):
            fl, fr = self.feature_up(fl, fr)
            for i in range(4):
                keep(f"featup_left_{i}", fl[i])
                keep(f"featup_right_{i}", fr[i])

        stems_l: Dict[int, torch.Tensor] = {}
        stems_r: Dict[int, torch.Tensor] = {}
        xl, xr = left, right
        for lvl in self.stem_levels:
            m = getattr(self, f"stem_{lvl}")
            xl, xr = m(xl), m(xr)
            stems_l[lvl], stems_r[lvl] = xl, xr
            keep(f"stem_left_{lvl}", xl)
            keep(f"stem_right_{lvl}", xr)

        # matching features: feature at the volume scale ++ deepest stem
        src = {4: 0, 8: 1, 16: 3}[self.vol_size]
        deep = self.stem_levels[-1]
        ml = self.desc(self.conv(torch.cat((fl[src], stems_l[deep]), 1)))
        mr = self.desc(self.conv(torch.cat((fr[src], stems_r[deep]), 1)))
        keep("match_left", ml)
        keep("match_right", mr)

        ndisp = self.maxdisp // self.vol_size
        att = None
        if self.vol_size == 16:
            att = self.semantic(fl[3]).unsqueeze(2)
            keep("att", att)
        if self.norm_correlation:
            vol = norm_corr_volume(ml, mr, ndisp)
            keep("volume", vol)
            vol = self.corr_stem(vol)
            if att is not None:
                vol = vol * att
        else:
            vol = gwc_volume(ml, mr, ndisp, self.num_groups)
            keep("volume", vol)
            if att is not None:
                vol = vol * att
            vol = self.group_stem(vol)
        keep("volume_stem", vol)
        vol = self.agg(vol)
        keep("volume_agg", vol)
        cost = self.aggregation_out(vol)
        keep("cost", cost)

        if self.vol_size == 4:
            init = regression_top2(cost.squeeze(1), 2)
            guides = [fl[0], stems_l[2]]
            refs = [(fl[1], fl[0]), (fl[0], stems_l[2])]
        elif self.vol_size == 8:
            init = regression_weighted_sum(cost.squeeze(1))
            guides = [fl[1], fl[0], stems_l[2]]
            refs = [(fl[2], fl[1]), (fl[1], fl[0]), (fl[0], stems_l[2])]
        else:
            init = regression_weighted_sum(cost.squeeze(1))
            f2 = self.conv_f2(fl[3])
            f0 = self.conv_f0(fl[0])
            keep("f2", f2)
            keep("f0", f0)
            guides = [f2, fl[1]]
            refs = [(f2, fl[2]), (fl[1], f0)]
        keep("init_disp", init)
        disps = self.upsample_module(init, guides, refs, rec)
        return disps

    def forward(self, left: torch.Tensor, right: torch.Tensor, train_status: bool = False
                ) -> List[torch.Tensor]:
        disps = self._run(left, right)
        if train_status:
            return [d.squeeze(1) * 4 for d in reversed(disps)]
        return [disps[-1].squeeze(1) * 4]

    def forward_stages(self, left: torch.Tensor, right: torch.Tensor) -> Dict[str, torch.Tensor]:
        """Run the network and return every intermediate (see STAGE_DOC)."""
        rec: Dict[str, torch.Tensor] = {}
        disps = self._run(left, right, rec)
        rec["final"] = (disps[-1].squeeze(1) * 4).detach().clone()
        return rec


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------

def build_model(variant: str, cost: str, maxdisp: int = 192) -> ESMStereo:
    """variant in {'S','M','L'}, cost in {'gwc','nc'}."""
    v = variant.upper()
    if v not in VARIANTS:
        raise ValueError(f"variant must be S, M or L, got {variant!r}")
    c = cost.lower()
    if c in ("norm_correlation", "norm"):
        c = "nc"
    if c not in ("gwc", "nc"):
        raise ValueError(f"cost must be 'gwc' or 'nc', got {cost!r}")
    backbone, scale = VARIANTS[v]
    return ESMStereo(maxdisp, gwc=(c == "gwc"), norm_correlation=(c == "nc"),
                     backbone=backbone, cv_scale=scale)


def strip_module_prefix(state: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    return {(k[len("module."):] if k.startswith("module.") else k): v for k, v in state.items()}


def infer_variant_from_keys(keys: Iterable[str]) -> Tuple[str, str]:
    """stem_16 => S, stem_8 without stem_16 => M, neither => L;
    group_stem => gwc, corr_stem => nc.  `module.` prefixes are ignored."""
    heads = set()
    for k in keys:
        parts = k.split(".")
        if parts and parts[0] == "module":
            parts = parts[1:]
        if parts:
            heads.add(parts[0])
    if "stem_16" in heads:
        variant = "S"
    elif "stem_8" in heads:
        variant = "M"
    else:
        variant = "L"
    if "group_stem" in heads:
        cost = "gwc"
    elif "corr_stem" in heads:
        cost = "nc"
    else:
        raise ValueError("neither group_stem nor corr_stem in the keys")
    return variant, cost
