//! `pvfusion check`: validates a dataset folder and its front-end export together.
//!
//! Every problem found is collected (not only the first), so that one run tells the user
//! everything that stands between them and a reconstruction. A *problem* makes the pair
//! unusable (exit 2); a *warning* is reported but does not stop a reconstruction.

use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::io::euroc::{EurocDataset, StampMatch};
use crate::io::frontend::{read_export, FrontendExport};
use crate::pipeline::memory::{self, MemoryEstimate};

/// Tolerance for matching a keyframe's timestamp to a cam0 image. The contract says the
/// keyframe stamp *is* the image's stamp, so anything above float-rounding noise is a
/// mismatch; we accept up to 1 ms (a 20 Hz camera's frames are 50 ms apart).
pub const IMAGE_MATCH_TOLERANCE_NS: u64 = 1_000_000;

/// The summary `pvfusion check` prints.
#[derive(Clone, Debug, Serialize)]
pub struct CheckReport {
    /// The dataset folder.
    pub dataset: PathBuf,
    /// The export file that was checked.
    pub frontend: PathBuf,
    /// Export dimensions, when the export could be read.
    pub export: Option<ExportSummary>,
    /// Dataset contents, when the dataset could be read.
    pub data: Option<DatasetSummary>,
    /// Keyframes whose timestamp matches a cam0 image (within 1 ms) whose file is there.
    pub keyframes_with_image: usize,
    /// Keyframes with a ground-truth camera pose (nearest GT sample within 2.5 ms).
    pub keyframes_with_groundtruth: usize,
    /// The memory a reconstruction will need (see [`crate::pipeline::memory`]).
    pub memory: Option<MemoryEstimate>,
    /// Reasons the pair is not usable.
    pub problems: Vec<String>,
    /// Things worth knowing that do not stop a reconstruction.
    pub warnings: Vec<String>,
}

/// Dimensions and contents of a valid export.
#[derive(Clone, Debug, Serialize)]
pub struct ExportSummary {
    /// Keyframes N.
    pub keyframes: usize,
    /// Edges E.
    pub edges: usize,
    /// Coarse grid `[h, w]`.
    pub coarse: [usize; 2],
    /// Front-end image size `[H, W]`.
    pub image_size: [usize; 2],
    /// First and last keyframe timestamps, ns.
    pub timestamp_span_ns: [i64; 2],
    /// Duration covered by the keyframes, seconds.
    pub duration_s: f64,
    /// Fewest, mean and most edges touching a keyframe (as source or target).
    pub edges_per_keyframe: [f64; 3],
    /// Whether the optional `damping` tensor is present.
    pub has_damping: bool,
    /// Whether the optional `upmask` tensor is present.
    pub has_upmask: bool,
    /// Keyframes that no edge touches (left out of the reconstruction).
    pub isolated_keyframes: Vec<usize>,
    /// The export's metadata.
    pub metadata: std::collections::BTreeMap<String, String>,
}

/// What the dataset folder holds.
#[derive(Clone, Debug, Serialize)]
pub struct DatasetSummary {
    /// Images listed in cam0/data.csv.
    pub images: usize,
    /// Listed images whose file is missing.
    pub missing_images: usize,
    /// Ground-truth samples (0 when absent).
    pub groundtruth_samples: usize,
    /// Whether mav0/pointcloud0/data.ply exists.
    pub has_pointcloud: bool,
    /// cam0's raw resolution `[width, height]`.
    pub camera_resolution: [usize; 2],
}

impl CheckReport {
    /// True when a reconstruction can run on this pair.
    pub fn is_usable(&self) -> bool {
        self.problems.is_empty()
    }

    /// The human-readable summary, one fact a line.
    pub fn to_text(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let _ = writeln!(s, "dataset:   {}", self.dataset.display());
        let _ = writeln!(s, "frontend:  {}", self.frontend.display());
        if let Some(x) = &self.export {
            let _ = writeln!(s, "keyframes: {}", x.keyframes);
            let [lo, mean, hi] = x.edges_per_keyframe;
            let _ = writeln!(
                s,
                "edges:     {} ({lo:.0}–{hi:.0} per keyframe, mean {mean:.1})",
                x.edges
            );
            let _ = writeln!(s, "coarse:    {} x {} (h x w)", x.coarse[0], x.coarse[1]);
            let _ = writeln!(
                s,
                "image:     {} x {} (H x W)",
                x.image_size[0], x.image_size[1]
            );
            let _ = writeln!(
                s,
                "time span: {} .. {} ns ({:.2} s)",
                x.timestamp_span_ns[0], x.timestamp_span_ns[1], x.duration_s
            );
            let yes = |b: bool| if b { "present" } else { "absent" };
            let _ = writeln!(s, "damping:   {}", yes(x.has_damping));
            let _ = writeln!(s, "upmask:    {}", yes(x.has_upmask));
            if !x.isolated_keyframes.is_empty() {
                let _ = writeln!(
                    s,
                    "isolated:  {:?} (no edge; left out)",
                    x.isolated_keyframes
                );
            }
            let _ = writeln!(
                s,
                "with image:        {} of {}",
                self.keyframes_with_image, x.keyframes
            );
            let _ = writeln!(
                s,
                "with ground truth: {} of {}",
                self.keyframes_with_groundtruth, x.keyframes
            );
        }
        if let Some(d) = &self.data {
            let _ = writeln!(
                s,
                "cam0:      {} images ({} missing), {} x {} px",
                d.images, d.missing_images, d.camera_resolution[0], d.camera_resolution[1]
            );
            let _ = writeln!(s, "ground truth: {} samples", d.groundtruth_samples);
            let _ = writeln!(
                s,
                "point cloud:  {}",
                if d.has_pointcloud {
                    "present"
                } else {
                    "absent"
                }
            );
        }
        if let Some(m) = &self.memory {
            let _ = writeln!(
                s,
                "memory:    {} estimated for a reconstruction",
                memory::human_bytes(m.total)
            );
        }
        for w in &self.warnings {
            let _ = writeln!(s, "warning: {w}");
        }
        for p in &self.problems {
            let _ = writeln!(s, "problem: {p}");
        }
        let _ = writeln!(
            s,
            "{}",
            if self.is_usable() {
                "usable: yes"
            } else {
                "usable: no"
            }
        );
        s
    }
}

/// The export a dataset uses when none is given: `DATASET/frontend.safetensors`. When
/// DATASET is the `mav0/` folder itself, the sequence folder's export beside it —
/// `mav0/../frontend.safetensors` — unless only `mav0/frontend.safetensors` exists (where
/// earlier builds looked).
pub fn default_frontend(dataset: &Path) -> PathBuf {
    const NAME: &str = "frontend.safetensors";
    if crate::io::euroc::mav0_of(dataset) != dataset {
        return dataset.join(NAME);
    }
    // `seq/mav0` → `seq/…`; `mav0`, `.`, `..` have no usable parent: go up explicitly.
    let beside = match (dataset.parent(), dataset.file_name()) {
        (Some(p), Some(_)) if !p.as_os_str().is_empty() => p.join(NAME),
        _ => dataset.join("..").join(NAME),
    };
    let inside = dataset.join(NAME);
    if !beside.exists() && inside.exists() {
        inside
    } else {
        beside
    }
}

/// One line when the export path is not a file — "PATH: not found", "PATH: is a folder,
/// expected a file" or "PATH: not a regular file (a FIFO)", in the readers' words
/// ([`crate::io::input::plain_io_error`]) — naming where the path came from: `--frontend`
/// (`given`) or the default [`default_frontend`]. `None` when it is a regular file, or when
/// it cannot be examined (the reader then reports why).
pub fn frontend_path_problem(frontend: &Path, given: bool) -> Option<String> {
    use std::io::ErrorKind;
    let fault = match crate::io::input::regular_file_len(frontend) {
        Ok(_) => return None,
        Err(e)
            if matches!(
                e.kind(),
                ErrorKind::NotFound
                    | ErrorKind::IsADirectory
                    | ErrorKind::NotADirectory
                    | ErrorKind::InvalidInput
            ) =>
        {
            e
        }
        Err(_) => return None,
    };
    let origin = if given {
        "given by --frontend"
    } else {
        "the default export DATASET/frontend.safetensors; name another with --frontend"
    };
    Some(format!("{}: {fault} ({origin})", frontend.display()))
}

/// Checks `dataset` and its export (`frontend`, default [`default_frontend`]).
pub fn check(dataset: &Path, frontend: Option<&Path>) -> CheckReport {
    let given = frontend.is_some();
    let frontend = frontend
        .map(Path::to_path_buf)
        .unwrap_or_else(|| default_frontend(dataset));
    let mut report = CheckReport {
        dataset: dataset.to_path_buf(),
        frontend: frontend.clone(),
        export: None,
        data: None,
        keyframes_with_image: 0,
        keyframes_with_groundtruth: 0,
        memory: None,
        problems: Vec::new(),
        warnings: Vec::new(),
    };

    let ds = match EurocDataset::open(dataset) {
        Ok(ds) => Some(ds),
        Err(e) => {
            report.problems.push(e.to_string());
            None
        }
    };
    // The default export is inside the dataset folder: when that is not a folder, its own
    // problem says all (and probing DATASET/frontend.safetensors would only repeat it).
    let default_unreachable = !given && crate::io::euroc::dataset_folder_problem(dataset).is_some();
    let export = match frontend_path_problem(&frontend, given) {
        _ if default_unreachable => None,
        Some(p) => {
            report.problems.push(p);
            None
        }
        None => match read_export(&frontend) {
            Ok(x) => Some(x),
            Err(e) => {
                report.problems.push(e.to_string());
                None
            }
        },
    };

    if let Some(ds) = &ds {
        let missing = ds.missing_images();
        if let Some(first) = missing.first() {
            report.warnings.push(format!(
                "{} of {} images listed in cam0/data.csv are missing (first: {})",
                missing.len(),
                ds.images().len(),
                first.display()
            ));
        }
        if ds.groundtruth().is_none() {
            report.warnings.push("no ground truth (mav0/state_groundtruth_estimate0/data.csv): `evaluate` cannot align the (monocular, scale-free) estimate to a ground-truth cloud without it".into());
        }
        report.data = Some(DatasetSummary {
            images: ds.images().len(),
            missing_images: missing.len(),
            groundtruth_samples: ds.groundtruth().map_or(0, |g| g.len()),
            has_pointcloud: ds.pointcloud_path().is_some(),
            camera_resolution: ds.cam0().camera.resolution,
        });
    }

    if let Some(x) = &export {
        report.export = Some(summarize(x));
        if x.e == 0 {
            report.problems.push(format!(
                "{}: the export has no edges (ii/jj are empty): nothing to reconstruct",
                frontend.display()
            ));
        } else if x.weight.iter().all(|w| *w <= 0.0) {
            report.problems.push(format!(
                "{}: tensor 'weight': every one of the {} edges has weight 0 everywhere: \
                 nothing to reconstruct",
                frontend.display(),
                x.e
            ));
        }
        // The contract's non-finite rule for `upmask` is applied when a keyframe's logits are
        // decoded (the tensor stays mapped): decode every keyframe once, as `reconstruct`
        // will, so that `check` refuses what `reconstruct` would.
        if let Some(e) = (0..x.n).find_map(|k| x.upmask_frame(k).err()) {
            report.problems.push(e.to_string());
        }
        // DEFLATE `.npz` entries are held whole once read: the header says which.
        let inflated = memory::export_dims(&frontend)
            .ok()
            .flatten()
            .map_or(0, |d| d.inflated);
        report.memory = Some(memory::estimate(x.n, x.e, x.h, x.w).with_inflated(inflated));
        if let Some(s) = &report.export {
            if !s.isolated_keyframes.is_empty() {
                report.warnings.push(format!(
                    "{} keyframe(s) touched by no edge will be left out: {:?}",
                    s.isolated_keyframes.len(),
                    s.isolated_keyframes
                ));
            }
        }
    }

    if let (Some(ds), Some(x)) = (&ds, &export) {
        match_keyframes(ds, x, &mut report);
    }
    report
}

fn summarize(x: &FrontendExport) -> ExportSummary {
    let mut degree = vec![0usize; x.n];
    for (&i, &j) in x.ii.iter().zip(&x.jj) {
        degree[i] += 1;
        degree[j] += 1;
    }
    let lo = degree.iter().copied().min().unwrap_or(0) as f64;
    let hi = degree.iter().copied().max().unwrap_or(0) as f64;
    let mean = if x.n > 0 {
        degree.iter().sum::<usize>() as f64 / x.n as f64
    } else {
        0.0
    };
    let first = x.timestamps.first().copied().unwrap_or(0);
    let last = x.timestamps.last().copied().unwrap_or(0);
    ExportSummary {
        keyframes: x.n,
        edges: x.e,
        coarse: [x.h, x.w],
        image_size: x.image_size,
        timestamp_span_ns: [first, last],
        duration_s: (last as i128 - first as i128) as f64 * 1e-9,
        edges_per_keyframe: [lo, mean, hi],
        has_damping: x.damping.is_some(),
        has_upmask: x.upmask.is_some(),
        isolated_keyframes: x.isolated_keyframes(),
        metadata: x.metadata.clone(),
    }
}

/// The keyframes (indices) whose timestamp matches no cam0 image within
/// [`IMAGE_MATCH_TOLERANCE_NS`].
pub fn keyframes_without_image(ds: &EurocDataset, timestamps: &[i64]) -> Vec<usize> {
    let stamps = image_stamps(ds);
    timestamps
        .iter()
        .enumerate()
        .filter(|(_, &t)| keyframe_image(ds, &stamps, t).is_none())
        .map(|(k, _)| k)
        .collect()
}

/// The timestamps (ns) of `ds`'s cam0 images, in `data.csv`'s sorted order: what
/// [`keyframe_image`] searches.
pub(crate) fn image_stamps(ds: &EurocDataset) -> Vec<u64> {
    ds.images().iter().map(|(t, _)| *t).collect()
}

/// The cam0 image listed for a keyframe stamped `t` (ns): the nearest of `stamps`
/// ([`image_stamps`]) within [`IMAGE_MATCH_TOLERANCE_NS`]. `None` when no stamp matches
/// (a negative timestamp matches none); the file itself may still be absent.
pub(crate) fn keyframe_image<'a>(ds: &'a EurocDataset, stamps: &[u64], t: i64) -> Option<&'a Path> {
    let t = u64::try_from(t).ok()?;
    let i = nearest_within(stamps, t, IMAGE_MATCH_TOLERANCE_NS)?;
    ds.images().get(i).map(|(_, p)| p.as_path())
}

/// [`keyframe_image`] when its file is there (a regular file): the image the keyframe's
/// colour comes from. `None` also when the listed file is absent, a folder or a FIFO.
pub(crate) fn keyframe_image_file<'a>(
    ds: &'a EurocDataset,
    stamps: &[u64],
    t: i64,
) -> Option<&'a Path> {
    keyframe_image(ds, stamps, t).filter(|p| p.is_file())
}

/// The problem when fewer than half of the keyframes match a cam0 image (the export of
/// another sequence, most likely); `reconstruct` refuses such a pair too.
pub fn image_mismatch_problem(frontend: &Path, n: usize, unmatched: usize) -> Option<String> {
    let matched = n - unmatched;
    (n > 0 && matched * 2 < n).then(|| {
        format!(
            "{}: only {matched} of {n} keyframe timestamps match an image of cam0/data.csv: is this the export of another sequence?",
            frontend.display()
        )
    })
}

/// Matches keyframes to cam0 images (nearest within 1 ms) and to ground-truth poses.
fn match_keyframes(ds: &EurocDataset, x: &FrontendExport, report: &mut CheckReport) {
    let unmatched = keyframes_without_image(ds, &x.timestamps);
    let stamps = image_stamps(ds);
    // As reconstruct counts them: a listed image whose file is missing gives no colour.
    report.keyframes_with_image = x
        .timestamps
        .iter()
        .filter(|&&t| keyframe_image_file(ds, &stamps, t).is_some())
        .count();
    for &t in &x.timestamps {
        if let Ok(t) = u64::try_from(t) {
            if ds.world_from_cam_at(t, StampMatch::default()).is_some() {
                report.keyframes_with_groundtruth += 1;
            }
        }
    }
    if let Some(p) = image_mismatch_problem(&report.frontend, x.n, unmatched.len()) {
        report.problems.push(p);
    } else if !unmatched.is_empty() {
        report.warnings.push(format!(
            "{} keyframe(s) have no cam0 image (they will be grey): first keyframe {}",
            unmatched.len(),
            unmatched[0]
        ));
    }
    if ds.groundtruth().is_some() && report.keyframes_with_groundtruth < x.n {
        report.warnings.push(format!(
            "{} of {} keyframes have no ground-truth pose (outside its time span, or in a gap \
             of it; 2.5 ms tolerance)",
            x.n - report.keyframes_with_groundtruth,
            x.n
        ));
    }
    let [w, h] = ds.cam0().camera.resolution;
    match scan_keyframe_images(ds, &x.timestamps) {
        Ok(mis_sized) => {
            if let Some((k, path, (iw, ih))) = mis_sized.first() {
                report.warnings.push(format!(
                    "{} keyframe image(s) are not of cam0/sensor.yaml's resolution [{w}, {h}] \
                     (they will be grey): first {} ({iw} x {ih}, keyframe {k})",
                    mis_sized.len(),
                    path.display()
                ));
            }
        }
        Err(e) => report.problems.push(e),
    }
}

/// A keyframe whose cam0 image is not of cam0's resolution: `(keyframe, file, (w, h))`.
pub type MisSizedImage = (usize, PathBuf, (u32, u32));

/// Reads every keyframe's cam0 image as `reconstruct`'s colouring will: the header, and when
/// its size is cam0's resolution the whole body (a truncated one is found, not only a bad
/// header). Returns the keyframes whose image is of another size (`(keyframe, file, (w, h))`;
/// they are fused grey, `image_size_mismatch`), or the first image that cannot be read, as a
/// one-line message naming the file and the keyframe. Keyframes without an image are skipped.
pub fn scan_keyframe_images(
    ds: &EurocDataset,
    timestamps: &[i64],
) -> Result<Vec<MisSizedImage>, String> {
    let stamps = image_stamps(ds);
    let mut mis_sized = Vec::new();
    for (k, &t) in timestamps.iter().enumerate() {
        let read = keyframe_gray(ds, &stamps, t).map_err(|e| format!("{e} (keyframe {k})"))?;
        if let KeyframeGray::WrongSize(path, size) = read {
            mis_sized.push((k, path, size));
        }
    }
    Ok(mis_sized)
}

/// A keyframe's cam0 image as [`keyframe_gray`] reads it.
pub(crate) enum KeyframeGray {
    /// No image within the matching tolerance, or its file is absent (or not a regular file).
    Missing,
    /// The image's size `(w, h)` is not cam0's `resolution` (it is not decoded).
    WrongSize(PathBuf, (u32, u32)),
    /// The decoded image, 8-bit grey.
    Gray(image::GrayImage),
}

/// Reads the cam0 image of the keyframe stamped `t` (ns): the header first — an image of
/// another size than the calibration's would be remapped with the wrong geometry, and a
/// huge one is not decoded at all — then, when its size is cam0's, the whole body (a
/// truncated image is found, not only a bad header). An error, one line naming the file,
/// when the file exists but cannot be read. `check`, `reconstruct`'s pre-BA scan and the
/// fusion's colouring all read images through it.
pub(crate) fn keyframe_gray(
    ds: &EurocDataset,
    stamps: &[u64],
    t: i64,
) -> Result<KeyframeGray, String> {
    let Some(path) = keyframe_image_file(ds, stamps, t) else {
        return Ok(KeyframeGray::Missing);
    };
    let [w, h] = ds.cam0().camera.resolution;
    let (iw, ih) = image::image_dimensions(path)
        .map_err(|e| format!("{}: cannot read image: {e}", path.display()))?;
    if (iw as usize, ih as usize) != (w, h) {
        return Ok(KeyframeGray::WrongSize(path.to_path_buf(), (iw, ih)));
    }
    crate::io::euroc::load_gray(path)
        .map(KeyframeGray::Gray)
        .map_err(|e| e.to_string())
}

/// Index of the element of sorted `stamps` nearest to `t`, if within `tol` (ties go to the
/// earlier stamp).
pub(crate) fn nearest_within(stamps: &[u64], t: u64, tol: u64) -> Option<usize> {
    let i = stamps.partition_point(|&s| s < t);
    let mut best: Option<(u64, usize)> = None;
    for k in [i.checked_sub(1), Some(i)].into_iter().flatten() {
        if let Some(&s) = stamps.get(k) {
            let d = s.abs_diff(t);
            if d <= tol && best.is_none_or(|(bd, _)| d < bd) {
                best = Some((d, k));
            }
        }
    }
    best.map(|(_, k)| k)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_export_of_a_mav0_argument_is_the_sequence_folders() {
        let dir = tempfile::tempdir().unwrap();
        let seq = dir.path().join("seq");
        std::fs::create_dir_all(seq.join("mav0/cam0")).unwrap();
        let mav0 = seq.join("mav0");
        assert_eq!(default_frontend(&seq), seq.join("frontend.safetensors"));
        assert_eq!(default_frontend(&mav0), seq.join("frontend.safetensors"));
        // Where earlier builds looked, when only that one exists.
        std::fs::write(mav0.join("frontend.safetensors"), b"x").unwrap();
        assert_eq!(default_frontend(&mav0), mav0.join("frontend.safetensors"));
        std::fs::write(seq.join("frontend.safetensors"), b"x").unwrap();
        assert_eq!(default_frontend(&mav0), seq.join("frontend.safetensors"));
    }

    #[test]
    fn a_missing_or_folder_export_names_the_option_that_gave_it() {
        let dir = tempfile::tempdir().unwrap();
        let ds = dir.path();
        let default = default_frontend(ds);
        let given = ds.join("mine.npz");
        assert_eq!(
            frontend_path_problem(&default, false),
            Some(format!(
                "{}: not found (the default export DATASET/frontend.safetensors; name another with --frontend)",
                default.display()
            ))
        );
        assert_eq!(
            frontend_path_problem(&given, true),
            Some(format!(
                "{}: not found (given by --frontend)",
                given.display()
            ))
        );
        std::fs::create_dir(&given).unwrap();
        assert_eq!(
            frontend_path_problem(&given, true),
            Some(format!(
                "{}: is a folder, expected a file (given by --frontend)",
                given.display()
            ))
        );
        #[cfg(unix)]
        {
            // A FIFO would block the reader's open: refused by its kind, never opened.
            let fifo = ds.join("fifo.safetensors");
            let c = std::ffi::CString::new(fifo.as_os_str().as_encoded_bytes()).unwrap();
            // SAFETY: `c` is a valid NUL-terminated path.
            assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
            assert_eq!(
                frontend_path_problem(&fifo, true),
                Some(format!(
                    "{}: not a regular file (a FIFO) (given by --frontend)",
                    fifo.display()
                ))
            );
        }
        std::fs::write(&default, b"x").unwrap();
        assert_eq!(frontend_path_problem(&default, false), None);
        // A file where a folder of the path should be (ENOTDIR): in words, with the origin.
        let under_file = default.join("x.safetensors");
        assert_eq!(
            frontend_path_problem(&under_file, true),
            Some(format!(
                "{}: not found: a folder in its path is a file (given by --frontend)",
                under_file.display()
            ))
        );
        // `check` reports it as its one export problem (the dataset's own problem aside).
        std::fs::remove_file(&default).unwrap();
        let r = check(ds, None);
        let p: Vec<_> = r
            .problems
            .iter()
            .filter(|p| p.contains("frontend"))
            .collect();
        assert_eq!(p.len(), 1, "{:?}", r.problems);
        assert!(p[0].ends_with("name another with --frontend)"), "{}", p[0]);
        let r = check(ds, Some(&given));
        assert!(
            r.problems
                .iter()
                .any(|p| p.ends_with("is a folder, expected a file (given by --frontend)")),
            "{:?}",
            r.problems
        );
    }

    #[test]
    fn nearest_within_tolerance() {
        let s = [100, 200, 300];
        assert_eq!(nearest_within(&s, 205, 10), Some(1));
        assert_eq!(nearest_within(&s, 250, 10), None);
        assert_eq!(nearest_within(&s, 0, 100), Some(0));
        assert_eq!(nearest_within(&s, 399, 100), Some(2));
        assert_eq!(nearest_within(&[], 5, 100), None);
    }
}
