#!/usr/bin/env python3
"""Why DROID's consistency filter can beat σ-weighted fusion on completeness: diagnostics.

Usage (NumPy, SciPy and safetensors needed):

    pvfusion demo --preset small --seed 1 --out /tmp/d
    pvfusion reconstruct /tmp/d/sequence --out /tmp/d/rec --save-depths -q
    python3 tools/shared_error_diagnostics.py /tmp/d

Prints
1. per ground-truth region (textured, textureless wall y = +2.5, ceiling, checker panels)
   the recall at τ = 5 cm of each demo mesh (baseline, DROID filter, weighted) and the
   accuracy of the mesh there: which regions the filter keeps that the weighted bound drops,
   and how good what it keeps is (the alignment is the true Sim(3), truth/sim3.json);
2. per surface label, the BA's inverse-depth error (log, common scale removed) and its
   calibration against the BA's σ_d: the std of the z-score (error / (σ_d/d)), ≈ 1 when σ
   is calibrated;
3. per label, the correlation between the BA's depth error of a pixel in keyframe i and
   the error of the pixel of keyframe j = i+1..i+3 that sees the same point (true
   geometry): near 0 when the errors are independent between keyframes, near 1 when they
   are shared (the case a multi-view consistency test cannot detect);
4. per region, the weighted mesh's vertex error by quartile of the vertex's `uncertainty`
   (its interpolated 1/W): whether the uncertainty ranks the error;
5. per region of the observed cloud (`sequence/truth/observed.ply`, the ground-truth points
   some keyframe saw), recall at 5 cm and completeness RMSE of each demo mesh (and of
   `DEMO/winf.ply` when present, e.g. `pvfusion remesh DEMO/weighted/volume.safetensors
   --max-uncertainty inf -o DEMO/winf.ply`), and where each mesh puts the textureless wall:
   the signed distance behind the wall (y = 2.5) of its front-facing vertices (normal
   towards the room) within the wall's extent.
"""
import json
import os
import sys

import numpy as np
from safetensors.numpy import load_file
from scipy.spatial import cKDTree


def ranks(x):
    r = np.empty(len(x))
    r[np.argsort(x, kind="stable")] = np.arange(len(x))
    return r


def read_ply_vertex_table(path):
    """The vertex element of a binary little-endian PLY as a NumPy structured array."""
    with open(path, "rb") as f:
        n = None
        props = []
        while True:
            line = f.readline().decode().strip()
            if line.startswith("element vertex"):
                n = int(line.split()[2])
                cur = "v"
            elif line.startswith("element"):
                cur = "other"
            elif line.startswith("property") and cur == "v":
                t, name = line.split()[1:3]
                props.append((name, {"float": "<f4", "uchar": "u1", "double": "<f8"}[t]))
            elif line == "end_header":
                break
        return np.frombuffer(f.read(n * np.dtype(props).itemsize), dtype=props, count=n)


def xyz(data):
    """The `x y z` columns of a vertex table as an N × 3 float array."""
    return np.stack([data["x"], data["y"], data["z"]], 1).astype(float)


def read_ply_vertices(path):
    return xyz(read_ply_vertex_table(path))


def true_alignment(demo):
    """gt_from_export of the synthetic sequence: rotation, scale, translation (truth/sim3.json)."""
    s = json.load(open(f"{demo}/sequence/truth/sim3.json"))["world_from_export"]
    return quat_to_r(s["rotation_xyzw"]), s["scale"], np.array(s["translation"])


def quat_to_r(q):
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def gt_regions(p):
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    reg = np.zeros(len(p), int)  # 0 textured
    reg[y > 2.49] = 1  # textureless wall (cabinet front is at y = 2.15)
    reg[z > 2.79] = 2  # ceiling
    pan1 = (x > 2.97) & (y >= 0) & (y <= 1.9) & (z >= 0.9) & (z <= 2.4)
    pan2 = (x < -2.97) & (y >= -0.5) & (y <= 1.0) & (z >= 0.6) & (z <= 2.0)
    reg[pan1 | pan2] = 3
    return reg


NAMES = ["textured", "textureless wall", "ceiling", "checker panels"]
LABELS = ["textured", "textureless", "repeating"]


def mesh_recall(demo):
    seq = f"{demo}/sequence"
    r, sc, t = true_alignment(demo)
    gt = read_ply_vertices(f"{seq}/mav0/pointcloud0/data.ply")
    reg = gt_regions(gt)
    print("1. per ground-truth region: recall at 5 cm (fraction of the region's GT points "
          "within 5 cm of a mesh vertex) / accuracy RMSE (m) of the mesh vertices whose "
          "nearest GT point is in the region, distances over 0.5 m dropped / vertices")
    print(f"{'mesh':14s}" + "".join(f"{n:>26s}" for n in NAMES))
    gtree = cKDTree(gt)
    for m in ["baseline", "droid-filter", "weighted"]:
        v = read_ply_vertices(f"{demo}/{m}/mesh.ply")
        vw = sc * v @ r.T + t
        d, _ = cKDTree(vw).query(gt, distance_upper_bound=0.05)
        ok = np.isfinite(d)
        dv, iv = gtree.query(vw)
        rv = reg[iv]
        cells = []
        for k in range(4):
            mk = (rv == k) & (dv <= 0.5)
            acc = np.sqrt(np.mean(dv[mk] ** 2)) if mk.any() else float("nan")
            cells.append(f"{ok[reg == k].mean():.3f} / {acc:.4f} / {mk.sum():7d}")
        print(f"{m:14s}" + "".join(f"{c:>26s}" for c in cells))
    print(f"{'GT points':14s}" + "".join(f"{(reg == k).sum():26d}" for k in range(4)))


def depth_stats(demo):
    seq = f"{demo}/sequence"
    t = load_file(f"{seq}/truth/truth.safetensors")
    d = load_file(f"{demo}/rec/depths.safetensors")
    ex = load_file(f"{seq}/frontend.safetensors")
    truth = t["inv_depth"].astype(float)
    lab = t["labels"]
    est = d["disps"].astype(float)
    var = d["disps_var"].astype(float)
    ok = np.isfinite(var) & (truth > 0) & (est > 0)
    lr = np.where(ok, np.log(np.where(ok, est, 1) / np.where(ok, truth, 1)), np.nan)
    lr -= np.nanmedian(lr)
    rel = np.sqrt(np.where(ok, var, np.nan)) / est
    print("\n2. BA inverse-depth error and its calibration per label")
    # σ_d carries the BA's information scale (weight_scale), so only its relative size is
    # meaningful: the robust z-score spread (1.4826 MAD of e / (σ_d/d)) is normalised by
    # its value over all pixels; calibrated σ gives ≈ 1 for every label.
    zall = lr[ok] / rel[ok]
    zref = 1.4826 * np.median(np.abs(zall))
    print("label                px  median|e|   p90|e|  median σd/d (rel.)  z spread (rel.)")
    for k in range(3):
        m = ok & (lab == k)
        e = lr[m]
        z = e / rel[m] / zref
        print(f"{LABELS[k]:14s}{m.sum():8d}{np.median(np.abs(e)):11.4f}{np.percentile(np.abs(e), 90):9.4f}"
              f"{np.median(rel[m]) * zref:20.4f}{1.4826 * np.median(np.abs(z)):17.2f}")
    lo = ok & (lab == 1)
    if lo.sum() > 100:
        q = np.quantile(rel[lo], [0.25, 0.5, 0.75])
        print("  textureless, error per σ quartile:", " ".join(
            f"{np.median(np.abs(lr[lo & (rel >= a) & (rel < b)])):.4f}"
            for a, b in zip([0, *q], [*q, np.inf])))
    # Between-keyframe correlation of the error along true correspondences.
    n, h, w = truth.shape
    k4 = ex["intrinsics"]
    fx, fy, cx, cy = k4
    pose = t["cam_from_export"]  # [t, q]
    rs = [quat_to_r(p[3:]) for p in pose]
    ts = [p[:3] for p in pose]
    uu, vv = np.meshgrid(np.arange(w), np.arange(h))
    pairs = {k: ([], []) for k in range(3)}
    for i in range(n):
        z = 1.0 / truth[i]
        xc = np.stack([(uu - cx) / fx * z, (vv - cy) / fy * z, z], -1).reshape(-1, 3)
        xe = (xc - ts[i]) @ rs[i]  # export frame
        for j in range(i + 1, min(n, i + 4)):
            q = xe @ rs[j].T + ts[j]
            zj = q[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                uj = np.rint(fx * q[:, 0] / zj + cx).astype(int)
                vj = np.rint(fy * q[:, 1] / zj + cy).astype(int)
            valid = (zj > 0) & (uj >= 0) & (uj < w) & (vj >= 0) & (vj < h)
            idx = np.nonzero(valid)[0]
            same = np.abs(truth[j, vj[idx], uj[idx]] * zj[idx] - 1) < 0.02  # same surface
            idx = idx[same]
            a = lr[i].reshape(-1)[idx]
            b = lr[j, vj[idx], uj[idx]]
            li = lab[i].reshape(-1)[idx]
            good = np.isfinite(a) & np.isfinite(b)
            for k in range(3):
                m = good & (li == k)
                pairs[k][0].append(a[m])
                pairs[k][1].append(b[m])
    print("\n3. correlation of the BA's log inverse-depth error between keyframes i and i+1..i+3 "
          "at the same world point")
    for k in range(3):
        a = np.concatenate(pairs[k][0])
        b = np.concatenate(pairs[k][1])
        if len(a) > 10:
            rho = np.corrcoef(ranks(a), ranks(b))[0, 1]
            print(f"{LABELS[k]:14s} pairs {len(a):8d}  Pearson {np.corrcoef(a, b)[0, 1]:.3f}  "
                  f"Spearman {rho:.3f}  "
                  f"median |e_i − e_j| / median |e_i| = "
                  f"{np.median(np.abs(a - b)) / np.median(np.abs(a)):.2f}")


def error_by_uncertainty(demo):
    """Per region, the weighted mesh's vertex error by quartile of its `uncertainty` (1/W)."""
    r, sc, t = true_alignment(demo)
    gt = read_ply_vertices(f"{demo}/sequence/mav0/pointcloud0/data.ply")
    reg = gt_regions(gt)
    data = read_ply_vertex_table(f"{demo}/weighted/mesh.ply")
    v = xyz(data)
    u = data["uncertainty"].astype(float)
    dist, idx = cKDTree(gt).query(sc * v @ r.T + t)
    rv = reg[idx]
    print("4. weighted mesh: vertex error (m, distances over 0.5 m dropped) by quartile of "
          "the vertex's uncertainty, per ground-truth region")
    for k, name in enumerate(NAMES):
        m = (rv == k) & (dist <= 0.5)
        if m.sum() < 100:
            continue
        print(f"{name}: {m.sum()} vertices, RMSE {np.sqrt(np.mean(dist[m] ** 2)):.4f}")
        qs = np.quantile(u[m], [0, 0.25, 0.5, 0.75, 1])
        for a, b in zip(qs, qs[1:]):
            e = dist[m & (u >= a) & (u <= b)]
            print(f"   uncertainty in [{a:.2f}, {b:.2f}]: {len(e):8d} vertices, RMSE "
                  f"{np.sqrt(np.mean(e ** 2)):.4f}, median {np.median(e):.4f}, "
                  f"beyond 10 cm {(e > 0.1).mean():.3f}")


def observed_regions(demo):
    """Part 5: completeness per region over the observed cloud, and the wall's offset."""
    r, sc, t = true_alignment(demo)
    gt = read_ply_vertices(f"{demo}/sequence/truth/observed.ply")
    reg = gt_regions(gt)
    meshes = [f"{demo}/{m}/mesh.ply" for m in ["baseline", "droid-filter", "weighted"]]
    if os.path.exists(f"{demo}/winf.ply"):
        meshes.append(f"{demo}/winf.ply")
    print("\n5. observed cloud: recall at 5 cm / completeness RMSE (m, over 0.5 m dropped) per "
          "region; the wall's front-facing vertices: signed distance behind y = 2.5 (m)")
    print(f"{'mesh':28s}" + "".join(f"{n:>26s}" for n in NAMES))
    for path in meshes:
        data = read_ply_vertex_table(path)
        vw = sc * xyz(data) @ r.T + t
        d, _ = cKDTree(vw).query(gt, distance_upper_bound=0.5)
        cells = []
        for k in range(4):
            dk = d[reg == k]
            fin = dk[np.isfinite(dk)]
            rm = np.sqrt(np.mean(fin ** 2)) if len(fin) else float("nan")
            cells.append(f"{(dk < 0.05).mean() if len(dk) else float('nan'):.3f} / {rm:.4f} / {len(dk):6d}")
        name = os.path.relpath(path, demo)
        print(f"{name:28s}" + "".join(f"{c:>26s}" for c in cells))
        nw = np.stack([data["nx"], data["ny"], data["nz"]], 1).astype(float) @ r.T
        sel = ((vw[:, 0] > -2.7) & (vw[:, 0] < 2.7) & (vw[:, 2] > 0.2) & (vw[:, 2] < 2.6)
               & (vw[:, 1] > 2.25) & (nw[:, 1] < -0.5))
        off = vw[sel, 1] - 2.5
        if len(off):
            p10, p50, p90 = np.percentile(off, [10, 50, 90])
            print(f"{'':28s}wall: {len(off)} front-facing vertices, median {p50:+.3f}, "
                  f"10-90 % {p10:+.3f} .. {p90:+.3f}, beyond +0.30 {(off > 0.3).mean():.2f}")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    mesh_recall(sys.argv[1])
    depth_stats(sys.argv[1])
    error_by_uncertainty(sys.argv[1])
    observed_regions(sys.argv[1])
