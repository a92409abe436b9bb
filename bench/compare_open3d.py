#!/usr/bin/env python3
"""pvfusion vs Open3D, side by side, in one run (see bench/README.md).

    python3 bench/compare_open3d.py [--out DIR] [--frames 20] [--voxel 0.02] [--threads 2]
        [--eval-points 1000000] [--python PY] [--python-legacy PY] [--o3d-threads N]

1. `cargo bench --bench fusion` renders the analytic room's keyframes (depth, sigma_z = 0.01 z^2,
   poses, intrinsics), fuses and meshes them with pvfusion (per-pixel 1/sigma_z weights, then
   uniform weights) and dumps them (`--dump`);
2. `bench/open3d_fusion.py` fuses the same keyframes with Open3D: VoxelBlockGrid with the same
   per-pixel weights through tensor code (two variants), VoxelBlockGrid's own `integrate` and
   the legacy ScalableTSDFVolume (uniform weights);
3. `cargo bench --bench eval -- --dump` and `bench/open3d_eval.py`: cloud-to-cloud distances in
   both directions on the same two clouds;
4. prints every timing, peak memory and the ratios Open3D time / pvfusion time, and exits
   non-zero unless each pair of meshes has the same mean distance to the true surface within a
   voxel and the two tools' cloud distances agree to 1e-9 m.

Every tool runs in its own process, so the peak RSS of a row is that tool's alone (inputs
included; `rss_before` is the RSS after loading the inputs). pvfusion runs with `--threads`
rayon threads; Open3D with its own threading (all cores unless `--o3d-threads` sets
OMP_NUM_THREADS).
"""
import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LIBUSB = "/work/venv-o3d/syslib/usr/lib/x86_64-linux-gnu"


def run(cmd, env=None, capture=True):
    print("$", " ".join(str(c) for c in cmd), flush=True)
    r = subprocess.run(cmd, env=env, cwd=ROOT, text=True, capture_output=capture)
    if r.returncode != 0:
        sys.stderr.write((r.stdout or "") + (r.stderr or ""))
        raise SystemExit(f"command failed ({r.returncode}): {cmd[0]}")
    return r.stdout


def last_json(out):
    for line in reversed(out.strip().splitlines()):
        line = line.strip()
        if line.startswith("{"):
            return json.loads(line)
    raise SystemExit("no JSON line in output:\n" + out)


def fmt(x, nd=1):
    return "-" if x is None else f"{x:.{nd}f}"


def ratio(a, b):
    return "-" if not a or b is None else f"{b / a:.2f}"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="/tmp/pvf-o3d")
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--voxel", type=float, default=0.02)
    ap.add_argument("--threads", type=int, default=2, help="pvfusion's rayon threads")
    ap.add_argument("--o3d-threads", type=int, default=0, help="OMP_NUM_THREADS for Open3D (0 = its default)")
    ap.add_argument("--eval-points", type=int, default=1_000_000)
    ap.add_argument("--python", default="/work/venv-o3d/bin/python", help="Python with open3d 0.20")
    ap.add_argument("--python-legacy", default="/work/venv-o3d19/bin/python",
                    help="Python with open3d 0.19 for ScalableTSDFVolume (broken in 0.20, see README)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    env["RAYON_NUM_THREADS"] = str(args.threads)
    env.setdefault("CARGO_TARGET_DIR", "/work/target")
    o3d_env = dict(os.environ)
    o3d_env["LD_LIBRARY_PATH"] = LIBUSB + ":" + o3d_env.get("LD_LIBRARY_PATH", "")
    if args.o3d_threads > 0:
        o3d_env["OMP_NUM_THREADS"] = str(args.o3d_threads)
    v = args.voxel

    # Build first so that no compilation overlaps a measurement.
    run(["cargo", "bench", "--bench", "fusion", "--bench", "eval", "--no-run"], env)

    pv = {}
    for weighting in ["inv-sigma", "uniform"]:
        d = out / weighting
        run(["cargo", "bench", "--bench", "fusion", "--", "--frames", str(args.frames),
             "--voxels", str(v), "--weighting", weighting, "--dump", str(d)], env)
        js = json.loads((d / "pvfusion.json").read_text())
        pv[weighting] = js["runs"][0]
    blocks = max(pv["inv-sigma"]["blocks"], pv["uniform"]["blocks"])
    block_count = str(int(1.5 * blocks) + 1000)

    o3d = {}
    for mode, weighting in [("vbg-weighted-np", "inv-sigma"), ("vbg-weighted", "inv-sigma"),
                            ("vbg", "uniform"), ("scalable", "uniform")]:
        py = args.python
        if mode == "scalable" and Path(args.python_legacy).exists():
            py = args.python_legacy
        o3d[mode] = last_json(run([py, "bench/open3d_fusion.py", str(out / weighting), "--mode", mode,
                                   "--voxel", str(v), "--block-count", block_count], o3d_env))

    ed = out / "eval"
    run(["cargo", "bench", "--bench", "eval", "--", str(args.eval_points), "--dump", str(ed)], env)
    pv_eval = json.loads((ed / "pvfusion_eval.json").read_text())
    o3d_eval = last_json(run([args.python, "bench/open3d_eval.py", str(ed)], o3d_env))

    print()
    print(f"pvfusion: {args.threads} rayon threads; Open3D: "
          f"{'OMP_NUM_THREADS=' + str(args.o3d_threads) if args.o3d_threads else 'its default threading'}; "
          f"{os.cpu_count()} CPUs; {args.frames} keyframes 512x384, voxel {v} m, tau = 4 voxels, "
          f"block resolution 8")
    pairs = [
        ("per-pixel weights 1/sigma_z", "inv-sigma", "vbg-weighted-np", "VBG + NumPy update"),
        ("per-pixel weights 1/sigma_z", "inv-sigma", "vbg-weighted", "VBG + o3c tensor update"),
        ("uniform weights", "uniform", "vbg", "VBG integrate()"),
        ("uniform weights", "uniform", "scalable", "ScalableTSDFVolume"),
    ]
    print("| weighting | Open3D path | integrate ms/kf wall (pvf / O3D / ratio) | CPU ms/kf (pvf / O3D / ratio) "
          "| mesh ms wall (pvf / O3D / ratio) | mesh CPU ms (pvf / O3D / ratio) | peak RSS MiB (pvf / O3D) "
          "| triangles (pvf / O3D) | mean vertex error mm (pvf / O3D) |")
    print("|---|---|---|---|---|---|---|---|---|")
    ok = True
    summary = {"threads": args.threads, "o3d_threads": args.o3d_threads or "default", "voxel": v,
               "frames": args.frames, "pairs": [], "eval": {}}
    for label, w, mode, name in pairs:
        p, o = pv[w], o3d[mode]
        tool = o["tool"]
        print(f"| {label} | {name} ({tool}) "
              f"| {fmt(p['integrate_ms_median'])} / {fmt(o['integrate_ms_median'])} / "
              f"{ratio(p['integrate_ms_median'], o['integrate_ms_median'])} "
              f"| {fmt(p['integrate_cpu_ms'])} / {fmt(o['integrate_cpu_ms'])} / "
              f"{ratio(p['integrate_cpu_ms'], o['integrate_cpu_ms'])} "
              f"| {fmt(p['mesh_ms'], 0)} / {fmt(o['mesh_ms'], 0)} / {ratio(p['mesh_ms'], o['mesh_ms'])} "
              f"| {fmt(p['mesh_cpu_ms'], 0)} / {fmt(o['mesh_cpu_ms'], 0)} / "
              f"{ratio(p['mesh_cpu_ms'], o['mesh_cpu_ms'])} "
              f"| {fmt(p['peak_rss_mib'], 0)} / {fmt(o['peak_rss_mib'], 0)} "
              f"| {p['triangles']} / {o['triangles']} "
              f"| {p['err_mean_m'] * 1e3:.3f} / {o['err_mean_m'] * 1e3:.3f} |")
        fair = (o["triangles"] > 0 and abs(p["err_mean_m"] - o["err_mean_m"]) < v
                and p["err_mean_m"] < v and o["err_mean_m"] < v)
        if not fair:
            print(f"  FAIL: {name}: the meshes do not score the same within a voxel "
                  f"(or Open3D produced no mesh)")
            ok = False
        summary["pairs"].append({"weighting": w, "open3d": mode, "pvfusion_run": p, "open3d_run": o,
                                 "fair": fair})
    print()
    print(f"evaluation, {pv_eval['gt_points']} GT points vs {pv_eval['est_points']} estimate points, both "
          f"directions (tree builds included):")
    print("| quantity | pvfusion | Open3D | Open3D / pvfusion |")
    print("|---|---|---|---|")
    print(f"| wall s | {pv_eval['total_s']:.3f} | {o3d_eval['total_s']:.3f} | "
          f"{o3d_eval['total_s'] / pv_eval['total_s']:.2f} |")
    print(f"| CPU s | {pv_eval['total_cpu_s']:.2f} | {o3d_eval['total_cpu_s']:.2f} | "
          f"{o3d_eval['total_cpu_s'] / pv_eval['total_cpu_s']:.2f} |")
    print(f"| peak RSS MiB (RSS after loading) | {pv_eval['peak_rss_mib']:.0f} ({pv_eval['rss_before_mib']:.0f}) "
          f"| {o3d_eval['peak_rss_mib']:.0f} ({o3d_eval['rss_before_mib']:.0f}) | |")
    print(f"| mean distance est -> GT / GT -> est (mm) | {pv_eval['acc_mean_m'] * 1e3:.4f} / "
          f"{pv_eval['comp_mean_m'] * 1e3:.4f} | {o3d_eval['acc_mean_m'] * 1e3:.4f} / "
          f"{o3d_eval['comp_mean_m'] * 1e3:.4f} | |")
    dmax = max(o3d_eval["max_abs_diff_acc_m"], o3d_eval["max_abs_diff_comp_m"])
    print(f"largest per-point distance difference: {dmax:.3g} m")
    if not dmax < 1e-9:
        print("  FAIL: the two tools' distances differ")
        ok = False
    summary["eval"] = {"pvfusion": pv_eval, "open3d": o3d_eval}
    summary["ok"] = ok
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(f"\n{'all checks passed' if ok else 'CHECKS FAILED'}; summary in {out / 'summary.json'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
