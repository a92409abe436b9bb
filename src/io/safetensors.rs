//! The safetensors container, and the tensor abstractions shared with [`crate::io::npz`].
//!
//! Layout of a `.safetensors` file (the reference format of Hugging Face's `safetensors`):
//!
//! ```text
//! [u64 LE: n] [n bytes: UTF-8 JSON header] [data section: raw little-endian tensor bytes]
//! ```
//!
//! The JSON header maps each tensor name to `{"dtype": "F32", "shape": [..], "data_offsets":
//! [begin, end]}` (offsets relative to the start of the data section) plus an optional
//! `"__metadata__"` object of string → string.
//!
//! [`SafeTensorsFile::open`] memory-maps the file and checks, before touching any tensor, that
//! the header length fits in the file (and is at most [`MAX_HEADER_BYTES`]), that every
//! tensor's byte range lies inside the data section, that a tensor of a known dtype is
//! exactly `product(shape) · dtype size` bytes long (checked arithmetic), that no name (and no
//! key of `__metadata__` or of a tensor entry) appears twice — JSON parsers differ on which
//! of two equal keys wins, so the header is parsed into a form that keeps both — and that the
//! byte ranges tile the data section as the format requires: no two tensors share a byte, and
//! no byte (between tensors, before the first or after the last) belongs to none, so that no
//! tensor can be read from another's bytes. A tensor of a dtype
//! this crate does not know is kept opaque: absent from the names, reported by
//! [`TensorSource::unknown_dtype`] so that a reader asking for it can say why. Tensors are then decoded
//! lazily from the map: [`TensorView::row`] gives one slice along the first axis (one keyframe
//! of a `[N, …]` tensor) without reading the rest of the file.
//!
//! [`SafeTensorsWriter`] writes the header, padded with spaces to a multiple of 8 bytes as the
//! reference implementation does, then each tensor's data in the order given, pulling the data
//! from a callback so that a large tensor can be streamed chunk by chunk. Output goes through
//! [`crate::io::atomic::write_atomic`].
//!
//! Safety note on memory maps: the map assumes the file is not truncated or modified by another
//! process while it is open (the usual caveat of `memmap2`).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use half::{bf16, f16};
use memmap2::Mmap;

/// Largest JSON header accepted (100 MiB), checked before anything is allocated.
pub const MAX_HEADER_BYTES: u64 = 100 * 1024 * 1024;

/// Element type of a tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Dtype {
    /// Boolean, one byte (0 or 1).
    Bool,
    /// Unsigned 8-bit integer.
    U8,
    /// Signed 8-bit integer.
    I8,
    /// Unsigned 16-bit integer.
    U16,
    /// Signed 16-bit integer.
    I16,
    /// Unsigned 32-bit integer.
    U32,
    /// Signed 32-bit integer.
    I32,
    /// Unsigned 64-bit integer.
    U64,
    /// Signed 64-bit integer.
    I64,
    /// IEEE half precision.
    F16,
    /// bfloat16.
    BF16,
    /// IEEE single precision.
    F32,
    /// IEEE double precision.
    F64,
}

impl Dtype {
    /// Size of one element in bytes.
    pub fn size(self) -> usize {
        match self {
            Dtype::Bool | Dtype::U8 | Dtype::I8 => 1,
            Dtype::U16 | Dtype::I16 | Dtype::F16 | Dtype::BF16 => 2,
            Dtype::U32 | Dtype::I32 | Dtype::F32 => 4,
            Dtype::U64 | Dtype::I64 | Dtype::F64 => 8,
        }
    }

    /// The safetensors spelling (`"F32"`, `"BOOL"`, …).
    pub fn name(self) -> &'static str {
        match self {
            Dtype::Bool => "BOOL",
            Dtype::U8 => "U8",
            Dtype::I8 => "I8",
            Dtype::U16 => "U16",
            Dtype::I16 => "I16",
            Dtype::U32 => "U32",
            Dtype::I32 => "I32",
            Dtype::U64 => "U64",
            Dtype::I64 => "I64",
            Dtype::F16 => "F16",
            Dtype::BF16 => "BF16",
            Dtype::F32 => "F32",
            Dtype::F64 => "F64",
        }
    }

    /// Parses the safetensors spelling; `None` for an unknown string.
    pub fn from_name(s: &str) -> Option<Dtype> {
        Some(match s {
            "BOOL" => Dtype::Bool,
            "U8" => Dtype::U8,
            "I8" => Dtype::I8,
            "U16" => Dtype::U16,
            "I16" => Dtype::I16,
            "U32" => Dtype::U32,
            "I32" => Dtype::I32,
            "U64" => Dtype::U64,
            "I64" => Dtype::I64,
            "F16" => Dtype::F16,
            "BF16" => Dtype::BF16,
            "F32" => Dtype::F32,
            "F64" => Dtype::F64,
            _ => return None,
        })
    }

    /// True for the floating-point types.
    pub fn is_float(self) -> bool {
        matches!(self, Dtype::F16 | Dtype::BF16 | Dtype::F32 | Dtype::F64)
    }
}

impl std::fmt::Display for Dtype {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Byte order of a tensor's stored bytes (safetensors is always little-endian; `.npy` may be
/// big-endian, which is converted when decoding).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ByteOrder {
    /// Least significant byte first.
    Little,
    /// Most significant byte first.
    Big,
}

/// Errors of the tensor containers (safetensors and npz). Every message is one line that
/// starts with the file path.
#[derive(Debug, thiserror::Error)]
pub enum ContainerError {
    /// The file could not be opened, mapped or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The file is shorter than the fixed-size preamble (e.g. empty).
    #[error("{}: file is {len} bytes, too short for a {what}", path.display())]
    TooShort {
        /// The file.
        path: PathBuf,
        /// Its length in bytes.
        len: u64,
        /// What was expected (`safetensors header`, `.npy preamble`, …).
        what: &'static str,
    },
    /// The header length field claims more bytes than available or allowed.
    #[error("{}: header claims {claimed} bytes but only {available} are available (limit {limit})", path.display())]
    HeaderTooLarge {
        /// The file.
        path: PathBuf,
        /// The header length read from the file.
        claimed: u64,
        /// Bytes available after the length field.
        available: u64,
        /// The hard limit.
        limit: u64,
    },
    /// The header is not valid UTF-8 / JSON / Python literal, or has the wrong structure.
    #[error("{}: malformed header: {message}", path.display())]
    BadHeader {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A tensor entry of the header is malformed.
    #[error("{}: tensor '{tensor}': {message}", path.display())]
    BadTensor {
        /// The file.
        path: PathBuf,
        /// The tensor.
        tensor: String,
        /// What is wrong.
        message: String,
    },
    /// A tensor declares a dtype this crate does not know.
    #[error("{}: tensor '{tensor}': unknown dtype '{dtype}'", path.display())]
    UnknownDtype {
        /// The file.
        path: PathBuf,
        /// The tensor.
        tensor: String,
        /// The dtype string as written.
        dtype: String,
    },
    /// A tensor's bytes do not lie inside the file.
    #[error("{}: tensor '{tensor}': data bytes {begin}..{end} exceed the {available} bytes of the data section", path.display())]
    DataOutOfRange {
        /// The file.
        path: PathBuf,
        /// The tensor.
        tensor: String,
        /// First byte (relative to the data section).
        begin: u64,
        /// One past the last byte.
        end: u64,
        /// Size of the data section.
        available: u64,
    },
    /// Two tensors claim some of the same bytes of the data section.
    #[error("{}: tensors {tensors} overlap: data bytes {ranges} (in the safetensors format each tensor has bytes of its own)", path.display())]
    Overlap {
        /// The file.
        path: PathBuf,
        /// The two tensors, `'a' and 'b'` (the one that starts first, first).
        tensors: String,
        /// Their byte ranges relative to the data section, `0..16 and 8..24`. (Two strings
        /// rather than names and offsets, to keep the error type small.)
        ranges: String,
    },
    /// Bytes of the data section that no tensor claims (a hole between two tensors, or bytes
    /// before the first or after the last).
    #[error("{}: data bytes {begin}..{end} {place} belong to no tensor (the safetensors format allows no holes or trailing bytes)", path.display())]
    Unclaimed {
        /// The file.
        path: PathBuf,
        /// First unclaimed byte (relative to the data section).
        begin: u64,
        /// One past the last unclaimed byte.
        end: u64,
        /// Where they lie, e.g. `between tensors 'a' and 'b'`.
        place: String,
    },
    /// A tensor's byte count disagrees with its shape and dtype.
    #[error("{}: tensor '{tensor}': {actual} data bytes but shape {shape:?} of {dtype} needs {expected}", path.display())]
    SizeMismatch {
        /// The file.
        path: PathBuf,
        /// The tensor.
        tensor: String,
        /// The declared shape.
        shape: Vec<usize>,
        /// The declared dtype.
        dtype: Dtype,
        /// Bytes the shape needs (saturated at `u64::MAX` on overflow).
        expected: u64,
        /// Bytes present.
        actual: u64,
    },
    /// The file is not in the expected container format.
    #[error("{}: not a {expected} file: {message}", path.display())]
    WrongFormat {
        /// The file.
        path: PathBuf,
        /// The expected format.
        expected: &'static str,
        /// Details.
        message: String,
    },
    /// A feature of the file that this reader does not support (Fortran order, object arrays…).
    #[error("{}: tensor '{tensor}': unsupported: {message}", path.display())]
    Unsupported {
        /// The file.
        path: PathBuf,
        /// The tensor.
        tensor: String,
        /// What is unsupported.
        message: String,
    },
    /// A writer was given inconsistent tensor specs or data.
    #[error("{}: writing tensor '{tensor}': {message}", path.display())]
    Write {
        /// The file being written.
        path: PathBuf,
        /// The tensor.
        tensor: String,
        /// What went wrong.
        message: String,
    },
}

/// A borrowed tensor: dtype, shape and the raw bytes (in `byte_order`) of all its elements.
#[derive(Clone, Debug)]
pub struct TensorView<'a> {
    dtype: Dtype,
    shape: Vec<usize>,
    bytes: &'a [u8],
    byte_order: ByteOrder,
}

macro_rules! decode_each {
    ($bytes:expr, $order:expr, $n:literal, $ty:ty, $f:expr) => {{
        let order = $order;
        $bytes
            .chunks_exact($n)
            .map(|c| {
                let mut a = [0u8; $n];
                a.copy_from_slice(c);
                let v = match order {
                    ByteOrder::Little => <$ty>::from_le_bytes(a),
                    ByteOrder::Big => <$ty>::from_be_bytes(a),
                };
                #[allow(clippy::redundant_closure_call)]
                ($f)(v)
            })
            .collect()
    }};
}

impl<'a> TensorView<'a> {
    /// Builds a view; `bytes.len()` must equal `product(shape) · dtype.size()` (callers check).
    pub(crate) fn new(
        dtype: Dtype,
        shape: Vec<usize>,
        bytes: &'a [u8],
        byte_order: ByteOrder,
    ) -> Self {
        TensorView {
            dtype,
            shape,
            bytes,
            byte_order,
        }
    }

    /// Element type.
    pub fn dtype(&self) -> Dtype {
        self.dtype
    }

    /// Shape (row-major, C order).
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// Number of dimensions.
    pub fn rank(&self) -> usize {
        self.shape.len()
    }

    /// Raw bytes of all elements, in [`Self::byte_order`].
    pub fn bytes(&self) -> &'a [u8] {
        self.bytes
    }

    /// Byte order of [`Self::bytes`].
    pub fn byte_order(&self) -> ByteOrder {
        self.byte_order
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.bytes.len() / self.dtype.size()
    }

    /// True when the tensor has no element.
    pub fn is_empty(&self) -> bool {
        self.bytes.is_empty()
    }

    /// Raw bytes of slice `k` along the first axis (`None` for a 0-d tensor or `k` out of range).
    pub fn row_bytes(&self, k: usize) -> Option<&'a [u8]> {
        let first = *self.shape.first()?;
        if k >= first {
            return None;
        }
        let row = self.bytes.len() / first;
        self.bytes.get(k * row..(k + 1) * row)
    }

    /// Slice `k` along the first axis as a view of shape `shape[1..]`.
    pub fn row(&self, k: usize) -> Option<TensorView<'a>> {
        let bytes = self.row_bytes(k)?;
        Some(TensorView::new(
            self.dtype,
            self.shape[1..].to_vec(),
            bytes,
            self.byte_order,
        ))
    }

    /// Slice `k` along the first axis decoded as `f32` (e.g. one keyframe of `upmask`).
    pub fn slice_first_axis(&self, k: usize) -> Option<Vec<f32>> {
        self.row(k).map(|r| r.to_f32_vec())
    }

    /// All elements as `f32` (F64 and 64-bit integers are rounded to nearest; BOOL is 0/1).
    pub fn to_f32_vec(&self) -> Vec<f32> {
        let b = self.bytes;
        let o = self.byte_order;
        match self.dtype {
            Dtype::F32 => decode_each!(b, o, 4, f32, |v| v),
            Dtype::F16 => decode_each!(b, o, 2, u16, |v| f16::from_bits(v).to_f32()),
            Dtype::BF16 => decode_each!(b, o, 2, u16, |v| bf16::from_bits(v).to_f32()),
            _ => self.to_f64_vec().into_iter().map(|v| v as f32).collect(),
        }
    }

    /// All elements as `f64` (exact except for 64-bit integers beyond 2^53).
    pub fn to_f64_vec(&self) -> Vec<f64> {
        let b = self.bytes;
        let o = self.byte_order;
        match self.dtype {
            Dtype::Bool | Dtype::U8 => b.iter().map(|&v| f64::from(v)).collect(),
            Dtype::I8 => b.iter().map(|&v| f64::from(v as i8)).collect(),
            Dtype::U16 => decode_each!(b, o, 2, u16, f64::from),
            Dtype::I16 => decode_each!(b, o, 2, i16, f64::from),
            Dtype::U32 => decode_each!(b, o, 4, u32, f64::from),
            Dtype::I32 => decode_each!(b, o, 4, i32, f64::from),
            Dtype::U64 => decode_each!(b, o, 8, u64, |v| v as f64),
            Dtype::I64 => decode_each!(b, o, 8, i64, |v| v as f64),
            Dtype::F16 => decode_each!(b, o, 2, u16, |v| f16::from_bits(v).to_f64()),
            Dtype::BF16 => decode_each!(b, o, 2, u16, |v| bf16::from_bits(v).to_f64()),
            Dtype::F32 => decode_each!(b, o, 4, f32, f64::from),
            Dtype::F64 => decode_each!(b, o, 8, f64, |v| v),
        }
    }

    /// All elements as `i64`, for the integer and BOOL dtypes; `None` for floating-point
    /// dtypes or a U64 value above `i64::MAX`.
    pub fn to_i64_vec(&self) -> Option<Vec<i64>> {
        let b = self.bytes;
        let o = self.byte_order;
        Some(match self.dtype {
            Dtype::Bool | Dtype::U8 => b.iter().map(|&v| i64::from(v)).collect(),
            Dtype::I8 => b.iter().map(|&v| i64::from(v as i8)).collect(),
            Dtype::U16 => decode_each!(b, o, 2, u16, i64::from),
            Dtype::I16 => decode_each!(b, o, 2, i16, i64::from),
            Dtype::U32 => decode_each!(b, o, 4, u32, i64::from),
            Dtype::I32 => decode_each!(b, o, 4, i32, i64::from),
            Dtype::I64 => decode_each!(b, o, 8, i64, |v| v),
            Dtype::U64 => {
                let v: Vec<u64> = decode_each!(b, o, 8, u64, |v| v);
                v.into_iter()
                    .map(|x| i64::try_from(x).ok())
                    .collect::<Option<Vec<i64>>>()?
            }
            Dtype::F16 | Dtype::BF16 | Dtype::F32 | Dtype::F64 => return None,
        })
    }
}

/// `product(shape) · elem` in bytes, `None` on overflow.
pub(crate) fn checked_nbytes(shape: &[usize], elem: usize) -> Option<u64> {
    shape
        .iter()
        .try_fold(elem as u64, |acc, &d| acc.checked_mul(d as u64))
}

/// A container of named tensors with string metadata: implemented by [`SafeTensorsFile`] and
/// [`crate::io::npz::NpzFile`], so that the front-end reader validates both with one code path.
pub trait TensorSource: Send + Sync {
    /// The file the tensors come from (for error messages).
    fn path(&self) -> &Path;
    /// The string → string metadata.
    fn metadata(&self) -> &BTreeMap<String, String>;
    /// Tensor names, sorted.
    fn names(&self) -> Vec<&str>;
    /// Dtype and shape of a tensor without decoding it (`None` if absent).
    fn info(&self, name: &str) -> Option<(Dtype, &[usize])>;
    /// A view of a tensor's bytes (`Ok(None)` if absent). May fail for containers that
    /// decompress on first access.
    fn view(&self, name: &str) -> Result<Option<TensorView<'_>>, ContainerError>;
    /// Lets the OS drop this process's resident pages of tensor `name` — of slice `row` along
    /// the first axis, or of the whole tensor for `None` — when the tensor is read in place
    /// from a memory map. Advisory: the data stays readable (a later [`Self::view`] faults it
    /// back in from the file, with the same bytes), so callers use it after decoding what
    /// they need, to keep a large mapped tensor from accumulating in the resident set.
    /// Returns whether pages were released (`false` for absent tensors, rows out of range,
    /// in-memory data such as inflated DEFLATE entries, and platforms without `madvise`).
    fn release(&self, _name: &str, _row: Option<usize>) -> bool {
        false
    }
    /// Whether the first read of tensor `name` materialises it whole in memory (a DEFLATE
    /// `.npz` entry, inflated and cached) instead of reading it in place from a map. The
    /// memory estimate counts such a tensor at its full decoded size.
    fn inflated_on_read(&self, _name: &str) -> bool {
        false
    }
    /// The dtype string of a tensor the file declares with a dtype this crate does not know
    /// (such tensors are absent from [`Self::names`] and [`Self::info`]), `None` otherwise.
    fn unknown_dtype(&self, _name: &str) -> Option<&str> {
        None
    }
}

/// Absolute byte range of `row` along the first axis (`None`: the whole tensor) of a tensor
/// stored at `begin..end` with `shape`; `None` when `row` is out of range or the tensor is
/// 0-d.
pub(crate) fn row_range(
    begin: usize,
    end: usize,
    shape: &[usize],
    row: Option<usize>,
) -> Option<(usize, usize)> {
    let Some(k) = row else {
        return Some((begin, end));
    };
    let first = *shape.first()?;
    if k >= first {
        return None;
    }
    let len = (end - begin) / first;
    let b = begin.checked_add(k.checked_mul(len)?)?;
    Some((b, b.checked_add(len)?))
}

/// Drops this process's page-table entries for bytes `begin..end` of a read-only file map
/// (`madvise(MADV_DONTNEED)`, rounded out to whole pages), so that those pages no longer count
/// in the resident set. Returns whether the call succeeded; always `false` off Unix.
pub(crate) fn release_map_range(map: &Mmap, begin: usize, end: usize) -> bool {
    if begin >= end || end > map.len() {
        return false;
    }
    #[cfg(unix)]
    {
        // SAFETY: `map` comes from `map_file`, i.e. `Mmap::map` of a file opened read-only,
        // or from the npz reader's spill (`Mmap::map` of an unlinked temporary file written
        // in full before it was mapped): a `PROT_READ`, `MAP_SHARED` file mapping, never
        // written through. On such a mapping
        // MADV_DONTNEED only removes this process's page-table entries; the pages stay in the
        // page cache and the next access faults them back in from the file (madvise(2)), so
        // every byte of the map — including those of neighbouring tensors that share the
        // rounded-out first and last pages, and any slice of the map borrowed elsewhere —
        // reads the same value before and after. The contents could only differ if the file
        // were modified while mapped, which the module note (and `map_file`) already
        // excludes for the map as a whole. The range is inside the map (checked above);
        // memmap2 rounds its start down to the page boundary inside the same mapping.
        unsafe {
            map.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, begin, end - begin)
        }
        .is_ok()
    }
    #[cfg(not(unix))]
    {
        false
    }
}

/// One tensor entry of an opened safetensors file.
#[derive(Clone, Debug)]
struct Entry {
    dtype: Dtype,
    shape: Vec<usize>,
    /// Absolute byte range in the file.
    begin: usize,
    end: usize,
}

/// A memory-mapped, validated safetensors file.
pub struct SafeTensorsFile {
    path: PathBuf,
    map: Mmap,
    metadata: BTreeMap<String, String>,
    tensors: BTreeMap<String, Entry>,
    /// Tensors of a dtype this crate does not know: name → dtype string.
    opaque: BTreeMap<String, String>,
}

impl std::fmt::Debug for SafeTensorsFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SafeTensorsFile")
            .field("path", &self.path)
            .field("metadata", &self.metadata)
            .field("tensors", &self.tensors.keys().collect::<Vec<_>>())
            .finish()
    }
}

/// Memory-maps a whole regular file read-only (a zero-length file is reported as too short by
/// callers before mapping); a folder, a FIFO or a device is refused, never waited for
/// ([`crate::io::input::open_regular_file`]).
pub(crate) fn map_file(path: &Path) -> Result<Mmap, ContainerError> {
    let (file, _) = crate::io::input::open_regular_file(path).map_err(|e| io_error(path, e))?;
    // SAFETY: read-only map; see the module note about concurrent modification.
    unsafe { Mmap::map(&file) }.map_err(|e| io_error(path, e))
}

/// The length of the regular file at `path`; a folder, a FIFO or a device is refused
/// before it is opened or mapped ([`crate::io::input::regular_file_len`]).
pub(crate) fn file_len(path: &Path) -> Result<u64, ContainerError> {
    crate::io::input::regular_file_len(path).map_err(|e| io_error(path, e))
}

/// A [`ContainerError::Io`] about `path`, in the words every reader uses
/// ([`crate::io::input::plain_io_error`]: "not found", "is a folder, expected a file").
pub(crate) fn io_error(path: &Path, e: std::io::Error) -> ContainerError {
    ContainerError::Io {
        path: path.to_path_buf(),
        source: crate::io::input::plain_io_error(e),
    }
}

impl SafeTensorsFile {
    /// Opens, maps and validates `path` (see the module docs for the checks).
    pub fn open(path: impl AsRef<Path>) -> Result<Self, ContainerError> {
        let path = path.as_ref().to_path_buf();
        let len = file_len(&path)?;
        if len < 8 {
            return Err(ContainerError::TooShort {
                path,
                len,
                what: "safetensors header length",
            });
        }
        let map = map_file(&path)?;
        if map.starts_with(b"PK\x03\x04") {
            return Err(ContainerError::WrongFormat {
                path,
                expected: "safetensors",
                message: "the file is a zip archive (an .npz?); name it .npz to read it as one"
                    .into(),
            });
        }
        let len = map.len() as u64;
        let mut n8 = [0u8; 8];
        n8.copy_from_slice(map.get(..8).ok_or_else(|| ContainerError::TooShort {
            path: path.clone(),
            len,
            what: "safetensors header length",
        })?);
        let n = u64::from_le_bytes(n8);
        let available = len - 8;
        if (n > available || n > MAX_HEADER_BYTES) && map.get(8) != Some(&b'{') {
            // Not a container whose length field was damaged, but another kind of file.
            let message = if map.starts_with(b"ply") {
                "it is a PLY file (a mesh or cloud?)"
            } else {
                "no JSON header after the 8-byte length"
            };
            return Err(ContainerError::WrongFormat {
                path,
                expected: "safetensors",
                message: message.into(),
            });
        }
        if n > available || n > MAX_HEADER_BYTES {
            return Err(ContainerError::HeaderTooLarge {
                path,
                claimed: n,
                available,
                limit: MAX_HEADER_BYTES,
            });
        }
        let header_end = 8 + n as usize;
        let header = &map[8..header_end];
        let (metadata, tensors, opaque) = parse_header(&path, header, header_end, map.len())?;
        Ok(SafeTensorsFile {
            path,
            map,
            metadata,
            tensors,
            opaque,
        })
    }

    /// The file path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The `__metadata__` map (empty if the header has none).
    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }

    /// Tensor names, sorted.
    pub fn names(&self) -> Vec<&str> {
        self.tensors.keys().map(String::as_str).collect()
    }

    /// A view of tensor `name` into the map, `None` if absent.
    pub fn tensor(&self, name: &str) -> Option<TensorView<'_>> {
        let e = self.tensors.get(name)?;
        let bytes = self.map.get(e.begin..e.end)?;
        Some(TensorView::new(
            e.dtype,
            e.shape.clone(),
            bytes,
            ByteOrder::Little,
        ))
    }
}

impl TensorSource for SafeTensorsFile {
    fn path(&self) -> &Path {
        &self.path
    }
    fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }
    fn names(&self) -> Vec<&str> {
        SafeTensorsFile::names(self)
    }
    fn info(&self, name: &str) -> Option<(Dtype, &[usize])> {
        self.tensors
            .get(name)
            .map(|e| (e.dtype, e.shape.as_slice()))
    }
    fn view(&self, name: &str) -> Result<Option<TensorView<'_>>, ContainerError> {
        Ok(self.tensor(name))
    }
    fn unknown_dtype(&self, name: &str) -> Option<&str> {
        self.opaque.get(name).map(String::as_str)
    }
    fn release(&self, name: &str, row: Option<usize>) -> bool {
        let Some(e) = self.tensors.get(name) else {
            return false;
        };
        match row_range(e.begin, e.end, &e.shape, row) {
            Some((b, end)) => release_map_range(&self.map, b, end),
            None => false,
        }
    }
}

/// Metadata, tensors, and the tensors of unknown dtype (name → dtype string as written).
type ParsedHeader = (
    BTreeMap<String, String>,
    BTreeMap<String, Entry>,
    BTreeMap<String, String>,
);

/// A JSON value whose objects keep every key in the order written, a repeated key included.
/// `serde_json::Value` keeps only the last of two equal keys, so a header that names a tensor
/// twice would be read as the second entry without a word; with this form the parser sees
/// both and refuses the file.
#[derive(Clone, Debug, PartialEq)]
enum Json {
    Null,
    Bool(bool),
    Number(serde_json::Number),
    String(String),
    Array(Vec<Json>),
    Object(Vec<(String, Json)>),
}

impl<'de> serde::Deserialize<'de> for Json {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Json, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = Json;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("a JSON value")
            }
            fn visit_unit<E>(self) -> Result<Json, E> {
                Ok(Json::Null)
            }
            fn visit_bool<E>(self, v: bool) -> Result<Json, E> {
                Ok(Json::Bool(v))
            }
            fn visit_i64<E>(self, v: i64) -> Result<Json, E> {
                Ok(Json::Number(v.into()))
            }
            fn visit_u64<E>(self, v: u64) -> Result<Json, E> {
                Ok(Json::Number(v.into()))
            }
            fn visit_f64<E>(self, v: f64) -> Result<Json, E> {
                // JSON has no NaN or infinity, so `from_f64` always succeeds here.
                Ok(serde_json::Number::from_f64(v).map_or(Json::Null, Json::Number))
            }
            fn visit_str<E>(self, v: &str) -> Result<Json, E> {
                Ok(Json::String(v.to_string()))
            }
            fn visit_string<E>(self, v: String) -> Result<Json, E> {
                Ok(Json::String(v))
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut a: A) -> Result<Json, A::Error> {
                let mut items = Vec::new();
                while let Some(x) = a.next_element()? {
                    items.push(x);
                }
                Ok(Json::Array(items))
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(self, mut a: A) -> Result<Json, A::Error> {
                let mut items = Vec::new();
                while let Some(kv) = a.next_entry()? {
                    items.push(kv);
                }
                Ok(Json::Object(items))
            }
        }
        d.deserialize_any(V)
    }
}

impl Json {
    /// The value of `key` in an object (`None` for other values or a missing key).
    fn get(&self, key: &str) -> Option<&Json> {
        match self {
            Json::Object(items) => items.iter().find(|(k, _)| k == key).map(|(_, v)| v),
            _ => None,
        }
    }
    fn as_str(&self) -> Option<&str> {
        match self {
            Json::String(s) => Some(s),
            _ => None,
        }
    }
    fn as_array(&self) -> Option<&[Json]> {
        match self {
            Json::Array(a) => Some(a),
            _ => None,
        }
    }
    fn as_u64(&self) -> Option<u64> {
        match self {
            Json::Number(n) => n.as_u64(),
            _ => None,
        }
    }
    /// The first key of an object that appears a second time, at any depth.
    fn repeated_key(&self) -> Option<&str> {
        match self {
            Json::Array(a) => a.iter().find_map(Json::repeated_key),
            Json::Object(items) => {
                let mut seen = std::collections::HashSet::new();
                items
                    .iter()
                    .find(|(k, _)| !seen.insert(k.as_str()))
                    .map(|(k, _)| k.as_str())
                    .or_else(|| items.iter().find_map(|(_, v)| v.repeated_key()))
            }
            _ => None,
        }
    }
    /// The value as JSON text (for messages).
    fn text(&self) -> String {
        match self {
            Json::Null => "null".into(),
            Json::Bool(b) => b.to_string(),
            Json::Number(n) => n.to_string(),
            Json::String(s) => serde_json::to_string(s).unwrap_or_default(),
            Json::Array(a) => format!(
                "[{}]",
                a.iter().map(Json::text).collect::<Vec<_>>().join(",")
            ),
            Json::Object(items) => format!(
                "{{{}}}",
                items
                    .iter()
                    .map(|(k, v)| format!(
                        "{}:{}",
                        serde_json::to_string(k).unwrap_or_default(),
                        v.text()
                    ))
                    .collect::<Vec<_>>()
                    .join(",")
            ),
        }
    }
}

/// Checks that the tensors' byte ranges (relative to the data section, each already inside
/// it) tile the data section as the safetensors format requires: no two tensors share a byte,
/// and every byte belongs to a tensor (no hole between tensors, none before the first or after
/// the last). A tensor of zero bytes claims nothing and may sit anywhere. Overlaps are looked
/// for first: a tensor pointed at another's bytes also leaves its own bytes unclaimed, and the
/// overlap is the fault to name.
fn check_layout(
    path: &Path,
    ranges: &mut [(u64, u64, &str)],
    data_len: u64,
) -> Result<(), ContainerError> {
    ranges.sort_unstable();
    let claimed = || ranges.iter().filter(|r| r.1 > r.0);
    // The tensor that reaches furthest so far (ranges by start): one that starts before its
    // end shares bytes with it.
    let mut reach: Option<(u64, u64, &str)> = None;
    for &(begin, end, name) in claimed() {
        if let Some((b0, e0, first)) = reach {
            if begin < e0 {
                return Err(ContainerError::Overlap {
                    path: path.to_path_buf(),
                    tensors: format!("'{first}' and '{name}'"),
                    ranges: format!("{b0}..{e0} and {begin}..{end}"),
                });
            }
        }
        reach = Some((begin, end, name));
    }
    // No overlap: consecutive ranges must touch, from byte 0 to the end.
    let mut pos = 0;
    let mut prev: Option<&str> = None;
    for &(begin, end, name) in claimed() {
        if begin > pos {
            return Err(ContainerError::Unclaimed {
                path: path.to_path_buf(),
                begin: pos,
                end: begin,
                place: match prev {
                    Some(prev) => format!("between tensors '{prev}' and '{name}'"),
                    None => format!("before the first tensor '{name}'"),
                },
            });
        }
        pos = end;
        prev = Some(name);
    }
    if pos < data_len {
        return Err(ContainerError::Unclaimed {
            path: path.to_path_buf(),
            begin: pos,
            end: data_len,
            place: match prev {
                Some(last) => format!("after the last tensor '{last}'"),
                None => "of a file whose header declares no tensor data".to_string(),
            },
        });
    }
    Ok(())
}

fn parse_header(
    path: &Path,
    header: &[u8],
    data_start: usize,
    file_len: usize,
) -> Result<ParsedHeader, ContainerError> {
    let bad = |message: String| ContainerError::BadHeader {
        path: path.to_path_buf(),
        message,
    };
    let text = std::str::from_utf8(header).map_err(|e| bad(format!("not UTF-8: {e}")))?;
    let value: Json = serde_json::from_str(text).map_err(|e| bad(format!("invalid JSON: {e}")))?;
    let Json::Object(obj) = value else {
        return Err(bad("the header is not a JSON object".into()));
    };
    // A name given twice: serde_json (and the reference library) would keep the last entry.
    let mut seen = std::collections::HashSet::new();
    if let Some((name, _)) = obj.iter().find(|(k, _)| !seen.insert(k.as_str())) {
        return Err(if name == "__metadata__" {
            bad("'__metadata__' appears twice (duplicate JSON key)".into())
        } else {
            ContainerError::BadTensor {
                path: path.to_path_buf(),
                tensor: name.clone(),
                message: "appears twice in the header (duplicate JSON key)".into(),
            }
        });
    }
    let data_len = (file_len - data_start) as u64;
    let mut metadata = BTreeMap::new();
    let mut tensors = BTreeMap::new();
    let mut opaque = BTreeMap::new();
    let mut ranges: Vec<(u64, u64, String)> = Vec::with_capacity(obj.len());
    for (name, v) in obj {
        if name == "__metadata__" {
            let Json::Object(m) = v else {
                return Err(bad("'__metadata__' is not an object".into()));
            };
            for (k, v) in m {
                match v {
                    Json::String(s) => {
                        if metadata.insert(k.clone(), s).is_some() {
                            return Err(bad(format!(
                                "'__metadata__' key '{k}' appears twice (duplicate JSON key)"
                            )));
                        }
                    }
                    other => {
                        return Err(bad(format!(
                            "'__metadata__' value of '{k}' is not a string: {}",
                            other.text()
                        )))
                    }
                }
            }
            continue;
        }
        let bad_t = |message: String| ContainerError::BadTensor {
            path: path.to_path_buf(),
            tensor: name.clone(),
            message,
        };
        if !matches!(v, Json::Object(_)) {
            return Err(bad_t("header entry is not an object".into()));
        }
        if let Some(k) = v.repeated_key() {
            return Err(bad_t(format!(
                "header entry has '{k}' twice (duplicate JSON key)"
            )));
        }
        let dtype_s = v
            .get("dtype")
            .and_then(Json::as_str)
            .ok_or_else(|| bad_t("missing or non-string 'dtype'".into()))?;
        let dtype = Dtype::from_name(dtype_s);
        let shape = v
            .get("shape")
            .and_then(Json::as_array)
            .ok_or_else(|| bad_t("missing or non-array 'shape'".into()))?
            .iter()
            .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
            .collect::<Option<Vec<usize>>>()
            .ok_or_else(|| bad_t("'shape' has a non-integer or negative entry".into()))?;
        let offs = v
            .get("data_offsets")
            .and_then(Json::as_array)
            .ok_or_else(|| bad_t("missing or non-array 'data_offsets'".into()))?;
        let (begin, end) = match offs {
            [a, b] => match (a.as_u64(), b.as_u64()) {
                (Some(a), Some(b)) => (a, b),
                _ => return Err(bad_t("'data_offsets' entries are not integers".into())),
            },
            _ => return Err(bad_t("'data_offsets' does not have two entries".into())),
        };
        if begin > end || end > data_len {
            return Err(ContainerError::DataOutOfRange {
                path: path.to_path_buf(),
                tensor: name.clone(),
                begin,
                end,
                available: data_len,
            });
        }
        // A dtype this crate does not know (F8_E4M3, C64, …): kept as opaque, so that an
        // extra tensor a reader never asks for does not make the file unreadable; asking for
        // it gives `UnknownDtype` (see `TensorSource::unknown_dtype`). Its bytes still count
        // in the layout check.
        let Some(dtype) = dtype else {
            opaque.insert(name.clone(), dtype_s.to_string());
            ranges.push((begin, end, name));
            continue;
        };
        let expected = checked_nbytes(&shape, dtype.size());
        if expected != Some(end - begin) {
            return Err(ContainerError::SizeMismatch {
                path: path.to_path_buf(),
                tensor: name.clone(),
                shape,
                dtype,
                expected: expected.unwrap_or(u64::MAX),
                actual: end - begin,
            });
        }
        // Both fit in usize: end ≤ data_len ≤ file length.
        let entry = Entry {
            dtype,
            shape,
            begin: data_start + begin as usize,
            end: data_start + end as usize,
        };
        tensors.insert(name.clone(), entry);
        ranges.push((begin, end, name));
    }
    let mut by_offset: Vec<(u64, u64, &str)> = ranges
        .iter()
        .map(|(b, e, n)| (*b, *e, n.as_str()))
        .collect();
    check_layout(path, &mut by_offset, data_len)?;
    Ok((metadata, tensors, opaque))
}

/// Name, dtype and shape of a tensor to be written.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorSpec {
    /// Tensor name.
    pub name: String,
    /// Element type on disk.
    pub dtype: Dtype,
    /// Shape (row-major).
    pub shape: Vec<usize>,
}

impl TensorSpec {
    /// Convenience constructor.
    pub fn new(name: impl Into<String>, dtype: Dtype, shape: &[usize]) -> Self {
        TensorSpec {
            name: name.into(),
            dtype,
            shape: shape.to_vec(),
        }
    }

    /// Number of elements (`None` on overflow).
    pub fn numel(&self) -> Option<usize> {
        self.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d))
    }

    /// Size in bytes (`None` on overflow).
    pub fn nbytes(&self) -> Option<u64> {
        checked_nbytes(&self.shape, self.dtype.size())
    }
}

/// Where a writer's fill callback sends the data of one tensor, element by element in
/// row-major order, in any number of calls. Values are converted to the tensor's dtype
/// (floats round to nearest; integers are range-checked) and written little-endian.
pub struct TensorSink<'w> {
    out: &'w mut dyn Write,
    path: &'w Path,
    spec: &'w TensorSpec,
    written: u64,
    expected: u64,
    buf: Vec<u8>,
}

const SINK_CHUNK: usize = 1 << 16;

impl<'w> TensorSink<'w> {
    pub(crate) fn new(out: &'w mut dyn Write, path: &'w Path, spec: &'w TensorSpec) -> Self {
        TensorSink {
            out,
            path,
            spec,
            written: 0,
            expected: spec.nbytes().unwrap_or(u64::MAX),
            buf: Vec::new(),
        }
    }

    /// The tensor being written.
    pub fn spec(&self) -> &TensorSpec {
        self.spec
    }

    fn err(&self, message: String) -> ContainerError {
        ContainerError::Write {
            path: self.path.to_path_buf(),
            tensor: self.spec.name.clone(),
            message,
        }
    }

    fn flush_buf(&mut self) -> Result<(), ContainerError> {
        let n = self.buf.len() as u64;
        if self.written + n > self.expected {
            return Err(self.err(format!(
                "more data than the {} bytes of shape {:?}",
                self.expected, self.spec.shape
            )));
        }
        self.out
            .write_all(&self.buf)
            .map_err(|e| ContainerError::Io {
                path: self.path.to_path_buf(),
                source: e,
            })?;
        self.written += n;
        self.buf.clear();
        Ok(())
    }

    /// Writes raw bytes, already in the tensor's dtype and little-endian.
    pub fn write_raw(&mut self, bytes: &[u8]) -> Result<(), ContainerError> {
        for chunk in bytes.chunks(SINK_CHUNK) {
            self.buf.extend_from_slice(chunk);
            self.flush_buf()?;
        }
        Ok(())
    }

    /// Writes floating-point values (tensor dtype must be F16, BF16, F32 or F64).
    pub fn write_f32s(&mut self, values: &[f32]) -> Result<(), ContainerError> {
        let dtype = self.spec.dtype;
        for chunk in values.chunks(SINK_CHUNK / 8) {
            match dtype {
                Dtype::F32 => chunk
                    .iter()
                    .for_each(|v| self.buf.extend_from_slice(&v.to_le_bytes())),
                Dtype::F64 => chunk
                    .iter()
                    .for_each(|v| self.buf.extend_from_slice(&f64::from(*v).to_le_bytes())),
                Dtype::F16 => chunk.iter().for_each(|v| {
                    self.buf
                        .extend_from_slice(&f16::from_f32(*v).to_bits().to_le_bytes())
                }),
                Dtype::BF16 => chunk.iter().for_each(|v| {
                    self.buf
                        .extend_from_slice(&bf16::from_f32(*v).to_bits().to_le_bytes())
                }),
                other => return Err(self.err(format!("cannot write floats as {other}"))),
            }
            self.flush_buf()?;
        }
        Ok(())
    }

    /// Writes floating-point values (tensor dtype must be F16, BF16, F32 or F64).
    pub fn write_f64s(&mut self, values: &[f64]) -> Result<(), ContainerError> {
        let dtype = self.spec.dtype;
        for chunk in values.chunks(SINK_CHUNK / 8) {
            match dtype {
                Dtype::F64 => chunk
                    .iter()
                    .for_each(|v| self.buf.extend_from_slice(&v.to_le_bytes())),
                Dtype::F32 => chunk
                    .iter()
                    .for_each(|v| self.buf.extend_from_slice(&(*v as f32).to_le_bytes())),
                Dtype::F16 => chunk.iter().for_each(|v| {
                    self.buf
                        .extend_from_slice(&f16::from_f64(*v).to_bits().to_le_bytes())
                }),
                Dtype::BF16 => chunk.iter().for_each(|v| {
                    self.buf
                        .extend_from_slice(&bf16::from_f64(*v).to_bits().to_le_bytes())
                }),
                other => return Err(self.err(format!("cannot write floats as {other}"))),
            }
            self.flush_buf()?;
        }
        Ok(())
    }

    /// Writes integer values (tensor dtype must be an integer type or BOOL; each value is
    /// checked against the dtype's range).
    pub fn write_i64s(&mut self, values: &[i64]) -> Result<(), ContainerError> {
        let dtype = self.spec.dtype;
        for chunk in values.chunks(SINK_CHUNK / 8) {
            for &v in chunk {
                let ok = match dtype {
                    Dtype::Bool => (0..=1)
                        .contains(&v)
                        .then(|| self.buf.push(v as u8))
                        .is_some(),
                    Dtype::U8 => u8::try_from(v).map(|x| self.buf.push(x)).is_ok(),
                    Dtype::I8 => i8::try_from(v)
                        .map(|x| self.buf.extend_from_slice(&x.to_le_bytes()))
                        .is_ok(),
                    Dtype::U16 => u16::try_from(v)
                        .map(|x| self.buf.extend_from_slice(&x.to_le_bytes()))
                        .is_ok(),
                    Dtype::I16 => i16::try_from(v)
                        .map(|x| self.buf.extend_from_slice(&x.to_le_bytes()))
                        .is_ok(),
                    Dtype::U32 => u32::try_from(v)
                        .map(|x| self.buf.extend_from_slice(&x.to_le_bytes()))
                        .is_ok(),
                    Dtype::I32 => i32::try_from(v)
                        .map(|x| self.buf.extend_from_slice(&x.to_le_bytes()))
                        .is_ok(),
                    Dtype::U64 => u64::try_from(v)
                        .map(|x| self.buf.extend_from_slice(&x.to_le_bytes()))
                        .is_ok(),
                    Dtype::I64 => {
                        self.buf.extend_from_slice(&v.to_le_bytes());
                        true
                    }
                    other => return Err(self.err(format!("cannot write integers as {other}"))),
                };
                if !ok {
                    return Err(self.err(format!("value {v} does not fit in {dtype}")));
                }
            }
            self.flush_buf()?;
        }
        Ok(())
    }

    /// Checks that exactly the tensor's byte count was written.
    pub(crate) fn finish(mut self) -> Result<(), ContainerError> {
        self.flush_buf()?;
        if self.written != self.expected {
            return Err(self.err(format!(
                "{} bytes written but shape {:?} of {} needs {}",
                self.written, self.spec.shape, self.spec.dtype, self.expected
            )));
        }
        Ok(())
    }
}

/// Runs `write_atomic`, keeping a typed error raised inside the callback (the callback's own
/// error type `E` is carried out of the crate-level `Result` through a side slot).
pub(crate) fn write_atomic_typed<E, F>(path: &Path, write: F) -> Result<(), E>
where
    E: From<ContainerError>,
    F: FnOnce(&mut std::io::BufWriter<File>) -> Result<(), E>,
{
    let mut slot: Option<E> = None;
    let r = crate::io::atomic::write_atomic(path, |w| match write(w) {
        Ok(()) => Ok(()),
        Err(e) => {
            slot = Some(e);
            Err(crate::Error::Invalid("typed error".into()))
        }
    });
    match (r, slot) {
        (_, Some(e)) => Err(e),
        (Ok(()), None) => Ok(()),
        (Err(crate::Error::Io { path, source }), None) => {
            Err(ContainerError::Io { path, source }.into())
        }
        (Err(other), None) => Err(ContainerError::Write {
            path: path.to_path_buf(),
            tensor: String::new(),
            message: other.to_string(),
        }
        .into()),
    }
}

/// Writes a safetensors file: header (metadata + tensor specs, in the order given) and then
/// each tensor's data, pulled from a callback.
#[derive(Clone, Debug)]
pub struct SafeTensorsWriter {
    metadata: BTreeMap<String, String>,
    specs: Vec<TensorSpec>,
}

impl SafeTensorsWriter {
    /// A writer for `specs` (names must be unique and not `__metadata__`).
    pub fn new(metadata: BTreeMap<String, String>, specs: Vec<TensorSpec>) -> Self {
        SafeTensorsWriter { metadata, specs }
    }

    /// The tensors, in file order.
    pub fn specs(&self) -> &[TensorSpec] {
        &self.specs
    }

    /// The header bytes: 8-byte length + JSON padded with spaces to a multiple of 8.
    ///
    /// JSON layout (deterministic): `__metadata__` first (keys sorted), then the tensors in
    /// the given order with consecutive `data_offsets`.
    pub fn header_bytes(&self, path: &Path) -> Result<Vec<u8>, ContainerError> {
        let err = |tensor: &str, message: String| ContainerError::Write {
            path: path.to_path_buf(),
            tensor: tensor.to_string(),
            message,
        };
        let mut seen = std::collections::BTreeSet::new();
        let mut json = String::from("{");
        let mut first = true;
        if !self.metadata.is_empty() {
            let m = serde_json::to_string(&self.metadata)
                .map_err(|e| err("__metadata__", e.to_string()))?;
            json.push_str("\"__metadata__\":");
            json.push_str(&m);
            first = false;
        }
        let mut offset: u64 = 0;
        for s in &self.specs {
            if s.name == "__metadata__" || !seen.insert(s.name.as_str()) {
                return Err(err(&s.name, "duplicate or reserved tensor name".into()));
            }
            let nb = s
                .nbytes()
                .ok_or_else(|| err(&s.name, "byte size overflows".into()))?;
            let end = offset
                .checked_add(nb)
                .ok_or_else(|| err(&s.name, "file size overflows".into()))?;
            if !first {
                json.push(',');
            }
            first = false;
            let name = serde_json::to_string(&s.name).map_err(|e| err(&s.name, e.to_string()))?;
            let shape: Vec<String> = s.shape.iter().map(|d| d.to_string()).collect();
            json.push_str(&format!(
                "{name}:{{\"dtype\":\"{}\",\"shape\":[{}],\"data_offsets\":[{offset},{end}]}}",
                s.dtype.name(),
                shape.join(",")
            ));
            offset = end;
        }
        json.push('}');
        while json.len() % 8 != 0 {
            json.push(' ');
        }
        let mut out = Vec::with_capacity(8 + json.len());
        out.extend_from_slice(&(json.len() as u64).to_le_bytes());
        out.extend_from_slice(json.as_bytes());
        Ok(out)
    }

    /// Writes the file atomically. `fill(i, sink)` must write exactly the data of
    /// `specs[i]` (row-major) to the sink; it is called once per tensor, in order, so a large
    /// tensor can be produced chunk by chunk without being held whole.
    pub fn write<E, F>(&self, path: &Path, mut fill: F) -> Result<(), E>
    where
        E: From<ContainerError>,
        F: FnMut(usize, &mut TensorSink<'_>) -> Result<(), E>,
    {
        let header = self.header_bytes(path)?;
        write_atomic_typed(path, |w| {
            w.write_all(&header).map_err(|e| ContainerError::Io {
                path: path.to_path_buf(),
                source: e,
            })?;
            for (i, spec) in self.specs.iter().enumerate() {
                let mut sink = TensorSink::new(w, path, spec);
                fill(i, &mut sink)?;
                sink.finish()?;
            }
            Ok(())
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_bytes(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    }

    fn raw_file(header: &str, data: &[u8]) -> Vec<u8> {
        let mut v = (header.len() as u64).to_le_bytes().to_vec();
        v.extend_from_slice(header.as_bytes());
        v.extend_from_slice(data);
        v
    }

    #[test]
    fn hand_crafted_file_reads_and_converts() {
        let dir = tempfile::tempdir().unwrap();
        let mut data = Vec::new();
        for v in [1.5f32, -2.0, 3.25, 4.0, 5.0, 6.5] {
            data.extend_from_slice(&v.to_le_bytes());
        }
        for v in [7i32, -8] {
            data.extend_from_slice(&v.to_le_bytes());
        }
        for v in [0.5f32, 2.0] {
            data.extend_from_slice(&f16::from_f32(v).to_bits().to_le_bytes());
        }
        let header = r#"{"a":{"dtype":"F32","shape":[2,3],"data_offsets":[0,24]},"b":{"dtype":"I32","shape":[2],"data_offsets":[24,32]},"h":{"dtype":"F16","shape":[2],"data_offsets":[32,36]},"__metadata__":{"k":"v"}}"#;
        let p = write_bytes(dir.path(), "x.safetensors", &raw_file(header, &data));
        let f = SafeTensorsFile::open(&p).unwrap();
        assert_eq!(f.names(), vec!["a", "b", "h"]);
        assert_eq!(f.metadata().get("k").map(String::as_str), Some("v"));
        let a = f.tensor("a").unwrap();
        assert_eq!(a.shape(), &[2, 3]);
        assert_eq!(a.to_f32_vec(), vec![1.5, -2.0, 3.25, 4.0, 5.0, 6.5]);
        assert_eq!(a.slice_first_axis(1).unwrap(), vec![4.0, 5.0, 6.5]);
        assert!(a.slice_first_axis(2).is_none());
        assert_eq!(a.to_i64_vec(), None);
        let b = f.tensor("b").unwrap();
        assert_eq!(b.to_i64_vec().unwrap(), vec![7, -8]);
        assert_eq!(b.to_f64_vec(), vec![7.0, -8.0]);
        assert_eq!(f.tensor("h").unwrap().to_f64_vec(), vec![0.5, 2.0]);
        assert!(f.tensor("zz").is_none());
    }

    #[test]
    fn tensors_of_unknown_dtype_are_kept_opaque() {
        let dir = tempfile::tempdir().unwrap();
        let mut data = Vec::new();
        for v in [1.5f32, -2.0] {
            data.extend_from_slice(&v.to_le_bytes());
        }
        data.extend_from_slice(&[0x38, 0x40, 0x44, 0x48]);
        let header = r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"fp8":{"dtype":"F8_E4M3","shape":[4],"data_offsets":[8,12]}}"#;
        let p = write_bytes(dir.path(), "x.safetensors", &raw_file(header, &data));
        let f = SafeTensorsFile::open(&p).unwrap();
        assert_eq!(f.names(), vec!["a"]);
        assert_eq!(f.tensor("a").unwrap().to_f32_vec(), vec![1.5, -2.0]);
        assert!(f.info("fp8").is_none());
        assert_eq!(f.unknown_dtype("fp8"), Some("F8_E4M3"));
        assert_eq!(f.unknown_dtype("a"), None);
        // Its offsets are still checked against the data section.
        let header = r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"fp8":{"dtype":"F8_E4M3","shape":[4],"data_offsets":[8,20]}}"#;
        let p = write_bytes(dir.path(), "y.safetensors", &raw_file(header, &data));
        assert!(matches!(
            SafeTensorsFile::open(&p),
            Err(ContainerError::DataOutOfRange { ref tensor, .. }) if tensor == "fp8"
        ));
    }

    #[test]
    fn rejects_structural_faults() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        // A zip (an .npz) under a .safetensors name: said so, not "header claims … bytes".
        let p = write_bytes(d, "zip.safetensors", b"PK\x03\x04\x14\0\0\0\0\0abcdefgh");
        let e = SafeTensorsFile::open(&p).unwrap_err().to_string();
        assert!(
            e.contains("zip archive") && e.contains("zip.safetensors"),
            "{e}"
        );
        // Empty and truncated length field.
        let p = write_bytes(d, "empty.safetensors", b"");
        let e = SafeTensorsFile::open(&p).unwrap_err().to_string();
        assert!(
            e.starts_with(&p.display().to_string()) && e.contains("0 bytes"),
            "{e}"
        );
        let p = write_bytes(d, "short.safetensors", b"\x05\0\0");
        assert!(matches!(
            SafeTensorsFile::open(&p),
            Err(ContainerError::TooShort { len: 3, .. })
        ));
        // Header length beyond the file.
        let mut bytes = raw_file("{}", b"");
        bytes[..8].copy_from_slice(&1000u64.to_le_bytes());
        let p = write_bytes(d, "long.safetensors", &bytes);
        let e = SafeTensorsFile::open(&p).unwrap_err();
        assert!(
            matches!(
                e,
                ContainerError::HeaderTooLarge {
                    claimed: 1000,
                    available: 2,
                    ..
                }
            ),
            "{e}"
        );
        // Huge header length (would be an absurd allocation).
        bytes[..8].copy_from_slice(&u64::MAX.to_le_bytes());
        let p = write_bytes(d, "huge.safetensors", &bytes);
        assert!(matches!(
            SafeTensorsFile::open(&p),
            Err(ContainerError::HeaderTooLarge { .. })
        ));
        // A PLY file where a container is expected: named as such.
        let p = write_bytes(
            d,
            "mesh.safetensors",
            b"ply\nformat binary_little_endian 1.0\n",
        );
        let e = SafeTensorsFile::open(&p).unwrap_err().to_string();
        assert!(
            e.contains("PLY file") && e.contains("mesh.safetensors"),
            "{e}"
        );
        // Not JSON (a zip file): named as such.
        let p = write_bytes(d, "zip2.safetensors", b"PK\x03\x04\x14\0\0\0\0\0\0\0\0\0");
        assert!(matches!(
            SafeTensorsFile::open(&p),
            Err(ContainerError::WrongFormat { .. })
        ));
        let p = write_bytes(d, "nojson.safetensors", &raw_file("{not json", b""));
        assert!(matches!(
            SafeTensorsFile::open(&p),
            Err(ContainerError::BadHeader { .. })
        ));
        // An unknown dtype is not a structural fault: the tensor is kept opaque
        // (`tensors_of_unknown_dtype_are_kept_opaque`).
        let h = r#"{"t":{"dtype":"F8_E4M3","shape":[1],"data_offsets":[0,1]}}"#;
        let p = write_bytes(d, "dt.safetensors", &raw_file(h, &[0]));
        let f = SafeTensorsFile::open(&p).unwrap();
        assert_eq!(f.unknown_dtype("t"), Some("F8_E4M3"));
        // Data beyond the file (truncated data section).
        let h = r#"{"t":{"dtype":"F32","shape":[4],"data_offsets":[0,16]}}"#;
        let p = write_bytes(d, "trunc.safetensors", &raw_file(h, &[0; 12]));
        let e = SafeTensorsFile::open(&p).unwrap_err();
        assert!(
            matches!(
                e,
                ContainerError::DataOutOfRange {
                    end: 16,
                    available: 12,
                    ..
                }
            ),
            "{e}"
        );
        // Byte count disagrees with shape.
        let h = r#"{"t":{"dtype":"F32","shape":[3],"data_offsets":[0,16]}}"#;
        let p = write_bytes(d, "size.safetensors", &raw_file(h, &[0; 16]));
        assert!(matches!(
            SafeTensorsFile::open(&p),
            Err(ContainerError::SizeMismatch {
                expected: 12,
                actual: 16,
                ..
            })
        ));
        // Overflowing shape product.
        let h = r#"{"t":{"dtype":"F64","shape":[4294967296,4294967296],"data_offsets":[0,8]}}"#;
        let p = write_bytes(d, "ovf.safetensors", &raw_file(h, &[0; 8]));
        assert!(matches!(
            SafeTensorsFile::open(&p),
            Err(ContainerError::SizeMismatch { .. })
        ));
        // Non-string metadata value.
        let p = write_bytes(
            d,
            "meta.safetensors",
            &raw_file(r#"{"__metadata__":{"version":1}}"#, b""),
        );
        assert!(matches!(
            SafeTensorsFile::open(&p),
            Err(ContainerError::BadHeader { .. })
        ));
    }

    #[test]
    fn a_name_given_twice_in_the_header_is_refused() {
        // serde_json alone keeps the last of two equal keys: an invalid first `poses` entry
        // would be ignored and the second one read (review F10).
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let data = [0u8; 8];
        let open = |name: &str, header: &str| {
            let p = write_bytes(d, name, &raw_file(header, &data));
            let e = SafeTensorsFile::open(&p).unwrap_err().to_string();
            (p, e)
        };
        let (p, e) = open(
            "dup.safetensors",
            r#"{"poses":{"dtype":"I32","shape":[2],"data_offsets":[0,8]},"poses":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}"#,
        );
        assert_eq!(
            e,
            format!(
                "{}: tensor 'poses': appears twice in the header (duplicate JSON key)",
                p.display()
            )
        );
        let (p, e) = open(
            "dupmeta.safetensors",
            r#"{"__metadata__":{"version":"1"},"t":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"__metadata__":{"version":"2"}}"#,
        );
        assert_eq!(
            e,
            format!(
                "{}: malformed header: '__metadata__' appears twice (duplicate JSON key)",
                p.display()
            )
        );
        let (_, e) = open(
            "dupkey.safetensors",
            r#"{"__metadata__":{"version":"2","version":"1"},"t":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}"#,
        );
        assert!(
            e.ends_with("'__metadata__' key 'version' appears twice (duplicate JSON key)"),
            "{e}"
        );
        let (_, e) = open(
            "dupfield.safetensors",
            r#"{"t":{"dtype":"I32","dtype":"F32","shape":[2],"data_offsets":[0,8]}}"#,
        );
        assert!(
            e.ends_with("tensor 't': header entry has 'dtype' twice (duplicate JSON key)"),
            "{e}"
        );
        // Equal once the escapes are decoded (what a reader compares).
        let (_, e) = open(
            "dupescape.safetensors",
            r#"{"t":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},"\u0074":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}}"#,
        );
        assert!(
            e.ends_with("tensor 't': appears twice in the header (duplicate JSON key)"),
            "{e}"
        );
        // Distinct names (one a prefix of another, written with an escape) are fine.
        let p = write_bytes(
            d,
            "ok.safetensors",
            &raw_file(
                r#"{"t":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},"t\u0031":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}}"#,
                &data,
            ),
        );
        assert_eq!(SafeTensorsFile::open(&p).unwrap().names(), vec!["t", "t1"]);
    }

    #[test]
    fn the_tensors_must_tile_the_data_section() {
        // The safetensors format: each tensor has bytes of its own and every byte of the data
        // section belongs to one. Overlaps (review F10: `disps` read from `damping`'s bytes),
        // holes and trailing bytes are refused, naming the tensors around the fault.
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let t = |name: &str, dtype: &str, n: usize, b: usize| {
            format!(
                r#""{name}":{{"dtype":"{dtype}","shape":[{n}],"data_offsets":[{b},{}]}}"#,
                b + 4 * n
            )
        };
        let open = |file: &str, entries: &[String], data_len: usize| {
            let header = format!("{{{}}}", entries.join(","));
            let p = write_bytes(d, file, &raw_file(&header, &vec![0u8; data_len]));
            SafeTensorsFile::open(&p).map_err(|e| (p, e.to_string()))
        };
        let (p, e) = open(
            "overlap.safetensors",
            &[t("damping", "F32", 4, 0), t("disps", "F32", 4, 8)],
            24,
        )
        .unwrap_err();
        assert_eq!(
            e,
            format!(
                "{}: tensors 'damping' and 'disps' overlap: data bytes 0..16 and 8..24 (in the safetensors format each tensor has bytes of its own)",
                p.display()
            )
        );
        // Review F10's file: `disps` pointed at `damping`'s bytes, which also leaves its own
        // bytes unclaimed; the overlap is what is named.
        let (_, e) = open(
            "pointed.safetensors",
            &[
                t("poses", "F32", 2, 0),
                t("disps", "F32", 2, 16),
                t("damping", "F32", 2, 16),
            ],
            24,
        )
        .unwrap_err();
        assert!(
            e.contains("tensors 'damping' and 'disps' overlap: data bytes 16..24 and 16..24"),
            "{e}"
        );
        // The same bytes twice, and a tensor inside another (listed in either order).
        let (_, e) = open(
            "same.safetensors",
            &[t("jj", "I32", 2, 0), t("ii", "I32", 2, 0)],
            8,
        )
        .unwrap_err();
        assert!(e.contains("tensors 'ii' and 'jj' overlap"), "{e}");
        let (_, e) = open(
            "inside.safetensors",
            &[t("small", "F32", 1, 4), t("big", "F32", 4, 0)],
            16,
        )
        .unwrap_err();
        assert!(
            e.contains("tensors 'big' and 'small' overlap: data bytes 0..16 and 4..8"),
            "{e}"
        );
        // A tensor of unknown dtype still claims its bytes.
        let (_, e) = open(
            "opaque.safetensors",
            &[t("a", "F32", 2, 0), t("fp8", "F8_E4M3", 1, 4)],
            8,
        )
        .unwrap_err();
        assert!(e.contains("tensors 'a' and 'fp8' overlap"), "{e}");
        let (p, e) = open(
            "hole.safetensors",
            &[t("a", "F32", 1, 0), t("b", "F32", 1, 8)],
            12,
        )
        .unwrap_err();
        assert_eq!(
            e,
            format!(
                "{}: data bytes 4..8 between tensors 'a' and 'b' belong to no tensor (the safetensors format allows no holes or trailing bytes)",
                p.display()
            )
        );
        let (_, e) = open("before.safetensors", &[t("a", "F32", 1, 4)], 8).unwrap_err();
        assert!(
            e.contains("data bytes 0..4 before the first tensor 'a' belong to no tensor"),
            "{e}"
        );
        let (_, e) = open("trailing.safetensors", &[t("a", "F32", 1, 0)], 11).unwrap_err();
        assert!(
            e.contains("data bytes 4..11 after the last tensor 'a' belong to no tensor"),
            "{e}"
        );
        let (_, e) = open("none.safetensors", &[], 3).unwrap_err();
        assert!(
            e.contains("data bytes 0..3 of a file whose header declares no tensor data"),
            "{e}"
        );
        // Accepted: contiguous tensors in any header order, a zero-byte tensor anywhere (it
        // claims no byte), an empty data section, and a header padded with spaces (as the
        // reference library and the DROID exporter write it).
        let f = open(
            "ok.safetensors",
            &[
                t("b", "F32", 2, 4),
                t("z", "F32", 0, 6),
                t("a", "F32", 1, 0),
            ],
            12,
        )
        .unwrap();
        assert_eq!(f.names(), vec!["a", "b", "z"]);
        assert!(open("empty.safetensors", &[], 0).is_ok());
        let padded = format!("{{{}}}{}", t("a", "F32", 1, 0), " ".repeat(13));
        let p = write_bytes(d, "padded.safetensors", &raw_file(&padded, &[0; 4]));
        assert!(SafeTensorsFile::open(&p).is_ok());
    }

    #[test]
    fn another_kind_of_file_is_named_in_one_phrase() {
        let dir = tempfile::tempdir().unwrap();
        let p = write_bytes(dir.path(), "x.safetensors", b"hello world, not tensors");
        assert_eq!(
            SafeTensorsFile::open(&p).unwrap_err().to_string(),
            format!(
                "{}: not a safetensors file: no JSON header after the 8-byte length",
                p.display()
            )
        );
        let p = write_bytes(dir.path(), "m.safetensors", b"ply\nformat ascii 1.0\n");
        assert_eq!(
            SafeTensorsFile::open(&p).unwrap_err().to_string(),
            format!(
                "{}: not a safetensors file: it is a PLY file (a mesh or cloud?)",
                p.display()
            )
        );
        // Missing file and folder: said in words, not as an OS error number.
        let absent = dir.path().join("absent.safetensors");
        let e = SafeTensorsFile::open(&absent).unwrap_err();
        assert_eq!(e.to_string(), format!("{}: not found", absent.display()));
        assert!(
            matches!(e, ContainerError::Io { ref source, .. } if source.kind() == std::io::ErrorKind::NotFound)
        );
        assert_eq!(
            SafeTensorsFile::open(dir.path()).unwrap_err().to_string(),
            format!("{}: is a folder, expected a file", dir.path().display())
        );
        // A FIFO or a device is refused by its kind before it is opened or mapped (a FIFO
        // read as 0 bytes long used to be called too short; /dev/zero could not be mapped).
        assert_eq!(
            SafeTensorsFile::open("/dev/zero").unwrap_err().to_string(),
            "/dev/zero: not a regular file (a character device)"
        );
    }

    #[test]
    fn writer_round_trip_streams_and_pads() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("w.safetensors");
        let mut meta = BTreeMap::new();
        meta.insert("format".to_string(), "x".to_string());
        let specs = vec![
            TensorSpec::new("big", Dtype::F16, &[3, 2, 2]),
            TensorSpec::new("idx", Dtype::I32, &[3]),
            TensorSpec::new("d", Dtype::F64, &[2]),
        ];
        let w = SafeTensorsWriter::new(meta.clone(), specs);
        let r: Result<(), ContainerError> = w.write(&p, |i, sink| match i {
            0 => {
                for k in 0..3 {
                    let row: Vec<f32> = (0..4).map(|j| (k * 4 + j) as f32 * 0.5).collect();
                    sink.write_f32s(&row)?;
                }
                Ok(())
            }
            1 => sink.write_i64s(&[1, -2, 3]),
            _ => sink.write_f64s(&[0.1, 1e300]),
        });
        r.unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap());
        assert_eq!(n % 8, 0);
        let f = SafeTensorsFile::open(&p).unwrap();
        assert_eq!(f.metadata(), &meta);
        let big = f.tensor("big").unwrap();
        assert_eq!(big.slice_first_axis(2).unwrap(), vec![4.0, 4.5, 5.0, 5.5]);
        assert_eq!(
            f.tensor("idx").unwrap().to_i64_vec().unwrap(),
            vec![1, -2, 3]
        );
        assert_eq!(f.tensor("d").unwrap().to_f64_vec(), vec![0.1, 1e300]);
        // Deterministic output.
        let p2 = dir.path().join("w2.safetensors");
        let r: Result<(), ContainerError> = w.write(&p2, |i, sink| match i {
            0 => sink.write_f32s(&(0..12).map(|j| j as f32 * 0.5).collect::<Vec<_>>()),
            1 => sink.write_i64s(&[1, -2, 3]),
            _ => sink.write_f64s(&[0.1, 1e300]),
        });
        r.unwrap();
        assert_eq!(std::fs::read(&p2).unwrap(), bytes);
    }

    #[test]
    fn writer_rejects_wrong_amounts_and_keeps_old_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("w.safetensors");
        std::fs::write(&p, b"old").unwrap();
        let w = SafeTensorsWriter::new(
            BTreeMap::new(),
            vec![TensorSpec::new("t", Dtype::F32, &[2])],
        );
        let e = w
            .write(&p, |_, s| s.write_f32s(&[1.0]))
            .map_err(|e: ContainerError| e.to_string())
            .unwrap_err();
        assert!(e.contains("'t'") && e.contains("4 bytes written"), "{e}");
        let e: ContainerError = w.write(&p, |_, s| s.write_f32s(&[1.0; 3])).unwrap_err();
        assert!(e.to_string().contains("more data"), "{e}");
        let e: ContainerError = w.write(&p, |_, s| s.write_i64s(&[1, 2])).unwrap_err();
        assert!(e.to_string().contains("cannot write integers"), "{e}");
        assert_eq!(std::fs::read(&p).unwrap(), b"old");
        let dup = SafeTensorsWriter::new(
            BTreeMap::new(),
            vec![
                TensorSpec::new("t", Dtype::F32, &[1]),
                TensorSpec::new("t", Dtype::F32, &[1]),
            ],
        );
        assert!(dup.header_bytes(&p).is_err());
    }

    #[test]
    fn big_endian_views_decode() {
        let bytes: Vec<u8> = [1.5f32, -3.0]
            .iter()
            .flat_map(|v| v.to_be_bytes())
            .collect();
        let v = TensorView::new(Dtype::F32, vec![2], &bytes, ByteOrder::Big);
        assert_eq!(v.to_f32_vec(), vec![1.5, -3.0]);
        let bytes: Vec<u8> = [-5i64, 9].iter().flat_map(|v| v.to_be_bytes()).collect();
        let v = TensorView::new(Dtype::I64, vec![2], &bytes, ByteOrder::Big);
        assert_eq!(v.to_i64_vec().unwrap(), vec![-5, 9]);
    }
}
