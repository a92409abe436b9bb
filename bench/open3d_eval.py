#!/usr/bin/env python3
"""Cloud-to-cloud distances with Open3D on the clouds dumped by
`cargo bench --bench eval -- --dump DIR`, timed, checked against pvfusion's distances; prints
one JSON object.

    python bench/open3d_eval.py DIR

Inputs (NumPy files in DIR): gt.npy and est.npy [N, 3] f64 (metres), acc.npy (pvfusion's
est -> GT nearest distances) and comp.npy (GT -> est). Open3D:
`o3d.geometry.PointCloud.compute_point_cloud_distance`, which builds a KD-tree on the target and
queries every source point (what pvfusion's accuracy and completeness do, both directions). The
clouds are converted to Open3D point clouds before the clock starts.
"""
import argparse
import json
import os
import sys
import time

import numpy as np

from proc_stats import cpu_seconds, peak_rss_mib, rss_mib


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dir")
    args = ap.parse_args()
    import open3d as o3d

    gt = np.load(os.path.join(args.dir, "gt.npy"))
    est = np.load(os.path.join(args.dir, "est.npy"))
    pv_acc = np.load(os.path.join(args.dir, "acc.npy"))
    pv_comp = np.load(os.path.join(args.dir, "comp.npy"))
    pgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(gt))
    pest = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(est))
    rss_before = rss_mib()
    c0 = cpu_seconds()
    t0 = time.perf_counter()
    acc = np.asarray(pest.compute_point_cloud_distance(pgt))
    t1 = time.perf_counter()
    comp = np.asarray(pgt.compute_point_cloud_distance(pest))
    t2 = time.perf_counter()
    cpu = cpu_seconds() - c0
    res = {
        "tool": f"Open3D {o3d.__version__}",
        "threads": os.environ.get("OMP_NUM_THREADS", "Open3D default"),
        "gt_points": int(len(gt)),
        "est_points": int(len(est)),
        "acc_s": t1 - t0,
        "comp_s": t2 - t1,
        "total_s": t2 - t0,
        "total_cpu_s": cpu,
        "acc_mean_m": float(acc.mean()),
        "comp_mean_m": float(comp.mean()),
        "max_abs_diff_acc_m": float(np.abs(acc - pv_acc).max()),
        "max_abs_diff_comp_m": float(np.abs(comp - pv_comp).max()),
        "rss_before_mib": rss_before,
        "peak_rss_mib": peak_rss_mib(),
    }
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
