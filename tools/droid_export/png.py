"""A small decoder for 8-bit grayscale PNG files (EuRoC's cam0 images), used by the runner
when OpenCV is not installed. Non-interlaced, bit depth 8, colour type 0 (gray); all five
row filters. Anything else is refused with a message naming the file."""

from __future__ import annotations

import struct
import zlib

import numpy as np


class PngError(ValueError):
    """A PNG file this decoder cannot read."""


def _paeth(a: int, b: int, c: int) -> int:
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    if pa <= pb and pa <= pc:
        return a
    return b if pb <= pc else c


def decode_gray(data: bytes, path: str = "<png>") -> np.ndarray:
    """``[h, w]`` uint8 pixels of an 8-bit grayscale PNG."""
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise PngError(f"{path}: not a PNG file")
    pos, ihdr, idat = 8, None, []
    while pos + 8 <= len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        tag = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + length]
        if len(body) != length:
            raise PngError(f"{path}: truncated {tag!r} chunk")
        pos += 12 + length
        if tag == b"IHDR":
            ihdr = struct.unpack(">IIBBBBB", body)
        elif tag == b"IDAT":
            idat.append(body)
        elif tag == b"IEND":
            break
    if ihdr is None:
        raise PngError(f"{path}: no IHDR chunk")
    w, h, depth, ctype, _, _, interlace = ihdr
    if depth != 8 or ctype != 0 or interlace != 0:
        raise PngError(f"{path}: only 8-bit grayscale non-interlaced PNG is supported without "
                       f"OpenCV (bit depth {depth}, colour type {ctype}, interlace {interlace})")
    try:
        raw = zlib.decompress(b"".join(idat))
    except zlib.error as e:
        raise PngError(f"{path}: bad image data ({e})") from None
    if len(raw) != h * (w + 1):
        raise PngError(f"{path}: {len(raw)} bytes of image data for {w} x {h}")
    out = np.zeros((h, w), dtype=np.uint8)
    prev = np.zeros(w, dtype=np.int64)
    for r in range(h):
        f = raw[r * (w + 1)]
        line = np.frombuffer(raw, dtype=np.uint8, count=w, offset=r * (w + 1) + 1).astype(np.int64)
        if f == 0:
            cur = line
        elif f == 1:
            cur = np.cumsum(line) % 256  # left neighbour, with bpp = 1
        elif f == 2:
            cur = (line + prev) % 256
        elif f in (3, 4):
            cur = np.zeros(w, dtype=np.int64)
            left = 0
            for x in range(w):
                up = int(prev[x])
                if f == 3:
                    pred = (left + up) // 2
                else:
                    pred = _paeth(left, up, int(prev[x - 1]) if x > 0 else 0)
                left = (int(line[x]) + pred) % 256
                cur[x] = left
        else:
            raise PngError(f"{path}: row {r}: unknown filter type {f}")
        out[r] = cur
        prev = cur
    return out


def read_gray(path: str) -> np.ndarray:
    with open(path, "rb") as fh:
        return decode_gray(fh.read(), path)
