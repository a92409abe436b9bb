#!/usr/bin/env python3
"""How well the BA's inverse-depth uncertainty predicts its error, on a synthetic sequence.

Usage (NumPy and safetensors needed: pip install -r tools/requirements-test.txt):

    pvfusion synth --preset tiny --seed 1 --out /tmp/t
    pvfusion reconstruct /tmp/t --out /tmp/t-rec --save-depths
    python3 tools/depth_error_vs_sigma.py /tmp/t /tmp/t-rec

Compares the coarse inverse depths of the export (`frontend.safetensors`) and of the BA
(`depths.safetensors`) with the truth (`truth/truth.safetensors`) after removing the common
scale (median log ratio), per surface label (0 textured, 1 textureless, 2 repeating), and
prints the error per quartile of the relative uncertainty σ_d / d and the rank correlation
between σ_d / d and |log(d / d_true)|.
"""
import sys

import numpy as np
from safetensors.numpy import load_file


def ranks(x):
    r = np.empty(len(x))
    r[np.argsort(x, kind="stable")] = np.arange(len(x))
    return r


def main(seq, rec):
    t = load_file(f"{seq}/truth/truth.safetensors")
    d = load_file(f"{rec}/depths.safetensors")
    ex = load_file(f"{seq}/frontend.safetensors")
    truth = t["inv_depth"].astype(float)
    labels = t["labels"]
    var = d["disps_var"]
    ok = np.isfinite(var) & (truth > 0)
    for name, est in [("export", ex["disps"].astype(float)), ("BA", d["disps"])]:
        r = np.log(est[ok] / truth[ok])
        err = np.abs(r - np.median(r))
        print(f"{name}: median |log error| {np.median(err):.4f}, p90 {np.percentile(err, 90):.4f}")
        for label in range(3):
            m = labels[ok] == label
            print(f"  label {label}: {m.sum()} px, median {np.median(err[m]):.4f}, "
                  f"p90 {np.percentile(err[m], 90):.4f}")
    r = np.log(d["disps"][ok] / truth[ok])
    err = np.abs(r - np.median(r))
    rel = np.sqrt(var[ok]) / d["disps"][ok]
    edges = np.quantile(rel, [0.0, 0.25, 0.5, 0.75, 1.0])
    for q in range(4):
        m = (rel >= edges[q]) & ((rel < edges[q + 1]) if q < 3 else (rel <= edges[q + 1]))
        print(f"sigma_d/d quartile {q + 1}: median |log error| {np.median(err[m]):.4f}, "
              f"p90 {np.percentile(err[m], 90):.4f}")
    rho = np.corrcoef(ranks(rel), ranks(err))[0, 1]
    print(f"rank correlation (Spearman) of sigma_d/d and |log error|: {rho:.3f}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
