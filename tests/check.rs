//! `pvfusion check` through the binary, on a good pair and on broken inputs.

use std::sync::Arc;

use pvfusion::io::frontend::Upmask;

use crate::util::{mini_dataset, pvfusion, small_export, stderr, stdout, write};

#[test]
fn good_pair_is_usable_and_summarised() {
    let ds = mini_dataset();
    write(&ds.path().join("frontend.safetensors"), &small_export());
    let o = pvfusion().arg("check").arg(ds.path()).output().unwrap();
    let out = stdout(&o);
    assert_eq!(o.status.code(), Some(0), "{out}\n{}", stderr(&o));
    for needle in [
        "keyframes: 3",
        "edges:     4",
        "coarse:    2 x 3",
        "image:     16 x 24",
        "with image:        3 of 3",
        "with ground truth: 3 of 3",
        "upmask:    absent",
        "usable: yes",
    ] {
        assert!(out.contains(needle), "missing {needle:?} in\n{out}");
    }
    // A listed image whose file is missing gives that keyframe no colour, as reconstruct
    // counts it: before, check still said "3 of 3".
    let first = std::fs::read_dir(ds.path().join("mav0/cam0/data"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .min()
        .unwrap();
    std::fs::remove_file(first).unwrap();
    let o = pvfusion().arg("check").arg(ds.path()).output().unwrap();
    let out = stdout(&o);
    assert!(
        out.contains("with image:        2 of 3"),
        "{out}\n{}",
        stderr(&o)
    );
    // The dataset given as its mav0/ (docs/formats.md): the default export is the one
    // beside mav0/, not mav0/frontend.safetensors.
    let o = pvfusion()
        .arg("check")
        .arg(ds.path().join("mav0"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}\n{}", stdout(&o), stderr(&o));
    assert!(stdout(&o).contains("usable: yes"), "{}", stdout(&o));
}

#[test]
fn npz_export_is_accepted_with_frontend_flag_and_json() {
    let ds = mini_dataset();
    let f = ds.path().join("export.npz");
    write(&f, &small_export());
    let o = pvfusion()
        .arg("check")
        .arg(ds.path())
        .arg("--frontend")
        .arg(&f)
        .arg("--json")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["export"]["keyframes"], 3);
    assert_eq!(v["keyframes_with_image"], 3);
    assert!(v["memory"]["total"].as_u64().unwrap() > 0);
}

#[test]
fn check_refuses_what_reconstruct_refuses() {
    // Each export passes the header and shape checks but cannot be reconstructed; `check`
    // must say so (exit 2, the reason named) rather than "usable: yes".
    let nan_upmask = {
        let mut x = small_export();
        let mut m = vec![0.0f32; x.n * 576 * x.h * x.w];
        m[576 * x.h * x.w + 5] = f32::NAN; // keyframe 1
        x.upmask = Some(Upmask::InMemory(Arc::new(m)));
        x
    };
    let negative_damping = {
        let mut x = small_export();
        x.damping = Some(vec![-100.0; x.n * x.h * x.w]);
        x
    };
    let no_edges = {
        let mut x = small_export();
        (x.ii, x.jj, x.e) = (vec![], vec![], 0);
        (x.target, x.weight) = (vec![], vec![]);
        x
    };
    let weightless = {
        let mut x = small_export();
        x.weight.iter_mut().for_each(|w| *w = 0.0);
        x
    };
    for (x, words) in [
        (nan_upmask, &["'upmask'", "keyframe 1", "NaN"][..]),
        (negative_damping, &["'damping'", "negative"][..]),
        (no_edges, &["no edges"][..]),
        (weightless, &["'weight'", "weight 0 everywhere"][..]),
    ] {
        let ds = mini_dataset();
        write(&ds.path().join("frontend.safetensors"), &x);
        if words[0] == "'weight'" {
            // reconstruct names the same cause (not "no edges").
            let o = pvfusion()
                .arg("reconstruct")
                .arg(ds.path())
                .arg("--out")
                .arg(ds.path().join("out"))
                .output()
                .unwrap();
            let err = stderr(&o);
            assert_eq!(o.status.code(), Some(2), "{err}");
            assert!(
                err.contains("'weight'") && !err.contains("no edges"),
                "{err}"
            );
        }
        let o = pvfusion().arg("check").arg(ds.path()).output().unwrap();
        let (out, err) = (stdout(&o), stderr(&o));
        assert_eq!(o.status.code(), Some(2), "{words:?}\n{out}\n{err}");
        for w in words {
            assert!(
                err.contains(w) || out.contains(w),
                "missing {w:?}:\n{out}\n{err}"
            );
        }
        assert!(
            !out.contains("usable: yes") && !err.contains("panicked"),
            "{out}\n{err}"
        );
    }
}

#[test]
fn extreme_timestamps_give_a_positive_time_span() {
    // Strictly increasing i64 stamps spanning the whole range: the span is computed without
    // an i64 overflow (which wrapped to a negative span, or panicked in a debug build).
    let ds = mini_dataset();
    let mut x = small_export();
    x.timestamps = vec![i64::MIN, 0, i64::MAX];
    write(&ds.path().join("frontend.safetensors"), &x);
    let o = pvfusion()
        .arg("check")
        .arg(ds.path())
        .arg("--json")
        .output()
        .unwrap();
    assert!(!stderr(&o).contains("panicked"), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let span = v["export"]["duration_s"].as_f64().unwrap();
    assert!((span / 18.446744073709552e9 - 1.0).abs() < 1e-12, "{span}");
}

#[test]
fn broken_export_names_file_tensor_and_fault() {
    let ds = mini_dataset();
    let mut x = small_export();
    x.weight[7] = 1.5;
    write(&ds.path().join("frontend.safetensors"), &x);
    let o = pvfusion().arg("check").arg(ds.path()).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o);
    assert!(
        err.contains("frontend.safetensors") && err.contains("'weight'") && err.contains("1.5"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn missing_export_and_missing_dataset_are_both_reported() {
    let dir = tempfile::tempdir().unwrap();
    let o = pvfusion().arg("check").arg(dir.path()).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o);
    let lines: Vec<_> = err.lines().filter(|l| l.starts_with("error:")).collect();
    assert_eq!(lines.len(), 2, "expected two reasons:\n{err}");
    assert!(err.contains("cam0"), "{err}");
    let default = dir.path().join("frontend.safetensors");
    let want = format!(
        "error: {}: not found (the default export DATASET/frontend.safetensors; name another with --frontend)",
        default.display()
    );
    assert!(lines.contains(&want.as_str()), "{err}");
}

/// A dataset path that is not a folder is one problem in words — not a second one about the
/// default export inside it, and never `Not a directory (os error 20)`; `reconstruct` says it
/// in the same words.
#[test]
fn a_dataset_that_is_not_a_folder_is_one_problem_in_words() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("afile");
    std::fs::write(&file, b"x").unwrap();
    let nope = dir.path().join("nope");
    for (ds, fault) in [
        (&file, "is a file, expected a folder"),
        (&nope, "not found"),
    ] {
        let want = format!(
            "error: {}: {fault} (the EuRoC sequence folder)",
            ds.display()
        );
        let o = pvfusion().arg("check").arg(ds).output().unwrap();
        assert_eq!(o.status.code(), Some(2));
        let err = stderr(&o);
        let lines: Vec<_> = err.lines().filter(|l| l.starts_with("error:")).collect();
        assert_eq!(lines, [want.as_str()], "{err}");
        let o = pvfusion()
            .arg("reconstruct")
            .arg(ds)
            .arg("--out")
            .arg(dir.path().join("rec"))
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2));
        assert_eq!(stderr(&o).trim_end(), want);
    }
}

#[test]
fn export_of_another_sequence_is_refused() {
    let ds = mini_dataset();
    let mut x = small_export();
    x.timestamps = vec![1, 2, 3];
    write(&ds.path().join("frontend.safetensors"), &x);
    let o = pvfusion().arg("check").arg(ds.path()).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("only 0 of 3 keyframe timestamps match"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn truncated_export_is_refused_without_panic() {
    let ds = mini_dataset();
    let f = ds.path().join("frontend.safetensors");
    write(&f, &small_export());
    let bytes = std::fs::read(&f).unwrap();
    std::fs::write(&f, &bytes[..bytes.len() / 2]).unwrap();
    let o = pvfusion().arg("check").arg(ds.path()).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o);
    assert!(
        err.contains("frontend.safetensors") && !err.contains("panicked"),
        "{err}"
    );
}

/// A damaged image of any keyframe (not only the first) is found by `check`, as
/// `reconstruct` would find it when colouring.
#[test]
fn a_truncated_later_image_is_refused_by_check_and_reconstruct() {
    let dir = tempfile::tempdir().unwrap();
    let seq = crate::util::synth_tiny(dir.path());
    let mut pngs: Vec<_> = std::fs::read_dir(seq.join("mav0/cam0/data"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    pngs.sort();
    let bytes = std::fs::read(&pngs[4]).unwrap();
    std::fs::write(&pngs[4], &bytes[..bytes.len() / 2]).unwrap();
    let o = pvfusion().arg("check").arg(&seq).output().unwrap();
    let (out, err) = (stdout(&o), stderr(&o));
    assert_eq!(o.status.code(), Some(2), "{out}{err}");
    let name = pngs[4].file_name().unwrap().to_string_lossy().into_owned();
    assert!(err.contains(&name) || out.contains(&name), "{out}{err}");
    let o = pvfusion()
        .arg("reconstruct")
        .arg(&seq)
        .arg("--out")
        .arg(dir.path().join("rec"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains(&name), "{}", stderr(&o));
    // Found before the bundle adjustment: the output folder is not even created.
    assert!(!dir.path().join("rec").exists());
    // Without colours the images are not read, and the run goes through.
    let o = pvfusion()
        .args(["-q", "reconstruct"])
        .arg(&seq)
        .arg("--out")
        .arg(dir.path().join("rec"))
        .arg("--no-color")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
}
