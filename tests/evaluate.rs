//! `pvfusion evaluate` through the binary, on tiny meshes, clouds and EuRoC-style folders
//! written by the test.

use std::path::Path;

use nalgebra::{UnitQuaternion, Vector3};
use pvfusion::geom::camera::PinholeRadTan;
use pvfusion::geom::{Se3, Sim3};
use pvfusion::io::euroc::{sensor_yaml_text, write_cam_csv, write_groundtruth_csv, CameraCalib};
use pvfusion::io::ply::{read_ply, write_ply_file, PlyFormat};
use pvfusion::mesh::TriMesh;

use crate::util::{pvfusion, stderr, stdout};

/// A square `[0, 1]²` at height `z` (two triangles).
fn plane(z: f32) -> TriMesh {
    TriMesh {
        positions: vec![[0.0, 0.0, z], [1.0, 0.0, z], [1.0, 1.0, z], [0.0, 1.0, z]],
        faces: vec![[0, 1, 2], [0, 2, 3]],
        ..Default::default()
    }
}

/// A regular grid cloud on `[0, 1]²` at `z = 0`, spacing `h`.
fn grid_cloud(h: f32) -> TriMesh {
    let n = (1.0 / h).round() as usize;
    let mut positions = Vec::new();
    for i in 0..=n {
        for j in 0..=n {
            positions.push([i as f32 * h, j as f32 * h, 0.0]);
        }
    }
    TriMesh {
        positions,
        ..Default::default()
    }
}

/// Points on the surface of the box `[0, 2] × [0, 1.5] × [0, 1]` on a 5 cm grid (metres).
fn box_cloud() -> Vec<[f64; 3]> {
    let size = [2.0f64, 1.5, 1.0];
    let h = 0.05f64;
    let mut pts = Vec::new();
    for axis in 0..3 {
        let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
        let (nu, nv) = (
            (size[u] / h).round() as usize,
            (size[v] / h).round() as usize,
        );
        for side in [0.0, size[axis]] {
            for i in 0..=nu {
                for j in 0..=nv {
                    let mut p = [0.0; 3];
                    p[axis] = side;
                    p[u] = i as f64 * h;
                    p[v] = j as f64 * h;
                    pts.push(p);
                }
            }
        }
    }
    pts
}

fn cloud(points: &[[f64; 3]]) -> TriMesh {
    TriMesh {
        positions: points
            .iter()
            .map(|p| [p[0] as f32, p[1] as f32, p[2] as f32])
            .collect(),
        ..Default::default()
    }
}

fn write_mesh(path: &Path, m: &TriMesh) {
    write_ply_file(path, m, PlyFormat::BinaryLittleEndian).unwrap();
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn f(v: &serde_json::Value, path: &[&str]) -> f64 {
    let mut x = v;
    for k in path {
        x = &x[*k];
    }
    x.as_f64()
        .unwrap_or_else(|| panic!("{path:?} is not a number: {x}"))
}

#[test]
fn plane_offset_by_delta_scores_delta_with_align_none() {
    let dir = tempfile::tempdir().unwrap();
    let (est, gt) = (dir.path().join("est.ply"), dir.path().join("gt.ply"));
    let delta = 0.02f32;
    write_mesh(&est, &plane(delta));
    // 5 mm grid: every estimated sample is within sqrt(δ² + (h/√2)²) ≈ 1.016 δ of it.
    write_mesh(&gt, &grid_cloud(0.005));
    let (report, cloud) = (dir.path().join("r.json"), dir.path().join("err.ply"));
    let o = pvfusion()
        .arg("evaluate")
        .arg(&est)
        .arg("--gt")
        .arg(&gt)
        .args(["--align", "none", "--density", "2000", "--seed", "7"])
        .arg("--json")
        .arg(&report)
        .arg("--error-cloud")
        .arg(&cloud)
        .output()
        .unwrap();
    let out = stdout(&o);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    for needle in [
        "RMSE",
        "median",
        "F-score",
        "alignment:     none",
        "gt_from_est",
    ] {
        assert!(out.contains(needle), "missing {needle:?} in\n{out}");
    }
    let r = json(&report);
    let d = delta as f64;
    for key in ["rmse", "mean", "median"] {
        let v = f(&r, &["accuracy", key]);
        assert!(
            v >= d - 1e-6 && v <= d * 1.02,
            "accuracy {key} {v} vs δ = {d}"
        );
    }
    assert_eq!(r["accuracy"]["beyond"], 0);
    assert_eq!(r["precision"], 1.0);
    assert_eq!(r["seed"], 7);
    assert_eq!(r["est_sampled"], true);
    assert_eq!(r["gt_sampled"], false);
    // 1 m² at 2000 points/m².
    let n = r["est_points"].as_u64().unwrap();
    assert!((1999..=2001).contains(&n), "{n}");
    // Every documented key is there.
    for key in [
        "schema",
        "est_points",
        "gt_points",
        "est_sampled",
        "gt_sampled",
        "density_per_m2",
        "seed",
        "metrics_options",
        "accuracy",
        "completeness",
        "precision",
        "recall",
        "fscore",
        "trajectory",
        "initial_gt_from_est",
        "icp",
        "gt_from_est",
    ] {
        assert!(r.get(key).is_some(), "missing key {key}");
    }
    assert_eq!(r["schema"], "pvfusion-eval/1");
    assert!(r["trajectory"].is_null() && r["icp"].is_null());
    for key in [
        "points",
        "used",
        "beyond",
        "fraction_beyond",
        "rmse",
        "mean",
        "median",
        "fraction_below_tau",
    ] {
        assert!(r["completeness"].get(key).is_some(), "missing {key}");
    }
    assert_eq!(r["gt_from_est"]["scale"], 1.0);
    // The error cloud: one coloured point per estimated point, on the plane z = δ, all on
    // the colour ramp (δ < 5 cm) and its `uncertainty` is the distance.
    let c = read_ply(&cloud).unwrap();
    assert_eq!(c.len() as u64, n);
    let colors = c.colors.as_ref().expect("colours");
    assert!(colors.iter().all(|c| *c != [128, 128, 128]));
    assert!(c.positions.iter().all(|p| (p[2] - delta).abs() < 1e-6));
    let u = c.uncertainty.as_ref().expect("distances");
    assert!(u.iter().all(|&x| x >= delta - 1e-6 && x <= delta * 1.02));

    // The same plane as OBJ gives the same numbers.
    let obj = dir.path().join("est.obj");
    pvfusion::io::obj::write_obj_file(&obj, &plane(delta)).unwrap();
    let report2 = dir.path().join("r2.json");
    let o = pvfusion()
        .arg("-q")
        .arg("evaluate")
        .arg(&obj)
        .arg("--gt")
        .arg(&gt)
        .args(["--align", "none", "--density", "2000", "--seed", "7"])
        .arg("--json")
        .arg(&report2)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(o.stdout.is_empty(), "-q prints nothing");
    let r2 = json(&report2);
    assert_eq!(r2["accuracy"], r["accuracy"]);
    assert_eq!(r2["completeness"], r["completeness"]);
}

/// `evaluate` splits the accuracy by the estimate's `uncertainty` property: a PLY mesh whose
/// left half is 1 cm off with uncertainty 1 and right half 5 cm off with uncertainty 10.
#[test]
fn accuracy_is_split_by_the_meshs_uncertainty() {
    let dir = tempfile::tempdir().unwrap();
    let (est, gt) = (dir.path().join("est.ply"), dir.path().join("gt.ply"));
    let (a, b) = (plane(0.01), plane(0.05));
    let w = a.positions.iter().map(|p| p[0]).fold(0.0f32, f32::max);
    let mut m = a.clone();
    m.positions
        .extend(b.positions.iter().map(|p| [p[0] + w, p[1], p[2]]));
    let n = a.positions.len() as u32;
    m.faces
        .extend(b.faces.iter().map(|f| [f[0] + n, f[1] + n, f[2] + n]));
    m.uncertainty = Some(
        (0..m.positions.len())
            .map(|i| if (i as u32) < n { 1.0 } else { 10.0 })
            .collect(),
    );
    write_mesh(&est, &m);
    let mut g = grid_cloud(0.005);
    g.positions.extend(
        grid_cloud(0.005)
            .positions
            .iter()
            .map(|p| [p[0] + w, p[1], p[2]]),
    );
    write_mesh(&gt, &g);
    let report = dir.path().join("r.json");
    let run = |extra: &[&str]| {
        pvfusion()
            .arg("evaluate")
            .arg(&est)
            .arg("--gt")
            .arg(&gt)
            .args(["--align", "none", "--density", "2000"])
            .args(extra)
            .output()
            .unwrap()
    };
    let o = run(&[
        "--uncertainty-bins",
        "2",
        "--json",
        report.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(
        out.contains("accuracy by the estimate's uncertainty (2 bins"),
        "{out}"
    );
    assert!(out.contains("Spearman"), "{out}");
    let r = json(&report);
    let bins = r["accuracy_by_uncertainty"]["bins"].as_array().unwrap();
    assert_eq!(bins.len(), 2);
    let rmse = |i: usize| bins[i]["accuracy"]["rmse"].as_f64().unwrap();
    assert!((rmse(0) - 0.01).abs() < 1e-3 && (rmse(1) - 0.05).abs() < 1e-3);
    assert_eq!(bins[1]["uncertainty"], serde_json::json!([10.0, 10.0]));
    assert!(f(&r, &["accuracy_by_uncertainty", "spearman"]) > 0.8);
    // Off: no section, no field.
    let o = run(&[
        "--uncertainty-bins",
        "0",
        "--json",
        report.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(!stdout(&o).contains("accuracy by the estimate's uncertainty"));
    assert!(json(&report).get("accuracy_by_uncertainty").is_none());
    // Without an uncertainty the table says why there are no bins.
    let plain = dir.path().join("plain.ply");
    m.uncertainty = None;
    write_mesh(&plain, &m);
    let o = pvfusion()
        .arg("evaluate")
        .arg(&plain)
        .arg("--gt")
        .arg(&gt)
        .args(["--align", "none", "--density", "2000"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("uncertainty: not computed (") && stdout(&o).contains("plain.ply"),
        "{}",
        stdout(&o)
    );
    assert!(!stdout(&run(&[])).contains("not computed"));
    let o = run(&["--uncertainty-bins", "5000"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--uncertainty-bins"), "{}", stderr(&o));
}

#[test]
fn drop_and_clamp_differ_beyond_the_cap() {
    // Estimate: a cloud of 4 points, 1 cm, 2 cm, 3 cm above the GT grid and one 1 m away.
    let dir = tempfile::tempdir().unwrap();
    let (est, gt) = (dir.path().join("est.ply"), dir.path().join("gt.ply"));
    write_mesh(
        &est,
        &cloud(&[
            [0.5, 0.5, 0.01],
            [0.5, 0.5, 0.02],
            [0.5, 0.5, 0.03],
            [0.5, 0.5, 1.0],
        ]),
    );
    write_mesh(&gt, &grid_cloud(0.1));
    let run = |cap: &str| {
        let p = dir.path().join(format!("{cap}.json"));
        let o = pvfusion()
            .arg("evaluate")
            .arg(&est)
            .arg("--gt")
            .arg(&gt)
            .args(["--align", "none", "--max-distance", "0.5", "--cap", cap])
            .arg("--json")
            .arg(&p)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        json(&p)
    };
    let (d, c) = (run("drop"), run("clamp"));
    assert_eq!(d["accuracy"]["used"], 3);
    assert_eq!(c["accuracy"]["used"], 4);
    assert_eq!(d["accuracy"]["fraction_beyond"], 0.25);
    assert_eq!(c["accuracy"]["fraction_beyond"], 0.25);
    let dm = f(&d, &["accuracy", "mean"]);
    let cm = f(&c, &["accuracy", "mean"]);
    assert!((dm - 0.02).abs() < 1e-6, "{dm}");
    assert!((cm - (0.01 + 0.02 + 0.03 + 0.5) / 4.0).abs() < 1e-6, "{cm}");
}

/// A EuRoC-style folder (cam0/sensor.yaml + data.csv, 200 Hz ground truth of a body on a
/// helix) and its ground-truth rows (`world_from_body`). No image file is needed.
fn euroc_folder(root: &Path, body_from_cam: Se3) -> Vec<(u64, Se3)> {
    let cam = root.join("mav0/cam0");
    std::fs::create_dir_all(&cam).unwrap();
    let calib = CameraCalib {
        body_from_cam,
        camera: PinholeRadTan::euroc_cam0(),
        rate_hz: Some(20.0),
    };
    std::fs::write(cam.join("sensor.yaml"), sensor_yaml_text(&calib)).unwrap();
    let rows = helix_rows();
    let images: Vec<(u64, String)> = rows
        .iter()
        .step_by(10)
        .map(|(t, _)| (*t, format!("{t}.png")))
        .collect();
    write_cam_csv(&cam.join("data.csv"), &images).unwrap();
    let gt_dir = root.join("mav0/state_groundtruth_estimate0");
    std::fs::create_dir_all(&gt_dir).unwrap();
    write_groundtruth_csv(&gt_dir.join("data.csv"), &rows).unwrap();
    rows
}

/// The ground truth of [`euroc_folder`]: `world_from_body` at 200 Hz on a helix (radius
/// 0.5 m, 0.01 rad and 1 mm up per sample), 300 samples.
fn helix_rows() -> Vec<(u64, Se3)> {
    (0..300u64)
        .map(|i| {
            let a = i as f64 * 0.01;
            (
                1_403_636_579_000_000_000 + i * 5_000_000,
                Se3::new(
                    UnitQuaternion::from_scaled_axis(Vector3::new(0.1 * a, -0.05, a)),
                    Vector3::new(1.0 + 0.5 * a.cos(), 0.7 + 0.5 * a.sin(), 0.5 + 0.1 * a),
                ),
            )
        })
        .collect()
}

/// The estimate's frame: `gt_from_est` with scale 0.25 (the estimate is 4× too large).
fn known_gt_from_est() -> Sim3 {
    Sim3 {
        scale: 0.25,
        rotation: UnitQuaternion::from_scaled_axis(Vector3::new(0.4, -0.3, 1.2)),
        translation: Vector3::new(0.5, -1.0, 2.0),
    }
}

/// cam0's `T_BS` in [`trajectory_scene`]'s dataset.
fn scene_body_from_cam() -> Se3 {
    Se3::new(
        UnitQuaternion::from_scaled_axis(Vector3::new(-0.02, 0.01, 1.57)),
        Vector3::new(-0.02, 0.06, 0.01),
    )
}

/// Keyframes of [`trajectory_scene`] at the given ground-truth rows: stamped 1 ms after them,
/// the true camera poses in the estimate's frame.
fn scene_keyframes(rows: &[(u64, Se3)]) -> Vec<(i64, Se3)> {
    let est_from_gt = known_gt_from_est().inverse();
    rows.iter()
        .map(|(t, wb)| {
            (
                *t as i64 + 1_000_000,
                est_from_gt.transform_pose(&wb.compose(&scene_body_from_cam())),
            )
        })
        .collect()
}

/// Dataset, trajectory (keyframes 1 ms off the GT samples, in the estimate's frame), GT
/// cloud and the same cloud in the estimate's frame.
fn trajectory_scene(dir: &Path) -> (std::path::PathBuf, std::path::PathBuf) {
    let rows = euroc_folder(&dir.join("ds"), scene_body_from_cam());
    let est_from_gt = known_gt_from_est().inverse();
    let kf = scene_keyframes(&rows.iter().step_by(10).copied().collect::<Vec<_>>());
    let traj = dir.join("trajectory.txt");
    pvfusion::io::trajectory::write_tum_ns_file(&traj, &kf).unwrap();
    let gt_pts = box_cloud();
    write_mesh(&dir.join("gt.ply"), &cloud(&gt_pts));
    let est_pts: Vec<[f64; 3]> = gt_pts
        .iter()
        .map(|p| {
            let q = est_from_gt.transform_point(&Vector3::new(p[0], p[1], p[2]));
            [q[0], q[1], q[2]]
        })
        .collect();
    let est = dir.join("est.ply");
    write_mesh(&est, &cloud(&est_pts));
    (est, traj)
}

#[test]
fn trajectory_alignment_recovers_scale_and_scores_zero() {
    let dir = tempfile::tempdir().unwrap();
    let (est, traj) = trajectory_scene(dir.path());
    let (report, transform) = (dir.path().join("r.json"), dir.path().join("t.json"));
    let o = pvfusion()
        .arg("evaluate")
        .arg(&est)
        .arg("--gt")
        .arg(dir.path().join("gt.ply"))
        .arg("--trajectory")
        .arg(&traj)
        .arg("--dataset")
        .arg(dir.path().join("ds"))
        .arg("--json")
        .arg(&report)
        .arg("--save-transform")
        .arg(&transform)
        .output()
        .unwrap();
    let out = stdout(&o);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(out.contains("Sim(3) on 30 keyframe positions"), "{out}");
    let r = json(&report);
    assert_eq!(r["trajectory"]["matched"], 30);
    assert!(f(&r, &["trajectory", "rmse_after"]) < 1e-6);
    let known = known_gt_from_est();
    assert!((f(&r, &["gt_from_est", "scale"]) - known.scale).abs() < 1e-6);
    assert_eq!(r["gt_from_est"], r["trajectory"]["gt_from_est"]);
    // The cloud is the GT cloud in the estimate's frame: both ways ≈ 0 (f32 rounding).
    for dir_key in ["accuracy", "completeness"] {
        let v = f(&r, &[dir_key, "rmse"]);
        assert!(v < 1e-5, "{dir_key} rmse {v}");
        assert_eq!(r[dir_key]["beyond"], 0);
    }
    assert_eq!(r["fscore"], 1.0);
    // The saved transform is the reported one, and maps estimate points onto the GT.
    let t = json(&transform);
    assert_eq!(t["schema"], "pvfusion-transform/1");
    assert_eq!(t["scale"], r["gt_from_est"]["scale"]);
    assert_eq!(t["matrix"], r["gt_from_est"]["matrix"]);
    assert_eq!(t["rotation_xyzw"].as_array().unwrap().len(), 4);
    let m = known.to_matrix();
    for i in 0..4 {
        for j in 0..4 {
            let got = t["matrix"][i][j].as_f64().unwrap();
            assert!((got - m[(i, j)]).abs() < 1e-6, "matrix[{i}][{j}] {got}");
        }
    }

    // Without --align: an error telling what to give.
    let o = pvfusion()
        .arg("evaluate")
        .arg(&est)
        .arg("--gt")
        .arg(dir.path().join("gt.ply"))
        .output()
        .unwrap();
    let e = one_line_error(&o);
    assert!(
        e.contains("--trajectory") && e.contains("--align none"),
        "{e}"
    );
}

#[test]
fn icp_refines_a_small_offset() {
    // GT box cloud; estimate: the same cloud moved by 3 cm and 2°, ICP brings it back.
    let dir = tempfile::tempdir().unwrap();
    let pts = box_cloud();
    let gt = dir.path().join("gt.ply");
    write_mesh(&gt, &cloud(&pts));
    let off = Se3::new(
        UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.01, 2f64.to_radians())),
        Vector3::new(0.03, -0.01, 0.02),
    );
    let moved: Vec<[f64; 3]> = pts
        .iter()
        .map(|p| {
            let q = off.transform_point(&Vector3::new(p[0], p[1], p[2]));
            [q[0], q[1], q[2]]
        })
        .collect();
    let est = dir.path().join("est.ply");
    write_mesh(&est, &cloud(&moved));
    let report = dir.path().join("r.json");
    let o = pvfusion()
        .arg("evaluate")
        .arg(&est)
        .arg("--gt")
        .arg(&gt)
        .args(["--align", "none", "--icp", "--icp-max-distance", "0.1"])
        .args(["--icp-iterations", "60"])
        .arg("--json")
        .arg(&report)
        .output()
        .unwrap();
    let out = stdout(&o);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(out.contains("ICP:") && out.contains("converged"), "{out}");
    let r = json(&report);
    assert_eq!(r["icp"]["converged"], true);
    assert_eq!(r["icp"]["options"]["max_iterations"], 60);
    assert!(r["icp"]["iterations"].as_u64().unwrap() >= 1);
    assert!(f(&r, &["accuracy", "rmse"]) < 1e-4, "{r}");
}

/// Asserts exit 2 with exactly one `error:` line and no panic; returns the line.
fn one_line_error(o: &std::process::Output) -> String {
    let e = stderr(o);
    assert_eq!(o.status.code(), Some(2), "stderr: {e}");
    assert!(!e.contains("panicked"), "{e}");
    let lines: Vec<&str> = e.lines().collect();
    assert_eq!(lines.len(), 1, "not one line: {e}");
    assert!(lines[0].starts_with("error: "), "{e}");
    lines[0].to_string()
}

#[test]
fn bad_inputs_exit_2_with_one_line_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (est, traj) = trajectory_scene(dir.path());
    let gt = dir.path().join("gt.ply");
    let report = dir.path().join("r.json");
    let cloud_out = dir.path().join("err.ply");
    let run = |args: &[&std::ffi::OsStr]| {
        let o = pvfusion()
            .arg("evaluate")
            .args(args)
            .arg("--json")
            .arg(&report)
            .arg("--error-cloud")
            .arg(&cloud_out)
            .output()
            .unwrap();
        let line = one_line_error(&o);
        assert!(!report.exists() && !cloud_out.exists(), "output written");
        line
    };
    let os = |p: &Path| p.as_os_str().to_owned();
    let s = |x: &str| std::ffi::OsString::from(x);

    // Missing ground truth.
    let missing = dir.path().join("missing_gt.ply");
    let e = run(&[
        &os(&est),
        &s("--gt"),
        &os(&missing),
        &s("--align"),
        &s("none"),
    ]);
    assert!(e.contains("missing_gt.ply"), "{e}");

    // Garbage PLY estimate.
    let garbage = dir.path().join("garbage.ply");
    std::fs::write(
        &garbage,
        b"ply\nformat ascii 1.0\nelement vertex lots\nend_header\n",
    )
    .unwrap();
    let e = run(&[
        &os(&garbage),
        &s("--gt"),
        &os(&gt),
        &s("--align"),
        &s("none"),
    ]);
    assert!(e.contains("garbage.ply") && e.contains("line 3"), "{e}");

    // A trajectory whose stamps match no ground-truth sample (1 s after its end).
    let late = dir.path().join("late.txt");
    let kf = pvfusion::io::trajectory::read_tum(&traj).unwrap();
    let shifted: Vec<(i64, Se3)> = kf.iter().map(|(t, p)| (t + 10_000_000_000, *p)).collect();
    pvfusion::io::trajectory::write_tum_ns_file(&late, &shifted).unwrap();
    let ds = dir.path().join("ds");
    let e = run(&[
        &os(&est),
        &s("--gt"),
        &os(&gt),
        &s("--trajectory"),
        &os(&late),
        &s("--dataset"),
        &os(&ds),
    ]);
    assert!(
        e.contains("late.txt") && e.contains("timestamps") && e.contains("0 of 30"),
        "{e}"
    );

    // --align trajectory without --dataset.
    let e = run(&[
        &os(&est),
        &s("--gt"),
        &os(&gt),
        &s("--align"),
        &s("trajectory"),
        &s("--trajectory"),
        &os(&traj),
    ]);
    assert!(e.contains("--dataset"), "{e}");

    // A dataset without ground truth.
    let nogt = dir.path().join("nogt");
    euroc_folder(&nogt, Se3::identity());
    std::fs::remove_file(nogt.join("mav0/state_groundtruth_estimate0/data.csv")).unwrap();
    let e = run(&[
        &os(&est),
        &s("--gt"),
        &os(&gt),
        &s("--trajectory"),
        &os(&traj),
        &s("--dataset"),
        &os(&nogt),
    ]);
    assert!(e.contains("state_groundtruth_estimate0"), "{e}");

    // Garbage trajectory line.
    let bad_traj = dir.path().join("bad_traj.txt");
    std::fs::write(&bad_traj, "1.0 0 0 0 0 0 0\n").unwrap();
    let e = run(&[
        &os(&est),
        &s("--gt"),
        &os(&gt),
        &s("--trajectory"),
        &os(&bad_traj),
        &s("--dataset"),
        &os(&ds),
    ]);
    assert!(e.contains("bad_traj.txt") && e.contains("line 1"), "{e}");

    // Bad option values.
    let e = run(&[
        &os(&est),
        &s("--gt"),
        &os(&gt),
        &s("--align"),
        &s("none"),
        &s("--tau"),
        &s("0"),
    ]);
    assert!(e.contains("--tau"), "{e}");

    // An output folder that does not exist: refused up front.
    let o = pvfusion()
        .arg("evaluate")
        .arg(&est)
        .arg("--gt")
        .arg(&gt)
        .args(["--align", "none"])
        .arg("--json")
        .arg(dir.path().join("no/such/dir/r.json"))
        .output()
        .unwrap();
    let e = one_line_error(&o);
    assert!(e.contains("--json") && e.contains("no/such/dir"), "{e}");
}

/// A volume (voxel 5 cm, 4 × 4 × 2 blocks) holding the plane `z = 0.4` over
/// `[0, 1.55]²`: voxels with `x < 0.8` have `W = 100` (1/W = 0.01) and an SDF std of
/// 0.1 voxel, the others `W = 2` (1/W = 0.5) and 2 voxels.
fn half_certain_volume(path: &Path) {
    use pvfusion::tsdf::{Block, Volume, VolumeParams};
    let s = 0.05f64;
    let mut v = Volume::new(VolumeParams::new(s, 0.2)).unwrap();
    for bx in 0..4 {
        for by in 0..4 {
            for bz in 0..2 {
                let i = v.insert_block([bx, by, bz]);
                let blk = v.block_mut(i).unwrap();
                for lz in 0..8 {
                    for ly in 0..8 {
                        for lx in 0..8 {
                            let g = [bx * 8 + lx as i32, by * 8 + ly as i32, bz * 8 + lz as i32];
                            let (x, z) = (g[0] as f64 * s, g[2] as f64 * s);
                            let k = Block::index(lx, ly, lz);
                            let (w, std_vox) = if x < 0.8 { (100.0, 0.1) } else { (2.0, 2.0) };
                            blk.sdf[k] = (z - 0.4).clamp(-0.2, 0.2) as f32;
                            blk.weight[k] = w as f32;
                            // std = √Q / W / s  ⇒  Q = (std · W · s)².
                            blk.q[k] = ((std_vox * w * s) * (std_vox * w * s)) as f32;
                        }
                    }
                }
            }
        }
    }
    v.write_safetensors(path).unwrap();
}

#[test]
fn sweep_remeshes_evaluates_and_plots() {
    let dir = tempfile::tempdir().unwrap();
    let vol = dir.path().join("volume.safetensors");
    half_certain_volume(&vol);
    let gt = dir.path().join("gt.ply");
    let mut g = grid_cloud(0.025);
    for p in g.positions.iter_mut() {
        p[0] *= 1.55;
        p[1] *= 1.55;
        p[2] = 0.4;
    }
    write_mesh(&gt, &g);
    let baseline = dir.path().join("baseline.ply");
    let mut b = plane(0.41);
    for p in b.positions.iter_mut() {
        p[0] *= 1.55;
        p[1] *= 1.55;
    }
    write_mesh(&baseline, &b);
    let out = dir.path().join("sweep");
    let run = |kind: &str, bounds: &str| {
        let o = pvfusion()
            .arg("evaluate")
            .arg("--sweep")
            .arg(&vol)
            .arg("--gt")
            .arg(&gt)
            .args(["--bounds", bounds, "--bound-kind", kind])
            .args(["--align", "none", "--density", "2000"])
            .arg("--baseline")
            .arg(&baseline)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        (stdout(&o), json(&out.join("sweep.json")))
    };
    let (text, r) = run("uncertainty", "inf,0.1,0.001");
    assert!(text.contains("baseline"), "{text}");
    assert_eq!(r["schema"], "pvfusion-sweep/1");
    assert_eq!(r["bound_kind"], "uncertainty");
    let rows = r["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 3);
    assert_eq!(rows[0]["bound"], "inf");
    let (full, half) = (&rows[0]["report"], &rows[1]["report"]);
    // The whole plane at inf, the certain half (x ≤ 0.75 of 1.55) at 0.1, nothing at 0.001.
    assert!(f(full, &["accuracy", "rmse"]) < 0.02);
    assert!(f(full, &["recall"]) > 0.95, "{full}");
    // A sweep row whose mesh is the certain half of the plane (by its sample count).
    let assert_certain_half = |row: &serde_json::Value| {
        let ratio = f(row, &["est_points"]) / f(full, &["est_points"]);
        assert!((ratio - 0.75 / 1.55).abs() < 0.03, "{ratio}");
    };
    assert_certain_half(half);
    assert!((f(half, &["recall"]) - 0.5).abs() < 0.05, "{half}");
    assert!(rows[2]["report"].is_null());
    assert_eq!(rows[2]["mesh_faces"], 0);
    // Baseline marker: the plane 1 cm above the GT.
    let m = &r["markers"][0];
    assert_eq!(m["label"], "baseline");
    let acc = f(&m["report"], &["accuracy", "rmse"]);
    assert!((0.0099..0.02).contains(&acc), "{acc}");
    let csv = std::fs::read_to_string(out.join("sweep.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(
        lines[0],
        "bound,acc_rmse,comp_rmse,fscore,points,acc_beyond,comp_beyond"
    );
    assert_eq!(lines.len(), 4);
    assert!(lines[1].starts_with("inf,"));
    assert_eq!(lines[3], "0.001,nan,nan,0,0,nan,nan");
    for svg in ["sweep_vs_bound.svg", "sweep_tradeoff.svg"] {
        let t = std::fs::read_to_string(out.join(svg)).unwrap();
        assert!(t.starts_with("<svg") || t.starts_with("<?xml"), "{svg}");
        assert!(t.contains("baseline"), "{svg} has no marker");
    }
    // The scale-free bound: std ≤ 1 voxel keeps the same half.
    let (_, r) = run("std", "1");
    assert_certain_half(&r["rows"][0]["report"]);
    assert_eq!(r["bound_kind"], "std");
    // Relative: the reference std is the median over the surface voxels, 2 voxels (half
    // are at 0.1, half at 2; the upper median); 0.5 × 2 = 1 voxel keeps the same half.
    let (_, r) = run("std-rel", "0.5,inf");
    assert_eq!(r["bound_kind"], "std-rel");
    assert_certain_half(&r["rows"][0]["report"]);
    assert_eq!(
        r["rows"][1]["report"]["est_points"], full["est_points"],
        "inf keeps everything"
    );

    // The default rule's quantity: the reference is the median over the surface voxels of
    // Q/W (one observation's 1/w), 0.02 (upper median; the certain half has 0.0025). The
    // certain half has 1/W = 0.01 = 0.5 × 0.02, the other 1/W = 0.5 = 25 × 0.02 (0.6 and 10
    // sit between, clear of the f32 rounding of 0.02).
    let (_, r) = run("uncertainty-rel", "0.6,10,inf");
    assert_eq!(r["bound_kind"], "uncertainty-rel");
    assert_certain_half(&r["rows"][0]["report"]);
    assert_eq!(
        r["rows"][1]["report"]["est_points"], r["rows"][0]["report"]["est_points"],
        "10 × 0.02 = 0.2 < 0.5 adds nothing"
    );
    assert_eq!(
        r["rows"][2]["report"]["est_points"], full["est_points"],
        "inf keeps everything"
    );

    // Bad bounds and a bad volume: one line, exit 2.
    let o = pvfusion()
        .arg("evaluate")
        .arg("--sweep")
        .arg(&vol)
        .arg("--gt")
        .arg(&gt)
        .args(["--bounds", "inf,-1", "--align", "none"])
        .arg("--out")
        .arg(dir.path().join("o2"))
        .output()
        .unwrap();
    let e = one_line_error(&o);
    assert!(e.contains("--bounds") && e.contains("-1"), "{e}");
    let garbage = dir.path().join("garbage.safetensors");
    std::fs::write(&garbage, b"not a volume").unwrap();
    let o = pvfusion()
        .arg("evaluate")
        .arg("--sweep")
        .arg(&garbage)
        .arg("--gt")
        .arg(&gt)
        .args(["--bounds", "inf", "--align", "none"])
        .arg("--out")
        .arg(dir.path().join("o3"))
        .output()
        .unwrap();
    let e = one_line_error(&o);
    assert!(e.contains("garbage.safetensors"), "{e}");
    assert!(!dir.path().join("o3").exists());
    // The default rule's quantity needs the observation count, which an inv-var volume
    // does not keep: refused, naming the volume.
    let inv_var = dir.path().join("inv_var.safetensors");
    let mut params = pvfusion::tsdf::VolumeParams::new(0.05, 0.2);
    params.weighting = pvfusion::tsdf::Weighting::InvVar;
    pvfusion::tsdf::Volume::new(params)
        .unwrap()
        .write_safetensors(&inv_var)
        .unwrap();
    let o = pvfusion()
        .arg("evaluate")
        .arg("--sweep")
        .arg(&inv_var)
        .arg("--gt")
        .arg(&gt)
        .args([
            "--bounds",
            "0.5",
            "--bound-kind",
            "uncertainty-rel",
            "--align",
            "none",
        ])
        .arg("--out")
        .arg(dir.path().join("o4"))
        .output()
        .unwrap();
    let e = one_line_error(&o);
    assert!(
        e.contains("inv_var.safetensors") && e.contains("inv-var"),
        "{e}"
    );
    assert!(!dir.path().join("o4").exists());
}

#[test]
fn observed_only_prunes_the_ground_truth_to_what_the_keyframes_saw() {
    // The synthetic sequence's exact observed cloud, scored against its whole cloud with the
    // true trajectory: with --observed-only almost every pruned ground-truth point has an
    // estimate point on it (the z-buffer agrees with the exact visibility); without, most of
    // the room is missing.
    let dir = tempfile::tempdir().unwrap();
    let seq = crate::util::synth_tiny(dir.path());
    let run = |observed: bool| {
        let report = dir.path().join(format!("r{observed}.json"));
        let mut c = pvfusion();
        c.arg("evaluate")
            .arg(seq.join("truth/observed.ply"))
            .arg("--gt")
            .arg(seq.join("mav0/pointcloud0/data.ply"))
            .arg("--trajectory")
            .arg(seq.join("truth/trajectory_world.txt"))
            .arg("--dataset")
            .arg(&seq)
            .arg("--json")
            .arg(&report);
        if observed {
            c.arg("--observed-only");
        }
        let o = c.output().unwrap();
        assert!(o.status.success(), "{}", stderr(&o));
        assert_eq!(
            stdout(&o).contains("pruned to the observed region"),
            observed
        );
        json(&report)
    };
    let (pruned, whole) = (run(true), run(false));
    let recall = |r: &serde_json::Value| r["recall"].as_f64().unwrap();
    let gt_points = |r: &serde_json::Value| r["completeness"]["points"].as_u64().unwrap();
    let est_points = pruned["accuracy"]["points"].as_u64().unwrap();
    assert!(recall(&pruned) > 0.99, "{pruned}");
    assert!(recall(&whole) < 0.3, "{whole}");
    assert_eq!(pruned["gt_pruned_to_observed"], true);
    assert_eq!(whole["gt_pruned_to_observed"], false);
    // The z-buffer keeps about the exact number of points (measured 141 151 vs 142 824).
    let n = gt_points(&pruned) as f64;
    assert!(
        (n / est_points as f64 - 1.0).abs() < 0.03,
        "{n} vs {est_points}"
    );
    assert!(gt_points(&whole) > 5 * gt_points(&pruned));
    // Without a trajectory there are no keyframes to see with.
    let o = pvfusion()
        .arg("evaluate")
        .arg(seq.join("truth/observed.ply"))
        .arg("--gt")
        .arg(seq.join("mav0/pointcloud0/data.ply"))
        .arg("--observed-only")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
}

/// `pvfusion evaluate ARGS` under `ulimit -v` (3 GB), so that a regression that reads
/// `/dev/zero` whole fails with an allocation error instead of exhausting the machine; killed
/// after `secs` seconds.
fn evaluate_limited(args: &[&std::ffi::OsStr], secs: u64) -> std::process::Output {
    let bin = assert_cmd::cargo::cargo_bin("pvfusion");
    let mut c = std::process::Command::new("sh");
    c.arg("-c")
        .arg("ulimit -v 3000000; exec timeout \"$0\" \"$@\"")
        .arg(secs.to_string())
        .arg(bin)
        .arg("evaluate")
        .args(args);
    c.env_remove("RUST_LOG");
    c.output().unwrap()
}

#[cfg(unix)]
#[test]
fn inputs_that_are_not_regular_files_are_refused_at_once_naming_the_option() {
    // Before: `--gt /dev/zero` was read until the kernel killed the process (18 GB),
    // `/dev/urandom` as the mesh ran past every timeout, a FIFO blocked forever.
    let dir = tempfile::tempdir().unwrap();
    let (est, traj) = trajectory_scene(dir.path());
    let gt = dir.path().join("gt.ply");
    let ds = dir.path().join("ds");
    let report = dir.path().join("r.json");
    let fifo = dir.path().join("fifo.ply");
    assert!(std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    let os = |p: &Path| p.as_os_str().to_owned();
    let s = |x: &str| std::ffi::OsString::from(x);
    let zero = s("/dev/zero");
    let cases: Vec<(Vec<std::ffi::OsString>, String)> = vec![
        (
            vec![os(&est), s("--gt"), zero.clone(), s("--align"), s("none")],
            "/dev/zero: --gt: not a regular file (a character device)".into(),
        ),
        (
            vec![
                s("/dev/urandom"),
                s("--gt"),
                os(&gt),
                s("--align"),
                s("none"),
            ],
            "/dev/urandom: MESH_OR_CLOUD: not a regular file (a character device)".into(),
        ),
        (
            vec![
                os(&est),
                s("--gt"),
                os(&gt),
                s("--trajectory"),
                zero,
                s("--dataset"),
                os(&ds),
            ],
            "/dev/zero: --trajectory: not a regular file (a character device)".into(),
        ),
        (
            vec![os(&est), s("--gt"), os(&fifo), s("--align"), s("none")],
            format!("{}: --gt: not a regular file (a FIFO)", fifo.display()),
        ),
        (
            vec![os(&fifo), s("--gt"), os(&gt), s("--align"), s("none")],
            format!(
                "{}: MESH_OR_CLOUD: not a regular file (a FIFO)",
                fifo.display()
            ),
        ),
        (
            vec![
                os(&est),
                s("--gt"),
                os(&gt),
                s("--trajectory"),
                os(&fifo),
                s("--dataset"),
                os(&ds),
            ],
            format!(
                "{}: --trajectory: not a regular file (a FIFO)",
                fifo.display()
            ),
        ),
        (
            vec![os(&est), s("--gt"), os(&ds), s("--align"), s("none")],
            format!("{}: --gt: is a folder, expected a file", ds.display()),
        ),
    ];
    for (args, want) in cases {
        let mut a: Vec<&std::ffi::OsStr> = args.iter().map(|x| x.as_os_str()).collect();
        let json_opt = s("--json");
        a.push(&json_opt);
        a.push(report.as_os_str());
        let t = std::time::Instant::now();
        let o = evaluate_limited(&a, 20);
        let e = one_line_error(&o);
        assert_eq!(e, format!("error: {want}"), "{args:?}");
        assert!(t.elapsed().as_secs() < 10, "{args:?}: {:?}", t.elapsed());
        assert!(!report.exists());
    }
    // The trajectory file itself (regular) is still read.
    let o = pvfusion()
        .arg("evaluate")
        .arg(&est)
        .arg("--gt")
        .arg(&gt)
        .arg("--trajectory")
        .arg(&traj)
        .arg("--dataset")
        .arg(&ds)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
}

#[test]
fn a_tiny_ply_of_huge_triangles_is_refused_before_sampling() {
    // The review's 202-byte PLY: two triangles of 141 m × 141 m, 1.99·10⁸ samples at the
    // default density, just under the sampler's limit: 10 GB after 20 s, still running
    // after 5 min. Now refused at once by its estimated memory, with a density that fits.
    let dir = tempfile::tempdir().unwrap();
    let est = dir.path().join("big_square.ply");
    let a = 141.0f32;
    write_mesh(
        &est,
        &TriMesh {
            positions: vec![[0.0, 0.0, 0.0], [a, 0.0, 0.0], [a, a, 0.0], [0.0, a, 0.0]],
            faces: vec![[0, 1, 2], [0, 2, 3]],
            ..Default::default()
        },
    );
    assert!(std::fs::metadata(&est).unwrap().len() < 300);
    let gt = dir.path().join("gt.ply");
    write_mesh(&gt, &grid_cloud(0.05));
    let report = dir.path().join("r.json");
    let run = |extra: &[&str]| {
        pvfusion()
            .arg("evaluate")
            .arg(&est)
            .arg("--gt")
            .arg(&gt)
            .args(["--align", "none", "--max-memory", "256M"])
            .args(extra)
            .arg("--json")
            .arg(&report)
            .timeout(std::time::Duration::from_secs(120))
            .output()
            .unwrap()
    };
    let t = std::time::Instant::now();
    let o = run(&[]);
    let e = one_line_error(&o);
    assert!(t.elapsed().as_secs() < 10, "{:?}", t.elapsed());
    assert!(!report.exists());
    let want = format!("error: {}: evaluating needs an estimated ", est.display());
    assert!(e.starts_with(&want), "{e}");
    assert!(
        e.contains("198810001 samples of the estimate")
            && e.contains("budget is 256.0 MiB (--max-memory)")
            && e.contains("lower --density (at most about "),
        "{e}"
    );
    // The density it names fits the budget and runs.
    let d = e
        .split("at most about ")
        .nth(1)
        .and_then(|r| r.split(' ').next())
        .unwrap()
        .to_string();
    let o = run(&["--density", &d]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let r = json(&report);
    assert!(r["est_points"].as_u64().unwrap() > 1_000_000, "{r}");
    // A malformed budget is an option error.
    let o = pvfusion()
        .arg("evaluate")
        .arg(&est)
        .arg("--gt")
        .arg(&gt)
        .args(["--align", "none", "--max-memory", "lots"])
        .output()
        .unwrap();
    let e = one_line_error(&o);
    assert!(e.contains("--max-memory") && e.contains("lots"), "{e}");
}

#[test]
fn few_or_nearly_collinear_keyframes_align_with_a_warning() {
    let dir = tempfile::tempdir().unwrap();
    let (est, traj) = trajectory_scene(dir.path());
    let (gt, ds) = (dir.path().join("gt.ply"), dir.path().join("ds"));
    let report = dir.path().join("r.json");
    let run = |traj: &Path| {
        let o = pvfusion()
            .arg("evaluate")
            .arg(&est)
            .arg("--gt")
            .arg(&gt)
            .arg("--trajectory")
            .arg(traj)
            .arg("--dataset")
            .arg(&ds)
            .arg("--json")
            .arg(&report)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        (stderr(&o), json(&report))
    };
    // 30 keyframes on the helix: no warning.
    let (err, r) = run(&traj);
    assert!(!err.contains("warning"), "{err}");
    assert_eq!(r["warnings"], serde_json::json!([]));
    assert!(f(&r, &["trajectory", "conditioning"]) > 0.05, "{r}");
    // The first 4 keyframes: accepted (the fit is exact here) but flagged.
    let kf = pvfusion::io::trajectory::read_tum(&traj).unwrap();
    let few = dir.path().join("few.txt");
    pvfusion::io::trajectory::write_tum_ns_file(&few, &kf[..4]).unwrap();
    let (err, r) = run(&few);
    assert!(
        err.contains("warning: trajectory alignment: only 4 keyframes"),
        "{err}"
    );
    assert_eq!(r["warnings"].as_array().unwrap().len(), 1, "{r}");
    assert_eq!(r["trajectory"]["matched"], 4);
    // 12 keyframes 5 ms apart: 6 cm of the helix, nearly straight (0.1 mm off the chord).
    let rows = helix_rows();
    let line = dir.path().join("line.txt");
    pvfusion::io::trajectory::write_tum_ns_file(&line, &scene_keyframes(&rows[..12])).unwrap();
    let (err, r) = run(&line);
    assert!(err.contains("nearly collinear"), "{err}");
    assert!(!err.contains("only"), "{err}");
    let c = f(&r, &["trajectory", "conditioning"]);
    assert!(c < 1e-3, "{c}");
    let w = r["warnings"].as_array().unwrap();
    assert_eq!(w.len(), 1, "{r}");
    assert!(w[0]
        .as_str()
        .unwrap()
        .contains("rotation about the trajectory's line"));
    // With -q the warning stays in the report only.
    let o = pvfusion()
        .arg("-q")
        .arg("evaluate")
        .arg(&est)
        .arg("--gt")
        .arg(&gt)
        .arg("--trajectory")
        .arg(&few)
        .arg("--dataset")
        .arg(&ds)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0));
    assert!(stderr(&o).is_empty(), "{}", stderr(&o));
}

#[test]
fn obj_faults_carry_their_line_and_a_ply_named_obj_is_read_as_ply() {
    let dir = tempfile::tempdir().unwrap();
    let gt = dir.path().join("gt.ply");
    write_mesh(&gt, &grid_cloud(0.01));
    let obj = dir.path().join("est.obj");
    let run = |mesh: &Path| {
        pvfusion()
            .arg("evaluate")
            .arg(mesh)
            .arg("--gt")
            .arg(&gt)
            .args(["--align", "none", "--density", "2000"])
            .output()
            .unwrap()
    };
    let quad = "v 0 0 0.02\nv 1 0 0.02\nv 0 1 0.02\nv 1 1 0.02\n";
    for (tail, want) in [
        // Before: dropped, and the 4 vertices scored as a cloud, exit 0.
        (
            "f 1 2 3\nf 1 2\n",
            "line 6: face with 2 vertices; a face needs at least 3",
        ),
        // Before: tobj's "face vertex index out of bounds", no line.
        (
            "f 1 2 5\n",
            "line 5: face vertex index 5 out of range (the file defines 4)",
        ),
        // Before: "face parse error".
        (
            "f 1 2 99999999999999999999\n",
            "line 5: face vertex 3: invalid vertex index",
        ),
        (
            "f 0 1 2\n",
            "line 5: face vertex 1: vertex index 0 (OBJ indices start at 1)",
        ),
    ] {
        std::fs::write(&obj, format!("{quad}{tail}")).unwrap();
        let e = one_line_error(&run(&obj));
        assert!(
            e.starts_with(&format!("error: {}: {want}", obj.display())),
            "{e}"
        );
    }
    // A valid OBJ and the same mesh as PLY, also under the .obj name: the same scores
    // (before, the PLY named .obj gave "estimate has no vertex").
    std::fs::write(&obj, format!("{quad}f 1 2 4 3\n")).unwrap();
    let ply = dir.path().join("est.ply");
    write_mesh(&ply, &plane(0.02));
    let ply_as_obj = dir.path().join("ply_inside.obj");
    std::fs::copy(&ply, &ply_as_obj).unwrap();
    let scores = |mesh: &Path| {
        let o = run(mesh);
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        let t = stdout(&o);
        t.lines()
            .filter(|l| l.starts_with("RMSE") || l.starts_with("precision"))
            .map(String::from)
            .collect::<Vec<_>>()
    };
    let a = scores(&ply);
    assert_eq!(a.len(), 2, "{a:?}");
    assert_eq!(scores(&ply_as_obj), a);
    assert_eq!(scores(&obj), a);
}

#[test]
fn outputs_that_name_an_input_are_refused_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let (est, traj) = trajectory_scene(dir.path());
    let (gt, ds) = (dir.path().join("gt.ply"), dir.path().join("ds"));
    let snapshot = |p: &Path| std::fs::read(p).unwrap();
    let (est0, gt0, traj0) = (snapshot(&est), snapshot(&gt), snapshot(&traj));
    std::fs::create_dir(dir.path().join("sub")).unwrap();
    let run = |output: &str, path: &Path| {
        let o = pvfusion()
            .arg("evaluate")
            .arg(&est)
            .arg("--gt")
            .arg(&gt)
            .arg("--trajectory")
            .arg(&traj)
            .arg("--dataset")
            .arg(&ds)
            .arg(output)
            .arg(path)
            .output()
            .unwrap();
        one_line_error(&o)
    };
    // Before: `--error-cloud` onto the mesh silently replaced it.
    let e = run("--error-cloud", &est);
    assert!(
        e.contains("--error-cloud: is the input given to MESH_OR_CLOUD"),
        "{e}"
    );
    let e = run("--json", &dir.path().join("sub/../gt.ply"));
    assert!(e.contains("--json: is the input given to --gt"), "{e}");
    #[cfg(unix)]
    {
        let link = dir.path().join("t.json");
        std::os::unix::fs::symlink(&traj, &link).unwrap();
        let e = run("--save-transform", &link);
        assert!(
            e.contains("--save-transform: is the input given to --trajectory"),
            "{e}"
        );
    }
    assert_eq!(
        (snapshot(&est), snapshot(&gt), snapshot(&traj)),
        (est0, gt0, traj0)
    );
    // Before: the files --dataset reads were replaced with the JSON (exit 0), and so was the
    // dataset's default export.
    let cam_csv = ds.join("mav0/cam0/data.csv");
    let gt_csv = ds.join("mav0/state_groundtruth_estimate0/data.csv");
    let export = ds.join("frontend.safetensors");
    std::fs::write(&export, b"not read here").unwrap();
    let (cam0, gtc0) = (snapshot(&cam_csv), snapshot(&gt_csv));
    let e = run("--json", &cam_csv);
    assert!(
        e.contains("--json: is inside the recordings of the dataset given to --dataset"),
        "{e}"
    );
    let e = run("--save-transform", &gt_csv);
    assert!(
        e.contains("--save-transform: is inside the recordings of the dataset"),
        "{e}"
    );
    let e = run("--error-cloud", &ds.join("mav0/new.ply"));
    assert!(e.contains("is inside the recordings of the dataset"), "{e}");
    let e = run("--json", &export);
    assert!(
        e.contains("--json: is the front-end export of the dataset given to --dataset"),
        "{e}"
    );
    assert_eq!(
        (snapshot(&cam_csv), snapshot(&gt_csv), snapshot(&export)),
        (cam0, gtc0, b"not read here".to_vec())
    );
    // Beside the recordings is fine.
    let o = pvfusion()
        .args(["-q", "evaluate"])
        .arg(&est)
        .arg("--gt")
        .arg(&gt)
        .arg("--trajectory")
        .arg(&traj)
        .arg("--dataset")
        .arg(&ds)
        .arg("--json")
        .arg(ds.join("eval.json"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    // The sweep's files in --out: a baseline mesh kept there as sweep.json.
    let vol = dir.path().join("volume.safetensors");
    half_certain_volume(&vol);
    let out = dir.path().join("sweep");
    std::fs::create_dir(&out).unwrap();
    let kept = out.join("sweep.json");
    write_mesh(&kept, &plane(0.4));
    let before = snapshot(&kept);
    let o = pvfusion()
        .arg("evaluate")
        .arg("--sweep")
        .arg(&vol)
        .arg("--gt")
        .arg(&gt)
        .args(["--bounds", "inf", "--align", "none"])
        .arg("--baseline")
        .arg(&kept)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let e = one_line_error(&o);
    assert!(e.contains("--out: is the input given to --baseline"), "{e}");
    assert_eq!(snapshot(&kept), before);
    assert_eq!(std::fs::read_dir(&out).unwrap().count(), 1);
}

#[test]
fn a_sweep_is_refused_over_the_memory_budget() {
    let dir = tempfile::tempdir().unwrap();
    let vol = dir.path().join("volume.safetensors");
    half_certain_volume(&vol);
    let gt = dir.path().join("gt.ply");
    write_mesh(&gt, &plane(0.4));
    let out = dir.path().join("sweep");
    let o = pvfusion()
        .arg("evaluate")
        .arg("--sweep")
        .arg(&vol)
        .arg("--gt")
        .arg(&gt)
        .args([
            "--bounds",
            "inf,0.1",
            "--align",
            "none",
            "--max-memory",
            "1M",
        ])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let e = one_line_error(&o);
    assert!(
        e.starts_with(&format!("error: {}: evaluating needs", gt.display()))
            && e.contains("samples of the ground truth")
            && e.contains("1.0 MiB (--max-memory)"),
        "{e}"
    );
    assert!(!out.exists());
}
