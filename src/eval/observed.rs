//! Pruning a ground-truth cloud to the region the keyframes observed, by z-buffer.
//!
//! Completeness over a scanned cloud counts every surface the scanner saw, including those no
//! keyframe ever looked at; EuRoC practice removes them (docs/evaluation.md). A synthetic
//! sequence knows exactly what was seen (`truth/observed.ply`, `crate::synth::observed`); for
//! a real dataset the cloud itself is the only geometry, so visibility is decided by a
//! z-buffer of the cloud in each keyframe:
//!
//! ```text
//! for each keyframe k (true world_from_cam_k, metres; full-resolution intrinsics, H × W):
//!   p = cam_from_world_k X,  p.z > 0,  (u, v) = (fx p.x/p.z + cx, fy p.y/p.z + cy)
//!   in the image: −½ ≤ u < W − ½, −½ ≤ v < H − ½
//!   cell c = (⌊(u + ½)/s⌋, ⌊(v + ½)/s⌋)            s = cell size, pixels
//!   Z_k(c) = min p.z over the cloud's points in c
//! X is observed when some keyframe has it in the image with p.z ≤ Z_k(c) (1 + r) + a
//! ```
//!
//! The cells are coarser than a pixel so that the front surface's points cover them without
//! gaps (a sparse front surface would otherwise let the surface behind it show through);
//! the tolerances `a` (metres) and `r` absorb the depth spread of one surface inside a
//! cell. Points just behind a foreground edge are counted as hidden (conservative). The
//! result does not depend on the thread count.

use crate::geom::camera::Intrinsics;
use crate::geom::Se3;
use nalgebra::Vector3;
use rayon::prelude::*;

/// Z-buffer parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ZBufferParams {
    /// Cell size, metres at the keyframe's median depth of the points in its image
    /// (converted to pixels per keyframe: `s = max(1, cell · fx / median z)`).
    pub cell_m: f64,
    /// Absolute depth tolerance, metres.
    pub abs_tol: f64,
    /// Relative depth tolerance.
    pub rel_tol: f64,
}

impl Default for ZBufferParams {
    /// 5 cm cells, 3 cm + 3 % of the depth.
    fn default() -> Self {
        ZBufferParams {
            cell_m: 0.05,
            abs_tol: 0.03,
            rel_tol: 0.03,
        }
    }
}

/// For every point (world frame, metres), whether a keyframe observed it (module docs).
/// `world_from_cam`: the keyframes' true poses (metres); `k_full`: full-resolution
/// intrinsics; `image_size`: `[H, W]` pixels.
pub fn observed_by_zbuffer(
    points: &[[f32; 3]],
    world_from_cam: &[Se3],
    k_full: &Intrinsics,
    image_size: [usize; 2],
    p: &ZBufferParams,
) -> Vec<bool> {
    let n = points.len();
    let [h, w] = image_size;
    // The pixel and depth of point `x` in camera `cam_from_world`, when in the image.
    let project = |cam_from_world: &Se3, x: &[f32; 3]| -> Option<(f64, f64, f64)> {
        let q =
            cam_from_world.transform_point(&Vector3::new(x[0] as f64, x[1] as f64, x[2] as f64));
        let uv = k_full.project_in_image(&q, image_size)?;
        Some((uv.x, uv.y, q.z))
    };
    world_from_cam
        .par_iter()
        .fold(
            || vec![false; n],
            |mut seen, world_from_cam| {
                let cam_from_world = world_from_cam.inverse();
                let proj: Vec<Option<(f64, f64, f64)>> =
                    points.iter().map(|x| project(&cam_from_world, x)).collect();
                let mut zs: Vec<f64> = proj.iter().flatten().map(|&(_, _, z)| z).collect();
                if zs.is_empty() {
                    return seen;
                }
                let mid = zs.len() / 2;
                let (_, &mut z_med, _) = zs.select_nth_unstable_by(mid, f64::total_cmp);
                let s = (p.cell_m * k_full.fx / z_med).max(1.0);
                let cw = ((w as f64 + 1.0) / s).ceil() as usize;
                let ch = ((h as f64 + 1.0) / s).ceil() as usize;
                let cell = |u: f64, v: f64| -> usize {
                    let cx = (((u + 0.5) / s) as usize).min(cw - 1);
                    let cy = (((v + 0.5) / s) as usize).min(ch - 1);
                    cy * cw + cx
                };
                let mut zmin = vec![f64::INFINITY; cw * ch];
                for &(u, v, z) in proj.iter().flatten() {
                    let c = cell(u, v);
                    if z < zmin[c] {
                        zmin[c] = z;
                    }
                }
                for (s, pr) in seen.iter_mut().zip(&proj) {
                    if let Some((u, v, z)) = *pr {
                        *s |= z <= zmin[cell(u, v)] * (1.0 + p.rel_tol) + p.abs_tol;
                    }
                }
                seen
            },
        )
        .reduce(
            || vec![false; n],
            |mut a, b| {
                for (x, y) in a.iter_mut().zip(b) {
                    *x |= y;
                }
                a
            },
        )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::world::Scene;

    #[test]
    fn zbuffer_agrees_with_exact_visibility_on_the_synthetic_room() {
        // Oracle: the synthetic scene's exact visibility (ray casting against the true
        // surfaces), on the keyframes of a `tiny` sequence.
        let sc = crate::synth::generate_in_memory(&crate::synth::SynthOptions::new(
            crate::synth::Preset::Tiny,
            2,
        ))
        .unwrap();
        let scene = Scene::room();
        let (pts, _) = scene.sample_surfaces(0.01);
        let k = Intrinsics::from_array(sc.export.intrinsics).scaled(8.0);
        let size = sc.export.image_size;
        let exact =
            crate::synth::observed::observed_mask(&scene, &pts, &sc.truth.world_from_cam, &k, size);
        let zb = observed_by_zbuffer(
            &pts,
            &sc.truth.world_from_cam,
            &k,
            size,
            &ZBufferParams::default(),
        );
        let seen = exact.iter().filter(|&&e| e).count();
        let missed = exact.iter().zip(&zb).filter(|(&e, &z)| e && !z).count();
        let extra = exact.iter().zip(&zb).filter(|(&e, &z)| !e && z).count();
        assert!(seen > pts.len() / 20, "{seen} of {}", pts.len());
        // Few seen points lost at edges and on grazing surfaces, few hidden ones let through
        // (measured 2.4 % and 1.2 %; `small`: 1.8 % and 1.6 %).
        assert!(
            (missed as f64) < 0.03 * seen as f64,
            "missed {missed} of {seen}"
        );
        assert!(
            (extra as f64) < 0.02 * seen as f64,
            "extra {extra} (seen {seen})"
        );
        // Independent of the thread count.
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(|| {
                observed_by_zbuffer(
                    &pts,
                    &sc.truth.world_from_cam,
                    &k,
                    size,
                    &ZBufferParams::default(),
                )
            });
        assert_eq!(one, zb);
    }
}
