//! `volume.safetensors`: save and load a [`Volume`] so that it can be re-meshed at any bound
//! without re-fusing.
//!
//! Tensors (blocks sorted by coordinate, `B` blocks):
//!
//! | name | dtype | shape | content |
//! |---|---|---|---|
//! | `block_coords` | I32 | [B, 3] | block coordinate `b` (voxels `8b … 8b+7`) |
//! | `sdf` | F32 | [B, 512] | fused SDF `D` (export units), voxel `lx + 8(ly + 8lz)` |
//! | `weight` | F32 | [B, 512] | `W = Σ w` |
//! | `q` | F32 | [B, 512] | `Q = Σ w² σ_z²` |
//! | `color` | F32 | [B, 512, 3] | fused RGB in [0, 255] |
//!
//! Metadata: `format = "pvfusion-volume"`, `version = "1"`, `voxel_size`, `truncation`,
//! `max_depth` (`inf` allowed), `weighting` (`inv-sigma`/`inv-var`/`uniform`), `weight_cap`
//! (`none` or a number), `carve_sigma` (`none` or a number; optional, absent = `none`),
//! `alloc_stride`, `has_color` (`true`/`false`). Floats are written with
//! Rust's shortest round-trip formatting, so parameters re-load bit-exactly. Values are stored
//! as f32, exactly as held in memory, so a re-loaded volume meshes to identical bytes.

use super::{Block, Volume, VolumeParams, Weighting, BLOCK_VOXELS};
use crate::io::safetensors::{
    ContainerError, Dtype, SafeTensorsFile, SafeTensorsWriter, TensorSpec,
};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// `format` metadata value.
pub const FORMAT: &str = "pvfusion-volume";
/// `version` metadata value.
pub const VERSION: &str = "1";
/// Largest accepted |block coordinate| (keeps global voxel indices far from overflow).
pub const MAX_BLOCK_COORD: i64 = 1 << 27;
/// Largest accepted |world coordinate| of a block corner (export units): well inside f32.
pub const MAX_EXTENT: f64 = 1e30;

/// Errors of reading or writing `volume.safetensors`.
#[derive(Debug, thiserror::Error)]
pub enum VolumeIoError {
    /// The container itself is malformed or could not be written.
    #[error(transparent)]
    Container(#[from] ContainerError),
    /// A tensor or metadata entry is missing or invalid.
    #[error("{}: {field}: {message}", path.display())]
    Invalid {
        /// The file.
        path: PathBuf,
        /// The tensor or metadata key at fault.
        field: String,
        /// What is wrong.
        message: String,
    },
}

fn invalid(path: &Path, field: &str, message: impl Into<String>) -> VolumeIoError {
    VolumeIoError::Invalid {
        path: path.to_path_buf(),
        field: field.to_string(),
        message: message.into(),
    }
}

impl Volume {
    /// Writes the volume to `path` atomically (temp file, then rename).
    pub fn write_safetensors(&self, path: &Path) -> Result<(), VolumeIoError> {
        let p = &self.params;
        let mut meta = BTreeMap::new();
        meta.insert("format".to_string(), FORMAT.to_string());
        meta.insert("version".to_string(), VERSION.to_string());
        meta.insert("voxel_size".to_string(), p.voxel_size.to_string());
        meta.insert("truncation".to_string(), p.truncation.to_string());
        meta.insert("max_depth".to_string(), p.max_depth.to_string());
        meta.insert("weighting".to_string(), p.weighting.name().to_string());
        meta.insert(
            "weight_cap".to_string(),
            p.weight_cap.map_or("none".to_string(), |c| c.to_string()),
        );
        meta.insert(
            "carve_sigma".to_string(),
            p.carve_sigma.map_or("none".to_string(), |c| c.to_string()),
        );
        meta.insert("alloc_stride".to_string(), p.alloc_stride.to_string());
        meta.insert("has_color".to_string(), self.has_color.to_string());
        let order = self.sorted_block_indices();
        let b = order.len();
        let specs = vec![
            TensorSpec::new("block_coords", Dtype::I32, &[b, 3]),
            TensorSpec::new("sdf", Dtype::F32, &[b, BLOCK_VOXELS]),
            TensorSpec::new("weight", Dtype::F32, &[b, BLOCK_VOXELS]),
            TensorSpec::new("q", Dtype::F32, &[b, BLOCK_VOXELS]),
            TensorSpec::new("color", Dtype::F32, &[b, BLOCK_VOXELS, 3]),
        ];
        let writer = SafeTensorsWriter::new(meta, specs);
        writer.write::<VolumeIoError, _>(path, |i, sink| {
            for &bi in &order {
                let blk = &self.blocks[bi];
                match i {
                    0 => sink.write_i64s(&blk.coord.map(i64::from))?,
                    1 => sink.write_f32s(&blk.sdf[..])?,
                    2 => sink.write_f32s(&blk.weight[..])?,
                    3 => sink.write_f32s(&blk.q[..])?,
                    _ => match &blk.color {
                        Some(c) => sink.write_f32s(c.as_flattened())?,
                        None => sink.write_f32s(&[0.0; 3 * BLOCK_VOXELS])?,
                    },
                }
            }
            Ok(())
        })
    }

    /// Reads a volume written by [`Volume::write_safetensors`], validating the metadata, every
    /// tensor's dtype and shape, the block coordinates (in range, no duplicates) and the values
    /// (finite; weights and `q` non-negative).
    pub fn read_safetensors(path: &Path) -> Result<Volume, VolumeIoError> {
        let f = SafeTensorsFile::open(path)?;
        let meta = f.metadata();
        let get = |k: &str| -> Result<&str, VolumeIoError> {
            meta.get(k)
                .map(String::as_str)
                .ok_or_else(|| invalid(path, k, "missing metadata entry"))
        };
        if get("format")? != FORMAT {
            return Err(invalid(
                path,
                "format",
                format!("expected '{FORMAT}', found '{}'", get("format")?),
            ));
        }
        if get("version")? != VERSION {
            return Err(invalid(
                path,
                "version",
                format!("unsupported version '{}'", get("version")?),
            ));
        }
        let num = |k: &str| -> Result<f64, VolumeIoError> {
            let s = get(k)?;
            s.parse::<f64>()
                .map_err(|_| invalid(path, k, format!("not a number: '{s}'")))
        };
        let wname = get("weighting")?;
        let weighting = Weighting::from_name(wname)
            .ok_or_else(|| invalid(path, "weighting", format!("unknown weighting '{wname}'")))?;
        let weight_cap = match get("weight_cap")? {
            "none" => None,
            _ => Some(num("weight_cap")?),
        };
        // Optional (volumes written before σ-aware carving existed have no key).
        let carve_sigma = match meta.get("carve_sigma").map(String::as_str) {
            None | Some("none") => None,
            Some(_) => Some(num("carve_sigma")?),
        };
        let sname = get("alloc_stride")?;
        let alloc_stride = sname
            .parse::<usize>()
            .map_err(|_| invalid(path, "alloc_stride", format!("not an integer: '{sname}'")))?;
        let has_color = match get("has_color")? {
            "true" => true,
            "false" => false,
            other => {
                return Err(invalid(
                    path,
                    "has_color",
                    format!("not a boolean: '{other}'"),
                ))
            }
        };
        let params = VolumeParams {
            voxel_size: num("voxel_size")?,
            truncation: num("truncation")?,
            max_depth: num("max_depth")?,
            weighting,
            weight_cap,
            carve_sigma,
            alloc_stride,
        };
        params
            .validate()
            .map_err(|e| invalid(path, "metadata", e.to_string()))?;

        let coords = f
            .tensor("block_coords")
            .ok_or_else(|| invalid(path, "block_coords", "missing tensor"))?;
        if coords.dtype() != Dtype::I32 || coords.rank() != 2 || coords.shape()[1] != 3 {
            return Err(invalid(
                path,
                "block_coords",
                format!(
                    "expected I32 [B, 3], found {} {:?}",
                    coords.dtype(),
                    coords.shape()
                ),
            ));
        }
        let b = coords.shape()[0];
        let check = |name: &str, shape: &[usize]| -> Result<_, VolumeIoError> {
            let t = f
                .tensor(name)
                .ok_or_else(|| invalid(path, name, "missing tensor"))?;
            if t.dtype() != Dtype::F32 || t.shape() != shape {
                return Err(invalid(
                    path,
                    name,
                    format!(
                        "expected F32 {shape:?}, found {} {:?}",
                        t.dtype(),
                        t.shape()
                    ),
                ));
            }
            Ok(t)
        };
        let sdf = check("sdf", &[b, BLOCK_VOXELS])?;
        let weight = check("weight", &[b, BLOCK_VOXELS])?;
        let q = check("q", &[b, BLOCK_VOXELS])?;
        let color = check("color", &[b, BLOCK_VOXELS, 3])?;
        let coord_vals = coords
            .to_i64_vec()
            .ok_or_else(|| invalid(path, "block_coords", "not integers"))?;

        let mut vol = Volume::new(params).map_err(|e| invalid(path, "metadata", e.to_string()))?;
        vol.has_color = has_color;
        vol.blocks.reserve(b);
        for k in 0..b {
            let c = &coord_vals[3 * k..3 * k + 3];
            if c.iter().any(|v| v.abs() > MAX_BLOCK_COORD) {
                return Err(invalid(
                    path,
                    "block_coords",
                    format!("block {k}: coordinate {c:?} out of range (|c| ≤ {MAX_BLOCK_COORD})"),
                ));
            }
            // The block's far corner in world units must be an f32 (mesh vertices are f32):
            // refuses e.g. `voxel_size = 1e308`, which passes the parameter checks.
            let far = (c.iter().map(|v| v.abs()).max().unwrap_or(0) as f64 + 1.0)
                * 8.0
                * vol.params.voxel_size;
            if !(far <= MAX_EXTENT) {
                return Err(invalid(
                    path,
                    "voxel_size",
                    format!(
                        "block {k} at {c:?} reaches {far:e} export units, beyond the f32 range of \
                         mesh coordinates (|x| ≤ {MAX_EXTENT:e})"
                    ),
                ));
            }
            let coord = [c[0] as i32, c[1] as i32, c[2] as i32];
            if vol.block_index(coord).is_some() {
                return Err(invalid(
                    path,
                    "block_coords",
                    format!("block {k}: duplicate coordinate {coord:?}"),
                ));
            }
            let mut blk = Block::new(coord);
            let row = |name: &str, t: &crate::io::safetensors::TensorView<'_>| {
                t.row(k)
                    .map(|r| r.to_f32_vec())
                    .ok_or_else(|| invalid(path, name, format!("block {k}: missing row")))
            };
            let (vs, vw, vq, vc) = (
                row("sdf", &sdf)?,
                row("weight", &weight)?,
                row("q", &q)?,
                row("color", &color)?,
            );
            for i in 0..BLOCK_VOXELS {
                let bad = |name: &str, v: f32| {
                    invalid(
                        path,
                        name,
                        format!("block {k}, voxel {i}: invalid value {v}"),
                    )
                };
                if !vs[i].is_finite() {
                    return Err(bad("sdf", vs[i]));
                }
                if !(vw[i].is_finite() && vw[i] >= 0.0) {
                    return Err(bad("weight", vw[i]));
                }
                if !(vq[i].is_finite() && vq[i] >= 0.0) {
                    return Err(bad("q", vq[i]));
                }
                blk.sdf[i] = vs[i];
                blk.weight[i] = vw[i];
                blk.q[i] = vq[i];
                for ch in 0..3 {
                    let v = vc[3 * i + ch];
                    if !v.is_finite() {
                        return Err(bad("color", v));
                    }
                }
            }
            // An all-zero colour block is held as `None` (the same colours, no allocation).
            if vc.iter().any(|&v| v != 0.0) {
                for (dst, src) in blk.color_mut().iter_mut().zip(vc.chunks_exact(3)) {
                    dst.copy_from_slice(src);
                }
            }
            vol.map.insert(coord, vol.blocks.len() as u32);
            vol.blocks.push(blk);
        }
        Ok(vol)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::marching_cubes::{extract_mesh, MeshBound};

    fn sample_volume() -> Volume {
        let mut params = VolumeParams::new(0.1, 0.4);
        params.weight_cap = Some(12.5);
        params.carve_sigma = Some(0.37);
        params.weighting = Weighting::InvVar;
        let mut vol = Volume::new(params).unwrap();
        vol.set_has_color(true);
        for c in [[1, 0, 0], [0, 0, 0], [-1, 2, 0], [0, 1, 0]] {
            let i = vol.insert_block(c);
            let b = vol.block_mut(i).unwrap();
            for v in 0..BLOCK_VOXELS {
                let g = [
                    c[0] * 8 + (v % 8) as i32,
                    c[1] * 8 + ((v / 8) % 8) as i32,
                    c[2] * 8 + (v / 64) as i32,
                ];
                let r = ((g[0] as f32 - 3.3).powi(2)
                    + (g[1] as f32 - 4.1).powi(2)
                    + (g[2] as f32 - 3.7).powi(2))
                .sqrt();
                b.sdf[v] = ((r - 3.0) * 0.1).clamp(-0.4, 0.4);
                b.weight[v] = if v % 17 == 0 {
                    0.0
                } else {
                    2.0 + ((v.wrapping_mul(2_654_435_761) >> 13) % 5) as f32
                };
                b.q[v] = 0.01 * (v % 7) as f32;
                b.color_mut()[v] = [v as f32 % 255.0, 10.5, 200.25];
            }
        }
        vol
    }

    #[test]
    fn round_trip_is_exact_and_meshes_identically() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("volume.safetensors");
        let vol = sample_volume();
        vol.write_safetensors(&path).unwrap();
        let back = Volume::read_safetensors(&path).unwrap();
        assert_eq!(back.params(), vol.params());
        assert!(back.has_color());
        assert_eq!(back.blocks().len(), 4);
        // Stored sorted by coordinate.
        let coords: Vec<[i32; 3]> = back.blocks().iter().map(|b| b.coord).collect();
        assert_eq!(coords, vec![[-1, 2, 0], [0, 0, 0], [0, 1, 0], [1, 0, 0]]);
        for b in back.blocks() {
            assert_eq!(b, vol.block(b.coord).unwrap());
        }
        for bound in [
            MeshBound::MaxUncertainty(f64::INFINITY),
            MeshBound::MaxUncertainty(0.4),
            MeshBound::MaxStd(1.0),
        ] {
            let m0 = extract_mesh(&vol, bound);
            let m1 = extract_mesh(&back, bound);
            assert!(!m0.faces.is_empty());
            assert_eq!(m0, m1);
        }
        // Writing the re-loaded volume gives the same bytes.
        let path2 = dir.path().join("again.safetensors");
        back.write_safetensors(&path2).unwrap();
        assert_eq!(
            std::fs::read(&path).unwrap(),
            std::fs::read(&path2).unwrap()
        );
    }

    type MetaEdit = dyn Fn(&mut BTreeMap<String, String>);
    type TensorEdit<'a> = dyn Fn(&str, Vec<f32>) -> (Dtype, Vec<usize>, Vec<f32>) + 'a;

    /// Rewrites a valid file with one tensor or metadata entry changed.
    fn rewrite(src: &Path, dst: &Path, meta_edit: &MetaEdit, tensor_edit: &TensorEdit) {
        let f = SafeTensorsFile::open(src).unwrap();
        let mut meta = f.metadata().clone();
        meta_edit(&mut meta);
        let names = ["block_coords", "sdf", "weight", "q", "color"];
        let mut specs = Vec::new();
        let mut data = Vec::new();
        for n in names {
            let t = f.tensor(n).unwrap();
            let (dt, shape, vals) = tensor_edit(n, t.to_f32_vec());
            let dt = if n == "block_coords" && dt == Dtype::F32 {
                Dtype::I32
            } else {
                dt
            };
            specs.push(TensorSpec::new(n, dt, &shape));
            data.push((dt, vals));
        }
        SafeTensorsWriter::new(meta, specs)
            .write::<ContainerError, _>(dst, |i, sink| {
                let (dt, vals) = &data[i];
                if *dt == Dtype::I32 {
                    sink.write_i64s(&vals.iter().map(|&v| v as i64).collect::<Vec<_>>())
                } else {
                    sink.write_f32s(vals)
                }
            })
            .unwrap();
    }

    #[test]
    fn invalid_files_name_the_field() {
        let dir = tempfile::tempdir().unwrap();
        let good = dir.path().join("good.safetensors");
        sample_volume().write_safetensors(&good).unwrap();
        let bad = dir.path().join("bad.safetensors");
        let keep = |n: &str, v: Vec<f32>| {
            let f = SafeTensorsFile::open(dir.path().join("good.safetensors")).unwrap();
            let t = f.tensor(n).unwrap();
            (t.dtype(), t.shape().to_vec(), v)
        };
        let cases: Vec<(&str, Box<MetaEdit>, Box<TensorEdit<'_>>)> = vec![
            (
                "format",
                Box::new(|m| {
                    m.insert("format".into(), "x".into());
                }),
                Box::new(keep),
            ),
            (
                "voxel_size",
                Box::new(|m| {
                    m.remove("voxel_size");
                }),
                Box::new(keep),
            ),
            (
                "weighting",
                Box::new(|m| {
                    m.insert("weighting".into(), "foo".into());
                }),
                Box::new(keep),
            ),
            (
                "metadata",
                Box::new(|m| {
                    m.insert("truncation".into(), "-1".into());
                }),
                Box::new(keep),
            ),
            (
                "weight",
                Box::new(|_| {}),
                Box::new(move |n, mut v| {
                    if n == "weight" {
                        v[7] = -1.0;
                    }
                    keep(n, v)
                }),
            ),
            (
                "sdf",
                Box::new(|_| {}),
                Box::new(move |n, mut v| {
                    if n == "sdf" {
                        v[3] = f32::NAN;
                    }
                    keep(n, v)
                }),
            ),
            (
                "block_coords",
                Box::new(|_| {}),
                Box::new(move |n, mut v| {
                    if n == "block_coords" {
                        v[3] = v[0];
                        v[4] = v[1];
                        v[5] = v[2];
                    }
                    keep(n, v)
                }),
            ),
            (
                "q",
                Box::new(|_| {}),
                Box::new(move |n, v| {
                    let (dt, mut shape, mut v) = keep(n, v);
                    if n == "q" {
                        shape[1] = 256;
                        v.truncate(v.len() / 2);
                    }
                    (dt, shape, v)
                }),
            ),
            (
                "carve_sigma",
                Box::new(|m| {
                    m.insert("carve_sigma".into(), "two".into());
                }),
                Box::new(keep),
            ),
        ];
        // A volume written before σ-aware carving existed (no key) reads as carving off.
        rewrite(
            &good,
            &bad,
            &|m: &mut BTreeMap<String, String>| {
                m.remove("carve_sigma");
            },
            &keep,
        );
        assert_eq!(
            Volume::read_safetensors(&bad).unwrap().params().carve_sigma,
            None
        );
        for (field, me, te) in &cases {
            rewrite(&good, &bad, &**me, &**te);
            let e = Volume::read_safetensors(&bad).unwrap_err();
            let msg = e.to_string();
            assert!(
                matches!(&e, VolumeIoError::Invalid { field: f, .. } if f == field),
                "{field}: {msg}"
            );
            assert!(msg.starts_with(&bad.display().to_string()), "{msg}");
        }
        // A truncated file is a container error, not a panic.
        let bytes = std::fs::read(&good).unwrap();
        std::fs::write(&bad, &bytes[..bytes.len() / 2]).unwrap();
        assert!(matches!(
            Volume::read_safetensors(&bad),
            Err(VolumeIoError::Container(_))
        ));
    }
}
