//! The command-line front ends of the core: `simulate`, `estimate`, `closed-loop`,
//! `optimize`. Thin: they parse files, call the core and print tables.

pub mod optimize;
