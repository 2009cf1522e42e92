#!/usr/bin/env python3
# Golden tensors for the convolution family and BatchNorm (tests/test_ops_conv.cpp).
#
# Regenerate (from the repository root; Debian's torch 1.13, CPU only):
#   /usr/bin/python3 tools/golden/gen_conv.py
# It rewrites tests/golden/conv/*.npy (float32 data, int64 parameter vectors).
#
# Inputs and weights are random float32 with fixed seeds (seed = crc32 of the
# case name). Expected outputs are computed by PyTorch in float64 from those
# exact float32 values and then rounded to float32, so they are the exact
# result up to one float32 rounding: a float32 implementation is then judged
# only by its own error.
#
# Per case NAME the files are NAME_x, NAME_w, NAME_b (when it has a bias),
# NAME_y (expected output) and NAME_p (int64 parameters, layout below).
#   c2_*  conv2d            p = [sh, sw, ph, pw, dh, dw, groups, act, has_bias]
#   ct2_* conv_transpose2d  p = [sh, sw, ph, pw, oph, opw, dh, dw, groups, act, has_bias]
#   c3_*  conv3d            p = [sd, sh, sw, pd, ph, pw, dd, dh, dw, groups, act, has_bias]
#   ct3_* conv_transpose3d  p = [sd, sh, sw, pd, ph, pw, opd, oph, opw, dd, dh, dw, groups, act, has_bias]
#   bn_*  batchnorm         files x, gamma, beta, mean, var, y; p = [act, k] with eps = 10^-k
#   fold_<conv case>        a conv case (same files and p) with BN folded in: also gamma,
#                           beta, mean, var, wf, bf (folded weight/bias, computed in float64
#                           and rounded once), y = act(BN(conv(x, w, b))), and
#                           q = [transposed, k] with eps = 10^-k; p's act applies after BN.
# act codes follow esm::Activation: none 0, relu 1, relu6 2, gelu 3, silu 4, sigmoid 5.
import os
import zlib

import numpy as np
import torch
import torch.nn.functional as F

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
OUT = os.path.join(ROOT, "tests", "golden", "conv")
ACT = {"none": 0, "relu": 1, "relu6": 2, "gelu": 3, "silu": 4, "sigmoid": 5}


def act_fn(name, y):
    if name == "none":
        return y
    if name == "relu":
        return F.relu(y)
    if name == "relu6":
        return F.relu6(y)
    if name == "gelu":
        return F.gelu(y)  # exact (erf)
    if name == "silu":
        return F.silu(y)
    if name == "sigmoid":
        return torch.sigmoid(y)
    raise ValueError(name)


def gen(name):
    g = torch.Generator()
    g.manual_seed(zlib.crc32(name.encode()))
    return g


def randn(g, *shape):
    return torch.randn(*shape, generator=g, dtype=torch.float32)


def uniform(g, lo, hi, *shape):
    return torch.rand(*shape, generator=g, dtype=torch.float32) * (hi - lo) + lo


def save(name, t):
    if isinstance(t, torch.Tensor):
        t = t.detach().numpy()
    t = np.ascontiguousarray(t)
    if t.dtype.kind == "f":
        t = t.astype(np.float32)
    np.save(os.path.join(OUT, name + ".npy"), t)


def tup(v, n):
    return tuple(v) if isinstance(v, (tuple, list)) else (v,) * n


def make_conv(name, kind, n, cin, cout, spatial, k, stride=1, pad=0, dil=1, groups=1, out_pad=0,
              bias=True, act="none"):
    """Random x, w, b for one conv case; returns (tensors, params, forward(x, w, b) in float64)."""
    nd = 3 if kind in ("c3", "ct3") else 2
    k, stride, pad, dil, out_pad = (tup(v, nd) for v in (k, stride, pad, dil, out_pad))
    transposed = kind in ("ct2", "ct3")
    g = gen(name)
    x = randn(g, n, cin, *spatial)
    if transposed:
        wshape = (cin, cout // groups) + k
        fan = (cin // groups) * int(np.prod(k)) / int(np.prod(stride))
    else:
        wshape = (cout, cin // groups) + k
        fan = (cin // groups) * int(np.prod(k))
    bound = float(np.sqrt(3.0 / max(fan, 1.0)))
    w = uniform(g, -bound, bound, *wshape)
    b = uniform(g, -0.5, 0.5, cout) if bias else None

    def fwd(x64, w64, b64):
        if kind == "c2":
            return F.conv2d(x64, w64, b64, stride, pad, dil, groups)
        if kind == "c3":
            return F.conv3d(x64, w64, b64, stride, pad, dil, groups)
        if kind == "ct2":
            return F.conv_transpose2d(x64, w64, b64, stride, pad, out_pad, groups, dil)
        return F.conv_transpose3d(x64, w64, b64, stride, pad, out_pad, groups, dil)

    if transposed:
        p = list(stride) + list(pad) + list(out_pad) + list(dil)
    else:
        p = list(stride) + list(pad) + list(dil)
    p += [groups, ACT[act], 1 if bias else 0]
    return x, w, b, np.array(p, dtype=np.int64), fwd


def conv_case(name, kind, **kw):
    assert name.startswith(kind + "_")
    act = kw.get("act", "none")
    x, w, b, p, fwd = make_conv(name, kind, **kw)
    y = act_fn(act, fwd(x.double(), w.double(), None if b is None else b.double()))
    save(name + "_x", x)
    save(name + "_w", w)
    if b is not None:
        save(name + "_b", b)
    save(name + "_y", y)
    save(name + "_p", p)
    return name


def bn_stats(g, c):
    gamma = uniform(g, 0.5, 1.5, c)
    beta = uniform(g, -0.5, 0.5, c)
    mean = uniform(g, -0.5, 0.5, c)
    var = uniform(g, 0.25, 2.0, c)
    return gamma, beta, mean, var


def bn_case(name, shape, act="none", eps_exp=5):
    g = gen(name)
    c = shape[1]
    x = randn(g, *shape)
    gamma, beta, mean, var = bn_stats(g, c)
    eps = 10.0 ** -eps_exp
    y = F.batch_norm(x.double(), mean.double(), var.double(), gamma.double(), beta.double(), False, 0.0, eps)
    y = act_fn(act, y)
    for k, v in dict(x=x, gamma=gamma, beta=beta, mean=mean, var=var, y=y).items():
        save(f"{name}_{k}", v)
    save(name + "_p", np.array([ACT[act], eps_exp], dtype=np.int64))
    return name


def fold_case(name, kind, eps_exp=5, **kw):
    """conv (no act) -> BN -> act; also the folded weight and bias in float64."""
    assert name.startswith("fold_" + kind + "_")
    act = kw.pop("act", "none")
    x, w, b, p, fwd = make_conv(name, kind, act=act, **kw)
    transposed = kind in ("ct2", "ct3")
    cout = kw["cout"]
    g = gen(name + "/bn")
    gamma, beta, mean, var = bn_stats(g, cout)
    eps = 10.0 ** -eps_exp
    z = fwd(x.double(), w.double(), None if b is None else b.double())
    y = act_fn(act, F.batch_norm(z, mean.double(), var.double(), gamma.double(), beta.double(), False, 0.0, eps))
    # Folding, float64 then one rounding (the formula esm::ops::fold_batchnorm documents).
    s = gamma.double().numpy() / np.sqrt(var.double().numpy() + eps)
    w64 = w.double().numpy()
    bshape = [1] * w64.ndim
    bshape[1 if transposed else 0] = cout
    wf = w64 * s.reshape(bshape)
    b64 = b.double().numpy() if b is not None else np.zeros(cout)
    bf = (b64 - mean.double().numpy()) * s + beta.double().numpy()
    for k, v in dict(x=x, w=w, gamma=gamma, beta=beta, mean=mean, var=var, y=y, wf=wf, bf=bf).items():
        save(f"{name}_{k}", v)
    if b is not None:
        save(name + "_b", b)
    save(name + "_p", p)
    save(name + "_q", np.array([1 if transposed else 0, eps_exp], dtype=np.int64))
    return name


def main():
    os.makedirs(OUT, exist_ok=True)
    for f in os.listdir(OUT):
        if f.endswith(".npy"):
            os.remove(os.path.join(OUT, f))
    torch.manual_seed(0)
    cases = []
    # conv2d
    cases += [
        conv_case("c2_3x3_s1_p1", "c2", n=1, cin=8, cout=12, spatial=(16, 20), k=3, pad=1),
        conv_case("c2_3x3_s1_p1_c64", "c2", n=1, cin=64, cout=32, spatial=(8, 10), k=3, pad=1, bias=False,
                  act="gelu"),
        conv_case("c2_3x3_s2_p1_odd", "c2", n=1, cin=6, cout=10, spatial=(13, 17), k=3, stride=2, pad=1,
                  bias=False, act="gelu"),
        conv_case("c2_stem_s2", "c2", n=1, cin=3, cout=16, spatial=(32, 40), k=3, stride=2, pad=1, bias=False),
        conv_case("c2_5x5_p1", "c2", n=1, cin=5, cout=7, spatial=(14, 19), k=5, pad=1, bias=False, act="gelu"),
        conv_case("c2_1x1_p1", "c2", n=1, cin=12, cout=9, spatial=(9, 11), k=1, pad=1, act="gelu"),
        conv_case("c2_dw7x7_p3", "c2", n=1, cin=16, cout=16, spatial=(13, 21), k=7, pad=3, groups=16),
        conv_case("c2_dw3x3_s2_n2", "c2", n=2, cin=8, cout=8, spatial=(11, 15), k=3, stride=2, pad=1, groups=8,
                  bias=False, act="relu6"),
        conv_case("c2_g2_n2", "c2", n=2, cin=8, cout=6, spatial=(11, 13), k=3, pad=1, groups=2, act="relu"),
        conv_case("c2_g4", "c2", n=1, cin=16, cout=8, spatial=(10, 12), k=3, pad=1, groups=4, act="relu6"),
        conv_case("c2_dil2", "c2", n=1, cin=4, cout=5, spatial=(15, 18), k=3, pad=2, dil=2, act="silu"),
        conv_case("c2_asym", "c2", n=2, cin=3, cout=4, spatial=(12, 23), k=(3, 5), stride=(2, 1), pad=(1, 2),
                  dil=(1, 2), act="sigmoid"),
        conv_case("c2_w37_silu", "c2", n=1, cin=24, cout=20, spatial=(5, 37), k=3, pad=1, act="silu"),
        conv_case("c2_valid_s3_k2", "c2", n=1, cin=3, cout=5, spatial=(10, 14), k=2, stride=3, bias=False),
        conv_case("c2_pad_gt_half", "c2", n=1, cin=2, cout=3, spatial=(4, 5), k=3, pad=(3, 2), act="relu"),
        conv_case("c2_kernel_eq_input", "c2", n=1, cin=4, cout=6, spatial=(3, 5), k=(3, 5)),
        conv_case("c2_1x1_head", "c2", n=1, cin=16, cout=1, spatial=(7, 9), k=1, act="sigmoid"),
    ]
    # conv_transpose2d
    cases += [
        conv_case("ct2_4x4_s2_p1", "ct2", n=1, cin=8, cout=6, spatial=(7, 9), k=4, stride=2, pad=1, bias=False),
        conv_case("ct2_4x4_s2_p1_n2_gelu", "ct2", n=2, cin=5, cout=4, spatial=(6, 11), k=4, stride=2, pad=1,
                  act="gelu"),
        conv_case("ct2_outpad", "ct2", n=1, cin=4, cout=3, spatial=(5, 7), k=3, stride=2, pad=1, out_pad=1,
                  act="relu"),
        conv_case("ct2_groups2", "ct2", n=1, cin=6, cout=4, spatial=(5, 6), k=3, stride=2, groups=2, act="silu"),
        conv_case("ct2_depthwise", "ct2", n=1, cin=4, cout=4, spatial=(5, 7), k=4, stride=2, pad=1, groups=4,
                  bias=False),
        conv_case("ct2_dil2_outpad", "ct2", n=1, cin=3, cout=2, spatial=(6, 5), k=3, pad=1, dil=2, out_pad=1,
                  act="sigmoid"),
        conv_case("ct2_asym", "ct2", n=2, cin=3, cout=5, spatial=(4, 6), k=(4, 3), stride=(2, 3), pad=(0, 1),
                  out_pad=(1, 2), act="relu6"),
        conv_case("ct2_s1_p0", "ct2", n=1, cin=3, cout=2, spatial=(3, 4), k=2),
    ]
    # conv3d
    cases += [
        conv_case("c3_3x3x3_s1_p1", "c3", n=1, cin=4, cout=6, spatial=(5, 7, 9), k=3, pad=1, bias=False,
                  act="gelu"),
        conv_case("c3_3x3x3_s2_p1", "c3", n=1, cin=8, cout=8, spatial=(6, 9, 11), k=3, stride=2, pad=1, bias=False,
                  act="gelu"),
        conv_case("c3_1x1x1", "c3", n=1, cin=8, cout=1, spatial=(4, 5, 7), k=1),
        conv_case("c3_odd_n2", "c3", n=2, cin=2, cout=3, spatial=(3, 13, 17), k=3, pad=1, act="relu"),
        conv_case("c3_groups_dil_asym", "c3", n=1, cin=4, cout=6, spatial=(5, 10, 7), k=(3, 3, 2),
                  stride=(1, 2, 2), pad=(0, 2, 1), dil=(1, 2, 1), groups=2, act="silu"),
    ]
    # conv_transpose3d
    cases += [
        conv_case("ct3_4x4x4_s2_p1", "ct3", n=1, cin=8, cout=4, spatial=(3, 5, 6), k=4, stride=2, pad=1,
                  bias=False),
        conv_case("ct3_4x4x4_s2_p1_to1", "ct3", n=1, cin=8, cout=1, spatial=(3, 4, 5), k=4, stride=2, pad=1,
                  bias=False),
        conv_case("ct3_outpad_groups_n2", "ct3", n=2, cin=4, cout=6, spatial=(3, 3, 4), k=3, stride=2, pad=1,
                  out_pad=1, groups=2, act="gelu"),
        conv_case("ct3_asym_dil", "ct3", n=1, cin=3, cout=2, spatial=(3, 4, 5), k=(3, 2, 3), stride=(1, 2, 2),
                  pad=(1, 0, 1), out_pad=(0, 1, 0), dil=(2, 1, 1), act="relu"),
    ]
    # batchnorm
    cases += [
        bn_case("bn_r4_n2", (2, 6, 5, 7)),
        bn_case("bn_r4_gelu", (1, 5, 9, 11), act="gelu"),
        bn_case("bn_r4_eps3_relu6", (1, 3, 4, 17), act="relu6", eps_exp=3),
        bn_case("bn_r5", (1, 4, 3, 5, 6)),
        bn_case("bn_r5_n2_silu", (2, 3, 2, 4, 5), act="silu"),
    ]
    # folding BN into the preceding conv
    cases += [
        fold_case("fold_c2_3x3_gelu", "c2", n=1, cin=8, cout=12, spatial=(9, 13), k=3, pad=1, bias=False,
                  act="gelu"),
        fold_case("fold_c2_1x1_p1_gelu", "c2", n=1, cin=6, cout=5, spatial=(7, 8), k=1, pad=1, bias=False,
                  act="gelu"),
        fold_case("fold_c2_bias_silu", "c2", n=2, cin=4, cout=6, spatial=(6, 7), k=3, stride=2, pad=1, act="silu"),
        fold_case("fold_c2_dw_relu6", "c2", n=1, cin=8, cout=8, spatial=(9, 10), k=3, pad=1, groups=8, bias=False,
                  act="relu6", eps_exp=3),
        fold_case("fold_ct2_4x4_s2_p1_gelu", "ct2", n=1, cin=6, cout=4, spatial=(5, 7), k=4, stride=2, pad=1,
                  bias=False, act="gelu"),
        fold_case("fold_c3_3x3x3_gelu", "c3", n=1, cin=4, cout=8, spatial=(4, 5, 6), k=3, pad=1, bias=False,
                  act="gelu"),
        fold_case("fold_ct3_4x4x4_s2_p1_gelu", "ct3", n=1, cin=8, cout=4, spatial=(2, 3, 4), k=4, stride=2, pad=1,
                  bias=False, act="gelu"),
    ]
    total = sum(os.path.getsize(os.path.join(OUT, f)) for f in os.listdir(OUT))
    print(f"wrote {len(cases)} cases, {len(os.listdir(OUT))} files, {total} bytes to {OUT}")
    assert total < 2 * 1024 * 1024, "goldens must stay under 2 MB"


if __name__ == "__main__":
    main()
