"""A minimal EuRoC-style sequence folder written by the tests (no Pillow: PNGs are encoded
with zlib and struct)."""

from __future__ import annotations

import os
import struct
import zlib

import numpy as np

# A small raw camera: 64 × 40 pixels, mild radial-tangential distortion.
RAW_W, RAW_H = 64, 40
RAW_K = (40.0, 39.5, 31.7, 19.6)
RAW_D = (-0.12, 0.02, 0.0004, -0.0002)

# EuRoC-like nanosecond stamps: 20 Hz from a Unix-epoch start.
T0_NS = 1403636579763555584
DT_NS = 50_000_000


def _paeth(a, b, c):
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    if pa <= pb and pa <= pc:
        return a
    return b if pb <= pc else c


def _filter_row(row, prev, f):
    """PNG row filter ``f`` (0 none, 1 sub, 2 up, 3 average, 4 Paeth), one byte per pixel."""
    out = bytearray()
    for x, v in enumerate(row):
        left = row[x - 1] if x > 0 else 0
        up = prev[x]
        ul = prev[x - 1] if x > 0 else 0
        pred = [0, left, up, (left + up) // 2, _paeth(left, up, ul)][f]
        out.append((v - pred) % 256)
    return bytes([f]) + bytes(out)


def png_gray(img: np.ndarray, filter_type: int = 0) -> bytes:
    """An 8-bit grayscale PNG of ``img`` ([h, w] uint8), every row with ``filter_type``."""
    img = np.ascontiguousarray(img, dtype=np.uint8)
    h, w = img.shape

    def chunk(tag: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + tag + data
                + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))

    rows = [[int(v) for v in img[r]] for r in range(h)]
    raw = b"".join(_filter_row(rows[r], rows[r - 1] if r else [0] * w, filter_type)
                   for r in range(h))
    return (b"\x89PNG\r\n\x1a\n"
            + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 9))
            + chunk(b"IEND", b""))


SENSOR_YAML = """%YAML:1.0
# General sensor definitions.
sensor_type: camera
comment: test camera

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [0.0, -1.0, 0.0, -0.02,
         1.0, 0.0, 0.0, -0.06,
         0.0, 0.0, 1.0, 0.01,
         0.0, 0.0, 0.0, 1.0]

# Camera specific definitions.
rate_hz: 20
resolution: [{w}, {h}]
camera_model: pinhole
intrinsics: [{k[0]}, {k[1]}, {k[2]}, {k[3]}] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [{d[0]}, {d[1]}, {d[2]}, {d[3]}]
"""


def write_sequence(root: str, n_images: int) -> list:
    """Writes ``root/mav0/cam0/{data.csv, sensor.yaml, data/<ns>.png}`` with ``n_images``
    images (CRLF lines, as the real files have) and returns their stamps."""
    cam = os.path.join(root, "mav0", "cam0")
    os.makedirs(os.path.join(cam, "data"), exist_ok=True)
    stamps = [T0_NS + i * DT_NS for i in range(n_images)]
    ys, xs = np.mgrid[0:RAW_H, 0:RAW_W]
    lines = ["#timestamp [ns],filename"]
    for i, ns in enumerate(stamps):
        img = ((xs * 4 + ys * 2 + 9 * i) % 256).astype(np.uint8)
        with open(os.path.join(cam, "data", f"{ns}.png"), "wb") as f:
            f.write(png_gray(img))
        lines.append(f"{ns},{ns}.png")
    with open(os.path.join(cam, "data.csv"), "w", newline="") as f:
        f.write("\r\n".join(lines) + "\r\n")
    with open(os.path.join(cam, "sensor.yaml"), "w") as f:
        f.write(SENSOR_YAML.format(w=RAW_W, h=RAW_H, k=RAW_K, d=RAW_D))
    return stamps
