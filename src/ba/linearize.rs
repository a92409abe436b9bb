//! Residuals, Jacobians and the per-frame normal-equation blocks of the dense BA.
//!
//! For an edge `e = (i → j)` and coarse pixel `p = (u, v)` of frame `i` with inverse depth
//! `d` (export units⁻¹):
//!
//! ```text
//! X_i = ((u − cx)/fx, (v − cy)/fy, 1, d)            homogeneous point in camera i
//! G   = T_j · T_i⁻¹ = (R, t)                         cam_j_from_cam_i
//! X_j = (R·X_i[0:3] + t·d, d) = (x, y, z, h)
//! π   = (fx·x/z + cx, fy·y/z + cy)                   coarse pixels of frame j
//! r   = target − π                                    (coarse pixels)
//! ```
//!
//! The component `c ∈ {x, y}` carries the information `w_c = weight_scale · weight_c` and
//! is dropped (both components) when `z < min_depth`. The cost is `½ Σ w_c r_c²`.
//!
//! Jacobians of `π` (not of `r`) for the left perturbation `T ← Exp(ξ)·T`, `ξ = [τ, φ]`,
//! with `q = 1/z`:
//!
//! ```text
//! J_j(x) = fx·[h q, 0, −x h q², −x y q², 1 + x² q², −y q]
//! J_j(y) = fy·[0, h q, −y h q², −1 − y² q², x y q², x q]
//! J_i    = −J_j · Adj(G)
//! J_d(x) = fx·(t_x q − t_z x q²),   J_d(y) = fy·(t_y q − t_z y q²)
//! ```
//!
//! Gauss–Newton for `min ½ Σ w (r − J Δ)²` gives `(Jᵀ W J) Δ = Jᵀ W r` and the update
//! `x ← x ⊕ Δ`.
//!
//! Accumulation trick: because `Adj(G)` is constant over an edge, only the `J_j` blocks are
//! summed over pixels (`H_jj = Σ J_jᵀ W J_j`, `g_j = Σ J_jᵀ W r`, `e_j(p) = Σ_c w_c J_jᵀ J_d`);
//! the others follow as `H_ii = Adjᵀ H_jj Adj`, `H_ij = −Adjᵀ H_jj`, `g_i = −Adjᵀ g_j`,
//! `e_i(p) = −Adjᵀ e_j(p)`.

use faer::prelude::ReborrowMut;
use faer::Mat;
use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};
use rayon::prelude::*;

use super::{BaParams, BaState, Graph};
use crate::io::frontend::FrontendExport;

/// The per-pixel linearisation of one residual pair (both flow components).
#[derive(Clone, Copy, Debug)]
pub(crate) struct PixelTerms {
    /// Predicted coarse coordinates `π(X_j)` in frame j.
    pub proj: [f64; 2],
    /// `∂π/∂ξ_j`, rows x and y, tangent `[τ, φ]`.
    pub jac_j: [[f64; 6]; 2],
    /// `∂π/∂d_i`.
    pub jac_d: [f64; 2],
}

/// Relative transform of an edge, as plain matrices for the inner loop.
#[derive(Clone, Copy, Debug)]
pub(crate) struct EdgeGeom {
    pub rot: Matrix3<f64>,
    pub trans: Vector3<f64>,
    /// `Adj(G)` for tangent order `[τ, φ]`.
    pub adj: Matrix6<f64>,
}

impl EdgeGeom {
    /// `G = T_j · T_i⁻¹` from the two `cam_from_world` poses.
    pub fn new(pose_i: &crate::geom::Se3, pose_j: &crate::geom::Se3) -> Self {
        let g = pose_j.compose(&pose_i.inverse());
        EdgeGeom {
            rot: g.rotation_matrix(),
            trans: g.translation,
            adj: g.adjoint(),
        }
    }
}

/// Projects coarse pixel `(u, v)` with inverse depth `d` through `G`; `None` when the guard
/// `z < min_depth` drops the residual. `intr = [fx, fy, cx, cy]` (coarse pixels).
#[inline]
pub(crate) fn pixel_terms(
    g: &EdgeGeom,
    intr: &[f64; 4],
    u: f64,
    v: f64,
    d: f64,
    min_depth: f64,
) -> Option<PixelTerms> {
    let [fx, fy, cx, cy] = *intr;
    pixel_terms_n(g, intr, (u - cx) / fx, (v - cy) / fy, d, min_depth)
}

/// Normal-equation contributions of one edge that concern only poses.
#[derive(Clone, Debug)]
pub(crate) struct EdgeLin {
    /// `H_jj = Σ J_jᵀ W J_j`.
    pub hjj: Matrix6<f64>,
    /// `g_j = Σ J_jᵀ W r`.
    pub gj: Vector6<f64>,
    /// `Adj(G)`.
    pub adj: Matrix6<f64>,
    /// `½ Σ w r²` of this edge.
    pub cost: f64,
    /// Residual pairs kept by the depth guard with a positive weight.
    pub valid: usize,
    /// Of their components, those with a positive weight (the observations `m` counts).
    pub components: usize,
    /// `Σ w` over those components (for the weighted RMS residual).
    pub wsum: f64,
    /// Pixels (ascending) with a positive weight whose residual the depth guard dropped at
    /// this state, so that an iteration can compare costs over the residuals both states
    /// keep ([`common_set_costs`]).
    pub guarded: Vec<u32>,
}

/// Everything the linearisation produces for one optimised depth map (source frame k).
#[derive(Clone, Debug)]
pub(crate) struct FrameLin {
    /// `E_k`: `6·|N(k)| × hw`, column p = stacked `Σ_c w_c J_aᵀ J_d` for the coupled free
    /// poses `a ∈ N(k)` (order of `Graph::frames[..].coupled`). The Schur step scales it in
    /// place by `C^{-1/2}` (see [`FrameLin::scaled`]).
    pub m: Mat<f64>,
    /// Whether `m` has already been scaled by `C^{-1/2}` column-wise.
    pub scaled: bool,
    /// Depth diagonal `C(p) = Σ_e Σ_c w_c J_d² + η(p)`.
    pub c: Vec<f64>,
    /// Data part of `C` (without η), used for reporting weakly observed pixels.
    pub c_data: Vec<f64>,
    /// `b_d(p) = Σ_e Σ_c w_c r_c J_d`.
    pub b: Vec<f64>,
}

/// The linearised problem at one state.
#[derive(Clone, Debug)]
pub(crate) struct Linearization {
    /// One entry per edge (index = edge index); edges of excluded frames have zeros.
    pub edges: Vec<EdgeLin>,
    /// One entry per optimised depth map, in the order of `Graph::frames`.
    pub frames: Vec<FrameLin>,
    /// Total cost `½ Σ w r²`.
    pub cost: f64,
}

impl Linearization {
    /// The weighted RMS residual `√(Σ w r² / Σ w)` (coarse pixels; independent of the
    /// weight scale), `None` without a weighted residual.
    pub fn weighted_rms(&self) -> Option<f64> {
        let wsum: f64 = self.edges.iter().map(|e| e.wsum).sum();
        (wsum > 0.0).then(|| (2.0 * self.cost / wsum).sqrt())
    }

    /// Optimised pixels whose depth diagonal has no data term (held only by η).
    pub fn unobserved_pixels(&self) -> usize {
        self.frames
            .iter()
            .map(|f| f.c_data.iter().filter(|&&c| c <= 0.0).count())
            .sum()
    }
}

/// `η(p) = eta_scale · damping(k, p) + eta_eps`.
#[inline]
pub(crate) fn eta(export: &FrontendExport, params: &BaParams, k: usize, p: usize) -> f64 {
    params.eta_scale * f64::from(export.damping_at(k, p)) + params.eta_eps
}

/// Linearises all edges at `state`. Parallel over source frames (each frame handles its own
/// edges in edge order, so the pixel sums need no cross-thread reduction and the result is
/// bit-identical for any thread count).
pub(crate) fn linearize(
    export: &FrontendExport,
    state: &BaState,
    params: &BaParams,
    graph: &Graph,
) -> Linearization {
    let hw = export.pixels();
    let results: Vec<(FrameLin, Vec<(usize, EdgeLin)>)> = graph
        .frames
        .par_iter()
        .map(|fg| {
            let k = fg.k;
            let n_rows = 6 * fg.coupled.len();
            let mut m = Mat::<f64>::zeros(n_rows, hw);
            let mut c_data = vec![0.0; hw];
            let mut b = vec![0.0; hw];
            let mut edges = Vec::with_capacity(fg.edges.len());
            let mut scratch = EdgeScratch::new(export);
            for es in &fg.edges {
                let lin = linearize_edge(
                    export,
                    state,
                    params,
                    es,
                    &mut m,
                    &mut c_data,
                    &mut b,
                    &mut scratch,
                );
                edges.push((es.e, lin));
            }
            let c = (0..hw)
                .map(|p| c_data[p] + eta(export, params, k, p))
                .collect();
            (
                FrameLin {
                    m,
                    scaled: false,
                    c,
                    c_data,
                    b,
                },
                edges,
            )
        })
        .collect();
    let mut edges = vec![
        EdgeLin {
            hjj: Matrix6::zeros(),
            gj: Vector6::zeros(),
            adj: Matrix6::identity(),
            cost: 0.0,
            valid: 0,
            components: 0,
            wsum: 0.0,
            guarded: Vec::new(),
        };
        export.e
    ];
    let mut frames = Vec::with_capacity(results.len());
    for (fl, el) in results {
        frames.push(fl);
        for (e, lin) in el {
            edges[e] = lin;
        }
    }
    // Sum in edge order: deterministic.
    let cost = edges.iter().map(|e| e.cost).sum();
    Linearization {
        edges,
        frames,
        cost,
    }
}

/// Per-task scratch buffers reused across the edges of a frame.
pub(crate) struct EdgeScratch {
    /// `e_j(p)` columns, `6 × hw` column-major (`ej[6p + x]`).
    ej: Vec<f64>,
    /// `J_j(c)` rows of the valid residuals, row-major `[rows, 6]`.
    a: Vec<f64>,
    /// `w_c · J_j(c)`, same layout.
    aw: Vec<f64>,
    /// Normalised coordinates `((u − cx)/fx, (v − cy)/fy)` of every pixel.
    xy: Vec<[f64; 2]>,
}

impl EdgeScratch {
    pub(crate) fn new(export: &FrontendExport) -> Self {
        let hw = export.pixels();
        let [fx, fy, cx, cy] = export.intrinsics;
        let xy = (0..hw)
            .map(|p| {
                let (v, u) = ((p / export.w) as f64, (p % export.w) as f64);
                [(u - cx) / fx, (v - cy) / fy]
            })
            .collect();
        EdgeScratch {
            ej: vec![0.0; 6 * hw],
            a: vec![0.0; 12 * hw],
            aw: vec![0.0; 12 * hw],
            xy,
        }
    }
}

/// [`pixel_terms`] from precomputed normalised coordinates `(xn, yn)`.
#[inline(always)]
fn pixel_terms_n(
    g: &EdgeGeom,
    intr: &[f64; 4],
    xn: f64,
    yn: f64,
    d: f64,
    min_depth: f64,
) -> Option<PixelTerms> {
    let [fx, fy, cx, cy] = *intr;
    let r = &g.rot;
    let t = &g.trans;
    let x = r[(0, 0)] * xn + r[(0, 1)] * yn + r[(0, 2)] + t.x * d;
    let y = r[(1, 0)] * xn + r[(1, 1)] * yn + r[(1, 2)] + t.y * d;
    let z = r[(2, 0)] * xn + r[(2, 1)] * yn + r[(2, 2)] + t.z * d;
    if z.is_nan() || z < min_depth {
        return None;
    }
    let h = d;
    let q = 1.0 / z;
    let q2 = q * q;
    Some(PixelTerms {
        proj: [fx * x * q + cx, fy * y * q + cy],
        jac_j: [
            [
                fx * h * q,
                0.0,
                -fx * x * h * q2,
                -fx * x * y * q2,
                fx * (1.0 + x * x * q2),
                -fx * y * q,
            ],
            [
                0.0,
                fy * h * q,
                -fy * y * h * q2,
                -fy * (1.0 + y * y * q2),
                fy * x * y * q2,
                fy * x * q,
            ],
        ],
        jac_d: [fx * (t.x * q - t.z * x * q2), fy * (t.y * q - t.z * y * q2)],
    })
}

/// One edge: accumulates `H_jj`, `g_j`, cost, and the per-pixel `E`, `C`, `b_d` of frame i.
///
/// `H_jj = Aᵀ(W A)` with `A` the Jacobian rows (one GEMM), and the pose-i rows of
/// `E` as `−Adjᵀ · [e_j(p)]_p` (one 6×6 × 6×hw GEMM).
#[allow(clippy::too_many_arguments)]
fn linearize_edge(
    export: &FrontendExport,
    state: &BaState,
    params: &BaParams,
    es: &super::EdgeSlot,
    m: &mut Mat<f64>,
    c_data: &mut [f64],
    b: &mut [f64],
    scratch: &mut EdgeScratch,
) -> EdgeLin {
    let hw = export.pixels();
    let e = es.e;
    let i = export.ii[e];
    let j = export.jj[e];
    let geom = EdgeGeom::new(&state.poses[i], &state.poses[j]);
    let intr = export.intrinsics;
    let mut gj = [0.0f64; 6];
    let mut cost = 0.0;
    let mut valid = 0usize;
    let mut components = 0usize;
    let mut wsum = 0.0f64;
    let mut guarded = Vec::new();
    let mut rows = 0usize;
    let disps = &state.disps[i * hw..(i + 1) * hw];
    let base = e * hw * 2;
    let tgt = &export.target[base..base + 2 * hw];
    let wgt = &export.weight[base..base + 2 * hw];
    let EdgeScratch { ej, a, aw, xy } = scratch;
    let ws = params.weight_scale;
    for (p, ((((col, tw), wp), &d), &[xn, yn])) in ej
        .chunks_exact_mut(6)
        .zip(tgt.chunks_exact(2))
        .zip(wgt.chunks_exact(2))
        .zip(disps.iter())
        .zip(xy.iter())
        .enumerate()
    {
        let wx = ws * f64::from(wp[0]);
        let wy = ws * f64::from(wp[1]);
        let weighted = wx > 0.0 || wy > 0.0;
        let terms = if weighted {
            pixel_terms_n(&geom, &intr, xn, yn, d, params.min_depth)
        } else {
            None
        };
        let Some(pt) = terms else {
            if weighted {
                guarded.push(p as u32);
            }
            col.fill(0.0);
            continue;
        };
        valid += 1;
        components += usize::from(wx > 0.0) + usize::from(wy > 0.0);
        wsum += wx.max(0.0) + wy.max(0.0);
        let rx = f64::from(tw[0]) - pt.proj[0];
        let ry = f64::from(tw[1]) - pt.proj[1];
        cost += 0.5 * (wx * rx * rx + wy * ry * ry);
        let jx = &pt.jac_j[0];
        let jy = &pt.jac_j[1];
        let [dx, dy] = pt.jac_d;
        c_data[p] += wx * dx * dx + wy * dy * dy;
        b[p] += wx * rx * dx + wy * ry * dy;
        let (wxd, wyd, wxr, wyr) = (wx * dx, wy * dy, wx * rx, wy * ry);
        let arow = &mut a[6 * rows..6 * rows + 12];
        let awrow = &mut aw[6 * rows..6 * rows + 12];
        for x in 0..6 {
            col[x] = wxd * jx[x] + wyd * jy[x];
            gj[x] += wxr * jx[x] + wyr * jy[x];
            arow[x] = jx[x];
            arow[6 + x] = jy[x];
            awrow[x] = wx * jx[x];
            awrow[6 + x] = wy * jy[x];
        }
        rows += 2;
    }
    let ej = faer::MatRef::from_column_major_slice(&ej[..], 6, hw);
    let mut hm = Mat::<f64>::zeros(6, 6);
    if rows > 0 {
        let av = faer::MatRef::from_row_major_slice(&a[..6 * rows], rows, 6);
        let awv = faer::MatRef::from_row_major_slice(&aw[..6 * rows], rows, 6);
        faer::linalg::matmul::matmul(
            hm.as_mut(),
            faer::Accum::Replace,
            av.transpose(),
            awv,
            1.0,
            faer::Par::Seq,
        );
    }
    if let Some(sj) = es.slot_j {
        let mut dst = m.as_mut().subrows_mut(6 * sj, 6);
        for p in 0..hw {
            let src = ej.col(p);
            let mut d = dst.rb_mut().col_mut(p);
            for x in 0..6 {
                d[x] += src[x];
            }
        }
    }
    if let Some(si) = es.slot_i {
        let neg_adj_t = Mat::<f64>::from_fn(6, 6, |r, c| -geom.adj[(c, r)]);
        faer::linalg::matmul::matmul(
            m.as_mut().subrows_mut(6 * si, 6),
            faer::Accum::Add,
            neg_adj_t.as_ref(),
            ej,
            1.0,
            faer::Par::Seq,
        );
    }
    EdgeLin {
        hjj: Matrix6::from_fn(|r, c| 0.5 * (hm[(r, c)] + hm[(c, r)])),
        gj: Vector6::from_column_slice(&gj),
        adj: geom.adj,
        cost,
        valid,
        components,
        wsum,
        guarded,
    }
}

/// `½ (w_x r_x² + w_y r_y²)` of pixel `p` of edge `e` (geometry `geom` of its two poses at
/// `state`); 0 if the guard drops it.
fn residual_cost(
    export: &FrontendExport,
    state: &BaState,
    params: &BaParams,
    geom: &EdgeGeom,
    e: usize,
    p: usize,
) -> f64 {
    let hw = export.pixels();
    let q = (e * hw + p) * 2;
    let (u, v) = ((p % export.w) as f64, (p / export.w) as f64);
    let d = state.disps[export.ii[e] * hw + p];
    pixel_terms(geom, &export.intrinsics, u, v, d, params.min_depth).map_or(0.0, |pt| {
        let wx = params.weight_scale * f64::from(export.weight[q]);
        let wy = params.weight_scale * f64::from(export.weight[q + 1]);
        let rx = f64::from(export.target[q]) - pt.proj[0];
        let ry = f64::from(export.target[q + 1]) - pt.proj[1];
        0.5 * (wx * rx * rx + wy * ry * ry)
    })
}

/// The geometry of edge `e` at `state`.
fn edge_geom(export: &FrontendExport, state: &BaState, e: usize) -> EdgeGeom {
    EdgeGeom::new(&state.poses[export.ii[e]], &state.poses[export.jj[e]])
}

/// How a step changed the set of residuals the depth guard keeps, and the costs over the
/// residuals kept at both states.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct CommonSet {
    /// Cost at the state before the step, without the residuals the step made the guard drop.
    pub cost_before: f64,
    /// Cost at the state after the step, without the residuals the step brought back.
    pub cost_after: f64,
    /// Residual pairs dropped by the step (kept before, guarded after).
    pub dropped: usize,
    /// Residual pairs brought back by the step (guarded before, kept after).
    pub restored: usize,
}

/// The costs `½ Σ w r²` before and after a step over the residuals that the depth guard
/// keeps at **both** states. The guard is a discontinuity of the objective: a step that
/// moves points in front of `min_depth` removes their residuals, so comparing the two total
/// costs would credit the step with the cost it merely stopped counting. `guarded_before`
/// is [`EdgeLin::guarded`] of every edge at `before`; `after` is the linearisation at `after`.
pub(crate) fn common_set_costs(
    export: &FrontendExport,
    params: &BaParams,
    before: &BaState,
    cost_before: f64,
    guarded_before: &[Vec<u32>],
    after: &BaState,
    lin_after: &Linearization,
) -> CommonSet {
    let mut out = CommonSet {
        cost_before,
        cost_after: lin_after.cost,
        ..CommonSet::default()
    };
    for (e, (gb, el)) in guarded_before.iter().zip(&lin_after.edges).enumerate() {
        let ga = &el.guarded;
        if gb == ga {
            continue;
        }
        let (g_before, g_after) = (edge_geom(export, before, e), edge_geom(export, after, e));
        // Both ascending: a merge gives the pixels in one list only.
        let (mut x, mut y) = (0, 0);
        while x < gb.len() || y < ga.len() {
            let (a, b) = (gb.get(x).copied(), ga.get(y).copied());
            if a.is_some() && a == b {
                x += 1;
                y += 1;
            } else if let Some(a) = a.filter(|&a| b.is_none_or(|b| a < b)) {
                // Guarded before, kept after: not in the before cost.
                out.cost_after -= residual_cost(export, after, params, &g_after, e, a as usize);
                out.restored += 1;
                x += 1;
            } else if let Some(b) = b {
                // Kept before, guarded after: not in the after cost.
                out.cost_before -= residual_cost(export, before, params, &g_before, e, b as usize);
                out.dropped += 1;
                y += 1;
            }
        }
    }
    out
}

/// Cost `½ Σ w r²` at `state` without Jacobians (used by tests and diagnostics).
#[cfg(test)]
pub(crate) fn cost_only(
    export: &FrontendExport,
    state: &BaState,
    params: &BaParams,
    graph: &Graph,
) -> f64 {
    let (h, w) = (export.h, export.w);
    let hw = h * w;
    let per_edge: Vec<f64> = (0..export.e)
        .into_par_iter()
        .map(|e| {
            if !graph.edge_used[e] {
                return 0.0;
            }
            let geom = edge_geom(export, state, e);
            (0..hw)
                .map(|p| residual_cost(export, state, params, &geom, e, p))
                .sum::<f64>()
        })
        .collect();
    per_edge.iter().sum()
}
