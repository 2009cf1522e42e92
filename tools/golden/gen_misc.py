#!/usr/bin/python3
# Golden tensors for the non-convolution ops (tests/test_ops_misc.cpp).
#
# Regenerate (from the repository root; Debian's python3-torch 1.13, CPU):
#   /usr/bin/python3 tools/golden/gen_misc.py
# It rewrites tests/golden/misc/*.npy (little-endian float32 / int64) and is
# deterministic (fixed seeds). If einops is importable (e.g. PYTHONPATH
# pointing at an einops wheel) the channel shuffle is also cross-checked
# against einops.rearrange; otherwise view/permute is used alone.
#
# Every expected output below is computed by PyTorch with the same calls the
# ESMStereo reference makes (F.interpolate, torch.sort, F.softmax,
# nn.PixelShuffle, torch.cat, slicing, ...), written out independently.
import math
import os
import sys

import numpy as np
import torch
import torch.nn.functional as F

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
OUT = os.path.join(ROOT, "tests", "golden", "misc")

torch.set_num_threads(1)


def save(name, t):
    if isinstance(t, torch.Tensor):
        t = t.detach().cpu().numpy()
    t = np.ascontiguousarray(t)
    if t.dtype not in (np.float32, np.int64):
        t = t.astype(np.float32)
    np.save(os.path.join(OUT, name + ".npy"), t)


def randn(seed, *shape):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(*shape, generator=g, dtype=torch.float32)


def randint_f(seed, lo, hi, *shape):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(lo, hi, shape, generator=g).to(torch.float32)


# ---------------------------------------------------------------- squeeze-excite
def squeeze_excite(x, wr, br, we, be):
    # timm SqueezeExcite: mean(H, W) -> conv_reduce -> SiLU -> conv_expand -> sigmoid -> x * gate
    s = x.mean((2, 3), keepdim=True)
    s = F.silu(F.conv2d(s, wr, br))
    s = F.conv2d(s, we, be)
    return x * torch.sigmoid(s)


def gen_se():
    for name, (n, c, h, w, r), seed in [("se_a", (2, 24, 7, 9, 6), 10), ("se_b", (1, 16, 5, 11, 4), 11)]:
        x = randn(seed, n, c, h, w)
        wr = randn(seed + 100, r, c, 1, 1) * 0.3
        br = randn(seed + 200, r) * 0.1
        we = randn(seed + 300, c, r, 1, 1) * 0.3
        be = randn(seed + 400, c) * 0.1
        for k, v in dict(x=x, wr=wr, br=br, we=we, be=be, y=squeeze_excite(x, wr, br, we, be)).items():
            save(f"{name}_{k}", v)


# ---------------------------------------------------------------- layernorm
def layernorm_channels(x, weight):
    # ShuffleMixer LayerNorm: to_3d (b c h w -> b (h w) c), BiasFree_LayerNorm, to_4d
    b, c, h, w = x.shape
    t = x.permute(0, 2, 3, 1).reshape(b, h * w, c)
    mu = t.mean(-1, keepdim=True)
    sigma = t.var(-1, keepdim=True, unbiased=False)
    t = (t - mu) / torch.sqrt(sigma + 1e-5) * weight
    return t.reshape(b, h, w, c).permute(0, 3, 1, 2).contiguous()


def gen_layernorm():
    cases = [
        ("ln_a", randn(20, 2, 16, 7, 9), randn(21, 16)),
        ("ln_b", randn(22, 1, 8, 5, 13) * 2.0 + 3.0, torch.rand(8, generator=torch.Generator().manual_seed(23)) + 0.5),
        ("ln_c", randn(24, 1, 32, 3, 4) * 0.5 - 1.0, randn(25, 32)),
    ]
    for name, x, wt in cases:
        save(f"{name}_x", x)
        save(f"{name}_w", wt)
        save(f"{name}_y", layernorm_channels(x, wt))


# ---------------------------------------------------------------- pixel / channel shuffle
def channel_shuffle(x, g):
    # einops: 'b (g d) h w -> b (d g) h w'
    b, c, h, w = x.shape
    d = c // g
    return x.view(b, g, d, h, w).permute(0, 2, 1, 3, 4).reshape(b, d * g, h, w).contiguous()


def gen_shuffles():
    for name, shape, r, seed in [("ps2", (2, 64, 5, 7), 2, 30), ("ps4", (1, 128, 3, 5), 4, 31)]:
        x = randn(seed, *shape)
        y = torch.nn.PixelShuffle(r)(x)
        save(f"{name}_x", x)
        save(f"{name}_y", y)
        save(f"{name}_silu", torch.nn.SiLU()(y))
    try:
        import einops  # noqa: F401
        have_einops = True
    except ImportError:
        have_einops = False
    for name, shape, g, seed in [("cs16", (2, 16, 5, 7), 8, 32), ("cs8", (1, 8, 3, 5), 8, 33),
                                 ("cs32", (1, 32, 3, 3), 8, 34), ("cs12g4", (1, 12, 2, 3), 4, 35)]:
        x = randn(seed, *shape)
        y = channel_shuffle(x, g)
        if have_einops:
            assert torch.equal(y, einops.rearrange(x, "b (g d) h w -> b (d g) h w", g=g)), name
        save(f"{name}_x", x)
        save(f"{name}_y", y)
    print("channel shuffle cross-checked with einops:", have_einops)


# ---------------------------------------------------------------- concat / crop / pad
def gen_concat_crop_pad():
    a, b, c = randn(40, 2, 3, 5, 7), randn(41, 2, 5, 5, 7), randn(42, 2, 1, 5, 7)
    save("cat4_a", a), save("cat4_b", b), save("cat4_c", c)
    save("cat4_y", torch.cat((a, b, c), 1))
    a, b = randn(43, 1, 8, 3, 4, 5), randn(44, 1, 16, 3, 4, 5)
    save("cat5_a", a), save("cat5_b", b)
    save("cat5_y", torch.cat((a, b), dim=1))
    a, b = randn(45, 2, 3, 4, 5), randn(46, 2, 3, 4, 2)
    save("cat4d3_a", a), save("cat4d3_b", b)
    save("cat4d3_y", torch.cat((a, b), dim=-1))
    a, b = randn(47, 1, 2, 3, 4, 5), randn(48, 1, 2, 1, 4, 5)
    save("cat5d2_a", a), save("cat5d2_b", b)
    save("cat5d2_y", torch.cat((a, b), dim=2))
    # aggregation: conv3_up[:, :, 0:D, 0:H, 0:W] with the skip's D, H, W
    x = randn(49, 1, 8, 7, 9, 11)
    save("crop5_x", x)
    save("crop5_y", x[:, :, 0:6, 0:8, 0:10].contiguous())
    # up_refinement: conv3_up[:, 0:C, 0:H, 0:W]
    x = randn(50, 1, 32, 9, 13)
    save("crop4_x", x)
    save("crop4_y", x[:, 0:16, 0:7, 0:11].contiguous())
    x = randn(51, 2, 5, 6, 7)
    save("cropoff_x", x)
    save("cropoff_y", x[1:2, 1:4, 2:5, 3:7].contiguous())
    # KITTI convention: pad top and right
    x = randn(52, 1, 3, 5, 7)
    save("padtr_x", x)
    save("padtr_y", F.pad(x, (0, 5, 3, 0)))
    x = randn(53, 2, 2, 4, 3)
    save("padall_x", x)
    save("padall_y", F.pad(x, (1, 2, 3, 4), value=1.5))


# ---------------------------------------------------------------- resize
def nearest_float_differs():
    # A (in, out, dst) where PyTorch's float32 rule floor(float(dst) * (float(in) / out))
    # differs from the exact floor(dst * in / out): proves the float rule is matched.
    for i in range(2, 40):
        for o in range(2, 80):
            if o == i or o == 2 * i:
                continue
            s = np.float32(i) / np.float32(o)
            for d in range(o):
                f = int(np.floor(np.float32(d) * s))
                if min(f, i - 1) != min((d * i) // o, i - 1):
                    return i, o
    return None


def gen_resize():
    cases_size = [  # name, shape, (out_h, out_w), mode
        ("near_up_odd", (2, 3, 7, 9), (15, 17), "nearest"),
        ("near_up2", (1, 2, 7, 9), (14, 18), "nearest"),
        ("near_down", (1, 2, 15, 17), (7, 9), "nearest"),
        ("near_mixed", (1, 1, 5, 5), (13, 3), "nearest"),
        ("near_x3", (1, 1, 3, 7), (9, 21), "nearest"),
        ("bil_size_up", (1, 2, 7, 9), (15, 17), "bilinear"),
        ("bil_size_down", (1, 2, 15, 17), (7, 9), "bilinear"),
        ("bil_size_mix", (1, 1, 4, 6), (4, 13), "bilinear"),
        ("bil_s15_size", (1, 1, 5, 7), (7, 10), "bilinear"),
        ("bil_size_c3", (2, 3, 5, 7), (7, 10), "bilinear"),   # separable kernel, odd sizes
        ("bil_hw1", (1, 3, 1, 1), (3, 4), "bilinear"),        # H == W == 1: channels-last kernel
    ]
    hit = nearest_float_differs()
    print("nearest: float rule differs from the exact rational rule for (in, out) =", hit)
    if hit is not None:
        cases_size.append(("near_float", (1, 1, hit[0], hit[0]), (hit[1], hit[1]), "nearest"))
    for k, (name, shape, size, mode) in enumerate(cases_size):
        x = randn(60 + k, *shape)
        kw = {} if mode == "nearest" else {"align_corners": False}
        save(f"{name}_x", x)
        save(f"{name}_y", F.interpolate(x, size=size, mode=mode, **kw))
    cases_scale = [  # name, shape, scale_factor, mode
        ("bil_s2", (2, 3, 7, 9), 2, "bilinear"),
        ("bil_s4", (1, 2, 5, 6), 4, "bilinear"),
        ("bil_s15", (1, 1, 5, 7), 1.5, "bilinear"),
        ("bil_s17", (1, 1, 6, 5), 1.7, "bilinear"),
        ("bil_s05", (1, 1, 8, 10), 0.5, "bilinear"),
        ("near_s2", (1, 2, 3, 5), 2, "nearest"),
        ("near_s23", (1, 1, 3, 4), 2.3, "nearest"),
        # C == 1 (the model's disparity maps): PyTorch's channels-last kernel
        ("bil_s2c1", (2, 1, 7, 9), 2, "bilinear"),
        ("bil_s4c1", (1, 1, 5, 6), 4, "bilinear"),
        ("bil_s2c1_big", (1, 1, 12, 39), 2, "bilinear"),
    ]
    for k, (name, shape, sf, mode) in enumerate(cases_scale):
        x = randn(80 + k, *shape)
        kw = {} if mode == "nearest" else {"align_corners": False}
        save(f"{name}_x", x)
        save(f"{name}_y", F.interpolate(x, scale_factor=sf, mode=mode, **kw))
    # one input through scale_factor=1.5 and through size=(7, 10): the two coordinate rules differ
    x = randn(99, 1, 1, 5, 7)
    save("bil_s15pair_x", x)
    save("bil_s15pair_scale", F.interpolate(x, scale_factor=1.5, mode="bilinear", align_corners=False))
    save("bil_s15pair_size", F.interpolate(x, size=(7, 10), mode="bilinear", align_corners=False))


# ---------------------------------------------------------------- elementwise
def gen_elementwise():
    a, b = randn(100, 2, 3, 4, 5), randn(101, 2, 3, 4, 5)
    save("add_same_a", a), save("add_same_b", b), save("add_same_y", a + b)
    vol, att = randn(102, 2, 8, 12, 5, 7), randn(103, 2, 8, 1, 5, 7)  # S: volume * att.unsqueeze(2)
    save("mul_att_a", vol), save("mul_att_b", att), save("mul_att_y", vol * att)
    a, b = randn(104, 2, 4, 5, 7), randn(105, 7)
    save("add_low_a", a), save("add_low_b", b), save("add_low_y", a + b)
    a, b = randn(106, 2, 1, 5), randn(107, 1, 4, 1)
    save("mul_both_a", a), save("mul_both_b", b), save("mul_both_y", a * b)
    a, b = randn(108, 2, 3, 4, 5), randn(109, 1, 3, 1, 1)
    save("mul_chan_a", a), save("mul_chan_b", b), save("mul_chan_y", a * b)
    x = randn(110, 1, 1, 6, 7) * 10
    save("scale4_x", x), save("scale4_y", x * 4)


# ---------------------------------------------------------------- cost volumes
def gwc_volume(fl, fr, maxdisp, groups):
    # build_gwc_volume: per disparity, group-wise mean of fL(x) * fR(x - d), 0 where x < d
    b, c, h, w = fl.shape
    vol = fl.new_zeros([b, groups, maxdisp, h, w])
    for d in range(maxdisp):
        if d == 0:
            prod = fl * fr
            vol[:, :, 0] = prod.view(b, groups, c // groups, h, w).mean(dim=2)
        elif d < w:
            prod = fl[:, :, :, d:] * fr[:, :, :, :-d]
            vol[:, :, d, :, d:] = prod.view(b, groups, c // groups, h, w - d).mean(dim=2)
    return vol


def norm_corr_volume(fl, fr, maxdisp):
    # build_norm_correlation_volume: mean over C of (fL/(|fL|+1e-5)) * (fR/(|fR|+1e-5)), 0 where x < d
    b, c, h, w = fl.shape
    vol = fl.new_zeros([b, 1, maxdisp, h, w])

    def corr(a, r):
        an = a / (torch.norm(a, 2, 1, True) + 1e-05)
        rn = r / (torch.norm(r, 2, 1, True) + 1e-05)
        return torch.mean(an * rn, dim=1, keepdim=True)

    for d in range(maxdisp):
        if d == 0:
            vol[:, :, 0] = corr(fl, fr)
        elif d < w:
            vol[:, :, d, :, d:] = corr(fl[:, :, :, d:], fr[:, :, :, :-d])
    return vol


def gen_cost_volumes():
    gwc_cases = [  # name, (n, c, h, w), D, G
        ("gwc_a", (2, 64, 5, 11), 12, 32),
        ("gwc_b", (1, 64, 4, 9), 12, 32),    # max_disp > W
        ("gwc_c", (1, 64, 3, 30), 24, 32),
        ("gwc_d", (1, 16, 3, 7), 5, 4),
        ("gwc_e", (1, 64, 1, 37), 48, 32),
    ]
    for k, (name, shape, D, G) in enumerate(gwc_cases):
        fl, fr = randn(120 + 2 * k, *shape), randn(121 + 2 * k, *shape)
        save(f"{name}_fl", fl), save(f"{name}_fr", fr)
        save(f"{name}_y", gwc_volume(fl, fr, D, G))
    nc_cases = [
        ("nc_a", (2, 64, 5, 11), 12),
        ("nc_b", (1, 64, 4, 9), 12),         # max_disp > W
        ("nc_c", (1, 32, 3, 20), 24),
        ("nc_d", (1, 64, 2, 53), 48),
    ]
    for k, (name, shape, D) in enumerate(nc_cases):
        fl, fr = randn(140 + 2 * k, *shape), randn(141 + 2 * k, *shape)
        if name == "nc_a":  # all-zero feature pixels: norm 0 -> 0 / (0 + 1e-5) = 0
            fl[0, :, 1, 4] = 0
            fr[1, :, 2, 0] = 0
        save(f"{name}_fl", fl), save(f"{name}_fr", fr)
        save(f"{name}_y", norm_corr_volume(fl, fr, D))


# ---------------------------------------------------------------- regression
def regression_topk(cost, k):
    # the reference's regression_topk with disparity samples 0..D-1
    n, D, h, w = cost.shape
    samples = torch.arange(0, D, dtype=cost.dtype).view(1, D, 1, 1).repeat(n, 1, h, w)
    _, ind = cost.sort(1, True)
    pool = ind[:, :k]
    c = torch.gather(cost, 1, pool)
    prob = F.softmax(c, 1)
    s = torch.gather(samples, 1, pool)
    return torch.sum(s * prob, dim=1, keepdim=True), pool


def disparity_regression(cost):
    D = cost.shape[1]
    vals = torch.arange(0, D, dtype=cost.dtype).view(1, D, 1, 1)
    return torch.sum(cost * vals, 1, keepdim=False).unsqueeze(1)


# 48 costs built (McIlroy's adversary against median-of-3 quicksort, then two
# pairs of values merged into exact ties) so that libstdc++'s introsort hits
# its depth limit and finishes with heapsort: exercises that fallback with ties.
ADVERSARIAL_48 = [
    -38, -1, -36, -3, -47, -5, -39, -7, -43, -9, -37, -11, -45, -13, -35, -15,
    -41, -17, -20, -19, -46, -44, -42, -42, 0, -2, -4, -6, -8, -10, -12, -14,
    -16, -18, -34, -31, -32, -31, -31, -27, -29, -25, -26, -23, -24, -21, -22, -33]
ADVERSARIAL_48_DISTINCT = [
    -38, -1, -36, -3, -47, -5, -39, -7, -43, -9, -37, -11, -45, -13, -35, -15,
    -41, -17, -20, -19, -46, -44, -42, -40, 0, -2, -4, -6, -8, -10, -12, -14,
    -16, -18, -34, -31, -32, -29, -30, -27, -28, -25, -26, -23, -24, -21, -22, -33]
# Same construction with a three-way tie for the maximum (indices 1, 24, 47):
# torch keeps 24 and 47 (a stable order would keep 1 and 24).
ADVERSARIAL_48_TOPTIE = [
    -38, 0, -36, -3, -47, -5, -39, -7, -43, -9, -37, -11, -45, -13, -35, -15,
    -41, -17, -20, -19, -46, -44, -42, -40, 0, -2, -4, -6, -8, -10, -12, -14,
    -16, -18, -34, -31, -32, -29, -30, -27, -28, -25, -26, -23, -24, -21, -22, 0]


def gen_regression():
    for k, (name, shape) in enumerate([("tk_rand48", (2, 48, 5, 7)), ("tk_rand24", (1, 24, 4, 6)),
                                       ("tk_rand12", (1, 12, 3, 5))]):
        cost = randn(160 + k, *shape)
        pred, pool = regression_topk(cost, 2)
        save(f"{name}_cost", cost), save(f"{name}_y", pred), save(f"{name}_idx", pool)
    # exact ties (small integer costs), full sort order saved too
    tie_cases = [("tk_ties48", (1, 48, 4, 8), 4), ("tk_ties24", (1, 24, 3, 5), 3),
                 ("tk_ties17", (1, 17, 2, 6), 3), ("tk_ties12", (1, 12, 3, 4), 2),
                 ("tk_ties64", (1, 64, 2, 4), 6)]
    for k, (name, shape, levels) in enumerate(tie_cases):
        cost = randint_f(170 + k, 0, levels, *shape)
        cost[0, :, 0, 0] = 1.0          # all D costs equal
        cost[0, :, 0, 1] = 0.0
        cost[0, 3, 0, 1] = 1.0          # one winner, D-1 tied for second
        cost[0, :, 1, 0] = 0.0
        cost[0, shape[1] - 1, 1, 0] = 2.0   # winner last, ties for second
        pred, pool = regression_topk(cost, 2)
        _, order = cost.sort(1, True)
        save(f"{name}_cost", cost), save(f"{name}_y", pred), save(f"{name}_idx", pool)
        save(f"{name}_order", order)
    # near ties: the top three within a few float32 ulps of each other
    cost = randn(180, 1, 48, 6, 6).numpy()
    rng = np.random.default_rng(181)
    for y in range(6):
        for x in range(6):
            idx = rng.choice(48, size=3, replace=False)
            top = np.float32(cost[0, :, y, x].max() + 0.5)
            steps = [0, 1, 2] if (y + x) % 2 == 0 else [0, 0, 1]
            for i, s in zip(idx, steps):
                v = top
                for _ in range(s):
                    v = np.nextafter(v, np.float32(np.inf), dtype=np.float32)
                cost[0, i, y, x] = v
    cost = torch.from_numpy(cost)
    pred, pool = regression_topk(cost, 2)
    _, order = cost.sort(1, True)
    save("tk_near48_cost", cost), save("tk_near48_y", pred), save("tk_near48_idx", pool)
    save("tk_near48_order", order)
    # introsort's heapsort fallback, with and without ties
    cost = torch.tensor([ADVERSARIAL_48, ADVERSARIAL_48_DISTINCT, ADVERSARIAL_48_TOPTIE],
                        dtype=torch.float32).t().reshape(1, 48, 1, 3)
    cost = cost.contiguous()
    pred, pool = regression_topk(cost, 2)
    _, order = cost.sort(1, True)
    save("tk_adv48_cost", cost), save("tk_adv48_y", pred), save("tk_adv48_idx", pool)
    save("tk_adv48_order", order)
    # k = 3 (generality)
    cost = randn(185, 1, 24, 3, 4)
    pred, pool = regression_topk(cost, 3)
    save("tk_k3_cost", cost), save("tk_k3_y", pred), save("tk_k3_idx", pool)
    # weighted sum (S, M)
    for k, (name, shape) in enumerate([("rw24", (2, 24, 5, 7)), ("rw12", (1, 12, 4, 6)), ("rw48", (1, 48, 3, 3))]):
        cost = randn(190 + k, *shape)
        save(f"{name}_cost", cost), save(f"{name}_y", disparity_regression(cost))


def main():
    os.makedirs(OUT, exist_ok=True)
    for f in os.listdir(OUT):
        if f.endswith(".npy"):
            os.remove(os.path.join(OUT, f))
    gen_se()
    gen_layernorm()
    gen_shuffles()
    gen_concat_crop_pad()
    gen_resize()
    gen_elementwise()
    gen_cost_volumes()
    gen_regression()
    total = sum(os.path.getsize(os.path.join(OUT, f)) for f in os.listdir(OUT))
    print(f"torch {torch.__version__}: wrote {len(os.listdir(OUT))} files, {total} bytes to {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
