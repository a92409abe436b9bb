//! Readers and writers: the front-end export, EuRoC datasets, PLY, OBJ, TUM trajectories, atomic file output.

pub mod atomic;
pub mod euroc;
pub mod frontend;
pub mod input;
pub mod npz;
pub mod obj;
pub mod ply;
pub mod safetensors;
pub mod trajectory;
pub mod yaml;
