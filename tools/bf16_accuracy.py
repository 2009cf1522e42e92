# bf16 vs fp32 accuracy of esm-depth on the real scenes of ../shared/data/stereo (issue #9).
# usage: /usr/bin/python3 tools/bf16_accuracy.py BUILD_DIR WEIGHTS OUT_DIR   (BUILD_DIR holds esm-depth and esm-eval)
import subprocess, sys, os, numpy as np
B = sys.argv[1]; W = sys.argv[2]; OUT = sys.argv[3]
D = "/work/shared/data/stereo"
scenes = [  # (dir, gt, extra esm-eval args)
 ("kitti2015/000000_10", "disp_occ_0.png", []), ("kitti2015/000001_10", "disp_occ_0.png", []),
 ("kitti2012/000000_10", "disp_occ.png", []), ("kitti2012/000001_10", "disp_occ.png", []),
 ("middlebury2014/Motorcycle_trainingQ", "disp0GT.pfm", []),
 ("middlebury2003/cones_quarter", "disp2.png", ["--divisor", "4"]), ("middlebury2003/teddy_quarter", "disp2.png", ["--divisor", "4"]),
 ("middlebury2001/tsukuba", "groundtruth.png", ["--divisor", "16"]), ("middlebury2001/venus", "groundtruth.png", ["--divisor", "8"]),
 ("middlebury2005/Reindeer_half", "disp1.png", ["--divisor", "2"]),
 ("middlebury2006/Aloe_full_opencv", "aloeGT.png", ["--divisor", "1"]),
 ("eth3d/playground_1l", "disp0.pfm", []), ("sceneflow/flyingthings3d_TEST_A_0000_0006", "disparity_left_0006.pfm", []),
]
def read_pfm(p):
    with open(p, "rb") as f:
        assert f.readline().strip() == b"Pf"
        w, h = map(int, f.readline().split()); s = float(f.readline())
        a = np.frombuffer(f.read(), dtype="<f4" if s < 0 else ">f4").reshape(h, w)
    return np.flipud(a).astype(np.float64)
def img(d, stem):
    for e in (".png", ".jpg"):
        if os.path.exists(os.path.join(d, stem + e)): return os.path.join(d, stem + e)
rows = []; tot_n = 0; tot_abs = 0.0; tot_gt1 = 0
for sc, gt, ex in scenes:
    d = os.path.join(D, sc); res = {}
    for prec in ("fp32", "bf16"):
        pfm = os.path.join(OUT, sc.replace("/", "_") + "_" + prec + ".pfm")
        subprocess.run([B + "/esm-depth", "--weights", W, "--left", img(d, "left"), "--right", img(d, "right"),
                        "--out-pfm", pfm, "--threads", "2", "--precision", prec], check=True, capture_output=True)
        ev = subprocess.run([B + "/esm-eval", "--pred", pfm, "--gt", os.path.join(d, gt)] + ex, check=True,
                            capture_output=True, text=True).stdout.strip().splitlines()[-1]
        kv = dict(t.split("=") for t in ev.split())
        res[prec] = (read_pfm(pfm), float(kv["epe"]), float(kv["d1"]))
    a, b = res["fp32"][0], res["bf16"][0]
    diff = np.abs(a - b); n = diff.size
    rows.append((sc, a.shape[1], a.shape[0], diff.mean(), (diff > 1).mean(), diff.max(), res["fp32"][1], res["bf16"][1], res["fp32"][2], res["bf16"][2]))
    tot_n += n; tot_abs += diff.sum(); tot_gt1 += (diff > 1).sum()
    print(rows[-1], flush=True)
print("| scene | size | mean abs diff (px) | > 1 px | max diff (px) | EPE fp32 | EPE bf16 | D1 fp32 | D1 bf16 |")
print("|---|---|---|---|---|---|---|---|---|")
for r in rows:
    print("| %s | %dx%d | %.4f | %.3f%% | %.2f | %.3f | %.3f | %.2f%% | %.2f%% |" % (r[0], r[1], r[2], r[3], 100*r[4], r[5], r[6], r[7], 100*r[8], 100*r[9]))
print("| all (pixel-weighted) | | %.4f | %.3f%% | | | | | |" % (tot_abs / tot_n, 100.0 * tot_gt1 / tot_n))
