//! Evaluation benchmark: 1 M ground-truth points against 1 M samples of an estimated mesh,
//! both directions. Prints wall times per stage and the peak resident set size (VmHWM).
//!
//! Run: `cargo bench --bench eval` (release profile). Optional argument: the number of
//! points (default 1000000), e.g. `cargo bench --bench eval -- 200000`.
//!
//! `--dump DIR` (for `bench/compare_open3d.py`) also times the plain cloud-to-cloud distances
//! in both directions on the ground-truth cloud and the displaced estimate's samples (tree
//! build + nearest-neighbour queries, what Open3D's `compute_point_cloud_distance` does) and
//! writes `gt.npy`, `est.npy` ([N, 3] f64), the distances `acc.npy` (est → gt), `comp.npy`
//! (gt → est) and the timings `pvfusion_eval.json`, and skips the other stages.

use pvfusion::eval::{self, EvalOptions, IcpOptions, KdTree};
use pvfusion::geom::Sim3;
use pvfusion::mesh::TriMesh;
use std::path::PathBuf;
use std::time::Instant;

mod common;
use common::{cpu_seconds, f64_bytes, vm_hwm_kib, vm_rss_kib, write_npy};

/// A room corner with a box: floor 4 × 4 m, two walls 4 × 3 m, a 0.6 m box (41.8 m²).
fn room() -> TriMesh {
    let mut positions: Vec<[f32; 3]> = Vec::new();
    let mut faces = Vec::new();
    let mut quad = |q: [[f32; 3]; 4]| {
        let i = positions.len() as u32;
        positions.extend(q);
        faces.push([i, i + 1, i + 2]);
        faces.push([i, i + 2, i + 3]);
    };
    quad([
        [0.0, 0.0, 0.0],
        [4.0, 0.0, 0.0],
        [4.0, 4.0, 0.0],
        [0.0, 4.0, 0.0],
    ]);
    quad([
        [0.0, 0.0, 0.0],
        [0.0, 4.0, 0.0],
        [0.0, 4.0, 3.0],
        [0.0, 0.0, 3.0],
    ]);
    quad([
        [0.0, 0.0, 0.0],
        [0.0, 0.0, 3.0],
        [4.0, 0.0, 3.0],
        [4.0, 0.0, 0.0],
    ]);
    let (x0, x1, y0, y1, h) = (1.5f32, 2.1, 1.0, 1.6, 0.6);
    quad([[x0, y0, h], [x1, y0, h], [x1, y1, h], [x0, y1, h]]);
    quad([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y0, h], [x0, y0, h]]);
    quad([[x1, y0, 0.0], [x1, y1, 0.0], [x1, y1, h], [x1, y0, h]]);
    quad([[x1, y1, 0.0], [x0, y1, 0.0], [x0, y1, h], [x1, y1, h]]);
    quad([[x0, y1, 0.0], [x0, y0, 0.0], [x0, y0, h], [x0, y1, h]]);
    TriMesh {
        positions,
        faces,
        ..Default::default()
    }
}

/// Refines every quad into a `k × k` grid of triangles (to have a realistic face count).
fn refine(m: &TriMesh, k: usize) -> TriMesh {
    let mut out = TriMesh::default();
    for pair in m.faces.chunks(2) {
        let f = pair[0];
        let g = pair[1];
        let (a, b, c, d) = (
            m.positions[f[0] as usize],
            m.positions[f[1] as usize],
            m.positions[f[2] as usize],
            m.positions[g[2] as usize],
        );
        let at = |u: f32, v: f32| -> [f32; 3] {
            std::array::from_fn(|i| {
                a[i] + u * (b[i] - a[i]) + v * (d[i] - a[i]) + u * v * (a[i] - b[i] + c[i] - d[i])
            })
        };
        let base = out.positions.len() as u32;
        for j in 0..=k {
            for i in 0..=k {
                out.positions
                    .push(at(i as f32 / k as f32, j as f32 / k as f32));
            }
        }
        let id = |i: usize, j: usize| base + (j * (k + 1) + i) as u32;
        for j in 0..k {
            for i in 0..k {
                out.faces.push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
                out.faces.push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
            }
        }
    }
    out
}

/// Runs `f`, printing wall and CPU seconds.
fn timed<T>(label: &str, f: impl FnOnce() -> T) -> T {
    let c = cpu_seconds();
    let t = Instant::now();
    let out = f();
    println!(
        "  {label:<34} {:>7.3} s wall {:>7.2} s CPU",
        t.elapsed().as_secs_f64(),
        cpu_seconds() - c
    );
    out
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let n: usize = args
        .iter()
        .find_map(|a| a.parse().ok())
        .unwrap_or(1_000_000);
    let dump: Option<PathBuf> = args
        .iter()
        .position(|a| a == "--dump")
        .and_then(|i| args.get(i + 1))
        .map(PathBuf::from);
    let threads = rayon::current_num_threads();
    let mesh = refine(&room(), 100);
    let area = 41.8;
    let density = n as f64 / area;
    println!(
        "eval bench: {n} GT points vs {n} samples, {} faces, density {density:.0}/m², {threads} threads",
        mesh.faces.len()
    );
    // GT cloud: the room sampled once with another seed (no faces → used as is).
    let gt_pts = eval::sample_mesh(&mesh, density, 99).expect("sample gt");
    let gt = TriMesh {
        positions: gt_pts
            .iter()
            .map(|p| [p[0] as f32, p[1] as f32, p[2] as f32])
            .collect(),
        ..Default::default()
    };
    // Estimate: the same mesh displaced by 1 cm and rotated by 0.5°.
    let offset = Sim3 {
        scale: 1.0,
        rotation: pvfusion::nalgebra::UnitQuaternion::from_scaled_axis(
            pvfusion::nalgebra::Vector3::new(0.0, 0.0, 0.5f64.to_radians()),
        ),
        translation: pvfusion::nalgebra::Vector3::new(0.0, 0.0, 0.01),
    };
    let hwm0 = vm_hwm_kib();
    if let Some(dir) = &dump {
        side_by_side(dir, &mesh, &gt_pts, density, &offset);
        return;
    }

    // Stage timings.
    let est_pts = timed("sample est mesh", || {
        eval::sample_mesh(&mesh, density, 1).expect("sample")
    });
    let gt_tree = timed("build GT tree", || KdTree::new(&gt_pts));
    let acc = timed("accuracy queries (within 0.5 m)", || {
        eval::knn::nearest_distances_bounded_in(&gt_tree, &est_pts, 0.5)
    });
    let est_tree = timed("build est tree", || KdTree::new(&est_pts));
    let comp = timed("completeness queries (within 0.5 m)", || {
        eval::knn::nearest_distances_bounded_in(&est_tree, &gt_pts, 0.5)
    });
    let unbounded = timed("accuracy queries (unbounded)", || {
        eval::knn::nearest_distances_in(&gt_tree, &est_pts)
    });
    assert_eq!(acc.len(), unbounded.len());
    assert_eq!(comp.len(), gt_pts.len());
    drop((gt_tree, est_tree));

    // End to end through evaluate() (sampling, both trees, both directions, metrics).
    let opts = EvalOptions {
        density_per_m2: density,
        gt_from_est: offset,
        ..Default::default()
    };
    let r = timed("evaluate() end to end", || {
        eval::evaluate(&mesh, &gt, &opts).expect("evaluate")
    });
    println!(
        "    acc RMSE {:.4} m, comp RMSE {:.4} m, F {:.3}",
        r.accuracy.rmse.unwrap_or(f64::NAN),
        r.completeness.rmse.unwrap_or(f64::NAN),
        r.fscore
    );
    let with_icp = EvalOptions {
        icp: Some(IcpOptions::default()),
        ..opts
    };
    let r = timed("evaluate() + ICP (PCA normals)", || {
        eval::evaluate(&mesh, &gt, &with_icp).expect("evaluate with ICP")
    });
    let icp = r.icp.as_ref().expect("icp report");
    println!(
        "    {} ICP iterations, converged {}, acc RMSE {:.4} m",
        icp.iterations,
        icp.converged,
        r.accuracy.rmse.unwrap_or(f64::NAN)
    );
    println!(
        "  peak RSS (VmHWM) {} MiB (after building the inputs: {} MiB)",
        vm_hwm_kib().map_or("?".into(), |k| (k / 1024).to_string()),
        hwm0.map_or("?".into(), |k| (k / 1024).to_string())
    );
}

/// The cloud-to-cloud part of the evaluation on its own, timed stage by stage, with its inputs
/// and outputs written for `bench/open3d_eval.py` (see the module docs).
fn side_by_side(
    dir: &std::path::Path,
    mesh: &TriMesh,
    gt_pts: &[[f64; 3]],
    density: f64,
    offset: &Sim3,
) {
    std::fs::create_dir_all(dir).expect("create dump dir");
    let est_pts: Vec<[f64; 3]> = eval::sample_mesh(mesh, density, 1)
        .expect("sample")
        .iter()
        .map(|p| {
            let q = offset.transform_point(&pvfusion::nalgebra::Vector3::new(p[0], p[1], p[2]));
            [q.x, q.y, q.z]
        })
        .collect();
    let rss_before = vm_rss_kib().unwrap_or(0) as f64 / 1024.0;
    println!(
        "side by side (cloud to cloud, unbounded, {} threads):",
        rayon::current_num_threads()
    );
    let stage = |label: &str, f: &mut dyn FnMut()| -> (f64, f64) {
        let c = cpu_seconds();
        let t = Instant::now();
        f();
        let (w, cpu) = (t.elapsed().as_secs_f64(), cpu_seconds() - c);
        println!("  {label:<34} {w:>7.3} s wall {cpu:>7.2} s CPU");
        (w, cpu)
    };
    let c0 = cpu_seconds();
    let t0 = Instant::now();
    let mut gt_tree = None;
    let b1 = stage("build GT tree", &mut || gt_tree = Some(KdTree::new(gt_pts)));
    let mut acc = Vec::new();
    let gt_tree = gt_tree.expect("tree");
    let q1 = stage("accuracy queries (est -> GT)", &mut || {
        acc = eval::knn::nearest_distances_in(&gt_tree, &est_pts)
    });
    let mut est_tree = None;
    let b2 = stage("build est tree", &mut || {
        est_tree = Some(KdTree::new(&est_pts))
    });
    let est_tree = est_tree.expect("tree");
    let mut comp = Vec::new();
    let q2 = stage("completeness queries (GT -> est)", &mut || {
        comp = eval::knn::nearest_distances_in(&est_tree, gt_pts)
    });
    let (total, total_cpu) = (t0.elapsed().as_secs_f64(), cpu_seconds() - c0);
    let peak = vm_hwm_kib().unwrap_or(0) as f64 / 1024.0;
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let flat = |v: &[[f64; 3]]| f64_bytes(v.as_flattened());
    write_npy(
        &dir.join("gt.npy"),
        "<f8",
        &[gt_pts.len(), 3],
        &flat(gt_pts),
    )
    .expect("gt.npy");
    write_npy(
        &dir.join("est.npy"),
        "<f8",
        &[est_pts.len(), 3],
        &flat(&est_pts),
    )
    .expect("est.npy");
    write_npy(&dir.join("acc.npy"), "<f8", &[acc.len()], &f64_bytes(&acc)).expect("acc.npy");
    write_npy(
        &dir.join("comp.npy"),
        "<f8",
        &[comp.len()],
        &f64_bytes(&comp),
    )
    .expect("comp.npy");
    let body = format!(
        "{{\"gt_points\": {}, \"est_points\": {}, \"threads\": {}, \"build_gt_s\": {}, \"acc_s\": {}, \"build_est_s\": {}, \"comp_s\": {}, \"total_s\": {total}, \"total_cpu_s\": {total_cpu}, \"acc_mean_m\": {}, \"comp_mean_m\": {}, \"rss_before_mib\": {rss_before}, \"peak_rss_mib\": {peak}}}\n",
        gt_pts.len(),
        est_pts.len(),
        rayon::current_num_threads(),
        b1.0,
        q1.0,
        b2.0,
        q2.0,
        mean(&acc),
        mean(&comp)
    );
    std::fs::write(dir.join("pvfusion_eval.json"), body).expect("pvfusion_eval.json");
    println!(
        "  total {total:.3} s wall {total_cpu:.2} s CPU, peak RSS {peak:.0} MiB; written to {}",
        dir.display()
    );
}
