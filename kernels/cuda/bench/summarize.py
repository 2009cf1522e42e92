#!/usr/bin/env python3
"""Summary of a GPU check: esm CUDA vs PyTorch eager, and the issue's targets.

    python3 kernels/cuda/bench/summarize.py BENCH_ESM.log BENCH_TORCH.log

Reads the markdown table rows printed by esm-cuda-bench and
kernels/cuda/bench/torch_bench.py (same weights, same input, same timing
rule: wall clock per forward pass including the final synchronisation) and
prints one markdown table per variant row, then the targets of issue #5:
S-gwc < 2 ms, L-gwc < 6 ms, and esm >= 2x PyTorch eager, judged twice:
  matched precision: esm float32 (best of graph/no graph) vs PyTorch's
                     default float32 (cuDNN may use TF32), and esm float16
                     vs PyTorch float16 autocast;
  best vs best:      esm's fastest mode vs PyTorch eager's fastest mode.
Standard library only (no torch needed).
"""

from __future__ import annotations

import sys


def rows(path: str):
    """Table rows of a log as lists of cells (header and separator rows skipped)."""
    out = []
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            for line in f:
                line = line.strip()
                if not line.startswith("|") or line.startswith("|---") or "median ms" in line:
                    continue
                out.append([c.strip() for c in line.strip("|").split("|")])
    except OSError:
        pass
    return out


def num(s: str):
    try:
        return float(s)
    except ValueError:
        return None


def main() -> int:
    if len(sys.argv) != 3:
        print(__doc__)
        return 2
    esm = {}    # variant -> {(precision, graph): median}
    torch = {}  # variant -> {mode: median}
    for r in rows(sys.argv[1]):
        if len(r) >= 5 and r[1] == "esm CUDA" and num(r[4]) is not None:
            esm.setdefault(r[0], {})[(r[2], r[3])] = num(r[4])
    for r in rows(sys.argv[2]):
        if len(r) >= 5 and r[1] == "PyTorch eager" and num(r[4]) is not None:
            torch.setdefault(r[0], {})[r[2]] = num(r[4])
    variants = sorted(set(esm) | set(torch), key=lambda v: ("SML".find(v[0]), v))
    if not variants:
        print("no benchmark rows found (see the logs)")
        return 1

    def fmt(x):
        return "-" if x is None else f"{x:.2f}"

    def fmtx(x):
        return "-" if x is None else f"{x:.2f}x"

    def ratio(a, b):
        return None if a is None or b is None or b <= 0 else a / b

    print("| variant | esm fp32 | esm fp32 + graph | esm fp16 | esm fp16 + graph | PyTorch fp32 (default) "
          "| PyTorch fp32 (TF32 off) | PyTorch fp16 autocast | speedup fp32 | speedup fp16 | speedup best vs best |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    verdicts = []
    for v in variants:
        e, t = esm.get(v, {}), torch.get(v, {})
        e32 = [e.get(("float32", "no")), e.get(("float32", "yes"))]
        e16 = [e.get(("float16", "no")), e.get(("float16", "yes"))]
        t32 = t.get("float32 (cuDNN TF32 allowed, default)")
        t32s = t.get("float32 (TF32 off)")
        t16 = t.get("float16 autocast")
        best32 = min([x for x in e32 if x is not None], default=None)
        best16 = min([x for x in e16 if x is not None], default=None)
        best_e = min([x for x in e32 + e16 if x is not None], default=None)
        best_t = min([x for x in t.values() if x is not None], default=None)
        s32, s16, sbb = ratio(t32, best32), ratio(t16, best16), ratio(best_t, best_e)
        print(f"| {v} | {fmt(e32[0])} | {fmt(e32[1])} | {fmt(e16[0])} | {fmt(e16[1])} | {fmt(t32)} | {fmt(t32s)} "
              f"| {fmt(t16)} | {fmtx(s32)} | {fmtx(s16)} | {fmtx(sbb)} |")
        verdicts.append((v, best_e, s32, s16, sbb))
    print()
    print("Times: median ms per forward pass at the benchmark's resolution (see the tables above for min/max).")
    print()
    print("| target | result | verdict |")
    print("|---|---|---|")

    def ok(cond):
        return "n/a" if cond is None else ("PASS" if cond else "FAIL")

    limits = {"S_gwc": 2.0, "L_gwc": 6.0}
    for v, best_e, s32, s16, sbb in verdicts:
        if v in limits:
            lim = limits[v]
            print(f"| {v} < {lim:g} ms (fastest esm mode) | {fmt(best_e)} ms | "
                  f"{ok(None if best_e is None else best_e < lim)} |")
    for v, best_e, s32, s16, sbb in verdicts:
        print(f"| {v} >= 2x PyTorch eager, matched precision (fp32 / fp16) | {fmtx(s32)} / {fmtx(s16)} | "
              f"{ok(None if s32 is None else s32 >= 2)} / {ok(None if s16 is None else s16 >= 2)} |")
        print(f"| {v} >= 2x PyTorch eager, best vs best | {fmtx(sbb)} | {ok(None if sbb is None else sbb >= 2)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
