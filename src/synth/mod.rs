//! Synthetic EuRoC-style sequences with an emulated learned front end.
//!
//! [`generate`] writes a complete sequence folder (see `docs/synthetic.md`):
//! `mav0/cam0` (752×480 PNGs rendered through EuRoC cam0's real calibration), the 200 Hz
//! body ground truth, the ground-truth surface cloud, `frontend.safetensors` (an emulated
//! DROID-SLAM export) and `truth/` (the true keyframe poses, depths and labels for tests).
//! [`generate_in_memory`] builds the export and the truth without touching the disk.
//!
//! Frames and units: the ground-truth world W is in metres, z up; the export's world frame
//! E has keyframe 0's camera at the identity and a non-metric scale (mean estimated inverse
//! depth 1): `p_E = s · cam0_from_world(p_W)` with `s` export units per metre.

pub mod frontend;
pub mod observed;
pub mod output;
pub mod path;
pub mod render;
pub mod world;

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::Arc;

use nalgebra::Vector3;
use rand::Rng;
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::geom::camera::Intrinsics;
use crate::geom::{Se3, Sim3};
use crate::io::frontend::{FrontendExport, Upmask};

use frontend::{EmulationParams, KeyframeGeom};
use path::{CameraPath, EdgeParams, Timeline};
use world::Scene;

/// A size preset.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Preset {
    /// About 8 keyframes at 256×192: unit tests, seconds.
    Tiny,
    /// About 40 keyframes at 512×384: the demo.
    Small,
    /// About 300 keyframes at 512×384 (coarse 64×48), about 3000 edges: benchmarks.
    Euroc,
}

impl FromStr for Preset {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "tiny" => Ok(Preset::Tiny),
            "small" => Ok(Preset::Small),
            "euroc" => Ok(Preset::Euroc),
            other => Err(Error::Invalid(format!(
                "unknown preset `{other}` (expected tiny, small or euroc)"
            ))),
        }
    }
}

impl fmt::Display for Preset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Preset::Tiny => "tiny",
            Preset::Small => "small",
            Preset::Euroc => "euroc",
        })
    }
}

/// Options of a synthetic sequence.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthOptions {
    /// The size preset.
    pub preset: Preset,
    /// Seed of every random stream (same seed ⇒ byte-identical files).
    pub seed: u64,
    /// Keyframe count (overrides the preset).
    pub keyframes: Option<usize>,
    /// Front-end image size `[H, W]`, multiples of 8 (overrides the preset).
    pub image_size: Option<[usize; 2]>,
    /// Multiplier of the flow noise σ (1.0 default).
    pub noise_scale: f64,
    /// Multiplier of the outlier probabilities (1.0 default).
    pub outlier_scale: f64,
    /// Multiplier of the shared (world-anchored) flow error (1.0 default; 0 gives the
    /// independent-error-only targets of earlier versions).
    pub shared_scale: f64,
}

impl SynthOptions {
    /// The preset's defaults with the given seed.
    pub fn new(preset: Preset, seed: u64) -> Self {
        SynthOptions {
            preset,
            seed,
            keyframes: None,
            image_size: None,
            noise_scale: 1.0,
            outlier_scale: 1.0,
            shared_scale: 1.0,
        }
    }
}

/// What [`generate`] produced.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthSummary {
    /// Keyframes N.
    pub keyframes: usize,
    /// Edges E.
    pub edges: usize,
    /// Coarse grid `[h, w]`.
    pub coarse: [usize; 2],
    /// Front-end image `[H, W]`.
    pub image_size: [usize; 2],
    /// Points in `mav0/pointcloud0/data.ply`.
    pub gt_points: usize,
    /// Of those, the points some keyframe saw (`truth/observed.ply`).
    pub observed_points: usize,
    /// Path of `frontend.safetensors`.
    pub frontend_path: PathBuf,
    /// Total bytes of all files written.
    pub bytes_written: u64,
}

/// The resolved settings of a run.
#[derive(Clone, Debug)]
pub struct Settings {
    /// Keyframes N.
    pub keyframes: usize,
    /// Front-end image `[H, W]`.
    pub image_size: [usize; 2],
    /// Camera frames (20 Hz) between keyframes.
    pub stride: u64,
    /// Supersampling factor of the raw images (per axis).
    pub raw_supersample: usize,
    /// Target edges per keyframe.
    pub edges_per_keyframe: f64,
    /// Seed.
    pub seed: u64,
    /// Emulation parameters.
    pub emulation: EmulationParams,
}

impl Settings {
    /// Resolves and validates the options.
    pub fn from_options(opts: &SynthOptions) -> Result<Settings> {
        let (kf, size, stride, ss) = match opts.preset {
            Preset::Tiny => (8, [192, 256], 4, 1),
            Preset::Small => (40, [384, 512], 5, 2),
            Preset::Euroc => (300, [384, 512], 4, 1),
        };
        let keyframes = opts.keyframes.unwrap_or(kf);
        if !(2..=5000).contains(&keyframes) {
            return Err(Error::Invalid(format!(
                "synth: --keyframes must be in 2..=5000, got {keyframes}"
            )));
        }
        let image_size = opts.image_size.unwrap_or(size);
        let [hh, ww] = image_size;
        if hh % 8 != 0 || ww % 8 != 0 || hh < 32 || ww < 32 || hh > 4096 || ww > 4096 {
            return Err(Error::Invalid(format!(
                "synth: image size must be H×W multiples of 8 within 32..=4096, got {hh}×{ww}"
            )));
        }
        // depth_full alone is N·H·W·4 bytes, the targets and weights E·h·w·16 with E ≈ 10 N.
        let pixels = keyframes as u128 * hh as u128 * ww as u128;
        if pixels > 400_000_000 {
            return Err(Error::Invalid(format!(
                "synth: keyframes × H × W = {pixels} exceeds 4e8 pixels (about 4 GB of truth)"
            )));
        }
        for (name, v) in [
            ("noise scale", opts.noise_scale),
            ("outlier scale", opts.outlier_scale),
            ("shared-error scale", opts.shared_scale),
        ] {
            if !v.is_finite() || !(0.0..=100.0).contains(&v) {
                return Err(Error::Invalid(format!(
                    "synth: {name} must be finite and within 0..=100, got {v}"
                )));
            }
        }
        let emulation = EmulationParams {
            noise_scale: opts.noise_scale,
            outlier_scale: opts.outlier_scale,
            shared_scale: opts.shared_scale,
            ..EmulationParams::default()
        };
        Ok(Settings {
            keyframes,
            image_size,
            stride,
            raw_supersample: ss,
            edges_per_keyframe: 10.0,
            seed: opts.seed,
            emulation,
        })
    }

    /// The front end's full-resolution pinhole intrinsics `K_fe` (DROID's EuRoC
    /// preprocessing is about `fx = fy = 0.58 W` with the principal point near the centre):
    /// `[0.58 W, 0.58 W, W/2, H/2]`.
    pub fn k_full(&self) -> Intrinsics {
        let [hh, ww] = self.image_size;
        Intrinsics::from_array([
            0.58 * ww as f64,
            0.58 * ww as f64,
            ww as f64 / 2.0,
            hh as f64 / 2.0,
        ])
    }

    /// Coarse grid `[h, w]`.
    pub fn coarse(&self) -> [usize; 2] {
        [self.image_size[0] / 8, self.image_size[1] / 8]
    }

    /// The keyframe timeline.
    pub fn timeline(&self) -> Timeline {
        Timeline {
            stride: self.stride,
            keyframes: self.keyframes,
        }
    }

    /// The edge-selection parameters (DROID backend: radius 3; NMS 1, mean flow < 0.7 w; no
    /// NMS under 30 keyframes, whose few long-range candidates it would otherwise remove).
    pub fn edge_params(&self) -> EdgeParams {
        EdgeParams {
            radius: 3,
            nms: if self.keyframes >= 30 { 1 } else { 0 },
            target_edges: (self.edges_per_keyframe * self.keyframes as f64).round() as usize,
            max_per_frame: 16,
            max_flow: 0.7 * self.coarse()[1] as f64,
        }
    }
}

/// The truth behind a synthetic export (for tests and evaluation).
#[derive(Clone, Debug)]
pub struct SynthTruth {
    /// `world_from_export`: maps export-frame points to the ground-truth world (metres).
    pub world_from_export: Sim3,
    /// Export units per metre (`1 / world_from_export.scale`).
    pub scale: f64,
    /// True `cam_from_world` of each keyframe in the export frame (export units).
    pub cam_from_export: Vec<Se3>,
    /// True `world_from_cam` of each keyframe in the ground-truth world (metres).
    pub world_from_cam: Vec<Se3>,
    /// True inverse depth per coarse pixel `[N, h, w]` (export units⁻¹; ray cast through
    /// full-res pixel `(8u, 8v)`).
    pub inv_depth: Vec<f32>,
    /// True depth per full-res pixel `[N, H, W]` (export units).
    pub depth_full: Arc<Vec<f32>>,
    /// Surface label per coarse pixel `[N, h, w]`: 0 textured, 1 textureless, 2 repeating,
    /// 3 none.
    pub labels: Vec<u8>,
    /// Texture measure `√λ_min` of the structure tensor per coarse pixel `[N, h, w]`.
    pub texture: Vec<f32>,
    /// The flow noise σ per source coarse pixel `[N, h, w]`, coarse pixels.
    pub flow_sigma: Vec<f32>,
    /// 1 where an edge's target is a gross outlier, `[E, h, w]`.
    pub outlier: Vec<u8>,
    /// Per edge pixel: 0 out of view or behind, 1 occluded, 2 visible, `[E, h, w]`.
    pub visibility: Vec<u8>,
    /// EuRoC timestamps of the keyframes (ns).
    pub stamps: Vec<u64>,
}

/// An export and its truth.
#[derive(Clone, Debug)]
pub struct SynthScene {
    /// The emulated front-end export (upmask generated on demand).
    pub export: FrontendExport,
    /// The truth.
    pub truth: SynthTruth,
    /// The resolved settings.
    pub settings: Settings,
}

/// A 64-bit seed for random stream `(seed, stream, a, b)`.
pub(crate) fn stream_seed(seed: u64, stream: u64, a: u64, b: u64) -> u64 {
    world::hash3(a as i64, b as i64, stream as i64, seed)
}

/// A standard normal draw (Box–Muller on two uniforms in (0, 1]).
pub(crate) fn gauss<R: Rng>(rng: &mut R) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Builds the export and its truth in memory (no raw images, no files).
pub fn generate_in_memory(opts: &SynthOptions) -> Result<SynthScene> {
    build(opts, &|_, _, _| {})
}

/// The in-memory pipeline with progress reports.
fn build(opts: &SynthOptions, progress: &dyn Fn(&str, u64, u64)) -> Result<SynthScene> {
    let st = Settings::from_options(opts)?;
    let scene = Scene::room();
    let camera_path = CameraPath::default();
    let tl = st.timeline();
    let n = st.keyframes;
    let hw_full = st.image_size;
    let [h, w] = st.coarse();
    let k_full = st.k_full();
    let k_coarse = k_full.scaled(1.0 / 8.0);
    let world_from_cam: Vec<Se3> = (0..n)
        .map(|k| camera_path.world_from_cam(tl.tau(k)))
        .collect();

    // 1. Front-end render, one keyframe at a time: the texture measure of the image, the
    // full-res depth (metres, kept), and the coarse geometry.
    let total = n as u64;
    let mut depth_metric: Vec<f32> = Vec::with_capacity(n * hw_full[0] * hw_full[1]);
    let mut geoms: Vec<KeyframeGeom> = Vec::with_capacity(n);
    for (k, pose) in world_from_cam.iter().enumerate() {
        let f = render::render_frontend(&scene, &k_full, hw_full, pose);
        let texture = render::texture_measure(&f.intensity, hw_full);
        depth_metric.extend_from_slice(&f.depth);
        #[allow(clippy::type_complexity)]
        let cells: Vec<(Option<Vector3<f64>>, Vector3<f64>, usize, u8)> = (0..h * w)
            .into_par_iter()
            .map(|p| {
                let (u, v) = (p % w, p / w);
                let nrm = k_full.normalize((8 * u) as f64, (8 * v) as f64);
                let dir = pose.transform_vector(&Vector3::new(nrm.x, nrm.y, 1.0));
                match scene.cast(&pose.translation, &dir, 1e-9) {
                    Some(hit) => (
                        Some(hit.point),
                        hit.normal,
                        hit.surface,
                        scene.label(hit.surface),
                    ),
                    None => (None, Vector3::zeros(), usize::MAX, world::LABEL_NONE),
                }
            })
            .collect();
        geoms.push(KeyframeGeom {
            world_from_cam: *pose,
            points: cells.iter().map(|c| c.0).collect(),
            normals: cells.iter().map(|c| c.1).collect(),
            surface: cells.iter().map(|c| c.2).collect(),
            label: cells.iter().map(|c| c.3).collect(),
            texture,
        });
        progress("render front-end images", k as u64 + 1, total);
    }

    // 2. True coarse inverse depth (metric), the estimate, and the export scale s.
    let inv_metric: Vec<Vec<f64>> = geoms
        .iter()
        .map(|g| {
            let inv = g.world_from_cam.inverse();
            g.points
                .iter()
                .map(|p| match p {
                    Some(x) => 1.0 / inv.transform_point(x).z.max(1e-9),
                    None => 1e-3,
                })
                .collect()
        })
        .collect();
    let est_inv: Vec<Vec<f64>> = (0..n)
        .map(|k| frontend::perturb_disps(&inv_metric[k], &geoms[k].label, [h, w], st.seed, k))
        .collect();
    let mut acc = 0.0;
    for d in est_inv.iter().flatten() {
        acc += d;
    }
    // DROID's normalisation: mean estimated inverse depth 1 ⇒ s = mean(d̂_metric).
    let s = acc / (n * h * w) as f64;
    let cam0_from_world = world_from_cam[0].inverse();
    let export_from_world = Sim3 {
        scale: s,
        rotation: cam0_from_world.rotation,
        translation: cam0_from_world.translation * s,
    };
    let world_from_export = export_from_world.inverse();
    // cam_k_from_export = (R_k0, s · t_k0) with T_k0 = cam_k_from_world · world_from_cam0.
    let to_export = |pose_wc: &Se3| {
        let t = pose_wc.inverse().compose(&world_from_cam[0]);
        Se3::new(t.rotation, t.translation * s)
    };
    let cam_from_export: Vec<Se3> = world_from_cam.iter().map(to_export).collect();
    let est_world_from_cam =
        frontend::perturb_poses(&world_from_cam, st.seed, (64.0 / w as f64).max(1.0));
    let est_poses: Vec<Se3> = est_world_from_cam.iter().map(to_export).collect();
    let disps: Vec<f32> = est_inv.iter().flatten().map(|d| (d / s) as f32).collect();
    let inv_depth: Vec<f32> = inv_metric
        .iter()
        .flatten()
        .map(|d| (d / s) as f32)
        .collect();
    for z in depth_metric.iter_mut() {
        *z = (*z as f64 * s) as f32;
    }
    let depth_full = Arc::new(depth_metric);

    // 3. Edges and flow.
    let edges = path::select_edges(
        &scene,
        &k_coarse,
        [h, w],
        &world_from_cam,
        &st.edge_params(),
    );
    let e_count = edges.len();
    // The progress callback is not `Sync`: run the edges in chunks and report between them.
    let radius = st.edge_params().radius;
    let field = frontend::SharedField::new(&st.emulation, st.seed);
    let mut flows: Vec<frontend::EdgeFlow> = Vec::with_capacity(e_count);
    for (c, chunk) in edges.chunks(64).enumerate() {
        let part: Vec<frontend::EdgeFlow> = chunk
            .par_iter()
            .enumerate()
            .map(|(o, &(i, j))| {
                frontend::emulate_edge(
                    &scene,
                    &k_coarse,
                    [h, w],
                    &geoms[i],
                    &geoms[j],
                    i.abs_diff(j) > radius,
                    &st.emulation,
                    &field,
                    st.seed,
                    c * 64 + o,
                )
            })
            .collect();
        flows.extend(part);
        progress("emulate flow", flows.len() as u64, e_count as u64);
    }
    let mut target = Vec::with_capacity(e_count * h * w * 2);
    let mut weight = Vec::with_capacity(e_count * h * w * 2);
    let mut outlier = Vec::with_capacity(e_count * h * w);
    let mut visibility = Vec::with_capacity(e_count * h * w);
    for f in flows {
        target.extend(f.target);
        weight.extend(f.weight);
        outlier.extend(f.outlier);
        visibility.extend(f.visibility);
    }
    let mut damping = Vec::with_capacity(n * h * w);
    let mut labels = Vec::with_capacity(n * h * w);
    let mut texture = Vec::with_capacity(n * h * w);
    let mut flow_sigma = Vec::with_capacity(n * h * w);
    for (k, g) in geoms.iter().enumerate() {
        damping.extend(frontend::damping(&g.texture, &st.emulation, st.seed, k));
        labels.extend_from_slice(&g.label);
        texture.extend_from_slice(&g.texture);
        flow_sigma.extend(g.texture.iter().map(|&t| st.emulation.sigma(t) as f32));
    }
    let stamps: Vec<u64> = (0..n).map(|k| tl.stamp(k)).collect();
    let mut metadata = BTreeMap::new();
    metadata.insert("format".to_string(), "pvfusion-frontend".to_string());
    metadata.insert("version".to_string(), "1".to_string());
    metadata.insert("source".to_string(), "pvfusion-synth".to_string());
    metadata.insert(
        "sequence".to_string(),
        format!("synth-{}-seed{}", opts.preset, st.seed),
    );
    let export = FrontendExport {
        metadata,
        n,
        e: e_count,
        h,
        w,
        poses: est_poses,
        disps,
        intrinsics: k_coarse.to_array(),
        image_size: hw_full,
        timestamps: stamps.iter().map(|&t| t as i64).collect(),
        ii: edges.iter().map(|e| e.0).collect(),
        jj: edges.iter().map(|e| e.1).collect(),
        target,
        weight,
        damping: Some(damping),
        upmask: Some(Upmask::Generated(frontend::upmask_generator(
            depth_full.clone(),
            hw_full,
            st.seed,
        ))),
    };
    let truth = SynthTruth {
        world_from_export,
        scale: s,
        cam_from_export,
        world_from_cam,
        inv_depth,
        depth_full,
        labels,
        texture,
        flow_sigma,
        outlier,
        visibility,
        stamps,
    };
    Ok(SynthScene {
        export,
        truth,
        settings: st,
    })
}

/// Generates a complete synthetic EuRoC-style sequence under `out_dir` (created if
/// missing). `progress(stage, done, total)` is called as stages advance.
pub fn generate(
    opts: &SynthOptions,
    out_dir: &Path,
    progress: &dyn Fn(&str, u64, u64),
) -> Result<SynthSummary> {
    let scene = build(opts, progress)?;
    output::write_all(&scene, out_dir, progress)
}

#[cfg(test)]
mod tests;
