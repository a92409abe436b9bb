"""The raw capture dump (droid_capture.npz): every Capture field round-trips exactly, and a
foreign or damaged file is refused with one line naming the file and the field."""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import zipfile

import numpy as np
import pytest

from droid_export.capture_file import (ARRAY_FIELDS, JSON_FIELDS, CaptureFileError,
                                       load_capture, save_capture)
from droid_export.hooks import Capture, UpmaskStore
from droid_export.writer import build_tensors, write_npz


def _same(a, b):
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype
                and a.shape == b.shape and np.array_equal(a, b, equal_nan=a.dtype.kind == "f"))
    return a == b


def _assert_same_capture(c, d):
    for f in dataclasses.fields(Capture):
        a, b = getattr(c, f.name), getattr(d, f.name)
        if f.name == "upmask":
            assert sorted(a) == sorted(b)
            for k in a:
                assert _same(np.asarray(a[k]), np.asarray(b[k])), k
        else:
            assert _same(a, b), f.name


def test_the_dump_knows_every_capture_field():
    # a Capture field added later must be added to the dump too
    names = {f.name for f in dataclasses.fields(Capture)}
    assert names == set(ARRAY_FIELDS) | set(JSON_FIELDS) | {"upmask"}


def test_every_field_round_trips_exactly(run, tmp_path):
    c = run.capture
    c.disps_up = np.arange(c.n * 32 * 48, dtype=np.float32).reshape(c.n, 32, 48)
    (tmp_path / "out").mkdir()
    path = str(tmp_path / "out" / "droid_capture.npz")
    save_capture(path, c, runner={"sequence": "s", "size": [32, 48]},
                 arrays={"stamps": np.asarray(run.stamps, dtype=np.int64)})
    d = load_capture(path)
    _assert_same_capture(c, d.capture)
    assert d.runner == {"sequence": "s", "size": [32, 48]}
    np.testing.assert_array_equal(d.arrays["stamps"], run.stamps)
    assert os.listdir(tmp_path / "out") == ["droid_capture.npz"]  # no temporary file left
    # and the export built from it is the same
    t1, m1, _ = build_tensors(c, run.stamps)
    t2, m2, _ = build_tensors(d.capture, run.stamps)
    assert m1 == m2 and set(t1) == set(t2)
    for k in t1:
        assert t1[k].dtype == t2[k].dtype and t1[k].tobytes() == t2[k].tobytes(), k


def test_optional_fields_missing_masks_and_odd_masks_round_trip(run, tmp_path):
    c = copy.deepcopy(run.capture)
    c.poses_after = c.disps_after = c.disps_up = None
    c.image_size, c.steps = None, None
    del c.upmask[2]  # a keyframe without mask
    c.upmask[4] = np.ones((576, 4, 5), np.float32)  # a mask of another shape (refused later)
    path = str(tmp_path / "d.npz")
    save_capture(path, c)
    d = load_capture(path).capture
    _assert_same_capture(c, d)
    assert 2 not in d.upmask and d.upmask[4].shape == (576, 4, 5)
    # a plain dict (not the hooks' store) is dumped as well
    c.upmask = {k: np.asarray(v) for k, v in c.upmask.items()}
    save_capture(path, c)
    _assert_same_capture(c, load_capture(path).capture)


def test_no_entry_of_the_dump_needs_pickle(run, tmp_path):
    path = str(tmp_path / "d.npz")
    save_capture(path, run.capture, runner={"x": 1})
    with np.load(path, allow_pickle=False) as z:
        for name in z.files:
            assert not z[name].dtype.hasobject, name


def _rewrite(path, **entries):
    """The archive at ``path`` with some entries replaced (None: removed)."""
    with np.load(path, allow_pickle=False) as z:
        items = {k: z[k] for k in z.files}
    for k, v in entries.items():
        if v is None:
            items.pop(k, None)
        else:
            items[k] = v
    with open(path, "wb") as f:
        np.savez(f, **items)


@pytest.fixture
def dump(run, tmp_path):
    path = str(tmp_path / "droid_capture.npz")
    save_capture(path, run.capture, runner={"sequence": "s"})
    return path


def _refused(path, *needles):
    with pytest.raises(CaptureFileError) as e:
        load_capture(path)
    msg = str(e.value)
    assert "\n" not in msg and path in msg, msg
    for n in needles:
        assert n in msg, msg
    return msg


def test_a_foreign_npz_is_refused(run, tmp_path):
    path = str(tmp_path / "frontend.npz")
    write_npz(path, run.capture, run.stamps)
    _refused(path, "field `__capture__`", "missing", "frontend.npz")


def test_not_an_archive_is_refused(tmp_path):
    path = str(tmp_path / "droid_capture.npz")
    with open(path, "wb") as f:
        f.write(b"this is not an npz file at all")
    _refused(path, "field `__capture__`", "not a NumPy .npz archive")
    open(path, "wb").close()
    _refused(path, "field `__capture__`", "empty")
    _refused(str(tmp_path / "absent.npz"), "cannot read")


def test_a_truncated_dump_is_refused(dump):
    with open(dump, "rb") as f:
        data = f.read()
    with open(dump, "wb") as f:
        f.write(data[:len(data) // 2])
    _refused(dump, "damaged")


def test_a_damaged_entry_is_refused_by_name(dump):
    with zipfile.ZipFile(dump) as zf:
        info = zf.getinfo("target.npy")
    with open(dump, "r+b") as f:
        f.seek(info.header_offset + 26)
        name_len = int.from_bytes(f.read(2), "little")
        extra_len = int.from_bytes(f.read(2), "little")
        pos = info.header_offset + 30 + name_len + extra_len + info.file_size - 3
        f.seek(pos)
        b = f.read(1)
        f.seek(pos)
        f.write(bytes([b[0] ^ 0xFF]))  # one flipped bit pattern inside target's data
    _refused(dump, "field `target`", "damaged")


@pytest.mark.parametrize("entries,needles", [
    ({"poses": None}, ["field `poses`", "missing"]),
    ({"ii": np.zeros(3, np.float32)}, ["field `ii`", "float32", "integer"]),
    ({"disps": np.zeros((2, 3), np.float32)}, ["field `disps`", "2 dimension(s)"]),
    ({"weight": np.array([{"a": 1}], dtype=object)}, ["field `weight`", "object array"]),
    ({"upmask_keys": None}, ["field `upmask_keys`", "missing"]),
    ({"upmask_keys": np.array([99])}, ["field `upmask_keys`", "keyframe 99"]),
    ({"__capture__": np.array("{not json")}, ["field `__capture__`", "not JSON"]),
    ({"__capture__": np.array(json.dumps({"format": "other", "version": 1}))},
     ["field `__capture__`", "'other'"]),
    ({"__capture__": np.array(json.dumps({"format": "pvfusion-droid-capture",
                                          "version": 7}))},
     ["field `__capture__`", "version 7"]),
], ids=["missing", "dtype", "ndim", "pickled", "no-keys", "bad-key", "json", "format",
        "version"])
def test_a_bad_entry_is_refused_by_name(dump, entries, needles):
    _rewrite(dump, **entries)
    _refused(dump, *needles)


@pytest.mark.parametrize("field,value,needle", [
    ("step", "11", "field `step`"),
    ("stereo", 0, "field `stereo`"),
    ("image_size", [32], "field `image_size`"),
    ("ba_params", [], "field `ba_params`"),
    ("backend_call", None, "field `backend_call`"),
])
def test_a_bad_header_field_is_refused_by_name(dump, field, value, needle):
    with np.load(dump, allow_pickle=False) as z:
        header = json.loads(str(z["__capture__"][()]))
    header["fields"][field] = value
    _rewrite(dump, __capture__=np.array(json.dumps(header)))
    _refused(dump, needle)


def test_upmask_store_is_one_dense_array_and_the_export_does_not_copy_it(run):
    c = run.capture
    assert isinstance(c.upmask, UpmaskStore)
    dense = c.upmask.dense
    assert dense.shape == (c.n, 576, 4, 6) and dense.dtype == np.float16
    arr, missing = c.upmask_array()
    assert missing == [] and np.shares_memory(arr, dense)
    tensors, _, _ = build_tensors(c, run.stamps)
    assert np.shares_memory(tensors["upmask"], dense)
    # asking for another dtype, or a store with an odd entry, falls back to a copy
    assert not np.shares_memory(c.upmask_array(np.float32)[0], dense)
    c2 = copy.deepcopy(c)
    c2.upmask[0] = np.zeros((576, 4, 5), np.float16)
    assert 0 in c2.upmask and c2.upmask[0].shape == (576, 4, 5)


def test_upmask_store_behaves_like_the_dict_it_replaces():
    s = UpmaskStore(rows=2)
    a = np.full((576, 2, 3), 1.5, np.float16)
    s[1] = a
    s[3] = a  # beyond the preallocated rows: grows
    assert sorted(s) == [1, 3] and len(s) == 2 and s.dense.shape[0] == 4
    np.testing.assert_array_equal(s[3], a)
    s[0] = a.astype(np.float32) * 2  # a wider dtype: widened, values kept
    assert s.dense.dtype == np.float32 and s[1][0, 0, 0] == 1.5 and s[0][0, 0, 0] == 3.0
    del s[1]
    assert sorted(s) == [0, 3] and np.all(s.dense[1] == 0) and s.get(1) is None
    with pytest.raises(KeyError):
        s[7]
    with pytest.raises(KeyError):
        del s[7]
    view, missing = s.dense_view(4)
    assert missing == [1, 2] and np.shares_memory(view, s.dense)
