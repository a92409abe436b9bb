//! Rendering: the raw 752×480 EuRoC cam0 image (distorted, through the real calibration) and
//! the undistorted front-end image (pinhole `K_fe` at the front end's resolution) with its
//! true depth and surface labels; the texture measure of the front-end image.
//!
//! Units: intensities in [0, 1] (raw images are quantised to 8 bits); depths are the z
//! coordinate in the camera frame, in metres (the ground-truth world's unit).

use nalgebra::Vector3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::geom::camera::{Intrinsics, PinholeRadTan};
use crate::geom::Se3;

use super::world::{Scene, LABEL_NONE};
use super::{gauss, stream_seed};

/// One keyframe as the front end saw it, at full front-end resolution `H × W`.
#[derive(Clone, Debug)]
pub struct FeFrame {
    /// Noise-free shaded intensity in [0, 1], row-major `H × W`.
    pub intensity: Vec<f32>,
    /// True depth (camera z, metres), `H × W`; 0 where no surface (never inside the room).
    pub depth: Vec<f32>,
    /// Surface label per pixel (see [`super::world`]).
    pub label: Vec<u8>,
}

/// Ray-casts the front-end image: pixel `(x, y)` looks along `R_wc · ((x − cx)/fx,
/// (y − cy)/fy, 1)`, so the ray parameter of the hit is its depth.
pub fn render_frontend(
    scene: &Scene,
    k: &Intrinsics,
    hw: [usize; 2],
    world_from_cam: &Se3,
) -> FeFrame {
    let [h, w] = hw;
    let mut intensity = vec![0f32; h * w];
    let mut depth = vec![0f32; h * w];
    let mut label = vec![LABEL_NONE; h * w];
    intensity
        .par_chunks_mut(w)
        .zip(depth.par_chunks_mut(w))
        .zip(label.par_chunks_mut(w))
        .enumerate()
        .for_each(|(y, ((irow, drow), lrow))| {
            for x in 0..w {
                let n = k.normalize(x as f64, y as f64);
                let dir = world_from_cam.transform_vector(&Vector3::new(n.x, n.y, 1.0));
                if let Some(hit) = scene.cast(&world_from_cam.translation, &dir, 1e-9) {
                    irow[x] = scene.shade(&hit) as f32;
                    drow[x] = hit.t as f32;
                    lrow[x] = scene.label(hit.surface);
                }
            }
        });
    FeFrame {
        intensity,
        depth,
        label,
    }
}

/// The texture measure of each coarse pixel: `t = √λ_min(J)`, where
/// `J = mean_{8×8 window} ∇I ∇Iᵀ` is the structure tensor of the front-end image over the
/// window of full-res pixels `[8u − 3, 8u + 4] × [8v − 3, 8v + 4]` (clamped to the image),
/// with central-difference gradients in intensity per 1/128 of the image width (per-pixel
/// differences times `W/128`, so that the measure of a smooth texture does not depend on the
/// front-end resolution). `t` is small on
/// textureless surfaces and along 1-D edges (the aperture problem), large at corners and in
/// 2-D texture. Returns `h × w` values.
pub fn texture_measure(intensity: &[f32], hw: [usize; 2]) -> Vec<f32> {
    let [hh, ww] = hw;
    let (h, w) = (hh / 8, ww / 8);
    let gs = 0.5 * ww as f64 / 128.0;
    let at = |x: usize, y: usize| intensity[y * ww + x] as f64;
    let mut out = vec![0f32; h * w];
    out.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
        for (u, o) in row.iter_mut().enumerate() {
            let (mut jxx, mut jxy, mut jyy, mut cnt) = (0.0, 0.0, 0.0, 0.0);
            let y0 = (8 * v).saturating_sub(3);
            let y1 = (8 * v + 4).min(hh - 1);
            let x0 = (8 * u).saturating_sub(3);
            let x1 = (8 * u + 4).min(ww - 1);
            for y in y0..=y1 {
                for x in x0..=x1 {
                    let gx = gs * (at((x + 1).min(ww - 1), y) - at(x.saturating_sub(1), y));
                    let gy = gs * (at(x, (y + 1).min(hh - 1)) - at(x, y.saturating_sub(1)));
                    jxx += gx * gx;
                    jxy += gx * gy;
                    jyy += gy * gy;
                    cnt += 1.0;
                }
            }
            let (a, b, c) = (jxx / cnt, jxy / cnt, jyy / cnt);
            // λ_min of [[a, b], [b, c]].
            let lmin = 0.5 * (a + c) - (0.25 * (a - c) * (a - c) + b * b).sqrt();
            *o = lmin.max(0.0).sqrt() as f32;
        }
    });
    out
}

/// Unit-z camera rays of the raw image's (sub-)pixels through the real distortion:
/// `ss × ss` samples per pixel at offsets `(i + 0.5)/ss − 0.5`, `None` where undistortion
/// fails. Layout: `[row][col][sample]`.
pub fn raw_rays(cam: &PinholeRadTan, ss: usize) -> Vec<Option<[f64; 3]>> {
    let [w, h] = cam.resolution;
    let mut rays = vec![None; w * h * ss * ss];
    rays.par_chunks_mut(w * ss * ss)
        .enumerate()
        .for_each(|(y, row)| {
            for x in 0..w {
                for sy in 0..ss {
                    for sx in 0..ss {
                        let u = x as f64 + (sx as f64 + 0.5) / ss as f64 - 0.5;
                        let v = y as f64 + (sy as f64 + 0.5) / ss as f64 - 0.5;
                        row[(x * ss + sy) * ss + sx] =
                            cam.pixel_to_ray(u, v).map(|r| [r.x, r.y, r.z]);
                    }
                }
            }
        });
    rays
}

/// Renders the raw 8-bit grayscale image (`W × H` of `cam`, row-major) of a camera at
/// `world_from_cam`: the mean shaded intensity over the `ss²` sub-pixel rays, plus Gaussian
/// sensor noise of σ = `noise` (intensity units), quantised to 8 bits. The noise of row `y`
/// comes from its own ChaCha8 stream seeded by `(seed, frame, y)`.
#[allow(clippy::too_many_arguments)]
pub fn render_raw(
    scene: &Scene,
    cam: &PinholeRadTan,
    rays: &[Option<[f64; 3]>],
    ss: usize,
    world_from_cam: &Se3,
    seed: u64,
    frame: u64,
    noise: f64,
) -> Vec<u8> {
    let [w, h] = cam.resolution;
    let mut img = vec![0u8; w * h];
    let n2 = (ss * ss) as f64;
    img.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(seed, 0x7261_7700, frame, y as u64));
        for (x, px) in row.iter_mut().enumerate() {
            let mut acc = 0.0;
            for s in 0..ss * ss {
                let Some(Some(r)) = rays.get((y * w + x) * ss * ss + s) else {
                    continue;
                };
                let dir = world_from_cam.transform_vector(&Vector3::new(r[0], r[1], r[2]));
                if let Some(hit) = scene.cast(&world_from_cam.translation, &dir, 1e-9) {
                    acc += scene.shade(&hit);
                }
            }
            let val = acc / n2 + noise * gauss(&mut rng);
            *px = (val * 255.0).round().clamp(0.0, 255.0) as u8;
        }
    });
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn structure_tensor_measure_separates_corners_edges_and_flat() {
        let hw = [32, 32];
        // Flat image, a vertical edge (1-D), and a checkerboard (2-D).
        let flat = vec![0.5f32; 32 * 32];
        let edge: Vec<f32> = (0..32 * 32)
            .map(|i| if i % 32 < 13 { 0.2 } else { 0.8 })
            .collect();
        let check: Vec<f32> = (0..32 * 32)
            .map(|i| {
                if ((i % 32) / 3 + (i / 32) / 3) % 2 == 0 {
                    0.2
                } else {
                    0.8
                }
            })
            .collect();
        let tf = texture_measure(&flat, hw);
        let te = texture_measure(&edge, hw);
        let tc = texture_measure(&check, hw);
        assert!(tf.iter().all(|&t| t == 0.0));
        // The edge has strong gradients but only in x: λ_min = 0.
        assert!(te.iter().all(|&t| t < 1e-6), "{te:?}");
        assert!(tc.iter().all(|&t| t > 0.02), "{tc:?}");
    }

    #[test]
    fn frontend_depth_is_the_camera_z_of_the_hit() {
        let scene = Scene::room();
        let k = Intrinsics::from_array([20.0, 20.0, 16.0, 12.0]);
        let pose = super::super::path::CameraPath::default().world_from_cam(0.0);
        let f = render_frontend(&scene, &k, [24, 32], &pose);
        let inv = pose.inverse();
        for &(x, y) in &[(0usize, 0usize), (16, 12), (31, 23), (5, 17)] {
            let z = f.depth[y * 32 + x] as f64;
            assert!(z > 0.3);
            let n = k.normalize(x as f64, y as f64);
            let p = pose.transform_point(&Vector3::new(n.x * z, n.y * z, z));
            // The back-projected point lies on a surface: a ray to it hits it.
            let h = scene
                .cast(&pose.translation, &(p - pose.translation), 1e-9)
                .unwrap();
            assert!((h.t - 1.0).abs() < 1e-5);
            assert!((inv.transform_point(&p).z - z).abs() < 1e-4);
        }
    }
}
