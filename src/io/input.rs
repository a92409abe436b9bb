//! Reading a whole input file safely: only a regular file is read, and never more than the
//! length its metadata gives.
//!
//! `std::fs::read` of `/dev/zero` or `/dev/urandom` never ends (it grows its buffer until
//! memory runs out), a FIFO blocks until some writer comes, and a file that grows while it is
//! read is read past the size it had. The readers of whole files (PLY, OBJ, TUM trajectories)
//! go through [`read_regular_file`] instead.

use std::io::Read;
use std::path::Path;

/// What a path that is not a regular file is, for messages: `"a folder"`, `"a FIFO"`, …
pub fn file_kind(meta: &std::fs::Metadata) -> &'static str {
    let t = meta.file_type();
    if t.is_file() {
        return "a regular file";
    }
    if t.is_dir() {
        return "a folder";
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if t.is_fifo() {
            return "a FIFO";
        }
        if t.is_char_device() {
            return "a character device";
        }
        if t.is_block_device() {
            return "a block device";
        }
        if t.is_socket() {
            return "a socket";
        }
    }
    "not a file"
}

/// The error for a path that exists but is not a regular file: `is a folder, expected a file`
/// ([`std::io::ErrorKind::IsADirectory`]) or `not a regular file (a FIFO)`, `… (a character
/// device)`, … ([`std::io::ErrorKind::InvalidInput`]).
fn not_regular(meta: &std::fs::Metadata) -> std::io::Error {
    if meta.is_dir() {
        return std::io::Error::new(std::io::ErrorKind::IsADirectory, IS_A_FOLDER);
    }
    std::io::Error::new(
        std::io::ErrorKind::InvalidInput,
        format!("not a regular file ({})", file_kind(meta)),
    )
}

/// The words for a folder where a file was expected, shared by every reader.
const IS_A_FOLDER: &str = "is a folder, expected a file";

/// `e` with the crate's words for the commonest faults instead of the bare OS texts
/// ("No such file or directory (os error 2)", "Is a directory (os error 21)", "Not a
/// directory (os error 20)"): `not found`, `is a folder, expected a file` and `not found: a
/// folder in its path is a file`. The error kind is kept; other errors, and errors that
/// carry their own message, pass unchanged.
/// Every reader of an input file says it this way, so a missing or misplaced input reads
/// the same whichever reader meets it.
pub fn plain_io_error(e: std::io::Error) -> std::io::Error {
    use std::io::ErrorKind;
    if e.raw_os_error().is_none() {
        return e;
    }
    match e.kind() {
        ErrorKind::NotFound => std::io::Error::new(ErrorKind::NotFound, "not found"),
        ErrorKind::IsADirectory => std::io::Error::new(ErrorKind::IsADirectory, IS_A_FOLDER),
        ErrorKind::NotADirectory => std::io::Error::new(
            ErrorKind::NotADirectory,
            "not found: a folder in its path is a file",
        ),
        _ => e,
    }
}

/// The length of the regular file at `path` (symbolic links followed), without opening it:
/// a FIFO, a device, a socket (`not a regular file (…)`) or a folder (`is a folder, expected a
/// file`) is refused, so checking never blocks.
///
/// Errors are in the words of [`plain_io_error`].
pub fn regular_file_len(path: &Path) -> std::io::Result<u64> {
    let meta = std::fs::metadata(path).map_err(plain_io_error)?;
    if !meta.is_file() {
        return Err(not_regular(&meta));
    }
    Ok(meta.len())
}

/// Opens the regular file at `path` for reading, with its length. Refuses what is not a
/// regular file (see [`regular_file_len`]) before opening it, opens without blocking (a FIFO
/// swapped in meanwhile is refused, not waited for) and checks the opened file again; the
/// length is the opened file's. Errors are in the words of [`plain_io_error`].
pub fn open_regular_file(path: &Path) -> std::io::Result<(std::fs::File, u64)> {
    open_regular_file_raw(path).map_err(plain_io_error)
}

fn open_regular_file_raw(path: &Path) -> std::io::Result<(std::fs::File, u64)> {
    regular_file_len(path)?;
    let mut opts = std::fs::OpenOptions::new();
    opts.read(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        // Without it, opening a FIFO waits for a writer; a regular file ignores the flag.
        opts.custom_flags(libc::O_NONBLOCK);
    }
    let file = opts.open(path)?;
    let meta = file.metadata()?;
    if !meta.is_file() {
        return Err(not_regular(&meta));
    }
    Ok((file, meta.len()))
}

/// Reads the regular file at `path` whole ([`open_regular_file`]), at most the length the
/// opened file's metadata gives: what a file gains while it is read is left out, and the
/// buffer is allocated once. Errors are in the words of [`plain_io_error`].
pub fn read_regular_file(path: &Path) -> std::io::Result<Vec<u8>> {
    read_regular_file_raw(path).map_err(plain_io_error)
}

fn read_regular_file_raw(path: &Path) -> std::io::Result<Vec<u8>> {
    let (file, len) = open_regular_file_raw(path)?;
    let cap = usize::try_from(len).map_err(|_| {
        std::io::Error::new(
            std::io::ErrorKind::OutOfMemory,
            format!("{len} bytes do not fit in memory"),
        )
    })?;
    let mut bytes = Vec::new();
    bytes.try_reserve_exact(cap).map_err(|_| {
        std::io::Error::new(
            std::io::ErrorKind::OutOfMemory,
            format!("cannot allocate {len} bytes to read the file"),
        )
    })?;
    file.take(len).read_to_end(&mut bytes)?;
    Ok(bytes)
}

/// [`read_regular_file`] for a text file: the bytes must be UTF-8 (an error of kind
/// [`std::io::ErrorKind::InvalidData`] names the line of the first byte that is not).
pub fn read_regular_text(path: &Path) -> std::io::Result<String> {
    String::from_utf8(read_regular_file(path)?).map_err(|e| {
        let at = e.utf8_error().valid_up_to();
        let line = 1 + e.as_bytes()[..at].iter().filter(|&&b| b == b'\n').count();
        std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("line {line}: not valid UTF-8 text"),
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn regular_files_are_read_and_others_refused_without_blocking() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.txt");
        std::fs::write(&p, b"hello").unwrap();
        assert_eq!(read_regular_file(&p).unwrap(), b"hello");
        assert_eq!(read_regular_text(&p).unwrap(), "hello");
        assert_eq!(regular_file_len(&p).unwrap(), 5);
        let bad = dir.path().join("latin1.txt");
        std::fs::write(&bad, b"a\nb\ncaf\xe9\n").unwrap();
        let e = read_regular_text(&bad).unwrap_err();
        assert_eq!(e.kind(), std::io::ErrorKind::InvalidData);
        assert_eq!(e.to_string(), "line 3: not valid UTF-8 text");
        let e = read_regular_file(dir.path()).unwrap_err();
        assert_eq!(e.kind(), std::io::ErrorKind::IsADirectory);
        assert_eq!(e.to_string(), "is a folder, expected a file");
        // A symbolic link to a regular file is read through.
        #[cfg(unix)]
        {
            let l = dir.path().join("link");
            std::os::unix::fs::symlink(&p, &l).unwrap();
            assert_eq!(read_regular_file(&l).unwrap(), b"hello");
        }
        let missing = dir.path().join("missing");
        let e = read_regular_file(&missing).unwrap_err();
        assert_eq!(e.kind(), std::io::ErrorKind::NotFound);
        assert_eq!(e.to_string(), "not found");
        // A file where a folder of the path should be: ENOTDIR, in words.
        let e = regular_file_len(&p.join("x")).unwrap_err();
        assert_eq!(e.to_string(), "not found: a folder in its path is a file");
    }

    #[cfg(unix)]
    #[test]
    fn devices_and_fifos_are_refused() {
        // /dev/zero would be read until memory runs out; a FIFO without a writer would block.
        let e = read_regular_file(Path::new("/dev/zero")).unwrap_err();
        assert_eq!(e.to_string(), "not a regular file (a character device)");
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("fifo");
        let c = std::ffi::CString::new(fifo.as_os_str().as_encoded_bytes()).unwrap();
        // SAFETY: `c` is a valid NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let e = read_regular_file(&fifo).unwrap_err();
        assert_eq!(e.to_string(), "not a regular file (a FIFO)");
        assert!(regular_file_len(&fifo).is_err());
    }
}
