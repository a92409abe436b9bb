"""Stand-in for DROID's droid module (tests only): ``Droid(args)``, ``track``, ``terminate``
with DROID's call sequence, on the NumPy stand-ins.

Environment switches for the tests: ``FAKE_DROID_DUMP`` (save the first image fed),
``FAKE_DROID_NAN_UPMASK=K`` (keyframe K's upmask gets a NaN logit), ``FAKE_DROID_WANTS=NAME``
(read ``args.NAME``, as a DROID version wanting an argument the runner does not set),
``FAKE_DROID_BUG=1`` (an AttributeError inside DROID unrelated to its args),
``FAKE_DROID_SYSPATH=FILE`` (save ``sys.path`` and where generic module names resolve)."""

import importlib.util
import json
import os
import sys

import numpy as np

import factor_graph
from droid_export.tests.fake_droid import FakeUpdateOp, FakeVideo, proximity_edges


class Droid:
    def __init__(self, args):
        self.args = args
        H, W = args.image_size
        self.video = FakeVideo(0, H // 8, W // 8, None, [], buffer=args.buffer)
        nan = os.environ.get("FAKE_DROID_NAN_UPMASK")
        self.update_op = FakeUpdateOp(nan_upmask_frame=int(nan) if nan else None)
        self.tracked = 0
        wants = os.environ.get("FAKE_DROID_WANTS")
        if wants:
            getattr(args, wants)
        dump = os.environ.get("FAKE_DROID_SYSPATH")
        if dump:
            names = ("png", "hooks", "writer", "arrays", "timestamps", "preprocess")
            found = {}
            for name in names:
                spec = importlib.util.find_spec(name)
                found[name] = getattr(spec, "origin", None) if spec else None
            with open(dump, "w") as f:
                json.dump({"sys_path": sys.path, "found": found}, f)

    def track(self, tstamp, image, depth=None, intrinsics=None):
        H, W = self.args.image_size
        assert image.shape == (1, 3, H, W) and image.dtype == np.uint8, image.shape
        assert np.array_equal(image[0, 0], image[0, 2])  # gray replicated
        if os.environ.get("FAKE_DROID_BUG"):
            self.video.not_an_attribute_of_the_video
        dump = os.environ.get("FAKE_DROID_DUMP")
        if dump and self.tracked == 0:
            np.save(dump, image[0, 0])  # lets the test compare with its own remap
        k = np.asarray(intrinsics, dtype=np.float32)
        # "motion filter": every third tracked image is skipped
        if self.tracked % 3 != 1:
            self.video.append(tstamp, k / 8.0)
        self.tracked += 1

    def terminate(self, stream=None):
        n = self.video.counter.value
        for steps in (7, 12):
            g = factor_graph.FactorGraph(self.video, self.update_op, proximity_edges(n),
                                         upsample=self.args.upsample)
            g.update_lowmem(steps=steps)
            g.clear_edges()
        frames = [t for t, _, _ in stream]
        traj = np.zeros((len(frames), 7))
        traj[:, 6] = 1.0
        traj[:, 0] = frames
        return traj
