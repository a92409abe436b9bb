//! The one integration-test binary (ripgrep style): every test drives the real `pvfusion`
//! binary or the library's public API end to end.

mod check;
mod cli;
mod demo;
mod evaluate;
mod fuzz;
mod reconstruct;
mod robustness;
mod synth;
mod util;
