//! The `microswim` command line.
fn main() {}
