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
