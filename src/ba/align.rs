//! Sim(3) alignment of trajectories (Umeyama 1991) and the absolute trajectory error, used to
//! measure what the BA does to a trajectory whose truth is known (synthetic sequences).
//!
//! Given source points `x_i` (estimated camera centres) and target points `y_i` (true
//! centres), find `s, R, t` minimising `Σ ‖y_i − (s R x_i + t)‖²`:
//!
//! ```text
//! μ_x, μ_y the means, σ_x² = mean ‖x − μ_x‖², Σ_xy = mean (y − μ_y)(x − μ_x)ᵀ = U D Vᵀ,
//! S = diag(1, 1, sign(det U · det V)), R = U S Vᵀ, s = tr(D S) / σ_x², t = μ_y − s R μ_x.
//! ```

use nalgebra::Vector3;

use crate::geom::{Se3, Sim3};

/// Camera centre in the world, from a `cam_from_world` pose: `c = −Rᵀ t`.
pub fn camera_center(cam_from_world: &Se3) -> Vector3<f64> {
    cam_from_world.inverse().translation
}

/// The Sim(3) `target_from_source` that best maps `source` onto `target` (least squares);
/// `None` for fewer than 3 points or a degenerate source. The estimator itself is the
/// evaluation's ([`crate::eval::umeyama::umeyama`]); this is its `Vector3` front end.
pub fn umeyama_sim3(source: &[Vector3<f64>], target: &[Vector3<f64>]) -> Option<Sim3> {
    if source.len() != target.len() {
        return None;
    }
    let src: Vec<[f64; 3]> = source.iter().map(|v| [v.x, v.y, v.z]).collect();
    let dst: Vec<[f64; 3]> = target.iter().map(|v| [v.x, v.y, v.z]).collect();
    crate::eval::umeyama::umeyama(&src, &dst, crate::eval::umeyama::AlignKind::Sim3).ok()
}

/// Root-mean-square distance between `target` and `sim · source`.
pub fn rmse(sim: &Sim3, source: &[Vector3<f64>], target: &[Vector3<f64>]) -> f64 {
    let n = source.len().min(target.len());
    if n == 0 {
        return f64::NAN;
    }
    let s: f64 = source
        .iter()
        .zip(target)
        .map(|(x, y)| (y - sim.transform_point(x)).norm_squared())
        .sum();
    (s / n as f64).sqrt()
}

/// Absolute trajectory error after Sim(3) alignment of the camera centres of `est` onto
/// `truth` (both `cam_from_world`), in the units of `truth`. NaN when alignment fails.
pub fn ate_sim3(est: &[Se3], truth: &[Se3]) -> f64 {
    let x: Vec<Vector3<f64>> = est.iter().map(camera_center).collect();
    let y: Vec<Vector3<f64>> = truth.iter().map(camera_center).collect();
    match umeyama_sim3(&x, &y) {
        Some(sim) => rmse(&sim, &x, &y),
        None => f64::NAN,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn recovers_a_known_similarity() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let sim = Sim3 {
            scale: 2.5,
            rotation: UnitQuaternion::from_scaled_axis(Vector3::new(0.3, -1.1, 0.7)),
            translation: Vector3::new(1.0, -2.0, 0.5),
        };
        let x: Vec<Vector3<f64>> = (0..20)
            .map(|_| Vector3::from_fn(|_, _| rng.random_range(-3.0..3.0)))
            .collect();
        let y: Vec<Vector3<f64>> = x.iter().map(|p| sim.transform_point(p)).collect();
        let est = umeyama_sim3(&x, &y).unwrap();
        assert!((est.scale - 2.5).abs() < 1e-10);
        assert!(est.rotation.angle_to(&sim.rotation) < 1e-10);
        assert!((est.translation - sim.translation).norm() < 1e-9);
        assert!(rmse(&est, &x, &y) < 1e-9);
        // Noise: the RMSE is that of the noise, not zero.
        let yn: Vec<Vector3<f64>> = y
            .iter()
            .map(|p| p + Vector3::from_fn(|_, _| rng.random_range(-0.01..0.01)))
            .collect();
        let e = umeyama_sim3(&x, &yn).unwrap();
        let r = rmse(&e, &x, &yn);
        assert!(r > 1e-4 && r < 0.02, "{r}");
    }

    #[test]
    fn reflection_is_not_returned() {
        // A mirrored point set must give a proper rotation (det +1), not a reflection.
        let x = vec![
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(0.0, 1.0, 0.0),
            Vector3::new(0.0, 0.0, 1.0),
        ];
        let y: Vec<Vector3<f64>> = x.iter().map(|p| Vector3::new(p.x, p.y, -p.z)).collect();
        let e = umeyama_sim3(&x, &y).unwrap();
        assert!((e.rotation.to_rotation_matrix().matrix().determinant() - 1.0).abs() < 1e-12);
        assert!(rmse(&e, &x, &y) > 0.1);
        assert!(umeyama_sim3(&x[..2], &y[..2]).is_none());
    }
}
