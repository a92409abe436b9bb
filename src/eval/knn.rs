//! Nearest-neighbour queries in 3-D: a balanced kd-tree, queried in parallel.
//!
//! The tree is built by median splits on the axis of largest extent until a leaf holds at
//! most [`LEAF_SIZE`] points. Because every split puts `⌊n/2⌋` points on the left, the shape
//! of the tree depends only on the number of points, so nodes are stored in pre-order in two
//! flat arrays and both halves of a node are built in parallel (`rayon::join`) on disjoint
//! slices. The result does not depend on the number of threads.
//!
//! Distances are Euclidean, in the units of the points (metres for the evaluation).
//! The squared distance is always computed as `dx·dx + dy·dy + dz·dz` ([`dist2`]), so the
//! tree returns bit-identical distances to a brute-force scan. Ties between equally near
//! points are broken towards the **smallest original index**, as a brute-force scan in
//! index order would. (The price of this exact tie rule: a query that coincides with many
//! identical points visits all of them.)

use rayon::prelude::*;

/// Maximum number of points in a leaf. 32 measured fastest on 1 M surface samples (8, 16, 24,
/// 32, 64 tried: 16 was 7–10 % slower per query, 8 and 64 slower still); the answers do not
/// depend on it.
pub const LEAF_SIZE: usize = 32;

/// Queries per rayon task (a fixed grain; results are collected in query order).
const QUERY_GRAIN: usize = 2048;

/// Below this many points a subtree is built sequentially.
const PAR_BUILD_MIN: usize = 1 << 15;

/// Squared Euclidean distance `dx·dx + dy·dy + dz·dz`.
#[inline]
pub fn dist2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    let dz = a[2] - b[2];
    dx * dx + dy * dy + dz * dz
}

#[derive(Clone, Copy, Debug)]
struct Entry {
    p: [f64; 3],
    index: usize,
}

/// A static kd-tree over a point set (see the module documentation).
#[derive(Clone, Debug)]
pub struct KdTree {
    /// Points reordered so that every subtree covers a contiguous range.
    entries: Vec<Entry>,
    /// `slot[i]`: position in `entries` of the point of original index `i`.
    slot: Vec<usize>,
    /// Split axis of each internal node, pre-order.
    split_dim: Vec<u8>,
    /// Split coordinate of each internal node, pre-order.
    split_val: Vec<f64>,
    /// Number of split levels; leaves are at level `depth`.
    depth: u32,
}

/// Best candidate so far: squared distance and original index (`usize::MAX` = none).
#[derive(Clone, Copy)]
struct Best {
    d2: f64,
    index: usize,
}

impl Best {
    #[inline]
    fn offer(&mut self, d2: f64, index: usize) {
        if d2 < self.d2 || (d2 == self.d2 && index < self.index) {
            self.d2 = d2;
            self.index = index;
        }
    }
}

impl KdTree {
    /// Builds the tree over `points` (copied; original indices are kept).
    ///
    /// Non-finite coordinates are the caller's responsibility: they do not panic but make
    /// the answers for that point meaningless.
    pub fn new(points: &[[f64; 3]]) -> KdTree {
        let n = points.len();
        let mut depth = 0u32;
        while n.div_ceil(1usize << depth) > LEAF_SIZE {
            depth += 1;
        }
        let internal = (1usize << depth) - 1;
        let mut entries: Vec<Entry> = points
            .iter()
            .enumerate()
            .map(|(index, &p)| Entry { p, index })
            .collect();
        let mut split_dim = vec![0u8; internal];
        let mut split_val = vec![0.0f64; internal];
        build(&mut entries, &mut split_dim, &mut split_val, depth);
        let mut slot = vec![0usize; n];
        for (k, e) in entries.iter().enumerate() {
            slot[e.index] = k;
        }
        KdTree {
            entries,
            slot,
            split_dim,
            split_val,
            depth,
        }
    }

    /// Heap bytes of a tree over `n` points, from its arrays: an `Entry` (point and original
    /// index) and a `slot` per point, and a split axis (u8) and value (f64) per internal node,
    /// of which there are `2^depth − 1 < 2n / LEAF_SIZE` (saturating). The build works in place
    /// and needs nothing more.
    pub fn bytes_for(n: u64) -> u64 {
        let per_point = (std::mem::size_of::<Entry>() + std::mem::size_of::<usize>()) as u64;
        let per_node = (std::mem::size_of::<u8>() + std::mem::size_of::<f64>()) as u64;
        let nodes = n.saturating_mul(2) / LEAF_SIZE as u64;
        n.saturating_mul(per_point)
            .saturating_add(nodes.saturating_mul(per_node))
    }

    /// Number of points in the tree.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// True when the tree holds no point.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The point of original index `index`, if in range.
    pub fn point(&self, index: usize) -> Option<[f64; 3]> {
        let k = *self.slot.get(index)?;
        self.entries.get(k).map(|e| e.p)
    }

    /// Depth-first search of the subtree `node` (at `level`, covering `entries[lo..hi]`).
    ///
    /// `off[a]` is the signed distance along axis `a` from `q` to the subtree's cell (0 when
    /// inside the slab), so `off·off` is a lower bound of the squared distance to any point
    /// of the cell (Arya & Mount's incremental distance). It is recomputed as
    /// `o₀·o₀ + o₁·o₁ + o₂·o₂` in the order of [`dist2`]; rounding is monotonic, so the
    /// bound never exceeds a computed point distance and pruning stays exact.
    #[allow(clippy::too_many_arguments)]
    fn search(
        &self,
        q: &[f64; 3],
        node: usize,
        level: u32,
        lo: usize,
        hi: usize,
        off: [f64; 3],
        best: &mut Best,
    ) {
        if level == self.depth {
            for e in &self.entries[lo..hi] {
                best.offer(dist2(q, &e.p), e.index);
            }
            return;
        }
        let mid = lo + (hi - lo) / 2;
        let dim = self.split_dim[node] as usize;
        let diff = q[dim] - self.split_val[node];
        let left = node + 1;
        let right = node + (1usize << (self.depth - level - 1));
        let ((near, nlo, nhi), (far, flo, fhi)) = if diff < 0.0 {
            ((left, lo, mid), (right, mid, hi))
        } else {
            ((right, mid, hi), (left, lo, mid))
        };
        self.search(q, near, level + 1, nlo, nhi, off, best);
        // The far cell's offsets, built by selects (no store to a computed index followed by a
        // wider load: that stalled on store-to-load forwarding at every level).
        let far_off = [
            if dim == 0 { diff } else { off[0] },
            if dim == 1 { diff } else { off[1] },
            if dim == 2 { diff } else { off[2] },
        ];
        let rd = far_off[0] * far_off[0] + far_off[1] * far_off[1] + far_off[2] * far_off[2];
        if rd <= best.d2 {
            self.search(q, far, level + 1, flo, fhi, far_off, best);
        }
    }

    /// The nearest point to `q`: `(original index, squared distance)`; `None` when empty.
    pub fn nearest(&self, q: &[f64; 3]) -> Option<(usize, f64)> {
        let mut best = Best {
            d2: f64::INFINITY,
            index: usize::MAX,
        };
        self.search(q, 0, 0, 0, self.entries.len(), [0.0; 3], &mut best);
        (best.index != usize::MAX).then_some((best.index, best.d2))
    }

    /// The nearest point to `q` at distance `≤ radius` (inclusive), as
    /// `(original index, squared distance)`; `None` when there is none.
    /// A negative or NaN radius finds nothing.
    pub fn nearest_within(&self, q: &[f64; 3], radius: f64) -> Option<(usize, f64)> {
        if radius.is_nan() || radius < 0.0 {
            return None;
        }
        let mut best = Best {
            d2: radius * radius,
            index: usize::MAX,
        };
        self.search(q, 0, 0, 0, self.entries.len(), [0.0; 3], &mut best);
        (best.index != usize::MAX).then_some((best.index, best.d2))
    }

    /// The `k` nearest points to `q`, sorted by increasing `(squared distance, index)`.
    pub fn k_nearest(&self, q: &[f64; 3], k: usize) -> Vec<(usize, f64)> {
        let mut heap: Vec<(f64, usize)> = Vec::with_capacity(k + 1);
        if k > 0 {
            self.search_k(q, k, 0, 0, 0, self.entries.len(), &mut heap);
        }
        heap.into_iter().map(|(d2, i)| (i, d2)).collect()
    }

    #[allow(clippy::too_many_arguments)]
    fn search_k(
        &self,
        q: &[f64; 3],
        k: usize,
        node: usize,
        level: u32,
        lo: usize,
        hi: usize,
        heap: &mut Vec<(f64, usize)>,
    ) {
        if level == self.depth {
            for e in &self.entries[lo..hi] {
                let cand = (dist2(q, &e.p), e.index);
                let full = heap.len() == k;
                if full {
                    if let Some(worst) = heap.last() {
                        if !lex_less(cand, *worst) {
                            continue;
                        }
                    }
                }
                let pos = heap.partition_point(|&h| lex_less(h, cand));
                heap.insert(pos, cand);
                if heap.len() > k {
                    heap.pop();
                }
            }
            return;
        }
        let mid = lo + (hi - lo) / 2;
        let dim = self.split_dim[node] as usize;
        let diff = q[dim] - self.split_val[node];
        let left = node + 1;
        let right = node + (1usize << (self.depth - level - 1));
        let (first, second) = if diff < 0.0 {
            ((left, lo, mid), (right, mid, hi))
        } else {
            ((right, mid, hi), (left, lo, mid))
        };
        self.search_k(q, k, first.0, level + 1, first.1, first.2, heap);
        let bound = if heap.len() == k {
            heap.last().map_or(f64::INFINITY, |w| w.0)
        } else {
            f64::INFINITY
        };
        if diff * diff <= bound {
            self.search_k(q, k, second.0, level + 1, second.1, second.2, heap);
        }
    }
}

#[inline]
fn lex_less(a: (f64, usize), b: (f64, usize)) -> bool {
    a.0 < b.0 || (a.0 == b.0 && a.1 < b.1)
}

/// Builds the subtree over `entries` with `depth` split levels, writing its internal nodes
/// in pre-order into `dims` / `vals` (both of length `2^depth − 1`).
fn build(entries: &mut [Entry], dims: &mut [u8], vals: &mut [f64], depth: u32) {
    if depth == 0 || entries.is_empty() {
        return;
    }
    // Axis of largest extent.
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    // Comparisons rather than f64::min/max (whose NaN handling costs more than the rest):
    // both skip NaN; the box only chooses the split axis, which never changes an answer.
    for e in entries.iter() {
        for a in 0..3 {
            let v = e.p[a];
            lo[a] = if v < lo[a] { v } else { lo[a] };
            hi[a] = if v > hi[a] { v } else { hi[a] };
        }
    }
    let mut dim = 0;
    for a in 1..3 {
        if hi[a] - lo[a] > hi[dim] - lo[dim] {
            dim = a;
        }
    }
    let mid = entries.len() / 2;
    entries.select_nth_unstable_by(mid, |x, y| x.p[dim].total_cmp(&y.p[dim]));
    dims[0] = dim as u8;
    vals[0] = entries[mid].p[dim];
    let half = (1usize << (depth - 1)) - 1;
    let (left_e, right_e) = entries.split_at_mut(mid);
    let (left_d, right_d) = dims[1..].split_at_mut(half);
    let (left_v, right_v) = vals[1..].split_at_mut(half);
    if left_e.len() + right_e.len() >= PAR_BUILD_MIN {
        rayon::join(
            || build(left_e, left_d, left_v, depth - 1),
            || build(right_e, right_d, right_v, depth - 1),
        );
    } else {
        build(left_e, left_d, left_v, depth - 1);
        build(right_e, right_d, right_v, depth - 1);
    }
}

/// Distance from each query to its nearest reference point, in parallel, in query order.
/// Every distance is `+∞` when `reference` is empty.
pub fn nearest_distances(reference: &[[f64; 3]], queries: &[[f64; 3]]) -> Vec<f64> {
    let tree = KdTree::new(reference);
    nearest_distances_in(&tree, queries)
}

/// [`nearest_distances`] against a prebuilt tree.
pub fn nearest_distances_in(tree: &KdTree, queries: &[[f64; 3]]) -> Vec<f64> {
    queries
        .par_iter()
        .with_min_len(QUERY_GRAIN)
        .map(|q| tree.nearest(q).map_or(f64::INFINITY, |(_, d2)| d2.sqrt()))
        .collect()
}

/// Like [`nearest_distances`] but only looks within `radius` (inclusive): a query whose
/// nearest reference point is farther gets `+∞`. Faster when most points are near.
pub fn nearest_distances_bounded(
    reference: &[[f64; 3]],
    queries: &[[f64; 3]],
    radius: f64,
) -> Vec<f64> {
    let tree = KdTree::new(reference);
    nearest_distances_bounded_in(&tree, queries, radius)
}

/// [`nearest_distances_bounded`] against a prebuilt tree.
pub fn nearest_distances_bounded_in(tree: &KdTree, queries: &[[f64; 3]], radius: f64) -> Vec<f64> {
    queries
        .par_iter()
        .with_min_len(QUERY_GRAIN)
        .map(|q| {
            tree.nearest_within(q, radius)
                .map_or(f64::INFINITY, |(_, d2)| d2.sqrt())
        })
        .collect()
}

/// Nearest reference point of each query: `Some((reference index, distance))`, `None`
/// when `reference` is empty. Ties go to the smallest reference index.
pub fn nearest_indices(reference: &[[f64; 3]], queries: &[[f64; 3]]) -> Vec<Option<(usize, f64)>> {
    nearest_indices_in(&KdTree::new(reference), queries, f64::INFINITY)
}

/// Nearest reference point of each query within `radius` (`f64::INFINITY` for no bound):
/// `Some((reference index, distance))`, or `None` when there is none. Used by ICP.
pub fn nearest_indices_in(
    tree: &KdTree,
    queries: &[[f64; 3]],
    radius: f64,
) -> Vec<Option<(usize, f64)>> {
    queries
        .par_iter()
        .with_min_len(QUERY_GRAIN)
        .map(|q| {
            let hit = if radius.is_finite() {
                tree.nearest_within(q, radius)
            } else {
                tree.nearest(q)
            };
            hit.map(|(i, d2)| (i, d2.sqrt()))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn brute(reference: &[[f64; 3]], q: &[f64; 3]) -> Option<(usize, f64)> {
        let mut best: Option<(usize, f64)> = None;
        for (i, p) in reference.iter().enumerate() {
            let d2 = dist2(q, p);
            if best.is_none_or(|(_, b)| d2 < b) {
                best = Some((i, d2));
            }
        }
        best
    }

    fn cloud(rng: &mut ChaCha8Rng, n: usize, grid: bool) -> Vec<[f64; 3]> {
        (0..n)
            .map(|_| {
                if grid {
                    // Coarse lattice: many duplicates and exact ties.
                    [
                        rng.random_range(0..4) as f64 * 0.5,
                        rng.random_range(0..3) as f64 * 0.5,
                        rng.random_range(0..2) as f64,
                    ]
                } else {
                    [
                        rng.random_range(-2.0..2.0),
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-0.1..0.1),
                    ]
                }
            })
            .collect()
    }

    #[test]
    fn equals_brute_force_on_random_clouds() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for case in 0..60 {
            let n = match case % 6 {
                0 => 0,
                1 => 1,
                2 => rng.random_range(2..9),
                3 => rng.random_range(9..40),
                _ => rng.random_range(40..3000),
            };
            let grid = case % 3 == 0;
            let mut reference = cloud(&mut rng, n, grid);
            if n > 3 && !grid {
                // Explicit duplicates.
                reference[n - 1] = reference[0];
                reference[n / 2] = reference[1];
            }
            let mut queries = cloud(&mut rng, 200, grid);
            queries.extend(reference.iter().take(20).copied());
            let tree = KdTree::new(&reference);
            assert_eq!(tree.len(), n);
            for (i, p) in reference.iter().enumerate() {
                assert_eq!(tree.point(i), Some(*p));
            }
            assert_eq!(tree.point(n), None);
            let d = nearest_distances(&reference, &queries);
            let idx = nearest_indices(&reference, &queries);
            for (k, q) in queries.iter().enumerate() {
                let b = brute(&reference, q);
                match b {
                    None => {
                        assert!(d[k].is_infinite());
                        assert!(idx[k].is_none());
                    }
                    Some((bi, bd2)) => {
                        assert_eq!(d[k], bd2.sqrt(), "case {case} query {k}");
                        assert_eq!(idx[k], Some((bi, bd2.sqrt())), "case {case} query {k}");
                    }
                }
                // Bounded variant at a radius that splits hits and misses.
                let r = 0.05;
                assert_eq!(tree.nearest_within(q, -r), None);
                let bounded = tree.nearest_within(q, r);
                match b {
                    Some((bi, bd2)) if bd2 <= r * r => assert_eq!(bounded, Some((bi, bd2))),
                    _ => assert_eq!(bounded, None),
                }
            }
            let db = nearest_distances_bounded(&reference, &queries, 0.05);
            for (k, q) in queries.iter().enumerate() {
                let expect = brute(&reference, q)
                    .filter(|&(_, d2)| d2 <= 0.05 * 0.05)
                    .map_or(f64::INFINITY, |(_, d2)| d2.sqrt());
                assert_eq!(db[k], expect);
            }
        }
    }

    #[test]
    fn large_cloud_built_in_parallel_equals_brute_force_at_the_evaluation_radius() {
        // Above PAR_BUILD_MIN, so the tree's subtrees are built with rayon::join; queried at
        // the evaluation's radius (0.5 m) with the bounded search.
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        let n = 70_000;
        assert!(n > PAR_BUILD_MIN);
        let reference = cloud(&mut rng, n, false);
        let queries: Vec<[f64; 3]> = (0..300)
            .map(|_| {
                [
                    rng.random_range(-3.0..3.0),
                    rng.random_range(-2.0..2.0),
                    rng.random_range(-2.0..2.0),
                ]
            })
            .collect();
        let db = nearest_distances_bounded(&reference, &queries, 0.5);
        let idx = nearest_indices(&reference, &queries);
        for (k, q) in queries.iter().enumerate() {
            let (bi, bd2) = brute(&reference, q).unwrap();
            assert_eq!(idx[k], Some((bi, bd2.sqrt())), "query {k}");
            let expect = if bd2 <= 0.25 {
                bd2.sqrt()
            } else {
                f64::INFINITY
            };
            assert_eq!(db[k], expect, "query {k}");
        }
    }

    #[test]
    fn k_nearest_equals_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for case in 0..20 {
            let n = rng.random_range(1..500);
            let reference = cloud(&mut rng, n, case % 2 == 0);
            let tree = KdTree::new(&reference);
            for _ in 0..50 {
                let q = [
                    rng.random_range(-2.0..2.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-0.5..1.5),
                ];
                let k = rng.random_range(1..12);
                let mut all: Vec<(usize, f64)> = reference
                    .iter()
                    .enumerate()
                    .map(|(i, p)| (i, dist2(&q, p)))
                    .collect();
                all.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
                all.truncate(k);
                assert_eq!(tree.k_nearest(&q, k), all, "case {case}");
            }
        }
    }

    #[test]
    fn deterministic_across_thread_counts() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let reference = cloud(&mut rng, 70_000, false);
        let queries = cloud(&mut rng, 10_000, false);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("thread pool");
            pool.install(|| nearest_indices_in(&KdTree::new(&reference), &queries, 0.01))
        };
        let one = run(1);
        assert!(one.iter().any(|h| h.is_some()) && one.iter().any(|h| h.is_none()));
        assert_eq!(one, run(3));
    }
}
