#!/usr/bin/python3
"""esm against its peers: ONNX Runtime and PyTorch eager, same weights, same input.

    /usr/bin/python3 bench/compare_peers.py --esm-bench build-bench/esm-bench \
        [--variants S-gwc,M-gwc,L-gwc] [--height 384 --width 1248] [--threads 2] \
        [--rounds 5] [--warmup 1] [--opset 17] [--onnx-dir /tmp/esm-onnx] \
        [--peers esm,ort,torch] [--gap 0.05] [--esm-conv-path auto|ref|fast] \
        [--results bench/RESULTS.md --label TEXT]

For each variant:
  * the PyTorch model is tools/esmstereo/model.py's build_model(variant, cost)
    in eval mode, loaded (strict) with the synthetic weights of
    tools/esmstereo/synthetic.py, seed 2024: bit for bit the weights that
    `esm-bench --variant X` builds in C++ (esm::Model::synthetic(cfg, 2024));
  * it is exported to ONNX (torch.onnx.export, fixed input size, the opset
    given) under --onnx-dir (default /tmp/esm-onnx, outside the repository:
    never commit .onnx files) and run with ONNX Runtime's CPU provider,
    intra_op_num_threads = T, inter_op_num_threads = 1, sequential, all graph
    optimisations;
  * PyTorch eager runs with torch.set_num_threads(T) under inference_mode;
  * esm runs as `esm-bench --variant X --threads T --serve`: one warm process
    that times one run per `run` command (steady_clock inside esm-bench).
The input is esm-bench's deterministic synthetic input (see
bench/esm_bench.cpp), rebuilt here in numpy from the same formula:
    s = fnv1a64("esm-bench.input") ^ (2024 * 0x9E3779B97F4A7C15) mod 2^64
    u(i) = the synthetic-weight uniform stream of s (synthetic.uniform_stream)
    left[c, y, x]  = 2 * u((c * H + y) * W + x)
    right[c, y, x] = left[c, y, (x + 12) mod W]
and checked against `esm-bench --dump-input` (must be identical).

Timing is interleaved: after each runtime's warm-up, every round runs each
runtime once (the starting runtime rotates from round to round), with a
short pause (--gap seconds) between runs so one runtime's spinning worker
threads do not eat into the next one's run; machine noise thus hits all of
them alike. ORT and PyTorch are timed with time.perf_counter around the
call, esm by esm-bench itself. Reported: median / min / max per runtime and
the ratios ORT/esm and PyTorch/esm of the medians (> 1: esm is faster).
Agreement: the max abs difference between the three outputs ([1, H, W]
disparities in pixels) on the same input.

Writes a markdown table to stdout; with --results FILE also appends it, with
the machine (lscpu model name, avx2 / avx512f / amx flags), thread count,
git commit, date and versions, to FILE.

Needs: torch (1.13), timm, numpy, onnxruntime
(`/usr/bin/python3 -m pip install --break-system-packages onnxruntime`).
"""

from __future__ import annotations

import argparse
import datetime
import os
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Dict, List, Optional, Tuple

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
sys.path.insert(0, os.path.join(REPO, "tools"))

from esmstereo.synthetic import GOLDEN, MASK64, fnv1a64, uniform_stream  # noqa: E402

INPUT_SHIFT = 12  # esm_bench.cpp: kInputShift
SEED = 2024


# ---------------------------------------------------------------------------
# the shared input

def make_input(h: int, w: int) -> Tuple[np.ndarray, np.ndarray]:
    """esm-bench's deterministic input: two float32 [1, 3, h, w] arrays."""
    s = fnv1a64(b"esm-bench.input") ^ ((SEED * GOLDEN) & MASK64)
    left = (2.0 * uniform_stream(s, 3 * h * w)).astype(np.float32).reshape(1, 3, h, w)
    cols = (np.arange(w) + INPUT_SHIFT) % w
    right = np.ascontiguousarray(left[:, :, :, cols])
    return left, right


# ---------------------------------------------------------------------------
# machine and versions

def lscpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    for line in out.splitlines():
        if line.startswith("Model name:"):
            return line.split(":", 1)[1].strip()
    return "unknown"


def isa_flags() -> str:
    flags: set = set()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    break
    except OSError:
        pass
    want = ["avx2", "fma", "avx512f", "avx512bw", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16", "amx_int8"]
    have = [f for f in want if f in flags]
    return " ".join(have) if have else "none of avx2/avx512f/amx"


def esm_build_info(exe: str) -> str:
    """CMAKE_BUILD_TYPE and ESM_NATIVE from the CMakeCache.txt next to esm-bench."""
    cache = os.path.join(os.path.dirname(os.path.abspath(exe)), "CMakeCache.txt")
    vals = {}
    try:
        with open(cache) as fh:
            for line in fh:
                for k in ("CMAKE_BUILD_TYPE", "ESM_NATIVE", "CMAKE_CXX_COMPILER"):
                    if line.startswith(k + ":"):
                        vals[k] = line.split("=", 1)[1].strip()
    except OSError:
        return "build settings unknown"
    return (f"{vals.get('CMAKE_BUILD_TYPE', '?')}, ESM_NATIVE={vals.get('ESM_NATIVE', '?')}, "
            f"{os.path.basename(vals.get('CMAKE_CXX_COMPILER', '?'))}")


def git_commit() -> str:
    try:
        c = subprocess.run(["git", "-C", REPO, "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                           check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", REPO, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
        return c + ("+uncommitted" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


# ---------------------------------------------------------------------------
# the three runtimes

def build_torch_model(variant: str):
    import torch
    from esmstereo.model import build_model
    from esmstereo.synthetic import synthetic_state_dict

    v, _, cost = variant.partition("-")
    model = build_model(v, cost)
    model.load_state_dict(synthetic_state_dict(model, SEED), strict=True)
    model.eval()
    return model


def export_onnx(model, left, right, path: str, opset: int) -> float:
    import torch

    import warnings

    t0 = time.perf_counter()
    with torch.no_grad(), warnings.catch_warnings():
        # The tracer's notes about the unrolled volume loop and train_status (constants at a fixed size).
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", message="The shape inference of prim::Constant")
        torch.onnx.export(model, (torch.from_numpy(left), torch.from_numpy(right)), path,
                          opset_version=opset, input_names=["left", "right"], output_names=["disparity"],
                          do_constant_folding=True)
    return time.perf_counter() - t0


class OrtPeer:
    name = "ONNX Runtime"

    def __init__(self, path: str, threads: int, left, right) -> None:
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.sess = ort.InferenceSession(path, sess_options=so, providers=["CPUExecutionProvider"])
        self.feed = {"left": left, "right": right}
        self.out: Optional[np.ndarray] = None

    def run(self) -> float:
        t0 = time.perf_counter()
        out = self.sess.run(None, self.feed)[0]
        ms = (time.perf_counter() - t0) * 1e3
        if self.out is None:
            self.out = np.array(out, dtype=np.float32)
        return ms


class TorchPeer:
    name = "PyTorch eager"

    def __init__(self, model, threads: int, left, right) -> None:
        import torch

        torch.set_num_threads(threads)
        self.torch = torch
        self.model = model
        self.left = torch.from_numpy(left)
        self.right = torch.from_numpy(right)
        self.out: Optional[np.ndarray] = None

    def run(self) -> float:
        with self.torch.inference_mode():
            t0 = time.perf_counter()
            out = self.model(self.left, self.right)[0]
            ms = (time.perf_counter() - t0) * 1e3
        if self.out is None:
            self.out = out.numpy().astype(np.float32)
        return ms


class EsmPeer:
    name = "esm"

    def __init__(self, exe: str, variant: str, h: int, w: int, threads: int, warmup: int, tmp: str,
                 conv_path: str = "") -> None:
        self.out_path = os.path.join(tmp, f"esm_out_{variant}.npy")
        self.in_path = os.path.join(tmp, f"esm_in_{variant}.npy")
        cmd = [exe, "--variant", variant, "--height", str(h), "--width", str(w), "--threads", str(threads),
               "--warmup", str(max(warmup, 1)), "--serve", "--dump-output", self.out_path,
               "--dump-input", self.in_path]
        env = dict(os.environ, OMP_NUM_THREADS=str(threads))
        if conv_path:  # esm's conv path policy (include/esm/ops/dispatch.h reads ESM_CONV_PATH)
            env["ESM_CONV_PATH"] = conv_path
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
        self.header: List[str] = []
        while True:
            line = self._line()
            self.header.append(line)
            if line == "ready":
                break
        self.out: Optional[np.ndarray] = None

    def _line(self) -> str:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line:
            rc = self.proc.wait()
            raise RuntimeError(f"esm-bench exited (status {rc}) before answering")
        return line.strip()

    def run(self) -> float:
        assert self.proc.stdin is not None
        self.proc.stdin.write("run\n")
        self.proc.stdin.flush()
        line = self._line()
        if not line.startswith("run_ms="):
            raise RuntimeError(f"esm-bench: unexpected answer {line!r}")
        if self.out is None:
            self.out = np.load(self.out_path)
        return float(line.split("=", 1)[1])

    def close(self) -> str:
        assert self.proc.stdin is not None
        self.proc.stdin.write("quit\n")
        self.proc.stdin.flush()
        summary = self._line()
        self.proc.wait()
        return summary


# ---------------------------------------------------------------------------

def stats(ts: List[float]) -> Tuple[float, float, float]:
    return statistics.median(ts), min(ts), max(ts)


def max_abs(a: Optional[np.ndarray], b: Optional[np.ndarray]) -> float:
    if a is None or b is None:
        return float("nan")
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    b = np.asarray(b, dtype=np.float64).reshape(-1)
    if a.shape != b.shape:
        return float("nan")
    return float(np.max(np.abs(a - b)))


def bench_variant(variant: str, a, tmp: str) -> Dict:
    import onnxruntime as ort
    import torch

    h, w, T = a.height, a.width, a.threads
    peers_wanted = a.peers
    left, right = make_input(h, w)
    res: Dict = {"variant": variant, "times": {}, "notes": []}

    model = build_torch_model(variant)
    peers = []
    esm = None
    if "esm" in peers_wanted:
        esm = EsmPeer(a.esm_bench, variant, h, w, T, a.warmup, tmp, a.esm_conv_path)
        got = np.load(esm.in_path)
        same = got.shape == (2, 3, h, w) and np.array_equal(got[0:1], left) and np.array_equal(got[1:2], right)
        res["input_identical"] = bool(same)
        if not same:
            raise RuntimeError("esm-bench's input differs from this script's: the formulas disagree")
        peers.append(esm)
    if "ort" in peers_wanted:
        os.makedirs(a.onnx_dir, exist_ok=True)
        path = os.path.join(a.onnx_dir, f"esmstereo_{variant}_{h}x{w}_op{a.opset}.onnx")
        if not os.path.exists(path) or a.reexport:
            secs = export_onnx(model, left, right, path, a.opset)
            res["notes"].append(f"ONNX export {secs:.1f} s -> {path}")
        peers.append(OrtPeer(path, T, left, right))
    if "torch" in peers_wanted:
        peers.append(TorchPeer(model, T, left, right))

    for p in peers:  # esm-bench did its own warm-up
        if p is not esm:
            for _ in range(a.warmup):
                p.run()
    times: Dict[str, List[float]] = {p.name: [] for p in peers}
    for r in range(a.rounds):
        for k in range(len(peers)):
            p = peers[(r + k) % len(peers)]
            time.sleep(a.gap)
            t = p.run()
            times[p.name].append(t)
            print(f"  [{variant}] round {r + 1}/{a.rounds} {p.name}: {t:.1f} ms", file=sys.stderr, flush=True)
    if esm is not None:
        res["esm_summary"] = esm.close()
    res["times"] = times
    outs = {p.name: p.out for p in peers}
    names = [p.name for p in peers]
    res["diffs"] = {}
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            res["diffs"][(names[i], names[j])] = max_abs(outs[names[i]], outs[names[j]])
    ref = outs.get("PyTorch eager")
    if ref is None and names:
        ref = outs[names[0]]
    res["out_range"] = (float(np.min(ref)), float(np.max(ref))) if ref is not None else (float("nan"),) * 2
    res["versions"] = f"torch {torch.__version__}, onnxruntime {ort.__version__}, numpy {np.__version__}"
    return res


def markdown(results: List[Dict], a) -> str:
    lines = []
    lines.append(f"| variant | input | threads | runtime | median ms | min ms | max ms | vs esm (median) |")
    lines.append("|---|---|---|---|---|---|---|---|")
    for r in results:
        t = r["times"]
        esm_med = statistics.median(t["esm"]) if "esm" in t else None
        for name, ts in t.items():
            med, mn, mx = stats(ts)
            ratio = "1.00" if name == "esm" else (f"{med / esm_med:.2f}x" if esm_med else "-")
            lines.append(f"| {r['variant']} | {a.height}x{a.width} | {a.threads} | {name} | {med:.1f} | {mn:.1f} | "
                         f"{mx:.1f} | {ratio} |")
    lines.append("")
    lines.append("Ratios are the runtime's median over esm's: ORT/esm and PyTorch/esm (> 1: esm is faster).")
    lines.append("")
    lines.append("| variant | pair | max abs diff (px) | output range (px) |")
    lines.append("|---|---|---|---|")
    for r in results:
        lo, hi = r["out_range"]
        for (x, y), d in r["diffs"].items():
            lines.append(f"| {r['variant']} | {x} vs {y} | {d:.3g} | {lo:.2f} .. {hi:.2f} |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--esm-bench", default=os.path.join(REPO, "build-bench", "esm-bench"),
                    help="path to the esm-bench executable")
    ap.add_argument("--variants", default="S-gwc,M-gwc,L-gwc",
                    help="comma-separated: S-gwc, M-gwc, L-gwc, S-nc, M-nc, L-nc")
    ap.add_argument("--height", type=int, default=384)
    ap.add_argument("--width", type=int, default=1248)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--opset", type=int, default=17, choices=range(13, 18), metavar="13..17")
    ap.add_argument("--onnx-dir", default=os.path.join(tempfile.gettempdir(), "esm-onnx"),
                    help="where the exported .onnx files go (keep it outside the repository)")
    ap.add_argument("--reexport", action="store_true", help="export again even if the .onnx file exists")
    ap.add_argument("--peers", default="esm,ort,torch", help="subset of esm,ort,torch")
    ap.add_argument("--gap", type=float, default=0.05, help="seconds of pause before each timed run")
    ap.add_argument("--esm-conv-path", default="", choices=["", "auto", "ref", "fast"],
                    help="run esm-bench with ESM_CONV_PATH set to this (ref: the scalar reference convs); "
                         "default: esm's own default")
    ap.add_argument("--results", default="", help="append the table (with machine, commit, date) to this file")
    ap.add_argument("--label", default="", help="a heading note for --results (e.g. 'reference paths')")
    a = ap.parse_args()

    a.peers = [p.strip() for p in a.peers.split(",") if p.strip()]
    bad = [p for p in a.peers if p not in ("esm", "ort", "torch")]
    if bad or not a.peers:
        ap.error(f"--peers: unknown {bad}; choose from esm, ort, torch")
    if a.height % 32 or a.width % 32 or a.height <= 0 or a.width <= 0:
        ap.error("--height and --width must be positive multiples of 32")
    if a.rounds < 1 or a.threads < 1 or a.warmup < 0:
        ap.error("--rounds and --threads must be >= 1, --warmup >= 0")
    variants = [v.strip() for v in a.variants.split(",") if v.strip()]
    for v in variants:
        vv, _, c = v.partition("-")
        if vv not in ("S", "M", "L") or c not in ("gwc", "nc"):
            ap.error(f"unknown variant {v!r}")
    if "esm" in a.peers and not os.access(a.esm_bench, os.X_OK):
        ap.error(f"--esm-bench {a.esm_bench!r} is not an executable (build it: cmake --build build-bench "
                 "--target esm-bench)")
    onnx_abs = os.path.abspath(a.onnx_dir)
    if "ort" in a.peers and (onnx_abs + os.sep).startswith(REPO + os.sep):
        print(f"warning: --onnx-dir {onnx_abs} is inside the repository; do not commit .onnx files",
              file=sys.stderr)

    import torch

    torch.set_num_threads(a.threads)
    results = []
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="esm-peers-") as tmp:
        for v in variants:
            print(f"{v}: {a.height}x{a.width}, {a.threads} threads, {a.rounds} rounds", file=sys.stderr, flush=True)
            results.append(bench_variant(v, a, tmp))

    commit = git_commit()
    cpu = lscpu_model()
    isa = isa_flags()
    date = datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    head = [f"machine: {cpu}; ISA: {isa}; {os.cpu_count()} logical CPUs visible",
            f"commit {commit}, {date}; threads {a.threads}; {a.rounds} interleaved rounds after "
            f"{a.warmup} warm-up; input 1x3x{a.height}x{a.width}; synthetic weights seed {SEED}; ONNX opset {a.opset}",
            results[0]["versions"] if results else "",
            f"load average before/after: {load0[0]:.2f} / {os.getloadavg()[0]:.2f} (1 min)"]
    if "esm" in a.peers:
        head.append(f"esm-bench: {os.path.relpath(os.path.abspath(a.esm_bench), REPO)} ({esm_build_info(a.esm_bench)}); "
                    f"ESM_CONV_PATH={a.esm_conv_path or os.environ.get('ESM_CONV_PATH', '(unset)')}; "
                    f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', '(unset)')}, "
                    f"GOMP_SPINCOUNT={os.environ.get('GOMP_SPINCOUNT', '(unset)')} "
                    f"(all unset: esm-bench bounds the spin itself, GOMP_SPINCOUNT=5000; "
                    f"ONNX Runtime's own thread pool spins by default); "
                    f"ESM_PAIR_PARALLEL={os.environ.get('ESM_PAIR_PARALLEL', '(unset: paired with 2 threads)')}")
    for r in results:
        if "esm_summary" in r:
            head.append(f"esm-bench {r['variant']} summary: {r['esm_summary']}")
        for n in r["notes"]:
            head.append(f"{r['variant']}: {n}")
        if "input_identical" in r:
            head.append(f"{r['variant']}: esm-bench input identical to numpy's: {r['input_identical']}")
    table = markdown(results, a)
    print("\n".join("- " + h for h in head if h))
    print()
    print(table)
    if a.results:
        title = f"## {date}, commit {commit}" + (f": {a.label}" if a.label else "")
        block = title + "\n\n" + "\n".join("- " + h for h in head if h) + "\n\n" + table + "\n\n"
        new = not os.path.exists(a.results)
        with open(a.results, "a") as fh:
            if new:
                fh.write("# Benchmark results\n\nAppended by bench/compare_peers.py (esm vs ONNX Runtime vs "
                         "PyTorch eager, same synthetic weights and input, interleaved rounds).\n\n")
            fh.write(block)
        print(f"\nappended to {a.results}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
