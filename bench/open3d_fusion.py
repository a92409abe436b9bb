#!/usr/bin/env python3
"""Fuse the keyframes dumped by `cargo bench --bench fusion -- --dump DIR` with Open3D on CPU,
time integration and meshing, score the mesh against the analytic scene, print one JSON object.

    python bench/open3d_fusion.py DIR --mode MODE [--voxel 0.02] [--trunc-voxels 4]

Inputs (NumPy files in DIR): depth.npy [N, H, W] f32 (metres along the optical axis),
depth_sigma.npy [N, H, W] f32 (sigma_z, metres), cam_from_world.npy [N, 4, 4] f64 (Open3D's
"extrinsic"), intrinsics.npy [3, 3] f64. Voxel size, truncation (4 voxels, tau = 4 s) and block
resolution (8) are pvfusion's. Modes:

* `vbg-weighted`: `o3d.t.geometry.VoxelBlockGrid` with per-pixel weights w = 1/sigma_z (the
  paper's weighting, pvfusion's default). Open3D's `integrate` has no per-pixel weights, so the
  update is written here with Open3D tensor operations: activate the blocks that
  `compute_unique_block_coordinates` finds, take the voxel coordinates of those blocks, project
  them, read depth and weight at the nearest pixel and update the `tsdf` / `weight` attributes
  as the running weighted mean (the same equations as pvfusion's `tsdf` module, with the SDF
  stored divided by tau as Open3D does).
* `vbg-weighted-np`: the same grid and the same update, the arithmetic done by NumPy on
  zero-copy views of Open3D's voxel coordinates and attribute tensors (Open3D's tensor
  element-wise operations, gathers and masked selections cost 10-200 ms each on 0.7 M voxels
  here, NumPy's 1-15 ms; this is the fastest per-pixel-weighted path available from Python).
* `vbg`: the same grid with Open3D's own `integrate` (uniform weights).
* `scalable`: the legacy `o3d.pipelines.integration.ScalableTSDFVolume` (uniform weights),
  volume unit resolution 8, depth sampling stride 2 (pvfusion's allocation stride).

Timed per keyframe: block allocation + integration; then `extract_triangle_mesh` (everything
observed). Inputs are converted to Open3D images/tensors before the clock starts, as pvfusion's
bench hands slices to `integrate`. The printed JSON has the same keys as pvfusion.json's runs,
plus the peak RSS and the RSS after loading the inputs.
"""
import argparse
import json
import os
import sys
import time

import numpy as np

from proc_stats import cpu_seconds, peak_rss_mib, rss_mib

# Scene of benches/fusion.rs: box |x|, |z| <= 3, |y| <= 1.5 (m) and a sphere.
HALF = np.array([3.0, 1.5, 3.0])
SPHERE_C = np.array([1.2, 0.8, 1.5])
SPHERE_R = 0.5


def surface_distance(p):
    """Unsigned distance (m) of points [M, 3] to the scene surface (same as the Rust bench)."""
    p = np.asarray(p, dtype=np.float64)
    wall = np.abs(HALF[None, :] - np.abs(p)).min(axis=1)
    sph = np.abs(np.linalg.norm(p - SPHERE_C[None, :], axis=1) - SPHERE_R)
    return np.minimum(wall, sph)


class WeightedVbg:
    """VoxelBlockGrid fused with per-pixel weights through Open3D tensor operations."""

    def __init__(self, o3d, o3c, voxel, trunc, block_count, depth_max, dev):
        self.o3d, self.o3c = o3d, o3c
        self.voxel, self.trunc, self.depth_max, self.dev = voxel, trunc, depth_max, dev
        self.vbg = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight"),
            attr_dtypes=(o3c.float32, o3c.float32),
            attr_channels=((1), (1)),
            voxel_size=voxel,
            block_resolution=8,
            block_count=block_count,
            device=dev,
        )

    def active_voxels(self, depth_img, intr, extr):
        """Activate the blocks the frame touches; their voxels' world coordinates and flat
        attribute indices (Open3D tensors)."""
        vbg = self.vbg
        coords = vbg.compute_unique_block_coordinates(
            depth_img, intr, extr, depth_scale=1.0, depth_max=self.depth_max,
            trunc_voxel_multiplier=self.trunc / self.voxel)
        hm = vbg.hashmap()
        hm.activate(coords)
        buf, found = hm.find(coords)
        buf = buf[found].to(self.o3c.int32)
        return vbg.voxel_coordinates_and_flattened_indices(buf)

    def integrate(self, depth_img, depth_flat, weight_flat, intr, extr, rot, trans, k, w, h):
        o3c = self.o3c
        vbg = self.vbg
        xyz_w, vidx = self.active_voxels(depth_img, intr, extr)
        vidx = vidx.reshape((-1,))
        # Camera coordinates p_c = R p_w + t, then pixel (u, v) = round(K p_c / z).
        xyz_c = xyz_w @ rot.T() + trans
        z = xyz_c[:, 2]
        u = (xyz_c[:, 0] * k[0] / z + k[2] + 0.5).floor()
        v = (xyz_c[:, 1] * k[1] / z + k[3] + 0.5).floor()
        ok = (z > 0) & (u >= 0) & (v >= 0) & (u < w) & (v < h)
        pix = (v[ok] * w + u[ok]).to(o3c.int64)
        vidx = vidx[ok]
        zc = z[ok]
        zm = depth_flat[pix]
        wm = weight_flat[pix]
        sdf = zm - zc
        keep = (zm > 0) & (sdf >= -self.trunc)
        vidx = vidx[keep]
        sdf = (sdf[keep].clip(-self.trunc, self.trunc)) / self.trunc
        wm = wm[keep]
        tsdf = vbg.attribute("tsdf").reshape((-1,))
        weight = vbg.attribute("weight").reshape((-1,))
        w_old = weight[vidx]
        w_new = w_old + wm
        tsdf[vidx] = (tsdf[vidx] * w_old + sdf * wm) / w_new
        weight[vidx] = w_new
        return vbg

    def integrate_np(self, depth_img, depth_np, weight_np, intr, extr, rot, trans, k, w, h):
        """The same update, the per-voxel arithmetic in NumPy on zero-copy views."""
        vbg = self.vbg
        xyz_w, vidx = self.active_voxels(depth_img, intr, extr)
        xyz_w = xyz_w.numpy()
        vidx = vidx.numpy().reshape(-1)
        xyz_c = xyz_w @ rot.T + trans
        z = xyz_c[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.floor(xyz_c[:, 0] * np.float32(k[0]) / z + np.float32(k[2] + 0.5))
            v = np.floor(xyz_c[:, 1] * np.float32(k[1]) / z + np.float32(k[3] + 0.5))
            ok = (z > 0) & (u >= 0) & (v >= 0) & (u < w) & (v < h)
        pix = v[ok].astype(np.int64) * w + u[ok].astype(np.int64)
        vidx = vidx[ok]
        zm = depth_np[pix]
        sdf = zm - z[ok]
        keep = (zm > 0) & (sdf >= -self.trunc)
        vidx = vidx[keep]
        sdf = np.minimum(sdf[keep], self.trunc) / np.float32(self.trunc)
        wm = weight_np[pix][keep]
        tsdf = vbg.attribute("tsdf").numpy().reshape(-1)
        weight = vbg.attribute("weight").numpy().reshape(-1)
        w_old = weight[vidx]
        w_new = w_old + wm
        tsdf[vidx] = (tsdf[vidx] * w_old + sdf * wm) / w_new
        weight[vidx] = w_new
        return vbg


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dir")
    ap.add_argument("--mode", choices=["vbg-weighted", "vbg-weighted-np", "vbg", "scalable"],
                    required=True)
    ap.add_argument("--voxel", type=float, default=0.02)
    ap.add_argument("--trunc-voxels", type=float, default=4.0)
    ap.add_argument("--depth-max", type=float, default=100.0)
    ap.add_argument("--block-count", type=int, default=40000)
    args = ap.parse_args()
    import open3d as o3d
    import open3d.core as o3c

    depth = np.load(os.path.join(args.dir, "depth.npy"))
    sigma = np.load(os.path.join(args.dir, "depth_sigma.npy"))
    poses = np.load(os.path.join(args.dir, "cam_from_world.npy"))
    kmat = np.load(os.path.join(args.dir, "intrinsics.npy"))
    n, h, w = depth.shape
    fx, fy, cx, cy = kmat[0, 0], kmat[1, 1], kmat[0, 2], kmat[1, 2]
    voxel = args.voxel
    trunc = args.trunc_voxels * voxel
    dev = o3c.Device("CPU:0")
    intr = o3c.Tensor(kmat, o3c.float64)

    # Inputs converted before the clock starts.
    frames = []
    for i in range(n):
        d = np.ascontiguousarray(depth[i])
        if args.mode == "scalable":
            color = o3d.geometry.Image(np.zeros((h, w, 3), np.uint8))
            rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
                color, o3d.geometry.Image(d), depth_scale=1.0, depth_trunc=args.depth_max,
                convert_rgb_to_intensity=False)
            frames.append((rgbd, poses[i]))
        else:
            img = o3d.t.geometry.Image(o3c.Tensor(d, o3c.float32, dev))
            e = o3c.Tensor(poses[i], o3c.float64)
            if args.mode.startswith("vbg-weighted"):
                # Per-pixel weight w = 1/sigma_z; invalid pixels get depth 0.
                valid = (d > 0) & np.isfinite(sigma[i]) & (sigma[i] > 0)
                wmap = np.where(valid, 1.0 / np.where(valid, sigma[i], 1.0), 0.0)
                wmap = wmap.astype(np.float32).reshape(-1)
                dz = np.where(valid, d, 0.0).astype(np.float32).reshape(-1)
                rot = poses[i][:3, :3].astype(np.float32)
                trans = poses[i][:3, 3].astype(np.float32)
                if args.mode == "vbg-weighted":
                    frames.append((img, e, o3c.Tensor(dz), o3c.Tensor(wmap), o3c.Tensor(rot),
                                   o3c.Tensor(trans)))
                else:
                    frames.append((img, e, dz, wmap, rot, trans))
            else:
                frames.append((img, e))

    if args.mode == "scalable":
        vol = o3d.pipelines.integration.ScalableTSDFVolume(
            voxel_length=voxel, sdf_trunc=trunc,
            color_type=o3d.pipelines.integration.TSDFVolumeColorType.NoColor,
            volume_unit_resolution=8, depth_sampling_stride=2)
        pinhole = o3d.camera.PinholeCameraIntrinsic(w, h, fx, fy, cx, cy)
    elif args.mode.startswith("vbg-weighted"):
        wv = WeightedVbg(o3d, o3c, voxel, trunc, args.block_count, args.depth_max, dev)
    else:
        vbg = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight"),
            attr_dtypes=(o3c.float32, o3c.float32),
            attr_channels=((1), (1)),
            voxel_size=voxel,
            block_resolution=8,
            block_count=args.block_count,
            device=dev,
        )
    rss_before = rss_mib()

    times = []
    cpu0 = cpu_seconds()
    kk = (fx, fy, cx, cy)
    for fr in frames:
        t = time.perf_counter()
        if args.mode == "scalable":
            vol.integrate(fr[0], pinhole, fr[1])
        elif args.mode == "vbg-weighted":
            wv.integrate(fr[0], fr[2], fr[3], intr, fr[1], fr[4], fr[5], kk, w, h)
        elif args.mode == "vbg-weighted-np":
            wv.integrate_np(fr[0], fr[2], fr[3], intr, fr[1], fr[4], fr[5], kk, w, h)
        else:
            coords = vbg.compute_unique_block_coordinates(
                fr[0], intr, fr[1], depth_scale=1.0, depth_max=args.depth_max,
                trunc_voxel_multiplier=args.trunc_voxels)
            vbg.integrate(coords, fr[0], intr, fr[1], depth_scale=1.0, depth_max=args.depth_max,
                          trunc_voxel_multiplier=args.trunc_voxels)
        times.append((time.perf_counter() - t) * 1e3)
    cpu_ms = (cpu_seconds() - cpu0) * 1e3 / n
    times = np.array(times)

    t = time.perf_counter()
    c1 = cpu_seconds()
    if args.mode == "scalable":
        mesh = vol.extract_triangle_mesh()
        mesh_ms = (time.perf_counter() - t) * 1e3
        verts = np.asarray(mesh.vertices)
        ntri = len(mesh.triangles)
        blocks = None
    else:
        g = wv.vbg if args.mode.startswith("vbg-weighted") else vbg
        mesh = g.extract_triangle_mesh(weight_threshold=0.0)
        mesh_ms = (time.perf_counter() - t) * 1e3
        verts = mesh.vertex.positions.numpy()
        ntri = int(mesh.triangle.indices.shape[0]) if "indices" in mesh.triangle else 0
        blocks = int(g.hashmap().size())
    mesh_cpu_ms = (cpu_seconds() - c1) * 1e3
    err = surface_distance(verts) if len(verts) else np.array([np.inf])
    threads = os.environ.get("OMP_NUM_THREADS", "Open3D default")
    res = {
        "tool": f"Open3D {o3d.__version__}",
        "mode": args.mode,
        "threads": threads,
        "frames": n,
        "voxel": voxel,
        "blocks": blocks,
        "integrate_ms_median": float(np.median(times)),
        "integrate_ms_mean": float(times.mean()),
        "integrate_cpu_ms": cpu_ms,
        "mesh_ms": mesh_ms,
        "mesh_cpu_ms": mesh_cpu_ms,
        "triangles": ntri,
        "vertices": int(len(verts)),
        "err_mean_m": float(err.mean()),
        "err_max_m": float(err.max()),
        "rss_before_mib": rss_before,
        "peak_rss_mib": peak_rss_mib(),
    }
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
