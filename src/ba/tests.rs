use nalgebra::{Vector3, Vector6};

use super::linearize::{linearize, pixel_terms, EdgeGeom};
use super::schur::{apply_lm, build_reduced, BlockPattern};
use super::testutil::{full_normal_equations, random_problem, spd_solve};
use super::*;
use crate::geom::Se3;

fn rel_err(a: f64, b: f64) -> f64 {
    (a - b).abs() / a.abs().max(b.abs()).max(1e-300)
}

/// π as a function of the two poses and the inverse depth (for finite differences).
fn project(ti: &Se3, tj: &Se3, intr: &[f64; 4], u: f64, v: f64, d: f64) -> [f64; 2] {
    let g = EdgeGeom::new(ti, tj);
    pixel_terms(&g, intr, u, v, d, 0.0).unwrap().proj
}

#[test]
fn jacobians_match_central_differences() {
    let (export, truth) = random_problem(1, 3, 4, 5, 0.0, 0.0);
    let intr = export.intrinsics;
    let mut checked = 0;
    for (ti, tj) in [(0usize, 1usize), (2, 0), (1, 2)] {
        let pi = truth.poses[ti];
        let pj = truth.poses[tj];
        let g = EdgeGeom::new(&pi, &pj);
        for &(u, v, d) in &[(0.0, 0.0, 0.3), (3.0, 2.0, 0.45), (4.0, 1.0, 0.2)] {
            let pt = pixel_terms(&g, &intr, u, v, d, 0.0).unwrap();
            let h = 1e-6;
            for a in 0..6 {
                let mut xi = Vector6::zeros();
                xi[a] = h;
                // J_j: perturb T_j on the left.
                let pp = project(&pi, &pj.retract_left(&xi), &intr, u, v, d);
                let pm = project(&pi, &pj.retract_left(&-xi), &intr, u, v, d);
                // J_i = −J_j Adj(G): perturb T_i.
                let qp = project(&pi.retract_left(&xi), &pj, &intr, u, v, d);
                let qm = project(&pi.retract_left(&-xi), &pj, &intr, u, v, d);
                for c in 0..2 {
                    let fd_j = (pp[c] - pm[c]) / (2.0 * h);
                    assert!(
                        (fd_j - pt.jac_j[c][a]).abs() < 1e-5 * (1.0 + fd_j.abs()),
                        "J_j[{c}][{a}]: fd {fd_j} vs {}",
                        pt.jac_j[c][a]
                    );
                    let ji: f64 = -(0..6).map(|b| pt.jac_j[c][b] * g.adj[(b, a)]).sum::<f64>();
                    let fd_i = (qp[c] - qm[c]) / (2.0 * h);
                    assert!(
                        (fd_i - ji).abs() < 1e-5 * (1.0 + fd_i.abs()),
                        "J_i[{c}][{a}]: fd {fd_i} vs {ji}"
                    );
                    checked += 2;
                }
            }
            let h = 1e-7;
            let dp = project(&pi, &pj, &intr, u, v, d + h);
            let dm = project(&pi, &pj, &intr, u, v, d - h);
            for c in 0..2 {
                let fd = (dp[c] - dm[c]) / (2.0 * h);
                assert!(
                    (fd - pt.jac_d[c]).abs() < 1e-5 * (1.0 + fd.abs()),
                    "J_d[{c}]: fd {fd} vs {}",
                    pt.jac_d[c]
                );
                checked += 1;
            }
        }
    }
    assert_eq!(checked, 3 * 3 * (24 + 2));
}

#[test]
fn depth_guard_drops_points_behind() {
    let g = EdgeGeom::new(&Se3::identity(), &Se3::identity());
    let intr = [1.0, 1.0, 0.0, 0.0];
    assert!(pixel_terms(&g, &intr, 0.0, 0.0, 1.0, 0.25).is_some());
    // z of X_j = 1 for identity; a guard of 1.5 drops it, NaN depth too.
    assert!(pixel_terms(&g, &intr, 0.0, 0.0, 1.0, 1.5).is_none());
    let g2 = EdgeGeom::new(
        &Se3::identity(),
        &Se3::new(Default::default(), Vector3::new(0.0, 0.0, -2.0)),
    );
    assert!(pixel_terms(&g2, &intr, 0.0, 0.0, 1.0, 0.25).is_none());
}

/// The Schur solve (with LM on the reduced system) equals the dense solve of the full
/// normal equations with the same LM terms added to the pose diagonal.
fn check_schur_vs_dense(fix: usize, skip: bool) {
    let (export, _) = random_problem(7, 5, 6, 8, 0.3, 0.02);
    let params = BaParams {
        fix_poses: fix,
        skip_first_pose_backsub: skip,
        ..Default::default()
    };
    let state = BaState::from_export(&export);
    let graph = Graph::new(&export, fix).unwrap();
    let pat = BlockPattern::new(&graph, &export.ii, &export.jj);
    let mut lin = linearize(&export, &state, &params, &graph);
    let solver = LinearSolver::new(SolverChoice::Dense, &pat).unwrap();
    let Step { dxi, dd, .. } = gn_step(&mut lin, &graph, &pat, &solver, &export, &params).unwrap();

    let (mut h, g) = full_normal_equations(&export, &state, &params, &graph);
    let np = 6 * graph.free_kf.len();
    let hw = export.pixels();
    // Reduced diagonal from a dense Schur complement of the full matrix.
    let dim = h.nrows();
    let mut cinv_et = Vec::new();
    for x in np..dim {
        cinv_et.push(1.0 / h[(x, x)]);
    }
    let mut sdiag = vec![0.0; np];
    for (r, sd) in sdiag.iter_mut().enumerate() {
        let mut s = h[(r, r)];
        for x in np..dim {
            s -= h[(r, x)] * h[(r, x)] * cinv_et[x - np];
        }
        *sd = s;
    }
    for r in 0..np {
        h[(r, r)] += params.lm * sdiag[r] + params.ep;
    }
    let full = spd_solve(&h, &g);
    for r in 0..np {
        assert!(
            (full[r] - dxi[r]).abs() < 1e-8 * (1.0 + full[r].abs()),
            "Δξ[{r}]: {} vs {}",
            full[r],
            dxi[r]
        );
    }
    if !skip {
        for (f, d) in dd.iter().enumerate() {
            for p in 0..hw {
                let x = full[np + f * hw + p];
                assert!(
                    (x - d[p]).abs() < 1e-8 * (1.0 + x.abs()),
                    "Δd {x} vs {}",
                    d[p]
                );
            }
        }
    } else {
        // DROID quirk: Δd = C⁻¹ (b_d − Σ_{a ≠ 0} E_aᵀ Δξ_a).
        let mut x = full.clone();
        for v in x.iter_mut().take(6) {
            *v = 0.0;
        }
        let mut checked = 0;
        for (f, d) in dd.iter().enumerate() {
            for p in 0..hw {
                let row = np + f * hw + p;
                let mut s = g[row];
                for c in 0..np {
                    s -= h[(row, c)] * x[c];
                }
                let want = s / h[(row, row)];
                assert!((want - d[p]).abs() < 1e-8 * (1.0 + want.abs()));
                checked += 1;
            }
        }
        assert_eq!(checked, graph.frames.len() * hw);
    }
}

#[test]
fn schur_solve_equals_dense_full_solve() {
    check_schur_vs_dense(1, false);
    check_schur_vs_dense(2, false);
}

#[test]
fn skip_first_pose_quirk_matches_formula() {
    check_schur_vs_dense(1, true);
}

/// The reduced camera system `S` (with the LM terms) of `export` at its initial state, one
/// fixed pose, default parameters, and its block pattern.
fn reduced_system_at_start(export: &FrontendExport) -> (BlockPattern, super::schur::Reduced) {
    let params = BaParams::default();
    let state = BaState::from_export(export);
    let graph = Graph::new(export, 1).unwrap();
    let pat = BlockPattern::new(&graph, &export.ii, &export.jj);
    let mut lin = linearize(export, &state, &params, &graph);
    let mut red = build_reduced(&mut lin, &graph, &pat, &export.ii, &export.jj);
    apply_lm(&mut red, &pat, params.lm, params.ep);
    (pat, red)
}

#[test]
fn a_failed_factorisation_names_the_pose_whose_pivot_failed() {
    // Make one free pose's diagonal block of S negative definite: every solver must report a
    // pivot row of that pose (the sparse one works in its fill-reducing order, and faer's
    // simplicial factorisation counts from 1, its supernodal one from 0).
    use super::solve::SparseSystem;
    use faer::sparse::linalg::SupernodalThreshold;
    let (export, _) = random_problem(8, 16, 4, 5, 0.2, 0.02);
    let (pat, red) = reduced_system_at_start(&export);
    let dense = LinearSolver::new(SolverChoice::Dense, &pat).unwrap();
    let forced = [
        SupernodalThreshold::FORCE_SIMPLICIAL,
        SupernodalThreshold::FORCE_SUPERNODAL,
    ]
    .map(|t| SparseSystem::with_threshold(&pat, t).unwrap());
    for a in 0..pat.p {
        let mut bad = red.clone();
        bad.blocks[pat.index[&(a, a)]] = -nalgebra::Matrix6::identity() * 1e6;
        let pivot = dense.solve(&bad, &pat).unwrap_err();
        assert_eq!(pivot / 6, a, "dense: pivot {pivot}");
        for s in &forced {
            let mut x = bad.rhs.clone();
            let pivot = s.solve(&bad, &pat, &mut x).unwrap_err().pivot;
            assert_eq!(pivot / 6, a, "sparse: pivot {pivot} for pose {a}");
        }
    }
}

#[test]
fn sparse_and_dense_solvers_agree() {
    let (export, _) = random_problem(3, 6, 4, 5, 0.2, 0.02);
    let (pat, red) = reduced_system_at_start(&export);
    let dense = LinearSolver::new(SolverChoice::Dense, &pat).unwrap();
    let sparse = LinearSolver::new(SolverChoice::Sparse, &pat).unwrap();
    assert_eq!(sparse.name(), "sparse");
    let a = dense.solve(&red, &pat).unwrap();
    let b = sparse.solve(&red, &pat).unwrap();
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() < 1e-9 * (1.0 + x.abs()), "{x} vs {y}");
    }
    // Reusing the symbolic factorisation on a second iteration's values.
    let (s, _) = solve(
        &export,
        &BaParams {
            solver: SolverChoice::Sparse,
            max_iters: 3,
            rel_tol: 0.0,
            ..Default::default()
        },
        &mut |_, _| {},
    )
    .unwrap();
    let (d, _) = solve(
        &export,
        &BaParams {
            solver: SolverChoice::Dense,
            max_iters: 3,
            rel_tol: 0.0,
            ..Default::default()
        },
        &mut |_, _| {},
    )
    .unwrap();
    for (x, y) in s.disps.iter().zip(&d.disps) {
        assert!((x - y).abs() < 1e-8, "{x} vs {y}");
    }
}

#[test]
fn converges_to_truth_on_noise_free_data() {
    let (export, truth) = random_problem(11, 5, 6, 8, 0.0, 0.01);
    // Two fixed poses fix the gauge and the monocular scale.
    let mut export = export;
    export.poses[1] = truth.poses[1];
    let params = BaParams {
        fix_poses: 2,
        max_iters: 30,
        rel_tol: 1e-12,
        ..Default::default()
    };
    let mut seen = 0;
    let (state, report) = solve(&export, &params, &mut |_, _| seen += 1).unwrap();
    assert_eq!(seen, report.iterations.len());
    assert!(report.final_cost < 1e-6 * report.initial_cost, "{report:?}");
    for it in &report.iterations {
        assert!(it.cost_after <= it.cost_before);
    }
    for k in 0..export.n {
        let err = (state.poses[k].compose(&truth.poses[k].inverse()))
            .log()
            .norm();
        assert!(err < 1e-4, "pose {k} error {err}");
    }
    let mut worst = 0.0f64;
    for (a, b) in state.disps.iter().zip(&truth.disps) {
        worst = worst.max(rel_err(*a, *b));
    }
    assert!(worst < 1e-3, "worst inverse-depth relative error {worst}");
}

#[test]
fn noisy_problem_reduces_cost_and_reports() {
    let (export, truth) = random_problem(5, 6, 6, 8, 0.5, 0.03);
    let params = BaParams::default();
    let (_, report) = solve(&export, &params, &mut |_, _| {}).unwrap();
    // The noisy optimum is no worse than the truth (the noise floor).
    let graph = Graph::new(&export, 1).unwrap();
    let at_truth = super::linearize::cost_only(&export, &truth, &params, &graph);
    assert!(report.initial_cost > 1.4 * at_truth);
    assert!(report.final_cost < at_truth, "{report:?}");
    assert_eq!(report.free_poses, 5);
    assert_eq!(report.optimized_frames, 6);
    assert_eq!(report.fixed_frames, vec![0]);
    assert!(!report.iterations.is_empty());
    assert!(report.iterations[0].max_pose_step > 0.0);
    assert!(report.iterations[0].max_disp_step > 0.0);
}

#[test]
fn no_edges_is_an_error() {
    let (mut export, _) = random_problem(2, 3, 2, 3, 0.0, 0.0);
    export.ii.clear();
    export.jj.clear();
    export.e = 0;
    export.target.clear();
    export.weight.clear();
    let err = solve(&export, &BaParams::default(), &mut |_, _| {}).unwrap_err();
    assert!(matches!(err, BaError::NoEdges), "{err}");
}

/// Keeps only the edges for which `keep(i, j)` holds.
fn filter_edges(
    export: &mut crate::io::frontend::FrontendExport,
    keep: impl Fn(usize, usize) -> bool,
) {
    let hw2 = export.pixels() * 2;
    let mut ii = Vec::new();
    let mut jj = Vec::new();
    let mut t = Vec::new();
    let mut w = Vec::new();
    for e in 0..export.e {
        if keep(export.ii[e], export.jj[e]) {
            ii.push(export.ii[e]);
            jj.push(export.jj[e]);
            t.extend_from_slice(&export.target[e * hw2..(e + 1) * hw2]);
            w.extend_from_slice(&export.weight[e * hw2..(e + 1) * hw2]);
        }
    }
    export.e = ii.len();
    export.ii = ii;
    export.jj = jj;
    export.target = t;
    export.weight = w;
}

#[test]
fn isolated_keyframe_is_excluded_and_reported() {
    let (mut export, _) = random_problem(4, 5, 3, 4, 0.1, 0.01);
    filter_edges(&mut export, |i, j| i != 2 && j != 2);
    // 0-1, 1-3 (|1-3| = 2), 3-4 remain: connected without 2.
    let (state, report) = solve(&export, &BaParams::default(), &mut |_, _| {}).unwrap();
    assert_eq!(report.excluded_frames, vec![2]);
    assert!(report.warnings.iter().any(|w| w.contains("[2]")));
    assert_eq!(state.poses[2], export.poses[2]);
    let hw = export.pixels();
    for p in 0..hw {
        assert_eq!(state.disps[2 * hw + p], f64::from(export.disps[2 * hw + p]));
    }
    assert_eq!(report.free_poses, 3);
}

#[test]
fn disconnected_graph_is_an_error() {
    let (mut export, _) = random_problem(4, 6, 3, 4, 0.1, 0.01);
    filter_edges(&mut export, |i, j| (i < 3) == (j < 3));
    let err = solve(&export, &BaParams::default(), &mut |_, _| {}).unwrap_err();
    match err {
        BaError::Disconnected { components, firsts } => {
            assert_eq!(components, 2);
            assert_eq!(firsts, vec![0, 3]);
        }
        other => panic!("unexpected {other}"),
    }
}

#[test]
fn zero_weights_make_covariance_singular_but_ba_survives() {
    let (mut export, _) = random_problem(4, 4, 3, 4, 0.1, 0.01);
    for w in export.weight.iter_mut() {
        *w = 0.0;
    }
    // With LM's ep the reduced system stays positive definite: zero steps, converged.
    let (state, report) = solve(&export, &BaParams::default(), &mut |_, _| {}).unwrap();
    assert!(report.converged);
    assert_eq!(report.iterations[0].max_pose_step, 0.0);
    assert_eq!(state.poses, export.poses);
    assert!(report.unobserved_pixels > 0);
    // Without LM terms (covariance) S = 0 is not positive definite: a clear error.
    let err = crate::covariance::compute(&export, &state, &BaParams::default()).unwrap_err();
    assert!(matches!(err, BaError::NotPositiveDefinite { .. }), "{err}");
    // The same with LM terms switched off in the BA.
    let params = BaParams {
        lm: 0.0,
        ep: 0.0,
        ..Default::default()
    };
    let err = solve(&export, &params, &mut |_, _| {}).unwrap_err();
    assert!(
        matches!(
            err,
            BaError::NotPositiveDefinite {
                iteration: Some(0),
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn invalid_inputs_are_errors() {
    let (export, _) = random_problem(4, 3, 2, 3, 0.0, 0.0);
    let mut bad = export.clone();
    bad.jj[0] = bad.ii[0];
    assert!(matches!(
        solve(&bad, &BaParams::default(), &mut |_, _| {}),
        Err(BaError::InvalidInput { .. })
    ));
    let mut bad = export.clone();
    bad.ii[1] = 99;
    assert!(matches!(
        solve(&bad, &BaParams::default(), &mut |_, _| {}),
        Err(BaError::InvalidInput { .. })
    ));
    let mut bad = export.clone();
    bad.target.pop();
    assert!(matches!(
        solve(&bad, &BaParams::default(), &mut |_, _| {}),
        Err(BaError::InvalidInput { .. })
    ));
    let mut bad = export.clone();
    bad.disps[7] = f32::NAN;
    match solve(&bad, &BaParams::default(), &mut |_, _| {}) {
        Err(BaError::NonFinite { frame, .. }) => assert_eq!(frame, 7 / 6),
        other => panic!("unexpected {other:?}"),
    }
}

#[test]
fn results_do_not_depend_on_thread_count() {
    let (export, _) = random_problem(9, 6, 6, 8, 0.3, 0.02);
    let params = BaParams {
        max_iters: 4,
        ..Default::default()
    };
    let run = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| {
                let (s, r) = solve(&export, &params, &mut |_, _| {}).unwrap();
                let c = crate::covariance::compute(&export, &s, &params).unwrap();
                (s, r, c)
            })
    };
    let (s1, r1, c1) = run(1);
    let (s2, r2, c2) = run(2);
    assert_eq!(s1.poses, s2.poses);
    assert_eq!(s1.disps, s2.disps);
    assert_eq!(r1.final_cost.to_bits(), r2.final_cost.to_bits());
    assert_eq!(c1.pose_cov, c2.pose_cov);
    assert!(c1
        .disps_var
        .iter()
        .zip(&c2.disps_var)
        .all(|(a, b)| a.to_bits() == b.to_bits()));
}

#[test]
fn solve_with_covariance_equals_separate_calls() {
    let (export, _) = random_problem(13, 5, 4, 5, 0.3, 0.02);
    let params = BaParams::default();
    let (s1, r1) = solve(&export, &params, &mut |_, _| {}).unwrap();
    let c1 = crate::covariance::compute(&export, &s1, &params).unwrap();
    let (s2, r2, c2) = solve_with_covariance(&export, &params, &mut |_, _| {}).unwrap();
    assert_eq!(s1.poses, s2.poses);
    assert_eq!(r1.final_cost, r2.final_cost);
    assert_eq!(c1.pose_cov, c2.pose_cov);
    assert!(c1
        .disps_var
        .iter()
        .zip(&c2.disps_var)
        .all(|(a, b)| a.to_bits() == b.to_bits()));
    assert_eq!(c2.seconds_linearize, 0.0);
}

#[test]
fn gauge_is_the_first_active_keyframes() {
    let (mut export, _) = random_problem(17, 5, 3, 4, 0.1, 0.02);
    // Keyframe 0 touches no edge: the gauge moves to keyframes 1 and 2.
    filter_edges(&mut export, |i, j| i != 0 && j != 0);
    let params = BaParams {
        fix_poses: 2,
        ..Default::default()
    };
    let (state, report) = solve(&export, &params, &mut |_, _| {}).unwrap();
    assert_eq!(report.excluded_frames, vec![0]);
    assert_eq!(report.fixed_frames, vec![1, 2]);
    assert_eq!(report.free_poses, 2);
    assert_eq!(state.poses[1], export.poses[1]);
    assert_eq!(state.poses[2], export.poses[2]);
    assert_ne!(state.poses[3], export.poses[3]);
    let cov = crate::covariance::compute(&export, &state, &params).unwrap();
    assert!(cov.pose_cov[0].iter().all(|x| x.is_nan()));
    assert_eq!(cov.pose_cov[1], nalgebra::Matrix6::zeros());
    assert!(cov.pose_cov[3].trace() > 0.0);
    assert!(cov.disps_var[..export.pixels()].iter().all(|v| v.is_nan()));
}

#[test]
fn invalid_parameters_are_refused_by_name() {
    let (export, _) = random_problem(3, 6, 4, 5, 0.2, 0.02);
    for (field, p) in [
        (
            "eta_eps",
            BaParams {
                eta_eps: 0.0,
                eta_scale: 0.0,
                ..Default::default()
            },
        ),
        (
            "eta_scale",
            BaParams {
                eta_scale: -1.0,
                ..Default::default()
            },
        ),
        (
            "weight_scale",
            BaParams {
                weight_scale: f64::NAN,
                ..Default::default()
            },
        ),
        (
            "lm",
            BaParams {
                lm: -1e-5,
                ..Default::default()
            },
        ),
    ] {
        let e = solve(&export, &p, &mut |_, _| {}).unwrap_err();
        assert!(
            matches!(&e, BaError::InvalidInput { field: f, .. } if f == field),
            "{field}: {e}"
        );
        let state = BaState::from_export(&export);
        assert!(
            crate::covariance::compute(&export, &state, &p).is_err(),
            "{field}"
        );
    }
    assert!(BaParams::default().validate().is_ok());
}

/// Oracle for [`super::linearize::common_set_costs`]: with a guard that drops about half the
/// residuals, two different states keep different residual sets; the costs over the
/// residuals kept at both, and the counts of those kept at one only, equal a brute-force sum
/// over every residual.
#[test]
fn common_set_costs_equal_brute_force() {
    use rand::{Rng, SeedableRng};
    let (export, truth) = random_problem(9, 5, 6, 8, 0.3, 0.0);
    let params = BaParams {
        min_depth: 1.0,
        ..BaParams::default()
    };
    let graph = Graph::new(&export, 1).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let before = truth.clone();
    let mut after = truth.clone();
    for d in &mut after.disps {
        *d *= rng.random_range(0.6..1.6);
    }
    for pose in after.poses.iter_mut().skip(1) {
        let xi = Vector6::from_fn(|_, _| rng.random_range(-0.03..0.03));
        *pose = pose.retract_left(&xi);
    }
    let lin_b = linearize(&export, &before, &params, &graph);
    let lin_a = linearize(&export, &after, &params, &graph);
    let guarded_b: Vec<Vec<u32>> = lin_b.edges.iter().map(|e| e.guarded.clone()).collect();
    let got = super::linearize::common_set_costs(
        &export, &params, &before, lin_b.cost, &guarded_b, &after, &lin_a,
    );
    // Brute force over every residual pair with a positive weight.
    let hw = export.pixels();
    let cost_at = |s: &BaState, e: usize, p: usize| -> Option<f64> {
        let (i, j) = (export.ii[e], export.jj[e]);
        let q = (e * hw + p) * 2;
        let wx = params.weight_scale * f64::from(export.weight[q]);
        let wy = params.weight_scale * f64::from(export.weight[q + 1]);
        if !(wx > 0.0 || wy > 0.0) {
            return None;
        }
        let g = EdgeGeom::new(&s.poses[i], &s.poses[j]);
        let (u, v) = ((p % export.w) as f64, (p / export.w) as f64);
        pixel_terms(
            &g,
            &export.intrinsics,
            u,
            v,
            s.disps[i * hw + p],
            params.min_depth,
        )
        .map(|pt| {
            let rx = f64::from(export.target[q]) - pt.proj[0];
            let ry = f64::from(export.target[q + 1]) - pt.proj[1];
            0.5 * (wx * rx * rx + wy * ry * ry)
        })
    };
    let (mut cb, mut ca, mut dropped, mut restored, mut weighted) = (0.0, 0.0, 0, 0, 0);
    for e in 0..export.e {
        for p in 0..hw {
            let q = (e * hw + p) * 2;
            weighted += usize::from(export.weight[q] > 0.0 || export.weight[q + 1] > 0.0);
            match (cost_at(&before, e, p), cost_at(&after, e, p)) {
                (Some(b), Some(a)) => {
                    cb += b;
                    ca += a;
                }
                (Some(_), None) => dropped += 1,
                (None, Some(_)) => restored += 1,
                (None, None) => {}
            }
        }
    }
    // The test exercises both directions, and a kept set in between.
    assert!(
        dropped > 20 && restored > 20,
        "{dropped} dropped, {restored} restored"
    );
    assert!(dropped + restored < weighted / 2, "{weighted}");
    assert_eq!((got.dropped, got.restored), (dropped, restored));
    assert!(
        (got.cost_before - cb).abs() <= 1e-9 * cb,
        "{} vs {cb}",
        got.cost_before
    );
    assert!(
        (got.cost_after - ca).abs() <= 1e-9 * ca,
        "{} vs {ca}",
        got.cost_after
    );
    // With the same state on both sides nothing changes.
    let same = super::linearize::common_set_costs(
        &export, &params, &before, lin_b.cost, &guarded_b, &before, &lin_b,
    );
    assert_eq!((same.dropped, same.restored), (0, 0));
    assert_eq!(
        (same.cost_before, same.cost_after),
        (lin_b.cost, lin_b.cost)
    );
}

/// A step whose total cost falls only because it moved points in front of the depth guard
/// (their residuals stop counting) while the residuals kept at both states got worse is
/// refused: the BA returns the previous state. Such steps are searched for among small
/// problems with a strict guard; at least one must be found and every one refused.
#[test]
fn a_step_that_only_gains_by_dropping_residuals_is_refused() {
    let mut found = 0;
    for seed in 0..40u64 {
        let (export, _) = random_problem(seed, 4, 5, 6, 1.5, 0.08);
        let params = BaParams {
            min_depth: 0.98,
            max_iters: 8,
            ..BaParams::default()
        };
        let Ok((_, report)) = solve(&export, &params, &mut |_, _| {}) else {
            continue;
        };
        let Some(last) = report.iterations.last() else {
            continue;
        };
        if report.stop_reason.contains("kept at both states") {
            // Refused on the common set although the totals went down (or equal).
            if last.cost_after <= last.cost_before {
                assert!(last.guard_dropped > 0, "{report:?}");
                found += 1;
            }
            assert!(!report.converged);
            // The previous state is returned: its cost is the refused step's start.
            assert_eq!(report.final_cost, last.cost_before);
        }
    }
    assert!(found > 0, "no step gained only by dropping residuals");
}
