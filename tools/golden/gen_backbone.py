#!/usr/bin/python3
"""Golden data for tests/test_backbone.cpp: the ESMStereo feature extractors.

Builds the reference network's `Feature` module (timm 1.0.11 backbone,
features_only, pretrained=False) for mobilenetv2_100 and efficientnet_b2,
fills it with the synthetic weights of docs/synthetic-weights.md (seed 2024),
runs a 64x96 crop of a real Middlebury image and writes to
tests/golden/backbone/<backbone>/:

  keys.txt        every state-dict entry: "<name> <d0>x<d1>x..." ("-" for a scalar)
  input.npy       [1,3,64,96] ImageNet-normalised input
  stem.npy        ReLU6(bn1(conv_stem(x)))
  stage<k>.npy    output of timm stage k (k = 0..5); the Feature outputs are
                  stage0, stage1, stage2, stage4, stage5 (block3 = stages 3+4)

The forward pass is run in float64 (the weights and the input are exactly
representable in float32, so this is the exact answer rounded once); the
script also reports how far PyTorch's own float32 run is from it, which is
the scale the C++ tolerance is judged against.

Run: /usr/bin/python3 tools/golden/gen_backbone.py
"""
import os
import sys

import numpy as np
import timm
import torch
import torch.nn as nn
from PIL import Image

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
OUT = os.path.join(ROOT, "tests", "golden", "backbone")
IMAGE = os.path.join(ROOT, "..", "shared", "data", "stereo", "middlebury2003", "cones_quarter", "left.png")
SEED = 2024
CROP = (40, 120, 64, 96)  # top, left, height, width

M64 = (1 << 64) - 1


# ---- the synthetic-weight recipe (docs/synthetic-weights.md), in uint64 ----
def fnv1a64(s):
    h = 0xCBF29CE484222325
    for c in s.encode("utf-8"):
        h ^= c
        h = (h * 0x100000001B3) & M64
    return h


def synthetic_u(name, n, seed):
    seed64 = np.uint64(fnv1a64(name) ^ ((seed * 0x9E3779B97F4A7C15) & M64))
    with np.errstate(over="ignore"):
        i = np.arange(1, n + 1, dtype=np.uint64)
        z = seed64 + i * np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return ((z >> np.uint64(48)).astype(np.int64) - 32768).astype(np.float64) / 32768.0


def synthetic_state(sd, seed):
    out = {}
    for name, t in sd.items():
        if name.endswith("num_batches_tracked"):
            out[name] = torch.zeros_like(t)
            continue
        leaf = name.rsplit(".", 1)[1]
        u = synthetic_u(name, t.numel(), seed).reshape(tuple(t.shape))
        if leaf == "running_mean":
            v = u / 2
        elif leaf == "running_var":
            v = 1 + u / 2
        elif t.dim() >= 2:
            fan = int(np.prod(t.shape[1:]))
            e = 0
            while 2 * 4 ** e <= fan:
                e += 1
            v = u * 2.0 ** (1 - e)
        elif leaf == "weight":  # BN gamma (the recipe gives LayerNorm weights the same rule)
            v = 1 + u / 4
        else:  # BN beta or a conv bias (SE convs): the same rule
            assert leaf == "bias", name
            v = u / 4
        v32 = v.astype(np.float32)
        assert np.array_equal(v32.astype(np.float64), v), name  # exact in float32
        out[name] = torch.from_numpy(v32)
    return out


# ---- the reference's Feature module, rebuilt from timm ----
class FeatureEquivalent(nn.Module):
    """conv_stem -> bn1 (BN + act) -> ReLU6, then blocks[0:1],[1:2],[2:3],[3:5],[5:6]."""

    def __init__(self, backbone):
        super().__init__()
        m = timm.create_model(backbone, pretrained=False, features_only=True)
        self.conv_stem = m.conv_stem
        self.bn1 = m.bn1
        self.act1 = nn.ReLU6()
        cuts = [0, 1, 2, 3, 5, 6]
        for k in range(5):
            setattr(self, "block%d" % k, nn.Sequential(*m.blocks[cuts[k]:cuts[k + 1]]))

    def forward(self, x):
        x = self.act1(self.bn1(self.conv_stem(x)))
        outs = []
        for k in range(5):
            x = getattr(self, "block%d" % k)(x)
            outs.append(x)
        return outs


class Holder(nn.Module):
    def __init__(self, backbone):
        super().__init__()
        self.feature = FeatureEquivalent(backbone)


REFERENCE_GIT = "/work/.mirror/M2219+ESMStereo/repo"


def reference_feature(backbone):
    """The reference's own Feature class (from its git mirror), or None.

    Its constructor asks timm for pretrained weights; that flag is forced
    off (the weights are replaced by the synthetic ones anyway).
    """
    import importlib
    import subprocess
    import tempfile
    import types
    if not os.path.isdir(REFERENCE_GIT):
        return None
    tmp = tempfile.mkdtemp(prefix="esm_ref_")
    pkg = os.path.join(tmp, "esm_ref_models")
    os.makedirs(pkg)
    open(os.path.join(pkg, "__init__.py"), "w").close()
    for f in ["ESMStereo.py", "submodule.py", "shufflemixer.py"]:
        src = subprocess.check_output(["git", "-C", REFERENCE_GIT, "show", "HEAD:models/" + f])
        with open(os.path.join(pkg, f), "wb") as fh:
            fh.write(src)
    try:
        import cv2  # noqa: F401
    except ImportError:
        sys.modules["cv2"] = types.ModuleType("cv2")
    sys.path.insert(0, tmp)
    real_create = timm.create_model
    timm.create_model = lambda name, pretrained=False, **kw: real_create(name, pretrained=False, **kw)
    try:
        mod = importlib.import_module("esm_ref_models.ESMStereo")
        return mod.Feature(backbone)
    finally:
        timm.create_model = real_create


def shared_recipe():
    """tools/esmstereo/synthetic.py when it exists (for a cross-check), else None."""
    if not os.path.isfile(os.path.join(ROOT, "tools", "esmstereo", "synthetic.py")):
        return None
    sys.path.insert(0, os.path.join(ROOT, "tools"))
    import importlib
    return importlib.import_module("esmstereo.synthetic")


def run_all(feat, x):
    """stem output, the six timm stage outputs and the five Feature outputs."""
    stem = feat.act1(feat.bn1(feat.conv_stem(x)))
    stages = []
    h = stem
    for k in range(5):
        for stage in getattr(feat, "block%d" % k):
            h = stage(h)
            stages.append(h)
    return stem, stages, feat(x)


def load_input():
    img = np.asarray(Image.open(IMAGE).convert("RGB"), dtype=np.float32)
    t, l, h, w = CROP
    img = img[t:t + h, l:l + w] / 255.0
    mean = np.array([0.485, 0.456, 0.406], dtype=np.float32)
    std = np.array([0.229, 0.224, 0.225], dtype=np.float32)
    img = (img - mean) / std
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)[None]).astype(np.float32))


def main():
    torch.manual_seed(0)
    x = load_input()
    for backbone in ["mobilenetv2_100", "efficientnet_b2"]:
        print(backbone)
        net = Holder(backbone).eval()
        sd = net.state_dict()
        synth = synthetic_state(sd, SEED)
        net.load_state_dict(synth)
        shared = shared_recipe()
        if shared is not None:  # the project's Python recipe must agree bit for bit
            other = shared.synthetic_state_dict(net, SEED)
            for k in sd:  # the int64 num_batches_tracked counters are unused: compare values only
                same = torch.equal(other[k].reshape(synth[k].shape), synth[k]) if k.endswith(
                    "num_batches_tracked") else torch.equal(other[k], synth[k])
                assert same, "synthetic recipes differ at " + k
            print("  tools/esmstereo/synthetic.py: identical synthetic weights")
        d = os.path.join(OUT, backbone)
        os.makedirs(d, exist_ok=True)
        with open(os.path.join(d, "keys.txt"), "w") as f:
            for k, v in sd.items():
                f.write("%s %s\n" % (k, "x".join(str(s) for s in v.shape) if v.dim() else "-"))
        with torch.no_grad():
            stem32, st32, f32 = run_all(net.feature, x)
            net64 = net.double()
            stem, st, feats = run_all(net64.feature, x.double())
        assert len(st) == 6
        for a, b in zip(feats, [st[0], st[1], st[2], st[4], st[5]]):
            assert torch.equal(a, b)
        ref = reference_feature(backbone)
        if ref is not None:
            ref_sd = {"feature." + k: v for k, v in ref.state_dict().items()}
            assert [(k, tuple(v.shape)) for k, v in ref_sd.items()] == [(k, tuple(v.shape)) for k, v in sd.items()]
            ref.load_state_dict({k[len("feature."):]: v for k, v in synthetic_state(sd, SEED).items()})
            with torch.no_grad():
                ref_out = ref.eval().double()(x.double())
            for a, b in zip(ref_out, feats):
                assert torch.equal(a, b)
            print("  reference Feature class: same state-dict keys and shapes, identical outputs")
        else:
            print("  (reference git mirror absent: not cross-checked)")
        np.save(os.path.join(d, "input.npy"), x.numpy())
        np.save(os.path.join(d, "stem.npy"), stem.float().numpy())
        for k, s in enumerate(st):
            np.save(os.path.join(d, "stage%d.npy" % k), s.float().numpy())
        for nm, a32, a64 in [("stem", stem32, stem)] + [("stage%d" % k, st32[k], st[k]) for k in range(6)]:
            err = (a32.double() - a64).abs()
            scale = a64.abs().max().item()
            print("  %-7s %-18s |max| %8.4f mean|.| %8.4f  torch-f32 vs f64: max abs %.3g, max abs/|max| %.3g" %
                  (nm, list(a64.shape), scale, a64.abs().mean().item(), err.max().item(), err.max().item() / scale))


if __name__ == "__main__":
    sys.exit(main())
