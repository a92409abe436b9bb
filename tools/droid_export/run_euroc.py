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

Needs a CUDA GPU, torch, DROID-SLAM's compiled extensions (lietorch, droid_backends),
OpenCV (for reading PNGs; DROID needs it anyway), numpy and safetensors.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

_HERE = os.path.dirname(os.path.abspath(__file__))
if __package__ in (None, ""):
    sys.path.insert(0, os.path.dirname(_HERE))

from droid_export.hooks import DroidHooks, DroidVersionError  # noqa: E402
from droid_export.png import PngError  # noqa: E402
from droid_export.preprocess import CalibError, Preprocessing, RawCamera, remap  # noqa: E402
from droid_export.timestamps import StampError, read_cam0_stamps  # noqa: E402
from droid_export.writer import (ExportError, write_frontend, write_npz,  # noqa: E402
                                 write_reference)

#: DROID's EuRoC settings (evaluation_scripts/test_euroc.py of 2025), the runner's defaults.
EUROC_DEFAULTS = {
    "buffer": 512, "beta": 0.3, "filter_thresh": 2.4, "warmup": 15, "keyframe_thresh": 3.0,
    "frontend_thresh": 17.5, "frontend_window": 20, "frontend_radius": 2, "frontend_nms": 1,
    "backend_thresh": 24.0, "backend_radius": 2, "backend_nms": 2,
}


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
    p.add_argument("--droid", required=True, help="DROID-SLAM checkout (holding droid_slam/)")
    p.add_argument("--weights", required=True, help="DROID's weights file (droid.pth)")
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
                   help="also write droid_reference.npz (DROID's state after the captured BA)")
    p.add_argument("--no-trajectory", action="store_true",
                   help="do not write droid_trajectory.txt (all frames, from DROID's filler)")
    p.add_argument("--upsample", action="store_true",
                   help="DROID's --upsample (not needed for the export; costs GPU memory)")
    p.add_argument("--vis", action="store_true", help="DROID's viewer (off by default)")
    for k, v in EUROC_DEFAULTS.items():
        p.add_argument("--" + k.replace("_", "-"), dest=k, type=type(v), default=v,
                       help=f"DROID's {k}")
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
            PngError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def run(a) -> int:
    seq = os.path.abspath(a.sequence)
    name = os.path.basename(os.path.normpath(seq))
    if name == "mav0":
        name = os.path.basename(os.path.dirname(seq))
    mav0 = seq if os.path.basename(seq) == "mav0" else os.path.join(seq, "mav0")
    out = a.out or os.path.join(seq, "frontend.safetensors")
    if a.stride < 1 or a.start < 0:
        raise RunnerError("--stride must be >= 1 and --start >= 0")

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
    try:
        droid = Droid(args)
        for n, (i, img, k) in enumerate(stream(track_rows)):
            droid.track(i, img, intrinsics=k)
            if n % 100 == 0:
                print(f"tracked {n + 1}/{len(track_rows)} images, "
                      f"{int(droid.video.counter.value)} keyframes", flush=True)
        # The filler interpolates every image between the first and last tracked one.
        all_rows = list(range(a.start, last + 1))
        traj = droid.terminate(stream(all_rows))
    except AttributeError as e:
        raise RunnerError(f"DROID-SLAM failed with {e!r}; if it wants another attribute "
                          "of its args, pass --droid-arg NAME=VALUE") from None
    finally:
        hooks.uninstall()
    print(f"DROID finished in {time.time() - t_start:.0f} s", flush=True)

    cap = hooks.result()
    meta = {
        "preprocessing": prep.metadata(),
        "droid_revision": droid_revision(droid_dir),
        "droid_args": {k: getattr(args, k) for k in sorted(EUROC_DEFAULTS)},
        "stream": {"index": "row of mav0/cam0/data.csv", "start": a.start,
                   "stride": a.stride, "tracked": len(track_rows)},
        "tstamp_fixes": hooks.tstamp_fixes,
    }
    # K_out must be what DROID stored, ×8 (checked before anything is written).
    stored = 8.0 * np.asarray(cap.intrinsics, dtype=np.float64)[0]
    if not np.allclose(stored, prep.out_k, rtol=1e-6, atol=0):
        raise ExportError(f"DROID's intrinsics x 8 = {stored.tolist()} differ from the "
                          f"preprocessing's K_out = {list(prep.out_k)}")
    rep = write_frontend(out, cap, stamps, sequence=name, metadata=meta,
                         include_upmask=not a.no_upmask)
    print(f"wrote {out}: {rep['n']} keyframes, {rep['e']} edges, grid {rep['h']}x{rep['w']}",
          flush=True)
    if rep["upmask_missing"]:
        print(f"warning: no upmask for keyframes {rep['upmask_missing']} (zeros written)")
    if not rep["eta_check"]["ok"]:
        print("warning: the BA's eta is not 0.2 * damping + 1e-7 (max rel err "
              f"{rep['eta_check']['max_rel_err']:.3g}); this DROID scales damping differently")
    if a.npz:
        npz = os.path.splitext(out)[0] + ".npz"
        write_npz(npz, cap, stamps, sequence=name, metadata=meta,
                  include_upmask=not a.no_upmask)
        print(f"wrote {npz}")
    if a.reference:
        ref = os.path.join(os.path.dirname(out), "droid_reference.npz")
        write_reference(ref, cap)
        print(f"wrote {ref}")
    if not a.no_trajectory:
        write_trajectory(os.path.join(os.path.dirname(out), "droid_trajectory.txt"),
                         [stamps[i] for i in all_rows], np.asarray(traj))
    print(f"next: pvfusion reconstruct {seq} -o {os.path.join(seq, 'pvfusion')}")
    return 0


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
