"""A stand-in for the few torch names the runner uses, on NumPy (tests only: lets
run_euroc.py run end to end on the NumPy DROID stand-in, without torch or a GPU)."""

import numpy as np

float32 = np.float32


def as_tensor(x, dtype=None):
    return np.array(x, dtype=dtype)


def from_numpy(a):
    return a


class cuda:  # noqa: N801 (mirrors torch.cuda)
    @staticmethod
    def is_available():
        return True


class multiprocessing:  # noqa: N801 (mirrors torch.multiprocessing)
    @staticmethod
    def set_start_method(*args, **kwargs):
        pass
