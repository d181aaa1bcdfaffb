//! The command-line front ends of the core: `simulate`, `estimate`, `closed-loop`,
//! `optimize`, and `keys` (API keys in the store). Thin: they read files, call the core and print tables.

pub mod closed_loop;
pub mod demo;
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

/// Characters of a progress bar.
const BAR_WIDTH: usize = 28;

/// A text progress bar `[########··········]` for `fraction` in [0, 1] (clamped).
pub fn bar(fraction: f64) -> String {
    let f = if fraction.is_finite() {
        fraction.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let full = ((f * BAR_WIDTH as f64).round() as usize).min(BAR_WIDTH);
    format!("[{}{}]", "#".repeat(full), "·".repeat(BAR_WIDTH - full))
}

fn stderr_tty() -> bool {
    use std::io::IsTerminal;
    std::io::stderr().is_terminal()
}

/// Draws an in-place progress bar on stderr, `label [####····]  42% (done/total)`, only when
/// stderr is a terminal (never in logs, pipes or CI) and at most ~100 times per run. The bar is
/// erased once `done == total`, so what the command prints next starts on a clean line.
pub fn progress(label: &str, done: usize, total: usize) {
    use std::io::Write;
    if total == 0 || !stderr_tty() {
        return;
    }
    let step = (total / 100).max(1);
    if done.is_multiple_of(step) || done >= total {
        let mut e = std::io::stderr().lock();
        if done >= total {
            let _ = write!(e, "\r\x1b[2K");
        } else {
            let _ = write!(
                e,
                "\r{label} {} {:>3}% ({done}/{total})",
                bar(done as f64 / total as f64),
                done * 100 / total
            );
        }
        let _ = e.flush();
    }
}

/// Erases a progress bar drawn by [`progress`] (before printing a result line mid-run).
pub fn progress_clear() {
    use std::io::Write;
    if stderr_tty() {
        let _ = write!(std::io::stderr().lock(), "\r\x1b[2K");
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_bar_fills_with_the_fraction() {
        assert_eq!(super::bar(0.0).matches('#').count(), 0);
        assert_eq!(super::bar(0.5).matches('#').count(), super::BAR_WIDTH / 2);
        assert_eq!(super::bar(2.0).matches('#').count(), super::BAR_WIDTH);
        assert_eq!(super::bar(f64::NAN).matches('#').count(), 0);
        assert_eq!(super::bar(0.3).chars().count(), super::BAR_WIDTH + 2);
    }
}
