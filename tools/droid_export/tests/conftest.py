"""Shared fixtures: a stand-in DROID run on a tiny EuRoC-style sequence."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

TOOLS = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
if TOOLS not in sys.path:
    sys.path.insert(0, TOOLS)

from droid_export.hooks import DroidHooks  # noqa: E402
from droid_export.preprocess import Preprocessing, RawCamera  # noqa: E402

from . import euroc_fixture as ef  # noqa: E402
from .fake_droid import FakeDroid, FakeFactorGraph, FakeVideo  # noqa: E402

# Coarse grid 4 × 6, i.e. DROID input 32 × 48.
H_COARSE, W_COARSE = 4, 6
N_IMAGES = 20
# Stream indices (rows of data.csv) of the keyframes: stride 2 with frames skipped by the
# motion filter, as DROID's keyframes are a subset of the tracked images.
KEYFRAME_ROWS = [0, 2, 4, 8, 10, 12, 16, 18, 19]


class Run:
    """A finished stand-in run: the dataset, the preprocessing, DROID, the hooks."""

    def __init__(self, root):
        self.root = root
        self.stamps = ef.write_sequence(root, N_IMAGES)
        self.cam = RawCamera.from_sensor_yaml(os.path.join(root, "mav0", "cam0",
                                                           "sensor.yaml"))
        self.prep = Preprocessing.for_size(self.cam, (8 * H_COARSE, 8 * W_COARSE))
        coarse_k = np.asarray(self.prep.out_k) / 8.0
        self.video = FakeVideo(len(KEYFRAME_ROWS), H_COARSE, W_COARSE, coarse_k,
                               KEYFRAME_ROWS)
        self.droid = FakeDroid(self.video)
        with DroidHooks(FakeFactorGraph) as hooks:
            self.droid.terminate()
        self.hooks = hooks
        self.capture = hooks.result()


@pytest.fixture
def run(tmp_path):
    return Run(str(tmp_path / "seq"))
