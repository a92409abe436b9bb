//! Fusion benchmark: TSDF integration time per 512×384 keyframe at 2 cm and 1 cm voxels on an
//! analytic room, meshing time, and peak resident memory (VmHWM).
//!
//! Run with `cargo bench --bench fusion` (options after `--`: `--frames N`, `--voxels 0.02,0.01`,
//! `--weighting inv-sigma|inv-var|uniform`, `--skip-mesh`, `--dump DIR`). The scene is a 6 × 3 ×
//! 6 m box room with a sphere of radius 0.5 m, seen by a camera turning on a circle of radius
//! 1 m around the room's centre; depth is ray-cast exactly, `σ_z = 0.01 z²`, the weighting is
//! the default 1/σ_z and τ = 4 voxels.
//!
//! `--depths FILE --export FILE` fuses real pipeline keyframes instead: the full-resolution
//! `depth`, `depth_sigma` and `poses` (`cam_from_world`) of a `depths.safetensors` written by
//! `pvfusion reconstruct --save-depths`, with the export's intrinsics × 8 (e.g. synth `euroc`;
//! `--frames N` keeps the first N keyframes, `--voxels` must then be given; there is no analytic
//! surface to score the mesh against).
//!
//! `--upsample` (with `--depths`) first times the ×8 convex upsampling of every keyframe as
//! `reconstruct` does it (`disps`, `disps_var` of the `depths.safetensors` — the BA's final
//! state — and the export's `upmask`, default options), per keyframe, and checks that the
//! result equals the stored `depth` where that is valid.
//!
//! `--no-simd` forces the portable integration kernel (the AVX2 one gives the same bits).
//!
//! `--bound-unc-rel K` meshes at `reconstruct`'s default rule (`--max-uncertainty-rel K`; its
//! default is K = 0.5), `--bound-rel K` at the relative std bound (`--max-std-rel K`), instead
//! of everything observed.
//!
//! `--dump DIR` writes the keyframes as NumPy files (`depth.npy` [N, H, W] f32 metres,
//! `depth_sigma.npy` [N, H, W] f32, `cam_from_world.npy` [N, 4, 4] f64, `intrinsics.npy`
//! [3, 3] f64) and the timings and mesh scores as `pvfusion.json`, for
//! `bench/open3d_fusion.py`, which fuses the same inputs with Open3D.

use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use pvfusion::geom::Se3;
use pvfusion::io::safetensors::SafeTensorsFile;
use pvfusion::mesh::marching_cubes::{extract_mesh, MeshBound};
use pvfusion::pipeline::fusion::{resolve_bound, BoundRule};
use pvfusion::tsdf::{DepthFrame, Volume, VolumeParams, Weighting};
use pvfusion::upsample::{upsample, UpsampleOptions};
use std::path::Path;
use std::time::Instant;

mod common;
use common::{cpu_seconds, f32_bytes, f64_bytes, json_num, vm_hwm_kib, vm_rss_kib, write_npy};

const W: usize = 512;
const H: usize = 384;
const K: [f64; 4] = [300.0, 300.0, 255.5, 191.5];

/// The keyframes to fuse: size, intrinsics, poses, depth and σ_z maps.
struct Keyframes {
    width: usize,
    height: usize,
    intrinsics: [f64; 4],
    poses: Vec<Se3>,
    depths: Vec<Vec<f32>>,
    sigmas: Vec<Vec<f32>>,
    /// The analytic room (mesh errors can be scored) or pipeline keyframes.
    analytic: bool,
}

/// Reads `depth`, `depth_sigma` and `poses` of the first `frames` keyframes of a
/// `depths.safetensors` and the full-resolution intrinsics (coarse × 8) of the export.
fn load_keyframes(depths: &Path, export: &Path, frames: Option<usize>) -> Keyframes {
    let f = SafeTensorsFile::open(depths).expect("open depths.safetensors");
    let d = f.tensor("depth").expect("tensor depth");
    let sg = f.tensor("depth_sigma").expect("tensor depth_sigma");
    let shape = d.shape().to_vec();
    assert_eq!(shape.len(), 3, "depth must be [N, H, W]");
    let (n, height, width) = (shape[0], shape[1], shape[2]);
    let n = frames.map_or(n, |k| k.min(n));
    let poses_v = f.tensor("poses").expect("tensor poses").to_f64_vec();
    let poses = (0..n)
        .map(|k| {
            let mut a = [0.0; 7];
            a.copy_from_slice(&poses_v[7 * k..7 * k + 7]);
            Se3::from_txyz_qxyzw(&a)
        })
        .collect();
    let depths = (0..n)
        .map(|k| d.slice_first_axis(k).expect("depth row"))
        .collect();
    let sigmas = (0..n)
        .map(|k| sg.slice_first_axis(k).expect("depth_sigma row"))
        .collect();
    let e = SafeTensorsFile::open(export).expect("open export");
    let kc = e
        .tensor("intrinsics")
        .expect("tensor intrinsics")
        .to_f64_vec();
    assert_eq!(kc.len(), 4, "intrinsics must be [4]");
    Keyframes {
        width,
        height,
        intrinsics: [8.0 * kc[0], 8.0 * kc[1], 8.0 * kc[2], 8.0 * kc[3]],
        poses,
        depths,
        sigmas,
        analytic: false,
    }
}

fn look_at(eye: Vector3<f64>, target: Vector3<f64>) -> Se3 {
    let z = (target - eye).normalize();
    let up = Vector3::new(0.0, -1.0, 0.0);
    let x = up.cross(&z).normalize();
    let y = z.cross(&x);
    let rot = UnitQuaternion::from_matrix(&Matrix3::from_columns(&[x, y, z]));
    Se3::new(rot, eye).inverse()
}

/// Depth along the optical axis of the room (box `|x|, |z| ≤ 3`, `|y| ≤ 1.5`) and a sphere.
fn render(pose: &Se3) -> Vec<f32> {
    let wfc = pose.inverse();
    let o = wfc.translation;
    let half = Vector3::new(3.0, 1.5, 3.0);
    let sc = Vector3::new(1.2, 0.8, 1.5);
    let sr = 0.5;
    let mut out = vec![0f32; W * H];
    for y in 0..H {
        for x in 0..W {
            let rc = Vector3::new((x as f64 - K[2]) / K[0], (y as f64 - K[3]) / K[1], 1.0);
            let r = wfc.transform_vector(&rc);
            let mut best = f64::INFINITY;
            for a in 0..3 {
                if r[a].abs() > 1e-12 {
                    let t = (half[a] * r[a].signum() - o[a]) / r[a];
                    if t > 0.0 {
                        best = best.min(t);
                    }
                }
            }
            let oc = o - sc;
            let (qa, qb, qc) = (r.dot(&r), 2.0 * r.dot(&oc), oc.dot(&oc) - sr * sr);
            let disc = qb * qb - 4.0 * qa * qc;
            if disc >= 0.0 {
                let t = (-qb - disc.sqrt()) / (2.0 * qa);
                if t > 0.0 {
                    best = best.min(t);
                }
            }
            out[y * W + x] = best as f32;
        }
    }
    out
}

/// Half extents of the room box (m), sphere centre and radius (m).
const HALF: [f64; 3] = [3.0, 1.5, 3.0];
const SPHERE_C: [f64; 3] = [1.2, 0.8, 1.5];
const SPHERE_R: f64 = 0.5;

/// Unsigned distance (m) of a world point to the scene surface (box walls or sphere), for
/// points inside the box. Same formula as `bench/open3d_fusion.py`.
fn surface_distance(p: [f32; 3]) -> f64 {
    let p = [p[0] as f64, p[1] as f64, p[2] as f64];
    let wall = (0..3)
        .map(|a| (HALF[a] - p[a].abs()).abs())
        .fold(f64::INFINITY, f64::min);
    let d = ((p[0] - SPHERE_C[0]).powi(2)
        + (p[1] - SPHERE_C[1]).powi(2)
        + (p[2] - SPHERE_C[2]).powi(2))
    .sqrt();
    wall.min((d - SPHERE_R).abs())
}

/// Mean and max vertex distance to the true surface (m).
fn mesh_score(pos: &[[f32; 3]]) -> (f64, f64) {
    let d: Vec<f64> = pos.iter().map(|&p| surface_distance(p)).collect();
    let mean = d.iter().sum::<f64>() / d.len().max(1) as f64;
    (mean, d.iter().copied().fold(0.0, f64::max))
}

fn dump_inputs(dir: &Path, kf: &Keyframes) {
    std::fs::create_dir_all(dir).expect("create dump dir");
    let n = kf.poses.len();
    let (h, w) = (kf.height, kf.width);
    let flat = |v: &[Vec<f32>]| f32_bytes(&v.concat());
    write_npy(&dir.join("depth.npy"), "<f4", &[n, h, w], &flat(&kf.depths)).expect("depth.npy");
    write_npy(
        &dir.join("depth_sigma.npy"),
        "<f4",
        &[n, h, w],
        &flat(&kf.sigmas),
    )
    .expect("depth_sigma.npy");
    let mut m = Vec::with_capacity(16 * n);
    for p in &kf.poses {
        let h = p.to_matrix();
        for r in 0..4 {
            for c in 0..4 {
                m.push(h[(r, c)]);
            }
        }
    }
    write_npy(
        &dir.join("cam_from_world.npy"),
        "<f8",
        &[n, 4, 4],
        &f64_bytes(&m),
    )
    .expect("cam_from_world.npy");
    let [fx, fy, cx, cy] = kf.intrinsics;
    let k = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0];
    write_npy(&dir.join("intrinsics.npy"), "<f8", &[3, 3], &f64_bytes(&k)).expect("intrinsics");
}

/// Times the upsampling of the first `frames` keyframes (see the module docs).
fn time_upsampling(depths: &Path, export: &Path, frames: Option<usize>) {
    let t = Instant::now();
    let ex = pvfusion::io::frontend::read_export(export).expect("read export");
    let f = SafeTensorsFile::open(depths).expect("open depths.safetensors");
    let disps = f.tensor("disps").expect("tensor disps");
    let var = f.tensor("disps_var").expect("tensor disps_var");
    let stored = f.tensor("depth").expect("tensor depth");
    println!(
        "upsampling: export read in {:.2} s",
        t.elapsed().as_secs_f64()
    );
    let n = frames.map_or(ex.n, |k| k.min(ex.n));
    let opts = UpsampleOptions::default();
    let (mut times, mut decode) = (Vec::new(), 0.0);
    let mut checked = 0usize;
    let cpu0 = cpu_seconds();
    for k in 0..n {
        let d = disps.row(k).expect("disps row").to_f64_vec();
        let v = var.row(k).expect("var row").to_f64_vec();
        let t = Instant::now();
        let mask = ex.upmask_frame(k).expect("upmask");
        decode += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let up = upsample(&d, &v, ex.h, ex.w, mask.as_deref(), &opts).expect("upsample");
        times.push(t.elapsed().as_secs_f64() * 1e3);
        // reconstruct stores the upsampled depth after its depth range: compare where valid.
        let want = stored.slice_first_axis(k).expect("depth row");
        for (a, b) in up.depth.iter().zip(&want) {
            if *b > 0.0 {
                assert_eq!(
                    a.to_bits(),
                    b.to_bits(),
                    "keyframe {k}: upsampled depth differs"
                );
                checked += 1;
            }
        }
    }
    let cpu_ms = (cpu_seconds() - cpu0) * 1e3 / n.max(1) as f64;
    let mean = times.iter().sum::<f64>() / times.len().max(1) as f64;
    let med = median(&mut times);
    println!(
        "upsampling {n} keyframes {}x{} -> {}x{}: {med:.1} ms/kf median wall, {mean:.1} mean, CPU {cpu_ms:.1} ms/kf (incl. the f16 upmask decode, {:.1} ms/kf wall); {checked} pixels equal to the stored depth; VmHWM {:.0} MiB",
        ex.h,
        ex.w,
        8 * ex.h,
        8 * ex.w,
        decode * 1e3 / n.max(1) as f64,
        vm_hwm_kib().unwrap_or(0) as f64 / 1024.0
    );
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let opt = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let frames: Option<usize> = opt("--frames").and_then(|s| s.parse().ok());
    let skip_mesh = args.iter().any(|a| a == "--skip-mesh");
    let no_simd = args.iter().any(|a| a == "--no-simd");
    let voxels: Option<Vec<f64>> =
        opt("--voxels").map(|s| s.split(',').filter_map(|v| v.parse().ok()).collect());
    let weighting = opt("--weighting")
        .map(|s| Weighting::from_name(&s).expect("--weighting inv-sigma|inv-var|uniform"))
        .unwrap_or_default();
    let dump = opt("--dump").map(std::path::PathBuf::from);
    let bound_rule: Option<BoundRule> = match (opt("--bound-unc-rel"), opt("--bound-rel")) {
        (Some(k), _) => Some(BoundRule::MaxUncertaintyRel(
            k.parse().expect("--bound-unc-rel K"),
        )),
        (None, Some(k)) => Some(BoundRule::MaxStdRel(k.parse().expect("--bound-rel K"))),
        (None, None) => None,
    };
    let t0 = Instant::now();
    if let (true, Some(d), Some(e)) = (
        args.iter().any(|a| a == "--upsample"),
        opt("--depths"),
        opt("--export"),
    ) {
        time_upsampling(Path::new(&d), Path::new(&e), frames);
    }
    let kf = match (opt("--depths"), opt("--export")) {
        (Some(d), Some(e)) => load_keyframes(Path::new(&d), Path::new(&e), frames),
        (None, None) => {
            let frames = frames.unwrap_or(20);
            let poses: Vec<Se3> = (0..frames)
                .map(|k| {
                    let a = k as f64 / frames as f64 * std::f64::consts::TAU;
                    let eye = Vector3::new(a.cos(), -0.2 * (2.0 * a).sin(), a.sin());
                    let target = eye + Vector3::new((a + 1.2).cos(), 0.25, (a + 1.2).sin());
                    look_at(eye, target)
                })
                .collect();
            let depths: Vec<Vec<f32>> = poses.iter().map(render).collect();
            let sigmas: Vec<Vec<f32>> = depths
                .iter()
                .map(|d| d.iter().map(|z| 0.01 * z * z).collect())
                .collect();
            Keyframes {
                width: W,
                height: H,
                intrinsics: K,
                poses,
                depths,
                sigmas,
                analytic: true,
            }
        }
        _ => panic!("--depths and --export go together"),
    };
    let voxels = match voxels {
        Some(v) => v,
        None if kf.analytic => vec![0.02, 0.01],
        None => panic!("--voxels is required with --depths"),
    };
    let frames = kf.poses.len();
    println!(
        "fusion bench: {frames} keyframes {}x{} ({}), {} rayon threads, inputs {:.2} s",
        kf.width,
        kf.height,
        if kf.analytic {
            "analytic room"
        } else {
            "depths.safetensors"
        },
        rayon::current_num_threads(),
        t0.elapsed().as_secs_f64()
    );
    if let Some(dir) = &dump {
        dump_inputs(dir, &kf);
        println!("keyframes written to {}", dir.display());
    }
    println!(
        "weighting {}, mesh bound {}",
        weighting.name(),
        bound_rule.map_or("everything observed".to_string(), |b| {
            pvfusion::pipeline::fusion::rule_desc(&b)
        })
    );
    println!(
        "| voxel | blocks | integrate ms/kf (median wall) | mean wall | CPU ms/kf | mesh ms | triangles | mean / max vertex error (mm) | VmHWM MiB |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    let mut json = Vec::new();
    for voxel in voxels {
        let mut params = VolumeParams::new(voxel, 4.0 * voxel);
        params.weighting = weighting;
        let mut vol = Volume::new(params).expect("params");
        vol.set_simd(!no_simd);
        let rss_before = vm_rss_kib().unwrap_or(0) as f64 / 1024.0;
        let mut times = Vec::new();
        let (mut touched, mut updated) = (0u64, 0u64);
        let cpu0 = cpu_seconds();
        for (k, pose) in kf.poses.iter().enumerate() {
            let frame = DepthFrame {
                width: kf.width,
                height: kf.height,
                depth: &kf.depths[k],
                depth_sigma: &kf.sigmas[k],
                color: None,
                color_valid: None,
                intrinsics: kf.intrinsics,
                cam_from_world: *pose,
            };
            let t = Instant::now();
            let st = vol.integrate(&frame).expect("integrate");
            times.push(t.elapsed().as_secs_f64() * 1e3);
            touched += st.touched_blocks as u64;
            updated += st.updated_voxels;
        }
        println!(
            "  {:.0} touched blocks ({:.0} voxels) and {:.0} voxel updates per keyframe",
            touched as f64 / frames as f64,
            touched as f64 * 512.0 / frames as f64,
            updated as f64 / frames as f64
        );
        let cpu_ms = (cpu_seconds() - cpu0) * 1e3 / frames as f64;
        let mean = times.iter().sum::<f64>() / times.len() as f64;
        let med = median(&mut times);
        let vox = if voxel >= 0.01 {
            format!("{:.0} cm", voxel * 100.0)
        } else {
            format!("{voxel:.5}")
        };
        if skip_mesh {
            println!(
                "| {vox} | {} | {med:.1} | {mean:.1} | {cpu_ms:.1} | - | - | - | {:.0} |",
                vol.blocks().len(),
                vm_hwm_kib().unwrap_or(0) as f64 / 1024.0
            );
            continue;
        }
        let t = Instant::now();
        let cpu1 = cpu_seconds();
        let bound = match bound_rule {
            Some(b) => resolve_bound(&vol, b).expect("the bound rule suits the volume's weighting"),
            None => MeshBound::MaxUncertainty(f64::INFINITY),
        };
        let mesh = extract_mesh(&vol, bound);
        let mesh_ms = t.elapsed().as_secs_f64() * 1e3;
        let mesh_cpu_ms = (cpu_seconds() - cpu1) * 1e3;
        let (err_mean, err_max) = if kf.analytic {
            mesh_score(&mesh.positions)
        } else {
            (f64::NAN, f64::NAN)
        };
        let hwm = vm_hwm_kib().unwrap_or(0) as f64 / 1024.0;
        println!(
            "| {vox} | {} | {med:.1} | {mean:.1} | {cpu_ms:.1} | {mesh_ms:.0} (CPU {mesh_cpu_ms:.0}) | {} | {:.2} / {:.2} | {hwm:.0} |",
            vol.blocks().len(),
            mesh.faces.len(),
            err_mean * 1e3,
            err_max * 1e3,
        );
        // NaN is not JSON: unscored runs write null.
        let js = json_num;
        json.push(format!(
            "{{\"voxel\": {voxel}, \"blocks\": {}, \"integrate_ms_median\": {med}, \"integrate_ms_mean\": {mean}, \"integrate_cpu_ms\": {cpu_ms}, \"mesh_ms\": {mesh_ms}, \"mesh_cpu_ms\": {mesh_cpu_ms}, \"triangles\": {}, \"vertices\": {}, \"err_mean_m\": {}, \"err_max_m\": {}, \"rss_before_mib\": {rss_before}, \"peak_rss_mib\": {hwm}}}",
            vol.blocks().len(),
            mesh.faces.len(),
            mesh.positions.len(),
            js(err_mean),
            js(err_max)
        ));
    }
    if let Some(dir) = &dump {
        let body = format!(
            "{{\"frames\": {frames}, \"threads\": {}, \"weighting\": \"{}\", \"analytic\": {}, \"runs\": [{}]}}\n",
            rayon::current_num_threads(),
            weighting.name(),
            kf.analytic,
            json.join(", ")
        );
        std::fs::write(dir.join("pvfusion.json"), body).expect("pvfusion.json");
    }
}
