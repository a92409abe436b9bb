"""The image preprocessing the runner applies before DROID, and that pvfusion reproduces.

pvfusion rebuilds the front end's image of a keyframe from the raw cam0 image with one map
(``docs/formats.md``, "The image remap"): for an output pixel (x, y) (column, row; pixel
centres at integers) the normalised pinhole coordinates n = K_out⁻¹ (x, y, 1) are distorted
with cam0's radial-tangential model and projected with cam0's raw intrinsics; the raw image
is sampled there bilinearly, black outside [0, W_raw − 1] × [0, H_raw − 1]. K_out is 8 × the
export's coarse intrinsics and the output size is the export's ``image_size``.

So the runner feeds DROID exactly that image: :func:`undistort_map` + :func:`remap` are the
same formula (undistortion and resize in one step, no separate resize), and
:func:`output_intrinsics` picks K_out so that DROID's ``intrinsics / 8`` in float32 times 8 is
K_out exactly. Raw distortion (radtan, [k1, k2, p1, p2]) on normalised coordinates (x, y),
r² = x² + y²:

    x_d = x (1 + k1 r² + k2 r⁴) + 2 p1 x y + p2 (r² + 2 x²)
    y_d = y (1 + k1 r² + k2 r⁴) + p1 (r² + 2 y²) + 2 p2 x y
"""

from __future__ import annotations

import dataclasses
import re
from typing import Dict, List, Sequence, Tuple

import numpy as np


class CalibError(ValueError):
    """A cam0 ``sensor.yaml`` that the runner cannot use."""


def _yaml_list(text: str, key: str, path: str) -> List[float]:
    m = re.search(r"^\s*" + re.escape(key) + r"\s*:\s*\[([^\]]*)\]", text, re.MULTILINE)
    if not m:
        raise CalibError(f"{path}: `{key}`: missing (expected `{key}: [numbers]`)")
    body = re.sub(r"#[^\n]*", "", m.group(1))
    try:
        return [float(x) for x in body.replace("\n", " ").split(",") if x.strip()]
    except ValueError:
        raise CalibError(f"{path}: `{key}`: not a list of numbers") from None


def _yaml_scalar(text: str, key: str) -> str:
    m = re.search(r"^\s*" + re.escape(key) + r"\s*:\s*([^#\n]*)", text, re.MULTILINE)
    return m.group(1).strip() if m else ""


@dataclasses.dataclass
class RawCamera:
    """cam0 of a EuRoC sequence: raw pinhole intrinsics [fu, fv, cu, cv] in raw pixels,
    radial-tangential [k1, k2, p1, p2], resolution (W, H)."""

    intrinsics: Tuple[float, float, float, float]
    distortion: Tuple[float, float, float, float]
    resolution: Tuple[int, int]

    @staticmethod
    def from_sensor_yaml(path: str) -> "RawCamera":
        try:
            with open(path, "r", encoding="utf-8") as f:
                text = f.read()
        except OSError as e:
            raise CalibError(f"{path}: cannot read cam0 calibration ({e.strerror})") from None
        model = _yaml_scalar(text, "distortion_model")
        if model and model not in ("radial-tangential", "radtan"):
            raise CalibError(f"{path}: `distortion_model`: {model!r}, only radial-tangential "
                             "is supported")
        k = _yaml_list(text, "intrinsics", path)
        if len(k) != 4 or not (k[0] > 0 and k[1] > 0):
            raise CalibError(f"{path}: `intrinsics`: {len(k)} numbers, expected 4 "
                             "[fu, fv, cu, cv] with positive focal lengths")
        d = _yaml_list(text, "distortion_coefficients", path)
        if len(d) != 4:
            raise CalibError(f"{path}: `distortion_coefficients`: {len(d)} numbers, expected 4")
        r = _yaml_list(text, "resolution", path)
        if len(r) != 2 or any(v <= 0 or v != int(v) for v in r):
            raise CalibError(f"{path}: `resolution`: expected [width, height] positive integers")
        return RawCamera(tuple(k), tuple(d), (int(r[0]), int(r[1])))


def distort(cam: RawCamera, x: np.ndarray, y: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Radial-tangential distortion of normalised coordinates (see the module docstring)."""
    k1, k2, p1, p2 = cam.distortion
    r2 = x * x + y * y
    radial = 1.0 + k1 * r2 + k2 * r2 * r2
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def output_intrinsics(cam: RawCamera, out_size: Sequence[int]) -> np.ndarray:
    """K_out = [fx, fy, cx, cy] of the output image ``out_size = (H, W)``: the raw
    intrinsics scaled by (W / W_raw, H / H_raw) (DROID's own EuRoC convention), then rounded
    so that K_out / 8 is exactly a float32 (DROID stores ``intrinsics / 8`` in float32 and
    pvfusion multiplies the stored value by 8)."""
    H, W = int(out_size[0]), int(out_size[1])
    if H <= 0 or W <= 0 or H % 8 or W % 8:
        raise ValueError(f"output size {H}x{W}: both sides must be positive multiples of 8")
    fu, fv, cu, cv = cam.intrinsics
    sx, sy = W / cam.resolution[0], H / cam.resolution[1]
    k = np.array([fu * sx, fv * sy, cu * sx, cv * sy], dtype=np.float64)
    return 8.0 * (k / 8.0).astype(np.float32).astype(np.float64)


def undistort_map(cam: RawCamera, out_size: Sequence[int],
                  out_k: Sequence[float]) -> Tuple[np.ndarray, np.ndarray]:
    """Raw pixel (u, v) sampled by every output pixel, ``[H, W]`` each, float64; NaN where
    the source lies outside [0, W_raw − 1] × [0, H_raw − 1]."""
    H, W = int(out_size[0]), int(out_size[1])
    fx, fy, cx, cy = (float(v) for v in out_k)
    ys, xs = np.meshgrid(np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64),
                         indexing="ij")
    xd, yd = distort(cam, (xs - cx) / fx, (ys - cy) / fy)
    fu, fv, cu, cv = cam.intrinsics
    u = fu * xd + cu
    v = fv * yd + cv
    inside = (u >= 0) & (u <= cam.resolution[0] - 1) & (v >= 0) & (v <= cam.resolution[1] - 1)
    u[~inside] = np.nan
    v[~inside] = np.nan
    return u, v


def remap(image: np.ndarray, map_uv: Tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Bilinear sample of a uint8 image (``[h, w]`` or ``[h, w, C]``) at the map's sources,
    rounded to nearest; 0 where the source is NaN or outside the image given."""
    u, v = map_uv
    img = np.asarray(image)
    squeeze = img.ndim == 2
    if squeeze:
        img = img[:, :, None]
    ih, iw = img.shape[:2]
    ok = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (v >= 0) & (u <= iw - 1) & (v <= ih - 1)
    uu = np.where(ok, u, 0.0)
    vv = np.where(ok, v, 0.0)
    u0 = np.floor(uu).astype(np.int64)
    v0 = np.floor(vv).astype(np.int64)
    fu = (uu - u0)[..., None]
    fv = (vv - v0)[..., None]
    u1 = np.minimum(u0 + 1, iw - 1)
    v1 = np.minimum(v0 + 1, ih - 1)
    f = img.astype(np.float64)
    top = f[v0, u0] * (1.0 - fu) + f[v0, u1] * fu
    bot = f[v1, u0] * (1.0 - fu) + f[v1, u1] * fu
    val = top * (1.0 - fv) + bot * fv
    out = np.clip(np.floor(val + 0.5), 0, 255).astype(np.uint8)
    out[~ok] = 0
    return out[:, :, 0] if squeeze else out


@dataclasses.dataclass
class Preprocessing:
    """What the runner did to each raw cam0 image before DROID, for the export's metadata."""

    cam: RawCamera
    out_size: Tuple[int, int]  # (H, W)
    out_k: Tuple[float, float, float, float]  # full-resolution pinhole [fx, fy, cx, cy]

    @staticmethod
    def for_size(cam: RawCamera, out_size: Sequence[int]) -> "Preprocessing":
        k = output_intrinsics(cam, out_size)
        return Preprocessing(cam, (int(out_size[0]), int(out_size[1])),
                             tuple(float(x) for x in k))

    def map(self):
        return undistort_map(self.cam, self.out_size, self.out_k)

    def metadata(self) -> Dict[str, object]:
        return {
            "method": "undistort+resize in one bilinear remap (pvfusion's image remap)",
            "camera": "cam0",
            "raw_size_wh": list(self.cam.resolution),
            "raw_intrinsics": list(self.cam.intrinsics),
            "raw_distortion_radtan": list(self.cam.distortion),
            "out_size_hw": list(self.out_size),
            "out_intrinsics": list(self.out_k),
            "rectification": None,
            "crop": None,
            "channels": "gray replicated to 3 (BGR order for DROID)",
        }
