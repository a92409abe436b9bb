//! Subcommand implementations: validate arguments, call the library, report.
//! One file per subcommand.

mod check;
mod reconstruct;
mod remesh;
mod synth;

use std::process::ExitCode;

use anyhow::Result;

use super::args::{Cli, Command};
use super::EXIT_FAILURE;

/// Runs the chosen subcommand.
pub fn run(cli: &Cli) -> Result<ExitCode> {
    let quiet = cli.global.quiet;
    match &cli.command {
        Command::Reconstruct(a) => reconstruct::run(a, quiet, cli.global.verbose),
        Command::Remesh(a) => remesh::run(a, quiet),
        Command::Evaluate(_) => not_implemented("evaluate"),
        Command::Synth(a) => synth::run(a, quiet),
        Command::Check(a) => check::run(a, quiet),
    }
}

/// Subcommands whose issue has not landed yet say so and exit 2.
fn not_implemented(name: &str) -> Result<ExitCode> {
    eprintln!("error: `pvfusion {name}` is not implemented yet");
    Ok(ExitCode::from(EXIT_FAILURE))
}
