//! Accuracy, completeness, precision, recall and F-score from nearest-neighbour distances.
//!
//! * accuracy distances `d₁(e) = min_g ‖e − g‖` for every estimated point `e`;
//! * completeness distances `d₂(g) = min_e ‖g − e‖` for every ground-truth point `g`.
//!
//! For each direction, with `N` distances and the cap `D = max_distance`:
//! * `beyond = #{d > D}`, `fraction_beyond = beyond / N`;
//! * [`Cap::Drop`] (default, the paper's "discard"): statistics over `{d ≤ D}` only
//!   (`used = N − beyond`);
//! * [`Cap::Clamp`] (CloudCompare's C2C with a max distance): statistics over
//!   `min(d, D)` for all `N` (`used = N`);
//! * `rmse = sqrt(1/used Σ d²)`, `mean = 1/used Σ d`, `median` = middle value of the sorted
//!   used distances (mean of the two middle values for an even count); all `None` when
//!   `used = 0`.
//!
//! Tanks-and-Temples scores at the threshold `τ` (strict `<`, over **all** points,
//! independently of the cap): `precision = #{d₁ < τ} / N₁`, `recall = #{d₂ < τ} / N₂`,
//! `F = 2PR / (P + R)` (0 when `P + R = 0`).

/// What happens to distances beyond the cap.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Cap {
    /// Discard them from RMSE / mean / median (the paper's protocol).
    #[default]
    Drop,
    /// Replace them by the cap (CloudCompare).
    Clamp,
}

/// Metric parameters.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MetricOptions {
    /// Cap `D` on distances (m).
    pub max_distance: f64,
    /// Drop or clamp beyond the cap.
    pub cap: Cap,
    /// F-score threshold `τ` (m).
    pub tau: f64,
}

impl Default for MetricOptions {
    fn default() -> Self {
        MetricOptions {
            max_distance: 0.5,
            cap: Cap::Drop,
            tau: 0.05,
        }
    }
}

/// Statistics of one direction (accuracy or completeness); distances in metres.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DistanceStats {
    /// Number of query points `N`.
    pub points: usize,
    /// Number of distances entering `rmse`, `mean` and `median`.
    pub used: usize,
    /// Number of distances `> max_distance`.
    pub beyond: usize,
    /// `beyond / points` (0 when there is no point).
    pub fraction_beyond: f64,
    /// Root mean square of the used distances.
    pub rmse: Option<f64>,
    /// Mean of the used distances.
    pub mean: Option<f64>,
    /// Median of the used distances.
    pub median: Option<f64>,
    /// Fraction of all `N` distances `< τ` (precision for accuracy, recall for
    /// completeness).
    pub fraction_below_tau: f64,
}

/// Computes [`DistanceStats`] (module documentation). `+∞` (no neighbour within the search
/// radius) counts as beyond the cap; NaN distances are treated as beyond as well.
pub fn distance_stats(distances: &[f64], opts: &MetricOptions) -> DistanceStats {
    let cap = opts.max_distance;
    let n = distances.len();
    let mut used: Vec<f64> = Vec::with_capacity(n);
    let mut beyond = 0usize;
    let mut below = 0usize;
    for &d in distances {
        if d < opts.tau {
            below += 1;
        }
        if d <= cap {
            used.push(d);
        } else {
            beyond += 1;
            if opts.cap == Cap::Clamp {
                used.push(cap);
            }
        }
    }
    let (rmse, mean, median) = if used.is_empty() {
        (None, None, None)
    } else {
        let m = used.len() as f64;
        let sum: f64 = used.iter().sum();
        let sum2: f64 = used.iter().map(|d| d * d).sum();
        (
            Some((sum2 / m).sqrt()),
            Some(sum / m),
            Some(median(&mut used)),
        )
    };
    DistanceStats {
        points: n,
        used: if opts.cap == Cap::Clamp {
            n
        } else {
            n - beyond
        },
        beyond,
        fraction_beyond: if n == 0 {
            0.0
        } else {
            beyond as f64 / n as f64
        },
        rmse,
        mean,
        median,
        fraction_below_tau: if n == 0 { 0.0 } else { below as f64 / n as f64 },
    }
}

/// Median of a non-empty slice of non-NaN values (reorders it).
fn median(v: &mut [f64]) -> f64 {
    let n = v.len();
    let mid = n / 2;
    let (lower, m, _) = v.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    let m = *m;
    if n % 2 == 1 {
        m
    } else {
        let below = lower.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        0.5 * (below + m)
    }
}

/// `2PR / (P + R)`, 0 when `P + R = 0`.
pub fn fscore(precision: f64, recall: f64) -> f64 {
    if precision + recall > 0.0 {
        2.0 * precision * recall / (precision + recall)
    } else {
        0.0
    }
}

/// Both directions and the F-score.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Metrics {
    /// Estimated → ground truth.
    pub accuracy: DistanceStats,
    /// Ground truth → estimated.
    pub completeness: DistanceStats,
    /// `accuracy.fraction_below_tau`.
    pub precision: f64,
    /// `completeness.fraction_below_tau`.
    pub recall: f64,
    /// `2PR / (P + R)`.
    pub fscore: f64,
}

/// Metrics from accuracy distances (est → gt) and completeness distances (gt → est).
pub fn compute_metrics(accuracy: &[f64], completeness: &[f64], opts: &MetricOptions) -> Metrics {
    let accuracy = distance_stats(accuracy, opts);
    let completeness = distance_stats(completeness, opts);
    let precision = accuracy.fraction_below_tau;
    let recall = completeness.fraction_below_tau;
    Metrics {
        accuracy,
        completeness,
        precision,
        recall,
        fscore: fscore(precision, recall),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: Option<f64>, b: f64) -> bool {
        a.is_some_and(|a| (a - b).abs() <= 1e-15 * b.abs().max(1.0))
    }

    #[test]
    fn drop_and_clamp_differ_as_documented() {
        // Five distances, cap 0.5 m: two are beyond (0.9 and +∞, i.e. not found).
        let d = [0.1, 0.2, 0.3, 0.9, f64::INFINITY];
        let drop = distance_stats(&d, &MetricOptions::default());
        assert_eq!((drop.points, drop.used, drop.beyond), (5, 3, 2));
        assert_eq!(drop.fraction_beyond, 0.4);
        assert!(close(drop.mean, 0.6 / 3.0));
        assert!(close(drop.rmse, ((0.01 + 0.04 + 0.09) / 3.0f64).sqrt()));
        assert_eq!(drop.median, Some(0.2));
        let clamp = distance_stats(
            &d,
            &MetricOptions {
                cap: Cap::Clamp,
                ..Default::default()
            },
        );
        assert_eq!((clamp.points, clamp.used, clamp.beyond), (5, 5, 2));
        assert_eq!(clamp.fraction_beyond, 0.4);
        assert!(close(clamp.mean, 1.6 / 5.0));
        assert!(close(
            clamp.rmse,
            ((0.01 + 0.04 + 0.09 + 0.25 + 0.25) / 5.0f64).sqrt()
        ));
        assert_eq!(clamp.median, Some(0.3));
        // τ = 0.05 → none below; τ = 0.25 → 0.1, 0.2.
        assert_eq!(drop.fraction_below_tau, 0.0);
        let t = distance_stats(
            &d,
            &MetricOptions {
                tau: 0.25,
                ..Default::default()
            },
        );
        assert_eq!(t.fraction_below_tau, 0.4);
    }

    #[test]
    fn median_even_and_empty() {
        let s = distance_stats(&[0.4, 0.1, 0.3, 0.2], &MetricOptions::default());
        assert!(close(s.median, 0.25));
        let e = distance_stats(&[], &MetricOptions::default());
        assert_eq!(
            (e.rmse, e.mean, e.median, e.fraction_beyond),
            (None, None, None, 0.0)
        );
        let all_far = distance_stats(&[1.0, 2.0], &MetricOptions::default());
        assert_eq!((all_far.used, all_far.rmse), (0, None));
    }

    #[test]
    fn fscore_hand_case() {
        // Accuracy: 3 of 4 below 5 cm (0.05 itself is not below); completeness: 1 of 2.
        let acc = [0.01, 0.02, 0.049, 0.05];
        let comp = [0.0, 0.3];
        let m = compute_metrics(&acc, &comp, &MetricOptions::default());
        assert_eq!(m.precision, 0.75);
        assert_eq!(m.recall, 0.5);
        assert!((m.fscore - 0.6).abs() < 1e-15); // 2·0.75·0.5 / 1.25
        assert_eq!(fscore(0.0, 0.0), 0.0);
        assert_eq!(fscore(1.0, 1.0), 1.0);
    }
}
