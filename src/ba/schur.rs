//! The Schur complement onto the free poses (the reduced camera system).
//!
//! With the pose block `H_pp`, the pose–depth coupling `E` and the diagonal depth block `C`,
//!
//! ```text
//! [ H_pp  E ] [Δξ]   [g  ]
//! [ Eᵀ    C ] [Δd] = [b_d]     ⇒   S Δξ = g − E C⁻¹ b_d,   S = H_pp − E C⁻¹ Eᵀ,
//!                                 Δd = C⁻¹ (b_d − Eᵀ Δξ).
//! ```
//!
//! A depth map k couples only the poses `N(k) = {k if free} ∪ {jj[e] free : ii[e] = k}`, so
//! per frame `M_k = E_k C_k^{-1/2}` (`6|N(k)| × hw`) and `S −= M_k M_kᵀ` scattered onto the
//! blocks `N(k) × N(k)`; the product is one GEMM per frame (the hot path).

use faer::linalg::matmul::triangular::BlockStructure;
use faer::{Accum, Mat, Par};
use nalgebra::{Matrix6, Vector6};
use rayon::prelude::*;
use rustc_hash::FxHashMap;

use super::linearize::Linearization;
use super::Graph;

/// The fixed block-sparsity pattern of `S` (lower triangle, 6×6 blocks over free poses).
#[derive(Clone, Debug)]
pub(crate) struct BlockPattern {
    /// Number of free poses P.
    pub p: usize,
    /// For every block column b: the sorted block rows `a ≥ b` present.
    pub cols: Vec<Vec<usize>>,
    /// Start of each column's blocks in the flat block list.
    pub col_start: Vec<usize>,
    /// `(a, b) → flat block index`.
    pub index: FxHashMap<(usize, usize), usize>,
}

impl BlockPattern {
    /// Pattern from the pose pairs coupled by edges and by shared depth maps.
    pub fn new(graph: &Graph, ii: &[usize], jj: &[usize]) -> Self {
        let p = graph.free_kf.len();
        let mut sets: Vec<Vec<usize>> = vec![Vec::new(); p];
        for a in 0..p {
            sets[a].push(a);
        }
        let add = |a: usize, b: usize, sets: &mut Vec<Vec<usize>>| {
            let (hi, lo) = if a >= b { (a, b) } else { (b, a) };
            sets[lo].push(hi);
        };
        for (e, used) in graph.edge_used.iter().enumerate() {
            if !used {
                continue;
            }
            if let (Some(a), Some(b)) = (graph.free_index[ii[e]], graph.free_index[jj[e]]) {
                add(a, b, &mut sets);
            }
        }
        for fg in &graph.frames {
            for &a in &fg.coupled {
                for &b in &fg.coupled {
                    if a >= b {
                        add(a, b, &mut sets);
                    }
                }
            }
        }
        let mut index = FxHashMap::default();
        let mut col_start = Vec::with_capacity(p + 1);
        let mut n = 0;
        for (b, s) in sets.iter_mut().enumerate() {
            s.sort_unstable();
            s.dedup();
            col_start.push(n);
            for &a in s.iter() {
                index.insert((a, b), n);
                n += 1;
            }
        }
        col_start.push(n);
        BlockPattern {
            p,
            cols: sets,
            col_start,
            index,
        }
    }

    /// Number of stored blocks.
    pub fn n_blocks(&self) -> usize {
        self.col_start.last().copied().unwrap_or(0)
    }

    /// Flat index of block `(a, b)` (either order; the lower one is returned with a flag
    /// telling whether the block is transposed).
    #[inline]
    pub fn find(&self, a: usize, b: usize) -> Option<(usize, bool)> {
        if a >= b {
            self.index.get(&(a, b)).map(|&i| (i, false))
        } else {
            self.index.get(&(b, a)).map(|&i| (i, true))
        }
    }
}

/// The reduced camera system `S Δξ = rhs` (lower-triangular blocks).
#[derive(Clone, Debug)]
pub(crate) struct Reduced {
    /// Blocks of `S` in the order of the pattern; block `(a, b)` with `a ≥ b` is `S[a, b]`.
    pub blocks: Vec<Matrix6<f64>>,
    /// Right-hand side, `6P`.
    pub rhs: Vec<f64>,
}

impl Reduced {
    /// Dense symmetric `6P × 6P` matrix (both triangles).
    pub fn to_dense(&self, pat: &BlockPattern) -> Mat<f64> {
        let n = 6 * pat.p;
        let mut s = Mat::<f64>::zeros(n, n);
        for b in 0..pat.p {
            for (o, &a) in pat.cols[b].iter().enumerate() {
                let blk = &self.blocks[pat.col_start[b] + o];
                for r in 0..6 {
                    for c in 0..6 {
                        s[(6 * a + r, 6 * b + c)] = blk[(r, c)];
                        s[(6 * b + c, 6 * a + r)] = blk[(r, c)];
                    }
                }
            }
        }
        s
    }
}

/// Adds the pose blocks of the edges: `H_ii = Adjᵀ H_jj Adj`, `H_ij = −Adjᵀ H_jj`,
/// `g_i = −Adjᵀ g_j` (edge order, deterministic).
fn add_pose_blocks(
    lin: &Linearization,
    graph: &Graph,
    pat: &BlockPattern,
    ii: &[usize],
    jj: &[usize],
    blocks: &mut [Matrix6<f64>],
    rhs: &mut [f64],
) {
    for (e, el) in lin.edges.iter().enumerate() {
        if !graph.edge_used[e] {
            continue;
        }
        let fi = graph.free_index[ii[e]];
        let fj = graph.free_index[jj[e]];
        let at = el.adj.transpose();
        if let Some(a) = fi {
            let hii = at * el.hjj * el.adj;
            if let Some((idx, _)) = pat.find(a, a) {
                blocks[idx] += hii;
            }
            let gi: Vector6<f64> = -(at * el.gj);
            for r in 0..6 {
                rhs[6 * a + r] += gi[r];
            }
        }
        if let Some(b) = fj {
            if let Some((idx, _)) = pat.find(b, b) {
                blocks[idx] += el.hjj;
            }
            for r in 0..6 {
                rhs[6 * b + r] += el.gj[r];
            }
        }
        if let (Some(a), Some(b)) = (fi, fj) {
            // H_ij (rows pose i, cols pose j) = −Adjᵀ H_jj.
            let hij = -(at * el.hjj);
            if let Some((idx, transposed)) = pat.find(a, b) {
                if transposed {
                    blocks[idx] += hij.transpose();
                } else {
                    blocks[idx] += hij;
                }
            }
        }
    }
}

/// Builds `S` and its right-hand side. Scales every `E_k` in place to `M_k = E_k C^{-1/2}`.
///
/// `subtract_schur = true` gives the reduced system; the per-frame products
/// `G_k = M_k M_kᵀ` and `u_k = E_k C⁻¹ b_d` are computed in parallel over frames and
/// scattered sequentially in frame order (deterministic).
pub(crate) fn build_reduced(
    lin: &mut Linearization,
    graph: &Graph,
    pat: &BlockPattern,
    ii: &[usize],
    jj: &[usize],
) -> Reduced {
    let mut blocks = vec![Matrix6::<f64>::zeros(); pat.n_blocks()];
    let mut rhs = vec![0.0; 6 * pat.p];
    add_pose_blocks(lin, graph, pat, ii, jj, &mut blocks, &mut rhs);
    let prods: Vec<(Mat<f64>, Vec<f64>)> = lin
        .frames
        .par_iter_mut()
        .map(|fl| {
            let rows = fl.m.nrows();
            let mut u = vec![0.0; rows];
            if rows == 0 {
                fl.scaled = true;
                return (Mat::zeros(0, 0), u);
            }
            for p in 0..fl.c.len() {
                let c = fl.c[p];
                let s = 1.0 / c.sqrt();
                let bc = fl.b[p] / c;
                let mut col = fl.m.col_mut(p);
                for r in 0..rows {
                    u[r] += col[r] * bc;
                    col[r] *= s;
                }
            }
            fl.scaled = true;
            let mut g = Mat::<f64>::zeros(rows, rows);
            // Lower triangle only (S is symmetric): half the flops of a full GEMM.
            faer::linalg::matmul::triangular::matmul(
                g.as_mut(),
                BlockStructure::TriangularLower,
                Accum::Replace,
                fl.m.as_ref(),
                BlockStructure::Rectangular,
                fl.m.as_ref().transpose(),
                BlockStructure::Rectangular,
                1.0,
                Par::Seq,
            );
            (g, u)
        })
        .collect();
    for (fg, (g, u)) in graph.frames.iter().zip(prods.iter()) {
        for (s, &a) in fg.coupled.iter().enumerate() {
            for r in 0..6 {
                rhs[6 * a + r] -= u[6 * s + r];
            }
            for (t, &b) in fg.coupled.iter().enumerate() {
                if a < b {
                    continue;
                }
                if let Some((idx, _)) = pat.find(a, b) {
                    let blk = &mut blocks[idx];
                    for r in 0..6 {
                        for c in 0..6 {
                            // Only g's lower triangle is computed (s ≥ t here).
                            let (x, y) = (6 * s + r, 6 * t + c);
                            blk[(r, c)] -= if x >= y { g[(x, y)] } else { g[(y, x)] };
                        }
                    }
                }
            }
        }
    }
    Reduced { blocks, rhs }
}

/// Levenberg–Marquardt terms on the reduced system only: `S_ii ← S_ii (1 + lm) + ep`.
pub(crate) fn apply_lm(red: &mut Reduced, pat: &BlockPattern, lm: f64, ep: f64) {
    for a in 0..pat.p {
        if let Some((idx, _)) = pat.find(a, a) {
            let blk = &mut red.blocks[idx];
            for r in 0..6 {
                blk[(r, r)] = blk[(r, r)] * (1.0 + lm) + ep;
            }
        }
    }
}

/// Back-substitution `Δd = C⁻¹ b_d − C^{-1/2} M_kᵀ Δξ_{N(k)}` per optimised frame, in
/// parallel over frames. With `skip_first` the contribution of free pose 0 is left out
/// (DROID's `EvT6x1` quirk). Returns one `Vec` per frame of `graph.frames`.
pub(crate) fn back_substitute(
    lin: &Linearization,
    graph: &Graph,
    dxi: &[f64],
    skip_first: bool,
) -> Vec<Vec<f64>> {
    graph
        .frames
        .par_iter()
        .zip(lin.frames.par_iter())
        .map(|(fg, fl)| {
            debug_assert!(fl.scaled);
            let mut x = Vec::with_capacity(6 * fg.coupled.len());
            for &a in &fg.coupled {
                let keep = !(skip_first && a == 0);
                for r in 0..6 {
                    x.push(if keep { dxi[6 * a + r] } else { 0.0 });
                }
            }
            (0..fl.c.len())
                .map(|p| {
                    let c = fl.c[p];
                    let col = fl.m.col(p);
                    let mut dot = 0.0;
                    for (r, xr) in x.iter().enumerate() {
                        dot += col[r] * xr;
                    }
                    fl.b[p] / c - dot / c.sqrt()
                })
                .collect()
        })
        .collect()
}
