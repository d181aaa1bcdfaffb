//! The recorded-run format of `shared/data` (parsing and writing only; no file I/O), and
//! [`golden_dir`], where the golden runs vendored in `tests/data` are found.
//!
//! `NAME.ultrasound.csv`: line 1 is `# ` + a JSON object with the plant parameters (SI: `m`,
//! `i0`, `xv1`, `yv2`, `nv3`, `friction`, `friction_eps`) and the noise settings; line 2 the
//! header; one row per ultrasound frame with `t,x,vx,y,vy,x_valid,y_valid,F,tau` and,
//! optionally, ground truth `true_x,true_y,true_phi,true_vx,true_vy,true_phid`.
//! `NAME.camera.csv`: `t,x,y,phi` at 60 FPS.
//! Columns are found by name, so their order does not matter; unknown columns are an error
//! (a typo must not silently drop data).

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::model::SwimmerParams;

/// A parse failure, with the 1-based line it happened on.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DataError {
    /// The JSON header line is missing or malformed.
    #[error("line 1: {0}")]
    Header(String),
    /// A required column is missing.
    #[error("missing column `{0}`")]
    MissingColumn(&'static str),
    /// An unknown column name.
    #[error("unknown column `{0}`")]
    UnknownColumn(String),
    /// A field did not parse or is not finite.
    #[error("line {line}: column `{column}`: {reason}")]
    Field {
        /// 1-based line number.
        line: usize,
        /// Column name.
        column: String,
        /// What is wrong.
        reason: String,
    },
    /// Timestamps must increase strictly.
    #[error("line {line}: time {t} does not increase (previous {prev})")]
    TimeNotIncreasing {
        /// 1-based line number.
        line: usize,
        /// The offending time.
        t: f64,
        /// The previous time.
        prev: f64,
    },
    /// Too few rows to be useful.
    #[error("{0} data rows; at least {1} are needed")]
    TooFewRows(usize, usize),
}

/// Plant parameters of a recording's JSON header (SI units).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunHeader {
    /// Scenario name.
    #[serde(default)]
    pub scenario: String,
    /// Mass, kg.
    pub m: f64,
    /// Yaw inertia, kg·m².
    pub i0: f64,
    /// Surge drag, N·s/m.
    pub xv1: f64,
    /// Sway drag, N·s/m.
    pub yv2: f64,
    /// Yaw drag, N·m·s.
    pub nv3: f64,
    /// Coulomb friction [N, N, N·m].
    #[serde(default)]
    pub friction: [f64; 3],
    /// Friction smoothing [m/s, rad/s].
    #[serde(default = "default_friction_eps")]
    pub friction_eps: [f64; 2],
    /// Noise settings.
    #[serde(default)]
    pub noise: NoiseHeader,
}

fn default_friction_eps() -> [f64; 2] {
    [2e-5, 0.05]
}

/// Noise settings in a recording's header.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct NoiseHeader {
    /// Ultrasound position noise σ per axis, m.
    #[serde(default)]
    pub sigma: Option<f64>,
}

impl RunHeader {
    /// Swimmer parameters: the header's plant on top of the default preset (geometry, tubes).
    pub fn params(&self) -> SwimmerParams {
        SwimmerParams {
            mass: self.m,
            inertia: self.i0,
            xv1: self.xv1,
            yv2: self.yv2,
            nv3: self.nv3,
            friction: self.friction,
            friction_eps: self.friction_eps,
            ..SwimmerParams::default_preset()
        }
    }
}

/// Ground truth of one ultrasound frame (SI).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Truth {
    /// Position x, m.
    pub x: f64,
    /// Position y, m.
    pub y: f64,
    /// Heading, rad (unwrapped).
    pub phi: f64,
    /// Velocity ẋ, m/s.
    pub vx: f64,
    /// Velocity ẏ, m/s.
    pub vy: f64,
    /// Yaw rate, rad/s.
    pub omega: f64,
}

/// One ultrasound frame (SI). `x`/`y` are `None` when that transducer dropped the frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct UltrasoundFrame {
    /// Time, s.
    pub t: f64,
    /// Tracked x, m.
    pub x: Option<f64>,
    /// Tracked y, m.
    pub y: Option<f64>,
    /// Finite-difference ẋ, m/s.
    pub vx: Option<f64>,
    /// Finite-difference ẏ, m/s.
    pub vy: Option<f64>,
    /// Thrust applied from this frame until the next, N.
    pub force: f64,
    /// Torque applied from this frame until the next, N·m.
    pub torque: f64,
    /// Ground truth, when the recording has it.
    pub truth: Option<Truth>,
}

/// A recorded ultrasound run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UltrasoundRun {
    /// The JSON header (plant and noise).
    pub header: RunHeader,
    /// Frames in time order.
    pub frames: Vec<UltrasoundFrame>,
}

/// One camera benchmark sample (SI).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraSample {
    /// Time, s.
    pub t: f64,
    /// Position x, m.
    pub x: f64,
    /// Position y, m.
    pub y: f64,
    /// Heading, rad.
    pub phi: f64,
}

const US_COLUMNS: [&str; 15] = [
    "t",
    "x",
    "vx",
    "y",
    "vy",
    "x_valid",
    "y_valid",
    "F",
    "tau",
    "true_x",
    "true_y",
    "true_phi",
    "true_vx",
    "true_vy",
    "true_phid",
];

fn field(line: usize, column: &str, s: &str) -> Result<f64, DataError> {
    let v: f64 = s.trim().parse().map_err(|_| DataError::Field {
        line,
        column: column.to_string(),
        reason: format!("`{}` is not a number", s.trim()),
    })?;
    if !v.is_finite() {
        return Err(DataError::Field {
            line,
            column: column.to_string(),
            reason: "not finite".into(),
        });
    }
    Ok(v)
}

/// Maps header names to column indices; rejects unknown names and checks required ones.
fn columns(
    header: &str,
    known: &[&str],
    required: &[&'static str],
) -> Result<Vec<Option<usize>>, DataError> {
    let names: Vec<&str> = header.split(',').map(str::trim).collect();
    for n in &names {
        if !known.contains(n) {
            return Err(DataError::UnknownColumn((*n).to_string()));
        }
    }
    for r in required {
        if !names.contains(r) {
            return Err(DataError::MissingColumn(r));
        }
    }
    Ok(known
        .iter()
        .map(|k| names.iter().position(|n| n == k))
        .collect())
}

impl UltrasoundRun {
    /// Parses the ultrasound CSV text (JSON header line, column header, rows).
    pub fn parse(text: &str) -> Result<Self, DataError> {
        let mut lines = text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty());
        let (_, first) = lines
            .next()
            .ok_or_else(|| DataError::Header("empty file".into()))?;
        let json = first
            .strip_prefix('#')
            .ok_or_else(|| DataError::Header("expected `# {json}`".into()))?;
        let header: RunHeader =
            serde_json::from_str(json.trim()).map_err(|e| DataError::Header(e.to_string()))?;
        header
            .params()
            .validate()
            .map_err(|e| DataError::Header(e.to_string()))?;
        let (_, cols) = lines.next().ok_or(DataError::MissingColumn("t"))?;
        let idx = columns(cols, &US_COLUMNS, &["t", "x", "y", "F", "tau"])?;
        let mut frames = Vec::new();
        let mut prev = f64::NEG_INFINITY;
        for (i, line) in lines {
            let n = i + 1;
            let cells: Vec<&str> = line.split(',').collect();
            let get = |k: usize| -> Result<Option<f64>, DataError> {
                match idx[k] {
                    None => Ok(None),
                    Some(c) => {
                        let s = cells.get(c).ok_or_else(|| DataError::Field {
                            line: n,
                            column: US_COLUMNS[k].into(),
                            reason: "missing field".into(),
                        })?;
                        field(n, US_COLUMNS[k], s).map(Some)
                    }
                }
            };
            let t = get(0)?.unwrap_or_default();
            if t <= prev {
                return Err(DataError::TimeNotIncreasing { line: n, t, prev });
            }
            prev = t;
            let x_valid = get(5)?.is_none_or(|v| v != 0.0);
            let y_valid = get(6)?.is_none_or(|v| v != 0.0);
            let truth = match (get(9)?, get(10)?, get(11)?) {
                (Some(x), Some(y), Some(phi)) => Some(Truth {
                    x,
                    y,
                    phi,
                    vx: get(12)?.unwrap_or(0.0),
                    vy: get(13)?.unwrap_or(0.0),
                    omega: get(14)?.unwrap_or(0.0),
                }),
                _ => None,
            };
            frames.push(UltrasoundFrame {
                t,
                x: get(1)?.filter(|_| x_valid),
                y: get(3)?.filter(|_| y_valid),
                vx: get(2)?.filter(|_| x_valid),
                vy: get(4)?.filter(|_| y_valid),
                force: get(7)?.unwrap_or_default(),
                torque: get(8)?.unwrap_or_default(),
                truth,
            });
        }
        if frames.len() < 2 {
            return Err(DataError::TooFewRows(frames.len(), 2));
        }
        Ok(UltrasoundRun { header, frames })
    }

    /// Writes the run in the same CSV format (with truth columns when every frame has truth).
    pub fn to_csv(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "# {}",
            serde_json::to_string(&self.header).unwrap_or_default()
        );
        let truth = self.frames.iter().all(|f| f.truth.is_some());
        s.push_str("t,x,vx,y,vy,x_valid,y_valid,F,tau");
        if truth {
            s.push_str(",true_x,true_y,true_phi,true_vx,true_vy,true_phid");
        }
        s.push('\n');
        for f in &self.frames {
            let _ = write!(
                s,
                "{:.6},{:.9e},{:.9e},{:.9e},{:.9e},{},{},{:.6e},{:.6e}",
                f.t,
                f.x.unwrap_or(0.0),
                f.vx.unwrap_or(0.0),
                f.y.unwrap_or(0.0),
                f.vy.unwrap_or(0.0),
                u8::from(f.x.is_some()),
                u8::from(f.y.is_some()),
                f.force,
                f.torque
            );
            if let (true, Some(tr)) = (truth, f.truth) {
                let _ = write!(
                    s,
                    ",{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e}",
                    tr.x, tr.y, tr.phi, tr.vx, tr.vy, tr.omega
                );
            }
            s.push('\n');
        }
        s
    }
}

/// Parses a camera CSV (`t,x,y,phi`).
pub fn parse_camera(text: &str) -> Result<Vec<CameraSample>, DataError> {
    const COLS: [&str; 4] = ["t", "x", "y", "phi"];
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty() && !l.starts_with('#'));
    let (_, head) = lines.next().ok_or(DataError::MissingColumn("t"))?;
    let idx = columns(head, &COLS, &COLS)?;
    let mut out = Vec::new();
    let mut prev = f64::NEG_INFINITY;
    for (i, line) in lines {
        let n = i + 1;
        let cells: Vec<&str> = line.split(',').collect();
        let mut v = [0.0; 4];
        for k in 0..4 {
            let c = idx[k].unwrap_or(k);
            let s = cells.get(c).ok_or_else(|| DataError::Field {
                line: n,
                column: COLS[k].into(),
                reason: "missing field".into(),
            })?;
            v[k] = field(n, COLS[k], s)?;
        }
        if v[0] <= prev {
            return Err(DataError::TimeNotIncreasing {
                line: n,
                t: v[0],
                prev,
            });
        }
        prev = v[0];
        out.push(CameraSample {
            t: v[0],
            x: v[1],
            y: v[2],
            phi: v[3],
        });
    }
    if out.len() < 2 {
        return Err(DataError::TooFewRows(out.len(), 2));
    }
    Ok(out)
}

/// Writes camera samples as CSV.
pub fn camera_to_csv(samples: &[CameraSample]) -> String {
    use std::fmt::Write;
    let mut s = String::from("t,x,y,phi\n");
    for c in samples {
        let _ = writeln!(s, "{:.6},{:.9e},{:.9e},{:.9e}", c.t, c.x, c.y, c.phi);
    }
    s
}

/// The directory holding the golden runs (`NAME.ultrasound.csv`, `NAME.camera.csv`) for tests,
/// benches and examples: `$MICROSWIM_SHARED/data` when the environment variable is set (it
/// names a directory laid out as the project's `shared/`, with the CSVs in `data/`), else the
/// copy vendored in the repository, `tests/data` (see `tests/data/README.md`).
pub fn golden_dir() -> PathBuf {
    match std::env::var_os("MICROSWIM_SHARED") {
        Some(dir) => PathBuf::from(dir).join("data"),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The vendored copy itself (not `MICROSWIM_SHARED`): a fresh clone tests on these files.
    #[test]
    fn vendored_golden_runs_are_present() {
        let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data");
        for name in ["circle_default", "circle_thesis", "mismatch_public"] {
            let read = |kind: &str| {
                let path = dir.join(format!("{name}.{kind}.csv"));
                std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
            };
            let run = UltrasoundRun::parse(&read("ultrasound")).unwrap();
            assert!(
                run.frames.len() > 800,
                "{name}: {} frames",
                run.frames.len()
            );
            assert!(
                run.frames.iter().all(|f| f.truth.is_some()),
                "{name}: truth"
            );
            let camera = parse_camera(&read("camera")).unwrap();
            assert!(
                camera.len() > 1600,
                "{name}: {} camera samples",
                camera.len()
            );
        }
    }

    const SAMPLE: &str = "# {\"scenario\": \"s\", \"m\": 1.5e-07, \"i0\": 1.39e-14, \"xv1\": 1.3e-06, \"yv2\": 4.6e-06, \"nv3\": 1e-12, \"friction\": [0,0,0], \"friction_eps\": [2e-05, 0.05], \"noise\": {\"sigma\": 5e-05}}\n\
t,x,vx,y,vy,x_valid,y_valid,F,tau\n\
0.0,1e-3,0,2e-3,0,1,1,1e-9,1e-12\n\
0.033333,1.1e-3,0,2.1e-3,0,0,1,1e-9,1e-12\n";

    #[test]
    fn parses_header_rows_and_validity() {
        let run = UltrasoundRun::parse(SAMPLE).unwrap();
        assert_eq!(run.frames.len(), 2);
        assert_eq!(run.header.noise.sigma, Some(5e-5));
        assert_eq!(run.frames[1].x, None);
        assert_eq!(run.frames[1].y, Some(2.1e-3));
        let again = UltrasoundRun::parse(&run.to_csv()).unwrap();
        assert_eq!(again.frames.len(), 2);
        assert_eq!(again.frames[1].x, None);
    }

    #[test]
    fn rejects_bad_input() {
        assert!(matches!(
            UltrasoundRun::parse(&SAMPLE.replace("vy,", "vq,")),
            Err(DataError::UnknownColumn(_))
        ));
        assert!(matches!(
            UltrasoundRun::parse(&SAMPLE.replace("0.033333", "0.0")),
            Err(DataError::TimeNotIncreasing { line: 4, .. })
        ));
        assert!(matches!(
            UltrasoundRun::parse(&SAMPLE.replace("1.1e-3", "NaN")),
            Err(DataError::Field { line: 4, .. })
        ));
        assert!(matches!(
            UltrasoundRun::parse(&SAMPLE.replace("\"m\": 1.5e-07", "\"m\": -1")),
            Err(DataError::Header(_))
        ));
        assert!(matches!(
            parse_camera("t,x,y,phi\n0,1,2,3\n"),
            Err(DataError::TooFewRows(1, 2))
        ));
    }
}
