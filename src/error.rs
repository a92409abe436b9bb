//! The library's top-level error: one variant per boundary, each carrying its context.
//!
//! Module errors (`FrontendError`, `EurocError`, `PlyError`, …) name the file and the
//! field, tensor, frame or edge at fault; this enum only gathers them so that the binary
//! can print one line and exit with code 2.

use std::path::PathBuf;

/// Result alias of the library.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Any error the library reports.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The front-end export is malformed or violates the contract.
    #[error(transparent)]
    Frontend(#[from] crate::io::frontend::FrontendError),
    /// A EuRoC dataset file is malformed or missing.
    #[error(transparent)]
    Euroc(#[from] crate::io::euroc::EurocError),
    /// A tensor container (safetensors or npz) is malformed.
    #[error(transparent)]
    Container(#[from] crate::io::safetensors::ContainerError),
    /// A PLY file is malformed.
    #[error(transparent)]
    Ply(#[from] crate::io::ply::PlyError),
    /// A trajectory file is malformed.
    #[error(transparent)]
    Trajectory(#[from] crate::io::trajectory::TrajectoryError),
    /// Evaluation against ground truth failed.
    #[error(transparent)]
    Eval(#[from] crate::eval::EvalError),
    /// The bundle adjustment or the covariance failed on an export.
    #[error("{}: {source}", path.display())]
    Ba {
        /// The export file.
        path: PathBuf,
        /// What failed.
        source: crate::ba::BaError,
    },
    /// TSDF fusion failed (bad parameters or frame).
    #[error(transparent)]
    Tsdf(#[from] crate::tsdf::TsdfError),
    /// `volume.safetensors` is malformed or could not be written (the source names the file).
    #[error("{source}")]
    Volume {
        /// The volume file.
        path: PathBuf,
        /// What is wrong.
        source: crate::tsdf::io::VolumeIoError,
    },
    /// Upsampling failed.
    #[error(transparent)]
    Upsample(#[from] crate::upsample::UpsampleError),
    /// A depth filter failed.
    #[error(transparent)]
    Filter(#[from] crate::filter::FilterError),
    /// A plain I/O failure on a named file.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file involved.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// Evaluation (alignment, reading meshes, sweeps) failed.
    #[error(transparent)]
    Evaluate(Box<crate::pipeline::evaluate::EvaluateError>),
    /// Invalid user-supplied parameters or inconsistent inputs.
    #[error("{0}")]
    Invalid(String),
}

impl From<crate::pipeline::evaluate::EvaluateError> for Error {
    fn from(e: crate::pipeline::evaluate::EvaluateError) -> Self {
        match e {
            // A write failure is already a library error: unwrap it.
            crate::pipeline::evaluate::EvaluateError::Write(inner) => inner,
            other => Error::Evaluate(Box::new(other)),
        }
    }
}

impl Error {
    /// Wraps an I/O error with the path it concerns.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}
