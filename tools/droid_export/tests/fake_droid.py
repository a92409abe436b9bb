"""NumPy stand-ins with DROID-SLAM's attribute names, shapes and control flow.

Written for the tests from the description of DROID's internals (shared research notes §1.5,
§3): the same names (``video.poses/disps/intrinsics/tstamp/counter/disps_sens/stereo``,
``graph.ii/jj/target/weight/damping/update_op/video``), the same layouts (target/weight
``[1, E, h, w, 2]`` in the graph and ``[E, 2, h, w]`` at the BA call, upmask
``[1, K, 576, h, w]`` float16 per chunk of 8 source frames) and the same sequence of calls
(``terminate`` = two backend calls of 7 and 12 steps, each a fresh graph whose
``update_lowmem`` runs the update operator chunk by chunk, with ``--upsample`` also
``video.upsample`` per chunk, and then one ``video.ba``).
The numbers are synthetic; every value the exporter must pick up is also logged here, so the
tests compare the export with an independent record.
"""

from __future__ import annotations

import numpy as np


class Counter:
    """Like ``multiprocessing.Value('i')``."""

    def __init__(self, v=0):
        self.value = v


def convex_upsample(d, mask):
    """DROID's ``cvx_upsample`` of one frame, written for the tests: ``d`` [h, w], ``mask``
    [576, h, w] logits (channel k·64 + dy·8 + dx) -> [8h, 8w]; softmax over the 9 neighbours,
    neighbours outside the grid counting as 0 (``F.unfold(padding=1)``)."""
    h, w = d.shape
    m = np.asarray(mask, dtype=np.float64).reshape(9, 8, 8, h, w)
    m = np.exp(m - m.max(axis=0, keepdims=True))
    m /= m.sum(axis=0, keepdims=True)
    p = np.pad(np.asarray(d, dtype=np.float64), 1)
    nb = np.stack([p[ky:ky + h, kx:kx + w] for ky in range(3) for kx in range(3)])
    return np.einsum("kabij,kij->iajb", m, nb).reshape(8 * h, 8 * w).astype(np.float32)


def quat_z(angle):
    """Hamilton quaternion [qx, qy, qz, qw] of a rotation about z."""
    return np.array([0.0, 0.0, np.sin(angle / 2), np.cos(angle / 2)])


class FakeVideo:
    """``DepthVideo`` stand-in: buffers sized ``buffer``, ``counter`` keyframes in use."""

    def __init__(self, n, h, w, coarse_k, tstamps, buffer=None):
        buffer = buffer or n + 3
        self.ht, self.wd = 8 * h, 8 * w
        self.counter = Counter(n)
        self.stereo = False
        self.tstamp = np.zeros(buffer, dtype=np.float32)
        self.tstamp[:n] = tstamps
        self.poses = np.zeros((buffer, 7), dtype=np.float32)
        self.poses[:, 6] = 1.0
        self.disps = np.ones((buffer, h, w), dtype=np.float32)
        self.disps_sens = np.zeros((buffer, h, w), dtype=np.float32)
        self.intrinsics = np.zeros((buffer, 4), dtype=np.float32)
        self.disps_up = np.zeros((buffer, 8 * h, 8 * w), dtype=np.float32)
        for k in range(n):
            self._init_frame(k, coarse_k)
        self.ba_log = []  # (pre, post, args) of every BA call

    def _init_frame(self, k, coarse_k):
        h, w = self.disps.shape[1:]
        v, u = np.mgrid[0:h, 0:w]
        self.poses[k, :3] = [-0.1 * k, 0.02 * k, 0.0]
        self.poses[k, 3:] = quat_z(0.01 * k)
        self.disps[k] = 0.5 + 0.01 * u + 0.02 * v + 0.001 * k
        self.intrinsics[k] = coarse_k

    def append(self, tstamp, coarse_k):
        """A new keyframe (what DROID's motion filter does through ``video.append``)."""
        k = self.counter.value
        if k >= self.tstamp.size:
            raise IndexError("video buffer full")
        self.tstamp[k] = tstamp
        self._init_frame(k, coarse_k)
        self.counter.value = k + 1

    def upsample(self, ix, mask):
        """``DepthVideo.upsample``: convex upsampling of the current ``disps[ix]`` with the
        update operator's ``mask`` [1, K, 576, h, w] into ``disps_up``."""
        for k, f in enumerate(np.asarray(ix).tolist()):
            self.disps_up[f] = convex_upsample(self.disps[f], mask[0, k])

    def ba(self, target, weight, eta, ii, jj, t0=1, t1=None, itrs=2, lm=1e-4, ep=0.1,
           motion_only=False):
        """Stand-in BA: records its inputs, then changes poses and disparities in place
        (as DROID's CUDA BA does) so that before and after differ."""
        n = self.counter.value
        pre = {"poses": self.poses[:n].copy(), "disps": self.disps[:n].copy()}
        self.poses[t0:t1, :3] += 0.001
        self.disps[:n] *= 1.01
        np.clip(self.disps, 0.001, None, out=self.disps)
        post = {"poses": self.poses[:n].copy(), "disps": self.disps[:n].copy()}
        args = {"target": np.array(target), "weight": np.array(weight), "eta": np.array(eta),
                "ii": np.array(ii), "jj": np.array(jj), "t0": t0, "t1": t1, "itrs": itrs,
                "lm": lm, "ep": ep}
        self.ba_log.append((pre, post, args))


class FakeUpdateOp:
    """The update operator: ``(net, inp, corr, flow, ii, jj) -> (net, delta, weight, eta,
    upmask)``, deterministic, logging every upmask it returns."""

    def __init__(self, nan_upmask_frame=None):
        self.calls = 0
        self.log = []  # (call number, source frames, upmask [1, K, 576, h, w])
        # a keyframe whose upmask gets a NaN logit (a fault the writer must refuse)
        self.nan_upmask_frame = nan_upmask_frame

    def __call__(self, net, inp, corr, flow=None, ii=None, jj=None):
        self.calls += 1
        c = self.calls
        e = ii.size
        h, w = net.shape[-2:]
        frames = np.unique(ii)
        delta = np.full((1, e, h, w, 2), 0.001 * c, dtype=np.float16)
        # sigmoid-like weights in (0, 1), exactly representable in float16
        ramp = (np.arange(e * h * w * 2) % 7 + 1) / 8.0
        weight = ramp.reshape(1, e, h, w, 2).astype(np.float16)
        eta = np.stack([np.full((h, w), 0.01 * (1 + f) + 1e-4 * c) for f in frames])[None]
        upmask = np.zeros((1, frames.size, 576, h, w), dtype=np.float16)
        for k, f in enumerate(frames):
            upmask[0, k, 0] = f
            upmask[0, k, 1] = c
            upmask[0, k, 2:] = np.linspace(-3, 3, 574)[:, None, None]
            if f == self.nan_upmask_frame:
                upmask[0, k, 5, 0, 0] = np.nan
        self.log.append((c, frames, upmask))
        return net, delta, weight, eta.astype(np.float16), upmask


class FakeFactorGraph:
    """``FactorGraph`` stand-in with DROID's ``update_lowmem`` control flow."""

    def __init__(self, video, update_op, edges, upsample=False):
        self.video = video
        self.upsample = upsample
        self.update_op = update_op
        self.op_record = update_op  # the stand-in operator itself, for the test's record
        h, w = video.disps.shape[1:]
        self.coords0 = np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1).astype(np.float32)
        self.ii = np.array([e[0] for e in edges], dtype=np.int64)
        self.jj = np.array([e[1] for e in edges], dtype=np.int64)
        e = self.ii.size
        self.damping = 1e-6 * np.ones_like(video.disps)
        self.target = np.broadcast_to(self.coords0, (1, e, h, w, 2)).astype(np.float32)
        self.weight = np.zeros((1, e, h, w, 2), dtype=np.float32)
        self.net = np.zeros((1, e, 4, h, w), dtype=np.float16)
        self.step_calls = []  # per step: the update-operator call numbers of its chunks

    def update_lowmem(self, t0=None, t1=None, itrs=2, use_inactive=False, EP=1e-7, steps=8):
        t = self.video.counter.value
        h, w = self.coords0.shape[:2]
        for step in range(steps):
            coords1 = self.target + 0.0  # "reprojection"
            calls = []
            s = 8
            for i in range(0, int(self.jj.max()) + 1, s):
                v = (self.ii >= i) & (self.ii < i + s)
                if not v.any():
                    continue
                iis, jjs = self.ii[v], self.jj[v]
                net, delta, weight, damping, upmask = self.update_op(
                    self.net[:, v], None, None, None, iis, jjs)
                calls.append(self.op_record.calls)
                self.net[:, v] = net
                self.target[:, v] = coords1[:, v] + delta.astype(np.float32)
                self.weight[:, v] = weight.astype(np.float32)
                self.damping[np.unique(iis)] = damping[0]
                if self.upsample:  # as DROID: inside the chunk loop, before the BA call
                    self.video.upsample(np.unique(iis), upmask)
            self.step_calls.append(calls)
            damping = 0.2 * self.damping[np.unique(self.ii)] + EP
            target = self.target.reshape(-1, h, w, 2).transpose(0, 3, 1, 2).copy()
            weight = self.weight.reshape(-1, h, w, 2).transpose(0, 3, 1, 2).copy()
            self.video.ba(target, weight, damping, self.ii, self.jj, 1, t,
                          itrs=itrs, lm=1e-5, ep=1e-2, motion_only=False)

    def clear_edges(self):
        self.ii = self.ii[:0]
        self.jj = self.jj[:0]
        self.target = self.target[:, :0]
        self.weight = self.weight[:, :0]

    def rm_keyframe(self, ix):
        """2022 behaviour: moves frame ix+1 down to ix in every buffer but ``tstamp``."""
        v = self.video
        for name in ("poses", "disps", "disps_sens", "intrinsics"):
            getattr(v, name)[ix] = getattr(v, name)[ix + 1]


class FakeFactorGraph2025(FakeFactorGraph):
    """2025 behaviour of ``rm_keyframe``: shifts ``tstamp`` too."""

    def rm_keyframe(self, ix):
        v = self.video
        t = v.counter.value
        for name in ("poses", "disps", "disps_sens", "intrinsics", "tstamp"):
            a = getattr(v, name)
            a[ix:t - 1] = a[ix + 1:t].copy()


def proximity_edges(n, radius=3):
    """All pairs with 0 < |i − j| <= radius, both directions, plus a long loop edge."""
    es = [(i, j) for i in range(n) for j in range(n) if 0 < abs(i - j) <= radius]
    es += [(0, n - 1), (n - 1, 0)]
    return es


class FakeDroid:
    """``Droid`` stand-in: ``terminate`` runs ``backend(7)`` then ``backend(12)``, each on a
    fresh graph, and the graph is cleared afterwards (nothing survives)."""

    def __init__(self, video, graph_cls=FakeFactorGraph, edges=None, upsample=False):
        self.video = video
        self.update_op = FakeUpdateOp()
        self.graph_cls = graph_cls
        self.upsample = upsample
        self.edges = edges or proximity_edges(video.counter.value)
        self.graphs = []

    def backend(self, steps):
        g = self.graph_cls(self.video, self.update_op, self.edges, upsample=self.upsample)
        self.graphs.append(g)
        g.update_lowmem(steps=steps)
        g.clear_edges()

    def terminate(self):
        self.backend(7)
        self.backend(12)
