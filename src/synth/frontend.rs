//! The emulated learned front end: flow targets and confidences per edge, damping, convex
//! upsampling logits, and the front end's (perturbed) estimate of poses and inverse depths.
//!
//! Pixel quantities are on the coarse grid (1/8 of the front-end image; coarse pixel
//! `(u, v)` sits at full-res `(8u, 8v)`). Geometry is computed in the ground-truth world W
//! (metres) and is scale-free where it meets the export (projections, depth ratios).

use std::sync::Arc;

use nalgebra::{Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::geom::camera::Intrinsics;
use crate::geom::lie::so3_exp;
use crate::geom::Se3;
use crate::io::frontend::UPMASK_CHANNELS;

use super::world::{Scene, LABEL_REPEATING, LABEL_TEXTURELESS};
use super::{gauss, stream_seed};

/// Parameters of the emulation (defaults documented in `docs/synthetic.md`).
#[derive(Clone, Debug)]
pub struct EmulationParams {
    /// Flow noise floor σ₀ (coarse pixels) on well-textured pixels.
    pub sigma_floor: f64,
    /// Extra flow noise σ₁ (coarse pixels) on untextured pixels.
    pub sigma_amp: f64,
    /// Texture reference t_ref (intensity per pixel) of the lowness `c = 1/(1 + t/t_ref)`.
    pub t_ref: f64,
    /// Multiplier of every σ (the CLI's `--noise`).
    pub noise_scale: f64,
    /// Multiplier of every outlier probability (the CLI's `--outliers`).
    pub outlier_scale: f64,
    /// Outlier probability everywhere.
    pub p_out_base: f64,
    /// Outlier probability added by low texture, times `c³`.
    pub p_out_lowtex: f64,
    /// Outlier probability (one-period shift) added on repeating-pattern pixels.
    pub p_out_repeat: f64,
    /// Probability that the front end notices an outlier (lowers its weight).
    pub p_detect: f64,
    /// Weight logit of a well-textured, short-range, inlier pixel.
    pub conf_bias: f64,
    /// Weight logit lost per e-fold of the pixel's flow noise over the floor σ₀.
    pub conf_slope: f64,
    /// Logit subtracted from the weight of an outlier the front end notices.
    pub detect_penalty: f64,
    /// Logit subtracted from the weight of every pixel on a repeating pattern (an ambiguous
    /// correlation volume with several peaks makes the update operator less confident).
    pub repeat_penalty: f64,
    /// Weight given to occluded or out-of-view pixels is uniform in `[0, w_invalid)`.
    pub w_invalid: f64,
    /// DROID's guard: a projection is invalid when the homogeneous depth `z_j / z_i` is
    /// below this.
    pub min_depth: f64,
    /// Shared (world-anchored) error: standard deviation (metres) of the displacement
    /// along the surface normal of a flat patch (`c = 1`); a pixel of lowness `c` gets
    /// `a(c) = shared_amp · c`. The surface is displaced by `a(c) g(X) N(X)`, and every
    /// edge's inlier target is the projection of the point where the source pixel's ray
    /// meets the displaced surface, so every keyframe that sees `X` agrees on the same
    /// wrong surface. 0 turns the component off (the old targets, bit for bit).
    pub shared_amp: f64,
    /// Number of random plane waves of the unit-variance field `g`.
    pub shared_waves: usize,
    /// Wavelength range (metres) of the field's plane waves.
    pub shared_wavelength: [f64; 2],
    /// Multiplier of `shared_amp` (the CLI's `--shared-error`).
    pub shared_scale: f64,
}

impl Default for EmulationParams {
    fn default() -> Self {
        EmulationParams {
            sigma_floor: 0.06,
            sigma_amp: 0.45,
            t_ref: 0.003,
            noise_scale: 1.0,
            outlier_scale: 1.0,
            p_out_base: 0.003,
            p_out_lowtex: 0.3,
            p_out_repeat: 0.3,
            p_detect: 0.97,
            conf_bias: 2.8,
            conf_slope: 3.0,
            detect_penalty: 6.0,
            repeat_penalty: 1.0,
            w_invalid: 0.02,
            min_depth: 0.25,
            shared_amp: 0.12,
            shared_waves: 8,
            shared_wavelength: [0.5, 1.5],
            shared_scale: 1.0,
        }
    }
}

impl EmulationParams {
    /// Lowness of texture `c = 1/(1 + t/t_ref)` ∈ (0, 1] (1 on a flat patch).
    pub fn lowness(&self, t: f32) -> f64 {
        1.0 / (1.0 + t as f64 / self.t_ref)
    }

    /// Flow noise σ (coarse pixels) of a pixel with texture measure `t`:
    /// `σ = noise_scale · (σ₀ + σ₁ c)`.
    pub fn sigma(&self, t: f32) -> f64 {
        self.noise_scale * self.sigma_nominal(t)
    }

    /// [`Self::sigma`] without the noise multiplier: `σ₀ + σ₁ c` (what the confidence
    /// is calibrated to).
    pub fn sigma_nominal(&self, t: f32) -> f64 {
        self.sigma_floor + self.sigma_amp * self.lowness(t)
    }

    /// Standard deviation (metres) of the shared displacement of a pixel with texture
    /// measure `t`: `a(c) = shared_scale · shared_amp · c`.
    pub fn shared_sigma(&self, t: f32) -> f64 {
        self.shared_scale * self.shared_amp * self.lowness(t)
    }

    /// Outlier probability of a pixel: `outlier_scale · (p_b + p_t c³ + p_r [repeating])`,
    /// capped at 0.95.
    pub fn p_outlier(&self, t: f32, label: u8) -> f64 {
        let c = self.lowness(t);
        let rep = if label == LABEL_REPEATING {
            self.p_out_repeat
        } else {
            0.0
        };
        (self.outlier_scale * (self.p_out_base + self.p_out_lowtex * c * c * c + rep)).min(0.95)
    }
}

/// The smooth, unit-variance pseudo-random field `g` over the world (metres) of the shared
/// error: `g(X) = √(2/M) Σ_m cos(k_m · X + φ_m)`, M plane waves with uniformly random
/// directions, wavelengths uniform in [`EmulationParams::shared_wavelength`] and phases
/// uniform, from ChaCha8 stream `(seed, "shrd")`. It depends only on the seed and the world
/// point, so every edge and keyframe sees the same value at the same point.
#[derive(Clone, Debug)]
pub struct SharedField {
    waves: Vec<(Vector3<f64>, f64)>,
}

impl SharedField {
    /// The field of a sequence seed.
    pub fn new(prm: &EmulationParams, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(seed, 0x7368_7264, 0, 0));
        let [l0, l1] = prm.shared_wavelength;
        let waves = (0..prm.shared_waves)
            .map(|_| {
                let dir = loop {
                    let d = Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng));
                    if d.norm() > 1e-6 {
                        break d.normalize();
                    }
                };
                let lambda = l0 + (l1 - l0) * rng.random::<f64>();
                let phase = rng.random::<f64>() * std::f64::consts::TAU;
                (dir * (std::f64::consts::TAU / lambda), phase)
            })
            .collect();
        SharedField { waves }
    }

    /// `g(X)`, zero mean and unit variance over the world.
    pub fn value(&self, x: &Vector3<f64>) -> f64 {
        if self.waves.is_empty() {
            return 0.0;
        }
        let sum: f64 = self.waves.iter().map(|(k, ph)| (k.dot(x) + ph).cos()).sum();
        sum * (2.0 / self.waves.len() as f64).sqrt()
    }

    /// Where the ray of a pixel meets the displaced surface: the pixel's camera centre
    /// `centre` sees the true point `x` (unit normal `normal`, facing the camera) and the
    /// surface is displaced by `δ = a(c) g(x)` along the normal; the ray meets the displaced
    /// (locally planar) surface at `x + δ / (r̂·N) r̂` (`r̂` the ray direction, `|r̂·N|`
    /// clamped at 0.2 at grazing incidence). Two keyframes that see the same `x` get points
    /// on the same displaced surface: `(X̂ − x)·N = δ` for both.
    pub fn displaced(
        &self,
        prm: &EmulationParams,
        centre: &Vector3<f64>,
        x: &Vector3<f64>,
        normal: &Vector3<f64>,
        t: f32,
    ) -> Vector3<f64> {
        ray_shift(centre, x, normal, prm.shared_sigma(t) * self.value(x))
    }
}

/// `x + δ / (r̂·N) r̂`: the point of the ray from `centre` through `x` at normal offset `δ`
/// from the plane through `x` with unit normal `normal` (`|r̂·N|` clamped at 0.2).
fn ray_shift(
    centre: &Vector3<f64>,
    x: &Vector3<f64>,
    normal: &Vector3<f64>,
    delta: f64,
) -> Vector3<f64> {
    let r = (x - centre).normalize();
    let cos = r.dot(normal);
    let cos = if cos.abs() < 0.2 {
        0.2f64.copysign(cos)
    } else {
        cos
    };
    x + r * (delta / cos)
}

/// Per-keyframe inputs of the flow emulation (coarse grid, `h × w`).
pub struct KeyframeGeom {
    /// `world_from_cam` (metres).
    pub world_from_cam: Se3,
    /// World point seen by each coarse pixel (metres); `None` when nothing is hit.
    pub points: Vec<Option<Vector3<f64>>>,
    /// Unit surface normal (facing the camera) of each coarse pixel's hit; zero when
    /// nothing is hit.
    pub normals: Vec<Vector3<f64>>,
    /// Surface index of each coarse pixel (for the repeating pattern).
    pub surface: Vec<usize>,
    /// Label per coarse pixel.
    pub label: Vec<u8>,
    /// Texture measure per coarse pixel.
    pub texture: Vec<f32>,
}

/// The emulated outputs of one edge, `h × w` pixels.
pub struct EdgeFlow {
    /// `[h, w, 2]` coarse coordinates in frame j.
    pub target: Vec<f32>,
    /// `[h, w, 2]` confidences in [0, 1].
    pub weight: Vec<f32>,
    /// 1 where the target is a gross outlier.
    pub outlier: Vec<u8>,
    /// 0 out of view or behind, 1 occluded, 2 visible.
    pub visibility: Vec<u8>,
}

/// Logistic function.
fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// Emulates edge `i → j` (index `e`, ChaCha8 stream `(seed, e)`):
/// * true correspondence `p* = π(K, T_j⁻¹ X_p)` of the world point `X_p` of coarse pixel `p`;
/// * visibility: in view if `p*` lies in `[0, w−1] × [0, h−1]` and the homogeneous depth
///   `z_j · d_i = z_j / z_i` is at least `min_depth` (the BA's scale-free guard); occluded if the segment
///   from camera j to `X_p` hits something more than 5 mm before `X_p`;
/// * visible pixels: `target = π(K, T_j⁻¹ X̃_p) + σ n` (n ~ N(0, I₂)), where `X̃_p` is
///   where the ray of `p` meets the surface displaced by `a(c) g(X_p) N(X_p)`, the
///   world-anchored shared error ([`SharedField::displaced`]; `X̃_p = X_p` and the target
///   `p* + σ n` when `a = 0`), or with probability
///   [`EmulationParams::p_outlier`] an outlier: on a repeating pattern the projection of
///   `X_p ± P·u` or `X_p ± P·v` (one period along a pattern direction), elsewhere
///   `p* + ρ (cos α, sin α)` with ρ ~ U(2, 6) coarse pixels;
/// * weight per component `σ(b + 0.8 n₁ + 0.4 n_c)` with
///   `b = 2.8 − 3 ln(σ̄/σ₀) − 0.5 [|i−j| > radius] − 1 [repeating]`, with
///   `σ̄ = √(σ_ind² + s²)` the pixel's expected flow error: `σ_ind` its independent flow
///   noise without the noise multiplier, `s` the flow error (the parallax) of a
///   one-standard-deviation shared displacement (`σ̄ = σ_ind` when `a = 0`), minus 6 for an outlier the front end notices
///   (probability `p_detect`), so some
///   outliers stay confident and some inliers are timid;
/// * invalid pixels: weight uniform in `[0, w_invalid)`, target finite (clamped projection,
///   or the pixel itself when behind the camera).
#[allow(clippy::too_many_arguments)]
pub fn emulate_edge(
    scene: &Scene,
    k: &Intrinsics,
    hw: [usize; 2],
    src: &KeyframeGeom,
    dst: &KeyframeGeom,
    long_range: bool,
    prm: &EmulationParams,
    field: &SharedField,
    seed: u64,
    e: usize,
) -> EdgeFlow {
    let [h, w] = hw;
    let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(seed, 0x666c_6f77, e as u64, 0));
    let mut target = vec![0f32; h * w * 2];
    let mut weight = vec![0f32; h * w * 2];
    let mut outlier = vec![0u8; h * w];
    let mut visibility = vec![0u8; h * w];
    let cam_from_world_j = dst.world_from_cam.inverse();
    let cam_from_world_i = src.world_from_cam.inverse();
    let cj = dst.world_from_cam.translation;
    let (wf, hf) = ((w - 1) as f64, (h - 1) as f64);
    // Projection into j of a point whose source pixel has depth `zi` in frame i.
    let project = |x: &Vector3<f64>, zi: f64| -> Option<Vector2<f64>> {
        let q = cam_from_world_j.transform_point(x);
        (q.z > 1e-9 && q.z >= prm.min_depth * zi).then(|| k.project(&q))
    };
    let in_view = |p: &Vector2<f64>| p.x >= 0.0 && p.y >= 0.0 && p.x <= wf && p.y <= hf;
    for v in 0..h {
        for u in 0..w {
            let p = v * w + u;
            // Draw every random number of the pixel up front so that the stream's position
            // does not depend on which branch is taken.
            let n = [gauss(&mut rng), gauss(&mut rng)];
            let n_shared = gauss(&mut rng);
            let n_comp = [gauss(&mut rng), gauss(&mut rng)];
            let u_out: f64 = rng.random();
            let u_det: f64 = rng.random();
            let u_dir: f64 = rng.random();
            let u_mag: f64 = rng.random();
            let u_inv = [rng.random::<f64>(), rng.random::<f64>()];
            let src_px = Vector2::new(u as f64, v as f64);
            let Some(x) = src.points[p] else {
                target[2 * p] = u as f32;
                target[2 * p + 1] = v as f32;
                weight[2 * p] = (u_inv[0] * prm.w_invalid) as f32;
                weight[2 * p + 1] = (u_inv[1] * prm.w_invalid) as f32;
                continue;
            };
            let q = cam_from_world_j.transform_point(&x);
            let zi = cam_from_world_i.transform_point(&x).z;
            let sigma = prm.sigma(src.texture[p]);
            let truth = project(&x, zi);
            let visible = match truth {
                Some(t) if in_view(&t) => {
                    if scene.visible(&cj, &x, 0.005) {
                        2
                    } else {
                        1
                    }
                }
                _ => 0,
            };
            visibility[p] = visible;
            if visible != 2 {
                let t = if q.z > 1e-9 {
                    let t = k.project(&q);
                    Vector2::new(t.x.clamp(-wf, 2.0 * wf), t.y.clamp(-hf, 2.0 * hf))
                } else {
                    src_px
                };
                let t = t + Vector2::new(n[0], n[1]) * sigma;
                target[2 * p] = t.x as f32;
                target[2 * p + 1] = t.y as f32;
                weight[2 * p] = (u_inv[0] * prm.w_invalid) as f32;
                weight[2 * p + 1] = (u_inv[1] * prm.w_invalid) as f32;
                continue;
            }
            let Some(pstar) = truth else { continue };
            let label = src.label[p];
            // The shared error: the projection of the displaced surface point, the same for
            // every edge that sees X. Its expected flow size `s_exp` (the flow error of a
            // one-std displacement) enters the confidence.
            let nrm = src.normals[p];
            let ci = &src.world_from_cam.translation;
            let a_exp = prm.shared_sigma(src.texture[p]);
            let mut tgt = pstar;
            let mut s_exp = 0.0;
            if a_exp > 0.0 {
                if let Some(q1) = project(&ray_shift(ci, &x, &nrm, a_exp), zi) {
                    s_exp = (q1 - pstar).norm();
                }
                let xd = field.displaced(prm, ci, &x, &nrm, src.texture[p]);
                if let Some(q) = project(&xd, zi) {
                    tgt = q;
                }
            }
            let mut is_out = false;
            if u_out < prm.p_outlier(src.texture[p], label) {
                let mut shifted = None;
                if label == LABEL_REPEATING {
                    if let Some((pu, pv, period)) = scene.pattern(src.surface[p]) {
                        // One period along a pattern direction: the first of the four
                        // (random start) whose shifted point stays in view.
                        let dirs = [pu, -pu, pv, -pv];
                        let start = (u_dir * 4.0) as usize;
                        shifted = (0..4).find_map(|o| {
                            project(&(x + dirs[(start + o) % 4] * period), zi).filter(in_view)
                        });
                    }
                }
                tgt = match shifted {
                    Some(s) => s,
                    None => {
                        let ang = u_dir * std::f64::consts::TAU;
                        let mag = 2.0 + 4.0 * u_mag;
                        pstar + Vector2::new(ang.cos(), ang.sin()) * mag
                    }
                };
                is_out = true;
            }
            let t = tgt + Vector2::new(n[0], n[1]) * sigma;
            target[2 * p] = t.x as f32;
            target[2 * p + 1] = t.y as f32;
            // Confidence falls with the expected flow error: logit slope −conf_slope per
            // e-fold of σ/σ₀ (σ without the noise multiplier), so the weight tracks the
            // inverse noise variance over most of its range (a trained network's
            // calibration), with some saturation at the top.
            let sigma_ind = prm.sigma_nominal(src.texture[p]);
            let sigma_exp = if s_exp > 0.0 {
                (sigma_ind * sigma_ind + s_exp * s_exp).sqrt()
            } else {
                sigma_ind
            };
            let rel_sigma = sigma_exp / prm.sigma_floor;
            let mut b = prm.conf_bias
                - prm.conf_slope * rel_sigma.ln()
                - if long_range { 0.5 } else { 0.0 };
            if label == LABEL_REPEATING {
                b -= prm.repeat_penalty;
            }
            if is_out && u_det < prm.p_detect {
                b -= prm.detect_penalty;
            }
            for comp in 0..2 {
                let wv = sigmoid(b + 0.8 * n_shared + 0.4 * n_comp[comp]);
                weight[2 * p + comp] = wv.clamp(0.0, 1.0) as f32;
            }
            outlier[p] = is_out as u8;
        }
    }
    EdgeFlow {
        target,
        weight,
        outlier,
        visibility,
    }
}

/// DROID-like raw damping of keyframe pixels: `η = 0.01 · softplus(−2.5 + 2.4 c + 0.5 n)`,
/// about 1e-3 on texture and 1e-2 on flat surfaces (ChaCha8 stream `(seed, keyframe)`).
pub fn damping(texture: &[f32], prm: &EmulationParams, seed: u64, kf: usize) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(seed, 0x6461_6d70, kf as u64, 0));
    texture
        .iter()
        .map(|&t| {
            let a = -2.5 + 2.4 * prm.lowness(t) + 0.5 * gauss(&mut rng);
            let softplus = if a > 30.0 { a } else { a.exp().ln_1p() };
            (0.01 * softplus) as f32
        })
        .collect()
}

/// Convex-upsampling logits `[576, h, w]` of one keyframe from its true full-resolution
/// depth `depth` (`H × W`, any unit). For full-res pixel `(8i + dy, 8j + dx)` and neighbour
/// `k = 3 ky + kx` at coarse `(i + ky − 1, j + kx − 1)`, channel `c = 64 k + 8 dy + dx`:
/// ```text
/// logit = −(Δx² + Δy²) / (2 · 0.45²) − 0.5 · min((ln(D_pix / D_nb) / 0.04)², 40) + 0.25 ξ
/// Δy = dy/8 − (ky − 1),  Δx = dx/8 − (kx − 1),  ξ ~ triangular(−1, 1)
/// ```
/// where `D_nb` is the depth at the neighbour's full-res position `(8(i+ky−1), 8(j+kx−1))`;
/// neighbours outside the grid get −10. The spatial term is bilinear-like; the depth term
/// makes the softmax pick neighbours on the same surface, so convex upsampling follows depth
/// discontinuities. Channel `c` draws its noise from ChaCha8 stream `(seed, keyframe, c)`.
pub fn upmask_logits(depth: &[f32], hw_full: [usize; 2], seed: u64, kf: usize) -> Vec<f32> {
    let [hh, ww] = hw_full;
    let (h, w) = (hh / 8, ww / 8);
    let mut out = vec![0f32; UPMASK_CHANNELS * h * w];
    let ln: Vec<f32> = depth.iter().map(|&d| d.max(1e-6).ln()).collect();
    out.par_chunks_mut(h * w)
        .enumerate()
        .for_each(|(c, plane)| {
            let k = c / 64;
            let (dy, dx) = ((c % 64) / 8, c % 8);
            let (ky, kx) = (k / 3, k % 3);
            let dyf = dy as f64 / 8.0 - (ky as f64 - 1.0);
            let dxf = dx as f64 / 8.0 - (kx as f64 - 1.0);
            let spatial = -(dxf * dxf + dyf * dyf) / (2.0 * 0.45 * 0.45);
            let mut rng =
                ChaCha8Rng::seed_from_u64(stream_seed(seed, 0x7570_6d6b, kf as u64, c as u64));
            for i in 0..h {
                for j in 0..w {
                    let r: u32 = rng.random();
                    let xi = ((r & 0xffff) as f64 + (r >> 16) as f64) / 65535.0 - 1.0;
                    let ni = i as isize + ky as isize - 1;
                    let nj = j as isize + kx as isize - 1;
                    let val = if ni < 0 || nj < 0 || ni >= h as isize || nj >= w as isize {
                        -10.0
                    } else {
                        let lp = ln[(8 * i + dy) * ww + 8 * j + dx] as f64;
                        let lnb = ln[8 * ni as usize * ww + 8 * nj as usize] as f64;
                        let dd = (lp - lnb) / 0.04;
                        spatial - 0.5 * (dd * dd).min(40.0) + 0.25 * xi
                    };
                    plane[i * w + j] = val as f32;
                }
            }
        });
    out
}

/// The front end's pose estimate: the truth with a rotation random walk (0.05° per keyframe)
/// plus white rotation noise (0.5°), and a centre random walk of 5 % of each step's length
/// plus 5 mm white noise, all zero at keyframe 0 (which fixes the export frame), every
/// magnitude times `px_scale`. The front end's pose error is commensurate with the angle of
/// one coarse pixel, so `px_scale = max(1, 64 / w)` for a coarse grid `w` pixels wide: 1 for a
/// 512-pixel-wide front end, 2 for `tiny`'s 32 coarse pixels (256 full resolution). Input and output are `world_from_cam` in
/// metres.
pub fn perturb_poses(world_from_cam: &[Se3], seed: u64, px_scale: f64) -> Vec<Se3> {
    let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(seed, 0x706f_7365, 0, 0));
    let deg = std::f64::consts::PI / 180.0;
    let mut rw_rot = Vector3::zeros();
    let mut rw_c = Vector3::zeros();
    let mut out = Vec::with_capacity(world_from_cam.len());
    for (k, t) in world_from_cam.iter().enumerate() {
        let g = |rng: &mut ChaCha8Rng| Vector3::new(gauss(rng), gauss(rng), gauss(rng));
        let a = g(&mut rng);
        let b = g(&mut rng);
        let c = g(&mut rng);
        let d = g(&mut rng);
        if k == 0 {
            out.push(*t);
            continue;
        }
        let step = (t.translation - world_from_cam[k - 1].translation).norm();
        rw_rot += a * (0.05 * deg * px_scale);
        rw_c += b * (0.05 * step * px_scale);
        let rot = so3_exp(&(rw_rot + c * (0.5 * deg * px_scale))) * t.rotation;
        let centre = t.translation + rw_c + d * (0.005 * px_scale);
        out.push(Se3::new(rot, centre));
    }
    out
}

/// The front end's inverse-depth estimate of one keyframe (metric units, `h × w`):
/// `d̂ = d · exp(ε)`, with `ε = Σ_{m<3} a_m cos(f_m·p + φ_m) + 0.02 n` a smooth field of
/// amplitude ~5 % plus white noise, and on hard surfaces (labels 1, 2) an extra
/// `0.08 cos(g·p + ψ) + 0.05 n'` (ChaCha8 stream `(seed, keyframe)`). Always positive.
pub fn perturb_disps(inv: &[f64], label: &[u8], hw: [usize; 2], seed: u64, kf: usize) -> Vec<f64> {
    let [h, w] = hw;
    let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(seed, 0x6469_7370, kf as u64, 0));
    let mut waves = Vec::new();
    for m in 0..4 {
        let amp = if m < 3 { 0.03 } else { 0.08 };
        let ang = rng.random::<f64>() * std::f64::consts::TAU;
        let freq = (0.5 + 1.5 * rng.random::<f64>()) * std::f64::consts::TAU / w.max(h) as f64;
        let phase = rng.random::<f64>() * std::f64::consts::TAU;
        waves.push((amp, freq * ang.cos(), freq * ang.sin(), phase));
    }
    let mut out = Vec::with_capacity(h * w);
    for v in 0..h {
        for u in 0..w {
            let p = v * w + u;
            let wave = |m: usize| {
                let (a, fx, fy, ph): (f64, f64, f64, f64) = waves[m];
                a * (fx * u as f64 + fy * v as f64 + ph).cos()
            };
            let n1 = gauss(&mut rng);
            let n2 = gauss(&mut rng);
            let mut eps = wave(0) + wave(1) + wave(2) + 0.02 * n1;
            if label[p] == LABEL_TEXTURELESS || label[p] == LABEL_REPEATING {
                eps += wave(3) + 0.05 * n2;
            }
            out.push(inv[p] * eps.exp());
        }
    }
    out
}

/// Shares a keyframe-indexed full-resolution depth buffer with the upmask generator.
pub fn upmask_generator(
    depth_full: Arc<Vec<f32>>,
    hw_full: [usize; 2],
    seed: u64,
) -> Arc<dyn Fn(usize) -> Vec<f32> + Send + Sync> {
    Arc::new(move |kf: usize| {
        let n = hw_full[0] * hw_full[1];
        match depth_full.get(kf * n..(kf + 1) * n) {
            Some(d) => upmask_logits(d, hw_full, seed, kf),
            None => vec![0.0; UPMASK_CHANNELS * n / 64],
        }
    })
}
