//! Benchmark of the dense BA and the covariance (plain timing main, `harness = false`).
//!
//! ```text
//! cargo bench --bench ba                       # synth `euroc` (crate::synth, in memory)
//! cargo bench --bench ba -- --iters 20         # number of GN iterations (default 5)
//! cargo bench --bench ba -- --builtin          # the simpler graph built in this file
//! ```
//!
//! `--builtin` problem: 300 keyframes on an arc, each the source of 10 edges (±5 neighbours, with
//! the loop closing), coarse grid 64 × 48, targets = true projections + noise, random
//! weights, perturbed start. Reports time per GN iteration, total BA, covariance (selected
//! inversion), the dense-inverse reference, and the peak RSS (VmHWM).

use std::collections::BTreeMap;
use std::time::Instant;

use nalgebra::{UnitQuaternion, Vector3, Vector6};
use pvfusion::ba::{self, BaParams};
use pvfusion::covariance;
use pvfusion::geom::Se3;
use pvfusion::io::frontend::FrontendExport;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn vm_hwm_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| {
                l.split_whitespace()
                    .nth(1)
                    .and_then(|v| v.parse::<f64>().ok())
            })
        })
        .map(|kb| kb / 1024.0)
        .unwrap_or(f64::NAN)
}

/// A EuRoC-sized graph: `n` keyframes on a circle of radius 3 looking outwards-ish at a
/// wall of depth 2–4, `2·r` edges per source frame.
fn euroc_sized(n: usize, r: usize, h: usize, w: usize, seed: u64) -> FrontendExport {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let hw = h * w;
    let intr = [
        0.9 * w as f64,
        0.9 * w as f64,
        0.5 * (w as f64 - 1.0),
        0.5 * (h as f64 - 1.0),
    ];
    let mut poses = Vec::with_capacity(n);
    for k in 0..n {
        let a = 0.3 * (k as f64 / n as f64) * std::f64::consts::TAU;
        let world_from_cam = Se3::new(
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, a, 0.0)),
            Vector3::new(
                3.0 * a.sin(),
                0.02 * (k as f64 * 0.3).sin(),
                3.0 * (1.0 - a.cos()),
            ),
        );
        poses.push(world_from_cam.inverse());
    }
    let disps: Vec<f64> = (0..n * hw)
        .map(|q| {
            let p = q % hw;
            let (v, u) = ((p / w) as f64, (p % w) as f64);
            1.0 / (3.0 + 0.5 * (0.2 * u).sin() + 0.3 * (0.3 * v).cos())
        })
        .collect();
    let mut ii = Vec::new();
    let mut jj = Vec::new();
    for i in 0..n {
        for o in 1..=r {
            for j in [i as isize - o as isize, (i + o) as isize] {
                if j >= 0 && (j as usize) < n {
                    ii.push(i);
                    jj.push(j as usize);
                }
            }
        }
    }
    let e = ii.len();
    let mut target = vec![0.0f32; e * hw * 2];
    let mut weight = vec![0.0f32; e * hw * 2];
    for k in 0..e {
        let g = poses[jj[k]].compose(&poses[ii[k]].inverse());
        for p in 0..hw {
            let (v, u) = ((p / w) as f64, (p % w) as f64);
            let d = disps[ii[k] * hw + p];
            let x = Vector3::new((u - intr[2]) / intr[0], (v - intr[3]) / intr[1], 1.0);
            let xj = g.rotation * x + g.translation * d;
            let q = (k * hw + p) * 2;
            let proj = [
                intr[0] * xj.x / xj.z + intr[2],
                intr[1] * xj.y / xj.z + intr[3],
            ];
            for c in 0..2 {
                target[q + c] = (proj[c] + rng.random_range(-0.3..0.3)) as f32;
                weight[q + c] = rng.random_range(0.0..1.0);
            }
        }
    }
    let mut est = poses.clone();
    for p in est.iter_mut().skip(1) {
        let xi = Vector6::from_fn(|_, _| rng.random_range(-0.01..0.01));
        *p = p.retract_left(&xi);
    }
    FrontendExport {
        metadata: BTreeMap::new(),
        n,
        e,
        h,
        w,
        poses: est,
        disps: disps
            .iter()
            .map(|&d| (d * (1.0 + rng.random_range(-0.05..0.05))) as f32)
            .collect(),
        intrinsics: intr,
        image_size: [8 * h, 8 * w],
        timestamps: (0..n as i64).collect(),
        ii,
        jj,
        target,
        weight,
        damping: Some((0..n * hw).map(|_| rng.random_range(1e-6..1e-4)).collect()),
        upmask: None,
    }
}

/// User + system CPU seconds of this process (all threads), from /proc/self/stat.
fn cpu_seconds() -> f64 {
    let tick = 100.0; // USER_HZ on Linux
    std::fs::read_to_string("/proc/self/stat")
        .ok()
        .and_then(|s| {
            let rest = s.rsplit_once(')')?.1;
            let f: Vec<&str> = rest.split_whitespace().collect();
            // Fields after the command: state is f[0]; utime = field 14 → f[11], stime f[12].
            let u: f64 = f.get(11)?.parse().ok()?;
            let st: f64 = f.get(12)?.parse().ok()?;
            Some((u + st) / tick)
        })
        .unwrap_or(f64::NAN)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let iters = args
        .iter()
        .position(|a| a == "--iters")
        .and_then(|i| args.get(i + 1))
        .and_then(|s| s.parse().ok())
        .unwrap_or(5usize);
    let t = Instant::now();
    let use_synth = !args.iter().any(|a| a == "--builtin");
    let export = if use_synth {
        pvfusion::synth::generate_in_memory(&pvfusion::synth::SynthOptions::new(
            pvfusion::synth::Preset::Euroc,
            1,
        ))
        .expect("synth euroc")
        .export
    } else {
        euroc_sized(300, 5, 48, 64, 1)
    };
    println!(
        "input: {}",
        if use_synth {
            "synth euroc (seed 1, generate_in_memory)"
        } else {
            "built-in EuRoC-sized graph"
        }
    );
    println!(
        "problem: N = {}, E = {}, grid {}x{} (built in {:.2} s), rayon threads {}",
        export.n,
        export.e,
        export.w,
        export.h,
        t.elapsed().as_secs_f64(),
        rayon::current_num_threads()
    );
    let params = BaParams {
        max_iters: iters,
        rel_tol: 0.0,
        ..Default::default()
    };
    let t = Instant::now();
    let cpu0 = cpu_seconds();
    let (state, report, cov_reuse) = ba::solve_with_covariance(&export, &params, &mut |k, it| {
        println!(
            "  iter {k}: {:.3} s (schur {:.3}, solve {:.3}, linearize {:.3}), cost {:.6e} -> {:.6e}, \
             max pose step {:.2e}, max disp step {:.2e}",
            it.seconds,
            it.seconds_schur,
            it.seconds_solve,
            it.seconds_linearize,
            it.cost_before,
            it.cost_after,
            it.max_pose_step,
            it.max_disp_step
        )
    })
    .expect("BA");
    let ba_total = t.elapsed().as_secs_f64() - cov_reuse.seconds;
    let cpu_ba = cpu_seconds() - cpu0;
    let per_iter: f64 =
        report.iterations.iter().map(|i| i.seconds).sum::<f64>() / report.iterations.len() as f64;
    let hwm_ba = vm_hwm_mb();
    assert!(cov_reuse
        .disps_var
        .iter()
        .zip(
            &covariance::compute(&export, &state, &params)
                .expect("cov")
                .disps_var
        )
        .all(|(a, b)| a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())));
    let cov = covariance::compute(&export, &state, &params).expect("covariance");
    let hwm_cov = vm_hwm_mb();
    let dense = covariance::compute_dense_reference(&export, &state, &params).expect("dense");
    let hwm_dense = vm_hwm_mb();
    let mut max_rel = 0.0f64;
    for (a, b) in cov.disps_var.iter().zip(&dense.disps_var) {
        if a.is_finite() {
            max_rel = max_rel.max((a - b).abs() / b.abs());
        }
    }
    println!("solver: {}, stop: {}", report.solver, report.stop_reason);
    println!("| quantity | value |\n|---|---|");
    println!(
        "| GN iteration (mean of {}) | {per_iter:.3} s |",
        report.iterations.len()
    );
    println!("| BA total (incl. setup) | {ba_total:.3} s |");
    println!(
        "| CPU time of BA + covariance, all threads (per iteration ≈ /{}) | {cpu_ba:.2} s |",
        report.iterations.len() + 1
    );
    println!(
        "| covariance reusing the BA's last linearisation ({}; Σ_T blocks {:.3} s) | {:.3} s |",
        cov_reuse.method, cov_reuse.seconds_inverse, cov_reuse.seconds
    );
    println!(
        "| covariance standalone ({}; linearise {:.3} s, Σ_T blocks {:.3} s) | {:.3} s |",
        cov.method, cov.seconds_linearize, cov.seconds_inverse, cov.seconds
    );
    println!(
        "| covariance standalone, dense inverse of S (linearise {:.3} s, Σ_T {:.3} s) | {:.3} s |",
        dense.seconds_linearize, dense.seconds_inverse, dense.seconds
    );
    println!("| max rel. diff of σ²_d, selected vs dense | {max_rel:.1e} |");
    println!("| peak RSS after BA + covariance | {hwm_ba:.0} MB |");
    println!("| peak RSS after covariance | {hwm_cov:.0} MB |");
    println!("| peak RSS after dense reference | {hwm_dense:.0} MB |");
}
