//! Dense bundle adjustment: DROID-SLAM's global BA re-solved on CPU.
//!
//! State: `cam_from_world` poses `T_k` (left perturbation `T ← Exp(ξ)·T`, `ξ = [τ, φ]`) and
//! per-pixel inverse depths `d_k(p)` of the coarse grid (export units⁻¹). The targets and
//! weights of the export are fixed, so the problem is a plain nonlinear least-squares
//! problem, iterated towards convergence with Gauss–Newton:
//!
//! 1. [`linearize`]: residuals `r = target − π(T_j T_i⁻¹ X_i)`, Jacobians,
//!    per-edge pose blocks and per-pixel depth terms (parallel, deterministic).
//! 2. [`schur`]: `C = Σ w J_d² + η`, `η = eta_scale·damping + eta_eps`;
//!    `S = H_pp − E C⁻¹ Eᵀ`, `rhs = g − E C⁻¹ b_d`.
//! 3. LM terms on the reduced system only, `S_ii ← S_ii (1 + lm) + ep`, and the solve
//!    ([`solve`](mod@self::solve): dense faer Cholesky for `6P ≤ 1200`, else sparse Cholesky
//!    with the symbolic factorisation reused).
//! 4. Back-substitution `Δd = C⁻¹ (b_d − Eᵀ Δξ)` over all free poses, retraction
//!    `T ← Exp(Δξ)·T`, `d ← max(d + Δd, min_disp)`.
//!
//! Stopping: after `max_iters` iterations, or when the relative cost decrease
//! `(cost_before − cost_after) / cost_before` falls below `rel_tol`. A step that *increases*
//! the cost is rejected (the previous state is returned) and the loop stops. Both costs are
//! taken over the residuals that the depth guard (`z ≥ min_depth` in camera j) keeps at
//! both states: the guard makes the objective discontinuous, and a step that moved points
//! in front of `min_depth` would otherwise be credited with the cost it stopped counting
//! (DROID applies no test at all). The report counts the residuals each step dropped and
//! brought back.
//!
//! Slow convergence: a pixel seen by few or low-weight residuals has `C ≈ η` and its depth
//! is damped, not anchored: η shrinks every step but adds no prior, so such depths creep for
//! hundreds of iterations while the cost barely changes. The report gives the largest depth
//! step of every iteration and a warning when it is still large at the end.
//!
//! Graph handling (see [`BaError`]): no edges is an error; a keyframe that no edge touches
//! is excluded (warning; its pose and depths are returned unchanged); a graph whose active
//! keyframes fall into several connected components is an error (each component would carry
//! its own free gauge); a non-finite update is an error naming the iteration and the frame; a
//! non-positive-definite reduced system is an error naming the frame of the failed pivot at
//! the first iteration, and at a later one refuses only its own step (the last sound state is
//! returned, with a warning).

#![allow(clippy::needless_range_loop)] // index loops mirror the equations

pub mod align;
pub mod linearize;
pub mod schur;
pub mod solve;

use std::time::Instant;

use nalgebra::Vector6;
use serde::Serialize;

use crate::geom::Se3;
use crate::io::frontend::FrontendExport;

use self::linearize::Linearization;
use self::schur::{BlockPattern, Reduced};
use self::solve::SparseSystem;

/// Which linear solver to use for the reduced camera system.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize)]
pub enum SolverChoice {
    /// Dense Cholesky when `6P ≤` [`solve::DENSE_MAX_DIM`], sparse otherwise. For the
    /// covariance: dense inverse when small, block selected inversion otherwise.
    #[default]
    Auto,
    /// Always dense (GN solve and covariance).
    Dense,
    /// Always sparse (GN solve with faer's sparse Cholesky; covariance by block selected
    /// inversion).
    Sparse,
}

/// Constants of the BA (DROID's global-BA defaults, each overridable).
#[derive(Clone, Debug, Serialize)]
pub struct BaParams {
    /// Information of a flow component = `weight_scale · weight` (1/coarse px²). 0.001.
    pub weight_scale: f64,
    /// Depth damping `η = eta_scale · damping + eta_eps` added to the depth diagonal. 0.2.
    pub eta_scale: f64,
    /// See `eta_scale`. 1e-7.
    pub eta_eps: f64,
    /// A residual is dropped when the third homogeneous component of `X_j` is below this
    /// (DROID's scale-free guard). 0.25.
    pub min_depth: f64,
    /// LM multiplicative term on the reduced diagonal. 1e-5.
    pub lm: f64,
    /// LM additive term on the reduced diagonal. 1e-2.
    pub ep: f64,
    /// Inverse depths are clamped to at least this after each update. 0.001.
    pub min_disp: f64,
    /// The first `fix_poses` active keyframes (lowest indices among those touched by an
    /// edge) are held fixed: the gauge. 1.
    pub fix_poses: usize,
    /// Maximum number of Gauss–Newton iterations. 20.
    pub max_iters: usize,
    /// Stop when the relative cost decrease falls below this. 1e-6.
    pub rel_tol: f64,
    /// DROID quirk: omit the first free pose from the depth back-substitution. false.
    pub skip_first_pose_backsub: bool,
    /// Linear solver.
    pub solver: SolverChoice,
}

impl Default for BaParams {
    fn default() -> Self {
        BaParams {
            weight_scale: 0.001,
            eta_scale: 0.2,
            eta_eps: 1e-7,
            min_depth: 0.25,
            lm: 1e-5,
            ep: 1e-2,
            min_disp: 0.001,
            fix_poses: 1,
            max_iters: 20,
            rel_tol: 1e-6,
            skip_first_pose_backsub: false,
            solver: SolverChoice::Auto,
        }
    }
}

/// The BA state: `cam_from_world` of every keyframe and the inverse depths `[N, h, w]`
/// (export units⁻¹, row-major). Frames the BA does not optimise keep their input values.
#[derive(Clone, Debug)]
pub struct BaState {
    /// `cam_from_world` per keyframe.
    pub poses: Vec<Se3>,
    /// Inverse depth per coarse pixel, `[N, h, w]`.
    pub disps: Vec<f64>,
}

impl BaState {
    /// The export's poses and inverse depths (the BA's starting point).
    pub fn from_export(export: &FrontendExport) -> Self {
        BaState {
            poses: export.poses.clone(),
            disps: export.disps.iter().map(|&d| f64::from(d)).collect(),
        }
    }
}

/// One Gauss–Newton iteration.
#[derive(Clone, Debug, Serialize)]
pub struct IterationReport {
    /// Cost `½ Σ w r²` at the start of the iteration.
    pub cost_before: f64,
    /// Cost at the updated state.
    pub cost_after: f64,
    /// Largest `‖Δξ‖` over the free poses (mixed units: translation + radians).
    pub max_pose_step: f64,
    /// Largest `|Δd|` over the optimised pixels (export units⁻¹, after clamping).
    pub max_disp_step: f64,
    /// Wall time of the iteration.
    pub seconds: f64,
    /// Of which: building the reduced system (Schur complement, LM terms).
    pub seconds_schur: f64,
    /// Of which: Cholesky solve, back-substitution and retraction.
    pub seconds_solve: f64,
    /// Of which: linearisation at the updated state (gives `cost_after`; reused by the
    /// next iteration).
    pub seconds_linearize: f64,
    /// Residual pairs the step made the depth guard drop (points moved in front of
    /// `min_depth`) and bring back. When either is non-zero the step is accepted on the costs
    /// over the residuals both states keep, not on the two totals (module docs).
    pub guard_dropped: usize,
    /// See `guard_dropped`.
    pub guard_restored: usize,
}

/// Above this weighted RMS residual of the input state (coarse pixels) the BA warns that the
/// export's conventions may be wrong (calibrated in docs/robustness.md).
pub const SUSPICIOUS_INITIAL_RMS_PX: f64 = 2.0;

/// Summary of a BA run.
#[derive(Clone, Debug, Serialize)]
pub struct BaReport {
    /// Every iteration, including a rejected last one.
    pub iterations: Vec<IterationReport>,
    /// True when the relative cost decrease fell below `rel_tol`.
    pub converged: bool,
    /// Why the loop stopped.
    pub stop_reason: String,
    /// `"dense"` or `"sparse"`.
    pub solver: String,
    /// Number of free poses P.
    pub free_poses: usize,
    /// Number of optimised depth maps (source frames of at least one edge).
    pub optimized_frames: usize,
    /// Non-fatal findings that may call for action (excluded keyframes, weakly observed
    /// pixels, refused steps…).
    pub warnings: Vec<String>,
    /// Information about the run that needs no action: inverse depths still moving at the
    /// last iteration (weakly observed depths damped by η creep for many iterations while
    /// the cost no longer changes; method.md §5).
    pub notes: Vec<String>,
    /// Cost of the input state.
    pub initial_cost: f64,
    /// Cost of the returned state.
    pub final_cost: f64,
    /// Weighted RMS residual `√(Σ w r² / Σ w)` of the input state, coarse pixels.
    pub initial_rms_px: Option<f64>,
    /// The same at the returned state.
    pub final_rms_px: Option<f64>,
    /// Keyframes held fixed (the gauge).
    pub fixed_frames: Vec<usize>,
    /// Keyframes that no edge touches (left out, returned unchanged).
    pub excluded_frames: Vec<usize>,
    /// Optimised pixels whose depth diagonal has no data term (only η).
    pub unobserved_pixels: usize,
    /// Edges with no residual of positive weight in front of the camera at the start (all
    /// their points behind the target camera, or no weight): they contribute nothing.
    pub dead_edges: Vec<usize>,
    /// The iteration whose reduced system was not positive definite, if any: its step was
    /// refused and the previous (last sound) state returned.
    pub indefinite_iteration: Option<usize>,
}

/// Errors of the BA and of the covariance.
#[derive(Debug, thiserror::Error)]
pub enum BaError {
    /// The export has no edges.
    #[error("bundle adjustment: the export has no edges (ii/jj are empty)")]
    NoEdges,
    /// Inconsistent sizes or indices in the in-memory export.
    #[error("bundle adjustment: invalid input `{field}`: {reason}")]
    InvalidInput {
        /// Tensor or field.
        field: String,
        /// What is wrong.
        reason: String,
    },
    /// The active keyframes form several connected components.
    #[error(
        "bundle adjustment: the edge graph is disconnected ({components} components; \
         first keyframes of each: {firsts:?}); each component would have a free gauge"
    )]
    Disconnected {
        /// Number of components.
        components: usize,
        /// Lowest keyframe of every component.
        firsts: Vec<usize>,
    },
    /// The (reduced) system is not positive definite.
    #[error(
        "{stage}: the reduced camera system is not positive definite \
         (pivot {pivot}, keyframe {frame}){}",
        iteration.map(|i| format!(" at iteration {i}")).unwrap_or_default()
    )]
    NotPositiveDefinite {
        /// `"bundle adjustment"` or `"covariance"`.
        stage: String,
        /// Iteration (0-based), when in the BA loop.
        iteration: Option<usize>,
        /// Scalar pivot in the (permuted, for the sparse solver) system.
        pivot: usize,
        /// Keyframe of that pivot (natural-order solvers) or of the first free pose.
        frame: usize,
    },
    /// A non-finite value appeared.
    #[error("bundle adjustment: non-finite {what} (keyframe {frame}){}",
        iteration.map(|i| format!(" at iteration {i}")).unwrap_or_default())]
    NonFinite {
        /// Which quantity.
        what: String,
        /// Keyframe concerned.
        frame: usize,
        /// Iteration, when in the loop.
        iteration: Option<usize>,
    },
}

/// One edge inside a source frame's group.
#[derive(Clone, Debug)]
pub(crate) struct EdgeSlot {
    /// Edge index.
    pub e: usize,
    /// Slot of pose `ii[e]` in `coupled` (None when fixed).
    pub slot_i: Option<usize>,
    /// Slot of pose `jj[e]` in `coupled` (None when fixed).
    pub slot_j: Option<usize>,
}

/// An optimised depth map: source frame k with its edges and coupled free poses.
#[derive(Clone, Debug)]
pub(crate) struct FrameGroup {
    /// Keyframe index.
    pub k: usize,
    /// `N(k)`: sorted free-pose indices coupled to depth map k.
    pub coupled: Vec<usize>,
    /// Edges with `ii[e] = k`, in edge order.
    pub edges: Vec<EdgeSlot>,
}

/// The fixed structure of the problem (depends only on the graph and `fix_poses`).
#[derive(Clone, Debug)]
pub(crate) struct Graph {
    /// Per keyframe: index among the free poses.
    pub free_index: Vec<Option<usize>>,
    /// Free pose index → keyframe.
    pub free_kf: Vec<usize>,
    /// Fixed keyframes.
    pub fixed_kf: Vec<usize>,
    /// Excluded keyframes (no edge).
    pub excluded: Vec<usize>,
    /// Optimised depth maps, ascending keyframe.
    pub frames: Vec<FrameGroup>,
    /// Per keyframe: position in `frames`.
    #[cfg_attr(not(test), allow(dead_code))]
    pub frame_pos: Vec<Option<usize>>,
    /// Per edge: part of the problem (always true today: every edge has two active ends).
    pub edge_used: Vec<bool>,
}

fn invalid(field: &str, reason: String) -> BaError {
    BaError::InvalidInput {
        field: field.to_string(),
        reason,
    }
}

impl BaParams {
    /// Checks the numeric parameters (the CLI checks its flags; this guards library callers):
    /// the information scale and the damping's scale positive, the other terms non-negative,
    /// all finite. A zero or negative `eta_scale`/`eta_eps` pair would leave pixels without
    /// information on the depth diagonal (a division by zero in the Schur complement).
    pub fn validate(&self) -> Result<(), BaError> {
        let check = |name: &str, v: f64, positive: bool| {
            let ok = v.is_finite() && if positive { v > 0.0 } else { v >= 0.0 };
            if ok {
                Ok(())
            } else {
                let need = if positive { "> 0" } else { "≥ 0" };
                Err(invalid(name, format!("{v} (must be finite and {need})")))
            }
        };
        check("weight_scale", self.weight_scale, true)?;
        check("eta_scale", self.eta_scale, false)?;
        check("eta_eps", self.eta_eps, true)?;
        check("min_depth", self.min_depth, false)?;
        check("lm", self.lm, false)?;
        check("ep", self.ep, false)?;
        check("min_disp", self.min_disp, true)?;
        check("rel_tol", self.rel_tol, false)
    }
}

/// Checks sizes, indices and finiteness of an in-memory export (the readers validate files;
/// this guards exports built in memory, e.g. by synth or tests).
pub(crate) fn validate(export: &FrontendExport) -> Result<(), BaError> {
    let (n, e) = (export.n, export.e);
    let hw = export
        .h
        .checked_mul(export.w)
        .ok_or_else(|| invalid("h, w", "overflow".into()))?;
    if e == 0 || export.ii.is_empty() {
        return Err(BaError::NoEdges);
    }
    let check_len = |field: &str, got: usize, want: Option<usize>| -> Result<(), BaError> {
        match want {
            Some(w) if w == got => Ok(()),
            Some(w) => Err(invalid(field, format!("length {got}, expected {w}"))),
            None => Err(invalid(field, "size overflow".into())),
        }
    };
    check_len("poses", export.poses.len(), Some(n))?;
    check_len("disps", export.disps.len(), n.checked_mul(hw))?;
    check_len("ii", export.ii.len(), Some(e))?;
    check_len("jj", export.jj.len(), Some(e))?;
    let ehw2 = e.checked_mul(hw).and_then(|x| x.checked_mul(2));
    check_len("target", export.target.len(), ehw2)?;
    check_len("weight", export.weight.len(), ehw2)?;
    if let Some(d) = &export.damping {
        check_len("damping", d.len(), n.checked_mul(hw))?;
        if let Some(q) = d.iter().position(|x| !x.is_finite() || *x < 0.0) {
            return Err(invalid(
                "damping",
                format!("non-finite or negative value at keyframe {}", q / hw.max(1)),
            ));
        }
    }
    let [fx, fy, cx, cy] = export.intrinsics;
    if !(fx > 0.0
        && fy > 0.0
        && fx.is_finite()
        && fy.is_finite()
        && cx.is_finite()
        && cy.is_finite())
    {
        return Err(invalid("intrinsics", format!("{:?}", export.intrinsics)));
    }
    for k in 0..e {
        let (i, j) = (export.ii[k], export.jj[k]);
        if i >= n || j >= n {
            return Err(invalid(
                "ii/jj",
                format!("edge {k} = ({i}, {j}) outside 0..{n}"),
            ));
        }
        if i == j {
            return Err(invalid(
                "ii/jj",
                format!("edge {k} is a self-edge ({i}, {i})"),
            ));
        }
    }
    for (k, p) in export.poses.iter().enumerate() {
        if !(p.translation.iter().all(|x| x.is_finite())
            && p.rotation.coords.iter().all(|x| x.is_finite()))
        {
            return Err(BaError::NonFinite {
                what: "input pose".into(),
                frame: k,
                iteration: None,
            });
        }
    }
    if let Some(q) = export.disps.iter().position(|x| !x.is_finite()) {
        return Err(BaError::NonFinite {
            what: "input inverse depth".into(),
            frame: q / hw.max(1),
            iteration: None,
        });
    }
    if let Some(q) = export
        .target
        .iter()
        .zip(export.weight.iter())
        .position(|(t, w)| !t.is_finite() || !w.is_finite() || *w < 0.0)
    {
        return Err(invalid(
            "target/weight",
            format!(
                "non-finite target or weight, or negative weight, at edge {}",
                q / (2 * hw).max(1)
            ),
        ));
    }
    Ok(())
}

impl Graph {
    /// Builds the structure: active/excluded keyframes, connectivity, gauge, groups.
    pub(crate) fn new(export: &FrontendExport, fix_poses: usize) -> Result<Graph, BaError> {
        let n = export.n;
        let mut active = vec![false; n];
        for e in 0..export.e {
            active[export.ii[e]] = true;
            active[export.jj[e]] = true;
        }
        // Connected components of the active keyframes (union–find).
        let mut parent: Vec<usize> = (0..n).collect();
        fn find(parent: &mut [usize], mut x: usize) -> usize {
            while parent[x] != x {
                parent[x] = parent[parent[x]];
                x = parent[x];
            }
            x
        }
        for e in 0..export.e {
            let a = find(&mut parent, export.ii[e]);
            let b = find(&mut parent, export.jj[e]);
            if a != b {
                parent[a.max(b)] = a.min(b);
            }
        }
        let mut firsts = Vec::new();
        for k in 0..n {
            if active[k] && find(&mut parent, k) == k {
                firsts.push(k);
            }
        }
        if firsts.len() > 1 {
            return Err(BaError::Disconnected {
                components: firsts.len(),
                firsts,
            });
        }
        let excluded: Vec<usize> = (0..n).filter(|&k| !active[k]).collect();
        let mut free_index = vec![None; n];
        let mut free_kf = Vec::new();
        let mut fixed_kf = Vec::new();
        for k in 0..n {
            if !active[k] {
                continue;
            }
            if fixed_kf.len() < fix_poses {
                fixed_kf.push(k);
            } else {
                free_index[k] = Some(free_kf.len());
                free_kf.push(k);
            }
        }
        let mut by_src: Vec<Vec<usize>> = vec![Vec::new(); n];
        for e in 0..export.e {
            by_src[export.ii[e]].push(e);
        }
        let mut frames = Vec::new();
        let mut frame_pos = vec![None; n];
        for k in 0..n {
            if by_src[k].is_empty() {
                continue;
            }
            let mut coupled: Vec<usize> = Vec::new();
            if let Some(a) = free_index[k] {
                coupled.push(a);
            }
            for &e in &by_src[k] {
                if let Some(b) = free_index[export.jj[e]] {
                    coupled.push(b);
                }
            }
            coupled.sort_unstable();
            coupled.dedup();
            let slot = |f: Option<usize>| f.and_then(|a| coupled.binary_search(&a).ok());
            let edges = by_src[k]
                .iter()
                .map(|&e| EdgeSlot {
                    e,
                    slot_i: slot(free_index[k]),
                    slot_j: slot(free_index[export.jj[e]]),
                })
                .collect();
            frame_pos[k] = Some(frames.len());
            frames.push(FrameGroup { k, coupled, edges });
        }
        Ok(Graph {
            free_index,
            free_kf,
            fixed_kf,
            excluded,
            frames,
            frame_pos,
            edge_used: vec![true; export.e],
        })
    }

    /// Keyframe of a scalar row of the reduced system (natural order).
    pub(crate) fn frame_of_row(&self, row: usize) -> usize {
        self.free_kf
            .get(row / 6)
            .or(self.free_kf.first())
            .copied()
            .unwrap_or(0)
    }
}

/// The linear solver chosen for a problem size.
pub(crate) fn use_dense(choice: SolverChoice, p: usize) -> bool {
    match choice {
        SolverChoice::Dense => true,
        SolverChoice::Sparse => false,
        SolverChoice::Auto => 6 * p <= solve::DENSE_MAX_DIM,
    }
}

/// A reduced-system solver keeping the reusable symbolic factorisation.
pub(crate) enum LinearSolver {
    Dense,
    Sparse(Box<SparseSystem>),
}

impl LinearSolver {
    pub(crate) fn new(choice: SolverChoice, pat: &BlockPattern) -> Result<Self, BaError> {
        if use_dense(choice, pat.p) || pat.p == 0 {
            Ok(LinearSolver::Dense)
        } else {
            SparseSystem::new(pat)
                .map(|s| LinearSolver::Sparse(Box::new(s)))
                .map_err(|reason| invalid("reduced system", reason))
        }
    }

    pub(crate) fn name(&self) -> &'static str {
        match self {
            LinearSolver::Dense => "dense",
            LinearSolver::Sparse(_) => "sparse",
        }
    }

    /// Solves `S x = rhs`; `Err(pivot)` when `S` is not positive definite.
    pub(crate) fn solve(&self, red: &Reduced, pat: &BlockPattern) -> Result<Vec<f64>, usize> {
        let mut x = red.rhs.clone();
        if pat.p == 0 {
            return Ok(x);
        }
        match self {
            LinearSolver::Dense => {
                let l = solve::dense_cholesky(red.to_dense(pat)).map_err(|e| e.pivot)?;
                solve::dense_solve(&l, &mut x);
            }
            LinearSolver::Sparse(s) => s.solve(red, pat, &mut x).map_err(|e| e.pivot)?,
        }
        Ok(x)
    }
}

/// The result of one Gauss–Newton step.
pub(crate) struct Step {
    /// `Δξ`, `6P`.
    pub dxi: Vec<f64>,
    /// `Δd` per frame group.
    pub dd: Vec<Vec<f64>>,
    /// Seconds of the Schur step.
    pub t_schur: f64,
    /// Seconds of the solve and back-substitution.
    pub t_solve: f64,
}

/// One Gauss–Newton step from a linearisation.
pub(crate) fn gn_step(
    lin: &mut Linearization,
    graph: &Graph,
    pat: &BlockPattern,
    solver: &LinearSolver,
    export: &FrontendExport,
    params: &BaParams,
) -> Result<Step, usize> {
    let t0 = Instant::now();
    let mut red = schur::build_reduced(lin, graph, pat, &export.ii, &export.jj);
    schur::apply_lm(&mut red, pat, params.lm, params.ep);
    let t_schur = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let dxi = solver.solve(&red, pat)?;
    let dd = schur::back_substitute(lin, graph, &dxi, params.skip_first_pose_backsub);
    Ok(Step {
        dxi,
        dd,
        t_schur,
        t_solve: t1.elapsed().as_secs_f64(),
    })
}

/// Applies an update: `T ← Exp(Δξ)·T` for free poses, `d ← max(d + Δd, min_disp)`.
/// Returns the new state and the largest pose / depth steps.
pub(crate) fn retract(
    state: &BaState,
    graph: &Graph,
    dxi: &[f64],
    dd: &[Vec<f64>],
    hw: usize,
    min_disp: f64,
) -> (BaState, f64, f64) {
    let mut next = state.clone();
    let mut max_pose = 0.0f64;
    for (a, &k) in graph.free_kf.iter().enumerate() {
        let xi = Vector6::from_column_slice(&dxi[6 * a..6 * a + 6]);
        max_pose = max_pose.max(xi.norm());
        next.poses[k] = state.poses[k].retract_left(&xi);
    }
    let mut max_disp = 0.0f64;
    for (fg, d) in graph.frames.iter().zip(dd) {
        let base = fg.k * hw;
        for p in 0..hw {
            let old = state.disps[base + p];
            let new = (old + d[p]).max(min_disp);
            max_disp = max_disp.max((new - old).abs());
            next.disps[base + p] = new;
        }
    }
    (next, max_pose, max_disp)
}

fn check_finite_step(
    graph: &Graph,
    dxi: &[f64],
    dd: &[Vec<f64>],
    iteration: usize,
) -> Result<(), BaError> {
    if let Some(q) = dxi.iter().position(|x| !x.is_finite()) {
        return Err(BaError::NonFinite {
            what: "pose update".into(),
            frame: graph.frame_of_row(q),
            iteration: Some(iteration),
        });
    }
    for (fg, d) in graph.frames.iter().zip(dd) {
        if d.iter().any(|x| !x.is_finite()) {
            return Err(BaError::NonFinite {
                what: "inverse-depth update".into(),
                frame: fg.k,
                iteration: Some(iteration),
            });
        }
    }
    Ok(())
}

/// Runs the dense BA from the export's poses and inverse depths.
///
/// `on_iter(k, report)` is called after every iteration `k` (0-based). Returns the final
/// state (all N keyframes; excluded or non-optimised parts unchanged) and the report.
pub fn solve(
    export: &FrontendExport,
    params: &BaParams,
    on_iter: &mut dyn FnMut(usize, &IterationReport),
) -> Result<(BaState, BaReport), BaError> {
    solve_impl(export, params, on_iter).map(|r| (r.state, r.report))
}

/// [`solve()`] followed by the covariance at the returned state
/// ([`crate::covariance::compute`]), reusing the BA's last linearisation, which was taken
/// exactly at that state (identical results, one linearisation less).
pub fn solve_with_covariance(
    export: &FrontendExport,
    params: &BaParams,
    on_iter: &mut dyn FnMut(usize, &IterationReport),
) -> Result<(BaState, BaReport, crate::covariance::Covariance), BaError> {
    let r = solve_impl(export, params, on_iter)?;
    let cov = crate::covariance::from_linearization(export, params, &r.graph, &r.pat, r.lin, None)?;
    Ok((r.state, r.report, cov))
}

/// Everything a BA run leaves behind.
struct SolveResult {
    state: BaState,
    report: BaReport,
    graph: Graph,
    pat: BlockPattern,
    /// Linearisation at `state` (unscaled).
    lin: Linearization,
}

fn solve_impl(
    export: &FrontendExport,
    params: &BaParams,
    on_iter: &mut dyn FnMut(usize, &IterationReport),
) -> Result<SolveResult, BaError> {
    params.validate()?;
    validate(export)?;
    let graph = Graph::new(export, params.fix_poses)?;
    let pat = BlockPattern::new(&graph, &export.ii, &export.jj);
    let solver = LinearSolver::new(params.solver, &pat)?;
    let hw = export.pixels();
    let mut warnings = Vec::new();
    if !graph.excluded.is_empty() {
        warnings.push(format!(
            "{} keyframe(s) with no edge in the graph the BA was given (isolated in the export, or cut off with a dropped component or dropped edges) were left out and returned unchanged: {:?}",
            graph.excluded.len(),
            graph.excluded
        ));
    }
    if params.fix_poses == 0 {
        warnings.push(
            "fix_poses = 0: the gauge is fixed only by the LM term ep (poses drift freely)".into(),
        );
    }
    if graph.free_kf.is_empty() {
        warnings.push("no free pose: only the inverse depths are optimised".into());
    }
    let mut state = BaState::from_export(export);
    let mut lin = linearize::linearize(export, &state, params, &graph);
    if !lin.cost.is_finite() {
        return Err(BaError::NonFinite {
            what: "initial cost".into(),
            frame: 0,
            iteration: None,
        });
    }
    let unobserved_pixels = lin.unobserved_pixels();
    if unobserved_pixels > 0 {
        warnings.push(format!(
            "{unobserved_pixels} optimised pixel(s) have no valid observation: their depth \
             is held only by the damping η and stays at its initial value"
        ));
    }
    let dead_edges: Vec<usize> = (0..export.e).filter(|&e| lin.edges[e].valid == 0).collect();
    if !dead_edges.is_empty() {
        warnings.push(format!(
            "{} edge(s) have no residual with a positive weight in front of the camera \
             (z ≥ min_depth) at the start: {:?}",
            dead_edges.len(),
            &dead_edges[..dead_edges.len().min(20)]
        ));
    }
    let initial_cost = lin.cost;
    let initial_rms_px = lin.weighted_rms();
    if let Some(rms) = initial_rms_px.filter(|&r| r > SUSPICIOUS_INITIAL_RMS_PX) {
        warnings.push(format!(
            "the flow targets disagree with the export's own poses and depths: weighted RMS \
             residual {rms:.3} coarse pixels at the start (a front end's converged state has \
             well below {SUSPICIOUS_INITIAL_RMS_PX}); check the export's conventions — target \
             in frame jj of edge ii → jj, intrinsics of the coarse grid (÷ 8), poses \
             cam_from_world, weight a confidence in [0, 1] (docs/formats.md)"
        ));
    }
    let mut iterations: Vec<IterationReport> = Vec::new();
    let mut converged = false;
    let mut stop_reason = format!("reached max_iters = {}", params.max_iters);
    let mut indefinite_iteration = None;
    for it in 0..params.max_iters {
        let t0 = Instant::now();
        let cost_before = lin.cost;
        let step = gn_step(&mut lin, &graph, &pat, &solver, export, params).map_err(|pivot| {
            BaError::NotPositiveDefinite {
                stage: "bundle adjustment".into(),
                iteration: Some(it),
                pivot,
                // Both solvers report the pivot as a row of S in the natural order.
                frame: graph.frame_of_row(pivot),
            }
        });
        let Step {
            dxi,
            dd,
            t_schur: seconds_schur,
            t_solve: seconds_solve,
        } = match step {
            Ok(s) => s,
            // After a sound iteration, an indefinite (numerically broken) system refuses
            // only its own step: the last sound state is returned.
            Err(e) if it > 0 => {
                stop_reason = format!("{e}; step refused, previous state returned");
                warnings.push(stop_reason.clone());
                indefinite_iteration = Some(it);
                lin = linearize::linearize(export, &state, params, &graph);
                break;
            }
            Err(e) => return Err(e),
        };
        check_finite_step(&graph, &dxi, &dd, it)?;
        let (next, max_pose_step, max_disp_step) =
            retract(&state, &graph, &dxi, &dd, hw, params.min_disp);
        let guarded_before: Vec<Vec<u32>> = lin
            .edges
            .iter_mut()
            .map(|e| std::mem::take(&mut e.guarded))
            .collect();
        drop(lin);
        let t_lin = Instant::now();
        let next_lin = linearize::linearize(export, &next, params, &graph);
        let seconds_linearize = t_lin.elapsed().as_secs_f64();
        let cost_after = next_lin.cost;
        let common = linearize::common_set_costs(
            export,
            params,
            &state,
            cost_before,
            &guarded_before,
            &next,
            &next_lin,
        );
        let rep = IterationReport {
            cost_before,
            cost_after,
            max_pose_step,
            max_disp_step,
            seconds: t0.elapsed().as_secs_f64(),
            seconds_schur,
            seconds_solve,
            seconds_linearize,
            guard_dropped: common.dropped,
            guard_restored: common.restored,
        };
        on_iter(it, &rep);
        iterations.push(rep);
        if !cost_after.is_finite() {
            return Err(BaError::NonFinite {
                what: "cost after update".into(),
                frame: 0,
                iteration: Some(it),
            });
        }
        // Over the residuals kept at both states (the totals when the guard kept the same).
        let (cb, ca) = (common.cost_before, common.cost_after);
        if ca > cb {
            stop_reason = if common.dropped + common.restored == 0 {
                format!(
                    "iteration {it} increased the cost ({cost_before:.6e} → {cost_after:.6e}); \
                     step rejected, previous state returned"
                )
            } else {
                format!(
                    "iteration {it} increased the cost of the residuals kept at both states \
                     ({cb:.6e} → {ca:.6e}; the step made the depth guard drop {} and bring \
                     back {} residual pair(s), total {cost_before:.6e} → {cost_after:.6e}); \
                     step rejected, previous state returned",
                    common.dropped, common.restored
                )
            };
            lin = linearize::linearize(export, &state, params, &graph);
            break;
        }
        state = next;
        lin = next_lin;
        let rel = if cb > 0.0 { (cb - ca) / cb } else { 0.0 };
        if rel < params.rel_tol {
            converged = true;
            stop_reason = format!(
                "relative cost decrease {rel:.3e} < rel_tol {:.1e} at iteration {it}",
                params.rel_tol
            );
            break;
        }
    }
    let mut notes = Vec::new();
    if let Some(last) = iterations.last() {
        if last.max_disp_step > 1e-3 {
            notes.push(format!(
                "inverse depths still moving at the last iteration (largest step {:.3e}): \
                 weakly observed depths are damped by η but have no prior and converge slowly",
                last.max_disp_step
            ));
        }
    }
    let report = BaReport {
        iterations,
        converged,
        stop_reason,
        solver: solver.name().to_string(),
        free_poses: graph.free_kf.len(),
        optimized_frames: graph.frames.len(),
        warnings,
        notes,
        initial_cost,
        final_cost: lin.cost,
        initial_rms_px,
        final_rms_px: lin.weighted_rms(),
        fixed_frames: graph.fixed_kf.clone(),
        excluded_frames: graph.excluded.clone(),
        unobserved_pixels,
        dead_edges,
        indefinite_iteration,
    };
    Ok(SolveResult {
        state,
        report,
        graph,
        pat,
        lin,
    })
}

#[cfg(test)]
pub(crate) mod testutil;

#[cfg(test)]
mod tests;

#[cfg(test)]
mod synth_tests;
