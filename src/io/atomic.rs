//! Atomic file output: every file is written under a temporary name in the destination
//! folder, flushed and synced, then renamed over the final name. A reader therefore sees
//! either the previous complete file or the new complete file, never a half-written one,
//! even if the process is killed mid-write.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// The temporary name used for `path` while it is being written: `.<name>.tmp-<pid>` in the
/// same folder (same file system, so the final rename is atomic).
pub fn temp_path_for(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = format!(".{name}.tmp-{}", std::process::id());
    match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => dir.join(tmp),
        _ => PathBuf::from(tmp),
    }
}

/// Writes `path` atomically: `write` fills a buffered writer on a temporary file, which is
/// then synced and renamed to `path`. On any error the temporary file is removed and the
/// previous content of `path` (if any) is left untouched.
pub fn write_atomic<F>(path: &Path, write: F) -> Result<()>
where
    F: FnOnce(&mut BufWriter<File>) -> Result<()>,
{
    let tmp = temp_path_for(path);
    let result = (|| {
        let file = File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
        let mut w = BufWriter::with_capacity(1 << 20, file);
        write(&mut w)?;
        w.flush().map_err(|e| Error::io(&tmp, e))?;
        let file = w
            .into_inner()
            .map_err(|e| Error::io(&tmp, e.into_error()))?;
        file.sync_all().map_err(|e| Error::io(&tmp, e))?;
        std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    } else {
        remove_stale_temps(path);
    }
    result
}

/// Removes, once per folder and process, the temporary files `.<name>.tmp-<pid>` of the
/// folder of `path` left by processes that no longer run (a run killed mid-write leaves
/// its temporary file behind). Liveness is read from `/proc/<pid>`; where `/proc` is absent
/// nothing is removed. Best effort: errors are ignored. Sweeping each folder once keeps a
/// writer of many files in one folder (synth's images) linear.
pub fn remove_stale_temps(path: &Path) {
    use std::collections::HashSet;
    use std::sync::Mutex;
    static SWEPT: Mutex<Option<HashSet<PathBuf>>> = Mutex::new(None);
    if !Path::new("/proc/self").exists() {
        return;
    }
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    {
        let Ok(mut swept) = SWEPT.lock() else {
            return;
        };
        if !swept.get_or_insert_with(HashSet::new).insert(dir.clone()) {
            return;
        }
    }
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return;
    };
    for e in entries.flatten() {
        let file = e.file_name();
        let Some(pid) = file
            .to_str()
            .filter(|f| f.starts_with('.'))
            .and_then(|f| f.rsplit_once(".tmp-"))
            .and_then(|(_, p)| p.parse::<u32>().ok())
        else {
            continue;
        };
        if pid != std::process::id() && !Path::new("/proc").join(pid.to_string()).exists() {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

/// Writes a byte slice atomically.
pub fn write_bytes_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic(path, |w| w.write_all(bytes).map_err(|e| Error::io(path, e)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failed_write_keeps_previous_file_and_leaves_no_temp() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("out.txt");
        write_bytes_atomic(&p, b"first").unwrap();
        let r = write_atomic(&p, |w| {
            w.write_all(b"partial").unwrap();
            Err(Error::Invalid("boom".into()))
        });
        assert!(r.is_err());
        assert_eq!(std::fs::read(&p).unwrap(), b"first");
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 1, "{names:?}");
    }

    #[cfg(unix)]
    #[test]
    fn stale_temps_of_dead_processes_are_removed_live_ones_kept() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("out.bin");
        // pid 0 is never a process of /proc; our parent is alive.
        let dead = dir.path().join(".out.bin.tmp-0");
        let parent = std::os::unix::process::parent_id();
        let alive = dir.path().join(format!(".out.bin.tmp-{parent}"));
        let unrelated = dir.path().join(".hidden-0");
        let other_dead = dir.path().join(".other.bin.tmp-0");
        for f in [&dead, &alive, &unrelated, &other_dead] {
            std::fs::write(f, b"partial").unwrap();
        }
        write_bytes_atomic(&p, b"complete").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"complete");
        assert!(!dead.exists(), "stale temp of a dead process kept");
        assert!(alive.exists(), "temp of a live process removed");
        assert!(unrelated.exists(), "a file that is no temporary removed");
        assert!(!other_dead.exists(), "the folder's other stale temp kept");
    }
}
