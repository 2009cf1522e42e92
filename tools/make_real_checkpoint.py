#!/usr/bin/env python3
"""Write a checkpoint shaped exactly like the reference training script's.

    /usr/bin/python3 tools/make_real_checkpoint.py \
        [--out tests/fixtures/ckpt_real/esmstereo_S_gwc_synthetic.ckpt] [--variant S --cost gwc]

The reference (train_sceneflow.py) wraps the model in nn.DataParallel,
uses optim.AdamW(model.parameters(), lr=1e-3, betas=(0.9, 0.999)) (so the
default weight_decay=0.01, eps=1e-8) and saves
    torch.save({'epoch': epoch, 'model': model.state_dict(),
                'optimizer': optimizer.state_dict()}, path)
Here the weights are the synthetic ones of docs/synthetic-weights.md (seed
2024) and the optimizer has taken ONE step on a zero loss
(0 * sum of the outputs), so its state tensors (step, exp_avg, exp_avg_sq)
exist but are zero.

Keeping the weights bit-exact: AdamW's decoupled weight decay multiplies
every parameter by (1 - lr * weight_decay) even when the gradient is zero,
so the step is taken with the group's lr temporarily set to 0 (then
p * (1 - 0) = p and the Adam update is 0 * ... = 0), and lr is set back to
1e-3 before saving.  The Adam state does not depend on lr, so it is the
state a normal step would have produced.  The forward runs in eval mode so
that BatchNorm's running statistics (and num_batches_tracked = 0) stay the
synthetic ones.  The script checks all of this bit for bit after saving.
"""

from __future__ import annotations

import argparse
import os
import sys

import torch
import torch.nn as nn
import torch.optim as optim

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)

from esmstereo.model import build_model  # noqa: E402
from esmstereo.synthetic import synthetic_state_dict  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--variant", default="S")
    ap.add_argument("--cost", default="gwc")
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--epoch", type=int, default=0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    out = args.out or os.path.join(ROOT, "tests", "fixtures", "ckpt_real",
                                   f"esmstereo_{args.variant}_{args.cost}_synthetic.ckpt")
    torch.set_num_threads(1)

    net = build_model(args.variant, args.cost)
    synth = synthetic_state_dict(net, seed=args.seed)
    net.load_state_dict(synth, strict=True)
    model = nn.DataParallel(net)  # CPU: no device ids, forward calls the module
    optimizer = optim.AdamW(model.parameters(), lr=1e-3, betas=(0.9, 0.999))

    # one step on a zero loss
    model.eval()
    optimizer.zero_grad()
    x = torch.zeros(1, 3, 64, 128)
    outs = model(x, x, train_status=True)
    loss = 0 * sum(o.sum() for o in outs)
    loss.backward()
    for g in optimizer.param_groups:
        g["lr"] = 0.0
    optimizer.step()
    for g in optimizer.param_groups:
        g["lr"] = 1e-3

    os.makedirs(os.path.dirname(out), exist_ok=True)
    torch.save({"epoch": args.epoch, "model": model.state_dict(),
                "optimizer": optimizer.state_dict()}, out)

    # checks
    ck = torch.load(out, map_location="cpu")
    sd = ck["model"]
    assert list(sd.keys()) == ["module." + k for k in synth.keys()], "key list differs"
    for k, v in synth.items():
        w = sd["module." + k]
        assert w.dtype == v.dtype and w.shape == v.shape and torch.equal(w, v), f"{k} changed"
    opt = ck["optimizer"]
    st = opt["state"]
    # parameters that never receive a gradient (the BatchNorms that BasicConv
    # creates but does not use: bn=False in the last deconvs) get no AdamW
    # state, exactly as in real training
    with_grad = [i for i, p in enumerate(net.parameters()) if p.grad is not None]
    assert sorted(st.keys()) == with_grad, "optimizer state differs from the grad-carrying params"
    for s in st.values():
        assert float(s["step"]) == 1.0
        assert not s["exp_avg"].any() and not s["exp_avg_sq"].any()
    g = opt["param_groups"][0]
    assert g["lr"] == 1e-3 and g["weight_decay"] == 0.01 and tuple(g["betas"]) == (0.9, 0.999)
    n_t = len(sd) + sum(len([t for t in s.values() if torch.is_tensor(t)]) for s in st.values())
    print(f"wrote {out} ({os.path.getsize(out) / 1e6:.1f} MB): epoch {ck['epoch']}, "
          f"{len(sd)} model entries (all 'module.'-prefixed, bit-identical to the synthetic "
          f"weights), {len(st)} AdamW states of {len(list(net.parameters()))} params "
          f"(step 1, zero moments), {n_t} tensors in all; "
          f"param_groups: lr {g['lr']} wd {g['weight_decay']} betas {g['betas']} eps {g['eps']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
