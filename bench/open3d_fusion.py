#!/usr/bin/env python3
"""Fuse the keyframes dumped by `cargo bench --bench fusion -- --dump DIR` with Open3D's
VoxelBlockGrid on CPU, time it, score its mesh against the analytic scene, and print the ratio
Open3D time / pvfusion time (pvfusion's numbers are read from DIR/pvfusion.json, written by the
same bench run on the same inputs).

    python bench/open3d_fusion.py DIR [--voxel 0.02] [--trunc-voxels 4] [--threads N]

Inputs (NumPy files in DIR): depth.npy [N, H, W] f32 (metres along the optical axis),
cam_from_world.npy [N, 4, 4] f64 (Open3D's "extrinsic"), intrinsics.npy [3, 3] f64.
Voxel size, truncation (4 voxels) and block resolution (8) match pvfusion's bench. Open3D's
integrate uses uniform per-pixel weights; pvfusion's bench uses 1/sigma_z weights by default
(run the Rust bench with `--weighting uniform` for the same weighting).
"""
import argparse
import json
import os
import resource
import sys
import time

import numpy as np
import open3d as o3d
import open3d.core as o3c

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


def cpu_seconds():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dir")
    ap.add_argument("--voxel", type=float, default=0.02)
    ap.add_argument("--trunc-voxels", type=float, default=4.0)
    ap.add_argument("--depth-max", type=float, default=100.0)
    ap.add_argument("--block-count", type=int, default=40000)
    ap.add_argument("--threads", type=int, default=0, help="0 = Open3D default")
    args = ap.parse_args()
    if args.threads > 0:
        os.environ["OMP_NUM_THREADS"] = str(args.threads)

    depth = np.load(os.path.join(args.dir, "depth.npy"))
    poses = np.load(os.path.join(args.dir, "cam_from_world.npy"))
    k = np.load(os.path.join(args.dir, "intrinsics.npy"))
    n, h, w = depth.shape
    dev = o3c.Device("CPU:0")
    intr = o3c.Tensor(k, o3c.float64)
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"),
        attr_dtypes=(o3c.float32, o3c.float32),
        attr_channels=((1), (1)),
        voxel_size=args.voxel,
        block_resolution=8,
        block_count=args.block_count,
        device=dev,
    )
    # Inputs are converted to Open3D tensors before the clock starts (as pvfusion's bench
    # hands slices to integrate).
    frames = []
    for i in range(n):
        d = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth[i]), o3c.float32, dev))
        e = o3c.Tensor(poses[i], o3c.float64)
        frames.append((d, e))
    times = []
    cpu0 = cpu_seconds()
    for d, e in frames:
        t = time.perf_counter()
        coords = vbg.compute_unique_block_coordinates(
            d, intr, e, depth_scale=1.0, depth_max=args.depth_max,
            trunc_voxel_multiplier=args.trunc_voxels)
        vbg.integrate(coords, d, intr, e, depth_scale=1.0, depth_max=args.depth_max,
                      trunc_voxel_multiplier=args.trunc_voxels)
        times.append((time.perf_counter() - t) * 1e3)
    cpu_ms = (cpu_seconds() - cpu0) * 1e3 / n
    times = np.array(times)
    t = time.perf_counter()
    c1 = cpu_seconds()
    mesh = vbg.extract_triangle_mesh(weight_threshold=0.0)
    mesh_ms = (time.perf_counter() - t) * 1e3
    mesh_cpu_ms = (cpu_seconds() - c1) * 1e3
    verts = mesh.vertex.positions.numpy()
    tris = mesh.triangle.indices.numpy()
    err = surface_distance(verts)
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    res = {
        "voxel": args.voxel,
        "blocks": int(vbg.hashmap().size()),
        "integrate_ms_median": float(np.median(times)),
        "integrate_ms_mean": float(times.mean()),
        "integrate_cpu_ms": cpu_ms,
        "mesh_ms": mesh_ms,
        "mesh_cpu_ms": mesh_cpu_ms,
        "triangles": int(tris.shape[0]),
        "vertices": int(verts.shape[0]),
        "err_mean_m": float(err.mean()),
        "err_max_m": float(err.max()),
        "peak_rss_mib": peak_mib,
    }
    print(f"Open3D {o3d.__version__}: {n} keyframes {w}x{h}, voxel {args.voxel} m, "
          f"trunc {args.trunc_voxels} voxels")
    print(json.dumps(res, indent=1))

    pv_path = os.path.join(args.dir, "pvfusion.json")
    if not os.path.exists(pv_path):
        print(f"(no {pv_path}: run the Rust bench with --dump {args.dir} for the ratios)")
        return 0
    pv = json.load(open(pv_path))
    runs = [r for r in pv["runs"] if abs(r["voxel"] - args.voxel) < 1e-9]
    if not runs:
        print(f"(pvfusion.json has no run at voxel {args.voxel})")
        return 0
    p = runs[0]
    print(f"pvfusion ({pv['weighting']} weights, {pv['threads']} threads) vs Open3D:")
    print("| quantity | pvfusion | Open3D | Open3D / pvfusion |")
    print("|---|---|---|---|")
    for key, label in [("integrate_ms_median", "integrate ms/kf (median wall)"),
                       ("integrate_ms_mean", "integrate ms/kf (mean wall)"),
                       ("integrate_cpu_ms", "integrate CPU ms/kf"),
                       ("mesh_ms", "mesh ms (wall)"),
                       ("mesh_cpu_ms", "mesh CPU ms")]:
        a, b = p[key], res[key]
        print(f"| {label} | {a:.1f} | {b:.1f} | {b / a:.2f} |")
    print(f"| triangles | {p['triangles']} | {res['triangles']} | |")
    print(f"| mean / max vertex error (mm) | {p['err_mean_m'] * 1e3:.2f} / "
          f"{p['err_max_m'] * 1e3:.2f} | {res['err_mean_m'] * 1e3:.2f} / "
          f"{res['err_max_m'] * 1e3:.2f} | |")
    fair = abs(p["err_mean_m"] - res["err_mean_m"]) < args.voxel
    print(f"mean vertex errors agree within a voxel: {fair}")
    return 0 if fair else 1


if __name__ == "__main__":
    sys.exit(main())
