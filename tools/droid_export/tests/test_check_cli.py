"""The exporter's file is accepted by the Rust reader: ``pvfusion check`` exits 0.

The binary is ``$PVFUSION_BIN``, else ``$CARGO_TARGET_DIR/debug/pvfusion``, else the
repository's ``target/debug/pvfusion``, else ``/work/target/debug/pvfusion`` (build it with
``cargo build`` first). Without a binary the tests are skipped, except under CI (``CI`` set),
where a missing binary is a failure.
"""

from __future__ import annotations

import json
import os
import subprocess

import numpy as np
import pytest

from droid_export.writer import build_tensors, save_safetensors, write_frontend, write_npz

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(
    os.path.abspath(__file__)))))


def find_binary():
    env = os.environ.get("PVFUSION_BIN")
    if env:
        if not os.path.isfile(env):
            pytest.fail(f"PVFUSION_BIN={env} does not exist")
        return env
    cands = []
    if os.environ.get("CARGO_TARGET_DIR"):
        cands.append(os.path.join(os.environ["CARGO_TARGET_DIR"], "debug", "pvfusion"))
    cands += [os.path.join(REPO, "target", "debug", "pvfusion"),
              "/work/target/debug/pvfusion"]
    for c in cands:
        if os.path.isfile(c) and os.access(c, os.X_OK):
            return c
    msg = f"pvfusion binary not found (tried {cands}); run `cargo build` or set PVFUSION_BIN"
    if os.environ.get("CI", "").lower() not in ("", "0", "false"):
        pytest.fail(msg)
    pytest.skip(msg)


@pytest.fixture(scope="module")
def pvfusion():
    return find_binary()


def check(pvfusion, dataset, frontend=None, *extra):
    cmd = [pvfusion, "check", dataset]
    if frontend is not None:
        cmd += ["--frontend", frontend]
    cmd += list(extra)
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300)


def _explain(r):
    return f"exit {r.returncode}\nstdout:\n{r.stdout}\nstderr:\n{r.stderr}"


def test_check_accepts_the_export_in_the_sequence_folder(run, pvfusion):
    path = os.path.join(run.root, "frontend.safetensors")
    write_frontend(path, run.capture, run.stamps, sequence="seq",
                   metadata={"preprocessing": run.prep.metadata()})
    r = check(pvfusion, run.root, path)
    assert r.returncode == 0, _explain(r)
    # the default location, as `pvfusion reconstruct SEQUENCE` will use it; the summary
    # must describe the export the stand-in run produced
    r = check(pvfusion, run.root, None, "--json")
    assert r.returncode == 0, _explain(r)
    s = json.loads(r.stdout)
    c = run.capture
    assert s["export"]["keyframes"] == c.n and s["export"]["edges"] == c.ii.size
    assert s["export"]["coarse"] == [4, 6] and s["export"]["image_size"] == [32, 48]
    assert s["export"]["has_damping"] and s["export"]["has_upmask"]
    assert s["export"]["isolated_keyframes"] == []
    assert s["export"]["metadata"]["source"] == "droid-slam"
    assert s["keyframes_with_image"] == c.n  # every keyframe stamp is a cam0 image
    assert s["problems"] == []


def test_check_accepts_the_npz(run, pvfusion):
    path = os.path.join(run.root, "frontend.npz")
    write_npz(path, run.capture, run.stamps, sequence="seq")
    r = check(pvfusion, run.root, path)
    assert r.returncode == 0, _explain(r)


def test_check_accepts_an_export_without_the_optional_upmask(run, pvfusion):
    path = os.path.join(run.root, "no_upmask.safetensors")
    write_frontend(path, run.capture, run.stamps, include_upmask=False)
    r = check(pvfusion, run.root, path)
    assert r.returncode == 0, _explain(r)


def test_check_refuses_a_self_edge_that_bypassed_the_exporter(run, pvfusion):
    # The exporter would refuse this (test_writer); written raw, the reader must refuse it.
    tensors, meta, _ = build_tensors(run.capture, run.stamps)
    jj = tensors["jj"].copy()
    jj[3] = tensors["ii"][3]
    tensors["jj"] = jj
    path = os.path.join(run.root, "bad.safetensors")
    save_safetensors(path, tensors, meta)
    r = check(pvfusion, run.root, path)
    assert r.returncode == 2, _explain(r)
    assert "self-edge" in r.stderr and "edge 3" in r.stderr, _explain(r)


def test_check_refuses_stamps_missing_from_the_dataset(run, pvfusion):
    # Control that `check` does compare the export with the dataset: shift every stamp by
    # half a frame period (25 ms), beyond any matching tolerance.
    tensors, meta, _ = build_tensors(run.capture, run.stamps)
    tensors["timestamps"] = tensors["timestamps"] + np.int64(25_000_000)
    path = os.path.join(run.root, "shifted.safetensors")
    save_safetensors(path, tensors, meta)
    r = check(pvfusion, run.root, path)
    assert r.returncode == 2, _explain(r)
    assert "timestamps match" in r.stderr, _explain(r)
