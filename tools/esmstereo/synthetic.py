"""Deterministic synthetic weights (the recipe of docs/synthetic-weights.md).

Every value is a 16-bit-mantissa dyadic rational, exactly representable in
float32, and every step is integer or power-of-two arithmetic, so the C++
side (include/esm/model/synthetic.h) reproduces the tensors bit for bit.

    sd = synthetic_state_dict(model, seed=2024)
    model.load_state_dict(sd, strict=True)
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Dict, Mapping, Sequence

import numpy as np

MASK64 = (1 << 64) - 1
GOLDEN = 0x9E3779B97F4A7C15
FNV_OFFSET = 0xCBF29CE484222325
FNV_PRIME = 0x100000001B3

__all__ = ["fnv1a64", "entry_seed", "uniform_stream", "synthetic_values",
           "synthetic_state_dict", "synthetic_numpy"]


def fnv1a64(data: bytes) -> int:
    h = FNV_OFFSET
    for b in data:
        h ^= b
        h = (h * FNV_PRIME) & MASK64
    return h


def entry_seed(name: str, global_seed: int) -> int:
    return fnv1a64(name.encode("utf-8")) ^ ((global_seed * GOLDEN) & MASK64)


def uniform_stream(seed64: int, n: int) -> np.ndarray:
    """u_i in [-1, 1) for i = 0 .. n-1 (float64, exact 16-bit values)."""
    with np.errstate(over="ignore"):
        i = np.arange(1, n + 1, dtype=np.uint64)
        s = np.uint64(seed64) + i * np.uint64(GOLDEN)
        z = s
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    top = (z >> np.uint64(48)).astype(np.int64) - 32768
    return top.astype(np.float64) / 32768.0


def _conv_scale_exponent(shape: Sequence[int]) -> int:
    fan = 1
    for s in shape[1:]:
        fan *= int(s)
    e = 0
    while 2 * 4 ** e <= fan:
        e += 1
    return e


def synthetic_values(name: str, shape: Sequence[int], names: Mapping[str, object] | set,
                     global_seed: int = 2024) -> np.ndarray:
    """The synthetic value of one entry.  `names` is the set of all entry
    names (without `module.`), used to recognise BatchNorm parameters."""
    shape = tuple(int(s) for s in shape)
    if name.endswith("num_batches_tracked"):
        return np.zeros(shape, dtype=np.int64)
    n = int(np.prod(shape)) if shape else 1
    u = uniform_stream(entry_seed(name, global_seed), n)
    prefix, _, leaf = name.rpartition(".")
    is_bn = (prefix + ".running_mean") in names
    if leaf == "running_mean":
        v = u / 2
    elif leaf == "running_var":
        v = 1 + u / 2
    elif len(shape) >= 2:
        e = _conv_scale_exponent(shape)
        v = u * (2.0 ** (1 - e))
    elif leaf == "weight":  # BN gamma (is_bn) or LayerNorm weight: same rule
        v = 1 + u / 4
    elif leaf == "bias":  # BN beta (is_bn) or conv bias: same rule
        v = u / 4
    else:
        raise ValueError(f"no synthetic rule for {name} {shape} (bn={is_bn})")
    out = v.astype(np.float32)
    assert np.array_equal(out.astype(np.float64), v), "value not exact in float32"
    return out.reshape(shape)


def _strip(name: str) -> str:
    return name[len("module."):] if name.startswith("module.") else name


def synthetic_numpy(shapes: "OrderedDict[str, Sequence[int]]", seed: int = 2024
                    ) -> "OrderedDict[str, np.ndarray]":
    """Synthetic arrays for an ordered {name: shape} spec (names with or
    without `module.`; the hash always uses the name without it)."""
    plain = {_strip(k) for k in shapes}
    out: "OrderedDict[str, np.ndarray]" = OrderedDict()
    for k, shp in shapes.items():
        out[k] = synthetic_values(_strip(k), shp, plain, seed)
    return out


def synthetic_state_dict(model, seed: int = 2024) -> "OrderedDict[str, object]":
    """A state dict for `model` (its own key names, dtypes) with the
    synthetic values; load it with strict=True."""
    import torch

    ref = model.state_dict()
    arrays = synthetic_numpy(OrderedDict((k, tuple(v.shape)) for k, v in ref.items()), seed)
    sd: "OrderedDict[str, object]" = OrderedDict()
    for k, v in ref.items():
        a = arrays[k]
        t = torch.from_numpy(np.array(a, copy=True, order="C"))
        assert tuple(t.shape) == tuple(v.shape)
        if t.dtype != v.dtype:
            t = t.to(v.dtype)
        sd[k] = t
    return sd
