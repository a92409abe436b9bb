"""The hooks capture the last step of the last global BA, from stand-in DROID objects."""

from __future__ import annotations

import numpy as np
import pytest

from droid_export.arrays import to_numpy
from droid_export.hooks import DroidHooks, DroidVersionError
from droid_export.writer import check_eta

from .fake_droid import (FakeDroid, FakeFactorGraph, FakeFactorGraph2025, FakeVideo,
                         proximity_edges)


def test_capture_is_the_input_of_the_very_last_ba_call(run):
    c = run.capture
    log = run.video.ba_log
    assert len(log) == 7 + 12  # both backend calls ran through the hooks
    pre, post, args = log[-1]
    # the state *given to* the last BA (not after it, not an earlier step)
    np.testing.assert_array_equal(c.poses, pre["poses"])
    np.testing.assert_array_equal(c.disps, pre["disps"])
    assert not np.array_equal(c.poses, log[-2][0]["poses"])
    np.testing.assert_array_equal(c.poses_after, post["poses"])
    np.testing.assert_array_equal(c.disps_after, post["disps"])
    # edges and flow as passed ([E, 2, h, w] at the call, [E, h, w, 2] in the capture)
    np.testing.assert_array_equal(c.ii, args["ii"])
    np.testing.assert_array_equal(c.jj, args["jj"])
    np.testing.assert_array_equal(c.target, args["target"].transpose(0, 2, 3, 1))
    np.testing.assert_array_equal(c.weight, args["weight"].transpose(0, 2, 3, 1))
    np.testing.assert_array_equal(c.eta, args["eta"])
    assert c.ba_params == {"t0": 1, "t1": run.video.counter.value, "itrs": 2, "lm": 1e-5,
                           "ep": 1e-2, "motion_only": False}
    assert (c.steps, c.step, c.backend_call) == (12, 11, 1)
    n = run.video.counter.value
    np.testing.assert_array_equal(c.tstamp, run.video.tstamp[:n])
    np.testing.assert_array_equal(c.intrinsics, run.video.intrinsics[:n])
    assert c.image_size == (32, 48)
    assert not c.sensor_depth and not c.stereo


def test_target_layout_matches_the_graph(run):
    # graph.target is [1, E, h, w, 2]; the capture must equal it element for element.
    g = run.droid.graphs[-1]
    # clear_edges() emptied the graph; rebuild the last step's values from the BA log
    _, _, args = run.video.ba_log[-1]
    e = args["target"].shape[0]
    assert run.capture.target.shape == (e, 4, 6, 2)
    # component 0 is x (column): the stand-in's coords0 puts u in component 0
    t0 = run.capture.target[0]
    assert np.allclose(np.diff(t0[..., 0], axis=1), 1.0, atol=0.02)
    assert np.allclose(np.diff(t0[..., 1], axis=0), 1.0, atol=0.02)
    assert g.ii.size == 0  # nothing survives terminate(): the hooks were needed


def test_upmask_of_every_keyframe_comes_from_the_last_step(run):
    g = run.droid.graphs[-1]
    last_calls = set(g.step_calls[-1])
    op_log = {c: (frames, m) for c, frames, m in run.droid.update_op.log}
    expect = {}
    for call in last_calls:
        frames, m = op_log[call]
        for k, f in enumerate(frames):
            expect[int(f)] = m[0, k]
    assert sorted(run.capture.upmask) == sorted(expect) == list(range(run.capture.n))
    for f, m in run.capture.upmask.items():
        assert m.shape == (576, 4, 6) and m.dtype == np.float16
        np.testing.assert_array_equal(m, expect[f])
        assert np.all(m[0] == f)  # the stand-in writes the source frame into channel 0
        assert int(m[1, 0, 0]) in last_calls


def test_damping_is_raw_and_consistent_with_eta(run):
    g = run.droid.graphs[-1]
    n = run.capture.n
    np.testing.assert_array_equal(run.capture.damping, g.damping[:n])
    ok, err = check_eta(run.capture)
    assert ok and err < 1e-6
    # and the check does detect a differently scaled damping
    run.capture.eta = run.capture.eta * 2.0
    assert not check_eta(run.capture)[0]


def test_hooks_leave_droid_as_they_found_it(run):
    assert FakeFactorGraph.update_lowmem is not None
    assert not hasattr(FakeFactorGraph.update_lowmem, "__wrapped__")
    assert not hasattr(FakeFactorGraph.rm_keyframe, "__wrapped__")
    assert "ba" not in vars(run.video)
    g = run.droid.graphs[-1]
    assert g.update_op is run.droid.update_op


def test_without_terminate_there_is_no_capture_and_the_message_says_why():
    hooks = DroidHooks(FakeFactorGraph).install()
    try:
        with pytest.raises(DroidVersionError, match="terminate"):
            hooks.result()
    finally:
        hooks.uninstall()


def _video(n=4, tstamps=(0, 2, 4, 6)):
    return FakeVideo(n, 2, 3, [10.0, 10.0, 1.5, 1.0], list(tstamps))


@pytest.mark.parametrize("cls,fixes", [(FakeFactorGraph, 1), (FakeFactorGraph2025, 0)])
def test_rm_keyframe_keeps_tstamp_with_its_frame(cls, fixes):
    # The frontend drops keyframe t-2 (index 2 of 4): frame 3 (stream index 6) moves to 2.
    video = _video()
    g = cls(video, lambda *a: None, [(0, 1)])
    with DroidHooks(cls) as hooks:
        g.rm_keyframe(2)
    assert video.tstamp[2] == 6.0
    assert hooks.tstamp_fixes == fixes
    np.testing.assert_array_equal(video.poses[2], video.poses[3])


def test_rm_keyframe_2022_without_hooks_loses_the_stamp():
    # Control for the test above: the unhooked 2022 behaviour is indeed wrong.
    video = _video()
    FakeFactorGraph(video, lambda *a: None, [(0, 1)]).rm_keyframe(2)
    assert video.tstamp[2] == 4.0


def test_missing_droid_names_fail_clearly():
    class NoLowmem:
        pass

    with pytest.raises(DroidVersionError, match="update_lowmem"):
        DroidHooks(NoLowmem).install()

    video = _video()
    del video.tstamp
    droid = FakeDroid(video, edges=proximity_edges(4))
    with DroidHooks(FakeFactorGraph):
        with pytest.raises(DroidVersionError, match="'tstamp'"):
            droid.terminate()


def test_import_of_droid_fails_clearly_without_a_checkout():
    with pytest.raises(DroidVersionError, match="droid_slam"):
        DroidHooks().install()


def test_to_numpy_copies():
    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    b = to_numpy(a[:1])
    a[0, 0] = 42
    assert b[0, 0] == 0 and b.shape == (1, 3)
    assert to_numpy([1, 2], dtype=np.int64).dtype == np.int64


class OpaqueGraph(FakeFactorGraph):
    """A DROID variant whose update_lowmem signature hides ``steps``."""

    def update_lowmem(self, *args, **kwargs):
        return super().update_lowmem(*args, **kwargs)


def test_unknown_step_count_still_yields_the_last_step():
    video = _video(n=6, tstamps=range(6))
    droid = FakeDroid(video, graph_cls=OpaqueGraph)
    with DroidHooks(OpaqueGraph) as hooks:
        droid.terminate()
    c = hooks.result()
    pre, _, args = video.ba_log[-1]
    np.testing.assert_array_equal(c.poses, pre["poses"])
    np.testing.assert_array_equal(c.target, args["target"].transpose(0, 2, 3, 1))
    assert c.steps is None and c.step == 11 and c.backend_call == 1
    last_calls = set(droid.graphs[-1].step_calls[-1])
    assert all(int(m[1, 0, 0]) in last_calls for m in c.upmask.values())
    assert sorted(c.upmask) == list(range(6))


class _WatchedVideo(FakeVideo):
    """Records, at every BA call, whether the hooks still hold an earlier capture."""

    hooks = None

    def ba(self, target, weight, eta, ii, jj, t0=1, t1=None, itrs=2, lm=1e-4, ep=0.1,
           motion_only=False):
        self.held = getattr(self, "held", [])
        self.held.append(self.hooks.last is not None)
        return super().ba(target, weight, eta, ii, jj, t0, t1, itrs, lm, ep, motion_only)


def test_a_superseded_capture_is_released_before_the_new_one_is_recorded():
    video = _WatchedVideo(6, 2, 3, [10.0, 10.0, 1.5, 1.0], list(range(6)))
    droid = FakeDroid(video)
    with DroidHooks(FakeFactorGraph) as hooks:
        video.hooks = hooks
        droid.terminate()
    # backend(7): nothing held; backend(12) steps 1..11: backend(7)'s capture is held; in its
    # last step, the one being recorded, backend(7)'s capture is already gone
    assert video.held == [False] * 7 + [True] * 11 + [False]
    c = hooks.result()
    assert (c.backend_call, c.step) == (1, 11)
    assert c.upmask.dense.shape == (6, 576, 2, 3)


def test_unknown_step_count_keeps_only_the_latest_step():
    video = _WatchedVideo(6, 2, 3, [10.0, 10.0, 1.5, 1.0], list(range(6)))
    droid = FakeDroid(video, graph_cls=OpaqueGraph)
    with DroidHooks(OpaqueGraph) as hooks:
        video.hooks = hooks
        droid.terminate()
    # every step is recorded; each releases the previous (within a call and across calls)
    assert not any(video.held)
    assert hooks.result().step == 11


class _NoBaGraph(FakeFactorGraph):
    """A fork whose update_lowmem (signature without ``steps``) runs the update operator but
    never the BA."""

    def update_lowmem(self, *args, **kwargs):
        for _ in range(3):
            self.update_op(self.net, None, None, None, self.ii, self.jj)


def test_a_step_without_ba_is_reported_clearly():
    video = _video(n=4, tstamps=(0, 2, 4, 6))
    droid = FakeDroid(video, graph_cls=_NoBaGraph, edges=proximity_edges(4))
    with DroidHooks(_NoBaGraph) as hooks:
        droid.terminate()
    with pytest.raises(DroidVersionError, match="never called video.ba"):
        hooks.result()


def test_disps_up_is_droids_upsampling_of_the_disparities_before_the_ba(tmp_path):
    # DROID (--upsample) upsamples inside the step, before the BA call: video.disps_up is
    # the convex upsampling of the export's disps with the export's upmask, not of disps_after
    from droid_export.writer import write_reference

    from .fake_droid import convex_upsample

    video = _video(n=6, tstamps=range(6))
    droid = FakeDroid(video, upsample=True)
    with DroidHooks(FakeFactorGraph, capture_disps_up=True) as hooks:
        droid.terminate()
    c = hooks.result()
    upmask, _ = c.upmask_array()
    path = str(tmp_path / "droid_reference.npz")
    write_reference(path, c)
    with np.load(path) as z:
        assert "disps_up" not in z.files
        up = z["disps_up_before"]
        for k in range(c.n):
            np.testing.assert_allclose(up[k], convex_upsample(z["disps_before"][k], upmask[k]),
                                       rtol=1e-6)
            assert not np.allclose(up[k], convex_upsample(z["disps_after"][k], upmask[k]),
                                   rtol=1e-4)


class _Tensor:
    """Duck-typed torch tensor on ``device``: ``.cpu()`` of a GPU tensor is a new host copy."""

    def __init__(self, a, device):
        self.a, self.device, self.dtype = a, type("D", (), {"type": device})(), "torch.float32"

    def detach(self):
        return self

    def cpu(self):
        return self if self.device.type == "cpu" else _Tensor(self.a.copy(), "cpu")

    def numpy(self):
        return self.a


def test_to_numpy_copies_a_gpu_tensor_once_and_never_aliases():
    a = np.arange(6, dtype=np.float32)
    host = to_numpy(_Tensor(a, "cpu"))
    assert not np.shares_memory(host, a)  # a CPU tensor's numpy() aliases it: copied
    gpu = _Tensor(a, "cuda")
    got = to_numpy(gpu)
    assert not np.shares_memory(got, a)
    np.testing.assert_array_equal(got, a)
