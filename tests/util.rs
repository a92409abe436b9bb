//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Output;

use assert_cmd::Command;

/// A `pvfusion` command with quiet progress and a fixed thread count.
pub fn pvfusion() -> Command {
    let mut c = Command::cargo_bin("pvfusion").expect("binary built");
    c.env_remove("RUST_LOG");
    c
}

/// The folder of committed fixtures.
pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures")
}

/// stderr of a finished command as text.
pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// stdout of a finished command as text.
pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

use pvfusion::geom::Se3;
use pvfusion::io::frontend::{write_export, FrontendExport, WriteOptions};

/// The cam0 timestamps of the mini EuRoC fixture (fixtures/euroc/mini).
pub const MINI_STAMPS: [i64; 3] = [
    1403636579763555584,
    1403636579813555456,
    1403636579863555584,
];

/// Copies the mini EuRoC fixture into a fresh temporary folder and returns it.
pub fn mini_dataset() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    copy_dir(&fixtures().join("euroc/mini"), dir.path());
    dir
}

/// Copies a folder tree (files and sub-folders) into `to`, creating it.
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), target).unwrap();
        }
    }
}

/// A small valid export of 3 keyframes on a 2 × 3 coarse grid, stamped like the mini
/// fixture's images, with edges 0↔1 and 1↔2.
pub fn small_export() -> FrontendExport {
    let (n, h, w) = (3usize, 2usize, 3usize);
    let ii = vec![0, 1, 1, 2];
    let jj = vec![1, 0, 2, 1];
    let e = ii.len();
    let mut target = Vec::with_capacity(e * h * w * 2);
    for _ in 0..e {
        for v in 0..h {
            for u in 0..w {
                target.push(u as f32 + 0.1);
                target.push(v as f32 - 0.1);
            }
        }
    }
    FrontendExport {
        metadata: Default::default(),
        n,
        e,
        h,
        w,
        poses: (0..n)
            .map(|k| Se3::from_txyz_qxyzw(&[0.1 * k as f64, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]))
            .collect(),
        disps: vec![1.0; n * h * w],
        intrinsics: [2.0, 2.0, 1.0, 0.5],
        image_size: [8 * h, 8 * w],
        timestamps: MINI_STAMPS.to_vec(),
        ii,
        jj,
        target,
        weight: vec![0.5; e * h * w * 2],
        damping: None,
        upmask: None,
    }
}

/// Writes `export` to `path` with the default options for its extension.
pub fn write(path: &Path, export: &FrontendExport) {
    write_export(path, export, &WriteOptions::for_path(path)).unwrap();
}

/// Writes synth `tiny` (seed 5) into `dir/seq` through the binary and returns that folder.
pub fn synth_tiny(dir: &Path) -> PathBuf {
    let seq = dir.join("seq");
    let o = pvfusion()
        .args(["-q", "synth", "--preset", "tiny", "--seed", "5", "--out"])
        .arg(&seq)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    seq
}

/// Reconstructs `seq` into `out` with `extra` options through the binary (`-q`), requires
/// success and a non-empty mesh, and returns the report.
pub fn reconstruct_ok(seq: &Path, out: &Path, extra: &[&str]) -> serde_json::Value {
    let o = pvfusion()
        .arg("-q")
        .arg("reconstruct")
        .arg(seq)
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let mesh = pvfusion::io::ply::read_ply(&out.join("mesh.ply")).unwrap();
    assert!(!mesh.faces.is_empty(), "empty mesh");
    serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap()
}

/// Reconstructs `seq` into `out` through the binary, not quiet, requires success and returns
/// what it wrote on stderr (its warnings).
pub fn reconstruct_warnings(seq: &Path, out: &Path) -> String {
    let o = pvfusion()
        .arg("reconstruct")
        .arg(seq)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(0), "{err}");
    err
}

/// The faults of `kind` in a report.
pub fn faults_of<'a>(r: &'a serde_json::Value, kind: &str) -> Vec<&'a serde_json::Value> {
    r["faults"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|f| f["kind"] == kind)
        .collect()
}
