//! Mutation fuzzing of every reader on stable Rust (proptest), from the committed seed
//! corpora in `fixtures/fuzz/<target>/` (written by our own writers, see [`write_seeds`]).
//!
//! Each case takes one seed and applies 1–4 mutations (bit flips, byte overwrites,
//! truncation, insertion, deletion, chunk duplication, rewriting a number of the text or
//! header to an extreme value, rewriting a safetensors header length). The reader must not
//! panic; an error must be one line naming the file; a successful read must satisfy the
//! reader's contract (shapes consistent, values finite and in range, indices in bounds).
//! A read export is also run through two BA iterations and the covariance, a read volume
//! is meshed, so "valid but extreme" inputs reach the numerical code.
//!
//! Budget: `PVFUSION_FUZZ_CASES` cases per target (default 512, at most a few seconds each), or
//! `PVFUSION_FUZZ_SECONDS` of wall time per target (chunks of 256 cases with successive
//! RNG seeds); `PVFUSION_FUZZ_SEED` changes the base seed (default 0, reproducible).
//! `PVFUSION_WRITE_FUZZ_SEEDS=1` rewrites the seed corpora. See docs/robustness.md.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use proptest::prelude::*;
use proptest::sample::Index;
use proptest::test_runner::{Config, RngAlgorithm, TestCaseError, TestError, TestRng, TestRunner};

use pvfusion::io::frontend::{read_export, write_export, FrontendExport, Upmask, WriteOptions};
use pvfusion::io::safetensors::Dtype;
use pvfusion::mesh::TriMesh;

use crate::util::{fixtures, small_export};

// ---------------------------------------------------------------------------------------
// Mutations
// ---------------------------------------------------------------------------------------

/// Extreme replacements for a number found in the text or a header.
const NUMBERS: &[&str] = &[
    "0",
    "-1",
    "1",
    "2",
    "3",
    "7",
    "8",
    "255",
    "576",
    "65536",
    "2147483647",
    "4294967296",
    "9223372036854775807",
    "18446744073709551615",
    "99999999999999999999999",
    "-0",
    "0.5",
    "1e308",
    "-1e308",
    "1e-320",
    "nan",
    "inf",
    "-inf",
    "",
];

/// One edit of a byte string.
#[derive(Clone, Debug)]
enum Mutation {
    Flip(Index, u8),
    Set(Index, u8),
    Truncate(Index),
    Insert(Index, Vec<u8>),
    Delete(Index, usize),
    Duplicate(Index, Index, usize),
    /// Replace the k-th run of ASCII digits (with its sign and fraction) by an extreme value.
    Number(Index, usize),
    /// Overwrite the first 8 bytes (a safetensors header length) with a little-endian u64.
    HeaderLen(u64),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    let interesting_len = prop_oneof![
        Just(0u64),
        Just(1),
        Just(7),
        Just(u64::MAX),
        Just(1 << 40),
        Just(100 << 20),
        any::<u32>().prop_map(u64::from),
    ];
    prop_oneof![
        3 => (any::<Index>(), 0u8..8).prop_map(|(i, b)| Mutation::Flip(i, b)),
        2 => (any::<Index>(), any::<u8>()).prop_map(|(i, b)| Mutation::Set(i, b)),
        1 => any::<Index>().prop_map(Mutation::Truncate),
        1 => (any::<Index>(), prop::collection::vec(any::<u8>(), 1..16))
            .prop_map(|(i, v)| Mutation::Insert(i, v)),
        1 => (any::<Index>(), 1usize..64).prop_map(|(i, n)| Mutation::Delete(i, n)),
        1 => (any::<Index>(), any::<Index>(), 1usize..128)
            .prop_map(|(a, b, n)| Mutation::Duplicate(a, b, n)),
        4 => (any::<Index>(), 0..NUMBERS.len()).prop_map(|(i, k)| Mutation::Number(i, k)),
        1 => interesting_len.prop_map(Mutation::HeaderLen),
    ]
}

/// Byte ranges of the numbers of `b`: `-?digits(.digits)?`.
fn number_spans(b: &[u8]) -> Vec<(usize, usize)> {
    let mut spans = Vec::new();
    let mut i = 0;
    while i < b.len() {
        if b[i].is_ascii_digit() {
            let mut s = i;
            if s > 0 && b[s - 1] == b'-' {
                s -= 1;
            }
            let mut e = i;
            while e < b.len() && (b[e].is_ascii_digit() || b[e] == b'.') {
                e += 1;
            }
            spans.push((s, e));
            i = e;
        } else {
            i += 1;
        }
    }
    spans
}

fn apply(mut b: Vec<u8>, muts: &[Mutation]) -> Vec<u8> {
    for m in muts {
        let n = b.len();
        match m {
            Mutation::Flip(i, bit) if n > 0 => b[i.index(n)] ^= 1 << bit,
            Mutation::Set(i, v) if n > 0 => b[i.index(n)] = *v,
            Mutation::Truncate(i) => b.truncate(i.index(n + 1)),
            Mutation::Insert(i, v) => {
                let at = i.index(n + 1);
                b.splice(at..at, v.iter().copied());
            }
            Mutation::Delete(i, len) if n > 0 => {
                let at = i.index(n);
                b.drain(at..(at + len).min(n));
            }
            Mutation::Duplicate(from, to, len) if n > 0 => {
                let a = from.index(n);
                let chunk = b[a..(a + len).min(n)].to_vec();
                let at = to.index(n + 1);
                b.splice(at..at, chunk);
            }
            Mutation::Number(i, k) => {
                let spans = number_spans(&b);
                if !spans.is_empty() {
                    let (s, e) = spans[i.index(spans.len())];
                    b.splice(s..e, NUMBERS[*k].bytes());
                }
            }
            Mutation::HeaderLen(v) if n >= 8 => b[..8].copy_from_slice(&v.to_le_bytes()),
            _ => {}
        }
    }
    b
}

// ---------------------------------------------------------------------------------------
// The runner
// ---------------------------------------------------------------------------------------

fn env_u64(name: &str) -> Option<u64> {
    std::env::var(name).ok().and_then(|s| s.trim().parse().ok())
}

/// The seeds of `target`: every file of `fixtures/fuzz/<target>/` plus `extra`.
fn seeds(target: &str, extra: &[PathBuf]) -> Vec<(String, Vec<u8>)> {
    static WRITE: std::sync::Once = std::sync::Once::new();
    let dir = fixtures().join("fuzz").join(target);
    if std::env::var_os("PVFUSION_WRITE_FUZZ_SEEDS").is_some() || !dir.is_dir() {
        WRITE.call_once(|| write_seeds(&fixtures().join("fuzz")));
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    files.extend(extra.iter().cloned());
    let v: Vec<(String, Vec<u8>)> = files
        .iter()
        .map(|p| (p.display().to_string(), std::fs::read(p).unwrap()))
        .collect();
    assert!(!v.is_empty(), "no seed in {}", dir.display());
    v
}

/// An error must be one line that names the file.
fn one_line_naming(err: &str, path: &Path) -> Result<(), TestCaseError> {
    let name = path.file_name().unwrap().to_string_lossy();
    if err.contains('\n') || !err.contains(name.as_ref()) {
        return Err(TestCaseError::fail(format!(
            "error is not one line naming {name}: {err:?}"
        )));
    }
    Ok(())
}

/// Runs `check` on mutated seeds of `target` for the configured budget; panics with the
/// minimal failing input (also written to the target dir for replay).
fn fuzz(target: &str, extra_seeds: &[PathBuf], check: impl Fn(&[u8]) -> Result<(), TestCaseError>) {
    let seeds = seeds(target, extra_seeds);
    // Every unmutated seed must be accepted: the corpus starts from valid inputs.
    for (name, bytes) in &seeds {
        if let Err(e) = check(bytes) {
            panic!("{target}: seed {name} fails its own check: {e}");
        }
    }
    let cases = env_u64("PVFUSION_FUZZ_CASES").unwrap_or(512) as u32;
    let seconds = env_u64("PVFUSION_FUZZ_SECONDS");
    let base = env_u64("PVFUSION_FUZZ_SEED").unwrap_or(0);
    let strategy = (0..seeds.len(), prop::collection::vec(mutation(), 1..5));
    let start = Instant::now();
    let mut total = 0u64;
    for chunk in 0u64.. {
        let mut seed = [0u8; 32];
        seed[..8].copy_from_slice(&base.to_le_bytes());
        seed[8..16].copy_from_slice(&chunk.to_le_bytes());
        seed[16..16 + target.len().min(16)]
            .copy_from_slice(&target.as_bytes()[..target.len().min(16)]);
        let chunk_cases = if seconds.is_some() { 256 } else { cases };
        let config = Config {
            cases: chunk_cases,
            failure_persistence: None,
            max_shrink_iters: 2000,
            ..Config::default()
        };
        let mut runner =
            TestRunner::new_with_rng(config, TestRng::from_seed(RngAlgorithm::ChaCha, &seed));
        let result = runner.run(&strategy, |(s, muts)| {
            check(&apply(seeds[s].1.clone(), &muts))
        });
        total += u64::from(chunk_cases);
        if let Err(e) = result {
            let (why, input) = match e {
                TestError::Fail(why, input) => (why.to_string(), Some(input)),
                TestError::Abort(why) => (why.to_string(), None),
            };
            let mut where_saved = String::new();
            if let Some((s, muts)) = &input {
                let bytes = apply(seeds[*s].1.clone(), muts);
                let dir = std::env::temp_dir().join("pvfusion-fuzz-failures");
                let _ = std::fs::create_dir_all(&dir);
                let p = dir.join(format!("{target}-{base}-{chunk}"));
                if std::fs::write(&p, &bytes).is_ok() {
                    where_saved = format!(" (input saved to {})", p.display());
                }
            }
            panic!(
                "fuzz {target}: {why}; seed {:?}, mutations {:?}{where_saved}",
                input.as_ref().map(|(s, _)| &seeds[*s].0),
                input.as_ref().map(|(_, m)| m)
            );
        }
        match seconds {
            Some(s) if start.elapsed() < Duration::from_secs(s) => continue,
            _ => break,
        }
    }
    eprintln!(
        "fuzz {target}: {total} cases in {:.1} s, no failure",
        start.elapsed().as_secs_f64()
    );
}

/// A scratch file for readers that take a path.
struct Scratch {
    _dir: tempfile::TempDir,
    path: PathBuf,
}

impl Scratch {
    fn new(name: &str) -> Scratch {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(name);
        Scratch { _dir: dir, path }
    }
    fn write(&self, bytes: &[u8]) -> &Path {
        std::fs::write(&self.path, bytes).unwrap();
        &self.path
    }
}

fn ensure(cond: bool, what: impl FnOnce() -> String) -> Result<(), TestCaseError> {
    if cond {
        Ok(())
    } else {
        Err(TestCaseError::fail(what()))
    }
}

// ---------------------------------------------------------------------------------------
// Invariants
// ---------------------------------------------------------------------------------------

/// The contract of a successfully read export (docs of `read_export`, the spec's list).
fn export_invariants(x: &FrontendExport) -> Result<(), TestCaseError> {
    let hw = x.h * x.w;
    ensure(x.n > 0 && x.h > 0 && x.w > 0, || {
        format!("empty dims {} {} {}", x.n, x.h, x.w)
    })?;
    ensure(x.poses.len() == x.n, || "poses".into())?;
    ensure(x.disps.len() == x.n * hw, || "disps".into())?;
    ensure(x.timestamps.len() == x.n, || "timestamps".into())?;
    ensure(x.ii.len() == x.e && x.jj.len() == x.e, || "ii/jj".into())?;
    ensure(x.target.len() == x.e * hw * 2, || "target".into())?;
    ensure(x.weight.len() == x.e * hw * 2, || "weight".into())?;
    ensure(x.image_size == [8 * x.h, 8 * x.w], || "image_size".into())?;
    ensure(x.timestamps.windows(2).all(|w| w[0] < w[1]), || {
        "timestamps not increasing".into()
    })?;
    for (e, (&i, &j)) in x.ii.iter().zip(&x.jj).enumerate() {
        ensure(i < x.n && j < x.n && i != j, || {
            format!("edge {e}: {i} -> {j}")
        })?;
    }
    ensure(x.disps.iter().all(|d| d.is_finite() && *d > 0.0), || {
        "disps not finite positive".into()
    })?;
    ensure(x.target.iter().all(|t| t.is_finite()), || {
        "target non-finite".into()
    })?;
    ensure(x.weight.iter().all(|w| (0.0..=1.0).contains(w)), || {
        "weight outside [0, 1]".into()
    })?;
    ensure(x.intrinsics.iter().all(|k| k.is_finite()), || {
        "intrinsics".into()
    })?;
    for (k, p) in x.poses.iter().enumerate() {
        let q = p.rotation.quaternion();
        ensure(
            p.translation.iter().all(|t| t.is_finite()) && (q.norm() - 1.0).abs() < 1e-9,
            || format!("pose {k} not finite / not unit"),
        )?;
    }
    if let Some(d) = &x.damping {
        ensure(d.len() == x.n * hw, || "damping".into())?;
    }
    if x.upmask.is_some() {
        for k in 0..x.n {
            match x.upmask_frame(k) {
                Ok(Some(v)) => ensure(v.len() == x.upmask_frame_len(), || "upmask frame".into())?,
                Ok(None) => return Err(TestCaseError::fail("upmask present but frame None")),
                Err(e) => ensure(!e.to_string().contains('\n'), || e.to_string())?,
            }
        }
    }
    let _ = x.isolated_keyframes();
    let _ = pvfusion::pipeline::memory::estimate(x.n, x.e, x.h, x.w);
    // Valid but extreme values reach the numerical code: it may refuse, never panic.
    let params = pvfusion::ba::BaParams {
        max_iters: 2,
        ..Default::default()
    };
    let _ = pvfusion::ba::solve_with_covariance(x, &params, &mut |_, _| {});
    Ok(())
}

fn mesh_invariants(m: &TriMesh) -> Result<(), TestCaseError> {
    let n = m.positions.len();
    ensure(m.positions.iter().flatten().all(|c| c.is_finite()), || {
        "non-finite position".into()
    })?;
    ensure(m.faces.iter().flatten().all(|&v| (v as usize) < n), || {
        "face index out of range".into()
    })?;
    for (what, len) in [
        ("normals", m.normals.as_ref().map(Vec::len)),
        ("colors", m.colors.as_ref().map(Vec::len)),
        ("uncertainty", m.uncertainty.as_ref().map(Vec::len)),
    ] {
        ensure(len.is_none_or(|l| l == n), || format!("{what} length"))?;
    }
    m.validate().map_err(TestCaseError::fail)
}

// ---------------------------------------------------------------------------------------
// Targets
// ---------------------------------------------------------------------------------------

fn export_target(target: &str, file: &str, extra: &[PathBuf]) {
    let scratch = Scratch::new(file);
    fuzz(target, extra, |bytes| {
        match read_export(scratch.write(bytes)) {
            Ok(x) => export_invariants(&x),
            Err(e) => one_line_naming(&e.to_string(), &scratch.path),
        }
    });
}

#[test]
fn fuzz_export_safetensors() {
    export_target(
        "export_safetensors",
        "frontend.safetensors",
        &[fixtures().join("frontend/tiny.safetensors")],
    );
}

#[test]
fn fuzz_export_npz() {
    export_target(
        "export_npz",
        "frontend.npz",
        &[
            fixtures().join("frontend/tiny.npz"),
            fixtures().join("frontend/tiny_compressed.npz"),
        ],
    );
}

#[test]
fn fuzz_ply() {
    let path = Path::new("mesh.ply");
    fuzz("ply", &[], |bytes| {
        match pvfusion::io::ply::parse_ply(bytes, path) {
            Ok(m) => mesh_invariants(&m),
            Err(e) => one_line_naming(&e.to_string(), path),
        }
    });
}

#[test]
fn fuzz_volume() {
    use pvfusion::mesh::marching_cubes::{extract_mesh, MeshBound};
    use pvfusion::tsdf::Volume;
    let scratch = Scratch::new("volume.safetensors");
    let back = Scratch::new("back.safetensors");
    fuzz("volume", &[], |bytes| {
        match Volume::read_safetensors(scratch.write(bytes)) {
            Ok(v) => {
                for b in v.blocks() {
                    let ok = b
                        .sdf
                        .iter()
                        .chain(b.weight.iter())
                        .chain(b.q.iter())
                        .all(|x| x.is_finite())
                        && b.weight.iter().chain(b.q.iter()).all(|x| *x >= 0.0);
                    ensure(ok, || format!("block {:?}: bad values", b.coord))?;
                }
                for bound in [
                    MeshBound::MaxStd(f64::INFINITY),
                    MeshBound::MaxUncertainty(1.0),
                ] {
                    mesh_invariants(&extract_mesh(&v, bound))?;
                }
                // Round trip: what we read, we write and read back to the same mesh.
                v.write_safetensors(&back.path)
                    .map_err(|e| TestCaseError::fail(e.to_string()))?;
                let w = Volume::read_safetensors(&back.path)
                    .map_err(|e| TestCaseError::fail(format!("re-read: {e}")))?;
                let (a, b) = (
                    extract_mesh(&v, MeshBound::MaxStd(f64::INFINITY)),
                    extract_mesh(&w, MeshBound::MaxStd(f64::INFINITY)),
                );
                ensure(a.positions == b.positions && a.faces == b.faces, || {
                    "round trip changed the mesh".into()
                })
            }
            Err(e) => one_line_naming(&e.to_string(), &scratch.path),
        }
    });
}

#[test]
fn fuzz_euroc_yaml() {
    // In memory (the file read is io::input::read_regular_text, which refuses invalid UTF-8).
    let path = Path::new("sensor.yaml");
    fuzz("euroc_yaml", &[], |bytes| {
        let Ok(text) = std::str::from_utf8(bytes) else {
            return Ok(());
        };
        match pvfusion::io::euroc::CameraCalib::parse(text, path) {
            Ok(c) => {
                let k = &c.camera.intrinsics;
                let d = &c.camera.distortion;
                ensure(
                    k.fx > 0.0
                        && k.fy > 0.0
                        && [k.fx, k.fy, k.cx, k.cy, d.k1, d.k2, d.p1, d.p2]
                            .iter()
                            .all(|v| v.is_finite()),
                    || format!("bad intrinsics {k:?} {d:?}"),
                )?;
                let [w, h] = c.camera.resolution;
                let max = pvfusion::io::euroc::MAX_RESOLUTION;
                ensure((1..=max).contains(&w) && (1..=max).contains(&h), || {
                    format!("resolution {w} x {h}")
                })?;
                ensure(c.rate_hz.is_none_or(|r| r.is_finite() && r > 0.0), || {
                    "rate".into()
                })?;
                let t = &c.body_from_cam;
                ensure(
                    t.translation.iter().all(|v| v.is_finite())
                        && (t.rotation.quaternion().norm() - 1.0).abs() < 1e-9,
                    || format!("T_BS {t:?}"),
                )
            }
            Err(e) => one_line_naming(&e.to_string(), path),
        }
    });
}

#[test]
fn fuzz_euroc_csv() {
    let path = Path::new("data.csv");
    fuzz("euroc_csv", &[], |bytes| {
        let Ok(text) = std::str::from_utf8(bytes) else {
            return Ok(()); // read_to_string refuses it (tested by the catalogue)
        };
        match pvfusion::io::euroc::parse_cam_csv(text, path) {
            Ok(rows) => {
                ensure(rows.windows(2).all(|w| w[0].0 < w[1].0), || {
                    "stamps not increasing".into()
                })?;
                ensure(
                    rows.iter().all(|(_, n)| {
                        !n.is_empty() && n != "." && n != ".." && !n.contains(['/', '\\'])
                    }),
                    || "file name not plain".into(),
                )
            }
            Err(e) => one_line_naming(&e.to_string(), path),
        }
    });
}

#[test]
fn fuzz_groundtruth_csv() {
    let path = Path::new("data.csv");
    fuzz("groundtruth", &[], |bytes| {
        let Ok(text) = std::str::from_utf8(bytes) else {
            return Ok(());
        };
        match pvfusion::io::euroc::GroundTruth::parse(text, path) {
            Ok(g) => {
                ensure(g.stamps().windows(2).all(|w| w[0] < w[1]), || {
                    "stamps not increasing".into()
                })?;
                ensure(g.stamps().len() == g.poses().len(), || "lengths".into())?;
                ensure(
                    g.poses().iter().all(|p| {
                        p.translation.iter().all(|v| v.is_finite())
                            && (p.rotation.quaternion().norm() - 1.0).abs() < 1e-9
                    }),
                    || "pose not finite / not unit".into(),
                )
            }
            Err(e) => one_line_naming(&e.to_string(), path),
        }
    });
}

#[test]
fn fuzz_trajectory() {
    let path = Path::new("trajectory.txt");
    fuzz("trajectory", &[], |bytes| {
        let Ok(text) = std::str::from_utf8(bytes) else {
            return Ok(()); // read_tum refuses it with the line (tested by the catalogue)
        };
        match pvfusion::io::trajectory::parse_tum(text, path) {
            Ok(rows) => {
                ensure(rows.windows(2).all(|w| w[0].0 < w[1].0), || {
                    "stamps not increasing".into()
                })?;
                ensure(
                    rows.iter().all(|(_, p)| {
                        p.translation.iter().all(|v| v.is_finite())
                            && (p.rotation.quaternion().norm() - 1.0).abs() < 1e-9
                    }),
                    || "pose not finite / not unit".into(),
                )
            }
            Err(e) => one_line_naming(&e.to_string(), path),
        }
    });
}

// ---------------------------------------------------------------------------------------
// Seed corpora
// ---------------------------------------------------------------------------------------

/// Writes the seed corpora under `root` (`fixtures/fuzz`), all with this crate's writers
/// except two hand-written PLY headers.
pub fn write_seeds(root: &Path) {
    let dir = |t: &str| {
        let d = root.join(t);
        std::fs::create_dir_all(&d).unwrap();
        d
    };
    // Exports: the small export as is, and with damping, F16 weights, F32 poses and an
    // F16 upmask.
    let x = small_export();
    let mut rich = small_export();
    let hw = rich.h * rich.w;
    rich.damping = Some((0..rich.n * hw).map(|i| 1e-6 * (1 + i) as f32).collect());
    rich.upmask = Some(Upmask::InMemory(
        (0..rich.n * 576 * hw)
            .map(|i| ((i % 13) as f32 - 6.0) * 0.25)
            .collect::<Vec<f32>>()
            .into(),
    ));
    let rich_opts = |c| WriteOptions {
        container: c,
        pose_dtype: Dtype::F32,
        weight_dtype: Dtype::F16,
        upmask_dtype: Dtype::F16,
    };
    use pvfusion::io::frontend::Container;
    for (sub, ext, c) in [
        ("export_safetensors", "safetensors", Container::SafeTensors),
        ("export_npz", "npz", Container::Npz),
    ] {
        let d = dir(sub);
        write_export(
            &d.join(format!("small.{ext}")),
            &x,
            &WriteOptions {
                container: c,
                ..WriteOptions::default()
            },
        )
        .unwrap();
        write_export(&d.join(format!("rich.{ext}")), &rich, &rich_opts(c)).unwrap();
    }
    // PLY: binary mesh with normals and colours, ASCII mesh, binary cloud, hand-written
    // big-endian cloud.
    use pvfusion::io::ply::{write_ply_file, PlyFormat};
    let square = TriMesh {
        positions: vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [0.0, 1.0, 0.5],
        ],
        normals: Some(vec![[0.0, 0.0, 1.0]; 4]),
        colors: Some(vec![
            [10, 20, 30],
            [40, 50, 60],
            [70, 80, 90],
            [255, 0, 128],
        ]),
        uncertainty: Some(vec![0.1, 0.2, 0.3, 0.4]),
        faces: vec![[0, 1, 2], [0, 2, 3]],
    };
    let d = dir("ply");
    write_ply_file(
        &d.join("square_binary.ply"),
        &square,
        PlyFormat::BinaryLittleEndian,
    )
    .unwrap();
    write_ply_file(&d.join("square_ascii.ply"), &square, PlyFormat::Ascii).unwrap();
    let cloud = TriMesh {
        positions: square.positions.clone(),
        ..Default::default()
    };
    write_ply_file(
        &d.join("cloud_binary.ply"),
        &cloud,
        PlyFormat::BinaryLittleEndian,
    )
    .unwrap();
    let mut be = b"ply\nformat binary_big_endian 1.0\ncomment hand-written\nelement vertex 2\n\
property double x\nproperty double y\nproperty double z\nproperty uchar red\n\
element face 1\nproperty list uchar int vertex_indices\nend_header\n"
        .to_vec();
    for (p, r) in [([0.5f64, 1.5, -2.0], 7u8), ([3.0, 4.0, 5.0], 9)] {
        for c in p {
            be.extend_from_slice(&c.to_be_bytes());
        }
        be.push(r);
    }
    be.push(3);
    for i in [0i32, 1, 1] {
        be.extend_from_slice(&i.to_be_bytes());
    }
    std::fs::write(d.join("cloud_big_endian.ply"), be).unwrap();
    // Volume.
    crate::robustness::small_volume(&dir("volume").join("small.safetensors"));
    // sensor.yaml: the mini fixture's (hand-written, with comments and a %YAML line) and
    // the writer's.
    let d = dir("euroc_yaml");
    let mini = fixtures().join("euroc/mini/mav0");
    std::fs::copy(mini.join("cam0/sensor.yaml"), d.join("mini.yaml")).unwrap();
    let calib = pvfusion::io::euroc::CameraCalib {
        body_from_cam: pvfusion::geom::Se3::identity(),
        camera: pvfusion::geom::camera::PinholeRadTan::euroc_cam0(),
        rate_hz: Some(20.0),
    };
    std::fs::write(
        d.join("written.yaml"),
        pvfusion::io::euroc::sensor_yaml_text(&calib),
    )
    .unwrap();
    // cam0/data.csv: the mini fixture's (CRLF) and the writer's (LF).
    let d = dir("euroc_csv");
    std::fs::copy(mini.join("cam0/data.csv"), d.join("mini.csv")).unwrap();
    let rows: Vec<(u64, String)> = (0..4u64)
        .map(|i| {
            (
                1_403_636_579_000_000_000 + i * 50_000_000,
                format!("{i}.png"),
            )
        })
        .collect();
    pvfusion::io::euroc::write_cam_csv(&d.join("written.csv"), &rows).unwrap();
    // Ground truth: 17 columns (the writer) and 8 columns (hand-written).
    let d = dir("groundtruth");
    let gt: Vec<(u64, pvfusion::geom::Se3)> = (0..4u64)
        .map(|i| {
            (
                1_403_636_579_000_000_000 + i * 5_000_000,
                pvfusion::geom::Se3::from_txyz_qxyzw(&[
                    i as f64 * 0.1,
                    -0.2,
                    1.5,
                    0.0,
                    0.0,
                    0.6,
                    0.8,
                ]),
            )
        })
        .collect();
    pvfusion::io::euroc::write_groundtruth_csv(&d.join("written.csv"), &gt).unwrap();
    std::fs::write(
        d.join("pose_only.csv"),
        "#timestamp,x,y,z,qw,qx,qy,qz\n\
         1403636579000000000,1.0,2.0,3.0,1.0,0.0,0.0,0.0\n\
         1403636579005000000,1.1,2.0,3.0,0.0,1.0,0.0,0.0\n",
    )
    .unwrap();
    // Trajectory.
    let d = dir("trajectory");
    let t: Vec<(i64, pvfusion::geom::Se3)> = gt.iter().map(|(s, p)| (*s as i64, *p)).collect();
    pvfusion::io::trajectory::write_tum_ns_file(&d.join("written.txt"), &t).unwrap();
    std::fs::write(
        d.join("commented.txt"),
        "# timestamp tx ty tz qx qy qz qw\n\n1.5 0 0 0 0 0 0 1\n2.25 1e-3 -4 5 0.5 0.5 0.5 0.5\n",
    )
    .unwrap();
}
