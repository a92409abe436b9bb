"""Array helpers that work with NumPy arrays and torch tensors alike, torch being optional."""

from __future__ import annotations

import numpy as np


def is_torch_tensor(x) -> bool:
    """True for a torch tensor, decided without importing torch (duck typing on the
    methods the conversion needs)."""
    return hasattr(x, "detach") and hasattr(x, "cpu") and hasattr(x, "numpy")


def to_numpy(x, dtype=None) -> np.ndarray:
    """A fresh NumPy array with the values of ``x`` (torch tensor on any device, NumPy array,
    or sequence), never aliasing ``x``.

    DROID updates its buffers in place (``DepthVideo.ba`` writes poses and disparities), so a
    snapshot must not share memory with them. A tensor on a GPU is copied once, by ``.cpu()``;
    a CPU tensor or an array, whose NumPy view would alias it, is copied explicitly. Torch
    dtypes NumPy lacks (bfloat16) are widened to float32.
    """
    if is_torch_tensor(x):
        t = x.detach()
        fresh = False
        if str(getattr(t, "dtype", "")) == "torch.bfloat16":
            t = t.float()
            fresh = True
        device = getattr(getattr(t, "device", None), "type", "cpu")
        host = t.cpu().numpy()
        # .cpu() of a GPU tensor is already a new host copy: no second full copy
        a = host if (fresh or device != "cpu") else np.array(host, copy=True)
    else:
        a = np.array(x, copy=True)
    if dtype is not None:
        a = a.astype(dtype, copy=False)
    return a


def scalar(x):
    """A Python number from a 0-d/1-element tensor or array, or a plain number."""
    if hasattr(x, "item"):
        return x.item()
    return x


def counter_value(counter) -> int:
    """DROID's keyframe counter: a ``multiprocessing.Value`` (``.value``) in the official
    code, a plain int in some forks."""
    return int(getattr(counter, "value", counter))
