//! `pvfusion synth` through the binary: the output passes `check`, and bad options fail.

use crate::util::{pvfusion, stderr, stdout};

#[test]
fn tiny_sequence_passes_check() {
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("seq");
    let o = pvfusion()
        .args(["synth", "--preset", "tiny", "--seed", "3", "--out"])
        .arg(&seq)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(stdout(&o).contains("8 keyframes"), "{}", stdout(&o));
    let o = pvfusion().arg("check").arg(&seq).output().unwrap();
    assert_eq!(o.status.code(), Some(0), "{}\n{}", stdout(&o), stderr(&o));
    assert!(
        stdout(&o).contains("with ground truth: 8 of 8"),
        "{}",
        stdout(&o)
    );
    assert!(stdout(&o).contains("upmask:    present"), "{}", stdout(&o));
}

#[test]
fn bad_resolution_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let o = pvfusion()
        .args([
            "synth",
            "--preset",
            "tiny",
            "--resolution",
            "100x130",
            "--out",
        ])
        .arg(dir.path().join("s"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("multiples of 8"), "{}", stderr(&o));
    assert!(!dir.path().join("s").exists());
}
