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
//! ```
//! Every file is written atomically.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::geom::camera::PinholeRadTan;
use crate::geom::Se3;
use crate::io::atomic::{write_atomic, write_bytes_atomic};
use crate::io::frontend::{FrontendExport, Upmask, UPMASK_CHANNELS};

use super::path::{body_from_cam, CameraPath, EUROC_CAM0_T_BS};
use super::world::Scene;
use super::{render, SynthScene, SynthSummary};

/// Sensor noise σ of the raw images (intensity units).
pub const RAW_NOISE: f64 = 2.0 / 255.0;
/// Ground-truth cloud sampling: one point per 1 cm × 1 cm cell, i.e. 10⁴ points/m².
pub const CLOUD_SPACING: f64 = 0.01;

fn mkdir(p: &Path) -> Result<()> {
    std::fs::create_dir_all(p).map_err(|e| Error::io(p, e))
}

/// Writes everything; returns the summary.
pub fn write_all(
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
    let mut csv = String::from("#timestamp [ns],filename\n");
    for (s, name) in &rows {
        csv.push_str(&format!("{s},{name}\n"));
    }
    write_bytes_atomic(&p, csv.as_bytes())?;
    files.push(p);
    let p = cam_dir.join("sensor.yaml");
    write_bytes_atomic(&p, cam0_sensor_yaml().as_bytes())?;
    files.push(p);
    let p = mav0.join("body.yaml");
    write_bytes_atomic(&p, b"comment: pvfusion synthetic MAV\n")?;
    files.push(p);

    // Ground truth at 200 Hz (body poses).
    progress("write ground truth", 0, 1);
    let path = CameraPath::default();
    let cam_from_body = body_from_cam().inverse();
    let body = |tau: f64| path.world_from_cam(tau).compose(&cam_from_body);
    let mut gt = String::from(GT_HEADER);
    gt.push('\n');
    for (stamp, tau) in st.timeline().gt_stamps() {
        let t = body(tau);
        let dt = 1e-4;
        let vel = (body(tau + dt).translation - body(tau - dt).translation) / (2.0 * dt);
        let q = t.rotation.quaternion();
        let p = t.translation;
        gt.push_str(&format!(
            "{stamp},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},0.0,0.0,0.0,0.0,0.0,0.0\n",
            p.x, p.y, p.z, q.w, q.i, q.j, q.k, vel.x, vel.y, vel.z
        ));
    }
    let p = gt_dir.join("data.csv");
    write_bytes_atomic(&p, gt.as_bytes())?;
    files.push(p);
    let p = gt_dir.join("sensor.yaml");
    write_bytes_atomic(&p, GT_SENSOR_YAML.as_bytes())?;
    files.push(p);
    progress("write ground truth", 1, 1);

    // Ground-truth cloud.
    progress("sample ground-truth cloud", 0, 1);
    let (pts, albedo) = scene.sample_surfaces(CLOUD_SPACING);
    let p = pc_dir.join("data.ply");
    write_cloud_ply(&p, &pts, &albedo)?;
    files.push(p);
    progress("sample ground-truth cloud", 1, 1);

    // The export.
    let frontend_path = out.join("frontend.safetensors");
    write_export_file(&frontend_path, &sc.export, progress)?;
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
    let mut tum =
        String::from("# timestamp[s] tx ty tz qx qy qz qw (world_from_cam, GT world, metres)\n");
    for (k, t) in sc.truth.world_from_cam.iter().enumerate() {
        let v = t.to_txyz_qxyzw();
        let stamp = sc.truth.stamps[k];
        tum.push_str(&format!(
            "{}.{:09} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}\n",
            stamp / 1_000_000_000,
            stamp % 1_000_000_000,
            v[0],
            v[1],
            v[2],
            v[3],
            v[4],
            v[5],
            v[6]
        ));
    }
    write_bytes_atomic(&p, tum.as_bytes())?;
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
        gt_points: pts.len(),
        frontend_path,
        bytes_written: bytes,
    })
}

/// The exact header of EuRoC's `state_groundtruth_estimate0/data.csv`.
pub const GT_HEADER: &str = "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]";

const GT_SENSOR_YAML: &str = "# Sensor extrinsics wrt. the body-frame.\nsensor_type: visual-inertial\ncomment: pvfusion synthetic ground truth (exact body poses of the rendered path)\nT_BS:\n  cols: 4\n  rows: 4\n  data: [1.0, 0.0, 0.0, 0.0,\n         0.0, 1.0, 0.0, 0.0,\n         0.0, 0.0, 1.0, 0.0,\n         0.0, 0.0, 0.0, 1.0]\n";

/// cam0's `sensor.yaml` in EuRoC's own layout (no `%YAML` header).
pub fn cam0_sensor_yaml() -> String {
    let c = PinholeRadTan::euroc_cam0();
    let t = EUROC_CAM0_T_BS;
    let i = c.intrinsics;
    let d = c.distortion;
    format!(
        "# General sensor definitions.\nsensor_type: camera\ncomment: VI-Sensor cam0 (MT9M034)\n\n# Sensor extrinsics wrt. the body-frame.\nT_BS:\n  cols: 4\n  rows: 4\n  data: [{}, {}, {}, {},\n         {}, {}, {}, {},\n         {}, {}, {}, {},\n         {}, {}, {}, {}]\n\n# Camera specific definitions.\nrate_hz: 20\nresolution: [{}, {}]\ncamera_model: pinhole\nintrinsics: [{}, {}, {}, {}] #fu, fv, cu, cv\ndistortion_model: radial-tangential\ndistortion_coefficients: [{}, {}, {}, {}]\n\n",
        t[0], t[1], t[2], t[3], t[4], t[5], t[6], t[7], t[8], t[9], t[10], t[11], f1(t[12]), f1(t[13]), f1(t[14]), f1(t[15]),
        c.resolution[0], c.resolution[1], i.fx, i.fy, i.cx, i.cy, d.k1, d.k2, d.p1, d.p2
    )
}

fn f1(v: f64) -> String {
    format!("{v:.1}")
}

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

/// Writes the cloud as binary little-endian PLY: `x y z` float32 (metres, GT world) and
/// `red green blue` uchar (the albedo as gray).
pub fn write_cloud_ply(path: &Path, pts: &[[f32; 3]], albedo: &[f64]) -> Result<()> {
    write_atomic(path, |w| {
        let io = |e| Error::io(path, e);
        write!(
            w,
            "ply\nformat binary_little_endian 1.0\ncomment pvfusion synthetic ground-truth surfaces, world frame, metres\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
            pts.len()
        )
        .map_err(io)?;
        for (p, a) in pts.iter().zip(albedo) {
            for c in p {
                w.write_all(&c.to_le_bytes()).map_err(io)?;
            }
            let g = (a * 255.0).round().clamp(0.0, 255.0) as u8;
            w.write_all(&[g, g, g]).map_err(io)?;
        }
        Ok(())
    })
}

/// Writes a tensor's bytes to a stream.
pub type TensorBytes<'a> = Box<dyn Fn(&mut dyn Write) -> std::io::Result<()> + 'a>;

/// One tensor of a safetensors file: name, dtype, shape, bytes produced on demand.
pub struct TensorOut<'a> {
    /// Tensor name.
    pub name: String,
    /// safetensors dtype (`F64`, `F32`, `F16`, `I64`, `U8`).
    pub dtype: &'static str,
    /// Shape.
    pub shape: Vec<usize>,
    /// Writes exactly `len` bytes.
    pub write: TensorBytes<'a>,
    /// Byte length.
    pub len: usize,
}

/// Writes a safetensors file (8-byte LE header length, JSON header padded with spaces to
/// 8 bytes, tensor data in the order given).
pub fn write_safetensors(
    path: &Path,
    metadata: &BTreeMap<String, String>,
    tensors: &[TensorOut<'_>],
) -> Result<()> {
    let mut header = serde_json::Map::new();
    header.insert("__metadata__".to_string(), serde_json::json!(metadata));
    let mut off = 0usize;
    for t in tensors {
        header.insert(
            t.name.clone(),
            serde_json::json!({"dtype": t.dtype, "shape": t.shape, "data_offsets": [off, off + t.len]}),
        );
        off += t.len;
    }
    let mut text = serde_json::to_string(&header)
        .map_err(|e| Error::Invalid(format!("{}: {e}", path.display())))?;
    while text.len() % 8 != 0 {
        text.push(' ');
    }
    write_atomic(path, |w| {
        let io = |e| Error::io(path, e);
        w.write_all(&(text.len() as u64).to_le_bytes())
            .map_err(io)?;
        w.write_all(text.as_bytes()).map_err(io)?;
        for t in tensors {
            (t.write)(w).map_err(io)?;
        }
        Ok(())
    })
}

fn f32_bytes(v: &[f32], w: &mut dyn Write) -> std::io::Result<()> {
    let mut buf = Vec::with_capacity(v.len() * 4);
    for x in v {
        buf.extend_from_slice(&x.to_le_bytes());
    }
    w.write_all(&buf)
}

fn f64_bytes(v: &[f64], w: &mut dyn Write) -> std::io::Result<()> {
    let mut buf = Vec::with_capacity(v.len() * 8);
    for x in v {
        buf.extend_from_slice(&x.to_le_bytes());
    }
    w.write_all(&buf)
}

fn tensor_f32<'a>(name: &str, shape: Vec<usize>, v: &'a [f32]) -> TensorOut<'a> {
    TensorOut {
        name: name.to_string(),
        dtype: "F32",
        shape,
        len: v.len() * 4,
        write: Box::new(move |w| f32_bytes(v, w)),
    }
}

fn tensor_f64(name: &str, shape: Vec<usize>, v: Vec<f64>) -> TensorOut<'static> {
    TensorOut {
        name: name.to_string(),
        dtype: "F64",
        shape,
        len: v.len() * 8,
        write: Box::new(move |w| f64_bytes(&v, w)),
    }
}

fn tensor_u8<'a>(name: &str, shape: Vec<usize>, v: &'a [u8]) -> TensorOut<'a> {
    TensorOut {
        name: name.to_string(),
        dtype: "U8",
        shape,
        len: v.len(),
        write: Box::new(move |w| w.write_all(v)),
    }
}

fn tensor_i64(name: &str, shape: Vec<usize>, v: Vec<i64>) -> TensorOut<'static> {
    TensorOut {
        name: name.to_string(),
        dtype: "I64",
        shape,
        len: v.len() * 8,
        write: Box::new(move |w| {
            let mut buf = Vec::with_capacity(v.len() * 8);
            for x in &v {
                buf.extend_from_slice(&x.to_le_bytes());
            }
            w.write_all(&buf)
        }),
    }
}

fn poses_f64(p: &[Se3]) -> Vec<f64> {
    p.iter().flat_map(|t| t.to_txyz_qxyzw()).collect()
}

/// Writes the export (contract v1): poses F64, disps F32, intrinsics F64 [4], image_size,
/// timestamps and ii/jj I64, target F32, weight F32, damping F32, upmask F16 pulled one
/// keyframe at a time from the generator.
pub fn write_export_file(
    path: &Path,
    ex: &FrontendExport,
    progress: &dyn Fn(&str, u64, u64),
) -> Result<()> {
    let (n, e, h, w) = (ex.n, ex.e, ex.h, ex.w);
    let mut t = vec![
        tensor_f64("poses", vec![n, 7], poses_f64(&ex.poses)),
        tensor_f32("disps", vec![n, h, w], &ex.disps),
        tensor_f64("intrinsics", vec![4], ex.intrinsics.to_vec()),
        tensor_i64(
            "image_size",
            vec![2],
            ex.image_size.iter().map(|&v| v as i64).collect(),
        ),
        tensor_i64("timestamps", vec![n], ex.timestamps.clone()),
        tensor_i64("ii", vec![e], ex.ii.iter().map(|&v| v as i64).collect()),
        tensor_i64("jj", vec![e], ex.jj.iter().map(|&v| v as i64).collect()),
        tensor_f32("target", vec![e, h, w, 2], &ex.target),
        tensor_f32("weight", vec![e, h, w, 2], &ex.weight),
    ];
    if let Some(d) = &ex.damping {
        t.push(tensor_f32("damping", vec![n, h, w], d));
    }
    if let Some(m) = &ex.upmask {
        let per = UPMASK_CHANNELS * h * w;
        let m = m.clone();
        t.push(TensorOut {
            name: "upmask".to_string(),
            dtype: "F16",
            shape: vec![n, UPMASK_CHANNELS, h, w],
            len: n * per * 2,
            write: Box::new(move |wr| {
                for k in 0..n {
                    let vals: Vec<f32> = match &m {
                        Upmask::InMemory(v) => v
                            .get(k * per..(k + 1) * per)
                            .map(|s| s.to_vec())
                            .unwrap_or_else(|| vec![0.0; per]),
                        Upmask::Generated(g) => g(k),
                    };
                    let mut buf = Vec::with_capacity(per * 2);
                    for x in vals.iter().take(per) {
                        buf.extend_from_slice(&half::f16::from_f32(*x).to_le_bytes());
                    }
                    buf.resize(per * 2, 0);
                    wr.write_all(&buf)?;
                    progress("write upmask", k as u64 + 1, n as u64);
                }
                Ok(())
            }),
        });
    }
    write_safetensors(path, &ex.metadata, &t)
}

/// Writes `truth/truth.safetensors`.
pub fn write_truth(path: &Path, sc: &SynthScene) -> Result<()> {
    let tr = &sc.truth;
    let ex = &sc.export;
    let (n, e, h, w) = (ex.n, ex.e, ex.h, ex.w);
    let [hh, ww] = ex.image_size;
    let s3 = &tr.world_from_export;
    let q = s3.rotation.quaternion();
    let t = vec![
        tensor_f64(
            "cam_from_export",
            vec![n, 7],
            poses_f64(&tr.cam_from_export),
        ),
        tensor_f64("world_from_cam", vec![n, 7], poses_f64(&tr.world_from_cam)),
        tensor_f64(
            "world_from_export",
            vec![8],
            vec![
                s3.scale,
                q.i,
                q.j,
                q.k,
                q.w,
                s3.translation.x,
                s3.translation.y,
                s3.translation.z,
            ],
        ),
        tensor_f32("inv_depth", vec![n, h, w], &tr.inv_depth),
        tensor_f32("depth_full", vec![n, hh, ww], &tr.depth_full),
        tensor_u8("labels", vec![n, h, w], &tr.labels),
        tensor_f32("texture", vec![n, h, w], &tr.texture),
        tensor_f32("flow_sigma", vec![n, h, w], &tr.flow_sigma),
        tensor_u8("outlier", vec![e, h, w], &tr.outlier),
        tensor_u8("visibility", vec![e, h, w], &tr.visibility),
        tensor_i64(
            "timestamps",
            vec![n],
            tr.stamps.iter().map(|&v| v as i64).collect(),
        ),
    ];
    let mut meta = BTreeMap::new();
    meta.insert("format".to_string(), "pvfusion-synth-truth".to_string());
    meta.insert(
        "world_from_export".to_string(),
        "[scale, qx, qy, qz, qw, tx, ty, tz]: p_world = scale R p_export + t".to_string(),
    );
    write_safetensors(path, &meta, &t)
}
