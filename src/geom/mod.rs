//! Geometry: rigid and similarity transforms ([`lie`]) and the camera model ([`camera`]).

pub mod camera;
pub mod lie;

pub use lie::{Se3, Sim3};
