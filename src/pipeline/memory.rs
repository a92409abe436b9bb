//! Memory estimates made before allocating, from the export's dimensions alone.
//!
//! The estimate counts the buffers that live at the same time during the largest stage:
//!
//! * the export held in memory: `target` and `weight` (`E·h·w·2` values each, as f32),
//!   `disps` and `damping` (`N·h·w` f32 each); `upmask` is memory-mapped and decoded one
//!   keyframe at a time, and each keyframe's mapped pages are released after decoding
//!   ([`crate::io::safetensors::TensorSource::release`]), so it counts for one keyframe only
//!   (the mapped pages of the other tensors are released once they are decoded). An
//!   `np.savez_compressed` export's DEFLATE entries are inflated whole on first use and
//!   cached for the life of the reader: those of at least [`crate::io::npz::SPILL_MIN_BYTES`]
//!   (the `upmask` of any real sequence) into a mapped temporary file, released like a
//!   mapped entry, so they count as above; smaller ones into memory, so they are added at
//!   their full stored size ([`ExportDims::inflated`], [`MemoryEstimate::with_inflated`]);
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
    /// The part of `export` that is DEFLATE (`np.savez_compressed`) entries inflated whole
    /// on first read ([`MemoryEstimate::with_inflated`]); 0 when the export is read in place.
    pub inflated: u64,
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
        inflated: 0,
    }
}

/// Parses a memory size: a number with an optional unit, `512M`, `4G`, `1.5GiB`, `800MB`,
/// `65536` (bytes). `K`/`M`/`G`/`T` (with or without `B`/`iB`, any case) are powers of 1024:
/// a budget is compared with allocations, which the OS counts in pages of 2¹⁰ multiples.
pub fn parse_size(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let split = t
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let v: f64 = num
        .parse()
        .map_err(|_| format!("`{s}`: expected a size such as 512M, 4G or 1.5GiB"))?;
    let mult: f64 = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 1.0,
        "k" | "kb" | "kib" => 1024.0,
        "m" | "mb" | "mib" => 1024.0 * 1024.0,
        "g" | "gb" | "gib" => 1024.0 * 1024.0 * 1024.0,
        "t" | "tb" | "tib" => 1024.0 * 1024.0 * 1024.0 * 1024.0,
        u => return Err(format!("`{s}`: unknown unit `{u}` (use K, M, G or T)")),
    };
    let bytes = v * mult;
    if !(bytes.is_finite() && bytes < u64::MAX as f64) {
        return Err(format!("`{s}`: too large (at most 16 EiB)"));
    }
    if bytes < 1.0 {
        return Err(format!("`{s}`: must be at least 1 byte"));
    }
    Ok(bytes.round() as u64)
}

/// The fraction of the machine's memory that the default budget allows.
pub const DEFAULT_BUDGET_FRACTION: f64 = 0.75;

/// The budget used when the machine's memory cannot be read (`/proc/meminfo` absent).
pub const FALLBACK_BUDGET: u64 = 4 << 30;

/// Where the default budget comes from, for messages.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct Budget {
    /// Bytes allowed.
    pub bytes: u64,
    /// How it was chosen (`--max-memory`, `75% of MemAvailable`, …).
    pub source: String,
}

/// `MemAvailable` (else `MemTotal`) of `/proc/meminfo`-format text, in bytes.
pub fn meminfo_available(text: &str) -> Option<(u64, &'static str)> {
    let field = |key: &str| -> Option<u64> {
        let line = text.lines().find(|l| l.starts_with(key))?;
        let kb: u64 = line[key.len()..]
            .trim()
            .trim_end_matches("kB")
            .trim()
            .parse()
            .ok()?;
        kb.checked_mul(1024)
    };
    field("MemAvailable:")
        .map(|b| (b, "MemAvailable"))
        .or_else(|| field("MemTotal:").map(|b| (b, "MemTotal")))
}

/// The default budget: [`DEFAULT_BUDGET_FRACTION`] of the memory available to this process
/// — `MemAvailable` of `/proc/meminfo` (else `MemTotal`), lowered to the cgroup limit
/// (`/sys/fs/cgroup/memory.max`) when that is smaller — or [`FALLBACK_BUDGET`] when neither
/// can be read.
pub fn default_budget() -> Budget {
    let mem = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|t| meminfo_available(&t));
    let cgroup = std::fs::read_to_string("/sys/fs/cgroup/memory.max")
        .ok()
        .and_then(|t| t.trim().parse::<u64>().ok());
    let (bytes, what) = match (mem, cgroup) {
        (Some((m, _)), Some(c)) if c < m => (c, "the cgroup memory limit".to_string()),
        (Some((m, what)), _) => (m, what.to_string()),
        (None, Some(c)) => (c, "the cgroup memory limit".to_string()),
        (None, None) => {
            return Budget {
                bytes: FALLBACK_BUDGET,
                source: "default (machine memory unknown)".into(),
            }
        }
    };
    Budget {
        bytes: (bytes as f64 * DEFAULT_BUDGET_FRACTION) as u64,
        source: format!("default: {:.0}% of {what}", 100.0 * DEFAULT_BUDGET_FRACTION),
    }
}

/// `--max-memory` if given (parsed by [`parse_size`]), else [`default_budget`].
pub fn budget_from_option(opt: Option<&str>) -> Result<Budget, String> {
    match opt {
        Some(s) => Ok(Budget {
            bytes: parse_size(s).map_err(|e| format!("--max-memory {e}"))?,
            source: "--max-memory".into(),
        }),
        None => Ok(default_budget()),
    }
}

/// What the estimate needs to know of an export, read from its header alone.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ExportDims {
    /// Keyframes N (`poses`).
    pub n: usize,
    /// Edges E (`ii`).
    pub e: usize,
    /// Coarse grid height h (`disps`).
    pub h: usize,
    /// Coarse grid width w (`disps`).
    pub w: usize,
    /// Bytes of the tensors that are inflated whole into memory on first read (DEFLATE
    /// `.npz` entries below the spill threshold), at their stored dtype; 0 for safetensors
    /// and `np.savez` exports.
    pub inflated: u64,
}

impl ExportDims {
    /// The estimate for these dimensions, inflated tensors included.
    pub fn estimate(&self) -> MemoryEstimate {
        estimate(self.n, self.e, self.h, self.w).with_inflated(self.inflated)
    }
}

impl MemoryEstimate {
    /// Adds `bytes` of inflated container entries to the export's share and the total.
    pub fn with_inflated(mut self, bytes: u64) -> Self {
        self.export = self.export.saturating_add(bytes);
        self.total = self.total.saturating_add(bytes);
        self.inflated = self.inflated.saturating_add(bytes);
        self
    }
}

/// Bytes of the tensors of `src` that [`TensorSource::inflated_on_read`] materialises whole
/// (shape product × dtype size, saturating).
///
/// [`TensorSource::inflated_on_read`]: crate::io::safetensors::TensorSource::inflated_on_read
pub fn inflated_bytes(src: &dyn crate::io::safetensors::TensorSource) -> u64 {
    src.names()
        .into_iter()
        .filter(|name| src.inflated_on_read(name))
        .filter_map(|name| src.info(name))
        .map(|(dtype, shape)| {
            shape
                .iter()
                .fold(dtype.size() as u64, |acc, &d| acc.saturating_mul(d as u64))
        })
        .fold(0u64, u64::saturating_add)
}

/// The export's dimensions read from its header alone (tensor shapes of `poses`, `ii` and
/// `disps`, and which entries are compressed; nothing is decoded or allocated in proportion
/// to the data). `None` when a shape is missing or unusual: the full reader then reports the
/// fault.
pub fn export_dims(
    path: &std::path::Path,
) -> Result<Option<ExportDims>, crate::io::frontend::FrontendError> {
    let src = crate::io::frontend::open_source(path)?;
    let n = src.info("poses").and_then(|(_, s)| s.first().copied());
    let e = src.info("ii").and_then(|(_, s)| s.first().copied());
    let hw = src
        .info("disps")
        .and_then(|(_, s)| (s.len() == 3).then(|| (s[1], s[2])));
    Ok(match (n, e, hw) {
        (Some(n), Some(e), Some((h, w))) => Some(ExportDims {
            n,
            e,
            h,
            w,
            inflated: inflated_bytes(src.as_ref()),
        }),
        _ => None,
    })
}

/// Refuses an estimate above the budget: a one-line message naming the file, the need (with
/// its largest part) and the budget.
pub fn check_budget(
    what: &std::path::Path,
    est: &MemoryEstimate,
    budget: &Budget,
) -> Result<(), String> {
    if est.total <= budget.bytes {
        return Ok(());
    }
    let parts = [
        ("export", est.export),
        ("BA linearisation", est.linearization),
        ("reduced camera system", est.reduced_system),
        ("per-keyframe maps", est.per_keyframe),
    ];
    let (name, largest) = parts
        .iter()
        .copied()
        .max_by_key(|(_, b)| *b)
        .unwrap_or(("export", 0));
    // A compressed export's inflated entries are what an uncompressed one avoids.
    let remedy = if est.inflated > 0 {
        let fits = est.total.saturating_sub(est.inflated) <= budget.bytes;
        format!(
            "{} of it are np.savez_compressed entries inflated whole; the same export written \
             with np.savez or as safetensors is read in place{}; or raise --max-memory",
            human_bytes(est.inflated),
            if fits { " and fits the budget" } else { "" }
        )
    } else {
        "raise --max-memory or use a smaller export".to_string()
    };
    Err(format!(
        "{}: a reconstruction needs an estimated {} ({name}: {}) but the memory budget is {} ({}); \
         {remedy}",
        what.display(),
        human_bytes(est.total),
        human_bytes(largest),
        human_bytes(budget.bytes),
        budget.source
    ))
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
    fn compressed_npz_entries_count_whole() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/frontend");
        let mapped = export_dims(&dir.join("tiny.safetensors")).unwrap().unwrap();
        let stored = export_dims(&dir.join("tiny.npz")).unwrap().unwrap();
        let deflated = export_dims(&dir.join("tiny_compressed.npz"))
            .unwrap()
            .unwrap();
        assert_eq!((mapped.inflated, stored.inflated), (0, 0));
        assert_eq!(
            (deflated.n, deflated.e, deflated.h, deflated.w),
            (stored.n, stored.e, stored.h, stored.w)
        );
        // Every entry of the compressed fixture is DEFLATE: the sum of all tensor sizes.
        let src = crate::io::frontend::open_source(dir.join("tiny_compressed.npz")).unwrap();
        let (dtype, shape) = src.info("upmask").unwrap();
        let upmask = (dtype.size() * shape.iter().product::<usize>()) as u64;
        assert!(deflated.inflated >= upmask && upmask > 0);
        let total: u64 = src
            .names()
            .into_iter()
            .map(|n| {
                let (d, s) = src.info(n).unwrap();
                (d.size() * s.iter().product::<usize>()) as u64
            })
            .sum();
        assert_eq!(deflated.inflated, total);
        let (a, b) = (stored.estimate(), deflated.estimate());
        assert_eq!(b.total - a.total, total);
        assert_eq!(b.export - a.export, total);
    }

    #[test]
    fn sizes_parse_with_binary_units() {
        assert_eq!(parse_size("512M"), Ok(512 << 20));
        assert_eq!(parse_size("4G"), Ok(4 << 30));
        assert_eq!(parse_size("1.5GiB"), Ok(3 << 29));
        assert_eq!(parse_size("800mb"), Ok(800 << 20));
        assert_eq!(parse_size(" 65536 "), Ok(65536));
        assert_eq!(parse_size("2T"), Ok(2 << 40));
        for bad in ["", "G", "-1G", "1.2.3M", "5Q", "0", "nanG", "1e999G"] {
            assert!(parse_size(bad).is_err(), "{bad:?} accepted");
        }
        let too_large = parse_size("99999999999T").unwrap_err();
        assert!(too_large.contains("too large"), "{too_large}");
        assert!(parse_size("18446744073709551616")
            .unwrap_err()
            .contains("too large"));
        assert!(parse_size("0.1").unwrap_err().contains("at least 1 byte"));
    }

    #[test]
    fn meminfo_prefers_available_then_total() {
        let t = "MemTotal:       16000000 kB\nMemFree:  100 kB\nMemAvailable:    8000000 kB\n";
        assert_eq!(
            meminfo_available(t),
            Some((8_000_000 * 1024, "MemAvailable"))
        );
        let t = "MemTotal:       2000 kB\n";
        assert_eq!(meminfo_available(t), Some((2000 * 1024, "MemTotal")));
        assert_eq!(meminfo_available("garbage"), None);
        let b = default_budget();
        assert!(b.bytes > 0, "{b:?}");
    }

    #[test]
    fn budget_refusal_names_need_and_budget() {
        let est = estimate(300, 3000, 48, 64);
        let small = Budget {
            bytes: 1 << 20,
            source: "--max-memory".into(),
        };
        let e = check_budget(std::path::Path::new("x.safetensors"), &est, &small).unwrap_err();
        assert!(e.starts_with("x.safetensors: "), "{e}");
        assert!(
            e.contains(&human_bytes(est.total)) && e.contains("1.0 MiB"),
            "{e}"
        );
        assert!(e.contains("BA linearisation"), "{e}");
        let big = Budget {
            bytes: est.total,
            source: "--max-memory".into(),
        };
        assert!(check_budget(std::path::Path::new("x"), &est, &big).is_ok());
        assert!(!e.contains("savez"), "{e}");
    }

    #[test]
    fn budget_refusal_of_a_compressed_export_says_an_uncompressed_one_would_do() {
        let est = estimate(300, 3000, 48, 64);
        let compressed = est.with_inflated(2 << 30);
        assert_eq!(compressed.inflated, 2 << 30);
        let p = std::path::Path::new("x.npz");
        // The budget holds the export read in place but not inflated.
        let b = Budget {
            bytes: est.total,
            source: "--max-memory".into(),
        };
        let e = check_budget(p, &compressed, &b).unwrap_err();
        assert!(
            e.contains("2.00 GiB of it are np.savez_compressed entries"),
            "{e}"
        );
        assert!(e.contains("read in place and fits the budget"), "{e}");
        // Neither fits: the hint stays, without the promise.
        let tiny = Budget {
            bytes: 1 << 20,
            source: "--max-memory".into(),
        };
        let e = check_budget(p, &compressed, &tiny).unwrap_err();
        assert!(
            e.contains("np.savez_compressed") && !e.contains("fits the budget"),
            "{e}"
        );
        assert_eq!(e.lines().count(), 1);
    }

    #[test]
    fn human_bytes_units() {
        assert_eq!(human_bytes(512), "512 B");
        assert_eq!(human_bytes(3 * 1024 * 1024), "3.0 MiB");
        assert_eq!(human_bytes(3 * 1024 * 1024 * 1024), "3.00 GiB");
    }
}
