//! Subcommand implementations: validate arguments, call the library, report.

use std::process::ExitCode;

use anyhow::Result;

use super::args::{CheckArgs, Cli, Command};
use super::EXIT_FAILURE;

/// Runs the chosen subcommand.
pub fn run(cli: &Cli) -> Result<ExitCode> {
    let quiet = cli.global.quiet;
    match &cli.command {
        Command::Reconstruct(_) => not_implemented("reconstruct"),
        Command::Remesh(_) => not_implemented("remesh"),
        Command::Evaluate(_) => not_implemented("evaluate"),
        Command::Synth(_) => not_implemented("synth"),
        Command::Check(a) => check(a, quiet),
    }
}

/// Subcommands whose issue has not landed yet say so and exit 2.
fn not_implemented(name: &str) -> Result<ExitCode> {
    eprintln!("error: `pvfusion {name}` is not implemented yet");
    Ok(ExitCode::from(EXIT_FAILURE))
}

/// `pvfusion check`: the summary on stdout; every problem on stderr; exit 2 when unusable.
fn check(a: &CheckArgs, quiet: bool) -> Result<ExitCode> {
    let report = pvfusion::pipeline::check(&a.dataset, a.frontend.as_deref());
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else if !quiet {
        print!("{}", report.to_text());
    }
    if report.is_usable() {
        Ok(ExitCode::SUCCESS)
    } else {
        for p in &report.problems {
            eprintln!("error: {p}");
        }
        Ok(ExitCode::from(EXIT_FAILURE))
    }
}
