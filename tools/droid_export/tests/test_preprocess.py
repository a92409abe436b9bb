"""The runner's preprocessing: the one-map undistort + resize that pvfusion reproduces."""

from __future__ import annotations

import os

import numpy as np
import pytest

from droid_export.preprocess import (CalibError, Preprocessing, RawCamera, distort,
                                     output_intrinsics, remap, undistort_map)

from . import euroc_fixture as ef

EUROC = RawCamera((458.654, 457.296, 367.215, 248.375),
                  (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05), (752, 480))


def test_sensor_yaml(tmp_path):
    ef.write_sequence(str(tmp_path), 1)
    cam = RawCamera.from_sensor_yaml(str(tmp_path / "mav0" / "cam0" / "sensor.yaml"))
    assert cam.intrinsics == ef.RAW_K and cam.distortion == ef.RAW_D
    assert cam.resolution == (ef.RAW_W, ef.RAW_H)
    bad = tmp_path / "bad.yaml"
    bad.write_text("intrinsics: [1, 2, 3]\n")
    with pytest.raises(CalibError, match="bad.yaml: `intrinsics`: 3 numbers, expected 4"):
        RawCamera.from_sensor_yaml(str(bad))
    bad.write_text("intrinsics: [1, 2, 3, 4]\nresolution: [8, 8]\n")
    with pytest.raises(CalibError, match="distortion_coefficients"):
        RawCamera.from_sensor_yaml(str(bad))
    bad.write_text("distortion_model: equidistant\n")
    with pytest.raises(CalibError, match="equidistant"):
        RawCamera.from_sensor_yaml(str(bad))


def test_output_intrinsics_are_exact_in_droids_float32():
    for size in [(320, 512), (384, 512), (480, 752)]:
        k = output_intrinsics(EUROC, size)
        coarse = (k / 8.0).astype(np.float32)
        # DROID stores intrinsics / 8 in float32; pvfusion multiplies by 8: exact round trip
        np.testing.assert_array_equal(8.0 * coarse.astype(np.float64), k)
        sx, sy = size[1] / 752, size[0] / 480
        want = np.array([458.654 * sx, 457.296 * sy, 367.215 * sx, 248.375 * sy])
        np.testing.assert_allclose(k, want, rtol=1e-6)
    with pytest.raises(ValueError, match="multiples of 8"):
        output_intrinsics(EUROC, (321, 512))


def _undistort(cam, xd, yd, iters=100):
    """Independent inverse of the distortion: fixed-point iteration."""
    k1, k2, p1, p2 = cam.distortion
    x, y = xd.copy(), yd.copy()
    for _ in range(iters):
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        x, y = (xd - dx) / radial, (yd - dy) / radial
    return x, y


def test_map_inverts_back_to_the_output_pixel():
    size = (320, 512)
    k = output_intrinsics(EUROC, size)
    u, v = undistort_map(EUROC, size, k)
    ok = np.isfinite(u)
    assert ok.mean() > 0.99  # barrel distortion: the pinhole image lies inside the raw one
    fu, fv, cu, cv = EUROC.intrinsics
    xn, yn = _undistort(EUROC, (u[ok] - cu) / fu, (v[ok] - cv) / fv)
    ys, xs = np.nonzero(ok)
    np.testing.assert_allclose(k[0] * xn + k[2], xs, atol=1e-6)
    np.testing.assert_allclose(k[1] * yn + k[3], ys, atol=1e-6)
    # the principal point goes to the raw principal point (distortion is zero there)
    cam0 = RawCamera(EUROC.intrinsics, (0.0, 0.0, 0.0, 0.0), EUROC.resolution)
    xd, yd = distort(cam0, np.array([0.3]), np.array([-0.2]))
    assert (xd[0], yd[0]) == (0.3, -0.2)


def test_sources_outside_the_raw_image_are_black():
    cam = RawCamera((40.0, 40.0, 31.5, 19.5), (0.0, 0.0, 0.0, 0.0), (64, 40))
    # a wider field of view than the raw image: the borders fall outside
    k = np.array([20.0, 20.0, 31.5, 19.5])
    u, v = undistort_map(cam, (40, 64), k)
    img = np.full((40, 64), 200, dtype=np.uint8)
    out = remap(img, (u, v))
    assert out[0, 0] == 0 and out[20, 32] == 200
    np.testing.assert_array_equal(out == 0, ~np.isfinite(u))


def test_identity_map_reproduces_the_image():
    cam = RawCamera(ef.RAW_K, (0.0, 0.0, 0.0, 0.0), (ef.RAW_W, ef.RAW_H))
    u, v = undistort_map(cam, (ef.RAW_H, ef.RAW_W), cam.intrinsics)
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, size=(ef.RAW_H, ef.RAW_W), dtype=np.uint8)
    np.testing.assert_array_equal(remap(img, (u, v)), img)


def test_bilinear_is_exact_on_a_linear_image():
    cam = EUROC
    size = (48, 80)
    k = output_intrinsics(cam, size)
    u, v = undistort_map(cam, size, k)
    vv, uu = np.mgrid[0:480, 0:752]
    img = (0.2 * uu + 0.15 * vv + 3).astype(np.float64)  # values in [3, 226]: exact grid
    out = remap(np.floor(img + 0.5).astype(np.uint8), (u, v))
    ok = np.isfinite(u) & (u < 751) & (v < 479)
    # rounding of the integer image introduces at most one level, interpolation none
    assert np.max(np.abs(out[ok].astype(float) - (0.2 * u[ok] + 0.15 * v[ok] + 3))) <= 1.0
    # RGB channels are sampled alike
    rgb = remap(np.stack([img.astype(np.uint8)] * 3, -1), (u, v))
    assert rgb.shape == size + (3,)
    np.testing.assert_array_equal(rgb[..., 0], rgb[..., 2])


def test_preprocessing_metadata_names_the_geometry():
    p = Preprocessing.for_size(EUROC, (384, 512))
    m = p.metadata()
    assert m["out_size_hw"] == [384, 512]
    assert m["out_intrinsics"] == list(p.out_k)
    assert m["raw_distortion_radtan"] == list(EUROC.distortion)
    assert m["crop"] is None and m["rectification"] is None
    u, v = p.map()
    assert u.shape == (384, 512)


def test_runner_cli_parses_without_droid():
    # The runner's argument handling needs neither torch nor DROID.
    import droid_export.run_euroc as r

    a = r.build_parser().parse_args(["seq", "--droid", "d", "--weights", "w.pth",
                                     "--size", "384x512", "--droid-arg", "foo=3"])
    assert a.size == (384, 512) and a.stride == 2 and a.droid_arg == [("foo", 3)]
    assert a.keyframe_thresh == 3.0 and a.backend_thresh == 24.0
    with pytest.raises(SystemExit):
        r.build_parser().parse_args(["seq", "--droid", "d", "--weights", "w", "--size",
                                     "300x512"])
    assert os.path.basename(r.__file__) == "run_euroc.py"
