//! `pvfusion demo`.

use std::process::ExitCode;

use anyhow::{bail, Result};
use pvfusion::pipeline::demo::{demo, demo_text, DemoInput, DemoParams};
use pvfusion::pipeline::evaluate::{parse_bounds, sweep_text};
use pvfusion::synth::{Preset, SynthOptions};

use crate::cli::args::DemoArgs;
use crate::cli::commands::reconstruct::positive_or_none;
use crate::cli::progress::StageBars;

/// Runs the comparison and prints the table and the sweep.
pub fn run(a: &DemoArgs, quiet: bool) -> Result<ExitCode> {
    let input = match &a.dataset {
        Some(d) => DemoInput::Dataset(d.clone()),
        None => {
            let preset: Preset = a.preset.parse()?;
            DemoInput::Synth(SynthOptions::new(preset, a.seed))
        }
    };
    if a.paper_bound.is_nan() || a.paper_bound <= 0.0 {
        bail!("--paper-bound must be positive, got {}", a.paper_bound);
    }
    let mut p = DemoParams::new(input, a.out.clone());
    p.fusion.carve_sigma = positive_or_none("--carve-sigma", a.carve_sigma)?;
    p.paper_bound = a.paper_bound;
    p.observed_gt = a.observed_gt.clone();
    p.sweep_bounds = parse_bounds(&a.sweep_bounds)
        .map_err(|e| anyhow::anyhow!("{}", e.to_string().replace("--bounds", "--sweep-bounds")))?;
    let bars = StageBars::new(quiet);
    let r = demo(&p, &|stage, done, total| bars.report(stage, done, total))?;
    drop(bars);
    if !quiet {
        for w in r.trajectory.warnings() {
            eprintln!("warning: {w}");
        }
        print!("{}", demo_text(&r));
        println!();
        print!("{}", sweep_text(&r.sweep));
        println!(
            "wrote {} (demo.json, demo.txt, sweep/, one folder per method)",
            a.out.display()
        );
    }
    Ok(ExitCode::SUCCESS)
}
