//! EuRoC MAV dataset reader ("ASL folder" layout) and the writers used by `synth`.
//!
//! Layout read (see `shared/research/euroc_format.md`):
//! ```text
//! <seq>/mav0/cam0/data.csv                       #timestamp [ns],filename   (CRLF or LF)
//! <seq>/mav0/cam0/data/<ts>.png                  8-bit gray PNG
//! <seq>/mav0/cam0/sensor.yaml                    T_BS (body_from_cam), pinhole radtan
//! <seq>/mav0/state_groundtruth_estimate0/data.csv  optional; world_from_body at 200 Hz
//! <seq>/mav0/pointcloud0/data.ply                optional (Vicon rooms)
//! ```
//!
//! Frames: W is the Leica/Vicon world of the ground truth, B the body (= IMU) frame, C the
//! cam0 frame (x right, y down, z forward). `T_BS` of `cam0/sensor.yaml` is `body_from_cam`
//! (`p_B = T_BS p_C`); the ground truth rows give `world_from_body` with position
//! `p_RS_R` in metres and the Hamilton quaternion `q_RS` stored **w first**. Hence
//! `world_from_cam(t) = world_from_body(t) · body_from_cam`.
//!
//! Timestamps are integer nanoseconds since the Unix epoch, kept as `u64` and never
//! matched by equality: see [`StampMatch`].

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Matrix4, Quaternion, UnitQuaternion, Vector3};

use crate::geom::camera::{Intrinsics, PinholeRadTan, RadTan};
use crate::geom::Se3;
use crate::io::yaml::YamlDoc;

/// Errors of the EuRoC reader. Every variant names the file; line and field when known.
#[derive(Debug, thiserror::Error)]
pub enum EurocError {
    /// An I/O failure on a named file.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file involved.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A required file or folder is absent or of the wrong kind: `PATH: not found (the cam0
    /// calibration)`, `PATH: is a folder, expected a file (…)`, `PATH: not a regular file (a
    /// FIFO) (…)`, `PATH: is a file, expected a folder (…)`.
    #[error("{}: {fault} ({what})", path.display())]
    Missing {
        /// The path that was looked for.
        path: PathBuf,
        /// What it should have been (`the cam0 calibration`).
        what: String,
        /// What is wrong with it, in the readers' words ([`crate::io::input::plain_io_error`]).
        fault: String,
    },
    /// A syntax error at a line of a text file.
    #[error("{}:{line}: {msg}", path.display())]
    Syntax {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// What is wrong.
        msg: String,
    },
    /// A bad value of a named field (YAML key or CSV column).
    #[error("{}{}: `{key}`: {msg}", path.display(), line_suffix(*line))]
    Field {
        /// The file.
        path: PathBuf,
        /// 1-based line, when known.
        line: Option<usize>,
        /// The YAML key path or CSV column name.
        key: String,
        /// What is wrong.
        msg: String,
    },
    /// An image that cannot be opened or decoded.
    #[error("{}: cannot decode image: {msg}", path.display())]
    Image {
        /// The image file.
        path: PathBuf,
        /// The decoder's message.
        msg: String,
    },
}

fn line_suffix(line: Option<usize>) -> String {
    line.map(|l| format!(":{l}")).unwrap_or_default()
}

impl EurocError {
    /// Wraps an I/O error with its path, in the readers' common words
    /// ([`crate::io::input::plain_io_error`]).
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        EurocError::Io {
            path: path.into(),
            source: crate::io::input::plain_io_error(source),
        }
    }

    fn field(path: &Path, line: usize, key: impl Into<String>, msg: impl Into<String>) -> Self {
        EurocError::Field {
            path: path.to_path_buf(),
            line: Some(line),
            key: key.into(),
            msg: msg.into(),
        }
    }
}

// ---------------------------------------------------------------------------------------
// Camera calibration
// ---------------------------------------------------------------------------------------

/// Calibration of one camera from its `sensor.yaml`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraCalib {
    /// `T_BS`: camera → body (IMU) frame, metres. Rotation re-orthonormalised on read.
    pub body_from_cam: Se3,
    /// Pinhole radial-tangential model of the raw images (pixels, `[w, h]` resolution).
    pub camera: PinholeRadTan,
    /// Nominal frame rate in Hz (`rate_hz`), if given.
    pub rate_hz: Option<f64>,
}

/// Largest accepted side of cam0's `resolution` (pixels): far above any camera, far below
/// sizes whose pixel count could overflow or exhaust memory.
pub const MAX_RESOLUTION: usize = 1 << 16;

/// Maximum deviation `max |RᵀR − I|` accepted for the `T_BS` rotation block.
pub const ROTATION_ORTHONORMALITY_TOL: f64 = 1e-3;

impl CameraCalib {
    /// Reads `sensor.yaml`.
    pub fn read(path: &Path) -> Result<CameraCalib, EurocError> {
        CameraCalib::from_yaml(&YamlDoc::read(path)?)
    }

    /// Parses `sensor.yaml` text; `path` names the file in errors.
    pub fn parse(text: &str, path: impl AsRef<Path>) -> Result<CameraCalib, EurocError> {
        CameraCalib::from_yaml(&YamlDoc::parse(text, path)?)
    }

    /// Interprets a parsed `sensor.yaml`.
    pub fn from_yaml(doc: &YamlDoc) -> Result<CameraCalib, EurocError> {
        let body_from_cam = read_t_bs(doc)?;

        let model = doc.get_str("camera_model")?;
        if !model.eq_ignore_ascii_case("pinhole") {
            return Err(doc.field_error(
                "camera_model",
                format!("unsupported camera model `{model}` (only `pinhole`)"),
            ));
        }
        let dist = doc.get_str("distortion_model")?;
        let dl = dist.to_ascii_lowercase();
        if !matches!(dl.as_str(), "radial-tangential" | "radtan" | "plumb_bob") {
            return Err(doc.field_error(
                "distortion_model",
                format!(
                    "unsupported distortion model `{dist}` (radial-tangential, radtan, plumb_bob)"
                ),
            ));
        }

        let k = doc.get_f64_list("intrinsics")?;
        let k: [f64; 4] = k.as_slice().try_into().map_err(|_| {
            doc.field_error(
                "intrinsics",
                format!("expected 4 values [fu, fv, cu, cv], got {}", k.len()),
            )
        })?;
        if k[0] <= 0.0 || k[1] <= 0.0 {
            return Err(doc.field_error("intrinsics", "focal lengths must be positive"));
        }

        let res = doc.get_usize_list("resolution")?;
        let res: [usize; 2] = res.as_slice().try_into().map_err(|_| {
            doc.field_error(
                "resolution",
                format!("expected 2 values [width, height], got {}", res.len()),
            )
        })?;
        if res[0] == 0 || res[1] == 0 {
            return Err(doc.field_error("resolution", "width and height must be positive"));
        }
        if res[0] > MAX_RESOLUTION || res[1] > MAX_RESOLUTION {
            return Err(doc.field_error(
                "resolution",
                format!("{res:?} exceeds {MAX_RESOLUTION} pixels a side"),
            ));
        }

        let d = doc.get_f64_list("distortion_coefficients")?;
        let d: [f64; 4] = match d.len() {
            4 => [d[0], d[1], d[2], d[3]],
            // OpenCV plumb_bob may carry k3; accepted only when it is zero.
            5 if d[4] == 0.0 => [d[0], d[1], d[2], d[3]],
            5 => {
                return Err(doc.field_error(
                    "distortion_coefficients",
                    "k3 (5th coefficient) must be 0: only [k1, k2, p1, p2] is supported",
                ))
            }
            n => {
                return Err(doc.field_error(
                    "distortion_coefficients",
                    format!("expected 4 values [k1, k2, p1, p2], got {n}"),
                ))
            }
        };

        let rate_hz = doc.get_opt_f64("rate_hz")?;
        if let Some(r) = rate_hz {
            if r <= 0.0 {
                return Err(doc.field_error("rate_hz", "must be positive"));
            }
        }

        Ok(CameraCalib {
            body_from_cam,
            camera: PinholeRadTan {
                intrinsics: Intrinsics::from_array(k),
                distortion: RadTan::from_array(d),
                resolution: res,
            },
            rate_hz,
        })
    }
}

/// Reads `T_BS` (`rows`/`cols` = 4, 16 row-major numbers), checks the last row and the
/// rotation's orthonormality, and re-orthonormalises the rotation by SVD (`R ← U Vᵀ`).
fn read_t_bs(doc: &YamlDoc) -> Result<Se3, EurocError> {
    for k in ["T_BS.rows", "T_BS.cols"] {
        let n = doc.get_usize(k)?;
        if n != 4 {
            return Err(doc.field_error(k, format!("must be 4, got {n}")));
        }
    }
    let data = doc.get_f64_list("T_BS.data")?;
    if data.len() != 16 {
        return Err(doc.field_error(
            "T_BS.data",
            format!("expected 16 row-major values, got {}", data.len()),
        ));
    }
    let m = Matrix4::from_row_slice(&data);
    let last = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
    if (last[0].abs() + last[1].abs() + last[2].abs() + (last[3] - 1.0).abs()) > 1e-9 {
        return Err(doc.field_error(
            "T_BS.data",
            format!("last row must be [0, 0, 0, 1], got {last:?}"),
        ));
    }
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let rotation = orthonormalize(&r).map_err(|msg| doc.field_error("T_BS.data", msg))?;
    Ok(Se3::new(
        rotation,
        Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
    ))
}

/// Checks `max |RᵀR − I| ≤ ROTATION_ORTHONORMALITY_TOL` and `det R > 0`, then returns the
/// nearest rotation `U Vᵀ` (SVD of `R`).
fn orthonormalize(r: &Matrix3<f64>) -> Result<UnitQuaternion<f64>, String> {
    let dev = (r.transpose() * r - Matrix3::identity()).abs().max();
    if dev.is_nan() || dev > ROTATION_ORTHONORMALITY_TOL {
        return Err(format!(
            "rotation block is not orthonormal: max |RᵀR − I| = {dev:.3e} > {ROTATION_ORTHONORMALITY_TOL:.0e}"
        ));
    }
    if r.determinant() <= 0.0 {
        return Err("rotation block has a negative determinant (reflection)".into());
    }
    let svd = r.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return Err("SVD of the rotation block failed".into());
    };
    let rot = nalgebra::Rotation3::from_matrix_unchecked(u * vt);
    Ok(UnitQuaternion::from_rotation_matrix(&rot))
}

/// `sensor.yaml` text in EuRoC's layout (no `%YAML` line, LF). Numbers are written with
/// Rust's shortest round-trip formatting, so [`CameraCalib::parse`] reads them back exactly
/// (the rotation up to re-orthonormalisation, i.e. ~1e-16).
pub fn sensor_yaml_text(calib: &CameraCalib) -> String {
    let m = calib.body_from_cam.to_matrix();
    let k = calib.camera.intrinsics;
    let d = calib.camera.distortion;
    let [w, h] = calib.camera.resolution;
    let mut s = String::new();
    s.push_str("# General sensor definitions.\n");
    s.push_str("sensor_type: camera\n");
    s.push_str("comment: pvfusion camera\n\n");
    s.push_str("# Sensor extrinsics wrt. the body-frame.\n");
    s.push_str("T_BS:\n  cols: 4\n  rows: 4\n  data: [");
    for r in 0..4 {
        if r > 0 {
            s.push_str("         ");
        }
        let row: Vec<String> = (0..4).map(|c| fmt_f64(m[(r, c)])).collect();
        s.push_str(&row.join(", "));
        s.push_str(if r < 3 { ",\n" } else { "]\n" });
    }
    s.push_str("\n# Camera specific definitions.\n");
    if let Some(rate) = calib.rate_hz {
        let _ = writeln!(s, "rate_hz: {}", fmt_f64(rate));
    }
    let _ = writeln!(s, "resolution: [{w}, {h}]");
    s.push_str("camera_model: pinhole\n");
    let _ = writeln!(
        s,
        "intrinsics: [{}, {}, {}, {}] #fu, fv, cu, cv",
        fmt_f64(k.fx),
        fmt_f64(k.fy),
        fmt_f64(k.cx),
        fmt_f64(k.cy)
    );
    s.push_str("distortion_model: radial-tangential\n");
    let _ = writeln!(
        s,
        "distortion_coefficients: [{}, {}, {}, {}]",
        fmt_f64(d.k1),
        fmt_f64(d.k2),
        fmt_f64(d.p1),
        fmt_f64(d.p2)
    );
    s.push('\n');
    s
}

/// Shortest round-trip decimal; `-0` is written as `0`.
fn fmt_f64(v: f64) -> String {
    if v == 0.0 {
        "0.0".to_string()
    } else {
        format!("{v:?}")
    }
}

// ---------------------------------------------------------------------------------------
// CSV helpers
// ---------------------------------------------------------------------------------------

/// Data lines of an EuRoC CSV: `(1-based line number, fields)`; a leading UTF-8 byte-order
/// mark (as Windows tools write) dropped; `#` header lines and blank lines skipped; each
/// field trimmed of spaces, tabs and `\r`; one trailing delimiter (`a,b,`) tolerated.
fn csv_rows(text: &str) -> impl Iterator<Item = (usize, Vec<&str>)> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    text.split('\n').enumerate().filter_map(|(i, raw)| {
        let line = raw.trim_matches(|c: char| c == '\r' || c == ' ' || c == '\t');
        if line.is_empty() || line.starts_with('#') {
            return None;
        }
        let mut fields: Vec<&str> = line
            .split(',')
            .map(|f| f.trim_matches(|c: char| c == '\r' || c == ' ' || c == '\t'))
            .collect();
        if fields.len() > 1 && fields.last().is_some_and(|f| f.is_empty()) {
            fields.pop();
        }
        Some((i + 1, fields))
    })
}

fn parse_stamp(path: &Path, line: usize, field: &str) -> Result<u64, EurocError> {
    field.parse::<u64>().map_err(|_| {
        EurocError::field(
            path,
            line,
            "timestamp",
            format!("`{field}` is not an integer nanosecond timestamp"),
        )
    })
}

fn check_increasing(
    path: &Path,
    line: usize,
    prev: Option<(u64, usize)>,
    t: u64,
) -> Result<(), EurocError> {
    if let Some((p, pl)) = prev {
        if t <= p {
            let what = if t == p { "duplicate" } else { "decreasing" };
            return Err(EurocError::field(
                path,
                line,
                "timestamp",
                format!("{what} timestamp {t} (previous {p} on line {pl}); stamps must strictly increase"),
            ));
        }
    }
    Ok(())
}

/// Parses `cam*/data.csv` text: `(timestamp ns, file name)` rows, strictly increasing.
/// File names must be plain names (no path separators, not `.`/`..`).
pub fn parse_cam_csv(text: &str, path: &Path) -> Result<Vec<(u64, String)>, EurocError> {
    let mut out: Vec<(u64, String)> = Vec::new();
    let mut prev = None;
    for (line, f) in csv_rows(text) {
        if f.len() != 2 {
            return Err(EurocError::Syntax {
                path: path.to_path_buf(),
                line,
                msg: format!("expected 2 columns (timestamp, filename), got {}", f.len()),
            });
        }
        let t = parse_stamp(path, line, f[0])?;
        check_increasing(path, line, prev, t)?;
        let name = f[1];
        if name.is_empty()
            || name == "."
            || name == ".."
            || name.contains('/')
            || name.contains('\\')
        {
            return Err(EurocError::field(
                path,
                line,
                "filename",
                format!("`{name}` is not a plain file name"),
            ));
        }
        out.push((t, name.to_string()));
        prev = Some((t, line));
    }
    Ok(out)
}

/// Writes `cam*/data.csv` atomically: EuRoC header `#timestamp [ns],filename`, LF.
/// Rejects non-increasing stamps and names the reader would refuse.
pub fn write_cam_csv(path: &Path, rows: &[(u64, String)]) -> crate::Result<()> {
    let mut s = String::from("#timestamp [ns],filename\n");
    let mut prev: Option<u64> = None;
    for (i, (t, name)) in rows.iter().enumerate() {
        if prev.is_some_and(|p| *t <= p) {
            return Err(crate::Error::Invalid(format!(
                "{}: row {i}: timestamps must strictly increase",
                path.display()
            )));
        }
        if name.is_empty() || name.contains([',', '/', '\\', '\n', '\r']) {
            return Err(crate::Error::Invalid(format!(
                "{}: row {i}: bad file name `{name}`",
                path.display()
            )));
        }
        let _ = writeln!(s, "{t},{name}");
        prev = Some(*t);
    }
    crate::io::atomic::write_bytes_atomic(path, s.as_bytes())
}

// ---------------------------------------------------------------------------------------
// Ground truth
// ---------------------------------------------------------------------------------------

/// How to associate a query stamp with ground-truth samples. Never by equality.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StampMatch {
    /// The sample nearest in time, if within `tolerance_ns` (ties go to the earlier one).
    Nearest {
        /// Largest accepted |t − t_sample|, ns.
        tolerance_ns: u64,
    },
    /// Linear interpolation of position and slerp of rotation between the two samples
    /// bracketing `t`, refused when they are more than `max_gap_ns` apart or `t` lies
    /// outside the ground-truth span.
    Interpolate {
        /// Largest accepted gap between the bracketing samples, ns.
        max_gap_ns: u64,
    },
}

impl Default for StampMatch {
    /// Nearest sample within 2.5 ms (half the 200 Hz ground-truth period).
    fn default() -> Self {
        StampMatch::Nearest {
            tolerance_ns: 2_500_000,
        }
    }
}

/// The GT header EuRoC writes (comma + space separated, 17 columns).
pub const GROUNDTRUTH_HEADER: &str = "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]";

const GT_COLUMNS: [&str; 17] = [
    "timestamp",
    "p_RS_R_x",
    "p_RS_R_y",
    "p_RS_R_z",
    "q_RS_w",
    "q_RS_x",
    "q_RS_y",
    "q_RS_z",
    "v_RS_R_x",
    "v_RS_R_y",
    "v_RS_R_z",
    "b_w_RS_S_x",
    "b_w_RS_S_y",
    "b_w_RS_S_z",
    "b_a_RS_S_x",
    "b_a_RS_S_y",
    "b_a_RS_S_z",
];

/// Maximum accepted `| ‖q‖ − 1 |` of a ground-truth quaternion before renormalisation.
pub const QUATERNION_NORM_TOL: f64 = 1e-3;

/// `state_groundtruth_estimate0`: body poses `world_from_body` at strictly increasing
/// stamps (ns). Velocities and biases are not kept.
#[derive(Clone, Debug)]
pub struct GroundTruth {
    path: PathBuf,
    stamps: Vec<u64>,
    poses: Vec<Se3>,
}

impl GroundTruth {
    /// Reads `state_groundtruth_estimate0/data.csv`.
    pub fn read(path: &Path) -> Result<GroundTruth, EurocError> {
        let text =
            crate::io::input::read_regular_text(path).map_err(|e| EurocError::io(path, e))?;
        GroundTruth::parse(&text, path)
    }

    /// Parses GT CSV text. Columns are keyed by position, never by header text: 17 columns
    /// (EuRoC) or 8 (pose only: timestamp, p xyz, q wxyz). All rows must have the same
    /// count; values must be finite; quaternions within [`QUATERNION_NORM_TOL`] of unit norm
    /// (then renormalised); stamps strictly increasing.
    pub fn parse(text: &str, path: impl AsRef<Path>) -> Result<GroundTruth, EurocError> {
        let path = path.as_ref();
        let mut stamps = Vec::new();
        let mut poses = Vec::new();
        let mut ncols: Option<(usize, usize)> = None;
        let mut prev = None;
        for (line, f) in csv_rows(text) {
            let n = f.len();
            if n != 17 && n != 8 {
                return Err(EurocError::Syntax {
                    path: path.to_path_buf(),
                    line,
                    msg: format!("expected 17 or 8 columns, got {n}"),
                });
            }
            match ncols {
                Some((c, l)) if c != n => {
                    return Err(EurocError::Syntax {
                        path: path.to_path_buf(),
                        line,
                        msg: format!("{n} columns, but line {l} has {c}"),
                    })
                }
                None => ncols = Some((n, line)),
                _ => {}
            }
            let t = parse_stamp(path, line, f[0])?;
            check_increasing(path, line, prev, t)?;
            let mut v = [0.0f64; 17];
            for (c, s) in f.iter().enumerate().skip(1) {
                let x: f64 = s.parse().map_err(|_| {
                    EurocError::field(path, line, GT_COLUMNS[c], format!("`{s}` is not a number"))
                })?;
                if !x.is_finite() {
                    return Err(EurocError::field(
                        path,
                        line,
                        GT_COLUMNS[c],
                        format!("`{s}` is not finite"),
                    ));
                }
                v[c] = x;
            }
            let q = Quaternion::new(v[4], v[5], v[6], v[7]);
            let norm = q.norm();
            if (norm - 1.0).abs() > QUATERNION_NORM_TOL {
                return Err(EurocError::field(
                    path,
                    line,
                    "q_RS",
                    format!(
                        "quaternion norm {norm:.6} is not 1 (tolerance {QUATERNION_NORM_TOL:.0e})"
                    ),
                ));
            }
            stamps.push(t);
            poses.push(Se3::new(
                UnitQuaternion::from_quaternion(q),
                Vector3::new(v[1], v[2], v[3]),
            ));
            prev = Some((t, line));
        }
        Ok(GroundTruth {
            path: path.to_path_buf(),
            stamps,
            poses,
        })
    }

    /// Builds a ground truth from samples (checked: strictly increasing stamps).
    pub fn from_samples(
        path: impl Into<PathBuf>,
        samples: &[(u64, Se3)],
    ) -> Result<GroundTruth, EurocError> {
        let path = path.into();
        for (i, w) in samples.windows(2).enumerate() {
            if w[1].0 <= w[0].0 {
                return Err(EurocError::Field {
                    path,
                    line: None,
                    key: format!("sample {}", i + 1),
                    msg: "timestamps must strictly increase".into(),
                });
            }
        }
        Ok(GroundTruth {
            path,
            stamps: samples.iter().map(|s| s.0).collect(),
            poses: samples.iter().map(|s| s.1).collect(),
        })
    }

    /// The file it came from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Sample stamps, ns, strictly increasing.
    pub fn stamps(&self) -> &[u64] {
        &self.stamps
    }

    /// `world_from_body` at each stamp (metres).
    pub fn poses(&self) -> &[Se3] {
        &self.poses
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.stamps.len()
    }

    /// Whether there are no samples.
    pub fn is_empty(&self) -> bool {
        self.stamps.is_empty()
    }

    /// `world_from_body` at `t_ns` by nearest-sample matching or interpolation; `None`
    /// when no sample is close enough (or `t_ns` is outside the span for interpolation).
    pub fn world_from_body_at(&self, t_ns: u64, m: StampMatch) -> Option<Se3> {
        // First index with stamp ≥ t.
        let i = self.stamps.partition_point(|&s| s < t_ns);
        match m {
            StampMatch::Nearest { tolerance_ns } => {
                let after = self.stamps.get(i).map(|&s| (s - t_ns, i));
                let before = i
                    .checked_sub(1)
                    .and_then(|j| self.stamps.get(j).map(|&s| (t_ns - s, j)));
                let best = match (before, after) {
                    (Some(b), Some(a)) => Some(if a.0 < b.0 { a } else { b }),
                    (b, a) => b.or(a),
                }?;
                (best.0 <= tolerance_ns).then(|| self.poses[best.1])
            }
            StampMatch::Interpolate { max_gap_ns } => {
                let &s1 = self.stamps.get(i)?;
                if s1 == t_ns {
                    return self.poses.get(i).copied();
                }
                let j = i.checked_sub(1)?;
                let s0 = self.stamps[j];
                let gap = s1 - s0;
                if gap > max_gap_ns {
                    return None;
                }
                // s = (t − t0) / (t1 − t0) ∈ (0, 1); position lerp, rotation slerp.
                let s = (t_ns - s0) as f64 / gap as f64;
                Some(interpolate_se3(&self.poses[j], &self.poses[i], s))
            }
        }
    }
}

/// `p = (1 − s) p0 + s p1`, `q = slerp(q0, q1, s)` along the shorter arc (nlerp fallback
/// for numerically identical rotations).
fn interpolate_se3(a: &Se3, b: &Se3, s: f64) -> Se3 {
    let rotation = a
        .rotation
        .try_slerp(&b.rotation, s, 1e-12)
        .unwrap_or_else(|| a.rotation.nlerp(&b.rotation, s));
    Se3::new(rotation, a.translation * (1.0 - s) + b.translation * s)
}

/// Writes a 17-column ground-truth CSV atomically: EuRoC's exact header (comma + space),
/// LF, rows `t, p xyz, q wxyz (w ≥ 0), 0 × 9` — velocities and biases are written as 0.
/// Numbers use shortest round-trip formatting.
pub fn write_groundtruth_csv(path: &Path, rows: &[(u64, Se3)]) -> crate::Result<()> {
    let mut s = String::with_capacity(GROUNDTRUTH_HEADER.len() + 1 + rows.len() * 160);
    s.push_str(GROUNDTRUTH_HEADER);
    s.push('\n');
    let mut prev: Option<u64> = None;
    for (i, (t, pose)) in rows.iter().enumerate() {
        if prev.is_some_and(|p| *t <= p) {
            return Err(crate::Error::Invalid(format!(
                "{}: row {i}: timestamps must strictly increase",
                path.display()
            )));
        }
        let p = pose.translation;
        let mut q = *pose.rotation.quaternion();
        if q.w < 0.0 {
            q = -q;
        }
        let vals = [p.x, p.y, p.z, q.w, q.i, q.j, q.k];
        if vals.iter().any(|v| !v.is_finite()) {
            return Err(crate::Error::Invalid(format!(
                "{}: row {i}: non-finite pose",
                path.display()
            )));
        }
        let _ = write!(s, "{t}");
        for v in vals {
            let _ = write!(s, ",{}", fmt_f64(v));
        }
        s.push_str(",0,0,0,0,0,0,0,0,0\n");
        prev = Some(*t);
    }
    crate::io::atomic::write_atomic(path, |w| {
        w.write_all(s.as_bytes())
            .map_err(|e| crate::Error::io(path, e))
    })
}

// ---------------------------------------------------------------------------------------
// Dataset
// ---------------------------------------------------------------------------------------

/// An opened EuRoC sequence (cam0 required; ground truth and point cloud optional).
#[derive(Clone, Debug)]
pub struct EurocDataset {
    mav0: PathBuf,
    cam0: CameraCalib,
    images: Vec<(u64, PathBuf)>,
    groundtruth: Option<GroundTruth>,
    pointcloud: Option<PathBuf>,
}

/// Why `root` cannot be a dataset folder at all — it does not exist, or it is a file —
/// as [`EurocError::Missing`] (`PATH: not found (the EuRoC sequence folder)`); `None`
/// when it is a folder (whose content [`EurocDataset::open`] then checks). Every
/// subcommand that takes a dataset says it in these words.
pub fn dataset_folder_problem(root: &Path) -> Option<EurocError> {
    folder_problem(root, "the EuRoC sequence folder")
}

/// `None` when `p` is a folder (or a link to one); otherwise [`EurocError::Missing`] naming
/// `what` it should be: `not found`, `is a file, expected a folder`, or the reader's words
/// for another fault ([`crate::io::input::plain_io_error`]).
fn folder_problem(p: &Path, what: &str) -> Option<EurocError> {
    let fault = match std::fs::metadata(p) {
        Ok(m) if m.is_dir() => return None,
        Ok(_) => "is a file, expected a folder".to_string(),
        Err(e) => crate::io::input::plain_io_error(e).to_string(),
    };
    Some(EurocError::Missing {
        path: p.to_path_buf(),
        what: what.into(),
        fault,
    })
}

/// `Ok` when `p` is a regular file (or a link to one); otherwise [`EurocError::Missing`]
/// naming `what` it should be, with the fault in the readers' words (`not found`, `is a
/// folder, expected a file`, `not a regular file (a FIFO)`). Nothing is opened.
fn required_file(p: &Path, what: &str) -> Result<(), EurocError> {
    crate::io::input::regular_file_len(p)
        .map(|_| ())
        .map_err(|e| EurocError::Missing {
            path: p.to_path_buf(),
            what: what.into(),
            fault: e.to_string(),
        })
}

impl EurocDataset {
    /// Opens `root`, which is either the sequence folder (containing `mav0/`) or `mav0`
    /// itself. Reads `cam0/data.csv` and `cam0/sensor.yaml` (required) and
    /// `state_groundtruth_estimate0/data.csv` when present. Image files are not opened
    /// (see [`EurocDataset::missing_images`]).
    pub fn open(root: &Path) -> Result<EurocDataset, EurocError> {
        if let Some(e) = dataset_folder_problem(root) {
            return Err(e);
        }
        let mav0 = mav0_of(root);
        let cam_dir = mav0.join("cam0");
        for (p, what) in [
            (&mav0, "the EuRoC `mav0/` folder, with cam0/"),
            (&cam_dir, "the cam0 folder"),
        ] {
            if let Some(e) = folder_problem(p, what) {
                return Err(e);
            }
        }
        let csv = cam_dir.join("data.csv");
        let yaml = cam_dir.join("sensor.yaml");
        for (p, what) in [
            (&csv, "the cam0 image list"),
            (&yaml, "the cam0 calibration"),
        ] {
            required_file(p, what)?;
        }
        let cam0 = CameraCalib::read(&yaml)?;
        let text =
            crate::io::input::read_regular_text(&csv).map_err(|e| EurocError::io(&csv, e))?;
        let data_dir = cam_dir.join("data");
        let images: Vec<(u64, PathBuf)> = parse_cam_csv(&text, &csv)?
            .into_iter()
            .map(|(t, name)| (t, data_dir.join(name)))
            .collect();
        if images.is_empty() {
            return Err(EurocError::Syntax {
                path: csv,
                line: 1,
                msg: "no image listed (expected `timestamp,filename` rows)".into(),
            });
        }

        let gt_path = mav0.join("state_groundtruth_estimate0").join("data.csv");
        // Present means read: a folder or an unreadable file in its place is an error, not
        // a dataset without ground truth.
        let groundtruth = if gt_path.exists() {
            Some(GroundTruth::read(&gt_path)?)
        } else {
            None
        };
        let ply = mav0.join("pointcloud0").join("data.ply");
        let pointcloud = ply.is_file().then_some(ply);
        Ok(EurocDataset {
            mav0,
            cam0,
            images,
            groundtruth,
            pointcloud,
        })
    }

    /// Assembles a dataset from parts already read or synthesised (`images` must have
    /// strictly increasing stamps; checked).
    pub fn from_parts(
        mav0: PathBuf,
        cam0: CameraCalib,
        images: Vec<(u64, PathBuf)>,
        groundtruth: Option<GroundTruth>,
        pointcloud: Option<PathBuf>,
    ) -> Result<EurocDataset, EurocError> {
        if let Some(i) = images.windows(2).position(|w| w[1].0 <= w[0].0) {
            return Err(EurocError::Field {
                path: mav0.join("cam0").join("data.csv"),
                line: None,
                key: format!("image {}", i + 1),
                msg: "timestamps must strictly increase".into(),
            });
        }
        Ok(EurocDataset {
            mav0,
            cam0,
            images,
            groundtruth,
            pointcloud,
        })
    }

    /// The `mav0` folder.
    pub fn mav0_dir(&self) -> &Path {
        &self.mav0
    }

    /// cam0 calibration.
    pub fn cam0(&self) -> &CameraCalib {
        &self.cam0
    }

    /// cam0 images `(timestamp ns, absolute path under cam0/data/)`, in `data.csv` order
    /// (strictly increasing stamps).
    pub fn images(&self) -> &[(u64, PathBuf)] {
        &self.images
    }

    /// Images listed in `data.csv` whose file does not exist.
    pub fn missing_images(&self) -> Vec<PathBuf> {
        self.images
            .iter()
            .filter(|(_, p)| !p.is_file())
            .map(|(_, p)| p.clone())
            .collect()
    }

    /// The ground truth, when `state_groundtruth_estimate0/data.csv` exists.
    pub fn groundtruth(&self) -> Option<&GroundTruth> {
        self.groundtruth.as_ref()
    }

    /// `mav0/pointcloud0/data.ply` when it exists (reading it is the PLY module's job).
    pub fn pointcloud_path(&self) -> Option<PathBuf> {
        self.pointcloud.clone()
    }

    /// `world_from_cam(t) = world_from_body(t) · body_from_cam` for cam0; `None` without
    /// ground truth or when no sample matches.
    pub fn world_from_cam_at(&self, t_ns: u64, m: StampMatch) -> Option<Se3> {
        let wb = self.groundtruth.as_ref()?.world_from_body_at(t_ns, m)?;
        Some(wb.compose(&self.cam0.body_from_cam))
    }
}

/// Loads any PNG and converts it to 8-bit luma. Errors name the file.
pub fn load_gray(path: &Path) -> Result<image::GrayImage, EurocError> {
    let reader = image::ImageReader::open(path).map_err(|e| EurocError::io(path, e))?;
    let reader = reader
        .with_guessed_format()
        .map_err(|e| EurocError::io(path, e))?;
    let img = reader.decode().map_err(|e| EurocError::Image {
        path: path.to_path_buf(),
        msg: e.to_string(),
    })?;
    Ok(img.into_luma8())
}

/// The `mav0/` folder of a dataset argument: `root` is the sequence folder (with `mav0/`)
/// or `mav0/` itself (with `cam0/`).
pub fn mav0_of(root: &Path) -> PathBuf {
    if !root.join("mav0").is_dir() && root.join("cam0").is_dir() {
        root.to_path_buf()
    } else {
        root.join("mav0")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn mini() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/euroc/mini")
    }

    fn cam0_yaml() -> String {
        std::fs::read_to_string(mini().join("mav0/cam0/sensor.yaml")).unwrap()
    }

    #[test]
    fn opens_mini_fixture_from_sequence_and_mav0() {
        // The fixture carries the real quirks (checked so that the test keeps covering them).
        let csv = std::fs::read(mini().join("mav0/cam0/data.csv")).unwrap();
        assert!(csv.windows(2).any(|w| w == b"\r\n"));
        let gt = std::fs::read_to_string(mini().join("mav0/state_groundtruth_estimate0/data.csv"))
            .unwrap();
        assert!(gt.starts_with(GROUNDTRUTH_HEADER) && !gt.contains('\r'));
        assert!(cam0_yaml().starts_with("%YAML:1.0\n"));
        for root in [mini(), mini().join("mav0")] {
            let ds = EurocDataset::open(&root).unwrap();
            assert_eq!(ds.images().len(), 3);
            assert!(ds.missing_images().is_empty());
            let (t0, p0) = &ds.images()[0];
            assert_eq!(*t0, 1403636579763555584);
            assert!(p0.ends_with("mav0/cam0/data/1403636579763555584.png"));
            assert!(ds.images().windows(2).all(|w| w[0].0 < w[1].0));
            let gt = ds.groundtruth().expect("fixture has GT");
            assert!(gt.len() >= 20);
            // GT stamps never equal the camera stamps in the fixture.
            for (t, _) in ds.images() {
                assert!(gt.stamps().binary_search(t).is_err());
                assert!(ds.world_from_cam_at(*t, StampMatch::default()).is_some());
                assert!(ds
                    .world_from_cam_at(
                        *t,
                        StampMatch::Interpolate {
                            max_gap_ns: 6_000_000
                        }
                    )
                    .is_some());
            }
            assert_eq!(ds.pointcloud_path(), None);
            let calib = ds.cam0();
            assert_eq!(calib.camera, PinholeRadTan::euroc_cam0());
            assert_eq!(calib.rate_hz, Some(20.0));
            let img = load_gray(p0).unwrap();
            assert!(img.width() > 0 && img.height() > 0);
        }
    }

    #[test]
    fn cam0_calibration_matches_euroc_and_is_orthonormal() {
        let calib = CameraCalib::parse(&cam0_yaml(), "sensor.yaml").unwrap();
        let m = calib.body_from_cam.to_matrix();
        // Row-major T_BS as in EuRoC; re-orthonormalisation moves entries by < 1e-6.
        assert_relative_eq!(m[(0, 1)], -0.999880929698, epsilon = 1e-6);
        assert_relative_eq!(m[(2, 0)], -0.0257744366974, epsilon = 1e-6);
        assert_relative_eq!(m[(0, 3)], -0.0216401454975, epsilon = 1e-15);
        assert_relative_eq!(m[(1, 3)], -0.064676986768, epsilon = 1e-15);
        assert_relative_eq!(m[(2, 3)], 0.00981073058949, epsilon = 1e-15);
        let r = calib.body_from_cam.rotation_matrix();
        assert!((r.transpose() * r - Matrix3::identity()).abs().max() < 1e-12);
    }

    #[test]
    fn yaml_variants_with_and_without_directive_and_model_spellings() {
        let text = cam0_yaml();
        assert!(text.starts_with("%YAML:1.0"));
        let reference = CameraCalib::parse(&text, "a.yaml").unwrap();
        let plain: String = text.lines().skip(1).map(|l| format!("{l}\n")).collect();
        assert_eq!(CameraCalib::parse(&plain, "b.yaml").unwrap(), reference);
        let crlf = plain.replace('\n', "\r\n");
        assert_eq!(CameraCalib::parse(&crlf, "c.yaml").unwrap(), reference);
        for spelling in ["radtan", "Plumb_Bob", "RADIAL-TANGENTIAL"] {
            let t = text.replace("radial-tangential", spelling);
            assert_eq!(CameraCalib::parse(&t, "d.yaml").unwrap(), reference);
        }
        let no_rate = text.replace("rate_hz: 20", "");
        assert_eq!(
            CameraCalib::parse(&no_rate, "e.yaml").unwrap().rate_hz,
            None
        );
    }

    #[test]
    fn sensor_yaml_writer_round_trips() {
        let calib = CameraCalib::parse(&cam0_yaml(), "a.yaml").unwrap();
        let text = sensor_yaml_text(&calib);
        assert!(!text.starts_with('%'));
        let back = CameraCalib::parse(&text, "w.yaml").unwrap();
        assert_eq!(back.camera, calib.camera);
        assert_eq!(back.rate_hz, calib.rate_hz);
        assert_eq!(
            back.body_from_cam.translation,
            calib.body_from_cam.translation
        );
        assert!(
            back.body_from_cam
                .rotation
                .angle_to(&calib.body_from_cam.rotation)
                < 1e-14
        );
    }

    #[test]
    fn bad_sensor_yaml_errors_name_file_line_and_key() {
        let text = cam0_yaml();
        let line_of = |needle: &str| text.lines().position(|l| l.contains(needle)).unwrap() + 1;
        // 15 numbers in T_BS.data.
        let t = text.replace("0.0, 0.0, 0.0, 1.0]", "0.0, 0.0, 1.0]");
        let e = CameraCalib::parse(&t, "cam0/sensor.yaml")
            .unwrap_err()
            .to_string();
        let l = line_of("data:");
        assert!(
            e.contains(&format!("cam0/sensor.yaml:{l}"))
                && e.contains("T_BS.data")
                && e.contains("16"),
            "{e}"
        );
        // rows = 3.
        let t = text.replace("rows: 4", "rows: 3");
        let e = CameraCalib::parse(&t, "s.yaml").unwrap_err().to_string();
        assert!(
            e.contains(&format!("s.yaml:{}", line_of("rows:"))) && e.contains("T_BS.rows"),
            "{e}"
        );
        // Non-orthonormal rotation (scale an entry by 1 %).
        let t = text.replace("0.999557249008", "1.009557249008");
        let e = CameraCalib::parse(&t, "s.yaml").unwrap_err().to_string();
        assert!(e.contains("T_BS.data") && e.contains("orthonormal"), "{e}");
        // Bad last row.
        let t = text.replace("0.0, 0.0, 0.0, 1.0]", "0.0, 0.0, 0.5, 1.0]");
        let e = CameraCalib::parse(&t, "s.yaml").unwrap_err().to_string();
        assert!(e.contains("T_BS.data") && e.contains("last row"), "{e}");
        // Unsupported models.
        let t = text.replace("camera_model: pinhole", "camera_model: omni");
        let e = CameraCalib::parse(&t, "s.yaml").unwrap_err().to_string();
        assert!(
            e.contains(&format!("s.yaml:{}", line_of("camera_model"))) && e.contains("omni"),
            "{e}"
        );
        let t = text.replace("radial-tangential", "equidistant");
        let e = CameraCalib::parse(&t, "s.yaml").unwrap_err().to_string();
        assert!(
            e.contains("distortion_model") && e.contains("equidistant"),
            "{e}"
        );
        // Missing key and wrong list length.
        let t = text.replace("intrinsics:", "intrinsicz:");
        let e = CameraCalib::parse(&t, "s.yaml").unwrap_err().to_string();
        assert!(
            e.contains("s.yaml") && e.contains("`intrinsics`") && e.contains("missing"),
            "{e}"
        );
        let t = text.replace("[752, 480]", "[752]");
        let e = CameraCalib::parse(&t, "s.yaml").unwrap_err().to_string();
        assert!(e.contains("resolution") && e.contains("got 1"), "{e}");
        let t = text.replace("458.654", "nan");
        let e = CameraCalib::parse(&t, "s.yaml").unwrap_err().to_string();
        assert!(e.contains("intrinsics") && e.contains("item 0"), "{e}");
    }

    const GT17_SPACE: &str = "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]
1000000000,1.0,2.0,3.0,1.0,0.0,0.0,0.0,0.1,0.2,0.3,0,0,0,0,0,0
1005000000,2.0,2.0,3.0,0.7071068,0.0,0.0,0.7071068,0.1,0.2,0.3,0,0,0,0,0,0
";

    #[test]
    fn groundtruth_8_and_17_columns_headers_and_line_endings() {
        let a = GroundTruth::parse(GT17_SPACE, "gt.csv").unwrap();
        let eight = "#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []\n1000000000,1.0,2.0,3.0,1.0,0.0,0.0,0.0\n1005000000, 2.0, 2.0, 3.0, 0.7071068, 0.0, 0.0, 0.7071068\n";
        let b = GroundTruth::parse(eight, "gt8.csv").unwrap();
        let c = GroundTruth::parse(&GT17_SPACE.replace('\n', "\r\n"), "gtcrlf.csv").unwrap();
        let d = GroundTruth::parse(&eight.replace('\n', "\r\n"), "gt8crlf.csv").unwrap();
        let bom = GroundTruth::parse(&format!("\u{feff}{GT17_SPACE}"), "gtbom.csv").unwrap();
        for g in [&b, &c, &d, &bom] {
            assert_eq!(g.stamps(), a.stamps());
            assert_eq!(g.poses(), a.poses());
        }
        assert_eq!(a.len(), 2);
        // w first: the second rotation is 90° about z.
        let r = a.poses()[1].rotation_matrix();
        assert_relative_eq!(r[(0, 1)], -1.0, epsilon = 1e-6);
        assert_relative_eq!(r[(1, 0)], 1.0, epsilon = 1e-6);
        assert_relative_eq!(
            a.poses()[1].rotation.quaternion().norm(),
            1.0,
            epsilon = 1e-15
        );
    }

    #[test]
    fn groundtruth_errors_name_file_line_and_column() {
        let cases: [(String, &str, &[&str]); 6] = [
            (
                GT17_SPACE.replace("1005000000", "1000000000"),
                "gt.csv:3",
                &["duplicate", "timestamp"],
            ),
            (
                GT17_SPACE.replace("1005000000", "0999000000"),
                "gt.csv:3",
                &["decreasing"],
            ),
            (
                GT17_SPACE.replace("1.0,2.0,3.0,1.0", "1.0,NaN,3.0,1.0"),
                "gt.csv:2",
                &["p_RS_R_y", "not finite"],
            ),
            (
                GT17_SPACE.replace(
                    "0.1,0.2,0.3,0,0,0,0,0,0\n1005",
                    "0.1,inf,0.3,0,0,0,0,0,0\n1005",
                ),
                "gt.csv:2",
                &["v_RS_R_y", "not finite"],
            ),
            (
                GT17_SPACE.replace(",0.3,0,0,0,0,0,0\n1005", ",0.3,0,0,0,0,0\n1005"),
                "gt.csv:2",
                &["17 or 8 columns", "got 16"],
            ),
            (
                GT17_SPACE.replace("0.7071068,0.0,0.0,0.7071068", "0.71,0.0,0.0,0.71"),
                "gt.csv:3",
                &["q_RS", "norm"],
            ),
        ];
        for (text, loc, words) in cases {
            let e = GroundTruth::parse(&text, "gt.csv").unwrap_err().to_string();
            assert!(e.contains(loc), "{e} (want {loc})");
            for w in words {
                assert!(e.contains(w), "{e} (want {w})");
            }
        }
        let mixed = format!("{GT17_SPACE}1010000000,1,2,3,1,0,0,0\n");
        let e = GroundTruth::parse(&mixed, "gt.csv")
            .unwrap_err()
            .to_string();
        assert!(e.contains("gt.csv:4") && e.contains("line 2"), "{e}");
        let e = GroundTruth::parse("1x,1,2,3,1,0,0,0\n", "gt.csv")
            .unwrap_err()
            .to_string();
        assert!(e.contains("gt.csv:1") && e.contains("timestamp"), "{e}");
    }

    #[test]
    fn cam_csv_crlf_lf_and_errors() {
        let lf = "#timestamp [ns],filename\n100,100.png\n200,200.png\n";
        let crlf = lf.replace('\n', "\r\n");
        let p = Path::new("cam0/data.csv");
        let a = parse_cam_csv(lf, p).unwrap();
        assert_eq!(
            a,
            vec![(100, "100.png".to_string()), (200, "200.png".to_string())]
        );
        assert_eq!(parse_cam_csv(&crlf, p).unwrap(), a);
        // A byte-order mark (Windows tools) and one trailing delimiter per row are tolerated.
        assert_eq!(parse_cam_csv(&format!("\u{feff}{crlf}"), p).unwrap(), a);
        let trailing = lf.replace(".png\n", ".png,\n");
        assert_eq!(parse_cam_csv(&trailing, p).unwrap(), a);
        assert_eq!(
            parse_cam_csv("#h\n100 , 100.png \r\n", p).unwrap()[0].1,
            "100.png"
        );
        let cases = [
            ("#h\n100,a.png\n100,b.png\n", "cam0/data.csv:3", "duplicate"),
            (
                "#h\r\n200,a.png\r\n100,b.png\r\n",
                "cam0/data.csv:3",
                "decreasing",
            ),
            ("#h\n100,a.png,extra\n", "cam0/data.csv:2", "got 3"),
            ("#h\n-5,a.png\n", "cam0/data.csv:2", "timestamp"),
            ("#h\n5,../a.png\n", "cam0/data.csv:2", "filename"),
        ];
        for (text, loc, word) in cases {
            let e = parse_cam_csv(text, p).unwrap_err().to_string();
            assert!(e.contains(loc) && e.contains(word), "{e}");
        }
    }

    fn two_pose_gt() -> (GroundTruth, Se3, Se3) {
        let a = Se3::new(
            UnitQuaternion::from_euler_angles(0.1, -0.2, 0.3),
            Vector3::new(1.0, 2.0, 3.0),
        );
        let b = Se3::new(
            UnitQuaternion::from_euler_angles(0.3, 0.1, -0.5),
            Vector3::new(2.0, 0.0, 5.0),
        );
        let gt =
            GroundTruth::from_samples("mem", &[(1_000_000_000, a), (1_005_000_000, b)]).unwrap();
        (gt, a, b)
    }

    #[test]
    fn nearest_matching_within_and_outside_tolerance() {
        let (gt, a, b) = two_pose_gt();
        let m = StampMatch::default();
        assert_eq!(
            m,
            StampMatch::Nearest {
                tolerance_ns: 2_500_000
            }
        );
        assert_eq!(gt.world_from_body_at(1_000_000_000, m), Some(a));
        assert_eq!(gt.world_from_body_at(1_002_400_000, m), Some(a));
        assert_eq!(gt.world_from_body_at(1_002_600_000, m), Some(b));
        // Tie at the midpoint goes to the earlier sample.
        assert_eq!(gt.world_from_body_at(1_002_500_000, m), Some(a));
        assert_eq!(gt.world_from_body_at(997_500_000, m), Some(a));
        assert_eq!(gt.world_from_body_at(997_499_999, m), None);
        assert_eq!(gt.world_from_body_at(1_007_500_001, m), None);
        assert_eq!(gt.world_from_body_at(0, m), None);
        assert_eq!(gt.world_from_body_at(u64::MAX, m), None);
        let tight = StampMatch::Nearest { tolerance_ns: 1000 };
        assert_eq!(gt.world_from_body_at(1_000_001_000, tight), Some(a));
        assert_eq!(gt.world_from_body_at(1_000_001_001, tight), None);
        let empty = GroundTruth::from_samples("e", &[]).unwrap();
        assert!(empty.world_from_body_at(5, m).is_none());
    }

    #[test]
    fn interpolation_midpoint_gap_and_span() {
        let (gt, a, b) = two_pose_gt();
        let m = StampMatch::Interpolate {
            max_gap_ns: 5_000_000,
        };
        let mid = gt.world_from_body_at(1_002_500_000, m).unwrap();
        assert_relative_eq!(
            mid.translation,
            Vector3::new(1.5, 1.0, 4.0),
            epsilon = 1e-12
        );
        // Midpoint rotation: equal angle to both ends, half the total angle.
        let total = a.rotation.angle_to(&b.rotation);
        assert_relative_eq!(
            mid.rotation.angle_to(&a.rotation),
            total / 2.0,
            epsilon = 1e-12
        );
        assert_relative_eq!(
            mid.rotation.angle_to(&b.rotation),
            total / 2.0,
            epsilon = 1e-12
        );
        // Independent oracle: a · Exp(½ Log(a⁻¹ b)).
        let half = a.rotation
            * UnitQuaternion::from_scaled_axis(
                (a.rotation.inverse() * b.rotation).scaled_axis() * 0.5,
            );
        assert!(mid.rotation.angle_to(&half) < 1e-12);
        // Quarter point translation.
        let q = gt.world_from_body_at(1_001_250_000, m).unwrap();
        assert_relative_eq!(q.translation, Vector3::new(1.25, 1.5, 3.5), epsilon = 1e-12);
        // Ends and outside.
        assert_eq!(gt.world_from_body_at(1_000_000_000, m), Some(a));
        assert_eq!(gt.world_from_body_at(1_005_000_000, m), Some(b));
        assert_eq!(gt.world_from_body_at(999_999_999, m), None);
        assert_eq!(gt.world_from_body_at(1_005_000_001, m), None);
        // Gap too large.
        let strict = StampMatch::Interpolate {
            max_gap_ns: 4_999_999,
        };
        assert_eq!(gt.world_from_body_at(1_002_500_000, strict), None);
    }

    #[test]
    fn world_from_cam_matches_hand_computation_from_research_note() {
        // MH_01 GT row (euroc_format.md §1.7) times the EuRoC cam0 T_BS.
        let gt_text = format!(
            "{GROUNDTRUTH_HEADER}\n1403636580853555456,4.687878,-1.786421,0.795429,0.535715,-0.152884,-0.826146,-0.084391,0,0,0,0,0,0,0,0,0\n"
        );
        let gt = GroundTruth::parse(&gt_text, "gt.csv").unwrap();
        let calib = CameraCalib::parse(&cam0_yaml(), "sensor.yaml").unwrap();
        let ds =
            EurocDataset::from_parts(PathBuf::from("mem"), calib, vec![], Some(gt), None).unwrap();
        let bad = vec![(2, PathBuf::from("a")), (2, PathBuf::from("b"))];
        let e = EurocDataset::from_parts(PathBuf::from("m"), calib, bad, None, None).unwrap_err();
        assert!(e.to_string().contains("image 1"), "{e}");
        let t = 1403636580853555456 + 1_000_000; // 1 ms off: matched by tolerance.
        let wc = ds.world_from_cam_at(t, StampMatch::default()).unwrap();
        let p = wc.translation;
        assert!(
            (p - Vector3::new(4.6655, -1.8477, 0.7733)).abs().max() < 1e-4,
            "{p}"
        );
        // Hand computation: p_WC = p_WB + R(q_WB) t_BC, with R from the w-first quaternion.
        let (w, x, y, z) = (0.535715f64, -0.152884f64, -0.826146f64, -0.084391f64);
        let n = (w * w + x * x + y * y + z * z).sqrt();
        let (w, x, y, z) = (w / n, x / n, y / n, z / n);
        let r = Matrix3::new(
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        );
        let t_bc = Vector3::new(-0.0216401454975, -0.064676986768, 0.00981073058949);
        let hand = Vector3::new(4.687878, -1.786421, 0.795429) + r * t_bc;
        assert_relative_eq!(p, hand, epsilon = 1e-12);
        // Rotation: R_WC = R_WB R_BC.
        let r_wc = r * calib.body_from_cam.rotation_matrix();
        assert_relative_eq!(wc.rotation_matrix(), r_wc, epsilon = 1e-12);
        // Outside tolerance: none.
        assert!(ds
            .world_from_cam_at(t + 2_000_000, StampMatch::default())
            .is_none());
    }

    #[test]
    fn writers_round_trip_through_readers() {
        let dir = tempfile::tempdir().unwrap();
        let csv = dir.path().join("data.csv");
        let rows = vec![(10u64, "10.png".to_string()), (20, "20.png".to_string())];
        write_cam_csv(&csv, &rows).unwrap();
        let text = std::fs::read_to_string(&csv).unwrap();
        assert!(text.starts_with("#timestamp [ns],filename\n") && !text.contains('\r'));
        assert_eq!(parse_cam_csv(&text, &csv).unwrap(), rows);
        assert!(write_cam_csv(&csv, &[(5, "a".into()), (5, "b".into())]).is_err());

        let (_, a, b) = two_pose_gt();
        let neg = Se3::new(
            UnitQuaternion::new_unchecked(-*b.rotation.quaternion()),
            b.translation,
        );
        let gt_rows = vec![(1u64, a), (2u64, neg)];
        let gp = dir.path().join("gt.csv");
        write_groundtruth_csv(&gp, &gt_rows).unwrap();
        let text = std::fs::read_to_string(&gp).unwrap();
        assert_eq!(text.lines().next().unwrap(), GROUNDTRUTH_HEADER);
        assert!(!text.contains('\r'));
        assert!(text.lines().skip(1).all(|l| l.split(',').count() == 17));
        let back = GroundTruth::read(&gp).unwrap();
        assert_eq!(back.stamps(), &[1, 2]);
        for (g, (_, want)) in back.poses().iter().zip(&gt_rows) {
            assert_eq!(g.translation, want.translation);
            assert!(g.rotation.angle_to(&want.rotation) < 1e-14);
        }
        assert!(write_groundtruth_csv(&gp, &[(2, a), (1, b)]).is_err());
    }

    #[test]
    fn open_errors_name_missing_paths() {
        let dir = tempfile::tempdir().unwrap();
        let open_err = |p: &Path| EurocDataset::open(p).unwrap_err().to_string();
        let nope = dir.path().join("nope");
        assert_eq!(
            open_err(&nope),
            format!("{}: not found (the EuRoC sequence folder)", nope.display())
        );
        let file = dir.path().join("afile");
        std::fs::write(&file, b"x").unwrap();
        assert_eq!(
            open_err(&file),
            format!(
                "{}: is a file, expected a folder (the EuRoC sequence folder)",
                file.display()
            )
        );
        assert_eq!(
            open_err(dir.path()),
            format!(
                "{}: not found (the EuRoC `mav0/` folder, with cam0/)",
                dir.path().join("mav0").display()
            )
        );
        let cam = dir.path().join("mav0/cam0");
        std::fs::create_dir_all(&cam).unwrap();
        let csv = cam.join("data.csv");
        assert_eq!(
            open_err(dir.path()),
            format!("{}: not found (the cam0 image list)", csv.display())
        );
        // A folder or a FIFO where a file belongs: said as such, not as "missing".
        std::fs::create_dir(&csv).unwrap();
        assert_eq!(
            open_err(dir.path()),
            format!(
                "{}: is a folder, expected a file (the cam0 image list)",
                csv.display()
            )
        );
        std::fs::remove_dir(&csv).unwrap();
        #[cfg(unix)]
        {
            let c = std::ffi::CString::new(csv.as_os_str().as_encoded_bytes()).unwrap();
            // SAFETY: `c` is a valid NUL-terminated path.
            assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
            assert_eq!(
                open_err(dir.path()),
                format!(
                    "{}: not a regular file (a FIFO) (the cam0 image list)",
                    csv.display()
                )
            );
            std::fs::remove_file(&csv).unwrap();
        }
        std::fs::write(&csv, "#h\n1,1.png\n2,2.png\n").unwrap();
        assert_eq!(
            open_err(dir.path()),
            format!(
                "{}: not found (the cam0 calibration)",
                cam.join("sensor.yaml").display()
            )
        );
        std::fs::write(cam.join("sensor.yaml"), cam0_yaml()).unwrap();
        let ds = EurocDataset::open(dir.path()).unwrap();
        assert!(ds.groundtruth().is_none());
        assert!(ds.world_from_cam_at(1, StampMatch::default()).is_none());
        assert_eq!(ds.missing_images().len(), 2);
        std::fs::create_dir_all(cam.join("data")).unwrap();
        let e = load_gray(&ds.images()[0].1).unwrap_err().to_string();
        assert!(e.contains("1.png"), "{e}");
        std::fs::write(&ds.images()[1].1, b"not a png").unwrap();
        let e = load_gray(&ds.images()[1].1).unwrap_err().to_string();
        assert!(e.contains("2.png") && e.contains("decode"), "{e}");
        // A malformed GT file present is an error naming it.
        let gtd = dir.path().join("mav0/state_groundtruth_estimate0");
        std::fs::create_dir_all(&gtd).unwrap();
        std::fs::write(gtd.join("data.csv"), "#h\n1,2,3\n").unwrap();
        let e = EurocDataset::open(dir.path()).unwrap_err().to_string();
        assert!(e.contains("state_groundtruth_estimate0/data.csv:2"), "{e}");
        // Point cloud detected.
        std::fs::remove_file(gtd.join("data.csv")).unwrap();
        let pc = dir.path().join("mav0/pointcloud0");
        std::fs::create_dir_all(&pc).unwrap();
        std::fs::write(pc.join("data.ply"), b"ply\n").unwrap();
        let ds = EurocDataset::open(&dir.path().join("mav0")).unwrap();
        assert_eq!(ds.pointcloud_path(), Some(pc.join("data.ply")));
    }

    #[test]
    fn load_gray_converts_rgb_and_16bit() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("rgb.png");
        image::RgbImage::from_pixel(3, 2, image::Rgb([255, 255, 255]))
            .save(&p)
            .unwrap();
        let g = load_gray(&p).unwrap();
        assert_eq!(g.dimensions(), (3, 2));
        assert_eq!(g.get_pixel(1, 1).0[0], 255);
        let p16 = dir.path().join("g16.png");
        image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_pixel(2, 2, image::Luma([65535]))
            .save(&p16)
            .unwrap();
        assert_eq!(load_gray(&p16).unwrap().get_pixel(0, 0).0[0], 255);
    }

    #[cfg(unix)]
    #[test]
    fn text_inputs_that_are_not_regular_files_or_not_utf8_are_refused_at_once() {
        // A FIFO in the ground truth's place used to block `check` and `reconstruct` forever
        // (read_to_string waits for a writer); it is refused by its kind, never opened.
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("data.csv");
        let c = std::ffi::CString::new(fifo.as_os_str().as_encoded_bytes()).unwrap();
        // SAFETY: `c` is a valid NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let e = GroundTruth::read(&fifo).unwrap_err().to_string();
        assert_eq!(
            e,
            format!("{}: not a regular file (a FIFO)", fifo.display())
        );
        let yaml = dir.path().join("sensor.yaml");
        std::fs::write(&yaml, b"%YAML:1.0\ncomment: caf\xe9\n").unwrap();
        let e = CameraCalib::read(&yaml).unwrap_err().to_string();
        assert_eq!(
            e,
            format!("{}: line 2: not valid UTF-8 text", yaml.display())
        );
        let e = GroundTruth::read(dir.path()).unwrap_err().to_string();
        assert_eq!(
            e,
            format!("{}: is a folder, expected a file", dir.path().display())
        );
    }
}
