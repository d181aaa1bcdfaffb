//! The command-line front ends of the core: `simulate`, `estimate`, `closed-loop`,
//! `optimize`, and `keys` (API keys in the store). Thin: they read files, call the core and print tables.

pub mod closed_loop;
pub mod estimate;
pub mod keys;
pub mod optimize;
pub mod plot;
pub mod simulate;

use std::path::Path;

/// Writes `contents` to `path` through a temporary file and a rename, so that a failure
/// never leaves a half-written file behind.
pub fn write_atomic(path: &Path, contents: &str) -> Result<(), String> {
    let tmp = path.with_extension("tmp~");
    std::fs::write(&tmp, contents).map_err(|e| format!("{}: {e}", tmp.display()))?;
    std::fs::rename(&tmp, path).map_err(|e| format!("{}: {e}", path.display()))
}

/// Prints an in-place progress line on stderr (only when stderr is a terminal).
pub fn progress(label: &str, done: usize, total: usize) {
    use std::io::{IsTerminal, Write};
    let err = std::io::stderr();
    if !err.is_terminal() || total == 0 {
        return;
    }
    let step = (total / 100).max(1);
    if done.is_multiple_of(step) || done == total {
        let mut e = err.lock();
        let _ = write!(e, "\r{label}: {:>3}% ({done}/{total})", done * 100 / total);
        if done == total {
            let _ = writeln!(e);
        }
    }
}
