//! Accuracy by uncertainty: does a mesh's per-vertex uncertainty rank its error?
//!
//! The question the method exists to answer is which parts of a reconstruction to believe,
//! so `evaluate` scores the accuracy separately for the more and the less uncertain parts
//! of an estimate that carries an `uncertainty` (pvfusion's meshes do: the bound's quantity,
//! `1/W` or the fused std, docs/fusion.md §4).
//!
//! * Each estimated point gets an uncertainty `u`: a cloud's own per-point value; a mesh
//!   sample the mean of its face's three vertex values. Points with a non-finite `u` are
//!   left out (counted in `excluded`).
//! * The rest are sorted by `u` (ties by point index, so the bins are deterministic; a group
//!   of equal `u` may be split between two bins) and cut into `k = min(bins, n)` bins of
//!   equal count: bin `b` holds the ranks `⌊b n / k⌋ … ⌊(b + 1) n / k⌋ − 1`.
//!   Each bin reports its range of `u` and the accuracy statistics of its points
//!   ([`distance_stats`]: the same cap convention and `τ` as the whole estimate, so its
//!   `fraction_below_tau` is the bin's precision).
//! * Spearman's rank correlation `ρ` between `u` and the accuracy distance, over the
//!   points whose distance enters the statistics (`d ≤ cap`; with [`Cap::Clamp`] all of
//!   them, at `min(d, cap)`), with average ranks for ties: `ρ > 0` when the more uncertain
//!   points are the less accurate ones. `None` with fewer than two points or a constant
//!   input.

use super::metrics::{distance_stats, Cap, DistanceStats, MetricOptions};

/// One bin of equal count.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct UncertaintyBin {
    /// The smallest and largest uncertainty in the bin (the estimate's units).
    pub uncertainty: [f64; 2],
    /// Accuracy statistics of the bin's points (m).
    pub accuracy: DistanceStats,
}

/// The accuracy of an estimate split by its uncertainty (module documentation).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AccuracyByUncertainty {
    /// Points with a finite uncertainty, in the bins.
    pub points: usize,
    /// Points left out for a non-finite uncertainty.
    pub excluded: usize,
    /// The bins, from the least to the most uncertain.
    pub bins: Vec<UncertaintyBin>,
    /// Spearman's ρ between uncertainty and accuracy distance.
    pub spearman: Option<f64>,
}

/// Splits the accuracy `distances` (m, one per estimated point; `+∞` beyond the search
/// radius) by the points' `uncertainty` into `bins` bins of equal count. `None` when
/// `bins` is 0 or no point has a finite uncertainty. The slices must have equal lengths.
pub fn accuracy_by_uncertainty(
    uncertainty: &[f64],
    distances: &[f64],
    bins: usize,
    opts: &MetricOptions,
) -> Option<AccuracyByUncertainty> {
    assert_eq!(uncertainty.len(), distances.len());
    let mut order: Vec<usize> = (0..uncertainty.len())
        .filter(|&i| uncertainty[i].is_finite())
        .collect();
    let n = order.len();
    if bins == 0 || n == 0 {
        return None;
    }
    order.sort_by(|&a, &b| uncertainty[a].total_cmp(&uncertainty[b]).then(a.cmp(&b)));
    let k = bins.min(n);
    let out: Vec<UncertaintyBin> = (0..k)
        .map(|b| {
            let idx = &order[b * n / k..(b + 1) * n / k];
            let d: Vec<f64> = idx.iter().map(|&i| distances[i]).collect();
            UncertaintyBin {
                uncertainty: [uncertainty[idx[0]], uncertainty[idx[idx.len() - 1]]],
                accuracy: distance_stats(&d, opts),
            }
        })
        .collect();
    // Spearman over the distances that enter the statistics.
    let (u, d): (Vec<f64>, Vec<f64>) = order
        .iter()
        .filter_map(|&i| {
            let d = distances[i];
            if d <= opts.max_distance {
                Some((uncertainty[i], d))
            } else if opts.cap == Cap::Clamp {
                Some((uncertainty[i], opts.max_distance))
            } else {
                None
            }
        })
        .unzip();
    Some(AccuracyByUncertainty {
        points: n,
        excluded: uncertainty.len() - n,
        bins: out,
        spearman: spearman(&u, &d),
    })
}

/// Ranks `1 … n` of `v` (average ranks for ties).
fn ranks(v: &[f64]) -> Vec<f64> {
    let mut idx: Vec<usize> = (0..v.len()).collect();
    idx.sort_by(|&a, &b| v[a].total_cmp(&v[b]).then(a.cmp(&b)));
    let mut r = vec![0.0; v.len()];
    let mut i = 0;
    while i < idx.len() {
        let mut j = i + 1;
        while j < idx.len() && v[idx[j]] == v[idx[i]] {
            j += 1;
        }
        // Ranks i+1 … j share their mean.
        let mean = 0.5 * ((i + 1) + j) as f64;
        for &t in &idx[i..j] {
            r[t] = mean;
        }
        i = j;
    }
    r
}

/// Spearman's ρ: Pearson's correlation of the ranks. `None` for fewer than two values or a
/// constant input.
pub fn spearman(a: &[f64], b: &[f64]) -> Option<f64> {
    if a.len() < 2 || a.len() != b.len() {
        return None;
    }
    let (ra, rb) = (ranks(a), ranks(b));
    let m = (a.len() as f64 + 1.0) / 2.0;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in ra.iter().zip(&rb) {
        let (x, y) = (x - m, y - m);
        sab += x * y;
        saa += x * x;
        sbb += y * y;
    }
    (saa > 0.0 && sbb > 0.0).then(|| sab / (saa * sbb).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Brute force: Pearson's correlation of ranks computed by counting.
    fn spearman_brute(a: &[f64], b: &[f64]) -> f64 {
        let rank = |v: &[f64], x: f64| {
            let less = v.iter().filter(|&&y| y < x).count() as f64;
            let eq = v.iter().filter(|&&y| y == x).count() as f64;
            less + (eq + 1.0) / 2.0
        };
        let ra: Vec<f64> = a.iter().map(|&x| rank(a, x)).collect();
        let rb: Vec<f64> = b.iter().map(|&x| rank(b, x)).collect();
        let n = a.len() as f64;
        let (ma, mb) = (ra.iter().sum::<f64>() / n, rb.iter().sum::<f64>() / n);
        let cov: f64 = ra.iter().zip(&rb).map(|(x, y)| (x - ma) * (y - mb)).sum();
        let va: f64 = ra.iter().map(|x| (x - ma).powi(2)).sum();
        let vb: f64 = rb.iter().map(|y| (y - mb).powi(2)).sum();
        cov / (va * vb).sqrt()
    }

    #[test]
    fn spearman_matches_brute_force_with_ties() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for n in [2usize, 3, 10, 57] {
            let a: Vec<f64> = (0..n).map(|_| rng.random_range(0..6) as f64).collect();
            let b: Vec<f64> = a.iter().map(|x| x + rng.random_range(-3.0..3.0)).collect();
            match spearman(&a, &b) {
                Some(r) => assert!((r - spearman_brute(&a, &b)).abs() < 1e-12, "n {n}"),
                None => assert!(a.iter().all(|x| *x == a[0])),
            }
        }
        // Monotone → ±1; constant → None.
        let a = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(spearman(&a, &[10.0, 20.0, 30.0, 45.0]), Some(1.0));
        assert_eq!(spearman(&a, &[4.0, 3.0, 2.0, 1.0]), Some(-1.0));
        assert_eq!(spearman(&a, &[1.0; 4]), None);
        assert_eq!(spearman(&a[..1], &a[..1]), None);
    }

    #[test]
    fn bins_split_by_uncertainty_with_the_whole_estimates_conventions() {
        // 8 points: uncertainty i (shuffled), distance 0.01 i; one NaN uncertainty, one
        // distance beyond the cap.
        let u = [3.0, 0.0, 7.0, 1.0, f64::NAN, 5.0, 2.0, 6.0, 4.0];
        let d = [0.03, 0.0, 0.9, 0.01, 0.2, 0.05, 0.02, 0.06, 0.04];
        let opts = MetricOptions::default();
        let r = accuracy_by_uncertainty(&u, &d, 4, &opts).unwrap();
        assert_eq!((r.points, r.excluded), (8, 1));
        assert_eq!(r.bins.len(), 4);
        let ranges: Vec<[f64; 2]> = r.bins.iter().map(|b| b.uncertainty).collect();
        assert_eq!(ranges, [[0.0, 1.0], [2.0, 3.0], [4.0, 5.0], [6.0, 7.0]]);
        // Each bin is distance_stats of its own distances; the last drops its 0.9 (drop cap).
        assert_eq!(r.bins[0].accuracy, distance_stats(&[0.0, 0.01], &opts));
        assert_eq!(r.bins[3].accuracy, distance_stats(&[0.06, 0.9], &opts));
        assert_eq!(r.bins[3].accuracy.used, 1);
        // Distances rise with uncertainty among those kept: ρ = 1.
        assert_eq!(r.spearman, Some(1.0));
        // With the clamp, the 0.9 enters at 0.5 and the order still holds.
        let clamp = MetricOptions {
            cap: Cap::Clamp,
            ..opts
        };
        let c = accuracy_by_uncertainty(&u, &d, 4, &clamp).unwrap();
        assert_eq!(c.bins[3].accuracy.used, 2);
        assert_eq!(c.spearman, Some(1.0));
        // More bins than points: one per point. None for 0 bins or no finite uncertainty.
        assert_eq!(
            accuracy_by_uncertainty(&u, &d, 20, &opts)
                .unwrap()
                .bins
                .len(),
            8
        );
        assert!(accuracy_by_uncertainty(&u, &d, 0, &opts).is_none());
        assert!(accuracy_by_uncertainty(&[f64::NAN], &[0.1], 4, &opts).is_none());
    }

    #[test]
    fn equal_count_bins_cover_every_point_once() {
        for n in 1..40usize {
            for k in 1..7usize {
                let u: Vec<f64> = (0..n).map(|i| ((i * 7919) % n) as f64).collect();
                let d = vec![0.01; n];
                let r = accuracy_by_uncertainty(&u, &d, k, &MetricOptions::default()).unwrap();
                let counts: Vec<usize> = r.bins.iter().map(|b| b.accuracy.points).collect();
                assert_eq!(counts.iter().sum::<usize>(), n);
                let (lo, hi) = (counts.iter().min().unwrap(), counts.iter().max().unwrap());
                assert!(hi - lo <= 1, "n {n} k {k}: {counts:?}");
                assert!(r
                    .bins
                    .windows(2)
                    .all(|w| w[0].uncertainty[1] <= w[1].uncertainty[0]));
            }
        }
    }
}
