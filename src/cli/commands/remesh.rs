//! `pvfusion remesh`: re-extract meshes from a saved volume at other bounds.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Result};
use pvfusion::mesh::marching_cubes::extract_mesh;
use pvfusion::pipeline::fusion::{read_volume, resolve_bound, rule_desc, BoundRule};

use super::reconstruct::{bound_option, parse_bound_value};
use crate::cli::args::RemeshArgs;

/// Every bound asked for, in order; `None` when none was given (the default rule of the
/// volume's weighting applies, [`BoundRule::default_for`]).
fn bounds(a: &RemeshArgs) -> Result<Option<Vec<BoundRule>>> {
    let Some((list, make, name)) = bound_option(
        &a.max_uncertainty,
        &a.max_uncertainty_rel,
        &a.max_std,
        &a.max_std_rel,
    ) else {
        return Ok(None);
    };
    let v: Vec<BoundRule> = list
        .split(',')
        .map(|s| parse_bound_value(name, s).map(make))
        .collect::<Result<_>>()?;
    if v.is_empty() {
        bail!("{name}: no bound given");
    }
    Ok(Some(v))
}

fn file_name(b: &BoundRule, ext: &str) -> String {
    match b {
        BoundRule::MaxUncertaintyRel(k) => format!("mesh_uncrel_{k}.{ext}"),
        BoundRule::MaxStdRel(k) => format!("mesh_stdrel_{k}.{ext}"),
        BoundRule::MaxStd(k) => format!("mesh_std_{k}.{ext}"),
        BoundRule::MaxUncertainty(u) => format!("mesh_unc_{u}.{ext}"),
    }
}

/// Writes one mesh per bound.
pub fn run(a: &RemeshArgs, quiet: bool) -> Result<ExitCode> {
    let asked = bounds(a)?;
    let volume = read_volume(&a.volume)?;
    let bounds = asked.unwrap_or_else(|| vec![BoundRule::default_for(volume.params().weighting)]);
    let ext = a.format.as_str();
    let targets: Vec<(BoundRule, PathBuf)> = if bounds.len() == 1 {
        let path = match &a.output {
            Some(p) => p.clone(),
            None => a.volume.with_file_name(format!("mesh.{ext}")),
        };
        vec![(bounds[0], path)]
    } else {
        let dir = a
            .output
            .clone()
            .unwrap_or_else(|| a.volume.with_file_name("remesh"));
        std::fs::create_dir_all(&dir).map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
        bounds
            .iter()
            .map(|b| (*b, dir.join(file_name(b, ext))))
            .collect()
    };
    for (b, path) in targets {
        let bound = resolve_bound(&volume, b)
            .map_err(|e| anyhow::anyhow!("{}: {e}", a.volume.display()))?;
        let mesh = extract_mesh(&volume, bound);
        let is_obj = path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("obj"));
        if is_obj {
            pvfusion::io::obj::write_obj_file(&path, &mesh)?;
        } else {
            let f = if a.ascii {
                pvfusion::io::ply::PlyFormat::Ascii
            } else {
                pvfusion::io::ply::PlyFormat::BinaryLittleEndian
            };
            pvfusion::io::ply::write_ply_file(&path, &mesh, f)?;
        }
        if !quiet {
            println!(
                "{}: {} vertices, {} triangles at {}",
                path.display(),
                mesh.positions.len(),
                mesh.faces.len(),
                rule_desc(&b)
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}
