//! `pvfusion evaluate`: argument checks, then `pvfusion::pipeline::evaluate`.

use std::path::Path;
use std::process::ExitCode;

use anyhow::{bail, Result};

use pvfusion::eval::{Cap, IcpOptions, MetricOptions};
use pvfusion::pipeline::evaluate::{
    check_output_paths, check_outputs_not_inputs, check_outputs_outside_dataset, evaluate_files,
    input_files, parse_bounds, report_text, run_sweep, sweep_text, write_outputs, write_sweep,
    AlignSpec, BoundKind, EvaluateError, EvaluateOutputs, EvaluateParams, SweepParams, SWEEP_FILES,
};
use pvfusion::pipeline::memory;

use crate::cli::args::{AlignArg, BoundKindArg, CapArg, EvaluateArgs};
use crate::cli::progress::StageBars;

fn positive(option: &str, v: f64) -> Result<f64> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        bail!("{option}: must be a finite number > 0, got {v}")
    }
}

/// The alignment the options ask for (the rules are in `docs/evaluation.md`).
fn align_spec(a: &EvaluateArgs) -> Result<AlignSpec> {
    match (a.align, &a.trajectory, &a.dataset) {
        (Some(AlignArg::None), None, None) => Ok(AlignSpec::None),
        (Some(AlignArg::None), _, _) => {
            bail!("--align none: conflicts with --trajectory/--dataset (drop one or the other)")
        }
        (Some(AlignArg::Trajectory) | None, Some(t), Some(d)) => Ok(AlignSpec::Trajectory {
            trajectory: t.clone(),
            dataset: d.clone(),
        }),
        (Some(AlignArg::Trajectory) | None, Some(_), None) => bail!(
            "--align trajectory: needs --dataset DATASET (the EuRoC folder with the \
             ground-truth trajectory and cam0's T_BS)"
        ),
        (Some(AlignArg::Trajectory), None, _) | (None, None, Some(_)) => bail!(
            "--align trajectory: needs --trajectory FILE (the estimate's keyframe \
             trajectory, TUM format)"
        ),
        (None, None, None) => bail!(
            "no alignment given: a monocular reconstruction has its own frame and scale; \
             give --trajectory FILE --dataset DATASET, or --align none if the estimate is \
             already in the ground-truth frame"
        ),
    }
}

/// Validated library parameters from the raw arguments.
pub fn params(a: &EvaluateArgs) -> Result<EvaluateParams> {
    let icp = if a.icp {
        let d = IcpOptions::default();
        let max_iterations = a.icp_iterations.unwrap_or(d.max_iterations);
        if max_iterations == 0 {
            bail!("--icp-iterations: must be at least 1");
        }
        Some(IcpOptions {
            max_correspondence_distance: positive(
                "--icp-max-distance",
                a.icp_max_distance.unwrap_or(d.max_correspondence_distance),
            )?,
            max_iterations,
            ..d
        })
    } else {
        None
    };
    Ok(EvaluateParams {
        density_per_m2: positive("--density", a.density)?,
        seed: a.seed,
        align: align_spec(a)?,
        icp,
        metrics: MetricOptions {
            max_distance: positive("--max-distance", a.max_distance)?,
            cap: match a.cap {
                CapArg::Clamp => Cap::Clamp,
                CapArg::Drop => Cap::Drop,
            },
            tau: positive("--tau", a.tau)?,
        },
        observed_only: match (a.observed_only, &a.dataset) {
            (true, Some(d)) => {
                // The dataset first: its default export is inside it.
                if let Some(e) = pvfusion::io::euroc::dataset_folder_problem(d) {
                    bail!(e);
                }
                let frontend = a
                    .frontend
                    .clone()
                    .unwrap_or_else(|| pvfusion::pipeline::check::default_frontend(d));
                let given = a.frontend.is_some();
                if let Some(p) = pvfusion::pipeline::check::frontend_path_problem(&frontend, given)
                {
                    bail!("{p}");
                }
                Some(frontend)
            }
            _ => None,
        },
        uncertainty_bins: match a.uncertainty_bins {
            n @ 0..=1000 => n,
            n => bail!("--uncertainty-bins {n}: at most 1000"),
        },
        memory_budget: Some(
            memory::budget_from_option(a.max_memory.as_deref()).map_err(anyhow::Error::msg)?,
        ),
    })
}

/// The library error's own message (it already names the file and the field), without
/// anyhow's source chain, which would repeat the underlying I/O or evaluation error.
fn one_line(e: EvaluateError) -> anyhow::Error {
    anyhow::Error::msg(e.to_string())
}

/// Prints each warning as a `warning:` line on stderr (unless quiet), as `reconstruct` does
/// with its faults; the reports record them too.
fn print_warnings(warnings: &[String], quiet: bool) {
    if !quiet {
        for w in warnings {
            eprintln!("warning: {w}");
        }
    }
}

/// Evaluates, writes the requested files, prints the table (unless quiet).
pub fn run(a: &EvaluateArgs, quiet: bool) -> Result<ExitCode> {
    let params = params(a)?;
    if let Some(volume) = a.sweep_args.sweep.as_deref() {
        return run_sweep_cmd(a, volume, params, quiet);
    }
    let Some(input) = a.input.as_deref() else {
        bail!("MESH_OR_CLOUD: missing (give a mesh or cloud to score, or --sweep VOLUME)");
    };
    let outputs = EvaluateOutputs {
        json: a.json.clone(),
        error_cloud: a.error_cloud.clone(),
        transform: a.save_transform.clone(),
    };
    let named: Vec<(&'static str, &Path)> = [
        ("--json", &a.json),
        ("--error-cloud", &a.error_cloud),
        ("--save-transform", &a.save_transform),
    ]
    .into_iter()
    .filter_map(|(o, p)| p.as_deref().map(|p| (o, p)))
    .collect();
    check_output_paths(&named).map_err(one_line)?;
    check_outputs_not_inputs(&named, &input_files(Some(input), &a.gt, &params))
        .map_err(one_line)?;
    check_outputs_outside_dataset(&named, &params).map_err(one_line)?;
    let e = evaluate_files(input, &a.gt, &params).map_err(one_line)?;
    write_outputs(&e, &outputs).map_err(one_line)?;
    print_warnings(&e.report.warnings, quiet);
    if !quiet {
        if a.observed_only {
            println!(
                "ground truth pruned to the observed region: {} points (z-buffer from the \
                 keyframes' true poses)",
                e.report.completeness.points
            );
        }
        print!("{}", report_text(&e.report, input, &a.gt));
        if params.uncertainty_bins > 0 && e.report.accuracy_by_uncertainty.is_none() {
            println!(
                "accuracy by the estimate's uncertainty: not computed ({} carries no usable \
                 per-vertex `uncertainty`: none, or a non-finite one at a corner of every \
                 triangle; pvfusion's meshes carry one)",
                input.display()
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// `--sweep`: remesh at each bound, evaluate, write DIR/sweep.{csv,json} and the plots.
fn run_sweep_cmd(
    a: &EvaluateArgs,
    volume: &Path,
    params: EvaluateParams,
    quiet: bool,
) -> Result<ExitCode> {
    let s = &a.sweep_args;
    let Some(out) = s.out.as_deref() else {
        bail!("--sweep: needs --out DIR");
    };
    if out.exists() && !out.is_dir() {
        bail!("{}: --out: exists and is not a folder", out.display());
    }
    let bounds = parse_bounds(&s.bounds).map_err(one_line)?;
    let p = SweepParams {
        volume: volume.to_path_buf(),
        gt: a.gt.clone(),
        bounds,
        kind: match s.bound_kind {
            BoundKindArg::Uncertainty => BoundKind::Uncertainty,
            BoundKindArg::UncertaintyRel => BoundKind::UncertaintyRel,
            BoundKindArg::Std => BoundKind::Std,
            BoundKindArg::StdRel => BoundKind::StdRel,
        },
        baseline: s.baseline.clone(),
        droid_filter: s.droid_filter.clone(),
        eval: params,
    };
    let files: Vec<_> = SWEEP_FILES.iter().map(|n| out.join(n)).collect();
    let named: Vec<(&'static str, &Path)> = files.iter().map(|f| ("--out", f.as_path())).collect();
    check_outputs_not_inputs(&named, &p.input_files()).map_err(one_line)?;
    check_outputs_outside_dataset(&named, &p.eval).map_err(one_line)?;
    let bars = StageBars::new(quiet);
    let r =
        run_sweep(&p, &|stage, done, total| bars.report(stage, done, total)).map_err(one_line)?;
    drop(bars);
    write_sweep(&r, out).map_err(one_line)?;
    print_warnings(&r.warnings, quiet);
    if !quiet {
        print!("{}", sweep_text(&r));
        println!("wrote {}", out.display());
    }
    Ok(ExitCode::SUCCESS)
}
