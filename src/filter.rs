//! Depth filters applied before fusion: a depth range, and DROID-SLAM's multi-view
//! consistency filter (the paper's "Droid filter" baseline, `--filter droid`).
//!
//! **Range filter** (full resolution): a pixel is kept when `min_depth ≤ z ≤ max_depth`
//! (depth along the optical axis, export units).
//!
//! **DROID filter** (coarse grid, as DROID's `depth_filter` kernel). For keyframe `i` and each
//! neighbour `j ∈ {i−r, …, i+r} \ {i}` inside `[0, N)` (`r = 3`), every coarse pixel `(u, v)`
//! with inverse depth `d` is transferred exactly as in the BA:
//!
//! ```text
//! X_i = (x̄, ȳ, 1) / d,   x̄ = (u − cx)/fx,  ȳ = (v − cy)/fy      (camera i, export units)
//! X_j = T_j T_i⁻¹ X_i                                               (T = cam_from_world)
//! u_j = fx X_j.x / X_j.z + cx,   v_j = fy X_j.y / X_j.z + cy,   d_j = 1 / X_j.z
//! ```
//!
//! Neighbour `j` "agrees" when `X_j.z > 0`, `(⌊u_j⌋, ⌊v_j⌋)` and its +1 neighbours are inside
//! the grid and **any** of those 4 coarse pixels `nb` satisfies `|1/d_j − 1/d_nb| < thresh`
//! (an absolute depth difference in export units; DROID's default 0.005 is for its normalised
//! scale). The pixel is kept when at least `min_count` neighbours agree and
//! `d > mean_factor · mean(d_i)` (the mean over all coarse pixels of keyframe `i`; it drops
//! points farther than twice the frame's harmonic-mean depth). DROID has no `z > 0` test; a
//! point behind camera `j` cannot be a consistent observation, so we require it.
//!
//! DROID's kernel uses the neighbours `i−1, i−2, i−3, i+3, i+4, i+5` (a quirk of
//! `ix + neigh_id`); [`DroidNeighbours::DroidQuirk`] reproduces it.
//!
//! **Applying the coarse keep-mask at full resolution**: [`coarse_mask_to_full`] keeps a
//! full-resolution pixel `(x, y)` iff its nearest coarse pixel
//! `(round(x/8), round(y/8))` (clamped to the grid) is kept; coarse pixel `u` sits at
//! full-resolution `8u`, so this is the nearest-neighbour upsampling of the mask.

// `!(x > 0.0)` is used on purpose: it also rejects NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use crate::geom::Se3;
use nalgebra::Vector3;

/// Which neighbouring keyframes the DROID filter compares against.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum DroidNeighbours {
    /// `i−r … i+r`, `j ≠ i` (default).
    #[default]
    Symmetric,
    /// DROID's kernel: `i−1, i−2, i−3, i+3, i+4, i+5` (ignores `radius`).
    DroidQuirk,
}

/// Thresholds of the DROID consistency filter.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DroidFilterOptions {
    /// Agreement threshold on the absolute depth difference (export units), default 0.005.
    pub thresh: f64,
    /// Minimum number of agreeing neighbours, default 2.
    pub min_count: usize,
    /// Keep only `d > mean_factor · mean(d)`, default 0.5.
    pub mean_factor: f64,
    /// Neighbourhood radius `r` for [`DroidNeighbours::Symmetric`], default 3.
    pub radius: usize,
    /// Neighbour set.
    pub neighbours: DroidNeighbours,
}

impl Default for DroidFilterOptions {
    fn default() -> Self {
        DroidFilterOptions {
            thresh: 0.005,
            min_count: 2,
            mean_factor: 0.5,
            radius: 3,
            neighbours: DroidNeighbours::Symmetric,
        }
    }
}

/// Errors of the filters.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum FilterError {
    /// Inconsistent input sizes.
    #[error("depth filter: {0}")]
    Shape(String),
}

/// Keep-mask of the range filter: `min_depth ≤ z ≤ max_depth` (and `z` finite).
pub fn range_mask(depth: &[f32], min_depth: f64, max_depth: f64) -> Vec<bool> {
    depth
        .iter()
        .map(|&z| z.is_finite() && (z as f64) >= min_depth && (z as f64) <= max_depth)
        .collect()
}

/// Invalidates (depth 0, σ +∞) every pixel whose `keep` entry is false.
pub fn apply_mask(
    depth: &mut [f32],
    depth_sigma: &mut [f32],
    keep: &[bool],
) -> Result<(), FilterError> {
    if depth.len() != keep.len() || depth_sigma.len() != keep.len() {
        return Err(FilterError::Shape(format!(
            "mask has {} entries, depth {} and depth_sigma {}",
            keep.len(),
            depth.len(),
            depth_sigma.len()
        )));
    }
    for ((z, s), &k) in depth.iter_mut().zip(depth_sigma.iter_mut()).zip(keep) {
        if !k {
            *z = 0.0;
            *s = f32::INFINITY;
        }
    }
    Ok(())
}

/// Nearest-neighbour upsampling of a coarse `[h, w]` mask to `[8h, 8w]`: full-resolution
/// `(x, y)` takes coarse `(min(round(x/8), w−1), min(round(y/8), h−1))`.
pub fn coarse_mask_to_full(mask: &[bool], h: usize, w: usize) -> Result<Vec<bool>, FilterError> {
    if mask.len() != h * w {
        return Err(FilterError::Shape(format!(
            "coarse mask has {} entries, expected {h}x{w}",
            mask.len()
        )));
    }
    let (big_h, big_w) = (8 * h, 8 * w);
    let mut out = Vec::with_capacity(big_h * big_w);
    for y in 0..big_h {
        let i = ((y + 4) / 8).min(h.saturating_sub(1));
        for x in 0..big_w {
            let j = ((x + 4) / 8).min(w.saturating_sub(1));
            out.push(mask[i * w + j]);
        }
    }
    Ok(out)
}

fn neighbour_set(i: usize, n: usize, opts: &DroidFilterOptions) -> Vec<usize> {
    let cand: Vec<isize> = match opts.neighbours {
        DroidNeighbours::Symmetric => {
            let r = opts.radius as isize;
            (-r..=r)
                .filter(|&o| o != 0)
                .map(|o| i as isize + o)
                .collect()
        }
        DroidNeighbours::DroidQuirk => [-1isize, -2, -3, 3, 4, 5]
            .iter()
            .map(|o| i as isize + o)
            .collect(),
    };
    cand.into_iter()
        .filter(|&j| j >= 0 && (j as usize) < n)
        .map(|j| j as usize)
        .collect()
}

/// Number of agreeing neighbours per coarse pixel of keyframe `i` (see the module docs).
///
/// `disps` holds the coarse inverse depths of all `N = poses.len()` keyframes, `[N, h, w]`
/// row-major; `intrinsics` are the coarse `[fx, fy, cx, cy]`; `poses` are `cam_from_world`.
pub fn droid_counts<T: Copy + Into<f64>>(
    disps: &[T],
    poses: &[Se3],
    intrinsics: [f64; 4],
    h: usize,
    w: usize,
    i: usize,
    opts: &DroidFilterOptions,
) -> Result<Vec<u8>, FilterError> {
    let n = poses.len();
    let hw = h * w;
    if disps.len() != n * hw {
        return Err(FilterError::Shape(format!(
            "disps has {} values, expected {n}x{h}x{w}",
            disps.len()
        )));
    }
    if i >= n {
        return Err(FilterError::Shape(format!(
            "keyframe {i} out of range (N = {n})"
        )));
    }
    let [fx, fy, cx, cy] = intrinsics;
    let di = &disps[i * hw..(i + 1) * hw];
    let mut counts = vec![0u8; hw];
    let world_from_i = poses[i].inverse();
    for j in neighbour_set(i, n, opts) {
        // T_ji = T_j T_i⁻¹
        let t_ji = poses[j].compose(&world_from_i);
        let r = t_ji.rotation_matrix();
        let t = t_ji.translation;
        let dj = &disps[j * hw..(j + 1) * hw];
        for v in 0..h {
            for u in 0..w {
                let p = v * w + u;
                let d: f64 = di[p].into();
                if !(d > 0.0) || !d.is_finite() {
                    continue;
                }
                let ray = Vector3::new((u as f64 - cx) / fx, (v as f64 - cy) / fy, 1.0);
                let xj = r * (ray / d) + t;
                if !(xj.z > 0.0) {
                    continue;
                }
                let uj = fx * xj.x / xj.z + cx;
                let vj = fy * xj.y / xj.z + cy;
                let (u0, v0) = (uj.floor(), vj.floor());
                if !(u0 >= 0.0 && v0 >= 0.0 && u0 < (w - 1) as f64 && v0 < (h - 1) as f64) {
                    continue;
                }
                let (u0, v0) = (u0 as usize, v0 as usize);
                let z_proj = xj.z; // 1/d_j
                let agrees = [(0, 0), (1, 0), (0, 1), (1, 1)].iter().any(|&(a, b)| {
                    let dn: f64 = dj[(v0 + b) * w + u0 + a].into();
                    dn > 0.0 && (z_proj - 1.0 / dn).abs() < opts.thresh
                });
                if agrees {
                    counts[p] = counts[p].saturating_add(1);
                }
            }
        }
    }
    Ok(counts)
}

/// Coarse keep-mask of the DROID filter for keyframe `i`: `count ≥ min_count` and
/// `d > mean_factor · mean(d_i)`. Arguments as [`droid_counts`].
pub fn droid_filter<T: Copy + Into<f64>>(
    disps: &[T],
    poses: &[Se3],
    intrinsics: [f64; 4],
    h: usize,
    w: usize,
    i: usize,
    opts: &DroidFilterOptions,
) -> Result<Vec<bool>, FilterError> {
    let counts = droid_counts(disps, poses, intrinsics, h, w, i, opts)?;
    let hw = h * w;
    let di = &disps[i * hw..(i + 1) * hw];
    let mean = di.iter().map(|&x| x.into()).sum::<f64>() / hw.max(1) as f64;
    Ok(counts
        .iter()
        .zip(di)
        .map(|(&c, &d)| c as usize >= opts.min_count && d.into() > opts.mean_factor * mean)
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    /// Inverse depth of the fronto-parallel plane z_world = z0 seen by a camera with identity
    /// rotation at position c (cam_from_world translation = −c).
    fn plane_disps(h: usize, w: usize, z_cam: f64) -> Vec<f64> {
        vec![1.0 / z_cam; h * w]
    }

    fn poses_along_x(n: usize, step: f64) -> Vec<Se3> {
        (0..n)
            .map(|k| {
                Se3::new(
                    UnitQuaternion::identity(),
                    Vector3::new(-(k as f64) * step, 0.0, 0.0),
                )
            })
            .collect()
    }

    #[test]
    fn consistent_planes_pass_and_inconsistent_frame_fails() {
        let (h, w) = (12, 16);
        let k = [20.0, 20.0, 8.0, 6.0];
        let n = 7;
        let poses = poses_along_x(n, 0.05);
        // Two-plane scene: left half at depth 2, right half at depth 3 (same in every frame is
        // only consistent where the translation keeps pixels on the same plane; use a single
        // plane per frame set and a perturbed frame instead).
        let mut disps = Vec::new();
        for f in 0..n {
            let z = if f == 3 { 2.5 } else { 2.0 };
            let mut d = plane_disps(h, w, z);
            // Second plane: bottom rows of every frame at depth 4 (consistent for all frames,
            // including frame 3).
            for v in 9..h {
                for u in 0..w {
                    d[v * w + u] = 1.0 / 4.0;
                }
            }
            disps.extend(d);
        }
        let opts = DroidFilterOptions::default();
        // Frame 0 neighbours 1..3; frame 3 is inconsistent, frames 1, 2 agree.
        let c0 = droid_counts(&disps, &poses, k, h, w, 0, &opts).unwrap();
        // Pixel (8, 4) on the first plane, projects inside every neighbour.
        assert_eq!(c0[4 * w + 8], 2);
        // Frame 3 (inconsistent top plane): no neighbour agrees there.
        let c3 = droid_counts(&disps, &poses, k, h, w, 3, &opts).unwrap();
        assert_eq!(c3[4 * w + 8], 0);
        // Frame 3's bottom plane is consistent with all 6 neighbours wherever it stays inside.
        assert_eq!(c3[10 * w + 8], 6);
        let keep3 = droid_filter(&disps, &poses, k, h, w, 3, &opts).unwrap();
        assert!(!keep3[4 * w + 8]);
        // Bottom plane: d = 0.25 > 0.5 · mean(d) = 0.5 · 0.3625 and 6 agreeing neighbours.
        assert!(keep3[10 * w + 8]);
        let keep0 = droid_filter(&disps, &poses, k, h, w, 0, &opts).unwrap();
        assert!(keep0[4 * w + 8]);
        // A larger threshold accepts frame 3's 0.5 depth offset.
        let loose = DroidFilterOptions {
            thresh: 0.6,
            ..opts
        };
        let c3l = droid_counts(&disps, &poses, k, h, w, 3, &loose).unwrap();
        assert_eq!(c3l[4 * w + 8], 6);
        // The quirk neighbour set of frame 0 is {3, 4, 5}: frame 3 disagrees, 4 and 5 agree
        // (pixel (8,4) moves by 20·0.25/2 = 2.5 coarse pixels at most, still inside).
        let quirk = DroidFilterOptions {
            neighbours: DroidNeighbours::DroidQuirk,
            ..opts
        };
        let cq = droid_counts(&disps, &poses, k, h, w, 0, &quirk).unwrap();
        assert_eq!(cq[4 * w + 8], 2);
    }

    #[test]
    fn mean_factor_drops_far_pixels() {
        let (h, w) = (4, 4);
        let n = 3;
        let poses = vec![Se3::identity(); n];
        let mut disps = vec![1.0f64; n * h * w];
        disps[0] = 0.1; // far pixel in frame 0 (depth 10): mean ≈ 0.94, 0.1 < 0.47
        let keep = droid_filter(
            &disps,
            &poses,
            [4.0, 4.0, 2.0, 2.0],
            h,
            w,
            0,
            &DroidFilterOptions::default(),
        )
        .unwrap();
        assert!(!keep[0]);
        // Pixels not on the last row/column can be checked (floor inside [0, w−1)).
        assert!(keep[w + 1]);
    }

    #[test]
    fn masks_and_errors() {
        let m = coarse_mask_to_full(&[true, false, false, true], 2, 2).unwrap();
        assert_eq!(m.len(), 256);
        // (x=3, y=0) → coarse (0,0); (x=4, y=0) → coarse (1,0) by rounding.
        assert!(m[3]);
        assert!(!m[4]);
        assert!(m[15 * 16 + 15]);
        let r = range_mask(&[0.0, 0.5, 2.0, f32::NAN], 0.1, 1.0);
        assert_eq!(r, vec![false, true, false, false]);
        let mut z = vec![1.0f32, 2.0];
        let mut s = vec![0.1f32, 0.1];
        apply_mask(&mut z, &mut s, &[true, false]).unwrap();
        assert_eq!(z, vec![1.0, 0.0]);
        assert!(s[1].is_infinite());
        assert!(apply_mask(&mut z, &mut s, &[true]).is_err());
        assert!(droid_counts(
            &[1.0f64; 3],
            &[Se3::identity()],
            [1.0; 4],
            2,
            2,
            0,
            &Default::default()
        )
        .is_err());
    }
}
