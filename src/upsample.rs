//! Convex ×8 upsampling of coarse inverse depth and its variance (DROID-SLAM's `upmask`),
//! with a bilinear fallback, followed by the conversion to depth and depth standard deviation.
//!
//! Grid conventions (see `docs/fusion.md`): the coarse grid is `h × w`, the full-resolution
//! grid `H × W = 8h × 8w`. Coarse pixel `(u, v)` sits at full-resolution pixel `(8u, 8v)`.
//! All maps are row-major, `[row, column]`.
//!
//! Units: inverse depth `d` is in 1 / (export world units) (DROID normalises the mean to ≈ 1),
//! its variance `σ²_d` in the square of that; depth `z = 1/d` is in export world units along
//! the camera's optical axis and `σ_z` in the same units.
//!
//! **Convex upsampling** (mask present). For coarse pixel `(i, j)` and sub-pixel offset
//! `(dy, dx) ∈ [0, 8)²`, the logits `l_k = mask[k·64 + dy·8 + dx, i, j]` over the 3×3
//! neighbourhood `k = ky·3 + kx`, neighbour `(i + ky − 1, j + kx − 1)`, give the softmax
//! weights `w_k = exp(l_k) / Σ_m exp(l_m)` and
//!
//! ```text
//! d(8i+dy, 8j+dx)  = Σ_k w_k d_k
//! σ²(8i+dy, 8j+dx) = Σ_k w_k² σ²_k                  (Independent, the paper: independent
//!                                                     neighbours; then σ_z = σ_d / d²)
//! σ²_z(8i+dy, 8j+dx) = Σ_k w_k σ²_k / d_k⁴           (Convex, NeRF-SLAM's code)
//! ```
//!
//! `Convex` reproduces NeRF-SLAM's order: its covariance step turns the coarse inverse-depth
//! variance into a depth variance (`/ d⁴`, per coarse pixel) and its `cvx_upsample` then takes
//! the convex combination (softmax power 1) of those depth variances. At a depth edge this
//! gives a pixel blended between near and far neighbours the far ones' large depth variance,
//! where `Independent` converts the blended inverse depth's variance with the blended `d`.
//! `inv_depth_var` then holds the equivalent `σ²_z d⁴`.
//!
//! Neighbours outside the grid are either excluded and the remaining weights renormalised
//! ([`Padding::Renormalize`], logits −∞) or enter the sums with value 0 and variance 0 but keep
//! their weight ([`Padding::Zero`], DROID's `F.unfold(padding=1)`; it lowers the inverse depth
//! at the image border).
//!
//! **Bilinear fallback** (no mask). Full-resolution pixel `(x, y)` samples the coarse grid at
//! `(x/8, y/8)`, clamped to `[0, w−1] × [0, h−1]` (the last 7 columns and rows replicate the
//! last coarse column/row). The four bilinear weights play the role of `w_k` above, with the
//! same variance propagation.
//!
//! **Depth**: `z = 1/d` and, to first order, `σ_z = |∂z/∂d| σ_d = σ_d / d²`. A pixel with
//! `d ≤ 0` or a non-finite `d`/`σ²_d` gets `z = 0` and `σ_z = +∞` (invalid: fusion skips it).

// `!(x > 0.0)` is used on purpose: it also rejects NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use rayon::prelude::*;

/// Number of mask channels: 9 neighbours × 8 × 8 sub-pixels.
pub const MASK_CHANNELS: usize = 576;
/// Upsampling factor between the coarse and the full-resolution grids.
pub const FACTOR: usize = 8;

/// How the convex upsampling treats neighbours outside the coarse grid.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Padding {
    /// Out-of-grid neighbours are excluded and the remaining weights renormalised (default).
    #[default]
    Renormalize,
    /// Out-of-grid neighbours contribute value 0 (and variance 0) with their softmax weight
    /// (DROID-SLAM).
    Zero,
}

/// How the variance of a weighted combination is computed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum VariancePropagation {
    /// `σ² = Σ w_k² σ_k²`: the neighbours' errors are independent (the paper; default).
    #[default]
    Independent,
    /// `σ²_z = Σ w_k σ_k² / d_k⁴`: a convex combination of the neighbours' depth variances
    /// (NeRF-SLAM's code and order: converted to depth on the coarse grid, then upsampled).
    Convex,
}

/// Options of [`upsample`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct UpsampleOptions {
    /// Border handling of the convex upsampling (ignored by the bilinear fallback, which clamps).
    pub padding: Padding,
    /// Variance propagation (used by both the convex and the bilinear paths).
    pub variance: VariancePropagation,
}

/// Full-resolution maps produced by [`upsample`], each `[H, W]` row-major with `H = 8h`,
/// `W = 8w`.
#[derive(Clone, Debug, PartialEq)]
pub struct UpsampledDepth {
    /// Full-resolution height `H = 8h`.
    pub height: usize,
    /// Full-resolution width `W = 8w`.
    pub width: usize,
    /// Inverse depth `d` (1 / export units).
    pub inv_depth: Vec<f32>,
    /// Variance of the inverse depth `σ²_d`.
    pub inv_depth_var: Vec<f32>,
    /// Depth `z = 1/d` along the optical axis (export units); 0 where invalid.
    pub depth: Vec<f32>,
    /// Depth standard deviation `σ_z = σ_d / d²` (export units); +∞ where invalid.
    pub depth_sigma: Vec<f32>,
}

/// Errors of [`upsample`].
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum UpsampleError {
    /// A map's length does not match the grid.
    #[error("upsampling: {name} has {len} values, expected {expected} for a {h}x{w} grid")]
    Shape {
        /// Which input (`inv_depth`, `inv_depth_var`, `upmask`).
        name: &'static str,
        /// Its length.
        len: usize,
        /// The expected length.
        expected: usize,
        /// Coarse height.
        h: usize,
        /// Coarse width.
        w: usize,
    },
    /// The grid is empty.
    #[error("upsampling: empty coarse grid {h}x{w}")]
    Empty {
        /// Coarse height.
        h: usize,
        /// Coarse width.
        w: usize,
    },
}

/// Upsamples a coarse inverse-depth map `d` `[h, w]` and its variance `var` `[h, w]` by 8,
/// convexly with `mask` (`[576, h, w]` logits) or bilinearly without, and converts to depth.
///
/// `T` is `f32` or `f64`. See the module documentation for the equations.
pub fn upsample<T>(
    d: &[T],
    var: &[T],
    h: usize,
    w: usize,
    mask: Option<&[f32]>,
    opts: &UpsampleOptions,
) -> Result<UpsampledDepth, UpsampleError>
where
    T: Copy + Into<f64> + Sync,
{
    if h == 0 || w == 0 {
        return Err(UpsampleError::Empty { h, w });
    }
    let n = h * w;
    let check = |name: &'static str, len: usize, expected: usize| {
        if len == expected {
            Ok(())
        } else {
            Err(UpsampleError::Shape {
                name,
                len,
                expected,
                h,
                w,
            })
        }
    };
    check("inv_depth", d.len(), n)?;
    check("inv_depth_var", var.len(), n)?;
    if let Some(m) = mask {
        check("upmask", m.len(), MASK_CHANNELS * n)?;
    }
    // Convex (NeRF-SLAM's order): the coarse inverse-depth variance becomes a depth variance
    // first, σ²_z,k = σ²_d,k / d_k⁴, and that is what gets upsampled; the inverse depth is
    // upsampled as usual. (Non-positive d_k: an infinite depth variance, so an invalid pixel
    // wherever it has weight.)
    let convex = opts.variance == VariancePropagation::Convex;
    let (d64, var_z): (Vec<f64>, Vec<f64>) = if convex {
        d.iter()
            .zip(var)
            .map(|(&dk, &vk)| {
                let (dk, vk): (f64, f64) = (dk.into(), vk.into());
                let vz = if dk > 0.0 && dk.is_finite() {
                    vk / (dk * dk * dk * dk)
                } else {
                    f64::INFINITY
                };
                (dk, vz)
            })
            .unzip()
    } else {
        (Vec::new(), Vec::new())
    };
    let big_h = FACTOR * h;
    let big_w = FACTOR * w;
    let mut inv_depth = vec![0f32; big_h * big_w];
    let mut inv_var = vec![0f32; big_h * big_w];

    // One task per coarse row i: it writes the 8 full-resolution rows 8i..8i+8.
    let row_len = FACTOR * big_w;
    inv_depth
        .par_chunks_mut(row_len)
        .zip(inv_var.par_chunks_mut(row_len))
        .enumerate()
        .for_each(|(i, (out_d, out_v))| match (mask, convex) {
            (Some(m), false) => {
                // The softmax calls libm's `exp` 9 times per pixel; see
                // [`clear_upper_simd_state`] for why this comes first.
                clear_upper_simd_state();
                convex_row(d, var, h, w, m, opts, i, out_d, out_v)
            }
            (Some(m), true) => {
                clear_upper_simd_state();
                convex_row(&d64, &var_z, h, w, m, opts, i, out_d, out_v)
            }
            (None, false) => bilinear_row(d, var, h, w, opts.variance, i, out_d, out_v),
            (None, true) => bilinear_row(&d64, &var_z, h, w, opts.variance, i, out_d, out_v),
        });
    if convex {
        // `inv_var` holds the upsampled depth variance σ²_z; store the inverse-depth variance
        // it corresponds to, σ²_d = σ²_z d⁴, so that every field keeps its meaning and the
        // conversion below gives back σ_z = √σ²_z.
        inv_var
            .par_iter_mut()
            .zip(inv_depth.par_iter())
            .for_each(|(v, &di)| {
                let di = di as f64;
                *v = (*v as f64 * di * di * di * di) as f32;
            });
    }

    let mut depth = vec![0f32; big_h * big_w];
    let mut depth_sigma = vec![0f32; big_h * big_w];
    depth
        .par_iter_mut()
        .zip(depth_sigma.par_iter_mut())
        .zip(inv_depth.par_iter().zip(inv_var.par_iter()))
        .for_each(|((z, sz), (&di, &vi))| {
            let (zz, ss) = to_depth(di as f64, vi as f64);
            *z = zz;
            *sz = ss;
        });
    Ok(UpsampledDepth {
        height: big_h,
        width: big_w,
        inv_depth,
        inv_depth_var: inv_var,
        depth,
        depth_sigma,
    })
}

/// Zeroes the upper halves of the AVX/AVX-512 vector registers (`vzeroupper`) on x86-64
/// CPUs with AVX; a no-op elsewhere. Results do not change (no Rust value lives there).
///
/// Why: hand-written AVX-512 GEMM kernels (faer's `private-gemm-x86`, used by the bundle
/// adjustment) return without `vzeroupper`, leaving every rayon worker thread with a dirty
/// upper state. glibc's `exp` (an SSE wrapper around a VEX-encoded `__exp_fma`) then pays an
/// SSE/AVX transition on every call: measured on this 2-core Xeon VM, 230–330 ns per call
/// instead of 7–12 ns, which made the upsampling (1.8 M `exp` per 512×384 keyframe) 70 % of a
/// whole `reconstruct` of synth `euroc` (docs/performance.md).
#[inline]
pub fn clear_upper_simd_state() {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx")]
        unsafe fn zeroupper() {
            std::arch::x86_64::_mm256_zeroupper();
        }
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: the CPU supports AVX (checked just above).
            unsafe { zeroupper() }
        }
    }
}

/// `z = 1/d`, `σ_z = σ_d / d²`; `(0, +∞)` when `d ≤ 0` or anything is non-finite.
pub fn to_depth(d: f64, var_d: f64) -> (f32, f32) {
    if !(d > 0.0) || !d.is_finite() || !var_d.is_finite() || var_d < 0.0 {
        return (0.0, f32::INFINITY);
    }
    let z = 1.0 / d;
    let s = var_d.sqrt() / (d * d);
    let (z32, s32) = (z as f32, s as f32);
    if !z32.is_finite() || !s32.is_finite() {
        return (0.0, f32::INFINITY);
    }
    (z32, s32)
}

#[inline]
fn combine_var(prop: VariancePropagation, wk: f64, vk: f64) -> f64 {
    match prop {
        VariancePropagation::Independent => wk * wk * vk,
        VariancePropagation::Convex => wk * vk,
    }
}

#[allow(clippy::too_many_arguments)]
fn convex_row<T: Copy + Into<f64>>(
    d: &[T],
    var: &[T],
    h: usize,
    w: usize,
    mask: &[f32],
    opts: &UpsampleOptions,
    i: usize,
    out_d: &mut [f32],
    out_v: &mut [f32],
) {
    let n = h * w;
    let big_w = FACTOR * w;
    for j in 0..w {
        // Neighbour values; `None` outside the grid.
        let mut nb: [Option<(f64, f64)>; 9] = [None; 9];
        for (k, slot) in nb.iter_mut().enumerate() {
            let ii = i as isize + (k / 3) as isize - 1;
            let jj = j as isize + (k % 3) as isize - 1;
            if ii >= 0 && jj >= 0 && (ii as usize) < h && (jj as usize) < w {
                let p = ii as usize * w + jj as usize;
                *slot = Some((d[p].into(), var[p].into()));
            }
        }
        for dy in 0..FACTOR {
            for dx in 0..FACTOR {
                let sub = dy * FACTOR + dx;
                let logit = |k: usize| mask[(k * 64 + sub) * n + i * w + j] as f64;
                // Stable softmax: subtract the max over the participating logits.
                let mut lmax = f64::NEG_INFINITY;
                for (k, v) in nb.iter().enumerate() {
                    if v.is_some() || opts.padding == Padding::Zero {
                        lmax = lmax.max(logit(k));
                    }
                }
                let mut e = [0f64; 9];
                let mut sum = 0.0;
                for (k, v) in nb.iter().enumerate() {
                    if v.is_some() || opts.padding == Padding::Zero {
                        e[k] = (logit(k) - lmax).exp();
                        sum += e[k];
                    }
                }
                let (mut acc_d, mut acc_v) = (0.0, 0.0);
                for (k, v) in nb.iter().enumerate() {
                    if let Some((dk, vk)) = v {
                        let wk = e[k] / sum;
                        acc_d += wk * dk;
                        acc_v += combine_var(opts.variance, wk, *vk);
                    }
                }
                let o = dy * big_w + FACTOR * j + dx;
                out_d[o] = acc_d as f32;
                out_v[o] = acc_v as f32;
            }
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn bilinear_row<T: Copy + Into<f64>>(
    d: &[T],
    var: &[T],
    h: usize,
    w: usize,
    prop: VariancePropagation,
    i: usize,
    out_d: &mut [f32],
    out_v: &mut [f32],
) {
    let big_w = FACTOR * w;
    for dy in 0..FACTOR {
        let y = (FACTOR * i + dy) as f64 / FACTOR as f64;
        let y = y.min((h - 1) as f64);
        let i0 = y.floor() as usize;
        let i1 = (i0 + 1).min(h - 1);
        let ty = y - i0 as f64;
        for x_full in 0..big_w {
            let x = (x_full as f64 / FACTOR as f64).min((w - 1) as f64);
            let j0 = x.floor() as usize;
            let j1 = (j0 + 1).min(w - 1);
            let tx = x - j0 as f64;
            let taps = [
                (i0, j0, (1.0 - ty) * (1.0 - tx)),
                (i0, j1, (1.0 - ty) * tx),
                (i1, j0, ty * (1.0 - tx)),
                (i1, j1, ty * tx),
            ];
            let (mut acc_d, mut acc_v) = (0.0, 0.0);
            for (ii, jj, wk) in taps {
                if wk == 0.0 {
                    continue;
                }
                let p = ii * w + jj;
                acc_d += wk * d[p].into();
                acc_v += combine_var(prop, wk, var[p].into());
            }
            out_d[dy * big_w + x_full] = acc_d as f32;
            out_v[dy * big_w + x_full] = acc_v as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_field(n: usize, seed: u64, lo: f64, hi: f64) -> Vec<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(lo..hi)).collect()
    }

    /// A mask whose logits are `big` on neighbour `k_hot` and 0 elsewhere.
    fn hot_mask(h: usize, w: usize, k_hot: usize, big: f32) -> Vec<f32> {
        let n = h * w;
        let mut m = vec![0f32; MASK_CHANNELS * n];
        for sub in 0..64 {
            for p in 0..n {
                m[(k_hot * 64 + sub) * n + p] = big;
            }
        }
        m
    }

    #[test]
    fn centre_mask_reproduces_nearest_values() {
        let (h, w) = (5, 7);
        let d = random_field(h * w, 1, 0.2, 2.0);
        let v = random_field(h * w, 2, 0.01, 0.1);
        let mask = hot_mask(h, w, 4, 60.0);
        for padding in [Padding::Renormalize, Padding::Zero] {
            let opts = UpsampleOptions {
                padding,
                ..Default::default()
            };
            let up = upsample(&d, &v, h, w, Some(&mask), &opts).unwrap();
            assert_eq!((up.height, up.width), (40, 56));
            for y in 0..up.height {
                for x in 0..up.width {
                    let p = (y / 8) * w + x / 8;
                    let o = y * up.width + x;
                    assert!((up.inv_depth[o] as f64 - d[p]).abs() < 1e-6);
                    assert!((up.inv_depth_var[o] as f64 - v[p]).abs() < 1e-6);
                    assert!((up.depth[o] as f64 - 1.0 / d[p]).abs() < 1e-4 / d[p]);
                }
            }
        }
    }

    #[test]
    fn constant_field_stays_constant_with_renormalisation_and_zero_padding_lowers_borders() {
        let (h, w) = (4, 6);
        let d = vec![0.8f64; h * w];
        let v = vec![0.0f64; h * w];
        // Random logits.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mask: Vec<f32> = (0..MASK_CHANNELS * h * w)
            .map(|_| rng.random_range(-3.0..3.0))
            .collect();
        let up = upsample(&d, &v, h, w, Some(&mask), &UpsampleOptions::default()).unwrap();
        for &x in &up.inv_depth {
            assert!((x - 0.8).abs() < 1e-6, "{x}");
        }
        let zero = UpsampleOptions {
            padding: Padding::Zero,
            ..Default::default()
        };
        let upz = upsample(&d, &v, h, w, Some(&mask), &zero).unwrap();
        for y in 0..upz.height {
            for x in 0..upz.width {
                let val = upz.inv_depth[y * upz.width + x];
                let border = y < 8 || x < 8 || y >= upz.height - 8 || x >= upz.width - 8;
                if border {
                    assert!(val < 0.8 - 1e-4, "border ({x},{y}) = {val}");
                } else {
                    assert!((val - 0.8).abs() < 1e-6);
                }
            }
        }
    }

    #[test]
    fn variance_propagation_matches_hand_computation() {
        // 3x3 grid, evaluate the centre coarse pixel, sub-pixel (dy, dx) = (2, 5).
        let (h, w) = (3, 3);
        let d: Vec<f64> = (0..9).map(|k| 0.5 + 0.1 * k as f64).collect();
        let v: Vec<f64> = (0..9).map(|k| 0.01 * (k + 1) as f64).collect();
        let mut mask = vec![0f32; MASK_CHANNELS * 9];
        let logits: Vec<f32> = (0..9).map(|k| 0.3 * k as f32 - 1.0).collect();
        let (dy, dx) = (2usize, 5usize);
        for k in 0..9 {
            mask[(k * 64 + dy * 8 + dx) * 9 + 4] = logits[k];
        }
        let sum: f64 = logits.iter().map(|&l| (l as f64).exp()).sum();
        let wts: Vec<f64> = logits.iter().map(|&l| (l as f64).exp() / sum).collect();
        let exp_d: f64 = (0..9).map(|k| wts[k] * d[k]).sum();
        let exp_ind: f64 = (0..9).map(|k| wts[k] * wts[k] * v[k]).sum();
        // Convex (NeRF-SLAM's order): the depth variances σ²_k / d_k⁴ are combined.
        let exp_cvx_z: f64 = (0..9).map(|k| wts[k] * v[k] / d[k].powi(4)).sum();
        let o = (8 + dy) * 24 + 8 + dx;
        for (prop, var_d, sz) in [
            (
                VariancePropagation::Independent,
                exp_ind,
                // σ_z = σ_d / d².
                exp_ind.sqrt() / (exp_d * exp_d),
            ),
            (
                VariancePropagation::Convex,
                exp_cvx_z * exp_d.powi(4),
                exp_cvx_z.sqrt(),
            ),
        ] {
            let opts = UpsampleOptions {
                variance: prop,
                ..Default::default()
            };
            let up = upsample(&d, &v, h, w, Some(&mask), &opts).unwrap();
            assert!((up.inv_depth[o] as f64 - exp_d).abs() < 1e-6);
            assert!(
                (up.inv_depth_var[o] as f64 - var_d).abs() < 1e-6 * var_d,
                "{prop:?}"
            );
            assert!(
                (up.depth_sigma[o] as f64 - sz).abs() < 1e-5 * sz,
                "{prop:?}"
            );
            assert!((up.depth[o] as f64 - 1.0 / exp_d).abs() < 1e-5);
        }
        // At a depth edge the two orders differ: a pixel blended 50/50 between d = 1 and
        // d = 0.25 (both σ_d = 0.1) has σ_z = √(0.5 · 0.01 · (1 + 256)) = 1.13 in NeRF-SLAM's
        // order against √(0.5 · 0.01) / 0.625² = 0.18 converted after blending.
        let d2 = [1.0f64, 0.25];
        let v2 = [0.01f64, 0.01];
        let blend_z = (0.5 * 0.01 * (1.0 + 256.0f64)).sqrt();
        let blend_i = (0.5f64 * 0.5 * 0.01 * 2.0).sqrt() / (0.625f64 * 0.625);
        let mut m2 = vec![-30f32; MASK_CHANNELS * 2];
        // Coarse pixel 0, sub-pixel (0, 0): neighbours k = 4 (itself) and k = 5 (pixel 1).
        m2[(4 * 64) * 2] = 0.0;
        m2[(5 * 64) * 2] = 0.0;
        for (prop, expect) in [
            (VariancePropagation::Convex, blend_z),
            (VariancePropagation::Independent, blend_i),
        ] {
            let opts = UpsampleOptions {
                variance: prop,
                ..Default::default()
            };
            let up = upsample(&d2, &v2, 1, 2, Some(&m2), &opts).unwrap();
            assert!((up.inv_depth[0] as f64 - 0.625).abs() < 1e-6);
            let s0 = up.depth_sigma[0] as f64;
            assert!(
                (s0 - expect).abs() < 1e-4 * expect,
                "{prop:?}: {s0} vs {expect}"
            );
        }
        // Renormalisation at a corner: coarse (0,0) has neighbours k ∈ {4, 5, 7, 8} only.
        let mut mask = vec![0f32; MASK_CHANNELS * 9];
        for k in 0..9 {
            mask[(k * 64) * 9] = logits[k];
        }
        let inside = [4usize, 5, 7, 8];
        let nb = [0usize, 1, 3, 4]; // grid index of neighbour k
        let s: f64 = inside.iter().map(|&k| (logits[k] as f64).exp()).sum();
        let exp_d: f64 = inside
            .iter()
            .zip(nb)
            .map(|(&k, p)| (logits[k] as f64).exp() / s * d[p])
            .sum();
        let up = upsample(&d, &v, h, w, Some(&mask), &UpsampleOptions::default()).unwrap();
        assert!((up.inv_depth[0] as f64 - exp_d).abs() < 1e-6);
    }

    #[test]
    fn bilinear_fallback_is_exact_on_a_ramp_and_clamps_at_borders() {
        let (h, w) = (4, 5);
        // d(u, v) = 1 + 0.1 u + 0.05 v at coarse (u, v), i.e. at full-res (8u, 8v).
        let d: Vec<f64> = (0..h * w)
            .map(|p| 1.0 + 0.1 * (p % w) as f64 + 0.05 * (p / w) as f64)
            .collect();
        let v = vec![0.04f64; h * w];
        let up = upsample(&d, &v, h, w, None, &UpsampleOptions::default()).unwrap();
        for y in 0..up.height {
            for x in 0..up.width {
                let xc = (x as f64 / 8.0).min((w - 1) as f64);
                let yc = (y as f64 / 8.0).min((h - 1) as f64);
                let expect = 1.0 + 0.1 * xc + 0.05 * yc;
                let o = y * up.width + x;
                assert!((up.inv_depth[o] as f64 - expect).abs() < 1e-6);
            }
        }
        // Independent propagation at the midpoint between 4 samples: 4 · (1/4)² · σ².
        let o = 4 * up.width + 4;
        assert!((up.inv_depth_var[o] as f64 - 0.01).abs() < 1e-7);
        let convex = UpsampleOptions {
            variance: VariancePropagation::Convex,
            ..Default::default()
        };
        let upc = upsample(&d, &v, h, w, None, &convex).unwrap();
        // Convex: Σ w σ²/d_k⁴ over the four samples, back in inverse-depth units with d⁴.
        let dk = |u: usize, v: usize| 1.0 + 0.1 * u as f64 + 0.05 * v as f64;
        let var_z: f64 = [(0, 0), (1, 0), (0, 1), (1, 1)]
            .iter()
            .map(|&(u, v)| 0.25 * 0.04 / dk(u, v).powi(4))
            .sum();
        let d_mid: f64 = 1.0 + 0.1 * 0.5 + 0.05 * 0.5;
        let got = upc.depth_sigma[o] as f64;
        assert!((got - var_z.sqrt()).abs() < 1e-5 * got, "{got}");
        let exp_v = var_z * d_mid.powi(4);
        assert!((upc.inv_depth_var[o] as f64 - exp_v).abs() < 1e-6 * exp_v);
    }

    #[test]
    fn invalid_inputs_are_reported() {
        let d = vec![1.0f32; 6];
        assert!(matches!(
            upsample(&d, &d[..5], 2, 3, None, &UpsampleOptions::default()),
            Err(UpsampleError::Shape {
                name: "inv_depth_var",
                ..
            })
        ));
        let m = vec![0f32; 10];
        assert!(matches!(
            upsample(&d, &d, 2, 3, Some(&m), &UpsampleOptions::default()),
            Err(UpsampleError::Shape { name: "upmask", .. })
        ));
        assert_eq!(to_depth(-1.0, 0.1), (0.0, f32::INFINITY));
        assert_eq!(to_depth(1.0, f64::NAN), (0.0, f32::INFINITY));
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(48))]

        /// Convex upsampling is a convex combination of the 3×3 neighbourhood, for any mask:
        /// every output inverse depth lies within its neighbours' range, the propagated
        /// variance `Σ w² σ²` is at most their largest variance, and depth and σ_z follow
        /// from them (`z = 1/d`, `σ_z = σ_d / d²`).
        #[test]
        fn convex_upsampling_stays_within_its_neighbourhood(
            h in 1usize..5,
            w in 1usize..5,
            spread in 0.01f32..30.0,
            seed in proptest::prelude::any::<u64>(),
        ) {
            let d = random_field(h * w, seed, 0.2, 3.0);
            let v = random_field(h * w, seed ^ 1, 0.0, 0.1);
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 2);
            let mask: Vec<f32> = (0..MASK_CHANNELS * h * w)
                .map(|_| rng.random_range(-spread..spread))
                .collect();
            let up = upsample(&d, &v, h, w, Some(&mask), &UpsampleOptions::default()).unwrap();
            for y in 0..8 * h {
                for x in 0..8 * w {
                    let (i, j) = (y / 8, x / 8);
                    let (mut lo, mut hi, mut vmax) = (f64::INFINITY, 0.0f64, 0.0f64);
                    for ii in i.saturating_sub(1)..=(i + 1).min(h - 1) {
                        for jj in j.saturating_sub(1)..=(j + 1).min(w - 1) {
                            lo = lo.min(d[ii * w + jj]);
                            hi = hi.max(d[ii * w + jj]);
                            vmax = vmax.max(v[ii * w + jj]);
                        }
                    }
                    let o = y * 8 * w + x;
                    let (dd, vv) = (up.inv_depth[o] as f64, up.inv_depth_var[o] as f64);
                    proptest::prop_assert!(dd >= lo * (1.0 - 1e-6) && dd <= hi * (1.0 + 1e-6),
                        "({x}, {y}): {dd} outside [{lo}, {hi}]");
                    proptest::prop_assert!(vv <= vmax * (1.0 + 1e-5) + 1e-12, "({x}, {y}): {vv} > {vmax}");
                    let z = up.depth[o] as f64;
                    proptest::prop_assert!((z * dd - 1.0).abs() < 1e-5);
                    let sz = up.depth_sigma[o] as f64;
                    proptest::prop_assert!((sz - vv.sqrt() / (dd * dd)).abs() <= 1e-4 * sz + 1e-9);
                }
            }
        }
    }
}
