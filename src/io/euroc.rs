//! EuRoC dataset reader.

/// Errors of the EuRoC reader.
#[derive(Debug, thiserror::Error)]
pub enum EurocError {
    /// Placeholder until the reader lands.
    #[error("{0}")]
    Other(String),
}
