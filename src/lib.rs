//! # pvfusion
//!
//! Probabilistic volumetric fusion for dense monocular SLAM (Rosinol, Leonard, Carlone,
//! WACV 2023), on CPU. The library follows the pipeline:
//!
//! 1. [`io`]: the front-end export (`frontend.safetensors` / `.npz`), EuRoC datasets, PLY.
//! 2. [`geom`]: SE(3)/Sim(3) in lietorch conventions, the pinhole radial-tangential camera.
//! 3. [`ba`]: DROID-SLAM's dense bundle adjustment (Gauss-Newton, Schur complement).
//! 4. [`covariance`]: marginal covariance of poses and per-pixel inverse depths.
//! 5. [`synth`]: a synthetic EuRoC-style sequence with an emulated learned front end.
//!
//! ## Conventions
//! * Transforms are named `a_from_b` (`cam_from_world` maps world points into the camera).
//! * The export stores `cam_from_world` poses as `[tx, ty, tz, qx, qy, qz, qw]` (scalar last);
//!   EuRoC stores `world_from_body` with the quaternion scalar **first**.
//! * Tangent vectors are `[translation, rotation]`, perturbations on the left.
//! * Coarse pixel `(u, v)` of the front end's 1/8 grid sits at full-resolution `(8u, 8v)`.

pub mod ba;
pub mod covariance;
pub mod error;
pub mod eval;
pub mod filter;
pub mod geom;
pub mod io;
pub mod mesh;
pub mod pipeline;
pub mod synth;
pub mod tsdf;
pub mod upsample;

pub use error::{Error, Result};
pub use nalgebra;
