"""Stand-in for DROID's droid module (tests only): ``Droid(args)``, ``track``, ``terminate``
with DROID's call sequence, on the NumPy stand-ins."""

import os

import numpy as np

import factor_graph
from droid_export.tests.fake_droid import FakeUpdateOp, FakeVideo, proximity_edges


class Droid:
    def __init__(self, args):
        self.args = args
        H, W = args.image_size
        self.video = FakeVideo(0, H // 8, W // 8, None, [], buffer=args.buffer)
        self.update_op = FakeUpdateOp()
        self.tracked = 0

    def track(self, tstamp, image, depth=None, intrinsics=None):
        H, W = self.args.image_size
        assert image.shape == (1, 3, H, W) and image.dtype == np.uint8, image.shape
        assert np.array_equal(image[0, 0], image[0, 2])  # gray replicated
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
            g = factor_graph.FactorGraph(self.video, self.update_op, proximity_edges(n))
            g.update_lowmem(steps=steps)
            g.clear_edges()
        frames = [t for t, _, _ in stream]
        traj = np.zeros((len(frames), 7))
        traj[:, 6] = 1.0
        traj[:, 0] = frames
        return traj
