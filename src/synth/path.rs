//! The camera path, the keyframe timeline, EuRoC-style timestamps and the edge selection.
//!
//! Frames: poses are `world_from_cam` in the ground-truth world W (metres, z up); the camera
//! frame has x right, y down, z forward. The body (IMU) pose is
//! `world_from_body = world_from_cam · cam_from_body`, with `body_from_cam` = EuRoC cam0's
//! `T_BS`.

use nalgebra::{Matrix3, Matrix4, Rotation3, UnitQuaternion, Vector3};

use crate::geom::camera::Intrinsics;
use crate::geom::Se3;

use super::world::Scene;

/// First camera timestamp (ns), the first image of EuRoC V1_01_easy.
pub const T0_NS: u64 = 1_403_715_273_262_142_976;
/// Camera period: 20 Hz.
pub const CAM_PERIOD_NS: u64 = 50_000_000;
/// Ground-truth period: 200 Hz.
pub const GT_PERIOD_NS: u64 = 5_000_000;
/// Offset of the ground-truth grid from the camera grid (1.3 ms, not a multiple of 5 ms, so
/// no ground-truth stamp equals a camera stamp).
pub const GT_OFFSET_NS: u64 = 1_300_000;
/// The camera frame index of keyframe 0 (the ground truth starts before it).
pub const FIRST_FRAME: u64 = 2;

/// EuRoC cam0's `T_BS` (`body_from_cam`, row-major 4×4; calibration facts of the dataset).
pub const EUROC_CAM0_T_BS: [f64; 16] = [
    0.0148655429818,
    -0.999880929698,
    0.00414029679422,
    -0.0216401454975,
    0.999557249008,
    0.0149672133247,
    0.025715529948,
    -0.064676986768,
    -0.0257744366974,
    0.00375618835797,
    0.999660727178,
    0.00981073058949,
    0.0,
    0.0,
    0.0,
    1.0,
];

/// `body_from_cam` of EuRoC cam0 (rotation re-orthonormalised).
pub fn body_from_cam() -> Se3 {
    Se3::from_matrix(&Matrix4::from_row_slice(&EUROC_CAM0_T_BS))
}

/// A smooth closed-loop camera path around the room centre, looking outwards.
#[derive(Clone, Copy, Debug)]
pub struct CameraPath {
    /// Angular rate of the loop around the room centre (rad/s).
    pub omega: f64,
    /// Angle at time 0 (rad).
    pub theta0: f64,
}

impl Default for CameraPath {
    fn default() -> Self {
        CameraPath {
            omega: 0.3,
            theta0: 0.3,
        }
    }
}

impl CameraPath {
    /// `world_from_cam` at time `tau` seconds after the first camera frame.
    ///
    /// Centre `c(θ) = (1.1 cos θ + 0.12 cos(2.3θ + 0.4), 0.8 sin θ + 0.08 sin 1.7θ,
    /// 1.35 + 0.15 sin(0.9θ + 1))` with θ = θ₀ + Ω τ; yaw ψ = θ + 0.45 sin(0.37θ + 0.3) (it
    /// looks outwards and swings), pitch −0.22 + 0.08 sin(0.5θ), roll 0.04 sin(0.8θ + 0.2).
    pub fn world_from_cam(&self, tau: f64) -> Se3 {
        let th = self.theta0 + self.omega * tau;
        let c = Vector3::new(
            1.1 * th.cos() + 0.12 * (2.3 * th + 0.4).cos(),
            0.8 * th.sin() + 0.08 * (1.7 * th).sin(),
            1.35 + 0.15 * (0.9 * th + 1.0).sin(),
        );
        let yaw = th + 0.45 * (0.37 * th + 0.3).sin();
        let pitch = -0.22 + 0.08 * (0.5 * th).sin();
        let roll = 0.04 * (0.8 * th + 0.2).sin();
        let f = Vector3::new(
            pitch.cos() * yaw.cos(),
            pitch.cos() * yaw.sin(),
            pitch.sin(),
        );
        // right = f × up, down = f × right (x right, y down, z forward, right-handed).
        let r0 = f.cross(&Vector3::z()).normalize();
        let d0 = f.cross(&r0);
        let (sr, cr) = roll.sin_cos();
        let right = r0 * cr + d0 * sr;
        let down = f.cross(&right);
        let m = Matrix3::from_columns(&[right, down, f]);
        let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m));
        Se3::new(rot, c)
    }
}

/// The keyframe timeline.
#[derive(Clone, Debug)]
pub struct Timeline {
    /// Camera frames between consecutive keyframes.
    pub stride: u64,
    /// Number of keyframes.
    pub keyframes: usize,
}

impl Timeline {
    /// Camera frame index of keyframe `k`.
    pub fn frame(&self, k: usize) -> u64 {
        FIRST_FRAME + self.stride * k as u64
    }

    /// EuRoC timestamp (ns) of keyframe `k`.
    pub fn stamp(&self, k: usize) -> u64 {
        T0_NS + CAM_PERIOD_NS * self.frame(k)
    }

    /// Seconds since the first camera frame of keyframe `k`.
    pub fn tau(&self, k: usize) -> f64 {
        (CAM_PERIOD_NS * self.frame(k)) as f64 * 1e-9
    }

    /// Ground-truth stamps: a 200 Hz grid offset by 1.3 ms, from before the first camera
    /// frame to one camera period after the last keyframe. Returns `(stamp_ns, tau_s)`.
    pub fn gt_stamps(&self) -> Vec<(u64, f64)> {
        let end = CAM_PERIOD_NS * (self.frame(self.keyframes.saturating_sub(1)) + 2);
        let mut out = Vec::new();
        let mut off = GT_OFFSET_NS;
        while off <= end {
            out.push((T0_NS + off, off as f64 * 1e-9));
            off += GT_PERIOD_NS;
        }
        out
    }
}

/// Inputs of the edge selection.
#[derive(Clone, Debug)]
pub struct EdgeParams {
    /// Temporal radius: all pairs with `|i − j| ≤ radius`, both directions.
    pub radius: usize,
    /// Non-maximum-suppression radius for the long-range pairs.
    pub nms: usize,
    /// Target total edge count (temporal + long-range).
    pub target_edges: usize,
    /// Maximum out-degree of a keyframe.
    pub max_per_frame: usize,
    /// A long-range pair is a candidate only if its mean flow (coarse pixels) is below this.
    pub max_flow: f64,
}

/// Grid of the edge-selection flow distance: `GRID_X × GRID_Y` pixels.
const GRID_X: usize = 8;
/// See [`GRID_X`].
const GRID_Y: usize = 6;

/// The coarse pixels `(u, v)` of the flow-distance grid and the world points they see in
/// keyframe `i` (ray cast in the true scene; `None` when nothing is hit).
pub fn grid_points(
    scene: &Scene,
    k: &Intrinsics,
    hw: [usize; 2],
    world_from_cam: &Se3,
) -> Vec<(f64, f64, Option<Vector3<f64>>)> {
    let (h, w) = (hw[0] as f64, hw[1] as f64);
    let mut out = Vec::with_capacity(GRID_X * GRID_Y);
    for a in 0..GRID_Y {
        for b in 0..GRID_X {
            let u = (b as f64 + 0.5) * (w - 1.0) / GRID_X as f64;
            let v = (a as f64 + 0.5) * (h - 1.0) / GRID_Y as f64;
            let n = k.normalize(u, v);
            let dir = world_from_cam.transform_vector(&Vector3::new(n.x, n.y, 1.0));
            let hit = scene.cast(&world_from_cam.translation, &dir, 1e-9);
            out.push((u, v, hit.map(|h| h.point)));
        }
    }
    out
}

/// The mean optical flow (coarse pixels) from keyframe i (its [`grid_points`]) to the
/// camera `world_from_cam_j`, with points that leave the image or the front of the camera
/// counted as `w` (the grid width): `d_ij = mean_p min(|π_j(X_p) − p|, w)`. Also returns
/// the fraction of grid points that stay in view.
pub fn flow_distance(
    k: &Intrinsics,
    hw: [usize; 2],
    grid_i: &[(f64, f64, Option<Vector3<f64>>)],
    world_from_cam_j: &Se3,
) -> (f64, f64) {
    let (h, w) = (hw[0] as f64, hw[1] as f64);
    let tj_inv = world_from_cam_j.inverse();
    let mut sum = 0.0;
    let mut inview = 0usize;
    for &(u, v, x) in grid_i {
        let Some(x) = x else {
            sum += w;
            continue;
        };
        let pj = tj_inv.transform_point(&x);
        if pj.z <= 0.05 {
            sum += w;
            continue;
        }
        let q = k.project(&pj);
        if q.x < 0.0 || q.y < 0.0 || q.x > w - 1.0 || q.y > h - 1.0 {
            sum += w;
            continue;
        }
        inview += 1;
        sum += ((q.x - u).powi(2) + (q.y - v).powi(2)).sqrt().min(w);
    }
    let n = grid_i.len().max(1) as f64;
    (sum / n, inview as f64 / n)
}

/// DROID-backend-like edge selection: every pair with `|i − j| ≤ radius` in both
/// directions, then long-range pairs ranked by [`flow_distance`] (symmetrised) with
/// non-maximum suppression (`|i − i'| ≤ nms` and `|j − j'| ≤ nms` suppresses), each added in
/// both directions, until `target_edges` or the per-frame cap is reached. Returned sorted by
/// `(ii, jj)`.
pub fn select_edges(
    scene: &Scene,
    k: &Intrinsics,
    hw: [usize; 2],
    world_from_cam: &[Se3],
    p: &EdgeParams,
) -> Vec<(usize, usize)> {
    let n = world_from_cam.len();
    let mut edges: Vec<(usize, usize)> = Vec::new();
    let mut out_deg = vec![0usize; n];
    for (i, deg) in out_deg.iter_mut().enumerate() {
        for j in i.saturating_sub(p.radius)..(i + p.radius + 1).min(n) {
            if i != j {
                edges.push((i, j));
                *deg += 1;
            }
        }
    }
    // Candidates: i < j with j − i > radius.
    let grids: Vec<_> = world_from_cam
        .iter()
        .map(|t| grid_points(scene, k, hw, t))
        .collect();
    let mut cands: Vec<(f64, usize, usize)> = Vec::new();
    for i in 0..n {
        for j in (i + p.radius + 1)..n {
            let (dij, fij) = flow_distance(k, hw, &grids[i], &world_from_cam[j]);
            let (dji, fji) = flow_distance(k, hw, &grids[j], &world_from_cam[i]);
            let d = 0.5 * (dij + dji);
            if fij >= 0.5 && fji >= 0.5 && d < p.max_flow {
                cands.push((d, i, j));
            }
        }
    }
    cands.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
    let mut chosen: Vec<(usize, usize)> = Vec::new();
    for &(_, i, j) in &cands {
        if edges.len() + 2 > p.target_edges {
            break;
        }
        if out_deg[i] >= p.max_per_frame || out_deg[j] >= p.max_per_frame {
            continue;
        }
        let suppressed = chosen
            .iter()
            .any(|&(a, b)| a.abs_diff(i) <= p.nms && b.abs_diff(j) <= p.nms);
        if suppressed {
            continue;
        }
        chosen.push((i, j));
        edges.push((i, j));
        edges.push((j, i));
        out_deg[i] += 1;
        out_deg[j] += 1;
    }
    edges.sort();
    edges
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn body_from_cam_matches_euroc_t_bs() {
        let b = body_from_cam();
        // The cam0 origin sits at (−0.0216, −0.0647, 0.0098) m in the body frame, and camera
        // z is about body z.
        assert!(
            (b.translation - Vector3::new(-0.0216401454975, -0.064676986768, 0.00981073058949))
                .norm()
                < 1e-12
        );
        let z = b.transform_vector(&Vector3::z());
        assert!(z.z > 0.99);
    }

    #[test]
    fn path_is_smooth_inside_the_room_and_clear_of_objects() {
        let path = CameraPath::default();
        let scene = Scene::room();
        let mut prev = path.world_from_cam(0.0);
        for s in 1..2000 {
            let tau = s as f64 * 0.05;
            let t = path.world_from_cam(tau);
            let c = t.translation;
            assert!(
                !scene.inside_object(&c, -0.4),
                "camera within 0.4 m of an object at {tau}"
            );
            assert!(
                (0..3).all(|a| c[a] > scene.room_min[a] + 0.5 && c[a] < scene.room_max[a] - 0.5)
            );
            // Per 50 ms: under 3 cm and 2°.
            let step = prev.inverse().compose(&t).log();
            assert!(step.fixed_rows::<3>(0).norm() < 0.03, "{step}");
            assert!(step.fixed_rows::<3>(3).norm() < 0.035, "{step}");
            // A proper rotation with z forward: the camera y axis points down-ish.
            assert!(t.transform_vector(&Vector3::y()).z < 0.0);
            prev = t;
        }
    }

    #[test]
    fn gt_stamps_never_coincide_with_camera_stamps_and_bracket_them() {
        let tl = Timeline {
            stride: 4,
            keyframes: 10,
        };
        let gt = tl.gt_stamps();
        let cams: Vec<u64> = (0..10).map(|k| tl.stamp(k)).collect();
        assert!(gt.iter().all(|(s, _)| !cams.contains(s)));
        assert!(gt[0].0 < cams[0] && gt[gt.len() - 1].0 > cams[9]);
        assert!(gt.windows(2).all(|w| w[1].0 - w[0].0 == GT_PERIOD_NS));
    }
}
