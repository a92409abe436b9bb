//! Linear solvers for the reduced camera system, and block selected inversion.
//!
//! * Dense: faer's blocked Cholesky `S = L Lᵀ` (for `6P ≤` [`DENSE_MAX_DIM`] under `Auto`).
//! * Sparse: faer's sparse Cholesky (AMD ordering, simplicial or supernodal as faer picks);
//!   the symbolic factorisation depends only on the graph, so it is computed once and reused
//!   for every Gauss–Newton iteration.
//! * `BlockCholesky`: a 6×6-block sparse Cholesky in AMD order of the pose graph, used for
//!   the *selected inversion* of the covariance (Takahashi recurrences): it yields exactly the
//!   blocks of `S⁻¹` inside the factor's pattern, which contains every `N(k) × N(k)` block.
//!
//! All faer calls run with `Par::Seq`: parallelism comes from rayon over frames elsewhere,
//! and sequential kernels keep results independent of the thread count.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt;
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, CholeskySymbolicParams, SymbolicCholesky, SymbolicCholeskyRaw,
    SymmetricOrdering,
};
use faer::sparse::linalg::SupernodalThreshold;
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use faer::{Conj, Mat, Par, Side};
use nalgebra::Matrix6;
use rustc_hash::FxHashMap;

use super::schur::{BlockPattern, Reduced};

/// Largest `6P` solved densely when the solver choice is `Auto`.
pub const DENSE_MAX_DIM: usize = 1200;

/// A failed factorisation: the scalar pivot (row of `S`, i.e. `6·free_pose + component`).
#[derive(Clone, Copy, Debug)]
pub(crate) struct NotPd {
    pub pivot: usize,
}

/// Dense lower Cholesky factor `L` of a `6P × 6P` matrix.
pub(crate) fn dense_cholesky(mut a: Mat<f64>) -> Result<Mat<f64>, NotPd> {
    let n = a.nrows();
    let mut buf = MemBuffer::new(llt::factor::cholesky_in_place_scratch::<f64>(
        n,
        Par::Seq,
        Default::default(),
    ));
    let stack = MemStack::new(&mut buf);
    match llt::factor::cholesky_in_place(
        a.as_mut(),
        Default::default(),
        Par::Seq,
        stack,
        Default::default(),
    ) {
        Ok(_) => Ok(a),
        Err(llt::factor::LltError::NonPositivePivot { index }) => Err(NotPd { pivot: index }),
    }
}

/// Solves `L Lᵀ x = rhs` in place.
pub(crate) fn dense_solve(l: &Mat<f64>, rhs: &mut [f64]) {
    let n = rhs.len();
    let mut x = Mat::<f64>::from_fn(n, 1, |i, _| rhs[i]);
    let mut buf = MemBuffer::new(llt::solve::solve_in_place_scratch::<f64>(n, 1, Par::Seq));
    let stack = MemStack::new(&mut buf);
    llt::solve::solve_in_place_with_conj(l.as_ref(), Conj::No, x.as_mut(), Par::Seq, stack);
    for (i, r) in rhs.iter_mut().enumerate() {
        *r = x[(i, 0)];
    }
}

/// Full inverse `(L Lᵀ)⁻¹`, both triangles.
pub(crate) fn dense_inverse(l: &Mat<f64>) -> Mat<f64> {
    let n = l.nrows();
    let mut out = Mat::<f64>::zeros(n, n);
    let mut buf = MemBuffer::new(llt::inverse::inverse_scratch::<f64>(n, Par::Seq));
    let stack = MemStack::new(&mut buf);
    llt::inverse::inverse(out.as_mut(), l.as_ref(), Par::Seq, stack);
    for j in 0..n {
        for i in 0..j {
            out[(i, j)] = out[(j, i)];
        }
    }
    out
}

/// The scalar CSC pattern (lower triangle) of `S`, with its symbolic factorisation.
pub(crate) struct SparseSystem {
    n: usize,
    col_ptr: Vec<usize>,
    row_idx: Vec<usize>,
    symbolic: SymbolicCholesky<usize>,
}

impl SparseSystem {
    /// Builds the pattern and the (reused) symbolic factorisation.
    pub fn new(pat: &BlockPattern) -> Result<Self, String> {
        Self::with_threshold(pat, SupernodalThreshold::AUTO)
    }

    /// [`Self::new`] with faer's simplicial/supernodal choice given (tests force each).
    pub(crate) fn with_threshold(
        pat: &BlockPattern,
        threshold: SupernodalThreshold,
    ) -> Result<Self, String> {
        let n = 6 * pat.p;
        let mut col_ptr = Vec::with_capacity(n + 1);
        let mut row_idx = Vec::new();
        col_ptr.push(0);
        for b in 0..pat.p {
            for cc in 0..6 {
                for &a in &pat.cols[b] {
                    for rr in 0..6 {
                        if a == b && rr < cc {
                            continue;
                        }
                        row_idx.push(6 * a + rr);
                    }
                }
                col_ptr.push(row_idx.len());
            }
        }
        let sym = SymbolicSparseColMatRef::new_checked(n, n, &col_ptr, None, &row_idx);
        let symbolic = factorize_symbolic_cholesky(
            sym,
            Side::Lower,
            SymmetricOrdering::Amd,
            CholeskySymbolicParams {
                supernodal_flop_ratio_threshold: threshold,
                ..Default::default()
            },
        )
        .map_err(|e| format!("sparse symbolic Cholesky failed: {e:?}"))?;
        Ok(SparseSystem {
            n,
            col_ptr,
            row_idx,
            symbolic,
        })
    }

    /// The row of `S` (`6·free_pose + component`) of the failed pivot `index` that faer
    /// reports: in the fill-reducing order, and 1-based from its simplicial factorisation
    /// (`k + 1`) but 0-based from its supernodal one.
    fn original_row(&self, index: usize) -> usize {
        let k = match self.symbolic.raw() {
            SymbolicCholeskyRaw::Simplicial(_) => index.saturating_sub(1),
            SymbolicCholeskyRaw::Supernodal(_) => index,
        };
        match self.symbolic.perm() {
            // perm_fwd[new] = old.
            Some(perm) => perm.arrays().0.get(k).copied().unwrap_or(k),
            None => k,
        }
    }

    /// Values in CSC order, from the blocks.
    fn values(&self, red: &Reduced, pat: &BlockPattern) -> Vec<f64> {
        let mut vals = Vec::with_capacity(self.row_idx.len());
        for b in 0..pat.p {
            for cc in 0..6 {
                for (o, &a) in pat.cols[b].iter().enumerate() {
                    let blk = &red.blocks[pat.col_start[b] + o];
                    for rr in 0..6 {
                        if a == b && rr < cc {
                            continue;
                        }
                        vals.push(blk[(rr, cc)]);
                    }
                }
            }
        }
        vals
    }

    /// Numeric factorisation (reusing the symbolic one) and solve, in place on `rhs`.
    pub fn solve(&self, red: &Reduced, pat: &BlockPattern, rhs: &mut [f64]) -> Result<(), NotPd> {
        let vals = self.values(red, pat);
        let sym = SymbolicSparseColMatRef::new_checked(
            self.n,
            self.n,
            &self.col_ptr,
            None,
            &self.row_idx,
        );
        let a = SparseColMatRef::new(sym, &vals);
        let mut l_values = vec![0.0f64; self.symbolic.len_val()];
        let scratch = self
            .symbolic
            .factorize_numeric_llt_scratch::<f64>(Par::Seq, Default::default())
            .or(self.symbolic.solve_in_place_scratch::<f64>(1, Par::Seq));
        let mut buf = MemBuffer::new(scratch);
        let stack = MemStack::new(&mut buf);
        let llt_ref = self
            .symbolic
            .factorize_numeric_llt::<f64>(
                &mut l_values,
                a,
                Side::Lower,
                Default::default(),
                Par::Seq,
                stack,
                Default::default(),
            )
            .map_err(|e| match e {
                llt::factor::LltError::NonPositivePivot { index } => NotPd {
                    pivot: self.original_row(index),
                },
            })?;
        let mut x = Mat::<f64>::from_fn(self.n, 1, |i, _| rhs[i]);
        let stack = MemStack::new(&mut buf);
        llt_ref.solve_in_place_with_conj(Conj::No, x.as_mut(), Par::Seq, stack);
        for (i, r) in rhs.iter_mut().enumerate() {
            *r = x[(i, 0)];
        }
        Ok(())
    }
}

/// Approximate-minimum-degree order of the block graph of `S` (faer's AMD on the `P × P`
/// block pattern); returns `inv` with free pose `a` at position `inv[a]`. Falls back to the
/// natural order if AMD fails.
fn block_amd(pat: &BlockPattern) -> Vec<usize> {
    let p = pat.p;
    let natural: Vec<usize> = (0..p).collect();
    if p < 3 {
        return natural;
    }
    let mut col_ptr = Vec::with_capacity(p + 1);
    let mut row_idx = Vec::new();
    col_ptr.push(0usize);
    for b in 0..p {
        row_idx.extend(pat.cols[b].iter().copied());
        col_ptr.push(row_idx.len());
    }
    let sym = SymbolicSparseColMatRef::new_checked(p, p, &col_ptr, None, &row_idx);
    let mut perm = vec![0usize; p];
    let mut perm_inv = vec![0usize; p];
    let mut buf = MemBuffer::new(faer::sparse::linalg::amd::order_scratch::<usize>(
        p,
        row_idx.len(),
    ));
    let stack = MemStack::new(&mut buf);
    match faer::sparse::linalg::amd::order(&mut perm, &mut perm_inv, sym, Default::default(), stack)
    {
        // perm[new] = old, perm_inv[old] = new.
        Ok(_) => perm_inv,
        Err(_) => natural,
    }
}

/// A 6×6-block sparse Cholesky factor `S = L Lᵀ` in a fill-reducing (AMD) order of the free
/// poses.
#[derive(Clone, Debug)]
pub(crate) struct BlockCholesky {
    /// Number of block columns.
    pub p: usize,
    /// Fill-reducing permutation: free pose `a` is block column `inv[a]` of the factor.
    pub inv: Vec<usize>,
    /// Per block column j: the sorted rows `i > j` of the filled pattern (`S_j`).
    pub below: Vec<Vec<usize>>,
    /// Diagonal blocks `L_jj` (lower triangular).
    pub diag: Vec<Matrix6<f64>>,
    /// Off-diagonal blocks `L_ij`, keyed `(i, j)`, `i > j`.
    pub off: FxHashMap<(usize, usize), Matrix6<f64>>,
}

fn chol6(a: &Matrix6<f64>) -> Option<Matrix6<f64>> {
    let mut l = Matrix6::<f64>::zeros();
    for j in 0..6 {
        let mut d = a[(j, j)];
        for k in 0..j {
            d -= l[(j, k)] * l[(j, k)];
        }
        if d.is_nan() || d <= 0.0 {
            return None;
        }
        let d = d.sqrt();
        l[(j, j)] = d;
        for i in (j + 1)..6 {
            let mut s = a[(i, j)];
            for k in 0..j {
                s -= l[(i, k)] * l[(j, k)];
            }
            l[(i, j)] = s / d;
        }
    }
    Some(l)
}

fn lower_inv6(l: &Matrix6<f64>) -> Matrix6<f64> {
    let mut x = Matrix6::<f64>::zeros();
    for c in 0..6 {
        for i in c..6 {
            let mut s = if i == c { 1.0 } else { 0.0 };
            for k in c..i {
                s -= l[(i, k)] * x[(k, c)];
            }
            x[(i, c)] = s / l[(i, i)];
        }
    }
    x
}

impl BlockCholesky {
    /// Symbolic (elimination tree) and numeric right-looking factorisation of `S`.
    pub fn factor(red: &Reduced, pat: &BlockPattern) -> Result<Self, NotPd> {
        let p = pat.p;
        let inv = block_amd(pat);
        // Pattern in the new order: new column → new rows (lower, incl. diagonal).
        let mut pcols: Vec<Vec<usize>> = vec![Vec::new(); p];
        for b in 0..p {
            for &a in &pat.cols[b] {
                let (na, nb) = (inv[a], inv[b]);
                let (hi, lo) = if na >= nb { (na, nb) } else { (nb, na) };
                pcols[lo].push(hi);
            }
        }
        // Symbolic: S_j = rows of A below j ∪ children's S_c \ {j}.
        let mut below: Vec<Vec<usize>> = Vec::with_capacity(p);
        let mut children: Vec<Vec<usize>> = vec![Vec::new(); p];
        for j in 0..p {
            let mut s: Vec<usize> = pcols[j].iter().copied().filter(|&i| i > j).collect();
            for &c in &children[j] {
                let cs: &Vec<usize> = &below[c];
                s.extend(cs.iter().copied().filter(|&i| i > j));
            }
            s.sort_unstable();
            s.dedup();
            if let Some(&parent) = s.first() {
                children[parent].push(j);
            }
            below.push(s);
        }
        let mut diag = vec![Matrix6::<f64>::zeros(); p];
        let mut off: FxHashMap<(usize, usize), Matrix6<f64>> = FxHashMap::default();
        for j in 0..p {
            for &i in &below[j] {
                off.insert((i, j), Matrix6::zeros());
            }
        }
        for b in 0..p {
            for (o, &a) in pat.cols[b].iter().enumerate() {
                let blk = red.blocks[pat.col_start[b] + o];
                let (na, nb) = (inv[a], inv[b]);
                if a == b {
                    diag[na] = blk;
                } else if na > nb {
                    if let Some(x) = off.get_mut(&(na, nb)) {
                        *x = blk;
                    }
                } else if let Some(x) = off.get_mut(&(nb, na)) {
                    *x = blk.transpose();
                }
            }
        }
        for k in 0..p {
            let lkk = chol6(&diag[k]).ok_or_else(|| NotPd {
                pivot: 6 * inv.iter().position(|&x| x == k).unwrap_or(k),
            })?;
            let inv_t = lower_inv6(&lkk).transpose();
            diag[k] = lkk;
            let sk = below[k].clone();
            let mut lik = Vec::with_capacity(sk.len());
            for &i in &sk {
                let v = off.get(&(i, k)).copied().unwrap_or_else(Matrix6::zeros) * inv_t;
                off.insert((i, k), v);
                lik.push(v);
            }
            for (x, &i) in sk.iter().enumerate() {
                for (y, &l) in sk.iter().enumerate().take(x + 1) {
                    let upd = lik[x] * lik[y].transpose();
                    if i == l {
                        diag[i] -= upd;
                    } else if let Some(t) = off.get_mut(&(i, l)) {
                        *t -= upd;
                    }
                }
            }
        }
        Ok(BlockCholesky {
            p,
            inv,
            below,
            diag,
            off,
        })
    }

    /// Selected inversion (Takahashi): the blocks of `Z = S⁻¹` on the factor's pattern.
    ///
    /// From `Z L = L⁻ᵀ` (upper triangular with diagonal `L_jjᵀ⁻¹`), for `j` descending:
    /// `Z_ij = −(Σ_{k∈S_j} Z_ik L_kj) L_jj⁻¹` for `i ∈ S_j`, and
    /// `Z_jj = (L_jj⁻ᵀ − Σ_{k∈S_j} Z_jk L_kj) L_jj⁻¹`. Every `Z_ik` needed has `i, k ∈ S_j`,
    /// a clique of the filled graph, so it is inside the pattern and already computed.
    pub fn selected_inverse(&self) -> SelectedInverse {
        let p = self.p;
        let mut diag = vec![Matrix6::<f64>::zeros(); p];
        let mut off: FxHashMap<(usize, usize), Matrix6<f64>> = FxHashMap::default();
        let get = |diag: &Vec<Matrix6<f64>>,
                   off: &FxHashMap<(usize, usize), Matrix6<f64>>,
                   i: usize,
                   k: usize|
         -> Matrix6<f64> {
            if i == k {
                diag[i]
            } else if i > k {
                off.get(&(i, k)).copied().unwrap_or_else(Matrix6::zeros)
            } else {
                off.get(&(k, i))
                    .map(|m| m.transpose())
                    .unwrap_or_else(Matrix6::zeros)
            }
        };
        for j in (0..p).rev() {
            let linv = lower_inv6(&self.diag[j]);
            let sj = &self.below[j];
            let lkj: Vec<Matrix6<f64>> = sj
                .iter()
                .map(|&k| {
                    self.off
                        .get(&(k, j))
                        .copied()
                        .unwrap_or_else(Matrix6::zeros)
                })
                .collect();
            let mut zcol = Vec::with_capacity(sj.len());
            for &i in sj {
                let mut acc = Matrix6::<f64>::zeros();
                for (x, &k) in sj.iter().enumerate() {
                    acc += get(&diag, &off, i, k) * lkj[x];
                }
                zcol.push(-(acc * linv));
            }
            let mut acc = Matrix6::<f64>::zeros();
            for (x, _) in sj.iter().enumerate() {
                acc += zcol[x].transpose() * lkj[x];
            }
            let zjj = (linv.transpose() - acc) * linv;
            diag[j] = 0.5 * (zjj + zjj.transpose());
            for (x, &i) in sj.iter().enumerate() {
                off.insert((i, j), zcol[x]);
            }
        }
        SelectedInverse {
            inv: self.inv.clone(),
            diag,
            off,
        }
    }
}

/// Blocks of `S⁻¹` on a pattern (diagonal blocks and `(i, j)`, `i > j`).
#[derive(Clone, Debug)]
pub(crate) struct SelectedInverse {
    /// Free pose → position in the factor's order.
    pub inv: Vec<usize>,
    pub diag: Vec<Matrix6<f64>>,
    pub off: FxHashMap<(usize, usize), Matrix6<f64>>,
}

impl SelectedInverse {
    /// Block `(a, b)` of `S⁻¹`, if inside the pattern.
    pub fn block(&self, a: usize, b: usize) -> Option<Matrix6<f64>> {
        let (a, b) = (*self.inv.get(a)?, *self.inv.get(b)?);
        if a == b {
            self.diag.get(a).copied()
        } else if a > b {
            self.off.get(&(a, b)).copied()
        } else {
            self.off.get(&(b, a)).map(|m| m.transpose())
        }
    }
}
