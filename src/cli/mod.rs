//! Command-line front end: clap arguments, thread pool, logging level, progress, exit codes.

mod args;
mod commands;
mod progress;

use std::process::ExitCode;

use clap::Parser;

pub use args::Cli;

/// Exit code for bad input, failed validation and unimplemented subcommands.
pub const EXIT_FAILURE: u8 = 2;

/// Parses the command line, runs the subcommand and maps errors to exit code 2.
pub fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            // clap prints help/version to stdout with exit 0, usage errors to stderr.
            let code = if e.use_stderr() { EXIT_FAILURE } else { 0 };
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    if let Some(n) = cli.global.threads {
        if let Err(e) = rayon::ThreadPoolBuilder::new()
            .num_threads(n.max(1))
            .build_global()
        {
            eprintln!("error: cannot set up {n} threads: {e}");
            return ExitCode::from(EXIT_FAILURE);
        }
    }
    match commands::run(&cli) {
        Ok(code) => code,
        Err(e) => {
            // One line: the chain joined with ": ".
            let msg = format!("{e:#}").replace('\n', " ");
            eprintln!("error: {msg}");
            ExitCode::from(EXIT_FAILURE)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    #[test]
    fn cli_definition_is_consistent() {
        Cli::command().debug_assert();
    }
}
