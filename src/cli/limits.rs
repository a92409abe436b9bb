//! The address-space limit (`ulimit -v`, `RLIMIT_AS`) and the thread count.
//!
//! faer's x86 matrix product (`private-gemm-x86`) gives every thread that calls it a
//! thread-local packing buffer of twice the last-level cache size the CPU reports. It is
//! reserved, not touched (so it costs no resident memory), but it counts against an
//! address-space limit, and on a virtual machine that reports the host's cache (480 MiB of L3
//! here) that is ~1 GB per thread. A failed reservation aborts the process, so with such a
//! limit the thread count is chosen up front so that the reservations fit into half of it, and
//! a limit too small even for one thread is refused with a one-line error instead of a crash.
//! Results do not depend on the thread count.

/// What the linear algebra reserves per thread (bytes): twice the largest level-3 cache of
/// `cpu0` in sysfs; `None` when unknown (no sysfs, no level-3 cache).
pub fn gemm_reservation_per_thread() -> Option<u64> {
    let dir = std::fs::read_dir("/sys/devices/system/cpu/cpu0/cache").ok()?;
    let mut l3 = 0u64;
    for entry in dir.flatten() {
        let p = entry.path();
        let read = |name: &str| std::fs::read_to_string(p.join(name)).ok();
        if read("level").as_deref().map(str::trim) != Some("3") {
            continue;
        }
        if let Some(bytes) = read("size").as_deref().and_then(parse_cache_size) {
            l3 = l3.max(bytes);
        }
    }
    (l3 > 0).then_some(2 * l3)
}

/// Parses sysfs cache sizes such as `491520K`, `32M`, `1024`.
pub fn parse_cache_size(s: &str) -> Option<u64> {
    let s = s.trim();
    let (num, mult) = match s.as_bytes().last()? {
        b'K' | b'k' => (&s[..s.len() - 1], 1u64 << 10),
        b'M' | b'm' => (&s[..s.len() - 1], 1 << 20),
        b'G' | b'g' => (&s[..s.len() - 1], 1 << 30),
        _ => (s, 1),
    };
    num.parse::<u64>().ok()?.checked_mul(mult)
}

/// The soft address-space limit in bytes, `None` when unlimited.
pub fn address_space_limit() -> Option<u64> {
    #[cfg(unix)]
    {
        let mut r = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        // SAFETY: `r` is a valid, writable rlimit; RLIMIT_AS is a valid resource.
        let ok = unsafe { libc::getrlimit(libc::RLIMIT_AS, &mut r) } == 0;
        if ok && r.rlim_cur != libc::RLIM_INFINITY {
            #[allow(clippy::unnecessary_cast)] // rlim_t is not u64 on every platform
            return Some(r.rlim_cur as u64);
        }
    }
    None
}

/// The thread count to use under an address-space `limit` when each thread reserves
/// `per_thread` bytes: `wanted` if its reservations — the workers' and the main thread's —
/// fit into half the limit, else the largest count that does; `Err` with the message when
/// not even one worker fits into the whole limit.
pub fn threads_under_limit(wanted: usize, limit: u64, per_thread: u64) -> Result<usize, String> {
    let gb = |b: u64| b as f64 / 1e9;
    let fits = |t: usize| (t as u64 + 1).saturating_mul(per_thread) <= limit / 2;
    if fits(wanted) {
        return Ok(wanted);
    }
    if let Some(t) = (1..wanted).rev().find(|&t| fits(t)) {
        return Ok(t);
    }
    if 2u64.saturating_mul(per_thread) <= limit {
        return Ok(1);
    }
    Err(format!(
        "the address-space limit (ulimit -v) of {:.2} GB is too small: the linear algebra \
         (faer's matrix product) reserves {:.2} GB of address space per thread (twice the \
         L3 cache size the CPU reports; reserved, not used), {:.2} GB for one worker and the \
         main thread before any data; raise the limit well above that",
        gb(limit),
        gb(per_thread),
        gb(2 * per_thread)
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cache_sizes_parse() {
        assert_eq!(parse_cache_size("491520K\n"), Some(491_520 << 10));
        assert_eq!(parse_cache_size("32M"), Some(32 << 20));
        assert_eq!(parse_cache_size("1024"), Some(1024));
        assert_eq!(parse_cache_size("x"), None);
        assert_eq!(parse_cache_size(""), None);
    }

    #[test]
    fn threads_are_lowered_to_fit_half_the_limit() {
        let gib = 1u64 << 30;
        // 1 GiB per thread, 16 GiB limit: (t + 1) ≤ 8 → 7 workers.
        assert_eq!(threads_under_limit(32, 16 * gib, gib), Ok(7));
        assert_eq!(threads_under_limit(4, 16 * gib, gib), Ok(4));
        // 3 GiB: half is 1.5 GiB, no worker fits there, but two reservations fit the whole.
        assert_eq!(threads_under_limit(2, 3 * gib, gib), Ok(1));
        let e = threads_under_limit(2, gib, gib).unwrap_err();
        assert!(e.contains("ulimit -v") && e.contains("1.07 GB"), "{e}");
        // Brute force: the result always fits, and one more would not (or it is `wanted`).
        for wanted in 1..20 {
            for limit in 1..40u64 {
                let (limit, per) = (limit * gib / 2, gib);
                if let Ok(t) = threads_under_limit(wanted, limit, per) {
                    assert!(t >= 1 && t <= wanted);
                    assert!((t as u64 + 1) * per <= limit / 2 || t == 1);
                    assert!(t == wanted || (t as u64 + 2) * per > limit / 2);
                }
            }
        }
    }
}
