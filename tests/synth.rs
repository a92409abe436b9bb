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

/// `synth --out` never overwrites a dataset it did not write: a folder holding a front-end
/// export and a `mav0/` without synth's `truth/` is refused with one line and left as it
/// was. Its own previous output is replaced whole: a shorter sequence leaves no images of
/// the longer one behind.
#[test]
fn synth_refuses_a_foreign_dataset_and_replaces_its_own() {
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("seq");
    let run = |keyframes: &str| {
        pvfusion()
            .args(["-q", "synth", "--preset", "tiny", "--seed", "2"])
            .args(["--keyframes", keyframes, "--out"])
            .arg(&seq)
            .output()
            .unwrap()
    };
    let o = run("8");
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let pngs = |p: &std::path::Path| {
        std::fs::read_dir(p.join("mav0/cam0/data"))
            .unwrap()
            .filter(|e| {
                e.as_ref()
                    .unwrap()
                    .path()
                    .extension()
                    .is_some_and(|x| x == "png")
            })
            .count()
    };
    assert_eq!(pngs(&seq), 8);
    let o = run("4");
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(
        pngs(&seq),
        4,
        "the longer sequence's images were left behind"
    );
    let rows = std::fs::read_to_string(seq.join("mav0/cam0/data.csv")).unwrap();
    assert_eq!(rows.lines().filter(|l| !l.starts_with('#')).count(), 4);
    let leftovers: Vec<_> = std::fs::read_dir(&seq)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .filter(|n| n.to_string_lossy().contains(".tmp-"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");

    // A "real" dataset: the same files without synth's truth/.
    std::fs::remove_dir_all(seq.join("truth")).unwrap();
    let before = crate::robustness::snapshot(&seq);
    let o = run("4");
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(
        err.contains("synth did not write") && err.contains("frontend.safetensors"),
        "{err}"
    );
    assert!(
        crate::robustness::snapshot(&seq) == before,
        "the dataset was changed"
    );
}

/// Runs `synth --preset tiny --keyframes 40` into `out` with the signal dispositions `set`
/// (the test runner's own may be "ignored": a background `cargo test` ignores SIGINT), waits
/// for its staging folder and sends `signal`; returns the finished process's output.
#[cfg(unix)]
fn synth_signalled(
    out: &std::path::Path,
    set: &'static [(libc::c_int, libc::sighandler_t)],
    signal: libc::c_int,
) -> std::process::Output {
    use std::os::unix::process::CommandExt;
    use std::time::{Duration, Instant};
    let mut cmd = std::process::Command::new(assert_cmd::cargo::cargo_bin("pvfusion"));
    cmd.args([
        "-q",
        "synth",
        "--preset",
        "tiny",
        "--keyframes",
        "40",
        "--out",
    ])
    .arg(out)
    .stderr(std::process::Stdio::piped());
    // SAFETY: signal(2) is async-signal-safe, as pre_exec requires.
    unsafe {
        cmd.pre_exec(move || {
            for &(sig, how) in set {
                libc::signal(sig, how);
            }
            Ok(())
        });
    }
    let mut child = cmd.spawn().unwrap();
    let staging = |out: &std::path::Path| {
        std::fs::read_dir(out).ok().is_some_and(|d| {
            d.flatten()
                .any(|e| e.file_name().to_string_lossy().starts_with(".synth.tmp-"))
        })
    };
    let t0 = Instant::now();
    while !staging(out) {
        assert!(t0.elapsed() < Duration::from_secs(60), "no staging folder");
        assert!(child.try_wait().unwrap().is_none(), "synth ended first");
        std::thread::sleep(Duration::from_millis(2));
    }
    // SAFETY: kill(2) on our own child's pid.
    assert_eq!(unsafe { libc::kill(child.id() as libc::pid_t, signal) }, 0);
    child.wait_with_output().unwrap()
}

/// Ctrl-C (SIGINT) or SIGTERM in the middle of writing removes the run's staging folder and
/// ends the process by that signal (so a shell sees it as interrupted): before, a hidden
/// `.synth.tmp-<pid>` (or reconstruct's `.reconstruct.tmp-<pid>`, hundreds of MB) stayed
/// behind until a later successful run into the same folder.
#[cfg(unix)]
#[test]
fn an_interrupted_run_leaves_no_staging_folder_behind() {
    use std::os::unix::process::ExitStatusExt;
    const DEFAULT: &[(libc::c_int, libc::sighandler_t)] = &[
        (libc::SIGINT, libc::SIG_DFL),
        (libc::SIGTERM, libc::SIG_DFL),
    ];
    for signal in [libc::SIGINT, libc::SIGTERM] {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("seq");
        let o = synth_signalled(&out, DEFAULT, signal);
        assert_eq!(
            o.status.signal(),
            Some(signal),
            "{:?} {}",
            o.status,
            stderr(&o)
        );
        assert_eq!(stderr(&o).trim(), "error: interrupted");
        let left: Vec<_> = std::fs::read_dir(&out)
            .unwrap()
            .flatten()
            .map(|e| e.file_name())
            .collect();
        assert!(left.is_empty(), "{left:?}");
    }
}

/// A signal the parent set to be ignored (`nohup` ignores SIGHUP) stays ignored: the run
/// goes on to the end. Before, the blocked-and-waited signal ended it (exit 129).
#[cfg(unix)]
#[test]
fn a_signal_the_parent_ignores_does_not_end_the_run() {
    const NOHUP: &[(libc::c_int, libc::sighandler_t)] = &[(libc::SIGHUP, libc::SIG_IGN)];
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("seq");
    let o = synth_signalled(&out, NOHUP, libc::SIGHUP);
    assert_eq!(o.status.code(), Some(0), "{:?} {}", o.status, stderr(&o));
    assert!(out.join("frontend.safetensors").is_file());
}
