#!/usr/bin/env python3
"""Train ESMStereo demo weights on procedural synthetic stereo (CPU).

Loss, optimizer and augmentation follow the reference training code
(M2219/ESMStereo, train_sceneflow.py / models/loss.py), reimplemented:

* loss: smooth L1 (mean) between the full-resolution prediction and the
  ground truth, over pixels with 0 < gt < maxdisp.  For cv_scale 16 (the S
  variant) the reference slices the targets with [0:2:3], which keeps only the
  full-resolution target, and zip() then drops every other output: only the
  first output is supervised, with weight 1.0.  We do the same (the 1/4
  resolution output gets no loss; --aux-weight can change that).
* optimizer: AdamW, betas (0.9, 0.999), default weight decay (0.01).
* lr: reference 1e-3 with halvings at epochs 20, 32, 40, 48, 56 of 60.  Here
  the same milestones are placed at the same fractions of --steps, after a
  short linear warm-up (training from scratch, no ImageNet backbone).
* data: tools/synth_stereo.py, photometric jitter per view and the right-view
  occlusion patch; crop --crop (default 256x512, the reference's).

Checkpoints are written atomically (temp file + os.replace) every
--ckpt-minutes to RUN_DIR/checkpoint_latest.ckpt in the reference's structure
{'epoch': steps_done, 'model': DataParallel state_dict ('module.' keys),
'optimizer': AdamW state}; RUN_DIR/state.json holds the step, the data seed,
the settings and the loss history.  Sample i of the run uses scene seed
seed * 1e8 + i (i = step * batch + b), so --resume replays exactly the same
data sequence.  Held-out scenes use seeds 2e9 + k, disjoint from training.

  train:  python3 tools/train.py --threads 1 [--run-dir tools/runs/S_gwc] [--steps N]
  resume: python3 tools/train.py --threads 1 --resume
  eval:   python3 tools/train.py --eval 50 [--ckpt PATH] [--eval-png out.png]
"""

import argparse
import json
import logging
import math
import os
import shutil
import signal
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import synth_stereo  # noqa: E402

MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)
TRAIN_SEED_STRIDE = 100_000_000
EVAL_SEED_BASE = 2_000_000_000
LR_MILESTONES = (20 / 60, 32 / 60, 40 / 60, 48 / 60, 56 / 60)   # reference epochs / 60
LR_DECAY = 0.5

log = logging.getLogger("train")


def to_tensor(imgs):
    """list of HxWx3 uint8 -> [B,3,H,W] float, x/255 then ImageNet normalisation."""
    x = np.stack(imgs).astype(np.float32) / 255.0
    x = (x - MEAN) / STD
    return torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))


def train_seed(seed, index):
    assert 0 <= seed < 20 and 0 <= index < TRAIN_SEED_STRIDE
    return seed * TRAIN_SEED_STRIDE + index


def make_batch(seeds, H, W, augment=True, occlude=True, align=0.0):
    ls, rs, ds = [], [], []
    for s in seeds:
        l, r, d = synth_stereo.sample(s, H, W, augment=augment, occlude=occlude, align=align)
        ls.append(l)
        rs.append(r)
        ds.append(d)
    return to_tensor(ls), to_tensor(rs), torch.from_numpy(np.stack(ds)), ls, ds


def lr_at(step, args):
    if step < args.warmup:
        return args.lr * (0.1 + 0.9 * step / args.warmup)
    frac = step / max(args.steps, 1)
    return args.lr * LR_DECAY ** sum(frac >= m for m in LR_MILESTONES)


def align_at(step, args):
    """Curriculum: probability of whole-cell (16 px) fronto-parallel surfaces."""
    a0, a1 = args.align_full * args.steps, args.align_end * args.steps
    if step < a0:
        return 1.0
    if step >= a1:
        return 0.0
    return 1.0 - (step - a0) / max(a1 - a0, 1.0)


def init_weight_at(step, args):
    """Weight of the auxiliary loss on the initial (cost-volume) disparity."""
    d0, d1 = args.init_decay[0] * args.steps, args.init_decay[1] * args.steps
    if step < d0:
        return args.init_weight
    if step >= d1:
        return 0.0
    return args.init_weight * (1.0 - (step - d0) / max(d1 - d0, 1.0))


def build(args):
    sys.path.insert(0, HERE)
    from esmstereo.model import build_model
    torch.manual_seed(args.seed)
    model = build_model(args.variant, args.cost, args.maxdisp)
    return nn.DataParallel(model)    # CPU: DataParallel just calls the module


def atomic_torch_save(obj, path):
    tmp = path + ".tmp"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def atomic_json(obj, path):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f)
    os.replace(tmp, path)


def metrics(pred, gt, maxdisp):
    """Reference-style EPE and D1 (|e| > 3 px and > 5 %), per image then mean."""
    epe, d1, bad1 = [], [], []
    for p, g in zip(pred, gt):
        m = (g > 0) & (g < maxdisp)
        e = (p[m] - g[m]).abs()
        epe.append(e.mean().item())
        d1.append(((e > 3) & (e > 0.05 * g[m].abs())).float().mean().item())
        bad1.append((e > 1).float().mean().item())
    return float(np.mean(epe)), float(np.mean(d1)), float(np.mean(bad1))


@torch.no_grad()
def evaluate(model, n, H, W, maxdisp, batch=1, png=None):
    modes = [(m, m.training) for m in model.modules()]
    model.eval()
    res = []
    vis = []
    for k0 in range(0, n, batch):
        seeds = [EVAL_SEED_BASE + k for k in range(k0, min(n, k0 + batch))]
        l, r, d, ls, ds = make_batch(seeds, H, W, augment=True, occlude=False)
        pred = model(l, r, train_status=False)[0]
        res.append(metrics(pred, d, maxdisp))
        if png and len(vis) < 4:
            vis.append((ls[0], ds[0], pred[0].numpy()))
    for m, was in modes:
        m.training = was
    if png and vis:
        from PIL import Image
        rows = [np.concatenate([im, synth_stereo.colour_disp(g), synth_stereo.colour_disp(p)], 1)
                for im, g, p in vis]
        Image.fromarray(np.concatenate(rows, 0)).save(png)
    res = np.array(res)
    return res[:, 0].mean(), res[:, 1].mean(), res[:, 2].mean()


RECALIB_SEED_BASE = 1_900_000_000     # BN re-estimation scenes: disjoint from train and eval


@torch.no_grad()
def set_train_mode(model, freeze_bn):
    """train() everywhere; with freeze_bn, BatchNorm layers stay in eval mode
    (running stats fixed and used, as at deployment; gamma/beta still learn)."""
    model.train()
    if freeze_bn:
        for m in model.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                m.eval()


def recalibrate_bn(model, n_batches, batch, H, W):
    """Re-estimate every BatchNorm's running mean/var as the plain average over
    n_batches training-distribution batches (momentum=None), weights untouched."""
    bns = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    saved = [m.momentum for m in bns]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None
    model.train()
    for k in range(n_batches):
        seeds = [RECALIB_SEED_BASE + k * batch + b for b in range(batch)]
        l, r, _, _, _ = make_batch(seeds, H, W)
        model(l, r, train_status=True)
    for m, mo in zip(bns, saved):
        m.momentum = mo


def run_recalib(args):
    model = build(args)
    path = args.ckpt or os.path.join(args.run_dir, "checkpoint_latest.ckpt")
    ck = torch.load(path, map_location="cpu")
    model.load_state_dict(ck["model"])
    H, W = args.crop
    t = time.time()
    recalibrate_bn(model, args.recalib_bn, args.batch, H, W)
    out = args.out or path.replace(".ckpt", "_bn.ckpt")
    atomic_torch_save({"epoch": ck["epoch"], "model": model.state_dict(),
                       "optimizer": ck["optimizer"]}, out)
    print(f"re-estimated BatchNorm statistics over {args.recalib_bn} batches of {args.batch} "
          f"({time.time() - t:.0f} s): {path} -> {out}")


def setup_logging(path):
    log.setLevel(logging.INFO)
    fmt = logging.Formatter("%(asctime)s %(message)s", "%Y-%m-%d %H:%M:%S")
    for h in ([logging.FileHandler(path)] if path else []) + [logging.StreamHandler(sys.stdout)]:
        h.setFormatter(fmt)
        log.addHandler(h)


def run_eval(args):
    model = build(args)
    path = args.ckpt or os.path.join(args.run_dir, "checkpoint_latest.ckpt")
    ck = torch.load(path, map_location="cpu")
    model.load_state_dict(ck["model"])
    H, W = args.eval_size
    t = time.time()
    epe, d1, bad1 = evaluate(model, args.eval, H, W, args.maxdisp, png=args.eval_png)
    print(f"{path} (step {ck['epoch']}): {args.eval} held-out synthetic scenes {H}x{W} "
          f"(seeds {EVAL_SEED_BASE}..{EVAL_SEED_BASE + args.eval - 1}): "
          f"EPE {epe:.3f} px  D1 {100 * d1:.2f} %  >1px {100 * bad1:.2f} %  "
          f"({(time.time() - t) / args.eval:.2f} s/scene)")


def train(args):
    os.makedirs(args.run_dir, exist_ok=True)
    setup_logging(os.path.join(args.run_dir, "train.log"))
    torch.set_num_threads(args.threads)
    ck_path = os.path.join(args.run_dir, "checkpoint_latest.ckpt")
    st_path = os.path.join(args.run_dir, "state.json")

    model = build(args)
    optimizer = torch.optim.AdamW(model.parameters(), lr=args.lr, betas=(0.9, 0.999))
    H, W = args.crop
    state = {"step": 0, "seed": args.seed, "history": [], "evals": []}
    if args.resume:
        with open(st_path) as f:
            state = json.load(f)
        ck = torch.load(ck_path, map_location="cpu")
        model.load_state_dict(ck["model"])
        optimizer.load_state_dict(ck["optimizer"])
        step = int(ck["epoch"])
        if state["step"] != step:
            log.info(f"state.json step {state['step']} != checkpoint step {step}; using the checkpoint")
        state["step"] = step
        state["history"] = [h for h in state["history"] if h[0] < step]
        state["evals"] = [e for e in state["evals"] if e[0] <= step]
        saved = state["settings"]
        for k in ("seed", "batch", "crop", "variant", "cost", "maxdisp"):
            if saved[k] != getattr(args, k) and not (k == "crop" and list(saved[k]) == list(args.crop)):
                log.info(f"resume: {k} {saved[k]} from state.json overrides {getattr(args, k)}")
                setattr(args, k, saved[k])
        H, W = args.crop
        log.info(f"resumed from {ck_path} at step {step}")
    state["settings"] = {k: getattr(args, k) for k in
                         ("variant", "cost", "maxdisp", "lr", "warmup", "steps", "batch", "crop",
                          "seed", "threads", "aux_weight", "freeze_bn_frac", "recalib_batches", "init_weight",
                          "init_decay", "align_full", "align_end")}
    step = state["step"]
    nparam = sum(p.numel() for p in model.parameters())
    log.info(f"ESMStereo-{args.variant} {args.cost}: {nparam / 1e6:.3f} M params; crop {H}x{W} "
             f"batch {args.batch}; lr {args.lr} warmup {args.warmup} steps {args.steps}; "
             f"threads {args.threads}; start step {step}")

    def save(reason):
        atomic_torch_save({"epoch": step, "model": model.state_dict(),
                           "optimizer": optimizer.state_dict()}, ck_path)
        state["step"] = step
        atomic_json(state, st_path)
        log.info(f"checkpoint step {step} -> {ck_path} ({reason})")

    stop = {"flag": False}

    def on_signal(signum, frame):
        stop["flag"] = True
    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    captured = {}
    # the initial disparity (regressed from the cost volume, 1/s resolution) is the
    # first input of the upsampling module; capture it (with its graph) for the aux loss
    model.module.upsample_module.register_forward_pre_hook(
        lambda mod, inp: captured.__setitem__("init", inp[0]))
    cv = model.module.vol_size
    freeze_at = int(round(args.freeze_bn_frac * args.steps)) if args.freeze_bn_frac > 0 else None
    set_train_mode(model, freeze_at is not None and step >= freeze_at)
    if freeze_at is not None:
        log.info(f"BatchNorm: re-estimated and frozen from step {freeze_at}"
                 + (" (already frozen)" if step >= freeze_at else ""))
    last_ck = time.time()
    t_data = t_model = 0.0
    window = []
    end = min(args.steps, args.stop_at) if args.stop_at else args.steps
    while step < end and not stop["flag"]:
        lr = lr_at(step, args)
        for g in optimizer.param_groups:
            g["lr"] = lr
        if freeze_at is not None and step == freeze_at:
            te = time.time()
            recalibrate_bn(model, args.recalib_batches, args.batch, H, W)
            set_train_mode(model, True)
            log.info(f"step {step}: BatchNorm statistics re-estimated over {args.recalib_batches} "
                     f"batches and frozen ({time.time() - te:.0f} s)")
        t0 = time.time()
        seeds = [train_seed(args.seed, step * args.batch + b) for b in range(args.batch)]
        p_align = align_at(step, args)
        w_init = init_weight_at(step, args)
        left, right, gt, _, _ = make_batch(seeds, H, W, align=p_align)
        t1 = time.time()
        outs = model(left, right, train_status=True)
        mask = (gt > 0) & (gt < args.maxdisp)
        loss = F.smooth_l1_loss(outs[0][mask], gt[mask], reduction="mean")
        loss_init = torch.zeros(())
        if w_init > 0:
            # the S/M/L pipelines upsample without rescaling and the output is x4,
            # so 4 * init is in full-resolution pixels; target: gt averaged per cell
            init = captured["init"][:, 0] * 4
            g = gt.clone()
            g[~mask] = 0
            cnt = F.avg_pool2d(mask[:, None].float(), cv)[:, 0]
            gcell = F.avg_pool2d(g[:, None], cv)[:, 0] / cnt.clamp(min=1e-6)
            cm = cnt > 0.5
            if cm.any():
                loss_init = F.smooth_l1_loss(init[cm], gcell[cm], reduction="mean")
                loss = loss + w_init * loss_init
        if args.aux_weight > 0 and len(outs) > 1:
            h, w = outs[1].shape[-2:]
            gl = F.interpolate(gt[:, None], size=(h, w), mode="nearest")[:, 0]
            ml = (gl > 0) & (gl < args.maxdisp)
            loss = loss + args.aux_weight * F.smooth_l1_loss(outs[1][ml], gl[ml], reduction="mean")
        optimizer.zero_grad()
        if torch.isfinite(loss):
            loss.backward()
            optimizer.step()
        else:
            log.info(f"step {step}: non-finite loss, update skipped")
        with torch.no_grad():
            epe = (outs[0][mask] - gt[mask]).abs().mean().item()
        t2 = time.time()
        t_data += t1 - t0
        t_model += t2 - t1
        state["history"].append([step, round(float(loss.item()), 4), round(epe, 4), round(t2 - t0, 3),
                                 round(float(loss_init.item()), 4)])
        window.append((loss.item(), epe, t2 - t0, loss_init.item()))
        step += 1
        if step % args.log_every == 0 or step == 1:
            a = np.array(window)
            log.info(f"step {step} lr {lr:.2e} align {p_align:.2f} w_init {w_init:.2f} "
                     f"loss {a[:, 0].mean():.3f} EPE {a[:, 1].mean():.2f} init-L {a[:, 3].mean():.2f} "
                     f"s/iter {a[:, 2].mean():.2f} (data {t_data / len(window):.2f})")
            window, t_data, t_model = [], 0.0, 0.0
        if args.eval_every and step % args.eval_every == 0:
            te = time.time()
            e = evaluate(model, args.eval_n, H, W, args.maxdisp)
            state["evals"].append([step, round(e[0], 4), round(e[1], 4), round(e[2], 4)])
            log.info(f"eval step {step}: {args.eval_n} held-out scenes EPE {e[0]:.3f} "
                     f"D1 {100 * e[1]:.2f} % >1px {100 * e[2]:.2f} % ({time.time() - te:.0f} s)")
        if time.time() - last_ck > 60 * args.ckpt_minutes:
            save("periodic")
            last_ck = time.time()
        if args.keep_every and step % args.keep_every == 0:
            save("snapshot")
            snap = os.path.join(args.run_dir, f"checkpoint_{step:06d}.ckpt")
            shutil.copyfile(ck_path, snap + ".tmp")
            os.replace(snap + ".tmp", snap)
            last_ck = time.time()
    save("stop signal" if stop["flag"] else "end")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run-dir", default=os.path.join(HERE, "runs", "S_gwc"))
    ap.add_argument("--variant", default="S")
    ap.add_argument("--cost", default="gwc")
    ap.add_argument("--maxdisp", type=int, default=192)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=8000, help="total optimizer steps (sets the lr schedule)")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--crop", type=int, nargs=2, default=[256, 512], metavar=("H", "W"))
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--aux-weight", type=float, default=0.0,
                    help="loss weight of the 1/4-resolution output (reference S: effectively 0)")
    ap.add_argument("--init-weight", type=float, default=1.0,
                    help="aux smooth-L1 loss on 4 x initial disparity vs per-cell mean gt (not in the reference)")
    ap.add_argument("--init-decay", type=float, nargs=2, default=[0.5, 0.8], metavar=("FROM", "TO"),
                    help="init-weight decays linearly to 0 between these fractions of --steps")
    ap.add_argument("--align-full", type=float, default=0.125,
                    help="fraction of --steps with all surfaces whole-cell aligned (curriculum)")
    ap.add_argument("--align-end", type=float, default=0.375,
                    help="the aligned fraction decays linearly to 0 by this fraction of --steps")
    ap.add_argument("--freeze-bn-frac", type=float, default=0.8,
                    help="at this fraction of --steps, re-estimate BatchNorm stats and train on "
                    "with BN in eval mode (as deployed); 0 = never")
    ap.add_argument("--recalib-batches", type=int, default=50,
                    help="batches for the BatchNorm re-estimation")
    ap.add_argument("--seed", type=int, default=1, help="run seed: model init and data sequence (0..19)")
    ap.add_argument("--ckpt-minutes", type=float, default=5.0)
    ap.add_argument("--keep-every", type=int, default=2000, help="also keep checkpoint_STEP.ckpt every N steps")
    ap.add_argument("--log-every", type=int, default=10)
    ap.add_argument("--eval-every", type=int, default=500)
    ap.add_argument("--eval-n", type=int, default=8, help="held-out scenes for the periodic eval")
    ap.add_argument("--stop-at", type=int, default=0, help="stop (and checkpoint) at this step; "
                    "the schedule still follows --steps")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--eval", type=int, default=0, metavar="N", help="evaluate on N held-out scenes and exit")
    ap.add_argument("--ckpt", default="", help="checkpoint for --eval (default RUN_DIR/checkpoint_latest.ckpt)")
    ap.add_argument("--eval-size", type=int, nargs=2, default=[256, 512], metavar=("H", "W"))
    ap.add_argument("--eval-png", default="", help="with --eval: write left | gt | prediction rows")
    ap.add_argument("--recalib-bn", type=int, default=0, metavar="N",
                    help="re-estimate BatchNorm running stats of --ckpt over N batches, write --out, exit")
    ap.add_argument("--out", default="", help="output of --recalib-bn (default CKPT_bn.ckpt)")
    args = ap.parse_args()
    args.crop = list(args.crop)
    if args.recalib_bn:
        torch.set_num_threads(args.threads)
        run_recalib(args)
        if args.eval:
            args.ckpt = args.out or (args.ckpt or os.path.join(args.run_dir, "checkpoint_latest.ckpt")
                                     ).replace(".ckpt", "_bn.ckpt")
            run_eval(args)
    elif args.eval:
        torch.set_num_threads(args.threads)
        run_eval(args)
    else:
        train(args)


if __name__ == "__main__":
    main()
