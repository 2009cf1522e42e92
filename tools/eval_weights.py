#!/usr/bin/env python3
"""Evaluate ESMStereo weights (through the C++ tools) against OpenCV StereoSGBM.

    /usr/bin/python3 tools/eval_weights.py --weights weights/esmstereo_S_gwc.esmw \
        --build build --out /tmp/esm_eval [--synthetic 16] [--threads 2]

For every scene under --data (default /work/shared/data/stereo; all of
kitti2012, kitti2015, middlebury2001/2003/2005/2006/2014, eth3d, sceneflow)
and for --synthetic N held-out procedural scenes (tools/synth_stereo.py):

  * ours: BUILD/esm-depth --weights W --left L --right R --out-pfm ours.pfm
  * SGBM: cv2.StereoSGBM_create (settings in SGBM_SETTINGS below) on the same
    images; its holes (invalid disparities, negative after /16, including the
    left numDisparities-wide strip it cannot match) are written as disparity
    0, so they count as errors (|0 - gt| = gt) and stay finite in the EPE.
  * both PFMs are scored by BUILD/esm-eval against the ground truth in its
    original format (KITTI 16-bit PNG, PFM, Middlebury PNG with its divisor)
    with --max-disp 192, over the "all" region (every valid GT pixel; the
    Middlebury v2 all.png mask where it exists) and, in a second table, the
    non-occluded region (Middlebury masks) and KITTI 2012's reflective GT.

A scene whose largest GT disparity exceeds 192 px at its stored resolution
(only middlebury2006/Aloe_full_opencv, 43..211 px) is downscaled by 2 (then
4, ...) until it fits: images with cv2.INTER_AREA, GT and masks by taking
every 2nd pixel (GT values halved, written as PFM with inf = invalid). Both
methods see the same downscaled images.

Held-out synthetic scenes: seeds EVAL_SEED_BASE + SYNTH_SEED_OFFSET + k,
k = 0..N-1, where EVAL_SEED_BASE (2e9) is read from tools/train.py (training
seeds are seed * 1e8 + i < 2e9). The extra offset (1e6) keeps them apart from
the 2e9 + k scenes that train.py's periodic and --eval evaluations use, so no
checkpoint was ever selected on them. Rendered by synth_stereo.sample(seed, H,
W, augment=True, occlude=False) as train.py's evaluation does, written as
left/right PNG + GT PFM under OUT/synthetic/.

Outputs: OUT/results.md (tables), OUT/results.csv (one row per scene, region
and method), OUT/pred/*.pfm (predictions), OUT/log.txt (tool output).
"""

import argparse
import csv
import glob
import hashlib
import os
import re
import subprocess
import sys
import time

import numpy as np

try:
    import cv2
except ImportError:  # pragma: no cover
    sys.exit("eval_weights.py: OpenCV for /usr/bin/python3 is missing: apt-get install -y python3-opencv")

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
sys.path.insert(0, HERE)

MAX_DISP = 192
SYNTH_SEED_OFFSET = 1_000_000
BS = 5
SGBM_SETTINGS = dict(minDisparity=0, numDisparities=192, blockSize=BS, P1=8 * 3 * BS * BS, P2=32 * 3 * BS * BS,
                     disp12MaxDiff=1, preFilterCap=63, uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                     mode=cv2.STEREO_SGBM_MODE_SGBM)
SGBM_HOLE_VALUE = 0.0

# ---------------------------------------------------------------------------
# scenes


def _first(d, *names):
    for n in names:
        p = os.path.join(d, n)
        if os.path.exists(p):
            return p
    return None


def scene_spec(data, dataset, d):
    """-> dict(left, right, gt, fmt ('kitti'|'pfm'|'png'), divisor, regions {name: (gt, mask, mask_min)})
    or None when the folder is not a scene this script knows."""
    left = _first(d, "left.png", "left.jpg")
    right = _first(d, "right.png", "right.jpg")
    if not left or not right:
        return None
    s = dict(dataset=dataset, name=os.path.basename(d), dir=d, left=left, right=right, divisor=None)
    mb_div = {"tsukuba": 16, "venus": 8, "cones_quarter": 4, "teddy_quarter": 4}
    if dataset == "kitti2015":
        s.update(gt=os.path.join(d, "disp_occ_0.png"), fmt="kitti")
        s["regions"] = {"all": (s["gt"], None, None)}
    elif dataset == "kitti2012":
        s.update(gt=os.path.join(d, "disp_occ.png"), fmt="kitti")
        s["regions"] = {"all": (s["gt"], None, None)}
        refl = os.path.join(d, "disp_refl_occ.png")
        if os.path.exists(refl):
            s["regions"]["refl"] = (refl, None, None)
    elif dataset == "middlebury2014":
        s.update(gt=os.path.join(d, "disp0GT.pfm"), fmt="pfm")
        m = os.path.join(d, "mask0nocc.png")
        s["regions"] = {"all": (s["gt"], m, 128), "nonocc": (s["gt"], m, 255)} if os.path.exists(m) else \
            {"all": (s["gt"], None, None)}
    elif dataset in ("middlebury2001", "middlebury2003"):
        s.update(gt=_first(d, "groundtruth.png", "disp2.png"), fmt="png", divisor=mb_div.get(s["name"]))
        s["regions"] = {}
        for region, f in (("all", "all.png"), ("nonocc", "nonocc.png")):
            m = os.path.join(d, f)
            if os.path.exists(m):
                s["regions"][region] = (s["gt"], m, 255)
        s["regions"].setdefault("all", (s["gt"], None, None))
    elif dataset == "middlebury2005":
        s.update(gt=os.path.join(d, "disp1.png"), fmt="png", divisor=2)  # half size, GT in full-size units
        s["regions"] = {"all": (s["gt"], None, None)}
    elif dataset == "middlebury2006":
        gt = glob.glob(os.path.join(d, "*GT.png"))
        s.update(gt=gt[0] if gt else None, fmt="png", divisor=1)  # full size
        s["regions"] = {"all": (s["gt"], None, None)}
    elif dataset == "eth3d":
        s.update(gt=_first(d, "disp0GT.pfm", "disp0.pfm"), fmt="pfm")
        s["regions"] = {"all": (s["gt"], None, None)}
    elif dataset == "sceneflow":
        gt = sorted(glob.glob(os.path.join(d, "disparity*.pfm")))
        s.update(gt=gt[0] if gt else None, fmt="pfm")
        s["regions"] = {"all": (s["gt"], None, None)}
    else:
        return None
    if not s["gt"] or not os.path.exists(s["gt"]) or (s["fmt"] == "png" and not s["divisor"]):
        return None
    return s


def discover(data):
    scenes, unknown = [], []
    for ds in sorted(os.listdir(data)):
        p = os.path.join(data, ds)
        if not os.path.isdir(p):
            continue
        for sc in sorted(os.listdir(p)):
            d = os.path.join(p, sc)
            if not os.path.isdir(d):
                continue
            s = scene_spec(data, ds, d)
            (scenes if s else unknown).append(s or d)
    return scenes, unknown


# ---------------------------------------------------------------------------
# I/O


def read_pfm(path):
    with open(path, "rb") as f:
        magic = f.readline().strip()
        assert magic == b"Pf", f"{path}: not a single-channel PFM"
        dims = f.readline().split()
        while len(dims) < 2:
            dims += f.readline().split()
        w, h = int(dims[0]), int(dims[1])
        scale = float(f.readline().strip())
        a = np.frombuffer(f.read(w * h * 4), dtype="<f4" if scale < 0 else ">f4").reshape(h, w)
    return np.flipud(a).astype(np.float32)


def write_pfm(path, a):
    a = np.asarray(a, np.float32)
    h, w = a.shape
    with open(path + ".tmp", "wb") as f:
        f.write(f"Pf\n{w} {h}\n-1\n".encode())
        f.write(np.ascontiguousarray(np.flipud(a)).astype("<f4").tobytes())
    os.replace(path + ".tmp", path)


def decode_gt(path, fmt, divisor):
    """GT as float32 px, NaN = invalid."""
    if fmt == "pfm":
        g = read_pfm(path)
    elif fmt == "kitti":
        v = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        assert v is not None and v.dtype == np.uint16, f"{path}: not a 16-bit PNG"
        g = v.astype(np.float32) / 256.0
    else:
        v = cv2.imread(path, cv2.IMREAD_GRAYSCALE)  # palette PNGs decode through their grey palette
        assert v is not None, path
        g = v.astype(np.float32) / float(divisor)
    g = g.copy()
    g[~np.isfinite(g) | (g <= 0)] = np.nan
    return g


# ---------------------------------------------------------------------------
# tools


class Log:
    def __init__(self, path):
        self.f = open(path, "w")

    def __call__(self, *a):
        line = " ".join(str(x) for x in a)
        print(line, flush=True)
        self.f.write(line + "\n")
        self.f.flush()


def run(cmd, log):
    t = time.time()
    p = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    dt = time.time() - t
    log.f.write("$ " + " ".join(cmd) + f"\n{p.stdout}(rc {p.returncode}, {dt:.2f} s)\n")
    log.f.flush()
    return p.returncode, p.stdout, dt


def esm_eval(build, pred, gt, fmt, divisor, mask, mask_min, log):
    cmd = [os.path.join(build, "esm-eval"), "--pred", pred, "--gt", gt, "--gt-format", fmt,
           "--max-disp", str(MAX_DISP)]
    if fmt == "png":
        cmd += ["--divisor", str(divisor)]
    if mask:
        cmd += ["--mask", mask, "--mask-min", str(mask_min)]
    rc, out, _ = run(cmd, log)
    if rc != 0:
        log("  esm-eval failed:", out.strip().splitlines()[-1] if out.strip() else rc)
        return None
    last = [ln for ln in out.splitlines() if ln.startswith("epe=")][-1]
    r = {k: float(v) for k, v in (kv.split("=") for kv in last.split())}
    return r


def run_ours(build, weights, left, right, out_pfm, threads, log):
    cmd = [os.path.join(build, "esm-depth"), "--weights", weights, "--left", left, "--right", right,
           "--out-pfm", out_pfm, "--threads", str(threads)]
    rc, out, dt = run(cmd, log)
    if rc != 0:
        log("  esm-depth failed:", out.strip().splitlines()[-1] if out.strip() else rc)
        return None
    m = re.search(r": ([0-9.]+) ms \(", out)
    return float(m.group(1)) / 1000 if m else dt


def run_sgbm(left, right, out_pfm):
    L = cv2.imread(left, cv2.IMREAD_COLOR)
    R = cv2.imread(right, cv2.IMREAD_COLOR)
    sgbm = cv2.StereoSGBM_create(**SGBM_SETTINGS)
    t = time.time()
    raw = sgbm.compute(L, R)
    dt = time.time() - t
    d = raw.astype(np.float32) / 16.0
    hole = raw < 0  # invalid: (minDisparity - 1) * 16
    d[hole] = SGBM_HOLE_VALUE
    write_pfm(out_pfm, d)
    return dt, hole


# ---------------------------------------------------------------------------
# main


def prepare_scene(s, work, log):
    """Downscale by 2 until the GT fits MAX_DISP; returns the files to use."""
    g = decode_gt(s["gt"], s["fmt"], s["divisor"])
    s["gt_max"] = float(np.nanmax(g))
    s["size"] = (g.shape[1], g.shape[0])
    f = 1
    while s["gt_max"] / f > MAX_DISP:
        f *= 2
    s["factor"] = f
    if f == 1:
        return
    d = os.path.join(work, "inputs", s["dataset"] + "_" + s["name"])
    os.makedirs(d, exist_ok=True)
    for k in ("left", "right"):
        im = cv2.imread(s[k], cv2.IMREAD_COLOR)
        im = cv2.resize(im, (im.shape[1] // f, im.shape[0] // f), interpolation=cv2.INTER_AREA)
        p = os.path.join(d, k + ".png")
        cv2.imwrite(p, im)
        s[k] = p
    h, w = g.shape[0] // f, g.shape[1] // f
    regions = {}
    for region, (gt, mask, mmin) in s["regions"].items():
        gg = decode_gt(gt, s["fmt"], s["divisor"])[:h * f:f, :w * f:f] / f
        gp = os.path.join(d, f"gt_{region}.pfm")
        write_pfm(gp, np.where(np.isnan(gg), np.inf, gg))
        mp = None
        if mask:
            mm = cv2.imread(mask, cv2.IMREAD_GRAYSCALE)[:h * f:f, :w * f:f]
            mp = os.path.join(d, f"mask_{region}.png")
            cv2.imwrite(mp, mm)
        regions[region] = (gp, mp, mmin)
    s["regions"] = regions
    s["fmt"], s["divisor"] = "pfm", None
    s["gt_max"] /= f
    log(f"  {s['dataset']}/{s['name']}: GT up to {s['gt_max'] * f:.1f} px > {MAX_DISP}: downscaled by {f} "
        f"to {w}x{h}")


def synthetic_scenes(n, H, W, work, log):
    if n <= 0:
        return []
    import synth_stereo
    base = 2_000_000_000
    m = re.search(r"^EVAL_SEED_BASE\s*=\s*([0-9_]+)", open(os.path.join(HERE, "train.py")).read(), re.M)
    if m:
        base = int(m.group(1).replace("_", ""))
    d = os.path.join(work, "synthetic")
    os.makedirs(d, exist_ok=True)
    out = []
    for k in range(n):
        seed = base + SYNTH_SEED_OFFSET + k
        l, r, g = synth_stereo.sample(seed, H, W, augment=True, occlude=False)
        name = f"seed_{seed}"
        lp, rp, gp = (os.path.join(d, f"{name}_{x}") for x in ("left.png", "right.png", "gt.pfm"))
        cv2.imwrite(lp, cv2.cvtColor(l, cv2.COLOR_RGB2BGR))
        cv2.imwrite(rp, cv2.cvtColor(r, cv2.COLOR_RGB2BGR))
        gg = g.astype(np.float32).copy()
        gg[~(gg > 0)] = np.inf
        write_pfm(gp, gg)
        out.append(dict(dataset="synthetic", name=name, left=lp, right=rp, gt=gp, fmt="pfm", divisor=None,
                        regions={"all": (gp, None, None)}, gt_max=float(np.nanmax(g)), size=(W, H), factor=1))
    log(f"  {n} held-out synthetic scenes {W}x{H}, seeds {base + SYNTH_SEED_OFFSET}..{base + SYNTH_SEED_OFFSET + n - 1}")
    return out


def sha256(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for b in iter(lambda: f.read(1 << 20), b""):
            h.update(b)
    return h.hexdigest()


def fmt_pct(x):
    return "n/a" if x is None else f"{100 * x:.1f}"


def fmt_epe(x):
    return "n/a" if x is None else (f"{x:.2f}" if x < 1000 else f"{x:.0f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", required=True, help=".esmw or PyTorch checkpoint for esm-depth")
    ap.add_argument("--build", required=True, help="CMake build folder with esm-depth and esm-eval")
    ap.add_argument("--out", required=True, help="output folder (created)")
    ap.add_argument("--data", default="/work/shared/data/stereo")
    ap.add_argument("--synthetic", type=int, default=16, metavar="N", help="held-out synthetic scenes (0 = none)")
    ap.add_argument("--synthetic-size", type=int, nargs=2, default=[256, 512], metavar=("H", "W"))
    ap.add_argument("--threads", type=int, default=2, help="esm-depth --threads")
    ap.add_argument("--only", default="", help="comma-separated dataset names to restrict the real scenes to")
    args = ap.parse_args()

    t_start = time.time()
    for tool in ("esm-depth", "esm-eval"):
        if not os.access(os.path.join(args.build, tool), os.X_OK):
            sys.exit(f"eval_weights.py: {args.build}/{tool} is not built "
                     f"(cmake --build {args.build} --target esm-depth esm-eval)")
    os.makedirs(os.path.join(args.out, "pred"), exist_ok=True)
    log = Log(os.path.join(args.out, "log.txt"))
    cv2.setNumThreads(args.threads)

    scenes, unknown = discover(args.data)
    if args.only:
        keep = set(args.only.split(","))
        scenes = [s for s in scenes if s["dataset"] in keep]
    for u in unknown:
        log(f"  skipping {u}: not a scene layout this script knows (see SOURCES.md)")
    log(f"{len(scenes)} real scenes under {args.data}")
    for s in scenes:
        prepare_scene(s, args.out, log)
    synth = synthetic_scenes(args.synthetic, *args.synthetic_size, args.out, log)

    rows = []
    for s in scenes + synth:
        key = f"{s['dataset']}_{s['name']}"
        ours_pfm = os.path.join(args.out, "pred", key + "_esm.pfm")
        sgbm_pfm = os.path.join(args.out, "pred", key + "_sgbm.pfm")
        t_ours = run_ours(args.build, args.weights, s["left"], s["right"], ours_pfm, args.threads, log)
        t_sgbm, hole = run_sgbm(s["left"], s["right"], sgbm_pfm)
        h, w = hole.shape
        for region, (gt, mask, mmin) in s["regions"].items():
            res = {}
            gt_max = float(np.nanmax(decode_gt(gt, s["fmt"], s["divisor"])))
            for method, pfm, t in (("esm", ours_pfm, t_ours), ("sgbm", sgbm_pfm, t_sgbm)):
                r = esm_eval(args.build, pfm, gt, s["fmt"], s["divisor"], mask, mmin, log) \
                    if t is not None else None
                res[method] = r
                row = dict(set="synthetic" if s["dataset"] == "synthetic" else "real", dataset=s["dataset"],
                           scene=s["name"], region=region, width=w, height=h, downscale=s["factor"],
                           gt_max=round(gt_max, 2), method=method, time_s=round(t, 3) if t else "")
                for k in ("epe", "bad1", "bad2", "bad3", "d1", "valid"):
                    row[k] = (r[k] if k != "valid" else int(r[k])) if r else ""
                row["sgbm_holes_frac"] = round(float(hole.mean()), 4) if method == "sgbm" else ""
                rows.append(row)
            # context only: SGBM over the pixels where it gave an answer (its holes masked out)
            m = np.full(hole.shape, 255, np.uint8)
            if mask:
                mm = cv2.imread(mask, cv2.IMREAD_GRAYSCALE)
                m[mm < mmin] = 0
            m[hole] = 0
            mp = os.path.join(args.out, "pred", f"{key}_{region}_sgbm_answered.png")
            cv2.imwrite(mp, m)
            r = esm_eval(args.build, sgbm_pfm, gt, s["fmt"], s["divisor"], mp, 255, log) if m.any() else None
            row = dict(rows[-1], method="sgbm_answered")
            for k in ("epe", "bad1", "bad2", "bad3", "d1", "valid"):
                row[k] = (r[k] if k != "valid" else int(r[k])) if r else ""
            rows.append(row)
            e, g = res["esm"], res["sgbm"]
            log(f"{key:48s} {region:6s} ours EPE {fmt_epe(e and e['epe']):>7s} bad3 {fmt_pct(e and e['bad3']):>5s}"
                f" D1 {fmt_pct(e and e['d1']):>5s} | SGBM EPE {fmt_epe(g and g['epe']):>7s} "
                f"bad3 {fmt_pct(g and g['bad3']):>5s} D1 {fmt_pct(g and g['d1']):>5s}")

    fields = ["set", "dataset", "scene", "region", "width", "height", "downscale", "gt_max", "method", "epe",
              "bad1", "bad2", "bad3", "d1", "valid", "time_s", "sgbm_holes_frac"]
    with open(os.path.join(args.out, "results.csv"), "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=fields)
        wr.writeheader()
        wr.writerows(rows)

    wall = time.time() - t_start
    md = write_markdown(rows, args, wall)
    with open(os.path.join(args.out, "results.md"), "w") as f:
        f.write(md)
    log(md)
    log(f"wrote {args.out}/results.md and results.csv in {wall:.0f} s")


def pair_table(rows, set_name, region_filter):
    """Markdown lines for (scene, region) pairs; returns lines, list of (ours, sgbm) metric dicts."""
    by = {}
    order = []
    for r in rows:
        if r["set"] != set_name or not region_filter(r["region"]):
            continue
        k = (r["dataset"], r["scene"], r["region"])
        if k not in by:
            by[k] = {}
            order.append(k)
        by[k][r["method"]] = r
    lines = ["| scene | region | size (px) | GT max | EPE ours | EPE SGBM | bad-3 ours | bad-3 SGBM | D1 ours "
             "| D1 SGBM | SGBM holes (% of evaluated) | SGBM bad-3 where it answered | lower bad-3 |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    pairs = []
    for k in order:
        e, g, ga = by[k].get("esm"), by[k].get("sgbm"), by[k].get("sgbm_answered")
        ok = e and g and e["epe"] != "" and g["epe"] != ""
        size = f"{e['width']}x{e['height']}" + (f" (1/{e['downscale']})" if e["downscale"] != 1 else "")
        if ok:
            win = "**ours**" if e["bad3"] < g["bad3"] else ("tie" if e["bad3"] == g["bad3"] else "SGBM")
            pairs.append((e, g))
        else:
            win = "n/a"
        val = (lambda r, m, f: f(r[m]) if r and r[m] != "" else "n/a")
        holes = "n/a"  # share of the evaluated pixels where SGBM gave no answer
        if g and g["valid"] != "":
            holes = fmt_pct(1.0 - (ga["valid"] if ga and ga["valid"] != "" else 0) / g["valid"])
        lines.append(f"| {k[0]}/{k[1]} | {k[2]} | {size} | {e['gt_max']:.0f} | {val(e, 'epe', fmt_epe)} | "
                     f"{val(g, 'epe', fmt_epe)} | {val(e, 'bad3', fmt_pct)} | {val(g, 'bad3', fmt_pct)} | "
                     f"{val(e, 'd1', fmt_pct)} | {val(g, 'd1', fmt_pct)} | {holes} | "
                     f"{val(ga, 'bad3', fmt_pct)} | {win} |")
    if pairs:
        mean = lambda ps, i, m: float(np.mean([p[i][m] for p in ps]))
        lines.append(f"| **mean of {len(pairs)}** | | | | {fmt_epe(mean(pairs, 0, 'epe'))} | "
                     f"{fmt_epe(mean(pairs, 1, 'epe'))} | {fmt_pct(mean(pairs, 0, 'bad3'))} | "
                     f"{fmt_pct(mean(pairs, 1, 'bad3'))} | {fmt_pct(mean(pairs, 0, 'd1'))} | "
                     f"{fmt_pct(mean(pairs, 1, 'd1'))} | | | |")
    return lines, pairs


def summary(pairs, what):
    if not pairs:
        return f"- {what}: nothing evaluated."
    n = len(pairs)
    w3 = sum(e["bad3"] < g["bad3"] for e, g in pairs)
    we = sum(e["epe"] < g["epe"] for e, g in pairs)
    wd = sum(e["d1"] < g["d1"] for e, g in pairs)
    m = lambda i, k: float(np.mean([p[i][k] for p in pairs]))
    avg = "lower" if m(0, "bad3") < m(1, "bad3") else "higher"
    return (f"- {what}: ours has the lower bad-3 on **{w3} of {n}**, the lower EPE on {we} of {n}, the lower D1 "
            f"on {wd} of {n}; mean bad-3 {fmt_pct(m(0, 'bad3'))} % (ours) vs {fmt_pct(m(1, 'bad3'))} % (SGBM): "
            f"ours is {avg} on average; mean EPE {fmt_epe(m(0, 'epe'))} vs {fmt_epe(m(1, 'epe'))} px.")


def write_markdown(rows, args, wall):
    w = os.path.relpath(os.path.abspath(args.weights), REPO) if os.path.abspath(args.weights).startswith(REPO) \
        else args.weights
    try:
        commit = subprocess.run(["git", "-C", REPO, "describe", "--always", "--dirty"], stdout=subprocess.PIPE,
                                stderr=subprocess.DEVNULL, text=True).stdout.strip()
    except OSError:
        commit = "?"
    sg = ", ".join(f"{k}={v}" for k, v in SGBM_SETTINGS.items() if k != "mode") + ", mode=MODE_SGBM"
    out = [f"# ESMStereo (`{w}`) vs OpenCV StereoSGBM", "",
           f"- weights: `{w}` (sha256 {sha256(args.weights)[:16]}), repo {commit}, "
           f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {wall:.0f} s wall",
           f"- ours: `esm-depth --threads {args.threads}` (C++, CPU); SGBM: OpenCV {cv2.__version__} "
           f"`StereoSGBM_create({sg})` on the same colour images; its holes (negative output, incl. the left "
           f"192-px strip it cannot match) are set to disparity {SGBM_HOLE_VALUE:g} and count as errors",
           f"- scored by `esm-eval --max-disp {MAX_DISP}`: EPE (px), bad-3 = % of valid GT pixels with error > 3 px, "
           "D1 = % with error > 3 px and > 5 % of GT (KITTI); lower is better; \"lower bad-3\" names the winner",
           ""]
    lines, real = pair_table(rows, "real", lambda r: r == "all")
    out += ["## Real scenes, all valid GT pixels", ""] + lines + ["", summary(real, "real scenes"), ""]
    lines, other = pair_table(rows, "real", lambda r: r != "all")
    if other:
        out += ["## Real scenes, other regions (Middlebury non-occluded masks, KITTI 2012 reflective GT)", ""] + \
            lines + ["", summary(other, "these regions"), ""]
    lines, syn = pair_table(rows, "synthetic", lambda r: True)
    if syn:
        out += ["## Held-out synthetic scenes (tools/synth_stereo.py)", ""] + lines + \
            ["", summary(syn, "synthetic scenes"), ""]
    return "\n".join(out)


if __name__ == "__main__":
    main()
