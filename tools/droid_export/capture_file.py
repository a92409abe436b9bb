"""A raw dump of a :class:`~droid_export.hooks.Capture`, so that a DROID run outlives a refused
export.

``run_euroc.py`` writes the dump (``droid_capture.npz`` next to the export) right after DROID
finishes and before the capture is validated, so a refusal (a non-finite upmask logit, a stamp
problem, a fork's different behaviour, …) costs a retry of the write, not the GPU run:
``run_euroc.py SEQUENCE --from-capture droid_capture.npz`` rebuilds the export from it without
DROID, torch or a GPU.

The file is a plain NumPy ``.npz`` archive (written with ``numpy.savez`` to a temporary name in
the same folder, then renamed); reading it never needs ``allow_pickle``:

* ``__capture__``: a 0-d string, JSON ``{"format": "pvfusion-droid-capture", "version": 1,
  "fields": {...}, "runner": {...}}``; ``fields`` holds the capture's non-array fields
  (``ba_params``, ``image_size``, ``sensor_depth``, ``stereo``, ``steps``, ``step``,
  ``backend_call``), ``runner`` whatever the caller passed (the runner: the sequence, the
  size, the export metadata, …);
* one entry per array field, named as the field (``poses``, ``disps``, ``intrinsics``,
  ``tstamp``, ``ii``, ``jj``, ``target``, ``weight``, ``damping``, ``eta`` and, when
  captured, ``poses_after``, ``disps_after``, ``disps_up``), values exactly as captured;
* ``upmask`` ``[R, 576, h, w]`` and ``upmask_keys`` ``[M]``: the keyframes whose mask is row
  ``k`` of ``upmask`` (other rows are unused); a mask of another shape is its own entry
  ``upmask.<k>``;
* ``runner.<name>``: extra arrays of the caller (the runner's trajectory and stamps).

:func:`load_capture` checks every entry it reads and refuses anything else with
:class:`CaptureFileError`, one line naming the file and the field.
"""

from __future__ import annotations

import dataclasses
import json
import os
import zipfile
from typing import Any, Dict, Mapping, Optional

import numpy as np

from .hooks import Capture, UpmaskStore
from .writer import _atomic_target

FORMAT = "pvfusion-droid-capture"
VERSION = 1
HEADER = "__capture__"

#: Array fields: name -> (allowed dtype kinds, allowed ndims or None for any, optional).
ARRAY_FIELDS: Dict[str, tuple] = {
    "poses": ("f", (2,), False),
    "disps": ("f", (3,), False),
    "intrinsics": ("f", (1, 2), False),
    "tstamp": ("fiu", (1,), False),
    "ii": ("iu", (1,), False),
    "jj": ("iu", (1,), False),
    "target": ("f", (4,), False),
    "weight": ("f", (4,), False),
    "damping": ("f", (3,), False),
    "eta": ("f", None, False),
    "poses_after": ("f", (2,), True),
    "disps_after": ("f", (3,), True),
    "disps_up": ("f", (3,), True),
}
#: Fields kept in the JSON header.
JSON_FIELDS = ("ba_params", "image_size", "sensor_depth", "stereo", "steps", "step",
               "backend_call")
#: The field stored as ``upmask`` / ``upmask_keys`` / ``upmask.<k>``.
UPMASK_FIELD = "upmask"

_KIND_NAMES = {"f": "floating-point", "i": "integer", "u": "integer"}


class CaptureFileError(ValueError):
    """A file that is not a readable capture dump; the message names the file and the field."""


def _covered() -> set:
    return set(ARRAY_FIELDS) | set(JSON_FIELDS) | {UPMASK_FIELD}


def _check_coverage() -> None:
    fields = {f.name for f in dataclasses.fields(Capture)}
    if fields != _covered():
        raise RuntimeError(f"capture_file does not know the Capture fields "
                           f"{sorted(fields ^ _covered())}")


def _json_value(v):
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, (list, tuple)):
        return [_json_value(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _json_value(x) for k, x in v.items()}
    return v


def _upmask_entries(upmask: Mapping[int, np.ndarray]) -> Dict[str, np.ndarray]:
    if not isinstance(upmask, UpmaskStore):
        store = UpmaskStore(rows=max(upmask, default=-1) + 1)
        for k, m in upmask.items():
            store[k] = m
        upmask = store
    out: Dict[str, np.ndarray] = {}
    if upmask.dense is not None:
        out["upmask"] = upmask.dense
        out["upmask_keys"] = np.asarray(upmask.present, dtype=np.int64)
    for k, m in upmask.extra.items():
        out[f"upmask.{k}"] = np.asarray(m)
    return out


def save_capture(path: str, capture: Capture, runner: Optional[Mapping[str, Any]] = None,
                 arrays: Optional[Mapping[str, np.ndarray]] = None) -> None:
    """Writes every field of ``capture`` (plus ``runner``, JSON-able, and ``arrays``, stored as
    ``runner.<name>``) to ``path`` atomically: a temporary file in the same folder, then
    ``os.replace``. No entry needs pickling."""
    _check_coverage()
    fields = {name: _json_value(getattr(capture, name)) for name in JSON_FIELDS}
    header = {"format": FORMAT, "version": VERSION, "fields": fields,
              "runner": _json_value(dict(runner or {}))}
    entries: Dict[str, np.ndarray] = {
        HEADER: np.array(json.dumps(header, sort_keys=True, default=str))}
    for name in ARRAY_FIELDS:
        v = getattr(capture, name)
        if v is not None:
            entries[name] = np.asarray(v)
    entries.update(_upmask_entries(capture.upmask))
    for k, v in (arrays or {}).items():
        entries[f"runner.{k}"] = np.asarray(v)
    for k, v in entries.items():
        if v.dtype.hasobject:
            raise TypeError(f"capture dump entry {k!r} has dtype {v.dtype}, which needs pickling")
    tmp = _atomic_target(path)
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **entries)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


@dataclasses.dataclass
class CaptureDump:
    """What :func:`load_capture` returns."""

    capture: Capture
    runner: Dict[str, Any]
    arrays: Dict[str, np.ndarray]
    path: str


def _fail(path: str, field: str, msg: str):
    raise CaptureFileError(f"capture dump {path}: field `{field}`: {msg}")


def _read(z, path: str, name: str) -> np.ndarray:
    try:
        a = z[name]
    except ValueError as e:
        if "pickle" in str(e):  # an object array: numpy refuses it without allow_pickle
            _fail(path, name, "an object array (pickled Python objects), not a plain numeric "
                              "array")
        _fail(path, name, f"unreadable, the file is damaged (ValueError: {e})")
    except (zipfile.BadZipFile, OSError, EOFError, KeyError) as e:
        _fail(path, name, f"unreadable, the file is damaged ({type(e).__name__}: {e})")
    if a.dtype.hasobject:
        _fail(path, name, f"dtype {a.dtype} is not a plain numeric type")
    return a


def _array(z, path: str, name: str, kinds: str, ndims, optional: bool):
    if name not in z.files:
        if optional:
            return None
        _fail(path, name, "missing")
    a = _read(z, path, name)
    if a.dtype.kind not in kinds:
        want = " or ".join(sorted({_KIND_NAMES[k] for k in kinds}))
        _fail(path, name, f"dtype {a.dtype}, expected {want}")
    if ndims is not None and a.ndim not in ndims:
        _fail(path, name, f"shape {list(a.shape)}: {a.ndim} dimension(s), expected "
                          f"{' or '.join(str(d) for d in ndims)}")
    return a


def _int_field(path: str, name: str, v, optional: bool = False):
    if v is None and optional:
        return None
    if isinstance(v, bool) or not isinstance(v, int):
        _fail(path, name, f"{v!r} is not an integer")
    return v


def _fields(path: str, fields) -> Dict[str, Any]:
    if not isinstance(fields, dict):
        _fail(path, HEADER, "`fields` is not a JSON object")
    for name in JSON_FIELDS:
        if name not in fields:
            _fail(path, name, "missing from the header")
    out: Dict[str, Any] = {}
    if not isinstance(fields["ba_params"], dict):
        _fail(path, "ba_params", f"{fields['ba_params']!r} is not a JSON object")
    out["ba_params"] = dict(fields["ba_params"])
    size = fields["image_size"]
    if size is not None:
        if not (isinstance(size, list) and len(size) == 2
                and all(isinstance(x, int) and not isinstance(x, bool) for x in size)):
            _fail(path, "image_size", f"{size!r} is not [H, W] (two integers) or null")
        size = tuple(size)
    out["image_size"] = size
    for name in ("sensor_depth", "stereo"):
        if not isinstance(fields[name], bool):
            _fail(path, name, f"{fields[name]!r} is not true or false")
        out[name] = fields[name]
    out["steps"] = _int_field(path, "steps", fields["steps"], optional=True)
    out["step"] = _int_field(path, "step", fields["step"])
    out["backend_call"] = _int_field(path, "backend_call", fields["backend_call"])
    return out


def _upmask(z, path: str) -> UpmaskStore:
    files = set(z.files)
    store = UpmaskStore()
    if "upmask" in files:
        dense = _array(z, path, "upmask", "f", (4,), False)
        if "upmask_keys" not in files:
            _fail(path, "upmask_keys", "missing (it says which rows of `upmask` hold a mask)")
        keys = _array(z, path, "upmask_keys", "iu", (1,), False)
        bad = keys[(keys < 0) | (keys >= dense.shape[0])]
        if bad.size:
            _fail(path, "upmask_keys", f"keyframe {int(bad[0])} is not a row of `upmask` "
                                       f"(0..{dense.shape[0]})")
        present = [int(k) for k in keys]
        # rows without a mask must read as zeros, as in the store the hooks wrote
        unused = np.setdiff1d(np.arange(dense.shape[0]), keys)
        if unused.size:
            dense[unused] = 0
        store = UpmaskStore(dense=dense, present=present)
    elif "upmask_keys" in files:
        _fail(path, "upmask", "missing (but `upmask_keys` is there)")
    for name in sorted(files):
        if name.startswith("upmask."):
            try:
                k = int(name.split(".", 1)[1])
            except ValueError:
                _fail(path, name, "not `upmask.<keyframe>`")
            store[k] = _array(z, path, name, "f", None, False)
    return store


def load_capture(path: str) -> CaptureDump:
    """Reads a dump written by :func:`save_capture`; fails with :class:`CaptureFileError`
    (naming the file and the field) on a foreign, damaged or incomplete file."""
    try:
        z = np.load(path, allow_pickle=False)
    except OSError as e:
        raise CaptureFileError(f"capture dump {path}: cannot read it ({e.strerror or e})") \
            from None
    except zipfile.BadZipFile as e:
        raise CaptureFileError(f"capture dump {path}: field `{HEADER}`: not a readable .npz "
                               f"archive, the file is truncated or damaged ({e})") from None
    except EOFError:
        raise CaptureFileError(f"capture dump {path}: field `{HEADER}`: the file is empty") \
            from None
    except ValueError:  # numpy's "pickled data" refusal: neither .npz nor .npy
        raise CaptureFileError(f"capture dump {path}: field `{HEADER}`: not a NumPy .npz "
                               "archive (a file of another kind)") from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise CaptureFileError(f"capture dump {path}: field `{HEADER}`: a single .npy array, "
                               "not an .npz capture dump")
    with z:
        if HEADER not in z.files:
            _fail(path, HEADER, "missing: not a capture dump written by run_euroc.py (a "
                                "frontend.npz export or another archive?)")
        head = _read(z, path, HEADER)
        if head.shape != () or head.dtype.kind != "U":
            _fail(path, HEADER, f"dtype {head.dtype} shape {list(head.shape)}, expected a 0-d "
                                "string")
        try:
            header = json.loads(str(head[()]))
        except ValueError as e:
            _fail(path, HEADER, f"not JSON ({e})")
        if not isinstance(header, dict) or header.get("format") != FORMAT:
            fmt = header.get("format") if isinstance(header, dict) else None
            _fail(path, HEADER, f"format {fmt!r}, expected {FORMAT!r}")
        if header.get("version") != VERSION:
            _fail(path, HEADER, f"version {header.get('version')!r}, this exporter reads "
                                f"version {VERSION}")
        values: Dict[str, Any] = _fields(path, header.get("fields"))
        for name, (kinds, ndims, optional) in ARRAY_FIELDS.items():
            values[name] = _array(z, path, name, kinds, ndims, optional)
        values[UPMASK_FIELD] = _upmask(z, path)
        runner = header.get("runner") or {}
        if not isinstance(runner, dict):
            _fail(path, HEADER, "`runner` is not a JSON object")
        arrays = {name.split(".", 1)[1]: _read(z, path, name)
                  for name in z.files if name.startswith("runner.")}
    _check_coverage()
    return CaptureDump(Capture(**values), runner, arrays, path)
