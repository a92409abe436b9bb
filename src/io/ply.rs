//! PLY reader and writer.

/// Errors of the PLY reader.
#[derive(Debug, thiserror::Error)]
pub enum PlyError {
    /// Placeholder until the reader lands.
    #[error("{0}")]
    Other(String),
}
