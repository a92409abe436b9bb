//! The malformed-input catalogue (issue 8): every reader, through the binary.
//!
//! Each case builds a fresh scene (the mini EuRoC dataset with a valid export, meshes, a
//! trajectory, a volume, and an output folder holding a previous run's files), breaks one
//! input, runs one subcommand and asserts:
//!
//! * exit code 2;
//! * stderr is exactly one line (after trimming) that names the broken file and contains
//!   the expected field / offset / fault substrings;
//! * no `panicked` text;
//! * the output folder is byte-for-byte what it was before (no file created, changed or
//!   removed).
//!
//! The tests are table-driven, one per reader family; each runs all its cases and reports
//! every failing case at once.

use std::collections::BTreeMap;
use std::ffi::OsString;
use std::path::{Path, PathBuf};

use pvfusion::geom::Se3;
use pvfusion::io::frontend::{open_source, write_export, WriteOptions};
use pvfusion::io::safetensors::{Dtype, SafeTensorsWriter, TensorSpec};
use pvfusion::io::trajectory::write_tum_ns_file;
use pvfusion::mesh::TriMesh;

use crate::util::{
    copy_dir, faults_of, mini_dataset, pvfusion, reconstruct_ok, small_export, stderr, synth_tiny,
    MINI_STAMPS,
};

// ---------------------------------------------------------------------------------------
// The scene
// ---------------------------------------------------------------------------------------

/// A temporary folder holding every input of every subcommand, all valid:
///
/// * `ds/`: the mini EuRoC dataset, with `ds/frontend.safetensors` and `ds/frontend.npz`
///   (the small export);
/// * `est.ply`, `gt.ply`, `est.obj`: a unit square (two triangles) as mesh and cloud;
/// * `traj.txt`: a TUM trajectory at the mini stamps;
/// * `volume.safetensors`: a small TSDF volume;
/// * `out/`: the output folder, holding a previous run's files (sentinel bytes).
pub struct Scene {
    dir: tempfile::TempDir,
}

/// Files of the previous run in `out/` (their bytes must survive every failed run).
const PREVIOUS_RUN: [&str; 6] = [
    "mesh.ply",
    "mesh.obj",
    "volume.safetensors",
    "trajectory.txt",
    "report.json",
    "r.json",
];

impl Scene {
    pub fn new() -> Scene {
        let dir = tempfile::tempdir().unwrap();
        let ds = mini_dataset();
        copy_dir(ds.path(), &dir.path().join("ds"));
        let s = Scene { dir };
        let x = small_export();
        write_export(
            &s.p("ds/frontend.safetensors"),
            &x,
            &WriteOptions::for_path(Path::new("x.safetensors")),
        )
        .unwrap();
        write_export(
            &s.p("ds/frontend.npz"),
            &x,
            &WriteOptions::for_path(Path::new("x.npz")),
        )
        .unwrap();
        let square = TriMesh {
            positions: vec![
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [1.0, 1.0, 0.0],
                [0.0, 1.0, 0.0],
            ],
            faces: vec![[0, 1, 2], [0, 2, 3]],
            ..Default::default()
        };
        use pvfusion::io::ply::{write_ply_file, PlyFormat};
        write_ply_file(&s.p("est.ply"), &square, PlyFormat::BinaryLittleEndian).unwrap();
        write_ply_file(&s.p("gt.ply"), &square, PlyFormat::Ascii).unwrap();
        pvfusion::io::obj::write_obj_file(&s.p("est.obj"), &square).unwrap();
        let traj: Vec<(i64, Se3)> = MINI_STAMPS
            .iter()
            .enumerate()
            .map(|(k, t)| {
                (
                    *t,
                    Se3::from_txyz_qxyzw(&[
                        0.1 * k as f64,
                        0.02 * (k * k) as f64,
                        0.0,
                        0.0,
                        0.0,
                        0.0,
                        1.0,
                    ]),
                )
            })
            .collect();
        write_tum_ns_file(&s.p("traj.txt"), &traj).unwrap();
        small_volume(&s.p("volume.safetensors"));
        std::fs::create_dir_all(s.p("out")).unwrap();
        for name in PREVIOUS_RUN {
            std::fs::write(
                s.p("out").join(name),
                format!("previous run's {name}\n").as_bytes(),
            )
            .unwrap();
        }
        s
    }

    /// A path inside the scene.
    pub fn p(&self, rel: &str) -> PathBuf {
        self.dir.path().join(rel)
    }
}

/// A 2 × 2 × 1-block volume holding the plane z = 0.2 (voxel 5 cm).
pub fn small_volume(path: &Path) {
    use pvfusion::tsdf::{Block, Volume, VolumeParams};
    let s = 0.05f64;
    let mut v = Volume::new(VolumeParams::new(s, 0.2)).unwrap();
    for bx in 0..2 {
        for by in 0..2 {
            let i = v.insert_block([bx, by, 0]);
            let blk = v.block_mut(i).unwrap();
            for lz in 0..8 {
                for ly in 0..8 {
                    for lx in 0..8 {
                        let k = Block::index(lx, ly, lz);
                        blk.sdf[k] = ((lz as f64 * s) - 0.2).clamp(-0.2, 0.2) as f32;
                        blk.weight[k] = 10.0;
                        blk.q[k] = 0.01;
                    }
                }
            }
        }
    }
    v.write_safetensors(path).unwrap();
}

/// Every file below `dir` (relative name → bytes).
pub fn snapshot(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    fn walk(root: &Path, d: &Path, out: &mut BTreeMap<PathBuf, Vec<u8>>) {
        let Ok(rd) = std::fs::read_dir(d) else {
            return;
        };
        for e in rd.flatten() {
            let p = e.path();
            let rel = p.strip_prefix(root).unwrap().to_path_buf();
            if p.is_dir() {
                out.insert(rel.join(""), Vec::new());
                walk(root, &p, out);
            } else {
                out.insert(rel, std::fs::read(&p).unwrap_or_default());
            }
        }
    }
    let mut m = BTreeMap::new();
    walk(dir, dir, &mut m);
    m
}

// ---------------------------------------------------------------------------------------
// Corruption helpers
// ---------------------------------------------------------------------------------------

/// One tensor of a container, raw.
#[derive(Clone)]
pub struct Raw {
    pub name: String,
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub bytes: Vec<u8>,
}

/// The metadata and tensors of a container, raw.
pub fn raw_tensors(path: &Path) -> (BTreeMap<String, String>, Vec<Raw>) {
    let src = open_source(path).unwrap();
    let meta = src.metadata().clone();
    let mut v = Vec::new();
    for name in src.names() {
        let t = src.view(name).unwrap().unwrap();
        v.push(Raw {
            name: name.to_string(),
            dtype: t.dtype(),
            shape: t.shape().to_vec(),
            bytes: t.bytes().to_vec(),
        });
    }
    (meta, v)
}

/// Writes raw tensors as safetensors or npz (by `path`'s extension), without validation.
pub fn write_raw(path: &Path, meta: &BTreeMap<String, String>, tensors: &[Raw]) {
    let specs: Vec<TensorSpec> = tensors
        .iter()
        .map(|t| TensorSpec::new(t.name.clone(), t.dtype, &t.shape))
        .collect();
    let fill = |i: usize,
                sink: &mut pvfusion::io::safetensors::TensorSink<'_>|
     -> Result<(), pvfusion::io::safetensors::ContainerError> {
        sink.write_raw(&tensors[i].bytes)
    };
    if path.extension().is_some_and(|e| e == "npz") {
        pvfusion::io::npz::write_npz(path, meta, &specs, fill).unwrap();
    } else {
        SafeTensorsWriter::new(meta.clone(), specs)
            .write(path, fill)
            .unwrap();
    }
}

/// Rewrites the container at `path` after `edit` changed its metadata or tensors.
pub fn edit_raw(path: &Path, edit: impl FnOnce(&mut BTreeMap<String, String>, &mut Vec<Raw>)) {
    let (mut meta, mut t) = raw_tensors(path);
    edit(&mut meta, &mut t);
    write_raw(path, &meta, &t);
}

/// The tensor named `name`.
pub fn tensor<'a>(t: &'a mut [Raw], name: &str) -> &'a mut Raw {
    t.iter_mut().find(|r| r.name == name).unwrap()
}

/// Overwrites element `i` of an F32 tensor.
pub fn set_f32(t: &mut Raw, i: usize, v: f32) {
    assert_eq!(t.dtype, Dtype::F32, "{}", t.name);
    t.bytes[4 * i..4 * i + 4].copy_from_slice(&v.to_le_bytes());
}

/// Overwrites element `i` of an I64/I32 tensor.
pub fn set_int(t: &mut Raw, i: usize, v: i64) {
    match t.dtype {
        Dtype::I64 => t.bytes[8 * i..8 * i + 8].copy_from_slice(&v.to_le_bytes()),
        Dtype::I32 => t.bytes[4 * i..4 * i + 4].copy_from_slice(&(v as i32).to_le_bytes()),
        d => panic!("{}: {d} is not an integer dtype", t.name),
    }
}

/// Overwrites element `i` of an F64 tensor.
pub fn set_f64(t: &mut Raw, i: usize, v: f64) {
    assert_eq!(t.dtype, Dtype::F64, "{}", t.name);
    t.bytes[8 * i..8 * i + 8].copy_from_slice(&v.to_le_bytes());
}

/// Rewrites the JSON header of a safetensors file (data section kept as is).
pub fn edit_st_header(path: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    let bytes = std::fs::read(path).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut v: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    edit(&mut v);
    let json = serde_json::to_vec(&v).unwrap();
    let mut out = (json.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&json);
    out.extend_from_slice(&bytes[8 + n..]);
    std::fs::write(path, out).unwrap();
}

/// Keeps the first `num/den` of a file's bytes.
pub fn truncate(path: &Path, num: usize, den: usize) {
    let b = std::fs::read(path).unwrap();
    std::fs::write(path, &b[..b.len() * num / den]).unwrap();
}

/// Replaces a file by a folder of the same name.
pub fn make_dir(path: &Path) {
    if path.is_file() {
        std::fs::remove_file(path).unwrap();
    }
    std::fs::create_dir_all(path.join("inside")).unwrap();
}

/// Replaces the text `from` by `to` in a text file (which must contain it).
pub fn replace(path: &Path, from: &str, to: &str) {
    let t = std::fs::read_to_string(path).unwrap();
    assert!(t.contains(from), "{}: no {from:?}", path.display());
    std::fs::write(path, t.replacen(from, to, 1)).unwrap();
}

// ---------------------------------------------------------------------------------------
// Cases
// ---------------------------------------------------------------------------------------

/// The subcommand a case runs (paths relative to the scene).
#[derive(Clone, Copy)]
pub enum Cmd {
    /// `reconstruct ds --frontend FILE --out out`.
    Reconstruct(&'static str),
    /// `check ds --frontend FILE`.
    Check(&'static str),
    /// `evaluate EST --gt GT --align none --json out/r.json`.
    Evaluate(&'static str, &'static str),
    /// `evaluate est.ply --gt gt.ply --trajectory FILE --dataset ds --json out/r.json`.
    EvaluateTrajectory(&'static str),
    /// `remesh VOLUME -o out/mesh.ply`.
    Remesh(&'static str),
    /// `evaluate --sweep VOLUME --gt gt.ply --align none --bounds inf --out out`.
    Sweep(&'static str),
}

impl Cmd {
    fn args(self, s: &Scene) -> Vec<OsString> {
        let p = |r: &str| s.p(r).into_os_string();
        let o = |x: &str| OsString::from(x);
        match self {
            Cmd::Reconstruct(f) => vec![
                o("reconstruct"),
                p("ds"),
                o("--frontend"),
                p(f),
                o("--out"),
                p("out"),
            ],
            Cmd::Check(f) => vec![o("check"), p("ds"), o("--frontend"), p(f)],
            Cmd::Evaluate(est, gt) => vec![
                o("evaluate"),
                p(est),
                o("--gt"),
                p(gt),
                o("--align"),
                o("none"),
                o("--json"),
                p("out/r.json"),
            ],
            Cmd::EvaluateTrajectory(t) => vec![
                o("evaluate"),
                p("est.ply"),
                o("--gt"),
                p("gt.ply"),
                o("--trajectory"),
                p(t),
                o("--dataset"),
                p("ds"),
                o("--json"),
                p("out/r.json"),
            ],
            Cmd::Remesh(v) => vec![o("remesh"), p(v), o("-o"), p("out/mesh.ply")],
            Cmd::Sweep(v) => vec![
                o("evaluate"),
                o("--sweep"),
                p(v),
                o("--gt"),
                p("gt.ply"),
                o("--align"),
                o("none"),
                o("--bounds"),
                o("inf"),
                o("--out"),
                p("out"),
            ],
        }
    }
}

/// One malformed input.
pub struct Case {
    /// Short name, for the failure report.
    pub name: &'static str,
    /// Breaks one file of a valid scene.
    pub corrupt: fn(&Scene),
    /// The run.
    pub cmd: Cmd,
    /// Substrings the one error line must contain (the first is the broken file's name).
    pub expect: &'static [&'static str],
}

/// Runs one case; `Err` describes every way it failed.
fn run_case(c: &Case) -> Result<(), String> {
    let s = Scene::new();
    (c.corrupt)(&s);
    let before = snapshot(&s.p("out"));
    let o = pvfusion()
        .args(c.cmd.args(&s))
        .output()
        .map_err(|e| format!("cannot run: {e}"))?;
    let err = stderr(&o);
    let after = snapshot(&s.p("out"));
    if std::env::var_os("PVFUSION_CATALOGUE_PRINT").is_some() {
        eprintln!("[{}] {}", c.name, err.trim());
    }
    let mut faults = Vec::new();
    if o.status.code() != Some(2) {
        faults.push(format!("exit code {:?}, expected 2", o.status.code()));
    }
    let trimmed = err.trim();
    if trimmed.lines().count() != 1 {
        faults.push(format!("{} stderr lines", trimmed.lines().count()));
    }
    if !trimmed.starts_with("error: ") {
        faults.push("stderr does not start with `error: `".into());
    }
    if err.contains("panicked") || err.contains("RUST_BACKTRACE") {
        faults.push("panicked".into());
    }
    for e in c.expect {
        if !trimmed.contains(e) {
            faults.push(format!("missing {e:?}"));
        }
    }
    if before != after {
        let changed: Vec<_> = before
            .keys()
            .chain(after.keys())
            .filter(|k| before.get(*k) != after.get(*k))
            .collect();
        faults.push(format!("output folder changed: {changed:?}"));
    }
    if faults.is_empty() {
        Ok(())
    } else {
        Err(format!("{}\n    stderr: {trimmed}", faults.join("; ")))
    }
}

/// Runs every case and panics with the list of all failures.
pub fn run_catalogue(family: &str, cases: &[Case]) {
    let failures: Vec<String> = cases
        .iter()
        .filter_map(|c| run_case(c).err().map(|e| format!("  [{}] {e}", c.name)))
        .collect();
    assert!(
        failures.is_empty(),
        "{family}: {} of {} cases failed:\n{}",
        failures.len(),
        cases.len(),
        failures.join("\n")
    );
}

// ---------------------------------------------------------------------------------------
// Front-end export: safetensors
// ---------------------------------------------------------------------------------------

const ST: &str = "ds/frontend.safetensors";
const NPZ: &str = "ds/frontend.npz";

fn st(s: &Scene) -> PathBuf {
    s.p(ST)
}

fn npz(s: &Scene) -> PathBuf {
    s.p(NPZ)
}

const RECON_ST: Cmd = Cmd::Reconstruct(ST);
const RECON_NPZ: Cmd = Cmd::Reconstruct(NPZ);

#[test]
fn catalogue_export_safetensors() {
    let cases = [
        Case {
            name: "empty file",
            corrupt: |s| std::fs::write(st(s), b"").unwrap(),
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "too short"],
        },
        Case {
            name: "truncated inside the header length",
            corrupt: |s| std::fs::write(st(s), [7u8, 0, 0]).unwrap(),
            cmd: RECON_ST,
            expect: &["frontend.safetensors"],
        },
        Case {
            name: "truncated in the data",
            corrupt: |s| truncate(&st(s), 3, 4),
            cmd: RECON_ST,
            expect: &["frontend.safetensors"],
        },
        Case {
            name: "truncated in the header",
            corrupt: |s| std::fs::write(st(s), &std::fs::read(st(s)).unwrap()[..40]).unwrap(),
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "header"],
        },
        Case {
            name: "header length claims 2^60 bytes",
            corrupt: |s| {
                let mut b = std::fs::read(st(s)).unwrap();
                b[..8].copy_from_slice(&(1u64 << 60).to_le_bytes());
                std::fs::write(st(s), b).unwrap();
            },
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "header claims"],
        },
        Case {
            name: "wrong magic (a PNG renamed)",
            corrupt: |s| {
                std::fs::copy(s.p("ds/mav0/cam0/data/1403636579763555584.png"), st(s)).unwrap();
            },
            cmd: RECON_ST,
            expect: &["frontend.safetensors"],
        },
        Case {
            name: "header is not JSON",
            corrupt: |s| {
                let mut b = 16u64.to_le_bytes().to_vec();
                b.extend_from_slice(b"{\"poses\": [1, 2");
                b.push(b' ');
                b.extend_from_slice(&[0u8; 64]);
                std::fs::write(st(s), b).unwrap();
            },
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "malformed header"],
        },
        Case {
            name: "data offsets past the end",
            corrupt: |s| {
                edit_st_header(&st(s), |v| {
                    v["weight"]["data_offsets"][1] = serde_json::json!(1u64 << 40);
                })
            },
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "'weight'"],
        },
        Case {
            name: "shape claims 2^40 poses",
            corrupt: |s| {
                edit_st_header(&st(s), |v| {
                    v["poses"]["shape"] = serde_json::json!([1u64 << 40, 7]);
                })
            },
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "'poses'"],
        },
        Case {
            name: "shape whose byte size overflows",
            corrupt: |s| {
                edit_st_header(&st(s), |v| {
                    v["target"]["shape"] = serde_json::json!([u64::MAX, u64::MAX, 2, 2]);
                })
            },
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "'target'"],
        },
        Case {
            name: "unknown dtype",
            corrupt: |s| edit_st_header(&st(s), |v| v["disps"]["dtype"] = serde_json::json!("Q7")),
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "'disps'", "Q7"],
        },
        Case {
            name: "wrong dtype (disps F64)",
            corrupt: |s| {
                edit_raw(&st(s), |_, t| {
                    let d = tensor(t, "disps");
                    let v: Vec<u8> = d
                        .bytes
                        .chunks(4)
                        .flat_map(|c| {
                            (f32::from_le_bytes(c.try_into().unwrap()) as f64).to_le_bytes()
                        })
                        .collect();
                    d.dtype = Dtype::F64;
                    d.bytes = v;
                })
            },
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "'disps'", "F64"],
        },
        Case {
            name: "wrong rank (poses flat)",
            corrupt: |s| edit_raw(&st(s), |_, t| tensor(t, "poses").shape = vec![21]),
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "'poses'", "rank"],
        },
        Case {
            name: "shapes disagree (weight has 3 edges)",
            corrupt: |s| {
                edit_raw(&st(s), |_, t| {
                    let w = tensor(t, "weight");
                    w.shape[0] = 3;
                    let keep = w.bytes.len() * 3 / 4;
                    w.bytes.truncate(keep);
                })
            },
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "'weight'"],
        },
        Case {
            name: "image_size is not 8 × the coarse grid",
            corrupt: |s| {
                edit_raw(&st(s), |_, t| {
                    let i = tensor(t, "image_size");
                    set_int(i, 0, 17);
                })
            },
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "'image_size'"],
        },
        Case {
            name: "missing tensor",
            corrupt: |s| edit_raw(&st(s), |_, t| t.retain(|r| r.name != "target")),
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "missing", "'target'"],
        },
        Case {
            name: "missing metadata key",
            corrupt: |s| {
                edit_raw(&st(s), |m, _| {
                    m.remove("format");
                })
            },
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "'format'"],
        },
        Case {
            name: "unknown version",
            corrupt: |s| {
                edit_raw(&st(s), |m, _| {
                    m.insert("version".into(), "9".into());
                })
            },
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "version", "'9'"],
        },
        Case {
            name: "ii out of range",
            corrupt: |s| edit_raw(&st(s), |_, t| set_int(tensor(t, "ii"), 2, 3)),
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "'ii'", "edge 2"],
        },
        Case {
            name: "jj negative",
            corrupt: |s| edit_raw(&st(s), |_, t| set_int(tensor(t, "jj"), 1, -1)),
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "'jj'", "edge 1"],
        },
        Case {
            name: "self-edge",
            corrupt: |s| edit_raw(&st(s), |_, t| set_int(tensor(t, "jj"), 0, 0)),
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "self-edge", "edge 0"],
        },
        Case {
            name: "NaN inverse depth",
            corrupt: |s| edit_raw(&st(s), |_, t| set_f32(tensor(t, "disps"), 4, f32::NAN)),
            cmd: RECON_ST,
            expect: &[
                "frontend.safetensors",
                "'disps'",
                "non-finite",
                "keyframe 0",
            ],
        },
        Case {
            name: "+Inf flow target",
            corrupt: |s| {
                edit_raw(&st(s), |_, t| {
                    set_f32(tensor(t, "target"), 13, f32::INFINITY)
                })
            },
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "'target'", "non-finite", "edge 1"],
        },
        Case {
            name: "zero inverse depth",
            corrupt: |s| edit_raw(&st(s), |_, t| set_f32(tensor(t, "disps"), 7, 0.0)),
            cmd: RECON_ST,
            expect: &[
                "frontend.safetensors",
                "'disps'",
                "non-positive",
                "keyframe 1",
            ],
        },
        Case {
            name: "negative inverse depth",
            corrupt: |s| edit_raw(&st(s), |_, t| set_f32(tensor(t, "disps"), 17, -0.5)),
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "'disps'", "-0.5", "keyframe 2"],
        },
        Case {
            name: "weight above 1",
            corrupt: |s| edit_raw(&st(s), |_, t| set_f32(tensor(t, "weight"), 3, 1.5)),
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "'weight'", "1.5"],
        },
        Case {
            name: "NaN pose",
            corrupt: |s| edit_raw(&st(s), |_, t| set_f64(tensor(t, "poses"), 8, f64::NAN)),
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "'poses'", "non-finite"],
        },
        Case {
            name: "quaternion far from unit",
            corrupt: |s| edit_raw(&st(s), |_, t| set_f64(tensor(t, "poses"), 13, 2.0)),
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "quaternion", "keyframe 1"],
        },
        Case {
            name: "duplicate timestamps",
            corrupt: |s| {
                edit_raw(&st(s), |_, t| {
                    set_int(tensor(t, "timestamps"), 2, MINI_STAMPS[1])
                })
            },
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "'timestamps'", "keyframe 2"],
        },
        Case {
            name: "decreasing timestamps",
            corrupt: |s| {
                edit_raw(&st(s), |_, t| {
                    set_int(tensor(t, "timestamps"), 1, MINI_STAMPS[0] - 5)
                })
            },
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "'timestamps'", "keyframe 1"],
        },
        Case {
            name: "two cameras in [N, 4] intrinsics",
            corrupt: |s| {
                edit_raw(&st(s), |_, t| {
                    let k = tensor(t, "intrinsics");
                    let one = k.bytes.clone();
                    let mut rows = [one.clone(), one.clone(), one].concat();
                    let n = k.dtype.size();
                    // Row 2, fx doubled.
                    let at = 8 * n;
                    match k.dtype {
                        Dtype::F32 => rows[at..at + 4].copy_from_slice(&4.0f32.to_le_bytes()),
                        _ => rows[at..at + 8].copy_from_slice(&4.0f64.to_le_bytes()),
                    }
                    k.shape = vec![3, 4];
                    k.bytes = rows;
                })
            },
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "'intrinsics'", "row 2"],
        },
        Case {
            // Before: the auto voxel size was refused as if the user had passed it
            // ("--voxel-size 1.3e29: larger than the median depth").
            name: "a focal length of 1e-30 coarse pixels",
            corrupt: |s| {
                edit_raw(&st(s), |_, t| {
                    let k = tensor(t, "intrinsics");
                    let n = k.dtype.size();
                    for at in [0, n] {
                        match k.dtype {
                            Dtype::F32 => {
                                k.bytes[at..at + 4].copy_from_slice(&1e-30f32.to_le_bytes())
                            }
                            _ => k.bytes[at..at + 8].copy_from_slice(&1e-30f64.to_le_bytes()),
                        }
                    }
                })
            },
            cmd: RECON_ST,
            expect: &["the export's intrinsics", "no voxel size fits"],
        },
        Case {
            name: "upmask of the wrong shape",
            corrupt: |s| {
                edit_raw(&st(s), |_, t| {
                    t.push(Raw {
                        name: "upmask".into(),
                        dtype: Dtype::F32,
                        shape: vec![3, 64, 2, 3],
                        bytes: vec![0; 3 * 64 * 6 * 4],
                    })
                })
            },
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "'upmask'"],
        },
        Case {
            name: "export missing",
            corrupt: |s| std::fs::remove_file(st(s)).unwrap(),
            cmd: RECON_ST,
            expect: &["frontend.safetensors: not found (given by --frontend)"],
        },
        Case {
            name: "a folder where the export should be",
            corrupt: |s| make_dir(&st(s)),
            cmd: RECON_ST,
            expect: &["frontend.safetensors: is a folder", "(given by --frontend)"],
        },
        Case {
            name: "a tensor named twice in the header (an invalid first entry)",
            corrupt: |s| {
                let b = std::fs::read(st(s)).unwrap();
                let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
                let header = std::str::from_utf8(&b[8..8 + n]).unwrap().trim_end();
                let dup = r#"{"poses":{"dtype":"I32","shape":[1],"data_offsets":[0,4]},"#;
                let json = format!("{dup}{}", &header[1..]);
                let mut out = (json.len() as u64).to_le_bytes().to_vec();
                out.extend_from_slice(json.as_bytes());
                out.extend_from_slice(&b[8 + n..]);
                std::fs::write(st(s), out).unwrap();
            },
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "tensor 'poses': appears twice"],
        },
        Case {
            name: "two tensors read from the same bytes",
            corrupt: |s| {
                edit_st_header(&st(s), |v| {
                    v["jj"]["data_offsets"] = v["ii"]["data_offsets"].clone();
                })
            },
            cmd: RECON_ST,
            expect: &["frontend.safetensors", "tensors 'ii' and 'jj' overlap"],
        },
        Case {
            name: "bytes after the last tensor",
            corrupt: |s| {
                let mut b = std::fs::read(st(s)).unwrap();
                b.extend_from_slice(b"GARBAGE");
                std::fs::write(st(s), b).unwrap();
            },
            cmd: RECON_ST,
            expect: &[
                "frontend.safetensors",
                "after the last tensor",
                "belong to no tensor",
            ],
        },
        Case {
            name: "check: NaN inverse depth",
            corrupt: |s| edit_raw(&st(s), |_, t| set_f32(tensor(t, "disps"), 0, f32::NAN)),
            cmd: Cmd::Check(ST),
            expect: &["frontend.safetensors", "'disps'", "non-finite"],
        },
    ];
    run_catalogue("export (safetensors)", &cases);
}

// ---------------------------------------------------------------------------------------
// Front-end export: npz
// ---------------------------------------------------------------------------------------

#[test]
fn catalogue_export_npz() {
    let cases = [
        Case {
            name: "empty file",
            corrupt: |s| std::fs::write(npz(s), b"").unwrap(),
            cmd: RECON_NPZ,
            expect: &["frontend.npz"],
        },
        Case {
            name: "truncated (central directory lost)",
            corrupt: |s| truncate(&npz(s), 1, 2),
            cmd: RECON_NPZ,
            expect: &["frontend.npz"],
        },
        Case {
            name: "wrong magic",
            corrupt: |s| std::fs::write(npz(s), b"this is not a zip archive at all\n").unwrap(),
            cmd: RECON_NPZ,
            expect: &["frontend.npz"],
        },
        Case {
            name: "npy magic broken inside the archive",
            corrupt: |s| {
                let mut b = std::fs::read(npz(s)).unwrap();
                // Every stored .npy entry starts with \x93NUMPY: break them all.
                let pat = b"\x93NUMPY";
                let mut i = 0;
                while i + pat.len() <= b.len() {
                    if &b[i..i + pat.len()] == pat {
                        b[i + 1] = b'X';
                    }
                    i += 1;
                }
                std::fs::write(npz(s), b).unwrap();
            },
            cmd: RECON_NPZ,
            expect: &["frontend.npz"],
        },
        Case {
            name: "npy header claims 2^40 poses",
            corrupt: |s| {
                let mut b = std::fs::read(npz(s)).unwrap();
                let from = b"'shape': (3, 7)";
                let to = b"'shape': (1099511627776, 7)";
                let i = b
                    .windows(from.len())
                    .position(|w| w == from)
                    .expect("poses header");
                // Same length: overwrite spaces of the header padding after the dict.
                let mut nb = b[..i].to_vec();
                nb.extend_from_slice(to);
                let rest = &b[i + from.len()..];
                let close = rest.iter().position(|&c| c == b'}').unwrap();
                nb.extend_from_slice(&rest[..=close]);
                let pad = to.len() - from.len();
                let tail = &rest[close + 1..];
                let spaces = tail.iter().take_while(|&&c| c == b' ').count();
                assert!(spaces >= pad);
                nb.extend_from_slice(&tail[pad..]);
                b = nb;
                std::fs::write(npz(s), b).unwrap();
            },
            cmd: RECON_NPZ,
            expect: &["frontend.npz", "poses"],
        },
        Case {
            name: "a flipped bit in a STORED entry (zip CRC-32)",
            corrupt: |s| {
                let mut b = std::fs::read(npz(s)).unwrap();
                let find = |b: &[u8], pat: &[u8], from: usize| {
                    from + b[from..].windows(pat.len()).position(|w| w == pat).unwrap()
                };
                let name = find(&b, b"disps.npy", 0);
                let preamble = find(&b, b"\x93NUMPY", name);
                let data = find(&b, b"\n", preamble + 10) + 1;
                b[data + 5] ^= 0x10;
                std::fs::write(npz(s), b).unwrap();
            },
            cmd: RECON_NPZ,
            expect: &["frontend.npz", "tensor 'disps': CRC-32 mismatch", "damaged"],
        },
        Case {
            name: "a safetensors file named .npz",
            corrupt: |s| std::fs::copy(st(s), npz(s)).map(|_| ()).unwrap(),
            cmd: RECON_NPZ,
            expect: &[
                "frontend.npz",
                "safetensors container",
                "name it .safetensors",
            ],
        },
        Case {
            name: "NaN inverse depth",
            corrupt: |s| edit_raw(&npz(s), |_, t| set_f32(tensor(t, "disps"), 1, f32::NAN)),
            cmd: RECON_NPZ,
            expect: &["frontend.npz", "'disps'", "non-finite"],
        },
        Case {
            name: "weight negative",
            corrupt: |s| edit_raw(&npz(s), |_, t| set_f32(tensor(t, "weight"), 0, -0.25)),
            cmd: RECON_NPZ,
            expect: &["frontend.npz", "'weight'", "-0.25"],
        },
        Case {
            name: "ii out of range",
            corrupt: |s| edit_raw(&npz(s), |_, t| set_int(tensor(t, "ii"), 3, 7)),
            cmd: RECON_NPZ,
            expect: &["frontend.npz", "'ii'", "edge 3"],
        },
        Case {
            name: "wrong dtype (timestamps F64)",
            corrupt: |s| {
                edit_raw(&npz(s), |_, t| {
                    let r = tensor(t, "timestamps");
                    r.dtype = Dtype::F64;
                })
            },
            cmd: RECON_NPZ,
            expect: &["frontend.npz", "'timestamps'", "F64"],
        },
        Case {
            name: "missing tensor",
            corrupt: |s| edit_raw(&npz(s), |_, t| t.retain(|r| r.name != "poses")),
            cmd: RECON_NPZ,
            expect: &["frontend.npz", "'poses'"],
        },
        Case {
            name: "a folder where the export should be",
            corrupt: |s| make_dir(&npz(s)),
            cmd: RECON_NPZ,
            expect: &["frontend.npz", "folder"],
        },
    ];
    run_catalogue("export (npz)", &cases);
}

// ---------------------------------------------------------------------------------------
// EuRoC: cam0/data.csv, ground truth, sensor.yaml, images
// ---------------------------------------------------------------------------------------

const CSV: &str = "ds/mav0/cam0/data.csv";
const GT: &str = "ds/mav0/state_groundtruth_estimate0/data.csv";
const YAML: &str = "ds/mav0/cam0/sensor.yaml";
const PNG0: &str = "ds/mav0/cam0/data/1403636579763555584.png";

#[test]
fn catalogue_euroc() {
    let cases = [
        // cam0/data.csv
        Case {
            name: "data.csv empty",
            corrupt: |s| std::fs::write(s.p(CSV), b"").unwrap(),
            cmd: RECON_ST,
            expect: &["data.csv", "no image"],
        },
        Case {
            name: "data.csv decreasing timestamps",
            corrupt: |s| replace(&s.p(CSV), "1403636579863555584,", "1403636579700000000,"),
            cmd: RECON_ST,
            expect: &["cam0/data.csv:4:", "increase"],
        },
        Case {
            name: "data.csv duplicate timestamps",
            corrupt: |s| replace(&s.p(CSV), "1403636579813555456,", "1403636579763555584,"),
            cmd: RECON_ST,
            expect: &["cam0/data.csv:3:", "duplicate"],
        },
        Case {
            name: "data.csv timestamp not a number",
            corrupt: |s| replace(&s.p(CSV), "1403636579813555456,", "14036365798x3555456,"),
            cmd: RECON_ST,
            expect: &["cam0/data.csv:3:", "timestamp"],
        },
        Case {
            name: "data.csv three columns",
            corrupt: |s| replace(&s.p(CSV), ".png\r\n", ".png,extra\r\n"),
            cmd: RECON_ST,
            expect: &["cam0/data.csv:2:", "columns"],
        },
        Case {
            name: "data.csv file name escapes the folder",
            corrupt: |s| replace(&s.p(CSV), ",1403636579813555456.png", ",../../x.png"),
            cmd: RECON_ST,
            expect: &["cam0/data.csv:3:", "filename"],
        },
        Case {
            name: "data.csv binary garbage",
            corrupt: |s| std::fs::write(s.p(CSV), [0xffu8, 0xfe, 0x00, 0x81, b'\n']).unwrap(),
            cmd: RECON_ST,
            expect: &["cam0/data.csv"],
        },
        Case {
            name: "data.csv missing",
            corrupt: |s| std::fs::remove_file(s.p(CSV)).unwrap(),
            cmd: RECON_ST,
            expect: &["cam0/data.csv"],
        },
        Case {
            name: "data.csv is a folder",
            corrupt: |s| make_dir(&s.p(CSV)),
            cmd: RECON_ST,
            expect: &["cam0/data.csv"],
        },
        // Ground truth.
        Case {
            name: "ground truth decreasing timestamps",
            corrupt: |s| {
                let p = s.p(GT);
                let t = std::fs::read_to_string(&p).unwrap();
                let mut lines: Vec<&str> = t.lines().collect();
                lines.swap(5, 6);
                std::fs::write(&p, lines.join("\n") + "\n").unwrap();
            },
            cmd: RECON_ST,
            expect: &["state_groundtruth_estimate0/data.csv:7:", "timestamp"],
        },
        Case {
            name: "ground truth NaN position",
            corrupt: |s| replace(&s.p(GT), "4.681000,", "nan,"),
            cmd: RECON_ST,
            expect: &[
                "state_groundtruth_estimate0/data.csv:3:",
                "p_RS_R_x",
                "finite",
            ],
        },
        Case {
            name: "ground truth quaternion not unit",
            corrupt: |s| replace(&s.p(GT), ",0.988584,", ",1.988584,"),
            cmd: RECON_ST,
            expect: &["state_groundtruth_estimate0/data.csv:3:", "q_RS"],
        },
        Case {
            name: "ground truth truncated mid-line",
            corrupt: |s| {
                let p = s.p(GT);
                let t = std::fs::read_to_string(&p).unwrap();
                let cut = t.len() - 40;
                std::fs::write(&p, &t[..cut]).unwrap();
            },
            cmd: RECON_ST,
            expect: &["state_groundtruth_estimate0/data.csv:31:", "columns"],
        },
        Case {
            name: "ground truth is a folder",
            corrupt: |s| make_dir(&s.p(GT)),
            cmd: RECON_ST,
            expect: &["state_groundtruth_estimate0/data.csv"],
        },
        // sensor.yaml
        Case {
            name: "sensor.yaml empty",
            corrupt: |s| std::fs::write(s.p(YAML), b"").unwrap(),
            cmd: RECON_ST,
            expect: &["sensor.yaml"],
        },
        Case {
            name: "sensor.yaml without intrinsics",
            corrupt: |s| {
                replace(
                    &s.p(YAML),
                    "intrinsics: [458.654, 457.296, 367.215, 248.375] #fu, fv, cu, cv\n",
                    "",
                )
            },
            cmd: RECON_ST,
            expect: &["sensor.yaml", "intrinsics"],
        },
        Case {
            name: "sensor.yaml T_BS with 15 values",
            corrupt: |s| replace(&s.p(YAML), "0.0, 0.0, 0.0, 1.0]", "0.0, 0.0, 1.0]"),
            cmd: RECON_ST,
            expect: &["sensor.yaml", "T_BS"],
        },
        Case {
            name: "sensor.yaml NaN focal length",
            corrupt: |s| replace(&s.p(YAML), "458.654,", ".nan,"),
            cmd: RECON_ST,
            expect: &["sensor.yaml", "intrinsics"],
        },
        Case {
            name: "sensor.yaml negative resolution",
            corrupt: |s| replace(&s.p(YAML), "[752, 480]", "[-752, 480]"),
            cmd: RECON_ST,
            expect: &["sensor.yaml", "resolution"],
        },
        Case {
            name: "sensor.yaml huge resolution",
            corrupt: |s| replace(&s.p(YAML), "[752, 480]", "[99999999999, 99999999999]"),
            cmd: RECON_ST,
            expect: &["sensor.yaml", "resolution"],
        },
        Case {
            name: "sensor.yaml binary garbage",
            corrupt: |s| std::fs::write(s.p(YAML), [0x93u8, 0xff, 0x00, 0x01, 0x02]).unwrap(),
            cmd: RECON_ST,
            expect: &["sensor.yaml"],
        },
        Case {
            name: "sensor.yaml is a folder",
            corrupt: |s| make_dir(&s.p(YAML)),
            cmd: RECON_ST,
            expect: &["sensor.yaml"],
        },
        // Images.
        Case {
            name: "png truncated",
            corrupt: |s| truncate(&s.p(PNG0), 1, 2),
            cmd: RECON_ST,
            expect: &["1403636579763555584.png"],
        },
        Case {
            name: "png empty",
            corrupt: |s| std::fs::write(s.p(PNG0), b"").unwrap(),
            cmd: RECON_ST,
            expect: &["1403636579763555584.png"],
        },
        Case {
            name: "png wrong magic",
            corrupt: |s| std::fs::write(s.p(PNG0), b"GIF89a is not a png").unwrap(),
            cmd: Cmd::Check(ST),
            expect: &["1403636579763555584.png"],
        },
        Case {
            name: "png truncated (check)",
            corrupt: |s| truncate(&s.p(PNG0), 1, 3),
            cmd: Cmd::Check(ST),
            expect: &["1403636579763555584.png"],
        },
    ];
    run_catalogue("EuRoC", &cases);
}

// ---------------------------------------------------------------------------------------
// PLY and OBJ (evaluate)
// ---------------------------------------------------------------------------------------

const EST: &str = "est.ply";
const GTPLY: &str = "gt.ply";
const EVAL: Cmd = Cmd::Evaluate(EST, GTPLY);

#[test]
fn catalogue_meshes() {
    let cases = [
        Case {
            name: "ply empty",
            corrupt: |s| std::fs::write(s.p(EST), b"").unwrap(),
            cmd: EVAL,
            expect: &["est.ply"],
        },
        Case {
            name: "ply wrong magic",
            corrupt: |s| std::fs::write(s.p(EST), b"plx\nformat ascii 1.0\nend_header\n").unwrap(),
            cmd: EVAL,
            expect: &["est.ply", "not a PLY"],
        },
        Case {
            name: "ply header claims 2^40 vertices (binary)",
            corrupt: |s| {
                let b = std::fs::read(s.p(EST)).unwrap();
                let t = String::from_utf8_lossy(&b).into_owned();
                let from = "element vertex 4\n";
                let i = t.find(from).unwrap();
                let mut nb = b[..i].to_vec();
                nb.extend_from_slice(b"element vertex 1099511627776\n");
                nb.extend_from_slice(&b[i + from.len()..]);
                std::fs::write(s.p(EST), nb).unwrap();
            },
            cmd: EVAL,
            expect: &["est.ply", "'vertex'", "1099511627776"],
        },
        Case {
            name: "ply header claims 2^40 faces (ascii)",
            corrupt: |s| {
                replace(
                    &s.p(GTPLY),
                    "element face 2\n",
                    "element face 1099511627776\n",
                )
            },
            cmd: EVAL,
            expect: &["gt.ply", "'face'"],
        },
        Case {
            name: "ply binary body truncated",
            corrupt: |s| {
                let b = std::fs::read(s.p(EST)).unwrap();
                std::fs::write(s.p(EST), &b[..b.len() - 7]).unwrap();
            },
            cmd: EVAL,
            expect: &["est.ply"],
        },
        Case {
            name: "ply NaN vertex (ascii)",
            corrupt: |s| {
                let t = std::fs::read_to_string(s.p(GTPLY)).unwrap();
                let i = t.find("end_header\n").unwrap() + "end_header\n".len();
                let body = &t[i..];
                let first = body.find('\n').unwrap();
                let nt = format!("{}nan 0 0{}", &t[..i], &body[first..]);
                std::fs::write(s.p(GTPLY), nt).unwrap();
            },
            cmd: EVAL,
            expect: &["gt.ply", "line", "'x'"],
        },
        Case {
            name: "ply face index out of range (ascii)",
            corrupt: |s| replace(&s.p(GTPLY), "3 0 2 3", "3 0 2 9"),
            cmd: EVAL,
            expect: &["gt.ply", "'face'"],
        },
        Case {
            name: "ply unknown format",
            corrupt: |s| {
                replace(
                    &s.p(GTPLY),
                    "format ascii 1.0",
                    "format binary_middle_endian 1.0",
                )
            },
            cmd: EVAL,
            expect: &["gt.ply", "line 2"],
        },
        Case {
            name: "ply list count of 200 in a 3-index file (ascii)",
            corrupt: |s| replace(&s.p(GTPLY), "3 0 1 2", "200 0 1 2"),
            cmd: EVAL,
            expect: &["gt.ply", "'face'"],
        },
        Case {
            name: "ply missing",
            corrupt: |s| std::fs::remove_file(s.p(GTPLY)).unwrap(),
            cmd: EVAL,
            expect: &["gt.ply"],
        },
        Case {
            name: "ply is a folder",
            corrupt: |s| make_dir(&s.p(EST)),
            cmd: EVAL,
            expect: &["est.ply"],
        },
        Case {
            name: "obj NaN vertex",
            corrupt: |s| {
                let t = std::fs::read_to_string(s.p("est.obj")).unwrap();
                let i = t.find("\nv ").unwrap();
                let j = i + 1 + t[i + 1..].find('\n').unwrap();
                let nt = format!("{}\nv nan 0 0{}", &t[..i], &t[j..]);
                std::fs::write(s.p("est.obj"), nt).unwrap();
            },
            cmd: Cmd::Evaluate("est.obj", GTPLY),
            expect: &["est.obj", "line"],
        },
        Case {
            name: "obj face index out of range",
            corrupt: |s| {
                let mut t = std::fs::read_to_string(s.p("est.obj")).unwrap();
                t.push_str("f 1 2 40\n");
                std::fs::write(s.p("est.obj"), t).unwrap();
            },
            cmd: Cmd::Evaluate("est.obj", GTPLY),
            expect: &["est.obj"],
        },
        Case {
            name: "obj empty",
            corrupt: |s| std::fs::write(s.p("est.obj"), b"").unwrap(),
            cmd: Cmd::Evaluate("est.obj", GTPLY),
            expect: &["est.obj", "no vertex"],
        },
        Case {
            name: "obj binary garbage",
            corrupt: |s| std::fs::write(s.p("est.obj"), [0xffu8, 0x00, 0xfe, b'\n', b'v']).unwrap(),
            cmd: Cmd::Evaluate("est.obj", GTPLY),
            expect: &["est.obj"],
        },
        Case {
            name: "obj is a folder",
            corrupt: |s| make_dir(&s.p("est.obj")),
            cmd: Cmd::Evaluate("est.obj", GTPLY),
            expect: &["est.obj"],
        },
    ];
    run_catalogue("PLY/OBJ", &cases);
}

// ---------------------------------------------------------------------------------------
// volume.safetensors (remesh, evaluate --sweep)
// ---------------------------------------------------------------------------------------

const VOL: &str = "volume.safetensors";

fn vol(s: &Scene) -> PathBuf {
    s.p(VOL)
}

#[test]
fn catalogue_volume() {
    let cases = [
        Case {
            name: "empty file",
            corrupt: |s| std::fs::write(vol(s), b"").unwrap(),
            cmd: Cmd::Remesh(VOL),
            expect: &["volume.safetensors"],
        },
        Case {
            name: "truncated",
            corrupt: |s| truncate(&vol(s), 1, 2),
            cmd: Cmd::Remesh(VOL),
            expect: &["volume.safetensors"],
        },
        Case {
            name: "header length claims 2^50 bytes",
            corrupt: |s| {
                let mut b = std::fs::read(vol(s)).unwrap();
                b[..8].copy_from_slice(&(1u64 << 50).to_le_bytes());
                std::fs::write(vol(s), b).unwrap();
            },
            cmd: Cmd::Remesh(VOL),
            expect: &["volume.safetensors", "header claims"],
        },
        Case {
            name: "wrong format (a front-end export)",
            corrupt: |s| {
                std::fs::copy(st(s), vol(s)).unwrap();
            },
            cmd: Cmd::Remesh(VOL),
            expect: &["volume.safetensors", "format"],
        },
        Case {
            name: "NaN sdf",
            corrupt: |s| edit_raw(&vol(s), |_, t| set_f32(tensor(t, "sdf"), 700, f32::NAN)),
            cmd: Cmd::Remesh(VOL),
            expect: &["volume.safetensors", "sdf"],
        },
        Case {
            name: "negative weight",
            corrupt: |s| edit_raw(&vol(s), |_, t| set_f32(tensor(t, "weight"), 5, -1.0)),
            cmd: Cmd::Remesh(VOL),
            expect: &["volume.safetensors", "weight"],
        },
        Case {
            name: "infinite q",
            corrupt: |s| edit_raw(&vol(s), |_, t| set_f32(tensor(t, "q"), 9, f32::INFINITY)),
            cmd: Cmd::Remesh(VOL),
            expect: &["volume.safetensors", "q"],
        },
        Case {
            name: "duplicate block coordinates",
            corrupt: |s| {
                edit_raw(&vol(s), |_, t| {
                    let c = tensor(t, "block_coords");
                    let first: Vec<u8> = c.bytes[..12].to_vec();
                    c.bytes[12..24].copy_from_slice(&first);
                })
            },
            cmd: Cmd::Remesh(VOL),
            expect: &["volume.safetensors", "block_coords"],
        },
        Case {
            name: "block coordinate out of range",
            corrupt: |s| {
                edit_raw(&vol(s), |_, t| {
                    set_int(tensor(t, "block_coords"), 4, i32::MAX as i64)
                })
            },
            cmd: Cmd::Remesh(VOL),
            expect: &["volume.safetensors", "block_coords"],
        },
        Case {
            name: "negative voxel size",
            corrupt: |s| {
                edit_raw(&vol(s), |m, _| {
                    m.insert("voxel_size".into(), "-0.05".into());
                })
            },
            cmd: Cmd::Remesh(VOL),
            expect: &["volume.safetensors", "voxel"],
        },
        Case {
            name: "block count disagrees between tensors",
            corrupt: |s| {
                edit_raw(&vol(s), |_, t| {
                    let w = tensor(t, "weight");
                    w.shape[0] = 3;
                    let keep = w.bytes.len() * 3 / 4;
                    w.bytes.truncate(keep);
                })
            },
            cmd: Cmd::Remesh(VOL),
            expect: &["volume.safetensors", "weight"],
        },
        Case {
            name: "missing tensor",
            corrupt: |s| edit_raw(&vol(s), |_, t| t.retain(|r| r.name != "q")),
            cmd: Cmd::Remesh(VOL),
            expect: &["volume.safetensors", "q", "missing"],
        },
        Case {
            name: "a folder where the volume should be",
            corrupt: |s| make_dir(&vol(s)),
            cmd: Cmd::Remesh(VOL),
            expect: &["volume.safetensors", "folder"],
        },
        Case {
            name: "sweep: truncated volume",
            corrupt: |s| truncate(&vol(s), 1, 3),
            cmd: Cmd::Sweep(VOL),
            expect: &["volume.safetensors"],
        },
    ];
    run_catalogue("volume", &cases);
}

// ---------------------------------------------------------------------------------------
// Trajectory (evaluate --trajectory)
// ---------------------------------------------------------------------------------------

const TRAJ: &str = "traj.txt";
const EVAL_TRAJ: Cmd = Cmd::EvaluateTrajectory(TRAJ);

#[test]
fn catalogue_trajectory() {
    let cases = [
        Case {
            name: "empty file",
            corrupt: |s| std::fs::write(s.p(TRAJ), b"").unwrap(),
            cmd: EVAL_TRAJ,
            expect: &["traj.txt", "0 of 0"],
        },
        Case {
            name: "seven columns",
            corrupt: |s| std::fs::write(s.p(TRAJ), "1403636579.763555584 0 0 0 0 0 1\n").unwrap(),
            cmd: EVAL_TRAJ,
            expect: &["traj.txt", "line 1"],
        },
        Case {
            name: "NaN translation",
            corrupt: |s| {
                let t = std::fs::read_to_string(s.p(TRAJ)).unwrap();
                let mut lines: Vec<String> = t.lines().map(String::from).collect();
                let mut tok: Vec<&str> = lines[1].split(' ').collect();
                tok[2] = "NaN";
                lines[1] = tok.join(" ");
                std::fs::write(s.p(TRAJ), lines.join("\n")).unwrap();
            },
            cmd: EVAL_TRAJ,
            expect: &["traj.txt", "line 2", "ty"],
        },
        Case {
            name: "decreasing timestamps",
            corrupt: |s| {
                let t = std::fs::read_to_string(s.p(TRAJ)).unwrap();
                let mut lines: Vec<&str> = t.lines().collect();
                lines.swap(1, 2);
                std::fs::write(s.p(TRAJ), lines.join("\n")).unwrap();
            },
            cmd: EVAL_TRAJ,
            expect: &["traj.txt", "line 3"],
        },
        Case {
            name: "duplicate timestamps",
            corrupt: |s| {
                let t = std::fs::read_to_string(s.p(TRAJ)).unwrap();
                let lines: Vec<&str> = t.lines().collect();
                let dup = [lines[0], lines[0], lines[1], lines[2]];
                std::fs::write(s.p(TRAJ), dup.join("\n")).unwrap();
            },
            cmd: EVAL_TRAJ,
            expect: &["traj.txt", "line 2"],
        },
        Case {
            name: "quaternion far from unit",
            corrupt: |s| {
                let t = std::fs::read_to_string(s.p(TRAJ)).unwrap();
                let lines: Vec<&str> = t.lines().collect();
                let bad = lines[0].rsplit_once(' ').unwrap().0.to_string() + " 3";
                std::fs::write(s.p(TRAJ), [bad.as_str(), lines[1]].join("\n")).unwrap();
            },
            cmd: EVAL_TRAJ,
            expect: &["traj.txt", "line 1", "quaternion"],
        },
        Case {
            name: "timestamp out of range",
            corrupt: |s| {
                std::fs::write(s.p(TRAJ), "1e300 0 0 0 0 0 0 1\n").unwrap();
            },
            cmd: EVAL_TRAJ,
            expect: &["traj.txt", "line 1", "timestamp"],
        },
        Case {
            name: "binary garbage",
            corrupt: |s| std::fs::write(s.p(TRAJ), [b'1', b' ', 0xff, 0xfe, b'\n']).unwrap(),
            cmd: EVAL_TRAJ,
            expect: &["traj.txt", "line 1"],
        },
        Case {
            name: "missing",
            corrupt: |s| std::fs::remove_file(s.p(TRAJ)).unwrap(),
            cmd: EVAL_TRAJ,
            expect: &["traj.txt"],
        },
        Case {
            name: "a folder where the trajectory should be",
            corrupt: |s| make_dir(&s.p(TRAJ)),
            cmd: EVAL_TRAJ,
            expect: &["traj.txt"],
        },
    ];
    run_catalogue("trajectory", &cases);
}

// ---------------------------------------------------------------------------------------
// Resource limits: --max-memory
// ---------------------------------------------------------------------------------------

#[test]
fn memory_budget_refuses_before_allocating() {
    let x = small_export();
    let est = pvfusion::pipeline::memory::estimate(x.n, x.e, x.h, x.w);
    let need = pvfusion::pipeline::memory::human_bytes(est.total);
    let s = Scene::new();
    let before = snapshot(&s.p("out"));
    // reconstruct: refused with the need and the budget, nothing written.
    let o = pvfusion()
        .args(Cmd::Reconstruct(ST).args(&s))
        .args(["--max-memory", "1K"])
        .output()
        .unwrap();
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert_eq!(e.trim().lines().count(), 1, "{e}");
    for needle in [
        "frontend.safetensors",
        &need,
        "1 KiB",
        "--max-memory",
        "budget",
    ] {
        assert!(e.contains(needle), "missing {needle:?}: {e}");
    }
    assert_eq!(snapshot(&s.p("out")), before);
    // check: the same refusal is a problem (exit 2), the summary still printed.
    let o = pvfusion()
        .args(Cmd::Check(ST).args(&s))
        .args(["--max-memory", "0.5KiB"])
        .output()
        .unwrap();
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains(&need) && e.contains("512 B"), "{e}");
    assert!(crate::util::stdout(&o).contains("usable: no"));
    // A budget just above the need passes check.
    let o = pvfusion()
        .args(Cmd::Check(ST).args(&s))
        .args(["--max-memory", &format!("{}", est.total + 1)])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    // A budget that the export fits but the TSDF outgrows: refused during fusion, before
    // anything is written.
    let o = pvfusion()
        .args(Cmd::Reconstruct(ST).args(&s))
        .args(["--max-memory", &format!("{}", est.total + 1)])
        .output()
        .unwrap();
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert_eq!(e.trim().lines().count(), 1, "{e}");
    assert!(e.contains("TSDF") && e.contains("--max-memory"), "{e}");
    assert_eq!(snapshot(&s.p("out")), before);
    // A malformed size is a one-line usage error.
    let o = pvfusion()
        .args(Cmd::Reconstruct(ST).args(&s))
        .args(["--max-memory", "12Q"])
        .output()
        .unwrap();
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("--max-memory") && e.contains("12Q"), "{e}");
    assert_eq!(snapshot(&s.p("out")), before);
}

/// Twice cpu0's level-3 cache (what faer's matrix product reserves per thread), from sysfs.
fn gemm_reservation() -> Option<u64> {
    let mut l3 = 0u64;
    for e in std::fs::read_dir("/sys/devices/system/cpu/cpu0/cache")
        .ok()?
        .flatten()
    {
        let read = |n: &str| std::fs::read_to_string(e.path().join(n)).unwrap_or_default();
        if read("level").trim() == "3" {
            let s = read("size");
            let s = s.trim();
            if let Some(k) = s.strip_suffix('K') {
                l3 = l3.max(k.parse::<u64>().unwrap_or(0) << 10);
            } else if let Some(m) = s.strip_suffix('M') {
                l3 = l3.max(m.parse::<u64>().unwrap_or(0) << 20);
            }
        }
    }
    (l3 > 0).then_some(2 * l3)
}

/// Under an address-space limit (`ulimit -v`) the thread count is lowered so that the linear
/// algebra's per-thread reservations fit, and a limit too small for them is a one-line
/// error, not an abort with a backtrace.
#[cfg(target_os = "linux")]
#[test]
fn an_address_space_limit_lowers_the_threads_or_is_refused() {
    // With a small cache the limits below would be too small for the process itself.
    let Some(per) = gemm_reservation().filter(|&p| p >= 256 << 20) else {
        eprintln!("no large level-3 cache in sysfs: nothing to test");
        return;
    };
    let bin = env!("CARGO_BIN_EXE_pvfusion");
    let run = |limit_bytes: u64, cmd: &str| {
        std::process::Command::new("bash")
            .arg("-c")
            .arg(format!(
                "ulimit -v {} && exec \"$0\" --threads 2 {cmd}",
                limit_bytes / 1024
            ))
            .arg(bin)
            .output()
            .unwrap()
    };
    // 1.5 reservations: not even one worker and the main thread fit.
    let o = run(
        per * 3 / 2,
        "reconstruct /nonexistent --out /nonexistent-out",
    );
    let e = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert_eq!(e.trim().lines().count(), 1, "{e}");
    assert!(e.contains("ulimit -v") && !e.contains("panicked"), "{e}");
    // 3 reservations: one worker, with a warning; then the usual error for the dataset.
    let o = run(per * 3, "reconstruct /nonexistent --out /nonexistent-out");
    let e = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("1 thread(s) instead of 2"), "{e}");
    assert!(e.contains("/nonexistent"), "{e}");
    // Commands without the BA are not limited.
    let o = run(per * 3 / 2, "check /nonexistent");
    let e = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!e.contains("ulimit -v"), "{e}");
}

// ---------------------------------------------------------------------------------------
// Interrupted runs and determinism (synth `tiny`)
// ---------------------------------------------------------------------------------------

/// `report.json` without its wall times (every key starting with `seconds`).
fn report_without_timings(bytes: &[u8]) -> serde_json::Value {
    fn strip(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::Object(m) => {
                m.retain(|k, _| !k.starts_with("seconds"));
                m.values_mut().for_each(strip);
            }
            serde_json::Value::Array(a) => a.iter_mut().for_each(strip),
            _ => {}
        }
    }
    let mut v: serde_json::Value = serde_json::from_slice(bytes).unwrap();
    strip(&mut v);
    v
}

/// Asserts two output snapshots are identical, `report.json` compared without timings.
fn assert_same_outputs(a: &BTreeMap<PathBuf, Vec<u8>>, b: &BTreeMap<PathBuf, Vec<u8>>, what: &str) {
    let names_a: Vec<_> = a.keys().collect();
    let names_b: Vec<_> = b.keys().collect();
    assert_eq!(names_a, names_b, "{what}: different files");
    for (name, bytes) in a {
        if name.ends_with("report.json") {
            assert_eq!(
                report_without_timings(bytes),
                report_without_timings(&b[name]),
                "{what}: report.json differs beyond timings"
            );
        } else {
            assert!(bytes == &b[name], "{what}: {} differs", name.display());
        }
    }
}

/// A temporary file or staging folder, or anything inside one.
fn is_temp(name: &Path) -> bool {
    name.components().any(|c| {
        c.as_os_str()
            .to_str()
            .is_some_and(pvfusion::io::atomic::is_temp_name)
    })
}

/// Run A completes; run B into the same folder is SIGKILLed while it writes its largest
/// output (`volume.safetensors`, detected by its temporary file appearing in B's staging
/// folder). Every final-named file must then be byte-identical to run A's (B's identical
/// inputs give identical files, so a renamed B output equals A's too), and the half-written
/// file may exist only under its temporary name. A third, complete run removes the dead
/// run's staging folder and reproduces A.
#[test]
fn sigkill_mid_write_keeps_previous_outputs_intact() {
    let dir = tempfile::tempdir().unwrap();
    let seq = synth_tiny(dir.path());
    let out = dir.path().join("rec");
    let bin = assert_cmd::cargo::cargo_bin("pvfusion");
    let run = || {
        reconstruct_ok(&seq, &out, &[]);
    };
    run();
    let a = snapshot(&out);
    assert!(
        a.contains_key(Path::new("volume.safetensors")),
        "{:?}",
        a.keys()
    );

    let mut child = std::process::Command::new(&bin)
        .arg("-q")
        .arg("reconstruct")
        .arg(&seq)
        .arg("--out")
        .arg(&out)
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let tmp = out
        .join(format!(".reconstruct.tmp-{}", child.id()))
        .join(format!(".volume.safetensors.tmp-{}", child.id()));
    let t0 = std::time::Instant::now();
    let mut seen = false;
    while t0.elapsed() < std::time::Duration::from_secs(300) {
        if tmp.exists() {
            seen = true;
            break;
        }
        if child.try_wait().unwrap().is_some() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
    child.kill().unwrap(); // SIGKILL on unix
    let status = child.wait().unwrap();
    assert!(
        seen,
        "run B finished ({status:?}) before its volume's temporary file was seen"
    );
    assert!(!status.success(), "run B was not killed: {status:?}");
    let partial = std::fs::metadata(&tmp).map(|m| m.len()).unwrap_or(0);
    let full = a[Path::new("volume.safetensors")].len() as u64;
    assert!(partial < full, "temporary file complete ({partial} bytes)");

    let b = snapshot(&out);
    for (name, bytes) in &b {
        if is_temp(name) {
            continue;
        }
        let Some(before) = a.get(name) else {
            panic!("{}: created by the killed run", name.display());
        };
        if name.ends_with("report.json") {
            assert_eq!(
                report_without_timings(bytes),
                report_without_timings(before),
                "report.json changed beyond timings"
            );
        } else {
            assert!(bytes == before, "{}: differs from run A", name.display());
        }
    }
    for name in a.keys() {
        assert!(b.contains_key(name), "{}: lost", name.display());
    }
    assert!(
        b.keys().any(|n| is_temp(n)),
        "no temporary file: was the run killed mid-write?"
    );

    run();
    let c = snapshot(&out);
    assert!(
        !c.keys().any(|n| is_temp(n)),
        "stale temporary files: {:?}",
        c.keys().filter(|n| is_temp(n)).collect::<Vec<_>>()
    );
    assert_same_outputs(&a, &c, "run after the kill");
}

/// A run that cannot put one of its outputs in place (here `trajectory.txt` is a folder)
/// fails with a one-line error naming it and changes nothing: the outputs are staged and
/// moved in together, so the new mesh and volume do not land beside the previous report.
#[test]
fn a_run_that_fails_to_write_leaves_the_previous_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let seq = synth_tiny(dir.path());
    let out = dir.path().join("rec");
    reconstruct_ok(&seq, &out, &[]);
    // The previous run's outputs, except its trajectory, which is now a folder; and a second
    // run with other parameters, so that its mesh and volume would differ.
    std::fs::remove_file(out.join("trajectory.txt")).unwrap();
    std::fs::create_dir_all(out.join("trajectory.txt/keep")).unwrap();
    let before = snapshot(&out);
    let o = pvfusion()
        .args(["-q", "reconstruct"])
        .arg(&seq)
        .arg("--out")
        .arg(&out)
        .args(["--weighting", "uniform", "--max-uncertainty", "inf"])
        .output()
        .unwrap();
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(
        err.contains("trajectory.txt") && err.contains("folder"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    let after = snapshot(&out);
    assert!(
        after == before,
        "the failed run changed {:?}",
        after
            .keys()
            .filter(|k| before.get(*k) != after.get(*k))
            .chain(before.keys().filter(|k| !after.contains_key(*k)))
            .collect::<Vec<_>>()
    );
}

/// Every output (mesh, volume, trajectory, depths, previews, report without its wall times)
/// is byte-identical across `--threads 1`, 2 and 8.
#[test]
fn outputs_are_identical_across_thread_counts() {
    let dir = tempfile::tempdir().unwrap();
    let seq = synth_tiny(dir.path());
    let mut snaps = Vec::new();
    for threads in ["1", "2", "8"] {
        let out = dir.path().join(format!("rec{threads}"));
        let o = pvfusion()
            .args(["-q", "--threads", threads, "reconstruct"])
            .arg(&seq)
            .arg("--out")
            .arg(&out)
            .args(["--save-depths", "--format", "both"])
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        snaps.push((threads, snapshot(&out)));
    }
    let (_, first) = &snaps[0];
    assert!(
        first.contains_key(Path::new("depths.safetensors"))
            && first.contains_key(Path::new("mesh.obj")),
        "{:?}",
        first.keys()
    );
    for (threads, s) in &snaps[1..] {
        assert_same_outputs(first, s, &format!("--threads 1 vs {threads}"));
    }
}

// ---------------------------------------------------------------------------------------
// Numerical faults: handled, reported in report.json, a mesh from what is sound
// ---------------------------------------------------------------------------------------

fn usizes(v: &serde_json::Value) -> Vec<usize> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as usize)
        .collect()
}

#[test]
fn fault_keyframe_whose_weights_are_all_zero() {
    let dir = tempfile::tempdir().unwrap();
    let seq = synth_tiny(dir.path());
    let f = seq.join("frontend.safetensors");
    let mut x = pvfusion::io::frontend::read_export(&f).unwrap();
    let k = 4;
    let per = 2 * x.h * x.w;
    let touching: Vec<usize> = (0..x.e).filter(|&e| x.ii[e] == k || x.jj[e] == k).collect();
    assert!(!touching.is_empty());
    for &e in &touching {
        x.weight[e * per..(e + 1) * per].fill(0.0);
    }
    crate::util::write(&f, &x);
    let r = reconstruct_ok(&seq, &dir.path().join("rec"), &[]);
    let dropped = faults_of(&r, "edge_without_weight");
    assert_eq!(dropped.len(), 1, "{}", r["faults"]);
    assert_eq!(usizes(&dropped[0]["edges"]), touching);
    let kf = faults_of(&r, "keyframe_without_weight");
    assert_eq!(kf.len(), 1, "{}", r["faults"]);
    assert_eq!(usizes(&kf[0]["frames"]), vec![k]);
    // Left out of the trajectory and of the fusion; the others are reconstructed.
    let traj = pvfusion::io::trajectory::read_tum(&dir.path().join("rec/trajectory.txt")).unwrap();
    assert_eq!(traj.len(), x.n - 1);
    assert!(traj.iter().all(|(t, _)| *t != x.timestamps[k]));
    assert!(usizes(&r["fusion"]["skipped_keyframes"]).contains(&k));
    assert_eq!(r["fusion"]["keyframes"], x.n - 1);
}

/// A ninth keyframe at keyframe 7's position looking the other way, linked to keyframe 7 in
/// both directions: every point of both edges is behind the target camera, so the new pose
/// is constrained by nothing and the covariance's reduced system is singular.
#[test]
fn fault_edges_behind_the_camera_and_an_indefinite_system() {
    use pvfusion::geom::Se3;
    use pvfusion::nalgebra::{UnitQuaternion, Vector3};
    let dir = tempfile::tempdir().unwrap();
    let seq = synth_tiny(dir.path());
    let f = seq.join("frontend.safetensors");
    let mut x = pvfusion::io::frontend::read_export(&f).unwrap();
    let (n, e, hw) = (x.n, x.e, x.h * x.w);
    let last = n - 1;
    // cam'_from_world = R_y(π) · cam_from_world: same centre, opposite viewing direction.
    let flip = Se3::new(
        UnitQuaternion::from_scaled_axis(Vector3::new(0.0, std::f64::consts::PI, 0.0)),
        Vector3::zeros(),
    );
    x.poses.push(flip.compose(&x.poses[last]));
    let d: Vec<f32> = x.disps[last * hw..(last + 1) * hw].to_vec();
    x.disps.extend(d);
    if let Some(damping) = &mut x.damping {
        let d: Vec<f32> = damping[last * hw..(last + 1) * hw].to_vec();
        damping.extend(d);
    }
    x.upmask = None;
    x.timestamps.push(x.timestamps[last] + 1_000_000);
    // Edges last → new and new → last with edge 0's targets and weights.
    for (i, j) in [(last, n), (n, last)] {
        x.ii.push(i);
        x.jj.push(j);
        let t: Vec<f32> = x.target[..2 * hw].to_vec();
        x.target.extend(t);
        x.weight.extend(std::iter::repeat_n(0.5f32, 2 * hw));
    }
    x.n += 1;
    x.e += 2;
    crate::util::write(&f, &x);
    let r = reconstruct_ok(&seq, &dir.path().join("rec"), &[]);
    let behind = faults_of(&r, "edge_behind_camera");
    assert_eq!(behind.len(), 1, "{}", r["faults"]);
    assert_eq!(usizes(&behind[0]["edges"]), vec![e, e + 1]);
    let indefinite = faults_of(&r, "indefinite_system");
    assert_eq!(indefinite.len(), 1, "{}", r["faults"]);
    assert_eq!(usizes(&indefinite[0]["frames"]), vec![n]);
    assert_eq!(usizes(&indefinite[0]["edges"]), vec![e, e + 1]);
    let traj = pvfusion::io::trajectory::read_tum(&dir.path().join("rec/trajectory.txt")).unwrap();
    assert_eq!(
        traj.len(),
        n,
        "the new keyframe is left out, the others kept"
    );
}

/// A maximum depth between keyframe `k`'s nearest depth and the others' leaves `k` with no
/// valid pixel: it is reported and not fused, the others are.
#[test]
fn fault_depth_map_entirely_filtered_out() {
    let dir = tempfile::tempdir().unwrap();
    let seq = synth_tiny(dir.path());
    let first = dir.path().join("rec0");
    let r0 = reconstruct_ok(&seq, &first, &["--save-depths"]);
    assert!(faults_of(&r0, "depth_map_filtered_out").is_empty());
    // Nearest valid depth of every keyframe (after the default range filter).
    let f =
        pvfusion::io::safetensors::SafeTensorsFile::open(first.join("depths.safetensors")).unwrap();
    let depth = f.tensor("depth").unwrap();
    let n = depth.shape()[0];
    let nearest: Vec<f32> = (0..n)
        .map(|k| {
            depth
                .slice_first_axis(k)
                .unwrap()
                .into_iter()
                .filter(|z| *z > 0.0)
                .fold(f32::INFINITY, f32::min)
        })
        .collect();
    let (k, zk) = nearest
        .iter()
        .copied()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap();
    let others = nearest
        .iter()
        .enumerate()
        .filter(|(j, _)| *j != k)
        .map(|(_, z)| *z)
        .fold(f32::INFINITY, f32::min);
    assert!(
        others < zk * 0.99,
        "no keyframe whose every depth lies beyond the others' nearest: {nearest:?}"
    );
    let max_depth = (0.5 * (others as f64 + 0.99 * zk as f64)).to_string();
    // What is left is mostly seen by one keyframe, which the default bound (two typical
    // observations' weight) does not mesh; this test is about the fault, so mesh everything.
    let r = reconstruct_ok(
        &seq,
        &dir.path().join("rec1"),
        &["--max-depth", &max_depth, "--max-uncertainty", "inf"],
    );
    let empty = faults_of(&r, "depth_map_filtered_out");
    assert_eq!(empty.len(), 1, "{}", r["faults"]);
    let frames = usizes(&empty[0]["frames"]);
    assert!(frames.contains(&k), "{frames:?} lacks {k}");
    assert!(frames.len() < n, "every keyframe filtered out");
    assert_eq!(r["fusion"]["keyframes"], n - frames.len());
}

/// A focal length of 1e30 coarse pixels projects every voxel onto the principal point: the
/// keyframes are fused, no voxel is observed and the mesh is empty. Before, that ended with
/// exit 0 and "0 vertices" and no word of why; now a warning names the likely cause.
#[test]
fn an_export_whose_depths_observe_no_voxel_says_why_the_mesh_is_empty() {
    let dir = tempfile::tempdir().unwrap();
    let seq = synth_tiny(dir.path());
    let export = seq.join("frontend.safetensors");
    let mut x = pvfusion::io::frontend::read_export(&export).unwrap();
    x.intrinsics[0] = 1e30;
    x.intrinsics[1] = 1e30;
    crate::util::write(&dir.path().join("x.safetensors"), &x);
    std::fs::rename(dir.path().join("x.safetensors"), &export).unwrap();
    let err = crate::util::reconstruct_warnings(&seq, &dir.path().join("rec"));
    assert!(err.contains("no voxel was observed"), "{err}");
}
