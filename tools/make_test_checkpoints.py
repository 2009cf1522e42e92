#!/usr/bin/python3
"""Writes the small PyTorch checkpoints tests/test_checkpoint.cpp reads.

Regenerate (from the repository root; needs torch and numpy):

    /usr/bin/python3 tools/make_test_checkpoints.py

Output, in tests/fixtures/ckpt/:
  dp_adamw.pth    torch.save({'epoch': 3, 'model': sd, 'optimizer': opt.state_dict()})
                  of an nn.DataParallel model (keys 'module.*') after one AdamW step
  bare.pth        torch.save(model.state_dict()) (no 'module.' prefix)
  half.pth        the bare state dict after model.half() (float16 storages)
  dtypes.pth      one tensor per storage type, a 0-dim and an empty tensor, an nn.Parameter
  noncontig.pth   views sharing one storage: transposed, sliced (offset + strides),
                  expanded (stride 0), permuted
  extras.pth      {'epoch': 7, 'state_dict': sd, 'device': torch.device, 'args': {...}}
  legacy.pth      torch.save(sd, f, _use_new_zipfile_serialization=False)
  deflate.pth     bare.pth re-zipped with ZIP_DEFLATED (must be refused)
  expected/<name>/manifest.txt + NNN.npy: what the loader must return for each
                  loadable file (tensor index, name without 'module.', source dtype,
                  saved shape; values as float32, or int64 for integer tensors)
"""
import os
import sys
import zipfile

import numpy as np
import torch
import torch.nn as nn

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "tests", "fixtures", "ckpt")


class Tiny(nn.Module):
    def __init__(self):
        super().__init__()
        self.feature = nn.Sequential(nn.Conv2d(3, 8, 3, padding=1, bias=False), nn.BatchNorm2d(8))
        self.deconv = nn.ConvTranspose3d(8, 4, 4, stride=2, padding=1)
        self.head = nn.Conv2d(8, 1, 1)

    def forward(self, x):
        f = self.feature(x)
        v = self.deconv(f.unsqueeze(2))
        return self.head(f).mean() + v.mean()


def expected_array(t):
    t = t.detach()
    if t.is_floating_point():
        return t.float().contiguous().numpy()
    return t.long().contiguous().numpy()


def write_expected(name, state, epoch=None, strip=False):
    """state: ordered (name, tensor) pairs exactly as the loader must return them."""
    d = os.path.join(OUT, "expected", name)
    os.makedirs(d, exist_ok=True)
    for f in os.listdir(d):
        os.remove(os.path.join(d, f))
    lines = ["epoch %s" % ("none" if epoch is None else str(epoch))]
    for i, (k, t) in enumerate(state):
        if strip and k.startswith("module."):
            k = k[len("module."):]
        dtype = str(t.dtype).replace("torch.", "")
        shape = ",".join(str(s) for s in t.shape) if t.dim() > 0 else "scalar"
        lines.append("tensor %03d %s %s %s" % (i, k, dtype, shape))
        np.save(os.path.join(d, "%03d.npy" % i), expected_array(t))
    with open(os.path.join(d, "manifest.txt"), "w") as f:
        f.write("\n".join(lines) + "\n")


def main():
    torch.manual_seed(0)
    os.makedirs(OUT, exist_ok=True)

    # 1. DataParallel + AdamW, the layout of the released ESMStereo checkpoints.
    model = nn.DataParallel(Tiny())
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, betas=(0.9, 0.999), weight_decay=0.01)
    model.train()
    loss = model(torch.randn(2, 3, 8, 8))
    loss.backward()
    opt.step()
    sd = model.state_dict()
    torch.save({"epoch": 3, "model": sd, "optimizer": opt.state_dict()}, os.path.join(OUT, "dp_adamw.pth"))
    write_expected("dp_adamw", list(sd.items()), epoch=3, strip=True)

    # 2. A bare state dict.
    bare = model.module.state_dict()
    torch.save(bare, os.path.join(OUT, "bare.pth"))
    write_expected("bare", list(bare.items()))

    # 3. float16.
    half = Tiny()
    half.load_state_dict(bare)
    half = half.half().state_dict()
    torch.save(half, os.path.join(OUT, "half.pth"))
    write_expected("half", list(half.items()))

    # 4. Every storage type, 0-dim and empty tensors, an nn.Parameter (_rebuild_parameter).
    g = torch.Generator().manual_seed(1)
    dt = {
        "f32": torch.randn(2, 3, generator=g),
        "f16": torch.randn(5, generator=g).half(),
        "bf16": torch.randn(2, 2, generator=g).bfloat16(),
        "f64": torch.randn(3, generator=g, dtype=torch.float64) * 1e3,
        "i64": torch.tensor([-(2 ** 40), -1, 0, 7], dtype=torch.int64),
        "i32": torch.tensor([-5, 100000], dtype=torch.int32),
        "i16": torch.tensor([-300, 300], dtype=torch.int16),
        "i8": torch.tensor([-128, 127], dtype=torch.int8),
        "u8": torch.tensor([0, 255], dtype=torch.uint8),
        "bool": torch.tensor([True, False, True]),
        "scalar": torch.tensor(2.5),
        "empty": torch.zeros(0, 4),
        "param": nn.Parameter(torch.randn(2, 1, 1, generator=g)),
        "rank5": torch.randn(1, 2, 1, 2, 3, generator=g),
    }
    torch.save(dt, os.path.join(OUT, "dtypes.pth"))
    write_expected("dtypes", list(dt.items()))

    # 5. Non-contiguous views of one storage.
    base = torch.arange(24, dtype=torch.float32).reshape(4, 6) * 0.5
    col = torch.tensor([1.0, 2.0, 3.0])
    cube = torch.randn(2, 3, 4, generator=g)
    nc = {
        "base": base,
        "transposed": base.t(),
        "sliced": base[1:, ::2],
        "expanded": col.view(3, 1).expand(3, 4),
        "permuted": cube.permute(2, 0, 1),
        "row": base[2],
    }
    torch.save(nc, os.path.join(OUT, "noncontig.pth"))
    write_expected("noncontig", list(nc.items()))

    # 6. Other plain values next to a 'state_dict' entry.
    small = {"w": torch.randn(2, 2, generator=g), "b": torch.randn(2, generator=g)}
    extras = {
        "epoch": 7,
        "state_dict": small,
        "device": torch.device("cpu"),
        "args": {"lr": 0.1, "name": "tiny", "flags": [True, None, False], "betas": (0.9, 0.99),
                 "big": 2 ** 40, "neg": -5, "huge": 2 ** 62, "nested": {1: [1, 2], 2: ()}},
    }
    torch.save(extras, os.path.join(OUT, "extras.pth"))
    write_expected("extras", list(small.items()), epoch=7)

    # 7. Legacy serialization (must be refused with a re-save hint).
    torch.save(bare, os.path.join(OUT, "legacy.pth"), _use_new_zipfile_serialization=False)

    # 8. bare.pth with compressed entries (must be refused by name).
    with zipfile.ZipFile(os.path.join(OUT, "bare.pth")) as src, \
            zipfile.ZipFile(os.path.join(OUT, "deflate.pth"), "w") as dst:
        for info in src.infolist():
            out = zipfile.ZipInfo(info.filename, date_time=(2020, 1, 1, 0, 0, 0))
            out.compress_type = zipfile.ZIP_DEFLATED
            dst.writestr(out, src.read(info.filename))

    total = 0
    for dirpath, _, files in os.walk(OUT):
        total += sum(os.path.getsize(os.path.join(dirpath, f)) for f in files)
    print("wrote %s (%d bytes), torch %s" % (OUT, total, torch.__version__))
    return 0


if __name__ == "__main__":
    sys.exit(main())
