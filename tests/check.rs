//! `pvfusion check` through the binary, on a good pair and on broken inputs.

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
    assert!(err.contains("frontend.safetensors"), "{err}");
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
