//! Fusion benchmark: TSDF integration time per 512×384 keyframe at 2 cm and 1 cm voxels on an
//! analytic room, meshing time, and peak resident memory (VmHWM).
//!
//! Run with `cargo bench --bench fusion` (options after `--`: `--frames N`, `--voxels 0.02,0.01`,
//! `--weighting inv-sigma|inv-var|uniform`, `--skip-mesh`, `--dump DIR`). The scene is a 6 × 3 ×
//! 6 m box room with a sphere of radius 0.5 m, seen by a camera turning on a circle of radius
//! 1 m around the room's centre; depth is ray-cast exactly, `σ_z = 0.01 z²`, the weighting is
//! the default 1/σ_z and τ = 4 voxels.
//!
//! `--dump DIR` writes the keyframes as NumPy files (`depth.npy` [N, H, W] f32 metres,
//! `depth_sigma.npy` [N, H, W] f32, `cam_from_world.npy` [N, 4, 4] f64, `intrinsics.npy`
//! [3, 3] f64) and the timings and mesh scores as `pvfusion.json`, for
//! `bench/open3d_fusion.py`, which fuses the same inputs with Open3D.

use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use pvfusion::geom::Se3;
use pvfusion::mesh::marching_cubes::{extract_mesh, MeshBound};
use pvfusion::tsdf::{DepthFrame, Volume, VolumeParams, Weighting};
use std::io::Write;
use std::path::Path;
use std::time::Instant;

const W: usize = 512;
const H: usize = 384;
const K: [f64; 4] = [300.0, 300.0, 255.5, 191.5];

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

/// Writes a little-endian `.npy` (format 1.0) with the given dtype descriptor and shape.
fn write_npy(path: &Path, descr: &str, shape: &[usize], data: &[u8]) -> std::io::Result<()> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_s = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header =
        format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_s}, }}");
    // Magic (6) + version (2) + length (2) + header + '\n', padded to a multiple of 64.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    f.write_all(b"\x93NUMPY\x01\x00")?;
    f.write_all(&(header.len() as u16).to_le_bytes())?;
    f.write_all(header.as_bytes())?;
    f.write_all(data)?;
    f.flush()
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn f64_bytes(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn dump_inputs(dir: &Path, poses: &[Se3], depths: &[Vec<f32>], sigmas: &[Vec<f32>]) {
    std::fs::create_dir_all(dir).expect("create dump dir");
    let n = poses.len();
    let flat = |v: &[Vec<f32>]| f32_bytes(&v.concat());
    write_npy(&dir.join("depth.npy"), "<f4", &[n, H, W], &flat(depths)).expect("depth.npy");
    write_npy(
        &dir.join("depth_sigma.npy"),
        "<f4",
        &[n, H, W],
        &flat(sigmas),
    )
    .expect("depth_sigma.npy");
    let mut m = Vec::with_capacity(16 * n);
    for p in poses {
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
    let k = [K[0], 0.0, K[2], 0.0, K[1], K[3], 0.0, 0.0, 1.0];
    write_npy(&dir.join("intrinsics.npy"), "<f8", &[3, 3], &f64_bytes(&k)).expect("intrinsics");
}

fn vm_hwm_kib() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// User + system CPU time of the process in seconds (from /proc/self/stat, 10 ms ticks).
fn cpu_seconds() -> f64 {
    let Ok(s) = std::fs::read_to_string("/proc/self/stat") else {
        return f64::NAN;
    };
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let Some(rest) = s.rfind(')').map(|i| &s[i + 2..]) else {
        return f64::NAN;
    };
    let f: Vec<&str> = rest.split_whitespace().collect();
    let tick = |i: usize| {
        f.get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(f64::NAN)
    };
    (tick(11) + tick(12)) / 100.0
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let frames = args
        .iter()
        .position(|a| a == "--frames")
        .and_then(|i| args.get(i + 1))
        .and_then(|s| s.parse().ok())
        .unwrap_or(20usize);
    let skip_mesh = args.iter().any(|a| a == "--skip-mesh");
    let opt = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let voxels: Vec<f64> = opt("--voxels")
        .map(|s| s.split(',').filter_map(|v| v.parse().ok()).collect())
        .unwrap_or_else(|| vec![0.02, 0.01]);
    let weighting = opt("--weighting")
        .map(|s| Weighting::from_name(&s).expect("--weighting inv-sigma|inv-var|uniform"))
        .unwrap_or_default();
    let dump = opt("--dump").map(std::path::PathBuf::from);
    let poses: Vec<Se3> = (0..frames)
        .map(|k| {
            let a = k as f64 / frames as f64 * std::f64::consts::TAU;
            let eye = Vector3::new(a.cos(), -0.2 * (2.0 * a).sin(), a.sin());
            let target = eye + Vector3::new((a + 1.2).cos(), 0.25, (a + 1.2).sin());
            look_at(eye, target)
        })
        .collect();
    let t0 = Instant::now();
    let depths: Vec<Vec<f32>> = poses.iter().map(render).collect();
    let sigmas: Vec<Vec<f32>> = depths
        .iter()
        .map(|d| d.iter().map(|z| 0.01 * z * z).collect())
        .collect();
    println!(
        "fusion bench: {frames} keyframes {W}x{H}, {} rayon threads, rendering {:.2} s",
        rayon::current_num_threads(),
        t0.elapsed().as_secs_f64()
    );
    if let Some(dir) = &dump {
        dump_inputs(dir, &poses, &depths, &sigmas);
        println!("keyframes written to {}", dir.display());
    }
    println!("weighting {}", weighting.name());
    println!(
        "| voxel | blocks | integrate ms/kf (median wall) | mean wall | CPU ms/kf | mesh ms | triangles | mean / max vertex error (mm) | VmHWM MiB |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    let mut json = Vec::new();
    for voxel in voxels {
        let mut params = VolumeParams::new(voxel, 4.0 * voxel);
        params.weighting = weighting;
        let mut vol = Volume::new(params).expect("params");
        let mut times = Vec::new();
        let cpu0 = cpu_seconds();
        for (k, pose) in poses.iter().enumerate() {
            let frame = DepthFrame {
                width: W,
                height: H,
                depth: &depths[k],
                depth_sigma: &sigmas[k],
                color: None,
                intrinsics: K,
                cam_from_world: *pose,
            };
            let t = Instant::now();
            vol.integrate(&frame).expect("integrate");
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let cpu_ms = (cpu_seconds() - cpu0) * 1e3 / frames as f64;
        let mean = times.iter().sum::<f64>() / times.len() as f64;
        let med = median(&mut times);
        if skip_mesh {
            println!(
                "| {:.0} cm | {} | {med:.1} | {mean:.1} | {cpu_ms:.1} | - | - | - | - |",
                voxel * 100.0,
                vol.blocks().len()
            );
            continue;
        }
        let t = Instant::now();
        let cpu1 = cpu_seconds();
        let mesh = extract_mesh(&vol, MeshBound::MaxUncertainty(f64::INFINITY));
        let mesh_ms = t.elapsed().as_secs_f64() * 1e3;
        let mesh_cpu_ms = (cpu_seconds() - cpu1) * 1e3;
        let (err_mean, err_max) = mesh_score(&mesh.positions);
        println!(
            "| {:.0} cm | {} | {med:.1} | {mean:.1} | {cpu_ms:.1} | {mesh_ms:.0} (CPU {mesh_cpu_ms:.0}) | {} | {:.2} / {:.2} | {:.0} |",
            voxel * 100.0,
            vol.blocks().len(),
            mesh.faces.len(),
            err_mean * 1e3,
            err_max * 1e3,
            vm_hwm_kib().unwrap_or(0) as f64 / 1024.0
        );
        json.push(format!(
            "{{\"voxel\": {voxel}, \"blocks\": {}, \"integrate_ms_median\": {med}, \"integrate_ms_mean\": {mean}, \"integrate_cpu_ms\": {cpu_ms}, \"mesh_ms\": {mesh_ms}, \"mesh_cpu_ms\": {mesh_cpu_ms}, \"triangles\": {}, \"vertices\": {}, \"err_mean_m\": {err_mean}, \"err_max_m\": {err_max}}}",
            vol.blocks().len(),
            mesh.faces.len(),
            mesh.positions.len()
        ));
    }
    if let Some(dir) = &dump {
        let body = format!(
            "{{\"frames\": {frames}, \"threads\": {}, \"weighting\": \"{}\", \"runs\": [{}]}}\n",
            rayon::current_num_threads(),
            weighting.name(),
            json.join(", ")
        );
        std::fs::write(dir.join("pvfusion.json"), body).expect("pvfusion.json");
    }
}
