//! Subcommand implementations: validate arguments, call the library, report.
//! One file per subcommand.

mod check;
mod completions;
mod demo;
mod evaluate;
mod reconstruct;
mod remesh;
mod synth;

use std::process::ExitCode;

use anyhow::Result;

use super::args::{Cli, Command};

/// Runs the chosen subcommand.
pub fn run(cli: &Cli) -> Result<ExitCode> {
    let quiet = cli.global.quiet;
    match &cli.command {
        Command::Reconstruct(a) => reconstruct::run(a, quiet, cli.global.verbose),
        Command::Remesh(a) => remesh::run(a, quiet),
        Command::Evaluate(a) => evaluate::run(a, quiet),
        Command::Synth(a) => synth::run(a, quiet),
        Command::Check(a) => check::run(a, quiet),
        Command::Demo(a) => demo::run(a, quiet),
        Command::Completions(a) => completions::run(a),
    }
}
