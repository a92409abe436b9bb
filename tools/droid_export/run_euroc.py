#!/usr/bin/env python3
"""Run DROID-SLAM on a EuRoC sequence's cam0 and write ``SEQUENCE/frontend.safetensors``.

    python tools/droid_export/run_euroc.py SEQUENCE --droid DROID-SLAM --weights droid.pth
    pvfusion reconstruct SEQUENCE -o out/

SEQUENCE is the folder holding ``mav0/``. Every ``--stride``-th cam0 image (``data.csv``
order) is undistorted and resized in one bilinear remap to ``--size`` (multiples of 8) with
the pinhole intrinsics K_out that the export records (coarse intrinsics × 8), which is the
image pvfusion rebuilds (docs/droid.md). DROID runs unmodified; the hooks of
``droid_export.hooks`` capture the last step of the global BA that ``Droid.terminate()``
runs. ``video.tstamp`` is the row in ``data.csv``, mapped back to its nanosecond stamp.

The capture is saved to ``droid_capture.npz`` next to the export before it is validated, so
a refused export does not lose the GPU run: fix the cause and rerun with
``--from-capture droid_capture.npz``, which rebuilds the export without DROID, torch or a
GPU. The dump is removed once every output is written, unless ``--keep-capture``.

The defaults are the settings of DROID's 2025 ``evaluation_scripts/test_euroc.py``, whatever
the checkout; with the 2022 code (whose keyframe test differs) the runner says so.

Needs a CUDA GPU, torch, DROID-SLAM's compiled extensions (lietorch, droid_backends),
OpenCV (for reading PNGs; DROID needs it anyway), numpy and safetensors.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import subprocess
import sys
import time

_HERE = os.path.dirname(os.path.abspath(__file__))


def _script_path_fix() -> None:
    """Run as a script, Python puts this file's folder first on ``sys.path``, which would make
    the package's modules (``png``, ``hooks``, ``writer``, …) importable as top-level modules
    for everything DROID imports (a library's ``import png`` would get the exporter's
    decoder). That entry is replaced by ``tools/``, from where the package itself imports."""
    tools = os.path.dirname(_HERE)
    if sys.path and sys.path[0] and os.path.realpath(sys.path[0]) == os.path.realpath(_HERE):
        sys.path[0] = tools
    else:
        sys.path.insert(0, tools)


if __package__ in (None, ""):
    _script_path_fix()

from droid_export.arrays import to_numpy  # noqa: E402
from droid_export.capture_file import (CaptureFileError, load_capture,  # noqa: E402
                                       save_capture)
from droid_export.hooks import DroidHooks, DroidVersionError  # noqa: E402
from droid_export.png import PngError  # noqa: E402
from droid_export.preprocess import CalibError, Preprocessing, RawCamera, remap  # noqa: E402
from droid_export.timestamps import StampError, read_cam0_stamps  # noqa: E402
from droid_export.writer import (ExportError, build_tensors, save_npz,  # noqa: E402
                                 save_safetensors, write_reference)

#: DROID's EuRoC settings (evaluation_scripts/test_euroc.py of 2025), the runner's defaults,
#: whatever the checkout (see :func:`droid_code_year`).
EUROC_DEFAULTS = {
    "buffer": 512, "beta": 0.3, "filter_thresh": 2.4, "warmup": 15, "keyframe_thresh": 3.0,
    "frontend_thresh": 17.5, "frontend_window": 20, "frontend_radius": 2, "frontend_nms": 1,
    "backend_thresh": 24.0, "backend_radius": 2, "backend_nms": 2,
}

#: Name of the raw capture dump, next to the export.
CAPTURE_NAME = "droid_capture.npz"

#: The runner entries a capture dump must carry for --from-capture.
_RUNNER_KEYS = ("sequence", "size", "out_k", "all_rows", "metadata")


class RunnerError(RuntimeError):
    """A condition the runner reports as one `error:` line (exit code 2)."""


def parse_size(s: str):
    try:
        h, w = (int(x) for x in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {s!r}: expected HxW, e.g. 320x512") from None
    if h <= 0 or w <= 0 or h % 8 or w % 8:
        raise argparse.ArgumentTypeError(f"size {s!r}: both sides must be multiples of 8")
    return h, w


def parse_droid_arg(s: str):
    if "=" not in s:
        raise argparse.ArgumentTypeError(f"--droid-arg {s!r}: expected KEY=VALUE")
    k, v = s.split("=", 1)
    try:
        v = json.loads(v)
    except ValueError:
        pass
    return k.strip(), v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("sequence", help="EuRoC sequence folder (holding mav0/)")
    p.add_argument("--droid", default=None,
                   help="DROID-SLAM checkout (holding droid_slam/); not with --from-capture")
    p.add_argument("--weights", default=None,
                   help="DROID's weights file (droid.pth); not with --from-capture")
    p.add_argument("--from-capture", default=None, metavar="FILE",
                   help="rebuild the export from the capture dump FILE of an earlier run "
                        f"({CAPTURE_NAME}) without running DROID (no torch, no GPU); the run's "
                        "settings (--size, --stride, --start, --max-frames, DROID's) come from "
                        "the dump, the output options (--out, --npz, --no-upmask, --reference, "
                        "--no-trajectory) from this command line")
    p.add_argument("--keep-capture", action="store_true",
                   help=f"keep {CAPTURE_NAME} (next to the export) after a successful export; "
                        "it is always kept when the export is refused")
    p.add_argument("--size", type=parse_size, default=(320, 512),
                   help="image size HxW fed to DROID, multiples of 8 (e.g. 320x512, 384x512)")
    p.add_argument("--stride", type=int, default=2, help="track every k-th cam0 image")
    p.add_argument("--start", type=int, default=0, help="first cam0 row to use")
    p.add_argument("--max-frames", type=int, default=None,
                   help="track at most this many images (memory)")
    p.add_argument("--out", default=None,
                   help="export path (default: SEQUENCE/frontend.safetensors)")
    p.add_argument("--npz", action="store_true", help="also write frontend.npz next to it")
    p.add_argument("--no-upmask", action="store_true",
                   help="leave out upmask (pvfusion then upsamples bilinearly; saves ~3 MB/kf)")
    p.add_argument("--reference", action="store_true",
                   help="also write droid_reference.npz (DROID's poses/disparities before and "
                        "after the captured BA; with --upsample also DROID's convex upsampling "
                        "of the disparities before that BA)")
    p.add_argument("--no-trajectory", action="store_true",
                   help="do not write droid_trajectory.txt (all frames, from DROID's filler)")
    p.add_argument("--upsample", action="store_true",
                   help="DROID's --upsample (not needed for the export; costs GPU memory)")
    p.add_argument("--vis", action="store_true", help="DROID's viewer (off by default)")
    for k, v in EUROC_DEFAULTS.items():
        p.add_argument("--" + k.replace("_", "-"), dest=k, type=type(v), default=v,
                       help=f"DROID's {k} (default: 2025 test_euroc.py)")
    p.add_argument("--droid-arg", type=parse_droid_arg, action="append", default=[],
                   metavar="KEY=VALUE", help="extra attribute of DROID's args (JSON value)")
    return p


def droid_revision(root: str) -> str:
    try:
        out = subprocess.run(["git", "-C", root, "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=10)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


#: The frontend's keyframe drop: ``rm_keyframe(self.t1 - 2)`` in the 2022 code (after
#: ``distance([t1-3], [t1-2]) < keyframe_thresh``), ``rm_keyframe(self.t1 - 3)`` in the 2025
#: code (after ``distance([t1-4], [t1-2]) < 2 * keyframe_thresh``).
_KEYFRAME_DROP = re.compile(r"rm_keyframe\(\s*self\.t1\s*-\s*(\d+)\s*\)")
_REV_2022 = "8016d2b"


def droid_code_year(root: str, revision: str):
    """``"2022"`` or ``"2025"`` for the keyframe logic of the checkout at ``root``, ``None``
    when unknown: the revision when it is the 2022 commit (``8016d2b``), else the keyframe drop
    in ``droid_slam/droid_frontend.py``."""
    if revision.startswith(_REV_2022):
        return "2022"
    try:
        with open(os.path.join(root, "droid_slam", "droid_frontend.py"), encoding="utf-8") as f:
            text = f.read()
    except (OSError, UnicodeDecodeError):
        return None
    m = _KEYFRAME_DROP.search(text)
    return {"2": "2022", "3": "2025"}.get(m.group(1)) if m else None


def code_year_note(year, revision: str):
    """The one-line note printed for a 2022 checkout (``None`` otherwise)."""
    if year != "2022":
        return None
    return (f"note: this DROID-SLAM checkout ({revision[:12]}) is the 2022 code, whose keyframe "
            "test differs from the 2025 code's; the runner's defaults are the 2025 "
            "test_euroc.py settings, so the keyframes differ from DROID's own EuRoC runs of "
            "this checkout (pass its test_euroc.py values, e.g. --keyframe-thresh, to match)")


def read_gray(path: str):
    """8-bit gray cam0 image; OpenCV when installed, the package's own PNG decoder
    otherwise."""
    try:
        import cv2
    except ImportError:
        from droid_export.png import read_gray as read_png

        return read_png(path)
    img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ExportError(f"{path}: cannot read image")
    return img


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)
    try:
        return run(a)
    except (RunnerError, DroidVersionError, ExportError, StampError, CalibError,
            PngError, CaptureFileError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def _sequence(a):
    seq = os.path.abspath(a.sequence)
    name = os.path.basename(os.path.normpath(seq))
    if name == "mav0":
        name = os.path.basename(os.path.dirname(seq))
    out = a.out or os.path.join(seq, "frontend.safetensors")
    return seq, name, out


def capture_path(out: str) -> str:
    """Where the raw capture dump of an export at ``out`` goes: ``droid_capture.npz`` in the
    export's folder."""
    return os.path.join(os.path.dirname(os.path.abspath(out)), CAPTURE_NAME)


def run(a) -> int:
    if a.stride < 1 or a.start < 0:
        raise RunnerError("--stride must be >= 1 and --start >= 0")
    if a.from_capture:
        return run_from_capture(a)
    return run_droid(a)


def run_metadata(prep_meta, revision: str, args, a, tracked: int, tstamp_fixes: int):
    """The export's extra metadata of a DROID run."""
    meta = {
        "preprocessing": prep_meta,
        "droid_revision": revision,
        "droid_args": {k: getattr(args, k) for k in sorted(EUROC_DEFAULTS)},
        "stream": {"index": "row of mav0/cam0/data.csv", "start": a.start,
                   "stride": a.stride, "tracked": tracked},
        "tstamp_fixes": tstamp_fixes,
    }
    if tstamp_fixes:
        meta["tstamp_fix_effect"] = (
            f"the hooks corrected DROID's own video.tstamp {tstamp_fixes} time(s) (2022 "
            "rm_keyframe, princeton-vl/DROID-SLAM#129): the keyframe timestamps name the right "
            "images, and DROID's own trajectory (terminate(), droid_trajectory.txt) was "
            "interpolated with the corrected stamps, so it differs from an unhooked run")
    return meta


def run_droid(a) -> int:
    seq, name, out = _sequence(a)
    if not a.droid or not a.weights:
        raise RunnerError("--droid and --weights are required (unless --from-capture FILE)")
    mav0 = seq if os.path.basename(seq) == "mav0" else os.path.join(seq, "mav0")

    rows = read_cam0_stamps(seq)
    stamps = [ns for ns, _ in rows]
    cam = RawCamera.from_sensor_yaml(os.path.join(mav0, "cam0", "sensor.yaml"))
    prep = Preprocessing.for_size(cam, a.size)
    umap = prep.map()
    H, W = prep.out_size
    print(f"{name}: {len(rows)} cam0 images; DROID input {H}x{W}, K_out = "
          f"{[round(x, 4) for x in prep.out_k]}", flush=True)

    track_rows = list(range(a.start, len(rows), a.stride))
    if a.max_frames is not None:
        track_rows = track_rows[:a.max_frames]
    if len(track_rows) < 2:
        raise RunnerError("fewer than 2 images to track")
    last = track_rows[-1]

    droid_dir = os.path.abspath(a.droid)
    if not os.path.isfile(os.path.join(droid_dir, "droid_slam", "droid.py")):
        raise RunnerError(f"{droid_dir}: not a DROID-SLAM checkout (no droid_slam/droid.py)")
    weights = os.path.abspath(a.weights)
    if not os.path.isfile(weights):
        raise RunnerError(f"{weights}: weights file not found (download droid.pth)")
    revision = droid_revision(droid_dir)
    note = code_year_note(droid_code_year(droid_dir, revision), revision)
    if note:
        print(note, flush=True)
    # DROID's scripts run from the checkout root with droid_slam/ on the path; some modules
    # import through the root (e.g. thirdparty.lietorch), so both go on sys.path.
    sys.path[:0] = [os.path.join(droid_dir, "droid_slam"), droid_dir]
    import numpy as np
    import torch

    if not torch.cuda.is_available():
        raise RunnerError("DROID-SLAM needs a CUDA GPU (torch.cuda.is_available() is False)")
    hooks = DroidHooks(capture_disps_up=a.reference and a.upsample,
                       log=lambda m: print(m, flush=True)).install()
    from droid import Droid  # DROID's own module

    def frame(i):
        g = remap(read_gray(rows[i][1]), umap)
        bgr = np.ascontiguousarray(np.repeat(g[None], 3, axis=0))  # [3, H, W] gray as BGR
        # [1, 3, H, W] uint8 (one camera) and the full-resolution [fx, fy, cx, cy]
        return torch.from_numpy(bgr)[None], torch.as_tensor(prep.out_k, dtype=torch.float32)

    def stream(indices):
        for i in indices:
            img, k = frame(i)
            yield i, img, k

    args = argparse.Namespace(
        weights=weights, image_size=[H, W], disable_vis=not a.vis, stereo=False,
        upsample=a.upsample, asynchronous=False, frontend_device="cuda", backend_device="cuda",
        **{k: getattr(a, k) for k in EUROC_DEFAULTS})
    for k, v in a.droid_arg:
        setattr(args, k, v)

    torch.multiprocessing.set_start_method("spawn", force=True)
    t_start = time.time()
    all_rows = list(range(a.start, last + 1))
    try:
        droid = Droid(args)
        for n, (i, img, k) in enumerate(stream(track_rows)):
            droid.track(i, img, intrinsics=k)
            if n % 100 == 0:
                print(f"tracked {n + 1}/{len(track_rows)} images, "
                      f"{int(droid.video.counter.value)} keyframes", flush=True)
        # The filler interpolates every image between the first and last tracked one.
        traj = droid.terminate(stream(all_rows))
    except AttributeError as e:
        wanted = _args_attribute(e, args)
        if wanted is None:
            raise  # a genuine error inside DROID, the hooks or lietorch: keep its traceback
        raise RunnerError(f"DROID-SLAM failed with {e!r}: it wants args.{wanted}, which the "
                          f"runner does not set; pass --droid-arg {wanted}=VALUE "
                          "(VALUE in JSON)") from None
    finally:
        hooks.uninstall()
    print(f"DROID finished in {time.time() - t_start:.0f} s", flush=True)

    cap = hooks.result()
    meta = run_metadata(prep.metadata(), revision, args, a, len(track_rows), hooks.tstamp_fixes)
    # What --from-capture needs, through JSON (as it will read it back), so that both paths
    # write from the same values.
    runner = json.loads(json.dumps({
        "sequence": name, "size": [H, W], "out_k": list(prep.out_k),
        "all_rows": [a.start, last], "metadata": meta, "droid_dir": droid_dir,
    }, sort_keys=True, default=str))
    arrays = {"stamps": np.asarray(stamps, dtype=np.int64), "trajectory": to_numpy(traj)}
    dump = save_dump(capture_path(out), cap, runner, arrays)
    return export(a, seq, out, cap, stamps, runner, arrays["trajectory"], dump=dump,
                  remove_dump=not a.keep_capture)


def _args_attribute(e: AttributeError, args):
    """The attribute name when ``e`` is a lookup of a missing attribute of DROID's args (an
    ``argparse.Namespace``), ``None`` for any other ``AttributeError``."""
    if getattr(e, "obj", None) is args and getattr(e, "name", None):
        return e.name
    m = re.search(r"'Namespace' object has no attribute '([^']+)'", str(e))
    return m.group(1) if m else None


def save_dump(path: str, cap, runner, arrays):
    """Saves the raw capture; the path, or ``None`` when it could not be written (the export
    is still attempted)."""
    try:
        save_capture(path, cap, runner=runner, arrays=arrays)
    except OSError as e:
        print(f"warning: could not save the DROID capture to {path} ({e}); if the export is "
              "refused, DROID has to run again", file=sys.stderr, flush=True)
        return None
    print(f"saved the DROID capture to {path} (for --from-capture)", flush=True)
    return path


def run_from_capture(a) -> int:
    import numpy as np

    path = os.path.abspath(a.from_capture)
    dump = load_capture(path)
    runner = dump.runner
    for key in _RUNNER_KEYS:
        if key not in runner:
            raise CaptureFileError(f"capture dump {path}: field `__capture__`: runner entry "
                                   f"{key!r} missing (not written by run_euroc.py?)")
    if "stamps" not in dump.arrays:
        raise CaptureFileError(f"capture dump {path}: field `runner.stamps`: missing (not "
                               "written by run_euroc.py?)")
    seq, _, out = _sequence(a)
    rows = read_cam0_stamps(seq)
    stamps = [ns for ns, _ in rows]
    if not np.array_equal(np.asarray(stamps, dtype=np.int64), dump.arrays["stamps"]):
        raise RunnerError(
            f"{seq}: its cam0/data.csv ({len(stamps)} images) is not the image list of the run "
            f"in {path} (sequence {runner['sequence']}, {dump.arrays['stamps'].size} images); "
            "give the sequence folder that run used")
    print(f"{runner['sequence']}: rebuilding the export from {path} (DROID is not run)",
          flush=True)
    traj = dump.arrays.get("trajectory")
    return export(a, seq, out, dump.capture, stamps, runner, traj, dump=path,
                  remove_dump=False)


def retry_hint(a, seq: str, dump: str, err) -> str:
    """How to redo only the export from the dump, with this command line's output options."""
    script = sys.argv[0] if os.path.basename(sys.argv[0]) == "run_euroc.py" \
        else os.path.abspath(__file__)
    cmd = ["python", script, seq, "--from-capture", dump]
    if a.out:
        cmd += ["--out", a.out]
    for flag in ("npz", "no_upmask", "reference", "no_trajectory"):
        if getattr(a, flag):
            cmd.append("--" + flag.replace("_", "-"))
    fix = ""
    if "`upmask`" in str(err) and not a.no_upmask:
        cmd.append("--no-upmask")
        fix = " (here, e.g., by leaving out the bad upmask with --no-upmask)"
    return (f"The DROID run is kept in {dump}; after fixing the cause{fix}, redo only the "
            f"export, without DROID: {shlex.join(cmd)}")


def export(a, seq, out, cap, stamps, runner, traj, dump, remove_dump: bool) -> int:
    """Validates and writes every output; on a refusal, the error says how to retry from the
    dump. Removes the dump afterwards when ``remove_dump``."""
    try:
        write_outputs(a, out, cap, stamps, runner, traj)
    except (ExportError, StampError, OSError) as e:
        if dump is None:
            raise
        raise RunnerError(f"{e}. {retry_hint(a, seq, dump, e)}") from None
    if dump is not None:
        if remove_dump:
            try:
                os.remove(dump)
            except OSError as e:
                print(f"warning: could not remove {dump} ({e.strerror})", file=sys.stderr)
        elif not a.from_capture:
            print(f"kept {dump} (--keep-capture): --from-capture {dump} redoes the export")
    print(f"next: pvfusion reconstruct {seq} -o {os.path.join(seq, 'pvfusion')}")
    return 0


def write_outputs(a, out, cap, stamps, runner, traj) -> None:
    import numpy as np

    name = runner["sequence"]
    meta = runner["metadata"]
    out_k = [float(x) for x in runner["out_k"]]
    # K_out must be what DROID stored, ×8 (checked before anything is written).
    stored = 8.0 * np.asarray(cap.intrinsics, dtype=np.float64).reshape(-1, 4)[0]
    if not np.allclose(stored, out_k, rtol=1e-6, atol=0):
        raise ExportError(f"DROID's intrinsics x 8 = {stored.tolist()} differ from the "
                          f"preprocessing's K_out = {out_k}")
    # Built once for both files (the upmask alone is ~3 MB per keyframe).
    tensors, file_meta, rep = build_tensors(cap, stamps, sequence=name, metadata=meta,
                                            include_upmask=not a.no_upmask)
    save_safetensors(out, tensors, file_meta)
    print(f"wrote {out}: {rep['n']} keyframes, {rep['e']} edges, grid {rep['h']}x{rep['w']}",
          flush=True)
    if rep["upmask_missing"]:
        print(f"warning: no upmask for keyframes {rep['upmask_missing']} (zeros written)")
    if not rep["eta_check"]["ok"]:
        print("warning: the BA's eta is not 0.2 * damping + 1e-7 (max rel err "
              f"{rep['eta_check']['max_rel_err']:.3g}); this DROID scales damping differently")
    if a.npz:
        npz = os.path.splitext(out)[0] + ".npz"
        save_npz(npz, tensors, file_meta)
        print(f"wrote {npz}")
    del tensors
    if a.reference:
        ref = os.path.join(os.path.dirname(out), "droid_reference.npz")
        write_reference(ref, cap)
        print(f"wrote {ref}")
    if not a.no_trajectory:
        start, last = (int(x) for x in runner["all_rows"])
        if traj is None:
            print("warning: the capture dump has no trajectory; droid_trajectory.txt not "
                  "written")
        else:
            write_trajectory(os.path.join(os.path.dirname(out), "droid_trajectory.txt"),
                             [stamps[i] for i in range(start, last + 1)], np.asarray(traj))


def write_trajectory(path: str, stamps_ns, traj) -> None:
    """DROID's per-frame ``world_from_cam`` [tx, ty, tz, qx, qy, qz, qw] (what
    ``terminate()`` returns) as a TUM file, stamps in seconds with 9 decimals."""
    if len(traj) != len(stamps_ns):
        print(f"warning: DROID returned {len(traj)} poses for {len(stamps_ns)} images; "
              "trajectory not written")
        return
    with open(path, "w", encoding="utf-8") as f:
        f.write("# timestamp tx ty tz qx qy qz qw (world_from_cam, DROID scale)\n")
        for ns, p in zip(stamps_ns, traj):
            f.write(f"{ns // 10**9}.{ns % 10**9:09d} " + " ".join(f"{v:.9g}" for v in p) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(main())
