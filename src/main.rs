//! The `pvfusion` binary: a thin layer over the library that owns argument parsing,
//! progress bars and error reporting. Every failure prints one line on stderr and exits
//! with code 2; success exits 0.

mod cli;

use std::process::ExitCode;

fn main() -> ExitCode {
    cli::main()
}
