//! Small random BA problems and a brute-force dense normal-equation builder (test oracle).

use std::collections::BTreeMap;

use faer::Mat;
use nalgebra::{UnitQuaternion, Vector3, Vector6};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::linearize::{eta, pixel_terms, EdgeGeom};
use super::{BaParams, BaState, Graph};
use crate::geom::Se3;
use crate::io::frontend::FrontendExport;

/// A random problem: `n` keyframes on a gentle arc looking at +z, depths in [2, 5],
/// edges `|i − j| ≤ 2` both ways, targets = true projections + Gaussian-ish noise, random
/// weights (some zero), random damping. Returns the export (with poses/disps perturbed by
/// `perturb`) and the true state.
pub(crate) fn random_problem(
    seed: u64,
    n: usize,
    h: usize,
    w: usize,
    noise: f64,
    perturb: f64,
) -> (FrontendExport, BaState) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let hw = h * w;
    let intr = [
        0.9 * w as f64,
        0.9 * w as f64,
        0.5 * (w as f64 - 1.0),
        0.5 * (h as f64 - 1.0),
    ];
    let mut poses = Vec::new();
    for k in 0..n {
        let world_from_cam = Se3::new(
            UnitQuaternion::from_scaled_axis(Vector3::new(
                rng.random_range(-0.05..0.05),
                0.03 * k as f64 + rng.random_range(-0.05..0.05),
                rng.random_range(-0.05..0.05),
            )),
            Vector3::new(
                0.3 * k as f64 + rng.random_range(-0.05..0.05),
                rng.random_range(-0.05..0.05),
                rng.random_range(-0.05..0.05),
            ),
        );
        poses.push(world_from_cam.inverse());
    }
    let disps: Vec<f64> = (0..n * hw)
        .map(|_| 1.0 / rng.random_range(2.0..5.0))
        .collect();
    let truth = BaState {
        poses: poses.clone(),
        disps: disps.clone(),
    };
    let mut ii = Vec::new();
    let mut jj = Vec::new();
    for i in 0..n {
        for j in 0..n {
            if i != j && i.abs_diff(j) <= 2 {
                ii.push(i);
                jj.push(j);
            }
        }
    }
    let e = ii.len();
    let mut target = vec![0.0f32; e * hw * 2];
    let mut weight = vec![0.0f32; e * hw * 2];
    for k in 0..e {
        let g = EdgeGeom::new(&poses[ii[k]], &poses[jj[k]]);
        for v in 0..h {
            for u in 0..w {
                let p = v * w + u;
                let q = (k * hw + p) * 2;
                let d = disps[ii[k] * hw + p];
                let pt = pixel_terms(&g, &intr, u as f64, v as f64, d, 0.0).map(|t| t.proj);
                let proj = pt.unwrap_or([u as f64, v as f64]);
                for c in 0..2 {
                    let nz: f64 = rng.random_range(-1.0..1.0) * noise;
                    target[q + c] = (proj[c] + nz) as f32;
                    weight[q + c] = if rng.random_bool(0.1) {
                        0.0
                    } else {
                        rng.random_range(0.05..1.0)
                    };
                }
            }
        }
    }
    let damping: Vec<f32> = (0..n * hw).map(|_| rng.random_range(1e-6..1e-4)).collect();
    let mut est_poses = poses.clone();
    let mut est_disps = disps.clone();
    if perturb > 0.0 {
        for p in est_poses.iter_mut().skip(1) {
            let xi = Vector6::from_fn(|_, _| rng.random_range(-1.0..1.0) * perturb);
            *p = p.retract_left(&xi);
        }
        for d in est_disps.iter_mut() {
            *d *= 1.0 + rng.random_range(-1.0..1.0) * perturb;
        }
    }
    let export = FrontendExport {
        metadata: BTreeMap::new(),
        n,
        e,
        h,
        w,
        poses: est_poses,
        disps: est_disps.iter().map(|&d| d as f32).collect(),
        intrinsics: intr,
        image_size: [8 * h, 8 * w],
        timestamps: (0..n as i64).collect(),
        ii,
        jj,
        target,
        weight,
        damping: Some(damping),
        upmask: None,
    };
    (export, truth)
}

/// The full (pose + depth) normal equations, built residual by residual from `pixel_terms`
/// and `J_i = −J_j Adj(G)`: unknowns `[Δξ (6P), Δd (frame groups × hw)]`. The depth
/// diagonal includes η; no LM terms. Returns `(H, g)`.
pub(crate) fn full_normal_equations(
    export: &FrontendExport,
    state: &BaState,
    params: &BaParams,
    graph: &Graph,
) -> (Mat<f64>, Vec<f64>) {
    let hw = export.pixels();
    let np = 6 * graph.free_kf.len();
    let dim = np + graph.frames.len() * hw;
    let mut hm = Mat::<f64>::zeros(dim, dim);
    let mut g = vec![0.0; dim];
    for e in 0..export.e {
        let (i, j) = (export.ii[e], export.jj[e]);
        let geom = EdgeGeom::new(&state.poses[i], &state.poses[j]);
        let fpos = graph.frame_pos[i].expect("source frame");
        for v in 0..export.h {
            for u in 0..export.w {
                let p = v * export.w + u;
                let Some(pt) = pixel_terms(
                    &geom,
                    &export.intrinsics,
                    u as f64,
                    v as f64,
                    state.disps[i * hw + p],
                    params.min_depth,
                ) else {
                    continue;
                };
                for c in 0..2 {
                    let q = (e * hw + p) * 2 + c;
                    let wc = params.weight_scale * f64::from(export.weight[q]);
                    let r = f64::from(export.target[q]) - pt.proj[c];
                    let mut row: Vec<(usize, f64)> = Vec::new();
                    let jjv = nalgebra::RowVector6::from_row_slice(&pt.jac_j[c]);
                    let jiv = -(jjv * geom.adj);
                    if let Some(a) = graph.free_index[i] {
                        for t in 0..6 {
                            row.push((6 * a + t, jiv[t]));
                        }
                    }
                    if let Some(b) = graph.free_index[j] {
                        for t in 0..6 {
                            row.push((6 * b + t, jjv[t]));
                        }
                    }
                    row.push((np + fpos * hw + p, pt.jac_d[c]));
                    for &(x, vx) in &row {
                        g[x] += wc * vx * r;
                        for &(y, vy) in &row {
                            hm[(x, y)] += wc * vx * vy;
                        }
                    }
                }
            }
        }
    }
    for (f, fg) in graph.frames.iter().enumerate() {
        for p in 0..hw {
            let x = np + f * hw + p;
            hm[(x, x)] += eta(export, params, fg.k, p);
        }
    }
    (hm, g)
}

/// Dense LU-free solve of a symmetric positive-definite system via faer's Cholesky.
pub(crate) fn spd_solve(a: &Mat<f64>, b: &[f64]) -> Vec<f64> {
    let l = super::solve::dense_cholesky(a.clone()).expect("SPD");
    let mut x = b.to_vec();
    super::solve::dense_solve(&l, &mut x);
    x
}

/// Dense inverse of an SPD matrix.
pub(crate) fn spd_inverse(a: &Mat<f64>) -> Mat<f64> {
    let l = super::solve::dense_cholesky(a.clone()).expect("SPD");
    super::solve::dense_inverse(&l)
}
