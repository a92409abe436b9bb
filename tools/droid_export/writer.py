"""Writes a :class:`~droid_export.hooks.Capture` as ``frontend.safetensors`` (contract v1).

The contract is ``docs/formats.md`` ("The front-end export"). Everything the reader would
refuse is refused here first, before any file is written, with :class:`ExportError` naming
the tensor and the fault, so a DROID run never leaves a file that ``pvfusion`` rejects.

Tensors written (N keyframes, E edges, coarse grid h × w, H = 8h, W = 8w):

========== ======== ============== ==============================================
name       dtype    shape          from
========== ======== ============== ==============================================
poses      F32      [N, 7]         video.poses[:N] before the last BA call (T_cw)
disps      F32      [N, h, w]      video.disps[:N] before the last BA call
intrinsics F32      [4]            video.intrinsics[0] (coarse = full-res / 8)
image_size I64      [2]            [8h, 8w]
timestamps I64      [N]            cam0/data.csv ns of video.tstamp[:N]
ii, jj     I64      [E]            the ii, jj given to the last BA call
target     F32      [E, h, w, 2]   the target given to it, back from [E, 2, h, w]
weight     F16/F32  [E, h, w, 2]   the weight given to it (F16 when exact)
damping    F32      [N, h, w]      graph.damping[:N] (raw)
upmask     F16/F32  [N, 576, h, w] the update operator's upmask of the last step
========== ======== ============== ==============================================
"""

from __future__ import annotations

import json
import os
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from .hooks import UPMASK_CHANNELS, Capture
from .timestamps import StampError, stream_to_stamps

FORMAT = "pvfusion-frontend"
VERSION = "1"
EXPORTER = "pvfusion tools/droid_export 1"

#: DROID's global BA: eta = ETA_SCALE * damping + ETA_EPS (factor_graph.update_lowmem).
ETA_SCALE = 0.2
ETA_EPS = 1e-7

#: Reader tolerance on quaternion norms (contract).
QUAT_NORM_TOL = 1e-3


class ExportError(ValueError):
    """The capture cannot be written as a valid contract-v1 export."""


def _fail(tensor: str, msg: str):
    raise ExportError(f"export refused: `{tensor}`: {msg}")


def _finite(name: str, a: np.ndarray) -> None:
    bad = ~np.isfinite(a)
    if np.any(bad):
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        _fail(name, f"non-finite value {a[idx]} at index {list(idx)}")


def _finite_rows(name: str, a: np.ndarray) -> None:
    """:func:`_finite` one row (keyframe) at a time, so that checking a multi-gigabyte upmask
    needs a temporary of one keyframe's size, not of the whole array."""
    for k in range(a.shape[0]):
        row = a[k]
        if not np.isfinite(row).all():
            idx = (k,) + tuple(int(i) for i in np.argwhere(~np.isfinite(row))[0])
            _fail(name, f"non-finite value {a[idx]} at index {list(idx)}")


def _shape(name: str, a: np.ndarray, shape: Tuple) -> None:
    if a.ndim != len(shape) or any(s is not None and a.shape[i] != s
                                   for i, s in enumerate(shape)):
        want = ", ".join("?" if s is None else str(s) for s in shape)
        _fail(name, f"shape {list(a.shape)}, expected [{want}]")


def _meta_str(v: Any) -> str:
    return v if isinstance(v, str) else json.dumps(v, sort_keys=True)


def check_eta(capture: Capture) -> Tuple[bool, float]:
    """Whether the eta given to the BA equals ``0.2 · damping[unique(ii)] + 1e-7`` (DROID's
    global BA), i.e. whether the raw ``damping`` written reproduces the BA's damping.
    Returns (ok, max relative error)."""
    frames = np.unique(capture.ii)
    eta = np.asarray(capture.eta, dtype=np.float64)
    if eta.shape != (frames.size,) + capture.damping.shape[1:]:
        return False, float("inf")
    want = ETA_SCALE * capture.damping[frames].astype(np.float64) + ETA_EPS
    err = np.abs(eta - want) / np.maximum(np.abs(want), 1e-30)
    worst = float(err.max()) if err.size else 0.0
    return worst <= 1e-4, worst


def build_tensors(
    capture: Capture,
    stamps: Union[Sequence[int], Mapping[int, int]],
    *,
    sequence: Optional[str] = None,
    metadata: Optional[Mapping[str, Any]] = None,
    include_upmask: bool = True,
    weight_dtype: str = "auto",
) -> Tuple[Dict[str, np.ndarray], Dict[str, str], Dict[str, Any]]:
    """Validates ``capture`` against the contract and returns ``(tensors, metadata, report)``.

    ``stamps``: nanosecond timestamp of each stream index fed to ``Droid.track`` (see
    :func:`droid_export.timestamps.stream_to_stamps`). ``metadata``: extra string → string
    (or JSON-able) entries, e.g. ``preprocessing``. ``weight_dtype``: ``"auto"`` (F16 when
    that is exact, as DROID's fp16 network output is), ``"f16"`` or ``"f32"``.
    """
    if capture.stereo:
        _fail("ii", "DROID ran in stereo mode (self-edges i→i); contract v1 is monocular")
    if capture.sensor_depth:
        _fail("disps", "DROID was given sensor depth (video.disps_sens is not all zero); its "
                       "BA then uses a depth prior that contract v1 does not carry")

    poses = np.asarray(capture.poses)
    disps = np.asarray(capture.disps)
    _shape("poses", poses, (None, 7))
    n = poses.shape[0]
    if n < 2:
        _fail("poses", f"{n} keyframe(s); a bundle adjustment needs at least 2")
    _shape("disps", disps, (n, None, None))
    h, w = disps.shape[1:]
    if h < 1 or w < 1:
        _fail("disps", f"empty coarse grid {h} x {w}")
    H, W = 8 * h, 8 * w
    if capture.image_size is not None and tuple(capture.image_size) != (H, W):
        _fail("image_size", f"video is {capture.image_size[0]} x {capture.image_size[1]} but "
                            f"the coarse grid {h} x {w} implies {H} x {W} (not a multiple of 8?)")

    intr = np.asarray(capture.intrinsics, dtype=np.float64)
    if intr.ndim == 1:
        intr = intr[None]
    _shape("intrinsics", intr, (None, 4))
    if intr.shape[0] not in (1, n):
        _fail("intrinsics", f"{intr.shape[0]} rows for {n} keyframes")
    if not np.allclose(intr, intr[:1], rtol=1e-6, atol=0.0):
        k = int(np.nonzero(~np.all(np.isclose(intr, intr[:1], rtol=1e-6, atol=0.0), 1))[0][0])
        _fail("intrinsics", f"keyframe {k} has {intr[k].tolist()} but keyframe 0 has "
                            f"{intr[0].tolist()}; contract v1 has one camera")
    _finite("intrinsics", intr)
    if not (intr[0, 0] > 0 and intr[0, 1] > 0):
        _fail("intrinsics", f"non-positive focal length {intr[0, :2].tolist()}")

    ii = np.asarray(capture.ii).astype(np.int64).reshape(-1)
    jj = np.asarray(capture.jj).astype(np.int64).reshape(-1)
    e = ii.size
    if e == 0:
        _fail("ii", "no edges")
    if jj.size != e:
        _fail("jj", f"{jj.size} entries, `ii` has {e}")
    for name, a in (("ii", ii), ("jj", jj)):
        bad = np.nonzero((a < 0) | (a >= n))[0]
        if bad.size:
            _fail(name, f"edge {int(bad[0])}: keyframe {int(a[bad[0]])} outside 0..{n}")
    selfe = np.nonzero(ii == jj)[0]
    if selfe.size:
        _fail("ii", f"edge {int(selfe[0])} is a self-edge {int(ii[selfe[0]])} -> "
                    f"{int(jj[selfe[0]])} (stereo edges are not part of contract v1)")

    target = np.asarray(capture.target, dtype=np.float32)
    weight = np.asarray(capture.weight)
    _shape("target", target, (e, h, w, 2))
    _shape("weight", weight, (e, h, w, 2))
    damping = np.asarray(capture.damping, dtype=np.float32)
    _shape("damping", damping, (n, h, w))

    for name, a in (("poses", poses), ("disps", disps), ("target", target),
                    ("weight", weight), ("damping", damping)):
        _finite(name, np.asarray(a))
    bad = np.argwhere(disps <= 0)
    if bad.size:
        k, v, u = (int(x) for x in bad[0])
        _fail("disps", f"keyframe {k}, pixel (v={v}, u={u}): non-positive inverse depth "
                       f"{disps[k, v, u]}")
    wf = weight.astype(np.float32, copy=False)
    bad = np.argwhere((wf < 0) | (wf > 1))
    if bad.size:
        idx = tuple(int(x) for x in bad[0])
        _fail("weight", f"value {wf[idx]} at {list(idx)} outside [0, 1]")
    qn = np.linalg.norm(poses[:, 3:7].astype(np.float64), axis=1)
    bad = np.nonzero(np.abs(qn - 1.0) > QUAT_NORM_TOL)[0]
    if bad.size:
        _fail("poses", f"keyframe {int(bad[0])}: quaternion norm {qn[bad[0]]:.6g} is not 1")

    try:
        timestamps = stream_to_stamps(capture.tstamp, stamps)
    except StampError as err:
        raise ExportError(f"export refused: `timestamps`: {err}") from None
    if timestamps.size != n:
        _fail("timestamps", f"{timestamps.size} entries for {n} keyframes")

    if weight_dtype == "auto":
        w16 = wf.astype(np.float16)
        weight_out = w16 if np.array_equal(w16.astype(np.float32), wf) else wf
    elif weight_dtype == "f16":
        weight_out = wf.astype(np.float16)
    elif weight_dtype == "f32":
        weight_out = wf
    else:
        raise ValueError(f"weight_dtype must be auto, f16 or f32, not {weight_dtype!r}")

    tensors: Dict[str, np.ndarray] = {
        "poses": np.ascontiguousarray(poses, dtype=np.float32),
        "disps": np.ascontiguousarray(disps, dtype=np.float32),
        "intrinsics": np.ascontiguousarray(intr[0], dtype=np.float32),
        "image_size": np.array([H, W], dtype=np.int64),
        "timestamps": timestamps,
        "ii": np.ascontiguousarray(ii),
        "jj": np.ascontiguousarray(jj),
        "target": np.ascontiguousarray(target),
        "weight": np.ascontiguousarray(weight_out),
        "damping": np.ascontiguousarray(damping),
    }

    report: Dict[str, Any] = {"n": n, "e": e, "h": h, "w": w, "image_size": [H, W]}
    missing: list = []
    if include_upmask:
        bad_keys = sorted(k for k in capture.upmask if not 0 <= k < n)
        if bad_keys:
            _fail("upmask", f"mask for keyframe {bad_keys[0]} outside 0..{n}")
        for k, m in sorted(capture.upmask.items()):
            if tuple(m.shape) != (UPMASK_CHANNELS, h, w):
                _fail("upmask", f"keyframe {k}: shape {list(m.shape)}, expected "
                                f"[{UPMASK_CHANNELS}, {h}, {w}]")
        upmask, missing = capture.upmask_array()  # a view of the hooks' store, not a copy
        _finite_rows("upmask", upmask)
        tensors["upmask"] = np.ascontiguousarray(upmask)
    report["upmask_missing"] = missing

    eta_ok, eta_err = check_eta(capture)
    report["eta_check"] = {"ok": eta_ok, "max_rel_err": eta_err}
    unused = sorted(set(range(n)) - set(ii.tolist()) - set(jj.tolist()))
    report["unused_keyframes"] = unused

    meta: Dict[str, str] = {"format": FORMAT, "version": VERSION, "source": "droid-slam",
                            "exporter": EXPORTER}
    if sequence:
        meta["sequence"] = sequence
    ba = dict(capture.ba_params)
    ba.update({"steps": capture.steps, "captured_step": capture.step,
               "backend_call": capture.backend_call,
               "eta": f"{ETA_SCALE} * damping + {ETA_EPS}",
               "eta_check": "ok" if eta_ok else f"mismatch (max rel err {eta_err:.3g})"})
    meta["droid_ba"] = _meta_str(ba)
    if missing:
        meta["upmask_missing"] = _meta_str(missing)
    for k, v in (metadata or {}).items():
        if k in ("format", "version"):
            continue
        meta[str(k)] = _meta_str(v)
    return tensors, meta, report


def _atomic_target(path: str) -> str:
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    return os.path.join(d, f".{os.path.basename(path)}.tmp-{os.getpid()}")


def _canonical_header(path: str) -> None:
    """Rewrites, in place, the JSON header of the safetensors file at ``path`` with the
    metadata entries in sorted order.

    The safetensors library keeps the metadata in a hash map whose iteration order changes
    from process to process, so the same tensors and metadata would give files that differ in
    the order of the header's metadata entries. Sorting them makes an export byte-for-byte
    reproducible (e.g. ``--from-capture`` against a direct run). The tensor entries keep their
    order. The new header has the same length (padding with spaces, which the format allows,
    if it is shorter) so no data moves; if it would be longer the file is left as it is."""
    with open(path, "r+b") as f:
        raw = f.read(8)
        if len(raw) != 8:
            return
        n = int.from_bytes(raw, "little")
        header = f.read(n)
        if len(header) != n:
            return
        try:
            obj = json.loads(header.decode("utf-8"))
        except (UnicodeDecodeError, ValueError):
            return
        if not isinstance(obj, dict) or not isinstance(obj.get("__metadata__"), dict):
            return
        out = {"__metadata__": dict(sorted(obj["__metadata__"].items()))}
        out.update((k, v) for k, v in obj.items() if k != "__metadata__")
        new = json.dumps(out, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
        if len(new) > n or new == header:
            return
        f.seek(8)
        f.write(new + b" " * (n - len(new)))


def save_safetensors(path: str, tensors: Mapping[str, np.ndarray],
                     metadata: Mapping[str, str]) -> None:
    """``safetensors.numpy.save_file`` through a temporary file and a rename, so a reader
    never sees a half-written export; the metadata entries of the header are in sorted order,
    so the same tensors and metadata always give the same bytes."""
    from safetensors.numpy import save_file

    tmp = _atomic_target(path)
    try:
        save_file({k: np.ascontiguousarray(v) for k, v in tensors.items()}, tmp,
                  metadata=dict(metadata))
        _canonical_header(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def save_npz(path: str, tensors: Mapping[str, np.ndarray], metadata: Mapping[str, str],
             compressed: bool = False) -> None:
    """The same tensors as a NumPy archive, metadata as a 0-d string entry ``__metadata__``
    holding a JSON object (``docs/formats.md``)."""
    tmp = _atomic_target(path)
    try:
        with open(tmp, "wb") as f:
            fn = np.savez_compressed if compressed else np.savez
            fn(f, __metadata__=np.array(json.dumps(dict(metadata), sort_keys=True)),
               **{k: np.ascontiguousarray(v) for k, v in tensors.items()})
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_frontend(path: str, capture: Capture, stamps, **kwargs) -> Dict[str, Any]:
    """Validates and writes ``capture`` as a contract-v1 safetensors file at ``path``.
    Keyword arguments as :func:`build_tensors`. Returns the report (N, E, grid, keyframes
    without upmask, keyframes no edge touches, eta check)."""
    tensors, meta, report = build_tensors(capture, stamps, **kwargs)
    save_safetensors(path, tensors, meta)
    report["path"] = path
    return report


def write_npz(path: str, capture: Capture, stamps, compressed: bool = False,
              **kwargs) -> Dict[str, Any]:
    """As :func:`write_frontend`, as a ``.npz`` archive."""
    tensors, meta, report = build_tensors(capture, stamps, **kwargs)
    save_npz(path, tensors, meta, compressed=compressed)
    report["path"] = path
    return report


def write_reference(path: str, capture: Capture) -> None:
    """A side file (not part of the contract) with DROID's own results around the captured BA
    call, for validating an offline BA and the convex upsampling against DROID's:

    * ``poses_before``/``disps_before``: the BA's starting point (= the export's ``poses``,
      ``disps``);
    * ``poses_after``/``disps_after``: after DROID's 2 Gauss-Newton iterations of that call
      (compare an offline BA of the export with these);
    * ``disps_up_before`` (only when DROID ran with ``--upsample``): DROID's ``video.disps_up``,
      i.e. DROID's convex upsampling of ``disps_before`` with the export's ``upmask`` (DROID
      upsamples inside the step, before the BA call). Compare pvfusion's upsampling of the
      export's ``disps``/``upmask`` with zero padding (``--padding zero``) with it, not an
      upsampling of ``disps_after``."""
    arrays = {"poses_before": capture.poses, "disps_before": capture.disps}
    if capture.poses_after is not None:
        arrays["poses_after"] = capture.poses_after
    if capture.disps_after is not None:
        arrays["disps_after"] = capture.disps_after
    if capture.disps_up is not None:
        arrays["disps_up_before"] = capture.disps_up
    meta = {"droid_ba": _meta_str(capture.ba_params)}
    save_npz(path, {k: np.asarray(v) for k, v in arrays.items()}, meta, compressed=True)
