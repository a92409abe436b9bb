//! BA and covariance on the synthetic sequences (`crate::synth`), against their truth.

use nalgebra::Vector6;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::align::ate_sim3;
use super::linearize::cost_only;
use super::{solve, BaParams, BaState, Graph};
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
    /// Cost at the true poses and inverse depths.
    cost_truth: f64,
    cost_initial: f64,
    cost_final: f64,
    ate_before: f64,
    ate_after: f64,
    /// Median σ_d (inverse-depth standard deviation) per label 0 textured, 1 textureless,
    /// 2 repeating.
    sigma: [f64; 3],
    /// Median |d − d_true| / σ_d over textured pixels.
    z_textured: f64,
    iterations: usize,
}

/// Runs BA + covariance on a synthetic export; `extra` perturbs the export's poses further
/// (left perturbation, each tangent component uniform in ±extra, pose 0 kept) with a seeded
/// RNG.
fn run(opts: SynthOptions, extra: f64) -> Outcome {
    let preset = opts.preset;
    let scene = generate_in_memory(&opts).expect("synth");
    let mut export = scene.export.clone();
    if extra > 0.0 {
        let mut rng = ChaCha8Rng::seed_from_u64(opts.seed ^ 0x5eed);
        for p in export.poses.iter_mut().skip(1) {
            let xi = Vector6::from_fn(|_, _| rng.random_range(-extra..extra));
            *p = p.retract_left(&xi);
        }
    }
    let export = &export;
    let truth = &scene.truth;
    let params = BaParams::default();
    let graph = Graph::new(export, params.fix_poses).expect("graph");
    let truth_state = BaState {
        poses: truth.cam_from_export.clone(),
        disps: truth.inv_depth.iter().map(|&d| f64::from(d)).collect(),
    };
    let cost_truth = cost_only(export, &truth_state, &params, &graph);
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
        cost_truth,
        cost_initial: report.initial_cost,
        cost_final: report.final_cost,
        ate_before,
        ate_after,
        sigma: [median(a), median(b), median(c)],
        z_textured: median(z),
        iterations: report.iterations.len(),
    };
    eprintln!(
        "{preset} (extra perturbation {extra}): cost initial {:.4e} final {:.4e} truth {:.4e}",
        out.cost_initial, out.cost_final, out.cost_truth
    );
    eprintln!(
        "{preset} (outlier scale {}, noise scale {}): ATE(Sim3) before {:.4e} after {:.4e} (export units), {} iterations, \
         stop: {}; median σ_d textured {:.3e}, textureless {:.3e}, repeating {:.3e}; \
         median |Δd|/σ_d (textured, vs truth, scale not aligned) {:.2}",
        opts.outlier_scale,
        opts.noise_scale,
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

/// The BA finds a minimum at least as good as the truth, and σ_d is larger on textureless
/// and on repeating surfaces than on textured ones.
fn check_common(o: &Outcome) {
    assert!(o.cost_final < o.cost_initial);
    assert!(
        o.cost_final < o.cost_truth,
        "final cost {} above the cost at the truth {}",
        o.cost_final,
        o.cost_truth
    );
    assert!(
        o.sigma[1] > 2.0 * o.sigma[0],
        "textureless σ_d {} vs textured {}",
        o.sigma[1],
        o.sigma[0]
    );
    assert!(
        o.sigma[2] > 1.3 * o.sigma[0],
        "repeating σ_d {} vs textured {}",
        o.sigma[2],
        o.sigma[0]
    );
}

/// The BA brought the trajectory error below `factor` × its initial value.
fn assert_ate_drop(o: &Outcome, factor: f64) {
    assert!(
        o.ate_after < factor * o.ate_before,
        "ATE {} -> {}",
        o.ate_before,
        o.ate_after
    );
}

#[test]
fn synth_tiny_as_exported() {
    // Measured (seed 1): ATE 8.65e-3 -> 1.14e-3 export units.
    let o = run(SynthOptions::new(Preset::Tiny, 1), 0.0);
    check_common(&o);
    assert_ate_drop(&o, 0.3);
}

#[test]
fn synth_small_as_exported() {
    // Measured (seed 1): ATE 8.49e-3 -> 2.06e-3 export units.
    let o = run(SynthOptions::new(Preset::Small, 1), 0.0);
    check_common(&o);
    assert_ate_drop(&o, 0.4);
}

#[test]
fn synth_tiny_perturbed_start() {
    // From a start perturbed further (±0.05 per tangent component) the BA returns to the
    // minimum it finds from the export (measured: 3.58e-2 -> 1.14e-3).
    let exported = run(SynthOptions::new(Preset::Tiny, 1), 0.0);
    let o = run(SynthOptions::new(Preset::Tiny, 1), 0.05);
    check_common(&o);
    assert_ate_drop(&o, 0.1);
    assert!(
        (o.cost_final - exported.cost_final).abs() < 0.01 * exported.cost_final,
        "final cost {} vs {} from the export",
        o.cost_final,
        exported.cost_final
    );
}

#[test]
fn synth_small_perturbed_start() {
    // Measured (seed 1): 3.08e-2 -> 2.06e-3.
    let o = run(SynthOptions::new(Preset::Small, 1), 0.03);
    check_common(&o);
    assert_ate_drop(&o, 0.2);
}
