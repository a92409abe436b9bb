//! High-level entry points, one per subcommand, that tie the stages together. They take
//! validated parameters and an optional progress callback, so the library needs no terminal.

pub mod check;
pub mod demo;
pub mod evaluate;
pub mod fusion;
pub mod memory;
pub mod reconstruct;

pub use check::{check, CheckReport};
