//! Writing a synthetic sequence to disk (layout in `docs/synthetic.md`):
//!
//! ```text
//! <out>/mav0/cam0/data/<ns>.png            752×480 8-bit gray, keyframes only
//! <out>/mav0/cam0/data.csv, sensor.yaml    EuRoC headers, real cam0 calibration
//! <out>/mav0/state_groundtruth_estimate0/data.csv, sensor.yaml   body poses, 200 Hz, 17 columns
//! <out>/mav0/pointcloud0/data.ply          true surfaces, ~10⁴ points/m², world frame, metres
//! <out>/mav0/body.yaml
//! <out>/frontend.safetensors               the emulated export (contract v1)
//! <out>/truth/truth.safetensors, sim3.json, trajectory_world.txt
//! <out>/truth/observed.ply                 the cloud's points some keyframe saw (observed.rs)
//! ```
//! Every file is written atomically.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::geom::camera::Intrinsics;
use crate::geom::camera::PinholeRadTan;
use crate::geom::Se3;
use crate::io::atomic::{write_atomic, write_bytes_atomic};
use crate::io::euroc::{sensor_yaml_text, write_cam_csv, write_groundtruth_csv, CameraCalib};
use crate::io::frontend::{write_export, WriteOptions};
use crate::io::ply::{write_ply_file, PlyFormat};
use crate::io::safetensors::{Dtype, SafeTensorsWriter, TensorSpec};
use crate::io::trajectory::write_tum_ns_file;
use crate::mesh::TriMesh;

use super::observed::observed_mask;
use super::path::{body_from_cam, CameraPath};
use super::world::Scene;
use super::{render, SynthScene, SynthSummary};

/// Sensor noise σ of the raw images (intensity units).
pub const RAW_NOISE: f64 = 2.0 / 255.0;
/// Ground-truth cloud sampling: one point per 1 cm × 1 cm cell, i.e. 10⁴ points/m².
pub const CLOUD_SPACING: f64 = 0.01;

fn mkdir(p: &Path) -> Result<()> {
    std::fs::create_dir_all(p).map_err(|e| Error::io(p, e))
}

/// What a sequence folder holds that `synth` writes (and replaces whole when it writes the
/// folder again).
const OUTPUTS: [&str; 3] = ["mav0/", "truth/", "frontend.safetensors"];

/// Refuses an output folder that already holds files `synth` did not write: a dataset with a
/// real front-end export must not be overwritten by a synthetic one. A previous synth
/// output (it has `truth/sim3.json`) is replaced; other files beside it are left alone.
pub fn check_out_dir(out: &Path) -> Result<()> {
    if !out.exists() {
        return Ok(());
    }
    if !out.is_dir() {
        return Err(Error::Invalid(format!(
            "{}: exists and is not a folder",
            out.display()
        )));
    }
    if out.join("truth").join("sim3.json").is_file() {
        return Ok(());
    }
    let mut names: Vec<String> = std::fs::read_dir(out)
        .map_err(|e| Error::io(out, e))?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| !crate::io::atomic::is_temp_name(n))
        .collect();
    if names.is_empty() {
        return Ok(());
    }
    names.sort();
    let shown = names.iter().take(4).cloned().collect::<Vec<_>>().join(", ");
    let more = if names.len() > 4 { ", …" } else { "" };
    Err(Error::Invalid(format!(
        "{}: already holds files that synth did not write ({shown}{more}); choose a new or \
         empty folder",
        out.display()
    )))
}

/// Writes everything into `out` (created if missing; refused when it holds files synth did
/// not write, [`check_out_dir`]); returns the summary. The sequence is written into a staging
/// folder and moved into place whole (`mav0/`, `truth/`, `frontend.safetensors`), so a
/// previous synth output is replaced without leaving its images behind, and a failed run
/// leaves the folder as it was.
pub fn write_all(
    sc: &SynthScene,
    out: &Path,
    progress: &dyn Fn(&str, u64, u64),
) -> Result<SynthSummary> {
    check_out_dir(out)?;
    mkdir(out)?;
    let staging = crate::io::atomic::Staging::new(out, "synth")?;
    let mut summary =
        write_into(sc, staging.dir(), progress).map_err(|e| staging.public_error(e))?;
    staging.commit(&OUTPUTS.map(String::from))?;
    summary.frontend_path = out.join("frontend.safetensors");
    Ok(summary)
}

/// [`write_all`] into `out` itself.
fn write_into(
    sc: &SynthScene,
    out: &Path,
    progress: &dyn Fn(&str, u64, u64),
) -> Result<SynthSummary> {
    let st = &sc.settings;
    let mut files: Vec<PathBuf> = Vec::new();
    let mav0 = out.join("mav0");
    let cam_dir = mav0.join("cam0");
    let data_dir = cam_dir.join("data");
    let gt_dir = mav0.join("state_groundtruth_estimate0");
    let pc_dir = mav0.join("pointcloud0");
    let truth_dir = out.join("truth");
    for d in [&data_dir, &gt_dir, &pc_dir, &truth_dir] {
        mkdir(d)?;
    }

    // Raw images.
    let scene = Scene::room();
    let cam = PinholeRadTan::euroc_cam0();
    let ss = st.raw_supersample;
    let rays = render::raw_rays(&cam, ss);
    let n = sc.export.n;
    let mut rows: Vec<(u64, String)> = Vec::with_capacity(n);
    for (k, pose) in sc.truth.world_from_cam.iter().enumerate() {
        let stamp = sc.truth.stamps[k];
        let img = render::render_raw(&scene, &cam, &rays, ss, pose, st.seed, k as u64, RAW_NOISE);
        let name = format!("{stamp}.png");
        let p = data_dir.join(&name);
        write_png(&p, &img, cam.resolution)?;
        files.push(p);
        rows.push((stamp, name));
        progress("render raw images", k as u64 + 1, n as u64);
    }
    let p = cam_dir.join("data.csv");
    write_cam_csv(&p, &rows)?;
    files.push(p);
    let p = cam_dir.join("sensor.yaml");
    let calib = CameraCalib {
        body_from_cam: body_from_cam(),
        camera: cam,
        rate_hz: Some(20.0),
    };
    write_bytes_atomic(&p, sensor_yaml_text(&calib).as_bytes())?;
    files.push(p);
    let p = mav0.join("body.yaml");
    write_bytes_atomic(&p, b"comment: pvfusion synthetic MAV\n")?;
    files.push(p);

    // Ground truth at 200 Hz (body poses).
    progress("write ground truth", 0, 1);
    let path = CameraPath::default();
    let cam_from_body = body_from_cam().inverse();
    let body = |tau: f64| path.world_from_cam(tau).compose(&cam_from_body);
    let gt: Vec<(u64, Se3)> = st
        .timeline()
        .gt_stamps()
        .into_iter()
        .map(|(stamp, tau)| (stamp, body(tau)))
        .collect();
    let p = gt_dir.join("data.csv");
    write_groundtruth_csv(&p, &gt)?;
    files.push(p);
    let p = gt_dir.join("sensor.yaml");
    write_bytes_atomic(&p, GT_SENSOR_YAML.as_bytes())?;
    files.push(p);
    progress("write ground truth", 1, 1);

    // Ground-truth cloud.
    progress("sample ground-truth cloud", 0, 1);
    let (pts, albedo) = scene.sample_surfaces(CLOUD_SPACING);
    let p = pc_dir.join("data.ply");
    let gray: Vec<[u8; 3]> = albedo
        .iter()
        .map(|a| {
            let g = (a * 255.0).round().clamp(0.0, 255.0) as u8;
            [g, g, g]
        })
        .collect();
    let n_points = pts.len();
    let cloud = TriMesh {
        positions: pts,
        colors: Some(gray),
        ..TriMesh::default()
    };
    write_ply_file(&p, &cloud, PlyFormat::BinaryLittleEndian)?;
    files.push(p);
    progress("sample ground-truth cloud", 1, 1);

    // Its observed part (the points some keyframe saw; src/synth/observed.rs).
    progress("prune the cloud to the observed region", 0, 1);
    let [h, w] = sc.export.image_size;
    let k_full = Intrinsics::from_array(sc.export.intrinsics).scaled(8.0);
    let seen = observed_mask(
        &scene,
        &cloud.positions,
        &sc.truth.world_from_cam,
        &k_full,
        [h, w],
    );
    let observed = cloud.select_points(&seen);
    let observed_points = observed.positions.len();
    let p = truth_dir.join("observed.ply");
    write_ply_file(&p, &observed, PlyFormat::BinaryLittleEndian)?;
    files.push(p);
    progress("prune the cloud to the observed region", 1, 1);

    // The export.
    let frontend_path = out.join("frontend.safetensors");
    progress("write frontend.safetensors", 0, 1);
    write_export(&frontend_path, &sc.export, &WriteOptions::default())?;
    progress("write frontend.safetensors", 1, 1);
    files.push(frontend_path.clone());

    // Truth.
    let p = truth_dir.join("truth.safetensors");
    write_truth(&p, sc)?;
    files.push(p);
    let p = truth_dir.join("sim3.json");
    let s3 = &sc.truth.world_from_export;
    let q = s3.rotation.quaternion();
    let json = serde_json::json!({
        "world_from_export": {
            "scale": s3.scale,
            "rotation_xyzw": [q.i, q.j, q.k, q.w],
            "translation": [s3.translation.x, s3.translation.y, s3.translation.z],
        },
        "export_units_per_metre": sc.truth.scale,
        "note": "p_world = scale * R * p_export + translation; the world is the ground-truth (EuRoC) frame in metres",
    });
    let text = serde_json::to_string_pretty(&json)
        .map_err(|e| Error::Invalid(format!("{}: {e}", p.display())))?;
    write_bytes_atomic(&p, text.as_bytes())?;
    files.push(p);
    let p = truth_dir.join("trajectory_world.txt");
    let traj: Vec<(i64, Se3)> = sc
        .truth
        .stamps
        .iter()
        .zip(&sc.truth.world_from_cam)
        .map(|(&t, pose)| (t as i64, *pose))
        .collect();
    write_tum_ns_file(&p, &traj)?;
    files.push(p);

    let mut bytes = 0u64;
    for f in &files {
        bytes += std::fs::metadata(f).map_err(|e| Error::io(f, e))?.len();
    }
    Ok(SynthSummary {
        keyframes: n,
        edges: sc.export.e,
        coarse: [sc.export.h, sc.export.w],
        image_size: sc.export.image_size,
        gt_points: n_points,
        observed_points,
        frontend_path,
        bytes_written: bytes,
    })
}

const GT_SENSOR_YAML: &str = "# Sensor extrinsics wrt. the body-frame.\nsensor_type: visual-inertial\ncomment: pvfusion synthetic ground truth (exact body poses of the rendered path)\nT_BS:\n  cols: 4\n  rows: 4\n  data: [1.0, 0.0, 0.0, 0.0,\n         0.0, 1.0, 0.0, 0.0,\n         0.0, 0.0, 1.0, 0.0,\n         0.0, 0.0, 0.0, 1.0]\n";

/// Writes an 8-bit grayscale PNG.
pub fn write_png(path: &Path, img: &[u8], wh: [usize; 2]) -> Result<()> {
    use image::ImageEncoder;
    write_atomic(path, |w| {
        image::codecs::png::PngEncoder::new(w)
            .write_image(
                img,
                wh[0] as u32,
                wh[1] as u32,
                image::ExtendedColorType::L8,
            )
            .map_err(|e| Error::Invalid(format!("{}: PNG encoding failed: {e}", path.display())))
    })
}

/// Writes `truth/truth.safetensors` (F64 poses `[tx, ty, tz, qx, qy, qz, qw]`, F32 depths,
/// U8 labels and masks, I64 stamps; tensor meanings in `docs/synthetic.md`).
pub fn write_truth(path: &Path, sc: &SynthScene) -> Result<()> {
    let tr = &sc.truth;
    let ex = &sc.export;
    let (n, e, h, w) = (ex.n, ex.e, ex.h, ex.w);
    let [hh, ww] = ex.image_size;
    let s3 = &tr.world_from_export;
    let q = s3.rotation.quaternion();
    let poses = |p: &[Se3]| -> Vec<f64> { p.iter().flat_map(|t| t.to_txyz_qxyzw()).collect() };
    enum Data<'a> {
        F64(Vec<f64>),
        F32(&'a [f32]),
        U8(&'a [u8]),
        I64(Vec<i64>),
    }
    let tensors: Vec<(&str, Vec<usize>, Data<'_>)> = vec![
        (
            "cam_from_export",
            vec![n, 7],
            Data::F64(poses(&tr.cam_from_export)),
        ),
        (
            "world_from_cam",
            vec![n, 7],
            Data::F64(poses(&tr.world_from_cam)),
        ),
        (
            "world_from_export",
            vec![8],
            Data::F64(vec![
                s3.scale,
                q.i,
                q.j,
                q.k,
                q.w,
                s3.translation.x,
                s3.translation.y,
                s3.translation.z,
            ]),
        ),
        ("inv_depth", vec![n, h, w], Data::F32(&tr.inv_depth)),
        ("depth_full", vec![n, hh, ww], Data::F32(&tr.depth_full)),
        ("labels", vec![n, h, w], Data::U8(&tr.labels)),
        ("texture", vec![n, h, w], Data::F32(&tr.texture)),
        ("flow_sigma", vec![n, h, w], Data::F32(&tr.flow_sigma)),
        ("outlier", vec![e, h, w], Data::U8(&tr.outlier)),
        ("visibility", vec![e, h, w], Data::U8(&tr.visibility)),
        (
            "timestamps",
            vec![n],
            Data::I64(tr.stamps.iter().map(|&v| v as i64).collect()),
        ),
    ];
    let specs = tensors
        .iter()
        .map(|(name, shape, d)| {
            let dtype = match d {
                Data::F64(_) => Dtype::F64,
                Data::F32(_) => Dtype::F32,
                Data::U8(_) => Dtype::U8,
                Data::I64(_) => Dtype::I64,
            };
            TensorSpec::new(*name, dtype, shape)
        })
        .collect();
    let mut meta = BTreeMap::new();
    meta.insert("format".to_string(), "pvfusion-synth-truth".to_string());
    meta.insert(
        "world_from_export".to_string(),
        "[scale, qx, qy, qz, qw, tx, ty, tz]: p_world = scale R p_export + t".to_string(),
    );
    SafeTensorsWriter::new(meta, specs).write::<Error, _>(path, |i, sink| {
        match &tensors[i].2 {
            Data::F64(v) => sink.write_f64s(v)?,
            Data::F32(v) => sink.write_f32s(v)?,
            Data::U8(v) => sink.write_raw(v)?,
            Data::I64(v) => sink.write_i64s(v)?,
        }
        Ok(())
    })
}
