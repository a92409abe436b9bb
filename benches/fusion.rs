//! Fusion benchmark: TSDF integration time per 512×384 keyframe at 2 cm and 1 cm voxels on an
//! analytic room, meshing time, and peak resident memory (VmHWM).
//!
//! Run with `cargo bench --bench fusion` (optionally `-- --frames N`). The scene is a 6 × 3 ×
//! 6 m box room with a sphere of radius 0.5 m, seen by a camera turning on a circle of radius
//! 1 m around the room's centre; depth is ray-cast exactly, `σ_z = 0.01 z²`, the weighting is
//! the default 1/σ_z and τ = 4 voxels.

use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use pvfusion::geom::Se3;
use pvfusion::mesh::marching_cubes::{extract_mesh, MeshBound};
use pvfusion::tsdf::{DepthFrame, Volume, VolumeParams};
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
    println!(
        "| voxel | blocks | integrate ms/kf (median wall) | mean wall | CPU ms/kf | mesh ms | triangles | VmHWM MiB |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for voxel in [0.02, 0.01] {
        let mut vol = Volume::new(VolumeParams::new(voxel, 4.0 * voxel)).expect("params");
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
                "| {:.0} cm | {} | {med:.1} | {mean:.1} | {cpu_ms:.1} | - | - | - |",
                voxel * 100.0,
                vol.blocks().len()
            );
            continue;
        }
        let t = Instant::now();
        let mesh = extract_mesh(&vol, MeshBound::MaxUncertainty(f64::INFINITY));
        let mesh_ms = t.elapsed().as_secs_f64() * 1e3;
        println!(
            "| {:.0} cm | {} | {med:.1} | {mean:.1} | {cpu_ms:.1} | {mesh_ms:.0} | {} | {:.0} |",
            voxel * 100.0,
            vol.blocks().len(),
            mesh.faces.len(),
            vm_hwm_kib().unwrap_or(0) as f64 / 1024.0
        );
    }
}
