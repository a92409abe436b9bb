//! NumPy `.npz` container: a zip archive of `<name>.npy` files, as `np.savez` (STORED
//! entries) and `np.savez_compressed` (DEFLATE entries) write it.
//!
//! # `.npy` entries
//! Each entry starts with the `.npy` preamble: magic `\x93NUMPY`, version byte pair (1.0, 2.0
//! or 3.0), header length (u16 LE for v1, u32 LE for v2/v3), then a Python dict literal such as
//! `{'descr': '<f4', 'fortran_order': False, 'shape': (3, 2), }` (latin-1 for v1/v2, UTF-8 for
//! v3), padded with spaces and ended by `\n`. The raw array data follows, C order.
//!
//! Accepted `descr`: floats `f2 f4 f8`, signed `i1 i2 i4 i8`, unsigned `u1 u2 u4 u8`, bool
//! `b1`, with byte order `<` (little), `>` (big, converted when decoding), `|` (not
//! applicable) or `=` (native, taken as little-endian). `fortran_order: True`, object arrays,
//! structured dtypes and other kinds are rejected with a message naming the entry.
//!
//! # Lazy reading
//! The file is memory-mapped. STORED entries are used in place: the zip local header gives
//! the data start, so [`TensorView::row`] decodes one slice of the first axis (one keyframe
//! of `upmask`) without reading the rest. DEFLATE entries (`np.savez_compressed`) cannot be
//! sliced: only their `.npy` preamble is inflated at open time; the whole entry is inflated on
//! the first [`TensorSource::view`] of that tensor and then kept (cached) for the life of the
//! [`NpzFile`]: in memory when its data is smaller than [`SPILL_MIN_BYTES`], otherwise
//! streamed into an unlinked temporary file — beside the archive, or in the system's temp
//! folder, which may be memory-backed, when writing there fails — and memory-mapped, so that a large compressed
//! `upmask` costs disk, not memory, and its rows are released after use like a STORED
//! entry's ([`TensorSource::release`]). The declared uncompressed size is checked against the
//! maximum DEFLATE ratio before anything is allocated.
//!
//! # CRC-32
//! Every entry's CRC-32 (which zip computes over the whole entry, `.npy` preamble included)
//! is verified before its data is used, as `numpy.load` does: DEFLATE entries by the zip
//! reader as they are inflated; STORED entries of at most [`CRC_AT_OPEN_MAX_BYTES`] (and the
//! metadata) when the archive is opened, after their preamble has been parsed; larger STORED
//! entries on the first [`TensorSource::view`] of their tensor, in one streaming pass that
//! releases the mapped pages it touched, so that a 1 GB `upmask` is read once more (about
//! 0.2 s of CPU on synth `euroc`, docs/performance.md) but does not stay resident. A
//! mismatch is an error naming the file and the tensor, every time the tensor is asked for.
//!
//! Entries whose name does not end in `.npy` and directories are ignored.
//!
//! # Metadata convention
//! The string → string metadata (safetensors' `__metadata__`) is stored as an entry
//! `__metadata__.npy` holding a 0-d NumPy unicode array (`'<U…'`, UTF-32LE) whose value is a
//! JSON object of strings, i.e. what
//! `np.savez(f, __metadata__=json.dumps({"format": "pvfusion-frontend", "version": "1"}), poses=…)`
//! writes. A 0-d byte string (`'|S…'`, from `json.dumps(…).encode()`) is accepted too when
//! it is UTF-8. It does not appear among the tensor names.
//!
//! # Writer
//! [`write_npz`] writes STORED entries (metadata first, then the tensors in the order given)
//! with v1.0 `.npy` headers byte-identical to NumPy's (keys sorted, 21-digit growth room after
//! the first dimension, padded with spaces so that the preamble is a multiple of 64 bytes and
//! ends with `\n`), streaming each tensor from a callback. Zip timestamps are fixed at
//! 1980-01-01, so the output is deterministic. The file is written atomically.

use std::collections::BTreeMap;
use std::io::{Cursor, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use memmap2::Mmap;

use crate::io::safetensors::{
    checked_nbytes, file_len, map_file, release_map_range, row_range, write_atomic_typed,
    ByteOrder, ContainerError, Dtype, TensorSink, TensorSource, TensorSpec, TensorView,
};

/// `.npy` magic string.
pub const NPY_MAGIC: &[u8; 6] = b"\x93NUMPY";
/// Name (without `.npy`) of the metadata entry.
pub const METADATA_ENTRY: &str = "__metadata__";
/// Largest `.npy` header accepted.
const MAX_NPY_HEADER: u64 = 1 << 20;
/// Upper bound of the DEFLATE compression ratio (the format's theoretical maximum is about
/// 1032:1), used to refuse a declared size that no real stream could inflate to.
const MAX_DEFLATE_RATIO: u64 = 1100;

/// STORED entries up to this size (preamble and data) have their CRC-32 checked when the
/// archive is opened; larger ones on the first read of their tensor, in one streaming pass
/// that releases the mapped pages it touched (16 MiB: `upmask`, and `target`/`weight` of long
/// sequences, are checked lazily).
pub const CRC_AT_OPEN_MAX_BYTES: u64 = 16 << 20;

/// Bytes hashed between two page releases in the lazy CRC-32 pass.
const CRC_CHUNK: usize = 8 << 20;

/// DEFLATE entries with at least this many data bytes are inflated into a memory-mapped
/// temporary file instead of memory (64 MiB: a few hundred keyframes of `upmask` and more).
pub const SPILL_MIN_BYTES: u64 = 64 << 20;

/// An inflated DEFLATE entry: in memory, or in an unlinked temporary file, mapped.
#[derive(Debug)]
enum Inflated {
    Heap(Vec<u8>),
    Spilled(Mmap),
}

impl Inflated {
    fn bytes(&self) -> &[u8] {
        match self {
            Inflated::Heap(v) => v,
            Inflated::Spilled(m) => m,
        }
    }
}

/// Element type of an `.npy` entry.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum NpyType {
    Numeric(Dtype),
    /// Unicode string of this many UTF-32 code units.
    Unicode(usize),
    /// Byte string of this many bytes (`|S…`, what NumPy makes of a Python `bytes`).
    Bytes(usize),
}

impl NpyType {
    fn item_size(self) -> Option<usize> {
        match self {
            NpyType::Numeric(d) => Some(d.size()),
            NpyType::Unicode(n) => n.checked_mul(4),
            NpyType::Bytes(n) => Some(n),
        }
    }
}

/// A parsed `.npy` preamble.
#[derive(Clone, Debug, PartialEq, Eq)]
struct NpyHeader {
    ty: NpyType,
    order: ByteOrder,
    shape: Vec<usize>,
    /// Bytes of magic + version + length + header.
    preamble_len: u64,
}

/// A parsed Python literal of the header dict.
#[derive(Clone, Debug, PartialEq)]
enum Py {
    Str(String),
    Bool(bool),
    Int(u64),
    None,
    Seq(Vec<Py>),
    Dict(Vec<(Py, Py)>),
}

struct PyParser<'a> {
    s: &'a [u8],
    i: usize,
}

impl PyParser<'_> {
    fn ws(&mut self) {
        while self.s.get(self.i).is_some_and(|c| c.is_ascii_whitespace()) {
            self.i += 1;
        }
    }
    fn peek(&mut self) -> Option<u8> {
        self.ws();
        self.s.get(self.i).copied()
    }
    fn eat(&mut self, c: u8) -> bool {
        if self.peek() == Some(c) {
            self.i += 1;
            true
        } else {
            false
        }
    }
    fn value(&mut self, depth: usize) -> Result<Py, String> {
        if depth > 16 {
            return Err("header literal nested too deeply".into());
        }
        match self.peek() {
            Some(b'{') => {
                self.i += 1;
                let mut items = Vec::new();
                loop {
                    if self.eat(b'}') {
                        return Ok(Py::Dict(items));
                    }
                    let k = self.value(depth + 1)?;
                    if !self.eat(b':') {
                        return Err(format!("expected ':' at byte {}", self.i));
                    }
                    let v = self.value(depth + 1)?;
                    items.push((k, v));
                    if !self.eat(b',') && self.peek() != Some(b'}') {
                        return Err(format!("expected ',' or '}}' at byte {}", self.i));
                    }
                }
            }
            Some(open @ (b'(' | b'[')) => {
                let close = if open == b'(' { b')' } else { b']' };
                self.i += 1;
                let mut items = Vec::new();
                loop {
                    if self.eat(close) {
                        return Ok(Py::Seq(items));
                    }
                    items.push(self.value(depth + 1)?);
                    if !self.eat(b',') && self.peek() != Some(close) {
                        return Err(format!("expected ',' at byte {}", self.i));
                    }
                }
            }
            Some(q @ (b'\'' | b'"')) => {
                self.i += 1;
                let mut out = String::new();
                loop {
                    let c = *self
                        .s
                        .get(self.i)
                        .ok_or_else(|| "unterminated string".to_string())?;
                    self.i += 1;
                    if c == q {
                        return Ok(Py::Str(out));
                    }
                    if c == b'\\' {
                        let e = *self
                            .s
                            .get(self.i)
                            .ok_or_else(|| "unterminated string".to_string())?;
                        self.i += 1;
                        out.push(e as char);
                    } else {
                        out.push(c as char);
                    }
                }
            }
            Some(c) if c.is_ascii_digit() => {
                let start = self.i;
                while self.s.get(self.i).is_some_and(|c| c.is_ascii_digit()) {
                    self.i += 1;
                }
                let digits = std::str::from_utf8(&self.s[start..self.i]).unwrap_or("");
                let v = digits
                    .parse::<u64>()
                    .map_err(|_| format!("integer '{digits}' out of range"))?;
                if self.s.get(self.i) == Some(&b'L') {
                    self.i += 1; // Python 2 long suffix
                }
                Ok(Py::Int(v))
            }
            Some(_) => {
                for (word, v) in [
                    ("True", Py::Bool(true)),
                    ("False", Py::Bool(false)),
                    ("None", Py::None),
                ] {
                    if self.s[self.i..].starts_with(word.as_bytes()) {
                        self.i += word.len();
                        return Ok(v);
                    }
                }
                Err(format!("unexpected character at byte {}", self.i))
            }
            None => Err("unexpected end of header".into()),
        }
    }
}

/// Parses a `descr` string such as `<f4`.
fn parse_descr(d: &str) -> Result<(NpyType, ByteOrder), String> {
    let b = d.as_bytes();
    let (order, rest) = match b.first() {
        Some(b'<') | Some(b'|') | Some(b'=') => (ByteOrder::Little, &d[1..]),
        Some(b'>') => (ByteOrder::Big, &d[1..]),
        _ => (ByteOrder::Little, d),
    };
    let mut chars = rest.chars();
    let kind = chars.next().ok_or_else(|| format!("empty dtype '{d}'"))?;
    let size: usize = chars
        .as_str()
        .parse()
        .map_err(|_| format!("unsupported dtype '{d}'"))?;
    let dt = match (kind, size) {
        ('f', 2) => Dtype::F16,
        ('f', 4) => Dtype::F32,
        ('f', 8) => Dtype::F64,
        ('i', 1) => Dtype::I8,
        ('i', 2) => Dtype::I16,
        ('i', 4) => Dtype::I32,
        ('i', 8) => Dtype::I64,
        ('u', 1) => Dtype::U8,
        ('u', 2) => Dtype::U16,
        ('u', 4) => Dtype::U32,
        ('u', 8) => Dtype::U64,
        ('b', 1) => Dtype::Bool,
        ('U', n) => return Ok((NpyType::Unicode(n), order)),
        ('S', n) => return Ok((NpyType::Bytes(n), order)),
        _ => return Err(format!("unsupported dtype '{d}'")),
    };
    Ok((NpyType::Numeric(dt), order))
}

/// Reads and parses a `.npy` preamble from `r`; `entry_len` bounds the header length.
fn read_npy_header(r: &mut impl Read, entry_len: u64) -> Result<NpyHeader, String> {
    let mut fixed = [0u8; 8];
    r.read_exact(&mut fixed)
        .map_err(|_| format!("entry of {entry_len} bytes is too short for a .npy preamble"))?;
    if &fixed[..6] != NPY_MAGIC {
        return Err("not a .npy entry (wrong magic)".into());
    }
    let major = fixed[6];
    let (hlen, fixed_len) = match major {
        1 => {
            let mut l = [0u8; 2];
            r.read_exact(&mut l)
                .map_err(|_| "truncated .npy header length".to_string())?;
            (u64::from(u16::from_le_bytes(l)), 10u64)
        }
        2 | 3 => {
            let mut l = [0u8; 4];
            r.read_exact(&mut l)
                .map_err(|_| "truncated .npy header length".to_string())?;
            (u64::from(u32::from_le_bytes(l)), 12u64)
        }
        v => return Err(format!("unsupported .npy version {v}.{}", fixed[7])),
    };
    if hlen > entry_len.saturating_sub(fixed_len) || hlen > MAX_NPY_HEADER {
        return Err(format!(
            ".npy header claims {hlen} bytes but the entry has {}",
            entry_len.saturating_sub(fixed_len)
        ));
    }
    let mut text = vec![0u8; hlen as usize];
    r.read_exact(&mut text)
        .map_err(|_| "truncated .npy header".to_string())?;
    let text: String = if major == 3 {
        String::from_utf8(text).map_err(|_| ".npy v3 header is not UTF-8".to_string())?
    } else {
        text.iter().map(|&c| c as char).collect() // latin-1
    };
    let mut p = PyParser {
        s: text.as_bytes(),
        i: 0,
    };
    let Py::Dict(items) = p.value(0)? else {
        return Err(".npy header is not a dict".into());
    };
    let get = |key: &str| {
        items
            .iter()
            .find(|(k, _)| *k == Py::Str(key.to_string()))
            .map(|(_, v)| v)
    };
    let (ty, order) = match get("descr") {
        Some(Py::Str(d)) => parse_descr(d)?,
        Some(_) => return Err("structured dtypes are not supported".into()),
        None => return Err(".npy header has no 'descr'".into()),
    };
    match get("fortran_order") {
        Some(Py::Bool(false)) => {}
        Some(Py::Bool(true)) => {
            return Err("fortran_order is True; save with np.ascontiguousarray".into())
        }
        _ => return Err(".npy header has no boolean 'fortran_order'".into()),
    }
    let shape = match get("shape") {
        Some(Py::Seq(dims)) => dims
            .iter()
            .map(|d| match d {
                Py::Int(v) => usize::try_from(*v).ok(),
                _ => None,
            })
            .collect::<Option<Vec<usize>>>()
            .ok_or_else(|| "'shape' has a non-integer entry".to_string())?,
        _ => return Err(".npy header has no tuple 'shape'".into()),
    };
    Ok(NpyHeader {
        ty,
        order,
        shape,
        preamble_len: fixed_len + hlen,
    })
}

#[derive(Debug)]
enum Storage {
    /// Absolute byte range of the array data in the mapped file; `crc` is the check of a
    /// large entry still to be made on first use (`None`: checked when the archive was
    /// opened).
    Mapped {
        begin: usize,
        end: usize,
        crc: Option<LazyCrc>,
    },
    /// DEFLATE entry `index` of the archive, inflated on first use; `compressed` is the
    /// absolute byte range of its compressed stream in the mapped file.
    Deflated {
        index: usize,
        compressed: (usize, usize),
        preamble_len: u64,
        data_len: u64,
        cache: OnceLock<Inflated>,
    },
}

/// The CRC-32 check of a large STORED entry, made on the first read of its tensor.
#[derive(Debug)]
struct LazyCrc {
    /// Absolute byte range of the whole entry (`.npy` preamble and data), which is what the
    /// zip CRC-32 covers.
    entry: (usize, usize),
    /// The CRC-32 that the zip directory records.
    stored: u32,
    /// The CRC-32 of the entry's bytes, once computed.
    computed: OnceLock<u32>,
}

#[derive(Debug)]
struct NpzEntry {
    dtype: Dtype,
    order: ByteOrder,
    shape: Vec<usize>,
    storage: Storage,
}

/// A memory-mapped `.npz` archive (see the module docs).
pub struct NpzFile {
    path: PathBuf,
    map: Mmap,
    /// DEFLATE entries with at least this many data bytes are spilled to a temporary file.
    spill_min: u64,
    /// The folders to spill into, in order (`None`: beside the archive, then the system's
    /// temp folder). Set by tests.
    spill_dirs: Option<Vec<PathBuf>>,
    metadata: BTreeMap<String, String>,
    entries: BTreeMap<String, NpzEntry>,
}

impl std::fmt::Debug for NpzFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NpzFile")
            .field("path", &self.path)
            .field("metadata", &self.metadata)
            .field("tensors", &self.entries.keys().collect::<Vec<_>>())
            .finish()
    }
}

fn zip_err(path: &Path, e: impl std::fmt::Display) -> ContainerError {
    ContainerError::WrongFormat {
        path: path.to_path_buf(),
        expected: "zip (.npz)",
        message: e.to_string(),
    }
}

/// A failure to read the zip directory. The zip reader reports a directory cut short (the
/// file ends inside it, or its records point past the end) as a bare "i/o error"; say what it
/// means.
fn zip_dir_err(path: &Path, e: zip::result::ZipError) -> ContainerError {
    match e {
        zip::result::ZipError::Io(io) => zip_err(
            path,
            format!("the central directory is truncated or damaged ({io})"),
        ),
        other => zip_err(path, other),
    }
}

/// Whether `map` starts like a safetensors file: an 8-byte length that fits in the file,
/// then a JSON object.
fn looks_like_safetensors(map: &[u8]) -> bool {
    let Some(n) = map.get(..8) else {
        return false;
    };
    let n = u64::from_le_bytes([n[0], n[1], n[2], n[3], n[4], n[5], n[6], n[7]]);
    map.get(8) == Some(&b'{') && n <= map.len() as u64 - 8
}

/// CRC-32 of `map[begin..end]` in one pass of [`CRC_CHUNK`]-byte chunks; with `release`,
/// each chunk's pages are released from the resident set once hashed
/// ([`release_map_range`]), so checking a 1 GB entry does not leave it resident.
fn crc32_of(map: &Mmap, begin: usize, end: usize, release: bool) -> u32 {
    let mut h = crc32fast::Hasher::new();
    let mut at = begin;
    while at < end {
        let stop = end.min(at.saturating_add(CRC_CHUNK));
        h.update(&map[at..stop]);
        if release {
            release_map_range(map, at, stop);
        }
        at = stop;
    }
    h.finalize()
}

/// The message of an entry whose bytes do not have the CRC-32 the zip directory records.
fn crc_mismatch(stored: u32, computed: u32) -> String {
    format!(
        "CRC-32 mismatch (stored {stored:08x}, computed {computed:08x}): the archive is damaged"
    )
}

impl NpzFile {
    /// Opens and maps `path`, reading the zip directory and every `.npy` preamble; DEFLATE
    /// entries of [`SPILL_MIN_BYTES`] or more are later inflated into a temporary file.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, ContainerError> {
        Self::open_with_spill(path, SPILL_MIN_BYTES)
    }

    /// [`NpzFile::open`] with another spill threshold: DEFLATE entries with at least
    /// `spill_min_bytes` of data are inflated into a temporary file (0: every one; `u64::MAX`:
    /// none).
    pub fn open_with_spill(
        path: impl AsRef<Path>,
        spill_min_bytes: u64,
    ) -> Result<Self, ContainerError> {
        Self::open_inner(path.as_ref(), spill_min_bytes, CRC_AT_OPEN_MAX_BYTES)
    }

    /// [`NpzFile::open_with_spill`] with another limit of the CRC-32 checks made at open time
    /// (STORED entries of at most `crc_at_open_max` bytes; larger ones on first use).
    fn open_inner(
        path: &Path,
        spill_min_bytes: u64,
        crc_at_open_max: u64,
    ) -> Result<Self, ContainerError> {
        let path = path.to_path_buf();
        let len = file_len(&path)?;
        if len < 22 {
            return Err(ContainerError::TooShort {
                path,
                len,
                what: "zip archive",
            });
        }
        let map = map_file(&path)?;
        if !(map.starts_with(b"PK\x03\x04") || map.starts_with(b"PK\x05\x06")) {
            let message = if looks_like_safetensors(&map) {
                "wrong magic (expected 'PK'): the file is a safetensors container; name it .safetensors to read it as one"
            } else {
                "wrong magic (expected 'PK')"
            };
            return Err(ContainerError::WrongFormat {
                path,
                expected: "zip (.npz)",
                message: message.into(),
            });
        }
        let mut archive =
            zip::ZipArchive::new(Cursor::new(&map[..])).map_err(|e| zip_dir_err(&path, e))?;
        let mut entries = BTreeMap::new();
        let mut metadata = BTreeMap::new();
        for index in 0..archive.len() {
            let raw = archive
                .by_index_raw(index)
                .map_err(|e| zip_dir_err(&path, e))?;
            let full = raw.name().to_string();
            if raw.is_dir() {
                continue;
            }
            let Some(name) = full.strip_suffix(".npy").map(str::to_string) else {
                continue;
            };
            let bad = |message: String| ContainerError::BadTensor {
                path: path.clone(),
                tensor: name.clone(),
                message,
            };
            if raw.encrypted() {
                return Err(bad("encrypted zip entries are not supported".into()));
            }
            let method = raw.compression();
            let size = raw.size();
            let csize = raw.compressed_size();
            let data_start = raw.data_start();
            let stored_crc = raw.crc32();
            drop(raw);
            let (header, storage) = match method {
                zip::CompressionMethod::Stored => {
                    let begin = data_start;
                    let end = begin
                        .checked_add(csize)
                        .filter(|&e| e <= len)
                        .ok_or_else(|| ContainerError::DataOutOfRange {
                            path: path.clone(),
                            tensor: name.clone(),
                            begin,
                            end: begin.saturating_add(csize),
                            available: len,
                        })?;
                    if csize != size {
                        return Err(bad(format!(
                            "STORED entry with compressed size {csize} != size {size}"
                        )));
                    }
                    let bytes = &map[begin as usize..end as usize];
                    let h = read_npy_header(&mut Cursor::new(bytes), size).map_err(bad)?;
                    // The zip CRC-32 covers the whole entry, preamble included: checked
                    // below, after the preamble and the size (more telling faults).
                    let crc = Some(LazyCrc {
                        entry: (begin as usize, end as usize),
                        stored: stored_crc,
                        computed: OnceLock::new(),
                    });
                    let storage = Storage::Mapped {
                        begin: (begin + h.preamble_len) as usize,
                        end: end as usize,
                        crc,
                    };
                    (h, storage)
                }
                zip::CompressionMethod::Deflated => {
                    if size > csize.saturating_mul(MAX_DEFLATE_RATIO).saturating_add(1024) {
                        return Err(bad(format!(
                            "declared size {size} is impossible for {csize} compressed bytes"
                        )));
                    }
                    let mut f = archive.by_index(index).map_err(|e| zip_err(&path, e))?;
                    let h = read_npy_header(&mut f, size).map_err(bad)?;
                    let storage = Storage::Deflated {
                        index,
                        compressed: (
                            data_start as usize,
                            data_start.saturating_add(csize).min(len) as usize,
                        ),
                        preamble_len: h.preamble_len,
                        data_len: size - h.preamble_len,
                        cache: OnceLock::new(),
                    };
                    (h, storage)
                }
                other => {
                    return Err(ContainerError::Unsupported {
                        path: path.clone(),
                        tensor: name.clone(),
                        message: format!("zip compression method {other}"),
                    })
                }
            };
            let data_len = size - header.preamble_len;
            let item = header
                .ty
                .item_size()
                .ok_or_else(|| bad("dtype size overflows".into()))?;
            let expected = checked_nbytes(&header.shape, item);
            let actual_dtype = match header.ty {
                NpyType::Numeric(d) => Some(d),
                NpyType::Unicode(_) | NpyType::Bytes(_) => None,
            };
            if expected != Some(data_len) {
                return Err(ContainerError::SizeMismatch {
                    path: path.clone(),
                    tensor: name.clone(),
                    shape: header.shape.clone(),
                    dtype: actual_dtype.unwrap_or(Dtype::U8),
                    expected: expected.unwrap_or(u64::MAX),
                    actual: data_len,
                });
            }
            // Small STORED entries (and the metadata, read now) have their CRC-32 checked
            // here; larger ones on the first read of their tensor (`tensor`).
            let mut storage = storage;
            if let Storage::Mapped { crc, .. } = &mut storage {
                if size <= crc_at_open_max || name == METADATA_ENTRY {
                    if let Some(c) = crc.take() {
                        let computed = crc32fast::hash(&map[c.entry.0..c.entry.1]);
                        if computed != c.stored {
                            return Err(bad(crc_mismatch(c.stored, computed)));
                        }
                    }
                }
            }
            if name == METADATA_ENTRY {
                if let NpyType::Numeric(_) = header.ty {
                    return Err(bad("metadata entry is not a NumPy string".into()));
                }
                // A 0-d (or all-ones) shape: checked without a product that could overflow
                // (for `<U0` the size check above passes for any shape).
                if header.shape.iter().any(|&d| d != 1) {
                    return Err(bad(format!(
                        "metadata entry has shape {:?}, expected a 0-d string",
                        header.shape
                    )));
                }
                let bytes = match &storage {
                    Storage::Mapped { begin, end, .. } => map[*begin..*end].to_vec(),
                    Storage::Deflated { .. } => {
                        let mut f = archive.by_index(index).map_err(|e| zip_err(&path, e))?;
                        let mut v = Vec::new();
                        f.read_to_end(&mut v).map_err(|e| bad(e.to_string()))?;
                        v.get(header.preamble_len as usize..)
                            .map(<[u8]>::to_vec)
                            .unwrap_or_default()
                    }
                };
                metadata = match header.ty {
                    NpyType::Bytes(_) => decode_metadata_bytes(&bytes),
                    _ => decode_metadata(&bytes, header.order),
                }
                .map_err(bad)?;
                continue;
            }
            let Some(dtype) = actual_dtype else {
                return Err(ContainerError::Unsupported {
                    path: path.clone(),
                    tensor: name.clone(),
                    message: "string arrays are only allowed for __metadata__".into(),
                });
            };
            entries.insert(
                name,
                NpzEntry {
                    dtype,
                    order: header.order,
                    shape: header.shape,
                    storage,
                },
            );
        }
        drop(archive);
        Ok(NpzFile {
            path,
            map,
            spill_min: spill_min_bytes,
            spill_dirs: None,
            metadata,
            entries,
        })
    }

    /// The file path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The metadata decoded from `__metadata__.npy` (empty if absent).
    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }

    /// Tensor names (entry names without `.npy`, metadata excluded), sorted.
    pub fn names(&self) -> Vec<&str> {
        self.entries.keys().map(String::as_str).collect()
    }

    /// A view of tensor `name`, `Ok(None)` if absent. STORED entries are views into the map;
    /// DEFLATE entries are inflated (and cached) on the first call.
    pub fn tensor(&self, name: &str) -> Result<Option<TensorView<'_>>, ContainerError> {
        let Some(e) = self.entries.get(name) else {
            return Ok(None);
        };
        let bytes: &[u8] = match &e.storage {
            Storage::Mapped { begin, end, crc } => {
                if let Some(c) = crc {
                    // One pass over the whole entry, its pages released as it goes: the
                    // tensor is large, and its rows are read (and released) one at a time.
                    let computed = *c
                        .computed
                        .get_or_init(|| crc32_of(&self.map, c.entry.0, c.entry.1, true));
                    if computed != c.stored {
                        return Err(ContainerError::BadTensor {
                            path: self.path.clone(),
                            tensor: name.to_string(),
                            message: crc_mismatch(c.stored, computed),
                        });
                    }
                }
                &self.map[*begin..*end]
            }
            Storage::Deflated {
                index,
                compressed,
                preamble_len,
                data_len,
                cache,
            } => {
                if cache.get().is_none() {
                    let v = self.inflate(name, *index, *preamble_len, *data_len)?;
                    let _ = cache.set(v);
                    // The compressed stream is not read again: drop its pages from the
                    // resident set (they were all touched by the inflation).
                    release_map_range(&self.map, compressed.0, compressed.1);
                }
                cache.get().map(Inflated::bytes).unwrap_or(&[])
            }
        };
        Ok(Some(TensorView::new(
            e.dtype,
            e.shape.clone(),
            bytes,
            e.order,
        )))
    }

    fn inflate(
        &self,
        name: &str,
        index: usize,
        preamble_len: u64,
        data_len: u64,
    ) -> Result<Inflated, ContainerError> {
        let bad = |message: String| ContainerError::BadTensor {
            path: self.path.clone(),
            tensor: name.to_string(),
            message,
        };
        // Inflates the entry's data through `sink` (the `.npy` preamble skipped), then drains
        // the stream so that the zip reader verifies the CRC-32. `Ok(Err(_))`: `sink` could
        // not write (the caller may try elsewhere); `Err(_)`: the entry itself is bad.
        let run = |sink: &mut dyn FnMut(&mut dyn Read) -> Result<u64, SpillError>| {
            let mut archive = zip::ZipArchive::new(Cursor::new(&self.map[..]))
                .map_err(|e| zip_err(&self.path, e))?;
            let mut f = archive
                .by_index(index)
                .map_err(|e| zip_err(&self.path, e))?;
            std::io::copy(&mut (&mut f).take(preamble_len), &mut std::io::sink())
                .map_err(|e| bad(e.to_string()))?;
            let got = match sink(&mut f) {
                Ok(got) => got,
                Err(SpillError::Read(e)) => return Err(bad(format!("inflating: {e}"))),
                Err(SpillError::Write(e)) => return Ok(Err(e)),
            };
            let mut rest = Vec::new();
            f.read_to_end(&mut rest)
                .map_err(|e| bad(format!("inflating: {e}")))?;
            if got != data_len || !rest.is_empty() {
                return Err(bad(format!(
                    "inflated {} data bytes, expected {data_len}",
                    got + rest.len() as u64
                )));
            }
            Ok(Ok(()))
        };
        if !(data_len > 0 && data_len >= self.spill_min) {
            let cap = usize::try_from(data_len).map_err(|_| bad("entry too large".into()))?;
            let mut v = Vec::with_capacity(cap);
            run(&mut |src| {
                src.take(data_len)
                    .read_to_end(&mut v)
                    .map(|n| n as u64)
                    .map_err(SpillError::Read)
            })?
            .map_err(|e| bad(format!("inflating: {e}")))?;
            return Ok(Inflated::Heap(v));
        }
        // Beside the archive (its disk), else the system's temp folder (which may be
        // memory-backed); the file is unlinked at once. A failure to write (a full disk)
        // moves on to the next folder with a fresh reader; a bad stream is final.
        let dirs = self.spill_dirs.clone().unwrap_or_else(|| {
            let beside = self
                .path
                .parent()
                .filter(|p| !p.as_os_str().is_empty())
                .unwrap_or(Path::new("."))
                .to_path_buf();
            let tmp = std::env::temp_dir();
            if beside == tmp {
                vec![beside]
            } else {
                vec![beside, tmp]
            }
        });
        let mut failures = Vec::new();
        for dir in &dirs {
            let mut map = None;
            let r = run(&mut |src| {
                let (m, got) = spill_into(dir, src, data_len)?;
                map = Some(m);
                Ok(got)
            })?;
            match (r, map) {
                (Ok(()), Some(m)) => return Ok(Inflated::Spilled(m)),
                (Err(e), _) => failures.push(format!("{}: {e}", dir.display())),
                (Ok(()), None) => return Err(bad("the inflated data was not mapped".into())),
            }
        }
        Err(bad(format!(
            "cannot inflate {data_len} bytes into a temporary file ({})",
            failures.join("; ")
        )))
    }
}

/// Why [`spill_into`] failed: reading the entry (corrupt data) or writing the file.
enum SpillError {
    Read(std::io::Error),
    Write(std::io::Error),
}

/// Inflates `len` bytes of `src` into a new unlinked temporary file in `dir` and maps it
/// read-only; returns the map and the number of bytes read.
fn spill_into(dir: &Path, src: &mut dyn Read, len: u64) -> Result<(Mmap, u64), SpillError> {
    let file = tempfile::tempfile_in(dir).map_err(SpillError::Write)?;
    let mut w = std::io::BufWriter::with_capacity(1 << 20, &file);
    let mut buf = vec![0u8; 1 << 16];
    let mut src = src.take(len);
    let mut got = 0u64;
    loop {
        let n = match src.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(SpillError::Read(e)),
        };
        w.write_all(&buf[..n]).map_err(SpillError::Write)?;
        got += n as u64;
    }
    w.flush().map_err(SpillError::Write)?;
    drop(w);
    // SAFETY: a read-only map of an unlinked temporary file that only this process can
    // reach and that is never written again.
    let map = unsafe { Mmap::map(&file) }.map_err(SpillError::Write)?;
    Ok((map, got))
}

impl TensorSource for NpzFile {
    fn path(&self) -> &Path {
        &self.path
    }
    fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }
    fn names(&self) -> Vec<&str> {
        NpzFile::names(self)
    }
    fn info(&self, name: &str) -> Option<(Dtype, &[usize])> {
        self.entries
            .get(name)
            .map(|e| (e.dtype, e.shape.as_slice()))
    }
    fn view(&self, name: &str) -> Result<Option<TensorView<'_>>, ContainerError> {
        self.tensor(name)
    }
    /// STORED entries are released from the archive's map and spilled DEFLATE entries from
    /// their temporary file's; DEFLATE entries inflated into memory are not released
    /// (`false`).
    fn release(&self, name: &str, row: Option<usize>) -> bool {
        let Some(e) = self.entries.get(name) else {
            return false;
        };
        match &e.storage {
            Storage::Mapped { begin, end, .. } => match row_range(*begin, *end, &e.shape, row) {
                Some((b, end)) => release_map_range(&self.map, b, end),
                None => false,
            },
            Storage::Deflated { cache, .. } => match cache.get() {
                Some(Inflated::Spilled(m)) => match row_range(0, m.len(), &e.shape, row) {
                    Some((b, end)) => release_map_range(m, b, end),
                    None => false,
                },
                _ => false,
            },
        }
    }
    /// DEFLATE entries below the spill threshold (inflated into memory).
    fn inflated_on_read(&self, name: &str) -> bool {
        matches!(
            self.entries.get(name).map(|e| &e.storage),
            Some(Storage::Deflated { data_len, .. }) if *data_len == 0 || *data_len < self.spill_min
        )
    }
}

/// Decodes the UTF-32 JSON metadata string.
fn decode_metadata(bytes: &[u8], order: ByteOrder) -> Result<BTreeMap<String, String>, String> {
    let mut s = String::with_capacity(bytes.len() / 4);
    for c in bytes.chunks_exact(4) {
        let a = [c[0], c[1], c[2], c[3]];
        let u = match order {
            ByteOrder::Little => u32::from_le_bytes(a),
            ByteOrder::Big => u32::from_be_bytes(a),
        };
        s.push(char::from_u32(u).ok_or_else(|| format!("invalid code point {u:#x} in metadata"))?);
    }
    metadata_from_json(s.trim_end_matches('\0'))
}

/// Decodes a byte-string (`|S…`) JSON metadata string: NumPy's form of a Python `bytes`
/// (`np.savez(f, __metadata__=json.dumps(m).encode())`), accepted when it is UTF-8.
fn decode_metadata_bytes(bytes: &[u8]) -> Result<BTreeMap<String, String>, String> {
    let end = bytes.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
    let s = std::str::from_utf8(&bytes[..end])
        .map_err(|e| format!("byte-string metadata is not UTF-8: {e}"))?;
    metadata_from_json(s)
}

/// The metadata JSON object of strings.
fn metadata_from_json(s: &str) -> Result<BTreeMap<String, String>, String> {
    let v: serde_json::Value =
        serde_json::from_str(s).map_err(|e| format!("metadata is not JSON: {e}"))?;
    let serde_json::Value::Object(m) = v else {
        return Err("metadata JSON is not an object".into());
    };
    m.into_iter()
        .map(|(k, v)| match v {
            serde_json::Value::String(s) => Ok((k, s)),
            other => Err(format!("metadata value of '{k}' is not a string: {other}")),
        })
        .collect()
}

/// NumPy's `descr` for a dtype (`None` for BF16, which NumPy lacks).
pub fn npy_descr(dtype: Dtype) -> Option<&'static str> {
    Some(match dtype {
        Dtype::Bool => "|b1",
        Dtype::U8 => "|u1",
        Dtype::I8 => "|i1",
        Dtype::U16 => "<u2",
        Dtype::I16 => "<i2",
        Dtype::U32 => "<u4",
        Dtype::I32 => "<i4",
        Dtype::U64 => "<u8",
        Dtype::I64 => "<i8",
        Dtype::F16 => "<f2",
        Dtype::F32 => "<f4",
        Dtype::F64 => "<f8",
        Dtype::BF16 => return None,
    })
}

/// The `.npy` preamble NumPy's `np.save` writes for a C-order array (`format.write_array`):
/// version 1.0 unless the header needs more than 65535 bytes (then 2.0).
pub fn npy_preamble(descr: &str, shape: &[usize]) -> Vec<u8> {
    let shape_repr = match shape {
        [] => "()".to_string(),
        [d] => format!("({d},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut header =
        format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_repr}, }}");
    // Room for the first axis to grow to 21 digits in place (NumPy's GROWTH_AXIS_MAX_DIGITS).
    if let Some(d0) = shape.first() {
        let digits = d0.to_string().len();
        header.push_str(&" ".repeat(21usize.saturating_sub(digits)));
    }
    let hlen = header.len() + 1; // + '\n'
    let pad_v1 = 64 - (6 + 2 + 2 + hlen) % 64;
    let (version, len_bytes, pad) = if hlen + pad_v1 <= usize::from(u16::MAX) {
        (1u8, 2usize, pad_v1)
    } else {
        (2u8, 4usize, 64 - (6 + 2 + 4 + hlen) % 64)
    };
    let total_header = hlen + pad;
    let mut out = Vec::with_capacity(6 + 2 + len_bytes + total_header);
    out.extend_from_slice(NPY_MAGIC);
    out.extend_from_slice(&[version, 0]);
    if version == 1 {
        out.extend_from_slice(&(total_header as u16).to_le_bytes());
    } else {
        out.extend_from_slice(&(total_header as u32).to_le_bytes());
    }
    out.extend_from_slice(header.as_bytes());
    out.extend(std::iter::repeat_n(b' ', pad));
    out.push(b'\n');
    out
}

fn zip_write_err(path: &Path, tensor: &str, e: impl std::fmt::Display) -> ContainerError {
    ContainerError::Write {
        path: path.to_path_buf(),
        tensor: tensor.to_string(),
        message: e.to_string(),
    }
}

/// Writes an `.npz` atomically: `__metadata__.npy` (if `metadata` is not empty, see the module
/// docs), then one STORED `<name>.npy` per spec, in order. `fill(i, sink)` must write exactly
/// the data of `specs[i]` (row-major); it is called once per tensor, in order, so a large
/// tensor can be streamed chunk by chunk.
pub fn write_npz<E, F>(
    path: &Path,
    metadata: &BTreeMap<String, String>,
    specs: &[TensorSpec],
    mut fill: F,
) -> Result<(), E>
where
    E: From<ContainerError>,
    F: FnMut(usize, &mut TensorSink<'_>) -> Result<(), E>,
{
    let mut seen = std::collections::BTreeSet::new();
    for s in specs {
        if s.name == METADATA_ENTRY || !seen.insert(s.name.as_str()) {
            return Err(zip_write_err(path, &s.name, "duplicate or reserved tensor name").into());
        }
        if npy_descr(s.dtype).is_none() {
            return Err(zip_write_err(path, &s.name, format!("NumPy has no {}", s.dtype)).into());
        }
        if s.nbytes().is_none() {
            return Err(zip_write_err(path, &s.name, "byte size overflows").into());
        }
    }
    let options = |nbytes: u64| {
        zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored)
            .last_modified_time(zip::DateTime::default())
            .unix_permissions(0o644)
            .large_file(nbytes >= u64::from(u32::MAX) - 4096)
    };
    write_atomic_typed(path, |w| {
        let mut zw = zip::ZipWriter::new(&mut *w);
        if !metadata.is_empty() {
            let json = serde_json::to_string(metadata)
                .map_err(|e| zip_write_err(path, METADATA_ENTRY, e))?;
            let n = json.chars().count().max(1);
            let mut bytes = npy_preamble(&format!("<U{n}"), &[]);
            for c in json.chars() {
                bytes.extend_from_slice(&(c as u32).to_le_bytes());
            }
            if json.is_empty() {
                bytes.extend_from_slice(&[0; 4]);
            }
            zw.start_file(format!("{METADATA_ENTRY}.npy"), options(bytes.len() as u64))
                .map_err(|e| zip_write_err(path, METADATA_ENTRY, e))?;
            zw.write_all(&bytes)
                .map_err(|e| zip_write_err(path, METADATA_ENTRY, e))?;
        }
        for (i, spec) in specs.iter().enumerate() {
            let descr = npy_descr(spec.dtype).unwrap_or("");
            let pre = npy_preamble(descr, &spec.shape);
            let total = spec
                .nbytes()
                .unwrap_or(u64::MAX)
                .saturating_add(pre.len() as u64);
            zw.start_file(format!("{}.npy", spec.name), options(total))
                .map_err(|e| zip_write_err(path, &spec.name, e))?;
            zw.write_all(&pre)
                .map_err(|e| zip_write_err(path, &spec.name, e))?;
            let mut sink = TensorSink::new(&mut zw, path, spec);
            fill(i, &mut sink)?;
            sink.finish()?;
        }
        let inner = zw
            .finish()
            .map_err(|e| zip_write_err(path, "(zip directory)", e))?;
        inner.flush().map_err(|e| ContainerError::Io {
            path: path.to_path_buf(),
            source: e,
        })?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_simple(path: &Path, meta: &BTreeMap<String, String>) {
        let specs = vec![
            TensorSpec::new("a", Dtype::F32, &[2, 3]),
            TensorSpec::new("i", Dtype::I64, &[3]),
            TensorSpec::new("s", Dtype::F64, &[]),
        ];
        let r: Result<(), ContainerError> = write_npz(path, meta, &specs, |i, s| match i {
            0 => {
                s.write_f32s(&[1.0, 2.0, 3.0])?;
                s.write_f32s(&[4.0, 5.0, 6.5])
            }
            1 => s.write_i64s(&[-1, 0, 7]),
            _ => s.write_f64s(&[0.25]),
        });
        r.unwrap();
    }

    #[test]
    fn preamble_matches_numpy_layout() {
        // Bytes np.save writes for np.zeros((2, 3), '<f4') (NumPy 1.x and 2.x).
        let p = npy_preamble("<f4", &[2, 3]);
        let expect_dict = "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }";
        assert_eq!(p.len() % 64, 0);
        assert_eq!(p.len(), 128);
        assert_eq!(&p[..8], b"\x93NUMPY\x01\x00");
        assert_eq!(u16::from_le_bytes([p[8], p[9]]) as usize, p.len() - 10);
        assert_eq!(&p[10..10 + expect_dict.len()], expect_dict.as_bytes());
        assert_eq!(*p.last().unwrap(), b'\n');
        assert!(p[10 + expect_dict.len()..p.len() - 1]
            .iter()
            .all(|&c| c == b' '));
        // 0-d: no growth padding; 1-d repr has a trailing comma. Expected bytes are what
        // NumPy 2.4's np.save wrote for np.array('hello') and np.zeros(7, '<i8').
        let numpy = |dict: &str| {
            let mut v = b"\x93NUMPY\x01\x00v\x00".to_vec();
            v.extend_from_slice(dict.as_bytes());
            v.resize(127, b' ');
            v.push(b'\n');
            v
        };
        assert_eq!(
            npy_preamble("<U5", &[]),
            numpy("{'descr': '<U5', 'fortran_order': False, 'shape': (), }")
        );
        assert_eq!(
            npy_preamble("<i8", &[7]),
            numpy("{'descr': '<i8', 'fortran_order': False, 'shape': (7,), }")
        );
        assert_eq!(p, numpy(expect_dict));
        let h = read_npy_header(&mut Cursor::new(&p), p.len() as u64 + 24).unwrap();
        assert_eq!(h.shape, vec![2, 3]);
        assert_eq!(h.ty, NpyType::Numeric(Dtype::F32));
        assert_eq!(h.preamble_len, 128);
    }

    #[test]
    fn header_parser_accepts_variants_and_rejects_faults() {
        let mk = |major: u8, dict: &str| {
            let mut v = NPY_MAGIC.to_vec();
            v.extend_from_slice(&[major, 0]);
            if major == 1 {
                v.extend_from_slice(&(dict.len() as u16).to_le_bytes());
            } else {
                v.extend_from_slice(&(dict.len() as u32).to_le_bytes());
            }
            v.extend_from_slice(dict.as_bytes());
            v
        };
        let ok = |major, dict: &str| {
            let b = mk(major, dict);
            read_npy_header(&mut Cursor::new(&b), b.len() as u64)
        };
        let h = ok(
            2,
            "{\"shape\": (4L, 5), \"fortran_order\": False, \"descr\": \">f8\"}\n",
        )
        .unwrap();
        assert_eq!(
            (h.ty, h.order, h.shape),
            (NpyType::Numeric(Dtype::F64), ByteOrder::Big, vec![4, 5])
        );
        let h = ok(3, "{'descr': '|b1', 'fortran_order': False, 'shape': ()}").unwrap();
        assert_eq!(h.ty, NpyType::Numeric(Dtype::Bool));
        let e = ok(1, "{'descr': '<f4', 'fortran_order': True, 'shape': (2,)}").unwrap_err();
        assert!(e.contains("fortran_order"), "{e}");
        assert!(
            ok(1, "{'descr': '|O', 'fortran_order': False, 'shape': (2,)}")
                .unwrap_err()
                .contains("unsupported dtype '|O'")
        );
        assert!(ok(
            1,
            "{'descr': [('a', '<f4')], 'fortran_order': False, 'shape': (2,)}"
        )
        .unwrap_err()
        .contains("structured"));
        assert!(ok(4, "{}").unwrap_err().contains("version 4"));
        assert!(ok(1, "{'descr': '<f4', 'shape': (2,)}").is_err());
        assert!(ok(1, "{'descr': '<f4', 'fortran_order': False, 'shape': (2,").is_err());
        // Header length beyond the entry.
        let mut b = mk(1, "{}");
        b[8] = 0xff;
        assert!(read_npy_header(&mut Cursor::new(&b), b.len() as u64)
            .unwrap_err()
            .contains("claims"));
        assert!(read_npy_header(&mut Cursor::new(b"\x93NUM"), 4).is_err());
        assert!(read_npy_header(&mut Cursor::new(b"PK\x03\x04abcdef"), 10)
            .unwrap_err()
            .contains("magic"));
    }

    #[test]
    fn write_read_round_trip_with_metadata() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.npz");
        let mut meta = BTreeMap::new();
        meta.insert("format".to_string(), "pvfusion-frontend".to_string());
        meta.insert("note".to_string(), "ünïcode ✓".to_string());
        write_simple(&p, &meta);
        let f = NpzFile::open(&p).unwrap();
        assert_eq!(f.metadata(), &meta);
        assert_eq!(f.names(), vec!["a", "i", "s"]);
        let a = f.tensor("a").unwrap().unwrap();
        assert_eq!(a.shape(), &[2, 3]);
        assert_eq!(a.slice_first_axis(1).unwrap(), vec![4.0, 5.0, 6.5]);
        assert_eq!(
            f.tensor("i").unwrap().unwrap().to_i64_vec().unwrap(),
            vec![-1, 0, 7]
        );
        let s = f.tensor("s").unwrap().unwrap();
        assert_eq!((s.shape().len(), s.to_f64_vec()), (0, vec![0.25]));
        assert!(f.tensor("zz").unwrap().is_none());
        // Deterministic bytes.
        let p2 = dir.path().join("y.npz");
        write_simple(&p2, &meta);
        assert_eq!(std::fs::read(&p).unwrap(), std::fs::read(&p2).unwrap());
    }

    #[test]
    fn rejects_bad_archives() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let p = d.join("empty.npz");
        std::fs::write(&p, b"").unwrap();
        let e = NpzFile::open(&p).unwrap_err().to_string();
        assert!(
            e.starts_with(&p.display().to_string()) && e.contains("0 bytes"),
            "{e}"
        );
        let p = d.join("magic.npz");
        std::fs::write(&p, [7u8; 64]).unwrap();
        assert!(NpzFile::open(&p)
            .unwrap_err()
            .to_string()
            .contains("wrong magic"));
        // Truncated archive: the central directory is gone.
        let good = d.join("good.npz");
        write_simple(&good, &BTreeMap::new());
        let bytes = std::fs::read(&good).unwrap();
        let p = d.join("trunc.npz");
        std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
        assert!(matches!(
            NpzFile::open(&p),
            Err(ContainerError::WrongFormat { .. })
        ));
        // Data shorter than the shape says: patch shape (2, 3) -> (2, 4) in place.
        let mut patched = bytes.clone();
        let at = patched.windows(6).position(|w| w == b"(2, 3)").unwrap();
        patched[at + 4] = b'4';
        let p = d.join("short.npz");
        std::fs::write(&p, &patched).unwrap();
        let e = NpzFile::open(&p).unwrap_err();
        assert!(
            matches!(&e, ContainerError::SizeMismatch { tensor, expected: 32, actual: 24, .. } if tensor == "a"),
            "{e}"
        );
    }

    #[test]
    fn metadata_shape_whose_product_overflows_is_refused() {
        // `<U0` has item size 0, so any shape passes the size check; a shape whose product
        // wraps (to 0, or to 1 for 3 × 12297829382473034411) must still be refused.
        for shape in ["(4294967296, 4294967296)", "(3, 12297829382473034411)"] {
            let mut header =
                format!("{{'descr': '<U0', 'fortran_order': False, 'shape': {shape}, }}");
            while (10 + header.len() + 1) % 64 != 0 {
                header.push(' ');
            }
            header.push('\n');
            let mut npy = NPY_MAGIC.to_vec();
            npy.extend_from_slice(&[1, 0]);
            npy.extend_from_slice(&(header.len() as u16).to_le_bytes());
            npy.extend_from_slice(header.as_bytes());
            let dir = tempfile::tempdir().unwrap();
            let p = dir.path().join("m.npz");
            let mut z = zip::ZipWriter::new(std::fs::File::create(&p).unwrap());
            let opts = zip::write::SimpleFileOptions::default()
                .compression_method(zip::CompressionMethod::Stored);
            z.start_file("__metadata__.npy", opts).unwrap();
            z.write_all(&npy).unwrap();
            z.finish().unwrap();
            let e = NpzFile::open(&p).unwrap_err().to_string();
            assert!(e.contains("expected a 0-d string"), "{shape}: {e}");
        }
    }

    #[test]
    fn rejects_bad_metadata() {
        assert!(decode_metadata(&[0xff, 0xff, 0xff, 0xff], ByteOrder::Little).is_err());
        let enc = |s: &str| {
            s.chars()
                .flat_map(|c| (c as u32).to_le_bytes())
                .collect::<Vec<u8>>()
        };
        assert!(decode_metadata(&enc("{\"version\": 1}"), ByteOrder::Little)
            .unwrap_err()
            .contains("'version'"));
        assert!(decode_metadata(&enc("[1]"), ByteOrder::Little).is_err());
        let mut padded = enc("{\"a\": \"b\"}");
        padded.extend_from_slice(&[0; 8]);
        let m = decode_metadata(&padded, ByteOrder::Little).unwrap();
        assert_eq!(m.get("a").map(String::as_str), Some("b"));
    }

    #[test]
    fn preambles_equal_those_numpy_wrote() {
        // fixtures/frontend/tiny.npz was written by np.savez (make_frontend_fixtures.py).
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/frontend/tiny.npz");
        let bytes = std::fs::read(&path).unwrap();
        let mut zip = zip::ZipArchive::new(Cursor::new(&bytes[..])).unwrap();
        let mut checked = 0;
        for i in 0..zip.len() {
            let mut f = zip.by_index(i).unwrap();
            let mut entry = Vec::new();
            f.read_to_end(&mut entry).unwrap();
            let h = read_npy_header(&mut Cursor::new(&entry), entry.len() as u64).unwrap();
            let descr = match h.ty {
                NpyType::Numeric(d) => npy_descr(d).unwrap().to_string(),
                NpyType::Unicode(n) => format!("<U{n}"),
                NpyType::Bytes(n) => format!("|S{n}"),
            };
            let ours = npy_preamble(&descr, &h.shape);
            assert_eq!(ours, entry[..h.preamble_len as usize], "{}", f.name());
            checked += 1;
        }
        assert_eq!(checked, 12);
        // And the reader sees the metadata and the tensors, STORED entries mapped in place.
        let npz = NpzFile::open(&path).unwrap();
        assert_eq!(npz.metadata().get("version").map(String::as_str), Some("1"));
        assert_eq!(npz.names().len(), 11);
        let w = npz.tensor("weight").unwrap().unwrap();
        assert_eq!((w.dtype(), w.shape()), (Dtype::F16, &[4usize, 2, 3, 2][..]));
        assert!(matches!(
            npz.entries.get("upmask").map(|e| &e.storage),
            Some(Storage::Mapped { .. })
        ));
        let c = NpzFile::open(path.with_file_name("tiny_compressed.npz")).unwrap();
        assert!(matches!(
            c.entries.get("upmask").map(|e| &e.storage),
            Some(Storage::Deflated { .. })
        ));
        assert_eq!(
            c.tensor("upmask").unwrap().unwrap().bytes(),
            npz.tensor("upmask").unwrap().unwrap().bytes()
        );
    }

    /// The CRC-32 the zip directory records for entry `name` of `bytes`, and the CRC-32 of
    /// that entry's bytes as they are.
    fn crcs(bytes: &[u8], name: &str) -> (u32, u32) {
        let mut z = zip::ZipArchive::new(Cursor::new(bytes)).unwrap();
        let i = z.index_for_name(name).unwrap();
        let f = z.by_index_raw(i).unwrap();
        let b = f.data_start() as usize;
        (f.crc32(), crc32fast::hash(&bytes[b..b + f.size() as usize]))
    }

    #[test]
    fn stored_entries_are_checked_against_their_crc32() {
        // numpy.load refuses a STORED entry whose bytes do not have the recorded CRC-32;
        // this reader read it silently (review F5).
        let dir = tempfile::tempdir().unwrap();
        let good = dir.path().join("good.npz");
        write_simple(&good, &BTreeMap::new());
        let bytes = std::fs::read(&good).unwrap();
        let write = |name: &str, b: &[u8]| {
            let p = dir.path().join(name);
            std::fs::write(&p, b).unwrap();
            p
        };
        // One bit of the last value of `a` (6.5).
        let at = bytes
            .windows(4)
            .position(|w| w == 6.5f32.to_le_bytes())
            .unwrap();
        let mut flipped = bytes.clone();
        flipped[at] ^= 0x01;
        let p = write("flip.npz", &flipped);
        let (stored, computed) = crcs(&flipped, "a.npy");
        assert_ne!(stored, computed);
        let expected = format!(
            "{}: tensor 'a': CRC-32 mismatch (stored {stored:08x}, computed {computed:08x}): the archive is damaged",
            p.display()
        );
        // A small entry is checked when the archive is opened.
        assert_eq!(NpzFile::open(&p).unwrap_err().to_string(), expected);
        // A large one on the first read of its tensor (here: every entry counts as large),
        // and every time it is asked for; the other tensors read.
        let f = NpzFile::open_inner(&p, SPILL_MIN_BYTES, 0).unwrap();
        assert_eq!(
            f.tensor("i").unwrap().unwrap().to_i64_vec(),
            Some(vec![-1, 0, 7])
        );
        for _ in 0..2 {
            assert_eq!(f.tensor("a").unwrap_err().to_string(), expected);
        }
        // The CRC covers the .npy preamble too: a padding space the header parser skips.
        let at = bytes.windows(9).position(|w| w == b"(2, 3), }").unwrap() + 9;
        assert_eq!(bytes[at], b' ');
        let mut pad = bytes.clone();
        pad[at] = b'x';
        let p = write("pad.npz", &pad);
        let e = NpzFile::open(&p).unwrap_err().to_string();
        assert!(e.contains("tensor 'a': CRC-32 mismatch"), "{e}");
        // The metadata entry is read at open, so it is checked there, whatever its size.
        let meta = BTreeMap::from([("format".to_string(), "pvfusion-frontend".to_string())]);
        write_simple(&good, &meta);
        let mut m = std::fs::read(&good).unwrap();
        let at = m
            .windows(4)
            .position(|w| w == (u32::from('f')).to_le_bytes())
            .unwrap();
        m[at] = b'F';
        let p = write("meta.npz", &m);
        let e = NpzFile::open_inner(&p, SPILL_MIN_BYTES, 0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("tensor '__metadata__': CRC-32 mismatch"), "{e}");
        // Valid archives pass both ways: ours and NumPy's.
        let f = NpzFile::open_inner(&good, SPILL_MIN_BYTES, 0).unwrap();
        assert_eq!(
            f.tensor("a").unwrap().unwrap().slice_first_axis(1),
            Some(vec![4.0, 5.0, 6.5])
        );
        let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/frontend/tiny.npz");
        for limit in [0, CRC_AT_OPEN_MAX_BYTES] {
            let f = NpzFile::open_inner(&fixture, SPILL_MIN_BYTES, limit).unwrap();
            for name in f.names() {
                assert!(f.tensor(name).unwrap().is_some(), "{name}");
            }
        }
    }

    #[test]
    #[cfg(target_os = "linux")]
    fn the_lazy_crc_pass_releases_the_pages_it_read() {
        // 3 MiB in one STORED entry, checked on first use (limit 0): a flipped bit is found,
        // and after the check — failed or passed — the entry is not resident; touching it
        // afterwards is (so the measurement does see such pages).
        let dir = tempfile::tempdir().unwrap();
        let n = 3 << 18;
        let entry_kib = (4 * n / 1024) as u64;
        let specs = vec![TensorSpec::new("big", Dtype::F32, &[n])];
        let good = dir.path().join("big.npz");
        let r: Result<(), ContainerError> = write_npz(&good, &BTreeMap::new(), &specs, |_, s| {
            s.write_f32s(&(0..n).map(|i| i as f32).collect::<Vec<_>>())
        });
        r.unwrap();
        let mut bytes = std::fs::read(&good).unwrap();
        let at = bytes.len() / 2;
        bytes[at] ^= 0x04;
        let bad = dir.path().join("bad.npz");
        std::fs::write(&bad, &bytes).unwrap();
        let rss = |p: &Path| crate::io::frontend::tests::mapped_rss_kib(p);
        let f = NpzFile::open_inner(&bad, SPILL_MIN_BYTES, 0).unwrap();
        let Some(before) = rss(&bad) else { return };
        let e = f.tensor("big").unwrap_err().to_string();
        assert!(e.contains("tensor 'big': CRC-32 mismatch"), "{e}");
        let after = rss(&bad).unwrap();
        assert!(
            after < before + entry_kib / 8,
            "{after} KiB resident after the check (before {before}, entry {entry_kib})"
        );
        let f = NpzFile::open_inner(&good, SPILL_MIN_BYTES, 0).unwrap();
        let before = rss(&good).unwrap();
        let view = f.tensor("big").unwrap().unwrap();
        let after = rss(&good).unwrap();
        assert!(
            after < before + entry_kib / 8,
            "{after} KiB resident after the check (before {before}, entry {entry_kib})"
        );
        let sum: u64 = view
            .bytes()
            .iter()
            .step_by(1024)
            .map(|&b| u64::from(b))
            .sum();
        std::hint::black_box(sum);
        let touched = rss(&good).unwrap();
        assert!(
            touched >= entry_kib * 9 / 10,
            "only {touched} KiB resident after touching every page"
        );
    }

    #[test]
    fn byte_string_metadata_is_read_as_utf8() {
        // np.savez(f, __metadata__=json.dumps(m).encode()) stores a 0-d '|S…' array.
        let dir = tempfile::tempdir().unwrap();
        let one = |name: &str, descr: &str, payload: &[u8]| {
            let mut npy = npy_preamble(descr, &[]);
            npy.extend_from_slice(payload);
            let p = dir.path().join(name);
            let mut z = zip::ZipWriter::new(std::fs::File::create(&p).unwrap());
            let o = zip::write::SimpleFileOptions::default()
                .compression_method(zip::CompressionMethod::Stored);
            z.start_file("__metadata__.npy", o).unwrap();
            z.write_all(&npy).unwrap();
            z.finish().unwrap();
            NpzFile::open(&p)
                .map(|f| f.metadata().clone())
                .map_err(|e| e.to_string())
        };
        let json = r#"{"format": "pvfusion-frontend", "note": "ünï", "version": "1"}"#;
        let m = one("s.npz", &format!("|S{}", json.len()), json.as_bytes()).unwrap();
        assert_eq!(m.get("version").map(String::as_str), Some("1"));
        assert_eq!(m.get("note").map(String::as_str), Some("ünï"));
        // NumPy pads a shorter value with NULs up to the item size.
        let mut padded = json.as_bytes().to_vec();
        padded.extend_from_slice(&[0; 5]);
        assert_eq!(
            one("p.npz", &format!("|S{}", padded.len()), &padded).unwrap(),
            m
        );
        let e = one("bad.npz", "|S4", &[b'{', 0xff, b'}', 0]).unwrap_err();
        assert!(
            e.contains("tensor '__metadata__'") && e.contains("not UTF-8"),
            "{e}"
        );
        // Byte strings are for the metadata only.
        let mut npy = npy_preamble("|S3", &[2]);
        npy.extend_from_slice(b"abcdef");
        let p = dir.path().join("t.npz");
        let mut z = zip::ZipWriter::new(std::fs::File::create(&p).unwrap());
        let o = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored);
        z.start_file("poses.npy", o).unwrap();
        z.write_all(&npy).unwrap();
        z.finish().unwrap();
        let e = NpzFile::open(&p).unwrap_err().to_string();
        assert!(
            e.contains("tensor 'poses'") && e.contains("only allowed for __metadata__"),
            "{e}"
        );
    }

    #[test]
    fn other_files_and_cut_directories_are_named() {
        let dir = tempfile::tempdir().unwrap();
        // A safetensors file under an .npz name: said so, as the reverse case is.
        let st = dir.path().join("x.npz");
        let header = br#"{"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}}"#;
        let mut b = (header.len() as u64).to_le_bytes().to_vec();
        b.extend_from_slice(header);
        b.extend_from_slice(&[0; 4]);
        std::fs::write(&st, &b).unwrap();
        assert_eq!(
            NpzFile::open(&st).unwrap_err().to_string(),
            format!(
                "{}: not a zip (.npz) file: wrong magic (expected 'PK'): the file is a safetensors container; name it .safetensors to read it as one",
                st.display()
            )
        );
        std::fs::write(&st, [7u8; 64]).unwrap();
        assert!(!NpzFile::open(&st)
            .unwrap_err()
            .to_string()
            .contains("safetensors"));
        // The end of the zip directory cut off (review: the last 10 bytes of an archive):
        // the zip reader says only "i/o error".
        let good = dir.path().join("good.npz");
        write_simple(&good, &BTreeMap::new());
        let bytes = std::fs::read(&good).unwrap();
        let p = dir.path().join("cut.npz");
        std::fs::write(&p, &bytes[..bytes.len() - 10]).unwrap();
        let e = NpzFile::open(&p).unwrap_err().to_string();
        let want = format!(
            "{}: not a zip (.npz) file: the central directory is truncated or damaged (",
            p.display()
        );
        assert!(e.starts_with(&want), "{e}");
    }

    /// A zip archive with one DEFLATE entry `a.npy` holding `values` as `<f4`.
    fn one_deflated_f32_entry(values: &[f32]) -> Vec<u8> {
        let mut buf = Cursor::new(Vec::new());
        let mut zw = zip::ZipWriter::new(&mut buf);
        let o = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Deflated);
        zw.start_file("a.npy", o).unwrap();
        zw.write_all(&npy_preamble("<f4", &[values.len()])).unwrap();
        for v in values {
            zw.write_all(&v.to_le_bytes()).unwrap();
        }
        zw.finish().unwrap();
        buf.into_inner()
    }

    /// The compressed fixture copied into a fresh folder (the folder, the copy).
    fn compressed_fixture_copy() -> (tempfile::TempDir, std::path::PathBuf) {
        let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/frontend");
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.npz");
        std::fs::copy(src.join("tiny_compressed.npz"), &path).unwrap();
        (dir, path)
    }

    #[test]
    fn deflate_bomb_declaration_is_refused() {
        // A DEFLATE entry whose local and central headers claim a huge uncompressed size.
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bomb.npz");
        let mut bytes = one_deflated_f32_entry(&[0.0; 4]);
        // Patch every "uncompressed size" field (local header offset 22, central offset 24).
        let cd = bytes.windows(4).rposition(|w| w == b"PK\x01\x02").unwrap();
        bytes[22..26].copy_from_slice(&u32::MAX.to_le_bytes());
        bytes[cd + 24..cd + 28].copy_from_slice(&u32::MAX.to_le_bytes());
        std::fs::write(&p, &bytes).unwrap();
        let e = NpzFile::open(&p).unwrap_err().to_string();
        assert!(e.contains("tensor 'a'") && e.contains("impossible"), "{e}");
    }

    #[test]
    fn the_spill_threshold_is_inclusive() {
        // An entry with exactly `spill_min` data bytes spills; with one byte more of
        // threshold it stays in memory — checked on what reading actually produced.
        let (_dir, path) = compressed_fixture_copy();
        let probe = NpzFile::open(&path).unwrap();
        let len = match probe.entries["upmask"].storage {
            Storage::Deflated { data_len, .. } => data_len,
            _ => panic!("the compressed fixture's upmask is DEFLATE"),
        };
        assert!(len > 0);
        let spilled_after_read = |threshold: u64| {
            let f = NpzFile::open_with_spill(&path, threshold).unwrap();
            let predicted = !f.inflated_on_read("upmask");
            assert_eq!(
                f.tensor("upmask").unwrap().unwrap().bytes(),
                probe.tensor("upmask").unwrap().unwrap().bytes()
            );
            let actual = matches!(
                f.entries["upmask"].storage,
                Storage::Deflated { ref cache, .. } if matches!(cache.get(), Some(Inflated::Spilled(_)))
            );
            assert_eq!(predicted, actual, "threshold {threshold}");
            actual
        };
        assert!(spilled_after_read(len));
        assert!(spilled_after_read(len - 1));
        assert!(!spilled_after_read(len + 1));
    }

    #[test]
    fn large_deflate_entries_spill_to_a_mapped_temporary_file() {
        // Threshold 0: every DEFLATE entry of the compressed fixture is spilled; the bytes are
        // those of the in-memory path, rows can be released, and nothing is left on disk.
        let (dir, path) = compressed_fixture_copy();
        let heap = NpzFile::open(&path).unwrap();
        let spilled = NpzFile::open_with_spill(&path, 0).unwrap();
        for name in heap.names() {
            assert!(heap.inflated_on_read(name), "{name}");
            assert!(!spilled.inflated_on_read(name), "{name}");
            let (a, b) = (
                heap.tensor(name).unwrap().unwrap(),
                spilled.tensor(name).unwrap().unwrap(),
            );
            assert_eq!(a.bytes(), b.bytes(), "{name}");
            assert_eq!(a.shape(), b.shape(), "{name}");
            assert!(matches!(
                spilled.entries[name].storage,
                Storage::Deflated { ref cache, .. } if matches!(cache.get(), Some(Inflated::Spilled(_)))
            ));
        }
        assert!(
            !heap.release("upmask", Some(0)),
            "in-memory entries are not released"
        );
        if cfg!(unix) {
            assert!(spilled.release("upmask", Some(0)));
            assert!(spilled.release("upmask", None));
        }
        // Released pages read back the same.
        assert_eq!(
            spilled.tensor("upmask").unwrap().unwrap().bytes(),
            heap.tensor("upmask").unwrap().unwrap().bytes()
        );
        drop(spilled);
        let left: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .flatten()
            .map(|e| e.file_name())
            .collect();
        assert_eq!(left, vec![std::ffi::OsString::from("c.npz")]);
        // The memory estimate no longer counts spilled entries.
        let dims = |f: &NpzFile| {
            f.names()
                .into_iter()
                .filter(|n| f.inflated_on_read(n))
                .count()
        };
        assert_eq!(dims(&NpzFile::open_with_spill(&path, 0).unwrap()), 0);
        assert_eq!(
            dims(&NpzFile::open_with_spill(&path, u64::MAX).unwrap()),
            heap.names().len()
        );
    }

    #[test]
    fn a_corrupt_spilled_entry_is_refused() {
        // Flip a byte inside the compressed stream of a large DEFLATE entry: the spill path
        // reports the CRC (or inflate) failure naming the tensor, like the in-memory path.
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.npz");
        let values: Vec<f32> = (0..4096).map(|i| i as f32).collect();
        let mut bytes = one_deflated_f32_entry(&values);
        let mid = bytes.len() / 2;
        bytes[mid] ^= 0x55;
        std::fs::write(&p, &bytes).unwrap();
        for spill in [0, u64::MAX] {
            let f = NpzFile::open_with_spill(&p, spill).unwrap();
            let e = f.tensor("a").unwrap_err().to_string();
            assert!(e.contains("tensor 'a'"), "spill {spill}: {e}");
        }
        let left = std::fs::read_dir(dir.path()).unwrap().count();
        assert_eq!(left, 1, "a temporary file was left behind");
    }

    #[test]
    fn a_spill_that_cannot_be_written_moves_to_the_next_folder() {
        let (dir, path) = compressed_fixture_copy();
        let heap = NpzFile::open(&path).unwrap();
        let missing = dir.path().join("no-such-folder");
        let other = tempfile::tempdir().unwrap();
        let mut f = NpzFile::open_with_spill(&path, 0).unwrap();
        f.spill_dirs = Some(vec![missing.clone(), other.path().to_path_buf()]);
        assert_eq!(
            f.tensor("upmask").unwrap().unwrap().bytes(),
            heap.tensor("upmask").unwrap().unwrap().bytes()
        );
        // Nowhere to write: the error names the tensor and every folder tried.
        let mut g = NpzFile::open_with_spill(&path, 0).unwrap();
        let missing2 = dir.path().join("nor-this");
        g.spill_dirs = Some(vec![missing.clone(), missing2.clone()]);
        let e = g.tensor("upmask").unwrap_err().to_string();
        assert!(e.contains("tensor 'upmask'"), "{e}");
        assert!(
            e.contains(&missing.display().to_string())
                && e.contains(&missing2.display().to_string()),
            "{e}"
        );
    }
}
