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

/// Process CPU time (user + system, all threads) in seconds, from /proc/self/stat.
fn cpu_s() -> f64 {
    let Ok(s) = std::fs::read_to_string("/proc/self/stat") else {
        return f64::NAN;
    };
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let Some(rest) = s.rsplit(')').next() else {
        return f64::NAN;
    };
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| {
        f.get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(f64::NAN)
    };
    (ticks(11) + ticks(12)) / 100.0
}

/// Runs `f`, printing wall and CPU seconds.
fn timed<T>(label: &str, f: impl FnOnce() -> T) -> T {
    let c = cpu_s();
    let t = Instant::now();
    let out = f();
    println!(
        "  {label:<34} {:>7.3} s wall {:>7.2} s CPU",
        t.elapsed().as_secs_f64(),
        cpu_s() - c
    );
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
