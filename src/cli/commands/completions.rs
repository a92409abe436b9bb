//! `pvfusion completions SHELL`: the shell completion script, generated from the same clap
//! definition the parser uses, so it always knows every subcommand and option.

use std::io::Write;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::CommandFactory;

use crate::cli::args::{Cli, CompletionsArgs};

/// Writes the script for `a.shell` to standard output.
pub fn run(a: &CompletionsArgs) -> Result<ExitCode> {
    // Generated into memory first: clap_complete panics on a failed write, and a full disk
    // or a closed stream should be an error line like any other.
    let mut script = Vec::new();
    clap_complete::generate(a.shell, &mut Cli::command(), "pvfusion", &mut script);
    let mut out = std::io::stdout().lock();
    out.write_all(&script)
        .and_then(|()| out.flush())
        .context("standard output: cannot write the completion script")?;
    Ok(ExitCode::SUCCESS)
}
