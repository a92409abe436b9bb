//! `pvfusion reconstruct`.

use std::process::ExitCode;

use anyhow::{bail, Result};
use pvfusion::ba::{BaParams, SolverChoice};
use pvfusion::pipeline::check::default_frontend;
use pvfusion::pipeline::reconstruct::{reconstruct, ReconstructParams};

use crate::cli::args::ReconstructArgs;
use crate::cli::progress::StageBars;

/// Validates the arguments into library parameters.
fn params(a: &ReconstructArgs) -> Result<ReconstructParams> {
    if a.fix_poses == 0 {
        bail!("--fix-poses must be at least 1: with no fixed pose the problem has no gauge");
    }
    if a.ba_iters == 0 {
        bail!("--ba-iters must be at least 1");
    }
    for (name, v) in [
        ("--ba-rel-tol", a.ba_rel_tol),
        ("--weight-scale", a.weight_scale),
        ("--eta-scale", a.eta_scale),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            bail!("{name} must be finite and non-negative, got {v}");
        }
    }
    if a.weight_scale == 0.0 {
        bail!("--weight-scale must be positive");
    }
    let solver = match a.solver.as_str() {
        "dense" => SolverChoice::Dense,
        "sparse" => SolverChoice::Sparse,
        _ => SolverChoice::Auto,
    };
    let ba = BaParams {
        fix_poses: a.fix_poses,
        max_iters: a.ba_iters,
        rel_tol: a.ba_rel_tol,
        solver,
        skip_first_pose_backsub: a.droid_skip_first_pose_backsub,
        weight_scale: a.weight_scale,
        eta_scale: a.eta_scale,
        ..BaParams::default()
    };
    Ok(ReconstructParams {
        ba,
        save_depths: a.save_depths,
    })
}

/// Runs the pipeline and prints a short summary.
pub fn run(a: &ReconstructArgs, quiet: bool, verbose: u8) -> Result<ExitCode> {
    let p = params(a)?;
    let frontend = a
        .frontend
        .clone()
        .unwrap_or_else(|| default_frontend(&a.dataset));
    let bars = StageBars::new(quiet);
    let r = reconstruct(&a.dataset, &frontend, &a.out, &p, &|s, d, t| {
        bars.report(s, d, t)
    })?;
    drop(bars);
    if !quiet {
        let ba = &r.ba;
        println!(
            "bundle adjustment: {} iterations ({}), cost {:.6e} -> {:.6e}, {} free poses, {} depth maps, {} solver",
            ba.iterations.len(),
            ba.stop_reason,
            ba.initial_cost,
            ba.final_cost,
            ba.free_poses,
            ba.optimized_frames,
            ba.solver
        );
        if verbose > 0 {
            for (i, it) in ba.iterations.iter().enumerate() {
                println!(
                    "  iter {i:>3}: cost {:.6e} -> {:.6e}, max pose step {:.3e}, max disp step {:.3e}, {:.3} s",
                    it.cost_before, it.cost_after, it.max_pose_step, it.max_disp_step, it.seconds
                );
            }
        }
        let s = &r.covariance.sigma;
        println!(
            "covariance: {} in {:.2} s; sigma_d median {:.3e} (relative {:.2}%) over {} pixels",
            r.covariance.method,
            r.covariance.seconds,
            s.sigma_d_percentiles[2],
            100.0 * s.relative_percentiles[2],
            s.pixels
        );
        for w in &ba.warnings {
            println!("warning: {w}");
        }
        println!("wrote {} in {}", r.outputs.join(", "), a.out.display());
    }
    Ok(ExitCode::SUCCESS)
}
