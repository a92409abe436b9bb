"""The written file follows contract v1 exactly, and bad captures are refused before writing."""

from __future__ import annotations

import copy
import json
import os

import numpy as np
import pytest
from safetensors import safe_open
from safetensors.numpy import load_file

from droid_export.writer import ExportError, build_tensors, write_frontend, write_npz


# name -> (dtype, shape as a function of N, E, h, w): the contract's table, as written.
def contract(n, e, h, w):
    return {
        "poses": (np.float32, (n, 7)),
        "disps": (np.float32, (n, h, w)),
        "intrinsics": (np.float32, (4,)),
        "image_size": (np.int64, (2,)),
        "timestamps": (np.int64, (n,)),
        "ii": (np.int64, (e,)),
        "jj": (np.int64, (e,)),
        "target": (np.float32, (e, h, w, 2)),
        "weight": (np.float16, (e, h, w, 2)),
        "damping": (np.float32, (n, h, w)),
        "upmask": (np.float16, (n, 576, h, w)),
    }


def _out(tmp_path):
    d = tmp_path / "out"
    d.mkdir(exist_ok=True)
    return d


def _write(run, tmp_path, **kw):
    path = str(_out(tmp_path) / "frontend.safetensors")
    rep = write_frontend(path, run.capture, run.stamps, sequence="seq",
                         metadata={"preprocessing": run.prep.metadata()}, **kw)
    return path, rep


def test_round_trip_exact_shapes_dtypes_and_values(run, tmp_path):
    path, rep = _write(run, tmp_path)
    t = load_file(path)
    c = run.capture
    n, e, h, w = c.n, c.ii.size, 4, 6
    want = contract(n, e, h, w)
    assert set(t) == set(want)
    for name, (dt, shape) in want.items():
        assert t[name].dtype == dt, name
        assert t[name].shape == shape, name
    np.testing.assert_array_equal(t["poses"], c.poses)
    np.testing.assert_array_equal(t["disps"], c.disps)
    np.testing.assert_array_equal(t["intrinsics"], c.intrinsics[0])
    np.testing.assert_array_equal(t["image_size"], [32, 48])
    np.testing.assert_array_equal(t["ii"], c.ii)
    np.testing.assert_array_equal(t["jj"], c.jj)
    np.testing.assert_array_equal(t["target"], c.target)
    np.testing.assert_array_equal(t["weight"].astype(np.float32), c.weight)
    np.testing.assert_array_equal(t["damping"], c.damping)
    for k in range(n):
        np.testing.assert_array_equal(t["upmask"][k], c.upmask[k])
    # the keyframes' EuRoC stamps: rows video.tstamp of data.csv
    rows = run.video.tstamp[:n].astype(int)
    np.testing.assert_array_equal(t["timestamps"], [run.stamps[r] for r in rows])
    assert np.all(np.diff(t["timestamps"]) > 0)
    # the BA's full-resolution intrinsics are the preprocessing's K_out exactly
    np.testing.assert_array_equal(8.0 * t["intrinsics"].astype(np.float64), run.prep.out_k)
    assert rep["n"] == n and rep["e"] == e and rep["upmask_missing"] == []

    with safe_open(path, framework="numpy") as f:
        meta = f.metadata()
    assert meta["format"] == "pvfusion-frontend" and meta["version"] == "1"
    assert meta["source"] == "droid-slam" and meta["sequence"] == "seq"
    assert all(isinstance(v, str) for v in meta.values())
    prep = json.loads(meta["preprocessing"])
    assert prep["out_size_hw"] == [32, 48]
    assert prep["out_intrinsics"] == list(run.prep.out_k)
    ba = json.loads(meta["droid_ba"])
    assert (ba["t0"], ba["lm"], ba["ep"], ba["eta_check"]) == (1, 1e-5, 1e-2, "ok")
    # no temporary file left behind
    assert os.listdir(_out(tmp_path)) == ["frontend.safetensors"]


def test_npz_carries_the_same_tensors_and_json_metadata(run, tmp_path):
    path = str(tmp_path / "frontend.npz")
    write_npz(path, run.capture, run.stamps, sequence="seq")
    st, _, _ = build_tensors(run.capture, run.stamps, sequence="seq")
    with np.load(path) as z:
        meta = json.loads(str(z["__metadata__"][()]))
        assert z["__metadata__"].shape == ()
        assert set(z.files) == set(st) | {"__metadata__"}
        for k, v in st.items():
            assert z[k].dtype == v.dtype and z[k].shape == v.shape
            np.testing.assert_array_equal(z[k], v)
    assert meta["format"] == "pvfusion-frontend" and meta["version"] == "1"


def test_weight_stays_f32_when_f16_would_round(run, tmp_path):
    run.capture.weight = run.capture.weight.copy()
    run.capture.weight[0, 0, 0, 0] = 0.1234567
    path, _ = _write(run, tmp_path)
    t = load_file(path)
    assert t["weight"].dtype == np.float32
    assert t["weight"][0, 0, 0, 0] == np.float32(0.1234567)


def test_keyframe_without_upmask_is_zero_filled_and_reported(run, tmp_path):
    del run.capture.upmask[3]
    path, rep = _write(run, tmp_path)
    assert rep["upmask_missing"] == [3]
    t = load_file(path)
    assert np.all(t["upmask"][3] == 0)
    assert np.all(t["upmask"][4][0] == 4)
    with safe_open(path, framework="numpy") as f:
        assert json.loads(f.metadata()["upmask_missing"]) == [3]


def _self_edge(c):
    c.jj = c.jj.copy()
    c.jj[5] = c.ii[5]


def _set(name, index, value):
    def f(c):
        a = np.array(getattr(c, name), copy=True)
        a[index] = value
        setattr(c, name, a)
    return f


BAD = [
    ("self-edge", _self_edge, "`ii`.*edge 5 is a self-edge"),
    ("edge index", _set("jj", 2, 99), "`jj`.*edge 2.*outside"),
    ("negative index", _set("ii", 0, -1), "`ii`.*edge 0"),
    ("weight > 1", _set("weight", (1, 0, 0, 1), 1.5), "`weight`.*outside \\[0, 1\\]"),
    ("non-positive disparity", _set("disps", (2, 1, 1), 0.0), "`disps`.*keyframe 2"),
    ("NaN target", _set("target", (0, 0, 0, 0), np.nan), "`target`.*non-finite"),
    ("quaternion", _set("poses", (1, 6), 0.5), "`poses`.*keyframe 1.*quaternion"),
    ("two cameras", _set("intrinsics", (3, 0), 99.0), "`intrinsics`.*keyframe 3"),
    ("unmapped stream index", _set("tstamp", 2, 77.0), "`timestamps`.*keyframe 2.*77"),
    ("non-integer stream index", _set("tstamp", 1, 2.5), "`timestamps`.*keyframe 1"),
    ("stamps out of order", _set("tstamp", 1, 0.0), "`timestamps`.*keyframe 1"),
    ("stereo", lambda c: setattr(c, "stereo", True), "`ii`.*stereo"),
    ("sensor depth", lambda c: setattr(c, "sensor_depth", True), "`disps`.*sensor depth"),
    ("image size", lambda c: setattr(c, "image_size", (30, 48)), "`image_size`"),
    ("upmask shape", lambda c: c.upmask.__setitem__(0, np.zeros((576, 4, 5), np.float16)),
     "`upmask`.*keyframe 0"),
]


@pytest.mark.parametrize("label,mutate,msg", BAD, ids=[b[0] for b in BAD])
def test_bad_capture_is_refused_before_anything_is_written(run, tmp_path, label, mutate, msg):
    run.capture = copy.deepcopy(run.capture)
    mutate(run.capture)
    with pytest.raises(ExportError, match=msg):
        _write(run, tmp_path)
    assert os.listdir(_out(tmp_path)) == []


def test_a_good_capture_passes_the_same_checks(run, tmp_path):
    # control for the parametrised refusals: the unmodified capture is accepted
    _write(run, tmp_path)
    assert os.listdir(_out(tmp_path)) == ["frontend.safetensors"]


def test_reference_file_holds_droids_before_and_after(run, tmp_path):
    from droid_export.writer import write_reference

    path = str(_out(tmp_path) / "droid_reference.npz")
    write_reference(path, run.capture)
    pre, post, _ = run.video.ba_log[-1]
    with np.load(path) as z:
        np.testing.assert_array_equal(z["poses_before"], pre["poses"])
        np.testing.assert_array_equal(z["poses_after"], post["poses"])
        np.testing.assert_array_equal(z["disps_after"], post["disps"])
        assert json.loads(str(z["__metadata__"][()]))["droid_ba"]


def test_a_nan_upmask_logit_is_refused_naming_keyframe_and_channel(run, tmp_path):
    run.capture = copy.deepcopy(run.capture)
    run.capture.upmask[5] = run.capture.upmask[5].copy()
    run.capture.upmask[5][7, 1, 2] = np.inf
    msg = r"`upmask`: non-finite value inf at index \[5, 7, 1, 2\]"
    with pytest.raises(ExportError, match=msg):
        _write(run, tmp_path)
    assert os.listdir(_out(tmp_path)) == []
    _write(run, tmp_path, include_upmask=False)  # without the mask the capture is fine


def test_the_same_export_is_the_same_bytes(run, tmp_path):
    # safetensors keeps metadata in a hash map of varying order; the writer sorts it
    meta = {f"key{i}": str(i) for i in range(12)}
    blobs = []
    for i in range(4):
        path = str(tmp_path / f"e{i}.safetensors")
        write_frontend(path, run.capture, run.stamps, sequence="seq", metadata=meta)
        with open(path, "rb") as f:
            blobs.append(f.read())
    assert all(b == blobs[0] for b in blobs)
    n = int.from_bytes(blobs[0][:8], "little")
    header = json.loads(blobs[0][8:8 + n].decode("utf-8"))
    keys = list(header["__metadata__"])
    assert keys == sorted(keys)
    t = load_file(str(tmp_path / "e0.safetensors"))
    np.testing.assert_array_equal(t["poses"], run.capture.poses)
