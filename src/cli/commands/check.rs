//! `pvfusion check`.

use std::process::ExitCode;

use anyhow::Result;

use pvfusion::pipeline::memory;

use crate::cli::args::CheckArgs;
use crate::cli::EXIT_FAILURE;

/// The summary on stdout; every problem on stderr; exit 2 when unusable.
pub fn run(a: &CheckArgs, quiet: bool) -> Result<ExitCode> {
    let budget = memory::budget_from_option(a.max_memory.as_deref()).map_err(anyhow::Error::msg)?;
    let mut report = pvfusion::pipeline::check(&a.dataset, a.frontend.as_deref());
    if let Some(est) = &report.memory {
        if let Err(msg) = memory::check_budget(&report.frontend, est, &budget) {
            report.problems.push(msg);
        }
    }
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
