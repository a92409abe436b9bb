//! Evaluation benchmark: 1 M ground-truth points against 1 M samples of an estimated mesh,
//! both directions. Prints wall times per stage and the peak resident set size (VmHWM).
//!
//! Run: `cargo bench --bench eval` (release profile). Optional argument: the number of
//! points (default 1000000), e.g. `cargo bench --bench eval -- 200000`.

use pvfusion::eval::{self, EvalOptions, IcpOptions, KdTree};
use pvfusion::geom::Sim3;
use pvfusion::mesh::TriMesh;
use std::time::Instant;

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

fn vm_hwm_kib() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

fn main() {
    let n: usize = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(1_000_000);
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

    // Stage timings.
    let t = Instant::now();
    let est_pts = eval::sample_mesh(&mesh, density, 1).expect("sample est");
    let t_sample = t.elapsed();
    let t = Instant::now();
    let gt_tree = KdTree::new(&gt_pts);
    let t_build_gt = t.elapsed();
    let t = Instant::now();
    let acc = eval::knn::nearest_distances_bounded_in(&gt_tree, &est_pts, 0.5);
    let t_acc = t.elapsed();
    let t = Instant::now();
    let est_tree = KdTree::new(&est_pts);
    let t_build_est = t.elapsed();
    let t = Instant::now();
    let comp = eval::knn::nearest_distances_bounded_in(&est_tree, &gt_pts, 0.5);
    let t_comp = t.elapsed();
    let t = Instant::now();
    let unbounded = eval::knn::nearest_distances_in(&gt_tree, &est_pts);
    let t_unb = t.elapsed();
    assert_eq!(acc.len(), unbounded.len());
    drop((gt_tree, est_tree));
    println!("  sample est mesh        {:>8.3} s", t_sample.as_secs_f64());
    println!(
        "  build GT tree          {:>8.3} s",
        t_build_gt.as_secs_f64()
    );
    println!(
        "  accuracy queries       {:>8.3} s (bounded 0.5 m)",
        t_acc.as_secs_f64()
    );
    println!(
        "  build est tree         {:>8.3} s",
        t_build_est.as_secs_f64()
    );
    println!(
        "  completeness queries   {:>8.3} s (bounded 0.5 m)",
        t_comp.as_secs_f64()
    );
    println!("  accuracy, unbounded    {:>8.3} s", t_unb.as_secs_f64());
    let _ = comp;

    // End to end through evaluate() (sampling, both trees, both directions, metrics).
    let opts = EvalOptions {
        density_per_m2: density,
        gt_from_est: offset,
        ..Default::default()
    };
    let t = Instant::now();
    let r = eval::evaluate(&mesh, &gt, &opts).expect("evaluate");
    let t_eval = t.elapsed();
    println!(
        "  evaluate() end to end  {:>8.3} s  (acc RMSE {:.4} m, comp RMSE {:.4} m, F {:.3})",
        t_eval.as_secs_f64(),
        r.accuracy.rmse.unwrap_or(f64::NAN),
        r.completeness.rmse.unwrap_or(f64::NAN),
        r.fscore
    );
    let t = Instant::now();
    let with_icp = EvalOptions {
        icp: Some(IcpOptions::default()),
        ..opts
    };
    let r = eval::evaluate(&mesh, &gt, &with_icp).expect("evaluate with ICP");
    let t_icp = t.elapsed();
    let icp = r.icp.as_ref().expect("icp report");
    println!(
        "  evaluate() + ICP (PCA normals) {:>8.3} s  ({} iterations, converged {}, acc RMSE {:.4} m)",
        t_icp.as_secs_f64(),
        icp.iterations,
        icp.converged,
        r.accuracy.rmse.unwrap_or(f64::NAN)
    );
    println!(
        "  peak RSS (VmHWM)       {} MiB (after building the inputs: {} MiB)",
        vm_hwm_kib().map_or("?".into(), |k| (k / 1024).to_string()),
        hwm0.map_or("?".into(), |k| (k / 1024).to_string())
    );
}
