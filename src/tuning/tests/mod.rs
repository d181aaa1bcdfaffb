//! Unit tests of the tuning module (synthetic data, and short slices of the golden runs).

mod benchmark;
mod objective;
mod optimize;
mod simplex;

use crate::data::{CameraSample, RunHeader, UltrasoundFrame, UltrasoundRun};

use super::Recording;

/// A plant header in the golden runs' format (circle_default's plant).
pub(super) fn header() -> RunHeader {
    serde_json::from_str(
        r#"{"m": 1.500658e-07, "i0": 1.3932358981666667e-14, "xv1": 1.3118e-06,
            "yv2": 4.5913e-06, "nv3": 1e-12, "noise": {"sigma": 5e-05}}"#,
    )
    .unwrap()
}

/// Ultrasound frames at `t0 + k/30` with positions `pos(t)` and no inputs.
pub(super) fn synthetic_run(n: usize, t0: f64, pos: impl Fn(f64) -> (f64, f64)) -> UltrasoundRun {
    let frames = (0..n)
        .map(|k| {
            let t = t0 + k as f64 / 30.0;
            let (x, y) = pos(t);
            UltrasoundFrame {
                t,
                x: Some(x),
                y: Some(y),
                vx: None,
                vy: None,
                force: 0.0,
                torque: 0.0,
                truth: None,
            }
        })
        .collect();
    UltrasoundRun {
        header: header(),
        frames,
    }
}

/// Camera samples at `t0 + k/60` with `(x, y, φ) = f(t)`.
pub(super) fn synthetic_camera(
    n: usize,
    t0: f64,
    f: impl Fn(f64) -> (f64, f64, f64),
) -> Vec<CameraSample> {
    (0..n)
        .map(|k| {
            let t = t0 + k as f64 / 60.0;
            let (x, y, phi) = f(t);
            CameraSample { t, x, y, phi }
        })
        .collect()
}

/// A golden recording from [`crate::data::golden_dir`] (`tests/data`, or `MICROSWIM_SHARED`),
/// cut to its first `seconds` so that debug-mode tests stay quick.
pub(super) fn golden(name: &str, seconds: f64) -> Recording {
    let dir = crate::data::golden_dir();
    let read = |f: String| {
        let path = dir.join(f);
        std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
    };
    let mut r = Recording::parse(
        name,
        &read(format!("{name}.ultrasound.csv")),
        &read(format!("{name}.camera.csv")),
    )
    .unwrap();
    r.run.frames.retain(|f| f.t <= seconds + 1e-9);
    r.camera.retain(|c| c.t <= seconds + 1e-9);
    r
}
