//! Command-line behaviour: help, exit codes, unimplemented subcommands.

use crate::util::{pvfusion, stdout};

#[test]
fn help_lists_every_subcommand() {
    let o = pvfusion().arg("--help").output().unwrap();
    assert!(o.status.success());
    let out = stdout(&o);
    for sub in [
        "reconstruct",
        "remesh",
        "evaluate",
        "synth",
        "check",
        "demo",
    ] {
        assert!(out.contains(sub), "missing {sub} in help:\n{out}");
    }
}

#[test]
fn unknown_flag_exits_2() {
    let o = pvfusion().arg("--no-such-flag").output().unwrap();
    assert_eq!(o.status.code(), Some(2));
}

/// Usage errors from the argument parser are one line too, naming the flag.
#[test]
fn usage_errors_are_one_line() {
    for args in [
        &["reconstruct", "somewhere"][..],
        &["--threads", "100000", "check", "somewhere"],
        &[
            "remesh",
            "v.safetensors",
            "--max-uncertainty",
            "1",
            "--max-std",
            "2",
        ],
    ] {
        let o = pvfusion().args(args).output().unwrap();
        let err = crate::util::stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert_eq!(err.trim_end().lines().count(), 1, "{args:?}: {err}");
        assert!(err.starts_with("error: "), "{args:?}: {err}");
    }
}

/// A reader that closes the pipe early (`pvfusion … | head -1`) ends the process quietly
/// (SIGPIPE), never with a panic.
#[test]
fn a_closed_stdout_is_not_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let seq = crate::util::synth_tiny(dir.path());
    for _ in 0..3 {
        let mut child = std::process::Command::new(assert_cmd::cargo::cargo_bin("pvfusion"))
            .arg("check")
            .arg(&seq)
            .arg("--json")
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        drop(child.stdout.take()); // the reader is gone before the first line
        let o = child.wait_with_output().unwrap();
        let err = crate::util::stderr(&o);
        assert!(!err.contains("panicked"), "{err}");
        assert_ne!(o.status.code(), Some(101), "{err}");
    }
}
