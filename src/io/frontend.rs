//! The front-end export (contract v1, see `docs/formats.md`): the in-memory form shared by the readers (`.safetensors`, `.npz`), the
//! writer, synth and the bundle adjustment.
//!
//! Notation: N keyframes, E edges, coarse grid h × w, full image H × W = 8h × 8w.
//!
//! # Reading
//! [`read_export`] picks the container from the extension (`.safetensors`, `.npz`) or, for
//! any other name, from the magic bytes (`PK` → npz, otherwise safetensors when byte 8 is
//! `{`), then validates the whole contract through the container-neutral
//! [`TensorSource`] trait and reports the first fault as a [`FrontendError`] whose message is
//! one line starting with the file path and naming the tensor and the fault. Checks, in
//! order: metadata (`format` = `pvfusion-frontend`, `version` = `1`); presence, dtype, rank
//! and shape of every tensor (N from `poses`, h and w from `disps`, E from `ii`); then the
//! values: `image_size` = [8h, 8w]; finite poses with quaternion norm within 1e-3 of 1 (then
//! renormalised); finite, positive `disps`; finite intrinsics with positive focal lengths and,
//! for `[N, 4]`, all rows equal; strictly increasing `timestamps`; `ii`, `jj` in 0..N without
//! self-edges; finite `target`; finite `weight` in [0, 1]; finite `damping`.
//!
//! `upmask` is the exception: it is kept mapped ([`Upmask::Mapped`]) and its finiteness is
//! checked lazily, one keyframe at a time, by [`FrontendExport::upmask_frame`] (so a 2 GB
//! tensor is never read whole). Keyframes that no edge touches are not an error; they are
//! listed by [`FrontendExport::isolated_keyframes`] so that callers can report them and
//! leave them out of the reconstruction.
//!
//! # Writing
//! [`write_export`] writes either container atomically, streaming `upmask` one keyframe at a
//! time from any [`Upmask`] variant. It only checks that the struct is self-consistent
//! (lengths); it does not enforce the value rules, so tests can write broken exports.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use crate::geom::Se3;
use crate::io::npz::{write_npz, NpzFile};
use crate::io::safetensors::{
    io_error, ContainerError, Dtype, SafeTensorsFile, SafeTensorsWriter, TensorSink, TensorSource,
    TensorSpec,
};

/// Value of the required metadata key `format`.
pub const FORMAT_NAME: &str = "pvfusion-frontend";
/// The contract version this module reads and writes (metadata key `version`).
pub const FORMAT_VERSION: &str = "1";
/// Largest tolerated deviation of a pose quaternion's norm from 1 (smaller ones are
/// renormalised).
pub const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;
/// The path used in error messages about exports that live only in memory.
pub const IN_MEMORY: &str = "<in-memory export>";

/// Number of upmask channels per coarse pixel: 9 neighbours × 8 × 8 sub-pixels.
pub const UPMASK_CHANNELS: usize = 576;

/// The learned convex-upsampling logits, `[N, 576, h, w]`, channel `c = k·64 + dy·8 + dx`.
///
/// Large (about 3.5 MB per keyframe at 64 × 48 in F16), so it is never required to be in
/// memory whole: readers map the file and decode one keyframe at a time, and writers pull
/// one keyframe at a time from a generator.
#[derive(Clone)]
pub enum Upmask {
    /// All logits in memory, `[N, 576, h, w]` row-major.
    InMemory(Arc<Vec<f32>>),
    /// Logits produced on demand for keyframe `k` (`576 · h · w` values, `[576, h, w]`).
    Generated(Arc<dyn Fn(usize) -> Vec<f32> + Send + Sync>),
    /// Logits left in the mapped export file, decoded one keyframe at a time.
    Mapped(MappedUpmask),
}

impl std::fmt::Debug for Upmask {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Upmask::InMemory(v) => write!(f, "Upmask::InMemory({} values)", v.len()),
            Upmask::Generated(_) => write!(f, "Upmask::Generated"),
            Upmask::Mapped(m) => write!(
                f,
                "Upmask::Mapped({} {}, {})",
                m.n,
                m.dtype,
                m.source.path().display()
            ),
        }
    }
}

/// A validated front-end export.
///
/// Units: poses and inverse depths are in the export's own world frame and scale (DROID
/// normalises the mean inverse depth to 1; the scale is not metric). Pixel quantities are on
/// the coarse grid.
#[derive(Clone, Debug)]
pub struct FrontendExport {
    /// `__metadata__` of the file (`format`, `version`, optional `source`, `sequence`, …).
    pub metadata: BTreeMap<String, String>,
    /// Number of keyframes N.
    pub n: usize,
    /// Number of edges E.
    pub e: usize,
    /// Coarse grid height h.
    pub h: usize,
    /// Coarse grid width w.
    pub w: usize,
    /// `cam_from_world` of every keyframe (the contract's `poses`, renormalised quaternions).
    pub poses: Vec<Se3>,
    /// Inverse depth per coarse pixel, `[N, h, w]` row-major, in export units⁻¹.
    pub disps: Vec<f32>,
    /// Coarse-grid intrinsics `[fx, fy, cx, cy]` in coarse pixels (full-res = 8 ×).
    pub intrinsics: [f64; 4],
    /// `[H, W]` of the images the front end saw (H = 8h, W = 8w).
    pub image_size: [usize; 2],
    /// EuRoC nanosecond timestamp of each keyframe's image, strictly increasing.
    pub timestamps: Vec<i64>,
    /// Source keyframe of each edge.
    pub ii: Vec<usize>,
    /// Target keyframe of each edge.
    pub jj: Vec<usize>,
    /// `[E, h, w, 2]`: coarse coordinates `(x, y)` in frame `jj[e]` where pixel `(v, u)` of
    /// frame `ii[e]` lands, according to the front end.
    pub target: Vec<f32>,
    /// `[E, h, w, 2]`: confidence of each component of `target`, in [0, 1].
    pub weight: Vec<f32>,
    /// `[N, h, w]`: raw per-pixel damping (DROID's `graph.damping`); `None` means 1e-6.
    pub damping: Option<Vec<f32>>,
    /// Convex-upsampling logits; `None` means bilinear upsampling.
    pub upmask: Option<Upmask>,
}

impl FrontendExport {
    /// Number of coarse pixels per keyframe, h · w.
    pub fn pixels(&self) -> usize {
        self.h * self.w
    }

    /// Raw damping of keyframe `k`, pixel index `p` (1e-6 when the export has none).
    pub fn damping_at(&self, k: usize, p: usize) -> f32 {
        match &self.damping {
            Some(d) => d[k * self.pixels() + p],
            None => 1e-6,
        }
    }
}

/// `upmask` left in an opened container (`[N, 576, h, w]`, F16 or F32); the container (and
/// its memory map) stays alive as long as any clone of this handle. From `.safetensors` and
/// `np.savez` (STORED) files one keyframe is decoded per call straight from the map; from
/// `np.savez_compressed` files the whole entry is inflated once, on the first frame, and cached
/// (see [`crate::io::npz`]).
#[derive(Clone)]
pub struct MappedUpmask {
    source: Arc<dyn TensorSource>,
    dtype: Dtype,
    n: usize,
    frame_len: usize,
}

impl MappedUpmask {
    /// The file the logits are read from.
    pub fn path(&self) -> &Path {
        self.source.path()
    }

    /// The on-disk dtype (F16 or F32).
    pub fn dtype(&self) -> Dtype {
        self.dtype
    }

    /// Decodes keyframe `k` (`[576, h, w]`) without reading the other keyframes, then
    /// releases the keyframe's mapped pages ([`TensorSource::release`]): each keyframe is
    /// decoded once per pass, and without the release the clean file pages of every keyframe
    /// read so far would stay in the resident set (1.1 GB for synth `euroc`) until the
    /// export is dropped.
    fn frame(&self, k: usize) -> Result<Vec<f32>, FrontendError> {
        let path = self.source.path().to_path_buf();
        let frame = {
            let view = self
                .source
                .view("upmask")?
                .ok_or_else(|| FrontendError::MissingTensor {
                    path: path.clone(),
                    tensor: "upmask".into(),
                })?;
            view.slice_first_axis(k)
                .ok_or(FrontendError::FrameOutOfRange {
                    path: path.clone(),
                    keyframe: k,
                    n: self.n,
                })?
        };
        self.source.release("upmask", Some(k));
        if frame.len() != self.frame_len {
            return Err(FrontendError::Invalid {
                path,
                tensor: "upmask".into(),
                message: format!(
                    "keyframe {k} has {} values, expected {}",
                    frame.len(),
                    self.frame_len
                ),
            });
        }
        Ok(frame)
    }
}

impl FrontendExport {
    /// Number of values of one upmask keyframe, 576 · h · w.
    pub fn upmask_frame_len(&self) -> usize {
        UPMASK_CHANNELS * self.pixels()
    }

    /// The file the export was read from, if its upmask is still mapped; otherwise the
    /// in-memory placeholder used in messages.
    fn origin(&self) -> PathBuf {
        match &self.upmask {
            Some(Upmask::Mapped(m)) => m.path().to_path_buf(),
            _ => PathBuf::from(IN_MEMORY),
        }
    }

    /// Keyframe `k`'s convex-upsampling logits, `[576, h, w]` row-major (channel
    /// `c = k·64 + dy·8 + dx`), as `f32`, or `None` when the export has no upmask.
    ///
    /// Works for every [`Upmask`] variant; a mapped upmask decodes only this keyframe. This is
    /// where the contract's non-finite rule is applied to `upmask` (lazily, per keyframe):
    /// a NaN or infinite logit is an error naming `[keyframe k, channel c, v, u]`.
    pub fn upmask_frame(&self, k: usize) -> Result<Option<Vec<f32>>, FrontendError> {
        let Some(frame) = self.upmask_frame_unchecked(k)? else {
            return Ok(None);
        };
        if let Some(i) = frame.iter().position(|v| !v.is_finite()) {
            let p = self.pixels().max(1);
            return Err(FrontendError::NonFinite {
                path: self.origin(),
                tensor: "upmask".into(),
                value: f64::from(frame[i]),
                index: format!(
                    "[keyframe {k}, channel {}, v {}, u {}]",
                    i / p,
                    (i % p) / self.w.max(1),
                    i % self.w.max(1)
                ),
            });
        }
        Ok(Some(frame))
    }

    /// [`Self::upmask_frame`] without the finiteness check (used by the writer).
    fn upmask_frame_unchecked(&self, k: usize) -> Result<Option<Vec<f32>>, FrontendError> {
        let Some(upmask) = &self.upmask else {
            return Ok(None);
        };
        if k >= self.n {
            return Err(FrontendError::FrameOutOfRange {
                path: self.origin(),
                keyframe: k,
                n: self.n,
            });
        }
        let len = self.upmask_frame_len();
        let frame = match upmask {
            Upmask::Mapped(m) => m.frame(k)?,
            Upmask::InMemory(v) => v
                .get(k * len..(k + 1) * len)
                .ok_or_else(|| FrontendError::Invalid {
                    path: PathBuf::from(IN_MEMORY),
                    tensor: "upmask".into(),
                    message: format!(
                        "{} values in memory, expected N · 576 · h · w = {}",
                        v.len(),
                        self.n * len
                    ),
                })?
                .to_vec(),
            Upmask::Generated(g) => {
                let f = g(k);
                if f.len() != len {
                    return Err(FrontendError::Invalid {
                        path: PathBuf::from(IN_MEMORY),
                        tensor: "upmask".into(),
                        message: format!(
                            "generator gave {} values for keyframe {k}, expected 576 · h · w = {len}",
                            f.len()
                        ),
                    });
                }
                f
            }
        };
        Ok(Some(frame))
    }

    /// Keyframes that no edge touches (neither `ii` nor `jj`), ascending. The contract says
    /// they are reported and left out of the reconstruction.
    pub fn isolated_keyframes(&self) -> Vec<usize> {
        let mut touched = vec![false; self.n];
        for &k in self.ii.iter().chain(self.jj.iter()) {
            if let Some(t) = touched.get_mut(k) {
                *t = true;
            }
        }
        (0..self.n).filter(|&k| !touched[k]).collect()
    }
}

/// Errors of the export readers and writer. Every message is one line that starts with the
/// file path and names the tensor (or metadata key) and the fault.
#[derive(Debug, thiserror::Error)]
pub enum FrontendError {
    /// A container-level fault (I/O, truncation, header length beyond the file, bad JSON…).
    #[error(transparent)]
    Container(#[from] ContainerError),
    /// Neither the extension nor the magic bytes identify the container.
    #[error("{}: unrecognised container ({message}); expected .safetensors or .npz", path.display())]
    UnknownContainer {
        /// The file.
        path: PathBuf,
        /// What was seen.
        message: String,
    },
    /// A required tensor is absent.
    #[error("{}: missing required tensor '{tensor}'", path.display())]
    MissingTensor {
        /// The file.
        path: PathBuf,
        /// The tensor.
        tensor: String,
    },
    /// A required metadata key is absent.
    #[error("{}: missing required metadata key '{key}'", path.display())]
    MissingMetadata {
        /// The file.
        path: PathBuf,
        /// The key.
        key: String,
    },
    /// A metadata key has the wrong value.
    #[error("{}: metadata '{key}' is '{value}', expected '{expected}'", path.display())]
    BadMetadata {
        /// The file.
        path: PathBuf,
        /// The key.
        key: String,
        /// The value found.
        value: String,
        /// The value required.
        expected: String,
    },
    /// The `version` metadata is not one this reader knows.
    #[error("{}: unknown version '{version}' (this reader supports version {FORMAT_VERSION})", path.display())]
    UnknownVersion {
        /// The file.
        path: PathBuf,
        /// The version found.
        version: String,
    },
    /// A tensor has a dtype the contract does not allow.
    #[error("{}: tensor '{tensor}': dtype {dtype} not allowed, expected {allowed}", path.display())]
    WrongDtype {
        /// The file.
        path: PathBuf,
        /// The tensor.
        tensor: String,
        /// The dtype found.
        dtype: Dtype,
        /// The dtypes allowed.
        allowed: String,
    },
    /// A tensor has the wrong number of dimensions.
    #[error("{}: tensor '{tensor}': rank {rank} (shape {shape:?}), expected {expected}", path.display())]
    WrongRank {
        /// The file.
        path: PathBuf,
        /// The tensor.
        tensor: String,
        /// Its rank.
        rank: usize,
        /// Its shape.
        shape: Vec<usize>,
        /// The expected layout, e.g. `[N, h, w]`.
        expected: String,
    },
    /// A tensor's shape disagrees with N, E, h or w (or a fixed dimension).
    #[error("{}: tensor '{tensor}': shape {shape:?} disagrees with {expected}", path.display())]
    ShapeMismatch {
        /// The file.
        path: PathBuf,
        /// The tensor.
        tensor: String,
        /// Its shape.
        shape: Vec<usize>,
        /// The expected shape and where its dimensions come from.
        expected: String,
    },
    /// `image_size` is not `[8h, 8w]`.
    #[error("{}: tensor 'image_size': [H, W] = [{height}, {width}] but the coarse grid h × w = {h} × {w} needs [8h, 8w] = [{}, {}]", path.display(), 8 * h, 8 * w)]
    ImageSize {
        /// The file.
        path: PathBuf,
        /// H as stored.
        height: i64,
        /// W as stored.
        width: i64,
        /// Coarse height.
        h: usize,
        /// Coarse width.
        w: usize,
    },
    /// An edge index outside 0..N.
    #[error("{}: tensor '{tensor}': keyframe index {value} outside 0..{n} at [edge {edge}]", path.display())]
    IndexOutOfRange {
        /// The file.
        path: PathBuf,
        /// `ii` or `jj`.
        tensor: String,
        /// The edge.
        edge: usize,
        /// The index found.
        value: i64,
        /// N.
        n: usize,
    },
    /// An edge from a keyframe to itself.
    #[error("{}: tensors 'ii', 'jj': self-edge at [edge {edge}] (ii = jj = {keyframe})", path.display())]
    SelfEdge {
        /// The file.
        path: PathBuf,
        /// The edge.
        edge: usize,
        /// The keyframe.
        keyframe: usize,
    },
    /// A NaN or infinite value (the first one in row-major order).
    #[error("{}: tensor '{tensor}': non-finite value {value} at {index}", path.display())]
    NonFinite {
        /// The file.
        path: PathBuf,
        /// The tensor.
        tensor: String,
        /// The value.
        value: f64,
        /// Its position, e.g. `[edge 3, v 2, u 5, c 0]`.
        index: String,
    },
    /// A weight outside [0, 1].
    #[error("{}: tensor '{tensor}': value {value} outside [0, 1] at {index}", path.display())]
    OutOfUnitRange {
        /// The file.
        path: PathBuf,
        /// The tensor.
        tensor: String,
        /// The value.
        value: f64,
        /// Its position.
        index: String,
    },
    /// An inverse depth ≤ 0.
    #[error("{}: tensor '{tensor}': non-positive inverse depth {value} at {index}", path.display())]
    NonPositiveDepth {
        /// The file.
        path: PathBuf,
        /// The tensor.
        tensor: String,
        /// The value.
        value: f64,
        /// Its position.
        index: String,
    },
    /// A pose quaternion whose norm is off by more than [`QUATERNION_NORM_TOLERANCE`].
    #[error("{}: tensor 'poses': quaternion norm {norm} at [keyframe {keyframe}] is off by more than 1e-3", path.display())]
    QuaternionNorm {
        /// The file.
        path: PathBuf,
        /// The keyframe.
        keyframe: usize,
        /// The norm found.
        norm: f64,
    },
    /// Timestamps that do not strictly increase.
    #[error("{}: tensor 'timestamps': not strictly increasing at [keyframe {keyframe}]: {value} after {previous}", path.display())]
    TimestampsNotIncreasing {
        /// The file.
        path: PathBuf,
        /// The first keyframe whose timestamp is not larger than its predecessor's.
        keyframe: usize,
        /// Its timestamp (ns).
        value: i64,
        /// The previous timestamp (ns).
        previous: i64,
    },
    /// `[N, 4]` intrinsics whose rows differ (the contract has one camera).
    #[error("{}: tensor 'intrinsics': row {row} {values:?} differs from row 0 {first:?} (one camera)", path.display())]
    IntrinsicsDiffer {
        /// The file.
        path: PathBuf,
        /// The first differing row.
        row: usize,
        /// Its values.
        values: [f64; 4],
        /// Row 0.
        first: [f64; 4],
    },
    /// Any other fault of a named tensor (no keyframes, empty grid, non-positive focal length,
    /// inconsistent in-memory export given to the writer, …).
    #[error("{}: tensor '{tensor}': {message}", path.display())]
    Invalid {
        /// The file (or [`IN_MEMORY`]).
        path: PathBuf,
        /// The tensor.
        tensor: String,
        /// What is wrong.
        message: String,
    },
    /// A keyframe index beyond N was requested.
    #[error("{}: tensor 'upmask': keyframe {keyframe} outside 0..{n}", path.display())]
    FrameOutOfRange {
        /// The file (or [`IN_MEMORY`]).
        path: PathBuf,
        /// The keyframe requested.
        keyframe: usize,
        /// N.
        n: usize,
    },
}

/// The container of an export file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Container {
    /// `.safetensors` (the contract's container).
    SafeTensors,
    /// NumPy `.npz` (see [`crate::io::npz`] for the metadata convention).
    Npz,
}

impl Container {
    /// The container named by `path`'s extension (case-insensitive), if any.
    pub fn from_extension(path: &Path) -> Option<Container> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        match ext.as_str() {
            "safetensors" => Some(Container::SafeTensors),
            "npz" => Some(Container::Npz),
            _ => None,
        }
    }

    /// The container of an existing file: by extension, else by magic bytes (`PK` → npz;
    /// byte 8 = `{` → safetensors).
    pub fn detect(path: &Path) -> Result<Container, FrontendError> {
        if let Some(c) = Container::from_extension(path) {
            return Ok(c);
        }
        use std::io::Read;
        // A folder, a FIFO (whose open would block) or a device is refused by its kind.
        let mut head = Vec::with_capacity(9);
        crate::io::input::open_regular_file(path)
            .and_then(|(f, _)| f.take(9).read_to_end(&mut head))
            .map_err(|e| io_error(path, e))?;
        if head.starts_with(b"PK") {
            Ok(Container::Npz)
        } else if head.get(8) == Some(&b'{') {
            Ok(Container::SafeTensors)
        } else {
            Err(FrontendError::UnknownContainer {
                path: path.to_path_buf(),
                message: format!("unknown extension and first bytes {head:02x?}"),
            })
        }
    }
}

/// Options of [`write_export`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WriteOptions {
    /// Output container.
    pub container: Container,
    /// dtype of `poses`: F32 or F64.
    pub pose_dtype: Dtype,
    /// dtype of `weight`: F32 or F16.
    pub weight_dtype: Dtype,
    /// dtype of `upmask`: F16 or F32.
    pub upmask_dtype: Dtype,
}

impl Default for WriteOptions {
    /// safetensors, F64 poses, F32 weights, F16 upmask.
    fn default() -> Self {
        WriteOptions {
            container: Container::SafeTensors,
            pose_dtype: Dtype::F64,
            weight_dtype: Dtype::F32,
            upmask_dtype: Dtype::F16,
        }
    }
}

impl WriteOptions {
    /// The defaults, with the container taken from `path`'s extension (`.npz` → npz,
    /// anything else → safetensors).
    pub fn for_path(path: &Path) -> Self {
        WriteOptions {
            container: Container::from_extension(path).unwrap_or(Container::SafeTensors),
            ..WriteOptions::default()
        }
    }
}

/// Opens `path` as a tensor container (see [`Container::detect`]) without validating the
/// contract.
pub fn open_source(path: impl AsRef<Path>) -> Result<Arc<dyn TensorSource>, FrontendError> {
    let path = path.as_ref();
    Ok(match Container::detect(path)? {
        Container::SafeTensors => Arc::new(SafeTensorsFile::open(path)?),
        Container::Npz => Arc::new(NpzFile::open(path)?),
    })
}

/// Reads and validates an export (see the module docs for every check).
pub fn read_export(path: impl AsRef<Path>) -> Result<FrontendExport, FrontendError> {
    from_source(open_source(path)?)
}

/// An `f32` widened so that it prints as its shortest decimal (1.1, not 1.100000023841858).
fn shown(x: f32) -> f64 {
    x.to_string().parse().unwrap_or(f64::from(x))
}

/// Flat row-major index → `[edge e, v, u, c]` of an `[E, h, w, 2]` tensor.
fn edge_index(i: usize, h: usize, w: usize) -> String {
    let per = h * w * 2;
    let r = i % per;
    format!(
        "[edge {}, v {}, u {}, c {}]",
        i / per,
        r / (w * 2),
        (r / 2) % w,
        r % 2
    )
}

/// Flat row-major index → `[keyframe k, v, u]` of an `[N, h, w]` tensor.
fn pixel_index(i: usize, h: usize, w: usize) -> String {
    let per = h * w;
    format!("[keyframe {}, v {}, u {}]", i / per, (i % per) / w, i % w)
}

struct Validator<'a> {
    src: &'a dyn TensorSource,
    path: PathBuf,
}

impl Validator<'_> {
    /// dtype and shape of a tensor, checking presence (if `required`), dtype and rank.
    fn header(
        &self,
        name: &str,
        required: bool,
        allowed: &[Dtype],
        ranks: &[usize],
        layout: &str,
    ) -> Result<Option<(Dtype, Vec<usize>)>, FrontendError> {
        let Some((dtype, shape)) = self.src.info(name) else {
            if let Some(dtype) = self.src.unknown_dtype(name) {
                return Err(ContainerError::UnknownDtype {
                    path: self.path.clone(),
                    tensor: name.into(),
                    dtype: dtype.into(),
                }
                .into());
            }
            if required {
                return Err(FrontendError::MissingTensor {
                    path: self.path.clone(),
                    tensor: name.into(),
                });
            }
            return Ok(None);
        };
        if !allowed.contains(&dtype) {
            let names: Vec<&str> = allowed.iter().map(|d| d.name()).collect();
            return Err(FrontendError::WrongDtype {
                path: self.path.clone(),
                tensor: name.into(),
                dtype,
                allowed: names.join(" or "),
            });
        }
        if !ranks.contains(&shape.len()) {
            return Err(FrontendError::WrongRank {
                path: self.path.clone(),
                tensor: name.into(),
                rank: shape.len(),
                shape: shape.to_vec(),
                expected: layout.into(),
            });
        }
        Ok(Some((dtype, shape.to_vec())))
    }

    /// [`Self::header`] for a required tensor: its shape, after the dtype and rank checks.
    fn required(
        &self,
        name: &str,
        allowed: &[Dtype],
        ranks: &[usize],
        layout: &str,
    ) -> Result<Vec<usize>, FrontendError> {
        match self.header(name, true, allowed, ranks, layout)? {
            Some((_, shape)) => Ok(shape),
            None => Err(FrontendError::MissingTensor {
                path: self.path.clone(),
                tensor: name.into(),
            }),
        }
    }

    fn expect_shape(
        &self,
        name: &str,
        shape: &[usize],
        expected: &[usize],
        how: &str,
    ) -> Result<(), FrontendError> {
        if shape != expected {
            // "[E] = [4] (E from 'ii')" when the layout has dimensions taken from another
            // tensor; "the expected [4]" (or "the expected [2] ([H, W])") when it is fixed.
            let fixed = format!("{expected:?}");
            return Err(FrontendError::ShapeMismatch {
                path: self.path.clone(),
                tensor: name.into(),
                shape: shape.to_vec(),
                expected: match how.split_once(" with ") {
                    Some((layout, origin)) => format!("{layout} = {fixed} ({origin})"),
                    None if how == fixed => format!("the expected {fixed}"),
                    None => format!("the expected {fixed} ({how})"),
                },
            });
        }
        Ok(())
    }

    fn view(&self, name: &str) -> Result<crate::io::safetensors::TensorView<'_>, FrontendError> {
        self.src
            .view(name)?
            .ok_or_else(|| FrontendError::MissingTensor {
                path: self.path.clone(),
                tensor: name.into(),
            })
    }

    fn f32s(&self, name: &str) -> Result<Vec<f32>, FrontendError> {
        Ok(self.view(name)?.to_f32_vec())
    }

    fn f64s(&self, name: &str) -> Result<Vec<f64>, FrontendError> {
        Ok(self.view(name)?.to_f64_vec())
    }

    fn i64s(&self, name: &str) -> Result<Vec<i64>, FrontendError> {
        self.view(name)?
            .to_i64_vec()
            .ok_or_else(|| FrontendError::Invalid {
                path: self.path.clone(),
                tensor: name.into(),
                message: "integer values out of range".into(),
            })
    }

    fn finite<T: Copy + Into<f64>>(
        &self,
        name: &str,
        values: &[T],
        index: impl Fn(usize) -> String,
    ) -> Result<(), FrontendError> {
        if let Some(i) = values.iter().position(|v| !(*v).into().is_finite()) {
            return Err(FrontendError::NonFinite {
                path: self.path.clone(),
                tensor: name.into(),
                value: values[i].into(),
                index: index(i),
            });
        }
        Ok(())
    }
}

/// Validates the contract on an opened container and builds the export. `upmask` stays in
/// the container ([`Upmask::Mapped`]).
pub fn from_source(source: Arc<dyn TensorSource>) -> Result<FrontendExport, FrontendError> {
    let v = Validator {
        src: source.as_ref(),
        path: source.path().to_path_buf(),
    };
    let path = v.path.clone();
    let metadata = source.metadata().clone();

    // Metadata.
    let format = metadata
        .get("format")
        .ok_or_else(|| FrontendError::MissingMetadata {
            path: path.clone(),
            key: "format".into(),
        })?;
    if format != FORMAT_NAME {
        return Err(FrontendError::BadMetadata {
            path,
            key: "format".into(),
            value: format.clone(),
            expected: FORMAT_NAME.into(),
        });
    }
    let version = metadata
        .get("version")
        .ok_or_else(|| FrontendError::MissingMetadata {
            path: path.clone(),
            key: "version".into(),
        })?;
    if version != FORMAT_VERSION {
        return Err(FrontendError::UnknownVersion {
            path,
            version: version.clone(),
        });
    }

    // Presence, dtype, rank and shape.
    use Dtype::{F16, F32, F64, I32, I64};
    let invalid = |tensor: &str, message: String| FrontendError::Invalid {
        path: path.clone(),
        tensor: tensor.into(),
        message,
    };
    let pose_shape = v.required("poses", &[F32, F64], &[2], "[N, 7]")?;
    if pose_shape[1] != 7 {
        // N comes from this tensor's first axis only when the layout is right; a transposed
        // [7, N] would otherwise give a misleading "[N, 7] = [7, 7]". It is named as such
        // when `disps` has N keyframes.
        let n_disps = source
            .info("disps")
            .and_then(|(_, s)| (s.len() == 3).then_some(s[0]));
        let hint = match n_disps {
            Some(m) if pose_shape == [7, m] => format!("; transposed? 'disps' has N = {m}"),
            _ => String::new(),
        };
        return Err(FrontendError::ShapeMismatch {
            path,
            tensor: "poses".into(),
            shape: pose_shape,
            expected: format!("[N, 7] (one row [tx, ty, tz, qx, qy, qz, qw] per keyframe{hint})"),
        });
    }
    let n = pose_shape[0];
    if n == 0 {
        return Err(invalid("poses", "no keyframes (N = 0)".into()));
    }
    let ds = v.required("disps", &[F32], &[3], "[N, h, w]")?;
    let (h, w) = (ds[1], ds[2]);
    v.expect_shape("disps", &ds, &[n, h, w], "[N, h, w] with N from 'poses'")?;
    if h == 0 || w == 0 {
        return Err(invalid("disps", format!("empty coarse grid {h} × {w}")));
    }
    let is = v.required("intrinsics", &[F32, F64], &[1, 2], "[4] or [N, 4]")?;
    if is.len() == 1 {
        v.expect_shape("intrinsics", &is, &[4], "[4]")?;
    } else {
        v.expect_shape("intrinsics", &is, &[n, 4], "[N, 4] with N from 'poses'")?;
    }
    let ims = v.required("image_size", &[I32, I64], &[1], "[2]")?;
    v.expect_shape("image_size", &ims, &[2], "[H, W]")?;
    let ts = v.required("timestamps", &[I64], &[1], "[N]")?;
    v.expect_shape("timestamps", &ts, &[n], "[N] with N from 'poses'")?;
    let iis = v.required("ii", &[I32, I64], &[1], "[E]")?;
    let e = iis[0];
    let jjs = v.required("jj", &[I32, I64], &[1], "[E]")?;
    v.expect_shape("jj", &jjs, &[e], "[E] with E from 'ii'")?;
    let edge_shape = [e, h, w, 2];
    let how = "[E, h, w, 2] with E from 'ii', h and w from 'disps'";
    let tgs = v.required("target", &[F32], &[4], "[E, h, w, 2]")?;
    v.expect_shape("target", &tgs, &edge_shape, how)?;
    let wts = v.required("weight", &[F32, F16], &[4], "[E, h, w, 2]")?;
    v.expect_shape("weight", &wts, &edge_shape, how)?;
    let has_damping = match v.header("damping", false, &[F32], &[3], "[N, h, w]")? {
        Some((_, s)) => {
            v.expect_shape(
                "damping",
                &s,
                &[n, h, w],
                "[N, h, w] with N from 'poses', h and w from 'disps'",
            )?;
            true
        }
        None => false,
    };
    let upmask_dtype = match v.header("upmask", false, &[F16, F32], &[4], "[N, 576, h, w]")? {
        Some((d, s)) => {
            v.expect_shape(
                "upmask",
                &s,
                &[n, UPMASK_CHANNELS, h, w],
                "[N, 576, h, w] with N from 'poses', h and w from 'disps'",
            )?;
            Some(d)
        }
        None => None,
    };

    // Values.
    let image = v.i64s("image_size")?;
    let (height, width) = (image[0], image[1]);
    if height != 8 * h as i64 || width != 8 * w as i64 {
        return Err(FrontendError::ImageSize {
            path,
            height,
            width,
            h,
            w,
        });
    }

    let raw_poses = v.f64s("poses")?;
    v.finite("poses", &raw_poses, |i| {
        format!("[keyframe {}, component {}]", i / 7, i % 7)
    })?;
    let mut poses = Vec::with_capacity(n);
    for (k, p) in raw_poses.chunks_exact(7).enumerate() {
        // Stored as [tx, ty, tz, qx, qy, qz, qw] (Hamilton, scalar last).
        let q = Quaternion::new(p[6], p[3], p[4], p[5]);
        let norm = q.norm();
        if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
            return Err(FrontendError::QuaternionNorm {
                path,
                keyframe: k,
                norm,
            });
        }
        // Renormalise unless already unit to rounding (keeps F64 round trips bit-exact).
        let rotation = if (norm - 1.0).abs() <= 1e-15 {
            UnitQuaternion::new_unchecked(q)
        } else {
            UnitQuaternion::from_quaternion(q)
        };
        poses.push(Se3::new(rotation, Vector3::new(p[0], p[1], p[2])));
    }

    let disps = v.f32s("disps")?;
    v.finite("disps", &disps, |i| pixel_index(i, h, w))?;
    if let Some(i) = disps.iter().position(|&d| d <= 0.0) {
        return Err(FrontendError::NonPositiveDepth {
            path,
            tensor: "disps".into(),
            value: shown(disps[i]),
            index: pixel_index(i, h, w),
        });
    }

    let intr = v.f64s("intrinsics")?;
    let rows = intr.len() / 4;
    v.finite("intrinsics", &intr, |i| {
        if rows == 1 && is.len() == 1 {
            format!("[component {i}]")
        } else {
            format!("[row {}, component {}]", i / 4, i % 4)
        }
    })?;
    let first = [intr[0], intr[1], intr[2], intr[3]];
    for (r, row) in intr.chunks_exact(4).enumerate().skip(1) {
        let values = [row[0], row[1], row[2], row[3]];
        if values != first {
            return Err(FrontendError::IntrinsicsDiffer {
                path,
                row: r,
                values,
                first,
            });
        }
    }
    if first[0] <= 0.0 || first[1] <= 0.0 {
        return Err(invalid(
            "intrinsics",
            format!(
                "non-positive focal length fx = {}, fy = {}",
                first[0], first[1]
            ),
        ));
    }

    let timestamps = v.i64s("timestamps")?;
    for k in 1..timestamps.len() {
        if timestamps[k] <= timestamps[k - 1] {
            return Err(FrontendError::TimestampsNotIncreasing {
                path,
                keyframe: k,
                value: timestamps[k],
                previous: timestamps[k - 1],
            });
        }
    }

    let mut edges = [Vec::with_capacity(e), Vec::with_capacity(e)];
    for (t, name) in ["ii", "jj"].into_iter().enumerate() {
        for (edge, &x) in v.i64s(name)?.iter().enumerate() {
            match usize::try_from(x) {
                Ok(k) if k < n => edges[t].push(k),
                _ => {
                    return Err(FrontendError::IndexOutOfRange {
                        path,
                        tensor: name.into(),
                        edge,
                        value: x,
                        n,
                    })
                }
            }
        }
    }
    let [ii, jj] = edges;
    if let Some(edge) = (0..e).find(|&k| ii[k] == jj[k]) {
        return Err(FrontendError::SelfEdge {
            path,
            edge,
            keyframe: ii[edge],
        });
    }

    let target = v.f32s("target")?;
    v.finite("target", &target, |i| edge_index(i, h, w))?;
    let weight = v.f32s("weight")?;
    v.finite("weight", &weight, |i| edge_index(i, h, w))?;
    if let Some(i) = weight.iter().position(|&x| !(0.0..=1.0).contains(&x)) {
        return Err(FrontendError::OutOfUnitRange {
            path,
            tensor: "weight".into(),
            value: shown(weight[i]),
            index: edge_index(i, h, w),
        });
    }
    let damping = if has_damping {
        let d = v.f32s("damping")?;
        v.finite("damping", &d, |i| pixel_index(i, h, w))?;
        // DROID's damping is a softplus output; a negative one would make the depth block of
        // the BA indefinite (the BA refuses it too, so refusing it here keeps `check` honest).
        if let Some(i) = d.iter().position(|&x| x < 0.0) {
            return Err(FrontendError::Invalid {
                path,
                tensor: "damping".into(),
                message: format!("negative value {} at {}", shown(d[i]), pixel_index(i, h, w)),
            });
        }
        Some(d)
    } else {
        None
    };
    // Everything but `upmask` is decoded into memory now: let the map's pages of those
    // tensors go (about 0.1 GB of `target` and `weight` for synth `euroc`).
    for name in source.names() {
        if name != "upmask" {
            source.release(name, None);
        }
    }
    let upmask = upmask_dtype.map(|dtype| {
        Upmask::Mapped(MappedUpmask {
            source: source.clone(),
            dtype,
            n,
            frame_len: UPMASK_CHANNELS * h * w,
        })
    });

    Ok(FrontendExport {
        metadata,
        n,
        e,
        h,
        w,
        poses,
        disps,
        intrinsics: first,
        image_size: [height as usize, width as usize],
        timestamps,
        ii,
        jj,
        target,
        weight,
        damping,
        upmask,
    })
}

/// The tensors [`write_export`] writes, in file order.
fn export_specs(x: &FrontendExport, opts: &WriteOptions) -> Vec<TensorSpec> {
    let (n, e, h, w) = (x.n, x.e, x.h, x.w);
    let mut specs = vec![
        TensorSpec::new("poses", opts.pose_dtype, &[n, 7]),
        TensorSpec::new("disps", Dtype::F32, &[n, h, w]),
        TensorSpec::new("intrinsics", Dtype::F64, &[4]),
        TensorSpec::new("image_size", Dtype::I64, &[2]),
        TensorSpec::new("timestamps", Dtype::I64, &[n]),
        TensorSpec::new("ii", Dtype::I64, &[e]),
        TensorSpec::new("jj", Dtype::I64, &[e]),
        TensorSpec::new("target", Dtype::F32, &[e, h, w, 2]),
        TensorSpec::new("weight", opts.weight_dtype, &[e, h, w, 2]),
    ];
    if x.damping.is_some() {
        specs.push(TensorSpec::new("damping", Dtype::F32, &[n, h, w]));
    }
    if x.upmask.is_some() {
        specs.push(TensorSpec::new(
            "upmask",
            opts.upmask_dtype,
            &[n, UPMASK_CHANNELS, h, w],
        ));
    }
    specs
}

/// Checks that the struct's vectors have the lengths its `n`, `e`, `h`, `w` imply.
fn check_consistent(path: &Path, x: &FrontendExport) -> Result<(), FrontendError> {
    let hw = x.h * x.w;
    let checks: [(&str, usize, usize); 8] = [
        ("poses", x.poses.len(), x.n),
        ("disps", x.disps.len(), x.n * hw),
        ("timestamps", x.timestamps.len(), x.n),
        ("ii", x.ii.len(), x.e),
        ("jj", x.jj.len(), x.e),
        ("target", x.target.len(), x.e * hw * 2),
        ("weight", x.weight.len(), x.e * hw * 2),
        (
            "damping",
            x.damping.as_ref().map_or(x.n * hw, Vec::len),
            x.n * hw,
        ),
    ];
    for (tensor, got, want) in checks {
        if got != want {
            return Err(FrontendError::Invalid {
                path: path.to_path_buf(),
                tensor: tensor.into(),
                message: format!(
                    "in-memory export has {got} entries, expected {want} (n = {}, e = {}, h = {}, w = {})",
                    x.n, x.e, x.h, x.w
                ),
            });
        }
    }
    if let Some(Upmask::InMemory(v)) = &x.upmask {
        let want = x.n * UPMASK_CHANNELS * hw;
        if v.len() != want {
            return Err(FrontendError::Invalid {
                path: path.to_path_buf(),
                tensor: "upmask".into(),
                message: format!("in-memory export has {} values, expected {want}", v.len()),
            });
        }
    }
    Ok(())
}

/// Writes one tensor of `x` to `sink` (called in [`export_specs`] order).
fn fill_tensor(x: &FrontendExport, sink: &mut TensorSink<'_>) -> Result<(), FrontendError> {
    let name = sink.spec().name.clone();
    let to_i64 = |v: &[usize]| -> Vec<i64> { v.iter().map(|&k| k as i64).collect() };
    match name.as_str() {
        "poses" => {
            let flat: Vec<f64> = x.poses.iter().flat_map(|p| p.to_txyz_qxyzw()).collect();
            sink.write_f64s(&flat)?
        }
        "disps" => sink.write_f32s(&x.disps)?,
        "intrinsics" => sink.write_f64s(&x.intrinsics)?,
        "image_size" => sink.write_i64s(&to_i64(&x.image_size))?,
        "timestamps" => sink.write_i64s(&x.timestamps)?,
        "ii" => sink.write_i64s(&to_i64(&x.ii))?,
        "jj" => sink.write_i64s(&to_i64(&x.jj))?,
        "target" => sink.write_f32s(&x.target)?,
        "weight" => sink.write_f32s(&x.weight)?,
        "damping" => sink.write_f32s(x.damping.as_deref().unwrap_or(&[]))?,
        "upmask" => {
            for k in 0..x.n {
                if let Some(frame) = x.upmask_frame_unchecked(k)? {
                    sink.write_f32s(&frame)?;
                }
            }
        }
        _ => {}
    }
    Ok(())
}

/// Writes `export` to `path` atomically, in `opts.container`, streaming `upmask` one keyframe
/// at a time. Metadata is `export.metadata`, with `format` and `version` added when absent.
/// Layout: `poses` \[N, 7\] (`opts.pose_dtype`), `disps` F32, `intrinsics` F64 \[4\],
/// `image_size` I64, `timestamps` I64, `ii`/`jj` I64, `target` F32, `weight`
/// (`opts.weight_dtype`), then `damping` F32 and `upmask` (`opts.upmask_dtype`) if present.
pub fn write_export(
    path: &Path,
    export: &FrontendExport,
    opts: &WriteOptions,
) -> Result<(), FrontendError> {
    let bad_opt = |tensor: &str, d: Dtype, allowed: &str| FrontendError::Invalid {
        path: path.to_path_buf(),
        tensor: tensor.into(),
        message: format!("cannot write as {d}, expected {allowed}"),
    };
    if !matches!(opts.pose_dtype, Dtype::F32 | Dtype::F64) {
        return Err(bad_opt("poses", opts.pose_dtype, "F32 or F64"));
    }
    if !matches!(opts.weight_dtype, Dtype::F32 | Dtype::F16) {
        return Err(bad_opt("weight", opts.weight_dtype, "F32 or F16"));
    }
    if !matches!(opts.upmask_dtype, Dtype::F16 | Dtype::F32) {
        return Err(bad_opt("upmask", opts.upmask_dtype, "F16 or F32"));
    }
    check_consistent(path, export)?;
    let mut metadata = export.metadata.clone();
    metadata
        .entry("format".into())
        .or_insert_with(|| FORMAT_NAME.into());
    metadata
        .entry("version".into())
        .or_insert_with(|| FORMAT_VERSION.into());
    let specs = export_specs(export, opts);
    let fill = |_: usize, sink: &mut TensorSink<'_>| fill_tensor(export, sink);
    match opts.container {
        Container::SafeTensors => SafeTensorsWriter::new(metadata, specs).write(path, fill),
        Container::Npz => write_npz(path, &metadata, &specs, fill),
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    const N: usize = 3;
    const H: usize = 2;
    const W: usize = 3;
    const E: usize = 4;

    fn fixture(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("fixtures/frontend")
            .join(name)
    }

    /// The closed forms of `fixtures/make_frontend_fixtures.py`.
    fn upmask_value(k: usize, c: usize, v: usize, u: usize) -> f32 {
        ((c % 17) as f32 - 8.0) * 0.25 + 0.125 * k as f32 - 0.0625 * v as f32 + 0.03125 * u as f32
    }

    fn tiny() -> FrontendExport {
        let quats = [
            [0.0, 0.0, 0.0, 1.0],
            [0.5, 0.5, 0.5, 0.5],
            [0.0, 0.0, 0.6, 0.8],
        ];
        let poses = (0..N)
            .map(|k| {
                let q = quats[k];
                let kf = k as f64;
                Se3::new(
                    UnitQuaternion::new_unchecked(Quaternion::new(q[3], q[0], q[1], q[2])),
                    Vector3::new(0.5 * kf, -0.25 * kf, 0.125 * kf),
                )
            })
            .collect();
        let mut disps = Vec::new();
        let mut damping = Vec::new();
        for k in 0..N {
            for v in 0..H {
                for u in 0..W {
                    disps.push(1.0 + 0.25 * k as f32 + 0.125 * v as f32 + 0.0625 * u as f32);
                    damping.push((1 + k + v + u) as f32 / 1024.0);
                }
            }
        }
        let mut target = Vec::new();
        for e in 0..E {
            for v in 0..H {
                for u in 0..W {
                    target.push(u as f32 + 0.125 * e as f32);
                    target.push(v as f32 - 0.125 * e as f32);
                }
            }
        }
        let weight = (0..E * H * W * 2).map(|i| (i % 5) as f32 / 4.0).collect();
        let mut upmask = Vec::new();
        for k in 0..N {
            for c in 0..UPMASK_CHANNELS {
                for v in 0..H {
                    for u in 0..W {
                        upmask.push(upmask_value(k, c, v, u));
                    }
                }
            }
        }
        let metadata = [
            ("format", FORMAT_NAME),
            ("version", FORMAT_VERSION),
            ("source", "make_frontend_fixtures.py"),
            ("sequence", "tiny"),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
        FrontendExport {
            metadata,
            n: N,
            e: E,
            h: H,
            w: W,
            poses,
            disps,
            intrinsics: [2.5, 2.0, 1.5, 1.0],
            image_size: [16, 24],
            timestamps: (0..N as i64)
                .map(|k| 1403715273262142976 + 50_000_000 * k)
                .collect(),
            ii: vec![0, 1, 1, 2],
            jj: vec![1, 0, 2, 1],
            target,
            weight,
            damping: Some(damping),
            upmask: Some(Upmask::InMemory(Arc::new(upmask))),
        }
    }

    /// `tiny` with random (non-dyadic) float values, to make bit-exact round trips meaningful.
    fn tiny_random(seed: u64) -> FrontendExport {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut x = tiny();
        for d in &mut x.disps {
            *d = rng.random_range(0.1f32..3.0);
        }
        for t in &mut x.target {
            *t = rng.random_range(-1.0f32..4.0);
        }
        for wt in &mut x.weight {
            *wt = rng.random_range(0.0f32..=1.0);
        }
        for p in &mut x.poses {
            let q = Quaternion::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(0.1..1.0),
            );
            *p = Se3::new(
                UnitQuaternion::from_quaternion(q),
                Vector3::new(rng.random(), rng.random(), rng.random()),
            );
        }
        x.intrinsics = [rng.random_range(1.0..60.0), 55.5, 31.25, 23.8];
        x
    }

    fn frames(x: &FrontendExport) -> Vec<Vec<u32>> {
        (0..x.n)
            .map(|k| {
                x.upmask_frame(k)
                    .unwrap()
                    .unwrap()
                    .iter()
                    .map(|v| v.to_bits())
                    .collect()
            })
            .collect()
    }

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// Field-by-field equality; floats bit for bit, poses within `pose_tol` (0 = bit exact).
    fn assert_same(a: &FrontendExport, b: &FrontendExport, pose_tol: f64) {
        assert_eq!(a.metadata, b.metadata);
        assert_eq!((a.n, a.e, a.h, a.w), (b.n, b.e, b.h, b.w));
        for (pa, pb) in a.poses.iter().zip(&b.poses) {
            let (va, vb) = (pa.to_txyz_qxyzw(), pb.to_txyz_qxyzw());
            for c in 0..7 {
                if pose_tol == 0.0 {
                    assert_eq!(va[c].to_bits(), vb[c].to_bits(), "{va:?} vs {vb:?}");
                } else {
                    assert!((va[c] - vb[c]).abs() <= pose_tol, "{va:?} vs {vb:?}");
                }
            }
        }
        assert_eq!(a.poses.len(), b.poses.len());
        assert_eq!(bits(&a.disps), bits(&b.disps));
        assert_eq!(
            a.intrinsics.map(f64::to_bits),
            b.intrinsics.map(f64::to_bits)
        );
        assert_eq!(a.image_size, b.image_size);
        assert_eq!(a.timestamps, b.timestamps);
        assert_eq!((&a.ii, &a.jj), (&b.ii, &b.jj));
        assert_eq!(bits(&a.target), bits(&b.target));
        assert_eq!(bits(&a.weight), bits(&b.weight));
        assert_eq!(
            a.damping.as_deref().map(bits),
            b.damping.as_deref().map(bits)
        );
        assert_eq!(a.upmask.is_some(), b.upmask.is_some());
        if a.upmask.is_some() {
            assert_eq!(frames(a), frames(b));
        }
    }

    #[test]
    fn python_fixtures_read_correctly() {
        let expected = tiny();
        for name in ["tiny.safetensors", "tiny.npz", "tiny_compressed.npz"] {
            let x = read_export(fixture(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
            // Poses were F32 in the fixture: within f32 rounding of the closed form, with a
            // renormalised quaternion.
            assert_same(&expected, &x, 1e-7);
            for p in &x.poses {
                assert!((p.rotation.quaternion().norm() - 1.0).abs() < 1e-15);
            }
            match &x.upmask {
                Some(Upmask::Mapped(m)) => {
                    assert_eq!(m.dtype(), Dtype::F16);
                    assert_eq!(m.path(), fixture(name));
                }
                other => panic!("{name}: upmask {other:?}"),
            }
            assert!(x.isolated_keyframes().is_empty());
        }
    }

    /// Copies a safetensors file, giving header entry `name` the dtype `dtype`: an existing
    /// tensor keeps its bytes; a new one gets a copy of tensor `like`'s bytes, appended to
    /// the data section (the tensors still tile it).
    fn add_st_entry(src: &Path, dst: &Path, name: &str, dtype: &str, like: &str) {
        let bytes = std::fs::read(src).unwrap();
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let mut v: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
        let data = &bytes[8 + n..];
        let mut extra = Vec::new();
        if v.get(name).is_some() {
            v[name]["dtype"] = serde_json::json!(dtype);
        } else {
            let offs = &v[like]["data_offsets"];
            let (b, e) = (
                offs[0].as_u64().unwrap() as usize,
                offs[1].as_u64().unwrap() as usize,
            );
            extra = data[b..e].to_vec();
            let at = data.len();
            v[name] = serde_json::json!({"dtype": dtype, "shape": [e - b], "data_offsets": [at, at + e - b]});
        }
        let json = serde_json::to_vec(&v).unwrap();
        let mut out = (json.len() as u64).to_le_bytes().to_vec();
        out.extend_from_slice(&json);
        out.extend_from_slice(data);
        out.extend_from_slice(&extra);
        std::fs::write(dst, out).unwrap();
    }

    #[test]
    fn an_extra_tensor_of_unknown_dtype_does_not_stop_the_export() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("extra.safetensors");
        add_st_entry(
            &fixture("tiny.safetensors"),
            &p,
            "debug_fp8",
            "F8_E4M3",
            "intrinsics",
        );
        let x = read_export(&p).unwrap();
        assert_same(&tiny(), &x, 1e-7);
        // A contract tensor of an unknown dtype is still refused, by name.
        let q = dir.path().join("bad.safetensors");
        add_st_entry(
            &fixture("tiny.safetensors"),
            &q,
            "damping",
            "C64",
            "intrinsics",
        );
        let e = read_export(&q).unwrap_err().to_string();
        assert!(e.contains("'damping'") && e.contains("C64"), "{e}");
    }

    /// `tiny` on a larger coarse grid `h × w` (same keyframes and edges), so that one
    /// keyframe of `upmask` spans many pages (16 × 16 in F16: 288 KiB).
    fn tiny_sized(h: usize, w: usize) -> FrontendExport {
        let mut x = tiny();
        x.h = h;
        x.w = w;
        x.image_size = [8 * h, 8 * w];
        x.disps = (0..N * h * w).map(|i| 1.0 + (i % 7) as f32 / 8.0).collect();
        x.damping = Some((0..N * h * w).map(|i| (i % 5) as f32 / 1024.0).collect());
        x.target = (0..E * h * w * 2).map(|i| (i % 11) as f32 * 0.5).collect();
        x.weight = (0..E * h * w * 2).map(|i| (i % 5) as f32 / 4.0).collect();
        let mut upmask = Vec::with_capacity(N * UPMASK_CHANNELS * h * w);
        for k in 0..N {
            for c in 0..UPMASK_CHANNELS {
                for v in 0..h {
                    for u in 0..w {
                        upmask.push(upmask_value(k, c, v % 4, u % 4));
                    }
                }
            }
        }
        x.upmask = Some(Upmask::InMemory(Arc::new(upmask)));
        x
    }

    /// Resident KiB of this process's mappings of `path` (the `Rss:` lines of
    /// `/proc/self/smaps` under the mapping headers that name the file); `None` when smaps
    /// cannot be read.
    #[cfg(target_os = "linux")]
    pub(crate) fn mapped_rss_kib(path: &Path) -> Option<u64> {
        let text = std::fs::read_to_string("/proc/self/smaps").ok()?;
        let want = std::fs::canonicalize(path).ok()?;
        let want = format!(" {}", want.to_str()?);
        let mut inside = false;
        let mut total = 0;
        for line in text.lines() {
            let first = line.split_whitespace().next().unwrap_or("");
            if first.contains('-') && first.chars().all(|c| c.is_ascii_hexdigit() || c == '-') {
                inside = line.ends_with(&want);
            } else if inside {
                if let Some(v) = line.strip_prefix("Rss:") {
                    total += v.trim().trim_end_matches("kB").trim().parse::<u64>().ok()?;
                }
            }
        }
        Some(total)
    }

    #[test]
    fn mapped_upmask_pages_are_released_after_decoding() {
        let dir = tempfile::tempdir().unwrap();
        let (h, w) = (16, 16);
        let x = tiny_sized(h, w);
        let expected = frames(&x);
        let frame_kib = (UPMASK_CHANNELS * h * w * 2 / 1024) as u64;
        for (name, container) in [
            ("r.safetensors", Container::SafeTensors),
            ("r.npz", Container::Npz),
        ] {
            let p = dir.path().join(name);
            let opts = WriteOptions {
                container,
                ..WriteOptions::default()
            };
            write_export(&p, &x, &opts).unwrap();
            let y = read_export(&p).unwrap();
            let Some(Upmask::Mapped(m)) = &y.upmask else {
                panic!("{name}: not mapped")
            };
            // Decoding a keyframe again after its pages were released gives the same values.
            for (k, want) in expected.iter().enumerate() {
                let first = bits(&y.upmask_frame(k).unwrap().unwrap());
                let again = bits(&y.upmask_frame(k).unwrap().unwrap());
                assert_eq!(&first, want, "{name}: keyframe {k}");
                assert_eq!(first, again, "{name}: keyframe {k} after the release");
            }
            assert_same(&x, &y, 0.0);
            assert!(m.source.release("upmask", Some(0)), "{name}");
            assert!(!m.source.release("upmask", Some(N)), "{name}");
            assert!(!m.source.release("missing", None), "{name}");
            #[cfg(target_os = "linux")]
            if let Some(after) = mapped_rss_kib(&p) {
                // Every keyframe was decoded (twice): without the release all N would be
                // resident. What may remain is the kernel's fault-around of a few pages.
                assert!(
                    after < frame_kib,
                    "{name}: {after} KiB of the map resident after decoding, one keyframe is {frame_kib} KiB"
                );
                // The measurement sees pages that are touched and not released...
                let view = m.source.view("upmask").unwrap().unwrap();
                let sum: u64 = view
                    .bytes()
                    .iter()
                    .step_by(512)
                    .map(|&b| u64::from(b))
                    .sum();
                std::hint::black_box(sum);
                drop(view);
                let touched = mapped_rss_kib(&p).unwrap();
                assert!(
                    touched >= N as u64 * frame_kib * 9 / 10,
                    "{name}: only {touched} KiB resident after touching every page"
                );
                // ...and their release.
                assert!(m.source.release("upmask", None));
                let released = mapped_rss_kib(&p).unwrap();
                assert!(released < frame_kib, "{name}: {released} KiB left");
            }
        }
        // DEFLATE entries are inflated into memory: nothing to release, values unchanged.
        let c = read_export(fixture("tiny_compressed.npz")).unwrap();
        let Some(Upmask::Mapped(m)) = &c.upmask else {
            panic!("not mapped")
        };
        assert_eq!(frames(&c), frames(&tiny()));
        assert!(!m.source.release("upmask", Some(0)));
    }

    #[test]
    fn lazy_upmask_frames() {
        let x = read_export(fixture("tiny.safetensors")).unwrap();
        let f1 = x.upmask_frame(1).unwrap().unwrap();
        assert_eq!(f1.len(), UPMASK_CHANNELS * H * W);
        assert_eq!(f1[(37 * H + 1) * W + 2], upmask_value(1, 37, 1, 2));
        let e = x.upmask_frame(3).unwrap_err().to_string();
        assert!(e.contains("keyframe 3 outside 0..3"), "{e}");
        let mut none = tiny();
        none.upmask = None;
        assert!(none.upmask_frame(0).unwrap().is_none());
        // The mapped handle keeps the file alive after the export is dropped.
        let handle = x.upmask.clone();
        drop(x);
        let Some(Upmask::Mapped(m)) = handle else {
            panic!("not mapped")
        };
        assert_eq!(m.frame(2).unwrap()[0], upmask_value(2, 0, 0, 0));
    }

    #[test]
    fn round_trips_are_bit_exact_in_both_containers() {
        let dir = tempfile::tempdir().unwrap();
        let x = tiny_random(7);
        let cases = [
            ("a.safetensors", WriteOptions::default()),
            (
                "a.npz",
                WriteOptions {
                    container: Container::Npz,
                    ..WriteOptions::default()
                },
            ),
            (
                "b.safetensors",
                WriteOptions {
                    upmask_dtype: Dtype::F32,
                    ..WriteOptions::default()
                },
            ),
        ];
        for (name, opts) in cases {
            let p = dir.path().join(name);
            assert_eq!(WriteOptions::for_path(&p).container, opts.container);
            write_export(&p, &x, &opts).unwrap();
            let y = read_export(&p).unwrap();
            assert_same(&x, &y, 0.0);
            // Re-export from the mapped upmask into the other container.
            let q = dir.path().join(format!("re-{name}.npz"));
            write_export(&q, &y, &WriteOptions::for_path(&q)).unwrap();
            assert_same(&x, &read_export(&q).unwrap(), 0.0);
        }
        // Lossy dtypes: F32 poses and F16 weights round to those types.
        let p = dir.path().join("c.safetensors");
        let opts = WriteOptions {
            pose_dtype: Dtype::F32,
            weight_dtype: Dtype::F16,
            ..WriteOptions::default()
        };
        write_export(&p, &x, &opts).unwrap();
        let y = read_export(&p).unwrap();
        for (a, b) in x.poses.iter().zip(&y.poses) {
            let (a, b) = (a.to_txyz_qxyzw(), b.to_txyz_qxyzw());
            for c in 0..7 {
                assert!((a[c] - b[c]).abs() < 2e-7, "{a:?} {b:?}");
            }
        }
        for (a, b) in x.weight.iter().zip(&y.weight) {
            assert_eq!(half::f16::from_f32(*a).to_f32(), *b);
        }
        // Deterministic output.
        let p2 = dir.path().join("c2.safetensors");
        write_export(&p2, &x, &opts).unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), std::fs::read(&p2).unwrap());
    }

    #[test]
    fn generated_upmask_is_streamed_per_keyframe() {
        use std::sync::atomic::{AtomicUsize, Ordering};
        let dir = tempfile::tempdir().unwrap();
        let calls = Arc::new(AtomicUsize::new(0));
        let c2 = calls.clone();
        let mut x = tiny();
        x.upmask = Some(Upmask::Generated(Arc::new(move |k| {
            c2.fetch_add(1, Ordering::SeqCst);
            let mut f = Vec::new();
            for c in 0..UPMASK_CHANNELS {
                for v in 0..H {
                    for u in 0..W {
                        f.push(upmask_value(k, c, v, u));
                    }
                }
            }
            f
        })));
        let p = dir.path().join("g.npz");
        write_export(&p, &x, &WriteOptions::for_path(&p)).unwrap();
        assert_eq!(calls.load(Ordering::SeqCst), N);
        assert_same(&tiny(), &read_export(&p).unwrap(), 0.0);
        // A generator returning the wrong length is an error, not a panic, and leaves no file.
        x.upmask = Some(Upmask::Generated(Arc::new(|_| vec![0.0; 5])));
        let q = dir.path().join("bad.safetensors");
        let e = write_export(&q, &x, &WriteOptions::default()).unwrap_err();
        assert!(e.to_string().contains("generator gave 5 values"), "{e}");
        assert!(!q.exists());
    }

    #[test]
    fn writer_rejects_inconsistent_structs() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.safetensors");
        let mut x = tiny();
        x.disps.pop();
        let e = write_export(&p, &x, &WriteOptions::default()).unwrap_err();
        assert!(e.to_string().contains("tensor 'disps'"), "{e}");
        let opts = WriteOptions {
            pose_dtype: Dtype::I64,
            ..WriteOptions::default()
        };
        assert!(write_export(&p, &tiny(), &opts).is_err());
        let mut x = tiny();
        x.upmask = Some(Upmask::InMemory(Arc::new(vec![0.0; 3])));
        assert!(write_export(&p, &x, &WriteOptions::default()).is_err());
        assert!(!p.exists());
    }

    #[test]
    fn isolated_keyframes_are_listed() {
        let mut x = tiny();
        x.e = 2;
        x.ii = vec![0, 1];
        x.jj = vec![1, 0];
        x.target.truncate(2 * H * W * 2);
        x.weight.truncate(2 * H * W * 2);
        assert_eq!(x.isolated_keyframes(), vec![2]);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("iso.safetensors");
        write_export(&p, &x, &WriteOptions::default()).unwrap();
        assert_eq!(read_export(&p).unwrap().isolated_keyframes(), vec![2]);
    }

    /// Tensor data for hand-built (possibly invalid) files.
    #[derive(Clone, Debug)]
    enum Data {
        F(Vec<f64>),
        I(Vec<i64>),
    }

    struct Raw {
        meta: BTreeMap<String, String>,
        tensors: Vec<(TensorSpec, Data)>,
    }

    impl Raw {
        /// All tensors of `x` as written by `write_export` with `opts` (dtypes preserved).
        fn from(x: &FrontendExport, opts: &WriteOptions) -> Raw {
            let dir = tempfile::tempdir().unwrap();
            let p = dir.path().join("src.safetensors");
            write_export(&p, x, opts).unwrap();
            let f = SafeTensorsFile::open(&p).unwrap();
            let tensors = export_specs(x, opts)
                .into_iter()
                .map(|spec| {
                    let v = f.tensor(&spec.name).unwrap();
                    let d = if spec.dtype.is_float() {
                        Data::F(v.to_f64_vec())
                    } else {
                        Data::I(v.to_i64_vec().unwrap())
                    };
                    (spec, d)
                })
                .collect();
            Raw {
                meta: f.metadata().clone(),
                tensors,
            }
        }

        fn get(&mut self, name: &str) -> &mut (TensorSpec, Data) {
            self.tensors
                .iter_mut()
                .find(|(s, _)| s.name == name)
                .unwrap()
        }

        fn f(&mut self, name: &str) -> &mut Vec<f64> {
            match &mut self.get(name).1 {
                Data::F(v) => v,
                Data::I(_) => panic!("{name} is integer"),
            }
        }

        fn i(&mut self, name: &str) -> &mut Vec<i64> {
            match &mut self.get(name).1 {
                Data::I(v) => v,
                Data::F(_) => panic!("{name} is float"),
            }
        }

        fn write(&self, path: &Path) {
            let specs: Vec<TensorSpec> = self.tensors.iter().map(|(s, _)| s.clone()).collect();
            let fill = |i: usize, sink: &mut TensorSink<'_>| -> Result<(), ContainerError> {
                let (spec, data) = &self.tensors[i];
                match (spec.dtype.is_float(), data) {
                    (true, Data::F(v)) => sink.write_f64s(v),
                    (true, Data::I(v)) => {
                        sink.write_f64s(&v.iter().map(|&x| x as f64).collect::<Vec<_>>())
                    }
                    (false, Data::I(v)) => sink.write_i64s(v),
                    (false, Data::F(v)) => {
                        sink.write_i64s(&v.iter().map(|&x| x as i64).collect::<Vec<_>>())
                    }
                }
            };
            match Container::from_extension(path) {
                Some(Container::Npz) => write_npz(path, &self.meta, &specs, fill).unwrap(),
                _ => SafeTensorsWriter::new(self.meta.clone(), specs)
                    .write(path, fill)
                    .unwrap(),
            }
        }
    }

    type Mutation = fn(&mut Raw);

    /// Every contract violation, with the text its message must contain.
    fn violations() -> Vec<(&'static str, Mutation, &'static str)> {
        vec![
            (
                "no-target",
                |r| r.tensors.retain(|(s, _)| s.name != "target"),
                "missing required tensor 'target'",
            ),
            (
                "no-version",
                |r| { r.meta.remove("version"); },
                "missing required metadata key 'version'",
            ),
            (
                "no-format",
                |r| { r.meta.remove("format"); },
                "missing required metadata key 'format'",
            ),
            (
                "bad-format",
                |r| { r.meta.insert("format".into(), "droid".into()); },
                "metadata 'format' is 'droid', expected 'pvfusion-frontend'",
            ),
            (
                "version-2",
                |r| { r.meta.insert("version".into(), "2".into()); },
                "unknown version '2'",
            ),
            (
                "disps-f64",
                |r| r.get("disps").0.dtype = Dtype::F64,
                "tensor 'disps': dtype F64 not allowed, expected F32",
            ),
            (
                "ts-i32",
                |r| { r.get("timestamps").0.dtype = Dtype::I32; *r.i("timestamps") = vec![1, 2, 3]; },
                "tensor 'timestamps': dtype I32 not allowed, expected I64",
            ),
            (
                "weight-f64",
                |r| r.get("weight").0.dtype = Dtype::F64,
                "tensor 'weight': dtype F64 not allowed, expected F32 or F16",
            ),
            (
                "ii-f32",
                |r| r.get("ii").0.dtype = Dtype::F32,
                "tensor 'ii': dtype F32 not allowed, expected I32 or I64",
            ),
            (
                "disps-rank",
                |r| r.get("disps").0.shape = vec![3, 6],
                "tensor 'disps': rank 2 (shape [3, 6]), expected [N, h, w]",
            ),
            (
                "poses-shape",
                |r| r.get("poses").0.shape = vec![7, 3],
                "tensor 'poses': shape [7, 3] disagrees with [N, 7]",
            ),
            (
                "disps-n",
                |r| { r.get("disps").0.shape = vec![2, 3, 3]; },
                "tensor 'disps': shape [2, 3, 3] disagrees with [N, h, w]",
            ),
            (
                "target-hw",
                |r| r.get("target").0.shape = vec![4, 3, 2, 2],
                "tensor 'target': shape [4, 3, 2, 2] disagrees with [E, h, w, 2]",
            ),
            (
                "jj-e",
                |r| { r.get("jj").0.shape = vec![3]; r.i("jj").pop(); },
                "tensor 'jj': shape [3] disagrees with [E] = [4] (E from 'ii')",
            ),
            (
                "ts-n",
                |r| { r.get("timestamps").0.shape = vec![2]; r.i("timestamps").pop(); },
                "tensor 'timestamps': shape [2] disagrees",
            ),
            (
                "damping-n",
                |r| { r.get("damping").0.shape = vec![2, 2, 3]; r.f("damping").truncate(12); },
                "tensor 'damping': shape [2, 2, 3] disagrees",
            ),
            (
                "upmask-c",
                |r| { r.get("upmask").0.shape = vec![3, 575, 2, 3]; r.f("upmask").truncate(3 * 575 * 6); },
                "tensor 'upmask': shape [3, 575, 2, 3] disagrees",
            ),
            (
                "intr-shape",
                |r| { r.get("intrinsics").0.shape = vec![2, 4]; r.f("intrinsics").extend([2.5, 2.0, 1.5, 1.0]); },
                "tensor 'intrinsics': shape [2, 4] disagrees with [N, 4]",
            ),
            (
                "image-size",
                |r| r.i("image_size")[1] = 25,
                "tensor 'image_size': [H, W] = [16, 25] but the coarse grid h × w = 2 × 3 needs [8h, 8w] = [16, 24]",
            ),
            (
                "ii-range",
                |r| r.i("ii")[1] = 3,
                "tensor 'ii': keyframe index 3 outside 0..3 at [edge 1]",
            ),
            (
                "jj-negative",
                |r| r.i("jj")[2] = -1,
                "tensor 'jj': keyframe index -1 outside 0..3 at [edge 2]",
            ),
            (
                "self-edge",
                |r| r.i("jj")[3] = 2,
                "self-edge at [edge 3] (ii = jj = 2)",
            ),
            (
                "target-nan",
                |r| { let t = r.f("target"); t[((2 * H + 1) * W + 1) * 2] = f64::NAN; t[((W + 2) * 2) + 1 + H * W * 2] = f64::NAN; },
                "tensor 'target': non-finite value NaN at [edge 1, v 1, u 2, c 1]",
            ),
            (
                "weight-high",
                |r| r.f("weight")[((3 * H + 1) * W + 2) * 2] = 1.5,
                "tensor 'weight': value 1.5 outside [0, 1] at [edge 3, v 1, u 2, c 0]",
            ),
            (
                "weight-low",
                |r| r.f("weight")[1] = -0.25,
                "tensor 'weight': value -0.25 outside [0, 1] at [edge 0, v 0, u 0, c 1]",
            ),
            (
                "weight-inf",
                |r| r.f("weight")[3] = f64::INFINITY,
                "tensor 'weight': non-finite value inf at [edge 0, v 0, u 1, c 1]",
            ),
            (
                "disps-zero",
                |r| r.f("disps")[H * W + W] = 0.0,
                "tensor 'disps': non-positive inverse depth 0 at [keyframe 1, v 1, u 0]",
            ),
            (
                "disps-negative",
                |r| r.f("disps")[5] = -0.5,
                "tensor 'disps': non-positive inverse depth -0.5 at [keyframe 0, v 1, u 2]",
            ),
            (
                "disps-nan",
                |r| r.f("disps")[17] = f64::NAN,
                "tensor 'disps': non-finite value NaN at [keyframe 2, v 1, u 2]",
            ),
            (
                "damping-inf",
                |r| r.f("damping")[7] = f64::NEG_INFINITY,
                "tensor 'damping': non-finite value -inf at [keyframe 1, v 0, u 1]",
            ),
            (
                "quat-norm",
                |r| { for c in 3..7 { r.f("poses")[7 + c] *= 1.002; } },
                "at [keyframe 1] is off by more than 1e-3",
            ),
            (
                "pose-nan",
                |r| r.f("poses")[14] = f64::NAN,
                "tensor 'poses': non-finite value NaN at [keyframe 2, component 0]",
            ),
            (
                "ts-equal",
                |r| { let t = r.i("timestamps"); t[2] = t[1]; },
                "tensor 'timestamps': not strictly increasing at [keyframe 2]",
            ),
            (
                "ts-decreasing",
                |r| r.i("timestamps")[1] = 0,
                "not strictly increasing at [keyframe 1]: 0 after 1403715273262142976",
            ),
            (
                "intr-rows",
                |r| { r.get("intrinsics").0.shape = vec![3, 4]; let f = r.f("intrinsics"); let row = f.clone(); f.extend(&row); f.extend([2.5, 2.0, 1.5, 1.25]); },
                "tensor 'intrinsics': row 2 [2.5, 2.0, 1.5, 1.25] differs from row 0",
            ),
            (
                "intr-fx",
                |r| r.f("intrinsics")[0] = 0.0,
                "tensor 'intrinsics': non-positive focal length",
            ),
            (
                "no-keyframes",
                |r| {
                    r.get("poses").0.shape = vec![0, 7];
                    r.f("poses").clear();
                },
                "tensor 'poses': no keyframes (N = 0)",
            ),
            (
                "upmask-f64",
                |r| r.get("upmask").0.dtype = Dtype::F64,
                "tensor 'upmask': dtype F64 not allowed, expected F16 or F32",
            ),
            (
                "damping-rank",
                |r| r.get("damping").0.shape = vec![18],
                "tensor 'damping': rank 1 (shape [18]), expected [N, h, w]",
            ),
            (
                "intr-inf",
                |r| r.f("intrinsics")[2] = f64::INFINITY,
                "tensor 'intrinsics': non-finite value inf at [component 2]",
            ),
        ]
    }

    #[test]
    fn every_contract_violation_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let base = Raw::from(&tiny(), &WriteOptions::default());
        for (label, mutate, expected) in violations() {
            for ext in ["safetensors", "npz"] {
                let mut raw = Raw {
                    meta: base.meta.clone(),
                    tensors: base.tensors.clone(),
                };
                mutate(&mut raw);
                let p = dir.path().join(format!("{label}.{ext}"));
                raw.write(&p);
                let err = match read_export(&p) {
                    Ok(_) => panic!("{label}.{ext}: accepted"),
                    Err(e) => e.to_string(),
                };
                let prefix = format!("{}: ", p.display());
                assert!(err.starts_with(&prefix), "{label}: {err}");
                assert!(
                    err.contains(expected),
                    "{label}: {err}\n  expected: {expected}"
                );
                assert!(!err.contains('\n'), "{label}: {err}");
            }
        }
    }

    #[test]
    fn shape_messages_name_the_expected_layout() {
        // N is read from `poses` only when it has 7 columns: a transposed [7, N] used to give
        // "disagrees with [N, 7] = [7, 7]"; a fixed layout gave "[4] = [4]" (review F16).
        let dir = tempfile::tempdir().unwrap();
        let base = Raw::from(&tiny(), &WriteOptions::default());
        let cases: [(&str, Mutation, &str); 4] = [
            (
                "poses-transposed",
                |r| r.get("poses").0.shape = vec![7, N],
                "tensor 'poses': shape [7, 3] disagrees with [N, 7] (one row [tx, ty, tz, qx, qy, qz, qw] per keyframe; transposed? 'disps' has N = 3)",
            ),
            (
                "poses-columns",
                |r| { r.get("poses").0.shape = vec![N, 6]; r.f("poses").truncate(N * 6); },
                "tensor 'poses': shape [3, 6] disagrees with [N, 7] (one row [tx, ty, tz, qx, qy, qz, qw] per keyframe)",
            ),
            (
                "intrinsics-5",
                |r| { r.get("intrinsics").0.shape = vec![5]; r.f("intrinsics").push(1.0); },
                "tensor 'intrinsics': shape [5] disagrees with the expected [4]",
            ),
            (
                "image-size-3",
                |r| { r.get("image_size").0.shape = vec![3]; r.i("image_size").push(1); },
                "tensor 'image_size': shape [3] disagrees with the expected [2] ([H, W])",
            ),
        ];
        for (label, mutate, expected) in cases {
            let mut raw = Raw {
                meta: base.meta.clone(),
                tensors: base.tensors.clone(),
            };
            mutate(&mut raw);
            let p = dir.path().join(format!("{label}.safetensors"));
            raw.write(&p);
            assert_eq!(
                read_export(&p).unwrap_err().to_string(),
                format!("{}: {expected}", p.display()),
                "{label}"
            );
        }
    }

    #[test]
    fn exact_weight_message() {
        let dir = tempfile::tempdir().unwrap();
        let mut raw = Raw::from(&tiny(), &WriteOptions::default());
        raw.f("weight")[((3 * H + 1) * W + 2) * 2] = 1.5;
        let p = dir.path().join("frontend.safetensors");
        raw.write(&p);
        assert_eq!(
            read_export(&p).unwrap_err().to_string(),
            format!(
                "{}: tensor 'weight': value 1.5 outside [0, 1] at [edge 3, v 1, u 2, c 0]",
                p.display()
            )
        );
    }

    #[test]
    fn tolerated_variants_are_accepted() {
        let dir = tempfile::tempdir().unwrap();
        let mut raw = Raw::from(&tiny(), &WriteOptions::default());
        // Quaternion off by 5e-4: renormalised.
        for c in 3..7 {
            raw.f("poses")[7 + c] *= 1.0005;
        }
        // [N, 4] F32 intrinsics with equal rows, I32 indices, F16 weights, no upmask/damping.
        let intr = raw.get("intrinsics");
        intr.0 = TensorSpec::new("intrinsics", Dtype::F32, &[N, 4]);
        intr.1 = Data::F([2.5, 2.0, 1.5, 1.0].repeat(N));
        raw.get("ii").0.dtype = Dtype::I32;
        raw.get("image_size").0.dtype = Dtype::I32;
        raw.get("weight").0.dtype = Dtype::F16;
        raw.tensors
            .retain(|(s, _)| s.name != "upmask" && s.name != "damping");
        raw.tensors
            .push((TensorSpec::new("extra", Dtype::U8, &[1]), Data::I(vec![1])));
        for ext in ["safetensors", "npz"] {
            let p = dir.path().join(format!("ok.{ext}"));
            raw.write(&p);
            let x = read_export(&p).unwrap();
            let q = x.poses[1].rotation.quaternion();
            assert!((q.norm() - 1.0).abs() < 1e-12);
            assert!((q.w - 0.5).abs() < 1e-12);
            assert_eq!(x.intrinsics, [2.5, 2.0, 1.5, 1.0]);
            assert!(x.upmask.is_none() && x.damping.is_none());
            assert_eq!(x.damping_at(2, 5), 1e-6);
            assert_eq!(x.ii, vec![0, 1, 1, 2]);
        }
    }

    #[test]
    fn lazy_non_finite_upmask() {
        let dir = tempfile::tempdir().unwrap();
        let mut raw = Raw::from(&tiny(), &WriteOptions::default());
        let at = ((2 * UPMASK_CHANNELS + 5) * H + 1) * W;
        raw.f("upmask")[at] = f64::INFINITY;
        for ext in ["safetensors", "npz"] {
            let p = dir.path().join(format!("up.{ext}"));
            raw.write(&p);
            let x = read_export(&p).unwrap();
            assert!(x.upmask_frame(0).unwrap().is_some());
            let e = x.upmask_frame(2).unwrap_err().to_string();
            assert_eq!(
                e,
                format!(
                    "{}: tensor 'upmask': non-finite value inf at [keyframe 2, channel 5, v 1, u 0]",
                    p.display()
                )
            );
        }
    }

    #[test]
    #[cfg(unix)]
    fn fifo_export_is_refused_without_blocking() {
        // Without an extension the container is sniffed from the first bytes; opening a FIFO
        // for that blocked until a writer came. Run in a thread so a regression fails here
        // instead of hanging the test run.
        let dir = tempfile::tempdir().unwrap();
        for name in ["export", "export.safetensors", "export.npz"] {
            let fifo = dir.path().join(name);
            let c = std::ffi::CString::new(fifo.as_os_str().as_encoded_bytes()).unwrap();
            // SAFETY: `c` is a valid NUL-terminated path.
            assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
            let (tx, rx) = std::sync::mpsc::channel();
            let p = fifo.clone();
            std::thread::spawn(move || {
                let _ = tx.send(read_export(&p).map(|_| ()).map_err(|e| e.to_string()));
            });
            let got = rx
                .recv_timeout(std::time::Duration::from_secs(20))
                .unwrap_or_else(|_| panic!("{name}: reading a FIFO export blocked"));
            assert_eq!(
                got.unwrap_err(),
                format!("{}: not a regular file (a FIFO)", fifo.display())
            );
        }
    }

    #[test]
    fn container_faults_are_reported_with_the_path() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let good_st = d.join("good.safetensors");
        let good_npz = d.join("good.npz");
        write_export(&good_st, &tiny(), &WriteOptions::for_path(&good_st)).unwrap();
        write_export(&good_npz, &tiny(), &WriteOptions::for_path(&good_npz)).unwrap();
        let st = std::fs::read(&good_st).unwrap();
        let npz = std::fs::read(&good_npz).unwrap();
        let check = |name: &str, bytes: &[u8], expected: &str| {
            let p = d.join(name);
            std::fs::write(&p, bytes).unwrap();
            let e = read_export(&p).unwrap_err().to_string();
            assert!(e.starts_with(&format!("{}: ", p.display())), "{name}: {e}");
            assert!(e.contains(expected), "{name}: {e}");
            assert!(!e.contains('\n'));
        };
        check("empty.safetensors", b"", "file is 0 bytes");
        check("empty.npz", b"", "file is 0 bytes");
        check("trunc.safetensors", &st[..st.len() - 100], "exceed the");
        check("trunc.npz", &npz[..npz.len() / 2], "not a zip (.npz) file");
        let mut long = st.clone();
        long[..8].copy_from_slice(&(st.len() as u64).to_le_bytes());
        check("long.safetensors", &long, "header claims");
        check("magic.npz", &st, "wrong magic");
        check("magic.safetensors", &npz, "zip archive");
        check(
            "junk.bin",
            b"hello world, not a tensor file",
            "unrecognised container",
        );
        // Unknown extension: detected from the magic bytes.
        for (name, bytes) in [("st.bin", &st), ("np.bin", &npz)] {
            let p = d.join(name);
            std::fs::write(&p, bytes).unwrap();
            assert_same(&tiny(), &read_export(&p).unwrap(), 0.0);
        }
        let absent = d.join("absent.safetensors");
        let e = read_export(&absent).unwrap_err();
        assert!(matches!(
            e,
            FrontendError::Container(ContainerError::Io { .. })
        ));
        // In words, not "No such file or directory (os error 2)" / "(os error 21)", whether
        // the container comes from the extension or from the first bytes.
        assert_eq!(e.to_string(), format!("{}: not found", absent.display()));
        let absent = d.join("absent");
        assert_eq!(
            read_export(&absent).unwrap_err().to_string(),
            format!("{}: not found", absent.display())
        );
        for folder in [
            d.join("folder.safetensors"),
            d.join("folder.npz"),
            d.join("folder"),
        ] {
            std::fs::create_dir(&folder).unwrap();
            assert_eq!(
                read_export(&folder).unwrap_err().to_string(),
                format!("{}: is a folder, expected a file", folder.display())
            );
        }
    }
}
