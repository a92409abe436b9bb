//! Memory estimates made before allocating, from the export's dimensions alone.
//!
//! The estimate counts the buffers that live at the same time during the largest stage:
//!
//! * the export held in memory: `target` and `weight` (`E·h·w·2` values each, as f32),
//!   `disps` and `damping` (`N·h·w` f32 each); `upmask` is memory-mapped and decoded one
//!   keyframe at a time, so it counts for one keyframe only;
//! * the BA linearisation: per edge and coarse pixel a 6-vector `E_j` plus `C` and `b_d`
//!   (8 f64 = 64 bytes), and per keyframe the inverse depths and their steps (f64);
//! * the reduced camera system with `P` free poses: with the dense solver `(6P)²` f64 for
//!   the matrix, its factor and the covariance workspace (three copies);
//! * one keyframe at full resolution (`H·W`: depth, σ, colour, masks: ~32 bytes a pixel).
//!
//! The TSDF grows with the observed surface, not with the inputs; it is reported after
//! fusion in `report.json`.

use serde::Serialize;

/// An itemised memory estimate, in bytes.
#[derive(Clone, Copy, Debug, Default, Serialize, PartialEq, Eq)]
pub struct MemoryEstimate {
    /// The export's tensors held in memory.
    pub export: u64,
    /// The bundle adjustment's per-pixel linearisation buffers.
    pub linearization: u64,
    /// The reduced camera system, its factor and the covariance workspace.
    pub reduced_system: u64,
    /// One keyframe's full-resolution maps during upsampling and fusion.
    pub per_keyframe: u64,
    /// The sum of the above.
    pub total: u64,
}

/// Estimates the memory a reconstruction needs for an export of N keyframes, E edges,
/// a coarse grid h × w and full images H × W = 8h × 8w (all arithmetic saturating).
pub fn estimate(n: usize, e: usize, h: usize, w: usize) -> MemoryEstimate {
    let (n, e, hw) = (n as u64, e as u64, (h as u64).saturating_mul(w as u64));
    let export = e
        .saturating_mul(hw)
        .saturating_mul(2 * 4 * 2)
        .saturating_add(n.saturating_mul(hw).saturating_mul(4 * 2))
        .saturating_add(hw.saturating_mul(576 * 4));
    let linearization = e
        .saturating_mul(hw)
        .saturating_mul(64)
        .saturating_add(n.saturating_mul(hw).saturating_mul(8 * 4));
    let p6 = n.saturating_sub(1).saturating_mul(6);
    let reduced_system = p6.saturating_mul(p6).saturating_mul(8 * 3);
    let per_keyframe = hw.saturating_mul(64).saturating_mul(32);
    let total = export
        .saturating_add(linearization)
        .saturating_add(reduced_system)
        .saturating_add(per_keyframe);
    MemoryEstimate {
        export,
        linearization,
        reduced_system,
        per_keyframe,
        total,
    }
}

/// Formats a byte count for people: `1.5 GiB`, `320.0 MiB`, `12 KiB`.
pub fn human_bytes(b: u64) -> String {
    const K: f64 = 1024.0;
    let f = b as f64;
    if f >= K * K * K {
        format!("{:.2} GiB", f / (K * K * K))
    } else if f >= K * K {
        format!("{:.1} MiB", f / (K * K))
    } else if f >= K {
        format!("{:.0} KiB", f / K)
    } else {
        format!("{b} B")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn estimate_grows_with_edges_and_saturates() {
        let a = estimate(300, 3000, 48, 64);
        let b = estimate(300, 6000, 48, 64);
        assert!(b.total > a.total);
        assert_eq!(
            a.total,
            a.export + a.linearization + a.reduced_system + a.per_keyframe
        );
        // 3000 edges × 3072 px × 64 B ≈ 590 MB of linearisation.
        assert!((a.linearization as f64 - 3000.0 * 3072.0 * 64.0).abs() < 1e8);
        let huge = estimate(usize::MAX, usize::MAX, usize::MAX, usize::MAX);
        assert_eq!(huge.total, u64::MAX);
    }

    #[test]
    fn human_bytes_units() {
        assert_eq!(human_bytes(512), "512 B");
        assert_eq!(human_bytes(3 * 1024 * 1024), "3.0 MiB");
        assert_eq!(human_bytes(3 * 1024 * 1024 * 1024), "3.00 GiB");
    }
}
