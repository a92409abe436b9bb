"""run_euroc.py end to end on the NumPy DROID stand-in (a fake checkout and a fake torch
module under tests/fake_env), then ``pvfusion check`` on the sequence folder."""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys

import numpy as np
import pytest
from safetensors import safe_open
from safetensors.numpy import load_file

from droid_export.png import PngError, decode_gray, read_gray
from droid_export.preprocess import Preprocessing, RawCamera, remap, undistort_map

from . import euroc_fixture as ef
from .test_check_cli import _explain, check, find_binary

HERE = os.path.dirname(os.path.abspath(__file__))
TOOLS = os.path.dirname(os.path.dirname(HERE))
RUNNER = os.path.join(TOOLS, "droid_export", "run_euroc.py")
FAKE_ENV = os.path.join(HERE, "fake_env")
FAKE_DROID = os.path.join(FAKE_ENV, "droid_checkout")


def run_runner(seq, *extra, env_extra=None):
    env = dict(os.environ)
    env.update(env_extra or {})
    env["PYTHONPATH"] = os.pathsep.join([FAKE_ENV, TOOLS])
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    weights = os.path.join(os.path.dirname(seq), "droid.pth")  # the stand-in never reads it
    with open(weights, "wb"):
        pass
    cmd = [sys.executable, RUNNER, seq, "--droid", FAKE_DROID, "--weights", weights,
           "--size", "32x48", "--stride", "2", "--buffer", "16"] + list(extra)
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)


@pytest.fixture
def seq(tmp_path):
    root = str(tmp_path / "V0_00_test")
    stamps = ef.write_sequence(root, 20)
    return root, stamps


def test_runner_writes_a_valid_export_into_the_sequence(seq):
    root, stamps = seq
    r = run_runner(root, "--npz")
    assert r.returncode == 0, _explain(r)
    path = os.path.join(root, "frontend.safetensors")
    t = load_file(path)
    # tracked rows 0, 2, ..., 18; the stand-in's motion filter drops every third (2, 8, 14)
    rows = [0, 4, 6, 10, 12, 16, 18]
    np.testing.assert_array_equal(t["timestamps"], [stamps[i] for i in rows])
    np.testing.assert_array_equal(t["image_size"], [32, 48])
    cam = RawCamera.from_sensor_yaml(os.path.join(root, "mav0", "cam0", "sensor.yaml"))
    prep = Preprocessing.for_size(cam, (32, 48))
    np.testing.assert_array_equal(8.0 * t["intrinsics"].astype(np.float64), prep.out_k)
    assert t["poses"].shape == (7, 7) and t["upmask"].shape == (7, 576, 4, 6)
    with safe_open(path, framework="numpy") as f:
        meta = f.metadata()
    assert meta["sequence"] == "V0_00_test"
    stream = json.loads(meta["stream"])
    assert (stream["stride"], stream["tracked"]) == (2, 10)
    assert json.loads(meta["preprocessing"])["out_size_hw"] == [32, 48]
    assert os.path.isfile(os.path.join(root, "frontend.npz"))
    # the filler's trajectory covers every image from the first to the last tracked one
    with open(os.path.join(root, "droid_trajectory.txt")) as f:
        lines = [ln for ln in f if not ln.startswith("#")]
    assert len(lines) == 19
    assert lines[3].split()[0] == f"{stamps[3] // 10**9}.{stamps[3] % 10**9:09d}"


def test_runner_output_passes_pvfusion_check(seq):
    pvfusion = find_binary()
    root, _ = seq
    r = run_runner(root)
    assert r.returncode == 0, _explain(r)
    r = check(pvfusion, root)
    assert r.returncode == 0, _explain(r)


def test_runner_reports_a_missing_sequence_in_one_line(tmp_path):
    r = run_runner(str(tmp_path / "nothing"))
    assert r.returncode == 2
    assert r.stderr.startswith("error: ") and "data.csv" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_runner_reports_a_wrong_droid_folder(seq, tmp_path):
    root, _ = seq
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([FAKE_ENV, TOOLS]))
    r = subprocess.run([sys.executable, RUNNER, root, "--droid", str(tmp_path), "--weights",
                        "x.pth", "--size", "32x48"], capture_output=True, text=True, env=env,
                       timeout=300)
    assert r.returncode == 2, _explain(r)
    assert "not a DROID-SLAM checkout" in r.stderr


def test_png_decoder_reads_the_fixture_and_all_filters(tmp_path):
    img = (np.arange(7 * 11).reshape(7, 11) * 37 % 256).astype(np.uint8)
    np.testing.assert_array_equal(decode_gray(ef.png_gray(img)), img)
    for f in range(5):
        np.testing.assert_array_equal(decode_gray(ef.png_gray(img, filter_type=f)), img)
    p = tmp_path / "x.png"
    p.write_bytes(b"not a png")
    with pytest.raises(PngError, match="x.png: not a PNG"):
        read_gray(str(p))


def test_runner_feeds_droid_the_remap_of_the_raw_png(seq, tmp_path):
    # The image DROID gets is pvfusion's remap of the raw file: same map, same sampling.
    root, stamps = seq
    dump = str(tmp_path / "first.npy")
    r = run_runner(root, "--no-trajectory", env_extra={"FAKE_DROID_DUMP": dump})
    assert r.returncode == 0, _explain(r)
    fed = np.load(dump)
    raw = read_gray(os.path.join(root, "mav0", "cam0", "data", f"{stamps[0]}.png"))
    cam = RawCamera.from_sensor_yaml(os.path.join(root, "mav0", "cam0", "sensor.yaml"))
    prep = Preprocessing.for_size(cam, (32, 48))
    want = remap(raw, undistort_map(cam, (32, 48), prep.out_k))
    np.testing.assert_array_equal(fed, want)
    # and it is not just the raw image cut down: the distortion moved pixels
    assert not np.array_equal(fed, raw[:32, :48])


# ----- the raw capture dump and --from-capture -----

def _from_capture(seq, dump, *extra):
    """run_euroc.py --from-capture without the stand-in DROID or torch on the path (neither
    is needed) and without --droid/--weights."""
    env = dict(os.environ, PYTHONPATH=TOOLS, PYTHONDONTWRITEBYTECODE="1")
    cmd = [sys.executable, RUNNER, seq, "--from-capture", dump] + list(extra)
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)


def _read(path):
    with open(path, "rb") as f:
        return f.read()


def test_a_refused_export_keeps_the_run_and_the_retry_writes_the_same_bytes(seq, tmp_path):
    root, _ = seq
    nan = {"FAKE_DROID_NAN_UPMASK": "3"}  # keyframe 3's upmask gets a NaN logit
    # The reference: a direct run with the option that avoids the fault.
    ref = tmp_path / "direct"
    r = run_runner(root, "--no-upmask", "--out", str(ref / "frontend.safetensors"),
                   env_extra=nan)
    assert r.returncode == 0, _explain(r)
    assert not (ref / "droid_capture.npz").exists()  # removed after a successful export
    # The same run without it is refused after DROID ran, but the run is kept.
    out = tmp_path / "refused"
    r = run_runner(root, "--out", str(out / "frontend.safetensors"), env_extra=nan)
    assert r.returncode == 2, _explain(r)
    dump = str(out / "droid_capture.npz")
    err = r.stderr.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: export refused: `upmask`")
    assert "non-finite" in err and dump in err and "--from-capture" in err, err
    assert os.path.isfile(dump) and not (out / "frontend.safetensors").exists()
    # The retry the message proposes (it adds --no-upmask for a bad upmask) runs without
    # DROID, torch or a GPU and writes byte for byte what the direct run wrote.
    retry = shlex.split(err.split("without DROID: ", 1)[1])
    assert retry[0] == "python" and "--no-upmask" in retry and "--droid" not in retry
    env = dict(os.environ, PYTHONPATH=TOOLS, PYTHONDONTWRITEBYTECODE="1")
    r = subprocess.run([sys.executable] + retry[1:], capture_output=True, text=True, env=env,
                       timeout=300)
    assert r.returncode == 0, _explain(r)
    assert "DROID is not run" in r.stdout
    assert _read(out / "frontend.safetensors") == _read(ref / "frontend.safetensors")
    assert _read(out / "droid_trajectory.txt") == _read(ref / "droid_trajectory.txt")
    assert os.path.isfile(dump)  # the input of --from-capture is never removed
    # and the dump still refuses what it refused (nothing was silently dropped)
    r = _from_capture(root, dump, "--out", str(out / "again.safetensors"))
    assert r.returncode == 2 and "`upmask`" in r.stderr and dump in r.stderr, _explain(r)


def test_keep_capture_keeps_the_dump_and_it_rebuilds_the_export(seq, tmp_path):
    root, _ = seq
    r = run_runner(root, "--keep-capture", "--npz")
    assert r.returncode == 0, _explain(r)
    dump = os.path.join(root, "droid_capture.npz")
    assert os.path.isfile(dump) and f"kept {dump}" in r.stdout
    first = _read(os.path.join(root, "frontend.safetensors"))
    os.remove(os.path.join(root, "frontend.safetensors"))
    r = _from_capture(root, dump, "--no-trajectory")
    assert r.returncode == 0, _explain(r)
    assert _read(os.path.join(root, "frontend.safetensors")) == first
    pvfusion = find_binary()
    r = check(pvfusion, root)
    assert r.returncode == 0, _explain(r)


@pytest.mark.parametrize("content,field", [
    (b"PK\x03\x04 not really a zip", "`__capture__`"),
    (None, "`__capture__`"),  # a frontend.npz export, not a dump
])
def test_from_capture_refuses_a_foreign_or_corrupt_file_in_one_line(seq, tmp_path, content,
                                                                    field):
    root, _ = seq
    path = str(tmp_path / "droid_capture.npz")
    if content is None:
        r = run_runner(root, "--npz", "--no-trajectory")
        assert r.returncode == 0, _explain(r)
        path = os.path.join(root, "frontend.npz")
    else:
        with open(path, "wb") as f:
            f.write(content)
    r = _from_capture(root, path)
    assert r.returncode == 2, _explain(r)
    err = r.stderr.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"error: capture dump {path}: "), err
    assert field in err


def test_from_capture_refuses_a_damaged_field_in_one_line(seq, tmp_path):
    root, _ = seq
    r = run_runner(root, "--keep-capture", "--out", str(tmp_path / "frontend.safetensors"))
    assert r.returncode == 0, _explain(r)
    dump = str(tmp_path / "droid_capture.npz")
    with np.load(dump, allow_pickle=False) as z:
        items = {k: z[k] for k in z.files}
    items["damping"] = items["damping"][0]  # [h, w] instead of [N, h, w]
    with open(dump, "wb") as f:
        np.savez(f, **items)
    r = _from_capture(root, dump, "--out", str(tmp_path / "x.safetensors"))
    assert r.returncode == 2, _explain(r)
    err = r.stderr.strip()
    assert len(err.splitlines()) == 1 and dump in err and "field `damping`" in err, err


def test_from_capture_refuses_another_sequence(seq, tmp_path):
    root, _ = seq
    r = run_runner(root, "--keep-capture", "--no-trajectory")
    assert r.returncode == 0, _explain(r)
    other = str(tmp_path / "other")
    ef.write_sequence(other, 21)
    r = _from_capture(other, os.path.join(root, "droid_capture.npz"))
    assert r.returncode == 2, _explain(r)
    assert "not the image list of the run" in r.stderr and "V0_00_test" in r.stderr


def test_without_droid_or_weights_and_without_a_dump_the_runner_says_what_is_missing(seq):
    root, _ = seq
    env = dict(os.environ, PYTHONPATH=TOOLS)
    r = subprocess.run([sys.executable, RUNNER, root], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 2 and "--droid and --weights are required" in r.stderr, _explain(r)


# ----- DROID's args, the script's sys.path, the checkout's year, the metadata -----

def test_a_missing_droid_argument_gets_the_droid_arg_hint(seq):
    root, _ = seq
    r = run_runner(root, env_extra={"FAKE_DROID_WANTS": "new_option"})
    assert r.returncode == 2, _explain(r)
    err = r.stderr.strip()
    assert len(err.splitlines()) == 1 and "--droid-arg new_option=VALUE" in err, err
    r = run_runner(root, "--droid-arg", "new_option=1", env_extra={"FAKE_DROID_WANTS":
                                                                    "new_option"})
    assert r.returncode == 0, _explain(r)


def test_another_attribute_error_keeps_its_traceback(seq):
    root, _ = seq
    r = run_runner(root, env_extra={"FAKE_DROID_BUG": "1"})
    assert r.returncode == 1, _explain(r)
    assert "Traceback" in r.stderr and "not_an_attribute_of_the_video" in r.stderr
    assert "--droid-arg" not in r.stderr


def test_the_scripts_folder_is_not_on_sys_path_for_droid(seq, tmp_path):
    root, _ = seq
    dump = str(tmp_path / "path.json")
    r = run_runner(root, "--no-trajectory", env_extra={"FAKE_DROID_SYSPATH": dump})
    assert r.returncode == 0, _explain(r)
    with open(dump) as f:
        got = json.load(f)
    here = os.path.realpath(os.path.join(TOOLS, "droid_export"))
    assert all(os.path.realpath(p) != here for p in got["sys_path"] if p), got["sys_path"]
    for name, origin in got["found"].items():
        assert origin is None or not os.path.realpath(origin).startswith(here + os.sep), name


def _checkout_with_frontend(tmp_path, line):
    import shutil

    d = str(tmp_path / "droid_copy")
    shutil.copytree(FAKE_DROID, d)
    with open(os.path.join(d, "droid_slam", "droid_frontend.py"), "w") as f:
        f.write("class DroidFrontend:\n    def __update(self):\n"
                f"        if d.item() < self.keyframe_thresh:\n            {line}\n")
    return d


def test_a_2022_checkout_gets_a_one_line_note_about_the_defaults(seq, tmp_path):
    root, _ = seq
    old = _checkout_with_frontend(tmp_path, "self.graph.rm_keyframe(self.t1 - 2)")
    r = run_runner(root, "--no-trajectory", "--droid", old)
    assert r.returncode == 0, _explain(r)
    notes = [ln for ln in r.stdout.splitlines() if ln.startswith("note: ")]
    assert len(notes) == 1 and "2022 code" in notes[0] and "2025" in notes[0], r.stdout
    r = run_runner(root, "--no-trajectory")  # the plain stand-in: no frontend, no note
    assert r.returncode == 0 and "note: " not in r.stdout, _explain(r)


def test_droid_code_year():
    from droid_export.run_euroc import code_year_note, droid_code_year

    assert droid_code_year(FAKE_DROID, "8016d2b9b72b101a3e9ac804ebf20b4c654dc291") == "2022"
    assert droid_code_year(FAKE_DROID, "unknown") is None
    assert code_year_note("2025", "x") is None and code_year_note(None, "x") is None
    assert code_year_note("2022", "8016d2b9b72b").startswith("note: ")


def test_2025_checkout_is_recognised(tmp_path):
    from droid_export.run_euroc import droid_code_year

    new = _checkout_with_frontend(tmp_path, "self.graph.rm_keyframe(self.t1 - 3)")
    assert droid_code_year(new, "unknown") == "2025"


def test_metadata_says_when_the_tstamp_fix_changed_droids_own_output():
    import argparse

    from droid_export.run_euroc import EUROC_DEFAULTS, run_metadata

    args = argparse.Namespace(**EUROC_DEFAULTS)
    a = argparse.Namespace(start=0, stride=2)
    meta = run_metadata({}, "rev", args, a, 10, 0)
    assert meta["tstamp_fixes"] == 0 and "tstamp_fix_effect" not in meta
    meta = run_metadata({}, "rev", args, a, 10, 2)
    assert meta["tstamp_fixes"] == 2
    assert "trajectory" in meta["tstamp_fix_effect"] and "#129" in meta["tstamp_fix_effect"]
