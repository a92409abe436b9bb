//! Least-squares similarity / rigid alignment of matched points (Umeyama 1991) and of
//! trajectories matched by timestamp (the evo convention).
//!
//! For pairs `(x_i, y_i)`, `i = 1..n`, find `s, R, t` minimising `Σ ‖y_i − (s R x_i + t)‖²`:
//!
//! ```text
//! μx = 1/n Σ x_i,  μy = 1/n Σ y_i,  σx² = 1/n Σ ‖x_i − μx‖²
//! Σxy = 1/n Σ (y_i − μy)(x_i − μx)ᵀ = U D Vᵀ            (SVD)
//! S = I, except S_kk = −1 for the smallest singular value k when det U · det V < 0
//! R = U S Vᵀ,  s = tr(D S) / σx²  (s = 1 for SE(3)),  t = μy − s R μx
//! ```
//!
//! The problem is degenerate (the rotation about a line is free) when fewer than three
//! pairs are given or when the second singular value of `Σxy` vanishes (collinear points):
//! that is an error. Close to it — the second singular value below [`CONDITIONING_WARN`] ×
//! the largest, or fewer than [`MIN_WELL_DETERMINED_PAIRS`] pairs — the fit is returned with
//! [`Alignment::warnings`]: noise in the points then turns the rotation about the line freely
//! while the residual stays small.

use super::EvalError;
use crate::geom::{Se3, Sim3};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

/// Relative threshold on the second singular value of `Σxy` below which the points are
/// considered collinear.
pub const COLLINEAR_RTOL: f64 = 1e-10;

/// Below this ratio of the second to the largest singular value of `Σxy` (the
/// [`Alignment::conditioning`]) the fit is kept but flagged ([`Alignment::warnings`]): the
/// points lie close to a line, and the rotation about it is poorly determined. The second,
/// not the smallest, singular value: points in a plane (any 3 points, a trajectory at constant
/// height) fix the rotation; only near-collinear ones leave an axis free.
///
/// The singular values are variances (m² for points in metres), so 10⁻³ means a spread across
/// the main direction of about 3 % of the spread along it (√10⁻³). The synthetic presets'
/// keyframes give 3.1·10⁻³ (`tiny`, 8 keyframes on a short arc), 0.12 (`small`) and 0.61
/// (`euroc`); the first 3 keyframes of `tiny`, whose Sim(3) is 38° off in rotation with an ATE
/// of 0.4 mm, give 3.2·10⁻⁴.
pub const CONDITIONING_WARN: f64 = 1e-3;

/// Fewer matched pairs than this are kept but flagged ([`Alignment::warnings`]): three or
/// four camera centres determine a Sim(3) with no redundancy against their errors.
pub const MIN_WELL_DETERMINED_PAIRS: usize = 5;

/// Which transform group to fit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AlignKind {
    /// Similarity: rotation, translation and scale (monocular reconstructions).
    Sim3,
    /// Rigid: rotation and translation, scale fixed to 1.
    Se3,
}

/// Fits `dst ≈ s R src + t` by Umeyama's method (module documentation); the scale is fixed
/// to 1 for [`AlignKind::Se3`]. The returned transform maps the `src` frame to the `dst`
/// frame (`dst_from_src`).
pub fn umeyama(src: &[[f64; 3]], dst: &[[f64; 3]], kind: AlignKind) -> Result<Sim3, EvalError> {
    umeyama_conditioned(src, dst, kind).map(|(t, _)| t)
}

/// [`umeyama`] and the conditioning of the fit: the ratio of the second to the largest
/// singular value of `Σxy` (1 for points spread evenly in a plane or in space, → 0 as they
/// approach a line; below [`COLLINEAR_RTOL`] the fit fails).
pub fn umeyama_conditioned(
    src: &[[f64; 3]],
    dst: &[[f64; 3]],
    kind: AlignKind,
) -> Result<(Sim3, f64), EvalError> {
    if src.len() != dst.len() {
        return Err(EvalError::Mismatch {
            what: "umeyama point pairs",
            left: src.len(),
            right: dst.len(),
        });
    }
    let n = src.len();
    if n < 3 {
        return Err(EvalError::Degenerate(format!(
            "alignment needs at least 3 matched points, got {n}"
        )));
    }
    let v = |p: &[f64; 3]| Vector3::new(p[0], p[1], p[2]);
    let nf = n as f64;
    let mu_x = src.iter().map(v).sum::<Vector3<f64>>() / nf;
    let mu_y = dst.iter().map(v).sum::<Vector3<f64>>() / nf;
    let mut sigma_x2 = 0.0;
    let mut cov = Matrix3::zeros();
    for (x, y) in src.iter().zip(dst) {
        let dx = v(x) - mu_x;
        let dy = v(y) - mu_y;
        sigma_x2 += dx.norm_squared();
        cov += dy * dx.transpose();
    }
    sigma_x2 /= nf;
    cov /= nf;
    if !(cov.iter().all(|c| c.is_finite()) && sigma_x2.is_finite()) {
        return Err(EvalError::Degenerate(
            "alignment points are not finite".into(),
        ));
    }
    let svd = cov
        .try_svd(true, true, f64::EPSILON, 10_000)
        .ok_or_else(|| EvalError::Degenerate("SVD of the cross-covariance failed".into()))?;
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(EvalError::Degenerate(
            "SVD of the cross-covariance failed".into(),
        ));
    };
    let d = svd.singular_values;
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| d[b].total_cmp(&d[a]));
    let (d0, d1) = (d[order[0]], d[order[1]]);
    if d0.is_nan() || d0 <= 0.0 || d1 <= COLLINEAR_RTOL * d0 || sigma_x2 <= 0.0 {
        return Err(EvalError::Degenerate(format!(
            "alignment points are collinear or coincident (singular values {d0:.3e}, {d1:.3e})"
        )));
    }
    let mut s_diag = Vector3::new(1.0, 1.0, 1.0);
    if u.determinant() * v_t.determinant() < 0.0 {
        s_diag[order[2]] = -1.0;
    }
    let r = u * Matrix3::from_diagonal(&s_diag) * v_t;
    let scale = match kind {
        AlignKind::Sim3 => d.dot(&s_diag) / sigma_x2,
        AlignKind::Se3 => 1.0,
    };
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let translation = mu_y - scale * (rotation * mu_x);
    Ok((
        Sim3 {
            scale,
            rotation,
            translation,
        },
        d1 / d0,
    ))
}

/// Result of a trajectory alignment.
#[derive(Clone, Debug, PartialEq)]
pub struct Alignment {
    /// Maps estimated-world positions into the ground-truth world: `p_gt = s R p_est + t`.
    pub gt_from_est: Sim3,
    /// Number of timestamp-matched pose pairs used.
    pub matched: usize,
    /// Absolute trajectory error (RMSE of camera-centre distances, ground-truth units)
    /// before alignment: `sqrt(1/n Σ ‖p_gt,i − p_est,i‖²)`.
    pub rmse_before: f64,
    /// The same after alignment: `sqrt(1/n Σ ‖p_gt,i − (s R p_est,i + t)‖²)`.
    pub rmse_after: f64,
    /// The second over the largest singular value of the pairs' cross-covariance `Σxy`
    /// ([`umeyama_conditioned`]): near 0 when the camera centres lie close to a line.
    pub conditioning: f64,
}

impl Alignment {
    /// Why the fit may be poorly determined although it did not fail: fewer than
    /// [`MIN_WELL_DETERMINED_PAIRS`] pairs, or a [`Alignment::conditioning`] below
    /// [`CONDITIONING_WARN`] (nearly collinear camera centres). Empty when neither holds.
    pub fn warnings(&self) -> Vec<String> {
        alignment_warnings(self.matched, Some(self.conditioning))
    }
}

/// The warnings of [`Alignment::warnings`] from the number of pairs and the conditioning
/// (`None`: not known, e.g. a report written before it was recorded).
pub fn alignment_warnings(matched: usize, conditioning: Option<f64>) -> Vec<String> {
    let mut w = Vec::new();
    if matched < MIN_WELL_DETERMINED_PAIRS {
        w.push(format!(
            "trajectory alignment: only {matched} keyframes matched the ground truth (fewer \
             than {MIN_WELL_DETERMINED_PAIRS}): the Sim(3) fit has little or no redundancy \
             and its rotation may be wrong although the ATE after it is small"
        ));
    }
    if let Some(c) = conditioning.filter(|c| *c < CONDITIONING_WARN) {
        w.push(format!(
            "trajectory alignment: the matched camera positions are nearly collinear (second \
             / largest singular value of their cross-covariance {c:.2e} < {CONDITIONING_WARN:e}): \
             the rotation about the trajectory's line is poorly determined"
        ));
    }
    w
}

/// Pairs `(est index, gt index)`: each estimated timestamp is matched to the nearest
/// ground-truth timestamp (ties to the earlier one) when `|Δt| ≤ tolerance_ns`. Estimated
/// poses without a match are skipped; the output follows the estimated order.
pub fn match_timestamps(est: &[i64], gt: &[i64], tolerance_ns: i64) -> Vec<(usize, usize)> {
    let mut order: Vec<usize> = (0..gt.len()).collect();
    order.sort_by_key(|&j| (gt[j], j));
    let sorted: Vec<i64> = order.iter().map(|&j| gt[j]).collect();
    let tol = tolerance_ns.max(0) as u64;
    let mut out = Vec::new();
    for (i, &t) in est.iter().enumerate() {
        let k = sorted.partition_point(|&g| g < t);
        let mut best: Option<(u64, usize)> = None;
        for c in [k.checked_sub(1), Some(k)].into_iter().flatten() {
            if let Some(&g) = sorted.get(c) {
                let dt = g.abs_diff(t);
                if best.is_none_or(|(b, _)| dt < b) {
                    best = Some((dt, c));
                }
            }
        }
        if let Some((dt, c)) = best {
            if dt <= tol {
                out.push((i, order[c]));
            }
        }
    }
    out
}

/// Aligns an estimated trajectory to the ground truth by Sim(3) Umeyama on the camera
/// centres (the translations of `world_from_cam`), after matching timestamps (ns) within
/// `tolerance_ns` (never by equality). Both trajectories must give the same physical point
/// (e.g. the cam0 centre: convert EuRoC's `world_from_body` with `T_BS` first).
pub fn align_trajectories(
    est: &[(i64, Se3)],
    gt: &[(i64, Se3)],
    tolerance_ns: i64,
) -> Result<Alignment, EvalError> {
    align_trajectories_with(est, gt, tolerance_ns, AlignKind::Sim3)
}

/// [`align_trajectories`] with the transform group chosen (`Se3`: scale fixed to 1).
pub fn align_trajectories_with(
    est: &[(i64, Se3)],
    gt: &[(i64, Se3)],
    tolerance_ns: i64,
    kind: AlignKind,
) -> Result<Alignment, EvalError> {
    if tolerance_ns < 0 {
        return Err(EvalError::InvalidOption {
            name: "timestamp tolerance (ns)",
            value: tolerance_ns as f64,
            reason: "must be ≥ 0",
        });
    }
    let te: Vec<i64> = est.iter().map(|p| p.0).collect();
    let tg: Vec<i64> = gt.iter().map(|p| p.0).collect();
    let pairs = match_timestamps(&te, &tg, tolerance_ns);
    if pairs.len() < 3 {
        return Err(EvalError::TooFewMatches {
            matched: pairs.len(),
            est: est.len(),
            gt: gt.len(),
            tolerance_ns,
        });
    }
    let a = |v: &Vector3<f64>| [v[0], v[1], v[2]];
    let src: Vec<[f64; 3]> = pairs
        .iter()
        .map(|&(i, _)| a(&est[i].1.translation))
        .collect();
    let dst: Vec<[f64; 3]> = pairs
        .iter()
        .map(|&(_, j)| a(&gt[j].1.translation))
        .collect();
    let (gt_from_est, conditioning) = umeyama_conditioned(&src, &dst, kind)?;
    let rmse = |f: &dyn Fn(&Vector3<f64>) -> Vector3<f64>| {
        let sum: f64 = src
            .iter()
            .zip(&dst)
            .map(|(x, y)| (Vector3::from(*y) - f(&Vector3::from(*x))).norm_squared())
            .sum();
        (sum / src.len() as f64).sqrt()
    };
    Ok(Alignment {
        gt_from_est,
        matched: pairs.len(),
        rmse_before: rmse(&|x| *x),
        rmse_after: rmse(&|x| gt_from_est.transform_point(x)),
        conditioning,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector6;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn known() -> Sim3 {
        Sim3 {
            scale: 2.7,
            rotation: UnitQuaternion::from_scaled_axis(Vector3::new(0.3, -1.1, 0.7)),
            translation: Vector3::new(1.5, -0.25, 3.0),
        }
    }

    fn trajectory(rng: &mut ChaCha8Rng, n: usize) -> Vec<(i64, Se3)> {
        (0..n)
            .map(|i| {
                let xi: Vector6<f64> = Vector6::from_fn(|_, _| rng.random_range(-1.0..1.0));
                (1_000_000_000 + i as i64 * 50_000_000, Se3::exp(&xi))
            })
            .collect()
    }

    #[test]
    fn recovers_known_sim3_from_noise_free_trajectories() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let est = trajectory(&mut rng, 40);
        let t = known();
        // GT sampled at 200 Hz with a 1 ms offset: matching must use the tolerance.
        let mut gt: Vec<(i64, Se3)> = Vec::new();
        for (ts, pose) in &est {
            gt.push((ts + 1_000_000, t.transform_pose(pose)));
            gt.push((ts + 7_000_000, Se3::identity()));
        }
        gt.reverse(); // unsorted on purpose
        let al = align_trajectories(&est, &gt, 2_000_000).unwrap();
        assert_eq!(al.matched, 40);
        assert!((al.gt_from_est.scale - t.scale).abs() < 1e-9);
        assert!(al.gt_from_est.rotation.angle_to(&t.rotation) < 1e-9);
        assert!((al.gt_from_est.translation - t.translation).norm() < 1e-9);
        assert!(al.rmse_after < 1e-9);
        assert!(al.rmse_before > 0.5);
        // Equality-only matching would find nothing.
        assert!(matches!(
            align_trajectories(&est, &gt, 0),
            Err(EvalError::TooFewMatches { matched: 0, .. })
        ));
    }

    #[test]
    fn se3_keeps_unit_scale_and_recovers_rigid() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let est = trajectory(&mut rng, 10);
        let mut t = known();
        t.scale = 1.0;
        let gt: Vec<(i64, Se3)> = est
            .iter()
            .map(|(ts, p)| (*ts, t.transform_pose(p)))
            .collect();
        let al = align_trajectories_with(&est, &gt, 0, AlignKind::Se3).unwrap();
        assert_eq!(al.gt_from_est.scale, 1.0);
        assert!(al.gt_from_est.rotation.angle_to(&t.rotation) < 1e-9);
        assert!((al.gt_from_est.translation - t.translation).norm() < 1e-9);
        // A scaled GT cannot be matched exactly by SE(3).
        let mut ts = known();
        ts.scale = 3.0;
        let gt: Vec<(i64, Se3)> = est
            .iter()
            .map(|(s, p)| (*s, ts.transform_pose(p)))
            .collect();
        let rigid = align_trajectories_with(&est, &gt, 0, AlignKind::Se3).unwrap();
        assert!(rigid.rmse_after > 0.1);
        let sim = align_trajectories(&est, &gt, 0).unwrap();
        assert!(sim.rmse_after < 1e-9);
    }

    #[test]
    fn reflection_is_not_returned_for_planar_points() {
        // Coplanar points: rank-2 covariance, det fix must keep a proper rotation.
        let src: Vec<[f64; 3]> = (0..12)
            .map(|i| {
                let a = i as f64 * 0.5;
                [a.cos() * (1.0 + 0.1 * i as f64), a.sin(), 0.0]
            })
            .collect();
        let t = known();
        let dst: Vec<[f64; 3]> = src
            .iter()
            .map(|p| {
                let q = t.transform_point(&Vector3::from(*p));
                [q[0], q[1], q[2]]
            })
            .collect();
        let s = umeyama(&src, &dst, AlignKind::Sim3).unwrap();
        assert!(s.rotation.angle_to(&t.rotation) < 1e-9);
        assert!((s.scale - t.scale).abs() < 1e-9);
    }

    #[test]
    fn mirrored_points_give_the_best_proper_rotation_not_the_mirror() {
        // dst = diag(1, 1, −1) · src: the unconstrained optimum is a reflection
        // (det U · det V < 0), which the sign fix must turn into the best rotation. On a full
        // factorial grid (x ∈ −2..2, y ∈ −1..1, z = ±0.05) the covariance is diagonal with z
        // the smallest spread, so the best proper rotation is exactly the identity (the
        // mirror flips only the thin direction; any rotation that undoes it costs more).
        let mut src: Vec<[f64; 3]> = Vec::new();
        for x in -2..=2 {
            for y in -1..=1 {
                for z in [-0.05, 0.05] {
                    src.push([x as f64, y as f64, z]);
                }
            }
        }
        let dst: Vec<[f64; 3]> = src.iter().map(|p| [p[0], p[1], -p[2]]).collect();
        for kind in [AlignKind::Sim3, AlignKind::Se3] {
            let s = umeyama(&src, &dst, kind).unwrap();
            let r = s.rotation.to_rotation_matrix();
            assert!((r.matrix().determinant() - 1.0).abs() < 1e-12, "{kind:?}");
            assert!(
                s.rotation.angle() < 1e-6,
                "{kind:?}: {}",
                s.rotation.angle()
            );
        }
    }

    type Poses = Vec<(i64, Se3)>;

    /// `n` camera poses 1 s apart over 1 m along x, `off` metres off the line in y and z (an arc),
    /// in the `est` frame; and the same poses mapped by [`known`] into the `gt` frame.
    fn near_line(n: usize, off: f64) -> (Poses, Poses) {
        let t = known();
        let est: Vec<(i64, Se3)> = (0..n)
            .map(|i| {
                let x = i as f64 / (n - 1) as f64;
                let p = Vector3::new(x, off * (std::f64::consts::PI * x).sin(), off * x * x);
                (
                    i as i64 * 1_000_000_000,
                    Se3::new(UnitQuaternion::identity(), p),
                )
            })
            .collect();
        let gt = est.iter().map(|(s, p)| (*s, t.transform_pose(p))).collect();
        (est, gt)
    }

    #[test]
    fn near_degenerate_alignments_are_kept_with_warnings() {
        // Well spread (the known helper's random poses): no warning.
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let est = trajectory(&mut rng, 20);
        let t = known();
        let gt: Vec<(i64, Se3)> = est.iter().map(|(s, p)| (*s, t.transform_pose(p))).collect();
        let a = align_trajectories(&est, &gt, 0).unwrap();
        assert!(a.conditioning > 0.05, "{}", a.conditioning);
        assert!(a.warnings().is_empty(), "{:?}", a.warnings());
        // Four matched poses: fitted, but flagged for their number.
        let a = align_trajectories(&est[..4], &gt[..4], 0).unwrap();
        let w = a.warnings();
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(
            w[0].contains("only 4 keyframes") && w[0].contains("fewer than 5"),
            "{w:?}"
        );
        // Twenty poses 1 cm off a 1 m line: the second singular value is ~10⁻⁴ of the
        // largest, below the 10⁻³ threshold; noise-free, the fit is still exact.
        let (est, gt) = near_line(20, 0.01);
        let a = align_trajectories(&est, &gt, 0).unwrap();
        assert!(a.conditioning < CONDITIONING_WARN, "{}", a.conditioning);
        assert!(a.gt_from_est.rotation.angle_to(&t.rotation) < 1e-6);
        let w = a.warnings();
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(w[0].contains("nearly collinear"), "{w:?}");
        // 20 cm off the line: well conditioned, no warning.
        let (est, gt) = near_line(20, 0.2);
        let a = align_trajectories(&est, &gt, 0).unwrap();
        assert!(a.conditioning > CONDITIONING_WARN, "{}", a.conditioning);
        assert!(a.warnings().is_empty(), "{:?}", a.warnings());
        // The near-line case is where noise turns the rotation about the line: 0.1 mm of
        // noise on 5 poses 1 mm off a 10 cm line moves the rotation by degrees.
        let (est, _) = near_line(5, 0.01);
        let est: Vec<(i64, Se3)> = est
            .iter()
            .map(|(s, p)| (*s, Se3::new(p.rotation, p.translation * 0.1)))
            .collect();
        let mut gt: Vec<(i64, Se3)> = est.iter().map(|(s, p)| (*s, t.transform_pose(p))).collect();
        for (k, (_, p)) in gt.iter_mut().enumerate() {
            let e = 1e-4 * if k % 2 == 0 { 1.0 } else { -1.0 };
            p.translation += Vector3::new(0.0, e, -e);
        }
        let a = align_trajectories(&est, &gt, 0).unwrap();
        assert!(a.conditioning < CONDITIONING_WARN, "{}", a.conditioning);
        assert!(
            a.gt_from_est.rotation.angle_to(&t.rotation) > 1f64.to_radians(),
            "{}",
            a.gt_from_est.rotation.angle_to(&t.rotation).to_degrees()
        );
        assert!(!a.warnings().is_empty());
        // Exact degeneracy stays an error.
        let (est, gt) = near_line(10, 0.0);
        assert!(matches!(
            align_trajectories(&est, &gt, 0),
            Err(EvalError::Degenerate(_))
        ));
    }

    #[test]
    fn degenerate_inputs_are_errors() {
        let p = |x: f64| [x, 2.0 * x, -x];
        assert!(matches!(
            umeyama(&[p(0.0), p(1.0)], &[p(0.0), p(1.0)], AlignKind::Sim3),
            Err(EvalError::Degenerate(_))
        ));
        let line: Vec<[f64; 3]> = (0..10).map(|i| p(i as f64)).collect();
        assert!(matches!(
            umeyama(&line, &line, AlignKind::Sim3),
            Err(EvalError::Degenerate(_))
        ));
        let same = vec![[1.0, 1.0, 1.0]; 5];
        assert!(umeyama(&same, &same, AlignKind::Sim3).is_err());
        assert!(umeyama(&line, &line[..5], AlignKind::Sim3).is_err());
        // Two matched poses only.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let est = trajectory(&mut rng, 2);
        assert!(matches!(
            align_trajectories(&est, &est, 10),
            Err(EvalError::TooFewMatches { matched: 2, .. })
        ));
        assert!(align_trajectories(&est, &est, -1).is_err());
    }

    #[test]
    fn timestamp_matching_picks_nearest_within_tolerance() {
        let gt = [100, 0, 50, 200];
        let est = [49, 76, 74, 160, 260, 75];
        // 49→50 (idx 2); 76→100 (idx 0, |24| vs |26|); 74→50; 160→200 (40 > 30: none);
        // 260: none; 75: tie 50/100 → earlier (50).
        assert_eq!(
            match_timestamps(&est, &gt, 30),
            vec![(0, 2), (1, 0), (2, 2), (5, 2)]
        );
        assert!(match_timestamps(&[i64::MAX], &[i64::MIN], i64::MAX).is_empty());
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]

        /// Noise-free correspondences under any Sim(3) — scale over 2.6 decades, any
        /// rotation, far translations — give that Sim(3) back, and the SE(3) fit of a rigid
        /// motion its rotation and translation with scale 1.
        #[test]
        fn recovers_any_sim3_from_noise_free_points(
            scale in 0.05f64..20.0,
            axis in proptest::array::uniform3(-3.0f64..3.0),
            t in proptest::array::uniform3(-100.0f64..100.0),
            n in 4usize..40,
            seed in proptest::prelude::any::<u64>(),
        ) {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let src: Vec<[f64; 3]> = (0..n)
                .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)))
                .collect();
            let truth = Sim3 {
                scale,
                rotation: UnitQuaternion::from_scaled_axis(Vector3::from(axis)),
                translation: Vector3::from(t),
            };
            let map = |s: &Sim3| -> Vec<[f64; 3]> {
                src.iter()
                    .map(|p| s.transform_point(&Vector3::from(*p)).into())
                    .collect()
            };
            let fit = umeyama(&src, &map(&truth), AlignKind::Sim3).unwrap();
            proptest::prop_assert!((fit.scale / scale - 1.0).abs() < 1e-9, "{} vs {scale}", fit.scale);
            proptest::prop_assert!(fit.rotation.angle_to(&truth.rotation) < 1e-8);
            proptest::prop_assert!((fit.translation - truth.translation).norm() < 1e-8 * (1.0 + scale));
            let rigid = Sim3 { scale: 1.0, ..truth };
            let fit = umeyama(&src, &map(&rigid), AlignKind::Se3).unwrap();
            proptest::prop_assert_eq!(fit.scale, 1.0);
            proptest::prop_assert!(fit.rotation.angle_to(&truth.rotation) < 1e-8);
            proptest::prop_assert!((fit.translation - truth.translation).norm() < 1e-8);
        }
    }
}
