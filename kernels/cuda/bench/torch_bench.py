#!/usr/bin/env python3
"""PyTorch eager timings of ESMStereo on a GPU, for comparison with esm-cuda-bench.

Same synthetic weights (docs/synthetic-weights.md, seed 2024), same input
size, same timing rule: one timed pass = forward + torch.cuda.synchronize(),
host clock, inputs already on the device, after warm-up passes.

    python3 kernels/cuda/bench/torch_bench.py [--variants S_gwc,M_gwc,L_gwc]
        [--height 384] [--width 1248] [--warmup 5] [--iters 30] [--dump DIR]
        [--device cuda|cpu]

Modes: float32 with PyTorch's defaults (cuDNN may use TF32 for convolutions),
float32 with TF32 off, float32 with cudnn.benchmark (autotuned algorithms),
float16 autocast. With --dump DIR (written by esm-cuda-bench --dump DIR), the
esm input pair is used and the esm CUDA float32 final disparity is compared
with PyTorch's float32 (TF32 off) one. --device cpu (float32 only) is for
checking this script on a machine without a GPU, at a small size.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np
import torch

REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))
sys.path.insert(0, os.path.join(REPO, "tools"))

from esmstereo.model import build_model  # noqa: E402
from esmstereo.synthetic import synthetic_state_dict  # noqa: E402


def make_input(h: int, w: int, shift: int) -> np.ndarray:
    """The esm-cuda-bench texture (used when no dump is given)."""
    x = np.arange(w, dtype=np.float64)[None, :] + shift
    y = np.arange(h, dtype=np.float64)[:, None]
    out = np.zeros((1, 3, h, w), np.float32)
    for c in range(3):
        out[0, c] = (np.sin(0.11 * x + 0.7 * c) * np.cos(0.07 * y) + 0.5 * np.sin(0.013 * x * y / 7.0 + c))
    return out


def sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize()


def timed(fn, warmup: int, iters: int, dev: torch.device):
    with torch.inference_mode():
        for _ in range(warmup):
            fn()
        sync(dev)
        ms = []
        for _ in range(iters):
            t0 = time.perf_counter()
            fn()
            sync(dev)
            ms.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(ms), min(ms), max(ms)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--variants", default="S_gwc,M_gwc,L_gwc")
    ap.add_argument("--height", type=int, default=384)
    ap.add_argument("--width", type=int, default=1248)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--iters", type=int, default=30)
    ap.add_argument("--dump", default="")
    ap.add_argument("--device", default="cuda", choices=["cuda", "cpu"])
    a = ap.parse_args()
    if a.device == "cuda" and not torch.cuda.is_available():
        print("torch_bench: no CUDA device")
        return 3
    dev = torch.device(a.device)
    name = torch.cuda.get_device_name(0) if a.device == "cuda" else "cpu"
    print(f"device: {name}, torch {torch.__version__}, cuDNN {torch.backends.cudnn.version()}")
    print(f"input {a.height}x{a.width}, {a.warmup} warm-up + {a.iters} timed passes, wall-clock ms per pass\n")
    print("| variant | engine | activations | CUDA Graph | median ms | min ms | max ms |")
    print("|---|---|---|---|---|---|---|")
    sys.stdout.flush()
    comparisons = []
    for tag in a.variants.split(","):
        variant, cost = tag.split("_")
        model = build_model(variant, cost).eval()
        model.load_state_dict(synthetic_state_dict(model, 2024), strict=True)
        model = model.to(dev)
        h, w = a.height, a.width
        dump_in = os.path.join(a.dump, f"input_{tag}.f32") if a.dump else ""
        if dump_in and os.path.exists(dump_in):
            pair = np.fromfile(dump_in, dtype=np.float32).reshape(2, 3, h, w)
            left = torch.from_numpy(pair[0:1].copy()).to(dev)
            right = torch.from_numpy(pair[1:2].copy()).to(dev)
        else:
            left = torch.from_numpy(make_input(h, w, 0)).to(dev)
            right = torch.from_numpy(make_input(h, w, 8)).to(dev)

        def fwd():
            return model(left, right)[0]

        modes = [
            ("float32 (cuDNN TF32 allowed, default)", dict(tf32=True, bench=False, amp=False)),
            ("float32 (TF32 off)", dict(tf32=False, bench=False, amp=False)),
            ("float32 (TF32 off, cudnn.benchmark)", dict(tf32=False, bench=True, amp=False)),
            ("float16 autocast", dict(tf32=True, bench=False, amp=True)),
        ]
        if dev.type == "cpu":
            modes = [("float32 (cpu)", dict(tf32=False, bench=False, amp=False))]
        for name, m in modes:
            torch.backends.cudnn.allow_tf32 = m["tf32"]
            torch.backends.cuda.matmul.allow_tf32 = False
            torch.backends.cudnn.benchmark = m["bench"]
            try:
                if m["amp"]:
                    def f():
                        with torch.autocast("cuda", dtype=torch.float16):
                            return fwd()
                else:
                    f = fwd
                med, mn, mx = timed(f, a.warmup, a.iters, dev)
                print(f"| {tag} | PyTorch eager | {name} | no | {med:.2f} | {mn:.2f} | {mx:.2f} |")
            except Exception as e:  # keep going: report the failure
                print(f"| {tag} | PyTorch eager | {name} | no | failed: {type(e).__name__}: {str(e)[:80]} | | |")
            sys.stdout.flush()
        torch.backends.cudnn.benchmark = False
        torch.backends.cudnn.allow_tf32 = True
        esm_out = os.path.join(a.dump, f"esm_final_{tag}.f32") if a.dump else ""
        if esm_out and os.path.exists(esm_out):
            torch.backends.cudnn.allow_tf32 = False
            with torch.inference_mode():
                ref = fwd().float().cpu().numpy().reshape(h, w)
            got = np.fromfile(esm_out, dtype=np.float32).reshape(h, w)
            err = np.abs(got.astype(np.float64) - ref.astype(np.float64))
            comparisons.append((tag, float(np.abs(ref).max()), float(np.median(err)), float(np.percentile(err, 99)),
                                float(err.max()), float((err > 0.01).mean()), float((err > 1.0).mean())))
        del model
        if dev.type == "cuda":
            torch.cuda.empty_cache()
    if comparisons:
        print("\nesm CUDA float32 vs PyTorch float32 (TF32 off) final disparity, same input and weights:\n")
        print("| variant | max |ref| px | median err px | p99 err px | max err px | > 0.01 px | > 1 px |")
        print("|---|---|---|---|---|---|---|")
        for c in comparisons:
            print(f"| {c[0]} | {c[1]:.2f} | {c[2]:.3g} | {c[3]:.3g} | {c[4]:.3g} | {100 * c[5]:.2f}% | {100 * c[6]:.2f}% |")
        print("\n(L variants: the top-2 regression is discontinuous at near-ties, and torch.sort on CUDA breaks "
              "exact ties in another order than on CPU, which esm follows; a few pixels may move by whole disparity steps.)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
