"""Array helpers that work with NumPy arrays and torch tensors alike, torch being optional."""

from __future__ import annotations

import numpy as np


def is_torch_tensor(x) -> bool:
    """True for a torch tensor, decided without importing torch (duck typing on the
    methods the conversion needs)."""
    return hasattr(x, "detach") and hasattr(x, "cpu") and hasattr(x, "numpy")


def to_numpy(x, dtype=None) -> np.ndarray:
    """A fresh NumPy copy of ``x`` (torch tensor on any device, NumPy array, or sequence).

    Always a copy: DROID updates its buffers in place (``DepthVideo.ba`` writes poses and
    disparities), so a snapshot must not alias them. Torch dtypes NumPy lacks (bfloat16) are
    widened to float32.
    """
    if is_torch_tensor(x):
        t = x.detach()
        if str(getattr(t, "dtype", "")) == "torch.bfloat16":
            t = t.float()
        a = np.array(t.cpu().numpy(), copy=True)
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
