#!/usr/bin/env python3
"""Golden stage outputs of the whole ESMStereo network, all six variants.

    /usr/bin/python3 tools/golden/gen_model.py            # writes tests/golden/model/
    /usr/bin/python3 tools/golden/gen_model.py --out DIR  # elsewhere (e.g. to diff)

Setup: synthetic weights (docs/synthetic-weights.md, seed 2024), eval mode,
float32, torch.set_num_threads(1).  Input: a 57 x 115 crop (rows 160..216,
cols 380..494) of /work/shared/data/stereo/kitti2015/000000_10/{left,right}.png,
x/255 then ImageNet mean/std (float32 torch ops), zero-padded top (7 rows)
and right (13 cols) to 64 x 128, as the KITTI test convention does.

Layout (all paths relative to tests/golden/model/):
  input_left.npy, input_right.npy     raw crops, int32 [57,115,3] (HWC, RGB)
  input_left_padded.npy, ...          normalised padded input [1,3,64,128]
  params_<V>.txt                      state-dict spec, one line per entry:
                                      `name dim0 dim1 ...` (no dims = scalar)
  <V>/manifest.txt                    one line per saved stage:
                                      `stage path dtype dim0 dim1 ...`
  <V>/<stage>.npy                     float32 stage outputs
A tensor that is bit-identical to one already written (for example the
backbone features, which depend only on the backbone's weights, or the
matching features shared by gwc and nc) is not written again: the manifest
points at the first copy, which may live in another variant's folder.
Always go through the manifest.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, os.path.join(ROOT, "tools"))

from esmstereo.model import build_model  # noqa: E402
from esmstereo.synthetic import synthetic_state_dict  # noqa: E402

KITTI = "/work/shared/data/stereo/kitti2015/000000_10"
CROP_Y, CROP_X, CROP_H, CROP_W = 160, 380, 57, 115
PAD_H, PAD_W = 64, 128
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)
VARIANTS = [("S", "gwc"), ("S", "nc"), ("M", "gwc"), ("M", "nc"), ("L", "gwc"), ("L", "nc")]


def stage_list(variant: str, cost: str, n_esm: int, with_right: bool):
    names = [f"feat_left_{i}" for i in range(5)]
    if with_right:
        names += [f"feat_right_{i}" for i in range(5)]
    if variant in ("M", "L"):
        names += [f"featup_left_{i}" for i in range(4)]
    stems = {"S": [2, 4, 8, 16], "M": [2, 4, 8], "L": [2, 4]}[variant]
    names += [f"stem_left_{s}" for s in stems]
    names += ["match_left", "match_right"]
    if variant == "S":
        names += ["att", "f2", "f0"]
    # L's 3D tensors are large (8 x 48 x 16 x 32 floats = 786 KB each), so
    # for L only what the stage-by-stage tests need is kept (budget 6 MB):
    #   L-nc : volume (1 channel), volume_agg, cost.  volume_stem is dropped
    #          (corr_stem + agg are checked together against volume_agg).
    #   L-gwc: cost only.  The 32-group volume as built (3.1 MB), volume_stem
    #          and volume_agg are dropped: the chain match features -> gwc
    #          volume -> group_stem -> agg -> hourglass is checked against
    #          `cost` (the hourglass alone is covered by L-nc, the gwc volume
    #          op by S/M and by the op-level goldens).
    if variant == "L":
        names += ["volume", "volume_agg"] if cost == "nc" else []
    else:
        names += ["volume", "volume_stem", "volume_agg"]
    names += ["cost", "init_disp"]
    # esm1_to_feat (one conv between spx and the FMBlocks) is kept for S, M.
    names += ["esm1_dm", "esm1_spx"] + ([] if variant == "L" else ["esm1_to_feat"])
    names += ["esm1_blocks", "esm1_shuffle", "esm1_tail", "esm1_ref"]
    names += [f"esm{k}_disp" for k in range(1, n_esm + 1)]
    names += ["final"]
    return names


def load_crops():
    from PIL import Image

    raw = {}
    for side in ("left", "right"):
        im = np.asarray(Image.open(os.path.join(KITTI, f"{side}.png")).convert("RGB"))
        raw[side] = np.ascontiguousarray(im[CROP_Y:CROP_Y + CROP_H, CROP_X:CROP_X + CROP_W])
    return raw


def normalise_and_pad(u8: np.ndarray) -> torch.Tensor:
    t = torch.from_numpy(u8.astype(np.uint8)).permute(2, 0, 1).float().div(255.0)
    mean = torch.tensor(MEAN, dtype=torch.float32).view(3, 1, 1)
    std = torch.tensor(STD, dtype=torch.float32).view(3, 1, 1)
    t = (t - mean) / std
    out = torch.zeros(1, 3, PAD_H, PAD_W, dtype=torch.float32)
    top = PAD_H - u8.shape[0]
    out[0, :, top:, :u8.shape[1]] = t
    return out


class Writer:
    def __init__(self, root: str) -> None:
        self.root = root
        self.seen = {}  # hash -> relative path
        self.bytes = 0

    def put(self, rel: str, arr: np.ndarray) -> str:
        arr = np.ascontiguousarray(arr)
        key = hashlib.sha256(str((arr.dtype.str, arr.shape)).encode() + arr.tobytes()).hexdigest()
        if key in self.seen:
            return self.seen[key]
        path = os.path.join(self.root, rel)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        np.save(path, arr)
        self.bytes += os.path.getsize(path)
        self.seen[key] = rel
        return rel


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(ROOT, "tests", "golden", "model"))
    ap.add_argument("--max-mb", type=float, default=6.0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    os.makedirs(args.out, exist_ok=True)
    w = Writer(args.out)

    raw = load_crops()
    inputs = {}
    for side in ("left", "right"):
        w.put(f"input_{side}.npy", raw[side].astype(np.int32))
        inputs[side] = normalise_and_pad(raw[side])
        w.put(f"input_{side}_padded.npy", inputs[side].numpy())
    top = PAD_H - CROP_H

    for variant, cost in VARIANTS:
        tag = f"{variant}_{cost}"
        model = build_model(variant, cost)
        model.load_state_dict(synthetic_state_dict(model, seed=2024), strict=True)
        model.eval()
        sd = model.state_dict()
        with open(os.path.join(args.out, f"params_{tag}.txt"), "w") as fh:
            for k, v in sd.items():
                fh.write(" ".join([k] + [str(int(s)) for s in v.shape]) + "\n")
        with torch.no_grad():
            st = model.forward_stages(inputs["left"], inputs["right"])
            ev = model(inputs["left"], inputs["right"], train_status=False)
        assert torch.equal(ev[0], st["final"]), "forward and forward_stages disagree"
        st["final"] = st["final"][:, top:, :CROP_W].contiguous()
        n_esm = len(model.upsample_module.levels)
        lines = []
        for name in stage_list(variant, cost, n_esm, with_right=(tag == "S_gwc")):
            a = st[name].numpy().astype(np.float32)
            rel = w.put(f"{tag}/{name}.npy", a)
            lines.append(" ".join([name, rel, "float32"] + [str(s) for s in a.shape]))
        for side in ("right", "left"):
            lines.insert(0, f"input_{side}_padded input_{side}_padded.npy float32 1 3 {PAD_H} {PAD_W}")
        with open(os.path.join(args.out, tag, "manifest.txt"), "w") as fh:
            fh.write("\n".join(lines) + "\n")
        print(f"{tag}: {len(lines)} stages, written so far {w.bytes / 1e6:.2f} MB", flush=True)

    total = 0
    for dp, _, fs in os.walk(args.out):
        total += sum(os.path.getsize(os.path.join(dp, f)) for f in fs)
    print(f"total {total / 1e6:.2f} MB in {args.out}")
    if total > args.max_mb * 1e6:
        print(f"ERROR: over the {args.max_mb} MB budget")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
