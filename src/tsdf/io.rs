//! `volume.safetensors`: save and load a [`super::Volume`].

/// Errors of reading or writing `volume.safetensors`.
#[derive(Debug, thiserror::Error)]
pub enum VolumeIoError {
    /// Any failure, with the file and the tensor or field at fault.
    #[error("{path}: {msg}")]
    Invalid {
        /// The file.
        path: String,
        /// What is wrong (naming the tensor or metadata key).
        msg: String,
    },
}
