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
        "completions",
    ] {
        assert!(out.contains(sub), "missing {sub} in help:\n{out}");
    }
}

/// The completion scripts know every subcommand and option, and bash's is valid bash.
#[test]
fn completion_scripts_cover_the_interface() {
    for shell in ["bash", "zsh", "fish", "elvish", "powershell"] {
        let o = pvfusion().args(["completions", shell]).output().unwrap();
        assert!(o.status.success(), "{shell}: {}", crate::util::stderr(&o));
        let script = stdout(&o);
        for word in [
            "reconstruct",
            "remesh",
            "evaluate",
            "demo",
            "max-uncertainty-rel",
        ] {
            assert!(script.contains(word), "{shell}: no {word}");
        }
    }
    let o = pvfusion().args(["completions", "bash"]).output().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("pvfusion.bash");
    std::fs::write(&p, &o.stdout).unwrap();
    let check = std::process::Command::new("bash")
        .arg("-n")
        .arg(&p)
        .output();
    if let Ok(c) = check {
        assert!(
            c.status.success(),
            "bash -n: {}",
            String::from_utf8_lossy(&c.stderr)
        );
    }
    let o = pvfusion().args(["completions", "tcsh"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    #[cfg(target_os = "linux")]
    {
        // A full disk is an error line and exit code 2, not a panic.
        let full = std::fs::File::create("/dev/full").unwrap();
        let o = std::process::Command::new(assert_cmd::cargo::cargo_bin("pvfusion"))
            .args(["completions", "bash"])
            .stdout(full)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2));
        let err = crate::util::stderr(&o);
        assert!(
            err.starts_with("error: standard output:") && !err.contains("panicked"),
            "{err}"
        );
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

/// A path that is not UTF-8 is refused in one line before any work: before, `reconstruct`
/// ran the BA, the fusion and the meshing and then failed on report.json ("path contains
/// invalid UTF-8 characters", naming no argument), and `demo` left partial folders.
#[cfg(unix)]
#[test]
fn a_path_that_is_not_utf8_is_refused_before_any_work() {
    use std::os::unix::ffi::OsStrExt;
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join(std::ffi::OsStr::from_bytes(b"bad\xffname"));
    let o = crate::util::pvfusion()
        .arg("reconstruct")
        .arg(&bad)
        .arg("--out")
        .arg(dir.path().join("r"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = crate::util::stderr(&o);
    assert!(err.contains("bad\u{FFFD}name: not valid UTF-8"), "{err}");
    assert_eq!(err.lines().count(), 1, "{err}");
    let o = crate::util::pvfusion()
        .args(["demo", "--preset", "tiny", "--out"])
        .arg(&bad)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(!bad.exists(), "demo wrote into the refused folder");
}

/// clap's tip for a negative option value ("use '-- -1'") would turn the value into a
/// positional argument; the one-line error gives the form that works.
#[test]
fn a_negative_option_value_gets_a_tip_that_works() {
    let o = crate::util::pvfusion()
        .args(["reconstruct", "x", "--out", "y", "--voxel-size", "-1"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = crate::util::stderr(&o);
    assert!(err.contains("write it as --option=-1"), "{err}");
    assert!(!err.contains("'-- -1'"), "{err}");
    let o = crate::util::pvfusion()
        .args(["reconstruct", "x", "--out", "y", "--voxel-size=-1"])
        .output()
        .unwrap();
    assert!(
        crate::util::stderr(&o).contains("--voxel-size"),
        "{}",
        crate::util::stderr(&o)
    );
}
