//! The front-end export (contract v1, see `docs/formats.md`): the in-memory form shared by
//! the readers (`.safetensors`, `.npz`), the writer, synth and the bundle adjustment.
//!
//! Notation: N keyframes, E edges, coarse grid h × w, full image H × W = 8h × 8w.

use std::collections::BTreeMap;
use std::sync::Arc;

use crate::geom::Se3;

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
}

impl std::fmt::Debug for Upmask {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Upmask::InMemory(v) => write!(f, "Upmask::InMemory({} values)", v.len()),
            Upmask::Generated(_) => write!(f, "Upmask::Generated"),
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

/// Errors of the export readers and writer.
#[derive(Debug, thiserror::Error)]
pub enum FrontendError {
    /// Placeholder until the reader lands.
    #[error("{0}")]
    Other(String),
}
