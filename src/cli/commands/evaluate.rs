//! `pvfusion evaluate`: argument checks, then `pvfusion::pipeline::evaluate`.

use std::path::Path;
use std::process::ExitCode;

use anyhow::{bail, Result};

use pvfusion::eval::{Cap, IcpOptions, MetricOptions};
use pvfusion::pipeline::evaluate::{
    check_output_paths, evaluate_files, report_text, write_outputs, AlignSpec, EvaluateError,
    EvaluateOutputs, EvaluateParams,
};

use crate::cli::args::{AlignArg, CapArg, EvaluateArgs};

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
    })
}

/// The library error's own message (it already names the file and the field), without
/// anyhow's source chain, which would repeat the underlying I/O or evaluation error.
fn one_line(e: EvaluateError) -> anyhow::Error {
    anyhow::Error::msg(e.to_string())
}

/// Evaluates, writes the requested files, prints the table (unless quiet).
pub fn run(a: &EvaluateArgs, quiet: bool) -> Result<ExitCode> {
    let params = params(a)?;
    if a.sweep_args.sweep.is_some() {
        bail!("--sweep: not implemented yet (it needs the volume reader and remeshing)");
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
    let e = evaluate_files(input, &a.gt, &params).map_err(one_line)?;
    write_outputs(&e, &outputs).map_err(one_line)?;
    if !quiet {
        print!("{}", report_text(&e.report, input, &a.gt));
    }
    Ok(ExitCode::SUCCESS)
}
