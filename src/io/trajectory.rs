//! TUM trajectory files: one pose per line, `timestamp tx ty tz qx qy qz qw`.
//!
//! * `timestamp` is in seconds (written with exactly 9 decimals, i.e. nanosecond
//!   resolution); internally timestamps are integer nanoseconds.
//! * The pose is `world_from_cam`: `p_world = R p_cam + t`, translation in the world's
//!   units (metres for ground truth, the export's scale for reconstructions), Hamilton
//!   quaternion with the scalar **last** (`qx qy qz qw`), written with `qw ≥ 0`.
//! * Lines starting with `#` are comments; blank lines are skipped; columns are separated
//!   by any mix of spaces and tabs; CRLF line endings are accepted.

use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::geom::lie::Se3;

/// Maximum tolerated deviation of a quaternion's norm from 1 before the line is rejected;
/// within it the quaternion is renormalised.
pub const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;

/// Errors of the TUM trajectory reader. Every variant names the file and the 1-based line.
#[derive(Debug, thiserror::Error)]
pub enum TrajectoryError {
    /// The file could not be read.
    #[error("{}: cannot read trajectory file: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The file is not valid UTF-8 text.
    #[error("{}: line {line}: trajectory file is not valid text", path.display())]
    BadText {
        /// The file.
        path: PathBuf,
        /// 1-based line of the first invalid byte.
        line: usize,
    },
    /// A line does not have the 8 columns `timestamp tx ty tz qx qy qz qw`.
    #[error(
        "{}: line {line}: expected 8 columns 'timestamp tx ty tz qx qy qz qw', found {found}",
        path.display()
    )]
    Columns {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// Number of columns found.
        found: usize,
    },
    /// The timestamp is not a number of seconds representable in `i64` nanoseconds.
    #[error("{}: line {line}: invalid timestamp '{token}': {msg}", path.display())]
    Timestamp {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// The offending text.
        token: String,
        /// What is wrong.
        msg: String,
    },
    /// A pose value is not a finite number.
    #[error("{}: line {line}: column '{column}': invalid number '{token}'", path.display())]
    Number {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// Column name (`tx`, …, `qw`).
        column: &'static str,
        /// The offending text.
        token: String,
    },
    /// The quaternion's norm is further than [`QUATERNION_NORM_TOLERANCE`] from 1.
    #[error(
        "{}: line {line}: quaternion (qx qy qz qw) has norm {norm}, not within {tol} of 1",
        path.display(),
        tol = QUATERNION_NORM_TOLERANCE
    )]
    Quaternion {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// The norm found.
        norm: f64,
    },
    /// Timestamps must be strictly increasing.
    #[error(
        "{}: line {line}: timestamp {} s is not after the previous one ({} s)",
        path.display(),
        format_ns(*ns),
        format_ns(*previous_ns)
    )]
    NotIncreasing {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// This line's timestamp, ns.
        ns: i64,
        /// The previous pose's timestamp, ns.
        previous_ns: i64,
    },
}

/// Formats integer nanoseconds as seconds with exactly 9 decimals, without float rounding:
/// `1403636579763555584 → "1403636579.763555584"`, `-1 → "-0.000000001"`.
pub fn format_ns(ns: i64) -> String {
    let a = (ns as i128).unsigned_abs();
    let sign = if ns < 0 { "-" } else { "" };
    format!("{sign}{}.{:09}", a / 1_000_000_000, a % 1_000_000_000)
}

/// Parses seconds into integer nanoseconds. Plain decimals (`[+-]digits[.digits]`) are
/// converted exactly from the digits (more than 9 decimals are rounded half away from zero
/// at the nanosecond); other forms (exponents) go through `f64`, `ns = round(t · 1e9)`.
pub fn parse_seconds_to_ns(token: &str) -> Result<i64, String> {
    let (neg, body) = match token.as_bytes().first() {
        Some(b'-') => (true, token.get(1..).unwrap_or("")),
        Some(b'+') => (false, token.get(1..).unwrap_or("")),
        _ => (false, token),
    };
    let (int, frac) = body.split_once('.').unwrap_or((body, ""));
    let digits = |s: &str| s.bytes().all(|b| b.is_ascii_digit());
    if digits(int) && digits(frac) && !(int.is_empty() && frac.is_empty()) {
        let mut ns: i128 = 0;
        for b in int.bytes() {
            ns = ns * 10 + (b - b'0') as i128;
            if ns > i64::MAX as i128 {
                return Err("out of the representable range".into());
            }
        }
        let mut scale: i128 = 1_000_000_000;
        ns *= scale;
        let fb = frac.as_bytes();
        for &b in fb.iter().take(9) {
            scale /= 10;
            ns += (b - b'0') as i128 * scale;
        }
        if fb.get(9).is_some_and(|&d| d >= b'5') {
            ns += 1;
        }
        let ns = if neg { -ns } else { ns };
        return i64::try_from(ns).map_err(|_| "out of the representable range".into());
    }
    let t: f64 = token.parse().map_err(|_| "not a number".to_string())?;
    let ns = (t * 1e9).round();
    if !ns.is_finite() || ns.abs() >= 9.2e18 {
        return Err("out of the representable range".into());
    }
    Ok(ns as i64)
}

const COLUMNS: [&str; 7] = ["tx", "ty", "tz", "qx", "qy", "qz", "qw"];

/// Parses TUM text (see the module documentation). `path_for_errors` only labels errors.
/// Returns `(timestamp ns, world_from_cam)` in file order.
pub fn parse_tum(text: &str, path_for_errors: &Path) -> Result<Vec<(i64, Se3)>, TrajectoryError> {
    let path = path_for_errors;
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut out: Vec<(i64, Se3)> = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        let trimmed = raw.trim_ascii();
        if trimmed.is_empty() || trimmed.starts_with('#') {
            continue;
        }
        let toks: Vec<&str> = trimmed.split_ascii_whitespace().collect();
        let [ts, rest @ ..] = toks.as_slice() else {
            continue;
        };
        if toks.len() != 8 {
            return Err(TrajectoryError::Columns {
                path: path.to_path_buf(),
                line,
                found: toks.len(),
            });
        }
        let ns = parse_seconds_to_ns(ts).map_err(|msg| TrajectoryError::Timestamp {
            path: path.to_path_buf(),
            line,
            token: ts.to_string(),
            msg,
        })?;
        let mut v = [0f64; 7];
        for ((dst, tok), column) in v.iter_mut().zip(rest).zip(COLUMNS) {
            *dst = tok
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| TrajectoryError::Number {
                    path: path.to_path_buf(),
                    line,
                    column,
                    token: tok.to_string(),
                })?;
        }
        let norm = (v[3] * v[3] + v[4] * v[4] + v[5] * v[5] + v[6] * v[6]).sqrt();
        if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
            return Err(TrajectoryError::Quaternion {
                path: path.to_path_buf(),
                line,
                norm,
            });
        }
        if let Some(&(previous_ns, _)) = out.last() {
            if ns <= previous_ns {
                return Err(TrajectoryError::NotIncreasing {
                    path: path.to_path_buf(),
                    line,
                    ns,
                    previous_ns,
                });
            }
        }
        // Se3::from_txyz_qxyzw renormalises the quaternion.
        out.push((ns, Se3::from_txyz_qxyzw(&v)));
    }
    Ok(out)
}

/// Reads a TUM trajectory file: `(timestamp ns, world_from_cam)` in file order, with
/// strictly increasing timestamps. Only a regular file is read, and no more than its length
/// ([`crate::io::input::read_regular_file`]).
pub fn read_tum(path: &Path) -> Result<Vec<(i64, Se3)>, TrajectoryError> {
    let bytes =
        crate::io::input::read_regular_file(path).map_err(|source| TrajectoryError::Io {
            path: path.to_path_buf(),
            source,
        })?;
    let text = std::str::from_utf8(&bytes).map_err(|e| TrajectoryError::BadText {
        path: path.to_path_buf(),
        line: 1 + bytes
            .get(..e.valid_up_to())
            .map_or(0, |b| b.iter().filter(|&&c| c == b'\n').count()),
    })?;
    parse_tum(text, path)
}

fn invalid(msg: String) -> std::io::Error {
    std::io::Error::new(std::io::ErrorKind::InvalidInput, msg)
}

fn write_pose_line<W: Write>(w: &mut W, ns: i64, pose: &Se3, index: usize) -> std::io::Result<()> {
    // `+ 0.0` turns −0 (e.g. from flipping the quaternion to qw ≥ 0) into 0.
    let v = pose.to_txyz_qxyzw().map(|x| x + 0.0);
    if !v.iter().all(|x| x.is_finite()) {
        return Err(invalid(format!(
            "pose {index} has a non-finite value: {v:?}"
        )));
    }
    writeln!(
        w,
        "{} {} {} {} {} {} {} {}",
        format_ns(ns),
        v[0],
        v[1],
        v[2],
        v[3],
        v[4],
        v[5],
        v[6]
    )
}

/// Writes `(timestamp ns, world_from_cam)` poses as TUM lines
/// `timestamp tx ty tz qx qy qz qw`, the timestamp formatted exactly from the integer
/// nanoseconds with 9 decimals, pose values in Rust's shortest round-trip `f64` form.
pub fn write_tum_ns<W: Write>(w: W, poses: &[(i64, Se3)]) -> std::io::Result<()> {
    let mut w = BufWriter::new(w);
    for (i, (ns, pose)) in poses.iter().enumerate() {
        write_pose_line(&mut w, *ns, pose, i)?;
    }
    w.flush()
}

/// Writes `(timestamp s, world_from_cam)` poses as TUM lines; each timestamp is first
/// rounded to integer nanoseconds, `ns = round(t · 1e9)`, then written as by
/// [`write_tum_ns`]. Fails with `ErrorKind::InvalidInput` on a non-finite or out-of-range
/// timestamp or a non-finite pose.
pub fn write_tum<W: Write>(w: W, poses: &[(f64, Se3)]) -> std::io::Result<()> {
    let mut w = BufWriter::new(w);
    for (i, (t, pose)) in poses.iter().enumerate() {
        let ns = (t * 1e9).round();
        if !ns.is_finite() || ns.abs() >= 9.2e18 {
            return Err(invalid(format!("pose {i} has an invalid timestamp {t} s")));
        }
        write_pose_line(&mut w, ns as i64, pose, i)?;
    }
    w.flush()
}

/// Writes a TUM file atomically (temporary file + rename), see [`write_tum_ns`].
pub fn write_tum_ns_file(path: &Path, poses: &[(i64, Se3)]) -> crate::Result<()> {
    crate::io::atomic::write_atomic(path, |w| {
        write_tum_ns(&mut *w, poses).map_err(|e| crate::Error::io(path, e))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};
    use rand::{Rng, SeedableRng};

    fn parse(text: &str) -> Result<Vec<(i64, Se3)>, TrajectoryError> {
        parse_tum(text, Path::new("traj.txt"))
    }

    #[test]
    fn ns_formatting_is_exact() {
        assert_eq!(format_ns(0), "0.000000000");
        assert_eq!(format_ns(1), "0.000000001");
        assert_eq!(format_ns(-1), "-0.000000001");
        assert_eq!(format_ns(1_403_636_579_763_555_584), "1403636579.763555584");
        assert_eq!(format_ns(-2_500_000_000), "-2.500000000");
        assert_eq!(format_ns(i64::MIN), "-9223372036.854775808");
        assert_eq!(format_ns(i64::MAX), "9223372036.854775807");
    }

    #[test]
    fn seconds_parse_exactly() {
        let ok = |s: &str| parse_seconds_to_ns(s).unwrap();
        assert_eq!(ok("1403636579.763555584"), 1_403_636_579_763_555_584);
        // Through f64 this would be off by tens of ns.
        assert_eq!(ok("1403636579.763555555"), 1_403_636_579_763_555_555);
        assert_ne!(
            ("1403636579.763555555".parse::<f64>().unwrap() * 1e9).round() as i64,
            1_403_636_579_763_555_555
        );
        assert_eq!(ok("1.5"), 1_500_000_000);
        assert_eq!(ok("+2"), 2_000_000_000);
        assert_eq!(ok("-0.5"), -500_000_000);
        assert_eq!(ok(".25"), 250_000_000);
        assert_eq!(ok("7."), 7_000_000_000);
        assert_eq!(ok("0.000000001"), 1);
        assert_eq!(ok("1.0000000005"), 1_000_000_001);
        assert_eq!(ok("1.00000000049999"), 1_000_000_000);
        assert_eq!(ok("-1.0000000005"), -1_000_000_001);
        assert_eq!(ok("1.5e3"), 1_500_000_000_000);
        assert_eq!(ok("9223372036.854775807"), i64::MAX);
        assert_eq!(ok("-9223372036.854775808"), i64::MIN);
        for bad in [
            "",
            ".",
            "-",
            "abc",
            "1.2.3",
            "9223372036.854775808",
            "1e30",
            "nan",
            "1,5",
        ] {
            assert!(parse_seconds_to_ns(bad).is_err(), "{bad:?} accepted");
        }
    }

    fn random_poses(n: usize, seed: u64) -> Vec<(i64, Se3)> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut t = 1_403_636_579_763_555_584i64;
        (0..n)
            .map(|_| {
                t += rng.random_range(1..100_000_000);
                let axis = Vector3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                );
                let q = UnitQuaternion::from_scaled_axis(axis * 2.0);
                let tr = Vector3::new(
                    rng.random_range(-10.0..10.0),
                    rng.random_range(-10.0..10.0),
                    rng.random_range(-10.0..10.0),
                );
                (t, Se3::new(q, tr))
            })
            .collect()
    }

    #[test]
    fn round_trip_ns_exact_and_pose_to_rounding() {
        let poses = random_poses(50, 7);
        let mut out = Vec::new();
        write_tum_ns(&mut out, &poses).unwrap();
        let text = String::from_utf8(out).unwrap();
        assert_eq!(text.lines().count(), 50);
        let back = parse(&text).unwrap();
        assert_eq!(back.len(), poses.len());
        for ((t0, p0), (t1, p1)) in poses.iter().zip(&back) {
            assert_eq!(t0, t1);
            assert_eq!(p0.translation, p1.translation);
            assert!(p0.rotation.angle_to(&p1.rotation) < 1e-12);
        }
        // Atomic file variant + read_tum.
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.txt");
        write_tum_ns_file(&p, &poses).unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap(), text);
        assert_eq!(read_tum(&p).unwrap().len(), 50);
    }

    #[test]
    fn write_tum_line_format() {
        let s = std::f64::consts::FRAC_1_SQRT_2;
        // qw < 0 is written with the opposite sign (same rotation).
        let pose = Se3::from_txyz_qxyzw(&[1.0, -2.5, 0.125, 0.0, 0.0, -s, -s]);
        let mut out = Vec::new();
        write_tum(&mut out, &[(1.5, pose), (2.0000000004, Se3::identity())]).unwrap();
        let text = String::from_utf8(out).unwrap();
        let expected_q = format!("0 0 {s} {s}");
        assert_eq!(
            text,
            format!("1.500000000 1 -2.5 0.125 {expected_q}\n2.000000000 0 0 0 0 0 0 1\n")
        );
        assert!(write_tum(Vec::new(), &[(f64::NAN, pose)]).is_err());
        assert!(write_tum(Vec::new(), &[(1e20, pose)]).is_err());
    }

    #[test]
    fn comments_blank_lines_tabs_crlf() {
        let text = "\u{feff}# timestamp tx ty tz qx qy qz qw\r\n\
                    \r\n\
                    1.000000000\t0 0 0  0 0 0 1\r\n\
                    \t # indented comment\n\
                    2.5 1 2 3 0 0 0.0005 1.0000\n";
        let v = parse(text).unwrap();
        assert_eq!(v.len(), 2);
        assert_eq!(v[0].0, 1_000_000_000);
        assert_eq!(v[1].0, 2_500_000_000);
        assert_eq!(v[1].1.translation, Vector3::new(1.0, 2.0, 3.0));
        // Slightly off-norm quaternion renormalised.
        assert!((v[1].1.rotation.quaternion().norm() - 1.0).abs() < 1e-15);
    }

    fn err(text: &str) -> String {
        parse(text).unwrap_err().to_string()
    }

    #[test]
    fn errors_name_file_and_line() {
        let good = "# header\n1.0 0 0 0 0 0 0 1\n";
        let e = err(&format!("{good}2.0 0 0 0 0 0 1\n"));
        assert!(
            e.contains("traj.txt: line 3") && e.contains("found 7"),
            "{e}"
        );
        let e = err(&format!("{good}2.0 0 0 0 0 0 0 1 9\n"));
        assert!(e.contains("line 3") && e.contains("found 9"), "{e}");
        let e = err(&format!("{good}2.0 0 x 0 0 0 0 1\n"));
        assert!(
            e.contains("line 3") && e.contains("'ty'") && e.contains("'x'"),
            "{e}"
        );
        let e = err(&format!("{good}2.0 0 0 0 0 0 0 inf\n"));
        assert!(e.contains("'qw'"), "{e}");
        let e = err(&format!("{good}two 0 0 0 0 0 0 1\n"));
        assert!(e.contains("line 3") && e.contains("timestamp 'two'"), "{e}");
        let e = err(&format!("{good}2.0 0 0 0 0 0 0 1.01\n"));
        assert!(e.contains("line 3") && e.contains("norm 1.01"), "{e}");
        assert!(matches!(
            parse(&format!("{good}2.0 0 0 0 0 0 0 0.998\n")),
            Err(TrajectoryError::Quaternion { line: 3, .. })
        ));
        let e = err(&format!("{good}\n1.0 0 0 0 0 0 0 1\n"));
        assert!(
            e.contains("line 4") && e.contains("1.000000000 s is not after"),
            "{e}"
        );
        assert!(matches!(
            parse(&format!("{good}0.5 0 0 0 0 0 0 1\n")),
            Err(TrajectoryError::NotIncreasing {
                line: 3,
                ns: 500_000_000,
                previous_ns: 1_000_000_000,
                ..
            })
        ));
        // Through the crate error the message is unchanged.
        let top: crate::Error = parse("1 0 0 0 0 0 0\n").unwrap_err().into();
        assert!(top.to_string().starts_with("traj.txt: line 1"), "{top}");
    }

    #[test]
    fn read_tum_io_and_text_errors() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("none.txt");
        let e = read_tum(&missing).unwrap_err();
        assert!(matches!(e, TrajectoryError::Io { .. }));
        assert!(e.to_string().contains("none.txt"));
        let p = dir.path().join("bin.txt");
        std::fs::write(&p, b"1.0 0 0 0 0 0 0 1\n\xff\xfe\n").unwrap();
        assert!(matches!(
            read_tum(&p),
            Err(TrajectoryError::BadText { line: 2, .. })
        ));
    }
}
