//! `pvfusion synth`.

use std::process::ExitCode;

use anyhow::{bail, Result};
use pvfusion::synth::{self, Preset, SynthOptions};

use crate::cli::args::SynthArgs;
use crate::cli::progress::StageBars;

/// Parses `HxW` (e.g. `384x512`).
fn parse_hw(s: &str) -> Result<[usize; 2]> {
    let Some((h, w)) = s.split_once(['x', 'X']) else {
        bail!("--resolution `{s}`: expected HxW, e.g. 384x512");
    };
    let (Ok(h), Ok(w)) = (h.trim().parse::<usize>(), w.trim().parse::<usize>()) else {
        bail!("--resolution `{s}`: expected HxW with positive integers, e.g. 384x512");
    };
    if h == 0 || w == 0 || h % 8 != 0 || w % 8 != 0 {
        bail!("--resolution `{s}`: both sides must be positive multiples of 8");
    }
    Ok([h, w])
}

/// Writes the sequence and prints a one-paragraph summary.
pub fn run(a: &SynthArgs, quiet: bool) -> Result<ExitCode> {
    let preset: Preset = a.preset.parse()?;
    let mut opts = SynthOptions::new(preset, a.seed);
    opts.keyframes = a.keyframes;
    opts.image_size = a.resolution.as_deref().map(parse_hw).transpose()?;
    let ok = |x: f64| x.is_finite() && x >= 0.0;
    if !ok(a.noise) || !ok(a.outliers) || !ok(a.shared_error) {
        bail!("--noise, --outliers and --shared-error must be finite and non-negative");
    }
    opts.noise_scale = a.noise;
    opts.outlier_scale = a.outliers;
    opts.shared_scale = a.shared_error;
    let bars = StageBars::new(quiet);
    let s = synth::generate(&opts, &a.out, &|stage, done, total| {
        bars.report(stage, done, total)
    })?;
    drop(bars);
    if !quiet {
        println!(
            "wrote {}: {} keyframes, {} edges, coarse {}x{}, images {}x{}, {} ground-truth points ({} observed), {:.1} MB",
            a.out.display(),
            s.keyframes,
            s.edges,
            s.coarse[0],
            s.coarse[1],
            s.image_size[0],
            s.image_size[1],
            s.gt_points,
            s.observed_points,
            s.bytes_written as f64 / 1e6
        );
        println!("next: pvfusion reconstruct {} --out <DIR>", a.out.display());
    }
    Ok(ExitCode::SUCCESS)
}
