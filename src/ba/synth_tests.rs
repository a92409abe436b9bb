//! BA and covariance on the synthetic sequences (`crate::synth`), against their truth.

use super::align::ate_sim3;
use super::{solve, BaParams};
use crate::covariance;
use crate::synth::{generate_in_memory, Preset, SynthOptions};

/// Median of the finite values.
fn median(mut v: Vec<f64>) -> f64 {
    v.retain(|x| x.is_finite());
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

struct Outcome {
    ate_before: f64,
    ate_after: f64,
    /// Median σ_d (inverse-depth standard deviation) per label 0 textured, 1 textureless,
    /// 2 repeating.
    sigma: [f64; 3],
    /// Median |d − d_true| / σ_d over textured pixels.
    z_textured: f64,
    iterations: usize,
}

fn run(preset: Preset, seed: u64) -> Outcome {
    let scene = generate_in_memory(&SynthOptions::new(preset, seed)).expect("synth");
    let export = &scene.export;
    let truth = &scene.truth;
    let params = BaParams::default();
    let ate_before = ate_sim3(&export.poses, &truth.cam_from_export);
    let (state, report) = solve(export, &params, &mut |_, _| {}).expect("BA");
    let ate_after = ate_sim3(&state.poses, &truth.cam_from_export);
    let cov = covariance::compute(export, &state, &params).expect("covariance");
    let mut by_label: [Vec<f64>; 3] = [Vec::new(), Vec::new(), Vec::new()];
    let mut z = Vec::new();
    for (q, &l) in truth.labels.iter().enumerate() {
        let var = cov.disps_var[q];
        if (l as usize) < 3 && var.is_finite() {
            by_label[l as usize].push(var.sqrt());
            if l == 0 {
                z.push((state.disps[q] - f64::from(truth.inv_depth[q])).abs() / var.sqrt());
            }
        }
    }
    let [a, b, c] = by_label;
    let out = Outcome {
        ate_before,
        ate_after,
        sigma: [median(a), median(b), median(c)],
        z_textured: median(z),
        iterations: report.iterations.len(),
    };
    eprintln!(
        "{preset}: ATE(Sim3) before {:.4e} after {:.4e} (export units), {} iterations, \
         stop: {}; median σ_d textured {:.3e}, textureless {:.3e}, repeating {:.3e}; \
         median |Δd|/σ_d (textured, vs truth, scale not aligned) {:.2}",
        out.ate_before,
        out.ate_after,
        out.iterations,
        report.stop_reason,
        out.sigma[0],
        out.sigma[1],
        out.sigma[2],
        out.z_textured
    );
    out
}

fn check(o: &Outcome) {
    assert!(
        o.ate_after < 0.5 * o.ate_before,
        "ATE {} -> {}",
        o.ate_before,
        o.ate_after
    );
    assert!(
        o.sigma[1] > 1.5 * o.sigma[0],
        "textureless σ_d {} vs textured {}",
        o.sigma[1],
        o.sigma[0]
    );
    assert!(
        o.sigma[2] > 1.5 * o.sigma[0],
        "repeating σ_d {} vs textured {}",
        o.sigma[2],
        o.sigma[0]
    );
}

#[test]
fn synth_tiny_ba_reduces_trajectory_error_and_sigma_follows_texture() {
    check(&run(Preset::Tiny, 1));
}

#[test]
fn synth_small_ba_reduces_trajectory_error_and_sigma_follows_texture() {
    check(&run(Preset::Small, 1));
}
