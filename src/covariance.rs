//! Marginal covariances of the poses and of every coarse inverse depth, at a BA state.
//!
//! The linearisation is taken exactly at the given state (the poses and depths the BA
//! returns). With the full Gauss–Newton Hessian (no LM terms; η on the depth diagonal; the
//! fixed poses removed, which is the gauge)
//!
//! ```text
//! H = [ H_pp  E ]      Σ = H⁻¹,   Σ_T := [Σ]_pp = S⁻¹,   S = H_pp − E C⁻¹ Eᵀ,
//!     [ Eᵀ    C ]      σ²_d(p) = [Σ]_dd(p) = 1/C(p) + (1/C(p)²) · e_pᵀ Σ_T e_p,
//! ```
//!
//! where `e_p` is pixel p's column of `E`. It touches only the poses `N(k)` of its frame k
//! (k itself if free, and the targets of k's edges), so only the blocks `N(k) × N(k)` of
//! `Σ_T` are needed. Per frame, with `M_k = E_k C^{-1/2}`, `Y = Σ_T|N(k) · M_k` is one GEMM
//! and `σ²_d(p) = (1 + m_pᵀ y_p) / C(p)`. The dense `F = L⁻¹ E C⁻¹` over all pixels is never
//! formed (NeRF-SLAM's approach; its code also multiplies by `L⁻¹` on the wrong side and
//! computes `diag(C⁻¹ Eᵀ L⁻¹ L⁻ᵀ E C⁻¹)`, whereas `S⁻¹ = (L Lᵀ)⁻¹ = L⁻ᵀ L⁻¹`).
//!
//! `Σ_T` blocks: for `6P ≤ 1200` (or [`crate::ba::SolverChoice::Dense`]) the full dense inverse via
//! faer's Cholesky; otherwise a block selected inversion (Takahashi recurrences on a 6×6-block
//! sparse Cholesky factor in AMD order), which gives exactly the blocks inside the factor's
//! pattern — a superset of every `N(k) × N(k)`.
//!
//! Units: pose covariances are in the tangent `[τ (export length units), φ (radians)]` of the
//! left perturbation `T_cw ← Exp(ξ)·T_cw`; inverse-depth variances in (export units⁻¹)².
//! Because the information is `0.001·weight`, absolute values are ~1000× those of unit-weight
//! residuals. With only one fixed pose the monocular scale direction is held only by η, and
//! it dominates the variances (all depths and translations move together along it).

#![allow(clippy::needless_range_loop)] // index loops mirror the equations

use std::time::Instant;

use faer::{Accum, Mat, Par};
use nalgebra::Matrix6;
use rayon::prelude::*;

use crate::ba::linearize::{linearize, Linearization};
use crate::ba::schur::{build_reduced, BlockPattern};
use crate::ba::solve::{dense_cholesky, dense_inverse, BlockCholesky};
#[cfg(test)]
use crate::ba::SolverChoice;
use crate::ba::{use_dense, validate, BaError, BaParams, BaState, Graph};
use crate::io::frontend::FrontendExport;

/// Marginal covariances at one state.
#[derive(Clone, Debug)]
pub struct Covariance {
    /// Per keyframe: the 6×6 marginal covariance of its pose (tangent `[τ, φ]`, left
    /// perturbation of `cam_from_world`); zeros for fixed poses; NaN for keyframes excluded
    /// from the BA (touched by no edge).
    pub pose_cov: Vec<Matrix6<f64>>,
    /// `[N, h, w]`: marginal variance of every coarse inverse depth ((export units⁻¹)²);
    /// NaN for frames whose depth is not optimised (not the source of any edge).
    pub disps_var: Vec<f64>,
    /// Wall time of the computation (linearisation included when [`compute`] did it).
    pub seconds: f64,
    /// Of which: the linearisation at the state (0 when reused from the BA, see
    /// [`crate::ba::solve_with_covariance`]).
    pub seconds_linearize: f64,
    /// Of which: Schur complement, factorisation and the blocks of `Σ_T`.
    pub seconds_inverse: f64,
    /// `"dense-inverse"` or `"selected-inversion"`.
    pub method: String,
    /// The a-posteriori variance of unit weight `σ̂₀² = rᵀ W r / (m − n) = 2 cost / (m − n)`
    /// at this state (`m` weighted residual components, `n` parameters: 6 per free pose and
    /// one per pixel with data); `None` when `m ≤ n`. The front end's weights are
    /// information only up to a scale (DROID's `0.001 · weight`), so `σ̂₀² · H⁻¹` is the
    /// covariance in physical units when the weights are proportional to the inverse noise
    /// variances. **Not applied** to `pose_cov` and `disps_var`, which stay in the front end's
    /// scale (the paper's bound is stated in it).
    pub variance_factor: Option<f64>,
    /// The redundancy `m − n`.
    pub redundancy: i64,
}

/// Covariances at `state`, with the structure-exploiting method chosen by `params.solver`.
pub fn compute(
    export: &FrontendExport,
    state: &BaState,
    params: &BaParams,
) -> Result<Covariance, BaError> {
    compute_with(export, state, params, None)
}

/// The same quantities with `Σ_T` from the full dense inverse of the reduced camera matrix
/// (reference for tests and the benchmark).
pub fn compute_dense_reference(
    export: &FrontendExport,
    state: &BaState,
    params: &BaParams,
) -> Result<Covariance, BaError> {
    compute_with(export, state, params, Some(true))
}

/// Blocks of `Σ_T = S⁻¹`.
enum SigmaT {
    Dense(Mat<f64>),
    Selected(crate::ba::solve::SelectedInverse),
}

impl SigmaT {
    fn block(&self, a: usize, b: usize) -> Option<Matrix6<f64>> {
        match self {
            SigmaT::Dense(z) => Some(Matrix6::from_fn(|r, c| z[(6 * a + r, 6 * b + c)])),
            SigmaT::Selected(s) => s.block(a, b),
        }
    }
}

fn compute_with(
    export: &FrontendExport,
    state: &BaState,
    params: &BaParams,
    force_dense: Option<bool>,
) -> Result<Covariance, BaError> {
    let t0 = Instant::now();
    params.validate()?;
    validate(export)?;
    let hw = export.pixels();
    if state.poses.len() != export.n || state.disps.len() != export.n * hw {
        return Err(BaError::InvalidInput {
            field: "state".into(),
            reason: format!(
                "{} poses / {} inverse depths for N = {}, h·w = {hw}",
                state.poses.len(),
                state.disps.len(),
                export.n
            ),
        });
    }
    let graph = Graph::new(export, params.fix_poses)?;
    let pat = BlockPattern::new(&graph, &export.ii, &export.jj);
    let lin = linearize(export, state, params, &graph);
    let seconds_linearize = t0.elapsed().as_secs_f64();
    let mut cov = from_linearization(export, params, &graph, &pat, lin, force_dense)?;
    cov.seconds_linearize = seconds_linearize;
    cov.seconds = t0.elapsed().as_secs_f64();
    Ok(cov)
}

/// The covariance from a linearisation taken at the state of interest (not yet scaled by
/// the Schur step). `seconds` covers only the work done here.
pub(crate) fn from_linearization(
    export: &FrontendExport,
    params: &BaParams,
    graph: &Graph,
    pat: &BlockPattern,
    mut lin: Linearization,
    force_dense: Option<bool>,
) -> Result<Covariance, BaError> {
    let t0 = Instant::now();
    let hw = export.pixels();
    let (variance_factor, redundancy) = variance_of_unit_weight(&lin, graph);
    let red = build_reduced(&mut lin, graph, pat, &export.ii, &export.jj);
    let dense = force_dense.unwrap_or_else(|| use_dense(params.solver, pat.p));
    let not_pd = |pivot: usize, frame: usize| BaError::NotPositiveDefinite {
        stage: "covariance".into(),
        iteration: None,
        pivot,
        frame,
    };
    let sigma = if pat.p == 0 {
        SigmaT::Dense(Mat::zeros(0, 0))
    } else if dense {
        let l = dense_cholesky(red.to_dense(pat))
            .map_err(|e| not_pd(e.pivot, graph.frame_of_row(e.pivot)))?;
        SigmaT::Dense(dense_inverse(&l))
    } else {
        let f = BlockCholesky::factor(&red, pat)
            .map_err(|e| not_pd(e.pivot, graph.frame_of_row(e.pivot)))?;
        SigmaT::Selected(f.selected_inverse())
    };
    let seconds_inverse = t0.elapsed().as_secs_f64();
    let method = if dense {
        "dense-inverse"
    } else {
        "selected-inversion"
    };
    let mut pose_cov = vec![Matrix6::<f64>::zeros(); export.n];
    for &k in &graph.excluded {
        pose_cov[k] = Matrix6::from_element(f64::NAN);
    }
    for (a, &k) in graph.free_kf.iter().enumerate() {
        pose_cov[k] = sigma
            .block(a, a)
            .unwrap_or_else(|| Matrix6::from_element(f64::NAN));
    }
    let per_frame: Vec<Result<Vec<f64>, BaError>> = graph
        .frames
        .par_iter()
        .zip(lin.frames.par_iter())
        .map(|(fg, fl)| {
            let n = fg.coupled.len();
            let mut sub = Mat::<f64>::zeros(6 * n, 6 * n);
            for (s, &a) in fg.coupled.iter().enumerate() {
                for (t, &b) in fg.coupled.iter().enumerate() {
                    let blk = sigma.block(a, b).ok_or_else(|| BaError::InvalidInput {
                        field: "covariance".into(),
                        reason: format!("block ({a}, {b}) outside the selected inverse"),
                    })?;
                    for r in 0..6 {
                        for c in 0..6 {
                            sub[(6 * s + r, 6 * t + c)] = blk[(r, c)];
                        }
                    }
                }
            }
            let mut y = Mat::<f64>::zeros(6 * n, hw);
            if n > 0 {
                faer::linalg::matmul::matmul(
                    y.as_mut(),
                    Accum::Replace,
                    sub.as_ref(),
                    fl.m.as_ref(),
                    1.0,
                    Par::Seq,
                );
            }
            Ok((0..hw)
                .map(|p| {
                    let m = fl.m.col(p);
                    let yc = y.col(p);
                    let mut q = 0.0;
                    for r in 0..6 * n {
                        q += m[r] * yc[r];
                    }
                    (1.0 + q) / fl.c[p]
                })
                .collect())
        })
        .collect();
    let mut disps_var = vec![f64::NAN; export.n * hw];
    for (fg, res) in graph.frames.iter().zip(per_frame) {
        let v = res?;
        disps_var[fg.k * hw..(fg.k + 1) * hw].copy_from_slice(&v);
    }
    Ok(Covariance {
        pose_cov,
        disps_var,
        seconds: t0.elapsed().as_secs_f64(),
        seconds_linearize: 0.0,
        seconds_inverse,
        method: method.to_string(),
        variance_factor,
        redundancy,
    })
}

/// `(σ̂₀², m − n)` of a linearisation: `σ̂₀² = 2 cost / (m − n)` with `m` the weighted
/// residual components and `n` the parameters the data determine: `6 P +` the pixels with a
/// data term (pixels held only by η are not estimated from the data and count in neither),
/// less the data's null space that the fixed poses leave — the monocular scale with one
/// fixed pose, the 6-DoF gauge and the scale with none (`n = rank J`; η holds those
/// directions, it does not measure them).
fn variance_of_unit_weight(lin: &Linearization, graph: &Graph) -> (Option<f64>, i64) {
    let m: usize = lin.edges.iter().map(|e| e.components).sum();
    let pixels: usize = lin.frames.iter().map(|f| f.c_data.len()).sum();
    let null_space = match graph.fixed_kf.len() {
        0 => 7,
        1 => 1,
        _ => 0,
    };
    let n = 6 * graph.free_kf.len() + pixels - lin.unobserved_pixels() - null_space;
    let redundancy = m as i64 - n as i64;
    let factor = (redundancy > 0).then(|| 2.0 * lin.cost / redundancy as f64);
    (factor, redundancy)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ba::testutil::{full_normal_equations, random_problem, spd_inverse};

    fn check_against_full_inverse(fix: usize, solver: SolverChoice, seed: u64) {
        let (export, _) = random_problem(seed, 6, 5, 7, 0.3, 0.02);
        let params = BaParams {
            fix_poses: fix,
            solver,
            ..Default::default()
        };
        let (state, _) = crate::ba::solve(&export, &params, &mut |_, _| {}).unwrap();
        let cov = compute(&export, &state, &params).unwrap();
        let expect_method = if solver == SolverChoice::Sparse {
            "selected-inversion"
        } else {
            "dense-inverse"
        };
        assert_eq!(cov.method, expect_method);
        let graph = Graph::new(&export, fix).unwrap();
        let (h, _) = full_normal_equations(&export, &state, &params, &graph);
        let z = spd_inverse(&h);
        let np = 6 * graph.free_kf.len();
        let hw = export.pixels();
        for k in 0..export.n {
            match graph.free_index[k] {
                None => assert_eq!(cov.pose_cov[k], Matrix6::zeros()),
                Some(a) => {
                    let scale = (0..6)
                        .map(|r| z[(6 * a + r, 6 * a + r)])
                        .fold(0.0, f64::max);
                    for r in 0..6 {
                        for c in 0..6 {
                            let want = z[(6 * a + r, 6 * a + c)];
                            let got = cov.pose_cov[k][(r, c)];
                            assert!(
                                (want - got).abs() <= 1e-6 * scale,
                                "pose {k} ({r},{c}): {got} vs {want}"
                            );
                        }
                        let want = z[(6 * a + r, 6 * a + r)];
                        let got = cov.pose_cov[k][(r, r)];
                        assert!((want - got).abs() <= 1e-6 * want.abs());
                    }
                }
            }
        }
        let mut n_checked = 0;
        for (f, fg) in graph.frames.iter().enumerate() {
            for p in 0..hw {
                let want = z[(np + f * hw + p, np + f * hw + p)];
                let got = cov.disps_var[fg.k * hw + p];
                assert!(
                    (want - got).abs() <= 1e-6 * want.abs(),
                    "frame {} pixel {p}: {got} vs {want}",
                    fg.k
                );
                n_checked += 1;
            }
        }
        assert_eq!(n_checked, export.n * hw);
    }

    /// Oracle: flow noise drawn with variance `s² / (weight_scale · w)` (the weights are the
    /// inverse noise variances up to the scale `s²`) gives `σ̂₀² ≈ s²`; the redundancy is the
    /// count of positive-weight components minus the parameters.
    #[test]
    fn variance_of_unit_weight_recovers_the_noise_scale() {
        use rand::{Rng, SeedableRng};
        let (mut export, truth) = random_problem(5, 8, 8, 10, 0.0, 0.0);
        let params = BaParams::default();
        let s = 0.004; // unit-weight std: 0.13 px at w = 1, 0.57 px at w = 0.05
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut weighted = 0usize;
        for (t, &w) in export.target.iter_mut().zip(&export.weight) {
            // Box–Muller.
            let (u1, u2): (f64, f64) = (rng.random_range(1e-12..1.0), rng.random());
            let g = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
            if w > 0.0 {
                weighted += 1;
                *t += (s / (params.weight_scale * w as f64).sqrt() * g) as f32;
            }
        }
        export.poses = truth.poses.clone();
        export.disps = truth.disps.iter().map(|&d| d as f32).collect();
        let (state, _) = crate::ba::solve(&export, &params, &mut |_, _| {}).unwrap();
        let cov = compute(&export, &state, &params).unwrap();
        // Every pixel of every frame is observed here; one fixed pose leaves the scale free.
        let n = 6 * 7 + 8 * 80 - 1;
        assert_eq!(cov.redundancy, weighted as i64 - n as i64);
        // Two fixed poses fix the scale too: one parameter more is determined by the data.
        let two = BaParams {
            fix_poses: 2,
            ..params
        };
        let cov2 = compute(&export, &state, &two).unwrap();
        assert_eq!(cov2.redundancy, weighted as i64 - (6 * 6 + 8 * 80) as i64);
        let f = cov.variance_factor.unwrap();
        // Redundancy ≈ 3 060: the estimate's relative std is √(2 / 3 060) ≈ 2.6 %.
        assert!(
            (f / (s * s) - 1.0).abs() < 0.1,
            "σ̂₀² = {f:e}, s² = {:e}",
            s * s
        );
    }

    #[test]
    fn matches_dense_inverse_of_full_hessian_one_fixed_pose() {
        check_against_full_inverse(1, SolverChoice::Dense, 21);
        check_against_full_inverse(1, SolverChoice::Sparse, 21);
    }

    #[test]
    fn matches_dense_inverse_of_full_hessian_several_fixed_poses() {
        check_against_full_inverse(2, SolverChoice::Dense, 22);
        check_against_full_inverse(2, SolverChoice::Sparse, 22);
        check_against_full_inverse(3, SolverChoice::Sparse, 23);
    }

    #[test]
    fn selected_inversion_equals_dense_reference() {
        let (export, _) = random_problem(31, 8, 3, 4, 0.2, 0.0);
        let params = BaParams {
            solver: SolverChoice::Sparse,
            ..Default::default()
        };
        let state = BaState::from_export(&export);
        let a = compute(&export, &state, &params).unwrap();
        let b = compute_dense_reference(&export, &state, &params).unwrap();
        assert_eq!(b.method, "dense-inverse");
        for (x, y) in a.disps_var.iter().zip(&b.disps_var) {
            assert!((x - y).abs() <= 1e-9 * y.abs(), "{x} vs {y}");
        }
        for (x, y) in a.pose_cov.iter().zip(&b.pose_cov) {
            assert!((x - y).norm() <= 1e-9 * y.norm().max(1e-300));
        }
    }

    #[test]
    fn target_only_frames_get_nan_variance() {
        let (mut export, _) = random_problem(41, 4, 3, 4, 0.2, 0.0);
        // Drop the edges out of frame 3: its depth is no longer optimised.
        let hw2 = export.pixels() * 2;
        let keep: Vec<usize> = (0..export.e).filter(|&e| export.ii[e] != 3).collect();
        export.target = keep
            .iter()
            .flat_map(|&e| export.target[e * hw2..(e + 1) * hw2].to_vec())
            .collect();
        export.weight = keep
            .iter()
            .flat_map(|&e| export.weight[e * hw2..(e + 1) * hw2].to_vec())
            .collect();
        export.ii = keep.iter().map(|&e| export.ii[e]).collect();
        export.jj = keep.iter().map(|&e| export.jj[e]).collect();
        export.e = keep.len();
        let state = BaState::from_export(&export);
        let cov = compute(&export, &state, &BaParams::default()).unwrap();
        let hw = export.pixels();
        assert!(cov.disps_var[3 * hw..].iter().all(|v| v.is_nan()));
        assert!(cov.disps_var[..3 * hw]
            .iter()
            .all(|v| v.is_finite() && *v > 0.0));
        assert!(cov.pose_cov[3].norm() > 0.0);
    }
}
