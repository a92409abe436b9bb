//! Readers and writers: the front-end export, EuRoC datasets, PLY, atomic file output.

pub mod atomic;
pub mod euroc;
pub mod frontend;
pub mod npz;
pub mod ply;
pub mod safetensors;
pub mod yaml;
