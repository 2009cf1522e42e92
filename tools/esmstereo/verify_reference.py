#!/usr/bin/env python3
"""Prove that tools/esmstereo/model.py is the reference ESMStereo network.

For all six variants: build the reference (imported at run time from the
mirror of github M2219/ESMStereo, extracted with `git show` into a temp dir
outside the repo) and our model, check that the state-dict key lists (in
order) and shapes are identical, load the same synthetic weights into both
(strict=True) and compare the outputs in eval mode (and in training mode).

    /usr/bin/python3 tools/esmstereo/verify_reference.py [--mirror DIR] [--out DIR]

Needs: torch, timm 1.0.11, einops (the reference's shufflemixer imports it).
The reference's unused `import cv2` is satisfied by a stub module.  timm is
patched so that pretrained=True never touches the network.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import subprocess
import sys
import types

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))  # tools/

from esmstereo.model import build_model, VARIANTS  # noqa: E402
from esmstereo.synthetic import synthetic_state_dict  # noqa: E402

DEFAULT_MIRROR = "/work/.mirror/M2219+ESMStereo/repo"
REF_FILES = ["models/ESMStereo.py", "models/submodule.py", "models/shufflemixer.py"]


def extract_reference(mirror: str, out_dir: str) -> str:
    pkg = os.path.join(out_dir, "esm_ref_models")
    os.makedirs(pkg, exist_ok=True)
    for f in REF_FILES:
        src = subprocess.run(["git", "-C", mirror, "show", f"HEAD:{f}"], check=True,
                             capture_output=True).stdout
        with open(os.path.join(pkg, os.path.basename(f)), "wb") as fh:
            fh.write(src)
    with open(os.path.join(pkg, "__init__.py"), "w") as fh:
        fh.write("")
    return out_dir


def import_reference(out_dir: str):
    import timm

    if "cv2" not in sys.modules:
        sys.modules["cv2"] = types.ModuleType("cv2")  # imported, never used
    real_create = timm.create_model

    def offline_create(name, *args, **kwargs):
        kwargs["pretrained"] = False
        return real_create(name, *args, **kwargs)

    timm.create_model = offline_create
    sys.path.insert(0, out_dir)
    import importlib

    return importlib.import_module("esm_ref_models.ESMStereo")


def build_reference(refmod, variant: str, cost: str):
    backbone, scale = VARIANTS[variant]
    with contextlib.redirect_stdout(io.StringIO()):
        return refmod.ESMStereo(192, cost == "gwc", cost == "nc", backbone, scale)


def load_kitti_pair(h: int = 64, w: int = 128):
    from PIL import Image

    root = "/work/shared/data/stereo/kitti2015/000000_10"
    mean = np.array([0.485, 0.456, 0.406], np.float32).reshape(3, 1, 1)
    std = np.array([0.229, 0.224, 0.225], np.float32).reshape(3, 1, 1)
    out = []
    for side in ("left", "right"):
        im = np.asarray(Image.open(os.path.join(root, f"{side}.png")).convert("RGB"))
        crop = im[200:200 + h, 500:500 + w].astype(np.float32).transpose(2, 0, 1) / 255.0
        out.append(torch.from_numpy(((crop - mean) / std)[None].copy()))
    return out


def max_diff(a, b) -> float:
    return float((a.double() - b.double()).abs().max())


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--mirror", default=DEFAULT_MIRROR)
    ap.add_argument("--out", default="/tmp/esm_ref")
    ap.add_argument("--no-train", action="store_true", help="skip the training-mode check")
    args = ap.parse_args()
    torch.set_num_threads(1)
    refmod = import_reference(extract_reference(args.mirror, args.out))

    inputs = {"kitti64x128": load_kitti_pair(64, 128)}
    golden_dir = os.path.join(os.path.dirname(os.path.dirname(HERE)), "tests", "golden", "model")
    if os.path.exists(os.path.join(golden_dir, "input_left_padded.npy")):
        inputs["golden"] = [torch.from_numpy(np.load(os.path.join(golden_dir, f"input_{s}_padded.npy")))
                            for s in ("left", "right")]
    g = torch.Generator().manual_seed(0)
    inputs["randn96x160"] = [torch.randn(1, 3, 96, 160, generator=g) for _ in range(2)]

    ok = True
    for variant in ("S", "M", "L"):
        for cost in ("gwc", "nc"):
            tag = f"{variant}-{cost}"
            ours = build_model(variant, cost)
            ref = build_reference(refmod, variant, cost)
            sd_o, sd_r = ours.state_dict(), ref.state_dict()
            keys_same = list(sd_o.keys()) == list(sd_r.keys())
            shapes_same = keys_same and all(sd_o[k].shape == sd_r[k].shape and
                                            sd_o[k].dtype == sd_r[k].dtype for k in sd_o)
            if not keys_same:
                so, sr = set(sd_o), set(sd_r)
                print(f"{tag}: only ours: {sorted(so - sr)[:10]} only ref: {sorted(sr - so)[:10]}")
            synth = synthetic_state_dict(ours, seed=2024)
            ours.load_state_dict(synth, strict=True)
            ref.load_state_dict(synth, strict=True)
            ours.eval()
            ref.eval()

            cap = {}

            def hook(key):
                def fn(m, i, o):
                    cap.setdefault(key, []).append(o)
                return fn

            # reference intermediates, compared with our forward_stages
            ref.feature.register_forward_hook(hook("feature"))
            ref.desc.register_forward_hook(hook("desc"))
            ref.aggregation_out.register_forward_hook(hook("cost"))
            ref.upsample_module.register_forward_hook(hook("ups"))
            if hasattr(ref, "feature_up"):
                ref.feature_up.register_forward_hook(hook("featup"))
            line = [f"{tag}: params {sum(p.numel() for p in ours.parameters()) / 1e6:.6f} M,"
                    f" {len(sd_o)} entries, keys identical (ordered) {keys_same},"
                    f" shapes/dtypes identical {shapes_same}"]
            with torch.no_grad():
                for name, (l, r) in inputs.items():
                    cap.clear()
                    out_r = ref(l, r, train_status=False)
                    st = ours.forward_stages(l, r)
                    out_o = ours(l, r, train_status=False)
                    n_esm = len(cap["ups"][0])
                    pairs = [("final", out_o[0], out_r[0]), ("forward_stages final", st["final"], out_r[0]),
                             ("cost", st["cost"], cap["cost"][0]),
                             ("match_left", st["match_left"], cap["desc"][0]),
                             ("match_right", st["match_right"], cap["desc"][1])]
                    pairs += [(f"feat_left_{i}", st[f"feat_left_{i}"], cap["feature"][0][i]) for i in range(5)]
                    pairs += [(f"feat_right_{i}", st[f"feat_right_{i}"], cap["feature"][1][i]) for i in range(5)]
                    if "featup" in cap:
                        pairs += [(f"featup_left_{i}", st[f"featup_left_{i}"], cap["featup"][0][0][i])
                                  for i in range(4)]
                    # the reference returns the stage disparities fine to coarse
                    pairs += [(f"esm{k + 1}_disp", st[f"esm{k + 1}_disp"], cap["ups"][0][n_esm - 1 - k])
                              for k in range(n_esm)]
                    if name == "golden":  # the stored goldens equal the reference's tensors
                        man = os.path.join(golden_dir, f"{variant}_{cost}", "manifest.txt")
                        rows = {ln.split()[0]: ln.split()[1] for ln in open(man)}
                        gold = lambda k: torch.from_numpy(np.load(os.path.join(golden_dir, rows[k])))
                        top = l.shape[2] - gold("final").shape[1]
                        pairs += [("golden final.npy", gold("final"),
                                   out_r[0][:, top:, :gold("final").shape[2]]),
                                  ("golden cost.npy", gold("cost"), cap["cost"][0]),
                                  ("golden match_right.npy", gold("match_right"), cap["desc"][1])]
                        pairs += [(f"golden esm{k + 1}_disp.npy", gold(f"esm{k + 1}_disp"),
                                   cap["ups"][0][n_esm - 1 - k]) for k in range(n_esm)]
                    worst = max(pairs, key=lambda t: max_diff(t[1], t[2]))
                    dmax = max_diff(worst[1], worst[2])
                    same_len = len(out_o) == len(out_r)
                    line.append(f"    eval {name} {tuple(l.shape[2:])}: {len(pairs)} tensors compared,"
                                f" max|d| {dmax:.3g} (worst: {worst[0]}), output list length same {same_len}")
                    ok &= dmax == 0.0 and same_len
            if not args.no_train:
                # training mode: batch statistics; BN running stats update in both
                l, r = inputs["randn96x160"]
                lb, rb = torch.cat([l, r]), torch.cat([r, l])
                ours.train()
                ref.train()
                with torch.no_grad():
                    to = ours(lb, rb, train_status=True)
                    tr = ref(lb, rb, train_status=True)
                dt = max(max_diff(a, b) for a, b in zip(to, tr))
                same_shapes = [t.shape for t in to] == [t.shape for t in tr]
                rs = max(max_diff(ours.state_dict()[k].float(), ref.state_dict()[k].float())
                         for k in sd_o)
                line.append(f"    train batch2 96x160: outputs {len(to)} (shapes same {same_shapes}),"
                            f" max|d| {dt:.3g}, state after BN update max|d| {rs:.3g}")
                ok &= dt == 0.0 and same_shapes and rs == 0.0
                # gradients of a loss on the multi-scale list (fresh weights)
                ours.load_state_dict(synth, strict=True)
                ref.load_state_dict(synth, strict=True)
                ours.zero_grad()
                ref.zero_grad()
                for m in (ours, ref):
                    outs = m(lb, rb, train_status=True)
                    sum(((o - 3.0) ** 2).mean() * (k + 1) for k, o in enumerate(outs)).backward()
                gr = dict(ref.named_parameters())
                dg = max((max_diff(p.grad, gr[n].grad) if p.grad is not None else 0.0)
                         for n, p in ours.named_parameters())
                none_same = all((p.grad is None) == (gr[n].grad is None)
                                for n, p in ours.named_parameters())
                line.append(f"    train gradients: max|d grad| {dg:.3g}, same grad-less params {none_same}")
                ok &= dg == 0.0 and none_same
            ok &= keys_same and shapes_same
            print("\n".join(line), flush=True)
    print("ALL IDENTICAL" if ok else "MISMATCH")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
