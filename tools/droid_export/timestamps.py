"""From DROID's stream index to the EuRoC nanosecond timestamp of the image.

``video.tstamp`` holds whatever the caller passed to ``Droid.track(t, ...)``. The runner
passes ``t`` = the 0-based row of the image in ``mav0/cam0/data.csv`` (with a stride, the row
of the full list, not of the strided one), so keyframe ``k``'s image is
``rows[int(video.tstamp[k])]``.
"""

from __future__ import annotations

import os
from typing import List, Mapping, Sequence, Tuple, Union

import numpy as np


class StampError(ValueError):
    """A bad ``cam0/data.csv`` or a stream index that names no image."""


def parse_cam0_csv(text: str, path: str = "cam0/data.csv") -> List[Tuple[int, str]]:
    """Rows ``(timestamp ns, filename)`` of a EuRoC ``data.csv`` (CRLF or LF, ``#`` header,
    spaces around fields), checked strictly increasing."""
    rows: List[Tuple[int, str]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.strip().rstrip("\r")
        if not line or line.startswith("#"):
            continue
        fields = [f.strip() for f in line.split(",")]
        if len(fields) != 2:
            raise StampError(f"{path}:{lineno}: expected 2 fields 'timestamp,filename', "
                             f"got {len(fields)}")
        try:
            ns = int(fields[0])
        except ValueError:
            raise StampError(f"{path}:{lineno}: timestamp {fields[0]!r} is not an integer") \
                from None
        if ns < 0 or ns >= 2 ** 63:
            raise StampError(f"{path}:{lineno}: timestamp {ns} outside the int64 range")
        if rows and ns <= rows[-1][0]:
            raise StampError(f"{path}:{lineno}: timestamp {ns} not after {rows[-1][0]}")
        rows.append((ns, fields[1]))
    if not rows:
        raise StampError(f"{path}: no images listed")
    return rows


def read_cam0_stamps(sequence: str) -> List[Tuple[int, str]]:
    """``(ns, absolute image path)`` of every cam0 image of a EuRoC sequence folder (the
    folder holding ``mav0/``, or ``mav0/`` itself), in ``data.csv`` order."""
    mav0 = sequence if os.path.basename(os.path.normpath(sequence)) == "mav0" \
        else os.path.join(sequence, "mav0")
    csv = os.path.join(mav0, "cam0", "data.csv")
    try:
        with open(csv, "r", encoding="utf-8", newline="") as f:
            text = f.read()
    except OSError as e:
        raise StampError(f"{csv}: cannot read the cam0 image list ({e.strerror})") from None
    data = os.path.join(mav0, "cam0", "data")
    return [(ns, os.path.join(data, name)) for ns, name in parse_cam0_csv(text, csv)]


def stream_to_stamps(tstamp, stamps: Union[Sequence[int], Mapping[int, int]]) -> np.ndarray:
    """Maps DROID's per-keyframe stream indices to nanosecond timestamps.

    ``tstamp``: ``video.tstamp[:N]`` (float, each an integer stream index).
    ``stamps``: the nanosecond timestamp of each stream index (a sequence indexed by the
    index, or a mapping). Returns int64 ``[N]``, checked strictly increasing (the contract's
    rule; DROID's keyframes are in stream order).
    """
    t = np.asarray(tstamp, dtype=np.float64).reshape(-1)
    out = np.empty(t.size, dtype=np.int64)
    for k, v in enumerate(t.tolist()):
        if not np.isfinite(v) or abs(v - round(v)) > 1e-3:
            raise StampError(f"keyframe {k}: video.tstamp = {v} is not an integer stream index "
                             "(was Droid.track given something other than the image's row?)")
        i = int(round(v))
        try:
            if isinstance(stamps, Mapping):
                ns = stamps[i]
            else:
                if i < 0:
                    raise IndexError
                ns = stamps[i]
        except (IndexError, KeyError):
            n = len(stamps)
            raise StampError(f"keyframe {k}: stream index {i} names no image "
                             f"({n} images were fed)") from None
        out[k] = int(ns)
    bad = np.nonzero(np.diff(out) <= 0)[0]
    if bad.size:
        k = int(bad[0]) + 1
        raise StampError(f"keyframe {k}: timestamp {out[k]} not after keyframe {k - 1}'s "
                         f"{out[k - 1]} (stream indices {t[k - 1]:g}, {t[k]:g})")
    return out
