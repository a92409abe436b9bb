"""run_euroc.py end to end on the NumPy DROID stand-in (a fake checkout and a fake torch
module under tests/fake_env), then ``pvfusion check`` on the sequence folder."""

from __future__ import annotations

import json
import os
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
