//! The observed part of the ground-truth cloud: the points some keyframe saw.
//!
//! EuRoC's scanned cloud, and the synthetic cloud of the whole room, include surfaces no
//! keyframe ever saw (the ceiling over a forward-looking camera, walls behind the path).
//! Their ground-truth → mesh distances measure where the camera went, not how well the
//! seen surfaces were reconstructed, and they dominate a completeness RMSE over the whole
//! cloud. Evaluation practice on EuRoC prunes them (MASt3R-SLAM removes "the regions which
//! are not observed by any of the keyframes"; NeRF-SLAM reads a cropped cloud). The
//! synthetic sequence knows the truth, so it writes that pruned cloud beside the whole one
//! (`truth/observed.ply`).
//!
//! A point `X` (world frame, metres) is **observed** when for at least one keyframe `k`
//! (true pose `world_from_cam_k`, metres):
//!
//! ```text
//! p = cam_from_world_k X,  p.z > 0
//! (u, v) = (fx p.x/p.z + cx, fy p.y/p.z + cy)   full-resolution intrinsics (8 × coarse)
//! −½ ≤ u < W − ½  and  −½ ≤ v < H − ½           (some pixel's nearest-neighbour footprint)
//! the segment from the camera centre to X is unobstructed (Scene::visible, 5 mm)
//! ```
//!
//! i.e. exactly the points a fused depth map of a keyframe can reach (the TSDF projects
//! each voxel to its nearest pixel). No depth limit is applied.

use super::world::Scene;
use crate::geom::camera::Intrinsics;
use crate::geom::Se3;
use nalgebra::Vector3;
use rayon::prelude::*;

/// Occlusion tolerance of the visibility test, metres (as the emulated front end's).
const OCCLUSION_TOL: f64 = 0.005;

/// For every point (world frame, metres), whether a keyframe saw it (module docs).
/// `world_from_cam`: true keyframe poses (metres); `k_full`: full-resolution intrinsics;
/// `image_size`: `[H, W]` full-resolution pixels. Independent of the thread count.
pub fn observed_mask(
    scene: &Scene,
    points: &[[f32; 3]],
    world_from_cam: &[Se3],
    k_full: &Intrinsics,
    image_size: [usize; 2],
) -> Vec<bool> {
    let cams: Vec<(Se3, Vector3<f64>)> = world_from_cam
        .iter()
        .map(|w| (w.inverse(), w.translation))
        .collect();
    points
        .par_iter()
        .map(|p| {
            let x = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            cams.iter().any(|(cam_from_world, centre)| {
                let q = cam_from_world.transform_point(&x);
                k_full.project_in_image(&q, image_size).is_some()
                    && scene.visible(centre, &x, OCCLUSION_TOL)
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, UnitQuaternion};

    /// A camera at `eye` looking along `dir` (world frame, metres).
    fn camera(eye: Vector3<f64>, dir: Vector3<f64>) -> Se3 {
        let z = dir.normalize();
        let x = Vector3::new(0.0, 0.0, 1.0).cross(&z).normalize();
        let y = z.cross(&x);
        let r = Rotation3::from_basis_unchecked(&[x, y, z]);
        Se3::new(UnitQuaternion::from_rotation_matrix(&r), eye)
    }

    #[test]
    fn observed_points_match_a_brute_force_depth_test() {
        // Oracle: render each keyframe's depth by ray casting at the pixel the point projects
        // to and accept the point when that pixel's first hit is the point itself.
        let scene = Scene::room();
        let (pts, _) = scene.sample_surfaces(0.2);
        let k = Intrinsics::from_array([40.0, 40.0, 31.5, 23.5]);
        let size = [48, 64];
        let poses = [
            camera(Vector3::new(0.0, -1.0, 1.2), Vector3::new(0.3, 1.0, -0.1)),
            camera(Vector3::new(1.0, 0.5, 1.5), Vector3::new(-1.0, 0.2, -0.3)),
        ];
        let mask = observed_mask(&scene, &pts, &poses, &k, size);
        let mut seen = 0;
        for (p, &m) in pts.iter().zip(&mask) {
            let x = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            let oracle = poses.iter().any(|w| {
                let q = w.inverse().transform_point(&x);
                if q.z <= 0.0 {
                    return false;
                }
                let (u, v) = (k.fx * q.x / q.z + k.cx, k.fy * q.y / q.z + k.cy);
                if u < -0.5 || v < -0.5 || u >= 63.5 || v >= 47.5 {
                    return false;
                }
                let d = x - w.translation;
                match scene.cast(&w.translation, &d, 1e-9) {
                    Some(h) => (h.t - 1.0) * d.norm() >= -OCCLUSION_TOL,
                    None => true,
                }
            });
            assert_eq!(m, oracle, "point {p:?}");
            seen += m as usize;
        }
        // Both outcomes occur: some of the room is seen, most of it is not.
        assert!(seen > 20 && seen < pts.len() / 2, "{seen} of {}", pts.len());
        // No keyframe, nothing observed.
        assert!(!observed_mask(&scene, &pts, &[], &k, size).contains(&true));
    }
}
